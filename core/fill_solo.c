/* takefill's solo-take fill: a subsequence match of A's window inside the whole solo take B
 * on several reference markers at once, the full warping path as the time map, and a
 * per-row local rigid fit of m's visible neighbours from B(t') onto A(t). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_dtw.h"
#include "tf_error.h"
#include "fill_internal.h"
#include "tf_fill.h"
#include "tf_geom.h"
#include "tf_signal.h"

#define MAX_REFS 8
/* At most this many rows of each take go into the rigidity and correlation scores: they
 * are statistics, and a 60 s take at 120 Hz would otherwise cost more than the fill. */
#define SCORE_ROWS 300
/* A candidate reference may miss this fraction of B's rows (filled by interpolation);
 * more and its series would be mostly invented. */
#define B_MISSING_MAX 0.2
/* A candidate reference must be visible on this fraction of A's window rows. */
#define A_VISIBLE_MIN 0.9
/* The coarse search runs on block means of this many frames at most, chosen so the coarse
 * query has about COARSE_ROWS samples. */
#define DECIM_MAX 16
#define COARSE_ROWS 96
#define COARSE_CELLS 30000.0
/* The local fit takes up to this many times n_neighbours visible neighbours, each
 * weighted by 1 / (spread^2 + floor^2) with its spread of distance to m. Weighted, more
 * neighbours cost nothing when m's own segment is visible (the rigid ones dominate) and
 * help much when it is covered (the fit then leans on a wide, averaged frame). Measured
 * median RMSE with 4 / 8 / 16 neighbours: G5 1 s 4.9 / 4.9 / 4.9 mm, G5 cluster 1 s
 * 18.9 / 13.5 / 11.6; with 8 / 16: G9 2 s 12.6 / 12.2, G9 cluster 2 s 35.9 / 33.8.
 * The factor keeps the shared n_neighbours (4) meaning what it means to rigid, which
 * is best with 4 unweighted. */
#define NEIGHBOUR_FACTOR 4
/* Floor under a neighbour's rigidity spread in its weight, mm. */
#define RIGID_FLOOR_MM 0.5
/* The spread given to a neighbour seen together with m too rarely to measure one, mm:
 * it ranks last and weighs little. */
#define UNKNOWN_SPREAD_MM 100.0
/* Row pairs the facing is refitted on after the first match, and the turn (radians)
 * between the two facings above which a short search is run again. */
#define ALIGN_PAIRS 64
#define ALIGN_REDO_RAD 0.01
/* Smoothing of the warping map, frames. */
#define MAP_SIGMA 2.0

struct tf_solo_warp {
    uint32_t t0, t3; /* A window */
    double *map;     /* B row for A rows t0..t3 (fractional, non-decreasing) */
    int refs[MAX_REFS];
    uint32_t n_refs;
    double cost;     /* DTW cost per A row of the refined match, take units */
    uint32_t decim;  /* decimation of the coarse search (1 = none) */
};

void tf_solo_warp_free(tf_solo_warp *w) {
    if (!w)
        return;
    free(w->map);
    free(w);
}

static void say(char *why, size_t len, const char *msg) {
    if (why && len)
        snprintf(why, len, "%s", msg);
}

/* Marker mk of take t at fractional row u, linear between the two rows around it; false
 * when either of them is missing. */
static bool at_frac(const tf_take *t, uint32_t mk, double u, double *ret) {
    if (!(u >= 0))
        u = 0;
    double last = (double)t->n_frames - 1;
    if (u > last)
        u = last;
    uint32_t r0 = (uint32_t)u;
    double f = u - r0;
    /* On a whole row the next one is not needed (nor required to be visible). */
    uint32_t r1 = f > 0 && r0 + 1 < t->n_frames ? r0 + 1 : r0;
    const float *p = tf_take_at(t, r0, mk), *q = tf_take_at(t, r1, mk);
    if (p[0] != p[0] || q[0] != q[0] || p[1] != p[1] || q[1] != q[1] || p[2] != p[2] ||
        q[2] != q[2])
        return false;
    for (int k = 0; k < 3; k++)
        ret[k] = (1 - f) * p[k] + f * q[k];
    return true;
}

static bool row_visible(const tf_take *t, uint32_t row, uint32_t mk) {
    const float *p = tf_take_at(t, row, mk);
    return p[0] == p[0] && p[1] == p[1] && p[2] == p[2];
}

/* The row nearest to u where marker mk of take t is visible (the earlier one on a tie);
 * false when it is visible nowhere. */
static bool nearest_visible(const tf_take *t, uint32_t mk, double u, double *ret) {
    double c = floor(u + 0.5);
    if (c < 0)
        c = 0;
    if (c > (double)t->n_frames - 1)
        c = (double)t->n_frames - 1;
    uint32_t r = (uint32_t)c;
    for (uint32_t s = 0; s < t->n_frames; s++) {
        if (s <= r && row_visible(t, r - s, mk)) {
            *ret = (double)(r - s);
            return true;
        }
        if (r + s < t->n_frames && row_visible(t, r + s, mk)) {
            *ret = (double)(r + s);
            return true;
        }
        if (s > r && r + s >= t->n_frames)
            break;
    }
    return false;
}

typedef struct cand {
    uint32_t mk;
    double key;  /* sort key, smaller first */
    double key2; /* tie break, smaller first */
} cand;

static int cand_cmp(const void *x, const void *y) {
    const cand *a = x, *b = y;
    if (a->key != b->key)
        return a->key < b->key ? -1 : 1;
    if (a->key2 != b->key2)
        return a->key2 < b->key2 ? -1 : 1;
    return a->mk < b->mk ? -1 : a->mk > b->mk;
}

/* The body's markers other than m that have a B marker, as candidates; returns the count
 * (0 when m itself has no B marker). */
static uint32_t body_candidates(const tf_fill_job *job, cand *out) {
    const tf_take *a = job->a;
    uint32_t m = job->marker;
    if (job->b_map[m] < 0 || (uint32_t)job->b_map[m] >= job->b->n_markers)
        return 0;
    uint32_t body = tf_take_body_of(a, m);
    uint32_t from = 0, to = a->n_markers;
    if (body < a->n_bodies) {
        from = a->bodies[body].first;
        to = from + a->bodies[body].count;
    }
    uint32_t n = 0;
    for (uint32_t i = from; i < to; i++) {
        int32_t bi = job->b_map[i];
        if (i == m || bi < 0 || (uint32_t)bi >= job->b->n_markers)
            continue;
        out[n].mk = i;
        out[n].key = out[n].key2 = 0;
        n++;
    }
    return n;
}

/* ---- The match ---- */

/* Fills the non-finite rows of an n x 3 series by linear interpolation between the finite
 * rows around them (held constant before the first and after the last). Returns the
 * number of finite rows; with none the series is left as it is. */
static size_t fill_rows(double *x, size_t n) {
    size_t good = 0;
    long last = -1;
    for (size_t r = 0; r < n; r++) {
        if (!isfinite(x[3 * r]) || !isfinite(x[3 * r + 1]) || !isfinite(x[3 * r + 2]))
            continue;
        good++;
        if (last < 0) {
            for (size_t q = 0; q < r; q++)
                memcpy(x + 3 * q, x + 3 * r, 3 * sizeof(double));
        } else if ((size_t)last + 1 < r) {
            double span = (double)(r - (size_t)last);
            for (size_t q = (size_t)last + 1; q < r; q++) {
                double u = (double)(q - (size_t)last) / span;
                for (int k = 0; k < 3; k++)
                    x[3 * q + k] = (1 - u) * x[3 * (size_t)last + k] + u * x[3 * r + k];
            }
        }
        last = (long)r;
    }
    if (last >= 0)
        for (size_t q = (size_t)last + 1; q < n; q++)
            memcpy(x + 3 * q, x + 3 * (size_t)last, 3 * sizeof(double));
    return good;
}

/* Marker mk of take t over rows from..to as block means of f rows (the last block may be
 * shorter; rows missing in the take are left out of their block's mean, and blocks with
 * no visible row are interpolated): ceil(n / f) rows of 3. f = 1 is the series itself
 * with its holes interpolated. Returns the number of blocks with a visible row. */
static size_t series_blocks(const tf_take *t, uint32_t mk, uint32_t from, uint32_t to,
                            size_t f, double *out) {
    size_t n = (size_t)(to - from) + 1, nb = (n + f - 1) / f;
    for (size_t k = 0; k < nb; k++) {
        double s[3] = {0, 0, 0};
        size_t cnt = 0;
        for (size_t r = k * f; r < (k + 1) * f && r < n; r++) {
            const float *p = tf_take_at(t, from + (uint32_t)r, mk);
            if (p[0] != p[0] || p[1] != p[1] || p[2] != p[2])
                continue;
            for (int x = 0; x < 3; x++)
                s[x] += p[x];
            cnt++;
        }
        for (int x = 0; x < 3; x++)
            out[3 * k + x] = cnt ? s[x] / (double)cnt : NAN;
    }
    return fill_rows(out, nb);
}

/* The match's features: each reference relative to the centroid of the references on the
 * same row, so the takes' global positions (where in the room, how far along a walkway)
 * do not matter: 3 nr doubles a row. With one reference that would be zero, so `centre`
 * (its mean over the take's rows in the match) is taken off instead. */
static void features(const double *const *ser, uint32_t nr, size_t n, const double *centre,
                     double *out) {
    size_t d = 3 * (size_t)nr;
    for (size_t r = 0; r < n; r++) {
        double c[3] = {centre[0], centre[1], centre[2]};
        if (nr > 1) {
            c[0] = c[1] = c[2] = 0;
            for (uint32_t q = 0; q < nr; q++)
                for (int k = 0; k < 3; k++)
                    c[k] += ser[q][3 * r + k] / (double)nr;
        }
        for (uint32_t q = 0; q < nr; q++)
            for (int k = 0; k < 3; k++)
                out[r * d + 3 * q + k] = ser[q][3 * r + k] - c[k];
    }
}

static void series_mean(const double *x, size_t n, double *ret) {
    ret[0] = ret[1] = ret[2] = 0;
    for (size_t r = 0; r < n; r++)
        for (int k = 0; k < 3; k++)
            ret[k] += x[3 * r + k] / (double)n;
}

/* Block means of f rows (the last block may be shorter): n rows of d -> ceil(n/f). */
static size_t decimate(const double *x, size_t n, size_t d, size_t f, double *out) {
    size_t nc = (n + f - 1) / f;
    for (size_t k = 0; k < nc; k++) {
        size_t lo = k * f, hi = lo + f < n ? lo + f : n;
        for (size_t c = 0; c < d; c++) {
            double s = 0;
            for (size_t r = lo; r < hi; r++)
                s += x[r * d + c];
            out[k * d + c] = s / (double)(hi - lo);
        }
    }
    return nc;
}

static inline double dist(const double *p, const double *q, size_t d) {
    double s = 0;
    for (size_t k = 0; k < d; k++) {
        double v = p[k] - q[k];
        s += v * v;
    }
    return sqrt(s);
}

/* The subsequence match of tf_dtw_subseq (steps (1,1), (1,2), (2,1), open begin and end,
 * every a row charged once, the same tie order), restricted to a band of b columns
 * lo[i]..hi[i] per a row. tf_dtw.h has no banded form of the subsequence match; this is
 * the refinement step of the coarse-to-fine search. Writes jmap[i] = the b row of a row
 * i and the path's cost. */
static int subseq_banded(const double *a, size_t n, const double *b, size_t d,
                         const size_t *lo, const size_t *hi, size_t *jmap, double *ret_cost) {
    /* Three rows of cumulative cost and two of local cost are enough for the recursion
     * (it looks back two rows); only the back-pointers are kept for every cell. */
    size_t *off = malloc((n + 1) * sizeof(*off));
    if (!off)
        return TF_E_NOMEM;
    size_t wmax = 0;
    off[0] = 0;
    for (size_t i = 0; i < n; i++) {
        size_t wi = hi[i] - lo[i] + 1;
        off[i + 1] = off[i] + wi;
        if (wi > wmax)
            wmax = wi;
    }
    double *ring = malloc(5 * wmax * sizeof(*ring));
    uint8_t *dir = malloc(off[n]);
    if (!ring || !dir) {
        free(off);
        free(ring);
        free(dir);
        return TF_E_NOMEM;
    }
#define IN(i, j) ((j) >= lo[i] && (j) <= hi[i])
#define DROW(i) (ring + ((i) % 3) * wmax)
#define CROW(i) (ring + (3 + (i) % 2) * wmax)
    for (size_t i = 0; i < n; i++) {
        const double *ai = a + i * d;
        double *D0 = DROW(i), *C0 = CROW(i);
        const double *D1 = i >= 1 ? DROW(i - 1) : NULL, *D2 = i >= 2 ? DROW(i - 2) : NULL;
        const double *C1 = i >= 1 ? CROW(i - 1) : NULL;
        uint8_t *dr = dir + off[i];
        for (size_t j = lo[i]; j <= hi[i]; j++) {
            size_t x = j - lo[i];
            double c = dist(ai, b + j * d, d);
            C0[x] = c;
            if (i == 0) {
                D0[x] = c;
                dr[x] = 0;
                continue;
            }
            double best = INFINITY;
            uint8_t bd = 0;
            if (j >= 1 && IN(i - 1, j - 1) && D1[j - 1 - lo[i - 1]] + c < best) {
                best = D1[j - 1 - lo[i - 1]] + c;
                bd = 1;
            }
            if (j >= 2 && IN(i - 1, j - 2) && D1[j - 2 - lo[i - 1]] + c < best) {
                best = D1[j - 2 - lo[i - 1]] + c;
                bd = 2;
            }
            if (i >= 2 && j >= 1 && IN(i - 2, j - 1) && D2[j - 1 - lo[i - 2]] < INFINITY) {
                double cm = IN(i - 1, j) ? C1[j - lo[i - 1]] : dist(a + (i - 1) * d, b + j * d, d);
                double v = D2[j - 1 - lo[i - 2]] + cm + c;
                if (v < best) {
                    best = v;
                    bd = 3;
                }
            }
            D0[x] = best;
            dr[x] = bd;
        }
    }
    const double *Dn = DROW(n - 1);
    size_t e = lo[n - 1];
    double best = INFINITY;
    for (size_t j = lo[n - 1]; j <= hi[n - 1]; j++)
        if (Dn[j - lo[n - 1]] < best) {
            best = Dn[j - lo[n - 1]];
            e = j;
        }
    int rc = 0;
    if (!(best < INFINITY)) {
        rc = TF_E_RANGE;
    } else {
        size_t i = n - 1, j = e;
        for (;;) {
            jmap[i] = j;
            if (i == 0)
                break;
            uint8_t bd = dir[off[i] + (j - lo[i])];
            if (bd == 1) {
                i -= 1;
                j -= 1;
            } else if (bd == 2) {
                i -= 1;
                j -= 2;
            } else if (bd == 3) {
                jmap[i - 1] = j;
                i -= 2;
                j -= 1;
            } else {
                rc = TF_E_RANGE; /* cannot happen: only row 0 starts a path */
                break;
            }
        }
        *ret_cost = best;
    }
#undef IN
#undef DROW
#undef CROW
    free(off);
    free(ring);
    free(dir);
    return rc;
}

/* Reference choice: among the candidates visible in A over the whole window, then those
 * visible on at least A_VISIBLE_MIN of its rows (real takes have holes everywhere; the
 * holes are interpolated over), and in at least 1 - B_MISSING_MAX of B's rows, the ones
 * whose B trajectory correlates best with m's (the paper's criterion, mean Pearson r over
 * x, y, z), ties and undefined r broken by the mean distance to m in B (nearer first). Correlated markers carry m's timing,
 * which is what the match needs; the per-row rigid fit picks its own neighbours. Both
 * scores are taken on at most SCORE_ROWS evenly spaced rows of B. */
static uint32_t choose_refs(const tf_fill_job *job, const uint8_t *exclude, uint32_t t0,
                            uint32_t t3, cand *cands, uint32_t nc, int *refs, uint32_t want,
                            double *scratch) {
    const tf_take *a = job->a, *b = job->b;
    uint32_t bm = (uint32_t)job->b_map[job->marker];
    uint32_t stride = b->n_frames / SCORE_ROWS + 1;
    size_t ns = (b->n_frames + stride - 1) / stride;
    double *sm = scratch, *si = scratch + 3 * ns;
    for (size_t r = 0; r < ns; r++) {
        const float *p = tf_take_at(b, (uint32_t)(r * stride), bm);
        for (int k = 0; k < 3; k++)
            sm[3 * r + k] = p[k];
    }
    uint32_t kept = 0;
    for (uint32_t c = 0; c < nc; c++) {
        uint32_t mk = cands[c].mk;
        if (exclude && exclude[mk])
            continue;
        uint32_t miss = 0;
        for (uint32_t f = t0; f <= t3; f++)
            miss += !row_visible(a, f, mk);
        if ((double)miss > (1.0 - A_VISIBLE_MIN) * (double)(t3 - t0 + 1))
            continue;
        uint32_t bi = (uint32_t)job->b_map[mk];
        double dsum = 0;
        size_t dn = 0;
        for (size_t r = 0; r < ns; r++) {
            const float *p = tf_take_at(b, (uint32_t)(r * stride), bi);
            double dd = 0;
            for (int k = 0; k < 3; k++) {
                si[3 * r + k] = p[k];
                dd += (si[3 * r + k] - sm[3 * r + k]) * (si[3 * r + k] - sm[3 * r + k]);
            }
            if (dd == dd) {
                dsum += sqrt(dd);
                dn++;
            }
        }
        double rr;
        if (tf_pearson_xyz(sm, si, ns, &rr) < 0)
            rr = -2;
        cands[kept].mk = mk;
        cands[kept].key = (miss ? 10.0 : 0.0) - rr; /* the fully visible first */
        cands[kept].key2 = dn ? dsum / (double)dn : INFINITY;
        kept++;
    }
    qsort(cands, kept, sizeof(*cands), cand_cmp);
    /* The solo take's holes are interpolated over; a reference mostly missing there would
     * be invented, so it is passed over. Counted on every 4th row: a fraction is enough. */
    uint32_t n = 0;
    for (uint32_t c = 0; c < kept && n < want; c++) {
        uint32_t bi = (uint32_t)job->b_map[cands[c].mk], miss = 0, seen = 0;
        for (uint32_t f = 0; f < b->n_frames; f += 4, seen++)
            miss += !row_visible(b, f, bi);
        if ((double)miss <= B_MISSING_MAX * seen)
            refs[n++] = (int)cands[c].mk;
    }
    return n;
}

/* Centroid of the references on one row of take t (B marker indices when in_b); false
 * when one of them is missing there. */
static bool ref_centroid(const tf_fill_job *job, const tf_take *t, bool in_b, uint32_t f,
                         const int *refs, uint32_t nr, double *c) {
    c[0] = c[1] = c[2] = 0;
    for (uint32_t q = 0; q < nr; q++) {
        uint32_t mk = in_b ? (uint32_t)job->b_map[refs[q]] : (uint32_t)refs[q];
        if (!row_visible(t, f, mk))
            return false;
        const float *p = tf_take_at(t, f, mk);
        for (int k = 0; k < 3; k++)
            c[k] += p[k] / (double)nr;
    }
    return true;
}

/* The rotation that turns B's posture into A's facing: the takes may face different
 * ways in the room, and the centroid-relative features keep the facing. It is the rigid
 * fit of the body's markers in B onto the same markers in A, each taken relative to the
 * references' centroid on its row, over the body's markers (not only the references,
 * which are often nearly collinear, one limb, leaving a roll about their line open).
 * Without row pairs (n_pairs 0) the two mean shapes are fitted: A's over the window, B's
 * over the whole take. With pairs (A row ra[k] matched to B row rb[k] by a first match)
 * every marker on every pair is a point, which is exact when the postures agree. The
 * result is the identity with fewer than 2 references or 3 usable points. `pts` holds
 * 6 * nc * max(1, n_pairs) doubles. */
static void shape_align(const tf_fill_job *job, const uint8_t *exclude, uint32_t t0,
                        uint32_t t3, const int *refs, uint32_t nr, const cand *cands,
                        uint32_t nc, const uint32_t *ra, const uint32_t *rb, size_t n_pairs,
                        double *pts, size_t *cnt, double *R) {
    memset(R, 0, 9 * sizeof(double));
    R[0] = R[4] = R[8] = 1.0;
    if (nr < 2 || nc == 0)
        return;
    const tf_take *a = job->a, *b = job->b;
    size_t np = 0;
    double *src = pts, *dst = pts + 3 * (size_t)nc * (n_pairs ? n_pairs : 1);
    if (n_pairs == 0) {
        /* Mean shapes, each marker over the sampled rows where it is visible, kept when
         * that is at least half of them in both takes. */
        double *mean[2] = {dst, src};
        for (int take = 0; take < 2; take++) {
            const tf_take *t = take ? b : a;
            uint32_t from = take ? 0 : t0, to = take ? b->n_frames - 1 : t3;
            uint32_t st = (to - from + 1) / SCORE_ROWS + 1;
            memset(mean[take], 0, 3 * (size_t)nc * sizeof(double));
            memset(cnt, 0, (size_t)nc * sizeof(size_t));
            size_t rows = 0;
            for (uint32_t f = from; f <= to; f += st) {
                double c[3];
                if (!ref_centroid(job, t, take, f, refs, nr, c))
                    continue;
                rows++;
                for (uint32_t i = 0; i < nc; i++) {
                    uint32_t mk = take ? (uint32_t)job->b_map[cands[i].mk] : cands[i].mk;
                    if (!row_visible(t, f, mk))
                        continue;
                    const float *p = tf_take_at(t, f, mk);
                    for (int k = 0; k < 3; k++)
                        mean[take][3 * i + k] += p[k] - c[k];
                    cnt[i]++;
                }
            }
            for (uint32_t i = 0; i < nc; i++) {
                bool keep = rows && 2 * cnt[i] >= rows && !(exclude && exclude[cands[i].mk]);
                for (int k = 0; k < 3; k++)
                    mean[take][3 * i + k] = keep ? mean[take][3 * i + k] / (double)cnt[i] : NAN;
            }
        }
        np = nc; /* non-finite pairs are skipped by the fit */
        for (uint32_t i = 0, used = 0; i < nc; i++) {
            used += isfinite(src[3 * i]) && isfinite(dst[3 * i]);
            if (i + 1 == nc && used < 3)
                return;
        }
    } else {
        for (size_t k = 0; k < n_pairs; k++) {
            double ca[3], cb[3];
            if (!ref_centroid(job, a, false, ra[k], refs, nr, ca) ||
                !ref_centroid(job, b, true, rb[k], refs, nr, cb))
                continue;
            for (uint32_t i = 0; i < nc; i++) {
                uint32_t mk = cands[i].mk, bi = (uint32_t)job->b_map[mk];
                if ((exclude && exclude[mk]) || !row_visible(a, ra[k], mk) ||
                    !row_visible(b, rb[k], bi))
                    continue;
                const float *p = tf_take_at(a, ra[k], mk), *q = tf_take_at(b, rb[k], bi);
                for (int x = 0; x < 3; x++) {
                    dst[3 * np + x] = p[x] - ca[x];
                    src[3 * np + x] = q[x] - cb[x];
                }
                np++;
            }
        }
        if (np < 3)
            return;
    }
    tf_xform x;
    if (tf_fit_xform(src, dst, NULL, np, TF_FIT_RIGID, &x) == 0)
        memcpy(R, x.R, sizeof(x.R));
}

/* Rows sampled along a path for the pair form of shape_align: A row t0 + ai, B row bj
 * for at most ALIGN_PAIRS evenly spaced entries of map (B row of A row t0 + i * step,
 * shifted by half a block). */
static size_t path_pairs(const double *map, size_t n, size_t step, uint32_t t0, uint32_t t3,
                         uint32_t b_last, uint32_t *ra, uint32_t *rb) {
    size_t st = n / ALIGN_PAIRS + 1, np = 0;
    double half = 0.5 * (double)(step - 1);
    for (size_t i = 0; i < n; i += st) {
        double u = (double)i * (double)step + half, v = map[i] * (double)step + half;
        uint32_t x = t0 + (uint32_t)floor(u + 0.5), y = (uint32_t)floor(v + 0.5);
        ra[np] = x > t3 ? t3 : x;
        rb[np] = y > b_last ? b_last : y;
        np++;
    }
    return np;
}

/* trace(P Q^T) = 1 + 2 cos(angle between the rotations P and Q). */
static double turn_cos(const double *P, const double *Q) {
    double tr = 0;
    for (int k = 0; k < 9; k++)
        tr += P[k] * Q[k];
    return tr;
}

static void rotate_features(double *f, size_t rows, uint32_t nr, const double *R) {
    for (size_t v = 0; v < rows * nr; v++) {
        double *p = f + 3 * v, x = p[0], y = p[1], z = p[2];
        for (int r = 0; r < 3; r++)
            p[r] = R[3 * r] * x + R[3 * r + 1] * y + R[3 * r + 2] * z;
    }
}

int tf_solo_warp_new(const tf_fill_job *job, const uint8_t *exclude, tf_solo_warp **ret,
                     char *why, size_t why_len) {
    const tf_take *a = job->a, *b = job->b;
    if (!b || !job->b_map || b->n_frames < 2) {
        say(why, why_len, "solo needs a solo take");
        return TF_E_ARG;
    }
    cand *cands = malloc((a->n_markers + 1) * sizeof(*cands));
    double *scratch = malloc(6 * ((size_t)SCORE_ROWS + 1) * sizeof(*scratch));
    if (!cands || !scratch) {
        free(cands);
        free(scratch);
        return TF_E_NOMEM;
    }
    uint32_t t0, t3;
    tf_fill_window(job, &t0, &t3);
    uint32_t want = job->p->n_refs ? job->p->n_refs : 4;
    if (want > MAX_REFS)
        want = MAX_REFS;
    int refs[MAX_REFS];
    uint32_t nc = body_candidates(job, cands);
    uint32_t nr = nc ? choose_refs(job, exclude, t0, t3, cands, nc, refs, want, scratch) : 0;
    /* choose_refs reorders and drops candidates: list the body again for the shape. */
    nc = body_candidates(job, cands);
    free(scratch);
    if (nc == 0) {
        free(cands);
        say(why, why_len, "solo: the marker or its body has no marker in the solo take");
        return TF_E_NOTFOUND;
    }
    if (nr == 0) {
        free(cands);
        say(why, why_len, "solo: no reference marker is visible over the whole window");
        return TF_E_NOTFOUND;
    }

    size_t n = (size_t)(t3 - t0) + 1, mb = b->n_frames, d = 3 * (size_t)nr;
    /* Decimation for the coarse search: enough that the query has about COARSE_ROWS
     * samples and the coarse matrix about COARSE_CELLS cells, at most DECIM_MAX, and
     * none for windows too short to decimate. */
    size_t f = n / COARSE_ROWS;
    size_t fc = (size_t)ceil(sqrt((double)n * (double)mb / COARSE_CELLS));
    if (fc > f)
        f = fc;
    if (f > DECIM_MAX)
        f = DECIM_MAX;
    if (f < 1 || n < 8 * f)
        f = 1;
    size_t nca = (n + f - 1) / f, ncb = (mb + f - 1) / f;

    tf_solo_warp *w = calloc(1, sizeof(*w));
    double *sa = malloc(3 * n * nr * sizeof(double));     /* A refs, full rate */
    double *sbc = malloc(3 * ncb * nr * sizeof(double));  /* B refs, coarse */
    double *fa = malloc(n * d * sizeof(double));
    double *ca = malloc(nca * d * sizeof(double));
    double *cb = malloc(ncb * d * sizeof(double));
    tf_dtw_pair *path = malloc(n * sizeof(*path));
    size_t *jmap = malloc(3 * n * sizeof(size_t));
    double *pts = malloc(6 * ((size_t)nc + 1) * ALIGN_PAIRS * sizeof(double));
    size_t *cnt = malloc(((size_t)nc + 1) * sizeof(size_t));
    double *sbr = NULL, *fbr = NULL;
    int rc = 0;
    tf_dtw_ws ws;
    tf_dtw_ws_init(&ws);
    tf_smooth_ws sws;
    tf_smooth_ws_init(&sws);
    if (!w || !sa || !sbc || !fa || !ca || !cb || !path || !jmap || !pts || !cnt) {
        rc = TF_E_NOMEM;
        goto out;
    }
    w->map = malloc(n * sizeof(double));
    if (!w->map) {
        rc = TF_E_NOMEM;
        goto out;
    }
    const double *pa[MAX_REFS], *pb[MAX_REFS];
    for (uint32_t q = 0; q < nr; q++) {
        pa[q] = sa + 3 * n * q;
        pb[q] = sbc + 3 * ncb * q;
        series_blocks(a, (uint32_t)refs[q], t0, t3, 1, sa + 3 * n * q);
        if (series_blocks(b, (uint32_t)job->b_map[refs[q]], 0, b->n_frames - 1, f,
                          sbc + 3 * ncb * q) == 0) {
            rc = TF_E_NOTFOUND;
            say(why, why_len, "solo: a reference marker is never visible in the solo take");
            goto out;
        }
        w->refs[q] = refs[q];
    }
    w->n_refs = nr;
    double centre_a[3], centre_b[3];
    series_mean(pa[0], n, centre_a);
    series_mean(pb[0], ncb, centre_b);
    features(pa, nr, n, centre_a, fa);
    double R[9];
    shape_align(job, exclude, t0, t3, refs, nr, cands, nc, NULL, NULL, 0, pts, cnt, R);
    features(pb, nr, ncb, centre_b, cb);
    rotate_features(cb, ncb, nr, R);

    /* Coarse search on block means over the whole solo take, then the facing refitted on
     * the rows it matched, then the exact match in a band around the coarse path. Short windows against short takes go straight to
     * the exact search (run again when the refitted facing turned noticeably). */
    w->decim = (uint32_t)f;
    /* Pruning against the seeded best match only: on the coarse matrices here (at most
     * about COARSE_CELLS cells) computing LB_Kim and LB_Keogh per start cost more than
     * they saved (measured: 1 s gap, 60 s solo take at 120 Hz, 2.9 ms with all three,
     * 2.5 ms with pruning alone; the match is the same bit for bit either way). */
    tf_dtw_subseq_opts opts = {TF_DTW_PRUNE, 0};
    tf_dtw_result res;
    double total = 0, R1[9];
    uint32_t ra[ALIGN_PAIRS + 1], rb[ALIGN_PAIRS + 1];
    if (f == 1) {
        rc = tf_dtw_subseq(&ws, fa, n, cb, ncb, d, &opts, path, n, &res);
        if (rc < 0)
            goto range;
        total = res.cost;
        rc = tf_dtw_path_map(path, n, n, 0.0, NULL, w->map);
        if (rc < 0)
            goto out;
        size_t np = path_pairs(w->map, n, 1, t0, t3, (uint32_t)mb - 1, ra, rb);
        shape_align(job, exclude, t0, t3, refs, nr, cands, nc, ra, rb, np, pts, cnt, R1);
        if (turn_cos(R, R1) < 1 + 2 * cos(ALIGN_REDO_RAD)) {
            features(pb, nr, ncb, centre_b, cb);
            rotate_features(cb, ncb, nr, R1);
            rc = tf_dtw_subseq(&ws, fa, n, cb, ncb, d, &opts, path, n, &res);
            if (rc < 0)
                goto range;
            total = res.cost;
        }
    } else {
        decimate(fa, n, d, f, ca);
        rc = tf_dtw_subseq(&ws, ca, nca, cb, ncb, d, &opts, path, nca, &res);
        if (rc < 0)
            goto range;
        double *cmap = w->map; /* borrowed: nca <= n */
        rc = tf_dtw_path_map(path, nca, nca, 0.0, NULL, cmap);
        if (rc < 0)
            goto out;
        size_t np = path_pairs(cmap, nca, f, t0, t3, (uint32_t)mb - 1, ra, rb);
        shape_align(job, exclude, t0, t3, refs, nr, cands, nc, ra, rb, np, pts, cnt, R1);
        size_t *lo = jmap + n, *hi = jmap + 2 * n;
        size_t half = f + 3, jlo = mb, jhi = 0;
        for (size_t i = 0; i < n; i++) {
            double u = ((double)i - 0.5 * (double)(f - 1)) / (double)f;
            if (u < 0)
                u = 0;
            if (u > (double)(nca - 1))
                u = (double)(nca - 1);
            size_t k = (size_t)u;
            double fr = u - (double)k;
            double cj = k + 1 < nca ? (1 - fr) * cmap[k] + fr * cmap[k + 1] : cmap[k];
            double c = cj * (double)f + 0.5 * (double)(f - 1);
            double l = floor(c) - (double)half, h = ceil(c) + (double)half;
            lo[i] = l < 0 ? 0 : (size_t)l;
            hi[i] = h > (double)(mb - 1) ? mb - 1 : (size_t)h;
            if (lo[i] > hi[i])
                lo[i] = hi[i];
            if (lo[i] < jlo)
                jlo = lo[i];
            if (hi[i] > jhi)
                jhi = hi[i];
        }
        /* Full-rate B features over the band's rows only. */
        size_t nr_rows = jhi - jlo + 1;
        sbr = malloc(3 * nr_rows * nr * sizeof(double));
        fbr = malloc(nr_rows * d * sizeof(double));
        if (!sbr || !fbr) {
            rc = TF_E_NOMEM;
            goto out;
        }
        for (uint32_t q = 0; q < nr; q++) {
            series_blocks(b, (uint32_t)job->b_map[refs[q]], (uint32_t)jlo, (uint32_t)jhi, 1,
                          sbr + 3 * nr_rows * q);
            pb[q] = sbr + 3 * nr_rows * q;
        }
        features(pb, nr, nr_rows, centre_b, fbr);
        rotate_features(fbr, nr_rows, nr, R1);
        for (size_t i = 0; i < n; i++) {
            lo[i] -= jlo;
            hi[i] -= jlo;
        }
        rc = subseq_banded(fa, n, fbr, d, lo, hi, jmap, &total);
        if (rc < 0)
            goto range;
        /* The facing once more, on rows paired at the full rate (the coarse pairs are
         * off by up to half a block), and the band match again with it. */
        for (size_t i = 0; i < n; i++)
            w->map[i] = (double)(jmap[i] + jlo);
        np = path_pairs(w->map, n, 1, t0, t3, (uint32_t)mb - 1, ra, rb);
        double R2[9];
        shape_align(job, exclude, t0, t3, refs, nr, cands, nc, ra, rb, np, pts, cnt, R2);
        if (turn_cos(R1, R2) < 1 + 2 * cos(ALIGN_REDO_RAD)) {
            features(pb, nr, nr_rows, centre_b, fbr);
            rotate_features(fbr, nr_rows, nr, R2);
            rc = subseq_banded(fa, n, fbr, d, lo, hi, jmap, &total);
            if (rc < 0)
                goto range;
        }
        for (size_t i = 0; i < n; i++) {
            path[i].i = i;
            path[i].j = jmap[i] + jlo;
        }
    }
    /* The path's steps are 0, 1 or 2 B rows a row; smoothing over about two frames
     * turns that staircase into a tempo. */
    rc = tf_dtw_path_map(path, n, n, MAP_SIGMA, &sws, w->map);
    if (rc < 0)
        goto out;
    w->t0 = t0;
    w->t3 = t3;
    w->cost = total / (double)n;
    goto out;
range:
    if (rc == TF_E_RANGE)
        say(why, why_len, "solo: the solo take is too short to hold the window");
out:
    tf_dtw_ws_done(&ws);
    tf_smooth_ws_done(&sws);
    free(sa);
    free(sbc);
    free(fa);
    free(ca);
    free(cb);
    free(path);
    free(jmap);
    free(sbr);
    free(fbr);
    free(pts);
    free(cnt);
    free(cands);
    if (rc < 0) {
        tf_solo_warp_free(w);
        return rc;
    }
    *ret = w;
    return 0;
}

/* ---- The per-row local rigid fit ---- */

/* Rigidity of each candidate with m: the spread (standard deviation) of its distance to
 * m, pooled over A's window rows outside the gap and B's rows where both are visible
 * (at most SCORE_ROWS of each, evenly spaced). Candidates seen together with m fewer
 * than 3 times rank last. */
static void rank_rigid(const tf_fill_job *job, uint32_t t0, uint32_t t3, cand *cands,
                       uint32_t nc) {
    const tf_take *a = job->a, *b = job->b;
    uint32_t m = job->marker, bm = (uint32_t)job->b_map[m];
    uint32_t sa = (t3 - t0 + 1) / SCORE_ROWS + 1, sb = b->n_frames / SCORE_ROWS + 1;
    for (uint32_t c = 0; c < nc; c++) {
        uint32_t mk = cands[c].mk, bi = (uint32_t)job->b_map[mk];
        double ss = 0, mean_all = 0;
        size_t cnt = 0;
        for (int take = 0; take < 2; take++) {
            const tf_take *t = take ? b : a;
            uint32_t pm = take ? bm : m, pi = take ? bi : mk;
            uint32_t from = take ? 0 : t0, to = take ? b->n_frames - 1 : t3;
            uint32_t st = take ? sb : sa;
            double s1 = 0, s2 = 0;
            size_t k = 0;
            for (uint32_t f = from; f <= to; f += st) {
                if (!take && f >= job->t1 && f <= job->t2)
                    continue;
                const float *p = tf_take_at(t, f, pm), *q = tf_take_at(t, f, pi);
                double dd = 0;
                for (int x = 0; x < 3; x++)
                    dd += ((double)p[x] - q[x]) * ((double)p[x] - q[x]);
                if (dd != dd)
                    continue;
                double dv = sqrt(dd);
                s1 += dv;
                s2 += dv * dv;
                k++;
            }
            if (k) {
                double mu = s1 / (double)k;
                double v = s2 - (double)k * mu * mu;
                ss += v > 0 ? v : 0;
                mean_all += s1;
                cnt += k;
            }
        }
        cands[c].key = cnt >= 3 ? sqrt(ss / (double)cnt) : UNKNOWN_SPREAD_MM / tf_units_to_mm(a->units);
        cands[c].key2 = cnt ? mean_all / (double)cnt : INFINITY;
    }
    qsort(cands, nc, sizeof(*cands), cand_cmp);
}

int tf_solo_fill_warped(const tf_fill_job *job, const tf_solo_warp *w, double *out,
                        tf_fill_report *rep) {
    const tf_take *a = job->a, *b = job->b;
    uint32_t m = job->marker;
    if (!w || w->t0 + 1 > job->t1 || job->t2 + 1 > w->t3) {
        snprintf(rep->why, sizeof(rep->why), "solo: the warp does not cover the span");
        return TF_E_ARG;
    }
    cand *cands = malloc((a->n_markers + 1) * sizeof(*cands));
    if (!cands)
        return TF_E_NOMEM;
    uint32_t nc = body_candidates(job, cands);
    if (nc == 0) {
        free(cands);
        snprintf(rep->why, sizeof(rep->why),
                 "solo: the marker or its body has no marker in the solo take");
        return TF_E_NOTFOUND;
    }
    rank_rigid(job, w->t0, w->t3, cands, nc);
    uint32_t want = job->p->n_neighbours < 3 ? 3 : job->p->n_neighbours;
    want *= NEIGHBOUR_FACTOR;
    size_t rows = (size_t)(job->t2 - job->t1) + 3;
    size_t cap = nc > want ? want : nc;
    double *src = malloc(3 * (cap + 1) * sizeof(double));
    double *dst = malloc(3 * (cap + 1) * sizeof(double));
    double *bm = malloc(3 * rows * sizeof(double)); /* B_m(t') per row */
    tf_xform *xf = malloc(rows * sizeof(*xf));
    uint8_t *ok = malloc(rows);
    double *wts = malloc((cap + 1) * sizeof(double));
    /* The floor under the spread in the weights: half a millimetre, about the noise of a
     * marker, so a neighbour that happens to be perfectly rigid does not take all the
     * weight. */
    double floor2 = RIGID_FLOOR_MM / tf_units_to_mm(a->units);
    floor2 *= floor2;
    int rc = 0;
    if (!src || !dst || !bm || !xf || !ok || !wts) {
        rc = TF_E_NOMEM;
        goto done;
    }
    uint32_t bmk = (uint32_t)job->b_map[m];
    double res2 = 0;
    size_t n_ok = 0, n_fit = 0;
    for (size_t r = 0; r < rows; r++) {
        uint32_t t = job->t1 - 1 + (uint32_t)r;
        double tp = w->map[t - w->t0];
        ok[r] = 0;
        if (!at_frac(b, bmk, tp, bm + 3 * r)) {
            /* m is missing in B at t': the nearest B row where it is visible stands in,
             * neighbours read on that row too, so the rigid fit carries m from the pose
             * there to A's pose at t. */
            if (!nearest_visible(b, bmk, tp, &tp) || !at_frac(b, bmk, tp, bm + 3 * r)) {
                rc = TF_E_NOTFOUND;
                snprintf(rep->why, sizeof(rep->why),
                         "solo: the marker is never visible in the solo take");
                goto done;
            }
        }
        size_t k = 0;
        for (uint32_t c = 0; c < nc && k < cap; c++) {
            uint32_t mk = cands[c].mk;
            if (!row_visible(a, t, mk))
                continue;
            if (!at_frac(b, (uint32_t)job->b_map[mk], tp, src + 3 * k))
                continue;
            const float *p = tf_take_at(a, t, mk);
            for (int x = 0; x < 3; x++)
                dst[3 * k + x] = p[x];
            wts[k] = 1.0 / (cands[c].key * cands[c].key + floor2);
            k++;
        }
        if (k >= 3 && tf_fit_xform(src, dst, wts, k, TF_FIT_RIGID, &xf[r]) == 0) {
            ok[r] = 1;
            n_ok++;
            n_fit++;
            res2 += xf[r].rms * xf[r].rms;
        } else if (k >= 1 && tf_fit_xform(src, dst, NULL, k, TF_FIT_TRANSLATION, &xf[r]) == 0) {
            /* Too few neighbours for a rotation: keep the translation in case no row of
             * the span has a full fit. */
            ok[r] = 2;
        }
    }
    if (n_ok == 0) {
        for (size_t r = 0; r < rows; r++)
            if (ok[r] == 2) {
                ok[r] = 1;
                n_ok++;
            }
    }
    if (n_ok == 0) {
        rc = TF_E_NOTFOUND;
        snprintf(rep->why, sizeof(rep->why),
                 "solo: no neighbour of the marker is visible anywhere in the span");
        goto done;
    }
    /* Rows without a fit of their own borrow the nearest row's transform (the earlier
     * one on a tie): the nearest fitted row before each row, then after it. */
    size_t *near = malloc(rows * sizeof(*near));
    if (!near) {
        rc = TF_E_NOMEM;
        goto done;
    }
    for (size_t r = 0, last = SIZE_MAX; r < rows; r++) {
        if (ok[r] == 1)
            last = r;
        near[r] = last;
    }
    for (size_t r = rows, next = SIZE_MAX; r-- > 0;) {
        if (ok[r] == 1)
            next = r;
        if (next != SIZE_MAX && (near[r] == SIZE_MAX || next - r < r - near[r]))
            near[r] = next;
    }
    for (size_t r = 0; r < rows; r++)
        if (ok[r] != 1)
            xf[r] = xf[near[r]];
    free(near);
    for (size_t r = 0; r < rows; r++)
        tf_xform_apply(&xf[r], bm + 3 * r, 1, out + 3 * r);
    rep->n_refs = w->n_refs;
    for (uint32_t q = 0; q < 8; q++)
        rep->refs[q] = q < w->n_refs ? w->refs[q] : -1;
    rep->t0 = w->t0;
    rep->t3 = w->t3;
    rep->b_t0 = w->map[0];
    rep->b_t3 = w->map[w->t3 - w->t0];
    rep->residual = n_fit ? sqrt(res2 / (double)n_fit) : NAN;
    snprintf(rep->why, sizeof(rep->why),
             "solo: %u references, A rows %u..%u matched to B rows %.1f..%.1f, "
             "local fit residual %.2g %s over %zu of %zu rows",
             (unsigned)w->n_refs, (unsigned)w->t0, (unsigned)w->t3, rep->b_t0, rep->b_t3,
             rep->residual, a->units, n_fit, rows);
done:
    free(cands);
    free(src);
    free(dst);
    free(bm);
    free(xf);
    free(ok);
    free(wts);
    return rc;
}

int tf_fill_solo(const tf_fill_job *job, double *out, tf_fill_report *rep) {
    tf_fill_report local;
    if (!rep) {
        memset(&local, 0, sizeof(local));
        rep = &local;
    }
    if (!job || !job->a || !job->p || job->marker >= job->a->n_markers) {
        snprintf(rep->why, sizeof(rep->why), "solo: no job");
        return TF_E_ARG;
    }
    tf_solo_warp *w = NULL;
    int rc = tf_solo_warp_new(job, NULL, &w, rep->why, sizeof(rep->why));
    if (rc < 0)
        return rc;
    rc = tf_solo_fill_warped(job, w, out, rep);
    tf_solo_warp_free(w);
    return rc;
}
