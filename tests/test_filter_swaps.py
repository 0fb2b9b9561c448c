"""Filter-adapted masks: the loss, its swap deltas, the device against the reference,
determinism and the CLI."""
import hashlib
import json

import numpy as np
import pytest
from conftest import assert_steps_match

from stbn import filters
from stbn.kernels.filter_loss import (
    RANKED, FilterProblem, energy_taps, loss_taps, scalar_table, vector_table)
from stbn.kernels.taps import ENERGY_BUDGET, MAX_TAPS
from stbn.kernels.swap_optimizer_reference import to_fixed
from stbn.rng import random_bits, uniform

PRODUCT = ("gauss:1.3435", "ema:0.1", "product")


def _scalar(size, loss=PRODUCT, seed=1, ranked=RANKED, volume=False):
    """A problem and a start whose frames are permutations of 0..W*H-1 (volume: the
    ranks of the whole volume, shifted as scalar_problem does), partners as
    scalar_problem draws them (ranked) or within the radius (ranked 0)."""
    w, h, d = size
    top = w * h * d - 1 if volume else w * h - 1
    shift, table = scalar_table(top)
    problem = FilterProblem(size, 1, loss_taps(size, *loss), table, shift, "l1", ranked=ranked)
    bits = random_bits(seed, 9, w * h * d).reshape(1 if volume else d, -1)
    ranks = np.argsort(np.argsort(bits, axis=1, kind="stable"), axis=1).astype(np.int32).reshape(-1)
    return problem, (ranks >> shift).reshape(-1, 1), ranks.copy()


def _vector(size, c, loss=PRODUCT, metric="l2", seed=1):
    shift, table = vector_table(c, metric)
    problem = FilterProblem(size, c, loss_taps(size, *loss), table, shift, metric)
    n = size[0] * size[1] * size[2]
    v = uniform(seed, 2, n * c).reshape(n, c) * 2 - 1
    return problem, to_fixed(v), np.arange(n, dtype=np.int32)


def _dense_weights(problem):
    """W as a dense (N, N) array from the taps (wrapping), for brute-force losses."""
    w, h, d = problem.size
    n = problem.n
    dense = np.zeros((n, n))
    p = np.arange(n)
    r = problem.neighbours(p)
    np.add.at(dense, (np.repeat(p, r.shape[1]), r.ravel()), np.tile(problem.weight, n))
    return dense


@pytest.mark.parametrize("loss", [PRODUCT, ("box:3", "none", "product"),
                                  ("binomial:5", "box:3", "separate:0.25"),
                                  ("none", "gauss:2", "product")])
def test_loss_is_fast_loss_over_all_pairs(loss):
    # energy = sum over unordered pairs of W (top - |x - y|): FAST's loss up to an
    # affine map, with W symmetric (W(p, q) = W(q, p)) and no voxel paired with itself.
    problem, fixed, _ = _scalar((7, 6, 5), loss)
    dense = _dense_weights(problem)
    assert np.array_equal(dense, dense.T) and not dense.diagonal().any()
    v = fixed[:, 0].astype(np.int64)
    top = int(problem.table[0])
    brute = (dense * (top - np.abs(v[:, None] - v[None, :]))).sum() / 2
    assert problem.energy(fixed) == int(brute)


@pytest.mark.parametrize("make", [
    lambda: _scalar((7, 5, 3)),
    pytest.param(lambda: _scalar((13, 11, 4), ("box:255", "ema:0.01", "product")), marks=pytest.mark.slow),
    lambda: _scalar((16, 16, 1), ("gauss:64", "none", "product")),
    pytest.param(lambda: _vector((9, 7, 4), 3), marks=pytest.mark.slow),
    lambda: _vector((8, 8, 3), 2, ("box:5", "box:3", "separate:0.5"), "l1"),
])
def test_swap_delta_equals_full_loss_difference(make):
    problem, fixed, _ = make()
    w, h, d = problem.size
    bits = random_bits(3, 4, 200)
    p = (bits % np.uint64(problem.n)).astype(np.int64)
    q = (p // (w * h)) * (w * h) + ((bits >> np.uint64(32)) % np.uint64(w * h)).astype(np.int64)
    deltas = problem.deltas(fixed, p, q)
    before = problem.energy(fixed)
    for a, b, delta in zip(p, q, deltas):
        swapped = fixed.copy()
        swapped[[a, b]] = swapped[[b, a]]
        assert problem.energy(swapped) - before == delta


@pytest.mark.parametrize("make", [
    lambda: _scalar((1, 1, 1)), lambda: _scalar((7, 5, 3)), lambda: _scalar((16, 16, 1)),
    lambda: _scalar((13, 11, 4)), lambda: _scalar((5, 1, 4), ("box:9", "ema:0.5", "product")),
    lambda: _scalar((6, 7, 5), ("gauss:64", "box:255", "separate:0.7")),      # wider than the size
    lambda: _scalar((13, 11, 4), ranked=0), lambda: _scalar((2, 1, 3), ranked=1),
    pytest.param(lambda: _scalar((64, 64, 17), ("box:3", "ema:0.3", "product"), volume=True),
                 marks=pytest.mark.slow),                                  # shifted: ties
    lambda: _vector((7, 5, 3), 3), lambda: _vector((1, 9, 2), 2), lambda: _vector((6, 5, 1), 4),
    lambda: _vector((11, 9, 4), 1, ("binomial:3", "gauss:1", "product")),
])
def test_opencl_matches_reference(make):
    problem, fixed, ids = make()
    swaps = assert_steps_match(problem, fixed, ids, seed=11, steps=5, deltas_add_up=False)
    if problem.size[0] * problem.size[1] > 4 and len(problem.weight):
        assert swaps > 0


def test_ranked_partners_are_nearby_ranks_of_the_frame_and_follow_the_swaps():
    # Scalar losses draw partners of rank +-1..2^(RANKED-1) in p's frame (of random
    # pixels of a blue frame nearly none improves); the order they come from is
    # each frame's voxels by their ids, kept up to date by the swaps.
    from stbn.kernels.swap_optimizer_reference import rank_order
    problem, fixed, ids = _scalar((16, 12, 3))
    w, h, d = problem.size
    for step in range(3):
        p, q = problem.candidates(7, step, ids)
        assert (q // (w * h) == (p // (w * h))[:, None]).all()
        gap = np.abs(ids[q] - ids[p][:, None])
        assert ((gap >= 1) & (gap <= 1 << (RANKED - 1))).all() and len(np.unique(gap)) > 2
        assert len(problem.step(fixed, ids, 7, step)[0]) > 0
        order, slot = rank_order(problem, ids)
        assert (np.diff(ids[order].reshape(d, -1), axis=1) > 0).all()
        assert (order[slot + np.repeat(np.arange(d), w * h) * (w * h)] == np.arange(problem.n)).all()
    # at an end of the frame the offset is reflected: from rank 0 of 8 every offset
    # of 1..4 reaches a partner inside
    problem, fixed, ids = _scalar((8, 1, 1), ranked=3)
    ends = 0
    for step in range(100):
        p, q = problem.candidates(1, step, ids)
        assert (q != p[:, None]).all()
        ends += int(ids[p[0]] in (0, 7))
        assert ((ids[q] - ids[p][:, None]) * (1 if ids[p[0]] == 0 else -1) > 0).all() or ids[p[0]] not in (0, 7)
    assert ends > 10
    with pytest.raises(AssertionError, match="ids repeat"):
        rank_order(problem, np.zeros(8, dtype=np.int32))


def test_taps_are_symmetric_largest_first_and_fit_any_size():
    for size, loss in (((128, 128, 64), PRODUCT), ((3, 2, 1), ("box:255", "none", "product")),
                       ((1, 1, 9), ("gauss:64", "ema:0.001", "separate:1.0"))):
        dx, dy, dz, weight = loss_taps(size, *loss)
        assert (np.diff(weight) <= 0).all() and (weight > 0).all()
        key = {(int(a), int(b), int(c)): int(v) for a, b, c, v in zip(dx, dy, dz, weight)}
        w, h, d = size
        for (a, b, c), v in key.items():
            assert key[(-a) % w, (-b) % h, (-c) % d] == v and (a, b, c) != (0, 0, 0)
    # separate:1 keeps only the slice, separate:0 only the column
    assert not loss_taps((8, 8, 8), "gauss:1", "ema:0.1", "separate:1.0")[2].any()
    dx, dy, _, _ = loss_taps((8, 8, 8), "gauss:1", "ema:0.1", "separate:0.0")
    assert not dx.any() and not dy.any()


@pytest.mark.parametrize("size,loss", [
    ((1, 1, 1), PRODUCT), ((7, 5, 3), PRODUCT), ((16, 16, 1), ("box:3", "none", "product")),
    ((13, 11, 4), ("binomial:5", "ema:0.3", "separate:0.6")),
    ((5, 6, 7), ("gauss:64", "box:255", "product")),                   # wider than the size
])
def test_void_and_cluster_start_matches_reference(size, loss):
    # The scalar start: void and cluster whose energy is the loss's W (voxel included).
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks as device_ranks
    from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks
    taps = energy_taps(size, *loss)
    assert int(taps.weight.astype(np.int64).sum()) <= ENERGY_BUDGET + MAX_TAPS
    want = void_and_cluster_ranks(size, seed=3, taps=taps)
    got, _ = device_ranks(size, seed=3, taps=taps)
    np.testing.assert_array_equal(got, want)


@pytest.mark.slow
def test_optimisation_keeps_every_frame_and_lowers_the_loss():
    from stbn.kernels.swap_optimizer import optimise
    problem, fixed, ids = _scalar((24, 20, 8))
    before = problem.energy(fixed)
    out, out_ids, facts = optimise(problem, fixed.copy(), ids.copy(), 5, 300)
    assert problem.energy(out) < before and facts["swaps"] > 0
    frames = lambda a: np.sort(a.reshape(8, -1), axis=1)  # noqa: E731
    assert (frames(out_ids) == frames(ids)).all()


@pytest.mark.slow
def test_ranked_partners_lower_a_void_and_cluster_start_further():
    # From the scalar start (void and cluster with the loss's energy) partners of nearby
    # rank find far more than random pixels within the radius, in the same steps.
    from stbn.engines import slice_ranks
    from stbn.kernels.swap_optimizer import optimise
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    size = (24, 20, 8)
    ranks, _ = void_and_cluster_ranks(size, seed=2, taps=energy_taps(size, *PRODUCT))
    ranks = slice_ranks(ranks).reshape(-1)
    gains = {}
    for ranked in (RANKED, 0):
        problem = _scalar(size, ranked=ranked)[0]
        fixed = ranks.reshape(-1, 1) >> problem.shift
        out, _, facts = optimise(problem, fixed.copy(), ranks.copy(), 5, 96)
        gains[ranked] = problem.energy(fixed) - problem.energy(out)
    assert gains[RANKED] > 4 * max(gains[0], 1), gains


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.name != "mask.json"}


@pytest.mark.parametrize("flags", [
    ("scalar", "--size", "24x20x6", "--filter-xy", "gauss:1.3435", "--filter-z", "ema:0.1",
     "--iterations", "200", "--format", "npy"),
    ("unitvec", "--dim", "3", "--size", "17x13x5", "--filter-xy", "box:3", "--filter-z",
     "box:3", "--combine", "separate:0.5", "--iterations", "150", "--format", "png16"),
])
@pytest.mark.slow
def test_same_bytes_for_one_and_two_threads(tmp_path, cli, flags):
    runs = {}
    for threads in ("1", "2"):
        out = tmp_path / threads
        r = cli("generate", *flags, "-q", "-o", out, env={"POCL_MAX_PTHREAD_COUNT": threads})
        assert r.returncode == 0, r.stderr
        runs[threads] = _digests(out)
    assert runs["1"] == runs["2"] and runs["1"]
    record = json.loads((tmp_path / "1" / "mask.json").read_text())
    assert record["engine"]["swaps"] > 0 and record["filtered_error"]["error_last"] > 0
    if flags[0] == "scalar":
        mask = np.load(tmp_path / "1" / "mask.npy")
        frames = np.sort((mask.reshape(6, -1) * 480).round().astype(int), axis=1)
        assert (frames == np.arange(480)).all()          # flat: each frame a permutation


def test_report_shows_error_against_time(tmp_path, cli):
    r = cli("generate", "scalar", "--size", "16x16x4", "--filter-xy", "box:3", "--iterations",
            "64", "--format", "npy", "-o", tmp_path / "m", "--report")
    assert r.returncode == 0, r.stderr
    assert "box:3 + none" in r.stdout and "steps" in r.stdout
    points = json.loads((tmp_path / "m" / "mask.json").read_text())["engine"]["checkpoints"]
    assert [c["steps"] for c in points] == [0, 32, 64] and all("error_last" in c for c in points)


@pytest.mark.parametrize("flag,value,words", [
    ("--filter-xy", "box:4", "--filter-xy: box:N needs N odd"),
    ("--filter-xy", "ema:0.1", "--filter-xy: must be one of"),
    ("--filter-z", "ema:2", "--filter-z: ema:ALPHA needs ALPHA in (0, 1]"),
    ("--filter-z", "gauss:-1", "--filter-z: gauss:SIGMA needs SIGMA"),
    ("--combine", "separate:1.5", "--combine: must be product or separate:W"),
])
def test_bad_filter_flags_exit_2_with_one_line(tmp_path, cli, flag, value, words):
    for kind in ("scalar", "cosine"):
        r = cli("generate", kind, "--size", "8x8x2", flag, value, "-o", tmp_path / "m")
        assert r.returncode == 2 and words in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "m").exists()


@pytest.mark.parametrize("kind,flags", [
    ("scalar", ("--filter-xy", "box:1")), ("scalar", ("--filter-z", "box:1")),
    ("unitvec", ("--filter-xy", "binomial:1", "--iterations", "50")),
    ("cosine", ("--filter-xy", "gauss:1", "--filter-z", "ema:0.1", "--combine", "separate:0.0",
                "--iterations", "50")),                  # a column term on D = 1: no pair
])
@pytest.mark.slow
def test_filters_that_weigh_no_pair_give_todays_mask(tmp_path, cli, kind, flags):
    # Every arrangement is then as good: the kind's own engine runs, not a tie-broken
    # gradient.
    base = ("generate", kind, "--size", "12x10x1", "--format", "npy", "-q")
    extra = tuple(f for f in ("--iterations", "50") if kind != "scalar" and "--iterations" in flags)
    r = cli(*base, *flags, "-o", tmp_path / "f")
    assert r.returncode == 0, r.stderr
    r = cli(*base, *extra, "-o", tmp_path / "t")
    assert r.returncode == 0, r.stderr
    assert _digests(tmp_path / "f") == _digests(tmp_path / "t")


def test_scalar_schedule_needs_filters():
    from stbn.spec import SpecError, normalize
    assert normalize({"filter_z": "ema:0.1", "iterations": 10})["iterations"] == 10
    for field in ("iterations", "time_budget"):
        with pytest.raises(SpecError, match=f"^{field}: applies to scalar masks only with"):
            normalize({field: 5})


def test_filter_vocabulary_is_the_analysis_one():
    # What generation adapts to is what `stbn analyze --filter-xy/--filter-z` scores.
    assert str(filters.parse_xy("Gauss:1.34350")) == "gauss:1.3435"


def test_generated_scalar_mask_equals_the_numpy_pipeline(tmp_path):
    # generate(): void and cluster with the loss's energy, per-frame ranks, then the
    # swaps, all on the device; here the same from the NumPy references.
    from stbn.engines import slice_ranks
    from stbn.generate import generate
    from stbn.spec import request
    from stbn.kernels.swap_optimizer import CHECK_EVERY, STOP_SHARE
    from stbn.kernels.filter_loss import scalar_problem
    from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks
    from stbn.spec import normalize
    spec = normalize({"size": [9, 7, 3], "filter_xy": "binomial:3", "filter_z": "ema:0.2",
                      "iterations": 70, "seed": 4, "format": "npy"})
    generate(*request(spec), tmp_path / "m")
    got = np.load(tmp_path / "m" / "mask.npy")
    ranks = slice_ranks(void_and_cluster_ranks((9, 7, 3), seed=4, taps=energy_taps(
        (9, 7, 3), "binomial:3", "ema:0.2", "product")))
    plain = slice_ranks(void_and_cluster_ranks((9, 7, 3), seed=4))
    problem = scalar_problem(spec, 62)
    # The start: the lower loss of the two (the loss's own on a tie).
    if problem.energy(plain.reshape(-1, 1)) < problem.energy(ranks.reshape(-1, 1)):
        ranks = plain
    assert json.loads((tmp_path / "m" / "mask.json").read_text())["engine"]["start"] == (
        "plain STBN" if ranks is plain else "filter energy")
    fixed, ids = ranks.reshape(-1, 1) >> problem.shift, ranks.reshape(-1).copy()
    window = 0
    for step in range(70):
        window += len(problem.step(fixed, ids, 4, step)[0])
        if (step + 1) % CHECK_EVERY == 0:
            if window <= max(1, int(STOP_SHARE * problem.n)):
                break
            window = 0
    want = (ids.reshape(3, 7, 9) / 63.0).astype(np.float32)
    np.testing.assert_array_equal(got, want)
    assert not np.array_equal(ids, ranks.reshape(-1))           # the swaps did something


@pytest.mark.parametrize("filter_z", [pytest.param(z, marks=pytest.mark.slow) for z in ("ema:1e-41", "ema:5e-324", "gauss:0.0004")]
                         + ["gauss:1e-300"])
def test_tiny_temporal_widths_generate_and_analyze(tmp_path, cli, filter_z):
    # Issue 21: DivisionByZero / InvalidOperation (exit 1) before.
    out = tmp_path / "m"
    r = cli("generate", "scalar", "--size", "8x8x4", "--filter-z", filter_z, "--format", "npy",
            "-q", "-o", out)
    assert r.returncode == 0, r.stderr
    record = json.loads((out / "mask.json").read_text())
    assert record["filtered_error"]["error_last"] > 0
    r = cli("analyze", out, "--filter-z", filter_z)
    assert r.returncode == 0 and "error_last" in r.stdout, r.stderr


@pytest.mark.parametrize("flag,field", [("--filter-z", "filter_z"), ("--filter-xy", "filter_xy")])
def test_4d_size_names_the_filter_given(tmp_path, cli, flag, field):
    value = "ema:0.1" if field == "filter_z" else "box:3"
    r = cli("generate", "scalar", "--size", "8x8x4x4", flag, value, "-o", tmp_path / "m")
    assert r.returncode == 2 and r.stderr.strip() == (
        f"stbn: error: {flag}: filter-adapted masks need a 3-D size WxHxD, got 8x8x4x4"), r.stderr


def _plain_and_adapted(size, filter_xy, filter_z, combine, **extra):
    from stbn.engines import scalar_engine
    from stbn.spec import normalize
    base = {"size": list(size), "format": "npy", "seed": 3}
    plain = scalar_engine(normalize(base))["values"]
    adapted = scalar_engine(normalize({**base, "filter_xy": filter_xy, "filter_z": filter_z,
                                       "combine": combine, **extra}))
    return plain, adapted


@pytest.mark.parametrize("filter_xy,filter_z,combine", [
    ("none", "ema:0.1", "product"), ("none", "gauss:1", "product"), ("none", "box:8", "product"),
    ("gauss:1.3435", "ema:0.1", "separate:0.0"), ("box:3", "none", "product"),
    pytest.param("gauss:1.3435", "ema:0.1", "product", marks=pytest.mark.slow),
    pytest.param("binomial:3", "gauss:2", "product", marks=pytest.mark.slow),
])
def test_adapted_scalar_is_never_worse_than_plain_under_its_own_filters(filter_xy, filter_z, combine):
    # Issue 21: a loss that does not see space (filter_xy none, separate:0) gave ordered
    # ramps (lf_xy 3x white noise's) and 2.35x plain STBN's error under its own pair.
    from stbn import analysis
    from stbn.kernels.filter_loss import scalar_problem
    from stbn.spec import normalize
    size = (24, 24, 16)
    plain, adapted = _plain_and_adapted(size, filter_xy, filter_z, combine)
    values = adapted["values"]
    own = "none" if combine == "separate:0.0" else filter_xy      # separate:0: the temporal term alone
    error = lambda m: float(analysis.temporal_error(m, own, filter_z)[-1])  # noqa: E731
    assert error(values) <= error(plain), (adapted["start"], error(values), error(plain))
    assert analysis.lf_xy(values) <= analysis.lf_xy(analysis.white_noise(size, seed=1))
    # By construction: the loss of the result is at most plain STBN's.
    problem = scalar_problem(normalize({"size": list(size), "filter_xy": filter_xy,
                                        "filter_z": filter_z, "combine": combine}), 575)
    as_ranks = lambda m: np.rint(m * 576).astype(np.int32).reshape(-1, 1)  # noqa: E731
    assert problem.energy(as_ranks(values)) <= problem.energy(as_ranks(plain))
    if filter_xy == "none" or combine == "separate:0.0":
        ranks = np.rint(values * 576).astype(int)
        ramps = np.mean(np.abs(np.diff(ranks, axis=2)) == 1)
        assert ramps < 0.05            # neighbours with consecutive ranks: 1/3 before


def test_scalar_default_steps_and_checkpoints():
    # Filters give a default swap schedule (from the loss's size), reported at checkpoints.
    from stbn.spec import normalize
    assert normalize({})["iterations"] == 0
    assert normalize({"size": [64, 64, 16], "filter_z": "ema:0.1"})["iterations"] == 1024
    assert 0 < normalize({"size": [128, 128, 64], "filter_xy": "gauss:1.3435",
                          "filter_z": "ema:0.1"})["iterations"] < 1024
    assert normalize({"filter_xy": "box:1"})["iterations"] == 0           # weighs no pair
    assert normalize({"filter_z": "ema:0.1", "iterations": 0})["iterations"] == 0
    _, adapted = _plain_and_adapted((16, 16, 4), "none", "ema:0.1", "product")
    points = adapted["checkpoints"]
    steps = [c["steps"] for c in points]
    assert steps[:2] == [0, 32] and steps == sorted(set(steps)) and steps[-1] == adapted["steps"]
    assert all(b["energy"] <= a["energy"] for a, b in zip(points, points[1:]))


@pytest.mark.parametrize("kind,extra", [("unitvec", {"dim": 3}), ("cosine", {})])
def test_vector_kinds_with_a_temporal_filter_alone_start_from_plain(kind, extra):
    # A loss that does not see space starts from the kind's own STBN swaps (its frames
    # blue), then lowers the loss: never worse than plain STBN under its own pair.
    from stbn import analysis
    from stbn.engines import vector_engine
    from stbn.spec import normalize
    base = {"kind": kind, "size": [16, 16, 16], "format": "npy", "iterations": 300, **extra}
    plain = vector_engine(normalize(base))["values"]
    adapted = vector_engine(normalize({**base, "filter_z": "ema:0.1"}))
    error = lambda m: float(analysis.temporal_error(m, "none", "ema:0.1")[-1])  # noqa: E731
    assert adapted["start"] == "plain STBN" and adapted["plain"]["steps"] > 0
    assert error(adapted["values"]) < error(plain)
    white = analysis.lf_xy(vector_engine(normalize({**base, "iterations": 0, "start": "random"}))["values"])
    assert analysis.lf_xy(adapted["values"]) < white


@pytest.mark.slow
def test_scalar_time_budget_stops_the_swaps(tmp_path, cli):
    # The budget covers the start and the swaps; the checkpoints show the loss falling.
    r = cli("generate", "scalar", "--size", "32x32x8", "--filter-xy", "gauss:1.3435", "--filter-z",
            "ema:0.1", "--iterations", "100000", "--time-budget", "3", "--format", "npy", "-q",
            "-o", tmp_path / "m")
    assert r.returncode == 0, r.stderr
    record = json.loads((tmp_path / "m" / "mask.json").read_text())
    engine, timings = record["engine"], record["timings"]
    assert engine["stopped"] in ("time_budget", "converged") and engine["steps"] < 100000
    assert timings["start"] + timings["optimise"] < 3 + 60         # a window of steps at most
    assert [c["steps"] for c in engine["checkpoints"]][0] == 0


def test_start_energy_weighs_the_pairs_of_a_frame_more():
    # Void and cluster's energy: W with the pairs within a frame FRAME_WEIGHT times
    # heavier (with W itself the greedy ends at a higher loss); a W that does not see
    # space keeps its own recipe (STBN's spatial Gaussian as SPACE_SHARE).
    from stbn.kernels.filter_loss import FRAME_WEIGHT, _weights
    size = (16, 16, 8)
    weights = lambda t: {(int(a), int(b), int(c)): float(v) for a, b, c, v in zip(*t)}  # noqa: E731
    taps = lambda *loss: (lambda t: (t.dx, t.dy, t.dz, t.weight))(energy_taps(size, *loss))  # noqa: E731
    start = weights(taps(*PRODUCT))
    loss = weights(_weights(size, *PRODUCT))
    ratio = (start[1, 0, 0] / start[1, 0, 1]) / (loss[1, 0, 0] / loss[1, 0, 1])
    assert abs(ratio - FRAME_WEIGHT) < 1e-3
    assert abs((start[0, 0, 1] / start[0, 0, 2]) / (loss[0, 0, 1] / loss[0, 0, 2]) - 1) < 1e-3
    column = weights(taps("none", "ema:0.1", "product"))
    assert not any(dz for (dx, dy, dz) in column if dx or dy)      # space: STBN's, in the frame
