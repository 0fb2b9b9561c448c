"""Host loop of the void-and-cluster engine (kernels in void_and_cluster.cl).

The NumPy reference, void_and_cluster_reference.py, is the specification: for the same
request this returns the same ranks on every OpenCL device and thread count.
"""
import os
import threading
import time

import numpy as np
import pyopencl as cl

from stbn.kernels.device import buffer, context_for, describe, find_device, kernels
from stbn.kernels.taps import ENERGY_BUDGET, MAX_TAPS, energy_taps, reach, signed
from stbn.kernels.void_and_cluster_reference import initial_pattern, reorganisation_limit

FAN_BITS = 5          # children per tree node: 2^FAN_BITS (32: 14% faster than 16 on a CPU)
MAX_LEVELS = 8        # tree levels the plan has room for (32^8 nodes: any allowed size)
STEPS_PER_LAUNCH = 16384
BATCH_STEPS = 65536   # most steps a launch of rank_batches (its start and end cost both
                      # cores a meeting and their held keys; 1.03x against 16384)
HOLD = 16             # candidates each part of rank_batches takes each round,
CAP = 32              # and at most, with those it takes while it waits for the other
                      # (16 and 32 against 8 and 16: ~28 picks a round instead of ~13,
                      # half the meetings of the two cores; 1.03x on 256x256x64)
# The key sets a tree can search (the kernel's score_of): a score array, or the ones or
# the zeros of phase 0's field.
SET_SCORES, SET_ONES, SET_ZEROS = 0, 1, 2
NEAR_LIMIT = 1 << 22  # largest tap-weight-by-offset table rank_batches may use
# Two cores or one, decided per launch (see _rank_in_parts): a phase starts on one core
# (its pace), tries two where another CPU was idle meanwhile, and keeps them while they
# beat the pace by GAIN. rank_batches' two work-groups meet every ~28 picks and spin
# while they wait, so a core shared with other work (each meeting then waits for a time
# slice) made them 4x slower than one core; the idle test keeps a busy machine from
# paying for a trial at all.
PACE_STEPS = 4096     # a phase's first launch, on one core (4% of 128x128x64's clusters)
TRIAL_STEPS = STEPS_PER_LAUNCH  # a first launch on two cores (4096 lost to one core in 2 of 3
                      # quiet 128x128x64 runs: a launch's start costs the two cores a meeting)
GAIN = 1.1            # two cores are kept while this much faster per step than one
FREE_CPU = 0.7        # idle CPUs during the one-core time before a trial (/proc/stat)
RETRY = 4 * STEPS_PER_LAUNCH   # one-core steps before the next trial, doubled each loss
# Two cores pay from here on (rank phases against one core: 1.26x at 128x128x32, 1.4x
# at 128x128x64, 1.65x at 256x256x64, 1.9x at 512x512x128); at 64x64x32 the meetings
# cost what they save (0.97x).
PARALLEL_MIN = 1 << 19
# rank_batches spins on the other work-group: two such kernels at once in one process
# could each hold a core waiting for a group that never starts. A second caller while
# one runs ranks on one core.
_PARALLEL = threading.Lock()
# Scores of voxels out of the search (see OUT in the kernel): above every real score,
# and never wrapped by the taps they still receive.
OUT = 0xB0000000
assert (1 << 31) < OUT and OUT + ENERGY_BUDGET + MAX_TAPS < (1 << 32)


def _layout(count, first_node=0):
    """Tree layout over `count` voxels (see the kernel): ints and the tree's nodes."""
    counts = [count]
    while counts[-1] > (1 << FAN_BITS):
        counts.append(-(-counts[-1] // (1 << FAN_BITS)))
    levels = len(counts) - 1
    assert levels < MAX_LEVELS
    offsets = [0] + [first_node + sum(counts[1:level]) for level in range(1, MAX_LEVELS)]
    return [levels] + counts + [0] * (MAX_LEVELS - len(counts)) + offsets, max(1, sum(counts[1:]))


def _slab(size, taps):
    """The axis the two parts split: the slowest one longer than 1, as (stride, length,
    first slab of part 1, reach of the taps along it); None if every axis is 1 long."""
    w, h, d, t = (tuple(size) + (1,))[:4]
    for stride, length, offsets in ((w * h * d, t, taps.dt), (w * h, d, taps.dz), (w, h, taps.dy)):
        if length > 1:
            return stride, length, length // 2, reach(offsets, length)
    return None


def near_sides(size, taps):
    """Sides along x, y, z, w of the box of offsets the taps reach: 2 reach + 1, or the
    axis length where the taps wrap it."""
    lengths = (tuple(size) + (1,))[:4]
    return [n if r == n else 2 * r + 1 for n, r in
            ((n, reach(o, n)) for o, n in zip((taps.dx, taps.dy, taps.dz, taps.dt), lengths))]


def near_table(size, taps):
    """Tap weight by offset over that box (int32, x fastest; 0 where no tap)."""
    lengths = (tuple(size) + (1,))[:4]
    index = []
    for o, n in zip((taps.dx, taps.dy, taps.dz, taps.dt), lengths):
        r = reach(o, n)
        index.append(o if r == n else signed(o, n) + r)
    table = np.zeros(near_sides(size, taps)[::-1], dtype=np.int32)
    table[index[3], index[2], index[1], index[0]] = taps.weight
    return table.ravel()


def make_plan(size, taps):
    """int32 array the kernels read as `plan`: sizes, tree layouts, then the taps.

    The taps are reordered into runs: taps with the same (dy, dz, dt) and consecutive
    signed dx, which reach one contiguous row of voxels. Energies are integer sums, so
    the order of the taps changes no value. The two parts of rank_batches split the
    volume at a slab of the slowest axis (parts None where there is no such axis).
    Returns (plan, tree nodes, header length, part tree nodes or None).
    """
    w, h, d = size[:3]
    t = size[3] if len(size) > 3 else 1
    n = w * h * d * t
    whole, tree_nodes = _layout(n)
    slab = _slab(size, taps)
    split = slab[0] * slab[2] if slab else 0
    sx, sy, sz, st = signed(taps.dx, w), signed(taps.dy, h), signed(taps.dz, d), signed(taps.dt, t)
    order = np.lexsort((sx, sy, sz, st))
    sx, sy, sz, st = sx[order], sy[order], sz[order], st[order]
    dx, dy, dz, dt, weight = (a[order] for a in (taps.dx, taps.dy, taps.dz, taps.dt, taps.weight))
    # A run starts where the row changes or dx skips a voxel.
    starts = np.flatnonzero(np.r_[True, (np.diff(sx) != 1) | (np.diff(sy) != 0)
                                  | (np.diff(sz) != 0) | (np.diff(st) != 0)])
    runs = np.r_[starts, taps.count]
    sides = near_sides(size, taps)
    header_length = 4 + len(whole) + 1 + 4 + 1 + 2 + 4 + 4
    body = [dx, dy, dz, dt, weight, sx + w * (sy + h * (sz + d * st)), sx, runs]
    parts_at = header_length + sum(len(b) for b in body)
    part0, nodes0 = _layout(split)
    part1, nodes1 = _layout(n - split, nodes0)
    header = [w, h, d, t] + whole + [taps.count] + [
        reach(taps.dx, w), reach(taps.dy, h), reach(taps.dz, d), reach(taps.dt, t),
        len(runs) - 1, parts_at if slab else 0, split] + list(slab or (1, 1, 0, 0)) + sides
    assert len(header) == header_length
    plan = np.concatenate([header] + body + [part0, part1]).astype(np.int32)
    return plan, tree_nodes, header_length, (nodes0 + nodes1 if slab else None)


def _group_size(dev):
    # A CPU runs a work-group as one loop on one core: one item has no barrier cost.
    # A GPU shares the splats and rescans among 64 items. Sizes 2-16 are never used:
    # PoCL 3.0 miscompiles the barrier loops there (tests cover 1 and 32-128).
    if dev.type & cl.device_type.CPU or dev.max_work_group_size < 32:
        return 1
    return 64 if dev.max_work_group_size >= 64 else 32


def void_and_cluster_ranks(size, sigma_xy=1.9, sigma_z=1.9, density=0.1, seed=0,
                           device=None, progress=None, group_size=None, taps=None,
                           sigma_w=None, axes=None, parallel=None):
    """Volume ranks 0..N-1 (int32, shape (D, H, W), or (T, D, H, W) for a 4-D size)
    and a dict of run facts. sigma_w and axes: the 4th axis's energy (taps.py).

    progress(phase, done, total) is called between kernel launches. taps: another
    energy (a taps.Taps within ENERGY_BUDGET) instead of the STBN Gaussians.
    parallel: True ranks on two cores with rank_batches where it can run (a CPU with
    two compute units), falling back to one core where that is slower (_rank_in_parts);
    False: one core for each phase, the two phases side by side; None: True from
    PARALLEL_MIN voxels on. The ranks are the same either way.
    """
    t_start = time.perf_counter()
    dev = find_device(device)
    ctx, queue = context_for(dev)
    lsize = group_size or _group_size(dev)
    n = int(np.prod(size))
    taps = energy_taps(size, sigma_xy, sigma_z, sigma_w, axes) if taps is None else taps
    plan, tree_nodes, header, part_nodes = make_plan(size, taps)
    can = (lsize == 1 and dev.type & cl.device_type.CPU and dev.max_compute_units >= 2
           and len(_allowed_cpus() or (0, 1)) >= 2
           and part_nodes is not None and int(np.prod(near_sides(size, taps))) <= NEAR_LIMIT)
    parallel = bool(can and (n >= PARALLEL_MIN if parallel is None else parallel))
    # The kernels read the plan's layout from these defines: nothing to keep in sync.
    k = kernels(ctx, "void_and_cluster",
                (("GROUP", lsize), ("FAN_BITS", FAN_BITS), ("OUT", f"{OUT:#x}U"),
                 ("MAX_LEVELS", MAX_LEVELS), ("PLAN_HEADER", header), ("HOLD", HOLD), ("CAP", CAP),
                 ("SET_SCORES", SET_SCORES), ("SET_ONES", SET_ONES), ("SET_ZEROS", SET_ZEROS)))
    k_field, k_scores, k_level = k["pattern_field"], k["make_scores"], k["build_level"]
    k_reorg = k["reorganise"]
    progress = progress or (lambda phase, done, total: None)

    ones = initial_pattern(n, density, seed)
    m = len(ones)

    buf = lambda a: buffer(ctx, hostbuf=a, read_only=True)  # noqa: E731
    plan_b = buf(plan)
    field_b = buffer(ctx, 4 * n)
    cl.enqueue_fill_buffer(queue, field_b, np.uint32(0), 0, 4 * n)
    tree_ones_b, tree_zeros_b = (buffer(ctx, 8 * tree_nodes) for _ in range(2))
    state = np.zeros(2, dtype=np.int32)
    state_b = buffer(ctx, hostbuf=state)
    scratch = cl.LocalMemory(8 * lsize)

    # Set-up: the field, then exact trees of its ones and zeros, a work-item per node.
    ones_list_b = buf(ones.astype(np.int32))
    k_field(queue, (1,), (1,), plan_b, ones_list_b, np.int32(m), field_b)
    for key_set, tree_b in ((SET_ONES, tree_ones_b), (SET_ZEROS, tree_zeros_b)):
        _build_tree(queue, k_level, plan, plan_b, field_b, key_set, tree_b)
    queue.finish()
    ones_list_b.release()
    del ones
    timings = {"setup": time.perf_counter() - t_start}

    # Phase 0: reorganise the start pattern (the host only polls the done flag). It runs
    # on one core: the first window in which _rank_in_parts looks for an idle CPU.
    t0 = time.perf_counter()
    idle = IdleCpus()
    idle.open()
    limit = reorganisation_limit(n)
    moves = 0
    while moves < limit:
        batch = min(STEPS_PER_LAUNCH // 4, limit - moves)
        k_reorg(queue, (lsize,), (lsize,), plan_b, field_b, tree_ones_b, tree_zeros_b,
                state_b, np.int32(batch), scratch)
        cl.enqueue_copy(queue, state, state_b)
        moves = int(state[1])
        # Its length is not known until it ends: total 0 (a counter) until then, not a
        # total that grows with every launch and keeps the bar at 100%.
        progress("reorganise", moves, moves if state[0] else 0)
        if state[0]:
            break
    idle.close()
    timings["reorganise"] = time.perf_counter() - t0

    # The rank phases' scores (the trees hold their keys already) and the start
    # pattern's bits. One rank buffer per queue: commands on two queues never write the
    # same buffer. The field is not needed after this: its buffer takes the cluster ranks.
    bits_b = buffer(ctx, n)
    ones_b, zeros_b = (buffer(ctx, 4 * n) for _ in range(2))
    k_scores(queue, (n,), None, field_b, bits_b, ones_b, zeros_b, np.int32(n))
    queue.finish()                  # before the second queue reads them
    ranks_ones_b, ranks_zeros_b = field_b, buffer(ctx, 4 * n)

    # Phase 1 strips clusters (ranks m-1 .. 0); phases 2-3 fill voids (ranks m .. N-1).
    t0 = time.perf_counter()
    switches = []
    parallel = parallel and _PARALLEL.acquire(blocking=False)
    if parallel:
        try:
            switches = _rank_in_parts(
                ctx, queue, k, plan, plan_b, size, taps, part_nodes, m, progress, timings, scratch, idle,
                ((ones_b, tree_ones_b, ranks_ones_b, m, m - 1, -1, "clusters"),
                 (zeros_b, tree_zeros_b, ranks_zeros_b, n - m, m, 1, "voids")))
        finally:
            _PARALLEL.release()
    else:
        _rank_on_one(ctx, queue, k["rank_steps"], lsize, plan_b, scratch, n, m, progress,
                     timings, ones_b, zeros_b, ranks_ones_b, ranks_zeros_b, tree_ones_b,
                     tree_zeros_b)
    timings["voids"] = time.perf_counter() - t0

    # Peak memory: these go before the ranks come back (a host-memory buffer's pages
    # go with its last reference, not with release()).
    for b in (ones_b, zeros_b, tree_ones_b, tree_zeros_b):
        b.release()
    del ones_b, zeros_b, tree_ones_b, tree_zeros_b, b
    ranks, start_pattern = np.empty(n, dtype=np.int32), np.empty(n, dtype=np.uint8)
    cl.enqueue_copy(queue, ranks, ranks_zeros_b)
    cl.enqueue_copy(queue, start_pattern, bits_b)
    ranks_zeros_b.release()
    del ranks_zeros_b, bits_b
    ranks_ones, _ = cl.enqueue_map_buffer(queue, ranks_ones_b, cl.map_flags.READ, 0, (n,), np.int32)
    np.copyto(ranks, ranks_ones, where=start_pattern.view(bool))
    del ranks_ones
    ranks_ones_b.release()
    del ranks_ones_b, field_b
    timings["total"] = time.perf_counter() - t_start
    facts = {"device": describe(dev), "work_group_size": lsize, "taps": taps.count,
             "parallel": parallel, "core_switches": switches,
             "reorganise_moves": moves, "initial_ones": m, "timings": timings}
    return ranks.reshape(tuple(size[::-1])), facts


def _build_tree(queue, k_level, plan, plan_b, keys_b, key_set, tree_b, layout=4, base=0):
    """Exact levels of the tree whose layout is at plan[layout] (the whole volume's by
    default), over key set key_set of keys_b from voxel base: a work-item per node."""
    for level in range(1, int(plan[layout]) + 1):
        k_level(queue, (int(plan[layout + 1 + level]),), None, plan_b, keys_b, np.int32(key_set),
                tree_b, np.int32(layout), np.uint32(base), np.int32(level))


def _rank_on_one(ctx, queue, k_rank, lsize, plan_b, scratch, n, m, progress, timings,
                 ones_b, zeros_b, ranks_ones_b, ranks_zeros_b, tree_ones_b, tree_zeros_b):
    """The rank phases with rank_steps. Phase 1 shares no written buffer with phases
    2-3, so it runs on a second queue beside them: on a CPU, on the second core."""
    def launch(q, scores_b, tree_b, ranks_b, rank0, step, steps):
        return k_rank(q, (lsize,), (lsize,), plan_b, scores_b, tree_b, ranks_b,
                      np.int32(rank0), np.int32(step), np.int32(steps), scratch)

    t0 = time.perf_counter()
    side = cl.CommandQueue(ctx)
    last_cluster = None
    for done in range(0, m, STEPS_PER_LAUNCH):
        last_cluster = launch(side, ones_b, tree_ones_b, ranks_ones_b, m - 1 - done, -1,
                              min(STEPS_PER_LAUNCH, m - done))
    side.flush()
    complete = cl.command_execution_status.COMPLETE
    done = 0
    while done < n - m:
        steps = min(STEPS_PER_LAUNCH, n - m - done)
        launch(queue, zeros_b, tree_zeros_b, ranks_zeros_b, m + done, 1, steps).wait()
        done += steps
        progress("voids", done, n - m)
        if "clusters" not in timings and last_cluster.command_execution_status == complete:
            timings["clusters"] = time.perf_counter() - t0
    side.finish()
    timings.setdefault("clusters", time.perf_counter() - t0)
    progress("clusters", m, m)


class IdleCpus:
    """Idle CPUs on average over the windows opened and closed so far (one-core time),
    from /proc/stat's jiffies (10 ms each) of the CPUs this process may run on (a
    container's or taskset's, not the host's): None until they hold MIN_TICKS, inf where
    /proc/stat cannot be read (a trial's timing alone decides there)."""
    MIN_TICKS = 5          # 50 ms of wall time

    def __init__(self):
        self.idle = self.total = 0
        self.at = None
        self.cpus = _allowed_cpus()
        self.readable = self._read() is not None

    def _read(self):
        """(idle jiffies summed over the allowed CPUs, their mean total jiffies)."""
        try:
            with open("/proc/stat") as f:
                rows = [line.split() for line in f if line[:3] == "cpu" and line[3:4].isdigit()]
            times = [[int(v) for v in row[1:9]] for row in rows
                     if self.cpus is None or int(row[0][3:]) in self.cpus]
            return sum(t[3] + t[4] for t in times), sum(map(sum, times)) / len(times)
        except (OSError, ValueError, IndexError, ZeroDivisionError):
            return None

    def open(self):
        self.at = self._read() if self.readable else None

    def close(self):
        now = self._read() if self.at is not None else None
        if now is not None:
            self.idle += now[0] - self.at[0]
            self.total += now[1] - self.at[1]
        self.at = None

    def clear(self):
        self.idle = self.total = 0

    def average(self):
        if not self.readable:
            return float("inf")
        return None if self.total < self.MIN_TICKS else self.idle / self.total


def _allowed_cpus():
    try:
        return os.sched_getaffinity(0)
    except (AttributeError, OSError):      # not Linux: every CPU
        return None


def _rank_in_parts(ctx, queue, k, plan, plan_b, size, taps, part_nodes, m, progress,
                   timings, scratch, idle, phases):
    """The rank phases one after the other, each on one core (rank_steps) or two
    (rank_batches' two work-groups), launch by launch; the ranks are the same either way.

    A phase starts on one core: the time per step of each one-core launch is the pace.
    Two cores get a trial launch of TRIAL_STEPS only where, over the one-core time
    before it, FREE_CPU CPUs were idle (on a busy machine that never happens, so it
    costs nothing), and are kept while each launch beats the pace by GAIN, the launches
    doubling up to BATCH_STEPS. The first slower one hands the phase back to one core
    for RETRY steps, doubled after each loss. Any tree built from the scores stays valid
    for the rest, since keys only grow, so a switch needs no rebuild. Returns the
    switches as [step, cores] (steps of both phases, in order)."""
    near_b = buffer(ctx, hostbuf=near_table(size, taps), read_only=True)
    lists_b = buffer(ctx, 2 * 2 * (2 + 3 * CAP) * 8)
    rounds_b = buffer(ctx, hostbuf=np.zeros(2, np.uint32))
    parts_at, split = int(plan[11 + 2 * MAX_LEVELS]), int(plan[12 + 2 * MAX_LEVELS])
    part_trees = []
    for scores_b, *_ in phases:
        tree_b = buffer(ctx, 8 * part_nodes)
        for part, base in enumerate((0, split)):
            _build_tree(queue, k["build_level"], plan, plan_b, scores_b, SET_SCORES, tree_b,
                        parts_at + part * (1 + 2 * MAX_LEVELS), base)
        part_trees.append(tree_b)
    t0 = time.perf_counter()
    switches, steps_before = [], 0
    for (scores_b, tree_b, ranks_b, total, rank0, step, phase), part_tree_b in zip(phases, part_trees):
        pace, two, wait, retry, done = None, False, 0, RETRY, 0   # pace: one core's s/step
        batch = TRIAL_STEPS
        while done < total:
            steps = min(batch if two else PACE_STEPS if pace is None else STEPS_PER_LAUNCH,
                        total - done)
            first = np.int32(rank0 + step * done)
            t = time.perf_counter()
            if two:
                k["rank_batches"](queue, (2,), (1,), plan_b, scores_b, part_tree_b, ranks_b, near_b,
                                  lists_b, rounds_b, first, np.int32(step), np.int32(steps)).wait()
                if (time.perf_counter() - t) / steps * GAIN <= pace:
                    batch = min(2 * batch, BATCH_STEPS)
                else:
                    two, wait, retry = False, retry, 2 * retry
                    idle.clear()
            else:
                idle.open()
                k["rank_steps"](queue, (1,), (1,), plan_b, scores_b, tree_b, ranks_b, first,
                                np.int32(step), np.int32(steps), scratch).wait()
                idle.close()
                pace, wait = (time.perf_counter() - t) / steps, wait - steps
                free = idle.average() if wait <= 0 else None
                if free is not None and free >= FREE_CPU:
                    two, batch = True, TRIAL_STEPS
                elif free is not None:
                    idle.clear()    # busy: look again over the next windows
            done += steps
            if two != bool(switches and switches[-1][1] == 2) and done < total:
                switches.append([steps_before + done, 2 if two else 1])
            progress(phase, done, total)
        if switches and switches[-1][1] == 2:       # the next phase starts on one core
            switches.append([steps_before + total, 1])
        steps_before += total
        timings.setdefault("clusters", time.perf_counter() - t0)
    return switches
