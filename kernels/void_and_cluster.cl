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
//   [0..3] W, H, D, T (T = 1: a 3-D mask)   [4] levels
//   [5..5+L) nodes per level (level 0 = voxels)
//   [5+L..5+2L) offset of each level in the tree buffer   [5+2L] tap count
//   [6+2L..10+2L) reach of the taps along x, y, z, w (points at least this far from
//            every edge need no wrap-around; the size itself where the kernel wraps)
//   [10+2L] R, the number of runs
//   [PLAN_HEADER..] dx[n], dy[n], dz[n], dt[n], weight[n]   (offsets in [0, size))
//   then delta[n]: the linear-index step of each tap for such interior points,
//   sdx[n]: dx as a signed offset, and run_start[R + 1]: the taps are sorted into R
//   runs, taps with one (dy, dz, dt) and consecutive sdx, which reach one row of voxels
// Voxel (x, y, z, w) has the linear index ((w * D + z) * H + y) * W + x.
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
#define P_T (plan[3])
#define P_LEVELS (plan[4])
#define P_COUNT(l) (plan[5 + (l)])
#define P_OFFSET(l) (plan[5 + MAX_LEVELS + (l)])
#define P_TAPS (plan[5 + 2 * MAX_LEVELS])
#define P_REACH (plan + 6 + 2 * MAX_LEVELS)
#define P_RUNS (plan[10 + 2 * MAX_LEVELS])
#define P_DX (plan + PLAN_HEADER)
#define P_DY (plan + PLAN_HEADER + P_TAPS)
#define P_DZ (plan + PLAN_HEADER + 2 * P_TAPS)
#define P_DT (plan + PLAN_HEADER + 3 * P_TAPS)
#define P_WEIGHT (plan + PLAN_HEADER + 4 * P_TAPS)
#define P_DELTA (plan + PLAN_HEADER + 5 * P_TAPS)
#define P_SDX (plan + PLAN_HEADER + 6 * P_TAPS)
#define P_RUN_START (plan + PLAN_HEADER + 7 * P_TAPS)
#define P_INTERIOR(x, y, z, t) ((x) >= P_REACH[0] && (x) < P_W - P_REACH[0] && \
                                (y) >= P_REACH[1] && (y) < P_H - P_REACH[1] && \
                                (z) >= P_REACH[2] && (z) < P_D - P_REACH[2] && \
                                (t) >= P_REACH[3] && (t) < P_T - P_REACH[3])

// Buffers never alias (restrict): the plan's fields and pointers stay in registers
// instead of being reloaded after every store to scores or trees.
typedef __global const int *restrict plan_t;

#define MIN(a, b) ((a) < (b) ? (a) : (b))   // min() on ulong is a call on PoCL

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
        if (lid < k) scratch[lid] = MIN(scratch[lid], scratch[lid + k]);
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
    int last = MIN(first + FAN, P_COUNT(level - 1));
    ulong m = NONE;
    if (level == 1) {
        for (int j = first + (int)get_local_id(0); j < last; j += GROUP)
            m = MIN(m, pack(scores[j], j));
    } else {
        __global const ulong *src = tree + P_OFFSET(level - 1);
        for (int j = first + (int)get_local_id(0); j < last; j += GROUP)
            m = MIN(m, src[j]);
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

#define COORDS(p) int x = (p) % P_W, y = ((p) / P_W) % P_H, z = ((p) / (P_W * P_H)) % P_D, \
                  t = (p) / (P_W * P_H * P_D); \
                  int interior = P_INTERIOR(x, y, z, t)
#define WRAP(v, n) ((v) >= (n) ? (v) - (n) : ((v) < 0 ? (v) + (n) : (v)))

// Run the body (...) with k = every tap of the runs first_run, first_run + run_step, ... and
// q = the voxel that tap k carries p's energy to (sign 1), or from (sign -1). A run
// is one row of voxels: away from the edges (or where its row does not wrap) the
// inner loop is a plain walk over consecutive addresses.
#define FOR_TAPS(p, sign, first_run, run_step, ...) do { \
    COORDS(p); \
    for (int r_ = (first_run); r_ < P_RUNS; r_ += (run_step)) { \
        int k0_ = P_RUN_START[r_], len_ = P_RUN_START[r_ + 1] - k0_, row_, x0_; \
        if (interior) { \
            row_ = 0; x0_ = (int)(p) + (sign) * P_DELTA[k0_]; \
        } else { \
            int y_ = y + (sign) * P_DY[k0_], z_ = z + (sign) * P_DZ[k0_], \
                t_ = t + (sign) * P_DT[k0_]; \
            row_ = ((WRAP(t_, P_T) * P_D + WRAP(z_, P_D)) * P_H + WRAP(y_, P_H)) * P_W; \
            x0_ = x + (sign) * P_SDX[k0_]; \
        } \
        int x1_ = x0_ + (sign) * (len_ - 1); \
        if (interior || (MIN(x0_, x1_) >= 0 && (x0_ < x1_ ? x1_ : x0_) < P_W)) { \
            for (int i_ = 0; i_ < len_; i_++) { \
                int k = k0_ + i_; uint q = row_ + x0_ + (sign) * i_; __VA_ARGS__; \
            } \
        } else { \
            for (int i_ = 0; i_ < len_; i_++) { \
                int k = k0_ + i_, x_ = x0_ + (sign) * i_; uint q = row_ + WRAP(x_, P_W); __VA_ARGS__; \
            } \
        } \
    } \
} while (0)

// Energy that the ones of the start pattern put on every voxel (energy zeroed first).
// One work-item adds them all: plain adds of whole rows beat per-tap atomics ~5x.
__kernel void pattern_energy(plan_t plan, __global const int *restrict ones, int m,
                             __global int *restrict energy)
{
    for (int i = 0; i < m; i++) {
        uint p = ones[i];
        FOR_TAPS(p, 1, 0, 1, energy[q] += P_WEIGHT[k]);
    }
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
    int first = node << FAN_BITS, last = MIN(first + FAN, P_COUNT(level - 1));
    ulong m = NONE;
    for (int j = first; j < last; j++)
        m = MIN(m, level == 1 ? pack(scores[j], j) : tree[P_OFFSET(level - 1) + j]);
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
// Only the keys of the set p joins fall: a new one raises the energy around it (the
// zeros' keys grow, the ones' keys fall), a removed one lowers it; p's own key in the
// set it leaves becomes OUT. Grown keys need no tree work (bounds may be low).
void toggle(plan_t plan, uint p, __global uchar *restrict bits,
            __global int *restrict energy,
            __global uint *restrict ones, __global uint *restrict zeros,
            __global ulong *restrict tree_ones, __global ulong *restrict tree_zeros)
{
    uchar bit = !bits[p];
    int sign = bit ? 1 : -1;
    __global ulong *restrict falling = bit ? tree_ones : tree_zeros;
    bits[p] = bit;
    FOR_TAPS(p, 1, 0, 1, {
        int e = energy[q] + sign * P_WEIGHT[k];
        energy[q] = e;
        uint s1 = one_score(bits[q], e), s0 = zero_score(bits[q], e);
        ones[q] = s1;
        zeros[q] = s0;
        lower_path(falling, plan, q, pack(bit ? s1 : s0, q));
    });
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
        // The items share the runs; OUT scores grow too, see OUT.
        FOR_TAPS(p, 1, lid, GROUP, scores[q] += P_WEIGHT[k]);
        BARRIER(CLK_GLOBAL_MEM_FENCE);
    }
}
