// Parallel swap optimisation of vector STBN masks (swap_optimizer_reference.py is the
// specification; every number here is an integer, so results do not depend on the
// device, its rounding or its thread count).
//
// One step is three launches over the M candidates:
//   propose: clear the previous step's claims, draw proposer p and K partners q from
//            SplitMix64(counter * GOLDEN + key), keep the best swap (int64 energy change)
//   claim:   improving candidates atomic_min their key into claim[p] and claim[q]
//            (min is order-independent, so the result is deterministic)
//   accept:  a candidate whose footprint holds no smaller claim swaps its two pixels;
//            accepted swaps are pairwise independent, so they may run in any order.
//
// CACHE (accept checks every tap: CHECK not defined): `energy` holds each voxel's local
// energy (local_energy's sum) all along, so a swap's old terms are read from it instead
// of walked again, and propose walks the taps once for both sides of all K partners
// (2K terms a tap instead of 3K + 1). No accepted swap's pixel lies within another's
// taps (the taps are symmetric: each footprint would hold the other's claim, and only
// the smaller key passes), so the values that an accepted swap's neighbours see are not
// swapped in the same step, and accept adds each pair term's change to the neighbour's
// energy; neighbours shared by two swaps take both additions (atom_add of integers: the
// same sum in any order). The host leaves CACHE off (defines CHECK) on a device without
// 64-bit atomics.
//
// Compile-time, all from the host (swap_optimizer.py): C (components), K (partners),
// R (partner radius), L1 (1: L1 distance), SHIFT (of squared L2 distances), NONE (no
// claim), INDEX_BITS (candidate bits of a key), GOLDEN (the counter step of stbn.rng),
// STRATA (1: proposer g lies in voxels [g n / m, (g + 1) n / m) instead of anywhere),
// RANKED (optional: partners of nearby rank, see partner), LINEAR_TOP (optional, see
// TERM), CHECK (accept checks the claims of the first CHECK taps of each pixel; all
// taps, and CACHE, when not defined), VAL (the values' storage type: short where they
// fit, which halves the memory traffic of the taps; int when not defined), CS
// (components stored per voxel, C or more; the rest hold 0).
// `geom`: [0..2] W, H, D, [3] tap count, then dx[T], dy[T], dz[T], weight[T], delta[T]
// (the linear step of each tap from a voxel at least reach from every edge) and the
// reach along x, y, z (the axis length where the taps wrap it).
#if !defined(C) || !defined(NONE) || !defined(INDEX_BITS) || !defined(GOLDEN)
#error "swap_optimizer.cl is built by swap_optimizer.py, which defines its constants"
#endif
#ifndef CHECK
#define CHECK G_TAPS
#define CACHE 1
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#else
#define CACHE 0
#endif
#ifndef VAL
#define VAL int
#endif
#ifndef CS
#define CS C
#endif
#ifndef RANKED
#define RANKED 0
#endif

#define G_W (geom[0])
#define G_H (geom[1])
#define G_D (geom[2])
#define G_TAPS (geom[3])
#define G_DX (geom + 4)
#define G_DY (geom + 4 + G_TAPS)
#define G_DZ (geom + 4 + 2 * G_TAPS)
#define G_WEIGHT (geom + 4 + 3 * G_TAPS)
#define G_DELTA (geom + 4 + 4 * G_TAPS)
#define G_REACH (geom + 4 + 5 * G_TAPS)

typedef __global const int *geom_t;

inline ulong splitmix64(ulong z)
{
    z += 0x9E3779B97F4A7C15UL;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9UL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBUL;
    return z ^ (z >> 31);
}

inline int wrap(int v, int n) { v %= n; return v < 0 ? v + n : v; }

// Voxel that tap k reaches from (x, y, z); tap offsets lie in [0, size).
inline int tap_from(geom_t geom, int k, int x, int y, int z)
{
    int w = G_W, h = G_H, d = G_D;
    x += G_DX[k]; y += G_DY[k]; z += G_DZ[k];
    x -= x >= w ? w : 0; y -= y >= h ? h : 0; z -= z >= d ? d : 0;
    return (z * h + y) * w + x;
}

// p's coordinates, and whether its taps reach without a wrap: then tap k reaches
// p + delta[k] (TAP), the same voxel as tap_from's, without its wraps and products.
#define COORDS(p) int x = (p) % G_W, y = ((p) / G_W) % G_H, z = (p) / (G_W * G_H); \
    int inside = x >= G_REACH[0] && x < G_W - G_REACH[0] && y >= G_REACH[1] && \
                 y < G_H - G_REACH[1] && z >= G_REACH[2] && z < G_D - G_REACH[2]
#define TAP(k, p) (inside ? (p) + G_DELTA[k] : tap_from(geom, k, x, y, z))

// Table index of the distance between two fixed-point values (see table_layout in the
// reference): |dv| summed for L1 or one component, else |dv|^2 >> SHIFT.
inline uint distance_index(const int *a, __global const VAL *b)
{
    uint s = 0;
    for (int c = 0; c < CS; c++) {
        int diff = a[c] - b[c];
#if L1 || C == 1
        s += (uint)abs(diff);
#else
        s += (uint)(diff * diff);
#endif
    }
#if L1 || C == 1
    return s;
#else
    return s >> SHIFT;
#endif
}

// The value term of a distance: the table's entry, or LINEAR_TOP - distance where the
// table is that line (scalar filter losses): the same integers without the lookup.
#ifdef LINEAR_TOP
#define TERM(a, vr) (LINEAR_TOP - (int)distance_index(a, vr))
#else
#define TERM(a, vr) ((int)table[distance_index(a, vr)])
#endif

inline void load(int *v, __global const VAL *vals, int p)
{
    for (int c = 0; c < CS; c++) v[c] = vals[p * CS + c];
}

// Energy change at a's neighbours when a's value becomes b's (the pair a-b itself
// is unchanged by the swap and skipped).
long side_delta(geom_t geom, __global const VAL *vals, __global const ushort *table, int a, int b)
{
    int va[CS], vb[CS];
    load(va, vals, a);
    load(vb, vals, b);
    long sum = 0;
    COORDS(a);
    for (int k = 0; k < G_TAPS; k++) {
        int r = TAP(k, a);
        if (r == b) continue;
        __global const VAL *vr = vals + r * CS;
        sum += (long)G_WEIGHT[k] * (TERM(vb, vr) - TERM(va, vr));
    }
    return sum;
}

// Per voxel: sum over its taps of weight * table[distance] (the energy seen from it).
__kernel void local_energy(geom_t geom, __global const VAL *vals, __global const ushort *table,
                           __global long *energy)
{
    int p = get_global_id(0);
    if (p >= G_W * G_H * G_D) return;
    int vp[CS];
    load(vp, vals, p);
    long sum = 0;
    COORDS(p);
    for (int k = 0; k < G_TAPS; k++)
        sum += (long)G_WEIGHT[k] * TERM(vp, vals + TAP(k, p) * CS);
    energy[p] = sum;
}

inline uint improvement_key(long gain, uint g)
{
    int bits = 64 - (int)clz((ulong)gain);
    int second = bits >= 2 ? (int)((gain >> (bits - 2)) & 1) : 0;
    int bucket = 2 * bits - 1 + second;
    return ((uint)(127 - bucket) << INDEX_BITS) | g;
}

// Partner of proposer p (frame base zbase, at x, y) from the random word wk: within
// +-R pixels; with RANKED (scalar losses) the pixel of p's frame whose rank is p's
// +-1..2^e, e uniform in 0..RANKED-1, reflected at the frame's ends (order: each
// frame's voxels by rank, slot: each voxel's index there). Of random pixels of a blue
// frame nearly none improves (32x32x16 gauss:1.3435 + ema:0.1: 0.4%), of rank
// neighbours 19-40%.
inline int partner(int p, int zbase, int x, int y, int w, int h, ulong wk,
                   __global const int *order, __global const int *slot)
{
#if RANKED
    int s = slot[p], hw = w * h;
    int e = (int)((((wk >> 17) & 0xFFFF) * RANKED) >> 16);     // log-uniform
    int off = 1 + (int)(((wk & 0xFFFF) << e) >> 16);
    off = (wk >> 16) & 1 ? off : -off;
    if (s + off < 0 || s + off >= hw) off = -off;
    return s + off < 0 || s + off >= hw ? p : order[zbase + s + off];
#else
    int ox = (int)(((wk & 0xFFFF) * (2 * R + 1)) >> 16) - R;
    int oy = (int)((((wk >> 16) & 0xFFFF) * (2 * R + 1)) >> 16) - R;
    return zbase + wrap(y + oy, h) * w + wrap(x + ox, w);
#endif
}

__kernel void propose(geom_t geom, __global const VAL *vals, __global const ushort *table,
                      __global const long *energy, __global int *cand_p, __global int *cand_q,
                      __global uint *cand_key, __global uint *claim, ulong key, int m,
                      __global const int *order, __global const int *slot)
{
    int g = get_global_id(0);
    if (g >= m) return;
    if (cand_key[g] != NONE) {          // last step's claims (writers all store NONE)
        claim[cand_p[g]] = NONE;
        claim[cand_q[g]] = NONE;
    }
    int w = G_W, h = G_H, n = G_W * G_H * G_D;
    ulong counter = (ulong)g * (K + 1);
    ulong w0 = splitmix64(counter * GOLDEN + key);
#if STRATA   // proposer g in its own stratum of voxels: neighbours share the cache
    int p = (int)(((ulong)g * (ulong)n + (((w0 >> 32) * (ulong)n) >> 32)) / (ulong)m);
#else
    int p = (int)(((w0 >> 32) * (ulong)n) >> 32);
#endif
    COORDS(p);
    int zbase = z * w * h;
    int q[K], vq[K][CS], vp[CS], xq[K], yq[K];
    long delta[K];
    load(vp, vals, p);
    for (int k = 0; k < K; k++) {
        ulong wk = splitmix64((counter + 1 + k) * GOLDEN + key);
        q[k] = partner(p, zbase, x, y, w, h, wk, order, slot);
        xq[k] = (q[k] - zbase) % w;
        yq[k] = (q[k] - zbase) / w;
        load(vq[k], vals, q[k]);
    }
#if CACHE
    // Both sides of every partner in one walk over the taps: p's neighbours with q's
    // value, q's with p's, less the cached old terms of p and q; the pair's own term
    // (tap r == q from p, or r == p from q) stays what it was.
    long ep = energy[p];
    int pair[K], all_inside = inside;
    for (int k = 0; k < K; k++) {
        pair[k] = TERM(vp, vals + q[k] * CS);
        delta[k] = -ep - energy[q[k]];
        all_inside &= xq[k] >= G_REACH[0] && xq[k] < w - G_REACH[0] &&
                      yq[k] >= G_REACH[1] && yq[k] < h - G_REACH[1];     // z: p's
    }
#define BOTH_SIDES(RP, RQ) { \
        int rp = (RP); \
        __global const VAL *vr = vals + rp * CS; \
        long wt = G_WEIGHT[t]; \
        _Pragma("unroll") \
        for (int k = 0; k < K; k++) { \
            int rq = (RQ); \
            int a = TERM(vq[k], vr), b = TERM(vp, vals + rq * CS); \
            delta[k] += wt * ((rp == q[k] ? pair[k] : a) + (rq == p ? pair[k] : b)); \
        } }
    if (all_inside)          // no tap wraps: p + delta[t], q + delta[t]
        for (int t = 0; t < G_TAPS; t++) BOTH_SIDES(p + G_DELTA[t], q[k] + G_DELTA[t])
    else
        for (int t = 0; t < G_TAPS; t++)
            BOTH_SIDES(tap_from(geom, t, x, y, z), tap_from(geom, t, xq[k], yq[k], z))
#undef BOTH_SIDES
#else
    for (int k = 0; k < K; k++) delta[k] = side_delta(geom, vals, table, q[k], p);
    // p's side for all partners at once: its neighbours' old terms are shared.
    for (int t = 0; t < G_TAPS; t++) {
        int r = TAP(t, p);
        __global const VAL *vr = vals + r * CS;
        int old = TERM(vp, vr);
        for (int k = 0; k < K; k++)
            if (r != q[k]) delta[k] += (long)G_WEIGHT[t] * (TERM(vq[k], vr) - old);
    }
#endif
    long best = 0;
    int best_q = p;
    for (int k = 0; k < K; k++)
        if (q[k] != p && delta[k] < best) { best = delta[k]; best_q = q[k]; }
    cand_p[g] = p;
    cand_q[g] = best_q;
    cand_key[g] = best < 0 ? improvement_key(-best, g) : NONE;
}

__kernel void claim(__global const int *cand_p, __global const int *cand_q,
                    __global const uint *cand_key, __global uint *claim, int m)
{
    int g = get_global_id(0);
    if (g >= m || cand_key[g] == NONE) return;
    atomic_min(claim + cand_p[g], cand_key[g]);
    atomic_min(claim + cand_q[g], cand_key[g]);
}

#if CACHE
// The energies of a's neighbours (not b) when a's value va becomes vb; returns a's own
// change (the same terms seen from a).
long move_energy(geom_t geom, __global const VAL *vals, __global const ushort *table,
                 __global long *energy, int a, int b, const int *va, const int *vb)
{
    long sum = 0;
    COORDS(a);
    for (int k = 0; k < G_TAPS; k++) {
        int r = TAP(k, a);
        if (r == b) continue;
        __global const VAL *vr = vals + r * CS;
        long change = (long)G_WEIGHT[k] * (TERM(vb, vr) - TERM(va, vr));
        atom_add(energy + r, change);
        sum += change;
    }
    return sum;
}
#endif

// stats[0] counts accepted swaps.
__kernel void accept(geom_t geom, __global VAL *vals, __global int *ids,
                     __global const int *cand_p, __global const int *cand_q,
                     __global const uint *cand_key, __global const uint *claim,
                     __global uint *stats, __global const ushort *table,
                     __global long *energy, int m, __global int *order, __global int *slot)
{
    int g = get_global_id(0);
    if (g >= m) return;
    uint key = cand_key[g];
    if (key == NONE) return;
    int p = cand_p[g], q = cand_q[g];
    if (claim[p] < key || claim[q] < key) return;
    int xp = p % G_W, yp = (p / G_W) % G_H, zp = p / (G_W * G_H);
    int xq = q % G_W, yq = (q / G_W) % G_H;
    int checked = min(G_TAPS, CHECK);
    for (int k = 0; k < checked; k++)
        if (claim[tap_from(geom, k, xp, yp, zp)] < key || claim[tap_from(geom, k, xq, yq, zp)] < key)
            return;
#if CACHE
    int vp[CS], vq[CS];
    load(vp, vals, p);
    load(vq, vals, q);
    long ep = move_energy(geom, vals, table, energy, p, q, vp, vq);
    long eq = move_energy(geom, vals, table, energy, q, p, vq, vp);
    energy[p] += ep;          // no other swap's taps reach p or q
    energy[q] += eq;
#endif
    for (int c = 0; c < CS; c++) {
        VAL t = vals[p * CS + c]; vals[p * CS + c] = vals[q * CS + c]; vals[q * CS + c] = t;
    }
    int t = ids[p]; ids[p] = ids[q]; ids[q] = t;
#if RANKED   // each takes the other's rank
    int zbase = zp * G_W * G_H;
    t = slot[p]; slot[p] = slot[q]; slot[q] = t;
    order[zbase + slot[p]] = p;
    order[zbase + slot[q]] = q;
#endif
    atomic_inc(stats);
}
