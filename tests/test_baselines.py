"""The baseline kinds (white, bn2d, bn2d-golden): valid values, deterministic bytes,
the figures in the order the talk reports, and the same CLI and service paths as STBN."""
import hashlib
import json

import numpy as np
import pytest

from stbn import analysis, baselines
from stbn.generate import generate
from stbn import kinds
from stbn.spec import SpecError, normalize, request

KINDS = ("white", "bn2d", "bn2d-golden")


def values(kind, size, seed=0):
    return kinds.KINDS[kind].run(normalize({"kind": kind, "size": list(size), "seed": seed}))["values"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("size", [(1, 1, 1), (1, 7, 3), (9, 1, 2), (13, 7, 5), (16, 16, 1)])
def test_every_frame_is_a_permutation_of_the_ranks(kind, size):
    w, h, d = size
    v = values(kind, size)
    assert v.shape == (d, h, w)
    for frame in v:
        np.testing.assert_array_equal(np.sort(np.rint(frame.ravel() * (w * h))), np.arange(w * h))
        assert frame.min() >= 0 and frame.max() < 1


def test_bn2d_frames_are_independent_blue_noise_and_golden_frames_shift():
    bn = values("bn2d", (32, 32, 4))
    assert len({f.tobytes() for f in bn}) == 4
    assert analysis.lf_xy(bn) < 0.005
    gold = values("bn2d-golden", (32, 32, 4))
    n = 32 * 32
    for z in range(4):
        shift = round(z * baselines.GOLDEN * n) % n
        np.testing.assert_array_equal(np.rint(gold[z] * n), (np.rint(gold[0] * n) + shift) % n)


@pytest.mark.parametrize("kind", KINDS)
def test_bytes_are_deterministic_and_seeded(kind, tmp_path):
    def digest(name, seed):
        rec = generate(*request({"kind": kind, "size": [24, 16, 4], "seed": seed, "format": "png16"}),
                       tmp_path / name)
        return [f["sha256"] for f in rec["files"]], rec
    a, rec = digest("a", 3)
    b, _ = digest("b", 3)
    c, _ = digest("c", 4)
    assert a == b and a != c
    saved = json.loads((tmp_path / "a" / "mask.json").read_text())
    assert saved["spec"]["kind"] == kind and saved["quality"]["histogram_deviation"] == 0
    assert hashlib.sha256((tmp_path / "a" / "mask_0000.png").read_bytes()).hexdigest() == a[0]


def test_figures_come_in_the_talks_order():
    """White: worst spatially. bn2d: blue in space, white-like over time. STBN: the
    lowest temporal error of all (64x64x32: below that the EMA sees too few frames for
    the temporal stratification to pay)."""
    size = (64, 64, 32)
    fig = {}
    for kind in KINDS + ("scalar",):
        v = values(kind, size)
        fig[kind] = (analysis.lf_xy(v), analysis.lf_z(v), analysis.temporal_error(v)[-1])
    lf_xy = {k: f[0] for k, f in fig.items()}
    assert max(lf_xy, key=lf_xy.get) == "white" and lf_xy["white"] > 10 * lf_xy["bn2d"]
    assert fig["bn2d"][1] > 0.8 * fig["white"][1]          # white-like over time
    assert fig["scalar"][1] < 0.1 * fig["bn2d"][1]
    err = {k: f[2] for k, f in fig.items()}
    assert min(err, key=err.get) == "scalar"
    assert err["white"] > 3 * err["scalar"]


@pytest.mark.parametrize("field,value", [("filter_xy", "gauss:1.3435"), ("filter_z", "ema:0.1")])
def test_baselines_refuse_filters(field, value):
    with pytest.raises(SpecError, match=f"^{field}: must be none for kind white"):
        normalize({"kind": "white", field: value})


def test_bn2d_refuses_a_sigma_too_large_and_unknown_fields():
    with pytest.raises(SpecError, match="^sigma_xy: "):
        normalize({"kind": "bn2d", "sigma_xy": 64, "size": [4096, 4096, 1]})
    with pytest.raises(SpecError, match="^sigma_z: unknown field for kind bn2d"):
        normalize({"kind": "bn2d", "sigma_z": 1.0})


@pytest.mark.slow
def test_cli_generates_and_analyses_a_baseline(cli, tmp_path):
    r = cli("generate", "bn2d-golden", "--size", "16x16x4", "--format", "npy", "-o", tmp_path / "m", "-q")
    assert r.returncode == 0, r.stderr
    r = cli("analyze", tmp_path / "m", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["spec"]["kind"] == "bn2d-golden"
    r = cli("generate", "white", "--filter-xy", "box:3", "-o", tmp_path / "w")
    # no such flag for a baseline (--help lists none); the API names the field instead
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "unrecognized arguments: --filter-xy" in r.stderr
    assert not (tmp_path / "w").exists()


@pytest.mark.slow
def test_service_makes_a_baseline_and_refuses_a_filtered_one(tmp_path):
    """A real `stbn serve` on 127.0.0.1: the kinds need nothing in the service."""
    from conftest import Service
    from stbn.spec import spec_key
    svc = Service(tmp_path / "cache")
    try:
        spec = {"kind": "bn2d", "size": [16, 16, 4], "format": "png8"}
        r = svc.http.post("/masks", json=spec)
        assert r.status_code in (200, 202), r.text
        body = svc.wait(spec_key(spec))
        assert len(body["files"]) == 5 and body["quality"]["histogram_deviation"] == 0
        r = svc.http.post("/masks", json={"kind": "white", "filter_z": "ema:0.1"})
        assert r.status_code == 422 and "filter_z: must be none for kind white" in r.text
    finally:
        svc.stop()


def test_work_estimate_counts_one_2d_run_per_bn2d_frame():
    from stbn.kinds import estimated_seconds
    bn = estimated_seconds(normalize({"kind": "bn2d", "size": [256, 256, 32], "sigma_xy": 6}))
    gold = estimated_seconds(normalize({"kind": "bn2d-golden", "size": [256, 256, 32], "sigma_xy": 6}))
    assert bn == pytest.approx(32 * gold) and 0 < gold < 60
    assert estimated_seconds(normalize({"kind": "white", "size": [512, 512, 128]})) < 60
