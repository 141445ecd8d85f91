/* takefilld's downstream: the TCP server of the native framing that fans each frame out to
 * every subscribed client, cutting off (or, for latest-only viewers, thinning) slow ones. */
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "daemon.h"
#include "tf_error.h"

/* How long a client that is cut off may take to read its last bytes (the ERROR among them)
 * before its connection is closed anyway. Short: such a client is usually not reading. */
#define DS_LINGER_MS 500
/* Clients send only small requests; anything larger is garbage and closes the connection. */
#define DS_CLIENT_MAX_PAYLOAD (64u * 1024u)
/* The heartbeat timer looks at every client this many times per heartbeat period, so an
 * idle client hears from the server between 1 and 1.25 periods after the last message. */
#define DS_HB_CHECKS 4
/* Messages for one client are gathered during a loop turn and written with one writev: an
 * upstream read often carries dozens of frames, and one syscall (and one wake-up of the
 * client) per frame per client would cost more than everything else the daemon does. */
#define DS_BATCH_MAX 128
#define DS_CHANNELS 2
#define DS_FLAG_LATEST_ONLY 1u

/* One writev's worth of messages for one client: headers per message (each carries this
 * connection's seq), payloads shared. Lives until the write callback. */
typedef struct ds_batch {
    uv_write_t req;
    unsigned n;
    unsigned frames;       /* of them, broadcast frames (the per-client accounting) */
    bool is_frame[DS_BATCH_MAX];
    size_t bytes;
    tf_msgbuf *payload[DS_BATCH_MAX];
    uint8_t hdr[DS_BATCH_MAX][TF_TKFL_HDR];
} ds_batch;

/* A client's frame accounting (status; docs/RELIABILITY.md): every frame released on its
 * channel while it was subscribed is offered; offered = sent + dropped (latest only) +
 * refused (could not be queued), and once its writes are done sent = written + unsent
 * (queued but cut off or failed before the kernel took it). */
typedef struct ds_frame_counts {
    uint64_t offered, sent, dropped, refused, written, unsent;
} ds_frame_counts;

/* A client that has left, as the status "clients" section keeps it. */
#define DS_DEPARTED 64
typedef struct ds_departed {
    char addr[64];
    char why[160];
    int channel;           /* -1: never subscribed */
    bool latest_only;
    double connected_s;
    ds_frame_counts fc;
} ds_departed;

typedef struct ds_client {
    tf_conn conn;          /* conn.data points back here */
    ds_batch *batch;       /* messages not yet handed to libuv, in order */
    tf_downstream *s;
    struct ds_client *prev, *next;
    char addr[64];
    uint64_t connected_ns;
    uint64_t last_tx_ns;   /* when the last message was queued, for heartbeats */
    ds_frame_counts fc;
    uint64_t patches_sent;
    char why[160];         /* why it left, once it is leaving */
    size_t batch_mem;      /* bytes of the batches libuv still holds for it */
    uint32_t channel, flags;
    uint32_t defs_gen;     /* generation of the definitions it was last sent */
    bool counted;          /* holds one of max_clients (refused clients do not) */
    bool hello;            /* said HELLO_WORLD: gets BODYDEFS and DEFS_CHANGED */
    bool defs_sent;
    bool subscribed;       /* gets frames of `channel` */
    bool dropped;          /* being cut off; counted once */
} ds_client;

struct tf_downstream {
    tf_daemon *d;
    uv_tcp_t server;
    uv_timer_t heartbeat;
    uv_prepare_t flush_prepare; /* flushes what timers queued, before the loop blocks */
    uv_check_t flush_check;     /* flushes what I/O callbacks queued */
    bool flush_armed;
    int open_handles;      /* server, timer, prepare, check, until their close callbacks */
    bool listening, closing;
    struct sockaddr_storage bound;
    uint32_t hb_period_ms; /* the timer's current repeat */
    ds_client *clients, *clients_last; /* in order of connection: the first is written first */
    uint32_t n_counted;
    tf_msgbuf *newest[DS_CHANNELS];
    tf_msgbuf *empty_frame, *empty_defs; /* answers when there is nothing yet */
    tf_msgbuf *defs_changed;             /* DEFS_CHANGED of defs_changed_gen, shared */
    uint32_t defs_changed_gen;
    uint8_t me[TF_ME_SIZE];
    tf_ratelimit rl_accept, rl_drop;
    void (*done)(tf_daemon *d);
    /* The last DS_DEPARTED clients that left, with their final accounting. */
    ds_departed departed[DS_DEPARTED];
    uint64_t n_departed;
};

/* ---- helpers ---- */

static void put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}



static uint64_t queue_limit(const tf_downstream *s) { return s->d->cfg.downstream.queue_limit; }

static bool latest_only(const ds_client *c) { return (c->flags & DS_FLAG_LATEST_ONLY) != 0; }

/* ---- batched writes ---- */

static void batch_free(ds_batch *b) {
    if (!b)
        return;
    for (unsigned i = 0; i < b->n; i++)
        tf_msgbuf_unref(b->payload[i]);
    free(b);
}

/* The socket failed under a write: the peer is gone (reset, broken pipe). */
static void client_lost(ds_client *c, int status) {
    if (!c->why[0])
        snprintf(c->why, sizeof(c->why), "write failed: %s", uv_strerror(status));
    tf_conn_close(&c->conn);
}

/* A batch that will never reach the kernel: its frames are unsent. */
static void batch_discard(ds_client *c, ds_batch *b) {
    if (!b)
        return;
    c->fc.unsent += b->frames;
    batch_free(b);
}

static void batch_written(uv_write_t *req, int status) {
    ds_batch *b = (ds_batch *)req;
    tf_conn *conn = req->handle->data;
    ds_client *c = conn->data;
    c->batch_mem -= sizeof(*b);
    if (status == 0)
        c->fc.written += b->frames;
    else
        c->fc.unsent += b->frames;
    batch_free(b);
    /* A failed write means the peer is gone: nothing later can reach it either. */
    if (status < 0 && status != UV_ECANCELED)
        client_lost(c, status);
}

/* Hands the client's gathered messages to libuv as one write (libuv tries it at once). */
static void client_flush(ds_client *c) {
    ds_batch *b = c->batch;
    if (!b)
        return;
    c->batch = NULL;
    if (!tf_conn_usable(&c->conn)) {
        batch_discard(c, b);
        return;
    }
    uv_buf_t bufs[2 * DS_BATCH_MAX];
    unsigned nb = 0;
    for (unsigned i = 0; i < b->n; i++) {
        bufs[nb++] = uv_buf_init((char *)b->hdr[i], TF_TKFL_HDR);
        if (b->payload[i] && b->payload[i]->len)
            bufs[nb++] = uv_buf_init((char *)b->payload[i]->data, (unsigned)b->payload[i]->len);
    }
    /* Most batches fit the socket buffer: written at once, they need no request, no
     * callback and no change of the poll set. libuv refuses the try while older writes
     * wait in its queue, so the order holds. */
    int r = uv_try_write((uv_stream_t *)&c->conn.tcp, bufs, nb);
    if (r == UV_EAGAIN || r == UV_ENOSYS)
        r = 0;
    if (r < 0) {
        batch_discard(c, b);
        client_lost(c, r);
        return;
    }
    /* The frames the try wrote whole are written; the rest go with the request. */
    size_t whole = (size_t)r;
    for (unsigned i = 0; i < b->n; i++) {
        size_t len = TF_TKFL_HDR + (b->payload[i] ? b->payload[i]->len : 0);
        if (whole < len)
            break;
        whole -= len;
        if (b->is_frame[i]) {
            c->fc.written++;
            b->frames--;
        }
    }
    size_t done = (size_t)r;
    unsigned first = 0;
    while (first < nb && done >= bufs[first].len)
        done -= bufs[first++].len;
    if (first == nb) {
        batch_free(b);
        return;
    }
    bufs[first].base += done;
    bufs[first].len -= done;
    r = uv_write(&b->req, (uv_stream_t *)&c->conn.tcp, bufs + first, nb - first,
                 batch_written);
    if (r < 0) {
        batch_discard(c, b);
        client_lost(c, r);
        return;
    }
    c->batch_mem += sizeof(*b);
}

static void flush_all(tf_downstream *s) {
    for (ds_client *c = s->clients; c; c = c->next)
        client_flush(c);
    if (s->flush_armed) {
        uv_prepare_stop(&s->flush_prepare);
        uv_check_stop(&s->flush_check);
        s->flush_armed = false;
    }
}

static void on_flush_prepare(uv_prepare_t *h) { flush_all(h->data); }
static void on_flush_check(uv_check_t *h) { flush_all(h->data); }

/* What queue_limit bounds: the bytes the kernel would not take yet, queued in libuv, and
 * the batch structs that hold them (a slow reader at 120 Hz has one small batch per frame,
 * so counting payload bytes alone would let it hold several times the limit). What is
 * gathered for this loop turn is not counted; a batch is at most DS_BATCH_MAX messages and
 * goes out at the end of the turn (one upstream read can hold a long burst of frames). */
static size_t client_queue(const ds_client *c) {
    return tf_conn_queue(&c->conn) + c->batch_mem;
}

/* Everything not taken yet, for status. */
static size_t client_pending(const ds_client *c) {
    return client_queue(c) + (c->batch ? c->batch->bytes : 0);
}

/* Queues one message (payload NULL = empty) behind the ones already gathered, and notes the
 * time for the heartbeat. The message gets its seq now, so the order is the call order. */
static int client_queue_msg(ds_client *c, uint16_t type, tf_msgbuf *payload, uint64_t now,
                            bool frame) {
    if (!tf_conn_usable(&c->conn))
        return UV_EPIPE;
    size_t n = payload ? payload->len : 0;
    if (n > UINT32_MAX)
        return TF_E_TOO_LARGE;
    ds_batch *b = c->batch;
    if (!b) {
        b = malloc(sizeof(*b));
        if (!b)
            return TF_E_NOMEM;
        b->n = 0;
        b->bytes = 0;
        b->frames = 0;
        c->batch = b;
    }
    b->is_frame[b->n] = frame;
    b->frames += frame;
    tf_tkfl_hdr_encode(type, (uint32_t)n, c->conn.tx_seq++, b->hdr[b->n]);
    b->payload[b->n++] = tf_msgbuf_ref(payload);
    b->bytes += TF_TKFL_HDR + n;
    c->conn.msgs_out++;
    c->last_tx_ns = now;
    tf_downstream *s = c->s;
    if (b->n == DS_BATCH_MAX || s->closing) {
        client_flush(c);
    } else {
        if (!s->flush_armed) {
            uv_prepare_start(&s->flush_prepare, on_flush_prepare);
            uv_check_start(&s->flush_check, on_flush_check);
            s->flush_armed = true;
        }
    }
    return 0;
}

static int client_send(ds_client *c, uint16_t type, tf_msgbuf *payload, uint64_t now) {
    return client_queue_msg(c, type, payload, now, false);
}

static int client_send_bytes(ds_client *c, uint16_t type, const void *p, size_t n,
                             uint64_t now) {
    if (n == 0)
        return client_send(c, type, NULL, now);
    tf_msgbuf *b = tf_msgbuf_copy(p, n);
    if (!b)
        return TF_E_NOMEM;
    int r = client_send(c, type, b, now);
    tf_msgbuf_unref(b);
    return r;
}

/* Cuts a client off: ERROR (it may never read it), then a shutdown bounded by the linger. */
static void client_cut(ds_client *c, int code, const char *text) {
    if (!tf_conn_usable(&c->conn))
        return;
    c->dropped = true;
    snprintf(c->why, sizeof(c->why), "cut off: %s", text);
    /* What was gathered for it is dropped with it, and so are the sequence numbers it
     * took, so that the ERROR follows the last message sent without a gap. */
    if (c->batch) {
        c->conn.tx_seq -= c->batch->n;
        c->conn.msgs_out -= c->batch->n;
        batch_discard(c, c->batch);
        c->batch = NULL;
    }
    tf_conn_send_error(&c->conn, code, "%s", text);
    tf_conn_shutdown(&c->conn, DS_LINGER_MS);
}

static void drop_slow(ds_client *c, uint64_t now) {
    tf_downstream *s = c->s;
    tf_daemon *d = s->d;
    size_t q = client_queue(c);
    d->counters.clients_dropped_slow++;
    tf_log_rl(&d->log, &s->rl_drop, now, TF_LOG_WARN, TF_LG_FANOUT,
              "client %s too slow: %zu bytes queued, over queue_limit %" PRIu64
              "; disconnected after %" PRIu64 " frames",
              c->addr, q, queue_limit(s), c->fc.sent);
    char why[128];
    snprintf(why, sizeof(why), "client too slow: %zu bytes queued, over the limit of %" PRIu64,
             q, queue_limit(s));
    client_cut(c, TF_E_TOO_LARGE, why);
}

static void drop_error(ds_client *c, int code, const char *what, const char *detail,
                       uint64_t offset) {
    tf_downstream *s = c->s;
    tf_daemon *d = s->d;
    d->counters.clients_dropped_error++;
    char text[400];
    snprintf(text, sizeof(text), "%s at stream offset %" PRIu64 ": %s", what, offset, detail);
    tf_log_rl(&d->log, &s->rl_drop, uv_hrtime(), TF_LOG_WARN, TF_LG_FANOUT,
              "client %s: %s; disconnected", c->addr, text);
    client_cut(c, code, text);
}

/* Sends the current definitions to a client that said HELLO_WORLD: BODYDEFS the first
 * time, DEFS_CHANGED when it already holds an older generation. */
static void client_sync_defs(ds_client *c, uint64_t now) {
    tf_downstream *s = c->s;
    tf_daemon *d = s->d;
    if (!c->hello || !d->defs_msg || !tf_conn_usable(&c->conn))
        return;
    if (c->defs_sent && c->defs_gen == d->generation)
        return;
    if (!c->defs_sent) {
        if (client_send(c, TF_PKT_BODYDEFS, d->defs_msg, now) < 0)
            return;
    } else {
        if (!s->defs_changed || s->defs_changed_gen != d->generation) {
            tf_msgbuf *b = tf_msgbuf_new(4 + d->defs_msg->len);
            if (!b)
                return; /* retried at the next frame or change */
            put_u32(b->data, d->generation);
            memcpy(b->data + 4, d->defs_msg->data, d->defs_msg->len);
            b->len = 4 + d->defs_msg->len;
            tf_msgbuf_unref(s->defs_changed);
            s->defs_changed = b;
            s->defs_changed_gen = d->generation;
        }
        if (client_send(c, TF_PKT_DEFS_CHANGED, s->defs_changed, now) < 0)
            return;
    }
    c->defs_sent = true;
    c->defs_gen = d->generation;
}

/* ---- requests ---- */

/* The answer to one GENERAL_REQUEST: a type and either 4 bytes in out (*ret_n) or, for
 * GetFrameOfData, the newest frame in *ret_buf (borrowed). */
static uint16_t general_reply(tf_downstream *s, uint32_t channel, const uint8_t *p, size_t n,
                              uint8_t out[4], size_t *ret_n, tf_msgbuf **ret_buf) {
    const tf_host_info host = tf_daemon_host_info(s->d);
    uint16_t t = tf_general_answer(&host, p, n, out, ret_n);
    *ret_buf = NULL;
    if (t == TF_PKT_FRAME_OF_DATA)
        *ret_buf = s->newest[channel] ? s->newest[channel] : s->empty_frame;
    return t;
}

static void client_msg(tf_conn *conn, const tf_tkfl_msg *m) {
    ds_client *c = conn->data;
    tf_downstream *s = c->s;
    tf_daemon *d = s->d;
    const uint8_t *p = m->payload;
    size_t n = m->hdr.length;
    uint64_t now = uv_hrtime();
    /* The stream offset of this message's payload, for error texts. */
    uint64_t at = conn->dec.stream_offset - n;
    tf_decode_err err = {0, 0};
    int r;
    switch (m->hdr.type) {
    case TF_PKT_HELLO_WORLD: {
        tf_me me;
        if ((r = tf_me_decode(&me, p, n, &err)) < 0) {
            drop_error(c, r, "bad HELLO_WORLD", tf_strerror(r), at + err.offset);
            return;
        }
        if (client_send_bytes(c, TF_PKT_HERE_I_AM, s->me, sizeof(s->me), now) < 0)
            return;
        if (!c->hello)
            tf_log(&d->log, TF_LOG_INFO, TF_LG_FANOUT, "client %s is \"%s\"", c->addr, me.name);
        c->hello = true;
        /* A repeated HELLO_WORLD gets the definitions again, as a first one would. */
        if (c->defs_sent && c->defs_gen == d->generation && d->defs_msg)
            client_send(c, TF_PKT_BODYDEFS, d->defs_msg, now);
        else
            client_sync_defs(c, now);
        break;
    }
    case TF_PKT_ARE_YOU_THERE:
        client_send_bytes(c, TF_PKT_HERE_I_AM, s->me, sizeof(s->me), now);
        break;
    case TF_PKT_REQUEST_BODYDEFS:
        if (d->defs_msg) {
            if (client_send(c, TF_PKT_BODYDEFS, d->defs_msg, now) == 0) {
                c->defs_sent = true;
                c->defs_gen = d->generation;
            }
        } else {
            client_send(c, TF_PKT_BODYDEFS, s->empty_defs, now);
        }
        break;
    case TF_PKT_REQUEST_FRAME: {
        tf_msgbuf *f = s->newest[c->channel];
        client_send(c, TF_PKT_FRAME_OF_DATA, f ? f : s->empty_frame, now);
        break;
    }
    case TF_PKT_GENERAL_REQUEST: {
        uint8_t out[4];
        size_t on;
        tf_msgbuf *buf;
        uint16_t type = general_reply(s, c->channel, p, n, out, &on, &buf);
        if (buf)
            client_send(c, type, buf, now);
        else
            client_send_bytes(c, type, out, on, now);
        break;
    }
    case TF_PKT_SUBSCRIBE: {
        uint32_t ch, fl;
        if ((r = tf_subscribe_decode(&ch, &fl, p, n, &err)) < 0) {
            drop_error(c, r, "bad SUBSCRIBE", tf_strerror(r), at + err.offset);
            return;
        }
        if (ch >= DS_CHANNELS) {
            drop_error(c, TF_E_RANGE, "bad SUBSCRIBE", "channel is neither 0 (live) nor 1 "
                       "(corrected)", at);
            return;
        }
        /* Logged when it changes only: a client may repeat SUBSCRIBE as often as it likes. */
        if (!c->subscribed || c->channel != ch || c->flags != fl)
            tf_log(&d->log, TF_LOG_INFO, TF_LG_FANOUT,
                   "client %s subscribed to the %s channel%s", c->addr,
                   ch == 0 ? "live" : "corrected",
                   (fl & DS_FLAG_LATEST_ONLY) ? " (latest only)" : "");
        c->channel = ch;
        c->flags = fl;
        c->subscribed = true;
        break;
    }
    case TF_PKT_HEARTBEAT:
    case TF_PKT_PUSH_BASEPOSITION:
    case TF_PKT_COMMENT:
    case TF_PKT_ERROR:
        break;
    default:
        client_send(c, TF_PKT_UNRECOGNIZED_COMMAND, NULL, now);
        break;
    }
}

static void client_end(tf_conn *conn, int status, const tf_decode_err *err) {
    ds_client *c = conn->data;
    if (err) {
        drop_error(c, status, "bad TKFL stream", tf_strerror(status), err->offset);
        return;
    }
    /* The client left, or its socket failed: nothing more can reach it. */
    if (!c->why[0])
        snprintf(c->why, sizeof(c->why), "%s", status == 0 ? "closed by the client"
                                                           : uv_strerror(status));
    if (!c->dropped && tf_conn_usable(conn))
        tf_log(&c->s->d->log, TF_LOG_INFO, TF_LG_FANOUT,
               "client %s left after %" PRIu64 " frames", c->addr, c->fc.sent);
    tf_conn_close(conn);
}

/* ---- life cycle ---- */

static void maybe_done(tf_downstream *s) {
    if (!s->closing || s->open_handles > 0 || s->clients)
        return;
    tf_daemon *d = s->d;
    void (*done)(tf_daemon *) = s->done;
    for (int i = 0; i < DS_CHANNELS; i++)
        tf_msgbuf_unref(s->newest[i]);
    tf_msgbuf_unref(s->empty_frame);
    tf_msgbuf_unref(s->empty_defs);
    tf_msgbuf_unref(s->defs_changed);
    if (d->down == s)
        d->down = NULL;
    free(s);
    if (done)
        done(d);
}

/* Every write of the client has completed or been cancelled by now (libuv runs their
 * callbacks before the close callback), so its accounting is final. */
static void record_departure(tf_downstream *s, const ds_client *c) {
    ds_departed *e = &s->departed[s->n_departed++ % DS_DEPARTED];
    snprintf(e->addr, sizeof(e->addr), "%s", c->addr);
    snprintf(e->why, sizeof(e->why), "%s", c->why[0] ? c->why : "daemon stopping");
    e->channel = c->subscribed ? (int)c->channel : -1;
    e->latest_only = latest_only(c);
    uint64_t now = uv_hrtime();
    e->connected_s = now > c->connected_ns ? (double)(now - c->connected_ns) / 1e9 : 0;
    e->fc = c->fc;
}

static void client_closed(tf_conn *conn) {
    ds_client *c = conn->data;
    tf_downstream *s = c->s;
    if (c->prev)
        c->prev->next = c->next;
    else
        s->clients = c->next;
    if (c->next)
        c->next->prev = c->prev;
    else
        s->clients_last = c->prev;
    if (c->counted)
        s->n_counted--;
    batch_discard(c, c->batch);
    c->batch = NULL;
    if (c->counted)
        record_departure(s, c);
    free(c);
    maybe_done(s);
}

static void on_connection(uv_stream_t *srv, int status) {
    tf_downstream *s = srv->data;
    tf_daemon *d = s->d;
    uint64_t now = uv_hrtime();
    if (status < 0) {
        tf_log_rl(&d->log, &s->rl_accept, now, TF_LOG_WARN, TF_LG_FANOUT, "accept: %s",
                  uv_strerror(status));
        return;
    }
    ds_client *c = calloc(1, sizeof(*c));
    if (!c)
        return; /* the connection waits in the backlog for the next try */
    if (tf_conn_init(d->loop, &c->conn, DS_CLIENT_MAX_PAYLOAD) < 0) {
        free(c);
        return;
    }
    c->s = s;
    c->conn.data = c;
    c->conn.on_msg = client_msg;
    c->conn.on_end = client_end;
    c->conn.on_close = client_closed;
    c->connected_ns = c->last_tx_ns = now;
    snprintf(c->addr, sizeof(c->addr), "?");
    c->prev = s->clients_last;
    if (s->clients_last)
        s->clients_last->next = c;
    else
        s->clients = c;
    s->clients_last = c;
    if (uv_accept(srv, (uv_stream_t *)&c->conn.tcp) < 0 || s->closing) {
        tf_conn_close(&c->conn);
        return;
    }
    struct sockaddr_storage peer;
    int len = (int)sizeof(peer);
    if (uv_tcp_getpeername(&c->conn.tcp, (struct sockaddr *)&peer, &len) == 0)
        tf_net_format((const struct sockaddr *)&peer, c->addr, sizeof(c->addr));
    if (s->n_counted >= d->cfg.downstream.max_clients) {
        d->counters.clients_rejected_full++;
        tf_log_rl(&d->log, &s->rl_accept, now, TF_LOG_WARN, TF_LG_FANOUT,
                  "client %s refused: %u clients connected (max_clients)", c->addr,
                  s->n_counted);
        c->dropped = true;
        tf_conn_send_error(&c->conn, TF_E_RANGE, "too many clients: max_clients is %u",
                           (unsigned)d->cfg.downstream.max_clients);
        tf_conn_shutdown(&c->conn, DS_LINGER_MS);
        return;
    }
    c->counted = true;
    s->n_counted++;
    d->counters.clients_accepted++;
    /* Frames are small and each must leave at once: Nagle would hold one back while the
     * previous is unacknowledged. */
    uv_tcp_nodelay(&c->conn.tcp, 1);
    if (tf_conn_start(&c->conn) < 0) {
        tf_conn_close(&c->conn);
        return;
    }
    tf_log(&d->log, TF_LOG_INFO, TF_LG_FANOUT, "client %s connected (%u of %u)", c->addr,
           s->n_counted, (unsigned)d->cfg.downstream.max_clients);
}

/* Heartbeats for idle clients; also applies a lowered queue_limit to clients that get no
 * frames at the moment. */
static void heartbeat_tick(uv_timer_t *t) {
    tf_downstream *s = t->data;
    tf_daemon *d = s->d;
    uint64_t now = uv_hrtime();
    uint64_t period_ns = (uint64_t)d->cfg.downstream.heartbeat_ms * 1000000u;
    uint64_t limit = queue_limit(s);
    uint8_t hb[8];
    for (int i = 0; i < 8; i++)
        hb[i] = (uint8_t)(now >> (8 * i));
    for (ds_client *c = s->clients, *next; c; c = next) {
        next = c->next;
        if (!c->counted || !tf_conn_usable(&c->conn))
            continue;
        size_t q = client_queue(c);
        if (q > limit) {
            if (!latest_only(c))
                drop_slow(c, now);
            continue; /* a latest-only client this far behind needs no heartbeat */
        }
        if (now - c->last_tx_ns >= period_ns)
            client_send_bytes(c, TF_PKT_HEARTBEAT, hb, sizeof(hb), now);
    }
    /* A reload may have changed heartbeat_ms. */
    uint32_t want = d->cfg.downstream.heartbeat_ms / DS_HB_CHECKS;
    if (want == 0)
        want = 1;
    if (want != s->hb_period_ms) {
        s->hb_period_ms = want;
        uv_timer_start(&s->heartbeat, heartbeat_tick, want, want);
    }
}

static void handle_closed(uv_handle_t *h) {
    tf_downstream *s = h->data;
    s->open_handles--;
    maybe_done(s);
}

int tf_downstream_new(tf_daemon *d, tf_downstream **ret) {
    tf_downstream *s = calloc(1, sizeof(*s));
    if (!s)
        return TF_E_NOMEM;
    s->d = d;
    int r = tf_daemon_make_me(s->me);
    if (r == 0)
        r = tf_daemon_make_empties(&s->empty_frame, &s->empty_defs);
    if (r == 0)
        r = uv_tcp_init(d->loop, &s->server);
    if (r < 0) {
        tf_msgbuf_unref(s->empty_frame);
        tf_msgbuf_unref(s->empty_defs);
        free(s);
        return r;
    }
    uv_timer_init(d->loop, &s->heartbeat);
    uv_prepare_init(d->loop, &s->flush_prepare);
    uv_check_init(d->loop, &s->flush_check);
    s->server.data = s->heartbeat.data = s->flush_prepare.data = s->flush_check.data = s;
    s->open_handles = 4;
    s->rl_accept = (tf_ratelimit)TF_RATELIMIT_INIT(10000000000ull, 5);
    s->rl_drop = (tf_ratelimit)TF_RATELIMIT_INIT(10000000000ull, 10);
    *ret = s;
    return 0;
}

int tf_downstream_start(tf_downstream *s) {
    tf_daemon *d = s->d;
    tf_config_addr a;
    int r = tf_config_split_hostport(d->cfg.downstream.listen, &a);
    if (r < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_FANOUT, "downstream.listen \"%s\": not HOST:PORT",
               d->cfg.downstream.listen);
        return r;
    }
    r = tf_net_tcp_listen(&s->server, a.host, a.port, on_connection, &s->bound);
    if (r < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_FANOUT, "listening on %s: %s",
               d->cfg.downstream.listen, uv_strerror(r));
        return r;
    }
    s->listening = true;
    s->hb_period_ms = d->cfg.downstream.heartbeat_ms / DS_HB_CHECKS;
    if (s->hb_period_ms == 0)
        s->hb_period_ms = 1;
    uv_timer_start(&s->heartbeat, heartbeat_tick, s->hb_period_ms, s->hb_period_ms);
    char text[96];
    tf_net_format((const struct sockaddr *)&s->bound, text, sizeof(text));
    tf_log(&d->log, TF_LOG_INFO, TF_LG_FANOUT, "listening on %s (max_clients %u)", text,
           (unsigned)d->cfg.downstream.max_clients);
    return 0;
}

const struct sockaddr *tf_downstream_addr(const tf_downstream *s) {
    return s && s->listening ? (const struct sockaddr *)&s->bound : NULL;
}

/* One message to every subscribed client of a channel; frames also become the channel's
 * newest (REQUEST_FRAME answers). */
static void fanout(tf_downstream *s, uint32_t channel, uint16_t type, tf_msgbuf *msg) {
    if (!s || s->closing || !msg || channel >= DS_CHANNELS)
        return;
    tf_daemon *d = s->d;
    bool frame = type == TF_PKT_FRAME_OF_DATA;
    if (frame) {
        tf_msgbuf_unref(s->newest[channel]);
        s->newest[channel] = tf_msgbuf_ref(msg);
    }
    uint64_t now = uv_hrtime();
    uint64_t limit = queue_limit(s);
    for (ds_client *c = s->clients, *next; c; c = next) {
        next = c->next;
        if (!c->subscribed || c->channel != channel || !tf_conn_usable(&c->conn))
            continue;
        /* Definitions that arrived without a change notice still reach it before a frame. */
        if (c->hello && (!c->defs_sent || c->defs_gen != d->generation))
            client_sync_defs(c, now);
        c->fc.offered += frame;
        if (latest_only(c) && client_queue(c) >= limit) {
            /* A viewer wants the newest frame, not every frame (nor late corrections):
             * skip until it catches up. */
            if (frame) {
                c->fc.dropped++;
                d->counters.client_frames_dropped_latest++;
            }
            continue;
        }
        if (client_queue_msg(c, type, msg, now, frame) < 0) {
            c->fc.refused += frame; /* net.c has closed it */
            continue;
        }
        if (frame)
            c->fc.sent++;
        else
            c->patches_sent++;
        if (!latest_only(c) && client_queue(c) > limit)
            drop_slow(c, now);
    }
}

void tf_downstream_broadcast(tf_downstream *s, uint32_t channel, tf_msgbuf *frame) {
    fanout(s, channel, TF_PKT_FRAME_OF_DATA, frame);
}

void tf_downstream_patch(tf_downstream *s, tf_msgbuf *patch) {
    fanout(s, 1, TF_PKT_PATCH, patch);
}

void tf_downstream_flush(tf_downstream *s) {
    if (s && !s->closing)
        flush_all(s);
}

void tf_downstream_defs_changed(tf_downstream *s) {
    if (!s || s->closing)
        return;
    uint64_t now = uv_hrtime();
    for (ds_client *c = s->clients; c; c = c->next)
        client_sync_defs(c, now);
}

void tf_downstream_close(tf_downstream *s, void (*done)(tf_daemon *d)) {
    if (!s)
        return;
    if (s->closing)
        return;
    s->closing = true;
    s->done = done;
    /* Each client gets what is already queued, then a clean end of stream. */
    flush_all(s);
    uv_close((uv_handle_t *)&s->server, handle_closed);
    uv_close((uv_handle_t *)&s->heartbeat, handle_closed);
    uv_close((uv_handle_t *)&s->flush_prepare, handle_closed);
    uv_close((uv_handle_t *)&s->flush_check, handle_closed);
    for (ds_client *c = s->clients; c; c = c->next)
        tf_conn_shutdown(&c->conn, DS_LINGER_MS);
}

/* "channel": "live", "corrected", or null (-1: never subscribed). */
static void add_channel(cJSON *e, int channel) {
    if (channel >= 0)
        cJSON_AddStringToObject(e, "channel", channel == 0 ? "live" : "corrected");
    else
        cJSON_AddNullToObject(e, "channel");
}

static void add_frame_counts(cJSON *e, const ds_frame_counts *fc) {
    cJSON_AddNumberToObject(e, "frames_offered", (double)fc->offered);
    cJSON_AddNumberToObject(e, "frames_sent", (double)fc->sent);
    cJSON_AddNumberToObject(e, "frames_dropped", (double)fc->dropped);
    cJSON_AddNumberToObject(e, "frames_refused", (double)fc->refused);
    cJSON_AddNumberToObject(e, "frames_written", (double)fc->written);
    cJSON_AddNumberToObject(e, "frames_unsent", (double)fc->unsent);
}

cJSON *tf_downstream_status(tf_downstream *s, uint64_t now_ns) {
    cJSON *o = cJSON_CreateObject();
    if (!o || !s)
        return o;
    tf_daemon *d = s->d;
    char text[96] = "";
    if (s->listening)
        tf_net_format((const struct sockaddr *)&s->bound, text, sizeof(text));
    cJSON_AddStringToObject(o, "listen", text);
    cJSON_AddNumberToObject(o, "connected", s->n_counted);
    cJSON_AddNumberToObject(o, "max_clients", d->cfg.downstream.max_clients);
    cJSON_AddNumberToObject(o, "queue_limit", d->cfg.downstream.queue_limit);
    cJSON_AddNumberToObject(o, "heartbeat_ms", d->cfg.downstream.heartbeat_ms);
    cJSON *list = cJSON_AddArrayToObject(o, "clients");
    if (!list)
        return o;
    for (const ds_client *c = s->clients; c; c = c->next) {
        if (!c->counted)
            continue;
        cJSON *e = cJSON_CreateObject();
        if (!e || !cJSON_AddItemToArray(list, e)) {
            cJSON_Delete(e);
            break;
        }
        const char *state = !tf_conn_usable(&c->conn) ? "closing"
                            : c->subscribed           ? "streaming"
                            : c->hello                ? "hello"
                                                      : "connected";
        cJSON_AddStringToObject(e, "address", c->addr);
        cJSON_AddStringToObject(e, "state", state);
        add_channel(e, c->subscribed ? (int)c->channel : -1);
        cJSON_AddNumberToObject(e, "flags", c->flags);
        cJSON_AddBoolToObject(e, "latest_only", latest_only(c));
        add_frame_counts(e, &c->fc);
        cJSON_AddNumberToObject(e, "patches_sent", (double)c->patches_sent);
        cJSON_AddNumberToObject(e, "queued_bytes", (double)client_pending(c));
        cJSON_AddNumberToObject(e, "connected_s",
                                now_ns > c->connected_ns ? (double)(now_ns - c->connected_ns) / 1e9
                                                         : 0.0);
    }
    /* The clients that left, oldest first, with why and their final accounting. */
    cJSON_AddNumberToObject(o, "departed_total", (double)s->n_departed);
    cJSON *gone = cJSON_AddArrayToObject(o, "departed");
    uint64_t n = s->n_departed < DS_DEPARTED ? s->n_departed : DS_DEPARTED;
    for (uint64_t i = s->n_departed - n; gone && i < s->n_departed; i++) {
        const ds_departed *g = &s->departed[i % DS_DEPARTED];
        cJSON *e = cJSON_CreateObject();
        if (!e || !cJSON_AddItemToArray(gone, e)) {
            cJSON_Delete(e);
            break;
        }
        cJSON_AddStringToObject(e, "address", g->addr);
        cJSON_AddStringToObject(e, "why", g->why);
        add_channel(e, g->channel);
        cJSON_AddBoolToObject(e, "latest_only", g->latest_only);
        cJSON_AddNumberToObject(e, "connected_s", round(g->connected_s * 1000) / 1000);
        add_frame_counts(e, &g->fc);
    }
    return o;
}
