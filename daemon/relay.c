/* takefilld's SDK2 UDP relay: answers stock Cortex SDK clients' requests and multicasts the
 * corrected frames from the same socket, keeping every pairing rule the stock client forces. */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "daemon.h"
#include "tf_error.h"

/* Peers remembered for the HERE_I_AM rule; forgetting one costs it an unasked HERE_I_AM
 * (safe), never a missing reply. */
#define RELAY_PEERS 64
/* Datagrams waiting in libuv past this are not multicast at all (and counted), as a lossy
 * medium would lose them: the relay never holds memory for a stalled interface. */
#define RELAY_QUEUE_LIMIT ((size_t)1 << 20)
#define RELAY_TEXT 64

typedef struct relay_peer {
    struct sockaddr_storage addr;
    bool used;
    bool greeted; /* has been sent HERE_I_AM */
} relay_peer;

/* The socket lives on the heap so that a reload that moves the relay to another interface
 * can close the old one (freed in its close callback) and open a new one at once. */
typedef struct relay_sock {
    uv_udp_t udp;
    tf_relay *r;
    struct sockaddr_storage bound;
} relay_sock;

struct tf_relay {
    tf_daemon *d;
    relay_sock *sock;       /* NULL when not running */
    int open_socks;         /* sockets not yet through their close callback */
    bool started, closing;
    struct sockaddr_storage group;
    char interface[RELAY_TEXT]; /* what the socket runs with (the config may have moved on) */
    char group_text[RELAY_TEXT];
    char failed[2 * RELAY_TEXT]; /* the last interface/group pair that could not be applied */
    uint16_t port;          /* the bound port, kept across an interface change */
    relay_peer peers[RELAY_PEERS];
    unsigned next_peer;
    uint64_t n_peers;       /* distinct peers seen (as far as the table can tell) */
    uint64_t last_rx_ns;
    tf_msgbuf *newest;      /* the last frame multicast, as sent */
    tf_msgbuf *empty_frame, *empty_defs;
    tf_frame *trim;         /* scratch for a frame that has to lose parts to fit */
    uint8_t me[TF_ME_SIZE];
    tf_ratelimit rl_send, rl_size, rl_peer;
    void (*done)(tf_daemon *d);
    uint8_t rbuf[65536];
};

/* ---- helpers ---- */



static relay_peer *peer_find(tf_relay *r, const struct sockaddr *addr) {
    for (unsigned i = 0; i < RELAY_PEERS; i++) {
        const struct sockaddr *known = (const struct sockaddr *)&r->peers[i].addr;
        if (r->peers[i].used && tf_net_same_addr(known, addr))
            return &r->peers[i];
    }
    relay_peer *p = &r->peers[r->next_peer++ % RELAY_PEERS];
    memset(p, 0, sizeof(*p));
    p->used = true;
    memcpy(&p->addr, addr,
           addr->sa_family == AF_INET6 ? sizeof(struct sockaddr_in6) : sizeof(struct sockaddr_in));
    r->n_peers++;
    return p;
}

/* The answer to one GENERAL_REQUEST: a type and either 4 bytes in out (*ret_n) or, for
 * GetFrameOfData, the newest frame in *ret_buf (borrowed). */
static uint16_t general_reply(tf_relay *r, const uint8_t *p, size_t n, uint8_t out[4],
                              size_t *ret_n, tf_msgbuf **ret_buf) {
    const tf_host_info host = tf_daemon_host_info(r->d);
    uint16_t t = tf_general_answer(&host, p, n, out, ret_n);
    *ret_buf = NULL;
    if (t == TF_PKT_FRAME_OF_DATA)
        *ret_buf = r->newest ? r->newest : r->empty_frame;
    return t;
}

/* ---- requests ---- */

static void udp_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
    relay_sock *k = h->data;
    *buf = uv_buf_init((char *)k->r->rbuf, sizeof(k->r->rbuf));
}

static void reply(tf_relay *r, uv_udp_t *udp, const struct sockaddr *to, uint16_t type,
                  tf_msgbuf *payload) {
    int e = tf_udp_send(udp, to, type, payload);
    if (e < 0)
        tf_log_rl(&r->d->log, &r->rl_send, uv_hrtime(), TF_LOG_WARN, TF_LG_RELAY,
                  "reply %s: %s", tf_pkt_name(type), e > -1000 ? uv_strerror(e) : tf_strerror(e));
}

static void reply_bytes(tf_relay *r, uv_udp_t *udp, const struct sockaddr *to, uint16_t type,
                        const void *p, size_t n) {
    int e = tf_udp_send_bytes(udp, to, type, p, n);
    if (e < 0)
        tf_log_rl(&r->d->log, &r->rl_send, uv_hrtime(), TF_LOG_WARN, TF_LG_RELAY,
                  "reply %s: %s", tf_pkt_name(type), e > -1000 ? uv_strerror(e) : tf_strerror(e));
}

static void udp_recv(uv_udp_t *udp, ssize_t nread, const uv_buf_t *buf,
                     const struct sockaddr *addr, unsigned flags) {
    relay_sock *k = udp->data;
    tf_relay *r = k->r;
    tf_daemon *d = r->d;
    if (nread <= 0 || !addr || (flags & UV_UDP_PARTIAL) || r->closing || r->sock != k)
        return;
    uint16_t type;
    const uint8_t *p;
    size_t n;
    tf_decode_err err;
    if (tf_sdk2_dgram_decode((const uint8_t *)buf->base, (size_t)nread, &type, &p, &n, &err) < 0)
        return; /* a malformed datagram is dropped: UDP has no one to tell */
    r->last_rx_ns = uv_hrtime();
    switch (type) {
    case TF_PKT_HERE_I_AM:
    case TF_PKT_COMMENT:
    case TF_PKT_BODYDEFS:
    case TF_PKT_FRAME_OF_DATA:
    case TF_PKT_GENERAL_REPLY:
    case TF_PKT_UNRECOGNIZED_REQUEST:
    case TF_PKT_UNRECOGNIZED_COMMAND:
    case TF_PKT_PUSH_BASEPOSITION:
        /* Replies and announcements are not requests (answering them could start an
         * endless exchange with another server), and PUSH_BASEPOSITION expects nothing. */
        return;
    default:
        break;
    }
    relay_peer *peer = peer_find(r, addr);
    /* A stock client drops every frame until it has seen HERE_I_AM; one whose HELLO_WORLD
     * was lost gets an unasked one (safe) before the answer to its first request. */
    if (!peer->greeted && type != TF_PKT_HELLO_WORLD && type != TF_PKT_ARE_YOU_THERE) {
        reply_bytes(r, udp, addr, TF_PKT_HERE_I_AM, r->me, sizeof(r->me));
        peer->greeted = true;
    }
    /* Exactly one reply per request: the stock client pairs each request with the next
     * reply through one shared counter. */
    switch (type) {
    case TF_PKT_HELLO_WORLD:
    case TF_PKT_ARE_YOU_THERE:
        reply_bytes(r, udp, addr, TF_PKT_HERE_I_AM, r->me, sizeof(r->me));
        if (!peer->greeted) {
            /* Limited: anyone can send datagrams from as many ports as they like. */
            char text[96];
            tf_net_format(addr, text, sizeof(text));
            tf_log_rl(&d->log, &r->rl_peer, r->last_rx_ns, TF_LOG_INFO, TF_LG_RELAY,
                      "SDK2 client %s said hello", text);
        }
        peer->greeted = true;
        break;
    case TF_PKT_REQUEST_BODYDEFS:
        reply(r, udp, addr, TF_PKT_BODYDEFS,
              d->defs_msg && d->defs_msg->len <= TF_SDK2_MAX_PAYLOAD ? d->defs_msg
                                                                     : r->empty_defs);
        break;
    case TF_PKT_REQUEST_FRAME:
        reply(r, udp, addr, TF_PKT_FRAME_OF_DATA, r->newest ? r->newest : r->empty_frame);
        break;
    case TF_PKT_GENERAL_REQUEST: {
        uint8_t out[4];
        size_t on;
        tf_msgbuf *b;
        uint16_t rtype = general_reply(r, p, n, out, &on, &b);
        if (b)
            reply(r, udp, addr, rtype, b);
        else
            reply_bytes(r, udp, addr, rtype, out, on);
        break;
    }
    default:
        reply(r, udp, addr, TF_PKT_UNRECOGNIZED_COMMAND, NULL);
        break;
    }
    d->counters.relay_requests++;
}

/* ---- the socket ---- */

static void sock_closed(uv_handle_t *h) {
    relay_sock *k = h->data;
    tf_relay *r = k->r;
    free(k);
    r->open_socks--;
    if (r->closing && r->open_socks == 0) {
        tf_daemon *d = r->d;
        void (*done)(tf_daemon *) = r->done;
        tf_msgbuf_unref(r->newest);
        tf_msgbuf_unref(r->empty_frame);
        tf_msgbuf_unref(r->empty_defs);
        tf_frame_free(r->trim);
        if (d->relay == r)
            d->relay = NULL;
        free(r);
        if (done)
            done(d);
    }
}

static void sock_close(tf_relay *r, relay_sock *k) {
    if (k && !uv_is_closing((uv_handle_t *)&k->udp))
        uv_close((uv_handle_t *)&k->udp, sock_closed);
}

/* Opens a socket bound to iface:port that multicasts through iface to group. The relay
 * answers and multicasts from this one socket, so both leave from the same IP. */
static int sock_open(tf_relay *r, const char *iface, int port, const char *group_text,
                     relay_sock **ret, struct sockaddr_storage *ret_group) {
    tf_daemon *d = r->d;
    tf_config_addr g;
    struct sockaddr_storage group;
    int e = tf_config_split_hostport(group_text, &g);
    if (e == 0)
        e = tf_net_addr(g.host, g.port, &group);
    if (e == 0 && group.ss_family != AF_INET)
        e = UV_EAFNOSUPPORT;
    if (e < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_RELAY, "relay.group \"%s\": not IPv4:PORT",
               group_text);
        return e;
    }
    relay_sock *k = calloc(1, sizeof(*k));
    if (!k)
        return TF_E_NOMEM;
    k->r = r;
    e = uv_udp_init(d->loop, &k->udp);
    if (e < 0) {
        free(k);
        return e;
    }
    k->udp.data = k;
    r->open_socks++;
    const char *step = "binding";
    e = tf_net_udp_bind(&k->udp, iface, port, &k->bound);
    if (e == 0) {
        step = "multicast interface";
        e = uv_udp_set_multicast_interface(&k->udp, iface);
    }
    if (e == 0) {
        /* Receivers on this machine (a viewer beside the daemon, the tests) hear the group
         * only with loopback on. */
        step = "multicast loop";
        e = uv_udp_set_multicast_loop(&k->udp, 1);
    }
    if (e == 0) {
        step = "receiving";
        e = uv_udp_recv_start(&k->udp, udp_alloc, udp_recv);
    }
    if (e < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_RELAY, "relay on %s:%d: %s: %s", iface, port, step,
               uv_strerror(e));
        sock_close(r, k);
        return e;
    }
    *ret = k;
    *ret_group = group;
    return 0;
}

/* A reload may move the relay to another interface or group (both are live keys). The
 * group only changes where frames go; a new interface needs a new socket, bound to the same
 * port. A pair that cannot be applied is logged once and the old socket keeps running. */
static void apply_config(tf_relay *r) {
    tf_daemon *d = r->d;
    const char *iface = d->cfg.relay.interface;
    const char *group = d->cfg.relay.group;
    if (!r->started || r->closing || !r->sock)
        return;
    if (strcmp(iface, r->interface) == 0 && strcmp(group, r->group_text) == 0)
        return;
    char pair[sizeof(r->failed)];
    snprintf(pair, sizeof(pair), "%s %s", iface, group);
    if (strcmp(pair, r->failed) == 0)
        return;
    if (strlen(iface) >= RELAY_TEXT || strlen(group) >= RELAY_TEXT) {
        snprintf(r->failed, sizeof(r->failed), "%s", pair);
        return;
    }
    if (strcmp(iface, r->interface) == 0) {
        tf_config_addr g;
        struct sockaddr_storage ss;
        if (tf_config_split_hostport(group, &g) < 0 || tf_net_addr(g.host, g.port, &ss) < 0 ||
            ss.ss_family != AF_INET) {
            snprintf(r->failed, sizeof(r->failed), "%s", pair);
            tf_log(&d->log, TF_LOG_ERROR, TF_LG_RELAY, "relay.group \"%s\" not applied", group);
            return;
        }
        r->group = ss;
        snprintf(r->group_text, sizeof(r->group_text), "%s", group);
        tf_log(&d->log, TF_LOG_INFO, TF_LG_RELAY, "relay now multicasts to %s", group);
        return;
    }
    relay_sock *k;
    struct sockaddr_storage g;
    /* The old socket holds the port; the new one binds to another address, so both can
     * exist for a moment. */
    if (sock_open(r, iface, r->port, group, &k, &g) < 0) {
        snprintf(r->failed, sizeof(r->failed), "%s", pair);
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_RELAY,
               "relay stays on %s (group %s): the new interface %s could not be used",
               r->interface, r->group_text, iface);
        return;
    }
    sock_close(r, r->sock);
    r->sock = k;
    r->group = g;
    snprintf(r->interface, sizeof(r->interface), "%s", iface);
    snprintf(r->group_text, sizeof(r->group_text), "%s", group);
    /* Clients must say hello again at the new address; they get HERE_I_AM first anyway. */
    memset(r->peers, 0, sizeof(r->peers));
    char text[96];
    tf_net_format((const struct sockaddr *)&k->bound, text, sizeof(text));
    tf_log(&d->log, TF_LOG_INFO, TF_LG_RELAY, "relay moved to %s, group %s", text, group);
}

/* ---- interface ---- */

int tf_relay_new(tf_daemon *d, tf_relay **ret) {
    tf_relay *r = calloc(1, sizeof(*r));
    if (!r)
        return TF_E_NOMEM;
    r->d = d;
    int e = tf_daemon_make_me(r->me);
    if (e == 0)
        e = tf_daemon_make_empties(&r->empty_frame, &r->empty_defs);
    if (e == 0 && !(r->trim = tf_frame_new()))
        e = TF_E_NOMEM;
    if (e < 0) {
        tf_msgbuf_unref(r->empty_frame);
        tf_msgbuf_unref(r->empty_defs);
        free(r);
        return e;
    }
    r->rl_send = (tf_ratelimit)TF_RATELIMIT_INIT(10000000000ull, 5);
    r->rl_size = (tf_ratelimit)TF_RATELIMIT_INIT(10000000000ull, 5);
    r->rl_peer = (tf_ratelimit)TF_RATELIMIT_INIT(10000000000ull, 10);
    *ret = r;
    return 0;
}

int tf_relay_start(tf_relay *r) {
    tf_daemon *d = r->d;
    if (!d->cfg.relay.enabled || r->started || r->closing)
        return 0;
    const char *iface = d->cfg.relay.interface;
    const char *group = d->cfg.relay.group;
    if (strlen(iface) >= RELAY_TEXT || strlen(group) >= RELAY_TEXT)
        return TF_E_ARG;
    int e = sock_open(r, iface, (int)d->cfg.relay.request_port, group, &r->sock, &r->group);
    if (e < 0)
        return e;
    r->started = true;
    r->port = (uint16_t)tf_net_port((const struct sockaddr *)&r->sock->bound);
    snprintf(r->interface, sizeof(r->interface), "%s", iface);
    snprintf(r->group_text, sizeof(r->group_text), "%s", group);
    char text[96];
    tf_net_format((const struct sockaddr *)&r->sock->bound, text, sizeof(text));
    tf_log(&d->log, TF_LOG_INFO, TF_LG_RELAY, "SDK2 relay on %s, frames to group %s", text,
           group);
    return 0;
}

const struct sockaddr *tf_relay_addr(const tf_relay *r) {
    return r && r->sock ? (const struct sockaddr *)&r->sock->bound : NULL;
}

/* Encodes f into a datagram payload. A frame too large for one datagram loses, in this
 * order, segments, DOFs, analog and force data, unidentified markers, and takefill's own
 * tags (stock readers skip those anyway) until it fits; labelled markers are never cut.
 * *ret_trimmed says whether anything was cut. TF_E_TOO_LARGE when nothing helps. */
static int encode_dgram(tf_relay *r, const tf_frame *f, tf_msgbuf **ret, bool *ret_trimmed) {
    long size = tf_frame_size(f);
    *ret_trimmed = false;
    if (size < 0)
        return (int)size;
    const tf_frame *src = f;
    if (size > TF_SDK2_MAX_PAYLOAD) {
        tf_frame *t = r->trim;
        int e = tf_frame_copy(t, f);
        if (e < 0)
            return e;
        for (int step = 0; step < 5 && size > TF_SDK2_MAX_PAYLOAD; step++) {
            switch (step) {
            case 0:
                for (uint32_t b = 0; b < t->n_bodies; b++)
                    t->bodies[b].n_segments = 0;
                break;
            case 1:
                for (uint32_t b = 0; b < t->n_bodies; b++)
                    t->bodies[b].n_dofs = 0;
                break;
            case 2:
                t->n_channels = t->n_samples = 0;
                t->n_plates = t->n_force_samples = 0;
                break;
            case 3:
                t->n_unident = 0;
                break;
            default:
                t->tags &= ~(uint32_t)(TF_HAS_TIMECODE | TF_HAS_HOST_TS | TF_HAS_FLAGS |
                                       TF_HAS_SOURCE);
                break;
            }
            size = tf_frame_size(t);
            if (size < 0)
                return (int)size;
        }
        if (size > TF_SDK2_MAX_PAYLOAD)
            return TF_E_TOO_LARGE;
        src = t;
        *ret_trimmed = true;
    }
    tf_msgbuf *b = tf_msgbuf_new((size_t)size);
    if (!b)
        return TF_E_NOMEM;
    long w = tf_frame_encode(src, b->data, b->cap);
    if (w < 0) {
        tf_msgbuf_unref(b);
        return (int)w;
    }
    b->len = (size_t)w;
    *ret = b;
    return 0;
}

void tf_relay_broadcast(tf_relay *r, const tf_frame *f) {
    if (!r || !r->started || r->closing || !f)
        return;
    tf_daemon *d = r->d;
    apply_config(r);
    if (!r->sock)
        return;
    uint64_t now = uv_hrtime();
    tf_msgbuf *b = NULL;
    bool trimmed = false;
    int e = encode_dgram(r, f, &b, &trimmed);
    if (e < 0) {
        /* REQUEST_FRAME must not get an older frame, perhaps of other definitions: until a
         * frame fits again it gets an empty one. */
        tf_msgbuf_unref(r->newest);
        r->newest = NULL;
        d->counters.relay_dropped++;
        tf_log_rl(&d->log, &r->rl_size, now, TF_LOG_WARN, TF_LG_RELAY,
                  "frame %" PRId32 " not relayed: %s", f->iframe, tf_strerror(e));
        return;
    }
    if (trimmed) {
        d->counters.relay_trimmed++;
        tf_log_rl(&d->log, &r->rl_size, now, TF_LOG_WARN, TF_LG_RELAY,
                  "frame %" PRId32 " over %d bytes: segments, DOFs or analog data not relayed",
                  f->iframe, TF_SDK2_MAX_PAYLOAD);
    }
    /* REQUEST_FRAME gets the newest frame even when the interface is backed up. */
    tf_msgbuf_unref(r->newest);
    r->newest = b;
    if (uv_udp_get_send_queue_size(&r->sock->udp) > RELAY_QUEUE_LIMIT) {
        d->counters.relay_dropped++;
        return;
    }
    e = tf_udp_send(&r->sock->udp, (const struct sockaddr *)&r->group, TF_PKT_FRAME_OF_DATA, b);
    if (e < 0) {
        d->counters.relay_dropped++;
        tf_log_rl(&d->log, &r->rl_send, now, TF_LOG_WARN, TF_LG_RELAY, "multicast to %s: %s",
                  r->group_text, e > -1000 ? uv_strerror(e) : tf_strerror(e));
        return;
    }
    d->counters.relay_frames++;
}

void tf_relay_close(tf_relay *r, void (*done)(tf_daemon *d)) {
    if (!r || r->closing)
        return;
    r->closing = true;
    r->done = done;
    relay_sock *k = r->sock;
    r->sock = NULL;
    if (k)
        sock_close(r, k);
    if (r->open_socks == 0) {
        /* Never started: nothing to wait for. */
        tf_daemon *d = r->d;
        tf_msgbuf_unref(r->newest);
        tf_msgbuf_unref(r->empty_frame);
        tf_msgbuf_unref(r->empty_defs);
        tf_frame_free(r->trim);
        if (d->relay == r)
            d->relay = NULL;
        free(r);
        if (done)
            done(d);
    }
}

cJSON *tf_relay_status(tf_relay *r) {
    cJSON *o = cJSON_CreateObject();
    if (!o)
        return NULL;
    if (!r) {
        cJSON_AddBoolToObject(o, "enabled", false);
        return o;
    }
    tf_daemon *d = r->d;
    /* A reload may have moved the relay while no frame came to apply it: status shows where
     * it runs now, not where it ran. */
    apply_config(r);
    cJSON_AddBoolToObject(o, "enabled", d->cfg.relay.enabled);
    cJSON_AddBoolToObject(o, "running", r->sock != NULL);
    char text[96] = "";
    if (r->sock)
        tf_net_format((const struct sockaddr *)&r->sock->bound, text, sizeof(text));
    cJSON_AddStringToObject(o, "address", text);
    cJSON_AddStringToObject(o, "interface", r->sock ? r->interface : "");
    cJSON_AddStringToObject(o, "group", r->sock ? r->group_text : "");
    cJSON_AddNumberToObject(o, "peers", (double)r->n_peers);
    uint64_t now = uv_hrtime();
    if (r->last_rx_ns)
        cJSON_AddNumberToObject(o, "last_request_age_s", (double)(now - r->last_rx_ns) / 1e9);
    else
        cJSON_AddNullToObject(o, "last_request_age_s");
    cJSON_AddNumberToObject(o, "requests", (double)d->counters.relay_requests);
    cJSON_AddNumberToObject(o, "frames", (double)d->counters.relay_frames);
    cJSON_AddNumberToObject(o, "trimmed", (double)d->counters.relay_trimmed);
    cJSON_AddNumberToObject(o, "dropped", (double)d->counters.relay_dropped);
    cJSON_AddNumberToObject(o, "send_queue_bytes",
                            r->sock ? (double)uv_udp_get_send_queue_size(&r->sock->udp) : 0.0);
    return o;
}
