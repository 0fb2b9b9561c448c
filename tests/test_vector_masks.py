"""Vector kinds end to end: kept distributions, encodings, bad input, edge sizes."""
import json
import math

import numpy as np
import pytest
from conftest import write_exr

from stbn import distributions
from stbn.client.cli import main
from stbn.generate import generate
from stbn.masks import load_mask
from stbn.spec import SpecError, normalize, request


def _make(tmp_path, name, **spec):
    spec.setdefault("iterations", 40)
    record = generate(*request(spec), tmp_path / name)
    return tmp_path / name, record


def _ks_p(sample, cdf):
    """Kolmogorov-Smirnov p-value (asymptotic series) of a sample against a CDF."""
    x = np.sort(sample)
    n = len(x)
    f = cdf(x)
    d = max((np.arange(1, n + 1) / n - f).max(), (f - np.arange(n) / n).max())
    lam = (math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)) * d
    return min(1.0, 2 * sum((-1) ** (k - 1) * math.exp(-2 * k * k * lam * lam) for k in range(1, 101)))


def _chi2_sf_even(x, df):
    """Survival function of chi-square with an even number of degrees of freedom."""
    m = df // 2
    return math.exp(-x / 2) * sum((x / 2) ** i / math.factorial(i) for i in range(m))


def test_ks_helper_rejects_a_wrong_distribution():
    z = distributions.stratified(0, 0, 4096, 1)[:, 0]          # uniform, not F = t^2
    assert _ks_p(z, lambda t: t) > 0.5 and _ks_p(z, lambda t: t * t) < 1e-6


@pytest.mark.slow
def test_cosine_z_follows_pdf_z(tmp_path):
    out, _ = _make(tmp_path, "cos", kind="cosine", size=[64, 64, 16], format="npy", iterations=8)
    v = np.load(out / "mask.npy")
    assert v.shape == (16, 64, 64, 3) and v.dtype == np.float32
    # pdf = z / pi per steradian means P(Z <= t) = t^2.
    assert _ks_p(v[..., 2].ravel().astype(np.float64), lambda t: t * t) > 0.01
    assert np.abs(np.linalg.norm(v.astype(np.float64), axis=-1) - 1).max() < 1e-6


def test_frames_keep_their_drawn_values(tmp_path):
    spec = normalize({"kind": "vector", "dim": 3, "range": "signed", "size": [12, 10, 3],
                      "format": "npy", "iterations": 200})
    out, rec = _make(tmp_path, "v", **spec)
    assert rec["engine"]["swaps"] > 0
    v = np.load(out / "mask.npy").reshape(3, 120, 3)
    drawn = distributions.draw(spec).values.astype(np.float32)
    for z in range(3):
        assert (np.sort(v[z], axis=0) == np.sort(drawn[z], axis=0)).all()
    white = distributions.white(spec)[0].astype(np.float32).reshape(3, 120, 3)
    assert not (white == v).all()                  # it did move values


def test_frames_are_stratified():
    t = distributions.stratified(3, 0, 1000, 1)[:, 0]
    assert (np.sort(np.floor(t * 1000)) == np.arange(1000)).all()
    p = distributions.stratified(3, 1, 1024, 2)
    counts = np.histogram2d(p[:, 0], p[:, 1], bins=8, range=[[0, 1], [0, 1]])[0]
    assert counts.min() >= 12 and counts.max() <= 20      # i.i.d. would spread 16 +- 4 * 2


@pytest.mark.parametrize("fmt", ["exr-float", "npy"])
def test_unit_vectors_have_length_one(tmp_path, fmt):
    for dim in (2, 3):
        out, _ = _make(tmp_path, f"u{dim}{fmt}", kind="unitvec", dim=dim, size=[16, 8, 3], format=fmt)
        v = load_mask(out)
        comps = v[..., :dim]
        assert np.abs(np.linalg.norm(comps, axis=-1) - 1).max() < 1e-6
        if dim == 2:        # true circle directions, not just (+-1, +-1)
            angles = np.arctan2(comps[..., 1], comps[..., 0])
            assert len(np.unique(np.round(angles, 4))) > 300


def test_unitvec1_is_balanced_signs(tmp_path):
    out, _ = _make(tmp_path, "u1", kind="unitvec", dim=1, size=[9, 7, 2], format="npy")
    v = np.load(out / "mask.npy")
    assert set(np.unique(v)) == {-1.0, 1.0}
    assert abs(int((v[0] > 0).sum()) - 31.5) <= 0.5


def test_png_encoding_signed_components_and_pdf_alpha(tmp_path):
    out, rec = _make(tmp_path, "c8", kind="cosine", size=[16, 16, 2], format="png8")
    raw = load_mask(out)                                      # floor(v * 256) / 256
    assert raw.shape == (2, 16, 16, 4)
    z = raw[..., 2] * 2 - 1
    assert np.abs(raw[..., 3] - z).max() < 2.5 / 256          # alpha = pdf / max = z
    assert "component * 0.5 + 0.5" in rec["encoding"]
    out, _ = _make(tmp_path, "h16", kind="hemisphere", size=[8, 8, 2], format="png16")
    assert (load_mask(out)[..., 3] == 65535 / 65536).all()    # constant pdf: alpha 1
    out, _ = _make(tmp_path, "hx", kind="hemisphere", size=[8, 8, 2], format="exr-float")
    assert np.allclose(load_mask(out)[..., 3], 1 / (2 * np.pi))  # raw pdf in EXR
    out, _ = _make(tmp_path, "v4", kind="vector", dim=4, size=[8, 8, 2], format="png16")
    v = load_mask(out)
    assert v.shape == (2, 8, 8, 4) and v.min() >= 0 and v.max() < 1


def test_analyze_decodes_vector_images(tmp_path, capsys):
    out, rec = _make(tmp_path, "a", kind="vector", dim=2, range="signed", size=[16, 16, 4],
                     format="png16")
    assert main(["analyze", str(out), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["shape"] == [4, 16, 16, 2]
    assert abs(shown["quality"]["lf_xy"] - rec["quality"]["lf_xy"]) < 1e-3


def test_envmap_density_follows_luminance(tmp_path):
    hm, wm = 12, 24
    rows, cols = np.meshgrid(np.arange(hm), np.arange(wm), indexing="ij")
    lum = 0.2 + (cols >= 16) * 3.0 + (rows < 4) * 1.5     # bright band and bright top
    write_exr(tmp_path / "env.exr", np.repeat(lum[..., None], 3, axis=2))
    out, rec = _make(tmp_path, "e", kind="envmap", image=str(tmp_path / "env.exr"),
                     size=[32, 32, 4], format="npy")
    assert len(rec["spec"]["image_sha256"]) == 64
    dirs = np.load(out / "mask.npy").reshape(-1, 3).astype(np.float64)
    env = distributions.load_envmap(str(tmp_path / "env.exr"))
    row, col = env.direction_cell(dirs)
    # Coarse 3 x 3 grid of env map cells; expected share = sum of L * solid angle.
    band = env.cos_edges[:-1] - env.cos_edges[1:]
    weight = lum * band[:, None]
    cell = lambda r, c: (r * 3 // hm) * 3 + (c * 3 // wm)  # noqa: E731
    expected = np.bincount(cell(rows, cols).ravel(), weights=weight.ravel(), minlength=9)
    expected = expected / expected.sum() * len(dirs)
    observed = np.bincount(cell(row, col), minlength=9)
    chi2 = float(((observed - expected) ** 2 / expected).sum())
    assert _chi2_sf_even(chi2, 8) > 0.01
    # and a map it does not follow is rejected: uniform solid angle
    flat = np.bincount(cell(rows, cols).ravel(), weights=(band[:, None] * np.ones_like(lum)).ravel(), minlength=9)
    flat = flat / flat.sum() * len(dirs)
    assert _chi2_sf_even(float(((observed - flat) ** 2 / flat).sum()), 8) < 1e-6


def _bad_env(tmp_path, name, pixels=None, text=None):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    elif pixels is not None:
        write_exr(path, pixels)
    return str(path)


@pytest.mark.parametrize("case", ["dim5", "unitdim4", "dim0", "missing", "unreadable", "nan",
                                  "negative", "zero", "noimage"])
def test_bad_input_exit_2_one_line_nothing_written(tmp_path, capsys, case):
    ones = np.ones((4, 8, 3))
    argv = {
        "dim5": ["vector", "--dim", "5"],
        "unitdim4": ["unitvec", "--dim", "4"],
        "dim0": ["vector", "--dim", "0"],
        "missing": ["envmap", "--image", str(tmp_path / "nope.exr")],
        "unreadable": ["envmap", "--image", _bad_env(tmp_path, "bad.exr", text="not an image")],
        "nan": ["envmap", "--image", _bad_env(tmp_path, "nan.exr", np.where(np.eye(4, 8)[..., None] > 0, np.nan, ones))],
        "negative": ["envmap", "--image", _bad_env(tmp_path, "neg.exr", -ones)],
        "zero": ["envmap", "--image", _bad_env(tmp_path, "zero.exr", 0 * ones)],
        "noimage": ["envmap"],
    }[case]
    field = "image" if argv[0] == "envmap" else "dim"
    out = tmp_path / "out"
    assert main(["generate", *argv, "--size", "8x8x2", "-q", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{field}:" in err, err
    assert not out.exists()


@pytest.mark.parametrize("size", [[1, 1, 1], [1, 7, 3], [7, 1, 2], [5, 3, 1], [7, 5, 3]])
def test_edge_sizes(tmp_path, size):
    out, rec = _make(tmp_path, "edge", kind="unitvec", dim=3, size=size, format="npy")
    v = np.load(out / "mask.npy")
    assert v.shape == (size[2], size[1], size[0], 3)
    assert np.abs(np.linalg.norm(v, axis=-1) - 1).max() < 1e-6


def test_time_budget_is_recorded(tmp_path):
    _, rec = _make(tmp_path, "tb", kind="hemisphere", size=[32, 32, 8], format="npy",
                   iterations=10**6, time_budget=0.3)
    e = rec["engine"]
    assert e["stopped"] in ("time_budget", "converged") and 0 < e["steps"] < 10**6
    assert rec["spec"]["iterations"] == 10**6 and rec["spec"]["time_budget"] == 0.3


@pytest.mark.slow
def test_cosine_energy_defaults_bring_its_z_column_down():
    """cosine's own value term (kinds.COSINE_ENERGY) against the other kinds' default, at
    equal steps: the temporal low frequencies (lf_z) fall; the other kinds keep sigma_s 1
    and exponent auto; explicit values still win."""
    from stbn import analysis
    from stbn.engines import vector_engine
    kinds = ("cosine", "unitvec", "hemisphere")
    assert [request({"kind": k})[0]["sigma_s"] for k in kinds] == [3.0, 1.0, 1.0]
    assert request({"kind": "cosine", "exponent": "auto"})[0]["exponent"] == "auto"
    lf = {}
    for name, energy in (("cosine", {}), ("old", {"sigma_s": 1.0, "exponent": "auto"})):
        spec, _ = request({"kind": "cosine", "size": [32, 32, 16], "iterations": 600, **energy})
        lf[name] = analysis.lf_z(vector_engine(spec)["values"])
    assert lf["cosine"] < 0.75 * lf["old"]


@pytest.mark.slow
def test_unitvec_energy_defaults_widen_the_gaussian_over_the_same_taps():
    """unitvec's own position term (kinds.UNITVEC_ENERGY): sigma_i 2.1 cut at 4% keeps
    exactly the offsets of sigma_i 1.9 cut at 2% (a step costs the same), with flatter
    weights, and the FAST error at equal steps is lower; other kinds keep 1.9, no cut."""
    from stbn import analysis
    from stbn.engines import vector_engine
    from stbn.kernels.swap_optimizer_reference import position_taps
    old, new = position_taps((128, 128, 64), 1.9), position_taps((128, 128, 64), 2.1, tail=0.04)
    assert sorted(zip(*old[:3])) == sorted(zip(*new[:3]))
    assert new[3].min() / new[3].max() > old[3].min() / old[3].max()
    cuts = [request({"kind": k})[0].get("tap_cut") for k in ("unitvec", "vector", "cosine")]
    assert cuts == [0.04, None, None]
    fast = {}
    for name, energy in (("unitvec", {}), ("old", {"sigma_i": 1.9, "tap_cut": 0.02})):
        spec, _ = request({"kind": "unitvec", "dim": 3, "size": [32, 32, 16], "iterations": 600,
                           **energy})
        fast[name] = analysis.fast_temporal_error(vector_engine(spec)["values"])[-1]
    assert fast["unitvec"] < fast["old"]
    for bad in (0, -0.0, 0.6, float("nan"), "x", True):     # no taps, or not a share
        with pytest.raises(SpecError, match=r"^tap_cut: must be (in \(0, 0.5\]|a number)"):
            normalize({"kind": "vector", "tap_cut": bad})


def test_timings_split_the_engine_time():
    # draw, start (the curve start alone), set-up and swaps are disjoint parts of the
    # engine's time (bench/vector.py adds them up against the 60 s target).
    import time
    from stbn.engines import vector_engine
    t0 = time.perf_counter()
    t = vector_engine(normalize({"kind": "unitvec", "dim": 3, "size": [16, 16, 16],
                                 "iterations": 256}))["timings"]
    wall = time.perf_counter() - t0
    assert t["optimise"] > 0 and t["draw"] + t["start"] + t["setup"] + t["optimise"] <= wall
