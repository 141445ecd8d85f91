/* Fuzz target for takefill.json: whatever parses must print, parse back the same, copy the
 * same and differ from itself nowhere; whatever fails must say where and why. */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_config.h"
#include "tf_error.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    tf_config c, d;
    tf_config_err err;
    tf_config_init(&c);
    tf_config_init(&d);
    int r = tf_config_parse(&c, (const char *)data, size, "fuzz.json", &err);
    if (r < 0) {
        /* A refusal carries its code and a message; a syntax error has a place, any other
         * error but the size cap and memory names a key. */
        if (err.code != r || err.msg[0] == '\0' || err.reason[0] == '\0')
            abort();
        if (r == TF_E_SYNTAX && (err.line < 1 || err.column < 1 || err.path[0]))
            abort();
        if (r != TF_E_SYNTAX && r != TF_E_TOO_LARGE && r != TF_E_NOMEM &&
            strncmp(err.path, "$", 1) != 0)
            abort();
        /* The failed parse left c at its defaults. */
        if (!tf_config_equal(&c, &d))
            abort();
        tf_config_done(&c);
        tf_config_done(&d);
        return 0;
    }
    char *text = tf_config_print(&c);
    if (!text)
        goto out; /* out of memory */
    size_t len = strlen(text);
    /* Printing is formatted and may outgrow the input cap; only what fits can come back. */
    if (len <= TF_CONFIG_MAX_FILE) {
        r = tf_config_parse(&d, text, len, "printed", &err);
        if (r == TF_E_NOMEM)
            goto out_text;
        if (r < 0 || !tf_config_equal(&c, &d) || tf_config_diff(&c, &d, NULL, 0) != 0)
            abort();
    }
    tf_config e;
    tf_config_init(&e);
    if (tf_config_copy(&e, &c) == 0 &&
        (!tf_config_equal(&e, &c) || tf_config_diff_not_live(&c, &e, NULL, 0) != 0))
        abort();
    tf_config_done(&e);
out_text:
    free(text);
out:
    tf_config_done(&c);
    tf_config_done(&d);
    return 0;
}
