"""Blue over space, stratified over time (scalar, --time stratified).

Every pixel's D values fall one in each of the D strata [k/D, (k+1)/D), and every frame
is an exact permutation of the ranks 0..H*W-1 that is blue over space.

With q = H*W/D, the constraint reads: in each frame, stratum k holds exactly q pixels,
and each pixel takes stratum k in exactly one frame. So the mask is built stratum by
stratum, as void and cluster's void filling with two extra rules:

    phase k (ranks k*q .. k*q + q - 1 of every frame): repeatedly turn on the voxel
    (pixel p, frame z) of least energy among those still allowed: off, p not yet on in
    phase k, frame z holding fewer than q voxels of phase k. Its rank in frame z is
    k*q + (how many phase-k voxels frame z held before it).

The energy is the STBN one (integer taps, stbn.kernels.taps): the 2-D Gaussian in the
frame, plus the 1-D Gaussian along the pixel's column at half weight (the strata
already spread every pixel over [0, 1); at full weight the temporal term costs lf_xy
1.5x plain STBN for little gain in lf_z, see bench/fourd.py). Ties break by a seeded
hash of the voxel index, not by index (an index order would draw a gradient from the
empty start).

Near the end of a phase a pixel may find every frame it is still off in already full.
A phase is a b-matching (pixels need 1, frames take q, edges where the pixel is off)
of a graph that is regular once each frame is split into q seats, so a complete one
always exists and any partial one extends by an augmenting path: `_augment` finds the
shortest (breadth first over frames) and shifts one phase-k voxel along each of its
frames. Integer energies, a seeded order and a fixed search order make the bytes a pure
function of the spec (NumPy only: no device, no thread count).

`stratified_ranks` keeps the minimum of each block of BLOCK voxels, so a step scans the
blocks it changed and the block minima; `reference_ranks` is the same rule with a full
scan per step (the specification; the tests compare the two at small sizes).
"""
import time

import numpy as np

from stbn.kernels.taps import energy_taps
from stbn.rng import STREAMS, random_bits

BLOCK = 256
SECONDS_PER_VOXEL = 1e-4      # 2-core CI machine, 128x128x32 (bench/fourd.py); the work bound


def estimated_seconds(size):
    return float(np.prod(size)) * SECONDS_PER_VOXEL


def stratified_taps(size, sigma_xy, sigma_z):
    """STBN taps with the temporal (dz != 0) weights halved, exactly (integers)."""
    t = energy_taps(tuple(size), sigma_xy, sigma_z)
    weight = np.where(t.dz != 0, t.weight >> 1, t.weight).astype(t.weight.dtype)
    return type(t)(t.dx, t.dy, t.dz, weight)


class _State:
    """Energies, on bits and the phase's bookkeeping; what both searches share."""

    def __init__(self, size, sigma_xy, sigma_z, seed):
        self.w, self.h, self.d = size
        self.npix = self.w * self.h
        self.n = self.npix * self.d
        self.q = self.npix // self.d
        self.taps = stratified_taps(size, sigma_xy, sigma_z)
        self.weight = self.taps.weight.astype(np.int64)
        bits = random_bits(seed, STREAMS["strata_ties"], self.n)
        self.tie = np.empty(self.n, dtype=np.int64)
        self.tie[np.argsort(bits, kind="stable")] = np.arange(self.n)   # hash order, distinct
        self.energy = np.zeros(self.n, dtype=np.int64)
        self.on = np.zeros(self.n, dtype=bool)
        self.ranks = np.full(self.n, -1, dtype=np.int64)
        self.repairs = 0

    def start_phase(self):
        self.used = np.zeros(self.npix, dtype=bool)
        self.lists = [[] for _ in range(self.d)]

    def hit(self, v):
        """Voxels the taps of v reach (distinct)."""
        t, w, h, d = self.taps, self.w, self.h, self.d
        z, p = divmod(v, self.npix)
        y, x = divmod(p, w)
        return (((z + t.dz) % d) * h + (y + t.dy) % h) * w + (x + t.dx) % w

    def toggle(self, v, sign):
        self.energy[self.hit(v)] += sign * self.weight
        self.on[v] = sign > 0

    def allowed(self):
        """Whether each voxel may be turned on now."""
        full = np.array([len(s) >= self.q for s in self.lists])
        return ~(self.on.reshape(self.d, -1) | self.used[None, :] | full[:, None]).reshape(-1)

    def place(self, v):
        z, p = divmod(v, self.npix)
        self.lists[z].append(p)
        self.toggle(v, 1)
        self.used[p] = True

    def end_phase(self, k):
        for z, pixels in enumerate(self.lists):
            self.ranks[z * self.npix + np.array(pixels, dtype=np.int64)] = k * self.q + np.arange(len(pixels))

    def augment(self):
        """Place the first unplaced pixel when every frame it is off in is full: the
        shortest chain of frames a0 .. am (a0: p is off there, am: has room) where a
        phase-k pixel of each a_i moves on to a_(i+1), each taking its successor's place
        and rank. Per step to a new frame, the movable pixel of least energy there."""
        npix = self.npix
        p = int(np.flatnonzero(~self.used)[0])
        room = [len(s) < self.q for s in self.lists]
        parent = {z: None for z in range(self.d) if not self.on[z * npix + p]}
        frontier = sorted(parent)
        end = next((z for z in frontier if room[z]), None)
        while end is None and frontier:
            nxt = []
            for a in frontier:
                movers = np.array(self.lists[a], dtype=np.int64)
                for b in range(self.d):
                    if b in parent or not len(movers):
                        continue
                    ok = ~self.on[b * npix + movers]
                    if not ok.any():
                        continue
                    e = np.where(ok, self.energy[b * npix + movers], np.iinfo(np.int64).max)
                    parent[b] = (a, int(np.argmin(e)))
                    nxt.append(b)
                    if room[b]:
                        end = b
                        break
                if end is not None:
                    break
            frontier = nxt
        if end is None:
            raise RuntimeError("stratified: no augmenting path (cannot happen: a phase is a regular b-matching)")
        moves, b = [], end               # walk back from the end: (from, slot, to)
        while parent[b] is not None:
            a, slot = parent[b]
            moves.append((a, slot, b))
            b = a
        carried = p                      # p takes the first slot, its mover the next...
        for a, slot, b in reversed(moves):
            out = self.lists[a][slot]
            self.toggle(a * npix + out, -1)
            self.lists[a][slot] = carried
            self.toggle(a * npix + carried, 1)
            carried = out
        self.lists[end].append(carried)  # ...and the last one the frame with room
        self.toggle(end * npix + carried, 1)
        self.used[p] = True
        self.repairs += 1


def reference_ranks(size, sigma_xy=1.9, sigma_z=1.9, seed=0):
    """Slice ranks (D, H, W) by the rule above with a full scan per step."""
    s = _State(size, sigma_xy, sigma_z, seed)
    big = np.iinfo(np.int64).max
    for k in range(s.d):
        s.start_phase()
        for _ in range(s.npix):
            key = np.where(s.allowed(), s.energy * s.n + s.tie, big)
            v = int(np.argmin(key))
            if key[v] == big:
                s.augment()
            else:
                s.place(v)
        s.end_phase(k)
    return s.ranks.reshape(s.d, s.h, s.w)


def stratified_ranks(spec, device=None, progress=None):
    """Slice ranks (D, H, W) int32 of a stratified spec, and the run facts. device is
    not used: the engine is NumPy (its bytes cannot depend on one)."""
    t0 = time.perf_counter()
    progress = progress or (lambda phase, done, total: None)
    size = tuple(spec["size"])
    s = _State(size, spec["sigma_xy"], spec["sigma_z"], spec["seed"])
    big = np.iinfo(np.int64).max
    blocks = -(-s.n // BLOCK)
    key = np.full(blocks * BLOCK, big, dtype=np.int64)
    view = key.reshape(blocks, BLOCK)
    column = np.arange(s.d, dtype=np.int64) * s.npix
    weight_n = s.weight * s.n

    def refresh():
        key[:s.n] = np.where(s.allowed(), s.energy * s.n + s.tie, big)
        return view.min(axis=1)

    for k in range(s.d):
        s.start_phase()
        low = refresh()
        placed = 0
        while placed < s.npix:
            b = int(np.argmin(low))
            if low[b] == big:
                s.augment()
                placed += 1
                low = refresh()
                continue
            v = b * BLOCK + int(np.argmin(view[b]))
            z, p = divmod(v, s.npix)
            hit = s.hit(v)
            s.place(v)
            placed += 1
            kh = key[hit]
            live = kh != big
            key[hit[live]] = kh[live] + weight_n[live]
            key[p + column] = big                       # p is placed for this phase
            touched = [hit // BLOCK, (p + column) // BLOCK]
            if len(s.lists[z]) == s.q:                  # frame z is full for this phase
                key[z * s.npix:(z + 1) * s.npix] = big
                touched.append(np.arange(z * s.npix // BLOCK, ((z + 1) * s.npix - 1) // BLOCK + 1))
            touched = np.unique(np.concatenate(touched))
            low[touched] = view[touched].min(axis=1)
        s.end_phase(k)
        progress("strata", k + 1, s.d)
    facts = {"device": "NumPy (host)", "taps": s.taps.count, "augmenting_paths": s.repairs,
             "timings": {"total": time.perf_counter() - t0},
             "construction": "stratum by stratum void filling: each pixel once per stratum, "
                             "each frame H*W/D per stratum (stbn.stratified)"}
    return s.ranks.reshape(s.d, s.h, s.w).astype(np.int32), facts


def strata(values):
    """Stratum floor(v * D) of every value of a (D, H, W) mask."""
    d = values.shape[0]
    return np.minimum(np.floor(np.asarray(values, dtype=np.float64) * d), d - 1).astype(np.int64)
