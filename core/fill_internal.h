/* Pieces the fill methods share with each other but not with callers of tf_fill.h. */
#ifndef TF_FILL_INTERNAL_H
#define TF_FILL_INTERNAL_H

#include <stddef.h>
#include <stdint.h>

#include "tf_fill.h"

/* The function behind a method (NULL for an unknown one). */
tf_fill_fn tf_fill_method_fn(tf_fill_method m);

/* The solo take's time warp, kept apart from the fill so `auto` computes it once and reuses
 * it for its proxy spans and for the final fill (fill_solo.c). exclude[i] != 0 keeps A
 * marker i out of the references (NULL: none excluded). */
typedef struct tf_solo_warp tf_solo_warp;
int tf_solo_warp_new(const tf_fill_job *job, const uint8_t *exclude, tf_solo_warp **ret,
                     char *why, size_t why_len);
int tf_solo_fill_warped(const tf_fill_job *job, const tf_solo_warp *w, double *out,
                        tf_fill_report *rep);
void tf_solo_warp_free(tf_solo_warp *w);

#endif
