/* takefill bench: speed figures (medians over repeated runs), never pass/fail. */
#include <getopt.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "cli.h"
#include "tf_error.h"
#include "tf_sdk2.h"

static const char usage[] =
    "usage: takefill bench codec [--json] [--data DIR] [--runs N]\n"
    "       takefill bench match [--json] [--runs N] [--source FILE]\n"
    "\n"
    "codec: frames per second to decode and to encode a 2-body, 67-marker FRAME_OF_DATA,\n"
    "       and TRC and C3D read speed in MB/s on the largest shared takes\n"
    "       (DIR/btkdata/SprintMotion.trc, DIR/ezc3d/Vicon.c3d, and the largest file of\n"
    "       marker data only, DIR/kineticstoolkit/kinematics_basket_sprint.c3d). DIR defaults to\n"
    "       $TF_SHARED_DATA, else ../shared/data; the file figures are skipped when absent.\n"
    "       Each figure is the median of N runs (default 7) of about 0.2 s each.\n"
    "\n"
    "  --json    one line: {\"decode_fps\", \"encode_fps\", \"trc_mb_s\", \"c3d_mb_s\",\n"
    "            \"c3d_points_mb_s\", \"frame_bytes\", \"runs\"}\n"
    "\n"
    "match: milliseconds per fill for paper, solo and auto, and for paper's naive form\n"
    "       (direct convolution at every sigma step, full DTW each time) in the same run, on\n"
    "       two 60 s takes at 120 Hz with 67 markers built from a real take (default\n"
    "       Sample_Jump2.c3d from $TF_TESTDATA, $TF_SHARED_DATA/c3dorg, ../shared/data/c3dorg\n"
    "       or tests/data) looped forwards and backwards; the solo take is time-warped\n"
    "       (tempo 0.69..1.31) and moved. One marker (Nurse:LSHO) hidden over 0.5, 1, 2, 4\n"
    "       and 16.6 s; same_result checks that naive and fast paper fills agree. Each\n"
    "       figure is the median of N runs (default 3).\n"
    "  --json    {\"gaps\":[{\"gap_s\", \"frames\", \"paper_ms\", \"solo_ms\", \"auto_ms\",\n"
    "            \"naive_paper_ms\", \"speedup\", \"max_diff\", \"same_result\"}, ...], ...}\n"
    "  --source FILE  the real take to build from (any rate, >= 35 fully visible markers)\n"
    "  -h, --help\n";

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double median(double *v, int n) {
    qsort(v, (size_t)n, sizeof(*v), cmp_double);
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/* A Nurse/Patient scene like a two-person capture: 35 + 32 markers, two of them missing,
 * values of the size a lab in millimetres produces. */
static int make_scene(tf_defs *defs, tf_frame *f) {
    static const uint32_t counts[2] = {35, 32};
    static const char *const bodies[2] = {"Nurse", "Patient"};
    char names[67][16];
    const char *ptrs[67];
    for (int i = 0; i < 67; i++) {
        snprintf(names[i], sizeof(names[i]), "M%02d", i);
        ptrs[i] = names[i];
    }
    const char *const *lists[2] = {ptrs, ptrs + 35};
    int r = tf_defs_build(defs, 2, bodies, counts, lists);
    if (r < 0 || (r = tf_frame_shape(f, defs)) < 0)
        return r;
    f->iframe = 12345;
    for (uint32_t b = 0; b < 2; b++)
        for (uint32_t m = 0; m < f->bodies[b].n_markers; m++)
            for (int k = 0; k < 3; k++)
                f->bodies[b].xyz[m * 3 + k] = (float)(1000.0 * sin(m + 0.3 * k + b) + 17.25);
    f->bodies[0].xyz[9] = f->bodies[0].xyz[10] = f->bodies[0].xyz[11] = NAN;
    f->bodies[1].xyz[0] = f->bodies[1].xyz[1] = f->bodies[1].xyz[2] = NAN;
    f->delay = 0.004f;
    f->tags = TF_HAS_HOST_TS;
    f->recv_ns = 1;
    f->sent_ns = 2;
    return 0;
}

typedef struct codec_figures {
    double decode_fps, encode_fps;
    long payload;
} codec_figures;

static int bench_codec_frames(int runs, codec_figures *ret) {
    tf_defs defs;
    tf_defs_init(&defs);
    tf_frame *f = tf_frame_new(), *g = tf_frame_new();
    uint8_t *buf = NULL;
    int r = (!f || !g) ? TF_E_NOMEM : make_scene(&defs, f);
    long n = r < 0 ? r : tf_frame_size(f);
    if (n > 0 && (buf = malloc((size_t)n)) != NULL)
        n = tf_frame_encode(f, buf, (size_t)n);
    else if (n > 0)
        n = TF_E_NOMEM;
    double *dec = calloc((size_t)runs, sizeof(double)), *enc = calloc((size_t)runs, sizeof(double));
    if (n < 0 || !dec || !enc) {
        r = n < 0 ? (int)n : TF_E_NOMEM;
        goto out;
    }
    volatile long sink = 0;
    for (int i = 0; i < runs; i++) {
        long iters = 0;
        double t0 = now_s(), t;
        do {
            for (int k = 0; k < 1000; k++) {
                tf_decode_err err;
                sink += tf_frame_decode(g, buf, (size_t)n, &err);
            }
            iters += 1000;
        } while ((t = now_s()) - t0 < 0.2);
        dec[i] = iters / (t - t0);
        iters = 0;
        t0 = now_s();
        do {
            for (int k = 0; k < 1000; k++) {
                f->iframe++;
                sink += tf_frame_encode(f, buf, (size_t)n);
            }
            iters += 1000;
        } while ((t = now_s()) - t0 < 0.2);
        enc[i] = iters / (t - t0);
    }
    (void)sink;
    ret->decode_fps = median(dec, runs);
    ret->encode_fps = median(enc, runs);
    ret->payload = n;
    r = 0;
out:
    free(dec);
    free(enc);
    free(buf);
    tf_frame_free(f);
    tf_frame_free(g);
    tf_defs_done(&defs);
    return r;
}

/* MB/s (10^6 bytes) to parse the file from memory; NAN when it cannot be read. */
static double bench_read(const char *path, int runs, double *ret_mb) {
    uint8_t *data;
    size_t len;
    if (tf_cli_read_file(path, &data, &len) < 0)
        return NAN;
    double *v = calloc((size_t)runs, sizeof(double));
    double result = NAN;
    for (int i = 0; v && i < runs; i++) {
        long iters = 0;
        double t0 = now_s(), t;
        do {
            tf_take t_;
            tf_take_init(&t_);
            tf_parse_err err;
            int r = tf_take_read(&t_, data, len, path, &err);
            tf_take_done(&t_);
            if (r < 0)
                goto out;
            iters++;
        } while ((t = now_s()) - t0 < 0.2);
        v[i] = (double)len * iters / (t - t0) / 1e6;
    }
    if (v)
        result = median(v, runs);
    *ret_mb = (double)len / 1e6;
out:
    free(v);
    free(data);
    return result;
}

static void json_number(const char *key, double v, int last) {
    if (isnan(v))
        printf("\"%s\":null%s", key, last ? "" : ",");
    else
        printf("\"%s\":%.6g%s", key, v, last ? "" : ",");
}

static int bench_codec(int json, const char *dir, int runs) {
    codec_figures cf = {0};
    int r = bench_codec_frames(runs, &cf);
    if (r < 0) {
        tf_cli_error("bench", "codec: %s", tf_strerror(r));
        return TF_EXIT_FAIL;
    }
    char trc[4096], c3d[4096], pts[4096];
    snprintf(trc, sizeof(trc), "%s/btkdata/SprintMotion.trc", dir);
    snprintf(c3d, sizeof(c3d), "%s/ezc3d/Vicon.c3d", dir);
    snprintf(pts, sizeof(pts), "%s/kineticstoolkit/kinematics_basket_sprint.c3d", dir);
    double trc_size = 0, c3d_size = 0, pts_size = 0;
    double trc_mb = bench_read(trc, runs, &trc_size);
    double c3d_mb = bench_read(c3d, runs, &c3d_size);
    double pts_mb = bench_read(pts, runs, &pts_size);
    if (json) {
        printf("{");
        json_number("decode_fps", cf.decode_fps, 0);
        json_number("encode_fps", cf.encode_fps, 0);
        json_number("trc_mb_s", trc_mb, 0);
        json_number("c3d_mb_s", c3d_mb, 0);
        json_number("c3d_points_mb_s", pts_mb, 0);
        json_number("frame_bytes", (double)cf.payload, 0);
        json_number("runs", runs, 1);
        printf("}\n");
        return TF_EXIT_OK;
    }
    printf("codec: FRAME_OF_DATA, 2 bodies, 67 markers, %ld-byte payload (median of %d runs)\n",
           cf.payload, runs);
    printf("  decode  %12.0f frames/s  (target >= 1,000,000)\n", cf.decode_fps);
    printf("  encode  %12.0f frames/s  (target >= 1,000,000)\n", cf.encode_fps);
    if (isnan(trc_mb))
        printf("  TRC read: skipped (%s not readable)\n", trc);
    else
        printf("  TRC read %8.1f MB/s  %s (%.2f MB; target >= 50)\n", trc_mb, trc, trc_size);
    if (isnan(c3d_mb))
        printf("  C3D read: skipped (%s not readable)\n", c3d);
    else
        printf("  C3D read %8.1f MB/s  %s (%.2f MB, mostly analog samples the reader\n"
               "                       skips; target >= 300)\n",
               c3d_mb, c3d, c3d_size);
    if (!isnan(pts_mb))
        printf("  C3D read %8.1f MB/s  %s (%.2f MB, all marker data)\n", pts_mb, pts,
               pts_size);
    return TF_EXIT_OK;
}

static int run(int argc, char **argv) {
    static const struct option opts[] = {{"json", no_argument, NULL, 'j'},
                                         {"data", required_argument, NULL, 'd'},
                                         {"runs", required_argument, NULL, 'r'},
                                         {0}};
    int json = 0, c;
    long runs = 7;
    const char *dir = getenv("TF_SHARED_DATA");
    if (!dir || !*dir)
        dir = "../shared/data";
    if (argc >= 2 && strcmp(argv[1], "match") == 0)
        return tf_bench_match(argc - 1, argv + 1);
    optind = 1;
    while ((c = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        if (c == 'j')
            json = 1;
        else if (c == 'd')
            dir = optarg;
        else if (c == 'r' && tf_cli_parse_long(optarg, 1, 101, &runs) == 0)
            continue;
        else {
            fputs(usage, stderr);
            return TF_EXIT_USAGE;
        }
    }
    if (optind != argc - 1) {
        fputs(usage, stderr);
        return TF_EXIT_USAGE;
    }
    if (strcmp(argv[optind], "codec") == 0)
        return bench_codec(json, dir, (int)runs);
    tf_cli_error("bench", "no benchmark '%s' (codec, match)", argv[optind]);
    return TF_EXIT_USAGE;
}

const tf_cmd tf_cmd_bench = {"bench", run, "speed figures: bench codec", usage};
