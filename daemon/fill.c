/* takefilld's corrected channel: solo takes, closed spans to fills (spline at once, long
 * ones as jobs on the libuv thread pool), the release of held frames and late PATCHes. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "daemon.h"
#include "tf_error.h"
#include "tf_fill.h"
#include "tf_release.h"

/* Spans the filler may own at once (waiting for context, queued, running, or filled with
 * frames still held); a span beyond it is released unfilled, reason queue_full. */
#define MAX_OWNED 4096
/* Solo take files larger than this are refused (a 10-minute 120 Hz take of 100 markers in
 * TRC is about 60 MB). */
#define MAX_SOLO_FILE (256u * 1024u * 1024u)

/* A solo take as loaded from one config entry. Shared by reference with the jobs that use
 * it, so a reload can replace it while they run; only the loop thread touches refs. */
typedef struct solo_take {
    unsigned refs;
    tf_take take;       /* in millimetres, as the stream */
} solo_take;

/* The fill's view of one body of the current definitions. */
typedef enum { BODY_SAME_TAKE, BODY_SOLO, BODY_OFF } body_mode;
static const char *const body_mode_names[] = {"same_take", "solo", "off"};

typedef struct body_fill {
    body_mode mode;
    const tf_config_solo *entry; /* the config entry for this body, or NULL */
    solo_take *solo;             /* BODY_SOLO: the take (a reference) */
    int32_t *b_map;              /* BODY_SOLO: solo marker per body marker, or -1 */
    uint32_t mapped;
    char reason[240];
} body_fill;

/* One config solo entry's load result (index as in cfg.solo). */
typedef struct solo_slot {
    solo_take *take;             /* NULL when it could not be read */
    char error[240];
} solo_slot;

/* FS_DONE is final: FILLED or RELEASED_UNFILLED (finish() is the one place that sets it). */
typedef enum { FS_CONTEXT, FS_QUEUED, FS_RUNNING, FS_DONE } fs_state;

/* A closed span, owned from its close until its last frame has left on the corrected
 * channel. */
typedef struct fspan {
    struct fspan *next, *qnext;
    tf_filler *f;
    uint32_t body, generation;
    tf_span span;
    uint64_t hist;               /* its history record index */
    fs_state st;
    bool orphan;                 /* the definitions changed while its job ran */
    bool filled;                 /* the fill succeeded: xyz holds it */
    bool delivered;              /* delay_ms recorded */
    tf_fill_method method;
    uint8_t flag;                /* TF_MF_SOLO or TF_MF_INTERP */
    /* the job: owns its window and a reference to the solo take */
    uv_work_t work;
    tf_take window;
    uint64_t from;               /* seq of the window's row 0 */
    solo_take *solo;
    int32_t *b_map;
    tf_fill_params p;
    float *xyz;                  /* 3 * length */
    tf_fill_report rep;
    int code;
    uint64_t ready_ns, start_ns, end_ns;
} fspan;

struct tf_filler {
    tf_daemon *d;
    tf_release *rel;
    uv_timer_t timer;
    bool timer_open;
    uint64_t timer_due;          /* when the timer is set to fire; UINT64_MAX = stopped */
    bool closing;
    void (*done)(tf_daemon *d);
    size_t n_solo;
    solo_slot *solo;             /* per cfg.solo entry */
    body_fill bodies[TF_MAX_BODIES];
    uint32_t n_bodies;
    tf_fill_method method;
    fspan *owned;                /* in order of closing */
    size_t n_owned, n_final;     /* of them, final (waiting for their frames to leave) */
    /* Summaries of the owned list, so a frame costs O(1) when nothing is due: the smallest
     * t1 of the non-final ones (recomputed when one turns final), the smallest seq at which
     * a span waiting for context is ready, and the smallest t2 of the final ones. */
    uint64_t hold_min, ready_min, final_min_t2;
    bool hold_dirty;
    fspan *qhead, *qtail;        /* waiting for a worker */
    uint32_t running, queued;
    uint32_t in_pool;            /* jobs whose after_work has not run (incl. orphans) */
    tf_frame *scratch;           /* for frames that get fills written in */
    tf_patch patch;
    /* figures */
    uint64_t jobs_done, jobs_failed, jobs_waited, overflow, orphans, spline_done;
    uint64_t filled_by[TF_FILL_N_METHODS];
    double compute_sum_ms, compute_max_ms, delay_sum_ms, delay_max_ms;
    uint64_t n_compute, n_delay;
    tf_ratelimit rl_fail, rl_overflow;
};

static tf_dlog *flog(tf_filler *f) { return &f->d->log; }

/* ---- solo takes ---- */

static void solo_unref(solo_take *s) {
    if (s && --s->refs == 0) {
        tf_take_done(&s->take);
        free(s);
    }
}

static solo_take *solo_ref(solo_take *s) {
    if (s)
        s->refs++;
    return s;
}

/* Reads one solo take file, in millimetres. NULL with `error` set when it cannot. */
static solo_take *solo_load(const char *path, char *error, size_t cap) {
    FILE *fp = fopen(path, "rb");
    if (!fp) {
        snprintf(error, cap, "cannot open %s: %s", path, strerror(errno));
        return NULL;
    }
    uint8_t *buf = NULL;
    size_t len = 0, room = 0;
    bool too_big = false;
    for (;;) {
        if (len == room) {
            if (room >= MAX_SOLO_FILE) {
                too_big = true;
                break;
            }
            size_t nroom = room ? room * 2 : 65536;
            uint8_t *p = realloc(buf, nroom);
            if (!p)
                break;
            buf = p;
            room = nroom;
        }
        size_t n = fread(buf + len, 1, room - len, fp);
        len += n;
        if (n == 0)
            break;
    }
    bool read_error = ferror(fp) != 0;
    fclose(fp);
    solo_take *s = NULL;
    if (too_big || read_error || len == room) {
        snprintf(error, cap, "cannot read %s: %s", path,
                 too_big ? "larger than 256 MiB" : read_error ? "read error" : "out of memory");
    } else if (!(s = calloc(1, sizeof(*s)))) {
        snprintf(error, cap, "cannot read %s: out of memory", path);
    } else {
        tf_parse_err err;
        memset(&err, 0, sizeof(err));
        tf_take_init(&s->take);
        int r = tf_take_read(&s->take, buf, len, path, &err);
        if (r < 0) {
            if (err.line > 0)
                snprintf(error, cap, "%s line %ld: %s", path, err.line, err.msg);
            else if (err.offset >= 0)
                snprintf(error, cap, "%s byte %ld: %s", path, err.offset, err.msg);
            else
                snprintf(error, cap, "%s: %s", path, err.msg[0] ? err.msg : tf_strerror(r));
            tf_take_done(&s->take);
            free(s);
            s = NULL;
        } else if (s->take.n_frames < 3 || s->take.n_markers == 0) {
            snprintf(error, cap, "%s holds %u frames of %u markers: too little for a solo take",
                     path, s->take.n_frames, s->take.n_markers);
            tf_take_done(&s->take);
            free(s);
            s = NULL;
        } else {
            double mm = tf_units_to_mm(s->take.units);
            if (mm != 1.0) {
                size_t n = (size_t)s->take.n_frames * s->take.n_markers * 3;
                for (size_t i = 0; i < n; i++)
                    s->take.xyz[i] = (float)(s->take.xyz[i] * mm);
                snprintf(s->take.units, sizeof(s->take.units), "mm");
            }
            s->refs = 1;
        }
    }
    free(buf);
    return s;
}

static void solo_slots_free(solo_slot *slots, size_t n) {
    for (size_t i = 0; slots && i < n; i++)
        solo_unref(slots[i].take);
    free(slots);
}

/* Loads every solo take of the config; failures are kept as reasons, never fatal. */
static int solo_slots_load(tf_filler *f, solo_slot **ret, size_t *ret_n) {
    const tf_config *c = &f->d->cfg;
    solo_slot *slots = calloc(c->n_solo ? c->n_solo : 1, sizeof(*slots));
    if (!slots)
        return TF_E_NOMEM;
    for (size_t i = 0; i < c->n_solo; i++) {
        slots[i].take = solo_load(c->solo[i].file, slots[i].error, sizeof(slots[i].error));
        if (slots[i].take)
            tf_log(flog(f), TF_LOG_INFO, TF_LG_MATCH,
                   "solo take for body %s: %s (%u frames, %u markers, %.6g Hz)", c->solo[i].body,
                   c->solo[i].file, slots[i].take->take.n_frames,
                   slots[i].take->take.n_markers, slots[i].take->take.rate_hz);
        else
            tf_log(flog(f), TF_LOG_WARN, TF_LG_MATCH,
                   "solo take for body %s not loaded, long gaps of the body stay unfilled: %s",
                   c->solo[i].body, slots[i].error);
    }
    *ret = slots;
    *ret_n = c->n_solo;
    return 0;
}

/* The solo marker for a stream marker name: its map entry's file name, or the same name;
 * in the solo body of the same name when there is one, else anywhere in the take. */
static long solo_find(const tf_take *t, const char *body, const char *name) {
    for (uint32_t k = 0; k < t->n_bodies; k++) {
        if (strcmp(t->bodies[k].name, body) != 0)
            continue;
        for (uint32_t j = t->bodies[k].first; j < t->bodies[k].first + t->bodies[k].count; j++)
            if (t->names[j] && strcmp(t->names[j], name) == 0)
                return j;
    }
    return tf_take_find(t, name);
}

static void body_fill_clear(body_fill *bf) {
    solo_unref(bf->solo);
    free(bf->b_map);
    memset(bf, 0, sizeof(*bf));
}

/* Maps body b of the definitions onto its solo take, deciding the body's mode. */
static void body_map(tf_filler *f, uint32_t b) {
    tf_daemon *d = f->d;
    body_fill *bf = &f->bodies[b];
    body_fill_clear(bf);
    const tf_bodydef *bd = &d->defs.bodies[b];
    size_t k = 0;
    while (k < d->cfg.n_solo && strcmp(d->cfg.solo[k].body, bd->name) != 0)
        k++;
    if (k == d->cfg.n_solo || k >= f->n_solo) {
        bf->mode = BODY_SAME_TAKE;
        snprintf(bf->reason, sizeof(bf->reason), "no solo take configured for the body");
        return;
    }
    const tf_config_solo *e = &d->cfg.solo[k];
    bf->entry = e;
    bf->mode = BODY_OFF;
    if (!f->solo[k].take) {
        snprintf(bf->reason, sizeof(bf->reason), "%s", f->solo[k].error);
        return;
    }
    const tf_take *t = &f->solo[k].take->take;
    bf->b_map = malloc((bd->n_markers ? bd->n_markers : 1) * sizeof(*bf->b_map));
    if (!bf->b_map) {
        snprintf(bf->reason, sizeof(bf->reason), "out of memory");
        return;
    }
    /* An explicit map entry that names no marker of the file is a config error; a stream
     * marker the file lacks under its own name only loses the solo fill. */
    char missing[160] = "";
    uint32_t n_missing = 0;
    for (uint32_t i = 0; i < bd->n_markers; i++) {
        const char *want = bd->markers[i];
        bool explicit = false;
        for (size_t j = 0; j < e->n_markers; j++)
            if (strcmp(e->markers[j].stream, bd->markers[i]) == 0) {
                want = e->markers[j].file;
                explicit = true;
            }
        long m = solo_find(t, bd->name, want);
        bf->b_map[i] = (int32_t)m;
        if (m >= 0) {
            bf->mapped++;
            continue;
        }
        if (explicit) {
            snprintf(bf->reason, sizeof(bf->reason),
                     "%s has no marker '%s' (the map of stream marker '%s')", e->file, want,
                     bd->markers[i]);
            free(bf->b_map);
            bf->b_map = NULL;
            bf->mapped = 0;
            return;
        }
        if (n_missing++ < 4) {
            size_t used = strlen(missing);
            snprintf(missing + used, sizeof(missing) - used, "%s%s", used ? ", " : "", want);
        }
    }
    if (bf->mapped == 0) {
        snprintf(bf->reason, sizeof(bf->reason),
                 "none of the %u markers of body %s is in %s: the markers do not match",
                 bd->n_markers, bd->name, e->file);
        free(bf->b_map);
        bf->b_map = NULL;
        return;
    }
    bf->mode = BODY_SOLO;
    bf->solo = solo_ref(f->solo[k].take);
    if (n_missing)
        snprintf(bf->reason, sizeof(bf->reason),
                 "%u of %u markers are not in %s (%s%s): those get same-take fills", n_missing,
                 bd->n_markers, e->file, missing, n_missing > 4 ? ", ..." : "");
    else
        snprintf(bf->reason, sizeof(bf->reason), "all %u markers found in %s", bd->n_markers,
                 e->file);
}

static void bodies_map(tf_filler *f) {
    tf_daemon *d = f->d;
    for (uint32_t b = 0; b < f->n_bodies; b++)
        body_fill_clear(&f->bodies[b]);
    f->n_bodies = d->have_defs ? d->defs.n_bodies : 0;
    for (uint32_t b = 0; b < f->n_bodies; b++) {
        body_map(f, b);
        const body_fill *bf = &f->bodies[b];
        tf_log(flog(f), bf->mode == BODY_OFF ? TF_LOG_WARN : TF_LOG_INFO, TF_LG_MATCH,
               "body %s: fill %s: %s", d->defs.bodies[b].name, body_mode_names[bf->mode],
               bf->reason);
    }
}

/* ---- life cycle ---- */

static tf_fill_method config_method(const tf_daemon *d) {
    tf_fill_method m = TF_FILL_AUTO;
    tf_fill_method_parse(d->cfg.fill.method, &m); /* the config checked the name */
    return m;
}

/* Room for a latency budget's worth of frames at up to four times the configured rate. */
static size_t release_capacity(const tf_daemon *d) {
    double rate = d->upstream_rate_hz > d->cfg.ring.rate_hz ? d->upstream_rate_hz
                                                              : d->cfg.ring.rate_hz;
    double n = d->cfg.fill.latency_budget_s * rate * 4 + 1024;
    return n > (double)TF_RELEASE_MAX_CAPACITY ? TF_RELEASE_MAX_CAPACITY : (size_t)n;
}

static uint64_t budget_ns(const tf_daemon *d) {
    return (uint64_t)llround(d->cfg.fill.latency_budget_s * 1e9);
}

static void on_timer(uv_timer_t *t);

int tf_filler_new(tf_daemon *d, tf_filler **ret) {
    tf_filler *f = calloc(1, sizeof(*f));
    if (!f)
        return TF_E_NOMEM;
    f->d = d;
    f->rel = tf_release_new(release_capacity(d), budget_ns(d));
    f->scratch = tf_frame_new();
    tf_patch_init(&f->patch);
    f->method = config_method(d);
    f->timer_due = UINT64_MAX;
    f->hold_min = f->ready_min = f->final_min_t2 = UINT64_MAX;
    f->rl_fail = (tf_ratelimit)TF_RATELIMIT_INIT(10ull * 1000000000ull, 10);
    f->rl_overflow = (tf_ratelimit)TF_RATELIMIT_INIT(10ull * 1000000000ull, 3);
    int r = f->rel && f->scratch ? solo_slots_load(f, &f->solo, &f->n_solo) : TF_E_NOMEM;
    if (r == 0)
        r = uv_timer_init(d->loop, &f->timer); /* last: nothing after it can fail */
    if (r < 0) {
        solo_slots_free(f->solo, f->n_solo);
        tf_release_free(f->rel);
        tf_frame_free(f->scratch);
        free(f);
        return r;
    }
    f->timer_open = true;
    f->timer.data = f;
    *ret = f;
    return 0;
}

/* ---- spans ---- */

static tf_span_record *record_of(tf_filler *f, const fspan *fs) {
    tf_span_record *r = tf_daemon_span_record(f->d, fs->hist);
    return r && r->span.id == fs->span.id && r->body == fs->body &&
                   r->generation == fs->generation
               ? r
               : NULL;
}

/* Copies the span's state (and, once final, its fill) into its history record. */
static void record_update(tf_filler *f, const fspan *fs) {
    tf_span_record *r = record_of(f, fs);
    if (!r)
        return;
    r->span = fs->span;
    tf_span_fill *o = &r->fill;
    if (fs->st != FS_DONE)
        return;
    const tf_fill_report *rep = &fs->rep;
    o->method = fs->filled ? (int)rep->method : -1;
    o->code = fs->code;
    for (int i = 0; i < 4; i++)
        o->refs[i] = (uint32_t)i < rep->n_refs ? rep->refs[i] : -1;
    o->sigma = rep->sigma;
    o->corr_rate = rep->corr_rate;
    o->seam_jump = fs->filled ? rep->seam_jump : NAN;
    o->residual = rep->residual;
    o->compute_ms = (double)(fs->end_ns - fs->start_ns) / 1e6;
    o->queue_ms = (double)(fs->start_ns - fs->ready_ns) / 1e6;
    snprintf(o->why, sizeof(o->why), "%s", rep->why);
}

/* The smallest t1 of every span that is not final: open in a detector, or owned here and
 * not final yet. Frames from it on wait (tf_release.h). */
static uint64_t hold_from(tf_filler *f) {
    uint64_t h = TF_RELEASE_NONE;
    tf_daemon *d = f->d;
    for (uint32_t b = 0; d->have_defs && b < d->defs.n_bodies; b++) {
        const tf_spans *sp = d->bodies[b].spans;
        if (sp && tf_spans_open_count(sp)) {
            uint64_t t1 = tf_spans_oldest_open_t1(sp);
            if (t1 < h)
                h = t1;
        }
    }
    if (f->hold_dirty) {
        f->hold_dirty = false;
        f->hold_min = UINT64_MAX;
        for (const fspan *fs = f->owned; fs; fs = fs->next)
            if (fs->st != FS_DONE && fs->span.t1 < f->hold_min)
                f->hold_min = fs->span.t1;
    }
    return f->hold_min < h ? f->hold_min : h;
}

/* Has frame seq left on the corrected channel already? */
static bool released(tf_filler *f, uint64_t seq) { return tf_release_was_released(f->rel, seq); }

/* The span's corrected values have reached the clients: record how long after its close. */
static void deliver(tf_filler *f, fspan *fs, uint64_t now) {
    if (fs->delivered)
        return;
    fs->delivered = true;
    double ms = fs->span.close_ns && now > fs->span.close_ns
                    ? (double)(now - fs->span.close_ns) / 1e6
                    : 0;
    if (fs->filled) {
        f->delay_sum_ms += ms;
        f->n_delay++;
        if (ms > f->delay_max_ms)
            f->delay_max_ms = ms;
    }
    tf_span_record *r = record_of(f, fs);
    if (r)
        r->fill.delay_ms = ms;
}

/* Sends the part of a fresh fill whose frames have already left, as PATCH messages, one
 * per run of consecutive upstream iFrames (a PATCH names a first iFrame and a count). */
static void send_patches(tf_filler *f, fspan *fs) {
    tf_daemon *d = f->d;
    const tf_ring *ring = d->bodies[fs->body].ring;
    uint64_t t1 = fs->span.t1, t2 = fs->span.t2;
    uint64_t s = t1;
    while (s <= t2 && released(f, s)) {
        tf_ring_row row;
        if (!tf_ring_get(ring, s, &row)) {
            s++; /* overwritten: the clients have moved on */
            continue;
        }
        int32_t first = row.iframe;
        uint64_t e = s;
        tf_ring_row next;
        while (e + 1 <= t2 && released(f, e + 1) && tf_ring_get(ring, e + 1, &next) &&
               next.iframe == (int32_t)((uint32_t)first + (uint32_t)(e + 1 - s)))
            e++;
        int32_t count = (int32_t)(e - s + 1);
        tf_patch *p = &f->patch;
        if (tf_patch_reserve(p, count) == 0) {
            p->body = (int32_t)fs->body;
            p->marker = (int32_t)fs->span.marker;
            p->first_iframe = first;
            p->count = count;
            memcpy(p->xyz, fs->xyz + (size_t)(s - t1) * 3, (size_t)count * 3 * sizeof(float));
            memset(p->flags, fs->flag, (size_t)count);
            long n = tf_patch_size(p);
            tf_msgbuf *buf = n > 0 ? tf_msgbuf_new((size_t)n) : NULL;
            long w = buf ? tf_patch_encode(p, buf->data, buf->cap) : -1;
            if (w > 0) {
                buf->len = (size_t)w;
                tf_downstream_patch(d->down, buf);
                d->counters.patches_sent++;
                tf_span_record *r = record_of(f, fs);
                if (r)
                    r->fill.patched = true;
            }
            tf_msgbuf_unref(buf);
        }
        s = e + 1;
    }
}

/* Makes a span final: FILLED or RELEASED_UNFILLED in its detector, and recorded. A fill
 * whose frames already left goes out as PATCH. */
static void finish(tf_filler *f, fspan *fs, tf_span_reason reason, uint64_t now) {
    tf_daemon *d = f->d;
    tf_spans *sp = d->bodies[fs->body].spans;
    fs->st = FS_DONE;
    f->n_final++;
    f->hold_dirty = true;
    if (fs->span.t2 < f->final_min_t2)
        f->final_min_t2 = fs->span.t2;
    if (fs->filled)
        tf_spans_set_filled(sp, &fs->span, now);
    else
        tf_spans_release(sp, &fs->span, reason, now);
    record_update(f, fs);
    if (fs->filled) {
        f->filled_by[fs->rep.method < TF_FILL_N_METHODS ? fs->rep.method : TF_FILL_AUTO]++;
        if (released(f, fs->span.t1))
            send_patches(f, fs);
    }
    if (released(f, fs->span.t2))
        deliver(f, fs, now);
}

/* The fill's window for a span, copied out of the ring, and its parameters. */
static int take_window(tf_filler *f, fspan *fs) {
    tf_daemon *d = f->d;
    const tf_ring *ring = d->bodies[fs->body].ring;
    uint64_t from, to;
    int r = tf_spans_window(&fs->span, ring, fs->p.k, fs->p.context_max, &from, &to);
    if (r == 0)
        r = tf_ring_window(ring, from, to, &fs->window);
    if (r == 0)
        fs->from = from;
    return r;
}

/* The row whose arrival completes the span's context after t2. */
static uint64_t ready_seq(const fspan *fs) {
    return fs->span.t2 + tf_span_context_after(&fs->span, fs->p.k, fs->p.context_max);
}

static tf_fill_job job_of(fspan *fs) {
    tf_fill_job job = {
        .a = &fs->window,
        .marker = fs->span.marker,
        .t1 = (uint32_t)(fs->span.t1 - fs->from),
        .t2 = (uint32_t)(fs->span.t2 - fs->from),
        .b = fs->solo ? &fs->solo->take : NULL,
        .b_map = fs->solo ? fs->b_map : NULL,
        .p = &fs->p,
    };
    return job;
}

static uint8_t flag_of(tf_fill_method m) {
    return m == TF_FILL_SOLO || m == TF_FILL_PAPER ? TF_MF_SOLO : TF_MF_INTERP;
}

/* Runs on a worker thread: nothing here touches the loop or the daemon. */
static void work_cb(uv_work_t *w) {
    /* The pool's threads are the matcher's alone; niced, they leave the loop thread the
     * CPU, so live frames keep their timing while a long match runs. */
    static _Thread_local bool niced;
    if (!niced) {
        niced = true;
        setpriority(PRIO_PROCESS, (id_t)syscall(SYS_gettid), 10);
    }
    fspan *fs = w->data;
    fs->start_ns = uv_hrtime();
    tf_fill_job job = job_of(fs);
    fs->code = tf_fill(fs->method, &job, fs->xyz, &fs->rep);
    fs->end_ns = uv_hrtime();
}

static void fspan_free(fspan *fs) {
    tf_take_done(&fs->window);
    solo_unref(fs->solo);
    free(fs->b_map);
    free(fs->xyz);
    free(fs);
}

static void after_work(uv_work_t *w, int status);
static void release_due(tf_filler *f, uint64_t now);

/* The fill landed (or could not run): account for it and make the span final. */
static void land(tf_filler *f, fspan *fs, uint64_t now) {
    double ms = (double)(fs->end_ns - fs->start_ns) / 1e6;
    f->compute_sum_ms += ms;
    f->n_compute++;
    if (ms > f->compute_max_ms)
        f->compute_max_ms = ms;
    fs->filled = fs->code == 0;
    fs->flag = flag_of(fs->rep.method);
    if (!fs->filled) {
        f->jobs_failed++;
        tf_log_rl(flog(f), &f->rl_fail, now, TF_LOG_WARN, TF_LG_MATCH,
                  "%s:%s gap of %u frames (iFrames %d..%d) not filled: %s: %s",
                  f->d->defs.bodies[fs->body].name, f->d->defs.bodies[fs->body].markers[fs->span.marker],
                  fs->span.length, fs->span.iframe1, fs->span.iframe2, tf_strerror(fs->code),
                  fs->rep.why);
    }
    /* The window has done its work; the result stays until the frames have left. */
    tf_take_done(&fs->window);
    finish(f, fs, fs->filled ? TF_SPAN_R_NONE : TF_SPAN_R_JOB_FAILED, now);
}

static void start_jobs(tf_filler *f, uint64_t now) {
    while (f->qhead && f->running < f->d->cfg.fill.jobs_max) {
        fspan *fs = f->qhead;
        f->qhead = fs->qnext;
        if (!f->qhead)
            f->qtail = NULL;
        f->queued--;
        fs->qnext = NULL;
        if (take_window(f, fs) < 0) {
            /* Waited so long for a worker that the ring dropped its window. */
            fs->start_ns = fs->end_ns = now;
            snprintf(fs->rep.why, sizeof(fs->rep.why), "the window left the ring before a worker was free");
            finish(f, fs, TF_SPAN_R_NO_CONTEXT, now);
            continue;
        }
        fs->st = FS_RUNNING;
        fs->work.data = fs;
        if (uv_queue_work(f->d->loop, &fs->work, work_cb, after_work) < 0) {
            tf_take_done(&fs->window);
            fs->start_ns = fs->end_ns = now;
            finish(f, fs, TF_SPAN_R_JOB_FAILED, now);
            continue;
        }
        f->running++;
        f->in_pool++;
    }
}

static void after_work(uv_work_t *w, int status) {
    fspan *fs = w->data;
    tf_filler *f = fs->f;
    f->in_pool--;
    if (fs->orphan) {
        fspan_free(fs);
        if (f->closing && f->in_pool == 0 && !f->timer_open && f->done) {
            /* The timer closed first; the last job was all we were waiting for. */
            tf_daemon *d = f->d;
            void (*done)(tf_daemon *) = f->done;
            free(f);
            done(d);
        }
        return;
    }
    f->running--;
    uint64_t now = uv_hrtime();
    if (status < 0) {
        fs->code = status;
        fs->end_ns = now;
        snprintf(fs->rep.why, sizeof(fs->rep.why), "the job was cancelled");
    }
    f->jobs_done++;
    land(f, fs, now);
    start_jobs(f, now);
    release_due(f, now);
}

/* A span's context has arrived (or never will): fill it now or queue its job. */
static void dispatch(tf_filler *f, fspan *fs, uint64_t now) {
    tf_daemon *d = f->d;
    /* Copying a window (up to a few hundred kB) or a spline takes tens of microseconds:
     * the live frame this row came in must not wait behind it. */
    tf_downstream_flush(d->down);
    body_fill *bf = &f->bodies[fs->body];
    fs->ready_ns = now;
    fs->method = tf_fill_live_method(f->method, fs->span.length, d->cfg.fill.short_max);
    bool short_span = fs->span.length <= d->cfg.fill.short_max;
    if (!short_span) {
        bool need = tf_fill_method_needs_solo(fs->method);
        if (bf->mode == BODY_OFF || (need && bf->mode != BODY_SOLO)) {
            fs->start_ns = fs->end_ns = now;
            snprintf(fs->rep.why, sizeof(fs->rep.why), "%s",
                     bf->mode == BODY_OFF ? bf->reason : "the method needs a solo take");
            finish(f, fs, TF_SPAN_R_NO_SOLO, now);
            return;
        }
        if (bf->mode == BODY_SOLO) {
            fs->solo = solo_ref(bf->solo);
            size_t n = d->defs.bodies[fs->body].n_markers;
            fs->b_map = malloc((n ? n : 1) * sizeof(*fs->b_map));
            if (fs->b_map)
                memcpy(fs->b_map, bf->b_map, n * sizeof(*fs->b_map));
        }
    }
    fs->xyz = malloc((size_t)fs->span.length * 3 * sizeof(float));
    if (!fs->xyz || (fs->solo && !fs->b_map)) {
        fs->start_ns = fs->end_ns = now;
        fs->code = TF_E_NOMEM;
        finish(f, fs, TF_SPAN_R_JOB_FAILED, now);
        return;
    }
    if (short_span) {
        /* A spline over a few dozen rows: microseconds, cheaper than a thread hop. */
        if (take_window(f, fs) < 0) {
            fs->start_ns = fs->end_ns = now;
            finish(f, fs, TF_SPAN_R_NO_CONTEXT, now);
            return;
        }
        fs->start_ns = uv_hrtime();
        tf_fill_job job = job_of(fs);
        fs->code = tf_fill(fs->method, &job, fs->xyz, &fs->rep);
        fs->end_ns = uv_hrtime();
        f->spline_done++;
        land(f, fs, fs->end_ns);
        return;
    }
    fs->st = FS_QUEUED;
    if (f->running >= d->cfg.fill.jobs_max)
        f->jobs_waited++;
    if (f->qtail)
        f->qtail->qnext = fs;
    else
        f->qhead = fs;
    f->qtail = fs;
    f->queued++;
    start_jobs(f, now);
}

void tf_filler_on_span(tf_filler *f, uint32_t body, const tf_span *s, uint64_t hist,
                       uint64_t now_ns) {
    tf_daemon *d = f->d;
    tf_spans *sp = d->bodies[body].spans;
    if (s->state != TF_SPAN_CLOSED)
        return; /* already final (leading, overwritten, trailing): nothing to fill */
    fspan *fs = f->n_owned < MAX_OWNED && !f->closing ? calloc(1, sizeof(*fs)) : NULL;
    if (!fs) {
        tf_span copy = *s;
        tf_spans_release(sp, &copy, TF_SPAN_R_QUEUE_FULL, now_ns);
        tf_span_record *r = tf_daemon_span_record(d, hist);
        if (r && r->span.id == copy.id)
            r->span = copy;
        f->overflow++;
        tf_log_rl(flog(f), &f->rl_overflow, now_ns, TF_LOG_WARN, TF_LG_MATCH,
                  "%u gaps already waiting for their fill: a gap of %u frames is left unfilled",
                  (unsigned)f->n_owned, s->length);
        return;
    }
    fs->f = f;
    fs->body = body;
    fs->generation = d->generation;
    fs->span = *s;
    fs->hist = hist;
    fs->st = FS_CONTEXT;
    tf_take_init(&fs->window);
    tf_fill_report_init(&fs->rep, TF_FILL_SPLINE);
    const tf_ring *ring = d->bodies[body].ring;
    double rate = d->upstream_rate_hz > 0 ? d->upstream_rate_hz : d->cfg.ring.rate_hz;
    tf_fill_params_live(&fs->p, d->cfg.fill.k, d->cfg.fill.context_max_s, rate);
    /* Appended: the list stays in order of closing, which the release walks rely on. */
    fspan **pp = &f->owned;
    while (*pp)
        pp = &(*pp)->next;
    *pp = fs;
    f->n_owned++;
    if (!f->hold_dirty && fs->span.t1 < f->hold_min)
        f->hold_min = fs->span.t1;
    uint64_t ready = ready_seq(fs);
    if (tf_ring_newest_seq(ring) >= ready)
        dispatch(f, fs, now_ns);
    else if (ready < f->ready_min)
        f->ready_min = ready;
}

/* ---- release ---- */

/* Frees owned spans that are final and whose frames have all left. */
static void collect(tf_filler *f) {
    if (!f->n_final || !released(f, f->final_min_t2))
        return;
    f->final_min_t2 = UINT64_MAX;
    for (fspan **pp = &f->owned; *pp;) {
        fspan *fs = *pp;
        if (fs->st == FS_DONE && released(f, fs->span.t2)) {
            *pp = fs->next;
            f->n_owned--;
            f->n_final--;
            fspan_free(fs);
        } else {
            if (fs->st == FS_DONE && fs->span.t2 < f->final_min_t2)
                f->final_min_t2 = fs->span.t2;
            pp = &fs->next;
        }
    }
}

/* Sends one held frame on the corrected channel (and the relay), with the fills that
 * cover it written in. */
static void send_corrected(tf_filler *f, const tf_release_item *it, uint64_t now) {
    tf_daemon *d = f->d;
    tf_msgbuf *buf = it->item;
    if (!buf)
        return; /* it could not be encoded for the live channel either (drop_encode) */
    bool decoded = false, touched = false;
    for (fspan *fs = f->n_final ? f->owned : NULL; fs; fs = fs->next) {
        if (!fs->filled || it->seq < fs->span.t1 || it->seq > fs->span.t2)
            continue;
        if (!decoded) {
            tf_decode_err err;
            if (tf_frame_decode(f->scratch, buf->data, buf->len, &err) < 0)
                break; /* our own encoding: cannot happen; the frame goes out as it is */
            decoded = true;
        }
        tf_body_frame *bf = fs->body < f->scratch->n_bodies ? &f->scratch->bodies[fs->body] : NULL;
        if (!bf || fs->span.marker >= bf->n_markers)
            continue;
        memcpy(&bf->xyz[3 * fs->span.marker], fs->xyz + (size_t)(it->seq - fs->span.t1) * 3,
               3 * sizeof(float));
        bf->flags[fs->span.marker] =
            (uint8_t)((bf->flags[fs->span.marker] & ~TF_MF_MISSING) | fs->flag);
        touched = true;
    }
    tf_msgbuf *out = buf;
    if (touched) {
        tf_msgbuf *nb = NULL;
        f->scratch->sent_ns = uv_hrtime();
        if (tf_msgbuf_frame(f->scratch, &nb) == 0)
            out = nb;
    }
    tf_downstream_broadcast(d->down, 1, out);
    if (d->relay) {
        tf_decode_err err;
        if (decoded || tf_frame_decode(f->scratch, out->data, out->len, &err) == 0)
            tf_relay_broadcast(d->relay, f->scratch);
    }
    d->counters.frames_corrected++;
    if (out != buf)
        tf_msgbuf_unref(out);
    tf_msgbuf_unref(buf);
    /* Spans whose last frame this was have been delivered. */
    for (fspan *fs = f->n_final ? f->owned : NULL; fs; fs = fs->next)
        if (fs->st == FS_DONE && fs->span.t2 == it->seq)
            deliver(f, fs, now);
}

static void timer_set(tf_filler *f, uint64_t now) {
    if (!f->timer_open || f->closing)
        return;
    uint64_t due = tf_release_deadline(f->rel);
    if (due == f->timer_due)
        return;
    f->timer_due = due;
    if (due == UINT64_MAX) {
        uv_timer_stop(&f->timer);
        return;
    }
    /* Round up to the next millisecond: a timer that fires early would find nothing due. */
    uint64_t ms = due > now ? (due - now + 999999) / 1000000 : 0;
    uv_timer_start(&f->timer, on_timer, ms, 0);
}

static void release_due(tf_filler *f, uint64_t now) {
    tf_release_item it;
    uint64_t h = hold_from(f);
    while (tf_release_next(f->rel, h, now, &it))
        send_corrected(f, &it, now);
    collect(f); /* also spans that became final after their frames left (PATCHed) */
    timer_set(f, now);
}

static void on_timer(uv_timer_t *t) {
    tf_filler *f = t->data;
    f->timer_due = UINT64_MAX;
    release_due(f, uv_hrtime());
}

void tf_filler_on_frame(tf_filler *f, uint64_t seq, tf_msgbuf *buf, uint64_t now_ns) {
    if (!f || f->closing)
        return;
    tf_daemon *d = f->d;
    /* Spans whose context this row completes. */
    if (seq >= f->ready_min) {
        f->ready_min = UINT64_MAX;
        for (fspan *fs = f->owned; fs; fs = fs->next) {
            if (fs->st != FS_CONTEXT)
                continue;
            uint64_t ready = ready_seq(fs);
            if (seq >= ready)
                dispatch(f, fs, now_ns);
            else if (ready < f->ready_min)
                f->ready_min = ready;
        }
    }
    tf_msgbuf *held = buf ? tf_msgbuf_ref(buf) : NULL;
    int r = tf_release_push(f->rel, seq, now_ns, held);
    if (r == TF_E_FULL) {
        release_due(f, now_ns); /* a full scheduler's head is due: room for one */
        r = tf_release_push(f->rel, seq, now_ns, held);
    }
    if (r < 0) {
        /* Out of order: the ingest path numbers frames one by one, so this is a bug; the
         * frame still goes out rather than vanish. */
        tf_log(flog(f), TF_LOG_ERROR, TF_LG_FANOUT, "corrected channel: frame seq %llu: %s",
               (unsigned long long)seq, tf_strerror(r));
        if (held) {
            tf_downstream_broadcast(d->down, 1, held);
            d->counters.frames_corrected++;
            tf_msgbuf_unref(held);
        }
        return;
    }
    release_due(f, now_ns);
}

/* Every held frame goes out now (fills that landed are in them). */
static void flush(tf_filler *f, uint64_t now) {
    tf_release_item it;
    while (tf_release_flush(f->rel, now, &it))
        send_corrected(f, &it, now);
    tf_release_reset(f->rel);
    timer_set(f, now);
}

/* Drops every owned span: the queued and waiting ones are released (reason given), the
 * running ones become orphans that after_work frees. */
static void drop_owned(tf_filler *f, tf_span_reason reason, uint64_t now) {
    f->qhead = f->qtail = NULL;
    f->queued = 0;
    for (fspan *fs = f->owned, *next; fs; fs = next) {
        next = fs->next;
        if (fs->st != FS_DONE && fs->st != FS_RUNNING) {
            fs->start_ns = fs->end_ns = now;
            snprintf(fs->rep.why, sizeof(fs->rep.why), "%s",
                     f->closing || f->d->stopping ? "the daemon stopped first"
                                                  : "the definitions changed first");
            finish(f, fs, reason, now);
        }
        if (fs->st == FS_RUNNING) {
            /* Its detector is about to go: count it released here, free it later. */
            tf_spans_release(f->d->bodies[fs->body].spans, &fs->span, reason, now);
            record_update(f, fs);
            fs->orphan = true;
            f->orphans++;
            f->running--;
        } else {
            fspan_free(fs);
        }
    }
    f->owned = NULL;
    f->n_owned = f->n_final = 0;
    f->hold_min = f->ready_min = f->final_min_t2 = UINT64_MAX;
    f->hold_dirty = false;
}

void tf_filler_reset(tf_filler *f, uint64_t now_ns) {
    if (!f)
        return;
    flush(f, now_ns);
    drop_owned(f, TF_SPAN_R_ABANDONED, now_ns);
    for (uint32_t b = 0; b < f->n_bodies; b++)
        body_fill_clear(&f->bodies[b]);
    f->n_bodies = 0;
}

void tf_filler_on_defs(tf_filler *f) {
    if (f && !f->closing)
        bodies_map(f);
}

void tf_filler_on_upstream_idle(tf_filler *f, uint64_t now_ns) {
    if (!f || f->closing)
        return;
    for (fspan *fs = f->owned; fs; fs = fs->next)
        if (fs->st == FS_CONTEXT)
            dispatch(f, fs, now_ns);
    f->ready_min = UINT64_MAX;
    release_due(f, now_ns);
}

void tf_filler_reconfigure(tf_filler *f) {
    if (!f || f->closing)
        return;
    tf_daemon *d = f->d;
    solo_slot *slots = NULL;
    size_t n = 0;
    if (solo_slots_load(f, &slots, &n) < 0) {
        tf_log(flog(f), TF_LOG_ERROR, TF_LG_MATCH, "reload: no memory for the solo takes: the old ones stay");
    } else {
        /* Running jobs keep their own references to the old takes. */
        for (uint32_t b = 0; b < f->n_bodies; b++)
            body_fill_clear(&f->bodies[b]);
        solo_slots_free(f->solo, f->n_solo);
        f->solo = slots;
        f->n_solo = n;
        bodies_map(f);
    }
    f->method = config_method(d);
    tf_release_set_budget(f->rel, budget_ns(d));
    uint64_t now = uv_hrtime();
    start_jobs(f, now);
    release_due(f, now);
}

static void timer_closed(uv_handle_t *h) {
    tf_filler *f = h->data;
    f->timer_open = false;
    if (f->in_pool)
        return; /* after_work of the last job finishes the close */
    tf_daemon *d = f->d;
    void (*done)(tf_daemon *) = f->done;
    free(f);
    if (done)
        done(d);
}

void tf_filler_close(tf_filler *f, void (*done)(tf_daemon *d)) {
    if (!f || f->closing)
        return;
    uint64_t now = uv_hrtime();
    /* Jobs still queued would only delay the stop; running ones cannot be interrupted. */
    for (fspan *fs = f->owned; fs; fs = fs->next)
        if (fs->st == FS_RUNNING)
            uv_cancel((uv_req_t *)&fs->work);
    flush(f, now);
    drop_owned(f, TF_SPAN_R_ABANDONED, now);
    for (uint32_t b = 0; b < f->n_bodies; b++)
        body_fill_clear(&f->bodies[b]);
    solo_slots_free(f->solo, f->n_solo);
    f->solo = NULL;
    f->n_solo = 0;
    tf_release_free(f->rel);
    f->rel = NULL;
    tf_frame_free(f->scratch);
    f->scratch = NULL;
    tf_patch_done(&f->patch);
    f->closing = true;
    f->done = done;
    uv_close((uv_handle_t *)&f->timer, timer_closed);
}

/* ---- status ---- */

static void add_num(cJSON *o, const char *k, double v) {
    if (isfinite(v))
        cJSON_AddNumberToObject(o, k, round(v * 1000) / 1000);
    else
        cJSON_AddNullToObject(o, k);
}

cJSON *tf_filler_status(tf_filler *f, uint64_t now_ns) {
    (void)now_ns;
    tf_daemon *d = f->d;
    cJSON *o = cJSON_CreateObject();
    if (!o)
        return NULL;
    cJSON_AddStringToObject(o, "method", tf_fill_method_name(f->method));
    cJSON_AddNumberToObject(o, "short_max", d->cfg.fill.short_max);
    add_num(o, "latency_budget_s", d->cfg.fill.latency_budget_s);
    cJSON *j = cJSON_AddObjectToObject(o, "jobs");
    if (j) {
        cJSON_AddNumberToObject(j, "running", f->running);
        cJSON_AddNumberToObject(j, "queued", f->queued);
        cJSON_AddNumberToObject(j, "max", d->cfg.fill.jobs_max);
        cJSON_AddNumberToObject(j, "done", (double)f->jobs_done);
        cJSON_AddNumberToObject(j, "failed", (double)f->jobs_failed);
        cJSON_AddNumberToObject(j, "waited", (double)f->jobs_waited);
        cJSON_AddNumberToObject(j, "overflow", (double)f->overflow);
        cJSON_AddNumberToObject(j, "orphaned", (double)f->orphans);
        cJSON_AddNumberToObject(j, "spline_inline", (double)f->spline_done);
    }
    cJSON_AddNumberToObject(o, "owned_spans", (double)f->n_owned);
    const tf_release_counters *rc = f->rel ? tf_release_stats(f->rel) : NULL;
    cJSON_AddNumberToObject(o, "held_frames", f->rel ? (double)tf_release_held(f->rel) : 0);
    cJSON *rel = cJSON_AddObjectToObject(o, "released");
    for (int k = 0; rel && rc && k < TF_RELEASE_N_REASONS; k++)
        cJSON_AddNumberToObject(rel, tf_release_reason_name((tf_release_reason)k),
                                (double)rc->released[k]);
    if (rc) {
        cJSON_AddNumberToObject(o, "held_max", (double)rc->held_max);
        add_num(o, "wait_max_ms", (double)rc->wait_max_ns / 1e6);
    }
    cJSON_AddNumberToObject(o, "patches_sent", (double)d->counters.patches_sent);
    cJSON *by = cJSON_AddObjectToObject(o, "filled_by");
    for (int k = 0; by && k < TF_FILL_N_METHODS; k++)
        if (f->filled_by[k])
            cJSON_AddNumberToObject(by, tf_fill_method_name((tf_fill_method)k),
                                    (double)f->filled_by[k]);
    cJSON *c = cJSON_AddObjectToObject(o, "compute_ms");
    if (c) {
        add_num(c, "mean", f->n_compute ? f->compute_sum_ms / (double)f->n_compute : NAN);
        add_num(c, "max", f->n_compute ? f->compute_max_ms : NAN);
    }
    cJSON *dl = cJSON_AddObjectToObject(o, "delay_ms");
    if (dl) {
        add_num(dl, "mean", f->n_delay ? f->delay_sum_ms / (double)f->n_delay : NAN);
        add_num(dl, "max", f->n_delay ? f->delay_max_ms : NAN);
    }
    cJSON *bodies = cJSON_AddArrayToObject(o, "bodies");
    for (uint32_t b = 0; bodies && b < f->n_bodies && d->have_defs && b < d->defs.n_bodies; b++) {
        const body_fill *bf = &f->bodies[b];
        cJSON *e = cJSON_CreateObject();
        if (!e)
            break;
        cJSON_AddItemToArray(bodies, e);
        cJSON_AddStringToObject(e, "body", d->defs.bodies[b].name);
        if (bf->entry)
            cJSON_AddStringToObject(e, "solo_file", bf->entry->file);
        else
            cJSON_AddNullToObject(e, "solo_file");
        cJSON_AddStringToObject(e, "state", body_mode_names[bf->mode]);
        cJSON_AddStringToObject(e, "reason", bf->reason);
        cJSON_AddNumberToObject(e, "mapped", bf->mapped);
        cJSON_AddNumberToObject(e, "markers", d->defs.bodies[b].n_markers);
    }
    /* Solo entries whose body is not in the stream: say so, or a typo goes unnoticed. */
    cJSON *unused = cJSON_AddArrayToObject(o, "solo_unmatched");
    for (size_t k = 0; unused && k < d->cfg.n_solo; k++) {
        bool found = false;
        for (uint32_t b = 0; b < f->n_bodies && !found; b++)
            found = f->bodies[b].entry == &d->cfg.solo[k];
        if (!found)
            cJSON_AddItemToArray(unused, cJSON_CreateString(d->cfg.solo[k].body));
    }
    return o;
}

void tf_filler_span_json(tf_daemon *d, const tf_span_record *r, cJSON *e) {
    const tf_span_fill *o = &r->fill;
    bool current = d->have_defs && r->generation == d->generation && r->body < d->defs.n_bodies;
    if (o->method >= 0)
        cJSON_AddStringToObject(e, "method", tf_fill_method_name((tf_fill_method)o->method));
    else
        cJSON_AddNullToObject(e, "method");
    cJSON *refs = cJSON_AddArrayToObject(e, "refs");
    for (int i = 0; refs && i < 4; i++) {
        if (o->refs[i] < 0)
            continue;
        const tf_bodydef *bd = current ? &d->defs.bodies[r->body] : NULL;
        if (bd && (uint32_t)o->refs[i] < bd->n_markers)
            cJSON_AddItemToArray(refs, cJSON_CreateString(bd->markers[o->refs[i]]));
        else
            cJSON_AddItemToArray(refs, cJSON_CreateNumber(o->refs[i]));
    }
    add_num(e, "sigma", o->sigma);
    add_num(e, "corr_rate", o->corr_rate);
    add_num(e, "seam_jump", o->seam_jump);
    add_num(e, "residual", o->residual);
    add_num(e, "compute_ms", o->compute_ms);
    add_num(e, "queue_ms", o->queue_ms);
    add_num(e, "delay_ms", o->delay_ms);
    cJSON_AddBoolToObject(e, "patched", o->patched);
    if (o->code < 0)
        cJSON_AddStringToObject(e, "error", tf_error_name(o->code));
    cJSON_AddStringToObject(e, "why", o->why);
}
