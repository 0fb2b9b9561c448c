"""4-D scalar masks (2x1x1, 2x2), stratified time and thresholded point sets (issue 11):
engine against the NumPy reference, spec combinations, files, analysis and `stbn points`."""
import json

import numpy as np
import pytest
from conftest import run_cli

from stbn import analysis, points
from stbn.generate import generate
from stbn.kernels.taps import ENERGY_BUDGET, energy_taps
from stbn.kernels.void_and_cluster import void_and_cluster_ranks
from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks as reference_ranks
from stbn.masks import load_mask
from stbn import stratified
from stbn.spec import SpecError, normalize, request, spec_key
from stbn.stratified import strata

CASES = [
    # size, axes, sigma_xy, sigma_z, sigma_w, density, seed
    ((1, 1, 1, 1), "2x1x1", 1.9, 1.9, 1.9, 0.1, 0),
    ((1, 1, 1, 2), "2x2", 1.9, 1.9, 1.9, 0.1, 0),
    ((3, 5, 2, 3), "2x1x1", 1.9, 1.9, 1.9, 0.1, 0),
    ((3, 5, 2, 3), "2x2", 1.9, 1.9, 1.9, 0.1, 0),
    ((7, 4, 3, 2), "2x1x1", 1.9, 1.9, 1.9, 0.1, 1),
    ((7, 4, 3, 2), "2x2", 1.9, 1.9, 1.9, 0.1, 1),
    ((1, 17, 1, 5), "2x1x1", 1.9, 1.9, 1.9, 0.1, 2),     # one pixel wide, D = 1
    ((13, 7, 3, 5), "2x2", 1.5, 2.5, 0.7, 0.25, 3),      # primes, tiny sigma_w
    pytest.param((16, 16, 4, 3), "2x1x1", 0.7, 6.0, 6.0, 0.5, 4, marks=pytest.mark.slow),    # sigma bounds
    ((8, 8, 16, 2), "2x2", 1.9, 1.9, 1.9, 0.1, 5),       # ZW longer than the kernel
]


def is_permutation(a):
    return np.array_equal(np.sort(a.ravel()), np.arange(a.size))


@pytest.mark.parametrize("size,axes,sxy,sz,sw,density,seed", CASES)
def test_opencl_matches_reference_4d(size, axes, sxy, sz, sw, density, seed, device):
    got, _ = void_and_cluster_ranks(size, sxy, sz, density, seed, device=device, sigma_w=sw, axes=axes)
    want = reference_ranks(size, sxy, sz, density, seed, sigma_w=sw, axes=axes)
    assert got.shape == tuple(size[::-1]) and is_permutation(got)
    np.testing.assert_array_equal(got, want)


def test_work_group_size_does_not_change_4d_ranks(device):
    size = (8, 8, 4, 3)
    want = reference_ranks(size, sigma_w=1.9, axes="2x2")
    got, facts = void_and_cluster_ranks(size, group_size=64, device=device, sigma_w=1.9, axes="2x2")
    assert facts["work_group_size"] == 64
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("axes", ["2x1x1", "2x2"])
@pytest.mark.parametrize("size", [(32, 32, 16, 8), (4, 4, 2, 3), (3, 1, 1, 2), (16, 16, 1, 64)])
def test_4d_taps_symmetric_distinct_and_in_budget(size, axes):
    taps = energy_taps(size, 1.9, 2.5, 1.3, axes)
    assert taps.weight.min() > 0
    assert int(taps.weight.astype(np.int64).sum()) <= ENERGY_BUDGET + taps.count
    w, h, d, t = size
    table = {(int(a), int(b), int(c), int(e)): int(k)
             for a, b, c, e, k in zip(taps.dx, taps.dy, taps.dz, taps.dt, taps.weight)}
    assert len(table) == taps.count and max(table, key=table.get) == (0, 0, 0, 0)
    for (x, y, z, u), k in table.items():
        assert table[(-x % w, -y % h, -z % d, -u % t)] == k
        if axes == "2x1x1":         # slice, Z column or W column: never two of them
            assert sum(map(bool, (x or y, z, u))) <= 1
        else:                       # slice or ZW plane
            assert not ((x or y) and (z or u))


@pytest.mark.parametrize("axes", ["2x1x1", "2x2", None])
def test_one_frame_along_w_is_the_3d_energy(axes):
    a, b = energy_taps((16, 8, 5), 1.9, 2.2), energy_taps((16, 8, 5, 1), 1.9, 2.2, 3.0, axes)
    for name in ("dx", "dy", "dz", "weight"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not b.dt.any()


def test_3d_taps_are_unchanged():
    """Pinned from the 3-D engine before the 4th axis: no existing spec's bytes change
    (ENGINE_VERSION stays)."""
    for size, sigma, count, total in (((64, 64, 16), (1.9, 1.9), 163, 1073741829),
                                      ((13, 7, 3), (6.0, 0.7), 93, 1073741820)):
        taps = energy_taps(size, *sigma)
        assert (taps.count, int(taps.weight.astype(np.int64).sum())) == (count, total)


# -- spec --------------------------------------------------------------------------------

def test_spec_4d_defaults_and_3d_keys_unchanged():
    three = normalize({"size": [16, 16, 4]})
    assert "axes" not in three and "sigma_w" not in three and "time" not in three
    assert spec_key({"size": "16x16x4x1"}) == spec_key({"size": [16, 16, 4]}) == spec_key({"size": "16x16x4", "time": "blue"})
    four = normalize({"size": "16x16x4x3", "sigma": 2.5})
    assert four["size"] == [16, 16, 4, 3] and four["axes"] == "2x1x1" and four["sigma_w"] == 2.5
    assert spec_key(four) != spec_key({**four, "axes": "2x2"})


@pytest.mark.parametrize("raw,line", [
    ({"axes": "2x2"}, "axes: needs a 4-D size WxHxDxT with T > 1, got 64x64x16"),
    ({"size": "8x8x4x1", "axes": "2x2"}, "axes: needs a 4-D size WxHxDxT with T > 1, got 8x8x4"),
    ({"sigma_w": 1.9}, "sigma_w: needs a 4-D size WxHxDxT with T > 1, got 64x64x16"),
    ({"size": "8x8x4x2", "sigma_w": 0.5}, "sigma_w: must be in [0.7, 6], got 0.5"),
    ({"size": "8x8x4x2", "axes": "2x1"}, "axes: must be one of 2x1x1, 2x2, got '2x1'"),
    ({"size": "8x8x4x2", "time": "stratified"}, "time: stratified needs a 3-D size WxHxD, got 8x8x4x2"),
    ({"size": "5x5x3", "time": "stratified"},
     "time: stratified needs D to divide W*H (D strata of equal size per frame), got 5*5 = 25 and D = 3"),
    ({"time": "stratified", "ranks": "volume"}, "ranks: stratified masks are ranked per frame: must be slice, got 'volume'"),
    ({"time": "later"}, "time: must be one of blue, stratified, got 'later'"),
    ({"time": "stratified", "density": 0.2},
     "density: stratified masks have no initial pattern: must be 0.1 (the default), got 0.2"),
    ({"size": "4096x4096x2", "time": "stratified"},
     "size: stratified at 4096x4096x2 would take about 115 min on a 2-core CPU (at most 20 min): "
     "lower the size"),
    ({"size": "8x8x4x2x2"}, "size: must be WxHxD or WxHxDxT with integers, got '8x8x4x2x2'"),
    ({"size": [4096, 4096, 2, 2]}, "size: W*H*D*T must be at most 33554432, got 67108864"),
    ({"kind": "vector", "size": "8x8x4x2"}, "size: 4-D sizes (WxHxDxT) are for scalar masks, got kind vector"),
    ({"size": "8x8x4x2", "filter_xy": "gauss:1"}, "filter_xy: filter-adapted masks need a 3-D size WxHxD, got 8x8x4x2"),
])
def test_spec_refuses_impossible_combinations(raw, line):
    with pytest.raises(SpecError) as e:
        normalize(raw)
    assert str(e.value) == line


def test_cli_bad_combination_is_one_line_exit_2(tmp_path):
    r = run_cli("generate", "scalar", "--size", "8x8x4", "--axes", "2x2", "-o", tmp_path / "m")
    assert r.returncode == 2 and r.stderr.strip() == "stbn: error: --axes: needs a 4-D size WxHxDxT with T > 1, got 8x8x4"
    assert not (tmp_path / "m").exists()


# -- files and analysis --------------------------------------------------------------------

@pytest.mark.parametrize("axes", ["2x1x1", "2x2"])
def test_4d_files_frame_order_and_slice_permutations(tmp_path, axes):
    spec = {"size": [8, 6, 3, 2], "axes": axes, "format": "npy"}
    record = generate(*request(spec), tmp_path / "n")
    v = np.load(tmp_path / "n" / "mask.npy")
    assert v.shape == (2, 3, 6, 8) and v.dtype == np.float32
    for frame in v.reshape(-1, 6, 8):                 # every XY slice exact
        assert is_permutation(np.round(frame * 48).astype(int))
    assert "(z, w) = (k % D, k // D)" in record["frame_order"]
    assert json.loads((tmp_path / "n" / "mask.json").read_text())["frame_order"] == record["frame_order"]
    png = generate(*request({**spec, "format": "png16"}), tmp_path / "p")
    assert len(png["files"]) == 6
    frames = load_mask(tmp_path / "p")
    np.testing.assert_array_equal(frames.reshape(v.shape), np.floor(v.astype(np.float64) * 65536) / 65536)
    ranks, _ = void_and_cluster_ranks((8, 6, 3, 2), sigma_w=1.9, axes=axes)
    vol = generate(*request({**spec, "ranks": "volume"}), tmp_path / "v")
    np.testing.assert_array_equal(np.load(tmp_path / "v" / "mask.npy"), (ranks / 288.0).astype(np.float32))
    assert vol["quality"]["histogram_deviation"] is not None


@pytest.mark.slow
def test_4d_quality_beats_white_noise_on_each_axis(tmp_path):
    record = generate(*request({"size": [16, 16, 16, 16], "axes": "2x1x1", "format": "npy"}), tmp_path / "a")
    q, white = record["quality"], analysis.quality_4d(analysis.white_noise((16, 16, 16, 16)))
    for name in ("lf_xy", "lf_z", "lf_w", "lf_zw"):
        assert q[name] < white[name] / 3, (name, q[name], white[name])
    two = generate(*request({"size": [16, 16, 16, 16], "axes": "2x2", "format": "npy"}), tmp_path / "b")["quality"]
    assert two["lf_zw"] < white["lf_zw"] / 3 and two["lf_xy"] < white["lf_xy"] / 3
    r = run_cli("analyze", tmp_path / "b", "--json")
    assert r.returncode == 0, r.stderr
    shown = json.loads(r.stdout)
    assert shown["shape"] == [16, 16, 16, 16] and shown["quality"]["lf_zw"] == pytest.approx(two["lf_zw"])
    r = run_cli("analyze", tmp_path / "b", "--filter-xy", "box:3")
    assert r.returncode == 2 and r.stderr.strip() == \
        "stbn: error: --filter-xy: applies to 3-D masks; this one is 4-D [16, 16, 16, 16]"


@pytest.mark.slow
def test_4d_and_stratified_bytes_do_not_depend_on_threads(tmp_path):
    out = {}
    for threads in ("1", "2"):
        for name, flags in (("four", ["--size", "12x10x4x3", "--axes", "2x2"]),
                            ("strat", ["--size", "12x10x6", "--time", "stratified"])):
            folder = tmp_path / f"{name}{threads}"
            r = run_cli("generate", "scalar", *flags, "--format", "npy", "-q", "-o", folder,
                        env={"POCL_MAX_PTHREAD_COUNT": threads})
            assert r.returncode == 0, r.stderr
            out[name, threads] = (folder / "mask.npy").read_bytes()
    assert out["four", "1"] == out["four", "2"] and out["strat", "1"] == out["strat", "2"]


# -- stratified ---------------------------------------------------------------------------

def check_stratified(values):
    d, h, w = values.shape
    for frame in values:
        assert is_permutation(np.round(frame * h * w).astype(int))
    s = strata(values).reshape(d, -1)
    assert (np.sort(s, axis=0) == np.arange(d)[:, None]).all()     # one value per stratum


@pytest.mark.parametrize("size", [[1, 1, 1], [2, 2, 4], [7, 3, 1], [6, 5, 3], [1, 16, 8], [16, 16, 8]])
def test_stratified_edges(tmp_path, size):
    record = generate(*request({"size": size, "time": "stratified", "format": "npy"}), tmp_path / "s")
    check_stratified(np.load(tmp_path / "s" / "mask.npy").astype(np.float64))
    assert record["spec"]["time"] == "stratified"


def test_stratified_is_as_blue_as_plain_stbn(tmp_path):
    """Issue 11's target: lf_xy within 1.5x of plain STBN of the same size and seed."""
    record = generate(*request({"size": [32, 32, 16], "time": "stratified", "format": "npy"}), tmp_path / "s")
    v = np.load(tmp_path / "s" / "mask.npy").astype(np.float64)
    check_stratified(v)
    plain = generate(*request({"size": [32, 32, 16], "format": "npy"}), tmp_path / "p")["quality"]
    assert analysis.lf_xy(v) < 1.5 * plain["lf_xy"]
    white = analysis.white_noise((32, 32, 16))
    assert analysis.lf_z(v) < analysis.lf_z(white) / 10
    assert "construction" in record["engine"] and "augmenting_paths" in record["engine"]


STRATIFIED_CASES = [((1, 1, 1), 1.9, 1.9, 0), ((2, 2, 4), 1.9, 1.9, 0), ((7, 3, 1), 1.9, 1.9, 1),
                    ((6, 5, 3), 1.9, 1.9, 2), ((1, 16, 8), 1.9, 1.9, 3), ((3, 1, 3), 0.7, 6.0, 4),
                    ((12, 10, 6), 6.0, 0.7, 5), ((16, 16, 16), 1.9, 1.9, 6)]


def test_stratified_engine_matches_its_reference(device):
    """The OpenCL engine (row and frame minima) picks the same voxels as the NumPy full
    scan, also through the augmenting paths (some of these cases need them)."""
    paths = 0
    for size, sxy, sz, seed in STRATIFIED_CASES:
        got, facts = stratified.stratified_ranks({"size": list(size), "sigma_xy": sxy, "sigma_z": sz,
                                                  "seed": seed}, device=device)
        want = stratified.reference_ranks(size, sxy, sz, seed)
        assert got.dtype == np.int32 and np.array_equal(got, want), size
        check_stratified(got / float(size[0] * size[1]))
        paths += facts["augmenting_paths"]
    assert paths > 0


# -- points -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def mask_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pts") / "m"
    generate(*request({"size": [32, 32, 16], "format": "npy"}), folder)
    return folder


@pytest.mark.parametrize("fmt", ["csv", "npy", "json"])
def test_points_formats_hold_the_thresholded_pixels(mask_dir, tmp_path, fmt):
    out = tmp_path / f"p.{fmt}"
    r = run_cli("points", mask_dir, "--density", "0.2", "--format", fmt, "-o", out)
    assert r.returncode == 0, r.stderr
    v = np.load(mask_dir / "mask.npy")
    want = sorted((int(z), int(x), int(y)) for z, y, x in zip(*np.nonzero(v < 0.2)))
    if fmt == "csv":
        lines = out.read_text().splitlines()
        assert lines[0] == "frame,x,y"
        got = [tuple(map(int, line.split(","))) for line in lines[1:]]
    elif fmt == "npy":
        got = [tuple(row) for row in np.load(out).tolist()]
    else:
        body = json.loads(out.read_text())
        assert len(body["frames"]) == 16 and body["quality"]["density"] == 0.2
        got = [(z, x, y) for z, frame in enumerate(body["frames"]) for x, y in frame]
    assert sorted(got) == want and len(want) == 205 * 16       # ranks 0..204 of 1024
    assert [p.name for p in tmp_path.iterdir()] == [out.name]      # nothing half-written left
    assert "white" in r.stdout and "nn_mean" in r.stdout


def test_points_figures_are_blue_against_white(mask_dir):
    on = points.threshold(np.load(mask_dir / "mask.npy"), 0.1)
    q = points.quality(on, 0.1, 16)
    mask, white = q["mask"], q["white"]
    assert mask["nn_mean"] > 1.2 * white["nn_mean"] and mask["lf_xy"] < white["lf_xy"] / 5
    assert mask["gap_std"] < 0.8 * white["gap_std"] and abs(mask["gap_mean"] - 10) < 1
    assert q["points"] == int(on.sum()) and white["nn_min"] >= 1


@pytest.mark.slow
def test_nearest_distances_both_ways_agree():
    rng = np.random.default_rng(0)
    for shape, p in (((13, 7), 0.3), ((40, 40), 0.5), ((1, 1), 1.0), ((5, 1), 0.9), ((9, 9), 0.02)):
        frame = rng.random(shape) < p
        pts = np.argwhere(frame)
        h, w = shape
        brute = [min((np.hypot(min(abs(a - c), h - abs(a - c)), min(abs(b - e), w - abs(b - e)))
                      for j, (c, e) in enumerate(pts) if j != i), default=np.inf)
                 for i, (a, b) in enumerate(pts)]
        np.testing.assert_allclose(points._frame_nearest(frame), brute)
        saved, points.PAIRWISE = points.PAIRWISE, 0
        try:
            np.testing.assert_allclose(points._frame_nearest(frame), brute)
        finally:
            points.PAIRWISE = saved


@pytest.mark.slow
def test_points_of_4d_and_tiny_masks(tmp_path):
    generate(*request({"size": [6, 4, 3, 2], "axes": "2x2", "format": "png16"}), tmp_path / "f")
    r = run_cli("points", tmp_path / "f", "--density", "0.5", "--format", "npy")
    assert r.returncode == 0, r.stderr
    rows = np.load(tmp_path / "f" / "points.npy")
    assert rows.shape == (6 * 12, 3) and set(rows[:, 0]) == set(range(6))
    generate(*request({"size": [1, 1, 1], "format": "npy"}), tmp_path / "one")
    r = run_cli("points", tmp_path / "one", "--density", "1")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "one" / "points.csv").read_text() == "frame,x,y\n0,0,0\n"


@pytest.mark.parametrize("args,line", [
    (["--density", "0"], "--density: must be in (0, 1], got '0'"),
    (["--density", "nan"], "--density: must be in (0, 1], got 'nan'"),
    (["--density", "x"], "--density: must be in (0, 1], got 'x'"),
    (["--density", "0.1", "--format", "xml"], None),
])
def test_points_bad_input_exit_2_one_line(mask_dir, args, line):
    r = run_cli("points", mask_dir, *args, "-o", mask_dir / "never.csv")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    if line:
        assert r.stderr.strip() == f"stbn: error: {line}"
    assert not (mask_dir / "never.csv").exists()


@pytest.mark.slow
def test_points_bad_paths(tmp_path, mask_dir):
    r = run_cli("points", tmp_path / "missing", "--density", "0.1")
    assert r.returncode == 2 and r.stderr.strip() == f"stbn: error: path: {tmp_path / 'missing'} does not exist"
    r = run_cli("points", mask_dir, "--density", "0.1", "-o", tmp_path)
    assert r.returncode == 2 and "must be a file in an existing folder" in r.stderr
    generate(*request({"kind": "unitvec", "size": [4, 4, 2], "iterations": 10, "format": "npy"}), tmp_path / "vec")
    r = run_cli("points", tmp_path / "vec", "--density", "0.1")
    assert r.returncode == 2 and "points need a scalar mask, got kind unitvec" in r.stderr


def test_scene_passes_take_stratified_time():
    from stbn import scene
    parsed = scene.parse({"tile": [16, 16], "pass": [
        {"name": "st", "sampling": "scalar", "time": "stratified", "depth": 8}]})
    spec = scene.plan(parsed)["members"][0]["spec"]
    assert spec["time"] == "stratified" and spec["size"] == [16, 16, 8]
    with pytest.raises(scene.SceneError) as e:
        scene.plan(scene.parse({"tile": [5, 5], "pass": [
            {"name": "st", "sampling": "scalar", "time": "stratified", "depth": 4}]}))
    assert "time" in str(e.value) and "D to divide W*H" in str(e.value)
    with pytest.raises(scene.SceneError) as e:
        scene.parse({"tile": [16, 16], "pass": [{"name": "v", "sampling": "unitvec2", "time": "stratified"}]})
    assert str(e.value).endswith("time: applies only to scalar sampling, got unitvec2")
    plain = scene.plan(scene.parse({"tile": [16, 16], "pass": [{"name": "p", "sampling": "scalar", "depth": 8}]}))
    assert "time" not in plain["members"][0]["spec"]
