"""Mask specs: canonical form, cache key, and one-line errors naming the field."""
import math

import pytest
from conftest import write_exr

from stbn.spec import SpecError, normalize, spec_key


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
    ({"size": [4, 4]}, "size"),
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
