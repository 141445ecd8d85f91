/* Geometry building blocks for the fill: rigid and similarity fits between point sets
 * (Horn's quaternion method, so never a reflection), cubic splines for short gaps, and the
 * symmetric eigen-decomposition and PCA for the PCA gap fill. Plain C11 on doubles; no
 * I/O, no globals; caller-owned buffers. Points are x, y, z triples, row-major. */
#ifndef TF_GEOM_H
#define TF_GEOM_H

#include <stddef.h>

/* ---- Point-set fits ---- */

/* dst ~ s R src + t. R is row-major (R[3*r + c]), a proper rotation (det +1). */
typedef struct tf_xform {
    double R[9];
    double t[3];
    double s;
    double rms;    /* sqrt(sum w |s R src + t - dst|^2 / sum w) over the pairs used */
    size_t n_used; /* pairs used (finite, positive weight) */
} tf_xform;

typedef enum tf_fit_kind {
    TF_FIT_TRANSLATION = 0, /* R = I, s = 1: centroid difference */
    TF_FIT_RIGID = 1,       /* Kabsch: R and t, s = 1 */
    TF_FIT_SIMILARITY = 2,  /* Umeyama: R, t and a uniform scale s > 0 */
} tf_fit_kind;

void tf_xform_identity(tf_xform *x);

/* Least-squares fit of the n point pairs src[k] -> dst[k] with optional weights w (NULL:
 * all 1). Pairs with a non-finite coordinate or a weight <= 0 (or NaN) are skipped, so
 * markers missing on either side simply drop out. The rotation is the unit quaternion of
 * largest eigenvalue of Horn's 4x4 matrix, which can only be a proper rotation: when the
 * best orthogonal map would be a reflection (mirrored or nearly planar data), the result
 * is the best rotation instead (the reflection guard). A pure translation needs 1 pair,
 * the others 3; TF_E_RANGE when fewer remain or the source points all coincide,
 * TF_E_ARG for NULL or a bad kind. Collinear points leave the roll about their line
 * undetermined; the fit is still a least-squares minimiser. ret is written on success. */
int tf_fit_xform(const double *src, const double *dst, const double *w, size_t n,
                 tf_fit_kind kind, tf_xform *ret);

/* out[k] = s R in[k] + t for n points; in == out is allowed. */
void tf_xform_apply(const tf_xform *x, const double *in, size_t n, double *out);
/* The inverse map (rms and n_used copied). TF_E_ARG when s is not > 0. */
int tf_xform_invert(const tf_xform *x, tf_xform *ret);

/* ---- Cubic splines ---- */

typedef enum tf_spline_kind {
    TF_SPLINE_NATURAL = 0,     /* second derivative 0 at both ends */
    TF_SPLINE_NOT_A_KNOT = 1,  /* third derivative continuous at t[1] and t[n-2]:
                                  reproduces any cubic exactly */
    TF_SPLINE_CATMULL_ROM = 2, /* Hermite, local: slope at t[i] from t[i-1] and t[i+1]
                                  (one-sided at the ends), C1 only */
} tf_spline_kind;

/* Per-knot coefficients for the spline through (t[i], y[i]), i < n, t strictly
 * increasing and finite (TF_E_ARG otherwise): m[i] is the second derivative (natural,
 * not-a-knot) or the slope (Catmull-Rom). work holds 3 n doubles (unused for
 * Catmull-Rom, may be NULL then). n = 1 gives a constant, n = 2 a line, n = 3 with not-a-knot
 * the parabola through the three points. m is unspecified on failure. */
int tf_spline_fit(const double *t, const double *y, size_t n, tf_spline_kind kind, double *m,
                  double *work);
/* Evaluates at x[0..k-1] into out (x and out may be the same array). Outside [t[0],
 * t[n-1]] the end piece's cubic is continued. */
void tf_spline_eval(const double *t, const double *y, const double *m, size_t n,
                    tf_spline_kind kind, const double *x, size_t k, double *out);

/* Short-gap fill: out is in with every interior NaN run (a finite sample on each side)
 * of length <= max_gap (0 = any length) replaced by the spline through up to `side`
 * finite samples on each side of the run, taken from in only (never from another filled
 * run), with the frame index as t. Samples are in[i * stride], n of them; out has the
 * same layout and must not overlap in. work holds TF_SPLINE_FILL_WORK(side) doubles.
 * Leading and trailing NaN runs stay NaN. ret_filled (may be NULL) gets the samples
 * filled. */
#define TF_SPLINE_FILL_WORK(side) (12 * (size_t)(side))
int tf_spline_fill(const double *in, double *out, size_t n, size_t stride, size_t side,
                   size_t max_gap, tf_spline_kind kind, double *work, size_t work_len,
                   size_t *ret_filled);

/* ---- Eigen-decomposition and PCA ---- */

/* Eigen-decomposition of the symmetric d x d matrix a (row-major; destroyed) by cyclic
 * Jacobi rotations. vals gets the eigenvalues in decreasing order; eigenvector k (unit,
 * its largest-magnitude component made positive so results are reproducible) is row k of
 * vecs: vecs[k*d .. k*d + d-1]. TF_E_RANGE if it has not converged after 100 sweeps
 * (not seen in practice), TF_E_ARG for NULL or a non-finite entry. */
int tf_sym_eig(double *a, size_t d, double *vals, double *vecs);

/* Mean and mean-centred covariance (divisor rows-1) of the n x d matrix x (row-major),
 * over the rows whose d entries are all finite. cov is d x d. TF_E_RANGE with fewer than
 * 2 such rows. ret_rows (may be NULL) gets the rows used. */
int tf_covariance(const double *x, size_t n, size_t d, double *mean, double *cov,
                  size_t *ret_rows);

/* tf_covariance, then tf_sym_eig on it: mean (d), vals (d, decreasing: the variance along
 * each component), vecs (d x d, the components as rows), work (d x d scratch). */
int tf_pca(const double *x, size_t n, size_t d, double *mean, double *vals, double *vecs,
           double *work, size_t *ret_rows);

/* Fills the non-finite entries of one frame x (d values) from its finite ones and the
 * first k principal components (rows 0..k-1 of vecs, about mean): the coefficients c
 * minimise sum over finite j of (x_j - mean_j - sum_l vecs[l][j] c_l)^2, then each
 * missing x_j = mean_j + sum_l vecs[l][j] c_l (after Gloersen & Federolf 2016). work holds
 * k (k + 1) doubles. TF_E_RANGE when fewer than k entries are finite or the system is
 * singular; x is untouched on failure. */
int tf_pca_reconstruct(const double *mean, const double *vecs, size_t d, size_t k, double *x,
                       double *work);

#endif
