/* Unit tests of the release scheduler: due rules, reasons, seq order, deadline, counters. */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <string.h>

#include "tf_error.h"
#include "tf_release.h"

#define MS UINT64_C(1000000)
#define SEC UINT64_C(1000000000)

/* Items are pointers into this array, so a wrong or reordered item shows. */
static int payload[64];

/* pushed == held + every released reason, and held never above the most held at once. */
static void check_counters(const tf_release *r) {
    const tf_release_counters *c = tf_release_stats(r);
    assert_non_null(c);
    uint64_t sum = tf_release_held(r);
    for (int i = 0; i < TF_RELEASE_N_REASONS; i++)
        sum += c->released[i];
    assert_int_equal(c->pushed, sum);
    assert_true(tf_release_held(r) <= c->held_max);
}

/* Pushes seqs from .. from + n - 1, arriving `step` ns apart from t0, item &payload[seq % 64]. */
static void push_run(tf_release *r, uint64_t from, uint64_t n, uint64_t t0, uint64_t step) {
    for (uint64_t i = 0; i < n; i++) {
        uint64_t s = from + i;
        assert_int_equal(tf_release_push(r, s, t0 + i * step, &payload[s % 64]), 0);
    }
    check_counters(r);
}

/* Expects next() to pop seq with reason, arrival and its item. */
static void expect_next(tf_release *r, uint64_t hold_from, uint64_t now, uint64_t seq,
                        tf_release_reason reason) {
    tf_release_item it;
    memset(&it, 0xa5, sizeof(it));
    assert_true(tf_release_next(r, hold_from, now, &it));
    assert_int_equal(it.seq, seq);
    assert_int_equal(it.reason, reason);
    assert_ptr_equal(it.item, &payload[seq % 64]);
    check_counters(r);
}

/* Expects next() to keep the head, leaving ret untouched. */
static void expect_wait(tf_release *r, uint64_t hold_from, uint64_t now) {
    tf_release_item it, before;
    memset(&it, 0x5a, sizeof(it));
    before = it;
    size_t held = tf_release_held(r);
    assert_false(tf_release_next(r, hold_from, now, &it));
    assert_memory_equal(&it, &before, sizeof(it));
    assert_int_equal(tf_release_held(r), held);
    check_counters(r);
}

static void test_reason_names(void **state) {
    (void)state;
    assert_string_equal(tf_release_reason_name(TF_RELEASE_FINAL), "final");
    assert_string_equal(tf_release_reason_name(TF_RELEASE_BUDGET), "budget");
    assert_string_equal(tf_release_reason_name(TF_RELEASE_FULL), "full");
    assert_string_equal(tf_release_reason_name(TF_RELEASE_FLUSH), "flush");
    assert_null(tf_release_reason_name(TF_RELEASE_N_REASONS));
    assert_null(tf_release_reason_name((tf_release_reason)-1));
    assert_int_equal(TF_RELEASE_N_REASONS, 4);
}

static void test_new_bad_capacity_and_free_null(void **state) {
    (void)state;
    assert_null(tf_release_new(0, SEC));
    assert_null(tf_release_new(((size_t)1 << 26) + 1, SEC));
    assert_null(tf_release_new(SIZE_MAX, SEC));
    tf_release *r = tf_release_new(1, 7);
    assert_non_null(r);
    assert_int_equal(tf_release_budget(r), 7);
    tf_release_free(r);
    tf_release_free(NULL);
}

static void test_empty(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, SEC);
    assert_non_null(r);
    assert_int_equal(tf_release_held(r), 0);
    assert_int_equal(tf_release_head(r), TF_RELEASE_NONE);
    assert_int_equal(tf_release_next_seq(r), TF_RELEASE_NONE);
    assert_int_equal(tf_release_deadline(r), UINT64_MAX);
    assert_false(tf_release_was_released(r, 0));
    assert_false(tf_release_was_released(r, UINT64_MAX - 1));
    expect_wait(r, TF_RELEASE_NONE, UINT64_MAX);
    tf_release_item it;
    memset(&it, 0x33, sizeof(it));
    tf_release_item before = it;
    assert_false(tf_release_flush(r, 0, &it));
    assert_memory_equal(&it, &before, sizeof(it));
    const tf_release_counters *c = tf_release_stats(r);
    assert_int_equal(c->pushed, 0);
    assert_int_equal(c->held_max, 0);
    assert_int_equal(c->wait_max_ns, 0);
    tf_release_free(r);
}

/* With every span final, everything held leaves at once, in push order, reason FINAL, with
 * its arrival and item unchanged. */
static void test_none_releases_all_in_order(void **state) {
    (void)state;
    tf_release *r = tf_release_new(16, 3 * SEC);
    push_run(r, 100, 10, 5 * SEC, 8 * MS);
    assert_int_equal(tf_release_held(r), 10);
    assert_int_equal(tf_release_head(r), 100);
    assert_int_equal(tf_release_next_seq(r), 110);
    for (uint64_t s = 100; s < 110; s++) {
        tf_release_item it;
        assert_true(tf_release_next(r, TF_RELEASE_NONE, 5 * SEC, &it));
        assert_int_equal(it.seq, s);
        assert_int_equal(it.arrival_ns, 5 * SEC + (s - 100) * 8 * MS);
        assert_ptr_equal(it.item, &payload[s % 64]);
        assert_int_equal(it.reason, TF_RELEASE_FINAL);
        check_counters(r);
    }
    expect_wait(r, TF_RELEASE_NONE, 5 * SEC);
    assert_int_equal(tf_release_stats(r)->released[TF_RELEASE_FINAL], 10);
    assert_int_equal(tf_release_head(r), TF_RELEASE_NONE);
    tf_release_free(r);
}

/* hold_from in the middle: frames before it leave, the one at it waits, and so do the later
 * ones although no span covers them (frames leave in order). */
static void test_hold_from_middle_stops_there(void **state) {
    (void)state;
    tf_release *r = tf_release_new(16, 3 * SEC);
    push_run(r, 0, 10, 0, 8 * MS);
    for (uint64_t s = 0; s < 4; s++)
        expect_next(r, 4, 100 * MS, s, TF_RELEASE_FINAL);
    expect_wait(r, 4, 100 * MS);
    assert_int_equal(tf_release_head(r), 4);
    assert_int_equal(tf_release_held(r), 6);
    /* hold_from exactly at the head keeps it: the rule is seq < hold_from. */
    expect_wait(r, 4, 100 * MS);
    /* The span over 4 becomes final; the one left starts at 7. */
    expect_next(r, 7, 100 * MS, 4, TF_RELEASE_FINAL);
    expect_next(r, 7, 100 * MS, 5, TF_RELEASE_FINAL);
    expect_next(r, 7, 100 * MS, 6, TF_RELEASE_FINAL);
    expect_wait(r, 7, 100 * MS);
    tf_release_free(r);
}

static void test_budget_boundary(void **state) {
    (void)state;
    tf_release *r = tf_release_new(16, 1000);
    push_run(r, 0, 2, 100, 10);
    /* One ns short of the budget: not due; exactly the budget: due. */
    expect_wait(r, 0, 1099);
    expect_next(r, 0, 1100, 0, TF_RELEASE_BUDGET);
    /* The next head arrived at 110: due at 1110, not at 1109. */
    expect_wait(r, 0, 1109);
    expect_next(r, 0, 1110, 1, TF_RELEASE_BUDGET);
    assert_int_equal(tf_release_stats(r)->released[TF_RELEASE_BUDGET], 2);
    assert_int_equal(tf_release_stats(r)->wait_max_ns, 1000);
    tf_release_free(r);
}

/* A zero budget lets every frame go as soon as it is offered. */
static void test_zero_budget(void **state) {
    (void)state;
    tf_release *r = tf_release_new(4, 0);
    push_run(r, 0, 2, 50, 1);
    expect_next(r, 0, 50, 0, TF_RELEASE_BUDGET);
    expect_next(r, 0, 51, 1, TF_RELEASE_BUDGET);
    tf_release_free(r);
}

/* The reasons are checked FINAL, BUDGET, FULL: the first that holds names the release. */
static void test_reason_order(void **state) {
    (void)state;
    tf_release *r = tf_release_new(3, 1000);
    push_run(r, 0, 3, 0, 0);
    /* Full, over budget and final all at once: FINAL. */
    expect_next(r, 1, 5000, 0, TF_RELEASE_FINAL);
    push_run(r, 3, 1, 0, 0);
    /* Full and over budget, not final: BUDGET. */
    expect_next(r, 1, 5000, 1, TF_RELEASE_BUDGET);
    push_run(r, 4, 1, 4000, 0);
    /* Full only (head 2 arrived at 0, now 999): FULL. */
    expect_next(r, 1, 999, 2, TF_RELEASE_FULL);
    /* No longer full, not final, not over budget: waits. */
    expect_wait(r, 1, 999);
    const tf_release_counters *c = tf_release_stats(r);
    assert_int_equal(c->released[TF_RELEASE_FINAL], 1);
    assert_int_equal(c->released[TF_RELEASE_BUDGET], 1);
    assert_int_equal(c->released[TF_RELEASE_FULL], 1);
    assert_int_equal(c->released[TF_RELEASE_FLUSH], 0);
    tf_release_free(r);
}

static void test_full_refused_then_full_release(void **state) {
    (void)state;
    tf_release *r = tf_release_new(3, SEC);
    push_run(r, 10, 3, 0, 1);
    assert_int_equal(tf_release_push(r, 13, 3, &payload[13]), TF_E_FULL);
    /* Nothing changed by the refusal. */
    assert_int_equal(tf_release_held(r), 3);
    assert_int_equal(tf_release_next_seq(r), 13);
    assert_int_equal(tf_release_stats(r)->pushed, 3);
    assert_int_equal(tf_release_head(r), 10);
    /* A full scheduler's head is always due. */
    expect_next(r, 0, 0, 10, TF_RELEASE_FULL);
    expect_wait(r, 0, 0);
    assert_int_equal(tf_release_push(r, 13, 3, &payload[13]), 0);
    expect_next(r, 0, 0, 11, TF_RELEASE_FULL);
    assert_int_equal(tf_release_stats(r)->held_max, 3);
    tf_release_free(r);
}

/* A new budget applies at once to the frames already held, and moves the deadline. */
static void test_set_budget_applies_to_held(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, 10 * SEC);
    push_run(r, 0, 2, 0, SEC);
    assert_int_equal(tf_release_deadline(r), 10 * SEC);
    expect_wait(r, 0, 2 * SEC);
    tf_release_set_budget(r, SEC);
    assert_int_equal(tf_release_budget(r), SEC);
    assert_int_equal(tf_release_deadline(r), SEC);
    expect_next(r, 0, 2 * SEC, 0, TF_RELEASE_BUDGET);
    expect_next(r, 0, 2 * SEC, 1, TF_RELEASE_BUDGET);
    /* Raising it again holds a new frame longer. */
    tf_release_set_budget(r, 5 * SEC);
    push_run(r, 2, 1, 3 * SEC, 0);
    expect_wait(r, 0, 7 * SEC);
    expect_next(r, 0, 8 * SEC, 2, TF_RELEASE_BUDGET);
    tf_release_free(r);
}

static void test_deadline(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, 3 * SEC);
    assert_int_equal(tf_release_deadline(r), UINT64_MAX);
    push_run(r, 0, 3, SEC, 10 * MS);
    assert_int_equal(tf_release_deadline(r), 4 * SEC);
    expect_next(r, 1, 0, 0, TF_RELEASE_FINAL);
    assert_int_equal(tf_release_deadline(r), 4 * SEC + 10 * MS);
    expect_next(r, TF_RELEASE_NONE, 0, 1, TF_RELEASE_FINAL);
    expect_next(r, TF_RELEASE_NONE, 0, 2, TF_RELEASE_FINAL);
    assert_int_equal(tf_release_deadline(r), UINT64_MAX);

    /* arrival + budget past UINT64_MAX saturates, and such a head is never due by budget. */
    push_run(r, 3, 1, UINT64_MAX - 5, 0);
    assert_int_equal(tf_release_deadline(r), UINT64_MAX);
    expect_wait(r, 0, UINT64_MAX);
    expect_next(r, TF_RELEASE_NONE, UINT64_MAX, 3, TF_RELEASE_FINAL);
    tf_release_set_budget(r, UINT64_MAX);
    push_run(r, 4, 1, 0, 0);
    assert_int_equal(tf_release_deadline(r), UINT64_MAX);
    expect_next(r, 0, UINT64_MAX, 4, TF_RELEASE_BUDGET);
    tf_release_set_budget(r, 5);
    push_run(r, 5, 1, UINT64_MAX - 5, 0);
    assert_int_equal(tf_release_deadline(r), UINT64_MAX);
    expect_next(r, 0, UINT64_MAX, 5, TF_RELEASE_BUDGET);
    tf_release_free(r);
}

/* A clock that steps back (now before the head's arrival) is no wait, not a huge one. */
static void test_now_before_arrival(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, 10);
    push_run(r, 0, 1, 1000, 0);
    expect_wait(r, 0, 500);
    expect_next(r, 1, 500, 0, TF_RELEASE_FINAL);
    assert_int_equal(tf_release_stats(r)->wait_max_ns, 0);
    tf_release_free(r);
}

static void test_seq_order_refused(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, SEC);
    /* TF_RELEASE_NONE is no frame's seq. */
    assert_int_equal(tf_release_push(r, TF_RELEASE_NONE, 0, NULL), TF_E_ARG);
    assert_int_equal(tf_release_next_seq(r), TF_RELEASE_NONE);
    assert_int_equal(tf_release_stats(r)->pushed, 0);
    push_run(r, 5, 2, 0, 1);
    uint64_t bad[] = {8, 6, 5, 4, 0, 100, TF_RELEASE_NONE};
    for (size_t i = 0; i < sizeof(bad) / sizeof(bad[0]); i++) {
        assert_int_equal(tf_release_push(r, bad[i], 9, &payload[0]), TF_E_ARG);
        assert_int_equal(tf_release_held(r), 2);
        assert_int_equal(tf_release_head(r), 5);
        assert_int_equal(tf_release_next_seq(r), 7);
        assert_int_equal(tf_release_stats(r)->pushed, 2);
        assert_int_equal(tf_release_deadline(r), SEC);
    }
    push_run(r, 7, 1, 2, 0);
    expect_next(r, TF_RELEASE_NONE, 0, 5, TF_RELEASE_FINAL);
    expect_next(r, TF_RELEASE_NONE, 0, 6, TF_RELEASE_FINAL);
    expect_next(r, TF_RELEASE_NONE, 0, 7, TF_RELEASE_FINAL);
    /* Empty again, the order still holds: only 8 may come next. */
    assert_int_equal(tf_release_push(r, 7, 9, NULL), TF_E_ARG);
    assert_int_equal(tf_release_push(r, 0, 9, NULL), TF_E_ARG);
    assert_int_equal(tf_release_next_seq(r), 8);
    push_run(r, 8, 1, 9, 0);
    tf_release_free(r);
}

static void test_flush(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, SEC);
    push_run(r, 20, 5, 0, MS);
    for (uint64_t s = 20; s < 25; s++) {
        tf_release_item it;
        assert_true(tf_release_flush(r, 10 * MS, &it));
        assert_int_equal(it.seq, s);
        assert_int_equal(it.reason, TF_RELEASE_FLUSH);
        assert_ptr_equal(it.item, &payload[s % 64]);
        assert_int_equal(it.arrival_ns, (s - 20) * MS);
        check_counters(r);
    }
    tf_release_item it;
    assert_false(tf_release_flush(r, 10 * MS, &it));
    assert_int_equal(tf_release_held(r), 0);
    assert_int_equal(tf_release_stats(r)->released[TF_RELEASE_FLUSH], 5);
    assert_int_equal(tf_release_stats(r)->wait_max_ns, 10 * MS);
    /* A flush keeps the seq order: without a reset the stream goes on at 25. */
    assert_int_equal(tf_release_next_seq(r), 25);
    assert_int_equal(tf_release_push(r, 0, 0, NULL), TF_E_ARG);
    push_run(r, 25, 1, 0, 0);
    tf_release_free(r);
}

static void test_reset(void **state) {
    (void)state;
    tf_release *r = tf_release_new(4, SEC);
    push_run(r, 50, 3, 0, 1);
    /* Refused while frames are held, with nothing changed. */
    assert_int_equal(tf_release_reset(r), TF_E_ARG);
    assert_int_equal(tf_release_held(r), 3);
    assert_int_equal(tf_release_next_seq(r), 53);
    assert_int_equal(tf_release_push(r, 0, 0, NULL), TF_E_ARG);
    tf_release_item it;
    while (tf_release_flush(r, 0, &it))
        ;
    assert_int_equal(tf_release_reset(r), 0);
    assert_int_equal(tf_release_next_seq(r), TF_RELEASE_NONE);
    assert_int_equal(tf_release_head(r), TF_RELEASE_NONE);
    /* The old seqs belong to the old order: not reported as released in the new one. */
    assert_false(tf_release_was_released(r, 51));
    /* The counters go on across a reset. */
    assert_int_equal(tf_release_stats(r)->pushed, 3);
    assert_int_equal(tf_release_stats(r)->released[TF_RELEASE_FLUSH], 3);
    /* The next push may start anywhere, also below the old seqs; then the order holds. */
    push_run(r, 0, 4, 0, 1);
    assert_int_equal(tf_release_push(r, 4, 0, NULL), TF_E_FULL);
    expect_next(r, TF_RELEASE_NONE, 0, 0, TF_RELEASE_FINAL);
    assert_int_equal(tf_release_push(r, 5, 0, NULL), TF_E_ARG);
    push_run(r, 4, 1, 0, 0);
    assert_int_equal(tf_release_stats(r)->pushed, 8);
    assert_int_equal(tf_release_stats(r)->held_max, 4);
    /* Twice in a row on an empty scheduler is fine. */
    while (tf_release_flush(r, 0, &it))
        ;
    assert_int_equal(tf_release_reset(r), 0);
    assert_int_equal(tf_release_reset(r), 0);
    push_run(r, 1000, 1, 0, 0);
    tf_release_free(r);
}

static void test_was_released(void **state) {
    (void)state;
    tf_release *r = tf_release_new(8, SEC);
    push_run(r, 10, 5, 0, 1);
    for (uint64_t s = 10; s < 16; s++)
        assert_false(tf_release_was_released(r, s));
    expect_next(r, 12, 0, 10, TF_RELEASE_FINAL);
    expect_next(r, 12, 0, 11, TF_RELEASE_FINAL);
    assert_true(tf_release_was_released(r, 10));
    assert_true(tf_release_was_released(r, 11));
    assert_false(tf_release_was_released(r, 12));
    assert_false(tf_release_was_released(r, 14));
    assert_false(tf_release_was_released(r, 15)); /* not pushed yet */
    assert_false(tf_release_was_released(r, UINT64_MAX));
    while (tf_release_next(r, TF_RELEASE_NONE, 0, &(tf_release_item){0}))
        ;
    assert_true(tf_release_was_released(r, 14));
    assert_false(tf_release_was_released(r, 15));
    push_run(r, 15, 1, 0, 0);
    assert_true(tf_release_was_released(r, 14));
    assert_false(tf_release_was_released(r, 15));
    tf_release_free(r);
}

/* Items come back unchanged and in order across many wraps of a small ring, and the counters
 * add up after every call. */
static void test_wrap_items_and_counters(void **state) {
    (void)state;
    tf_release *r = tf_release_new(5, 100);
    uint64_t next_push = 0, next_out = 0, now = 0, arrival[256];
    uint64_t by_reason[TF_RELEASE_N_REASONS] = {0};
    for (int round = 0; round < 40; round++) {
        /* Fill to capacity, then let out 1..5 by varying reasons. */
        while (tf_release_held(r) < 5) {
            assert_int_equal(tf_release_push(r, next_push, now, &payload[next_push % 64]), 0);
            arrival[next_push] = now;
            next_push++;
            now += round % 3 == 0 ? 30 : 5;
        }
        assert_int_equal(tf_release_push(r, next_push, now, NULL), TF_E_FULL);
        int n_out = 1 + round % 5;
        for (int k = 0; k < n_out; k++) {
            tf_release_item it;
            tf_release_reason want;
            if (round % 4 == 3) {
                assert_true(tf_release_flush(r, now, &it));
                want = TF_RELEASE_FLUSH;
            } else {
                uint64_t hold = round % 4 == 0 ? next_out + 1 : 0;
                bool over = now - arrival[next_out] >= 100;
                want = hold > next_out ? TF_RELEASE_FINAL
                       : over          ? TF_RELEASE_BUDGET
                       : tf_release_held(r) == 5 ? TF_RELEASE_FULL
                                                 : TF_RELEASE_N_REASONS;
                if (want == TF_RELEASE_N_REASONS) {
                    expect_wait(r, hold, now);
                    break;
                }
                assert_true(tf_release_next(r, hold, now, &it));
            }
            assert_int_equal(it.seq, next_out);
            assert_int_equal(it.arrival_ns, arrival[next_out]);
            assert_ptr_equal(it.item, &payload[next_out % 64]);
            assert_int_equal(it.reason, want);
            by_reason[want]++;
            next_out++;
            check_counters(r);
        }
    }
    const tf_release_counters *c = tf_release_stats(r);
    for (int i = 0; i < TF_RELEASE_N_REASONS; i++)
        assert_int_equal(c->released[i], by_reason[i]);
    assert_true(by_reason[TF_RELEASE_FINAL] > 0 && by_reason[TF_RELEASE_BUDGET] > 0);
    assert_true(by_reason[TF_RELEASE_FULL] > 0 && by_reason[TF_RELEASE_FLUSH] > 0);
    assert_int_equal(c->pushed, next_push);
    assert_int_equal(c->held_max, 5);
    assert_int_equal(tf_release_held(r), next_push - next_out);
    tf_release_free(r);
}

/* held_max is the most held at once and wait_max_ns the longest wait of a released frame. */
static void test_held_max_wait_max(void **state) {
    (void)state;
    tf_release *r = tf_release_new(10, SEC);
    push_run(r, 0, 3, 0, 100);
    expect_next(r, TF_RELEASE_NONE, 700, 0, TF_RELEASE_FINAL); /* waited 700 */
    expect_next(r, TF_RELEASE_NONE, 150, 1, TF_RELEASE_FINAL); /* waited 50 */
    push_run(r, 3, 1, 1000, 0);
    assert_int_equal(tf_release_stats(r)->held_max, 3);
    assert_int_equal(tf_release_stats(r)->wait_max_ns, 700);
    push_run(r, 4, 3, 1000, 0);
    assert_int_equal(tf_release_stats(r)->held_max, 5);
    tf_release_item it;
    assert_true(tf_release_flush(r, 2000, &it)); /* seq 2, arrived 200: waited 1800 */
    assert_int_equal(it.seq, 2);
    assert_int_equal(tf_release_stats(r)->wait_max_ns, 1800);
    tf_release_free(r);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_reason_names),
        cmocka_unit_test(test_new_bad_capacity_and_free_null),
        cmocka_unit_test(test_empty),
        cmocka_unit_test(test_none_releases_all_in_order),
        cmocka_unit_test(test_hold_from_middle_stops_there),
        cmocka_unit_test(test_budget_boundary),
        cmocka_unit_test(test_zero_budget),
        cmocka_unit_test(test_reason_order),
        cmocka_unit_test(test_full_refused_then_full_release),
        cmocka_unit_test(test_set_budget_applies_to_held),
        cmocka_unit_test(test_deadline),
        cmocka_unit_test(test_now_before_arrival),
        cmocka_unit_test(test_seq_order_refused),
        cmocka_unit_test(test_flush),
        cmocka_unit_test(test_reset),
        cmocka_unit_test(test_was_released),
        cmocka_unit_test(test_wrap_items_and_counters),
        cmocka_unit_test(test_held_max_wait_max),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
