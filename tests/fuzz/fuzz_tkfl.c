/* Fuzz target for the TKFL stream decoder: the input is cut at points taken from its first
 * bytes, and the split stream must yield exactly what the whole stream yields. */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_tkfl.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define MAX_MSGS 64
#define MAX_PAYLOAD 4096 /* small, so the length limit is reached often */

typedef struct outcome {
    size_t n_msgs;
    uint32_t type[MAX_MSGS], length[MAX_MSGS], seq[MAX_MSGS], hash[MAX_MSGS];
    int rc;
    size_t err_offset;
    uint64_t consumed;
} outcome;

static uint32_t fnv(const uint8_t *p, size_t n) {
    uint32_t h = 2166136261u;
    for (size_t i = 0; i < n; i++)
        h = (h ^ p[i]) * 16777619u;
    return h;
}

/* Feeds data in the given chunk sizes (the last chunk takes the rest). */
static void run(const uint8_t *data, size_t size, const uint16_t *cuts, size_t n_cuts,
                outcome *out) {
    memset(out, 0, sizeof(*out));
    tf_tkfl_dec d;
    tf_tkfl_dec_init(&d, MAX_PAYLOAD);
    size_t pos = 0;
    for (size_t c = 0; c <= n_cuts && pos <= size && out->rc == 0; c++) {
        size_t chunk = c < n_cuts ? cuts[c] : size - pos;
        if (chunk > size - pos)
            chunk = size - pos;
        /* Each chunk in its own exact-size buffer, so reads past it are caught. */
        uint8_t *buf = malloc(chunk ? chunk : 1);
        if (!buf)
            abort();
        if (chunk)
            memcpy(buf, data + pos, chunk);
        size_t off = 0;
        for (;;) {
            size_t used = 0;
            tf_tkfl_msg m;
            tf_decode_err err;
            int rc = tf_tkfl_feed(&d, buf + off, chunk - off, &used, &m, &err);
            if (rc < 0) {
                if (err.code != rc)
                    abort();
                out->rc = rc;
                out->err_offset = err.offset;
                break;
            }
            if (used > chunk - off)
                abort();
            off += used;
            if (rc == 0) {
                if (off != chunk)
                    abort();
                break;
            }
            if (m.hdr.length > MAX_PAYLOAD)
                abort();
            if (out->n_msgs < MAX_MSGS) {
                size_t i = out->n_msgs;
                out->type[i] = m.hdr.type;
                out->length[i] = m.hdr.length;
                out->seq[i] = m.hdr.seq;
                out->hash[i] = fnv(m.payload, m.hdr.length);
            }
            out->n_msgs++;
        }
        free(buf);
        pos += chunk;
    }
    out->consumed = d.stream_offset;
    tf_tkfl_dec_done(&d);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    if (size < 1)
        return 0;
    /* Byte 0: the number of cuts (0..15); then two bytes per cut: a chunk size. */
    size_t n_cuts = data[0] & 15;
    if (size < 1 + 2 * n_cuts)
        return 0;
    uint16_t cuts[16];
    for (size_t i = 0; i < n_cuts; i++)
        cuts[i] = (uint16_t)((data[1 + 2 * i] | data[2 + 2 * i] << 8) % 1024);
    const uint8_t *stream = data + 1 + 2 * n_cuts;
    size_t n = size - 1 - 2 * n_cuts;

    static outcome whole, split, bytewise;
    run(stream, n, NULL, 0, &whole);
    run(stream, n, cuts, n_cuts, &split);
    if (memcmp(&whole, &split, sizeof(whole)) != 0)
        abort();
    if (n <= 4096) {
        uint16_t ones[16];
        for (size_t i = 0; i < 16; i++)
            ones[i] = 1;
        run(stream, n, ones, 16, &bytewise);
        if (memcmp(&whole, &bytewise, sizeof(whole)) != 0)
            abort();
    }
    return 0;
}
