"""Fixed-point kernel taps of the STBN energy, derived on the host.

The energy a point p gives to q is a 2-D Gaussian (sigma_xy) when q is in p's XY slice
and a 1-D Gaussian (sigma_z) when q is in p's Z column. Offsets wrap (torus); where an
axis is shorter than the kernel, the images that land on the same voxel are summed.

4-D masks (W x H x D x T) add a 4th axis W in one of two groupings:
  2x1x1  the XY slice, the Z column and the W column each carry their own Gaussian
         (sigma_xy, sigma_z, sigma_w);
  2x2    the XY slice and the ZW plane each carry a 2-D Gaussian (the ZW one has
         sigma_z along Z and sigma_w along W).
With T = 1 (3-D masks) there is no W term and the taps are those of the 3-D energy.
Taps are integers so that energies can be added and removed exactly, in any order, on
any device: the bytes of a mask cannot depend on floating-point rounding.
"""
import functools
import inspect
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, localcontext

import numpy as np

# Gaussian tails below this fraction of the centre value are dropped: at sigma 1.9 the
# footprint is a disc of radius 7 (the public generator stops at 6).
TAIL = Decimal("0.001")
PRECISION = 40        # digits of the Decimal arithmetic that builds the taps
# Largest total energy a voxel can hold; keeps (energy, index) packable in 64 bits.
ENERGY_BUDGET = 1 << 30
MAX_TAPS = 1 << 16


@dataclass(frozen=True)
class Taps:
    """Integer taps: voxel offsets (dx, dy, dz, dt), each in [0, size), and weights.

    Slice taps (dz = dt = 0) come first in row-major order, then Z column taps, then the
    W column taps (2x1x1) or the ZW plane taps in row-major (dt, dz) order (2x2).
    Offsets are distinct modulo the size, so one point's taps hit distinct voxels.
    """
    dx: np.ndarray  # int32
    dy: np.ndarray
    dz: np.ndarray
    weight: np.ndarray
    dt: np.ndarray = None   # None: all 0 (3-D energies)

    def __post_init__(self):
        if self.dt is None:
            object.__setattr__(self, "dt", np.zeros_like(self.dx))

    @property
    def count(self):
        return len(self.weight)


def cached(build):
    """Taps are pure functions of a spec's numbers, asked for by the work estimate, the
    engine and the figures of one request: build each set once. The arrays come back
    read-only, since every caller shares them."""
    @functools.lru_cache(maxsize=64)
    def once(*args, **kwargs):
        made = build(*args, **kwargs)
        arrays = [v for v in (vars(made).values() if hasattr(made, "__dict__") else made)
                  if isinstance(v, np.ndarray)]
        for a in arrays:
            a.flags.writeable = False
        return made

    signature = inspect.signature(build)

    @functools.wraps(build)
    def lookup(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)     # one key however the call is spelt
        bound.apply_defaults()
        return once(*(tuple(v) if isinstance(v, list) else v for v in bound.arguments.values()))
    lookup.cache_info, lookup.cache_clear = once.cache_info, once.cache_clear
    return lookup


def signed(offsets, n):
    """Tap offsets in [0, n) as signed ones in (-n/2, n/2]."""
    return np.where(offsets > n // 2, offsets - n, offsets)


def reach(offsets, n):
    """How far taps (offsets in [0, n)) reach along an axis of length n, or n if they
    wrap around it (then no point is far enough from the edges to skip the wrap)."""
    r = int(np.abs(signed(offsets, n)).max()) if len(offsets) else 0
    return r if 2 * r + 1 <= n else n


def interior_steps(size, offsets):
    """(linear step of every tap from a voxel at least `reach` from each edge, the
    reaches along x, y, z): such a voxel's taps need no wrap. size: W, H, D; offsets:
    the taps' dx, dy, dz, each in [0, size)."""
    w, h, _ = size
    sx, sy, sz = (signed(o, n) for o, n in zip(offsets, size))
    return (sx + w * (sy + h * sz),
            [reach(o, n) for o, n in zip(offsets, size)])


def folded_gaussian(sigma, length):
    """1-D Gaussian exp(-d^2 / 2 sigma^2) truncated below TAIL, summed modulo `length`,
    as Decimals correct to PRECISION digits: the taps must not depend on the
    platform's exp() (NumPy's differs in the last bit between CPUs)."""
    s = Decimal(sigma)
    two_s2 = 2 * s * s
    radius = int((two_s2 * (1 / TAIL).ln()).sqrt())      # last d with g(d) >= TAIL
    folded = [Decimal(0)] * length
    for d in range(-radius, radius + 1):
        folded[d % length] += (-Decimal(d * d) / two_s2).exp()
    return folded


AXES = ("2x1x1", "2x2")


@cached
def energy_taps(size, sigma_xy, sigma_z, sigma_w=None, axes=None):
    """Integer taps for a W x H x D (x T) torus. Raises ValueError if the kernel is too
    large. size has 3 entries, or 4 with axes in AXES (T = 1 gives the 3-D taps).

    Scaled so that all taps add up to about ENERGY_BUDGET: no voxel's energy (the sum
    of the taps that reach it, each at most once) can overflow 31 bits.
    """
    w, h, d = size[:3]
    t = size[3] if len(size) > 3 else 1
    fourth = t > 1
    if fourth and axes not in AXES:
        raise ValueError(f"axes must be one of {', '.join(AXES)} for a 4-D size, got {axes!r}")
    with localcontext() as ctx:
        ctx.prec = PRECISION
        gx, gy = folded_gaussian(sigma_xy, w), folded_gaussian(sigma_xy, h)
        column = folded_gaussian(sigma_z, d)
        # The disc, not the square; column images that land on the point itself
        # belong to its own voxel.
        xs = [x for x in range(w) if gx[x] > 0]
        ys = [y for y in range(h) if gy[y] > 0]
        if len(xs) * len(ys) > 4 * MAX_TAPS:            # the disc cannot fit either
            raise ValueError(f"about {len(xs) * len(ys) * 3 // 4} kernel taps at this size "
                             f"(at most {MAX_TAPS})")
        plane = {(y, x): gy[y] * gx[x] for y in ys for x in xs if gy[y] * gx[x] >= TAIL}
        extra = {}                                       # (dz, dt) -> value, beyond the slice
        if fourth and axes == "2x2":                     # the ZW plane: a disc too
            gw = folded_gaussian(sigma_w, t)
            extra = {(z, u): column[z] * gw[u] for u in range(t) for z in range(d)
                     if column[z] * gw[u] >= TAIL}
            plane[0, 0] += extra.pop((0, 0), 0) - 1
        else:
            plane[0, 0] += column[0] - 1
            extra = {(z, 0): column[z] for z in range(1, d) if column[z] > 0}
            if fourth:
                gw = folded_gaussian(sigma_w, t)
                plane[0, 0] += gw[0] - 1
                extra.update({(0, u): gw[u] for u in range(1, t) if gw[u] > 0})
        if len(plane) + len(extra) > MAX_TAPS:
            raise ValueError(f"{len(plane) + len(extra)} kernel taps at this size (at most {MAX_TAPS})")
        scale = ENERGY_BUDGET / (sum(plane.values()) + sum(extra.values()))
        integer = lambda v: int((v * scale).to_integral_value(ROUND_HALF_EVEN))  # noqa: E731
        # Row-major slice taps, then the rest in (dt, dz) order: a fixed tap order.
        slice_taps = [(x, y, 0, 0, integer(v)) for (y, x), v in sorted(plane.items())]
        other_taps = [(0, 0, z, u, integer(v)) for (z, u), v in
                      sorted(extra.items(), key=lambda item: (item[0][1], item[0][0]))]
    taps = np.array([k for k in slice_taps + other_taps if k[4] > 0], dtype=np.int32).reshape(-1, 5)
    return Taps(dx=taps[:, 0].copy(), dy=taps[:, 1].copy(), dz=taps[:, 2].copy(),
                dt=taps[:, 3].copy(), weight=taps[:, 4].copy())
