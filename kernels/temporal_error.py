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


# Device memory for the EMA state of all thresholds. Scalar masks are processed in
# bands of rows that fit (the result is the same); vector masks need three whole-frame
# images per threshold, and larger ones get no temporal error.
STATE_BUDGET = 512 << 20


class TooLarge(ValueError):
    """The frames are too large for the temporal error within STATE_BUDGET."""


def temporal_error_curve(values, half_spaces, sigma, alpha):
    """Per frame: RMS over thresholds of the pixel std of blur(EMA(binarized)).

    values: (D, H, W, C) array. half_spaces(z) -> (normals (T, C), offsets (T,)):
    pixel x of frame z is on for threshold s when dot(value, normal_s) < offset_s.
    """
    d, h, w, c = values.shape
    spaces = [half_spaces(z) for z in range(d)]
    t = len(spaces[0][1])
    ctx, queue = context_for(analysis_device())
    k = kernels(ctx, "temporal_error", (("THRESHOLDS", t),))
    mf = cl.mem_flags
    const = lambda a: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,  # noqa: E731
                                hostbuf=np.ascontiguousarray(a))
    row_off, row_w = folded_kernel(sigma, w)
    col_off, col_w = folded_kernel(sigma, h)
    rows = (const(row_off), const(row_w), np.int32(len(row_off)))
    cols = (const(col_off), const(col_w), np.int32(len(col_off)))
    sums = np.zeros((d, t, 2))                      # per frame and threshold: sum f, f^2
    nested = c == 1 and all(np.all(n > 0) and np.all(np.diff(o / n[:, 0]) >= 0)
                            for n, o in spaces)
    if nested:   # scalar thresholds: one pass per pixel and band (see temporal_error.cl)
        band = max(1, min(h, STATE_BUDGET // (4 * t * w)))
        ema = cl.Buffer(ctx, mf.READ_WRITE, 4 * t * w * band)
        moments = np.empty((t, band, 2))
        moments_b = cl.Buffer(ctx, mf.WRITE_ONLY, moments.nbytes)
        for y0 in range(0, h, band):
            n_rows = min(band, h - y0)
            for z, (normals, offsets) in enumerate(spaces):
                first_on = np.searchsorted(offsets / normals[:, 0], values[z, ..., 0], side="right")
                k["scalar_blur_ema"](queue, (n_rows,), None, const(first_on.astype(np.int32)),
                                     np.int32(w), np.int32(h), np.int32(y0), np.int32(n_rows),
                                     *rows, *cols, ema, np.float32(alpha), np.int32(z == 0),
                                     moments_b)
                cl.enqueue_copy(queue, moments, moments_b)
                band_moments = moments.reshape(-1)[:t * n_rows * 2].reshape(t, n_rows, 2)
                sums[z] += band_moments.sum(axis=1)
    else:        # EMA of the binarized frames, then the blur, axis by axis
        n = h * w
        if 3 * 4 * t * n > STATE_BUDGET:
            raise TooLarge(f"{w}x{h} frames of vectors need more than {STATE_BUDGET >> 20} MiB")
        ema, rows_done, blurred = (cl.Buffer(ctx, mf.READ_WRITE, 4 * t * n) for _ in range(3))
        moments = np.empty((t, h, 2))
        moments_b = cl.Buffer(ctx, mf.WRITE_ONLY, moments.nbytes)
        pixels = (w, h * t)
        for z, (normals, offsets) in enumerate(spaces):
            k["binarize_ema"](queue, (n, t), None, const(values[z].astype(np.float32)),
                              np.int32(n), np.int32(c), const(normals.astype(np.float32)),
                              const(offsets.astype(np.float32)), ema, np.float32(alpha),
                              np.int32(z == 0))
            k["blur_axis"](queue, pixels, None, ema, rows_done, np.int32(w), np.int32(h),
                           np.int32(0), *rows)
            k["blur_axis"](queue, pixels, None, rows_done, blurred, np.int32(w), np.int32(h),
                           np.int32(1), *cols)
            k["row_moments"](queue, (t, h), None, blurred, np.int32(w), np.int32(h), moments_b)
            cl.enqueue_copy(queue, moments, moments_b)
            sums[z] = moments.sum(axis=1)
    mean, square = sums[..., 0] / (h * w), sums[..., 1] / (h * w)
    return np.sqrt(np.mean(np.maximum(square - mean * mean, 0.0), axis=1))
