/* takefill record: connects to a TKFL stream (a replay or the daemon), stores every frame
 * and writes the take as TRC or C3D. */
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include <uv.h>

#include "cli.h"
#include "net.h"
#include "tf_error.h"
#include "tf_sdk2.h"
#include "tf_take.h"
#include "tf_tkfl.h"

#define CMD "record"
/* A refused connection is retried this long, so a recorder can start right after its
 * server. */
#define CONNECT_RETRY_NS (5ull * 1000000000ull)
#define CONNECT_RETRY_MS 100
/* A forward iFrame jump of up to this many frames is kept as blank rows, so the file's
 * time axis stays true; a longer jump (an upstream restart) just continues the rows. */
#define MAX_PAD_FRAMES 10000
#define DEFAULT_RATE 120.0

typedef struct record_opts {
    char host[256];
    int port;
    uint32_t channel;
    const char *out;
    long frames;  /* 0 = until the stream ends */
    double rate;  /* 0 = ask the server */
} record_opts;

enum rec_state { ST_CONNECTING, ST_WAIT_HERE, ST_WAIT_DEFS, ST_STREAMING, ST_DONE };

typedef struct recorder {
    record_opts o;
    uv_loop_t loop;
    tf_conn conn;
    uv_connect_t connect_req;
    uv_timer_t retry;
    uv_signal_t sigint, sigterm;
    struct sockaddr_storage addr;
    uint64_t give_up_ns;
    bool retrying, conn_live, stopping;
    enum rec_state state;
    int exit_code;

    tf_defs defs;
    bool have_defs;
    uint32_t n_markers;     /* all bodies */
    uint32_t *body_first;   /* per body: index of its first marker */
    tf_frame *frame;
    tf_patch patch;

    float *rows;            /* [row][marker][3] */
    int32_t *iframes;       /* per row */
    size_t n_rows, cap_rows;
    uint64_t received;      /* frames that arrived */
    uint64_t gaps, padded, jumps, patches, patches_ignored;
    bool rate_pending;
    double server_rate;     /* 0 until answered */
} recorder;

static const char record_usage[] =
    "usage: takefill record --connect HOST:PORT [--channel live|corrected] --out FILE.trc|.c3d\n"
    "                       [--frames N] [--rate HZ]\n"
    "\n"
    "Connects to a takefill stream (takefill replay, or takefilld's downstream port) with\n"
    "the native framing (TKFL), subscribes to a channel and stores every frame until the\n"
    "server ends the stream, N frames have arrived, or SIGINT/SIGTERM; then writes the take.\n"
    "A refused connection is retried for about 5 s. PATCH messages (corrected channel)\n"
    "update frames already stored.\n"
    "\n"
    "options:\n"
    "  --connect HOST:PORT    the server (required)\n"
    "  --channel live|corrected\n"
    "                         which stream to record (default live)\n"
    "  --out FILE             .trc or .c3d (required); one body per stream body, so a\n"
    "                         multi-body stream gets \"Body:Marker\" labels; millimetres;\n"
    "                         the first frame number is the first iFrame received\n"
    "  --frames N             stop after N frames\n"
    "  --rate HZ              frame rate written to the file (default: the server's\n"
    "                         GetContextFrameRate answer, else 120)\n"
    "\n"
    "Prints \"recorded N frames to FILE\" on stderr. Exit 0 on a normal end; 1 when the\n"
    "server sends ERROR, changes its body definitions, or the stream breaks (what was\n"
    "recorded is still written).\n";

/* ---- options ---- */

static int parse_args(int argc, char **argv, record_opts *o) {
    memset(o, 0, sizeof(*o));
    bool have_connect = false;
    for (int i = 1; i < argc; i++) {
        const char *v;
        bool err = false;
        if ((v = tf_cli_opt_value(CMD, argc, argv, &i, "--connect", &err))) {
            if (tf_cli_parse_connect(CMD, v, o->host, sizeof(o->host), &o->port) < 0)
                return TF_E_ARG;
            have_connect = true;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--channel", &err))) {
            if (tf_cli_parse_channel(CMD, v, &o->channel) < 0)
                return TF_E_ARG;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--out", &err))) {
            o->out = v;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--frames", &err))) {
            if (tf_cli_parse_long(v, 1, 1000000000L, &o->frames) < 0) {
                tf_cli_error(CMD, "--frames %s: expected a count >= 1", v);
                return TF_E_ARG;
            }
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--rate", &err))) {
            if (tf_cli_parse_double(v, 1e-3, 1e6, &o->rate) < 0) {
                tf_cli_error(CMD, "--rate %s: expected a rate in Hz above 0", v);
                return TF_E_ARG;
            }
        } else if (err) {
            return TF_E_ARG;
        } else {
            tf_cli_error(CMD, "unexpected argument %s (takefill help record)", argv[i]);
            return TF_E_ARG;
        }
    }
    if (!have_connect || !o->out) {
        tf_cli_error(CMD, "--connect HOST:PORT and --out FILE are required");
        return TF_E_ARG;
    }
    size_t n = strlen(o->out);
    if (n < 5 || (strcasecmp(o->out + n - 4, ".trc") != 0 &&
                  strcasecmp(o->out + n - 4, ".c3d") != 0)) {
        tf_cli_error(CMD, "--out %s: the name must end in .trc or .c3d", o->out);
        return TF_E_ARG;
    }
    return 0;
}

/* ---- storage ---- */

static int grow_rows(recorder *rc, size_t need) {
    if (need <= rc->cap_rows)
        return 0;
    size_t cap = rc->cap_rows ? rc->cap_rows : 1024;
    while (cap < need)
        cap *= 2;
    size_t row = (size_t)rc->n_markers * 3;
    float *rows = realloc(rc->rows, cap * (row ? row : 1) * sizeof(float));
    if (!rows)
        return TF_E_NOMEM;
    rc->rows = rows;
    int32_t *iframes = realloc(rc->iframes, cap * sizeof(int32_t));
    if (!iframes)
        return TF_E_NOMEM;
    rc->iframes = iframes;
    rc->cap_rows = cap;
    return 0;
}

static float *row_at(recorder *rc, size_t row) {
    return rc->rows + row * (size_t)rc->n_markers * 3;
}

static int append_blank(recorder *rc, int32_t iframe) {
    int r = grow_rows(rc, rc->n_rows + 1);
    if (r < 0)
        return r;
    float *p = row_at(rc, rc->n_rows);
    for (size_t i = 0; i < (size_t)rc->n_markers * 3; i++)
        p[i] = NAN;
    rc->iframes[rc->n_rows++] = iframe;
    return 0;
}

/* Checks the frame against BODYDEFS and stores it as the next row. */
static int store_frame(recorder *rc, const tf_frame *f, char *why, size_t why_cap) {
    if (f->n_bodies != rc->defs.n_bodies) {
        snprintf(why, why_cap, "frame %d has %u bodies, BODYDEFS has %u", f->iframe, f->n_bodies,
                 rc->defs.n_bodies);
        return TF_E_COUNT;
    }
    for (uint32_t b = 0; b < f->n_bodies; b++) {
        const tf_bodydef *d = &rc->defs.bodies[b];
        if (f->bodies[b].n_markers != d->n_markers || strcmp(f->bodies[b].name, d->name) != 0) {
            snprintf(why, why_cap,
                     "frame %d body %u is '%s' with %u markers, BODYDEFS has '%s' with %u",
                     f->iframe, b, f->bodies[b].name, f->bodies[b].n_markers, d->name,
                     d->n_markers);
            return TF_E_COUNT;
        }
    }
    int r;
    if (rc->n_rows > 0) {
        int64_t delta = (int64_t)f->iframe - rc->iframes[rc->n_rows - 1];
        if (delta > 1 && delta - 1 <= MAX_PAD_FRAMES) {
            rc->gaps++;
            for (int64_t k = 1; k < delta; k++) {
                if ((r = append_blank(rc, (int32_t)(rc->iframes[rc->n_rows - 1] + 1))) < 0)
                    return r;
                rc->padded++;
            }
        } else if (delta != 1) {
            rc->jumps++;
        }
    }
    if ((r = append_blank(rc, f->iframe)) < 0)
        return r;
    float *dst = row_at(rc, rc->n_rows - 1);
    for (uint32_t b = 0; b < f->n_bodies; b++)
        memcpy(dst + (size_t)rc->body_first[b] * 3, f->bodies[b].xyz,
               (size_t)f->bodies[b].n_markers * 3 * sizeof(float));
    rc->received++;
    return 0;
}

/* The row holding iFrame i, or -1. Rows normally count up by one from the first, so the
 * direct guess almost always hits; after a jump, search from the newest row back. */
static long find_row(const recorder *rc, int32_t iframe) {
    if (rc->n_rows == 0)
        return -1;
    int64_t guess = (int64_t)iframe - rc->iframes[0];
    if (guess >= 0 && (uint64_t)guess < rc->n_rows && rc->iframes[guess] == iframe)
        return (long)guess;
    for (size_t r = rc->n_rows; r-- > 0;)
        if (rc->iframes[r] == iframe)
            return (long)r;
    return -1;
}

static void apply_patch(recorder *rc, const tf_patch *p) {
    rc->patches++;
    if (p->body < 0 || (uint32_t)p->body >= rc->defs.n_bodies || p->marker < 0 ||
        (uint32_t)p->marker >= rc->defs.bodies[p->body].n_markers) {
        rc->patches_ignored++;
        return;
    }
    uint32_t m = rc->body_first[p->body] + (uint32_t)p->marker;
    bool missed = false;
    for (int32_t k = 0; k < p->count; k++) {
        long row = find_row(rc, (int32_t)((uint32_t)p->first_iframe + (uint32_t)k));
        if (row < 0) {
            missed = true;
            continue;
        }
        float *dst = row_at(rc, (size_t)row) + (size_t)m * 3;
        const float *src = p->xyz + 3 * (size_t)k;
        bool gone = (p->flags[k] & TF_MF_MISSING) || src[0] != src[0];
        for (int c = 0; c < 3; c++)
            dst[c] = gone ? NAN : src[c];
    }
    if (missed)
        rc->patches_ignored++;
}

static int setup_defs(recorder *rc) {
    rc->body_first = calloc(rc->defs.n_bodies ? rc->defs.n_bodies : 1, sizeof(uint32_t));
    if (!rc->body_first)
        return TF_E_NOMEM;
    uint64_t total = 0;
    for (uint32_t b = 0; b < rc->defs.n_bodies; b++) {
        rc->body_first[b] = (uint32_t)total;
        total += rc->defs.bodies[b].n_markers;
    }
    rc->n_markers = (uint32_t)total;
    rc->have_defs = true;
    return 0;
}

/* ---- the take written at the end ---- */

static char *dup_str(const char *s) {
    size_t n = strlen(s) + 1;
    char *c = malloc(n);
    if (c)
        memcpy(c, s, n);
    return c;
}

static int build_take(const recorder *rc, tf_take *t) {
    tf_take_init(t);
    int r = tf_take_alloc(t, (uint32_t)rc->n_rows, rc->n_markers);
    if (r < 0)
        return r;
    t->rate_hz = rc->o.rate > 0 ? rc->o.rate : rc->server_rate > 0 ? rc->server_rate : DEFAULT_RATE;
    t->first_frame = rc->n_rows ? rc->iframes[0] : 0;
    snprintf(t->units, sizeof(t->units), "mm");
    if (rc->n_rows)
        memcpy(t->xyz, rc->rows, rc->n_rows * (size_t)rc->n_markers * 3 * sizeof(float));
    t->bodies = calloc(rc->defs.n_bodies ? rc->defs.n_bodies : 1, sizeof(*t->bodies));
    if (!t->bodies)
        r = TF_E_NOMEM;
    for (uint32_t b = 0; r == 0 && b < rc->defs.n_bodies; b++) {
        const tf_bodydef *d = &rc->defs.bodies[b];
        t->bodies[b].first = rc->body_first[b];
        t->bodies[b].count = d->n_markers;
        if (!(t->bodies[b].name = dup_str(d->name)))
            r = TF_E_NOMEM;
        t->n_bodies = b + 1;
        for (uint32_t j = 0; r == 0 && j < d->n_markers; j++)
            if (!(t->names[rc->body_first[b] + j] = dup_str(d->markers[j])))
                r = TF_E_NOMEM;
    }
    if (r < 0)
        tf_take_done(t);
    return r;
}

/* ---- connection ---- */

static void stop(recorder *rc, int exit_code) {
    if (rc->stopping)
        return;
    rc->stopping = true;
    if (exit_code > rc->exit_code)
        rc->exit_code = exit_code;
    rc->state = ST_DONE;
    uv_timer_stop(&rc->retry);
    uv_close((uv_handle_t *)&rc->retry, NULL);
    uv_close((uv_handle_t *)&rc->sigint, NULL);
    uv_close((uv_handle_t *)&rc->sigterm, NULL);
    if (rc->conn_live)
        tf_conn_close(&rc->conn);
}

static void send_or_stop(recorder *rc, uint16_t type, const void *p, size_t n) {
    int r = tf_conn_send_bytes(&rc->conn, type, p, n);
    if (r < 0) {
        tf_cli_error(CMD, "sending %s: %s", tf_pkt_name(type), r > -1000 ? uv_strerror(r)
                                                                       : tf_strerror(r));
        stop(rc, TF_EXIT_FAIL);
    }
}

static void on_msg(tf_conn *conn, const tf_tkfl_msg *m) {
    recorder *rc = conn->data;
    const uint8_t *p = m->payload;
    size_t n = m->hdr.length;
    tf_decode_err err = {0, 0};
    char why[400];
    int r;
    if (rc->stopping)
        return;
    switch (m->hdr.type) {
    case TF_PKT_ERROR: {
        int32_t code;
        const char *text;
        if (tf_errmsg_decode(&code, &text, p, n, &err) < 0)
            tf_cli_error(CMD, "the server sent a malformed ERROR");
        else
            tf_cli_error(CMD, "the server sent ERROR %d: %s", code, text);
        stop(rc, TF_EXIT_FAIL);
        return;
    }
    case TF_PKT_HERE_I_AM:
        if (rc->state == ST_WAIT_HERE) {
            tf_me me;
            if ((r = tf_me_decode(&me, p, n, &err)) < 0) {
                tf_cli_error(CMD, "bad HERE_I_AM at byte %zu: %s", err.offset, tf_strerror(r));
                stop(rc, TF_EXIT_FAIL);
                return;
            }
            rc->state = ST_WAIT_DEFS;
        }
        return;
    case TF_PKT_BODYDEFS: {
        tf_defs d;
        tf_defs_init(&d);
        if ((r = tf_defs_decode(&d, p, n, &err)) < 0) {
            tf_cli_error(CMD, "bad BODYDEFS at byte %zu: %s", err.offset, tf_strerror(r));
            stop(rc, TF_EXIT_FAIL);
            return;
        }
        if (rc->have_defs) {
            bool same = tf_defs_equal(&d, &rc->defs);
            tf_defs_done(&d);
            if (!same) {
                tf_cli_error(CMD, "the server sent different BODYDEFS mid-stream; stopping");
                stop(rc, TF_EXIT_FAIL);
            }
            return;
        }
        rc->defs = d;
        if (setup_defs(rc) < 0) {
            tf_cli_error(CMD, "out of memory");
            stop(rc, TF_EXIT_FAIL);
            return;
        }
        rc->state = ST_STREAMING;
        static const char req[] = "GetContextFrameRate";
        rc->rate_pending = true;
        send_or_stop(rc, TF_PKT_GENERAL_REQUEST, req, sizeof(req));
        return;
    }
    case TF_PKT_GENERAL_REPLY:
        if (rc->rate_pending) {
            rc->rate_pending = false;
            if (n == 4) {
                float f;
                uint32_t v = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 |
                             (uint32_t)p[3] << 24;
                memcpy(&f, &v, sizeof(f));
                if (isfinite(f) && f > 0)
                    rc->server_rate = f;
            }
        }
        return;
    case TF_PKT_UNRECOGNIZED_REQUEST:
        rc->rate_pending = false;
        return;
    case TF_PKT_DEFS_CHANGED:
        tf_cli_error(CMD, "the server changed its body definitions (DEFS_CHANGED); stopping");
        stop(rc, TF_EXIT_FAIL);
        return;
    case TF_PKT_FRAME_OF_DATA:
        if (rc->state != ST_STREAMING)
            return; /* cannot be read without BODYDEFS */
        if ((r = tf_frame_decode(rc->frame, p, n, &err)) < 0) {
            tf_cli_error(CMD, "bad FRAME_OF_DATA (stream message %llu) at byte %zu: %s",
                         (unsigned long long)conn->msgs_in, err.offset, tf_strerror(r));
            stop(rc, TF_EXIT_FAIL);
            return;
        }
        if ((r = store_frame(rc, rc->frame, why, sizeof(why))) < 0) {
            if (r == TF_E_NOMEM)
                tf_cli_error(CMD, "out of memory after %llu frames",
                             (unsigned long long)rc->received);
            else
                tf_cli_error(CMD, "%s; stopping", why);
            stop(rc, TF_EXIT_FAIL);
            return;
        }
        if (rc->o.frames > 0 && rc->received >= (uint64_t)rc->o.frames)
            stop(rc, TF_EXIT_OK);
        return;
    case TF_PKT_PATCH:
        if (rc->state != ST_STREAMING)
            return;
        if ((r = tf_patch_decode(&rc->patch, p, n, &err)) < 0) {
            tf_cli_error(CMD, "bad PATCH at byte %zu: %s", err.offset, tf_strerror(r));
            stop(rc, TF_EXIT_FAIL);
            return;
        }
        apply_patch(rc, &rc->patch);
        return;
    default:
        return; /* HEARTBEAT, COMMENT and anything newer */
    }
}

static void on_end(tf_conn *conn, int status, const tf_decode_err *err) {
    recorder *rc = conn->data;
    if (rc->stopping)
        return;
    if (err) {
        tf_cli_error(CMD, "bad stream from the server at byte %llu: %s",
                     (unsigned long long)err->offset, tf_strerror(status));
        stop(rc, TF_EXIT_FAIL);
    } else if (status < 0) {
        tf_cli_error(CMD, "connection lost: %s", uv_strerror(status));
        stop(rc, TF_EXIT_FAIL);
    } else if (rc->state != ST_STREAMING) {
        tf_cli_error(CMD, "the server closed the connection before sending BODYDEFS");
        stop(rc, TF_EXIT_FAIL);
    } else {
        stop(rc, TF_EXIT_OK);
    }
}

static void start_connect(recorder *rc);

static void retry_fire(uv_timer_t *t) { start_connect(t->data); }

static void on_conn_closed(tf_conn *conn) {
    recorder *rc = conn->data;
    rc->conn_live = false;
    if (rc->retrying && !rc->stopping) {
        rc->retrying = false;
        uv_timer_start(&rc->retry, retry_fire, CONNECT_RETRY_MS, 0);
    }
}

static void on_connect(uv_connect_t *req, int status) {
    recorder *rc = req->data;
    if (rc->stopping)
        return;
    if (status == UV_ECONNREFUSED && uv_hrtime() < rc->give_up_ns) {
        /* A failed handle cannot connect again: close it and retry with a new one. */
        rc->retrying = true;
        tf_conn_close(&rc->conn);
        return;
    }
    char where[300];
    tf_net_format((const struct sockaddr *)&rc->addr, where, sizeof(where));
    if (status < 0) {
        tf_cli_error(CMD, "connecting to %s: %s", where, uv_strerror(status));
        stop(rc, TF_EXIT_FAIL);
        return;
    }
    rc->state = ST_WAIT_HERE;
    tf_me me;
    memset(&me, 0, sizeof(me));
    snprintf(me.name, sizeof(me.name), "takefill record");
    me.version[0] = 1;
    uint8_t buf[TF_ME_SIZE];
    if (tf_me_encode(&me, buf, sizeof(buf)) < 0 || tf_conn_start(&rc->conn) < 0) {
        tf_cli_error(CMD, "connection to %s failed at once", where);
        stop(rc, TF_EXIT_FAIL);
        return;
    }
    send_or_stop(rc, TF_PKT_HELLO_WORLD, buf, sizeof(buf));
    /* Subscribed from the start: a server that gets its definitions after we connected
     * (a daemon waiting for its upstream) sends BODYDEFS and the first frame back to back,
     * and a SUBSCRIBE sent on BODYDEFS would miss that frame. */
    uint8_t sub[64];
    long k = tf_subscribe_encode(rc->o.channel, 0, sub, sizeof(sub));
    if (k > 0)
        send_or_stop(rc, TF_PKT_SUBSCRIBE, sub, (size_t)k);
}

static void start_connect(recorder *rc) {
    if (rc->stopping)
        return;
    int r = tf_conn_init(&rc->loop, &rc->conn, TF_TKFL_DEFAULT_MAX);
    if (r < 0) {
        tf_cli_error(CMD, "socket: %s", uv_strerror(r));
        stop(rc, TF_EXIT_FAIL);
        return;
    }
    rc->conn_live = true;
    rc->conn.data = rc;
    rc->conn.on_msg = on_msg;
    rc->conn.on_end = on_end;
    rc->conn.on_close = on_conn_closed;
    rc->connect_req.data = rc;
    r = uv_tcp_connect(&rc->connect_req, &rc->conn.tcp, (const struct sockaddr *)&rc->addr,
                       on_connect);
    if (r < 0) {
        tf_cli_error(CMD, "connect: %s", uv_strerror(r));
        stop(rc, TF_EXIT_FAIL);
    }
}

static void on_signal(uv_signal_t *s, int signum) { stop(s->data, TF_EXIT_OK); }

static int record_run(int argc, char **argv) {
    recorder *rc = calloc(1, sizeof(*rc));
    if (!rc) {
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    int code = TF_EXIT_USAGE;
    tf_defs_init(&rc->defs);
    tf_patch_init(&rc->patch);
    if (parse_args(argc, argv, &rc->o) < 0)
        goto out;
    code = TF_EXIT_FAIL;
    int r = tf_net_addr(rc->o.host, rc->o.port, &rc->addr);
    if (r < 0) {
        tf_cli_error(CMD, "--connect %s:%d: %s", rc->o.host, rc->o.port, uv_strerror(r));
        goto out;
    }
    rc->frame = tf_frame_new();
    if (!rc->frame || uv_loop_init(&rc->loop) < 0) {
        tf_cli_error(CMD, "out of memory");
        goto out;
    }
    signal(SIGPIPE, SIG_IGN);
    uv_timer_init(&rc->loop, &rc->retry);
    uv_signal_init(&rc->loop, &rc->sigint);
    uv_signal_init(&rc->loop, &rc->sigterm);
    rc->retry.data = rc->sigint.data = rc->sigterm.data = rc;
    uv_signal_start(&rc->sigint, on_signal, SIGINT);
    uv_signal_start(&rc->sigterm, on_signal, SIGTERM);
    rc->give_up_ns = uv_hrtime() + CONNECT_RETRY_NS;
    start_connect(rc);
    uv_run(&rc->loop, UV_RUN_DEFAULT);
    if (uv_loop_close(&rc->loop) == UV_EBUSY) {
        uv_run(&rc->loop, UV_RUN_DEFAULT);
        uv_loop_close(&rc->loop);
    }
    code = rc->exit_code;
    if (rc->have_defs) {
        tf_take t;
        r = build_take(rc, &t);
        if (r < 0) {
            tf_cli_error(CMD, "%s: %s", rc->o.out, tf_strerror(r));
            code = TF_EXIT_FAIL;
        } else {
            if (tf_cli_save_take(CMD, rc->o.out, &t) < 0) {
                code = TF_EXIT_FAIL;
            } else {
                fprintf(stderr, "recorded %llu frames to %s", (unsigned long long)rc->received,
                        rc->o.out);
                if (rc->gaps || rc->jumps)
                    fprintf(stderr, " (iFrame gaps: %llu, %llu missing frames written as blank "
                            "rows; %llu jumps kept as they came)",
                            (unsigned long long)rc->gaps, (unsigned long long)rc->padded,
                            (unsigned long long)rc->jumps);
                if (rc->patches)
                    fprintf(stderr, " (%llu patches, %llu not applied in full)",
                            (unsigned long long)rc->patches,
                            (unsigned long long)rc->patches_ignored);
                fputc('\n', stderr);
            }
            tf_take_done(&t);
        }
    }
out:
    tf_frame_free(rc->frame);
    tf_patch_done(&rc->patch);
    tf_defs_done(&rc->defs);
    free(rc->body_first);
    free(rc->rows);
    free(rc->iframes);
    free(rc);
    return code;
}

const tf_cmd tf_cmd_record = {
    .name = "record",
    .run = record_run,
    .summary = "record a takefill stream to a TRC or C3D file",
    .usage = record_usage,
};
