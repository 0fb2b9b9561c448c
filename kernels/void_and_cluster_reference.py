"""Pure-NumPy void and cluster: the executable specification of the OpenCL engine.

Same taps, same integer energies, same lowest-index tie-break, so for the same request
it returns the same ranks as kernels/void_and_cluster.cl, only slower (every search
scans the whole volume). Meant for small sizes and for reading.
"""
import math

import numpy as np

from stbn.kernels.taps import energy_taps
from stbn.rng import COUNTER_STEP, STREAMS, random_subset, splitmix64, stream_key


PATTERN_CHUNK = 1 << 22     # hashes drawn at a time for large volumes


def initial_pattern(n, density, seed):
    """Indices of the round(density * n) ones (at least one) of the start pattern: the
    set random_subset picks (the m smallest hashes). For a large volume, found a chunk
    at a time with no n-sized hash arrays (~30 bytes a voxel): the hashes are uniform,
    so those below a bound a few standard deviations above the m-th smallest's
    expected value hold the m smallest; a bound that catches too few is raised."""
    m = max(1, int(density * n + 0.5))
    if n <= PATTERN_CHUNK or m >= n:
        return random_subset(seed, STREAMS["pattern"], n, m)
    key = np.uint64(stream_key(seed, STREAMS["pattern"]))
    margin = 8 * math.isqrt(m) + 64
    while True:
        bound = np.uint64(min((1 << 64) - 1, ((m + margin) << 64) // n))
        hashes, items = [], []
        for start in range(0, n, PATTERN_CHUNK):
            chunk = np.arange(start, min(n, start + PATTERN_CHUNK), dtype=np.uint64)
            with np.errstate(over="ignore"):
                h = splitmix64(chunk * np.uint64(COUNTER_STEP) + key)
            below = h < bound
            hashes.append(h[below])
            items.append(chunk[below].astype(np.int64))
        hashes, items = np.concatenate(hashes), np.concatenate(items)
        if len(hashes) >= m:
            return np.sort(items[np.argpartition(hashes, m - 1)[:m]])
        margin *= 4


def reorganisation_limit(n):
    """Phase 0 stops after this many moves even if it has not converged (no hang)."""
    return n


class _Field:
    """Binary pattern plus the exact integer energy its ones put on every voxel."""

    def __init__(self, size, taps, ones):
        self.size = size
        self.taps = taps
        n = int(np.prod(size))
        self.bits = np.zeros(n, dtype=bool)
        self.energy = np.zeros(n, dtype=np.int64)
        for p in ones:
            self.toggle(int(p))

    def toggle(self, p):
        """Add a one at p, or remove it; voxels hit by the taps gain or lose energy."""
        w, h, d, n = (tuple(self.size) + (1,))[:4]
        x, y, z, u = p % w, (p // w) % h, (p // (w * h)) % d, p // (w * h * d)
        t = self.taps
        q = ((((u + t.dt) % n) * d + (z + t.dz) % d) * h + (y + t.dy) % h) * w + (x + t.dx) % w
        sign = -1 if self.bits[p] else 1
        self.bits[p] = not self.bits[p]
        self.energy[q] += sign * t.weight.astype(np.int64)

    def tightest_cluster(self):
        """The one with the highest energy (lowest index among equals)."""
        return int(np.argmax(np.where(self.bits, self.energy, -1)))

    def largest_void(self):
        """The zero with the lowest energy (lowest index among equals)."""
        return int(np.argmin(np.where(self.bits, np.iinfo(np.int64).max, self.energy)))


def void_and_cluster_ranks(size, sigma_xy=1.9, sigma_z=1.9, density=0.1, seed=0, taps=None,
                           sigma_w=None, axes=None):
    """Volume ranks 0..N-1 as int32, shape (D, H, W), or (T, D, H, W) for a 4-D size.
    taps: another energy (a taps.Taps, e.g. filter_loss.energy_taps) instead of the
    STBN Gaussians; sigma_w and axes: the 4th axis's (taps.py)."""
    n = int(np.prod(size))
    taps = energy_taps(size, sigma_xy, sigma_z, sigma_w, axes) if taps is None else taps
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
    return ranks.reshape(tuple(size[::-1])).astype(np.int32)
