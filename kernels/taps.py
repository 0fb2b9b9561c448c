"""Fixed-point kernel taps of the STBN energy, derived on the host.

The energy a point p gives to q is a 2-D Gaussian (sigma_xy) when q is in p's XY slice
and a 1-D Gaussian (sigma_z) when q is in p's Z column. Offsets wrap (torus); where an
axis is shorter than the kernel, the images that land on the same voxel are summed.
Taps are integers so that energies can be added and removed exactly, in any order, on
any device: the bytes of a mask cannot depend on floating-point rounding.
"""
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
    """Integer taps: voxel offsets (dx, dy, dz), each in [0, size), and weights.

    Slice taps (dz = 0) come first in row-major order, then column taps (dx = dy = 0).
    Offsets are distinct modulo the size, so one point's taps hit distinct voxels.
    """
    dx: np.ndarray  # int32
    dy: np.ndarray
    dz: np.ndarray
    weight: np.ndarray

    @property
    def count(self):
        return len(self.weight)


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


def energy_taps(size, sigma_xy, sigma_z):
    """Integer taps for a W x H x D torus. Raises ValueError if the kernel is too large.

    Scaled so that all taps add up to about ENERGY_BUDGET: no voxel's energy (the sum
    of the taps that reach it, each at most once) can overflow 31 bits.
    """
    w, h, d = size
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
        plane[0, 0] += column[0] - 1
        column = {z: column[z] for z in range(1, d) if column[z] > 0}
        if len(plane) + len(column) > MAX_TAPS:
            raise ValueError(f"{len(plane) + len(column)} kernel taps at this size (at most {MAX_TAPS})")
        scale = ENERGY_BUDGET / (sum(plane.values()) + sum(column.values()))
        integer = lambda v: int((v * scale).to_integral_value(ROUND_HALF_EVEN))  # noqa: E731
        # Row-major slice taps, then column taps: a fixed, documented tap order.
        slice_taps = [(x, y, 0, integer(v)) for (y, x), v in sorted(plane.items())]
        column_taps = [(0, 0, z, integer(v)) for z, v in sorted(column.items())]
    taps = np.array([t for t in slice_taps + column_taps if t[3] > 0], dtype=np.int32).reshape(-1, 4)
    return Taps(dx=taps[:, 0].copy(), dy=taps[:, 1].copy(), dz=taps[:, 2].copy(), weight=taps[:, 3].copy())
