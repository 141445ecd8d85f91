/* The default fill: tries the candidate methods on proxy spans of the same take, where the
 * truth is known, and fills the real gap with the one that did best there. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "fill_internal.h"
#include "tf_fill.h"

/* Linear joins the candidates for gaps up to this long, spline up to SPLINE_MAX_S: the
 * reference measurements (method.md) have spline best only at 0.1-0.25 s and hundreds of
 * millimetres off from 1 s on, so longer gaps would only give a proxy a chance to pick
 * it by luck. */
#define LINEAR_MAX_S 0.1
#define SPLINE_MAX_S 0.5
/* PCA trains on up to 10 s each side of the gap, a few milliseconds per run on a long
 * take. With a solo take it joins only when its training block (rows x body markers) is
 * at most this big: on every shared pair it measured worse than solo, so on long takes it
 * would cost the time budget and change nothing. Without a solo take it always joins. */
#define PCA_AUTO_CELLS 60000.0
#define MAX_PROXIES 8
#define RACE_FACTOR 3.0
#define SOLO_MARGIN 1.5

/* The candidates, in the order they are tried and listed. */
static const tf_fill_method cand_order[] = {TF_FILL_SOLO, TF_FILL_RIGID, TF_FILL_PCA,
                                            TF_FILL_SPLINE, TF_FILL_LINEAR};
#define N_CAND (sizeof(cand_order) / sizeof(cand_order[0]))

/* A proxy: marker `marker` hidden over t1..t2 of the scratch take (scratch rows), with
 * the truth in A. `from..to` are the scratch rows its hiding touched, restored after. */
typedef struct proxy {
    uint32_t marker, t1, t2;
    uint32_t from, to;
    bool elsewhere; /* m itself on another span, with the gap's occlusion pattern */
} proxy;

/* Everything one auto call works on: a row crop of A (so hiding proxies costs a copy of
 * the rows that matter, not of the take), its job, and the shared solo warp. */
typedef struct auto_ctx {
    const tf_fill_job *job;
    tf_take crop;        /* shares A's names and bodies; owns xyz */
    uint32_t lo;         /* A row of crop row 0 */
    tf_fill_job cjob;    /* the real gap on the crop */
    tf_solo_warp *warp;  /* NULL when solo cannot run */
    uint8_t *exclude;    /* markers kept out of the warp's references (the proxies) */
} auto_ctx;

static void restore_rows(auto_ctx *c, uint32_t from, uint32_t to) {
    size_t stride = (size_t)c->crop.n_markers * 3;
    memcpy(c->crop.xyz + (size_t)from * stride,
           c->job->a->xyz + ((size_t)from + c->lo) * stride,
           ((size_t)(to - from) + 1) * stride * sizeof(float));
}

static void hide(tf_take *t, uint32_t row, uint32_t mk) {
    float *p = tf_take_at(t, row, mk);
    p[0] = p[1] = p[2] = NAN;
}

/* The seam ramp of tf_fill(), for predictions made outside it (solo with the shared
 * warp): the prediction over t1-1..t2+1 is offset so it meets the take at both ends. */
static void ramp(const tf_take *a, uint32_t m, uint32_t t1, uint32_t t2, const double *pred,
                 float *ret_xyz) {
    size_t n = (size_t)(t2 - t1) + 3;
    const float *pa = tf_take_at(a, t1 - 1, m), *pb = tf_take_at(a, t2 + 1, m);
    double e0[3], e1[3];
    for (int k = 0; k < 3; k++) {
        e0[k] = pa[k] - pred[k];
        e1[k] = pb[k] - pred[(n - 1) * 3 + k];
    }
    for (size_t i = 1; i + 1 < n; i++) {
        double w = (double)i / (double)(n - 1);
        for (int k = 0; k < 3; k++)
            ret_xyz[(i - 1) * 3 + k] = (float)(pred[i * 3 + k] + (1 - w) * e0[k] + w * e1[k]);
    }
}

/* Runs one candidate on one proxy (the scratch already has it hidden) and returns its
 * RMSE against A's truth, or a negative code. */
static double run_proxy(auto_ctx *c, tf_fill_method meth, const proxy *px, double *pred,
                        float *fill) {
    tf_fill_job pj = c->cjob;
    pj.marker = px->marker;
    pj.t1 = px->t1;
    pj.t2 = px->t2;
    tf_fill_report rep = {0};
    tf_fill_report_init(&rep, meth);
    int rc;
    if (meth == TF_FILL_SOLO) {
        rc = tf_solo_fill_warped(&pj, c->warp, pred, &rep);
        if (rc == 0) {
            size_t n = (size_t)(px->t2 - px->t1) + 3;
            for (size_t i = 0; i < 3 * n; i++)
                if (!isfinite(pred[i]))
                    rc = TF_E_RANGE;
        }
        if (rc == 0)
            ramp(&c->crop, px->marker, px->t1, px->t2, pred, fill);
    } else {
        rc = tf_fill(meth, &pj, fill, &rep);
    }
    if (rc < 0)
        return rc;
    double se = 0;
    for (uint32_t t = px->t1; t <= px->t2; t++) {
        const float *tr = tf_take_at(c->job->a, t + c->lo, px->marker);
        for (int k = 0; k < 3; k++) {
            double e = (double)fill[(t - px->t1) * 3 + k] - tr[k];
            se += e * e;
        }
    }
    return sqrt(se / (double)(px->t2 - px->t1 + 1));
}

/* The proxies: m itself on the nearest equal-length span inside the solo window where it
 * is visible (with the gap's occlusion pattern copied there, so a covered region stays
 * covered), then m's nearest visible neighbours hidden over the gap's own rows, up to
 * n_proxies in all. Crop rows throughout. */
static size_t find_proxies(auto_ctx *c, proxy *px, size_t want) {
    const tf_take *a = &c->crop;
    const tf_fill_job *j = &c->cjob;
    uint32_t m = j->marker, t1 = j->t1, t2 = j->t2, len = t2 - t1 + 1;
    uint32_t w0, w3;
    tf_fill_window(j, &w0, &w3);
    size_t n = 0;
    /* Elsewhere: candidate starts nearest to the gap first, before and after in turn. */
    for (uint32_t d = 0; n < 1 && want > 0; d++) {
        bool any = false;
        for (int side = 0; side < 2 && n < 1; side++) {
            long s1;
            if (side == 0)
                s1 = (long)t1 - 1 - (long)len - (long)d; /* ends at t1 - 2 - d */
            else
                s1 = (long)t2 + 2 + (long)d;
            long s2 = s1 + (long)len - 1;
            if (s1 - 1 < (long)w0 || s2 + 1 > (long)w3 || s1 < 1)
                continue;
            any = true;
            if (!tf_take_visible_over(a, m, (uint32_t)s1 - 1, (uint32_t)s2 + 1))
                continue;
            px[n].marker = m;
            px[n].t1 = (uint32_t)s1;
            px[n].t2 = (uint32_t)s2;
            px[n].from = (uint32_t)s1;
            px[n].to = (uint32_t)s2;
            px[n].elsewhere = true;
            n++;
        }
        if (!any)
            break;
    }
    /* Neighbours: the body's markers visible over the gap and its two seam rows, nearest
     * to m at the row before the gap; those the solo take lacks only when none has it. */
    uint32_t body = tf_take_body_of(a, m), from = 0, to = a->n_markers;
    if (body < a->n_bodies) {
        from = a->bodies[body].first;
        to = from + a->bodies[body].count;
    }
    const float *pm = tf_take_at(a, t1 - 1, m);
    for (int pass = 0; pass < 2 && n < want; pass++) {
        while (n < want) {
            double best = INFINITY;
            uint32_t bi = UINT32_MAX;
            for (uint32_t i = from; i < to; i++) {
                if (i == m)
                    continue;
                bool mapped = j->b && j->b_map && j->b_map[i] >= 0;
                if (pass == 0 && j->b && !mapped)
                    continue;
                bool used = false;
                for (size_t q = 0; q < n; q++)
                    used |= px[q].marker == i;
                if (used || !tf_take_visible_over(a, i, t1 - 1, t2 + 1))
                    continue;
                const float *pi = tf_take_at(a, t1 - 1, i);
                double dd = 0;
                for (int k = 0; k < 3; k++)
                    dd += ((double)pi[k] - pm[k]) * ((double)pi[k] - pm[k]);
                if (dd < best) {
                    best = dd;
                    bi = i;
                }
            }
            if (bi == UINT32_MAX)
                break;
            px[n].marker = bi;
            px[n].t1 = t1;
            px[n].t2 = t2;
            px[n].from = t1;
            px[n].to = t2;
            px[n].elsewhere = false;
            n++;
        }
    }
    return n;
}

/* Hides a proxy in the scratch take. */
static void proxy_hide(auto_ctx *c, const proxy *px) {
    tf_take *s = &c->crop;
    if (!px->elsewhere) {
        for (uint32_t t = px->t1; t <= px->t2; t++)
            hide(s, t, px->marker);
        return;
    }
    uint32_t t1 = c->cjob.t1;
    for (uint32_t t = px->t1; t <= px->t2; t++) {
        uint32_t g = t1 + (t - px->t1);
        for (uint32_t i = 0; i < s->n_markers; i++)
            if (i == px->marker || tf_take_missing(s, g, i))
                hide(s, t, i);
    }
}

static void fmt_mm(char *buf, size_t len, double v, double scale) {
    if (isfinite(v))
        snprintf(buf, len, "%.3g", v * scale);
    else
        snprintf(buf, len, "-");
}

/* Copies what a method reported about its fill into auto's report. */
static void take_report(tf_fill_report *rep, const tf_fill_report *r) {
    memcpy(rep->refs, r->refs, sizeof(rep->refs));
    rep->n_refs = r->n_refs;
    rep->sigma = r->sigma;
    rep->axis = r->axis;
    rep->tier = r->tier;
    rep->delta_t = r->delta_t;
    rep->corr_rate = r->corr_rate;
    rep->t0 = r->t0;
    rep->t3 = r->t3;
    rep->b_t0 = r->b_t0;
    rep->b_t3 = r->b_t3;
    rep->residual = r->residual;
}

int tf_fill_auto(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    tf_fill_report local;
    if (!rep) {
        memset(&local, 0, sizeof(local));
        tf_fill_report_init(&local, TF_FILL_AUTO);
        rep = &local;
    }
    if (!job || !job->a || !job->p || job->marker >= job->a->n_markers || job->t1 < 1 ||
        job->t2 < job->t1 || job->t2 + 1 >= job->a->n_frames) {
        snprintf(rep->why, sizeof(rep->why), "auto: the span is not an interior gap");
        return TF_E_ARG;
    }
    const tf_take *a = job->a;
    uint32_t m = job->marker, len = job->t2 - job->t1 + 1;
    double rate = a->rate_hz > 0 && isfinite(a->rate_hz) ? a->rate_hz : 60.0;
    bool have_b = job->b && job->b_map && job->b_map[m] >= 0;
    bool can[TF_FILL_N_METHODS] = {false};
    can[TF_FILL_SOLO] = have_b;
    can[TF_FILL_RIGID] = true;
    can[TF_FILL_SPLINE] = len <= SPLINE_MAX_S * rate || len <= 2;
    can[TF_FILL_LINEAR] = len <= LINEAR_MAX_S * rate || len <= 2;
    uint32_t body = tf_take_body_of(a, m);
    double body_markers = body < a->n_bodies ? a->bodies[body].count : a->n_markers;
    double pca_side = 10.0 * len > 10.0 * rate ? 10.0 * len : 10.0 * rate;
    double pca_rows = 2 * pca_side + len;
    if (pca_rows > a->n_frames)
        pca_rows = a->n_frames;
    can[TF_FILL_PCA] = !have_b || pca_rows * body_markers <= PCA_AUTO_CELLS;

    /* The crop: the solo window, plus what the same-take methods look at around any span
     * inside it (rigid three gap lengths, spline its samples, PCA its training block). */
    uint32_t w0, w3;
    tf_fill_window(job, &w0, &w3);
    double margin = 3.0 * len + 2.0 * (job->p->spline_side ? job->p->spline_side : 8) + 4;
    if (can[TF_FILL_PCA] && pca_side + len + 2 > margin)
        margin = pca_side + len + 2;
    uint32_t lo = (double)w0 > margin ? (uint32_t)((double)w0 - margin) : 0;
    uint32_t hi = (double)w3 + margin < (double)a->n_frames - 1 ? (uint32_t)((double)w3 + margin)
                                                                : a->n_frames - 1;
    auto_ctx c;
    memset(&c, 0, sizeof(c));
    c.job = job;
    c.crop = *a;
    c.lo = lo;
    c.crop.n_frames = hi - lo + 1;
    size_t stride = (size_t)a->n_markers * 3;
    size_t npred = 3 * ((size_t)len + 2);
    c.crop.xyz = malloc((size_t)c.crop.n_frames * stride * sizeof(float));
    c.exclude = calloc(a->n_markers + 1, 1);
    double *pred = malloc(npred * sizeof(double));
    float *fill = malloc(npred * sizeof(float));
    int rc = 0;
    if (!c.crop.xyz || !c.exclude || !pred || !fill) {
        rc = TF_E_NOMEM;
        goto done;
    }
    memcpy(c.crop.xyz, a->xyz + (size_t)lo * stride,
           (size_t)c.crop.n_frames * stride * sizeof(float));
    c.cjob = *job;
    c.cjob.a = &c.crop;
    c.cjob.t1 = job->t1 - lo;
    c.cjob.t2 = job->t2 - lo;

    size_t want = job->p->n_proxies ? job->p->n_proxies : 2;
    if (want > MAX_PROXIES)
        want = MAX_PROXIES;
    proxy px[MAX_PROXIES];
    size_t np = find_proxies(&c, px, want);
    if (can[TF_FILL_SOLO]) {
        for (size_t q = 0; q < np; q++)
            if (!px[q].elsewhere)
                c.exclude[px[q].marker] = 1;
        char why[160];
        if (tf_solo_warp_new(&c.cjob, c.exclude, &c.warp, why, sizeof(why)) < 0) {
            /* Without solo, PCA is in whatever it costs (its proxies then train on the
             * crop, which may be shorter than its own window: a pessimistic score). */
            c.warp = NULL;
            can[TF_FILL_SOLO] = false;
            can[TF_FILL_PCA] = true;
        }
    }

    /* Every candidate on every proxy: the score is the RMS of its proxy RMSEs, over the
     * proxies it could fill; one that fails on more than half of them is out. */
    double score[TF_FILL_N_METHODS];
    for (unsigned k = 0; k < TF_FILL_N_METHODS; k++)
        score[k] = NAN;
    if (np > 0) {
        double se[TF_FILL_N_METHODS] = {0};
        size_t ran[TF_FILL_N_METHODS] = {0};
        bool out_of_race[TF_FILL_N_METHODS] = {false};
        for (size_t q = 0; q < np; q++) {
            proxy_hide(&c, &px[q]);
            double best = INFINITY;
            for (size_t k = 0; k < N_CAND; k++) {
                tf_fill_method me = cand_order[k];
                if (!can[me] || out_of_race[me])
                    continue;
                double e = run_proxy(&c, me, &px[q], pred, fill);
                if (e >= 0) {
                    se[me] += e * e;
                    ran[me]++;
                    if (e < best)
                        best = e;
                }
            }
            restore_rows(&c, px[q].from, px[q].to);
            /* A race: a candidate RACE_FACTOR times worse than the best on this proxy
             * is not run on the next ones (it keeps the score it has), which bounds
             * the cost without changing any close call. */
            for (size_t k = 0; k < N_CAND; k++) {
                tf_fill_method me = cand_order[k];
                if (can[me] && ran[me] && sqrt(se[me] / (double)ran[me]) > RACE_FACTOR * best)
                    out_of_race[me] = true;
            }
        }
        for (size_t k = 0; k < N_CAND; k++) {
            tf_fill_method me = cand_order[k];
            if (can[me] && ran[me] > 0 && (out_of_race[me] || 2 * ran[me] >= np))
                score[me] = sqrt(se[me] / (double)ran[me]);
        }
    }
    for (unsigned k = 0; k < TF_FILL_N_METHODS; k++)
        rep->proxy_rmse[k] = score[k];

    /* The order to try on m: by proxy score, except that solo keeps first place unless
     * another candidate's proxy error is below solo's / SOLO_MARGIN. The proxies are
     * biased against solo: a neighbour proxy hides one more of m's neighbours than the
     * real gap does, which is what solo's local fit leans on; and solo was the best fill
     * in every cell measured from 0.25 s up (G5, G9, G4; see test_fill_solo.c). With no
     * score at all (no proxy could be made, or none ran), or when every scored candidate
     * fails on m, the rest follow in a fixed order by the same measurements. */
    tf_fill_method order[N_CAND];
    size_t no = 0, n_scored;
    for (size_t k = 0; k < N_CAND; k++)
        if (can[cand_order[k]] && isfinite(score[cand_order[k]]))
            order[no++] = cand_order[k];
    for (size_t x = 1; x < no; x++)
        for (size_t y = x; y > 0 && score[order[y]] < score[order[y - 1]]; y--) {
            tf_fill_method t = order[y];
            order[y] = order[y - 1];
            order[y - 1] = t;
        }
    bool kept_solo = false;
    if (no > 1 && order[0] != TF_FILL_SOLO && isfinite(score[TF_FILL_SOLO]) &&
        score[order[0]] * SOLO_MARGIN > score[TF_FILL_SOLO]) {
        size_t at = 0;
        while (order[at] != TF_FILL_SOLO)
            at++;
        for (; at > 0; at--)
            order[at] = order[at - 1];
        order[0] = TF_FILL_SOLO;
        kept_solo = true;
    }
    n_scored = no;
    static const tf_fill_method fixed[] = {TF_FILL_SOLO, TF_FILL_RIGID, TF_FILL_PCA,
                                           TF_FILL_SPLINE, TF_FILL_LINEAR};
    for (size_t k = 0; k < N_CAND; k++) {
        bool listed = fixed[k] == TF_FILL_SOLO && !c.warp;
        for (size_t q = 0; q < no; q++)
            listed |= order[q] == fixed[k];
        if (!listed)
            order[no++] = fixed[k];
    }

    rc = TF_E_NOTFOUND;
    tf_fill_report r;
    tf_fill_method chosen = TF_FILL_AUTO;
    size_t at = 0;
    for (; at < no && rc < 0; at++) {
        memset(&r, 0, sizeof(r));
        tf_fill_report_init(&r, order[at]);
        if (order[at] == TF_FILL_SOLO)
            rc = tf_solo_fill_warped(&c.cjob, c.warp, out, &r);
        else
            rc = tf_fill_method_fn(order[at])(job, out, &r);
        if (rc == 0)
            chosen = order[at];
    }
    if (rc < 0) {
        snprintf(rep->why, sizeof(rep->why), "auto: no candidate method could fill the gap");
        goto done;
    }
    take_report(rep, &r);
    rep->method = chosen;

    /* The sentence: the choice, then every other candidate's proxy error. */
    double scale = tf_units_to_mm(a->units);
    const char *unit = scale != 1.0 || strcmp(a->units, "mm") == 0 ? "mm" : a->units;
    char num[32];
    if (isfinite(score[chosen])) {
        fmt_mm(num, sizeof(num), score[chosen], scale);
        size_t w = (size_t)snprintf(rep->why, sizeof(rep->why), "%s: proxy RMSE %s %s",
                                    tf_fill_method_name(chosen), num, unit);
        bool first = true;
        for (size_t k = 0; k < n_scored && w < sizeof(rep->why); k++) {
            if (order[k] == chosen)
                continue;
            fmt_mm(num, sizeof(num), score[order[k]], scale);
            w += (size_t)snprintf(rep->why + w, sizeof(rep->why) - w, "%s %s %s",
                                  first ? " vs" : ",", tf_fill_method_name(order[k]), num);
            first = false;
        }
        if (w < sizeof(rep->why))
            snprintf(rep->why + w, sizeof(rep->why) - w, " (%zu prox%s%s%s)", np,
                     np == 1 ? "y" : "ies", kept_solo ? "; solo kept within the margin" : "",
                     at > 1 ? "; better candidates failed on the gap" : "");
    } else {
        snprintf(rep->why, sizeof(rep->why), "%s: %s, so a fixed order chose it",
                 tf_fill_method_name(chosen),
                 np ? "no candidate ran on the proxy spans" : "no proxy span could be made");
    }
    rc = 0;
done:
    tf_solo_warp_free(c.warp);
    free(c.crop.xyz);
    free(c.exclude);
    free(pred);
    free(fill);
    return rc;
}
