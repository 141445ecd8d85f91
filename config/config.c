/* takefill.json: the schema table and everything it drives (parse, bounds, defaults, print,
 * copy, compare, command-line overrides). */
#include "tf_config.h"

#include <arpa/inet.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_sdk2.h"

/* ---- the table ---- */

typedef enum key_type { T_BOOL, T_UINT, T_DOUBLE, T_STRING, T_SOLO } key_type;

struct key_def;
/* A string validator: 0, or TF_E_ARG with why filled with the end of a sentence that
 * starts with the quoted value ("is not a numeric IPv4 address"). */
typedef int (*check_fn)(const struct key_def *k, const char *s, char *why, size_t cap);

typedef struct key_def {
    tf_config_key pub; /* first, so tf_config_key_at can hand out a pointer to it */
    key_type type;
    size_t off; /* of the field in tf_config */
    bool def_b;
    uint32_t def_u, umin, umax;
    double def_d, dmin, dmax;
    const char *def_s;
    check_fn check;
} key_def;

static int check_url(const key_def *k, const char *s, char *why, size_t cap);
static int check_listen(const key_def *k, const char *s, char *why, size_t cap);
static int check_group(const key_def *k, const char *s, char *why, size_t cap);
static int check_ipv4(const key_def *k, const char *s, char *why, size_t cap);
static int check_enum(const key_def *k, const char *s, char *why, size_t cap);
static int check_sock_path(const key_def *k, const char *s, char *why, size_t cap);

/* The wrappers expand their arguments (TF_MAX_BODIES) before the inner macros turn them into
 * the default and bounds text, so the text is the number the code uses. */
#define K_BOOL(sec, name, def, live, desc)                                                 \
    {.pub = {#sec "." #name, "bool", #def, "true or false", live, desc},                   \
     .type = T_BOOL, .off = offsetof(tf_config, sec.name), .def_b = def}
#define K_UINT_(sec, name, def, lo, hi, live, desc)                                        \
    {.pub = {#sec "." #name, "uint", #def, #lo ".." #hi, live, desc},                      \
     .type = T_UINT, .off = offsetof(tf_config, sec.name), .def_u = def, .umin = lo,       \
     .umax = hi}
#define K_UINT(...) K_UINT_(__VA_ARGS__)
#define K_DOUBLE(sec, name, def, lo, hi, live, desc)                                       \
    {.pub = {#sec "." #name, "double", #def, #lo ".." #hi, live, desc},                    \
     .type = T_DOUBLE, .off = offsetof(tf_config, sec.name), .def_d = def, .dmin = lo,     \
     .dmax = hi}
#define K_STRING(sec, name, def, fn, bounds, live, desc)                                   \
    {.pub = {#sec "." #name, "string", #def, bounds, live, desc},                          \
     .type = T_STRING, .off = offsetof(tf_config, sec.name), .def_s = def, .check = fn}

#define LIVE true
#define RESTART false

/* The order here is the order of --print-config, of the status "config" section and of the
 * example file. An enum's bounds text is its list of values: check_enum reads it. */
static const key_def keys[] = {
    K_STRING(upstream, url, "tcp://127.0.0.1:1510", check_url,
             "tcp://HOST:PORT or sdk2://IPv4[:REQUEST_PORT], port 1..65535", LIVE,
             "where frames come from: a takefill TCP server or a Cortex host over SDK2"),
    K_STRING(upstream, interface, "127.0.0.1", check_ipv4, "a numeric IPv4 address", LIVE,
             "SDK2: the local address that joins the frame group"),
    K_STRING(upstream, group, "225.1.1.1:1001", check_group,
             "a multicast IPv4 address (224.0.0.0/4) and port 1..65535", LIVE,
             "SDK2: the multicast group and port the host sends frames to"),
    K_UINT(upstream, bodydefs_retries, 3, 1, 100, LIVE,
           "SDK2: how many times to send REQUEST_BODYDEFS before reconnecting"),
    K_UINT(upstream, bodydefs_retry_ms, 500, 10, 60000, LIVE,
           "SDK2: wait this long (ms) for BODYDEFS before asking again"),
    K_UINT(upstream, stall_ms, 1000, 10, 600000, LIVE,
           "no frame for this long (ms) marks the upstream stalled"),
    K_UINT(upstream, reconnect_min_ms, 100, 1, 60000, LIVE,
           "first reconnect delay (ms); it doubles up to reconnect_max_ms"),
    K_UINT(upstream, reconnect_max_ms, 5000, 1, 600000, LIVE,
           "longest reconnect delay (ms); at least reconnect_min_ms"),
    K_UINT(upstream, max_payload, 1048576, 1024, 67108864, LIVE,
           "largest upstream message accepted (bytes); a bigger one closes the connection"),
    K_STRING(downstream, listen, "127.0.0.1:1511", check_listen,
             "IPv4:PORT or [IPv6]:PORT, numeric, port 0..65535 (0 picks a free one)", RESTART,
             "the TCP address clients connect to"),
    K_UINT(downstream, max_clients, 64, 1, 10000, LIVE,
           "clients connected at once; more are refused"),
    K_UINT(downstream, queue_limit, 4194304, 65536, 1073741824, LIVE,
           "bytes queued to one client before it is dropped (or, latest-only, trimmed)"),
    K_UINT(downstream, heartbeat_ms, 1000, 10, 60000, LIVE,
           "send HEARTBEAT to a client idle this long (ms)"),
    K_BOOL(relay, enabled, false, RESTART, "run the SDK2 UDP relay for stock Cortex SDK clients"),
    K_STRING(relay, interface, "127.0.0.1", check_ipv4, "a numeric IPv4 address", LIVE,
             "the local address the relay answers on and multicasts from"),
    K_UINT(relay, request_port, 1512, 0, 65535, RESTART,
           "UDP port the relay answers requests on (0 picks a free one)"),
    K_STRING(relay, group, "225.1.1.2:1001", check_group,
             "a multicast IPv4 address (224.0.0.0/4) and port 1..65535", LIVE,
             "the multicast group and port the relay sends frames to"),
    K_STRING(control, path, "", check_sock_path,
             "\"\" or a path of at most 107 bytes", RESTART,
             "control socket; \"\" = $RUNTIME_DIRECTORY/takefilld.sock, "
             "else /run/takefill/takefilld.sock"),
    K_UINT(control, max_request, 65536, 256, 16777216, LIVE,
           "longest control request line (bytes); a longer one is refused"),
    K_UINT(ring, seconds, 120, 1, 3600, RESTART, "seconds of frames kept per body"),
    K_UINT(ring, rate_hz, 120, 1, 10000, RESTART,
           "frame rate the ring is sized for (Hz)"),
    K_UINT(limits, max_bodies, TF_MAX_BODIES, 1, TF_MAX_BODIES, LIVE,
           "bodies in a frame; a frame with more is refused"),
    K_UINT(limits, max_markers, TF_MAX_MARKERS, 1, TF_MAX_MARKERS, LIVE,
           "markers in a body; a body with more is refused"),
    K_STRING(fill, method, "auto", check_enum,
             "one of linear, spline, rigid, pca, paper, solo, auto", LIVE,
             "how a long gap is filled"),
    K_UINT(fill, short_max, 12, 0, 1000, LIVE,
           "gaps of at most this many frames get a spline fill at once"),
    K_DOUBLE(fill, context_max_s, 2.0, 0, 60, LIVE,
             "cap (s) on the context each side of a gap; 0 = no cap"),
    K_DOUBLE(fill, k, 2.0, 0, 10, LIVE,
             "context each side of a gap, in gap lengths"),
    K_DOUBLE(fill, latency_budget_s, 3.0, 0, 600, LIVE,
             "the corrected channel holds a frame at most this long (s) for its fills"),
    K_UINT(fill, jobs_max, 2, 1, 64, LIVE, "fill jobs running at once on the thread pool"),
    K_STRING(log, level, "info", check_enum, "one of error, warn, info, debug", LIVE,
             "least severe message logged"),
    {.pub = {"solo", "object", "{}",
             "at most 100 bodies: {\"BODY\": {\"file\": PATH, \"markers\": {STREAM: FILE}}}",
             LIVE, "solo takes by body name; markers maps stream names to file names "
                   "(default: the same names)"},
     .type = T_SOLO},
};

#define N_KEYS (sizeof(keys) / sizeof(keys[0]))

size_t tf_config_n_keys(void) {
    return N_KEYS;
}

const tf_config_key *tf_config_key_at(size_t i) {
    return i < N_KEYS ? &keys[i].pub : NULL;
}

static const key_def *find_key(const char *path) {
    for (size_t i = 0; i < N_KEYS; i++)
        if (strcmp(keys[i].pub.path, path) == 0)
            return &keys[i];
    return NULL;
}

const tf_config_key *tf_config_key_find(const char *path) {
    const key_def *k = path ? find_key(path) : NULL;
    return k ? &k->pub : NULL;
}

/* ---- field access ---- */

static void *field(tf_config *c, const key_def *k) {
    return (char *)c + k->off;
}

static const void *cfield(const tf_config *c, const key_def *k) {
    return (const char *)c + k->off;
}

static const char *get_str(const tf_config *c, const key_def *k) {
    const char *s = *(const char *const *)cfield(c, k);
    return s ? s : "";
}

/* A string at its default is the table's literal and is not ours to free. */
static void free_str(const key_def *k, const char *s) {
    if (s != k->def_s)
        free((void *)(uintptr_t)s);
}

static void solo_free(tf_config_solo *s) {
    free(s->body);
    free(s->file);
    for (size_t i = 0; i < s->n_markers; i++) {
        free(s->markers[i].stream);
        free(s->markers[i].file);
    }
    free(s->markers);
    memset(s, 0, sizeof(*s));
}

static void set_default(tf_config *c, const key_def *k) {
    switch (k->type) {
    case T_BOOL:
        *(bool *)field(c, k) = k->def_b;
        break;
    case T_UINT:
        *(uint32_t *)field(c, k) = k->def_u;
        break;
    case T_DOUBLE:
        *(double *)field(c, k) = k->def_d;
        break;
    case T_STRING:
        *(const char **)field(c, k) = k->def_s;
        break;
    case T_SOLO:
        c->n_solo = 0;
        c->solo = NULL;
        break;
    }
}

void tf_config_init(tf_config *c) {
    memset(c, 0, sizeof(*c));
    for (size_t i = 0; i < N_KEYS; i++)
        set_default(c, &keys[i]);
}

void tf_config_done(tf_config *c) {
    if (!c)
        return;
    for (size_t i = 0; i < N_KEYS; i++)
        if (keys[i].type == T_STRING)
            free_str(&keys[i], *(const char **)field(c, &keys[i]));
    for (size_t i = 0; i < c->n_solo; i++)
        solo_free(&c->solo[i]);
    free(c->solo);
    memset(c, 0, sizeof(*c));
}

void tf_config_defaults(tf_config *c) {
    tf_config_done(c);
    tf_config_init(c);
}

/* ---- error reports ---- */

static void vformat(char *buf, size_t cap, const char *fmt, va_list ap)
    __attribute__((format(printf, 3, 0)));
static void vformat(char *buf, size_t cap, const char *fmt, va_list ap) {
    int n = vsnprintf(buf, cap, fmt, ap);
    if (n < 0 && cap)
        buf[0] = '\0';
}

static void format(char *buf, size_t cap, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
static void format(char *buf, size_t cap, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vformat(buf, cap, fmt, ap);
    va_end(ap);
}

/* Appends at most max bytes of s to buf as the inside of a JSON string, with "..." when it
 * was cut, so a hostile key or value cannot flood or garble a message. */
static void append_escaped(char *buf, size_t cap, const char *s, size_t max) {
    size_t n = strlen(buf);
    for (size_t i = 0; s[i] && n + 8 < cap; i++) {
        if (i == max) {
            memcpy(buf + n, "...", 3);
            n += 3;
            break;
        }
        unsigned char ch = (unsigned char)s[i];
        if (ch == '"' || ch == '\\') {
            buf[n++] = '\\';
            buf[n++] = (char)ch;
        } else if (ch < 0x20 || ch == 0x7f) {
            n += (size_t)snprintf(buf + n, cap - n, "\\u%04x", ch);
        } else {
            buf[n++] = (char)ch;
        }
    }
    buf[n] = '\0';
}

/* "value" quoted for a message. */
static void quote(char *out, size_t cap, const char *s) {
    if (cap < 3)
        return;
    out[0] = '"';
    out[1] = '\0';
    append_escaped(out, cap - 1, s, 60);
    strcat(out, "\"");
}

static bool is_ident(const char *s) {
    if (!((*s >= 'a' && *s <= 'z') || (*s >= 'A' && *s <= 'Z') || *s == '_'))
        return false;
    for (s++; *s; s++)
        if (!((*s >= 'a' && *s <= 'z') || (*s >= 'A' && *s <= 'Z') ||
              (*s >= '0' && *s <= '9') || *s == '_'))
            return false;
    return true;
}

/* One JSONPath step: .name, or ["name"] when the name is not an identifier. */
static void path_append(char *path, size_t cap, const char *key) {
    size_t n = strlen(path);
    if (n + 12 >= cap)
        return;
    if (is_ident(key) && strlen(key) <= 40) {
        snprintf(path + n, cap - n, ".%s", key);
        return;
    }
    strcat(path, "[\"");
    append_escaped(path, cap - 3, key, 40);
    strcat(path, "\"]");
}

static void fill_err(tf_config_err *err, int code, const char *file, const char *path,
                     long line, long col, const char *reason) {
    err->code = code;
    snprintf(err->path, sizeof(err->path), "%s", path);
    err->line = line;
    err->column = col;
    snprintf(err->reason, sizeof(err->reason), "%s", reason);
    char where[64] = "";
    if (line > 0)
        format(where, sizeof(where), "line %ld, column %ld: ", line, col);
    format(err->msg, sizeof(err->msg), "%s%s%s%s%s%s", file ? file : "", file ? ": " : "",
           where, path, path[0] ? ": " : "", reason);
}

/* Numbers in messages: whole numbers without a fraction, the rest as %g. */
static void fmt_num(char *out, size_t cap, double d) {
    if (d > -1e15 && d < 1e15 && d == (double)(long long)d)
        snprintf(out, cap, "%lld", (long long)d);
    else
        snprintf(out, cap, "%g", d);
}

/* ---- value checks shared by the file and the command line ---- */

static int check_uint(const key_def *k, double d, char *why, size_t cap) {
    char v[48];
    fmt_num(v, sizeof(v), d);
    if (d < (double)k->umin) {
        format(why, cap, "%s is below the minimum %u", v, k->umin);
        return TF_E_RANGE;
    }
    if (d > (double)k->umax) {
        format(why, cap, "%s is above the maximum %u", v, k->umax);
        return TF_E_RANGE;
    }
    /* In range, so the conversion is defined. */
    if (d != (double)(uint32_t)d) {
        format(why, cap, "%s is not a whole number", v);
        return TF_E_ARG;
    }
    return 0;
}

static int check_double(const key_def *k, double d, char *why, size_t cap) {
    char v[48], lim[48];
    fmt_num(v, sizeof(v), d);
    if (d < k->dmin) {
        fmt_num(lim, sizeof(lim), k->dmin);
        format(why, cap, "%s is below the minimum %s", v, lim);
        return TF_E_RANGE;
    }
    if (d > k->dmax) {
        fmt_num(lim, sizeof(lim), k->dmax);
        format(why, cap, "%s is above the maximum %s", v, lim);
        return TF_E_RANGE;
    }
    return 0;
}

static int check_string(const key_def *k, const char *s, char *why, size_t cap) {
    char q[80], w[160] = "";
    int r = k->check(k, s, w, sizeof(w));
    if (r < 0) {
        quote(q, sizeof(q), s);
        format(why, cap, "%s %s", q, w);
    }
    return r;
}

/* ---- address validators ---- */

static bool is_digit(char ch) {
    return ch >= '0' && ch <= '9';
}

static bool is_ipv4(const char *s) {
    struct in_addr a;
    return inet_pton(AF_INET, s, &a) == 1;
}

/* A DNS name: dot-separated labels of letters, digits and '-', each 1..63 bytes and not
 * starting or ending with '-'. All-numeric names are left to the IPv4 check. */
static bool is_hostname(const char *s) {
    size_t n = strlen(s), label = 0;
    bool alpha = false;
    if (n == 0 || n > 253)
        return false;
    for (size_t i = 0; i <= n; i++) {
        char ch = s[i];
        if (ch == '.' || ch == '\0') {
            if (label == 0 || s[i - 1] == '-')
                return false;
            label = 0;
            continue;
        }
        if (!((ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || is_digit(ch) ||
              ch == '-'))
            return false;
        if (label == 0 && ch == '-')
            return false;
        if (++label > 63)
            return false;
        alpha |= !is_digit(ch);
    }
    return alpha;
}

enum { HOST_IPV4 = 1, HOST_IPV6 = 2, HOST_NAME = 4 };

/* HOST[:PORT] with HOST one of the allowed kinds ([IPv6] in brackets). why gets a sentence
 * end on failure. */
static int split_hp(const char *s, int hosts, bool port_optional, uint16_t def_port,
                    unsigned port_min, tf_config_addr *out, char *why, size_t cap) {
    tf_config_addr a;
    memset(&a, 0, sizeof(a));
    const char *port = NULL;
    size_t hlen;
    bool v6 = false;
    if (s[0] == '[') {
        const char *close = strchr(s, ']');
        if (!(hosts & HOST_IPV6) || !close) {
            format(why, cap, "is not a valid address%s",
                   hosts & HOST_IPV6 ? "" : " (IPv4 only)");
            return TF_E_ARG;
        }
        hlen = (size_t)(close - s - 1);
        if (close[1] == ':')
            port = close + 2;
        else if (close[1] != '\0') {
            format(why, cap, "has text after the address");
            return TF_E_ARG;
        }
        s++;
        v6 = true;
    } else {
        const char *colon = strchr(s, ':');
        if (colon && strchr(colon + 1, ':')) {
            format(why, cap, "%s", hosts & HOST_IPV6 ? "needs brackets around an IPv6 address"
                                                     : "is not a valid address (IPv4 only)");
            return TF_E_ARG;
        }
        hlen = colon ? (size_t)(colon - s) : strlen(s);
        port = colon ? colon + 1 : NULL;
    }
    if (hlen == 0) {
        format(why, cap, "has no host");
        return TF_E_ARG;
    }
    if (hlen >= sizeof(a.host)) {
        format(why, cap, "has a host name longer than 255 bytes");
        return TF_E_ARG;
    }
    memcpy(a.host, s, hlen);
    a.host[hlen] = '\0';
    if (v6) {
        struct in6_addr a6;
        if (inet_pton(AF_INET6, a.host, &a6) != 1) {
            format(why, cap, "is not a valid IPv6 address");
            return TF_E_ARG;
        }
    } else if (!is_ipv4(a.host) && !((hosts & HOST_NAME) && is_hostname(a.host))) {
        format(why, cap, "%s",
               (hosts & HOST_NAME)   ? "has an invalid host name or address"
               : (hosts & HOST_IPV6) ? "has a host that is not a numeric IPv4 or [IPv6] address"
                                     : "has a host that is not a numeric IPv4 address");
        return TF_E_ARG;
    }
    if (!port) {
        if (!port_optional) {
            format(why, cap, "has no port");
            return TF_E_ARG;
        }
        a.port = def_port;
    } else {
        unsigned long p = 0;
        size_t i = 0;
        for (; i < 6 && is_digit(port[i]); i++)
            p = p * 10 + (unsigned long)(port[i] - '0');
        if (i == 0 || port[i] != '\0' || p < port_min || p > 65535) {
            format(why, cap, "has a bad port (expected %u..65535)", port_min);
            return TF_E_ARG;
        }
        a.port = (uint16_t)p;
    }
    *out = a;
    return 0;
}

int tf_config_split_url(const char *url, tf_upstream_mode *ret_mode, tf_config_addr *ret_addr) {
    char why[128];
    tf_config_addr a;
    int r;
    if (!url)
        return TF_E_ARG;
    if (strncmp(url, "tcp://", 6) == 0) {
        r = split_hp(url + 6, HOST_IPV4 | HOST_IPV6 | HOST_NAME, false, 0, 1, &a, why,
                     sizeof(why));
        if (r == 0) {
            *ret_mode = TF_UPSTREAM_TCP;
            *ret_addr = a;
        }
        return r;
    }
    if (strncmp(url, "sdk2://", 7) == 0) {
        r = split_hp(url + 7, HOST_IPV4, true, TF_CONFIG_SDK2_REQUEST_PORT, 1, &a, why,
                     sizeof(why));
        if (r == 0) {
            *ret_mode = TF_UPSTREAM_SDK2;
            *ret_addr = a;
        }
        return r;
    }
    return TF_E_ARG;
}

int tf_config_split_hostport(const char *s, tf_config_addr *ret_addr) {
    char why[128];
    return s ? split_hp(s, HOST_IPV4 | HOST_IPV6, false, 0, 0, ret_addr, why, sizeof(why))
             : TF_E_ARG;
}

static int check_url(const key_def *k, const char *s, char *why, size_t cap) {
    (void)k;
    tf_config_addr a;
    if (strncmp(s, "tcp://", 6) == 0)
        return split_hp(s + 6, HOST_IPV4 | HOST_IPV6 | HOST_NAME, false, 0, 1, &a, why, cap);
    if (strncmp(s, "sdk2://", 7) == 0)
        return split_hp(s + 7, HOST_IPV4, true, TF_CONFIG_SDK2_REQUEST_PORT, 1, &a, why, cap);
    format(why, cap, "does not start with tcp:// or sdk2://");
    return TF_E_ARG;
}

static int check_listen(const key_def *k, const char *s, char *why, size_t cap) {
    (void)k;
    tf_config_addr a;
    return split_hp(s, HOST_IPV4 | HOST_IPV6, false, 0, 0, &a, why, cap);
}

static int check_group(const key_def *k, const char *s, char *why, size_t cap) {
    (void)k;
    tf_config_addr a;
    int r = split_hp(s, HOST_IPV4, false, 0, 1, &a, why, cap);
    if (r < 0)
        return r;
    struct in_addr in;
    inet_pton(AF_INET, a.host, &in);
    unsigned first = ntohl(in.s_addr) >> 24;
    if (first < 224 || first > 239) {
        format(why, cap, "is not a multicast address (224.0.0.0 to 239.255.255.255)");
        return TF_E_ARG;
    }
    return 0;
}

static int check_ipv4(const key_def *k, const char *s, char *why, size_t cap) {
    (void)k;
    if (is_ipv4(s))
        return 0;
    format(why, cap, "is not a numeric IPv4 address");
    return TF_E_ARG;
}

/* The values are the bounds text after "one of ", separated by ", ". */
static int check_enum(const key_def *k, const char *s, char *why, size_t cap) {
    const char *p = k->pub.bounds + strlen("one of ");
    size_t n = strlen(s);
    while (*p) {
        const char *end = strchr(p, ',');
        size_t len = end ? (size_t)(end - p) : strlen(p);
        if (len == n && memcmp(p, s, n) == 0)
            return 0;
        p += len;
        while (*p == ',' || *p == ' ')
            p++;
    }
    format(why, cap, "is not %s", k->pub.bounds);
    return TF_E_ARG;
}

/* sun_path holds 108 bytes with the NUL. */
static int check_sock_path(const key_def *k, const char *s, char *why, size_t cap) {
    (void)k;
    if (strlen(s) <= 107)
        return 0;
    format(why, cap, "is longer than 107 bytes, the limit of a Unix socket path");
    return TF_E_ARG;
}

/* Names of solo bodies and markers follow the stream's limit (TF_NAME_MAX with the NUL). */
static int check_name(const char *s, const char *what, char *why, size_t cap) {
    if (s[0] == '\0') {
        format(why, cap, "empty %s name", what);
        return TF_E_ARG;
    }
    if (strlen(s) >= TF_NAME_MAX) {
        format(why, cap, "%s name longer than %d bytes", what, TF_NAME_MAX - 1);
        return TF_E_NAME_LONG;
    }
    return 0;
}

static int check_file(const char *s, char *why, size_t cap) {
    if (s[0] == '\0') {
        format(why, cap, "empty file name");
        return TF_E_ARG;
    }
    if (strlen(s) > 4095) {
        format(why, cap, "file name longer than 4095 bytes");
        return TF_E_NAME_LONG;
    }
    return 0;
}

/* Relations between keys, checked once every key has its value. changed is the key a
 * command-line override has just set, so the message can be about it; NULL after a file. */
static int check_cross(const tf_config *c, const key_def *changed, const key_def **ret_key,
                       char *why, size_t cap) {
    if (c->upstream.reconnect_max_ms >= c->upstream.reconnect_min_ms)
        return 0;
    const key_def *min = find_key("upstream.reconnect_min_ms");
    if (changed == min) {
        *ret_key = min;
        format(why, cap, "%u is above upstream.reconnect_max_ms (%u)",
               c->upstream.reconnect_min_ms, c->upstream.reconnect_max_ms);
    } else {
        *ret_key = find_key("upstream.reconnect_max_ms");
        format(why, cap, "%u is below upstream.reconnect_min_ms (%u)",
               c->upstream.reconnect_max_ms, c->upstream.reconnect_min_ms);
    }
    return TF_E_RANGE;
}

/* ---- comments, and the location of a node in the text ---- */

/* Blanks // and / * * / comments to spaces (newlines kept) so offsets, lines and columns
 * stay those of the file. NUL bytes are refused here, outside comments. */
static int strip_comments(char *s, size_t len, size_t *ret_off, const char **ret_why) {
    bool in_str = false;
    for (size_t i = 0; i < len; i++) {
        unsigned char ch = (unsigned char)s[i];
        if (ch == '\0') {
            *ret_off = i;
            *ret_why = "syntax error (NUL byte)";
            return TF_E_SYNTAX;
        }
        if (in_str) {
            if (ch == '"') {
                in_str = false;
            } else if (ch == '\\' && i + 1 < len) {
                i++; /* the escaped character cannot end the string */
                if (s[i] == '\0') {
                    *ret_off = i;
                    *ret_why = "syntax error (NUL byte)";
                    return TF_E_SYNTAX;
                }
            }
            continue;
        }
        if (ch == '"') {
            in_str = true;
        } else if (ch == '/' && i + 1 < len && s[i + 1] == '/') {
            for (; i < len && s[i] != '\n'; i++)
                s[i] = ' ';
        } else if (ch == '/' && i + 1 < len && s[i + 1] == '*') {
            size_t start = i;
            s[i] = s[i + 1] = ' ';
            for (i += 2; i + 1 < len && !(s[i] == '*' && s[i + 1] == '/'); i++)
                if (s[i] != '\n')
                    s[i] = ' ';
            if (i + 1 >= len) {
                *ret_off = start;
                *ret_why = "syntax error (unterminated comment)";
                return TF_E_SYNTAX;
            }
            s[i] = s[i + 1] = ' ';
            i++;
        }
    }
    return 0;
}

static void line_col(const char *s, size_t len, size_t off, long *ret_line, long *ret_col) {
    long line = 1, col = 1;
    if (off > len)
        off = len;
    for (size_t i = 0; i < off; i++) {
        if (s[i] == '\n') {
            line++;
            col = 1;
        } else {
            col++;
        }
    }
    *ret_line = line;
    *ret_col = col;
}

/* cJSON takes every byte up to the space as white space; so do we. */
static size_t skip_ws(const char *s, size_t len, size_t i) {
    while (i < len && (unsigned char)s[i] <= ' ')
        i++;
    return i;
}

static size_t skip_string(const char *s, size_t len, size_t i) {
    for (i++; i < len && s[i] != '"'; i++)
        if (s[i] == '\\')
            i++;
    return i < len ? i + 1 : len;
}

static size_t skip_value(const char *s, size_t len, size_t i) {
    if (i >= len)
        return len;
    if (s[i] == '"')
        return skip_string(s, len, i);
    if (s[i] == '{' || s[i] == '[') {
        size_t depth = 0;
        while (i < len) {
            char ch = s[i];
            if (ch == '"') {
                i = skip_string(s, len, i);
                continue;
            }
            if (ch == '{' || ch == '[')
                depth++;
            else if ((ch == '}' || ch == ']') && --depth == 0)
                return i + 1;
            i++;
        }
        return len;
    }
    while (i < len && !strchr(",}] \t\r\n", s[i]))
        i++;
    return i;
}

/* The offset of the member reached by following member indices idx[0..depth-1] from the
 * root object, at its key or at its value. The text has been accepted by cJSON, whose
 * children keep the order of the text, so the walk only skips. */
static size_t locate(const char *s, size_t len, const int *idx, int depth, bool at_key) {
    size_t i = 0;
    if (len >= 3 && memcmp(s, "\xef\xbb\xbf", 3) == 0)
        i = 3;
    i = skip_ws(s, len, i);
    for (int d = 0; d < depth && i < len; d++) {
        i = skip_ws(s, len, i + 1); /* past '{' */
        for (int m = 0; m < idx[d] && i < len; m++) {
            i = skip_ws(s, len, skip_string(s, len, i));
            i = skip_ws(s, len, i + 1); /* past ':' */
            i = skip_ws(s, len, skip_value(s, len, i));
            i = skip_ws(s, len, i + 1); /* past ',' */
        }
        if (d == depth - 1 && at_key)
            break;
        i = skip_ws(s, len, skip_string(s, len, i));
        i = skip_ws(s, len, i + 1);
    }
    return i < len ? i : len;
}

/* ---- strict syntax ---- */

/* JSON as RFC 8259 has it, checked before cJSON sees the text: cJSON is lenient in places
 * (leading zeros, any control byte as white space) and places its error a byte early or
 * late, while a config error should point at the exact character. The walk is iterative
 * with a small depth limit, so no input can exhaust the stack. */
#define MAX_NESTING 64

static bool json_ws(char ch) {
    return ch == ' ' || ch == '\t' || ch == '\n' || ch == '\r';
}

static size_t json_skip_ws(const char *s, size_t len, size_t i) {
    while (i < len && json_ws(s[i]))
        i++;
    return i;
}

static int hex4(const char *s, size_t len, size_t i) {
    int v = 0;
    if (i + 4 > len)
        return -1;
    for (size_t k = i; k < i + 4; k++) {
        char ch = s[k];
        int d = ch >= '0' && ch <= '9'   ? ch - '0'
                : ch >= 'a' && ch <= 'f' ? ch - 'a' + 10
                : ch >= 'A' && ch <= 'F' ? ch - 'A' + 10
                                         : -1;
        if (d < 0)
            return -1;
        v = v * 16 + d;
    }
    return v;
}

/* A string at s[*i] == '"'; *i ends past the closing quote, or at the fault. */
static const char *json_string(const char *s, size_t len, size_t *i) {
    size_t start = *i;
    for (size_t k = start + 1; k < len; k++) {
        unsigned char ch = (unsigned char)s[k];
        if (ch == '"') {
            *i = k + 1;
            return NULL;
        }
        if (ch < 0x20) {
            *i = k;
            return "syntax error (control character in a string)";
        }
        if (ch != '\\')
            continue;
        if (k + 1 >= len)
            break;
        char e = s[k + 1];
        if (strchr("\"\\/bfnrt", e)) {
            k++;
            continue;
        }
        int u = e == 'u' ? hex4(s, len, k + 2) : -1;
        if (u < 0) {
            *i = k;
            return "syntax error (bad escape in a string)";
        }
        /* cJSON would end the string at \u0000 and silently drop the rest. */
        if (u == 0) {
            *i = k;
            return "syntax error (\\u0000 is not allowed in a string)";
        }
        /* cJSON refuses unpaired UTF-16 surrogates: so do we, at the escape. */
        if (u >= 0xdc00 && u <= 0xdfff) {
            *i = k;
            return "syntax error (unpaired surrogate in a \\u escape)";
        }
        if (u >= 0xd800 && u <= 0xdbff) {
            int lo = k + 7 < len && s[k + 6] == '\\' && s[k + 7] == 'u' ? hex4(s, len, k + 8)
                                                                          : -1;
            if (lo < 0xdc00 || lo > 0xdfff) {
                *i = k;
                return "syntax error (unpaired surrogate in a \\u escape)";
            }
            k += 6;
        }
        k += 5;
    }
    *i = start;
    return "syntax error (unterminated string)";
}

static bool json_digit(const char *s, size_t len, size_t i) {
    return i < len && s[i] >= '0' && s[i] <= '9';
}

static const char *json_number(const char *s, size_t len, size_t *i) {
    size_t k = *i;
    if (k < len && s[k] == '-')
        k++;
    if (!json_digit(s, len, k))
        goto bad;
    if (s[k] == '0') {
        k++;
        if (json_digit(s, len, k))
            goto bad;
    } else {
        while (json_digit(s, len, k))
            k++;
    }
    if (k < len && s[k] == '.') {
        if (!json_digit(s, len, ++k))
            goto bad;
        while (json_digit(s, len, k))
            k++;
    }
    if (k < len && (s[k] == 'e' || s[k] == 'E')) {
        k++;
        if (k < len && (s[k] == '+' || s[k] == '-'))
            k++;
        if (!json_digit(s, len, k))
            goto bad;
        while (json_digit(s, len, k))
            k++;
    }
    *i = k;
    return NULL;
bad:
    return "syntax error (bad number)";
}

/* 0, or TF_E_SYNTAX with *ret_off at the fault and *ret_why a sentence. */
static int json_check(const char *s, size_t len, size_t *ret_off, const char **ret_why) {
    char stack[MAX_NESTING];
    int depth = 0;
    size_t i = 0;
    const char *why = NULL;
    if (len >= 3 && memcmp(s, "\xef\xbb\xbf", 3) == 0)
        i = 3;
    i = json_skip_ws(s, len, i);
    if (i >= len) {
        why = "syntax error (no JSON object)";
        goto fail;
    }
    for (;;) {
        /* A value. */
        i = json_skip_ws(s, len, i);
        if (i >= len) {
            why = "syntax error (unexpected end of file)";
            goto fail;
        }
        char ch = s[i];
        if (ch == '{' || ch == '[') {
            if (depth == MAX_NESTING) {
                why = "syntax error (nested too deeply)";
                goto fail;
            }
            stack[depth++] = ch;
            i = json_skip_ws(s, len, i + 1);
            if (i < len && s[i] == (ch == '{' ? '}' : ']')) {
                depth--;
                i++;
                goto after_value;
            }
            if (ch == '[')
                continue;
            goto key;
        }
        if (ch == '"') {
            if ((why = json_string(s, len, &i)))
                goto fail;
        } else if (ch == '-' || (ch >= '0' && ch <= '9')) {
            if ((why = json_number(s, len, &i)))
                goto fail;
        } else {
            static const char *const words[] = {"true", "false", "null"};
            size_t k = 0;
            for (; k < 3; k++) {
                size_t n = strlen(words[k]);
                if (i + n <= len && memcmp(s + i, words[k], n) == 0) {
                    i += n;
                    break;
                }
            }
            if (k == 3) {
                why = "syntax error (expected a value)";
                goto fail;
            }
        }
    after_value:
        for (;;) {
            i = json_skip_ws(s, len, i);
            if (depth == 0) {
                if (i < len) {
                    why = "syntax error (text after the end of the object)";
                    goto fail;
                }
                return 0;
            }
            char close = stack[depth - 1] == '{' ? '}' : ']';
            if (i < len && s[i] == close) {
                depth--;
                i++;
                continue;
            }
            if (i < len && s[i] == ',') {
                i = json_skip_ws(s, len, i + 1);
                break;
            }
            why = i >= len ? "syntax error (unexpected end of file)"
                  : close == '}' ? "syntax error (expected ',' or '}')"
                                 : "syntax error (expected ',' or ']')";
            goto fail;
        }
        if (stack[depth - 1] == '[')
            continue;
    key:
        /* An object member: "key" : value. */
        if (i >= len || s[i] != '"') {
            why = i >= len ? "syntax error (unexpected end of file)"
                           : "syntax error (expected a string key)";
            goto fail;
        }
        if ((why = json_string(s, len, &i)))
            goto fail;
        i = json_skip_ws(s, len, i);
        if (i >= len || s[i] != ':') {
            why = i >= len ? "syntax error (unexpected end of file)"
                           : "syntax error (expected ':')";
            goto fail;
        }
        i++;
    }
fail:
    *ret_off = i;
    *ret_why = why;
    return TF_E_SYNTAX;
}

/* ---- parsing the file ---- */

#define MAX_DEPTH 4

typedef struct pctx {
    const char *text; /* comments blanked; NULL for command-line input */
    size_t len;
    const char *file;
    tf_config_err *err;
    int depth;
    int idx[MAX_DEPTH];
    char path[160];
    int where[N_KEYS][2]; /* member indices of each key the file set; -1 when it did not */
} pctx;

static size_t push(pctx *p, int index, const char *key) {
    size_t mark = strlen(p->path);
    if (p->depth < MAX_DEPTH)
        p->idx[p->depth] = index;
    p->depth++;
    path_append(p->path, sizeof(p->path), key);
    return mark;
}

static void pop(pctx *p, size_t mark) {
    p->depth--;
    p->path[mark] = '\0';
}

static int fail(pctx *p, int code, bool at_key, const char *fmt, ...)
    __attribute__((format(printf, 4, 5)));
static int fail(pctx *p, int code, bool at_key, const char *fmt, ...) {
    char reason[256];
    va_list ap;
    va_start(ap, fmt);
    vformat(reason, sizeof(reason), fmt, ap);
    va_end(ap);
    long line = 0, col = 0;
    if (p->text) {
        int depth = p->depth < MAX_DEPTH ? p->depth : MAX_DEPTH;
        size_t off = locate(p->text, p->len, p->idx, depth, at_key);
        line_col(p->text, p->len, off, &line, &col);
    }
    fill_err(p->err, code, p->file, p->path, line, col, reason);
    return code;
}

static const char *json_type(const cJSON *v) {
    if (cJSON_IsBool(v))
        return "a boolean";
    if (cJSON_IsNull(v))
        return "null";
    if (cJSON_IsNumber(v))
        return "a number";
    if (cJSON_IsString(v))
        return "a string";
    if (cJSON_IsArray(v))
        return "an array";
    if (cJSON_IsObject(v))
        return "an object";
    return "an invalid value";
}

static int expect_object(pctx *p, const cJSON *v) {
    if (cJSON_IsObject(v))
        return 0;
    return fail(p, TF_E_ARG, false, "expected an object, not %s", json_type(v));
}

static char *dup_str(const char *s) {
    size_t n = strlen(s) + 1;
    char *d = malloc(n);
    if (d)
        memcpy(d, s, n);
    return d;
}

/* Replaces a string key's value; the old one is freed. */
static int put_str(tf_config *c, const key_def *k, const char *s) {
    const char **slot = (const char **)field(c, k);
    const char *v = strcmp(s, k->def_s) == 0 ? k->def_s : dup_str(s);
    if (!v)
        return TF_E_NOMEM;
    free_str(k, *slot);
    *slot = v;
    return 0;
}

static int apply_value(pctx *p, tf_config *c, const key_def *k, const cJSON *v) {
    char why[200];
    int r;
    switch (k->type) {
    case T_BOOL:
        if (!cJSON_IsBool(v))
            return fail(p, TF_E_ARG, false, "expected true or false, not %s", json_type(v));
        *(bool *)field(c, k) = cJSON_IsTrue(v);
        return 0;
    case T_UINT:
        if (!cJSON_IsNumber(v))
            return fail(p, TF_E_ARG, false, "expected a number, not %s", json_type(v));
        if ((r = check_uint(k, v->valuedouble, why, sizeof(why))) < 0)
            return fail(p, r, false, "%s", why);
        *(uint32_t *)field(c, k) = (uint32_t)v->valuedouble;
        return 0;
    case T_DOUBLE:
        if (!cJSON_IsNumber(v))
            return fail(p, TF_E_ARG, false, "expected a number, not %s", json_type(v));
        if ((r = check_double(k, v->valuedouble, why, sizeof(why))) < 0)
            return fail(p, r, false, "%s", why);
        *(double *)field(c, k) = v->valuedouble;
        return 0;
    case T_STRING:
        if (!cJSON_IsString(v))
            return fail(p, TF_E_ARG, false, "expected a string, not %s", json_type(v));
        if ((r = check_string(k, v->valuestring, why, sizeof(why))) < 0)
            return fail(p, r, false, "%s", why);
        if ((r = put_str(c, k, v->valuestring)) < 0)
            return fail(p, r, false, "out of memory");
        return 0;
    case T_SOLO:
        break;
    }
    return TF_E_ARG;
}

typedef struct name_at {
    const char *name;
    int index; /* position in the object */
} name_at;

static int cmp_name_at(const void *a, const void *b) {
    const name_at *x = a, *y = b;
    int r = strcmp(x->name, y->name);
    return r ? r : (x->index > y->index) - (x->index < y->index);
}

/* The markers map of one solo body: names checked, duplicates found by sorting (a map may
 * hold a thousand entries, too many to compare pairwise in a fuzzer). */
static int parse_markers(pctx *p, tf_config_solo *s, const cJSON *obj) {
    int r = expect_object(p, obj);
    if (r < 0)
        return r;
    size_t n = 0;
    for (const cJSON *m = obj->child; m; m = m->next)
        n++;
    if (n == 0)
        return 0;
    if (n > TF_CONFIG_MAX_SOLO_MARKERS)
        return fail(p, TF_E_MARKERS, false, "more than %d markers", TF_CONFIG_MAX_SOLO_MARKERS);
    s->markers = calloc(n, sizeof(*s->markers));
    if (!s->markers)
        return fail(p, TF_E_NOMEM, false, "out of memory");
    int i = 0;
    char why[200];
    for (const cJSON *m = obj->child; m; m = m->next, i++) {
        size_t mark = push(p, i, m->string);
        if ((r = check_name(m->string, "marker", why, sizeof(why))) < 0)
            return fail(p, r, true, "%s", why);
        if (!cJSON_IsString(m))
            return fail(p, TF_E_ARG, false, "expected a string, not %s", json_type(m));
        if ((r = check_name(m->valuestring, "marker", why, sizeof(why))) < 0)
            return fail(p, r, false, "%s", why);
        tf_config_marker_map *e = &s->markers[s->n_markers];
        e->stream = dup_str(m->string);
        e->file = dup_str(m->valuestring);
        if (e->stream || e->file)
            s->n_markers++;
        if (!e->stream || !e->file)
            return fail(p, TF_E_NOMEM, false, "out of memory");
        pop(p, mark);
    }
    /* Sorted by name then position, every repeat sits right after an earlier twin; the
     * repeat with the lowest position is the first duplicate in file order. */
    name_at *names = malloc(n * sizeof(*names));
    if (!names)
        return fail(p, TF_E_NOMEM, false, "out of memory");
    for (size_t k = 0; k < n; k++)
        names[k] = (name_at){s->markers[k].stream, (int)k};
    qsort(names, n, sizeof(*names), cmp_name_at);
    int dup = -1;
    for (size_t k = 1; k < n; k++)
        if (strcmp(names[k - 1].name, names[k].name) == 0 &&
            (dup < 0 || names[k].index < dup))
            dup = names[k].index;
    free(names);
    if (dup >= 0) {
        size_t mark = push(p, dup, s->markers[dup].stream);
        r = fail(p, TF_E_ARG, true, "duplicate key");
        pop(p, mark);
        return r;
    }
    return 0;
}

static int parse_solo_body(pctx *p, tf_config_solo *s, const cJSON *body) {
    int r = expect_object(p, body);
    if (r < 0)
        return r;
    const cJSON *file = NULL, *markers = NULL;
    int i = 0;
    char why[200];
    for (const cJSON *m = body->child; m; m = m->next, i++) {
        size_t mark = push(p, i, m->string);
        const cJSON **slot = strcmp(m->string, "file") == 0      ? &file
                             : strcmp(m->string, "markers") == 0 ? &markers
                                                                 : NULL;
        if (!slot)
            return fail(p, TF_E_NOTFOUND, true, "unknown key (a solo body has file and markers)");
        if (*slot)
            return fail(p, TF_E_ARG, true, "duplicate key");
        *slot = m;
        if (slot == &file) {
            if (!cJSON_IsString(m))
                return fail(p, TF_E_ARG, false, "expected a string, not %s", json_type(m));
            if ((r = check_file(m->valuestring, why, sizeof(why))) < 0)
                return fail(p, r, false, "%s", why);
            if (!(s->file = dup_str(m->valuestring)))
                return fail(p, TF_E_NOMEM, false, "out of memory");
        } else if ((r = parse_markers(p, s, m)) < 0) {
            return r;
        }
        pop(p, mark);
    }
    if (!file)
        return fail(p, TF_E_ARG, false, "the key \"file\" is required");
    return 0;
}

static int parse_solo(pctx *p, tf_config *c, const cJSON *obj) {
    int r = expect_object(p, obj);
    if (r < 0)
        return r;
    size_t n = 0;
    for (const cJSON *b = obj->child; b; b = b->next)
        n++;
    if (n == 0)
        return 0;
    c->solo = calloc(n < TF_CONFIG_MAX_SOLO ? n : TF_CONFIG_MAX_SOLO, sizeof(*c->solo));
    if (!c->solo)
        return fail(p, TF_E_NOMEM, false, "out of memory");
    int i = 0;
    char why[200];
    for (const cJSON *b = obj->child; b; b = b->next, i++) {
        size_t mark = push(p, i, b->string);
        if (i >= TF_CONFIG_MAX_SOLO)
            return fail(p, TF_E_BODIES, true, "more than %d solo bodies", TF_CONFIG_MAX_SOLO);
        if ((r = check_name(b->string, "body", why, sizeof(why))) < 0)
            return fail(p, r, true, "%s", why);
        for (size_t k = 0; k < c->n_solo; k++)
            if (strcmp(c->solo[k].body, b->string) == 0)
                return fail(p, TF_E_ARG, true, "duplicate key");
        tf_config_solo *s = &c->solo[c->n_solo++];
        if (!(s->body = dup_str(b->string)))
            return fail(p, TF_E_NOMEM, true, "out of memory");
        if ((r = parse_solo_body(p, s, b)) < 0)
            return r;
        pop(p, mark);
    }
    return 0;
}

static bool section_is(const key_def *k, const char *name) {
    size_t n = strlen(name);
    return strncmp(k->pub.path, name, n) == 0 && k->pub.path[n] == '.';
}

static int parse_section(pctx *p, tf_config *c, const char *name, const cJSON *obj,
                         bool *seen) {
    int r = expect_object(p, obj);
    if (r < 0)
        return r;
    char full[128];
    int i = 0;
    for (const cJSON *m = obj->child; m; m = m->next, i++) {
        size_t mark = push(p, i, m->string);
        const key_def *k = NULL;
        if (strlen(m->string) < 64) {
            format(full, sizeof(full), "%s.%s", name, m->string);
            k = find_key(full);
        }
        if (!k)
            return fail(p, TF_E_NOTFOUND, true, "unknown key");
        size_t ki = (size_t)(k - keys);
        if (seen[ki])
            return fail(p, TF_E_ARG, true, "duplicate key");
        seen[ki] = true;
        p->where[ki][0] = p->idx[0];
        p->where[ki][1] = i;
        if ((r = apply_value(p, c, k, m)) < 0)
            return r;
        pop(p, mark);
    }
    return 0;
}

static int apply_root(pctx *p, tf_config *c, const cJSON *root) {
    bool seen[N_KEYS] = {false};
    bool seen_solo = false;
    int r = expect_object(p, root);
    if (r < 0)
        return r;
    int i = 0;
    for (const cJSON *m = root->child; m; m = m->next, i++) {
        size_t mark = push(p, i, m->string);
        const key_def *sec = NULL;
        for (size_t k = 0; k < N_KEYS && !sec; k++)
            if (keys[k].type != T_SOLO && section_is(&keys[k], m->string))
                sec = &keys[k];
        if (strcmp(m->string, "solo") == 0) {
            if (seen_solo)
                return fail(p, TF_E_ARG, true, "duplicate key");
            seen_solo = true;
            if ((r = parse_solo(p, c, m)) < 0)
                return r;
        } else if (!sec) {
            return fail(p, TF_E_NOTFOUND, true, "unknown key");
        } else {
            /* Only known section names get here, so this scan is short. */
            for (const cJSON *prev = root->child; prev != m; prev = prev->next)
                if (strcmp(prev->string, m->string) == 0)
                    return fail(p, TF_E_ARG, true, "duplicate key");
            if ((r = parse_section(p, c, m->string, m, seen)) < 0)
                return r;
        }
        pop(p, mark);
    }
    return 0;
}

static int finish(pctx *p, tf_config *c) {
    char why[200];
    const key_def *k = NULL;
    int r = check_cross(c, NULL, &k, why, sizeof(why));
    if (r < 0) {
        /* The relation is about final values, which may be defaults: name the key, and
         * place it in the text when the file set it. */
        size_t ki = (size_t)(k - keys);
        snprintf(p->path, sizeof(p->path), "$.%s", k->pub.path);
        p->depth = 0;
        if (p->where[ki][0] >= 0) {
            p->idx[0] = p->where[ki][0];
            p->idx[1] = p->where[ki][1];
            p->depth = 2;
        } else {
            p->text = NULL;
        }
        return fail(p, r, false, "%s", why);
    }
    return 0;
}

int tf_config_parse(tf_config *ret, const char *text, size_t len, const char *file_name,
                    tf_config_err *err) {
    tf_config_err dummy;
    if (!err)
        err = &dummy;
    memset(err, 0, sizeof(*err));
    if (len > TF_CONFIG_MAX_FILE) {
        char why[128];
        format(why, sizeof(why), "the file is %zu bytes, more than the limit of %u", len,
               TF_CONFIG_MAX_FILE);
        fill_err(err, TF_E_TOO_LARGE, file_name, "", 0, 0, why);
        return TF_E_TOO_LARGE;
    }
    if (!text && len) {
        fill_err(err, TF_E_ARG, file_name, "", 0, 0, "no text");
        return TF_E_ARG;
    }
    char *buf = malloc(len + 1);
    if (!buf) {
        fill_err(err, TF_E_NOMEM, file_name, "", 0, 0, "out of memory");
        return TF_E_NOMEM;
    }
    if (len)
        memcpy(buf, text, len);
    buf[len] = '\0';

    long line, col;
    size_t off = 0;
    const char *why = NULL;
    int r = strip_comments(buf, len, &off, &why);
    if (r == 0)
        r = json_check(buf, len, &off, &why);
    if (r < 0) {
        line_col(buf, len, off, &line, &col);
        fill_err(err, r, file_name, "", line, col, why);
        free(buf);
        return r;
    }
    /* The text is valid JSON by now; cJSON can still run out of memory. */
    const char *end = NULL;
    cJSON *root = cJSON_ParseWithLengthOpts(buf, len, &end, false);
    if (!root) {
        off = end ? (size_t)(end - buf) : 0;
        line_col(buf, len, off, &line, &col);
        fill_err(err, TF_E_NOMEM, file_name, "", line, col, "cJSON could not parse the text "
                                                            "(out of memory?)");
        free(buf);
        return TF_E_NOMEM;
    }

    tf_config c;
    tf_config_init(&c);
    pctx p = {.text = buf, .len = len, .file = file_name, .err = err, .path = "$"};
    for (size_t i = 0; i < N_KEYS; i++)
        p.where[i][0] = p.where[i][1] = -1;
    r = apply_root(&p, &c, root);
    if (r == 0)
        r = finish(&p, &c);
    cJSON_Delete(root);
    free(buf);
    if (r < 0) {
        tf_config_done(&c);
        return r;
    }
    tf_config_done(ret);
    *ret = c;
    memset(err, 0, sizeof(*err));
    return 0;
}

/* ---- command-line overrides ---- */

/* A number as the command line gives it: the whole text, digits, sign, point and exponent
 * only (no "inf", "nan", hex or spaces, which strtod would take). */
static bool parse_number(const char *s, double *ret) {
    if (!s[0] || strspn(s, "0123456789+-.eE") != strlen(s))
        return false;
    char *end;
    double d = strtod(s, &end);
    if (*end != '\0')
        return false;
    *ret = d;
    return true;
}

int tf_config_set(tf_config *c, const char *path, const char *value, tf_config_err *err) {
    tf_config_err dummy;
    if (!err)
        err = &dummy;
    memset(err, 0, sizeof(*err));
    pctx p = {.err = err, .path = "$"};
    if (!path || !value)
        return fail(&p, TF_E_ARG, false, "no key or no value");
    /* The path is dotted already; only its length needs a bound. */
    format(p.path, sizeof(p.path), "$.%.100s%s", path, strlen(path) > 100 ? "..." : "");
    const key_def *k = find_key(path);
    if (!k)
        return fail(&p, TF_E_NOTFOUND, false, "unknown key");
    char why[200], q[80];
    double d;
    int r;
    quote(q, sizeof(q), value);
    switch (k->type) {
    case T_BOOL:
        if (strcmp(value, "true") != 0 && strcmp(value, "false") != 0)
            return fail(&p, TF_E_ARG, false, "%s: expected true or false", q);
        *(bool *)field(c, k) = value[0] == 't';
        break;
    case T_UINT:
        if (!parse_number(value, &d))
            return fail(&p, TF_E_ARG, false, "%s: expected a number", q);
        if ((r = check_uint(k, d, why, sizeof(why))) < 0)
            return fail(&p, r, false, "%s", why);
        {
            /* Relations are checked on a copy of the values they involve. */
            tf_config t = *c;
            *(uint32_t *)field(&t, k) = (uint32_t)d;
            const key_def *bad = NULL;
            if ((r = check_cross(&t, k, &bad, why, sizeof(why))) < 0)
                return fail(&p, r, false, "%s", why);
        }
        *(uint32_t *)field(c, k) = (uint32_t)d;
        break;
    case T_DOUBLE:
        if (!parse_number(value, &d))
            return fail(&p, TF_E_ARG, false, "%s: expected a number", q);
        if ((r = check_double(k, d, why, sizeof(why))) < 0)
            return fail(&p, r, false, "%s", why);
        *(double *)field(c, k) = d;
        break;
    case T_STRING:
        if ((r = check_string(k, value, why, sizeof(why))) < 0)
            return fail(&p, r, false, "%s", why);
        if ((r = put_str(c, k, value)) < 0)
            return fail(&p, r, false, "out of memory");
        break;
    case T_SOLO:
        return fail(&p, TF_E_ARG, false, "is a section; give solo bodies as BODY=FILE");
    }
    return 0;
}

int tf_config_add_solo(tf_config *c, const char *body, const char *file, tf_config_err *err) {
    tf_config_err dummy;
    if (!err)
        err = &dummy;
    memset(err, 0, sizeof(*err));
    pctx p = {.err = err, .path = "$.solo"};
    if (!body || !file)
        return fail(&p, TF_E_ARG, false, "no body or no file");
    path_append(p.path, sizeof(p.path), body);
    char why[200];
    int r;
    if ((r = check_name(body, "body", why, sizeof(why))) < 0)
        return fail(&p, r, false, "%s", why);
    if ((r = check_file(file, why, sizeof(why))) < 0)
        return fail(&p, r, false, "%s", why);
    tf_config_solo *s = NULL;
    for (size_t i = 0; i < c->n_solo && !s; i++)
        if (strcmp(c->solo[i].body, body) == 0)
            s = &c->solo[i];
    char *f = dup_str(file);
    if (!f)
        return fail(&p, TF_E_NOMEM, false, "out of memory");
    if (s) {
        /* A new file may name its markers differently: the old map no longer applies. */
        char *b = s->body;
        s->body = NULL;
        solo_free(s);
        s->body = b;
        s->file = f;
        return 0;
    }
    if (c->n_solo >= TF_CONFIG_MAX_SOLO) {
        free(f);
        return fail(&p, TF_E_BODIES, false, "more than %d solo bodies", TF_CONFIG_MAX_SOLO);
    }
    char *b = dup_str(body);
    tf_config_solo *grown = b ? realloc(c->solo, (c->n_solo + 1) * sizeof(*grown)) : NULL;
    if (!grown) {
        free(b);
        free(f);
        return fail(&p, TF_E_NOMEM, false, "out of memory");
    }
    c->solo = grown;
    s = &c->solo[c->n_solo++];
    memset(s, 0, sizeof(*s));
    s->body = b;
    s->file = f;
    return 0;
}

/* ---- printing ---- */

static cJSON *solo_to_json(const tf_config *c) {
    cJSON *obj = cJSON_CreateObject();
    if (!obj)
        return NULL;
    for (size_t i = 0; i < c->n_solo; i++) {
        const tf_config_solo *s = &c->solo[i];
        cJSON *b = cJSON_AddObjectToObject(obj, s->body);
        if (!b || !cJSON_AddStringToObject(b, "file", s->file ? s->file : ""))
            goto fail;
        cJSON *m = cJSON_AddObjectToObject(b, "markers");
        if (!m)
            goto fail;
        for (size_t k = 0; k < s->n_markers; k++)
            if (!cJSON_AddStringToObject(m, s->markers[k].stream, s->markers[k].file))
                goto fail;
    }
    return obj;
fail:
    cJSON_Delete(obj);
    return NULL;
}

cJSON *tf_config_to_json(const tf_config *c) {
    cJSON *root = cJSON_CreateObject();
    if (!root)
        return NULL;
    cJSON *sec = NULL;
    char sec_name[32] = "";
    for (size_t i = 0; i < N_KEYS; i++) {
        const key_def *k = &keys[i];
        if (k->type == T_SOLO) {
            cJSON *s = solo_to_json(c);
            if (!s || !cJSON_AddItemToObject(root, "solo", s)) {
                cJSON_Delete(s);
                goto fail;
            }
            continue;
        }
        const char *dot = strchr(k->pub.path, '.');
        size_t n = (size_t)(dot - k->pub.path);
        if (strlen(sec_name) != n || strncmp(sec_name, k->pub.path, n) != 0) {
            memcpy(sec_name, k->pub.path, n);
            sec_name[n] = '\0';
            if (!(sec = cJSON_AddObjectToObject(root, sec_name)))
                goto fail;
        }
        const char *name = dot + 1;
        cJSON *v = NULL;
        switch (k->type) {
        case T_BOOL:
            v = cJSON_AddBoolToObject(sec, name, *(const bool *)cfield(c, k));
            break;
        case T_UINT:
            v = cJSON_AddNumberToObject(sec, name, *(const uint32_t *)cfield(c, k));
            break;
        case T_DOUBLE:
            v = cJSON_AddNumberToObject(sec, name, *(const double *)cfield(c, k));
            break;
        case T_STRING:
            v = cJSON_AddStringToObject(sec, name, get_str(c, k));
            break;
        case T_SOLO:
            break;
        }
        if (!v)
            goto fail;
    }
    return root;
fail:
    cJSON_Delete(root);
    return NULL;
}

char *tf_config_print(const tf_config *c) {
    cJSON *root = tf_config_to_json(c);
    char *text = root ? cJSON_Print(root) : NULL;
    cJSON_Delete(root);
    if (!text)
        return NULL;
    /* Our own copy, so the caller frees it with free() whatever cJSON's hooks are. */
    size_t n = strlen(text);
    char *out = malloc(n + 2);
    if (out) {
        memcpy(out, text, n);
        out[n] = '\n';
        out[n + 1] = '\0';
    }
    cJSON_free(text);
    return out;
}

/* ---- copy and compare ---- */

static int solo_copy(tf_config_solo *d, const tf_config_solo *s) {
    memset(d, 0, sizeof(*d));
    d->body = dup_str(s->body ? s->body : "");
    d->file = dup_str(s->file ? s->file : "");
    if (!d->body || !d->file)
        return TF_E_NOMEM;
    if (s->n_markers) {
        d->markers = calloc(s->n_markers, sizeof(*d->markers));
        if (!d->markers)
            return TF_E_NOMEM;
    }
    for (size_t i = 0; i < s->n_markers; i++) {
        tf_config_marker_map *e = &d->markers[i];
        e->stream = dup_str(s->markers[i].stream);
        e->file = dup_str(s->markers[i].file);
        if (e->stream || e->file)
            d->n_markers++;
        if (!e->stream || !e->file)
            return TF_E_NOMEM;
    }
    return 0;
}

static void solos_free(tf_config_solo *solo, size_t n) {
    for (size_t i = 0; i < n; i++)
        solo_free(&solo[i]);
    free(solo);
}

/* One key's value from src into dst; dst's old value is freed only on success. */
static int copy_key(tf_config *dst, const tf_config *src, const key_def *k) {
    switch (k->type) {
    case T_BOOL:
        *(bool *)field(dst, k) = *(const bool *)cfield(src, k);
        return 0;
    case T_UINT:
        *(uint32_t *)field(dst, k) = *(const uint32_t *)cfield(src, k);
        return 0;
    case T_DOUBLE:
        *(double *)field(dst, k) = *(const double *)cfield(src, k);
        return 0;
    case T_STRING:
        return put_str(dst, k, get_str(src, k));
    case T_SOLO:
        break;
    }
    tf_config_solo *solo = NULL;
    size_t n = 0;
    if (src->n_solo) {
        solo = calloc(src->n_solo, sizeof(*solo));
        if (!solo)
            return TF_E_NOMEM;
    }
    for (; n < src->n_solo; n++) {
        if (solo_copy(&solo[n], &src->solo[n]) < 0) {
            solos_free(solo, n + 1);
            return TF_E_NOMEM;
        }
    }
    solos_free(dst->solo, dst->n_solo);
    dst->solo = solo;
    dst->n_solo = n;
    return 0;
}

int tf_config_copy(tf_config *dst, const tf_config *src) {
    if (dst == src)
        return 0;
    tf_config c;
    tf_config_init(&c);
    int r = 0;
    for (size_t i = 0; i < N_KEYS && r == 0; i++)
        r = copy_key(&c, src, &keys[i]);
    if (r < 0) {
        tf_config_done(&c);
        return r;
    }
    tf_config_done(dst);
    *dst = c;
    return 0;
}

int tf_config_keep_not_live(tf_config *c, const tf_config *running) {
    if (c == running)
        return 0;
    tf_config t;
    memset(&t, 0, sizeof(t));
    int r = tf_config_copy(&t, c);
    for (size_t i = 0; i < N_KEYS && r == 0; i++)
        if (!keys[i].pub.live)
            r = copy_key(&t, running, &keys[i]);
    if (r < 0) {
        tf_config_done(&t);
        return r;
    }
    tf_config_done(c);
    *c = t;
    return 0;
}

static bool str_eq(const char *a, const char *b) {
    return strcmp(a ? a : "", b ? b : "") == 0;
}

static bool solo_equal(const tf_config *a, const tf_config *b) {
    if (a->n_solo != b->n_solo)
        return false;
    for (size_t i = 0; i < a->n_solo; i++) {
        const tf_config_solo *x = &a->solo[i], *y = &b->solo[i];
        if (!str_eq(x->body, y->body) || !str_eq(x->file, y->file) ||
            x->n_markers != y->n_markers)
            return false;
        for (size_t k = 0; k < x->n_markers; k++)
            if (!str_eq(x->markers[k].stream, y->markers[k].stream) ||
                !str_eq(x->markers[k].file, y->markers[k].file))
                return false;
    }
    return true;
}

static bool key_equal(const key_def *k, const tf_config *a, const tf_config *b) {
    switch (k->type) {
    case T_BOOL:
        return *(const bool *)cfield(a, k) == *(const bool *)cfield(b, k);
    case T_UINT:
        return *(const uint32_t *)cfield(a, k) == *(const uint32_t *)cfield(b, k);
    case T_DOUBLE:
        return *(const double *)cfield(a, k) == *(const double *)cfield(b, k);
    case T_STRING:
        return strcmp(get_str(a, k), get_str(b, k)) == 0;
    case T_SOLO:
        return solo_equal(a, b);
    }
    return false;
}

bool tf_config_equal(const tf_config *a, const tf_config *b) {
    for (size_t i = 0; i < N_KEYS; i++)
        if (!key_equal(&keys[i], a, b))
            return false;
    return true;
}

static size_t diff(const tf_config *a, const tf_config *b, bool not_live_only,
                   const char **ret_paths, size_t cap) {
    size_t n = 0;
    for (size_t i = 0; i < N_KEYS; i++) {
        if (not_live_only && keys[i].pub.live)
            continue;
        if (key_equal(&keys[i], a, b))
            continue;
        if (n < cap && ret_paths)
            ret_paths[n] = keys[i].pub.path;
        n++;
    }
    return n;
}

size_t tf_config_diff(const tf_config *old, const tf_config *new_, const char **ret_paths,
                      size_t cap) {
    return diff(old, new_, false, ret_paths, cap);
}

size_t tf_config_diff_not_live(const tf_config *old, const tf_config *new_,
                               const char **ret_paths, size_t cap) {
    return diff(old, new_, true, ret_paths, cap);
}
