"""Quality figures against their definitions (the STBN and FAST papers) and known values."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from stbn import analysis, filters
from stbn.engines import slice_ranks
from stbn.kernels.void_and_cluster import void_and_cluster_ranks


def _window(name, param):
    """Normalised symmetric taps w_-r .. w_r, straight from the filter's definition."""
    if name == "none":
        return np.ones(1)
    if name == "box":
        return np.ones(param) / param
    if name == "binomial":
        raw = np.array([math.comb(param - 1, k) for k in range(param)], float)
        return raw / raw.sum()
    r = max(1, int(4 * param + 0.5))
    d = np.arange(-r, r + 1)
    raw = np.exp(-d * d / (2 * param * param))
    return raw / raw.sum()


def _direct_error(mask, filter_xy="gauss:1.3435", filter_z="ema:0.1",
                  thresholds=analysis.FAST_THRESHOLDS, seed=analysis.ANALYSIS_SEED):
    """Straight from the definition in float64: binarize; spatial filter as a sum of
    wrapped shifts (np.roll: taps past the edge land where the wrap puts them);
    causal temporal filter (EMA recursion, or a window over the frames that exist,
    renormalised); std over pixels; RMS over thresholds."""
    v = mask[..., None] if mask.ndim == 3 else mask
    d, h, w, c = v.shape
    half_spaces = analysis._half_spaces(v, thresholds, seed)
    (sn, sp), (tn, tp) = (_split(filter_xy), _split(filter_z))
    taps = _window(sn, sp)
    r = len(taps) // 2
    blurred = []
    for z in range(d):
        normals, offsets = half_spaces(z)
        b = (np.einsum("hwc,tc->thw", v[z], normals) < offsets[:, None, None]).astype(float)
        f = np.zeros_like(b)
        for i, wy in enumerate(taps):
            for j, wx in enumerate(taps):
                f += wy * wx * np.roll(b, (r - i, r - j), axis=(1, 2))
        blurred.append(f)
    curve, ema = [], None
    for z in range(d):
        if tn == "ema":
            ema = blurred[z] if z == 0 else ema + tp * (blurred[z] - ema)
            y = ema
        else:
            h_k = _window(tn, tp)[::-1][:z + 1]        # weight of frame z - k
            y = sum(h_k[k] * blurred[z - k] for k in range(len(h_k))) / h_k.sum()
        curve.append(np.sqrt(np.mean(y.reshape(thresholds, -1).std(axis=1) ** 2)))
    return np.array(curve)


def _split(text):
    name, _, arg = text.partition(":")
    return name, (None if not arg else int(arg) if name in ("box", "binomial") else float(arg))


@pytest.mark.slow
def test_fast_error_kernel_matches_definition():
    mask = analysis.white_noise((24, 20, 6), seed=3)
    np.testing.assert_allclose(analysis.fast_temporal_error(mask), _direct_error(mask), rtol=1e-4)


def test_vector_fast_error_kernel_matches_definition():
    rng = np.random.default_rng(0)
    unit = rng.normal(size=(4, 16, 12, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)      # half-spaces through 0
    box = rng.uniform(-1, 1, size=(3, 10, 14, 2))             # offset half-spaces
    for v in (unit, box):
        np.testing.assert_allclose(analysis.fast_temporal_error(v), _direct_error(v), rtol=1e-4)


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


@pytest.mark.slow
def test_bands_give_the_same_curve_and_too_wide_frames_no_figure(monkeypatch):
    from stbn.kernels import temporal_error
    mask = analysis.white_noise((20, 29, 5), seed=2)
    vectors = np.random.default_rng(0).uniform(-1, 1, size=(3, 29, 20, 2))
    # column reach 5, 1, 8 and 0 rows
    pairs = [("gauss:1.3435", "ema:0.1"), ("box:3", "box:3"), ("gauss:2", "none"), ("none", "ema:0.5")]
    whole = [analysis.temporal_error(m, *pair) for m in (mask, vectors) for pair in pairs]
    row = 4 * 256 * 20                        # one row of every threshold's image
    # scalar bands of 1, 2 and 6 rows (a row of 5 frames takes ~43 KB), with a halo
    # or the whole frame wrapped: every bit the same, rows add in image order
    for scalar in (1, 100_000, 300_000):
        monkeypatch.setattr(temporal_error, "BAND_BYTES", scalar)
        for pair, curve in zip(pairs, whole):
            np.testing.assert_array_equal(analysis.temporal_error(mask, *pair), curve)
    for budget in (row * 59, row * 41, row * 35):   # vector bands of 29 (whole), 4 and 1 rows
        monkeypatch.setattr(temporal_error, "STATE_BUDGET", budget)
        for pair, curve in zip(pairs, whole[len(pairs):]):
            np.testing.assert_array_equal(analysis.temporal_error(vectors, *pair), curve)
    monkeypatch.setattr(temporal_error, "STATE_BUDGET", row * 2)
    q = analysis.quality(vectors)             # not even one row with its halo fits
    assert q["fast_error_last"] is None and q["fast_error"] == [] and q["lf_xy"] is not None


def test_spectra_in_chunks_keep_every_bit(monkeypatch):
    """lf_xy / lf_z go in chunks of slices / rows: any chunk gives the one-pass bits,
    and a float32 mask the bits of its float64 copy (converted chunk by chunk)."""
    scalar = analysis.white_noise((24, 20, 13), seed=6)
    vectors = np.random.default_rng(3).uniform(-1, 1, size=(9, 10, 12, 3))
    single = scalar.astype(np.float32)
    figures = lambda: [f(m) for m in (scalar, vectors, single) for f in (analysis.lf_xy, analysis.lf_z)]  # noqa: E731
    monkeypatch.setattr(analysis, "CHUNK_BYTES", 1 << 40)
    whole = figures()
    assert whole[4:] == [analysis.lf_xy(single.astype(np.float64)), analysis.lf_z(single.astype(np.float64))]
    for chunk in (1, 3000, 20_000, 40_000):       # 2 slices / rows a chunk and more, 13 = 4 + 4 + 5
        monkeypatch.setattr(analysis, "CHUNK_BYTES", chunk)
        assert figures() == whole


def test_values_at_and_beyond_the_thresholds():
    """The kernel's first threshold per value is numpy's searchsorted 'right' (the
    definition's value < threshold), also for values on a threshold, outside [0, 1),
    infinite or NaN (never on)."""
    d, h, w = 3, 6, 9
    mask = analysis.white_noise((w, h, d), seed=4)
    half_spaces = analysis._half_spaces(mask[..., None], analysis.FAST_THRESHOLDS, analysis.ANALYSIS_SEED)
    mask[0, 0, :4] = half_spaces(0)[1][[0, 7, 100, 255]]          # exactly on thresholds
    mask[1, 2, :6] = [-0.5, 1.0, 7.0, np.inf, -np.inf, 0.0]
    mask[2, 3, 1] = np.nan
    mask[2, 4, :3] = np.nextafter(half_spaces(2)[1][[3, 4, 5]], -1)  # just below
    for pair in (("gauss:1.3435", "ema:0.1"), ("box:3", "box:3")):
        got = analysis.temporal_error(mask, *pair)
        np.testing.assert_allclose(got, _direct_error(np.nan_to_num(mask, nan=np.inf), *pair),
                                   rtol=2e-4, atol=1e-7)
    for t in (1, 13, 100):          # threshold counts that are not a multiple of 8 lanes
        np.testing.assert_allclose(analysis.temporal_error(mask, thresholds=t),
                                   _direct_error(mask, thresholds=t), rtol=2e-4, atol=1e-7)


# Previous implementation (commit 1e334a7, gauss 1.3435 + EMA 0.1 hard-wired) on PoCL's
# CPU device: the defaults must still give these numbers to the last bit.
BEFORE = {(24, 20, 6): [0.08336560957753915, 0.07506447839238779, 0.06921323381570775,
                        0.061911911158627, 0.055265113158953015, 0.04952002546366201],
          (7, 5, 3): [0.05015231716083192, 0.04503990741456923, 0.04142486130580682],
          (13, 1, 4): [0.10922673607112449, 0.10061840763733655, 0.08999353816475975,
                       0.084249510784266]}
# Vector half-space directions moved to their own rng stream (stbn.rng.STREAMS) after
# 1e334a7, and frame 0's half-spaces serve every frame since ENGINE_VERSION vc-3 (frame
# 0's figure is unchanged), so the vector curve is pinned from that change on.
BEFORE_VECTORS = [0.07158126184830928, 0.0647386770887733, 0.05978176453213336]


def test_defaults_give_the_numbers_of_before():
    for size, curve in BEFORE.items():
        mask = analysis.white_noise(size, seed=5)
        np.testing.assert_array_equal(analysis.temporal_error(mask), curve)
        np.testing.assert_array_equal(analysis.fast_temporal_error(mask), curve)
    box = np.random.default_rng(1).uniform(-1, 1, size=(3, 10, 14, 2))
    np.testing.assert_array_equal(analysis.temporal_error(box), BEFORE_VECTORS)
    q = analysis.quality(analysis.white_noise((24, 20, 6), seed=5))
    assert q["fast_error"] == BEFORE[(24, 20, 6)] and q["fast_error_last"] == BEFORE[(24, 20, 6)][-1]


def test_spatial_taps_are_the_filter_vocabulary():
    from stbn.kernels.temporal_error import folded_taps
    for text, n in (("gauss:1.3435", 64), ("gauss:1.3435", 5), ("box:9", 7), ("binomial:5", 3),
                    ("none", 1), ("box:255", 2)):
        offsets, weights = folded_taps(filters.parse_xy(text), n)
        folded = np.zeros(n)
        np.add.at(folded, offsets, weights)
        taps = _window(*_split(text))
        r = len(taps) // 2
        expected = np.zeros(n)
        np.add.at(expected, np.arange(-r, r + 1) % n, taps)
        np.testing.assert_allclose(folded, expected, rtol=1e-6, atol=1e-9)
        assert abs(weights.sum() - 1) < 1e-5


SIZES = [(1, 1, 1), (7, 5, 3), (6, 4, 1), (3, 9, 5)]
SPATIAL = ["gauss:1.3435", "box:3", "binomial:5", "none", "box:9", "gauss:4", "binomial:11"]
TEMPORAL = ["ema:0.1", "ema:1", "box:3", "gauss:1", "none", "box:7", "gauss:3"]


@pytest.mark.parametrize("filter_xy", SPATIAL)
def test_every_spatial_filter_matches_the_definition(filter_xy):
    for size in SIZES:
        mask = analysis.white_noise(size, seed=sum(size))
        for filter_z in ("ema:0.1", "box:3"):
            np.testing.assert_allclose(analysis.temporal_error(mask, filter_xy, filter_z),
                                       _direct_error(mask, filter_xy, filter_z),
                                       rtol=2e-4, atol=1e-7, err_msg=f"{size} {filter_xy} {filter_z}")


@pytest.mark.parametrize("filter_z", TEMPORAL)
def test_every_temporal_filter_matches_the_definition(filter_z):
    for size in SIZES + [(5, 4, 9)]:
        mask = analysis.white_noise(size, seed=7 + sum(size))
        for filter_xy in ("gauss:1.3435", "box:5"):
            np.testing.assert_allclose(analysis.temporal_error(mask, filter_xy, filter_z),
                                       _direct_error(mask, filter_xy, filter_z),
                                       rtol=2e-4, atol=1e-7, err_msg=f"{size} {filter_xy} {filter_z}")


def test_vector_half_spaces_are_the_same_in_every_frame():
    # The vector analogue of the scalar figure's fixed threshold levels: one set of
    # half-spaces followed over time, so a still integrand's texels add up under TAA.
    rng = np.random.default_rng(6)
    unit = rng.normal(size=(1, 9, 11, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
    box = rng.uniform(-1, 1, size=(1, 9, 11, 2))
    for frame in (unit, box):
        half_spaces = analysis._half_spaces(np.repeat(frame, 5, axis=0), 256, analysis.ANALYSIS_SEED)
        for z in range(1, 5):
            for a, b in zip(half_spaces(0), half_spaces(z)):
                np.testing.assert_array_equal(a, b)
        # a mask that repeats one frame: the EMA of equal frames is that frame, so the
        # error does not fall over time (it did with half-spaces drawn anew per frame)
        curve = analysis.temporal_error(np.repeat(frame, 6, axis=0))
        np.testing.assert_allclose(curve, curve[0], rtol=1e-5)


def test_vector_masks_under_other_filters_match_the_definition():
    rng = np.random.default_rng(4)
    unit = rng.normal(size=(4, 7, 5, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)      # half-spaces through 0
    box = rng.uniform(-1, 1, size=(3, 5, 7, 2))               # offset half-spaces
    one = rng.uniform(-1, 1, size=(1, 1, 1, 2))
    for v in (unit, box, one):
        for filter_xy, filter_z in (("box:3", "gauss:1"), ("binomial:5", "box:7"),
                                    ("none", "none"), ("gauss:3", "ema:0.5")):
            np.testing.assert_allclose(analysis.temporal_error(v, filter_xy, filter_z),
                                       _direct_error(v, filter_xy, filter_z), rtol=2e-4, atol=1e-7)


def test_filters_as_objects_and_bad_filters():
    mask = analysis.white_noise((7, 5, 3), seed=1)
    np.testing.assert_array_equal(
        analysis.temporal_error(mask, filters.Filter("box", 3), filters.parse_z("gauss:1")),
        analysis.temporal_error(mask, "box:3", "gauss:1.0"))
    for fxy, fz in (("ema:0.1", "ema:0.1"), ("box:4", "ema:0.1"), ("gauss:0", "none"),
                    ("gauss:1", "binomial:3"), ("gauss:1", "ema:1.5"), (None, "ema:0.1"),
                    (filters.Filter("ema", 0.1), "none"), ("gauss:1", filters.Filter("box", 256))):
        with pytest.raises(filters.FilterError):
            analysis.temporal_error(mask, fxy, fz)
    record = analysis.filtered_error(mask, "BOX:3", " gauss:1 ")
    assert (record["filter_xy"], record["filter_z"]) == ("box:3", "gauss:1.0")
    assert record["error_last"] == record["error"][-1] and len(record["error"]) == 3


def test_windows_start_with_the_frames_that_exist():
    """box:5 over time: frame 0 is frame 0 alone, frame 1 the mean of frames 0 and 1."""
    mask = analysis.white_noise((9, 8, 6), seed=3)
    boxed = analysis.temporal_error(mask, "none", "box:5")
    assert boxed[0] == pytest.approx(analysis.temporal_error(mask, "none", "none")[0], rel=1e-6)
    assert boxed[0] == pytest.approx(analysis.temporal_error(mask, "none", "ema:1")[0], rel=1e-6)
    assert boxed[1] == pytest.approx(analysis.temporal_error(mask, "none", "ema:0.5")[1], rel=1e-6)


def test_filtered_bands_give_the_same_curve(monkeypatch):
    from stbn.kernels import temporal_error
    mask = analysis.white_noise((20, 13, 5), seed=2)
    pairs = [("box:3", "gauss:1"), ("binomial:3", "none"), ("gauss:1.3435", "ema:0.1")]
    whole = [analysis.temporal_error(mask, *pair) for pair in pairs]
    monkeypatch.setattr(temporal_error, "BAND_BYTES", 3 * 43_000)    # 3 rows a band
    for curve, pair in zip(whole, pairs):
        np.testing.assert_array_equal(analysis.temporal_error(mask, *pair), curve)
    long = analysis.white_noise((20, 13, 16), seed=2)
    # a row of 16 frames and its halo need ~0.4 MB (the frames' values and their
    # moments per threshold), of 5 frames ~0.13 MB: beyond the budget, no figure
    monkeypatch.setattr(temporal_error, "STATE_BUDGET", 256 << 10)
    with pytest.raises(temporal_error.TooLarge):
        analysis.temporal_error(long, "box:3", "gauss:3")
    assert analysis.filtered_error(long, "box:3", "gauss:3")["error"] == []
    assert analysis.filtered_error(mask, "box:3", "gauss:3")["error"] != []


@pytest.mark.parametrize("size", [(1, 4096, 1), (2, 4096, 1), (1, 2049, 1), (64, 2049, 1),
                                  (1, 3000, 1)])
def test_tall_narrow_frames(size):
    """Used to crash the process (all rows in one PoCL work group overflowed its stack)."""
    mask = analysis.white_noise(size, seed=1)
    curve = analysis.temporal_error(mask)
    if size[0] * size[1] <= 4096:
        np.testing.assert_allclose(curve, _direct_error(mask), rtol=2e-4)
    assert np.all(np.isfinite(curve)) and len(curve) == size[2]
    vectors = np.random.default_rng(0).uniform(-1, 1, size=(size[2], size[1], size[0], 2))
    assert np.all(np.isfinite(analysis.temporal_error(vectors, "box:3", "none")))


@pytest.mark.slow
def test_curves_do_not_depend_on_the_thread_count():
    code = ("import json, numpy as np; from stbn import analysis; "
            "m = analysis.white_noise((21, 17, 6), seed=9); "
            "v = np.random.default_rng(2).uniform(-1, 1, size=(3, 11, 9, 2)); "
            "print(json.dumps([list(analysis.temporal_error(m, 'box:3', 'gauss:1')), "
            "list(analysis.temporal_error(m)), list(analysis.temporal_error(v, 'binomial:3', 'ema:0.2'))]))")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={**os.environ, "POCL_MAX_PTHREAD_COUNT": n}).stdout
            for n in ("1", "2")]
    assert runs[0] == runs[1] and len(runs[0]) > 100


def test_work_beyond_the_limit_gives_no_figure(monkeypatch):
    from stbn.kernels import temporal_error
    mask = analysis.white_noise((16, 16, 8), seed=1)
    fine = analysis.temporal_error(mask, "box:15", "box:7")
    # 256 px * (15 * 15 * (1+2+..+7, then 7 each) taps + 8 * 256) = 2,540,288 for this pair
    monkeypatch.setattr(temporal_error, "WORK_LIMIT", 2_540_288)
    np.testing.assert_array_equal(analysis.temporal_error(mask, "box:15", "box:7"), fine)
    monkeypatch.setattr(temporal_error, "WORK_LIMIT", 2_540_287)
    record = analysis.filtered_error(mask, "box:15", "box:7")
    assert record["error"] == [] and record["error_last"] is None and "operations" in record["no_figure"]
    assert "no_figure" not in analysis.filtered_error(mask, "box:3", "box:7")
