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

/* Markers without a prefix belong to the body named after the stem, the same body as
 * markers whose prefix is the stem: one body per name, never two of the same name. */
static void test_unprefixed_join_the_stem_body(void **state) {
    (void)state;
    static const char *const names[4] = {"walk:HEAD", "C7", "Other: LKNE", "T10"};
    tf_take t;
    make(&t, names);
    assert_int_equal(tf_take_group_bodies(&t, "walk"), 0);
    assert_int_equal(t.n_bodies, 2);
    assert_string_equal(t.bodies[0].name, "walk");
    assert_int_equal(t.bodies[0].count, 3);
    assert_string_equal(t.bodies[1].name, "Other");
    /* The blank after the ':' is not part of the name; C7 kept its data when T10 moved. */
    assert_string_equal(t.names[3], "LKNE");
    assert_string_equal(t.names[2], "T10");
    assert_true(tf_take_at(&t, 4, 1)[0] == 104.0f);
    assert_true(tf_take_at(&t, 4, 2)[0] == 304.0f);
    tf_take_done(&t);
}

/* A take whose bodies are given, not read: names, first markers, counts. */
static void set_bodies(tf_take *t, uint32_t n, const char *const *names, const uint32_t *counts) {
    t->bodies = calloc(n, sizeof(*t->bodies));
    assert_non_null(t->bodies);
    t->n_bodies = n;
    for (uint32_t b = 0, first = 0; b < n; first += counts[b], b++)
        t->bodies[b] = (tf_take_body){.name = dup(names[b]), .first = first, .count = counts[b]};
}

static void test_body_labels(void **state) {
    (void)state;
    static const char *const plain[4] = {"A", "B", "C", "D"};
    static const char *const colon[4] = {"A", "x:y", "C", "D"};
    static const char *const bnames[4] = {"Nurse", "Nurse", "", " a:b\t"};
    static const uint32_t one[1] = {4}, four[4] = {1, 1, 1, 1};
    char **labels;
    tf_take t;
    /* One body and plain names: no prefix, the reader names the body after the file. */
    make(&t, plain);
    set_bodies(&t, 1, bnames, one);
    assert_int_equal(tf_take_body_labels(&t, &labels), 0);
    assert_null(labels);
    tf_take_done(&t);
    /* One body but a name that reads as prefixed: a prefix keeps it one body. */
    make(&t, colon);
    set_bodies(&t, 1, bnames, one);
    assert_int_equal(tf_take_body_labels(&t, &labels), 0);
    assert_non_null(labels);
    assert_string_equal(labels[0], "Nurse");
    tf_take_free_labels(labels, 1);
    tf_take_done(&t);
    /* Four bodies: distinct, non-empty, no ':' or tab. */
    make(&t, plain);
    set_bodies(&t, 4, bnames, four);
    assert_int_equal(tf_take_body_labels(&t, &labels), 0);
    assert_non_null(labels);
    assert_string_equal(labels[0], "Nurse");
    assert_string_equal(labels[1], "Nurse_2");
    assert_string_equal(labels[2], "Body3");
    assert_string_equal(labels[3], "a_b_");
    tf_take_free_labels(labels, 4);
    tf_take_done(&t);
}

/* Both writers keep a take's bodies apart when two have the same name, or when a marker
 * name has a ':' (the fuzz_c3d find regress_db93edab3a86 was such a take): read back, each
 * body has the same markers with the same values. */
static void test_writers_keep_bodies_apart(void **state) {
    (void)state;
    static const char *const names[4] = {"HEAD", "x:y", "HEAD", "LKNE"};
    static const char *const bnames[3] = {"walk", "walk", "Other"};
    static const uint32_t counts[3] = {2, 1, 1};
    for (int format = 0; format < 2; format++) {
        tf_take t, back;
        make(&t, names);
        set_bodies(&t, 3, bnames, counts);
        hide(&t, 1, 2, 5);
        tf_take_at(&t, 0, 0)[2] = 0.5f; /* (0, 0, 0) would read back as missing from C3D */
        tf_buf out;
        tf_buf_init(&out);
        tf_parse_err err;
        if (format == 0) {
            assert_int_equal(tf_c3d_write(&t, &out), 0);
            assert_int_equal(tf_c3d_read(&back, out.data, out.len, "walk", &err), 0);
        } else {
            assert_int_equal(tf_trc_write(&t, "walk.trc", &out), 0);
            assert_int_equal(tf_trc_read(&back, out.data, out.len, "walk", &err), 0);
        }
        assert_int_equal(back.n_bodies, 3);
        for (uint32_t b = 0; b < 3; b++) {
            assert_int_equal(back.bodies[b].first, t.bodies[b].first);
            assert_int_equal(back.bodies[b].count, t.bodies[b].count);
        }
        assert_string_equal(back.names[1], "x:y");
        for (uint32_t f = 0; f < 10; f++)
            for (uint32_t m = 0; m < 4; m++) {
                assert_int_equal(tf_take_missing(&back, f, m), tf_take_missing(&t, f, m));
                if (!tf_take_missing(&t, f, m))
                    assert_memory_equal(tf_take_at(&back, f, m), tf_take_at(&t, f, m), 12);
            }
        tf_take_done(&back);
        tf_take_done(&t);
        tf_buf_done(&out);
    }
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
        cmocka_unit_test(test_unprefixed_join_the_stem_body),
        cmocka_unit_test(test_body_labels),
        cmocka_unit_test(test_writers_keep_bodies_apart),
        cmocka_unit_test(test_gap_stats_interior_only),
        cmocka_unit_test(test_cut_and_decimate),
        cmocka_unit_test(test_copy_is_deep),
        cmocka_unit_test(test_read_dispatch_rejects_unknown_extension),
        cmocka_unit_test(test_strerror_names),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
