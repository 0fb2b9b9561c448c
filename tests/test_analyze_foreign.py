"""`stbn analyze` and `stbn points` on masks that stbn did not make (stbn.foreign):
values that would make the figures lie are refused or scaled, with a note; white
noise's figures beside every figure; n/a for undefined figures everywhere."""
import json

import numpy as np
import pytest

from stbn import analysis
from stbn.client import cli
from conftest import write_exr


def run(capsys, *args):
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def analyze_json(capsys, *args):
    code, out, err = run(capsys, "analyze", *args, "--json")
    assert code == 0, err
    return json.loads(out)


def one_error(code, out, err, start):
    """Exit 2, nothing on stdout, one line on stderr that starts with `start`."""
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1, err
    assert lines[0].startswith(f"stbn: error: {start}"), lines[0]
    return lines[0]


@pytest.fixture
def noise():
    return analysis.white_noise((16, 16, 8), seed=3)        # (8, 16, 16) in [0, 1)


def same(q, want):
    """The same figures up to the last bits (FFTs of copies may differ in those)."""
    assert set(q) == set(want)
    for k in q:
        assert np.asarray(q[k], dtype=float) == pytest.approx(np.asarray(want[k], dtype=float), rel=1e-12, nan_ok=True), k


def ranks_of(mask):
    d = len(mask)
    return np.argsort(np.argsort(mask.reshape(d, -1), axis=1), axis=1).reshape(mask.shape)


@pytest.mark.parametrize("where", [(3, 1, 1), (5, 0, 2), (7, 15, 15)])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_refused_naming_the_frames(tmp_path, capsys, noise, where, bad):
    noise[where] = bad
    noise[1, 2, 3] = np.nan
    np.save(tmp_path / "m.npy", noise.astype(np.float32))
    for command in (["analyze"], ["points", "--fraction", "0.1"]):
        line = one_error(*run(capsys, *command[:1], tmp_path / "m.npy", *command[1:]),
                         f"path: {tmp_path / 'm.npy'}: 2 values are not finite")
        assert f"frame(s) 1, {where[0]} of 8" in line


def test_an_exr_frame_with_a_nan_is_refused(tmp_path, capsys, noise):
    for z, frame in enumerate(noise[:4]):
        pixels = np.repeat(frame[..., None], 3, axis=2)
        if z == 2:
            pixels[4, 4] = np.nan
        write_exr(tmp_path / f"mask_{z:04d}.exr", pixels)
    line = one_error(*run(capsys, "analyze", tmp_path), "path: ")
    assert "not finite" in line and "frame(s) 2 of 4" in line


def test_integer_ranks_and_levels_are_scaled_and_said(tmp_path, capsys, noise):
    want = analyze_json(capsys, _save(tmp_path / "f.npy", (ranks_of(noise) / 256).astype(np.float32)))
    for name, values, note in [
            ("i32", ranks_of(noise).astype(np.int32), "per-frame ranks: divided by their count 256"),
            ("f255", ranks_of(noise).astype(np.float64), "per-frame ranks"),
            ("vol", np.argsort(np.argsort(noise.ravel())).reshape(noise.shape), "volume ranks")]:
        record = analyze_json(capsys, _save(tmp_path / f"{name}.npy", values))
        assert any(note in n for n in record["notes"]), record["notes"]
        if name != "vol":
            same(record["quality"], want["quality"])
    levels = np.floor(noise * 256).astype(np.uint8)[:, :, :15]        # 240 pixels: not ranks
    record = analyze_json(capsys, _save(tmp_path / "u8.npy", levels))
    assert record["notes"] == ["read integer values 0..255 as 8-bit levels: divided by 2^8"]
    same(record["quality"], analyze_json(capsys, _save(tmp_path / "l.npy", levels / 256.0))["quality"])
    levels16 = np.floor(noise * 65536).astype(np.uint16)
    record = analyze_json(capsys, _save(tmp_path / "u16.npy", levels16))
    assert "16-bit levels: divided by 2^16" in record["notes"][0]
    # a float mask in [0, 1] is read as it is: no note
    assert "notes" not in analyze_json(capsys, _save(tmp_path / "n.npy", noise))


@pytest.mark.parametrize("values, what", [
    (lambda m: m * 3.5, "outside [0, 1] and not whole numbers"),
    (lambda m: m - 0.5, "outside [0, 1] and not whole numbers"),
    (lambda m: ranks_of(m).astype(np.int64) - 3, "negative values"),
    (lambda m: ranks_of(m).astype(np.int64) * 1000, "neither ranks"),
])
def test_values_that_cannot_be_scaled_are_refused(tmp_path, capsys, noise, values, what):
    path = _save(tmp_path / "m.npy", values(noise))
    assert what in one_error(*run(capsys, "analyze", path), f"path: {path}: ")


def test_constant_masks_are_refused_and_constant_parts_left_out(tmp_path, capsys, noise):
    for value in (0.5, 0, 7):
        path = _save(tmp_path / "c.npy", np.full((4, 8, 8), value))
        assert "constant mask" in one_error(*run(capsys, "analyze", path), f"path: {path}: ")
        one_error(*run(capsys, "points", path, "--fraction", "0.5"), "path: ")
    # constant B and A (the SDK's Float2 images): the figures of the two real channels
    two = np.stack([noise, noise[::-1]], axis=-1)
    want = analyze_json(capsys, _save(tmp_path / "two.npy", two))
    four = np.concatenate([two, np.zeros_like(two[..., :1]), np.ones_like(two[..., :1])], axis=-1)
    record = analyze_json(capsys, _save(tmp_path / "four.npy", four))
    assert "channel(s) 2, 3 constant: left out" in record["notes"]
    same(record["quality"], want["quality"]) and record["shape"] == [8, 16, 16, 2]
    # grey + alpha: a scalar mask
    grey = analyze_json(capsys, _save(tmp_path / "ga.npy", np.stack([noise, noise * 0 + 1], -1)))
    assert grey["shape"] == [8, 16, 16]
    same(grey["quality"], analyze_json(capsys, _save(tmp_path / "g.npy", noise))["quality"])
    # a constant frame is left out, the others scored
    with_flat = noise.copy()
    with_flat[2] = 0.25
    record = analyze_json(capsys, _save(tmp_path / "flat.npy", with_flat))
    assert record["notes"] == ["frame(s) 2 of 8 constant: left out"] and record["shape"] == [7, 16, 16]
    same(record["quality"], analyze_json(
        capsys, _save(tmp_path / "seven.npy", np.delete(noise, 2, axis=0)))["quality"])


@pytest.mark.parametrize("array, what", [
    (np.zeros(10), "a 1-D array"), (np.zeros((2, 2, 2, 2, 2)), "a 5-D array"),
    (np.zeros(()), "a 0-D array"), (np.zeros((0, 4, 4)), "is empty"),
    (np.zeros((4, 4, 4), dtype=bool), "holds bool values"),
    (np.zeros((4, 4, 4), dtype=complex), "holds complex128 values"),
    (np.array([{"a": 1}], dtype=object), "not a numeric .npy array"),
])
def test_arrays_that_are_no_mask_are_one_line(tmp_path, capsys, array, what):
    path = tmp_path / "bad.npy"
    np.save(path, array, allow_pickle=True)
    assert what in one_error(*run(capsys, "analyze", path), f"path: {path}: ")
    assert what in one_error(*run(capsys, "points", path, "--fraction", "0.1"), f"path: {path}: ")
    path.write_bytes(b"\x93NUMPY\x01\x00garbage")             # a truncated / broken file
    one_error(*run(capsys, "analyze", path), f"path: {path}: ")


def test_a_4d_array_says_how_it_was_read(tmp_path, capsys):
    four = analysis.white_noise((8, 8, 4, 6), seed=5)           # (T, D, H, W) = (6, 4, 8, 8)
    path = _save(tmp_path / "f.npy", four)
    record = analyze_json(capsys, path)
    assert record["shape"] == [6, 4, 8, 8] and "lf_w" in record["quality"]
    assert "as a 4-D scalar mask (T, D, H, W), size 8x8x4x6" in record["notes"][0]
    record = analyze_json(capsys, path, "--kind", "vector")     # (D, H, W, C), C = 8 > 4
    assert record["shape"] == [6, 4, 8, 8] and "(D, H, W, C)" in record["notes"][0]
    assert "lf_w" not in record["quality"]
    small = analysis.white_noise((3, 8, 8, 5), seed=6)          # last axis 3: components
    path = _save(tmp_path / "v.npy", small)
    record = analyze_json(capsys, path)
    assert record["shape"] == [5, 8, 8, 3] and "with 3 component(s)" in record["notes"][0]
    record = analyze_json(capsys, path, "--kind", "scalar")
    assert record["shape"] == [5, 8, 8, 3] and "lf_w" in record["quality"]
    # --shape says the size of flat or differently shaped values
    flat = _save(tmp_path / "flat.npy", four.reshape(24, 64))
    record = analyze_json(capsys, flat, "--shape", "8x8x4x6")
    assert record["shape"] == [6, 4, 8, 8] and record["notes"] == ["read as --shape 8x8x4x6"]
    same(record["quality"], analyze_json(capsys, _save(tmp_path / "g.npy", four))["quality"])
    record = analyze_json(capsys, flat, "--shape", "8x8x24")
    assert record["shape"] == [24, 8, 8] and "lf_w" not in record["quality"]
    record = analyze_json(capsys, flat, "--shape", "8x8x12", "--kind", "vector")
    assert record["shape"] == [12, 8, 8, 2]


@pytest.mark.parametrize("args, start", [
    (["--shape", "0x8x8"], "--shape: must be WxHxD or WxHxDxT"),
    (["--shape", "8x8"], "--shape: must be WxHxD"),
    (["--shape", "8x8x4x6x1"], "--shape: must be WxHxD"),
    (["--shape=-8x8x24"], "--shape: must be"),
    (["--shape", "axbxc"], "--shape: must be"),
    (["--shape", ""], "--shape: must be"),
    (["--shape", "8x8x4.5"], "--shape: must be"),
    (["--shape", "8x8x25"], "--shape: 1536 values do not make 8x8x25 (1600 values)"),
    (["--shape", "8x8x5", "--kind", "vector"], "--shape: 1536 values are not 1 to 4 components"),
    (["--shape", "8x8x4x6", "--kind", "vector"], "--shape: 1536 values are not 1 to 4 components"),
    (["--shape", "4x4x4", "--kind", "vector"], "--shape: 1536 values are not 1 to 4"),
    (["--kind", "frob"], "argument --kind: invalid choice"),
    (["--kind", ""], "argument --kind: invalid choice"),
])
def test_bad_shape_and_kind_flags(tmp_path, capsys, args, start):
    path = _save(tmp_path / "flat.npy", analysis.white_noise((8, 8, 4, 6), seed=5).reshape(24, 64))
    one_error(*run(capsys, "analyze", path, *args), start)


def test_shape_and_kind_are_for_other_tools_masks(tmp_path, capsys, noise):
    one_error(*run(capsys, "analyze", _save(tmp_path / "n.npy", noise), "--kind", "vector"),
              "--kind: vector needs a 4-D array")
    assert cli.main(["generate", "scalar", "--size", "8x8x4", "--format", "npy", "-q",
                     "-o", str(tmp_path / "ours")]) == 0
    capsys.readouterr()
    for flag, value in (("--shape", "8x8x4"), ("--kind", "scalar")):
        one_error(*run(capsys, "analyze", tmp_path / "ours", flag, value),
                  f"{flag}: {tmp_path / 'ours' / 'mask.json'} gives this mask's size and kind")


def test_every_figure_has_white_noises_beside_it(tmp_path, capsys):
    assert cli.main(["generate", "scalar", "--size", "32x32x16", "--format", "npy", "-q",
                     "-o", str(tmp_path / "m")]) == 0
    capsys.readouterr()
    record = analyze_json(capsys, tmp_path / "m")
    q, w = record["quality"], record["white"]["quality"]
    assert set(w) == set(q)
    assert q["lf_xy"] * 10 < w["lf_xy"] and q["lf_z"] * 2 < w["lf_z"]
    assert q["fast_error_last"] * 1.5 < w["fast_error_last"]
    mask = np.load(tmp_path / "m" / "mask.npy").astype(np.float64)
    assert w == analysis.quality(analysis.white_like(mask))
    assert sorted(analysis.white_like(mask).ravel().tolist()) == sorted(mask.ravel().tolist())
    code, out, _ = run(capsys, "analyze", tmp_path / "m", "--filter-xy", "box:3")
    assert code == 0
    lines = out.splitlines()
    figure = next(line for line in lines if line.startswith("  lf_xy"))
    assert [float(x) for x in figure.split()[1:]] == pytest.approx([q["lf_xy"], w["lf_xy"]], rel=1e-3)
    assert any(line.startswith("  error_last") and len(line.split()) == 3 for line in lines)
    assert sum(line.startswith("  white ") for line in lines) == 2       # both curves
    # timings in the order the phases ran, as --report prints them
    names = [line.split()[0] for line in lines if line.endswith(" s")]
    assert names == [n for n in cli.PHASES if n in names]
    assert names.index("setup") < names.index("voids") < names.index("writing")


def test_undefined_figures_read_n_a_everywhere(tmp_path, capsys):
    assert cli._figure(None) == cli._figure(float("nan")) == cli._figure(float("inf")) == "      n/a"
    assert cli.main(["generate", "unitvec", "--size", "8x8x1", "--iterations", "64", "--format",
                     "npy", "-o", str(tmp_path / "v"), "--report", "-q"]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out.lower().replace("n/a", "") and "n/a" in out
    code, out, _ = run(capsys, "analyze", tmp_path / "v", "--json")
    assert code == 0 and "NaN" not in out
    json.loads(out, parse_constant=lambda name: pytest.fail(f"{name} in --json"))


def test_report_says_why_the_run_stopped(tmp_path, capsys):
    assert cli.main(["generate", "unitvec", "--size", "8x8x4", "--iterations", "40", "--format",
                     "npy", "-o", str(tmp_path / "v"), "--report", "-q"]) == 0
    out = capsys.readouterr().out
    assert "stopped   after 40 steps: all 40 steps done" in out
    assert "stopped   after 40 steps" in run(capsys, "analyze", tmp_path / "v")[1]
    record = {"spec": {"kind": "unitvec", "size": [8, 8, 4], "time_budget": 0.5, "iterations": 9},
              "engine": {"stopped": "time_budget", "steps": 3}}
    assert cli._stopped(record) == "after 3 steps: the time budget of 0.5 s was spent"
    record["engine"]["stopped"] = "converged"
    assert cli._stopped(record).startswith("after 3 steps: converged")
    assert cli._stopped({"engine": {}}) is None           # void and cluster: no such line


def _save(path, values):
    np.save(path, values)
    return path


def test_points_takes_fraction_and_the_old_density(tmp_path, capsys, noise):
    path = _save(tmp_path / "r.npy", ranks_of(noise).astype(np.int32))
    code, out, err = run(capsys, "points", path, "--fraction", "0.25", "-o", tmp_path / "a.csv")
    assert code == 0 and "per-frame ranks" in err and "wrote 512 points in 8 frames" in err
    code, _, _ = run(capsys, "points", path, "--density", "0.25", "-o", tmp_path / "b.csv")
    assert code == 0 and (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    with pytest.raises(SystemExit):
        cli.main(["points", "--help"])
    shown = capsys.readouterr().out
    assert "--fraction P" in shown and "--density" not in shown       # the old name is hidden
    one_error(*run(capsys, "points", path), "--fraction: required")
    for bad in ("0", "1.5", "nan", "x", "", "inf"):
        one_error(*run(capsys, "points", path, "--fraction", bad), f"--fraction: must be in (0, 1], got {bad!r}")


def test_generate_counts_files_as_fetch_does(tmp_path, capsys):
    assert cli.main(["generate", "scalar", "--size", "8x8x3", "--format", "png8", "-q",
                     "-o", str(tmp_path / "m")]) == 0
    err = capsys.readouterr().err
    listed = len(json.loads((tmp_path / "m" / "mask.json").read_text())["files"])
    assert err.startswith(f"wrote {listed + 1} file(s)") and listed + 1 == len(list((tmp_path / "m").iterdir()))


def test_mask_json_holds_no_nan(tmp_path, capsys):
    """A one-frame vector mask's checkpoints have no lf_z: null in mask.json (strict
    JSON, which the service can serve), n/a in the report."""
    assert cli.main(["generate", "unitvec", "--size", "8x8x1", "--iterations", "64", "--format",
                     "npy", "-o", str(tmp_path / "v"), "--report", "-q"]) == 0
    capsys.readouterr()
    text = (tmp_path / "v" / "mask.json").read_text()
    record = json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in mask.json"))
    assert record["engine"]["checkpoints"][0]["lf_z"] is None
