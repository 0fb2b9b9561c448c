// Void and cluster with the STBN energy, on one OpenCL device.
//
// Every voxel has a 32-bit score (OUT or more for voxels out of the search); its key is
// (score << 32) | linear index. The search always wants the smallest key, so ties go
// to the lowest index for free:
//   ones  (tightest cluster): score = BIAS - energy   (most energy first)
//   zeros (largest void):     score = energy          (least energy first)
// Energies are integers (host-built taps), so adding and removing them is exact.
// Phase 0 keeps one 32-bit word per voxel, its `field`: the bit (one or zero) at the
// top, the energy (below 2^31, see taps.ENERGY_BUDGET) under it. Both key sets are read
// off it (SET_ONES, SET_ZEROS), so a toggle writes one word per tap instead of an
// energy, two scores and a bit. The rank phases read plain score arrays (SET_SCORES),
// made from the field once.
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
//   [11+2L] where the two parts' tree layouts start in the plan (0: no parts)
//   [12+2L] S, the first voxel of part 1 (parts: [0, S) and [S, N), see rank_batches)
//   [13+2L..16+2L) the slab axis's stride, length, first slab of part 1, and tap reach
//   [17+2L..21+2L) the sides of the `near` table along x, y, z, w
//   [PLAN_HEADER..] dx[n], dy[n], dz[n], dt[n], weight[n]   (offsets in [0, size))
//   then delta[n]: the linear-index step of each tap for such interior points,
//   sdx[n]: dx as a signed offset, and run_start[R + 1]: the taps are sorted into R
//   runs, taps with one (dy, dz, dt) and consecutive sdx, which reach one row of voxels;
//   then the two parts' tree layouts
// A tree layout (the whole volume's at plan[4], a part's further on) is
//   [0] levels, [1..1+L) nodes per level, [1+L..1+2L) offset of each level.
// Voxel (x, y, z, w) has the linear index ((w * D + z) * H + y) * W + x.
//
// The host defines at build time: GROUP (the work-group size, a power of two; with
// GROUP 1, as on CPUs, the barriers vanish and each step is plain serial code),
// FAN_BITS, OUT, MAX_LEVELS, PLAN_HEADER, HOLD and CAP (see rank_batches) and the key sets
// SET_SCORES, SET_ONES, SET_ZEROS (see score_of).
#if defined(CAP) && CAP != 16 && CAP != 32
#error "rank_batches tests 16 candidates a vector, 64 at most: CAP is 16 or 32"
#endif
#if !defined(GROUP) || !defined(FAN_BITS) || !defined(OUT) || !defined(MAX_LEVELS) || !defined(PLAN_HEADER) || !defined(HOLD) || !defined(CAP) || !defined(SET_ONES)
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
#define P_WHOLE (plan + 4)
#define P_COUNT(l) (plan[5 + (l)])
#define L_LEVELS(lay) ((lay)[0])
#define L_COUNT(lay, l) ((lay)[1 + (l)])
#define L_OFFSET(lay, l) ((lay)[1 + MAX_LEVELS + (l)])
#define LAYOUT_INTS (1 + 2 * MAX_LEVELS)
#define P_TAPS (plan[5 + 2 * MAX_LEVELS])
#define P_REACH (plan + 6 + 2 * MAX_LEVELS)
#define P_RUNS (plan[10 + 2 * MAX_LEVELS])
#define P_PARTS (plan + plan[11 + 2 * MAX_LEVELS])
#define P_SPLIT ((uint)plan[12 + 2 * MAX_LEVELS])
#define P_SLAB (plan + 13 + 2 * MAX_LEVELS)
#define P_NEAR (plan + 17 + 2 * MAX_LEVELS)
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
// instead of being reloaded after every store to scores or trees. Not so for the
// buffers a work-group's items share at barriers (RESTRICT, where GROUP > 1): by
// restrict's rule no call, barrier() included, touches them, so the compiler may keep
// a value read before a barrier in a register after it. Clang did: the items but the
// first kept reading reorganise's state[0] as 0 and looped on after it stopped, alone
// at group_min's barriers (Oclgrind: "Only 31 out of 32 work-items executed barrier";
// Intel's CPU runtime hung).
#if GROUP == 1
#define RESTRICT restrict
#else
#define RESTRICT
#endif
typedef __global const int *restrict plan_t;
typedef __global const int *restrict layout_t;

#define MIN(a, b) ((a) < (b) ? (a) : (b))   // min() on ulong is a call on PoCL

inline ulong pack(uint score, uint index) { return ((ulong)score << 32) | index; }

#define ONE 0x80000000U           // the field's bit
// The score of a voxel in a key set, from its word: a score, or a field word.
inline uint score_of(uint v, int set)
{
    uint bit = v & ONE, e = v & ~ONE;
    if (set == SET_SCORES) return v;
    if (set == SET_ONES) return bit ? BIAS - e : OUT;
    return bit ? OUT : e;
}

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
// The tree of layout `lay` covers the voxels base, base + 1, ...
ulong children_min(__global const uint *RESTRICT scores, int set,
                   __global const ulong *RESTRICT tree, layout_t lay, uint base, int level,
                   int node, __local ulong *scratch)
{
    int first = node << FAN_BITS;
    int last = MIN(first + FAN, L_COUNT(lay, level - 1));
    ulong m = NONE;
    if (level == 1) {
        for (int j = first + (int)get_local_id(0); j < last; j += GROUP)
            m = MIN(m, pack(score_of(scores[base + j], set), base + j));
    } else {
        __global const ulong *src = tree + L_OFFSET(lay, level - 1);
        for (int j = first + (int)get_local_id(0); j < last; j += GROUP)
            m = MIN(m, src[j]);
    }
    return group_min(m, scratch);
}

// Index of the voxel with the smallest key; the caller guarantees one is not NONE. The loop's exit
// test sits at a uniform point so that every item meets every barrier.
uint pop_min(__global const uint *RESTRICT scores, int set, __global ulong *RESTRICT tree,
             layout_t lay, uint base, __local ulong *scratch)
{
    int levels = L_LEVELS(lay);
    // The top level (the scores themselves when levels == 0) is scanned whole.
    ulong top = children_min(scores, set, tree, lay, base, levels + 1, 0, scratch);
    int stale = pack(score_of(scores[(uint)top], set), (uint)top) != top;
    while (stale) {
        // The scan's reads of the tree before the first item rewrites it (group_min's
        // barriers fence local memory only: Oclgrind reported the race).
        BARRIER(CLK_GLOBAL_MEM_FENCE);
        uint i = (uint)top - base;
        for (int level = 1; level <= levels; level++) {
            int node = i >> (FAN_BITS * level);
            ulong m = children_min(scores, set, tree, lay, base, level, node, scratch);
            if (get_local_id(0) == 0) tree[L_OFFSET(lay, level) + node] = m;
            BARRIER(CLK_GLOBAL_MEM_FENCE);
        }
        top = children_min(scores, set, tree, lay, base, levels + 1, 0, scratch);
        stale = pack(score_of(scores[(uint)top], set), (uint)top) != top;
    }
    // Every item has read the key of top before any returns: the caller's first item
    // then changes it (Oclgrind found items that saw the new key loop on alone).
    BARRIER(CLK_GLOBAL_MEM_FENCE);
    return (uint)top;
}

#define COORDS(p) int x = (p) % P_W, y = ((p) / P_W) % P_H, z = ((p) / (P_W * P_H)) % P_D, \
                  t = (p) / (P_W * P_H * P_D); \
                  int interior = P_INTERIOR(x, y, z, t)
#define WRAP(v, n) ((v) >= (n) ? (v) - (n) : ((v) < 0 ? (v) + (n) : (v)))

// Run the body (...) with k = every tap of the runs first_run, first_run + run_step, ... and
// q = the voxel that tap k carries p's energy to (sign 1), or from (sign -1), for the
// runs whose row lies in the voxels [lo, hi) (row-aligned bounds). A run is one row of
// voxels: away from the edges (or where its row does not wrap) the inner loop is a
// plain walk over consecutive addresses.
#define FOR_TAPS(p, sign, first_run, run_step, lo, hi, ...) do { \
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
        uint row_of_ = interior ? (uint)x0_ : (uint)row_; \
        if (row_of_ < (uint)(lo) || row_of_ >= (uint)(hi)) continue; \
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

// The field of the start pattern (field zeroed first): the energy its ones put on every
// voxel, and their bits. One work-item adds them all: plain adds of whole rows beat
// per-tap atomics ~5x.
__kernel void pattern_field(plan_t plan, __global const int *restrict ones, int m,
                            __global uint *restrict field)
{
    for (int i = 0; i < m; i++) {
        uint p = ones[i];
        FOR_TAPS(p, 1, 0, 1, 0, P_COUNT(0), field[q] += P_WEIGHT[k]);
    }
    for (int i = 0; i < m; i++)
        field[ones[i]] |= ONE;
}

// After phase 0: the score arrays of the rank phases and the start pattern's bits. The
// trees stay valid: the keys are the same.
__kernel void make_scores(__global const uint *restrict field, __global uchar *restrict bits,
                          __global uint *restrict ones, __global uint *restrict zeros,
                          int n)
{
    int q = get_global_id(0);
    if (q >= n) return;
    uint v = field[q];
    bits[q] = v >> 31;
    ones[q] = score_of(v, SET_ONES);
    zeros[q] = score_of(v, SET_ZEROS);
}

// Exact tree level `level` of the layout at plan[layout], over the voxels from base
// (one work-item per node).
__kernel void build_level(plan_t plan, __global const uint *restrict scores, int set,
                          __global ulong *restrict tree, int layout, uint base, int level)
{
    layout_t lay = plan + layout;
    int node = get_global_id(0);
    if (node >= L_COUNT(lay, level)) return;
    int first = node << FAN_BITS, last = MIN(first + FAN, L_COUNT(lay, level - 1));
    ulong m = NONE;
    for (int j = first; j < last; j++)
        m = MIN(m, level == 1 ? pack(score_of(scores[base + j], set), base + j)
                              : tree[L_OFFSET(lay, level - 1) + j]);
    tree[L_OFFSET(lay, level) + node] = m;
}

// Lower the bounds on the path of voxel q to cover its new key k.
inline void lower_path(__global ulong *RESTRICT tree, layout_t lay, uint base, uint q, ulong k)
{
    for (int level = 1; level <= L_LEVELS(lay); level++) {
        __global ulong *node = tree + L_OFFSET(lay, level) + ((q - base) >> (FAN_BITS * level));
        if (k >= *node) break;
        *node = k;
    }
}

// Flip voxel p between one and zero, keeping the field and both trees valid. Keys may
// fall here, so one work-item does it (bounds are lowered in place). Only the keys of
// the set p joins fall: a new one raises the energy around it (the zeros' keys grow,
// the ones' keys fall), a removed one lowers it; p's own key in the set it leaves
// becomes OUT. Grown keys need no tree work (bounds may be low). Energies stay in
// [0, 2^31), so adding to a word never touches its bit.
void toggle(plan_t plan, uint p, __global uint *RESTRICT field,
            __global ulong *RESTRICT tree_ones, __global ulong *RESTRICT tree_zeros)
{
    uint was = field[p];
    int joins = was & ONE ? SET_ZEROS : SET_ONES;
    uint sign = joins == SET_ONES ? 1 : (uint)-1;
    __global ulong *RESTRICT falling = joins == SET_ONES ? tree_ones : tree_zeros;
    field[p] = was ^ ONE;
    FOR_TAPS(p, 1, 0, 1, 0, P_COUNT(0), {
        uint v = field[q] + sign * (uint)P_WEIGHT[k];
        field[q] = v;
        lower_path(falling, P_WHOLE, 0, q, pack(score_of(v, joins), q));
    });
}

// Phase 0: move the tightest cluster to the largest void, up to `iterations` times or
// until they coincide. state[0] = 1 once converged, state[1] counts iterations.
__kernel void reorganise(plan_t plan, __global uint *RESTRICT field,
                         __global ulong *RESTRICT tree_ones,
                         __global ulong *RESTRICT tree_zeros, __global int *RESTRICT state,
                         int iterations, __local ulong *scratch)
{
    int lead = get_local_id(0) == 0;
    int converged = state[0];
    for (int it = 0; it < iterations && !converged; it++) {
        uint c = pop_min(field, SET_ONES, tree_ones, P_WHOLE, 0, scratch);
        if (lead) toggle(plan, c, field, tree_ones, tree_zeros);
        BARRIER(CLK_GLOBAL_MEM_FENCE);
        uint v = pop_min(field, SET_ZEROS, tree_zeros, P_WHOLE, 0, scratch);
        if (lead) {
            toggle(plan, v, field, tree_ones, tree_zeros);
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
__kernel void rank_steps(plan_t plan, __global uint *RESTRICT scores,
                         __global ulong *RESTRICT tree, __global int *RESTRICT ranks,
                         int rank0, int rank_step, int steps,
                         __local ulong *scratch)
{
    int lid = get_local_id(0);
    for (int s = 0; s < steps; s++) {
        uint p = pop_min(scores, SET_SCORES, tree, P_WHOLE, 0, scratch);
        if (lid == 0) { ranks[p] = rank0 + s * rank_step; scores[p] = OUT; }
        BARRIER(CLK_GLOBAL_MEM_FENCE);
        // The items share the runs; OUT scores grow too, see OUT.
        FOR_TAPS(p, 1, lid, GROUP, 0, P_COUNT(0), scores[q] += P_WEIGHT[k]);
        BARRIER(CLK_GLOBAL_MEM_FENCE);
    }
}

// ---- The rank phases on two cores, step for step the same as rank_steps ----
// Built for work-groups of one item only, where the host can run it (a CPU): a
// GPU-shaped build would spend minutes compiling a kernel it never launches.
#if GROUP == 1
//
// The voxels are split into two parts along the slowest axis, [0, S) and [S, N); each
// part has its own tree, and one work-group (one core on a CPU) owns it: it alone
// reads and writes the part's keys, tree and ranks. A round:
//  1. each part takes keys out of its tree (score OUT) until it holds HOLD of them (or
//     more, see 2), and while the tree's smallest is below the largest held (which goes
//     back); `bound` is the smallest key left in its tree;
//  2. the parts swap their lists, each in key order (spinning on the other's round
//     counter; the cores meet once a round, and a meeting costs about a round trip
//     between them, ~1000 cycles on a 2-core VM, so a round takes many steps). The
//     one that waits takes its next keys out of the tree meanwhile (up to CAP held):
//     they are at least its bound, so no pick of this round can be among them, and
//     they save it work next round. The parts' work differs from round to round (the
//     picks fall in one part or the other), so this turns much of the waiting into work;
//  3. both run the serial steps among the listed candidates: the smallest candidate is
//     the volume's smallest while it is below both bounds, since every voxel not held
//     has a key of at least its part's bound, and keys only grow. Its rank is the next;
//     its taps raise the candidates it reaches (the `near` table: tap weight by offset),
//     and those the part took while waiting. Both parts compute the same picks from
//     the same lists. The candidates are walked in key order (the two lists merged;
//     a raised one moves up), and a vector test along x (near_x) finds the few a pick
//     can reach;
//  4. each part adds the picks' taps to its own voxels and keeps its unpicked
//     candidates, with their raised keys, for the next round.
// Work-groups of one launch must run at once (the host launches this on CPUs with at
// least two compute units, one such kernel at a time).

// Index of offset d (-n < d < n) along a `near` axis of length n: (d + r) mod n, where
// r is the taps' reach (r = n: the taps wrap the axis). It is beyond the reach exactly
// where it is past the table's side (2r + 1, or n), since 2r < n unless r = n (taps.reach).
inline uint near_index(int d, int n, int r)
{
    int o = (d < 0 ? d + n : d) + r;
    return o >= n ? o - n : o;
}

typedef struct { int x, y, z, t; } coords_t;

inline coords_t coords_of(plan_t plan, uint p)
{
    coords_t c = {p % P_W, (p / P_W) % P_H, (p / (P_W * P_H)) % P_D, p / (P_W * P_H * P_D)};
    return c;
}

// Weight of the tap that carries energy from a to b (0 if none). Nearly every pair is out
// of reach along x already: that test alone first (a well-predicted branch). Inlined:
// PoCL made it a call.
__attribute__((always_inline))
inline int near_weight(plan_t plan, __global const int *restrict near, coords_t a, coords_t b)
{
    uint ix = near_index(b.x - a.x, P_W, P_REACH[0]);
    if (ix >= (uint)P_NEAR[0]) return 0;
    uint iy = near_index(b.y - a.y, P_H, P_REACH[1]), iz = near_index(b.z - a.z, P_D, P_REACH[2]),
         it = near_index(b.t - a.t, P_T, P_REACH[3]);
    if ((iy >= (uint)P_NEAR[1]) | (iz >= (uint)P_NEAR[2]) | (it >= (uint)P_NEAR[3])) return 0;
    return near[((it * P_NEAR[2] + iz) * P_NEAR[1] + iy) * P_NEAR[0] + ix];
}

// Bit i set where lane i of xs[0..15] lies within the taps' reach of x0 along x
// (near_index's test, 16 lanes at once: nearly every candidate fails it, so the full
// test runs on few). A lane of FAR never does. The 16 lanes come by pointer and every
// step is an operator, not a builtin: a 16-wide vector passed to or returned from a
// function changes the ABI on CPUs without AVX-512 (PoCL warns on every build).
#define FAR (1 << 29)
inline uint near_x(plan_t plan, const int16 *xs, int x0)
{
    int16 d = *xs - x0;
    int16 o = d + ((d < 0) & P_W) + P_REACH[0];     // a comparison's lanes are 0 or -1
    o -= (o >= P_W) & P_W;
    int16 b = (o < P_NEAR[0]) & (int16)(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048,
                                          4096, 8192, 16384, 32768);
    int8 b8 = b.lo | b.hi;
    int4 b4 = b8.lo | b8.hi;
    int2 b2 = b4.lo | b4.hi;
    return (uint)(b2.x | b2.y);
}

// Whether the taps of p, in the other part, can reach part g: p's slab lies within the
// taps' reach of a boundary between the parts (or the taps wrap the slab axis).
inline int reaches_part(plan_t plan, uint p, int g)
{
    int stride = P_SLAB[0], n = P_SLAB[1], first1 = P_SLAB[2], r = P_SLAB[3];
    int s = (p / stride) % n;
    if (2 * r + 1 >= n) return 1;
    return g ? (s + r >= first1 || s - r < 0) : (s - r < first1 || s + r >= n);
}

// A published list: bound, count, then the held keys and their coordinates (x | y << 32,
// z | t << 32) after them.
#define LIST (2 + 3 * CAP)

__kernel void rank_batches(plan_t plan, __global uint *restrict scores,
                           __global ulong *restrict trees, __global int *restrict ranks,
                           __global const int *restrict near,
                           __global volatile ulong *lists, __global volatile uint *rounds,
                           int rank0, int rank_step, int steps)
{
    int g = get_group_id(0);
    layout_t lay = P_PARTS + g * LAYOUT_INTS;
    uint lo = g ? P_SPLIT : 0, hi = g ? (uint)P_COUNT(0) : P_SPLIT;
    ulong held[CAP];
    coords_t held_at[CAP];        // worked out once, when a voxel is taken
    int nheld = 0, done = 0;
    uint round = atomic_or(&rounds[g], 0);     // both parts ended the last launch here
    while (done < steps) {
        round++;
        // 1. Hold the part's HOLD smallest keys.
        uint c = pop_min(scores, SET_SCORES, trees, lay, lo, 0);
        ulong bound = pack(scores[c], c);
        while (bound < ((ulong)OUT << 32)) {
            if (nheld >= HOLD) {
                int worst = 0;
                for (int i = 1; i < nheld; i++) worst = held[i] > held[worst] ? i : worst;
                if (held[worst] < bound) break;
                uint v = (uint)held[worst];           // back into the tree
                scores[v] = (uint)(held[worst] >> 32);
                lower_path(trees, lay, lo, v, held[worst]);
                nheld--;
                held[worst] = held[nheld];
                held_at[worst] = held_at[nheld];
            }
            held_at[nheld] = coords_of(plan, c);
            held[nheld++] = bound;
            scores[c] = OUT;
            c = pop_min(scores, SET_SCORES, trees, lay, lo, 0);
            bound = pack(scores[c], c);
        }
        // 2. Publish this round's list in key order (an insertion sort: the kept are
        // nearly in order, the new come out of the tree in order), then wait for the other's.
        for (int i = 1; i < nheld; i++) {
            ulong k = held[i];
            coords_t a = held_at[i];
            int o = i;
            for (; o > 0 && held[o - 1] > k; o--) {
                held[o] = held[o - 1];
                held_at[o] = held_at[o - 1];
            }
            held[o] = k;
            held_at[o] = a;
        }
        __global volatile ulong *list = lists + (round & 1) * 2 * LIST;
        list[g * LIST] = bound;
        list[g * LIST + 1] = nheld;
        for (int i = 0; i < nheld; i++) {
            list[g * LIST + 2 + i] = held[i];
            list[g * LIST + 2 + CAP + 2 * i] = (uint)held_at[i].x | (ulong)held_at[i].y << 32;
            list[g * LIST + 3 + CAP + 2 * i] = (uint)held_at[i].z | (ulong)held_at[i].t << 32;
        }
        mem_fence(CLK_GLOBAL_MEM_FENCE);
        atomic_xchg(&rounds[g], round);
        // Waiting, take the next keys out of the tree for the next round (they are not in
        // this round's list: at least its bound).
        int ahead = nheld;
        while (atomic_or(&rounds[1 - g], 0) < round) {
            if (ahead == CAP || bound >= ((ulong)OUT << 32)) continue;
            held_at[ahead] = coords_of(plan, c);
            held[ahead++] = bound;
            scores[c] = OUT;
            c = pop_min(scores, SET_SCORES, trees, lay, lo, 0);
            bound = pack(scores[c], c);
        }
        // 3. The serial steps among both parts' candidates (part 0's first).
        ulong key[2 * CAP];
        coords_t at[2 * CAP];
        int16 xs16[3 * CAP / 16];  // x of the listed, then of the taken ahead; FAR: none
        int *xs = (int *)xs16;
        int count = 0, mine = 0;
        for (int h = 0; h < 2; h++) {
            if (h == g) mine = count;
            for (int i = 0; i < (int)list[h * LIST + 1]; i++) {
                ulong xy = list[h * LIST + 2 + CAP + 2 * i], zt = list[h * LIST + 3 + CAP + 2 * i];
                key[count] = list[h * LIST + 2 + i];
                at[count] = (coords_t){(int)(uint)xy, (int)(xy >> 32), (int)(uint)zt, (int)(zt >> 32)};
                xs[count] = at[count].x;
                count++;
            }
        }
        for (int i = count; i < 2 * CAP; i++) xs[i] = FAR;
        for (int i = 0; i < CAP; i++)
            xs[2 * CAP + i] = nheld + i < ahead ? held_at[nheld + i].x : FAR;
        ulong limit = MIN(list[0], list[LIST]);
        // The candidates in key order (the lists merged); a raised one moves up the order.
        uchar order[2 * CAP];
        int count0 = (int)list[1];
        for (int a = 0, b = count0, o = 0; o < count; o++)
            order[o] = b == count || (a < count0 && key[a] < key[b]) ? a++ : b++;
        int nvec = (count + 15) / 16, avec = (ahead - nheld + 15) / 16;
        uint picks[2 * CAP];
        int npicks = 0;
        ulong live = ~0UL;        // unpicked lanes (xs stays as it is: no store before the loads)
        while (done + npicks < steps && npicks < count) {
            int j = order[npicks];
            if (key[j] >= limit) break;
            picks[npicks++] = (uint)key[j];
            key[j] = NONE;
            live &= ~(1UL << j);
            int x0 = at[j].x;
            ulong m = 0;
            for (int v = 0; v < nvec; v++)
                m |= (ulong)near_x(plan, xs16 + v, x0) << (16 * v);
            for (m &= live; m; m &= m - 1) {
                int i = 63 - clz(m & -m), w = near_weight(plan, near, at[j], at[i]);
                if (!w) continue;
                key[i] += (ulong)w << 32;
                int o = npicks;
                while (order[o] != i) o++;
                for (; o + 1 < count && key[order[o + 1]] < key[i]; o++) order[o] = order[o + 1];
                order[o] = i;
            }
            m = 0;
            for (int v = 0; v < avec; v++)
                m |= (ulong)near_x(plan, xs16 + CAP / 8 + v, x0) << (16 * v);
            for (; m; m &= m - 1) {
                int i = nheld + 63 - clz(m & -m);
                held[i] += (ulong)near_weight(plan, near, at[j], held_at[i]) << 32;
            }
        }
        // 4. Ranks and taps of the picks on this part's voxels; keep the unpicked.
        for (int i = 0; i < npicks; i++) {
            uint p = picks[i];
            int own = p >= lo && p < hi;
            if (own) ranks[p] = rank0 + (done + i) * rank_step;
            if (own || reaches_part(plan, p, g))
                FOR_TAPS(p, 1, 0, 1, lo, hi, scores[q] += P_WEIGHT[k]);
        }
        done += npicks;
        int kept = 0;
        for (int i = mine; i < mine + nheld; i++)
            if (key[i] != NONE) {
                held_at[kept] = at[i];
                held[kept++] = key[i];
            }
        for (int i = nheld; i < ahead; i++) {
            held_at[kept] = held_at[i];
            held[kept++] = held[i];
        }
        nheld = kept;
    }
    for (int i = 0; i < nheld; i++) {              // the next launch starts from the trees
        uint v = (uint)held[i];
        scores[v] = (uint)(held[i] >> 32);
        lower_path(trees, lay, lo, v, held[i]);
    }
}
#endif  // GROUP == 1
