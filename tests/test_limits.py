"""Stiff and extreme specs: degenerate or endless specs are refused with the field the
user typed, and the CLI says what it does."""
import json
import re

import numpy as np
import pytest

from stbn import analysis, masks
from stbn.client import cli, common
from stbn.generate import generate
from stbn.rng import uniform
from stbn.kinds import MAX_SECONDS, estimated_seconds
from stbn.spec import SpecError, normalize, request


@pytest.mark.parametrize("raw,field,allowed", [
    ({"sigma": 0.05}, "sigma", "[0.7, 6]"),
    ({"sigma": 0.2}, "sigma", "[0.7, 6]"),
    ({"sigma": 0.5, "density": 1e-6}, "sigma", "[0.7, 6]"),     # lf_xy 0.058: worse than white
    ({"sigma": 40, "size": [64, 64, 1]}, "sigma", "[0.7, 6]"),
    ({"sigma_xy": 0.1}, "sigma_xy", "[0.7, 6]"),
    ({"sigma_z": 64}, "sigma_z", "[0.7, 6]"),
    ({"sigma": 1.9, "sigma_z": 0.3}, "sigma_z", "[0.7, 6]"),
    ({"kind": "vector", "sigma_i": 0.05}, "sigma_i", "[1, 8.4]"),
    ({"kind": "unitvec", "sigma_i": 64, "size": [256, 256, 1]}, "sigma_i", "[1, 8.4]"),
])
def test_degenerate_sigmas_are_refused_under_the_typed_name(raw, field, allowed):
    with pytest.raises(SpecError) as e:
        normalize(raw)
    assert e.value.field == field and allowed in str(e.value), str(e.value)


def test_cli_names_sigma_when_sigma_was_typed(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["generate", "scalar", "--sigma", "0.05", "-q", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("stbn: error: --sigma: must be in [0.7, 6]") and len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("sigma,density", [(0.7, 0.1), (0.7, 1e-6), (6.0, 0.1), (6.0, 1e-6)])
def test_boundary_sigmas_beat_white_noise(tmp_path, sigma, density):
    # Measured (64x64x16): sigma 0.7 lf_xy 0.0004 lf_z 0.013 (density 1e-6: 0.0012 /
    # 0.011), sigma 6 lf_xy 0.0107 lf_z 0.0028; white noise lf_xy 0.049 lf_z 0.130. At
    # sigma 0.5 and density 1e-6 lf_xy was 0.058, worse than white: 0.5 is refused.
    rec = generate(*request({"size": [64, 64, 16], "sigma": sigma, "density": density, "format": "npy"}),
                   tmp_path / "m")
    white = uniform(5, 77, 64 * 64 * 16).reshape(16, 64, 64)
    q = rec["quality"]
    assert q["lf_xy"] < analysis.lf_xy(white) / 3 and q["lf_z"] < analysis.lf_z(white) / 3, q


@pytest.mark.slow
@pytest.mark.parametrize("sigma_i", [1.0, pytest.param(8.4, marks=pytest.mark.slow)])
def test_boundary_sigma_i_beats_white_noise(tmp_path, sigma_i):
    # Measured (unitvec --dim 2, 32x32x16, curve start, 4000 steps): sigma_i 1.0 lf_xy
    # 0.0017 lf_z 0.0095, 8.4: 0.0131 / 0.0112; white 0.045 / 0.132 (0.05: 0.82 / 0.13).
    rec = generate(*request({"kind": "unitvec", "dim": 2, "size": [32, 32, 16], "sigma_i": sigma_i,
                    "iterations": 200, "format": "npy"}), tmp_path / "m")
    q = rec["quality"]
    assert q["lf_xy"] < 0.045 / 2 and q["lf_z"] < 0.132 / 2, q


def test_specs_that_would_take_hours_are_refused():
    huge = {"kind": "unitvec", "size": [4096, 4096, 2], "sigma_i": 8}
    with pytest.raises(SpecError) as e:
        normalize(huge)
    assert e.value.field == "iterations" and re.search(r"about \d+ min on a 2-core CPU \(at most 20 min\)", str(e.value))
    with pytest.raises(SpecError):                 # a budget does not bound the window of
        normalize({**huge, "time_budget": 600})    # steps after it (about 15 min here)
    long = {"kind": "unitvec", "size": [1024, 1024, 16], "iterations": 10**6}
    with pytest.raises(SpecError):
        normalize(long)
    normalize({**long, "time_budget": 60})         # bounded by the budget instead
    normalize({"kind": "unitvec", "size": [128, 128, 64]})      # the defaults pass
    # The slowest scalar spec within the limits stays below the bound (about 6 min).
    worst = normalize({"size": [16384, 2048, 1], "sigma": 6, "format": "png16"})
    assert 60 < estimated_seconds(worst) < MAX_SECONDS
    assert estimated_seconds(normalize({"size": [512, 512, 128]})) < 300     # 173 s measured


def test_progress_lines_when_stderr_is_not_a_terminal(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(common, "PROGRESS_SECONDS", 0.0)
    assert cli.main(["generate", "scalar", "--size", "24x20x4", "-o", str(tmp_path / "o")]) == 0
    lines = capsys.readouterr().err.splitlines()
    assert any(re.fullmatch(r"stbn: voids \d+/\d+ \(\d+%\)", line) for line in lines), lines
    assert "\r" not in "".join(lines)                 # no bar drawn into a log


def test_wrote_line_counts_the_analysis_too(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["generate", "unitvec", "--size", "32x32x8", "--iterations", "50", "-q",
                     "-o", str(out)]) == 0
    shown = float(re.search(r"in ([0-9.]+) s", capsys.readouterr().err).group(1))
    t = json.loads((out / "mask.json").read_text())["timings"]
    assert abs(shown - (t["engine_wall"] + t["analysis"] + t["writing"])) <= 0.006, (shown, t)


def test_png8_levels_hold_floor_or_ceil_of_the_share(tmp_path):
    # 24x20 = 480 pixels over 256 levels: 1 or 2 pixels each (not "the same number").
    generate(*request({"size": [24, 20, 2], "format": "png8"}), tmp_path / "p")
    for frame in masks.load_mask(tmp_path / "p"):
        counts = np.bincount(np.rint(frame.ravel() * 256).astype(int), minlength=256)
        assert set(counts) == {1, 2}


def test_analyze_computes_the_figures_once(tmp_path, capsys, monkeypatch):
    generate(*request({"kind": "unitvec", "dim": 2, "size": [16, 16, 4], "iterations": 10,
              "format": "png16"}), tmp_path / "v")
    calls = []
    quality = analysis.quality
    monkeypatch.setattr(analysis, "quality", lambda m: calls.append(m.shape) or quality(m))
    assert cli.main(["analyze", str(tmp_path / "v"), "--json"]) == 0
    assert calls == [(4, 16, 16, 2)] * 2          # the mask, then white noise beside it
    assert json.loads(capsys.readouterr().out)["shape"] == [4, 16, 16, 2]
