"""The vocabulary of spec fields: the error type, value checks, sizes, formats, and the
fields every kind shares (COMMON), the optimiser's schedule and the renderer's filters.
Kinds combine them in stbn.kinds; stbn.spec normalises a request with them."""
import math
import re
from dataclasses import dataclass
from typing import Any, Callable

from stbn import filters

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
FORMATS = ("png8", "png16", "exr-half", "exr-float", "tiff16", "npy")
STACK_FORMATS = ("exr-half", "exr-float", "tiff16")
LAYOUTS = ("slices", "stack")
NAMES = ("stbn", "nvidia")


class SpecError(ValueError):
    """A bad request field; str() is the one line shown to the user."""

    def __init__(self, field, message):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def number(field, value, lo, hi, lo_open=True):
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


def integer(field, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise SpecError(field, f"must be an integer in [{lo}, {hi}], got {value!r}")
    if not lo <= value <= hi:
        raise SpecError(field, f"must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def choice(field, value, allowed):
    if value not in allowed:
        raise SpecError(field, f"must be one of {', '.join(allowed)}, got {value!r}")
    return value


SIZE_TEXT = r"^[0-9]+([xX][0-9]+){1,3}$"    # the CLI's form, also accepted by the API


def parse_size(text):
    """'WxHxD' (or 'WxH', D = 1; or 'WxHxDxT', a 4-D mask) as a list of ints."""
    if not re.fullmatch(SIZE_TEXT, str(text)):
        raise SpecError("size", f"must be WxHxD or WxHxDxT with integers, got {text!r}")
    return [int(p) for p in str(text).lower().split("x")]


def check_size(value):
    """[W, H], [W, H, D] or [W, H, D, T], or that as text (parse_size), for the CLI and
    the API alike: D = 1 and T = 1 are the 2-D and 3-D masks (the same spec, key and
    bytes)."""
    if isinstance(value, str):
        value = parse_size(value)
    if not isinstance(value, (list, tuple)) or len(value) not in (2, 3, 4):
        raise SpecError("size", f"must be [W, H], [W, H, D] or [W, H, D, T], got {value!r}")
    value = list(value) + [1] * (3 - len(value))
    size = [integer("size", v, 1, MAX_AXIS) for v in value]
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
    Field("size", [64, 64, 16], check_size, "mask size, D frames (WxH: D = 1; WxHxDxT: a 4-D "
          "scalar mask: T samples of each frame)", "WxHxD[xT]"),
    Field("seed", 0, lambda v: integer("seed", v, 0, 2**63 - 1), "random seed", "N"),
    Field("format", "png16", lambda v: choice("format", v, FORMATS), "output file format",
          "{" + ",".join(FORMATS) + "}"),
    Field("layout", "slices", lambda v: choice("layout", v, LAYOUTS),
          "one file per frame, or one multi-image file (EXR/TIFF)", "{slices,stack}"),
    # stbn (None in the canonical spec: older keys stay) or the file names and 8-bit
    # PNGs of NVIDIA's STBN pack, which engine code loads by name (masks.nvidia_stem).
    Field("names", None, lambda v: None if v in (None, "stbn") else choice("names", v, NAMES),
          "file names: stbn (mask_0000.png ...) or nvidia (NVIDIA's STBN pack: "
          "stbn_scalar_2Dx1Dx1D_WxHxDx1_0.png ..., png8)", "{stbn,nvidia}", optional=True),
]


def schedule(iterations):
    """The swap optimiser's schedule fields, with the kind's default step count (vector
    kinds), or None: the kind's check sets it (scalar masks: 0 without filters, else
    a count from the loss's size, kinds.filter_steps)."""
    steps = lambda v: integer("iterations", v, 0, 10**7)  # noqa: E731
    return [
        Field("iterations", iterations, steps if iterations is not None else
              (lambda v: v if v is None else steps(v)),
              "optimisation steps (part of the mask's identity)"
              + ("" if iterations is not None else "; default: 0 without filters, else "
                 "as many as about 10 s of a 2-core CPU allow (at most 1024)"), "N",
              optional=iterations is None, json_type="integer"),
        Field("time_budget", 0.0, lambda v: number("time_budget", v, 0, 86400, lo_open=False),
              "stop after this many seconds (0: no limit); the result then depends on speed",
              "SECONDS"),
    ]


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
