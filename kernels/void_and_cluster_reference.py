"""Pure-NumPy void and cluster: the executable specification of the OpenCL engine.

Same taps, same integer energies, same lowest-index tie-break, so for the same request
it returns the same ranks as kernels/void_and_cluster.cl, only slower (every search
scans the whole volume). Meant for small sizes and for reading.
"""
import numpy as np

from stbn.kernels.taps import energy_taps
from stbn.rng import STREAMS, random_subset


def initial_pattern(n, density, seed):
    """Indices of the round(density * n) ones (at least one) of the start pattern."""
    return random_subset(seed, STREAMS["pattern"], n, max(1, int(density * n + 0.5)))


def reorganisation_limit(n):
    """Phase 0 stops after this many moves even if it has not converged (no hang)."""
    return n


class _Field:
    """Binary pattern plus the exact integer energy its ones put on every voxel."""

    def __init__(self, size, taps, ones):
        self.size = size
        self.taps = taps
        n = size[0] * size[1] * size[2]
        self.bits = np.zeros(n, dtype=bool)
        self.energy = np.zeros(n, dtype=np.int64)
        for p in ones:
            self.toggle(int(p))

    def toggle(self, p):
        """Add a one at p, or remove it; voxels hit by the taps gain or lose energy."""
        w, h, d = self.size
        x, y, z = p % w, (p // w) % h, p // (w * h)
        t = self.taps
        q = (((z + t.dz) % d) * h + (y + t.dy) % h) * w + (x + t.dx) % w
        sign = -1 if self.bits[p] else 1
        self.bits[p] = not self.bits[p]
        self.energy[q] += sign * t.weight.astype(np.int64)

    def tightest_cluster(self):
        """The one with the highest energy (lowest index among equals)."""
        return int(np.argmax(np.where(self.bits, self.energy, -1)))

    def largest_void(self):
        """The zero with the lowest energy (lowest index among equals)."""
        return int(np.argmin(np.where(self.bits, np.iinfo(np.int64).max, self.energy)))


def void_and_cluster_ranks(size, sigma_xy=1.9, sigma_z=1.9, density=0.1, seed=0, taps=None):
    """Volume ranks 0..N-1 as int32, shape (D, H, W). taps: another energy (a
    taps.Taps, e.g. filter_loss.energy_taps) instead of the STBN Gaussians."""
    w, h, d = size
    n = w * h * d
    taps = energy_taps(size, sigma_xy, sigma_z) if taps is None else taps
    ones = initial_pattern(n, density, seed)

    # Phase 0: move tightest clusters into largest voids until they coincide.
    field = _Field(size, taps, ones)
    for _ in range(reorganisation_limit(n)):
        c = field.tightest_cluster()
        field.toggle(c)
        v = field.largest_void()
        field.toggle(v)
        if v == c:
            break
    start = field.bits.copy()
    m = int(start.sum())
    ranks = np.full(n, -1, dtype=np.int64)

    # Phase 1: strip clusters from a copy; rank = ones left.
    for rank in range(m - 1, -1, -1):
        c = field.tightest_cluster()
        ranks[c] = rank
        field.toggle(c)

    # Phases 2 and 3: fill voids from the start pattern until every voxel is on. On a
    # torus every voxel sees the same total of taps, so "the zero with the most energy
    # from the zeros" (phase 3) is exactly "the zero with the least energy from the
    # ones" (phase 2): one loop does both.
    field = _Field(size, taps, np.flatnonzero(start))
    for rank in range(m, n):
        v = field.largest_void()
        ranks[v] = rank
        field.toggle(v)
    return ranks.reshape(d, h, w).astype(np.int32)
