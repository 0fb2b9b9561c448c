"""Host side of temporal_error.cl: the temporal error curve of a mask under a filter pair."""

import numpy as np
import pyopencl as cl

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
    return np.array([float(v) for v in filter_z.causal_weights(z + 1)], np.float32), 0


def analysis_device():
    """Figures are computed on a CPU device when there is one (always, with PoCL), so
    they do not depend on the GPU at hand."""
    try:
        return find_device("cpu")
    except DeviceError:
        return find_device()


# Device memory the temporal error may take: masks are processed in bands of rows
# (the result is the same); rows whose band of one (and its halo) would need more get
# no figure. Scalar masks: a row's values and thresholds of every frame and its
# moments per frame and threshold; vector masks: the filter state of every threshold.
STATE_BUDGET = 512 << 20
# Bands: about this much of the above, so that a band stays in the caches (the figures
# do not depend on it). In the scalar path one row is one work item, alone in its
# work group: its private arrays take ~17 KB at 256 thresholds, and PoCL places a
# group's items on one thread's stack (thousands of rows in one group crashed it).
BAND_BYTES = 32 << 20


# Tap additions one curve may take (about 10 minutes on 2 cores): every default figure
# of a spec the service accepts stays below it, a wide filter on a large mask (box:255
# over 512x512x64: 1e12) gets no figure instead of running for an hour.
WORK_LIMIT = 5e11


class TooLarge(ValueError):
    """The frames are too large for the temporal error within STATE_BUDGET, or the
    filters' footprint on this mask exceeds WORK_LIMIT."""


def _signed(offsets, h):
    """Folded column offsets as signed ones in (-h/2, h/2], and the rows a band reads
    above and below itself."""
    signed = np.where(offsets <= h - offsets, offsets, offsets - h).astype(np.int32)
    return signed, max(0, -int(signed.min())), max(0, int(signed.max()))


def _scalar_sums(ctx, queue, k, values, spaces, row_taps, col_taps, taps, alpha, sums):
    """sums[z, s] = (sum f, sum f^2) over the pixels of frame z for nested thresholds.

    In bands of rows: each band reads its rows and the halo of the column taps of
    every frame (the frames' first thresholds, 2 bytes a pixel). The row moments are
    added row after row in image order, so the sums (and the figures) do not depend
    on the band height.
    """
    d, h, w, _ = values.shape
    t = len(spaces[0][1])
    mf = cl.mem_flags
    const = lambda a: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,  # noqa: E731
                                hostbuf=np.ascontiguousarray(a))
    tp = -(-t // 8) * 8
    if t >= 1 << 16:
        raise TooLarge(f"{t} thresholds: first thresholds are 16-bit")
    (row_off, row_w), (col_off, col_w) = row_taps, col_taps
    signed, above, below = _signed(col_off, h)
    per_row = d * w * (2 * 2 + 8 + 8) + 32 * d * tp  # source, values (2 copies), moments
    band = max(1, min(h, BAND_BYTES // per_row))
    if per_row * min(h, 1 + above + below) > STATE_BUDGET:
        raise TooLarge(f"rows of {d} frames of {w} pixels need more than "
                       f"{STATE_BUDGET / 2 ** 20:g} MiB")
    max_taps = max(len(wz) for wz, _ in taps)
    time_w = np.zeros((d, max_taps), np.float32)
    for z, (wz, _) in enumerate(taps):
        time_w[z, :len(wz)] = wz
    args = (const(row_off), const(row_w), np.int32(len(row_off)))
    cols = (const(col_w), np.int32(len(col_off)), const(time_w),
            const(np.array([len(wz) for wz, _ in taps], np.int32)), np.int32(max_taps),
            alpha, np.int32(any(mode for _, mode in taps)))
    folded, signed = const(col_off), const(signed)
    thresholds = const(np.stack([offsets / normals[:, 0] for normals, offsets in spaces]))
    src_max = min(h, band + above + below)
    source_values = cl.Buffer(ctx, mf.READ_ONLY, 8 * d * src_max * w)
    pw = w + int(row_off.max()) + 8        # source rows wrapped on: taps and 8 lanes read on
    source = cl.Buffer(ctx, mf.READ_WRITE, 2 * d * src_max * pw)
    m1, m2 = (np.empty((band, d, tp)) for _ in range(2))
    # READ_WRITE: scalar_filter adds into them (a kernel may not read a WRITE_ONLY one)
    m1_b, m2_b = (cl.Buffer(ctx, mf.READ_WRITE, m1.nbytes) for _ in range(2))
    for y0 in range(0, h, band):
        n_rows = min(band, h - y0)
        if n_rows + above + below >= h:      # the whole frame, wrapped
            src, shift, offsets = np.arange(h), y0, folded
        else:
            src, shift, offsets = np.arange(y0 - above, y0 + n_rows + below) % h, above, signed
        rows = (values[..., 0][:, src] if src[-1] < src[0]
                else values[:, src[0]:src[-1] + 1, :, 0])
        cl.enqueue_copy(queue, source_values, np.ascontiguousarray(rows, dtype=np.float64))
        k["first_on"](queue, (len(src), d), (1, 1), source_values, np.int32(w), np.int32(pw),
                      np.int32(len(src)), thresholds, source)
        k["scalar_filter"](queue, (n_rows,), (1,), source, np.int32(d), np.int32(w), np.int32(pw),
                           np.int32(len(src)), np.int32(shift), np.int32(n_rows), *args,
                           offsets, *cols, m1_b, m2_b)
        cl.enqueue_copy(queue, m1, m1_b)
        cl.enqueue_copy(queue, m2, m2_b)
        for r in range(n_rows):      # row after row, as one pass over the frame adds them
            sums[..., 0] += m1.reshape(-1)[r * d * tp:(r + 1) * d * tp].reshape(d, tp)[:, :t]
            sums[..., 1] += m2.reshape(-1)[r * d * tp:(r + 1) * d * tp].reshape(d, tp)[:, :t]


def _vector_sums(ctx, queue, k, values, spaces, row_taps, col_taps, taps, alpha, sums):
    """sums[z, s] = (sum f, sum f^2) over the pixels of frame z for any half-spaces.

    Per frame, one item per threshold (vector_frame): binarize and filter over time,
    blur the rows, then the columns with the moments. In bands of rows with a halo of
    the column taps' reach (whole frames where they fit in BAND_BYTES): the band's
    values of every frame, its filter state and row blur. Row moments are added row
    after row in image order, so the sums do not depend on the band height.
    """
    d, h, w, c = values.shape
    t = len(spaces[0][1])
    mf = cl.mem_flags
    const = lambda a: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,  # noqa: E731
                                hostbuf=np.ascontiguousarray(a))
    (row_off, row_w), (col_off, col_w) = row_taps, col_taps
    rows = (const(row_off), const(row_w), np.int32(len(row_off)))
    cols = (const(col_off), const(col_w), np.int32(len(col_off)))
    times = [(const(wz), np.int32(len(wz)), alpha, np.int32(mode)) for wz, mode in taps]
    reach = int(np.max(np.minimum(col_off, h - col_off)))
    per_row = 8 * t * w + 4 * d * w * c             # a row's state, blur and values
    band = 0
    for budget in (min(BAND_BYTES, STATE_BUDGET), STATE_BUDGET):   # prefer cache-sized
        band = band or (h if per_row * h <= budget else max(0, budget // per_row - 2 * reach))
    if band < 1:
        raise TooLarge(f"{w}x{h} frames of vectors need more than {STATE_BUDGET / 2 ** 20:g} MiB")
    halo = 0 if band >= h else reach
    ext = min(h, band + 2 * halo)
    filtered, rows_done = (cl.Buffer(ctx, mf.READ_WRITE, 4 * t * w * ext) for _ in range(2))
    line = cl.Buffer(ctx, mf.READ_WRITE, 4 * t * w)
    band_values = cl.Buffer(ctx, mf.READ_ONLY, 4 * d * ext * w * c)
    moments = np.empty((t, band, 2))
    moments_b = cl.Buffer(ctx, mf.WRITE_ONLY, moments.nbytes)
    all_normals = const(np.stack([n for n, _ in spaces]).astype(np.float32))
    all_offsets = const(np.stack([o for _, o in spaces]).astype(np.float32))
    for y0 in range(0, h, band):
        n_rows = min(band, h - y0)
        src_rows = min(h, n_rows + 2 * halo)
        src = np.arange(y0 - halo, y0 - halo + src_rows) % h
        cl.enqueue_copy(queue, band_values, np.ascontiguousarray(values[:, src], dtype=np.float32))
        for z in range(d):    # the band's values as frames of src_rows rows
            k["vector_frame"](queue, (t,), (1,), band_values, np.int32(src_rows * w), np.int32(w),
                              np.int32(c), all_normals, all_offsets, np.int32(z), *times[z],
                              filtered, rows_done, line, *rows, np.int32(h), np.int32(src_rows),
                              np.int32(n_rows), np.int32(halo), *cols, moments_b)
            cl.enqueue_copy(queue, moments, moments_b)
            band_moments = moments.reshape(-1)[:t * n_rows * 2].reshape(t, n_rows, 2)
            for r in range(n_rows):
                sums[z] += band_moments[:, r]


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
    row_off, row_w = folded_taps(filter_xy, w)
    col_off, col_w = folded_taps(filter_xy, h)
    alpha = np.float32(filter_z.param if filter_z.name == "ema" else 0.0)
    taps = [time_weights(filter_z, z) for z in range(d)]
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
        _scalar_sums(ctx, queue, k, values, spaces, (row_off, row_w), (col_off, col_w),
                     taps, alpha, sums)
    else:        # temporal filter of the binarized frames, then the blur, axis by axis
        _vector_sums(ctx, queue, k, values, spaces, (row_off, row_w), (col_off, col_w),
                     taps, alpha, sums)
    mean, square = sums[..., 0] / (h * w), sums[..., 1] / (h * w)
    return np.sqrt(np.mean(np.maximum(square - mean * mean, 0.0), axis=1))
