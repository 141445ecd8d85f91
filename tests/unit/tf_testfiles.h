/* Test inputs from files, shared by the unit tests: include after cmocka.h. */
#ifndef TF_TESTFILES_H
#define TF_TESTFILES_H

#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include "tf_take.h"

typedef struct blob {
    uint8_t *data;
    size_t len;
} blob;

/* Reads path into an exactly sized heap block (so ASan sees any read past the end); false
 * (and an empty blob) when the file is absent. */
static inline bool load_path(const char *path, blob *ret) {
    ret->data = NULL;
    ret->len = 0;
    FILE *f = fopen(path, "rb");
    if (!f)
        return false;
    assert_int_equal(fseek(f, 0, SEEK_END), 0);
    long n = ftell(f);
    assert_true(n >= 0);
    assert_int_equal(fseek(f, 0, SEEK_SET), 0);
    ret->data = malloc(n ? (size_t)n : 1);
    assert_non_null(ret->data);
    ret->len = fread(ret->data, 1, (size_t)n, f);
    assert_int_equal(ret->len, (size_t)n);
    fclose(f);
    return true;
}

/* $env/name into path; false when the variable is not set. */
static inline bool env_path(const char *env, const char *name, char *path, size_t cap) {
    const char *dir = getenv(env);
    if (!dir)
        return false;
    snprintf(path, cap, "%s/%s", dir, name);
    return true;
}

/* $env/name into *ret; false when the variable or the file is absent. */
static inline bool load(const char *env, const char *name, blob *ret) {
    char path[4096];
    return env_path(env, name, path, sizeof(path)) && load_path(path, ret);
}

/* $env/name read as a take (it must read); false when the variable or the file is absent. */
static inline bool load_take(const char *env, const char *name, tf_take *ret) {
    char path[4096];
    blob b;
    if (!env_path(env, name, path, sizeof(path)) || !load_path(path, &b))
        return false;
    tf_parse_err err;
    tf_take_init(ret);
    int r = tf_take_read(ret, b.data, b.len, path, &err);
    free(b.data);
    assert_int_equal(r, 0);
    return true;
}

/* $env/name as a frames x (3 x markers) matrix of doubles, NaN where a marker is missing
 * (malloc'd into *ret); false when the variable or the file is absent. */
static inline bool load_take_values(const char *env, const char *name, double **ret,
                                    size_t *ret_frames, size_t *ret_cols) {
    tf_take t;
    if (!load_take(env, name, &t))
        return false;
    size_t n = (size_t)t.n_frames * t.n_markers * 3;
    double *v = malloc(n ? n * sizeof(*v) : 1);
    assert_non_null(v);
    for (size_t i = 0; i < n; i++)
        v[i] = t.xyz[i];
    *ret = v;
    *ret_frames = t.n_frames;
    *ret_cols = (size_t)t.n_markers * 3;
    tf_take_done(&t);
    return true;
}

#endif
