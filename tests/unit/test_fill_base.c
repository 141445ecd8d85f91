/* Unit tests for core/fill_base.c: the same-take baselines (linear, spline, rigid, pca),
 * run through the public tf_fill() so the seam ramp is included: exact answers on
 * synthetic motion, the error cases, and median RMSE on real walking data. */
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

#include "tf_error.h"
#include "tf_fill.h"

#define PI 3.14159265358979323846

/* ---- helpers ---- */

/* A synthetic take of one body with markers named M0, M1, ... and every sample NaN. */
static void make_take(tf_take *t, uint32_t frames, uint32_t markers) {
    tf_take_init(t);
    assert_int_equal(tf_take_alloc(t, frames, markers), 0);
    for (uint32_t i = 0; i < markers; i++) {
        char name[16];
        snprintf(name, sizeof(name), "M%u", i);
        t->names[i] = strdup(name);
        assert_non_null(t->names[i]);
    }
    assert_int_equal(tf_take_group_bodies(t, "synth"), 0);
    t->rate_hz = 100;
    strcpy(t->units, "mm");
}

static void set_point(tf_take *t, uint32_t f, uint32_t m, const double *p) {
    float *q = tf_take_at(t, f, m);
    for (int k = 0; k < 3; k++)
        q[k] = (float)p[k];
}

static void hide(tf_take *t, uint32_t m, uint32_t t1, uint32_t t2) {
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++)
            tf_take_at(t, f, m)[k] = NAN;
}

static tf_fill_job make_job(const tf_take *a, uint32_t m, uint32_t t1, uint32_t t2,
                            const tf_fill_params *p) {
    tf_fill_job j = {.a = a, .marker = m, .t1 = t1, .t2 = t2, .b = NULL, .b_map = NULL, .p = p};
    return j;
}

/* Largest coordinate error of the fill against the truth take. */
static double max_err(const float *fill, const tf_take *truth, uint32_t m, uint32_t t1,
                      uint32_t t2) {
    double e = 0;
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++) {
            double d = fabs((double)fill[(f - t1) * 3 + k] - tf_take_at(truth, f, m)[k]);
            if (!(d <= e))
                e = d;
        }
    return e;
}

/* RMS of the 3-D error over the span. */
static double rmse(const float *fill, const tf_take *truth, uint32_t m, uint32_t t1,
                   uint32_t t2) {
    double s = 0;
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++) {
            double d = (double)fill[(f - t1) * 3 + k] - tf_take_at(truth, f, m)[k];
            s += d * d;
        }
    return sqrt(s / (double)(t2 - t1 + 1));
}

static const tf_fill_method base_methods[] = {TF_FILL_LINEAR, TF_FILL_SPLINE, TF_FILL_RIGID,
                                              TF_FILL_PCA};
static const tf_fill_fn fns[] = {tf_fill_linear, tf_fill_spline, tf_fill_rigid, tf_fill_pca};
#define N_BASE (sizeof(base_methods) / sizeof(base_methods[0]))

/* ---- synthetic exactness ---- */

static void test_linear_straight_line(void **state) {
    (void)state;
    tf_take truth, a;
    make_take(&truth, 60, 2);
    for (uint32_t f = 0; f < 60; f++) {
        double p[3] = {100.0 + 3.5 * f, -250.0 - 1.25 * f, 900.0 + 0.5 * f};
        double q[3] = {0, 0, (double)f};
        set_point(&truth, f, 0, p);
        set_point(&truth, f, 1, q);
    }
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    hide(&a, 0, 12, 40);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = make_job(&a, 0, 12, 40, &p);
    float out[29 * 3];
    tf_fill_report rep;
    assert_int_equal(tf_fill(TF_FILL_LINEAR, &job, out, &rep), 0);
    assert_int_equal(rep.code, 0);
    assert_true(rep.seam_jump < 1e-9);
    assert_true(max_err(out, &truth, 0, 12, 40) < 1e-3);
    tf_take_done(&a);
    tf_take_done(&truth);
}

static void cubic_at(double f, double *p) {
    double u = f / 10.0;
    p[0] = 50.0 + 20.0 * u - 4.0 * u * u + 0.75 * u * u * u;
    p[1] = -300.0 + 2.0 * u * u - 0.5 * u * u * u;
    p[2] = 1000.0 - 35.0 * u + 1.5 * u * u * u;
}

static void test_spline_reproduces_cubic(void **state) {
    (void)state;
    tf_take truth, a;
    make_take(&truth, 70, 1);
    for (uint32_t f = 0; f < 70; f++) {
        double p[3];
        cubic_at((double)f, p);
        set_point(&truth, f, 0, p);
    }
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    tf_fill_params p;
    tf_fill_params_default(&p);
    /* A gap with the full 8 samples each side, and one near the start where the left side
     * has only 3. */
    const uint32_t spans[][2] = {{20, 45}, {3, 30}};
    for (size_t s = 0; s < 2; s++) {
        uint32_t t1 = spans[s][0], t2 = spans[s][1];
        hide(&a, 0, t1, t2);
        tf_fill_job job = make_job(&a, 0, t1, t2, &p);
        float out[70 * 3];
        tf_fill_report rep;
        assert_int_equal(tf_fill(TF_FILL_SPLINE, &job, out, &rep), 0);
        assert_true(rep.seam_jump < 1e-3);
        double e = max_err(out, &truth, 0, t1, t2);
        /* Full sides: exact to float storage. Three samples on the left: the natural end
         * condition is then near the gap and bends the fill slightly. */
        assert_true(e < (s == 0 ? 1e-3 : 5e-2));
        /* The straight line cannot do this: the test can tell the two apart. */
        assert_int_equal(tf_fill(TF_FILL_LINEAR, &job, out, &rep), 0);
        assert_true(max_err(out, &truth, 0, t1, t2) > 1.0);
        for (uint32_t f = t1; f <= t2; f++)
            memcpy(tf_take_at(&a, f, 0), tf_take_at(&truth, f, 0), 3 * sizeof(float));
    }
    tf_take_done(&a);
    tf_take_done(&truth);
}

/* Rotation by angle about a unit axis (Rodrigues), row-major. */
static void axis_angle(const double *axis, double ang, double *R) {
    double n = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
    double x = axis[0] / n, y = axis[1] / n, z = axis[2] / n, c = cos(ang), s = sin(ang),
           C = 1 - c;
    double M[9] = {c + x * x * C,     x * y * C - z * s, x * z * C + y * s,
                   y * x * C + z * s, c + y * y * C,     y * z * C - x * s,
                   z * x * C - y * s, z * y * C + x * s, c + z * z * C};
    memcpy(R, M, sizeof(M));
}

/* Markers 0..4 ride one rigid body (0 is the one to fill), 5..7 wobble relative to it
 * (they must not be picked as neighbours), 8 sits far away on nothing. */
static void rigid_scene(tf_take *t, uint32_t frames) {
    static const double local[5][3] = {
        {30, 10, -20}, {0, 0, 0}, {120, 0, 10}, {0, 90, -5}, {40, 30, 100}};
    make_take(t, frames, 9);
    for (uint32_t f = 0; f < frames; f++) {
        double u = (double)f / (double)frames, R[9];
        double axis[3] = {0.3 + u, 1.0 - 0.5 * u, 0.4 * sin(3 * u)};
        axis_angle(axis, 2.5 * sin(2 * PI * u) + 0.3 * u, R);
        double tr[3] = {500 + 800 * u, -200 + 300 * sin(4 * u), 1000 + 50 * cos(7 * u)};
        for (uint32_t i = 0; i < 8; i++) {
            double l[3];
            if (i < 5)
                memcpy(l, local[i], sizeof(l));
            else {
                /* Close to m but not rigid with it. */
                double wob = 60.0 * sin(9.0 * u * (double)i + (double)i);
                l[0] = 35.0 + wob;
                l[1] = 12.0 - 0.5 * wob;
                l[2] = -15.0 + 0.3 * wob * (double)(i - 4);
            }
            double p[3];
            for (int r = 0; r < 3; r++)
                p[r] = R[3 * r] * l[0] + R[3 * r + 1] * l[1] + R[3 * r + 2] * l[2] + tr[r];
            set_point(t, f, i, p);
        }
        double far[3] = {5000.0 * sin(u), -4000.0, 3000.0 * cos(5 * u)};
        set_point(t, f, 8, far);
    }
}

static void test_rigid_exact_on_rigid_cluster(void **state) {
    (void)state;
    tf_take truth, a;
    rigid_scene(&truth, 200);
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    hide(&a, 0, 60, 140);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = make_job(&a, 0, 60, 140, &p);
    float out[81 * 3];
    tf_fill_report rep;
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), 0);
    assert_int_equal(rep.method, TF_FILL_RIGID);
    assert_int_equal(rep.n_refs, 4);
    bool seen[9] = {false};
    for (uint32_t j = 0; j < rep.n_refs; j++) {
        assert_true(rep.refs[j] >= 1 && rep.refs[j] <= 4);
        seen[rep.refs[j]] = true;
    }
    assert_true(seen[1] && seen[2] && seen[3] && seen[4]);
    assert_int_equal(rep.refs[4], -1);
    /* Float storage limits the agreement to a few hundredths of a millimetre. */
    assert_true(rep.seam_jump < 1e-2);
    double e = max_err(out, &truth, 0, 60, 140);
    assert_true(e < 2e-2);
    assert_true(rep.why[0] != '\0');
    /* With three neighbours asked for, it still fits exactly. */
    p.n_neighbours = 3;
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), 0);
    assert_int_equal(rep.n_refs, 3);
    assert_true(max_err(out, &truth, 0, 60, 140) < 2e-2);
    /* m sliding on the body (skin motion): the two references now disagree, and each must
     * dominate at its own end, so the prediction meets A at both seams by itself. */
    p.n_neighbours = 4;
    for (uint32_t f = 0; f < 200; f++) {
        float *q = tf_take_at(&a, f, 0);
        if (q[0] == q[0])
            q[0] += 0.5f * (float)f;
    }
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), 0);
    assert_true(rep.seam_jump < 1e-2);
    double pred[83 * 3];
    assert_int_equal(tf_fill_rigid(&job, pred, &rep), 0);
    for (int k = 0; k < 3; k++) {
        assert_true(fabs(pred[k] - tf_take_at(&a, 59, 0)[k]) < 1e-2);
        assert_true(fabs(pred[82 * 3 + k] - tf_take_at(&a, 141, 0)[k]) < 1e-2);
    }
    tf_take_done(&a);
    tf_take_done(&truth);
}

/* Every marker an affine function of three latent signals: the data has rank 3, so the
 * PCA fill rebuilds the hidden marker exactly. */
static void test_pca_exact_on_low_rank_motion(void **state) {
    (void)state;
    tf_take truth, a;
    const uint32_t frames = 300, markers = 12;
    make_take(&truth, frames, markers);
    for (uint32_t f = 0; f < frames; f++) {
        double u = (double)f / 12.0;
        double z[3] = {sin(u), cos(1.7 * u), sin(0.6 * u + 1.0) * 0.8};
        for (uint32_t i = 0; i < markers; i++) {
            double p[3];
            for (int k = 0; k < 3; k++) {
                double base = 100.0 * i + 37.0 * k;
                p[k] = base + 80.0 * sin(i + 3.0 * k) * z[0] + 45.0 * cos(2.0 * i + k) * z[1] +
                       25.0 * sin(0.5 * i * k + 1.0) * z[2];
            }
            set_point(&truth, f, i, p);
        }
    }
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    hide(&a, 5, 100, 180);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = make_job(&a, 5, 100, 180, &p);
    float out[81 * 3];
    tf_fill_report rep;
    assert_int_equal(tf_fill(TF_FILL_PCA, &job, out, &rep), 0);
    assert_true(rep.seam_jump < 0.05);
    assert_true(max_err(out, &truth, 5, 100, 180) < 0.05);
    /* Spline over 81 frames of this motion is far off, so the check has teeth. */
    assert_int_equal(tf_fill(TF_FILL_SPLINE, &job, out, &rep), 0);
    assert_true(max_err(out, &truth, 5, 100, 180) > 5.0);
    tf_take_done(&a);
    tf_take_done(&truth);
}

/* ---- error cases ---- */

static void test_span_not_interior(void **state) {
    (void)state;
    tf_take a;
    rigid_scene(&a, 100);
    tf_fill_params p;
    tf_fill_params_default(&p);
    float out[100 * 3];
    tf_fill_report rep;
    for (size_t k = 0; k < N_BASE; k++) {
        tf_fill_method me = base_methods[k];
        /* At the start of the take. */
        hide(&a, 0, 0, 10);
        tf_fill_job job = make_job(&a, 0, 0, 10, &p);
        assert_int_equal(tf_fill(me, &job, out, &rep), TF_E_ARG);
        assert_int_equal(rep.code, TF_E_ARG);
        assert_true(rep.why[0] != '\0');
        /* The method's own entry point checks as well (auto calls it directly). */
        double pred[100 * 3];
        assert_int_equal(fns[k](&job, pred, &rep), TF_E_ARG);
        /* At the end of the take. */
        tf_take_done(&a);
        rigid_scene(&a, 100);
        hide(&a, 0, 90, 99);
        job = make_job(&a, 0, 90, 99, &p);
        assert_int_equal(tf_fill(me, &job, out, &rep), TF_E_ARG);
        /* A missing endpoint: the gap really runs from 40, not 41. */
        tf_take_done(&a);
        rigid_scene(&a, 100);
        hide(&a, 0, 40, 60);
        job = make_job(&a, 0, 41, 60, &p);
        assert_int_equal(tf_fill(me, &job, out, &rep), TF_E_ARG);
        assert_int_equal(fns[k](&job, pred, &rep), TF_E_ARG);
        job = make_job(&a, 0, 40, 59, &p);
        assert_int_equal(tf_fill(me, &job, out, &rep), TF_E_ARG);
        /* The proper span works. */
        job = make_job(&a, 0, 40, 60, &p);
        assert_int_equal(tf_fill(me, &job, out, &rep), 0);
        tf_take_done(&a);
        rigid_scene(&a, 100);
    }
    tf_take_done(&a);
}

static void test_region_hidden(void **state) {
    (void)state;
    tf_take a;
    rigid_scene(&a, 120);
    tf_fill_params p;
    tf_fill_params_default(&p);
    float out[120 * 3];
    tf_fill_report rep;
    /* Two neighbours hidden over part of the gap leave six: still fine. */
    hide(&a, 0, 40, 70);
    hide(&a, 1, 50, 55);
    hide(&a, 2, 45, 46);
    tf_fill_job job = make_job(&a, 0, 40, 70, &p);
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), 0);
    for (uint32_t j = 0; j < rep.n_refs; j++)
        assert_true(rep.refs[j] != 1 && rep.refs[j] != 2);
    /* Every other marker but two hidden somewhere in the gap: rigid cannot run. */
    for (uint32_t i = 1; i < 7; i++)
        hide(&a, i, 55 + i, 56 + i);
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), TF_E_NOTFOUND);
    assert_int_equal(rep.code, TF_E_NOTFOUND);
    assert_non_null(strstr(rep.why, "2 other markers"));
    /* The whole body region hidden: rigid and pca both report it, spline still runs. */
    for (uint32_t i = 1; i < 9; i++)
        hide(&a, i, 40, 70);
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), TF_E_NOTFOUND);
    assert_non_null(strstr(rep.why, "rigid needs 3"));
    assert_int_equal(tf_fill(TF_FILL_PCA, &job, out, &rep), TF_E_NOTFOUND);
    assert_true(rep.why[0] != '\0');
    assert_int_equal(tf_fill(TF_FILL_SPLINE, &job, out, &rep), 0);
    tf_take_done(&a);
}

static void test_pca_too_few_training_rows(void **state) {
    (void)state;
    tf_take a;
    rigid_scene(&a, 40);
    tf_fill_params p;
    tf_fill_params_default(&p);
    float out[40 * 3];
    tf_fill_report rep;
    /* m is seen on only three rows outside the gap (3, 4 and 37): too few to train on. */
    hide(&a, 0, 0, 0);
    hide(&a, 0, 5, 36);
    tf_fill_job job = make_job(&a, 0, 5, 36, &p);
    for (uint32_t f = 38; f < 40; f++)
        hide(&a, 0, f, f);
    hide(&a, 0, 1, 2);
    assert_int_equal(tf_fill(TF_FILL_PCA, &job, out, &rep), TF_E_NOTFOUND);
    assert_non_null(strstr(rep.why, "rows"));
    tf_take_done(&a);
}

/* ---- real data ---- */

/* method.md's reference medians (G5 walk_free, one marker hidden), mm, at 0.5 s and 1 s. */
static const struct {
    tf_fill_method method;
    double ref[2];
} g5_ref[] = {
    {TF_FILL_SPLINE, {15.9, 58.5}},
    {TF_FILL_PCA, {34.3, 99.7}},
    {TF_FILL_RIGID, {7.6, 23.3}},
};
#define MARGIN 2.0

static uint32_t lcg = 20240611u;
static uint32_t next_rand(void) {
    lcg = lcg * 1664525u + 1013904223u;
    return lcg >> 8;
}

static int cmp_double(const void *pa, const void *pb) {
    double a = *(const double *)pa, b = *(const double *)pb;
    return a < b ? -1 : a > b;
}

static double median_of(double *v, size_t n) {
    qsort(v, n, sizeof(*v), cmp_double);
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/* Hides each marker over fixed-seed spans of `len` frames where the truth is visible,
 * fills with every baseline, writes the median RMSE (mm) per method over its spans and
 * appends each span's RMSE to pool[method] from pool_at on. Returns the spans done. */
static size_t measure(const tf_take *truth, const char *const *names, size_t n_names,
                      uint32_t len, size_t spans, double *ret_median, double *const *pool,
                      size_t pool_at) {
    tf_take a;
    assert_int_equal(tf_take_copy(&a, truth), 0);
    tf_fill_params p;
    tf_fill_params_default(&p);
    double scale = strcmp(truth->units, "m") == 0 ? 1000.0 : 1.0;
    double *errs[N_BASE];
    for (size_t k = 0; k < N_BASE; k++) {
        errs[k] = malloc(n_names * spans * sizeof(double));
        assert_non_null(errs[k]);
    }
    float *out = malloc((size_t)len * 3 * sizeof(float));
    assert_non_null(out);
    size_t n = 0;
    assert_true(truth->n_frames >= len + 2);
    for (size_t q = 0; q < n_names; q++) {
        long mi = tf_take_find(truth, names[q]);
        assert_true(mi >= 0);
        uint32_t m = (uint32_t)mi;
        for (size_t s = 0, tries = 0; s < spans && tries < 1000; tries++) {
            uint32_t t1 = 1 + next_rand() % (truth->n_frames - len - 1);
            uint32_t t2 = t1 + len - 1;
            if (!tf_take_visible_over(truth, m, t1 - 1, t2 + 1))
                continue;
            hide(&a, m, t1, t2);
            tf_fill_job job = make_job(&a, m, t1, t2, &p);
            for (size_t k = 0; k < N_BASE; k++) {
                tf_fill_report rep;
                int r = tf_fill(base_methods[k], &job, out, &rep);
                if (r != 0)
                    print_message("%s %s %u..%u: %s\n", tf_fill_method_name(base_methods[k]),
                                  names[q], t1, t2, rep.why);
                assert_int_equal(r, 0);
                errs[k][n] = scale * rmse(out, truth, m, t1, t2);
            }
            for (uint32_t f = t1; f <= t2; f++)
                memcpy(tf_take_at(&a, f, m), tf_take_at(truth, f, m), 3 * sizeof(float));
            n++;
            s++;
        }
    }
    assert_true(n >= n_names * spans / 2);
    for (size_t k = 0; k < N_BASE; k++) {
        memcpy(pool[k] + pool_at, errs[k], n * sizeof(double));
        ret_median[k] = median_of(errs[k], n);
        free(errs[k]);
    }
    free(out);
    tf_take_done(&a);
    return n;
}

static size_t method_slot(tf_fill_method m) {
    for (size_t k = 0; k < N_BASE; k++)
        if (base_methods[k] == m)
            return k;
    fail();
    return 0;
}

/* The G5 takes are one gait cycle each (73-75 frames, 1.2 s), so a 1 s gap leaves only
 * 13-15 frames of context: t1 can take 12-14 positions. Pooling the three takes (as the
 * reference did: every G5 take served as take A) gives the median more distinct spans. */
static void test_walk_free_medians(void **state) {
    (void)state;
    static const char *const takes[] = {"walk_free_01.trc", "walk_free_02.trc",
                                        "walk_free_03.trc"};
    static const char *const names[] = {"R.Acromium", "R.Wrist.Lat", "L.Shank.Front",
                                        "Top.Head"};
    const double gap_s[2] = {0.5, 1.0};
    const size_t spans = 10;
    lcg = 20240611u;
    for (int g = 0; g < 2; g++) {
        double *all[N_BASE];
        size_t n = 0;
        for (size_t k = 0; k < N_BASE; k++) {
            all[k] = malloc(3 * 4 * spans * sizeof(double));
            assert_non_null(all[k]);
        }
        size_t loaded = 0;
        for (size_t f = 0; f < 3; f++) {
            tf_take truth;
            if (!load_take("TF_TESTDATA", takes[f], &truth))
                continue;
            loaded++;
            uint32_t len = (uint32_t)lround(gap_s[g] * truth.rate_hz);
            double med[N_BASE];
            size_t got = measure(&truth, names, 4, len, spans, med, all, n);
            n += got;
            print_message("%s, %.1f s (%u frames), median RMSE mm over %zu spans: linear %.1f, "
                          "spline %.1f, rigid %.1f, pca %.1f\n",
                          takes[f], gap_s[g], len, got, med[0], med[1], med[2], med[3]);
            tf_take_done(&truth);
        }
        if (!loaded) {
            for (size_t k = 0; k < N_BASE; k++)
                free(all[k]);
            skip();
            return;
        }
        double med[N_BASE];
        for (size_t k = 0; k < N_BASE; k++)
            med[k] = median_of(all[k], n);
        print_message("G5 pooled, %.1f s, median RMSE mm over %zu spans: linear %.1f, "
                      "spline %.1f, rigid %.1f, pca %.1f\n",
                      gap_s[g], n, med[0], med[1], med[2], med[3]);
        for (size_t k = 0; k < sizeof(g5_ref) / sizeof(g5_ref[0]); k++) {
            double got = med[method_slot(g5_ref[k].method)];
            double bound = MARGIN * g5_ref[k].ref[g];
            if (!(got < bound))
                print_message("%s at %.1f s: %.1f mm, bound %.1f\n",
                              tf_fill_method_name(g5_ref[k].method), gap_s[g], got, bound);
            assert_true(got < bound);
        }
        for (size_t k = 0; k < N_BASE; k++)
            free(all[k]);
    }
}

/* walk_free is one body: with every marker hidden over the span (a person covered by
 * another), rigid and pca have nothing to work from and say so. */
static void test_walk_free_region_hidden(void **state) {
    (void)state;
    tf_take a;
    if (!load_take("TF_TESTDATA", "walk_free_01.trc", &a)) {
        skip();
        return;
    }
    long m = tf_take_find(&a, "R.Wrist.Lat");
    assert_true(m >= 0);
    for (uint32_t i = 0; i < a.n_markers; i++)
        hide(&a, i, 20, 49);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = make_job(&a, (uint32_t)m, 20, 49, &p);
    float out[30 * 3];
    tf_fill_report rep;
    assert_int_equal(tf_fill(TF_FILL_RIGID, &job, out, &rep), TF_E_NOTFOUND);
    assert_non_null(strstr(rep.why, "only 0 other markers"));
    assert_int_equal(tf_fill(TF_FILL_PCA, &job, out, &rep), TF_E_NOTFOUND);
    assert_int_equal(tf_fill(TF_FILL_SPLINE, &job, out, &rep), 0);
    tf_take_done(&a);
}

/* Live: with window_only the method reads rows t0..t3 only, so filling the whole take gives
 * the same values, bit for bit, as filling a copy cut to the window. The daemon relies on
 * it: its job owns exactly that window, and `takefill fill --live` must agree with it. */
static void test_window_only_equals_cut_take(void **state) {
    (void)state;
    tf_take a;
    if (!load_take("TF_TESTDATA", "walk_free_01.trc", &a)) {
        skip();
        return;
    }
    long m = tf_take_find(&a, "R.Wrist.Lat");
    assert_true(m >= 0);
    hide(&a, (uint32_t)m, 30, 39);
    tf_fill_params live;
    tf_fill_params_live(&live, 2.0, 0.2, a.rate_hz); /* 12 frames: side min(2 * 9, 12) */
    assert_int_equal(live.context_max, 12);
    assert_true(live.window_only);
    tf_fill_job job = make_job(&a, (uint32_t)m, 30, 39, &live);
    uint32_t t0, t3;
    tf_fill_window(&job, &t0, &t3);
    assert_int_equal(t0, 18);
    assert_int_equal(t3, 51);
    tf_take cut;
    tf_take_init(&cut);
    assert_int_equal(tf_take_copy(&cut, &a), 0);
    assert_int_equal(tf_take_cut(&cut, t0, t3 + 1, 1), 0);
    tf_fill_params plain = live;
    plain.window_only = false;
    tf_fill_job cjob = make_job(&cut, (uint32_t)m, 30 - t0, 39 - t0, &plain);
    static const tf_fill_method all[] = {TF_FILL_LINEAR, TF_FILL_SPLINE, TF_FILL_RIGID,
                                         TF_FILL_PCA, TF_FILL_AUTO};
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++) {
        float w[30], c[30];
        tf_fill_report rw, rc;
        memset(&rw, 0, sizeof(rw));
        memset(&rc, 0, sizeof(rc));
        int e1 = tf_fill(all[i], &job, w, &rw), e2 = tf_fill(all[i], &cjob, c, &rc);
        assert_int_equal(e1, e2);
        if (e1 == 0)
            assert_memory_equal(w, c, sizeof(w));
        assert_int_equal(rw.method, rc.method);
    }
    tf_take_done(&cut);
    tf_take_done(&a);
}

static void test_live_params_and_method(void **state) {
    (void)state;
    tf_fill_params p;
    tf_fill_params_live(&p, 1.5, 2.0, 120.0);
    assert_true(p.k == 1.5 && p.context_max == 240 && p.window_only);
    tf_fill_params_live(&p, 2.0, 0.0, 120.0);
    assert_int_equal(p.context_max, 0); /* 0 = no cap, as fill.context_max_s says */
    tf_fill_params_live(&p, 2.0, 2.0, NAN);
    assert_int_equal(p.context_max, 0);
    assert_int_equal(tf_fill_live_method(TF_FILL_SOLO, 12, 12), TF_FILL_SPLINE);
    assert_int_equal(tf_fill_live_method(TF_FILL_SOLO, 13, 12), TF_FILL_SOLO);
    assert_int_equal(tf_fill_live_method(TF_FILL_AUTO, 1, 0), TF_FILL_AUTO);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_linear_straight_line),
        cmocka_unit_test(test_spline_reproduces_cubic),
        cmocka_unit_test(test_rigid_exact_on_rigid_cluster),
        cmocka_unit_test(test_pca_exact_on_low_rank_motion),
        cmocka_unit_test(test_span_not_interior),
        cmocka_unit_test(test_region_hidden),
        cmocka_unit_test(test_pca_too_few_training_rows),
        cmocka_unit_test(test_walk_free_medians),
        cmocka_unit_test(test_walk_free_region_hidden),
        cmocka_unit_test(test_window_only_equals_cut_take),
        cmocka_unit_test(test_live_params_and_method),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
