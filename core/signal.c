/* Gaussian smoothing (direct sum and FFT convolution), extrema and Pearson correlation. */
#include "tf_signal.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"

/* Kernels wider than this would not fit any take and would only risk size overflow. */
#define TF_GAUSS_MAX_RADIUS 1000000000.0
#define TF_PI 3.14159265358979323846

void tf_smooth_ws_init(tf_smooth_ws *ws) { memset(ws, 0, sizeof(*ws)); }

void tf_smooth_ws_done(tf_smooth_ws *ws) {
    if (!ws)
        return;
    free(ws->buf);
    free(ws->tw);
    memset(ws, 0, sizeof(*ws));
}

/* Grows ws->buf to at least `need` doubles; the old contents are not kept. */
static int ws_reserve(tf_smooth_ws *ws, size_t need) {
    if (need <= ws->cap)
        return 0;
    if (need > SIZE_MAX / sizeof(double))
        return TF_E_NOMEM;
    double *p = malloc(need * sizeof(double));
    if (!p)
        return TF_E_NOMEM;
    free(ws->buf);
    ws->buf = p;
    ws->cap = need;
    return 0;
}

int tf_gauss_radius(const tf_gauss *g, size_t *ret_r) {
    if (!g || !ret_r || !isfinite(g->sigma) || g->sigma < 0 || !isfinite(g->trunc) ||
        g->trunc < 0 || (g->edge != TF_EDGE_REFLECT && g->edge != TF_EDGE_ODD))
        return TF_E_ARG;
    double tr = g->trunc > 0 ? g->trunc : TF_GAUSS_TRUNC;
    /* The tiny relative allowance keeps trunc * sigma from falling just short of an
     * integer it equals in exact arithmetic (sigma = 1/3 gives r = 1, not 0). */
    double r = floor(tr * g->sigma * (1.0 + 1e-12));
    if (r > TF_GAUSS_MAX_RADIUS)
        return TF_E_RANGE;
    *ret_r = (size_t)r;
    return 0;
}

/* Writes the half kernel g[0..r] (g[k] for u = +-k), normalised over the full kernel. */
static void half_kernel(double sigma, size_t r, double *g) {
    if (r == 0) {
        g[0] = 1.0;
        return;
    }
    double inv = 1.0 / (2.0 * sigma * sigma);
    for (size_t k = 0; k <= r; k++)
        g[k] = exp(-(double)k * (double)k * inv);
    /* Sum from the small tail weights up, so they are not lost against the centre. */
    double sum = 0.0;
    for (size_t k = r; k >= 1; k--)
        sum += 2.0 * g[k];
    sum += g[0];
    for (size_t k = 0; k <= r; k++)
        g[k] /= sum;
}

int tf_gauss_kernel(const tf_gauss *g, double *k, size_t cap, size_t *ret_r) {
    size_t r;
    int rc = tf_gauss_radius(g, &r);
    if (rc < 0)
        return rc;
    if (!k || cap < 2 * r + 1)
        return k ? TF_E_NOSPACE : TF_E_ARG;
    /* The half kernel goes into the upper half, then is mirrored into the lower. */
    half_kernel(g->sigma, r, k + r);
    for (size_t i = 1; i <= r; i++)
        k[r - i] = k[r + i];
    if (ret_r)
        *ret_r = r;
    return 0;
}

/* Folds a signed index into 0..n-1 by the TF_EDGE_REFLECT rule (period 2(n-1)). */
static size_t reflect_index(long long idx, size_t n) {
    if (n == 1)
        return 0;
    long long p = 2 * ((long long)n - 1);
    long long j = idx % p;
    if (j < 0)
        j += p;
    if (j >= (long long)n)
        j = p - j;
    return (size_t)j;
}

/* Fills e[0 .. n+2r-1] with the series extended by r samples on each side; e[r] = x[0]. */
static void extend(const double *x, size_t n, size_t r, tf_edge edge, double *e) {
    memcpy(e + r, x, n * sizeof(double));
    if (r == 0)
        return;
    if (edge == TF_EDGE_REFLECT || n == 1) {
        /* For n = 1 both rules give the constant series. */
        for (size_t k = 1; k <= r; k++) {
            e[r - k] = x[reflect_index(-(long long)k, n)];
            e[r + n - 1 + k] = x[reflect_index((long long)(n - 1 + k), n)];
        }
        return;
    }
    /* Odd extension, built outwards: the sample mirrored into position k is always at
     * most k - 1 samples outside the series, so it is already in place. */
    double *c = e + r; /* c[i] is the extended series at index i, for -r <= i < n + r */
    double x0 = x[0], x1 = x[n - 1];
    for (size_t k = 1; k <= r; k++) {
        long long kk = (long long)k, last = (long long)n - 1;
        c[-kk] = 2.0 * x0 - c[kk];
        c[last + kk] = 2.0 * x1 - c[last - kk];
    }
}

/* Shared front end: validates, computes r, handles the copy cases. Returns 1 when the
 * caller still has to smooth, 0 when done, or a negative error. */
static int smooth_prologue(const tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *g,
                           double *out, size_t *ret_r) {
    if (!ws || (n && (!x || !out)))
        return TF_E_ARG;
    size_t r;
    int rc = tf_gauss_radius(g, &r);
    if (rc < 0)
        return rc;
    for (size_t i = 0; i < n; i++)
        if (!isfinite(x[i]))
            return TF_E_ARG;
    if (n == 0)
        return 0;
    if (r == 0 || n == 1) {
        /* A one-tap kernel, or a constant extension: the output is the input. */
        if (out != x)
            memmove(out, x, n * sizeof(double));
        return 0;
    }
    if (n > (SIZE_MAX / sizeof(double)) / 8 || r > (SIZE_MAX / sizeof(double)) / 8)
        return TF_E_RANGE;
    *ret_r = r;
    return 1;
}

int tf_smooth_direct(tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *gs,
                     double *out) {
    size_t r = 0;
    int rc = smooth_prologue(ws, x, n, gs, out, &r);
    if (rc <= 0)
        return rc;
    size_t len = n + 2 * r;
    rc = ws_reserve(ws, len + r + 1);
    if (rc < 0)
        return rc;
    double *e = ws->buf, *g = ws->buf + len;
    extend(x, n, r, gs->edge, e);
    half_kernel(gs->sigma, r, g);
    for (size_t i = 0; i < n; i++) {
        const double *c = e + i + r;
        double acc = g[0] * c[0];
        for (size_t k = 1; k <= r; k++)
            acc += g[k] * (c[-(ptrdiff_t)k] + c[k]);
        out[i] = acc;
    }
    return 0;
}

/* Twiddles for transforms up to size tw_n: cos and sin of 2 pi k / tw_n, k < tw_n / 2.
 * Any smaller power of two reads them with a stride, so the table only ever grows. */
static int ensure_twiddles(tf_smooth_ws *ws, size_t N) {
    if (ws->tw && ws->tw_n >= N)
        return 0;
    double *tw = malloc(N * sizeof(double));
    if (!tw)
        return TF_E_NOMEM;
    size_t h = N / 2;
    for (size_t k = 0; k < h; k++) {
        double a = 2.0 * TF_PI * (double)k / (double)N;
        tw[k] = cos(a);
        tw[h + k] = sin(a);
    }
    free(ws->tw);
    ws->tw = tw;
    ws->tw_n = N;
    return 0;
}

/* In-place iterative radix-2 FFT of N (a power of two) complex values; sign = -1 forward,
 * +1 inverse (unscaled). */
static void fft(double *re, double *im, size_t N, const tf_smooth_ws *ws, int sign) {
    for (size_t i = 1, j = 0; i < N; i++) {
        size_t bit = N >> 1;
        for (; j & bit; bit >>= 1)
            j ^= bit;
        j |= bit;
        if (i < j) {
            double t = re[i];
            re[i] = re[j];
            re[j] = t;
            t = im[i];
            im[i] = im[j];
            im[j] = t;
        }
    }
    const double *tc = ws->tw, *ts = ws->tw + ws->tw_n / 2;
    for (size_t len = 2; len <= N; len <<= 1) {
        size_t half = len / 2, step = ws->tw_n / len;
        for (size_t i = 0; i < N; i += len) {
            for (size_t k = 0; k < half; k++) {
                double wr = tc[k * step], wi = sign * ts[k * step];
                size_t p = i + k, q = p + half;
                double vr = re[q] * wr - im[q] * wi;
                double vi = re[q] * wi + im[q] * wr;
                re[q] = re[p] - vr;
                im[q] = im[p] - vi;
                re[p] += vr;
                im[p] += vi;
            }
        }
    }
}

int tf_smooth_fft(tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *gs,
                  double *out) {
    size_t r = 0;
    int rc = smooth_prologue(ws, x, n, gs, out, &r);
    if (rc <= 0)
        return rc;
    size_t len = n + 2 * r, N = 2;
    while (N < len)
        N <<= 1;
    rc = ws_reserve(ws, 2 * N + r + 1);
    if (rc < 0)
        return rc;
    rc = ensure_twiddles(ws, N);
    if (rc < 0)
        return rc;
    double *re = ws->buf, *im = ws->buf + N, *g = ws->buf + 2 * N;
    extend(x, n, r, gs->edge, re);
    /* Take out an offset the kernel passes through unchanged (a constant for reflect, the
     * line through the end samples for odd, which the odd extension keeps a line), so the
     * FFT's rounding scales with the signal's range rather than its distance from 0. */
    double base = 0.0, slope = 0.0;
    if (gs->edge == TF_EDGE_ODD) {
        base = x[0];
        slope = (x[n - 1] - x[0]) / (double)(n - 1);
    } else {
        for (size_t i = 0; i < n; i++)
            base += x[i];
        base /= (double)n;
    }
    for (size_t k = 0; k < len; k++)
        re[k] -= base + slope * ((double)k - (double)r);
    memset(re + len, 0, (N - len) * sizeof(double));
    /* The kernel rides in the imaginary part, centred at index 0 (negative u wraps to
     * the top), so one forward transform serves both. */
    half_kernel(gs->sigma, r, g);
    /* Sharing one transform mixes the rounding of the two parts, so the kernel is scaled to
     * the signal's energy first; otherwise the signal's error swamps the small kernel. */
    double ex = 0.0, eg = g[0] * g[0];
    for (size_t k = 0; k < len; k++)
        ex += re[k] * re[k];
    for (size_t k = 1; k <= r; k++)
        eg += 2.0 * g[k] * g[k];
    double ks = ex > 0.0 ? sqrt(ex / eg) : 1.0;
    memset(im, 0, N * sizeof(double));
    im[0] = g[0] * ks;
    for (size_t k = 1; k <= r; k++)
        im[k] = im[N - k] = g[k] * ks;
    fft(re, im, N, ws, -1);
    /* Split Z = X + iH into the two real signals' spectra and multiply; pairs k and N-k
     * are done together since each needs the other. */
    for (size_t k = 0; k <= N / 2; k++) {
        size_t q = (N - k) & (N - 1);
        double a = re[k], b = im[k], c = re[q], d = im[q];
        /* X_k = (Z_k + conj Z_q) / 2, H_k = (Z_k - conj Z_q) / 2i, and the same for q. */
        double xr = 0.5 * (a + c), xi = 0.5 * (b - d);
        double hr = 0.5 * (b + d), hi = 0.5 * (c - a);
        double pr = xr * hr - xi * hi, pi = xr * hi + xi * hr;
        /* At q: X_q = conj X_k and H_q = conj H_k, so P_q = conj P_k. */
        re[k] = pr;
        im[k] = pi;
        re[q] = pr;
        im[q] = -pi;
    }
    fft(re, im, N, ws, +1);
    double scale = 1.0 / ((double)N * ks);
    for (size_t i = 0; i < n; i++)
        out[i] = re[i + r] * scale + base + slope * (double)i;
    return 0;
}

int tf_smooth(tf_smooth_ws *ws, const double *x, size_t n, const tf_gauss *g, double *out) {
    size_t r;
    int rc = tf_gauss_radius(g, &r);
    if (rc < 0 || r == 0 || n < 2)
        return tf_smooth_direct(ws, x, n, g, out);
    /* Cost model measured on this code (gcc -O2, x86-64): the direct sum costs about one
     * unit per multiply-add, n (r + 1) of them; the FFT about 5 N log2 N units. */
    size_t N = 2, lg = 1;
    while (N < n + 2 * r) {
        N <<= 1;
        lg++;
    }
    double direct = (double)n * (double)(r + 1);
    double viafft = 5.0 * (double)N * (double)lg;
    if (direct <= viafft)
        return tf_smooth_direct(ws, x, n, g, out);
    return tf_smooth_fft(ws, x, n, g, out);
}

size_t tf_extrema(const double *x, size_t n, tf_extremum *out, size_t cap) {
    size_t count = 0;
    if (!x || n < 3)
        return 0;
    size_t a = 1;
    while (a + 1 < n) {
        /* [a, b] is the run of samples equal to x[a]; NaN != NaN keeps NaN runs at one. */
        size_t b = a;
        while (b + 1 < n && x[b + 1] == x[a])
            b++;
        if (b + 1 >= n)
            break; /* the run touches the last sample */
        double v = x[a], lo = x[a - 1], hi = x[b + 1];
        int kind = 0;
        if (lo < v && hi < v)
            kind = TF_EXTREMUM_MAX;
        else if (lo > v && hi > v)
            kind = TF_EXTREMUM_MIN;
        if (kind) {
            if (count < cap && out) {
                out[count].index = a + (b - a) / 2;
                out[count].kind = kind;
            }
            count++;
        }
        a = b + 1;
    }
    return count;
}

int tf_pearson(const double *x, size_t sx, const double *y, size_t sy, size_t n,
               double *ret_r) {
    if (!ret_r || (n && (!x || !y || !sx || !sy)))
        return TF_E_ARG;
    /* Two passes (means, then centred sums): marker coordinates sit far from 0 compared
     * with their spread, where the one-pass formula loses most of its digits. */
    size_t cnt = 0;
    double mx = 0.0, my = 0.0;
    for (size_t k = 0; k < n; k++) {
        double u = x[k * sx], v = y[k * sy];
        if (isfinite(u) && isfinite(v)) {
            mx += u;
            my += v;
            cnt++;
        }
    }
    if (cnt < 2)
        return TF_E_RANGE;
    mx /= (double)cnt;
    my /= (double)cnt;
    double sxx = 0.0, syy = 0.0, sxy = 0.0;
    for (size_t k = 0; k < n; k++) {
        double u = x[k * sx], v = y[k * sy];
        if (isfinite(u) && isfinite(v)) {
            u -= mx;
            v -= my;
            sxx += u * u;
            syy += v * v;
            sxy += u * v;
        }
    }
    if (!(sxx > 0.0) || !(syy > 0.0))
        return TF_E_RANGE;
    double r = sxy / (sqrt(sxx) * sqrt(syy));
    if (r > 1.0)
        r = 1.0;
    if (r < -1.0)
        r = -1.0;
    *ret_r = r;
    return 0;
}

int tf_pearson_xyz(const double *a, const double *b, size_t n, double *ret_r) {
    if (!ret_r || (n && (!a || !b)))
        return TF_E_ARG;
    double sum = 0.0;
    int axes = 0;
    for (int k = 0; k < 3; k++) {
        double r;
        if (tf_pearson(a + k, 3, b + k, 3, n, &r) == 0) {
            sum += r;
            axes++;
        }
    }
    if (!axes)
        return TF_E_RANGE;
    *ret_r = sum / axes;
    return 0;
}
