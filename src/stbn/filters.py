"""The filter vocabulary: what a renderer does to the noise after sampling with it.

One parser serves the spec (generation), `stbn analyze` and the service, so a filter
means the same thing everywhere:

    filter_xy  gauss:SIGMA | box:N | binomial:N | none     (spatial, the same along X and Y)
    filter_z   ema:ALPHA | box:N | gauss:SIGMA | none      (temporal, causal over frames)
    combine    product | separate:W                        (how the two losses combine)

- gauss:SIGMA: taps exp(-d^2 / 2 SIGMA^2) for |d| <= round(4 SIGMA) (at least 1),
  normalised; SIGMA in (0, 64].
- box:N: N equal taps, N in [1, 255], odd for the spatial filter.
- binomial:N: N taps C(N-1, k) / 2^(N-1) (binomial:3 = [1, 2, 1] / 4; FAST's
  "binomial 2" is our binomial:3), N odd in [1, 255].
- ema:ALPHA: y_t = ALPHA x_t + (1 - ALPHA) y_(t-1), y_0 = x_0 (TAA), ALPHA in (0, 1].
- Temporal box:N and gauss:SIGMA are the same windows applied causally: frame t sees
  frames t-N+1 .. t (box:8: the last 8 frames).
- none: the identity (a still image, or no denoiser).

Wrap rule: masks tile the screen and repeat in time, so every filter wraps around the
mask's torus: where a footprint is wider than an axis, the taps that land on the same
pixel (or frame) are summed. Any width is therefore valid on any size.

Weights are Decimals correct to PRECISION digits, so that the integer loss weights
derived from them cannot depend on the platform's exp().
"""
import re
from dataclasses import dataclass
from decimal import Decimal, localcontext

PRECISION = 40
MAX_SIGMA = 64
MAX_TAPS = 255

SPATIAL = ("gauss", "box", "binomial", "none")
TEMPORAL = ("ema", "box", "gauss", "none")
FORMS = {"gauss": "gauss:SIGMA", "box": "box:N", "binomial": "binomial:N", "ema": "ema:ALPHA",
         "none": "none"}
_TEXT = re.compile(r"([a-z]+)(?::([0-9eE+.\-]+))?")


class FilterError(ValueError):
    """A bad filter text; str() is the message without the field name."""


@dataclass(frozen=True)
class Filter:
    name: str                   # gauss, box, binomial, ema or none
    param: float | int | None   # SIGMA, N or ALPHA

    def __str__(self):
        return self.name if self.param is None else f"{self.name}:{self.param!r}"

    @property
    def is_none(self):
        return self.name == "none"

    def taps(self):
        """Normalised Decimal taps of the window, [w_-r .. w_r] (symmetric filters).
        EMA has no finite window: use ema_weight(k)."""
        with localcontext() as ctx:
            ctx.prec = PRECISION
            if self.name == "none":
                return [Decimal(1)]
            if self.name == "gauss":
                s = Decimal(repr(self.param))
                r = max(1, int(4 * self.param + 0.5))
                raw = [(-Decimal(d * d) / (2 * s * s)).exp() for d in range(-r, r + 1)]
            elif self.name == "box":
                raw = [Decimal(1)] * self.param
            elif self.name == "binomial":
                raw = [Decimal(_binomial(self.param - 1, k)) for k in range(self.param)]
            else:
                raise ValueError(f"{self} has no finite window")
            total = sum(raw)
            return [v / total for v in raw]

    def causal_weights(self, count=None):
        """Temporal filters as weights h_k of frame t-k, k = 0, 1, ... (EMA excluded:
        its weights never end; see ema_weight). count: only the first `count`, and
        renormalised to sum to 1 (the frames that exist at the start of a sequence).
        A gauss's weights are then taken relative to the largest kept one, so that a
        SIGMA so small that the others fall below Decimal's range (exp(-1 / 2 SIGMA^2),
        SIGMA < ~5e-4) still leaves weights that sum to 1, not 0 / 0."""
        taps = self.taps()
        h = list(reversed(taps))
        if count is None:
            return h
        h = h[:count]
        with localcontext() as ctx:
            ctx.prec = PRECISION
            if self.name == "gauss":
                r, s = len(taps) // 2, Decimal(repr(self.param))
                near = min(abs(k - r) for k in range(len(h)))
                h = [(-Decimal((k - r) ** 2 - near * near) / (2 * s * s)).exp() for k in range(len(h))]
            total = sum(h)
            return [v / total for v in h]

    def ema_weight(self, k):
        """alpha (1 - alpha)^k: the EMA's weight of frame t-k in its steady state."""
        with localcontext() as ctx:
            ctx.prec = PRECISION
            a = Decimal(repr(self.param))
            return a * (1 - a) ** k

    def autocorrelation(self, n):
        """R[d], d = 0..n-1: the filter convolved with its mirror image, wrapped onto a
        ring of n samples. sum_pq R(p - q) x_p x_q is the energy of the filtered signal
        x, which is what a loss over pairs weighs (FAST: "the filter convolved with
        itself"). Symmetric: R[d] = R[n - d]."""
        with localcontext() as ctx:
            ctx.prec = PRECISION
            if self.name == "ema":
                # Steady state, closed form: sum_k h_k h_(k+d) = a^2 b^d / (1 - b^2), b = 1 - a,
                # then summed over the images d + m n of the ring.
                a = Decimal(repr(self.param))
                # 1 - a must not round to 1: an ALPHA below 10^-PRECISION (down to
                # 5e-324) needs as many more digits.
                ctx.prec = PRECISION + max(0, -a.adjusted() - PRECISION // 2)
                b = 1 - a
                if b == 0:
                    return [Decimal(1)] + [Decimal(0)] * (n - 1)
                c = a * a / (1 - b * b) / (1 - b ** n)
                return [c * (b ** d + b ** (n - d)) if d else c * (1 + b ** n) for d in range(n)]
            folded = [Decimal(0)] * n
            taps = self.taps()
            r = len(taps) // 2
            for i, v in enumerate(taps):
                folded[(i - r) % n] += v
            nz = [(i, v) for i, v in enumerate(folded) if v]
            out = [Decimal(0)] * n
            for i, u in nz:
                for j, v in nz:
                    out[(j - i) % n] += u * v
            return out


def _binomial(n, k):
    from math import comb
    return comb(n, k)


def _parse(text, allowed):
    if not isinstance(text, str):
        raise FilterError(f"must be one of {', '.join(FORMS[a] for a in allowed)}, got {text!r}")
    m = _TEXT.fullmatch(text.strip().lower())
    name, arg = (m.group(1), m.group(2)) if m else (None, None)
    if name not in allowed or (name == "none") != (arg is None):
        raise FilterError(f"must be one of {', '.join(FORMS[a] for a in allowed)}, got {text!r}")
    if name == "none":
        return Filter("none", None)
    if name in ("box", "binomial"):
        # A temporal box is causal (the last N frames): any N. Spatial windows are centred.
        odd = name == "binomial" or allowed != TEMPORAL
        if not arg.isdigit() or (odd and int(arg) % 2 == 0) or not 1 <= int(arg) <= MAX_TAPS:
            raise FilterError(f"{name}:N needs N {'odd ' if odd else ''}in [1, {MAX_TAPS}], got {arg!r}")
        return Filter(name, int(arg))
    try:
        value = float(arg)
    except ValueError:
        value = float("nan")
    if name == "gauss" and not 0 < value <= MAX_SIGMA:
        raise FilterError(f"gauss:SIGMA needs SIGMA in (0, {MAX_SIGMA}], got {arg!r}")
    if name == "ema" and not 0 < value <= 1:
        raise FilterError(f"ema:ALPHA needs ALPHA in (0, 1], got {arg!r}")
    return Filter(name, value)


def parse_xy(text):
    """The spatial filter of a text such as 'gauss:1.3435'; FilterError if bad."""
    return _parse(text, SPATIAL)


def parse_z(text):
    """The temporal filter of a text such as 'ema:0.1'; FilterError if bad."""
    return _parse(text, TEMPORAL)


def parse_combine(text):
    """('product', None) or ('separate', W) with W in [0, 1]; FilterError if bad."""
    if isinstance(text, str):
        t = text.strip().lower()
        if t == "product":
            return "product", None
        if t.startswith("separate:"):
            try:
                w = float(t[9:])
            except ValueError:
                w = float("nan")
            if 0 <= w <= 1:
                return "separate", w + 0.0          # -0.0 is 0.0: one canonical text
    raise FilterError(f"must be product or separate:W with W in [0, 1], got {text!r}")


def combine_text(combine):
    name, w = combine
    return name if w is None else f"{name}:{w!r}"
