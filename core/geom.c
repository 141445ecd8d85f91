/* Point-set fits (Horn's quaternion method), cubic splines and gap fill, Jacobi
 * eigen-decomposition and PCA. */
#include "tf_geom.h"

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"

/* ---- Point-set fits ---- */

void tf_xform_identity(tf_xform *x) {
    memset(x, 0, sizeof(*x));
    x->R[0] = x->R[4] = x->R[8] = 1.0;
    x->s = 1.0;
}

static int pair_ok(const double *src, const double *dst, const double *w, size_t k) {
    for (int c = 0; c < 3; c++)
        if (!isfinite(src[3 * k + c]) || !isfinite(dst[3 * k + c]))
            return 0;
    return !w || (isfinite(w[k]) && w[k] > 0.0);
}

/* R from the unit quaternion (q0 scalar, q1..q3 vector). */
static void quat_to_rot(const double *q, double *R) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    R[0] = 1 - 2 * (y * y + z * z);
    R[1] = 2 * (x * y - w * z);
    R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z);
    R[4] = 1 - 2 * (x * x + z * z);
    R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y);
    R[7] = 2 * (y * z + w * x);
    R[8] = 1 - 2 * (x * x + y * y);
}

static void apply1(const tf_xform *x, const double *p, double *o) {
    double a = p[0], b = p[1], c = p[2];
    for (int r = 0; r < 3; r++)
        o[r] = x->s * (x->R[3 * r] * a + x->R[3 * r + 1] * b + x->R[3 * r + 2] * c) + x->t[r];
}

int tf_fit_xform(const double *src, const double *dst, const double *w, size_t n,
                 tf_fit_kind kind, tf_xform *ret) {
    if (!src || !dst || !ret || kind < TF_FIT_TRANSLATION || kind > TF_FIT_SIMILARITY)
        return TF_E_ARG;
    double W = 0.0, cs[3] = {0, 0, 0}, cd[3] = {0, 0, 0};
    size_t used = 0;
    for (size_t k = 0; k < n; k++) {
        if (!pair_ok(src, dst, w, k))
            continue;
        double wk = w ? w[k] : 1.0;
        W += wk;
        for (int c = 0; c < 3; c++) {
            cs[c] += wk * src[3 * k + c];
            cd[c] += wk * dst[3 * k + c];
        }
        used++;
    }
    if (used < (kind == TF_FIT_TRANSLATION ? 1u : 3u) || !(W > 0.0))
        return TF_E_RANGE;
    for (int c = 0; c < 3; c++) {
        cs[c] /= W;
        cd[c] /= W;
    }
    tf_xform x;
    tf_xform_identity(&x);
    if (kind != TF_FIT_TRANSLATION) {
        /* Cross-covariance S[a][b] = sum w src'_a dst'_b of the centred points, and the
         * source spread for the scale. */
        double S[3][3] = {{0}}, ss = 0.0;
        for (size_t k = 0; k < n; k++) {
            if (!pair_ok(src, dst, w, k))
                continue;
            double wk = w ? w[k] : 1.0, p[3], q[3];
            for (int c = 0; c < 3; c++) {
                p[c] = src[3 * k + c] - cs[c];
                q[c] = dst[3 * k + c] - cd[c];
            }
            for (int a = 0; a < 3; a++)
                for (int b = 0; b < 3; b++)
                    S[a][b] += wk * p[a] * q[b];
            ss += wk * (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
        }
        if (!(ss > 0.0))
            return TF_E_RANGE; /* all source points coincide */
        /* Horn (1987): the rotation maximising sum w dst' . R src' is the unit quaternion
         * of the largest eigenvalue of this symmetric matrix, and that maximum is the
         * eigenvalue itself. A quaternion is always a proper rotation. */
        double sxx = S[0][0], sxy = S[0][1], sxz = S[0][2];
        double syx = S[1][0], syy = S[1][1], syz = S[1][2];
        double szx = S[2][0], szy = S[2][1], szz = S[2][2];
        double N[4][4] = {
            {sxx + syy + szz, syz - szy, szx - sxz, sxy - syx},
            {syz - szy, sxx - syy - szz, sxy + syx, szx + sxz},
            {szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy},
            {sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz},
        };
        double vals[4], vecs[16];
        int rc = tf_sym_eig(&N[0][0], 4, vals, vecs);
        if (rc < 0)
            return rc;
        double q[4], qn = 0.0;
        for (int c = 0; c < 4; c++)
            qn += vecs[c] * vecs[c];
        qn = sqrt(qn);
        for (int c = 0; c < 4; c++)
            q[c] = vecs[c] / qn;
        quat_to_rot(q, x.R);
        if (kind == TF_FIT_SIMILARITY) {
            x.s = vals[0] / ss;
            if (!(x.s > 0.0))
                return TF_E_RANGE; /* the destination points coincide */
        }
    }
    double rc3[3];
    x.t[0] = x.t[1] = x.t[2] = 0.0;
    apply1(&x, cs, rc3);
    for (int c = 0; c < 3; c++)
        x.t[c] = cd[c] - rc3[c];
    /* The residual measured directly, not from the eigenvalue, so it stays accurate when
     * the fit is nearly exact. */
    double e2 = 0.0;
    for (size_t k = 0; k < n; k++) {
        if (!pair_ok(src, dst, w, k))
            continue;
        double o[3], wk = w ? w[k] : 1.0;
        apply1(&x, src + 3 * k, o);
        for (int c = 0; c < 3; c++) {
            double t = o[c] - dst[3 * k + c];
            e2 += wk * t * t;
        }
    }
    x.rms = sqrt(e2 / W);
    x.n_used = used;
    *ret = x;
    return 0;
}

void tf_xform_apply(const tf_xform *x, const double *in, size_t n, double *out) {
    for (size_t k = 0; k < n; k++) {
        double o[3];
        apply1(x, in + 3 * k, o);
        memcpy(out + 3 * k, o, sizeof(o));
    }
}

int tf_xform_invert(const tf_xform *x, tf_xform *ret) {
    if (!x || !ret || !(x->s > 0.0))
        return TF_E_ARG;
    /* src = R^T (dst - t) / s. */
    tf_xform v = *x;
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            v.R[3 * r + c] = x->R[3 * c + r];
    v.s = 1.0 / x->s;
    for (int r = 0; r < 3; r++)
        v.t[r] =
            -v.s * (v.R[3 * r] * x->t[0] + v.R[3 * r + 1] * x->t[1] + v.R[3 * r + 2] * x->t[2]);
    *ret = v;
    return 0;
}

/* ---- Cubic splines ---- */

/* Solves the tridiagonal system sub[i] u[i-1] + dia[i] u[i] + sup[i] u[i+1] = rhs[i],
 * i < k, in place (Thomas; the systems here are diagonally dominant). The solution
 * replaces rhs; sup is overwritten. */
static void tridiag(const double *sub, const double *dia, double *sup, double *rhs, size_t k) {
    double piv = dia[0];
    sup[0] /= piv;
    rhs[0] /= piv;
    for (size_t i = 1; i < k; i++) {
        piv = dia[i] - sub[i] * sup[i - 1];
        if (i + 1 < k)
            sup[i] /= piv;
        rhs[i] = (rhs[i] - sub[i] * rhs[i - 1]) / piv;
    }
    for (size_t i = k - 1; i-- > 0;)
        rhs[i] -= sup[i] * rhs[i + 1];
}

int tf_spline_fit(const double *t, const double *y, size_t n, tf_spline_kind kind, double *m,
                  double *work) {
    if (!t || !y || !m || n == 0 || kind < TF_SPLINE_NATURAL || kind > TF_SPLINE_CATMULL_ROM)
        return TF_E_ARG;
    if (kind != TF_SPLINE_CATMULL_ROM && !work)
        return TF_E_ARG;
    for (size_t i = 0; i < n; i++)
        if (!isfinite(t[i]) || !isfinite(y[i]) || (i && !(t[i] > t[i - 1])))
            return TF_E_ARG;
    if (n == 1) {
        m[0] = 0.0;
        return 0;
    }
    if (kind == TF_SPLINE_CATMULL_ROM) {
        m[0] = (y[1] - y[0]) / (t[1] - t[0]);
        m[n - 1] = (y[n - 1] - y[n - 2]) / (t[n - 1] - t[n - 2]);
        for (size_t i = 1; i + 1 < n; i++)
            m[i] = (y[i + 1] - y[i - 1]) / (t[i + 1] - t[i - 1]);
        return 0;
    }
    if (n == 2) {
        m[0] = m[1] = 0.0;
        return 0;
    }
    if (kind == TF_SPLINE_NOT_A_KNOT && n == 3) {
        double d0 = (y[1] - y[0]) / (t[1] - t[0]), d1 = (y[2] - y[1]) / (t[2] - t[1]);
        m[0] = m[1] = m[2] = 2.0 * (d1 - d0) / (t[2] - t[0]);
        return 0;
    }
    /* Interior unknowns m[1..n-2], k of them; the right-hand side goes straight into
     * m + 1, the three diagonals into work. */
    size_t k = n - 2;
    double *sub = work, *dia = work + n, *sup = work + 2 * n, *rhs = m + 1;
    for (size_t i = 1; i + 1 < n; i++) {
        double h0 = t[i] - t[i - 1], h1 = t[i + 1] - t[i];
        sub[i - 1] = h0;
        dia[i - 1] = 2.0 * (h0 + h1);
        sup[i - 1] = h1;
        rhs[i - 1] = 6.0 * ((y[i + 1] - y[i]) / h1 - (y[i] - y[i - 1]) / h0);
    }
    if (kind == TF_SPLINE_NOT_A_KNOT) {
        /* m[0] and m[n-1] eliminated through the third-derivative conditions,
         * m0 = ((h0 + h1) m1 - h0 m2) / h1 and its mirror at the other end. */
        double h0 = t[1] - t[0], h1 = t[2] - t[1];
        dia[0] = (h0 + h1) * (h0 + 2.0 * h1) / h1;
        sup[0] = (h1 * h1 - h0 * h0) / h1;
        double A = t[n - 2] - t[n - 3], B = t[n - 1] - t[n - 2];
        dia[k - 1] = (A + B) * (B + 2.0 * A) / A;
        sub[k - 1] = (A * A - B * B) / A;
    }
    tridiag(sub, dia, sup, rhs, k);
    if (kind == TF_SPLINE_NOT_A_KNOT) {
        double h0 = t[1] - t[0], h1 = t[2] - t[1];
        double A = t[n - 2] - t[n - 3], B = t[n - 1] - t[n - 2];
        m[0] = ((h0 + h1) * m[1] - h0 * m[2]) / h1;
        m[n - 1] = ((A + B) * m[n - 2] - B * m[n - 3]) / A;
    } else {
        m[0] = m[n - 1] = 0.0;
    }
    return 0;
}

void tf_spline_eval(const double *t, const double *y, const double *m, size_t n,
                    tf_spline_kind kind, const double *x, size_t k, double *out) {
    for (size_t q = 0; q < k; q++) {
        double v = x[q];
        if (n == 1) {
            out[q] = y[0];
            continue;
        }
        /* The piece [t[i], t[i+1]] with t[i] <= v, clamped to the end pieces. */
        size_t lo = 0, hi = n - 1;
        while (hi - lo > 1) {
            size_t mid = lo + (hi - lo) / 2;
            if (t[mid] <= v)
                lo = mid;
            else
                hi = mid;
        }
        size_t i = lo;
        double h = t[i + 1] - t[i], B = (v - t[i]) / h, A = 1.0 - B;
        if (kind == TF_SPLINE_CATMULL_ROM) {
            double B2 = B * B, B3 = B2 * B;
            out[q] = (2 * B3 - 3 * B2 + 1) * y[i] + (B3 - 2 * B2 + B) * h * m[i] +
                     (-2 * B3 + 3 * B2) * y[i + 1] + (B3 - B2) * h * m[i + 1];
        } else {
            out[q] = A * y[i] + B * y[i + 1] +
                     ((A * A * A - A) * m[i] + (B * B * B - B) * m[i + 1]) * h * h / 6.0;
        }
    }
}

int tf_spline_fill(const double *in, double *out, size_t n, size_t stride, size_t side,
                   size_t max_gap, tf_spline_kind kind, double *work, size_t work_len,
                   size_t *ret_filled) {
    if (!in || !out || !stride || !side || side > SIZE_MAX / 16 || !work ||
        work_len < TF_SPLINE_FILL_WORK(side) || kind < TF_SPLINE_NATURAL ||
        kind > TF_SPLINE_CATMULL_ROM)
        return TF_E_ARG;
    for (size_t i = 0; i < n; i++)
        out[i * stride] = in[i * stride];
    size_t cap = 2 * side, filled = 0;
    double *tt = work, *yy = work + cap, *mm = work + 2 * cap, *wk = work + 3 * cap;
    size_t i = 0;
    while (i < n) {
        if (isfinite(in[i * stride])) {
            i++;
            continue;
        }
        size_t g0 = i;
        while (i < n && !isfinite(in[i * stride]))
            i++;
        size_t g1 = i - 1; /* the run is g0..g1 */
        if (g0 == 0 || i == n || (max_gap && g1 - g0 + 1 > max_gap))
            continue;
        /* Up to `side` finite samples each side: the left ones fill tt[side - nl ..
         * side - 1] backwards, the right ones tt[side ..], so together they are one
         * increasing run. */
        size_t nl = 0, nr = 0;
        for (size_t j = g0; j-- > 0 && nl < side;)
            if (isfinite(in[j * stride])) {
                tt[side - 1 - nl] = (double)j;
                yy[side - 1 - nl] = in[j * stride];
                nl++;
            }
        for (size_t j = g1 + 1; j < n && nr < side; j++)
            if (isfinite(in[j * stride])) {
                tt[side + nr] = (double)j;
                yy[side + nr] = in[j * stride];
                nr++;
            }
        double *t0 = tt + side - nl, *y0 = yy + side - nl;
        size_t np = nl + nr;
        int rc = tf_spline_fit(t0, y0, np, kind, mm, wk);
        if (rc < 0)
            return rc;
        for (size_t j = g0; j <= g1; j++) {
            double x = (double)j;
            tf_spline_eval(t0, y0, mm, np, kind, &x, 1, out + j * stride);
        }
        filled += g1 - g0 + 1;
    }
    if (ret_filled)
        *ret_filled = filled;
    return 0;
}

/* ---- Eigen-decomposition and PCA ---- */

int tf_sym_eig(double *a, size_t d, double *vals, double *vecs) {
    if (!a || !vals || !vecs || d == 0 || d > SIZE_MAX / d)
        return TF_E_ARG;
    double norm2 = 0.0;
    for (size_t i = 0; i < d * d; i++) {
        if (!isfinite(a[i]))
            return TF_E_ARG;
        norm2 += a[i] * a[i];
    }
    /* vecs accumulates V^T: row k is the k-th column of V. */
    memset(vecs, 0, d * d * sizeof(double));
    for (size_t i = 0; i < d; i++)
        vecs[i * d + i] = 1.0;
    int converged = d == 1;
    for (int sweep = 0; sweep < 100 && !converged; sweep++) {
        double off = 0.0;
        for (size_t p = 0; p < d; p++)
            for (size_t q = p + 1; q < d; q++)
                off += a[p * d + q] * a[p * d + q];
        if (off <= norm2 * DBL_EPSILON * DBL_EPSILON * 1e-4 || off == 0.0) {
            converged = 1;
            break;
        }
        for (size_t p = 0; p < d; p++) {
            for (size_t q = p + 1; q < d; q++) {
                double apq = a[p * d + q];
                if (apq == 0.0)
                    continue;
                double app = a[p * d + p], aqq = a[q * d + q];
                /* An entry below the diagonal's rounding is dropped rather than rotated. */
                if (sweep > 3 && fabs(app) + 100.0 * fabs(apq) == fabs(app) &&
                    fabs(aqq) + 100.0 * fabs(apq) == fabs(aqq)) {
                    a[p * d + q] = a[q * d + p] = 0.0;
                    continue;
                }
                /* The 2x2 symmetric Schur rotation (Golub & Van Loan 8.4.2), with the
                 * smaller angle for stability. */
                double tau = (aqq - app) / (2.0 * apq);
                double t = (tau >= 0 ? 1.0 : -1.0) / (fabs(tau) + sqrt(1.0 + tau * tau));
                double c = 1.0 / sqrt(1.0 + t * t), s = t * c;
                for (size_t k = 0; k < d; k++) {
                    if (k == p || k == q)
                        continue;
                    double akp = a[k * d + p], akq = a[k * d + q];
                    double np = c * akp - s * akq, nq = s * akp + c * akq;
                    a[k * d + p] = a[p * d + k] = np;
                    a[k * d + q] = a[q * d + k] = nq;
                }
                a[p * d + p] = app - t * apq;
                a[q * d + q] = aqq + t * apq;
                a[p * d + q] = a[q * d + p] = 0.0;
                double *vp = vecs + p * d, *vq = vecs + q * d;
                for (size_t k = 0; k < d; k++) {
                    double x = vp[k], z = vq[k];
                    vp[k] = c * x - s * z;
                    vq[k] = s * x + c * z;
                }
            }
        }
    }
    if (!converged) {
        double off = 0.0;
        for (size_t p = 0; p < d; p++)
            for (size_t q = p + 1; q < d; q++)
                off += a[p * d + q] * a[p * d + q];
        if (off > norm2 * DBL_EPSILON * DBL_EPSILON)
            return TF_E_RANGE;
    }
    for (size_t i = 0; i < d; i++)
        vals[i] = a[i * d + i];
    /* Decreasing order (selection sort, swapping whole rows), then the sign rule. */
    for (size_t i = 0; i < d; i++) {
        size_t best = i;
        for (size_t k = i + 1; k < d; k++)
            if (vals[k] > vals[best])
                best = k;
        if (best != i) {
            double tv = vals[i];
            vals[i] = vals[best];
            vals[best] = tv;
            for (size_t k = 0; k < d; k++) {
                double tx = vecs[i * d + k];
                vecs[i * d + k] = vecs[best * d + k];
                vecs[best * d + k] = tx;
            }
        }
        size_t big = 0;
        for (size_t k = 1; k < d; k++)
            if (fabs(vecs[i * d + k]) > fabs(vecs[i * d + big]))
                big = k;
        if (vecs[i * d + big] < 0)
            for (size_t k = 0; k < d; k++)
                vecs[i * d + k] = -vecs[i * d + k];
    }
    return 0;
}

static int row_ok(const double *r, size_t d) {
    for (size_t j = 0; j < d; j++)
        if (!isfinite(r[j]))
            return 0;
    return 1;
}

int tf_covariance(const double *x, size_t n, size_t d, double *mean, double *cov,
                  size_t *ret_rows) {
    if (!x || !mean || !cov || d == 0 || d > SIZE_MAX / d || n > SIZE_MAX / d)
        return TF_E_ARG;
    size_t rows = 0;
    memset(mean, 0, d * sizeof(double));
    for (size_t i = 0; i < n; i++) {
        const double *r = x + i * d;
        if (!row_ok(r, d))
            continue;
        for (size_t j = 0; j < d; j++)
            mean[j] += r[j];
        rows++;
    }
    if (rows < 2)
        return TF_E_RANGE;
    for (size_t j = 0; j < d; j++)
        mean[j] /= (double)rows;
    memset(cov, 0, d * d * sizeof(double));
    for (size_t i = 0; i < n; i++) {
        const double *r = x + i * d;
        if (!row_ok(r, d))
            continue;
        for (size_t p = 0; p < d; p++) {
            double u = r[p] - mean[p];
            double *cp = cov + p * d;
            for (size_t q = p; q < d; q++)
                cp[q] += u * (r[q] - mean[q]);
        }
    }
    double inv = 1.0 / (double)(rows - 1);
    for (size_t p = 0; p < d; p++)
        for (size_t q = p; q < d; q++) {
            cov[p * d + q] *= inv;
            cov[q * d + p] = cov[p * d + q];
        }
    if (ret_rows)
        *ret_rows = rows;
    return 0;
}

int tf_pca(const double *x, size_t n, size_t d, double *mean, double *vals, double *vecs,
           double *work, size_t *ret_rows) {
    if (!vals || !vecs || !work)
        return TF_E_ARG;
    size_t rows;
    int rc = tf_covariance(x, n, d, mean, work, &rows);
    if (rc < 0)
        return rc;
    rc = tf_sym_eig(work, d, vals, vecs);
    if (rc < 0)
        return rc;
    if (ret_rows)
        *ret_rows = rows;
    return 0;
}

int tf_pca_reconstruct(const double *mean, const double *vecs, size_t d, size_t k, double *x,
                       double *work) {
    if (!mean || !vecs || !x || (k && !work) || k > d)
        return TF_E_ARG;
    size_t seen = 0;
    for (size_t j = 0; j < d; j++)
        seen += isfinite(x[j]) ? 1 : 0;
    if (seen == d)
        return 0;
    if (seen < k)
        return TF_E_RANGE;
    /* Normal equations G c = r with G = V_o^T V_o over the finite entries o. */
    double *G = work, *r = work + k * k;
    memset(G, 0, k * k * sizeof(double));
    memset(r, 0, k * sizeof(double));
    for (size_t j = 0; j < d; j++) {
        if (!isfinite(x[j]))
            continue;
        double u = x[j] - mean[j];
        for (size_t p = 0; p < k; p++) {
            double vp = vecs[p * d + j];
            r[p] += vp * u;
            for (size_t q = 0; q <= p; q++)
                G[p * k + q] += vp * vecs[q * d + j];
        }
    }
    /* Cholesky G = L L^T in the lower triangle; a pivot lost in rounding means the
     * finite entries do not determine the coefficients. */
    for (size_t p = 0; p < k; p++) {
        double diag = G[p * k + p];
        for (size_t q = 0; q < p; q++)
            diag -= G[p * k + q] * G[p * k + q];
        if (!(diag > 1e-12))
            return TF_E_RANGE;
        double l = sqrt(diag);
        G[p * k + p] = l;
        for (size_t i = p + 1; i < k; i++) {
            double v = G[i * k + p];
            for (size_t q = 0; q < p; q++)
                v -= G[i * k + q] * G[p * k + q];
            G[i * k + p] = v / l;
        }
    }
    for (size_t p = 0; p < k; p++) {
        double v = r[p];
        for (size_t q = 0; q < p; q++)
            v -= G[p * k + q] * r[q];
        r[p] = v / G[p * k + p];
    }
    for (size_t p = k; p-- > 0;) {
        double v = r[p];
        for (size_t q = p + 1; q < k; q++)
            v -= G[q * k + p] * r[q];
        r[p] = v / G[p * k + p];
    }
    for (size_t j = 0; j < d; j++) {
        if (isfinite(x[j]))
            continue;
        double v = mean[j];
        for (size_t p = 0; p < k; p++)
            v += vecs[p * d + j] * r[p];
        x[j] = v;
    }
    return 0;
}
