"""No compiler output reaches a user: every program builds with an empty log on every
device (CPUs without AVX-512 warn about 16-wide int and 8-wide double vectors passed to
or returned from functions), and the commands print only their own lines."""
import logging
import re

import pyopencl as cl
import pytest

from conftest import STBN
from stbn import spec as spec_mod
from stbn.generate import generate
from stbn.kernels import device as dv
from stbn.kernels.void_and_cluster import void_and_cluster_ranks

# One tiny spec per engine path and program variant (the defines differ per kind).
SPECS = [
    {"kind": "scalar", "size": [16, 12, 4]},
    {"kind": "scalar", "size": [8, 8, 4, 2], "axes": "2x2"},
    {"kind": "scalar", "size": [8, 8, 4], "time": "stratified"},
    {"kind": "scalar", "size": [8, 8, 4], "filter_xy": "gauss:1.3435", "filter_z": "ema:0.1"},
    {"kind": "unitvec", "dim": 3, "size": [8, 8, 4], "iterations": 8},
    {"kind": "cosine", "size": [8, 8, 4], "iterations": 8, "filter_z": "ema:0.1"},
    {"kind": "vector", "dim": 2, "size": [8, 8, 4], "iterations": 8},
]


@pytest.mark.filterwarnings("ignore::pyopencl.CompilerWarning")
def test_build_log_reads_what_the_compiler_said(device):
    """The check below can fail: a source the compiler warns about has a log."""
    ctx, _ = dv.context_for(dv.find_device(device))
    prg = cl.Program(ctx, "__kernel void k(__global int *a) { a[0] = 1 / 0; }").build()
    assert "warning" in dv.build_log(prg, ctx.devices[0]).lower()


def test_every_engine_builds_without_compiler_output(device, tmp_path, caplog):
    dv.program.cache_clear()
    dv.kernels.cache_clear()
    with caplog.at_level(logging.DEBUG, logger="stbn.kernels"):
        for i, raw in enumerate(SPECS):
            spec, key = spec_mod.request(dict(raw, format="npy"))
            generate(spec, key, tmp_path / str(i), device=device)
        for group in (32, 64):         # the GPU-shaped barrier loops
            void_and_cluster_ranks((8, 8, 4), group_size=group, device=device)
    said = [r.getMessage() for r in caplog.records if r.name == "stbn.kernels"]
    assert not said, said[0][:2000]


WROTE = re.compile(r"wrote \d+ file\(s\) to .+ in \d+\.\d\d s")
PROGRESS = re.compile(r"stbn: [a-z_ ]+ \d+/\d+ \(\d+%\)")


@pytest.mark.parametrize("args", [["scalar", "--size", "16x16x4"],
                                  pytest.param(["unitvec", "--dim", "3", "--size", "8x8x4", "--iterations", "8"],
                                               marks=pytest.mark.slow)])
def test_generate_prints_only_its_own_lines(device, tmp_path, args):
    """Whatever the compiler says, even with pyopencl told to show it all: -q leaves the
    closing line alone on stderr, and without it only progress lines come before it."""
    import os
    import subprocess
    env = dict(os.environ, PYOPENCL_COMPILER_OUTPUT="1", POCL_KERNEL_CACHE="0")
    for quiet in (["-q"], []):
        out = tmp_path / f"m{len(quiet)}"
        r = subprocess.run([*STBN, "generate", *args, "--device", device, "-o", str(out), *quiet],
                           capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, r.stderr
        lines = r.stderr.splitlines()
        assert lines and WROTE.fullmatch(lines[-1]), r.stderr
        assert all(PROGRESS.fullmatch(line) for line in lines[:-1]) and (not quiet or len(lines) == 1), r.stderr
