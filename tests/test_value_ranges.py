"""Values stay in their documented range in every file format, or the spec is refused."""
import numpy as np
import pytest
from conftest import write_exr

from stbn import masks
from stbn.generate import generate
from stbn.spec import SpecError, normalize, request


def _stored(folder):
    """The values as the files hold them (float formats read back exactly)."""
    if (folder / "mask.npy").exists():
        return np.load(folder / "mask.npy").astype(np.float64)
    return masks.load_mask(folder)


@pytest.mark.parametrize("fmt", ["npy", "exr-float", "exr-half"])
def test_unit_range_vectors_stay_below_one(tmp_path, fmt):
    # The draw's top stratum is [4095/4096, 1): float32 rounded one of them to 1.0
    # (seed 107), half rounds all of them to 1.0.
    generate(*request({"kind": "vector", "dim": 1, "size": [64, 64, 1], "seed": 107, "format": fmt,
              "iterations": 0, "start": "random"}), tmp_path / "v")
    v = _stored(tmp_path / "v").reshape(4096, -1)[:, 0]      # R (A holds the pdf, 1)
    assert v.min() >= 0 and v.max() < 1, v.max()


def test_scalar_half_values_stay_below_one(tmp_path):
    # 4095/4096 rounds to 1.0 in half precision.
    generate(*request({"size": [64, 64, 1], "format": "exr-half"}), tmp_path / "s")
    v = _stored(tmp_path / "s")
    assert v.max() == 1 - 2 ** -11 and v.min() == 0


def test_float_formats_refuse_more_ranks_than_float32_holds():
    # float32 holds 2^24 distinct values in [0.5, 1): a frame above that would repeat
    # values, so it is refused for npy / exr-float (png16 / tiff16 are quantised anyway).
    for raw in ({"size": [16384, 1025, 1], "format": "npy"},
                {"size": [16384, 1025, 1], "format": "exr-float"},
                {"size": [4096, 4096, 2], "format": "npy", "ranks": "volume"}):
        with pytest.raises(SpecError) as e:
            normalize(raw)
        assert e.value.field == "size" and "16777216" in str(e.value)
    normalize({"size": [4096, 4096, 1], "format": "npy"})       # 2^24: exact
    normalize({"size": [16384, 1025, 1], "format": "png16"})
    normalize({"size": [4096, 4096, 2], "format": "npy"})       # slice ranks: 2^24 each


def test_half_alpha_is_clamped_not_infinite(tmp_path):
    # All light in one pixel of the top row of a 256x128 map: pdf = 1 / its solid angle
    # (about 1.3e5 per steradian), above the largest half, 65504.
    lum = np.zeros((128, 256, 3))
    lum[0, 7] = 1.0
    image = write_exr(tmp_path / "spot.exr", lum)
    rec = generate(*request({"kind": "envmap", "image": str(image), "size": [4, 4, 1], "iterations": 0,
                    "start": "random", "format": "exr-half"}), tmp_path / "e")
    frame = masks.load_mask(tmp_path / "e")
    alpha = frame[..., 3]
    assert np.isfinite(frame).all() and (alpha == masks.HALF_MAX).all()
    generate(*request({**rec["spec"], "format": "exr-float"}), tmp_path / "f")
    assert (masks.load_mask(tmp_path / "f")[..., 3] > 1e5).all()    # float keeps the pdf
