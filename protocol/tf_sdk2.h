/* The Cortex SDK2 payloads (BODYDEFS, FRAME_OF_DATA, sMe, PATCH) and the SDK2 datagram
 * header. Pure functions over byte buffers: no I/O, no clock, no logging. Little-endian on
 * the wire. Inside takefill a missing marker coordinate is NaN; XEMPTY exists only here. */
#ifndef TF_SDK2_H
#define TF_SDK2_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define TF_XEMPTY 9999999.0f
#define TF_MAX_BODIES 100
#define TF_MAX_MARKERS 1000
#define TF_NAME_MAX 128        /* names hold at most 127 bytes + NUL */
#define TF_FILENAME_MAX 256    /* tag 12 file name: at most 255 bytes + NUL */
#define TF_SDK2_MAX_PAYLOAD 65503
#define TF_ME_SIZE 132

/* X(name, value): SDK2 packet types, then takefill's own (framing 1 only). */
#define TF_PKT_MAP(X)                    \
    X(HELLO_WORLD, 0)                    \
    X(ARE_YOU_THERE, 1)                  \
    X(HERE_I_AM, 2)                      \
    X(COMMENT, 3)                        \
    X(REQUEST_BODYDEFS, 10)              \
    X(BODYDEFS, 11)                      \
    X(REQUEST_FRAME, 12)                 \
    X(FRAME_OF_DATA, 13)                 \
    X(GENERAL_REQUEST, 14)               \
    X(GENERAL_REPLY, 15)                 \
    X(UNRECOGNIZED_REQUEST, 16)          \
    X(PUSH_BASEPOSITION, 17)             \
    X(UNRECOGNIZED_COMMAND, 0x5678)      \
    X(SUBSCRIBE, 0x0100)                 \
    X(HEARTBEAT, 0x0102)                 \
    X(ERROR, 0x0103)                     \
    X(DEFS_CHANGED, 0x0104)              \
    X(PATCH, 0x0105)

enum tf_pkt {
#define TF_PKT_ENUM(name, value) TF_PKT_##name = value,
    TF_PKT_MAP(TF_PKT_ENUM)
#undef TF_PKT_ENUM
};
/* "FRAME_OF_DATA" for 13; NULL for a type not in the map. */
const char *tf_pkt_name(unsigned type);

/* Optional trailer tags (FRAME_OF_DATA section 7). */
enum tf_tag {
    TF_TAG_ENCODER = 11,
    TF_TAG_RECORDING = 12,
    TF_TAG_ZOOMFOCUS = 13,
    TF_TAG_TIMECODE = 100,
    TF_TAG_HOST_TS = 101,
    TF_TAG_MARKER_FLAGS = 102,
    TF_TAG_SOURCE = 103,
};
/* Bits of tf_frame.tags: which optional blocks the frame carries. */
#define TF_HAS_ENCODER (1u << 0)
#define TF_HAS_RECORDING (1u << 1)
#define TF_HAS_ZOOMFOCUS (1u << 2)
#define TF_HAS_TIMECODE (1u << 3)
#define TF_HAS_HOST_TS (1u << 4)
#define TF_HAS_FLAGS (1u << 5)
#define TF_HAS_SOURCE (1u << 6)

/* Marker flags (tag 102). */
#define TF_MF_MISSING 0x01
#define TF_MF_SOLO 0x02
#define TF_MF_INTERP 0x04
#define TF_MF_PREDICTED 0x08

/* Where a decoder failed: the code and the byte offset into the payload it was given. */
typedef struct tf_decode_err {
    int code;
    size_t offset;
} tf_decode_err;

/* ---- sMe (HELLO_WORLD, HERE_I_AM) ---- */
typedef struct tf_me {
    char name[TF_NAME_MAX];
    uint8_t version[4];
} tf_me;
/* Writes exactly TF_ME_SIZE bytes into buf. Returns TF_ME_SIZE, or a negative code. */
int tf_me_encode(const tf_me *me, uint8_t *buf, size_t cap);
int tf_me_decode(tf_me *ret_me, const uint8_t *buf, size_t len, tf_decode_err *err);

/* ---- BODYDEFS ---- */
typedef struct tf_bodydef {
    const char *name;
    uint32_t n_markers;
    const char **markers;
    uint32_t n_segments;
    const char **segments;
    int32_t *parents;
    uint32_t n_dofs;
    const char **dofs;
} tf_bodydef;

/* Every string points into `pool`, every array into `arrays`: tf_defs_done() frees two
 * blocks whatever the shape. */
typedef struct tf_defs {
    uint32_t n_bodies;
    tf_bodydef *bodies;
    uint32_t n_analog;
    const char **analog;
    int32_t n_forceplates;
    char *pool;
    void *arrays;
} tf_defs;

void tf_defs_init(tf_defs *d);
void tf_defs_done(tf_defs *d); /* accepts a zeroed or already-freed struct */
/* Builds defs from plain arrays (names copied). marker_names[b] has n_markers[b] entries;
 * no segments or DOFs. Used by replay and tests. */
int tf_defs_build(tf_defs *ret, uint32_t n_bodies, const char *const *body_names,
                  const uint32_t *n_markers, const char *const *const *marker_names);
int tf_defs_copy(tf_defs *ret, const tf_defs *src);
bool tf_defs_equal(const tf_defs *a, const tf_defs *b);
/* Bytes the encoding needs, or a negative code (a name too long, too many bodies). */
long tf_defs_size(const tf_defs *d);
long tf_defs_encode(const tf_defs *d, uint8_t *buf, size_t cap);
/* On failure *ret is untouched and err says where. */
int tf_defs_decode(tf_defs *ret, const uint8_t *buf, size_t len, tf_decode_err *err);

/* ---- FRAME_OF_DATA ---- */
typedef struct tf_body_frame {
    char name[TF_NAME_MAX];
    uint32_t n_markers;
    float *xyz;          /* 3 * n_markers, NaN = missing */
    uint8_t *flags;      /* n_markers, meaningful when the frame has TF_HAS_FLAGS */
    uint32_t n_segments;
    double *segments;    /* 7 * n_segments */
    uint32_t n_dofs;
    double *dofs;
    int32_t zoom, focus; /* tag 13 */
    /* capacities, owned by the frame */
    uint32_t cap_markers, cap_segments, cap_dofs;
} tf_body_frame;

/* A decoded frame. Its arrays grow as needed and are reused by the next decode, so a
 * steady stream decodes without allocating. */
typedef struct tf_frame {
    int32_t iframe;
    uint32_t n_bodies;
    tf_body_frame bodies[TF_MAX_BODIES];
    uint32_t n_unident;
    float *unident;      /* 3 * n_unident */
    int32_t n_channels, n_samples;
    int16_t *analog;     /* n_channels * n_samples, wire order */
    int32_t n_plates, n_force_samples;
    float *forces;       /* n_plates * n_force_samples * 7 */
    bool has_trailer;    /* reserved + fDelay present */
    int32_t reserved;
    float delay;         /* seconds; NaN when the frame did not carry it */
    uint32_t tags;       /* TF_HAS_* */
    int32_t enc_counters, enc_samples;
    double *encoder;     /* enc_counters * enc_samples */
    int32_t rec_recording, rec_first, rec_last;
    char rec_filename[TF_FILENAME_MAX];
    int32_t timecode[5]; /* standard, hours, minutes, seconds, frames */
    uint64_t recv_ns, sent_ns;
    uint32_t generation;
    int32_t upstream_iframe;
    size_t cap_unident, cap_analog, cap_forces, cap_encoder;
} tf_frame;

void tf_frame_init(tf_frame *f);
void tf_frame_done(tf_frame *f);
tf_frame *tf_frame_new(void);
void tf_frame_free(tf_frame *f);
/* Shapes f to the bodies and marker counts of defs (names copied, markers NaN, no
 * segments, no tags). */
int tf_frame_shape(tf_frame *f, const tf_defs *defs);
/* Deep copy, reusing dst's buffers. */
int tf_frame_copy(tf_frame *dst, const tf_frame *src);
/* Grows body b to hold n markers (and flags). */
int tf_body_frame_reserve(tf_body_frame *b, uint32_t n_markers, uint32_t n_segments,
                          uint32_t n_dofs);

long tf_frame_size(const tf_frame *f);
/* Writes the whole payload, trailer always included (reserved, fDelay: 0 when NaN), then
 * the tags set in f->tags. Returns the length or a negative code. */
long tf_frame_encode(const tf_frame *f, uint8_t *buf, size_t cap);
/* Unknown tags are skipped by nBytes. On failure the frame's contents are unspecified but
 * it stays valid to decode into or free. */
int tf_frame_decode(tf_frame *f, const uint8_t *buf, size_t len, tf_decode_err *err);

/* ---- PATCH (takefill type 0x0105) ---- */
typedef struct tf_patch {
    int32_t body, marker, first_iframe, count;
    float *xyz;       /* 3 * count */
    uint8_t *flags;   /* count */
    size_t cap;
} tf_patch;
void tf_patch_init(tf_patch *p);
void tf_patch_done(tf_patch *p);
int tf_patch_reserve(tf_patch *p, int32_t count);
long tf_patch_size(const tf_patch *p);
long tf_patch_encode(const tf_patch *p, uint8_t *buf, size_t cap);
int tf_patch_decode(tf_patch *p, const uint8_t *buf, size_t len, tf_decode_err *err);

/* ---- small takefill payloads ---- */
long tf_subscribe_encode(uint32_t channel, uint32_t flags, uint8_t *buf, size_t cap);
int tf_subscribe_decode(uint32_t *ret_channel, uint32_t *ret_flags, const uint8_t *buf,
                        size_t len, tf_decode_err *err);
/* ERROR: int32 code + NUL-terminated text (truncated to fit cap). */
long tf_errmsg_encode(int32_t code, const char *text, uint8_t *buf, size_t cap);
/* *ret_text points into buf. */
int tf_errmsg_decode(int32_t *ret_code, const char **ret_text, const uint8_t *buf,
                     size_t len, tf_decode_err *err);

/* ---- GENERAL_REQUEST (protocol.md "Requests answered") ---- */
typedef struct tf_host_info {
    float frame_rate;   /* GetContextFrameRate */
    float analog_rate;  /* GetContextAnalogSampleRate */
    int32_t analog_bits; /* GetContextAnalogBitDepth */
    int32_t up_axis;    /* GetUpAxis: 0 x, 1 y, 2 z */
    float to_mm;        /* GetConversionToMillimeters */
} tf_host_info;
/* Answers one GENERAL_REQUEST payload (a command, NUL-terminated or not): returns
 * TF_PKT_GENERAL_REPLY with *ret_n = 4 bytes in out, TF_PKT_FRAME_OF_DATA for
 * GetFrameOfData (the caller replies with its newest frame; *ret_n = 0), or
 * TF_PKT_UNRECOGNIZED_REQUEST (*ret_n = 0). */
uint16_t tf_general_answer(const tf_host_info *h, const uint8_t *req, size_t n, uint8_t out[4],
                           size_t *ret_n);

/* ---- SDK2 datagrams (framing 2): uint16 type, uint16 nBytes, payload ---- */
#define TF_SDK2_HDR 4
/* Writes header + payload into buf. Returns the datagram length or a negative code. */
long tf_sdk2_dgram_encode(uint16_t type, const uint8_t *payload, size_t n, uint8_t *buf,
                          size_t cap);
/* Validates the header against the datagram length (nBytes must equal len - 4). */
int tf_sdk2_dgram_decode(const uint8_t *dgram, size_t len, uint16_t *ret_type,
                         const uint8_t **ret_payload, size_t *ret_n, tf_decode_err *err);

#endif
