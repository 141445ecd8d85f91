/* The control socket's request parser: one line of JSON to a checked request. Pure (cJSON
 * only, no libuv, no I/O), so the fuzzer drives the same code as the daemon. */
#ifndef TF_CTLREQ_H
#define TF_CTLREQ_H

#include <stddef.h>

#include <cjson/cJSON.h>

/* The commands, in the order the refusal lists them. */
#define TF_CTL_COMMANDS "status, spans, fill, clients, config, reload"

typedef struct tf_ctl_request {
    cJSON *json;         /* the parsed line (owned); NULL when it was not valid JSON */
    const char *cmd;     /* one of TF_CTL_COMMANDS; points into json */
    const char *section; /* "section" of a status request, or NULL */
    const cJSON *id;     /* "id", any JSON value, or NULL */
} tf_ctl_request;

/* Parses one request line (without its newline; surrounding blanks and a trailing "\r"
 * are allowed). Returns 0 with *ret filled; 1 for a blank line (no request, no answer);
 * or -1 with *ret_code ("bad_json", "bad_request", "unknown_command") and a sentence in
 * why (bad JSON names the byte offset). On -1 ret->json may be set (the reply copies its
 * id); call tf_ctl_request_done either way. */
int tf_ctl_request_parse(const char *line, size_t len, tf_ctl_request *ret,
                         const char **ret_code, char *why, size_t why_cap);
void tf_ctl_request_done(tf_ctl_request *r); /* accepts a zeroed struct */

#endif
