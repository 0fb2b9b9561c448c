"""The OpenCL void-and-cluster engine against its NumPy reference, and edge cases."""
import os
import pathlib

import numpy as np
import pyopencl as cl
import pytest

from stbn.kernels.taps import ENERGY_BUDGET, energy_taps
from stbn.kernels.void_and_cluster import void_and_cluster_ranks
from stbn.kernels.void_and_cluster_reference import void_and_cluster_ranks as reference_ranks

CASES = [
    # size, sigma_xy, sigma_z, density, seed
    ((1, 1, 1), 1.9, 1.9, 0.1, 0),
    ((2, 1, 1), 1.9, 1.9, 0.5, 0),
    ((1, 17, 1), 1.9, 1.9, 0.1, 0),
    ((17, 1, 5), 1.9, 1.9, 0.1, 3),
    ((13, 7, 3), 1.9, 1.9, 0.1, 1),     # primes, all axes shorter than the kernel
    ((16, 16, 1), 1.9, 1.9, 0.1, 0),    # D = 1: classic 2-D blue noise
    ((16, 16, 2), 1.9, 1.9, 0.1, 0),    # D = 2
    ((16, 16, 8), 1.9, 1.9, 0.1, 0),
    ((16, 16, 8), 1.5, 2.5, 0.25, 7),
    ((16, 16, 4), 0.2, 0.2, 0.1, 0),    # tiny sigma: all energies tie
    ((16, 16, 4), 40.0, 40.0, 0.1, 0),  # huge sigma: kernel folded many times
    ((11, 16, 8), 1.9, 1.9, 0.5, 2),
    pytest.param((40, 24, 16), 1.9, 1.9, 0.1, 5, marks=pytest.mark.slow),   # rows inside, rows cut by one edge, wrapped rows
]


def is_permutation(ranks):
    return np.array_equal(np.sort(ranks.ravel()), np.arange(ranks.size))


@pytest.mark.parametrize("size,sigma_xy,sigma_z,density,seed", CASES)
def test_opencl_matches_reference(size, sigma_xy, sigma_z, density, seed, device):
    got, facts = void_and_cluster_ranks(size, sigma_xy, sigma_z, density, seed, device=device)
    want = reference_ranks(size, sigma_xy, sigma_z, density, seed)
    assert got.shape == (size[2], size[1], size[0])
    assert is_permutation(got)
    np.testing.assert_array_equal(got, want)


# GPUs run the step loop with 64 items. (PoCL 3.0 miscompiles the barrier loops at 2-16
# items: wrong ranks or heap corruption, so the driver never uses those sizes.)
@pytest.mark.parametrize("group", [32, 64, 128])
def test_work_group_size_does_not_change_ranks(group, device):
    size = (16, 16, 8)
    got, facts = void_and_cluster_ranks(size, group_size=group, device=device)
    assert facts["work_group_size"] == group
    np.testing.assert_array_equal(got, reference_ranks(size))


def test_seed_changes_mask_and_same_seed_repeats():
    a, _ = void_and_cluster_ranks((24, 24, 4), seed=1)
    b, _ = void_and_cluster_ranks((24, 24, 4), seed=1)
    c, _ = void_and_cluster_ranks((24, 24, 4), seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


TWO_CORE_CASES = [
    # size, ranks kwargs: wrapped axes, D = 1, 1-pixel rows, tiny and huge sigma, 4-D, filter taps
    ((13, 7, 3), {}), ((16, 16, 1), {}), ((1, 17, 1), {}), ((17, 1, 5), {"seed": 3}),
    ((16, 16, 4), {"sigma_xy": 0.2, "sigma_z": 0.2}), ((16, 16, 4), {"sigma_xy": 40.0, "sigma_z": 40.0}),
    ((40, 24, 16), {"seed": 5, "density": 0.25}),
    ((8, 6, 3, 2), {"sigma_w": 1.9, "axes": "2x2"}), ((12, 10, 4, 5), {"sigma_w": 1.2, "axes": "2x1x1"}),
    ((13, 11, 4), {"seed": 3, "filter": ("binomial:5", "ema:0.3", "separate:0.6")}),
    ((5, 6, 7), {"seed": 3, "filter": ("gauss:64", "box:255", "product")}),
]


def _two_core_cpu(device):
    from stbn.kernels.device import find_device
    dev = find_device(device)
    if not (dev.type & cl.device_type.CPU and dev.max_compute_units >= 2):
        pytest.skip("two-core ranking needs a CPU device with two compute units")


def _cpus_seen(monkeypatch, free):
    """IdleCpus reports `free` idle CPUs whenever asked."""
    from stbn.kernels import void_and_cluster as vac
    monkeypatch.setattr(vac.IdleCpus, "average", lambda self: free)


@pytest.mark.parametrize("size,kwargs", TWO_CORE_CASES)
def test_two_core_ranks_match_reference(size, kwargs, device, monkeypatch):
    """Two cores from the second step of each phase on (an idle CPU seen, a pace of one
    step, every two-core launch on pace)."""
    from stbn.kernels import void_and_cluster as vac
    from stbn.kernels.filter_loss import energy_taps as filter_taps
    _two_core_cpu(device)
    _cpus_seen(monkeypatch, float("inf"))
    monkeypatch.setattr(vac, "GAIN", 0.0)
    monkeypatch.setattr(vac, "PACE_STEPS", 1)
    kwargs = dict(kwargs)
    if "filter" in kwargs:
        kwargs["taps"] = filter_taps(size, *kwargs.pop("filter"))
    got, facts = void_and_cluster_ranks(size, device=device, parallel=True, **kwargs)
    np.testing.assert_array_equal(got, reference_ranks(size, **kwargs))
    assert facts["parallel"] and facts["core_switches"][0] == [1, 2]


def _expected_switches(totals, pace, trial, launch, retry):
    """The documented rule where every two-core launch loses: one core for the pace,
    a trial, then one core for retry steps (doubling) before the next trial."""
    out, before = [], 0
    for total in totals:
        done, wait, two, r = 0, 0, False, retry
        while done < total:
            steps = min(trial if two else pace if done == 0 else launch, total - done)
            done += steps
            if two:
                two, wait, r = False, r, 2 * r
            else:
                wait -= steps
                two = wait <= 0
            if done < total and two != bool(out and out[-1][1] == 2):
                out.append([before + done, 2 if two else 1])
        if out and out[-1][1] == 2:
            out.append([before + total, 1])
        before += total
    return out


def test_two_core_phases_switch_with_the_same_ranks(device, monkeypatch):
    """Every two-core launch slower than the pace (GAIN inf): each goes back to one core,
    the next trial after RETRY steps, then twice as many; one- and two-core launches mix
    and the ranks are the reference's."""
    from stbn.kernels import void_and_cluster as vac
    _two_core_cpu(device)
    _cpus_seen(monkeypatch, float("inf"))
    for name, value in (("STEPS_PER_LAUNCH", 256), ("PACE_STEPS", 128), ("TRIAL_STEPS", 64),
                        ("RETRY", 512), ("GAIN", float("inf"))):
        monkeypatch.setattr(vac, name, value)
    size = (40, 24, 16)
    got, facts = void_and_cluster_ranks(size, seed=5, device=device, parallel=True)
    np.testing.assert_array_equal(got, reference_ranks(size, seed=5))
    m = facts["initial_ones"]
    want = _expected_switches((m, int(np.prod(size)) - m), 128, 64, 256, 512)
    assert facts["core_switches"] == want and len(want) > 6


def test_a_busy_machine_never_tries_two_cores(device, monkeypatch):
    """No idle CPU seen during one-core time: no trial, one core throughout."""
    _two_core_cpu(device)
    _cpus_seen(monkeypatch, 0.2)
    size = (40, 24, 16)
    got, facts = void_and_cluster_ranks(size, seed=5, device=device, parallel=True)
    np.testing.assert_array_equal(got, reference_ranks(size, seed=5))
    assert facts["parallel"] and facts["core_switches"] == []


def test_idle_cpus_where_proc_stat_cannot_be_read(monkeypatch):
    from stbn.kernels import void_and_cluster as vac
    idle = vac.IdleCpus()
    if idle.readable:               # a real window: no figure before MIN_TICKS jiffies
        idle.open()
        idle.close()
        assert idle.average() is None or 0 <= idle.average() <= os.cpu_count()
    monkeypatch.setattr(vac.IdleCpus, "_read", staticmethod(lambda: None))
    assert vac.IdleCpus().average() == float("inf")


@pytest.mark.slow
def test_two_cores_by_default_from_parallel_min_voxels(device, monkeypatch):
    from stbn.kernels import void_and_cluster as vac
    from stbn.kernels.device import find_device
    dev = find_device(device)
    two = bool(dev.type & cl.device_type.CPU and dev.max_compute_units >= 2)
    size = (40, 24, 16)
    for least, expected in ((15360, two), (15361, False)):
        monkeypatch.setattr(vac, "PARALLEL_MIN", least)
        got, facts = void_and_cluster_ranks(size, seed=5, device=device)
        assert facts["parallel"] == expected
        np.testing.assert_array_equal(got, reference_ranks(size, seed=5))


@pytest.mark.slow
@pytest.mark.parametrize("parallel", [False, True])
def test_host_memory_buffers_change_no_rank(parallel, device, monkeypatch):
    """On a CPU the large buffers are host memory with huge pages (device.buffer):
    every buffer that way, or none, gives the reference's ranks."""
    from stbn.kernels import device as devices
    size = (40, 24, 16)
    want = reference_ranks(size, seed=5)
    for threshold in (0, 1 << 62):
        monkeypatch.setattr(devices, "HUGE_MIN", threshold)
        got, _ = void_and_cluster_ranks(size, seed=5, device=device, parallel=parallel)
        np.testing.assert_array_equal(got, want)


def test_large_cpu_buffers_are_host_memory_with_huge_pages():
    from stbn.kernels import device as devices
    dev = devices.find_device("cpu")
    ctx, queue = devices.context_for(dev)
    size = 16 << 20
    buf = devices.buffer(ctx, size)
    assert buf.flags & cl.mem_flags.USE_HOST_PTR
    cl.enqueue_fill_buffer(queue, buf, np.uint8(7), 0, size).wait()
    assert (buf.hostbuf == 7).all()          # the kernels wrote the memory itself
    small = devices.buffer(ctx, hostbuf=np.arange(10, dtype=np.int32))
    assert not small.flags & cl.mem_flags.USE_HOST_PTR
    thp = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")
    if not thp.exists() or "[never]" in thp.read_text():
        pytest.skip("no transparent huge pages on this machine")
    assert _huge_kib(buf.hostbuf.ctypes.data) > 0     # its mapping has huge pages


def test_large_cpu_buffers_without_huge_pages(monkeypatch):
    """Where the kernel refuses the advice (no transparent huge pages: EINVAL, here an
    advice it does not know), the buffer is host memory with ordinary pages."""
    import mmap
    from stbn.kernels import device as devices
    if not hasattr(mmap, "MADV_HUGEPAGE"):
        pytest.skip("no madvise here")
    monkeypatch.setattr(mmap, "MADV_HUGEPAGE", 0x7FFF)
    ctx, queue = devices.context_for(devices.find_device("cpu"))
    buf = devices.buffer(ctx, hostbuf=np.arange(2 << 20, dtype=np.int32))
    assert buf.flags & cl.mem_flags.USE_HOST_PTR
    out = np.empty(2 << 20, dtype=np.int32)
    cl.enqueue_copy(queue, out, buf)
    np.testing.assert_array_equal(out, np.arange(2 << 20))


def _huge_kib(address):
    """AnonHugePages (KiB) of the mapping of this process that holds address."""
    inside = False
    for line in open("/proc/self/smaps"):
        head = line.split()[0]
        if "-" in head and not head.endswith(":"):
            lo, hi = (int(v, 16) for v in head.split("-"))
            inside = lo <= address < hi
        elif inside and head == "AnonHugePages:":
            return int(line.split()[1])
    return 0


@pytest.mark.parametrize("n,density,seed", [(1000003, 0.1, 0), (3 << 19, 0.5, 3), (1 << 20, 1e-6, 1),
                                             ((1 << 20) + 5, 0.999, 2)])
def test_chunked_start_pattern_is_the_random_subset(n, density, seed, monkeypatch):
    from stbn.kernels import void_and_cluster_reference as reference
    from stbn.rng import STREAMS, random_subset
    monkeypatch.setattr(reference, "PATTERN_CHUNK", 1 << 17)
    want = random_subset(seed, STREAMS["pattern"], n, max(1, int(density * n + 0.5)))
    np.testing.assert_array_equal(reference.initial_pattern(n, density, seed), want)


def test_prime_size_is_a_permutation():
    ranks, _ = void_and_cluster_ranks((127, 61, 7))
    assert is_permutation(ranks)


def test_progress_reaches_every_voxel():
    seen = {}
    void_and_cluster_ranks((20, 20, 4), progress=lambda phase, done, total: seen.__setitem__(phase, (done, total)))
    assert seen["clusters"][0] == seen["clusters"][1]
    assert seen["voids"][0] == seen["voids"][1]
    assert seen["clusters"][1] + seen["voids"][1] == 20 * 20 * 4


@pytest.mark.parametrize("size,sigma", [((64, 64, 16), 1.9), ((4, 4, 2), 1.9), ((3, 1, 1), 40.0),
                                        ((16, 16, 4), 0.2)])
def test_taps_fit_the_energy_budget(size, sigma):
    taps = energy_taps(size, sigma, sigma)
    assert taps.weight.min() > 0
    assert int(taps.weight.astype(np.int64).sum()) <= ENERGY_BUDGET + taps.count
    for offsets, axis in ((taps.dx, size[0]), (taps.dy, size[1]), (taps.dz, size[2])):
        assert offsets.min() >= 0 and offsets.max() < axis
    voxels = taps.dx + size[0] * (taps.dy + size[1] * taps.dz)
    assert len(np.unique(voxels)) == taps.count       # one tap per voxel


def test_taps_are_symmetric_and_centered():
    taps = energy_taps((32, 32, 16), 1.9, 1.9)
    table = {(int(x), int(y), int(z)): int(w) for x, y, z, w in zip(taps.dx, taps.dy, taps.dz, taps.weight)}
    assert max(table, key=table.get) == (0, 0, 0)
    for (x, y, z), w in table.items():
        assert table[((-x) % 32, (-y) % 32, (-z) % 16)] == w
