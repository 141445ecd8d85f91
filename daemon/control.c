/* takefilld's control socket: a Unix stream socket that answers one JSON request per line
 * with one JSON reply per line ({"v":1,"ok":...}), for `takefill status` and scripts. */
#include "daemon.h"

#include <errno.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include "ctlreq.h"
#include "tf_error.h"

/* The protocol, as `takefill status` and scripts see it:
 *
 *   request   one JSON object per line: {"cmd":"status"} with an optional
 *             "section":"upstream"; {"cmd":"spans"}, {"cmd":"fill"}, {"cmd":"clients"},
 *             {"cmd":"config"}
 *             (the status section of that name); {"cmd":"reload"}. An optional "id" (any
 *             JSON value) is copied into the reply. Other keys are refused, so a typo never
 *             silently returns the whole status. A trailing "\r" and blank lines are
 *             ignored; a line longer than control.max_request bytes is refused.
 *   reply     one JSON object per line, in the order of the requests: "v":1, "ok", "cmd",
 *             then the sections as tf_daemon_status_json() builds them (status), or
 *             "message" (reload); on refusal "error":{"code","message"} with code
 *             bad_json, too_large, bad_request, unknown_command, reload_failed, internal,
 *             or busy (CTL_MAX_CLIENTS connected already; the connection then closes).
 *
 * A refused request leaves the connection open for the next line. A line that is too long
 * is answered as soon as it passes the limit, and the rest of it, up to the next newline,
 * is discarded without being stored: memory per client stays bounded by max_request. A
 * client that closes its side gets the replies still due (a last line without a newline
 * is a request too), then the connection closes. */

#define CTL_SOCK_NAME "takefilld.sock"
#define CTL_DEFAULT_DIR "/run/takefill"
/* Connections waiting in the kernel for accept(); the kernel caps it at somaxconn. */
#define CTL_BACKLOG 511
/* Control clients served at once; a connection beyond this gets one "busy" reply. */
#define CTL_MAX_CLIENTS 256
/* A client whose unread replies pass this many bytes in libuv's queue (on top of what
 * the kernel buffers) is cut off: it pipelines requests and never reads the answers. */
#define CTL_QUEUE_LIMIT (4u * 1024u * 1024u)
/* How long a client that closed its side may take to read its last replies. */
#define CTL_LINGER_MS 5000
/* One read buffer for all clients: libuv hands each read to its callback at once, and the
 * callback copies what it keeps. */
#define CTL_READ_BUF (64u * 1024u)

typedef struct ctl_client ctl_client;

struct ctl_client {
    uv_pipe_t pipe;
    uv_timer_t linger;
    uv_shutdown_t shutdown_req;
    tf_control *ctl;
    ctl_client *prev, *next;
    int open_handles;
    char *line; /* the request received so far, without its newline */
    size_t len, cap;
    bool discarding; /* inside a line that was too long: drop bytes up to the newline */
    bool shutting;   /* no more requests: the queued replies drain, then it closes */
    bool closing;
    uint64_t id;     /* 1, 2, ... for the log */
};

struct tf_control {
    tf_daemon *d;
    uv_pipe_t srv;
    int open_handles; /* srv + every client's handles */
    bool listening, closing;
    bool own_file; /* the socket file is ours: removed on close if it is still the same */
    dev_t dev;
    ino_t ino;
    char path[sizeof(((struct sockaddr_un *)0)->sun_path)];
    ctl_client *clients;
    size_t n_clients;
    uint64_t next_id;
    tf_ratelimit rl_refused;
    void (*done)(tf_daemon *d);
    char rbuf[CTL_READ_BUF];
};

/* A reply line in flight: the text lives until the write callback. */
typedef struct ctl_write {
    uv_write_t req;
    char *text; /* NULL: the static out-of-memory reply */
} ctl_write;

static const char nomem_reply[] =
    "{\"v\":1,\"ok\":false,\"error\":{\"code\":\"internal\",\"message\":\"out of memory\"}}";
static const char newline[] = "\n";

/* ---- the socket path ---- */

/* cfg.control.path, or the first directory of $RUNTIME_DIRECTORY (systemd joins several
 * with ':'), or the /run default. 0 or UV_ENAMETOOLONG when it does not fit sun_path. */
static int resolve_path(const tf_config *cfg, char *out, size_t cap) {
    int n;
    const char *rt = getenv("RUNTIME_DIRECTORY");
    if (cfg->control.path && cfg->control.path[0]) {
        n = snprintf(out, cap, "%s", cfg->control.path);
    } else if (rt && rt[0] && rt[0] != ':') {
        size_t dir_len = strcspn(rt, ":");
        n = snprintf(out, cap, "%.*s/%s", (int)dir_len, rt, CTL_SOCK_NAME);
    } else {
        n = snprintf(out, cap, "%s/%s", CTL_DEFAULT_DIR, CTL_SOCK_NAME);
    }
    return n < 0 || (size_t)n >= cap ? UV_ENAMETOOLONG : 0;
}

/* Whether a socket file that exists answers: true when something listens on it (or we
 * cannot tell), false only when connect is refused, i.e. the file is stale. */
static bool socket_is_live(const char *path, int *ret_errno) {
    int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (fd < 0) {
        *ret_errno = errno;
        return true;
    }
    struct sockaddr_un sa;
    memset(&sa, 0, sizeof(sa));
    sa.sun_family = AF_UNIX;
    memcpy(sa.sun_path, path, strlen(path) + 1);
    int r = connect(fd, (struct sockaddr *)&sa, sizeof(sa));
    *ret_errno = r == 0 ? 0 : errno;
    close(fd);
    /* EAGAIN is a live listener whose backlog is full; anything but a refusal (EACCES,
     * ...) leaves the question open, and an open question never deletes a file. */
    return !(r < 0 && *ret_errno == ECONNREFUSED);
}

/* ---- clients ---- */

static void maybe_done(tf_control *c) {
    if (!c->closing || c->open_handles > 0)
        return;
    tf_daemon *d = c->d;
    void (*done)(tf_daemon *) = c->done;
    if (d->ctl == c)
        d->ctl = NULL;
    free(c);
    if (done)
        done(d);
}

static void client_handle_closed(uv_handle_t *h) {
    ctl_client *cl = h->data;
    tf_control *c = cl->ctl;
    c->open_handles--;
    if (--cl->open_handles > 0)
        return;
    if (cl->prev)
        cl->prev->next = cl->next;
    else
        c->clients = cl->next;
    if (cl->next)
        cl->next->prev = cl->prev;
    c->n_clients--;
    free(cl->line);
    free(cl);
    maybe_done(c);
}

/* Closes at once; queued replies are cancelled. Safe to call more than once. */
static void client_close(ctl_client *cl) {
    if (cl->closing)
        return;
    cl->closing = true;
    cl->shutting = true;
    uv_timer_stop(&cl->linger);
    uv_close((uv_handle_t *)&cl->pipe, client_handle_closed);
    uv_close((uv_handle_t *)&cl->linger, client_handle_closed);
}

static void client_shutdown_done(uv_shutdown_t *req, int status) {
    client_close(req->data);
}

static void client_linger_expired(uv_timer_t *t) { client_close(t->data); }

/* No more requests: the queued replies drain, the write side shuts, then it closes; a
 * client that does not take them within CTL_LINGER_MS is closed anyway. */
static void client_shutdown(ctl_client *cl) {
    if (cl->shutting)
        return;
    cl->shutting = true;
    uv_read_stop((uv_stream_t *)&cl->pipe);
    cl->shutdown_req.data = cl;
    if (uv_shutdown(&cl->shutdown_req, (uv_stream_t *)&cl->pipe, client_shutdown_done) < 0) {
        client_close(cl);
        return;
    }
    uv_timer_start(&cl->linger, client_linger_expired, CTL_LINGER_MS, 0);
}

static void reply_written(uv_write_t *req, int status) {
    ctl_write *w = (ctl_write *)req;
    ctl_client *cl = req->handle->data;
    free(w->text);
    free(w);
    /* A failed write means the peer is gone: later replies cannot reach it either. */
    if (status < 0 && status != UV_ECANCELED)
        client_close(cl);
}

/* Queues text (malloc'd, taken over; NULL = the out-of-memory reply) and a newline. */
static void client_write(ctl_client *cl, char *text) {
    if (cl->closing) {
        free(text);
        return;
    }
    ctl_write *w = malloc(sizeof(*w));
    if (!w) {
        free(text);
        client_close(cl);
        return;
    }
    w->text = text;
    const char *p = text ? text : nomem_reply;
    /* libuv's uv_buf_t is not const; the static texts are only read. */
    uv_buf_t bufs[2] = {uv_buf_init((char *)(uintptr_t)p, (unsigned)strlen(p)),
                        uv_buf_init((char *)(uintptr_t)newline, 1)};
    if (uv_write(&w->req, (uv_stream_t *)&cl->pipe, bufs, 2, reply_written) < 0) {
        free(text);
        free(w);
        client_close(cl);
        return;
    }
    size_t queued = uv_stream_get_write_queue_size((uv_stream_t *)&cl->pipe);
    if (queued > CTL_QUEUE_LIMIT) {
        tf_daemon *d = cl->ctl->d;
        d->counters.ctl_clients_dropped_slow++;
        tf_log(&d->log, TF_LOG_WARN, TF_LG_CTL,
               "client %llu cut off: %zu bytes of replies not read (limit %u)",
               (unsigned long long)cl->id, queued, CTL_QUEUE_LIMIT);
        client_close(cl);
    }
}

/* Prints and sends reply, then frees it. */
static void client_send(ctl_client *cl, cJSON *reply) {
    char *text = reply ? cJSON_PrintUnformatted(reply) : NULL;
    cJSON_Delete(reply);
    client_write(cl, text);
}

/* ---- requests ---- */

/* {"v":1,"ok":ok} with the request's "id" when it had one; NULL on no memory. */
static cJSON *reply_new(bool ok, const cJSON *req) {
    cJSON *r = cJSON_CreateObject();
    if (!r)
        return NULL;
    if (!cJSON_AddNumberToObject(r, "v", 1) || !cJSON_AddBoolToObject(r, "ok", ok)) {
        cJSON_Delete(r);
        return NULL;
    }
    const cJSON *id = cJSON_IsObject(req) ? cJSON_GetObjectItemCaseSensitive(req, "id") : NULL;
    if (id) {
        cJSON *copy = cJSON_Duplicate(id, true);
        if (!copy || !cJSON_AddItemToObject(r, "id", copy)) {
            cJSON_Delete(copy);
            cJSON_Delete(r);
            return NULL;
        }
    }
    return r;
}

/* The refusal of a request: counted, logged (rate-limited: a client can send them as fast
 * as it writes) and answered. */
static void refuse(ctl_client *cl, const cJSON *req, const char *code, const char *fmt, ...)
    __attribute__((format(printf, 4, 5)));

static void refuse(ctl_client *cl, const cJSON *req, const char *code, const char *fmt, ...) {
    tf_control *c = cl->ctl;
    char msg[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof(msg), fmt, ap);
    va_end(ap);
    c->d->counters.ctl_errors++;
    tf_log_rl(&c->d->log, &c->rl_refused, uv_hrtime(), TF_LOG_INFO, TF_LG_CTL,
              "client %llu: request refused: %s: %s", (unsigned long long)cl->id, code, msg);
    cJSON *r = reply_new(false, req);
    cJSON *e = r ? cJSON_AddObjectToObject(r, "error") : NULL;
    if (!e || !cJSON_AddStringToObject(e, "code", code) ||
        !cJSON_AddStringToObject(e, "message", msg)) {
        cJSON_Delete(r);
        r = NULL;
    }
    client_send(cl, r);
}

/* Moves what tf_daemon_status_json() built into the reply. It may give the whole status
 * object (with its own "v") or one section on its own; with a section asked for, only
 * that member is kept. Takes st over. false when the section is not in it. */
static bool merge_status(cJSON *reply, cJSON *st, const char *section) {
    if (!cJSON_IsObject(st) || !cJSON_GetObjectItemCaseSensitive(st, "v")) {
        bool ok = cJSON_AddItemToObject(reply, section ? section : "status", st);
        if (!ok)
            cJSON_Delete(st);
        return ok;
    }
    bool found = false;
    cJSON *it;
    while ((it = st->child) != NULL) {
        cJSON_DetachItemViaPointer(st, it);
        const char *k = it->string ? it->string : "";
        bool keep = strcmp(k, "v") != 0 && strcmp(k, "ok") != 0 &&
                    (!section || strcmp(k, section) == 0);
        /* cJSON copies the key before it frees the item's own. */
        if (!keep || !cJSON_AddItemToObject(reply, k, it))
            cJSON_Delete(it);
        else if (section)
            found = true;
    }
    cJSON_Delete(st);
    return section ? found : true;
}

static void do_status(ctl_client *cl, const cJSON *req, const char *cmd, const char *section) {
    tf_daemon *d = cl->ctl->d;
    /* Counted before the status is built, so the counters it shows include this request;
     * taken back when it is refused after all. */
    d->counters.ctl_requests++;
    cJSON *st = tf_daemon_status_json(d, section);
    if (!st) {
        d->counters.ctl_requests--;
        if (section)
            refuse(cl, req, "bad_request", "no status section '%s'", section);
        else
            refuse(cl, req, "internal", "the status could not be built (out of memory)");
        return;
    }
    cJSON *r = reply_new(true, req);
    if (!r || !cJSON_AddStringToObject(r, "cmd", cmd)) {
        cJSON_Delete(st);
        cJSON_Delete(r);
        client_send(cl, NULL);
        return;
    }
    if (!merge_status(r, st, section)) {
        d->counters.ctl_requests--;
        cJSON_Delete(r);
        refuse(cl, req, "bad_request", "no status section '%s'", section);
        return;
    }
    client_send(cl, r);
}

static void do_reload(ctl_client *cl, const cJSON *req) {
    tf_daemon *d = cl->ctl->d;
    char why[512] = "";
    int rc = tf_daemon_reload(d, why, sizeof(why));
    if (!why[0])
        snprintf(why, sizeof(why), "%s", rc == 0 ? "reloaded" : tf_strerror(rc));
    tf_log(&d->log, TF_LOG_INFO, TF_LG_CTL, "client %llu: reload: %s", (unsigned long long)cl->id,
           why);
    /* A reload that keeps the old config is a valid request answered with ok false; it is
     * counted in reload_failures, not as a refused request. */
    d->counters.ctl_requests++;
    cJSON *r = reply_new(rc == 0, req);
    bool built = r && cJSON_AddStringToObject(r, "cmd", "reload");
    if (built && rc == 0) {
        built = cJSON_AddStringToObject(r, "message", why) != NULL;
    } else if (built) {
        cJSON *e = cJSON_AddObjectToObject(r, "error");
        built = e && cJSON_AddStringToObject(e, "code", "reload_failed") &&
                cJSON_AddStringToObject(e, "message", why);
    }
    if (!built) {
        cJSON_Delete(r);
        r = NULL;
    }
    client_send(cl, r);
}

/* One request line (without its newline). */
static void handle_line(ctl_client *cl, const char *line, size_t len) {
    tf_ctl_request rq;
    const char *code = NULL;
    char why[256];
    int r = tf_ctl_request_parse(line, len, &rq, &code, why, sizeof(why));
    if (r == 1)
        return; /* a blank line is no request */
    if (r < 0) {
        refuse(cl, rq.json, code, "%s", why);
        tf_ctl_request_done(&rq);
        return;
    }
    tf_log(&cl->ctl->d->log, TF_LOG_DEBUG, TF_LG_CTL, "client %llu: %s%s%s",
           (unsigned long long)cl->id, rq.cmd, rq.section ? " " : "",
           rq.section ? rq.section : "");
    if (strcmp(rq.cmd, "reload") == 0)
        do_reload(cl, rq.json);
    else if (strcmp(rq.cmd, "status") == 0)
        do_status(cl, rq.json, rq.cmd, rq.section);
    else
        do_status(cl, rq.json, rq.cmd, rq.cmd); /* spans, fill, clients, config: that section */
    tf_ctl_request_done(&rq);
}

/* Appends n bytes to the pending line; false on no memory. len + n <= max_request. */
static bool line_append(ctl_client *cl, const char *p, size_t n) {
    if (cl->len + n > cl->cap) {
        size_t cap = cl->cap ? cl->cap : 256;
        while (cap < cl->len + n)
            cap *= 2;
        char *q = realloc(cl->line, cap);
        if (!q)
            return false;
        cl->line = q;
        cl->cap = cap;
    }
    memcpy(cl->line + cl->len, p, n);
    cl->len += n;
    return true;
}

/* Drops the pending line and, when it grew large, its buffer. */
static void line_reset(ctl_client *cl) {
    cl->len = 0;
    if (cl->cap > 4096) {
        free(cl->line);
        cl->line = NULL;
        cl->cap = 0;
    }
}

/* Splits bytes into lines; each whole line is one request. */
static void client_feed(ctl_client *cl, const char *p, size_t n) {
    tf_control *c = cl->ctl;
    while (n > 0 && !cl->shutting) {
        /* max_request can change on a reload; the current value applies. */
        size_t max = c->d->cfg.control.max_request;
        const char *nl = memchr(p, '\n', n);
        size_t chunk = nl ? (size_t)(nl - p) : n;
        if (cl->discarding) {
            cl->discarding = nl == NULL;
        } else if (cl->len > max || chunk > max - cl->len) { /* a reload may lower max */
            refuse(cl, NULL, "too_large",
                   "request line longer than control.max_request (%zu bytes)%s", max,
                   nl ? "" : "; the rest of the line is discarded");
            line_reset(cl);
            cl->discarding = nl == NULL;
        } else if (nl && cl->len == 0) {
            handle_line(cl, p, chunk); /* whole line in this read: no copy */
        } else if (!line_append(cl, p, chunk)) {
            refuse(cl, NULL, "internal", "out of memory for the request line");
            line_reset(cl);
            cl->discarding = nl == NULL;
        } else if (nl) {
            handle_line(cl, cl->line, cl->len);
            line_reset(cl);
        }
        size_t used = chunk + (nl ? 1 : 0);
        p += used;
        n -= used;
    }
}

static void client_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
    ctl_client *cl = h->data;
    *buf = uv_buf_init(cl->ctl->rbuf, sizeof(cl->ctl->rbuf));
}

static void client_read(uv_stream_t *s, ssize_t nread, const uv_buf_t *buf) {
    ctl_client *cl = s->data;
    if (nread > 0) {
        client_feed(cl, buf->base, (size_t)nread);
        return;
    }
    if (nread == 0)
        return;
    if (nread != UV_EOF) {
        client_close(cl);
        return;
    }
    /* The client closed its side: a last request without a newline still counts
     * (`printf '{"cmd":"status"}' | socat - UNIX:PATH`), then the replies drain. */
    if (!cl->discarding && cl->len > 0)
        handle_line(cl, cl->line, cl->len);
    line_reset(cl);
    client_shutdown(cl);
}

static void on_connection(uv_stream_t *srv, int status) {
    tf_control *c = srv->data;
    tf_daemon *d = c->d;
    if (status < 0) {
        tf_log_rl(&d->log, &c->rl_refused, uv_hrtime(), TF_LOG_WARN, TF_LG_CTL,
                  "accept: %s", uv_strerror(status));
        return;
    }
    ctl_client *cl = calloc(1, sizeof(*cl));
    if (!cl || uv_pipe_init(d->loop, &cl->pipe, 0) < 0) {
        /* Without a handle the connection cannot be accepted, and libuv takes no other
         * until it is: out of memory, the control socket stops answering while the
         * stream goes on. */
        free(cl);
        tf_log_rl(&d->log, &c->rl_refused, uv_hrtime(), TF_LOG_WARN, TF_LG_CTL,
                  "accept: out of memory");
        return;
    }
    uv_timer_init(d->loop, &cl->linger);
    cl->pipe.data = cl;
    cl->linger.data = cl;
    cl->ctl = c;
    cl->open_handles = 2;
    c->open_handles += 2;
    cl->id = ++c->next_id;
    cl->next = c->clients;
    if (c->clients)
        c->clients->prev = cl;
    c->clients = cl;
    c->n_clients++;
    int r = uv_accept(srv, (uv_stream_t *)&cl->pipe);
    if (r < 0) {
        tf_log_rl(&d->log, &c->rl_refused, uv_hrtime(), TF_LOG_WARN, TF_LG_CTL, "accept: %s",
                  uv_strerror(r));
        client_close(cl);
        return;
    }
    if (c->closing) {
        client_close(cl);
        return;
    }
    if (c->n_clients > CTL_MAX_CLIENTS) {
        d->counters.ctl_clients_refused++;
        tf_log_rl(&d->log, &c->rl_refused, uv_hrtime(), TF_LOG_WARN, TF_LG_CTL,
                  "client %llu refused: %d control clients already", (unsigned long long)cl->id,
                  CTL_MAX_CLIENTS);
        cJSON *rep = reply_new(false, NULL);
        cJSON *e = rep ? cJSON_AddObjectToObject(rep, "error") : NULL;
        if (!e || !cJSON_AddStringToObject(e, "code", "busy") ||
            !cJSON_AddStringToObject(e, "message", "too many control clients; try again")) {
            cJSON_Delete(rep);
            rep = NULL;
        }
        client_send(cl, rep);
        client_shutdown(cl);
        return;
    }
    r = uv_read_start((uv_stream_t *)&cl->pipe, client_alloc, client_read);
    if (r < 0) {
        client_close(cl);
        return;
    }
    tf_log(&d->log, TF_LOG_DEBUG, TF_LG_CTL, "client %llu connected", (unsigned long long)cl->id);
}

/* ---- the module ---- */

int tf_control_new(tf_daemon *d, tf_control **ret) {
    tf_control *c = calloc(1, sizeof(*c));
    if (!c)
        return TF_E_NOMEM;
    int r = resolve_path(&d->cfg, c->path, sizeof(c->path));
    if (r < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_CTL,
               "control socket path too long (at most %zu bytes); set control.path",
               sizeof(c->path) - 1);
        free(c);
        return r;
    }
    r = uv_pipe_init(d->loop, &c->srv, 0);
    if (r < 0) {
        free(c);
        return r;
    }
    c->d = d;
    c->srv.data = c;
    c->open_handles = 1;
    c->rl_refused = (tf_ratelimit)TF_RATELIMIT_INIT(10ull * 1000000000ull, 10);
    *ret = c;
    return 0;
}

/* Creates the socket file with mode 0660 and listens on it; fd is ours until uv_pipe_open
 * takes it. */
static int bind_socket(tf_control *c) {
    tf_daemon *d = c->d;
    struct stat st;
    if (lstat(c->path, &st) == 0) {
        if (!S_ISSOCK(st.st_mode)) {
            tf_log(&d->log, TF_LOG_ERROR, TF_LG_CTL,
                   "control socket %s: the path exists and is not a socket; not touching it",
                   c->path);
            return UV_EEXIST;
        }
        int err = 0;
        if (socket_is_live(c->path, &err)) {
            tf_log(&d->log, TF_LOG_ERROR, TF_LG_CTL,
                   "control socket %s: %s", c->path,
                   err == 0 || err == EAGAIN ? "another takefilld answers on it"
                                             : "exists and cannot be probed; not replacing it");
            return err == 0 || err == EAGAIN ? UV_EADDRINUSE : -err;
        }
        /* Nothing listens: a daemon that died left it behind. */
        if (unlink(c->path) < 0 && errno != ENOENT) {
            int e = errno;
            tf_log(&d->log, TF_LOG_ERROR, TF_LG_CTL,
                   "control socket %s: removing the stale socket: %s", c->path, strerror(e));
            return -e;
        }
        tf_log(&d->log, TF_LOG_INFO, TF_LG_CTL, "control socket %s: replaced a stale socket",
               c->path);
    }

    int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (fd < 0)
        return -errno;
    struct sockaddr_un sa;
    memset(&sa, 0, sizeof(sa));
    sa.sun_family = AF_UNIX;
    memcpy(sa.sun_path, c->path, strlen(c->path) + 1);
    /* bind creates the file with the umask applied: 0117 makes it 0660 from the first
     * moment, so no other user can connect before the chmod below. The umask is
     * process-wide; at start-up nothing else creates files, so swapping it is safe. */
    mode_t old_mask = umask(0117);
    int r = bind(fd, (struct sockaddr *)&sa, sizeof(sa));
    int bind_errno = errno;
    umask(old_mask);
    if (r < 0) {
        close(fd);
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_CTL, "control socket %s: bind: %s%s", c->path,
               strerror(bind_errno),
               bind_errno == ENOENT || bind_errno == EACCES
                   ? " (set control.path or --control to a writable place)"
                   : "");
        return -bind_errno;
    }
    int e = 0;
    if (chmod(c->path, 0660) < 0 || lstat(c->path, &st) < 0)
        e = errno;
    if (e) {
        unlink(c->path);
        close(fd);
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_CTL, "control socket %s: chmod: %s", c->path,
               strerror(e));
        return -e;
    }
    c->own_file = true;
    c->dev = st.st_dev;
    c->ino = st.st_ino;
    r = uv_pipe_open(&c->srv, fd);
    if (r < 0) {
        close(fd);
        return r;
    }
    return 0;
}

/* Removes the socket file, but only while it is still the one we created: a daemon that
 * replaced it since owns the new one. */
static void remove_socket_file(tf_control *c) {
    struct stat st;
    if (c->own_file && lstat(c->path, &st) == 0 && st.st_dev == c->dev && st.st_ino == c->ino)
        unlink(c->path);
    c->own_file = false;
}

int tf_control_start(tf_control *c) {
    int r = bind_socket(c);
    if (r < 0)
        return r;
    r = uv_listen((uv_stream_t *)&c->srv, CTL_BACKLOG, on_connection);
    if (r < 0) {
        tf_log(&c->d->log, TF_LOG_ERROR, TF_LG_CTL, "control socket %s: listen: %s", c->path,
               uv_strerror(r));
        remove_socket_file(c);
        return r;
    }
    c->listening = true;
    tf_log(&c->d->log, TF_LOG_INFO, TF_LG_CTL, "control socket %s (mode 0660)", c->path);
    return 0;
}

const char *tf_control_path(const tf_control *c) { return c ? c->path : ""; }

static void srv_closed(uv_handle_t *h) {
    tf_control *c = h->data;
    c->open_handles--;
    maybe_done(c);
}

void tf_control_close(tf_control *c, void (*done)(tf_daemon *d)) {
    if (!c || c->closing)
        return;
    c->closing = true;
    c->done = done;
    /* The file goes before the descriptor, so there is no moment in which another daemon
     * could have bound the path and lose it to us. */
    remove_socket_file(c);
    c->listening = false;
    uv_close((uv_handle_t *)&c->srv, srv_closed);
    for (ctl_client *cl = c->clients; cl; cl = cl->next)
        client_close(cl);
}
