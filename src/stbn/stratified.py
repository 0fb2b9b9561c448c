"""Blue over space, stratified over time (scalar, --time stratified).

Every pixel's D values fall one in each of the D strata [k/D, (k+1)/D), and every
frame is an exact permutation of the ranks 0..H*W-1 that is blue over space.

Construction: a 2-D void-and-cluster mask B (ranks 0..H*W-1, sigma_xy) and a 1-D one
P along time (ranks 0..D-1, sigma_z), both from the exact engine. Frame z is B shifted
cyclically in value by P[z] strata:

    rank(p, z) = (B[p] + P[z] * H*W/D) mod H*W

A cyclic shift of a permutation is a permutation (every frame exact); pixel p's stratum
at frame z is (floor(B[p] D / HW) + P[z]) mod D, a permutation of the strata over z
because P is one (the stratification). A frame's threshold sets are one or two value
bands of B, which stay blue; each pixel's sequence is P shifted in value, which stays
blue over time except where it wraps around. Needs D to divide H*W (equal strata).
"""
import numpy as np


def stratified_ranks(spec, device=None, progress=None):
    """Slice ranks (D, H, W) int32 of a stratified spec, and the run facts."""
    from stbn.kernels.void_and_cluster import void_and_cluster_ranks
    w, h, d = spec["size"]
    common = dict(density=spec["density"], seed=spec["seed"], device=device, progress=progress)
    plane, facts = void_and_cluster_ranks((w, h, 1), spec["sigma_xy"], spec["sigma_z"], **common)
    order, facts_z = void_and_cluster_ranks((1, 1, d), spec["sigma_xy"], spec["sigma_z"], **common)
    step = h * w // d
    ranks = (plane.reshape(1, h, w).astype(np.int64) + order.reshape(d, 1, 1) * step) % (h * w)
    facts["timings"] = {k: v + facts_z["timings"].get(k, 0.0) for k, v in facts["timings"].items()}
    facts["construction"] = "rank(p, z) = (B[p] + P[z] * H*W/D) mod H*W (stbn.stratified)"
    return ranks.astype(np.int32), facts


def strata(values):
    """Stratum floor(v * D) of every value of a (D, H, W) mask."""
    d = values.shape[0]
    return np.minimum(np.floor(np.asarray(values, dtype=np.float64) * d), d - 1).astype(np.int64)
