"""Mask requests: normalised once, then identified by their cache key.

One definition serves the CLI (flags), the service (JSON bodies) and the cache (the key
is the sha256 of the canonical spec plus the engine version). The fields come from the
kind's entry in stbn.kinds; every error names its field and the allowed values, so the
CLI and the API can show the same line.
"""
import hashlib
import json

from stbn import ENGINE_VERSION, masks
from stbn.fields import COMMON, STACK_FORMATS, SpecError
from stbn.kinds import KINDS


class NormalSpec(dict):
    """A spec that normalize() returned: checked, canonical, derived fields filled in
    (an env map's image_sha256). generate() takes only these, so nothing normalises,
    hashes an image or builds taps twice for one request."""


def _check_filters(spec):
    if spec["filter_xy"] == spec["filter_z"] == "none" and spec["combine"] != "product":
        raise SpecError("combine", "applies only with filter_xy or filter_z, "
                                   f"got {spec['combine']!r} with both none")


def _check_names(spec):
    if spec["names"] is None:
        return
    if spec["format"] != "png8":
        raise SpecError("format", f"names nvidia writes the pack's 8-bit PNGs: must be png8, "
                                  f"got {spec['format']}")
    try:
        masks.nvidia_stem(spec)
    except ValueError as e:
        raise SpecError("names", str(e)) from None


# Shorthands accepted on input and expanded before anything else: name -> fields.
ALIASES = {"sigma": ("sigma_xy", "sigma_z")}


def fields_of(kind):
    return COMMON + KINDS[kind].fields


def normalize(raw):
    """The canonical spec: known fields only, checked, defaults filled, sorted keys."""
    if not isinstance(raw, dict):
        raise SpecError("spec", "must be a JSON object")
    raw = dict(raw)
    kind = raw.pop("kind", "scalar")
    if not isinstance(kind, str) or kind not in KINDS:
        raise SpecError("kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    fields = fields_of(kind)
    names = {f.name for f in fields}
    typed = {}               # field -> the alias the user wrote for it
    for alias, targets in ALIASES.items():
        if alias in raw and all(t in names for t in targets):
            value = raw.pop(alias)
            for t in targets:
                if t not in raw:
                    raw[t], typed[t] = value, alias
    unknown = sorted(set(raw) - names)
    if unknown:
        raise SpecError(unknown[0], f"unknown field for kind {kind} (allowed: {', '.join(sorted(names))})")
    if raw.get("names") == "nvidia" and raw.get("format") is None:
        raw["format"] = "png8"              # the pack's files are 8-bit PNGs
    spec = {"kind": kind}
    try:
        for f in fields:
            spec[f.name] = f.check(raw[f.name] if f.name in raw and raw[f.name] is not None else f.default)
        if len(spec["size"]) == 4 and kind != "scalar":
            raise SpecError("size", f"4-D sizes (WxHxDxT) are for scalar masks, got kind {kind}")
        if spec["layout"] == "stack" and spec["format"] not in STACK_FORMATS:
            raise SpecError("layout", f"stack needs format {', '.join(STACK_FORMATS)}, got {spec['format']}")
        _check_filters(spec)
        _check_names(spec)
        KINDS[kind].check(spec)
    except SpecError as e:   # report it under the name the user wrote
        if e.field in typed:
            raise SpecError(typed[e.field], e.message) from None
        raise
    optional = {f.name for f in fields if f.optional}
    return NormalSpec(sorted((k, v) for k, v in spec.items() if not (k in optional and v is None)))


def canonical_json(spec):
    return json.dumps(spec, sort_keys=True, separators=(",", ":"))


def spec_key(spec):
    """Cache key: sha256 of the canonical spec and the engine version. A NormalSpec is
    hashed as it is; anything else (a spec read back from JSON, a test's dict) is
    normalised first."""
    spec = spec if isinstance(spec, NormalSpec) else normalize(spec)
    body = canonical_json({"engine": ENGINE_VERSION, "spec": spec})
    return hashlib.sha256(body.encode()).hexdigest()


def request(raw):
    """(spec, key) of a raw request: the one normalisation, and the key of its result."""
    spec = normalize(raw)
    return spec, spec_key(spec)
