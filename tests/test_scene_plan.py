"""Scene manifests and plans: the rules (depth, channels, bits, spp, sharing, packing)
and hostile manifests. Nothing here generates a mask."""
import json
import pathlib

import pytest

from stbn import filters, scene
from stbn.scene_output import describe
from stbn.spec import normalize, spec_key


def plan_of(passes, **top):
    return scene.plan(scene.parse({"tile": [16, 16], **top, "pass": passes}))


def one(**fields):
    return plan_of([{"name": "p", "sampling": "scalar", **fields}])


@pytest.mark.parametrize("filter_z,depth", [
    ("none", 1), ("ema:1", 1), ("ema:0.5", 8), ("ema:0.1", 32), ("ema:0.05", 64),
    ("ema:0.01", 64), ("box:1", 1), ("box:5", 8), ("box:9", 16), ("gauss:1", 16),
])
def test_depth_follows_the_temporal_filter(filter_z, depth):
    p = one(filter_z=filter_z)
    assert p["passes"][0]["depth"] == depth
    assert p["members"][0]["spec"]["size"] == [16, 16, depth]
    assert p["members"][0]["spec"]["filter_z"] == str(filters.parse_z(filter_z))   # canonical text


def test_ema_window_is_the_frames_holding_95_percent():
    # ema:0.1 -> (1 - 0.9^29) = 0.953 >= 0.95 > 1 - 0.9^28: 29 frames, rounded up to 32.
    assert scene.depth_rule("ema:0.1", 1024)[0] == 32 and "29 frame" in scene.depth_rule("ema:0.1", 1024)[1]
    assert scene.depth_rule("ema:0.01", 1024)[0] == 512          # 299 frames
    assert scene.depth_rule("ema:0.01", 100) == (100, scene.depth_rule("ema:0.01", 100)[1])
    assert "capped" in scene.depth_rule("ema:0.01", 100)[1]
    assert one(filter_z="ema:0.01", depth=3)["passes"][0]["depth"] == 3   # the pass's own depth wins


def test_filters_go_into_every_member_spec():
    p = plan_of([{"name": "ao", "sampling": "cosine", "spp": 2, "filter_xy": "gauss:1.3435",
                  "filter_z": "ema:0.1", "combine": "separate:0.5"}])
    for m in p["members"]:
        assert (m["spec"]["filter_xy"], m["spec"]["filter_z"], m["spec"]["combine"]) == \
            ("gauss:1.3435", "ema:0.1", "separate:0.5")
        assert m["key"] == spec_key(m["spec"])


def test_filtered_vector_members_get_fewer_swap_steps():
    p = plan_of([{"name": "ao", "sampling": "cosine", "filter_z": "ema:0.1"},
                 {"name": "sh", "sampling": "unitvec2"},
                 {"name": "d", "sampling": "scalar", "filter_z": "ema:0.1"}])
    steps = {m["readers"][0]: m["spec"]["iterations"] for m in p["members"]}
    scalar = normalize({"size": [16, 16, 32], "filter_z": "ema:0.1"})["iterations"]
    assert steps == {"ao": scene.FILTERED_VECTOR_STEPS, "sh": 4000, "d": scalar} and scalar > 0
    assert f"pass ao: filter-adapted cosine mask with {scene.FILTERED_VECTOR_STEPS} swap steps" in \
        "\n".join(p["notes"])
    assert not any(n.startswith("pass sh: filter-adapted") for n in p["notes"])
    assert f"{scene.FILTERED_VECTOR_STEPS} swap steps, " in "\n".join(describe(p))


def test_member_key_is_the_plain_mask_key():
    p = one(depth=4)
    plain = normalize({"kind": "scalar", "size": [16, 16, 4], "format": "npy"})
    assert p["members"][0]["key"] == spec_key(plain)


@pytest.mark.parametrize("sampling,channels,fmt", [
    ("scalar", 1, "R8"), ("vector2", 2, "RG8"), ("unitvec2", 2, "RG8"), ("vector3", 3, "RGBA8"),
    ("unitvec3", 3, "RGBA8"), ("hemisphere", 3, "RGBA8"), ("cosine", 3, "RGBA8"), ("vector4", 4, "RGBA8"),
])
def test_only_used_channels(sampling, channels, fmt):
    p = plan_of([{"name": "p", "sampling": sampling}])
    t, = p["textures"]
    assert t["format"] == fmt and len([c for c in t["channels"] if c]) == channels
    assert t["bytes"] == 16 * 16 * 1 * {1: 1, 2: 2, 3: 4, 4: 4}[channels]
    assert t["padding"] == (1 if channels == 3 else 0)


def test_png_layouts_store_three_channels_without_padding():
    t, = plan_of([{"name": "p", "sampling": "unitvec3"}], layout="stack-png")["textures"]
    assert t["padding"] == 0 and len(t["channels"]) == 3 and t["bytes"] == 16 * 16 * 3


@pytest.mark.parametrize("fields,tile,storage", [
    ({}, [16, 16], "unorm8"), ({"bits": 1}, [16, 16], "unorm8"), ({"bits": 9}, [16, 16], "unorm8"),
    ({"bits": 9}, [32, 32], "unorm16"), ({"bits": 16}, [256, 256], "unorm16"),
    ({"bits": 16}, [15, 17], "unorm8"),      # 255 values fit in 8 bits
    ({"encoding": "float", "bits": 11}, [256, 256], "half"),
    ({"encoding": "float", "bits": 12}, [256, 256], "float"),
    ({"encoding": "float", "bits": 24}, [8, 8], "half"),
])
def test_smallest_bit_depth_that_keeps_what_the_pass_consumes(fields, tile, storage):
    p = plan_of([{"name": "p", "sampling": "scalar", **fields}], tile=tile)
    assert p["textures"][0]["storage"] == storage
    assert p["textures"][0]["format"] == {"unorm8": "R8", "unorm16": "R16", "half": "R16F",
                                          "float": "R32F"}[storage]


def test_vector_bits_are_not_capped_by_the_tile():
    t, = plan_of([{"name": "p", "sampling": "unitvec2", "bits": 12}], tile=[4, 4])["textures"]
    assert t["format"] == "RG16"


def test_spp_gets_independent_masks_not_copies():
    p = plan_of([{"name": "s", "sampling": "unitvec2", "spp": 3}], seed=5)
    keys = [s["key"] for s in p["passes"][0]["samples"]]
    assert len(set(keys)) == 3 and [m["spec"]["seed"] for m in p["members"]] == [5, 6, 7]
    # the first two pair up in one RGBA texture, the third is RG
    assert [t["format"] for t in p["textures"]] == ["RGBA8", "RG8"]
    assert [s["channels"] for s in p["passes"][0]["samples"]] == ["rg", "ba", "rg"]


def test_identical_needs_are_stored_once_with_distinct_offsets():
    p = plan_of([{"name": "a", "sampling": "scalar"}, {"name": "b", "sampling": "scalar", "bits": 4},
                 {"name": "c", "sampling": "scalar", "bits": 16}], tile=[64, 64])
    assert len(p["members"]) == 1 and len(p["textures"]) == 1
    assert p["textures"][0]["format"] == "R16"            # the most any reader needs
    offsets = [tuple(x["samples"][0]["offset"]) for x in p["passes"]]
    assert offsets[0] == (0, 0) and len(set(offsets)) == 3
    assert sum("instead of storing a copy" in n for n in p["notes"]) == 2


def test_scalars_fill_the_spare_channel_and_pair_up():
    p = plan_of([{"name": "ao", "sampling": "cosine"}, {"name": "d1", "sampling": "scalar"},
                 {"name": "d2", "sampling": "scalar", "depth": 1, "filter_xy": "box:3"},
                 {"name": "d3", "sampling": "scalar", "filter_xy": "box:5"}])
    tex = {t["name"]: t for t in p["textures"]}
    assert sorted(t["format"] for t in tex.values()) == ["RG8", "RGBA8"]
    rgba = next(t for t in tex.values() if t["format"] == "RGBA8")
    assert [c["label"] for c in rgba["channels"]] == ["ao", "ao", "ao", "d1"] and rgba["padding"] == 0
    assert p["bytes"] == 16 * 16 * (4 + 2)


def test_floats_and_different_depths_are_not_packed():
    p = plan_of([{"name": "a", "sampling": "scalar", "depth": 2}, {"name": "b", "sampling": "scalar"},
                 {"name": "c", "sampling": "scalar", "encoding": "float", "bits": 16}])
    assert sorted(t["format"] for t in p["textures"]) == ["R16F", "R8", "R8"]   # 256 values: 8 bits


def test_describe_says_why():
    text = "\n".join(describe(plan_of([{"name": "ao", "sampling": "cosine", "filter_z": "ema:0.1"},
                                       {"name": "d", "sampling": "scalar", "filter_z": "ema:0.1"}])))
    for words in ("95% of its weight", "pdf = z / pi", "tex0_ao-d", "RGBA8", "bytes", "left out"):
        assert words in text


def test_json_manifest_is_the_same_structure(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text('tile = [8, 8]\n[[pass]]\nname = "d"\nsampling = "scalar"\nfilter_z = "box:5"\n')
    js = tmp_path / "s.json"
    js.write_text(json.dumps({"tile": [8, 8], "pass": [{"name": "d", "sampling": "scalar",
                                                          "filter_z": "box:5"}]}))
    assert scene.plan(scene.parse(scene.load(toml))) == scene.plan(scene.parse(scene.load(js)))


HOSTILE = [
    ('tile = [8, 8]\nbogus = 1\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "bogus: unknown field"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\ncolour = "red"\n', "pass a: colour: unknown field"),
    ('pass = []\n', "pass: must be a list of 1 to 64"),
    ('tile = [8, 8]\n', "pass: must be a list"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\n[[pass]]\nname = "a"\nsampling = "cosine"\n',
     "pass a: name: used by an earlier pass"),
    ('tile = [100000, 100000]\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "tile: must be an integer in [1, 4096]"),
    ('tile = [4096, 4096]\n[[pass]]\nname = "a"\nsampling = "scalar"\ndepth = 64\n', "pass a: size: W*H*D must be at most"),
    ('tile = [1024, 1024]\nmax_depth = 32\n[[pass]]\nname = "a"\nsampling = "scalar"\ndepth = 32\n'
     '[[pass]]\nname = "b"\nsampling = "scalar"\ndepth = 32\nfilter_xy = "box:3"\n'
     '[[pass]]\nname = "c"\nsampling = "scalar"\ndepth = 32\nfilter_xy = "box:5"\n', "tile: the scene's masks hold"),
    ('tile = "8x8"\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "tile: must be [W, H]"),
    ('tile = [8, 8.5]\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "tile: must be an integer"),
    ('tile = [true, 8]\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "tile: must be an integer"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nspp = "2"\n', "pass a: spp: must be an integer in [1, 16]"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nspp = 1000000000000000000000\n', "pass a: spp: must be an integer in [1, 16]"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nspp = 17\n', "pass a: spp: must be an integer in [1, 16]"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nbits = 20\n', "pass a: bits: unorm keeps at most 16"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nbits = 0\n', "pass a: bits: must be an integer in [1, 16]"),
    ('[[pass]]\nname = "a"\nsampling = "cosine"\nencoding = "float"\n', "pass a: encoding: float textures"),
    ('layout = "slices"\n[[pass]]\nname = "a"\nsampling = "scalar"\nencoding = "float"\n',
     "pass a: encoding: float needs layout ktx2 or dds"),
    ('[[pass]]\nname = "a"\nsampling = "envmap"\n', "pass a: image: required for envmap sampling"),
    ('[[pass]]\nname = "a"\nsampling = "envmaps"\n', "pass a: sampling: must be one of scalar"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nrange = "signed"\n', "pass a: range: applies only to vector"),
    ('[[pass]]\nname = "a"\nsampling = "vector2"\nrange = "both"\n', "pass a: range: must be one of unit, signed"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nfilter_z = "ema:0"\n', "pass a: filter_z: ema:ALPHA needs"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nfilter_xy = "ema:0.1"\n', "pass a: filter_xy: must be one of"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\ncombine = "separate:0.5"\n', "pass a: combine: applies only"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\nfilter_xy = "' + "x" * 5000 + '"\n',
     "pass a: filter_xy: must be a text of at most 64"),
    ('[[pass]]\nname = "a b"\nsampling = "scalar"\n', "pass 1: name: required"),
    ('[[pass]]\nname = "../../etc"\nsampling = "scalar"\n', "pass 1: name: required"),
    ('[[pass]]\nsampling = "scalar"\n', "pass 1: name: required"),
    ('[[pass]]\nname = "a"\n', "pass a: sampling: required"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\ndepth = 65\n', "pass a: depth: must be an integer in [1, 64]"),
    ('seed = -1\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "seed: must be an integer"),
    ('layout = "gif"\n[[pass]]\nname = "a"\nsampling = "scalar"\n', "layout: must be one of ktx2"),
    ('pass = [1, 2]\n', "pass 1: must be a table"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\n"we\\u0000ird" = 1\n', "pass a: 'we\\x00ird': unknown field"),
    ('tile = [8, 8\n', "manifest: not valid TOML"),
    ('[[pass]]\nname = "a"\nsampling = "scalar"\n' + "[[pass]]\nname = \"b\"\nsampling = \"scalar\"\n" * 0
     + 'when = 1979-05-27T07:32:00Z\n', "pass a: when: unknown field"),
]


@pytest.mark.parametrize("text,line", HOSTILE)
def test_hostile_manifests_one_line_exit_2_nothing_written(tmp_path, cli, text, line):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    r = cli("scene", "build", path, "-o", out)
    assert r.returncode == 2, (r.returncode, r.stderr)
    err = r.stderr.strip()
    assert "\n" not in err and line in err and "Traceback" not in err, err
    assert not out.exists() and list(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize("data,line", [
    (b'[[pass]]\nname = "a\x00"\nsampling = "scalar"\n', "manifest: contains a NUL byte"),
    (b'\xff\xfe[[pass]]', "manifest: is not UTF-8"),
    (b"[" * 100000, "manifest: not valid"),
    (b"#" * (scene.MAX_MANIFEST_BYTES + 1), "manifest: must be at most"),
])
def test_hostile_bytes(tmp_path, data, line):
    path = tmp_path / "bad.json"
    path.write_bytes(data)
    with pytest.raises(scene.SceneError, match=line.replace("(", r"\(")):
        scene.parse(scene.load(path))


@pytest.mark.parametrize("raw,line", [
    ([], "manifest: must be a table"),
    ({"pass": [{"name": "a", "sampling": "scalar", "spp": True}]}, "pass a: spp: must be an integer"),
    ({"pass": [{"name": "a", "sampling": "scalar", "bits": 8.0}]}, "pass a: bits: must be an integer"),
    ({"pass": [{"name": "a", "sampling": None}]}, "pass a: sampling: must be a text"),
    ({"pass": [{"name": "a", "sampling": "scalar", "tile": [8, 8, 8]}]}, "pass a: tile: must be [W, H]"),
    ({"pass": [{"name": "a", "sampling": "scalar"}] * 65}, "pass: must be a list of 1 to 64"),
    ({"pass": {"name": "a"}}, "pass: must be a list"),
    ({"tile": [8, 8], "pass": [{"name": "a", "sampling": "scalar", "filter_z": {"ema": 0.1}}]},
     "pass a: filter_z: must be a text"),
])
def test_hostile_json_values(raw, line):
    with pytest.raises(scene.SceneError, match=line.replace("[", r"\[").replace("]", r"\]")):
        scene.plan(scene.parse(raw))


@pytest.mark.slow
def test_plan_command(tmp_path, cli):
    path = tmp_path / "s.toml"
    path.write_text('tile = [8, 8]\n[[pass]]\nname = "ao"\nsampling = "cosine"\nfilter_z = "ema:0.1"\n'
                    'filter_xy = "gauss:1.3435"\n')
    r = cli("scene", "plan", path)
    assert r.returncode == 0, r.stderr
    assert "cosine 8x8x32" in r.stdout and "pdf channel left out" in r.stdout
    r = cli("scene", "plan", path, "--json")
    plan = json.loads(r.stdout)
    assert plan["members"][0]["spec"]["filter_xy"] == "gauss:1.3435"
    r = cli("scene", "plan", "--help")
    for name, _, _ in scene.TOP_FIELDS + scene.PASS_FIELDS:
        assert f"  {name} " in r.stdout
    assert list(tmp_path.iterdir()) == [path]


def test_the_example_scene():
    path = pathlib.Path(__file__).resolve().parent.parent / "examples" / "studio.toml"
    plan = scene.plan(scene.parse(scene.load(path)))
    assert {p["depth"] for p in plan["passes"]} == {32}                  # ema:0.1
    assert len(plan["members"]) == 5                                     # transparency = dither's mask
    assert plan["passes"][1]["samples"][0]["key"] == plan["passes"][0]["samples"][0]["key"]
    ao = next(m for m in plan["members"] if m["sampling"] == "cosine")
    assert (ao["spec"]["filter_xy"], ao["spec"]["filter_z"]) == ("gauss:1.3435", "ema:0.1")
    assert plan["bytes"] == 3 * 64 * 64 * 32 * 4


@pytest.mark.parametrize("alpha", ["ema:1e-17", "ema:5e-324", "ema:1e-300"])
def test_tiny_ema_looks_past_max_depth(alpha, tmp_path, cli):
    # log(1 - ALPHA) was 0 (ZeroDivisionError, exit 1).
    depth, why = scene.depth_rule(alpha, 64)
    assert depth == 64 and "more than 1024 frames" in why and "capped at max_depth 64" in why
    path = tmp_path / "s.toml"
    path.write_text(f'tile = [8, 8]\nmax_depth = 4\n[[pass]]\nname = "a"\nsampling = "scalar"\n'
                    f'filter_z = "{alpha}"\n')
    r = cli("scene", "plan", path)
    assert r.returncode == 0 and "scalar 8x8x4" in r.stdout, r.stderr


WORK_BOUND = ('tile = [1024, 1024]\n[[pass]]\nname = "ao"\nsampling = "cosine"\n'
              'filter_xy = "gauss:1.3435"\nfilter_z = "ema:0.1"\n')


def test_work_bound_names_the_manifest_fields(tmp_path, cli):
    # The spec's remedy (iterations, sigma_i, time_budget) names nothing a manifest has.
    path = tmp_path / "s.toml"
    path.write_text(WORK_BOUND)
    r = cli("scene", "plan", path)
    err = r.stderr.strip()
    assert r.returncode == 2 and "\n" not in err, err
    assert err.startswith("stbn: error: pass ao: tile: a cosine mask of 1024x1024x32 would take about")
    assert err.endswith("(at most 20 min): lower tile or depth, or set filter_xy and filter_z to none")
    path.write_text(WORK_BOUND.replace('filter_xy = "gauss:1.3435"\nfilter_z = "ema:0.1"\n', "depth = 16\n"))
    r = cli("scene", "plan", path)
    assert r.returncode == 2 and r.stderr.strip().endswith(": lower tile or depth"), r.stderr
