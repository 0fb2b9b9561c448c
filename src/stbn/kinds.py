"""The registry of mask kinds: for each kind its fields, its whole-spec check and work
estimate, its engine, its components, signedness and curve parameters, and how its
values are encoded in files and decoded from them (stbn.encoding). Flags, the API
schema, spec.normalize, generate() and the readers all look a kind up in KINDS."""
import importlib
import math
from dataclasses import dataclass
from typing import Callable

from stbn import encoding
from stbn.fields import (SIGMA_I_RANGE, SIGMA_RANGE, MAX_FLOAT_LEVELS, Field, SpecError,
                         choice, integer, number, schedule, FILTER)
from stbn.kernels.taps import AXES

# Work bound: the estimated run time on the 2-core CI machine, from rates measured there
# (bench/limits.py). Void and cluster costs about (taps + SCALAR_OVERHEAD) / SCALAR_RATE
# seconds per voxel (the searches and cache misses of large volumes are the overhead:
# 128x128x64 2.6 s, 512x512x128 173 s, 128x128x16 at sigma 6 2.1 s), so no scalar spec
# within MAX_VOXELS and SIGMA_RANGE reaches the bound; vector specs can by far.
MAX_SECONDS = 1200
SCALAR_RATE = 2.5e8
SCALAR_OVERHEAD = 1200
SWAP_RATE = 2.8e8     # tap visits per second of the swap steps
SCALAR = [
    Field("sigma_xy", 1.9, lambda v: number("sigma_xy", v, *SIGMA_RANGE, lo_open=False),
          "spatial energy sigma (px)", "S"),
    Field("sigma_z", 1.9, lambda v: number("sigma_z", v, *SIGMA_RANGE, lo_open=False),
          "temporal energy sigma (frames)", "S"),
    Field("density", 0.1, lambda v: number("density", v, 0, 0.5), "initial pattern density", "D"),
    Field("ranks", "slice", lambda v: choice("ranks", v, ("slice", "volume")),
          "slice: every frame an exact permutation; volume: global ranks", "{slice,volume}"),
    # 4-D masks (size WxHxDxT) and stratified time: stbn.kernels.taps, stbn.stratified.
    Field("axes", None, lambda v: v if v is None else choice("axes", v, AXES),
          "energy grouping of a 4-D size: 2x1x1 (XY, Z, W each their own Gaussian) or "
          "2x2 (XY and ZW planes); default 2x1x1", "{2x1x1,2x2}", optional=True),
    Field("sigma_w", None, lambda v: v if v is None else number("sigma_w", v, *SIGMA_RANGE, lo_open=False),
          "energy sigma along the 4th axis W of a 4-D size (default sigma_z)", "S",
          optional=True, json_type="number"),
    Field("time", None, lambda v: None if v in (None, "blue") else choice("time", v, TIMES),
          "blue: void and cluster over space and time; stratified: every pixel's D values "
          "fall one in each of D strata of [0, 1), every frame blue (default blue)", "{blue,stratified}",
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
        for name in ("filter_xy", "filter_z"):          # the one given
            if spec[name] != "none":
                raise SpecError(name, f"filter-adapted masks need a 3-D size WxHxD, got {shown}")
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
        if spec["density"] != 0.1:                 # void filling from an empty start
            raise SpecError("density", f"stratified masks have no initial pattern: must be 0.1 "
                                       f"(the default), got {spec['density']}")
        seconds = _optimised_seconds(spec)         # a serial engine: slower per voxel
        if seconds > MAX_SECONDS:
            raise SpecError("size", f"stratified at {shown} would take about {seconds / 60:.0f} min "
                                    f"on a 2-core CPU (at most {MAX_SECONDS // 60} min): lower the size")
    if spec["filter_xy"] == spec["filter_z"] == "none":
        for name in ("iterations", "time_budget"):     # void and cluster has no schedule
            if spec[name]:
                raise SpecError(name, "applies to scalar masks only with filter_xy or filter_z, "
                                      f"got {spec[name]!r} with both none")
        spec["iterations"] = 0
    else:
        if spec["iterations"] is None:
            spec["iterations"] = filter_steps(spec)
        if spec["iterations"]:
            _swap_check(spec)                          # the filter loss's swaps
    w, h = size[:2]
    levels = w * h * (math.prod(size[2:]) if spec["ranks"] == "volume" else 1)
    if spec["format"] in ("npy", "exr-float") and levels > MAX_FLOAT_LEVELS:
        raise SpecError("size", f"{levels} ranks do not fit float32 exactly in {spec['format']} "
                                f"(at most {MAX_FLOAT_LEVELS}); use png16 or tiff16, or fewer pixels")


# Default swap steps of a filter-adapted scalar mask: as many as FILTER_SECONDS of the
# 2-core CI machine allow (SWAP_RATE), at most FILTER_STEPS; the count depends only on
# the spec. Swaps gain most where the start cannot see the loss (a temporal filter
# alone starts from plain STBN: 64x64x16 ema:0.1 0.95x plain in 2048 steps, 6 s).
FILTER_SECONDS = 10
FILTER_STEPS = 1024


def filter_steps(spec):
    from stbn.kernels.swap_optimizer_reference import step_visits
    taps = _loss_taps(spec)
    if not taps:
        return 0
    return max(1, min(FILTER_STEPS, int(FILTER_SECONDS * SWAP_RATE / step_visits(spec["size"], taps))))


def _exponent(value):
    return "auto" if value == "auto" else number("exponent", value, 0, 8)


def _image(value):
    from stbn.distributions import check_image   # reads and checks the file
    return check_image(value)


def swap_fields(sigma_i=1.9, sigma_s=1.0, exponent="auto", tap_cut=None):
    """Fields of the vector kinds (swap optimiser): the energy and the schedule; a kind may
    have its own energy defaults (UNITVEC_ENERGY, COSINE_ENERGY)."""
    return [
        Field("sigma_i", sigma_i, lambda v: number("sigma_i", v, *SIGMA_I_RANGE, lo_open=False),
              "position sigma of the energy (px)", "S"),
        Field("tap_cut", tap_cut, lambda v: v if v is None else number("tap_cut", v, 0, 0.5),
              "position taps below this share of the largest are left out"
              + ("" if tap_cut else " (default 0.02)"), "C", optional=True, json_type="number"),
        Field("sigma_s", sigma_s, lambda v: number("sigma_s", v, 0, 64),
              "value sigma of the energy", "S"),
        Field("exponent", exponent, _exponent, "value distance exponent, auto = components / 3",
              "{auto,E}"),
        Field("distance", "l2", lambda v: choice("distance", v, ("l2", "l1")), "value distance",
              "{l2,l1}"),
        Field("temporal_weight", 3.0, lambda v: number("temporal_weight", v, 0, 16, lo_open=False),
              "weight of the same-column (temporal) pairs; 1 is the talk's energy", "W"),
        Field("start", "curve", lambda v: choice("start", v, ("curve", "random")),
              "curve: a scalar STBN mask's ranks mapped along a curve through value space; "
              "random: a random arrangement", "{curve,random}"),
    ] + schedule(4000)


# Cosine-weighted directions crowd towards the pole, where the default value term
# exp(-|dv| / 1) hardly tells them apart: their z column stayed low-frequency (128x128x64
# after 2048 steps: lf_z 0.030, FAST error 9.5e-3). A wider, steeper value term,
# exp(-|dv|^1.5 / 3^2), weighs the pairs nearly as |dv|^1.5, whose sum over the taps
# is small where the spectrum's low frequencies are: lf_z 0.014 with FAST error 1.01e-2
# (bench/vector.py). Unit vectors and the uniform hemisphere keep the defaults: there
# it costs more FAST error than it saves lf_z (64x64x32 unitvec3: 1.24e-2 against 1.14e-2).
COSINE_ENERGY = {"sigma_s": 3.0, "exponent": 1.5}
# Unit vectors: a wider position Gaussian over the same footprint. At sigma_i 1.9 the taps
# kept (2% of the largest and up) reach 3.76 px, at 2.1 with a 4% cut just as far (50
# taps either way), so a step costs the same; the flatter weights match FAST's filter
# better (its autocorrelation is wider than the energy's Gaussian). 128x128x64 unitvec3
# after 4000 steps: FAST error 1.097e-2 against 1.106e-2, lf_z 0.0123 against 0.0118;
# 64x64x32 after 2000 steps: dim 2 7.20e-3 against 7.45e-3, dim 1 4.03e-3 against 4.22e-3.
UNITVEC_ENERGY = {"sigma_i": 2.1, "tap_cut": 0.04}
VECTOR = [
    Field("dim", 2, lambda v: integer("dim", v, 1, 4), "components", "{1,2,3,4}"),
    Field("range", "unit", lambda v: choice("range", v, ("unit", "signed")),
          "unit: [0,1)^dim, signed: [-1,1]^dim", "{unit,signed}"),
]
UNITVEC = [Field("dim", 3, lambda v: integer("dim", v, 1, 3), "1: +-1, 2: circle, 3: sphere",
                 "{1,2,3}")]
ENVMAP = [Field("image", None, _image, "lat-long EXR/HDR environment map to importance-sample",
                "FILE"),
          Field("image_sha256", None, lambda v: v, "the image's content hash (filled in; "
                "give it to insist on that content)", "HEX")]


def _loss_taps(spec):
    """Taps of the spec's filter loss (kernels/filter_loss.py), or 0 where its filters
    weigh no pair (then the kind's own engine runs)."""
    if spec["filter_xy"] == spec["filter_z"] == "none":
        return 0
    from stbn.kernels.filter_loss import loss_taps   # NumPy only
    return len(loss_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"],
                         cut=spec["kind"] == "scalar")[3])


def _optimised_seconds(spec):
    """Run time of a spec on the 2-core CI machine (bench/limits.py checks the rates).
    Vector kinds: the curve start's scalar masks, then the swap steps (with a time
    budget, at most the budget plus one window of steps before the host checks it).
    With filters, void and cluster and the swaps use the filter loss's taps."""
    from stbn.kernels.swap_optimizer_reference import CHECK_EVERY, position_taps, step_visits
    loss = _loss_taps(spec)

    def swap_seconds(taps):
        step = step_visits(spec["size"], taps) / SWAP_RATE
        swaps = step * spec["iterations"]
        return min(swaps, spec["time_budget"] + step * CHECK_EVERY) if spec["time_budget"] else swaps

    if spec["kind"] == "scalar":
        if spec.get("time") == "stratified":
            from stbn.stratified import estimated_seconds as stratified_seconds
            return stratified_seconds(spec)
        if not loss:
            return _scalar_seconds(spec["size"], (spec["sigma_xy"], spec["sigma_z"]), "sigma_xy",
                                   spec.get("sigma_w"), spec.get("axes"))
        w, h, d = spec["size"]
        return w * h * d * (loss + 1 + SCALAR_OVERHEAD) / SCALAR_RATE + swap_seconds(loss)
    try:
        taps = loss or len(position_taps(spec["size"], spec["sigma_i"], tail=spec.get("tap_cut"))[3])
    except ValueError as e:
        raise SpecError("sigma_i", f"too large for this size: {e}") from None
    seconds = 0.0
    if spec["start"] == "curve":
        sigma = spec["sigma_i"] / 2 ** 0.5
        seconds = KINDS[spec["kind"]].parameters(spec) * _scalar_seconds(spec["size"], (sigma, sigma), "sigma_i")
    return seconds + swap_seconds(taps)


def _swap_check(spec):
    seconds = _optimised_seconds(spec)
    if seconds > MAX_SECONDS:
        e = SpecError("iterations", f"this spec would take about {seconds / 60:.0f} min on a "
                      f"2-core CPU (at most {MAX_SECONDS // 60} min): lower iterations, "
                      "sigma_i or the size, or set time_budget")
        e.minutes = round(seconds / 60)     # for callers with other fields (scene manifests)
        raise e


def _envmap_check(spec):
    """The key must change when the image does: the canonical spec holds its sha256."""
    from stbn.distributions import image_digest
    _swap_check(spec)
    digest = image_digest(spec["image"])
    if spec["image_sha256"] not in (None, digest):
        raise SpecError("image_sha256", f"does not match {spec['image']} (its sha256 is {digest})")
    spec["image_sha256"] = digest


def _baseline_seconds(spec):
    """Run time on the 2-core CI machine: bn2d runs the 2-D engine once per frame,
    bn2d-golden once, white is a sort per frame."""
    w, h, d = spec["size"]
    if spec["kind"] == "white":
        return w * h * d / 1e7
    one = _scalar_seconds((w, h, 1), (spec["sigma_xy"], spec["sigma_xy"]), "sigma_xy")
    return one * (d if spec["kind"] == "bn2d" else 1)


def _baseline_check(spec):
    """Baselines are not optimised, so there is no filter to adapt them to; and the
    work bound of every kind (MAX_SECONDS)."""
    for name in ("filter_xy", "filter_z"):
        if spec[name] != "none":
            raise SpecError(name, f"must be none for kind {spec['kind']} (a baseline is "
                                  f"not optimised), got {spec[name]!r}")
    seconds = _baseline_seconds(spec)
    if seconds > MAX_SECONDS:
        raise SpecError("size", f"this spec would take about {seconds / 60:.0f} min on a 2-core "
                                f"CPU (at most {MAX_SECONDS // 60} min): lower the size or sigma_xy")


BN2D = [f for f in SCALAR if f.name in ("sigma_xy", "density")]


def _components(spec):
    return spec["dim"] if spec["kind"] in ("vector", "unitvec") else 3


def _curve_parameters(spec):
    """k, the number of scalar masks the curve start needs (stbn.curves)."""
    if spec["kind"] == "vector":
        return spec["dim"]
    return 1 if spec["kind"] == "unitvec" and spec["dim"] < 3 else 2


@dataclass(frozen=True)
class Kind:
    name: str
    fields: list                 # beyond fields.COMMON
    check: Callable              # (spec) on the checked fields: combinations, derived fields
    estimate: Callable           # (spec) -> seconds on the 2-core CI machine
    engine: str                  # "module:function" (spec, device, progress, report) -> result
    vector: bool = False         # values (D, H, W, C) with a pdf, else scalars (D, H, W)
    components: Callable = lambda spec: 1
    signed: Callable = lambda spec: False     # values in [-1, 1] (else [0, 1))
    parameters: Callable = lambda spec: 0     # scalar masks of the curve start

    def run(self, spec, **options):
        """The engine's result for a normalised spec (imported on first use: the
        engines pull in OpenCL, which spec checks never need)."""
        module, name = self.engine.split(":")
        return getattr(importlib.import_module(module), name)(spec, **options)

    def encode(self, spec, result):
        """File channels and the record's encoding text(s) of an engine's result."""
        if not self.vector:
            return encoding.encode_scalar(result["values"])
        return encoding.encode_vector(result["values"], result["pdf"], result["pdf_max"],
                                      self.signed(spec), spec["format"], spec.get("names") == "nvidia")

    def decode(self, spec, mask):
        """Values of a mask read back from its files (stbn.masks.load_mask)."""
        if not self.vector:
            return mask
        return encoding.decode_vector(mask, spec["format"], self.components(spec), self.signed(spec))

    def decode_pdf(self, spec, mask):
        return encoding.decode_pdf(mask, spec["format"], self.components(spec))


def _vector(name, fields, check=_swap_check, energy=None):
    return Kind(name, fields + swap_fields(**(energy or {})) + FILTER, check, _optimised_seconds, "stbn.engines:vector_engine",
                True, _components, lambda spec: not (spec["kind"] == "vector" and spec["range"] == "unit"),
                _curve_parameters)


def _baseline(name, fields):
    return Kind(name, fields + FILTER, _baseline_check, _baseline_seconds,
                "stbn.baselines:baseline_engine")


KINDS = {k.name: k for k in [
    Kind("scalar", SCALAR + FILTER + schedule(None), _scalar_check, _optimised_seconds,
         "stbn.engines:scalar_engine"),
    _vector("vector", VECTOR), _vector("unitvec", UNITVEC, energy=UNITVEC_ENERGY), _vector("hemisphere", []),
    _vector("cosine", [], energy=COSINE_ENERGY), _vector("envmap", ENVMAP, _envmap_check),
    # The talk's baselines (stbn.baselines): white has no fields of its own; the 2-D
    # blue noises take the scalar engine's sigma_xy and density.
    _baseline("white", []), _baseline("bn2d", BN2D), _baseline("bn2d-golden", BN2D)]}
VECTOR_KINDS = tuple(k for k in KINDS if KINDS[k].vector)
BASELINES = ("white", "bn2d", "bn2d-golden")     # not optimised: no filter to adapt to
# What each kind is for (the CLI's help of generate / request KIND).
PURPOSES = {
    "scalar": "one value in [0, 1) per pixel and frame: thresholds, dithering, stochastic "
              "transparency, 1-D sampling (a 4-D size WxHxDxT: two sample indices)",
    "vector": "dim values per texel in [0, 1)^dim or [-1, 1]^dim: 2-D to 4-D sample points "
              "(subpixel jitter, lens / area-light samples)",
    "unitvec": "unit vectors (dim 1: +-1, 2: circle, 3: sphere): random rotations and "
               "directions over the whole sphere",
    "hemisphere": "uniform directions over the +z hemisphere, pdf in alpha",
    "cosine": "cosine-weighted directions over the +z hemisphere (diffuse, ambient "
              "occlusion rays), pdf in alpha",
    "envmap": "directions importance-sampled from a lat-long environment map (--image), "
              "pdf in alpha: environment lighting",
    "white": "baseline: white noise, each frame a random permutation (for comparisons)",
    "bn2d": "baseline: an independent 2-D blue-noise mask per frame (blue in space, white "
            "in time)",
    "bn2d-golden": "baseline: one 2-D blue-noise mask, offset by the golden ratio each frame",
}


def estimated_seconds(spec):
    """Run time of a normalised spec on the 2-core CI machine (bench/limits.py)."""
    return KINDS[spec["kind"]].estimate(spec)
