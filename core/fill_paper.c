/* The paper's fill (method.md steps 1-8): reference marker by correlation, proportional B
 * window, translation, Gaussian sigma sweep with DTW on the reference marker, extrema
 * anchors per axis, and a linear time warp of the solo take's marker into the gap. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_dtw.h"
#include "tf_error.h"
#include "tf_fill.h"
#include "tf_signal.h"

/* Choices this file makes where method.md leaves room:
 *
 * - Step 1: the correlation is computed over the B window t0'..t3' (rows where both m and
 *   the candidate are visible), falling back to all of B when r is undefined there.
 *   Candidates are the markers of m's body mapped in B, visible in A over t0..t3 and in B
 *   over t0'..t3'. Ties go to the lower marker index.
 * - Step 2: t0' and t3' are rounded to the nearest B row; the proportional tier warps with
 *   the unrounded t * te'/te.
 * - Step 3: T = mean over t in t0..t3 of A_n(t) - B_n(t te'/te) (B interpolated linearly),
 *   applied to B before smoothing, DTW and the fill; the residual is the RMS 3-D distance
 *   left after it.
 * - Steps 4-5: each series keeps the sigma it was last smoothed with, always from the raw
 *   series (never smoothing a smoothed one). At sweep step k, sigma_k = sigma0 + k d_sigma;
 *   when the previous step's counts were equal both series are smoothed at sigma_k,
 *   otherwise only the one that had more extrema. d_sigma defaults to A's window length /
 *   100, at least 1. The sweep stops after a step where both counts are <= 1, or before a
 *   sigma_k above sigma_max.
 * - Step 6: an A extremum corresponds when a B extremum of the same kind lies within +-tol
 *   columns of the path cells of rows ia-tol..ia+tol (for tol = 0: the path holds the cell
 *   (ia, jb)); of several, the one nearest to row ia's cells, then the lower index. The rate
 *   is A's corresponding extrema / A's extrema x 100. Steps are recorded only where the
 *   counts are equal (and non-zero); at sigma0 the DTW always runs so corr_rate_axis[] is
 *   defined even when the counts differ (A's count as the denominator).
 * - Step 7: the anchor pair is chosen over every recorded (axis, sigma) step, by smallest
 *   Delta_t (or normalised cost); ties keep the first (lower axis, then lower sigma). The
 *   path tier takes A's smoothed extrema nearest before t1 and after t2 from any step that
 *   ran the DTW, mapped through the path (the mean B column of the row's cells).
 * - Step 8: B_m is interpolated linearly between the two B rows around t' (t' clamped to
 *   the take); a missing one fails with TF_E_NOTFOUND rather than guessing.
 * - rep->t0/t3 and b_t0/b_t3 hold the anchors that define the warp (A and B rows); for the
 *   proportional tier axis is -1 and sigma and corr_rate are NaN.
 *
 * Speed. The naive form (p->paper_naive) smooths both series from the raw ones with the
 * direct sum at every step and runs the full DTW (tf_dtw, whole matrix) at every step and
 * axis, using its result only where the rules above need it. The fast form smooths only the
 * series whose sigma changed (tf_smooth: FFT for wide kernels), runs the DTW only where it
 * is needed, and computes it with fast_dtw() below, which returns the same path and cost as
 * tf_dtw bit for bit but evaluates far fewer cells. The one source of difference left is
 * the FFT's rounding (about 1e-13 of the signal's range against the direct sum), which
 * could only matter where an extremum or a DTW choice is an exact tie at that level; the
 * tests check that both forms agree on real pairs. */

enum { DIR_START = 0, DIR_DIAG = 1, DIR_UP = 2, DIR_LEFT = 3 };

/* Block length of fast_dtw's coarse pass and bound tables, doubled for long series until
 * the tables hold at most BLK_MAX_CELLS entries each. */
#define BLK 16
#define BLK_MAX_CELLS ((size_t)1 << 22)
/* Neither DTW form may hold more than this (back-pointers dominate). */
#define PAPER_MAX_BYTES ((size_t)1 << 30)

/* ---- Exact DTW with pruning ----
 *
 * fast_dtw computes the classic DTW of tf_dtw (steps (1,0), (0,1), (1,1), ties to the
 * diagonal, then (i-1,j), then (i,j-1)) with the same arithmetic, but skips cells that
 * cannot lie on the optimal path:
 *  1. An upper bound UB: the DTW of the block means (BLK samples per block) gives a coarse
 *     path; the DTW restricted to the fine cells within one block of it is the cost of a
 *     real path, so UB >= the optimum (and in floating point too, since restricting cells
 *     only raises every cell's value and rounding is monotone).
 *  2. A lower bound on the cost still to come from cell (i,j): every later row i' holds a
 *     path cell at a column >= j, in block columns that never decrease, and costs at least
 *     the distance from a[i'] to the value range of the block it meets. The cheapest
 *     monotone choice of blocks, B(i+1, j / BLK), is a backward DP over rows x blocks; the
 *     table keeps it at every BLK-th row, which is again a lower bound for the rows between.
 *  3. The forward pass sets a cell to +inf when its cost so far plus that bound exceeds UB
 *     (with a 1e-9 relative margin for rounding), and each row is computed only from the
 *     first live cell of the row above to where no live predecessor remains.
 * Why this is exact: every cell of tf_dtw's path has cost-so-far + cost-to-come = the
 * optimum <= UB, so it is never pruned; pruning only raises other cells' values, which can
 * neither win a comparison they lost nor tie one (ties go by a fixed order and a raised
 * value either still ties in the same order or loses); so each path cell picks the same
 * predecessor with the same value, and the back-pointers walk the same path. */

typedef struct fdtw {
    double *rows;
    size_t rows_cap; /* doubles */
    uint8_t *dirs;
    size_t dirs_cap; /* bytes */
    size_t *lo, *off; /* per row of the pruned pass: first column, offset into dirs */
    size_t lo_cap, off_cap;
    double *tab;
    size_t tab_cap; /* doubles: the bound table */
    double *bbuf;
    size_t bbuf_cap; /* doubles: block means, ranges, the DP row */
    size_t *win;
    size_t win_cap; /* coarse path's column range per coarse row */
    tf_dtw_pair *cpath;
    size_t cpath_cap;
    tf_dtw_ws cws; /* the coarse DTW, and short inputs done by tf_dtw directly */
} fdtw;

static void fdtw_init(fdtw *w) {
    memset(w, 0, sizeof(*w));
    tf_dtw_ws_init(&w->cws);
    w->cws.max_bytes = PAPER_MAX_BYTES;
}

static void fdtw_done(fdtw *w) {
    if (!w)
        return;
    free(w->rows);
    free(w->dirs);
    free(w->lo);
    free(w->off);
    free(w->tab);
    free(w->bbuf);
    free(w->win);
    free(w->cpath);
    tf_dtw_ws_done(&w->cws);
    memset(w, 0, sizeof(*w));
}

/* Returns p if it holds `need` elements, else a larger block with p's contents (p freed),
 * or NULL (p kept). *cap is updated on growth. */
static void *regrow(void *p, size_t *cap, size_t need, size_t elem) {
    if (need <= *cap && p)
        return p;
    if (need > SIZE_MAX / elem / 2)
        return NULL;
    size_t want = need < 16 ? 16 : need;
    void *q = realloc(p, want * elem);
    if (q)
        *cap = want;
    return q;
}

#define GROW(ptr, cap, need)                                                \
    do {                                                                    \
        void *q_ = regrow((ptr), &(cap), (need), sizeof(*(ptr)));           \
        if (!q_)                                                            \
            return TF_E_NOMEM;                                              \
        (ptr) = q_;                                                         \
    } while (0)

/* One cell of the classic recurrence, written exactly as tf_dtw computes it so values and
 * tie-breaking agree bit for bit. prev and cur are valid from index -1. */
static inline double dtw_cell(const double *prev, const double *cur, ptrdiff_t j, double c,
                              uint8_t *ret_dir) {
    double du = prev[j - 1], up = prev[j];
    int dir = up < du ? DIR_UP : DIR_DIAG;
    du = up < du ? up : du;
    double left = cur[j - 1];
    dir = left < du ? DIR_LEFT : dir;
    *ret_dir = (uint8_t)dir;
    return (left < du ? left : du) + c;
}

/* Distance from v to the range [lo, hi]. */
static inline double range_dist(double v, double lo, double hi) {
    return v < lo ? lo - v : (v > hi ? v - hi : 0.0);
}

/* Per block of blk samples of x (n in all, nb blocks, the last one maybe short): the mean,
 * the smallest and the largest value. */
static void block_stats(const double *x, size_t n, size_t blk, size_t nb, double *mean,
                        double *lo, double *hi) {
    for (size_t k = 0; k < nb; k++) {
        size_t s = k * blk, e = s + blk < n ? s + blk : n;
        double sum = 0.0, mn = x[s], mx = x[s];
        for (size_t i = s; i < e; i++) {
            sum += x[i];
            mn = x[i] < mn ? x[i] : mn;
            mx = x[i] > mx ? x[i] : mx;
        }
        mean[k] = sum / (double)(e - s);
        lo[k] = mn;
        hi[k] = mx;
    }
}

/* The lower-bound table of one series x (n samples) against the other's nb block ranges
 * [lo, hi]: for each row i, R[J] = the least cost of any path from (i, block J) to the end
 * counting only the distance to the ranges; the row of each block start i = k blk is kept
 * in tab[k nb ..]. R has nb + 1 entries (scratch). */
static void bound_table(const double *x, size_t n, const double *lo, const double *hi, size_t nb,
                        size_t blk, double *R, double *tab) {
    for (size_t J = 0; J < nb; J++)
        R[J] = 0.0;
    R[nb] = INFINITY;
    for (size_t i = n; i-- > 0;) {
        double xi = x[i];
        for (size_t J = nb; J-- > 0;) {
            double t = range_dist(xi, lo[J], hi[J]) + R[J];
            R[J] = t < R[J + 1] ? t : R[J + 1];
        }
        if (i % blk == 0)
            memcpy(tab + (i / blk) * nb, R, nb * sizeof(double));
    }
}

static int pruned_dtw(fdtw *w, const double *a, size_t n, const double *b, size_t m,
                      tf_dtw_pair *path, size_t path_cap, tf_dtw_result *ret) {
    /* Longer blocks for very long series keep the coarse pass and the tables small. */
    size_t blk = BLK;
    while ((n / blk + 1) * (m / blk + 1) > BLK_MAX_CELLS)
        blk *= 2;
    if (path_cap < n + m - 1)
        return TF_E_NOSPACE;
    for (size_t i = 0; i < n; i++)
        if (!isfinite(a[i]))
            return TF_E_ARG;
    for (size_t j = 0; j < m; j++)
        if (!isfinite(b[j]))
            return TF_E_ARG;
    size_t N = (n + blk - 1) / blk, M = (m + blk - 1) / blk;
    size_t all_cells = n <= SIZE_MAX / m ? n * m : SIZE_MAX;
    GROW(w->bbuf, w->bbuf_cap, 4 * N + 4 * M + 2);
    GROW(w->tab, w->tab_cap, 2 * N * M);
    GROW(w->win, w->win_cap, 2 * N);
    GROW(w->cpath, w->cpath_cap, N + M - 1);
    GROW(w->rows, w->rows_cap, 2 * (m + 1));
    GROW(w->lo, w->lo_cap, n + 1);
    GROW(w->off, w->off_cap, n + 1);
    double *ca = w->bbuf, *cb = ca + N, *bmin = cb + M, *bmax = bmin + M, *R = bmax + M;
    double *amin = R + M + 1, *amax = amin + N, *R2 = amax + N;
    double *rtab = w->tab, *ctab = w->tab + N * M;

    /* Block means for the coarse path, block ranges for the bound. */
    block_stats(a, n, blk, N, ca, amin, amax);
    block_stats(b, m, blk, M, cb, bmin, bmax);

    /* 1. The upper bound. */
    tf_dtw_result cr;
    int rc = tf_dtw(&w->cws, ca, N, cb, M, 1, TF_DTW_NO_BAND, w->cpath, N + M - 1, &cr);
    if (rc < 0)
        return rc;
    size_t *jmin = w->win, *jmax = w->win + N;
    for (size_t I = 0; I < N; I++) {
        jmin[I] = SIZE_MAX;
        jmax[I] = 0;
    }
    for (size_t k = 0; k < cr.path_len; k++) {
        size_t I = w->cpath[k].i, J = w->cpath[k].j;
        jmin[I] = J < jmin[I] ? J : jmin[I];
        jmax[I] = J > jmax[I] ? J : jmax[I];
    }
    uint64_t cells = cr.cells;
    double *P = w->rows + 1, *C = P + m + 1, *T;
    for (size_t k = 0; k < 2 * (m + 1); k++)
        w->rows[k] = INFINITY;
    size_t r1lo = 1, r1hi = 0, r2lo = 1, r2hi = 0;
    uint8_t dummy;
    for (size_t i = 0; i < n; i++) {
        for (size_t j = r2lo; j <= r2hi; j++)
            C[j] = INFINITY;
        size_t I = i / blk;
        size_t Jl = jmin[I > 0 ? I - 1 : 0], Jh = jmax[I + 1 < N ? I + 1 : N - 1];
        Jl = Jl > 0 ? Jl - 1 : 0;
        Jh = Jh + 1 < M ? Jh + 1 : M - 1;
        size_t lo = Jl * blk, hi = (Jh + 1) * blk - 1;
        hi = hi < m - 1 ? hi : m - 1;
        double ai = a[i];
        size_t j = lo;
        if (i == 0 && lo == 0) {
            C[0] = fabs(ai - b[0]);
            j = 1;
        }
        for (; j <= hi; j++)
            C[j] = dtw_cell(P, C, (ptrdiff_t)j, fabs(ai - b[j]), &dummy);
        cells += hi - lo + 1;
        T = P;
        P = C;
        C = T;
        r2lo = r1lo;
        r2hi = r1hi;
        r1lo = lo;
        r1hi = hi;
    }
    double ub = P[m - 1];
    if (!isfinite(ub))
        return TF_E_RANGE; /* cannot happen: the window holds the coarse path's cells */
    double ube = ub + ub * 1e-9;

    /* 2. The bound tables: rtab[k M + J] = B(k blk, J) as above, and ctab[k N + I] the
     * same bound with the roles of rows and columns swapped (every later column holds a
     * path cell too); a cell's bound is the larger of the two. */
    bound_table(a, n, bmin, bmax, M, blk, R, rtab);
    bound_table(b, m, amin, amax, N, blk, R2, ctab);

    /* 3. The pruned pass with back-pointers. */
    for (size_t k = 0; k < 2 * (m + 1); k++)
        w->rows[k] = INFINITY;
    P = w->rows + 1;
    C = P + m + 1;
    r1lo = r2lo = 1;
    r1hi = r2hi = 0;
    size_t pfirst = 0, plast = 0, off = 0;
    for (size_t i = 0; i < n; i++) {
        for (size_t j = r2lo; j <= r2hi; j++)
            C[j] = INFINITY;
        size_t lo = i == 0 ? 0 : pfirst;
        if (off + (m - lo) > w->dirs_cap) {
            /* Room for the rest of this row at most, grown by doubling within the caps. */
            size_t need = off + (m - lo), want = 2 * w->dirs_cap;
            if (need > PAPER_MAX_BYTES)
                return TF_E_RANGE;
            want = want > all_cells ? all_cells : want;
            want = want > PAPER_MAX_BYTES ? PAPER_MAX_BYTES : want;
            want = want < need ? need : want;
            uint8_t *q = realloc(w->dirs, want);
            if (!q)
                return TF_E_NOMEM;
            w->dirs = q;
            w->dirs_cap = want;
        }
        uint8_t *d = w->dirs + off - lo;
        size_t k = i / blk + 1, I = i / blk;
        const double *lbr = k < N ? rtab + k * M : NULL;
        double ai = a[i];
        size_t first = SIZE_MAX, last = 0, j = lo;
        size_t limit = i == 0 ? 0 : plast + 1;
        if (i == 0) {
            double v = fabs(ai - b[0]);
            d[0] = DIR_START;
            double lb = lbr ? lbr[0] : 0.0;
            if (ctab[N] > lb)
                lb = ctab[N];
            if (v + lb > ube)
                v = INFINITY;
            C[0] = v;
            if (v < INFINITY)
                first = last = 0;
            j = 1;
        }
        for (; j < m; j++) {
            if (j > limit && !(C[(ptrdiff_t)j - 1] < INFINITY))
                break;
            double v = dtw_cell(P, C, (ptrdiff_t)j, fabs(ai - b[j]), &d[j]);
            size_t J = j / blk;
            double lb = lbr ? lbr[J] : 0.0;
            if (J + 1 < M && ctab[(J + 1) * N + I] > lb)
                lb = ctab[(J + 1) * N + I];
            if (v + lb > ube)
                v = INFINITY;
            C[j] = v;
            if (v < INFINITY) {
                if (first == SIZE_MAX)
                    first = j;
                last = j;
            }
        }
        size_t hi = j - 1;
        w->lo[i] = lo;
        w->off[i] = off;
        off += hi - lo + 1;
        cells += hi - lo + 1;
        if (first == SIZE_MAX)
            return TF_E_RANGE; /* cannot happen: the optimal path stays live */
        T = P;
        P = C;
        C = T;
        r2lo = r1lo;
        r2hi = r1hi;
        r1lo = lo;
        r1hi = hi;
        pfirst = first;
        plast = last;
    }
    w->off[n] = off;
    if (!(P[m - 1] < INFINITY))
        return TF_E_RANGE;

    size_t i = n - 1, j = m - 1, len = 0;
    for (;;) {
        if (len >= path_cap || j < w->lo[i] || j - w->lo[i] >= w->off[i + 1] - w->off[i])
            return TF_E_RANGE;
        path[len].i = i;
        path[len].j = j;
        len++;
        int dir = w->dirs[w->off[i] + (j - w->lo[i])];
        if (dir == DIR_START || (i == 0 && j == 0))
            break;
        if (dir == DIR_DIAG) {
            if (i == 0 || j == 0)
                return TF_E_RANGE;
            i--;
            j--;
        } else if (dir == DIR_UP) {
            if (i == 0)
                return TF_E_RANGE;
            i--;
        } else {
            if (j == 0)
                return TF_E_RANGE;
            j--;
        }
    }
    for (size_t x = 0, y = len - 1; x < y; x++, y--) {
        tf_dtw_pair t = path[x];
        path[x] = path[y];
        path[y] = t;
    }
    tf_dtw_result r = {P[m - 1], 0, m - 1, len, cells};
    *ret = r;
    return 0;
}

static int fast_dtw(fdtw *w, const double *a, size_t n, const double *b, size_t m,
                    tf_dtw_pair *path, size_t path_cap, tf_dtw_result *ret) {
    if (n < 2 * BLK || m < 2 * BLK)
        return tf_dtw(&w->cws, a, n, b, m, 1, TF_DTW_NO_BAND, path, path_cap, ret);
    int rc = pruned_dtw(w, a, n, b, m, path, path_cap, ret);
    /* The pruned pass cannot lose the optimal path; should it ever report so (or run out
     * of its memory cap), the full matrix still gives the answer. */
    if (rc == TF_E_RANGE)
        rc = tf_dtw(&w->cws, a, n, b, m, 1, TF_DTW_NO_BAND, path, path_cap, ret);
    return rc;
}

/* ---- The sweep ---- */

/* A candidate warp: A rows ta0 < ta3 mapped to B rows tb0 < tb3. */
typedef struct cand {
    bool ok;
    tf_paper_tier tier;
    int axis;
    double sigma;
    double crit;    /* what the axis choice minimises */
    double delta_t; /* relative stretch */
    double rate;
    uint32_t ta0, ta3;
    double tb0, tb3;
} cand;

typedef struct paper_ws {
    double *xa, *xb, *sa, *sb; /* raw and smoothed windows of the reference, one axis */
    tf_extremum *ea, *eb;
    int32_t *partner;          /* per A extremum: index of its B extremum, or -1 */
    tf_dtw_pair *path;
    size_t *jlo, *jhi;         /* per A row: the path's column range */
    double *pa, *pb;           /* B rows of m and a candidate, for the correlation */
    tf_smooth_ws sws;
    tf_dtw_ws dws;
    fdtw fw;
} paper_ws;

static void paper_ws_done(paper_ws *w) {
    free(w->xa);
    free(w->xb);
    free(w->sa);
    free(w->sb);
    free(w->ea);
    free(w->eb);
    free(w->partner);
    free(w->path);
    free(w->jlo);
    free(w->jhi);
    free(w->pa);
    free(w->pb);
    tf_smooth_ws_done(&w->sws);
    tf_dtw_ws_done(&w->dws);
    fdtw_done(&w->fw);
}

/* What the sweep of one axis needs to know. */
typedef struct sweep {
    size_t na, nb;        /* window lengths */
    uint32_t t0, t1, t2;  /* A rows: window start and the gap */
    uint32_t bw0;         /* B window start */
    double sigma0, ds, sigma_max;
    size_t tol;
    bool naive, cost_crit;
} sweep;

static int smooth_series(paper_ws *w, bool naive, const double *x, size_t n, double sigma,
                         double *out) {
    tf_gauss g = {sigma, 0.0, TF_EDGE_REFLECT};
    return naive ? tf_smooth_direct(&w->sws, x, n, &g, out) : tf_smooth(&w->sws, x, n, &g, out);
}

/* Links A's extrema to B's through the path (rule in the header comment); returns how
 * many A extrema found a partner. */
static size_t match_extrema(paper_ws *w, const sweep *s, size_t plen, size_t nea, size_t neb) {
    for (size_t i = 0; i < s->na; i++) {
        w->jlo[i] = SIZE_MAX;
        w->jhi[i] = 0;
    }
    for (size_t k = 0; k < plen; k++) {
        size_t i = w->path[k].i, j = w->path[k].j;
        w->jlo[i] = j < w->jlo[i] ? j : w->jlo[i];
        w->jhi[i] = j > w->jhi[i] ? j : w->jhi[i];
    }
    size_t matched = 0;
    for (size_t e = 0; e < nea; e++) {
        size_t ia = w->ea[e].index;
        size_t ilo = ia > s->tol ? ia - s->tol : 0;
        size_t ihi = ia + s->tol < s->na ? ia + s->tol : s->na - 1;
        size_t lo = w->jlo[ilo] > s->tol ? w->jlo[ilo] - s->tol : 0;
        size_t hi = w->jhi[ihi] + s->tol;
        /* B's extrema are sorted by index: find the first at or after lo. */
        size_t L = 0, H = neb;
        while (L < H) {
            size_t mid = L + (H - L) / 2;
            if (w->eb[mid].index < lo)
                L = mid + 1;
            else
                H = mid;
        }
        int32_t best = -1;
        size_t bestd = SIZE_MAX;
        for (size_t q = L; q < neb && w->eb[q].index <= hi; q++) {
            if (w->eb[q].kind != w->ea[e].kind)
                continue;
            size_t jb = w->eb[q].index, dist = 0;
            if (jb < w->jlo[ia])
                dist = w->jlo[ia] - jb;
            else if (jb > w->jhi[ia])
                dist = jb - w->jhi[ia];
            if (dist < bestd) {
                bestd = dist;
                best = (int32_t)q;
            }
        }
        w->partner[e] = best;
        if (best >= 0)
            matched++;
    }
    return matched;
}

/* Offers a candidate; the first of equal criterion values is kept. */
static void offer(cand *best, const cand *c) {
    if (!(c->tb3 > c->tb0) || !(c->ta3 > c->ta0) || !isfinite(c->crit))
        return;
    if (!best->ok || c->crit < best->crit)
        *best = *c;
}

static void fill_cand(cand *c, const sweep *s, double cost_norm, size_t ia0, size_t ia3,
                      double jb0, double jb3) {
    c->ok = true;
    c->ta0 = s->t0 + (uint32_t)ia0;
    c->ta3 = s->t0 + (uint32_t)ia3;
    c->tb0 = s->bw0 + jb0;
    c->tb3 = s->bw0 + jb3;
    double la = (double)c->ta3 - (double)c->ta0, lb = c->tb3 - c->tb0;
    c->delta_t = fabs(la - lb) / la;
    c->crit = s->cost_crit ? cost_norm : c->delta_t;
}

static int sweep_axis(paper_ws *w, const sweep *s, int axis, tf_fill_report *rep,
                      cand *best_ext, cand *best_path) {
    size_t na = s->na, nb = s->nb;
    double sig_a = s->sigma0, sig_b = s->sigma0;
    int rc = smooth_series(w, s->naive, w->xa, na, sig_a, w->sa);
    if (rc == 0)
        rc = smooth_series(w, s->naive, w->xb, nb, sig_b, w->sb);
    if (rc < 0)
        return rc;
    size_t prev_a = 0, prev_b = 0;
    /* The gap's rows relative to the window start. */
    size_t g1 = s->t1 - s->t0, g2 = s->t2 - s->t0;
    for (size_t k = 0;; k++) {
        double sigma = s->sigma0 + (double)k * s->ds;
        if (k > 0) {
            if (sigma > s->sigma_max * (1.0 + 1e-12))
                break;
            /* Equal counts last time: both move on; otherwise the one with more extrema. */
            bool do_a = prev_a >= prev_b, do_b = prev_b >= prev_a;
            if (do_a)
                sig_a = sigma;
            if (do_b)
                sig_b = sigma;
            if (s->naive || do_a)
                rc = smooth_series(w, s->naive, w->xa, na, sig_a, w->sa);
            if (rc == 0 && (s->naive || do_b))
                rc = smooth_series(w, s->naive, w->xb, nb, sig_b, w->sb);
            if (rc < 0)
                return rc;
        }
        size_t nea = tf_extrema(w->sa, na, w->ea, na);
        size_t neb = tf_extrema(w->sb, nb, w->eb, nb);
        bool equal = nea == neb && nea > 0;
        bool need = equal || k == 0;
        if (s->naive || need) {
            tf_dtw_result dr;
            if (s->naive)
                rc = tf_dtw(&w->dws, w->sa, na, w->sb, nb, 1, TF_DTW_NO_BAND, w->path,
                            na + nb - 1, &dr);
            else
                rc = fast_dtw(&w->fw, w->sa, na, w->sb, nb, w->path, na + nb - 1, &dr);
            if (rc < 0)
                return rc;
            if (need) {
                size_t matched = match_extrema(w, s, dr.path_len, nea, neb);
                double rate = nea ? 100.0 * (double)matched / (double)nea : NAN;
                double cost_norm = dr.cost / (double)dr.path_len;
                if (k == 0)
                    rep->corr_rate_axis[axis] = rate;
                cand c = {0};
                c.axis = axis;
                c.sigma = sigma;
                c.rate = rate;
                if (equal) {
                    if (rep->steps && rep->n_steps < rep->cap_steps) {
                        tf_paper_step *st = &rep->steps[rep->n_steps];
                        st->sigma = sigma;
                        st->axis = axis;
                        st->extrema = (uint32_t)nea;
                        st->matched = (uint32_t)matched;
                        st->rate = rate;
                    }
                    rep->n_steps++;
                    /* Extrema anchors: the corresponding pairs nearest the gap. */
                    size_t e0 = SIZE_MAX, e3 = SIZE_MAX;
                    for (size_t e = 0; e < nea; e++) {
                        if (w->partner[e] < 0)
                            continue;
                        if (w->ea[e].index < g1)
                            e0 = e;
                        else if (w->ea[e].index > g2 && e3 == SIZE_MAX)
                            e3 = e;
                    }
                    if (e0 != SIZE_MAX && e3 != SIZE_MAX) {
                        c.tier = TF_TIER_EXTREMA;
                        fill_cand(&c, s, cost_norm, w->ea[e0].index, w->ea[e3].index,
                                  (double)w->eb[w->partner[e0]].index,
                                  (double)w->eb[w->partner[e3]].index);
                        offer(best_ext, &c);
                    }
                }
                /* Path anchors: A's extrema nearest the gap, mapped through the path. */
                size_t e0 = SIZE_MAX, e3 = SIZE_MAX;
                for (size_t e = 0; e < nea; e++) {
                    if (w->ea[e].index < g1)
                        e0 = e;
                    else if (w->ea[e].index > g2 && e3 == SIZE_MAX)
                        e3 = e;
                }
                if (e0 != SIZE_MAX && e3 != SIZE_MAX) {
                    size_t i0 = w->ea[e0].index, i3 = w->ea[e3].index;
                    c.tier = TF_TIER_PATH;
                    fill_cand(&c, s, cost_norm, i0, i3,
                              0.5 * ((double)w->jlo[i0] + (double)w->jhi[i0]),
                              0.5 * ((double)w->jlo[i3] + (double)w->jhi[i3]));
                    offer(best_path, &c);
                }
            }
        }
        if (nea <= 1 && neb <= 1)
            break;
        prev_a = nea;
        prev_b = neb;
    }
    return 0;
}

/* ---- The fill ---- */

/* Marker mk of take t at the fractional row u (clamped to the take), interpolated linearly
 * between the two rows around it; false when one of them is missing. */
static bool take_at(const tf_take *t, uint32_t mk, double u, double out[3]) {
    double last = (double)t->n_frames - 1;
    u = u < 0 ? 0 : (u > last ? last : u);
    uint32_t f = (uint32_t)floor(u);
    if (f >= t->n_frames - 1 && t->n_frames > 1)
        f = t->n_frames - 2;
    double w = u - (double)f;
    const float *p = tf_take_at(t, f, mk);
    if (p[0] != p[0])
        return false;
    if (w == 0.0 || t->n_frames == 1) {
        for (int k = 0; k < 3; k++)
            out[k] = p[k];
        return true;
    }
    const float *q = tf_take_at(t, f + 1, mk);
    if (q[0] != q[0])
        return false;
    for (int k = 0; k < 3; k++)
        out[k] = (1.0 - w) * p[k] + w * q[k];
    return true;
}

/* Copies marker mk of take t over rows from..from+n-1 into n x 3 doubles (NaN = missing). */
static void copy_rows(const tf_take *t, uint32_t mk, uint32_t from, size_t n, double *out) {
    for (size_t r = 0; r < n; r++) {
        const float *p = tf_take_at(t, from + (uint32_t)r, mk);
        for (int k = 0; k < 3; k++)
            out[r * 3 + k] = p[k];
    }
}

static const char *marker_name(const tf_take *t, uint32_t i) {
    return t->names && t->names[i] ? t->names[i] : "?";
}

/* Step 1: the reference marker (A index) and its correlation with m, or -1. */
static long pick_reference(paper_ws *w, const tf_fill_job *job, uint32_t t0, uint32_t t3,
                           uint32_t bw0, uint32_t bw3, double *ret_r) {
    const tf_take *a = job->a, *b = job->b;
    uint32_t m = job->marker, bm = (uint32_t)job->b_map[m];
    uint32_t from = 0, to = a->n_markers;
    if (a->n_bodies) {
        const tf_take_body *bd = &a->bodies[tf_take_body_of(a, m)];
        from = bd->first;
        to = bd->first + bd->count;
    }
    size_t nw = (size_t)(bw3 - bw0) + 1, nall = b->n_frames;
    long best = -1;
    double best_r = -INFINITY;
    copy_rows(b, bm, bw0, nw, w->pa);
    for (uint32_t i = from; i < to && i < a->n_markers; i++) {
        int32_t bi = job->b_map[i];
        if (i == m || bi < 0 || (uint32_t)bi >= b->n_markers ||
            !tf_take_visible_over(a, i, t0, t3) ||
            !tf_take_visible_over(b, (uint32_t)bi, bw0, bw3))
            continue;
        double r;
        copy_rows(b, (uint32_t)bi, bw0, nw, w->pb);
        if (tf_pearson_xyz(w->pa, w->pb, nw, &r) < 0) {
            /* Undefined over the window (m hidden or still there): all of B. */
            copy_rows(b, bm, 0, nall, w->pa);
            copy_rows(b, (uint32_t)bi, 0, nall, w->pb);
            int rc = tf_pearson_xyz(w->pa, w->pb, nall, &r);
            copy_rows(b, bm, bw0, nw, w->pa);
            if (rc < 0)
                continue;
        }
        if (r > best_r) {
            best_r = r;
            best = (long)i;
        }
    }
    *ret_r = best_r;
    return best;
}

int tf_fill_paper(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    const tf_take *a = job->a, *b = job->b;
    const tf_fill_params *p = job->p;
    uint32_t m = job->marker;
    if (!p) {
        snprintf(rep->why, sizeof(rep->why), "paper needs its parameters");
        return TF_E_ARG;
    }
    if (!b || !job->b_map) {
        snprintf(rep->why, sizeof(rep->why), "paper needs a solo take");
        return TF_E_ARG;
    }
    if (job->b_map[m] < 0 || (uint32_t)job->b_map[m] >= b->n_markers) {
        snprintf(rep->why, sizeof(rep->why), "marker %s has no counterpart in the solo take",
                 marker_name(a, m));
        return TF_E_NOTFOUND;
    }
    if (a->n_frames < 3 || b->n_frames < 3) {
        snprintf(rep->why, sizeof(rep->why), "paper needs takes of at least 3 frames");
        return TF_E_NOTFOUND;
    }
    uint32_t bm = (uint32_t)job->b_map[m];

    /* Step 2: the windows. */
    uint32_t t0, t3;
    tf_fill_window(job, &t0, &t3);
    double te = (double)a->n_frames - 1, teb = (double)b->n_frames - 1, scale = teb / te;
    double fb0 = floor((double)t0 * scale + 0.5), fb3 = floor((double)t3 * scale + 0.5);
    uint32_t bw0 = (uint32_t)(fb0 > teb ? teb : fb0), bw3 = (uint32_t)(fb3 > teb ? teb : fb3);
    if (bw3 < bw0 + 2) {
        snprintf(rep->why, sizeof(rep->why), "the solo take's window %u..%u is too short", bw0,
                 bw3);
        return TF_E_NOTFOUND;
    }
    size_t na = (size_t)(t3 - t0) + 1, nb = (size_t)(bw3 - bw0) + 1;

    paper_ws w;
    memset(&w, 0, sizeof(w));
    tf_smooth_ws_init(&w.sws);
    tf_dtw_ws_init(&w.dws);
    w.dws.max_bytes = PAPER_MAX_BYTES;
    fdtw_init(&w.fw);
    int rc = 0;
    size_t np = b->n_frames > nb ? b->n_frames : nb;
    w.xa = malloc(na * sizeof(double));
    w.sa = malloc(na * sizeof(double));
    w.xb = malloc(nb * sizeof(double));
    w.sb = malloc(nb * sizeof(double));
    w.ea = malloc(na * sizeof(tf_extremum));
    w.eb = malloc(nb * sizeof(tf_extremum));
    w.partner = malloc(na * sizeof(int32_t));
    w.path = malloc((na + nb - 1) * sizeof(tf_dtw_pair));
    w.jlo = malloc(na * sizeof(size_t));
    w.jhi = malloc(na * sizeof(size_t));
    w.pa = malloc(np * 3 * sizeof(double));
    w.pb = malloc(np * 3 * sizeof(double));
    if (!w.xa || !w.sa || !w.xb || !w.sb || !w.ea || !w.eb || !w.partner || !w.path ||
        !w.jlo || !w.jhi || !w.pa || !w.pb) {
        rc = TF_E_NOMEM;
        goto done;
    }

    /* Step 1: the reference marker. */
    long n;
    double r_ref = NAN;
    if (p->paper_ref >= 0) {
        n = p->paper_ref;
        int32_t bi = (uint32_t)n < a->n_markers ? job->b_map[n] : -1;
        if ((uint32_t)n >= a->n_markers || (uint32_t)n == m) {
            snprintf(rep->why, sizeof(rep->why), "the forced reference %ld is not another marker",
                     n);
            rc = TF_E_ARG;
            goto done;
        }
        if (bi < 0 || (uint32_t)bi >= b->n_markers ||
            !tf_take_visible_over(a, (uint32_t)n, t0, t3) ||
            !tf_take_visible_over(b, (uint32_t)bi, bw0, bw3)) {
            snprintf(rep->why, sizeof(rep->why),
                     "the forced reference %s is not visible over both windows (A %u..%u, "
                     "B %u..%u)",
                     marker_name(a, (uint32_t)n), t0, t3, bw0, bw3);
            rc = TF_E_NOTFOUND;
            goto done;
        }
    } else {
        n = pick_reference(&w, job, t0, t3, bw0, bw3, &r_ref);
        if (n < 0) {
            snprintf(rep->why, sizeof(rep->why),
                     "no marker of %s's body is visible over both windows (A %u..%u, B %u..%u)",
                     marker_name(a, m), t0, t3, bw0, bw3);
            rc = TF_E_NOTFOUND;
            goto done;
        }
    }
    uint32_t ref = (uint32_t)n, bref = (uint32_t)job->b_map[ref];
    rep->refs[0] = (int)ref;
    rep->n_refs = 1;

    /* Step 3: translation from the proportional correspondence. */
    double T[3] = {0, 0, 0}, res = 0;
    for (int pass = 0; pass < 2; pass++) {
        for (uint32_t t = t0; t <= t3; t++) {
            double u = (double)t * scale, q[3];
            u = u < bw0 ? bw0 : (u > bw3 ? bw3 : u);
            take_at(b, bref, u, q);
            const float *pa = tf_take_at(a, t, ref);
            for (int k = 0; k < 3; k++) {
                double d = pa[k] - q[k];
                if (pass == 0)
                    T[k] += d;
                else
                    res += (d - T[k]) * (d - T[k]);
            }
        }
        if (pass == 0)
            for (int k = 0; k < 3; k++)
                T[k] /= (double)na;
    }
    rep->residual = sqrt(res / (double)na);

    /* Steps 4-7 per axis. */
    sweep s = {na, nb, t0, job->t1, job->t2, bw0, p->sigma0 > 0 ? p->sigma0 : 0.0, 0,
               p->sigma_max, p->tol > 0 ? (size_t)p->tol : 0, p->paper_naive, p->delta_t_cost};
    s.ds = p->d_sigma > 0 ? p->d_sigma : (double)na / 100.0;
    if (s.ds < 1.0 && !(p->d_sigma > 0))
        s.ds = 1.0;
    /* A step too small to reach sigma_max in a sane number of steps is refused rather
     * than looped over. */
    if (!isfinite(s.ds) || !(s.sigma_max >= 0) ||
        (s.sigma_max > s.sigma0 && (s.sigma_max - s.sigma0) / s.ds > 1e6)) {
        snprintf(rep->why, sizeof(rep->why), "bad sigma parameters (d_sigma %g, sigma_max %g)",
                 s.ds, s.sigma_max);
        rc = TF_E_ARG;
        goto done;
    }
    rep->n_steps = 0;
    cand ext = {0}, pth = {0};
    for (int axis = 0; axis < 3; axis++) {
        for (size_t r = 0; r < na; r++)
            w.xa[r] = tf_take_at(a, t0 + (uint32_t)r, ref)[axis];
        for (size_t r = 0; r < nb; r++)
            w.xb[r] = tf_take_at(b, bw0 + (uint32_t)r, bref)[axis] + T[axis];
        rc = sweep_axis(&w, &s, axis, rep, &ext, &pth);
        if (rc < 0) {
            snprintf(rep->why, sizeof(rep->why), "the sweep failed on axis %c: %s", 'x' + axis,
                     tf_strerror(rc));
            goto done;
        }
    }
    cand c;
    if (ext.ok) {
        c = ext;
    } else if (pth.ok) {
        c = pth;
    } else {
        memset(&c, 0, sizeof(c));
        c.tier = TF_TIER_PROPORTIONAL;
        c.axis = -1;
        c.sigma = NAN;
        c.rate = NAN;
        c.ta0 = t0;
        c.ta3 = t3;
        c.tb0 = (double)t0 * scale;
        c.tb3 = (double)t3 * scale;
        double la = (double)(t3 - t0);
        c.delta_t = fabs(la - (c.tb3 - c.tb0)) / la;
        c.crit = c.delta_t;
    }
    rep->tier = c.tier;
    rep->axis = c.axis;
    rep->sigma = c.sigma;
    rep->corr_rate = c.rate;
    rep->delta_t = p->delta_t_cost && c.tier != TF_TIER_PROPORTIONAL ? c.crit : c.delta_t;
    rep->t0 = c.ta0;
    rep->t3 = c.ta3;
    rep->b_t0 = c.tb0;
    rep->b_t3 = c.tb3;

    /* Step 8: the time warp. */
    double slope = (c.tb3 - c.tb0) / ((double)c.ta3 - (double)c.ta0);
    size_t len = (size_t)(job->t2 - job->t1) + 3;
    for (size_t i = 0; i < len; i++) {
        double t = (double)job->t1 - 1 + (double)i;
        double u = c.tb0 + (t - (double)c.ta0) * slope, q[3];
        if (!take_at(b, bm, u, q)) {
            snprintf(rep->why, sizeof(rep->why),
                     "the solo take's %s is missing near row %.0f, which the warp needs",
                     marker_name(b, bm), u);
            rc = TF_E_NOTFOUND;
            goto done;
        }
        for (int k = 0; k < 3; k++)
            out[i * 3 + k] = q[k] + T[k];
    }
    char rtxt[24] = "";
    if (isfinite(r_ref))
        snprintf(rtxt, sizeof(rtxt), " (r %.2f)", r_ref);
    if (c.tier == TF_TIER_PROPORTIONAL)
        snprintf(rep->why, sizeof(rep->why),
                 "paper: ref %s%s, no anchors on any axis, proportional window %u..%u -> "
                 "%.1f..%.1f",
                 marker_name(a, ref), rtxt, c.ta0, c.ta3, c.tb0, c.tb3);
    else
        snprintf(rep->why, sizeof(rep->why),
                 "paper: ref %s%s, %s anchors on %c at sigma %g: %u..%u -> %.1f..%.1f, "
                 "%s %.3g, rate %.0f%%",
                 marker_name(a, ref), rtxt, tf_paper_tier_name(c.tier), 'x' + c.axis, c.sigma,
                 c.ta0, c.ta3, c.tb0, c.tb3, p->delta_t_cost ? "cost" : "delta_t",
                 rep->delta_t, c.rate);
done:
    paper_ws_done(&w);
    return rc;
}
