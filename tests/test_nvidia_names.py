"""--names nvidia: the file names and 8-bit PNG layout of NVIDIA's STBN pack, which
engine code loads by name (stbn_scalar_2Dx1Dx1D_128x128x64x1_{i}.png, i = 0..63)."""
import json

import numpy as np
import pytest
from PIL import Image

from stbn import masks
from stbn.generate import generate
from stbn.spec import SpecError, normalize, request

QUICK = {"iterations": 0, "start": "random"}


def _pack(folder, stem, depth):
    """The frames of folder as the pack's loaders read them: STEM_i.png, i unpadded."""
    names = sorted(p.name for p in folder.iterdir())
    want = sorted([f"{stem}_{i}.png" for i in range(depth)] + ["mask.json"])
    assert names == want
    frames = []
    for i in range(depth):
        with Image.open(folder / f"{stem}_{i}.png") as im:
            assert im.info.keys().isdisjoint({"gamma", "srgb", "chromaticity"})
            frames.append((im.mode, np.asarray(im)))
    return frames


def test_scalar_files_are_the_packs(tmp_path):
    spec, key = request({"size": [16, 8, 12], "names": "nvidia"})
    assert spec["format"] == "png8" and spec["names"] == "nvidia"
    rec = generate(spec, key, tmp_path / "n")
    frames = _pack(tmp_path / "n", "stbn_scalar_2Dx1Dx1D_16x8x12x1", 12)
    assert {mode for mode, _ in frames} == {"L"}           # 8-bit grey, one channel
    # the same texels as a plain png8 mask of the spec, frame for frame
    plain = generate(*request({"size": [16, 8, 12], "format": "png8"}), tmp_path / "p")
    ours = np.stack([a for _, a in frames])
    np.testing.assert_array_equal(ours, np.round(masks.load_mask(tmp_path / "p") * 256).astype(np.uint8))
    assert [f["name"] for f in rec["files"]] == [f"stbn_scalar_2Dx1Dx1D_16x8x12x1_{i}.png" for i in range(12)]
    assert plain["key"] != rec["key"]
    # our own readers take frames in numeric order (10 after 9, not after 1)
    np.testing.assert_array_equal(np.round(masks.load_mask(tmp_path / "n") * 256), ours)


def test_names_stbn_is_the_default_spec():
    assert request({"names": "stbn"}) == request({})
    assert "names" not in normalize({})


@pytest.mark.parametrize("raw,stem", [
    ({"kind": "vector", "dim": 2, "range": "signed"}, "stbn_vec2_2Dx1D_8x8x3"),
    ({"kind": "vector", "dim": 1, "range": "signed"}, "stbn_vec1_2Dx1D_8x8x3"),
    ({"kind": "unitvec", "dim": 3}, "stbn_unitvec3_2Dx1D_8x8x3"),
    ({"kind": "unitvec", "dim": 1}, "stbn_unitvec1_2Dx1D_8x8x3"),
    ({"kind": "cosine"}, "stbn_unitvec3_cosine_2Dx1D_8x8x3")])
def test_vector_files_are_the_packs(tmp_path, raw, stem):
    rec = generate(*request({**raw, **QUICK, "size": [8, 8, 3], "names": "nvidia"}), tmp_path / "n")
    frames = _pack(tmp_path / "n", stem, 3)
    assert {mode for mode, _ in frames} == {"RGBA"}
    rgba = np.stack([a for _, a in frames]).astype(np.int64)
    dim = raw.get("dim", 3)
    assert (rgba[..., dim:3] == 0).all()                   # unused components: 0, as the pack
    v = (rgba[..., :dim] + 0.5) / 128 - 1                  # c = component * 0.5 + 0.5
    if raw["kind"] != "vector":
        assert np.allclose(np.linalg.norm(v, axis=-1), 1, atol=2 * dim ** 0.5 / 128)
    a = rgba[..., 3].ravel()
    if raw["kind"] == "cosine":      # A: where the pdf (z / pi) lies between its extremes
        assert a.min() == 0 and a.max() == 255
        z = rgba[..., 2].ravel()
        for lower, upper in zip(np.unique(z)[:-1], np.unique(z)[1:]):
            assert a[z == lower].max() <= a[z == upper].min()
    else:                            # constant pdf: 255
        assert (a == 255).all()
    assert "NVIDIA" in rec["encoding"]
    # our readers decode it as any png8 mask of the kind: component = 2 q / 256 - 1
    from stbn.kinds import KINDS
    decoded = KINDS[rec["spec"]["kind"]].decode(rec["spec"], masks.load_mask(tmp_path / "n"))
    np.testing.assert_array_equal(decoded, rgba[..., :dim] / 128 - 1)


@pytest.mark.parametrize("raw,field,words", [
    ({"names": "NVIDIA"}, "names", "must be one of stbn, nvidia"),
    ({"names": ""}, "names", "must be one of"),
    ({"names": 1}, "names", "must be one of"),
    ({"names": ["nvidia"]}, "names", "must be one of"),
    ({"names": {"a": 1}}, "names", "must be one of"),
    ({"names": "nvidia\0"}, "names", "must be one of"),
    ({"names": "nvidia", "format": "png16"}, "format", "must be png8, got png16"),
    ({"names": "nvidia", "format": "exr-half", "layout": "stack"}, "format", "must be png8"),
    ({"names": "nvidia", "size": [8, 8, 4, 2]}, "names", "3-D"),
    ({"names": "nvidia", "kind": "hemisphere"}, "names", "got hemisphere"),
    ({"names": "nvidia", "kind": "vector", "dim": 2}, "names", "dim 2 range unit"),
    ({"names": "nvidia", "kind": "vector", "dim": 4, "range": "signed"}, "names", "dim 4"),
    ({"names": "nvidia", "kind": "white"}, "names", "got white"),
])
def test_hostile_names(raw, field, words):
    with pytest.raises(SpecError) as e:
        normalize(raw)
    assert e.value.field == field and words in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_cli_names(tmp_path, cli):
    r = cli("generate", "scalar", "--size", "8x8x2", "--names", "nvidia", "-o", tmp_path / "n", "-q")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "n" / "stbn_scalar_2Dx1Dx1D_8x8x2x1_1.png").exists()
    assert json.loads((tmp_path / "n" / "mask.json").read_text())["spec"]["names"] == "nvidia"
    for args, words in ((["--names", "nvidia", "--format", "png16"], "stbn: error: --format: names nvidia"),
                        (["--names", "pack"], "stbn: error: --names: must be one of stbn, nvidia, got 'pack'"),
                        (["--names", "../../x"], "stbn: error: --names: must be one of")):
        r = cli("generate", "scalar", "--size", "8x8x2", *args, "-o", tmp_path / "bad", "-q")
        assert r.returncode == 2 and r.stderr.startswith(words) and len(r.stderr.splitlines()) == 1, r.stderr
        assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_service_serves_the_pack_names(tmp_path, cli):
    from conftest import Service
    svc = Service(tmp_path / "cache")
    try:
        bad = svc.http.post("/masks", json={"size": [8, 8, 2], "names": "nvidia", "format": "png16"})
        assert bad.status_code == 422 and "format: names nvidia" in bad.text
        spec, key = request({"size": [8, 8, 2], "names": "nvidia"})
        r = svc.http.post("/masks", json={"size": [8, 8, 2], "names": "nvidia"})
        assert r.status_code in (200, 202) and r.json()["key"] == key
        body = svc.wait(key)
        assert [f["name"] for f in body["files"]] == ["stbn_scalar_2Dx1Dx1D_8x8x2x1_0.png",
                                                      "stbn_scalar_2Dx1Dx1D_8x8x2x1_1.png", "mask.json"]
        r = cli("fetch", key, "--server", svc.url, "-o", tmp_path / "f")
        assert r.returncode == 0, r.stderr
        generate(spec, key, tmp_path / "local")
        for name in ("stbn_scalar_2Dx1Dx1D_8x8x2x1_0.png", "stbn_scalar_2Dx1Dx1D_8x8x2x1_1.png"):
            assert (tmp_path / "f" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()
    finally:
        svc.stop()
