/* takefill eval: hides markers of a real take over random spans where the truth exists,
 * fills them with each method and measures the error against the truth; also the paper's
 * Tables 1 and 2 and its Fig. 12 as an SVG. */
#include <cjson/cJSON.h>
#include <getopt.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "cli.h"
#include "tf_error.h"
#include "tf_eval.h"
#include "tf_fill.h"

static const char usage[] =
    "usage: takefill eval TAKE [--solo SOLO] --marker M[,M...] --gap S[,S...] [--trials N]\n"
    "                     [--seed S] [--cluster K] [--methods LIST] [--json] [--per-trial]\n"
    "                     [--plot FILE.svg] [--paper-tables]\n"
    "\n"
    "Measures fill accuracy against ground truth. For each marker M and gap length S\n"
    "(seconds), chooses N random spans (fixed seed) where M, and with --cluster K its K\n"
    "nearest markers of the same body (by mean distance over TAKE), are visible over the\n"
    "span and the row on each side of it; hides them over the span in a copy of TAKE, fills\n"
    "M with every method and compares with the hidden truth. Prints per method and gap the\n"
    "trials that ran (a method that fails on a trial counts as failed), and over the\n"
    "successes the median RMSE and median max error in mm (x1000 for takes in metres, x10\n"
    "in cm), the median seam jump and the median time per fill.\n"
    "\n"
    "  --solo SOLO      a solo take of the same performer and motion; paper and solo need\n"
    "                   it, auto uses it when given\n"
    "  --marker LIST    markers to hide, comma-separated (required)\n"
    "  --gap LIST       gap lengths in seconds, comma-separated (required); a length is\n"
    "                   rounded to whole frames, at least 1\n"
    "  --trials N       spans per marker and gap (default 20; fewer when fewer fit, each\n"
    "                   span used once)\n"
    "  --seed S         random seed (default 1); a marker's spans depend only on the seed,\n"
    "                   the marker and the gap length\n"
    "  --cluster K      hide M's K nearest markers with it (default 0)\n"
    "  --methods LIST   default: every method that can run (linear, spline, rigid, pca,\n"
    "                   and with --solo also paper and solo; auto always)\n"
    "  --json           one JSON object: {\"results\":[{\"method\", \"gap_s\", \"frames\",\n"
    "                   \"trials\", \"failed\", \"rmse_mm\", \"max_mm\", \"seam_mm\", \"ms\",\n"
    "                   \"corr_rate\", \"sigma\", \"axis\", \"chosen\"}, ...], ...}\n"
    "  --per-trial      with --json, also per success \"trial_rmse_mm\", \"trial_max_mm\",\n"
    "                   \"trial_ms\", \"trial_marker\", \"trial_t1\" and \"trial_chosen\"\n"
    "                   (to pool medians over several pairs)\n"
    "  --plot FILE.svg  the paper's Fig. 12: truth against the paper and auto fills, x, y, z\n"
    "                   over time, for the first trial of the longest gap\n"
    "  --paper-tables   the paper's Table 1 (correspondence rate per axis at sigma 0 with\n"
    "                   the reference of highest and of lowest correlation with M on SOLO)\n"
    "                   and Table 2 (correspondence rate by sigma bin over every sweep step)\n"
    "  -h, --help\n"
    "\n"
    "Exit status: 0 when the tables were printed, 1 on a run-time failure, 2 on bad usage.\n";

#define MAX_LIST 64

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e3 + (double)ts.tv_nsec * 1e-6;
}

static void add_num(cJSON *o, const char *key, double v) {
    if (isfinite(v))
        cJSON_AddNumberToObject(o, key, v);
    else
        cJSON_AddNullToObject(o, key);
}

/* Splits a comma-separated list in place; returns the count or -1 when over cap or an
 * item is empty. */
static int split(char *s, char **items, int cap) {
    int n = 0;
    for (char *p = s;;) {
        char *comma = strchr(p, ',');
        if (comma)
            *comma = '\0';
        if (!*p || n == cap)
            return -1;
        items[n++] = p;
        if (!comma)
            return n;
        p = comma + 1;
    }
}

typedef struct table1_row {
    int ref[2];         /* high, low */
    double r[2];
    double sum[2][3];
    uint32_t n[2][3];
    uint32_t trials;
} table1_row;

/* The trial drawn as Fig. 12. */
typedef struct plot_data {
    bool have;
    uint32_t marker;
    tf_eval_span span;
    double gap_s;
    float *fill[2];     /* paper, auto over the span; NULL when that fill failed */
    char why[2][160];
} plot_data;

typedef struct eval_ctx {
    const char *take_path, *solo_path;
    tf_take a, b, work;
    uint32_t markers[MAX_LIST];
    int n_markers;
    double gaps[MAX_LIST];
    uint32_t frames[MAX_LIST];
    int n_gaps;
    tf_fill_method methods[TF_FILL_N_METHODS];
    int n_methods;
    long trials, cluster;
    uint64_t seed;
    bool json, per_trial, tables;
    const char *plot_path;
    double scale;
    int32_t *map;           /* B map of the current marker's body */
    tf_eval_acc *acc;       /* [method][gap] */
    char (*why)[160];       /* [method][gap]: the first failure's reason */
    table1_row t1rows[MAX_LIST];
    tf_eval_sigma_table t2;
    tf_paper_step *steps;
    size_t cap_steps;
    plot_data plot;
    float *buf;
} eval_ctx;

static tf_eval_acc *cell(eval_ctx *c, int mi, int gi) {
    return &c->acc[mi * c->n_gaps + gi];
}

static const char *mname(const tf_take *t, uint32_t m) {
    return t->names[m] ? t->names[m] : "?";
}

/* Runs one method on the current hidden span; 0 and the sample, or the method's error. */
static int run_fill(eval_ctx *c, tf_fill_method method, const tf_fill_params *p, uint32_t m,
                    tf_eval_span s, tf_fill_report *rep, tf_eval_sample *ret) {
    tf_fill_job job = {.a = &c->work, .marker = m, .t1 = s.t1, .t2 = s.t2, .p = p};
    if (c->solo_path) {
        job.b = &c->b;
        job.b_map = c->map;
    }
    double t0 = now_ms();
    int r = tf_fill(method, &job, c->buf, rep);
    double ms = now_ms() - t0;
    if (r < 0)
        return r;
    tf_eval_error e;
    if ((r = tf_eval_score(&c->a, m, s, c->buf, c->scale, &e)) < 0)
        return r;
    bool paper = rep->method == TF_FILL_PAPER;
    *ret = (tf_eval_sample){.rmse_mm = e.rmse,
                            .max_mm = e.max,
                            .seam_mm = rep->seam_jump * c->scale,
                            .ms = ms,
                            .corr_rate = paper ? rep->corr_rate : NAN,
                            .sigma = paper ? rep->sigma : NAN,
                            .axis = paper ? rep->axis : -1,
                            .chosen = rep->method,
                            .marker = m,
                            .t1 = s.t1};
    return 0;
}

static void plot_keep(eval_ctx *c, int which, int r, const tf_fill_report *rep, size_t rows) {
    if (r == 0) {
        c->plot.fill[which] = malloc(rows * 3 * sizeof(float));
        if (c->plot.fill[which])
            memcpy(c->plot.fill[which], c->buf, rows * 3 * sizeof(float));
    } else {
        snprintf(c->plot.why[which], sizeof(c->plot.why[which]), "%s",
                 rep->why[0] ? rep->why : tf_strerror(r));
    }
}

static int eval_trial(eval_ctx *c, int xi, int gi, uint32_t m, const uint32_t *hidden,
                      uint32_t n_hidden, tf_eval_span s, bool plot_this) {
    tf_fill_params p;
    tf_fill_params_default(&p);
    tf_eval_hide(&c->work, hidden, n_hidden, s);
    size_t rows = s.t2 - s.t1 + 1;
    bool kept[2] = {false, false};
    for (int mi = 0; mi < c->n_methods; mi++) {
        tf_fill_report rep;
        memset(&rep, 0, sizeof(rep));
        bool paper = c->methods[mi] == TF_FILL_PAPER;
        if (paper && c->tables) {
            rep.steps = c->steps;
            rep.cap_steps = c->cap_steps;
        }
        tf_eval_sample smp;
        int r = run_fill(c, c->methods[mi], &p, m, s, &rep, &smp);
        if (r < 0) {
            tf_eval_acc_fail(cell(c, mi, gi));
            char *w = c->why[mi * c->n_gaps + gi];
            if (!w[0])
                snprintf(w, 160, "%s", rep.why[0] ? rep.why : tf_strerror(r));
        } else if (tf_eval_acc_add(cell(c, mi, gi), &smp) < 0) {
            return TF_E_NOMEM;
        }
        if (r == 0 && paper && c->tables)
            tf_eval_sigma_add(&c->t2, rep.steps, rep.n_steps < rep.cap_steps ? rep.n_steps
                                                                              : rep.cap_steps);
        if (plot_this && (paper || c->methods[mi] == TF_FILL_AUTO)) {
            plot_keep(c, paper ? 0 : 1, r, &rep, rows);
            kept[paper ? 0 : 1] = true;
        }
    }
    /* Fig. 12 shows paper and auto even when the list left them out. */
    for (int w = 0; plot_this && w < 2; w++) {
        if (kept[w])
            continue;
        tf_fill_method meth = w == 0 ? TF_FILL_PAPER : TF_FILL_AUTO;
        tf_fill_report rep;
        memset(&rep, 0, sizeof(rep));
        tf_eval_sample smp;
        int r = (w == 0 && !c->solo_path) ? TF_E_ARG : run_fill(c, meth, &p, m, s, &rep, &smp);
        if (w == 0 && !c->solo_path)
            snprintf(rep.why, sizeof(rep.why), "paper needs --solo");
        plot_keep(c, w, r, &rep, rows);
    }
    if (plot_this) {
        c->plot.have = true;
        c->plot.marker = m;
        c->plot.span = s;
        c->plot.gap_s = c->gaps[gi];
    }
    /* Table 1: the paper's fill with the most and the least correlated reference. */
    table1_row *t1 = &c->t1rows[xi];
    if (c->tables && c->solo_path && t1->ref[0] >= 0) {
        t1->trials++;
        for (int h = 0; h < 2; h++) {
            tf_fill_params q = p;
            q.paper_ref = t1->ref[h];
            tf_fill_report rep;
            memset(&rep, 0, sizeof(rep));
            tf_eval_sample smp;
            if (run_fill(c, TF_FILL_PAPER, &q, m, s, &rep, &smp) < 0)
                continue;
            for (int k = 0; k < 3; k++)
                if (isfinite(rep.corr_rate_axis[k])) {
                    t1->sum[h][k] += rep.corr_rate_axis[k];
                    t1->n[h][k]++;
                }
        }
    }
    tf_eval_restore(&c->work, &c->a, hidden, n_hidden, s);
    return 0;
}

static int eval_all(eval_ctx *c) {
    bool tty = isatty(STDERR_FILENO);
    int longest = 0;
    for (int gi = 1; gi < c->n_gaps; gi++)
        if (c->frames[gi] > c->frames[longest])
            longest = gi;
    tf_eval_span *spans = malloc((size_t)c->trials * sizeof(*spans));
    if (!spans)
        return TF_E_NOMEM;
    int r = 0;
    for (int xi = 0; r == 0 && xi < c->n_markers; xi++) {
        uint32_t m = c->markers[xi];
        uint32_t hidden[1 + 64];
        hidden[0] = m;
        uint32_t n_hidden = 1 + tf_eval_nearest(&c->a, m, (uint32_t)c->cluster, hidden + 1);
        if (c->solo_path)
            tf_fill_map_body(&c->a, tf_take_body_of(&c->a, m), &c->b, c->map);
        table1_row *t1 = &c->t1rows[xi];
        t1->ref[0] = t1->ref[1] = -1;
        if (c->tables && c->solo_path &&
            tf_eval_paper_refs(&c->a, &c->b, c->map, m, hidden + 1, n_hidden - 1, &t1->ref[0],
                               &t1->r[0], &t1->ref[1], &t1->r[1]) < 0)
            t1->ref[0] = t1->ref[1] = -1;
        for (int gi = 0; r == 0 && gi < c->n_gaps; gi++) {
            /* The spans depend on the seed, the marker and the length only, so adding a
             * marker or a gap to the command leaves the others' spans alone. */
            tf_rng rng;
            tf_rng_seed(&rng, c->seed ^ ((uint64_t)(m + 1) * 0x9e3779b97f4a7c15ULL) ^
                                  ((uint64_t)c->frames[gi] << 40));
            long n = tf_eval_pick_spans(&c->a, hidden, n_hidden, c->frames[gi], 1,
                                        (uint32_t)c->trials, &rng, spans);
            if (n < 0) {
                r = (int)n;
                break;
            }
            for (long i = 0; r == 0 && i < n; i++) {
                if (tty) {
                    fprintf(stderr, "\r\033[Keval: %s gap %g s trial %ld/%ld", mname(&c->a, m),
                            c->gaps[gi], i + 1, n);
                    fflush(stderr);
                }
                bool plot_this = c->plot_path && !c->plot.have && gi == longest;
                r = eval_trial(c, xi, gi, m, hidden, n_hidden, spans[i], plot_this);
            }
        }
    }
    if (tty)
        fputs("\r\033[K", stderr);
    free(spans);
    return r;
}

/* ---- Output ---- */

static const char *axis_name(int a) {
    return a == 0 ? "x" : a == 1 ? "y" : a == 2 ? "z" : "-";
}

static void print_text(eval_ctx *c) {
    printf("takefill eval: %s (%g Hz, %u frames, %s)", c->take_path, c->a.rate_hz,
           c->a.n_frames, c->a.units);
    if (c->solo_path)
        printf(" with solo take %s (%u frames)", c->solo_path, c->b.n_frames);
    printf("\nmarkers:");
    for (int xi = 0; xi < c->n_markers; xi++)
        printf(" %s", mname(&c->a, c->markers[xi]));
    printf("; %s; up to %ld spans per marker and gap, seed %llu\n",
           c->cluster ? "cluster" : "single", c->trials, (unsigned long long)c->seed);
    if (c->cluster)
        printf("cluster: each marker hidden with its %ld nearest\n", c->cluster);
    printf("errors in mm over the hidden span (medians over the trials that succeeded)\n");
    for (int gi = 0; gi < c->n_gaps; gi++) {
        printf("\ngap %g s (%u frames)\n", c->gaps[gi], c->frames[gi]);
        printf("  %-8s %6s %6s %9s %9s %9s %9s  %s\n", "method", "trials", "failed", "rmse_mm",
               "max_mm", "seam_mm", "ms", "notes");
        for (int mi = 0; mi < c->n_methods; mi++) {
            tf_eval_summary s;
            if (tf_eval_acc_summary(cell(c, mi, gi), &s) < 0)
                continue;
            printf("  %-8s %6u %6u %9.1f %9.1f %9.1f %9.3f  ", tf_fill_method_name(c->methods[mi]),
                   s.trials, s.failed, s.rmse_mm, s.max_mm, s.seam_mm, s.ms);
            bool noted = s.trials > s.failed && (c->methods[mi] == TF_FILL_PAPER ||
                                                 c->methods[mi] == TF_FILL_AUTO);
            if (c->methods[mi] == TF_FILL_PAPER && s.trials > s.failed)
                printf("corr %.1f %%, sigma %g, axis %s", s.corr_rate, s.sigma,
                       axis_name(s.axis));
            if (c->methods[mi] == TF_FILL_AUTO && s.trials > s.failed) {
                printf("chose");
                for (int k = 0; k < TF_FILL_N_METHODS; k++)
                    if (s.chosen[k])
                        printf(" %s %u", tf_fill_method_name((tf_fill_method)k), s.chosen[k]);
            }
            if (s.failed)
                printf("%sfirst failure: %s", noted ? "; " : "",
                       c->why[mi * c->n_gaps + gi]);
            putchar('\n');
        }
    }
    if (!c->tables)
        return;
    if (!c->solo_path) {
        printf("\npaper tables: need --solo\n");
        return;
    }
    printf("\nTable 1 (paper): correspondence rate (%%) at sigma 0 per axis, with the reference\n"
           "of highest and of lowest |r| with the marker on the solo take (mean over trials)\n");
    printf("  %-16s %-4s %-16s %6s %6s %6s %6s %6s\n", "marker", "ref", "name", "r", "x", "y",
           "z", "trials");
    for (int xi = 0; xi < c->n_markers; xi++) {
        const table1_row *t = &c->t1rows[xi];
        for (int h = 0; h < 2; h++) {
            printf("  %-16s %-4s %-16s", h == 0 ? mname(&c->a, c->markers[xi]) : "",
                   h == 0 ? "high" : "low", t->ref[h] >= 0 ? mname(&c->a, (uint32_t)t->ref[h])
                                                           : "(none)");
            printf(" %6.2f", t->ref[h] >= 0 ? t->r[h] : NAN);
            for (int k = 0; k < 3; k++)
                printf(" %6.1f", t->n[h][k] ? t->sum[h][k] / t->n[h][k] : NAN);
            printf(" %6u\n", t->trials);
        }
    }
    printf("\nTable 2 (paper): correspondence rate (%%) by sigma bin, over every step of the\n"
           "sigma sweeps of the paper fills above (all axes, all markers and gaps)\n");
    printf("  %-8s %7s %8s %9s\n", "sigma", "steps", "mean", "pooled");
    for (int k = 0; k < TF_EVAL_N_SIGMA_BINS; k++)
        printf("  %-8s %7u %8.1f %9.1f\n", tf_eval_sigma_bin_name(k), c->t2.steps[k],
               tf_eval_sigma_mean(&c->t2, k),
               c->t2.extrema[k] ? 100.0 * (double)c->t2.matched[k] / (double)c->t2.extrema[k]
                                : NAN);
}

static cJSON *json_result(eval_ctx *c, int mi, int gi) {
    tf_eval_summary s;
    if (tf_eval_acc_summary(cell(c, mi, gi), &s) < 0)
        return NULL;
    cJSON *o = cJSON_CreateObject();
    if (!o)
        return NULL;
    cJSON_AddStringToObject(o, "method", tf_fill_method_name(c->methods[mi]));
    cJSON_AddNumberToObject(o, "gap_s", c->gaps[gi]);
    cJSON_AddNumberToObject(o, "frames", c->frames[gi]);
    cJSON_AddNumberToObject(o, "trials", s.trials);
    cJSON_AddNumberToObject(o, "failed", s.failed);
    add_num(o, "rmse_mm", s.rmse_mm);
    add_num(o, "max_mm", s.max_mm);
    add_num(o, "seam_mm", s.seam_mm);
    add_num(o, "ms", s.ms);
    add_num(o, "corr_rate", s.corr_rate);
    add_num(o, "sigma", s.sigma);
    if (s.axis >= 0)
        cJSON_AddStringToObject(o, "axis", axis_name(s.axis));
    else
        cJSON_AddNullToObject(o, "axis");
    if (s.failed)
        cJSON_AddStringToObject(o, "first_failure", c->why[mi * c->n_gaps + gi]);
    else
        cJSON_AddNullToObject(o, "first_failure");
    cJSON *ch = cJSON_AddObjectToObject(o, "chosen");
    for (int k = 0; ch && k < TF_FILL_N_METHODS; k++)
        if (s.chosen[k])
            cJSON_AddNumberToObject(ch, tf_fill_method_name((tf_fill_method)k), s.chosen[k]);
    if (c->per_trial) {
        const tf_eval_acc *a = cell(c, mi, gi);
        cJSON *rm = cJSON_AddArrayToObject(o, "trial_rmse_mm");
        cJSON *mx = cJSON_AddArrayToObject(o, "trial_max_mm");
        cJSON *ms = cJSON_AddArrayToObject(o, "trial_ms");
        cJSON *mk = cJSON_AddArrayToObject(o, "trial_marker");
        cJSON *t1 = cJSON_AddArrayToObject(o, "trial_t1");
        cJSON *tc = cJSON_AddArrayToObject(o, "trial_chosen");
        for (size_t i = 0; rm && mx && ms && mk && t1 && tc && i < a->n; i++) {
            const tf_eval_sample *x = &a->s[i];
            cJSON_AddItemToArray(rm, cJSON_CreateNumber(x->rmse_mm));
            cJSON_AddItemToArray(mx, cJSON_CreateNumber(x->max_mm));
            cJSON_AddItemToArray(ms, cJSON_CreateNumber(x->ms));
            cJSON_AddItemToArray(mk, cJSON_CreateString(mname(&c->a, x->marker)));
            cJSON_AddItemToArray(t1, cJSON_CreateNumber(x->t1));
            cJSON_AddItemToArray(tc, cJSON_CreateString(tf_fill_method_name(x->chosen)));
        }
    }
    return o;
}

static int print_json(eval_ctx *c) {
    cJSON *root = cJSON_CreateObject();
    if (!root)
        return TF_E_NOMEM;
    cJSON_AddStringToObject(root, "take", c->take_path);
    if (c->solo_path)
        cJSON_AddStringToObject(root, "solo", c->solo_path);
    else
        cJSON_AddNullToObject(root, "solo");
    cJSON_AddNumberToObject(root, "rate_hz", c->a.rate_hz);
    cJSON_AddStringToObject(root, "units", c->a.units);
    cJSON_AddNumberToObject(root, "cluster", (double)c->cluster);
    cJSON_AddNumberToObject(root, "seed", (double)c->seed);
    cJSON_AddNumberToObject(root, "trials_per_cell", (double)c->trials);
    cJSON *mk = cJSON_AddArrayToObject(root, "markers");
    for (int xi = 0; mk && xi < c->n_markers; xi++)
        cJSON_AddItemToArray(mk, cJSON_CreateString(mname(&c->a, c->markers[xi])));
    cJSON *res = cJSON_AddArrayToObject(root, "results");
    int r = res ? 0 : TF_E_NOMEM;
    for (int mi = 0; r == 0 && mi < c->n_methods; mi++)
        for (int gi = 0; r == 0 && gi < c->n_gaps; gi++) {
            cJSON *o = json_result(c, mi, gi);
            if (!o)
                r = TF_E_NOMEM;
            else
                cJSON_AddItemToArray(res, o);
        }
    if (r == 0 && c->tables && c->solo_path) {
        cJSON *pt = cJSON_AddObjectToObject(root, "paper_tables");
        cJSON *t1 = pt ? cJSON_AddArrayToObject(pt, "table1") : NULL;
        cJSON *t2 = pt ? cJSON_AddArrayToObject(pt, "table2") : NULL;
        for (int xi = 0; t1 && xi < c->n_markers; xi++) {
            const table1_row *t = &c->t1rows[xi];
            cJSON *o = cJSON_CreateObject();
            cJSON_AddItemToArray(t1, o);
            cJSON_AddStringToObject(o, "marker", mname(&c->a, c->markers[xi]));
            cJSON_AddNumberToObject(o, "trials", t->trials);
            for (int h = 0; h < 2; h++) {
                cJSON *ref = cJSON_AddObjectToObject(o, h == 0 ? "high" : "low");
                if (!ref)
                    continue;
                if (t->ref[h] >= 0) {
                    cJSON_AddStringToObject(ref, "ref", mname(&c->a, (uint32_t)t->ref[h]));
                    add_num(ref, "r", t->r[h]);
                } else {
                    cJSON_AddNullToObject(ref, "ref");
                    cJSON_AddNullToObject(ref, "r");
                }
                for (int k = 0; k < 3; k++)
                    add_num(ref, axis_name(k), t->n[h][k] ? t->sum[h][k] / t->n[h][k] : NAN);
            }
        }
        for (int k = 0; t2 && k < TF_EVAL_N_SIGMA_BINS; k++) {
            cJSON *o = cJSON_CreateObject();
            cJSON_AddItemToArray(t2, o);
            cJSON_AddStringToObject(o, "sigma", tf_eval_sigma_bin_name(k));
            cJSON_AddNumberToObject(o, "steps", c->t2.steps[k]);
            add_num(o, "rate", tf_eval_sigma_mean(&c->t2, k));
            add_num(o, "pooled_rate", c->t2.extrema[k] ? 100.0 * (double)c->t2.matched[k] /
                                                             (double)c->t2.extrema[k]
                                                       : NAN);
        }
    }
    char *text = r == 0 ? cJSON_PrintUnformatted(root) : NULL;
    if (text)
        puts(text);
    else
        r = TF_E_NOMEM;
    free(text);
    cJSON_Delete(root);
    return r;
}

/* ---- Fig. 12 as SVG ---- */

static void svg_text(FILE *f, const char *s) {
    for (; *s; s++) {
        if (*s == '&')
            fputs("&amp;", f);
        else if (*s == '<')
            fputs("&lt;", f);
        else if (*s == '>')
            fputs("&gt;", f);
        else
            fputc(*s, f);
    }
}

/* A tick step of 1, 2 or 5 times a power of ten giving about `want` ticks over span. */
static double nice_step(double span, int want) {
    if (!(span > 0))
        return 1;
    double raw = span / want, p = pow(10, floor(log10(raw))), f = raw / p;
    return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * p;
}

static int write_plot(eval_ctx *c) {
    const plot_data *pd = &c->plot;
    FILE *f = fopen(c->plot_path, "w");
    if (!f) {
        tf_cli_error("eval", "%s: cannot write", c->plot_path);
        return TF_E_ARG;
    }
    const double W = 900, PH = 230, ML = 80, MR = 30, MT = 70, GAP = 40;
    double H = MT + 3 * PH + 2 * GAP + 60;
    fprintf(f, "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"%g\" height=\"%g\" "
               "viewBox=\"0 0 %g %g\" font-family=\"sans-serif\" font-size=\"12\">\n",
            W, H, W, H);
    fprintf(f, "<rect width=\"100%%\" height=\"100%%\" fill=\"white\"/>\n");
    if (!pd->have) {
        fprintf(f, "<text x=\"20\" y=\"40\">no span of the longest gap fits the take</text>\n"
                   "</svg>\n");
        return fclose(f) == 0 ? 0 : TF_E_ARG;
    }
    uint32_t m = pd->marker, len = pd->span.t2 - pd->span.t1 + 1;
    uint32_t from = pd->span.t1 > len ? pd->span.t1 - len : 0;
    uint32_t to = pd->span.t2 + len < c->a.n_frames ? pd->span.t2 + len : c->a.n_frames - 1;
    double rate = c->a.rate_hz > 0 ? c->a.rate_hz : 1;
    fprintf(f, "<text x=\"%g\" y=\"24\" font-size=\"16\">Fig. 12 (after the paper): ", ML);
    svg_text(f, mname(&c->a, m));
    fprintf(f, " hidden %g s (rows %u-%u), truth against the fills</text>\n", pd->gap_s,
            pd->span.t1, pd->span.t2);
    fprintf(f, "<text x=\"%g\" y=\"44\" fill=\"#555\">take ", ML);
    svg_text(f, c->take_path);
    if (c->solo_path) {
        fputs(", solo take ", f);
        svg_text(f, c->solo_path);
    }
    fputs("</text>\n", f);
    static const char *const colour[3] = {"black", "#d62728", "#1f77b4"};
    static const char *const label[3] = {"truth", "paper", "auto"};
    for (int s = 0; s < 3; s++) {
        double lx = ML + 10 + s * 260;
        fprintf(f, "<line x1=\"%g\" y1=\"58\" x2=\"%g\" y2=\"58\" stroke=\"%s\" "
                   "stroke-width=\"2\"/>\n", lx, lx + 24, colour[s]);
        fprintf(f, "<text x=\"%g\" y=\"62\">%s", lx + 30, label[s]);
        if (s > 0 && !pd->fill[s - 1]) {
            fputs(": failed (", f);
            svg_text(f, pd->why[s - 1]);
            fputs(")", f);
        }
        fputs("</text>\n", f);
    }
    for (int k = 0; k < 3; k++) {
        double top = MT + k * (PH + GAP), bottom = top + PH, left = ML, right = W - MR;
        double lo = INFINITY, hi = -INFINITY;
        for (uint32_t r = from; r <= to; r++)
            if (!tf_take_missing(&c->a, r, m)) {
                double v = tf_take_at(&c->a, r, m)[k] * c->scale;
                lo = fmin(lo, v);
                hi = fmax(hi, v);
            }
        for (int s = 0; s < 2; s++)
            for (uint32_t i = 0; pd->fill[s] && i < len; i++) {
                double v = pd->fill[s][i * 3 + k] * c->scale;
                lo = fmin(lo, v);
                hi = fmax(hi, v);
            }
        if (!(hi > lo)) {
            lo -= 1;
            hi += 1;
        }
        double pad = 0.05 * (hi - lo);
        lo -= pad;
        hi += pad;
        double t_lo = from / rate, t_hi = to / rate;
        if (!(t_hi > t_lo))
            t_hi = t_lo + 1;
#define PX(t) (left + ((t) - t_lo) / (t_hi - t_lo) * (right - left))
#define PY(v) (bottom - ((v) - lo) / (hi - lo) * (bottom - top))
        fprintf(f, "<rect x=\"%.2f\" y=\"%g\" width=\"%.2f\" height=\"%g\" fill=\"#eee\"/>\n",
                PX(pd->span.t1 / rate), top, PX(pd->span.t2 / rate) - PX(pd->span.t1 / rate),
                PH);
        fprintf(f, "<rect x=\"%g\" y=\"%g\" width=\"%g\" height=\"%g\" fill=\"none\" "
                   "stroke=\"#333\"/>\n", left, top, right - left, PH);
        double ys = nice_step(hi - lo, 5);
        for (double v = ceil(lo / ys) * ys; v <= hi; v += ys) {
            fprintf(f, "<line x1=\"%g\" y1=\"%.2f\" x2=\"%g\" y2=\"%.2f\" stroke=\"#ccc\"/>\n",
                    left, PY(v), right, PY(v));
            fprintf(f, "<text x=\"%g\" y=\"%.2f\" text-anchor=\"end\">%g</text>\n", left - 6,
                    PY(v) + 4, fabs(v) < ys * 1e-6 ? 0.0 : v);
        }
        double ts = nice_step(t_hi - t_lo, 8);
        for (double t = ceil(t_lo / ts) * ts; t <= t_hi + 1e-9; t += ts) {
            fprintf(f, "<line x1=\"%.2f\" y1=\"%g\" x2=\"%.2f\" y2=\"%g\" stroke=\"#333\"/>\n",
                    PX(t), bottom, PX(t), bottom + 5);
            fprintf(f, "<text x=\"%.2f\" y=\"%g\" text-anchor=\"middle\">%g</text>\n", PX(t),
                    bottom + 18, t);
        }
        fprintf(f, "<text x=\"18\" y=\"%g\" transform=\"rotate(-90 18 %g)\" "
                   "text-anchor=\"middle\">%s (mm)</text>\n",
                top + PH / 2, top + PH / 2, axis_name(k));
        if (k == 2)
            fprintf(f, "<text x=\"%g\" y=\"%g\" text-anchor=\"middle\">time (s)</text>\n",
                    (left + right) / 2, bottom + 36);
        /* Truth: one polyline per visible run, so a real gap shows as a break. */
        bool open = false;
        for (uint32_t r = from; r <= to; r++) {
            if (tf_take_missing(&c->a, r, m)) {
                if (open)
                    fputs("\"/>\n", f);
                open = false;
                continue;
            }
            if (!open)
                fprintf(f, "<polyline fill=\"none\" stroke=\"%s\" stroke-width=\"1.5\" "
                           "points=\"", colour[0]);
            open = true;
            fprintf(f, "%.2f,%.2f ", PX(r / rate), PY(tf_take_at(&c->a, r, m)[k] * c->scale));
        }
        if (open)
            fputs("\"/>\n", f);
        for (int s = 0; s < 2; s++) {
            if (!pd->fill[s])
                continue;
            fprintf(f, "<polyline fill=\"none\" stroke=\"%s\" stroke-width=\"1.5\" "
                       "points=\"", colour[s + 1]);
            /* From the visible row before the gap to the one after it, as the fill joins. */
            uint32_t before = pd->span.t1 - 1, after = pd->span.t2 + 1;
            fprintf(f, "%.2f,%.2f ", PX(before / rate),
                    PY(tf_take_at(&c->a, before, m)[k] * c->scale));
            for (uint32_t i = 0; i < len; i++)
                fprintf(f, "%.2f,%.2f ", PX((pd->span.t1 + i) / rate),
                        PY(pd->fill[s][i * 3 + k] * c->scale));
            fprintf(f, "%.2f,%.2f ", PX(after / rate),
                    PY(tf_take_at(&c->a, after, m)[k] * c->scale));
            fputs("\"/>\n", f);
        }
#undef PX
#undef PY
    }
    fputs("</svg>\n", f);
    if (fclose(f) != 0) {
        tf_cli_error("eval", "%s: write failed", c->plot_path);
        return TF_E_ARG;
    }
    return 0;
}

/* ---- Arguments ---- */

static int usage_error(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static int usage_error(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fputs("takefill eval: ", stderr);
    vfprintf(stderr, fmt, ap);
    fputc('\n', stderr);
    va_end(ap);
    return TF_EXIT_USAGE;
}

static int parse_args(eval_ctx *c, int argc, char **argv, char **marker_arg, char **method_arg) {
    static const struct option opts[] = {{"solo", required_argument, NULL, 's'},
                                         {"marker", required_argument, NULL, 'm'},
                                         {"gap", required_argument, NULL, 'g'},
                                         {"trials", required_argument, NULL, 'n'},
                                         {"seed", required_argument, NULL, 'S'},
                                         {"cluster", required_argument, NULL, 'k'},
                                         {"methods", required_argument, NULL, 'M'},
                                         {"json", no_argument, NULL, 'j'},
                                         {"per-trial", no_argument, NULL, 'p'},
                                         {"plot", required_argument, NULL, 'P'},
                                         {"paper-tables", no_argument, NULL, 't'},
                                         {0}};
    static char gap_copy[1024];
    int opt;
    long v;
    optind = 1;
    while ((opt = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        switch (opt) {
        case 's': c->solo_path = optarg; break;
        case 'm': *marker_arg = optarg; break;
        case 'M': *method_arg = optarg; break;
        case 'j': c->json = true; break;
        case 'p': c->per_trial = true; break;
        case 'P': c->plot_path = optarg; break;
        case 't': c->tables = true; break;
        case 'n':
            if (tf_cli_parse_long(optarg, 1, 100000, &c->trials) < 0)
                return usage_error("--trials takes a whole number 1..100000, not '%s'", optarg);
            break;
        case 'k':
            if (tf_cli_parse_long(optarg, 0, 64, &c->cluster) < 0)
                return usage_error("--cluster takes a whole number 0..64, not '%s'", optarg);
            break;
        case 'S':
            if (tf_cli_parse_long(optarg, 0, 0x7fffffffL, &v) < 0)
                return usage_error("--seed takes a whole number >= 0, not '%s'", optarg);
            c->seed = (uint64_t)v;
            break;
        case 'g': {
            if (strlen(optarg) >= sizeof(gap_copy))
                return usage_error("--gap '%s': list too long", optarg);
            strcpy(gap_copy, optarg);
            char *items[MAX_LIST];
            int n = split(gap_copy, items, MAX_LIST);
            if (n < 0)
                return usage_error("--gap '%s': want seconds, comma-separated", optarg);
            for (int i = 0; i < n; i++)
                if (tf_cli_parse_double(items[i], 1e-6, 1e6, &c->gaps[i]) < 0)
                    return usage_error("--gap: '%s' is not a length in seconds > 0", items[i]);
            c->n_gaps = n;
            break;
        }
        default: fputs(usage, stderr); return TF_EXIT_USAGE;
        }
    }
    if (optind != argc - 1) {
        fputs(usage, stderr);
        return TF_EXIT_USAGE;
    }
    c->take_path = argv[optind];
    if (!*marker_arg)
        return usage_error("%s", "--marker M[,M...] is required");
    if (c->n_gaps == 0)
        return usage_error("%s", "--gap S[,S...] is required");
    if (c->per_trial && !c->json)
        return usage_error("%s", "--per-trial goes with --json");
    /* Methods: explicit ones must be able to run; the default list is what can. */
    if (*method_arg) {
        char buf[256];
        if (strlen(*method_arg) >= sizeof(buf))
            return usage_error("--methods '%s': list too long", *method_arg);
        strcpy(buf, *method_arg);
        char *items[MAX_LIST];
        int n = split(buf, items, MAX_LIST);
        if (n < 0)
            return usage_error("--methods '%s': want names, comma-separated", *method_arg);
        for (int i = 0; i < n; i++) {
            tf_fill_method m;
            if (tf_fill_method_parse(items[i], &m) < 0)
                return usage_error("--methods: no method '%s' (linear, spline, rigid, pca, "
                                   "paper, solo, auto)", items[i]);
            if (tf_fill_method_needs_solo(m) && !c->solo_path)
                return usage_error("--methods: %s needs --solo SOLO", items[i]);
            bool dup = false;
            for (int j = 0; j < c->n_methods; j++)
                dup = dup || c->methods[j] == m;
            if (!dup)
                c->methods[c->n_methods++] = m;
        }
    } else {
        for (int m = 0; m < TF_FILL_N_METHODS; m++)
            if (c->solo_path || !tf_fill_method_needs_solo((tf_fill_method)m))
                c->methods[c->n_methods++] = (tf_fill_method)m;
    }
    return -1;
}

static int resolve_markers(eval_ctx *c, char *list) {
    char *items[MAX_LIST];
    int n = split(list, items, MAX_LIST);
    if (n < 0)
        return usage_error("--marker: want names, comma-separated (at most 64)");
    for (int i = 0; i < n; i++) {
        long m = tf_take_find(&c->a, items[i]);
        if (m < 0)
            return usage_error("--marker: no marker '%s' in the take", items[i]);
        c->markers[c->n_markers++] = (uint32_t)m;
    }
    return -1;
}

static int run(int argc, char **argv) {
    eval_ctx *c = calloc(1, sizeof(*c));
    if (!c) {
        tf_cli_error("eval", "%s", tf_strerror(TF_E_NOMEM));
        return TF_EXIT_FAIL;
    }
    c->trials = 20;
    c->seed = 1;
    tf_take_init(&c->a);
    tf_take_init(&c->b);
    tf_take_init(&c->work);
    char *marker_arg = NULL, *method_arg = NULL;
    int rc = parse_args(c, argc, argv, &marker_arg, &method_arg);
    char *marker_copy = NULL;
    if (rc >= 0)
        goto done;
    rc = TF_EXIT_FAIL;
    if (tf_cli_load_take("eval", c->take_path, &c->a) < 0)
        goto done;
    if (c->solo_path && tf_cli_load_take("eval", c->solo_path, &c->b) < 0)
        goto done;
    if (!(marker_copy = strdup(marker_arg)))
        goto nomem;
    if ((rc = resolve_markers(c, marker_copy)) >= 0)
        goto done;
    rc = TF_EXIT_FAIL;
    double rate = c->a.rate_hz > 0 ? c->a.rate_hz : 1;
    uint32_t longest = 1;
    for (int gi = 0; gi < c->n_gaps; gi++) {
        double fr = floor(c->gaps[gi] * rate + 0.5);
        c->frames[gi] = fr < 1 ? 1 : fr > c->a.n_frames ? c->a.n_frames : (uint32_t)fr;
        if (c->frames[gi] > longest)
            longest = c->frames[gi];
    }
    c->scale = tf_units_to_mm(c->a.units);
    c->acc = calloc((size_t)c->n_methods * (size_t)c->n_gaps, sizeof(*c->acc));
    c->why = calloc((size_t)c->n_methods * (size_t)c->n_gaps, sizeof(*c->why));
    c->map = malloc((c->a.n_markers ? c->a.n_markers : 1) * sizeof(*c->map));
    c->buf = malloc((size_t)longest * 3 * sizeof(*c->buf));
    c->cap_steps = 1 << 14;
    c->steps = c->tables ? malloc(c->cap_steps * sizeof(*c->steps)) : NULL;
    if (!c->acc || !c->why || !c->map || !c->buf || (c->tables && !c->steps) ||
        tf_take_copy(&c->work, &c->a) < 0)
        goto nomem;
    int r = eval_all(c);
    if (r < 0) {
        tf_cli_error("eval", "%s", tf_strerror(r));
        goto done;
    }
    if (c->json ? print_json(c) < 0 : (print_text(c), 0))
        goto nomem;
    if (c->plot_path && write_plot(c) < 0)
        goto done;
    rc = TF_EXIT_OK;
    goto done;
nomem:
    tf_cli_error("eval", "%s", tf_strerror(TF_E_NOMEM));
done:
    if (c->acc)
        for (int i = 0; i < c->n_methods * c->n_gaps; i++)
            tf_eval_acc_done(&c->acc[i]);
    free(c->acc);
    free(c->why);
    free(c->map);
    free(c->buf);
    free(c->steps);
    free(c->plot.fill[0]);
    free(c->plot.fill[1]);
    free(marker_copy);
    tf_take_done(&c->work);
    tf_take_done(&c->b);
    tf_take_done(&c->a);
    free(c);
    return rc;
}

const tf_cmd tf_cmd_eval = {"eval", run, "measure fill accuracy against ground truth", usage};
