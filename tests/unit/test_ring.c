/* Unit tests of the frame ring: sizing, push/get, overwrite, window copy, iFrame counters. */
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_ring.h"
#include "tf_sdk2.h"
#include "tf_take.h"

/* A NaN with a payload of its own, so a copy that goes through arithmetic would show. */
static float nan_with(uint32_t payload) {
    uint32_t bits = 0x7fc00000u | (payload & 0x3fffffu);
    float f;
    memcpy(&f, &bits, sizeof(f));
    return f;
}

static uint32_t bits_of(float f) {
    uint32_t b;
    memcpy(&b, &f, sizeof(b));
    return b;
}

/* Row s of a test stream: marker m = (1000 s + m, -s, m + 0.25), with marker 1 missing on
 * every third row (a NaN whose payload is s). */
static void make_row(uint64_t s, uint32_t n_markers, float *xyz) {
    for (uint32_t m = 0; m < n_markers; m++) {
        xyz[3 * m] = (float)(1000.0 * (double)s + m);
        xyz[3 * m + 1] = -(float)s;
        xyz[3 * m + 2] = (float)m + 0.25f;
        if (m == 1 && s % 3 == 0)
            xyz[3 * m] = xyz[3 * m + 1] = xyz[3 * m + 2] = nan_with((uint32_t)s + 1);
    }
}

static void test_capacity_for(void **state) {
    (void)state;
    assert_int_equal(tf_ring_capacity_for(120, 120), 16384);
    assert_int_equal(tf_ring_capacity_for(1, 1), 1);
    assert_int_equal(tf_ring_capacity_for(1, 16), 16);
    assert_int_equal(tf_ring_capacity_for(1, 16.001), 32);
    assert_int_equal(tf_ring_capacity_for(0.01, 1), 1);
    assert_int_equal(tf_ring_capacity_for(0, 120), 0);
    assert_int_equal(tf_ring_capacity_for(-1, 120), 0);
    assert_int_equal(tf_ring_capacity_for(NAN, 120), 0);
    assert_int_equal(tf_ring_capacity_for(INFINITY, 120), 0);
    assert_int_equal(tf_ring_capacity_for(1e9, 120), 0);
}

static void test_new_power_of_two(void **state) {
    (void)state;
    static const uint64_t asks[][2] = {{1, 1}, {2, 2}, {3, 4}, {100, 128}, {14400, 16384},
                                       {16384, 16384}, {16385, 32768}};
    for (size_t i = 0; i < sizeof(asks) / sizeof(asks[0]); i++) {
        tf_ring *r = tf_ring_new(3, asks[i][0]);
        assert_non_null(r);
        assert_int_equal(tf_ring_capacity(r), asks[i][1]);
        assert_int_equal(tf_ring_markers(r), 3);
        assert_int_equal(tf_ring_count(r), 0);
        assert_int_equal(tf_ring_oldest_seq(r), 0);
        assert_int_equal(tf_ring_next_seq(r), 0);
        assert_true(tf_ring_newest_seq(r) == TF_SEQ_NONE);
        tf_ring_free(r);
    }
    assert_null(tf_ring_new(3, 0));
    assert_null(tf_ring_new(TF_MAX_MARKERS + 1, 16));
    assert_null(tf_ring_new(3, TF_RING_MAX_CAPACITY + 1));
    tf_ring *r = tf_ring_new(0, 4); /* a body with no markers still counts frames */
    assert_non_null(r);
    assert_int_equal(tf_ring_push(r, NULL, NULL, 5, 1, NULL), 0);
    assert_int_equal(tf_ring_count(r), 1);
    tf_ring_free(r);
    tf_ring_free(NULL);
}

static void test_push_get(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(3, 16);
    assert_non_null(r);
    tf_ring_row row;
    assert_false(tf_ring_get(r, 0, &row));
    float xyz[9];
    for (uint64_t s = 0; s < 10; s++) {
        make_row(s, 3, xyz);
        uint64_t seq = 99;
        assert_int_equal(tf_ring_push(r, xyz, NULL, (int32_t)(500 + s), 1000 + s, &seq), 0);
        assert_int_equal(seq, s);
    }
    assert_int_equal(tf_ring_count(r), 10);
    assert_int_equal(tf_ring_oldest_seq(r), 0);
    assert_int_equal(tf_ring_newest_seq(r), 9);
    assert_int_equal(tf_ring_next_seq(r), 10);
    for (uint64_t s = 0; s < 10; s++) {
        make_row(s, 3, xyz);
        assert_true(tf_ring_get(r, s, &row));
        assert_memory_equal(row.xyz, xyz, sizeof(xyz));
        assert_int_equal(row.iframe, 500 + s);
        assert_int_equal(row.arrival_ns, 1000 + s);
        /* No flags given: derived from NaN. */
        assert_int_equal(row.flags[0], 0);
        assert_int_equal(row.flags[1], s % 3 == 0 ? TF_MF_MISSING : 0);
        assert_int_equal(row.flags[2], 0);
        const float *p = tf_ring_marker(r, s, 2);
        assert_non_null(p);
        assert_true(p[0] == xyz[6] && p[1] == xyz[7] && p[2] == xyz[8]);
    }
    /* Not pushed yet, and out of range. */
    memset(&row, 0xab, sizeof(row));
    tf_ring_row untouched = row;
    assert_false(tf_ring_get(r, 10, &row));
    assert_false(tf_ring_get(r, TF_SEQ_NONE, &row));
    assert_memory_equal(&row, &untouched, sizeof(row));
    assert_null(tf_ring_marker(r, 10, 0));
    assert_null(tf_ring_marker(r, 0, 3));
    /* Given flags are stored as given, even when they disagree with the values. */
    uint8_t flags[3] = {0x08, 0x00, 0x04};
    make_row(1, 3, xyz);
    assert_int_equal(tf_ring_push(r, xyz, flags, 510, 2000, NULL), 0);
    assert_true(tf_ring_get(r, 10, &row));
    assert_memory_equal(row.flags, flags, 3);
    assert_int_equal(tf_ring_stats(r)->pushed, 11);
    assert_int_equal(tf_ring_stats(r)->overwritten, 0);
    tf_ring_free(r);
}

static void test_overwrite_oldest(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(3, 4);
    assert_non_null(r);
    float xyz[9];
    for (uint64_t s = 0; s < 10; s++) {
        make_row(s, 3, xyz);
        assert_int_equal(tf_ring_push(r, xyz, NULL, (int32_t)s, s, NULL), 0);
        /* The ring holds the last min(s + 1, 4) rows after every push. */
        uint64_t held = s + 1 < 4 ? s + 1 : 4;
        assert_int_equal(tf_ring_count(r), held);
        assert_int_equal(tf_ring_oldest_seq(r), s + 1 - held);
        assert_int_equal(tf_ring_newest_seq(r), s);
    }
    assert_int_equal(tf_ring_stats(r)->overwritten, 6);
    tf_ring_row row;
    for (uint64_t s = 0; s < 6; s++) {
        assert_false(tf_ring_holds(r, s));
        assert_false(tf_ring_get(r, s, &row));
        assert_null(tf_ring_marker(r, s, 0));
    }
    for (uint64_t s = 6; s < 10; s++) {
        make_row(s, 3, xyz);
        assert_true(tf_ring_get(r, s, &row));
        assert_memory_equal(row.xyz, xyz, sizeof(xyz));
        assert_int_equal(row.iframe, s);
    }
    tf_ring_free(r);
}

static void test_window_bit_for_bit(void **state) {
    (void)state;
    static const char *const names[3] = {"LFHD", "RFHD", NULL};
    tf_ring *r = tf_ring_new(3, 8);
    assert_non_null(r);
    assert_int_equal(tf_ring_set_info(r, "Nurse", names, 120), 0);
    float xyz[9];
    for (uint64_t s = 0; s < 13; s++) {
        make_row(s, 3, xyz);
        assert_int_equal(tf_ring_push(r, xyz, NULL, (int32_t)(700 + s), s, NULL), 0);
    }
    /* Rows 5..12 are held in slots 5, 6, 7, 0, 1, ...: the window wraps. */
    tf_take t;
    assert_int_equal(tf_ring_window(r, 6, 12, &t), 0);
    assert_int_equal(t.n_frames, 7);
    assert_int_equal(t.n_markers, 3);
    assert_int_equal(t.first_frame, 706);
    assert_true(t.rate_hz == 120);
    assert_string_equal(t.units, "mm");
    assert_int_equal(t.n_bodies, 1);
    assert_string_equal(t.bodies[0].name, "Nurse");
    assert_int_equal(t.bodies[0].first, 0);
    assert_int_equal(t.bodies[0].count, 3);
    assert_string_equal(t.names[0], "LFHD");
    assert_string_equal(t.names[1], "RFHD");
    assert_null(t.names[2]);
    assert_int_equal(tf_take_find(&t, "Nurse:RFHD"), 1);
    int nans = 0;
    for (uint32_t f = 0; f < t.n_frames; f++) {
        make_row(6 + f, 3, xyz);
        for (uint32_t m = 0; m < 3; m++)
            for (int c = 0; c < 3; c++)
                assert_int_equal(bits_of(tf_take_at(&t, f, m)[c]), bits_of(xyz[3 * m + c]));
        nans += tf_take_missing(&t, f, 1);
    }
    assert_int_equal(nans, 3); /* rows 6, 9 and 12, each NaN with its own payload */
    tf_take_done(&t);

    /* A single row, and the whole ring. */
    assert_int_equal(tf_ring_window(r, 12, 12, &t), 0);
    assert_int_equal(t.n_frames, 1);
    tf_take_done(&t);
    assert_int_equal(tf_ring_window(r, 5, 12, &t), 0);
    assert_int_equal(t.n_frames, 8);
    tf_take_done(&t);

    /* Refusals leave *ret untouched. */
    tf_take sentinel;
    memset(&sentinel, 0x5a, sizeof(sentinel));
    t = sentinel;
    assert_int_equal(tf_ring_window(r, 4, 8, &t), TF_E_NOTFOUND);  /* row 4 overwritten */
    assert_int_equal(tf_ring_window(r, 0, 12, &t), TF_E_NOTFOUND);
    assert_int_equal(tf_ring_window(r, 10, 13, &t), TF_E_NOTFOUND); /* 13 not pushed */
    assert_int_equal(tf_ring_window(r, 9, 8, &t), TF_E_ARG);
    assert_memory_equal(&t, &sentinel, sizeof(t));

    /* Without info the take has one body named "body", NULL names, rate 0. */
    tf_ring *q = tf_ring_new(2, 2);
    assert_non_null(q);
    make_row(0, 2, xyz);
    assert_int_equal(tf_ring_push(q, xyz, NULL, -3, 0, NULL), 0);
    assert_int_equal(tf_ring_window(q, 0, 0, &t), 0);
    assert_string_equal(t.bodies[0].name, "body");
    assert_null(t.names[0]);
    assert_true(t.rate_hz == 0);
    assert_int_equal(t.first_frame, -3);
    tf_take_done(&t);
    tf_ring_free(q);
    tf_ring_free(r);
}

static void test_iframe_gaps_and_repeats(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(1, 16);
    assert_non_null(r);
    static const int32_t iframes[] = {1, 2, 3, 7, 8, 8, 5, 6, 20, 21, 21, 21};
    float xyz[3] = {1, 2, 3};
    for (size_t i = 0; i < sizeof(iframes) / sizeof(iframes[0]); i++) {
        uint64_t seq;
        assert_int_equal(tf_ring_push(r, xyz, NULL, iframes[i], i, &seq), 0);
        assert_int_equal(seq, i); /* seq counts accepted frames whatever the iFrame does */
    }
    const tf_ring_counters *c = tf_ring_stats(r);
    assert_int_equal(c->pushed, 12);
    assert_int_equal(c->iframe_gaps, 2);     /* 3 -> 7 and 6 -> 20 */
    assert_int_equal(c->iframe_skipped, 16); /* 3 + 13 */
    assert_int_equal(c->iframe_repeats, 3);  /* 8, 21, 21 */
    assert_int_equal(c->iframe_backward, 1); /* 8 -> 5 */
    tf_ring_row row;
    assert_true(tf_ring_get(r, 6, &row));
    assert_int_equal(row.iframe, 5);
    tf_ring_free(r);

    /* Extremes of int32 do not overflow the difference. */
    r = tf_ring_new(1, 2);
    assert_non_null(r);
    assert_int_equal(tf_ring_push(r, xyz, NULL, INT32_MIN, 0, NULL), 0);
    assert_int_equal(tf_ring_push(r, xyz, NULL, INT32_MAX, 0, NULL), 0);
    assert_int_equal(tf_ring_stats(r)->iframe_gaps, 1);
    assert_int_equal(tf_ring_stats(r)->iframe_skipped, UINT64_C(4294967294));
    assert_int_equal(tf_ring_push(r, xyz, NULL, INT32_MIN, 0, NULL), 0);
    assert_int_equal(tf_ring_stats(r)->iframe_backward, 1);
    tf_ring_free(r);
}

static void test_push_from_frame(void **state) {
    (void)state;
    tf_frame *f = tf_frame_new();
    assert_non_null(f);
    f->n_bodies = 2;
    assert_int_equal(tf_body_frame_reserve(&f->bodies[0], 2, 0, 0), 0);
    assert_int_equal(tf_body_frame_reserve(&f->bodies[1], 3, 0, 0), 0);
    f->bodies[0].n_markers = 2;
    f->bodies[1].n_markers = 3;
    make_row(3, 3, f->bodies[1].xyz); /* marker 1 missing on row 3 */
    f->bodies[1].flags[0] = 0x08;
    f->bodies[1].flags[1] = TF_MF_MISSING;
    f->bodies[1].flags[2] = 0;
    f->iframe = 4242;
    tf_ring *r = tf_ring_new(3, 8);
    assert_non_null(r);
    uint64_t seq = 77;
    assert_int_equal(tf_ring_push_frame(r, f, 0, 1, &seq), TF_E_ARG); /* 2 markers, not 3 */
    assert_int_equal(tf_ring_push_frame(r, f, 2, 1, &seq), TF_E_ARG); /* no such body */
    assert_int_equal(seq, 77);
    assert_int_equal(tf_ring_count(r), 0);
    assert_int_equal(tf_ring_push_frame(r, f, 1, 5, &seq), 0); /* no tag 102: flags derived */
    f->tags |= TF_HAS_FLAGS;
    assert_int_equal(tf_ring_push_frame(r, f, 1, 6, &seq), 0);
    assert_int_equal(seq, 1);
    tf_ring_row row;
    assert_true(tf_ring_get(r, 0, &row));
    assert_int_equal(row.iframe, 4242);
    assert_int_equal(row.flags[0], 0);
    assert_int_equal(row.flags[1], TF_MF_MISSING);
    assert_memory_equal(row.xyz, f->bodies[1].xyz, 9 * sizeof(float));
    assert_true(tf_ring_get(r, 1, &row));
    assert_int_equal(row.flags[0], 0x08);
    assert_int_equal(row.arrival_ns, 6);
    assert_int_equal(tf_ring_push_body(r, &f->bodies[0], false, 1, 1, NULL), TF_E_ARG);
    tf_ring_free(r);
    tf_frame_free(f);
}

static void test_write_marker(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(3, 4);
    assert_non_null(r);
    float xyz[9];
    for (uint64_t s = 0; s < 6; s++) {
        make_row(s, 3, xyz);
        assert_int_equal(tf_ring_push(r, xyz, NULL, (int32_t)s, s, NULL), 0);
    }
    /* Rows 2..5 held; marker 1 was missing on row 3. Write rows 1..3: row 1 is gone. */
    float fill[9] = {1, 2, 3, 4, 5, 6, 7, 8, 9};
    assert_int_equal(tf_ring_write_marker(r, 1, 1, 3, fill, TF_MF_SOLO), 2);
    tf_ring_row row;
    assert_true(tf_ring_get(r, 3, &row));
    assert_true(row.xyz[3] == 7 && row.xyz[4] == 8 && row.xyz[5] == 9);
    assert_int_equal(row.flags[1], TF_MF_SOLO); /* MISSING cleared */
    assert_true(row.xyz[0] == 3000); /* other markers untouched */
    assert_true(tf_ring_get(r, 2, &row));
    assert_true(row.xyz[3] == 4);
    assert_int_equal(tf_ring_write_marker(r, 1, 5, 2, fill, 0), TF_E_NOTFOUND);
    assert_int_equal(tf_ring_write_marker(r, 3, 2, 1, fill, 0), TF_E_ARG);
    assert_int_equal(tf_ring_write_marker(r, 0, 6, 0, NULL, 0), 0);
    tf_ring_free(r);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_capacity_for),
        cmocka_unit_test(test_new_power_of_two),
        cmocka_unit_test(test_push_get),
        cmocka_unit_test(test_overwrite_oldest),
        cmocka_unit_test(test_window_bit_for_bit),
        cmocka_unit_test(test_iframe_gaps_and_repeats),
        cmocka_unit_test(test_push_from_frame),
        cmocka_unit_test(test_write_marker),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
