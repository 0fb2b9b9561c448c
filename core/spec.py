"""Mask requests: fields, validation, canonical form and cache key.

One definition serves the CLI (flags), the service (JSON bodies) and the cache (the key
is the sha256 of the canonical spec plus the engine version). Every error names its
field and the allowed values, so the CLI and the API can show the same line.
"""
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any, Callable

from stbn import ENGINE_VERSION, baselines, filters
from stbn.kernels.taps import AXES

MAX_AXIS = 1 << 14
MAX_VOXELS = 1 << 25
# Energy sigmas outside this range give masks worse than white noise, so they are
# refused (lf_xy of white noise about 0.048; lf_z at D = 64 about 0.22). Small sigmas
# leave energies tied, and the lowest-index tie-break lays an ordered ramp: 64x64 lf_xy
# 0.62 at sigma 0.05-0.25 (one tap), 0.080 at 0.3; at 0.5 (nine taps) 0.0074 with the
# default density but 0.058 with density 1e-6; at 0.7 (21 taps) 0.0012 even then. Above
# 6 the kernel is wider than the blue-noise band that lf_xy measures: 64x64 lf_xy 0.011
# at 6, 0.098 at 8, 0.86-0.99 at 20-64 (9x9: 0.64 at 7). Along Z (16x16x64): lf_z 0.088
# at 6, 0.21-0.23 at 0.05 and 64. At the limits, 64x64x16: sigma 0.7 lf_xy 0.0004 lf_z
# 0.013, sigma 6 lf_xy 0.011 lf_z 0.0028 (white 0.049 / 0.130).
SIGMA_RANGE = (0.7, 6.0)
# The swap energy exp(-d^2 / sigma_i^2) is the Gaussian of sigma sigma_i / sqrt 2, and
# the curve start runs the scalar engine with it: the same range, times sqrt 2. At
# 32x32x16, 4000 steps, lf_xy / lf_z of unitvec 2, vector 2 signed, unitvec 3 (white
# noise 0.044 / 0.131): curve start, 1.0: 0.0017 / 0.0095, 0.0032 / 0.026, 0.0031 /
# 0.013; 8.4: 0.013 / 0.011, 0.014 / 0.047, 0.017 / 0.053; random start, 8.4: 0.024 /
# 0.072, 0.025 / 0.071, 0.024 / 0.068; sigma_i 0.05 (curve): lf_xy 0.53-0.82.
SIGMA_I_RANGE = (1.0, 8.4)
# Float formats hold rank / count exactly only up to 2^24 levels (float32 mantissa);
# larger frames (or volumes, ranks=volume) would not be permutations there.
MAX_FLOAT_LEVELS = 1 << 24
# Work bound: the estimated run time on the 2-core CI machine, from rates measured there
# (bench/limits.py). Void and cluster costs about (taps + SCALAR_OVERHEAD) / SCALAR_RATE
# seconds per voxel (the searches and cache misses of large volumes are the overhead:
# 128x128x64 2.6 s, 512x512x128 173 s, 128x128x16 at sigma 6 2.1 s), so no scalar spec
# within MAX_VOXELS and SIGMA_RANGE reaches the bound; vector specs can by far.
MAX_SECONDS = 1200
SCALAR_RATE = 2.5e8
SCALAR_OVERHEAD = 1200
SWAP_RATE = 2.8e8     # tap visits per second of the swap steps
FORMATS = ("png8", "png16", "exr-half", "exr-float", "tiff16", "npy")
STACK_FORMATS = ("exr-half", "exr-float", "tiff16")
LAYOUTS = ("slices", "stack")


class SpecError(ValueError):
    """A bad request field; str() is the one line shown to the user."""

    def __init__(self, field, message):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def _number(field, value, lo, hi, lo_open=True):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SpecError(field, f"must be a number, got {value!r}")
    try:
        v = float(value) + 0.0        # + 0.0: -0.0 is 0.0, so one value has one key
    except OverflowError:             # an integer beyond any float: out of range
        v = math.inf
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        raise SpecError(field, f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return v


def _integer(field, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise SpecError(field, f"must be an integer in [{lo}, {hi}], got {value!r}")
    if not lo <= value <= hi:
        raise SpecError(field, f"must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _choice(field, value, allowed):
    if value not in allowed:
        raise SpecError(field, f"must be one of {', '.join(allowed)}, got {value!r}")
    return value


def parse_size(text):
    """'WxHxD' (or 'WxH', D = 1; or 'WxHxDxT', a 4-D mask) as a list of ints."""
    parts = str(text).lower().split("x")
    try:
        size = [int(p) for p in parts]
    except ValueError:
        size = None
    if size is None or len(size) not in (2, 3, 4):
        raise SpecError("size", f"must be WxHxD or WxHxDxT with integers, got {text!r}")
    return size + [1] * (3 - len(size))


def check_size(value):
    """[W, H, D] or [W, H, D, T]; T = 1 is the 3-D mask (the same spec, key and bytes)."""
    if isinstance(value, str):
        value = parse_size(value)
    if not isinstance(value, (list, tuple)) or len(value) not in (3, 4):
        raise SpecError("size", f"must be [W, H, D] or [W, H, D, T], got {value!r}")
    size = [_integer("size", v, 1, MAX_AXIS) for v in value]
    if size[3:] == [1]:
        size = size[:3]
    if math.prod(size) > MAX_VOXELS:
        raise SpecError("size", f"{'*'.join('WHDT'[:len(size)])} must be at most {MAX_VOXELS}, "
                                f"got {math.prod(size)}")
    return size


@dataclass(frozen=True)
class Field:
    name: str
    default: Any
    check: Callable[[Any], Any]
    help: str
    metavar: str = "V"      # how --help shows the value
    # Fields added after masks were cached: left out of the canonical spec while None,
    # so that older specs keep their keys. json_type: their type in the API schema.
    optional: bool = False
    json_type: str = "string"


COMMON = [
    Field("size", [64, 64, 16], check_size, "mask size, D frames (WxH: D = 1)", "WxHxD"),
    Field("seed", 0, lambda v: _integer("seed", v, 0, 2**63 - 1), "random seed", "N"),
    Field("format", "png16", lambda v: _choice("format", v, FORMATS), "output file format",
          "{" + ",".join(FORMATS) + "}"),
    Field("layout", "slices", lambda v: _choice("layout", v, LAYOUTS),
          "one file per frame, or one multi-image file (EXR/TIFF)", "{slices,stack}"),
]

SCALAR = [
    Field("sigma_xy", 1.9, lambda v: _number("sigma_xy", v, *SIGMA_RANGE, lo_open=False),
          "spatial energy sigma (px)", "S"),
    Field("sigma_z", 1.9, lambda v: _number("sigma_z", v, *SIGMA_RANGE, lo_open=False),
          "temporal energy sigma (frames)", "S"),
    Field("density", 0.1, lambda v: _number("density", v, 0, 0.5), "initial pattern density", "D"),
    Field("ranks", "slice", lambda v: _choice("ranks", v, ("slice", "volume")),
          "slice: every frame an exact permutation; volume: global ranks", "{slice,volume}"),
    # 4-D masks (size WxHxDxT) and stratified time: stbn.kernels.taps, stbn.stratified.
    Field("axes", None, lambda v: v if v is None else _choice("axes", v, AXES),
          "energy grouping of a 4-D size: 2x1x1 (XY, Z, W each their own Gaussian) or "
          "2x2 (XY and ZW planes); default 2x1x1", "{2x1x1,2x2}", optional=True),
    Field("sigma_w", None, lambda v: v if v is None else _number("sigma_w", v, *SIGMA_RANGE, lo_open=False),
          "energy sigma along the 4th axis W of a 4-D size (default sigma_z)", "S",
          optional=True, json_type="number"),
    Field("time", None, lambda v: None if v in (None, "blue") else _choice("time", v, TIMES),
          "blue: void and cluster over space and time; stratified: every pixel's D values "
          "fall one in each of D strata of [0, 1), every frame blue", "{blue,stratified}",
          optional=True),
]
TIMES = ("blue", "stratified")

def _scalar_seconds(size, sigma, field, sigma_w=None, axes=None):
    """Estimated seconds of one void-and-cluster run (every voxel splats its taps)."""
    from stbn.kernels.taps import energy_taps   # cheap: NumPy only
    try:
        taps = energy_taps(size, *sigma, sigma_w, axes)
    except ValueError as e:
        raise SpecError(field, f"too large for this size: {e}") from None
    return math.prod(size) * (taps.count + SCALAR_OVERHEAD) / SCALAR_RATE


def _scalar_check(spec):
    """Combinations: the 4th axis's fields need a 4-D size, stratified time a 3-D one."""
    size, shown = spec["size"], "x".join(map(str, spec["size"]))
    if len(size) == 4:
        spec["axes"] = spec["axes"] or "2x1x1"
        spec["sigma_w"] = spec["sigma_z"] if spec["sigma_w"] is None else spec["sigma_w"]
        if spec["time"] is not None:
            raise SpecError("time", f"stratified needs a 3-D size WxHxD, got {shown}")
        if (spec["filter_xy"], spec["filter_z"]) != ("none", "none"):
            raise SpecError("filter_xy", f"filter-adapted masks need a 3-D size WxHxD, got {shown}")
    else:
        for name in ("axes", "sigma_w"):
            if spec[name] is not None:
                raise SpecError(name, f"needs a 4-D size WxHxDxT with T > 1, got {shown}")
    if spec["time"] == "stratified":
        w, h, d = size
        if (w * h) % d:
            raise SpecError("time", f"stratified needs D to divide W*H (D strata of equal "
                                    f"size per frame), got {w}*{h} = {w * h} and D = {d}")
        if spec["ranks"] != "slice":
            raise SpecError("ranks", "stratified masks are ranked per frame: must be slice, "
                                     f"got {spec['ranks']!r}")
        if (spec["filter_xy"], spec["filter_z"]) != ("none", "none"):
            raise SpecError("time", "stratified does not combine with filter_xy / filter_z")
    if spec["filter_xy"] == spec["filter_z"] == "none":
        for name in ("iterations", "time_budget"):     # void and cluster has no schedule
            if spec[name]:
                raise SpecError(name, "applies to scalar masks only with filter_xy or filter_z, "
                                      f"got {spec[name]!r} with both none")
    elif spec["iterations"]:
        _swap_check(spec)                              # the filter loss's swaps
    w, h = size[:2]
    levels = w * h * (math.prod(size[2:]) if spec["ranks"] == "volume" else 1)
    if spec["format"] in ("npy", "exr-float") and levels > MAX_FLOAT_LEVELS:
        raise SpecError("size", f"{levels} ranks do not fit float32 exactly in {spec['format']} "
                                f"(at most {MAX_FLOAT_LEVELS}); use png16 or tiff16, or fewer pixels")


def _exponent(value):
    return "auto" if value == "auto" else _number("exponent", value, 0, 8)


def _image(value):
    from stbn.distributions import check_image   # reads and checks the file
    return check_image(value)


def schedule(iterations):
    """The swap optimiser's schedule fields, with the kind's default step count (vector
    kinds; scalar masks with filters, whose void-and-cluster start does most of it)."""
    return [
        Field("iterations", iterations, lambda v: _integer("iterations", v, 0, 10**7),
              "optimisation steps (part of the mask's identity)", "N"),
        Field("time_budget", 0, lambda v: _number("time_budget", v, 0, 86400, lo_open=False),
              "stop after this many seconds (0: no limit); the result then depends on speed",
              "SECONDS"),
    ]

# Vector kinds (swap optimiser): the energy and the optimisation schedule.
SWAP = [
    Field("sigma_i", 1.9, lambda v: _number("sigma_i", v, *SIGMA_I_RANGE, lo_open=False),
          "position sigma of the energy (px)", "S"),
    Field("sigma_s", 1.0, lambda v: _number("sigma_s", v, 0, 64), "value sigma of the energy", "S"),
    Field("exponent", "auto", _exponent, "value distance exponent, auto = components / 3",
          "{auto,E}"),
    Field("distance", "l2", lambda v: _choice("distance", v, ("l2", "l1")), "value distance",
          "{l2,l1}"),
    Field("temporal_weight", 3.0, lambda v: _number("temporal_weight", v, 0, 16, lo_open=False),
          "weight of the same-column (temporal) pairs; 1 is the talk's energy", "W"),
    Field("start", "curve", lambda v: _choice("start", v, ("curve", "random")),
          "curve: a scalar STBN mask's ranks mapped along a curve through value space; "
          "random: a random arrangement", "{curve,random}"),
] + schedule(4000)
VECTOR = [
    Field("dim", 2, lambda v: _integer("dim", v, 1, 4), "components", "{1,2,3,4}"),
    Field("range", "unit", lambda v: _choice("range", v, ("unit", "signed")),
          "unit: [0,1)^dim, signed: [-1,1]^dim", "{unit,signed}"),
]
UNITVEC = [Field("dim", 3, lambda v: _integer("dim", v, 1, 3), "1: +-1, 2: circle, 3: sphere",
                 "{1,2,3}")]
ENVMAP = [Field("image", None, _image, "lat-long EXR/HDR environment map to importance-sample",
                "FILE"),
          Field("image_sha256", None, lambda v: v, "the image's content hash (filled in; "
                "give it to insist on that content)", "HEX")]


def _filter(field, parse):
    def check(value):
        try:
            return str(parse(value))
        except filters.FilterError as e:
            raise SpecError(field, str(e)) from None
    return check


def _combine(value):
    try:
        return filters.combine_text(filters.parse_combine(value))
    except filters.FilterError as e:
        raise SpecError("combine", str(e)) from None


# The renderer's filters (stbn.filters): with both none, the kind's own energy (STBN);
# otherwise the mask is optimised for what survives these filters.
FILTER = [
    Field("filter_xy", "none", _filter("filter_xy", filters.parse_xy),
          "spatial filter to adapt to: gauss:SIGMA, box:N, binomial:N or none", "F"),
    Field("filter_z", "none", _filter("filter_z", filters.parse_z),
          "temporal filter to adapt to: ema:ALPHA, box:N, gauss:SIGMA or none", "F"),
    Field("combine", "product", _combine,
          "how spatial and temporal losses combine: product or separate:W", "{product,separate:W}"),
]


def _check_filters(spec):
    if spec["filter_xy"] == spec["filter_z"] == "none" and spec["combine"] != "product":
        raise SpecError("combine", "applies only with filter_xy or filter_z, "
                                   f"got {spec['combine']!r} with both none")


def _loss_taps(spec):
    """Taps of the spec's filter loss (kernels/filter_loss.py), or 0 where its filters
    weigh no pair (then the kind's own engine runs)."""
    if spec["filter_xy"] == spec["filter_z"] == "none":
        return 0
    from stbn.kernels.filter_loss import loss_taps   # NumPy only
    return len(loss_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"])[3])


def estimated_seconds(spec):
    """Run time of a spec on the 2-core CI machine (bench/limits.py checks the rates).
    Vector kinds: the curve start's scalar masks, then the swap steps (with a time
    budget, at most the budget plus one window of steps before the host checks it).
    With filters, void and cluster and the swaps use the filter loss's taps."""
    if spec["kind"] in BASELINES:
        return baselines.estimated_seconds(spec)
    from stbn.kernels.swap_optimizer_reference import CHECK_EVERY, position_taps, step_visits
    loss = _loss_taps(spec)

    def swap_seconds(taps):
        step = step_visits(spec["size"], taps) / SWAP_RATE
        swaps = step * spec["iterations"]
        return min(swaps, spec["time_budget"] + step * CHECK_EVERY) if spec["time_budget"] else swaps

    if spec["kind"] == "scalar":
        if not loss:
            return _scalar_seconds(spec["size"], (spec["sigma_xy"], spec["sigma_z"]), "sigma_xy",
                                   spec.get("sigma_w"), spec.get("axes"))
        w, h, d = spec["size"]
        return w * h * d * (loss + 1 + SCALAR_OVERHEAD) / SCALAR_RATE + swap_seconds(loss)
    from stbn.curves import parameters
    try:
        taps = loss or len(position_taps(spec["size"], spec["sigma_i"])[3])
    except ValueError as e:
        raise SpecError("sigma_i", f"too large for this size: {e}") from None
    seconds = 0.0
    if spec["start"] == "curve":
        sigma = spec["sigma_i"] / 2 ** 0.5
        seconds = parameters(spec) * _scalar_seconds(spec["size"], (sigma, sigma), "sigma_i")
    return seconds + swap_seconds(taps)


def _swap_check(spec):
    seconds = estimated_seconds(spec)
    if seconds > MAX_SECONDS:
        raise SpecError("iterations", f"this spec would take about {seconds / 60:.0f} min on a "
                        f"2-core CPU (at most {MAX_SECONDS // 60} min): lower iterations, "
                        "sigma_i or the size, or set time_budget")


def _envmap_check(spec):
    """The key must change when the image does: the canonical spec holds its sha256."""
    from stbn.distributions import image_digest
    _swap_check(spec)
    digest = image_digest(spec["image"])
    if spec["image_sha256"] not in (None, digest):
        raise SpecError("image_sha256", f"does not match {spec['image']} (its sha256 is {digest})")
    spec["image_sha256"] = digest


# The talk's baselines (stbn.baselines): white has no fields of its own; the 2-D blue
# noises take the scalar engine's sigma_xy and density.
BN2D = [f for f in SCALAR if f.name in ("sigma_xy", "density")]
BASELINES = {"white": FILTER, "bn2d": BN2D + FILTER, "bn2d-golden": BN2D + FILTER}

# kind -> its fields beyond COMMON; other engines add theirs here.
KINDS = {"scalar": SCALAR + FILTER + schedule(0), "vector": VECTOR + SWAP + FILTER,
         "unitvec": UNITVEC + SWAP + FILTER, "hemisphere": SWAP + FILTER,
         "cosine": SWAP + FILTER, "envmap": ENVMAP + SWAP + FILTER, **BASELINES}
VECTOR_KINDS = ("vector", "unitvec", "hemisphere", "cosine", "envmap")
# kind -> a check of the whole spec, for limits that depend on several fields.
CHECKS = {"scalar": _scalar_check, **{k: _swap_check for k in VECTOR_KINDS},
          "envmap": _envmap_check, **{k: baselines.baseline_check for k in BASELINES}}
# Shorthands accepted on input and expanded before anything else: name -> fields.
ALIASES = {"sigma": ("sigma_xy", "sigma_z")}


def fields_of(kind):
    return COMMON + KINDS[kind]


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
    spec = {"kind": kind}
    try:
        for f in fields:
            spec[f.name] = f.check(raw[f.name] if f.name in raw and raw[f.name] is not None else f.default)
        if len(spec["size"]) == 4 and kind != "scalar":
            raise SpecError("size", f"4-D sizes (WxHxDxT) are for scalar masks, got kind {kind}")
        if spec["layout"] == "stack" and spec["format"] not in STACK_FORMATS:
            raise SpecError("layout", f"stack needs format {', '.join(STACK_FORMATS)}, got {spec['format']}")
        _check_filters(spec)
        if kind in CHECKS:
            CHECKS[kind](spec)
    except SpecError as e:   # report it under the name the user wrote
        if e.field in typed:
            raise SpecError(typed[e.field], e.message) from None
        raise
    optional = {f.name for f in fields if f.optional}
    return dict(sorted((k, v) for k, v in spec.items() if not (k in optional and v is None)))


def canonical_json(spec):
    return json.dumps(spec, sort_keys=True, separators=(",", ":"))


def spec_key(spec):
    """Cache key: sha256 of the canonical spec and the engine version."""
    body = canonical_json({"engine": ENGINE_VERSION, "spec": normalize(spec)})
    return hashlib.sha256(body.encode()).hexdigest()
