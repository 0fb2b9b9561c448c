"""The OpenCL swap optimiser against its NumPy reference, and its determinism."""
import hashlib
import json

import numpy as np
import pytest
from conftest import assert_steps_match, run_cli

from stbn.kernels.swap_optimizer import SwapOptimizer, optimise
from stbn.kernels.swap_optimizer_reference import Problem, improvement_key, to_fixed
from stbn.rng import uniform


def _start(size, c, seed=1):
    n = size[0] * size[1] * size[2]
    v = uniform(seed, 2, n * c).reshape(n, c) * 2 - 1
    return to_fixed(v), np.arange(n, dtype=np.int32)


@pytest.mark.parametrize("size,c,metric", [
    ((8, 6, 5), 2, "l2"), ((13, 7, 3), 3, "l1"), ((7, 5, 3), 4, "l2"),   # prime sizes
    ((5, 1, 4), 1, "l2"), ((1, 9, 2), 3, "l2"),                           # one pixel wide
    ((6, 5, 1), 2, "l2"), ((1, 1, 1), 3, "l2"),                           # D = 1, one voxel
])
def test_kernels_match_reference(size, c, metric, device):
    problem = Problem(size, c, metric=metric)
    fixed, ids = _start(size, c)
    swaps = assert_steps_match(problem, fixed, ids, seed=7, steps=6, device=device)
    opt = SwapOptimizer(problem, fixed, ids, device)
    assert opt.cached == ("cl_khr_int64_base_atomics" in opt.dev.extensions)
    if size[0] * size[1] > 1:
        assert swaps > 0


def test_uncached_steps_match_reference(device):
    # Where accept's check names every tap (CHECK, as on a device without 64-bit
    # atomics), the old terms are walked instead of cached: the same steps.
    problem = Problem((12, 10, 6), 3)
    problem.check = len(problem.weight)
    fixed, ids = _start((12, 10, 6), 3)
    assert not SwapOptimizer(problem, fixed, ids, device).cached
    assert assert_steps_match(problem, fixed, ids, seed=7, steps=6, device=device) > 0


def test_accepted_swaps_are_independent():
    # Apply the accepted swaps of one step one by one: each must lower the energy by
    # exactly its own delta, i.e. no accepted swap changes another's.
    problem = Problem((12, 10, 6), 2)
    fixed, ids = _start((12, 10, 6), 2, seed=3)
    before = fixed.copy()
    p, q_all = problem.candidates(5, 0)
    accepted, change = problem.step(fixed, ids, 5, 0)
    assert len(accepted) > 1
    d_all = problem.deltas(before, np.repeat(p, q_all.shape[1]), q_all.ravel()).reshape(q_all.shape)
    state = before.copy()
    for g in accepted:
        k = int(np.argmin(d_all[g]))
        a, b = p[g], q_all[g, k]
        e0 = problem.energy(state)
        state[[a, b]] = state[[b, a]]
        assert problem.energy(state) - e0 == d_all[g, k] < 0
    assert (state == fixed).all()


def test_improvement_key_orders_by_gain_then_index():
    keys = improvement_key(np.array([1, 2, 3, 1000, 1000, 2**45]), np.array([5, 4, 3, 2, 1, 0]))
    assert list(np.argsort(keys)) == [5, 4, 3, 2, 1, 0]
    assert keys.max() < 0xFFFFFFFF


def test_optimise_lowers_energy_and_stops():
    problem = Problem((16, 16, 4), 3)
    fixed, ids = _start((16, 16, 4), 3)
    _, _, facts = optimise(problem, fixed, ids, 0, 4000)
    energies = [c["energy"] for c in facts["checkpoints"]]
    assert energies == sorted(energies, reverse=True) and energies[-1] < energies[0]
    assert facts["stopped"] == "converged" and facts["steps"] < 4000
    big = Problem((64, 64, 8), 3)
    fixed, ids = _start((64, 64, 8), 3)
    _, _, facts = optimise(big, fixed, ids, 0, 10**6, time_budget=0.01)
    assert facts["stopped"] == "time_budget" and 1 <= facts["steps"] < 32   # no overrun


def _generate(tmp_path, name, threads, *flags):
    out = tmp_path / name
    r = run_cli("generate", *flags, "-q", "-o", out, env={"POCL_MAX_PTHREAD_COUNT": str(threads)})
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.parametrize("flags", [
    ("unitvec", "--dim", "3", "--size", "24x20x6", "--iterations", "300", "--format", "npy"),
    ("vector", "--dim", "2", "--range", "signed", "--size", "17x13x5", "--iterations", "300",
     "--distance", "l1", "--format", "png16"),
])
@pytest.mark.slow
def test_same_bytes_for_one_and_two_threads(tmp_path, flags):
    one = _generate(tmp_path, "one", 1, *flags)
    two = _generate(tmp_path, "two", 2, *flags)
    files = sorted(p.name for p in one.iterdir() if p.name != "mask.json")
    assert files == sorted(p.name for p in two.iterdir() if p.name != "mask.json")
    for name in files:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
    rec = json.loads((one / "mask.json").read_text())
    assert rec["engine"]["swaps"] > 0 and rec["engine"]["steps"] > 0
    digest = hashlib.sha256((one / files[0]).read_bytes()).hexdigest()
    assert digest in {f["sha256"] for f in rec["files"]}


def test_taps_drop_the_tail_symmetrically():
    from stbn.kernels.swap_optimizer_reference import TAIL, position_taps
    from stbn.kernels.taps import energy_taps
    size = (32, 32, 16)
    dx, dy, dz, w = position_taps(size, 1.9)
    full = energy_taps(size, 1.9 / 2 ** 0.5, 1.9 / 2 ** 0.5)
    assert w.min() >= TAIL * full.weight.max() and 40 <= len(w) < len(full.weight) - 1
    assert w.astype(np.int64).sum() > 0.98 * (full.weight.astype(np.int64).sum() - full.weight.max())
    taps = sorted(zip(dx.tolist(), dy.tolist(), dz.tolist(), w.tolist()))
    mirror = sorted(zip((-dx % 32).tolist(), (-dy % 32).tolist(), (-dz % 16).tolist(), w.tolist()))
    assert taps == mirror           # every pair is seen from both ends with one weight


def test_proposers_lie_in_their_strata_and_partners_within_the_radius():
    from stbn.kernels import filter_loss
    problem = Problem((40, 36, 4), 2)
    assert problem.strata and problem.radius == 16
    spec = {"size": [40, 36, 4], "filter_xy": "gauss:1.3435", "filter_z": "ema:0.1", "combine": "product"}
    assert filter_loss.scalar_problem(spec, 40 * 36 - 1).radius == filter_loss.RADIUS == 10
    p, q = problem.candidates(2, 0)
    g = np.arange(problem.proposers)
    assert ((p >= g * problem.n // problem.proposers) & (p * problem.proposers < (g + 1) * problem.n)).all()
    w, h = 40, 36
    ox = (q % w - (p % w)[:, None] + w // 2) % w - w // 2
    oy = (q // w % h - (p // w % h)[:, None] + h // 2) % h - h // 2
    assert (np.abs(ox) <= 16).all() and (np.abs(oy) <= 16).all() and np.abs(ox).max() > 8
    assert (q // (w * h) == (p // (w * h))[:, None]).all()         # same frame


def test_values_are_stored_as_int16_where_they_fit(device):
    problem = Problem((6, 5, 3), 3)
    fixed, ids = _start((6, 5, 3), 3)
    assert SwapOptimizer(problem, fixed, ids, device).val_dtype == np.int16
    wide = Problem((6, 5, 3), 1, metric="l1")
    big = (np.arange(90, dtype=np.int32) * 401).reshape(90, 1)        # past int16
    opt = SwapOptimizer(wide, big, np.arange(90, dtype=np.int32), device)
    assert opt.val_dtype == np.int32 and (opt.state()[0] == big).all()


def test_two_optimisers_of_one_problem_step_apart(device):
    """Each optimiser has kernel objects of its own: one made second must not redirect
    the first one's steps to its buffers (both built from one program)."""
    problem = Problem((12, 10, 4), 3)
    fixed, ids = _start((12, 10, 4), 3)
    first = SwapOptimizer(problem, fixed, ids, device)
    second = SwapOptimizer(problem, fixed, ids, device)
    for step in range(4):
        first.step(3, step)
    want_fixed, want_ids = fixed.copy(), ids.copy()
    for step in range(4):
        problem.step(want_fixed, want_ids, 3, step)
    got_fixed, got_ids = first.state()
    assert (got_ids == want_ids).all() and (got_fixed == want_fixed).all()
    assert (second.state()[1] == ids).all() and second.swaps() == 0 < first.swaps()
