/* Unit tests of the span detector: the state machine, leading/trailing/overwritten spans, the
 * queue, counters and histogram, the fill context, and replays of real takes. */
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>

#include "tf_testfiles.h"
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_fill.h"
#include "tf_ring.h"
#include "tf_spans.h"
#include "tf_take.h"

/* ---- helpers ---- */

/* Pushes one row where marker m is missing when pattern[m] is 'x' (visible otherwise) and
 * feeds it to the detector. Returns the seq. */
static uint64_t step(tf_ring *r, tf_spans *sp, const char *pattern, int32_t iframe,
                     uint64_t now_ns) {
    uint32_t n = tf_ring_markers(r);
    float xyz[3 * 8];
    assert_true(n <= 8);
    for (uint32_t m = 0; m < n; m++) {
        float v = pattern[m] == 'x' ? NAN : (float)m + 1;
        xyz[3 * m] = xyz[3 * m + 1] = xyz[3 * m + 2] = v;
    }
    uint64_t seq;
    assert_int_equal(tf_ring_push(r, xyz, NULL, iframe, now_ns, &seq), 0);
    assert_int_equal(tf_spans_update(sp, r, seq, now_ns), 0);
    return seq;
}

/* Plays a one-marker timeline ("..xxx.." = visible, visible, missing x3, ...). */
static void play(tf_ring *r, tf_spans *sp, const char *timeline) {
    for (size_t i = 0; timeline[i]; i++) {
        char p[2] = {timeline[i], 0};
        step(r, sp, p, (int32_t)tf_ring_next_seq(r), 1000 * tf_ring_next_seq(r));
    }
}

/* The counter identities tf_spans.h promises. */
static void check_counters(const tf_spans *sp) {
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(c->opened, tf_spans_open_count(sp) + c->closed + c->overwritten + c->trailing);
    uint64_t h = 0;
    for (int b = 0; b < TF_SPAN_N_BINS; b++)
        h += c->hist[b];
    assert_int_equal(h, c->closed);
    assert_int_equal(c->queued + c->overflow, c->closed + c->overwritten + c->trailing);
    assert_int_equal(c->released[TF_SPAN_R_OVERWRITTEN], c->overwritten);
    assert_int_equal(c->released[TF_SPAN_R_TRAILING], c->trailing);
    assert_int_equal(c->released[TF_SPAN_R_NONE], 0);
}

typedef struct span_list {
    tf_span *v;
    size_t n, cap;
} span_list;

static void drain(tf_spans *sp, span_list *l) {
    tf_span s;
    while (tf_spans_take(sp, &s)) {
        if (l->n == l->cap) {
            l->cap = l->cap ? 2 * l->cap : 64;
            l->v = realloc(l->v, l->cap * sizeof(*l->v));
            assert_non_null(l->v);
        }
        l->v[l->n++] = s;
    }
}

/* ---- names and bins ---- */

static void test_names_and_bins(void **state) {
    (void)state;
    assert_string_equal(tf_span_state_name(TF_SPAN_OPEN), "open");
    assert_string_equal(tf_span_state_name(TF_SPAN_CLOSED), "closed");
    assert_string_equal(tf_span_state_name(TF_SPAN_FILLED), "filled");
    assert_string_equal(tf_span_state_name(TF_SPAN_RELEASED_UNFILLED), "released_unfilled");
    assert_null(tf_span_state_name(TF_SPAN_N_STATES));
    assert_string_equal(tf_span_reason_name(TF_SPAN_R_OVERWRITTEN), "overwritten");
    assert_string_equal(tf_span_reason_name(TF_SPAN_R_LEADING), "leading");
    assert_string_equal(tf_span_reason_name(TF_SPAN_R_NO_SOLO), "no_solo");
    assert_null(tf_span_reason_name(TF_SPAN_N_REASONS));
    assert_int_equal(TF_SPAN_N_BINS, 7);
    static const struct {
        uint32_t len;
        const char *bin;
    } cases[] = {{1, "1"},         {2, "2-12"},      {12, "2-12"},       {13, "13-60"},
                 {60, "13-60"},    {61, "61-120"},   {120, "61-120"},    {121, "121-600"},
                 {600, "121-600"}, {601, "601-2400"}, {2400, "601-2400"}, {2401, ">2400"},
                 {UINT32_MAX, ">2400"}};
    for (size_t i = 0; i < sizeof(cases) / sizeof(cases[0]); i++)
        assert_string_equal(tf_span_bin_name(tf_span_bin_of(cases[i].len)), cases[i].bin);
    assert_null(tf_span_bin_name(TF_SPAN_N_BINS));
}

/* ---- the state machine ---- */

static void test_open_and_close(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(1, 64);
    tf_spans *sp = tf_spans_new(1, 8);
    assert_non_null(r);
    assert_non_null(sp);
    play(r, sp, "..xx"); /* rows 0-1 visible, 2-3 missing */
    assert_int_equal(tf_spans_open_count(sp), 1);
    const tf_span *o = tf_spans_open_at(sp, 0);
    assert_non_null(o);
    assert_int_equal(o->state, TF_SPAN_OPEN);
    assert_int_equal(o->t1, 2);
    assert_int_equal(o->t2, 3);
    assert_int_equal(o->length, 2);
    assert_false(o->leading);
    assert_int_equal(o->open_ns, 2000);
    assert_int_equal(tf_spans_oldest_open_t1(sp), 2);
    assert_int_equal(tf_spans_pending(sp), 0);
    play(r, sp, "x.."); /* row 4 missing, 5 back */
    assert_int_equal(tf_spans_open_count(sp), 0);
    assert_null(tf_spans_open_at(sp, 0));
    assert_true(tf_spans_oldest_open_t1(sp) == TF_SEQ_NONE);
    assert_int_equal(tf_spans_pending(sp), 1);
    const tf_span *p = tf_spans_pending_at(sp, 0);
    assert_non_null(p);
    assert_null(tf_spans_pending_at(sp, 1));
    assert_int_equal(p->state, TF_SPAN_CLOSED);
    assert_int_equal(p->reason, TF_SPAN_R_NONE);
    assert_int_equal(p->marker, 0);
    assert_int_equal(p->t1, 2);
    assert_int_equal(p->t2, 4);
    assert_int_equal(p->iframe1, 2);
    assert_int_equal(p->iframe2, 4);
    assert_int_equal(p->length, 3);
    assert_int_equal(p->open_ns, 2000);
    assert_int_equal(p->close_ns, 5000);
    assert_int_equal(p->final_ns, 0);
    assert_int_equal(p->id, 1);
    tf_span s;
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.t1, 2);
    assert_false(tf_spans_take(sp, &s));
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(c->rows, 7);
    assert_int_equal(c->missing, 3);
    assert_int_equal(c->opened, 1);
    assert_int_equal(c->closed, 1);
    assert_int_equal(c->hist[TF_SPAN_BIN_2_12], 1);

    /* The daemon makes it final. */
    assert_int_equal(tf_spans_set_filled(sp, &s, 9000), 0);
    assert_int_equal(s.state, TF_SPAN_FILLED);
    assert_int_equal(s.final_ns, 9000);
    assert_int_equal(tf_spans_set_filled(sp, &s, 9000), TF_E_ARG);
    assert_int_equal(tf_spans_release(sp, &s, TF_SPAN_R_JOB_FAILED, 9000), TF_E_ARG);
    assert_int_equal(c->filled, 1);
    check_counters(sp);
    tf_spans_free(sp);
    tf_ring_free(r);
}

static void test_release_by_daemon(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(1, 64);
    tf_spans *sp = tf_spans_new(1, 8);
    play(r, sp, ".x..xx.");
    tf_span a, b;
    assert_true(tf_spans_take(sp, &a));
    assert_true(tf_spans_take(sp, &b));
    assert_int_equal(b.id, 2);
    assert_int_equal(tf_spans_release(sp, &a, TF_SPAN_R_NONE, 1), TF_E_ARG);
    assert_int_equal(tf_spans_release(sp, &a, TF_SPAN_N_REASONS, 1), TF_E_ARG);
    assert_int_equal(a.state, TF_SPAN_CLOSED);
    assert_int_equal(tf_spans_release(sp, &a, TF_SPAN_R_NO_SOLO, 77), 0);
    assert_int_equal(a.state, TF_SPAN_RELEASED_UNFILLED);
    assert_int_equal(a.reason, TF_SPAN_R_NO_SOLO);
    assert_int_equal(a.final_ns, 77);
    assert_int_equal(tf_spans_release(sp, &b, TF_SPAN_R_TOO_LONG, 78), 0);
    assert_int_equal(tf_spans_stats(sp)->released[TF_SPAN_R_NO_SOLO], 1);
    assert_int_equal(tf_spans_stats(sp)->released[TF_SPAN_R_TOO_LONG], 1);
    check_counters(sp);
    tf_spans_free(sp);
    tf_ring_free(r);
}

static void test_leading_span(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(2, 64);
    tf_spans *sp = tf_spans_new(2, 8);
    /* Marker 0 missing from the very first row; marker 1 opens an ordinary span later. */
    step(r, sp, "x.", 10, 1);
    step(r, sp, "x.", 11, 2);
    assert_true(tf_spans_open_at(sp, 0)->leading);
    step(r, sp, ".x", 12, 3);
    step(r, sp, "..", 13, 4);
    tf_span s;
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.marker, 0);
    assert_true(s.leading);
    assert_int_equal(s.t1, 0);
    assert_int_equal(s.t2, 1);
    assert_int_equal(s.state, TF_SPAN_RELEASED_UNFILLED);
    assert_int_equal(s.reason, TF_SPAN_R_LEADING);
    assert_int_equal(s.final_ns, 3);
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.marker, 1);
    assert_false(s.leading);
    assert_int_equal(s.state, TF_SPAN_CLOSED);
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(c->leading, 1);
    assert_int_equal(c->closed, 2);
    assert_int_equal(c->released[TF_SPAN_R_LEADING], 1);
    check_counters(sp);

    /* A detector attached to a ring that already holds rows starts at any seq; that first
     * row decides what is leading. */
    tf_spans *late = tf_spans_new(2, 8);
    assert_int_equal(tf_spans_update(late, r, 2, 5), 0);
    assert_true(tf_spans_open_at(late, 1)->leading);
    assert_null(tf_spans_open_at(late, 0));
    tf_spans_free(late);
    tf_spans_free(sp);
    tf_ring_free(r);
}

static void test_trailing_on_finish(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(2, 64);
    tf_spans *sp = tf_spans_new(2, 8);
    step(r, sp, "..", 0, 0);
    step(r, sp, "x.", 1, 0);
    step(r, sp, "xx", 2, 0);
    tf_spans_finish(sp, 55);
    assert_int_equal(tf_spans_open_count(sp), 0);
    assert_int_equal(tf_spans_pending(sp), 2);
    tf_span s;
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.marker, 0);
    assert_int_equal(s.reason, TF_SPAN_R_TRAILING);
    assert_int_equal(s.length, 2);
    assert_int_equal(s.close_ns, 55);
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.marker, 1);
    assert_int_equal(s.length, 1);
    assert_int_equal(tf_spans_stats(sp)->trailing, 2);
    check_counters(sp);
    /* After finish the next row starts afresh: missing there is leading. */
    step(r, sp, "x.", 3, 0);
    assert_true(tf_spans_open_at(sp, 0)->leading);
    tf_spans_free(sp);
    tf_ring_free(r);
}

static void test_update_refusals(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(1, 4);
    tf_ring *other = tf_ring_new(2, 4);
    tf_spans *sp = tf_spans_new(1, 8);
    assert_int_equal(tf_spans_update(sp, r, 0, 0), TF_E_NOTFOUND); /* nothing pushed */
    play(r, sp, "..");
    float xyz[6] = {0};
    assert_int_equal(tf_ring_push(r, xyz, NULL, 0, 0, NULL), 0);
    assert_int_equal(tf_ring_push(r, xyz, NULL, 0, 0, NULL), 0);
    assert_int_equal(tf_spans_update(sp, r, 3, 0), TF_E_ARG); /* skips row 2 */
    assert_int_equal(tf_spans_update(sp, r, 1, 0), TF_E_ARG); /* row 1 again */
    assert_int_equal(tf_ring_push(other, xyz, NULL, 0, 0, NULL), 0);
    assert_int_equal(tf_spans_update(sp, other, 0, 0), TF_E_ARG);
    assert_int_equal(tf_spans_stats(sp)->rows, 2);
    assert_int_equal(tf_spans_update(sp, r, 2, 0), 0);
    assert_int_equal(tf_spans_update(sp, r, 3, 0), 0);
    assert_null(tf_spans_new(TF_MAX_MARKERS + 1, 8));
    tf_spans_free(NULL);
    tf_spans_free(sp);
    tf_ring_free(other);
    tf_ring_free(r);
}

/* ---- overwrite ---- */

static void test_open_span_overwritten(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(1, 8);
    tf_spans *sp = tf_spans_new(1, 8);
    play(r, sp, "..xxxxxxx"); /* span opens at 2; rows 0..8 pushed, the ring holds 1..8 */
    assert_int_equal(tf_spans_open_count(sp), 1);
    assert_int_equal(tf_spans_pending(sp), 0);
    play(r, sp, "x"); /* row 9 overwrites row 1 */
    assert_int_equal(tf_spans_open_count(sp), 1);
    play(r, sp, "x"); /* row 10 overwrites row 2 = t1 */
    assert_int_equal(tf_spans_open_count(sp), 0);
    tf_span s;
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.state, TF_SPAN_RELEASED_UNFILLED);
    assert_int_equal(s.reason, TF_SPAN_R_OVERWRITTEN);
    assert_int_equal(s.t1, 2);
    assert_int_equal(s.t2, 9); /* the last row before the overwrite */
    assert_int_equal(s.length, 8);
    assert_int_equal(s.close_ns, 10000);
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(c->overwritten, 1);
    assert_int_equal(c->lost, 1); /* row 10 */
    play(r, sp, "xxx"); /* still lost: no new span */
    assert_int_equal(tf_spans_open_count(sp), 0);
    assert_int_equal(c->lost, 4);
    play(r, sp, ".x."); /* seen again: the next gap is an ordinary span */
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.state, TF_SPAN_CLOSED);
    assert_int_equal(s.t1, 15);
    assert_int_equal(s.length, 1);
    assert_int_equal(c->missing, 8 + 4 + 1);
    assert_int_equal(c->missing, c->lost + 8 + 1);
    check_counters(sp);
    tf_spans_free(sp);
    tf_ring_free(r);
}

/* ---- queue overflow, histogram, counters ---- */

static void test_queue_overflow(void **state) {
    (void)state;
    tf_ring *r = tf_ring_new(3, 64);
    tf_spans *sp = tf_spans_new(3, 2);
    step(r, sp, "...", 0, 0);
    step(r, sp, "xxx", 1, 0);
    step(r, sp, "xxx", 2, 0);
    step(r, sp, "...", 3, 0); /* three close at once into a queue of two */
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(tf_spans_pending(sp), 2);
    assert_int_equal(c->overflow, 1);
    assert_int_equal(c->overflow_samples, 2);
    assert_int_equal(c->released[TF_SPAN_R_QUEUE_FULL], 1);
    assert_int_equal(c->queued, 2);
    check_counters(sp);
    tf_span s;
    assert_true(tf_spans_take(sp, &s));
    assert_int_equal(s.marker, 0);
    /* The queue wraps around its end. */
    step(r, sp, "x..", 4, 0);
    step(r, sp, "...", 5, 0);
    assert_int_equal(tf_spans_pending(sp), 2);
    assert_int_equal(tf_spans_pending_at(sp, 0)->marker, 1);
    assert_int_equal(tf_spans_pending_at(sp, 1)->marker, 0);
    assert_int_equal(tf_spans_pending_at(sp, 1)->t1, 4);
    tf_spans_free(sp);

    /* A queue of zero drops everything, counted. */
    sp = tf_spans_new(1, 0);
    assert_non_null(sp);
    tf_ring *q = tf_ring_new(1, 8);
    play(q, sp, ".x.x.");
    assert_int_equal(tf_spans_pending(sp), 0);
    assert_false(tf_spans_take(sp, &s));
    assert_int_equal(tf_spans_stats(sp)->overflow, 2);
    check_counters(sp);
    tf_ring_free(q);
    tf_spans_free(sp);
    tf_ring_free(r);
}

static void test_histogram_adds_up(void **state) {
    (void)state;
    /* One marker with gaps of lengths 1, 5, 12, 13, 60, 61, 200, 601, 2401, each followed by
     * a visible row. */
    static const uint32_t lens[] = {1, 5, 12, 13, 60, 61, 200, 601, 2401};
    static const int bins[] = {TF_SPAN_BIN_1,       TF_SPAN_BIN_2_12,    TF_SPAN_BIN_2_12,
                               TF_SPAN_BIN_13_60,   TF_SPAN_BIN_13_60,   TF_SPAN_BIN_61_120,
                               TF_SPAN_BIN_121_600, TF_SPAN_BIN_601_2400, TF_SPAN_BIN_OVER_2400};
    tf_ring *r = tf_ring_new(1, 4096);
    tf_spans *sp = tf_spans_new(1, 16);
    play(r, sp, ".");
    uint64_t total = 0;
    for (size_t i = 0; i < sizeof(lens) / sizeof(lens[0]); i++) {
        for (uint32_t k = 0; k < lens[i]; k++)
            play(r, sp, "x");
        play(r, sp, ".");
        total += lens[i];
    }
    const tf_spans_counters *c = tf_spans_stats(sp);
    uint64_t expect[TF_SPAN_N_BINS] = {0};
    for (size_t i = 0; i < sizeof(bins) / sizeof(bins[0]); i++)
        expect[bins[i]]++;
    for (int b = 0; b < TF_SPAN_N_BINS; b++)
        assert_int_equal(c->hist[b], expect[b]);
    assert_int_equal(c->closed, 9);
    assert_int_equal(c->missing, total);
    uint64_t samples = 0;
    tf_span s;
    while (tf_spans_take(sp, &s))
        samples += s.length;
    assert_int_equal(samples, total);
    check_counters(sp);
    tf_spans_free(sp);
    tf_ring_free(r);
}

/* ---- fill context ---- */

static void test_context_ready(void **state) {
    (void)state;
    tf_span s = {.t1 = 100, .t2 = 109, .length = 10, .state = TF_SPAN_CLOSED};
    /* side = k * (t2 - t1) = 18 */
    assert_int_equal(tf_span_context_after(&s, 2, 0), 18);
    assert_false(tf_spans_context_ready(&s, 126, 2, 0));
    assert_true(tf_spans_context_ready(&s, 127, 2, 0));
    assert_true(tf_spans_context_ready(&s, 1000, 2, 0));
    /* capped */
    assert_int_equal(tf_span_context_after(&s, 2, 10), 10);
    assert_false(tf_spans_context_ready(&s, 118, 2, 10));
    assert_true(tf_spans_context_ready(&s, 119, 2, 10));
    /* fractional sides round up; no context still needs the seam row t2 + 1 */
    assert_int_equal(tf_span_context_after(&s, 0.55, 0), 5);
    assert_int_equal(tf_span_context_after(&s, 0, 0), 1);
    assert_false(tf_spans_context_ready(&s, 109, 0, 0));
    assert_true(tf_spans_context_ready(&s, 110, 0, 0));
    assert_int_equal(tf_span_context_after(&s, NAN, 0), 1);
    /* an open span is never ready; nor is anything before t2 */
    s.state = TF_SPAN_OPEN;
    assert_false(tf_spans_context_ready(&s, 100000, 2, 0));
    s.state = TF_SPAN_FILLED;
    assert_false(tf_spans_context_ready(&s, 50, 2, 0));
    assert_false(tf_spans_context_ready(&s, TF_SEQ_NONE, 2, 0));
    /* a one-frame span still gets k frames (tf_fill_window uses max(t2 - t1, 1)) */
    tf_span one = {.t1 = 10, .t2 = 10, .length = 1, .state = TF_SPAN_CLOSED};
    assert_int_equal(tf_span_context_after(&one, 2, 0), 2);
}

/* The window tf_spans_window() cuts from the ring, handed to tf_fill_window() as a take,
 * spans the whole take: the online window is the one the offline fill would choose. */
static void test_window_matches_fill_window(void **state) {
    (void)state;
    static const struct {
        uint32_t gap_from, gap_len;
        double k;
        uint32_t cmax;
    } cases[] = {{100, 10, 2, 0}, {100, 1, 2, 0}, {200, 40, 2, 30}, {150, 7, 1.3, 0},
                 {300, 25, 0.5, 0}, {120, 3, 2.7, 5}};
    tf_fill_params p;
    tf_fill_params_default(&p);
    for (size_t i = 0; i < sizeof(cases) / sizeof(cases[0]); i++) {
        tf_ring *r = tf_ring_new(1, 1024);
        tf_spans *sp = tf_spans_new(1, 4);
        for (uint32_t f = 0; f < 600; f++) {
            bool gap = f >= cases[i].gap_from && f < cases[i].gap_from + cases[i].gap_len;
            play(r, sp, gap ? "x" : ".");
        }
        tf_span s;
        assert_true(tf_spans_take(sp, &s));
        assert_true(tf_spans_context_ready(&s, tf_ring_newest_seq(r), cases[i].k, cases[i].cmax));
        uint64_t from, to;
        assert_int_equal(tf_spans_window(&s, r, cases[i].k, cases[i].cmax, &from, &to), 0);
        assert_int_equal(to - s.t2, tf_span_context_after(&s, cases[i].k, cases[i].cmax));
        tf_take t;
        assert_int_equal(tf_ring_window(r, from, to, &t), 0);
        p.k = cases[i].k;
        p.context_max = cases[i].cmax;
        tf_fill_job job = {.a = &t, .marker = 0, .t1 = (uint32_t)(s.t1 - from),
                           .t2 = (uint32_t)(s.t2 - from), .p = &p};
        uint32_t t0, t3;
        tf_fill_window(&job, &t0, &t3);
        assert_int_equal(t0, 0);
        assert_int_equal(t3, t.n_frames - 1);
        assert_true(tf_take_visible_over(&t, 0, job.t1 - 1, job.t1 - 1));
        assert_true(tf_take_visible_over(&t, 0, job.t2 + 1, job.t2 + 1));
        tf_take_done(&t);
        tf_spans_free(sp);
        tf_ring_free(r);
    }

    /* Clamped to the ring when it lacks rows; refused when the seam rows are gone. */
    tf_ring *r = tf_ring_new(1, 16);
    tf_spans *sp = tf_spans_new(1, 4);
    play(r, sp, "....xxx..");
    tf_span s;
    assert_true(tf_spans_take(sp, &s));
    uint64_t from = 99, to = 99;
    assert_int_equal(tf_spans_window(&s, r, 2, 0, &from, &to), 0);
    assert_int_equal(from, 0);
    assert_int_equal(to, 8);
    play(r, sp, "..........");
    assert_int_equal(tf_spans_window(&s, r, 2, 0, &from, &to), 0);
    assert_int_equal(from, 3);
    assert_int_equal(to, 10);
    play(r, sp, "...");
    from = to = 99;
    assert_int_equal(tf_spans_window(&s, r, 2, 0, &from, &to), TF_E_NOTFOUND); /* row 3 gone */
    assert_int_equal(from, 99);
    tf_spans_free(sp);
    tf_ring_free(r);
}

/* ---- replays of real takes ---- */

static void read_take(const char *name, tf_take *t) {
    if (!load_take("TF_TESTDATA", name, t)) {
        print_message("%s not found under $TF_TESTDATA\n", name);
        fail();
    }
}

/* Pushes every row of a one-body take through a ring of `cap` and a detector, draining the
 * queue after each row, then finishes the stream. */
static void replay(const tf_take *t, uint64_t cap, span_list *out, tf_spans **ret_sp) {
    tf_ring *r = tf_ring_new(t->n_markers, cap);
    tf_spans *sp = tf_spans_new(t->n_markers, t->n_markers);
    assert_non_null(r);
    assert_non_null(sp);
    for (uint32_t f = 0; f < t->n_frames; f++) {
        uint64_t seq;
        assert_int_equal(tf_ring_push(r, tf_take_at(t, f, 0), NULL, t->first_frame + (int32_t)f,
                                      (uint64_t)f * 8333333u, &seq),
                         0);
        assert_int_equal(seq, f);
        assert_int_equal(tf_spans_update(sp, r, seq, (uint64_t)f * 8333333u), 0);
        drain(sp, out);
    }
    tf_spans_finish(sp, (uint64_t)t->n_frames * 8333333u);
    drain(sp, out);
    assert_int_equal(tf_spans_stats(sp)->overflow, 0);
    tf_ring_free(r);
    *ret_sp = sp;
}

typedef struct marker_runs {
    uint32_t lead, trail, missing; /* lead == n_frames when never seen */
} marker_runs;

/* Leading and trailing missing runs, counted directly from the take. */
static marker_runs runs_of(const tf_take *t, uint32_t m) {
    marker_runs x = {0, 0, 0};
    while (x.lead < t->n_frames && tf_take_missing(t, x.lead, m))
        x.lead++;
    if (x.lead < t->n_frames)
        while (tf_take_missing(t, t->n_frames - 1 - x.trail, m))
            x.trail++;
    for (uint32_t f = 0; f < t->n_frames; f++)
        x.missing += tf_take_missing(t, f, m);
    return x;
}

/* Every span found agrees with tf_take_gap_stats (interior) and with the take's own leading
 * and trailing runs; returns the totals of interior spans. */
static void check_replay(const tf_take *t, const span_list *l, const tf_spans *sp,
                         uint64_t cap, tf_gap_stats *ret_total) {
    tf_gap_stats total = {0};
    uint64_t all_missing = 0, overwritten = 0;
    for (uint32_t m = 0; m < t->n_markers; m++) {
        tf_gap_stats g;
        tf_take_gap_stats(t, m, &g);
        marker_runs x = runs_of(t, m);
        tf_gap_stats found = {0};
        uint32_t n_lead = 0, n_trail = 0, n_over = 0, covered = 0;
        uint64_t last_t2 = 0;
        bool any = false;
        for (size_t i = 0; i < l->n; i++) {
            const tf_span *s = &l->v[i];
            if (s->marker != m)
                continue;
            /* In order, never overlapping, every row missing, the rows around visible. */
            assert_true(s->t1 <= s->t2);
            assert_int_equal(s->length, s->t2 - s->t1 + 1);
            assert_true(!any || s->t1 > last_t2 + 1);
            any = true;
            last_t2 = s->t2;
            for (uint64_t f = s->t1; f <= s->t2; f++)
                assert_true(tf_take_missing(t, (uint32_t)f, m));
            assert_int_equal(s->iframe1, t->first_frame + (int32_t)s->t1);
            assert_int_equal(s->iframe2, t->first_frame + (int32_t)s->t2);
            covered += s->length;
            if (s->reason == TF_SPAN_R_OVERWRITTEN) {
                n_over++;
                assert_true(s->length == cap);
                continue;
            }
            if (s->leading) {
                assert_int_equal(s->t1, 0);
                assert_int_equal(s->length, x.lead);
                n_lead++;
            }
            if (s->reason == TF_SPAN_R_TRAILING) {
                assert_int_equal(s->t2, t->n_frames - 1);
                assert_int_equal(s->length, s->leading ? x.lead : x.trail);
                n_trail++;
                continue;
            }
            if (s->leading) {
                assert_int_equal(s->state, TF_SPAN_RELEASED_UNFILLED);
                assert_int_equal(s->reason, TF_SPAN_R_LEADING);
                continue;
            }
            assert_int_equal(s->state, TF_SPAN_CLOSED);
            assert_false(tf_take_missing(t, (uint32_t)s->t1 - 1, m));
            assert_false(tf_take_missing(t, (uint32_t)s->t2 + 1, m));
            found.gaps++;
            found.gap_samples += s->length;
            if (s->length > found.longest)
                found.longest = s->length;
        }
        assert_int_equal(found.gaps, g.gaps);
        assert_int_equal(found.gap_samples, g.gap_samples);
        assert_int_equal(found.longest, g.longest);
        /* Leading when row 0 is missing (unless that run outlived the ring), trailing when
         * the last row is missing. */
        /* A run of L rows from t1 is overwritten when L >= cap and row t1 + cap arrives. */
        bool lead_survives = x.lead > 0 && !(x.lead >= cap && cap < t->n_frames);
        assert_int_equal(n_lead, lead_survives ? 1 : 0);
        bool trail_expected = x.lead == t->n_frames ? lead_survives : x.trail > 0 && x.trail <= cap;
        assert_int_equal(n_trail, trail_expected ? 1 : 0);
        if (cap >= t->n_frames) {
            assert_int_equal(n_over, 0);
            assert_int_equal(covered, x.missing); /* every missing sample in one span */
        }
        overwritten += n_over;
        all_missing += x.missing;
        total.missing += g.missing;
        total.gaps += g.gaps;
        total.gap_samples += g.gap_samples;
        if (g.longest > total.longest)
            total.longest = g.longest;
    }
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(c->missing, all_missing);
    assert_int_equal(c->overwritten, overwritten);
    assert_int_equal(c->rows, t->n_frames);
    check_counters(sp);
    *ret_total = total;
}

static void replay_file(const char *name, uint32_t gaps, uint32_t samples, uint32_t longest) {
    tf_take t;
    read_take(name, &t);
    assert_int_equal(t.n_bodies, 1);
    tf_gap_stats total;
    span_list l = {0};
    tf_spans *sp;
    /* A ring that holds the whole take. */
    uint64_t cap = tf_ring_capacity_for(t.n_frames, 1);
    replay(&t, cap, &l, &sp);
    check_replay(&t, &l, sp, cap, &total);
    assert_int_equal(total.gaps, gaps);
    assert_int_equal(total.gap_samples, samples);
    assert_int_equal(total.longest, longest);
    const tf_spans_counters *c = tf_spans_stats(sp);
    assert_int_equal(c->closed - c->released[TF_SPAN_R_LEADING], gaps);
    assert_int_equal(c->lost, 0);
    print_message("%s: ring %lu: %lu leading, %lu trailing spans, %lu missing samples\n", name,
                  (unsigned long)cap, (unsigned long)c->leading, (unsigned long)c->trailing,
                  (unsigned long)c->missing);
    tf_spans_free(sp);
    free(l.v);

    /* A ring just longer than the longest interior gap: every interior gap is still found,
     * and runs as long as the ring are released OVERWRITTEN. */
    l = (span_list){0};
    cap = tf_ring_capacity_for(longest + 2, 1);
    replay(&t, cap, &l, &sp);
    check_replay(&t, &l, sp, cap, &total);
    assert_int_equal(total.gaps, gaps);
    uint64_t expect_over = 0;
    for (uint32_t m = 0; m < t.n_markers; m++) {
        /* Runs of at least `cap` missing rows that are followed by another row. */
        uint32_t run = 0;
        for (uint32_t f = 0; f < t.n_frames; f++) {
            run = tf_take_missing(&t, f, m) ? run + 1 : 0;
            if (run == cap && f + 1 < t.n_frames)
                expect_over++;
        }
    }
    assert_int_equal(tf_spans_stats(sp)->overwritten, expect_over);
    print_message("%s: %u interior gaps / %u samples / longest %u; ring %lu: %lu overwritten, "
                  "%lu lost samples\n",
                  name, total.gaps, total.gap_samples, total.longest, (unsigned long)cap,
                  (unsigned long)expect_over, (unsigned long)tf_spans_stats(sp)->lost);
    tf_spans_free(sp);
    free(l.v);
    tf_take_done(&t);
}

static void test_replay_res16bits(void **state) {
    (void)state;
    replay_file("Res16bits.trc", 3, 5, 3);
}

static void test_replay_gait(void **state) {
    (void)state;
    replay_file("Gait.trc", 70, 246, 28);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_names_and_bins),
        cmocka_unit_test(test_open_and_close),
        cmocka_unit_test(test_release_by_daemon),
        cmocka_unit_test(test_leading_span),
        cmocka_unit_test(test_trailing_on_finish),
        cmocka_unit_test(test_update_refusals),
        cmocka_unit_test(test_open_span_overwritten),
        cmocka_unit_test(test_queue_overflow),
        cmocka_unit_test(test_histogram_adds_up),
        cmocka_unit_test(test_context_ready),
        cmocka_unit_test(test_window_matches_fill_window),
        cmocka_unit_test(test_replay_res16bits),
        cmocka_unit_test(test_replay_gait),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
