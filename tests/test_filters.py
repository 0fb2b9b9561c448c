"""The filter vocabulary (stbn.filters) and its spec fields."""
import numpy as np
import pytest

from stbn import filters
from stbn.spec import SpecError, normalize, spec_key


@pytest.mark.parametrize("field,text,words", [
    ("filter_xy", "box:4", "odd"), ("filter_xy", "box:0", "odd"), ("filter_xy", "box:3.0", "odd"),
    ("filter_xy", "binomial:256", "odd"), ("filter_xy", "gauss:0", "SIGMA in (0, 64]"),
    ("filter_xy", "gauss:1e400", "SIGMA"), ("filter_xy", "gauss:-1", "SIGMA"),
    ("filter_xy", "ema:0.1", "gauss:SIGMA"), ("filter_xy", "gauss", "gauss:SIGMA"),
    ("filter_xy", 5, "gauss:SIGMA"), ("filter_xy", "gauss:1\x00", "gauss:SIGMA"),
    ("filter_z", "ema:0", "ALPHA in (0, 1]"), ("filter_z", "ema:1.5", "ALPHA"),
    ("filter_z", "ema:nan", "ALPHA"), ("filter_z", "binomial:3", "ema:ALPHA"),
    ("filter_z", "none:1", "ema:ALPHA"), ("combine", "separate:2", "W in [0, 1]"),
    ("combine", "sum", "product or separate"),
])
def test_bad_filters_name_the_field_and_range(field, text, words):
    raw = {"filter_xy": "gauss:1.3435", field: text}
    with pytest.raises(SpecError) as e:
        normalize(raw)
    assert str(e.value).startswith(f"{field}: ") and words in str(e.value)
    assert "\n" not in str(e.value)


def test_canonical_texts_give_one_key():
    a = normalize({"filter_xy": "Gauss:1.34350", "filter_z": "ema:0.10", "combine": "separate:-0.0"})
    b = normalize({"filter_xy": "gauss:1.3435", "filter_z": "ema:0.1", "combine": "separate:0"})
    assert a == b and a["combine"] == "separate:0.0" and spec_key(a) == spec_key(b)
    assert normalize({})["filter_xy"] == "none" and normalize({})["combine"] == "product"
    with pytest.raises(SpecError, match="^combine: applies only"):
        normalize({"combine": "separate:0.5"})


def _numeric_autocorrelation(taps, n):
    folded = np.zeros(n)
    r = len(taps) // 2
    np.add.at(folded, (np.arange(len(taps)) - r) % n, taps)
    return np.real(np.fft.ifft(np.abs(np.fft.fft(folded)) ** 2))


@pytest.mark.parametrize("text,n", [("gauss:1.3435", 128), ("gauss:5", 7), ("box:3", 64),
                                    ("box:9", 4), ("binomial:5", 1), ("binomial:255", 300),
                                    ("none", 5)])
def test_autocorrelation_is_the_filter_against_itself_wrapped(text, n):
    f = filters.parse_xy(text)
    taps = np.array([float(t) for t in f.taps()])
    assert abs(taps.sum() - 1) < 1e-12
    got = np.array([float(v) for v in f.autocorrelation(n)])
    assert np.allclose(got, _numeric_autocorrelation(taps, n), atol=1e-12)
    assert np.allclose(got[1:], got[1:][::-1])          # symmetric on the ring


@pytest.mark.parametrize("alpha,n", [(0.1, 64), (0.5, 1), (0.3, 3), (1.0, 8)])
def test_ema_autocorrelation_is_its_steady_state_wrapped(alpha, n):
    k = np.arange(4000)
    h = alpha * (1 - alpha) ** k                     # causal weights, long enough
    folded = np.zeros(n)
    np.add.at(folded, k % n, h)
    want = np.real(np.fft.ifft(np.abs(np.fft.fft(folded)) ** 2))
    got = np.array([float(v) for v in filters.parse_z(f"ema:{alpha}").autocorrelation(n)])
    assert np.allclose(got, want, atol=1e-12)


def test_binomial_and_causal_windows():
    assert [float(t) for t in filters.parse_xy("binomial:3").taps()] == [0.25, 0.5, 0.25]
    assert filters.parse_xy("binomial:1").taps() == [1]
    assert len(filters.parse_z("gauss:1").causal_weights()) == 9


# Tiny valid widths (issue 21): the weights stay defined where Decimal's precision or
# range would run out.
@pytest.mark.parametrize("alpha", [1e-17, 1e-41, 1e-300, 5e-324])
def test_tiny_ema_autocorrelation_is_the_flat_limit(alpha):
    # 1 - alpha must not round to 1 (40 digits): the limit of a very long EMA wrapped on
    # the ring is the mean of all frames, R = 1 / n everywhere.
    got = np.array([float(v) for v in filters.parse_z(f"ema:{alpha!r}").autocorrelation(16)])
    assert np.isfinite(got).all() and np.allclose(got, 1 / 16, rtol=1e-12, atol=0)


@pytest.mark.parametrize("sigma", ["0.0004", "1e-300", "5e-324"])
def test_tiny_temporal_gauss_renormalises_what_exists(sigma):
    # exp(-1 / 2 sigma^2) is below Decimal's range: the early frames' weights were 0 / 0.
    f = filters.parse_z(f"gauss:{sigma}")
    assert [float(v) for v in f.causal_weights(1)] == [1.0]
    assert [float(v) for v in f.causal_weights(3)] == [0.0, 1.0, 0.0]


def test_causal_weights_of_a_prefix_are_the_taps_renormalised():
    f = filters.parse_z("gauss:2")
    taps = [float(v) for v in f.causal_weights()]
    for count in (1, 3, 9, 17):
        want = np.array(taps[:count]) / sum(taps[:count])
        assert np.allclose([float(v) for v in f.causal_weights(count)], want, rtol=1e-14)


def test_temporal_box_takes_any_width():
    # Causal: the last N frames (box:8 is TAA over 8 frames); a spatial box stays odd.
    assert [float(v) for v in filters.parse_z("box:8").causal_weights()] == [0.125] * 8
    for text in ("box:0", "box:256", "box:8.0", "box:-8"):
        with pytest.raises(filters.FilterError, match=r"box:N needs N in \[1, 255\]"):
            filters.parse_z(text)
    with pytest.raises(filters.FilterError, match="odd"):
        filters.parse_xy("box:8")
