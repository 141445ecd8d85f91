/* DTW forms: classic and banded with path, subsequence with slope constraints and exact
 * lower-bound pruning, multivariate cost, path to mapping. */
#include "tf_dtw.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"

/* Sizes above this are refused so row and column products stay inside 63 bits. */
#define TF_DTW_MAX_LEN ((size_t)1 << 31)

/* Back-pointer codes. Classic: 1 diagonal, 2 from (i-1,j), 3 from (i,j-1). Subsequence:
 * 1 step (1,1), 2 step (1,2), 3 step (2,1). 0 marks a path's first cell. */
enum { DIR_START = 0, DIR_1 = 1, DIR_2 = 2, DIR_3 = 3 };

void tf_dtw_ws_init(tf_dtw_ws *ws) { memset(ws, 0, sizeof(*ws)); }

void tf_dtw_ws_done(tf_dtw_ws *ws) {
    if (!ws)
        return;
    free(ws->rows);
    free(ws->dirs);
    free(ws->ranges);
    size_t keep = ws->max_bytes;
    memset(ws, 0, sizeof(*ws));
    ws->max_bytes = keep;
}

/* Replaces a buffer by one of at least `need` bytes (contents not kept). */
static int regrow(void **p, size_t *cap, size_t need) {
    if (need <= *cap)
        return 0;
    void *q = malloc(need);
    if (!q)
        return TF_E_NOMEM;
    free(*p);
    *p = q;
    *cap = need;
    return 0;
}

/* Makes room for rows_bytes, dirs_bytes and ranges_n size_t's at once, after checking the
 * total against max_bytes, so a refused call allocates nothing. */
static int ws_reserve(tf_dtw_ws *ws, size_t rows_bytes, size_t dirs_bytes, size_t ranges_n) {
    if (ranges_n > SIZE_MAX / sizeof(size_t))
        return TF_E_RANGE;
    size_t rb = rows_bytes > ws->rows_cap ? rows_bytes : ws->rows_cap;
    size_t db = dirs_bytes > ws->dirs_cap ? dirs_bytes : ws->dirs_cap;
    size_t gb = ranges_n * sizeof(size_t);
    size_t gc = ws->ranges_cap * sizeof(size_t);
    gb = gb > gc ? gb : gc;
    if (rb > SIZE_MAX - db || rb + db > SIZE_MAX - gb)
        return TF_E_RANGE;
    if (ws->max_bytes && rb + db + gb > ws->max_bytes)
        return TF_E_RANGE;
    void *d = ws->dirs;
    int rc = regrow(&ws->rows, &ws->rows_cap, rows_bytes);
    if (rc == 0)
        rc = regrow(&d, &ws->dirs_cap, dirs_bytes);
    ws->dirs = d;
    if (rc == 0) {
        void *g = ws->ranges;
        size_t cap = ws->ranges_cap * sizeof(size_t);
        rc = regrow(&g, &cap, ranges_n * sizeof(size_t));
        ws->ranges = g;
        ws->ranges_cap = cap / sizeof(size_t);
    }
    return rc;
}

/* Adds count elements of size elem to a byte total, failing on overflow. */
static int add_bytes(size_t *total, size_t count, size_t elem) {
    if (count > SIZE_MAX / elem || *total > SIZE_MAX - count * elem)
        return TF_E_RANGE;
    *total += count * elem;
    return 0;
}

static inline double cost(const double *p, const double *q, size_t d) {
    if (d == 1)
        return fabs(p[0] - q[0]);
    double s = 0.0;
    for (size_t k = 0; k < d; k++) {
        double t = p[k] - q[k];
        s += t * t;
    }
    return sqrt(s);
}

static int check_series(const double *x, size_t n, size_t d) {
    if (!x || n == 0)
        return TF_E_ARG;
    if (n > TF_DTW_MAX_LEN || n > SIZE_MAX / sizeof(double) / d)
        return TF_E_RANGE;
    for (size_t i = 0; i < n * d; i++)
        if (!isfinite(x[i]))
            return TF_E_ARG;
    return 0;
}

static void reverse_path(tf_dtw_pair *p, size_t len) {
    for (size_t i = 0, j = len - 1; i < j; i++, j--) {
        tf_dtw_pair t = p[i];
        p[i] = p[j];
        p[j] = t;
    }
}

/* ---- Classic DTW ---- */

/* Row i's allowed columns [*lo, *hi] (empty when lo > hi) for the band rule in tf_dtw.h. */
static void band_row(size_t i, size_t n, size_t m, size_t band, size_t *lo, size_t *hi) {
    if (band == TF_DTW_NO_BAND || n == 1 || m == 1 || band >= (n > m ? n : m)) {
        *lo = 0;
        *hi = m - 1;
        return;
    }
    long long nn = (long long)n - 1, mm = (long long)m - 1;
    long long w = (long long)band * (nn > mm ? nn : mm);
    long long c = (long long)i * mm;
    long long l = c - w, h = (c + w) / nn;
    *lo = l <= 0 ? 0 : (size_t)((l + nn - 1) / nn);
    *hi = h > mm ? (size_t)mm : (size_t)h;
}

int tf_dtw(tf_dtw_ws *ws, const double *a, size_t n, const double *b, size_t m, size_t d,
           size_t band, tf_dtw_pair *path, size_t path_cap, tf_dtw_result *ret) {
    if (!ws || !ret || d == 0)
        return TF_E_ARG;
    int rc = check_series(a, n, d);
    if (rc == 0)
        rc = check_series(b, m, d);
    if (rc < 0)
        return rc;
    if (path && path_cap < n + m - 1)
        return TF_E_NOSPACE;

    /* Cells in the band, for the back-pointers; each row's range is recomputed on demand
     * and its offset kept in ranges[]. */
    size_t ncells = 0;
    for (size_t i = 0; i < n; i++) {
        size_t lo, hi;
        band_row(i, n, m, band, &lo, &hi);
        if (lo <= hi) {
            if (ncells > SIZE_MAX - (hi - lo + 1))
                return TF_E_RANGE;
            ncells += hi - lo + 1;
        }
    }
    size_t rows_bytes = 0;
    rc = add_bytes(&rows_bytes, 2 * (m + 1), sizeof(double));
    if (rc < 0)
        return rc;
    rc = ws_reserve(ws, rows_bytes, path ? ncells : 0, path ? n + 1 : 0);
    if (rc < 0)
        return rc;

    /* Two rows with one cell of padding in front. The band's ends never move left, so a
     * row's cells right of its range are still +inf from the start and only the cell just
     * left of it needs clearing; then every read is a plain load. */
    double *prev = (double *)ws->rows + 1, *cur = prev + m + 1;
    for (long long j = -1; j < (long long)m; j++)
        prev[j] = cur[j] = INFINITY;
    size_t off = 0, lo = 0, hi = 0;
    for (size_t i = 0; i < n; i++) {
        band_row(i, n, m, band, &lo, &hi);
        if (path)
            ws->ranges[i] = off;
        if (lo > hi) {
            /* An empty row: no path crosses it. */
            return TF_E_RANGE;
        }
        cur[(long long)lo - 1] = INFINITY;
        const double *ai = a + i * d;
        uint8_t *dirs = path ? ws->dirs + off - lo : NULL;
        size_t j = lo;
        if (i == 0) {
            /* Row 0: only (0,0) starts, the rest come from the left. */
            cur[0] = cost(ai, b, d);
            if (dirs)
                dirs[0] = DIR_START;
            for (j = 1; j <= hi; j++) {
                cur[j] = cur[j - 1] + cost(ai, b + j * d, d);
                if (dirs)
                    dirs[j] = DIR_3;
            }
        }
        for (; j <= hi; j++) {
            double c = cost(ai, b + j * d, d);
            /* The row's serial chain runs through cur[j-1] only: diagonal and up are
             * combined first, off that chain, and the selects are branch-free since the
             * comparisons depend on the data. */
            double du = prev[(long long)j - 1], up = prev[j];
            int dir = up < du ? DIR_2 : DIR_1;
            du = up < du ? up : du;
            double left = cur[(long long)j - 1];
            dir = left < du ? DIR_3 : dir;
            cur[j] = (left < du ? left : du) + c;
            if (dirs)
                dirs[j] = (uint8_t)dir;
        }
        off += hi - lo + 1;
        double *t = prev;
        prev = cur;
        cur = t;
    }
    if (path)
        ws->ranges[n] = off;
    if (!isfinite(prev[m - 1]))
        return TF_E_RANGE; /* the band holds no path */

    tf_dtw_result r = {prev[m - 1], 0, m - 1, 0, ncells};
    if (path) {
        size_t i = n - 1, j = m - 1, len = 0;
        for (;;) {
            path[len].i = i;
            path[len].j = j;
            len++;
            band_row(i, n, m, band, &lo, &hi);
            int dir = ws->dirs[ws->ranges[i] + (j - lo)];
            if (dir == DIR_START)
                break;
            if (dir == DIR_1) {
                i--;
                j--;
            } else if (dir == DIR_2) {
                i--;
            } else {
                j--;
            }
        }
        reverse_path(path, len);
        r.path_len = len;
    }
    *ret = r;
    return 0;
}

/* ---- Subsequence DTW ---- */

/* Sliding minimum (or maximum) of v[j * stride] over j in [s + lo_off, s + hi_off] clipped
 * to 0..m-1, for every s in 0..m-1; an empty window gives +inf (-inf for the maximum).
 * dq holds m indices. Both window ends move right with s, so a monotone deque does it in
 * O(m). */
static void sliding_extreme(const double *v, size_t stride, size_t m, long long lo_off,
                            long long hi_off, int want_max, double *out, size_t *dq) {
    size_t head = 0, tail = 0;
    long long next = 0, last = (long long)m - 1;
    for (size_t s = 0; s < m; s++) {
        long long L = (long long)s + lo_off, H = (long long)s + hi_off;
        if (L < 0)
            L = 0;
        if (H > last)
            H = last;
        if (L > H) {
            out[s] = want_max ? -INFINITY : INFINITY;
            continue;
        }
        for (; next <= H; next++) {
            double x = v[(size_t)next * stride];
            while (tail > head &&
                   (want_max ? v[dq[tail - 1] * stride] <= x : v[dq[tail - 1] * stride] >= x))
                tail--;
            dq[tail++] = (size_t)next;
        }
        while ((long long)dq[head] < L)
            head++;
        out[s] = v[dq[head] * stride];
    }
}

/* Scratch arrays of the subsequence search, carved from ws->rows. Rows rotate by i mod 3.
 * D, S and C have two cells of padding before index 0 (always +inf / NaN) so j-1 and j-2
 * need no test. A row's live cells (finite D) are kept as sorted runs, and the cells it
 * evaluated as sorted intervals (cand), so pruned regions cost nothing and a buffer is
 * reset over exactly what it wrote. */
typedef struct subseq_mem {
    double *D[3];    /* cost of the best path into (i, j) */
    double *C[3];    /* local cost c(i, j) where it was computed, NaN elsewhere */
    size_t *S[3];    /* start column of that path */
    size_t *runs[3]; /* live runs as (lo, hi) pairs */
    size_t *cand[3]; /* evaluated intervals as (lo, hi) pairs */
    size_t nruns[3], ncand[3];
    double *lb, *t1, *t3; /* per-start bound, Kim scratch, cheapest last cell */
    size_t *dq;
} subseq_mem;

/* LB_Kim for every start into mem->lb: c(0,s), the cheaper of c(1,s+1) and c(1,s+2), and
 * the cheapest c(n-1,e) over the ends s can reach (kept apart in mem->t3, LB_Keogh reuses
 * it). Starts no end can follow get +inf. */
static void kim_bounds(const double *a, size_t n, const double *b, size_t m, size_t d,
                       subseq_mem *mem) {
    double *lb = mem->lb, *endc = mem->t1, *endmin = mem->t3;
    long long endlo = (long long)(n / 2), endhi = 2 * ((long long)n - 1);
    for (size_t s = 0; s < m; s++)
        endc[s] = cost(a + (n - 1) * d, b + s * d, d);
    if (n >= 3)
        sliding_extreme(endc, 1, m, endlo, endhi, 0, endmin, mem->dq);
    for (size_t s = 0; s < m; s++) {
        double v = cost(a, b + s * d, d);
        if (n >= 2) {
            double c1 = s + 1 < m ? cost(a + d, b + (s + 1) * d, d) : INFINITY;
            double c2 = s + 2 < m ? cost(a + d, b + (s + 2) * d, d) : INFINITY;
            v += c1 < c2 ? c1 : c2;
        }
        if (n >= 3)
            v += endmin[s];
        else
            endmin[s] = 0.0;
        if ((long long)s + endlo > (long long)m - 1)
            v = INFINITY;
        lb[s] = v;
    }
}

/* LB_Keogh for one start: rows 0..r of a against the per-dimension envelope of b over
 * [s + ceil(i/2), s + 2i], the cells those rows can meet (also as the middle of a (2,1)
 * step), plus `tail` (the last row's bound, 0 when it is among rows 0..r). Stops as soon
 * as the sum exceeds limit (early abandoning). dq holds 4 d (r + 1) indices: a min and a
 * max deque per dimension, each index pushed once. */
static double keogh_start(const double *a, const double *b, size_t m, size_t d, size_t s,
                          size_t r, double tail, double limit, size_t *dq) {
    size_t cap = 2 * r + 2;
    size_t *hd = dq + 2 * d * cap; /* head and tail of the 2 d deques */
    for (size_t q = 0; q < 2 * d; q++)
        hd[2 * q] = hd[2 * q + 1] = 0;
    double sum = tail;
    size_t next = s;
    for (size_t i = 0; i <= r; i++) {
        size_t L = s + (i + 1) / 2, R = s + 2 * i;
        if (R > m - 1)
            R = m - 1;
        for (; next <= R; next++) {
            for (size_t k = 0; k < d; k++) {
                double x = b[next * d + k];
                size_t *mn = dq + (2 * k) * cap, *mx = dq + (2 * k + 1) * cap;
                size_t *hmn = hd + 4 * k, *hmx = hd + 4 * k + 2;
                while (hmn[1] > hmn[0] && b[mn[hmn[1] - 1] * d + k] >= x)
                    hmn[1]--;
                mn[hmn[1]++] = next;
                while (hmx[1] > hmx[0] && b[mx[hmx[1] - 1] * d + k] <= x)
                    hmx[1]--;
                mx[hmx[1]++] = next;
            }
        }
        double acc = 0.0;
        for (size_t k = 0; k < d; k++) {
            size_t *mn = dq + (2 * k) * cap, *mx = dq + (2 * k + 1) * cap;
            size_t *hmn = hd + 4 * k, *hmx = hd + 4 * k + 2;
            while (mn[hmn[0]] < L)
                hmn[0]++;
            while (mx[hmx[0]] < L)
                hmx[0]++;
            double p = a[i * d + k], lo = b[mn[hmn[0]] * d + k], hi = b[mx[hmx[0]] * d + k];
            double t = p < lo ? lo - p : (p > hi ? p - hi : 0.0);
            acc += d == 1 ? t : t * t;
        }
        sum += d == 1 ? acc : sqrt(acc);
        if (sum > limit)
            break;
    }
    return sum;
}

/* Cost of the path a[i] -> b[s + ceil(i p / q)], a valid step sequence for 1/2 <= p/q
 * <= 2; +inf when it runs off b. */
static double ratio_path_cost(const double *a, size_t n, const double *b, size_t m, size_t d,
                              size_t s, size_t p, size_t q) {
    if (s + ((n - 1) * p + q - 1) / q > m - 1)
        return INFINITY;
    double sum = 0.0;
    for (size_t i = 0; i < n; i++)
        sum += cost(a + i * d, b + (s + (i * p + q - 1) / q) * d, d);
    return sum;
}

/* Cost of a greedy path from (0, s): the cheapest next step per a sample, among the ones
 * that still leave room for the rest of a in b. */
static double greedy_path_cost(const double *a, size_t n, const double *b, size_t m, size_t d,
                               size_t s) {
    if (s + n / 2 > m - 1)
        return INFINITY;
    double sum = cost(a, b + s * d, d);
    size_t i = 0, j = s;
    while (i < n - 1) {
        size_t rest1 = n - 1 - (i + 1); /* rows left after a one-row step */
        double best = INFINITY, add = 0.0;
        int pick = 0;
        if (j + 1 + (rest1 + 1) / 2 <= m - 1) {
            double c = cost(a + (i + 1) * d, b + (j + 1) * d, d);
            best = c;
            add = c;
            pick = 1;
        }
        if (j + 2 + (rest1 + 1) / 2 <= m - 1) {
            double c = cost(a + (i + 1) * d, b + (j + 2) * d, d);
            if (c < best) {
                best = c;
                add = c;
                pick = 2;
            }
        }
        if (i + 2 <= n - 1 && j + 1 + (n - 1 - (i + 2) + 1) / 2 <= m - 1) {
            double c = cost(a + (i + 1) * d, b + (j + 1) * d, d) +
                       cost(a + (i + 2) * d, b + (j + 1) * d, d);
            if (0.5 * c < best) {
                add = c;
                pick = 3;
            }
        }
        if (!pick)
            return INFINITY;
        sum += add;
        if (pick == 1) {
            i += 1;
            j += 1;
        } else if (pick == 2) {
            i += 1;
            j += 2;
        } else {
            i += 2;
            j += 1;
        }
    }
    return sum;
}

/* The best known complete match, an upper bound for pruning: straight-tempo and greedy
 * paths from the 8 starts with the lowest bound. */
static double seed_bound(const double *a, size_t n, const double *b, size_t m, size_t d,
                         const double *lb) {
    enum { K = 8 };
    size_t best[K];
    size_t nb = 0;
    for (size_t s = 0; s < m; s++) {
        if (lb[s] == INFINITY)
            continue;
        /* Insertion into the sorted short list; ties keep the earlier start. */
        size_t pos = nb;
        while (pos > 0 && lb[best[pos - 1]] > lb[s])
            pos--;
        if (pos >= K)
            continue;
        size_t last = nb < K ? nb : K - 1;
        for (size_t t = last; t > pos; t--)
            best[t] = best[t - 1];
        best[pos] = s;
        if (nb < K)
            nb++;
    }
    static const size_t ratio[][2] = {{1, 2},   {3, 5},   {7, 10}, {4, 5}, {9, 10}, {1, 1},
                                      {23, 20}, {13, 10}, {3, 2},  {7, 4}, {2, 1}};
    double ub = INFINITY;
    for (size_t c = 0; c < nb; c++) {
        for (size_t k = 0; k < sizeof(ratio) / sizeof(ratio[0]); k++) {
            double v = ratio_path_cost(a, n, b, m, d, best[c], ratio[k][0], ratio[k][1]);
            if (v < ub)
                ub = v;
        }
        double g = greedy_path_cost(a, n, b, m, d, best[c]);
        if (g < ub)
            ub = g;
    }
    return ub;
}

/* Row access with the row's valid range; outside it the cell is unreachable. */
static inline double row_get(const double *row, size_t lo, size_t hi, long long j) {
    if (j < (long long)lo || j > (long long)hi)
        return INFINITY;
    return row[j];
}

/* The anchored re-run for the path: a against b[s .. e], start (0, s) and end (n-1, e)
 * fixed, over the states the steps allow between them; cells dearer than `limit` (the
 * match's cost, with a margin) cannot be on its path and are cut. Writes the n pairs. */
static int subseq_path(tf_dtw_ws *ws, const double *a, size_t n, const double *b, size_t d,
                       size_t s, size_t e, double limit, tf_dtw_pair *path, double *ret_cost,
                       uint64_t *cells) {
    size_t w = e - s + 1;
    /* State (i, j) (j local to s) is reachable from the start iff ceil(i/2) <= j <= 2i and
     * can reach the end iff ceil(k/2) <= w-1-j <= 2k with k = n-1-i. */
    size_t ncells = 0;
    for (size_t i = 0; i < n; i++) {
        size_t k = n - 1 - i;
        long long lo = (long long)((i + 1) / 2), hi = 2 * (long long)i;
        long long lo2 = (long long)w - 1 - 2 * (long long)k;
        long long hi2 = (long long)w - 1 - (long long)((k + 1) / 2);
        if (lo2 > lo)
            lo = lo2;
        if (hi2 < hi)
            hi = hi2;
        if (lo <= hi)
            ncells += (size_t)(hi - lo + 1);
    }
    size_t rows_bytes = 0;
    int rc = add_bytes(&rows_bytes, 3 * w, sizeof(double));
    if (rc < 0)
        return rc;
    rc = ws_reserve(ws, rows_bytes, ncells, 2 * n);
    if (rc < 0)
        return rc;
    double *D[3];
    double *base = ws->rows;
    for (int k = 0; k < 3; k++)
        D[k] = base + (size_t)k * w;
    size_t *lo_of = ws->ranges, *off_of = ws->ranges + n;
    size_t plo[3] = {1, 1, 1}, phi[3] = {0, 0, 0};
    size_t off = 0;
    const double *bs = b + s * d;
    for (size_t i = 0; i < n; i++) {
        size_t k = n - 1 - i;
        long long lo = (long long)((i + 1) / 2), hi = 2 * (long long)i;
        long long lo2 = (long long)w - 1 - 2 * (long long)k;
        long long hi2 = (long long)w - 1 - (long long)((k + 1) / 2);
        if (lo2 > lo)
            lo = lo2;
        if (hi2 < hi)
            hi = hi2;
        double *D0 = D[i % 3];
        const double *D1 = D[(i + 2) % 3], *D2 = D[(i + 1) % 3];
        size_t r1 = (i + 2) % 3, r2 = (i + 1) % 3;
        lo_of[i] = lo <= hi ? (size_t)lo : 1;
        off_of[i] = off;
        const double *ai = a + i * d;
        for (long long j = lo; j <= hi; j++) {
            double best, c;
            int dir;
            if (i == 0) {
                best = c = cost(ai, bs + (size_t)j * d, d);
                dir = DIR_START;
            } else {
                double p1 = row_get(D1, plo[r1], phi[r1], j - 1);
                double p2 = row_get(D1, plo[r1], phi[r1], j - 2);
                double p3 = i >= 2 ? row_get(D2, plo[r2], phi[r2], j - 1) : INFINITY;
                if (p1 == INFINITY && p2 == INFINITY && p3 == INFINITY) {
                    D0[j] = INFINITY; /* cut or unreachable; never read back */
                    ws->dirs[off + (size_t)(j - lo)] = DIR_START;
                    continue;
                }
                c = cost(ai, bs + (size_t)j * d, d);
                best = INFINITY;
                dir = DIR_START;
                if (p1 < INFINITY) {
                    best = p1 + c;
                    dir = DIR_1;
                }
                if (p2 < INFINITY && p2 + c < best) {
                    best = p2 + c;
                    dir = DIR_2;
                }
                if (p3 < INFINITY) {
                    /* The middle cell (i-1, j) need not be a state of its row, so its cost
                     * is recomputed; cost() gives the same bits as in the search. */
                    double cm = cost(a + (i - 1) * d, bs + (size_t)j * d, d);
                    double v = (p3 + cm) + c;
                    if (v < best) {
                        best = v;
                        dir = DIR_3;
                    }
                }
            }
            D0[j] = best > limit ? INFINITY : best;
            ws->dirs[off + (size_t)(j - lo)] = (uint8_t)dir;
            (*cells)++;
        }
        plo[i % 3] = lo <= hi ? (size_t)lo : 1;
        phi[i % 3] = lo <= hi ? (size_t)hi : 0;
        if (lo <= hi)
            off += (size_t)(hi - lo + 1);
    }
    double total =
        row_get(D[(n - 1) % 3], plo[(n - 1) % 3], phi[(n - 1) % 3], (long long)w - 1);
    if (!(total < INFINITY))
        return TF_E_RANGE;
    /* Walk back from the end; a (2,1) step also lists its middle cell. */
    size_t i = n - 1, j = w - 1, len = 0;
    for (;;) {
        path[len].i = i;
        path[len].j = s + j;
        len++;
        int dir = ws->dirs[off_of[i] + (j - lo_of[i])];
        if (dir == DIR_START)
            break;
        if (dir == DIR_1) {
            i--;
            j--;
        } else if (dir == DIR_2) {
            i--;
            j -= 2;
        } else {
            path[len].i = i - 1;
            path[len].j = s + j;
            len++;
            i -= 2;
            j--;
        }
    }
    if (len != n || i != 0 || j != 0)
        return TF_E_RANGE; /* cannot happen: every path from the start has n pairs */
    reverse_path(path, len);
    *ret_cost = total;
    return 0;
}

/* Unions the intervals of runs1 shifted to [lo+1, hi+2] and of runs2 shifted to
 * [lo+1, hi+1] (both lists sorted), clipped to hi <= room, into out; returns the count. */
static size_t next_candidates(const size_t *runs1, size_t n1, const size_t *runs2, size_t n2,
                              long long room, size_t *out) {
    size_t k1 = 0, k2 = 0, cnt = 0;
    long long clo = 0, chi = -2;
    while (k1 < n1 || k2 < n2) {
        long long lo, hi;
        if (k2 >= n2 || (k1 < n1 && runs1[2 * k1] <= runs2[2 * k2])) {
            lo = (long long)runs1[2 * k1] + 1;
            hi = (long long)runs1[2 * k1 + 1] + 2;
            k1++;
        } else {
            lo = (long long)runs2[2 * k2] + 1;
            hi = (long long)runs2[2 * k2 + 1] + 1;
            k2++;
        }
        if (hi > room)
            hi = room;
        if (lo > hi)
            continue;
        if (chi >= clo && lo <= chi + 1) {
            if (hi > chi)
                chi = hi;
            continue;
        }
        if (chi >= clo) {
            out[2 * cnt] = (size_t)clo;
            out[2 * cnt + 1] = (size_t)chi;
            cnt++;
        }
        clo = lo;
        chi = hi;
    }
    if (chi >= clo) {
        out[2 * cnt] = (size_t)clo;
        out[2 * cnt + 1] = (size_t)chi;
        cnt++;
    }
    return cnt;
}

int tf_dtw_subseq(tf_dtw_ws *ws, const double *a, size_t n, const double *b, size_t m, size_t d,
                  const tf_dtw_subseq_opts *opts, tf_dtw_pair *path, size_t path_cap,
                  tf_dtw_result *ret) {
    if (!ws || !ret || d == 0)
        return TF_E_ARG;
    int rc = check_series(a, n, d);
    if (rc == 0)
        rc = check_series(b, m, d);
    if (rc < 0)
        return rc;
    if (m < n / 2 + 1)
        return TF_E_RANGE; /* b cannot hold a even at twice a's tempo */
    if (path && path_cap < n)
        return TF_E_NOSPACE;
    unsigned flags = opts ? opts->flags : 0;
    size_t lb_band = opts ? opts->lb_band : 0;

    /* LB_Keogh rows 0..kr, disjoint from the last row. */
    size_t kr = lb_band ? lb_band : 8;
    if (kr > n - 1)
        kr = n - 1;
    if (n >= 2 && kr > n - 2)
        kr = n - 2;
    if (kr > m)
        kr = m;
    /* Runs and intervals are separated by at least one cell, so m/2 + 1 of each fit. The
     * index scratch serves the sliding minimum (m) and the Keogh deques (4 d (kr + 2)). */
    size_t mp = m + 2, npair = m / 2 + 1;
    if (d > SIZE_MAX / 8 / (kr + 2))
        return TF_E_RANGE;
    size_t ndq = 4 * d * (kr + 2);
    if (ndq < m)
        ndq = m;
    size_t rows_bytes = 0;
    rc = add_bytes(&rows_bytes, 6 * mp + 3 * m, sizeof(double));
    if (rc == 0)
        rc = add_bytes(&rows_bytes, 3 * mp + 12 * npair, sizeof(size_t));
    if (rc == 0)
        rc = add_bytes(&rows_bytes, ndq, sizeof(size_t));
    if (rc < 0)
        return rc;
    rc = ws_reserve(ws, rows_bytes, 0, 0);
    if (rc < 0)
        return rc;
    subseq_mem mem;
    double *dp = ws->rows;
    for (int k = 0; k < 3; k++) {
        mem.D[k] = dp + (size_t)k * mp + 2;
        mem.C[k] = dp + (size_t)(3 + k) * mp + 2;
    }
    dp += 6 * mp;
    mem.lb = dp;
    mem.t1 = dp + m;
    mem.t3 = dp + 2 * m;
    size_t *sp = (size_t *)(void *)(dp + 3 * m);
    for (int k = 0; k < 3; k++) {
        mem.S[k] = sp + (size_t)k * mp + 2;
        mem.runs[k] = sp + 3 * mp + (size_t)k * 2 * npair;
        mem.cand[k] = sp + 3 * mp + (size_t)(3 + k) * 2 * npair;
        mem.nruns[k] = mem.ncand[k] = 0;
    }
    mem.dq = sp + 3 * mp + 12 * npair;

    /* The bound a complete match must beat, with a relative margin far above the rounding
     * of n additions, so a cell on an optimal path is never cut by rounding. */
    double limit = INFINITY;
    int use_lb = (flags & (TF_DTW_LB_KIM | TF_DTW_LB_KEOGH)) != 0;
    if (flags & TF_DTW_LB_ALL) {
        kim_bounds(a, n, b, m, d, &mem);
        double ub = seed_bound(a, n, b, m, d, mem.lb);
        if (ub < INFINITY)
            limit = ub + ub * 1e-9 + 1e-300;
        if (flags & TF_DTW_LB_KEOGH) {
            /* Only for starts LB_Kim lets through, cheapest bound first (UCR's cascade). */
            for (size_t j = 0; j < m; j++) {
                if (!(mem.lb[j] <= limit))
                    continue;
                double tail = n - 1 > kr ? mem.t3[j] : 0.0;
                double v = keogh_start(a, b, m, d, j, kr, tail, limit, mem.dq);
                if (v > mem.lb[j])
                    mem.lb[j] = v;
            }
        }
    }
    double cell_limit = (flags & TF_DTW_PRUNE) ? limit : INFINITY;
    /* The bounds used D and C as scratch: now every cell starts unreachable. */
    for (int k = 0; k < 3; k++)
        for (size_t j = 0; j < mp; j++) {
            mem.D[k][(long long)j - 2] = INFINITY;
            mem.C[k][(long long)j - 2] = NAN;
        }

    uint64_t cells = 0;
    size_t last_start = m - 1 - n / 2; /* later starts cannot fit a */
    size_t fin = 0;
    for (size_t i = 0; i < n; i++) {
        size_t k0 = i % 3, k1 = (i + 2) % 3, k2 = (i + 1) % 3;
        double *D0 = mem.D[k0], *C0 = mem.C[k0];
        const double *D1 = mem.D[k1], *D2 = mem.D[k2], *C1 = mem.C[k1];
        size_t *S0 = mem.S[k0];
        const size_t *S1 = mem.S[k1], *S2 = mem.S[k2];
        /* This buffer last held row i-3: clear what that row wrote. */
        for (size_t q = 0; q < mem.ncand[k0]; q++)
            for (size_t j = mem.cand[k0][2 * q]; j <= mem.cand[k0][2 * q + 1]; j++) {
                D0[j] = INFINITY;
                C0[j] = NAN;
            }
        size_t *cand = mem.cand[k0], ncand = 0;
        if (i == 0) {
            /* Allowed starts, as intervals. */
            for (size_t j = 0; j <= last_start; j++) {
                if (use_lb && !(mem.lb[j] <= limit))
                    continue;
                if (ncand && cand[2 * ncand - 1] + 1 == j) {
                    cand[2 * ncand - 1] = j;
                } else {
                    cand[2 * ncand] = cand[2 * ncand + 1] = j;
                    ncand++;
                }
            }
        } else {
            /* A cell must leave room for the rest of a: ceil((n-1-i)/2) more b samples. */
            long long room = (long long)m - 1 - (long long)((n - i) / 2);
            ncand = next_candidates(mem.runs[k1], mem.nruns[k1], mem.runs[k2],
                                    i >= 2 ? mem.nruns[k2] : 0, room, cand);
        }
        mem.ncand[k0] = ncand;
        size_t *runs = mem.runs[k0], nruns = 0;
        const double *ai = a + i * d, *am = i ? a + (i - 1) * d : a;
        for (size_t q = 0; q < ncand; q++) {
            size_t lo = cand[2 * q], hi = cand[2 * q + 1];
            for (size_t j = lo; j <= hi; j++) {
                double best;
                size_t st;
                if (i == 0) {
                    best = cost(ai, b + j * d, d);
                    C0[j] = best;
                    st = j;
                } else {
                    double p1 = D1[j - 1], p2 = D1[j - 2];
                    double p3 = i >= 2 ? D2[j - 1] : INFINITY;
                    if (p1 == INFINITY && p2 == INFINITY && p3 == INFINITY)
                        continue;
                    double c = cost(ai, b + j * d, d);
                    C0[j] = c;
                    /* Selects written as conditional moves: the comparisons are data
                     * dependent and would mispredict as branches. */
                    best = p1 + c;
                    st = S1[j - 1];
                    double v = p2 + c;
                    int take = v < best;
                    st = take ? S1[j - 2] : st;
                    best = take ? v : best;
                    if (p3 < INFINITY) {
                        double cm = C1[j];
                        if (isnan(cm))
                            cm = cost(am, b + j * d, d);
                        v = (p3 + cm) + c;
                        take = v < best;
                        st = take ? S2[j - 1] : st;
                        best = take ? v : best;
                    }
                    if (best > cell_limit)
                        best = INFINITY;
                }
                cells++;
                D0[j] = best;
                S0[j] = st;
                if (best < INFINITY) {
                    if (nruns && runs[2 * nruns - 1] + 1 == j) {
                        runs[2 * nruns - 1] = j;
                    } else {
                        runs[2 * nruns] = runs[2 * nruns + 1] = j;
                        nruns++;
                    }
                }
            }
        }
        mem.nruns[k0] = nruns;
        fin = k0;
    }
    size_t e = 0;
    double best = INFINITY;
    for (size_t q = 0; q < mem.nruns[fin]; q++)
        for (size_t j = mem.runs[fin][2 * q]; j <= mem.runs[fin][2 * q + 1]; j++)
            if (mem.D[fin][j] < best) {
                best = mem.D[fin][j];
                e = j;
            }
    if (!(best < INFINITY))
        return TF_E_RANGE;
    size_t s = mem.S[fin][e];

    tf_dtw_result r = {best, s, e, 0, cells};
    if (path) {
        double pc;
        rc =
            subseq_path(ws, a, n, b, d, s, e, best + best * 1e-9 + 1e-300, path, &pc, &r.cells);
        if (rc < 0)
            return rc;
        r.path_len = n;
    }
    *ret = r;
    return 0;
}

/* ---- Path to mapping ---- */

int tf_dtw_path_map(const tf_dtw_pair *path, size_t len, size_t n, double sigma,
                    tf_smooth_ws *sws, double *out) {
    if (!path || !out || n == 0 || len < n || (sigma > 0 && !sws) || !(sigma >= 0))
        return TF_E_ARG;
    if (path[0].i != 0 || path[len - 1].i != n - 1)
        return TF_E_ARG;
    for (size_t k = 1; k < len; k++) {
        size_t di = path[k].i - path[k - 1].i;
        if (path[k].i < path[k - 1].i || di > 1 || path[k].j < path[k - 1].j)
            return TF_E_ARG;
    }
    /* The j paired with one i form a contiguous run of the path. */
    size_t k = 0;
    for (size_t i = 0; i < n; i++) {
        double sum = 0.0;
        size_t cnt = 0;
        for (; k < len && path[k].i == i; k++) {
            sum += (double)path[k].j;
            cnt++;
        }
        out[i] = sum / (double)cnt;
    }
    if (sigma > 0) {
        tf_gauss g = {sigma, 0.0, TF_EDGE_ODD};
        int rc = tf_smooth(sws, out, n, &g, out);
        if (rc < 0)
            return rc;
        for (size_t i = 1; i < n; i++)
            if (out[i] < out[i - 1])
                out[i] = out[i - 1];
    }
    return 0;
}
