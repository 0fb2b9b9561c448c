"""Host loop of the parallel swap optimiser (kernels in swap_optimizer.cl).

swap_optimizer_reference.py is the specification: for the same start and seed, the
same steps accept the same swaps on every OpenCL device and thread count. The host
only launches steps and reads a counter every CHECK_EVERY steps (to stop early, to
keep a time budget and to report progress).
"""
import time

import numpy as np
import pyopencl as cl

from stbn.kernels.device import context_for, describe, find_device, program
from stbn.kernels.swap_optimizer_reference import (
    CHECK_EVERY, INDEX_BITS, NONE, exact_sum, rank_order, step_key)
from stbn.kernels.taps import interior_steps
from stbn.rng import COUNTER_STEP

STOP_SHARE = 1e-4         # stop when a window accepts at most this share of voxels
# Candidates per work-group on a CPU, in-process A/B runs of the same steps: 128x128x64
# unitvec3 (640 steps) 8.7 s at 1, 8.8 s at 16, 10.2 s with PoCL's choice; a 64x64x32
# filter loss (833 taps, 256 steps) 6.5 s at 1, 7.0 s at 16, 6.8 s with PoCL's choice.
# The swaps are the same whatever the grouping.
CPU_GROUP = 1


def _checkpoint_steps(limit):
    """Steps after which the energy (and, when asked, the figures) are recorded."""
    marks, s = {0}, CHECK_EVERY
    while s < limit:
        marks.add(s)
        s *= 2
    return marks


class SwapOptimizer:
    """Device state of one optimisation: values, sample ids, candidates and claims."""

    def __init__(self, problem, fixed, ids, device=None):
        self.problem = problem
        self.dev = find_device(device)
        self.ctx, self.queue = context_for(self.dev)
        defines = (("C", problem.components), ("K", problem.partners), ("R", problem.radius),
                   ("L1", int(problem.metric == "l1")), ("SHIFT", problem.shift),
                   ("NONE", f"{NONE:#x}U"), ("INDEX_BITS", INDEX_BITS),
                   ("GOLDEN", f"{COUNTER_STEP:#x}UL"), ("STRATA", int(problem.strata)))
        # Each voxel's local energy kept up to date by the steps (CACHE in swap_optimizer.cl,
        # propose 0.66x the CPU time, 64x64x32 unitvec3): where accept checks every tap and
        # the device has 64-bit atomics.
        self.cached = (problem.check is None
                       and "cl_khr_int64_base_atomics" in self.dev.extensions.split())
        if not self.cached:
            defines += (("CHECK", len(problem.weight) if problem.check is None else problem.check),)
        if problem.linear_top is not None:
            defines += (("LINEAR_TOP", problem.linear_top),)
        if problem.ranked:
            defines += (("RANKED", problem.ranked),)
        fixed = np.asarray(fixed)
        fits = fixed.size == 0 or (fixed.min() >= -2**15 and fixed.max() < 2**15)
        self.val_dtype = np.int16 if fits else np.int32
        # Three components stored as four (the fourth 0): one aligned load a voxel
        self.stride = 4 if problem.components == 3 else problem.components
        defines += (("VAL", "short" if fits else "int"), ("CS", self.stride))
        # Kernel objects of its own: their arguments are this optimiser's buffers, and two
        # optimisers of one problem may be alive at once.
        prg = program(self.ctx, "swap_optimizer", defines)
        k = {name: cl.Kernel(prg, name) for name in ("local_energy", "propose", "claim", "accept")}
        self.k_energy, self.k_propose = k["local_energy"], k["propose"]
        self.k_claim, self.k_accept = k["claim"], k["accept"]

        p, n, m = problem, problem.n, problem.proposers
        w, h, d = p.size
        geom = np.concatenate([[w, h, d, len(p.weight)], p.dx, p.dy, p.dz, p.weight,
                               *interior_steps((w, h, d), (p.dx, p.dy, p.dz))]).astype(np.int32)
        mf = cl.mem_flags
        rw = mf.READ_WRITE | mf.COPY_HOST_PTR
        const = lambda a: cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR,  # noqa: E731
                                    hostbuf=np.ascontiguousarray(a))
        self.geom_b, self.table_b = const(geom), const(p.table)
        stored = np.zeros((n, self.stride), dtype=self.val_dtype)
        stored[:, :p.components] = fixed.reshape(n, p.components)
        self.vals_b = cl.Buffer(self.ctx, rw, hostbuf=stored)
        self.ids_b = cl.Buffer(self.ctx, rw, hostbuf=np.ascontiguousarray(ids, dtype=np.int32))
        if problem.ranked:         # each frame's voxels by rank (ids) and their places there
            order, slot = rank_order(problem, ids)
            self.order_b = cl.Buffer(self.ctx, rw, hostbuf=order)
            self.slot_b = cl.Buffer(self.ctx, rw, hostbuf=slot)
        else:                      # not read
            self.order_b = self.slot_b = self.ids_b
        self.cand_p_b = cl.Buffer(self.ctx, mf.READ_WRITE, 4 * m)
        self.cand_q_b = cl.Buffer(self.ctx, mf.READ_WRITE, 4 * m)
        self.cand_key_b = cl.Buffer(self.ctx, rw, hostbuf=np.full(m, NONE, dtype=np.uint32))
        self.claim_b = cl.Buffer(self.ctx, rw, hostbuf=np.full(n, NONE, dtype=np.uint32))
        self.stats = np.zeros(1, dtype=np.uint32)      # accepted swaps
        self.stats_b = cl.Buffer(self.ctx, rw, hostbuf=self.stats)
        self.energy_b = cl.Buffer(self.ctx, mf.READ_WRITE, 8 * n)
        cand = (self.cand_p_b, self.cand_q_b, self.cand_key_b)
        self.k_propose.set_args(self.geom_b, self.vals_b, self.table_b, self.energy_b, *cand,
                                self.claim_b, np.uint64(0), np.int32(m), self.order_b, self.slot_b)
        self.k_claim.set_args(*cand, self.claim_b, np.int32(m))
        self.k_accept.set_args(self.geom_b, self.vals_b, self.ids_b, *cand, self.claim_b,
                               self.stats_b, self.table_b, self.energy_b, np.int32(m),
                               self.order_b, self.slot_b)
        self.k_energy.set_args(self.geom_b, self.vals_b, self.table_b, self.energy_b)
        # On a CPU, work-groups of CPU_GROUP candidates: with the global size alone PoCL made
        # a few large groups, and one core waited out the other's last one. Items past m
        # return at once, so the global size may be rounded up.
        group = CPU_GROUP if self.dev.type & cl.device_type.CPU else None
        self.local_m = (group,) if group else None
        self.global_m = (-(-m // group) * group if group else m,)
        # PoCL compiles a kernel at its first launch: do that now, as a no-op (m = 0),
        # so that it is not counted as optimisation time. local_energy: the cache needs every
        # voxel's; otherwise one voxel compiles it (all of them cost as much as 6 steps,
        # 128x128x64, 832 taps: 2.3 s of CPU).
        for kernel, m_arg in ((self.k_propose, 9), (self.k_claim, 4), (self.k_accept, 10)):
            kernel.set_arg(m_arg, np.int32(0))
            cl.enqueue_nd_range_kernel(self.queue, kernel, self.global_m, self.local_m)
            kernel.set_arg(m_arg, np.int32(m))
        cl.enqueue_nd_range_kernel(self.queue, self.k_energy, (n if self.cached else 1,), None)

    def step(self, seed, index):
        """Enqueue one step (no wait)."""
        self.k_propose.set_arg(8, np.uint64(step_key(seed, index)))
        for k in (self.k_propose, self.k_claim, self.k_accept):
            cl.enqueue_nd_range_kernel(self.queue, k, self.global_m, self.local_m)

    def swaps(self):
        cl.enqueue_copy(self.queue, self.stats, self.stats_b)
        return int(self.stats[0])

    def local_energy(self):
        """int64 per voxel: the sum over its taps (the steps keep it where cached)."""
        local = np.empty(self.problem.n, dtype=np.int64)
        if not self.cached:
            cl.enqueue_nd_range_kernel(self.queue, self.k_energy, (self.problem.n,), None)
        cl.enqueue_copy(self.queue, local, self.energy_b)
        return local

    def energy(self):
        return exact_sum(self.local_energy()) // 2

    def state(self):
        fixed = np.empty((self.problem.n, self.stride), dtype=self.val_dtype)
        ids = np.empty(self.problem.n, dtype=np.int32)
        cl.enqueue_copy(self.queue, fixed, self.vals_b)
        cl.enqueue_copy(self.queue, ids, self.ids_b)
        return fixed[:, :self.problem.components].astype(np.int32), ids


def start_energy(problem, fixed, device=None):
    """The problem's exact energy (an int) of the values `fixed`."""
    opt = SwapOptimizer(problem, fixed, np.arange(problem.n, dtype=np.int32), device)
    return opt.energy()


def optimise(problem, fixed, ids, seed, iterations, time_budget=0.0, device=None,
             progress=None, figures=None):
    """Run up to `iterations` steps; returns (fixed, ids, facts).

    Stops early when a window of CHECK_EVERY steps accepts at most STOP_SHARE of the
    voxels, or (time_budget > 0) before the steps would pass that many seconds of
    optimisation (timed per step as the last batch; the first step runs alone to time
    it): the only case where the result depends on the machine's speed.
    Windows always end at multiples of CHECK_EVERY, so a budget that does not bind
    gives the same result as none. figures(ids), when given, adds quality figures to
    each checkpoint (its time is not counted).
    """
    progress = progress or (lambda phase, done, total: None)
    t_setup = time.perf_counter()
    opt = SwapOptimizer(problem, fixed, ids, device)
    opt.queue.finish()
    setup = time.perf_counter() - t_setup
    marks = _checkpoint_steps(iterations)
    stop_at = max(1, int(STOP_SHARE * problem.n))
    checkpoints, elapsed, cpu, done, swaps, window_start = [], 0.0, 0.0, 0, 0, 0
    reason = "iterations"

    def record():     # cpu_seconds: this process's CPU time over all threads (noisy hosts)
        entry = {"seconds": round(elapsed, 4), "cpu_seconds": round(cpu, 4), "steps": done,
                 "swaps": swaps, "energy": problem.normalised(opt.energy())}
        if figures is not None:
            entry.update(figures(opt.state()[1]))
        checkpoints.append(entry)

    record()
    per_step = None                  # seconds, from the last batch
    while done < iterations:
        batch = min(CHECK_EVERY - done % CHECK_EVERY, iterations - done)
        if time_budget:
            left = time_budget - elapsed
            batch = min(batch, 1 if per_step is None else int(left / per_step))
            if batch <= 0:
                reason = "time_budget"
                break
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(done, done + batch):
            opt.step(seed, i)
        done += batch
        swaps = opt.swaps()          # blocks until the batch is done
        per_step = (time.perf_counter() - t0) / batch
        elapsed += per_step * batch
        cpu += time.process_time() - c0
        progress("optimise", done, iterations)
        if done in marks:
            record()
        if done % CHECK_EVERY == 0:
            window, window_start = swaps - window_start, swaps
            if window <= stop_at:
                reason = "converged"
                break
        if time_budget and elapsed >= time_budget:
            reason = "time_budget"
            break
    if checkpoints[-1]["steps"] != done:
        record()
    fixed, ids = opt.state()
    facts = {"device": describe(opt.dev), "steps": done, "swaps": swaps, "stopped": reason,
             "proposers_per_step": problem.proposers, "partners": problem.partners,
             "taps": len(problem.weight), "energy": checkpoints[-1]["energy"],
             "checkpoints": checkpoints,
             "timings": {"setup": setup, "optimise": elapsed}}
    return fixed, ids, facts
