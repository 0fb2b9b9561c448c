"""Envmap passes in scenes: the direction texture plus an R32F pdf texture, read back by
pyktx2 (and the DX10 layout for DDS); images relative to the manifest locally, and
only names inside --image-dir through a real `stbn serve`."""
import json
import struct

import numpy as np
import pytest

from conftest import run_cli as run, write_exr
from stbn import scene, textures
from stbn.generate import generate
from stbn.scene_output import build, member_values
from test_scene_build import channels_of, check_decoded, expected, read_ktx2
from test_service import Service

LUM = (0.3, 0.59, 0.11)


def sky():
    """A dim 16x8 lat-long map with a bright 2x2 sun and a coloured band."""
    px = np.full((8, 16, 3), 0.05)
    px[2:4, 5:7] = 40.0
    px[5, :, 0] = 1.5
    return px


def manifest(**top):
    return {"tile": [8, 6], "seed": 3, **top, "pass": [
        {"name": "env", "sampling": "envmap", "image": "sky.exr", "depth": 2, "bits": 16},
        {"name": "d", "sampling": "scalar", "depth": 2}]}


def toml_of(m):
    lines = [f"tile = {m['tile']}", f"seed = {m['seed']}"] + (
        [f'layout = "{m["layout"]}"'] if "layout" in m else [])
    for p in m["pass"]:
        lines.append("[[pass]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in p.items()]
    return "\n".join(lines) + "\n"


def independent_pdf(px, dirs):
    """The density per steradian of directions under the piecewise-constant map, from
    its pixels alone: luminance of the pixel hit / integral of luminance over the sphere."""
    hm, wm = px.shape[:2]
    lum = px @ np.array(LUM)
    band = np.cos(np.pi * np.arange(hm) / hm) - np.cos(np.pi * np.arange(1, hm + 1) / hm)
    total = (lum * band[:, None] * 2 * np.pi / wm).sum()
    theta = np.arccos(np.clip(dirs[..., 2], -1, 1))
    phi = np.mod(np.arctan2(dirs[..., 1], dirs[..., 0]), 2 * np.pi)
    row = np.minimum((theta / np.pi * hm).astype(int), hm - 1)
    col = np.minimum((phi / (2 * np.pi) * wm).astype(int), wm - 1)
    return lum[row, col] / total


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The plan (images relative to the manifest's folder) and its members, generated
    independently of any build."""
    folder = tmp_path_factory.mktemp("envscene")
    write_exr(folder / "sky.exr", sky())
    plan = scene.plan(scene.parse(manifest()), scene.local_images(folder))
    values = {}
    for m in plan["members"]:
        generate(m["spec"], m["key"], folder / m["key"])
        values[m["key"]] = member_values(folder / m["key"], m)
    return folder, plan, values


def test_plan_keeps_the_pdf_in_an_r32f_texture(made):
    folder, plan, _ = made
    env = next(p for p in plan["passes"] if p["name"] == "env")
    sample, = env["samples"]
    assert sample["format"] == "RGBA16" and sample["channels"] == "rgb"
    assert sample["pdf"]["format"] == "R32F" and sample["pdf"]["channels"] == "r"
    pdf_tex = next(t for t in plan["textures"] if t["name"] == sample["pdf"]["texture"])
    assert pdf_tex["channels"] == [{"mask": sample["key"], "component": "pdf", "label": "env"}]
    assert (pdf_tex["size"], pdf_tex["layers"]) == ([8, 6], 2)
    member = next(m for m in plan["members"] if m["key"] == sample["key"])
    assert member["components"] == ["x", "y", "z", "pdf"]
    assert member["spec"]["format"] == "exr-float" and member["spec"]["image_sha256"]
    assert member["spec"]["image"] == str((folder / "sky.exr").resolve())
    assert [c["name"] for c in env["components"]] == ["x", "y", "z", "pdf"]
    assert "steradian" in env["components"][3]["meaning"]
    assert env["image"] == "sky.exr"


def test_shared_and_spp_envmap_masks_keep_their_own_pdf(made):
    folder, _, _ = made
    env = {"sampling": "envmap", "image": "sky.exr", "depth": 2}
    plan = scene.plan(scene.parse({"tile": [8, 6], "pass": [
        {"name": "a", **env}, {"name": "b", **env}, {"name": "c", **env, "spp": 2}]}),
        scene.local_images(folder))
    a, b, c = (p["samples"] for p in plan["passes"])
    assert len(plan["members"]) == 2 and c[0]["key"] == a[0]["key"] == b[0]["key"] != c[1]["key"]
    assert a[0]["pdf"]["texture"] == b[0]["pdf"]["texture"] == c[0]["pdf"]["texture"] != c[1]["pdf"]["texture"]
    assert a[0]["offset"] == [0, 0] and b[0]["offset"] != [0, 0]     # one offset for direction and pdf
    assert sorted(t["format"] for t in plan["textures"]) == ["R32F", "R32F", "RGBA8", "RGBA8"]


def test_member_values_carry_the_engines_pdf(made):
    folder, plan, values = made
    member = next(m for m in plan["members"] if m["sampling"] == "envmap")
    v = values[member["key"]]
    assert v.shape == (2, 6, 8, 4)
    np.testing.assert_allclose(np.linalg.norm(v[..., :3], axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(v[..., 3], independent_pdf(sky(), v[..., :3]), rtol=1e-5)
    assert (v[..., 3] > 0).all() and v[..., 3].max() > 10 * v[..., 3].min()   # not a constant


@pytest.mark.parametrize("layout", ["ktx2", "dds"])
def test_build_reads_back_with_the_pdf(made, tmp_path, layout):
    folder, _, values = made
    plan = scene.plan(scene.parse(manifest(layout=layout)), scene.local_images(folder))
    out = tmp_path / layout
    record = build(plan, out, lambda m: values[m["key"]])
    env = next(p for p in record["passes"] if p["name"] == "env")
    sample, = env["samples"]
    v = values[sample["mask_key"]]

    def texels(name, fmt):
        if layout == "ktx2":
            k, layers = read_ktx2(out / name)
            assert k.layerCount == 2 and (k.pixelWidth, k.pixelHeight) == (8, 6)
            return layers
        data = (out / name).read_bytes()
        _, dxgi, width, dtype = textures.FORMATS[fmt]
        assert data[84:88] == b"DX10" and struct.unpack_from("<5I", data, 128) == (dxgi, 3, 0, 2, 0)
        return np.frombuffer(data[148:], dtype=np.dtype(dtype).newbyteorder("<")).reshape(2, 6, 8, width)

    dirs = texels(sample["files"][0], sample["format"])[..., channels_of(sample)]
    src = next(x for x in plan["passes"] if x["name"] == "env")["samples"][0]
    want, x, storage = expected(plan, {k: val[..., :3] if val.shape[-1] == 4 else val
                                       for k, val in values.items()}, src, None)
    np.testing.assert_array_equal(dirs, want)
    check_decoded(dirs, x, storage)
    pdf = texels(sample["pdf"]["files"][0], "R32F")[..., 0]
    assert pdf.dtype == np.float32
    np.testing.assert_array_equal(pdf, v[..., 3].astype(np.float32))     # the engine's pdf, exactly
    np.testing.assert_allclose(pdf, independent_pdf(sky(), 2.0 * x - 1.0), rtol=1e-5)
    tex = next(t for t in record["textures"] if t["name"] == sample["pdf"]["texture"])
    assert tex["format"] == "R32F" and tex["channels"] == {"r": "env.pdf"}


@pytest.mark.slow
def test_cli_build_reads_images_relative_to_the_manifest(made, tmp_path):
    folder, plan, values = made
    path = folder / "scene.toml"
    path.write_text(toml_of(manifest()))
    r = run("scene", "build", path, "-o", tmp_path / "cli", "-q", cwd=tmp_path)   # another cwd
    assert r.returncode == 0, r.stderr
    build(plan, tmp_path / "api", lambda m: values[m["key"]])
    for f in sorted((tmp_path / "api").iterdir()):
        assert (tmp_path / "cli" / f.name).read_bytes() == f.read_bytes(), f.name
    r = run("scene", "plan", path, cwd=tmp_path)
    assert r.returncode == 0 and "pdf tex" in r.stdout and "R32F" in r.stdout, r.stderr


BAD = [
    ({"sampling": "envmap"}, "pass env: image: required for envmap sampling"),
    ({"sampling": "envmap", "image": ""}, "pass env: image: must be a lat-long EXR or HDR file name"),
    ({"sampling": "envmap", "image": 7}, "pass env: image: must be a lat-long EXR or HDR file name"),
    ({"sampling": "envmap", "image": "missing.exr"}, "pass env: image: "),
    ({"sampling": "envmap", "image": "notes.exr"}, "pass env: image: "),
    ({"sampling": "envmap", "image": "sky.exr", "encoding": "float"}, "pass env: encoding: "),
    ({"sampling": "cosine", "image": "sky.exr"}, "pass env: image: applies only to envmap sampling"),
]


@pytest.mark.parametrize("fields,line", BAD + [
    ({"sampling": "envmap", "image": "sky.exr", "layout": "stack-png"}, "pass env: sampling: envmap stores"),
])
@pytest.mark.slow
def test_bad_envmap_passes_exit_2_nothing_written(tmp_path, fields, line):
    write_exr(tmp_path / "sky.exr", 1.0)
    (tmp_path / "notes.exr").write_text("not an image\n")
    fields = dict(fields)
    layout = fields.pop("layout", None)
    m = {"tile": [4, 4], "seed": 0, **({"layout": layout} if layout else {}),
         "pass": [{"name": "env", "depth": 1, **fields}]}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(m))
    before = sorted(tmp_path.iterdir())
    for cmd in ("build", "plan"):
        r = run("scene", cmd, path, *(["-o", tmp_path / "out"] if cmd == "build" else []))
        err = r.stderr.strip()
        assert r.returncode == 2 and err.startswith("stbn: error: " + line), err
        assert "\n" not in err and "Traceback" not in err
    assert sorted(tmp_path.iterdir()) == before


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("envsvc")
    images = tmp / "images"
    images.mkdir()
    write_exr(images / "sky.exr", sky())
    (images / "notes.exr").write_text("SECRET-CONTENT of a file that is no image\n")
    write_exr(tmp / "outside.exr", sky())
    (images / "link.exr").symlink_to(tmp / "outside.exr")
    s = Service(tmp / "cache", "--workers", "1", "--image-dir", str(images))
    yield s, tmp
    s.stop()


@pytest.mark.slow
def test_post_scenes_resolves_images_in_the_image_dir(svc, tmp_path):
    s, _ = svc
    r = s.http.post("/scenes", json=manifest())
    assert r.status_code in (200, 202), r.text
    plan = r.json()["plan"]
    env = next(m for m in plan["members"] if m["sampling"] == "envmap")
    assert env["spec"]["image"] == "sky.exr" and env["spec"]["format"] == "exr-float"
    ready = s.wait(env["key"])
    assert [f["name"] for f in ready["files"]] == ["mask.exr", "mask.json"]
    # the same scene through `stbn scene request` gives the local build's texture bytes
    (tmp_path / "sky.exr").write_bytes(b"")           # the server's image is used, not this
    local = tmp_path / "local"
    local.mkdir()
    write_exr(local / "sky.exr", sky())
    for folder in (tmp_path, local):
        (folder / "scene.toml").write_text(toml_of(manifest()))
    r = run("scene", "request", tmp_path / "scene.toml", "-o", tmp_path / "remote", "--server", s.url, "-q")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()               # scene KEY, then mask  KEY  PASSES per member
    assert lines[0].startswith("scene ") and [line.split()[1] for line in lines[1:]] == [
        m["key"] for m in plan["members"]]
    r = run("scene", "build", local / "scene.toml", "-o", tmp_path / "built", "-q")
    assert r.returncode == 0, r.stderr
    remote = json.loads((tmp_path / "remote" / "scene.json").read_text())
    built = json.loads((tmp_path / "built" / "scene.json").read_text())
    for a, b in zip(remote["textures"], built["textures"]):
        assert a["files"] == b["files"], a["name"]       # names, bytes and sha256 of each file
    assert remote["passes"][0]["samples"][0]["pdf"]["files"] == built["passes"][0]["samples"][0]["pdf"]["files"]


@pytest.mark.parametrize("name", ["../outside.exr", "link.exr", "missing.exr", "notes.exr", "/etc/passwd",
                                  "sky.exr\0", "."])
def test_bad_image_names_get_422_naming_the_pass(svc, name):
    s, tmp = svc
    before = s.http.get("/masks").json()["total"]
    body = manifest()
    body["pass"][0]["image"] = name
    r = s.http.post("/scenes", content=json.dumps(body), headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail.startswith("pass env: image: ") and "\n" not in detail
    assert str(tmp) not in detail and "SECRET" not in detail and "passwd" not in detail
    assert s.http.get("/masks").json()["total"] == before            # nothing queued


def test_request_of_a_bad_image_name_exits_2_nothing_written(svc, tmp_path):
    s, tmp = svc
    m = manifest()
    m["pass"][0]["image"] = "../outside.exr"
    (tmp_path / "scene.toml").write_text(toml_of(m))
    r = run("scene", "request", tmp_path / "scene.toml", "-o", tmp_path / "out", "--server", s.url, "-q")
    err = r.stderr.strip()
    assert r.returncode == 2 and err.startswith("stbn: error: pass env: image: "), err
    assert "\n" not in err and str(tmp) not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.toml"]


@pytest.mark.slow
def test_a_server_without_an_image_dir_reads_no_scene_images(tmp_path):
    s = Service(tmp_path / "cache", "--api-only")
    try:
        r = s.http.post("/scenes", json=manifest())
        assert r.status_code == 422
        assert r.json()["detail"] == "pass env: image: this server reads no images (start it with --image-dir DIR)"
        schema = s.http.get("/openapi.json").json()["paths"]["/scenes"]["post"]
        passes = schema["requestBody"]["content"]["application/json"]["schema"]["properties"]["pass"]
        props = passes["items"]["properties"]
        assert "image" in props and "envmap" in props["sampling"]["enum"]
    finally:
        s.stop()
