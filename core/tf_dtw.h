/* Dynamic time warping for the fill: classic (full or banded) DTW with the warping path,
 * open-begin/open-end subsequence DTW with slope-constrained steps and exact lower-bound
 * pruning, multivariate Euclidean cost, and a path-to-mapping helper. No I/O, no globals. */
#ifndef TF_DTW_H
#define TF_DTW_H

#include <stddef.h>
#include <stdint.h>

#include "tf_signal.h"

/* Series are row-major n x d arrays of finite doubles (d = 1 for a plain series). The
 * local cost of cells (i, j) is the Euclidean distance |a_i - b_j| (for d = 1 the
 * absolute difference). Non-finite samples are rejected with TF_E_ARG. */

/* Scratch memory for all DTW forms, grown on demand and kept between calls. One per
 * thread. max_bytes caps what the workspace may hold in total (0 = no cap); a call that
 * would need more fails with TF_E_RANGE before touching anything. */
typedef struct tf_dtw_ws {
    void *rows;        /* cost rows, start rows, lower-bound arrays */
    size_t rows_cap;   /* bytes */
    uint8_t *dirs;     /* back-pointers for the path forms */
    size_t dirs_cap;   /* bytes */
    size_t *ranges;    /* per row: first column and offset into dirs */
    size_t ranges_cap; /* elements */
    size_t max_bytes;
} tf_dtw_ws;

void tf_dtw_ws_init(tf_dtw_ws *ws);
/* Frees the buffers (max_bytes is kept); accepts NULL and a zeroed workspace. */
void tf_dtw_ws_done(tf_dtw_ws *ws);

/* One cell of a warping path: a[i] is matched with b[j]. */
typedef struct tf_dtw_pair {
    size_t i, j;
} tf_dtw_pair;

typedef struct tf_dtw_result {
    double cost;    /* sum of the local costs along the path */
    size_t b_start; /* first and last b index of the path (0 and m-1 for classic DTW) */
    size_t b_end;
    size_t path_len; /* pairs written, 0 for the cost-only forms */
    uint64_t cells;  /* DP cells evaluated (both passes for a subsequence path): the work
                        the bounds and the band save */
} tf_dtw_result;

/* ---- Classic DTW (Sakoe & Chiba) ----
 *
 * Steps (1,0), (0,1), (1,1) from (0,0) to (n-1, m-1), each cell's cost counted once:
 * D(i,j) = c(i,j) + min(D(i-1,j-1), D(i-1,j), D(i,j-1)). Ties go to the diagonal, then
 * (i-1,j), then (i,j-1), so the path is deterministic.
 *
 * band: TF_DTW_NO_BAND for the full matrix, else a Sakoe-Chiba band of half-width `band`
 * around the straight line from (0,0) to (n-1,m-1): cell (i,j) is allowed when
 * |i (m-1) - j (n-1)| <= band * max(n-1, m-1), i.e. |i - j| <= band when n = m, and the
 * band measured along the longer series otherwise. band >= 1 always holds a path; band = 0
 * (the diagonal only) may hold none when n != m, and then the call fails with TF_E_RANGE.
 *
 * path NULL: cost only, O(m) memory. Otherwise path_cap must be at least n + m - 1
 * (TF_E_NOSPACE), the path is written from (0,0) to (n-1,m-1) and the back-pointers take
 * one byte per cell in the band (n m for the full matrix; n m overflowing is TF_E_RANGE).
 * ret is written only on success. */
#define TF_DTW_NO_BAND SIZE_MAX
int tf_dtw(tf_dtw_ws *ws, const double *a, size_t n, const double *b, size_t m, size_t d,
           size_t band, tf_dtw_pair *path, size_t path_cap, tf_dtw_result *ret);

/* ---- Subsequence DTW ----
 *
 * The best match of the whole query a (n samples) inside b (m samples): the path starts at
 * (0, s) for any s and ends at (n-1, e) for any e (open begin, open end), with the
 * slope-constrained steps (1,1), (1,2), (2,1), so b runs at 1/2 to 2 times a's tempo and
 * cannot collapse onto one sample. Every a index is charged exactly once:
 *   (1,1) and (1,2) into (i,j) add c(i,j) (a (1,2) step skips b[j-1]);
 *   (2,1) from (i-2,j-1) into (i,j) adds c(i-1,j) + c(i,j) (a[i-1] and a[i] both meet
 *   b[j]), and its path lists (i-1,j) as well.
 * So the path has exactly n pairs, one per a index, with j non-decreasing and steps of
 * 0, 1 or 2, and cost = sum over i of c(i, j_i). Ties go to (1,1), then (1,2), then (2,1),
 * and to the smallest end e. A match needs m >= ceil((n-1)/2) + 1 (TF_E_RANGE otherwise).
 *
 * Lower bounds and pruning (flags), each exact: the cost, start, end and path are the
 * same bit for bit with any flags, only `cells` goes down.
 *   TF_DTW_PRUNE: first the best of a few cheap complete matches (straight-tempo paths at
 *     11 ratios from 1/2 to 2, and a greedy path, from the 8 starts with the lowest
 *     LB_Kim) is taken as an upper bound; then any cell whose cost so far exceeds it is
 *     abandoned, and the DP only visits cells next to live ones.
 *   TF_DTW_LB_KIM: per start s, c(0,s) + the cheaper of c(1,s+1), c(1,s+2) + the
 *     cheapest c(n-1,e) over the ends s can reach; starts above the upper bound are not
 *     tried.
 *   TF_DTW_LB_KEOGH (implies LB_KIM): per start s that LB_Kim lets through, a[0..r]
 *     against the per-dimension envelope (min/max) of the b range the slope
 *     constraint allows for each of them, plus LB_Kim's last-sample term, with early
 *     abandoning; r = lb_band (0 means 8), at most n - 2.
 * Either bound alone also computes the upper bound (it is what they are compared with).
 * Measured, a = 600 samples planted at tempo 1.3 in b = 7200 (gcc -O2, one core):
 * exhaustive 16 ms (d = 1) / 65 ms (d = 24); PRUNE 1.0 / 2.4 ms; PRUNE | LB_KIM the same;
 * adding LB_KEOGH saves cells but costs more than it saves (1.8 / 15 ms), since a bound
 * on a few leading samples is weak against a long query. So PRUNE | LB_KIM is the
 * recommended set, and the exhaustive form is the reference.
 *
 * Memory: O(m) for the cost (path NULL). With a path (path_cap >= n, else TF_E_NOSPACE),
 * the match is then re-run anchored at its start and end for the back-pointers: one byte
 * per cell of the parallelogram the steps allow between them, at most n (2n - 1), with
 * cells dearer than the match cut. */
enum {
    TF_DTW_LB_KIM = 1u,
    TF_DTW_LB_KEOGH = 2u,
    TF_DTW_PRUNE = 4u,
    TF_DTW_LB_ALL = 7u,
    TF_DTW_FAST = TF_DTW_PRUNE | TF_DTW_LB_KIM, /* the recommended set */
};

typedef struct tf_dtw_subseq_opts {
    unsigned flags; /* TF_DTW_LB_* and TF_DTW_PRUNE; 0 = exhaustive reference */
    size_t lb_band; /* LB_Keogh: leading samples of a bounded; 0 = 8 */
} tf_dtw_subseq_opts;

/* opts may be NULL (exhaustive). */
int tf_dtw_subseq(tf_dtw_ws *ws, const double *a, size_t n, const double *b, size_t m, size_t d,
                  const tf_dtw_subseq_opts *opts, tf_dtw_pair *path, size_t path_cap,
                  tf_dtw_result *ret);

/* ---- Path to mapping ----
 *
 * For a path covering a's indices 0..n-1 in order (as both forms above write it), writes
 * out[i] = the b index a[i] maps to: the mean of the j paired with i. The result is
 * non-decreasing. sigma > 0 then smooths it with the Gaussian of tf_signal.h and the odd
 * edge rule (end values stay, a constant tempo stays exact) and a running maximum removes
 * any rounding-level decrease, so it stays non-decreasing. sws is needed only when
 * sigma > 0. TF_E_ARG for a path that is not of that shape; out is unspecified on failure. */
int tf_dtw_path_map(const tf_dtw_pair *path, size_t len, size_t n, double sigma,
                    tf_smooth_ws *sws, double *out);

#endif
