"""Output files: every format and layout, exact quantisation, atomic publishing."""
import json

import numpy as np
import OpenImageIO as oiio
import pytest

from stbn import masks
from stbn.engines import slice_ranks
from stbn.generate import generate
from stbn.spec import request


@pytest.fixture(scope="module")
def small_spec():
    return {"kind": "scalar", "size": [12, 8, 5], "seed": 4}


def _read_native(path, subimage=0):
    inp = oiio.ImageInput.open(str(path))
    inp.seek_subimage(subimage, 0)
    spec = inp.spec()
    data = inp.read_image(str(spec.format))
    inp.close()
    return spec, np.asarray(data)


@pytest.mark.parametrize("fmt,layout", [("png8", "slices"), ("png16", "slices"),
                                        ("tiff16", "slices"), ("tiff16", "stack"),
                                        ("exr-half", "slices"), ("exr-float", "stack"),
                                        ("npy", "slices")])
def test_formats_hold_the_quantised_values(tmp_path, small_spec, fmt, layout):
    out = tmp_path / "mask"
    record = generate(*request({**small_spec, "format": fmt, "layout": layout}), out)
    values = masks.load_mask(out)
    assert values.shape == (5, 8, 12)
    names = sorted(p.name for p in out.iterdir())
    assert "mask.json" in names
    files = {f["name"] for f in record["files"]}
    assert files == set(names) - {"mask.json"}
    saved = json.loads((out / "mask.json").read_text())
    assert saved["key"] == record["key"] and saved["spec"]["format"] == fmt
    ranks = np.rint(values * 96).astype(int)     # slice ranks: 12 * 8 = 96 per frame
    if fmt in ("png16", "tiff16", "exr-float", "npy"):
        for frame in ranks:                      # exact: every frame a permutation
            assert sorted(frame.ravel()) == list(range(96))
    if fmt == "png8":
        spec, pixels = _read_native(out / "mask_0000.png")
        assert str(spec.format) == "uint8" and pixels.shape == (8, 12, 1)
        assert np.array_equal(pixels[..., 0], np.floor(values[0] * 256))
    if fmt == "tiff16" and layout == "stack":
        spec, pixels = _read_native(out / "mask.tif", subimage=4)
        assert np.array_equal(pixels[..., 0], np.floor(values[4] * 65536))
    if layout == "slices" and fmt != "npy":
        assert len(names) == 6 and names[1].endswith("_0000." + masks.EXTENSIONS[fmt])


def test_quantize_is_floor_and_clips():
    v = np.array([0.0, 0.5, 255.5 / 256, 0.999999, 1.0])
    assert masks.quantize(v, 8).tolist() == [0, 128, 255, 255, 255]
    assert masks.quantize(v, 16).tolist() == [0, 32768, 65408, 65535, 65535]


def test_slice_ranks_are_per_frame_permutations_in_volume_order():
    volume = np.random.default_rng(1).permutation(4 * 3 * 2).reshape(2, 3, 4)
    ranks = slice_ranks(volume)
    for z in range(2):
        assert sorted(ranks[z].ravel()) == list(range(12))
        order = np.argsort(volume[z].ravel())
        assert np.array_equal(ranks[z].ravel()[order], np.arange(12))


def test_publish_into_existing_folder_replaces_files(tmp_path, small_spec):
    out = tmp_path / "m"
    generate(*request({**small_spec, "format": "npy"}), out)
    first = (out / "mask.npy").read_bytes()
    generate(*request({**small_spec, "format": "npy", "seed": 5}), out)
    assert (out / "mask.npy").read_bytes() != first
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no staging left


def test_replacing_a_longer_mask_removes_its_extra_frames_only(tmp_path, small_spec):
    out = tmp_path / "m"
    generate(*request({**small_spec, "format": "png8"}), out)                   # 5 frames
    (out / "notes.txt").write_text("the artist's file")
    generate(*request({**small_spec, "size": [12, 8, 2], "format": "png8"}), out)
    assert sorted(p.name for p in out.iterdir()) == ["mask.json", "mask_0000.png",
                                                     "mask_0001.png", "notes.txt"]
    assert masks.load_mask(out).shape == (2, 8, 12)


def test_failed_write_leaves_nothing(tmp_path, small_spec, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("disk full")
    monkeypatch.setattr(masks, "write_files", broken)
    with pytest.raises(OSError):
        generate(*request(small_spec), tmp_path / "never")
    assert list(tmp_path.iterdir()) == []


def test_load_mask_reads_other_tools_frames(tmp_path):
    """A folder of 8-bit PNG frames as other generators write them, in frame order."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(3, 6, 5), dtype=np.uint8)
    for z in (2, 0, 1):
        out = oiio.ImageOutput.create(str(tmp_path / f"stbn_{z}.png"))
        out.open(str(tmp_path / f"stbn_{z}.png"), oiio.ImageSpec(5, 6, 1, "uint8"))
        out.write_image(frames[z][..., None])
        out.close()
    np.testing.assert_array_equal(masks.load_mask(tmp_path), frames / 256.0)
