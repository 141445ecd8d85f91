/* A take in memory: frames x markers x 3 float32 coordinates, NaN = missing, with the
 * markers grouped into bodies. Readers and writers for TRC and C3D work on memory buffers
 * so tests and fuzzers need no files. */
#ifndef TF_TAKE_H
#define TF_TAKE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "tf_buf.h"

typedef struct tf_take_body {
    char *name;
    uint32_t first;  /* index of the body's first marker in the take */
    uint32_t count;  /* its markers are first .. first + count - 1 */
} tf_take_body;

typedef struct tf_take {
    double rate_hz;
    uint32_t n_frames;
    int32_t first_frame;  /* frame number of row 0 (TRC Frame#, C3D first_frame) */
    char units[8];        /* "mm", "m", ... as the file says */
    uint32_t n_bodies;
    tf_take_body *bodies;
    uint32_t n_markers;
    char **names;         /* marker names without the body prefix */
    float *xyz;           /* [frame][marker][3]; NaN = missing */
} tf_take;

/* Where a reader failed: code, and line (TRC, 1-based) or byte offset (C3D), and a sentence. */
typedef struct tf_parse_err {
    int code;
    long line;      /* 0 when not a line-oriented format */
    long offset;    /* byte offset, -1 when unknown */
    char msg[200];
} tf_parse_err;

void tf_take_init(tf_take *t);
void tf_take_done(tf_take *t);
/* Allocates names (NULL entries) and xyz (all NaN); sets no bodies. */
int tf_take_alloc(tf_take *t, uint32_t n_frames, uint32_t n_markers);
/* Sets t->bodies from "Body:Marker" labels (prefix stripped from names) or, when no label
 * has a prefix, one body named `stem`. Labels must already be in t->names; markers are
 * reordered so each body's markers are contiguous. */
int tf_take_group_bodies(tf_take *t, const char *stem);
/* The body prefixes a writer puts before marker names ("Body:Marker") so that the file reads
 * back with the same markers in each body: *ret stays NULL when none is needed (at most one
 * body and no marker name that reads as prefixed); otherwise one label per body, distinct,
 * non-empty, without ':', tabs or line breaks, at most TF_BODY_LABEL_MAX bytes plus a "_N"
 * suffix. Free with tf_take_free_labels(labels, t->n_bodies). */
enum { TF_BODY_LABEL_MAX = 64 };
int tf_take_body_labels(const tf_take *t, char ***ret);
void tf_take_free_labels(char **labels, uint32_t n);
int tf_take_copy(tf_take *dst, const tf_take *src);

static inline float *tf_take_at(const tf_take *t, uint32_t frame, uint32_t marker) {
    return t->xyz + ((size_t)frame * t->n_markers + marker) * 3;
}
static inline bool tf_take_missing(const tf_take *t, uint32_t frame, uint32_t marker) {
    return tf_take_at(t, frame, marker)[0] != tf_take_at(t, frame, marker)[0];
}
/* Millimetres per unit of a take ("m" 1000, "cm" 10, anything else 1: mm). */
double tf_units_to_mm(const char *units);

/* Marker index by name, either "Marker" or "Body:Marker"; -1 when absent. */
long tf_take_find(const tf_take *t, const char *name);
/* The body a marker belongs to. */
uint32_t tf_take_body_of(const tf_take *t, uint32_t marker);

/* Per-marker gap figures: missing samples; interior gaps = missing runs with a visible
 * sample on each side. */
typedef struct tf_gap_stats {
    uint32_t missing;
    uint32_t gaps;
    uint32_t gap_samples;
    uint32_t longest;
} tf_gap_stats;
void tf_take_gap_stats(const tf_take *t, uint32_t marker, tf_gap_stats *ret);

/* Keeps frames [from, to) and every `every`-th of them. */
int tf_take_cut(tf_take *t, uint32_t from, uint32_t to, uint32_t every);

/* ---- TRC (text, tab separated) ---- */
int tf_trc_read(tf_take *ret, const uint8_t *buf, size_t len, const char *stem,
                tf_parse_err *err);
/* Writes a TRC whose values read back as the same float32 bit for bit. */
int tf_trc_write(const tf_take *t, const char *file_name, tf_buf *out);

/* ---- C3D (binary) ---- */
int tf_c3d_read(tf_take *ret, const uint8_t *buf, size_t len, const char *stem,
                tf_parse_err *err);
/* Intel, float storage, residual -1 for missing, labels "Body:Marker" when the take has
 * more than one body. */
int tf_c3d_write(const tf_take *t, tf_buf *out);

/* Picks the reader by extension (.trc / .c3d, any case). */
int tf_take_read(tf_take *ret, const uint8_t *buf, size_t len, const char *path,
                 tf_parse_err *err);

#endif
