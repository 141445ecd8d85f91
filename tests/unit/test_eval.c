/* Unit tests of the evaluation harness: span choice on real and synthetic takes, cluster
 * neighbours, hiding and restoring, error metrics, medians, aggregation and the paper's
 * table bins. */
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_eval.h"
#include "tf_take.h"

static char *dup(const char *s) {
    char *c = malloc(strlen(s) + 1);
    assert_non_null(c);
    strcpy(c, s);
    return c;
}

/* A take of n_markers markers over n_frames frames, one body; marker j sits at
 * (pos[j], 0, 0) + (f, 2f, 0) so every pair keeps a constant distance. */
static void make_line(tf_take *t, uint32_t n_frames, uint32_t n_markers, const double *pos) {
    tf_take_init(t);
    assert_int_equal(tf_take_alloc(t, n_frames, n_markers), 0);
    t->rate_hz = 100;
    strcpy(t->units, "mm");
    for (uint32_t j = 0; j < n_markers; j++) {
        char name[16];
        snprintf(name, sizeof(name), "M%u", j);
        t->names[j] = dup(name);
        for (uint32_t f = 0; f < n_frames; f++) {
            float *p = tf_take_at(t, f, j);
            p[0] = (float)(pos[j] + f);
            p[1] = (float)(2.0 * f);
            p[2] = 0;
        }
    }
    assert_int_equal(tf_take_group_bodies(t, "body"), 0);
}

static void blank(tf_take *t, uint32_t m, uint32_t from, uint32_t to) {
    for (uint32_t f = from; f <= to; f++) {
        float *p = tf_take_at(t, f, m);
        p[0] = p[1] = p[2] = NAN;
    }
}

static int load(const char *env, const char *name, tf_take *ret) {
    const char *dir = getenv(env);
    if (!dir)
        return -1;
    char path[1024];
    snprintf(path, sizeof(path), "%s/%s", dir, name);
    FILE *fp = fopen(path, "rb");
    if (!fp)
        return -1;
    fseek(fp, 0, SEEK_END);
    long len = ftell(fp);
    fseek(fp, 0, SEEK_SET);
    uint8_t *buf = malloc((size_t)len);
    assert_non_null(buf);
    assert_int_equal(fread(buf, 1, (size_t)len, fp), (size_t)len);
    fclose(fp);
    tf_take_init(ret);
    tf_parse_err err;
    int r = tf_take_read(ret, buf, (size_t)len, path, &err);
    free(buf);
    assert_int_equal(r, 0);
    return 0;
}

static void test_rng_deterministic_and_bounded(void **state) {
    (void)state;
    tf_rng a, b;
    tf_rng_seed(&a, 1);
    tf_rng_seed(&b, 1);
    for (int i = 0; i < 100; i++)
        assert_true(tf_rng_next(&a) == tf_rng_next(&b));
    tf_rng_seed(&b, 2);
    assert_true(tf_rng_next(&a) != tf_rng_next(&b));
    uint32_t hist[7] = {0};
    for (int i = 0; i < 7000; i++) {
        uint32_t v = tf_rng_below(&a, 7);
        assert_true(v < 7);
        hist[v]++;
    }
    /* Each value expected 1000 times; 6 standard deviations is about 170. */
    for (int i = 0; i < 7; i++)
        assert_true(hist[i] > 800 && hist[i] < 1200);
    assert_int_equal(tf_rng_below(&a, 0), 0);
}

/* Checks every chosen span of a take against the rule, by brute force. */
static void check_spans(const tf_take *t, const uint32_t *mk, uint32_t nm, uint32_t len,
                        uint32_t ctx, const tf_eval_span *s, long n) {
    for (long i = 0; i < n; i++) {
        assert_int_equal(s[i].t2 - s[i].t1 + 1, len);
        assert_true(s[i].t1 >= ctx);
        assert_true(s[i].t2 + ctx <= t->n_frames - 1);
        for (uint32_t f = s[i].t1 - ctx; f <= s[i].t2 + ctx; f++)
            for (uint32_t j = 0; j < nm; j++)
                assert_false(tf_take_missing(t, f, mk[j]));
        for (long k = 0; k < i; k++)
            assert_true(s[k].t1 != s[i].t1);
    }
}

static void test_spans_avoid_missing_truth_and_edges(void **state) {
    (void)state;
    tf_take t;
    if (load("TF_TESTDATA", "walk_free_01.trc", &t) != 0) {
        skip();
        return;
    }
    /* Punch holes in the truth of the marker and of one cluster neighbour. */
    long m = tf_take_find(&t, "R.Acromium");
    assert_true(m >= 0);
    blank(&t, (uint32_t)m, 20, 22);
    blank(&t, 3, 50, 50);
    uint32_t mk[2] = {(uint32_t)m, 3};
    tf_eval_span s[100];
    for (uint64_t seed = 1; seed <= 50; seed++) {
        tf_rng rng;
        tf_rng_seed(&rng, seed);
        long n = tf_eval_pick_spans(&t, mk, 2, 10, 1, 5, &rng, s);
        assert_int_equal(n, 5);
        check_spans(&t, mk, 2, 10, 1, s, n);
    }
    /* Asking for more than exist returns all of them, each once. Valid starts for len 10,
     * context 2: rows 0..19 visible (t1 2..8), 23..49 (t1 25..38), 51..72 (t1 53..61). */
    tf_rng rng;
    tf_rng_seed(&rng, 7);
    long n = tf_eval_pick_spans(&t, mk, 2, 10, 2, 100, &rng, s);
    assert_int_equal(n, 7 + 14 + 9);
    check_spans(&t, mk, 2, 10, 2, s, n);
    /* A span as long as the take (no room for the end rows) fits nowhere. */
    tf_rng_seed(&rng, 7);
    assert_int_equal(tf_eval_pick_spans(&t, mk, 1, t.n_frames - 1, 1, 5, &rng, s), 0);
    assert_int_equal(tf_eval_pick_spans(&t, mk, 1, 0, 1, 5, &rng, s), TF_E_ARG);
    assert_int_equal(tf_eval_pick_spans(&t, mk, 1, 5, 0, 5, &rng, s), TF_E_ARG);
    tf_take_done(&t);
}

static void test_spans_exact_single_position(void **state) {
    (void)state;
    static const double pos[2] = {0, 10};
    tf_take t;
    make_line(&t, 12, 2, pos);
    uint32_t mk[1] = {0};
    tf_eval_span s[4];
    tf_rng rng;
    tf_rng_seed(&rng, 3);
    /* 12 rows, span 10 with one end row each side: only t1 = 1 fits. */
    assert_int_equal(tf_eval_pick_spans(&t, mk, 1, 10, 1, 4, &rng, s), 1);
    assert_int_equal(s[0].t1, 1);
    assert_int_equal(s[0].t2, 10);
    /* Missing end row: nothing fits. */
    blank(&t, 0, 11, 11);
    assert_int_equal(tf_eval_pick_spans(&t, mk, 1, 10, 1, 4, &rng, s), 0);
    tf_take_done(&t);
}

static void test_spans_cover_every_valid_start(void **state) {
    (void)state;
    static const double pos[1] = {0};
    tf_take t;
    make_line(&t, 40, 1, pos);
    uint32_t mk[1] = {0};
    tf_eval_span s[1];
    bool seen[40] = {false};
    for (uint64_t seed = 0; seed < 2000; seed++) {
        tf_rng rng;
        tf_rng_seed(&rng, seed);
        assert_int_equal(tf_eval_pick_spans(&t, mk, 1, 5, 3, 1, &rng, s), 1);
        seen[s[0].t1] = true;
    }
    /* Valid t1: 3 .. 40 - 1 - 3 - 4 = 32, every one reachable, none other. */
    for (uint32_t f = 0; f < 40; f++)
        assert_int_equal(seen[f], f >= 3 && f <= 32);
    tf_take_done(&t);
}

static void test_nearest_synthetic(void **state) {
    (void)state;
    static const double pos[6] = {0, 50, -7, 20, -31, 8};
    tf_take t;
    make_line(&t, 30, 6, pos);
    uint32_t near[5];
    /* From marker 0 the distances are 50, 7, 20, 31, 8. */
    assert_int_equal(tf_eval_nearest(&t, 0, 3, near), 3);
    assert_int_equal(near[0], 2);
    assert_int_equal(near[1], 5);
    assert_int_equal(near[2], 3);
    assert_int_equal(tf_eval_nearest(&t, 0, 5, near), 5);
    assert_int_equal(near[3], 4);
    assert_int_equal(near[4], 1);
    /* A marker never visible with m is no candidate; one visible on some rows is, by its
     * mean over those rows. */
    blank(&t, 2, 0, 29);
    blank(&t, 5, 0, 20);
    assert_int_equal(tf_eval_nearest(&t, 0, 5, near), 4);
    assert_int_equal(near[0], 5);
    assert_int_equal(near[1], 3);
    tf_take_done(&t);
}

static void test_nearest_real_matches_brute_force(void **state) {
    (void)state;
    tf_take t;
    if (load("TF_TESTDATA", "walk_free_02.trc", &t) != 0) {
        skip();
        return;
    }
    long m = tf_take_find(&t, "L.Shank.Front");
    assert_true(m >= 0);
    uint32_t near[3];
    assert_int_equal(tf_eval_nearest(&t, (uint32_t)m, 3, near), 3);
    /* Brute force: every marker's mean distance; the three found are the three smallest. */
    double d[64];
    assert_true(t.n_markers <= 64);
    for (uint32_t j = 0; j < t.n_markers; j++) {
        double sum = 0;
        for (uint32_t f = 0; f < t.n_frames; f++) {
            const float *p = tf_take_at(&t, f, (uint32_t)m), *q = tf_take_at(&t, f, j);
            sum += sqrt(pow(p[0] - q[0], 2) + pow(p[1] - q[1], 2) + pow(p[2] - q[2], 2));
        }
        d[j] = j == (uint32_t)m ? INFINITY : sum / t.n_frames;
    }
    for (int k = 0; k < 3; k++) {
        uint32_t below = 0;
        for (uint32_t j = 0; j < t.n_markers; j++)
            below += d[j] < d[near[k]];
        assert_int_equal(below, (uint32_t)k);
    }
    assert_true(d[near[0]] < 200.0); /* a shank marker has neighbours within 20 cm */
    tf_take_done(&t);
}

static void test_hide_and_restore(void **state) {
    (void)state;
    static const double pos[3] = {0, 1, 2};
    tf_take t, truth;
    make_line(&t, 20, 3, pos);
    assert_int_equal(tf_take_copy(&truth, &t), 0);
    uint32_t mk[2] = {0, 2};
    tf_eval_span s = {5, 9};
    tf_eval_hide(&t, mk, 2, s);
    for (uint32_t f = 0; f < 20; f++) {
        bool in = f >= 5 && f <= 9;
        assert_int_equal(tf_take_missing(&t, f, 0), in);
        assert_false(tf_take_missing(&t, f, 1));
        assert_int_equal(tf_take_missing(&t, f, 2), in);
    }
    tf_eval_restore(&t, &truth, mk, 2, s);
    assert_memory_equal(t.xyz, truth.xyz, 20 * 3 * 3 * sizeof(float));
    tf_take_done(&t);
    tf_take_done(&truth);
}

static void test_score_known_offset(void **state) {
    (void)state;
    static const double pos[2] = {100, 200};
    tf_take t;
    make_line(&t, 20, 2, pos);
    tf_eval_span s = {4, 13};
    float fill[10 * 3];
    for (uint32_t f = 4; f <= 13; f++) {
        const float *p = tf_take_at(&t, f, 1);
        fill[(f - 4) * 3 + 0] = p[0] + 3;
        fill[(f - 4) * 3 + 1] = p[1] - 4;
        fill[(f - 4) * 3 + 2] = p[2];
    }
    tf_eval_error e;
    assert_int_equal(tf_eval_score(&t, 1, s, fill, 1.0, &e), 0);
    assert_true(fabs(e.rmse - 5.0) < 1e-9);
    assert_true(fabs(e.max - 5.0) < 1e-9);
    /* Metres: the same numbers are millimetres times 1000. */
    assert_true(tf_units_to_mm("m") == 1000 && tf_units_to_mm("mm") == 1 &&
                tf_units_to_mm("cm") == 10);
    assert_int_equal(tf_eval_score(&t, 1, s, fill, 1000.0, &e), 0);
    assert_true(fabs(e.rmse - 5000.0) < 1e-6);
    /* Half the rows exact, half 10 off: RMSE sqrt(50), max 10. */
    for (uint32_t i = 0; i < 10; i++) {
        const float *p = tf_take_at(&t, 4 + i, 1);
        fill[i * 3 + 0] = p[0];
        fill[i * 3 + 1] = p[1];
        fill[i * 3 + 2] = p[2] + (i % 2 ? 10.0f : 0.0f);
    }
    assert_int_equal(tf_eval_score(&t, 1, s, fill, 1.0, &e), 0);
    assert_true(fabs(e.rmse - sqrt(50.0)) < 1e-9);
    assert_true(fabs(e.max - 10.0) < 1e-9);
    /* No truth on a row, or a NaN fill: an error, never a quiet number. */
    fill[5] = NAN;
    assert_int_equal(tf_eval_score(&t, 1, s, fill, 1.0, &e), TF_E_ARG);
    fill[5] = 0;
    blank(&t, 1, 8, 8);
    assert_int_equal(tf_eval_score(&t, 1, s, fill, 1.0, &e), TF_E_ARG);
    tf_take_done(&t);
}

static void test_max_diff(void **state) {
    (void)state;
    float a[6] = {0, 0, 0, 1, 1, 1}, b[6] = {0, 0, 0, 1, 4, 5};
    assert_true(fabs(tf_eval_max_diff(a, b, 2) - 5.0) < 1e-12);
    assert_true(tf_eval_max_diff(a, a, 2) == 0);
    b[0] = NAN;
    assert_true(isinf(tf_eval_max_diff(a, b, 2)));
}

static void test_median(void **state) {
    (void)state;
    double odd[5] = {5, 1, 4, 2, 3};
    assert_true(tf_eval_median(odd, 5) == 3);
    double even[4] = {10, 1, 4, 2};
    assert_true(tf_eval_median(even, 4) == 3);
    double with_nan[5] = {NAN, 7, INFINITY, 1, NAN};
    assert_true(tf_eval_median(with_nan, 5) == 4);
    double none[2] = {NAN, NAN};
    assert_true(isnan(tf_eval_median(none, 2)));
    assert_true(isnan(tf_eval_median(NULL, 0)));
    double one[1] = {42};
    assert_true(tf_eval_median(one, 1) == 42);
}

static void test_acc_counts_failures(void **state) {
    (void)state;
    tf_eval_acc a;
    tf_eval_acc_init(&a);
    for (int i = 0; i < 5; i++) {
        tf_eval_sample s = {.rmse_mm = i + 1, .max_mm = 10 * (i + 1), .seam_mm = 0,
                            .ms = 0.5, .corr_rate = NAN, .sigma = NAN, .axis = i < 3 ? 2 : 0,
                            .chosen = i < 4 ? TF_FILL_SOLO : TF_FILL_RIGID};
        assert_int_equal(tf_eval_acc_add(&a, &s), 0);
    }
    tf_eval_acc_fail(&a);
    tf_eval_acc_fail(&a);
    tf_eval_summary sum;
    assert_int_equal(tf_eval_acc_summary(&a, &sum), 0);
    assert_int_equal(sum.trials, 7);
    assert_int_equal(sum.failed, 2);
    assert_true(sum.rmse_mm == 3 && sum.max_mm == 30 && sum.ms == 0.5);
    assert_true(isnan(sum.corr_rate) && isnan(sum.sigma));
    assert_int_equal(sum.axis, 2);
    assert_int_equal(sum.chosen[TF_FILL_SOLO], 4);
    assert_int_equal(sum.chosen[TF_FILL_RIGID], 1);
    /* The samples were not reordered by the summary. */
    assert_true(a.s[0].rmse_mm == 1 && a.s[4].rmse_mm == 5);
    tf_eval_acc_done(&a);
    tf_eval_acc_done(&a);
    tf_eval_acc_done(NULL);
    /* A cell whose every trial failed has no medians but still its count. */
    tf_eval_acc_init(&a);
    tf_eval_acc_fail(&a);
    assert_int_equal(tf_eval_acc_summary(&a, &sum), 0);
    assert_int_equal(sum.trials, 1);
    assert_true(isnan(sum.rmse_mm));
    assert_int_equal(sum.axis, -1);
    tf_eval_acc_done(&a);
}

static void test_sigma_bins(void **state) {
    (void)state;
    assert_int_equal(tf_eval_sigma_bin(0), 0);
    assert_int_equal(tf_eval_sigma_bin(0.4), 0);
    assert_int_equal(tf_eval_sigma_bin(1), 1);
    assert_int_equal(tf_eval_sigma_bin(50), 1);
    assert_int_equal(tf_eval_sigma_bin(51), 2);
    assert_int_equal(tf_eval_sigma_bin(150.4), 3);
    assert_int_equal(tf_eval_sigma_bin(201), 5);
    assert_int_equal(tf_eval_sigma_bin(300), 5);
    assert_int_equal(tf_eval_sigma_bin(301), 6);
    assert_int_equal(tf_eval_sigma_bin(500), 6);
    assert_int_equal(tf_eval_sigma_bin(501), -1);
    assert_int_equal(tf_eval_sigma_bin(-3), -1);
    assert_int_equal(tf_eval_sigma_bin(NAN), -1);
    assert_string_equal(tf_eval_sigma_bin_name(5), "201-300");
    tf_paper_step steps[4] = {{0, 0, 10, 4, 40.0}, {0, 1, 10, 6, 60.0},
                              {250, 2, 4, 2, 50.0}, {900, 0, 2, 2, 100.0}};
    tf_eval_sigma_table tab;
    memset(&tab, 0, sizeof(tab));
    tf_eval_sigma_add(&tab, steps, 4);
    assert_true(tf_eval_sigma_mean(&tab, 0) == 50.0);
    assert_true(tf_eval_sigma_mean(&tab, 5) == 50.0);
    assert_int_equal(tab.steps[5], 1);
    assert_true(isnan(tf_eval_sigma_mean(&tab, 1)));
    assert_int_equal(tab.extrema[0], 20);
    assert_int_equal(tab.matched[0], 10);
}

static void test_paper_refs_by_correlation(void **state) {
    (void)state;
    /* m = 0 moves as sin; marker 1 follows it, marker 2 is noise-free but unrelated
     * (a cosine of another period), marker 3 is excluded, marker 4 has no B marker. */
    static const double pos[5] = {0, 0, 0, 0, 0};
    tf_take t;
    make_line(&t, 200, 5, pos);
    for (uint32_t f = 0; f < 200; f++) {
        double s = sin(f * 0.1), c = cos(f * 0.37);
        float *p;
        p = tf_take_at(&t, f, 0);
        p[0] = (float)s, p[1] = (float)(2 * s), p[2] = (float)(-s);
        p = tf_take_at(&t, f, 1);
        p[0] = (float)(s + 0.1 * c), p[1] = (float)(2 * s), p[2] = (float)(-s + 5);
        p = tf_take_at(&t, f, 2);
        p[0] = (float)c, p[1] = (float)(c * c), p[2] = (float)sin(f * 0.53);
        p = tf_take_at(&t, f, 3);
        p[0] = p[1] = p[2] = (float)s;
        p = tf_take_at(&t, f, 4);
        p[0] = p[1] = p[2] = (float)s;
    }
    int32_t map[5] = {0, 1, 2, 3, -1};
    uint32_t excl[1] = {3};
    int hi, lo;
    double rhi, rlo;
    assert_int_equal(tf_eval_paper_refs(&t, &t, map, 0, excl, 1, &hi, &rhi, &lo, &rlo), 0);
    assert_int_equal(hi, 1);
    assert_true(rhi > 0.95);
    assert_int_equal(lo, 2);
    assert_true(fabs(rlo) < 0.3);
    map[0] = -1;
    assert_int_equal(tf_eval_paper_refs(&t, &t, map, 0, excl, 1, &hi, &rhi, &lo, &rlo),
                     TF_E_NOTFOUND);
    tf_take_done(&t);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_rng_deterministic_and_bounded),
        cmocka_unit_test(test_spans_avoid_missing_truth_and_edges),
        cmocka_unit_test(test_spans_exact_single_position),
        cmocka_unit_test(test_spans_cover_every_valid_start),
        cmocka_unit_test(test_nearest_synthetic),
        cmocka_unit_test(test_nearest_real_matches_brute_force),
        cmocka_unit_test(test_hide_and_restore),
        cmocka_unit_test(test_score_known_offset),
        cmocka_unit_test(test_max_diff),
        cmocka_unit_test(test_median),
        cmocka_unit_test(test_acc_counts_failures),
        cmocka_unit_test(test_sigma_bins),
        cmocka_unit_test(test_paper_refs_by_correlation),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
