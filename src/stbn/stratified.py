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
always exists and any partial one extends by an augmenting path: `_State.augment` finds
the shortest (breadth first over frames) and shifts one phase-k voxel along each of its
frames.

`reference_ranks` is the specification in NumPy (a full scan per step, for small sizes);
`stratified_ranks` runs the same rule on an OpenCL device (kernels/stratified.cl: one
work-item, since every step depends on the last, with row and frame minima so a step
reads only what it changed) and the rare augmenting paths on the host. Integer
energies, a seeded tie order and a fixed search order make the bytes a pure function
of the spec: the same on every device and thread count (tests compare the two).
"""
import time

import numpy as np

from stbn.kernels.taps import energy_taps
from stbn.rng import STREAMS, random_bits

STEPS_PER_LAUNCH = 1 << 14
# A step reads each tap, the pixel's column, a frame's rows and a few rows of W voxels:
# 128x128x32 ran at about 8e-9 s per such read on the 2-core CI machine (bench/fourd.py).
SECONDS_PER_READ = 1e-8


def estimated_seconds(spec):
    """Run time of a stratified spec on the 2-core CI machine: the work bound of stbn.kinds."""
    w, h, d = spec["size"]
    taps = stratified_taps((w, h, d), spec["sigma_xy"], spec["sigma_z"]).count
    return w * h * d * (taps + 2 * d + h + 4 * w) * SECONDS_PER_READ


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
        self.log = None          # a list: toggles are recorded (v, +1 / -1) for a device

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
        if self.log is not None:
            self.log.append((v, sign))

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
        self.end = end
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
    """Slice ranks (D, H, W) int32 of a stratified spec, and the run facts: the rule of
    reference_ranks on an OpenCL device (kernels/stratified.cl), the augmenting paths
    on the host."""
    import pyopencl as cl
    from stbn.kernels.device import context_for, describe, find_device, kernels
    t0 = time.perf_counter()
    progress = progress or (lambda phase, done, total: None)
    dev = find_device(device)
    ctx, queue = context_for(dev)
    k = kernels(ctx, "stratified")
    s = _State(tuple(spec["size"]), spec["sigma_xy"], spec["sigma_z"], spec["seed"])
    t = s.taps
    geo = np.array([s.w, s.h, s.d, s.q, t.count], dtype=np.int32)
    mf = cl.mem_flags

    def buf(a):
        return cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))

    consts = [buf(a.astype(np.int32)) for a in (geo, t.dx, t.dy, t.dz, t.weight)]
    energy = np.zeros(s.n, dtype=np.int32)
    on = np.zeros(s.n, dtype=np.uint8)
    ranks = np.full(s.n, -1, dtype=np.int32)
    energy_b, tie_b, on_b, ranks_b = buf(energy), buf(s.tie.astype(np.uint32)), buf(on), buf(ranks)
    used_b = cl.Buffer(ctx, mf.READ_WRITE, s.npix)
    count_b = cl.Buffer(ctx, mf.READ_WRITE, 4 * s.d)
    order_b = cl.Buffer(ctx, mf.READ_WRITE, 4 * s.d * s.q)
    flag_b = buf(np.zeros(s.d * s.h + s.d, dtype=np.uint8))
    todo_b = cl.Buffer(ctx, mf.READ_WRITE, 4 * 2 * (t.count + s.d))
    framemin_b = cl.Buffer(ctx, mf.READ_WRITE, 8 * s.d)
    bufs = {"energy": energy_b, "on": on_b, "used": used_b, "order": order_b, "count": count_b}
    rowmin_b = cl.Buffer(ctx, mf.READ_WRITE, 8 * s.d * s.h)
    state = np.zeros(2, dtype=np.int32)
    state_b = buf(state)
    def rebuild():
        k["rebuild"](queue, (s.d * s.h,), None, consts[0], energy_b, tie_b, on_b, used_b,
                     count_b, rowmin_b)
        k["frames"](queue, (s.d,), None, consts[0], rowmin_b, framemin_b)

    for phase in range(s.d):
        cl.enqueue_copy(queue, used_b, np.zeros(s.npix, dtype=np.uint8))
        cl.enqueue_copy(queue, count_b, np.zeros(s.d, dtype=np.int32))
        cl.enqueue_copy(queue, state_b, np.zeros(2, dtype=np.int32))
        rebuild()
        while True:
            k["steps"](queue, (1,), (1,), *consts, energy_b, tie_b, on_b, used_b, count_b, ranks_b,
                       order_b, rowmin_b, framemin_b, flag_b, todo_b, state_b, np.int32(phase),
                       np.int32(STEPS_PER_LAUNCH))
            cl.enqueue_copy(queue, state, state_b)
            if state[0] == s.npix:
                break
            if state[1]:
                _augment_on_host(s, queue, phase, bufs, lambda ops_b, m, p, end: k["patch"](
                    queue, (1,), (1,), *consts, energy_b, on_b, used_b, count_b, ranks_b, order_b,
                    ops_b, np.int32(m), np.int32(phase), np.int32(p), np.int32(end)))
                cl.enqueue_copy(queue, state_b, np.array([state[0] + 1, 0], dtype=np.int32))
                rebuild()
        progress("strata", phase + 1, s.d)
    cl.enqueue_copy(queue, ranks, ranks_b)
    facts = {"device": describe(dev), "taps": t.count, "augmenting_paths": s.repairs,
             "timings": {"total": time.perf_counter() - t0},
             "construction": "stratum by stratum void filling: each pixel once per stratum, "
                             "each frame H*W/D per stratum (stbn.stratified)"}
    return ranks.reshape(s.d, s.h, s.w), facts


def _augment_on_host(s, queue, phase, bufs, patch):
    """_State.augment on the device's state: it reads energies, on bits and the phase's
    lists (order, count); `patch` replays its toggles there."""
    import pyopencl as cl
    energy, on = np.empty(s.n, dtype=np.int32), np.empty(s.n, dtype=np.uint8)
    used, order = np.empty(s.npix, dtype=np.uint8), np.empty(s.d * s.q, dtype=np.int32)
    count = np.empty(s.d, dtype=np.int32)
    for host, name in ((energy, "energy"), (on, "on"), (used, "used"), (order, "order"), (count, "count")):
        cl.enqueue_copy(queue, host, bufs[name])
    s.energy, s.on, s.used = energy.astype(np.int64), on.view(bool), used.view(bool)
    s.lists = [order[z * s.q:z * s.q + c].tolist() for z, c in enumerate(count)]
    p = int(np.flatnonzero(~s.used)[0])
    s.log = []
    s.augment()
    ops = np.array([(v, sign, s.lists[v // s.npix].index(v % s.npix) if sign > 0 else 0)
                    for v, sign in s.log], dtype=np.int32)
    patch(cl.Buffer(queue.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=ops),
          len(ops), p, s.end)
    s.log = None


def strata(values):
    """Stratum floor(v * D) of every value of a (D, H, W) mask."""
    d = values.shape[0]
    return np.minimum(np.floor(np.asarray(values, dtype=np.float64) * d), d - 1).astype(np.int64)
