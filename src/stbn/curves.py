"""Curve-inversion start of the vector swap optimiser (after the STBN talk's "Vector
Blue Noise Through Curve Inversion").

The talk gives the value of curve rank r to the pixel of a scalar STBN mask's slice
rank r, where a 1-D curve through value space ranks the frame's drawn values so that
nearby ranks hold nearby values. Here a kind whose values have k parameters (k = 1:
scalars and circle angles, 2: directions, d: vector --dim d) takes k independent
scalar masks: pixel p's target is the point (rank_1, .., rank_k) / n in [0, 1]^k,
targets and drawn values are both ranked along a Hilbert curve of that square, and
equal curve ranks are paired (a cheap, local transport of the targets onto the drawn
set). For k = 1 this is exactly the talk's curve inversion; for k > 1 every
component follows its own blue-noise mask instead of one folded curve, which keeps
the start far bluer over time. Keys are integers or exactly rounded arithmetic (no
transcendental functions) and ties fall back to the index, so the start is the same
on every platform.
"""
import numpy as np

KEY_BITS = 60               # bits of a Hilbert key (all dimensions together)


def hilbert_keys(coords, bits):
    """Hilbert curve index of integer points (n, d) with coordinates in [0, 2^bits)
    (Skilling's transpose algorithm, vectorised over the points)."""
    x = [np.asarray(coords[:, i], dtype=np.int64).copy() for i in range(coords.shape[1])]
    d = len(x)
    q = 1 << (bits - 1)
    while q > 1:                         # undo the excess work of the Gray code
        p = q - 1
        for i in range(d):
            high = (x[i] & q) != 0
            t = np.where(high, 0, (x[0] ^ x[i]) & p)
            x[0] = np.where(high, x[0] ^ p, x[0] ^ t)
            if i:
                x[i] = x[i] ^ t
        q >>= 1
    for i in range(1, d):                # Gray encode
        x[i] = x[i] ^ x[i - 1]
    t = np.zeros_like(x[0])
    q = 1 << (bits - 1)
    while q > 1:
        t = np.where((x[d - 1] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    x = [xi ^ t for xi in x]
    key = np.zeros_like(x[0])
    for b in range(bits - 1, -1, -1):    # interleave: the transposed index's bits
        for i in range(d):
            key = (key << 1) | ((x[i] >> b) & 1)
    return key


def _quantise(t, bits):
    """Points in [0, 1]^d as integers in [0, 2^bits)."""
    top = (1 << bits) - 1
    return np.clip(np.floor(t * (1 << bits)), 0, top).astype(np.int64)


def _square_keys(t):
    """Hilbert keys of points t (n, d) in [0, 1]^d."""
    d = t.shape[1]
    if d == 1:
        return t[:, 0]
    bits = KEY_BITS // d
    return hilbert_keys(_quantise(t, bits), bits)


def _diamond_angle(x, y):
    """A monotone stand-in for atan2(y, x) in [0, 4): exact arithmetic only."""
    s = np.abs(x) + np.abs(y)
    r = np.where(s > 0, y / np.where(s > 0, s, 1.0), 0.0)        # sin-like, in [-1, 1]
    return np.where(x >= 0, np.where(r >= 0, r, 4.0 + r), 2.0 - r)


def value_params(spec, values):
    """One frame's values (n, C) as points (n, k) of the kind's parameter square
    [0, 1]^k: the components (vector, unitvec --dim 1), the angle (circle), z and the
    angle around z (directions)."""
    kind = spec["kind"]
    if kind == "vector":
        return values if spec["range"] == "unit" else (values + 1.0) / 2.0
    if kind == "unitvec" and spec["dim"] == 1:
        return (values + 1.0) / 2.0
    if kind == "unitvec" and spec["dim"] == 2:
        return (_diamond_angle(values[:, 0], values[:, 1]) / 4.0)[:, None]
    # Directions: the inverse of the draw's area-preserving map in z (cosine: r^2 =
    # 1 - z^2), the angle around z (the diamond angle, monotone in the true angle).
    z = values[:, 2]
    t_z = {"hemisphere": 1.0 - z, "cosine": 1.0 - z * z}.get(kind, (1.0 - z) / 2.0)
    return np.stack([t_z, _diamond_angle(values[:, 0], values[:, 1]) / 4.0], axis=1)


def curve_start(spec, samples, masks):
    """Start ids (D, n): the sample each pixel starts with. samples: (D, n, C) drawn
    values; masks: k arrays (D, H, W) of each frame's pixel ranks 0..n-1 from
    independent scalar STBN masks."""
    d, n = samples.shape[:2]
    ranks = np.stack([m.reshape(d, n) for m in masks], axis=-1)      # (D, n, k)
    ids = np.empty((d, n), dtype=np.int64)
    for z in range(d):
        pixels = np.argsort(_square_keys((ranks[z] + 0.5) / n), kind="stable")
        drawn = np.argsort(_square_keys(value_params(spec, samples[z])), kind="stable")
        ids[z, pixels] = drawn
    return ids
