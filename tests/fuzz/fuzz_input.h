/* Input decoding shared by the fuzz targets that drive a module with a byte-coded script. */
#ifndef TF_FUZZ_INPUT_H
#define TF_FUZZ_INPUT_H

#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

/* abort() on a violated invariant, so that libFuzzer (and the replay test) sees a crash;
 * unlike assert() it stays in release builds. */
#define CHECK(cond)      \
    do {                 \
        if (!(cond))     \
            abort();     \
    } while (0)

/* The fuzz input not read yet. */
typedef struct input {
    const uint8_t *p;
    size_t left;
} input;

/* The next input byte, or 0 once the input is used up, so that any input, however short,
 * decodes to a script. */
static inline uint8_t next_byte(input *in) {
    if (in->left == 0)
        return 0;
    in->left--;
    return *in->p++;
}

#endif
