/* The Cortex SDK2 payload codec: sMe, BODYDEFS, FRAME_OF_DATA with its trailer and tags,
 * takefill's PATCH, SUBSCRIBE and ERROR payloads, and the SDK2 datagram header. */
#include "tf_sdk2.h"

#include <limits.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"

/* The wire is little-endian. On a little-endian host arrays of floats, doubles and int16s
 * are copied with memcpy; elsewhere they go through the byte-wise loaders below, which gcc
 * and clang turn into plain loads and stores on any host where that is correct. */
#if defined(__BYTE_ORDER__) && defined(__ORDER_LITTLE_ENDIAN__) && \
    __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
#define TF_WIRE_NATIVE 1
#else
#define TF_WIRE_NATIVE 0
#endif

/* ------------------------------------------------------------------ byte access */

static inline uint32_t ld_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static inline int32_t ld_i32(const uint8_t *p) {
    uint32_t u = ld_u32(p);
    int32_t v;
    memcpy(&v, &u, 4);
    return v;
}

static inline uint64_t ld_u64(const uint8_t *p) {
    return (uint64_t)ld_u32(p) | (uint64_t)ld_u32(p + 4) << 32;
}

static inline float ld_f32(const uint8_t *p) {
    uint32_t u = ld_u32(p);
    float v;
    memcpy(&v, &u, 4);
    return v;
}

static inline void st_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static inline void st_i32(uint8_t *p, int32_t v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    st_u32(p, u);
}

static inline void st_u64(uint8_t *p, uint64_t v) {
    st_u32(p, (uint32_t)v);
    st_u32(p + 4, (uint32_t)(v >> 32));
}

static inline void st_f32(uint8_t *p, float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    st_u32(p, u);
}

static void ld_f32s(float *dst, const uint8_t *src, size_t n) {
    if (TF_WIRE_NATIVE) {
        if (n)
            memcpy(dst, src, n * 4);
        return;
    }
    for (size_t i = 0; i < n; i++)
        dst[i] = ld_f32(src + 4 * i);
}

static void st_f32s(uint8_t *dst, const float *src, size_t n) {
    if (TF_WIRE_NATIVE) {
        if (n)
            memcpy(dst, src, n * 4);
        return;
    }
    for (size_t i = 0; i < n; i++)
        st_f32(dst + 4 * i, src[i]);
}

static void ld_f64s(double *dst, const uint8_t *src, size_t n) {
    if (TF_WIRE_NATIVE) {
        if (n)
            memcpy(dst, src, n * 8);
        return;
    }
    for (size_t i = 0; i < n; i++) {
        uint64_t u = ld_u64(src + 8 * i);
        memcpy(&dst[i], &u, 8);
    }
}

static void st_f64s(uint8_t *dst, const double *src, size_t n) {
    if (TF_WIRE_NATIVE) {
        if (n)
            memcpy(dst, src, n * 8);
        return;
    }
    for (size_t i = 0; i < n; i++) {
        uint64_t u;
        memcpy(&u, &src[i], 8);
        st_u64(dst + 8 * i, u);
    }
}

static void ld_i16s(int16_t *dst, const uint8_t *src, size_t n) {
    if (TF_WIRE_NATIVE) {
        if (n)
            memcpy(dst, src, n * 2);
        return;
    }
    for (size_t i = 0; i < n; i++) {
        uint16_t u = (uint16_t)(src[2 * i] | src[2 * i + 1] << 8);
        memcpy(&dst[i], &u, 2);
    }
}

static void st_i16s(uint8_t *dst, const int16_t *src, size_t n) {
    if (TF_WIRE_NATIVE) {
        if (n)
            memcpy(dst, src, n * 2);
        return;
    }
    for (size_t i = 0; i < n; i++) {
        uint16_t u;
        memcpy(&u, &src[i], 2);
        dst[2 * i] = (uint8_t)u;
        dst[2 * i + 1] = (uint8_t)(u >> 8);
    }
}

static int fail(tf_decode_err *err, int code, size_t offset) {
    if (err) {
        err->code = code;
        err->offset = offset;
    }
    return code;
}

/* Checks that a NUL-terminated string of at most max bytes starts at off and ends inside
 * the payload; *ret_n is its length without the NUL. */
static int get_str(const uint8_t *buf, size_t len, size_t off, size_t max, size_t *ret_n,
                   tf_decode_err *err) {
    size_t left = len - off;
    size_t scan = left < max + 1 ? left : max + 1;
    const uint8_t *nul = scan ? memchr(buf + off, 0, scan) : NULL;
    if (!nul)
        return fail(err, left > max ? TF_E_NAME_LONG : TF_E_STRING, off);
    *ret_n = (size_t)(nul - (buf + off));
    return 0;
}

/* Reads an int32 count at off that must be 0..limit and fit `left_after / unit` items of
 * `unit` bytes each in the bytes that follow it. */
static int get_count(const uint8_t *buf, size_t len, size_t off, uint32_t limit, int over,
                     size_t unit, uint32_t *ret_n, tf_decode_err *err) {
    if (len - off < 4)
        return fail(err, TF_E_TRUNCATED, off);
    int32_t n = ld_i32(buf + off);
    if (n < 0)
        return fail(err, TF_E_COUNT, off);
    if ((uint32_t)n > limit)
        return fail(err, over, off);
    if (unit && (size_t)n > (len - off - 4) / unit)
        return fail(err, TF_E_COUNT, off);
    *ret_n = (uint32_t)n;
    return 0;
}

/* Grows *p to hold n elements of size sz when *cap is smaller; the contents are kept. */
static int grow(void **p, size_t *cap, size_t n, size_t sz) {
    if (n <= *cap)
        return 0;
    if (n > SIZE_MAX / sz)
        return TF_E_NOMEM;
    void *q = realloc(*p, n * sz);
    if (!q)
        return TF_E_NOMEM;
    *p = q;
    *cap = n;
    return 0;
}

/* ------------------------------------------------------------------ packet names */

const char *tf_pkt_name(unsigned type) {
    switch (type) {
#define TF_PKT_CASE(name, value) \
    case value:                  \
        return #name;
        TF_PKT_MAP(TF_PKT_CASE)
#undef TF_PKT_CASE
    default:
        return NULL;
    }
}

/* ------------------------------------------------------------------ sMe */

int tf_me_encode(const tf_me *me, uint8_t *buf, size_t cap) {
    if (!me || !buf)
        return TF_E_ARG;
    size_t n = strnlen(me->name, TF_NAME_MAX);
    if (n >= TF_NAME_MAX)
        return TF_E_NAME_LONG;
    if (cap < TF_ME_SIZE)
        return TF_E_NOSPACE;
    memcpy(buf, me->name, n);
    memset(buf + n, 0, TF_NAME_MAX - n);
    memcpy(buf + TF_NAME_MAX, me->version, 4);
    return TF_ME_SIZE;
}

/* Bytes after the 132 are ignored: the name and version are all the SDK2 sMe holds, and a
 * host that appends something must not stop a client from connecting. */
int tf_me_decode(tf_me *ret_me, const uint8_t *buf, size_t len, tf_decode_err *err) {
    if (len < TF_ME_SIZE)
        return fail(err, TF_E_TRUNCATED, len);
    const uint8_t *nul = memchr(buf, 0, TF_NAME_MAX);
    if (!nul)
        return fail(err, TF_E_STRING, 0);
    size_t n = (size_t)(nul - buf);
    memcpy(ret_me->name, buf, n);
    memset(ret_me->name + n, 0, TF_NAME_MAX - n);
    memcpy(ret_me->version, buf + TF_NAME_MAX, 4);
    return 0;
}

/* ------------------------------------------------------------------ BODYDEFS */

void tf_defs_init(tf_defs *d) {
    memset(d, 0, sizeof(*d));
}

void tf_defs_done(tf_defs *d) {
    if (!d)
        return;
    free(d->pool);
    free(d->arrays);
    tf_defs_init(d);
}

/* Builds a tf_defs in two blocks: every string is appended to the pool, every pointer and
 * parent array is carved from `arrays` (bodies first, then pointers, then parents, so each
 * part is aligned for its type). */
typedef struct defs_sizes {
    uint32_t bodies;
    size_t pool;    /* bytes of strings, NULs included */
    size_t ptrs;    /* string pointers: markers, segments, DOFs, analog channels */
    size_t parents; /* segment parents */
} defs_sizes;

typedef struct defs_builder {
    tf_defs d;
    char *pool;
    const char **ptrs;
    int32_t *parents;
} defs_builder;

static int builder_start(defs_builder *b, const defs_sizes *s) {
    tf_defs_init(&b->d);
    size_t arr = (size_t)s->bodies * sizeof(tf_bodydef) + s->ptrs * sizeof(char *) +
                 s->parents * sizeof(int32_t);
    b->d.pool = malloc(s->pool ? s->pool : 1);
    b->d.arrays = malloc(arr ? arr : 1);
    if (!b->d.pool || !b->d.arrays) {
        tf_defs_done(&b->d);
        return TF_E_NOMEM;
    }
    memset(b->d.arrays, 0, arr ? arr : 1);
    b->d.bodies = b->d.arrays;
    b->d.n_bodies = s->bodies;
    b->pool = b->d.pool;
    b->ptrs = (const char **)(void *)(b->d.bodies + s->bodies);
    b->parents = (int32_t *)(void *)(b->ptrs + s->ptrs);
    return 0;
}

static const char *builder_str(defs_builder *b, const char *s, size_t n) {
    char *out = b->pool;
    memcpy(out, s, n);
    out[n] = '\0';
    b->pool += n + 1;
    return out;
}

static const char **builder_ptrs(defs_builder *b, size_t n) {
    const char **out = b->ptrs;
    b->ptrs += n;
    return out;
}

/* One walk over a BODYDEFS payload. Without a builder it validates and measures; with one
 * (second pass, same bytes, so it cannot fail) it fills the definitions. */
static int defs_walk(const uint8_t *buf, size_t len, tf_decode_err *err, defs_sizes *sz,
                     defs_builder *b) {
    size_t off = 0, n;
    uint32_t nb, cnt;
    int rc;
    memset(sz, 0, sizeof(*sz));
    /* A body takes at least 13 bytes: its name's NUL and three counts. */
    if ((rc = get_count(buf, len, off, TF_MAX_BODIES, TF_E_BODIES, 13, &nb, err)) < 0)
        return rc;
    off += 4;
    sz->bodies = nb;
    for (uint32_t i = 0; i < nb; i++) {
        tf_bodydef *bd = b ? &b->d.bodies[i] : NULL;
        if ((rc = get_str(buf, len, off, TF_NAME_MAX - 1, &n, err)) < 0)
            return rc;
        if (bd)
            bd->name = builder_str(b, (const char *)buf + off, n);
        sz->pool += n + 1;
        off += n + 1;

        /* Each marker and DOF name takes at least its NUL; a segment adds its parent. */
        if ((rc = get_count(buf, len, off, TF_MAX_MARKERS, TF_E_MARKERS, 1, &cnt, err)) < 0)
            return rc;
        off += 4;
        sz->ptrs += cnt;
        if (bd) {
            bd->n_markers = cnt;
            bd->markers = builder_ptrs(b, cnt);
        }
        for (uint32_t m = 0; m < cnt; m++) {
            if ((rc = get_str(buf, len, off, TF_NAME_MAX - 1, &n, err)) < 0)
                return rc;
            if (bd)
                bd->markers[m] = builder_str(b, (const char *)buf + off, n);
            sz->pool += n + 1;
            off += n + 1;
        }

        if ((rc = get_count(buf, len, off, UINT32_MAX, TF_E_COUNT, 5, &cnt, err)) < 0)
            return rc;
        off += 4;
        sz->ptrs += cnt;
        sz->parents += cnt;
        if (bd) {
            bd->n_segments = cnt;
            bd->segments = builder_ptrs(b, cnt);
            bd->parents = b->parents;
            b->parents += cnt;
        }
        for (uint32_t s = 0; s < cnt; s++) {
            if ((rc = get_str(buf, len, off, TF_NAME_MAX - 1, &n, err)) < 0)
                return rc;
            if (bd)
                bd->segments[s] = builder_str(b, (const char *)buf + off, n);
            sz->pool += n + 1;
            off += n + 1;
            if (len - off < 4)
                return fail(err, TF_E_TRUNCATED, off);
            if (bd)
                bd->parents[s] = ld_i32(buf + off);
            off += 4;
        }

        if ((rc = get_count(buf, len, off, UINT32_MAX, TF_E_COUNT, 1, &cnt, err)) < 0)
            return rc;
        off += 4;
        sz->ptrs += cnt;
        if (bd) {
            bd->n_dofs = cnt;
            bd->dofs = builder_ptrs(b, cnt);
        }
        for (uint32_t k = 0; k < cnt; k++) {
            if ((rc = get_str(buf, len, off, TF_NAME_MAX - 1, &n, err)) < 0)
                return rc;
            if (bd)
                bd->dofs[k] = builder_str(b, (const char *)buf + off, n);
            sz->pool += n + 1;
            off += n + 1;
        }
    }

    if ((rc = get_count(buf, len, off, UINT32_MAX, TF_E_COUNT, 1, &cnt, err)) < 0)
        return rc;
    off += 4;
    sz->ptrs += cnt;
    if (b) {
        b->d.n_analog = cnt;
        b->d.analog = builder_ptrs(b, cnt);
    }
    for (uint32_t a = 0; a < cnt; a++) {
        if ((rc = get_str(buf, len, off, TF_NAME_MAX - 1, &n, err)) < 0)
            return rc;
        if (b)
            b->d.analog[a] = builder_str(b, (const char *)buf + off, n);
        sz->pool += n + 1;
        off += n + 1;
    }
    if ((rc = get_count(buf, len, off, INT32_MAX, TF_E_COUNT, 0, &cnt, err)) < 0)
        return rc;
    if (b)
        b->d.n_forceplates = (int32_t)cnt;
    /* Bytes after nForcePlates are ignored, as the stock SDK reader ignores them: a newer
     * host may append fields, and the definitions above are complete without them. */
    return 0;
}

int tf_defs_decode(tf_defs *ret, const uint8_t *buf, size_t len, tf_decode_err *err) {
    defs_sizes sz;
    defs_builder b;
    int rc = defs_walk(buf, len, err, &sz, NULL);
    if (rc < 0)
        return rc;
    if ((rc = builder_start(&b, &sz)) < 0)
        return fail(err, rc, 0);
    defs_walk(buf, len, NULL, &sz, &b);
    *ret = b.d;
    return 0;
}

static size_t name_len(const char *s) {
    return s ? strlen(s) : 0;
}

static const char *name_or_empty(const char *s) {
    return s ? s : "";
}

int tf_defs_build(tf_defs *ret, uint32_t n_bodies, const char *const *body_names,
                  const uint32_t *n_markers, const char *const *const *marker_names) {
    if (n_bodies > TF_MAX_BODIES)
        return TF_E_BODIES;
    if (n_bodies && (!body_names || !n_markers))
        return TF_E_ARG;
    defs_sizes sz = {.bodies = n_bodies};
    for (uint32_t i = 0; i < n_bodies; i++) {
        if (n_markers[i] > TF_MAX_MARKERS)
            return TF_E_MARKERS;
        if (n_markers[i] && (!marker_names || !marker_names[i]))
            return TF_E_ARG;
        size_t n = name_len(body_names[i]);
        if (n >= TF_NAME_MAX)
            return TF_E_NAME_LONG;
        sz.pool += n + 1;
        sz.ptrs += n_markers[i];
        for (uint32_t m = 0; m < n_markers[i]; m++) {
            n = name_len(marker_names[i][m]);
            if (n >= TF_NAME_MAX)
                return TF_E_NAME_LONG;
            sz.pool += n + 1;
        }
    }
    defs_builder b;
    int rc = builder_start(&b, &sz);
    if (rc < 0)
        return rc;
    for (uint32_t i = 0; i < n_bodies; i++) {
        tf_bodydef *bd = &b.d.bodies[i];
        const char *name = name_or_empty(body_names[i]);
        bd->name = builder_str(&b, name, strlen(name));
        bd->n_markers = n_markers[i];
        bd->markers = builder_ptrs(&b, n_markers[i]);
        for (uint32_t m = 0; m < n_markers[i]; m++) {
            const char *mn = name_or_empty(marker_names[i][m]);
            bd->markers[m] = builder_str(&b, mn, strlen(mn));
        }
        bd->segments = builder_ptrs(&b, 0);
        bd->parents = b.parents;
        bd->dofs = builder_ptrs(&b, 0);
    }
    b.d.analog = builder_ptrs(&b, 0);
    *ret = b.d;
    return 0;
}

int tf_defs_copy(tf_defs *ret, const tf_defs *src) {
    if (!src)
        return TF_E_ARG;
    defs_sizes sz = {.bodies = src->n_bodies, .ptrs = src->n_analog};
    for (uint32_t i = 0; i < src->n_bodies; i++) {
        const tf_bodydef *bd = &src->bodies[i];
        sz.pool += name_len(bd->name) + 1;
        sz.ptrs += (size_t)bd->n_markers + bd->n_segments + bd->n_dofs;
        sz.parents += bd->n_segments;
        for (uint32_t m = 0; m < bd->n_markers; m++)
            sz.pool += name_len(bd->markers[m]) + 1;
        for (uint32_t s = 0; s < bd->n_segments; s++)
            sz.pool += name_len(bd->segments[s]) + 1;
        for (uint32_t k = 0; k < bd->n_dofs; k++)
            sz.pool += name_len(bd->dofs[k]) + 1;
    }
    for (uint32_t a = 0; a < src->n_analog; a++)
        sz.pool += name_len(src->analog[a]) + 1;

    defs_builder b;
    int rc = builder_start(&b, &sz);
    if (rc < 0)
        return rc;
    for (uint32_t i = 0; i < src->n_bodies; i++) {
        const tf_bodydef *s = &src->bodies[i];
        tf_bodydef *d = &b.d.bodies[i];
        const char *t = name_or_empty(s->name);
        d->name = builder_str(&b, t, strlen(t));
        d->n_markers = s->n_markers;
        d->markers = builder_ptrs(&b, s->n_markers);
        for (uint32_t m = 0; m < s->n_markers; m++) {
            t = name_or_empty(s->markers[m]);
            d->markers[m] = builder_str(&b, t, strlen(t));
        }
        d->n_segments = s->n_segments;
        d->segments = builder_ptrs(&b, s->n_segments);
        d->parents = b.parents;
        b.parents += s->n_segments;
        for (uint32_t k = 0; k < s->n_segments; k++) {
            t = name_or_empty(s->segments[k]);
            d->segments[k] = builder_str(&b, t, strlen(t));
            d->parents[k] = s->parents ? s->parents[k] : -1;
        }
        d->n_dofs = s->n_dofs;
        d->dofs = builder_ptrs(&b, s->n_dofs);
        for (uint32_t k = 0; k < s->n_dofs; k++) {
            t = name_or_empty(s->dofs[k]);
            d->dofs[k] = builder_str(&b, t, strlen(t));
        }
    }
    b.d.n_analog = src->n_analog;
    b.d.analog = builder_ptrs(&b, src->n_analog);
    for (uint32_t a = 0; a < src->n_analog; a++) {
        const char *t = name_or_empty(src->analog[a]);
        b.d.analog[a] = builder_str(&b, t, strlen(t));
    }
    b.d.n_forceplates = src->n_forceplates;
    *ret = b.d;
    return 0;
}

static bool str_eq(const char *a, const char *b) {
    return strcmp(name_or_empty(a), name_or_empty(b)) == 0;
}

bool tf_defs_equal(const tf_defs *a, const tf_defs *b) {
    if (a == b)
        return true;
    if (!a || !b)
        return false;
    if (a->n_bodies != b->n_bodies || a->n_analog != b->n_analog ||
        a->n_forceplates != b->n_forceplates)
        return false;
    for (uint32_t i = 0; i < a->n_bodies; i++) {
        const tf_bodydef *x = &a->bodies[i], *y = &b->bodies[i];
        if (!str_eq(x->name, y->name) || x->n_markers != y->n_markers ||
            x->n_segments != y->n_segments || x->n_dofs != y->n_dofs)
            return false;
        for (uint32_t m = 0; m < x->n_markers; m++)
            if (!str_eq(x->markers[m], y->markers[m]))
                return false;
        for (uint32_t s = 0; s < x->n_segments; s++) {
            int32_t px = x->parents ? x->parents[s] : -1, py = y->parents ? y->parents[s] : -1;
            if (!str_eq(x->segments[s], y->segments[s]) || px != py)
                return false;
        }
        for (uint32_t k = 0; k < x->n_dofs; k++)
            if (!str_eq(x->dofs[k], y->dofs[k]))
                return false;
    }
    for (uint32_t c = 0; c < a->n_analog; c++)
        if (!str_eq(a->analog[c], b->analog[c]))
            return false;
    return true;
}

/* Adds one encoded name (bytes + NUL) to *size, or fails if it is over the limit. */
static int size_name(const char *s, long *size) {
    size_t n = name_len(s);
    if (n >= TF_NAME_MAX)
        return TF_E_NAME_LONG;
    *size += (long)n + 1;
    return 0;
}

long tf_defs_size(const tf_defs *d) {
    if (!d)
        return TF_E_ARG;
    if (d->n_bodies > TF_MAX_BODIES)
        return TF_E_BODIES;
    if (d->n_analog > INT32_MAX || d->n_forceplates < 0)
        return TF_E_RANGE;
    long size = 4;
    int rc;
    for (uint32_t i = 0; i < d->n_bodies; i++) {
        const tf_bodydef *bd = &d->bodies[i];
        if (bd->n_markers > TF_MAX_MARKERS)
            return TF_E_MARKERS;
        if (bd->n_segments > INT32_MAX || bd->n_dofs > INT32_MAX)
            return TF_E_RANGE;
        if ((rc = size_name(bd->name, &size)) < 0)
            return rc;
        size += 12 + 4 * (long)bd->n_segments;
        for (uint32_t m = 0; m < bd->n_markers; m++)
            if ((rc = size_name(bd->markers[m], &size)) < 0)
                return rc;
        for (uint32_t s = 0; s < bd->n_segments; s++)
            if ((rc = size_name(bd->segments[s], &size)) < 0)
                return rc;
        for (uint32_t k = 0; k < bd->n_dofs; k++)
            if ((rc = size_name(bd->dofs[k], &size)) < 0)
                return rc;
    }
    size += 8;
    for (uint32_t a = 0; a < d->n_analog; a++)
        if ((rc = size_name(d->analog[a], &size)) < 0)
            return rc;
    return size;
}

static uint8_t *put_name(uint8_t *p, const char *s) {
    size_t n = name_len(s);
    if (n)
        memcpy(p, s, n);
    p[n] = 0;
    return p + n + 1;
}

long tf_defs_encode(const tf_defs *d, uint8_t *buf, size_t cap) {
    long size = tf_defs_size(d);
    if (size < 0)
        return size;
    if (!buf || cap < (size_t)size)
        return TF_E_NOSPACE;
    uint8_t *p = buf;
    st_u32(p, d->n_bodies);
    p += 4;
    for (uint32_t i = 0; i < d->n_bodies; i++) {
        const tf_bodydef *bd = &d->bodies[i];
        p = put_name(p, bd->name);
        st_u32(p, bd->n_markers);
        p += 4;
        for (uint32_t m = 0; m < bd->n_markers; m++)
            p = put_name(p, bd->markers[m]);
        st_u32(p, bd->n_segments);
        p += 4;
        for (uint32_t s = 0; s < bd->n_segments; s++) {
            p = put_name(p, bd->segments[s]);
            st_i32(p, bd->parents ? bd->parents[s] : -1);
            p += 4;
        }
        st_u32(p, bd->n_dofs);
        p += 4;
        for (uint32_t k = 0; k < bd->n_dofs; k++)
            p = put_name(p, bd->dofs[k]);
    }
    st_u32(p, d->n_analog);
    p += 4;
    for (uint32_t a = 0; a < d->n_analog; a++)
        p = put_name(p, d->analog[a]);
    st_i32(p, d->n_forceplates);
    p += 4;
    return (long)(p - buf);
}

/* ------------------------------------------------------------------ frames: lifecycle */

void tf_frame_init(tf_frame *f) {
    memset(f, 0, sizeof(*f));
    f->delay = NAN;
}

void tf_frame_done(tf_frame *f) {
    if (!f)
        return;
    for (unsigned i = 0; i < TF_MAX_BODIES; i++) {
        free(f->bodies[i].xyz);
        free(f->bodies[i].flags);
        free(f->bodies[i].segments);
        free(f->bodies[i].dofs);
    }
    free(f->unident);
    free(f->analog);
    free(f->forces);
    free(f->encoder);
    tf_frame_init(f);
}

tf_frame *tf_frame_new(void) {
    tf_frame *f = malloc(sizeof(*f));
    if (f)
        tf_frame_init(f);
    return f;
}

void tf_frame_free(tf_frame *f) {
    if (!f)
        return;
    tf_frame_done(f);
    free(f);
}

int tf_body_frame_reserve(tf_body_frame *b, uint32_t n_markers, uint32_t n_segments,
                          uint32_t n_dofs) {
    if (n_markers > b->cap_markers) {
        size_t cap = b->cap_markers, cap2 = b->cap_markers;
        void *xyz = b->xyz, *flags = b->flags;
        int rc = grow(&xyz, &cap, n_markers, 3 * sizeof(float));
        b->xyz = xyz;
        if (rc == 0)
            rc = grow(&flags, &cap2, n_markers, 1);
        b->flags = flags;
        if (rc < 0)
            return rc;
        b->cap_markers = n_markers;
    }
    if (n_segments > b->cap_segments) {
        size_t cap = b->cap_segments;
        void *p = b->segments;
        if (grow(&p, &cap, n_segments, 7 * sizeof(double)) < 0)
            return TF_E_NOMEM;
        b->segments = p;
        b->cap_segments = n_segments;
    }
    if (n_dofs > b->cap_dofs) {
        size_t cap = b->cap_dofs;
        void *p = b->dofs;
        if (grow(&p, &cap, n_dofs, sizeof(double)) < 0)
            return TF_E_NOMEM;
        b->dofs = p;
        b->cap_dofs = n_dofs;
    }
    return 0;
}

static int grow_floats(float **p, size_t *cap, size_t n) {
    void *q = *p;
    int rc = grow(&q, cap, n, sizeof(float));
    *p = q;
    return rc;
}

static int grow_doubles(double **p, size_t *cap, size_t n) {
    void *q = *p;
    int rc = grow(&q, cap, n, sizeof(double));
    *p = q;
    return rc;
}

static int grow_i16(int16_t **p, size_t *cap, size_t n) {
    void *q = *p;
    int rc = grow(&q, cap, n, sizeof(int16_t));
    *p = q;
    return rc;
}

/* Empties every section after the bodies, so a frame is never left with counts its
 * buffers cannot back. */
static void frame_clear_tail(tf_frame *f) {
    f->n_unident = 0;
    f->n_channels = f->n_samples = 0;
    f->n_plates = f->n_force_samples = 0;
    f->has_trailer = false;
    f->reserved = 0;
    f->delay = NAN;
    f->tags = 0;
    f->enc_counters = f->enc_samples = 0;
}

int tf_frame_shape(tf_frame *f, const tf_defs *defs) {
    if (!f || !defs)
        return TF_E_ARG;
    if (defs->n_bodies > TF_MAX_BODIES)
        return TF_E_BODIES;
    for (uint32_t i = 0; i < defs->n_bodies; i++) {
        if (defs->bodies[i].n_markers > TF_MAX_MARKERS)
            return TF_E_MARKERS;
        if (name_len(defs->bodies[i].name) >= TF_NAME_MAX)
            return TF_E_NAME_LONG;
    }
    f->n_bodies = 0;
    frame_clear_tail(f);
    for (uint32_t i = 0; i < defs->n_bodies; i++) {
        const tf_bodydef *bd = &defs->bodies[i];
        tf_body_frame *b = &f->bodies[i];
        int rc = tf_body_frame_reserve(b, bd->n_markers, 0, 0);
        if (rc < 0)
            return rc;
        const char *name = name_or_empty(bd->name);
        memcpy(b->name, name, strlen(name) + 1);
        b->n_markers = bd->n_markers;
        for (size_t k = 0; k < 3 * (size_t)bd->n_markers; k++)
            b->xyz[k] = NAN;
        if (bd->n_markers)
            memset(b->flags, TF_MF_MISSING, bd->n_markers);
        b->n_segments = b->n_dofs = 0;
        b->zoom = b->focus = 0;
        f->n_bodies = i + 1;
    }
    return 0;
}

/* Section sizes of a frame in elements, validated so that none of the products overflow;
 * shared by copy, size and encode. */
static int tail_counts(const tf_frame *f, size_t *analog, size_t *forces, size_t *encoder) {
    if (f->n_channels < 0 || f->n_samples < 0 || f->n_plates < 0 || f->n_force_samples < 0)
        return TF_E_RANGE;
    uint64_t a = (uint64_t)f->n_channels * (uint64_t)f->n_samples;
    uint64_t fo = (uint64_t)f->n_plates * (uint64_t)f->n_force_samples;
    if (a > INT32_MAX / 2 || fo > INT32_MAX / 28)
        return TF_E_RANGE;
    *analog = (size_t)a;
    *forces = (size_t)fo * 7;
    *encoder = 0;
    if (f->tags & TF_HAS_ENCODER) {
        if (f->enc_counters < 0 || f->enc_counters > 2 || f->enc_samples < 0 ||
            f->enc_samples > INT32_MAX / 16)
            return TF_E_RANGE;
        *encoder = (size_t)f->enc_counters * (size_t)f->enc_samples;
    }
    return 0;
}

int tf_frame_copy(tf_frame *dst, const tf_frame *src) {
    if (!dst || !src)
        return TF_E_ARG;
    if (dst == src)
        return 0;
    if (src->n_bodies > TF_MAX_BODIES)
        return TF_E_BODIES;
    size_t n_analog, n_forces, n_enc;
    int rc = tail_counts(src, &n_analog, &n_forces, &n_enc);
    if (rc < 0)
        return rc;
    dst->n_bodies = 0;
    frame_clear_tail(dst);
    for (uint32_t i = 0; i < src->n_bodies; i++) {
        const tf_body_frame *s = &src->bodies[i];
        tf_body_frame *d = &dst->bodies[i];
        if ((rc = tf_body_frame_reserve(d, s->n_markers, s->n_segments, s->n_dofs)) < 0)
            return rc;
        memcpy(d->name, s->name, sizeof(d->name));
        d->n_markers = s->n_markers;
        if (s->n_markers) {
            memcpy(d->xyz, s->xyz, 3 * sizeof(float) * s->n_markers);
            memcpy(d->flags, s->flags, s->n_markers);
        }
        d->n_segments = s->n_segments;
        if (s->n_segments)
            memcpy(d->segments, s->segments, 7 * sizeof(double) * s->n_segments);
        d->n_dofs = s->n_dofs;
        if (s->n_dofs)
            memcpy(d->dofs, s->dofs, sizeof(double) * s->n_dofs);
        d->zoom = s->zoom;
        d->focus = s->focus;
        dst->n_bodies = i + 1;
    }
    if ((rc = grow_floats(&dst->unident, &dst->cap_unident, 3 * (size_t)src->n_unident)) < 0 ||
        (rc = grow_i16(&dst->analog, &dst->cap_analog, n_analog)) < 0 ||
        (rc = grow_floats(&dst->forces, &dst->cap_forces, n_forces)) < 0 ||
        (rc = grow_doubles(&dst->encoder, &dst->cap_encoder, n_enc)) < 0)
        return rc;
    dst->iframe = src->iframe;
    dst->n_unident = src->n_unident;
    if (src->n_unident)
        memcpy(dst->unident, src->unident, 3 * sizeof(float) * src->n_unident);
    dst->n_channels = src->n_channels;
    dst->n_samples = src->n_samples;
    if (n_analog)
        memcpy(dst->analog, src->analog, n_analog * sizeof(int16_t));
    dst->n_plates = src->n_plates;
    dst->n_force_samples = src->n_force_samples;
    if (n_forces)
        memcpy(dst->forces, src->forces, n_forces * sizeof(float));
    dst->has_trailer = src->has_trailer;
    dst->reserved = src->reserved;
    dst->delay = src->delay;
    dst->tags = src->tags;
    if (src->tags & TF_HAS_ENCODER) {
        dst->enc_counters = src->enc_counters;
        dst->enc_samples = src->enc_samples;
    }
    if (n_enc)
        memcpy(dst->encoder, src->encoder, n_enc * sizeof(double));
    dst->rec_recording = src->rec_recording;
    dst->rec_first = src->rec_first;
    dst->rec_last = src->rec_last;
    memcpy(dst->rec_filename, src->rec_filename, sizeof(dst->rec_filename));
    memcpy(dst->timecode, src->timecode, sizeof(dst->timecode));
    dst->recv_ns = src->recv_ns;
    dst->sent_ns = src->sent_ns;
    dst->generation = src->generation;
    dst->upstream_iframe = src->upstream_iframe;
    return 0;
}

/* ------------------------------------------------------------------ frames: encode */

/* Validates f and returns the encoded size; the limits are the stock reader's. */
long tf_frame_size(const tf_frame *f) {
    if (!f)
        return TF_E_ARG;
    if (f->n_bodies > TF_MAX_BODIES)
        return TF_E_BODIES;
    size_t n_analog, n_forces, n_enc;
    int rc = tail_counts(f, &n_analog, &n_forces, &n_enc);
    if (rc < 0)
        return rc;
    uint64_t size = 8;
    for (uint32_t i = 0; i < f->n_bodies; i++) {
        const tf_body_frame *b = &f->bodies[i];
        size_t n = strnlen(b->name, TF_NAME_MAX);
        if (n >= TF_NAME_MAX)
            return TF_E_NAME_LONG;
        if (b->n_markers > TF_MAX_MARKERS)
            return TF_E_MARKERS;
        if (b->n_segments > INT32_MAX / 56 || b->n_dofs > INT32_MAX / 8)
            return TF_E_RANGE;
        size += n + 1 + 12 + 12 * (uint64_t)b->n_markers + 56 * (uint64_t)b->n_segments +
                8 * (uint64_t)b->n_dofs;
    }
    if (f->n_unident > INT32_MAX / 12)
        return TF_E_RANGE;
    size += 4 + 12 * (uint64_t)f->n_unident;
    size += 8 + 2 * (uint64_t)n_analog + 8 + 4 * (uint64_t)n_forces;
    size += 8; /* reserved + fDelay */
    if (f->tags & TF_HAS_ENCODER)
        size += 16 + 8 * (uint64_t)n_enc;
    if (f->tags & TF_HAS_RECORDING) {
        size_t n = strnlen(f->rec_filename, TF_FILENAME_MAX);
        if (n >= TF_FILENAME_MAX)
            return TF_E_NAME_LONG;
        size += 8 + 12 + n + 1;
    }
    if (f->tags & TF_HAS_ZOOMFOCUS)
        size += 8 + 8 * (uint64_t)f->n_bodies;
    if (f->tags & TF_HAS_TIMECODE)
        size += 8 + 20;
    if (f->tags & TF_HAS_HOST_TS)
        size += 8 + 16;
    if (f->tags & TF_HAS_FLAGS) {
        size += 8;
        for (uint32_t i = 0; i < f->n_bodies; i++)
            size += 4 + (uint64_t)f->bodies[i].n_markers;
    }
    if (f->tags & TF_HAS_SOURCE)
        size += 8 + 8;
    if (size > INT32_MAX)
        return TF_E_RANGE;
    return (long)size;
}

/* Writes n markers. A marker with any NaN coordinate is missing and goes out as
 * x = y = z = XEMPTY, which is what stock readers test (x) and what they write. */
static uint8_t *put_markers(uint8_t *p, const float *xyz, uint32_t n) {
    st_f32s(p, xyz, 3 * (size_t)n);
    for (uint32_t i = 0; i < n; i++) {
        const float *m = xyz + 3 * i;
        if (isnan(m[0]) || isnan(m[1]) || isnan(m[2])) {
            st_f32(p + 12 * i, TF_XEMPTY);
            st_f32(p + 12 * i + 4, TF_XEMPTY);
            st_f32(p + 12 * i + 8, TF_XEMPTY);
        }
    }
    return p + 12 * (size_t)n;
}

static uint8_t *put_tag(uint8_t *p, int32_t tag, uint32_t n) {
    st_i32(p, tag);
    st_u32(p + 4, n);
    return p + 8;
}

long tf_frame_encode(const tf_frame *f, uint8_t *buf, size_t cap) {
    long size = tf_frame_size(f);
    if (size < 0)
        return size;
    if (!buf || cap < (size_t)size)
        return TF_E_NOSPACE;
    uint8_t *p = buf;
    st_i32(p, f->iframe);
    st_u32(p + 4, f->n_bodies);
    p += 8;
    for (uint32_t i = 0; i < f->n_bodies; i++) {
        const tf_body_frame *b = &f->bodies[i];
        size_t n = strlen(b->name);
        memcpy(p, b->name, n + 1);
        p += n + 1;
        st_u32(p, b->n_markers);
        p = put_markers(p + 4, b->xyz, b->n_markers);
        st_u32(p, b->n_segments);
        st_f64s(p + 4, b->segments, 7 * (size_t)b->n_segments);
        p += 4 + 56 * (size_t)b->n_segments;
        st_u32(p, b->n_dofs);
        st_f64s(p + 4, b->dofs, b->n_dofs);
        p += 4 + 8 * (size_t)b->n_dofs;
    }
    st_u32(p, f->n_unident);
    st_f32s(p + 4, f->unident, 3 * (size_t)f->n_unident);
    p += 4 + 12 * (size_t)f->n_unident;
    size_t n_analog = (size_t)f->n_channels * (size_t)f->n_samples;
    st_i32(p, f->n_channels);
    st_i32(p + 4, f->n_samples);
    st_i16s(p + 8, f->analog, n_analog);
    p += 8 + 2 * n_analog;
    size_t n_forces = (size_t)f->n_plates * (size_t)f->n_force_samples * 7;
    st_i32(p, f->n_plates);
    st_i32(p + 4, f->n_force_samples);
    st_f32s(p + 8, f->forces, n_forces);
    p += 8 + 4 * n_forces;

    /* The trailer always goes out: stock readers cannot tell "no delay" from 0 anyway,
     * and takefill's readers only treat a missing trailer as unknown. */
    st_i32(p, f->reserved);
    st_f32(p + 4, isnan(f->delay) ? 0.0f : f->delay);
    p += 8;
    if (f->tags & TF_HAS_ENCODER) {
        size_t n = (size_t)f->enc_counters * (size_t)f->enc_samples;
        p = put_tag(p, TF_TAG_ENCODER, (uint32_t)(8 + 8 * n));
        st_i32(p, f->enc_counters);
        st_i32(p + 4, f->enc_samples);
        st_f64s(p + 8, f->encoder, n);
        p += 8 + 8 * n;
    }
    if (f->tags & TF_HAS_RECORDING) {
        size_t n = strlen(f->rec_filename);
        p = put_tag(p, TF_TAG_RECORDING, (uint32_t)(12 + n + 1));
        st_i32(p, f->rec_recording);
        st_i32(p + 4, f->rec_first);
        st_i32(p + 8, f->rec_last);
        memcpy(p + 12, f->rec_filename, n + 1);
        p += 12 + n + 1;
    }
    if (f->tags & TF_HAS_ZOOMFOCUS) {
        /* Stock readers take 8 x nBodies bytes whatever nBytes says; this is exactly that. */
        p = put_tag(p, TF_TAG_ZOOMFOCUS, 8 * f->n_bodies);
        for (uint32_t i = 0; i < f->n_bodies; i++) {
            st_i32(p, f->bodies[i].zoom);
            st_i32(p + 4, f->bodies[i].focus);
            p += 8;
        }
    }
    if (f->tags & TF_HAS_TIMECODE) {
        p = put_tag(p, TF_TAG_TIMECODE, 20);
        for (int k = 0; k < 5; k++)
            st_i32(p + 4 * k, f->timecode[k]);
        p += 20;
    }
    if (f->tags & TF_HAS_HOST_TS) {
        p = put_tag(p, TF_TAG_HOST_TS, 16);
        st_u64(p, f->recv_ns);
        st_u64(p + 8, f->sent_ns);
        p += 16;
    }
    if (f->tags & TF_HAS_FLAGS) {
        uint32_t n = 0;
        for (uint32_t i = 0; i < f->n_bodies; i++)
            n += 4 + f->bodies[i].n_markers;
        p = put_tag(p, TF_TAG_MARKER_FLAGS, n);
        for (uint32_t i = 0; i < f->n_bodies; i++) {
            const tf_body_frame *b = &f->bodies[i];
            st_u32(p, b->n_markers);
            if (b->n_markers)
                memcpy(p + 4, b->flags, b->n_markers);
            p += 4 + b->n_markers;
        }
    }
    if (f->tags & TF_HAS_SOURCE) {
        p = put_tag(p, TF_TAG_SOURCE, 8);
        st_u32(p, f->generation);
        st_i32(p + 4, f->upstream_iframe);
        p += 8;
    }
    return (long)(p - buf);
}

/* ------------------------------------------------------------------ frames: decode */

/* Copies n markers and turns the missing ones (x = XEMPTY, or any NaN) into NaN x 3. */
static void get_markers(float *xyz, const uint8_t *p, uint32_t n) {
    ld_f32s(xyz, p, 3 * (size_t)n);
    for (uint32_t i = 0; i < n; i++) {
        float *m = xyz + 3 * i;
        if (m[0] == TF_XEMPTY || isnan(m[0]) || isnan(m[1]) || isnan(m[2]))
            m[0] = m[1] = m[2] = NAN;
    }
}

/* Reads two int32 counts at off (a x b items of unit bytes must fit what follows). */
static int get_pair(const uint8_t *buf, size_t len, size_t off, size_t unit, int32_t *ret_a,
                    int32_t *ret_b, tf_decode_err *err) {
    if (len - off < 8)
        return fail(err, TF_E_TRUNCATED, len - off < 4 ? off : off + 4);
    int32_t a = ld_i32(buf + off), b = ld_i32(buf + off + 4);
    if (a < 0)
        return fail(err, TF_E_COUNT, off);
    if (b < 0)
        return fail(err, TF_E_COUNT, off + 4);
    size_t left = len - off - 8;
    if (a && (uint64_t)b > left / unit / (uint64_t)a)
        return fail(err, TF_E_COUNT, off);
    *ret_a = a;
    *ret_b = b;
    return 0;
}

/* Decodes one tagged block of n bytes at p (off is the payload offset of its tag field). */
static int get_tag(tf_frame *f, int32_t tag, const uint8_t *p, uint32_t n, size_t off,
                   tf_decode_err *err) {
    size_t at = off + 8; /* payload offset of the block's first byte */
    switch (tag) {
    case TF_TAG_ENCODER: {
        if (n < 8)
            return fail(err, TF_E_TAG, off + 4);
        int32_t nc = ld_i32(p), ns = ld_i32(p + 4);
        if (nc < 0 || nc > 2)
            return fail(err, TF_E_TAG, at);
        /* The encoder's bound on nSamples applies here too, so whatever decodes can be
         * sent on (nCounters 0 with any nSamples would otherwise pass the size check). */
        if (ns < 0 || ns > INT32_MAX / 16)
            return fail(err, TF_E_TAG, at + 4);
        if (8 + 8 * (uint64_t)nc * (uint64_t)ns != n)
            return fail(err, TF_E_TAG, off + 4);
        size_t cnt = (size_t)nc * (size_t)ns;
        if (grow_doubles(&f->encoder, &f->cap_encoder, cnt) < 0)
            return fail(err, TF_E_NOMEM, at);
        ld_f64s(f->encoder, p + 8, cnt);
        f->enc_counters = nc;
        f->enc_samples = ns;
        f->tags |= TF_HAS_ENCODER;
        return 0;
    }
    case TF_TAG_RECORDING: {
        if (n < 13)
            return fail(err, TF_E_TAG, off + 4);
        size_t len;
        /* The name must end inside the block; padding after its NUL is tolerated. */
        int rc = get_str(p, n, 12, TF_FILENAME_MAX - 1, &len, NULL);
        if (rc < 0)
            return fail(err, rc, at + 12);
        f->rec_recording = ld_i32(p);
        f->rec_first = ld_i32(p + 4);
        f->rec_last = ld_i32(p + 8);
        memcpy(f->rec_filename, p + 12, len + 1);
        f->tags |= TF_HAS_RECORDING;
        return 0;
    }
    case TF_TAG_ZOOMFOCUS:
        if ((uint64_t)n != 8 * (uint64_t)f->n_bodies)
            return fail(err, TF_E_TAG, off + 4);
        for (uint32_t i = 0; i < f->n_bodies; i++) {
            f->bodies[i].zoom = ld_i32(p + 8 * i);
            f->bodies[i].focus = ld_i32(p + 8 * i + 4);
        }
        f->tags |= TF_HAS_ZOOMFOCUS;
        return 0;
    case TF_TAG_TIMECODE:
        if (n != 20)
            return fail(err, TF_E_TAG, off + 4);
        for (int k = 0; k < 5; k++)
            f->timecode[k] = ld_i32(p + 4 * k);
        f->tags |= TF_HAS_TIMECODE;
        return 0;
    case TF_TAG_HOST_TS:
        if (n != 16)
            return fail(err, TF_E_TAG, off + 4);
        f->recv_ns = ld_u64(p);
        f->sent_ns = ld_u64(p + 8);
        f->tags |= TF_HAS_HOST_TS;
        return 0;
    case TF_TAG_MARKER_FLAGS: {
        size_t q = 0;
        for (uint32_t i = 0; i < f->n_bodies; i++) {
            tf_body_frame *b = &f->bodies[i];
            if (n - q < 4 || ld_u32(p + q) != b->n_markers || n - q - 4 < b->n_markers)
                return fail(err, TF_E_TAG, n - q < 4 ? off + 4 : at + q);
            if (b->n_markers)
                memcpy(b->flags, p + q + 4, b->n_markers);
            q += 4 + b->n_markers;
        }
        if (q != n)
            return fail(err, TF_E_TAG, at + q);
        f->tags |= TF_HAS_FLAGS;
        return 0;
    }
    case TF_TAG_SOURCE:
        if (n != 8)
            return fail(err, TF_E_TAG, off + 4);
        f->generation = ld_u32(p);
        f->upstream_iframe = ld_i32(p + 4);
        f->tags |= TF_HAS_SOURCE;
        return 0;
    default:
        return 0; /* unknown tags are skipped, as stock readers skip them */
    }
}

static int frame_decode(tf_frame *f, const uint8_t *buf, size_t len, tf_decode_err *err) {
    size_t off = 0, n;
    uint32_t cnt;
    int rc;
    if (len < 4)
        return fail(err, TF_E_TRUNCATED, 0);
    f->iframe = ld_i32(buf);
    off = 4;
    uint32_t nb;
    /* A body takes at least 13 bytes: its name's NUL and three counts. */
    if ((rc = get_count(buf, len, off, TF_MAX_BODIES, TF_E_BODIES, 13, &nb, err)) < 0)
        return rc;
    off += 4;
    for (uint32_t i = 0; i < nb; i++) {
        tf_body_frame *b = &f->bodies[i];
        if ((rc = get_str(buf, len, off, TF_NAME_MAX - 1, &n, err)) < 0)
            return rc;
        memcpy(b->name, buf + off, n + 1);
        off += n + 1;

        if ((rc = get_count(buf, len, off, TF_MAX_MARKERS, TF_E_MARKERS, 12, &cnt, err)) < 0)
            return rc;
        off += 4;
        if (cnt > b->cap_markers && tf_body_frame_reserve(b, cnt, 0, 0) < 0)
            return fail(err, TF_E_NOMEM, off - 4);
        get_markers(b->xyz, buf + off, cnt);
        b->n_markers = cnt;
        f->n_bodies = i + 1;
        off += 12 * (size_t)cnt;

        if ((rc = get_count(buf, len, off, UINT32_MAX, TF_E_COUNT, 56, &cnt, err)) < 0)
            return rc;
        off += 4;
        if (cnt > b->cap_segments && tf_body_frame_reserve(b, 0, cnt, 0) < 0)
            return fail(err, TF_E_NOMEM, off - 4);
        ld_f64s(b->segments, buf + off, 7 * (size_t)cnt);
        b->n_segments = cnt;
        off += 56 * (size_t)cnt;

        if ((rc = get_count(buf, len, off, UINT32_MAX, TF_E_COUNT, 8, &cnt, err)) < 0)
            return rc;
        off += 4;
        if (cnt > b->cap_dofs && tf_body_frame_reserve(b, 0, 0, cnt) < 0)
            return fail(err, TF_E_NOMEM, off - 4);
        ld_f64s(b->dofs, buf + off, cnt);
        b->n_dofs = cnt;
        off += 8 * (size_t)cnt;
        b->zoom = b->focus = 0;
    }

    if ((rc = get_count(buf, len, off, UINT32_MAX, TF_E_COUNT, 12, &cnt, err)) < 0)
        return rc;
    off += 4;
    if (grow_floats(&f->unident, &f->cap_unident, 3 * (size_t)cnt) < 0)
        return fail(err, TF_E_NOMEM, off - 4);
    ld_f32s(f->unident, buf + off, 3 * (size_t)cnt);
    f->n_unident = cnt;
    off += 12 * (size_t)cnt;

    int32_t a, s;
    if ((rc = get_pair(buf, len, off, 2, &a, &s, err)) < 0)
        return rc;
    size_t n_analog = (size_t)a * (size_t)s;
    if (grow_i16(&f->analog, &f->cap_analog, n_analog) < 0)
        return fail(err, TF_E_NOMEM, off);
    ld_i16s(f->analog, buf + off + 8, n_analog);
    f->n_channels = a;
    f->n_samples = s;
    off += 8 + 2 * n_analog;

    if ((rc = get_pair(buf, len, off, 28, &a, &s, err)) < 0)
        return rc;
    size_t n_forces = (size_t)a * (size_t)s * 7;
    if (grow_floats(&f->forces, &f->cap_forces, n_forces) < 0)
        return fail(err, TF_E_NOMEM, off);
    ld_f32s(f->forces, buf + off + 8, n_forces);
    f->n_plates = a;
    f->n_force_samples = s;
    off += 8 + 4 * n_forces;

    /* Section 6: four bytes or fewer is "no trailer" (old hosts), not a zero delay. */
    if (len - off <= 4)
        return 0;
    if (len - off < 8)
        return fail(err, TF_E_TRUNCATED, off + 4);
    f->has_trailer = true;
    f->reserved = ld_i32(buf + off);
    f->delay = ld_f32(buf + off + 4);
    off += 8;

    /* Section 7, read the way the stock reader reads it: blocks while more than four
     * bytes remain; a block that cannot hold its own header is an error, not padding. */
    while (len - off > 4) {
        if (len - off < 8)
            return fail(err, TF_E_TAG, off);
        int32_t tag = ld_i32(buf + off);
        int32_t nbytes = ld_i32(buf + off + 4);
        if (nbytes < 0 || (size_t)nbytes > len - off - 8)
            return fail(err, TF_E_TAG, off + 4);
        if ((rc = get_tag(f, tag, buf + off + 8, (uint32_t)nbytes, off, err)) < 0)
            return rc;
        off += 8 + (size_t)nbytes;
    }
    return 0;
}

int tf_frame_decode(tf_frame *f, const uint8_t *buf, size_t len, tf_decode_err *err) {
    if (!f || (!buf && len))
        return fail(err, TF_E_ARG, 0);
    if (!buf)
        buf = (const uint8_t *)"";
    f->n_bodies = 0;
    frame_clear_tail(f);
    int rc = frame_decode(f, buf, len, err);
    if (rc < 0) {
        /* Keep the frame self-consistent (counts its buffers back) for the next use. */
        frame_clear_tail(f);
        for (uint32_t i = 0; i < f->n_bodies; i++)
            f->bodies[i].n_segments = f->bodies[i].n_dofs = 0;
    }
    return rc;
}

/* ------------------------------------------------------------------ PATCH */

void tf_patch_init(tf_patch *p) {
    memset(p, 0, sizeof(*p));
}

void tf_patch_done(tf_patch *p) {
    if (!p)
        return;
    free(p->xyz);
    free(p->flags);
    tf_patch_init(p);
}

int tf_patch_reserve(tf_patch *p, int32_t count) {
    if (count < 0)
        return TF_E_RANGE;
    if ((size_t)count <= p->cap)
        return 0;
    size_t cap = p->cap, cap2 = p->cap;
    void *xyz = p->xyz, *flags = p->flags;
    int rc = grow(&xyz, &cap, (size_t)count, 3 * sizeof(float));
    p->xyz = xyz;
    if (rc == 0)
        rc = grow(&flags, &cap2, (size_t)count, 1);
    p->flags = flags;
    if (rc < 0)
        return rc;
    p->cap = (size_t)count;
    return 0;
}

long tf_patch_size(const tf_patch *p) {
    if (!p)
        return TF_E_ARG;
    if (p->count < 0 || p->count > (INT32_MAX - 16) / 13)
        return TF_E_RANGE;
    return 16 + 13 * (long)p->count;
}

long tf_patch_encode(const tf_patch *p, uint8_t *buf, size_t cap) {
    long size = tf_patch_size(p);
    if (size < 0)
        return size;
    if (!buf || cap < (size_t)size)
        return TF_E_NOSPACE;
    st_i32(buf, p->body);
    st_i32(buf + 4, p->marker);
    st_i32(buf + 8, p->first_iframe);
    st_i32(buf + 12, p->count);
    uint8_t *q = buf + 16;
    for (int32_t i = 0; i < p->count; i++) {
        const float *m = p->xyz + 3 * i;
        bool missing = isnan(m[0]) || isnan(m[1]) || isnan(m[2]);
        for (int k = 0; k < 3; k++)
            st_f32(q + 4 * k, missing ? TF_XEMPTY : m[k]);
        q[12] = p->flags[i];
        q += 13;
    }
    return size;
}

/* A point is missing on the wire as in frames (x = XEMPTY); in memory it is NaN x 3. */
int tf_patch_decode(tf_patch *p, const uint8_t *buf, size_t len, tf_decode_err *err) {
    if (len < 16)
        return fail(err, TF_E_TRUNCATED, len & ~(size_t)3);
    int32_t body = ld_i32(buf), marker = ld_i32(buf + 4), count = ld_i32(buf + 12);
    if (body < 0 || body >= TF_MAX_BODIES)
        return fail(err, TF_E_RANGE, 0);
    if (marker < 0 || marker >= TF_MAX_MARKERS)
        return fail(err, TF_E_RANGE, 4);
    if (count < 0 || (size_t)count > (len - 16) / 13)
        return fail(err, TF_E_COUNT, 12);
    if ((size_t)count * 13 != len - 16)
        return fail(err, TF_E_TRAILING, 16 + (size_t)count * 13);
    if (tf_patch_reserve(p, count) < 0)
        return fail(err, TF_E_NOMEM, 12);
    p->body = body;
    p->marker = marker;
    p->first_iframe = ld_i32(buf + 8);
    p->count = count;
    const uint8_t *q = buf + 16;
    for (int32_t i = 0; i < count; i++) {
        float *m = p->xyz + 3 * i;
        for (int k = 0; k < 3; k++)
            m[k] = ld_f32(q + 4 * k);
        if (m[0] == TF_XEMPTY || isnan(m[0]) || isnan(m[1]) || isnan(m[2]))
            m[0] = m[1] = m[2] = NAN;
        p->flags[i] = q[12];
        q += 13;
    }
    return 0;
}

/* ------------------------------------------------------------------ small payloads */

long tf_subscribe_encode(uint32_t channel, uint32_t flags, uint8_t *buf, size_t cap) {
    if (!buf || cap < 8)
        return TF_E_NOSPACE;
    st_u32(buf, channel);
    st_u32(buf + 4, flags);
    return 8;
}

int tf_subscribe_decode(uint32_t *ret_channel, uint32_t *ret_flags, const uint8_t *buf,
                        size_t len, tf_decode_err *err) {
    if (len < 8)
        return fail(err, TF_E_TRUNCATED, len < 4 ? 0 : 4);
    if (len > 8)
        return fail(err, TF_E_TRAILING, 8);
    *ret_channel = ld_u32(buf);
    *ret_flags = ld_u32(buf + 4);
    return 0;
}

long tf_errmsg_encode(int32_t code, const char *text, uint8_t *buf, size_t cap) {
    if (!buf || cap < 5)
        return TF_E_NOSPACE;
    size_t n = text ? strnlen(text, cap - 5) : 0;
    st_i32(buf, code);
    if (n)
        memcpy(buf + 4, text, n);
    buf[4 + n] = 0;
    return (long)(5 + n);
}

int tf_errmsg_decode(int32_t *ret_code, const char **ret_text, const uint8_t *buf,
                     size_t len, tf_decode_err *err) {
    if (len < 4)
        return fail(err, TF_E_TRUNCATED, 0);
    const uint8_t *nul = len > 4 ? memchr(buf + 4, 0, len - 4) : NULL;
    if (!nul)
        return fail(err, TF_E_STRING, 4);
    if ((size_t)(nul - buf) + 1 != len)
        return fail(err, TF_E_TRAILING, (size_t)(nul - buf) + 1);
    *ret_code = ld_i32(buf);
    *ret_text = (const char *)buf + 4;
    return 0;
}

/* ------------------------------------------------------------------ SDK2 datagrams */

long tf_sdk2_dgram_encode(uint16_t type, const uint8_t *payload, size_t n, uint8_t *buf,
                          size_t cap) {
    if (n > TF_SDK2_MAX_PAYLOAD)
        return TF_E_TOO_LARGE;
    if (n && !payload)
        return TF_E_ARG;
    if (!buf || cap < TF_SDK2_HDR + n)
        return TF_E_NOSPACE;
    buf[0] = (uint8_t)type;
    buf[1] = (uint8_t)(type >> 8);
    buf[2] = (uint8_t)n;
    buf[3] = (uint8_t)(n >> 8);
    if (n)
        memmove(buf + TF_SDK2_HDR, payload, n);
    return (long)(TF_SDK2_HDR + n);
}

int tf_sdk2_dgram_decode(const uint8_t *dgram, size_t len, uint16_t *ret_type,
                         const uint8_t **ret_payload, size_t *ret_n, tf_decode_err *err) {
    if (len < TF_SDK2_HDR)
        return fail(err, TF_E_TRUNCATED, 0);
    size_t n = (size_t)dgram[2] | (size_t)dgram[3] << 8;
    if (n > len - TF_SDK2_HDR)
        return fail(err, TF_E_TRUNCATED, 2);
    if (n < len - TF_SDK2_HDR)
        return fail(err, TF_E_TRAILING, TF_SDK2_HDR + n);
    if (n > TF_SDK2_MAX_PAYLOAD)
        return fail(err, TF_E_TOO_LARGE, 2);
    *ret_type = (uint16_t)(dgram[0] | dgram[1] << 8);
    *ret_payload = dgram + TF_SDK2_HDR;
    *ret_n = n;
    return 0;
}

/* ---- GENERAL_REQUEST ---- */

uint16_t tf_general_answer(const tf_host_info *h, const uint8_t *req, size_t n, uint8_t out[4],
                           size_t *ret_n) {
    static const char *const cmds[] = {"GetContextFrameRate", "GetContextAnalogSampleRate",
                                       "GetContextAnalogBitDepth", "GetUpAxis",
                                       "GetConversionToMillimeters", "GetFrameOfData"};
    size_t len = 0;
    while (len < n && req[len] != '\0')
        len++;
    *ret_n = 0;
    size_t which = sizeof(cmds) / sizeof(cmds[0]);
    for (size_t i = 0; i < sizeof(cmds) / sizeof(cmds[0]); i++)
        if (strlen(cmds[i]) == len && memcmp(cmds[i], req, len) == 0)
            which = i;
    switch (which) {
    case 0: st_f32(out, h->frame_rate); break;
    case 1: st_f32(out, h->analog_rate); break;
    case 2: st_i32(out, h->analog_bits); break;
    case 3: st_i32(out, h->up_axis); break;
    case 4: st_f32(out, h->to_mm); break;
    case 5: return TF_PKT_FRAME_OF_DATA;
    default: return TF_PKT_UNRECOGNIZED_REQUEST;
    }
    *ret_n = 4;
    return TF_PKT_GENERAL_REPLY;
}
