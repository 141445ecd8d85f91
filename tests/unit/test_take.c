/* Unit tests of the in-memory take: body grouping, lookup, gap figures, cutting, copying. */
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

static char *dup(const char *s) {
    char *c = malloc(strlen(s) + 1);
    assert_non_null(c);
    strcpy(c, s);
    return c;
}

/* Four markers over 10 frames; marker m at frame f holds (100 m + f, -f, m). */
static void make(tf_take *t, const char *const names[4]) {
    tf_take_init(t);
    assert_int_equal(tf_take_alloc(t, 10, 4), 0);
    t->rate_hz = 100;
    for (uint32_t m = 0; m < 4; m++) {
        t->names[m] = dup(names[m]);
        for (uint32_t f = 0; f < 10; f++) {
            float *p = tf_take_at(t, f, m);
            p[0] = (float)(100 * m + f);
            p[1] = -(float)f;
            p[2] = (float)m;
        }
    }
}

static void hide(tf_take *t, uint32_t m, uint32_t from, uint32_t to) {
    for (uint32_t f = from; f < to; f++) {
        float *p = tf_take_at(t, f, m);
        p[0] = p[1] = p[2] = NAN;
    }
}

static void test_alloc_all_missing(void **state) {
    (void)state;
    tf_take t;
    tf_take_init(&t);
    assert_int_equal(tf_take_alloc(&t, 3, 2), 0);
    for (uint32_t f = 0; f < 3; f++)
        for (uint32_t m = 0; m < 2; m++)
            assert_true(tf_take_missing(&t, f, m));
    tf_take_done(&t);
    tf_take_done(&t); /* a destructor called twice is harmless */
}

static void test_one_body_named_after_stem(void **state) {
    (void)state;
    static const char *const names[4] = {"LFHD", "RFHD", "C7", "T10"};
    tf_take t;
    make(&t, names);
    assert_int_equal(tf_take_group_bodies(&t, "walk1"), 0);
    assert_int_equal(t.n_bodies, 1);
    assert_string_equal(t.bodies[0].name, "walk1");
    assert_int_equal(t.bodies[0].count, 4);
    assert_int_equal(tf_take_find(&t, "C7"), 2);
    assert_int_equal(tf_take_find(&t, "walk1:C7"), 2);
    assert_int_equal(tf_take_find(&t, "other:C7"), -1);
    assert_int_equal(tf_take_find(&t, "C8"), -1);
    tf_take_done(&t);
}

static void test_prefixes_make_bodies_and_reorder(void **state) {
    (void)state;
    static const char *const names[4] = {"Nurse:HEAD", "Patient:HEAD", "Nurse:RSHO",
                                         "Patient:LKNE"};
    tf_take t;
    make(&t, names);
    assert_int_equal(tf_take_group_bodies(&t, "stem"), 0);
    assert_int_equal(t.n_bodies, 2);
    assert_string_equal(t.bodies[0].name, "Nurse");
    assert_string_equal(t.bodies[1].name, "Patient");
    assert_int_equal(t.bodies[0].first, 0);
    assert_int_equal(t.bodies[0].count, 2);
    assert_int_equal(t.bodies[1].first, 2);
    assert_int_equal(t.bodies[1].count, 2);
    /* Markers keep their data when they move: Nurse:RSHO was column 2 (x = 200 + f). */
    long rsho = tf_take_find(&t, "Nurse:RSHO");
    assert_int_equal(rsho, 1);
    assert_string_equal(t.names[rsho], "RSHO");
    assert_true(tf_take_at(&t, 7, (uint32_t)rsho)[0] == 207.0f);
    long phead = tf_take_find(&t, "Patient:HEAD");
    assert_int_equal(phead, 2);
    assert_true(tf_take_at(&t, 3, (uint32_t)phead)[0] == 103.0f);
    assert_int_equal(tf_take_body_of(&t, 3), 1);
    assert_int_equal(tf_take_find(&t, "HEAD"), 0); /* unqualified: the first body's */
    tf_take_done(&t);
}

static void test_gap_stats_interior_only(void **state) {
    (void)state;
    static const char *const names[4] = {"A", "B", "C", "D"};
    tf_take t;
    make(&t, names);
    hide(&t, 0, 0, 2);  /* leading edge: missing, not an interior gap */
    hide(&t, 0, 4, 6);  /* interior, 2 frames */
    hide(&t, 0, 7, 8);  /* interior, 1 frame */
    hide(&t, 1, 8, 10); /* trailing edge */
    hide(&t, 2, 0, 10); /* never seen */
    tf_gap_stats s;
    tf_take_gap_stats(&t, 0, &s);
    assert_int_equal(s.missing, 5);
    assert_int_equal(s.gaps, 2);
    assert_int_equal(s.gap_samples, 3);
    assert_int_equal(s.longest, 2);
    tf_take_gap_stats(&t, 1, &s);
    assert_int_equal(s.missing, 2);
    assert_int_equal(s.gaps, 0);
    tf_take_gap_stats(&t, 2, &s);
    assert_int_equal(s.missing, 10);
    assert_int_equal(s.gaps, 0);
    tf_take_gap_stats(&t, 3, &s);
    assert_int_equal(s.missing, 0);
    tf_take_done(&t);
}

static void test_cut_and_decimate(void **state) {
    (void)state;
    static const char *const names[4] = {"A", "B", "C", "D"};
    tf_take t;
    make(&t, names);
    t.first_frame = 1;
    assert_int_equal(tf_take_cut(&t, 2, 9, 3), 0); /* rows 2, 5, 8 */
    assert_int_equal(t.n_frames, 3);
    assert_int_equal(t.first_frame, 3);
    assert_true(fabs(t.rate_hz - 100.0 / 3) < 1e-12);
    assert_true(tf_take_at(&t, 1, 3)[0] == 305.0f);
    assert_true(tf_take_at(&t, 2, 0)[1] == -8.0f);
    assert_int_equal(tf_take_cut(&t, 0, 4, 1), TF_E_ARG);
    assert_int_equal(tf_take_cut(&t, 0, 1, 0), TF_E_ARG);
    tf_take_done(&t);
}

static void test_copy_is_deep(void **state) {
    (void)state;
    static const char *const names[4] = {"S:A", "S:B", "T:C", "T:D"};
    tf_take t, c;
    make(&t, names);
    assert_int_equal(tf_take_group_bodies(&t, "x"), 0);
    assert_int_equal(tf_take_copy(&c, &t), 0);
    tf_take_at(&t, 0, 0)[0] = 42;
    assert_true(tf_take_at(&c, 0, 0)[0] == 0.0f);
    assert_int_equal(c.n_bodies, 2);
    assert_string_equal(c.bodies[1].name, "T");
    assert_string_equal(c.names[3], "D");
    tf_take_done(&t);
    tf_take_done(&c);
}

static void test_read_dispatch_rejects_unknown_extension(void **state) {
    (void)state;
    tf_take t;
    tf_take_init(&t);
    tf_parse_err err;
    const uint8_t data[] = "abc";
    assert_int_equal(tf_take_read(&t, data, 3, "x.txt", &err), TF_E_UNSUPPORTED);
    assert_non_null(strstr(err.msg, "extension"));
    tf_take_done(&t);
}

static void test_strerror_names(void **state) {
    (void)state;
    assert_string_equal(tf_error_name(TF_E_COUNT), "TF_E_COUNT");
    assert_non_null(strstr(tf_strerror(TF_E_BODIES), "100"));
    assert_string_equal(tf_error_name(0), "ok");
    assert_string_equal(tf_error_name(-2), "errno");
    assert_non_null(tf_strerror(-2));
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_alloc_all_missing),
        cmocka_unit_test(test_one_body_named_after_stem),
        cmocka_unit_test(test_prefixes_make_bodies_and_reorder),
        cmocka_unit_test(test_gap_stats_interior_only),
        cmocka_unit_test(test_cut_and_decimate),
        cmocka_unit_test(test_copy_is_deep),
        cmocka_unit_test(test_read_dispatch_rejects_unknown_extension),
        cmocka_unit_test(test_strerror_names),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
