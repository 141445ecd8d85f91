/* Unit tests for core/geom.c: Kabsch/Umeyama fits, cubic splines and gap fill, Jacobi
 * eigen-decomposition and PCA, with known answers. */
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
#include "tf_geom.h"

#define PI 3.14159265358979323846

static uint32_t rng = 777;
static double urand(void) {
    rng = rng * 1664525u + 1013904223u;
    return (double)(rng >> 8) / 16777216.0;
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

static double det3(const double *R) {
    return R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
           R[2] * (R[3] * R[7] - R[4] * R[6]);
}

static double max_abs_diff(const double *a, const double *b, size_t n) {
    double m = 0.0;
    for (size_t i = 0; i < n; i++)
        if (fabs(a[i] - b[i]) > m)
            m = fabs(a[i] - b[i]);
    return m;
}

static void transform(const double *R, double s, const double *t, const double *in, size_t n,
                      double *out) {
    for (size_t k = 0; k < n; k++)
        for (int r = 0; r < 3; r++)
            out[3 * k + r] = s * (R[3 * r] * in[3 * k] + R[3 * r + 1] * in[3 * k + 1] +
                                  R[3 * r + 2] * in[3 * k + 2]) +
                             t[r];
}

/* ---- Fits ---- */

static void test_kabsch_recovers_rotation(void **state) {
    (void)state;
    const double axes[][3] = {{0, 0, 1}, {1, 2, 3}, {-1, 0.5, 0.2}, {0.3, -0.9, 0.1}};
    const double angles[] = {0.0, 0.3, 1.7, PI, 1e-7};
    double src[30], dst[30];
    for (size_t q = 0; q < 30; q++)
        src[q] = 400.0 * (urand() - 0.5) + (q % 3 == 2 ? 1000.0 : 0.0);
    for (size_t ax = 0; ax < 4; ax++) {
        for (size_t an = 0; an < 5; an++) {
            double R0[9], t0[3] = {120.5, -3000.0, 45.25};
            axis_angle(axes[ax], angles[an], R0);
            transform(R0, 1.0, t0, src, 10, dst);
            tf_xform x;
            assert_int_equal(tf_fit_xform(src, dst, NULL, 10, TF_FIT_RIGID, &x), 0);
            assert_true(max_abs_diff(x.R, R0, 9) < 1e-12);
            assert_true(max_abs_diff(x.t, t0, 3) < 1e-9);
            assert_true(x.s == 1.0);
            assert_true(x.rms < 1e-9);
            assert_int_equal(x.n_used, 10);
            /* Umeyama recovers the scale as well. */
            double s0 = 0.37 + 0.5 * (double)an;
            transform(R0, s0, t0, src, 10, dst);
            assert_int_equal(tf_fit_xform(src, dst, NULL, 10, TF_FIT_SIMILARITY, &x), 0);
            assert_true(fabs(x.s - s0) < 1e-12);
            assert_true(max_abs_diff(x.R, R0, 9) < 1e-12);
            assert_true(max_abs_diff(x.t, t0, 3) < 1e-9);
            assert_true(x.rms < 1e-9);
            /* Applying the fit maps src onto dst; the inverse maps back. */
            double o[30], back[30];
            tf_xform_apply(&x, src, 10, o);
            assert_true(max_abs_diff(o, dst, 30) < 1e-9);
            tf_xform inv;
            assert_int_equal(tf_xform_invert(&x, &inv), 0);
            memcpy(back, o, sizeof(o));
            tf_xform_apply(&inv, back, 10, back); /* in place */
            assert_true(max_abs_diff(back, src, 30) < 1e-9);
        }
    }
}

static void test_fit_with_noise_weights_and_gaps(void **state) {
    (void)state;
    double src[36], dst[36], w[12];
    double R0[9], t0[3] = {1, 2, 3}, axis[3] = {0.2, 1, -0.4};
    axis_angle(axis, 0.8, R0);
    for (size_t q = 0; q < 36; q++)
        src[q] = 200.0 * (urand() - 0.5);
    transform(R0, 1.0, t0, src, 12, dst);
    for (size_t k = 0; k < 12; k++)
        w[k] = 1.0;
    /* An outlier with weight 0 and a pair with a NaN drop out of the fit. */
    dst[3 * 5] += 500.0;
    w[5] = 0.0;
    src[3 * 7 + 1] = NAN;
    tf_xform x;
    assert_int_equal(tf_fit_xform(src, dst, w, 12, TF_FIT_RIGID, &x), 0);
    assert_int_equal(x.n_used, 10);
    assert_true(max_abs_diff(x.R, R0, 9) < 1e-12);
    assert_true(x.rms < 1e-9);
    /* Unweighted, the outlier pulls the fit and shows in the residual. */
    assert_int_equal(tf_fit_xform(src, dst, NULL, 12, TF_FIT_RIGID, &x), 0);
    assert_int_equal(x.n_used, 11);
    assert_true(x.rms > 50.0);
    /* Weight 2 is the same as the pair twice. */
    double s2[39], d2[39], w2[13];
    memcpy(s2, src, sizeof(src));
    memcpy(d2, dst, sizeof(dst));
    memcpy(s2 + 36, src + 6, 3 * sizeof(double));
    memcpy(d2 + 36, dst + 6, 3 * sizeof(double));
    for (size_t k = 0; k < 13; k++)
        w2[k] = 1.0;
    tf_xform a, b;
    assert_int_equal(tf_fit_xform(s2, d2, w2, 13, TF_FIT_RIGID, &a), 0);
    for (size_t k = 0; k < 12; k++)
        w[k] = k == 2 ? 2.0 : 1.0;
    assert_int_equal(tf_fit_xform(src, dst, w, 12, TF_FIT_RIGID, &b), 0);
    assert_true(max_abs_diff(a.R, b.R, 9) < 1e-12);
    assert_true(max_abs_diff(a.t, b.t, 3) < 1e-9);
    assert_true(fabs(a.rms - b.rms) < 1e-9);
    /* Translation only: the centroid difference. */
    double ps[9] = {0, 0, 0, 2, 0, 0, 0, 2, 0}, pd[9] = {1, 1, 1, 3, 1, 1, 1, 3, 1};
    assert_int_equal(tf_fit_xform(ps, pd, NULL, 3, TF_FIT_TRANSLATION, &x), 0);
    assert_true(x.t[0] == 1.0 && x.t[1] == 1.0 && x.t[2] == 1.0 && x.rms < 1e-15);
    assert_true(x.R[0] == 1.0 && x.R[1] == 0.0 && x.R[4] == 1.0 && x.s == 1.0);
    assert_int_equal(tf_fit_xform(ps, pd, NULL, 1, TF_FIT_TRANSLATION, &x), 0);
    /* Too few pairs, coincident sources, bad arguments. */
    tf_xform keep;
    tf_xform_identity(&keep);
    keep.rms = 42.0;
    assert_int_equal(tf_fit_xform(ps, pd, NULL, 2, TF_FIT_RIGID, &keep), TF_E_RANGE);
    double same[9] = {1, 1, 1, 1, 1, 1, 1, 1, 1};
    assert_int_equal(tf_fit_xform(same, pd, NULL, 3, TF_FIT_RIGID, &keep), TF_E_RANGE);
    assert_int_equal(tf_fit_xform(ps, pd, NULL, 3, (tf_fit_kind)9, &keep), TF_E_ARG);
    assert_true(keep.rms == 42.0);
}

static void test_fit_reflection_guard(void **state) {
    (void)state;
    /* Points on the axes, spread a > b > c: mirroring z is best undone by no rotation at
     * all, so against dst = R0 F src + t0 (F mirrors z) the best proper fit is R0, with
     * the z points off by 2c each: rms = sqrt(2 (2c)^2 / 6). */
    const double a = 300, b = 200, c = 20;
    double src[18] = {a, 0, 0, -a, 0, 0, 0, b, 0, 0, -b, 0, 0, 0, c, 0, 0, -c};
    double mir[18], dst[18];
    for (size_t k = 0; k < 6; k++) {
        mir[3 * k] = src[3 * k];
        mir[3 * k + 1] = src[3 * k + 1];
        mir[3 * k + 2] = -src[3 * k + 2];
    }
    double R0[9], t0[3] = {10, 20, 30}, axis[3] = {1, 1, 0};
    axis_angle(axis, 0.6, R0);
    transform(R0, 1.0, t0, mir, 6, dst);
    tf_xform x;
    assert_int_equal(tf_fit_xform(src, dst, NULL, 6, TF_FIT_RIGID, &x), 0);
    assert_true(fabs(det3(x.R) - 1.0) < 1e-12);
    assert_true(max_abs_diff(x.R, R0, 9) < 1e-9);
    assert_true(fabs(x.rms - sqrt(8.0 * c * c / 6.0)) < 1e-9);
    /* R stays orthonormal. */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double dot = 0;
            for (int k = 0; k < 3; k++)
                dot += x.R[3 * i + k] * x.R[3 * j + k];
            assert_true(fabs(dot - (i == j ? 1.0 : 0.0)) < 1e-12);
        }
    /* A fully mirrored random cloud still gets a rotation, and no rotation does better. */
    double s[30], d[30];
    for (size_t q = 0; q < 30; q++)
        s[q] = urand() - 0.5;
    for (size_t k = 0; k < 10; k++) {
        d[3 * k] = -s[3 * k];
        d[3 * k + 1] = s[3 * k + 1];
        d[3 * k + 2] = s[3 * k + 2];
    }
    assert_int_equal(tf_fit_xform(s, d, NULL, 10, TF_FIT_RIGID, &x), 0);
    assert_true(fabs(det3(x.R) - 1.0) < 1e-12);
    for (int trial = 0; trial < 200; trial++) {
        double ax[3] = {urand() - 0.5, urand() - 0.5, urand() - 0.5}, R[9], o[30];
        axis_angle(ax, urand() * PI, R);
        tf_xform y = x;
        memcpy(y.R, R, sizeof(R));
        /* Best translation for this R is the centroid difference. */
        double cs[3] = {0, 0, 0}, cd[3] = {0, 0, 0};
        for (size_t k = 0; k < 10; k++)
            for (int r = 0; r < 3; r++) {
                cs[r] += s[3 * k + r] / 10;
                cd[r] += d[3 * k + r] / 10;
            }
        for (int r = 0; r < 3; r++)
            y.t[r] = cd[r] - (R[3 * r] * cs[0] + R[3 * r + 1] * cs[1] + R[3 * r + 2] * cs[2]);
        tf_xform_apply(&y, s, 10, o);
        double e2 = 0;
        for (size_t q = 0; q < 30; q++)
            e2 += (o[q] - d[q]) * (o[q] - d[q]);
        assert_true(sqrt(e2 / 10) >= x.rms - 1e-12);
    }
}

/* ---- Splines ---- */

static double cubic(double t) { return 0.5 * t * t * t - 2.0 * t * t + 3.0 * t - 7.0; }

static void test_spline_reproduces_cubic(void **state) {
    (void)state;
    double t[9] = {0.0, 0.7, 1.1, 2.5, 3.0, 4.2, 5.9, 6.0, 8.0}, y[9], m[9], work[27];
    for (size_t i = 0; i < 9; i++)
        y[i] = cubic(t[i]);
    assert_int_equal(tf_spline_fit(t, y, 9, TF_SPLINE_NOT_A_KNOT, m, work), 0);
    double x[200], out[200];
    for (size_t k = 0; k < 200; k++)
        x[k] = -1.0 + 10.0 * (double)k / 199.0; /* also a little outside the knots */
    tf_spline_eval(t, y, m, 9, TF_SPLINE_NOT_A_KNOT, x, 200, out);
    for (size_t k = 0; k < 200; k++)
        assert_true(fabs(out[k] - cubic(x[k])) < 1e-9);
    /* Second derivatives are the cubic's own. */
    for (size_t i = 0; i < 9; i++)
        assert_true(fabs(m[i] - (3.0 * t[i] - 4.0)) < 1e-9);
    /* n = 4 (both end rows eliminated into one 2x2 system) and n = 3 (a parabola). */
    assert_int_equal(tf_spline_fit(t, y, 4, TF_SPLINE_NOT_A_KNOT, m, work), 0);
    tf_spline_eval(t, y, m, 4, TF_SPLINE_NOT_A_KNOT, x, 200, out);
    for (size_t k = 0; k < 200; k++)
        assert_true(fabs(out[k] - cubic(x[k])) < 1e-9);
    double py[3];
    for (size_t i = 0; i < 3; i++)
        py[i] = 2.0 * t[i] * t[i] - t[i] + 1.0;
    assert_int_equal(tf_spline_fit(t, py, 3, TF_SPLINE_NOT_A_KNOT, m, work), 0);
    for (size_t k = 0; k < 200; k++) {
        tf_spline_eval(t, py, m, 3, TF_SPLINE_NOT_A_KNOT, x + k, 1, out);
        assert_true(fabs(out[0] - (2.0 * x[k] * x[k] - x[k] + 1.0)) < 1e-9);
    }
    /* The natural spline through (0,0), (1,1), (2,0): m1 = -3, s(0.5) = 0.6875. */
    double nt[3] = {0, 1, 2}, ny[3] = {0, 1, 0}, v = 0.5, o1;
    assert_int_equal(tf_spline_fit(nt, ny, 3, TF_SPLINE_NATURAL, m, work), 0);
    assert_true(fabs(m[1] + 3.0) < 1e-15 && m[0] == 0.0 && m[2] == 0.0);
    tf_spline_eval(nt, ny, m, 3, TF_SPLINE_NATURAL, &v, 1, &o1);
    assert_true(fabs(o1 - 0.6875) < 1e-15);
    /* Natural and Catmull-Rom reproduce a line; Catmull-Rom a parabola on even knots
     * away from the one-sided ends. */
    double lt[6] = {0, 1, 2, 3, 4, 5}, ly[6], qy[6];
    for (size_t i = 0; i < 6; i++) {
        ly[i] = 3.0 - 0.5 * lt[i];
        qy[i] = lt[i] * lt[i];
    }
    for (int kind = 0; kind < 3; kind += 2) {
        assert_int_equal(tf_spline_fit(lt, ly, 6, (tf_spline_kind)kind, m, work), 0);
        for (double z = -0.5; z < 5.5; z += 0.1) {
            tf_spline_eval(lt, ly, m, 6, (tf_spline_kind)kind, &z, 1, &o1);
            assert_true(fabs(o1 - (3.0 - 0.5 * z)) < 1e-12);
        }
    }
    assert_int_equal(tf_spline_fit(lt, qy, 6, TF_SPLINE_CATMULL_ROM, m, NULL), 0);
    for (double z = 1.0; z <= 4.0; z += 0.05) {
        tf_spline_eval(lt, qy, m, 6, TF_SPLINE_CATMULL_ROM, &z, 1, &o1);
        assert_true(fabs(o1 - z * z) < 1e-12);
    }
    /* Knots must increase. */
    double bt[3] = {0, 1, 1};
    assert_int_equal(tf_spline_fit(bt, ny, 3, TF_SPLINE_NATURAL, m, work), TF_E_ARG);
    assert_int_equal(tf_spline_fit(nt, ny, 3, TF_SPLINE_NATURAL, m, NULL), TF_E_ARG);
}

static void test_spline_fill_gaps(void **state) {
    (void)state;
    const size_t n = 300;
    double *truth = malloc(n * sizeof(double)), *in = malloc(n * sizeof(double)),
           *out = malloc(n * sizeof(double));
    /* A smooth coordinate at 120 Hz: a 1.2 s period motion of 100 mm amplitude. */
    for (size_t i = 0; i < n; i++)
        truth[i] = 800.0 + 100.0 * sin(2 * PI * (double)i / 144.0) +
                   20.0 * sin(2 * PI * (double)i / 50.0);
    memcpy(in, truth, n * sizeof(double));
    for (size_t i = 0; i < 5; i++)
        in[i] = NAN; /* leading: stays */
    for (size_t i = 30; i < 42; i++)
        in[i] = NAN; /* 0.1 s gap over a peak */
    in[43] = NAN;    /* a second run right after, one visible sample between */
    in[44] = NAN;
    for (size_t i = 200; i < 260; i++)
        in[i] = NAN; /* 0.5 s: longer than max_gap, stays */
    in[n - 1] = NAN; /* trailing: stays */
    double work[TF_SPLINE_FILL_WORK(4)];
    size_t filled = 0;
    assert_int_equal(tf_spline_fill(in, out, n, 1, 4, 20, TF_SPLINE_NOT_A_KNOT, work,
                                    TF_SPLINE_FILL_WORK(4), &filled),
                     0);
    assert_int_equal(filled, 14);
    double worst = 0.0;
    for (size_t i = 30; i < 45; i++)
        if (fabs(out[i] - truth[i]) > worst)
            worst = fabs(out[i] - truth[i]);
    /* The cubic-spline error bound (5/384) h^4 max|f''''| (Hall 1968), with h = 13 the
     * widest knot spacing (29 to 42): about 2 mm. */
    double w1 = 2 * PI / 144.0, w2 = 2 * PI / 50.0;
    double m4 = 100.0 * pow(w1, 4) + 20.0 * pow(w2, 4);
    assert_true(worst <= 5.0 / 384.0 * pow(13.0, 4) * m4);
    double lin = 0.0, spl = 0.0;
    for (size_t i = 30; i < 42; i++) {
        double l = in[29] + (in[42] - in[29]) * ((double)i - 29.0) / 13.0;
        if (fabs(l - truth[i]) > lin)
            lin = fabs(l - truth[i]);
        if (fabs(out[i] - truth[i]) > spl)
            spl = fabs(out[i] - truth[i]);
    }
    assert_true(spl * 4.0 < lin); /* measured: 0.41 against 2.1 mm */
    for (size_t i = 0; i < 5; i++)
        assert_true(isnan(out[i]));
    for (size_t i = 200; i < 260; i++)
        assert_true(isnan(out[i]));
    assert_true(isnan(out[n - 1]));
    for (size_t i = 5; i < 30; i++)
        assert_true(out[i] == in[i]);
    /* The second run's spline uses only samples that were visible in `in`: 39..41 are
     * not among its left samples (they were NaN), 42 and 29..27 are. */
    double tt[8] = {27, 28, 29, 42, 45, 46, 47, 48}, yy[8], mm[8], ww[24], o2[2];
    for (size_t k = 0; k < 8; k++)
        yy[k] = in[(size_t)tt[k]];
    assert_int_equal(tf_spline_fit(tt, yy, 8, TF_SPLINE_NOT_A_KNOT, mm, ww), 0);
    double xs[2] = {43, 44};
    tf_spline_eval(tt, yy, mm, 8, TF_SPLINE_NOT_A_KNOT, xs, 2, o2);
    assert_true(out[43] == o2[0] && out[44] == o2[1]);
    /* Strided (x, y, z interleaved), each axis on its own. */
    double *xyz = malloc(3 * n * sizeof(double)), *oxyz = malloc(3 * n * sizeof(double));
    for (size_t i = 0; i < n; i++)
        for (int c = 0; c < 3; c++)
            xyz[3 * i + c] = c == 1 ? in[i] : truth[i];
    assert_int_equal(tf_spline_fill(xyz + 1, oxyz + 1, n, 3, 4, 20, TF_SPLINE_NOT_A_KNOT, work,
                                    TF_SPLINE_FILL_WORK(4), &filled),
                     0);
    for (size_t i = 0; i < n; i++)
        assert_true(oxyz[3 * i + 1] == out[i] || (isnan(oxyz[3 * i + 1]) && isnan(out[i])));
    assert_int_equal(tf_spline_fill(in, out, n, 1, 4, 0, TF_SPLINE_NATURAL, work,
                                    TF_SPLINE_FILL_WORK(4) - 1, &filled),
                     TF_E_ARG);
    free(xyz);
    free(oxyz);
    free(truth);
    free(in);
    free(out);
}

/* ---- Eigen and PCA ---- */

static void check_eig(const double *A, size_t d, const double *vals, const double *vecs,
                      double tol) {
    for (size_t k = 0; k < d; k++) {
        if (k)
            assert_true(vals[k] <= vals[k - 1]);
        for (size_t r = 0; r < d; r++) {
            double av = 0.0;
            for (size_t c = 0; c < d; c++)
                av += A[r * d + c] * vecs[k * d + c];
            assert_true(fabs(av - vals[k] * vecs[k * d + r]) < tol);
        }
        for (size_t l = 0; l <= k; l++) {
            double dot = 0.0;
            for (size_t c = 0; c < d; c++)
                dot += vecs[k * d + c] * vecs[l * d + c];
            assert_true(fabs(dot - (k == l ? 1.0 : 0.0)) < 1e-12);
        }
    }
}

static void test_sym_eig(void **state) {
    (void)state;
    double a[4] = {2, 1, 1, 2}, vals[2], vecs[4];
    assert_int_equal(tf_sym_eig(a, 2, vals, vecs), 0);
    assert_true(fabs(vals[0] - 3.0) < 1e-15 && fabs(vals[1] - 1.0) < 1e-15);
    assert_true(fabs(vecs[0] - sqrt(0.5)) < 1e-15 && fabs(vecs[1] - sqrt(0.5)) < 1e-15);
    /* A random symmetric 200 x 200 (the PCA size for 67 markers). */
    const size_t d = 200;
    double *A = malloc(d * d * sizeof(double)), *W = malloc(d * d * sizeof(double));
    double *V = malloc(d * d * sizeof(double)), *L = malloc(d * sizeof(double));
    double trace = 0.0;
    for (size_t r = 0; r < d; r++)
        for (size_t c = 0; c <= r; c++) {
            A[r * d + c] = A[c * d + r] = urand() - 0.5;
            if (r == c)
                trace += A[r * d + r];
        }
    memcpy(W, A, d * d * sizeof(double));
    assert_int_equal(tf_sym_eig(W, d, L, V), 0);
    check_eig(A, d, L, V, 1e-10);
    double sum = 0.0;
    for (size_t k = 0; k < d; k++)
        sum += L[k];
    assert_true(fabs(sum - trace) < 1e-10);
    free(A);
    free(W);
    free(V);
    free(L);
    double bad[1] = {NAN}, v1, e1;
    assert_int_equal(tf_sym_eig(bad, 1, &v1, &e1), TF_E_ARG);
}

static void test_pca_known_covariance(void **state) {
    (void)state;
    /* x = mean + U diag(sqrt(lambda)) z over the 8 sign patterns z in {-1,1}^3: mean
     * exactly `mean`, covariance U diag(lambda) U^T * 8/7 (divisor 7). */
    const double lambda[3] = {9.0, 4.0, 0.25}, mean[3] = {100, -50, 7};
    double U[9], axis[3] = {1, -2, 0.5};
    axis_angle(axis, 0.9, U); /* columns of U are the principal axes */
    double x[24];
    for (int p = 0; p < 8; p++) {
        double z[3] = {p & 1 ? 1.0 : -1.0, p & 2 ? 1.0 : -1.0, p & 4 ? 1.0 : -1.0};
        for (int r = 0; r < 3; r++) {
            double v = mean[r];
            for (int c = 0; c < 3; c++)
                v += U[3 * r + c] * sqrt(lambda[c]) * z[c];
            x[3 * p + r] = v;
        }
    }
    double mu[3], vals[3], vecs[9], work[9];
    size_t rows;
    assert_int_equal(tf_pca(x, 8, 3, mu, vals, vecs, work, &rows), 0);
    assert_int_equal(rows, 8);
    assert_true(max_abs_diff(mu, mean, 3) < 1e-12);
    for (int k = 0; k < 3; k++) {
        assert_true(fabs(vals[k] - lambda[k] * 8.0 / 7.0) < 1e-12);
        double dot = 0;
        for (int r = 0; r < 3; r++)
            dot += vecs[3 * k + r] * U[3 * r + k];
        assert_true(fabs(fabs(dot) - 1.0) < 1e-12);
    }
    /* Rows with a NaN drop out. */
    double x2[27];
    memcpy(x2, x, sizeof(x));
    x2[24] = 1e9;
    x2[25] = NAN;
    x2[26] = 0;
    double cov[9];
    assert_int_equal(tf_covariance(x2, 9, 3, mu, cov, &rows), 0);
    assert_int_equal(rows, 8);
    assert_true(max_abs_diff(mu, mean, 3) < 1e-12);
    assert_int_equal(tf_covariance(x, 1, 3, mu, cov, &rows), TF_E_RANGE);
}

static void test_pca_reconstruct(void **state) {
    (void)state;
    /* Frames on a 2-D plane in R^6: two hidden coordinates come back exactly with k = 2. */
    const size_t n = 40, d = 6;
    double basis[2][6] = {{1, 0, 2, -1, 0.5, 3}, {0, 1, -1, 2, 1, 0}},
           off[6] = {5, 4, 3, 2, 1, 0};
    double *x = malloc(n * d * sizeof(double));
    for (size_t i = 0; i < n; i++) {
        double u = sin(0.3 * (double)i), v = cos(0.17 * (double)i);
        for (size_t j = 0; j < d; j++)
            x[i * d + j] = off[j] + u * basis[0][j] + v * basis[1][j];
    }
    double mu[6], vals[6], vecs[36], work[36];
    assert_int_equal(tf_pca(x, n, d, mu, vals, vecs, work, NULL), 0);
    assert_true(vals[2] < 1e-12 * vals[0]);
    double f[6], truth[6], w[6];
    memcpy(truth, x + 7 * d, sizeof(truth));
    memcpy(f, truth, sizeof(f));
    f[1] = NAN;
    f[4] = NAN;
    assert_int_equal(tf_pca_reconstruct(mu, vecs, d, 2, f, w), 0);
    assert_true(max_abs_diff(f, truth, 6) < 1e-9);
    /* Too few visible entries for k: untouched, TF_E_RANGE. */
    double g[6] = {NAN, NAN, NAN, NAN, NAN, 1.0};
    assert_int_equal(tf_pca_reconstruct(mu, vecs, d, 2, g, w), TF_E_RANGE);
    assert_true(isnan(g[0]) && g[5] == 1.0);
    free(x);
}

/* A real take: walk_free_01 (41 markers, 73 frames). One marker is hidden in one frame and
 * rebuilt from the PCA of the other 72 frames. */
static int load_trc(const char *name, double **ret, size_t *frames, size_t *cols) {
    return load_take_values("TF_TESTDATA", name, ret, frames, cols) ? 0 : -1;
}

static void test_pca_real_take(void **state) {
    (void)state;
    double *v;
    size_t frames, d;
    if (load_trc("walk_free_01.trc", &v, &frames, &d) != 0) {
        skip();
        return;
    }
    assert_int_equal(d, 123);
    const size_t hold = 36;
    double *train = malloc((frames - 1) * d * sizeof(double));
    for (size_t i = 0, k = 0; i < frames; i++)
        if (i != hold)
            memcpy(train + (k++) * d, v + i * d, d * sizeof(double));
    double *mu = malloc(d * sizeof(double)), *vals = malloc(d * sizeof(double));
    double *vecs = malloc(d * d * sizeof(double)), *work = malloc(d * d * sizeof(double));
    assert_int_equal(tf_pca(train, frames - 1, d, mu, vals, vecs, work, NULL), 0);
    /* Gait is low-dimensional: a handful of components hold nearly all the variance. */
    double total = 0.0, top = 0.0;
    for (size_t k = 0; k < d; k++) {
        total += vals[k];
        if (k < 10)
            top += vals[k];
    }
    assert_true(top > 0.99 * total);
    /* Hide each marker in turn; a 10-component rebuild lands within a few mm where the
     * mean frame alone is off by hundreds. */
    double worst = 0.0, worst_mean = 0.0, w[110];
    for (size_t mk = 0; mk < d / 3; mk++) {
        double f[123];
        memcpy(f, v + hold * d, sizeof(f));
        for (int c = 0; c < 3; c++)
            f[3 * mk + c] = NAN;
        assert_int_equal(tf_pca_reconstruct(mu, vecs, d, 10, f, w), 0);
        double e2 = 0.0, m2 = 0.0;
        for (int c = 0; c < 3; c++) {
            double t = v[hold * d + 3 * mk + c];
            e2 += (f[3 * mk + c] - t) * (f[3 * mk + c] - t);
            m2 += (mu[3 * mk + c] - t) * (mu[3 * mk + c] - t);
        }
        if (sqrt(e2) > worst)
            worst = sqrt(e2);
        if (sqrt(m2) > worst_mean)
            worst_mean = sqrt(m2);
    }
    assert_true(worst < 10.0);
    assert_true(worst_mean > 100.0);
    free(train);
    free(mu);
    free(vals);
    free(vecs);
    free(work);
    free(v);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_kabsch_recovers_rotation),
        cmocka_unit_test(test_fit_with_noise_weights_and_gaps),
        cmocka_unit_test(test_fit_reflection_guard),
        cmocka_unit_test(test_spline_reproduces_cubic),
        cmocka_unit_test(test_spline_fill_gaps),
        cmocka_unit_test(test_sym_eig),
        cmocka_unit_test(test_pca_known_covariance),
        cmocka_unit_test(test_pca_reconstruct),
        cmocka_unit_test(test_pca_real_take),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
