/* takefilld's one upstream: a TKFL client of a takefill server (replay or another daemon) or
 * an SDK2 UDP client of a Cortex host, with reconnect, stall detection and status. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "daemon.h"
#include "tf_error.h"
#include "tf_version.h"

/* X(NAME, "name"): the upstream's states, as status and STATUS= show them. */
#define TF_UP_STATE_MAP(X)                                                            \
    X(IDLE, "idle")             /* not started */                                     \
    X(CONNECTING, "connecting") /* TCP connect, or SDK2 HELLO_WORLD sent */           \
    X(HANDSHAKE, "handshake")   /* connected / HERE_I_AM seen; waiting for BODYDEFS */ \
    X(STREAMING, "streaming")   /* definitions known, frames flowing */               \
    X(STALLED, "stalled")       /* definitions known, no frame for stall_ms */        \
    X(BACKOFF, "backoff")       /* waiting to try again */                            \
    X(CLOSING, "closing")       /* the daemon is stopping */

typedef enum up_state {
#define UP_STATE_ENUM(name, text) UP_##name,
    TF_UP_STATE_MAP(UP_STATE_ENUM)
#undef UP_STATE_ENUM
} up_state;

static const char *const state_names[] = {
#define UP_STATE_NAME(name, text) text,
    TF_UP_STATE_MAP(UP_STATE_NAME)
#undef UP_STATE_NAME
};

/* Decode errors are counted by reason; the codes are few, so a small table is enough. */
#define MAX_ERR_KINDS 24
/* Rate samples, one per tick, enough to cover a second at the fastest tick. */
#define RATE_SAMPLES 256
#define TICK_MAX_MS 100
#define TICK_MIN_MS 5

struct tf_upstream {
    tf_daemon *d;
    up_state state;
    uint64_t state_ns;

    /* what we connect to, copied from the config at (re)configure time */
    tf_upstream_mode mode;
    char url[300];
    char iface[64];
    char group_text[64];
    uint32_t max_payload;
    struct sockaddr_storage addr;       /* TCP server, or the SDK2 host's request address */
    struct sockaddr_storage group_addr; /* SDK2 frame group */
    char addr_text[96];
    bool broadcast;                     /* SDK2 HELLO_WORLD goes to a broadcast address */
    bool configured;                    /* the fields above match the config */

    /* the current connection */
    tf_conn conn;
    uv_connect_t connect_req;
    bool conn_open;
    uv_udp_t req_udp, mc_udp;           /* SDK2: requests and replies; the frame group */
    bool req_open, mc_open;
    struct sockaddr_storage host;       /* SDK2: where HERE_I_AM came from */
    bool have_host;
    bool got_defs;                      /* this connection delivered BODYDEFS */
    uint32_t tries;                     /* HELLO_WORLD / REQUEST_BODYDEFS sent this phase */
    uint64_t last_defs_req_ns;
    bool have_iframe;
    int32_t last_iframe;
    uint64_t frames_conn;
    uint64_t conn_ns;                   /* when this connection reached HANDSHAKE */

    /* timers, alive from new to close */
    uv_timer_t backoff, retry, tick;
    int timers_open;
    uint32_t tick_ms;

    /* reconnect policy */
    bool connected_once;
    bool reconnect_now;                 /* a reconfigure asked for an immediate retry */
    uint32_t failures;                  /* consecutive, for the backoff exponent */
    uint64_t rng;

    /* status */
    uint64_t frames, attempts, reconnects, iframe_gaps, iframe_skipped, defs_requests;
    uint64_t foreign, decode_errors, shape_mismatches;
    uint64_t last_frame_ns;
    struct {
        int code;
        uint64_t n;
    } errs[MAX_ERR_KINDS];
    size_t n_errs;
    char last_error[256];
    struct {
        uint64_t ns, frames;
    } rate[RATE_SAMPLES];
    unsigned rate_next;

    tf_ratelimit rl_connect, rl_decode, rl_foreign;
    bool closing;
    void (*done)(tf_daemon *d);

    tf_frame *frame;
    uint8_t me[TF_ME_SIZE];
    uint8_t dgram[65536];
};

static void connect_now(tf_upstream *u);
static void drop(tf_upstream *u, const char *why);

/* ---- small helpers ---- */

static tf_dlog *ulog(tf_upstream *u) { return &u->d->log; }

static const char *err_text(int code) { return code > -1000 ? uv_strerror(code) : tf_strerror(code); }

static void set_state(tf_upstream *u, up_state s, const char *detail) {
    if (u->state == s)
        return;
    u->state = s;
    u->state_ns = uv_hrtime();
    tf_daemon_on_upstream_state(u->d, state_names[s], detail);
}

static uint64_t rng_next(tf_upstream *u) {
    /* xorshift64*: only spreads reconnect times, nothing depends on its quality. */
    u->rng ^= u->rng >> 12;
    u->rng ^= u->rng << 25;
    u->rng ^= u->rng >> 27;
    return u->rng * 0x2545F4914F6CDD1DULL;
}

static void count_error(tf_upstream *u, int code) {
    u->decode_errors++;
    u->d->counters.upstream_decode_errors++;
    for (size_t i = 0; i < u->n_errs; i++)
        if (u->errs[i].code == code) {
            u->errs[i].n++;
            return;
        }
    /* More kinds than slots cannot happen with today's codes; the last slot then collects
     * the rest under the first code that overflowed. */
    size_t i = u->n_errs < MAX_ERR_KINDS ? u->n_errs++ : MAX_ERR_KINDS - 1;
    if (u->errs[i].n == 0)
        u->errs[i].code = code;
    u->errs[i].n++;
}

static bool tick_running(const tf_upstream *u) { return uv_is_active((const uv_handle_t *)&u->tick); }

/* ---- configuration ---- */

/* Reads cfg.upstream into u. 0, or TF_E_ARG with last_error set (a name that does not
 * resolve, a group of the wrong family). */
static int configure(tf_upstream *u) {
    const tf_config *c = &u->d->cfg;
    snprintf(u->url, sizeof(u->url), "%s", c->upstream.url);
    snprintf(u->iface, sizeof(u->iface), "%s", c->upstream.interface);
    snprintf(u->group_text, sizeof(u->group_text), "%s", c->upstream.group);
    u->max_payload = c->upstream.max_payload;
    tf_config_addr a;
    if (tf_config_split_url(u->url, &u->mode, &a) < 0) {
        snprintf(u->last_error, sizeof(u->last_error), "bad upstream.url %.200s", u->url);
        return TF_E_ARG;
    }
    /* A name is resolved here, blocking: at start-up, or on a reload that changed it. */
    int r = tf_net_addr(a.host, a.port, &u->addr);
    if (r < 0) {
        snprintf(u->last_error, sizeof(u->last_error), "resolving %.160s: %s", a.host,
                 uv_strerror(r));
        snprintf(u->addr_text, sizeof(u->addr_text), "%.80s:%u", a.host, (unsigned)a.port);
        return TF_E_ARG;
    }
    tf_net_format((const struct sockaddr *)&u->addr, u->addr_text, sizeof(u->addr_text));
    u->broadcast = false;
    if (u->mode == TF_UPSTREAM_SDK2) {
        if (u->addr.ss_family != AF_INET) {
            snprintf(u->last_error, sizeof(u->last_error), "SDK2 needs an IPv4 host, not %.160s",
                     a.host);
            return TF_E_ARG;
        }
        const struct sockaddr_in *in = (const struct sockaddr_in *)&u->addr;
        u->broadcast = in->sin_addr.s_addr == htonl(INADDR_BROADCAST);
        tf_config_addr g;
        if (tf_config_split_hostport(u->group_text, &g) < 0 ||
            tf_net_addr(g.host, g.port, &u->group_addr) < 0 ||
            u->group_addr.ss_family != AF_INET) {
            snprintf(u->last_error, sizeof(u->last_error), "bad upstream.group %s",
                     u->group_text);
            return TF_E_ARG;
        }
    }
    u->configured = true;
    return 0;
}

/* ---- reconnect ---- */

static void backoff_fire(uv_timer_t *t) {
    tf_upstream *u = t->data;
    connect_now(u);
}

/* Called once every handle of the old connection is closed. */
static void connection_gone(tf_upstream *u) {
    if (u->conn_open || u->req_open || u->mc_open)
        return;
    if (u->closing)
        return; /* the close path counts the handles itself */
    uint64_t delay;
    if (u->reconnect_now) {
        u->reconnect_now = false;
        delay = 0;
    } else {
        /* Capped exponential backoff with jitter in [base/2, base], so that several
         * daemons restarted together do not hammer a host in step. */
        uint64_t lo = u->d->cfg.upstream.reconnect_min_ms;
        uint64_t hi = u->d->cfg.upstream.reconnect_max_ms;
        uint64_t base = lo;
        for (uint32_t i = 0; i < u->failures && base < hi; i++)
            base *= 2;
        if (base > hi)
            base = hi;
        delay = base / 2 + rng_next(u) % (base - base / 2 + 1);
        if (u->failures < 64)
            u->failures++;
    }
    char detail[320];
    snprintf(detail, sizeof(detail), "%s: retrying in %llu ms", u->last_error,
             (unsigned long long)delay);
    set_state(u, UP_BACKOFF, detail);
    uv_timer_start(&u->backoff, backoff_fire, delay, 0);
}

static void closing_check(tf_upstream *u);

static void conn_closed(tf_conn *c) {
    tf_upstream *u = c->data;
    u->conn_open = false;
    if (u->closing)
        closing_check(u);
    else
        connection_gone(u);
}

static void udp_closed(uv_handle_t *h) {
    tf_upstream *u = h->data;
    if (h == (uv_handle_t *)&u->req_udp)
        u->req_open = false;
    else
        u->mc_open = false;
    if (u->closing)
        closing_check(u);
    else
        connection_gone(u);
}

static void close_connection(tf_upstream *u) {
    uv_timer_stop(&u->retry);
    if (u->conn_open)
        tf_conn_close(&u->conn);
    if (u->req_open && !uv_is_closing((uv_handle_t *)&u->req_udp))
        uv_close((uv_handle_t *)&u->req_udp, udp_closed);
    if (u->mc_open && !uv_is_closing((uv_handle_t *)&u->mc_udp))
        uv_close((uv_handle_t *)&u->mc_udp, udp_closed);
}

/* Ends the current connection (or attempt); the backoff starts once its handles are gone. */
static void drop(tf_upstream *u, const char *why) {
    if (u->closing)
        return;
    snprintf(u->last_error, sizeof(u->last_error), "%s", why);
    if (!u->conn_open && !u->req_open && !u->mc_open) {
        connection_gone(u);
        return;
    }
    close_connection(u);
}

/* ---- the stream, both framings ---- */

static void reached_handshake(tf_upstream *u) {
    if (u->connected_once) {
        u->reconnects++;
        u->d->counters.upstream_reconnects++;
    }
    u->connected_once = true;
    u->conn_ns = uv_hrtime();
    set_state(u, UP_HANDSHAKE, u->addr_text);
}

static void send_request(tf_upstream *u, uint16_t type, const void *p, size_t n) {
    int r;
    if (u->mode == TF_UPSTREAM_TCP) {
        if (!u->conn_open || !tf_conn_usable(&u->conn))
            return;
        r = tf_conn_send_bytes(&u->conn, type, p, n);
    } else {
        if (!u->req_open)
            return;
        const struct sockaddr *to =
            u->have_host ? (const struct sockaddr *)&u->host : (const struct sockaddr *)&u->addr;
        r = tf_udp_send_bytes(&u->req_udp, to, type, p, n);
    }
    if (r < 0)
        tf_log(ulog(u), TF_LOG_WARN, TF_LG_UPSTREAM, "sending %s to %s: %s", tf_pkt_name(type),
               u->addr_text, err_text(r));
}

static void request_defs(tf_upstream *u, uint64_t now) {
    u->last_defs_req_ns = now;
    u->defs_requests++;
    send_request(u, TF_PKT_REQUEST_BODYDEFS, NULL, 0);
}

static void got_defs(tf_upstream *u, const uint8_t *p, size_t n, uint64_t now) {
    tf_defs defs;
    tf_defs_init(&defs);
    tf_decode_err err = {0, 0};
    int r = tf_defs_decode(&defs, p, n, &err);
    if (r < 0) {
        count_error(u, r);
        char why[200];
        snprintf(why, sizeof(why), "bad BODYDEFS at byte %zu: %s", err.offset, tf_strerror(r));
        tf_log_rl(ulog(u), &u->rl_decode, now, TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s",
                  u->addr_text, why);
        /* TCP: the stream cannot be trusted after a bad message. SDK2: the datagram is
         * dropped and the request timer asks again. */
        if (u->mode == TF_UPSTREAM_TCP)
            drop(u, why);
        return;
    }
    tf_daemon_on_defs(u->d, &defs, now);
    tf_defs_done(&defs);
    bool first = !u->got_defs;
    u->got_defs = true;
    if (first) {
        uv_timer_stop(&u->retry);
        /* A takefill server wants SUBSCRIBE before it sends frames (a replay ignores it);
         * the frame rate answers GetContextFrameRate downstream. */
        if (u->mode == TF_UPSTREAM_TCP) {
            uint8_t sub[16];
            long k = tf_subscribe_encode(0, 0, sub, sizeof(sub));
            if (k > 0)
                send_request(u, TF_PKT_SUBSCRIBE, sub, (size_t)k);
        }
        static const char rate_req[] = "GetContextFrameRate";
        send_request(u, TF_PKT_GENERAL_REQUEST, rate_req, sizeof(rate_req));
        set_state(u, UP_STREAMING, u->addr_text);
    }
}

static void got_general_reply(tf_upstream *u, const uint8_t *p, size_t n) {
    if (n != 4)
        return;
    uint32_t v = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 |
                 (uint32_t)p[3] << 24;
    float f;
    memcpy(&f, &v, sizeof(f));
    if (isfinite(f) && f > 0 && f < 1e6)
        u->d->upstream_rate_hz = f;
}

/* One FRAME_OF_DATA payload. Returns false when the connection was dropped. */
static bool got_frame(tf_upstream *u, const uint8_t *p, size_t n, uint64_t now) {
    tf_decode_err err = {0, 0};
    int r = tf_frame_decode(u->frame, p, n, &err);
    if (r < 0) {
        count_error(u, r);
        char why[200];
        snprintf(why, sizeof(why), "bad FRAME_OF_DATA at byte %zu: %s", err.offset,
                 tf_strerror(r));
        tf_log_rl(ulog(u), &u->rl_decode, now, TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s",
                  u->addr_text, why);
        if (u->mode == TF_UPSTREAM_TCP) {
            drop(u, why);
            return false;
        }
        return true;
    }
    tf_frame *f = u->frame;
    f->recv_ns = now;
    u->frames++;
    /* A connection that delivers frames has worked: the next failure starts the backoff
     * from reconnect_min_ms again. */
    if (u->frames_conn++ == 0)
        u->failures = 0;
    u->last_frame_ns = now;
    if (u->have_iframe) {
        int64_t delta = (int64_t)f->iframe - (int64_t)u->last_iframe;
        if (delta > 1) {
            u->iframe_gaps++;
            u->iframe_skipped += (uint64_t)(delta - 1);
        }
    }
    u->have_iframe = true;
    u->last_iframe = f->iframe;
    if (u->state == UP_STALLED)
        set_state(u, UP_STREAMING, "frames again");
    r = tf_daemon_on_frame(u->d, f, now);
    if (r == TF_E_COUNT) {
        u->shape_mismatches++;
        /* The bodies changed under us (stock hosts do not push BODYDEFS): ask again, at
         * most once per retry interval whatever the frame rate. */
        uint64_t gap = (uint64_t)u->d->cfg.upstream.bodydefs_retry_ms * 1000000u;
        if (u->last_defs_req_ns == 0 || now - u->last_defs_req_ns >= gap)
            request_defs(u, now);
    }
    return true;
}

/* ---- handshake retries (both framings) ---- */

static void retry_fire(uv_timer_t *t) {
    tf_upstream *u = t->data;
    uint32_t max = u->d->cfg.upstream.bodydefs_retries;
    uint64_t now = uv_hrtime();
    if (u->tries >= max) {
        char why[160];
        snprintf(why, sizeof(why), "no %s after %u tries",
                 u->state == UP_CONNECTING ? "HERE_I_AM" : "BODYDEFS", max);
        tf_log(ulog(u), TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s", u->addr_text, why);
        drop(u, why);
        return;
    }
    u->tries++;
    if (u->state == UP_CONNECTING)
        send_request(u, TF_PKT_HELLO_WORLD, u->me, sizeof(u->me));
    else
        request_defs(u, now);
    uv_timer_start(&u->retry, retry_fire, u->d->cfg.upstream.bodydefs_retry_ms, 0);
}

static void start_retries(tf_upstream *u) {
    /* The first request went out already: it counts as try 1. */
    u->tries = 1;
    uv_timer_start(&u->retry, retry_fire, u->d->cfg.upstream.bodydefs_retry_ms, 0);
}

/* ---- TCP (framing 1) ---- */

static void tcp_msg(tf_conn *c, const tf_tkfl_msg *m) {
    tf_upstream *u = c->data;
    uint64_t now = uv_hrtime();
    const uint8_t *p = m->payload;
    size_t n = m->hdr.length;
    tf_decode_err err = {0, 0};
    switch (m->hdr.type) {
    case TF_PKT_HERE_I_AM: {
        tf_me me;
        int r = tf_me_decode(&me, p, n, &err);
        if (r < 0) {
            count_error(u, r);
            drop(u, "bad HERE_I_AM");
        }
        return;
    }
    case TF_PKT_BODYDEFS:
        got_defs(u, p, n, now);
        return;
    case TF_PKT_DEFS_CHANGED:
        /* Another takefilld upstream: uint32 generation, then (when present) the new
         * BODYDEFS; a bare notice is followed by a BODYDEFS message. */
        if (n > 4)
            got_defs(u, p + 4, n - 4, now);
        return;
    case TF_PKT_FRAME_OF_DATA:
        /* Frames before this connection's BODYDEFS are checked against the definitions
         * the daemon has (the same ones after a reconnect), or counted as without. */
        got_frame(u, p, n, now);
        return;
    case TF_PKT_GENERAL_REPLY:
        got_general_reply(u, p, n);
        return;
    case TF_PKT_ERROR: {
        int32_t code;
        const char *text;
        char why[300];
        if (tf_errmsg_decode(&code, &text, p, n, &err) < 0)
            snprintf(why, sizeof(why), "the server sent a malformed ERROR");
        else
            snprintf(why, sizeof(why), "the server sent ERROR %d: %.200s", code, text);
        tf_log(ulog(u), TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s", u->addr_text, why);
        drop(u, why);
        return;
    }
    default:
        return; /* HEARTBEAT, COMMENT, replies we did not ask for, newer types */
    }
}

static void tcp_end(tf_conn *c, int status, const tf_decode_err *err) {
    tf_upstream *u = c->data;
    char why[200];
    if (err) {
        count_error(u, status);
        snprintf(why, sizeof(why), "bad TKFL stream at byte %llu: %s",
                 (unsigned long long)err->offset, tf_strerror(status));
        tf_log_rl(ulog(u), &u->rl_decode, uv_hrtime(), TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s",
                  u->addr_text, why);
    } else if (c->dec.hdr_have > 0) {
        /* The peer hung up inside a message: what it sent was truncated. */
        count_error(u, TF_E_TRUNCATED);
        snprintf(why, sizeof(why), "connection ended inside a message at byte %llu",
                 (unsigned long long)c->dec.stream_offset);
        tf_log_rl(ulog(u), &u->rl_decode, uv_hrtime(), TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s",
                  u->addr_text, why);
    } else if (status < 0) {
        snprintf(why, sizeof(why), "connection lost: %s", uv_strerror(status));
        tf_log(ulog(u), TF_LOG_WARN, TF_LG_UPSTREAM, "%s: %s", u->addr_text, why);
    } else {
        snprintf(why, sizeof(why), "the server closed the connection");
        tf_log(ulog(u), TF_LOG_INFO, TF_LG_UPSTREAM, "%s: %s", u->addr_text, why);
    }
    drop(u, why);
}

static void tcp_connected(uv_connect_t *req, int status) {
    tf_upstream *u = req->data;
    if (u->closing || status == UV_ECANCELED)
        return;
    if (status < 0) {
        char why[200];
        snprintf(why, sizeof(why), "connecting to %s: %s", u->addr_text, uv_strerror(status));
        tf_log_rl(ulog(u), &u->rl_connect, uv_hrtime(), TF_LOG_WARN, TF_LG_UPSTREAM, "%s", why);
        drop(u, why);
        return;
    }
    int r = tf_conn_start(&u->conn);
    if (r < 0) {
        drop(u, "cannot read from the new connection");
        return;
    }
    reached_handshake(u);
    send_request(u, TF_PKT_HELLO_WORLD, u->me, sizeof(u->me));
    start_retries(u);
}

static void tcp_connect(tf_upstream *u) {
    int r = tf_conn_init(u->d->loop, &u->conn, u->max_payload);
    if (r < 0) {
        snprintf(u->last_error, sizeof(u->last_error), "socket: %s", uv_strerror(r));
        connection_gone(u);
        return;
    }
    u->conn_open = true;
    u->conn.data = u;
    u->conn.on_msg = tcp_msg;
    u->conn.on_end = tcp_end;
    u->conn.on_close = conn_closed;
    u->connect_req.data = u;
    set_state(u, UP_CONNECTING, u->addr_text);
    r = uv_tcp_connect(&u->connect_req, &u->conn.tcp, (const struct sockaddr *)&u->addr,
                       tcp_connected);
    if (r < 0) {
        char why[200];
        snprintf(why, sizeof(why), "connecting to %s: %s", u->addr_text, uv_strerror(r));
        tf_log_rl(ulog(u), &u->rl_connect, uv_hrtime(), TF_LOG_WARN, TF_LG_UPSTREAM, "%s", why);
        drop(u, why);
    }
}

/* ---- SDK2 (framing 2) ---- */

static void udp_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
    tf_upstream *u = h->data;
    /* One datagram is handled completely before the next read, so one buffer serves both
     * sockets. */
    *buf = uv_buf_init((char *)u->dgram, sizeof(u->dgram));
}

/* Is this datagram from the host? Before HERE_I_AM the configured address stands in for
 * it, and a broadcast HELLO_WORLD accepts whoever answers. */
static bool from_host(const tf_upstream *u, const struct sockaddr *from, bool hello_reply) {
    if (u->have_host)
        return tf_net_same_host(from, (const struct sockaddr *)&u->host);
    if (u->broadcast && hello_reply)
        return true;
    return tf_net_same_host(from, (const struct sockaddr *)&u->addr);
}

static void sdk2_dgram(tf_upstream *u, const uint8_t *data, size_t len,
                       const struct sockaddr *from, bool on_group) {
    uint64_t now = uv_hrtime();
    uint16_t type;
    const uint8_t *p;
    size_t n;
    tf_decode_err err = {0, 0};
    if (!from_host(u, from, !on_group)) {
        u->foreign++;
        u->d->counters.upstream_foreign++;
        char who[96];
        tf_net_format(from, who, sizeof(who));
        tf_log_rl(ulog(u), &u->rl_foreign, now, TF_LOG_DEBUG, TF_LG_UPSTREAM,
                  "ignoring a datagram from %s (the host is %s)", who, u->addr_text);
        return;
    }
    int r = tf_sdk2_dgram_decode(data, len, &type, &p, &n, &err);
    if (r < 0) {
        count_error(u, r);
        tf_log_rl(ulog(u), &u->rl_decode, now, TF_LOG_WARN, TF_LG_UPSTREAM,
                  "%s: bad SDK2 datagram (%zu bytes) at byte %zu: %s", u->addr_text, len,
                  err.offset, tf_strerror(r));
        return;
    }
    switch (type) {
    case TF_PKT_HERE_I_AM: {
        tf_me me;
        if ((r = tf_me_decode(&me, p, n, &err)) < 0) {
            count_error(u, r);
            return;
        }
        if (u->state != UP_CONNECTING || on_group)
            return; /* an announcement, or a repeat */
        memcpy(&u->host, from, sizeof(struct sockaddr_in));
        u->have_host = true;
        tf_net_format(from, u->addr_text, sizeof(u->addr_text));
        tf_log(ulog(u), TF_LOG_INFO, TF_LG_UPSTREAM, "SDK2 host %s (\"%.60s\") answered",
               u->addr_text, me.name);
        uv_timer_stop(&u->retry);
        reached_handshake(u);
        request_defs(u, now);
        start_retries(u);
        return;
    }
    case TF_PKT_BODYDEFS:
        if (u->have_host)
            got_defs(u, p, n, now);
        return;
    case TF_PKT_FRAME_OF_DATA:
        got_frame(u, p, n, now);
        return;
    case TF_PKT_GENERAL_REPLY:
        got_general_reply(u, p, n);
        return;
    default:
        return;
    }
}

static void req_recv(uv_udp_t *h, ssize_t nread, const uv_buf_t *buf, const struct sockaddr *addr,
                     unsigned flags) {
    tf_upstream *u = h->data;
    if (nread <= 0 || !addr || u->closing)
        return;
    if (flags & UV_UDP_PARTIAL) {
        count_error(u, TF_E_TOO_LARGE);
        return;
    }
    sdk2_dgram(u, (const uint8_t *)buf->base, (size_t)nread, addr, false);
}

static void mc_recv(uv_udp_t *h, ssize_t nread, const uv_buf_t *buf, const struct sockaddr *addr,
                    unsigned flags) {
    tf_upstream *u = h->data;
    if (nread <= 0 || !addr || u->closing)
        return;
    if (flags & UV_UDP_PARTIAL) {
        count_error(u, TF_E_TOO_LARGE);
        return;
    }
    sdk2_dgram(u, (const uint8_t *)buf->base, (size_t)nread, addr, true);
}

/* Opens the request socket and the group socket, joins the group on the configured
 * interface (joining on "any" picks the default-route card and hears nothing from a host
 * on another interface), then says HELLO_WORLD. */
static void sdk2_connect(tf_upstream *u) {
    char why[300];
    int r = uv_udp_init(u->d->loop, &u->req_udp);
    if (r == 0) {
        u->req_open = true;
        u->req_udp.data = u;
        r = uv_udp_init(u->d->loop, &u->mc_udp);
    }
    if (r < 0) {
        snprintf(why, sizeof(why), "udp socket: %s", uv_strerror(r));
        drop(u, why);
        return;
    }
    u->mc_open = true;
    u->mc_udp.data = u;
    set_state(u, UP_CONNECTING, u->addr_text);
    struct sockaddr_storage bound;
    r = tf_net_udp_bind(&u->req_udp, u->iface, 0, &bound);
    if (r == 0)
        r = uv_udp_set_broadcast(&u->req_udp, 1);
    if (r < 0) {
        snprintf(why, sizeof(why), "binding the request socket to %s: %s", u->iface,
                 uv_strerror(r));
        goto fail;
    }
    /* Bound to the group address itself, the socket hears only that group (Linux); the
     * wildcard is the fallback where that is refused. */
    r = uv_udp_bind(&u->mc_udp, (const struct sockaddr *)&u->group_addr, UV_UDP_REUSEADDR);
    if (r < 0) {
        struct sockaddr_in any;
        uv_ip4_addr("0.0.0.0", tf_net_port((const struct sockaddr *)&u->group_addr), &any);
        r = uv_udp_bind(&u->mc_udp, (const struct sockaddr *)&any, UV_UDP_REUSEADDR);
    }
    char group_ip[64];
    uv_ip4_name((const struct sockaddr_in *)&u->group_addr, group_ip, sizeof(group_ip));
    if (r == 0)
        r = uv_udp_set_membership(&u->mc_udp, group_ip, u->iface, UV_JOIN_GROUP);
    if (r < 0) {
        snprintf(why, sizeof(why), "joining %s on %s: %s", u->group_text, u->iface,
                 uv_strerror(r));
        goto fail;
    }
    /* Frames can come in bursts at the rate of a LAN; a larger buffer rides them out. */
    int rcvbuf = 4 << 20;
    uv_recv_buffer_size((uv_handle_t *)&u->mc_udp, &rcvbuf);
    r = uv_udp_recv_start(&u->req_udp, udp_alloc, req_recv);
    if (r == 0)
        r = uv_udp_recv_start(&u->mc_udp, udp_alloc, mc_recv);
    if (r < 0) {
        snprintf(why, sizeof(why), "udp receive: %s", uv_strerror(r));
        goto fail;
    }
    send_request(u, TF_PKT_HELLO_WORLD, u->me, sizeof(u->me));
    start_retries(u);
    return;
fail:
    tf_log_rl(ulog(u), &u->rl_connect, uv_hrtime(), TF_LOG_WARN, TF_LG_UPSTREAM, "%s", why);
    drop(u, why);
}

/* ---- tick: stall detection and the rate ---- */

static void tick_fire(uv_timer_t *t) {
    tf_upstream *u = t->data;
    uint64_t now = uv_hrtime();
    u->rate[u->rate_next % RATE_SAMPLES].ns = now;
    u->rate[u->rate_next % RATE_SAMPLES].frames = u->frames;
    u->rate_next++;
    if (u->state == UP_STREAMING) {
        uint64_t since = u->last_frame_ns > u->conn_ns ? u->last_frame_ns : u->conn_ns;
        uint64_t stall = (uint64_t)u->d->cfg.upstream.stall_ms * 1000000u;
        if (now - since >= stall) {
            char detail[96];
            snprintf(detail, sizeof(detail), "no frame for %.1f s", (double)(now - since) / 1e9);
            tf_log(ulog(u), TF_LOG_WARN, TF_LG_UPSTREAM, "%s: stalled: %s", u->addr_text,
                   detail);
            set_state(u, UP_STALLED, detail);
        }
    }
}

static void start_tick(tf_upstream *u) {
    uint32_t ms = u->d->cfg.upstream.stall_ms / 4;
    if (ms > TICK_MAX_MS)
        ms = TICK_MAX_MS;
    if (ms < TICK_MIN_MS)
        ms = TICK_MIN_MS;
    if (tick_running(u) && ms == u->tick_ms)
        return;
    u->tick_ms = ms;
    uv_timer_start(&u->tick, tick_fire, ms, ms);
}

/* Frames over the last second, from the tick samples. */
static double measured_rate(const tf_upstream *u, uint64_t now) {
    if (u->rate_next == 0)
        return 0;
    for (unsigned k = 1; k <= RATE_SAMPLES && k <= u->rate_next; k++) {
        unsigned i = (u->rate_next - k) % RATE_SAMPLES;
        if (now - u->rate[i].ns >= 1000000000ull || k == RATE_SAMPLES || k == u->rate_next) {
            uint64_t dt = now - u->rate[i].ns;
            if (dt == 0)
                return 0;
            return (double)(u->frames - u->rate[i].frames) * 1e9 / (double)dt;
        }
    }
    return 0;
}

/* ---- connect ---- */

static void connect_now(tf_upstream *u) {
    if (u->closing)
        return;
    uv_timer_stop(&u->backoff);
    u->have_host = false;
    u->got_defs = false;
    u->have_iframe = false;
    u->frames_conn = 0;
    u->tries = 0;
    u->last_defs_req_ns = 0;
    u->attempts++;
    if (!u->configured && configure(u) < 0) {
        tf_log_rl(ulog(u), &u->rl_connect, uv_hrtime(), TF_LOG_ERROR, TF_LG_UPSTREAM, "%s",
                  u->last_error);
        connection_gone(u);
        return;
    }
    if (u->mode == TF_UPSTREAM_TCP)
        tcp_connect(u);
    else
        sdk2_connect(u);
}

/* ---- the module interface ---- */

int tf_upstream_new(tf_daemon *d, tf_upstream **ret) {
    tf_upstream *u = calloc(1, sizeof(*u));
    if (!u)
        return TF_E_NOMEM;
    u->frame = tf_frame_new();
    if (!u->frame) {
        free(u);
        return TF_E_NOMEM;
    }
    u->d = d;
    u->state = UP_IDLE;
    u->state_ns = uv_hrtime();
    u->rng = uv_hrtime() ^ ((uint64_t)getpid() << 32) ^ (uint64_t)(uintptr_t)u;
    if (u->rng == 0)
        u->rng = 1;
    u->rl_connect = (tf_ratelimit)TF_RATELIMIT_INIT(60ull * 1000000000ull, 10);
    u->rl_decode = (tf_ratelimit)TF_RATELIMIT_INIT(10ull * 1000000000ull, 10);
    u->rl_foreign = (tf_ratelimit)TF_RATELIMIT_INIT(10ull * 1000000000ull, 3);
    uv_timer_init(d->loop, &u->backoff);
    uv_timer_init(d->loop, &u->retry);
    uv_timer_init(d->loop, &u->tick);
    u->backoff.data = u->retry.data = u->tick.data = u;
    u->timers_open = 3;
    tf_me me;
    memset(&me, 0, sizeof(me));
    snprintf(me.name, sizeof(me.name), "takefilld %s", TF_VERSION);
    me.version[0] = 0;
    me.version[1] = 1;
    tf_me_encode(&me, u->me, sizeof(u->me));
    snprintf(u->url, sizeof(u->url), "%s", d->cfg.upstream.url);
    snprintf(u->addr_text, sizeof(u->addr_text), "%s", d->cfg.upstream.url);
    *ret = u;
    return 0;
}

int tf_upstream_start(tf_upstream *u) {
    start_tick(u);
    connect_now(u);
    return 0;
}

void tf_upstream_reconfigure(tf_upstream *u) {
    if (u->closing)
        return;
    start_tick(u);
    const tf_config *c = &u->d->cfg;
    if (strcmp(u->url, c->upstream.url) == 0 && strcmp(u->iface, c->upstream.interface) == 0 &&
        strcmp(u->group_text, c->upstream.group) == 0 && u->max_payload == c->upstream.max_payload)
        return; /* only timings changed: they are read where they are used */
    tf_log(ulog(u), TF_LOG_INFO, TF_LG_UPSTREAM, "upstream settings changed: reconnecting to %s",
           c->upstream.url);
    u->failures = 0;
    u->configured = false;
    u->reconnect_now = true;
    if (u->state == UP_BACKOFF || (!u->conn_open && !u->req_open && !u->mc_open)) {
        u->reconnect_now = false;
        connect_now(u);
    } else {
        drop(u, "reconfigured");
    }
}

static void timer_closed(uv_handle_t *h) {
    tf_upstream *u = h->data;
    u->timers_open--;
    closing_check(u);
}

static void closing_check(tf_upstream *u) {
    if (!u->closing || u->conn_open || u->req_open || u->mc_open || u->timers_open > 0)
        return;
    tf_daemon *d = u->d;
    void (*done)(tf_daemon *) = u->done;
    tf_frame_free(u->frame);
    free(u);
    if (done)
        done(d);
}

void tf_upstream_close(tf_upstream *u, void (*done)(tf_daemon *d)) {
    if (!u || u->closing)
        return;
    u->closing = true;
    u->done = done;
    u->state = UP_CLOSING;
    uv_timer_stop(&u->backoff);
    uv_timer_stop(&u->retry);
    uv_timer_stop(&u->tick);
    uv_close((uv_handle_t *)&u->backoff, timer_closed);
    uv_close((uv_handle_t *)&u->retry, timer_closed);
    uv_close((uv_handle_t *)&u->tick, timer_closed);
    close_connection(u);
}

/* ---- status ---- */

cJSON *tf_upstream_status(tf_upstream *u, uint64_t now_ns) {
    cJSON *o = cJSON_CreateObject();
    if (!o)
        return NULL;
    bool ok = true;
#define ADD_STR(k, v) ok &= cJSON_AddStringToObject(o, (k), (v)) != NULL
#define ADD_NUM(k, v) ok &= cJSON_AddNumberToObject(o, (k), (double)(v)) != NULL
    ADD_STR("mode", u->mode == TF_UPSTREAM_SDK2 ? "sdk2" : "tcp");
    ADD_STR("url", u->url);
    ADD_STR("address", u->addr_text);
    if (u->mode == TF_UPSTREAM_SDK2) {
        ADD_STR("interface", u->iface);
        ADD_STR("group", u->group_text);
        ok &= cJSON_AddBoolToObject(o, "host_known", u->have_host) != NULL;
    }
    ADD_STR("state", state_names[u->state]);
    ADD_NUM("state_s", round((double)(now_ns - u->state_ns) / 1e6) / 1e3);
    ADD_NUM("frames", u->frames);
    ADD_NUM("frames_connection", u->frames_conn);
    ADD_NUM("rate_hz", round(measured_rate(u, now_ns) * 100) / 100);
    if (u->last_frame_ns)
        ADD_NUM("last_frame_age_s", round((double)(now_ns - u->last_frame_ns) / 1e6) / 1e3);
    else
        ok &= cJSON_AddNullToObject(o, "last_frame_age_s") != NULL;
    if (u->d->upstream_rate_hz > 0)
        ADD_NUM("host_rate_hz", u->d->upstream_rate_hz);
    ADD_NUM("attempts", u->attempts);
    ADD_NUM("reconnects", u->reconnects);
    ADD_NUM("iframe_gaps", u->iframe_gaps);
    ADD_NUM("iframe_skipped", u->iframe_skipped);
    ADD_NUM("bodydefs_requests", u->defs_requests);
    ADD_NUM("shape_mismatches", u->shape_mismatches);
    if (u->mode == TF_UPSTREAM_SDK2)
        ADD_NUM("foreign_datagrams", u->foreign);
    ADD_NUM("decode_errors_total", u->decode_errors);
    cJSON *errs = cJSON_AddObjectToObject(o, "decode_errors");
    ok &= errs != NULL;
    for (size_t i = 0; errs && i < u->n_errs; i++)
        ok &= cJSON_AddNumberToObject(errs, tf_error_name(u->errs[i].code),
                                      (double)u->errs[i].n) != NULL;
    if (u->last_error[0])
        ADD_STR("last_error", u->last_error);
    else
        ok &= cJSON_AddNullToObject(o, "last_error") != NULL;
#undef ADD_STR
#undef ADD_NUM
    if (!ok) {
        cJSON_Delete(o);
        return NULL;
    }
    return o;
}
