/* Fuzz target for the TRC reader: whatever reads must write, and read back bit for bit. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static bool same_bits(float a, float b) {
    if (isnan(a) || isnan(b))
        return isnan(a) && isnan(b);
    return memcmp(&a, &b, sizeof(a)) == 0;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    tf_take t;
    tf_parse_err err;
    tf_take_init(&t);
    int r = tf_trc_read(&t, data, size, "fuzz", &err);
    if (r < 0) {
        /* A failure names its line and says something. */
        if (err.code != r || err.msg[0] == '\0' || (r != TF_E_NOMEM && err.line < 1))
            abort();
        return 0;
    }
    tf_buf out;
    tf_buf_init(&out);
    r = tf_trc_write(&t, "fuzz.trc", &out);
    if (r == TF_E_NOMEM) {
        tf_buf_done(&out);
        tf_take_done(&t);
        return 0;
    }
    if (r < 0)
        abort(); /* a take the reader made must be writable */
    tf_take u;
    tf_take_init(&u);
    r = tf_trc_read(&u, out.data, out.len, "fuzz", &err);
    if (r == TF_E_NOMEM) {
        tf_buf_done(&out);
        tf_take_done(&t);
        return 0;
    }
    if (r < 0 || u.n_frames != t.n_frames || u.n_markers != t.n_markers ||
        u.first_frame != t.first_frame || u.rate_hz != t.rate_hz)
        abort();
    size_t n = (size_t)t.n_frames * t.n_markers * 3;
    for (size_t i = 0; i < n; i++)
        if (!same_bits(t.xyz[i], u.xyz[i]))
            abort();
    tf_take_done(&u);
    tf_buf_done(&out);
    tf_take_done(&t);
    return 0;
}
