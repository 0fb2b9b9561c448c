"""Fixed-point kernel taps of the STBN energy, derived on the host.

The energy a point p gives to q is a 2-D Gaussian (sigma_xy) when q is in p's XY slice
and a 1-D Gaussian (sigma_z) when q is in p's Z column. Offsets wrap (torus); where an
axis is shorter than the kernel, the images that land on the same voxel are summed.
Taps are integers so that energies can be added and removed exactly, in any order, on
any device: the bytes of a mask cannot depend on floating-point rounding.
"""
import math
from dataclasses import dataclass

import numpy as np

# Gaussian tails below this fraction of the centre value are dropped: at sigma 1.9 the
# footprint is a disc of radius 7 (the public generator stops at 6).
TAIL = 1e-3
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
    """1-D Gaussian exp(-d^2 / 2 sigma^2) truncated at TAIL, summed modulo `length`."""
    radius = int(math.floor(sigma * math.sqrt(2.0 * math.log(1.0 / TAIL))))
    d = np.arange(-radius, radius + 1)
    g = np.exp(-(d * d) / (2.0 * sigma * sigma))
    folded = np.zeros(length)
    np.add.at(folded, d % length, g)
    return folded


def energy_taps(size, sigma_xy, sigma_z):
    """Integer taps for a W x H x D torus. Raises ValueError if the kernel is too large.

    Scaled so that all taps add up to about ENERGY_BUDGET: no voxel's energy (the sum
    of the taps that reach it, each at most once) can overflow 31 bits.
    """
    w, h, d = size
    gx = folded_gaussian(sigma_xy, w)
    gy = folded_gaussian(sigma_xy, h)
    plane = np.outer(gy, gx)              # plane[dy, dx]
    plane[plane < TAIL] = 0.0             # the disc, not the square
    column = folded_gaussian(sigma_z, d)
    # Column images that land on the point itself belong to its own voxel.
    plane[0, 0] += column[0] - 1.0
    column[0] = 0.0
    ntaps = int(np.count_nonzero(plane) + np.count_nonzero(column))
    if ntaps > MAX_TAPS:
        raise ValueError(f"{ntaps} kernel taps at this size (at most {MAX_TAPS})")
    scale = ENERGY_BUDGET / (plane.sum() + column.sum())
    plane_i = np.rint(plane * scale).astype(np.int64)
    column_i = np.rint(column * scale).astype(np.int64)
    dy, dx = np.nonzero(plane_i)          # row-major: a fixed, documented tap order
    (dz,) = np.nonzero(column_i)
    zeros = np.zeros(len(dz), dtype=np.int64)
    as32 = lambda *parts: np.concatenate(parts).astype(np.int32)  # noqa: E731
    return Taps(dx=as32(dx, zeros), dy=as32(dy, zeros), dz=as32(np.zeros(len(dx), np.int64), dz),
                weight=as32(plane_i[dy, dx], column_i[dz]))
