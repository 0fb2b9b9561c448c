"""Pure-NumPy swap optimiser: the executable specification of swap_optimizer.cl.

Energy (Wolfe et al. 2022): every pair p != q in the same XY slice or the same Z
column, on the torus, contributes
    exp(-|p - q|^2 / sigma_i^2) * exp(-dist(Vp, Vq)^e / sigma_s^2),
with dist L2 or L1 and e = C / 3 by default (C components). Both factors are
integers built on the host: position taps (kernels/taps.py, truncated where
negligible) and a table of the value term indexed by the fixed-point distance (the
squared distance, shifted, for L2: no square roots). Every
energy and every energy change is an exact int64, so the accepted swaps are the
same on every device and thread count; exp() is never evaluated on the device.

One step: M proposers p, proposer g drawn in its own stratum of voxels [g N / M,
(g + 1) N / M) (neighbouring work items then share the cache: 1.5x faster on PoCL than
anywhere in the volume, and as good per step), each try K partners q in their own
frame (within +-radius pixels in x and y, toroidal) and keep the best. Improving candidates get a
key (size of the gain in half-octaves, then candidate index) and claim their two
pixels with the smallest key. A candidate is applied when no pixel in its footprint
({p, q} plus all taps around them) is claimed by a smaller key: accepted swaps are
then pairwise independent, so their gains add up exactly. A problem may check only
its first `check` taps (filter_loss.py: wide losses, whose far taps are weak) and try
`partners` partners within `radius` instead of PARTNERS within ENERGY_RADIUS; the
result is as deterministic, but accepted swaps may then interact through the unchecked
taps.
"""
import math

import numpy as np

from stbn.kernels.taps import energy_taps
from stbn.rng import STREAMS, random_bits, stream_key

VALUE_SCALE = 1 << 12        # fixed point of the components (values in [-1, 1])
VALUE_ONE = 1 << 15          # the value term's table at distance 0
PARTNERS = 4                 # K: partners tried per proposer
# Partners lie within +-R pixels in x and y (Problem.radius). The STBN energy's come from
# this far: 64x64x64 unitvec3 after 1024 steps has FAST error 1.251e-2 at R 3, 1.225e-2 at 5, 1.210e-2 at 8, 1.202e-2 at 16 and 1.201e-2
# at 31 (lf_z 0.025 for all), for 1.2x the cost of a step at R 3.
ENERGY_RADIUS = 16
PROPOSER_SHARE = 1.0 / 64    # M = ceil(share * voxels) proposers per step
NONE = 0xFFFFFFFF            # "no claim" / "not improving"
INDEX_BITS = 25              # candidate index bits of a key (M <= 2^25)
CHECK_EVERY = 32             # steps between the host's reads of the swap counter
# Taps below this share of the largest are left out: at sigma_i 1.9 that is 26 of 76
# taps (a third of a step's cost) holding 1.6% of the weight. A like cut to 52 taps
# reached the same figures in as many steps (64x64x64 unitvec3, 1024 steps: FAST error
# 1.251e-2 against 1.254e-2, lf_z 0.0252 against 0.0253).
TAIL = 0.02


def position_taps(size, sigma_i, temporal_weight=1.0, tail=None):
    """Integer taps exp(-d^2 / sigma_i^2) of the slice and column, without the voxel
    itself (a pixel's pair with itself never changes) and without those below `tail`
    (None: TAIL) of the largest. Column taps are multiplied by temporal_weight (1: the
    talk's energy), all rescaled if one would pass int32."""
    tail = TAIL if tail is None else tail
    s = sigma_i / math.sqrt(2.0)          # taps.py uses exp(-d^2 / 2 s^2)
    t = energy_taps(size, s, s)
    keep = ((t.dx != 0) | (t.dy != 0) | (t.dz != 0)) & (t.weight >= tail * t.weight.max(initial=0))
    weight = t.weight[keep].astype(np.int64)
    if temporal_weight != 1.0:
        w = np.where(t.dz[keep] != 0, weight * float(temporal_weight), weight.astype(np.float64))
        top = w.max(initial=0.0)
        w = w * ((2**31 - 1) / top) if top > 2**31 - 1 else w
        weight = np.rint(w).astype(np.int64)
    return t.dx[keep], t.dy[keep], t.dz[keep], weight.astype(t.weight.dtype)


def step_visits(size, taps):
    """Tap visits of one step: each of the M proposers walks the taps around itself and
    its K partners twice (old and new value), and accepting walks both footprints."""
    n = size[0] * size[1] * size[2]
    return (2 * PARTNERS + 2) * max(1, math.ceil(PROPOSER_SHARE * n)) * taps


TABLE_BITS = 16             # L2 table: squared distance >> shift, below 2^16 entries


def table_layout(components, metric):
    """(shift, entries) of the value table. Index: |dv| for one component, the L1
    distance for l1, else the squared L2 distance >> shift (no square root)."""
    span = 2 * VALUE_SCALE                # largest component difference
    if components == 1 or metric == "l1":
        return 0, components * span + 1
    top = components * span * span
    shift = max(0, top.bit_length() - TABLE_BITS)
    return shift, (top >> shift) + 1


def value_table(components, exponent, sigma_s, metric):
    """uint16 table of VALUE_ONE * exp(-dist^e / sigma_s^2), dist in value units at the
    centre of each index's bucket."""
    shift, entries = table_layout(components, metric)
    i = np.arange(entries, dtype=np.float64)
    if components == 1 or metric == "l1":
        dist = i / VALUE_SCALE
    else:
        dist = np.sqrt((i + 0.5) * (1 << shift) if shift else i) / VALUE_SCALE
    t = np.exp(-(dist ** exponent) / (sigma_s * sigma_s))
    return np.rint(VALUE_ONE * t).astype(np.uint16)


def to_fixed(values):
    """(..., C) floats in [-1, 1] as int32 fixed point."""
    return np.rint(np.asarray(values, dtype=np.float64) * VALUE_SCALE).astype(np.int32)


def distance_index(a, b, metric, shift=0):
    """Table index of the distance between fixed-point vectors (last axis)."""
    diff = a.astype(np.int64) - b.astype(np.int64)
    if metric == "l1" or diff.shape[-1] == 1:
        return np.abs(diff).sum(axis=-1)
    return (diff * diff).sum(axis=-1) >> shift


class Problem:
    """Geometry, taps and table of one optimisation."""

    def __init__(self, size, components, sigma_i=1.9, sigma_s=1.0, exponent=None,
                 metric="l2", temporal_weight=1.0, tail=None):
        self.size = tuple(size)
        self.n = size[0] * size[1] * size[2]
        self.components = components
        self.metric = metric
        self.exponent = components / 3.0 if exponent is None else exponent
        self.dx, self.dy, self.dz, self.weight = position_taps(size, sigma_i, temporal_weight, tail)
        self.table = value_table(components, self.exponent, sigma_s, metric)
        self.shift = table_layout(components, metric)[0]
        self.proposers = max(1, math.ceil(PROPOSER_SHARE * self.n))
        self.check = None          # accept checks the claims at all taps
        self.partners = PARTNERS
        self.linear_top = None     # table[i] = linear_top - i: the kernel skips lookups
        self.strata = True         # proposer g in voxels [g n / M, (g + 1) n / M), else anywhere
        self.radius = ENERGY_RADIUS
        self.ranked = 0            # > 0: partners of rank +-1..ranked (scalar ids, see candidates)
        assert self.proposers < (1 << INDEX_BITS)

    def neighbours(self, p, taps=None):
        """(len(p), taps) voxels that the taps of voxels p reach (the first `taps`)."""
        w, h, d = self.size
        x, y, z = p % w, (p // w) % h, p // (w * h)
        t = slice(None, taps)
        xx = (x[:, None] + self.dx[t]) % w
        yy = (y[:, None] + self.dy[t]) % h
        zz = (z[:, None] + self.dz[t]) % d
        return (zz * h + yy) * w + xx

    def local_energy(self, fixed):
        """int64 per voxel: sum over its taps of weight * table[distance]."""
        p = np.arange(self.n)
        r = self.neighbours(p)
        idx = distance_index(fixed[p][:, None, :], fixed[r], self.metric, self.shift)
        return (self.weight.astype(np.int64) * self.table[idx]).sum(axis=1)

    def energy(self, fixed):
        """Total energy of all unordered pairs (each pair is seen from both ends)."""
        return exact_sum(self.local_energy(fixed)) // 2

    def normalised(self, total):
        """Mean over voxels of the weighted mean value term, in [0, 1] (0: no pairs)."""
        scale = self.n * VALUE_ONE * float(self.weight.sum())
        return 2.0 * total / scale if scale else 0.0

    def candidates(self, seed, step, ids=None):
        """Proposers p (M,) and partners q (M, K) of a step. Ranked problems draw
        partners of nearby rank in p's frame (ranks: the order of ids, distinct in a
        frame): rank +-1..ranked, reflected at the frame's ends, p itself where both
        ends are passed."""
        w, h, _ = self.size
        k = self.partners
        words = random_bits(seed, STREAMS["swap_step"] + step, self.proposers * (k + 1))
        words = words.reshape(self.proposers, k + 1)
        p = ((words[:, 0] >> np.uint64(32)) * np.uint64(self.n)) >> np.uint64(32)
        if self.strata:
            g = np.arange(self.proposers, dtype=np.uint64)
            p = (g * np.uint64(self.n) + p) // np.uint64(self.proposers)
        p = p.astype(np.int64)
        span = np.uint64(2 * self.radius + 1)
        wk = words[:, 1:]
        ox = (((wk & np.uint64(0xFFFF)) * span) >> np.uint64(16)).astype(np.int64) - self.radius
        oy = ((((wk >> np.uint64(16)) & np.uint64(0xFFFF)) * span) >> np.uint64(16)).astype(np.int64) - self.radius
        x, y, z = p % w, (p // w) % h, p // (w * h)
        q = (z[:, None] * h + (y[:, None] + oy) % h) * w + (x[:, None] + ox) % w
        if self.ranked:
            order, slot = rank_order(self, ids)
            e = (((wk >> np.uint64(17)) & np.uint64(0xFFFF)) * np.uint64(self.ranked)) >> np.uint64(16)
            off = 1 + (((wk & np.uint64(0xFFFF)) << e) >> np.uint64(16)).astype(np.int64)
            off = np.where((wk >> np.uint64(16)) & np.uint64(1), off, -off)
            s = slot[p][:, None]
            off = np.where((s + off < 0) | (s + off >= w * h), -off, off)
            inside = (s + off >= 0) & (s + off < w * h)
            q = np.where(inside, order[np.clip(z[:, None] * w * h + s + off, 0, self.n - 1)], p[:, None])
        return p, q

    def deltas(self, fixed, p, q):
        """Energy change of swapping the values at p and q (equal shapes, int64)."""
        p, q = np.ravel(p), np.ravel(q)
        out = np.zeros(len(p), dtype=np.int64)
        for a, b in ((p, q), (q, p)):       # a's neighbours see b's value instead
            r = self.neighbours(a)
            old = self.table[distance_index(fixed[a][:, None, :], fixed[r], self.metric, self.shift)]
            new = self.table[distance_index(fixed[b][:, None, :], fixed[r], self.metric, self.shift)]
            change = self.weight.astype(np.int64) * (new.astype(np.int64) - old)
            out += np.where(r == b[:, None], 0, change).sum(axis=1)
        return np.where(p == q, 0, out)

    def step(self, fixed, ids, seed, step):
        """One step in place on fixed (N, C) and ids (N,). Returns the accepted
        candidate indices and the energy change."""
        p, q_all = self.candidates(seed, step, ids)
        m = len(p)
        k = self.partners
        d_all = self.deltas(fixed, np.repeat(p, k), q_all.ravel()).reshape(m, k)
        best = np.argmin(d_all, axis=1)                 # first of equals
        q = q_all[np.arange(m), best]
        delta = d_all[np.arange(m), best]
        keys = np.where(delta < 0, improvement_key(-delta, np.arange(m)), NONE)
        claim = np.full(self.n, NONE, dtype=np.int64)
        live = keys != NONE
        np.minimum.at(claim, p[live], keys[live])
        np.minimum.at(claim, q[live], keys[live])
        accepted = []
        for g in np.flatnonzero(live):
            pair = np.array([p[g], q[g]])
            footprint = np.concatenate([pair, self.neighbours(pair, self.check).ravel()])
            if claim[footprint].min() >= keys[g]:
                accepted.append(g)
        for g in accepted:
            a, b = p[g], q[g]
            fixed[[a, b]] = fixed[[b, a]]
            ids[[a, b]] = ids[[b, a]]
        return np.array(accepted, dtype=np.int64), int(delta[accepted].sum())


def rank_order(problem, ids):
    """int32 (order, slot) of a ranked problem: each frame's voxels by their ids
    (distinct in a frame) and each voxel's index in its frame's order."""
    w, h, d = problem.size
    frames = np.asarray(ids, dtype=np.int64).reshape(d, w * h)
    local = np.argsort(frames, axis=1)
    assert (np.diff(np.take_along_axis(frames, local, axis=1), axis=1) > 0).all(), "ids repeat in a frame"
    order = (local + np.arange(d)[:, None] * (w * h)).astype(np.int32).ravel()
    slot = np.empty(problem.n, dtype=np.int32)
    slot[order] = np.tile(np.arange(w * h, dtype=np.int32), d)
    return order, slot


def exact_sum(values):
    """Sum of non-negative int64 values as a Python int (an int64 sum can overflow)."""
    v = np.asarray(values, dtype=np.int64)
    return (int((v >> 24).sum()) << 24) + int((v & 0xFFFFFF).sum())


def improvement_key(gain, index):
    """uint32 key: bigger gains first (half-octave buckets), then lower index."""
    gain = np.asarray(gain, dtype=np.int64)
    bits = np.frexp(gain.astype(np.float64))[1].astype(np.int64)   # exact: gain < 2^53
    second = np.where(bits >= 2, (gain >> np.maximum(bits - 2, 0)) & 1, 0)
    bucket = 2 * bits - 1 + second                                  # 1 .. 126
    return ((127 - bucket) << INDEX_BITS) | np.asarray(index, dtype=np.int64)


def step_key(seed, step):
    """The key of random_bits(seed, swap step stream + step, .), for the device."""
    return stream_key(seed, STREAMS["swap_step"] + int(step))
