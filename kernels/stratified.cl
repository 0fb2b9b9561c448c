// Stratified void filling (stbn.stratified, whose reference_ranks is the specification).
//
// Phase k turns on, one voxel at a time, the allowed voxel of the least key, where
//   allowed: off, its pixel not yet on in phase k, its frame holding fewer than q voxels
//   key:     energy * n + tie   (tie: a seeded permutation of 0..n-1, so keys are unique)
// and gives it rank k*q + (the frame's phase-k count before it). The search blocks are
// the rows (z, y): rowmin[z*H + y] is the least key of the row (MAXKEY: none allowed).
// A step rescans only the rows whose minimum voxel it changed (see steps).
//
// The loop is serial by nature (each choice depends on the last), so `steps` runs as a
// single work-item; energies are 32-bit integers (taps within ENERGY_BUDGET), so the
// result is the same on every device. The host finds the rare augmenting paths (when no
// voxel is allowed before the phase is complete; it reads order: order[z*q + j] is the
// pixel of rank k*q + j in frame z), `patch` applies them, and rowmin is rebuilt.
//
// geo: W, H, D, q, tap count
#define MAXKEY 0xFFFFFFFFFFFFFFFFUL

inline ulong key_of(int v, int p, int z, __global const int *energy, __global const uint *tie,
                    __global const uchar *on, __global const uchar *used,
                    __global const int *count, int q, ulong n)
{
    if (on[v] || used[p] || count[z] >= q)
        return MAXKEY;
    return (ulong)energy[v] * n + (ulong)tie[v];
}

inline void row_min(int row, int W, int H, __global const int *energy, __global const uint *tie,
                    __global const uchar *on, __global const uchar *used,
                    __global const int *count, int q, ulong n, __global ulong *rowmin)
{
    int z = row / H, y = row % H;
    ulong best = MAXKEY;
    for (int x = 0; x < W; x++) {
        ulong k = key_of(row * W + x, y * W + x, z, energy, tie, on, used, count, q, n);
        best = k < best ? k : best;
    }
    rowmin[row] = best;
}

__kernel void rebuild(__global const int *geo, __global const int *energy, __global const uint *tie,
                      __global const uchar *on, __global const uchar *used,
                      __global const int *count, __global ulong *rowmin)
{
    int W = geo[0], H = geo[1], D = geo[2], q = geo[3];
    int row = get_global_id(0);
    if (row < D * H)
        row_min(row, W, H, energy, tie, on, used, count, q, (ulong)W * H * D, rowmin);
}

inline int rows_of(int D, int H) { return D * H; }   // flag: rows, then frames

inline void frame_min(int z, int H, __global const ulong *rowmin, __global ulong *framemin)
{
    ulong best = MAXKEY;
    for (int y = 0; y < H; y++)
        best = rowmin[z * H + y] < best ? rowmin[z * H + y] : best;
    framemin[z] = best;
}

__kernel void frames(__global const int *geo, __global const ulong *rowmin, __global ulong *framemin)
{
    int z = get_global_id(0);
    if (z < geo[2])
        frame_min(z, geo[1], rowmin, framemin);
}

__kernel void steps(__global const int *geo, __global const int *dx, __global const int *dy,
                    __global const int *dz, __global const int *weight,
                    __global int *energy, __global const uint *tie, __global uchar *on,
                    __global uchar *used, __global int *count, __global int *ranks,
                    __global int *order, __global ulong *rowmin, __global ulong *framemin,
                    __global uchar *flag, __global int *todo, __global int *state,
                    int phase, int budget)
{
    // state: [0] voxels placed in this phase, [1] set when no voxel is allowed.
    // Within a phase keys only grow (energies rise, voxels drop out), so a row's minimum
    // changes only where its old minimum itself changed: those rows go on `todo`.
    int W = geo[0], H = geo[1], D = geo[2], q = geo[3], taps = geo[4];
    int npix = W * H;
    ulong n = (ulong)npix * D;
    for (int s = 0; s < budget && state[0] < npix; s++) {
        ulong best = MAXKEY;          // framemin[z]: the least rowmin of frame z
        int row = -1, f = -1;
        for (int zz = 0; zz < D; zz++)
            if (framemin[zz] < best) {
                best = framemin[zz];
                f = zz;
            }
        if (f < 0) {
            state[1] = 1;
            return;
        }
        row = f * H;
        while (rowmin[row] != best)
            row++;
        int z = row / H, y = row % H, x = 0;
        while (key_of(row * W + x, y * W + x, z, energy, tie, on, used, count, q, n) != best)
            x++;
        int p = y * W + x, v = row * W + x, pending = 0;
        for (int zz = 0; zz < D; zz++) {          // the pixel leaves the search of the phase
            int r = zz * H + y;
            if (!flag[r] && key_of(zz * npix + p, p, zz, energy, tie, on, used, count, q, n) == rowmin[r]) {
                flag[r] = 1;
                todo[pending++] = r;
            }
        }
        for (int t = 0; t < taps; t++) {
            int tx = (x + dx[t]) % W, ty = (y + dy[t]) % H, tz = (z + dz[t]) % D;
            int r = tz * H + ty, u = r * W + tx;
            if (!flag[r] && key_of(u, ty * W + tx, tz, energy, tie, on, used, count, q, n) == rowmin[r]) {
                flag[r] = 1;
                todo[pending++] = r;
            }
            energy[u] += weight[t];
        }
        ranks[v] = phase * q + count[z];
        order[z * q + count[z]] = p;
        count[z] += 1;
        on[v] = 1;
        used[p] = 1;
        state[0] += 1;
        if (count[z] >= q) {                        // frame z is full for this phase
            for (int yy = 0; yy < H; yy++)
                rowmin[z * H + yy] = MAXKEY;
            framemin[z] = MAXKEY;
        }
        int frames_due = pending;                   // frames whose minimum row grew
        for (int i = 0; i < pending; i++) {
            int r = todo[i], fz = r / H;
            ulong old = rowmin[r];
            row_min(r, W, H, energy, tie, on, used, count, q, n, rowmin);
            flag[r] = 0;
            if (old == framemin[fz] && old != MAXKEY && !flag[rows_of(D, H) + fz]) {
                flag[rows_of(D, H) + fz] = 1;
                todo[frames_due++] = fz;
            }
        }
        for (int i = pending; i < frames_due; i++) {
            frame_min(todo[i], H, rowmin, framemin);
            flag[rows_of(D, H) + todo[i]] = 0;
        }
    }
}

__kernel void patch(__global const int *geo, __global const int *dx, __global const int *dy,
                    __global const int *dz, __global const int *weight,
                    __global int *energy, __global uchar *on, __global uchar *used,
                    __global int *count, __global int *ranks, __global int *order,
                    __global const int *ops, int m, int phase, int pixel, int end)
{
    // ops: m triples (voxel, +1 on / -1 off, slot in its frame's phase list)
    int W = geo[0], H = geo[1], D = geo[2], q = geo[3], taps = geo[4];
    int npix = W * H;
    for (int i = 0; i < m; i++) {
        int v = ops[3 * i], sign = ops[3 * i + 1], slot = ops[3 * i + 2];
        int z = v / npix, p = v % npix, y = p / W, x = p % W;
        for (int t = 0; t < taps; t++) {
            int tx = (x + dx[t]) % W, ty = (y + dy[t]) % H, tz = (z + dz[t]) % D;
            energy[(tz * H + ty) * W + tx] += sign * weight[t];
        }
        on[v] = sign > 0;
        ranks[v] = sign > 0 ? phase * q + slot : -1;
        if (sign > 0)
            order[z * q + slot] = p;
    }
    used[pixel] = 1;
    count[end] += 1;
}
