/* takefilld's shared state and the interfaces between its modules. Each module keeps its own
 * state behind an opaque pointer (upstream.c, downstream.c, relay.c, control.c); they meet
 * here: upstream hands decoded definitions and frames to the ingest path (daemon.c), which
 * feeds the rings and span detectors and releases frames to downstream and the relay; the
 * control socket asks every module for its status section. Only daemon/ and tools/ do I/O. */
#ifndef TF_DAEMON_H
#define TF_DAEMON_H

#include <stdbool.h>
#include <stdint.h>

#include <cjson/cJSON.h>
#include <uv.h>

#include "dlog.h"
#include "net.h"
#include "tf_config.h"
#include "tf_ring.h"
#include "tf_sdk2.h"
#include "tf_spans.h"

/* Every counted event of the daemon, by name (status "counters"): X(name, "what it counts").
 * A frame that arrives is forwarded or counted here with the reason it was not. */
#define TF_DCOUNTER_MAP(X)                                                                  \
    X(frames_in, "frames decoded from upstream")                                          \
    X(frames_live, "frames released on the live channel")                                 \
    X(frames_corrected, "frames released on the corrected channel")                       \
    X(patches_sent, "PATCH messages sent on the corrected channel (fills that landed late)") \
    X(drop_no_defs, "frames dropped: they arrived before any BODYDEFS")                   \
    X(drop_shape, "frames dropped: bodies or marker counts differ from BODYDEFS")         \
    X(drop_limits, "frames dropped: more bodies or markers than limits.*")                \
    X(drop_encode, "frames dropped: could not be encoded for downstream")                 \
    X(upstream_decode_errors, "upstream packets that failed to decode (TCP: closed and reconnected; SDK2: dropped)") \
    X(upstream_reconnects, "upstream reconnections")                                      \
    X(upstream_foreign, "SDK2 datagrams ignored: not from the upstream host")             \
    X(defs_changes, "BODYDEFS changes seen")                                              \
    X(clients_accepted, "downstream clients accepted")                                    \
    X(clients_rejected_full, "downstream clients refused: max_clients reached")           \
    X(clients_dropped_slow, "downstream clients cut off: write queue over queue_limit")   \
    X(clients_dropped_error, "downstream clients cut off: protocol error or garbage")     \
    X(client_frames_dropped_latest, "frames dropped for latest-only clients (flag bit 0)") \
    X(relay_requests, "SDK2 relay requests answered")                                     \
    X(relay_frames, "frames multicast by the SDK2 relay")                                 \
    X(relay_trimmed, "relay frames trimmed to fit one datagram (segments, DOFs, analog dropped)") \
    X(relay_dropped, "relay frames dropped: too large even when trimmed, or send queue full") \
    X(ctl_requests, "control socket requests answered")                                   \
    X(ctl_errors, "control socket requests refused (bad JSON, unknown command, too large)") \
    X(ctl_clients_dropped_slow, "control clients cut off: 4 MiB of replies left unread")   \
    X(ctl_clients_refused, "control connections refused: 256 control clients already")   \
    X(reloads, "successful config reloads")                                               \
    X(reload_failures, "config reloads refused (old config kept)")

typedef struct tf_dcounters {
#define TF_DCOUNTER_FIELD(name, text) uint64_t name;
    TF_DCOUNTER_MAP(TF_DCOUNTER_FIELD)
#undef TF_DCOUNTER_FIELD
} tf_dcounters;

typedef struct tf_upstream tf_upstream;
typedef struct tf_downstream tf_downstream;
typedef struct tf_relay tf_relay;
typedef struct tf_control tf_control;
typedef struct tf_filler tf_filler;

/* A command-line override (main.c), applied over the config file at start and again on
 * every reload, so that SIGHUP never drops a flag: path is a config key ("upstream.url")
 * or "solo" with value "BODY=FILE". */
typedef struct tf_override {
    const char *path;
    const char *value;
} tf_override;

/* What the fill did with an ended span (fill.c keeps it up to date until the span's
 * corrected values have gone out). */
typedef struct tf_span_fill {
    int method;               /* the tf_fill_method that produced the fill; -1: none */
    int code;                 /* 0, or why the fill failed */
    int refs[4];              /* reference markers (body indices), -1 when unused */
    double sigma, corr_rate, seam_jump, residual; /* NAN when the method has none */
    double compute_ms;        /* the fill itself (worker time for jobs); NAN before */
    double queue_ms;          /* waiting for a worker; NAN before */
    double delay_ms;          /* close -> corrected values out (frames or PATCH); NAN before */
    bool patched;             /* some of it went out as PATCH */
    char why[160];
} tf_span_fill;

/* One ended span, for the control "spans" command: which body (of which generation of the
 * definitions), the span as it stands and what the fill made of it. */
typedef struct tf_span_record {
    uint32_t body;
    uint32_t generation;
    tf_span span;
    tf_span_fill fill;
} tf_span_record;
#define TF_SPAN_HISTORY 256

/* One body of the current definitions: its ring and span detector. */
typedef struct tf_body_state {
    tf_ring *ring;
    tf_spans *spans;
} tf_body_state;

typedef struct tf_daemon {
    uv_loop_t *loop;
    tf_config cfg;
    char *config_path;        /* NULL when started from flags only */
    const tf_override *overrides; /* the flags, in command-line order (main.c owns them) */
    size_t n_overrides;
    uint64_t start_ns;        /* uv_hrtime() at start */
    tf_dlog log;
    /* the stream model */
    bool have_defs;
    tf_defs defs;
    uint32_t generation;      /* bumped on every BODYDEFS change */
    tf_msgbuf *defs_msg;      /* the current BODYDEFS, encoded once */
    tf_body_state bodies[TF_MAX_BODIES];
    uint64_t last_frame_ns;   /* arrival of the newest frame; 0 = none yet */
    tf_frame *out;            /* scratch for the outgoing frame (tags added) */
    tf_dcounters counters;
    double upstream_rate_hz;  /* the upstream's GetContextFrameRate answer; 0 = unknown */
    uint64_t seq;             /* the ring seq the next accepted frame gets (every body's) */
    /* the last TF_SPAN_HISTORY ended spans, oldest overwritten first (daemon.c) */
    tf_span_record span_hist[TF_SPAN_HISTORY];
    uint64_t spans_ended;     /* spans ever recorded; the newest is at (spans_ended - 1) % N */
    /* modules */
    tf_upstream *up;
    tf_downstream *down;
    tf_relay *relay;
    tf_control *ctl;
    tf_filler *filler;
    /* signals and the watchdog */
    uv_signal_t sig_hup, sig_term, sig_int;
    uv_timer_t watchdog;
    uint64_t loop_progress;   /* bumped by every loop turn that did work */
    bool stopping;
} tf_daemon;

/* ---- life cycle (daemon.c) ---- */
/* Zeroes d and gives it the default config, a start time and a log. Cannot fail. */
void tf_daemon_init(tf_daemon *d, uv_loop_t *loop);
/* Frees the stream model (definitions, rings, span detectors, buffers) and the config; the
 * modules must be closed already. Accepts a zeroed struct. */
void tf_daemon_done(tf_daemon *d);
/* Reads path (NULL: start from the defaults) into a fresh config and applies d's command-
 * line overrides (none when d is NULL). On success *ret (initialised or zeroed) gets it; on failure *ret is
 * untouched and err says where (err->msg is the whole sentence). 0 or a negative code. */
int tf_daemon_load_config(const tf_daemon *d, const char *path, tf_config *ret,
                          tf_config_err *err);

/* ---- the ingest path (daemon.c), called by upstream ---- */
/* New or repeated definitions. Same as the current ones: nothing happens. Different: the
 * rings and span detectors are rebuilt (open spans finished as TRAILING), generation bumps
 * and downstream gets DEFS_CHANGED. */
void tf_daemon_on_defs(tf_daemon *d, const tf_defs *defs, uint64_t now_ns);
/* One decoded frame, stamped f->recv_ns = uv_hrtime() on arrival. Checks its shape
 * against the definitions (a mismatch is counted and returns TF_E_COUNT so the SDK2
 * upstream can re-request BODYDEFS), pushes every body into its ring, updates the span
 * detectors, and releases the frame on the live channel. */
int tf_daemon_on_frame(tf_daemon *d, tf_frame *f, uint64_t now_ns);
/* Upstream state changed (for the log, sd_notify STATUS and status). */
void tf_daemon_on_upstream_state(tf_daemon *d, const char *state, const char *detail);

/* ---- config ---- */
/* SIGHUP and the control "reload" command: parse config_path into a new copy, validate,
 * swap it in, apply what can change live; or keep the old one. why gets one sentence
 * either way. 0 or a negative code. */
int tf_daemon_reload(tf_daemon *d, char *why, size_t why_cap);

/* What GENERAL_REQUEST answers report for this daemon (downstream and relay). */
tf_host_info tf_daemon_host_info(tf_daemon *d);

/* The HERE_I_AM payload downstream and the relay send ("takefilld VERSION", version[0] = 1
 * as stock clients require). */
int tf_daemon_make_me(uint8_t out[TF_ME_SIZE]);
/* An empty frame and empty definitions, encoded: the answers to REQUEST_FRAME and
 * REQUEST_BODYDEFS before anything arrived, so every request gets one reply of its type. */
int tf_daemon_make_empties(tf_msgbuf **ret_frame, tf_msgbuf **ret_defs);

/* The history record of ended span number `index` (0-based, in order of ending), or NULL
 * when TF_SPAN_HISTORY newer ones have overwritten it. */
tf_span_record *tf_daemon_span_record(tf_daemon *d, uint64_t index);

/* ---- status (control socket) ---- */
/* The whole status object {"v":1, "server":..., "upstream":..., ...} or one section. */
cJSON *tf_daemon_status_json(tf_daemon *d, const char *section);

/* ---- module interfaces ---- */
/* upstream.c: the one upstream (native TCP or SDK2 UDP per cfg.upstream.url). */
int tf_upstream_new(tf_daemon *d, tf_upstream **ret);
int tf_upstream_start(tf_upstream *u);
void tf_upstream_close(tf_upstream *u, void (*done)(tf_daemon *d));
cJSON *tf_upstream_status(tf_upstream *u, uint64_t now_ns);
/* A reload changed upstream.* keys: reconnect with the new ones. */
void tf_upstream_reconfigure(tf_upstream *u);

/* downstream.c: the TCP server of the native framing (live and corrected channels). */
int tf_downstream_new(tf_daemon *d, tf_downstream **ret);
int tf_downstream_start(tf_downstream *s); /* binds cfg.downstream.listen */
/* The bound address, for the "listening" log line and tests. */
const struct sockaddr *tf_downstream_addr(const tf_downstream *s);
/* Writes one encoded frame to every client of channel (0 live, 1 corrected). */
void tf_downstream_broadcast(tf_downstream *s, uint32_t channel, tf_msgbuf *frame);
/* Writes one PATCH payload to every corrected-channel client. */
void tf_downstream_patch(tf_downstream *s, tf_msgbuf *patch);
/* Hands what is gathered for this loop turn to the kernel now, instead of at the turn's
 * end: the fill calls it before slow work on the loop thread, so live frames already
 * broadcast do not wait for it. */
void tf_downstream_flush(tf_downstream *s);
/* New definitions: DEFS_CHANGED to every client. */
void tf_downstream_defs_changed(tf_downstream *s);
void tf_downstream_close(tf_downstream *s, void (*done)(tf_daemon *d));
cJSON *tf_downstream_status(tf_downstream *s, uint64_t now_ns);

/* relay.c: the SDK2 UDP relay for stock Cortex SDK clients (cfg.relay). */
int tf_relay_new(tf_daemon *d, tf_relay **ret);
int tf_relay_start(tf_relay *r);
/* The bound request address (the "relay HOST:PORT" line); NULL when the relay is off. */
const struct sockaddr *tf_relay_addr(const tf_relay *r);
void tf_relay_broadcast(tf_relay *r, const tf_frame *f);
void tf_relay_close(tf_relay *r, void (*done)(tf_daemon *d));
cJSON *tf_relay_status(tf_relay *r);

/* control.c: the Unix socket, one JSON request per line, one JSON reply per line. */
int tf_control_new(tf_daemon *d, tf_control **ret);
int tf_control_start(tf_control *c); /* binds the socket path, mode 0660 */
const char *tf_control_path(const tf_control *c);
void tf_control_close(tf_control *c, void (*done)(tf_daemon *d));

/* fill.c: the corrected channel. Spans that close go to the filler; short ones get a spline
 * at once, long ones a fill job on the libuv thread pool once their context has arrived;
 * each frame is held for the corrected channel until every span over it is final or it
 * is fill.latency_budget_s old (core/tf_release.h); late fills go out as PATCH. */
int tf_filler_new(tf_daemon *d, tf_filler **ret); /* loads the solo takes of d->cfg */
/* A span ended (drained from body b's detector and recorded as history entry `hist`):
 * a CLOSED one becomes the filler's until it is final. */
void tf_filler_on_span(tf_filler *f, uint32_t body, const tf_span *s, uint64_t hist,
                       uint64_t now_ns);
/* Frame `seq` went out on the live channel as `buf` (NULL when it could not be encoded):
 * hold it for the corrected channel, start the fills its row makes ready, release what
 * is due. */
void tf_filler_on_frame(tf_filler *f, uint64_t seq, tf_msgbuf *buf, uint64_t now_ns);
/* The definitions are about to change: every held frame goes out, spans of the old ones
 * are released, jobs in flight will be discarded. */
void tf_filler_reset(tf_filler *f, uint64_t now_ns);
/* New definitions are in place: map the solo takes onto their bodies. */
void tf_filler_on_defs(tf_filler *f);
/* The upstream stopped delivering (disconnected or stalled): spans waiting for context
 * are filled from the rows there are, as at the end of a take file. */
void tf_filler_on_upstream_idle(tf_filler *f, uint64_t now_ns);
/* A reload: the solo takes are read again; budget, method and limits apply from now on. */
void tf_filler_reconfigure(tf_filler *f);
/* Held frames go out, queued jobs are cancelled, running ones are waited for. */
void tf_filler_close(tf_filler *f, void (*done)(tf_daemon *d));
/* The status "fill" section. */
cJSON *tf_filler_status(tf_filler *f, uint64_t now_ns);
/* Adds the fill fields of a history record to a "spans" entry. */
void tf_filler_span_json(tf_daemon *d, const tf_span_record *r, cJSON *e);

/* notify.c: sd_notify without libsystemd (no-ops when $NOTIFY_SOCKET is unset). */
int tf_notify(const char *state);  /* "READY=1", "STATUS=...", "WATCHDOG=1", "STOPPING=1" */
/* The watchdog interval from $WATCHDOG_USEC ($WATCHDOG_PID must be ours); 0 = none. */
uint64_t tf_notify_watchdog_usec(void);

#endif
