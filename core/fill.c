/* The fill's common part: method names, defaults, the window, marker mapping, and tf_fill(),
 * which runs one method and joins its prediction to the take with the seam ramp. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fill_internal.h"
#include "tf_error.h"
#include "tf_fill.h"

static const struct {
    const char *name;
    bool solo;
    tf_fill_fn fn;
} methods[TF_FILL_N_METHODS] = {
#define TF_FILL_ROW(name, text, solo) {text, solo, NULL},
    TF_FILL_METHOD_MAP(TF_FILL_ROW)
#undef TF_FILL_ROW
};

tf_fill_fn tf_fill_method_fn(tf_fill_method m) {
    switch (m) {
    case TF_FILL_LINEAR: return tf_fill_linear;
    case TF_FILL_SPLINE: return tf_fill_spline;
    case TF_FILL_RIGID: return tf_fill_rigid;
    case TF_FILL_PCA: return tf_fill_pca;
    case TF_FILL_PAPER: return tf_fill_paper;
    case TF_FILL_SOLO: return tf_fill_solo;
    case TF_FILL_AUTO: return tf_fill_auto;
    default: return NULL;
    }
}

const char *tf_fill_method_name(tf_fill_method m) {
    return (unsigned)m < TF_FILL_N_METHODS ? methods[m].name : "unknown";
}

bool tf_fill_method_needs_solo(tf_fill_method m) {
    return (unsigned)m < TF_FILL_N_METHODS && methods[m].solo;
}

int tf_fill_method_parse(const char *name, tf_fill_method *ret) {
    for (unsigned i = 0; i < TF_FILL_N_METHODS; i++)
        if (strcmp(name, methods[i].name) == 0) {
            *ret = (tf_fill_method)i;
            return 0;
        }
    return TF_E_ARG;
}

const char *tf_paper_tier_name(tf_paper_tier t) {
    static const char *const names[] = {
#define TF_TIER_NAME(name, text) text,
        TF_PAPER_TIER_MAP(TF_TIER_NAME)
#undef TF_TIER_NAME
    };
    return (unsigned)t < sizeof(names) / sizeof(names[0]) ? names[t] : "unknown";
}

void tf_fill_params_default(tf_fill_params *p) {
    memset(p, 0, sizeof(*p));
    p->k = 2.0;
    p->context_max = 0;
    p->spline_side = 8;
    p->sigma0 = 0;
    p->sigma_max = 500;
    p->d_sigma = 0;
    p->tol = 0;
    p->paper_ref = -1;
    p->n_refs = 4;
    p->n_neighbours = 4;
    p->n_proxies = 2;
}

void tf_fill_params_live(tf_fill_params *p, double k, double context_max_s, double rate_hz) {
    tf_fill_params_default(p);
    p->k = k;
    double frames = context_max_s * rate_hz;
    if (!isfinite(frames) || frames <= 0)
        p->context_max = 0;
    else
        p->context_max = frames >= (double)UINT32_MAX ? UINT32_MAX : (uint32_t)lround(frames);
    p->window_only = true;
}

tf_fill_method tf_fill_live_method(tf_fill_method method, uint32_t length, uint32_t short_max) {
    return length <= short_max ? TF_FILL_SPLINE : method;
}

void tf_fill_window(const tf_fill_job *job, uint32_t *ret_t0, uint32_t *ret_t3) {
    double len = (double)(job->t2 - job->t1);
    double side = job->p->k * (len > 1 ? len : 1);
    if (job->p->context_max && side > job->p->context_max)
        side = job->p->context_max;
    double t0 = (double)job->t1 - side, t3 = (double)job->t2 + side;
    *ret_t0 = t0 < 0 ? 0 : (uint32_t)floor(t0);
    double last = (double)job->a->n_frames - 1;
    *ret_t3 = t3 > last ? (uint32_t)last : (uint32_t)ceil(t3);
}

bool tf_take_visible_over(const tf_take *t, uint32_t marker, uint32_t from, uint32_t to) {
    for (uint32_t f = from; f <= to && f < t->n_frames; f++)
        if (tf_take_missing(t, f, marker))
            return false;
    return from <= to && to < t->n_frames;
}

uint32_t tf_fill_map_body(const tf_take *a, uint32_t body, const tf_take *b, int32_t *ret_map) {
    for (uint32_t i = 0; i < a->n_markers; i++)
        ret_map[i] = -1;
    if (!b || body >= a->n_bodies)
        return 0;
    /* Prefer B's body of the same name; a solo take usually holds one body, named after its
     * file, so fall back to all of B. */
    uint32_t bfrom = 0, bto = b->n_markers;
    for (uint32_t k = 0; k < b->n_bodies; k++)
        if (strcmp(b->bodies[k].name, a->bodies[body].name) == 0) {
            bfrom = b->bodies[k].first;
            bto = bfrom + b->bodies[k].count;
        }
    uint32_t mapped = 0;
    const tf_take_body *ab = &a->bodies[body];
    for (uint32_t i = ab->first; i < ab->first + ab->count; i++) {
        if (!a->names[i])
            continue;
        for (uint32_t j = bfrom; j < bto; j++)
            if (b->names[j] && strcmp(a->names[i], b->names[j]) == 0) {
                ret_map[i] = (int32_t)j;
                mapped++;
                break;
            }
    }
    return mapped;
}

void tf_fill_report_init(tf_fill_report *rep, tf_fill_method m) {
    tf_paper_step *steps = rep->steps;
    size_t cap = rep->cap_steps;
    memset(rep, 0, sizeof(*rep));
    rep->steps = steps;
    rep->cap_steps = cap;
    rep->method = m;
    rep->axis = -1;
    rep->sigma = NAN;
    rep->delta_t = NAN;
    rep->corr_rate = NAN;
    rep->residual = NAN;
    rep->b_t0 = rep->b_t3 = NAN;
    for (int i = 0; i < 3; i++)
        rep->corr_rate_axis[i] = NAN;
    for (int i = 0; i < 8; i++)
        rep->refs[i] = -1;
    for (int i = 0; i < TF_FILL_N_METHODS; i++)
        rep->proxy_rmse[i] = NAN;
}

int tf_fill(tf_fill_method method, const tf_fill_job *job, float *ret_xyz, tf_fill_report *rep) {
    tf_fill_report local;
    if (!rep) {
        memset(&local, 0, sizeof(local));
        rep = &local;
    }
    tf_fill_report_init(rep, method);
    tf_fill_fn fn = tf_fill_method_fn(method);
    const tf_take *a = job->a;
    if (!fn || !a || job->marker >= a->n_markers || job->t1 < 1 || job->t2 < job->t1 ||
        job->t2 + 1 >= a->n_frames || tf_take_missing(a, job->t1 - 1, job->marker) ||
        tf_take_missing(a, job->t2 + 1, job->marker)) {
        snprintf(rep->why, sizeof(rep->why), "the span is not an interior gap of the marker");
        return rep->code = TF_E_ARG;
    }
    if (tf_fill_method_needs_solo(method) && (!job->b || !job->b_map)) {
        snprintf(rep->why, sizeof(rep->why), "%s needs a solo take", tf_fill_method_name(method));
        return rep->code = TF_E_ARG;
    }
    /* Live: a view of rows t0..t3 (no copy), so the method cannot read past the context
     * the daemon waited for. */
    tf_take crop;
    tf_fill_job cjob;
    uint32_t t0 = 0, t3;
    if (job->p && job->p->window_only) {
        tf_fill_window(job, &t0, &t3);
        crop = *a;
        crop.n_frames = t3 - t0 + 1;
        crop.xyz = a->xyz + (size_t)t0 * a->n_markers * 3;
        crop.first_frame = a->first_frame + (int32_t)t0;
        cjob = *job;
        cjob.a = &crop;
        cjob.t1 = job->t1 - t0;
        cjob.t2 = job->t2 - t0;
        job = &cjob;
        a = &crop; /* the seam below reads the same rows */
    }
    size_t n = (size_t)(job->t2 - job->t1) + 3;
    double *out = malloc(n * 3 * sizeof(*out));
    if (!out)
        return rep->code = TF_E_NOMEM;
    int r = fn(job, out, rep);
    if (t0 && (rep->method == TF_FILL_PAPER || rep->method == TF_FILL_SOLO)) {
        rep->t0 += t0; /* back to rows of the caller's take */
        rep->t3 += t0;
    }
    if (r == 0) {
        for (size_t i = 0; i < n * 3; i++)
            if (!isfinite(out[i])) {
                r = TF_E_RANGE;
                snprintf(rep->why, sizeof(rep->why), "%s produced a non-finite value",
                         tf_fill_method_name(rep->method));
                break;
            }
    }
    if (r < 0) {
        free(out);
        return rep->code = r;
    }
    /* Seam: offsets at the two known rows, ramped linearly across the gap. */
    const float *pa = tf_take_at(a, job->t1 - 1, job->marker);
    const float *pb = tf_take_at(a, job->t2 + 1, job->marker);
    double e0[3], e1[3], j0 = 0, j1 = 0;
    for (int k = 0; k < 3; k++) {
        e0[k] = pa[k] - out[k];
        e1[k] = pb[k] - out[(n - 1) * 3 + k];
        j0 += e0[k] * e0[k];
        j1 += e1[k] * e1[k];
    }
    rep->seam_jump = sqrt(j0 > j1 ? j0 : j1);
    for (size_t i = 1; i + 1 < n; i++) {
        double w = (double)i / (double)(n - 1);
        for (int k = 0; k < 3; k++)
            ret_xyz[(i - 1) * 3 + k] = (float)(out[i * 3 + k] + (1 - w) * e0[k] + w * e1[k]);
    }
    free(out);
    return 0;
}
