"""Outputs as other tools and users see them: PNGs that hold linear data (no colour
chunks, read by a chunk parser, Pillow and OpenImageIO), half floats below 1 with even
levels, folders and files that honour the umask, scene.json in channel order."""
import json
import os
import struct
import subprocess
import sys
import zlib

import numpy as np
import OpenImageIO as oiio
import pytest
from PIL import Image

from stbn import masks, scene, textures
from stbn.generate import generate
from stbn.scene_output import build
from stbn.spec import request

COLOUR_CHUNKS = {b"sRGB", b"gAMA", b"cHRM", b"iCCP"}


def png_chunks(path):
    """[(type, body)] of a PNG file, each chunk's CRC checked."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    out, i = [], 8
    while i < len(data):
        n, kind = struct.unpack(">I4s", data[i:i + 8])
        body = data[i + 8:i + 8 + n]
        assert struct.unpack(">I", data[i + 8 + n:i + 12 + n])[0] == zlib.crc32(kind + body)
        out.append((kind, body))
        i += 12 + n
    assert out[-1][0] == b"IEND"
    return out


def assert_linear_png(path):
    kinds = {k for k, _ in png_chunks(path)}
    assert not kinds & COLOUR_CHUNKS, (path.name, sorted(kinds))
    with Image.open(path) as im:                   # Pillow reports what the chunks say
        assert not {"gamma", "srgb", "chromaticity", "icc_profile"} & set(im.info), im.info
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    inp.close()
    # OpenImageIO finds no gamma and no profile; with neither it names its own fallback
    # (an untagged PNG is "sRGB" to it), which is not a tag of the file.
    assert spec.getattribute("oiio:Gamma") is None and spec.getattribute("ICCProfile") is None


def _pngs(folder):
    found = sorted(folder.glob("*.png"))
    assert found
    return found


@pytest.mark.parametrize("raw", [{"size": [8, 8, 2], "format": "png8"},
                                 {"size": [8, 8, 2], "format": "png16"},
                                 {"kind": "unitvec", "dim": 3, "size": [8, 8, 2], "format": "png8",
                                  "iterations": 0, "start": "random"},
                                 {"kind": "vector", "dim": 1, "size": [8, 8, 1], "format": "png16",
                                  "iterations": 0, "start": "random"}])
def test_generated_pngs_carry_no_colour_chunks(tmp_path, raw):
    generate(*request(raw), tmp_path / "m")
    for path in _pngs(tmp_path / "m"):
        assert_linear_png(path)


def _values(plan, seed=0):
    """Values for each member of a plan, in its range (no engine needed)."""
    rng = np.random.default_rng(seed)
    out = {}
    for m in plan["members"]:
        w, h, d = m["spec"]["size"][:3]
        d *= m["spec"]["size"][3] if len(m["spec"]["size"]) == 4 else 1
        v = rng.random((d, h, w, len(m["components"])))
        out[m["key"]] = v * 2 - 1 if m["signed"] else v
    return out


PNG_SCENE = {"tile": [8, 4], "pass": [
    {"name": "dither", "sampling": "scalar", "depth": 2},
    {"name": "ao", "sampling": "cosine", "depth": 2, "bits": 16},
    {"name": "vec", "sampling": "vector2", "depth": 2}]}


@pytest.mark.parametrize("layout", ["stack-png", "slices"])
def test_scene_pngs_carry_no_colour_chunks(tmp_path, layout):
    plan = scene.plan(scene.parse({**PNG_SCENE, "layout": layout}))
    values = _values(plan)
    build(plan, tmp_path / "s", lambda m: values[m["key"]])
    for path in _pngs(tmp_path / "s"):
        assert_linear_png(path)


@pytest.mark.parametrize("dtype,channels", [(np.uint8, 1), (np.uint16, 2), (np.uint8, 4)])
def test_png_bytes_change_only_by_the_colour_chunks(tmp_path, dtype, channels):
    """The same texels written as OpenImageIO does by default (sRGB-tagged) differ only
    in the colour chunks: pixel data and every other chunk are the same bytes."""
    image = (np.arange(16 * 8 * channels) % 251).astype(dtype).reshape(16, 8, channels)
    textures.write_png(tmp_path / "ours.png", image)
    spec = oiio.ImageSpec(8, 16, channels, "uint8" if dtype == np.uint8 else "uint16")
    spec.attribute("oiio:UnassociatedAlpha", 1)
    spec.attribute("Software", "stbn")
    out = oiio.ImageOutput.create(str(tmp_path / "tagged.png"))
    assert out.open(str(tmp_path / "tagged.png"), spec) and out.write_image(image)
    out.close()
    tagged = png_chunks(tmp_path / "tagged.png")
    assert {k for k, _ in tagged} & COLOUR_CHUNKS == {b"sRGB", b"gAMA", b"cHRM"}
    assert png_chunks(tmp_path / "ours.png") == [c for c in tagged if c[0] not in COLOUR_CHUNKS]
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)      # as stored, not premultiplied
    inp = oiio.ImageInput.open(str(tmp_path / "ours.png"), config)
    np.testing.assert_array_equal(inp.read_image(inp.spec().format).reshape(image.shape), image)
    inp.close()


def _even_half_levels(values):
    """Each frame of 4096 ranks in half: values below 0.5 exact, above it two ranks to
    every half value (the grid is 2^-11 there), the top one 1 - 2^-11."""
    for frame in np.asarray(values, dtype=np.float64).reshape(len(values), -1):
        assert frame.max() == 1 - 2 ** -11 and frame.min() == 0
        top, counts = np.unique(frame[frame >= 0.5], return_counts=True)
        assert len(top) == 1024 and (counts == 2).all()
        assert len(np.unique(frame[frame < 0.5])) == 2048


def test_r16f_layers_stay_below_one_with_even_levels(tmp_path):
    from test_scene_build import read_ktx2
    plan = scene.plan(scene.parse({"tile": [64, 64], "pass": [
        {"name": "t", "sampling": "scalar", "encoding": "float", "bits": 11, "depth": 2}]}))
    (tex,) = plan["textures"]
    assert tex["format"] == "R16F"
    rng = np.random.default_rng(1)
    ranks = np.stack([rng.permutation(4096).reshape(64, 64) for _ in range(2)])
    values = (ranks / 4096.0).astype(np.float32).astype(np.float64)[..., None]   # as npy holds them
    record = build(plan, tmp_path / "s", lambda m: values)
    _, layers = read_ktx2(tmp_path / "s" / record["textures"][0]["files"][0]["name"])
    _even_half_levels(layers[..., 0])
    # the same rule as exr-half masks: one function, one result
    np.testing.assert_array_equal(layers[..., 0], masks.below_one(values[..., 0], "exr-half"))
    assert "rounded down" in record["passes"][0]["samples"][0]["encoding"]


def test_exr_half_masks_have_even_levels(tmp_path):
    generate(*request({"size": [64, 64, 2], "format": "exr-half"}), tmp_path / "h")
    _even_half_levels(masks.load_mask(tmp_path / "h"))


def test_below_one_rounds_half_down_and_float_to_nearest():
    v = np.array([0.0, 0.25, 0.5 + 2 ** -12, 0.75 + 3 * 2 ** -12, 1 - 2 ** -12, 1 - 2 ** -30])
    half = masks.below_one(v, "half")
    np.testing.assert_array_equal(half, [0, 0.25, 0.5, 0.75 + 2 ** -11, 1 - 2 ** -11, 1 - 2 ** -11])
    assert (half.astype(np.float16) == half).all() and (half <= v).all()
    out = v.copy()
    assert masks.below_one(out, "exr-half", out=out) is out and (out == half).all()
    assert masks.below_one(v, "npy")[-1] == 1 - 2 ** -24 and masks.below_one(v, "float")[2] == v[2]
    assert masks.below_one(v, "unorm8") is v and masks.below_one(v, "png16") is v


@pytest.fixture(params=[0o022, 0o027])
def umask(request):
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def _modes(folder, umask):
    """Assert folder and everything in it have the umask's modes (no 0700 / 0600)."""
    assert folder.stat().st_mode & 0o777 == 0o777 & ~umask, oct(folder.stat().st_mode)
    for path in folder.iterdir():
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, (path.name, oct(path.stat().st_mode))


def test_outputs_honour_the_umask(tmp_path, umask):
    from stbn import plots, points
    generate(*request({"size": [8, 8, 2], "format": "png8"}), tmp_path / "new" / "m")
    _modes(tmp_path / "new" / "m", umask)
    plan = scene.plan(scene.parse({**PNG_SCENE, "layout": "ktx2"}))
    values = _values(plan)
    build(plan, tmp_path / "scene", lambda m: values[m["key"]])
    _modes(tmp_path / "scene", umask)
    plt = plots.pyplot()
    plots.save(plt.figure(), tmp_path / "plots" / "a.png")
    points.write_atomic(tmp_path / "plots" / "p.csv", "csv", np.zeros((1, 2, 2), bool), {})
    _modes(tmp_path / "plots", umask)
    assert not [p for p in tmp_path.rglob(".*")]          # no temporary left behind


@pytest.mark.parametrize("mode", [0o750, 0o775, 0o700])
@pytest.mark.parametrize("full", [False, True])
def test_an_existing_output_folder_keeps_its_mode(tmp_path, umask, mode, full):
    out = tmp_path / "shared"
    out.mkdir()
    if full:
        (out / "notes.txt").write_text("mine")
    out.chmod(mode)
    for seed in (0, 1):          # a first mask into it, then one replacing it
        generate(*request({"size": [8, 8, 2], "format": "png8", "seed": seed}), out)
        assert out.stat().st_mode & 0o777 == mode
        for path in out.glob("mask*"):
            assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert (out / "notes.txt").exists() == full


@pytest.mark.slow
def test_cli_outputs_honour_the_umask(tmp_path):
    """The commands themselves, under umask 027: generate, scene build, analyze --plot."""
    manifest = tmp_path / "s.json"
    manifest.write_text(json.dumps({**PNG_SCENE, "tile": [4, 4]}))
    cmds = [["generate", "scalar", "--size", "8x8x2", "-o", tmp_path / "m", "-q"],
            ["scene", "build", manifest, "-o", tmp_path / "s", "-q"],
            ["analyze", tmp_path / "m", "--plot", tmp_path / "p"]]
    for args in cmds:
        r = subprocess.run([sys.executable, "-m", "stbn.client.cli", *map(str, args)], capture_output=True,
                           text=True, preexec_fn=lambda: os.umask(0o027), timeout=600)
        assert r.returncode == 0, r.stderr
    for name in ("m", "s", "p"):
        _modes(tmp_path / name, 0o027)


# DXGI_FORMAT values from Microsoft's dxgiformat.h, to check the DDS headers against
DXGI = {"DXGI_FORMAT_R8_UNORM": 61, "DXGI_FORMAT_R8G8_UNORM": 49, "DXGI_FORMAT_R8G8B8A8_UNORM": 28,
        "DXGI_FORMAT_R16_UNORM": 56, "DXGI_FORMAT_R16G16_UNORM": 35,
        "DXGI_FORMAT_R16G16B16A16_UNORM": 11, "DXGI_FORMAT_R16_FLOAT": 54, "DXGI_FORMAT_R32_FLOAT": 41}
FORMATS_SCENE = {"tile": [4, 4], "pass": [          # one texture of each format
    {"name": "v4", "sampling": "vector4", "depth": 2},                                  # RGBA8
    {"name": "ao", "sampling": "cosine", "depth": 2, "bits": 12},                      # RGBA16
    {"name": "d", "sampling": "scalar", "depth": 2, "bits": 4},                        # R8
    {"name": "v_2", "sampling": "vector2", "depth": 2},                                # RG8
    {"name": "v16", "sampling": "vector2", "depth": 1, "bits": 16},                    # RG16
    {"name": "s16", "sampling": "scalar", "depth": 1, "bits": 16, "tile": [20, 16]},   # R16
    {"name": "h", "sampling": "scalar", "depth": 2, "encoding": "float", "bits": 4},   # R16F
    {"name": "f", "sampling": "scalar", "depth": 1, "encoding": "float", "bits": 12,
     "tile": [64, 64]}]}                                                               # R32F


def test_scene_json_lists_components_in_channel_order(tmp_path):
    plan = scene.plan(scene.parse({**FORMATS_SCENE, "layout": "ktx2"}))
    values = _values(plan)
    record = build(plan, tmp_path / "s", lambda m: values[m["key"]])
    v4 = next(p for p in record["passes"] if p["name"] == "v4")
    assert [c["name"] for c in v4["components"]] == ["x", "y", "z", "w"]
    assert v4["samples"][0]["channels"] == "rgba"
    on_disk = json.loads((tmp_path / "s" / "scene.json").read_text())
    assert on_disk["passes"][0]["components"] == v4["components"]      # a list: not re-sorted
    for t in record["textures"]:
        assert "+" not in t["name"] and all(c.isalnum() or c in "_-" for c in t["name"]), t["name"]
        assert "+" not in t["files"][0]["name"]


@pytest.mark.parametrize("layout", ["ktx2", "dds"])
def test_scene_json_names_formats_as_vulkan_and_dxgi_do(tmp_path, layout):
    from test_scene_build import read_ktx2
    plan = scene.plan(scene.parse({**FORMATS_SCENE, "layout": layout}))
    values = _values(plan)
    record = build(plan, tmp_path / "s", lambda m: values[m["key"]])
    seen = set()
    for t in record["textures"]:
        path = tmp_path / "s" / t["files"][0]["name"]
        seen.add(t["format"])
        if layout == "ktx2":          # pyktx2's own VkFormat enum names the file's format
            k, _ = read_ktx2(path)
            assert k.vkFormat.name == t["vk_format"]
        else:                         # the DX10 header's DXGI_FORMAT
            assert struct.unpack("<I", path.read_bytes()[128:132])[0] == DXGI[t["dxgi_format"]]
    assert seen == set(textures.FORMATS)
    for p in record["passes"]:
        for s in p["samples"]:
            t = next(t for t in record["textures"] if t["name"] == s["texture"])
            assert (s["vk_format"], s["dxgi_format"]) == (t["vk_format"], t["dxgi_format"])


def test_png_scene_names_the_upload_format():
    plan = scene.plan(scene.parse({**PNG_SCENE, "layout": "slices"}))
    from stbn.scene_output import api_names
    got = {t["format"]: api_names(t) for t in plan["textures"]}
    assert got["PNG 16-bit x3"] == {"vk_format": "VK_FORMAT_R16G16B16A16_UNORM",
                                    "dxgi_format": "DXGI_FORMAT_R16G16B16A16_UNORM"}
    assert got["PNG 8-bit x2"]["vk_format"] == "VK_FORMAT_R8G8_UNORM"
    assert got["PNG 8-bit x1"]["dxgi_format"] == "DXGI_FORMAT_R8_UNORM"
