/* Unit tests for core/fill_solo.c and core/fill_auto.c: the solo-take fill on synthetic
 * takes with a known time warp and facing, cluster occlusion, holes in the solo take and
 * the error cases; auto's choice on a case with a clear answer; and median RMSE on the
 * real pairs G5 (walk_free) and, when the shared data is present, G9 (tennis serves). */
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

static void hide(tf_take *t, uint32_t m, uint32_t t1, uint32_t t2) {
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++)
            tf_take_at(t, f, m)[k] = NAN;
}

/* RMS of the 3-D error of a fill over t1..t2 against the truth take, times scale. */
static double rmse(const float *fill, const tf_take *truth, uint32_t m, uint32_t t1,
                   uint32_t t2, double scale) {
    double s = 0;
    for (uint32_t f = t1; f <= t2; f++)
        for (int k = 0; k < 3; k++) {
            double d = ((double)fill[(f - t1) * 3 + k] - tf_take_at(truth, f, m)[k]) * scale;
            s += d * d;
        }
    return sqrt(s / (double)(t2 - t1 + 1));
}

/* The k markers nearest to m at row f (by distance), into out. */
static void nearest(const tf_take *t, uint32_t m, uint32_t f, uint32_t k, uint32_t *out) {
    for (uint32_t j = 0; j < k; j++) {
        double best = INFINITY;
        out[j] = UINT32_MAX;
        for (uint32_t i = 0; i < t->n_markers; i++) {
            bool used = i == m;
            for (uint32_t q = 0; q < j; q++)
                used |= out[q] == i;
            if (used || tf_take_missing(t, f, i))
                continue;
            const float *p = tf_take_at(t, f, m), *q = tf_take_at(t, f, i);
            double d = 0;
            for (int x = 0; x < 3; x++)
                d += ((double)p[x] - q[x]) * ((double)p[x] - q[x]);
            if (d < best) {
                best = d;
                out[j] = i;
            }
        }
        assert_true(out[j] != UINT32_MAX);
    }
}

/* ---- a synthetic performer ----
 *
 * Thirteen markers: a trunk of four that sways and turns, a shoulder on it, an arm of
 * upper arm, elbow, forearm, wrist (marker 8, the one hidden) and hand whose two joints
 * bend with different phases, a head and a leg. Its pose is a function of one motion
 * time tau (a 1.2 s cycle at 100 Hz), so a take is a map from frames to tau: A plays it
 * straight, B through a known smooth warp, turned about the vertical and moved. The
 * wrist is rigid with the forearm and hand, but with nothing else, so once those are
 * hidden too the fill is only as good as the time warp. */
#define NM 13
#define WRIST 8

static void pose(double tau, double P[NM][3]) {
    double ph = 2 * PI * tau / 120.0;
    double c[3] = {30 * sin(ph), 10 * sin(2 * ph), 1000 + 15 * cos(2 * ph)};
    double psi = 0.15 * sin(ph), cs = cos(psi), sn = sin(psi);
    double L[NM][3] = {{100, 80, 150}, {-100, 80, 150}, {100, -80, 150}, {-100, -80, -50}};
    double S[3] = {0, 200, 300};
    double al = 0.7 * sin(ph), be = al + 0.5 + 0.4 * sin(ph + 1.0);
    double E[3] = {S[0] + 300 * sin(al), S[1], S[2] - 300 * cos(al)};
    double W[3] = {E[0] + 250 * sin(be), E[1], E[2] - 250 * cos(be)};
    for (int k = 0; k < 3; k++) {
        L[4][k] = S[k];
        L[5][k] = (S[k] + E[k]) / 2;
        L[6][k] = E[k];
        L[7][k] = (E[k] + W[k]) / 2;
        L[8][k] = W[k];
    }
    L[5][1] += 40;
    L[7][1] += 40;
    L[9][0] = W[0] + 80 * sin(be);
    L[9][1] = W[1] + 30;
    L[9][2] = W[2] - 80 * cos(be);
    L[10][0] = 30 * sin(2 * ph);
    L[10][1] = 0;
    L[10][2] = 550;
    double g = 0.5 * sin(ph + PI), g2 = g - 0.4 * (1 + sin(ph));
    L[11][0] = 450 * sin(g);
    L[11][1] = 100;
    L[11][2] = -100 - 450 * cos(g);
    L[12][0] = L[11][0] + 420 * sin(g2);
    L[12][1] = 100;
    L[12][2] = L[11][2] - 420 * cos(g2);
    for (int i = 0; i < NM; i++) {
        P[i][0] = c[0] + cs * L[i][0] - sn * L[i][1];
        P[i][1] = c[1] + sn * L[i][0] + cs * L[i][1];
        P[i][2] = c[2] + L[i][2];
    }
}

/* B's motion time at its frame j: monotone, tempo 0.59..1.01 of A's. */
static double b_tau(double j) { return 5 + 0.85 * j + 10 * sin(2 * PI * j / 400); }

/* The B row whose motion time is tau (b_tau inverted by bisection). */
static double b_row_of(double tau) {
    double lo = 0, hi = 1000;
    for (int k = 0; k < 100; k++) {
        double mid = 0.5 * (lo + hi);
        if (b_tau(mid) < tau)
            lo = mid;
        else
            hi = mid;
    }
    return 0.5 * (lo + hi);
}

#define A_FRAMES 500
#define B_FRAMES 560

static void make_pair(tf_take *a, tf_take *b, double yaw_deg) {
    make_take(a, A_FRAMES, NM);
    make_take(b, B_FRAMES, NM);
    double P[NM][3], y = yaw_deg * PI / 180;
    for (uint32_t f = 0; f < A_FRAMES; f++) {
        pose(f, P);
        for (uint32_t i = 0; i < NM; i++)
            for (int k = 0; k < 3; k++)
                tf_take_at(a, f, i)[k] = (float)P[i][k];
    }
    for (uint32_t j = 0; j < B_FRAMES; j++) {
        pose(b_tau(j), P);
        for (uint32_t i = 0; i < NM; i++) {
            float *q = tf_take_at(b, j, i);
            q[0] = (float)(cos(y) * P[i][0] - sin(y) * P[i][1] + 400);
            q[1] = (float)(sin(y) * P[i][0] + cos(y) * P[i][1] - 250);
            q[2] = (float)(P[i][2] + 30);
        }
    }
}

/* ---- solo on synthetic takes ---- */

static void test_solo_recovers_warped_turned_take(void **state) {
    (void)state;
    tf_take truth, a, b;
    make_pair(&truth, &b, 30.0);
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    uint32_t t1 = 220, t2 = 269;
    hide(&a, WRIST, t1, t2);
    int32_t map[NM];
    assert_int_equal(tf_fill_map_body(&a, 0, &b, map), NM);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = {&a, WRIST, t1, t2, &b, map, &p};
    float fill[50 * 3];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_SOLO, &job, fill, &rep), 0);
    assert_int_equal(rep.method, TF_FILL_SOLO);
    /* Exact data, so the error is the time map's rounding: measured 0.008 mm. */
    assert_true(rmse(fill, &truth, WRIST, t1, t2, 1) < 0.1);
    /* The B rows matched to the window are the warp's, within a frame or two. */
    uint32_t w0, w3;
    tf_fill_window(&job, &w0, &w3);
    assert_int_equal(rep.t0, w0);
    assert_int_equal(rep.t3, w3);
    assert_true(fabs(rep.b_t0 - b_row_of(w0)) < 2.0);
    assert_true(fabs(rep.b_t3 - b_row_of(w3)) < 2.0);
    assert_true(rep.n_refs >= 2 && rep.n_refs <= p.n_refs);
    for (uint32_t q = 0; q < rep.n_refs; q++)
        assert_true(rep.refs[q] >= 0 && rep.refs[q] < NM && rep.refs[q] != WRIST);
    assert_true(rep.residual < 0.1);
    assert_true(strncmp(rep.why, "solo:", 5) == 0);
    tf_take_done(&truth);
    tf_take_done(&a);
    tf_take_done(&b);
}

/* m and its three nearest markers hidden together: the fit falls back on markers not
 * rigid with m, so the result stands on the time warp; the facing differs by 90 deg. */
static void test_solo_cluster(void **state) {
    (void)state;
    tf_take truth, a, b;
    make_pair(&truth, &b, 90.0);
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    uint32_t t1 = 220, t2 = 269, nb[3];
    nearest(&a, WRIST, t1 - 1, 3, nb);
    hide(&a, WRIST, t1, t2);
    for (int k = 0; k < 3; k++)
        hide(&a, nb[k], t1, t2);
    int32_t map[NM];
    tf_fill_map_body(&a, 0, &b, map);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = {&a, WRIST, t1, t2, &b, map, &p};
    float fill[50 * 3], other[50 * 3];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_SOLO, &job, fill, &rep), 0);
    double e = rmse(fill, &truth, WRIST, t1, t2, 1);
    assert_true(e < 3.0); /* measured 0.7 mm; the wrist moves over 300 mm */
    for (uint32_t q = 0; q < rep.n_refs; q++)
        for (int k = 0; k < 3; k++)
            assert_true(rep.refs[q] != (int)nb[k]);
    /* The same-take methods cannot do this: the only markers rigid with m are hidden. */
    assert_int_equal(tf_fill(TF_FILL_SPLINE, &job, other, NULL), 0);
    assert_true(rmse(other, &truth, WRIST, t1, t2, 1) > 10 * e);
    tf_take_done(&truth);
    tf_take_done(&a);
    tf_take_done(&b);
}

/* Holes in the solo take, over m itself and over references, are bridged. */
static void test_solo_take_with_holes(void **state) {
    (void)state;
    tf_take truth, a, b;
    make_pair(&truth, &b, 0.0);
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    uint32_t t1 = 220, t2 = 269;
    hide(&a, WRIST, t1, t2);
    /* B rows ~270..290 hold the middle of A's gap: hide m there, and parts of others. */
    hide(&b, WRIST, 265, 285);
    hide(&b, 7, 100, 110);
    hide(&b, 9, 300, 305);
    int32_t map[NM];
    tf_fill_map_body(&a, 0, &b, map);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = {&a, WRIST, t1, t2, &b, map, &p};
    float fill[50 * 3];
    assert_int_equal(tf_fill(TF_FILL_SOLO, &job, fill, NULL), 0);
    /* Where m is missing in B the nearest B row where it is visible stands in, carried
     * onto A by the forearm and hand, which are rigid with it. */
    assert_true(rmse(fill, &truth, WRIST, t1, t2, 1) < 0.5);
    tf_take_done(&truth);
    tf_take_done(&a);
    tf_take_done(&b);
}

static void test_solo_errors(void **state) {
    (void)state;
    tf_take truth, a, b, shortb;
    make_pair(&truth, &b, 0.0);
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    uint32_t t1 = 220, t2 = 269;
    hide(&a, WRIST, t1, t2);
    int32_t map[NM];
    tf_fill_map_body(&a, 0, &b, map);
    tf_fill_params p;
    tf_fill_params_default(&p);
    float fill[50 * 3];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));

    /* No solo take. */
    tf_fill_job nob = {&a, WRIST, t1, t2, NULL, NULL, &p};
    assert_int_equal(tf_fill(TF_FILL_SOLO, &nob, fill, &rep), TF_E_ARG);
    /* m has no marker in the solo take. */
    int32_t nomap[NM];
    memcpy(nomap, map, sizeof(map));
    nomap[WRIST] = -1;
    tf_fill_job unm = {&a, WRIST, t1, t2, &b, nomap, &p};
    assert_int_equal(tf_fill(TF_FILL_SOLO, &unm, fill, &rep), TF_E_NOTFOUND);
    assert_non_null(strstr(rep.why, "solo take"));
    /* A solo take too short to hold the window even at twice the tempo. */
    assert_int_equal(tf_take_copy(&shortb, &b), 0);
    assert_int_equal(tf_take_cut(&shortb, 0, 40, 1), 0);
    tf_fill_job sh = {&a, WRIST, t1, t2, &shortb, map, &p};
    assert_int_equal(tf_fill(TF_FILL_SOLO, &sh, fill, &rep), TF_E_RANGE);
    /* Every other marker hidden over the whole window: no reference. */
    tf_take bare;
    assert_int_equal(tf_take_copy(&bare, &a), 0);
    for (uint32_t i = 0; i < NM; i++)
        if (i != WRIST)
            hide(&bare, i, 100, 400);
    tf_fill_job nr = {&bare, WRIST, t1, t2, &b, map, &p};
    assert_int_equal(tf_fill(TF_FILL_SOLO, &nr, fill, &rep), TF_E_NOTFOUND);
    assert_non_null(strstr(rep.why, "reference"));
    /* auto still fills it (a same-take method or the plain spline). */
    assert_int_equal(tf_fill(TF_FILL_AUTO, &nr, fill, &rep), 0);
    assert_true(rep.method != TF_FILL_AUTO && rep.method != TF_FILL_SOLO);
    tf_take_done(&bare);
    tf_take_done(&shortb);
    tf_take_done(&truth);
    tf_take_done(&a);
    tf_take_done(&b);
}

/* ---- auto ---- */

/* A rigid cluster of six markers tumbling fast: a rigid fill is exact, a spline over
 * 0.4 s is far off. Without a solo take auto must see that on its proxies and choose
 * the candidate with the smallest proxy error. */
static void test_auto_picks_rigid_on_rigid_cluster(void **state) {
    (void)state;
    static const double local[6][3] = {{0, 0, 0},   {120, 0, 0},  {0, 90, 0},
                                       {0, 0, 70},  {80, 60, 40}, {-60, 30, 90}};
    tf_take truth, a;
    make_take(&truth, 400, 6);
    for (uint32_t f = 0; f < 400; f++) {
        double t = f / 100.0, ang = 2.5 * sin(2 * PI * 0.9 * t), ax[3] = {0.3, 0.8, 0.52};
        double nrm = sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]);
        for (int k = 0; k < 3; k++)
            ax[k] /= nrm;
        double c = cos(ang), s = sin(ang), C = 1 - c;
        double R[9] = {c + ax[0] * ax[0] * C,         ax[0] * ax[1] * C - ax[2] * s,
                       ax[0] * ax[2] * C + ax[1] * s, ax[1] * ax[0] * C + ax[2] * s,
                       c + ax[1] * ax[1] * C,         ax[1] * ax[2] * C - ax[0] * s,
                       ax[2] * ax[0] * C - ax[1] * s, ax[2] * ax[1] * C + ax[0] * s,
                       c + ax[2] * ax[2] * C};
        double tr[3] = {500 * sin(2 * PI * 0.7 * t), 300 * cos(2 * PI * 0.5 * t), 1000};
        for (uint32_t i = 0; i < 6; i++)
            for (int r = 0; r < 3; r++)
                tf_take_at(&truth, f, i)[r] =
                    (float)(R[3 * r] * local[i][0] + R[3 * r + 1] * local[i][1] +
                            R[3 * r + 2] * local[i][2] + tr[r]);
    }
    tf_take a2;
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    uint32_t m = 4, t1 = 180, t2 = 219;
    hide(&a, m, t1, t2);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = {&a, m, t1, t2, NULL, NULL, &p};
    float fill[40 * 3];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_AUTO, &job, fill, &rep), 0);
    double pr = rep.proxy_rmse[TF_FILL_RIGID], ps = rep.proxy_rmse[TF_FILL_SPLINE];
    assert_true(isfinite(pr) && isfinite(ps));
    assert_true(pr * 10 < ps);
    assert_true(isnan(rep.proxy_rmse[TF_FILL_SOLO]));  /* no solo take: not tried */
    assert_true(isnan(rep.proxy_rmse[TF_FILL_PAPER])); /* never a candidate */
    /* The choice is the candidate with the smallest proxy error, and it says so. */
    tf_fill_method best = TF_FILL_AUTO;
    for (int k = 0; k < TF_FILL_N_METHODS; k++)
        if (isfinite(rep.proxy_rmse[k]) &&
            (best == TF_FILL_AUTO || rep.proxy_rmse[k] < rep.proxy_rmse[best]))
            best = (tf_fill_method)k;
    assert_int_equal(rep.method, best);
    assert_true(rep.method == TF_FILL_RIGID || rep.method == TF_FILL_PCA);
    const char *name = tf_fill_method_name(rep.method);
    assert_true(strncmp(rep.why, name, strlen(name)) == 0);
    assert_non_null(strstr(rep.why, "proxy RMSE"));
    assert_true(rmse(fill, &truth, m, t1, t2, 1) < 0.5);

    /* With m's whole body but one marker hidden too, rigid cannot run; auto says what
     * it chose instead and still fills. */
    assert_int_equal(tf_take_copy(&a2, &a), 0);
    for (uint32_t i = 0; i < 6; i++)
        if (i != m && i != 0)
            hide(&a2, i, t1, t2);
    tf_fill_job job2 = {&a2, m, t1, t2, NULL, NULL, &p};
    assert_int_equal(tf_fill(TF_FILL_AUTO, &job2, fill, &rep), 0);
    assert_true(rep.method != TF_FILL_RIGID && rep.method != TF_FILL_AUTO);
    tf_take_done(&a2);
    tf_take_done(&truth);
    tf_take_done(&a);
}

/* With the solo take of the synthetic performer, auto finds solo far ahead of the
 * same-take methods on its proxies (the wrist and its forearm hidden together) and keeps
 * the solo fill's report. */
static void test_auto_uses_solo(void **state) {
    (void)state;
    tf_take truth, a, b;
    make_pair(&truth, &b, 30.0);
    assert_int_equal(tf_take_copy(&a, &truth), 0);
    uint32_t t1 = 220, t2 = 269, nb[2];
    nearest(&a, WRIST, t1 - 1, 2, nb);
    hide(&a, WRIST, t1, t2);
    hide(&a, nb[0], t1, t2);
    hide(&a, nb[1], t1, t2);
    int32_t map[NM];
    tf_fill_map_body(&a, 0, &b, map);
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_fill_job job = {&a, WRIST, t1, t2, &b, map, &p};
    float fill[50 * 3];
    tf_fill_report rep;
    memset(&rep, 0, sizeof(rep));
    assert_int_equal(tf_fill(TF_FILL_AUTO, &job, fill, &rep), 0);
    assert_int_equal(rep.method, TF_FILL_SOLO);
    assert_true(rep.proxy_rmse[TF_FILL_SOLO] * 5 < rep.proxy_rmse[TF_FILL_RIGID]);
    assert_true(rep.n_refs >= 2 && isfinite(rep.b_t0) && isfinite(rep.residual));
    assert_true(rmse(fill, &truth, WRIST, t1, t2, 1) < 3.0);
    tf_take_done(&truth);
    tf_take_done(&a);
    tf_take_done(&b);
}

/* ---- real pairs ---- */


static uint32_t lcg_state;
static uint32_t next_rand(void) {
    lcg_state = lcg_state * 1664525u + 1013904223u;
    return lcg_state >> 8;
}

static int cmp_double(const void *pa, const void *pb) {
    double a = *(const double *)pa, b = *(const double *)pb;
    return a < b ? -1 : a > b;
}

static double median_of(double *v, size_t n) {
    assert_true(n > 0);
    qsort(v, n, sizeof(*v), cmp_double);
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/* The methods compared on the real pairs: auto against each of the others. */
static const tf_fill_method compared[] = {TF_FILL_SPLINE, TF_FILL_RIGID, TF_FILL_PCA,
                                          TF_FILL_SOLO, TF_FILL_AUTO};
#define N_COMPARED (sizeof(compared) / sizeof(compared[0]))
#define MAX_SPANS 64

typedef struct medians {
    double v[N_COMPARED];
    size_t spans;
} medians;

/* Hides each named marker (with its `cluster` nearest markers) over `per_marker` spans of
 * `len` rows at fixed-seed positions where the truth exists, fills with every compared
 * method, and returns the median RMSE (mm) per method over all spans. */
static medians measure(const tf_take *a, const tf_take *b, const char *const *names,
                       size_t n_names, uint32_t len, uint32_t cluster, size_t per_marker,
                       uint32_t seed) {
    double scale = strcmp(a->units, "m") == 0 ? 1000.0 : 1.0;
    int32_t *map = malloc(a->n_markers * sizeof(*map));
    assert_non_null(map);
    assert_true(tf_fill_map_body(a, 0, b, map) > 0);
    tf_fill_params p;
    tf_fill_params_default(&p);
    static double err[N_COMPARED][MAX_SPANS];
    medians out = {{0}, 0};
    float *fill = malloc((size_t)len * 3 * sizeof(float));
    assert_non_null(fill);
    lcg_state = seed;
    for (size_t k = 0; k < n_names; k++) {
        long m = tf_take_find(a, names[k]);
        assert_true(m >= 0);
        for (size_t s = 0; s < per_marker; s++) {
            assert_true(a->n_frames > len + 2);
            uint32_t t1 = 1 + next_rand() % (a->n_frames - len - 2), t2 = t1 + len - 1;
            uint32_t nb[8];
            assert_true(cluster <= 8);
            if (cluster)
                nearest(a, (uint32_t)m, t1 - 1, cluster, nb);
            tf_take h;
            assert_int_equal(tf_take_copy(&h, a), 0);
            hide(&h, (uint32_t)m, t1, t2);
            for (uint32_t c = 0; c < cluster; c++)
                hide(&h, nb[c], t1, t2);
            tf_fill_job job = {&h, (uint32_t)m, t1, t2, b, map, &p};
            assert_true(out.spans < MAX_SPANS);
            for (size_t q = 0; q < N_COMPARED; q++) {
                tf_fill_report rep;
                memset(&rep, 0, sizeof(rep));
                int r = tf_fill(compared[q], &job, fill, &rep);
                /* A method that cannot run on a span counts as a failure. */
                err[q][out.spans] = r == 0 ? rmse(fill, a, (uint32_t)m, t1, t2, scale)
                                           : INFINITY;
            }
            out.spans++;
            tf_take_done(&h);
        }
    }
    for (size_t q = 0; q < N_COMPARED; q++)
        out.v[q] = median_of(err[q], out.spans);
    free(fill);
    free(map);
    return out;
}

static void print_medians(const char *what, const medians *md) {
    printf("# %s (%zu spans), median RMSE mm:", what, md->spans);
    for (size_t q = 0; q < N_COMPARED; q++)
        printf(" %s %.2f", tf_fill_method_name(compared[q]), md->v[q]);
    printf("\n");
}

/* auto is no worse than 1.2x the best of the others on the same spans. */
static void assert_auto_close(const medians *md) {
    double best = INFINITY;
    for (size_t q = 0; q + 1 < N_COMPARED; q++)
        if (md->v[q] < best)
            best = md->v[q];
    assert_true(md->v[N_COMPARED - 1] <= 1.2 * best);
}

static const char *const g5_names[] = {"R.Acromium", "R.Wrist.Lat", "L.Shank.Front",
                                       "Top.Head"};

/* G5: walk_free_01 filled from walk_free_02 (60 Hz, one gait cycle each). Bounds are
 * twice method.md's "solo take + local rigid" medians (0.5 s 4.0 mm, 1 s 5.7, cluster
 * of m and its 3 nearest 1 s 12.4). The takes are only 73 frames, so 1 s is nearly all
 * of A and the window is the whole take. */
static void test_walk_free_medians(void **state) {
    (void)state;
    tf_take a, b;
    if (!load_take("TF_TESTDATA", "walk_free_01.trc", &a))
        skip();
    assert_true(load_take("TF_TESTDATA", "walk_free_02.trc", &b));
    medians h = measure(&a, &b, g5_names, 4, 30, 0, 4, 5);
    print_medians("G5 0.5 s", &h);
    assert_true(h.v[3] < 2 * 4.0);
    assert_auto_close(&h);
    medians o = measure(&a, &b, g5_names, 4, 60, 0, 3, 6);
    print_medians("G5 1 s", &o);
    assert_true(o.v[3] < 2 * 5.7);
    assert_auto_close(&o);
    medians c = measure(&a, &b, g5_names, 4, 60, 3, 3, 7);
    print_medians("G5 cluster 1 s", &c);
    assert_true(c.v[3] < 2 * 12.4);
    assert_auto_close(&c);
    tf_take_done(&a);
    tf_take_done(&b);
}

/* G9: the tennis serve take (50 Hz, metres) cut into serves at the midpoints between the
 * right wrist's height peaks; the second serve filled from the third. Bounds twice the
 * reference's solo column (1 s 9.2 mm, 2 s 14.2). */
static void test_tennis_serves(void **state) {
    (void)state;
    tf_take whole;
    if (!load_take("TF_SHARED_DATA", "kineticstoolkit/kinematics_tennis_serve.c3d", &whole))
        skip();
    long w = tf_take_find(&whole, "RWRA");
    assert_true(w >= 0);
    /* Peaks: the highest wrist within +-1 s, above 1.5 m. */
    uint32_t peaks[16], np = 0;
    for (uint32_t f = 0; f < whole.n_frames && np < 16; f++) {
        float z = tf_take_at(&whole, f, (uint32_t)w)[2];
        bool peak = z > 1.5f;
        for (int d = -50; d <= 50 && peak; d++) {
            long g = (long)f + d;
            if (d && g >= 0 && g < (long)whole.n_frames &&
                tf_take_at(&whole, (uint32_t)g, (uint32_t)w)[2] > z)
                peak = false;
        }
        if (peak)
            peaks[np++] = f;
    }
    assert_int_equal(np, 5);
    uint32_t cut[6] = {0};
    for (uint32_t k = 1; k < 5; k++)
        cut[k] = (peaks[k - 1] + peaks[k]) / 2;
    cut[5] = whole.n_frames;
    tf_take a, b;
    assert_int_equal(tf_take_copy(&a, &whole), 0);
    assert_int_equal(tf_take_copy(&b, &whole), 0);
    assert_int_equal(tf_take_cut(&a, cut[1], cut[2], 1), 0);
    assert_int_equal(tf_take_cut(&b, cut[2], cut[3], 1), 0);
    static const char *const names[] = {"RSHO", "RWRA", "RKNE", "RFHD"};
    medians o = measure(&a, &b, names, 4, 50, 0, 3, 9);
    print_medians("G9 1 s", &o);
    assert_true(o.v[3] < 2 * 9.2);
    assert_auto_close(&o);
    medians t = measure(&a, &b, names, 4, 100, 0, 2, 10);
    print_medians("G9 2 s", &t);
    assert_true(t.v[3] < 2 * 14.2);
    assert_auto_close(&t);
    tf_take_done(&whole);
    tf_take_done(&a);
    tf_take_done(&b);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_solo_recovers_warped_turned_take),
        cmocka_unit_test(test_solo_cluster),
        cmocka_unit_test(test_solo_take_with_holes),
        cmocka_unit_test(test_solo_errors),
        cmocka_unit_test(test_auto_picks_rigid_on_rigid_cluster),
        cmocka_unit_test(test_auto_uses_solo),
        cmocka_unit_test(test_walk_free_medians),
        cmocka_unit_test(test_tennis_serves),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
