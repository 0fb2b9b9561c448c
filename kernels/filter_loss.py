"""The loss of filter-adapted masks: integer taps and value tables for the swap
optimiser (swap_optimizer.cl; its NumPy reference is the specification), and the same
W as a void-and-cluster energy for the scalar start.

FAST's loss (Donnelly et al. 2024): every pair of voxels p != q adds W(p - q) K(v_p, v_q),
K = minus the value distance (|x - y| for scalars; the angle for unit vectors; L2 or
L1 for `vector`), W built from the filters' autocorrelations R (stbn.filters):
    product     W(dx, dy, dz) = Rx(dx) Ry(dy) Rz(dz)
    separate:w  W = w Rx(dx) Ry(dy) within a slice (dz = 0), (1 - w) Rz(dz) along a column.
For scalars this is exact: the integral over thresholds t of (1[x<t] - 1[y<t])^2 is
|x - y|, so minimising the loss minimises the mean over thresholds of the energy of the
filtered thresholded frames, the temporal error's variance in the periodic steady
state. Void and cluster with W as its energy minimises those binary energies greedily,
threshold by threshold: the start.

The optimiser minimises sum W * table[distance], so the table is top - distance (an
affine map of K: swaps within a frame keep the sum of the weights). Its integers make
every swap's change exact and the bytes device-independent. Weights are quantised on
the host from the Decimal autocorrelations: float64 products and divisions are
correctly rounded (IEEE 754), so the taps are the same everywhere.
"""
import math

import numpy as np

from stbn import filters
from stbn.kernels.taps import ENERGY_BUDGET, Taps, cached
from stbn.kernels.taps import energy_taps as stbn_taps
from stbn.kernels.swap_optimizer_reference import (
    INDEX_BITS, PROPOSER_SHARE, VALUE_SCALE, Problem, table_layout)

CUT = 1e-4               # spatial taps: where the autocorrelation is at least CUT of its
CUT_REACH = 8            # peak, if within CUT_REACH (gauss:1.3435: 17 x 17 px), and if
VOXEL_TAPS = 1 << 30     # voxels x taps stays within VOXEL_TAPS (void and cluster's cost:
REACH_XY = 3             # 4 s at 2^30); else tapered to REACH_XY (128x128x64: 833 taps)
REACH_Z = 8              # frames: the whole ring where it is at most 2 REACH_Z + 1 long,
                         # else tapered to REACH_Z (wider, 5 x 16: 3% error at 4x the time)
SPACE_SHARE = 0.1        # of a W that does not see space (energy_taps): 64x64x16 ema:0.1,
                         # start 0.94x plain STBN at 0.05, 0.94x at 0.15, 0.95x at 0.3
FRAME_WEIGHT = 1.3       # the start's energy: pairs within a frame, against W's. Greedy,
# void and cluster with W itself left the frames behind: its loss (W) was higher than at
# 1.3 (32x32x16 gauss:1.3435 + ema:0.1: error at the last frame 5.34e-3 -> 4.50e-3, mean
# of a second play 4.53e-3 -> 3.93e-3; 64x64x32: 2.55e-3 -> 2.59e-3 and 2.93e-3 ->
# 2.87e-3); at 1.6 the loss was higher again (64x64x32: 2.70e-3, 2.94e-3)
CHECK_TAPS = 64          # accepted swaps leave no claimed pixel on their largest taps
WEIGHT_ONE = 1 << 20     # the largest tap
TABLE_TOP = (1 << 16) - 1
PARTNERS = 4             # partners tried per proposer, within +-RADIUS pixels in x and
RADIUS = 10              # y: under EMA the error is mostly the low frequencies of each
# pixel's running mean, and far partners move values across them (cosine 64x64x32, 512
# steps: radius 3 / 6 / 10 / 20 left 0.81 / 0.78 / 0.76 / 0.76 of today's error at the
# same cost; 8 partners 0.75 at 1.6x; REACH_Z 15 0.77 at 1.8x; unitvec: a 3x slice worse)
RANKED = 4               # scalars: partners of rank +-1..2^(RANKED-1) in the frame instead
# (swap_optimizer.cl, partner). 32x32x16 gauss:1.3435 + ema:0.1 with the steady state's
# EMA weights, from 5.34e-3 (void and cluster), 256 steps: 5.23e-3 at log-uniform 1..8,
# 5.22e-3 at uniform 1..8, 5.24e-3 at log-uniform 1..64, 5.32e-3 within +-10 px.


def _axis(f, n, reach, cut=None):
    """float64 autocorrelation of filter f on a ring of n, as (offsets, values), values
    > 0. Where the ring is at most 2 reach + 1 long it is exact (positive
    semi-definite: it is an autocorrelation). Else, with `cut`, the offsets where it is
    at least cut of its peak, if those lie within reach (a Gaussian's autocorrelation
    left out below 1e-3 of its peak leaves W nearly positive semi-definite: 32x32x16,
    gauss:1.3435 + ema:0.1, start 5.34e-3 cut at 1e-3, 8.35e-3 cut at 0.1); else times
    the triangle 1 - d / (reach + 1) of the ring distance d, which is positive definite,
    so the product stays positive semi-definite (taper to 3 px: 5.89e-3)."""
    r = np.array([float(v) for v in f.autocorrelation(n)])
    d = np.arange(n)
    ring = np.minimum(d, n - d)
    if n > 2 * reach + 1:
        kept = r >= cut * r.max() if cut else np.zeros(n, dtype=bool)
        if kept.any() and ring[kept].max() <= reach:
            r = np.where(kept, r, 0.0)
        else:
            r = r * np.maximum(0.0, 1 - ring / (reach + 1))
    (off,) = np.nonzero(r > 0)
    return off, r[off]


@cached
def _weights(size, filter_xy, filter_z, combine, cut=True):
    """float64 W as (dx, dy, dz, weight) with weight > 0, the voxel itself included.

    Each axis's autocorrelation is exact on a short ring, cut (spatial axes, CUT) or
    tapered by a triangle (REACH_XY, REACH_Z; see _axis)."""
    w, h, d = size
    fxy, fz = filters.parse_xy(filter_xy), filters.parse_z(filter_z)
    mode, share = filters.parse_combine(combine)
    oz, rz = _axis(fz, d, REACH_Z)
    (ox, rx), (oy, ry) = _axis(fxy, w, CUT_REACH, CUT), _axis(fxy, h, CUT_REACH, CUT)
    # Vector kinds (cut False) pay for every tap in each of their thousands of swap
    # steps: they keep the 3-px taper (cosine 64x64x32: 833 taps, not 4913).
    if not cut or w * h * d * len(ox) * len(oy) * (len(oz) if mode == "product" else 1) > VOXEL_TAPS:
        (ox, rx), (oy, ry) = _axis(fxy, w, REACH_XY), _axis(fxy, h, REACH_XY)
    py, px = (a.ravel() for a in np.meshgrid(oy, ox, indexing="ij"))
    pv = np.outer(ry, rx).ravel()
    if mode == "product":
        dz = np.repeat(oz, len(pv))
        dy, dx = np.tile(py, len(oz)), np.tile(px, len(oz))
        weight = np.outer(rz, pv).ravel()
    else:       # the voxel itself: both terms (it never changes a swap)
        column = oz != 0
        zero = np.zeros(int(column.sum()), dtype=np.int64)
        dx, dy = np.concatenate([px, zero]), np.concatenate([py, zero])
        dz = np.concatenate([np.zeros(len(px), dtype=np.int64), oz[column]])
        weight = np.concatenate([share * pv, (1 - share) * rz[column]])
    live = weight > 0
    return dx[live], dy[live], dz[live], weight[live]


def _quantised(dx, dy, dz, weight, scale):
    """int32 (dx, dy, dz, weight) of rint(weight * scale) > 0, largest first (ties by
    dz, dy, dx)."""
    q = np.rint(weight * scale).astype(np.int64)
    order = np.lexsort((dx, dy, dz, -q))
    order = order[q[order] > 0]
    return tuple(a[order].astype(np.int32) for a in (dx, dy, dz, q))


def loss_taps(size, filter_xy, filter_z, combine, cut=True):
    """(dx, dy, dz, weight) int32 arrays of W without the voxel itself (a swap never
    changes its pairs with itself), largest first, the largest WEIGHT_ONE.
    filter_xy, filter_z, combine: canonical spec texts; cut: see _weights."""
    dx, dy, dz, weight = _weights(size, filter_xy, filter_z, combine, cut)
    own = (dx == 0) & (dy == 0) & (dz == 0)
    dx, dy, dz, weight = dx[~own], dy[~own], dz[~own], weight[~own]
    if len(weight) == 0:
        return tuple(np.zeros(0, dtype=np.int32) for _ in range(4))
    return _quantised(dx, dy, dz, weight, WEIGHT_ONE / weight.max())


def energy_taps(size, filter_xy, filter_z, combine, sigma_xy=1.9):
    """W as void-and-cluster taps (taps.Taps, the voxel itself included, the total
    within taps.ENERGY_BUDGET): the start of scalar masks, whose energy is then the
    loss's binary energy at every threshold (void and cluster minimises it greedily).

    A W that weighs no two pixels of a frame (filter_xy none, separate:0) cannot tell a
    blue frame from a ramp, and void and cluster broke its spatial ties by index
    (64x64x16 ema:0.1: lf_xy 0.139, white noise 0.047): such a W gets STBN's spatial
    Gaussian (sigma_xy) as SPACE_SHARE of the energy, so the frames are blue. One that
    does weighs pairs within a frame FRAME_WEIGHT times more (see there)."""
    dx, dy, dz, weight = _weights(size, filter_xy, filter_z, combine)
    if ((dx != 0) | (dy != 0)).any():
        weight = np.where(dz == 0, FRAME_WEIGHT * weight, weight)
    else:
        t = stbn_taps(size, sigma_xy, sigma_xy)
        frame = (t.dz == 0) & (t.dt == 0)
        w, h = size[:2]
        dx, dy, dz = (np.concatenate([a, b[frame]]) for a, b in ((dx, t.dx), (dy, t.dy), (dz, t.dz)))
        weight = np.concatenate([(1 - SPACE_SHARE) * weight / weight.sum(),
                                 SPACE_SHARE * t.weight[frame] / t.weight[frame].sum()])
        cells, index = np.unique((dz * h + dy) * w + dx, return_inverse=True)   # merge repeats
        weight = np.bincount(index.ravel(), weight)
        dx, dy, dz = cells % w, (cells // w) % h, cells // (w * h)
    dx, dy, dz, q = _quantised(dx, dy, dz, weight, ENERGY_BUDGET / weight.sum())
    return Taps(dx=dx, dy=dy, dz=dz, weight=q)


def scalar_table(top):
    """(shift, table) for integer values 0..top: values are shifted right by `shift`
    to index a uint16 table of top' - |difference|."""
    shift = max(0, int(top).bit_length() - 16)
    t = int(top) >> shift
    return shift, (t - np.arange(t + 1)).astype(np.uint16)


def vector_table(components, metric, angle=False):
    """(shift, table) for fixed-point vectors (swap_optimizer_reference): TABLE_TOP
    (1 - distance / largest distance), indexed by the L1 distance, |difference| for
    one component, or the squared L2 distance >> shift. angle: for unit vectors, the
    distance is the angle 2 asin(L2 / 2): a random half-space through the origin
    separates two directions with probability angle / pi, so as for scalars the loss
    is the mean energy of the filtered binarized frames that the temporal error
    measures. Square roots are correctly rounded; like the STBN table's exp(), asin
    could differ in a last bit between platforms, which moves an entry only at an
    exact rounding tie."""
    shift, entries = table_layout(components, metric)
    i = np.arange(entries, dtype=np.float64)
    if components == 1 or metric == "l1":
        dist = i
    else:
        dist = np.sqrt(i * (1 << shift))
        if angle:
            dist = 2 * np.arcsin(np.minimum(1.0, dist / (2 * VALUE_SCALE)))
    return shift, np.rint(TABLE_TOP * (1 - dist / dist[-1])).astype(np.uint16)


class FilterProblem(Problem):
    """A swap optimiser problem whose energy is the filter loss (same reference step)."""

    def __init__(self, size, components, taps, table, shift=0, metric="l2", check=CHECK_TAPS,
                 ranked=0):
        self.size = tuple(size)
        self.n = size[0] * size[1] * size[2]
        self.components = components
        self.metric = metric
        self.exponent = None
        self.dx, self.dy, self.dz, self.weight = taps
        self.table, self.shift = table, shift
        self.proposers = max(1, math.ceil(PROPOSER_SHARE * self.n))
        self.check = min(check, len(self.weight))
        self.partners, self.radius = PARTNERS, RADIUS
        top = int(table[0]) if len(table) else 0
        linear = components == 1 and np.array_equal(table, top - np.arange(len(table)))
        self.linear_top = top if linear else None
        self.strata = True
        self.ranked = ranked
        assert self.proposers < (1 << INDEX_BITS)

    def normalised(self, total):
        """Mean over voxels of the weighted mean table value over its top: 1 - the
        weighted mean distance over the largest distance (lower is better)."""
        scale = self.n * float(self.table[0]) * float(self.weight.astype(np.int64).sum())
        return 2.0 * total / scale if scale else 0.0


def scalar_problem(spec, top):
    """The problem of a scalar spec whose values are the integers 0..top."""
    shift, table = scalar_table(top)
    taps = loss_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"])
    return FilterProblem(spec["size"], 1, taps, table, shift, "l1", ranked=RANKED)


def vector_problem(spec, components):
    """The problem of a vector spec (unit-vector kinds: the angle, see vector_table)."""
    unit = spec["kind"] != "vector"
    metric = "l2" if unit else spec["distance"]
    shift, table = vector_table(components, metric, angle=unit and components > 1)
    taps = loss_taps(spec["size"], spec["filter_xy"], spec["filter_z"], spec["combine"], cut=False)
    return FilterProblem(spec["size"], components, taps, table, shift, metric)

