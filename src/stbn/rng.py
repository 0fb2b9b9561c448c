"""Counter-based random numbers (SplitMix64), identical on every platform and NumPy.

Masks are identified by their parameter hash, so every random choice must be a pure
function of (seed, stream, index); NumPy's generators do not promise that across
versions.
"""
import numpy as np

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)
COUNTER_STEP = 0xD1B54A32D192ED03     # counter i is hashed as i * COUNTER_STEP + key
MAX_COUNT = 1 << 24                   # frames, steps: more than any spec allows (1e7 steps)

# Every random choice draws from its own streams: name -> (first stream, streams).
# Mask streams take the mask's seed; analysis streams take analysis.ANALYSIS_SEED. No
# two ranges of one family overlap (tests/test_house.py checks it).
MASK_STREAMS = {
    "pattern": (0, 1),                     # void and cluster: the start pattern
    "white_noise": (77, 1),                # analysis.white_noise, the unoptimised reference
    "frame_shift": (1 << 40, MAX_COUNT),   # + frame: lattice shift / jitter of a vector draw
    "start_order": (2 << 40, MAX_COUNT),   # + frame: which drawn sample a pixel starts with
    "swap_step": (3 << 40, MAX_COUNT),     # + step: proposers and partners of a swap step
    "mask_seeds": (4 << 40, 1),            # seeds of the curve start's extra scalar masks
    "white_order": (5 << 40, MAX_COUNT),   # + frame: order of the baseline white's ranks
    "bn2d_seeds": (6 << 40, 1),            # seeds of the baseline bn2d's per-frame masks
    "strata_ties": (7 << 40, 1),           # stratified: the tie order of the voxels
}
ANALYSIS_STREAMS = {
    "thresholds": (0, MAX_COUNT),          # + frame: threshold offsets of the temporal error
    "directions": (1 << 40, MAX_COUNT),    # normals of the vector half-spaces (+ 0: one
                                           # set for every frame; + frame before vc-3)
    "ao_rotation": (2 << 40, 1),           # evaluate: per-pixel rotation of the AO reference rays
    "white_points": (3 << 40, MAX_COUNT),  # + frame: white point sets beside `stbn points`
    "white_shuffle": (4 << 40, 1),         # analysis.white_like: the texel order
}
STREAMS = {name: first for table in (MASK_STREAMS, ANALYSIS_STREAMS)
           for name, (first, _) in table.items()}


def splitmix64(x):
    """SplitMix64 finaliser applied elementwise to a uint64 array (wrapping). In place
    on one copy and one scratch array: where memory touched for the first time is slow
    (this project's machine: 4M values 0.29 s against 0.38 s with a fresh array per
    operation), fewer new arrays; the same time where memory is reused."""
    z = np.array(x, dtype=np.uint64)      # a copy, also of a scalar (0-d)
    t = np.empty_like(z)
    with np.errstate(over="ignore"):
        z += np.uint64(0x9E3779B97F4A7C15)
        np.right_shift(z, np.uint64(30), out=t)
        z ^= t
        z *= np.uint64(0xBF58476D1CE4E5B9)
        np.right_shift(z, np.uint64(27), out=t)
        z ^= t
        z *= np.uint64(0x94D049BB133111EB)
        np.right_shift(z, np.uint64(31), out=t)
        z ^= t
    return z[()]                           # a scalar stays a scalar


def stream_key(seed, stream):
    """The hashed key of (seed, stream), as a Python int (kernels take it as an argument)."""
    return int(splitmix64(np.uint64((int(seed) * 0x100000001B3 + int(stream)) & 0xFFFFFFFFFFFFFFFF)))


def random_bits(seed, stream, n):
    """n uint64 values for (seed, stream): counter i hashed with a hashed key."""
    key = np.uint64(stream_key(seed, stream))
    with np.errstate(over="ignore"):
        return splitmix64(np.arange(n, dtype=np.uint64) * np.uint64(COUNTER_STEP) + key)


def uniform(seed, stream, n):
    """n float64 values in [0, 1) from the top 53 bits."""
    return (random_bits(seed, stream, n) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def random_subset(seed, stream, n, m):
    """Indices of m distinct items of range(n), sorted: those with the m smallest hashes
    (SplitMix64 is a bijection, so hashes of distinct counters never tie)."""
    bits = random_bits(seed, stream, n)
    if m >= n:
        return np.arange(n)
    return np.sort(np.argpartition(bits, m - 1)[:m]) if m > 0 else np.arange(0)
