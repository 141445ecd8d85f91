/* Fuzz target for the ring and the span detector: random pushes, drains, finishes and window
 * copies decoded from the input, with the invariants of tf_ring.h and tf_spans.h checked
 * against a model after every operation. abort() on a violation. */
#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "fuzz_input.h"
#include "tf_error.h"
#include "tf_ring.h"
#include "tf_spans.h"
#include "tf_take.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define MAX_MARKERS 8
#define MAX_ROWS (1u << 15)

/* The model: what was pushed, and which (row, marker) samples drained spans covered. */
static uint8_t row_mask[MAX_ROWS];    /* bit m set: marker m missing */
static int32_t row_iframe[MAX_ROWS];
static uint8_t covered[MAX_ROWS][MAX_MARKERS];

typedef struct model {
    uint32_t n;
    uint64_t cap;
    uint64_t rows;          /* pushed and fed to the detector */
    int32_t iframe;
    uint64_t now;
    uint64_t missing;
    uint64_t drained_samples;
    uint64_t gaps, skipped, repeats, backward;
} model;

/* Visible: a value from the row and marker; missing: a NaN carrying them as payload. */
static float value_of(uint64_t seq, uint32_t m, int c) {
    if (row_mask[seq] & (1u << m)) {
        uint32_t bits = 0x7fc00000u | (uint32_t)((seq * 8 + m) & 0x3fffffu);
        float f;
        memcpy(&f, &bits, sizeof(f));
        return f;
    }
    return (float)(seq % 100000) + (float)m * 0.125f + (float)c;
}

static bool same_bits(float a, float b) { return memcmp(&a, &b, sizeof(a)) == 0; }

static bool row_missing(uint64_t seq, uint32_t m) { return (row_mask[seq] >> m) & 1u; }

static void push_row(model *md, tf_ring *r, tf_spans *sp, uint8_t mask, int32_t diframe) {
    if (md->rows >= MAX_ROWS)
        return;
    uint64_t s = md->rows;
    row_mask[s] = (uint8_t)(mask & ((1u << md->n) - 1));
    int64_t d = diframe;
    int32_t iframe = md->rows ? (int32_t)((int64_t)md->iframe + d) : 1000;
    if (md->rows) {
        d = (int64_t)iframe - md->iframe;
        if (d > 1) {
            md->gaps++;
            md->skipped += (uint64_t)(d - 1);
        } else if (d == 0) {
            md->repeats++;
        } else if (d < 0) {
            md->backward++;
        }
    }
    md->iframe = iframe;
    row_iframe[s] = iframe;
    float xyz[3 * MAX_MARKERS];
    for (uint32_t m = 0; m < md->n; m++)
        for (int c = 0; c < 3; c++)
            xyz[3 * m + c] = value_of(s, m, c);
    md->now += 8333333;
    uint64_t seq = TF_SEQ_NONE;
    CHECK(tf_ring_push(r, xyz, NULL, iframe, md->now, &seq) == 0 && seq == s);
    CHECK(tf_spans_update(sp, r, seq, md->now) == 0);
    /* A second update of the same row is refused and changes nothing. */
    CHECK(tf_spans_update(sp, r, seq, md->now) == TF_E_ARG);
    md->rows++;
    for (uint32_t m = 0; m < md->n; m++)
        md->missing += row_missing(s, m);
}

/* Checks one ended span (taken or still pending) against the model. */
static void check_ended(const model *md, const tf_span *s) {
    CHECK(s->marker < md->n);
    CHECK(s->t1 <= s->t2 && s->t2 < md->rows);
    CHECK(s->length == s->t2 - s->t1 + 1);
    CHECK(s->iframe1 == row_iframe[s->t1] && s->iframe2 == row_iframe[s->t2]);
    for (uint64_t f = s->t1; f <= s->t2; f++)
        CHECK(row_missing(f, s->marker));
    CHECK(s->close_ns >= s->open_ns);
    switch (s->state) {
    case TF_SPAN_CLOSED:
        /* Seen before and after: an interior gap. */
        CHECK(s->reason == TF_SPAN_R_NONE && !s->leading);
        CHECK(s->t1 > 0 && !row_missing(s->t1 - 1, s->marker));
        CHECK(s->t2 + 1 < md->rows && !row_missing(s->t2 + 1, s->marker));
        break;
    case TF_SPAN_RELEASED_UNFILLED:
        switch (s->reason) {
        case TF_SPAN_R_LEADING:
            CHECK(s->leading);
            CHECK(s->t2 + 1 < md->rows && !row_missing(s->t2 + 1, s->marker));
            break;
        case TF_SPAN_R_OVERWRITTEN:
            /* Released on the first row that pushed t1 out: exactly a ring's worth. */
            CHECK(s->length == md->cap);
            break;
        case TF_SPAN_R_TRAILING:
            break;
        default:
            abort();
        }
        if (!s->leading)
            CHECK(s->t1 > 0 && !row_missing(s->t1 - 1, s->marker));
        CHECK(s->final_ns == s->close_ns);
        break;
    default:
        abort();
    }
}

static void cover(model *md, const tf_span *s) {
    for (uint64_t f = s->t1; f <= s->t2; f++) {
        CHECK(covered[f][s->marker] == 0); /* no two spans of a marker overlap */
        covered[f][s->marker] = 1;
    }
    md->drained_samples += s->length;
}

static void check_all(const model *md, const tf_ring *r, const tf_spans *sp) {
    /* Ring bookkeeping. */
    const tf_ring_counters *rc = tf_ring_stats(r);
    uint64_t held = md->rows < md->cap ? md->rows : md->cap;
    CHECK(tf_ring_count(r) == held);
    CHECK(tf_ring_next_seq(r) == md->rows && rc->pushed == md->rows);
    CHECK(tf_ring_oldest_seq(r) == md->rows - held);
    CHECK(tf_ring_newest_seq(r) == (md->rows ? md->rows - 1 : TF_SEQ_NONE));
    CHECK(rc->overwritten == md->rows - held);
    CHECK(rc->iframe_gaps == md->gaps && rc->iframe_skipped == md->skipped);
    CHECK(rc->iframe_repeats == md->repeats && rc->iframe_backward == md->backward);
    tf_ring_row row;
    if (md->rows) {
        uint64_t s = md->rows - 1;
        CHECK(tf_ring_get(r, s, &row));
        CHECK(row.iframe == row_iframe[s] && row.arrival_ns == md->now);
        for (uint32_t m = 0; m < md->n; m++) {
            CHECK(same_bits(row.xyz[3 * m], value_of(s, m, 0)));
            CHECK(row.flags[m] == (row_missing(s, m) ? TF_MF_MISSING : 0));
        }
    }
    CHECK(!tf_ring_get(r, md->rows, &row));
    if (md->rows > held)
        CHECK(!tf_ring_get(r, md->rows - held - 1, &row));

    /* Open spans: one per missing marker at most, growing up to the newest row. */
    uint64_t open_samples = 0, min_t1 = TF_SEQ_NONE;
    uint32_t n_open = 0;
    for (uint32_t m = 0; m < md->n; m++) {
        const tf_span *s = tf_spans_open_at(sp, m);
        if (!s)
            continue;
        n_open++;
        CHECK(s->state == TF_SPAN_OPEN && s->reason == TF_SPAN_R_NONE && s->marker == m);
        CHECK(s->t1 <= s->t2 && s->t2 + 1 == md->rows);
        CHECK(s->length == s->t2 - s->t1 + 1);
        CHECK(s->t1 >= tf_ring_oldest_seq(r)); /* else it would have been released */
        CHECK(row_missing(s->t2, m) && row_missing(s->t1, m));
        if (!s->leading)
            CHECK(s->t1 > 0 && !row_missing(s->t1 - 1, m));
        for (uint64_t f = s->t1; f <= s->t2; f++)
            CHECK(covered[f][m] == 0);
        open_samples += s->length;
        if (s->t1 < min_t1)
            min_t1 = s->t1;
        CHECK(!tf_spans_context_ready(s, md->rows, 2, 0));
    }
    CHECK(n_open == tf_spans_open_count(sp));
    CHECK(tf_spans_oldest_open_t1(sp) == min_t1);

    /* Pending spans. */
    uint64_t pending_samples = 0;
    size_t np = tf_spans_pending(sp);
    for (size_t i = 0; i < np; i++) {
        const tf_span *s = tf_spans_pending_at(sp, i);
        CHECK(s != NULL);
        check_ended(md, s);
        for (uint64_t f = s->t1; f <= s->t2; f++)
            CHECK(covered[f][s->marker] == 0);
        pending_samples += s->length;
    }
    CHECK(tf_spans_pending_at(sp, np) == NULL);

    /* Counters add up. */
    const tf_spans_counters *c = tf_spans_stats(sp);
    CHECK(c->rows == md->rows && c->missing == md->missing);
    CHECK(c->opened == n_open + c->closed + c->overwritten + c->trailing);
    uint64_t h = 0;
    for (int b = 0; b < TF_SPAN_N_BINS; b++)
        h += c->hist[b];
    CHECK(h == c->closed);
    CHECK(c->queued + c->overflow == c->closed + c->overwritten + c->trailing);
    CHECK(c->released[TF_SPAN_R_OVERWRITTEN] == c->overwritten);
    CHECK(c->released[TF_SPAN_R_TRAILING] == c->trailing);
    CHECK(c->released[TF_SPAN_R_LEADING] <= c->leading);
    CHECK(c->released[TF_SPAN_R_NONE] == 0);
    CHECK(c->leading <= c->opened && c->filled == 0);
    CHECK(c->missing ==
          c->lost + md->drained_samples + pending_samples + open_samples + c->overflow_samples);
}

static void drain_one(model *md, tf_spans *sp) {
    tf_span s;
    if (!tf_spans_take(sp, &s))
        return;
    check_ended(md, &s);
    cover(md, &s);
    /* The context rule agrees with its definition. */
    if (s.state == TF_SPAN_CLOSED) {
        uint64_t need = tf_span_context_after(&s, 2, 0);
        CHECK(need >= 1);
        CHECK(tf_spans_context_ready(&s, s.t2 + need, 2, 0));
        CHECK(!tf_spans_context_ready(&s, s.t2 + need - 1, 2, 0));
    }
}

static void check_window(const model *md, const tf_ring *r, uint8_t a, uint8_t b) {
    if (md->rows == 0)
        return;
    uint64_t oldest = tf_ring_oldest_seq(r);
    uint64_t held = tf_ring_count(r);
    /* Half of the tries reach outside the ring on one side. */
    int64_t from = (int64_t)oldest + (int64_t)(a % (held + 2)) - 1;
    int64_t to = from + (int64_t)(b % (held + 1));
    if (from < 0)
        from = 0;
    tf_take t;
    int rc = tf_ring_window(r, (uint64_t)from, (uint64_t)to, &t);
    bool inside = (uint64_t)from >= oldest && (uint64_t)to < md->rows;
    if (!inside) {
        CHECK(rc == TF_E_NOTFOUND);
        return;
    }
    if (rc == TF_E_NOMEM)
        return;
    CHECK(rc == 0);
    CHECK(t.n_frames == (uint32_t)(to - from + 1) && t.n_markers == md->n);
    CHECK(t.first_frame == row_iframe[from]);
    for (uint32_t f = 0; f < t.n_frames; f++)
        for (uint32_t m = 0; m < md->n; m++)
            for (int c = 0; c < 3; c++)
                CHECK(same_bits(tf_take_at(&t, f, m)[c], value_of((uint64_t)from + f, m, c)));
    tf_take_done(&t);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    input in = {data, size};
    model md = {0};
    md.n = 1 + next_byte(&in) % MAX_MARKERS;
    size_t max_pending = next_byte(&in) % (2 * md.n + 2);
    tf_ring *r = tf_ring_new(md.n, (uint64_t)1 << (next_byte(&in) % 8));
    tf_spans *sp = tf_spans_new(md.n, max_pending);
    if (!r || !sp) {
        tf_ring_free(r);
        tf_spans_free(sp);
        return 0;
    }
    md.cap = tf_ring_capacity(r);
    uint8_t mask = 0;
    while (in.left > 0 && md.rows < MAX_ROWS) {
        uint8_t op = next_byte(&in);
        switch (op >> 4) {
        case 0: case 1: case 2: case 3: case 4: case 5: {
            /* One row: the low four bits flip markers 0-3, the next byte flips 4-7 when
             * marked; mostly iFrame + 1, sometimes a jump, a repeat or a step back. */
            mask ^= (uint8_t)(op & 0x0f);
            if (op & 0x40)
                mask ^= (uint8_t)(next_byte(&in) & 0xf0);
            int32_t d = 1;
            if ((op >> 4) == 5) {
                uint8_t j = next_byte(&in);
                d = (int32_t)(j % 64) - 8;
            }
            push_row(&md, r, sp, mask, d);
            break;
        }
        case 6: case 7: case 8: {
            /* A run of rows with the same pattern, long enough to wrap the ring. */
            uint32_t n = 1 + (uint32_t)next_byte(&in) % 200;
            mask = (uint8_t)(op & 0x0f) | (uint8_t)((op & 0x0f) << 4);
            for (uint32_t i = 0; i < n; i++)
                push_row(&md, r, sp, mask, 1);
            break;
        }
        case 9: case 10:
            drain_one(&md, sp);
            break;
        case 11:
            while (tf_spans_pending(sp))
                drain_one(&md, sp);
            break;
        case 12: {
            /* End of stream: every open span is released TRAILING at the newest row. */
            size_t before = tf_spans_pending(sp);
            uint64_t before_overflow = tf_spans_stats(sp)->overflow;
            uint32_t was_open = tf_spans_open_count(sp);
            tf_spans_finish(sp, md.now);
            CHECK(tf_spans_open_count(sp) == 0);
            size_t after = tf_spans_pending(sp);
            CHECK(after - before + (tf_spans_stats(sp)->overflow - before_overflow) == was_open);
            for (size_t i = before; i < after; i++) {
                const tf_span *s = tf_spans_pending_at(sp, i);
                CHECK(s->reason == TF_SPAN_R_TRAILING && s->t2 + 1 == md.rows);
            }
            break;
        }
        case 13: {
            uint8_t a = next_byte(&in), b = next_byte(&in);
            check_window(&md, r, a, b);
            break;
        }
        default:
            mask = (uint8_t)((op & 0x0f) * 0x11u);
            push_row(&md, r, sp, mask, 1);
            break;
        }
        check_all(&md, r, sp);
    }

    /* The end: finish, drain, and every missing sample is in exactly one span or counted
     * (lost after an overwrite, or in a span the full queue dropped). */
    tf_spans_finish(sp, md.now);
    while (tf_spans_pending(sp))
        drain_one(&md, sp);
    check_all(&md, r, sp);
    const tf_spans_counters *c = tf_spans_stats(sp);
    uint64_t uncovered = 0;
    for (uint64_t f = 0; f < md.rows; f++)
        for (uint32_t m = 0; m < md.n; m++) {
            if (covered[f][m])
                CHECK(row_missing(f, m));
            else
                uncovered += row_missing(f, m);
        }
    CHECK(uncovered == c->lost + c->overflow_samples);
    if (c->overflow == 0 && c->overwritten == 0)
        CHECK(uncovered == 0);

    memset(covered, 0, (size_t)md.rows * sizeof(covered[0]));
    tf_spans_free(sp);
    tf_ring_free(r);
    return 0;
}
