/* Fuzz target for the release scheduler driven like the daemon drives it: rows into a ring
 * and a span detector, their seqs into the scheduler, spans made final at random, time and
 * budget changed, flushes and resets; every invariant of tf_release.h (and the counters of
 * tf_spans.h) checked against a model after each operation. abort() on a violation. */
#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "fuzz_input.h"
#include "tf_error.h"
#include "tf_release.h"
#include "tf_ring.h"
#include "tf_spans.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

/* hold_from is computed from span seqs, so "no span" must mean "hold nothing" in both. */
_Static_assert(TF_SEQ_NONE == TF_RELEASE_NONE, "TF_SEQ_NONE must equal TF_RELEASE_NONE");

#define MAX_MARKERS 8
#define MAX_ROWS (1u << 14) /* ring seqs per input, across every rebuild */
#define MAX_DAEMON 32       /* CLOSED spans the "daemon" holds while they are filled */
#define FRAME_NS UINT64_C(8333333)

/* Per seq: its arrival and the byte its item points to, so a wrong item shows. */
static uint64_t arrival_of[MAX_ROWS];
static uint8_t items[MAX_ROWS];

typedef struct fuzz {
    uint32_t n;
    uint64_t ring_cap;
    size_t max_pending;
    tf_ring *ring;
    tf_spans *sp;
    tf_release *rel;
    size_t rel_cap;
    uint64_t now;
    int32_t iframe;
    uint8_t mask;

    /* The daemon's CLOSED spans, taken from the detector, not final yet. */
    tf_span daemon[MAX_DAEMON];
    size_t n_daemon;

    /* Span model of the current detector (reset when it is rebuilt). */
    uint64_t sp_rows, sp_missing, sp_drained_samples, sp_filled;
    uint64_t sp_released[TF_SPAN_N_REASONS]; /* by the daemon (CLOSED spans only) */

    /* Release model. */
    uint64_t budget;
    bool started;      /* pushed since new/reset */
    uint64_t push_next; /* seq of the next push when started */
    uint64_t out_next;  /* seq of the next frame to leave */
    uint64_t pushed, released[TF_RELEASE_N_REASONS], held_max, wait_max;
} fuzz;

static uint64_t rel_held(const fuzz *f) { return f->started ? f->push_next - f->out_next : 0; }

static uint64_t sat_add(uint64_t a, uint64_t b) { return a > UINT64_MAX - b ? UINT64_MAX : a + b; }

/* The smallest t1 of every span that is not final: open, ended CLOSED but still on the
 * detector's queue, or held by the daemon. */
static uint64_t hold_from_of(const fuzz *f) {
    uint64_t h = tf_spans_oldest_open_t1(f->sp);
    size_t np = tf_spans_pending(f->sp);
    for (size_t i = 0; i < np; i++) {
        const tf_span *s = tf_spans_pending_at(f->sp, i);
        if (s->state == TF_SPAN_CLOSED && s->t1 < h)
            h = s->t1;
    }
    for (size_t i = 0; i < f->n_daemon; i++)
        if (f->daemon[i].t1 < h)
            h = f->daemon[i].t1;
    return h;
}

/* A frame that left FINAL has no span over it (or before it) that is not final. */
static void check_final_ok(const fuzz *f, uint64_t seq) {
    for (uint32_t m = 0; m < f->n; m++) {
        const tf_span *s = tf_spans_open_at(f->sp, m);
        CHECK(!s || s->t1 > seq);
    }
    size_t np = tf_spans_pending(f->sp);
    for (size_t i = 0; i < np; i++) {
        const tf_span *s = tf_spans_pending_at(f->sp, i);
        CHECK(s->state != TF_SPAN_CLOSED || s->t1 > seq);
    }
    for (size_t i = 0; i < f->n_daemon; i++)
        CHECK(f->daemon[i].t1 > seq);
}

/* Checks a frame that left against the model and counts it. */
static void account(fuzz *f, const tf_release_item *it, tf_release_reason want) {
    uint64_t s = f->out_next;
    CHECK(it->seq == s); /* strictly consecutive, in push order */
    CHECK(it->reason == want);
    CHECK(it->arrival_ns == arrival_of[s]);
    CHECK(it->item == &items[s]);
    uint64_t waited = f->now > arrival_of[s] ? f->now - arrival_of[s] : 0;
    if (want == TF_RELEASE_BUDGET)
        CHECK(waited >= f->budget);
    if (waited > f->wait_max)
        f->wait_max = waited;
    f->released[want]++;
    f->out_next++;
}

/* One tf_release_next(): exactly the first due rule fires, or nothing moves. */
static bool release_one(fuzz *f) {
    uint64_t hold_from = hold_from_of(f);
    uint64_t held = rel_held(f);
    tf_release_item it, before;
    memset(&it, 0xa5, sizeof(it));
    before = it;
    bool got = tf_release_next(f->rel, hold_from, f->now, &it);
    if (held == 0) {
        CHECK(!got);
        CHECK(memcmp(&it, &before, sizeof(it)) == 0);
        return false;
    }
    uint64_t s = f->out_next, a = arrival_of[s];
    int want = -1;
    if (s < hold_from)
        want = TF_RELEASE_FINAL;
    else if (f->now >= a && f->now - a >= f->budget)
        want = TF_RELEASE_BUDGET;
    else if (held == f->rel_cap)
        want = TF_RELEASE_FULL;
    if (want < 0) {
        CHECK(!got);
        CHECK(memcmp(&it, &before, sizeof(it)) == 0);
        return false;
    }
    CHECK(got);
    if (want == TF_RELEASE_FINAL)
        check_final_ok(f, s);
    account(f, &it, (tf_release_reason)want);
    return true;
}

static void release_all_due(fuzz *f) {
    while (release_one(f))
        ;
}

static void check_all(const fuzz *f) {
    /* Release scheduler. */
    const tf_release_counters *c = tf_release_stats(f->rel);
    uint64_t held = rel_held(f);
    CHECK(tf_release_held(f->rel) == held && held <= f->rel_cap);
    CHECK(c->pushed == f->pushed);
    uint64_t sum = held;
    for (int i = 0; i < TF_RELEASE_N_REASONS; i++) {
        CHECK(c->released[i] == f->released[i]);
        sum += c->released[i];
    }
    CHECK(c->pushed == sum);
    CHECK(c->held_max == f->held_max && c->wait_max_ns == f->wait_max);
    CHECK(tf_release_budget(f->rel) == f->budget);
    CHECK(tf_release_next_seq(f->rel) == (f->started ? f->push_next : TF_RELEASE_NONE));
    if (held) {
        CHECK(tf_release_head(f->rel) == f->out_next);
        CHECK(tf_release_deadline(f->rel) == sat_add(arrival_of[f->out_next], f->budget));
        CHECK(!tf_release_was_released(f->rel, f->out_next));
        CHECK(!tf_release_was_released(f->rel, f->push_next - 1));
    } else {
        CHECK(tf_release_head(f->rel) == TF_RELEASE_NONE);
        CHECK(tf_release_deadline(f->rel) == UINT64_MAX);
    }
    if (f->started) {
        CHECK(!tf_release_was_released(f->rel, f->push_next));
        if (f->out_next > 0)
            CHECK(tf_release_was_released(f->rel, f->out_next - 1));
    } else {
        CHECK(!tf_release_was_released(f->rel, 0));
    }

    /* Span detector counters (tf_spans.h). */
    const tf_spans_counters *sc = tf_spans_stats(f->sp);
    uint64_t open_samples = 0, min_t1 = TF_SEQ_NONE;
    uint32_t n_open = 0;
    for (uint32_t m = 0; m < f->n; m++) {
        const tf_span *s = tf_spans_open_at(f->sp, m);
        if (!s)
            continue;
        n_open++;
        open_samples += s->length;
        if (s->t1 < min_t1)
            min_t1 = s->t1;
    }
    CHECK(n_open == tf_spans_open_count(f->sp));
    CHECK(tf_spans_oldest_open_t1(f->sp) == min_t1);
    uint64_t pending_samples = 0;
    size_t np = tf_spans_pending(f->sp);
    for (size_t i = 0; i < np; i++)
        pending_samples += tf_spans_pending_at(f->sp, i)->length;
    CHECK(sc->rows == f->sp_rows && sc->missing == f->sp_missing);
    CHECK(sc->opened == n_open + sc->closed + sc->overwritten + sc->trailing);
    uint64_t h = 0;
    for (int b = 0; b < TF_SPAN_N_BINS; b++)
        h += sc->hist[b];
    CHECK(h == sc->closed);
    CHECK(sc->queued + sc->overflow == sc->closed + sc->overwritten + sc->trailing);
    CHECK(sc->released[TF_SPAN_R_NONE] == 0);
    CHECK(sc->released[TF_SPAN_R_LEADING] <= sc->leading);
    CHECK(sc->released[TF_SPAN_R_OVERWRITTEN] == sc->overwritten);
    CHECK(sc->released[TF_SPAN_R_TRAILING] == sc->trailing);
    CHECK(sc->released[TF_SPAN_R_QUEUE_FULL] <= sc->overflow);
    for (int r = TF_SPAN_R_JOB_FAILED; r < TF_SPAN_N_REASONS; r++)
        CHECK(sc->released[r] == f->sp_released[r]);
    CHECK(sc->filled == f->sp_filled);
    CHECK(sc->missing == sc->lost + f->sp_drained_samples + pending_samples + open_samples +
                             sc->overflow_samples);
}

/* Makes daemon span i final (filled, or released with one of the daemon's reasons) and
 * drops it from the list. */
static void finalize(fuzz *f, size_t i, uint8_t how) {
    tf_span *s = &f->daemon[i];
    if (how % 5 == 0) {
        CHECK(tf_spans_set_filled(f->sp, s, f->now) == 0);
        CHECK(s->state == TF_SPAN_FILLED && s->final_ns == f->now);
        f->sp_filled++;
        /* A final span cannot become final again. */
        CHECK(tf_spans_set_filled(f->sp, s, f->now) == TF_E_ARG);
        CHECK(tf_spans_release(f->sp, s, TF_SPAN_R_JOB_FAILED, f->now) == TF_E_ARG);
    } else {
        tf_span_reason r = (tf_span_reason)(TF_SPAN_R_JOB_FAILED + how % 5 - 1);
        CHECK(tf_spans_release(f->sp, s, r, f->now) == 0);
        CHECK(s->state == TF_SPAN_RELEASED_UNFILLED && s->reason == r);
        f->sp_released[r]++;
    }
    f->daemon[i] = f->daemon[--f->n_daemon];
}

/* Takes one ended span off the detector's queue; a CLOSED one goes to the daemon's list
 * (or, when that is full, is released NO_CONTEXT at once). */
static void drain_one(fuzz *f) {
    tf_span s;
    if (!tf_spans_take(f->sp, &s))
        return;
    f->sp_drained_samples += s.length;
    if (s.state != TF_SPAN_CLOSED) {
        CHECK(s.state == TF_SPAN_RELEASED_UNFILLED && s.reason != TF_SPAN_R_NONE);
        return;
    }
    if (f->n_daemon == MAX_DAEMON) {
        CHECK(tf_spans_release(f->sp, &s, TF_SPAN_R_NO_CONTEXT, f->now) == 0);
        f->sp_released[TF_SPAN_R_NO_CONTEXT]++;
        return;
    }
    f->daemon[f->n_daemon++] = s;
}

static void drain_all(fuzz *f) {
    while (tf_spans_pending(f->sp))
        drain_one(f);
}

/* One frame: into the ring, through the detector, into the scheduler. A full scheduler
 * releases its due head first, as the daemon does. Returns false when the input's row
 * budget is spent. */
static bool push_row(fuzz *f, uint64_t dt) {
    uint64_t seq = tf_ring_next_seq(f->ring);
    if (seq >= MAX_ROWS)
        return false;
    float xyz[3 * MAX_MARKERS];
    for (uint32_t m = 0; m < f->n; m++)
        for (int c = 0; c < 3; c++)
            xyz[3 * m + c] = (f->mask >> m) & 1u ? NAN : (float)(seq + m + c);
    f->now += dt;
    uint64_t got = TF_SEQ_NONE;
    CHECK(tf_ring_push(f->ring, xyz, NULL, f->iframe++, f->now, &got) == 0 && got == seq);
    CHECK(tf_spans_update(f->sp, f->ring, seq, f->now) == 0);
    f->sp_rows++;
    for (uint32_t m = 0; m < f->n; m++)
        f->sp_missing += (f->mask >> m) & 1u;

    arrival_of[seq] = f->now;
    int rc = tf_release_push(f->rel, seq, f->now, &items[seq]);
    if (rel_held(f) == f->rel_cap) {
        CHECK(rc == TF_E_FULL);
        /* A full scheduler's head is always due. */
        CHECK(release_one(f));
        rc = tf_release_push(f->rel, seq, f->now, &items[seq]);
    }
    CHECK(rc == 0);
    if (!f->started) {
        f->started = true;
        f->out_next = seq;
    }
    f->push_next = seq + 1;
    f->pushed++;
    if (rel_held(f) > f->held_max)
        f->held_max = rel_held(f);
    return true;
}

/* A push out of order is refused with nothing changed. */
static void push_bad(fuzz *f, uint8_t b) {
    if (!f->started)
        return;
    uint64_t seq = f->push_next;
    switch (b % 4) {
    case 0: seq = f->push_next + 1 + b; break;
    case 1: seq = f->push_next > 0 ? f->push_next - 1 : f->push_next + 2; break;
    case 2: seq = TF_RELEASE_NONE; break;
    default: seq = f->push_next > (uint64_t)b + 1 ? f->push_next - b - 1 : UINT64_MAX - b; break;
    }
    CHECK(tf_release_push(f->rel, seq, f->now, NULL) == TF_E_ARG);
}

/* The stream's definitions change: every span ends, every pending one is made final, the
 * scheduler is flushed and reset; the ring and detector are rebuilt (seq back to 0) or,
 * when `keep`, go on so the scheduler's next first push is at a later seq. */
static bool redefine(fuzz *f, bool keep) {
    tf_spans_finish(f->sp, f->now);
    drain_all(f);
    while (f->n_daemon)
        finalize(f, f->n_daemon - 1, (uint8_t)f->n_daemon);
    CHECK(hold_from_of(f) == TF_RELEASE_NONE);
    if (rel_held(f) > 0)
        CHECK(tf_release_reset(f->rel) == TF_E_ARG);
    tf_release_item it;
    while (tf_release_flush(f->rel, f->now, &it))
        account(f, &it, TF_RELEASE_FLUSH);
    CHECK(rel_held(f) == 0);
    CHECK(tf_release_reset(f->rel) == 0);
    f->started = false;
    if (keep)
        return true;
    tf_spans_free(f->sp);
    tf_ring_free(f->ring);
    f->ring = tf_ring_new(f->n, f->ring_cap);
    f->sp = tf_spans_new(f->n, f->max_pending);
    if (!f->ring || !f->sp)
        return false;
    f->sp_rows = f->sp_missing = f->sp_drained_samples = f->sp_filled = 0;
    memset(f->sp_released, 0, sizeof(f->sp_released));
    /* seqs restart at 0: the per-seq model is rewritten before it is read again. */
    return true;
}

static uint64_t budget_of(uint8_t b) {
    if (b == 255)
        return UINT64_MAX;
    return (uint64_t)b * 20 * UINT64_C(1000000);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    input in = {data, size};
    fuzz f;
    memset(&f, 0, sizeof(f));
    f.n = 1 + next_byte(&in) % MAX_MARKERS;
    f.ring_cap = (uint64_t)1 << (1 + next_byte(&in) % 8);
    f.max_pending = next_byte(&in) % (2 * f.n + 2);
    f.rel_cap = 1 + next_byte(&in) % 48;
    f.budget = budget_of(next_byte(&in));
    f.iframe = 1000;
    f.ring = tf_ring_new(f.n, f.ring_cap);
    f.sp = tf_spans_new(f.n, f.max_pending);
    f.rel = tf_release_new(f.rel_cap, f.budget);
    bool ok = f.ring && f.sp && f.rel;
    if (ok)
        check_all(&f);
    while (ok && in.left > 0) {
        uint8_t op = next_byte(&in);
        switch (op >> 4) {
        case 0: case 1: case 2: case 3: case 4:
            /* One row: the low bits flip markers 0-3, a second byte flips 4-7 when asked;
             * then drain the detector and release what is due, as the daemon does on
             * every frame (unless bit 0x20 says to leave that for later ops). */
            f.mask ^= (uint8_t)(op & 0x0f);
            if (op & 0x40)
                f.mask ^= (uint8_t)(next_byte(&in) & 0xf0);
            ok = push_row(&f, FRAME_NS);
            if (ok && !(op & 0x20)) {
                drain_all(&f);
                release_all_due(&f);
            }
            break;
        case 5: case 6: {
            /* A run of rows with one pattern, long enough to wrap the ring and fill the
             * scheduler; released after each row when the low bit says so. */
            uint32_t n = 1 + (uint32_t)next_byte(&in) % 120;
            f.mask = (uint8_t)((op & 0x0e) * 0x11u);
            for (uint32_t i = 0; ok && i < n; i++) {
                ok = push_row(&f, FRAME_NS);
                drain_all(&f);
                if (op & 1)
                    release_all_due(&f);
            }
            break;
        }
        case 7:
            drain_one(&f);
            break;
        case 8:
            drain_all(&f);
            break;
        case 9: {
            /* The daemon finishes a fill (or gives one up). */
            uint8_t b = next_byte(&in);
            if (f.n_daemon)
                finalize(&f, b % f.n_daemon, (uint8_t)(b / MAX_DAEMON));
            if (op & 1)
                release_all_due(&f);
            break;
        }
        case 10: {
            /* Time passes: a little, a lot, or up to the scheduler's deadline. */
            uint8_t b = next_byte(&in);
            uint64_t dt;
            if (op & 1)
                dt = (uint64_t)b * 1000 * (op & 2 ? UINT64_C(1000000) : 1);
            else {
                uint64_t d = tf_release_deadline(f.rel);
                dt = d != UINT64_MAX && d > f.now ? d - f.now - (b & 1) : 0;
            }
            /* The clock is monotonic and never reaches the end of uint64. */
            if (dt < (UINT64_C(1) << 62) - f.now)
                f.now += dt;
            break;
        }
        case 11:
            /* A config reload with a new latency budget. */
            f.budget = budget_of(next_byte(&in));
            tf_release_set_budget(f.rel, f.budget);
            break;
        case 12:
            release_one(&f);
            break;
        case 13:
            release_all_due(&f);
            break;
        case 14:
            ok = redefine(&f, op & 1);
            break;
        default:
            push_bad(&f, next_byte(&in));
            break;
        }
        if (ok)
            check_all(&f);
    }

    /* The end: the daemon stops, everything held leaves FLUSH, and the counters add up. */
    if (ok && redefine(&f, true)) {
        check_all(&f);
        uint64_t sum = 0;
        for (int i = 0; i < TF_RELEASE_N_REASONS; i++)
            sum += f.released[i];
        CHECK(sum == f.pushed);
    }
    tf_release_free(f.rel);
    tf_spans_free(f.sp);
    tf_ring_free(f.ring);
    return 0;
}
