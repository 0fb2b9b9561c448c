"""The talk's baselines as mask kinds: white, bn2d and bn2d-golden.

All three give every frame an exact permutation of the ranks 0..H*W-1 (value =
rank / (H*W)), like STBN with ranks=slice: each frame has the same value set and a
flat histogram, so a comparison with STBN measures the arrangement only, not a
biased value set.

- white: each frame a random permutation (stbn.rng hashes, sorted), no structure in
  space or time.
- bn2d: each frame an independent 2-D void-and-cluster blue noise (the scalar engine
  at D = 1), its seed derived from the spec seed with stbn.rng.
- bn2d-golden: one 2-D blue noise; frame z adds z times the golden ratio, mod 1. The
  offset is rounded to the rank grid (round(z * phi * N) mod N, N = H*W), so each
  frame stays an exact permutation; the difference from the real-valued offset is
  below 1 / (2N).
"""
import numpy as np

from stbn.rng import STREAMS, random_bits

GOLDEN = (5 ** 0.5 - 1) / 2  # golden ratio mod 1 (0.618...)


def white_ranks(size, seed):
    """(D, H, W) int ranks: frame z is the order of H*W distinct hashes."""
    w, h, d = size
    frames = [np.argsort(np.argsort(random_bits(seed, STREAMS["white_order"] + z, w * h)))
              for z in range(d)]
    return np.stack(frames).reshape(d, h, w)


def blue_2d(size, sigma, density, seed, device=None, progress=None):
    """(H, W) ranks of a 2-D void-and-cluster blue noise."""
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    ranks, _ = void_and_cluster_ranks((size[0], size[1], 1), sigma, sigma, density, seed,
                                      device=device, progress=progress)
    return ranks[0]


def bn2d_ranks(size, sigma, density, seed, device=None, progress=None):
    """(D, H, W) ranks: an independent 2-D blue noise per frame."""
    d = size[2]
    seeds = [int(b >> np.uint64(1)) for b in random_bits(seed, STREAMS["bn2d_seeds"], d)]
    frames = []
    for z, s in enumerate(seeds):
        frames.append(blue_2d(size, sigma, density, s, device))
        if progress:
            progress("frames", z + 1, d)
    return np.stack(frames)


def golden_ranks(size, sigma, density, seed, device=None, progress=None):
    """(D, H, W) ranks: one 2-D blue noise, frame z shifted by z * phi mod 1."""
    w, h, d = size
    n = w * h
    base = blue_2d(size, sigma, density, seed, device, progress).astype(np.int64)
    offsets = [int(round(z * GOLDEN * n)) % n for z in range(d)]
    return np.stack([(base + o) % n for o in offsets])


def _result(spec, ranks, facts):
    w, h, _ = spec["size"]
    return {"values": ranks / float(w * h), "device": facts.pop("device", "host (NumPy)"),
            "timings": facts.pop("timings", {}), **facts}


def baseline_engine(spec, device=None, progress=None, **_):
    """Engine of the baseline kinds (stbn.kinds); no report figures: there
    is nothing optimised to report on."""
    import time
    t0 = time.perf_counter()
    kind, size, seed = spec["kind"], spec["size"], spec["seed"]
    if kind == "white":
        ranks, dev = white_ranks(size, seed), "host (NumPy)"
    else:
        from stbn.kernels.device import describe, find_device
        dev = describe(find_device(device))
        make = bn2d_ranks if kind == "bn2d" else golden_ranks
        ranks = make(size, spec["sigma_xy"], spec["density"], seed, device, progress)
    return _result(spec, ranks, {"device": dev, "baseline": kind,
                                 "timings": {"total": time.perf_counter() - t0}})
