/* takefill probe: a latency client of a takefill stream; N subscribed connections in one
 * process measure daemon arrival (tag 101) to client arrival for every frame. */
#include <math.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <uv.h>

#include "cli.h"
#include "net.h"
#include "tf_error.h"
#include "tf_sdk2.h"
#include "tf_tkfl.h"

#define CMD "probe"
#define MAX_CLIENTS 256
#define DEFAULT_SECONDS 10.0
/* A stream that sends nothing for this long ends the probe as a failure. */
#define STALL_NS (5ull * 1000000000ull)
#define TICK_MS 100

typedef struct probe_opts {
    char host[256];
    int port;
    uint32_t channel;
    long clients;
    double seconds; /* 0 when --frames is given */
    long frames;    /* per client; 0 when --seconds rules */
    bool json;
} probe_opts;

enum pc_state { PC_CONNECTING, PC_HANDSHAKE, PC_STREAMING, PC_ENDED };

struct probe;

typedef struct pclient {
    tf_conn conn;
    uv_connect_t connect_req;
    struct probe *pr;
    unsigned idx;
    enum pc_state state;
    bool conn_live, done;
    uint64_t frames, lost, dup;
    bool have_iframe;
    int32_t last_iframe;
    /* per frame: arrival - tag 101 recv_ns, and tag 101 sent_ns - recv_ns (the time the
     * frame spent inside the sender), both in ns */
    int64_t *lat, *inside;
    size_t n_lat, cap_lat;
    char error[300];
} pclient;

typedef struct probe {
    probe_opts o;
    uv_loop_t loop;
    uv_timer_t tick;
    uv_signal_t sigint, sigterm;
    struct sockaddr_storage addr;
    char where[300];
    pclient *cl;
    tf_frame *frame;     /* decoding is synchronous, so the clients share one */
    uint64_t start_ns;   /* the first frame of any client */
    uint64_t last_frame_ns, connect_ns;
    unsigned n_done;
    bool stopping, out_of_memory;
    int exit_code;
} probe;

static const char probe_usage[] =
    "usage: takefill probe --connect HOST:PORT [--channel live|corrected] [--clients N]\n"
    "                      [--seconds S | --frames N] [--json]\n"
    "\n"
    "Measures the latency of a takefill stream (takefilld's downstream port, or a replay):\n"
    "opens N connections from this one process, each sends HELLO_WORLD and SUBSCRIBE and\n"
    "decodes every FRAME_OF_DATA. A frame's latency is CLOCK_MONOTONIC when its read\n"
    "returned minus the sender's arrival stamp in tag 101 (recv_ns, the daemon's\n"
    "uv_hrtime() when the frame reached it; a replay stamps the time it encoded the frame),\n"
    "so sender and probe must run on the same machine.\n"
    "\n"
    "options:\n"
    "  --connect HOST:PORT    the server (required)\n"
    "  --channel live|corrected\n"
    "                         which stream (default live)\n"
    "  --clients N            connections, 1..256 (default 1)\n"
    "  --seconds S            measure for S seconds from the first frame (default 10)\n"
    "  --frames N             instead: until every connection has N frames\n"
    "  --json                 print one JSON line instead of the table\n"
    "\n"
    "Prints p50 / p99 / max in microseconds pooled over every frame of every connection,\n"
    "the same for the time each frame spent inside the sender (tag 101 sent_ns - recv_ns),\n"
    "and per connection: frames, p99, and the iFrames lost (forward jumps) and duplicated\n"
    "(a number at or below the last one). JSON keys: host, channel, clients, seconds,\n"
    "frames_total, p50_us, p99_us, max_us, inside_p50_us, inside_p99_us, inside_max_us,\n"
    "and per connection the arrays frames, lost, dup, client_p99_us.\n"
    "Exit 0 when every connection got frames (with --frames, all N of them); 1 when a\n"
    "connection failed or the stream sent nothing for 5 s; 2 on bad usage. SIGINT or\n"
    "SIGTERM ends the probe early and reports what arrived (exit 0).\n";

/* ---- options ---- */

static int parse_args(int argc, char **argv, probe_opts *o) {
    memset(o, 0, sizeof(*o));
    o->clients = 1;
    bool have_connect = false, have_seconds = false;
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
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--clients", &err))) {
            if (tf_cli_parse_long(v, 1, MAX_CLIENTS, &o->clients) < 0) {
                tf_cli_error(CMD, "--clients %s: expected 1..%d", v, MAX_CLIENTS);
                return TF_E_ARG;
            }
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--seconds", &err))) {
            if (tf_cli_parse_double(v, 0.01, 86400.0, &o->seconds) < 0) {
                tf_cli_error(CMD, "--seconds %s: expected 0.01..86400", v);
                return TF_E_ARG;
            }
            have_seconds = true;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--frames", &err))) {
            if (tf_cli_parse_long(v, 1, 100000000L, &o->frames) < 0) {
                tf_cli_error(CMD, "--frames %s: expected a count >= 1", v);
                return TF_E_ARG;
            }
        } else if (err) {
            return TF_E_ARG;
        } else if (strcmp(argv[i], "--json") == 0) {
            o->json = true;
        } else {
            tf_cli_error(CMD, "unexpected argument %s (takefill help probe)", argv[i]);
            return TF_E_ARG;
        }
    }
    if (!have_connect) {
        tf_cli_error(CMD, "--connect HOST:PORT is required");
        return TF_E_ARG;
    }
    if (have_seconds && o->frames) {
        tf_cli_error(CMD, "--seconds and --frames exclude each other");
        return TF_E_ARG;
    }
    if (!have_seconds && !o->frames)
        o->seconds = DEFAULT_SECONDS;
    return 0;
}

/* ---- figures ---- */

static uint64_t mono_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static int cmp_i64(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

/* The value at rank round(q * (n - 1)) of sorted v, in microseconds; NaN for none. The same
 * rule as tools/bench-daemon's Python figures, so the two columns compare. */
static double pct_us(const int64_t *v, size_t n, double q) {
    if (n == 0)
        return NAN;
    size_t i = (size_t)llround(q * (double)(n - 1));
    if (i >= n)
        i = n - 1;
    return (double)v[i] / 1000.0;
}

/* ---- the clients ---- */

static void stop(probe *pr, int exit_code) {
    if (exit_code > pr->exit_code)
        pr->exit_code = exit_code;
    if (pr->stopping)
        return;
    pr->stopping = true;
    uv_timer_stop(&pr->tick);
    uv_close((uv_handle_t *)&pr->tick, NULL);
    uv_close((uv_handle_t *)&pr->sigint, NULL);
    uv_close((uv_handle_t *)&pr->sigterm, NULL);
    for (long i = 0; i < pr->o.clients; i++)
        if (pr->cl[i].conn_live)
            tf_conn_close(&pr->cl[i].conn);
}

static void client_fail(pclient *c, const char *fmt, ...) __attribute__((format(printf, 2, 3)));

/* A connection that fails ends the whole probe: a figure over fewer clients than asked
 * would read as the figure for N. */
static void client_fail(pclient *c, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(c->error, sizeof(c->error), fmt, ap);
    va_end(ap);
    tf_cli_error(CMD, "connection %u: %s", c->idx, c->error);
    c->state = PC_ENDED;
    stop(c->pr, TF_EXIT_FAIL);
}

static void client_done(pclient *c) {
    if (c->done)
        return;
    c->done = true;
    if (++c->pr->n_done == (unsigned)c->pr->o.clients)
        stop(c->pr, TF_EXIT_OK);
}

static int grow_lat(pclient *c) {
    if (c->n_lat < c->cap_lat)
        return 0;
    size_t cap = c->cap_lat ? c->cap_lat * 2 : 4096;
    int64_t *a = realloc(c->lat, cap * sizeof(*a));
    if (!a)
        return TF_E_NOMEM;
    c->lat = a;
    int64_t *b = realloc(c->inside, cap * sizeof(*b));
    if (!b)
        return TF_E_NOMEM;
    c->inside = b;
    c->cap_lat = cap;
    return 0;
}

static void got_frame(pclient *c, const tf_tkfl_msg *m, uint64_t now) {
    probe *pr = c->pr;
    tf_decode_err err = {0, 0};
    int r = tf_frame_decode(pr->frame, m->payload, m->hdr.length, &err);
    if (r < 0) {
        client_fail(c, "bad FRAME_OF_DATA (stream message %llu) at byte %zu: %s",
                    (unsigned long long)c->conn.msgs_in, err.offset, tf_strerror(r));
        return;
    }
    const tf_frame *f = pr->frame;
    if (!(f->tags & TF_HAS_HOST_TS)) {
        client_fail(c, "the frames carry no tag 101 (arrival stamp): nothing to measure");
        return;
    }
    if (pr->start_ns == 0)
        pr->start_ns = now;
    pr->last_frame_ns = now;
    if (c->have_iframe) {
        /* Unsigned difference: iFrame numbers may wrap after years of looping. */
        int32_t d = (int32_t)((uint32_t)f->iframe - (uint32_t)c->last_iframe);
        if (d <= 0) {
            c->dup++;
        } else {
            c->lost += (uint64_t)(d - 1);
            c->last_iframe = f->iframe;
        }
    } else {
        c->have_iframe = true;
        c->last_iframe = f->iframe;
    }
    if (grow_lat(c) < 0) {
        pr->out_of_memory = true;
        client_fail(c, "out of memory after %llu frames", (unsigned long long)c->frames);
        return;
    }
    c->lat[c->n_lat] = (int64_t)(now - f->recv_ns);
    c->inside[c->n_lat] = f->sent_ns >= f->recv_ns ? (int64_t)(f->sent_ns - f->recv_ns) : 0;
    c->n_lat++;
    c->frames++;
    if (pr->o.frames > 0 && c->frames >= (uint64_t)pr->o.frames)
        client_done(c);
}

static void on_msg(tf_conn *conn, const tf_tkfl_msg *m) {
    /* Stamped before anything else: the read that brought this message has just returned
     * (the decoder hands messages over inside the read callback). */
    uint64_t now = mono_ns();
    pclient *c = conn->data;
    if (c->pr->stopping || c->done)
        return;
    tf_decode_err err = {0, 0};
    switch (m->hdr.type) {
    case TF_PKT_FRAME_OF_DATA:
        got_frame(c, m, now);
        return;
    case TF_PKT_BODYDEFS:
        c->state = PC_STREAMING;
        return;
    case TF_PKT_ERROR: {
        int32_t code;
        const char *text;
        if (tf_errmsg_decode(&code, &text, m->payload, m->hdr.length, &err) < 0)
            client_fail(c, "the server sent a malformed ERROR");
        else
            client_fail(c, "the server sent ERROR %d: %s", code, text);
        return;
    }
    default:
        return; /* HERE_I_AM, HEARTBEAT, DEFS_CHANGED, PATCH, COMMENT, newer types */
    }
}

static void on_end(tf_conn *conn, int status, const tf_decode_err *err) {
    pclient *c = conn->data;
    if (c->pr->stopping || c->done)
        return;
    if (err) {
        client_fail(c, "bad stream at byte %llu: %s", (unsigned long long)err->offset,
                    tf_strerror(status));
    } else if (status < 0) {
        client_fail(c, "connection lost: %s", uv_strerror(status));
    } else if (c->pr->o.frames > 0) {
        client_fail(c, "the server closed the connection after %llu of %ld frames",
                    (unsigned long long)c->frames, c->pr->o.frames);
    } else {
        /* A stream that ends inside --seconds is measured as far as it went. */
        c->state = PC_ENDED;
        client_done(c);
    }
}

static void on_conn_closed(tf_conn *conn) {
    pclient *c = conn->data;
    c->conn_live = false;
}

static void send_or_fail(pclient *c, uint16_t type, const void *p, size_t n) {
    int r = tf_conn_send_bytes(&c->conn, type, p, n);
    if (r < 0)
        client_fail(c, "sending %s: %s", tf_pkt_name(type),
                    r > -1000 ? uv_strerror(r) : tf_strerror(r));
}

static void on_connect(uv_connect_t *req, int status) {
    pclient *c = req->data;
    if (c->pr->stopping)
        return;
    if (status < 0) {
        client_fail(c, "connecting to %s: %s", c->pr->where, uv_strerror(status));
        return;
    }
    /* The probe sends only its handshake, but Nagle must not hold SUBSCRIBE back behind
     * the unacknowledged HELLO_WORLD. */
    uv_tcp_nodelay(&c->conn.tcp, 1);
    c->state = PC_HANDSHAKE;
    tf_me me;
    memset(&me, 0, sizeof(me));
    snprintf(me.name, sizeof(me.name), "takefill probe %u", c->idx);
    me.version[0] = 1;
    uint8_t buf[TF_ME_SIZE];
    if (tf_me_encode(&me, buf, sizeof(buf)) < 0 || tf_conn_start(&c->conn) < 0) {
        client_fail(c, "connection to %s failed at once", c->pr->where);
        return;
    }
    send_or_fail(c, TF_PKT_HELLO_WORLD, buf, sizeof(buf));
    uint8_t sub[16];
    long k = tf_subscribe_encode(c->pr->o.channel, 0, sub, sizeof(sub));
    if (k > 0 && !c->pr->stopping)
        send_or_fail(c, TF_PKT_SUBSCRIBE, sub, (size_t)k);
}

static int client_connect(probe *pr, pclient *c) {
    int r = tf_conn_init(&pr->loop, &c->conn, TF_TKFL_DEFAULT_MAX);
    if (r < 0)
        return r;
    c->conn_live = true;
    c->conn.data = c;
    c->conn.on_msg = on_msg;
    c->conn.on_end = on_end;
    c->conn.on_close = on_conn_closed;
    c->connect_req.data = c;
    r = uv_tcp_connect(&c->connect_req, &c->conn.tcp, (const struct sockaddr *)&pr->addr,
                       on_connect);
    if (r < 0)
        tf_conn_close(&c->conn);
    return r;
}

static void tick_fire(uv_timer_t *t) {
    probe *pr = t->data;
    uint64_t now = uv_hrtime();
    if (pr->o.seconds > 0 && pr->start_ns &&
        (double)(now - pr->start_ns) >= pr->o.seconds * 1e9) {
        stop(pr, TF_EXIT_OK);
        return;
    }
    uint64_t since = pr->last_frame_ns ? pr->last_frame_ns : pr->connect_ns;
    if (now - since >= STALL_NS) {
        tf_cli_error(CMD, "no frame from %s for %.0f s", pr->where, (double)STALL_NS / 1e9);
        stop(pr, TF_EXIT_FAIL);
    }
}

static void on_signal(uv_signal_t *s, int signum) {
    (void)signum;
    stop(s->data, TF_EXIT_OK);
}

/* ---- report ---- */

static void put_num(FILE *out, const char *key, double v) {
    if (isfinite(v))
        fprintf(out, ",\"%s\":%.3f", key, v);
    else
        fprintf(out, ",\"%s\":null", key);
}

static void report(probe *pr) {
    long n = pr->o.clients;
    size_t total = 0;
    for (long i = 0; i < n; i++)
        total += pr->cl[i].n_lat;
    if (total == 0) {
        /* Nothing arrived: the error that ended the probe says why; no table of NaNs. */
        if (pr->exit_code == TF_EXIT_OK)
            tf_cli_error(CMD, "no frame arrived");
        pr->exit_code = TF_EXIT_FAIL;
        return;
    }
    int64_t *all = malloc((total ? total : 1) * sizeof(*all));
    int64_t *ins = malloc((total ? total : 1) * sizeof(*ins));
    double *cp99 = calloc(n > 0 && n <= MAX_CLIENTS ? (size_t)n : 1, sizeof(*cp99));
    if (!all || !ins || !cp99) {
        tf_cli_error(CMD, "out of memory for the report");
        free(all);
        free(ins);
        free(cp99);
        pr->exit_code = TF_EXIT_FAIL;
        return;
    }
    size_t k = 0;
    for (long i = 0; i < n; i++) {
        pclient *c = &pr->cl[i];
        cp99[i] = NAN;
        if (c->n_lat == 0)
            continue;
        memcpy(all + k, c->lat, c->n_lat * sizeof(*all));
        memcpy(ins + k, c->inside, c->n_lat * sizeof(*ins));
        k += c->n_lat;
        qsort(c->lat, c->n_lat, sizeof(*c->lat), cmp_i64);
        cp99[i] = pct_us(c->lat, c->n_lat, 0.99);
    }
    qsort(all, total, sizeof(*all), cmp_i64);
    qsort(ins, total, sizeof(*ins), cmp_i64);
    double secs = pr->start_ns && pr->last_frame_ns > pr->start_ns
                      ? (double)(pr->last_frame_ns - pr->start_ns) / 1e9
                      : 0.0;
    double p50 = pct_us(all, total, 0.5), p99 = pct_us(all, total, 0.99);
    double mx = total ? (double)all[total - 1] / 1000.0 : NAN;
    double i50 = pct_us(ins, total, 0.5), i99 = pct_us(ins, total, 0.99);
    double imx = total ? (double)ins[total - 1] / 1000.0 : NAN;
    const char *chan = pr->o.channel ? "corrected" : "live";
    if (pr->o.json) {
        printf("{\"host\":\"%s\",\"channel\":\"%s\",\"clients\":%ld", pr->where, chan, n);
        put_num(stdout, "seconds", secs);
        printf(",\"frames_total\":%zu", total);
        put_num(stdout, "p50_us", p50);
        put_num(stdout, "p99_us", p99);
        put_num(stdout, "max_us", mx);
        put_num(stdout, "inside_p50_us", i50);
        put_num(stdout, "inside_p99_us", i99);
        put_num(stdout, "inside_max_us", imx);
        static const char *const arrays[] = {"frames", "lost", "dup", "client_p99_us"};
        for (int a = 0; a < 4; a++) {
            printf(",\"%s\":[", arrays[a]);
            for (long i = 0; i < n; i++) {
                const pclient *c = &pr->cl[i];
                if (i)
                    putchar(',');
                if (a == 0)
                    printf("%llu", (unsigned long long)c->frames);
                else if (a == 1)
                    printf("%llu", (unsigned long long)c->lost);
                else if (a == 2)
                    printf("%llu", (unsigned long long)c->dup);
                else if (isfinite(cp99[i]))
                    printf("%.3f", cp99[i]);
                else
                    printf("null");
            }
            putchar(']');
        }
        printf("}\n");
    } else {
        printf("probe %s, channel %s: %ld connection%s, %zu frames in %.1f s\n", pr->where,
               chan, n, n == 1 ? "" : "s", total, secs);
        printf("latency, sender arrival -> probe arrival (us): p50 %.1f  p99 %.1f  max %.1f\n",
               p50, p99, mx);
        printf("  of which inside the sender (tag 101 sent - recv): p50 %.1f  p99 %.1f  "
               "max %.1f\n",
               i50, i99, imx);
        printf("%6s %8s %6s %6s %10s\n", "conn", "frames", "lost", "dup", "p99_us");
        for (long i = 0; i < n; i++) {
            const pclient *c = &pr->cl[i];
            printf("%6ld %8llu %6llu %6llu %10.1f\n", i, (unsigned long long)c->frames,
                   (unsigned long long)c->lost, (unsigned long long)c->dup, cp99[i]);
        }
    }
    fflush(stdout);
    for (long i = 0; i < n; i++)
        if (pr->cl[i].frames == 0 && pr->exit_code == TF_EXIT_OK) {
            tf_cli_error(CMD, "connection %ld received no frame", i);
            pr->exit_code = TF_EXIT_FAIL;
        }
    free(all);
    free(ins);
    free(cp99);
}

static int probe_run(int argc, char **argv) {
    probe *pr = calloc(1, sizeof(*pr));
    if (!pr) {
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    int code = TF_EXIT_USAGE;
    if (parse_args(argc, argv, &pr->o) < 0)
        goto out;
    code = TF_EXIT_FAIL;
    int r = tf_net_addr(pr->o.host, pr->o.port, &pr->addr);
    if (r < 0) {
        tf_cli_error(CMD, "--connect %s:%d: %s", pr->o.host, pr->o.port, uv_strerror(r));
        goto out;
    }
    tf_net_format((const struct sockaddr *)&pr->addr, pr->where, sizeof(pr->where));
    pr->frame = tf_frame_new();
    /* parse_args bounds the count to 1..MAX_CLIENTS. */
    size_t n_cl =
        pr->o.clients > 0 && pr->o.clients <= MAX_CLIENTS ? (size_t)pr->o.clients : 1;
    pr->cl = calloc(n_cl, sizeof(*pr->cl));
    if (!pr->frame || !pr->cl || uv_loop_init(&pr->loop) < 0) {
        tf_cli_error(CMD, "out of memory");
        goto out;
    }
    signal(SIGPIPE, SIG_IGN);
    uv_timer_init(&pr->loop, &pr->tick);
    uv_signal_init(&pr->loop, &pr->sigint);
    uv_signal_init(&pr->loop, &pr->sigterm);
    pr->tick.data = pr->sigint.data = pr->sigterm.data = pr;
    uv_signal_start(&pr->sigint, on_signal, SIGINT);
    uv_signal_start(&pr->sigterm, on_signal, SIGTERM);
    pr->connect_ns = uv_hrtime();
    uv_timer_start(&pr->tick, tick_fire, TICK_MS, TICK_MS);
    for (long i = 0; i < pr->o.clients && !pr->stopping; i++) {
        pclient *c = &pr->cl[i];
        c->pr = pr;
        c->idx = (unsigned)i;
        if ((r = client_connect(pr, c)) < 0)
            client_fail(c, "connect: %s", uv_strerror(r));
    }
    uv_run(&pr->loop, UV_RUN_DEFAULT);
    if (uv_loop_close(&pr->loop) == UV_EBUSY) {
        uv_run(&pr->loop, UV_RUN_DEFAULT);
        uv_loop_close(&pr->loop);
    }
    code = pr->exit_code;
    if (!pr->out_of_memory) {
        report(pr);
        code = pr->exit_code;
    }
out:
    if (pr->cl)
        for (long i = 0; i < pr->o.clients; i++) {
            free(pr->cl[i].lat);
            free(pr->cl[i].inside);
        }
    free(pr->cl);
    tf_frame_free(pr->frame);
    free(pr);
    return code;
}

const tf_cmd tf_cmd_probe = {
    .name = "probe",
    .run = probe_run,
    .summary = "measure a takefill stream's latency with N subscribed connections",
    .usage = probe_usage,
};
