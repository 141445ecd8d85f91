/* The span detector: per marker of one body, the runs of frames where it is missing. */
#ifndef TF_SPANS_H
#define TF_SPANS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "tf_ring.h"

/* Each marker runs a small state machine over the ring's rows, fed one row per push by
 * tf_spans_update():
 *
 *   visible --missing--> open span (t1 = this seq)       missing: x is NaN, the same test
 *   open    --missing--> the span grows (t2 = this seq)  as tf_take_missing()
 *   open    --visible--> the span closes (t2 = the last missing seq)
 *
 * All positions are ring seqs (tf_ring.h), inclusive; t2 + 1 is the row where the marker
 * came back and t1 - 1 the last row where it was seen, so a closed interior span is exactly
 * what tf_take_gap_stats() calls a gap. Length is t2 - t1 + 1 in accepted frames; the
 * upstream iFrames of t1 and t2 are kept beside them, so a span that straddles an upstream
 * gap shows it (iframe2 - iframe1 + 1 > length).
 *
 * Where a span ends, and what it becomes (every ended span goes to the pending queue in
 * the state shown, for the daemon to drain with tf_spans_take()):
 *   - closed, marker seen before it:              CLOSED (waiting for the fill's context)
 *   - closed, missing since the detector's first row ("leading", nothing before t1 to
 *     fill from):                                 RELEASED_UNFILLED, reason LEADING
 *   - t1 overwritten in the ring while still open: RELEASED_UNFILLED, reason OVERWRITTEN,
 *     t2 = the last missing row before the overwrite. The marker then stays "lost": its
 *     missing rows until it is next seen belong to no span and are counted in `lost`.
 *   - still open at tf_spans_finish() (end of stream, bodies redefined): RELEASED_UNFILLED,
 *     reason TRAILING.
 * A CLOSED span is then the daemon's: tf_spans_set_filled() or tf_spans_release() (reasons
 * JOB_FAILED, TOO_LONG, NO_SOLO, ...) make it final and count it here.
 *
 * The queue holds max_pending spans (fixed at creation). When it is full an ended span is
 * dropped and counted (overflow, overflow_samples); a dropped CLOSED span counts as
 * released with reason QUEUE_FULL, a dropped released one keeps its reason.
 *
 * Counters add up (tests and the fuzzer check these):
 *   opened   == open now + closed + overwritten + trailing
 *   closed   == sum of hist[] (closed spans by length)
 *   queued + overflow == closed + overwritten + trailing
 *   released[LEADING] == closed leading spans, released[OVERWRITTEN] == overwritten,
 *   released[TRAILING] == trailing
 *   missing  == lost + the lengths of every span, open or ended
 *
 * No allocation after tf_spans_new(), no clock (now_ns is passed in), no logging. */

/* X(NAME, "name") */
#define TF_SPAN_STATE_MAP(X)                                               \
    X(OPEN, "open")                     /* marker still missing */         \
    X(CLOSED, "closed")                 /* marker back; fill not decided */ \
    X(FILLED, "filled")                 /* final: filled */                \
    X(RELEASED_UNFILLED, "released_unfilled") /* final: left missing, with a reason */

typedef enum tf_span_state {
#define TF_SPAN_STATE_ENUM(name, text) TF_SPAN_##name,
    TF_SPAN_STATE_MAP(TF_SPAN_STATE_ENUM)
#undef TF_SPAN_STATE_ENUM
        TF_SPAN_N_STATES
} tf_span_state;

/* X(NAME, "name"): why a span was released unfilled. */
#define TF_SPAN_REASON_MAP(X)                                                           \
    X(NONE, "none")               /* not released */                                   \
    X(LEADING, "leading")         /* missing since the first row: nothing before t1 */ \
    X(OVERWRITTEN, "overwritten") /* t1 left the ring before the span closed */       \
    X(TRAILING, "trailing")       /* still open when the stream ended */               \
    X(QUEUE_FULL, "queue_full")   /* the pending queue was full when it closed */      \
    X(JOB_FAILED, "job_failed")   /* the fill job returned an error */                 \
    X(TOO_LONG, "too_long")       /* longer than the fill accepts */                   \
    X(NO_SOLO, "no_solo")         /* no usable solo take for this body */              \
    X(NO_CONTEXT, "no_context")   /* the window around it was not in the ring */       \
    X(ABANDONED, "abandoned")     /* definitions changed or the daemon stopped first */

typedef enum tf_span_reason {
#define TF_SPAN_REASON_ENUM(name, text) TF_SPAN_R_##name,
    TF_SPAN_REASON_MAP(TF_SPAN_REASON_ENUM)
#undef TF_SPAN_REASON_ENUM
        TF_SPAN_N_REASONS
} tf_span_reason;

/* X(NAME, longest length in the bin, "label"); a bin starts after the previous one. */
#define TF_SPAN_BIN_MAP(X)                 \
    X(1, 1u, "1")                          \
    X(2_12, 12u, "2-12")                   \
    X(13_60, 60u, "13-60")                 \
    X(61_120, 120u, "61-120")              \
    X(121_600, 600u, "121-600")            \
    X(601_2400, 2400u, "601-2400")         \
    X(OVER_2400, UINT32_MAX, ">2400")

typedef enum tf_span_bin {
#define TF_SPAN_BIN_ENUM(name, upto, text) TF_SPAN_BIN_##name,
    TF_SPAN_BIN_MAP(TF_SPAN_BIN_ENUM)
#undef TF_SPAN_BIN_ENUM
        TF_SPAN_N_BINS
} tf_span_bin;

/* "open", "overwritten", "2-12"; NULL when out of range. */
const char *tf_span_state_name(tf_span_state s);
const char *tf_span_reason_name(tf_span_reason r);
const char *tf_span_bin_name(tf_span_bin b);
/* The bin a span of `length` frames (>= 1) falls in. */
tf_span_bin tf_span_bin_of(uint32_t length);

typedef struct tf_span {
    uint64_t id;              /* 1, 2, ... in order of opening, unique per detector */
    uint32_t marker;          /* index in the body */
    uint64_t t1, t2;          /* seqs, inclusive; while open t2 is the newest missing row */
    int32_t iframe1, iframe2; /* upstream iFrames of t1 and t2 */
    uint32_t length;          /* t2 - t1 + 1 */
    bool leading;             /* missing since the detector's first row */
    tf_span_state state;
    tf_span_reason reason;    /* NONE unless RELEASED_UNFILLED */
    uint64_t open_ns;         /* arrival of row t1 (the now_ns of that update) */
    uint64_t close_ns;        /* when it ended (closed, overwritten, finished); 0 while open */
    uint64_t final_ns;        /* when it became FILLED or RELEASED_UNFILLED; 0 before */
} tf_span;

typedef struct tf_spans_counters {
    uint64_t rows;             /* rows processed */
    uint64_t missing;          /* missing samples seen (rows x markers) */
    uint64_t lost;             /* of them, in no span (after an overwrite, until seen) */
    uint64_t opened, closed, leading, overwritten, trailing;
    uint64_t queued;           /* ended spans put on the pending queue */
    uint64_t overflow;         /* ended spans dropped because the queue was full */
    uint64_t overflow_samples; /* their samples */
    uint64_t filled;
    uint64_t released[TF_SPAN_N_REASONS]; /* released unfilled, by reason; [NONE] stays 0 */
    uint64_t hist[TF_SPAN_N_BINS];        /* closed spans by length */
} tf_spans_counters;

typedef struct tf_spans tf_spans;

/* A detector for n_markers (0 .. TF_MAX_MARKERS) with a queue of max_pending ended spans
 * (0 is allowed: every ended span then overflows). NULL on a bad argument or no memory. */
tf_spans *tf_spans_new(uint32_t n_markers, size_t max_pending);
void tf_spans_free(tf_spans *sp); /* accepts NULL */

/* Feeds row `seq` of `ring` (normally the one just pushed) to every marker. The first row
 * after tf_spans_new() or tf_spans_finish() may be any seq at or after the next expected
 * one; after that rows must come one by one (seq == the previous + 1), so no sample is
 * skipped. Before reading the row, open spans whose t1 the ring no longer holds are
 * released OVERWRITTEN. Returns 0; TF_E_ARG (nothing changed) for a ring of another marker
 * count or an out-of-order seq; TF_E_NOTFOUND when the ring does not hold the row. */
int tf_spans_update(tf_spans *sp, const tf_ring *ring, uint64_t seq, uint64_t now_ns);

/* Ends the stream: every open span is released TRAILING (close_ns = now_ns) and queued;
 * the next row starts afresh (a marker missing on it opens a leading span). */
void tf_spans_finish(tf_spans *sp, uint64_t now_ns);

/* Ended spans waiting on the queue, oldest first. */
size_t tf_spans_pending(const tf_spans *sp);
/* The i-th oldest pending span, or NULL when i >= tf_spans_pending(). */
const tf_span *tf_spans_pending_at(const tf_spans *sp, size_t i);
/* Pops the oldest pending span into *ret: true, or false (ret untouched) when empty. */
bool tf_spans_take(tf_spans *sp, tf_span *ret);

/* Open spans: how many, and marker m's (NULL when m is not missing in a span). */
uint32_t tf_spans_open_count(const tf_spans *sp);
const tf_span *tf_spans_open_at(const tf_spans *sp, uint32_t m);
/* The smallest t1 of the open spans, or TF_SEQ_NONE when none is open: rows from it on
 * may still change (a release scheduler holds them). */
uint64_t tf_spans_oldest_open_t1(const tf_spans *sp);
uint32_t tf_spans_markers(const tf_spans *sp);
const tf_spans_counters *tf_spans_stats(const tf_spans *sp);

/* A CLOSED span taken from the queue becomes FILLED (final_ns = now_ns) and is counted.
 * TF_E_ARG when it is not CLOSED. */
int tf_spans_set_filled(tf_spans *sp, tf_span *span, uint64_t now_ns);
/* A CLOSED span becomes RELEASED_UNFILLED with `reason` (not NONE) and is counted under
 * it. TF_E_ARG when it is not CLOSED or the reason is NONE or out of range. */
int tf_spans_release(tf_spans *sp, tf_span *span, tf_span_reason reason, uint64_t now_ns);

/* The fill's context after t2, in rows, computed as tf_fill_window() does: side =
 * k * max(t2 - t1, 1), capped at context_max_frames (0 = no cap), rounded up; at least 1
 * (the visible row t2 + 1 that the seam needs). */
uint64_t tf_span_context_after(const tf_span *span, double k, uint32_t context_max_frames);
/* True when the span is CLOSED or later and newest_seq >= t2 + tf_span_context_after(),
 * so the window after t2 that the fill needs has arrived. False for an open span. */
bool tf_spans_context_ready(const tf_span *span, uint64_t newest_seq, double k,
                            uint32_t context_max_frames);
/* The ring rows a fill job needs for the span: t0 = t1 - side (rounded down) .. t3 = t2 +
 * side (rounded up), as tf_fill_window() computes them, clamped to the rows the ring holds.
 * Copy them with tf_ring_window(); the job's t1 row is then span->t1 - *ret_from.
 * Returns 0, or TF_E_NOTFOUND when t1 - 1 or t2 + 1 is not held (the seam rows). */
int tf_spans_window(const tf_span *span, const tf_ring *ring, double k,
                    uint32_t context_max_frames, uint64_t *ret_from, uint64_t *ret_to);

#endif
