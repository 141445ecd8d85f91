/* A growable byte buffer for writers (TRC and C3D output, encoded frames). */
#ifndef TF_BUF_H
#define TF_BUF_H

#include <stddef.h>
#include <stdint.h>

typedef struct tf_buf {
    uint8_t *data;
    size_t len, cap;
} tf_buf;

void tf_buf_init(tf_buf *b);
void tf_buf_done(tf_buf *b);
int tf_buf_reserve(tf_buf *b, size_t extra);
int tf_buf_append(tf_buf *b, const void *p, size_t n);
/* printf into the buffer; returns 0 or TF_E_NOMEM. */
int tf_buf_printf(tf_buf *b, const char *fmt, ...) __attribute__((format(printf, 2, 3)));

#endif
