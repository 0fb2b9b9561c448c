"""Requests run on one OpenCL device, in a process of their own (so that a simulator's
settings and reports stay in it): `python implementation_cases.py DEVICE CASE...`
prints `CASE SHA256` a line, the sha256 of what the case made.

Masks are hashed as their files (the sha256 entries of mask.json); engine calls with a
work-group size forced (the GPU-shaped barrier loops, on any device) as their ranks.
The temporal error runs on DEVICE too (analysis_device() is the CPU device otherwise).
"""
import hashlib
import sys
import tempfile
import pathlib

import numpy as np

# Specs small enough for Oclgrind, a simulator, that reach every kernel: void and
# cluster (3-D, 4-D), stratified time, the swap optimiser (vectors; a filter loss).
SPECS = {
    "scalar": {"size": [6, 5, 3]},
    "scalar-4d": {"size": [3, 3, 2, 2], "axes": "2x2"},
    "stratified": {"size": [6, 4, 3], "time": "stratified"},
    "unitvec": {"kind": "unitvec", "dim": 2, "size": [5, 4, 2], "iterations": 4},
    "filtered": {"size": [5, 4, 2], "filter_xy": "binomial:3", "filter_z": "ema:0.2",
                 "iterations": 4},
}
GROUPS = {"group-32": 32, "group-64": 64}     # void and cluster as a GPU runs it
# Its request: the smallest where every path of the group loops runs (a tree level above
# the voxels, stale bounds rescanned, taps of interior points, rows that wrap and that
# do not): 60 voxels, taps reaching one voxel along each axis. Device "numpy": the
# NumPy reference's ranks.
GROUP_REQUEST = {"size": (5, 4, 3), "sigma_xy": 0.5, "sigma_z": 0.5}
# Bigger, for the CPU runtimes only: two cores by default (rank_batches).
LARGE = {"scalar-large": {"size": [128, 64, 64]}}


def run(device, case):
    from stbn.generate import generate
    from stbn.kernels import temporal_error
    from stbn.kernels.device import find_device
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    from stbn.spec import request
    if case in GROUPS and device == "numpy":
        from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks as numpy_ranks
        return hashlib.sha256(numpy_ranks(**GROUP_REQUEST).tobytes()).hexdigest()
    if case in GROUPS:
        ranks, facts = void_and_cluster_ranks(**GROUP_REQUEST, device=device,
                                              group_size=GROUPS[case])
        assert facts["work_group_size"] == GROUPS[case]
        return hashlib.sha256(ranks.tobytes()).hexdigest()
    if case.startswith("temporal-"):
        dev = find_device(device)
        temporal_error.analysis_device = lambda: dev
        values = np.random.default_rng(1).random((3, 4, 5, 1 if case == "temporal-scalar" else 2))
        if case == "temporal-scalar":
            spaces = lambda z: (np.ones((4, 1)), np.linspace(0.1, 0.9, 4))  # noqa: E731
        else:
            spaces = lambda z: (np.array([[1.0, 0.5], [0.2, -1.0], [0.7, 0.7]]),  # noqa: E731
                                np.array([0.5, -0.2, 0.6]))
        from stbn.filters import parse_xy, parse_z
        curve = temporal_error.temporal_error_curve(values, spaces, parse_xy("binomial:3"),
                                                    parse_z("ema:0.2"))
        return hashlib.sha256(np.asarray(curve, np.float64).tobytes()).hexdigest()
    spec = {**SPECS, **LARGE}[case]
    with tempfile.TemporaryDirectory() as folder:
        record = generate(*request({**spec, "format": "npy"}), pathlib.Path(folder) / "m",
                          device=device)
    return hashlib.sha256("".join(f["sha256"] for f in record["files"]).encode()).hexdigest()


if __name__ == "__main__":
    for name in sys.argv[2:]:
        print(name, run(sys.argv[1], name), flush=True)
