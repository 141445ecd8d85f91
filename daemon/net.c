/* libuv helpers shared by replay, record and the daemon: message buffers, TKFL connections,
 * SDK2 datagram sends and addresses. */
#include "net.h"

#include <netdb.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>

#include "tf_error.h"

/* ---- message buffers ---- */

tf_msgbuf *tf_msgbuf_new(size_t cap) {
    if (cap > SIZE_MAX - sizeof(tf_msgbuf))
        return NULL;
    tf_msgbuf *b = malloc(sizeof(*b) + (cap ? cap : 1));
    if (!b)
        return NULL;
    b->refs = 1;
    b->len = 0;
    b->cap = cap;
    return b;
}

tf_msgbuf *tf_msgbuf_copy(const void *p, size_t n) {
    tf_msgbuf *b = tf_msgbuf_new(n);
    if (b && n) {
        memcpy(b->data, p, n);
        b->len = n;
    }
    return b;
}

tf_msgbuf *tf_msgbuf_ref(tf_msgbuf *b) {
    if (b)
        b->refs++;
    return b;
}

void tf_msgbuf_unref(tf_msgbuf *b) {
    if (b && --b->refs == 0)
        free(b);
}

int tf_msgbuf_frame(const tf_frame *f, tf_msgbuf **ret_buf) {
    long n = tf_frame_size(f);
    if (n < 0)
        return (int)n;
    tf_msgbuf *b = tf_msgbuf_new((size_t)n);
    if (!b)
        return TF_E_NOMEM;
    long w = tf_frame_encode(f, b->data, b->cap);
    if (w < 0) {
        tf_msgbuf_unref(b);
        return (int)w;
    }
    b->len = (size_t)w;
    *ret_buf = b;
    return 0;
}

int tf_msgbuf_defs(const tf_defs *d, tf_msgbuf **ret_buf) {
    long n = tf_defs_size(d);
    if (n < 0)
        return (int)n;
    tf_msgbuf *b = tf_msgbuf_new((size_t)n);
    if (!b)
        return TF_E_NOMEM;
    long w = tf_defs_encode(d, b->data, b->cap);
    if (w < 0) {
        tf_msgbuf_unref(b);
        return (int)w;
    }
    b->len = (size_t)w;
    *ret_buf = b;
    return 0;
}

/* ---- TKFL connections ---- */

/* One write of n messages: the headers are per write (they carry this connection's seqs),
 * the payloads are shared. The struct lives until the write callback. */
typedef struct tkfl_write {
    uv_write_t req;
    size_t n;
    struct {
        tf_msgbuf *payload;
        uint8_t hdr[TF_TKFL_HDR];
    } m[];
} tkfl_write;

static void conn_handle_closed(uv_handle_t *h) {
    tf_conn *c = h->data;
    if (--c->open_handles > 0)
        return;
    tf_tkfl_dec_done(&c->dec);
    if (c->on_close)
        c->on_close(c);
}

int tf_conn_init(uv_loop_t *loop, tf_conn *c, uint32_t max_payload) {
    memset(c, 0, sizeof(*c));
    /* uv_tcp_init with no address family creates no socket, and uv_timer_init cannot fail:
     * once the first succeeds both handles are registered and close together. */
    int r = uv_tcp_init(loop, &c->tcp);
    if (r < 0)
        return r;
    uv_timer_init(loop, &c->linger);
    c->tcp.data = c;
    c->linger.data = c;
    c->open_handles = 2;
    /* Every TKFL message is small and must leave at once (a frame at 120 Hz, a handshake
     * reply): Nagle would hold one back while the previous is unacknowledged, and the
     * receiver's delayed ACK can then cost tens of milliseconds. libuv keeps the flag and
     * applies it when the socket is created by connect or accept. */
    uv_tcp_nodelay(&c->tcp, 1);
    tf_tkfl_dec_init(&c->dec, max_payload);
    return 0;
}

static void conn_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
    tf_conn *c = h->data;
    /* One read is in flight at a time and the decoder copies what it keeps, so one buffer
     * per connection is enough. */
    *buf = uv_buf_init((char *)c->rbuf, sizeof(c->rbuf));
}

static void conn_stop_reading(tf_conn *c) {
    if (c->reading) {
        uv_read_stop((uv_stream_t *)&c->tcp);
        c->reading = false;
    }
}

static void conn_read(uv_stream_t *s, ssize_t nread, const uv_buf_t *buf) {
    tf_conn *c = s->data;
    if (nread < 0) {
        conn_stop_reading(c);
        if (c->on_end)
            c->on_end(c, nread == UV_EOF ? 0 : (int)nread, NULL);
        return;
    }
    const uint8_t *p = (const uint8_t *)buf->base;
    size_t left = (size_t)nread;
    /* The message callback may shut the connection down; stop feeding at once then. */
    while (left > 0 && c->reading && !c->shutting) {
        size_t used = 0;
        tf_tkfl_msg msg;
        tf_decode_err err = {0, 0};
        int r = tf_tkfl_feed(&c->dec, p, left, &used, &msg, &err);
        if (r < 0) {
            conn_stop_reading(c);
            if (c->on_end)
                c->on_end(c, r, &err);
            return;
        }
        if (r == 0)
            break;
        p += used;
        left -= used;
        c->msgs_in++;
        if (c->on_msg)
            c->on_msg(c, &msg);
    }
}

int tf_conn_start(tf_conn *c) {
    if (!tf_conn_usable(c))
        return UV_EPIPE;
    int r = uv_read_start((uv_stream_t *)&c->tcp, conn_alloc, conn_read);
    if (r == 0)
        c->reading = true;
    return r;
}

bool tf_conn_usable(const tf_conn *c) { return !c->closing && !c->shutting; }

size_t tf_conn_queue(const tf_conn *c) {
    return uv_stream_get_write_queue_size((const uv_stream_t *)&c->tcp);
}

static void conn_written(uv_write_t *req, int status) {
    tkfl_write *w = (tkfl_write *)req;
    tf_conn *c = req->handle->data;
    for (size_t i = 0; i < w->n; i++)
        tf_msgbuf_unref(w->m[i].payload);
    free(w);
    /* A failed write means the peer is gone: nothing later can reach it either. */
    if (status < 0 && status != UV_ECANCELED)
        tf_conn_close(c);
}

int tf_conn_sendv(tf_conn *c, uint16_t type, tf_msgbuf *const *payloads, size_t n) {
    if (!tf_conn_usable(c))
        return UV_EPIPE;
    if (n == 0 || n > TF_CONN_SENDV_MAX)
        return TF_E_ARG;
    for (size_t i = 0; i < n; i++)
        if (payloads[i] && payloads[i]->len > UINT32_MAX)
            return TF_E_TOO_LARGE;
    tkfl_write *w = malloc(sizeof(*w) + n * sizeof(w->m[0]));
    if (!w)
        return TF_E_NOMEM;
    w->n = n;
    uv_buf_t bufs[2 * TF_CONN_SENDV_MAX];
    bufs[0] = uv_buf_init(NULL, 0); /* n >= 1 sets it; said for the compiler */
    unsigned nb = 0;
    for (size_t i = 0; i < n; i++) {
        size_t len = payloads[i] ? payloads[i]->len : 0;
        tf_tkfl_hdr_encode(type, (uint32_t)len, c->tx_seq + (uint32_t)i, w->m[i].hdr);
        w->m[i].payload = tf_msgbuf_ref(payloads[i]);
        bufs[nb++] = uv_buf_init((char *)w->m[i].hdr, TF_TKFL_HDR);
        if (len)
            bufs[nb++] = uv_buf_init((char *)payloads[i]->data, (unsigned)len);
    }
    int r = uv_write(&w->req, (uv_stream_t *)&c->tcp, bufs, nb, conn_written);
    if (r < 0) {
        for (size_t i = 0; i < n; i++)
            tf_msgbuf_unref(w->m[i].payload);
        free(w);
        tf_conn_close(c);
        return r;
    }
    c->tx_seq += (uint32_t)n;
    c->msgs_out += n;
    return 0;
}

int tf_conn_send(tf_conn *c, uint16_t type, tf_msgbuf *payload) {
    return tf_conn_sendv(c, type, &payload, 1);
}

int tf_conn_send_bytes(tf_conn *c, uint16_t type, const void *p, size_t n) {
    if (n == 0)
        return tf_conn_send(c, type, NULL);
    tf_msgbuf *b = tf_msgbuf_copy(p, n);
    if (!b)
        return TF_E_NOMEM;
    int r = tf_conn_send(c, type, b);
    tf_msgbuf_unref(b);
    return r;
}

int tf_conn_send_error(tf_conn *c, int32_t code, const char *fmt, ...) {
    char text[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof(text), fmt, ap);
    va_end(ap);
    uint8_t buf[4 + sizeof(text)];
    long n = tf_errmsg_encode(code, text, buf, sizeof(buf));
    if (n < 0)
        return (int)n;
    return tf_conn_send_bytes(c, TF_PKT_ERROR, buf, (size_t)n);
}

/* A lingering close. Closing a socket whose peer has sent bytes we never read makes the
 * kernel reset the connection and throw away whatever of ours it has not sent yet, so
 * after our FIN the peer's bytes are read and dropped until its EOF (or the linger timer):
 * only then is every frame we wrote sure to have been delivered. */
static void conn_drain(uv_stream_t *s, ssize_t nread, const uv_buf_t *buf) {
    tf_conn *c = s->data;
    if (nread >= 0)
        return;
    conn_stop_reading(c);
    c->peer_eof = true;
    if (c->shut_done)
        tf_conn_close(c);
}

static void conn_shutdown_done(uv_shutdown_t *req, int status) {
    tf_conn *c = req->handle->data;
    c->shut_done = true;
    if (status < 0 || c->peer_eof || !c->reading)
        tf_conn_close(c);
}

static void conn_linger_expired(uv_timer_t *t) { tf_conn_close(t->data); }

void tf_conn_shutdown(tf_conn *c, uint64_t linger_ms) {
    if (!tf_conn_usable(c))
        return;
    conn_stop_reading(c);
    c->shutting = true;
    if (uv_read_start((uv_stream_t *)&c->tcp, conn_alloc, conn_drain) == 0)
        c->reading = true;
    /* uv_shutdown waits for every queued write; the timer bounds that wait, and the wait
     * for the peer's EOF after it, for a peer that has stopped reading. */
    if (uv_shutdown(&c->shutdown_req, (uv_stream_t *)&c->tcp, conn_shutdown_done) < 0) {
        tf_conn_close(c);
        return;
    }
    uv_timer_start(&c->linger, conn_linger_expired, linger_ms, 0);
}

void tf_conn_close(tf_conn *c) {
    if (c->closing)
        return;
    conn_stop_reading(c);
    c->closing = true;
    uv_timer_stop(&c->linger);
    uv_close((uv_handle_t *)&c->tcp, conn_handle_closed);
    uv_close((uv_handle_t *)&c->linger, conn_handle_closed);
}

/* ---- SDK2 datagrams ---- */

typedef struct udp_send {
    uv_udp_send_t req;
    tf_msgbuf *payload;
    uint8_t hdr[TF_SDK2_HDR];
} udp_send;

static void udp_sent(uv_udp_send_t *req, int status) {
    udp_send *s = (udp_send *)req;
    tf_msgbuf_unref(s->payload);
    free(s);
}

int tf_udp_send(uv_udp_t *udp, const struct sockaddr *addr, uint16_t type, tf_msgbuf *payload) {
    size_t n = payload ? payload->len : 0;
    if (n > TF_SDK2_MAX_PAYLOAD)
        return TF_E_TOO_LARGE;
    udp_send *s = malloc(sizeof(*s));
    if (!s)
        return TF_E_NOMEM;
    s->hdr[0] = (uint8_t)(type & 0xff);
    s->hdr[1] = (uint8_t)(type >> 8);
    s->hdr[2] = (uint8_t)(n & 0xff);
    s->hdr[3] = (uint8_t)(n >> 8);
    s->payload = tf_msgbuf_ref(payload);
    uv_buf_t bufs[2] = {uv_buf_init((char *)s->hdr, TF_SDK2_HDR),
                        uv_buf_init(n ? (char *)payload->data : NULL, (unsigned)n)};
    int r = uv_udp_send(&s->req, udp, bufs, n ? 2 : 1, addr, udp_sent);
    if (r < 0) {
        tf_msgbuf_unref(s->payload);
        free(s);
    }
    return r;
}

int tf_udp_send_bytes(uv_udp_t *udp, const struct sockaddr *addr, uint16_t type, const void *p,
                      size_t n) {
    if (n == 0)
        return tf_udp_send(udp, addr, type, NULL);
    tf_msgbuf *b = tf_msgbuf_copy(p, n);
    if (!b)
        return TF_E_NOMEM;
    int r = tf_udp_send(udp, addr, type, b);
    tf_msgbuf_unref(b);
    return r;
}

/* ---- addresses ---- */

int tf_net_addr(const char *host, int port, struct sockaddr_storage *ret) {
    struct sockaddr_storage ss;
    memset(&ss, 0, sizeof(ss));
    if (port < 0 || port > 65535)
        return UV_EINVAL;
    if (uv_ip4_addr(host, port, (struct sockaddr_in *)&ss) == 0 ||
        uv_ip6_addr(host, port, (struct sockaddr_in6 *)&ss) == 0) {
        *ret = ss;
        return 0;
    }
    /* A name: resolved once at start-up, IPv4 preferred because the SDK2 side is IPv4. */
    struct addrinfo hints, *res = NULL;
    memset(&hints, 0, sizeof(hints));
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    if (getaddrinfo(host, NULL, &hints, &res) != 0 || !res)
        return UV_EAI_NONAME;
    const struct addrinfo *pick = NULL;
    for (const struct addrinfo *ai = res; ai; ai = ai->ai_next) {
        if (ai->ai_family == AF_INET) {
            pick = ai;
            break;
        }
        if (ai->ai_family == AF_INET6 && !pick)
            pick = ai;
    }
    int r = UV_EAI_NONAME;
    if (pick && pick->ai_addrlen <= sizeof(ss)) {
        memcpy(&ss, pick->ai_addr, pick->ai_addrlen);
        if (ss.ss_family == AF_INET)
            ((struct sockaddr_in *)&ss)->sin_port = htons((uint16_t)port);
        else
            ((struct sockaddr_in6 *)&ss)->sin6_port = htons((uint16_t)port);
        *ret = ss;
        r = 0;
    }
    freeaddrinfo(res);
    return r;
}

int tf_net_port(const struct sockaddr *sa) {
    if (sa->sa_family == AF_INET)
        return ntohs(((const struct sockaddr_in *)sa)->sin_port);
    if (sa->sa_family == AF_INET6)
        return ntohs(((const struct sockaddr_in6 *)sa)->sin6_port);
    return -1;
}

void tf_net_format(const struct sockaddr *sa, char *out, size_t cap) {
    char host[64] = "?";
    if (sa->sa_family == AF_INET) {
        uv_ip4_name((const struct sockaddr_in *)sa, host, sizeof(host));
        snprintf(out, cap, "%s:%d", host, tf_net_port(sa));
    } else if (sa->sa_family == AF_INET6) {
        uv_ip6_name((const struct sockaddr_in6 *)sa, host, sizeof(host));
        snprintf(out, cap, "[%s]:%d", host, tf_net_port(sa));
    } else {
        snprintf(out, cap, "?");
    }
}

bool tf_net_same_host(const struct sockaddr *a, const struct sockaddr *b) {
    if (a->sa_family != b->sa_family)
        return false;
    if (a->sa_family == AF_INET)
        return ((const struct sockaddr_in *)a)->sin_addr.s_addr ==
               ((const struct sockaddr_in *)b)->sin_addr.s_addr;
    if (a->sa_family == AF_INET6)
        return memcmp(&((const struct sockaddr_in6 *)a)->sin6_addr,
                      &((const struct sockaddr_in6 *)b)->sin6_addr, 16) == 0;
    return false;
}

bool tf_net_same_addr(const struct sockaddr *a, const struct sockaddr *b) {
    return tf_net_same_host(a, b) && tf_net_port(a) == tf_net_port(b);
}

static int sockname(uv_handle_t *h, struct sockaddr_storage *ret) {
    struct sockaddr_storage ss;
    int len = (int)sizeof(ss);
    int r = h->type == UV_TCP ? uv_tcp_getsockname((uv_tcp_t *)h, (struct sockaddr *)&ss, &len)
                              : uv_udp_getsockname((uv_udp_t *)h, (struct sockaddr *)&ss, &len);
    if (r == 0)
        *ret = ss;
    return r;
}

int tf_net_tcp_listen(uv_tcp_t *srv, const char *host, int port, uv_connection_cb cb,
                      struct sockaddr_storage *ret_bound) {
    struct sockaddr_storage ss;
    int r = tf_net_addr(host, port, &ss);
    if (r == 0)
        r = uv_tcp_bind(srv, (const struct sockaddr *)&ss, 0);
    /* libuv reports some bind errors (EADDRINUSE) only at listen. */
    if (r == 0)
        r = uv_listen((uv_stream_t *)srv, 128, cb);
    if (r == 0)
        r = sockname((uv_handle_t *)srv, ret_bound);
    return r;
}

int tf_net_udp_bind(uv_udp_t *udp, const char *host, int port, struct sockaddr_storage *ret_bound) {
    struct sockaddr_storage ss;
    int r = tf_net_addr(host, port, &ss);
    if (r == 0)
        r = uv_udp_bind(udp, (const struct sockaddr *)&ss, 0);
    if (r == 0)
        r = sockname((uv_handle_t *)udp, ret_bound);
    return r;
}
