"""Host side of temporal_error.cl: the FAST temporal error curve of a mask."""
import numpy as np
import pyopencl as cl

from stbn.kernels.device import DeviceError, context_for, find_device, kernels


def folded_kernel(sigma, length):
    """Normalised Gaussian taps folded onto an axis of `length` (wrap-around blur),
    truncated at 4 sigma as scipy.ndimage does."""
    radius = max(1, int(4 * sigma + 0.5))
    d = np.arange(-radius, radius + 1)
    g = np.exp(-(d * d) / (2 * sigma * sigma))
    folded = np.zeros(length)
    np.add.at(folded, d % length, g / g.sum())
    (offsets,) = np.nonzero(folded)
    return offsets.astype(np.int32), folded[offsets].astype(np.float32)


def analysis_device():
    """Figures are computed on a CPU device when there is one (always, with PoCL), so
    they do not depend on the GPU at hand."""
    try:
        return find_device("cpu")
    except DeviceError:
        return find_device()


def temporal_error_curve(values, half_spaces, sigma, alpha):
    """Per frame: RMS over thresholds of the pixel std of blur(EMA(binarized)).

    values: (D, H, W, C) array. half_spaces(z) -> (normals (T, C), offsets (T,)):
    pixel x of frame z is on for threshold s when dot(value, normal_s) < offset_s.
    """
    d, h, w, c = values.shape
    n = h * w
    normals, offsets = half_spaces(0)
    t = len(offsets)
    ctx, queue = context_for(analysis_device())
    k = kernels(ctx, "temporal_error", (("THRESHOLDS", t),))
    mf = cl.mem_flags
    const = lambda a: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,  # noqa: E731
                                hostbuf=np.ascontiguousarray(a))
    row_off, row_w = folded_kernel(sigma, w)
    col_off, col_w = folded_kernel(sigma, h)
    rows = (const(row_off), const(row_w), np.int32(len(row_off)))
    cols = (const(col_off), const(col_w), np.int32(len(col_off)))
    ema = cl.Buffer(ctx, mf.READ_WRITE, 4 * t * n)
    rows_done, blurred = (None, None) if c == 1 else (cl.Buffer(ctx, mf.READ_WRITE, 4 * t * n) for _ in range(2))
    moments = np.empty((t, h, 2), dtype=np.float64)
    moments_b = cl.Buffer(ctx, mf.WRITE_ONLY, moments.nbytes)
    pixels = (w, h * t)
    curve = np.zeros(d)
    for z in range(d):
        normals, offsets = half_spaces(z)
        first, alpha_z = np.int32(z == 0), np.float32(alpha)
        nested = c == 1 and np.all(normals > 0) and np.all(np.diff(offsets / normals[:, 0]) >= 0)
        if nested:   # scalar thresholds: one pass per pixel (see temporal_error.cl)
            first_on = np.searchsorted(offsets / normals[:, 0], values[z, ..., 0], side="right")
            k["scalar_blur_ema"](queue, (h,), None, const(first_on.astype(np.int32)),
                                 np.int32(w), np.int32(h), *rows, *cols, ema, alpha_z, first,
                                 moments_b)
        else:        # EMA of the binarized frames, then the blur, axis by axis
            k["binarize_ema"](queue, (n, t), None, const(values[z].astype(np.float32)),
                              np.int32(n), np.int32(c), const(normals.astype(np.float32)),
                              const(offsets.astype(np.float32)), ema, alpha_z, first)
            k["blur_axis"](queue, pixels, None, ema, rows_done, np.int32(w), np.int32(h),
                           np.int32(0), *rows)
            k["blur_axis"](queue, pixels, None, rows_done, blurred, np.int32(w), np.int32(h),
                           np.int32(1), *cols)
            k["row_moments"](queue, (t, h), None, blurred, np.int32(w), np.int32(h), moments_b)
        cl.enqueue_copy(queue, moments, moments_b)
        s1, s2 = moments[..., 0].sum(axis=1) / n, moments[..., 1].sum(axis=1) / n
        curve[z] = np.sqrt(np.mean(np.maximum(s2 - s1 * s1, 0.0)))
    return curve
