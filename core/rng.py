"""Counter-based random numbers (SplitMix64), identical on every platform and NumPy.

Masks are identified by their parameter hash, so every random choice must be a pure
function of (seed, stream, index); NumPy's generators do not promise that across
versions.
"""
import numpy as np

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def splitmix64(x):
    """SplitMix64 finaliser applied elementwise to a uint64 array (wrapping)."""
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def random_bits(seed, stream, n):
    """n uint64 values for (seed, stream): counter i hashed with a hashed key."""
    key = splitmix64(np.uint64((int(seed) * 0x100000001B3 + int(stream)) & 0xFFFFFFFFFFFFFFFF))
    with np.errstate(over="ignore"):
        return splitmix64(np.arange(n, dtype=np.uint64) * np.uint64(0xD1B54A32D192ED03) + key)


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
