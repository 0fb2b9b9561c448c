"""Host side of temporal_error.cl: the temporal error curve of a mask under a filter pair."""
from decimal import localcontext

import numpy as np
import pyopencl as cl

from stbn.filters import PRECISION
from stbn.kernels.device import DeviceError, context_for, find_device, kernels


def folded_taps(filt, length):
    """A spatial filter's taps folded onto an axis of `length` (the wrap rule: taps that
    land on the same pixel are summed), as (offsets, float32 weights) without zeros.
    Folded in float64 in tap order, so gauss:1.3435 gives the same taps as before."""
    taps = [float(v) for v in filt.taps()]
    r = len(taps) // 2
    folded = np.zeros(length)
    np.add.at(folded, np.arange(-r, r + 1) % length, taps)
    (offsets,) = np.nonzero(folded)
    return offsets.astype(np.int32), folded[offsets].astype(np.float32)


def time_weights(filter_z, z):
    """(weights of frames z, z-1, ..., kernel mode) for frame z of a temporal filter.

    A window (box, gauss, none) is causal: frame z sees frames z-N+1 .. z. Before frame
    N-1 the missing frames are left out and the weights of those that exist are
    renormalised to sum to 1. The EMA is one tap of weight 1 plus its state
    (y_0 = x_0, then y_z = y_(z-1) + alpha (x_z - y_(z-1))).
    """
    if filter_z.name == "ema":
        return np.ones(1, np.float32), 1 if z == 0 else 2
    with localcontext() as ctx:
        ctx.prec = PRECISION
        h = filter_z.causal_weights()[:z + 1]
        total = sum(h)
        return np.array([float(v / total) for v in h], np.float32), 0


def analysis_device():
    """Figures are computed on a CPU device when there is one (always, with PoCL), so
    they do not depend on the GPU at hand."""
    try:
        return find_device("cpu")
    except DeviceError:
        return find_device()


# Device memory for the filter state of all thresholds. Masks are processed in bands
# of rows that fit (the result is the same); frames too wide for one band (or, with a
# temporal window, frames of which the window's reach does not fit) get no figure.
STATE_BUDGET = 512 << 20
# Work-group size of scalar_filter: its private arrays (~5 KB per item at 256
# thresholds) live on one PoCL thread's stack for the whole group; thousands of items
# (a tall frame's rows in one group, as PoCL chose by itself) overflowed it and crashed
# the process. Groups of at most 16 items and 1 MiB.
SCALAR_GROUP, GROUP_PRIVATE = 16, 1 << 20


# Tap additions one curve may take (about 10 minutes on 2 cores): every default figure
# of a spec the service accepts stays below it, a wide filter on a large mask (box:255
# over 512x512x64: 1e12) gets no figure instead of running for an hour.
WORK_LIMIT = 5e11


class TooLarge(ValueError):
    """The frames are too large for the temporal error within STATE_BUDGET, or the
    filters' footprint on this mask exceeds WORK_LIMIT."""


def temporal_error_curve(values, half_spaces, filter_xy, filter_z):
    """Per frame: RMS over thresholds of the pixel std of the filtered binarized frames.

    values: (D, H, W, C) array. half_spaces(z) -> (normals (T, C), offsets (T,)):
    pixel x of frame z is on for threshold s when dot(value, normal_s) < offset_s.
    filter_xy, filter_z: stbn.filters.Filter (spatial with wrap-around; temporal causal).
    """
    d, h, w, c = values.shape
    spaces = [half_spaces(z) for z in range(d)]
    t = len(spaces[0][1])
    ctx, queue = context_for(analysis_device())
    k = kernels(ctx, "temporal_error", (("THRESHOLDS", t),))
    mf = cl.mem_flags
    const = lambda a: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,  # noqa: E731
                                hostbuf=np.ascontiguousarray(a))
    row_off, row_w = folded_taps(filter_xy, w)
    col_off, col_w = folded_taps(filter_xy, h)
    rows = (const(row_off), const(row_w), np.int32(len(row_off)))
    cols = (const(col_off), const(col_w), np.int32(len(col_off)))
    alpha = np.float32(filter_z.param if filter_z.name == "ema" else 0.0)
    taps = [time_weights(filter_z, z) for z in range(d)]
    times = [(const(wz), np.int32(len(wz)), np.int32(mode)) for wz, mode in taps]
    stateful = filter_z.name == "ema"
    sums = np.zeros((d, t, 2))                      # per frame and threshold: sum f, f^2
    nested = c == 1 and all(np.all(n > 0) and np.all(np.diff(o / n[:, 0]) >= 0)
                            for n, o in spaces)
    frame_taps = sum(len(wz) for wz, _ in taps)
    work = w * h * (len(row_off) * len(col_off) * frame_taps + d * t if nested else
                    t * (frame_taps * c + d * (len(row_off) + len(col_off))))
    if work > WORK_LIMIT:
        raise TooLarge(f"{filter_xy} + {filter_z} over {w}x{h}x{d} takes about {work:.0e} "
                       f"operations, more than {WORK_LIMIT:.0e}")
    if nested:   # scalar thresholds: one pass per pixel and band (see temporal_error.cl)
        slots = max(len(wz) for wz, _ in taps)      # frames a window reaches back
        if 4 * slots * h * w > STATE_BUDGET:
            raise TooLarge(f"{filter_z} over {w}x{h} frames needs more than "
                           f"{STATE_BUDGET >> 20} MiB")
        ring = cl.Buffer(ctx, mf.READ_ONLY, 4 * slots * h * w)
        per_row = (4 * t * w if stateful else 0) + 16 * t
        band = max(1, min(h, STATE_BUDGET // per_row))
        ema = cl.Buffer(ctx, mf.READ_WRITE, 4 * t * w * band if stateful else 4)
        moments = np.empty((t, band, 2))
        moments_b = cl.Buffer(ctx, mf.WRITE_ONLY, moments.nbytes)
        for y0 in range(0, h, band):
            n_rows = min(band, h - y0)
            group = max(1, min(SCALAR_GROUP, n_rows, GROUP_PRIVATE // (20 * t + 4)))
            for z, (normals, offsets) in enumerate(spaces):
                first_on = np.searchsorted(offsets / normals[:, 0], values[z, ..., 0], side="right")
                cl.enqueue_copy(queue, ring, first_on.astype(np.int32),
                                dst_offset=4 * (z % slots) * h * w)
                k["scalar_filter"](queue, (-(-n_rows // group) * group,), (group,), ring,
                                   np.int32(slots), np.int32(z), np.int32(w), np.int32(h),
                                   np.int32(y0), np.int32(n_rows), *rows, *cols,
                                   *times[z][:2], ema, alpha, times[z][2], moments_b)
                cl.enqueue_copy(queue, moments, moments_b)
                band_moments = moments.reshape(-1)[:t * n_rows * 2].reshape(t, n_rows, 2)
                sums[z] += band_moments.sum(axis=1)
    else:        # temporal filter of the binarized frames, then the blur, axis by axis
        # In bands of rows with a halo of the column taps' reach (whole frames where
        # they fit): the filter state and the row blur of the band and its halo.
        reach = int(np.max(np.minimum(col_off, h - col_off)))
        image = 4 * t * w                              # bytes of one row, all thresholds
        band = h if 2 * image * h <= STATE_BUDGET else STATE_BUDGET // (2 * image) - 2 * reach
        if band < 1:
            raise TooLarge(f"{w}x{h} frames of vectors need more than {STATE_BUDGET >> 20} MiB")
        halo = 0 if band >= h else reach
        ext = min(h, band + 2 * halo)
        filtered, rows_done = (cl.Buffer(ctx, mf.READ_WRITE, image * ext) for _ in range(2))
        moments = np.empty((t, band, 2))
        moments_b = cl.Buffer(ctx, mf.WRITE_ONLY, moments.nbytes)
        all_values = const(values.astype(np.float32))
        all_normals = const(np.stack([n for n, _ in spaces]).astype(np.float32))
        all_offsets = const(np.stack([o for _, o in spaces]).astype(np.float32))
        for y0 in range(0, h, band):
            n_rows = min(band, h - y0)
            src_rows = min(h, n_rows + 2 * halo)
            y_first = (y0 - halo) % h
            for z in range(d):
                k["binarize_filter"](queue, (src_rows * w, t), None, all_values,
                                     np.int32(src_rows * w), np.int32(w), np.int32(h),
                                     np.int32(y_first), np.int32(c), all_normals, all_offsets,
                                     np.int32(z), *times[z][:2], filtered, alpha, times[z][2])
                k["blur_rows"](queue, (w, src_rows * t), None, filtered, rows_done, np.int32(w),
                               *rows)
                k["column_moments"](queue, (t, n_rows), None, rows_done, np.int32(w), np.int32(h),
                                    np.int32(src_rows), np.int32(n_rows), np.int32(halo), *cols,
                                    moments_b)
                cl.enqueue_copy(queue, moments, moments_b)
                band_moments = moments.reshape(-1)[:t * n_rows * 2].reshape(t, n_rows, 2)
                sums[z] += band_moments.sum(axis=1)
    mean, square = sums[..., 0] / (h * w), sums[..., 1] / (h * w)
    return np.sqrt(np.mean(np.maximum(square - mean * mean, 0.0), axis=1))
