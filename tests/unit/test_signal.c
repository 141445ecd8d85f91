/* Unit tests for core/signal.c: Gaussian kernel, smoothing forms, extrema, correlation. */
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
#include "tf_signal.h"

/* ---- A real take as columns: x, y, z of every marker, frames as rows ---- */

typedef struct trc_cols {
    double *v; /* [frame][col] */
    size_t frames, cols;
} trc_cols;

static int load_trc(const char *dir_env, const char *name, trc_cols *out) {
    return load_take_values(dir_env, name, &out->v, &out->frames, &out->cols) ? 0 : -1;
}

static void column(const trc_cols *t, size_t c, double *x) {
    for (size_t i = 0; i < t->frames; i++)
        x[i] = t->v[i * t->cols + c];
}

static double range_of(const double *x, size_t n) {
    double lo = x[0], hi = x[0];
    for (size_t i = 1; i < n; i++) {
        if (x[i] < lo)
            lo = x[i];
        if (x[i] > hi)
            hi = x[i];
    }
    return hi - lo;
}

static double max_diff(const double *a, const double *b, size_t n) {
    double m = 0.0;
    for (size_t i = 0; i < n; i++)
        if (fabs(a[i] - b[i]) > m)
            m = fabs(a[i] - b[i]);
    return m;
}

/* A deterministic noisy two-tone signal far from 0, like a marker coordinate in mm. */
static void noisy_signal(double *x, size_t n, unsigned seed) {
    uint32_t s = seed;
    for (size_t i = 0; i < n; i++) {
        s = s * 1664525u + 1013904223u;
        double noise = ((double)(s >> 8) / 16777216.0 - 0.5) * 4.0;
        x[i] = 1200.0 + 150.0 * sin(0.013 * (double)i) + 40.0 * sin(0.071 * (double)i + 1.0) +
               noise;
    }
}

/* ---- Kernel ---- */

static void test_kernel_normalised(void **state) {
    (void)state;
    const double sig[] = {0.5, 1.0, 2.7, 10.0, 100.0, 500.0};
    for (size_t q = 0; q < sizeof(sig) / sizeof(sig[0]); q++) {
        size_t r;
        assert_int_equal(tf_gauss_radius(&(tf_gauss){sig[q], 0.0, TF_EDGE_REFLECT}, &r), 0);
        assert_int_equal(r, (size_t)floor(3.0 * sig[q]));
        double *k = malloc((2 * r + 1) * sizeof(double));
        size_t r2;
        assert_int_equal(
            tf_gauss_kernel(&(tf_gauss){sig[q], 0.0, TF_EDGE_REFLECT}, k, 2 * r + 1, &r2), 0);
        assert_int_equal(r2, r);
        double sum = 0.0;
        for (size_t i = 0; i < 2 * r + 1; i++)
            sum += k[i];
        assert_true(fabs(sum - 1.0) < 1e-13);
        for (size_t i = 0; i < r; i++) {
            assert_true(k[i] == k[2 * r - i]); /* symmetric */
            assert_true(k[i] < k[i + 1]);      /* rising to the centre */
            /* The shape is exp(-u^2 / 2 sigma^2) up to the normalisation. */
            double u = (double)r - (double)i;
            double want = exp(-u * u / (2.0 * sig[q] * sig[q]));
            assert_true(fabs(k[i] / k[r] - want) < 1e-12);
        }
        free(k);
    }
    size_t r;
    assert_int_equal(tf_gauss_radius(&(tf_gauss){1.0 / 3.0, 0.0, TF_EDGE_REFLECT}, &r), 0);
    assert_int_equal(r, 1);
    assert_int_equal(tf_gauss_radius(&(tf_gauss){0.0, 0.0, TF_EDGE_REFLECT}, &r), 0);
    assert_int_equal(r, 0);
    assert_int_equal(tf_gauss_radius(&(tf_gauss){-1.0, 0.0, TF_EDGE_REFLECT}, &r), TF_E_ARG);
    assert_int_equal(tf_gauss_radius(&(tf_gauss){NAN, 0.0, TF_EDGE_REFLECT}, &r), TF_E_ARG);
    assert_int_equal(tf_gauss_radius(&(tf_gauss){1e12, 0.0, TF_EDGE_REFLECT}, &r), TF_E_RANGE);
    double k[3];
    assert_int_equal(tf_gauss_kernel(&(tf_gauss){1.0, 0.0, TF_EDGE_REFLECT}, k, 3, &r),
                     TF_E_NOSPACE);
}

/* ---- Smoothing ---- */

typedef int (*smooth_fn)(tf_smooth_ws *, const double *, size_t, const tf_gauss *, double *);
static const smooth_fn forms[] = {tf_smooth_direct, tf_smooth_fft, tf_smooth};

static void test_sigma_zero_is_identity(void **state) {
    (void)state;
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    double x[200], y[200];
    noisy_signal(x, 200, 7);
    for (size_t f = 0; f < 3; f++) {
        for (int e = 0; e < 2; e++) {
            assert_int_equal(forms[f](&ws, x, 200, &(tf_gauss){0.0, 0.0, (tf_edge)e}, y), 0);
            assert_memory_equal(x, y, sizeof(x));
            /* sigma below 1/3 has radius 0: also a copy. */
            assert_int_equal(forms[f](&ws, x, 200, &(tf_gauss){0.3, 0.0, (tf_edge)e}, y), 0);
            assert_memory_equal(x, y, sizeof(x));
        }
    }
    /* In place. */
    memcpy(y, x, sizeof(x));
    assert_int_equal(tf_smooth(&ws, y, 200, &(tf_gauss){0.0, 0.0, TF_EDGE_REFLECT}, y), 0);
    assert_memory_equal(x, y, sizeof(x));
    tf_smooth_ws_done(&ws);
    tf_smooth_ws_done(&ws); /* twice is fine */
    tf_smooth_ws_done(NULL);
}

/* The reflect rule by hand: x[-k] = x[k], x[n-1+k] = x[n-1-k], folded again and again. */
static double reflected(const double *x, size_t n, long long i) {
    long long p = 2 * ((long long)n - 1);
    long long j = ((i % p) + p) % p;
    return x[j < (long long)n ? j : p - j];
}

static void test_reflect_edges(void **state) {
    (void)state;
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    const double x[3] = {1.0, 2.0, 4.0};
    double y[3];
    /* sigma = 2/3: r = 2. The extension around x[0] is 4 2 [1] 2 4. */
    double k[5];
    size_t r;
    assert_int_equal(tf_gauss_kernel(&(tf_gauss){2.0 / 3.0, 0.0, TF_EDGE_REFLECT}, k, 5, &r),
                     0);
    assert_int_equal(r, 2);
    double want0 = k[2] * 1.0 + k[1] * (2.0 + 2.0) + k[0] * (4.0 + 4.0);
    double want2 = k[2] * 4.0 + k[1] * (2.0 + 2.0) + k[0] * (1.0 + 1.0);
    for (size_t f = 0; f < 3; f++) {
        assert_int_equal(forms[f](&ws, x, 3, &(tf_gauss){2.0 / 3.0, 0.0, TF_EDGE_REFLECT}, y),
                         0);
        assert_true(fabs(y[0] - want0) < 1e-14);
        assert_true(fabs(y[2] - want2) < 1e-14);
    }
    /* Kernels far longer than the series: compare with the folding rule written out. */
    const double sig[] = {3.0, 10.0, 50.0};
    const double z[5] = {3.0, -1.0, 2.0, 7.0, 0.5};
    for (size_t q = 0; q < 3; q++) {
        double *g = malloc((6 * (size_t)sig[q] + 1) * sizeof(double));
        assert_int_equal(tf_gauss_kernel(&(tf_gauss){sig[q], 0.0, TF_EDGE_REFLECT}, g,
                                         6 * (size_t)sig[q] + 1, &r),
                         0);
        double want[5], got[5];
        for (long long i = 0; i < 5; i++) {
            double acc = 0.0;
            for (long long u = -(long long)r; u <= (long long)r; u++)
                acc += g[u + (long long)r] * reflected(z, 5, i + u);
            want[i] = acc;
        }
        for (size_t f = 0; f < 3; f++) {
            assert_int_equal(
                forms[f](&ws, z, 5, &(tf_gauss){sig[q], 0.0, TF_EDGE_REFLECT}, got), 0);
            assert_true(max_diff(got, want, 5) < 1e-12);
        }
        free(g);
    }
    /* One sample: constant. */
    double one = 5.0, out1;
    assert_int_equal(tf_smooth(&ws, &one, 1, &(tf_gauss){10.0, 0.0, TF_EDGE_REFLECT}, &out1),
                     0);
    assert_true(out1 == 5.0);
    tf_smooth_ws_done(&ws);
}

static void test_odd_edges(void **state) {
    (void)state;
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    double x[50], y[50];
    for (size_t i = 0; i < 50; i++)
        x[i] = 3.0 + 0.7 * (double)i;
    for (size_t f = 0; f < 3; f++) {
        /* A line stays the same line, even with a kernel 60 times the series. */
        assert_int_equal(forms[f](&ws, x, 50, &(tf_gauss){1000.0, 0.0, TF_EDGE_ODD}, y), 0);
        assert_true(max_diff(x, y, 50) < 1e-9);
    }
    /* A non-decreasing staircase stays non-decreasing, with its ends pinned. */
    for (size_t i = 0; i < 50; i++)
        x[i] = (double)(i / 7) + (i > 30 ? 10.0 : 0.0);
    for (size_t f = 0; f < 3; f++) {
        assert_int_equal(forms[f](&ws, x, 50, &(tf_gauss){6.0, 0.0, TF_EDGE_ODD}, y), 0);
        assert_true(fabs(y[0] - x[0]) < 1e-12);
        assert_true(fabs(y[49] - x[49]) < 1e-12);
        for (size_t i = 1; i < 50; i++)
            assert_true(y[i] >= y[i - 1] - 1e-12);
    }
    tf_smooth_ws_done(&ws);
}

static void test_fast_matches_direct_real(void **state) {
    (void)state;
    trc_cols t;
    if (load_trc("TF_TESTDATA", "walk_free_01.trc", &t) != 0) {
        skip();
        return;
    }
    assert_int_equal(t.frames, 73);
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    double *x = malloc(t.frames * sizeof(double)), *a = malloc(t.frames * sizeof(double)),
           *b = malloc(t.frames * sizeof(double)), *c = malloc(t.frames * sizeof(double));
    const double sig[] = {0.5, 1.0, 2.0, 5.0, 12.5, 40.0, 150.0, 500.0};
    for (size_t col = 0; col < t.cols; col += 7) {
        column(&t, col, x);
        double rg = range_of(x, t.frames);
        assert_true(rg > 0.0);
        for (size_t q = 0; q < sizeof(sig) / sizeof(sig[0]); q++) {
            for (int e = 0; e < 2; e++) {
                assert_int_equal(
                    tf_smooth_direct(&ws, x, t.frames, &(tf_gauss){sig[q], 0.0, (tf_edge)e}, a),
                    0);
                assert_int_equal(
                    tf_smooth_fft(&ws, x, t.frames, &(tf_gauss){sig[q], 0.0, (tf_edge)e}, b),
                    0);
                assert_int_equal(
                    tf_smooth(&ws, x, t.frames, &(tf_gauss){sig[q], 0.0, (tf_edge)e}, c), 0);
                assert_true(max_diff(a, b, t.frames) <= 1e-9 * rg);
                assert_true(max_diff(a, c, t.frames) <= 1e-9 * rg);
            }
        }
    }
    free(x);
    free(a);
    free(b);
    free(c);
    free(t.v);
    tf_smooth_ws_done(&ws);
}

static void test_fast_matches_direct_long(void **state) {
    (void)state;
    size_t n = 10000;
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    double *x = malloc(n * sizeof(double)), *a = malloc(n * sizeof(double)),
           *b = malloc(n * sizeof(double));
    noisy_signal(x, n, 11);
    double rg = range_of(x, n);
    const double sig[] = {1.0, 20.0, 100.0, 250.0, 500.0};
    double worst = 0.0;
    for (size_t q = 0; q < sizeof(sig) / sizeof(sig[0]); q++) {
        assert_int_equal(
            tf_smooth_direct(&ws, x, n, &(tf_gauss){sig[q], 0.0, TF_EDGE_REFLECT}, a), 0);
        assert_int_equal(tf_smooth_fft(&ws, x, n, &(tf_gauss){sig[q], 0.0, TF_EDGE_REFLECT}, b),
                         0);
        double dmax = max_diff(a, b, n) / rg;
        if (dmax > worst)
            worst = dmax;
        /* Smoothing does smooth: the output's range shrinks with sigma. */
        assert_true(range_of(a, n) <= rg);
    }
    assert_true(worst <= 1e-9);
    /* In place gives the same as out of place. */
    memcpy(a, x, n * sizeof(double));
    assert_int_equal(tf_smooth_fft(&ws, a, n, &(tf_gauss){100.0, 0.0, TF_EDGE_REFLECT}, a), 0);
    assert_int_equal(tf_smooth_fft(&ws, x, n, &(tf_gauss){100.0, 0.0, TF_EDGE_REFLECT}, b), 0);
    assert_memory_equal(a, b, n * sizeof(double));
    free(x);
    free(a);
    free(b);
    tf_smooth_ws_done(&ws);
}

static void test_smooth_rejects(void **state) {
    (void)state;
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    double x[4] = {1, 2, NAN, 4}, y[4];
    assert_int_equal(tf_smooth(&ws, x, 4, &(tf_gauss){1.0, 0.0, TF_EDGE_REFLECT}, y), TF_E_ARG);
    x[2] = 3;
    assert_int_equal(tf_smooth(&ws, x, 4, &(tf_gauss){-1.0, 0.0, TF_EDGE_REFLECT}, y),
                     TF_E_ARG);
    assert_int_equal(tf_smooth(&ws, x, 4, &(tf_gauss){1.0, 0.0, (tf_edge)7}, y), TF_E_ARG);
    assert_int_equal(tf_smooth(NULL, x, 4, &(tf_gauss){1.0, 0.0, TF_EDGE_REFLECT}, y),
                     TF_E_ARG);
    assert_int_equal(tf_smooth(&ws, x, 0, &(tf_gauss){1.0, 0.0, TF_EDGE_REFLECT}, y), 0);
    tf_smooth_ws_done(&ws);
}

/* ---- Extrema ---- */

static void expect_extrema(const double *x, size_t n, size_t count, const size_t *idx,
                           const int *kind) {
    tf_extremum e[16];
    assert_int_equal(tf_extrema(x, n, e, 16), count);
    for (size_t i = 0; i < count; i++) {
        assert_int_equal(e[i].index, idx[i]);
        assert_int_equal(e[i].kind, kind[i]);
    }
}

static void test_extrema_rules(void **state) {
    (void)state;
    const int MX = TF_EXTREMUM_MAX, MN = TF_EXTREMUM_MIN;
    {
        double x[] = {0, 1, 0, -1, 0};
        expect_extrema(x, 5, 2, (size_t[]){1, 3}, (int[]){MX, MN});
    }
    {
        double x[] = {0, 1, 1, 1, 0}; /* plateau: once, at its middle */
        expect_extrema(x, 5, 1, (size_t[]){2}, (int[]){MX});
    }
    {
        double x[] = {0, 1, 1, 0}; /* even plateau: middle rounded down */
        expect_extrema(x, 4, 1, (size_t[]){1}, (int[]){MX});
    }
    {
        double x[] = {5, 2, 2, 2, 2, 3, 3, 9}; /* a min plateau and a step */
        expect_extrema(x, 8, 1, (size_t[]){2}, (int[]){MN});
    }
    {
        double x[] = {1, 1, 0, 2, 2}; /* runs touching the ends are never extrema */
        expect_extrema(x, 5, 1, (size_t[]){2}, (int[]){MN});
    }
    {
        double x[] = {0, NAN, 0, 1, 0}; /* next to NaN: not an extremum */
        expect_extrema(x, 5, 1, (size_t[]){3}, (int[]){MX});
    }
    {
        double x[] = {3, 3, 3};
        assert_int_equal(tf_extrema(x, 3, NULL, 0), 0);
        assert_int_equal(tf_extrema(x, 2, NULL, 0), 0);
    }
    /* The count is the total even when the list is short. */
    double x[] = {0, 1, 0, 1, 0, 1, 0};
    tf_extremum e[2] = {{99, 0}, {99, 0}};
    assert_int_equal(tf_extrema(x, 7, e, 1), 5);
    assert_int_equal(e[0].index, 1);
    assert_int_equal(e[1].index, 99);
}

/* Scale-space causality on real data. Sweeps sigma over one series and counts the steps
 * where the number of extrema rose, and by how much at most. */
typedef struct sweep_stats {
    size_t steps, rises, worst;
} sweep_stats;

static void sweep_counts(tf_smooth_ws *ws, const double *x, size_t n, double trunc, double step,
                         double top, sweep_stats *st) {
    double *y = malloc(n * sizeof(double));
    size_t prev = tf_extrema(x, n, NULL, 0);
    for (double s = step; s <= top; s += step) {
        assert_int_equal(tf_smooth(ws, x, n, &(tf_gauss){s, trunc, TF_EDGE_REFLECT}, y), 0);
        size_t c = tf_extrema(y, n, NULL, 0);
        if (c > prev) {
            st->rises++;
            if (c - prev > st->worst)
                st->worst = c - prev;
        }
        prev = c;
        st->steps++;
    }
    free(y);
}

static void test_extrema_never_rise_real(void **state) {
    (void)state;
    trc_cols t;
    if (load_trc("TF_TESTDATA", "walk_free_01.trc", &t) != 0) {
        skip();
        return;
    }
    tf_smooth_ws ws;
    tf_smooth_ws_init(&ws);
    double *x = malloc(t.frames * sizeof(double));
    sweep_stats wide = {0, 0, 0}, paper = {0, 0, 0};
    size_t raw_total = 0;
    for (size_t col = 0; col < t.cols; col++) {
        column(&t, col, x);
        raw_total += tf_extrema(x, t.frames, NULL, 0);
        sweep_counts(&ws, x, t.frames, 6.0, 0.25, 40.0, &wide);
        sweep_counts(&ws, x, t.frames, 0.0, 0.25, 40.0, &paper);
    }
    assert_true(raw_total > t.cols); /* the data do have extrema to lose */
    assert_true(wide.steps > 10000);
    /* Truncated at 6 sigma: never a rise. */
    assert_int_equal(wide.rises, 0);
    /* At the method's 3 sigma the cut breaks the property, but rarely and by little
     * (measured: 61 of 19680 steps, by at most 3). */
    assert_true(paper.rises * 100 < paper.steps);
    assert_true(paper.worst <= 3);
    free(x);
    free(t.v);
    /* A longer real take when the shared data are there. */
    trc_cols s;
    if (load_trc("TF_SHARED_DATA", "btkdata/SprintMotion.trc", &s) == 0) {
        double *z = malloc(s.frames * sizeof(double));
        sweep_stats st = {0, 0, 0};
        for (size_t col = 0; col < s.cols; col += 5) {
            column(&s, col, z);
            int ok = 1;
            for (size_t i = 0; i < s.frames; i++)
                ok &= isfinite(z[i]) != 0;
            if (ok)
                sweep_counts(&ws, z, s.frames, 6.0, 2.0, 150.0, &st);
        }
        assert_true(st.steps > 0);
        assert_int_equal(st.rises, 0);
        free(z);
        free(s.v);
    }
    tf_smooth_ws_done(&ws);
}

/* ---- Correlation ---- */

static void test_pearson(void **state) {
    (void)state;
    double x[] = {1, 2, 3, 4}, y[] = {2, 1, 4, 3}, r;
    assert_int_equal(tf_pearson(x, 1, y, 1, 4, &r), 0);
    assert_true(fabs(r - 0.6) < 1e-15);
    double z[] = {3, 5, 7, 9}; /* 2x + 1 */
    assert_int_equal(tf_pearson(x, 1, z, 1, 4, &r), 0);
    assert_true(fabs(r - 1.0) < 1e-15);
    double w[] = {-1, -2, -3, -4};
    assert_int_equal(tf_pearson(x, 1, w, 1, 4, &r), 0);
    assert_true(fabs(r + 1.0) < 1e-15);
    /* NaN pairs drop out, whatever the other side holds. */
    double xn[] = {1, NAN, 2, 3, 1e300, 4}, yn[] = {2, -7, 1, 4, NAN, 3};
    assert_int_equal(tf_pearson(xn, 1, yn, 1, 6, &r), 0);
    assert_true(fabs(r - 0.6) < 1e-15);
    /* Strides, and a big offset that the one-pass formula would not survive. */
    double xs[8] = {1e9 + 1, 0, 1e9 + 2, 0, 1e9 + 3, 0, 1e9 + 4, 0};
    assert_int_equal(tf_pearson(xs, 2, y, 1, 4, &r), 0);
    assert_true(fabs(r - 0.6) < 1e-12);
    double c[] = {5, 5, 5, 5};
    assert_int_equal(tf_pearson(x, 1, c, 1, 4, &r), TF_E_RANGE);
    assert_int_equal(tf_pearson(x, 1, y, 1, 1, &r), TF_E_RANGE);
    assert_int_equal(tf_pearson(x, 0, y, 1, 4, &r), TF_E_ARG);
    /* xyz: the mean over the axes with a defined r (z is constant here). */
    double a[12], b[12];
    for (int i = 0; i < 4; i++) {
        a[3 * i] = x[i];
        b[3 * i] = y[i];
        a[3 * i + 1] = x[i];
        b[3 * i + 1] = z[i];
        a[3 * i + 2] = 1.0;
        b[3 * i + 2] = (double)i;
    }
    assert_int_equal(tf_pearson_xyz(a, b, 4, &r), 0);
    assert_true(fabs(r - 0.8) < 1e-15);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_kernel_normalised),
        cmocka_unit_test(test_sigma_zero_is_identity),
        cmocka_unit_test(test_reflect_edges),
        cmocka_unit_test(test_odd_edges),
        cmocka_unit_test(test_fast_matches_direct_real),
        cmocka_unit_test(test_fast_matches_direct_long),
        cmocka_unit_test(test_smooth_rejects),
        cmocka_unit_test(test_extrema_rules),
        cmocka_unit_test(test_extrema_never_rise_real),
        cmocka_unit_test(test_pearson),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
