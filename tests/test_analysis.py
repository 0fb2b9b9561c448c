"""Quality figures against their definitions (the STBN and FAST papers) and known values."""
import numpy as np

from stbn import analysis
from stbn.generate import slice_ranks
from stbn.kernels.void_and_cluster import void_and_cluster_ranks


def _direct_fast_error(mask, thresholds=analysis.FAST_THRESHOLDS, seed=analysis.ANALYSIS_SEED):
    """Straight from the definition with NumPy FFTs: binarize, blur, EMA, std, RMS."""
    v = mask[..., None] if mask.ndim == 3 else mask
    d, h, w, c = v.shape
    half_spaces = analysis._half_spaces(v, thresholds, seed)

    def axis(n):
        radius = int(4 * analysis.FAST_SIGMA + 0.5)
        k = np.arange(-radius, radius + 1)
        g = np.exp(-k * k / (2 * analysis.FAST_SIGMA ** 2))
        folded = np.zeros(n)
        np.add.at(folded, k % n, g / g.sum())
        return np.fft.fft(folded)
    transfer = np.outer(axis(h), axis(w))
    ema, curve = None, []
    for z in range(d):
        normals, offsets = half_spaces(z)
        b = (np.einsum("hwc,tc->thw", v[z], normals) < offsets[:, None, None]).astype(float)
        f = np.fft.ifft2(np.fft.fft2(b) * transfer).real
        ema = f if ema is None else ema + analysis.FAST_ALPHA * (f - ema)
        curve.append(np.sqrt(np.mean(ema.reshape(thresholds, -1).std(axis=1) ** 2)))
    return np.array(curve)


def test_fast_error_kernel_matches_definition():
    mask = analysis.white_noise((24, 20, 6), seed=3)
    np.testing.assert_allclose(analysis.fast_temporal_error(mask), _direct_fast_error(mask), rtol=1e-4)


def test_vector_fast_error_kernel_matches_definition():
    rng = np.random.default_rng(0)
    unit = rng.normal(size=(4, 16, 12, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)      # half-spaces through 0
    box = rng.uniform(-1, 1, size=(3, 10, 14, 2))             # offset half-spaces
    for v in (unit, box):
        np.testing.assert_allclose(analysis.fast_temporal_error(v), _direct_fast_error(v), rtol=1e-4)


def test_white_noise_figures_match_reference():
    white = analysis.white_noise((128, 128, 64))
    assert abs(analysis.lf_xy(white) - 0.048) < 0.003
    assert abs(analysis.lf_z(white) - 0.22) < 0.01
    assert abs(analysis.fast_temporal_error(white)[-1] - 1.95e-2) < 1.5e-3


def test_blue_noise_beats_white_and_slices_are_flat():
    ranks, _ = void_and_cluster_ranks((32, 32, 16))
    blue = slice_ranks(ranks) / 1024.0
    white = analysis.white_noise((32, 32, 16))
    assert analysis.lf_xy(blue) < analysis.lf_xy(white) / 10
    assert analysis.lf_z(blue) < analysis.lf_z(white) / 3
    assert analysis.fast_temporal_error(blue)[-1] < analysis.fast_temporal_error(white)[-1] / 2
    assert analysis.histogram_deviation(blue) == 0.0
    assert analysis.histogram_deviation(ranks / ranks.size) > 0.0


def test_lf_of_a_pure_low_frequency_is_one():
    z, y, x = np.meshgrid(np.arange(16), np.arange(32), np.arange(32), indexing="ij")
    wave = np.sin(2 * np.pi * x / 32) + np.sin(2 * np.pi * z / 16)
    assert abs(analysis.lf_xy(wave) - 1.0) < 1e-9
    assert abs(analysis.lf_z(wave) - 1.0) < 1e-9


def test_no_low_frequency_bins_means_no_figure():
    mask = analysis.white_noise((8, 8, 8))
    assert np.isnan(analysis.lf_xy(mask)) and np.isnan(analysis.lf_z(mask))
    q = analysis.quality(mask)
    assert q["lf_xy"] is None and q["lf_z"] is None
    assert not np.isnan(analysis.lf_z(analysis.white_noise((8, 8, 9))))


def test_scalar_bands_give_the_same_curve_and_huge_vector_frames_no_figure(monkeypatch):
    from stbn.kernels import temporal_error
    mask = analysis.white_noise((20, 13, 5), seed=2)
    whole = analysis.fast_temporal_error(mask)
    monkeypatch.setattr(temporal_error, "STATE_BUDGET", 4 * 256 * 20 * 3)   # 3 rows a band
    np.testing.assert_allclose(analysis.fast_temporal_error(mask), whole, rtol=1e-6)
    vectors = np.random.default_rng(0).uniform(-1, 1, size=(3, 13, 20, 2))
    q = analysis.quality(vectors)
    assert q["fast_error_last"] is None and q["fast_error"] == [] and q["lf_xy"] is not None
