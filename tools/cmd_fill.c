/* takefill fill: fills every interior gap of a take, each from the original take, and
 * writes the filled take and a JSON report of what was done to each gap. */
#include <cjson/cJSON.h>
#include <getopt.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "cli.h"
#include "tf_error.h"
#include "tf_fill.h"

static const char usage[] =
    "usage: takefill fill TAKE [--solo SOLO] --out FILE [--method NAME] [--markers LIST]\n"
    "                     [--max-gap SECONDS] [--report FILE.json]\n"
    "                     [--live [--k K] [--context-max SECONDS] [--short-max FRAMES]]\n"
    "\n"
    "Fills every interior gap (a missing run with a visible row on each side) of the markers\n"
    "of TAKE and writes the take, with the filled values, to FILE (.trc or .c3d). Each gap is\n"
    "filled from the original take: earlier fills are never used as input. A gap that\n"
    "cannot be filled stays missing and is reported.\n"
    "\n"
    "  --solo SOLO       the solo take of the same performer and motion (TRC or C3D); the\n"
    "                    methods paper and solo need it, auto uses it when given\n"
    "  --out FILE        where to write the filled take (required)\n"
    "  --method NAME     linear, spline, rigid, pca, paper, solo or auto (default auto)\n"
    "  --markers LIST    comma-separated marker names (\"Marker\" or \"Body:Marker\"); default\n"
    "                    every marker\n"
    "  --max-gap SECONDS leave gaps longer than this unfilled (reported as skipped)\n"
    "  --live            fill as takefilld does: each method sees only the window of K gap\n"
    "                    lengths each side (at most --context-max seconds), and gaps of at\n"
    "                    most --short-max frames get a spline; the result equals the\n"
    "                    daemon's corrected channel for a recording of its live channel\n"
    "  --k K             context each side in gap lengths (default 2, fill.k)\n"
    "  --context-max S   cap on the context each side, seconds; 0 = none (default 2,\n"
    "                    fill.context_max_s)\n"
    "  --short-max N     spline for gaps of at most N frames (default 12, fill.short_max)\n"
    "  --report FILE     a JSON report: per gap the marker, rows t1..t2 (0-based), frames,\n"
    "                    seconds, status, the method that produced the fill, its figures\n"
    "                    (refs, sigma, axis, tier, delta_t, corr_rate, seam_jump, residual,\n"
    "                    proxy_rmse per method, why) and the time in ms\n"
    "  -h, --help\n"
    "\n"
    "Exit status: 0 when the take was written (whatever the gaps' fate), 1 on a run-time\n"
    "failure, 2 on bad usage.\n";

typedef struct gap {
    uint32_t marker, t1, t2;
    int status; /* 0 filled, 1 failed, 2 skipped */
    int code;
    double ms;
    tf_fill_report rep;
} gap;

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e3 + (double)ts.tv_nsec * 1e-6;
}

/* "Body:Marker" when the take has several bodies, else the marker's name. */
static void marker_label(const tf_take *t, uint32_t m, char *out, size_t cap) {
    const char *name = t->names[m] ? t->names[m] : "";
    uint32_t b = tf_take_body_of(t, m);
    if (t->n_bodies > 1 && b < t->n_bodies)
        snprintf(out, cap, "%s:%s", t->bodies[b].name, name);
    else
        snprintf(out, cap, "%s", name);
}

/* A number, or null for NaN and infinities (JSON has neither). */
static void add_num(cJSON *o, const char *key, double v) {
    if (isfinite(v))
        cJSON_AddNumberToObject(o, key, v);
    else
        cJSON_AddNullToObject(o, key);
}

/* Marks the markers named in a comma-separated list; TF_E_NOTFOUND with the bad name
 * printed when one is not in the take. */
static int select_markers(const tf_take *t, const char *list, bool *sel) {
    char *copy = strdup(list);
    if (!copy)
        return TF_E_NOMEM;
    int r = 0;
    char *save = NULL;
    for (char *tok = strtok_r(copy, ",", &save); tok; tok = strtok_r(NULL, ",", &save)) {
        long m = tf_take_find(t, tok);
        if (m < 0) {
            tf_cli_error("fill", "no marker '%s' in the take", tok);
            r = TF_E_NOTFOUND;
            break;
        }
        sel[m] = true;
    }
    free(copy);
    return r;
}

/* Every interior gap of the selected markers, in marker then row order. */
static int find_gaps(const tf_take *t, const bool *sel, gap **ret, size_t *ret_n) {
    gap *g = NULL;
    size_t n = 0, cap = 0;
    for (uint32_t m = 0; m < t->n_markers; m++) {
        if (!sel[m])
            continue;
        bool seen = false;
        uint32_t start = 0;
        for (uint32_t f = 0; f < t->n_frames; f++) {
            bool miss = tf_take_missing(t, f, m);
            if (!miss) {
                if (seen && start < f) {
                    if (n == cap) {
                        cap = cap ? cap * 2 : 64;
                        gap *p = realloc(g, cap * sizeof(*p));
                        if (!p) {
                            free(g);
                            return TF_E_NOMEM;
                        }
                        g = p;
                    }
                    memset(&g[n], 0, sizeof(g[n]));
                    g[n].marker = m;
                    g[n].t1 = start;
                    g[n].t2 = f - 1;
                    n++;
                }
                seen = true;
                start = f + 1;
            }
        }
    }
    *ret = g;
    *ret_n = n;
    return 0;
}

static cJSON *gap_json(const tf_take *a, const gap *g, const char *requested) {
    cJSON *o = cJSON_CreateObject();
    if (!o)
        return NULL;
    char label[256];
    marker_label(a, g->marker, label, sizeof(label));
    static const char *const status[] = {"filled", "failed", "skipped"};
    static const char *const axes[] = {"x", "y", "z"};
    uint32_t frames = g->t2 - g->t1 + 1;
    const tf_fill_report *r = &g->rep;
    cJSON_AddStringToObject(o, "marker", label);
    cJSON_AddNumberToObject(o, "t1", g->t1);
    cJSON_AddNumberToObject(o, "t2", g->t2);
    cJSON_AddNumberToObject(o, "frames", frames);
    add_num(o, "seconds", a->rate_hz > 0 ? frames / a->rate_hz : NAN);
    cJSON_AddStringToObject(o, "status", status[g->status]);
    if (g->status == 2) {
        cJSON_AddStringToObject(o, "why", "longer than --max-gap");
        return o;
    }
    cJSON_AddStringToObject(o, "requested", requested);
    cJSON_AddStringToObject(o, "method", tf_fill_method_name(r->method));
    if (g->code < 0)
        cJSON_AddStringToObject(o, "error", tf_error_name(g->code));
    cJSON *refs = cJSON_AddArrayToObject(o, "refs");
    for (uint32_t i = 0; refs && i < r->n_refs && i < 8; i++)
        if (r->refs[i] >= 0 && (uint32_t)r->refs[i] < a->n_markers) {
            char rl[256];
            marker_label(a, (uint32_t)r->refs[i], rl, sizeof(rl));
            cJSON_AddItemToArray(refs, cJSON_CreateString(rl));
        }
    add_num(o, "sigma", r->sigma);
    if (r->axis >= 0 && r->axis < 3)
        cJSON_AddStringToObject(o, "axis", axes[r->axis]);
    else
        cJSON_AddNullToObject(o, "axis");
    if (r->method == TF_FILL_PAPER)
        cJSON_AddStringToObject(o, "tier", tf_paper_tier_name(r->tier));
    else
        cJSON_AddNullToObject(o, "tier");
    add_num(o, "delta_t", r->delta_t);
    add_num(o, "corr_rate", r->corr_rate);
    add_num(o, "seam_jump", g->code == 0 ? r->seam_jump : NAN);
    add_num(o, "residual", r->residual);
    if (r->method == TF_FILL_PAPER || r->method == TF_FILL_SOLO) {
        /* The window of A and the B rows matched to its ends. */
        cJSON_AddNumberToObject(o, "t0", r->t0);
        cJSON_AddNumberToObject(o, "t3", r->t3);
        add_num(o, "b_t0", r->b_t0);
        add_num(o, "b_t3", r->b_t3);
    }
    cJSON *px = cJSON_AddObjectToObject(o, "proxy_rmse");
    for (int k = 0; px && k < TF_FILL_N_METHODS; k++)
        if (isfinite(r->proxy_rmse[k]))
            cJSON_AddNumberToObject(px, tf_fill_method_name((tf_fill_method)k), r->proxy_rmse[k]);
    cJSON_AddStringToObject(o, "why", r->why);
    cJSON_AddNumberToObject(o, "ms", g->ms);
    return o;
}

static int write_report(const char *path, const char *take, const char *solo, const tf_take *a,
                        const char *method, const gap *g, size_t n) {
    cJSON *root = cJSON_CreateObject();
    if (!root)
        return TF_E_NOMEM;
    uint32_t count[3] = {0};
    for (size_t i = 0; i < n; i++)
        count[g[i].status]++;
    cJSON_AddStringToObject(root, "take", take);
    if (solo)
        cJSON_AddStringToObject(root, "solo", solo);
    else
        cJSON_AddNullToObject(root, "solo");
    cJSON_AddStringToObject(root, "method", method);
    cJSON_AddStringToObject(root, "units", a->units);
    cJSON_AddNumberToObject(root, "rate_hz", a->rate_hz);
    cJSON_AddNumberToObject(root, "filled", count[0]);
    cJSON_AddNumberToObject(root, "failed", count[1]);
    cJSON_AddNumberToObject(root, "skipped", count[2]);
    cJSON *arr = cJSON_AddArrayToObject(root, "gaps");
    int r = arr ? 0 : TF_E_NOMEM;
    for (size_t i = 0; r == 0 && i < n; i++) {
        cJSON *o = gap_json(a, &g[i], method);
        if (!o)
            r = TF_E_NOMEM;
        else
            cJSON_AddItemToArray(arr, o);
    }
    char *text = r == 0 ? cJSON_Print(root) : NULL;
    if (r == 0 && !text)
        r = TF_E_NOMEM;
    if (r == 0) {
        size_t len = strlen(text);
        text[len] = '\n';
        r = tf_cli_write_file(path, text, len + 1);
        text[len] = '\0';
        if (r < 0)
            tf_cli_error("fill", "%s: %s", path, tf_strerror(r));
    }
    free(text);
    cJSON_Delete(root);
    return r;
}

static int run(int argc, char **argv) {
    static const struct option opts[] = {{"solo", required_argument, NULL, 's'},
                                         {"out", required_argument, NULL, 'o'},
                                         {"method", required_argument, NULL, 'm'},
                                         {"markers", required_argument, NULL, 'k'},
                                         {"max-gap", required_argument, NULL, 'g'},
                                         {"report", required_argument, NULL, 'r'},
                                         {"live", no_argument, NULL, 'L'},
                                         {"k", required_argument, NULL, 'K'},
                                         {"context-max", required_argument, NULL, 'C'},
                                         {"short-max", required_argument, NULL, 'S'},
                                         {0}};
    const char *solo_path = NULL, *out_path = NULL, *method_name = "auto", *markers = NULL,
               *report_path = NULL;
    double max_gap = INFINITY;
    /* The daemon's defaults (config/takefill.example.json). */
    bool live = false;
    double ctx_k = 2.0, context_max = 2.0, short_max = 12;
    int c;
    optind = 1;
    while ((c = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        switch (c) {
        case 's': solo_path = optarg; break;
        case 'o': out_path = optarg; break;
        case 'm': method_name = optarg; break;
        case 'k': markers = optarg; break;
        case 'r': report_path = optarg; break;
        case 'g':
            if (tf_cli_parse_double(optarg, 0, 1e9, &max_gap) < 0 || max_gap <= 0) {
                tf_cli_error("fill", "--max-gap takes a number of seconds > 0, not '%s'",
                             optarg);
                return TF_EXIT_USAGE;
            }
            break;
        case 'L': live = true; break;
        case 'K':
        case 'C':
        case 'S': {
            double lo = 0, hi = c == 'K' ? 10 : c == 'C' ? 60 : 1000;
            double *dst = c == 'K' ? &ctx_k : c == 'C' ? &context_max : &short_max;
            const char *name = c == 'K' ? "--k" : c == 'C' ? "--context-max" : "--short-max";
            if (tf_cli_parse_double(optarg, lo, hi, dst) < 0 ||
                (c == 'S' && *dst != floor(*dst))) {
                tf_cli_error("fill", "%s takes a number from %g to %g%s, not '%s'", name, lo, hi,
                             c == 'S' ? " (whole frames)" : "", optarg);
                return TF_EXIT_USAGE;
            }
            break;
        }
        default: fputs(usage, stderr); return TF_EXIT_USAGE;
        }
    }
    if (optind != argc - 1) {
        fputs(usage, stderr);
        return TF_EXIT_USAGE;
    }
    if (!out_path) {
        tf_cli_error("fill", "--out FILE is required");
        return TF_EXIT_USAGE;
    }
    tf_fill_method method;
    if (tf_fill_method_parse(method_name, &method) < 0) {
        tf_cli_error("fill", "no method '%s' (linear, spline, rigid, pca, paper, solo, auto)",
                     method_name);
        return TF_EXIT_USAGE;
    }
    if (tf_fill_method_needs_solo(method) && !solo_path) {
        tf_cli_error("fill", "method %s needs --solo SOLO", method_name);
        return TF_EXIT_USAGE;
    }
    const char *take_path = argv[optind];
    int rc = TF_EXIT_FAIL;
    tf_take a, b, out;
    tf_take_init(&a);
    tf_take_init(&b);
    tf_take_init(&out);
    bool *sel = NULL;
    int32_t *maps = NULL;
    gap *gaps = NULL;
    size_t n_gaps = 0;
    float *buf = NULL;
    if (tf_cli_load_take("fill", take_path, &a) < 0)
        goto done;
    if (solo_path && tf_cli_load_take("fill", solo_path, &b) < 0)
        goto done;
    sel = calloc(a.n_markers ? a.n_markers : 1, sizeof(*sel));
    if (!sel)
        goto nomem;
    if (markers) {
        int r = select_markers(&a, markers, sel);
        if (r == TF_E_NOTFOUND) {
            rc = TF_EXIT_USAGE;
            goto done;
        }
        if (r < 0)
            goto nomem;
    } else {
        for (uint32_t m = 0; m < a.n_markers; m++)
            sel[m] = true;
    }
    /* One B map per body of A: a marker's job gets the map of its own body. */
    if (solo_path) {
        maps = malloc((size_t)(a.n_bodies ? a.n_bodies : 1) * a.n_markers * sizeof(*maps));
        if (!maps)
            goto nomem;
        uint32_t mapped = 0;
        for (uint32_t k = 0; k < a.n_bodies; k++)
            mapped += tf_fill_map_body(&a, k, &b, maps + (size_t)k * a.n_markers);
        if (mapped == 0)
            fprintf(stderr, "takefill fill: warning: no marker of %s has a namesake in %s\n",
                    take_path, solo_path);
    }
    if (find_gaps(&a, sel, &gaps, &n_gaps) < 0 || tf_take_copy(&out, &a) < 0)
        goto nomem;
    uint32_t longest = 0;
    for (size_t i = 0; i < n_gaps; i++)
        if (gaps[i].t2 - gaps[i].t1 + 1 > longest)
            longest = gaps[i].t2 - gaps[i].t1 + 1;
    buf = malloc((size_t)(longest ? longest : 1) * 3 * sizeof(*buf));
    if (!buf)
        goto nomem;
    tf_fill_params p;
    if (live)
        tf_fill_params_live(&p, ctx_k, context_max, a.rate_hz);
    else
        tf_fill_params_default(&p);
    bool tty = isatty(STDERR_FILENO);
    uint32_t filled = 0, failed = 0, skipped = 0;
    for (size_t i = 0; i < n_gaps; i++) {
        gap *g = &gaps[i];
        uint32_t frames = g->t2 - g->t1 + 1;
        if (tty) {
            char label[256];
            marker_label(&a, g->marker, label, sizeof(label));
            fprintf(stderr, "\r\033[Kfill: gap %zu/%zu  %s rows %u-%u (%u frames)", i + 1, n_gaps,
                    label, g->t1, g->t2, frames);
            fflush(stderr);
        }
        if (a.rate_hz > 0 && frames / a.rate_hz > max_gap) {
            g->status = 2;
            skipped++;
            continue;
        }
        tf_fill_job job = {.a = &a, .marker = g->marker, .t1 = g->t1, .t2 = g->t2, .p = &p};
        if (solo_path) {
            job.b = &b;
            job.b_map = maps + (size_t)tf_take_body_of(&a, g->marker) * a.n_markers;
        }
        tf_fill_method use = live ? tf_fill_live_method(method, frames, (uint32_t)short_max)
                                  : method;
        double t0 = now_ms();
        g->code = tf_fill(use, &job, buf, &g->rep);
        g->ms = now_ms() - t0;
        if (g->code < 0) {
            g->status = 1;
            failed++;
            continue;
        }
        g->status = 0;
        filled++;
        for (uint32_t f = g->t1; f <= g->t2; f++)
            memcpy(tf_take_at(&out, f, g->marker), buf + (size_t)(f - g->t1) * 3,
                   3 * sizeof(float));
    }
    if (tty && n_gaps > 0)
        fputs("\r\033[K", stderr);
    if (tf_cli_save_take("fill", out_path, &out) < 0)
        goto done;
    if (report_path &&
        write_report(report_path, take_path, solo_path, &a, method_name, gaps, n_gaps) < 0)
        goto done;
    printf("%s: %zu interior gaps; %u filled, %u failed, %u skipped (method %s) -> %s\n",
           take_path, n_gaps, filled, failed, skipped, method_name, out_path);
    rc = TF_EXIT_OK;
    goto done;
nomem:
    tf_cli_error("fill", "%s", tf_strerror(TF_E_NOMEM));
done:
    free(buf);
    free(gaps);
    free(maps);
    free(sel);
    tf_take_done(&out);
    tf_take_done(&b);
    tf_take_done(&a);
    return rc;
}

const tf_cmd tf_cmd_fill = {"fill", run, "fill the gaps of a take from a solo take", usage};
