/* Unit tests of the SDK2 payload codec: round trips of every section and tag, the XEMPTY
 * rule, the trailer rules, limits, truncation at every byte, and the small payloads. */
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_sdk2.h"

/* ------------------------------------------------------------------ helpers */

/* A little-endian byte writer for hand-made payloads, independent of the codec. */
typedef struct wbuf {
    uint8_t *b;
    size_t n, cap;
} wbuf;

static void w_init(wbuf *w) {
    w->cap = 1 << 16;
    w->n = 0;
    w->b = malloc(w->cap);
    assert_non_null(w->b);
}

static void w_bytes(wbuf *w, const void *p, size_t n) {
    assert_true(w->n + n <= w->cap);
    memcpy(w->b + w->n, p, n);
    w->n += n;
}

static void w_u32(wbuf *w, uint32_t v) {
    uint8_t b[4] = {(uint8_t)v, (uint8_t)(v >> 8), (uint8_t)(v >> 16), (uint8_t)(v >> 24)};
    w_bytes(w, b, 4);
}

static void w_i32(wbuf *w, int32_t v) {
    w_u32(w, (uint32_t)v);
}

static void w_f32(wbuf *w, float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    w_u32(w, u);
}

static void w_str(wbuf *w, const char *s) {
    w_bytes(w, s, strlen(s) + 1);
}

static uint32_t rd_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static float rd_f32(const uint8_t *p) {
    uint32_t u = rd_u32(p);
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static bool same_bits(const void *a, const void *b, size_t n) {
    return n == 0 || memcmp(a, b, n) == 0;
}

/* A marker is missing when any coordinate is NaN (the codec's rule on both sides). */
static bool marker_missing(const float *m) {
    return isnan(m[0]) || isnan(m[1]) || isnan(m[2]);
}

/* Markers compare equal when both are missing or bit for bit equal. */
static void assert_markers_equal(const float *a, const float *b, uint32_t n) {
    for (uint32_t i = 0; i < n; i++) {
        bool ma = marker_missing(a + 3 * i), mb = marker_missing(b + 3 * i);
        assert_int_equal(ma, mb);
        if (!ma)
            assert_true(same_bits(a + 3 * i, b + 3 * i, 12));
    }
}

static void assert_frames_equal(const tf_frame *a, const tf_frame *b) {
    assert_int_equal(a->iframe, b->iframe);
    assert_int_equal(a->n_bodies, b->n_bodies);
    for (uint32_t i = 0; i < a->n_bodies; i++) {
        const tf_body_frame *x = &a->bodies[i], *y = &b->bodies[i];
        assert_string_equal(x->name, y->name);
        assert_int_equal(x->n_markers, y->n_markers);
        assert_markers_equal(x->xyz, y->xyz, x->n_markers);
        assert_int_equal(x->n_segments, y->n_segments);
        assert_true(same_bits(x->segments, y->segments, 56 * (size_t)x->n_segments));
        assert_int_equal(x->n_dofs, y->n_dofs);
        assert_true(same_bits(x->dofs, y->dofs, 8 * (size_t)x->n_dofs));
        if (a->tags & TF_HAS_FLAGS)
            assert_true(same_bits(x->flags, y->flags, x->n_markers));
        if (a->tags & TF_HAS_ZOOMFOCUS) {
            assert_int_equal(x->zoom, y->zoom);
            assert_int_equal(x->focus, y->focus);
        }
    }
    assert_int_equal(a->n_unident, b->n_unident);
    assert_true(same_bits(a->unident, b->unident, 12 * (size_t)a->n_unident));
    assert_int_equal(a->n_channels, b->n_channels);
    assert_int_equal(a->n_samples, b->n_samples);
    assert_true(same_bits(a->analog, b->analog, 2 * (size_t)a->n_channels * (size_t)a->n_samples));
    assert_int_equal(a->n_plates, b->n_plates);
    assert_int_equal(a->n_force_samples, b->n_force_samples);
    assert_true(same_bits(a->forces, b->forces,
                          28 * (size_t)a->n_plates * (size_t)a->n_force_samples));
    assert_int_equal(a->reserved, b->reserved);
    assert_true(same_bits(&a->delay, &b->delay, 4) || (isnan(a->delay) && isnan(b->delay)));
    assert_int_equal(a->tags, b->tags);
    if (a->tags & TF_HAS_ENCODER) {
        assert_int_equal(a->enc_counters, b->enc_counters);
        assert_int_equal(a->enc_samples, b->enc_samples);
        assert_true(same_bits(a->encoder, b->encoder,
                              8 * (size_t)a->enc_counters * (size_t)a->enc_samples));
    }
    if (a->tags & TF_HAS_RECORDING) {
        assert_int_equal(a->rec_recording, b->rec_recording);
        assert_int_equal(a->rec_first, b->rec_first);
        assert_int_equal(a->rec_last, b->rec_last);
        assert_string_equal(a->rec_filename, b->rec_filename);
    }
    if (a->tags & TF_HAS_TIMECODE)
        assert_memory_equal(a->timecode, b->timecode, sizeof(a->timecode));
    if (a->tags & TF_HAS_HOST_TS) {
        assert_true(a->recv_ns == b->recv_ns);
        assert_true(a->sent_ns == b->sent_ns);
    }
    if (a->tags & TF_HAS_SOURCE) {
        assert_int_equal(a->generation, b->generation);
        assert_int_equal(a->upstream_iframe, b->upstream_iframe);
    }
}

static void set_body(tf_frame *f, uint32_t i, const char *name, uint32_t n) {
    tf_body_frame *b = &f->bodies[i];
    assert_int_equal(tf_body_frame_reserve(b, n, 0, 0), 0);
    snprintf(b->name, sizeof(b->name), "%s", name);
    b->n_markers = n;
    for (uint32_t m = 0; m < n; m++) {
        /* Values exact in float32, with a sporadic missing marker. */
        b->xyz[3 * m] = 1000.0f * (float)(i + 1) + 20.0f * (float)m + 0.5f;
        b->xyz[3 * m + 1] = -500.0f * (float)(i + 1) + 5.25f * (float)m;
        b->xyz[3 * m + 2] = 800.0f + 10.0f * (float)m - 0.125f;
        b->flags[m] = (uint8_t)(m % 3 == 0 ? TF_MF_INTERP : 0);
        if ((m * 7 + i) % 11 == 3) {
            b->xyz[3 * m] = b->xyz[3 * m + 1] = b->xyz[3 * m + 2] = NAN;
            b->flags[m] = TF_MF_MISSING;
        }
    }
    b->n_segments = b->n_dofs = 0;
    f->n_bodies = i + 1 > f->n_bodies ? i + 1 : f->n_bodies;
}

/* The 2-body, 67-marker scene of the mock host (Nurse 35, Patient 32). */
static void make_basic(tf_frame *f) {
    tf_frame_init(f);
    f->iframe = 4242;
    set_body(f, 0, "Nurse", 35);
    set_body(f, 1, "Patient", 32);
    f->delay = 0.004f;
}

/* Every section and every tag filled with values that expose byte-order or offset slips. */
static void make_full(tf_frame *f) {
    make_basic(f);
    tf_body_frame *b = &f->bodies[1];
    assert_int_equal(tf_body_frame_reserve(b, 32, 3, 2), 0);
    b->n_segments = 3;
    for (int k = 0; k < 21; k++)
        b->segments[k] = k * 1.0000001 - 7.5;
    b->segments[20] = -0.0;
    b->n_dofs = 2;
    b->dofs[0] = 1e-310; /* a subnormal survives bit for bit */
    b->dofs[1] = -123456.789;
    f->n_unident = 3;
    f->unident = malloc(9 * sizeof(float));
    f->cap_unident = 9;
    for (int k = 0; k < 9; k++)
        f->unident[k] = -100.0f - (float)k;
    f->unident[4] = NAN; /* unidentified markers are copied raw, NaN included */
    f->n_channels = 3;
    f->n_samples = 4;
    f->analog = malloc(12 * sizeof(int16_t));
    f->cap_analog = 12;
    for (int k = 0; k < 12; k++)
        f->analog[k] = (int16_t)(k * 1000 - 6000);
    f->analog[11] = INT16_MIN;
    f->n_plates = 2;
    f->n_force_samples = 2;
    f->forces = malloc(28 * sizeof(float));
    f->cap_forces = 28;
    for (int k = 0; k < 28; k++)
        f->forces[k] = (float)k * 0.25f - 3.0f;
    f->reserved = 7;
    f->tags = TF_HAS_ENCODER | TF_HAS_RECORDING | TF_HAS_ZOOMFOCUS | TF_HAS_TIMECODE |
              TF_HAS_HOST_TS | TF_HAS_FLAGS | TF_HAS_SOURCE;
    f->enc_counters = 2;
    f->enc_samples = 3;
    f->encoder = malloc(6 * sizeof(double));
    f->cap_encoder = 6;
    for (int k = 0; k < 6; k++)
        f->encoder[k] = k * 0.5 - 1.0;
    f->rec_recording = 1;
    f->rec_first = 10;
    f->rec_last = 4242;
    snprintf(f->rec_filename, sizeof(f->rec_filename), "%s", "C:\\Captures\\mock_take.cap");
    f->bodies[0].zoom = 101;
    f->bodies[0].focus = 201;
    f->bodies[1].zoom = -102;
    f->bodies[1].focus = 202;
    int32_t tc[5] = {1, 10, 59, 58, 29};
    memcpy(f->timecode, tc, sizeof(tc));
    f->recv_ns = 0x0123456789abcdefULL;
    f->sent_ns = 0xfedcba9876543210ULL;
    f->generation = 0xdeadbeefu;
    f->upstream_iframe = -5;
}

static uint8_t *encode_alloc(const tf_frame *f, long *ret_len) {
    long size = tf_frame_size(f);
    assert_true(size > 0);
    uint8_t *buf = malloc((size_t)size);
    assert_non_null(buf);
    long n = tf_frame_encode(f, buf, (size_t)size);
    assert_int_equal(n, size);
    *ret_len = n;
    return buf;
}

/* Offset just after section 5 of an encoding of f. */
static size_t end_of_section5(const tf_frame *f) {
    tf_frame g;
    tf_frame_init(&g);
    assert_int_equal(tf_frame_copy(&g, f), 0);
    g.tags = 0;
    long size = tf_frame_size(&g);
    tf_frame_done(&g);
    return (size_t)size - 8;
}

/* ------------------------------------------------------------------ names */

static void test_pkt_names(void **state) {
    (void)state;
    assert_string_equal(tf_pkt_name(13), "FRAME_OF_DATA");
    assert_string_equal(tf_pkt_name(0), "HELLO_WORLD");
    assert_string_equal(tf_pkt_name(0x5678), "UNRECOGNIZED_COMMAND");
    assert_string_equal(tf_pkt_name(TF_PKT_PATCH), "PATCH");
    assert_null(tf_pkt_name(4));
    assert_null(tf_pkt_name(0x0101));
}

/* ------------------------------------------------------------------ frames */

static void test_frame_markers_roundtrip(void **state) {
    (void)state;
    tf_frame f, g;
    make_basic(&f);
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    /* 8 + ("Nurse" 6 + 12 + 35*12) + ("Patient" 8 + 12 + 32*12) + 4 + 16 + 8 */
    assert_int_equal(n, 8 + 6 + 12 + 420 + 8 + 12 + 384 + 4 + 16 + 8);
    tf_decode_err err = {0, 0};
    assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
    assert_frames_equal(&f, &g);
    assert_true(g.has_trailer);
    assert_int_equal(g.tags, 0);
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
}

static void test_frame_nan_to_xempty(void **state) {
    (void)state;
    tf_frame f;
    make_basic(&f);
    f.n_bodies = 1;
    f.bodies[0].n_markers = 3;
    float *m = f.bodies[0].xyz;
    m[0] = 1.0f, m[1] = 2.0f, m[2] = 3.0f;
    m[3] = NAN, m[4] = 5.0f, m[5] = 6.0f; /* x NaN */
    m[6] = 7.0f, m[7] = 8.0f, m[8] = NAN; /* only z NaN: still missing */
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    const uint8_t *p = buf + 8 + 6 + 4; /* first marker of body 0 */
    assert_true(rd_f32(p) == 1.0f);
    for (int k = 3; k < 9; k++)
        assert_true(rd_f32(p + 4 * k) == TF_XEMPTY);
    tf_frame_done(&f);
    free(buf);
}

static void test_frame_xempty_to_nan(void **state) {
    (void)state;
    wbuf w;
    w_init(&w);
    w_i32(&w, 1);
    w_i32(&w, 1);
    w_str(&w, "B");
    w_i32(&w, 3);
    w_f32(&w, TF_XEMPTY), w_f32(&w, 1.0f), w_f32(&w, 2.0f); /* x only: missing */
    w_f32(&w, 1.0f), w_f32(&w, NAN), w_f32(&w, 2.0f);       /* any NaN: missing */
    w_f32(&w, 1.0f), w_f32(&w, TF_XEMPTY), w_f32(&w, 2.0f); /* readers test x only */
    w_i32(&w, 0), w_i32(&w, 0), w_i32(&w, 0);
    w_i32(&w, 0), w_i32(&w, 0), w_i32(&w, 0), w_i32(&w, 0);
    tf_frame f;
    tf_frame_init(&f);
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&f, w.b, w.n, &err), 0);
    const float *m = f.bodies[0].xyz;
    for (int k = 0; k < 6; k++)
        assert_true(isnan(m[k]));
    assert_true(m[6] == 1.0f && m[7] == TF_XEMPTY && m[8] == 2.0f);
    /* No trailer on the wire: the delay is unknown, not zero. */
    assert_false(f.has_trailer);
    assert_true(isnan(f.delay));
    tf_frame_done(&f);
    free(w.b);
}

static void test_frame_all_sections_roundtrip(void **state) {
    (void)state;
    tf_frame f, g;
    make_full(&f);
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    tf_decode_err err = {0, 0};
    assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
    assert_frames_equal(&f, &g);
    /* Re-encoding the decoded frame gives the same bytes. */
    long n2;
    uint8_t *buf2 = encode_alloc(&g, &n2);
    assert_int_equal(n, n2);
    assert_memory_equal(buf, buf2, (size_t)n);
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
    free(buf2);
}

/* Each tag alone: its block header says the right tag and size, and it round-trips. */
static void test_frame_each_tag(void **state) {
    (void)state;
    static const struct {
        uint32_t bit;
        int32_t tag;
        uint32_t nbytes;
    } cases[] = {
        {TF_HAS_ENCODER, 11, 8 + 8 * 6},
        {TF_HAS_RECORDING, 12, 12 + 25 + 1},
        {TF_HAS_ZOOMFOCUS, 13, 16},
        {TF_HAS_TIMECODE, 100, 20},
        {TF_HAS_HOST_TS, 101, 16},
        {TF_HAS_FLAGS, 102, 4 + 35 + 4 + 32},
        {TF_HAS_SOURCE, 103, 8},
    };
    for (size_t c = 0; c < sizeof(cases) / sizeof(cases[0]); c++) {
        tf_frame f, g;
        make_full(&f);
        f.tags = cases[c].bit;
        tf_frame_init(&g);
        long n;
        uint8_t *buf = encode_alloc(&f, &n);
        size_t e5 = end_of_section5(&f);
        assert_int_equal((size_t)n, e5 + 8 + 8 + cases[c].nbytes);
        assert_int_equal((int32_t)rd_u32(buf + e5), 7);          /* reserved */
        assert_true(rd_f32(buf + e5 + 4) == 0.004f);             /* fDelay */
        assert_int_equal((int32_t)rd_u32(buf + e5 + 8), cases[c].tag);
        assert_int_equal(rd_u32(buf + e5 + 12), cases[c].nbytes);
        tf_decode_err err;
        assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
        assert_int_equal(g.tags, cases[c].bit);
        assert_frames_equal(&f, &g);
        tf_frame_done(&f);
        tf_frame_done(&g);
        free(buf);
    }
}

static void test_frame_delay_nan_writes_zero(void **state) {
    (void)state;
    tf_frame f, g;
    make_basic(&f);
    f.delay = NAN;
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    size_t e5 = end_of_section5(&f);
    assert_int_equal((size_t)n, e5 + 8);
    assert_true(rd_f32(buf + e5 + 4) == 0.0f);
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
    assert_true(g.has_trailer);
    assert_true(g.delay == 0.0f);
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
}

/* 0..4 bytes after section 5 mean "no trailer"; 5..7 are a broken trailer. */
static void test_frame_trailer_absent(void **state) {
    (void)state;
    tf_frame f, g;
    make_basic(&f);
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    size_t e5 = end_of_section5(&f);
    tf_decode_err err;
    for (size_t extra = 0; extra <= 8; extra++) {
        int rc = tf_frame_decode(&g, buf, e5 + extra, &err);
        if (extra <= 4) {
            assert_int_equal(rc, 0);
            assert_false(g.has_trailer);
            assert_true(isnan(g.delay));
            assert_markers_equal(f.bodies[1].xyz, g.bodies[1].xyz, 32);
        } else if (extra < 8) {
            assert_int_equal(rc, TF_E_TRUNCATED);
            assert_int_equal(err.offset, e5 + 4);
        } else {
            assert_int_equal(rc, 0);
            assert_true(g.has_trailer);
            assert_true(g.delay == 0.004f);
        }
    }
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
}

static void test_frame_unknown_tags_skipped(void **state) {
    (void)state;
    tf_frame f, g;
    make_basic(&f);
    f.tags = TF_HAS_TIMECODE;
    f.timecode[4] = 17;
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    size_t e5 = end_of_section5(&f);
    /* trailer, an unknown tag of 10 bytes, an empty unknown tag, then the timecode. */
    wbuf w;
    w_init(&w);
    w_bytes(&w, buf, e5 + 8);
    w_i32(&w, 555);
    w_i32(&w, 10);
    w_bytes(&w, "0123456789", 10);
    w_i32(&w, -3);
    w_i32(&w, 0);
    w_bytes(&w, buf + e5 + 8, (size_t)n - e5 - 8);
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&g, w.b, w.n, &err), 0);
    assert_int_equal(g.tags, TF_HAS_TIMECODE);
    assert_int_equal(g.timecode[4], 17);
    /* Up to four stray bytes after the last block are ignored, as stock readers do. */
    for (int k = 1; k <= 4; k++) {
        w_u32(&w, 0);
        w.n -= 4 - (size_t)k;
        assert_int_equal(tf_frame_decode(&g, w.b, w.n, &err), 0);
        w.n -= (size_t)k;
    }
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
    free(w.b);
}

/* Cutting a valid frame anywhere gives an error at or before the cut, or a frame that ends
 * where a reader may legitimately stop (no trailer, or between tagged blocks). */
static void test_frame_every_truncation(void **state) {
    (void)state;
    tf_frame f, g;
    make_full(&f);
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    size_t e5 = end_of_section5(&f);
    bool *ok = calloc((size_t)n + 1, 1);
    assert_non_null(ok);
    for (size_t k = 0; k <= 4; k++)
        ok[e5 + k] = true;
    for (size_t off = e5 + 8; off <= (size_t)n;) {
        for (size_t k = 0; k <= 4 && off + k <= (size_t)n; k++)
            ok[off + k] = true;
        if (off + 8 > (size_t)n)
            break;
        off += 8 + rd_u32(buf + off + 4);
    }
    size_t errors = 0;
    for (size_t len = 0; len < (size_t)n; len++) {
        /* A copy of exactly len bytes, so a sanitizer sees any read past the end. */
        uint8_t *cut = malloc(len ? len : 1);
        assert_non_null(cut);
        memcpy(cut, buf, len);
        tf_decode_err err = {0, 0};
        int rc = tf_frame_decode(&g, cut, len, &err);
        if (ok[len]) {
            assert_int_equal(rc, 0);
        } else {
            assert_true(rc < 0);
            assert_int_equal(err.code, rc);
            assert_true(err.offset <= len);
            errors++;
        }
        free(cut);
    }
    assert_true(errors > (size_t)n - 60);
    /* The frame is still fit to decode into after all those failures. */
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
    assert_frames_equal(&f, &g);
    free(ok);
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
}

/* A frame header with one body "B" whose marker count is the given value. */
static void frame_with_count(wbuf *w, int32_t n_markers) {
    w_init(w);
    w_i32(w, 1);
    w_i32(w, 1);
    w_str(w, "B");
    w_i32(w, n_markers);
    for (int k = 0; k < 40; k++)
        w_f32(w, 1.0f);
}

static void expect_frame_err(const wbuf *w, int code, size_t offset) {
    tf_frame f;
    tf_frame_init(&f);
    tf_decode_err err = {0, 0};
    assert_int_equal(tf_frame_decode(&f, w->b, w->n, &err), code);
    assert_int_equal(err.code, code);
    assert_int_equal(err.offset, offset);
    tf_frame_done(&f);
}

static void test_frame_oversized_counts(void **state) {
    (void)state;
    wbuf w;
    frame_with_count(&w, 1000000000);
    expect_frame_err(&w, TF_E_MARKERS, 10);
    free(w.b);
    frame_with_count(&w, 1001);
    expect_frame_err(&w, TF_E_MARKERS, 10);
    free(w.b);
    frame_with_count(&w, 1000); /* within the limit, but 12000 bytes are not there */
    expect_frame_err(&w, TF_E_COUNT, 10);
    free(w.b);
    frame_with_count(&w, -1);
    expect_frame_err(&w, TF_E_COUNT, 10);
    free(w.b);

    w_init(&w);
    w_i32(&w, 1);
    w_i32(&w, 101);
    for (int k = 0; k < 101 * 13; k++)
        w_bytes(&w, "", 1);
    expect_frame_err(&w, TF_E_BODIES, 4);
    w.n = 8 + 100 * 13 - 1; /* 100 bodies but not the 13 bytes each needs */
    memcpy(w.b + 4, "\x64\0\0\0", 4);
    expect_frame_err(&w, TF_E_COUNT, 4);
    free(w.b);

    /* Segments, DOFs, unidentified markers, analog and forces with counts too big. */
    static const int32_t huge[] = {0x7fffffff, 0x40000000, 3};
    for (size_t h = 0; h < 3; h++) {
        for (int section = 0; section < 5; section++) {
            w_init(&w);
            w_i32(&w, 1);
            w_i32(&w, 1);
            w_str(&w, "B");
            w_i32(&w, 0);
            size_t at;
            if (section == 0) {
                at = w.n;
                w_i32(&w, huge[h]);
            } else {
                w_i32(&w, 0);
                if (section == 1) {
                    at = w.n;
                    w_i32(&w, huge[h]);
                } else {
                    w_i32(&w, 0);
                    if (section == 2) {
                        at = w.n;
                        w_i32(&w, huge[h]);
                    } else {
                        w_i32(&w, 0);
                        if (section == 4)
                            w_i32(&w, 0), w_i32(&w, 0);
                        at = w.n;
                        /* nChannels x nSamples (or plates x samples) overflows 32 bits. */
                        w_i32(&w, huge[h]);
                        w_i32(&w, huge[h]);
                    }
                }
            }
            w_i32(&w, 0);
            w_i32(&w, 0);
            expect_frame_err(&w, TF_E_COUNT, at);
            free(w.b);
        }
    }
}

static void test_frame_names(void **state) {
    (void)state;
    char name[200];
    memset(name, 'a', sizeof(name));
    wbuf w;
    /* No NUL before the end of the payload. */
    w_init(&w);
    w_i32(&w, 1);
    w_i32(&w, 1);
    w_bytes(&w, "NurseNurseNurse", 15);
    expect_frame_err(&w, TF_E_STRING, 8);
    /* 128 bytes before the NUL: one over the limit. */
    w.n = 8;
    w_bytes(&w, name, 128);
    w_bytes(&w, "", 1);
    for (int k = 0; k < 7; k++)
        w_i32(&w, 0);
    expect_frame_err(&w, TF_E_NAME_LONG, 8);
    /* 127 bytes is fine. */
    w.n = 8;
    w_bytes(&w, name, 127);
    w_bytes(&w, "", 1);
    for (int k = 0; k < 8; k++)
        w_i32(&w, 0);
    tf_frame f;
    tf_frame_init(&f);
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&f, w.b, w.n, &err), 0);
    assert_int_equal(strlen(f.bodies[0].name), 127);
    tf_frame_done(&f);
    free(w.b);
}

/* The basic frame (trailer, no tags) followed by whatever the test appends. */
static size_t base_for_tags(wbuf *w, tf_frame *f) {
    make_basic(f);
    long n;
    uint8_t *buf = encode_alloc(f, &n);
    w_init(w);
    w_bytes(w, buf, (size_t)n);
    free(buf);
    return (size_t)n;
}

static void expect_tag_err(const uint8_t *tag_bytes, size_t n, int code, size_t rel_offset) {
    tf_frame f;
    wbuf w;
    size_t base = base_for_tags(&w, &f);
    w_bytes(&w, tag_bytes, n);
    expect_frame_err(&w, code, base + rel_offset);
    tf_frame_done(&f);
    free(w.b);
}

static void test_frame_bad_tags(void **state) {
    (void)state;
    uint8_t t[600];
    memset(t, 0, sizeof(t));
    /* 5..7 stray bytes cannot hold a block header. */
    for (size_t k = 5; k <= 7; k++)
        expect_tag_err(t, k, TF_E_TAG, 0);
    /* nBytes negative, or more than remains. */
    memcpy(t, "\x64\0\0\0\xff\xff\xff\xff", 8);
    expect_tag_err(t, 8, TF_E_TAG, 4);
    memcpy(t, "\x64\0\0\0\x14\0\0\0", 8);
    expect_tag_err(t, 8 + 19, TF_E_TAG, 4);
    /* Known tags with the wrong size. */
    static const struct {
        int32_t tag;
        uint32_t nbytes;
    } wrong[] = {{100, 16}, {100, 24}, {101, 8}, {103, 4}, {13, 8}, {13, 24}, {11, 4}, {12, 12}};
    for (size_t c = 0; c < sizeof(wrong) / sizeof(wrong[0]); c++) {
        memset(t, 0, sizeof(t));
        t[0] = (uint8_t)wrong[c].tag;
        t[4] = (uint8_t)wrong[c].nbytes;
        expect_tag_err(t, 8 + wrong[c].nbytes, TF_E_TAG, 4);
    }
    /* Encoder: three counters; or nBytes not 8 + 8 n s. */
    memset(t, 0, sizeof(t));
    memcpy(t, "\x0b\0\0\0\x08\0\0\0\x03\0\0\0\0\0\0\0", 16);
    expect_tag_err(t, 16, TF_E_TAG, 8);
    memcpy(t, "\x0b\0\0\0\x10\0\0\0\x02\0\0\0\x01\0\0\0", 16);
    expect_tag_err(t, 8 + 16, TF_E_TAG, 4);
    memcpy(t, "\x0b\0\0\0\x08\0\0\0\x01\0\0\0\xff\xff\xff\xff", 16);
    expect_tag_err(t, 16, TF_E_TAG, 12);
    /* Recording: file name without a NUL inside the block; file name of 256 bytes. */
    memset(t, 'x', sizeof(t));
    memcpy(t, "\x0c\0\0\0\x14\0\0\0", 8);
    memset(t + 8, 0, 12);
    expect_tag_err(t, 8 + 20, TF_E_STRING, 20);
    memcpy(t, "\x0c\0\0\0\x0d\x01\0\0", 8); /* 12 + 256 + 1 */
    t[8 + 12 + 256] = 0;
    expect_tag_err(t, 8 + 12 + 257, TF_E_NAME_LONG, 20);
    /* Marker flags: a count that is not the body's marker count; a byte too many. */
    memset(t, 0, sizeof(t));
    memcpy(t, "\x66\0\0\0\x4b\0\0\0\x22\0\0\0", 12); /* 34 flags for 35 markers */
    memcpy(t + 8 + 39, "\x20\0\0\0", 4);
    expect_tag_err(t, 8 + 75, TF_E_TAG, 8);
    memcpy(t, "\x66\0\0\0\x4c\0\0\0\x23\0\0\0", 12);
    memcpy(t + 8 + 39, "\x20\0\0\0", 4);
    expect_tag_err(t, 8 + 76, TF_E_TAG, 8 + 75);
    /* The same flags with the right size are accepted. */
    memcpy(t, "\x66\0\0\0\x4b\0\0\0\x23\0\0\0", 12);
    tf_frame f;
    wbuf w;
    base_for_tags(&w, &f);
    w_bytes(&w, t, 8 + 75);
    tf_frame g;
    tf_frame_init(&g);
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&g, w.b, w.n, &err), 0);
    assert_int_equal(g.tags, TF_HAS_FLAGS);
    tf_frame_done(&g);
    tf_frame_done(&f);
    free(w.b);
}

static void test_frame_encode_limits(void **state) {
    (void)state;
    tf_frame f;
    make_basic(&f);
    uint8_t buf[4096];
    f.n_bodies = 101;
    assert_int_equal(tf_frame_size(&f), TF_E_BODIES);
    assert_int_equal(tf_frame_encode(&f, buf, sizeof(buf)), TF_E_BODIES);
    f.n_bodies = 2;
    f.bodies[0].n_markers = 1001;
    assert_int_equal(tf_frame_encode(&f, buf, sizeof(buf)), TF_E_MARKERS);
    f.bodies[0].n_markers = 35;
    memset(f.bodies[0].name, 'n', TF_NAME_MAX);
    assert_int_equal(tf_frame_encode(&f, buf, sizeof(buf)), TF_E_NAME_LONG);
    strcpy(f.bodies[0].name, "Nurse");
    f.tags = TF_HAS_ENCODER;
    f.enc_counters = 3;
    f.enc_samples = 0;
    assert_int_equal(tf_frame_encode(&f, buf, sizeof(buf)), TF_E_RANGE);
    f.tags = TF_HAS_RECORDING;
    memset(f.rec_filename, 'f', TF_FILENAME_MAX);
    assert_int_equal(tf_frame_encode(&f, buf, sizeof(buf)), TF_E_NAME_LONG);
    f.rec_filename[255] = 0;
    long size = tf_frame_size(&f);
    assert_true(size > 0);
    assert_int_equal(tf_frame_encode(&f, buf, (size_t)size - 1), TF_E_NOSPACE);
    assert_int_equal(tf_frame_encode(&f, buf, sizeof(buf)), size);
    f.n_channels = -1;
    assert_int_equal(tf_frame_size(&f), TF_E_RANGE);
    tf_frame_done(&f);
}

/* Decoding the same shape again reuses every buffer (no allocation in steady state). */
static void test_frame_buffers_reused(void **state) {
    (void)state;
    tf_frame f, g;
    make_full(&f);
    tf_frame_init(&g);
    long n;
    uint8_t *buf = encode_alloc(&f, &n);
    tf_decode_err err;
    assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
    const void *p[8] = {g.bodies[0].xyz, g.bodies[1].xyz, g.bodies[1].segments,
                        g.bodies[1].dofs, g.unident, g.analog, g.forces, g.encoder};
    for (int k = 0; k < 100; k++)
        assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
    const void *q[8] = {g.bodies[0].xyz, g.bodies[1].xyz, g.bodies[1].segments,
                        g.bodies[1].dofs, g.unident, g.analog, g.forces, g.encoder};
    assert_memory_equal(p, q, sizeof(p));
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
}

static void test_frame_lifecycle_shape_copy(void **state) {
    (void)state;
    tf_frame_free(NULL);
    tf_frame_done(NULL);
    tf_frame *f = tf_frame_new();
    assert_non_null(f);
    assert_true(isnan(f->delay));
    static const char *const bodies[2] = {"Nurse", "Patient"};
    static const char *const m0[2] = {"LFHD", "RFHD"};
    static const char *const m1[3] = {"P_Head", "P_Chin", "P_C7"};
    static const char *const *const markers[2] = {m0, m1};
    static const uint32_t counts[2] = {2, 3};
    tf_defs d;
    tf_defs_init(&d);
    assert_int_equal(tf_defs_build(&d, 2, bodies, counts, markers), 0);
    assert_int_equal(tf_frame_shape(f, &d), 0);
    assert_int_equal(f->n_bodies, 2);
    assert_string_equal(f->bodies[1].name, "Patient");
    assert_int_equal(f->bodies[1].n_markers, 3);
    for (int k = 0; k < 9; k++)
        assert_true(isnan(f->bodies[1].xyz[k]));
    assert_int_equal(f->tags, 0);

    tf_frame full;
    make_full(&full);
    tf_frame copy;
    tf_frame_init(&copy);
    assert_int_equal(tf_frame_copy(&copy, f), 0);
    assert_int_equal(tf_frame_copy(&copy, &full), 0); /* a bigger frame into used buffers */
    assert_frames_equal(&full, &copy);
    assert_int_equal(tf_frame_copy(&copy, f), 0); /* and a smaller one again */
    assert_frames_equal(f, &copy);
    assert_int_equal(tf_frame_shape(&full, &d), 0);
    assert_int_equal(full.n_unident, 0);
    assert_int_equal(full.n_channels, 0);
    assert_int_equal(full.bodies[1].n_segments, 0);
    tf_frame_done(&copy);
    tf_frame_done(&copy); /* twice is harmless */
    tf_frame_done(&full);
    tf_frame_free(f);
    tf_defs_done(&d);
}

/* Every row of Res16bits.trc (real Cortex data with blank gaps) survives the codec; the
 * blank fields come back missing and nothing else does. */
static void test_frame_real_trc_rows(void **state) {
    (void)state;
    const char *dir = getenv("TF_TESTDATA");
    if (!dir)
        skip();
    char path[1024];
    snprintf(path, sizeof(path), "%s/Res16bits.trc", dir);
    FILE *fp = fopen(path, "r");
    if (!fp)
        skip();
    static char line[1 << 16];
    tf_frame f, g;
    tf_frame_init(&f);
    tf_frame_init(&g);
    uint8_t *buf = malloc(1 << 16);
    assert_non_null(buf);
    int lineno = 0, rows = 0;
    long blanks = 0, missing = 0;
    while (fgets(line, sizeof(line), fp)) {
        if (++lineno <= 5 || line[0] == '\r' || line[0] == '\n')
            continue;
        tf_body_frame *b = &f.bodies[0];
        assert_int_equal(tf_body_frame_reserve(b, 44, 0, 0), 0);
        strcpy(b->name, "Res16bits");
        b->n_markers = 44;
        f.n_bodies = 1;
        f.delay = 0.008f;
        /* Fields: frame, time, then x y z per marker; an empty field is a gap. */
        char *p = line;
        for (int field = 0; field < 2 + 3 * 44; field++) {
            char *end = p + strcspn(p, "\t\r\n");
            if (field >= 2) {
                float v = NAN;
                if (end > p)
                    v = strtof(p, NULL);
                else
                    blanks++;
                b->xyz[field - 2] = v;
            }
            p = *end == '\t' ? end + 1 : end;
        }
        f.iframe = rows++;
        long n = tf_frame_encode(&f, buf, 1 << 16);
        assert_true(n > 0);
        tf_decode_err err;
        assert_int_equal(tf_frame_decode(&g, buf, (size_t)n, &err), 0);
        assert_frames_equal(&f, &g);
        for (int m = 0; m < 44; m++)
            missing += isnan(g.bodies[0].xyz[3 * m]);
    }
    fclose(fp);
    assert_int_equal(rows, 100);
    assert_true(blanks > 0);
    assert_int_equal(blanks, 3 * missing);
    tf_frame_done(&f);
    tf_frame_done(&g);
    free(buf);
}

/* ------------------------------------------------------------------ BODYDEFS */

/* Two bodies, one with segments and DOFs, two analog channels, one force plate. */
static void bodydefs_bytes(wbuf *w) {
    w_init(w);
    w_i32(w, 2);
    w_str(w, "Nurse");
    w_i32(w, 3);
    w_str(w, "LFHD");
    w_str(w, "RFHD");
    w_str(w, "C7");
    w_i32(w, 0);
    w_i32(w, 0);
    w_str(w, "Patient");
    w_i32(w, 2);
    w_str(w, "P_Head");
    w_str(w, "P_Chin");
    w_i32(w, 3);
    w_str(w, "Pelvis");
    w_i32(w, -1);
    w_str(w, "LThigh");
    w_i32(w, 0);
    w_str(w, "RThigh");
    w_i32(w, 0);
    w_i32(w, 2);
    w_str(w, "LHipFlex");
    w_str(w, "RHipFlex");
    w_i32(w, 2);
    w_str(w, "EMG1");
    w_str(w, "EMG2");
    w_i32(w, 1);
}

static void test_defs_roundtrip(void **state) {
    (void)state;
    wbuf w;
    bodydefs_bytes(&w);
    tf_defs d, e;
    tf_defs_init(&d);
    tf_defs_init(&e);
    tf_decode_err err;
    assert_int_equal(tf_defs_decode(&d, w.b, w.n, &err), 0);
    assert_int_equal(d.n_bodies, 2);
    assert_string_equal(d.bodies[0].markers[2], "C7");
    assert_int_equal(d.bodies[1].n_segments, 3);
    assert_string_equal(d.bodies[1].segments[1], "LThigh");
    assert_int_equal(d.bodies[1].parents[0], -1);
    assert_int_equal(d.bodies[1].parents[2], 0);
    assert_string_equal(d.bodies[1].dofs[1], "RHipFlex");
    assert_int_equal(d.n_analog, 2);
    assert_string_equal(d.analog[1], "EMG2");
    assert_int_equal(d.n_forceplates, 1);
    assert_int_equal(tf_defs_size(&d), (long)w.n);
    uint8_t out[1024];
    assert_int_equal(tf_defs_encode(&d, out, sizeof(out)), (long)w.n);
    assert_memory_equal(out, w.b, w.n);
    assert_int_equal(tf_defs_encode(&d, out, w.n - 1), TF_E_NOSPACE);

    assert_int_equal(tf_defs_copy(&e, &d), 0);
    assert_true(tf_defs_equal(&d, &e));
    tf_defs_done(&d);
    assert_int_equal(tf_defs_encode(&e, out, sizeof(out)), (long)w.n); /* the copy owns it all */
    assert_memory_equal(out, w.b, w.n);
    tf_defs_done(&e);
    tf_defs_done(&e);

    /* One changed byte anywhere in a name or a parent makes the definitions differ. */
    assert_int_equal(tf_defs_decode(&d, w.b, w.n, &err), 0);
    for (size_t k = 0; k < w.n; k++) {
        if (w.b[k] == 0)
            continue;
        wbuf v;
        w_init(&v);
        w_bytes(&v, w.b, w.n);
        v.b[k] ^= 0x01;
        if (tf_defs_decode(&e, v.b, v.n, &err) == 0) {
            assert_false(tf_defs_equal(&d, &e));
            tf_defs_done(&e);
        }
        free(v.b);
    }
    tf_defs_done(&d);
    free(w.b);
}

static void test_defs_build(void **state) {
    (void)state;
    static const char *const bodies[2] = {"A", "B"};
    static const char *const ma[1] = {"a1"};
    static const char *const *const markers[2] = {ma, NULL};
    uint32_t counts[2] = {1, 0};
    tf_defs d;
    tf_defs_init(&d);
    assert_int_equal(tf_defs_build(&d, 2, bodies, counts, markers), 0);
    uint8_t out[256];
    long n = tf_defs_encode(&d, out, sizeof(out));
    /* 4 + "A" 2 + 4 + "a1" 3 + 4 + 4 + "B" 2 + 4 + 4 + 4 + 4 + 4 */
    assert_int_equal(n, 43);
    tf_defs e;
    tf_decode_err err;
    assert_int_equal(tf_defs_decode(&e, out, (size_t)n, &err), 0);
    assert_true(tf_defs_equal(&d, &e));
    tf_defs_done(&e);
    tf_defs_done(&d);

    char longname[TF_NAME_MAX + 1];
    memset(longname, 'x', TF_NAME_MAX);
    longname[TF_NAME_MAX] = 0;
    const char *const lb[1] = {longname};
    counts[0] = 0;
    assert_int_equal(tf_defs_build(&d, 1, lb, counts, markers), TF_E_NAME_LONG);
    assert_int_equal(tf_defs_build(&d, 101, bodies, counts, markers), TF_E_BODIES);
    counts[0] = 1001;
    assert_int_equal(tf_defs_build(&d, 1, bodies, counts, markers), TF_E_MARKERS);
}

static void test_defs_every_truncation(void **state) {
    (void)state;
    wbuf w;
    bodydefs_bytes(&w);
    tf_defs d;
    for (size_t len = 0; len < w.n; len++) {
        uint8_t *cut = malloc(len ? len : 1);
        assert_non_null(cut);
        memcpy(cut, w.b, len);
        tf_defs_init(&d);
        d.n_bodies = 77; /* sentinel: must stay untouched on failure */
        tf_decode_err err = {0, 0};
        int rc = tf_defs_decode(&d, cut, len, &err);
        assert_true(rc < 0);
        assert_int_equal(err.code, rc);
        assert_true(err.offset <= len);
        assert_int_equal(d.n_bodies, 77);
        assert_null(d.pool);
        free(cut);
    }
    free(w.b);
}

static void expect_defs_err(const wbuf *w, int code, size_t offset) {
    tf_defs d;
    tf_defs_init(&d);
    tf_decode_err err = {0, 0};
    assert_int_equal(tf_defs_decode(&d, w->b, w->n, &err), code);
    assert_int_equal(err.offset, offset);
    assert_null(d.arrays);
}

static void test_defs_limits(void **state) {
    (void)state;
    wbuf w;
    w_init(&w);
    w_i32(&w, 101);
    for (int k = 0; k < 2000; k++)
        w_bytes(&w, "", 1);
    expect_defs_err(&w, TF_E_BODIES, 0);
    w.n = 0;
    w_i32(&w, -2);
    expect_defs_err(&w, TF_E_COUNT, 0);

    static const int32_t counts[] = {1000000000, 1001};
    for (int c = 0; c < 2; c++) {
        w.n = 0;
        w_i32(&w, 1);
        w_str(&w, "B");
        w_i32(&w, counts[c]);
        for (int k = 0; k < 2000; k++)
            w_str(&w, "m");
        expect_defs_err(&w, TF_E_MARKERS, 6);
    }
    /* 900 markers, each at least one byte, in fewer bytes. */
    w.n = 0;
    w_i32(&w, 1);
    w_str(&w, "B");
    w_i32(&w, 900);
    for (int k = 0; k < 100; k++)
        w_str(&w, "m");
    expect_defs_err(&w, TF_E_COUNT, 6);

    /* A marker name of 128 bytes; a name running off the end. */
    char name[130];
    memset(name, 'q', 128);
    name[128] = 0;
    w.n = 0;
    w_i32(&w, 1);
    w_str(&w, "B");
    w_i32(&w, 1);
    w_str(&w, name);
    for (int k = 0; k < 4; k++)
        w_i32(&w, 0);
    expect_defs_err(&w, TF_E_NAME_LONG, 10);
    w.n = 0;
    w_i32(&w, 1);
    w_str(&w, "B");
    w_i32(&w, 1);
    w_bytes(&w, "LFHDLFHDLFHD", 12);
    expect_defs_err(&w, TF_E_STRING, 10);
    /* Segment counts that cannot fit (5 bytes each at least). */
    w.n = 0;
    w_i32(&w, 1);
    w_str(&w, "B");
    w_i32(&w, 0);
    w_i32(&w, 0x7fffffff);
    w_i32(&w, 0);
    w_i32(&w, 0);
    w_i32(&w, 0);
    expect_defs_err(&w, TF_E_COUNT, 10);
    free(w.b);
}

/* ------------------------------------------------------------------ PATCH */

static void test_patch(void **state) {
    (void)state;
    tf_patch p, q;
    tf_patch_init(&p);
    tf_patch_init(&q);
    assert_int_equal(tf_patch_reserve(&p, 3), 0);
    p.body = 1;
    p.marker = 17;
    p.first_iframe = 1000;
    p.count = 3;
    float v[9] = {1.5f, 2.5f, 3.5f, NAN, 0.0f, 0.0f, -1.0f, -2.0f, -3.0f};
    memcpy(p.xyz, v, sizeof(v));
    p.flags[0] = TF_MF_SOLO;
    p.flags[1] = TF_MF_MISSING;
    p.flags[2] = TF_MF_INTERP | TF_MF_PREDICTED;
    uint8_t buf[128];
    assert_int_equal(tf_patch_size(&p), 16 + 39);
    assert_int_equal(tf_patch_encode(&p, buf, sizeof(buf)), 55);
    assert_true(rd_f32(buf + 16 + 13) == TF_XEMPTY);
    assert_true(rd_f32(buf + 16 + 21) == TF_XEMPTY);
    assert_int_equal(buf[16 + 12], TF_MF_SOLO);
    tf_decode_err err;
    assert_int_equal(tf_patch_decode(&q, buf, 55, &err), 0);
    assert_int_equal(q.body, 1);
    assert_int_equal(q.marker, 17);
    assert_int_equal(q.first_iframe, 1000);
    assert_int_equal(q.count, 3);
    assert_markers_equal(p.xyz, q.xyz, 3);
    assert_true(isnan(q.xyz[3]) && isnan(q.xyz[4]) && isnan(q.xyz[5]));
    assert_memory_equal(p.flags, q.flags, 3);
    assert_int_equal(tf_patch_encode(&p, buf, 54), TF_E_NOSPACE);

    for (size_t len = 0; len < 55; len++) {
        assert_true(tf_patch_decode(&q, buf, len, &err) < 0);
        assert_true(err.offset <= len);
    }
    uint8_t big[60];
    memcpy(big, buf, 55);
    assert_int_equal(tf_patch_decode(&q, big, 56, &err), TF_E_TRAILING);
    assert_int_equal(err.offset, 55);
    big[12] = 0xff, big[13] = 0xff, big[14] = 0xff, big[15] = 0x7f;
    assert_int_equal(tf_patch_decode(&q, big, 55, &err), TF_E_COUNT);
    assert_int_equal(err.offset, 12);
    memcpy(big, buf, 55);
    big[0] = 100;
    assert_int_equal(tf_patch_decode(&q, big, 55, &err), TF_E_RANGE);
    assert_int_equal(err.offset, 0);
    tf_patch_done(&p);
    tf_patch_done(&q);
    tf_patch_done(&q);
}

/* ------------------------------------------------------------------ small payloads */

static void test_subscribe(void **state) {
    (void)state;
    uint8_t buf[16];
    assert_int_equal(tf_subscribe_encode(1, 0xa5a5a5a5u, buf, sizeof(buf)), 8);
    assert_int_equal(tf_subscribe_encode(1, 0, buf, 7), TF_E_NOSPACE);
    assert_int_equal(tf_subscribe_encode(1, 0xa5a5a5a5u, buf, sizeof(buf)), 8);
    uint32_t ch = 99, fl = 99;
    tf_decode_err err;
    assert_int_equal(tf_subscribe_decode(&ch, &fl, buf, 8, &err), 0);
    assert_int_equal(ch, 1);
    assert_int_equal(fl, 0xa5a5a5a5u);
    ch = 99;
    assert_int_equal(tf_subscribe_decode(&ch, &fl, buf, 7, &err), TF_E_TRUNCATED);
    assert_int_equal(tf_subscribe_decode(&ch, &fl, buf, 9, &err), TF_E_TRAILING);
    assert_int_equal(err.offset, 8);
    assert_int_equal(ch, 99); /* untouched on failure */
}

static void test_errmsg(void **state) {
    (void)state;
    uint8_t buf[64];
    long n = tf_errmsg_encode(TF_E_TOO_LARGE, "payload over the limit", buf, sizeof(buf));
    assert_int_equal(n, 4 + 23);
    int32_t code = 0;
    const char *text = NULL;
    tf_decode_err err;
    assert_int_equal(tf_errmsg_decode(&code, &text, buf, (size_t)n, &err), 0);
    assert_int_equal(code, TF_E_TOO_LARGE);
    assert_string_equal(text, "payload over the limit");
    /* Truncated to fit the buffer, still terminated. */
    assert_int_equal(tf_errmsg_encode(-5, "abcdefgh", buf, 8), 8);
    assert_int_equal(tf_errmsg_decode(&code, &text, buf, 8, &err), 0);
    assert_string_equal(text, "abc");
    assert_int_equal(tf_errmsg_encode(-5, "x", buf, 4), TF_E_NOSPACE);
    assert_int_equal(tf_errmsg_decode(&code, &text, buf, 3, &err), TF_E_TRUNCATED);
    memcpy(buf + 4, "abcd", 4);
    assert_int_equal(tf_errmsg_decode(&code, &text, buf, 8, &err), TF_E_STRING);
    assert_int_equal(err.offset, 4);
    buf[6] = 0;
    assert_int_equal(tf_errmsg_decode(&code, &text, buf, 8, &err), TF_E_TRAILING);
    assert_int_equal(err.offset, 7);
}

static void test_me(void **state) {
    (void)state;
    tf_me me, back;
    memset(&me, 0, sizeof(me));
    strcpy(me.name, "takefill");
    me.version[0] = 1, me.version[1] = 7, me.version[2] = 0, me.version[3] = 3;
    uint8_t buf[TF_ME_SIZE + 4];
    memset(buf, 0xee, sizeof(buf));
    assert_int_equal(tf_me_encode(&me, buf, sizeof(buf)), TF_ME_SIZE);
    assert_int_equal(buf[8], 0);
    assert_int_equal(buf[127], 0); /* NUL-padded */
    assert_int_equal(buf[129], 7);
    assert_int_equal(buf[TF_ME_SIZE], 0xee);
    tf_decode_err err;
    assert_int_equal(tf_me_decode(&back, buf, TF_ME_SIZE, &err), 0);
    assert_string_equal(back.name, "takefill");
    assert_memory_equal(back.version, me.version, 4);
    assert_int_equal(tf_me_decode(&back, buf, TF_ME_SIZE - 1, &err), TF_E_TRUNCATED);
    assert_int_equal(tf_me_encode(&me, buf, TF_ME_SIZE - 1), TF_E_NOSPACE);
    memset(buf, 'z', TF_NAME_MAX);
    assert_int_equal(tf_me_decode(&back, buf, TF_ME_SIZE, &err), TF_E_STRING);
    assert_int_equal(err.offset, 0);
    memset(me.name, 'z', TF_NAME_MAX);
    assert_int_equal(tf_me_encode(&me, buf, sizeof(buf)), TF_E_NAME_LONG);
}

static void test_dgram(void **state) {
    (void)state;
    uint8_t payload[TF_SDK2_MAX_PAYLOAD + 1];
    memset(payload, 0x5a, sizeof(payload));
    static uint8_t dg[TF_SDK2_HDR + TF_SDK2_MAX_PAYLOAD + 1];
    long n = tf_sdk2_dgram_encode(TF_PKT_FRAME_OF_DATA, payload, 1000, dg, sizeof(dg));
    assert_int_equal(n, 1004);
    assert_int_equal(dg[0], 13);
    assert_int_equal(dg[1], 0);
    assert_int_equal(dg[2], 1000 & 0xff);
    assert_int_equal(dg[3], 1000 >> 8);
    uint16_t type = 0;
    const uint8_t *p = NULL;
    size_t pn = 0;
    tf_decode_err err;
    assert_int_equal(tf_sdk2_dgram_decode(dg, (size_t)n, &type, &p, &pn, &err), 0);
    assert_int_equal(type, 13);
    assert_int_equal(pn, 1000);
    assert_ptr_equal(p, dg + 4);
    assert_int_equal(tf_sdk2_dgram_decode(dg, 1003, &type, &p, &pn, &err), TF_E_TRUNCATED);
    assert_int_equal(err.offset, 2);
    assert_int_equal(tf_sdk2_dgram_decode(dg, 1005, &type, &p, &pn, &err), TF_E_TRAILING);
    assert_int_equal(err.offset, 1004);
    assert_int_equal(tf_sdk2_dgram_decode(dg, 3, &type, &p, &pn, &err), TF_E_TRUNCATED);
    assert_int_equal(tf_sdk2_dgram_encode(0x5678, NULL, 0, dg, sizeof(dg)), 4);
    assert_int_equal(tf_sdk2_dgram_decode(dg, 4, &type, &p, &pn, &err), 0);
    assert_int_equal(type, 0x5678);
    assert_int_equal(pn, 0);
    assert_int_equal(tf_sdk2_dgram_encode(13, payload, TF_SDK2_MAX_PAYLOAD, dg, sizeof(dg)),
                     TF_SDK2_HDR + TF_SDK2_MAX_PAYLOAD);
    assert_int_equal(tf_sdk2_dgram_encode(13, payload, TF_SDK2_MAX_PAYLOAD + 1, dg, sizeof(dg)),
                     TF_E_TOO_LARGE);
    assert_int_equal(tf_sdk2_dgram_encode(13, payload, 10, dg, 13), TF_E_NOSPACE);
    /* nBytes 65535 in a datagram that really carries it is still over the SDK2 limit. */
    static uint8_t huge[4 + 65535];
    huge[2] = 0xff, huge[3] = 0xff;
    assert_int_equal(tf_sdk2_dgram_decode(huge, sizeof(huge), &type, &p, &pn, &err),
                     TF_E_TOO_LARGE);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_pkt_names),
        cmocka_unit_test(test_frame_markers_roundtrip),
        cmocka_unit_test(test_frame_nan_to_xempty),
        cmocka_unit_test(test_frame_xempty_to_nan),
        cmocka_unit_test(test_frame_all_sections_roundtrip),
        cmocka_unit_test(test_frame_each_tag),
        cmocka_unit_test(test_frame_delay_nan_writes_zero),
        cmocka_unit_test(test_frame_trailer_absent),
        cmocka_unit_test(test_frame_unknown_tags_skipped),
        cmocka_unit_test(test_frame_every_truncation),
        cmocka_unit_test(test_frame_oversized_counts),
        cmocka_unit_test(test_frame_names),
        cmocka_unit_test(test_frame_bad_tags),
        cmocka_unit_test(test_frame_encode_limits),
        cmocka_unit_test(test_frame_buffers_reused),
        cmocka_unit_test(test_frame_lifecycle_shape_copy),
        cmocka_unit_test(test_frame_real_trc_rows),
        cmocka_unit_test(test_defs_roundtrip),
        cmocka_unit_test(test_defs_build),
        cmocka_unit_test(test_defs_every_truncation),
        cmocka_unit_test(test_defs_limits),
        cmocka_unit_test(test_patch),
        cmocka_unit_test(test_subscribe),
        cmocka_unit_test(test_errmsg),
        cmocka_unit_test(test_me),
        cmocka_unit_test(test_dgram),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
