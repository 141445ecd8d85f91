/* The daemon's configuration: one schema table drives parsing, bounds, defaults, printing and
 * the status "config" section of takefill.json. No I/O: the caller reads the file. */
#ifndef TF_CONFIG_H
#define TF_CONFIG_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include <cjson/cJSON.h>

/* Inputs above this size are refused before any parsing. */
#define TF_CONFIG_MAX_FILE (1024u * 1024u)
/* At most this many solo bodies, and this many entries in one body's marker map. */
#define TF_CONFIG_MAX_SOLO 100
#define TF_CONFIG_MAX_SOLO_MARKERS 1000

/* One solo take: the stored take of a performer alone, used by the fill for one body. */
typedef struct tf_config_marker_map {
    char *stream; /* marker name in the live stream */
    char *file;   /* the same marker's name in the solo take file */
} tf_config_marker_map;

typedef struct tf_config_solo {
    char *body;                   /* body name in the live stream */
    char *file;                   /* path of the solo take (.trc or .c3d) */
    size_t n_markers;             /* 0: the file uses the stream's marker names */
    tf_config_marker_map *markers;
} tf_config_solo;

/* Every value is always valid: a string at its default points at the schema table's
 * literal, any other string is owned by the struct. Treat the struct as read-only and
 * change it through tf_config_parse / tf_config_set / tf_config_add_solo / tf_config_copy. */
typedef struct tf_config {
    struct {
        const char *url;       /* "tcp://HOST:PORT" or "sdk2://HOST[:REQUEST_PORT]" */
        const char *interface; /* SDK2: local IPv4 address that joins the frame group */
        const char *group;     /* SDK2: frame multicast group, "IPv4:PORT" */
        uint32_t bodydefs_retries;
        uint32_t bodydefs_retry_ms;
        uint32_t stall_ms;
        uint32_t reconnect_min_ms;
        uint32_t reconnect_max_ms;
        uint32_t max_payload;
    } upstream;
    struct {
        const char *listen; /* "IPv4:PORT" or "[IPv6]:PORT" */
        uint32_t max_clients;
        uint32_t queue_limit;
        uint32_t heartbeat_ms;
    } downstream;
    struct {
        bool enabled;
        const char *interface;
        uint32_t request_port;
        const char *group;
    } relay;
    struct {
        const char *path; /* "" = $RUNTIME_DIRECTORY/takefilld.sock, else the /run default */
        uint32_t max_request;
    } control;
    struct {
        uint32_t seconds;
        uint32_t rate_hz;
    } ring;
    struct {
        uint32_t max_bodies;
        uint32_t max_markers;
    } limits;
    struct {
        const char *method; /* one of the names of core's TF_FILL_METHOD_MAP */
        uint32_t short_max;
        double context_max_s;
        double k;
        double latency_budget_s;
        uint32_t jobs_max;
    } fill;
    struct {
        const char *level; /* error, warn, info, debug */
    } log;
    size_t n_solo;
    tf_config_solo *solo; /* in the order of the file, then of tf_config_add_solo */
} tf_config;

/* Where and why a config was refused. */
typedef struct tf_config_err {
    int code;         /* equals the return value: TF_E_SYNTAX, TF_E_TOO_LARGE (over 1 MiB),
                       * TF_E_NOTFOUND (unknown key), TF_E_RANGE (out of bounds), TF_E_ARG
                       * (wrong type, bad string, duplicate or missing key), TF_E_BODIES,
                       * TF_E_MARKERS, TF_E_NAME_LONG (solo limits) or TF_E_NOMEM */
    char path[160];   /* JSON path of the offending key, "$.upstream.stall_ms"; "" for syntax */
    long line;        /* 1-based; 0 when unknown (overrides from the command line) */
    long column;      /* 1-based byte column; 0 when unknown */
    char reason[256]; /* "5 is below the minimum 10" */
    char msg[512];    /* "[FILE: ][line L, column C: ][PATH: ]REASON" */
} tf_config_err;

/* Caller storage: init sets every key to its default (no allocation, cannot fail); done
 * frees what the struct owns and leaves it zeroed. done accepts a zeroed struct, and a
 * zeroed struct is a valid destination for parse and copy. */
void tf_config_init(tf_config *c);
void tf_config_done(tf_config *c);
/* Resets an initialised (or zeroed) config to the defaults. */
void tf_config_defaults(tf_config *c);

/* Starts from the defaults and applies text (JSON with // and / * * / comments), which must
 * be a single object; unknown keys, duplicate keys, wrong types and values out of bounds
 * are errors. file_name (may be NULL) only prefixes the message. On success the old
 * contents of *ret are freed and replaced; on failure *ret is untouched. */
int tf_config_parse(tf_config *ret, const char *text, size_t len, const char *file_name,
                    tf_config_err *err);

/* Command-line override of one key by its path ("upstream.url", "fill.k"); value is the
 * plain text ("true", "1000", "2.5", "tcp://h:1510"). "solo" is set by tf_config_add_solo.
 * On failure c is untouched. */
int tf_config_set(tf_config *c, const char *path, const char *value, tf_config_err *err);
/* --solo BODY=FILE: adds a solo body, or replaces that body's file (and clears its marker
 * map) when it is already there. */
int tf_config_add_solo(tf_config *c, const char *body, const char *file, tf_config_err *err);

/* Every key with its effective value, in table order, then "solo". NULL on no memory. */
cJSON *tf_config_to_json(const tf_config *c);
/* The same as formatted JSON text with a final newline; free() it. NULL on no memory. */
char *tf_config_print(const tf_config *c);

/* dst is initialised or zeroed; on success its old contents are replaced, on failure
 * (TF_E_NOMEM) it is untouched. */
int tf_config_copy(tf_config *dst, const tf_config *src);
bool tf_config_equal(const tf_config *a, const tf_config *b);
/* The paths ("ring.seconds", "solo") of keys whose values differ: all of them, or only
 * those that cannot change without a restart. Returns how many differ; fills at most cap
 * entries of ret_paths (static strings) in table order. */
size_t tf_config_diff(const tf_config *old, const tf_config *new_, const char **ret_paths,
                      size_t cap);
size_t tf_config_diff_not_live(const tf_config *old, const tf_config *new_,
                               const char **ret_paths, size_t cap);
/* For a reload: gives c the running values of every key that cannot change live, so that
 * c is what the daemon really runs with (and what status shows). 0, or TF_E_NOMEM with c
 * untouched. No relation between keys involves a not-live key, so c stays valid. */
int tf_config_keep_not_live(tf_config *c, const tf_config *running);

/* The schema, for docs and `--help`. The "solo" section is the last entry. */
typedef struct tf_config_key {
    const char *path;     /* "upstream.stall_ms" */
    const char *type;     /* "bool", "uint", "double", "string" or "object" */
    const char *def;      /* the default as JSON text: "1000", "\"info\"", "false", "{}" */
    const char *bounds;   /* "10..600000", "one of error, warn, info, debug", ... */
    bool live;            /* a reload applies it; false: it takes effect after a restart */
    const char *desc;     /* one line */
} tf_config_key;

size_t tf_config_n_keys(void);
const tf_config_key *tf_config_key_at(size_t i); /* NULL when i >= tf_config_n_keys() */
const tf_config_key *tf_config_key_find(const char *path);

/* The address forms the validators accept, split for the daemon so that it reads exactly
 * what was validated. */
typedef enum tf_upstream_mode { TF_UPSTREAM_TCP, TF_UPSTREAM_SDK2 } tf_upstream_mode;
#define TF_CONFIG_SDK2_REQUEST_PORT 1510 /* sdk2://HOST without a port */

typedef struct tf_config_addr {
    char host[256]; /* a name or numeric address, IPv6 without the brackets */
    uint16_t port;
} tf_config_addr;

/* "tcp://HOST:PORT" (HOST a name, IPv4 or [IPv6]; PORT 1..65535) or
 * "sdk2://IPv4[:PORT]". 0 or TF_E_ARG; *ret_ untouched on failure. */
int tf_config_split_url(const char *url, tf_upstream_mode *ret_mode, tf_config_addr *ret_addr);
/* "IPv4:PORT" or "[IPv6]:PORT", numeric, PORT 0..65535. 0 or TF_E_ARG. */
int tf_config_split_hostport(const char *s, tf_config_addr *ret_addr);

#endif
