/* takefill bench match: milliseconds per fill for paper, solo and auto on two 60 s takes
 * built from real motion, and the paper's fill by its naive form in the same run. */
#include <getopt.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "cli.h"
#include "tf_error.h"
#include "tf_eval.h"
#include "tf_fill.h"

const char tf_bench_match_usage[] =
    "usage: takefill bench match [--json] [--runs N] [--source FILE]\n"
    "\n"
    "Builds two takes of 60 s at 120 Hz with 67 markers in two bodies (Nurse 35, Patient 32)\n"
    "from real motion: the source take (default Sample_Jump2.c3d, Motion Analysis Cortex,\n"
    "120 Hz, 2.2 s, 51 markers; looked up in $TF_TESTDATA, then $TF_SHARED_DATA/c3dorg or\n"
    "../shared/data/c3dorg, then tests/data) is played forwards and backwards in turn\n"
    "(ping-pong, so the motion has no jumps) and resampled to 120 Hz by linear interpolation.\n"
    "Nurse = the first 35 fully visible source markers at the take's time; Patient = the\n"
    "first 32 at a time 1.1 s later, moved 1.5 m along x. Take B (the solo take) is built the\n"
    "same way with its time warped: source time = t + 0.6 s + 0.35 s sin(2 pi t / 7 s)\n"
    "(tempo 0.69..1.31 of A's) and every marker moved (+120, -80, +30) mm.\n"
    "Nurse's LSHO (the paper's left shoulder) is hidden in A over a gap centred at 30 s of\n"
    "0.5, 1, 2, 4 and 16.6 s, and filled by paper, solo and auto (with B), and by paper with\n"
    "paper_naive set (direct convolution at every sigma step, full DTW each time).\n"
    "same_result: the naive and the fast paper fills agree within 1e-6 relative to the\n"
    "coordinates' size (float storage holds 7 digits) and report the same reference, sigma,\n"
    "axis and tier. Each figure is the median of N runs (default 3). Targets (reported, not\n"
    "asserted): solo and auto <= 5 ms at 1 s and <= 50 ms at 16.6 s; paper >= 20x faster\n"
    "than naive at 16.6 s.\n"
    "\n"
    "  --json    {\"gaps\":[{\"gap_s\", \"frames\", \"paper_ms\", \"solo_ms\", \"auto_ms\",\n"
    "            \"naive_paper_ms\", \"speedup\", \"same_result\", \"max_diff\"}, ...], ...}\n"
    "  --runs N  runs per figure (1..101)\n"
    "  --source FILE  another real take to build from (any rate; >= 35 fully visible markers)\n"
    "  -h, --help\n";

#define RATE 120.0
#define SECONDS 60.0
#define N_NURSE 35
#define N_PATIENT 32

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e3 + (double)ts.tv_nsec * 1e-6;
}

/* Source row (fractional) for a time in seconds: ping-pong over the source's rows. */
static double pingpong(const tf_take *src, double t) {
    double last = (double)src->n_frames - 1;
    double x = fmod(t * src->rate_hz, 2 * last);
    if (x < 0)
        x += 2 * last;
    return x <= last ? x : 2 * last - x;
}

static void sample(const tf_take *src, uint32_t m, double row, float out[3]) {
    uint32_t i = (uint32_t)floor(row);
    if (i + 1 >= src->n_frames)
        i = src->n_frames >= 2 ? src->n_frames - 2 : 0;
    double w = row - i;
    const float *a = tf_take_at(src, i, m);
    const float *b = tf_take_at(src, src->n_frames >= 2 ? i + 1 : i, m);
    for (int k = 0; k < 3; k++)
        out[k] = (float)((1 - w) * a[k] + w * b[k]);
}

/* Builds one 60 s take; warp = false for A, true for the solo take B. */
static int build(const tf_take *src, const uint32_t *vis, bool warp, tf_take *ret) {
    uint32_t n = (uint32_t)(RATE * SECONDS);
    tf_take t;
    tf_take_init(&t);
    int r = tf_take_alloc(&t, n, N_NURSE + N_PATIENT);
    if (r < 0)
        return r;
    t.rate_hz = RATE;
    strcpy(t.units, "mm");
    for (uint32_t j = 0; r == 0 && j < N_NURSE + N_PATIENT; j++) {
        bool nurse = j < N_NURSE;
        uint32_t m = vis[nurse ? j : j - N_NURSE];
        /* Source names repeat (Cortex truncates labels); the index keeps them unique. */
        char name[96];
        snprintf(name, sizeof(name), "%s:%s", nurse ? "Nurse" : "Patient",
                 src->names[m] ? src->names[m] : "M");
        bool dup = false;
        for (uint32_t k = 0; k < (nurse ? j : j - N_NURSE); k++) {
            uint32_t o = vis[k];
            dup = dup || (src->names[o] && src->names[m] &&
                          strcmp(src->names[o], src->names[m]) == 0);
        }
        if (dup)
            snprintf(name + strlen(name), sizeof(name) - strlen(name), "_%u", m);
        if (!(t.names[j] = strdup(name)))
            r = TF_E_NOMEM;
    }
    for (uint32_t f = 0; r == 0 && f < n; f++) {
        double s = f / RATE;
        if (warp)
            s += 0.6 + 0.35 * sin(2 * M_PI * s / 7.0);
        for (uint32_t j = 0; j < N_NURSE + N_PATIENT; j++) {
            bool nurse = j < N_NURSE;
            float *p = tf_take_at(&t, f, j);
            sample(src, vis[nurse ? j : j - N_NURSE], pingpong(src, nurse ? s : s + 1.1), p);
            if (!nurse)
                p[0] += 1500.0f;
            if (warp) {
                p[0] += 120.0f;
                p[1] -= 80.0f;
                p[2] += 30.0f;
            }
        }
    }
    if (r == 0)
        r = tf_take_group_bodies(&t, "bench");
    if (r < 0) {
        tf_take_done(&t);
        return r;
    }
    *ret = t;
    return 0;
}

static const char *find_source(void) {
    static char path[4096];
    const char *env[2] = {getenv("TF_TESTDATA"), getenv("TF_SHARED_DATA")};
    const char *sub[2] = {"", "/c3dorg"};
    for (int i = 0; i < 2; i++) {
        if (!env[i] || !*env[i])
            continue;
        snprintf(path, sizeof(path), "%s%s/Sample_Jump2.c3d", env[i], sub[i]);
        FILE *f = fopen(path, "rb");
        if (f) {
            fclose(f);
            return path;
        }
    }
    static const char *const fallback[] = {"../shared/data/c3dorg/Sample_Jump2.c3d",
                                           "tests/data/Sample_Jump2.c3d"};
    for (size_t i = 0; i < sizeof(fallback) / sizeof(fallback[0]); i++) {
        FILE *f = fopen(fallback[i], "rb");
        if (f) {
            fclose(f);
            return fallback[i];
        }
    }
    return NULL;
}

typedef struct gap_figures {
    double gap_s;
    uint32_t frames;
    double ms[4]; /* paper, solo, auto, naive paper */
    int code[4];
    char why[4][160];
    bool same;
    double max_diff;
} gap_figures;

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static bool same_report(const tf_fill_report *a, const tf_fill_report *b) {
    if (a->n_refs != b->n_refs || a->axis != b->axis || a->tier != b->tier)
        return false;
    for (uint32_t i = 0; i < a->n_refs && i < 8; i++)
        if (a->refs[i] != b->refs[i])
            return false;
    const double x[3] = {a->sigma, a->delta_t, a->corr_rate};
    const double y[3] = {b->sigma, b->delta_t, b->corr_rate};
    for (int i = 0; i < 3; i++) {
        if (isnan(x[i]) != isnan(y[i]))
            return false;
        if (!isnan(x[i]) && fabs(x[i] - y[i]) > 1e-6 * (1 + fabs(x[i])))
            return false;
    }
    return true;
}

static int measure(const tf_take *a_in, const tf_take *b, const int32_t *map, uint32_t m,
                   int runs, gap_figures *g) {
    tf_take a;
    int r = tf_take_copy(&a, a_in);
    if (r < 0)
        return r;
    uint32_t mid = a.n_frames / 2;
    tf_eval_span s = {mid - g->frames / 2, mid - g->frames / 2 + g->frames - 1};
    tf_eval_hide(&a, &m, 1, s);
    tf_fill_params fast, naive;
    tf_fill_params_default(&fast);
    naive = fast;
    naive.paper_naive = true;
    tf_fill_job job = {.a = &a, .marker = m, .t1 = s.t1, .t2 = s.t2, .b = b, .b_map = map,
                       .p = &fast};
    size_t rows = g->frames;
    float *out[4];
    double *v = malloc((size_t)runs * sizeof(*v));
    for (int k = 0; k < 4; k++)
        out[k] = malloc(rows * 3 * sizeof(float));
    if (!v || !out[0] || !out[1] || !out[2] || !out[3]) {
        r = TF_E_NOMEM;
        goto done;
    }
    static const tf_fill_method meth[4] = {TF_FILL_PAPER, TF_FILL_SOLO, TF_FILL_AUTO,
                                           TF_FILL_PAPER};
    tf_fill_report rep[4];
    for (int k = 0; k < 4; k++) {
        job.p = k == 3 ? &naive : &fast;
        g->code[k] = 0;
        for (int i = 0; i < runs; i++) {
            memset(&rep[k], 0, sizeof(rep[k]));
            double t0 = now_ms();
            int c = tf_fill(meth[k], &job, out[k], &rep[k]);
            v[i] = now_ms() - t0;
            if (c < 0) {
                g->code[k] = c;
                snprintf(g->why[k], sizeof(g->why[k]), "%s", rep[k].why);
                break;
            }
        }
        if (g->code[k] < 0) {
            g->ms[k] = NAN;
            continue;
        }
        qsort(v, (size_t)runs, sizeof(*v), cmp_double);
        g->ms[k] = runs % 2 ? v[runs / 2] : 0.5 * (v[runs / 2 - 1] + v[runs / 2]);
    }
    g->same = false;
    g->max_diff = NAN;
    if (g->code[0] == 0 && g->code[3] == 0) {
        double size = 0;
        for (size_t i = 0; i < rows * 3; i++)
            size = fmax(size, fabs(out[0][i]));
        g->max_diff = tf_eval_max_diff(out[0], out[3], rows);
        g->same = g->max_diff <= 1e-6 * (1 + size) && same_report(&rep[0], &rep[3]);
    }
done:
    for (int k = 0; k < 4; k++)
        free(out[k]);
    free(v);
    tf_take_done(&a);
    return r;
}

static void json_num(const char *key, double v) {
    if (isfinite(v))
        printf("\"%s\":%.6g,", key, v);
    else
        printf("\"%s\":null,", key);
}

int tf_bench_match(int argc, char **argv) {
    static const struct option opts[] = {{"json", no_argument, NULL, 'j'},
                                         {"runs", required_argument, NULL, 'r'},
                                         {"source", required_argument, NULL, 's'},
                                         {"help", no_argument, NULL, 'h'},
                                         {0}};
    int json = 0, c;
    long runs = 3;
    const char *src_path = NULL;
    optind = 1;
    while ((c = getopt_long(argc, argv, "h", opts, NULL)) != -1) {
        if (c == 'j') {
            json = 1;
        } else if (c == 's') {
            src_path = optarg;
        } else if (c == 'h') {
            fputs(tf_bench_match_usage, stdout);
            return TF_EXIT_OK;
        } else if (c == 'r' && tf_cli_parse_long(optarg, 1, 101, &runs) == 0) {
            continue;
        } else {
            if (c == 'r')
                tf_cli_error("bench", "match: --runs takes a whole number 1..101, not '%s'",
                             optarg);
            fputs(tf_bench_match_usage, stderr);
            return TF_EXIT_USAGE;
        }
    }
    if (optind != argc) {
        fputs(tf_bench_match_usage, stderr);
        return TF_EXIT_USAGE;
    }
    if (!src_path && !(src_path = find_source())) {
        tf_cli_error("bench", "match: Sample_Jump2.c3d not found (set TF_TESTDATA or use "
                              "--source FILE)");
        return TF_EXIT_FAIL;
    }
    tf_take src, a, b;
    tf_take_init(&src);
    tf_take_init(&a);
    tf_take_init(&b);
    int rc = TF_EXIT_FAIL;
    int32_t *map = NULL;
    if (tf_cli_load_take("bench", src_path, &src) < 0)
        goto done;
    uint32_t vis[N_NURSE];
    uint32_t n_vis = 0;
    for (uint32_t m = 0; m < src.n_markers && n_vis < N_NURSE; m++)
        if (src.rate_hz > 0 && src.n_frames >= 2 &&
            tf_take_visible_over(&src, m, 0, src.n_frames - 1))
            vis[n_vis++] = m;
    if (n_vis < N_NURSE) {
        tf_cli_error("bench", "match: %s has %u fully visible markers, %d needed", src_path,
                     n_vis, N_NURSE);
        goto done;
    }
    if (build(&src, vis, false, &a) < 0 || build(&src, vis, true, &b) < 0 ||
        !(map = malloc(a.n_markers * sizeof(*map)))) {
        tf_cli_error("bench", "match: %s", tf_strerror(TF_E_NOMEM));
        goto done;
    }
    long mk = tf_take_find(&a, "Nurse:LSHO");
    uint32_t m = mk >= 0 ? (uint32_t)mk : 7;
    tf_fill_map_body(&a, tf_take_body_of(&a, m), &b, map);
    static const double gap_s[5] = {0.5, 1, 2, 4, 16.6};
    gap_figures g[5];
    memset(g, 0, sizeof(g));
    for (int i = 0; i < 5; i++) {
        g[i].gap_s = gap_s[i];
        g[i].frames = (uint32_t)floor(gap_s[i] * RATE + 0.5);
        int r = measure(&a, &b, map, m, (int)runs, &g[i]);
        if (r < 0) {
            tf_cli_error("bench", "match: %s", tf_strerror(r));
            goto done;
        }
    }
    if (json) {
        printf("{\"source\":\"%s\",\"rate_hz\":%g,\"seconds\":%g,\"markers\":%u,\"marker\":\"%s\","
               "\"runs\":%ld,\"gaps\":[",
               src_path, RATE, SECONDS, a.n_markers, a.names[m], runs);
        for (int i = 0; i < 5; i++) {
            printf("%s{", i ? "," : "");
            json_num("gap_s", g[i].gap_s);
            json_num("frames", g[i].frames);
            json_num("paper_ms", g[i].ms[0]);
            json_num("solo_ms", g[i].ms[1]);
            json_num("auto_ms", g[i].ms[2]);
            json_num("naive_paper_ms", g[i].ms[3]);
            json_num("speedup", g[i].ms[3] / g[i].ms[0]);
            json_num("max_diff", g[i].max_diff);
            printf("\"same_result\":%s}", g[i].same ? "true" : "false");
        }
        printf("]}\n");
    } else {
        printf("bench match: two %g s takes at %g Hz, %u markers, built from %s;\n"
               "marker Nurse:%s hidden at the middle; median of %ld runs, ms per fill\n",
               SECONDS, RATE, a.n_markers, src_path, a.names[m], runs);
        printf("  %6s %6s %10s %10s %10s %12s %8s %6s\n", "gap_s", "frames", "paper", "solo",
               "auto", "naive_paper", "speedup", "same");
        for (int i = 0; i < 5; i++)
            printf("  %6.1f %6u %10.2f %10.2f %10.2f %12.2f %7.1fx %6s\n", g[i].gap_s,
                   g[i].frames, g[i].ms[0], g[i].ms[1], g[i].ms[2], g[i].ms[3],
                   g[i].ms[3] / g[i].ms[0], g[i].same ? "yes" : "no");
        static const char *const names[4] = {"paper", "solo", "auto", "naive paper"};
        for (int i = 0; i < 5; i++)
            for (int k = 0; k < 4; k++)
                if (g[i].code[k] < 0)
                    printf("  gap %g s: %s failed: %s (%s)\n", g[i].gap_s, names[k],
                           g[i].why[k][0] ? g[i].why[k] : "-", tf_error_name(g[i].code[k]));
        printf("targets: solo, auto <= 5 ms at 1 s (%.2f, %.2f) and <= 50 ms at 16.6 s "
               "(%.2f, %.2f);\n         paper >= 20x faster than naive at 16.6 s (%.1fx)\n",
               g[1].ms[1], g[1].ms[2], g[4].ms[1], g[4].ms[2], g[4].ms[3] / g[4].ms[0]);
    }
    rc = TF_EXIT_OK;
done:
    free(map);
    tf_take_done(&b);
    tf_take_done(&a);
    tf_take_done(&src);
    return rc;
}
