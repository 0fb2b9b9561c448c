"""What a newcomer reads first: --help (one true default per flag), --version, errors
that name the flag as typed, byte sizes with suffixes."""
import argparse
import re

import pytest

import stbn
from stbn.client import cli
from stbn.kinds import BASELINES, KINDS, PURPOSES
from stbn.service.config import parse_bytes


def help_of(capsys, *args):
    with pytest.raises(SystemExit) as e:
        cli.main([*args, "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def flag_helps(text):
    """{flag: its help text, joined over lines} of an argparse help page."""
    out, flag = {}, None
    for line in text.splitlines():
        m = re.match(r"  (-\w, )?(--[\w-]+)(.*)", line)
        if m:
            flag = m.group(2)
            out[flag] = m.group(3)
        elif flag and line.startswith("      "):
            out[flag] += " " + line.strip()
        else:
            flag = None
    return {k: " ".join(v.split()) for k, v in out.items()}


@pytest.mark.parametrize("command", ["generate", "request"])
@pytest.mark.parametrize("kind", list(KINDS))
def test_each_flag_shows_one_true_default(capsys, command, kind):
    helps = flag_helps(help_of(capsys, command, kind))
    assert "--size" in helps and "--seed" in helps
    for flag, text in helps.items():
        assert "(default None)" not in text, (flag, text)
        assert text.count("default") <= 1, (flag, text)
    assert "WxHxDxT" in helps["--size"] and "4-D" in helps["--size"]
    if kind == "scalar":
        assert "default 2x1x1" in helps["--axes"] and "(default sigma_z)" in helps["--sigma-w"]
        assert "(default blue)" in helps["--time"]
    if "--tap-cut" in helps:
        assert helps["--tap-cut"].endswith(f"(default {0.04 if kind == 'unitvec' else 0.02})")


@pytest.mark.parametrize("command", ["generate", "request"])
def test_kinds_say_what_they_are_for(capsys, command):
    text = help_of(capsys, command)
    for kind in KINDS:
        assert f"{kind} mask" not in text
        assert PURPOSES[kind].split()[0] in text and len(PURPOSES[kind]) > 30
    assert PURPOSES["cosine"][:30] in " ".join(help_of(capsys, command, "cosine").split())


@pytest.mark.parametrize("kind", BASELINES)
def test_baselines_list_no_filter_flags(tmp_path, capsys, kind):
    text = help_of(capsys, "generate", kind)
    assert "--filter" not in text and "--combine" not in text
    assert cli.main(["generate", kind, "--filter-xy", "box:3", "-o", str(tmp_path / "m")]) == 2
    assert "unrecognized arguments: --filter-xy" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"stbn {stbn.__version__} (engine {stbn.ENGINE_VERSION})"


@pytest.mark.parametrize("args, start", [
    (["vector", "--time-budget", "-1"], "--time-budget: must be in [0, 86400]"),
    (["vector", "--time-budget", "x"], "--time-budget: must be a number"),
    (["vector", "--sigma-i", "99"], "--sigma-i: must be in"),
    (["scalar", "--sigma", "0"], "--sigma: must be in"),
    (["scalar", "--iterations", "3"], "--iterations: applies to scalar masks only"),
    (["scalar", "--size", "8x8x4x2", "--time", "stratified"], "--time: stratified needs a 3-D size"),
    (["scalar", "--size", "8x8"], None),                                     # fine: D = 1
    (["unitvec", "--dim", "4"], "--dim: must be an integer in [1, 3]"),
    (["scalar", "--device", "no-such-device"], "--device: no OpenCL device matches"),
])
def test_errors_name_the_flag_as_typed(tmp_path, capsys, args, start):
    code = cli.main(["generate", *args, "-q", "-o", str(tmp_path / "m")])
    err = capsys.readouterr().err
    if start is None:
        assert code == 0, err
        return
    assert code == 2 and err.startswith(f"stbn: error: {start}") and len(err.splitlines()) == 1, err
    assert not (tmp_path / "m").exists()


def test_output_and_plot_errors_name_their_flags(tmp_path, capsys):
    taken = tmp_path / "file"
    taken.write_text("x")
    assert cli.main(["generate", "scalar", "-o", str(taken)]) == 2
    assert capsys.readouterr().err.startswith(f"stbn: error: --output: {taken} exists")
    mask = tmp_path / "m.npy"
    import numpy as np
    np.save(mask, np.random.default_rng(0).random((4, 8, 8)))
    pytest.importorskip("matplotlib")
    assert cli.main(["analyze", str(mask), "--plot", str(taken)]) == 2
    assert capsys.readouterr().err.startswith(f"stbn: error: --plot: {taken} exists")


@pytest.mark.parametrize("text, value", [("1G", 1 << 30), ("1g", 1 << 30), ("512M", 512 << 20),
                                         ("10", 10), ("0", 0), ("1.5K", 1536), ("2TiB", 2 << 40),
                                         ("3kB", 3072), (" 4M ", 4 << 20), ("1e3", 1000)])
def test_cache_max_bytes_takes_suffixes(text, value):
    assert parse_bytes(text) == value


@pytest.mark.parametrize("text", ["", " ", "G", "-1", "-1G", "1X", "nan", "inf", "1e30", "x1G",
                                  "0x10", "1GG", "1 G B", "\u0661G"])
def test_cache_max_bytes_refuses_the_rest(text, capsys):
    with pytest.raises(argparse.ArgumentTypeError):
        parse_bytes(text)
    assert cli.main(["serve", f"--cache-max-bytes={text}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stbn: error: argument --cache-max-bytes: must be bytes") and len(err.splitlines()) == 1


def test_cache_max_bytes_reaches_both_parsers(tmp_path):
    parser = cli.build_parser("serve")
    args = parser.parse_args(["serve", "--cache", str(tmp_path), "--cache-max-bytes", "2M"])
    assert args.cache_max_bytes == 2 << 20
    args = parser.parse_args(["worker", "--cache", str(tmp_path), "--cache-max-bytes", "1k"])
    assert args.cache_max_bytes == 1024
