/* The corrected channel's release scheduler: a fixed ring of held frames, released in order. */
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_release.h"

struct tf_release {
    tf_release_item *slot; /* cap entries, allocated once */
    size_t cap;
    size_t head;           /* slot of the oldest held frame */
    size_t held;
    uint64_t budget_ns;
    /* started: a push happened since new() or reset(), so next_seq means something. */
    bool started;
    uint64_t next_seq;
    tf_release_counters c;
};

static const char *const reason_names[TF_RELEASE_N_REASONS] = {
#define TF_RELEASE_REASON_NAME(name, text) text,
    TF_RELEASE_REASON_MAP(TF_RELEASE_REASON_NAME)
#undef TF_RELEASE_REASON_NAME
};

const char *tf_release_reason_name(tf_release_reason r) {
    return (unsigned)r < TF_RELEASE_N_REASONS ? reason_names[r] : NULL;
}

tf_release *tf_release_new(size_t capacity, uint64_t budget_ns) {
    if (capacity == 0 || capacity > TF_RELEASE_MAX_CAPACITY)
        return NULL;
    tf_release *r = calloc(1, sizeof(*r));
    if (!r)
        return NULL;
    r->slot = malloc(capacity * sizeof(*r->slot));
    if (!r->slot) {
        free(r);
        return NULL;
    }
    /* Resident from the start, as the ring is: no page faults on the frame path later. */
    memset(r->slot, 0, capacity * sizeof(*r->slot));
    r->cap = capacity;
    r->budget_ns = budget_ns;
    r->next_seq = TF_RELEASE_NONE;
    return r;
}

void tf_release_free(tf_release *r) {
    if (!r)
        return;
    free(r->slot);
    free(r);
}

void tf_release_set_budget(tf_release *r, uint64_t budget_ns) {
    if (r)
        r->budget_ns = budget_ns;
}

uint64_t tf_release_budget(const tf_release *r) { return r ? r->budget_ns : 0; }

int tf_release_push(tf_release *r, uint64_t seq, uint64_t arrival_ns, void *item) {
    /* TF_RELEASE_NONE is no frame's seq (it is the ring's TF_SEQ_NONE), and refusing it
     * keeps next_seq from wrapping to 0 after the largest seq. */
    if (!r || seq == TF_RELEASE_NONE || (r->started && seq != r->next_seq))
        return TF_E_ARG;
    if (r->held == r->cap)
        return TF_E_FULL;
    size_t at = r->head + r->held;
    if (at >= r->cap)
        at -= r->cap;
    r->slot[at] = (tf_release_item){.seq = seq, .arrival_ns = arrival_ns, .item = item};
    r->held++;
    r->started = true;
    r->next_seq = seq + 1;
    r->c.pushed++;
    if (r->held > r->c.held_max)
        r->c.held_max = r->held;
    return 0;
}

/* Removes the head with `reason` into *ret and counts it. The caller checked held > 0. */
static void pop(tf_release *r, tf_release_reason reason, uint64_t now_ns, tf_release_item *ret) {
    tf_release_item it = r->slot[r->head];
    it.reason = reason;
    r->head = r->head + 1 == r->cap ? 0 : r->head + 1;
    r->held--;
    r->c.released[reason]++;
    /* A clock that stepped back (now before arrival) counts as no wait rather than wrapping
     * to an enormous one. */
    uint64_t waited = now_ns > it.arrival_ns ? now_ns - it.arrival_ns : 0;
    if (waited > r->c.wait_max_ns)
        r->c.wait_max_ns = waited;
    *ret = it;
}

bool tf_release_next(tf_release *r, uint64_t hold_from, uint64_t now_ns, tf_release_item *ret) {
    if (!r || r->held == 0 || !ret)
        return false;
    const tf_release_item *h = &r->slot[r->head];
    tf_release_reason reason;
    if (h->seq < hold_from)
        reason = TF_RELEASE_FINAL;
    /* Written as a difference so arrival + budget never overflows; a head that arrived
     * after now_ns has waited nothing yet. */
    else if (now_ns >= h->arrival_ns && now_ns - h->arrival_ns >= r->budget_ns)
        reason = TF_RELEASE_BUDGET;
    else if (r->held == r->cap)
        reason = TF_RELEASE_FULL;
    else
        return false;
    pop(r, reason, now_ns, ret);
    return true;
}

bool tf_release_flush(tf_release *r, uint64_t now_ns, tf_release_item *ret) {
    if (!r || r->held == 0 || !ret)
        return false;
    pop(r, TF_RELEASE_FLUSH, now_ns, ret);
    return true;
}

int tf_release_reset(tf_release *r) {
    if (!r || r->held > 0)
        return TF_E_ARG;
    r->started = false;
    r->next_seq = TF_RELEASE_NONE;
    r->head = 0;
    return 0;
}

size_t tf_release_held(const tf_release *r) { return r ? r->held : 0; }

uint64_t tf_release_head(const tf_release *r) {
    return r && r->held ? r->slot[r->head].seq : TF_RELEASE_NONE;
}

uint64_t tf_release_next_seq(const tf_release *r) { return r ? r->next_seq : TF_RELEASE_NONE; }

bool tf_release_was_released(const tf_release *r, uint64_t seq) {
    /* Before the first push (or after a reset) nothing has left in the current seq order. */
    if (!r || !r->started || seq >= r->next_seq)
        return false;
    return r->held == 0 || seq < r->slot[r->head].seq;
}

uint64_t tf_release_deadline(const tf_release *r) {
    if (!r || r->held == 0)
        return UINT64_MAX;
    uint64_t a = r->slot[r->head].arrival_ns;
    return a > UINT64_MAX - r->budget_ns ? UINT64_MAX : a + r->budget_ns;
}

const tf_release_counters *tf_release_stats(const tf_release *r) { return r ? &r->c : NULL; }
