"""Scenes with 4-D masks (spp_axis = "w": the samples are the W axis) and stratified time:
plans, one-line errors for impossible combinations, and builds read back by pyktx2 and
OpenImageIO (layer = first_layer + frame, first_layer = sample * depth)."""
import json
import struct

import numpy as np
import pytest
from conftest import generate_members, run_cli
from test_scene_build import read_ktx2, read_oiio

from stbn import scene, textures
from stbn.scene_output import build
from stbn.stratified import strata

# 16x16 = 256 values a frame: unorm8 keeps every rank, so strata read back exactly.
MANIFEST = {"tile": [16, 16], "pass": [
    {"name": "grain", "sampling": "scalar", "spp": 3, "spp_axis": "w", "depth": 4},
    {"name": "jitter", "sampling": "scalar", "spp": 2, "spp_axis": "w", "axes": "2x2",
     "sigma_w": 1.2, "depth": 4},
    {"name": "dither", "sampling": "scalar", "time": "stratified", "depth": 8},
    {"name": "plain", "sampling": "scalar", "spp": 2, "depth": 4},      # independent masks
]}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fourd")
    plan = scene.plan(scene.parse(MANIFEST))
    return plan, generate_members(plan, tmp), tmp


def pass_of(plan, name):
    return next(p for p in plan["passes"] if p["name"] == name)


def test_plan_makes_one_4d_member_per_pass(made):
    plan, values, tmp = made
    specs = {m["readers"][0]: m["spec"] for m in plan["members"]}
    assert specs["grain"]["size"] == [16, 16, 4, 3] and specs["grain"]["axes"] == "2x1x1"
    assert specs["grain"]["sigma_w"] == specs["grain"]["sigma_z"]           # the spec's default
    assert specs["jitter"]["size"] == [16, 16, 4, 2] and specs["jitter"]["axes"] == "2x2"
    assert specs["jitter"]["sigma_w"] == 1.2
    assert specs["dither"]["time"] == "stratified" and specs["dither"]["size"] == [16, 16, 8]
    assert {"plain_s0", "plain_s1"} <= set(specs)        # spp without spp_axis: independent
    grain = pass_of(plan, "grain")
    assert grain["layers"] == 12 and grain["depth"] == 4 and grain["spp_axis"] == "w"
    assert [s["first_layer"] for s in grain["samples"]] == [0, 4, 8]
    assert len({s["key"] for s in grain["samples"]}) == 1
    tex = next(t for t in plan["textures"] if t["name"] == grain["samples"][0]["texture"])
    assert tex["layers"] == 12
    assert any("W axis of one 4-D mask (axes 2x1x1" in n for n in plan["notes"])
    # values_of of a 4-D member: (T * D, H, W, 1), layer t * D + z
    key = grain["samples"][0]["key"]
    mask = np.load(tmp / key / "mask.npy")
    assert mask.shape == (3, 4, 16, 16)
    np.testing.assert_array_equal(values[key][..., 0], mask.reshape(12, 16, 16))


def sample_layers(layers, sample, frames):
    first = sample["first_layer"]
    return layers[first:first + frames]


def expected(plan, values, sample, frames):
    v = values[sample["key"]]
    first = sample.get("first_layer", 0)
    storage = next(t["storage"] for t in plan["textures"] if t["name"] == sample["texture"])
    return textures.encode(v[first:first + frames], storage)


@pytest.mark.parametrize("layout", ["ktx2", "dds", "stack-png", "slices"])
def test_build_reads_back_sample_major(made, tmp_path, layout):
    _, values, _ = made
    plan = scene.plan(scene.parse({**MANIFEST, "layout": layout}))
    out = tmp_path / layout
    record = build(plan, out, lambda m: values[m["key"]])
    assert json.loads((out / "scene.json").read_text()) == record
    for p in record["passes"]:
        src = pass_of(plan, p["name"])
        for sample, s in zip(p["samples"], src["samples"]):
            w, h = p["size"]
            files = [out / f for f in sample["files"]]
            if layout == "ktx2":
                k, layers = read_ktx2(files[0])
                assert k.layerCount == p["layers"]
            elif layout == "dds":          # the DX10 layout (OpenImageIO reads no R8 arrays)
                data = files[0].read_bytes()
                fmt = textures.FORMATS[sample["format"]]
                assert data[84:88] == b"DX10" and struct.unpack_from("<5I", data, 128) == \
                    (fmt[1], 3, 0, p["layers"], 0)
                layers = np.frombuffer(data[148:], dtype=np.dtype(fmt[3]).newbyteorder("<"))
                layers = layers.reshape(p["layers"], h, w, fmt[2])
            elif layout == "stack-png":
                layers = read_oiio(files[0]).reshape(p["layers"], h, w, -1)
            else:
                assert len(files) == p["layers"]
                layers = np.stack([read_oiio(f) for f in files])
            got = sample_layers(layers, sample, p["frames"])[..., ["rgba".index(c) for c in sample["channels"]]]
            np.testing.assert_array_equal(got, expected(plan, values, s, p["frames"]))
    grain = pass_of(record, "grain")
    assert grain["frames"] == 4 and grain["layers"] == 12 and grain["spp_axis"] == "w"
    assert [s["first_layer"] for s in grain["samples"]] == [0, 4, 8]
    assert "first_layer + frame mod 4" in grain["index"] and "first_layer = sample * 4" in grain["index"] \
        if layout != "stack-png" else "row = (first_layer + frame mod 4) * 16" in grain["index"]
    plain = pass_of(record, "plain")
    assert plain["spp_axis"] == "none" and [s["first_layer"] for s in plain["samples"]] == [0, 0]


def test_stratified_pass_keeps_its_strata_in_the_texture(made, tmp_path):
    _, values, _ = made
    plan = scene.plan(scene.parse(MANIFEST))
    record = build(plan, tmp_path / "s", lambda m: values[m["key"]])
    dither = pass_of(record, "dither")
    sample = dither["samples"][0]
    _, layers = read_ktx2(tmp_path / "s" / sample["files"][0])
    q = layers[..., "rgba".index(sample["channels"])].astype(np.int64)     # unorm8: rank exactly
    assert q.shape == (8, 16, 16)
    for frame in q:
        assert np.array_equal(np.sort(frame.ravel()), np.arange(256))
    s = strata(q / 256.0).reshape(8, -1)
    assert (np.sort(s, axis=0) == np.arange(8)[:, None]).all()


BAD = [
    ({"sampling": "unitvec2", "spp": 2, "spp_axis": "w"},
     "pass p: spp_axis: a 4-D mask (samples along W) is scalar only, got unitvec2"),
    ({"sampling": "scalar", "spp_axis": "w"},
     "pass p: spp_axis: w makes sample s the W index s: needs spp > 1, got spp 1"),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "time": "stratified"},
     'pass p: time: stratified masks are 3-D; spp_axis = "w" makes a 4-D one (use one of the two)'),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "filter_z": "ema:0.1"},
     'pass p: filter_z: filter-adapted masks are 3-D; with spp_axis = "w" (a 4-D mask) set '
     'filter_xy and filter_z to none and the frames with depth'),
    ({"sampling": "scalar", "spp": 2, "axes": "2x2"},
     'pass p: axes: applies only with spp_axis = "w" (a 4-D mask)'),
    ({"sampling": "scalar", "sigma_w": 1.0},
     'pass p: sigma_w: applies only with spp_axis = "w" (a 4-D mask)'),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "z"},
     "pass p: spp_axis: must be one of none, w, got 'z'"),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "axes": "3x1"},
     "pass p: axes: must be one of 2x1x1, 2x2, got '3x1'"),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "sigma_w": 9},
     "pass p: sigma_w: must be in [0.7, 6], got 9"),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "sigma_w": "wide"},
     "pass p: sigma_w: must be a number, got 'wide'"),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "sigma_w": None},
     "pass p: sigma_w: must be a number, got None"),
    ({"sampling": "scalar", "spp": 2, "spp_axis": "w", "sigma_w": True},
     "pass p: sigma_w: must be a number, got True"),
    ({"sampling": "scalar", "time": "stratified", "depth": 3, "tile": [5, 5]},
     "pass p: time: stratified needs D to divide W*H (D strata of equal size per frame), "
     "got 5*5 = 25 and D = 3"),
]


@pytest.mark.parametrize("fields,line", BAD)
def test_impossible_combinations_are_one_line(fields, line):
    with pytest.raises(scene.SceneError) as e:
        scene.plan(scene.parse({"tile": [16, 16], "pass": [{"name": "p", **fields}]}))
    assert str(e.value) == line


def test_cli_refuses_them_with_exit_2_nothing_written(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[[pass]]\nname = "p"\nsampling = "cosine"\nspp = 2\nspp_axis = "w"\n')
    for cmd in ("plan", "build"):
        extra = ["-o", str(tmp_path / "out")] if cmd == "build" else []
        r = run_cli("scene", cmd, path, *extra)
        assert r.returncode == 2 and r.stderr.strip() == \
            "stbn: error: pass p: spp_axis: a 4-D mask (samples along W) is scalar only, got cosine"
    assert not (tmp_path / "out").exists()


def test_help_lists_the_fields():
    r = run_cli("scene", "plan", "--help")
    assert r.returncode == 0
    for name in ("spp_axis", "axes", "sigma_w", "time"):
        assert f"\n  {name} " in r.stdout


def test_the_multisample_example():
    import pathlib
    path = pathlib.Path(__file__).resolve().parent.parent / "examples" / "multisample.toml"
    plan = scene.plan(scene.parse(scene.load(path)))
    sizes = {m["readers"][0]: m["spec"]["size"] for m in plan["members"]}
    assert sizes == {"lights": [64, 64, 16, 4], "lens": [64, 64, 8, 2], "alpha": [64, 64, 16]}
    assert pass_of(plan, "lights")["layers"] == 64 and pass_of(plan, "lens")["layers"] == 16
    assert next(m for m in plan["members"] if m["readers"] == ["alpha"])["spec"]["time"] == "stratified"
