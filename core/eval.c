/* The evaluation harness: span choice, cluster neighbours, hiding, error metrics, medians
 * and the paper's table bins. No I/O, no clock; the tools time and print. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_eval.h"
#include "tf_signal.h"

/* ---- Random numbers ---- */

void tf_rng_seed(tf_rng *r, uint64_t seed) {
    r->state = seed;
}

uint64_t tf_rng_next(tf_rng *r) {
    /* SplitMix64: a Weyl sequence through a 64-bit finaliser; every seed, 0 included, gives
     * a full-period stream of well-mixed values. */
    uint64_t z = (r->state += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}

uint32_t tf_rng_below(tf_rng *r, uint32_t n) {
    if (n == 0)
        return 0;
    /* Rejection: draws in the last partial block of 2^64 mod n would favour small values. */
    uint64_t limit = UINT64_MAX - UINT64_MAX % n;
    uint64_t v;
    do
        v = tf_rng_next(r);
    while (v >= limit);
    return (uint32_t)(v % n);
}

/* ---- Occlusion ---- */

uint32_t tf_eval_nearest(const tf_take *t, uint32_t m, uint32_t k, uint32_t *ret) {
    if (!t || m >= t->n_markers || k == 0)
        return 0;
    uint32_t body = tf_take_body_of(t, m);
    uint32_t first = 0, count = t->n_markers;
    if (body < t->n_bodies) {
        first = t->bodies[body].first;
        count = t->bodies[body].count;
    }
    /* Keep the k best seen so far in ret, ordered by distance (insertion: k is small). */
    double best[64];
    uint32_t cap = k < 64 ? k : 64, have = 0;
    for (uint32_t i = first; i < first + count; i++) {
        if (i == m)
            continue;
        double sum = 0;
        uint32_t rows = 0;
        for (uint32_t f = 0; f < t->n_frames; f++) {
            if (tf_take_missing(t, f, m) || tf_take_missing(t, f, i))
                continue;
            const float *p = tf_take_at(t, f, m), *q = tf_take_at(t, f, i);
            double dx = (double)p[0] - q[0], dy = (double)p[1] - q[1], dz = (double)p[2] - q[2];
            sum += sqrt(dx * dx + dy * dy + dz * dz);
            rows++;
        }
        if (rows == 0)
            continue;
        double d = sum / rows;
        if (have == cap && d >= best[have - 1])
            continue;
        uint32_t j = have < cap ? have++ : cap - 1;
        /* Strictly greater moves, so an equal distance stays behind the earlier index. */
        while (j > 0 && best[j - 1] > d) {
            best[j] = best[j - 1];
            ret[j] = ret[j - 1];
            j--;
        }
        best[j] = d;
        ret[j] = i;
    }
    return have;
}

long tf_eval_pick_spans(const tf_take *t, const uint32_t *markers, uint32_t n_markers,
                        uint32_t len, uint32_t context, uint32_t n, tf_rng *rng,
                        tf_eval_span *ret) {
    if (!t || !markers || n_markers == 0 || len == 0 || context == 0 || !rng)
        return TF_E_ARG;
    for (uint32_t j = 0; j < n_markers; j++)
        if (markers[j] >= t->n_markers)
            return TF_E_ARG;
    /* A start row s is valid when rows s - context .. s + len - 1 + context are all
     * visible for every marker: a run of `need` visible rows ending at s + len - 1 +
     * context. */
    uint64_t need64 = (uint64_t)len + 2 * (uint64_t)context;
    if (n == 0 || need64 > t->n_frames)
        return 0;
    uint32_t need = (uint32_t)need64;
    uint32_t *starts = malloc((size_t)t->n_frames * sizeof(*starts));
    if (!starts)
        return TF_E_NOMEM;
    uint32_t n_starts = 0, run = 0;
    for (uint32_t f = 0; f < t->n_frames; f++) {
        bool vis = true;
        for (uint32_t j = 0; j < n_markers && vis; j++)
            vis = !tf_take_missing(t, f, markers[j]);
        run = vis ? run + 1 : 0;
        if (run >= need)
            starts[n_starts++] = f + 1 - need + context;
    }
    /* Partial Fisher-Yates: the first `take` entries become a uniform random sample
     * without repetition, in random order. */
    uint32_t take = n < n_starts ? n : n_starts;
    for (uint32_t i = 0; i < take; i++) {
        uint32_t j = i + tf_rng_below(rng, n_starts - i);
        uint32_t s = starts[j];
        starts[j] = starts[i];
        starts[i] = s;
        ret[i].t1 = s;
        ret[i].t2 = s + len - 1;
    }
    free(starts);
    return take;
}

void tf_eval_hide(tf_take *t, const uint32_t *markers, uint32_t n_markers, tf_eval_span s) {
    for (uint32_t f = s.t1; f <= s.t2 && f < t->n_frames; f++)
        for (uint32_t j = 0; j < n_markers; j++)
            if (markers[j] < t->n_markers) {
                float *p = tf_take_at(t, f, markers[j]);
                p[0] = p[1] = p[2] = NAN;
            }
}

void tf_eval_restore(tf_take *t, const tf_take *truth, const uint32_t *markers,
                     uint32_t n_markers, tf_eval_span s) {
    for (uint32_t f = s.t1; f <= s.t2 && f < t->n_frames && f < truth->n_frames; f++)
        for (uint32_t j = 0; j < n_markers; j++)
            if (markers[j] < t->n_markers && markers[j] < truth->n_markers)
                memcpy(tf_take_at(t, f, markers[j]), tf_take_at(truth, f, markers[j]),
                       3 * sizeof(float));
}

/* ---- Errors ---- */


int tf_eval_score(const tf_take *truth, uint32_t m, tf_eval_span s, const float *fill,
                  double scale, tf_eval_error *ret) {
    if (!truth || !fill || m >= truth->n_markers || s.t1 > s.t2 || s.t2 >= truth->n_frames)
        return TF_E_ARG;
    double sum = 0, max = 0;
    for (uint32_t f = s.t1; f <= s.t2; f++) {
        if (tf_take_missing(truth, f, m))
            return TF_E_ARG;
        const float *p = tf_take_at(truth, f, m), *q = fill + (size_t)(f - s.t1) * 3;
        double d2 = 0;
        for (int k = 0; k < 3; k++) {
            if (!isfinite(q[k]))
                return TF_E_ARG;
            double d = ((double)q[k] - p[k]) * scale;
            d2 += d * d;
        }
        sum += d2;
        if (d2 > max)
            max = d2;
    }
    ret->rmse = sqrt(sum / (double)(s.t2 - s.t1 + 1));
    ret->max = sqrt(max);
    return 0;
}

double tf_eval_max_diff(const float *a, const float *b, size_t n_rows) {
    double max = 0;
    for (size_t i = 0; i < n_rows; i++) {
        double d2 = 0;
        for (int k = 0; k < 3; k++) {
            double d = (double)a[i * 3 + k] - b[i * 3 + k];
            d2 += d * d;
        }
        /* A NaN on one side only is an infinite difference, not a silent zero. */
        if (d2 != d2)
            return INFINITY;
        if (d2 > max)
            max = d2;
    }
    return sqrt(max);
}

/* ---- Aggregation ---- */

static int cmp_double(const void *pa, const void *pb) {
    double x = *(const double *)pa, y = *(const double *)pb;
    return (x > y) - (x < y);
}

double tf_eval_median(double *v, size_t n) {
    size_t k = 0;
    for (size_t i = 0; i < n; i++)
        if (isfinite(v[i])) {
            double x = v[i];
            v[i] = v[k];
            v[k++] = x;
        }
    if (k == 0)
        return NAN;
    qsort(v, k, sizeof(*v), cmp_double);
    return k % 2 ? v[k / 2] : 0.5 * (v[k / 2 - 1] + v[k / 2]);
}

void tf_eval_acc_init(tf_eval_acc *a) {
    memset(a, 0, sizeof(*a));
}

void tf_eval_acc_done(tf_eval_acc *a) {
    if (!a)
        return;
    free(a->s);
    memset(a, 0, sizeof(*a));
}

int tf_eval_acc_add(tf_eval_acc *a, const tf_eval_sample *s) {
    if (a->n == a->cap) {
        size_t cap = a->cap ? a->cap * 2 : 32;
        tf_eval_sample *p = realloc(a->s, cap * sizeof(*p));
        if (!p)
            return TF_E_NOMEM;
        a->s = p;
        a->cap = cap;
    }
    a->s[a->n++] = *s;
    return 0;
}

void tf_eval_acc_fail(tf_eval_acc *a) {
    a->failed++;
}

int tf_eval_acc_summary(const tf_eval_acc *a, tf_eval_summary *ret) {
    tf_eval_summary s;
    memset(&s, 0, sizeof(s));
    s.trials = (uint32_t)a->n + a->failed;
    s.failed = a->failed;
    s.axis = -1;
    double *v = malloc((a->n ? a->n : 1) * sizeof(*v));
    if (!v)
        return TF_E_NOMEM;
    /* One pass per field: gather it, take its median. */
    static const size_t offs[] = {
        offsetof(tf_eval_sample, rmse_mm), offsetof(tf_eval_sample, max_mm),
        offsetof(tf_eval_sample, seam_mm), offsetof(tf_eval_sample, ms),
        offsetof(tf_eval_sample, corr_rate), offsetof(tf_eval_sample, sigma)};
    double *outs[] = {&s.rmse_mm, &s.max_mm, &s.seam_mm, &s.ms, &s.corr_rate, &s.sigma};
    for (size_t f = 0; f < sizeof(offs) / sizeof(offs[0]); f++) {
        for (size_t i = 0; i < a->n; i++)
            memcpy(&v[i], (const char *)&a->s[i] + offs[f], sizeof(double));
        *outs[f] = tf_eval_median(v, a->n);
    }
    free(v);
    for (size_t i = 0; i < a->n; i++) {
        if (a->s[i].axis >= 0 && a->s[i].axis < 3)
            s.axis_count[a->s[i].axis]++;
        if ((unsigned)a->s[i].chosen < TF_FILL_N_METHODS)
            s.chosen[a->s[i].chosen]++;
    }
    for (int k = 0; k < 3; k++)
        if (s.axis_count[k] > 0 && (s.axis < 0 || s.axis_count[k] > s.axis_count[s.axis]))
            s.axis = k;
    *ret = s;
    return 0;
}

/* ---- The paper's tables ---- */

int tf_eval_sigma_bin(double sigma) {
    static const double upper[TF_EVAL_N_SIGMA_BINS] = {0, 50, 100, 150, 200, 300, 500};
    if (!(sigma >= -0.5))
        return -1;
    double r = floor(sigma + 0.5);
    for (int b = 0; b < TF_EVAL_N_SIGMA_BINS; b++)
        if (r <= upper[b])
            return b;
    return -1;
}

const char *tf_eval_sigma_bin_name(int bin) {
    static const char *const names[TF_EVAL_N_SIGMA_BINS] = {
        "0", "1-50", "51-100", "101-150", "151-200", "201-300", "301-500"};
    return bin >= 0 && bin < TF_EVAL_N_SIGMA_BINS ? names[bin] : "?";
}

void tf_eval_sigma_add(tf_eval_sigma_table *t, const tf_paper_step *steps, size_t n) {
    for (size_t i = 0; steps && i < n; i++) {
        int b = tf_eval_sigma_bin(steps[i].sigma);
        if (b < 0 || !isfinite(steps[i].rate))
            continue;
        t->sum_rate[b] += steps[i].rate;
        t->extrema[b] += steps[i].extrema;
        t->matched[b] += steps[i].matched;
        t->steps[b]++;
    }
}

double tf_eval_sigma_mean(const tf_eval_sigma_table *t, int bin) {
    if (bin < 0 || bin >= TF_EVAL_N_SIGMA_BINS || t->steps[bin] == 0)
        return NAN;
    return t->sum_rate[bin] / t->steps[bin];
}

/* Marker j of take t as n x 3 doubles (NaN where missing). */
static void column(const tf_take *t, uint32_t j, double *out) {
    for (uint32_t f = 0; f < t->n_frames; f++) {
        const float *p = tf_take_at(t, f, j);
        for (int k = 0; k < 3; k++)
            out[(size_t)f * 3 + k] = p[k];
    }
}

int tf_eval_paper_refs(const tf_take *a, const tf_take *b, const int32_t *b_map, uint32_t m,
                       const uint32_t *exclude, uint32_t n_exclude, int *ret_high,
                       double *ret_r_high, int *ret_low, double *ret_r_low) {
    if (!a || !b || !b_map || m >= a->n_markers || b_map[m] < 0 ||
        (uint32_t)b_map[m] >= b->n_markers)
        return TF_E_NOTFOUND;
    double *cm = malloc((size_t)b->n_frames * 3 * sizeof(double));
    double *cn = malloc((size_t)b->n_frames * 3 * sizeof(double));
    if (!cm || !cn) {
        free(cm);
        free(cn);
        return TF_E_NOMEM;
    }
    column(b, (uint32_t)b_map[m], cm);
    uint32_t body = tf_take_body_of(a, m);
    uint32_t first = body < a->n_bodies ? a->bodies[body].first : 0;
    uint32_t count = body < a->n_bodies ? a->bodies[body].count : a->n_markers;
    int hi = -1, lo = -1;
    double rhi = -INFINITY, rlo = INFINITY;
    for (uint32_t i = first; i < first + count; i++) {
        if (i == m || b_map[i] < 0 || (uint32_t)b_map[i] >= b->n_markers)
            continue;
        bool skip = false;
        for (uint32_t e = 0; e < n_exclude && !skip; e++)
            skip = exclude[e] == i;
        if (skip)
            continue;
        column(b, (uint32_t)b_map[i], cn);
        double r;
        if (tf_pearson_xyz(cm, cn, b->n_frames, &r) < 0 || !isfinite(r))
            continue;
        if (r > rhi) {
            rhi = r;
            hi = (int)i;
        }
        if (fabs(r) < fabs(rlo)) {
            rlo = r;
            lo = (int)i;
        }
    }
    free(cm);
    free(cn);
    if (hi < 0)
        return TF_E_NOTFOUND;
    *ret_high = hi;
    *ret_r_high = rhi;
    *ret_low = lo;
    *ret_r_low = rlo;
    return 0;
}
