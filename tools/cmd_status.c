/* takefill status: asks takefilld over its control socket and prints a readable summary,
 * the raw JSON reply, or a view refreshed once a second. */
#include <errno.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include <cjson/cJSON.h>

#include "cli.h"

#define CMD "status"
/* A reply that has not arrived in this time means the daemon is stuck. */
#define REPLY_TIMEOUT_MS 5000
/* Replies longer than this are refused: the daemon never sends one, a wrong peer might. */
#define MAX_REPLY (64u * 1024u * 1024u)
/* Spans remembered for the --watch view on a terminal. */
#define WATCH_SPANS 10

static const char status_usage[] =
    "usage: takefill status [--socket PATH] [--json] [--watch] [--section NAME]\n"
    "\n"
    "Asks takefilld over its control socket (one JSON request per line, one JSON reply per\n"
    "line) and prints a summary: the server's version and uptime; the upstream's mode,\n"
    "address, state, rate, last frame age, reconnects and decode errors; the ring of each\n"
    "body; open and closed spans with their length histogram; the fill (method, jobs, what\n"
    "filled the gaps, compute time, delay from a gap's close to its corrected release, the\n"
    "solo take of each body and why it is off when it is); the clients; and every counter\n"
    "that is not zero, with what it counts.\n"
    "\n"
    "options:\n"
    "  --socket PATH    the control socket (default $RUNTIME_DIRECTORY/takefilld.sock when\n"
    "                   RUNTIME_DIRECTORY is set, else /run/takefill/takefilld.sock)\n"
    "  --json           print the daemon's reply as it came: one JSON object per line\n"
    "  --watch          refresh once a second until interrupted (the screen is redrawn on a\n"
    "                   terminal; otherwise one line a second), and print each span once it is\n"
    "                   final: filled (by which method, how long after it closed) or\n"
    "                   released unfilled (why)\n"
    "  --section NAME   only that section: server, upstream, ring, spans, fill, clients,\n"
    "                   config, counters\n"
    "\n"
    "Exit status: 0; 1 when no daemon answers at the socket or it refuses the request;\n"
    "2 on bad usage.\n";

typedef struct status_opts {
    char path[sizeof(((struct sockaddr_un *)0)->sun_path)];
    bool json, watch;
    const char *section;
} status_opts;

/* A connection to the control socket with the bytes read past the last whole line. */
typedef struct ctl_conn {
    int fd;
    const char *path;
    char *buf;
    size_t len, cap;
    size_t line_len; /* the line handed out by conn_line(), consumed by the next call */
} ctl_conn;

/* ---- the socket ---- */

/* The daemon's own rule (daemon/control.c), for when neither --socket nor a config says
 * otherwise. */
static int default_path(char *out, size_t cap) {
    const char *rt = getenv("RUNTIME_DIRECTORY");
    int n;
    if (rt && rt[0] && rt[0] != ':')
        n = snprintf(out, cap, "%.*s/takefilld.sock", (int)strcspn(rt, ":"), rt);
    else
        n = snprintf(out, cap, "/run/takefill/takefilld.sock");
    return n < 0 || (size_t)n >= cap ? -1 : 0;
}

static int conn_open(ctl_conn *c, const char *path) {
    memset(c, 0, sizeof(*c));
    c->fd = -1;
    c->path = path;
    int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (fd < 0) {
        tf_cli_error(CMD, "socket: %s", strerror(errno));
        return -1;
    }
    struct sockaddr_un sa;
    memset(&sa, 0, sizeof(sa));
    sa.sun_family = AF_UNIX;
    memcpy(sa.sun_path, path, strlen(path) + 1);
    if (connect(fd, (struct sockaddr *)&sa, sizeof(sa)) < 0) {
        tf_cli_error(CMD, "no takefilld at %s (connect: %s)", path, strerror(errno));
        close(fd);
        return -1;
    }
    c->fd = fd;
    return 0;
}

static void conn_close(ctl_conn *c) {
    if (c->fd >= 0)
        close(c->fd);
    free(c->buf);
    memset(c, 0, sizeof(*c));
    c->fd = -1;
}

static int conn_send(ctl_conn *c, const char *line) {
    size_t n = strlen(line), off = 0;
    while (off < n) {
        /* MSG_NOSIGNAL: a daemon that went away is an error message, not a SIGPIPE. */
        ssize_t w = send(c->fd, line + off, n - off, MSG_NOSIGNAL);
        if (w < 0 && errno == EINTR)
            continue;
        if (w < 0) {
            tf_cli_error(CMD, "takefilld at %s: send: %s", c->path, strerror(errno));
            return -1;
        }
        off += (size_t)w;
    }
    return 0;
}

/* The next reply line (NUL-terminated, without its newline) into *ret; valid until the
 * next call. -1 with a message on timeout, end of stream or error. */
static int conn_line(ctl_conn *c, char **ret) {
    if (c->line_len) {
        memmove(c->buf, c->buf + c->line_len, c->len - c->line_len);
        c->len -= c->line_len;
        c->line_len = 0;
    }
    size_t scanned = 0;
    for (;;) {
        char *nl = c->len > scanned ? memchr(c->buf + scanned, '\n', c->len - scanned) : NULL;
        if (nl) {
            *nl = '\0';
            c->line_len = (size_t)(nl - c->buf) + 1;
            *ret = c->buf;
            return 0;
        }
        scanned = c->len;
        if (c->len >= MAX_REPLY) {
            tf_cli_error(CMD, "takefilld at %s: reply longer than %u bytes", c->path, MAX_REPLY);
            return -1;
        }
        if (c->cap - c->len < 4096) {
            size_t cap = c->cap ? c->cap * 2 : 65536;
            char *p = realloc(c->buf, cap + 1);
            if (!p) {
                tf_cli_error(CMD, "out of memory");
                return -1;
            }
            c->buf = p;
            c->cap = cap;
        }
        struct pollfd pfd = {.fd = c->fd, .events = POLLIN};
        int pr = poll(&pfd, 1, REPLY_TIMEOUT_MS);
        if (pr < 0 && errno == EINTR)
            continue;
        if (pr == 0) {
            tf_cli_error(CMD, "takefilld at %s did not answer within %d s", c->path,
                         REPLY_TIMEOUT_MS / 1000);
            return -1;
        }
        ssize_t n = pr < 0 ? -1 : recv(c->fd, c->buf + c->len, c->cap - c->len, 0);
        if (n < 0 && errno == EINTR)
            continue;
        if (n <= 0) {
            tf_cli_error(CMD, "takefilld at %s closed the connection%s%s", c->path,
                         n < 0 ? ": " : "", n < 0 ? strerror(errno) : "");
            return -1;
        }
        c->len += (size_t)n;
    }
}

/* Sends one request and parses the reply. *ret_raw points at the reply line (valid until
 * the next request). A refusal ("ok":false) prints the daemon's error and returns -1 with
 * *ret_json still set, so --json can show it. */
static int request(ctl_conn *c, const char *req, cJSON **ret_json, char **ret_raw) {
    *ret_json = NULL;
    char *line;
    if (conn_send(c, req) < 0 || conn_line(c, &line) < 0)
        return -1;
    *ret_raw = line;
    cJSON *j = cJSON_ParseWithLength(line, strlen(line));
    if (!cJSON_IsObject(j)) {
        tf_cli_error(CMD, "takefilld at %s: the reply is not a JSON object", c->path);
        cJSON_Delete(j);
        return -1;
    }
    *ret_json = j;
    const cJSON *v = cJSON_GetObjectItemCaseSensitive(j, "v");
    if (!cJSON_IsNumber(v) || v->valuedouble != 1) {
        tf_cli_error(CMD, "takefilld at %s speaks status version %s; this takefill knows 1",
                     c->path, cJSON_IsNumber(v) ? "another" : "none");
        return -1;
    }
    if (!cJSON_IsTrue(cJSON_GetObjectItemCaseSensitive(j, "ok"))) {
        const cJSON *e = cJSON_GetObjectItemCaseSensitive(j, "error");
        const cJSON *code = cJSON_GetObjectItemCaseSensitive(e, "code");
        const cJSON *msg = cJSON_GetObjectItemCaseSensitive(e, "message");
        tf_cli_error(CMD, "takefilld refused the request: %s: %s",
                     cJSON_IsString(code) ? code->valuestring : "?",
                     cJSON_IsString(msg) ? msg->valuestring : "no message");
        return -1;
    }
    return 0;
}

/* ---- formatting ---- */

static bool ends_with(const char *s, const char *suffix) {
    size_t n = strlen(s), m = strlen(suffix);
    return n >= m && strcmp(s + n - m, suffix) == 0;
}

/* "3h02m05s", "4m10s", "12.3 s", "850 ms", "42 us". */
static void fmt_duration(double s, char *out, size_t cap) {
    if (s < 0)
        snprintf(out, cap, "-");
    else if (s >= 3600)
        snprintf(out, cap, "%dh%02dm%02ds", (int)(s / 3600), (int)(s / 60) % 60, (int)s % 60);
    else if (s >= 60)
        snprintf(out, cap, "%dm%02ds", (int)(s / 60), (int)s % 60);
    else if (s >= 1)
        snprintf(out, cap, "%.1f s", s);
    else if (s >= 1e-3)
        snprintf(out, cap, "%.0f ms", s * 1e3);
    else
        snprintf(out, cap, "%.0f us", s * 1e6);
}

static void fmt_number(double v, char *out, size_t cap) {
    if (v == (double)(long long)v && v > -1e15 && v < 1e15)
        snprintf(out, cap, "%lld", (long long)v);
    else
        snprintf(out, cap, "%.3f", v);
    /* 120.000 reads as 120.0; the decimals say it is measured. */
    char *dot = strchr(out, '.');
    if (dot) {
        char *e = out + strlen(out) - 1;
        while (e > dot + 1 && *e == '0')
            *e-- = '\0';
    }
}

/* A scalar by its key's unit suffix: _ns, _us, _ms, _s as durations, _hz as a rate,
 * _bytes as bytes. Objects and arrays are not scalars: "". */
static void fmt_value(const char *key, const cJSON *v, char *out, size_t cap) {
    if (cJSON_IsString(v)) {
        snprintf(out, cap, "%s", v->valuestring[0] ? v->valuestring : "\"\"");
    } else if (cJSON_IsBool(v)) {
        snprintf(out, cap, "%s", cJSON_IsTrue(v) ? "yes" : "no");
    } else if (cJSON_IsNull(v)) {
        snprintf(out, cap, "-");
    } else if (cJSON_IsNumber(v)) {
        double x = v->valuedouble;
        key = key ? key : "";
        if (ends_with(key, "_ns"))
            fmt_duration(x / 1e9, out, cap);
        else if (ends_with(key, "_us"))
            fmt_duration(x / 1e6, out, cap);
        else if (ends_with(key, "_ms"))
            fmt_duration(x / 1e3, out, cap);
        else if (ends_with(key, "_s") || strcmp(key, "uptime") == 0)
            fmt_duration(x, out, cap);
        else if (ends_with(key, "_hz") || strcmp(key, "rate") == 0) {
            fmt_number(x, out, cap);
            size_t n = strlen(out);
            snprintf(out + n, cap - n, " Hz");
        } else if (ends_with(key, "_bytes")) {
            if (x >= 1024.0 * 1024.0)
                snprintf(out, cap, "%.1f MiB", x / (1024.0 * 1024.0));
            else if (x >= 1024.0)
                snprintf(out, cap, "%.1f KiB", x / 1024.0);
            else
                snprintf(out, cap, "%.0f B", x);
        } else {
            fmt_number(x, out, cap);
        }
    } else {
        out[0] = '\0';
    }
}

/* "last_frame_age_ms" -> "last frame age": the unit shows in the value. */
static void fmt_key(const char *key, char *out, size_t cap) {
    static const char *const units[] = {"_ns", "_us", "_ms", "_s", "_hz", "_bytes"};
    size_t n = strlen(key);
    for (size_t i = 0; i < sizeof(units) / sizeof(units[0]); i++)
        if (ends_with(key, units[i]) && n > strlen(units[i])) {
            n -= strlen(units[i]);
            break;
        }
    if (n >= cap)
        n = cap - 1;
    for (size_t i = 0; i < n; i++)
        out[i] = key[i] == '_' ? ' ' : key[i];
    out[n] = '\0';
}

static bool is_scalar(const cJSON *v) { return !cJSON_IsObject(v) && !cJSON_IsArray(v); }

static bool all_scalar(const cJSON *o) {
    for (const cJSON *it = o->child; it; it = it->next)
        if (!is_scalar(it))
            return false;
    return true;
}

static void print_object(FILE *out, const cJSON *o, int indent);
static void print_inline(FILE *out, const cJSON *o, int indent);

/* Rows of objects as a table with the given columns, headers from the keys. */
static void print_table(FILE *out, const cJSON *a, const char *const *cols, int nc, int indent) {
    enum { MAX_COLS = 16 };
    int widths[MAX_COLS];
    char k[128], v[128];
    if (nc > MAX_COLS)
        nc = MAX_COLS;
    for (int c = 0; c < nc; c++) {
        fmt_key(cols[c], k, sizeof(k));
        widths[c] = (int)strlen(k);
        for (const cJSON *row = a->child; row; row = row->next) {
            fmt_value(cols[c], cJSON_GetObjectItemCaseSensitive(row, cols[c]), v, sizeof(v));
            if ((int)strlen(v) > widths[c])
                widths[c] = (int)strlen(v);
        }
    }
    fprintf(out, "%*s", indent, "");
    for (int c = 0; c < nc; c++) {
        fmt_key(cols[c], k, sizeof(k));
        fprintf(out, "%-*s%s", c + 1 < nc ? widths[c] : 0, k, c + 1 < nc ? "  " : "\n");
    }
    for (const cJSON *row = a->child; row; row = row->next) {
        fprintf(out, "%*s", indent, "");
        for (int c = 0; c < nc; c++) {
            fmt_value(cols[c], cJSON_GetObjectItemCaseSensitive(row, cols[c]), v, sizeof(v));
            /* The last column is not padded: no trailing blanks. */
            fprintf(out, "%-*s%s", c + 1 < nc ? widths[c] : 0, v[0] ? v : "-",
                    c + 1 < nc ? "  " : "\n");
        }
    }
}

/* An array of objects as a table: one column per scalar key of the first element (keys
 * only later elements have are left out), then what does not fit a column (nested objects
 * and arrays) below. Other arrays on one line. */
static void print_array(FILE *out, const char *key, const cJSON *a, int indent) {
    char k[128];
    fmt_key(key, k, sizeof(k));
    int n = cJSON_GetArraySize(a);
    const cJSON *first = a->child;
    if (n == 0) {
        fprintf(out, "%*s%s: none\n", indent, "", k);
        return;
    }
    if (!cJSON_IsObject(first)) {
        fprintf(out, "%*s%s:", indent, "", k);
        for (const cJSON *it = a->child; it; it = it->next) {
            char v[128];
            fmt_value(NULL, it, v, sizeof(v));
            fprintf(out, " %s", v[0] ? v : "...");
        }
        fputc('\n', out);
        return;
    }
    const char *cols[16];
    int nc = 0;
    for (const cJSON *it = first->child; it && nc < 16; it = it->next)
        if (is_scalar(it))
            cols[nc++] = it->string;
    fprintf(out, "%*s%s (%d):\n", indent, "", k, n);
    print_table(out, a, cols, nc, indent + 2);
    for (const cJSON *row = a->child; row; row = row->next)
        for (const cJSON *it = row->child; it; it = it->next)
            if (!is_scalar(it) && it->child) {
                if (cJSON_IsObject(it) && all_scalar(it)) {
                    print_inline(out, it, indent + 4);
                } else if (cJSON_IsArray(it)) {
                    print_array(out, it->string, it, indent + 4);
                } else {
                    fmt_key(it->string, k, sizeof(k));
                    fprintf(out, "%*s%s:\n", indent + 4, "", k);
                    print_object(out, it, indent + 6);
                }
            }
}

/* An object of scalars on one line: "key: a 1, b 2". */
static void print_inline(FILE *out, const cJSON *o, int indent) {
    char k[128];
    fmt_key(o->string, k, sizeof(k));
    fprintf(out, "%*s%s:", indent, "", k);
    for (const cJSON *it = o->child; it; it = it->next) {
        char v[128], kk[128];
        fmt_key(it->string, kk, sizeof(kk));
        fmt_value(it->string, it, v, sizeof(v));
        fprintf(out, " %s %s%s", kk, v, it->next ? "," : "");
    }
    fputc('\n', out);
}

/* An object: scalars one per line ("key: value"), an object of scalars on one line,
 * deeper ones indented below their key. */
static void print_object(FILE *out, const cJSON *o, int indent) {
    for (const cJSON *it = o->child; it; it = it->next) {
        char k[128], v[256];
        fmt_key(it->string, k, sizeof(k));
        if (is_scalar(it)) {
            fmt_value(it->string, it, v, sizeof(v));
            fprintf(out, "%*s%s: %s\n", indent, "", k, v);
        } else if (cJSON_IsArray(it)) {
            print_array(out, it->string, it, indent);
        } else if (!it->child) {
            fprintf(out, "%*s%s: none\n", indent, "", k);
        } else if (all_scalar(it)) {
            print_inline(out, it, indent);
        } else {
            fprintf(out, "%*s%s:\n", indent, "", k);
            print_object(out, it, indent + 2);
        }
    }
}

/* ---- the summary ---- */

static const cJSON *get(const cJSON *o, const char *k) {
    return cJSON_GetObjectItemCaseSensitive(o, k);
}

/* o[k] formatted by its key's unit into buf, or "-" when it is absent or null. */
static const char *val(const cJSON *o, const char *k, char *buf, size_t cap) {
    const cJSON *v = get(o, k);
    if (!v || !is_scalar(v) || cJSON_IsNull(v))
        return "-";
    fmt_value(k, v, buf, cap);
    return buf[0] ? buf : "-";
}

/* A value as a printf argument; the buffer lives until the end of the enclosing block. */
#define V(o, k) val((o), (k), (char[96]){0}, 96)
/* A number of seconds under a key without the _s suffix. */
static const char *secs(const cJSON *o, const char *k, char *buf, size_t cap) {
    const cJSON *v = get(o, k);
    if (!cJSON_IsNumber(v))
        return "-";
    fmt_duration(v->valuedouble, buf, cap);
    return buf;
}
#define SECS(o, k) secs((o), (k), (char[96]){0}, 96)
/* The column the section names leave free. */
#define COL "          "

/* A section that reports its module as not running: {"state":"not running"}. */
static bool absent(FILE *out, const char *name, const cJSON *sec) {
    const cJSON *st = get(sec, "state");
    if (!cJSON_IsObject(sec) || cJSON_GetArraySize(sec) != 1 || !cJSON_IsString(st))
        return false;
    fprintf(out, "%-9s %s\n", name, st->valuestring);
    return true;
}

static void sum_server(FILE *out, const cJSON *s) {
    const cJSON *cf = get(s, "config_file");
    fprintf(out, "server    takefilld %s  pid %s  up %s  %s%s\n", V(s, "version"), V(s, "pid"),
            V(s, "uptime_s"), cJSON_IsString(cf) ? "config " : "no config file (flags only)",
            cJSON_IsString(cf) ? cf->valuestring : "");
}

static void sum_upstream(FILE *out, const cJSON *u) {
    if (absent(out, "upstream", u))
        return;
    fprintf(out, "upstream  %s %s  %s for %s\n", V(u, "mode"), V(u, "address"), V(u, "state"),
            V(u, "state_s"));
    const cJSON *age = get(u, "last_frame_age_s");
    char last[128];
    if (cJSON_IsNumber(age))
        snprintf(last, sizeof(last), "last frame %s ago", V(u, "last_frame_age_s"));
    else
        snprintf(last, sizeof(last), "no frame yet");
    fprintf(out, COL "frames %s  rate %s  %s  reconnects %s\n", V(u, "frames"), V(u, "rate_hz"),
            last, V(u, "reconnects"));
    fprintf(out, COL "decode errors %s", V(u, "decode_errors_total"));
    const cJSON *errs = get(u, "decode_errors");
    if (cJSON_IsObject(errs) && errs->child) {
        fputs(" (", out);
        for (const cJSON *e = errs->child; e; e = e->next)
            fprintf(out, "%s %s%s", e->string, V(errs, e->string), e->next ? ", " : ")");
    }
    fprintf(out, "  iFrame gaps %s (%s frames skipped)\n", V(u, "iframe_gaps"),
            V(u, "iframe_skipped"));
    const cJSON *le = get(u, "last_error");
    if (cJSON_IsString(le))
        fprintf(out, COL "last error: %s\n", le->valuestring);
}

static void sum_ring(FILE *out, const cJSON *r) {
    fprintf(out, "ring      %s s at %s per body\n", V(r, "seconds"), V(r, "rate_hz"));
    const cJSON *bodies = get(r, "bodies");
    if (!cJSON_IsArray(bodies) || !bodies->child) {
        fprintf(out, COL "no bodies yet (no BODYDEFS)\n");
        return;
    }
    for (const cJSON *b = bodies->child; b; b = b->next)
        fprintf(out, COL "%s: %s markers, %s of %s rows (%s), overwritten %s, iFrame gaps %s\n",
                V(b, "body"), V(b, "markers"), V(b, "count"), V(b, "capacity"),
                SECS(b, "seconds_held"), V(b, "overwritten"), V(b, "iframe_gaps"));
}

static void sum_spans(FILE *out, const cJSON *s) {
    fprintf(out,
            "spans     open %s  closed %s  filled %s  leading %s  overwritten %s  trailing %s\n",
            V(s, "open"), V(s, "closed"), V(s, "filled"), V(s, "leading"), V(s, "overwritten"),
            V(s, "trailing"));
    const cJSON *h = get(s, "histogram");
    if (cJSON_IsObject(h) && h->child) {
        fprintf(out, COL "closed by length (frames):");
        for (const cJSON *b = h->child; b; b = b->next)
            fprintf(out, " %s: %s", b->string, V(h, b->string));
        fputc('\n', out);
    }
    const cJSON *rel = get(s, "released");
    bool any = false;
    for (const cJSON *r = cJSON_IsObject(rel) ? rel->child : NULL; r; r = r->next) {
        if (!cJSON_IsNumber(r) || r->valuedouble == 0)
            continue;
        fprintf(out, "%s%s %s", any ? ", " : COL "released unfilled: ", r->string,
                V(rel, r->string));
        any = true;
    }
    if (any)
        fputc('\n', out);
}

/* The counts of an object of numbers, "a 3, b 1", skipping zeros; "" when none. */
static void fmt_counts(const cJSON *o, char *out, size_t cap) {
    out[0] = '\0';
    size_t used = 0;
    for (const cJSON *k = cJSON_IsObject(o) ? o->child : NULL; k && used < cap; k = k->next) {
        if (!cJSON_IsNumber(k) || k->valuedouble == 0)
            continue;
        int n = snprintf(out + used, cap - used, "%s%s %.0f", used ? ", " : "", k->string,
                         k->valuedouble);
        if (n < 0)
            break;
        used += (size_t)n;
    }
}

static void sum_fill(FILE *out, const cJSON *f) {
    if (absent(out, "fill", f))
        return;
    const cJSON *j = get(f, "jobs");
    char by[200], rel[200];
    fmt_counts(get(f, "filled_by"), by, sizeof(by));
    fmt_counts(get(f, "released"), rel, sizeof(rel));
    fprintf(out, "fill      method %s  short gaps (<= %s frames) by spline  budget %s s\n",
            V(f, "method"), V(f, "short_max"), V(f, "latency_budget_s"));
    fprintf(out, COL "jobs running %s queued %s (max %s), done %s, failed %s, overflow %s\n",
            V(j, "running"), V(j, "queued"), V(j, "max"), V(j, "done"), V(j, "failed"),
            V(j, "overflow"));
    fprintf(out, COL "filled: %s  compute mean %s max %s ms  close to release mean %s max %s ms\n",
            by[0] ? by : "none yet", V(get(f, "compute_ms"), "mean"), V(get(f, "compute_ms"), "max"),
            V(get(f, "delay_ms"), "mean"), V(get(f, "delay_ms"), "max"));
    fprintf(out, COL "corrected channel: %s held, released %s, %s PATCH\n", V(f, "held_frames"),
            rel[0] ? rel : "none yet", V(f, "patches_sent"));
    const cJSON *bodies = get(f, "bodies");
    for (const cJSON *b = cJSON_IsArray(bodies) ? bodies->child : NULL; b; b = b->next)
        fprintf(out, COL "%s: %s (%s)\n", V(b, "body"), V(b, "state"), V(b, "reason"));
    const cJSON *un = get(f, "solo_unmatched");
    for (const cJSON *u = cJSON_IsArray(un) ? un->child : NULL; u; u = u->next)
        if (cJSON_IsString(u))
            fprintf(out, COL "solo take for body %s: no such body in the stream\n", u->valuestring);
}

static void sum_relay(FILE *out, const cJSON *r) {
    if (absent(out, "relay", r))
        return;
    if (!cJSON_IsTrue(get(r, "enabled"))) {
        fprintf(out, "relay     disabled\n");
        return;
    }
    fprintf(out, "relay     %s group %s  %s  peers %s  requests %s  frames %s  trimmed %s  "
            "dropped %s\n",
            V(r, "address"), V(r, "group"), cJSON_IsTrue(get(r, "running")) ? "running" : "stopped",
            V(r, "peers"), V(r, "requests"), V(r, "frames"), V(r, "trimmed"), V(r, "dropped"));
}

static void sum_clients(FILE *out, const cJSON *c) {
    if (absent(out, "clients", c))
        return;
    fprintf(out, "clients   %s of %s on %s\n", V(c, "connected"), V(c, "max_clients"),
            V(c, "listen"));
    const cJSON *list = get(c, "clients");
    static const char *const cols[] = {"address",        "state",        "channel",
                                       "frames_sent",    "frames_dropped", "queued_bytes",
                                       "connected_s"};
    if (cJSON_IsArray(list) && list->child)
        print_table(out, list, cols, (int)(sizeof(cols) / sizeof(cols[0])), 10);
}

/* A counter is {"value":N,"description":"..."} or a plain number. */
static double counter_value(const cJSON *c) {
    const cJSON *v = cJSON_IsNumber(c) ? c : get(c, "value");
    return cJSON_IsNumber(v) ? v->valuedouble : 0;
}

/* Counters: the ones that are not zero, each with what it counts. */
static void sum_counters(FILE *out, const cJSON *o) {
    int shown = 0;
    for (const cJSON *it = o->child; it; it = it->next) {
        double n = counter_value(it);
        if (n == 0)
            continue;
        char v[64];
        fmt_number(n, v, sizeof(v));
        const cJSON *d = get(it, "description");
        fprintf(out, "%s%-28s %12s  %s\n", shown ? COL : "counters  ", it->string, v,
                cJSON_IsString(d) ? d->valuestring : "");
        shown++;
    }
    if (!shown)
        fprintf(out, "counters  all zero\n");
}

/* Any section: every key, nested objects below their key, arrays as tables. */
static void print_section(FILE *out, const cJSON *sec) {
    fprintf(out, "%s\n", sec->string);
    if (cJSON_IsObject(sec)) {
        print_object(out, sec, 2);
    } else if (cJSON_IsArray(sec)) {
        print_array(out, sec->string, sec, 2);
    } else {
        char v[256];
        fmt_value(sec->string, sec, v, sizeof(v));
        fprintf(out, "  %s\n", v);
    }
}

static const struct {
    const char *name;
    void (*sum)(FILE *out, const cJSON *sec);
} summaries[] = {
    {"server", sum_server}, {"upstream", sum_upstream}, {"ring", sum_ring},
    {"spans", sum_spans},   {"fill", sum_fill},         {"relay", sum_relay},
    {"clients", sum_clients},
    {"counters", sum_counters},
};
#define N_SUMMARIES (sizeof(summaries) / sizeof(summaries[0]))

static bool is_envelope(const char *k) {
    return strcmp(k, "v") == 0 || strcmp(k, "ok") == 0 || strcmp(k, "cmd") == 0 ||
           strcmp(k, "id") == 0;
}

/* The whole status: a few lines per section; the config is left to --section config
 * (and `takefilld --print-config`). With --section NAME: that section in full. */
static void print_status(FILE *out, const cJSON *reply, const char *only) {
    if (only) {
        for (const cJSON *sec = reply->child; sec; sec = sec->next)
            if (!is_envelope(sec->string)) {
                if (strcmp(sec->string, "counters") == 0 && cJSON_IsObject(sec))
                    sum_counters(out, sec);
                else
                    print_section(out, sec);
            }
        return;
    }
    for (size_t i = 0; i < N_SUMMARIES; i++) {
        const cJSON *sec = get(reply, summaries[i].name);
        if (cJSON_IsObject(sec))
            summaries[i].sum(out, sec);
    }
    /* Sections this takefill does not know yet, in full. */
    for (const cJSON *sec = reply->child; sec; sec = sec->next) {
        bool known = is_envelope(sec->string) || strcmp(sec->string, "config") == 0;
        for (size_t i = 0; !known && i < N_SUMMARIES; i++)
            known = strcmp(sec->string, summaries[i].name) == 0 && cJSON_IsObject(sec);
        if (!known)
            print_section(out, sec);
    }
}

/* ---- --watch ---- */

typedef struct watch_state {
    double printed; /* history entries before this index (in order of ending) are printed */
    bool primed;    /* the first look only records what is there */
    char recent[WATCH_SPANS][256];
    size_t n_recent, next_recent;
} watch_state;

/* "span filled: Body1 RSHO iFrames 120..180 (61 frames) by solo, out 850 ms after it
 * closed" or "span released unfilled: ... no_solo". */
static void fmt_span(const cJSON *sp, char *out, size_t cap) {
    const cJSON *len = get(sp, "length");
    const cJSON *state = get(sp, "state");
    bool filled = cJSON_IsString(state) && strcmp(state->valuestring, "filled") == 0;
    const cJSON *patched = get(sp, "patched");
    char tail[120];
    if (filled)
        snprintf(tail, sizeof(tail), "by %s, out %s ms after it closed%s", V(sp, "method"),
                 V(sp, "delay_ms"), cJSON_IsTrue(patched) ? " (PATCH)" : "");
    else
        snprintf(tail, sizeof(tail), "%s", V(sp, "reason"));
    snprintf(out, cap, "span %s: %s %s iFrames %s..%s (%s frame%s) %s",
             filled ? "filled" : "released unfilled", V(sp, "body"), V(sp, "marker"),
             V(sp, "iframe1"), V(sp, "iframe2"), V(sp, "length"),
             cJSON_IsNumber(len) && len->valuedouble == 1 ? "" : "s", tail);
}

/* The reply of the "spans" command counts the spans that ended ("ended") and lists the
 * last of them in the order they ended ("history"), entry i being number ended - n + i.
 * A span is printed once it is final (filled or released), in that order; one still being
 * filled holds back the ones after it for a moment. */
static void scan_spans(watch_state *w, const cJSON *spans, FILE *out, bool tty) {
    const cJSON *hist = get(spans, "history");
    const cJSON *ended = get(spans, "ended");
    if (!cJSON_IsArray(hist) || !cJSON_IsNumber(ended))
        return;
    if (!w->primed) {
        w->primed = true;
        w->printed = ended->valuedouble;
        return;
    }
    int n = cJSON_GetArraySize(hist);
    double first = ended->valuedouble - n;
    if (w->printed < first)
        w->printed = first; /* more ended than the history holds: those are gone */
    int i = 0;
    for (const cJSON *sp = hist->child; sp; sp = sp->next, i++) {
        if (first + i < w->printed)
            continue;
        const cJSON *state = get(sp, "state");
        if (!cJSON_IsString(state) || strcmp(state->valuestring, "closed") == 0)
            break;
        w->printed = first + i + 1;
        char line[256];
        fmt_span(sp, line, sizeof(line));
        if (!tty) {
            fprintf(out, "%s\n", line);
            continue;
        }
        snprintf(w->recent[w->next_recent], sizeof(w->recent[0]), "%s", line);
        w->next_recent = (w->next_recent + 1) % WATCH_SPANS;
        if (w->n_recent < WATCH_SPANS)
            w->n_recent++;
    }
}

/* The once-a-second line when stdout is not a terminal. */
static void print_watch_line(FILE *out, const cJSON *reply) {
    char ts[32];
    time_t now = time(NULL);
    struct tm tm;
    localtime_r(&now, &tm);
    strftime(ts, sizeof(ts), "%H:%M:%S", &tm);
    const cJSON *clients = get(get(reply, "clients"), "clients");
    fprintf(out, "%s upstream %s frames %s rate %s spans open %s closed %s clients %d\n", ts,
            V(get(reply, "upstream"), "state"), V(get(reply, "upstream"), "frames"),
            V(get(reply, "upstream"), "rate_hz"), V(get(reply, "spans"), "open"),
            V(get(reply, "spans"), "closed"),
            cJSON_IsArray(clients) ? cJSON_GetArraySize(clients) : 0);
}

static int watch(ctl_conn *c, const status_opts *o, const char *req) {
    watch_state *w = calloc(1, sizeof(*w));
    if (!w) {
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    bool tty = isatty(STDOUT_FILENO);
    int rc = TF_EXIT_OK;
    for (;;) {
        cJSON *st = NULL, *spans = NULL;
        char *raw = NULL;
        if (request(c, req, &st, &raw) < 0) {
            if (o->json && raw && st)
                printf("%s\n", raw);
            cJSON_Delete(st);
            rc = TF_EXIT_FAIL;
            break;
        }
        if (o->json) {
            printf("%s\n", raw);
        } else {
            if (tty) {
                fputs("\033[H\033[2J", stdout);
                print_status(stdout, st, o->section);
            } else if (o->section) {
                /* The one-line form needs sections it was not given: the section again. */
                print_status(stdout, st, o->section);
                fputc('\n', stdout);
            } else {
                print_watch_line(stdout, st);
            }
            if (request(c, "{\"cmd\":\"spans\"}\n", &spans, &raw) == 0)
                scan_spans(w, get(spans, "spans"), stdout, tty);
            if (tty && w->n_recent) {
                printf("\nspans final since the watch began (newest last)\n");
                size_t first = (w->next_recent + WATCH_SPANS - w->n_recent) % WATCH_SPANS;
                for (size_t i = 0; i < w->n_recent; i++)
                    printf("  %s\n", w->recent[(first + i) % WATCH_SPANS]);
            }
        }
        cJSON_Delete(spans);
        cJSON_Delete(st);
        fflush(stdout);
        struct timespec ts = {1, 0};
        while (nanosleep(&ts, &ts) < 0 && errno == EINTR) {
        }
    }
    free(w);
    return rc;
}

/* ---- the command ---- */

static int parse_opts(int argc, char **argv, status_opts *o) {
    memset(o, 0, sizeof(*o));
    bool have_path = false;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v;
        bool err = false;
        if ((v = tf_cli_opt_value(CMD, argc, argv, &i, "--socket", &err))) {
            if (!v[0] || strlen(v) >= sizeof(o->path)) {
                tf_cli_error(CMD, "--socket %s: expected a path of 1 to %zu bytes", v,
                             sizeof(o->path) - 1);
                return -1;
            }
            snprintf(o->path, sizeof(o->path), "%s", v);
            have_path = true;
        } else if (!err && (v = tf_cli_opt_value(CMD, argc, argv, &i, "--section", &err))) {
            if (!v[0]) {
                tf_cli_error(CMD, "--section needs a name (server, upstream, ring, ...)");
                return -1;
            }
            o->section = v;
        } else if (err) {
            return -1;
        } else if (strcmp(a, "--json") == 0) {
            o->json = true;
        } else if (strcmp(a, "--watch") == 0) {
            o->watch = true;
        } else {
            tf_cli_error(CMD, "unknown argument '%s' (takefill help status)", a);
            return -1;
        }
    }
    if (!have_path && default_path(o->path, sizeof(o->path)) < 0) {
        tf_cli_error(CMD, "$RUNTIME_DIRECTORY is too long for a socket path; pass --socket");
        return -1;
    }
    return 0;
}

static int status_run(int argc, char **argv) {
    status_opts o;
    if (parse_opts(argc, argv, &o) < 0)
        return TF_EXIT_USAGE;

    /* The request: the section name goes through cJSON so any text is quoted right. */
    cJSON *req = cJSON_CreateObject();
    if (!req || !cJSON_AddStringToObject(req, "cmd", "status") ||
        (o.section && !cJSON_AddStringToObject(req, "section", o.section))) {
        cJSON_Delete(req);
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    char *text = cJSON_PrintUnformatted(req);
    cJSON_Delete(req);
    char *line = text ? malloc(strlen(text) + 2) : NULL;
    if (!line) {
        free(text);
        tf_cli_error(CMD, "out of memory");
        return TF_EXIT_FAIL;
    }
    snprintf(line, strlen(text) + 2, "%s\n", text);
    free(text);

    ctl_conn c;
    int rc = TF_EXIT_FAIL;
    if (conn_open(&c, o.path) < 0)
        goto out;
    if (o.watch) {
        rc = watch(&c, &o, line);
        goto out;
    }
    cJSON *st = NULL;
    char *raw = NULL;
    int r = request(&c, line, &st, &raw);
    if (o.json && raw && st)
        printf("%s\n", raw);
    else if (r == 0)
        print_status(stdout, st, o.section);
    cJSON_Delete(st);
    rc = r == 0 ? TF_EXIT_OK : TF_EXIT_FAIL;
out:
    conn_close(&c);
    free(line);
    return rc;
}

const tf_cmd tf_cmd_status = {
    .name = CMD,
    .run = status_run,
    .summary = "show what takefilld sees: upstream, rings, spans, clients, counters",
    .usage = status_usage,
};
