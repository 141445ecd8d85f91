/* The per-body frame ring: fixed power-of-two slots, seq-indexed, oldest overwritten. */
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_ring.h"

struct tf_ring {
    uint32_t n_markers;
    uint64_t cap, mask;
    uint64_t next; /* seq of the next push */
    float *xyz;    /* cap * n_markers * 3 */
    uint8_t *flags; /* cap * n_markers */
    int32_t *iframe;
    uint64_t *arrival_ns;
    int32_t last_iframe;
    tf_ring_counters c;
    char *body_name;
    char **names; /* n_markers entries or NULL */
    double rate_hz;
};

uint64_t tf_ring_capacity_for(double seconds, double rate_hz) {
    double n = seconds * rate_hz;
    /* The negated comparison also rejects NaN. */
    if (!(n > 0) || !(n <= (double)TF_RING_MAX_CAPACITY))
        return 0;
    uint64_t want = (uint64_t)n;
    if ((double)want < n)
        want++;
    uint64_t cap = 1;
    while (cap < want)
        cap <<= 1;
    return cap;
}

tf_ring *tf_ring_new(uint32_t n_markers, uint64_t capacity) {
    if (n_markers > TF_MAX_MARKERS || capacity == 0 || capacity > TF_RING_MAX_CAPACITY)
        return NULL;
    uint64_t cap = 1;
    while (cap < capacity)
        cap <<= 1;
    /* With both limits above the largest array is 2^30 * 1000 * 12 bytes, which fits a
     * 64-bit size_t; a 32-bit one is checked here. */
    size_t per = (size_t)n_markers * 3;
    if (per && (size_t)cap > SIZE_MAX / sizeof(float) / per)
        return NULL;
    tf_ring *r = calloc(1, sizeof(*r));
    if (!r)
        return NULL;
    size_t nx = (size_t)cap * per, nf = (size_t)cap * n_markers;
    r->xyz = malloc((nx ? nx : 1) * sizeof(float));
    r->flags = malloc(nf ? nf : 1);
    r->iframe = malloc((size_t)cap * sizeof(*r->iframe));
    r->arrival_ns = malloc((size_t)cap * sizeof(*r->arrival_ns));
    if (!r->xyz || !r->flags || !r->iframe || !r->arrival_ns) {
        tf_ring_free(r);
        return NULL;
    }
    /* Touch every page now: memory the kernel maps lazily would cost the live path a page
     * fault every few rows until the ring first wraps (measured: ~50 us on one frame in
     * seven at 120 Hz on a VM), which is exactly the latency the ring must not add. */
    memset(r->xyz, 0xff, (nx ? nx : 1) * sizeof(float));
    memset(r->flags, 0, nf ? nf : 1);
    memset(r->iframe, 0, (size_t)cap * sizeof(*r->iframe));
    memset(r->arrival_ns, 0, (size_t)cap * sizeof(*r->arrival_ns));
    r->n_markers = n_markers;
    r->cap = cap;
    r->mask = cap - 1;
    return r;
}

static void free_info(char *body, char **names, uint32_t n) {
    if (names)
        for (uint32_t m = 0; m < n; m++)
            free(names[m]);
    free(names);
    free(body);
}

void tf_ring_free(tf_ring *r) {
    if (!r)
        return;
    free(r->xyz);
    free(r->flags);
    free(r->iframe);
    free(r->arrival_ns);
    free_info(r->body_name, r->names, r->n_markers);
    free(r);
}

static char *dup_str(const char *s) {
    size_t n = strlen(s) + 1;
    char *c = malloc(n);
    if (c)
        memcpy(c, s, n);
    return c;
}

int tf_ring_set_info(tf_ring *r, const char *body_name, const char *const *marker_names,
                     double rate_hz) {
    char *body = dup_str(body_name ? body_name : "body");
    char **names = NULL;
    bool ok = body != NULL;
    if (ok && marker_names) {
        names = calloc(r->n_markers ? r->n_markers : 1, sizeof(*names));
        ok = names != NULL;
        for (uint32_t m = 0; ok && m < r->n_markers; m++)
            if (marker_names[m] && !(names[m] = dup_str(marker_names[m])))
                ok = false;
    }
    if (!ok) {
        free_info(body, names, r->n_markers);
        return TF_E_NOMEM;
    }
    free_info(r->body_name, r->names, r->n_markers);
    r->body_name = body;
    r->names = names;
    r->rate_hz = rate_hz;
    return 0;
}

uint32_t tf_ring_markers(const tf_ring *r) { return r->n_markers; }
uint64_t tf_ring_capacity(const tf_ring *r) { return r->cap; }
uint64_t tf_ring_count(const tf_ring *r) { return r->next < r->cap ? r->next : r->cap; }
uint64_t tf_ring_oldest_seq(const tf_ring *r) { return r->next - tf_ring_count(r); }
uint64_t tf_ring_newest_seq(const tf_ring *r) { return r->next ? r->next - 1 : TF_SEQ_NONE; }
uint64_t tf_ring_next_seq(const tf_ring *r) { return r->next; }
const tf_ring_counters *tf_ring_stats(const tf_ring *r) { return &r->c; }

bool tf_ring_holds(const tf_ring *r, uint64_t seq) {
    return seq < r->next && seq >= tf_ring_oldest_seq(r);
}

/* Compares the new iFrame with the previous one; the first frame has nothing to compare. */
static void count_iframe(tf_ring *r, int32_t iframe) {
    if (r->next > 0) {
        int64_t d = (int64_t)iframe - (int64_t)r->last_iframe;
        if (d > 1) {
            r->c.iframe_gaps++;
            r->c.iframe_skipped += (uint64_t)(d - 1);
        } else if (d == 0) {
            r->c.iframe_repeats++;
        } else if (d < 0) {
            r->c.iframe_backward++;
        }
    }
    r->last_iframe = iframe;
}

int tf_ring_push(tf_ring *r, const float *xyz, const uint8_t *flags, int32_t iframe,
                 uint64_t now_ns, uint64_t *ret_seq) {
    uint64_t seq = r->next;
    size_t slot = (size_t)(seq & r->mask);
    size_t per = (size_t)r->n_markers * 3;
    float *dx = r->xyz + slot * per;
    uint8_t *df = r->flags + slot * r->n_markers;
    if (per)
        memcpy(dx, xyz, per * sizeof(float));
    if (flags) {
        if (r->n_markers)
            memcpy(df, flags, r->n_markers);
    } else {
        for (uint32_t m = 0; m < r->n_markers; m++)
            df[m] = dx[3 * m] != dx[3 * m] ? TF_MF_MISSING : 0;
    }
    r->iframe[slot] = iframe;
    r->arrival_ns[slot] = now_ns;
    if (seq >= r->cap)
        r->c.overwritten++;
    count_iframe(r, iframe);
    r->next = seq + 1;
    r->c.pushed = r->next;
    if (ret_seq)
        *ret_seq = seq;
    return 0;
}

int tf_ring_push_body(tf_ring *r, const tf_body_frame *b, bool has_flags, int32_t iframe,
                      uint64_t now_ns, uint64_t *ret_seq) {
    if (b->n_markers != r->n_markers || (r->n_markers && !b->xyz) ||
        (has_flags && r->n_markers && !b->flags))
        return TF_E_ARG;
    return tf_ring_push(r, b->xyz, has_flags ? b->flags : NULL, iframe, now_ns, ret_seq);
}

int tf_ring_push_frame(tf_ring *r, const tf_frame *f, uint32_t body, uint64_t now_ns,
                       uint64_t *ret_seq) {
    if (body >= f->n_bodies || body >= TF_MAX_BODIES)
        return TF_E_ARG;
    return tf_ring_push_body(r, &f->bodies[body], (f->tags & TF_HAS_FLAGS) != 0, f->iframe,
                             now_ns, ret_seq);
}

bool tf_ring_get(const tf_ring *r, uint64_t seq, tf_ring_row *ret) {
    if (!tf_ring_holds(r, seq))
        return false;
    size_t slot = (size_t)(seq & r->mask);
    ret->xyz = r->xyz + slot * r->n_markers * 3;
    ret->flags = r->flags + slot * r->n_markers;
    ret->iframe = r->iframe[slot];
    ret->arrival_ns = r->arrival_ns[slot];
    return true;
}

const float *tf_ring_marker(const tf_ring *r, uint64_t seq, uint32_t m) {
    if (m >= r->n_markers || !tf_ring_holds(r, seq))
        return NULL;
    return r->xyz + ((size_t)(seq & r->mask) * r->n_markers + m) * 3;
}

int tf_ring_window(const tf_ring *r, uint64_t from_seq, uint64_t to_seq, tf_take *ret) {
    if (from_seq > to_seq)
        return TF_E_ARG;
    if (!tf_ring_holds(r, from_seq) || !tf_ring_holds(r, to_seq))
        return TF_E_NOTFOUND;
    uint64_t n = to_seq - from_seq + 1; /* <= capacity <= 2^30, so it fits uint32 */
    tf_take t;
    tf_take_init(&t);
    int rc = tf_take_alloc(&t, (uint32_t)n, r->n_markers);
    if (rc < 0)
        return rc;
    const char *bname = r->body_name ? r->body_name : "body";
    t.bodies = malloc(sizeof(*t.bodies));
    if (t.bodies) {
        t.bodies[0] = (tf_take_body){.name = dup_str(bname), .first = 0, .count = r->n_markers};
        t.n_bodies = 1;
    }
    if (!t.bodies || !t.bodies[0].name)
        rc = TF_E_NOMEM;
    for (uint32_t m = 0; rc == 0 && r->names && m < r->n_markers; m++)
        if (r->names[m] && !(t.names[m] = dup_str(r->names[m])))
            rc = TF_E_NOMEM;
    if (rc < 0) {
        tf_take_done(&t);
        return rc;
    }
    t.rate_hz = r->rate_hz;
    memcpy(t.units, "mm", 3);
    t.first_frame = r->iframe[from_seq & r->mask];
    /* The range may wrap around the end of the slots: copy it in at most two pieces. */
    size_t row = (size_t)r->n_markers * 3;
    uint64_t done = 0;
    while (done < n && row) {
        uint64_t slot = (from_seq + done) & r->mask;
        uint64_t piece = r->cap - slot;
        if (piece > n - done)
            piece = n - done;
        memcpy(t.xyz + (size_t)done * row, r->xyz + (size_t)slot * row,
               (size_t)piece * row * sizeof(float));
        done += piece;
    }
    *ret = t;
    return 0;
}

long tf_ring_write_marker(tf_ring *r, uint32_t m, uint64_t from_seq, uint32_t count,
                          const float *xyz, uint8_t set_flags) {
    if (m >= r->n_markers || (count && !xyz))
        return TF_E_ARG;
    if (from_seq > r->next || count > r->next - from_seq)
        return TF_E_NOTFOUND;
    uint64_t oldest = tf_ring_oldest_seq(r);
    long written = 0;
    for (uint32_t i = 0; i < count; i++) {
        uint64_t seq = from_seq + i;
        if (seq < oldest)
            continue;
        size_t slot = (size_t)(seq & r->mask);
        memcpy(r->xyz + (slot * r->n_markers + m) * 3, xyz + (size_t)i * 3, 3 * sizeof(float));
        uint8_t *f = &r->flags[slot * r->n_markers + m];
        *f = (uint8_t)((*f & ~TF_MF_MISSING) | set_flags);
        written++;
    }
    return written;
}
