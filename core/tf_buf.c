/* Growable byte buffer. */
#include "tf_buf.h"

#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"

void tf_buf_init(tf_buf *b) { memset(b, 0, sizeof(*b)); }

void tf_buf_done(tf_buf *b) {
    if (!b)
        return;
    free(b->data);
    memset(b, 0, sizeof(*b));
}

int tf_buf_reserve(tf_buf *b, size_t extra) {
    if (extra > SIZE_MAX / 2 - b->len)
        return TF_E_NOMEM;
    size_t need = b->len + extra;
    if (need <= b->cap)
        return 0;
    size_t cap = b->cap ? b->cap : 256;
    while (cap < need)
        cap *= 2;
    uint8_t *p = realloc(b->data, cap);
    if (!p)
        return TF_E_NOMEM;
    b->data = p;
    b->cap = cap;
    return 0;
}

int tf_buf_append(tf_buf *b, const void *p, size_t n) {
    int r = tf_buf_reserve(b, n);
    if (r < 0)
        return r;
    if (n)
        memcpy(b->data + b->len, p, n);
    b->len += n;
    return 0;
}

int tf_buf_printf(tf_buf *b, const char *fmt, ...) {
    va_list ap;
    for (size_t want = 128;;) {
        int r = tf_buf_reserve(b, want);
        if (r < 0)
            return r;
        va_start(ap, fmt);
        int n = vsnprintf((char *)b->data + b->len, b->cap - b->len, fmt, ap);
        va_end(ap);
        if (n < 0)
            return TF_E_ARG;
        if ((size_t)n < b->cap - b->len) {
            b->len += (size_t)n;
            return 0;
        }
        want = (size_t)n + 1;
    }
}
