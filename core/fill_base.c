/* Same-take baseline fills: straight line, cubic spline, rigid body from m's most rigid
 * neighbours, and PCA of the body's markers (after Gloersen & Federolf 2016). */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_fill.h"
#include "tf_geom.h"

/* The most neighbours the rigid fill uses; rep->refs has room for this many. */
#define RIGID_MAX 8
/* The PCA fill keeps at most this many markers besides m, the nearest ones: far markers
 * add little about m and much cost (the eigen-decomposition is cubic in 3 x markers).
 * On real walking (see tf_fill_pca) 12 was both faster and more accurate than 16-40. */
#define PCA_MAX_MARKERS 12
/* Fewest training rows the PCA fill accepts: below this the components describe little
 * more than the few poses seen. */
#define PCA_MIN_ROWS 4
/* Share of the (weighted) training variance the kept components cover. 99 % keeps too
 * few: on real walking it was several times worse than 99.9999 % (see the comment at
 * tf_fill_pca), since the small components carry the marker's local geometry. */
#define PCA_VARIANCE 0.999999
/* Visible coordinates per kept component, at least: with the system near square the fit
 * follows noise in the visible markers (every component allowed: 10-17x worse on real
 * walking). */
#define PCA_COORDS_PER_COMPONENT 4

static void say(tf_fill_report *rep, const char *fmt, ...) {
    if (!rep)
        return;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(rep->why, sizeof(rep->why), fmt, ap);
    va_end(ap);
}

static int failed(tf_fill_report *rep, int code) {
    if (rep)
        rep->code = code;
    return code;
}

/* The methods may be called directly (auto calls them), so each checks the span itself:
 * interior, and m known at both rows that bracket it. */
static int check_job(const tf_fill_job *job, tf_fill_report *rep) {
    const tf_take *a = job ? job->a : NULL;
    if (!job || !a || !job->p || job->marker >= a->n_markers || job->t1 < 1 ||
        job->t2 < job->t1 || job->t2 + 1 >= a->n_frames ||
        tf_take_missing(a, job->t1 - 1, job->marker) ||
        tf_take_missing(a, job->t2 + 1, job->marker)) {
        say(rep, "the span is not an interior gap of the marker");
        return failed(rep, TF_E_ARG);
    }
    return 0;
}

/* The markers of m's body, [from, to). A take without bodies is one body. */
static void body_range(const tf_take *a, uint32_t m, uint32_t *from, uint32_t *to) {
    if (a->n_bodies == 0) {
        *from = 0;
        *to = a->n_markers;
        return;
    }
    const tf_take_body *b = &a->bodies[tf_take_body_of(a, m)];
    *from = b->first;
    *to = b->first + b->count;
    if (m < *from || m >= *to) {
        *from = 0;
        *to = a->n_markers;
    }
}

static const char *marker_name(const tf_take *a, uint32_t i) {
    return a->names && a->names[i] ? a->names[i] : "?";
}

/* ---- linear ---- */

int tf_fill_linear(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    int r = check_job(job, rep);
    if (r < 0)
        return r;
    const float *pa = tf_take_at(job->a, job->t1 - 1, job->marker);
    const float *pb = tf_take_at(job->a, job->t2 + 1, job->marker);
    size_t n = (size_t)(job->t2 - job->t1) + 3;
    for (size_t i = 0; i < n; i++) {
        double w = (double)i / (double)(n - 1);
        for (int k = 0; k < 3; k++)
            out[i * 3 + k] = (double)pa[k] + w * ((double)pb[k] - (double)pa[k]);
    }
    say(rep, "straight line between the two rows that bracket the gap");
    return 0;
}

/* ---- spline ---- */

/* Natural end conditions. Not-a-knot reproduces a cubic exactly, but when one side of the
 * gap has only a few samples it extrapolates their curvature across the gap: on the G5
 * walking takes at 1 s it was 1.3-1.8x worse (median 101/80/106 mm against 75/63/57 mm);
 * at 0.5 s the two agree within 0.2 mm. With eight samples each side the natural end
 * conditions are so far from the gap that a cubic still comes out within ~1e-4 of its
 * size (their influence shrinks by 2 - sqrt(3) per knot). */
#define SPLINE_KIND TF_SPLINE_NATURAL

int tf_fill_spline(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    int r = check_job(job, rep);
    if (r < 0)
        return r;
    const tf_take *a = job->a;
    uint32_t m = job->marker;
    size_t side = job->p->spline_side ? job->p->spline_side : 8;
    if (side > a->n_frames)
        side = a->n_frames;
    /* Knots: the nearest visible samples of m outside the gap, up to `side` each side,
     * skipping other gaps of m (their rows hold nothing to fit). */
    size_t cap = 2 * side;
    double *t = malloc(cap * sizeof(double)), *y = malloc(3 * cap * sizeof(double));
    double *mm = malloc(cap * sizeof(double)), *work = malloc(3 * cap * sizeof(double));
    double *x = malloc(((size_t)(job->t2 - job->t1) + 3) * sizeof(double));
    double *v = malloc(((size_t)(job->t2 - job->t1) + 3) * sizeof(double));
    if (!t || !y || !mm || !work || !x || !v) {
        r = TF_E_NOMEM;
        goto done;
    }
    size_t left = 0;
    for (uint32_t f = job->t1; f-- > 0 && left < side;)
        if (!tf_take_missing(a, f, m))
            left++;
    /* Fill the left knots in increasing order, then the right ones. */
    size_t n = 0, seen = 0;
    for (uint32_t f = job->t1; f-- > 0 && seen < left;)
        if (!tf_take_missing(a, f, m)) {
            size_t at = left - 1 - seen++;
            t[at] = (double)f;
            for (int k = 0; k < 3; k++)
                y[k * cap + at] = tf_take_at(a, f, m)[k];
        }
    n = left;
    for (uint32_t f = job->t2 + 1; f < a->n_frames && n < left + side; f++)
        if (!tf_take_missing(a, f, m)) {
            t[n] = (double)f;
            for (int k = 0; k < 3; k++)
                y[k * cap + n] = tf_take_at(a, f, m)[k];
            n++;
        }
    size_t rows = (size_t)(job->t2 - job->t1) + 3;
    for (size_t i = 0; i < rows; i++)
        x[i] = (double)(job->t1 - 1) + (double)i;
    for (int k = 0; k < 3; k++) {
        r = tf_spline_fit(t, y + k * cap, n, SPLINE_KIND, mm, work);
        if (r < 0) {
            say(rep, "the spline fit failed on axis %d", k);
            goto done;
        }
        tf_spline_eval(t, y + k * cap, mm, n, SPLINE_KIND, x, rows, v);
        for (size_t i = 0; i < rows; i++)
            out[i * 3 + k] = v[i];
    }
    say(rep, "natural cubic spline through %zu samples before and %zu after the gap",
        left, n - left);
done:
    free(t);
    free(y);
    free(mm);
    free(work);
    free(x);
    free(v);
    if (r == TF_E_NOMEM)
        say(rep, "out of memory");
    return r < 0 ? failed(rep, r) : 0;
}

/* ---- rigid ---- */

typedef struct cand {
    uint32_t marker;
    double sd; /* standard deviation of the distance to m, take units */
} cand;

static int cand_cmp(const void *pa, const void *pb) {
    const cand *a = pa, *b = pb;
    if (a->sd < b->sd)
        return -1;
    if (a->sd > b->sd)
        return 1;
    return a->marker < b->marker ? -1 : a->marker > b->marker;
}

static double dist3f(const float *p, const float *q) {
    double dx = (double)p[0] - q[0], dy = (double)p[1] - q[1], dz = (double)p[2] - q[2];
    return sqrt(dx * dx + dy * dy + dz * dz);
}

/* The rigidity of marker i with m: the standard deviation of their distance over the rows
 * of [lo, hi] where both are visible. The gap rows drop out by themselves (m is NaN). */
static double distance_sd(const tf_take *a, uint32_t m, uint32_t i, uint32_t lo, uint32_t hi) {
    double mean = 0, m2 = 0;
    size_t n = 0;
    for (uint32_t f = lo; f <= hi; f++) {
        if (tf_take_missing(a, f, m) || tf_take_missing(a, f, i))
            continue;
        double d = dist3f(tf_take_at(a, f, m), tf_take_at(a, f, i));
        n++;
        double delta = d - mean;
        mean += delta / (double)n;
        m2 += delta * (d - mean);
    }
    return n ? sqrt(m2 / (double)n) : INFINITY;
}

static void load_points(const tf_take *a, uint32_t f, const uint32_t *idx, size_t n,
                        double *xyz) {
    for (size_t j = 0; j < n; j++) {
        const float *p = tf_take_at(a, f, idx[j]);
        for (int k = 0; k < 3; k++)
            xyz[j * 3 + k] = p[k];
    }
}

int tf_fill_rigid(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    int r = check_job(job, rep);
    if (r < 0)
        return r;
    const tf_take *a = job->a;
    uint32_t m = job->marker, r0 = job->t1 - 1, r1 = job->t2 + 1;
    uint32_t from, to;
    body_range(a, m, &from, &to);
    cand *c = malloc((size_t)(to - from) * sizeof(*c) + 1);
    if (!c) {
        say(rep, "out of memory");
        return failed(rep, TF_E_NOMEM);
    }
    /* Rigidity is judged near the gap (three gap lengths each side), where the body is in
     * the posture the fill needs; far away a joint may have bent. */
    uint32_t len = job->t2 - job->t1 + 1;
    uint64_t reach = 3 * (uint64_t)len;
    uint32_t lo = job->t1 > reach ? (uint32_t)(job->t1 - reach) : 0;
    uint32_t hi = (uint64_t)job->t2 + reach < a->n_frames ? (uint32_t)(job->t2 + reach)
                                                          : a->n_frames - 1;
    size_t nc = 0;
    for (uint32_t i = from; i < to; i++) {
        if (i == m || !tf_take_visible_over(a, i, r0, r1))
            continue;
        c[nc].marker = i;
        c[nc].sd = distance_sd(a, m, i, lo, hi);
        nc++;
    }
    if (nc < 3) {
        free(c);
        say(rep, "only %zu other marker%s of the body %s visible over the gap; rigid needs 3",
            nc, nc == 1 ? "" : "s", nc == 1 ? "is" : "are");
        return failed(rep, TF_E_NOTFOUND);
    }
    qsort(c, nc, sizeof(*c), cand_cmp);
    size_t want = job->p->n_neighbours ? job->p->n_neighbours : 4;
    if (want < 3)
        want = 3;
    if (want > RIGID_MAX)
        want = RIGID_MAX;
    size_t k = nc < want ? nc : want;
    uint32_t idx[RIGID_MAX];
    for (size_t j = 0; j < k; j++)
        idx[j] = c[j].marker;
    free(c);

    double src0[RIGID_MAX * 3], src1[RIGID_MAX * 3], dst[RIGID_MAX * 3];
    load_points(a, r0, idx, k, src0);
    load_points(a, r1, idx, k, src1);
    double m0[3], m1[3];
    for (int q = 0; q < 3; q++) {
        m0[q] = tf_take_at(a, r0, m)[q];
        m1[q] = tf_take_at(a, r1, m)[q];
    }
    size_t n = (size_t)len + 2;
    double rms_sum = 0;
    for (size_t i = 0; i < n; i++) {
        load_points(a, r0 + (uint32_t)i, idx, k, dst);
        tf_xform x0, x1;
        r = tf_fit_xform(src0, dst, NULL, k, TF_FIT_RIGID, &x0);
        if (r == 0)
            r = tf_fit_xform(src1, dst, NULL, k, TF_FIT_RIGID, &x1);
        if (r < 0) {
            say(rep, "the rigid fit of the neighbours failed at row %u (points coincide)",
                r0 + (unsigned)i);
            return failed(rep, TF_E_NOTFOUND);
        }
        double p0[3], p1[3];
        tf_xform_apply(&x0, m0, 1, p0);
        tf_xform_apply(&x1, m1, 1, p1);
        /* Each reference row is exact at its own end, so the blend leans on the nearer. */
        double w = (double)i / (double)(n - 1);
        for (int q = 0; q < 3; q++)
            out[i * 3 + q] = (1 - w) * p0[q] + w * p1[q];
        rms_sum += 0.5 * (x0.rms + x1.rms);
    }
    if (rep) {
        rep->n_refs = (uint32_t)k;
        for (size_t j = 0; j < 8; j++)
            rep->refs[j] = j < k ? (int)idx[j] : -1;
        rep->residual = rms_sum / (double)n;
    }
    say(rep, "rigid fill from the %zu most rigid visible neighbours (first %s)", k,
        marker_name(a, idx[0]));
    return 0;
}

/* ---- PCA ----
 *
 * After Gloersen & Federolf (PLoS ONE 11(3) e0152616, 2016): the body's markers move
 * together, so the principal components of their coordinates over rows where all are
 * seen let the hidden marker be read off the visible ones. Our choices:
 * - Markers: m and the body's markers visible on every row t1-1..t2+1, the nearest
 *   PCA_MAX_MARKERS to m at t1-1 when there are more.
 * - Training rows: the rows of a window around the gap (ten gap lengths or ten seconds
 *   each side, whichever is longer) where all of those markers are visible.
 * - Centring per coordinate (tf_pca); before it, each marker's three coordinates are
 *   weighted by how near it is to m: w = 1 / (1 + (d / d0)^2), d its mean distance to m
 *   over the training rows, d0 the median of those distances, m itself 1. This is the
 *   paper's idea of letting nearby markers dominate, in our own form; the weights cancel
 *   out of m's reconstruction except through which directions the components favour.
 * - Components: the fewest covering PCA_VARIANCE of the weighted variance, at most one
 *   per PCA_COORDS_PER_COMPONENT visible coordinates and at most rows - 1.
 * - Reconstruction: per row (m treated as unknown on t1-1 and t2+1 too, so the seam step
 *   sees the true endpoint error), the component scores minimising the squared residual
 *   on the visible coordinates (least squares, tf_pca_reconstruct), then m from them.
 *   The paper's iterative variant was not needed: the visible set is fixed per span.
 * These constants were chosen on G5 (walk_free_01..03, 73-75 frames at 60 Hz, which the
 * unit test also uses) and checked on G6 (opensim walking2, walking5, test_walking:
 * 250 Hz, 3-5 s, markers LFHD CLAV RTB2 LMT2 RASI LTH2), median RMSE at 0.5 / 1 s:
 *   40 markers, 99 %, no cap:      G6 34-40 / 41-46 mm
 *   40 markers, 99.99 %, no cap:   G6 6-8 / 14-16 mm
 *   40 markers, 99.9999 %, cap 4:  G6 3.4-4.0 / 6.4-7.4 mm, G5 15.8 / 63.0 mm
 *   40 markers, all components:    G6 40-67 / 101-122 mm
 *   12 markers, 99.9999 %, cap 4:  G6 3.1-3.7 / 5.4-5.7 mm, G5 7.7 / 36.9 mm (the choice)
 *   12 markers, no distance weights: G6 3.6-4.5 / 6.7-7.1 mm, G5 10.0 / 38.0 mm. */

typedef struct near {
    uint32_t marker;
    double d;
} near;

static int near_cmp(const void *pa, const void *pb) {
    const near *a = pa, *b = pb;
    if (a->d < b->d)
        return -1;
    if (a->d > b->d)
        return 1;
    return a->marker < b->marker ? -1 : a->marker > b->marker;
}

static int dbl_cmp(const void *pa, const void *pb) {
    double a = *(const double *)pa, b = *(const double *)pb;
    return a < b ? -1 : a > b;
}

int tf_fill_pca(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    int r = check_job(job, rep);
    if (r < 0)
        return r;
    const tf_take *a = job->a;
    uint32_t m = job->marker, r0 = job->t1 - 1, r1 = job->t2 + 1;
    uint32_t from, to;
    body_range(a, m, &from, &to);
    uint32_t len = job->t2 - job->t1 + 1;

    near *nb = malloc((size_t)(to - from) * sizeof(*nb) + 1);
    uint32_t *set = NULL, *trows = NULL;
    double *x = NULL, *mean = NULL, *vals = NULL, *vecs = NULL, *work = NULL, *wt = NULL;
    double *row = NULL, *dists = NULL;
    if (!nb) {
        r = TF_E_NOMEM;
        goto done;
    }
    size_t ns = 0;
    for (uint32_t i = from; i < to; i++)
        if (i != m && tf_take_visible_over(a, i, r0, r1)) {
            nb[ns].marker = i;
            nb[ns].d = dist3f(tf_take_at(a, r0, m), tf_take_at(a, r0, i));
            ns++;
        }
    if (ns == 0) {
        say(rep, "no other marker of the body is visible over the gap; pca needs some");
        r = TF_E_NOTFOUND;
        goto done;
    }
    qsort(nb, ns, sizeof(*nb), near_cmp);
    if (ns > PCA_MAX_MARKERS)
        ns = PCA_MAX_MARKERS;
    size_t nm = ns + 1, d = 3 * nm;
    set = malloc(nm * sizeof(*set));
    if (!set) {
        r = TF_E_NOMEM;
        goto done;
    }
    set[0] = m;
    for (size_t j = 0; j < ns; j++)
        set[j + 1] = nb[j].marker;

    double rate = a->rate_hz > 0 && isfinite(a->rate_hz) ? a->rate_hz : 60.0;
    double wside = 10.0 * (double)len > 10.0 * rate ? 10.0 * (double)len : 10.0 * rate;
    uint32_t lo = (double)job->t1 > wside ? (uint32_t)((double)job->t1 - wside) : 0;
    uint32_t hi = (double)job->t2 + wside < (double)a->n_frames - 1
                      ? (uint32_t)((double)job->t2 + wside)
                      : a->n_frames - 1;
    trows = malloc(((size_t)(hi - lo) + 1) * sizeof(*trows));
    if (!trows) {
        r = TF_E_NOMEM;
        goto done;
    }
    size_t nt = 0;
    for (uint32_t f = lo; f <= hi; f++) {
        bool all = true;
        for (size_t j = 0; j < nm && all; j++)
            all = !tf_take_missing(a, f, set[j]);
        if (all)
            trows[nt++] = f;
    }
    if (nt < PCA_MIN_ROWS) {
        say(rep, "only %zu rows near the gap show m and its %zu visible neighbours; pca needs %d",
            nt, ns, PCA_MIN_ROWS);
        r = TF_E_NOTFOUND;
        goto done;
    }

    /* Distance weights from the mean distance to m over the training rows. */
    wt = malloc(nm * sizeof(*wt));
    dists = malloc(nm * sizeof(*dists));
    if (!wt || !dists) {
        r = TF_E_NOMEM;
        goto done;
    }
    dists[0] = 0;
    for (size_t j = 1; j < nm; j++) {
        double s = 0;
        for (size_t q = 0; q < nt; q++)
            s += dist3f(tf_take_at(a, trows[q], m), tf_take_at(a, trows[q], set[j]));
        dists[j] = s / (double)nt;
    }
    memcpy(wt, dists, nm * sizeof(*wt));
    qsort(wt + 1, ns, sizeof(*wt), dbl_cmp);
    double d0 = wt[1 + ns / 2];
    if (!(d0 > 0))
        d0 = 1;
    wt[0] = 1;
    for (size_t j = 1; j < nm; j++) {
        double u = dists[j] / d0;
        wt[j] = 1.0 / (1.0 + u * u);
    }

    x = malloc(nt * d * sizeof(*x));
    mean = malloc(d * sizeof(*mean));
    vals = malloc(d * sizeof(*vals));
    vecs = malloc(d * d * sizeof(*vecs));
    work = malloc((d * d > d * (d + 1) ? d * d : d * (d + 1)) * sizeof(*work));
    row = malloc(d * sizeof(*row));
    if (!x || !mean || !vals || !vecs || !work || !row) {
        r = TF_E_NOMEM;
        goto done;
    }
    for (size_t q = 0; q < nt; q++)
        for (size_t j = 0; j < nm; j++)
            for (int k = 0; k < 3; k++)
                x[q * d + j * 3 + k] = wt[j] * tf_take_at(a, trows[q], set[j])[k];
    r = tf_pca(x, nt, d, mean, vals, vecs, work, NULL);
    if (r < 0) {
        say(rep, "the principal components of the training rows could not be computed");
        r = TF_E_NOTFOUND;
        goto done;
    }
    double total = 0;
    for (size_t j = 0; j < d; j++)
        total += vals[j] > 0 ? vals[j] : 0;
    /* At most as many components as the visible coordinates can determine, and no more
     * than the training rows can span. */
    size_t kmax = 3 * ns / PCA_COORDS_PER_COMPONENT;
    if (kmax > nt - 1)
        kmax = nt - 1;
    if (kmax < 1)
        kmax = 1;
    size_t k = 0;
    double cum = 0;
    while (k < kmax && (k == 0 || cum < PCA_VARIANCE * total)) {
        cum += vals[k] > 0 ? vals[k] : 0;
        k++;
    }
    size_t n = (size_t)len + 2;
    for (size_t i = 0; i < n; i++) {
        uint32_t f = r0 + (uint32_t)i;
        for (size_t j = 0; j < nm; j++)
            for (int q = 0; q < 3; q++)
                row[j * 3 + q] = j == 0 ? NAN : wt[j] * tf_take_at(a, f, set[j])[q];
        /* A system made singular by rounding loses its weakest component and tries again. */
        size_t kk = k;
        while ((r = tf_pca_reconstruct(mean, vecs, d, kk, row, work)) == TF_E_RANGE && kk > 1)
            kk--;
        if (r < 0) {
            say(rep, "the visible markers do not determine the components at row %u", f);
            r = TF_E_NOTFOUND;
            goto done;
        }
        for (int q = 0; q < 3; q++)
            out[i * 3 + q] = row[q];
    }
    if (rep) {
        rep->n_refs = (uint32_t)(ns < 8 ? ns : 8);
        for (size_t j = 0; j < 8; j++)
            rep->refs[j] = j < ns ? (int)set[j + 1] : -1;
    }
    say(rep, "pca fill: %zu components of %zu markers over %zu training rows", k, nm, nt);
done:
    free(nb);
    free(set);
    free(trows);
    free(x);
    free(mean);
    free(vals);
    free(vecs);
    free(work);
    free(wt);
    free(row);
    free(dists);
    if (r == TF_E_NOMEM)
        say(rep, "out of memory");
    return r < 0 ? failed(rep, r) : 0;
}
