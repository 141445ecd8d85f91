/* C3D reader and writer on memory buffers: Intel, DEC and MIPS files, integer and float storage. */
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

enum {
    C3D_BLOCK = 512,
    C3D_KEY = 0x50,
    PROC_INTEL = 84,
    PROC_DEC = 85,
    PROC_MIPS = 86,
    /* POINT:LABELS plus LABELS2 .. LABELS<n>: 65535 points at 255 labels a parameter need
     * 258 of them. */
    MAX_LABEL_PARAMS = 260,
    /* Parameter dimensions are bytes, so a label is at most 255 characters. */
    MAX_LABEL_WIDTH = 255,
    /* Writers keep every parameter entry below 32767 bytes, because its "next" pointer is a
     * signed 16-bit word for most readers. */
    MAX_ENTRY = 32000,
};

/* ---- reading ---- */

typedef struct c3d_src {
    const uint8_t *buf;
    size_t len;
    int proc;
} c3d_src;

static float bits_float(uint32_t u) {
    float f;
    memcpy(&f, &u, sizeof(f));
    return f;
}

static uint32_t float_bits(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof(u));
    return u;
}

static uint32_t le32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

/* A VAX F-float whose two 16-bit halves have already been swapped into IEEE order. Its
 * exponent bias is 128 against IEEE's 127 and its hidden bit stands for 0.5 instead of 1,
 * so the same bits read as IEEE are four times the value; subtracting 2 from the exponent
 * divides exactly. An exponent of 0 is zero (or, with the sign set, the "reserved operand"
 * that a VAX traps on, which here becomes NaN, i.e. missing). */
static float vax_float(uint32_t u) {
    uint32_t e = (u >> 23) & 0xff;
    if (e > 2)
        return bits_float(u - (2u << 23));
    if (e == 0)
        return (u & 0x80000000u) ? NAN : 0.0f;
    return bits_float(u) / 4.0f;
}

/* Callers have checked that the bytes exist. */
static uint16_t rd_u16(const c3d_src *s, size_t off) {
    const uint8_t *p = s->buf + off;
    if (s->proc == PROC_MIPS)
        return (uint16_t)(p[0] << 8 | p[1]);
    return (uint16_t)(p[0] | p[1] << 8);
}

static float rd_f32(const c3d_src *s, size_t off) {
    const uint8_t *p = s->buf + off;
    if (s->proc == PROC_MIPS)
        return bits_float((uint32_t)p[0] << 24 | (uint32_t)p[1] << 16 | (uint32_t)p[2] << 8 |
                          p[3]);
    if (s->proc == PROC_DEC)
        return vax_float((uint32_t)p[2] | (uint32_t)p[3] << 8 | (uint32_t)p[0] << 16 |
                         (uint32_t)p[1] << 24);
    return bits_float(le32(p));
}

static int fail(tf_parse_err *err, int code, size_t off, const char *fmt, ...)
    __attribute__((format(printf, 4, 5)));

static int fail(tf_parse_err *err, int code, size_t off, const char *fmt, ...) {
    if (err) {
        err->code = code;
        err->line = 0;
        err->offset = off > (size_t)0x7fffffffffffffff ? -1 : (long)off;
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err->msg, sizeof(err->msg), fmt, ap);
        va_end(ap);
    }
    return code;
}

/* One parameter of interest, located and bounds-checked. */
typedef struct c3d_param {
    bool found;
    size_t off;   /* byte offset of the entry, for messages */
    int type;     /* -1 char, 1 byte, 2 int16, 4 float */
    size_t width; /* first dimension (1 for a scalar) */
    size_t rows;  /* product of the other dimensions (1 when there are none) */
    size_t count; /* width * rows elements */
    size_t data;  /* byte offset of element 0 */
} c3d_param;

typedef struct c3d_params {
    int g_point, g_analog, g_trial;
    c3d_param used, scale, rate, data_start, frames, units;
    c3d_param labels[MAX_LABEL_PARAMS]; /* [0] LABELS, [k] LABELS<k+1> */
    c3d_param a_used, a_rate;
    c3d_param t_start, t_end;
} c3d_params;

typedef struct c3d_walk {
    size_t pos, limit;
    bool done;
} c3d_walk;

typedef struct c3d_entry {
    size_t off;
    int id;
    const uint8_t *name;
    size_t name_len;
    size_t body; /* first byte after the "next" word */
} c3d_entry;

/* The next group or parameter of the chain: 1 with *e filled, 0 at the end, or an error.
 * The "next" word is read as unsigned, so the walk always moves forward and ends; entries
 * past 32 KB (which some writers produce) then still link correctly. */
static int walk_next(const c3d_src *s, c3d_walk *w, c3d_entry *e, tf_parse_err *err) {
    if (w->done || w->pos >= w->limit)
        return 0;
    size_t p = w->pos;
    if (s->len - p < 2)
        return fail(err, TF_E_TRUNCATED, p,
                    "the C3D parameter entry at byte %zu is cut off by the end of the file", p);
    int name_len = (int8_t)s->buf[p];
    if (name_len == 0)
        return 0;
    size_t n = (size_t)(name_len < 0 ? -name_len : name_len);
    if (s->len - p - 2 < n + 2)
        return fail(err, TF_E_TRUNCATED, p,
                    "the C3D parameter entry at byte %zu is cut off by the end of the file", p);
    uint16_t next = rd_u16(s, p + 2 + n);
    if (next == 1)
        return fail(err, TF_E_SYNTAX, p + 2 + n,
                    "the C3D parameter entry at byte %zu points into its own link word", p);
    *e = (c3d_entry){.off = p,
                     .id = (int8_t)s->buf[p + 1],
                     .name = s->buf + p + 2,
                     .name_len = n,
                     .body = p + 4 + n};
    if (next == 0) {
        w->done = true;
    } else {
        w->pos = p + 2 + n + next;
        if (w->pos > s->len)
            return fail(err, TF_E_TRUNCATED, p + 2 + n,
                        "the C3D parameter entry at byte %zu links to byte %zu, past the end of "
                        "the file (%zu bytes)",
                        p, w->pos, s->len);
    }
    return 1;
}

static bool name_is(const c3d_entry *e, const char *want) {
    size_t n = strlen(want);
    if (e->name_len != n)
        return false;
    for (size_t i = 0; i < n; i++) {
        uint8_t c = e->name[i];
        if (c >= 'a' && c <= 'z')
            c = (uint8_t)(c - 'a' + 'A');
        if (c != (uint8_t)want[i])
            return false;
    }
    return true;
}

/* "LABELS" -> 0, "LABELS2" -> 1, ... ; -1 for anything else. */
static int labels_index(const c3d_entry *e) {
    if (e->name_len < 6 || e->name_len > 9)
        return -1;
    c3d_entry head = *e;
    head.name_len = 6;
    if (!name_is(&head, "LABELS"))
        return -1;
    if (e->name_len == 6)
        return 0;
    if (e->name[6] == '0')
        return -1;
    int k = 0;
    for (size_t i = 6; i < e->name_len; i++) {
        if (e->name[i] < '0' || e->name[i] > '9')
            return -1;
        k = k * 10 + (e->name[i] - '0');
    }
    return k >= 2 && k <= MAX_LABEL_PARAMS ? k - 1 : -1;
}

static int parse_param(const c3d_src *s, const c3d_entry *e, c3d_param *ret, tf_parse_err *err) {
    if (ret->found)
        return 0; /* the first of duplicated parameters wins */
    size_t q = e->body;
    if (q > s->len || s->len - q < 2)
        return fail(err, TF_E_TRUNCATED, e->off,
                    "the C3D parameter %.*s at byte %zu is cut off by the end of the file",
                    (int)e->name_len, (const char *)e->name, e->off);
    int type = (int8_t)s->buf[q];
    size_t nd = s->buf[q + 1];
    if (type != -1 && type != 1 && type != 2 && type != 4)
        return fail(err, TF_E_SYNTAX, q, "the C3D parameter %.*s at byte %zu has type %d",
                    (int)e->name_len, (const char *)e->name, e->off, type);
    if (s->len - q - 2 < nd)
        return fail(err, TF_E_TRUNCATED, q,
                    "the dimensions of C3D parameter %.*s run past the end of the file",
                    (int)e->name_len, (const char *)e->name);
    size_t data = q + 2 + nd, avail = s->len - data, elem = (size_t)(type < 0 ? 1 : type);
    size_t width = nd ? s->buf[q + 2] : 1, rows = 1;
    /* The product stops growing once it passes the bytes available (each factor is at most
     * 255, so it cannot overflow first); the check below then rejects it. */
    for (size_t i = 1; i < nd && rows <= avail; i++)
        rows *= s->buf[q + 2 + i];
    if (width == 0 && rows > avail)
        rows = avail; /* zero-width strings: nothing to read, only a count to bound */
    if ((width && rows > avail / width) || (width * rows != 0 && elem > avail / (width * rows)))
        return fail(err, TF_E_COUNT, q,
                    "the C3D parameter %.*s at byte %zu announces more data than the file holds",
                    (int)e->name_len, (const char *)e->name, e->off);
    *ret = (c3d_param){.found = true,
                       .off = e->off,
                       .type = type,
                       .width = width,
                       .rows = rows,
                       .count = width * rows,
                       .data = data};
    return 0;
}

/* Element i as a number; int16 words read as unsigned when `u16`, since counts such as
 * POINT:USED and POINT:FRAMES are stored signed but mean unsigned. */
static bool param_num(const c3d_src *s, const c3d_param *p, size_t i, bool u16, double *ret) {
    if (!p->found || i >= p->count || p->type == -1)
        return false;
    double v;
    if (p->type == 1)
        v = s->buf[p->data + i];
    else if (p->type == 2)
        v = u16 ? (double)rd_u16(s, p->data + 2 * i) : (double)(int16_t)rd_u16(s, p->data + 2 * i);
    else
        v = rd_f32(s, p->data + 4 * i);
    if (!isfinite(v))
        return false;
    *ret = v;
    return true;
}

/* A whole number in [lo, hi]. */
static bool param_uint(const c3d_src *s, const c3d_param *p, double lo, double hi, uint32_t *ret) {
    double v;
    if (!param_num(s, p, 0, true, &v) || v < lo || v > hi)
        return false;
    *ret = (uint32_t)v;
    return true;
}

/* A 32-bit value stored as two 16-bit words, low first (TRIAL:ACTUAL_*_FIELD). */
static bool param_u32(const c3d_src *s, const c3d_param *p, uint32_t *ret) {
    if (!p->found || p->type != 2 || p->count < 2)
        return false;
    *ret = (uint32_t)rd_u16(s, p->data) | (uint32_t)rd_u16(s, p->data + 2) << 16;
    return true;
}

/* Walks the parameter chain twice: groups first (a group may follow its parameters), then
 * the parameters of POINT, ANALOG and TRIAL. */
static int read_params(const c3d_src *s, size_t start, size_t limit, c3d_params *ret,
                       tf_parse_err *err) {
    c3d_entry e;
    c3d_walk w = {.pos = start, .limit = limit};
    int r;
    while ((r = walk_next(s, &w, &e, err)) > 0) {
        if (e.id >= 0)
            continue;
        int *slot = name_is(&e, "POINT")    ? &ret->g_point
                    : name_is(&e, "ANALOG") ? &ret->g_analog
                    : name_is(&e, "TRIAL")  ? &ret->g_trial
                                            : NULL;
        if (slot && *slot == 0)
            *slot = -e.id;
    }
    if (r < 0)
        return r;
    w = (c3d_walk){.pos = start, .limit = limit};
    while ((r = walk_next(s, &w, &e, err)) > 0) {
        c3d_param *p = NULL;
        if (e.id <= 0)
            continue;
        if (e.id == ret->g_point) {
            int k = labels_index(&e);
            p = k >= 0                          ? &ret->labels[k]
                : name_is(&e, "USED")       ? &ret->used
                : name_is(&e, "SCALE")      ? &ret->scale
                : name_is(&e, "RATE")       ? &ret->rate
                : name_is(&e, "DATA_START") ? &ret->data_start
                : name_is(&e, "FRAMES")     ? &ret->frames
                : name_is(&e, "UNITS")      ? &ret->units
                                            : NULL;
        } else if (e.id == ret->g_analog) {
            p = name_is(&e, "USED") ? &ret->a_used : name_is(&e, "RATE") ? &ret->a_rate : NULL;
        } else if (e.id == ret->g_trial) {
            p = name_is(&e, "ACTUAL_START_FIELD") ? &ret->t_start
                : name_is(&e, "ACTUAL_END_FIELD") ? &ret->t_end
                                                  : NULL;
        }
        if (p && (r = parse_param(s, &e, p, err)) < 0)
            return r;
    }
    return r;
}

/* A label from a space-padded field: cut at the first NUL, trimmed on both sides. */
static char *trimmed(const uint8_t *p, size_t n) {
    const uint8_t *nul = memchr(p, 0, n);
    if (nul)
        n = (size_t)(nul - p);
    while (n && (*p == ' ' || *p == '\t')) {
        p++;
        n--;
    }
    while (n && (p[n - 1] == ' ' || p[n - 1] == '\t' || p[n - 1] == '\r' || p[n - 1] == '\n'))
        n--;
    char *c = malloc(n + 1);
    if (c) {
        memcpy(c, p, n);
        c[n] = '\0';
    }
    return c;
}

static char *numbered_name(uint32_t m) {
    char tmp[24];
    snprintf(tmp, sizeof(tmp), "Marker%u", m + 1);
    return trimmed((const uint8_t *)tmp, strlen(tmp));
}

/* Names from LABELS, LABELS2, ... in order; points without a label (or with a blank one)
 * are numbered, so every marker has a name. */
static int read_labels(const c3d_src *s, const c3d_params *ps, tf_take *t) {
    uint32_t m = 0;
    for (int k = 0; k < MAX_LABEL_PARAMS && m < t->n_markers; k++) {
        const c3d_param *p = &ps->labels[k];
        if (!p->found || p->type != -1)
            break;
        for (size_t row = 0; row < p->rows && m < t->n_markers; row++, m++) {
            char *name = trimmed(s->buf + p->data + row * p->width, p->width);
            if (name && !*name) {
                free(name);
                name = numbered_name(m);
            }
            if (!name)
                return TF_E_NOMEM;
            t->names[m] = name;
        }
    }
    for (; m < t->n_markers; m++)
        if (!(t->names[m] = numbered_name(m)))
            return TF_E_NOMEM;
    return 0;
}

static void read_units(const c3d_src *s, const c3d_params *ps, tf_take *t) {
    const c3d_param *p = &ps->units;
    char *u = NULL;
    if (p->found && p->type == -1 && p->count > 0)
        u = trimmed(s->buf + p->data, p->width ? p->width : p->count);
    if (u && *u && strlen(u) < sizeof(t->units))
        memcpy(t->units, u, strlen(u) + 1);
    else
        memcpy(t->units, "mm", 3);
    free(u);
}

/* Marks a point missing by any of the conventions real files use: a negative residual
 * (Vicon, Motion Analysis, OptiTrack), x = y = z = 0 (Qualisys, whose residual stays
 * positive), or a NaN coordinate (kineticstoolkit). Infinities count as missing too, so
 * every visible value is finite. */
static inline void put_point(float *dst, float x, float y, float z, bool negative_residual) {
    bool missing = negative_residual || (x == 0.0f && y == 0.0f && z == 0.0f) || !isfinite(x) ||
                   !isfinite(y) || !isfinite(z);
    dst[0] = missing ? NAN : x;
    dst[1] = missing ? NAN : y;
    dst[2] = missing ? NAN : z;
}

/* In float storage the residual word is a float holding the 16-bit integer word (camera
 * mask high, residual low); its sign bit marks a missing point. Qualisys stores the word
 * 0xFFFF (-1) as 65535.0, so values of 32768 and up are negative words too. */
static inline bool float_residual_negative(float r) {
    if (r < 0.0f)
        return true;
    if (!(r < 2147483648.0f)) /* NaN or too large to be a word */
        return false;
    return ((uint32_t)r & 0x8000u) != 0;
}

static void read_points(const c3d_src *s, tf_take *t, size_t data_off, size_t frame_bytes,
                        bool is_float, float scale) {
    uint32_t n = t->n_markers;
    for (uint32_t f = 0; f < t->n_frames; f++) {
        const uint8_t *p = s->buf + data_off + (size_t)f * frame_bytes;
        float *dst = tf_take_at(t, f, 0);
        if (is_float && s->proc == PROC_INTEL) {
            /* The common case (Vicon, Cortex, Qualisys, OptiTrack) gets its own loop. */
            for (uint32_t m = 0; m < n; m++, p += 16, dst += 3)
                put_point(dst, bits_float(le32(p)), bits_float(le32(p + 4)),
                          bits_float(le32(p + 8)),
                          float_residual_negative(bits_float(le32(p + 12))));
        } else if (is_float) {
            size_t off = (size_t)(p - s->buf);
            for (uint32_t m = 0; m < n; m++, off += 16, dst += 3)
                put_point(dst, rd_f32(s, off), rd_f32(s, off + 4), rd_f32(s, off + 8),
                          float_residual_negative(rd_f32(s, off + 12)));
        } else {
            size_t off = (size_t)(p - s->buf);
            for (uint32_t m = 0; m < n; m++, off += 8, dst += 3) {
                int16_t x = (int16_t)rd_u16(s, off), y = (int16_t)rd_u16(s, off + 2),
                        z = (int16_t)rd_u16(s, off + 4), r = (int16_t)rd_u16(s, off + 6);
                bool zero = x == 0 && y == 0 && z == 0;
                put_point(dst, (float)x * scale, (float)y * scale, (float)z * scale,
                          r < 0 || zero);
            }
        }
    }
}

/* Whether `frames` frames of `frame_bytes` fit in `avail` bytes, without overflow. */
static bool frames_fit(uint64_t frames, uint64_t frame_bytes, size_t avail) {
    return frame_bytes == 0 || frames <= (uint64_t)avail / frame_bytes;
}

int tf_c3d_read(tf_take *ret, const uint8_t *buf, size_t len, const char *stem,
                tf_parse_err *err) {
    if (!ret || (!buf && len))
        return fail(err, TF_E_ARG, 0, "no take or no buffer given to the C3D reader");
    if (len < C3D_BLOCK)
        return fail(err, TF_E_TRUNCATED, len,
                    "a C3D file starts with a 512-byte header block; this one has %zu bytes", len);
    if (buf[1] != C3D_KEY)
        return fail(err, TF_E_MAGIC, 1,
                    "byte 1 of a C3D header must be 0x50; this file has 0x%02x", buf[1]);
    if (buf[0] < 2)
        return fail(err, TF_E_RANGE, 0,
                    "the C3D header puts the parameter section in block %u, inside the header",
                    buf[0]);
    size_t poff = (size_t)(buf[0] - 1) * C3D_BLOCK;
    if (poff > len || len - poff < 4)
        return fail(err, TF_E_TRUNCATED, poff > len ? len : poff,
                    "the C3D parameter section (block %u, byte %zu) starts past the end of the "
                    "file (%zu bytes)",
                    buf[0], poff, len);
    c3d_src s = {.buf = buf, .len = len, .proc = buf[poff + 3]};
    if (s.proc != PROC_INTEL && s.proc != PROC_DEC && s.proc != PROC_MIPS)
        return fail(err, TF_E_UNSUPPORTED, poff + 3,
                    "unknown C3D processor type %d (84 Intel, 85 DEC, 86 MIPS expected)", s.proc);

    uint32_t h_points = rd_u16(&s, 2), h_analog = rd_u16(&s, 4), h_first = rd_u16(&s, 6),
             h_last = rd_u16(&s, 8), h_dstart = rd_u16(&s, 16), h_aspf = rd_u16(&s, 18);
    float h_scale = rd_f32(&s, 12), h_rate = rd_f32(&s, 20);

    /* The chain ends at the data (by the header) or at the block count of the parameter
     * header, whichever is later: some writers get the block count wrong. */
    size_t limit = poff + (size_t)buf[poff + 2] * C3D_BLOCK;
    size_t h_doff = h_dstart ? (size_t)(h_dstart - 1) * C3D_BLOCK : 0;
    if (h_doff > limit)
        limit = h_doff;
    if (limit > len)
        limit = len;

    c3d_params *ps = calloc(1, sizeof(*ps));
    if (!ps)
        return fail(err, TF_E_NOMEM, 0, "out of memory reading C3D parameters");
    int r = read_params(&s, poff + 4, limit, ps, err);
    if (r < 0) {
        free(ps);
        return r;
    }

    uint32_t n_points = h_points, data_start = h_dstart;
    param_uint(&s, &ps->used, 0, 65535, &n_points);
    param_uint(&s, &ps->data_start, 1, 65535, &data_start);
    double scale_param = NAN, v;
    if (param_num(&s, &ps->scale, 0, false, &v))
        scale_param = v;
    bool is_float = isnan(scale_param) ? h_scale < 0.0f : scale_param < 0.0;
    /* For integer storage the header's scale is preferred when it is usable: the two agree
     * in every sample file but MACsample.c3d, whose parameter (0.0215) makes a 19 cm foot
     * 7.5 cm long and whose header (0.0551) gives plausible anatomy. */
    float scale = fabsf(h_scale);
    if (!(isfinite(scale) && scale > 0.0f))
        scale = (float)fabs(scale_param);
    double rate = NAN;
    if (param_num(&s, &ps->rate, 0, false, &v) && v > 0.0)
        rate = v;
    else if (isfinite(h_rate) && h_rate > 0.0f)
        rate = h_rate;

    if (n_points == 0)
        r = fail(err, TF_E_UNSUPPORTED, 2, "the C3D file holds no 3D points");
    else if (isnan(rate))
        r = fail(err, TF_E_RANGE, 20, "the C3D file gives no usable point frame rate");
    else if (!is_float && !(isfinite(scale) && scale > 0.0f))
        r = fail(err, TF_E_RANGE, 12,
                 "the C3D file stores integers but gives no usable scale factor");
    else if (data_start < 2)
        r = fail(err, TF_E_RANGE, ps->data_start.found ? ps->data_start.off : 16,
                 "the C3D data start block %u lies inside the header", data_start);
    else if ((size_t)(data_start - 1) * C3D_BLOCK > len)
        r = fail(err, TF_E_TRUNCATED, len,
                 "the C3D data section (block %u) starts past the end of the file (%zu bytes)",
                 data_start, len);
    if (r < 0) {
        free(ps);
        return r;
    }
    size_t data_off = (size_t)(data_start - 1) * C3D_BLOCK, avail = len - data_off;

    /* Frames: the header's 16-bit first/last frame, unless the last frame is saturated at
     * 65535 (or the pair is inconsistent); then the 32-bit TRIAL:ACTUAL_*_FIELD pair, or
     * else POINT:FRAMES (an int16 read unsigned, or a float). */
    int64_t first_frame = h_first;
    uint64_t n_frames = 0;
    bool have_frames = false;
    if (h_last + 1 >= h_first && h_last != 65535) {
        n_frames = h_last + 1 - h_first;
        have_frames = true;
    } else {
        uint32_t ts, te, pf;
        if (param_u32(&s, &ps->t_start, &ts) && param_u32(&s, &ps->t_end, &te) &&
            (uint64_t)te + 1 >= ts) {
            n_frames = (uint64_t)te + 1 - ts;
            first_frame = ts;
            have_frames = true;
        } else {
            if (h_last + 1 >= h_first) {
                n_frames = h_last + 1 - h_first;
                have_frames = true;
            }
            if (param_uint(&s, &ps->frames, 0, 4294967295.0, &pf) &&
                (!have_frames || pf > n_frames)) {
                n_frames = pf;
                have_frames = true;
            }
        }
    }
    if (first_frame > INT32_MAX)
        first_frame = INT32_MAX;

    /* Analog samples interleaved with each frame: ANALOG:USED channels times
     * ANALOG:RATE / POINT:RATE samples, falling back on the header's word 3 when the
     * parameters are absent or do not make the data fit. */
    uint64_t analog = h_analog;
    bool analog_params = false;
    uint32_t a_used;
    if (param_uint(&s, &ps->a_used, 0, 65535, &a_used)) {
        double ar;
        uint64_t spf = h_aspf;
        if (param_num(&s, &ps->a_rate, 0, false, &ar) && ar > 0.0 && ar / rate < 65535.5)
            spf = (uint64_t)llround(ar / rate);
        analog = a_used * spf;
        analog_params = true;
    }
    uint64_t word = is_float ? 4 : 2;
    uint64_t frame_bytes = ((uint64_t)n_points * 4 + analog) * word;
    if (have_frames && analog_params && analog != h_analog &&
        !frames_fit(n_frames, frame_bytes, avail) &&
        frames_fit(n_frames, ((uint64_t)n_points * 4 + h_analog) * word, avail)) {
        analog = h_analog;
        frame_bytes = ((uint64_t)n_points * 4 + analog) * word;
    }

    if (!have_frames)
        r = fail(err, TF_E_RANGE, 8,
                 "the C3D header's frames %u..%u are inconsistent and nothing else gives a count",
                 h_first, h_last);
    else if (n_frames > UINT32_MAX)
        r = fail(err, TF_E_RANGE, 8, "the C3D file announces %llu frames, too many",
                 (unsigned long long)n_frames);
    else if (!frames_fit(n_frames, frame_bytes, avail))
        r = fail(err, TF_E_TRUNCATED, len,
                 "the C3D data section (byte %zu) should hold %llu frames of %llu bytes but the "
                 "file ends at byte %zu",
                 data_off, (unsigned long long)n_frames, (unsigned long long)frame_bytes, len);
    if (r < 0) {
        free(ps);
        return r;
    }

    /* Allocation is bounded now: every point of every frame has at least 8 file bytes. */
    tf_take t;
    tf_take_init(&t);
    r = tf_take_alloc(&t, (uint32_t)n_frames, n_points);
    if (r == 0)
        r = read_labels(&s, ps, &t);
    if (r == 0) {
        t.rate_hz = rate;
        t.first_frame = (int32_t)first_frame;
        read_units(&s, ps, &t);
        read_points(&s, &t, data_off, (size_t)frame_bytes, is_float, scale);
        r = tf_take_group_bodies(&t, stem);
    }
    free(ps);
    if (r < 0) {
        tf_take_done(&t);
        return fail(err, r, 0, "out of memory reading a C3D file of %zu bytes", len);
    }
    *ret = t;
    return 0;
}

/* ---- writing ---- */

static void put16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

/* Parameter section under construction; `link` is where the last entry's "next" word is,
 * so the final entry can be given a zero link that ends the chain. */
typedef struct c3d_out {
    tf_buf b;
    size_t link;
    int r;
} c3d_out;

static void out_bytes(c3d_out *o, const void *p, size_t n) {
    if (o->r == 0)
        o->r = tf_buf_append(&o->b, p, n);
}

static void out_u8(c3d_out *o, uint8_t v) { out_bytes(o, &v, 1); }

/* Starts an entry (group when id < 0) and leaves its link word to patch. */
static void entry_start(c3d_out *o, int id, const char *name) {
    uint8_t head[2] = {(uint8_t)strlen(name), (uint8_t)(int8_t)id};
    out_bytes(o, head, 2);
    out_bytes(o, name, strlen(name));
    o->link = o->b.len;
    out_bytes(o, "\0\0", 2);
}

static void entry_end(c3d_out *o, const char *desc) {
    out_u8(o, (uint8_t)strlen(desc));
    out_bytes(o, desc, strlen(desc));
    if (o->r == 0) {
        size_t next = o->b.len - o->link;
        if (next > 0x7fff)
            o->r = TF_E_RANGE;
        else
            put16(o->b.data + o->link, (uint16_t)next);
    }
}

static void put_group(c3d_out *o, int id, const char *name, const char *desc) {
    entry_start(o, -id, name);
    entry_end(o, desc);
}

/* A parameter whose data (already little-endian) is `n` bytes. */
static void put_param(c3d_out *o, int gid, const char *name, int type, size_t nd,
                      const uint8_t *dims, const void *data, size_t n, const char *desc) {
    entry_start(o, gid, name);
    out_u8(o, (uint8_t)(int8_t)type);
    out_u8(o, (uint8_t)nd);
    out_bytes(o, dims, nd);
    out_bytes(o, data, n);
    entry_end(o, desc);
}

static void put_i16(c3d_out *o, int gid, const char *name, uint16_t v, const char *desc) {
    uint8_t d[2];
    put16(d, v);
    put_param(o, gid, name, 2, 0, NULL, d, 2, desc);
}

static void put_f32(c3d_out *o, int gid, const char *name, float v, const char *desc) {
    uint8_t d[4];
    put32(d, float_bits(v));
    put_param(o, gid, name, 4, 0, NULL, d, 4, desc);
}

static void put_text(c3d_out *o, int gid, const char *name, const char *text, const char *desc) {
    size_t n = strlen(text);
    uint8_t dims[1] = {(uint8_t)(n > 255 ? 255 : n)};
    put_param(o, gid, name, -1, 1, dims, text, dims[0], desc);
}

/* A string array as BASE, BASE2, BASE3 ..., each [width, rows] with rows <= 255 and the
 * entry below MAX_ENTRY bytes. Strings longer than 255 are cut. */
static void put_strings(c3d_out *o, int gid, const char *base, char *const *s, uint32_t n,
                        const char *desc) {
    size_t width = 1;
    for (uint32_t i = 0; i < n; i++)
        if (s[i] && strlen(s[i]) > width)
            width = strlen(s[i]);
    if (width > MAX_LABEL_WIDTH)
        width = MAX_LABEL_WIDTH;
    size_t per = MAX_ENTRY / width;
    if (per > 255)
        per = 255;
    uint8_t *row = malloc(width * per);
    if (!row) {
        o->r = o->r ? o->r : TF_E_NOMEM;
        return;
    }
    uint32_t i = 0;
    for (unsigned k = 1; o->r == 0 && (i < n || k == 1); k++) {
        size_t rows = n - i < per ? n - i : per;
        memset(row, ' ', width * rows);
        for (size_t j = 0; j < rows; j++) {
            const char *str = s[i + j] ? s[i + j] : "";
            size_t l = strlen(str);
            memcpy(row + j * width, str, l < width ? l : width);
        }
        char name[32];
        if (k == 1)
            snprintf(name, sizeof(name), "%s", base);
        else
            snprintf(name, sizeof(name), "%s%u", base, k);
        uint8_t dims[2] = {(uint8_t)width, (uint8_t)rows};
        put_param(o, gid, name, -1, 2, dims, row, width * rows, desc);
        i += (uint32_t)rows;
    }
    free(row);
}

static char *join_label(const char *body, const char *name) {
    size_t bl = strlen(body), nl = strlen(name);
    char *c = malloc(bl + nl + 2);
    if (c) {
        memcpy(c, body, bl);
        c[bl] = ':';
        memcpy(c + bl + 1, name, nl + 1);
    }
    return c;
}

/* Labels ("Body:Marker" when the take needs body prefixes to read back the same, see
 * tf_take_body_labels) and per-marker body names. */
static int make_labels(const tf_take *t, char ***ret_labels, char ***ret_bodies) {
    uint32_t n = t->n_markers;
    char **prefixes;
    int r = tf_take_body_labels(t, &prefixes);
    if (r < 0)
        return r;
    char **labels = calloc(n ? n : 1, sizeof(*labels));
    char **bodies = calloc(n ? n : 1, sizeof(*bodies));
    if (!labels || !bodies)
        r = TF_E_NOMEM;
    for (uint32_t m = 0; r == 0 && m < n; m++) {
        /* A marker without a name, or with a blank one, is numbered as the reader would. */
        const char *name = t->names && t->names[m] ? t->names[m] : "";
        char *plain = trimmed((const uint8_t *)name, strlen(name));
        if (plain && !*plain) {
            free(plain);
            plain = numbered_name(m);
        }
        uint32_t b = tf_take_body_of(t, m);
        const char *body = t->n_bodies ? t->bodies[b].name : "";
        bodies[m] = trimmed((const uint8_t *)body, strlen(body));
        labels[m] = plain && prefixes ? join_label(prefixes[b], plain) : plain;
        if (labels[m] != plain)
            free(plain);
        if (!labels[m] || !bodies[m])
            r = TF_E_NOMEM;
    }
    tf_take_free_labels(prefixes, t->n_bodies);
    if (r < 0) {
        tf_take_free_labels(labels, n);
        tf_take_free_labels(bodies, n);
        return r;
    }
    *ret_labels = labels;
    *ret_bodies = bodies;
    return 0;
}

enum { G_POINT = 1, G_ANALOG = 2, G_TRIAL = 3, G_MANUFACTURER = 4 };

static void put_params(c3d_out *o, const tf_take *t, char **labels, char **bodies,
                       uint32_t data_start, uint32_t first, bool trial) {
    uint8_t head[4] = {1, C3D_KEY, 0, PROC_INTEL};
    out_bytes(o, head, 4);
    put_group(o, G_POINT, "POINT", "3-D point parameters");
    put_group(o, G_ANALOG, "ANALOG", "Analog data parameters");
    if (trial)
        put_group(o, G_TRIAL, "TRIAL", "Trial parameters");
    put_group(o, G_MANUFACTURER, "MANUFACTURER", "Writer of this file");

    float rate = (float)t->rate_hz;
    put_i16(o, G_POINT, "USED", (uint16_t)t->n_markers, "Number of 3-D points");
    put_f32(o, G_POINT, "SCALE", -1.0f, "Negative: float storage");
    put_f32(o, G_POINT, "RATE", rate, "Frame rate (Hz)");
    put_i16(o, G_POINT, "DATA_START", (uint16_t)data_start, "First block of 3-D data");
    if (t->n_frames <= 65535)
        put_i16(o, G_POINT, "FRAMES", (uint16_t)t->n_frames, "Number of frames");
    else
        put_f32(o, G_POINT, "FRAMES", (float)t->n_frames, "Number of frames");
    char units[sizeof(t->units) + 1];
    memcpy(units, t->units, sizeof(t->units));
    units[sizeof(t->units)] = '\0';
    put_text(o, G_POINT, "UNITS", *units ? units : "mm", "Units of the coordinates");
    put_strings(o, G_POINT, "LABELS", labels, t->n_markers, "Point labels");
    put_strings(o, G_POINT, "DESCRIPTIONS", bodies, t->n_markers, "Body of each point");

    static const uint8_t zero_dims[2] = {0, 0};
    put_i16(o, G_ANALOG, "USED", 0, "Number of analog channels");
    put_f32(o, G_ANALOG, "RATE", rate, "Analog sample rate (Hz)");
    put_f32(o, G_ANALOG, "GEN_SCALE", 1.0f, "General scale");
    put_param(o, G_ANALOG, "SCALE", 4, 1, zero_dims, NULL, 0, "Channel scales");
    put_param(o, G_ANALOG, "OFFSET", 2, 1, zero_dims, NULL, 0, "Channel offsets");
    put_param(o, G_ANALOG, "LABELS", -1, 2, zero_dims, NULL, 0, "Channel labels");
    put_param(o, G_ANALOG, "DESCRIPTIONS", -1, 2, zero_dims, NULL, 0, "Channel descriptions");
    put_param(o, G_ANALOG, "UNITS", -1, 2, zero_dims, NULL, 0, "Channel units");

    if (trial) {
        /* 32-bit frame numbers as two 16-bit words, low word first. */
        uint32_t last = first + t->n_frames - 1;
        uint8_t d[4];
        uint8_t dims[1] = {2};
        put16(d, (uint16_t)first);
        put16(d + 2, (uint16_t)(first >> 16));
        put_param(o, G_TRIAL, "ACTUAL_START_FIELD", 2, 1, dims, d, 4, "First frame");
        put16(d, (uint16_t)last);
        put16(d + 2, (uint16_t)(last >> 16));
        put_param(o, G_TRIAL, "ACTUAL_END_FIELD", 2, 1, dims, d, 4, "Last frame");
    }
    put_text(o, G_MANUFACTURER, "SOFTWARE", "takefill", "Program that wrote the file");

    /* The last entry's zero link ends the chain; the zero padding to the block boundary
     * ends it too for readers that look for a zero name length instead. */
    if (o->r == 0)
        put16(o->b.data + o->link, 0);
    size_t pad = (C3D_BLOCK - o->b.len % C3D_BLOCK) % C3D_BLOCK;
    if (o->r == 0 && (o->r = tf_buf_reserve(&o->b, pad)) == 0) {
        memset(o->b.data + o->b.len, 0, pad);
        o->b.len += pad;
    }
    if (o->r == 0 && o->b.len / C3D_BLOCK > 255)
        o->r = TF_E_RANGE;
    if (o->r == 0)
        o->b.data[2] = (uint8_t)(o->b.len / C3D_BLOCK);
}

int tf_c3d_write(const tf_take *t, tf_buf *out) {
    if (!t || !out || t->n_markers > 65535 || !(t->rate_hz > 0.0 && t->rate_hz <= FLT_MAX) ||
        (t->n_markers && t->n_frames && !t->xyz))
        return TF_E_ARG;
    uint64_t point_bytes = (uint64_t)t->n_markers * 16;
    if (point_bytes && t->n_frames > (SIZE_MAX / 4) / point_bytes)
        return TF_E_NOMEM;
    size_t data_bytes = (size_t)(point_bytes * t->n_frames);

    /* Frame numbers: the header holds 16 bits; TRIAL:ACTUAL_*_FIELD carries 32-bit ones
     * when the take does not fit. Negative first frames cannot be stored and become 0. */
    uint32_t first = t->first_frame < 0 ? 0 : (uint32_t)t->first_frame;
    uint64_t last = (uint64_t)first + t->n_frames - 1; /* first - 1 for an empty take */
    if (t->n_frames == 0 && first == 0)
        first = 1, last = 0;
    if (last > UINT32_MAX)
        return TF_E_RANGE;
    bool trial = last > 65535 || first > 65535;

    char **labels, **bodies;
    int r = make_labels(t, &labels, &bodies);
    if (r < 0)
        return r;
    c3d_out o = {.r = 0};
    tf_buf_init(&o.b);
    /* The data start depends on the parameter section's length, which does not depend on
     * the data start's value: build once to measure, then again with the right value. */
    put_params(&o, t, labels, bodies, 0, first, trial);
    uint32_t data_start = (uint32_t)(2 + o.b.len / C3D_BLOCK);
    if (o.r == 0) {
        o.b.len = 0;
        put_params(&o, t, labels, bodies, data_start, first, trial);
    }
    tf_take_free_labels(labels, t->n_markers);
    tf_take_free_labels(bodies, t->n_markers);

    size_t pad = (C3D_BLOCK - data_bytes % C3D_BLOCK) % C3D_BLOCK;
    size_t start = out->len;
    r = o.r;
    if (r == 0)
        r = tf_buf_reserve(out, C3D_BLOCK + o.b.len + data_bytes + pad);
    if (r < 0) {
        tf_buf_done(&o.b);
        return r;
    }

    uint8_t *h = out->data + start;
    memset(h, 0, C3D_BLOCK);
    h[0] = 2;
    h[1] = C3D_KEY;
    put16(h + 2, (uint16_t)t->n_markers);
    put16(h + 6, (uint16_t)(first > 65535 ? 65535 : first));
    put16(h + 8, (uint16_t)(trial ? 65535 : last));
    put32(h + 12, float_bits(-1.0f));
    put16(h + 16, (uint16_t)data_start);
    put32(h + 20, float_bits((float)t->rate_hz));
    put16(h + 298, 12345); /* 4-character event labels supported; no events follow */
    size_t param_bytes = o.b.len;
    memcpy(h + C3D_BLOCK, o.b.data, param_bytes);
    tf_buf_done(&o.b);

    uint8_t *p = h + C3D_BLOCK + (data_start - 2) * (size_t)C3D_BLOCK;
    const float *xyz = t->xyz;
    size_t n = (size_t)t->n_frames * t->n_markers;
    uint32_t minus_one = float_bits(-1.0f);
    for (size_t i = 0; i < n; i++, xyz += 3, p += 16) {
        /* Missing markers get the residual -1 with x = y = z = 0 that Motion Analysis and
         * Vicon tools read; a take marks them with NaN, possibly in one coordinate only. */
        bool missing = !isfinite(xyz[0]) || !isfinite(xyz[1]) || !isfinite(xyz[2]);
        put32(p, missing ? 0 : float_bits(xyz[0]));
        put32(p + 4, missing ? 0 : float_bits(xyz[1]));
        put32(p + 8, missing ? 0 : float_bits(xyz[2]));
        put32(p + 12, missing ? minus_one : 0);
    }
    memset(p, 0, pad);
    out->len = start + C3D_BLOCK + param_bytes + data_bytes + pad;
    return 0;
}
