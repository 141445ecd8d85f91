/* The per-body frame ring: the last N frames of one body's markers, allocated once. */
#ifndef TF_RING_H
#define TF_RING_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "tf_sdk2.h"
#include "tf_take.h"

/* A ring holds, for each of its `capacity` slots, n_markers x (x, y, z) float32 (NaN =
 * missing), n_markers flag bytes (TF_MF_*), the upstream iFrame and the arrival time.
 *
 * Rows are addressed by a sequence number (seq) that the ring assigns on push: the first
 * frame accepted is seq 0 and every push adds one, so seq counts accepted frames and never
 * jumps or repeats, whatever the upstream iFrame does. Row seq lives in slot
 * seq & (capacity - 1). The capacity is a power of two.
 *
 * Overwrite: the ring never refuses a push. When it is full, a push overwrites the oldest
 * row (seq - capacity), which from then on is gone: tf_ring_get() and tf_ring_window()
 * refuse it. Callers that still need an old row (an open span, a fill window) must check
 * tf_ring_oldest_seq() first. This keeps the live path from ever waiting on a consumer.
 *
 * The upstream iFrame is stored beside each row and compared with the previous push: a
 * forward jump of more than one is a gap (frames dropped upstream or on the way), the same
 * iFrame again is a repeat, a smaller one is a backward jump. These are counted, never
 * hidden, and the frame is accepted all the same (the ring does not judge, it records).
 *
 * Nothing here allocates after tf_ring_new() except tf_ring_set_info() (set-up) and
 * tf_ring_window() (which builds a take for a fill job to own). */

#define TF_SEQ_NONE UINT64_MAX
/* The largest capacity accepted, in frames (2^30: over 100 days at 120 Hz). */
#define TF_RING_MAX_CAPACITY (UINT64_C(1) << 30)

typedef struct tf_ring tf_ring;

typedef struct tf_ring_counters {
    uint64_t pushed;          /* frames accepted; equals the next seq */
    uint64_t overwritten;     /* rows lost off the oldest end */
    uint64_t iframe_gaps;     /* events: iFrame jumped forward by more than one */
    uint64_t iframe_skipped;  /* frames those jumps skipped, in total */
    uint64_t iframe_repeats;  /* iFrame equal to the previous frame's */
    uint64_t iframe_backward; /* iFrame smaller than the previous frame's */
} tf_ring_counters;

/* One row, pointing into the ring: valid until the row is overwritten. */
typedef struct tf_ring_row {
    const float *xyz;    /* 3 * n_markers */
    const uint8_t *flags; /* n_markers */
    int32_t iframe;
    uint64_t arrival_ns;
} tf_ring_row;

/* The smallest power of two >= ceil(seconds * rate_hz), at least 1; 0 when the product is
 * not finite, not positive or above TF_RING_MAX_CAPACITY. 120 s at 120 Hz gives 16384. */
uint64_t tf_ring_capacity_for(double seconds, double rate_hz);

/* A ring of n_markers (0 .. TF_MAX_MARKERS) with room for `capacity` frames, rounded up to
 * a power of two (1 .. TF_RING_MAX_CAPACITY). NULL on a bad argument or out of memory. */
tf_ring *tf_ring_new(uint32_t n_markers, uint64_t capacity);
void tf_ring_free(tf_ring *r); /* accepts NULL */

/* Names and rate, copied, for the takes tf_ring_window() builds. marker_names may be NULL
 * (the window's names stay NULL), as may body_name ("body"). Set-up time only: it
 * allocates. Returns 0 or TF_E_NOMEM (the old info kept). */
int tf_ring_set_info(tf_ring *r, const char *body_name, const char *const *marker_names,
                     double rate_hz);

uint32_t tf_ring_markers(const tf_ring *r);
uint64_t tf_ring_capacity(const tf_ring *r);
/* Rows held now: min(pushed, capacity). */
uint64_t tf_ring_count(const tf_ring *r);
/* The oldest seq still held; equals tf_ring_next_seq() when the ring is empty. */
uint64_t tf_ring_oldest_seq(const tf_ring *r);
/* The newest seq pushed, or TF_SEQ_NONE when nothing has been pushed. */
uint64_t tf_ring_newest_seq(const tf_ring *r);
/* The seq the next push will get (= frames accepted so far). */
uint64_t tf_ring_next_seq(const tf_ring *r);
bool tf_ring_holds(const tf_ring *r, uint64_t seq);
const tf_ring_counters *tf_ring_stats(const tf_ring *r);

/* Push one frame of this body from plain arrays: xyz holds 3 * n_markers floats (NaN =
 * missing), copied bit for bit. flags (n_markers bytes) are stored as given; when NULL each
 * marker gets TF_MF_MISSING if its x is NaN, else 0. Overwrites the oldest row when full.
 * Sets *ret_seq (may be NULL) and returns 0. Never allocates. */
int tf_ring_push(tf_ring *r, const float *xyz, const uint8_t *flags, int32_t iframe,
                 uint64_t now_ns, uint64_t *ret_seq);
/* The same from a decoded body: its flags are used when has_flags (the frame carried tag
 * 102). TF_E_ARG, with nothing pushed, when the body's marker count is not the ring's. */
int tf_ring_push_body(tf_ring *r, const tf_body_frame *b, bool has_flags, int32_t iframe,
                      uint64_t now_ns, uint64_t *ret_seq);
/* The same from a whole frame: body index `body`, iFrame f->iframe, flags when f->tags has
 * TF_HAS_FLAGS. TF_E_ARG when the frame has no such body or its marker count differs. */
int tf_ring_push_frame(tf_ring *r, const tf_frame *f, uint32_t body, uint64_t now_ns,
                       uint64_t *ret_seq);

/* Row seq: true and *ret filled, or false (ret untouched) when it was overwritten or has
 * not been pushed yet. */
bool tf_ring_get(const tf_ring *r, uint64_t seq, tf_ring_row *ret);
/* Marker m's 3 floats at row seq, or NULL (overwritten, not pushed, m out of range). */
const float *tf_ring_marker(const tf_ring *r, uint64_t seq, uint32_t m);

/* Rows from_seq .. to_seq (inclusive) as a fresh take of one body for a fill job to own:
 * row i of the take is seq from_seq + i, bit for bit (NaN payloads kept). The take gets the
 * ring's names, body name and rate (tf_ring_set_info), units "mm" (SDK2 streams millimetres)
 * and first_frame = the iFrame of from_seq. Returns 0, TF_E_ARG when from_seq > to_seq,
 * TF_E_NOTFOUND when any row of the range is overwritten or not pushed yet, TF_E_NOMEM.
 * *ret is untouched on failure; free it with tf_take_done(). */
int tf_ring_window(const tf_ring *r, uint64_t from_seq, uint64_t to_seq, tf_take *ret);

/* Writes a fill back: marker m on rows from_seq .. from_seq + count - 1 gets the 3 * count
 * floats of xyz, and its flag byte becomes (old & ~TF_MF_MISSING) | set_flags. Rows
 * already overwritten are skipped (their part of xyz unused); rows not pushed yet make it
 * fail. Returns the number of rows written, or TF_E_ARG / TF_E_NOTFOUND (nothing written). */
long tf_ring_write_marker(tf_ring *r, uint32_t m, uint64_t from_seq, uint32_t count,
                          const float *xyz, uint8_t set_flags);

#endif
