/* TRC (Motion Analysis "PathFileType 4 (X/Y/Z)") reader and writer on memory buffers. */
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

/* The project's own limits are 100 bodies of at most 1000 markers; a TRC header that
 * declares more than their product is taken as corrupt rather than allocated. */
#define TRC_MAX_MARKERS 100000u
/* The take a file implies may hold at most this many bytes of coordinates per input byte
 * (plus a fixed allowance). Real files need about 1 (a value costs ~10 characters and 4
 * bytes); EVaRT rows that leave trailing markers out, and blank fields, cost more, so the
 * margin is wide. It stops a small file whose header claims a huge NumMarkers from making
 * the reader allocate gigabytes. */
#define TRC_BYTES_PER_INPUT_BYTE 256u
#define TRC_BYTES_FIXED (16u << 20)
/* Numbers the fast path cannot convert exactly go to strtof/strtod on a NUL-terminated
 * copy of at most this many characters; a longer token is refused. */
#define NUM_COPY_MAX 128

/* ---- errors ---- */

static int fail(tf_parse_err *err, int code, long line, long offset, const char *fmt, ...)
    __attribute__((format(printf, 5, 6)));

static int fail(tf_parse_err *err, int code, long line, long offset, const char *fmt, ...) {
    if (!err)
        return code;
    err->code = code;
    err->line = line;
    err->offset = offset;
    /* The line number lives in err->line; callers print "file:line: msg". */
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err->msg, sizeof(err->msg), fmt, ap);
    va_end(ap);
    return code;
}

/* A printable excerpt of a field for error messages: at most 40 characters, control bytes
 * shown as '?', "..." when cut. */
static void excerpt(char *dst, size_t cap, const char *s, const char *e) {
    size_t n = 0;
    for (; s < e && n + 4 < cap && n < 40; s++)
        dst[n++] = (*s >= 0x20 && *s < 0x7f) ? *s : '?';
    if (s < e && n + 4 <= cap) {
        memcpy(dst + n, "...", 3);
        n += 3;
    }
    dst[n] = '\0';
}

/* The end of the text of a field that failed to parse: up to the next tab, space or line
 * end. */
static const char *token_end(const char *tok, const char *e) {
    const char *s = tok;
    while (s < e && *s != '\t' && *s != ' ')
        s++;
    return s;
}

/* ---- lines and header fields ---- */

typedef struct lines {
    const char *p, *end; /* the unread rest of the buffer */
    long no;             /* 1-based number of the line last returned */
} lines;

/* The next line without its "\n" or "\r\n"; false at the end of the buffer. */
static bool next_line(lines *L, const char **ret_s, const char **ret_e) {
    if (L->p >= L->end)
        return false;
    const char *s = L->p;
    const char *nl = memchr(s, '\n', (size_t)(L->end - s));
    const char *e = nl ? nl : L->end;
    L->p = nl ? nl + 1 : L->end;
    if (e > s && e[-1] == '\r')
        e--;
    L->no++;
    *ret_s = s;
    *ret_e = e;
    return true;
}

static bool is_blank(const char *s, const char *e) {
    for (; s < e; s++)
        if (*s != ' ' && *s != '\t' && *s != '\r')
            return false;
    return true;
}

/* Header lines are split on tabs when the line holds any (fields may then be empty and
 * are trimmed of spaces, as in "100.00\t       487"), otherwise on runs of spaces. */
typedef struct fields {
    const char *p, *e;
    bool tabs, done;
} fields;

static void fields_init(fields *f, const char *s, const char *e) {
    f->p = s;
    f->e = e;
    f->tabs = memchr(s, '\t', (size_t)(e - s)) != NULL;
    f->done = false;
}

static bool fields_next(fields *f, const char **ret_s, const char **ret_e) {
    if (f->done)
        return false;
    const char *s = f->p, *e;
    if (f->tabs) {
        const char *t = memchr(s, '\t', (size_t)(f->e - s));
        e = t ? t : f->e;
        f->p = t ? t + 1 : f->e;
        f->done = !t;
    } else {
        while (s < f->e && *s == ' ')
            s++;
        if (s == f->e) {
            f->done = true;
            return false;
        }
        e = s;
        while (e < f->e && *e != ' ')
            e++;
        f->p = e;
    }
    while (s < e && *s == ' ')
        s++;
    while (e > s && e[-1] == ' ')
        e--;
    *ret_s = s;
    *ret_e = e;
    return true;
}

static bool field_is(const char *s, const char *e, const char *word) {
    size_t n = strlen(word);
    if ((size_t)(e - s) != n)
        return false;
    for (size_t i = 0; i < n; i++) {
        char a = s[i], b = word[i];
        if (a >= 'A' && a <= 'Z')
            a = (char)(a - 'A' + 'a');
        if (b >= 'A' && b <= 'Z')
            b = (char)(b - 'A' + 'a');
        if (a != b)
            return false;
    }
    return true;
}

/* ---- numbers ---- */

static const double pow10_exact[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,
                                       1e8,  1e9,  1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
                                       1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* A decimal token as scanned: value = (-1)^neg * mant * 10^exp10, exact when `exact`
 * (no nonzero digit was dropped beyond the 19 the mantissa holds). */
typedef struct decimal {
    uint64_t mant;
    int exp10;
    bool neg, exact, nan;
} decimal;

/* Scans [sign] digits [. digits] [e [sign] digits], or [sign] "nan" in any case, from *pp.
 * Leaves *pp after the token; the caller checks what follows. TF_E_SYNTAX when there is
 * no number here. */
static inline int scan_decimal(const char **pp, const char *e, decimal *d) {
    const char *p = *pp;
    d->neg = false;
    d->exact = true;
    d->nan = false;
    if (p < e && (*p == '-' || *p == '+')) {
        d->neg = *p == '-';
        p++;
    }
    if (p < e && (*p | 0x20) == 'n') {
        if (e - p >= 3 && (p[1] | 0x20) == 'a' && (p[2] | 0x20) == 'n') {
            d->nan = true;
            *pp = p + 3;
            return 0;
        }
        return TF_E_SYNTAX;
    }
    uint64_t m = 0;
    int nd = 0, x10 = 0;
    bool digits = false;
    for (; p < e; p++) {
        unsigned c = (unsigned)(unsigned char)*p - '0';
        if (c > 9)
            break;
        digits = true;
        if (nd < 19) {
            m = m * 10 + c;
            nd += m != 0;
        } else {
            /* Clamped so that absurdly long tokens cannot overflow the exponent; such
             * tokens are longer than NUM_COPY_MAX and refused later anyway. */
            if (x10 < 1000000)
                x10++;
            if (c)
                d->exact = false;
        }
    }
    if (p < e && *p == '.') {
        for (p++; p < e; p++) {
            unsigned c = (unsigned)(unsigned char)*p - '0';
            if (c > 9)
                break;
            digits = true;
            if (nd < 19) {
                m = m * 10 + c;
                nd += m != 0;
                if (x10 > -1000000)
                    x10--;
            } else if (c) {
                d->exact = false;
            }
        }
    }
    if (!digits)
        return TF_E_SYNTAX;
    if (p < e && (*p | 0x20) == 'e') {
        const char *q = p + 1;
        bool eneg = false;
        if (q < e && (*q == '-' || *q == '+')) {
            eneg = *q == '-';
            q++;
        }
        if (q >= e || (unsigned)(unsigned char)*q - '0' > 9)
            return TF_E_SYNTAX;
        int x = 0;
        for (; q < e && (unsigned)(unsigned char)*q - '0' <= 9; q++)
            if (x < 100000)
                x = x * 10 + (*q - '0');
        x10 += eneg ? -x : x;
        p = q;
    }
    d->mant = m;
    d->exp10 = x10;
    *pp = p;
    return 0;
}

/* The slow path: the C library on a bounded NUL-terminated copy of the token. The token
 * holds only digits, sign, '.', 'e' (scan_decimal checked), so the library sees nothing
 * it could read differently, except under a locale whose decimal point is not '.', which
 * takefill never sets. */
static int slow_copy(const char *tok, const char *end, char *buf) {
    size_t n = (size_t)(end - tok);
    if (n >= NUM_COPY_MAX)
        return TF_E_SYNTAX;
    memcpy(buf, tok, n);
    buf[n] = '\0';
    return (int)n;
}

/* To float32, correctly rounded. The fast path converts once to double and then to
 * float; that double rounding is exact here because:
 *  - mant <= 2^53 and 10^k (k <= 22) are exact doubles, so m / 10^k and m * 10^k are
 *    single correctly rounded operations;
 *  - for m / 10^k with k <= 8 a decimal that is not itself a float rounding midpoint
 *    lies at least 1/(q*10^k) > 2^-53 (relative; q < 2^25 is the midpoint's integer
 *    significand) away from every midpoint, farther than the double's half-ulp, so the
 *    double lands on the same side of the midpoint and the second rounding agrees;
 *  - for m * 10^k we require the product <= 2^53, so it is exact.
 * Everything else (more than 19 digits, more than 8 decimals, big exponents) goes to
 * strtof, which rounds correctly on its own. */
static const uint64_t max_mul[16] = {
    9007199254740992ull, 900719925474099ull, 90071992547409ull, 9007199254740ull,
    900719925474ull,     90071992547ull,     9007199254ull,     900719925ull,
    90071992ull,         9007199ull,         900719ull,         90071ull,
    9007ull,             900ull,             90ull,             9ull};

static inline int decimal_to_float(decimal *d, const char *tok, const char *end, float *out) {
    if (d->mant == 0) {
        *out = d->neg ? -0.0f : 0.0f;
        return 0;
    }
    if (d->exact) {
        while (d->exp10 < -8 && d->mant % 10 == 0) {
            d->mant /= 10;
            d->exp10++;
        }
        if (d->mant <= (1ull << 53)) {
            double v;
            bool ok = true;
            if (d->exp10 == 0)
                v = (double)d->mant;
            else if (d->exp10 < 0 && d->exp10 >= -8)
                v = (double)d->mant / pow10_exact[-d->exp10];
            else if (d->exp10 > 0 && d->exp10 <= 15 && d->mant <= max_mul[d->exp10])
                v = (double)d->mant * pow10_exact[d->exp10];
            else
                ok = false;
            if (ok) {
                *out = (float)(d->neg ? -v : v);
                return 0;
            }
        }
    }
    char buf[NUM_COPY_MAX];
    int n = slow_copy(tok, end, buf);
    if (n < 0)
        return n;
    char *stop;
    float f = strtof(buf, &stop);
    if (stop != buf + n)
        return TF_E_SYNTAX;
    if (isinf(f))
        return TF_E_RANGE;
    *out = f;
    return 0;
}

/* To double: the classic exact fast path (mant <= 2^53, |exp10| <= 22: one correctly
 * rounded operation), strtod otherwise. Used for rates and times. */
static int decimal_to_double(const decimal *d, const char *tok, const char *end, double *out) {
    if (d->mant == 0) {
        *out = d->neg ? -0.0 : 0.0;
        return 0;
    }
    if (d->exact && d->mant <= (1ull << 53) && d->exp10 >= -22 && d->exp10 <= 22) {
        double v = d->exp10 < 0 ? (double)d->mant / pow10_exact[-d->exp10]
                                : (double)d->mant * pow10_exact[d->exp10];
        *out = d->neg ? -v : v;
        return 0;
    }
    char buf[NUM_COPY_MAX];
    int n = slow_copy(tok, end, buf);
    if (n < 0)
        return n;
    char *stop;
    double v = strtod(buf, &stop);
    if (stop != buf + n)
        return TF_E_SYNTAX;
    if (isinf(v))
        return TF_E_RANGE;
    *out = v;
    return 0;
}

/* A whole header or writer-check field [s, e) as a double; TF_E_SYNTAX unless the whole
 * field is one finite number. */
static int field_double(const char *s, const char *e, double *out) {
    const char *p = s;
    decimal d;
    int r = scan_decimal(&p, e, &d);
    if (r < 0 || p != e || d.nan)
        return r < 0 ? r : TF_E_SYNTAX;
    return decimal_to_double(&d, s, e, out);
}

/* A whole field as a float (the writer's check that its text reads back). */
static int field_float(const char *s, const char *e, float *out) {
    const char *p = s;
    decimal d;
    int r = scan_decimal(&p, e, &d);
    if (r < 0 || p != e || d.nan)
        return r < 0 ? r : TF_E_SYNTAX;
    return decimal_to_float(&d, s, e, out);
}

/* A whole field as an unsigned count no larger than max: TF_E_SYNTAX when it is not a
 * whole number, TF_E_RANGE when it is too large. */
static int field_count(const char *s, const char *e, uint64_t max, uint64_t *out) {
    if (s < e && *s == '+')
        s++;
    if (s == e)
        return TF_E_SYNTAX;
    uint64_t v = 0;
    bool big = false;
    for (; s < e; s++) {
        unsigned c = (unsigned)(unsigned char)*s - '0';
        if (c > 9)
            return TF_E_SYNTAX;
        if (v > (max - c) / 10)
            big = true;
        else
            v = v * 10 + c;
    }
    if (big)
        return TF_E_RANGE;
    *out = v;
    return 0;
}

/* ---- data rows ----
 * Fields are separated by a tab (with optional spaces around it) or, in files written
 * with spaces, by a run of spaces. A field that is empty or only spaces is blank. */

enum { F_BLANK = 0, F_VALUE = 1, F_NAN = 2 };

/* After a field's token at p: skips the separator. *more is false when the row ended. */
static inline const char *after_field(const char *p, const char *e, bool *more) {
    while (p < e && *p == ' ')
        p++;
    if (p == e) {
        *more = false;
        return p;
    }
    *more = true;
    return *p == '\t' ? p + 1 : p;
}

/* One coordinate field. Returns 0 with *kind set, or a negative code with
 * *ret_tok at the start of the offending field. */
static inline int coord_field(const char **pp, const char *e, bool *more, float *v, int *kind,
                              const char **ret_tok) {
    const char *p = *pp;
    while (p < e && *p == ' ')
        p++;
    *ret_tok = p;
    if (p == e || *p == '\t') {
        *kind = F_BLANK;
    } else {
        const char *tok = p;
        decimal d;
        int r = scan_decimal(&p, e, &d);
        if (r == 0 && p < e && *p != '\t' && *p != ' ')
            r = TF_E_SYNTAX;
        if (r == 0 && d.nan) {
            *kind = F_NAN;
        } else if (r == 0) {
            r = decimal_to_float(&d, tok, p, v);
            *kind = F_VALUE;
        }
        if (r < 0)
            return r;
    }
    *pp = after_field(p, e, more);
    return 0;
}

/* The Time field: a double (any size a rate can give), NaN or blank. */
static int time_field(const char **pp, const char *e, bool *more, const char **ret_tok) {
    const char *p = *pp;
    while (p < e && *p == ' ')
        p++;
    *ret_tok = p;
    if (p < e && *p != '\t') {
        const char *tok = p;
        decimal d;
        double v;
        int r = scan_decimal(&p, e, &d);
        if (r == 0 && p < e && *p != '\t' && *p != ' ')
            r = TF_E_SYNTAX;
        if (r == 0 && !d.nan)
            r = decimal_to_double(&d, tok, p, &v);
        if (r < 0)
            return r;
    }
    *pp = after_field(p, e, more);
    return 0;
}

/* The Frame# field: a whole number of at most 18 digits (so no row can overflow it). */
static int frame_field(const char **pp, const char *e, bool *more, int64_t *v,
                       const char **ret_tok) {
    const char *p = *pp;
    while (p < e && *p == ' ')
        p++;
    *ret_tok = p;
    bool neg = false;
    if (p < e && (*p == '-' || *p == '+')) {
        neg = *p == '-';
        p++;
    }
    int64_t x = 0;
    int n = 0;
    for (; p < e && (unsigned)(unsigned char)*p - '0' <= 9; p++, n++)
        if (n < 18)
            x = x * 10 + (*p - '0');
    if (n == 0 || n > 18 || (p < e && *p != '\t' && *p != ' '))
        return TF_E_SYNTAX;
    *v = neg ? -x : x;
    *pp = after_field(p, e, more);
    return 0;
}

typedef struct trc_layout {
    uint32_t n_markers; /* markers in the take */
    bool drop_extra;    /* columns past n_markers are validated and dropped */
} trc_layout;

/* The error for a field that did not parse: which field, and its text. */
static int row_error(tf_parse_err *err, int r, long line, const uint8_t *buf, const char *tok,
                     const char *e, unsigned field) {
    char ex[48];
    const char *te = token_end(tok, e);
    excerpt(ex, sizeof(ex), tok, te);
    long off = (long)(tok - (const char *)buf);
    if (field == 1 && tok == te)
        return fail(err, TF_E_SYNTAX, line, off, "field 1 (Frame#) is empty");
    if (field == 1)
        return fail(err, TF_E_SYNTAX, line, off, "field 1 is not a whole frame number: '%s'", ex);
    if (r == TF_E_RANGE)
        return fail(err, r, line, off, "field %u is outside the float range: '%s'", field, ex);
    return fail(err, TF_E_SYNTAX, line, off, "field %u is not a number: '%s'", field, ex);
}

/* Parses one data row into row (n_markers x 3 floats, all NaN on entry); *ret_short is set
 * when the row ended before the header's last marker. */
static int parse_row(const trc_layout *lay, const uint8_t *buf, const char *s, const char *e,
                     long line, float *row, int64_t *ret_frame, bool *ret_short,
                     tf_parse_err *err) {
    const char *p = s, *tok;
    bool more = true;
    int64_t frame;
    if (frame_field(&p, e, &more, &frame, &tok) < 0)
        return row_error(err, TF_E_SYNTAX, line, buf, tok, e, 1);
    *ret_frame = frame;
    unsigned field = 2;
    float v = 0;
    int kind = F_BLANK, r;
    /* Time: checked as a number (or blank), not kept; the take's clock is DataRate. */
    if (more && (r = time_field(&p, e, &more, &tok)) < 0)
        return row_error(err, r, line, buf, tok, e, field);
    *ret_short = true;
    for (uint32_t m = 0; more && m < lay->n_markers; m++) {
        float xyz[3];
        bool visible = true;
        for (int c = 0; c < 3; c++) {
            field++;
            if (!more) {
                visible = false;
                break;
            }
            if ((r = coord_field(&p, e, &more, &xyz[c], &kind, &tok)) < 0)
                return row_error(err, r, line, buf, tok, e, field);
            visible &= kind == F_VALUE;
        }
        /* A marker with any blank or NaN coordinate is missing as a whole; the row
         * already holds NaN there. */
        if (visible)
            memcpy(row + (size_t)m * 3, xyz, sizeof(xyz));
        if (m + 1 == lay->n_markers && field == 2 + 3 * lay->n_markers)
            *ret_short = false;
    }
    if (lay->n_markers == 0)
        *ret_short = false;
    while (more) {
        field++;
        if ((r = coord_field(&p, e, &more, &v, &kind, &tok)) < 0)
            return row_error(err, r, line, buf, tok, e, field);
        if (kind != F_BLANK && !lay->drop_extra) {
            char ex[48];
            excerpt(ex, sizeof(ex), tok, token_end(tok, e));
            return fail(err, TF_E_TRAILING, line, (long)(tok - (const char *)buf),
                        "field %u ('%s') lies beyond the %u markers the header declares",
                        field, ex, lay->n_markers);
        }
    }
    return 0;
}

/* ---- reader ---- */

static char *dup_range(const char *s, const char *e) {
    size_t n = (size_t)(e - s);
    char *c = malloc(n + 1);
    if (c) {
        memcpy(c, s, n);
        c[n] = '\0';
    }
    return c;
}

/* Line 4: "Frame#  Time  name1 <tab><tab> name2 ...". Motion Analysis puts marker k's name
 * in field 3 + 3k with two empty fields after it; some writers list names one per field.
 * When every nonempty name sits on the 3-field grid the grid decides the slot (an empty
 * slot is an unnamed marker); otherwise names are taken in order. */
static void scan_names(const char *s, const char *e, bool *ret_grid, uint32_t *ret_slots) {
    fields f;
    fields_init(&f, s, e);
    const char *fs, *fe;
    uint64_t i = 0, count = 0, last = 0;
    bool grid = true, any = false;
    for (int skip = 0; skip < 2 && fields_next(&f, &fs, &fe); skip++) {
    }
    for (; fields_next(&f, &fs, &fe); i++) {
        if (fs == fe)
            continue;
        count++;
        any = true;
        last = i;
        if (i % 3 != 0)
            grid = false;
    }
    uint64_t slots = grid ? (any ? last / 3 + 1 : 0) : count;
    *ret_grid = grid;
    *ret_slots = slots > UINT32_MAX ? UINT32_MAX : (uint32_t)slots;
}

/* Columns past the named ones: EVaRT writes unidentified markers there with no name.
 * They are named "Unnamed_<k>" with k the 1-based marker number, the number line 5 gives
 * their X/Y/Z columns ("X34 Y34 Z34"), so a user can find them in the file. */
static int fill_names(tf_take *t, const char *s, const char *e, bool grid) {
    fields f;
    fields_init(&f, s, e);
    const char *fs, *fe;
    for (int skip = 0; skip < 2 && fields_next(&f, &fs, &fe); skip++) {
    }
    uint64_t i = 0;
    uint32_t k = 0;
    for (; k < t->n_markers && fields_next(&f, &fs, &fe); i++) {
        if (grid ? i % 3 != 0 : fs == fe)
            continue;
        if (fs != fe && !(t->names[k] = dup_range(fs, fe)))
            return TF_E_NOMEM;
        k++;
    }
    for (k = 0; k < t->n_markers; k++) {
        if (t->names[k])
            continue;
        char tmp[32];
        int n = snprintf(tmp, sizeof(tmp), "Unnamed_%u", k + 1);
        if (!(t->names[k] = dup_range(tmp, tmp + n)))
            return TF_E_NOMEM;
    }
    return 0;
}

enum { K_RATE, K_FRAMES, K_MARKERS, K_UNITS, K_COUNT };

int tf_trc_read(tf_take *ret, const uint8_t *buf, size_t len, const char *stem,
                tf_parse_err *err) {
    static const char *const keys[K_COUNT] = {"DataRate", "NumFrames", "NumMarkers", "Units"};
    if (err) {
        memset(err, 0, sizeof(*err));
        err->offset = -1;
    }
    if (!ret || (!buf && len))
        return fail(err, TF_E_ARG, 0, -1, "no take or no buffer");
    const char *base = (const char *)buf;
    lines L = {.p = base, .end = base + len, .no = 0};
    const char *s, *e, *fs, *fe;

    /* Line 1: "PathFileType 4 (X/Y/Z) name". A UTF-8 byte order mark is skipped. */
    if (!next_line(&L, &s, &e))
        return fail(err, TF_E_TRUNCATED, 1, 0, "the input is empty");
    if (e - s >= 3 && memcmp(s, "\xef\xbb\xbf", 3) == 0)
        s += 3;
    fields f;
    fields_init(&f, s, e);
    if (!fields_next(&f, &fs, &fe) || !field_is(fs, fe, "PathFileType"))
        return fail(err, TF_E_MAGIC, 1, (long)(s - base),
                    "not a TRC file: it does not start with PathFileType");

    /* Lines 2 and 3: header keys and their values, matched by position. */
    const char *key_s = NULL, *key_e = NULL, *val_s = NULL, *val_e = NULL;
    if (!next_line(&L, &key_s, &key_e))
        return fail(err, TF_E_TRUNCATED, 2, (long)len, "the input ends before the header keys");
    long val_line = L.no + 1;
    if (!next_line(&L, &val_s, &val_e))
        return fail(err, TF_E_TRUNCATED, val_line, (long)len,
                    "the input ends before the header values");
    int key_at[K_COUNT] = {-1, -1, -1, -1};
    fields_init(&f, key_s, key_e);
    for (int i = 0; fields_next(&f, &fs, &fe) && i < 1000; i++)
        for (int k = 0; k < K_COUNT; k++)
            if (key_at[k] < 0 && field_is(fs, fe, keys[k]))
                key_at[k] = i;
    static const int required[2] = {K_RATE, K_MARKERS};
    for (int i = 0; i < 2; i++)
        if (key_at[required[i]] < 0)
            return fail(err, TF_E_SYNTAX, 2, (long)(key_s - base),
                        "the header keys have no %s", keys[required[i]]);
    const char *val[K_COUNT][2] = {{NULL, NULL}};
    fields_init(&f, val_s, val_e);
    for (int i = 0; fields_next(&f, &fs, &fe) && i < 1000; i++)
        for (int k = 0; k < K_COUNT; k++)
            if (key_at[k] == i) {
                val[k][0] = fs;
                val[k][1] = fe;
            }
    for (int k = 0; k < K_COUNT; k++)
        if (key_at[k] >= 0 && k != K_UNITS && (!val[k][0] || val[k][0] == val[k][1]))
            return fail(err, TF_E_SYNTAX, 3, (long)(val_s - base), "no value for %s", keys[k]);

    char ex[48];
    double rate = 0;
    if (field_double(val[K_RATE][0], val[K_RATE][1], &rate) < 0 || !(rate > 0)) {
        excerpt(ex, sizeof(ex), val[K_RATE][0], val[K_RATE][1]);
        return fail(err, TF_E_SYNTAX, 3, (long)(val[K_RATE][0] - base),
                    "DataRate is not a positive number: '%s'", ex);
    }
    uint64_t declared = 0, frames = 0;
    int r = field_count(val[K_MARKERS][0], val[K_MARKERS][1], UINT32_MAX, &declared);
    if (r == 0 && declared > TRC_MAX_MARKERS)
        r = TF_E_RANGE;
    if (r < 0) {
        excerpt(ex, sizeof(ex), val[K_MARKERS][0], val[K_MARKERS][1]);
        if (r == TF_E_RANGE)
            return fail(err, r, 3, (long)(val[K_MARKERS][0] - base),
                        "NumMarkers '%s' is above the limit of %u", ex, TRC_MAX_MARKERS);
        return fail(err, r, 3, (long)(val[K_MARKERS][0] - base),
                    "NumMarkers is not a whole number: '%s'", ex);
    }
    /* NumFrames is checked but not used: files cut from longer takes keep the original
     * count (OpenSim's walk_free_*.trc say 900 and hold 73 rows), so the rows decide. */
    if (key_at[K_FRAMES] >= 0 &&
        (r = field_count(val[K_FRAMES][0], val[K_FRAMES][1], UINT32_MAX, &frames)) < 0) {
        excerpt(ex, sizeof(ex), val[K_FRAMES][0], val[K_FRAMES][1]);
        return fail(err, r, 3, (long)(val[K_FRAMES][0] - base),
                    "NumFrames is not a whole number below 2^32: '%s'", ex);
    }
    char units[sizeof(ret->units)] = "";
    if (val[K_UNITS][0]) {
        size_t n = (size_t)(val[K_UNITS][1] - val[K_UNITS][0]);
        if (n >= sizeof(units)) {
            excerpt(ex, sizeof(ex), val[K_UNITS][0], val[K_UNITS][1]);
            return fail(err, TF_E_NAME_LONG, 3, (long)(val[K_UNITS][0] - base),
                        "Units '%s' is longer than %zu characters", ex, sizeof(units) - 1);
        }
        memcpy(units, val[K_UNITS][0], n);
        units[n] = '\0';
    }

    /* Line 4: names; line 5: X1 Y1 Z1 ... (skipped). */
    const char *names_s, *names_e;
    if (!next_line(&L, &names_s, &names_e))
        return fail(err, TF_E_TRUNCATED, 4, (long)len, "the input ends before the marker names");
    bool grid;
    uint32_t slots;
    scan_names(names_s, names_e, &grid, &slots);
    if (slots > TRC_MAX_MARKERS)
        return fail(err, TF_E_RANGE, 4, (long)(names_s - base),
                    "%u marker names, above the limit of %u", slots, TRC_MAX_MARKERS);
    /* The take has NumMarkers markers, or more when line 4 names more (trust the names
     * over the count, as the rows are trusted over NumFrames). */
    trc_layout lay = {.n_markers = (uint32_t)declared > slots ? (uint32_t)declared : slots};
    /* EVaRT's raw exports (Gait.trc: NumMarkers 66, 33 names) append unidentified
     * markers after the named ones, and in busy frames more of them than NumMarkers
     * counts (Gait.trc rows reach 105 markers). Such columns hold no marker identity from
     * one frame to the next, so when the header itself declares unnamed markers the
     * columns past NumMarkers are checked as numbers and dropped. In a file that names
     * every marker, a value past the declared markers means header and rows disagree,
     * and that is an error. */
    lay.drop_extra = declared > slots;
    const char *xyz_s, *xyz_e;
    if (!next_line(&L, &xyz_s, &xyz_e))
        return fail(err, TF_E_TRUNCATED, 5, (long)len,
                    "the input ends before the X/Y/Z column labels");
    lines data = L;
    {
        /* Some writers leave the X/Y/Z line out; a line 5 that starts like a row (with a
         * frame number) is read as the first row. */
        const char *q = xyz_s;
        while (q < xyz_e && *q == ' ')
            q++;
        if (q < xyz_e && ((*q >= '0' && *q <= '9') || *q == '-' || *q == '+')) {
            data.p = xyz_s;
            data.no = L.no - 1;
        }
    }

    /* Count the rows actually present before allocating anything: the header's counts
     * are not trusted for sizes. */
    uint64_t n_rows = 0;
    lines scan = data;
    while (next_line(&scan, &s, &e))
        n_rows += !is_blank(s, e);
    /* n_rows <= len and n_markers <= TRC_MAX_MARKERS, so the product cannot wrap. */
    uint64_t need = n_rows * lay.n_markers * 3 * sizeof(float);
    uint64_t budget = (uint64_t)len * TRC_BYTES_PER_INPUT_BYTE + TRC_BYTES_FIXED;
    if (n_rows > UINT32_MAX || need > budget)
        return fail(err, TF_E_COUNT, declared >= slots ? 3 : 4,
                    (long)((declared >= slots ? val[K_MARKERS][0] : names_s) - base),
                    "%u markers over %llu rows would need %llu bytes, more than a %zu-byte "
                    "file can justify",
                    lay.n_markers, (unsigned long long)n_rows, (unsigned long long)need, len);

    tf_take t;
    tf_take_init(&t);
    if ((r = tf_take_alloc(&t, (uint32_t)n_rows, lay.n_markers)) < 0)
        return fail(err, r, 0, -1, "out of memory for %llu rows", (unsigned long long)n_rows);
    r = fill_names(&t, names_s, names_e, grid);
    if (r < 0) {
        tf_take_done(&t);
        return fail(err, r, 4, -1, "out of memory for the marker names");
    }
    /* TRC numbers frames from 1; a take with no rows says so too. */
    t.first_frame = 1;
    size_t row_len = (size_t)lay.n_markers * 3;
    uint32_t row = 0;
    while (next_line(&data, &s, &e)) {
        if (is_blank(s, e))
            continue;
        int64_t frame = 0;
        bool short_row = false;
        r = parse_row(&lay, buf, s, e, data.no, t.xyz + row * row_len, &frame, &short_row, err);
        if (r < 0) {
            tf_take_done(&t);
            return r;
        }
        /* EVaRT leaves trailing markers out of a row, so a short row is fine; but a short
         * last row with no line end is a file cut off in the middle of that row, and its
         * last number may be cut too. */
        if (short_row && data.p == data.end && e == data.end) {
            tf_take_done(&t);
            return fail(err, TF_E_TRUNCATED, data.no, (long)(e - base),
                        "the input ends inside this row, before its last marker: the file "
                        "is cut off");
        }
        if (row == 0) {
            if (frame < INT32_MIN || frame > INT32_MAX) {
                tf_take_done(&t);
                return fail(err, TF_E_RANGE, data.no, (long)(s - base),
                            "the first frame number %lld does not fit 32 bits",
                            (long long)frame);
            }
            t.first_frame = (int32_t)frame;
        }
        row++;
    }
    t.rate_hz = rate;
    memcpy(t.units, units, sizeof(t.units));
    r = tf_take_group_bodies(&t, stem);
    if (r < 0) {
        tf_take_done(&t);
        return fail(err, r, 0, -1, "out of memory grouping the markers into bodies");
    }
    *ret = t;
    return 0;
}

/* ---- writer ---- */

/* "[-]digits[.digits]" for (-1)^neg * c / 10^p (p <= 60); returns the length, at most
 * 63. */
static size_t fixed_text(char *buf, bool neg, uint64_t c, int p) {
    char dig[64];
    int nd = 0;
    do {
        dig[nd++] = (char)('0' + c % 10);
        c /= 10;
    } while (c);
    while (nd <= p)
        dig[nd++] = '0';
    size_t n = 0;
    if (neg)
        buf[n++] = '-';
    for (int i = nd - 1; i >= 0; i--) {
        buf[n++] = dig[i];
        if (i == p && p > 0)
            buf[n++] = '.';
    }
    return n;
}

static bool reads_back(const char *s, size_t n, uint32_t bits) {
    float f;
    uint32_t got;
    if (field_float(s, s + n, &f) < 0)
        return false;
    memcpy(&got, &f, sizeof(got));
    return got == bits;
}

/* A float of 1e9 or more: the fewest significant digits (at most 9 are ever needed for
 * a float) that read back, written out in fixed notation with zeros ("1e18" becomes
 * 1000000000000000000 rather than the exact 999999984306749440). 0 when none does. */
static size_t format_big(float v, uint32_t bits, char *buf) {
    for (int d = 0; d <= 8; d++) {
        char sci[40];
        int n = snprintf(sci, sizeof(sci), "%.*e", d, (double)v);
        if (n <= 0 || (size_t)n >= sizeof(sci))
            continue;
        const char *p = sci;
        size_t k = 0;
        if (*p == '-')
            buf[k++] = *p++;
        int nd = 0;
        for (; *p && *p != 'e'; p++)
            if (*p != '.')
                buf[k + (size_t)nd++] = *p;
        if (*p != 'e')
            continue;
        int x = atoi(p + 1); /* D.DDD x 10^x: x + 1 integer digits */
        if (x + 1 < nd || x > 40)
            continue;
        k += (size_t)nd;
        for (int z = nd; z < x + 1; z++)
            buf[k++] = '0';
        if (reads_back(buf, k, bits))
            return k;
    }
    return 0;
}

/* The value in fixed notation with the fewest decimals that read back (through this
 * file's own reader) as the same float bit for bit; at most 9 significant digits are
 * ever needed for a float. Returns the length, or 0 when nothing reads back (a bug).
 * buf holds at least 128 characters. */
static size_t format_coord(float v, char *buf) {
    uint32_t bits;
    memcpy(&bits, &v, sizeof(bits));
    bool neg = signbit(v);
    double a = fabs((double)v);
    size_t big = a >= 1e9 ? format_big(v, bits, buf) : 0;
    if (big)
        return big;
    /* Fast: c = round(a * 10^p) for growing p, with its neighbours because the product
     * is not exact; every candidate is checked by reading it back. */
    double scale = 1;
    for (int p = 0; p <= 60; p++, scale *= 10) {
        double sc = a * scale;
        if (sc >= 9.0e18)
            break;
        uint64_t c = (uint64_t)(sc + 0.5);
        size_t n = fixed_text(buf, neg, c, p);
        if (reads_back(buf, n, bits))
            return n;
        if (c > 0 && reads_back(buf, n = fixed_text(buf, neg, c - 1, p), bits))
            return n;
        if (reads_back(buf, n = fixed_text(buf, neg, c + 1, p), bits))
            return n;
    }
    /* Huge values (and anything the loop missed): the C library's exact decimal. */
    for (int p = 0; p <= 80; p++) {
        int n = snprintf(buf, 128, "%.*f", p, (double)v);
        if (n > 0 && n < 128 && reads_back(buf, (size_t)n, bits))
            return (size_t)n;
    }
    return 0;
}

/* A double (rate, time) with the fewest decimals from lo that reads back exactly, in
 * fixed notation when it is of a reasonable size, else in %g form. */
static int format_double(double v, int lo, char *buf, size_t cap) {
    double got;
    int n;
    if (fabs(v) < 1e15 && (v == 0 || fabs(v) >= 1e-4))
        for (int p = lo; p <= 17; p++) {
            n = snprintf(buf, cap, "%.*f", p, v);
            if (n > 0 && (size_t)n < cap && field_double(buf, buf + n, &got) == 0 && got == v)
                return n;
        }
    for (int p = 1; p <= 17; p++) {
        n = snprintf(buf, cap, "%.*g", p, v);
        if (n > 0 && (size_t)n < cap && field_double(buf, buf + n, &got) == 0 && got == v)
            return n;
    }
    return snprintf(buf, cap, "%.17g", v);
}

/* Text that cannot break the tab-separated layout: tabs and line breaks become '_'. */
static int put_clean(tf_buf *out, const char *s, size_t n) {
    int r = tf_buf_reserve(out, n);
    if (r < 0)
        return r;
    for (size_t i = 0; i < n; i++) {
        char c = s[i];
        if (c == '\t' || c == '\r' || c == '\n')
            c = '_';
        out->data[out->len++] = (uint8_t)c;
    }
    return 0;
}

static void trim(const char **s, size_t *n) {
    while (*n && **s == ' ') {
        (*s)++;
        (*n)--;
    }
    while (*n && (*s)[*n - 1] == ' ')
        (*n)--;
}

static int write_names(const tf_take *t, tf_buf *out) {
    char **labels;
    int r = tf_take_body_labels(t, &labels);
    if (r == 0)
        r = tf_buf_printf(out, "Frame#\tTime");
    for (uint32_t m = 0; r == 0 && m < t->n_markers; m++) {
        r = tf_buf_append(out, "\t", 1);
        /* Markers outside every body (a take never grouped) get no prefix. */
        uint32_t b = t->n_bodies;
        for (uint32_t i = 0; labels && i < t->n_bodies; i++)
            if (m >= t->bodies[i].first && m - t->bodies[i].first < t->bodies[i].count)
                b = i;
        if (r == 0 && labels && b < t->n_bodies)
            r = tf_buf_printf(out, "%s:", labels[b]);
        const char *s = t->names[m] ? t->names[m] : "";
        size_t n = strlen(s);
        trim(&s, &n);
        /* An empty name would read back as unnamed; write that name outright, so a
         * prefix never stands alone ("Body:" is not a prefix to the reader). */
        if (r == 0 && n == 0)
            r = tf_buf_printf(out, "Unnamed_%u", m + 1);
        else if (r == 0)
            r = put_clean(out, s, n);
        if (r == 0)
            r = tf_buf_append(out, "\t\t", 2);
    }
    if (r == 0)
        r = tf_buf_append(out, "\t\r\n", 3);
    tf_take_free_labels(labels, t->n_bodies);
    return r;
}

static int write_body(const tf_take *t, const char *file_name, tf_buf *out) {
    char rate[64], num[128];
    format_double(t->rate_hz, 2, rate, sizeof(rate));
    int r = tf_buf_append(out, "PathFileType\t4\t(X/Y/Z)\t", 23);
    if (r == 0 && file_name)
        r = put_clean(out, file_name, strlen(file_name));
    if (r == 0)
        r = tf_buf_printf(out, "\r\nDataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\t"
                               "OrigDataRate\tOrigDataStartFrame\tOrigNumFrames\r\n");
    if (r == 0)
        r = tf_buf_printf(out, "%s\t%s\t%u\t%u\t", rate, rate, t->n_frames, t->n_markers);
    size_t un = strnlen(t->units, sizeof(t->units));
    const char *us = t->units;
    trim(&us, &un);
    if (r == 0)
        r = un ? put_clean(out, us, un) : tf_buf_append(out, "mm", 2);
    if (r == 0)
        r = tf_buf_printf(out, "\t%s\t%d\t%u\r\n", rate, (int)t->first_frame, t->n_frames);
    if (r == 0)
        r = write_names(t, out);
    if (r == 0)
        r = tf_buf_append(out, "\t", 1);
    for (uint32_t m = 0; r == 0 && m < t->n_markers; m++)
        r = tf_buf_printf(out, "\tX%u\tY%u\tZ%u", m + 1, m + 1, m + 1);
    if (r == 0)
        r = tf_buf_append(out, "\t\r\n\r\n", 5);

    /* Rows. Frame numbers count on from first_frame as the take has it, even when that is
     * 0 or negative: rewriting them (say 0 -> 1) would shift every frame against the
     * stream or file the take came from, and readers (OpenSim included) go by the Time
     * column and DataRate, not by the frame numbers. Time is row index / rate, so the
     * first row is at 0 s as in Motion Analysis exports. */
    size_t per_row = 160 + (size_t)t->n_markers * 3 * 130;
    for (uint32_t f = 0; r == 0 && f < t->n_frames; f++) {
        if ((r = tf_buf_reserve(out, per_row)) < 0)
            break;
        char *w = (char *)out->data + out->len;
        w += snprintf(w, 24, "%lld", (long long)t->first_frame + f);
        *w++ = '\t';
        /* A time too large for a double (absurdly small rates) is left blank. */
        double time = (double)f / t->rate_hz;
        if (isfinite(time)) {
            int tn = format_double(time, 3, num, sizeof(num));
            memcpy(w, num, (size_t)tn);
            w += tn;
        }
        for (uint32_t m = 0; m < t->n_markers; m++) {
            const float *p = tf_take_at(t, f, m);
            if (isinf(p[0]) || isinf(p[1]) || isinf(p[2])) {
                r = TF_E_RANGE;
                break;
            }
            if (isnan(p[0]) || isnan(p[1]) || isnan(p[2])) {
                memcpy(w, "\t\t\t", 3);
                w += 3;
                continue;
            }
            for (int c = 0; c < 3; c++) {
                *w++ = '\t';
                size_t n = format_coord(p[c], w);
                if (n == 0) {
                    r = TF_E_RANGE;
                    break;
                }
                w += n;
            }
            if (r < 0)
                break;
        }
        memcpy(w, "\t\r\n", 3);
        w += 3;
        out->len = (size_t)(w - (char *)out->data);
    }
    return r;
}

int tf_trc_write(const tf_take *t, const char *file_name, tf_buf *out) {
    if (!t || !out || !(t->rate_hz > 0) || isinf(t->rate_hz) ||
        (t->n_markers && !t->names) || ((size_t)t->n_frames * t->n_markers != 0 && !t->xyz))
        return TF_E_ARG;
    size_t start = out->len;
    int r = write_body(t, file_name, out);
    if (r < 0)
        out->len = start;
    return r;
}
