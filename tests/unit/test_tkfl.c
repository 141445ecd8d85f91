/* Unit tests of the TKFL framing: the header, and the stream decoder under every split of
 * the input, with its limits and its sticky errors. */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_tkfl.h"

/* A stream of messages with known contents. */
typedef struct stream {
    uint8_t *b;
    size_t n;
    size_t n_msgs;
    size_t starts[32]; /* stream offset of each message */
    uint32_t lens[32];
} stream;

static uint8_t payload_byte(size_t msg, size_t k) {
    return (uint8_t)(msg * 31 + k * 7 + (k >> 8));
}

static void add_msg(stream *s, uint16_t type, uint32_t len, uint32_t seq) {
    assert_true(s->n_msgs < 32);
    s->b = realloc(s->b, s->n + TF_TKFL_HDR + len);
    assert_non_null(s->b);
    s->starts[s->n_msgs] = s->n;
    s->lens[s->n_msgs] = len;
    tf_tkfl_hdr_encode(type, len, seq, s->b + s->n);
    for (uint32_t k = 0; k < len; k++)
        s->b[s->n + TF_TKFL_HDR + k] = payload_byte(s->n_msgs, k);
    s->n += TF_TKFL_HDR + len;
    s->n_msgs++;
}

/* Ten messages: empty ones, small ones, one bigger than the decoder's first buffer. */
static void make_stream(stream *s) {
    memset(s, 0, sizeof(*s));
    static const uint32_t lens[] = {0, 1, 132, 0, 890, 70000, 15, 16, 17, 4096};
    for (size_t i = 0; i < sizeof(lens) / sizeof(lens[0]); i++)
        add_msg(s, (uint16_t)(i < 5 ? 13 : 0x0100 + i), lens[i], (uint32_t)(1000 + i));
}

static void check_msg(const stream *s, size_t i, const tf_tkfl_msg *m) {
    assert_true(i < s->n_msgs);
    assert_int_equal(m->hdr.version, 1);
    assert_int_equal(m->hdr.type, i < 5 ? 13 : 0x0100 + i);
    assert_int_equal(m->hdr.length, s->lens[i]);
    assert_int_equal(m->hdr.seq, 1000 + i);
    assert_non_null(m->payload);
    for (uint32_t k = 0; k < s->lens[i]; k++)
        if (m->payload[k] != payload_byte(i, k))
            fail_msg("message %zu byte %u differs", i, k);
}

/* A fixed-seed generator, so a failing split can be reproduced. */
static uint32_t lcg(uint32_t *state) {
    *state = *state * 1103515245u + 12345u;
    return *state >> 8;
}

/* Feeds the stream in chunks of the sizes `next` returns and checks every message. */
static void feed_all(const stream *s, size_t (*next)(uint32_t *), uint32_t seed) {
    tf_tkfl_dec d;
    tf_tkfl_dec_init(&d, 0);
    size_t got = 0, pos = 0;
    uint32_t st = seed;
    while (pos < s->n) {
        size_t chunk = next(&st);
        if (chunk > s->n - pos)
            chunk = s->n - pos;
        /* Copy the chunk so that a read past it is a sanitizer error. */
        uint8_t *c = malloc(chunk ? chunk : 1);
        assert_non_null(c);
        memcpy(c, s->b + pos, chunk);
        size_t off = 0;
        for (;;) {
            size_t used = 12345;
            tf_tkfl_msg m;
            tf_decode_err err;
            int rc = tf_tkfl_feed(&d, c + off, chunk - off, &used, &m, &err);
            assert_true(rc >= 0);
            assert_true(used <= chunk - off);
            off += used;
            if (rc == 1) {
                check_msg(s, got++, &m);
                continue;
            }
            assert_int_equal(off, chunk);
            break;
        }
        free(c);
        pos += chunk;
    }
    assert_int_equal(got, s->n_msgs);
    assert_int_equal(d.stream_offset, s->n);
    tf_tkfl_dec_done(&d);
    tf_tkfl_dec_done(&d);
}

static size_t one_byte(uint32_t *st) {
    (void)st;
    return 1;
}

static size_t everything(uint32_t *st) {
    (void)st;
    return SIZE_MAX;
}

static size_t random_split(uint32_t *st) {
    uint32_t r = lcg(st);
    /* Mostly small pieces (split headers), sometimes big ones (coalesced messages). */
    return (r & 3) ? r % 24 : r % 9000;
}

static void test_hdr(void **state) {
    (void)state;
    uint8_t b[TF_TKFL_HDR];
    tf_tkfl_hdr_encode(0x0105, 0x01020304, 0xa0b0c0d0, b);
    static const uint8_t want[16] = {'T', 'K', 'F', 'L', 1, 0, 0x05, 0x01,
                                     4, 3, 2, 1, 0xd0, 0xc0, 0xb0, 0xa0};
    assert_memory_equal(b, want, 16);
    tf_tkfl_hdr h;
    tf_decode_err err;
    assert_int_equal(tf_tkfl_hdr_decode(&h, b, 16, &err), 0);
    assert_int_equal(h.version, 1);
    assert_int_equal(h.type, 0x0105);
    assert_int_equal(h.length, 0x01020304);
    assert_int_equal(h.seq, 0xa0b0c0d0);
    assert_int_equal(tf_tkfl_hdr_decode(&h, b, 15, &err), TF_E_TRUNCATED);
    b[4] = 2;
    assert_int_equal(tf_tkfl_hdr_decode(&h, b, 16, &err), TF_E_VERSION);
    assert_int_equal(err.offset, 4);
    b[1] = 'k';
    assert_int_equal(tf_tkfl_hdr_decode(&h, b, 16, &err), TF_E_MAGIC);
    assert_int_equal(err.offset, 0);
}

static void test_stream_whole(void **state) {
    (void)state;
    stream s;
    make_stream(&s);
    feed_all(&s, everything, 0);
    free(s.b);
}

static void test_stream_one_byte_at_a_time(void **state) {
    (void)state;
    stream s;
    make_stream(&s);
    feed_all(&s, one_byte, 0);
    free(s.b);
}

static void test_stream_random_splits(void **state) {
    (void)state;
    stream s;
    make_stream(&s);
    for (uint32_t seed = 1; seed <= 50; seed++)
        feed_all(&s, random_split, seed);
    free(s.b);
}

/* Two messages in one buffer: the first call stops after the first and says so. */
static void test_stream_used(void **state) {
    (void)state;
    stream s;
    memset(&s, 0, sizeof(s));
    add_msg(&s, 13, 5, 1);
    add_msg(&s, 11, 0, 2);
    tf_tkfl_dec d;
    tf_tkfl_dec_init(&d, 100);
    size_t used = 0;
    tf_tkfl_msg m;
    tf_decode_err err;
    assert_int_equal(tf_tkfl_feed(&d, s.b, s.n, &used, &m, &err), 1);
    assert_int_equal(used, 21);
    assert_int_equal(m.hdr.seq, 1);
    assert_int_equal(tf_tkfl_feed(&d, s.b + used, s.n - used, &used, &m, &err), 1);
    assert_int_equal(used, 16);
    assert_int_equal(m.hdr.type, 11);
    assert_int_equal(m.hdr.length, 0);
    assert_non_null(m.payload);
    assert_int_equal(tf_tkfl_feed(&d, s.b, 0, &used, &m, &err), 0);
    assert_int_equal(used, 0);
    tf_tkfl_dec_done(&d);
    free(s.b);
}

/* An error is reported at its field's stream offset, and forever after. */
static void expect_stream_err(const stream *s, uint32_t max, int code, size_t offset,
                              size_t (*next)(uint32_t *)) {
    tf_tkfl_dec d;
    tf_tkfl_dec_init(&d, max);
    size_t pos = 0, msgs = 0;
    uint32_t st = 7;
    int rc = 0;
    tf_decode_err err = {0, 0};
    while (pos < s->n) {
        size_t chunk = next(&st);
        if (chunk > s->n - pos)
            chunk = s->n - pos;
        size_t off = 0;
        while (off < chunk || chunk == 0) {
            size_t used = 0;
            tf_tkfl_msg m;
            rc = tf_tkfl_feed(&d, s->b + pos + off, chunk - off, &used, &m, &err);
            if (rc < 0)
                goto failed;
            off += used;
            msgs += rc == 1;
            if (rc == 0)
                break;
        }
        pos += chunk;
    }
failed:
    assert_int_equal(rc, code);
    assert_int_equal(err.code, code);
    assert_int_equal(err.offset, offset);
    /* Sticky: more valid bytes change nothing. */
    uint8_t hdr[TF_TKFL_HDR];
    tf_tkfl_hdr_encode(13, 0, 0, hdr);
    size_t used = 99;
    tf_tkfl_msg m;
    tf_decode_err err2 = {0, 0};
    assert_int_equal(tf_tkfl_feed(&d, hdr, sizeof(hdr), &used, &m, &err2), code);
    assert_int_equal(err2.offset, offset);
    assert_int_equal(used, 99);
    assert_true(msgs < s->n_msgs);
    tf_tkfl_dec_done(&d);
}

static void test_stream_too_large(void **state) {
    (void)state;
    stream s;
    memset(&s, 0, sizeof(s));
    add_msg(&s, 13, 1000, 1); /* exactly the limit: accepted */
    add_msg(&s, 13, 1001, 2);
    expect_stream_err(&s, 1000, TF_E_TOO_LARGE, s.starts[1] + 8, everything);
    expect_stream_err(&s, 1000, TF_E_TOO_LARGE, s.starts[1] + 8, one_byte);
    expect_stream_err(&s, 1000, TF_E_TOO_LARGE, s.starts[1] + 8, random_split);
    free(s.b);
    /* The default limit is 1 MiB. */
    memset(&s, 0, sizeof(s));
    s.b = malloc(TF_TKFL_HDR);
    assert_non_null(s.b);
    tf_tkfl_hdr_encode(13, TF_TKFL_DEFAULT_MAX + 1, 0, s.b);
    s.n = TF_TKFL_HDR;
    s.n_msgs = 1;
    expect_stream_err(&s, 0, TF_E_TOO_LARGE, 8, everything);
    free(s.b);
}

static void test_stream_bad_magic_version(void **state) {
    (void)state;
    stream s;
    make_stream(&s);
    s.b[s.starts[3] + 2] = 'X';
    expect_stream_err(&s, 0, TF_E_MAGIC, s.starts[3], everything);
    expect_stream_err(&s, 0, TF_E_MAGIC, s.starts[3], one_byte);
    expect_stream_err(&s, 0, TF_E_MAGIC, s.starts[3], random_split);
    s.b[s.starts[3] + 2] = 'F';
    s.b[s.starts[6] + 5] = 1; /* version 0x0101 */
    expect_stream_err(&s, 0, TF_E_VERSION, s.starts[6] + 4, everything);
    expect_stream_err(&s, 0, TF_E_VERSION, s.starts[6] + 4, one_byte);
    expect_stream_err(&s, 0, TF_E_VERSION, s.starts[6] + 4, random_split);
    free(s.b);
}

/* Something that is not TKFL is refused at its first byte, without waiting for 16. */
static void test_stream_refuses_early(void **state) {
    (void)state;
    tf_tkfl_dec d;
    tf_tkfl_dec_init(&d, 0);
    size_t used = 0;
    tf_tkfl_msg m;
    tf_decode_err err;
    assert_int_equal(tf_tkfl_feed(&d, (const uint8_t *)"TK", 2, &used, &m, &err), 0);
    assert_int_equal(used, 2);
    assert_int_equal(tf_tkfl_feed(&d, (const uint8_t *)"G", 1, &used, &m, &err), TF_E_MAGIC);
    assert_int_equal(err.offset, 0);
    tf_tkfl_dec_done(&d);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_hdr),
        cmocka_unit_test(test_stream_whole),
        cmocka_unit_test(test_stream_one_byte_at_a_time),
        cmocka_unit_test(test_stream_random_splits),
        cmocka_unit_test(test_stream_used),
        cmocka_unit_test(test_stream_too_large),
        cmocka_unit_test(test_stream_bad_magic_version),
        cmocka_unit_test(test_stream_refuses_early),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
