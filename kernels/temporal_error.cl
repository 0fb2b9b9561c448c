// Temporal error of a mask under a spatial and a temporal filter (see src/stbn/analysis.py):
// for every threshold s and frame, binarize, filter causally over frames, blur with
// the spatial taps folded onto the (wrapped) axes and take the first two moments over
// the pixels. Both filters are linear, so their order is free.
//
// Temporal filters come in two forms, chosen by `mode` (the scalar kernel derives it
// from `ema` and the frame):
//   mode 0: a finite causal window: time_w[k] weighs frame z - k, k < time_taps (the
//           host renormalises the weights of the frames that exist); no state.
//   mode 1, 2: the EMA, with one tap of weight 1 and a state image per threshold
//           (1: the first frame, whose value is the state; 2: later frames).
// A tap of weight 1.0f multiplies exactly, so the EMA path gives the same bits as a
// kernel without taps.
//
// Scalar masks take a shortcut: thresholds are nested (a pixel stays on once its
// threshold passes its value), so a pixel's filtered values for all T thresholds are a
// running sum over a histogram of its neighbours' first thresholds (first_on, then
// scalar_filter: cost per pixel and frame = taps + T, not taps * T).
//
// Images are float; moments are summed in double so that a variance of ~1e-5 survives
// next to values of ~0.5.
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

// Vector path, one item per threshold s (its images stay in its core's cache), frame z
// of a band: `values` holds the band's src_rows rows of w pixels of every frame
// (frames, n = src_rows * w, channels); normals (frames, T, channels), offsets
// (frames, T). Per pixel, the same float operations in the same order as one pass
// would do (loops over pixels innermost, where they vectorize):
//   binarize: (dot(value, normal[s]) < offset[s]) over the temporal taps, then the
//             temporal filter (mode above) into state[s] (the EMA's state);
//   rows:     the row taps (folded onto the row, so they wrap) into rows_done[s];
//   columns:  band row y (< n_rows) reads rows_done rows (y + shift + col_off) mod h
//             (a band and its halo, or the whole frame with shift 0), then the moments
//             sum f and sum f^2 over the row, pixel after pixel, into
//             moments[(s * n_rows + y) * 2 + {0, 1}].
// line[s]: one row of scratch (w floats) per threshold.
__kernel void vector_frame(__global const float *values, int n, int w, int channels,
                           __global const float *normals, __global const float *offsets,
                           int z, __global const float *time_w, int time_taps, float alpha,
                           int mode, __global float *state, __global float *rows_done,
                           __global float *line, __global const int *row_off,
                           __global const float *row_w, int row_taps, int h, int src_rows,
                           int n_rows, int shift, __global const int *col_off,
                           __global const float *col_w, int col_taps, __global double *moments)
{
    int s = get_global_id(0);
    if (s >= THRESHOLDS) return;
    __global float *f = state + (size_t)s * n, *r = rows_done + (size_t)s * n;
    __global float *acc = line + (size_t)s * w;
    for (int y = 0; y < src_rows; y++) {
        __global float *fy = f + (size_t)y * w;
        for (int x = 0; x < w; x++) acc[x] = 0.0f;
        for (int k = 0; k < time_taps; k++) {
            size_t fr = (size_t)(z - k);
            __global const float *v = values + (fr * n + (size_t)y * w) * channels;
            __global const float *m = normals + (fr * THRESHOLDS + s) * channels;
            float o = offsets[fr * THRESHOLDS + s], tw = time_w[k];
            for (int x = 0; x < w; x++) {
                float p = 0.0f;
                for (int c = 0; c < channels; c++) p += v[x * channels + c] * m[c];
                acc[x] += tw * (p < o ? 1.0f : 0.0f);
            }
        }
        if (mode == 2)
            for (int x = 0; x < w; x++) fy[x] = fy[x] + alpha * (acc[x] - fy[x]);
        else
            for (int x = 0; x < w; x++) fy[x] = acc[x];
    }
    for (int y = 0; y < src_rows; y++) {
        __global const float *fy = f + (size_t)y * w;
        __global float *ry = r + (size_t)y * w;
        for (int x = 0; x < w; x++) ry[x] = 0.0f;
        for (int k = 0; k < row_taps; k++) {
            int off = row_off[k];
            float rw = row_w[k];
            for (int x = 0; x < w - off; x++) ry[x] += rw * fy[x + off];
            for (int x = w - off; x < w; x++) ry[x] += rw * fy[x + off - w];
        }
    }
    for (int y = 0; y < n_rows; y++) {
        for (int x = 0; x < w; x++) acc[x] = 0.0f;
        for (int k = 0; k < col_taps; k++) {
            int yy = y + shift + col_off[k];          // < 2h: y + shift < src_rows <= h
            yy -= yy >= h ? h : 0;
            __global const float *ry = r + (size_t)yy * w;
            float cw = col_w[k];
            for (int x = 0; x < w; x++) acc[x] += cw * ry[x];
        }
        double m1 = 0.0, m2 = 0.0;
        for (int x = 0; x < w; x++) {
            double fv = acc[x];
            m1 += fv;
            m2 += fv * fv;
        }
        moments[((size_t)s * n_rows + y) * 2] = m1;
        moments[((size_t)s * n_rows + y) * 2 + 1] = m2;
    }
}

// Scalar path, step 1: out[i] = the first threshold at which value i is on, i.e. the
// number of thresholds of its frame at or below it (NaN: never, as numpy sorts it).
// values (frames, rows, w); out (frames, rows, pw): rows wrapped on beyond w, one
// item a row (many small work groups cost PoCL ~1 us each); thresholds (frames,
// THRESHOLDS) sorted.
__kernel void first_on(__global const double *values, int w, int pw, int rows,
                       __global const double *thresholds, __global ushort *out)
{
    int y = get_global_id(0), z = get_global_id(1);
    if (y >= rows) return;
    __global const double *t = thresholds + (size_t)z * THRESHOLDS;
    __global const double *in = values + ((size_t)z * rows + y) * w;
    __global ushort *o = out + ((size_t)z * rows + y) * pw;
    for (int x = 0, xi = 0; x < pw; x++, xi = xi + 1 == w ? 0 : xi + 1) {
        double v = in[xi];
        // The analysis's thresholds (s + u_s) / T put the count at floor(v T) or one
        // more; where that guess fails its check (other thresholds, NaN), a binary search.
        double g = floor(v * THRESHOLDS);
        int c = g >= 0.0 ? (g < THRESHOLDS ? (int)g : THRESHOLDS - 1) : 0;
        c += t[c] <= v;
        if (!((c == 0 || t[c - 1] <= v) && (c == THRESHOLDS || t[c] > v))) {
            c = 0;            // the count of thresholds <= v, one bit at a time
            for (int step = 1 << (31 - clz(THRESHOLDS)); step; step >>= 1)
                c += c + step <= THRESHOLDS && t[c + step - 1] <= v ? step : 0;
        }
        o[x] = isnan(v) ? THRESHOLDS : c;
    }
}

// Scalar path, one item per band row r: for each pixel of the row and each frame z,
// the spatial and temporal filter of the binarized frames for every threshold, and
// the moments of the filtered images over the row: m1/m2[(r * frames + z) * TP + s].
// first_on holds every frame of the band's src_rows source rows as the first
// threshold at which a pixel is on (THRESHOLDS: never): pixel (yy, xx) of frame f is
// first_on[(f * src_rows + yy) * pw + xx], rows wrapped on past w so that the row taps
// of 8 lanes read on without a wrap. Band row r with column tap j reads source
// row r + shift + col_off[j] (mod src_rows: the whole frame with shift y0 and folded
// offsets, or a band and its halo with signed offsets, which never wraps). Frame z's
// temporal taps are time_w[z * max_taps + k], k < time_taps[z]; ema != 0: the EMA
// instead (one tap of weight 1 and its state).
//
// Pixels go in blocks of 8, one per lane, through all frames: the block's EMA state
// stays in private memory, and lane-wise the histogram, the running sum over
// thresholds and the EMA are the same float operations as one pixel at a time. The
// moments of 8 thresholds are added pixel after pixel in x order, so the doubles are
// summed in the same order too: the figures keep every bit whatever the band. Lanes
// beyond the row's end stay 0 and add exact zeros. Private arrays take ~17 KB at 256
// thresholds: the host runs one item per work group.
#define TP (((THRESHOLDS) + 7) / 8 * 8)
__kernel void scalar_filter(__global const ushort *first_on, int frames, int w, int pw,
                            int src_rows, int shift, int rows,
                            __global const int *row_off, __global const float *row_w,
                            int row_taps, __global const int *col_off,
                            __global const float *col_w, int col_taps,
                            __global const float *time_w, __global const int *time_taps,
                            int max_taps, float alpha, int ema,
                            __global double *m1, __global double *m2)
{
    int r = get_global_id(0);
    if (r >= rows) return;
    // Vector arrays and casts instead of vload8 / vstore8: PoCL calls those as functions
    // (a sixth of the kernel's time); the arithmetic is the same.
    float8 hist8[TP + 1];
    float *hist = (float *)hist8;
    float8 state[TP];
    __global double *a1 = m1 + (size_t)r * frames * TP, *a2 = m2 + (size_t)r * frames * TP;
    for (size_t i = 0; i < (size_t)frames * TP; i++) a1[i] = a2[i] = 0.0;
    for (int b = 0; b * 8 < w; b++) {
        for (int z = 0; z < frames; z++) {
            for (int s = 0; s <= TP; s++) hist8[s] = (float8)(0.0f);
            for (int k = 0; k < time_taps[z]; k++) {
                __global const ushort *frame = first_on + (size_t)(z - k) * src_rows * pw + b * 8;
                for (int j = 0; j < col_taps; j++) {
                    int yy = r + shift + col_off[j]; yy -= yy >= src_rows ? src_rows : 0;
                    float cw = time_w[z * max_taps + k] * col_w[j];
                    __global const ushort *row = frame + (size_t)yy * pw;
                    if (b * 8 + 8 <= w) {
                        for (int i = 0; i < row_taps; i++) {
                            __global const ushort *o = row + row_off[i];
                            int8 bin = (int8)(o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7]) * 8;
                            float add = row_w[i];
#define LANE(c, l) hist[bin.c + l] += cw * add;
                            LANE(s0, 0) LANE(s1, 1) LANE(s2, 2) LANE(s3, 3)
                            LANE(s4, 4) LANE(s5, 5) LANE(s6, 6) LANE(s7, 7)
#undef LANE
                        }
                    } else {
                        for (int i = 0; i < row_taps; i++)
                            for (int lane = 0; b * 8 + lane < w; lane++)
                                hist[row[row_off[i] + lane] * 8 + lane] += cw * row_w[i];
                    }
                }
            }
            int mode = ema ? (z ? 2 : 1) : 0;
            float8 f = (float8)(0.0f);
            __global double *z1 = a1 + (size_t)z * TP, *z2 = a2 + (size_t)z * TP;
            for (int s0 = 0; s0 < TP; s0 += 8) {
                float8 v[8];
                for (int q = 0; q < 8; q++) {
                    f += hist8[s0 + q];
                    v[q] = mode == 2 ? state[s0 + q] + alpha * (f - state[s0 + q]) : f;
                    state[s0 + q] = v[q];
                }
                // p: thresholds s0 .. s0 + 7 of pixel b * 8 + lane c
                // z1 + s0: a multiple of 8 doubles from the buffer's start, so aligned
                __global double8 *d1 = (__global double8 *)(z1 + s0), *d2 = (__global double8 *)(z2 + s0);
                double8 c1 = *d1, c2 = *d2;
// Lane by lane: convert_double8 returns an 8-wide double vector from a builtin, which
// changes the ABI on CPUs without AVX-512 (a warning on every build); the values are
// the same (float to double is exact).
#define PIXEL(c) { double8 p = (double8)(v[0].c, v[1].c, v[2].c, v[3].c, \
                                         v[4].c, v[5].c, v[6].c, v[7].c); \
                   c1 += p; c2 += p * p; }
                PIXEL(s0) PIXEL(s1) PIXEL(s2) PIXEL(s3) PIXEL(s4) PIXEL(s5) PIXEL(s6) PIXEL(s7)
#undef PIXEL
                *d1 = c1;
                *d2 = c2;
            }
        }
    }
}
