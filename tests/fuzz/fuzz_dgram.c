/* Fuzz target for the SDK2 datagram header and what the request port decodes from it:
 * sMe (HELLO_WORLD, ARE_YOU_THERE, HERE_I_AM), GENERAL_REQUEST and COMMENT text, and the
 * small takefill payloads. */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_sdk2.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

/* The requests a relay answers; anything else gets UNRECOGNIZED_REQUEST. */
static const char *const known[] = {
    "GetContextFrameRate", "GetContextAnalogSampleRate", "GetContextAnalogBitDepth",
    "GetUpAxis", "GetConversionToMillimeters", "GetFrameOfData", "LiveMode", "Pause",
};

/* A request is a NUL-terminated command of the form Name or Name=value; the check reads
 * only inside the payload, as the daemon must. Returns the index in known[] or -1. */
static int classify_request(const uint8_t *p, size_t n) {
    const uint8_t *nul = n ? memchr(p, 0, n) : NULL;
    if (!nul)
        return -1;
    size_t len = (size_t)(nul - p);
    const uint8_t *eq = len ? memchr(p, '=', len) : NULL;
    size_t name_len = eq ? (size_t)(eq - p) : len;
    for (size_t k = 0; k < sizeof(known) / sizeof(known[0]); k++)
        if (strlen(known[k]) == name_len && memcmp(known[k], p, name_len) == 0)
            return (int)k;
    return -1;
}

static void check_me(const uint8_t *p, size_t n) {
    tf_me me, back;
    tf_decode_err err;
    int rc = tf_me_decode(&me, p, n, &err);
    if (rc < 0) {
        if (err.code != rc || err.offset > n)
            abort();
        return;
    }
    if (strnlen(me.name, TF_NAME_MAX) >= TF_NAME_MAX)
        abort();
    uint8_t buf[TF_ME_SIZE];
    if (tf_me_encode(&me, buf, sizeof(buf)) != TF_ME_SIZE)
        abort();
    if (tf_me_decode(&back, buf, sizeof(buf), &err) != 0 ||
        strcmp(me.name, back.name) != 0 || memcmp(me.version, back.version, 4) != 0)
        abort();
    /* The name and version bytes are carried over unchanged. */
    if (memcmp(buf, p, strlen(me.name)) != 0 || memcmp(buf + 128, p + 128, 4) != 0)
        abort();
}

static void check_small(const uint8_t *p, size_t n) {
    tf_decode_err err;
    uint32_t ch, fl;
    if (tf_subscribe_decode(&ch, &fl, p, n, &err) == 0) {
        uint8_t buf[8];
        if (n != 8 || tf_subscribe_encode(ch, fl, buf, 8) != 8 || memcmp(buf, p, 8) != 0)
            abort();
    } else if (err.offset > n) {
        abort();
    }
    int32_t code;
    const char *text;
    if (tf_errmsg_decode(&code, &text, p, n, &err) == 0) {
        if (text != (const char *)p + 4 || strlen(text) + 5 != n)
            abort();
        uint8_t *buf = malloc(n);
        if (!buf || tf_errmsg_encode(code, text, buf, n) != (long)n || memcmp(buf, p, n) != 0)
            abort();
        free(buf);
    } else if (err.offset > n) {
        abort();
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    uint8_t *copy = malloc(size ? size : 1);
    if (!copy)
        return 0;
    if (size)
        memcpy(copy, data, size);

    uint16_t type;
    const uint8_t *payload;
    size_t n;
    tf_decode_err err;
    int rc = tf_sdk2_dgram_decode(copy, size, &type, &payload, &n, &err);
    if (rc == 0) {
        if (payload != copy + TF_SDK2_HDR || n + TF_SDK2_HDR != size)
            abort();
        uint8_t *again = malloc(size);
        if (!again || tf_sdk2_dgram_encode(type, payload, n, again, size) != (long)size ||
            memcmp(again, copy, size) != 0)
            abort();
        free(again);
        switch (type) {
        case TF_PKT_HELLO_WORLD:
        case TF_PKT_ARE_YOU_THERE:
        case TF_PKT_HERE_I_AM:
            check_me(payload, n);
            break;
        case TF_PKT_GENERAL_REQUEST:
        case TF_PKT_COMMENT:
            (void)classify_request(payload, n);
            break;
        default:
            (void)tf_pkt_name(type);
            break;
        }
    } else if (err.code != rc || err.offset > size) {
        abort();
    }
    /* The same bytes as bare payloads. */
    check_me(copy, size);
    check_small(copy, size);
    (void)classify_request(copy, size);
    free(copy);
    return 0;
}
