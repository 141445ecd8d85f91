/* Fuzz target for the FRAME_OF_DATA, BODYDEFS and PATCH decoders: every input goes through
 * all three, and whatever decodes must re-encode and decode again to the same content. */
#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_sdk2.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static bool bits_eq(const void *a, const void *b, size_t n) {
    return n == 0 || memcmp(a, b, n) == 0;
}

static bool missing(const float *m) {
    return isnan(m[0]) || isnan(m[1]) || isnan(m[2]);
}

static bool markers_eq(const float *a, const float *b, size_t n) {
    for (size_t i = 0; i < n; i++) {
        bool ma = missing(a + 3 * i), mb = missing(b + 3 * i);
        if (ma != mb || (!ma && !bits_eq(a + 3 * i, b + 3 * i, 12)))
            return false;
        /* A decoded missing marker is NaN in all three coordinates. */
        if (mb && !(isnan(b[3 * i]) && isnan(b[3 * i + 1]) && isnan(b[3 * i + 2])))
            return false;
    }
    return true;
}

/* a was decoded from the input, b from a's encoding. The encoder always writes the trailer
 * and writes an unknown delay as 0, so only the delay is compared through that rule. */
static bool frames_eq(const tf_frame *a, const tf_frame *b) {
    if (a->iframe != b->iframe || a->n_bodies != b->n_bodies || a->tags != b->tags)
        return false;
    for (uint32_t i = 0; i < a->n_bodies; i++) {
        const tf_body_frame *x = &a->bodies[i], *y = &b->bodies[i];
        if (strcmp(x->name, y->name) != 0 || x->n_markers != y->n_markers ||
            x->n_segments != y->n_segments || x->n_dofs != y->n_dofs)
            return false;
        if (!markers_eq(x->xyz, y->xyz, x->n_markers) ||
            !bits_eq(x->segments, y->segments, 56 * (size_t)x->n_segments) ||
            !bits_eq(x->dofs, y->dofs, 8 * (size_t)x->n_dofs))
            return false;
        if ((a->tags & TF_HAS_FLAGS) && !bits_eq(x->flags, y->flags, x->n_markers))
            return false;
        if ((a->tags & TF_HAS_ZOOMFOCUS) && (x->zoom != y->zoom || x->focus != y->focus))
            return false;
    }
    if (a->n_unident != b->n_unident ||
        !bits_eq(a->unident, b->unident, 12 * (size_t)a->n_unident))
        return false;
    if (a->n_channels != b->n_channels || a->n_samples != b->n_samples ||
        !bits_eq(a->analog, b->analog, 2 * (size_t)a->n_channels * (size_t)a->n_samples))
        return false;
    if (a->n_plates != b->n_plates || a->n_force_samples != b->n_force_samples ||
        !bits_eq(a->forces, b->forces, 28 * (size_t)a->n_plates * (size_t)a->n_force_samples))
        return false;
    if (!b->has_trailer || a->reserved != b->reserved)
        return false;
    float want = a->has_trailer && !isnan(a->delay) ? a->delay : 0.0f;
    if (!bits_eq(&want, &b->delay, 4))
        return false;
    if ((a->tags & TF_HAS_ENCODER) &&
        (a->enc_counters != b->enc_counters || a->enc_samples != b->enc_samples ||
         !bits_eq(a->encoder, b->encoder, 8 * (size_t)a->enc_counters * (size_t)a->enc_samples)))
        return false;
    if ((a->tags & TF_HAS_RECORDING) &&
        (a->rec_recording != b->rec_recording || a->rec_first != b->rec_first ||
         a->rec_last != b->rec_last || strcmp(a->rec_filename, b->rec_filename) != 0))
        return false;
    if ((a->tags & TF_HAS_TIMECODE) && memcmp(a->timecode, b->timecode, sizeof(a->timecode)))
        return false;
    if ((a->tags & TF_HAS_HOST_TS) && (a->recv_ns != b->recv_ns || a->sent_ns != b->sent_ns))
        return false;
    if ((a->tags & TF_HAS_SOURCE) &&
        (a->generation != b->generation || a->upstream_iframe != b->upstream_iframe))
        return false;
    return true;
}

/* Frames live across inputs, as in a real stream, so buffer reuse is fuzzed too. */
static tf_frame f1, f2;
static bool frames_ready;

static void fuzz_frame(const uint8_t *data, size_t size) {
    if (!frames_ready) {
        tf_frame_init(&f1);
        tf_frame_init(&f2);
        frames_ready = true;
    }
    tf_decode_err err;
    int rc = tf_frame_decode(&f1, data, size, &err);
    if (rc < 0) {
        if (err.code != rc || err.offset > size)
            abort();
        return;
    }
    long n = tf_frame_size(&f1);
    if (n < 0)
        abort();
    uint8_t *buf = malloc((size_t)n), *buf2 = malloc((size_t)n);
    if (!buf || !buf2)
        abort();
    if (tf_frame_encode(&f1, buf, (size_t)n) != n)
        abort();
    if (tf_frame_decode(&f2, buf, (size_t)n, &err) != 0 || !frames_eq(&f1, &f2))
        abort();
    /* Encoding is a fixed point after one round. */
    if (tf_frame_encode(&f2, buf2, (size_t)n) != n || memcmp(buf, buf2, (size_t)n) != 0)
        abort();
    free(buf);
    free(buf2);
}

static void fuzz_defs(const uint8_t *data, size_t size) {
    tf_defs d1, d2, d3;
    tf_defs_init(&d1);
    tf_defs_init(&d2);
    tf_defs_init(&d3);
    tf_decode_err err;
    int rc = tf_defs_decode(&d1, data, size, &err);
    if (rc < 0) {
        if (err.code != rc || err.offset > size || d1.pool || d1.arrays)
            abort();
        return;
    }
    long n = tf_defs_size(&d1);
    if (n < 0)
        abort();
    uint8_t *buf = malloc((size_t)n);
    if (!buf)
        abort();
    if (tf_defs_encode(&d1, buf, (size_t)n) != n)
        abort();
    if (tf_defs_decode(&d2, buf, (size_t)n, &err) != 0 || !tf_defs_equal(&d1, &d2))
        abort();
    if (tf_defs_copy(&d3, &d1) != 0 || !tf_defs_equal(&d3, &d2))
        abort();
    /* A frame shaped to the definitions encodes. */
    if (tf_frame_shape(&f2, &d1) != 0 || tf_frame_size(&f2) < 0)
        abort();
    free(buf);
    tf_defs_done(&d1);
    tf_defs_done(&d2);
    tf_defs_done(&d3);
}

static void fuzz_patch(const uint8_t *data, size_t size) {
    tf_patch p1, p2;
    tf_patch_init(&p1);
    tf_patch_init(&p2);
    tf_decode_err err;
    int rc = tf_patch_decode(&p1, data, size, &err);
    if (rc < 0) {
        if (err.code != rc || err.offset > size)
            abort();
        tf_patch_done(&p1);
        return;
    }
    long n = tf_patch_size(&p1);
    if (n < 0 || (size_t)n != size)
        abort();
    uint8_t *buf = malloc((size_t)n);
    if (!buf || tf_patch_encode(&p1, buf, (size_t)n) != n)
        abort();
    if (tf_patch_decode(&p2, buf, (size_t)n, &err) != 0)
        abort();
    if (p1.body != p2.body || p1.marker != p2.marker || p1.first_iframe != p2.first_iframe ||
        p1.count != p2.count || !markers_eq(p1.xyz, p2.xyz, (size_t)p1.count) ||
        !bits_eq(p1.flags, p2.flags, (size_t)p1.count))
        abort();
    free(buf);
    tf_patch_done(&p1);
    tf_patch_done(&p2);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    /* An exact-size copy, so any read past the end is caught even without ASan's help on
     * the caller's buffer. */
    uint8_t *copy = malloc(size ? size : 1);
    if (!copy)
        return 0;
    if (size)
        memcpy(copy, data, size);
    fuzz_frame(copy, size);
    fuzz_defs(copy, size);
    fuzz_patch(copy, size);
    free(copy);
    return 0;
}
