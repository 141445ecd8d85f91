/* The fill: given take A with marker m missing over rows t1..t2 and, optionally, a solo
 * take B of the same performer, put m back. Every method is a function of memory only (no
 * I/O, no clock, no logging), so the daemon's worker threads and `takefill fill/eval` run
 * the same code. Method details: ../shared/design/method.md. */
#ifndef TF_FILL_H
#define TF_FILL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "tf_take.h"

/* X(NAME, "name", needs_solo_take) */
#define TF_FILL_METHOD_MAP(X)        \
    X(LINEAR, "linear", false)       \
    X(SPLINE, "spline", false)       \
    X(RIGID, "rigid", false)         \
    X(PCA, "pca", false)             \
    X(PAPER, "paper", true)          \
    X(SOLO, "solo", true)            \
    X(AUTO, "auto", false)

typedef enum tf_fill_method {
#define TF_FILL_ENUM(name, text, solo) TF_FILL_##name,
    TF_FILL_METHOD_MAP(TF_FILL_ENUM)
#undef TF_FILL_ENUM
        TF_FILL_N_METHODS
} tf_fill_method;

const char *tf_fill_method_name(tf_fill_method m);
/* 0 and *ret set, or TF_E_ARG for an unknown name. */
int tf_fill_method_parse(const char *name, tf_fill_method *ret);
bool tf_fill_method_needs_solo(tf_fill_method m);

/* Anchor tiers of the paper's method (method.md, "what a reference implementation taught"). */
#define TF_PAPER_TIER_MAP(X)                                                       \
    X(EXTREMA, "extrema")      /* corresponding extrema before t1 and after t2 */ \
    X(PATH, "path")            /* A's smoothed extrema mapped through the path */  \
    X(PROPORTIONAL, "proportional") /* the proportional window */

typedef enum tf_paper_tier {
#define TF_TIER_ENUM(name, text) TF_TIER_##name,
    TF_PAPER_TIER_MAP(TF_TIER_ENUM)
#undef TF_TIER_ENUM
} tf_paper_tier;
const char *tf_paper_tier_name(tf_paper_tier t);

typedef struct tf_fill_params {
    /* Window: t0 = t1 - k L, t3 = t2 + k L, each side capped at context_max frames (0 = no
     * cap), clamped to the take. */
    double k;                 /* 2 */
    uint32_t context_max;     /* 0 */
    uint32_t spline_side;     /* visible samples each side for spline: 8 */
    /* paper */
    double sigma0;            /* 0 */
    double sigma_max;         /* 500 */
    double d_sigma;           /* 0 = window / 100, at least 1 */
    int tol;                  /* extrema correspondence tolerance, frames: 0 */
    int paper_ref;            /* force the reference marker (A index); -1 = by correlation */
    bool delta_t_cost;        /* axis by normalised DTW cost instead of relative stretch */
    bool paper_naive;         /* direct convolution and full DTW at every step (bench) */
    /* solo */
    uint32_t n_refs;          /* reference markers for the subsequence search: 4 */
    uint32_t n_neighbours;    /* neighbours for the per-frame local rigid fit: 4 */
    /* auto */
    uint32_t n_proxies;       /* proxy spans tried per candidate: 2 */
    /* Live: the method sees only the window t0..t3 above (tf_fill crops the take to it),
     * which is all the daemon has when the span's context has arrived. false (offline
     * default): the whole take. */
    bool window_only;
} tf_fill_params;

void tf_fill_params_default(tf_fill_params *p);
/* The daemon's parameters, shared with `takefill fill --live` so both fill a span from
 * the same rows: the defaults, then k, context_max = round(context_max_s * rate_hz) frames
 * (0 = no cap) and window_only. */
void tf_fill_params_live(tf_fill_params *p, double k, double context_max_s, double rate_hz);
/* Which method fills a span of `length` frames live: spline up to short_max frames, else
 * `method`. */
tf_fill_method tf_fill_live_method(tf_fill_method method, uint32_t length, uint32_t short_max);

/* One step of the paper's sigma sweep (for Table 2). */
typedef struct tf_paper_step {
    double sigma;
    int axis;
    uint32_t extrema;     /* extrema in the smoothed reference series */
    uint32_t matched;     /* of them, corresponding */
    double rate;          /* matched / extrema * 100 */
} tf_paper_step;

typedef struct tf_fill_report {
    tf_fill_method method;    /* what produced the fill (for auto: the method it chose) */
    int code;                 /* 0, or why the method could not run */
    double seam_jump;         /* largest endpoint error before the seam ramp, take units */
    /* reference markers (A indices; paper: one; solo: several), -1 terminated if short */
    int refs[8];
    uint32_t n_refs;
    /* paper */
    double sigma;
    int axis;                 /* 0, 1, 2 = x, y, z */
    tf_paper_tier tier;
    double delta_t;
    double corr_rate;         /* correspondence rate at the chosen sigma, percent */
    double corr_rate_axis[3]; /* at sigma0 (unsmoothed) per axis */
    tf_paper_step *steps;     /* caller's array for the sweep, or NULL */
    size_t n_steps, cap_steps;
    /* solo and paper: the B rows matched to A's window t0..t3 */
    uint32_t t0, t3;
    double b_t0, b_t3;
    double residual;          /* RMS of the spatial fit, take units */
    /* auto: each candidate's proxy RMSE (NAN when not tried) */
    double proxy_rmse[TF_FILL_N_METHODS];
    char why[160];            /* one sentence: what was chosen and why, or what failed */
} tf_fill_report;

/* A report as tf_fill() starts one: what a method does not set reads "not applicable" (NaN,
 * -1); rep->steps and rep->cap_steps are kept. */
void tf_fill_report_init(tf_fill_report *rep, tf_fill_method m);

/* What a method is given. `a` holds m missing over t1..t2 (and perhaps other markers too:
 * a cluster). `b` is the solo take or NULL; b_map[i] is the B marker for A marker i, or -1. */
typedef struct tf_fill_job {
    const tf_take *a;
    uint32_t marker;
    uint32_t t1, t2;          /* inclusive; 1 <= t1 <= t2 <= a->n_frames - 2 (interior) */
    const tf_take *b;
    const int32_t *b_map;
    const tf_fill_params *p;
} tf_fill_job;

/* Fills m over t1..t2 (with p->window_only, from rows t0..t3 of A only): writes 3 * (t2 - t1 + 1) floats to ret_xyz and the report. Methods
 * compute their prediction over t1-1 .. t2+1 (where A is known); the common seam step then
 * adds a linear offset ramp so the fill meets A at both ends, and reports the jump.
 * Returns 0, or a negative code (TF_E_ARG for a span that is not interior or a method
 * that needs a solo take without one; TF_E_NOTFOUND when the method lacks what it needs,
 * e.g. no visible neighbours), with rep->why saying which. */
int tf_fill(tf_fill_method method, const tf_fill_job *job, float *ret_xyz,
            tf_fill_report *rep);

/* The method implementations, for tf_fill and for each other (auto calls the others).
 * Each writes its prediction over t1-1 .. t2+1: 3 * (t2 - t1 + 3) doubles into out. */
typedef int (*tf_fill_fn)(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_linear(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_spline(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_rigid(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_pca(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_paper(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_solo(const tf_fill_job *job, double *out, tf_fill_report *rep);
int tf_fill_auto(const tf_fill_job *job, double *out, tf_fill_report *rep);

/* Maps the markers of A's body `body` to B's markers of the same name (B may have one body
 * or the same body name); other A markers get -1. ret_map has a->n_markers entries.
 * Returns how many markers were mapped. */
uint32_t tf_fill_map_body(const tf_take *a, uint32_t body, const tf_take *b, int32_t *ret_map);

/* The window rows t0..t3 for a span (method.md step 2), clamped to the take. */
void tf_fill_window(const tf_fill_job *job, uint32_t *ret_t0, uint32_t *ret_t3);

/* True when marker i of take t is visible on every row in [from, to]. */
bool tf_take_visible_over(const tf_take *t, uint32_t marker, uint32_t from, uint32_t to);

#endif
