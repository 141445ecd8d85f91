/* Unit tests for core/fill_paper.c: the paper's method on a synthetic pair with a known
 * time warp, on the G5 walk_free pair (accuracy against method.md's paper column, the
 * correspondence rate, the sweep, naive = fast), the forced reference and the errors. */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>

#include "tf_testfiles.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_dtw.h"
#include "tf_error.h"
#include "tf_fill.h"
#include "tf_signal.h"
#include "tf_take.h"

#define PI 3.14159265358979323846

static uint32_t rng_state;
static uint32_t rng_next(void) {
    rng_state = rng_state * 1664525u + 1013904223u;
    return rng_state >> 8;
}


static long find_marker(const tf_take *t, const char *name) {
    long i = tf_take_find(t, name);
    assert_true(i >= 0);
    return i;
}

/* One fill of marker m over t1..t2 (hidden in a copy of A), with B mapped by body. Returns
 * the code; out gets the fill, *ret_rmse the RMSE against A (mm when A is in metres). */
static int run_fill(const tf_take *A, const tf_take *B, uint32_t m, uint32_t t1, uint32_t t2,
                    const tf_fill_params *p, float *out, tf_fill_report *rep,
                    double *ret_rmse) {
    tf_take H;
    tf_take_init(&H);
    assert_int_equal(tf_take_copy(&H, A), 0);
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++)
            tf_take_at(&H, f, m)[k] = NAN;
    int32_t *map = malloc(A->n_markers * sizeof(int32_t));
    assert_non_null(map);
    tf_fill_map_body(A, tf_take_body_of(A, m), B, map);
    tf_fill_job job = {&H, m, t1, t2, B, map, p};
    int rc = tf_fill(TF_FILL_PAPER, &job, out, rep);
    if (rc == 0 && ret_rmse) {
        double se = 0;
        for (uint32_t f = t1; f <= t2; f++)
            for (int k = 0; k < 3; k++) {
                double d = (double)out[(f - t1) * 3 + k] - tf_take_at(A, f, m)[k];
                se += d * d;
            }
        double scale = strcmp(A->units, "m") == 0 ? 1000.0 : 1.0;
        *ret_rmse = sqrt(se / (double)(t2 - t1 + 1)) * scale;
    }
    free(map);
    tf_take_done(&H);
    return rc;
}

static int cmp_double(const void *x, const void *y) {
    double a = *(const double *)x, b = *(const double *)y;
    return a < b ? -1 : a > b;
}

static double median(double *v, size_t n) {
    qsort(v, n, sizeof(double), cmp_double);
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

static bool same_double(double a, double b) { return (isnan(a) && isnan(b)) || a == b; }

/* ---- A synthetic pair with a known warp ----
 *
 * Every marker is a function of a phase phi (A's frames). B plays the same motion 1.25
 * times slower up to its row 1000, then 1/0.9 times faster (the planted tempo change), and
 * stands 500 mm further along x and 300 mm lower: B row u shows phi = (u - 0.5) / 1.25,
 * which puts every extremum of the reference on a whole row in both takes. The
 * proportional window (te'/te = 1.2) is therefore wrong by 4 %, and only anchors found by
 * matching give the true stretch. */
enum { SYN_HEAD, SYN_SHOULDER, SYN_HIP, SYN_FOOT, SYN_N };

static void syn_pos(int mk, double phi, double *o) {
    double hx = 300 * sin(2 * PI * (phi - 0) / 200.0);
    double hy = 1500 + 80 * sin(2 * PI * phi / 120.0);
    double hz = 100 * sin(2 * PI * phi / 360.0);
    switch (mk) {
    case SYN_HEAD:
        o[0] = hx, o[1] = hy, o[2] = hz;
        break;
    case SYN_SHOULDER:
        o[0] = hx - 150 + 40 * sin(2 * PI * phi / 200.0 + 0.8);
        o[1] = hy - 200 + 20 * cos(2 * PI * phi / 120.0);
        o[2] = hz + 30 * sin(2 * PI * phi / 300.0);
        break;
    case SYN_HIP:
        o[0] = 0.5 * hx + 100 * sin(2 * PI * phi / 77.0);
        o[1] = hy - 700 + 50 * sin(2 * PI * phi / 41.0);
        o[2] = 50 * cos(2 * PI * phi / 63.0);
        break;
    default:
        o[0] = 50 * sin(2 * PI * phi / 37.0 + 1);
        o[1] = 100 + 30 * sin(2 * PI * phi / 23.0);
        o[2] = 40 * cos(2 * PI * phi / 53.0);
        break;
    }
}

static double syn_b_phase(double u) {
    return u <= 1000 ? (u - 0.5) / 1.25 : (1000 - 0.5) / 1.25 + (u - 1000) / 0.9;
}

static void syn_take(tf_take *t, uint32_t frames, bool is_b) {
    static const char *names[SYN_N] = {"P:head", "P:shoulder", "P:hip", "P:foot"};
    tf_take_init(t);
    assert_int_equal(tf_take_alloc(t, frames, SYN_N), 0);
    t->rate_hz = 100;
    strcpy(t->units, "mm");
    for (int i = 0; i < SYN_N; i++) {
        t->names[i] = malloc(strlen(names[i]) + 1);
        assert_non_null(t->names[i]);
        strcpy(t->names[i], names[i]);
    }
    assert_int_equal(tf_take_group_bodies(t, "P"), 0);
    uint32_t idx[SYN_N];
    for (int i = 0; i < SYN_N; i++)
        idx[i] = (uint32_t)find_marker(t, names[i] + 2);
    for (uint32_t f = 0; f < frames; f++) {
        double phi = is_b ? syn_b_phase(f) : f;
        for (int i = 0; i < SYN_N; i++) {
            double o[3];
            syn_pos(i, phi, o);
            o[0] += is_b ? 500 : 0;
            o[2] -= is_b ? 300 : 0;
            float *q = tf_take_at(t, f, idx[i]);
            for (int k = 0; k < 3; k++)
                q[k] = (float)o[k];
        }
    }
}

static void test_synthetic_known_warp(void **state) {
    (void)state;
    tf_take A, B;
    syn_take(&A, 1500, false);
    syn_take(&B, 1800, true);
    uint32_t m = (uint32_t)find_marker(&A, "shoulder"), head = (uint32_t)find_marker(&A, "head");
    tf_fill_params p;
    tf_fill_params_default(&p);
    /* Beyond sigma ~150 the pure sines are smoothed down to rounding noise, whose extrema
     * match by chance; the sweep is kept to where the signal is still there. */
    p.sigma_max = 20;
    uint32_t t1 = 350, t2 = 449;
    float out[100 * 3];
    tf_paper_step steps[256];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    rep.steps = steps;
    rep.cap_steps = 256;
    double rmse = 0;
    assert_int_equal(run_fill(&A, &B, m, t1, t2, &p, out, &rep, &rmse), 0);
    print_message("synthetic: %s; rmse %.4f mm, seam %.1f, residual %.1f\n", rep.why, rmse,
                  rep.seam_jump, rep.residual);
    /* The head is the marker that moves with the shoulder (hip and foot do not). */
    assert_int_equal(rep.refs[0], (int)head);
    assert_int_equal(rep.tier, TF_TIER_EXTREMA);
    assert_true(rep.t0 < t1 && rep.t3 > t2);
    /* The anchors sit on the true warp u = 1.25 t + 0.5, so the stretch is the true one. */
    assert_true(fabs(rep.b_t0 - (1.25 * rep.t0 + 0.5)) < 1e-9);
    assert_true(fabs(rep.b_t3 - (1.25 * rep.t3 + 0.5)) < 1e-9);
    assert_true(fabs(rep.delta_t - 0.25) < 1e-9);
    assert_true(rmse < 0.1);
    /* The proportional warp the paper places its B window with would be far off. */
    double scale = 1799.0 / 1499.0, se = 0;
    for (uint32_t t = t1; t <= t2; t++) {
        double o[3], q[3];
        syn_pos(SYN_SHOULDER, (double)t, o);
        syn_pos(SYN_SHOULDER, syn_b_phase(t * scale), q);
        for (int k = 0; k < 3; k++)
            se += (o[k] - q[k]) * (o[k] - q[k]);
    }
    double prop = sqrt(se / (t2 - t1 + 1));
    print_message("synthetic: proportional warp would be %.1f mm\n", prop);
    assert_true(prop > 50 * 0.1 && prop > 100 * rmse);
    /* Steps were recorded and each rate is matched / extrema. */
    assert_true(rep.n_steps > 0);
    for (size_t s = 0; s < rep.n_steps && s < rep.cap_steps; s++) {
        assert_true(steps[s].matched <= steps[s].extrema);
        assert_true(fabs(steps[s].rate - 100.0 * steps[s].matched / steps[s].extrema) < 1e-9);
        assert_true(steps[s].sigma <= p.sigma_max);
    }
    tf_take_done(&A);
    tf_take_done(&B);
}

/* ---- G5 walk_free ---- */

typedef struct pair {
    tf_take a, b;
    uint32_t m, ref;
} pair;

static bool load_walk(pair *w, const char *fa, const char *fb) {
    if (!load_take("TF_TESTDATA", fa, &w->a))
        return false;
    assert_true(load_take("TF_TESTDATA", fb, &w->b));
    w->m = (uint32_t)find_marker(&w->a, "R.Acromium");
    w->ref = (uint32_t)find_marker(&w->a, "Top.Head");
    return true;
}

static void pair_done(pair *w) {
    tf_take_done(&w->a);
    tf_take_done(&w->b);
}

/* Median RMSE over `spans` fixed-seed spans of `len` frames. */
static double walk_median(pair *w, uint32_t len, int spans, bool force_ref) {
    tf_fill_params p;
    tf_fill_params_default(&p);
    if (force_ref)
        p.paper_ref = (int)w->ref;
    rng_state = 20240601u + len;
    double r[32];
    float *out = malloc(len * 3 * sizeof(float));
    assert_non_null(out);
    int tiers[3] = {0, 0, 0};
    for (int s = 0; s < spans; s++) {
        uint32_t t1 = 1 + rng_next() % (w->a.n_frames - len - 2), t2 = t1 + len - 1;
        tf_fill_report rep;
        memset(&rep, 0, sizeof(rep));
        assert_int_equal(run_fill(&w->a, &w->b, w->m, t1, t2, &p, out, &rep, &r[s]), 0);
        if (force_ref)
            assert_int_equal(rep.refs[0], (int)w->ref);
        tiers[rep.tier]++;
    }
    free(out);
    double med = median(r, (size_t)spans);
    print_message("walk_free %u frames, ref %s: median %.2f mm (min %.2f, max %.2f), tiers "
                  "extrema/path/proportional %d/%d/%d\n",
                  len, force_ref ? "Top.Head" : "auto", med, r[0], r[spans - 1], tiers[0],
                  tiers[1], tiers[2]);
    return med;
}

static void test_walk_free_rmse(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    /* method.md, paper column for G5: 12.1 mm at 0.5 s and 19.4 mm at 1 s; bound 2x. */
    double m05 = walk_median(&w, 30, 10, true);
    assert_true(m05 < 2 * 12.1);
    double m1 = walk_median(&w, 60, 10, true);
    assert_true(m1 < 2 * 19.4);
    double a05 = walk_median(&w, 30, 10, false);
    assert_true(a05 < 2 * 12.1);
    pair_done(&w);
}

/* Fills one span and checks every report field the paper's method owns. */
static void test_walk_free_report(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    tf_fill_params p;
    tf_fill_params_default(&p);
    p.paper_ref = (int)w.ref;
    tf_paper_step steps[512];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    rep.steps = steps;
    rep.cap_steps = 512;
    float out[30 * 3];
    uint32_t t1 = 24, t2 = 53;
    double rmse;
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, &rmse), 0);
    print_message("report: %s; rmse %.2f mm, residual %.1f, seam %.1f, rate at sigma0 "
                  "%.0f/%.0f/%.0f %%, %zu steps\n",
                  rep.why, rmse, rep.residual, rep.seam_jump, rep.corr_rate_axis[0],
                  rep.corr_rate_axis[1], rep.corr_rate_axis[2], rep.n_steps);
    assert_int_equal(rep.method, TF_FILL_PAPER);
    assert_int_equal(rep.code, 0);
    assert_int_equal(rep.refs[0], (int)w.ref);
    assert_int_equal(rep.n_refs, 1);
    assert_true(rep.tier == TF_TIER_EXTREMA || rep.tier == TF_TIER_PATH);
    assert_true(rep.axis >= 0 && rep.axis <= 2);
    assert_true(isfinite(rep.sigma) && rep.sigma >= 0 && rep.sigma <= p.sigma_max);
    assert_true(isfinite(rep.delta_t) && rep.delta_t >= 0);
    assert_true(isfinite(rep.corr_rate) && rep.corr_rate >= 0 && rep.corr_rate <= 100);
    assert_true(rep.t0 < t1 && rep.t3 > t2);
    assert_true(rep.b_t0 < rep.b_t3 && rep.b_t0 >= 0 && rep.b_t3 <= w.b.n_frames - 1);
    assert_true(isfinite(rep.residual) && rep.residual >= 0);
    assert_true(rep.why[0] != '\0' && strstr(rep.why, "Top.Head"));
    /* delta_t is the relative stretch between the anchors. */
    double la = (double)rep.t3 - rep.t0, lb = rep.b_t3 - rep.b_t0;
    assert_true(fabs(rep.delta_t - fabs(la - lb) / la) < 1e-12);
    assert_true(rep.n_steps > 0 && rep.n_steps <= rep.cap_steps);
    /* The chosen sigma and axis are among the recorded steps, with the reported rate. */
    bool found = false;
    for (size_t s = 0; s < rep.n_steps; s++)
        if (steps[s].axis == rep.axis && steps[s].sigma == rep.sigma &&
            steps[s].rate == rep.corr_rate)
            found = true;
    assert_true(found || rep.tier == TF_TIER_PATH);

    /* A smaller step array: the count still covers every step. */
    tf_fill_report rep2;
    memset(&rep2, 0, sizeof(rep2));
    rep2.steps = steps + 256;
    rep2.cap_steps = 2;
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep2, NULL), 0);
    assert_int_equal(rep2.n_steps, rep.n_steps);
    for (size_t s = 0; s < 2; s++) {
        assert_true(steps[256 + s].sigma == steps[s].sigma);
        assert_int_equal(steps[256 + s].axis, steps[s].axis);
        assert_int_equal(steps[256 + s].extrema, steps[s].extrema);
        assert_int_equal(steps[256 + s].matched, steps[s].matched);
        assert_true(steps[256 + s].rate == steps[s].rate);
    }
    /* No array at all is fine too. */
    memset(&rep2, 0, sizeof(rep2));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep2, NULL), 0);
    assert_int_equal(rep2.n_steps, rep.n_steps);

    /* The other reading of Delta_t: the normalised DTW cost, reported in its place. */
    p.delta_t_cost = true;
    memset(&rep2, 0, sizeof(rep2));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep2, NULL), 0);
    assert_true(strstr(rep2.why, "cost") != NULL);
    assert_true(isfinite(rep2.delta_t) && rep2.delta_t >= 0);
    pair_done(&w);
}

/* The correspondence rate at sigma 0, recomputed here from its definition: windows (step
 * 2), translation (step 3), DTW of the raw reference series, extrema linked by the path. */
static void test_walk_free_rate_sigma0(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    tf_fill_params p;
    tf_fill_params_default(&p);
    p.paper_ref = (int)w.ref;
    uint32_t t1 = 30, t2 = 44;
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    float out[15 * 3];
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), 0);

    tf_fill_job job = {&w.a, w.m, t1, t2, &w.b, NULL, &p};
    uint32_t t0, t3;
    tf_fill_window(&job, &t0, &t3);
    double te = w.a.n_frames - 1.0, teb = w.b.n_frames - 1.0, sc = teb / te;
    uint32_t b0 = (uint32_t)floor(t0 * sc + 0.5), b3 = (uint32_t)floor(t3 * sc + 0.5);
    if (b3 > teb)
        b3 = (uint32_t)teb;
    uint32_t bref = (uint32_t)tf_take_find(&w.b, "Top.Head");
    double T[3] = {0, 0, 0};
    for (uint32_t t = t0; t <= t3; t++) {
        double u = t * sc;
        u = u < b0 ? b0 : (u > b3 ? b3 : u);
        uint32_t f = (uint32_t)u;
        if (f >= w.b.n_frames - 1)
            f = w.b.n_frames - 2;
        double fr = u - f;
        for (int k = 0; k < 3; k++)
            T[k] += tf_take_at(&w.a, t, w.ref)[k] -
                    ((1 - fr) * tf_take_at(&w.b, f, bref)[k] +
                     (fr > 0 ? fr * tf_take_at(&w.b, f + 1, bref)[k] : 0));
    }
    size_t na = t3 - t0 + 1, nb = b3 - b0 + 1;
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    double *xa = malloc(na * sizeof(double)), *xb = malloc(nb * sizeof(double));
    tf_extremum *ea = malloc(na * sizeof(tf_extremum)), *eb = malloc(nb * sizeof(tf_extremum));
    tf_dtw_pair *path = malloc((na + nb) * sizeof(tf_dtw_pair));
    assert_true(xa && xb && ea && eb && path);
    for (int k = 0; k < 3; k++) {
        for (size_t i = 0; i < na; i++)
            xa[i] = tf_take_at(&w.a, t0 + (uint32_t)i, w.ref)[k];
        for (size_t j = 0; j < nb; j++)
            xb[j] = tf_take_at(&w.b, b0 + (uint32_t)j, bref)[k] + T[k] / (double)na;
        size_t nea = tf_extrema(xa, na, ea, na), neb = tf_extrema(xb, nb, eb, nb);
        tf_dtw_result r;
        assert_int_equal(tf_dtw(&ws, xa, na, xb, nb, 1, TF_DTW_NO_BAND, path, na + nb, &r), 0);
        size_t matched = 0;
        for (size_t e = 0; e < nea; e++) {
            bool hit = false;
            for (size_t q = 0; q < r.path_len && !hit; q++)
                if (path[q].i == ea[e].index)
                    for (size_t g = 0; g < neb; g++)
                        if (eb[g].index == path[q].j && eb[g].kind == ea[e].kind)
                            hit = true;
            matched += hit;
        }
        double want = 100.0 * (double)matched / (double)nea;
        print_message("rate at sigma 0, axis %c: %zu of %zu A extrema (B has %zu): %.1f %%, "
                      "reported %.1f %%\n",
                      'x' + k, matched, nea, neb, want, rep.corr_rate_axis[k]);
        assert_true(fabs(rep.corr_rate_axis[k] - want) < 1e-9);
    }
    /* A tolerance can only link more extrema along the same path. */
    p.tol = 2;
    tf_fill_report rep2;
    memset(&rep2, 0, sizeof(rep2));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep2, NULL), 0);
    bool more = false;
    for (int k = 0; k < 3; k++) {
        assert_true(rep2.corr_rate_axis[k] >= rep.corr_rate_axis[k]);
        more |= rep2.corr_rate_axis[k] > rep.corr_rate_axis[k];
    }
    assert_true(more);
    print_message("rate at sigma 0 with tol 2: %.1f/%.1f/%.1f %%\n", rep2.corr_rate_axis[0],
                  rep2.corr_rate_axis[1], rep2.corr_rate_axis[2]);
    free(xa);
    free(xb);
    free(ea);
    free(eb);
    free(path);
    tf_dtw_ws_done(&ws);
    pair_done(&w);
}

/* The sweep: recorded sigmas lie on the d_sigma grid below sigma_max, and smoothing leaves
 * fewer extrema at the end of each axis's sweep than at its start. */
static void test_walk_free_sweep(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    tf_fill_params p;
    tf_fill_params_default(&p);
    p.paper_ref = (int)w.ref;
    tf_paper_step steps[512];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    rep.steps = steps;
    rep.cap_steps = 512;
    float out[20 * 3];
    uint32_t t1 = 26, t2 = 45;
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), 0);
    assert_true(rep.n_steps > 3 && rep.n_steps <= 512);
    int last_axis = -1;
    double prev_sigma = -1;
    uint32_t first_count[3] = {0, 0, 0}, last_count[3] = {0, 0, 0};
    int per_axis[3] = {0, 0, 0};
    for (size_t s = 0; s < rep.n_steps; s++) {
        const tf_paper_step *st = &steps[s];
        assert_true(st->axis >= last_axis && st->axis <= 2);
        if (st->axis != last_axis) {
            prev_sigma = -1;
            first_count[st->axis] = st->extrema;
        }
        /* The default d_sigma is 1 here (the window is 73 frames): whole numbers. */
        assert_true(st->sigma > prev_sigma && st->sigma == floor(st->sigma));
        assert_true(st->sigma <= p.sigma_max);
        assert_true(st->extrema >= 1 && st->matched <= st->extrema);
        /* Both counts at 1 end the axis's sweep. */
        if (st->extrema == 1)
            assert_true(s + 1 == rep.n_steps || steps[s + 1].axis != st->axis);
        last_count[st->axis] = st->extrema;
        per_axis[st->axis]++;
        last_axis = st->axis;
        prev_sigma = st->sigma;
    }
    for (size_t s = 0; s < rep.n_steps; s++)
        print_message("[%c s=%g %u/%u]%s", 'x' + steps[s].axis, steps[s].sigma, steps[s].matched,
                      steps[s].extrema, s + 1 == rep.n_steps || s % 8 == 7 ? "\n" : " ");
    /* Smoothing thins the extrema out along each axis's sweep. */
    int long_axes = 0;
    for (int k = 0; k < 3; k++)
        if (per_axis[k] >= 3) {
            long_axes++;
            assert_true(last_count[k] < first_count[k]);
        }
    assert_true(long_axes >= 1);

    /* A coarser step and a low ceiling: sigmas on the 2.5 grid, none above 10. */
    p.d_sigma = 2.5;
    p.sigma_max = 10;
    tf_fill_report rep2;
    memset(&rep2, 0, sizeof(rep2));
    rep2.steps = steps;
    rep2.cap_steps = 512;
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep2, NULL), 0);
    assert_true(rep2.n_steps >= 1);
    for (size_t s = 0; s < rep2.n_steps; s++) {
        assert_true(steps[s].sigma <= 10);
        assert_true(fmod(steps[s].sigma, 2.5) == 0);
    }
    /* sigma0 moves the start of the sweep. */
    p.sigma0 = 3;
    memset(&rep2, 0, sizeof(rep2));
    rep2.steps = steps;
    rep2.cap_steps = 512;
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep2, NULL), 0);
    for (size_t s = 0; s < rep2.n_steps; s++)
        assert_true(steps[s].sigma >= 3 && fmod(steps[s].sigma - 3, 2.5) == 0);
    pair_done(&w);
}

/* Naive and fast forms: the same report and the same fill. */
static void check_naive_fast(const tf_take *A, const tf_take *B, uint32_t m, uint32_t t1,
                             uint32_t t2, const tf_fill_params *base) {
    tf_fill_params p = *base;
    size_t len = t2 - t1 + 1;
    float *out[2];
    static tf_paper_step steps[2][1024];
    tf_fill_report rep[2];
    int rc[2];
    for (int nv = 0; nv < 2; nv++) {
        p.paper_naive = nv;
        out[nv] = malloc(len * 3 * sizeof(float));
        assert_non_null(out[nv]);
        memset(&rep[nv], 0, sizeof(rep[nv]));
        rep[nv].steps = steps[nv];
        rep[nv].cap_steps = 1024;
        rc[nv] = run_fill(A, B, m, t1, t2, &p, out[nv], &rep[nv], NULL);
    }
    assert_int_equal(rc[0], rc[1]);
    assert_int_equal(rc[0], 0);
    assert_int_equal(rep[0].refs[0], rep[1].refs[0]);
    assert_int_equal(rep[0].tier, rep[1].tier);
    assert_int_equal(rep[0].axis, rep[1].axis);
    assert_true(same_double(rep[0].sigma, rep[1].sigma));
    assert_true(same_double(rep[0].delta_t, rep[1].delta_t));
    assert_true(same_double(rep[0].corr_rate, rep[1].corr_rate));
    for (int k = 0; k < 3; k++)
        assert_true(same_double(rep[0].corr_rate_axis[k], rep[1].corr_rate_axis[k]));
    assert_int_equal(rep[0].t0, rep[1].t0);
    assert_int_equal(rep[0].t3, rep[1].t3);
    assert_true(rep[0].b_t0 == rep[1].b_t0 && rep[0].b_t3 == rep[1].b_t3);
    assert_true(rep[0].residual == rep[1].residual);
    assert_int_equal(rep[0].n_steps, rep[1].n_steps);
    size_t ns = rep[0].n_steps < 1024 ? rep[0].n_steps : 1024;
    for (size_t s = 0; s < ns; s++) {
        assert_true(steps[0][s].sigma == steps[1][s].sigma);
        assert_int_equal(steps[0][s].axis, steps[1][s].axis);
        assert_int_equal(steps[0][s].extrema, steps[1][s].extrema);
        assert_int_equal(steps[0][s].matched, steps[1][s].matched);
    }
    for (size_t i = 0; i < len * 3; i++)
        assert_true(fabs((double)out[0][i] - out[1][i]) <= 1e-6);
    free(out[0]);
    free(out[1]);
}

static void test_naive_equals_fast(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    tf_fill_params p;
    tf_fill_params_default(&p);
    rng_state = 77;
    for (int s = 0; s < 6; s++) {
        uint32_t len = s < 3 ? 30 : 15;
        uint32_t t1 = 1 + rng_next() % (w.a.n_frames - len - 2);
        p.paper_ref = s % 2 ? (int)w.ref : -1;
        check_naive_fast(&w.a, &w.b, w.m, t1, t1 + len - 1, &p);
    }
    pair_done(&w);

    /* A longer real pair, so the FFT smoothing and the pruned DTW do real work: the two
     * halves of the tennis serve take (its RSHO has gaps, so it is left out). */
    tf_take S, A, B;
    if (!load_take("TF_TESTDATA", "kinematics_tennis_serve_nan.c3d", &S))
        skip();
    tf_take_init(&A);
    tf_take_init(&B);
    assert_int_equal(tf_take_copy(&A, &S), 0);
    assert_int_equal(tf_take_copy(&B, &S), 0);
    assert_int_equal(tf_take_cut(&A, 0, 546, 1), 0);
    assert_int_equal(tf_take_cut(&B, 546, S.n_frames, 1), 0);
    uint32_t m = (uint32_t)find_marker(&A, "LSHO");
    tf_fill_params_default(&p);
    p.sigma_max = 200;
    check_naive_fast(&A, &B, m, 230, 279, &p);
    tf_take_done(&A);
    tf_take_done(&B);
    tf_take_done(&S);

    /* And the synthetic pair, long enough for both to matter more. */
    syn_take(&A, 1500, false);
    syn_take(&B, 1800, true);
    tf_fill_params_default(&p);
    p.sigma_max = 60;
    check_naive_fast(&A, &B, (uint32_t)find_marker(&A, "shoulder"), 350, 449, &p);
    tf_take_done(&A);
    tf_take_done(&B);
}

static void test_forced_reference(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    tf_fill_params p;
    tf_fill_params_default(&p);
    float out[30 * 3];
    tf_fill_report rep;
    uint32_t t1 = 20, t2 = 49;
    /* The paper's Table 1 contrast: a foot as the reference. It is honoured, and the
     * automatic choice differs from it. */
    long foot = find_marker(&w.a, "L.Toe.Tip");
    p.paper_ref = (int)foot;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), 0);
    assert_int_equal(rep.refs[0], (int)foot);
    print_message("forced L.Toe.Tip: %s\n", rep.why);
    p.paper_ref = -1;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), 0);
    print_message("automatic: %s\n", rep.why);
    assert_true(rep.refs[0] >= 0 && rep.refs[0] != (int)foot && rep.refs[0] != (int)w.m);

    /* m itself, or no such marker: argument errors. */
    p.paper_ref = (int)w.m;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), TF_E_ARG);
    assert_true(rep.why[0] != '\0');
    p.paper_ref = (int)w.a.n_markers + 3;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), TF_E_ARG);
    /* A reference hidden inside the window cannot serve. */
    tf_take_at(&w.a, 5, w.ref)[0] = NAN;
    tf_take_at(&w.a, 5, w.ref)[1] = NAN;
    tf_take_at(&w.a, 5, w.ref)[2] = NAN;
    p.paper_ref = (int)w.ref;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), TF_E_NOTFOUND);
    assert_true(strstr(rep.why, "Top.Head") != NULL);
    /* The automatic choice simply passes it over. */
    p.paper_ref = -1;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(run_fill(&w.a, &w.b, w.m, t1, t2, &p, out, &rep, NULL), 0);
    assert_true(rep.refs[0] != (int)w.ref);
    pair_done(&w);
}

static void test_errors(void **state) {
    (void)state;
    pair w;
    if (!load_walk(&w, "walk_free_01.trc", "walk_free_02.trc"))
        skip();
    tf_fill_params p;
    tf_fill_params_default(&p);
    float out[30 * 3];
    double pred[32 * 3];
    tf_fill_report rep;
    uint32_t t1 = 20, t2 = 49;
    int32_t *map = malloc(w.a.n_markers * sizeof(int32_t));
    assert_non_null(map);
    tf_fill_map_body(&w.a, tf_take_body_of(&w.a, w.m), &w.b, map);
    tf_take H;
    tf_take_init(&H);
    assert_int_equal(tf_take_copy(&H, &w.a), 0);
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++)
            tf_take_at(&H, f, w.m)[k] = NAN;

    /* No solo take: through the dispatcher and called directly. */
    tf_fill_job job = {&H, w.m, t1, t2, NULL, map, &p};
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_PAPER, &job, out, &rep), TF_E_ARG);
    assert_true(strstr(rep.why, "solo") != NULL);
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill_paper(&job, pred, &rep), TF_E_ARG);
    assert_true(strstr(rep.why, "solo") != NULL);

    /* m has no counterpart in B. */
    job.b = &w.b;
    map[w.m] = -1;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_PAPER, &job, out, &rep), TF_E_NOTFOUND);
    assert_true(strstr(rep.why, "R.Acromium") != NULL);
    print_message("unmapped: %s\n", rep.why);

    /* Nothing else mapped: no reference. */
    for (uint32_t i = 0; i < w.a.n_markers; i++)
        map[i] = i == w.m ? map[i] : -1;
    map[w.m] = (int32_t)tf_take_find(&w.b, "R.Acromium");
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_PAPER, &job, out, &rep), TF_E_NOTFOUND);
    assert_true(strstr(rep.why, "visible") != NULL);
    print_message("no reference: %s\n", rep.why);

    /* B's marker missing where the warp needs it. */
    tf_fill_map_body(&w.a, tf_take_body_of(&w.a, w.m), &w.b, map);
    uint32_t bm = (uint32_t)map[w.m];
    for (uint32_t f = 0; f < w.b.n_frames; f++)
        if (f > 10 && f < 65)
            for (int k = 0; k < 3; k++)
                tf_take_at(&w.b, f, bm)[k] = NAN;
    p.paper_ref = (int)w.ref;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_PAPER, &job, out, &rep), TF_E_NOTFOUND);
    assert_true(strstr(rep.why, "missing") != NULL);
    print_message("B missing: %s\n", rep.why);

    free(map);
    tf_take_done(&H);
    pair_done(&w);
}

/* ---- G9 tennis serves (shared data) ---- */

static void test_tennis_serves(void **state) {
    (void)state;
    tf_take S;
    if (!load_take("TF_SHARED_DATA", "kineticstoolkit/kinematics_tennis_serve.c3d", &S))
        skip();
    /* Cut at the midpoints between right-wrist height (z) peaks. */
    uint32_t w = (uint32_t)find_marker(&S, "RWRA"), peaks[8], np = 0;
    for (uint32_t f = 50; f + 50 < S.n_frames && np < 8; f++) {
        float z = tf_take_at(&S, f, w)[2];
        bool top = z > 1.5f;
        for (int d = -50; d <= 50 && top; d++)
            if (tf_take_at(&S, f + (uint32_t)d, w)[2] > z)
                top = false;
        if (top)
            peaks[np++] = f;
    }
    assert_int_equal(np, 5);
    uint32_t cut[6] = {0, 0, 0, 0, 0, S.n_frames};
    for (uint32_t i = 1; i < 5; i++)
        cut[i] = (peaks[i - 1] + peaks[i]) / 2;
    tf_take serve[5];
    for (int i = 0; i < 5; i++) {
        tf_take_init(&serve[i]);
        assert_int_equal(tf_take_copy(&serve[i], &S), 0);
        assert_int_equal(tf_take_cut(&serve[i], cut[i], cut[i + 1], 1), 0);
    }
    tf_fill_params p;
    tf_fill_params_default(&p);
    double r[16];
    int nr = 0;
    rng_state = 9;
    float out[50 * 3];
    for (int i = 0; i + 1 < 5; i++) {
        const tf_take *A = &serve[i], *B = &serve[i + 1];
        uint32_t m = (uint32_t)find_marker(A, "RSHO");
        for (int s = 0; s < 3; s++) {
            uint32_t t1 = 1 + rng_next() % (A->n_frames - 50 - 2);
            tf_fill_report rep;
            memset(&rep, 0, sizeof(rep));
            assert_int_equal(run_fill(A, B, m, t1, t1 + 49, &p, out, &rep, &r[nr]), 0);
            nr++;
        }
    }
    double med = median(r, (size_t)nr);
    print_message("tennis serves, RSHO 1 s: median %.1f mm over %d spans (paper column 124)\n",
                  med, nr);
    /* method.md, paper column for G9 at 1 s: 124 mm; bound 2x. */
    assert_true(med < 2 * 124.0);
    for (int i = 0; i < 5; i++)
        tf_take_done(&serve[i]);
    tf_take_done(&S);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_synthetic_known_warp),
        cmocka_unit_test(test_walk_free_rmse),
        cmocka_unit_test(test_walk_free_report),
        cmocka_unit_test(test_walk_free_rate_sigma0),
        cmocka_unit_test(test_walk_free_sweep),
        cmocka_unit_test(test_naive_equals_fast),
        cmocka_unit_test(test_forced_reference),
        cmocka_unit_test(test_errors),
        cmocka_unit_test(test_tennis_serves),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
