/* Signal building blocks for the fill: Gaussian smoothing (direct and FFT), extrema, Pearson
 * correlation. Plain C11 on doubles; no I/O, no globals; memory in caller-owned workspaces. */
#ifndef TF_SIGNAL_H
#define TF_SIGNAL_H

#include <stddef.h>

/* ---- Gaussian smoothing ----
 *
 * Kernel: g(u) = exp(-u^2 / (2 sigma^2)) for integer u with |u| <= r, r = floor(trunc
 * sigma), divided by its sum so the weights add up to 1. sigma is in frames. The method's
 * truncation is sigma / U with U = 1/3, i.e. trunc = 3 (the default). sigma = 0 (or any
 * sigma with r = 0) copies the input.
 *
 * Measured on real marker data (walk_free_01, every column, sigma 0.25..40 in steps of
 * 0.25): with trunc = 3 the extrema count rises in about 0.3 % of the steps (by 1 to 3,
 * wiggles of 1e-4 to 1e-3 mm in flat stretches), because the cut at 3 sigma (where the weight
 * is still 1 % of the centre's) breaks the scale-space property; with trunc = 6 it never rises.
 * So trunc = 6 is the choice where "more smoothing never adds extrema" matters.
 *
 * Edges. Index k outside 0..n-1 is folded back into the series:
 *   TF_EDGE_REFLECT (the method's "reflect", the default): x[-k] = x[k] and
 *     x[n-1+k] = x[n-1-k], the edge sample itself not repeated. Folding is repeated, so
 *     the extension is periodic with period 2(n-1) and kernels longer than the series are
 *     fine. n = 1 is constant.
 *   TF_EDGE_ODD: point reflection through the end samples, x[-k] = 2 x[0] - x[k] and
 *     x[n-1+k] = 2 x[n-1] - x[n-1-k], repeated the same way. It keeps a straight line
 *     straight, pins both end samples, and keeps a non-decreasing series non-decreasing;
 *     the DTW path-to-mapping helper smooths with it.
 *
 * Every form accepts out == x (the input is copied into the workspace first), rejects
 * non-finite samples (TF_E_ARG: one NaN would spread over the whole FFT output) and
 * returns 0, TF_E_ARG, TF_E_RANGE (kernel too wide to index) or TF_E_NOMEM. */

typedef enum tf_edge {
    TF_EDGE_REFLECT = 0,
    TF_EDGE_ODD = 1,
} tf_edge;

#define TF_GAUSS_TRUNC 3.0

/* A smoothing: a zeroed struct with sigma set is the method's (trunc 3, reflect). */
typedef struct tf_gauss {
    double sigma; /* frames, >= 0 */
    double trunc; /* half-width in sigmas, > 0; 0 means TF_GAUSS_TRUNC */
    tf_edge edge;
} tf_gauss;

/* Scratch memory for the smoothing forms: grown on demand, kept between calls so a worker
 * can smooth many series without allocating. One workspace per thread. */
typedef struct tf_smooth_ws {
    double *buf; /* extended series, FFT arrays, kernel */
    size_t cap;  /* doubles in buf */
    double *tw;  /* FFT twiddles cos/sin for size tw_n */
    size_t tw_n;
} tf_smooth_ws;

void tf_smooth_ws_init(tf_smooth_ws *ws);
/* Frees the buffers; accepts NULL and a zeroed or already-freed workspace. */
void tf_smooth_ws_done(tf_smooth_ws *ws);

/* The kernel radius r = floor(trunc sigma) (TF_E_ARG for a negative or non-finite sigma
 * or trunc, or a bad edge; TF_E_RANGE when r would exceed 10^9). */
int tf_gauss_radius(const tf_gauss *g, size_t *ret_r);
/* Writes the 2r+1 normalised weights, k[0] for u = -r; cap is the room in k
 * (TF_E_NOSPACE when short). */
int tf_gauss_kernel(const tf_gauss *g, double *k, size_t cap, size_t *ret_r);

/* Naive reference: the convolution sum, O(n r). Kept for the benchmark and the tests. */
int tf_smooth_direct(tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *g,
                     double *out);
/* Always the FFT convolution (own radix-2 FFT), O((n + r) log(n + r)). Its result agrees
 * with tf_smooth_direct within about 1e-13 of the signal's range. */
int tf_smooth_fft(tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *g, double *out);
/* The fast form: the direct sum for short kernels, the FFT otherwise (whichever a cost
 * model measured on this code says is cheaper). Use this one. */
int tf_smooth(tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *g, double *out);

/* ---- Extrema ----
 *
 * Strict local maxima and minima. A sample, or a flat run of exactly equal samples, is a
 * maximum when the samples just before and just after it are both lower, a minimum when
 * both are higher; a flat run counts once, at its middle index (first + last) / 2 rounded
 * down. The first and last samples (and runs touching them) are never extrema, since one
 * neighbour is missing. NaN samples are never extrema and a run next to a NaN is not one
 * either (NaN compares neither lower nor higher). Indices come out in increasing order. */

typedef enum tf_extremum_kind {
    TF_EXTREMUM_MIN = -1,
    TF_EXTREMUM_MAX = 1,
} tf_extremum_kind;

typedef struct tf_extremum {
    size_t index;
    int kind; /* tf_extremum_kind */
} tf_extremum;

/* Returns how many extrema x has and writes the first min(count, cap) of them to out
 * (out may be NULL when cap is 0, to count or to size a buffer). Cannot fail. */
size_t tf_extrema(const double *x, size_t n, tf_extremum *out, size_t cap);

/* ---- Correlation ---- */

/* Pearson's r of x[k*sx] and y[k*sy], k < n, over the pairs where both values are
 * finite. TF_E_RANGE when fewer than 2 pairs remain or either side has zero variance
 * (r undefined); TF_E_ARG for NULL or a zero stride. */
int tf_pearson(const double *x, size_t sx, const double *y, size_t sy, size_t n, double *ret_r);
/* The method's reference-marker score: for two n x 3 series (x, y, z interleaved), the
 * mean of the per-axis r over the axes where r is defined; TF_E_RANGE when none is. */
int tf_pearson_xyz(const double *a, const double *b, size_t n, double *ret_r);

#endif
