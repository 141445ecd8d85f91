/* libuv helpers shared by replay, record and the daemon: refcounted message buffers written
 * to many streams, a TKFL connection (sender with a per-connection sequence number and a
 * reader built on tf_tkfl_dec), SDK2 datagram sends, and address parsing and binding. */
#ifndef TF_NET_H
#define TF_NET_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include <uv.h>

#include "tf_sdk2.h"
#include "tf_tkfl.h"

/* ---- refcounted message buffer ----
 * One encoded payload (a frame, BODYDEFS, ...) shared by every write that sends it: each
 * pending write holds a reference and the buffer is freed when the last one completes. The
 * buffer holds the payload only; each framing adds its own header per write, so per-connection
 * fields (the TKFL sequence number) never force a second encode. */
typedef struct tf_msgbuf {
    unsigned refs;
    size_t len; /* bytes used */
    size_t cap; /* bytes allocated after the struct */
    uint8_t data[];
} tf_msgbuf;

/* A buffer of cap bytes with one reference and len = 0; NULL when out of memory. */
tf_msgbuf *tf_msgbuf_new(size_t cap);
/* A buffer holding a copy of n bytes; NULL when out of memory. */
tf_msgbuf *tf_msgbuf_copy(const void *p, size_t n);
tf_msgbuf *tf_msgbuf_ref(tf_msgbuf *b);
void tf_msgbuf_unref(tf_msgbuf *b); /* accepts NULL */
/* Encodes f into a new buffer (*ret_buf untouched on failure). 0 or a negative code. */
int tf_msgbuf_frame(const tf_frame *f, tf_msgbuf **ret_buf);
int tf_msgbuf_defs(const tf_defs *d, tf_msgbuf **ret_buf);

/* ---- TKFL connection ----
 * A TCP stream carrying framing 1. The struct is embedded in its owner and must stay put
 * until the close callback has run; after that it may be freed or initialised again. */
typedef struct tf_conn tf_conn;
/* A whole message; msg->payload is valid only during the call. */
typedef void (*tf_conn_msg_cb)(tf_conn *c, const tf_tkfl_msg *msg);
/* Reading stopped: status 0 = the peer closed its side, a UV_* error from the socket, or a
 * TF_E_* decode error with err set (err->offset is the stream offset). The connection is
 * still open; the callback decides whether to send ERROR, shut down or close. */
typedef void (*tf_conn_end_cb)(tf_conn *c, int status, const tf_decode_err *err);
/* Both handles are closed; the struct may be freed. */
typedef void (*tf_conn_close_cb)(tf_conn *c);

struct tf_conn {
    uv_tcp_t tcp;
    uv_timer_t linger;     /* bounds how long a shutdown may wait for a peer that never reads */
    uv_shutdown_t shutdown_req;
    tf_tkfl_dec dec;
    uint32_t tx_seq;       /* sequence number of the next message sent */
    uint64_t msgs_in, msgs_out;
    bool reading, shutting, closing;
    bool shut_done, peer_eof; /* tf_conn_shutdown: our side flushed; the peer's EOF seen */
    int open_handles;
    tf_conn_msg_cb on_msg;
    tf_conn_end_cb on_end;
    tf_conn_close_cb on_close;
    void *data;            /* the owner's */
    uint8_t rbuf[64 * 1024];
};

/* Initialises both handles on loop (no callbacks set). 0 or a UV_* error. */
int tf_conn_init(uv_loop_t *loop, tf_conn *c, uint32_t max_payload);
/* Starts reading; messages go to c->on_msg. */
int tf_conn_start(tf_conn *c);
/* Queues one message: a fresh 16-byte header with the next seq, then payload (NULL = empty).
 * The write holds its own reference. 0, or a UV_* error / TF_E_* code (the connection is
 * then closed). Sending on a closing or shut-down connection returns UV_EPIPE. */
int tf_conn_send(tf_conn *c, uint16_t type, tf_msgbuf *payload);
/* The same for n (1..TF_CONN_SENDV_MAX) messages of one type in one write: one system call
 * where n sends would make n. */
enum { TF_CONN_SENDV_MAX = 64 };
int tf_conn_sendv(tf_conn *c, uint16_t type, tf_msgbuf *const *payloads, size_t n);
int tf_conn_send_bytes(tf_conn *c, uint16_t type, const void *p, size_t n);
/* ERROR message with code and printf text. */
int tf_conn_send_error(tf_conn *c, int32_t code, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
/* Bytes queued in libuv and not yet handed to the kernel. */
size_t tf_conn_queue(const tf_conn *c);
bool tf_conn_usable(const tf_conn *c); /* neither shutting down nor closing */
/* Stops reading, lets queued writes drain, shuts the write side down, then closes. When
 * the peer has not taken the queued bytes after linger_ms, the connection is closed anyway. */
void tf_conn_shutdown(tf_conn *c, uint64_t linger_ms);
/* Closes at once; queued writes are cancelled. Safe to call more than once. */
void tf_conn_close(tf_conn *c);

/* ---- SDK2 datagrams (framing 2) ----
 * Sends the 4-byte SDK2 header and payload (NULL = empty) as one datagram to addr, holding
 * a reference until the send completes. TF_E_TOO_LARGE above TF_SDK2_MAX_PAYLOAD. */
int tf_udp_send(uv_udp_t *udp, const struct sockaddr *addr, uint16_t type, tf_msgbuf *payload);
int tf_udp_send_bytes(uv_udp_t *udp, const struct sockaddr *addr, uint16_t type, const void *p,
                      size_t n);

/* ---- addresses ---- */
/* host (numeric IPv4/IPv6, or a name resolved once, blocking: for start-up only) and port
 * into *ret. 0 or a UV_* error. */
int tf_net_addr(const char *host, int port, struct sockaddr_storage *ret);
/* "HOST:PORT" (IPv4) or "[HOST]:PORT" (IPv6) into out. */
void tf_net_format(const struct sockaddr *sa, char *out, size_t cap);
int tf_net_port(const struct sockaddr *sa);
bool tf_net_same_host(const struct sockaddr *a, const struct sockaddr *b);
bool tf_net_same_addr(const struct sockaddr *a, const struct sockaddr *b);
/* Binds srv (initialised by the caller) to host:port and listens; *ret_bound gets the real
 * address (port 0 picks a free one). 0 or a UV_* error. */
int tf_net_tcp_listen(uv_tcp_t *srv, const char *host, int port, uv_connection_cb cb,
                      struct sockaddr_storage *ret_bound);
/* Binds udp (initialised by the caller) to host:port. */
int tf_net_udp_bind(uv_udp_t *udp, const char *host, int port, struct sockaddr_storage *ret_bound);

#endif
