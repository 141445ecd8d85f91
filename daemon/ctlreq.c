/* The control socket's request parser (see ctlreq.h). */
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <string.h>

#include "ctlreq.h"

static const char *const commands[] = {"status", "spans", "fill", "clients", "config", "reload"};
#define N_COMMANDS (sizeof(commands) / sizeof(commands[0]))

static bool is_blank(char ch) { return ch == ' ' || ch == '\t' || ch == '\r' || ch == '\n'; }

static int fail(const char **ret_code, const char *code, char *why, size_t cap, const char *fmt,
                ...) __attribute__((format(printf, 5, 6)));

/* One refusal: its code and sentence. */
static int fail(const char **ret_code, const char *code, char *why, size_t cap, const char *fmt,
                ...) {
    *ret_code = code;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(why, cap, fmt, ap);
    va_end(ap);
    return -1;
}

int tf_ctl_request_parse(const char *line, size_t len, tf_ctl_request *ret,
                         const char **ret_code, char *why, size_t why_cap) {
    memset(ret, 0, sizeof(*ret));
    while (len > 0 && is_blank(line[len - 1]))
        len--;
    size_t lead = 0;
    while (lead < len && is_blank(line[lead]))
        lead++;
    if (lead == len)
        return 1;
    const char *end = NULL;
    cJSON *req = cJSON_ParseWithLengthOpts(line, len, &end, false);
    if (!req) {
        size_t at = end && end >= line && end <= line + len ? (size_t)(end - line) : 0;
        return fail(ret_code, "bad_json", why, why_cap, "byte %zu: not valid JSON", at);
    }
    size_t at = (size_t)(end - line);
    while (at < len && is_blank(line[at]))
        at++;
    if (at < len) {
        cJSON_Delete(req); /* not one request: its id is not to be trusted either */
        return fail(ret_code, "bad_json", why, why_cap, "byte %zu: text after the JSON value",
                    at);
    }
    ret->json = req;
    if (!cJSON_IsObject(req))
        return fail(ret_code, "bad_request", why, why_cap,
                    "a request is a JSON object, e.g. {\"cmd\":\"status\"}");
    const cJSON *cmd = NULL, *section = NULL, *id = NULL;
    for (const cJSON *it = req->child; it; it = it->next) {
        const cJSON **slot = strcmp(it->string, "cmd") == 0       ? &cmd
                             : strcmp(it->string, "section") == 0 ? &section
                             : strcmp(it->string, "id") == 0      ? &id
                                                                  : NULL;
        if (!slot)
            return fail(ret_code, "bad_request", why, why_cap,
                        "unknown key '%.64s' (keys: cmd, section, id)", it->string);
        if (*slot)
            return fail(ret_code, "bad_request", why, why_cap, "duplicate key '%s'", it->string);
        *slot = it;
    }
    if (!cJSON_IsString(cmd))
        return fail(ret_code, "bad_request", why, why_cap, "\"cmd\" %s",
                    cmd ? "must be a string" : "is missing");
    size_t k = 0;
    while (k < N_COMMANDS && strcmp(commands[k], cmd->valuestring) != 0)
        k++;
    if (k == N_COMMANDS)
        return fail(ret_code, "unknown_command", why, why_cap,
                    "unknown command '%.64s' (commands: " TF_CTL_COMMANDS ")", cmd->valuestring);
    if (section && strcmp(cmd->valuestring, "status") != 0)
        return fail(ret_code, "bad_request", why, why_cap,
                    "\"section\" belongs to \"status\" only");
    if (section && !cJSON_IsString(section))
        return fail(ret_code, "bad_request", why, why_cap, "\"section\" must be a string");
    ret->cmd = commands[k];
    ret->section = section ? section->valuestring : NULL;
    ret->id = id;
    return 0;
}

void tf_ctl_request_done(tf_ctl_request *r) {
    if (!r)
        return;
    cJSON_Delete(r->json);
    memset(r, 0, sizeof(*r));
}
