/* The corrected channel's release scheduler: which held frames may go out now. */
#ifndef TF_RELEASE_H
#define TF_RELEASE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* The corrected channel sends frames in the order they arrived, each once. A frame waits
 * while a span over it is not final (open, waiting for its context, or being filled), but
 * never longer than the latency budget: then it goes out as it is, and the fill that lands
 * later travels as a PATCH.
 *
 * Frames are held here by seq (the ring's row number, tf_ring.h: consecutive, one per
 * accepted frame) with their arrival time and an opaque item (the daemon's encoded frame;
 * the scheduler never looks at it). The caller describes the spans with one number,
 * hold_from: the smallest t1 of every span that is not final, or TF_RELEASE_NONE when
 * every span is final. Because frames leave in order, that one number is enough: a frame
 * at or after hold_from cannot leave before the frame at hold_from does, whether or not a
 * span covers it.
 *
 * The oldest held frame (the head) is due, and leaves with its reason, when
 *   - head seq < hold_from:                      FINAL  (every span over it is final)
 *   - now_ns - arrival_ns >= budget_ns:          BUDGET (it waited the latency budget)
 *   - the scheduler holds `capacity` frames:     FULL   (more arrived than it was sized for)
 * checked in that order. tf_release_flush() empties it (FLUSH: the stream's definitions
 * changed or the daemon stops).
 *
 * Counters add up (the tests and the fuzzer check it after every call):
 *   pushed == held + released[FINAL] + released[BUDGET] + released[FULL] + released[FLUSH]
 *
 * No clock (now_ns is passed in), no logging, no allocation after tf_release_new(). */

#define TF_RELEASE_NONE UINT64_MAX
/* The largest capacity accepted (32 bytes a frame: 2 GiB). */
#define TF_RELEASE_MAX_CAPACITY ((size_t)1 << 26)

/* X(NAME, "name") */
#define TF_RELEASE_REASON_MAP(X)                                         \
    X(FINAL, "final")   /* every span over it was final */              \
    X(BUDGET, "budget") /* it waited the latency budget */              \
    X(FULL, "full")     /* the scheduler was full */                    \
    X(FLUSH, "flush")   /* flushed: new definitions or shutdown */

typedef enum tf_release_reason {
#define TF_RELEASE_REASON_ENUM(name, text) TF_RELEASE_##name,
    TF_RELEASE_REASON_MAP(TF_RELEASE_REASON_ENUM)
#undef TF_RELEASE_REASON_ENUM
        TF_RELEASE_N_REASONS
} tf_release_reason;

/* "final", "budget", ...; NULL when out of range. */
const char *tf_release_reason_name(tf_release_reason r);

typedef struct tf_release_item {
    uint64_t seq;
    uint64_t arrival_ns;
    void *item;
    tf_release_reason reason; /* why it left (set by tf_release_next / tf_release_flush) */
} tf_release_item;

typedef struct tf_release_counters {
    uint64_t pushed;
    uint64_t released[TF_RELEASE_N_REASONS];
    uint64_t held_max;        /* the most frames held at once */
    uint64_t wait_max_ns;     /* the longest a released frame waited (release now - arrival) */
} tf_release_counters;

typedef struct tf_release tf_release;

/* A scheduler holding up to `capacity` frames (1 .. TF_RELEASE_MAX_CAPACITY) for at most budget_ns each. NULL
 * on a bad argument or no memory. */
tf_release *tf_release_new(size_t capacity, uint64_t budget_ns);
void tf_release_free(tf_release *r); /* accepts NULL */

/* A new latency budget (a config reload); it applies to the frames already held too. */
void tf_release_set_budget(tf_release *r, uint64_t budget_ns);
uint64_t tf_release_budget(const tf_release *r);

/* Holds frame seq. The first push after tf_release_new() or tf_release_reset() may have
 * any seq but TF_RELEASE_NONE; after that each must be the previous + 1. Returns 0; TF_E_ARG
 * (nothing held) for a seq out of order; TF_E_FULL when `capacity` frames are held (call tf_release_next
 * first: a full scheduler's head is always due). */
int tf_release_push(tf_release *r, uint64_t seq, uint64_t arrival_ns, void *item);

/* Pops the head into *ret when it is due (see above): true; false (ret untouched) when
 * nothing is held or the head must wait. */
bool tf_release_next(tf_release *r, uint64_t hold_from, uint64_t now_ns, tf_release_item *ret);

/* Pops the head whatever its state, with reason FLUSH: true, or false when empty. Call it
 * until it returns false to empty the scheduler. */
bool tf_release_flush(tf_release *r, uint64_t now_ns, tf_release_item *ret);

/* Forgets the seq order after a flush, so the next push may start anywhere (the rings are
 * rebuilt at seq 0 when the definitions change). TF_E_ARG when frames are still held. */
int tf_release_reset(tf_release *r);

/* Frames held now, and the oldest one's seq (TF_RELEASE_NONE when none is held). */
size_t tf_release_held(const tf_release *r);
uint64_t tf_release_head(const tf_release *r);
/* The seq the next push must have; TF_RELEASE_NONE before the first push after new or
 * reset. */
uint64_t tf_release_next_seq(const tf_release *r);
/* True when frame seq is below tf_release_next_seq() and not held: it has left, or it came
 * before the first push (which the daemon never asks about: its seqs start at 0). False
 * for everything after a reset until the next push. A clock that steps back never makes a
 * frame due by the budget. */
bool tf_release_was_released(const tf_release *r, uint64_t seq);
/* When the head becomes due by the budget: its arrival + budget_ns (saturating); UINT64_MAX
 * when nothing is held. The daemon sets its timer to this. */
uint64_t tf_release_deadline(const tf_release *r);
const tf_release_counters *tf_release_stats(const tf_release *r);

#endif
