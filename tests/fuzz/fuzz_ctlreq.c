/* Fuzz target for the control socket's request parser (daemon/ctlreq.c): whatever it
 * accepts is an object with a known command and a section only on status; whatever it
 * refuses names one of its codes, says why, and keeps the JSON only when it parsed as one
 * value. abort() on a violation. */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "ctlreq.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static const char *const known[] = {"status", "spans", "fill", "clients", "config", "reload"};

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    tf_ctl_request rq;
    const char *code = NULL;
    char why[256];
    memset(why, 0, sizeof(why));
    int r = tf_ctl_request_parse((const char *)data, size, &rq, &code, why, sizeof(why));
    if (r == 1) {
        /* Blank: only spaces, tabs, CR and LF, and nothing kept. */
        for (size_t i = 0; i < size; i++)
            if (!strchr(" \t\r\n", data[i]) || data[i] == '\0')
                abort();
        if (rq.json)
            abort();
    } else if (r == 0) {
        if (!cJSON_IsObject(rq.json) || !rq.cmd)
            abort();
        size_t k = 0;
        while (k < sizeof(known) / sizeof(known[0]) && strcmp(known[k], rq.cmd) != 0)
            k++;
        if (k == sizeof(known) / sizeof(known[0]))
            abort();
        const cJSON *cmd = cJSON_GetObjectItemCaseSensitive(rq.json, "cmd");
        if (!cJSON_IsString(cmd) || strcmp(cmd->valuestring, rq.cmd) != 0)
            abort();
        if (rq.section && strcmp(rq.cmd, "status") != 0)
            abort();
        if (rq.id && rq.id != cJSON_GetObjectItemCaseSensitive(rq.json, "id"))
            abort();
    } else if (r == -1) {
        if (!code || !why[0] || memchr(why, '\0', sizeof(why)) == NULL)
            abort();
        bool json = strcmp(code, "bad_json") == 0;
        if (!json && strcmp(code, "bad_request") != 0 && strcmp(code, "unknown_command") != 0)
            abort();
        if (json != (rq.json == NULL))
            abort(); /* bad JSON keeps nothing; anything else parsed and keeps it for its id */
    } else {
        abort();
    }
    tf_ctl_request_done(&rq);
    if (rq.json || rq.cmd)
        abort();
    return 0;
}
