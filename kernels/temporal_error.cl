// Temporal error of a mask under a spatial and a temporal filter (see src/stbn/analysis.py):
// for every threshold s and frame, binarize, filter causally over frames, blur with
// the spatial taps folded onto the (wrapped) axes and take the first two moments over
// the pixels. Both filters are linear, so their order is free.
//
// Temporal filters come in two forms, chosen by `mode`:
//   mode 0: a finite causal window: time_w[k] weighs frame z - k, k < time_taps (the
//           host renormalises the weights of the frames that exist); no state.
//   mode 1, 2: the EMA, with one tap of weight 1 and a state image per threshold
//           (1: the first frame, whose value is the state; 2: later frames).
// A tap of weight 1.0f multiplies exactly, so the EMA path gives the same bits as a
// kernel without taps.
//
// Scalar masks take a shortcut: thresholds are nested (a pixel stays on once its
// threshold passes its value), so a pixel's filtered values for all T thresholds are a
// running sum over a histogram of its neighbours' first thresholds.
//
// Images are float; moments are summed in double so that a variance of ~1e-5 survives
// next to values of ~0.5.
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

// Vector path, on a band image of `n` pixels: rows y_first, y_first + 1, ... (wrapped)
// of w-pixel frame rows, h of them in a frame. out[s][i] <- temporal filter of
// (dot(value, normal[s]) < offset[s]) at frame z for band pixel i.
// values (D, h * w, channels), normals (D, T, channels), offsets (D, T): every frame.
__kernel void binarize_filter(__global const float *values, int n, int w, int h, int y_first,
                              int channels, __global const float *normals,
                              __global const float *offsets, int z,
                              __global const float *time_w, int time_taps,
                              __global float *out, float alpha, int mode)
{
    int i = get_global_id(0), s = get_global_id(1);
    if (i >= n) return;
    size_t x = (size_t)((y_first + i / w) % h) * w + i % w;    // pixel of the frame
    float acc = 0.0f;
    for (int k = 0; k < time_taps; k++) {
        size_t f = (size_t)(z - k);
        __global const float *v = values + (f * h * w + x) * channels;
        __global const float *m = normals + (f * THRESHOLDS + s) * channels;
        float p = 0.0f;
        for (int c = 0; c < channels; c++) p += v[c] * m[c];
        acc += time_w[k] * (p < offsets[f * THRESHOLDS + s] ? 1.0f : 0.0f);
    }
    size_t o = (size_t)s * n + i;
    out[o] = mode == 2 ? out[o] + alpha * (acc - out[o]) : acc;
}

// Scalar path, one item per image row y of the band y0 .. y0 + rows - 1: for each
// pixel, the spatial and temporal filter of the binarized frames for every threshold
// (EMA: folded into the band's state), and the row's moments of the filtered images
// (moments[(s * rows + r) * 2 + {0, 1}], r = y - y0). first_on holds `slots` whole
// frames, frame f in slot f % slots; first_on[x] is the first threshold at which pixel
// x is on (THRESHOLDS: never). The private arrays take ~5 KB per item: the host keeps
// work groups small (PoCL places a group's items on one thread's stack).
__kernel void scalar_filter(__global const int *first_on, int slots, int z, int w, int h,
                            int y0, int rows,
                            __global const int *row_off, __global const float *row_w,
                            int row_taps, __global const int *col_off,
                            __global const float *col_w, int col_taps,
                            __global const float *time_w, int time_taps,
                            __global float *ema, float alpha, int mode,
                            __global double *moments)
{
    int r = get_global_id(0), y = y0 + r;
    if (r >= rows) return;
    float hist[THRESHOLDS + 1];
    double m1[THRESHOLDS], m2[THRESHOLDS];
    for (int s = 0; s < THRESHOLDS; s++) m1[s] = m2[s] = 0.0;
    for (int x = 0; x < w; x++) {
        for (int s = 0; s <= THRESHOLDS; s++) hist[s] = 0.0f;
        for (int k = 0; k < time_taps; k++) {
            __global const int *frame = first_on + (size_t)((z - k) % slots) * w * h;
            for (int j = 0; j < col_taps; j++) {
                int yy = y + col_off[j]; yy -= yy >= h ? h : 0;
                float cw = time_w[k] * col_w[j];
                for (int i = 0; i < row_taps; i++) {
                    int xx = x + row_off[i]; xx -= xx >= w ? w : 0;
                    hist[frame[yy * w + xx]] += cw * row_w[i];
                }
            }
        }
        __global float *e = ema + ((size_t)r * w + x) * THRESHOLDS;   // pixel-major
        float f = 0.0f;
        for (int s = 0; s < THRESHOLDS; s++) {
            f += hist[s];
            float v = mode == 2 ? e[s] + alpha * (f - e[s]) : f;
            if (mode) e[s] = v;
            m1[s] += v;
            m2[s] += (double)v * v;
        }
    }
    for (int s = 0; s < THRESHOLDS; s++) {
        moments[((size_t)s * rows + r) * 2] = m1[s];
        moments[((size_t)s * rows + r) * 2 + 1] = m2[s];
    }
}

// Row blur: taps folded onto the row (offsets in [0, w)), so it wraps. One item per
// pixel of images of w-pixel rows (`row` runs over all thresholds' images).
__kernel void blur_rows(__global const float *src, __global float *dst, int w,
                        __global const int *offset, __global const float *weight, int taps)
{
    int x = get_global_id(0), row = get_global_id(1);
    if (x >= w) return;
    size_t base = (size_t)row * w;
    float acc = 0.0f;
    for (int k = 0; k < taps; k++) {
        int xx = x + offset[k];
        acc += weight[k] * src[base + (xx >= w ? xx - w : xx)];
    }
    dst[base + x] = acc;
}

// Column blur and moments of band row y for threshold s: sum(f) and sum(f^2) over the
// row into moments[(s * rows + y) * 2 + {0, 1}]. src holds src_rows rows per threshold
// image, starting `shift` rows above the band's first row; a frame has h rows, and
// band row y reads src rows (y + shift + offset) mod h (a band and its halo, or the
// whole frame with shift 0). Taps are folded onto the column, so they wrap.
__kernel void column_moments(__global const float *src, int w, int h, int src_rows, int rows,
                             int shift, __global const int *offset,
                             __global const float *weight, int taps,
                             __global double *moments)
{
    int s = get_global_id(0), y = get_global_id(1);
    if (s >= THRESHOLDS || y >= rows) return;
    __global const float *image = src + (size_t)s * src_rows * w;
    double m1 = 0.0, m2 = 0.0;
    for (int x = 0; x < w; x++) {
        float acc = 0.0f;
        for (int k = 0; k < taps; k++) {
            int yy = y + shift + offset[k];          // < 2h: y + shift < src_rows <= h
            yy -= yy >= h ? h : 0;
            acc += weight[k] * image[(size_t)yy * w + x];
        }
        double f = acc;
        m1 += f;
        m2 += f * f;
    }
    moments[((size_t)s * rows + y) * 2] = m1;
    moments[((size_t)s * rows + y) * 2 + 1] = m2;
}
