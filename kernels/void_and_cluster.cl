// Void and cluster with the STBN energy, on one OpenCL device.
//
// Every voxel has a 32-bit score (OUT or more for voxels out of the search); its key is
// (score << 32) | linear index. The search always wants the smallest key, so ties go
// to the lowest index for free:
//   ones  (tightest cluster): score = BIAS - energy   (most energy first)
//   zeros (largest void):     score = energy          (least energy first)
// Energies are integers (host-built taps), so adding and removing them is exact.
//
// Searches use a min-tree of keys with FAN children per node (levels 1..L, all
// in one buffer). During the rank phases scores only grow, so the tree is kept lazily:
// a node holds a lower bound of its subtree. The root's candidate is checked against
// its key; if stale, its path is rescanned and the search repeats. Only popped paths
// are ever rescanned, which keeps a step at a few hundred memory reads.
//
// The step kernels run as one work-group looping over many steps (no per-step launch
// or host round trip); the work-group's items share the splats and the rescans.
//
// `plan` (built by the host, make_plan) holds the geometry and the taps; L = MAX_LEVELS:
//   [0..2] W, H, D   [3] levels   [4..4+L) nodes per level (level 0 = voxels)
//   [4+L..4+2L) offset of each level in the tree buffer   [4+2L] tap count
//   [5+2L..8+2L) reach of the taps along x, y, z (points at least this far from every
//            edge need no wrap-around; the size itself where the kernel wraps)
//   [PLAN_HEADER..] dx[n], dy[n], dz[n], weight[n]   (offsets in [0, size))
//   then delta[n]: the linear-index step of each tap for such interior points
//
// The host defines at build time: GROUP (the work-group size, a power of two; with
// GROUP 1, as on CPUs, the barriers vanish and each step is plain serial code),
// FAN_BITS, OUT, MAX_LEVELS and PLAN_HEADER.
#if !defined(GROUP) || !defined(FAN_BITS) || !defined(OUT) || !defined(MAX_LEVELS) || !defined(PLAN_HEADER)
#error "void_and_cluster.cl is built by void_and_cluster.py, which defines its layout"
#endif
#if GROUP == 1
#define BARRIER(flags)
#else
#define BARRIER(flags) barrier(flags)
#endif

#define FAN (1 << FAN_BITS)
#define NONE 0xFFFFFFFFFFFFFFFFUL
// OUT, the score of a voxel out of the search, is above every real score (at most
// 2^31), and low enough that the taps it still receives (at most their total, about
// 2^30) cannot wrap it around. So the splats add without testing for it.
#define BIAS 0x80000000U

#define P_W (plan[0])
#define P_H (plan[1])
#define P_D (plan[2])
#define P_LEVELS (plan[3])
#define P_COUNT(l) (plan[4 + (l)])
#define P_OFFSET(l) (plan[4 + MAX_LEVELS + (l)])
#define P_TAPS (plan[4 + 2 * MAX_LEVELS])
#define P_REACH (plan + 5 + 2 * MAX_LEVELS)
#define P_DX (plan + PLAN_HEADER)
#define P_DY (plan + PLAN_HEADER + P_TAPS)
#define P_DZ (plan + PLAN_HEADER + 2 * P_TAPS)
#define P_WEIGHT (plan + PLAN_HEADER + 3 * P_TAPS)
#define P_DELTA (plan + PLAN_HEADER + 4 * P_TAPS)
#define P_INTERIOR(x, y, z) ((x) >= P_REACH[0] && (x) < P_W - P_REACH[0] && \
                             (y) >= P_REACH[1] && (y) < P_H - P_REACH[1] && \
                             (z) >= P_REACH[2] && (z) < P_D - P_REACH[2])

// Buffers never alias (restrict): the plan's fields and pointers stay in registers
// instead of being reloaded after every store to scores or trees.
typedef __global const int *restrict plan_t;

inline ulong pack(uint score, uint index) { return ((ulong)score << 32) | index; }
inline uint one_score(uchar bit, int e) { return bit ? BIAS - (uint)e : OUT; }
inline uint zero_score(uchar bit, int e) { return bit ? OUT : (uint)e; }

// Minimum of v over the work-group.
ulong group_min(ulong v, __local ulong *scratch)
{
#if GROUP == 1
    return v;
#else
    int lid = get_local_id(0);
    scratch[lid] = v;
    BARRIER(CLK_LOCAL_MEM_FENCE);
    for (int k = GROUP >> 1; k > 0; k >>= 1) {
        if (lid < k) scratch[lid] = min(scratch[lid], scratch[lid + k]);
        BARRIER(CLK_LOCAL_MEM_FENCE);
    }
    ulong r = scratch[0];
    BARRIER(CLK_LOCAL_MEM_FENCE);
    return r;
#endif
}

// Minimum over the children of `node` at `level` (>= 1), shared by the work-group.
ulong children_min(__global const uint *restrict scores,
                   __global const ulong *restrict tree, plan_t plan, int level, int node,
                   __local ulong *scratch)
{
    int first = node << FAN_BITS;
    int last = min(first + FAN, P_COUNT(level - 1));
    ulong m = NONE;
    if (level == 1) {
        for (int j = first + (int)get_local_id(0); j < last; j += GROUP)
            m = min(m, pack(scores[j], j));
    } else {
        __global const ulong *src = tree + P_OFFSET(level - 1);
        for (int j = first + (int)get_local_id(0); j < last; j += GROUP)
            m = min(m, src[j]);
    }
    return group_min(m, scratch);
}

// Index of the voxel with the smallest key; the caller guarantees one is not NONE. The loop's exit
// test sits at a uniform point so that every item meets every barrier.
uint pop_min(__global const uint *restrict scores, __global ulong *restrict tree,
             plan_t plan, __local ulong *scratch)
{
    int levels = P_LEVELS;
    // The top level (the scores themselves when levels == 0) is scanned whole.
    ulong top = children_min(scores, tree, plan, levels + 1, 0, scratch);
    int stale = pack(scores[(uint)top], (uint)top) != top;
    while (stale) {
        uint i = (uint)top;
        for (int level = 1; level <= levels; level++) {
            int node = i >> (FAN_BITS * level);
            ulong m = children_min(scores, tree, plan, level, node, scratch);
            if (get_local_id(0) == 0) tree[P_OFFSET(level) + node] = m;
            BARRIER(CLK_GLOBAL_MEM_FENCE);
        }
        top = children_min(scores, tree, plan, levels + 1, 0, scratch);
        stale = pack(scores[(uint)top], (uint)top) != top;
    }
    return (uint)top;
}

// Voxel that tap k of a point at (x, y, z) reaches (sign -1: walk it backwards).
inline int tap_voxel(plan_t plan, int k, int x, int y, int z, int sign)
{
    int w = P_W, h = P_H, d = P_D;
    x += sign * P_DX[k]; y += sign * P_DY[k]; z += sign * P_DZ[k];
    x += x >= w ? -w : (x < 0 ? w : 0);
    y += y >= h ? -h : (y < 0 ? h : 0);
    z += z >= d ? -d : (z < 0 ? d : 0);
    return (z * h + y) * w + x;
}

#define COORDS(p) int x = (p) % P_W, y = ((p) / P_W) % P_H, z = (p) / (P_W * P_H); \
                  int interior = P_INTERIOR(x, y, z)
// Voxel that tap k of point p reaches: one add away from the edges, else wrapped.
#define TAP(k, sign) (interior ? (int)(p) + (sign) * P_DELTA[k] : tap_voxel(plan, k, x, y, z, sign))

// Energy that the ones of `bits` put on every voxel (one work-item per voxel): tap k
// carries energy from p to p + offset, so q hears from q - offset.
__kernel void pattern_energy(plan_t plan, __global const uchar *restrict bits,
                             __global int *restrict energy)
{
    int p = get_global_id(0);
    if (p >= P_COUNT(0)) return;
    COORDS(p);
    int e = 0;
    for (int k = 0; k < P_TAPS; k++)
        if (bits[TAP(k, -1)]) e += P_WEIGHT[k];
    energy[p] = e;
}

__kernel void make_scores(__global const uchar *restrict bits,
                          __global const int *restrict energy,
                          __global uint *restrict ones, __global uint *restrict zeros,
                          int n)
{
    int q = get_global_id(0);
    if (q >= n) return;
    ones[q] = one_score(bits[q], energy[q]);
    zeros[q] = zero_score(bits[q], energy[q]);
}

// Exact tree level `level` (one work-item per node).
__kernel void build_level(plan_t plan, __global const uint *restrict scores,
                          __global ulong *restrict tree, int level)
{
    int node = get_global_id(0);
    if (node >= P_COUNT(level)) return;
    int first = node << FAN_BITS, last = min(first + FAN, P_COUNT(level - 1));
    ulong m = NONE;
    for (int j = first; j < last; j++)
        m = min(m, level == 1 ? pack(scores[j], j) : tree[P_OFFSET(level - 1) + j]);
    tree[P_OFFSET(level) + node] = m;
}

// Lower the bounds on the path of voxel q to cover its new key k.
inline void lower_path(__global ulong *restrict tree, plan_t plan, uint q, ulong k)
{
    for (int level = 1; level <= P_LEVELS; level++) {
        __global ulong *node = tree + P_OFFSET(level) + (q >> (FAN_BITS * level));
        if (k >= *node) break;
        *node = k;
    }
}

// Flip voxel p between one and zero, keeping energies, both key sets and both trees
// valid. Keys may fall here, so one work-item does it (bounds are lowered in place).
void toggle(plan_t plan, uint p, __global uchar *restrict bits,
            __global int *restrict energy,
            __global uint *restrict ones, __global uint *restrict zeros,
            __global ulong *restrict tree_ones, __global ulong *restrict tree_zeros)
{
    uchar bit = !bits[p];
    int sign = bit ? 1 : -1;
    bits[p] = bit;
    COORDS(p);
    for (int k = 0; k < P_TAPS; k++) {
        uint q = TAP(k, 1);
        int e = energy[q] + sign * P_WEIGHT[k];
        energy[q] = e;
        uint s1 = one_score(bits[q], e), s0 = zero_score(bits[q], e);
        ones[q] = s1;  lower_path(tree_ones, plan, q, pack(s1, q));
        zeros[q] = s0; lower_path(tree_zeros, plan, q, pack(s0, q));
    }
}

// Phase 0: move the tightest cluster to the largest void, up to `iterations` times or
// until they coincide. state[0] = 1 once converged, state[1] counts iterations.
__kernel void reorganise(plan_t plan, __global uchar *restrict bits,
                         __global int *restrict energy, __global uint *restrict ones,
                         __global uint *restrict zeros, __global ulong *restrict tree_ones,
                         __global ulong *restrict tree_zeros, __global int *restrict state,
                         int iterations, __local ulong *scratch)
{
    int lead = get_local_id(0) == 0;
    int converged = state[0];
    for (int it = 0; it < iterations && !converged; it++) {
        uint c = pop_min(ones, tree_ones, plan, scratch);
        if (lead) toggle(plan, c, bits, energy, ones, zeros, tree_ones, tree_zeros);
        BARRIER(CLK_GLOBAL_MEM_FENCE);
        uint v = pop_min(zeros, tree_zeros, plan, scratch);
        if (lead) {
            toggle(plan, v, bits, energy, ones, zeros, tree_ones, tree_zeros);
            state[0] = v == c;
            state[1] += 1;
        }
        BARRIER(CLK_GLOBAL_MEM_FENCE);
        converged = state[0];
    }
}

// Phases 1-3: `steps` times, take the smallest key, give its voxel the next rank and
// add the taps to the scores of its neighbours. Removing a one lowers energy (raises
// BIAS - energy); adding a one raises energy: either way the scores grow by the tap.
__kernel void rank_steps(plan_t plan, __global uint *restrict scores,
                         __global ulong *restrict tree, __global int *restrict ranks,
                         int rank0, int rank_step, int steps,
                         __local ulong *scratch)
{
    int lid = get_local_id(0);
    for (int s = 0; s < steps; s++) {
        uint p = pop_min(scores, tree, plan, scratch);
        if (lid == 0) { ranks[p] = rank0 + s * rank_step; scores[p] = OUT; }
        BARRIER(CLK_GLOBAL_MEM_FENCE);
        COORDS(p);
        for (int k0 = 0; k0 < P_TAPS; k0 += GROUP) {
            int k = k0 + lid;
            if (k < P_TAPS) {
                int q = TAP(k, 1);
                scores[q] += P_WEIGHT[k];     // OUT scores grow too, see OUT
            }
        }
        BARRIER(CLK_GLOBAL_MEM_FENCE);
    }
}
