"""Quality figures of a mask: spectra, temporal error and per-frame histograms.

The definitions are those of the STBN and FAST papers (the README gives them), so that
our figures compare with the published ones. Masks are float arrays of shape (D, H, W)
(scalar) or (D, H, W, C) (vector).
"""
import numpy as np

from stbn import filters
from stbn.rng import STREAMS, uniform

LOW = 0.125            # cycles per pixel / per frame: "low frequency" below this
FILTER_XY = "gauss:1.3435"   # the filters of the FAST paper's temporal error script:
FILTER_Z = "ema:0.1"         # a Gaussian (1.9 / sqrt 2) and TAA's EMA
FAST_THRESHOLDS = 256
ANALYSIS_SEED = 0x5EED  # thresholds are random but fixed: figures are reproducible


def _low_share(power, low_mask):
    """Share of non-DC power in the bins of low_mask, along the last axes; NaN where
    there are no such bins (8 or fewer samples: nothing lies below LOW)."""
    if not low_mask.any():
        return np.full(power.shape[:-1], np.nan)
    total = power.sum(axis=-1)
    return power[..., low_mask].sum(axis=-1) / np.where(total > 0, total, 1.0)


# Spectra go in chunks of about this much float64 input (slices for lf_xy, rows for
# lf_z), so memory stays in bands; every slice and pixel sees the same operations as
# in one pass over the volume, so the figures do not depend on it.
CHUNK_BYTES = 4 << 20


def _chunks(n, item_bytes):
    """Slices of 0..n of about CHUNK_BYTES, at least 2 items each where n > 1: numpy
    sums an axis next to one of length 1 in another order (the low bins, pairwise
    instead of one by one), and a figure would change in its last bit."""
    step = max(2, CHUNK_BYTES // max(1, item_bytes))
    starts = list(range(0, n, step))
    if len(starts) > 1 and n - starts[-1] < 2:
        starts.pop()
    return [slice(a, b) for a, b in zip(starts, starts[1:] + [n])]


def lf_xy(mask):
    """Per slice (and component) share of non-DC power below LOW cycles/px, averaged."""
    m = np.asarray(mask)
    d, h, w, c = _components_view(m).shape
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    radius = np.hypot(fy, fx).ravel()
    low = (radius < LOW) & (radius > 0)
    shares = np.empty((d, c))
    for part in _chunks(d, 8 * h * w * c):
        p = _as_components(m[part])                         # as one pass would see it
        spec = np.fft.fft2(p - p.mean(axis=(1, 2), keepdims=True), axes=(1, 2))
        power = (np.abs(spec) ** 2).transpose(0, 3, 1, 2).reshape(len(p), c, h * w)
        power[..., 0] = 0.0
        shares[part] = _low_share(power, low)
    return float(shares.mean())


def lf_z(mask):
    """Per pixel (and component) share of non-DC power along Z below LOW, averaged."""
    m = np.asarray(mask)
    d, h, w, c = _components_view(m).shape
    if d < 2:
        return float("nan")
    f = np.abs(np.fft.fftfreq(d))
    low = (f < LOW) & (f > 0)
    shares = np.empty((h, w, c))
    for rows in _chunks(h, 8 * d * w * c):
        p = _as_components(m[:, rows])
        spec = np.fft.fft(p - p.mean(axis=0, keepdims=True), axis=0)
        power = np.moveaxis(np.abs(spec) ** 2, 0, -1)           # (rows, W, C, D)
        power[..., 0] = 0.0
        shares[rows] = _low_share(power, low)
    return float(shares.mean())


def _components_view(mask):
    """(D, H, W, C) view of a scalar or vector mask, in its own dtype (no copy)."""
    m = np.asarray(mask)
    return m[..., None] if m.ndim == 3 else m


def _as_components(mask):
    m = np.asarray(mask, dtype=np.float64)
    return m[..., None] if m.ndim == 3 else m


def _half_spaces(v, thresholds, seed):
    """half_spaces(z) for temporal_error_curve.

    Scalars: value < (s + u_z) / T, u_z drawn per frame: every frame is thresholded at
    the same T levels (up to 1/T), so the curve follows one integrand over time, as
    TAA accumulates a still pixel's. Vectors: the analogue of a level is a half-space,
    so the same T random half-spaces serve every frame: through the origin for unit
    vectors (dot(v, n) < 0), else dot(v - centre, n) < r (2u - 1) with the centre and
    radius r of the sphere around the values' bounding box (the same offset range for
    every direction, as in the FAST paper's script). Fresh half-spaces per frame
    (ENGINE_VERSION vc-2 and before) made pairs of texels in different frames count
    for nothing on average, unlike the scalar figure.
    """
    c = v.shape[-1]
    if c == 1:
        normals = np.ones((thresholds, 1))
        return lambda z: (normals, (np.arange(thresholds) + uniform(seed, STREAMS["thresholds"] + z, thresholds)) / thresholds)
    unit = np.allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-3)
    lo, hi = v.reshape(-1, c).min(axis=0), v.reshape(-1, c).max(axis=0)
    centre, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    n = _random_directions(seed, 0, thresholds, c)
    offsets = (np.zeros(thresholds) if unit else
               n @ centre + radius * (2 * uniform(seed, STREAMS["thresholds"], thresholds) - 1))
    return lambda z: (n, offsets)


def _random_directions(seed, stream, n, c):
    g = uniform(seed, STREAMS["directions"] + stream, n * c * 2).reshape(n, c, 2)
    normal = np.sqrt(-2 * np.log(1 - g[..., 0])) * np.cos(2 * np.pi * g[..., 1])
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def as_filters(filter_xy=FILTER_XY, filter_z=FILTER_Z):
    """(spatial, temporal) Filter objects from texts or Filters; FilterError if bad or
    on the wrong axis (an EMA is no spatial filter)."""
    return (filters.parse_xy(str(filter_xy)) if isinstance(filter_xy, filters.Filter)
            else filters.parse_xy(filter_xy),
            filters.parse_z(str(filter_z)) if isinstance(filter_z, filters.Filter)
            else filters.parse_z(filter_z))


def temporal_error(mask, filter_xy=FILTER_XY, filter_z=FILTER_Z,
                   thresholds=FAST_THRESHOLDS, seed=ANALYSIS_SEED):
    """The temporal error curve under a filter pair: per frame, the RMS over thresholds
    of the pixel standard deviation of the binarized frames (the same levels or, for
    vectors, half-spaces in every frame: _half_spaces) after the spatial filter
    (wrapped around the frame) and the causal temporal filter over frames
    (stbn.filters; windows renormalised over the frames that exist at the start, see
    kernels/temporal_error.time_weights). Computed by kernels/temporal_error.cl;
    TooLarge where the frames do not fit its memory budget or the filters' footprint
    would take more than its WORK_LIMIT."""
    from stbn.kernels.temporal_error import temporal_error_curve
    fxy, fz = as_filters(filter_xy, filter_z)
    v = _components_view(mask)       # scalars: the kernels take float64 rows band by band
    if v.shape[-1] > 1:              # vectors: their half-spaces come from float64 values
        v = _as_components(mask)
    return temporal_error_curve(v, _half_spaces(v, thresholds, seed), fxy, fz)


fast_temporal_error = temporal_error     # under the defaults: FAST's published figure


def filtered_error(mask, filter_xy=FILTER_XY, filter_z=FILTER_Z):
    """temporal_error as a JSON-ready record that names its filters (canonical texts);
    error_last / error are None / [] where the frames or the work are too large, and
    no_figure says why."""
    from stbn.kernels.temporal_error import TooLarge
    fxy, fz = as_filters(filter_xy, filter_z)
    try:
        curve, why = temporal_error(mask, fxy, fz), None
    except TooLarge as e:
        curve, why = np.array([]), str(e)
    record = {"filter_xy": str(fxy), "filter_z": str(fz),
              "error_last": float(curve[-1]) if len(curve) else None,
              "error": [float(x) for x in curve]}
    return record if why is None else {**record, "no_figure": why}


def histogram_deviation(mask, bins=64):
    """Largest relative deviation of a frame's histogram from flat (scalar masks)."""
    v = np.asarray(mask)
    if v.ndim != 3:
        return float("nan")
    h, w = v.shape[1:]
    counts = np.stack([np.bincount(np.clip((np.asarray(f, np.float64) * bins).astype(int), 0,
                                           bins - 1).ravel(), minlength=bins) for f in v])
    expected = h * w / bins
    return float(np.abs(counts - expected).max() / expected)


def quality(mask):
    """The figures reported with every mask (None where a figure is undefined, e.g.
    lf_z of a single frame), JSON-ready."""
    curve = filtered_error(mask)["error"]     # FAST's filters; [] where too large
    finite = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731
    return {
        "lf_xy": finite(lf_xy(mask)),
        "lf_z": finite(lf_z(mask)),
        "fast_error_last": finite(curve[-1]) if len(curve) else None,
        "fast_error": [finite(x) for x in curve],
        "histogram_deviation": finite(histogram_deviation(mask)),
    }


def quality_4d(mask):
    """The figures of a 4-D scalar mask (T, D, H, W): lf over the XY slices, along the Z
    and W columns and over the ZW planes (2-D, radial), the per-slice histograms, and the
    FAST temporal error along Z (frame index z) averaged over w (sample index w)."""
    m = np.asarray(mask, dtype=np.float64)
    t, d, h, w = m.shape
    finite = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731
    curves = [filtered_error(m[u])["error"] for u in range(t)]
    curve = list(np.mean(curves, axis=0)) if all(len(c) for c in curves) else []
    return {
        "lf_xy": finite(lf_xy(m.reshape(t * d, h, w))),
        "lf_z": finite(lf_z(m.transpose(1, 0, 2, 3).reshape(d, t * h, w))),
        "lf_w": finite(lf_z(m.reshape(t, d * h, w))),
        "lf_zw": finite(lf_xy(m.transpose(2, 3, 0, 1).reshape(h * w, t, d))),
        "fast_error_last": finite(curve[-1]) if len(curve) else None,
        "fast_error": [finite(x) for x in curve],
        "histogram_deviation": finite(histogram_deviation(m.reshape(t * d, h, w))),
    }


def white_like(mask, four_d=False, seed=ANALYSIS_SEED):
    """The mask's own texels (a vector whole) in a random order: white noise with the
    mask's value distribution, whose figures stand beside the mask's in reports."""
    m = np.asarray(mask)
    n = m.size if m.ndim == 3 or four_d else int(np.prod(m.shape[:3]))
    order = np.argsort(uniform(seed, STREAMS["white_shuffle"], n), kind="stable")
    return m.reshape(n, -1)[order].reshape(m.shape)


def figures(mask, four_d=False, pair=None):
    """{"quality": ..., "filtered_error": ... (under the filter pair, if given)} of a
    mask: (T, D, H, W) where four_d."""
    out = {"quality": quality_4d(mask) if four_d else quality(mask)}
    if pair is not None:
        out["filtered_error"] = filtered_error(mask, *pair)
    return out


def white_noise(size, seed=0):
    """Unoptimised reference: i.i.d. uniform values of the same shape."""
    return uniform(seed, STREAMS["white_noise"], int(np.prod(size))).reshape(tuple(size[::-1]))
