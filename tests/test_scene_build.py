"""Scene builds read back by parsers that are not ours: pyktx2 (KTX2), OpenImageIO (DDS,
PNG). Every texel is compared with the member mask's own values."""
import enum
import json
import struct

import numpy as np
import OpenImageIO as oiio
import pyktx2.parser as ktx
import pytest

from conftest import generate_members

from stbn import masks, scene, textures
from stbn.scene_output import build

# tile 20x16 = 320 values per frame, so bits 16 needs (and gets) 16-bit storage.
MANIFEST = {"tile": [20, 16], "seed": 0, "pass": [
    {"name": "dither", "sampling": "scalar", "depth": 4, "bits": 16},
    {"name": "ao", "sampling": "cosine", "depth": 4},
    {"name": "grain", "sampling": "scalar", "depth": 4, "spp": 2},   # sample 0 = dither's mask
    {"name": "vec", "sampling": "vector2", "range": "signed", "depth": 2},
    {"name": "f", "sampling": "scalar", "encoding": "float", "bits": 20},
]}
BYTES_PER_TEXEL = {9: 1, 16: 2, 37: 4, 70: 2, 77: 4, 91: 8, 76: 2, 100: 4}   # from the Vulkan spec
NUMPY = {9: "u1", 16: "u1", 37: "u1", 70: "<u2", 77: "<u2", 91: "<u2", 76: "<f2", 100: "<f4"}


def read_ktx2(path):
    """(header, layers (D, H, W, C)) through pyktx2. Its 0.3.1 release knows only the
    compressed colour models and one texel size, so the RGBSDA model and the sizes of
    uncompressed formats are added here; the container parsing is its own."""
    ktx.ColorModel = enum.Enum("ColorModel", {**{m.name: m.value for m in ktx.ColorModel},
                                              "KHR_DF_MODEL_RGBSDA": 1})
    ktx.get_stride = lambda f: BYTES_PER_TEXEL[f.value]
    k = ktx.parse_path(path)
    dt = np.dtype(NUMPY[k.vkFormat.value])
    layers = np.stack([np.frombuffer(i.data, dtype=dt).reshape(i.height, i.width, -1) for i in k.levelImages])
    return k, layers


def read_oiio(path, subimage=0):
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)     # the 4th channel is data: as stored
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, oiio.geterror()
    try:
        assert inp.seek_subimage(subimage, 0)
        s = inp.spec()
        return inp.read_image(s.format).reshape(s.height, s.width, s.nchannels)
    finally:
        inp.close()


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The plan and its members generated independently of any build."""
    tmp = tmp_path_factory.mktemp("members")
    plan = scene.plan(scene.parse(MANIFEST))
    return plan, generate_members(plan, tmp)


def expected(plan, values, sample, pass_):
    """(texels (D, H, W, c), values in [0, 1] or raw) of one pass sample."""
    m = next(m for m in plan["members"] if m["key"] == sample["key"])
    v = values[m["key"]]
    storage = next(t["storage"] for t in plan["textures"] if t["name"] == sample["texture"])
    x = v * 0.5 + 0.5 if m["signed"] and storage.startswith("unorm") else v
    if not m["signed"]:             # R16F rounds [0, 1) down to its grid (masks.below_one)
        x = masks.below_one(x, storage)
    return textures.encode(x, storage), x, storage


def channels_of(sample):
    return ["rgba".index(c) for c in sample["channels"]]


def check_decoded(texels, x, storage):
    """What the engine reads back is the value to within one level."""
    if storage.startswith("unorm"):
        b = 8 if storage == "unorm8" else 16
        assert np.all(np.abs((texels + 0.5) / (1 << b) - x) <= 0.5 / (1 << b) + 1e-12)
    else:
        tol = 2.0 ** -11 if storage == "half" else 2.0 ** -24
        assert np.all(np.abs(texels.astype(np.float64) - x) <= tol)


def test_plan_covers_the_formats(made):
    plan, _ = made
    assert sorted(t["format"] for t in plan["textures"]) == ["R16", "R16F", "RG8", "RGBA8"]
    rgba = next(t for t in plan["textures"] if t["format"] == "RGBA8")
    assert [c["label"] for c in rgba["channels"]] == ["ao", "ao", "ao", "grain_s1"]


def test_ktx2(made, tmp_path):
    plan, values = made
    out = tmp_path / "ktx2"
    record = build(plan, out, lambda m: values[m["key"]])
    for p in record["passes"]:
        src = next(x for x in plan["passes"] if x["name"] == p["name"])
        for sample, s in zip(p["samples"], src["samples"]):
            k, layers = read_ktx2(out / sample["files"][0])
            assert k.vkFormat.name.startswith("VK_FORMAT_") and k.layerCount == p["layers"]
            assert k.pixelDepth == 0 and k.faceCount == 1 and k.levelCount == 1
            assert (k.pixelWidth, k.pixelHeight) == tuple(p["size"])
            assert k.dfd[0].colorModel.value == 1 and len(k.dfd[1]) == layers.shape[-1]
            want, x, storage = expected(plan, values, s, src)
            got = layers[..., channels_of(sample)]
            np.testing.assert_array_equal(got, want)
            check_decoded(got, x, storage)
    assert json.loads((out / "scene.json").read_text()) == record


def test_dds(made, tmp_path):
    """OpenImageIO 3.2 reads the first slice of DX10 files of RGBA8 (exactly) and R16
    (as 8 bits) and refuses the other DXGI formats and further array slices; the
    header and every slice are checked against the DX10 layout for all of them."""
    _, values = made
    plan = scene.plan(scene.parse({**MANIFEST, "layout": "dds"}))
    out = tmp_path / "dds"
    record = build(plan, out, lambda m: values[m["key"]])
    read = 0
    for p in record["passes"]:
        src = next(x for x in plan["passes"] if x["name"] == p["name"])
        for sample, s in zip(p["samples"], src["samples"]):
            want, x, storage = expected(plan, values, s, src)
            path = out / sample["files"][0]
            data = path.read_bytes()
            dxgi = textures.FORMATS[sample["format"]][1]
            width = textures.FORMATS[sample["format"]][2]
            w, h = p["size"]
            assert data[:4] == b"DDS " and struct.unpack_from("<I", data, 4)[0] == 124
            assert struct.unpack_from("<3I", data, 12) == (h, w, w * width * want.itemsize)
            assert data[84:88] == b"DX10"
            assert struct.unpack_from("<5I", data, 128) == (dxgi, 3, 0, p["layers"], 0)
            texels = np.frombuffer(data[148:], dtype=want.dtype.newbyteorder("<"))
            texels = texels.reshape(p["layers"], h, w, width)[..., channels_of(sample)]
            np.testing.assert_array_equal(texels, want)
            check_decoded(texels, x, storage)
            if sample["format"] in ("RGBA8", "R16"):
                first = read_oiio(path)[..., channels_of(sample)]
                np.testing.assert_array_equal(first, want[0] if sample["format"] == "RGBA8" else want[0] >> 8)
                read += 1
    assert read == 4     # ao, grain_s1 (RGBA8), dither, grain_s0 (R16)


@pytest.mark.parametrize("layout", ["stack-png", "slices"])
def test_png_layouts(made, tmp_path, layout):
    plan, values = made
    raw = {**MANIFEST, "layout": layout, "pass": [p for p in MANIFEST["pass"] if p["name"] != "f"]}
    png_plan = scene.plan(scene.parse(raw))
    out = tmp_path / layout
    record = build(png_plan, out, lambda m: values[m["key"]])
    for p in record["passes"]:
        src = next(x for x in png_plan["passes"] if x["name"] == p["name"])
        for sample, s in zip(p["samples"], src["samples"]):
            want, x, storage = expected(png_plan, values, s, src)
            d, h, w = p["layers"], p["size"][1], p["size"][0]
            if layout == "stack-png":
                assert len(sample["files"]) == 1 and "row = (frame mod" in p["index"]
                image = read_oiio(out / sample["files"][0])
                assert image.shape[:2] == (d * h, w)
                got = image.reshape(d, h, w, -1)          # frame z at rows z*H .. z*H + H - 1
            else:
                assert len(sample["files"]) == d
                got = np.stack([read_oiio(out / f) for f in sample["files"]])
            np.testing.assert_array_equal(got[..., channels_of(sample)], want)
    ao = next(t for t in png_plan["textures"] if t["name"].startswith("tex") and "ao" in t["name"])
    assert len(ao["channels"]) == 4 and ao["padding"] == 0   # RGB + grain in A, no zeros


def test_scene_json_tells_the_engine_how_to_index(made, tmp_path):
    plan, values = made
    record = build(plan, tmp_path / "s", lambda m: values[m["key"]])
    ao = next(p for p in record["passes"] if p["name"] == "ao")
    assert ao["index"].startswith("texel(pixel, frame) = mask[(pixel + offset) mod (20, 16)][frame mod 4]")
    # in channel order, so the i-th component is channels[i] (sorted keys put w before x)
    assert ao["components"] == [{"name": "x", "meaning": "component x"}, {"name": "y", "meaning": "component y"},
                                {"name": "z", "meaning": "component z (pdf = z / pi per steradian)"}]
    assert "component = 2 c - 1" in ao["samples"][0]["encoding"] and ao["samples"][0]["channels"] == "rgb"
    dither = next(p for p in record["passes"] if p["name"] == "dither")
    grain = next(p for p in record["passes"] if p["name"] == "grain")
    # grain asked for 8 bits, but its sample 0 is dither's 16-bit mask: each sample says so
    assert dither["samples"][0]["encoding"].startswith("unorm16") and dither["samples"][0]["format"] == "R16"
    assert grain["samples"][0]["encoding"].startswith("unorm16")
    assert grain["samples"][1]["encoding"].startswith("unorm8") and grain["samples"][1]["format"] == "RGBA8"
    grain = next(p for p in record["passes"] if p["name"] == "grain")
    assert grain["samples"][0]["offset"] != [0, 0]      # reads dither's mask, elsewhere
    assert grain["samples"][0]["mask_key"] == next(p for p in record["passes"]
                                                   if p["name"] == "dither")["samples"][0]["mask_key"]
    for t in record["textures"]:
        for f in t["files"]:
            assert (tmp_path / "s" / f["name"]).stat().st_size == f["bytes"]


def test_rebuild_replaces_files_and_removes_only_stale_ones(made, tmp_path):
    plan, values = made
    out = tmp_path / "s"
    build(plan, out, lambda m: values[m["key"]])
    (out / "notes.txt").write_text("mine")
    smaller = scene.plan(scene.parse({**MANIFEST, "pass": MANIFEST["pass"][:1]}))
    record = build(smaller, out, lambda m: values[m["key"]])
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f["name"] for t in record["textures"] for f in t["files"]]
                           + [f["name"] for f in record["shaders"]] + ["scene.json", "notes.txt"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_failed_build_leaves_nothing(made, tmp_path):
    plan, values = made

    def failing(m):
        if m["sampling"] == "cosine":
            raise OSError("disk full")
        return values[m["key"]]
    with pytest.raises(OSError):
        build(plan, tmp_path / "s", failing)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_cli_build_is_the_same_bytes(made, tmp_path, cli):
    plan, values = made
    path = tmp_path / "scene.json.manifest.json"
    path.write_text(json.dumps(MANIFEST))
    r = cli("scene", "build", path, "-o", tmp_path / "cli", "-q")
    assert r.returncode == 0, r.stderr
    build(plan, tmp_path / "api", lambda m: values[m["key"]])
    for f in sorted((tmp_path / "api").iterdir()):
        assert (tmp_path / "cli" / f.name).read_bytes() == f.read_bytes(), f.name


def test_filtered_pass_builds(tmp_path, cli):
    """Filtered masks come from the filter-adapted engine."""
    path = tmp_path / "f.toml"
    path.write_text('tile = [4, 4]\n[[pass]]\nname = "taa"\nsampling = "scalar"\nfilter_z = "ema:0.5"\n')
    r = cli("scene", "build", path, "-o", tmp_path / "out", "-q")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "out" / "scene.json").read_text())["passes"][0]["layers"] == 8


STORAGE = {"u1": "unorm8", "<u2": "unorm16", "<f2": "half", "<f4": "float"}


@pytest.mark.parametrize("fmt", list(textures.FORMATS))
@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 1, 7), (2, 5, 1), (4, 13, 11)])
def test_every_ktx2_format_reads_back(fmt, shape, tmp_path):
    vk, _, n, _ = textures.FORMATS[fmt]
    storage = STORAGE[NUMPY[vk]]
    values = np.random.default_rng(sum(shape)).random(shape + (min(n, 3),))   # RGBA gets a zero alpha
    texels = textures.encode(values, storage)
    path = tmp_path / "t.ktx2"
    path.write_bytes(textures.ktx2_bytes(texels, fmt))
    k, layers = read_ktx2(path)
    assert k.vkFormat.value == vk and k.typeSize == np.dtype(NUMPY[vk]).itemsize
    assert (k.layerCount, k.pixelHeight, k.pixelWidth) == shape and k.pixelDepth == 0
    assert k.levelIndices[0].byteOffset % np.lcm(BYTES_PER_TEXEL[vk], 4) == 0
    samples = k.dfd[1]
    assert len(samples) == n and k.dfd[0].bytesPlane0 == BYTES_PER_TEXEL[vk]
    for i, raw in enumerate(samples):
        offset, length, channel = struct.unpack_from("<HBB", raw)
        assert offset == i * 8 * k.typeSize and length + 1 == 8 * k.typeSize
        assert channel & 0x0F == (0, 1, 2, 15)[i]
    np.testing.assert_array_equal(layers[..., :values.shape[-1]], texels)
    assert not layers[..., values.shape[-1]:].any()
    assert list(k.kv) == sorted(k.kv) and k.kv["KTXorientation"] == b"rd\0"


def test_format_choice_and_encoding_edges():
    assert [textures.format_for(c, "unorm8") for c in (1, 2, 3, 4)] == ["R8", "RG8", "RGBA8", "RGBA8"]
    assert textures.format_for(1, "half") == "R16F"
    with pytest.raises(ValueError):
        textures.format_for(2, "float")
    q = textures.encode(np.array([0.0, 0.5, 255.5 / 256, 1.0]).reshape(1, 1, 4, 1), "unorm8")
    assert q.ravel().tolist() == [0, 128, 255, 255]
    with pytest.raises(ValueError):
        textures.png_images(np.zeros((1, 1, 1, 1), np.float32), stack=True)


@pytest.mark.parametrize("field,value", [("name", "../../evil"), ("name", "tex0_a/b"), ("key", "../x")])
def test_a_plan_from_elsewhere_cannot_name_paths(made, tmp_path, field, value):
    plan, values = made
    bad = json.loads(json.dumps(plan))
    if field == "name":
        bad["textures"][0]["name"] = value
    else:
        bad["members"][0]["key"] = value
    with pytest.raises(ValueError, match="plan: refusing"):
        build(bad, tmp_path / "s", lambda m: values[m["key"]])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("tile", [[1, 1], [1, 7], [13, 1]])
def test_one_pixel_tiles(tmp_path, tile):
    plan = scene.plan(scene.parse({"tile": tile, "pass": [
        {"name": "d", "sampling": "scalar", "depth": 3}, {"name": "e", "sampling": "scalar", "depth": 3},
        {"name": "v", "sampling": "unitvec2", "depth": 2}]}))
    values = generate_members(plan, tmp_path)
    record = build(plan, tmp_path / "out", lambda m: values[m["key"]])
    for p in record["passes"]:
        k, layers = read_ktx2(tmp_path / "out" / p["samples"][0]["files"][0])
        assert (k.pixelWidth, k.pixelHeight, k.layerCount) == (tile[0], tile[1], p["layers"])
        assert all(0 <= o < n for o, n in zip(p["samples"][0]["offset"], tile))
    d = values[plan["members"][0]["key"]][..., 0]
    # every frame of the scalar mask is still a permutation of its n values
    n = tile[0] * tile[1]
    assert all(sorted(np.round(f.ravel() * n).astype(int)) == list(range(n)) for f in d)


def test_build_progress_names_the_member_being_made(tmp_path, capsys, monkeypatch):
    """Each member's mask gets a line naming the passes that read it, and its progress
    phases carry that name (here as the log lines of a non-terminal stderr)."""
    from stbn.client import cli, common
    monkeypatch.setattr(common, "PROGRESS_SECONDS", 0.0)
    path = tmp_path / "s.toml"
    path.write_text('tile = [8, 8]\n[[pass]]\nname = "grain"\nsampling = "scalar"\ndepth = 2\n'
                    '[[pass]]\nname = "ao"\nsampling = "cosine"\ndepth = 2\n')
    assert cli.main(["scene", "build", str(path), "-o", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err.splitlines()
    assert "stbn: mask 1/2 for grain" in err and "stbn: mask 2/2 for ao" in err
    assert any(line.startswith("stbn: grain: voids ") for line in err)
    assert any(line.startswith("stbn: ao: optimise ") for line in err)
    assert cli.main(["scene", "build", str(path), "-o", str(tmp_path / "out"), "-q"]) == 0
    assert "stbn: mask" not in capsys.readouterr().err
