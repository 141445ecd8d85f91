/* takefill's native TCP framing (protocol.md, framing 1): a 16-byte header, then the
 * payload. The stream decoder accepts the bytes in any split or coalescing. */
#ifndef TF_TKFL_H
#define TF_TKFL_H

#include <stddef.h>
#include <stdint.h>

#include "tf_sdk2.h"

#define TF_TKFL_HDR 16
#define TF_TKFL_VERSION 1
#define TF_TKFL_DEFAULT_MAX (1u << 20)

typedef struct tf_tkfl_hdr {
    uint16_t version;
    uint16_t type;
    uint32_t length;
    uint32_t seq;
} tf_tkfl_hdr;

/* Writes the 16-byte header into buf (cap >= 16). */
void tf_tkfl_hdr_encode(uint16_t type, uint32_t length, uint32_t seq, uint8_t *buf);
/* Checks magic and version; offset in err is 0 (magic) or 4 (version). */
int tf_tkfl_hdr_decode(tf_tkfl_hdr *ret, const uint8_t *buf, size_t len, tf_decode_err *err);

typedef struct tf_tkfl_msg {
    tf_tkfl_hdr hdr;
    const uint8_t *payload; /* valid until the next tf_tkfl_feed() */
} tf_tkfl_msg;

typedef struct tf_tkfl_dec {
    uint32_t max_payload;
    uint8_t hdr_buf[TF_TKFL_HDR];
    size_t hdr_have;
    tf_tkfl_hdr cur;
    uint8_t *payload;
    size_t payload_cap, payload_have;
    uint64_t stream_offset; /* bytes of the stream consumed so far */
    int failed;             /* sticky: once an error is returned every call returns it */
} tf_tkfl_dec;

void tf_tkfl_dec_init(tf_tkfl_dec *d, uint32_t max_payload);
void tf_tkfl_dec_done(tf_tkfl_dec *d);
/* Consumes bytes from data. Returns 1 with *ret_msg set when a whole message is ready
 * (*ret_used bytes were consumed; call again with the rest), 0 when all len bytes were
 * consumed and more are needed, or a negative code with err->offset = the stream offset of
 * the offending byte (a header field, or the length over max_payload). */
int tf_tkfl_feed(tf_tkfl_dec *d, const uint8_t *data, size_t len, size_t *ret_used,
                 tf_tkfl_msg *ret_msg, tf_decode_err *err);

#endif
