/* The evaluation harness of `takefill eval` and `takefill bench match`: which spans to hide,
 * which markers to hide with them, the error of a fill against the truth, and medians.
 * Pure computation (no I/O, no clock): the tools time the fills and print the tables, so the
 * unit tests can check every choice made here without running a process. */
#ifndef TF_EVAL_H
#define TF_EVAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "tf_fill.h"
#include "tf_take.h"

/* ---- Random numbers ----
 * A small deterministic generator (SplitMix64), so a seed names the same spans on every
 * machine and in every build; the C library's rand() is neither portable nor thread-safe. */
typedef struct tf_rng {
    uint64_t state;
} tf_rng;

void tf_rng_seed(tf_rng *r, uint64_t seed);
uint64_t tf_rng_next(tf_rng *r);
/* Uniform in [0, n) without modulo bias; 0 when n is 0. */
uint32_t tf_rng_below(tf_rng *r, uint32_t n);

/* ---- Occlusion ---- */

/* The k markers of m's body nearest to m, by their mean distance to m over the rows where
 * both are visible; markers never visible together with m are no candidates. Writes them
 * nearest first to ret (room for k) and returns how many there are (fewer than k when the
 * body has fewer candidates). Ties keep the lower index first. */
uint32_t tf_eval_nearest(const tf_take *t, uint32_t m, uint32_t k, uint32_t *ret);

/* A hidden span: rows t1..t2 inclusive. */
typedef struct tf_eval_span {
    uint32_t t1, t2;
} tf_eval_span;

/* Chooses up to n distinct spans of len rows at random where every marker of markers[] is
 * visible over t1 - context .. t2 + context (context >= 1, so the span is interior and the
 * fill has the end rows it joins; the truth exists on every hidden row). Every valid start
 * row is equally likely; when fewer than n exist, all of them are returned, in random
 * order. Returns the number written to ret (room for n), 0 when no span fits, or TF_E_ARG
 * (len or context 0, a marker out of range, no markers) or TF_E_NOMEM. */
long tf_eval_pick_spans(const tf_take *t, const uint32_t *markers, uint32_t n_markers,
                        uint32_t len, uint32_t context, uint32_t n, tf_rng *rng,
                        tf_eval_span *ret);

/* Sets the markers to missing (NaN) over the span in t. */
void tf_eval_hide(tf_take *t, const uint32_t *markers, uint32_t n_markers, tf_eval_span s);
/* Copies the span's rows of the markers back from truth (same shape as t), so one working
 * copy of a take serves every trial. */
void tf_eval_restore(tf_take *t, const tf_take *truth, const uint32_t *markers,
                     uint32_t n_markers, tf_eval_span s);

/* ---- Errors ---- */

typedef struct tf_eval_error {
    double rmse;  /* sqrt of the mean squared 3-D distance over the span */
    double max;   /* largest 3-D distance */
} tf_eval_error;

/* Error of fill (3 floats per row of the span, take units) against marker m of truth over
 * the span, times scale (tf_units_to_mm for mm). TF_E_ARG when the truth is missing on
 * a row of the span, a fill value is not finite, or the span is out of range. */
int tf_eval_score(const tf_take *truth, uint32_t m, tf_eval_span s, const float *fill,
                  double scale, tf_eval_error *ret);

/* Largest distance between two fills of n rows (the benchmark's fast-vs-naive check). */
double tf_eval_max_diff(const float *a, const float *b, size_t n_rows);

/* ---- Aggregation ---- */

/* The median of the finite values of v (sorted in place, non-finite values moved to the
 * end); NAN when there is none. For an even count, the mean of the two middle values. */
double tf_eval_median(double *v, size_t n);

/* One trial of one method, as the tools measured it. */
typedef struct tf_eval_sample {
    double rmse_mm, max_mm, seam_mm, ms;
    double corr_rate;  /* paper: percent; NAN otherwise */
    double sigma;      /* paper: chosen sigma; NAN otherwise */
    int axis;          /* paper: chosen axis 0..2; -1 otherwise */
    tf_fill_method chosen; /* what produced the fill (auto: its choice) */
    uint32_t marker, t1;   /* the trial: marker filled and first hidden row */
} tf_eval_sample;

/* The trials of one cell (method x gap length): grown on demand. */
typedef struct tf_eval_acc {
    tf_eval_sample *s;
    size_t n, cap;
    uint32_t failed;
} tf_eval_acc;

typedef struct tf_eval_summary {
    uint32_t trials;  /* that ran: succeeded + failed */
    uint32_t failed;
    double rmse_mm, max_mm, seam_mm, ms, corr_rate, sigma; /* medians over the successes */
    int axis;         /* the most frequent chosen axis, -1 when none */
    uint32_t axis_count[3];
    uint32_t chosen[TF_FILL_N_METHODS]; /* how often each method produced the fill */
} tf_eval_summary;

void tf_eval_acc_init(tf_eval_acc *a);
/* Frees the samples; accepts NULL and a zeroed or already-freed accumulator. */
void tf_eval_acc_done(tf_eval_acc *a);
int tf_eval_acc_add(tf_eval_acc *a, const tf_eval_sample *s);
void tf_eval_acc_fail(tf_eval_acc *a);
/* Medians and counts; NANs for a cell without a success. */
int tf_eval_acc_summary(const tf_eval_acc *a, tf_eval_summary *ret);

/* ---- The paper's tables ---- */

/* Table 2's sigma bins: 0, 1-50, 51-100, 101-150, 151-200, 201-300, 301-500 (sigma rounded
 * to the nearest whole frame). */
#define TF_EVAL_N_SIGMA_BINS 7
/* The bin of a sigma, or -1 outside 0..500. */
int tf_eval_sigma_bin(double sigma);
const char *tf_eval_sigma_bin_name(int bin);

/* Correspondence rate by sigma bin, pooled over every step of every sweep added. */
typedef struct tf_eval_sigma_table {
    double sum_rate[TF_EVAL_N_SIGMA_BINS];   /* sum of the steps' rates */
    uint64_t extrema[TF_EVAL_N_SIGMA_BINS];  /* sums of the steps' counts */
    uint64_t matched[TF_EVAL_N_SIGMA_BINS];
    uint32_t steps[TF_EVAL_N_SIGMA_BINS];
} tf_eval_sigma_table;

/* Adds a sweep's steps (tf_fill_report.steps); steps outside every bin are left out. */
void tf_eval_sigma_add(tf_eval_sigma_table *t, const tf_paper_step *steps, size_t n);
/* Mean rate of the bin's steps, NAN when it has none. */
double tf_eval_sigma_mean(const tf_eval_sigma_table *t, int bin);

/* Table 1's reference markers for m: among the A markers of m's body other than m and the
 * excluded ones that have a B marker (b_map), the one with the highest correlation with m
 * (tf_pearson_xyz over B's rows) and the one with the lowest absolute correlation. Writes
 * A indices and their r; TF_E_NOTFOUND when no candidate has a defined r, TF_E_NOMEM. */
int tf_eval_paper_refs(const tf_take *a, const tf_take *b, const int32_t *b_map, uint32_t m,
                       const uint32_t *exclude, uint32_t n_exclude, int *ret_high,
                       double *ret_r_high, int *ret_low, double *ret_r_low);

#endif
