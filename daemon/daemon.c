/* takefilld's ingest path (definitions and frames into rings, span detectors and fan-out),
 * config loading and reload, and the status object the control socket serves. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "daemon.h"
#include "tf_error.h"
#include "tf_version.h"

/* Ended spans each detector can hold until the ingest path drains them (it drains after
 * every frame, so this only has to cover the markers that end a span on the same row). */
#define SPANS_PENDING 4096
#define MAX_DIFF_KEYS 64

/* Per-frame problems are logged through these: at 120 Hz one line per frame would flood
 * the journal. One daemon per process, so file-level state is enough. */
static tf_ratelimit rl_shape = TF_RATELIMIT_INIT(10ull * 1000000000ull, 5);
static tf_ratelimit rl_limits = TF_RATELIMIT_INIT(10ull * 1000000000ull, 5);
static tf_ratelimit rl_nodefs = TF_RATELIMIT_INIT(10ull * 1000000000ull, 3);
static tf_ratelimit rl_encode = TF_RATELIMIT_INIT(10ull * 1000000000ull, 3);
static tf_ratelimit rl_spans = TF_RATELIMIT_INIT(1000000000ull, 20);

/* ---- life cycle ---- */

void tf_daemon_init(tf_daemon *d, uv_loop_t *loop) {
    memset(d, 0, sizeof(*d));
    d->loop = loop;
    tf_config_init(&d->cfg);
    tf_defs_init(&d->defs);
    d->start_ns = uv_hrtime();
    tf_dlog_init(&d->log, TF_LOG_INFO);
}

/* Records an ended span; returns its history index. */
static uint64_t record_span(tf_daemon *d, uint32_t body, const tf_span *s) {
    tf_span_record *r = &d->span_hist[d->spans_ended % TF_SPAN_HISTORY];
    memset(r, 0, sizeof(*r));
    r->body = body;
    r->generation = d->generation;
    r->span = *s;
    tf_span_fill *f = &r->fill;
    f->method = -1;
    for (int i = 0; i < 4; i++)
        f->refs[i] = -1;
    f->sigma = f->corr_rate = f->seam_jump = f->residual = NAN;
    f->compute_ms = f->queue_ms = f->delay_ms = NAN;
    return d->spans_ended++;
}

tf_span_record *tf_daemon_span_record(tf_daemon *d, uint64_t index) {
    if (index >= d->spans_ended || d->spans_ended - index > TF_SPAN_HISTORY)
        return NULL;
    return &d->span_hist[index % TF_SPAN_HISTORY];
}

/* Takes every ended span off body b's queue into the history; closed ones go to the
 * filler (without one, as in `--check-config` runs, they are released NO_SOLO). */
static void drain_spans(tf_daemon *d, uint32_t b, uint64_t now_ns) {
    tf_spans *sp = d->bodies[b].spans;
    tf_span s;
    while (tf_spans_take(sp, &s)) {
        if (s.state == TF_SPAN_CLOSED && !d->filler)
            tf_spans_release(sp, &s, TF_SPAN_R_NO_SOLO, now_ns);
        uint64_t hist = record_span(d, b, &s);
        if (d->filler)
            tf_filler_on_span(d->filler, b, &s, hist, now_ns);
        if (d->log.level >= TF_LOG_DEBUG) {
            const tf_bodydef *bd = &d->defs.bodies[b];
            tf_log_rl(&d->log, &rl_spans, now_ns, TF_LOG_DEBUG, TF_LG_SPANS,
                      "%s:%s missing for %u frames (iFrames %d..%d): %s, %s", bd->name,
                      s.marker < bd->n_markers ? bd->markers[s.marker] : "?", s.length,
                      s.iframe1, s.iframe2, tf_span_state_name(s.state),
                      tf_span_reason_name(s.reason));
        }
    }
}

/* Frees every body's ring and span detector; open spans end as TRAILING first. */
static void bodies_free(tf_daemon *d, uint64_t now_ns) {
    for (uint32_t b = 0; b < TF_MAX_BODIES; b++) {
        tf_body_state *bs = &d->bodies[b];
        if (bs->spans && b < d->defs.n_bodies) {
            tf_spans_finish(bs->spans, now_ns);
            drain_spans(d, b, now_ns);
        }
        tf_spans_free(bs->spans);
        tf_ring_free(bs->ring);
        bs->spans = NULL;
        bs->ring = NULL;
    }
}

void tf_daemon_done(tf_daemon *d) {
    if (!d)
        return;
    bodies_free(d, uv_hrtime());
    tf_defs_done(&d->defs);
    tf_msgbuf_unref(d->defs_msg);
    d->defs_msg = NULL;
    tf_frame_free(d->out);
    d->out = NULL;
    tf_config_done(&d->cfg);
    free(d->config_path);
    d->config_path = NULL;
    d->have_defs = false;
}

/* ---- config ---- */

/* An error of the file itself (or of a flag) in the shape tf_config_parse reports. */
static void set_err(tf_config_err *err, int code, const char *where, const char *reason) {
    memset(err, 0, sizeof(*err));
    err->code = code;
    snprintf(err->reason, sizeof(err->reason), "%.200s", reason);
    snprintf(err->msg, sizeof(err->msg), "%.250s: %.250s", where, reason);
}

/* The whole file, at most TF_CONFIG_MAX_FILE bytes, NUL-terminated; free() it. */
static int read_config_file(const char *path, char **ret_text, size_t *ret_len,
                            tf_config_err *err) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        int e = errno;
        char why[300];
        snprintf(why, sizeof(why), "cannot open: %s", strerror(e));
        set_err(err, -e, path, why);
        return -e;
    }
    char *text = malloc(TF_CONFIG_MAX_FILE + 2);
    if (!text) {
        fclose(f);
        set_err(err, TF_E_NOMEM, path, "out of memory");
        return TF_E_NOMEM;
    }
    /* One byte more than the limit tells a file at the limit from a larger one. */
    size_t n = fread(text, 1, TF_CONFIG_MAX_FILE + 1, f);
    int rerr = ferror(f) ? errno : 0;
    fclose(f);
    if (rerr) {
        free(text);
        char why[300];
        snprintf(why, sizeof(why), "cannot read: %s", strerror(rerr));
        set_err(err, -rerr, path, why);
        return -rerr;
    }
    if (n > TF_CONFIG_MAX_FILE) {
        free(text);
        set_err(err, TF_E_TOO_LARGE, path, "larger than the 1 MiB a config may be");
        return TF_E_TOO_LARGE;
    }
    text[n] = '\0';
    *ret_text = text;
    *ret_len = n;
    return 0;
}

static int apply_overrides(const tf_daemon *d, tf_config *c, tf_config_err *err) {
    for (size_t i = 0; i < d->n_overrides; i++) {
        const tf_override *o = &d->overrides[i];
        int r;
        if (strcmp(o->path, "solo") == 0) {
            const char *eq = strchr(o->value, '=');
            char body[TF_NAME_MAX];
            if (!eq || eq == o->value || (size_t)(eq - o->value) >= sizeof(body) || !eq[1]) {
                char where[300];
                snprintf(where, sizeof(where), "--solo %.200s", o->value);
                set_err(err, TF_E_ARG, where, "expected BODY=FILE");
                return TF_E_ARG;
            }
            memcpy(body, o->value, (size_t)(eq - o->value));
            body[eq - o->value] = '\0';
            r = tf_config_add_solo(c, body, eq + 1, err);
        } else {
            r = tf_config_set(c, o->path, o->value, err);
        }
        if (r < 0)
            return r;
    }
    return 0;
}

int tf_daemon_load_config(const tf_daemon *d, const char *path, tf_config *ret,
                          tf_config_err *err) {
    tf_config c;
    tf_config_init(&c);
    int r = 0;
    if (path) {
        char *text = NULL;
        size_t len = 0;
        r = read_config_file(path, &text, &len, err);
        if (r == 0)
            r = tf_config_parse(&c, text, len, path, err);
        free(text);
    }
    if (r == 0 && d)
        r = apply_overrides(d, &c, err);
    if (r < 0) {
        tf_config_done(&c);
        return r;
    }
    /* A config owns its strings through pointers, so moving the struct moves them. */
    tf_config_done(ret);
    *ret = c;
    return 0;
}

/* "a, b, c" into out, "..." when it does not fit. */
static void join_paths(const char *const *paths, size_t n, size_t shown, char *out, size_t cap) {
    size_t used = 0;
    out[0] = '\0';
    for (size_t i = 0; i < n && i < shown; i++) {
        int w = snprintf(out + used, cap - used, "%s%s", i ? ", " : "", paths[i]);
        if (w < 0 || (size_t)w >= cap - used) {
            if (cap > 4)
                snprintf(out + cap - 4, 4, "...");
            return;
        }
        used += (size_t)w;
    }
    if (n > shown && cap - used > 5)
        snprintf(out + used, cap - used, ", ...");
}

int tf_daemon_reload(tf_daemon *d, char *why, size_t why_cap) {
    if (!d->config_path) {
        d->counters.reload_failures++;
        snprintf(why, why_cap, "nothing to reload: takefilld was started without --config");
        tf_log(&d->log, TF_LOG_WARN, TF_LG_MAIN, "reload refused: %s", why);
        return TF_E_ARG;
    }
    tf_config nc;
    memset(&nc, 0, sizeof(nc));
    tf_config_err err;
    int r = tf_daemon_load_config(d, d->config_path, &nc, &err);
    if (r < 0) {
        d->counters.reload_failures++;
        snprintf(why, why_cap, "reload refused, old config kept: %s", err.msg);
        tf_log(&d->log, TF_LOG_WARN, TF_LG_MAIN, "%s", why);
        return r;
    }
    const char *changed[MAX_DIFF_KEYS], *fixed[MAX_DIFF_KEYS];
    size_t n_changed = tf_config_diff(&d->cfg, &nc, changed, MAX_DIFF_KEYS);
    size_t n_fixed = tf_config_diff_not_live(&d->cfg, &nc, fixed, MAX_DIFF_KEYS);
    /* Keys that cannot change live keep their running values, so the config the daemon
     * shows is the one it runs with. */
    r = tf_config_keep_not_live(&nc, &d->cfg);
    if (r < 0) {
        tf_config_done(&nc);
        d->counters.reload_failures++;
        snprintf(why, why_cap, "reload refused, old config kept: out of memory");
        tf_log(&d->log, TF_LOG_WARN, TF_LG_MAIN, "%s", why);
        return r;
    }
    bool upstream_changed = false;
    size_t n_live = 0;
    const char *live[MAX_DIFF_KEYS];
    for (size_t i = 0; i < n_changed && i < MAX_DIFF_KEYS; i++) {
        bool is_fixed = false;
        for (size_t j = 0; j < n_fixed && j < MAX_DIFF_KEYS; j++)
            is_fixed |= strcmp(changed[i], fixed[j]) == 0;
        if (is_fixed)
            continue;
        live[n_live++] = changed[i];
        upstream_changed |= strncmp(changed[i], "upstream.", 9) == 0;
    }
    tf_config old = d->cfg;
    d->cfg = nc;
    /* Live keys: the log level here; downstream, limits and the fill read the config
     * where they use it; the upstream reconnects when its address changed. */
    int level = tf_log_level_parse(d->cfg.log.level);
    if (level >= 0)
        d->log.level = (tf_log_level)level;
    if (upstream_changed && d->up)
        tf_upstream_reconfigure(d->up);
    /* Before the old config goes: the filler's bodies point at its solo entries. */
    tf_filler_reconfigure(d->filler);
    tf_config_done(&old);
    d->counters.reloads++;
    char a[400], b[400];
    join_paths(live, n_live, 12, a, sizeof(a));
    join_paths(fixed, n_fixed, 12, b, sizeof(b));
    if (n_live == 0 && n_fixed == 0)
        snprintf(why, why_cap, "reloaded %s: nothing changed", d->config_path);
    else if (n_fixed == 0)
        snprintf(why, why_cap, "reloaded %s: %zu key%s changed (%s)", d->config_path, n_live,
                 n_live == 1 ? "" : "s", a);
    else
        snprintf(why, why_cap,
                 "reloaded %s: %zu key%s changed (%s); %zu need%s a restart and keep their "
                 "running values (%s)",
                 d->config_path, n_live, n_live == 1 ? "" : "s", n_live ? a : "none", n_fixed,
                 n_fixed == 1 ? "s" : "", b);
    tf_log(&d->log, TF_LOG_INFO, TF_LG_MAIN, "%s", why);
    return 0;
}

/* ---- the ingest path ---- */

static bool defs_within_limits(const tf_daemon *d, const tf_defs *defs) {
    if (defs->n_bodies > d->cfg.limits.max_bodies)
        return false;
    for (uint32_t b = 0; b < defs->n_bodies; b++)
        if (defs->bodies[b].n_markers > d->cfg.limits.max_markers)
            return false;
    return true;
}

/* One ring and span detector per body, sized from ring.seconds x ring.rate_hz. A body
 * whose allocation fails has none: its frames still go out, only the span detection and
 * (later) the fill miss them. */
static void bodies_build(tf_daemon *d) {
    uint64_t cap = tf_ring_capacity_for(d->cfg.ring.seconds, d->cfg.ring.rate_hz);
    double rate = d->upstream_rate_hz > 0 ? d->upstream_rate_hz : d->cfg.ring.rate_hz;
    for (uint32_t b = 0; b < d->defs.n_bodies; b++) {
        const tf_bodydef *bd = &d->defs.bodies[b];
        tf_body_state *bs = &d->bodies[b];
        bs->ring = tf_ring_new(bd->n_markers, cap);
        bs->spans = bs->ring ? tf_spans_new(bd->n_markers, SPANS_PENDING) : NULL;
        if (bs->ring && bs->spans &&
            tf_ring_set_info(bs->ring, bd->name, bd->markers, rate) == 0)
            continue;
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_SPANS,
               "no memory for the ring of body %s (%u markers x %llu frames): its gaps go "
               "undetected",
               bd->name, bd->n_markers, (unsigned long long)cap);
        tf_spans_free(bs->spans);
        tf_ring_free(bs->ring);
        bs->spans = NULL;
        bs->ring = NULL;
    }
}

void tf_daemon_on_defs(tf_daemon *d, const tf_defs *defs, uint64_t now_ns) {
    if (d->have_defs && tf_defs_equal(&d->defs, defs))
        return;
    tf_defs copy;
    tf_defs_init(&copy);
    tf_msgbuf *msg = NULL;
    int r = tf_defs_copy(&copy, defs);
    if (r == 0)
        r = tf_msgbuf_defs(&copy, &msg);
    if (r < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_UPSTREAM, "cannot take the new BODYDEFS: %s",
               tf_strerror(r));
        tf_defs_done(&copy);
        return;
    }
    bool change = d->have_defs;
    tf_filler_reset(d->filler, now_ns);
    bodies_free(d, now_ns);
    tf_defs_done(&d->defs);
    d->defs = copy;
    tf_msgbuf_unref(d->defs_msg);
    d->defs_msg = msg;
    d->have_defs = true;
    d->generation++;
    if (change)
        d->counters.defs_changes++;
    uint64_t markers = 0;
    for (uint32_t b = 0; b < d->defs.n_bodies; b++)
        markers += d->defs.bodies[b].n_markers;
    tf_log(&d->log, TF_LOG_INFO, TF_LG_UPSTREAM,
           "%s definitions (generation %u): %u bod%s, %llu markers%s%s", change ? "new" : "got",
           d->generation, d->defs.n_bodies, d->defs.n_bodies == 1 ? "y" : "ies",
           (unsigned long long)markers, d->defs.n_bodies ? ", first body " : "",
           d->defs.n_bodies ? d->defs.bodies[0].name : "");
    d->seq = 0;
    if (defs_within_limits(d, &d->defs))
        bodies_build(d);
    else
        tf_log(&d->log, TF_LOG_WARN, TF_LG_UPSTREAM,
               "the definitions pass limits.max_bodies (%u) or limits.max_markers (%u): "
               "their frames will be dropped",
               d->cfg.limits.max_bodies, d->cfg.limits.max_markers);
    tf_filler_on_defs(d->filler);
    if (d->down)
        tf_downstream_defs_changed(d->down);
}

/* Why a frame does not fit the definitions, or NULL when it does. */
static const char *shape_mismatch(const tf_daemon *d, const tf_frame *f, char *why, size_t cap) {
    if (f->n_bodies != d->defs.n_bodies) {
        snprintf(why, cap, "frame %d has %u bodies, BODYDEFS %u", f->iframe, f->n_bodies,
                 d->defs.n_bodies);
        return why;
    }
    for (uint32_t b = 0; b < f->n_bodies; b++) {
        const tf_bodydef *bd = &d->defs.bodies[b];
        const tf_body_frame *bf = &f->bodies[b];
        if (bf->n_markers != bd->n_markers || strcmp(bf->name, bd->name) != 0) {
            snprintf(why, cap, "frame %d body %u is '%.60s' with %u markers, BODYDEFS '%.60s' "
                     "with %u", f->iframe, b, bf->name, bf->n_markers, bd->name,
                     bd->n_markers);
            return why;
        }
    }
    return NULL;
}

static bool frame_within_limits(const tf_daemon *d, const tf_frame *f) {
    if (f->n_bodies > d->cfg.limits.max_bodies)
        return false;
    for (uint32_t b = 0; b < f->n_bodies; b++)
        if (f->bodies[b].n_markers > d->cfg.limits.max_markers)
            return false;
    return true;
}

/* The outgoing copy: the frame as it came, plus tag 101 (arrival and send times), tag 102
 * (which markers are missing) and tag 103 (definitions generation, upstream iFrame). */
static int build_out(tf_daemon *d, const tf_frame *f) {
    if (!d->out && !(d->out = tf_frame_new()))
        return TF_E_NOMEM;
    tf_frame *o = d->out;
    int r = tf_frame_copy(o, f);
    if (r < 0)
        return r;
    if (!(f->tags & TF_HAS_FLAGS)) {
        for (uint32_t b = 0; b < o->n_bodies; b++) {
            tf_body_frame *bf = &o->bodies[b];
            for (uint32_t m = 0; m < bf->n_markers; m++)
                bf->flags[m] = isnan(bf->xyz[3 * m]) ? TF_MF_MISSING : 0;
        }
    }
    o->tags |= TF_HAS_HOST_TS | TF_HAS_FLAGS | TF_HAS_SOURCE;
    o->recv_ns = f->recv_ns;
    o->generation = d->generation;
    o->upstream_iframe = f->iframe;
    o->sent_ns = uv_hrtime();
    return 0;
}

int tf_daemon_on_frame(tf_daemon *d, tf_frame *f, uint64_t now_ns) {
    d->counters.frames_in++;
    d->last_frame_ns = now_ns;
    d->loop_progress++;
    char why[300];
    if (!d->have_defs) {
        d->counters.drop_no_defs++;
        tf_log_rl(&d->log, &rl_nodefs, now_ns, TF_LOG_WARN, TF_LG_UPSTREAM,
                  "frame %d dropped: no BODYDEFS yet", f->iframe);
        return TF_E_COUNT;
    }
    if (!frame_within_limits(d, f)) {
        d->counters.drop_limits++;
        tf_log_rl(&d->log, &rl_limits, now_ns, TF_LOG_WARN, TF_LG_UPSTREAM,
                  "frame %d dropped: %u bodies, more bodies or markers than limits.* allow",
                  f->iframe, f->n_bodies);
        return 0;
    }
    if (shape_mismatch(d, f, why, sizeof(why))) {
        d->counters.drop_shape++;
        tf_log_rl(&d->log, &rl_shape, now_ns, TF_LOG_WARN, TF_LG_UPSTREAM, "dropped: %s", why);
        return TF_E_COUNT;
    }
    uint64_t frame_seq = d->seq++;
    for (uint32_t b = 0; b < f->n_bodies; b++) {
        tf_body_state *bs = &d->bodies[b];
        uint64_t seq;
        /* Every ring was built with the definitions and takes every accepted frame, so
         * its seq is frame_seq. */
        if (!bs->ring || tf_ring_push_frame(bs->ring, f, b, now_ns, &seq) < 0)
            continue;
        tf_spans_update(bs->spans, bs->ring, seq, now_ns);
        if (tf_spans_pending(bs->spans))
            drain_spans(d, b, now_ns);
    }
    tf_msgbuf *buf = NULL;
    int r = build_out(d, f);
    if (r == 0)
        r = tf_msgbuf_frame(d->out, &buf);
    if (r < 0) {
        d->counters.drop_encode++;
        tf_log_rl(&d->log, &rl_encode, now_ns, TF_LOG_WARN, TF_LG_FANOUT,
                  "frame %d dropped: cannot encode it: %s", f->iframe, tf_strerror(r));
        /* The corrected channel keeps its numbering: the seq goes through, empty. */
        tf_filler_on_frame(d->filler, frame_seq, NULL, now_ns);
        return 0;
    }
    /* Encoded once and written to every live client; the same bytes are held for the
     * corrected channel, which re-encodes only frames that get a fill written in. */
    if (d->down)
        tf_downstream_broadcast(d->down, 0, buf);
    d->counters.frames_live++;
    tf_filler_on_frame(d->filler, frame_seq, buf, now_ns);
    tf_msgbuf_unref(buf);
    return 0;
}

void tf_daemon_on_upstream_state(tf_daemon *d, const char *state, const char *detail) {
    /* A host that is down cycles connecting -> backoff every few seconds: those turns are
     * debug lines (the failure itself is logged, rate-limited, by upstream.c). */
    bool routine = strcmp(state, "connecting") == 0 || strcmp(state, "backoff") == 0;
    tf_log(&d->log, routine ? TF_LOG_DEBUG : TF_LOG_INFO, TF_LG_UPSTREAM, "upstream %s%s%s", state,
           detail && detail[0] ? ": " : "", detail ? detail : "");
    /* Frames have stopped: spans waiting for context after their gap get what there is. */
    if (strcmp(state, "streaming") != 0 && strcmp(state, "handshake") != 0)
        tf_filler_on_upstream_idle(d->filler, uv_hrtime());
    char msg[400];
    snprintf(msg, sizeof(msg), "STATUS=upstream %s%s%s", state, detail && detail[0] ? ": " : "",
             detail ? detail : "");
    tf_notify(msg);
}

/* ---- status ---- */

/* Adders that remember a failed allocation, so one check at the end covers a section. */
typedef struct jb {
    bool ok;
} jb;

static cJSON *jnum(jb *j, cJSON *o, const char *k, double v) {
    cJSON *n = cJSON_AddNumberToObject(o, k, v);
    j->ok &= n != NULL;
    return n;
}

static void jstr(jb *j, cJSON *o, const char *k, const char *v) {
    j->ok &= (v ? cJSON_AddStringToObject(o, k, v) : cJSON_AddNullToObject(o, k)) != NULL;
}

static void jbool(jb *j, cJSON *o, const char *k, bool v) {
    j->ok &= cJSON_AddBoolToObject(o, k, v) != NULL;
}

static cJSON *jobj(jb *j, cJSON *o, const char *k) {
    cJSON *c = cJSON_AddObjectToObject(o, k);
    j->ok &= c != NULL;
    return c;
}

static cJSON *jarr(jb *j, cJSON *o, const char *k) {
    cJSON *c = cJSON_AddArrayToObject(o, k);
    j->ok &= c != NULL;
    return c;
}

static cJSON *jitem(jb *j, cJSON *arr) {
    cJSON *c = cJSON_CreateObject();
    if (!c || !cJSON_AddItemToArray(arr, c)) {
        cJSON_Delete(c);
        j->ok = false;
        return NULL;
    }
    return c;
}

static void attach(jb *j, cJSON *o, const char *k, cJSON *child) {
    if (!child || !cJSON_AddItemToObject(o, k, child)) {
        cJSON_Delete(child);
        j->ok = false;
    }
}

static void sec_server(tf_daemon *d, jb *j, cJSON *o, uint64_t now, bool detail) {
    jstr(j, o, "version", TF_VERSION);
    jnum(j, o, "pid", (double)getpid());
    jnum(j, o, "uptime_s", round((double)(now - d->start_ns) / 1e6) / 1e3);
    jstr(j, o, "config_file", d->config_path);
    jstr(j, o, "log_level", d->cfg.log.level);
    jbool(j, o, "have_defs", d->have_defs);
    jnum(j, o, "generation", d->generation);
    jbool(j, o, "stopping", d->stopping);
}

static void sec_ring(tf_daemon *d, jb *j, cJSON *o, uint64_t now, bool detail) {
    jnum(j, o, "seconds", d->cfg.ring.seconds);
    jnum(j, o, "rate_hz", d->cfg.ring.rate_hz);
    cJSON *arr = jarr(j, o, "bodies");
    for (uint32_t b = 0; arr && b < d->defs.n_bodies && d->have_defs; b++) {
        const tf_ring *r = d->bodies[b].ring;
        cJSON *e = jitem(j, arr);
        if (!e)
            break;
        jstr(j, e, "body", d->defs.bodies[b].name);
        jnum(j, e, "markers", d->defs.bodies[b].n_markers);
        if (!r) {
            jbool(j, e, "allocated", false);
            continue;
        }
        const tf_ring_counters *c = tf_ring_stats(r);
        jnum(j, e, "capacity", (double)tf_ring_capacity(r));
        jnum(j, e, "count", (double)tf_ring_count(r));
        double held = 0;
        tf_ring_row oldest, newest;
        if (tf_ring_count(r) > 0 && tf_ring_get(r, tf_ring_oldest_seq(r), &oldest) &&
            tf_ring_get(r, tf_ring_newest_seq(r), &newest))
            held = (double)(newest.arrival_ns - oldest.arrival_ns) / 1e9;
        jnum(j, e, "seconds_held", round(held * 1000) / 1000);
        jnum(j, e, "pushed", (double)c->pushed);
        jnum(j, e, "overwritten", (double)c->overwritten);
        jnum(j, e, "iframe_gaps", (double)c->iframe_gaps);
        jnum(j, e, "iframe_skipped", (double)c->iframe_skipped);
        jnum(j, e, "iframe_repeats", (double)c->iframe_repeats);
        jnum(j, e, "iframe_backward", (double)c->iframe_backward);
    }
}

static void span_json(tf_daemon *d, jb *j, cJSON *e, uint32_t body, uint32_t generation,
                      const tf_span *s, uint64_t now) {
    bool current = d->have_defs && generation == d->generation && body < d->defs.n_bodies;
    const tf_bodydef *bd = current ? &d->defs.bodies[body] : NULL;
    jnum(j, e, "id", (double)s->id);
    if (bd)
        jstr(j, e, "body", bd->name);
    jnum(j, e, "body_index", body);
    jnum(j, e, "generation", generation);
    if (bd && s->marker < bd->n_markers)
        jstr(j, e, "marker", bd->markers[s->marker]);
    jnum(j, e, "marker_index", s->marker);
    jnum(j, e, "t1", (double)s->t1);
    jnum(j, e, "t2", (double)s->t2);
    jnum(j, e, "iframe1", s->iframe1);
    jnum(j, e, "iframe2", s->iframe2);
    jnum(j, e, "length", s->length);
    jbool(j, e, "leading", s->leading);
    jstr(j, e, "state", tf_span_state_name(s->state));
    jstr(j, e, "reason", tf_span_reason_name(s->reason));
    if (s->close_ns)
        jnum(j, e, "ended_s_ago", round((double)(now - s->close_ns) / 1e6) / 1e3);
}

static void record_json(tf_daemon *d, jb *j, cJSON *e, const tf_span_record *r, uint64_t now) {
    span_json(d, j, e, r->body, r->generation, &r->span, now);
    tf_filler_span_json(d, r, e);
}

static void sec_spans(tf_daemon *d, jb *j, cJSON *o, uint64_t now, bool detail) {
    tf_spans_counters sum;
    memset(&sum, 0, sizeof(sum));
    uint64_t open = 0;
    cJSON *bodies = jarr(j, o, "bodies");
    for (uint32_t b = 0; d->have_defs && b < d->defs.n_bodies; b++) {
        const tf_spans *sp = d->bodies[b].spans;
        if (!sp)
            continue;
        const tf_spans_counters *c = tf_spans_stats(sp);
        uint32_t nopen = tf_spans_open_count(sp);
        open += nopen;
        sum.rows += c->rows;
        sum.missing += c->missing;
        sum.lost += c->lost;
        sum.opened += c->opened;
        sum.closed += c->closed;
        sum.leading += c->leading;
        sum.overwritten += c->overwritten;
        sum.trailing += c->trailing;
        sum.overflow += c->overflow;
        sum.filled += c->filled;
        for (int k = 0; k < TF_SPAN_N_REASONS; k++)
            sum.released[k] += c->released[k];
        for (int k = 0; k < TF_SPAN_N_BINS; k++)
            sum.hist[k] += c->hist[k];
        cJSON *e = bodies ? jitem(j, bodies) : NULL;
        if (!e)
            continue;
        jstr(j, e, "body", d->defs.bodies[b].name);
        jnum(j, e, "open", nopen);
        jnum(j, e, "opened", (double)c->opened);
        jnum(j, e, "closed", (double)c->closed);
        jnum(j, e, "missing_samples", (double)c->missing);
    }
    jnum(j, o, "generation", d->generation);
    jnum(j, o, "open", (double)open);
    jnum(j, o, "opened", (double)sum.opened);
    jnum(j, o, "closed", (double)sum.closed);
    jnum(j, o, "filled", (double)sum.filled);
    jnum(j, o, "leading", (double)sum.leading);
    jnum(j, o, "overwritten", (double)sum.overwritten);
    jnum(j, o, "trailing", (double)sum.trailing);
    jnum(j, o, "queue_overflow", (double)sum.overflow);
    jnum(j, o, "missing_samples", (double)sum.missing);
    jnum(j, o, "lost_samples", (double)sum.lost);
    jnum(j, o, "ended", (double)d->spans_ended);
    cJSON *hist = jobj(j, o, "histogram");
    for (int k = 0; hist && k < TF_SPAN_N_BINS; k++)
        jnum(j, hist, tf_span_bin_name((tf_span_bin)k), (double)sum.hist[k]);
    cJSON *rel = jobj(j, o, "released");
    for (int k = 1; rel && k < TF_SPAN_N_REASONS; k++)
        jnum(j, rel, tf_span_reason_name((tf_span_reason)k), (double)sum.released[k]);
    if (!detail)
        return;
    /* The "spans" command: the spans open now and the last ended ones, newest last. */
    cJSON *opens = jarr(j, o, "open_spans");
    size_t listed = 0;
    for (uint32_t b = 0; opens && d->have_defs && b < d->defs.n_bodies; b++) {
        const tf_spans *sp = d->bodies[b].spans;
        for (uint32_t m = 0; sp && m < tf_spans_markers(sp) && listed < TF_SPAN_HISTORY; m++) {
            const tf_span *s = tf_spans_open_at(sp, m);
            if (!s)
                continue;
            cJSON *e = jitem(j, opens);
            if (e)
                span_json(d, j, e, b, d->generation, s, now);
            listed++;
        }
    }
    cJSON *hist_list = jarr(j, o, "history");
    uint64_t n = d->spans_ended < TF_SPAN_HISTORY ? d->spans_ended : TF_SPAN_HISTORY;
    for (uint64_t i = d->spans_ended - n; hist_list && i < d->spans_ended; i++) {
        const tf_span_record *r = &d->span_hist[i % TF_SPAN_HISTORY];
        cJSON *e = jitem(j, hist_list);
        if (e)
            record_json(d, j, e, r, now);
    }
}

static void sec_counters(tf_daemon *d, jb *j, cJSON *o, uint64_t now, bool detail) {
#define TF_DCOUNTER_JSON(name, text)                                                       \
    {                                                                                      \
        cJSON *c = jobj(j, o, #name);                                                      \
        if (c) {                                                                           \
            jnum(j, c, "value", (double)d->counters.name);                                 \
            jstr(j, c, "description", text);                                               \
        }                                                                                  \
    }
    TF_DCOUNTER_MAP(TF_DCOUNTER_JSON)
#undef TF_DCOUNTER_JSON
}

typedef enum { SEC_OWN, SEC_UPSTREAM, SEC_CLIENTS, SEC_RELAY, SEC_FILL, SEC_CONFIG } sec_kind;

static const struct {
    const char *name;
    sec_kind kind;
    void (*fill)(tf_daemon *d, jb *j, cJSON *o, uint64_t now, bool detail);
} sections[] = {
    {"server", SEC_OWN, sec_server},     {"upstream", SEC_UPSTREAM, NULL},
    {"ring", SEC_OWN, sec_ring},         {"spans", SEC_OWN, sec_spans},
    {"fill", SEC_FILL, NULL},
    {"clients", SEC_CLIENTS, NULL},      {"relay", SEC_RELAY, NULL},
    {"config", SEC_CONFIG, NULL},        {"counters", SEC_OWN, sec_counters},
};
#define N_SECTIONS (sizeof(sections) / sizeof(sections[0]))

/* A module that is not running (not started yet, stopping, the relay disabled) still gets
 * a section, so readers need no special case. */
static cJSON *absent(const char *what) {
    cJSON *o = cJSON_CreateObject();
    if (o && !cJSON_AddStringToObject(o, "state", what)) {
        cJSON_Delete(o);
        return NULL;
    }
    return o;
}

static void add_section(tf_daemon *d, jb *j, cJSON *root, size_t i, uint64_t now, bool detail) {
    cJSON *o = NULL;
    switch (sections[i].kind) {
    case SEC_OWN:
        o = cJSON_CreateObject();
        if (o)
            sections[i].fill(d, j, o, now, detail);
        break;
    case SEC_UPSTREAM:
        o = d->up ? tf_upstream_status(d->up, now) : absent("not running");
        break;
    case SEC_CLIENTS:
        o = d->down ? tf_downstream_status(d->down, now) : absent("not running");
        break;
    case SEC_RELAY:
        o = d->relay ? tf_relay_status(d->relay) : absent(d->cfg.relay.enabled ? "not running"
                                                                                : "disabled");
        break;
    case SEC_FILL:
        o = d->filler ? tf_filler_status(d->filler, now) : absent("not running");
        break;
    case SEC_CONFIG:
        o = tf_config_to_json(&d->cfg);
        break;
    }
    attach(j, root, sections[i].name, o);
}

cJSON *tf_daemon_status_json(tf_daemon *d, const char *section) {
    uint64_t now = uv_hrtime();
    jb j = {true};
    cJSON *root = cJSON_CreateObject();
    if (!root)
        return NULL;
    jnum(&j, root, "v", 1);
    bool all = !section || strcmp(section, "status") == 0 || strcmp(section, "all") == 0;
    bool found = all;
    for (size_t i = 0; i < N_SECTIONS; i++) {
        if (all) {
            add_section(d, &j, root, i, now, false);
        } else if (strcmp(section, sections[i].name) == 0) {
            add_section(d, &j, root, i, now, true);
            found = true;
        }
    }
    if (!found || !j.ok) {
        cJSON_Delete(root);
        return NULL;
    }
    return root;
}

/* GetContextFrameRate answers the rate the upstream host reported, else the configured
 * ring.rate_hz. Not a measured rate: recorders write the answer into take files, and jitter
 * must not change it. */
tf_host_info tf_daemon_host_info(tf_daemon *d) {
    double hz = d->upstream_rate_hz > 0 && d->upstream_rate_hz < 1e6 ? d->upstream_rate_hz
                                                                     : d->cfg.ring.rate_hz;
    tf_host_info info = {(float)hz, 0.0f, 16, 2, 1.0f};
    return info;
}

int tf_daemon_make_me(uint8_t out[TF_ME_SIZE]) {
    tf_me me;
    memset(&me, 0, sizeof(me));
    snprintf(me.name, sizeof(me.name), "takefilld %s", TF_VERSION);
    unsigned maj = 0, min = 0, pat = 0;
    sscanf(TF_VERSION, "%u.%u.%u", &maj, &min, &pat);
    /* Stock clients require version[0] = 1 ("Cortex"); the rest carries ours. */
    me.version[0] = 1;
    me.version[1] = (uint8_t)maj;
    me.version[2] = (uint8_t)min;
    me.version[3] = (uint8_t)pat;
    return tf_me_encode(&me, out, TF_ME_SIZE) < 0 ? TF_E_ARG : 0;
}

/* An empty frame and empty definitions answer REQUEST_FRAME and REQUEST_BODYDEFS before
 * anything arrived, so every request still gets exactly one reply of the expected type. */
int tf_daemon_make_empties(tf_msgbuf **ret_frame, tf_msgbuf **ret_defs) {
    tf_frame *f = tf_frame_new();
    if (!f)
        return TF_E_NOMEM;
    f->has_trailer = true;
    f->delay = 0;
    tf_msgbuf *fb = NULL, *db = NULL;
    int r = tf_msgbuf_frame(f, &fb);
    tf_frame_free(f);
    if (r < 0)
        return r;
    tf_defs defs;
    tf_defs_init(&defs);
    r = tf_defs_build(&defs, 0, NULL, NULL, NULL);
    if (r == 0)
        r = tf_msgbuf_defs(&defs, &db);
    tf_defs_done(&defs);
    if (r < 0) {
        tf_msgbuf_unref(fb);
        return r;
    }
    *ret_frame = fb;
    *ret_defs = db;
    return 0;
}
