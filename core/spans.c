/* The span detector: per-marker missing runs over ring rows, a pending queue, counters. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_spans.h"

/* Where each marker stands. FRESH: no row seen since creation or tf_spans_finish(), so a
 * missing row opens a leading span. LOST: its span was overwritten and it has not been seen
 * since, so its missing rows belong to no span. */
enum marker_state { M_FRESH, M_VISIBLE, M_MISSING, M_LOST };

struct tf_spans {
    uint32_t n_markers;
    uint8_t *mstate;   /* enum marker_state per marker */
    tf_span *open;     /* per marker; meaningful when mstate is M_MISSING */
    uint32_t n_open;
    tf_span *queue;    /* ring buffer of qcap ended spans */
    size_t qcap, qhead, qlen;
    bool started;      /* a row has been seen since creation or finish */
    uint64_t next_seq; /* the seq the next update must have once started */
    uint64_t next_id;
    tf_spans_counters c;
};

static const char *const state_names[] = {
#define TF_SPAN_STATE_TEXT(name, text) text,
    TF_SPAN_STATE_MAP(TF_SPAN_STATE_TEXT)
#undef TF_SPAN_STATE_TEXT
};
static const char *const reason_names[] = {
#define TF_SPAN_REASON_TEXT(name, text) text,
    TF_SPAN_REASON_MAP(TF_SPAN_REASON_TEXT)
#undef TF_SPAN_REASON_TEXT
};
static const char *const bin_names[] = {
#define TF_SPAN_BIN_TEXT(name, upto, text) text,
    TF_SPAN_BIN_MAP(TF_SPAN_BIN_TEXT)
#undef TF_SPAN_BIN_TEXT
};
static const uint32_t bin_upto[] = {
#define TF_SPAN_BIN_UPTO(name, upto, text) upto,
    TF_SPAN_BIN_MAP(TF_SPAN_BIN_UPTO)
#undef TF_SPAN_BIN_UPTO
};

const char *tf_span_state_name(tf_span_state s) {
    return (unsigned)s < TF_SPAN_N_STATES ? state_names[s] : NULL;
}
const char *tf_span_reason_name(tf_span_reason r) {
    return (unsigned)r < TF_SPAN_N_REASONS ? reason_names[r] : NULL;
}
const char *tf_span_bin_name(tf_span_bin b) {
    return (unsigned)b < TF_SPAN_N_BINS ? bin_names[b] : NULL;
}

tf_span_bin tf_span_bin_of(uint32_t length) {
    unsigned b = 0;
    while (b + 1 < TF_SPAN_N_BINS && length > bin_upto[b])
        b++;
    return (tf_span_bin)b;
}

tf_spans *tf_spans_new(uint32_t n_markers, size_t max_pending) {
    if (n_markers > TF_MAX_MARKERS || max_pending > SIZE_MAX / sizeof(tf_span))
        return NULL;
    tf_spans *sp = calloc(1, sizeof(*sp));
    if (!sp)
        return NULL;
    sp->mstate = calloc(n_markers ? n_markers : 1, 1);
    sp->open = calloc(n_markers ? n_markers : 1, sizeof(*sp->open));
    sp->queue = calloc(max_pending ? max_pending : 1, sizeof(*sp->queue));
    if (!sp->mstate || !sp->open || !sp->queue) {
        tf_spans_free(sp);
        return NULL;
    }
    sp->n_markers = n_markers;
    sp->qcap = max_pending;
    sp->next_id = 1;
    return sp;
}

void tf_spans_free(tf_spans *sp) {
    if (!sp)
        return;
    free(sp->mstate);
    free(sp->open);
    free(sp->queue);
    free(sp);
}

/* Puts an ended span on the queue, or counts it as dropped. */
static void enqueue(tf_spans *sp, tf_span *s) {
    if (sp->qlen == sp->qcap) {
        sp->c.overflow++;
        sp->c.overflow_samples += s->length;
        if (s->state == TF_SPAN_CLOSED) {
            s->state = TF_SPAN_RELEASED_UNFILLED;
            s->reason = TF_SPAN_R_QUEUE_FULL;
            s->final_ns = s->close_ns;
            sp->c.released[TF_SPAN_R_QUEUE_FULL]++;
        }
        return;
    }
    sp->queue[(sp->qhead + sp->qlen) % sp->qcap] = *s;
    sp->qlen++;
    sp->c.queued++;
}

/* Ends marker m's open span as released with `reason`. */
static void release_open(tf_spans *sp, uint32_t m, tf_span_reason reason, uint64_t now_ns) {
    tf_span *s = &sp->open[m];
    s->state = TF_SPAN_RELEASED_UNFILLED;
    s->reason = reason;
    s->close_ns = now_ns;
    s->final_ns = now_ns;
    sp->c.released[reason]++;
    sp->n_open--;
    enqueue(sp, s);
}

int tf_spans_update(tf_spans *sp, const tf_ring *ring, uint64_t seq, uint64_t now_ns) {
    if (tf_ring_markers(ring) != sp->n_markers)
        return TF_E_ARG;
    if (sp->started ? seq != sp->next_seq : seq < sp->next_seq)
        return TF_E_ARG;
    tf_ring_row row;
    if (!tf_ring_get(ring, seq, &row))
        return TF_E_NOTFOUND;

    /* Overwrite first: a span whose first row has gone cannot be filled any more, and its
     * marker's missing rows from here on are counted as lost rather than tracked. */
    if (sp->n_open) {
        uint64_t oldest = tf_ring_oldest_seq(ring);
        for (uint32_t m = 0; m < sp->n_markers; m++) {
            if (sp->mstate[m] != M_MISSING || sp->open[m].t1 >= oldest)
                continue;
            sp->c.overwritten++;
            release_open(sp, m, TF_SPAN_R_OVERWRITTEN, now_ns);
            sp->mstate[m] = M_LOST;
        }
    }

    for (uint32_t m = 0; m < sp->n_markers; m++) {
        float x = row.xyz[3 * m];
        bool missing = x != x;
        tf_span *s = &sp->open[m];
        switch ((enum marker_state)sp->mstate[m]) {
        case M_FRESH:
        case M_VISIBLE:
            if (!missing) {
                sp->mstate[m] = M_VISIBLE;
                break;
            }
            *s = (tf_span){
                .id = sp->next_id++,
                .marker = m,
                .t1 = seq,
                .t2 = seq,
                .iframe1 = row.iframe,
                .iframe2 = row.iframe,
                .length = 1,
                .leading = sp->mstate[m] == M_FRESH,
                .state = TF_SPAN_OPEN,
                .reason = TF_SPAN_R_NONE,
                .open_ns = now_ns,
            };
            sp->c.opened++;
            if (s->leading)
                sp->c.leading++;
            sp->n_open++;
            sp->mstate[m] = M_MISSING;
            break;
        case M_MISSING:
            if (missing) {
                s->t2 = seq;
                s->iframe2 = row.iframe;
                s->length++;
                break;
            }
            s->close_ns = now_ns;
            sp->c.closed++;
            sp->c.hist[tf_span_bin_of(s->length)]++;
            sp->n_open--;
            sp->mstate[m] = M_VISIBLE;
            if (s->leading) {
                s->state = TF_SPAN_RELEASED_UNFILLED;
                s->reason = TF_SPAN_R_LEADING;
                s->final_ns = now_ns;
                sp->c.released[TF_SPAN_R_LEADING]++;
            } else {
                s->state = TF_SPAN_CLOSED;
            }
            enqueue(sp, s);
            break;
        case M_LOST:
            if (missing)
                sp->c.lost++;
            else
                sp->mstate[m] = M_VISIBLE;
            break;
        }
        if (missing)
            sp->c.missing++;
    }
    sp->c.rows++;
    sp->started = true;
    sp->next_seq = seq + 1;
    return 0;
}

void tf_spans_finish(tf_spans *sp, uint64_t now_ns) {
    for (uint32_t m = 0; m < sp->n_markers; m++) {
        if (sp->mstate[m] == M_MISSING) {
            sp->c.trailing++;
            release_open(sp, m, TF_SPAN_R_TRAILING, now_ns);
        }
        sp->mstate[m] = M_FRESH;
    }
    sp->started = false;
}

size_t tf_spans_pending(const tf_spans *sp) { return sp->qlen; }

const tf_span *tf_spans_pending_at(const tf_spans *sp, size_t i) {
    if (i >= sp->qlen)
        return NULL;
    return &sp->queue[(sp->qhead + i) % sp->qcap];
}

bool tf_spans_take(tf_spans *sp, tf_span *ret) {
    if (sp->qlen == 0)
        return false;
    *ret = sp->queue[sp->qhead];
    sp->qhead = (sp->qhead + 1) % sp->qcap;
    sp->qlen--;
    return true;
}

uint32_t tf_spans_open_count(const tf_spans *sp) { return sp->n_open; }

const tf_span *tf_spans_open_at(const tf_spans *sp, uint32_t m) {
    if (m >= sp->n_markers || sp->mstate[m] != M_MISSING)
        return NULL;
    return &sp->open[m];
}

uint64_t tf_spans_oldest_open_t1(const tf_spans *sp) {
    uint64_t t1 = TF_SEQ_NONE;
    for (uint32_t m = 0; sp->n_open && m < sp->n_markers; m++)
        if (sp->mstate[m] == M_MISSING && sp->open[m].t1 < t1)
            t1 = sp->open[m].t1;
    return t1;
}

uint32_t tf_spans_markers(const tf_spans *sp) { return sp->n_markers; }
const tf_spans_counters *tf_spans_stats(const tf_spans *sp) { return &sp->c; }

int tf_spans_set_filled(tf_spans *sp, tf_span *span, uint64_t now_ns) {
    if (span->state != TF_SPAN_CLOSED)
        return TF_E_ARG;
    span->state = TF_SPAN_FILLED;
    span->final_ns = now_ns;
    sp->c.filled++;
    return 0;
}

int tf_spans_release(tf_spans *sp, tf_span *span, tf_span_reason reason, uint64_t now_ns) {
    if (span->state != TF_SPAN_CLOSED || reason == TF_SPAN_R_NONE ||
        (unsigned)reason >= TF_SPAN_N_REASONS)
        return TF_E_ARG;
    span->state = TF_SPAN_RELEASED_UNFILLED;
    span->reason = reason;
    span->final_ns = now_ns;
    sp->c.released[reason]++;
    return 0;
}

/* ceil(k * max(L, 1)) capped, as tf_fill_window() computes its side, at least 1. */
static uint64_t context_side(const tf_span *span, double k, uint32_t context_max_frames) {
    double len = (double)(span->t2 - span->t1);
    double side = k * (len > 1 ? len : 1);
    if (context_max_frames && side > context_max_frames)
        side = context_max_frames;
    /* A NaN or negative k asks for no context beyond the seam row. */
    if (!(side > 1))
        return 1;
    if (side > (double)TF_RING_MAX_CAPACITY)
        return TF_RING_MAX_CAPACITY;
    return (uint64_t)ceil(side);
}

uint64_t tf_span_context_after(const tf_span *span, double k, uint32_t context_max_frames) {
    return context_side(span, k, context_max_frames);
}

bool tf_spans_context_ready(const tf_span *span, uint64_t newest_seq, double k,
                            uint32_t context_max_frames) {
    if (span->state == TF_SPAN_OPEN || newest_seq == TF_SEQ_NONE)
        return false;
    uint64_t need = context_side(span, k, context_max_frames);
    return newest_seq >= span->t2 && newest_seq - span->t2 >= need;
}

int tf_spans_window(const tf_span *span, const tf_ring *ring, double k,
                    uint32_t context_max_frames, uint64_t *ret_from, uint64_t *ret_to) {
    if (span->t1 == 0 || !tf_ring_holds(ring, span->t1 - 1) ||
        !tf_ring_holds(ring, span->t2 + 1))
        return TF_E_NOTFOUND;
    uint64_t side = context_side(span, k, context_max_frames);
    uint64_t oldest = tf_ring_oldest_seq(ring), newest = tf_ring_newest_seq(ring);
    uint64_t from = span->t1 - oldest >= side ? span->t1 - side : oldest;
    uint64_t to = newest - span->t2 >= side ? span->t2 + side : newest;
    *ret_from = from;
    *ret_to = to;
    return 0;
}
