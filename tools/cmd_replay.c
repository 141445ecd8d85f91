/* takefill replay: serves a TRC or C3D take as a live marker stream over TKFL (TCP) and,
 * optionally, SDK2 (UDP requests + multicast frames). */
#include <errno.h>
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

#define CMD "replay"
/* A client whose unsent bytes pass this is cut off so it cannot hold memory for everyone. */
#define CLIENT_QUEUE_LIMIT ((size_t)64 << 20)
/* --max sends while every client has less than this queued in libuv. */
#define MAX_MODE_WATERMARK ((size_t)256 << 10)
/* Frames sent per loop turn (in one write per client) in --max mode, so reads and signals
 * still get their turn. */
#define MAX_MODE_BATCH TF_CONN_SENDV_MAX
/* How long a shutdown waits for a client to take its last bytes before closing anyway. */
#define LINGER_MS 2000
#define SDK2_PEERS 64
#define UP_AXIS_Z 2

typedef struct hide_spec {
    const char *text;  /* as given, for messages */
    char marker[256];
    double start, length;
    bool start_s, length_s; /* seconds (true) or frames */
} hide_spec;

typedef struct replay_opts {
    const char *file;
    char host[256];
    int port;
    double rate;  /* 0 = the take's */
    double speed;
    bool max, loop, sdk2;
    long wait_clients;
    int request_port;
    char group_host[64];
    int group_port;
    bool request_port_set, group_set;
    hide_spec *hides;
    size_t n_hides;
} replay_opts;

typedef struct replay replay;

typedef struct client {
    tf_conn conn;
    replay *rp;
    struct client *prev, *next;
    bool hello;   /* completed the handshake: receives frames */
} client;

typedef struct sdk2_peer {
    struct sockaddr_storage addr;
    bool used;
    bool greeted; /* has been sent HERE_I_AM */
    bool counted; /* its HELLO_WORLD counted towards --wait-clients */
} sdk2_peer;

struct replay {
    replay_opts o;
    uv_loop_t loop;
    uv_tcp_t server;
    uv_udp_t udp;
    uv_timer_t tick;
    uv_signal_t sigint, sigterm;
    bool have_udp, ending;
    uint64_t drain_start_ns; /* finish(): when the UDP drain began */
    struct sockaddr_storage tcp_bound, udp_bound, group;

    tf_take take;
    tf_defs defs;
    tf_frame *frame;
    double scale;       /* take units to millimetres */
    double rate;        /* pacing and GetContextFrameRate */
    double period_ns;   /* between frames at rate * speed */
    uint8_t me[TF_ME_SIZE];
    tf_msgbuf *defs_buf, *newest;

    bool playing;
    uint64_t start_ns;
    uint64_t sent;      /* frames sent so far = index of the next one */

    client *clients;
    uint64_t hellos, tcp_clients, dropped, sdk2_hellos;
    uint64_t udp_skipped, udp_errors;
    sdk2_peer peers[SDK2_PEERS];
    unsigned next_peer;
    uint8_t udp_rbuf[65536];
};

static const char replay_usage[] =
    "usage: takefill replay FILE [--listen HOST:PORT] [--rate HZ] [--speed X | --max] [--loop]\n"
    "                       [--hide MARKER@START+LENGTH ...] [--wait-clients N]\n"
    "                       [--sdk2 [--request-port P] [--group ADDR:PORT]]\n"
    "\n"
    "Serves a TRC or C3D take as a live marker stream, the way a capture host would, to any\n"
    "number of TCP clients speaking takefill's native framing (TKFL). Each client sends\n"
    "HELLO_WORLD and gets HERE_I_AM, BODYDEFS (one body per body of the take), then every\n"
    "FRAME_OF_DATA as it is played: markers in millimetres, missing markers as XEMPTY, a\n"
    "host timestamp (tag 101) on each frame. At the end of the take every connection is\n"
    "shut down cleanly and the command exits 0.\n"
    "\n"
    "options:\n"
    "  --listen HOST:PORT     TCP address (default 127.0.0.1:1510; port 0 picks a free one)\n"
    "  --rate HZ              pace frames at HZ instead of the take's rate\n"
    "  --speed X              play X times real time (default 1)\n"
    "  --max                  send as fast as the slowest client reads\n"
    "  --loop                 start over at the end; frame numbers keep counting up\n"
    "  --hide MARKER@START+LENGTH\n"
    "                         blank MARKER (\"Name\" or \"Body:Name\") over a span; START and\n"
    "                         LENGTH are seconds when they hold a '.' or end in 's'\n"
    "                         (RSHO@2.0+1.5, RSHO@2s+1s), frames when plain integers or\n"
    "                         ending in 'f' (RSHO@240+180); frames count from the take's\n"
    "                         first row (0), seconds from its start. Repeatable.\n"
    "  --wait-clients N       start playing when N clients have said HELLO_WORLD\n"
    "                         (default 1; 0 = at once; an SDK2 HELLO_WORLD counts too)\n"
    "  --sdk2                 also serve SDK2 over UDP: answer requests on the listen host at\n"
    "                         the request port and multicast frames to the group from the\n"
    "                         same socket\n"
    "  --request-port P       SDK2 request port (default 1510; 0 picks a free one)\n"
    "  --group ADDR:PORT      SDK2 frame group (default 225.1.1.1:1001)\n"
    "\n"
    "Once bound it prints \"listening tcp HOST:PORT\" on stdout, and with --sdk2 a second line\n"
    "\"listening sdk2 HOST:PORT group ADDR:PORT\". A client that sends garbage gets ERROR and\n"
    "is closed; a client more than 64 MiB behind is dropped and counted. A summary line goes\n"
    "to stderr at exit. SIGINT or SIGTERM ends the replay (exit 0).\n";

/* ---- option parsing ---- */

/* One START or LENGTH of --hide: seconds with '.' or a trailing 's', else frames. */
static int parse_hide_amount(const char *s, size_t n, double *ret, bool *ret_seconds) {
    char tmp[64];
    if (n == 0 || n >= sizeof(tmp))
        return TF_E_ARG;
    memcpy(tmp, s, n);
    tmp[n] = '\0';
    bool seconds = memchr(tmp, '.', n) != NULL;
    if (tmp[n - 1] == 's') {
        seconds = true;
        tmp[--n] = '\0';
    } else if (tmp[n - 1] == 'f') {
        if (seconds)
            return TF_E_ARG;
        tmp[--n] = '\0';
    }
    if (n == 0)
        return TF_E_ARG;
    if (seconds)
        return (*ret_seconds = true, tf_cli_parse_double(tmp, 0, 1e7, ret));
    long v;
    int r = tf_cli_parse_long(tmp, 0, 1000000000L, &v);
    if (r == 0) {
        *ret = (double)v;
        *ret_seconds = false;
    }
    return r;
}

static int parse_hide(const char *s, hide_spec *ret) {
    hide_spec h;
    memset(&h, 0, sizeof(h));
    h.text = s;
    const char *at = strrchr(s, '@');
    const char *plus = at ? strchr(at, '+') : NULL;
    if (!at || at == s || !plus || (size_t)(at - s) >= sizeof(h.marker))
        return TF_E_ARG;
    memcpy(h.marker, s, (size_t)(at - s));
    h.marker[at - s] = '\0';
    if (parse_hide_amount(at + 1, (size_t)(plus - at - 1), &h.start, &h.start_s) < 0 ||
        parse_hide_amount(plus + 1, strlen(plus + 1), &h.length, &h.length_s) < 0)
        return TF_E_ARG;
    *ret = h;
    return 0;
}

static int parse_args(int argc, char **argv, replay_opts *o) {
    memset(o, 0, sizeof(*o));
    snprintf(o->host, sizeof(o->host), "127.0.0.1");
    o->port = 1510;
    o->speed = 1;
    o->wait_clients = 1;
    o->request_port = 1510;
    snprintf(o->group_host, sizeof(o->group_host), "225.1.1.1");
    o->group_port = 1001;
    bool speed_set = false;
    o->hides = calloc((size_t)argc, sizeof(*o->hides));
    if (!o->hides)
        return TF_E_NOMEM;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v;
        bool err = false;
        if ((v = tf_cli_opt_value(CMD, argc, argv, &i, "--listen", &err))) {
            if (tf_cli_parse_hostport(v, o->host, sizeof(o->host), &o->port) < 0) {
                tf_cli_error(CMD, "--listen %s: expected HOST:PORT", v);
                return TF_E_ARG;
            }
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--rate", &err))) {
            if (tf_cli_parse_double(v, 1e-3, 1e6, &o->rate) < 0) {
                tf_cli_error(CMD, "--rate %s: expected a rate in Hz above 0", v);
                return TF_E_ARG;
            }
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--speed", &err))) {
            if (tf_cli_parse_double(v, 1e-3, 1e6, &o->speed) < 0) {
                tf_cli_error(CMD, "--speed %s: expected a factor above 0", v);
                return TF_E_ARG;
            }
            speed_set = true;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--hide", &err))) {
            if (parse_hide(v, &o->hides[o->n_hides]) < 0) {
                tf_cli_error(CMD,
                             "--hide %s: expected MARKER@START+LENGTH, e.g. RSHO@2.0+1.5 "
                             "(seconds) or RSHO@240+180 (frames)",
                             v);
                return TF_E_ARG;
            }
            o->n_hides++;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--wait-clients", &err))) {
            if (tf_cli_parse_long(v, 0, 100000, &o->wait_clients) < 0) {
                tf_cli_error(CMD, "--wait-clients %s: expected a count >= 0", v);
                return TF_E_ARG;
            }
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--request-port", &err))) {
            long p;
            if (tf_cli_parse_long(v, 0, 65535, &p) < 0) {
                tf_cli_error(CMD, "--request-port %s: expected a port 0..65535", v);
                return TF_E_ARG;
            }
            o->request_port = (int)p;
            o->request_port_set = true;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--group", &err))) {
            if (tf_cli_parse_hostport(v, o->group_host, sizeof(o->group_host),
                                      &o->group_port) < 0) {
                tf_cli_error(CMD, "--group %s: expected ADDR:PORT", v);
                return TF_E_ARG;
            }
            o->group_set = true;
        } else if (err) {
            return TF_E_ARG;
        } else if (strcmp(a, "--max") == 0) {
            o->max = true;
        } else if (strcmp(a, "--loop") == 0) {
            o->loop = true;
        } else if (strcmp(a, "--sdk2") == 0) {
            o->sdk2 = true;
        } else if (a[0] == '-' && a[1] != '\0') {
            tf_cli_error(CMD, "unknown option %s (takefill help replay)", a);
            return TF_E_ARG;
        } else if (o->file) {
            tf_cli_error(CMD, "one take file only (got %s and %s)", o->file, a);
            return TF_E_ARG;
        } else {
            o->file = a;
        }
    }
    if (!o->file) {
        tf_cli_error(CMD, "no take file given (takefill help replay)");
        return TF_E_ARG;
    }
    if (o->max && speed_set) {
        tf_cli_error(CMD, "--speed and --max exclude each other");
        return TF_E_ARG;
    }
    if ((o->request_port_set || o->group_set) && !o->sdk2) {
        tf_cli_error(CMD, "--request-port and --group need --sdk2");
        return TF_E_ARG;
    }
    return 0;
}

/* ---- the take ---- */

static double units_to_mm(const char *units, bool *ret_known) {
    static const struct {
        const char *name;
        double mm;
    } table[] = {{"mm", 1}, {"", 1}, {"m", 1000}, {"cm", 10}, {"dm", 100}, {"in", 25.4}};
    *ret_known = true;
    for (size_t i = 0; i < sizeof(table) / sizeof(table[0]); i++)
        if (strcasecmp(units, table[i].name) == 0)
            return table[i].mm;
    *ret_known = false;
    return 1;
}

/* A marker given as "Name" must belong to one body only; "Body:Name" picks the body. Take
 * files can repeat a label inside one body (4-character C3D labels do); the first one is
 * meant then, as tf_take_find() has it, and *ret_dups says how many share the name. */
static long find_marker(const tf_take *t, const char *name, bool *ret_ambiguous,
                        int *ret_dups) {
    *ret_ambiguous = false;
    *ret_dups = 0;
    long m = tf_take_find(t, name);
    if (m < 0)
        return m;
    const char *colon = strchr(name, ':');
    const char *mname = colon ? colon + 1 : name;
    uint32_t own = tf_take_body_of(t, (uint32_t)m);
    for (uint32_t b = 0; b < t->n_bodies; b++) {
        const tf_take_body *tb = &t->bodies[b];
        if (colon && b != own)
            continue;
        for (uint32_t i = tb->first; i < tb->first + tb->count; i++) {
            if (!t->names[i] || strcmp(t->names[i], mname) != 0)
                continue;
            if (b == own)
                (*ret_dups)++;
            else
                *ret_ambiguous = true;
        }
    }
    return m;
}

static int apply_hides(replay *rp) {
    tf_take *t = &rp->take;
    double file_rate = t->rate_hz > 0 ? t->rate_hz : rp->rate;
    for (size_t i = 0; i < rp->o.n_hides; i++) {
        const hide_spec *h = &rp->o.hides[i];
        bool ambiguous;
        int dups;
        long m = find_marker(t, h->marker, &ambiguous, &dups);
        if (m < 0) {
            tf_cli_error(CMD, "--hide %s: no marker '%s' in %s", h->text, h->marker, rp->o.file);
            return TF_E_ARG;
        }
        if (ambiguous) {
            tf_cli_error(CMD, "--hide %s: '%s' is in more than one body; write Body:%s",
                         h->text, h->marker, h->marker);
            return TF_E_ARG;
        }
        if (dups > 1)
            fprintf(stderr,
                    "takefill %s: --hide %s: %d markers are named '%s'; hiding the first\n", CMD,
                    h->text, dups, h->marker);
        double start = h->start_s ? round(h->start * file_rate) : h->start;
        double len = h->length_s ? round(h->length * file_rate) : h->length;
        if (len < 1 || start + len > t->n_frames) {
            tf_cli_error(CMD,
                         "--hide %s: span of frames %.0f..%.0f is outside the take "
                         "(frames 0..%u, %.3f s at %g Hz) or empty",
                         h->text, start, start + len - 1, t->n_frames ? t->n_frames - 1 : 0,
                         t->n_frames / file_rate, file_rate);
            return TF_E_ARG;
        }
        for (uint32_t f = (uint32_t)start; f < (uint32_t)(start + len); f++) {
            float *p = tf_take_at(t, f, (uint32_t)m);
            p[0] = p[1] = p[2] = NAN;
        }
    }
    return 0;
}

static int build_defs(replay *rp) {
    const tf_take *t = &rp->take;
    uint32_t nb = t->n_bodies;
    const char **bnames = calloc(nb ? nb : 1, sizeof(*bnames));
    uint32_t *counts = calloc(nb ? nb : 1, sizeof(*counts));
    const char *const **lists = calloc(nb ? nb : 1, sizeof(*lists));
    int r = (!bnames || !counts || !lists) ? TF_E_NOMEM : 0;
    for (uint32_t b = 0; r == 0 && b < nb; b++) {
        bnames[b] = t->bodies[b].name;
        counts[b] = t->bodies[b].count;
        lists[b] = (const char *const *)(t->names + t->bodies[b].first);
    }
    if (r == 0)
        r = tf_defs_build(&rp->defs, nb, bnames, counts, lists);
    free(bnames);
    free(counts);
    free(lists);
    return r;
}

/* Frame `index` of the stream (row index % n_frames) into rp->frame, then encoded. */
static int encode_frame(replay *rp, uint64_t index, tf_msgbuf **ret_buf) {
    const tf_take *t = &rp->take;
    tf_frame *f = rp->frame;
    uint32_t row = (uint32_t)(index % t->n_frames);
    /* Frame numbers keep counting up across loops; unsigned arithmetic wraps instead of
     * overflowing after years of looping. */
    f->iframe = (int32_t)(uint32_t)((uint32_t)t->first_frame + (uint32_t)index);
    for (uint32_t b = 0; b < t->n_bodies; b++) {
        const tf_take_body *tb = &t->bodies[b];
        float *dst = f->bodies[b].xyz;
        for (uint32_t j = 0; j < tb->count; j++) {
            const float *src = tf_take_at(t, row, tb->first + j);
            for (int k = 0; k < 3; k++)
                dst[3 * j + k] = rp->scale == 1 ? src[k] : (float)(src[k] * rp->scale);
        }
    }
    f->recv_ns = f->sent_ns = uv_hrtime();
    return tf_msgbuf_frame(f, ret_buf);
}

/* ---- fan-out and pacing ---- */

static void finish(replay *rp);

static void drop_client(client *c, const char *why) {
    replay *rp = c->rp;
    rp->dropped++;
    tf_conn_send_error(&c->conn, TF_E_TOO_LARGE, "%s", why);
    tf_conn_shutdown(&c->conn, LINGER_MS);
}

/* Sends the next n frames (n <= MAX_MODE_BATCH; fewer at the end of a take that does not
 * loop) to every client in one write each, and multicasts each. */
static void send_frames(replay *rp, uint32_t n) {
    tf_msgbuf *bufs[MAX_MODE_BATCH];
    if (!rp->o.loop && n > rp->take.n_frames - rp->sent)
        n = (uint32_t)(rp->take.n_frames - rp->sent);
    if (n == 0 || n > MAX_MODE_BATCH)
        return;
    for (uint32_t k = 0; k < n; k++) {
        int r = encode_frame(rp, rp->sent + k, &bufs[k]);
        if (r < 0) {
            tf_cli_error(CMD, "encoding frame %llu: %s", (unsigned long long)(rp->sent + k),
                         tf_strerror(r));
            while (k > 0)
                tf_msgbuf_unref(bufs[--k]);
            finish(rp);
            return;
        }
    }
    tf_msgbuf_unref(rp->newest);
    rp->newest = tf_msgbuf_ref(bufs[n - 1]);
    for (client *c = rp->clients, *next; c; c = next) {
        next = c->next;
        if (!c->hello || !tf_conn_usable(&c->conn))
            continue;
        if (tf_conn_sendv(&c->conn, TF_PKT_FRAME_OF_DATA, bufs, n) < 0)
            continue;
        if (tf_conn_queue(&c->conn) > CLIENT_QUEUE_LIMIT)
            drop_client(c, "client too slow: more than 64 MiB queued");
    }
    for (uint32_t k = 0; rp->have_udp && k < n; k++) {
        /* Datagrams the kernel cannot take yet wait in libuv; past the limit a frame is
         * not multicast at all (and counted), as a lossy medium would lose it. */
        if (uv_udp_get_send_queue_size(&rp->udp) > CLIENT_QUEUE_LIMIT) {
            rp->udp_skipped++;
            continue;
        }
        int r = tf_udp_send(&rp->udp, (const struct sockaddr *)&rp->group,
                            TF_PKT_FRAME_OF_DATA, bufs[k]);
        if (r < 0 && rp->udp_errors++ == 0)
            tf_cli_error(CMD, "multicast send: %s", uv_strerror(r));
    }
    for (uint32_t k = 0; k < n; k++)
        tf_msgbuf_unref(bufs[k]);
    rp->sent += n;
    if (!rp->o.loop && rp->sent >= rp->take.n_frames)
        finish(rp);
}

static bool backpressured(const replay *rp) {
    if (rp->have_udp && uv_udp_get_send_queue_size(&rp->udp) > MAX_MODE_WATERMARK)
        return true;
    for (const client *c = rp->clients; c; c = c->next)
        if (c->hello && tf_conn_usable(&c->conn) && tf_conn_queue(&c->conn) > MAX_MODE_WATERMARK)
            return true;
    return false;
}

static void tick(uv_timer_t *t);

static void pump(replay *rp) {
    if (!rp->playing || rp->ending)
        return;
    if (rp->o.max) {
        if (backpressured(rp)) {
            /* Waiting for the slowest reader: look again in a millisecond. */
            uv_timer_start(&rp->tick, tick, 1, 0);
            return;
        }
        /* One write of MAX_MODE_BATCH frames per client: one system call, not 64. */
        send_frames(rp, MAX_MODE_BATCH);
        /* A 0 ms timer re-armed from its own callback runs again in the same loop pass
         * (libuv 1.44), so with no backpressure this starves reads and signals until the
         * take ends; a uv_idle handle instead showed rare stalls of the write queue. Known,
         * left for issue 6. */
        if (!rp->ending)
            uv_timer_start(&rp->tick, tick, 0, 0);
        return;
    }
    /* Drift-free pacing: frame i is due at start + i * period on the monotonic clock, so
     * a late wake-up sends what is due and never shifts the later frames. */
    uint64_t now = uv_hrtime();
    for (;;) {
        uint64_t due = rp->start_ns + (uint64_t)llround((double)rp->sent * rp->period_ns);
        if (due > now) {
            uint64_t ms = (due - now + 999999) / 1000000;
            /* Timers count from the loop's cached time; refresh it so the wait is measured
             * from now. */
            uv_update_time(&rp->loop);
            uv_timer_start(&rp->tick, tick, ms, 0);
            return;
        }
        send_frames(rp, 1);
        if (rp->ending)
            return;
    }
}

static void tick(uv_timer_t *t) { pump(t->data); }

static void maybe_start(replay *rp) {
    if (rp->playing || rp->ending || rp->hellos < (uint64_t)rp->o.wait_clients)
        return;
    rp->playing = true;
    rp->start_ns = uv_hrtime();
    rp->sent = 0;
    pump(rp);
}

/* ---- requests (both framings) ---- */

/* The answer to one GENERAL_REQUEST (protocol.md "Requests answered"): a type and either 4
 * bytes in out (*ret_n) or, for GetFrameOfData, a new reference to the newest frame in
 * *ret_buf. */
static uint16_t general_reply(replay *rp, const uint8_t *p, size_t n, uint8_t out[4],
                              size_t *ret_n, tf_msgbuf **ret_buf) {
    const tf_host_info host = {(float)rp->rate, 0.0f, 16, UP_AXIS_Z, 1.0f};
    uint16_t t = tf_general_answer(&host, p, n, out, ret_n);
    *ret_buf = t == TF_PKT_FRAME_OF_DATA ? tf_msgbuf_ref(rp->newest) : NULL;
    return t;
}

/* ---- TCP clients ---- */

static void client_closed(tf_conn *conn) {
    client *c = conn->data;
    replay *rp = c->rp;
    if (c->prev)
        c->prev->next = c->next;
    else
        rp->clients = c->next;
    if (c->next)
        c->next->prev = c->prev;
    free(c);
}

static void client_garbage(client *c, int code, const char *what, const char *detail,
                           uint64_t offset) {
    tf_conn_send_error(&c->conn, code, "%s at stream offset %llu: %s", what,
                       (unsigned long long)offset, detail);
    tf_conn_shutdown(&c->conn, LINGER_MS);
}

static void client_msg(tf_conn *conn, const tf_tkfl_msg *m) {
    client *c = conn->data;
    replay *rp = c->rp;
    const uint8_t *p = m->payload;
    size_t n = m->hdr.length;
    /* The offset of this message's header in the client's stream, for error texts. */
    uint64_t at = conn->dec.stream_offset - TF_TKFL_HDR - n;
    tf_decode_err err = {0, 0};
    switch (m->hdr.type) {
    case TF_PKT_HELLO_WORLD: {
        tf_me me;
        int r = tf_me_decode(&me, p, n, &err);
        if (r < 0) {
            client_garbage(c, r, "bad HELLO_WORLD", tf_strerror(r), at + TF_TKFL_HDR + err.offset);
            return;
        }
        tf_conn_send_bytes(conn, TF_PKT_HERE_I_AM, rp->me, sizeof(rp->me));
        tf_conn_send(conn, TF_PKT_BODYDEFS, rp->defs_buf);
        if (!c->hello) {
            c->hello = true;
            rp->hellos++;
            rp->tcp_clients++;
            maybe_start(rp);
        }
        break;
    }
    case TF_PKT_ARE_YOU_THERE:
        tf_conn_send_bytes(conn, TF_PKT_HERE_I_AM, rp->me, sizeof(rp->me));
        break;
    case TF_PKT_REQUEST_BODYDEFS:
        tf_conn_send(conn, TF_PKT_BODYDEFS, rp->defs_buf);
        break;
    case TF_PKT_REQUEST_FRAME:
        tf_conn_send(conn, TF_PKT_FRAME_OF_DATA, rp->newest);
        break;
    case TF_PKT_GENERAL_REQUEST: {
        uint8_t out[4];
        size_t on;
        tf_msgbuf *buf;
        uint16_t type = general_reply(rp, p, n, out, &on, &buf);
        if (buf)
            tf_conn_send(conn, type, buf);
        else
            tf_conn_send_bytes(conn, type, out, on);
        tf_msgbuf_unref(buf);
        break;
    }
    case TF_PKT_SUBSCRIBE: {
        uint32_t ch, fl;
        int r = tf_subscribe_decode(&ch, &fl, p, n, &err);
        if (r < 0)
            client_garbage(c, r, "bad SUBSCRIBE", tf_strerror(r), at + TF_TKFL_HDR + err.offset);
        /* A replay has one channel; a valid SUBSCRIBE changes nothing. */
        break;
    }
    case TF_PKT_HEARTBEAT:
    case TF_PKT_PUSH_BASEPOSITION:
    case TF_PKT_COMMENT:
        break;
    default:
        tf_conn_send(conn, TF_PKT_UNRECOGNIZED_COMMAND, NULL);
        break;
    }
}

static void client_end(tf_conn *conn, int status, const tf_decode_err *err) {
    client *c = conn->data;
    if (err) {
        client_garbage(c, status, "bad TKFL stream", tf_strerror(status), err->offset);
        return;
    }
    /* The client left (or its socket failed): nothing more can be delivered. */
    tf_conn_close(conn);
}

static void on_connection(uv_stream_t *srv, int status) {
    replay *rp = srv->data;
    if (status < 0) {
        tf_cli_error(CMD, "accept: %s", uv_strerror(status));
        return;
    }
    client *c = calloc(1, sizeof(*c));
    if (!c)
        return;
    if (tf_conn_init(&rp->loop, &c->conn, TF_TKFL_DEFAULT_MAX) < 0) {
        free(c);
        return;
    }
    c->rp = rp;
    c->conn.data = c;
    c->conn.on_msg = client_msg;
    c->conn.on_end = client_end;
    c->conn.on_close = client_closed;
    c->next = rp->clients;
    if (rp->clients)
        rp->clients->prev = c;
    rp->clients = c;
    if (uv_accept(srv, (uv_stream_t *)&c->conn.tcp) < 0 || rp->ending ||
        tf_conn_start(&c->conn) < 0)
        tf_conn_close(&c->conn);
}

/* ---- SDK2 over UDP ---- */

static sdk2_peer *peer_find(replay *rp, const struct sockaddr *addr, bool add) {
    for (unsigned i = 0; i < SDK2_PEERS; i++) {
        const struct sockaddr *known = (const struct sockaddr *)&rp->peers[i].addr;
        if (rp->peers[i].used && tf_net_same_addr(known, addr))
            return &rp->peers[i];
    }
    if (!add)
        return NULL;
    /* A small table, oldest entry replaced: forgetting a peer costs it one unasked
     * HERE_I_AM, never a missing reply. */
    sdk2_peer *p = &rp->peers[rp->next_peer++ % SDK2_PEERS];
    memset(p, 0, sizeof(*p));
    p->used = true;
    memcpy(&p->addr, addr,
           addr->sa_family == AF_INET6 ? sizeof(struct sockaddr_in6) : sizeof(struct sockaddr_in));
    return p;
}

static void udp_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
    replay *rp = h->data;
    *buf = uv_buf_init((char *)rp->udp_rbuf, sizeof(rp->udp_rbuf));
}

static void udp_recv(uv_udp_t *udp, ssize_t nread, const uv_buf_t *buf,
                     const struct sockaddr *addr, unsigned flags) {
    replay *rp = udp->data;
    if (nread <= 0 || !addr || (flags & UV_UDP_PARTIAL) || rp->ending)
        return;
    uint16_t type;
    const uint8_t *p;
    size_t n;
    tf_decode_err err;
    if (tf_sdk2_dgram_decode((const uint8_t *)buf->base, (size_t)nread, &type, &p, &n, &err) < 0)
        return; /* a malformed datagram is dropped; UDP has no one to tell */
    sdk2_peer *peer = peer_find(rp, addr, true);
    /* A stock client drops every frame until it has seen HERE_I_AM; one whose HELLO_WORLD
     * was lost gets an unasked one (safe) before the answer to its first request. */
    if (!peer->greeted && type != TF_PKT_HELLO_WORLD && type != TF_PKT_ARE_YOU_THERE) {
        tf_udp_send_bytes(udp, addr, TF_PKT_HERE_I_AM, rp->me, sizeof(rp->me));
        peer->greeted = true;
    }
    /* Exactly one reply per request (PUSH_BASEPOSITION: none): the stock client pairs
     * each request with the next reply. */
    switch (type) {
    case TF_PKT_HELLO_WORLD:
        tf_udp_send_bytes(udp, addr, TF_PKT_HERE_I_AM, rp->me, sizeof(rp->me));
        peer->greeted = true;
        if (!peer->counted) {
            peer->counted = true;
            rp->sdk2_hellos++;
            rp->hellos++;
            maybe_start(rp);
        }
        break;
    case TF_PKT_ARE_YOU_THERE:
        tf_udp_send_bytes(udp, addr, TF_PKT_HERE_I_AM, rp->me, sizeof(rp->me));
        peer->greeted = true;
        break;
    case TF_PKT_REQUEST_BODYDEFS:
        tf_udp_send(udp, addr, TF_PKT_BODYDEFS, rp->defs_buf);
        break;
    case TF_PKT_REQUEST_FRAME:
        tf_udp_send(udp, addr, TF_PKT_FRAME_OF_DATA, rp->newest);
        break;
    case TF_PKT_GENERAL_REQUEST: {
        uint8_t out[4];
        size_t on;
        tf_msgbuf *b;
        uint16_t rtype = general_reply(rp, p, n, out, &on, &b);
        if (b)
            tf_udp_send(udp, addr, rtype, b);
        else
            tf_udp_send_bytes(udp, addr, rtype, out, on);
        tf_msgbuf_unref(b);
        break;
    }
    case TF_PKT_PUSH_BASEPOSITION:
        break;
    default:
        tf_udp_send(udp, addr, TF_PKT_UNRECOGNIZED_COMMAND, NULL);
        break;
    }
}

static int start_sdk2(replay *rp) {
    int r = uv_udp_init(&rp->loop, &rp->udp);
    if (r < 0)
        return r;
    rp->have_udp = true;
    rp->udp.data = rp;
    r = tf_net_udp_bind(&rp->udp, rp->o.host, rp->o.request_port, &rp->udp_bound);
    if (r < 0) {
        tf_cli_error(CMD, "sdk2: binding %s:%d: %s", rp->o.host, rp->o.request_port,
                     uv_strerror(r));
        return r;
    }
    r = tf_net_addr(rp->o.group_host, rp->o.group_port, &rp->group);
    if (r == 0 && rp->group.ss_family != rp->udp_bound.ss_family)
        r = UV_EAFNOSUPPORT;
    if (r < 0) {
        tf_cli_error(CMD, "sdk2: group %s:%d: %s", rp->o.group_host, rp->o.group_port,
                     uv_strerror(r));
        return r;
    }
    /* Frames leave through the listen address's interface (127.0.0.1 for loopback), so
     * receivers that join there hear them; "any" leaves the choice to the kernel. */
    char ifname[64];
    if (rp->udp_bound.ss_family == AF_INET) {
        uv_ip4_name((const struct sockaddr_in *)&rp->udp_bound, ifname, sizeof(ifname));
        if (strcmp(ifname, "0.0.0.0") != 0) {
            r = uv_udp_set_multicast_interface(&rp->udp, ifname);
            if (r < 0) {
                tf_cli_error(CMD, "sdk2: multicast interface %s: %s", ifname, uv_strerror(r));
                return r;
            }
        }
    }
    r = uv_udp_set_multicast_loop(&rp->udp, 1);
    if (r == 0)
        r = uv_udp_recv_start(&rp->udp, udp_alloc, udp_recv);
    if (r < 0)
        tf_cli_error(CMD, "sdk2: %s", uv_strerror(r));
    return r;
}

/* ---- life cycle ---- */

static void close_handle(uv_handle_t *h) {
    if (!uv_is_closing(h))
        uv_close(h, NULL);
}

/* Closing a UDP handle cancels the datagrams still queued in libuv, which would lose the
 * take's last frames: the tick timer waits (at most LINGER_MS) for the queue to drain. */
static void drain_udp(uv_timer_t *t) {
    replay *rp = t->data;
    if (uv_udp_get_send_queue_count(&rp->udp) > 0 &&
        uv_hrtime() - rp->drain_start_ns < (uint64_t)LINGER_MS * 1000000u)
        return;
    uv_timer_stop(&rp->tick);
    close_handle((uv_handle_t *)&rp->tick);
    close_handle((uv_handle_t *)&rp->udp);
}

/* Ends the replay: every client is shut down cleanly (its queued frames still go out),
 * every handle closes, and uv_run returns once they are gone. */
static void finish(replay *rp) {
    if (rp->ending)
        return;
    rp->ending = true;
    rp->playing = false;
    uv_timer_stop(&rp->tick);
    close_handle((uv_handle_t *)&rp->server);
    close_handle((uv_handle_t *)&rp->sigint);
    close_handle((uv_handle_t *)&rp->sigterm);
    if (rp->have_udp) {
        rp->drain_start_ns = uv_hrtime();
        uv_timer_start(&rp->tick, drain_udp, 0, 1);
    } else {
        close_handle((uv_handle_t *)&rp->tick);
    }
    for (client *c = rp->clients; c; c = c->next)
        tf_conn_shutdown(&c->conn, LINGER_MS);
}

static void on_signal(uv_signal_t *s, int signum) { finish(s->data); }

static int prepare(replay *rp) {
    int r = tf_cli_load_take(CMD, rp->o.file, &rp->take);
    if (r < 0)
        return TF_EXIT_FAIL;
    tf_take *t = &rp->take;
    if (t->n_frames == 0 || t->n_bodies == 0 || t->n_markers == 0) {
        tf_cli_error(CMD, "%s: the take has no frames or no markers", rp->o.file);
        return TF_EXIT_FAIL;
    }
    rp->rate = rp->o.rate > 0 ? rp->o.rate : t->rate_hz;
    if (!(rp->rate > 0)) {
        tf_cli_error(CMD, "%s: the take gives no frame rate; pass --rate HZ", rp->o.file);
        return TF_EXIT_USAGE;
    }
    rp->period_ns = 1e9 / (rp->rate * rp->o.speed);
    bool known;
    rp->scale = units_to_mm(t->units, &known);
    if (!known)
        fprintf(stderr, "takefill %s: %s: unknown units '%s', sent as millimetres\n", CMD,
                rp->o.file, t->units);
    if (apply_hides(rp) < 0)
        return TF_EXIT_USAGE;
    r = build_defs(rp);
    if (r < 0) {
        tf_cli_error(CMD, "%s: bodies: %s", rp->o.file, tf_strerror(r));
        return TF_EXIT_FAIL;
    }
    rp->frame = tf_frame_new();
    if (!rp->frame || tf_frame_shape(rp->frame, &rp->defs) < 0) {
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    rp->frame->has_trailer = true;
    rp->frame->reserved = 0;
    rp->frame->delay = 0;
    rp->frame->tags = TF_HAS_HOST_TS;
    tf_me me;
    memset(&me, 0, sizeof(me));
    snprintf(me.name, sizeof(me.name), "takefill replay");
    me.version[0] = 1;
    if (tf_me_encode(&me, rp->me, sizeof(rp->me)) < 0)
        return TF_EXIT_FAIL;
    r = tf_msgbuf_defs(&rp->defs, &rp->defs_buf);
    /* Every frame of the take has the same size (missing markers are XEMPTY), so the first
     * one tells whether the stream fits an SDK2 datagram. It also answers requests that
     * arrive before playback starts. */
    if (r == 0)
        r = encode_frame(rp, 0, &rp->newest);
    if (r < 0) {
        tf_cli_error(CMD, "%s: encoding: %s", rp->o.file, tf_strerror(r));
        return TF_EXIT_FAIL;
    }
    if (rp->o.sdk2 && (rp->newest->len > TF_SDK2_MAX_PAYLOAD ||
                       rp->defs_buf->len > TF_SDK2_MAX_PAYLOAD)) {
        tf_cli_error(CMD,
                     "%s: a frame (%zu bytes) or BODYDEFS (%zu bytes) is over the SDK2 "
                     "datagram limit of %d bytes",
                     rp->o.file, rp->newest->len, rp->defs_buf->len, TF_SDK2_MAX_PAYLOAD);
        return TF_EXIT_FAIL;
    }
    if (rp->newest->len > TF_TKFL_DEFAULT_MAX)
        fprintf(stderr,
                "takefill %s: frames are %zu bytes, over the 1 MiB receivers accept by "
                "default\n",
                CMD, rp->newest->len);
    return TF_EXIT_OK;
}

static int start_network(replay *rp) {
    int r = tf_net_tcp_listen(&rp->server, rp->o.host, rp->o.port, on_connection, &rp->tcp_bound);
    if (r < 0) {
        tf_cli_error(CMD, "listening on %s:%d: %s", rp->o.host, rp->o.port, uv_strerror(r));
        return TF_EXIT_FAIL;
    }
    if (rp->o.sdk2 && start_sdk2(rp) < 0)
        return TF_EXIT_FAIL;
    char a[96], b[96];
    tf_net_format((const struct sockaddr *)&rp->tcp_bound, a, sizeof(a));
    printf("listening tcp %s\n", a);
    if (rp->o.sdk2) {
        tf_net_format((const struct sockaddr *)&rp->udp_bound, a, sizeof(a));
        tf_net_format((const struct sockaddr *)&rp->group, b, sizeof(b));
        printf("listening sdk2 %s group %s\n", a, b);
    }
    fflush(stdout);
    uv_signal_start(&rp->sigint, on_signal, SIGINT);
    uv_signal_start(&rp->sigterm, on_signal, SIGTERM);
    return TF_EXIT_OK;
}

static int replay_run(int argc, char **argv) {
    replay *rp = calloc(1, sizeof(*rp));
    if (!rp) {
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    int code = TF_EXIT_USAGE;
    tf_take_init(&rp->take);
    tf_defs_init(&rp->defs);
    if (parse_args(argc, argv, &rp->o) < 0)
        goto out_opts;
    code = prepare(rp);
    if (code != TF_EXIT_OK)
        goto out_take;
    /* A client that vanishes mid-write must cost an EPIPE, not the process. */
    signal(SIGPIPE, SIG_IGN);
    code = TF_EXIT_FAIL;
    if (uv_loop_init(&rp->loop) < 0)
        goto out_take;
    uv_tcp_init(&rp->loop, &rp->server);
    uv_timer_init(&rp->loop, &rp->tick);
    uv_signal_init(&rp->loop, &rp->sigint);
    uv_signal_init(&rp->loop, &rp->sigterm);
    rp->server.data = rp->tick.data = rp->sigint.data = rp->sigterm.data = rp;
    code = start_network(rp);
    if (code == TF_EXIT_OK)
        maybe_start(rp);
    else
        finish(rp);
    uv_run(&rp->loop, UV_RUN_DEFAULT);
    if (code == TF_EXIT_OK) {
        fprintf(stderr, "takefill %s: sent %llu frames; %llu tcp clients (%llu dropped)", CMD,
                (unsigned long long)rp->sent, (unsigned long long)rp->tcp_clients,
                (unsigned long long)rp->dropped);
        if (rp->o.sdk2)
            fprintf(stderr, "; %llu sdk2 peers, %llu frames not multicast",
                    (unsigned long long)rp->sdk2_hellos,
                    (unsigned long long)(rp->udp_skipped + rp->udp_errors));
        fputc('\n', stderr);
    }
    if (uv_loop_close(&rp->loop) == UV_EBUSY) {
        uv_run(&rp->loop, UV_RUN_DEFAULT);
        uv_loop_close(&rp->loop);
    }
out_take:
    tf_msgbuf_unref(rp->newest);
    tf_msgbuf_unref(rp->defs_buf);
    tf_frame_free(rp->frame);
    tf_defs_done(&rp->defs);
    tf_take_done(&rp->take);
out_opts:
    free(rp->o.hides);
    free(rp);
    return code;
}

const tf_cmd tf_cmd_replay = {
    .name = "replay",
    .run = replay_run,
    .summary = "serve a take as a live marker stream (TKFL over TCP, SDK2 over UDP)",
    .usage = replay_usage,
};
