/* takefill's native TCP framing: the 16-byte TKFL header and a stream decoder that takes
 * the bytes in any split or coalescing and never reads past what it was given. */
#include "tf_tkfl.h"

#include <stdlib.h>
#include <string.h>

#include "tf_error.h"

static const uint8_t tkfl_magic[4] = {'T', 'K', 'F', 'L'};

/* Field offsets inside the header. */
#define OFF_VERSION 4
#define OFF_TYPE 6
#define OFF_LENGTH 8
#define OFF_SEQ 12

static uint16_t ld_u16(const uint8_t *p) {
    return (uint16_t)(p[0] | p[1] << 8);
}

static uint32_t ld_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static void st_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void st_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static int fail(tf_decode_err *err, int code, size_t offset) {
    if (err) {
        err->code = code;
        err->offset = offset;
    }
    return code;
}

void tf_tkfl_hdr_encode(uint16_t type, uint32_t length, uint32_t seq, uint8_t *buf) {
    memcpy(buf, tkfl_magic, 4);
    st_u16(buf + OFF_VERSION, TF_TKFL_VERSION);
    st_u16(buf + OFF_TYPE, type);
    st_u32(buf + OFF_LENGTH, length);
    st_u32(buf + OFF_SEQ, seq);
}

int tf_tkfl_hdr_decode(tf_tkfl_hdr *ret, const uint8_t *buf, size_t len, tf_decode_err *err) {
    if (len < TF_TKFL_HDR)
        return fail(err, TF_E_TRUNCATED, len);
    if (memcmp(buf, tkfl_magic, 4) != 0)
        return fail(err, TF_E_MAGIC, 0);
    uint16_t version = ld_u16(buf + OFF_VERSION);
    if (version != TF_TKFL_VERSION)
        return fail(err, TF_E_VERSION, OFF_VERSION);
    ret->version = version;
    ret->type = ld_u16(buf + OFF_TYPE);
    ret->length = ld_u32(buf + OFF_LENGTH);
    ret->seq = ld_u32(buf + OFF_SEQ);
    return 0;
}

void tf_tkfl_dec_init(tf_tkfl_dec *d, uint32_t max_payload) {
    memset(d, 0, sizeof(*d));
    d->max_payload = max_payload ? max_payload : TF_TKFL_DEFAULT_MAX;
}

void tf_tkfl_dec_done(tf_tkfl_dec *d) {
    if (!d)
        return;
    free(d->payload);
    memset(d, 0, sizeof(*d));
}

/* Checks the header fields whose bytes have arrived, so a peer that speaks something else
 * (an HTTP request, an SDK2 datagram) is refused at its first bytes rather than after 16.
 * Returns 0 or a code with *ret_field = the field's offset in the header. */
static int check_partial(const tf_tkfl_dec *d, size_t *ret_field) {
    size_t have = d->hdr_have;
    if (memcmp(d->hdr_buf, tkfl_magic, have < 4 ? have : 4) != 0) {
        *ret_field = 0;
        return TF_E_MAGIC;
    }
    if (have >= OFF_TYPE && ld_u16(d->hdr_buf + OFF_VERSION) != TF_TKFL_VERSION) {
        *ret_field = OFF_VERSION;
        return TF_E_VERSION;
    }
    if (have >= OFF_SEQ && ld_u32(d->hdr_buf + OFF_LENGTH) > d->max_payload) {
        *ret_field = OFF_LENGTH;
        return TF_E_TOO_LARGE;
    }
    return 0;
}

/* Makes room for a payload of n bytes; the buffer doubles so a stream of growing messages
 * reallocates only a few times, and never beyond the receiver's limit. */
static int reserve_payload(tf_tkfl_dec *d, size_t n) {
    if (n <= d->payload_cap)
        return 0;
    size_t cap = d->payload_cap ? d->payload_cap * 2 : 256;
    if (cap > d->max_payload)
        cap = d->max_payload;
    if (cap < n)
        cap = n;
    uint8_t *p = realloc(d->payload, cap);
    if (!p)
        return TF_E_NOMEM;
    d->payload = p;
    d->payload_cap = cap;
    return 0;
}

int tf_tkfl_feed(tf_tkfl_dec *d, const uint8_t *data, size_t len, size_t *ret_used,
                 tf_tkfl_msg *ret_msg, tf_decode_err *err) {
    if (d->failed)
        return fail(err, d->failed, (size_t)d->stream_offset);
    if (!data && len)
        return fail(err, TF_E_ARG, (size_t)d->stream_offset);
    size_t used = 0;

    if (d->hdr_have < TF_TKFL_HDR) {
        size_t take = TF_TKFL_HDR - d->hdr_have;
        if (take > len)
            take = len;
        if (take)
            memcpy(d->hdr_buf + d->hdr_have, data, take);
        d->hdr_have += take;
        used += take;
        size_t field;
        int rc = check_partial(d, &field);
        if (rc < 0) {
            /* The bytes before the bad field count as consumed, so the sticky error and
             * stream_offset both name the field. */
            uint64_t msg_start = d->stream_offset + used - d->hdr_have;
            d->stream_offset = msg_start + field;
            d->failed = rc;
            return fail(err, rc, (size_t)d->stream_offset);
        }
        if (d->hdr_have < TF_TKFL_HDR) {
            d->stream_offset += used;
            *ret_used = used;
            return 0;
        }
        d->cur.version = ld_u16(d->hdr_buf + OFF_VERSION);
        d->cur.type = ld_u16(d->hdr_buf + OFF_TYPE);
        d->cur.length = ld_u32(d->hdr_buf + OFF_LENGTH);
        d->cur.seq = ld_u32(d->hdr_buf + OFF_SEQ);
        d->payload_have = 0;
        if ((rc = reserve_payload(d, d->cur.length)) < 0) {
            d->stream_offset += used - TF_TKFL_HDR + OFF_LENGTH;
            d->failed = rc;
            return fail(err, rc, (size_t)d->stream_offset);
        }
    }

    size_t take = d->cur.length - d->payload_have;
    if (take > len - used)
        take = len - used;
    if (take)
        memcpy(d->payload + d->payload_have, data + used, take);
    d->payload_have += take;
    used += take;
    d->stream_offset += used;
    *ret_used = used;
    if (d->payload_have < d->cur.length)
        return 0;

    ret_msg->hdr = d->cur;
    /* An empty payload still gets a valid pointer, so callers need no NULL case. */
    ret_msg->payload = d->payload ? d->payload : d->hdr_buf;
    d->hdr_have = 0;
    d->payload_have = 0;
    return 1;
}
