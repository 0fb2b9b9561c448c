"""The `stbn` command as users run it: subprocesses, exit codes, files, bytes."""
import hashlib
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from stbn.engines import slice_ranks
from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.name != "mask.json"}


@pytest.mark.slow
def test_same_bytes_for_any_thread_count_and_equal_to_reference(tmp_path, cli):
    runs = {}
    for threads in ("1", "2"):
        for fmt in ("npy", "png16"):
            out = tmp_path / f"{fmt}-{threads}"
            r = cli("generate", "scalar", "--size", "16x16x8", "--format", fmt, "-o", out,
                    env={"POCL_MAX_PTHREAD_COUNT": threads})
            assert r.returncode == 0, r.stderr
            runs[fmt, threads] = _digests(out)
    assert runs["npy", "1"] == runs["npy", "2"]
    assert runs["png16", "1"] == runs["png16", "2"] and len(runs["png16", "1"]) == 8
    got = np.load(tmp_path / "npy-1" / "mask.npy")
    want = slice_ranks(void_and_cluster_ranks((16, 16, 8))) / 256.0
    np.testing.assert_array_equal(got, want.astype(np.float32))


def test_report_and_record(tmp_path, cli):
    out = tmp_path / "m"
    r = cli("generate", "scalar", "--size", "24x20x6", "--sigma", "1.5", "--ranks", "volume",
            "--format", "exr-half", "--layout", "stack", "-o", out, "--report")
    assert r.returncode == 0, r.stderr
    for word in ("voids", "lf_xy", "lf_z", "fast_error_last", "total"):
        assert word in r.stdout
    record = json.loads((out / "mask.json").read_text())
    assert record["spec"]["sigma_xy"] == 1.5 and record["spec"]["ranks"] == "volume"
    assert len(record["key"]) == 64 and record["engine_version"]
    assert len(record["quality"]["fast_error"]) == 6
    assert set(record["timings"]) >= {"setup", "reorganise", "clusters", "voids", "analysis"}
    assert [f["name"] for f in record["files"]] == ["mask.exr"]


@pytest.mark.parametrize("args,field", [
    (["--size", "0x4x4"], "--size"),
    (["--size=-4x4x4"], "--size"),
    (["--size", "4x4xq"], "--size"),
    (["--sigma", "0"], "--sigma"),
    (["--sigma", "nan"], "--sigma"),
    (["--sigma-xy", "inf"], "--sigma-xy"),
    (["--sigma-z", "-2"], "--sigma-z"),
    (["--density", "0"], "--density"),
    (["--density", "0.6"], "--density"),
    (["--format", "gif"], "--format"),
    (["--layout", "grid"], "--layout"),
    (["--layout", "stack", "--format", "png16"], "--layout"),
    (["--seed", "x"], "--seed"),
    (["--device", "no-such-device"], "--device"),
    (["--iterations", "5"], "--iterations"),          # fields named as the flags typed
    (["--time-budget", "-1"], "--time-budget"),
    (["--filter-xy", "ema:0.1"], "--filter-xy"),
])
def test_bad_input_exit_2_one_line_nothing_written(tmp_path, cli, args, field):
    out = tmp_path / "out"
    r = cli("generate", "scalar", *args, "-o", out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"stbn: error: {field}: "), r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_output_that_is_a_file_is_a_usage_error(cli, tmp_path):
    target = tmp_path / "taken"
    target.write_text("not a folder")
    r = cli("generate", "scalar", "--size", "8x8x2", "-o", target)
    assert r.returncode == 2 and r.stderr.strip() == f"stbn: error: --output: {target} exists and is not a folder"
    assert target.read_text() == "not a folder" and sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


@pytest.mark.slow
def test_usage_errors_are_one_line(cli, tmp_path):
    for args in (["generate"], ["generate", "scalar"], ["frobnicate"],
                 ["generate", "scalar", "-o", tmp_path / "x", "--bogus", "1"],
                 ["analyze", tmp_path / "missing"]):
        r = cli(*args)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)


@pytest.mark.slow
def test_analyze_our_output_and_json(tmp_path, cli):
    out = tmp_path / "m"
    assert cli("generate", "scalar", "--size", "32x32x12", "--format", "png8", "-o", out).returncode == 0
    r = cli("analyze", out, "--json")
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)
    q = figures["quality"]
    assert figures["shape"] == [12, 32, 32]
    assert q["lf_xy"] < 0.01 and q["lf_z"] < 0.1 and q["histogram_deviation"] == 0.0
    assert "voids" in figures["timings"]          # run time shown next to the error
    text = cli("analyze", out / "mask_0003.png")
    assert text.returncode == 0 and "lf_xy" in text.stdout


def test_single_frame_mask_reports_no_temporal_figure(tmp_path, cli):
    r = cli("generate", "scalar", "--size", "17x9", "--format", "npy", "-o", tmp_path / "m", "--report")
    assert r.returncode == 0, r.stderr
    def no_constants(name):
        raise AssertionError(f"{name} in mask.json")
    record = json.loads((tmp_path / "m" / "mask.json").read_text(), parse_constant=no_constants)
    assert record["spec"]["size"] == [17, 9, 1] and record["quality"]["lf_z"] is None
    assert "n/a" in r.stdout


def test_devices_lists_pocl(cli):
    r = cli("devices")
    assert r.returncode == 0 and "0:0" in r.stdout


def test_quick_exit_leaves_nothing_unwritten(tmp_path):
    """The console script leaves generate with os._exit: its piped report must still
    come out whole (the lines of the report of the mask.json it wrote, with white noise's
    figures beside) and exit 0."""
    import io
    from stbn.client.cli import _read_mask, _white, print_report
    script = pathlib.Path(sys.executable).with_name("stbn")
    out = tmp_path / "m"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}   # pipes buffer
    r = subprocess.run([str(script), "generate", "scalar", "--size", "24x20x6", "--format", "npy",
                        "-o", str(out), "--report", "-q"], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    want = io.StringIO()
    record = json.loads((out / "mask.json").read_text())
    mask, four_d = _read_mask(out)[:2]
    print_report(dict(record, white=_white(mask, four_d, record)), out=want)
    lines = want.getvalue().splitlines()
    assert r.stdout.splitlines() == lines
    assert r.stderr.splitlines()[-1].startswith("wrote 2 file(s)")   # mask.npy and mask.json


def test_every_command_parses_with_its_own_part_of_the_parser():
    """main builds only the parser of the command asked for (COMMANDS): the table must
    name every command, and each part must parse its command as the whole parser does."""
    from stbn.client import cli as c
    whole = c.build_parser()
    choices = next(a for a in whole._actions if a.dest == "command").choices
    assert set(choices) == set(c.COMMANDS)
    argv = ["generate", "scalar", "--size", "8x8x2", "-o", "x"]
    assert vars(c.build_parser("generate").parse_args(argv)) == vars(whole.parse_args(argv))
    for name in c.COMMANDS:
        part = c.build_parser(name)
        assert name in next(a for a in part._actions if a.dest == "command").choices


@pytest.mark.parametrize("unbuffered", [False, True])
def test_quick_exit_to_a_closed_pipe_is_quiet(tmp_path, unbuffered):
    """A reader that has gone (`stbn generate --report | head -1`) gets no traceback: the
    files are published, the exit code is the command's. Buffered, the broken pipe shows
    at the last flush; unbuffered (PYTHONUNBUFFERED, as in many containers) at the first
    print of the report."""
    script = pathlib.Path(sys.executable).with_name("stbn")
    read, write = os.pipe()
    os.close(read)                       # every write to stdout fails with EPIPE
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if unbuffered:
        env["PYTHONUNBUFFERED"] = "1"
    try:
        r = subprocess.run([str(script), "generate", "scalar", "--size", "16x16x4", "-o",
                            str(tmp_path / "m"), "--report", "-q"], stdout=write,
                           stderr=subprocess.PIPE, text=True, env=env, timeout=600)
    finally:
        os.close(write)
    assert r.returncode == 0 and "Traceback" not in r.stderr and "Broken" not in r.stderr, r.stderr
    assert (tmp_path / "m" / "mask.json").exists()


@pytest.mark.parametrize("closed,size,code", [(">&-", "16x16x4", 0), ("2>&-", "16x16x4", 0), ("2>&-", "0x4", 2)])
def test_a_standard_stream_closed_by_the_shell(tmp_path, closed, size, code):
    """`stbn generate ... >&-` (or 2>&-): the command runs as if the stream went to
    /dev/null: its own exit code, its files published (or, for a bad size, none)."""
    script = pathlib.Path(sys.executable).with_name("stbn")
    r = subprocess.run(["sh", "-c", f'"{script}" generate scalar --size {size} -o "{tmp_path / "m"}" '
                                    f'--report {closed}'], capture_output=True, text=True, timeout=600)
    assert r.returncode == code, r.stderr
    assert "Traceback" not in r.stderr
    assert (tmp_path / "m" / "mask.json").exists() == (code == 0)


def test_reorganise_progress_has_no_growing_total(tmp_path, capsys, monkeypatch):
    """Phase 0's length is known only at its end: a counter (total 0) until then, then
    done of done; never a total one above done that keeps a bar at 100%."""
    from stbn.client import common
    from stbn.generate import generate
    from stbn.spec import request
    calls = []
    generate(*request({"size": [32, 32, 8], "format": "npy"}), tmp_path / "m",
             progress=lambda phase, done, total: calls.append((phase, done, total)))
    reorganise = [(done, total) for phase, done, total in calls if phase == "reorganise"]
    assert reorganise and reorganise[-1][0] == reorganise[-1][1] > 0
    assert all(total in (0, done) for done, total in reorganise)
    monkeypatch.setattr(common, "PROGRESS_SECONDS", 0.0)
    bar = common.ProgressBar()
    bar("reorganise", 12, 0)
    bar("voids", 3, 4)
    assert capsys.readouterr().err.splitlines() == ["stbn: reorganise 12", "stbn: voids 3/4 (75%)"]
