"""`stbn analyze` with the user's filters, bad filter flags and tall frames."""
import json

import numpy as np
import pytest

from stbn import analysis


@pytest.fixture
def white(tmp_path):
    path = tmp_path / "white.npy"
    np.save(path, analysis.white_noise((12, 10, 5), seed=4))
    return path


@pytest.mark.slow
def test_analyze_under_the_users_filters(white, cli):
    r = cli("analyze", white, "--filter-xy", "box:3", "--filter-z", "gauss:1", "--json")
    assert r.returncode == 0, r.stderr
    record = json.loads(r.stdout)
    mask = np.load(white)
    f = record["filtered_error"]
    assert (f["filter_xy"], f["filter_z"]) == ("box:3", "gauss:1.0")
    np.testing.assert_allclose(f["error"], analysis.temporal_error(mask, "box:3", "gauss:1"), rtol=1e-12)
    assert f["error_last"] == f["error"][-1]
    # the usual figures stay those of FAST's filters
    np.testing.assert_allclose(record["quality"]["fast_error"], analysis.temporal_error(mask), rtol=1e-12)
    text = cli("analyze", white, "--filter-z", "none").stdout
    assert "gauss:1.3435 + ema:0.1" in text and "gauss:1.3435 + none" in text
    assert "\n  error_last" in text
    plain = cli("analyze", white)
    assert plain.returncode == 0 and "\n  error_last" not in plain.stdout
    assert "filtered_error" not in json.loads(cli("analyze", white, "--json").stdout)


@pytest.mark.parametrize("flag, value", [("--filter-xy", "ema:0.1"), ("--filter-xy", "box:4"),
                                         ("--filter-xy", "gauss:nan"), ("--filter-z", "binomial:3"),
                                         ("--filter-z", "ema:0"), ("--filter-z", "box:"),
                                         ("--filter-z", "\u0065ma:2"), ("--filter-xy", "")])
def test_bad_filter_flags(white, cli, flag, value):
    r = cli("analyze", white, flag, value)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"stbn: error: {flag}: "), r.stderr


def test_analyze_a_tall_narrow_npy(tmp_path, cli):
    """A (1, 2049, 1) mask used to crash the process with exit code 139."""
    path = tmp_path / "tall.npy"
    mask = analysis.white_noise((1, 2049, 1), seed=2)
    np.save(path, mask)
    r = cli("analyze", path, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["quality"]["fast_error_last"] == pytest.approx(
        analysis.temporal_error(mask)[-1], rel=1e-12)


@pytest.mark.slow
def test_an_adapted_mask_is_scored_under_its_own_filters(tmp_path, cli):
    """Without flags, a mask whose mask.json names the filters it was adapted to also
    gets the curve under those; flags take precedence."""
    folder = tmp_path / "adapted"
    folder.mkdir()
    mask = analysis.white_noise((9, 7, 4), seed=8)
    np.save(folder / "mask.npy", mask)
    spec = {"kind": "scalar", "size": [9, 7, 4], "filter_xy": "box:3", "filter_z": "none"}
    (folder / "mask.json").write_text(json.dumps({"spec": spec, "key": "k", "timings": {}}))
    f = json.loads(cli("analyze", folder, "--json").stdout)["filtered_error"]
    assert (f["filter_xy"], f["filter_z"]) == ("box:3", "none")
    np.testing.assert_allclose(f["error"], analysis.temporal_error(mask, "box:3", "none"), rtol=1e-12)
    f = json.loads(cli("analyze", folder, "--json", "--filter-z", "box:3").stdout)["filtered_error"]
    assert (f["filter_xy"], f["filter_z"]) == ("gauss:1.3435", "box:3")
    f = json.loads(cli("analyze", folder, "--json", "--filter-xy", "none", "--filter-z", "none")
                   .stdout)["filtered_error"]
    assert (f["filter_xy"], f["filter_z"]) == ("none", "none")
    spec["filter_z"] = "ema:7"                  # a hand-edited record: one line, exit 2
    (folder / "mask.json").write_text(json.dumps({"spec": spec}))
    r = cli("analyze", folder)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "ALPHA" in r.stderr


def test_a_vector_mask_is_analysed_once_and_under_the_flags(tmp_path, capsys, monkeypatch):
    """Vector outputs are decoded first and their figures computed once (they used to
    be computed twice: on the raw pixels, then again on the decoded vectors)."""
    from stbn.client.cli import main
    from stbn.generate import generate
    from stbn.spec import request
    out = tmp_path / "v"
    generate(*request({"kind": "unitvec", "dim": 3, "size": [8, 6, 3], "iterations": 10, "format": "png16"}), out)
    calls = []
    real = analysis.quality
    monkeypatch.setattr(analysis, "quality", lambda m: calls.append(m.shape) or real(m))
    assert main(["analyze", str(out), "--json", "--filter-xy", "binomial:3", "--filter-z", "box:3"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert calls == [(3, 6, 8, 3)] * 2 and shown["shape"] == [3, 6, 8, 3]   # the mask, then white
    f = shown["filtered_error"]
    assert (f["filter_xy"], f["filter_z"]) == ("binomial:3", "box:3") and len(f["error"]) == 3


@pytest.mark.parametrize("spec", [{"kind": "scalar", "size": [2, 4096, 1]},
                                  {"kind": "vector", "dim": 1, "size": [1, 4096, 1], "iterations": 5},
                                  {"kind": "unitvec", "dim": 1, "size": [1, 3000, 1], "iterations": 5}])
def test_tall_narrow_masks_generate_with_their_figures(tmp_path, spec):
    """These crashed in the temporal error step (exit 139) after generation."""
    from stbn.generate import generate
    from stbn.spec import request
    record = generate(*request({**spec, "format": "npy"}), tmp_path / "m")
    assert record["quality"]["fast_error_last"] is not None
