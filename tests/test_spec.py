"""Mask specs: canonical form, cache key, and one-line errors naming the field."""
import math

import numpy as np
import pytest
from conftest import write_exr

from stbn.spec import SpecError, normalize, request, spec_key


def test_defaults_are_filled_and_order_and_spelling_do_not_matter():
    a = {"kind": "scalar", "size": [64, 64, 16], "sigma": 1.9, "seed": 0}
    b = {"seed": 0.0, "sigma_z": 1.90, "size": "64x64x16", "sigma_xy": 1.9000, "kind": "scalar"}
    assert normalize(a) == normalize(b)
    assert spec_key(a) == spec_key(b)
    assert normalize(a)["density"] == 0.1 and normalize(a)["format"] == "png16"


def test_key_changes_with_any_field():
    base = {"size": [16, 16, 4]}
    keys = {spec_key(base), spec_key({**base, "seed": 1}), spec_key({**base, "sigma_z": 2.0}),
            spec_key({**base, "format": "npy"}), spec_key({**base, "ranks": "volume"})}
    assert len(keys) == 5


@pytest.mark.parametrize("raw,field", [
    ({"size": [0, 4, 4]}, "size"),
    ({"size": [-3, 4, 4]}, "size"),
    ({"size": "4x4x"}, "size"),
    ({"size": [4]}, "size"),                                # [W, H] is WxH: D = 1
    ({"size": [1 << 14, 1 << 14, 1]}, "size"),
    ({"sigma": 0}, "sigma"),
    ({"sigma": -1}, "sigma"),
    ({"sigma": math.nan}, "sigma"),
    ({"sigma": math.inf}, "sigma"),
    ({"sigma_z": "abc"}, "sigma_z"),
    ({"density": 0}, "density"),
    ({"density": 0.51}, "density"),
    ({"seed": -1}, "seed"),
    ({"seed": 1.5}, "seed"),
    ({"seed": True}, "seed"),
    ({"format": "jpg"}, "format"),
    ({"layout": "grid"}, "layout"),
    ({"layout": "stack", "format": "png8"}, "layout"),
    ({"ranks": "global"}, "ranks"),
    ({"kind": "nope"}, "kind"),
    ({"kind": {}}, "kind"),
    ({"colour": 1}, "colour"),
    ({"size": [4096, 4096, 1], "sigma": 64}, "sigma"),      # named as typed
    ({"size": [4096, 4096, 1], "sigma_xy": 64}, "sigma_xy"),
])
def test_bad_fields_are_named(raw, field):
    with pytest.raises(SpecError) as err:
        normalize(raw)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert "\n" not in str(err.value)


def test_envmap_key_follows_the_image_content(tmp_path):
    def write(value):
        write_exr(tmp_path / "sky.exr", value)

    raw = {"kind": "envmap", "size": [8, 8, 2], "image": str(tmp_path / "sky.exr")}
    write(1.0)
    spec = normalize(raw)
    assert len(spec["image_sha256"]) == 64
    assert normalize(spec) == spec                       # canonical form is a fixed point
    first = spec_key(raw)
    write(2.0)
    assert spec_key(raw) != first                        # same path, new content, new key
    with pytest.raises(SpecError) as err:
        normalize(spec)                                  # pinned to the old content
    assert err.value.field == "image_sha256"


def test_generate_takes_only_a_normalised_spec_and_its_key(tmp_path):
    from stbn.generate import generate
    spec, key = request({"size": [8, 8, 2]})
    with pytest.raises(TypeError, match="normalize"):
        generate({"size": [8, 8, 2]}, key, tmp_path / "raw")
    with pytest.raises(ValueError, match="not the key"):
        generate(spec, spec_key({"size": [8, 8, 2], "seed": 1}), tmp_path / "other")
    assert not (tmp_path / "raw").exists() and not (tmp_path / "other").exists()
    assert generate(spec, key, tmp_path / "m")["key"] == key


def test_one_request_builds_its_taps_and_hashes_its_image_once(tmp_path, monkeypatch):
    from stbn import distributions
    from stbn.generate import generate
    from stbn.kernels import filter_loss, taps
    image = tmp_path / "sky.exr"
    write_exr(image, np.linspace(0.1, 2.0, 16 * 8 * 3, dtype=np.float32).reshape(8, 16, 3))
    hashed = []
    digest = distributions.image_digest
    monkeypatch.setattr(distributions, "image_digest", lambda path: hashed.append(path) or digest(path))
    for i, raw in enumerate(({"size": [16, 16, 4], "filter_xy": "gauss:1.3435", "filter_z": "ema:0.1", "iterations": 5},
                {"kind": "envmap", "image": str(image), "size": [8, 8, 2], "iterations": 5},
                {"kind": "unitvec", "size": [8, 8, 2], "iterations": 5})):
        taps.energy_taps.cache_clear()
        filter_loss._weights.cache_clear()
        hashed.clear()
        generate(*request(raw), tmp_path / str(i))
        # the estimate, the engine and the figures share one build of each tap set
        assert taps.energy_taps.cache_info().misses <= 1, raw
        assert filter_loss._weights.cache_info().misses <= 1, raw
        assert len(hashed) == (1 if "image" in raw else 0), raw
