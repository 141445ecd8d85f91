/* Unit tests for core/dtw.c: classic, banded, subsequence and multivariate DTW, and the
 * path-to-mapping helper, on signals with known answers. */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "tf_dtw.h"
#include "tf_error.h"

#define PI 3.14159265358979323846

static uint32_t rng = 12345;
static double urand(void) {
    rng = rng * 1664525u + 1013904223u;
    return (double)(rng >> 8) / 16777216.0;
}

/* A smooth test signal with some structure at two scales. */
static double f(double t) {
    return sin(2 * PI * t / 90.0) + 0.5 * sin(2 * PI * t / 31.0 + 0.4);
}

/* Checks that a classic path runs from (0,0) to (n-1,m-1) by unit steps, and returns the
 * sum of the local costs along it. */
static double check_classic_path(const tf_dtw_pair *p, size_t len, const double *a, size_t n,
                                 const double *b, size_t m) {
    assert_true(len >= (n > m ? n : m) && len <= n + m - 1);
    assert_int_equal(p[0].i, 0);
    assert_int_equal(p[0].j, 0);
    assert_int_equal(p[len - 1].i, n - 1);
    assert_int_equal(p[len - 1].j, m - 1);
    double sum = fabs(a[0] - b[0]);
    for (size_t k = 1; k < len; k++) {
        size_t di = p[k].i - p[k - 1].i, dj = p[k].j - p[k - 1].j;
        assert_true(p[k].i >= p[k - 1].i && p[k].j >= p[k - 1].j);
        assert_true(di <= 1 && dj <= 1 && di + dj >= 1);
        sum += fabs(a[p[k].i] - b[p[k].j]);
    }
    return sum;
}

static void test_identical_cost_zero(void **state) {
    (void)state;
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    double a[100];
    for (size_t i = 0; i < 100; i++)
        a[i] = f((double)i);
    tf_dtw_pair p[199];
    tf_dtw_result r;
    assert_int_equal(tf_dtw(&ws, a, 100, a, 100, 1, TF_DTW_NO_BAND, p, 199, &r), 0);
    assert_true(r.cost == 0.0);
    assert_int_equal(r.path_len, 100);
    for (size_t i = 0; i < 100; i++) {
        assert_int_equal(p[i].i, i);
        assert_int_equal(p[i].j, i);
    }
    assert_int_equal(r.cells, 100 * 100);
    /* Cost only gives the same. */
    tf_dtw_result r2;
    assert_int_equal(tf_dtw(&ws, a, 100, a, 100, 1, TF_DTW_NO_BAND, NULL, 0, &r2), 0);
    assert_true(r2.cost == 0.0 && r2.path_len == 0);
    /* All costs tie on a constant: the documented order (diagonal, then (i-1,j), then
     * (i,j-1)) decides the path. */
    double z[5] = {0, 0, 0, 0, 0};
    assert_int_equal(tf_dtw(&ws, z, 3, z, 5, 1, TF_DTW_NO_BAND, p, 199, &r), 0);
    const tf_dtw_pair want[5] = {{0, 0}, {0, 1}, {0, 2}, {1, 3}, {2, 4}};
    assert_int_equal(r.path_len, 5);
    assert_memory_equal(p, want, sizeof(want));
    assert_int_equal(tf_dtw(&ws, z, 5, z, 3, 1, TF_DTW_NO_BAND, p, 199, &r), 0);
    const tf_dtw_pair want2[5] = {{0, 0}, {1, 0}, {2, 0}, {3, 1}, {4, 2}};
    assert_memory_equal(p, want2, sizeof(want2));
    tf_dtw_ws_done(&ws);
    tf_dtw_ws_done(&ws);
    tf_dtw_ws_done(NULL);
}

/* b is a sampled with the warp w(t) = t + A sin(pi t / (n-1)): b[w(t)] = a[t]. The path
 * must follow j = w(i). */
static double warp(double t, double A, size_t n) {
    return t + A * sin(PI * t / (double)(n - 1));
}

static double unwarp(double j, double A, size_t n) {
    double lo = 0.0, hi = (double)(n - 1);
    for (int it = 0; it < 80; it++) {
        double mid = 0.5 * (lo + hi);
        if (warp(mid, A, n) < j)
            lo = mid;
        else
            hi = mid;
    }
    return 0.5 * (lo + hi);
}

static void test_recovers_known_warp(void **state) {
    (void)state;
    const size_t n = 400;
    const double A = 40.0; /* up to 40 frames of shift, slope 1 +- 0.31 */
    double *a = malloc(n * sizeof(double)), *b = malloc(n * sizeof(double));
    for (size_t i = 0; i < n; i++) {
        a[i] = f((double)i);
        b[i] = f(unwarp((double)i, A, n));
    }
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    tf_dtw_pair *p = malloc((2 * n - 1) * sizeof(*p));
    tf_dtw_result r;
    assert_int_equal(tf_dtw(&ws, a, n, b, n, 1, TF_DTW_NO_BAND, p, 2 * n - 1, &r), 0);
    double sum = check_classic_path(p, r.path_len, a, n, b, n);
    assert_true(fabs(sum - r.cost) <= 1e-9 * (1.0 + r.cost));
    /* The mapping follows the warp within a frame or two everywhere. */
    double *map = malloc(n * sizeof(double));
    assert_int_equal(tf_dtw_path_map(p, r.path_len, n, 0.0, NULL, map), 0);
    double worst = 0.0, mean = 0.0;
    for (size_t i = 0; i < n; i++) {
        double e = fabs(map[i] - warp((double)i, A, n));
        if (e > worst)
            worst = e;
        mean += e / (double)n;
    }
    assert_true(worst <= 2.0);
    assert_true(mean <= 0.6);
    /* Far from the identity: the warp is really there to be found. */
    assert_true(fabs(map[n / 2] - (double)(n / 2)) > 30.0);
    /* A smoothed mapping stays non-decreasing and keeps its ends. */
    tf_smooth_ws sws;
    tf_smooth_ws_init(&sws);
    double *sm = malloc(n * sizeof(double));
    assert_int_equal(tf_dtw_path_map(p, r.path_len, n, 5.0, &sws, sm), 0);
    for (size_t i = 1; i < n; i++)
        assert_true(sm[i] >= sm[i - 1]);
    assert_true(fabs(sm[0] - map[0]) < 1e-9 && fabs(sm[n - 1] - map[n - 1]) < 1e-9);
    double sworst = 0.0;
    for (size_t i = 0; i < n; i++)
        if (fabs(sm[i] - warp((double)i, A, n)) > sworst)
            sworst = fabs(sm[i] - warp((double)i, A, n));
    assert_true(sworst <= 2.0);
    tf_smooth_ws_done(&sws);
    free(sm);
    free(map);
    free(p);
    free(a);
    free(b);
    tf_dtw_ws_done(&ws);
}

static void test_band_forms(void **state) {
    (void)state;
    const size_t n = 150, m = 190;
    double *a = malloc(n * sizeof(double)), *b = malloc(m * sizeof(double));
    for (size_t i = 0; i < n; i++)
        a[i] = f((double)i * 1.1) + 0.05 * urand();
    for (size_t j = 0; j < m; j++)
        b[j] = f((double)j * 0.87 + 3.0) + 0.05 * urand();
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    tf_dtw_pair *p0 = malloc((n + m) * sizeof(*p0)), *p1 = malloc((n + m) * sizeof(*p1));
    tf_dtw_result full, r;
    assert_int_equal(tf_dtw(&ws, a, n, b, m, 1, TF_DTW_NO_BAND, p0, n + m, &full), 0);
    check_classic_path(p0, full.path_len, a, n, b, m);
    /* A band as wide as the series is the full matrix: same cost, same path. */
    assert_int_equal(tf_dtw(&ws, a, n, b, m, 1, m, p1, n + m, &r), 0);
    assert_true(r.cost == full.cost);
    assert_int_equal(r.path_len, full.path_len);
    assert_memory_equal(p0, p1, full.path_len * sizeof(*p0));
    /* Wide enough to hold the optimal path (measured from it): still the same. */
    size_t need = 0;
    for (size_t k = 0; k < full.path_len; k++) {
        long long dev = llabs((long long)p0[k].i * (long long)(m - 1) -
                              (long long)p0[k].j * (long long)(n - 1));
        size_t w = (size_t)((dev + (long long)(m - 1) - 1) / (long long)(m - 1));
        if (w > need)
            need = w;
    }
    assert_true(need < m / 2);
    assert_int_equal(tf_dtw(&ws, a, n, b, m, 1, need, p1, n + m, &r), 0);
    assert_true(r.cost == full.cost);
    assert_memory_equal(p0, p1, full.path_len * sizeof(*p0));
    assert_true(r.cells < full.cells);
    /* Narrower bands cost more (or the same) and keep their path in the band. */
    double prev = full.cost;
    for (size_t w = need; w-- > 1;) {
        assert_int_equal(tf_dtw(&ws, a, n, b, m, 1, w, p1, n + m, &r), 0);
        assert_true(r.cost >= prev);
        prev = r.cost;
        check_classic_path(p1, r.path_len, a, n, b, m);
        for (size_t k = 0; k < r.path_len; k++)
            assert_true((size_t)llabs((long long)p1[k].i * (long long)(m - 1) -
                                      (long long)p1[k].j * (long long)(n - 1)) <= w * (m - 1));
        /* Cost only, same figure in O(m) memory. */
        tf_dtw_result c;
        assert_int_equal(tf_dtw(&ws, a, n, b, m, 1, w, NULL, 0, &c), 0);
        assert_true(c.cost == r.cost);
    }
    /* Band 0 with n = m is the diagonal: the sum of |a_i - b_i|. */
    double diag = 0.0;
    for (size_t i = 0; i < n; i++)
        diag += fabs(a[i] - b[i]);
    assert_int_equal(tf_dtw(&ws, a, n, b, n, 1, 0, p1, 2 * n, &r), 0);
    assert_true(fabs(r.cost - diag) < 1e-9);
    assert_int_equal(r.path_len, n);
    /* Band 0 with n != m holds no path here. */
    assert_int_equal(tf_dtw(&ws, a, 3, b, 5, 1, 0, p1, 7, &r), TF_E_RANGE);
    free(p0);
    free(p1);
    free(a);
    free(b);
    tf_dtw_ws_done(&ws);
}

static void test_multivariate_matches_1d(void **state) {
    (void)state;
    const size_t n = 120, m = 100;
    double a1[120], b1[100], a3[360], b3[300];
    for (size_t i = 0; i < n; i++) {
        a1[i] = f((double)i) + 0.1 * urand();
        a3[3 * i] = 0.0;
        a3[3 * i + 1] = a1[i];
        a3[3 * i + 2] = 0.0;
    }
    for (size_t j = 0; j < m; j++) {
        b1[j] = f((double)j * 1.2) + 0.1 * urand();
        b3[3 * j] = 0.0;
        b3[3 * j + 1] = b1[j];
        b3[3 * j + 2] = 0.0;
    }
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    tf_dtw_pair p1[220], p3[220];
    tf_dtw_result r1, r3;
    /* The Euclidean cost of (0, x, 0) is |x| bit for bit, so d = 3 must equal d = 1. */
    size_t bands[] = {TF_DTW_NO_BAND, 10};
    for (size_t q = 0; q < 2; q++) {
        assert_int_equal(tf_dtw(&ws, a1, n, b1, m, 1, bands[q], p1, 220, &r1), 0);
        assert_int_equal(tf_dtw(&ws, a3, n, b3, m, 3, bands[q], p3, 220, &r3), 0);
        assert_true(r1.cost == r3.cost);
        assert_int_equal(r1.path_len, r3.path_len);
        assert_memory_equal(p1, p3, r1.path_len * sizeof(p1[0]));
    }
    tf_dtw_subseq_opts o = {TF_DTW_LB_ALL, 0};
    assert_int_equal(tf_dtw_subseq(&ws, b1, 60, a1, n, 1, &o, p1, 60, &r1), 0);
    assert_int_equal(tf_dtw_subseq(&ws, b3, 60, a3, n, 3, &o, p3, 60, &r3), 0);
    assert_true(r1.cost == r3.cost && r1.b_start == r3.b_start && r1.b_end == r3.b_end);
    assert_memory_equal(p1, p3, 60 * sizeof(p1[0]));
    /* A real 3-D cost: (3,4,0) against the origin costs 5 per cell. */
    double pa[6] = {3, 4, 0, 3, 4, 0}, pb[3] = {0, 0, 0};
    assert_int_equal(tf_dtw(&ws, pa, 2, pb, 1, 3, TF_DTW_NO_BAND, NULL, 0, &r3), 0);
    assert_true(fabs(r3.cost - 10.0) < 1e-15);
    tf_dtw_ws_done(&ws);
}

/* ---- Subsequence ---- */

/* Independent reference: the subsequence recurrence of tf_dtw.h over the full matrix. */
static double ref_subseq(const double *a, size_t n, const double *b, size_t m, size_t *rs,
                         size_t *re) {
    double *D = malloc(n * m * sizeof(double));
    size_t *S = malloc(n * m * sizeof(size_t));
    for (size_t i = 0; i < n; i++)
        for (size_t j = 0; j < m; j++) {
            double c = fabs(a[i] - b[j]), best = INFINITY;
            size_t st = 0;
            if (i == 0) {
                best = c;
                st = j;
            } else {
                if (j >= 1 && D[(i - 1) * m + j - 1] + c < best) {
                    best = D[(i - 1) * m + j - 1] + c;
                    st = S[(i - 1) * m + j - 1];
                }
                if (j >= 2 && D[(i - 1) * m + j - 2] + c < best) {
                    best = D[(i - 1) * m + j - 2] + c;
                    st = S[(i - 1) * m + j - 2];
                }
                if (i >= 2 && j >= 1) {
                    double v = (D[(i - 2) * m + j - 1] + fabs(a[i - 1] - b[j])) + c;
                    if (v < best) {
                        best = v;
                        st = S[(i - 2) * m + j - 1];
                    }
                }
            }
            D[i * m + j] = best;
            S[i * m + j] = st;
        }
    double best = INFINITY;
    size_t e = 0;
    for (size_t j = 0; j < m; j++)
        if (D[(n - 1) * m + j] < best) {
            best = D[(n - 1) * m + j];
            e = j;
        }
    *rs = S[(n - 1) * m + e];
    *re = e;
    free(D);
    free(S);
    return best;
}

/* A subsequence path: one pair per a index, j steps of 0, 1 or 2, a 0 only right after
 * a 1 (the (2,1) step), inside [b_start, b_end]. Returns its cost. */
static double check_subseq_path(const tf_dtw_pair *p, size_t n, const double *a,
                                const double *b, size_t d, const tf_dtw_result *r) {
    assert_int_equal(p[0].j, r->b_start);
    assert_int_equal(p[n - 1].j, r->b_end);
    double sum = 0.0;
    for (size_t k = 0; k < n; k++) {
        assert_int_equal(p[k].i, k);
        if (k) {
            size_t dj = p[k].j - p[k - 1].j;
            assert_true(p[k].j >= p[k - 1].j && dj <= 2);
            if (dj == 0)
                assert_true(k >= 2 && p[k - 1].j - p[k - 2].j == 1);
        }
        double s2 = 0.0;
        for (size_t q = 0; q < d; q++) {
            double t = a[k * d + q] - b[p[k].j * d + q];
            s2 += t * t;
        }
        sum += sqrt(s2);
    }
    return sum;
}

static void test_subseq_matches_reference(void **state) {
    (void)state;
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    for (int trial = 0; trial < 600; trial++) {
        size_t n = 1 + (size_t)(urand() * 30), m = n / 2 + 1 + (size_t)(urand() * 60);
        double *a = malloc(n * sizeof(double)), *b = malloc(m * sizeof(double));
        int integer = trial % 3 == 0; /* small integers: many exact ties */
        for (size_t i = 0; i < n; i++)
            a[i] = integer ? floor(urand() * 4) : sin((double)i * 0.3) + 0.1 * urand();
        for (size_t j = 0; j < m; j++)
            b[j] = integer ? floor(urand() * 4) : sin((double)j * 0.25 + 1.0) + 0.1 * urand();
        size_t rs, re;
        double rc = ref_subseq(a, n, b, m, &rs, &re);
        tf_dtw_pair *p0 = malloc(n * sizeof(*p0)), *p1 = malloc(n * sizeof(*p1));
        tf_dtw_result r0;
        assert_int_equal(tf_dtw_subseq(&ws, a, n, b, m, 1, NULL, p0, n, &r0), 0);
        assert_true(r0.cost == rc);
        assert_int_equal(r0.b_start, rs);
        assert_int_equal(r0.b_end, re);
        assert_true(fabs(check_subseq_path(p0, n, a, b, 1, &r0) - rc) <= 1e-12 * (1 + rc));
        for (unsigned fl = 1; fl < 8; fl++) {
            tf_dtw_subseq_opts o = {fl, (size_t)(urand() * 5)};
            tf_dtw_result r1;
            assert_int_equal(tf_dtw_subseq(&ws, a, n, b, m, 1, &o, p1, n, &r1), 0);
            assert_true(r1.cost == r0.cost);
            assert_int_equal(r1.b_start, r0.b_start);
            assert_int_equal(r1.b_end, r0.b_end);
            assert_memory_equal(p0, p1, n * sizeof(*p0));
            assert_true(r1.cells <= r0.cells);
        }
        free(p0);
        free(p1);
        free(a);
        free(b);
    }
    tf_dtw_ws_done(&ws);
}

/* b holds, at offset `at`, the query played 1.3 times slower; elsewhere other motion. */
static void planted(double *a, size_t n, double *b, size_t m, size_t d, size_t at,
                    double stretch) {
    for (size_t i = 0; i < n; i++)
        for (size_t q = 0; q < d; q++)
            a[i * d + q] = f((double)i + 17.0 * (double)q) + 0.3 * sin((double)i * 0.05 + q);
    for (size_t j = 0; j < m; j++) {
        double t = ((double)j - (double)at) / stretch; /* query time at b[j] */
        for (size_t q = 0; q < d; q++) {
            double v;
            if (t >= 0 && t <= (double)(n - 1))
                v = f(t + 17.0 * (double)q) + 0.3 * sin(t * 0.05 + q);
            else
                v = 0.8 * sin((double)j * 0.021 + q) + 0.6 * sin((double)j * 0.113 + 2.0 * q);
            b[j * d + q] = v + 0.02 * (urand() - 0.5);
        }
    }
}

static void test_subseq_finds_planted_copy(void **state) {
    (void)state;
    const size_t n = 300, m = 3000, at = 1700;
    const double stretch = 1.3;
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    for (size_t d = 1; d <= 3; d += 2) {
        double *a = malloc(n * d * sizeof(double)), *b = malloc(m * d * sizeof(double));
        planted(a, n, b, m, d, at, stretch);
        tf_dtw_pair *p0 = malloc(n * sizeof(*p0)), *p1 = malloc(n * sizeof(*p1));
        tf_dtw_result r0;
        assert_int_equal(tf_dtw_subseq(&ws, a, n, b, m, d, NULL, p0, n, &r0), 0);
        double want_end = (double)at + stretch * (double)(n - 1);
        assert_true(labs((long)r0.b_start - (long)at) <= 1);
        assert_true(fabs((double)r0.b_end - want_end) <= 2.0);
        assert_true(fabs(check_subseq_path(p0, n, a, b, d, &r0) - r0.cost) <= 1e-9 * r0.cost);
        /* The path follows the 1.3 tempo. */
        for (size_t i = 0; i < n; i++)
            assert_true(fabs((double)p0[i].j - ((double)at + stretch * (double)i)) <= 2.0);
        for (unsigned fl = 1; fl < 8; fl++) {
            tf_dtw_subseq_opts o = {fl, 0};
            tf_dtw_result r1;
            assert_int_equal(tf_dtw_subseq(&ws, a, n, b, m, d, &o, p1, n, &r1), 0);
            assert_true(r1.cost == r0.cost);
            assert_int_equal(r1.b_start, r0.b_start);
            assert_int_equal(r1.b_end, r0.b_end);
            assert_memory_equal(p0, p1, n * sizeof(*p0));
            if (fl & TF_DTW_PRUNE)
                assert_true(r1.cells * 4 < r0.cells); /* the bounds do save work */
            /* Cost only: the same match in O(m) memory. */
            tf_dtw_result rc;
            assert_int_equal(tf_dtw_subseq(&ws, a, n, b, m, d, &o, NULL, 0, &rc), 0);
            assert_true(rc.cost == r0.cost && rc.b_start == r0.b_start &&
                        rc.b_end == r0.b_end && rc.path_len == 0);
        }
        free(a);
        free(b);
        free(p0);
        free(p1);
    }
    tf_dtw_ws_done(&ws);
}

static void test_subseq_no_collapse(void **state) {
    (void)state;
    /* With (1,0)/(0,1) steps and open ends, a query could all map onto one b sample; the
     * slope constraint keeps the match between n/2 and 2n samples long. */
    const size_t n = 50, m = 400;
    double a[50], b[400];
    for (size_t i = 0; i < n; i++)
        a[i] = 1.0;
    for (size_t j = 0; j < m; j++)
        b[j] = j == 200 ? 1.0 : 5.0 + sin((double)j);
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    tf_dtw_result r;
    assert_int_equal(tf_dtw_subseq(&ws, a, n, b, m, 1, NULL, NULL, 0, &r), 0);
    assert_true(r.b_end - r.b_start >= (n - 1 + 1) / 2);
    assert_true(r.b_end - r.b_start <= 2 * (n - 1));
    /* Too short a b for the query even at double tempo. */
    assert_int_equal(tf_dtw_subseq(&ws, a, n, b, n / 2, 1, NULL, NULL, 0, &r), TF_E_RANGE);
    assert_int_equal(tf_dtw_subseq(&ws, a, n, b, n / 2 + 1, 1, NULL, NULL, 0, &r), 0);
    assert_int_equal(r.b_start, 0);
    assert_int_equal(r.b_end, n / 2);
    tf_dtw_ws_done(&ws);
}

static void test_path_map(void **state) {
    (void)state;
    /* i = 1 meets j = 1..3: mean 2. */
    tf_dtw_pair p[] = {{0, 0}, {1, 1}, {1, 2}, {1, 3}, {2, 4}, {3, 4}};
    double map[4];
    assert_int_equal(tf_dtw_path_map(p, 6, 4, 0.0, NULL, map), 0);
    assert_true(map[0] == 0.0 && map[1] == 2.0 && map[2] == 4.0 && map[3] == 4.0);
    /* A constant tempo stays exact under smoothing (odd edges). */
    tf_dtw_pair q[100];
    for (size_t i = 0; i < 100; i++) {
        q[i].i = i;
        q[i].j = 10 + 2 * i;
    }
    tf_smooth_ws sws;
    tf_smooth_ws_init(&sws);
    double m2[100];
    assert_int_equal(tf_dtw_path_map(q, 100, 100, 30.0, &sws, m2), 0);
    for (size_t i = 0; i < 100; i++)
        assert_true(fabs(m2[i] - (10.0 + 2.0 * (double)i)) < 1e-9);
    /* Paths of the wrong shape. */
    tf_dtw_pair bad1[] = {{0, 0}, {2, 1}};
    assert_int_equal(tf_dtw_path_map(bad1, 2, 3, 0.0, NULL, map), TF_E_ARG);
    tf_dtw_pair bad2[] = {{0, 3}, {1, 2}};
    assert_int_equal(tf_dtw_path_map(bad2, 2, 2, 0.0, NULL, map), TF_E_ARG);
    assert_int_equal(tf_dtw_path_map(p, 6, 5, 0.0, NULL, map), TF_E_ARG);
    assert_int_equal(tf_dtw_path_map(p, 6, 4, 2.0, NULL, map), TF_E_ARG);
    tf_smooth_ws_done(&sws);
}

static void test_errors(void **state) {
    (void)state;
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    double a[4] = {1, 2, 3, 4}, b[4] = {1, 2, NAN, 4};
    tf_dtw_pair p[8];
    tf_dtw_result r = {42.0, 0, 0, 0, 0};
    assert_int_equal(tf_dtw(&ws, a, 4, b, 4, 1, TF_DTW_NO_BAND, p, 8, &r), TF_E_ARG);
    assert_int_equal(tf_dtw_subseq(&ws, a, 4, b, 4, 1, NULL, p, 8, &r), TF_E_ARG);
    assert_true(r.cost == 42.0); /* untouched on failure */
    b[2] = 3;
    assert_int_equal(tf_dtw(&ws, a, 4, b, 4, 1, TF_DTW_NO_BAND, p, 6, &r), TF_E_NOSPACE);
    assert_int_equal(tf_dtw(&ws, a, 4, b, 4, 1, TF_DTW_NO_BAND, p, 7, &r), 0);
    assert_int_equal(tf_dtw_subseq(&ws, a, 4, b, 4, 1, NULL, p, 3, &r), TF_E_NOSPACE);
    assert_int_equal(tf_dtw(&ws, a, 0, b, 4, 1, TF_DTW_NO_BAND, NULL, 0, &r), TF_E_ARG);
    assert_int_equal(tf_dtw(&ws, a, 4, b, 4, 0, TF_DTW_NO_BAND, NULL, 0, &r), TF_E_ARG);
    /* A memory cap refuses before allocating. */
    tf_dtw_ws capped;
    tf_dtw_ws_init(&capped);
    capped.max_bytes = 1000;
    double big[400];
    for (size_t i = 0; i < 400; i++)
        big[i] = sin((double)i);
    tf_dtw_pair *pp = malloc(800 * sizeof(*pp));
    assert_int_equal(tf_dtw(&capped, big, 400, big, 400, 1, TF_DTW_NO_BAND, pp, 800, &r),
                     TF_E_RANGE);
    assert_null(capped.rows);
    assert_null(capped.dirs);
    capped.max_bytes = 0;
    assert_int_equal(tf_dtw(&capped, big, 400, big, 400, 1, TF_DTW_NO_BAND, pp, 800, &r), 0);
    free(pp);
    tf_dtw_ws_done(&capped);
    tf_dtw_ws_done(&ws);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_identical_cost_zero),
        cmocka_unit_test(test_recovers_known_warp),
        cmocka_unit_test(test_band_forms),
        cmocka_unit_test(test_multivariate_matches_1d),
        cmocka_unit_test(test_subseq_matches_reference),
        cmocka_unit_test(test_subseq_finds_planted_copy),
        cmocka_unit_test(test_subseq_no_collapse),
        cmocka_unit_test(test_path_map),
        cmocka_unit_test(test_errors),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
