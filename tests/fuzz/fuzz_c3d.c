/* Fuzz target for the C3D reader: any input either fails cleanly or gives a take that the
 * writer stores and the reader reads back with the same values and missing pattern. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static uint32_t bits(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof(u));
    return u;
}

static void compare(const tf_take *a, const tf_take *b) {
    if (a->n_frames != b->n_frames || a->n_markers != b->n_markers ||
        bits((float)a->rate_hz) != bits((float)b->rate_hz) || strcmp(a->units, b->units) != 0)
        abort();
    /* An empty take starting at frame 0 is written as frames 1..0, the only way the header
     * can say "no frames". */
    if (a->n_frames > 0 && a->first_frame != b->first_frame)
        abort();
    for (uint32_t f = 0; f < a->n_frames; f++)
        for (uint32_t m = 0; m < a->n_markers; m++) {
            const float *p = tf_take_at(a, f, m), *q = tf_take_at(b, f, m);
            bool ma = tf_take_missing(a, f, m), mb = tf_take_missing(b, f, m);
            if (ma != mb)
                abort();
            if (!ma && (bits(p[0]) != bits(q[0]) || bits(p[1]) != bits(q[1]) ||
                        bits(p[2]) != bits(q[2])))
                abort();
        }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    tf_take a, b;
    tf_parse_err err;
    int r = tf_c3d_read(&a, data, size, "fuzz", &err);
    if (r < 0) {
        if (err.code != r || err.line != 0 || err.offset > (long)size)
            abort();
        return 0;
    }
    tf_buf out;
    tf_buf_init(&out);
    /* The writer may refuse what it cannot store (a parameter section past 255 blocks);
     * what it stores must read back the same. */
    if (tf_c3d_write(&a, &out) == 0) {
        if (tf_c3d_read(&b, out.data, out.len, "fuzz", &err) != 0)
            abort();
        compare(&a, &b);
        tf_take_done(&b);
    }
    tf_buf_done(&out);
    tf_take_done(&a);
    return 0;
}
