"""The curve-inversion start: Hilbert keys, within-frame permutations, kernels ==
reference from it, and a start that is bluer than a random arrangement."""
import numpy as np
import pytest

from stbn import analysis, curves, distributions
from stbn.engines import _curve_start
from stbn.kernels.swap_optimizer import SwapOptimizer
from stbn.kernels.swap_optimizer_reference import Problem, position_taps, to_fixed
from stbn.spec import SpecError, normalize


@pytest.mark.parametrize("d,bits", [(2, 4), (3, 3), (4, 2)])
def test_hilbert_keys_are_a_path_through_every_cell(d, bits):
    grid = np.stack(np.meshgrid(*[np.arange(1 << bits)] * d, indexing="ij"), -1).reshape(-1, d)
    keys = curves.hilbert_keys(grid, bits)
    assert sorted(keys) == list(range(1 << (d * bits)))
    path = grid[np.argsort(keys)]
    assert (np.abs(np.diff(path, axis=0)).sum(axis=1) == 1).all()     # unit steps only


def test_diamond_angle_is_monotone_in_the_angle():
    a = np.linspace(0, 2 * np.pi, 1001)[:-1]
    keys = curves._diamond_angle(np.cos(a), np.sin(a))
    assert (np.diff(keys) > 0).all() and keys[0] == 0 and keys[-1] < 4


KINDS = [
    {"kind": "vector", "dim": 1}, {"kind": "vector", "dim": 2, "range": "signed"},
    {"kind": "vector", "dim": 4}, {"kind": "unitvec", "dim": 1}, {"kind": "unitvec", "dim": 2},
    {"kind": "unitvec", "dim": 3}, {"kind": "hemisphere"}, {"kind": "cosine"},
]


def _spec(kind, size=(12, 10, 4)):
    return normalize(dict(kind, size=list(size), seed=3))


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k["kind"] + str(k.get("dim", "")))
def test_curve_start_permutes_each_frame(kind):
    spec = _spec(kind)
    draw = distributions.draw(spec)
    ids = _curve_start(spec, draw, None, None)
    n = 120
    assert ids.shape == (4, n)
    for z in range(4):
        assert (np.sort(ids[z]) == np.arange(n)).all()           # every sample, once
    assert not (ids == distributions.white(spec)[2]).all()


def test_one_parameter_start_is_the_talks_curve_inversion():
    # k = 1: the pixel of slice rank r holds the value of curve rank r.
    spec = _spec({"kind": "unitvec", "dim": 2})
    draw = distributions.draw(spec)
    rng_ranks = [np.stack([np.argsort(np.argsort(distributions.start_order(5, z, 120)))
                           for z in range(4)])]
    ids = curves.curve_start(spec, draw.values, rng_ranks)
    for z in range(4):
        by_rank = ids[z][np.argsort(rng_ranks[0][z])]
        angle = curves.value_params(spec, draw.values[z][by_rank])[:, 0]
        assert (np.diff(angle) > 0).all()


def test_kernels_match_reference_from_the_curve_start(device):
    spec = _spec({"kind": "unitvec", "dim": 3})
    draw = distributions.draw(spec)
    ids = _curve_start(spec, draw, device, None)
    fixed = to_fixed(np.take_along_axis(draw.values, ids[..., None], axis=1).reshape(-1, 3))
    ids = ids.reshape(-1).astype(np.int32)
    problem = Problem(spec["size"], 3, temporal_weight=2.0)
    device = SwapOptimizer(problem, fixed, ids, device)
    assert device.energy() == problem.energy(fixed)
    swaps = 0
    for step in range(4):
        accepted, _ = problem.step(fixed, ids, 9, step)
        device.step(9, step)
        got_fixed, got_ids = device.state()
        assert (got_fixed == fixed).all() and (got_ids == ids).all(), step
        swaps += len(accepted)
    assert swaps > 0 and device.energy() == problem.energy(fixed)


@pytest.mark.parametrize("kind", [{"kind": "vector", "dim": 2, "range": "signed"},
                                  {"kind": "unitvec", "dim": 3}], ids=["vec2", "unitvec3"])
def test_curve_start_is_bluer_than_random(kind):
    spec = _spec(kind, (32, 32, 16))
    draw = distributions.draw(spec)
    ids = _curve_start(spec, draw, None, None)
    start = np.take_along_axis(draw.values, ids[..., None], axis=1).reshape(16, 32, 32, -1)
    white = distributions.white(spec)[0]
    assert analysis.lf_xy(start) < analysis.lf_xy(white) / 4
    assert analysis.lf_z(start) < analysis.lf_z(white) / 3


def test_temporal_weight_scales_column_taps_only():
    base = position_taps((16, 16, 8), 1.9)
    heavy = position_taps((16, 16, 8), 1.9, 2.0)
    column = base[2] != 0
    assert (heavy[3][~column] == base[3][~column]).all()
    assert (heavy[3][column] == 2 * base[3][column]).all()
    # a huge weight on a column-only problem stays within int32 (rescaled)
    w = position_taps((1, 1, 2), 1.9, 64.0)[3]
    assert w.dtype == np.int32 and w.max() == 2**31 - 1
    for bad in (-1, 17, "x"):
        with pytest.raises(SpecError, match="^temporal_weight: "):
            normalize({"kind": "cosine", "temporal_weight": bad})
    with pytest.raises(SpecError, match="^start: "):
        normalize({"kind": "cosine", "start": "sorted"})
