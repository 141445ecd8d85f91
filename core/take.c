/* The in-memory take: allocation, body grouping, lookup, gap figures, cutting. */
#include <math.h>
#include <stdlib.h>
#include <stdio.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

void tf_take_init(tf_take *t) { memset(t, 0, sizeof(*t)); }

void tf_take_done(tf_take *t) {
    if (!t)
        return;
    for (uint32_t b = 0; b < t->n_bodies; b++)
        free(t->bodies[b].name);
    free(t->bodies);
    if (t->names)
        for (uint32_t m = 0; m < t->n_markers; m++)
            free(t->names[m]);
    free(t->names);
    free(t->xyz);
    memset(t, 0, sizeof(*t));
}

int tf_take_alloc(tf_take *t, uint32_t n_frames, uint32_t n_markers) {
    size_t n = (size_t)n_frames * n_markers * 3;
    if (n_markers && n / n_markers / 3 != n_frames)
        return TF_E_NOMEM;
    char **names = calloc(n_markers ? n_markers : 1, sizeof(*names));
    float *xyz = malloc((n ? n : 1) * sizeof(*xyz));
    if (!names || !xyz) {
        free(names);
        free(xyz);
        return TF_E_NOMEM;
    }
    for (size_t i = 0; i < n; i++)
        xyz[i] = NAN;
    t->names = names;
    t->xyz = xyz;
    t->n_frames = n_frames;
    t->n_markers = n_markers;
    return 0;
}

static int add_body(tf_take *t, const char *name, size_t name_len, uint32_t first) {
    tf_take_body *b = realloc(t->bodies, (t->n_bodies + 1) * sizeof(*b));
    if (!b)
        return TF_E_NOMEM;
    t->bodies = b;
    char *copy = malloc(name_len + 1);
    if (!copy)
        return TF_E_NOMEM;
    memcpy(copy, name, name_len);
    copy[name_len] = '\0';
    b[t->n_bodies] = (tf_take_body){.name = copy, .first = first, .count = 0};
    t->n_bodies++;
    return 0;
}

/* The body prefix of a label: the text before its first ':' (none when there is no ':'
 * or it is the first or last character). */
static size_t prefix_len(const char *label) {
    const char *c = label ? strchr(label, ':') : NULL;
    if (!c || c == label || c[1] == '\0')
        return 0;
    return (size_t)(c - label);
}

/* The body a label names: its prefix, or `stem` for a label without one. */
static const char *label_body(const char *label, const char *stem, size_t *len) {
    size_t pl = prefix_len(label);
    *len = pl ? pl : strlen(stem);
    return pl ? label : stem;
}

int tf_take_group_bodies(tf_take *t, const char *stem) {
    uint32_t n = t->n_markers;
    const char *unprefixed = stem && *stem ? stem : "take";
    bool any_prefix = false;
    for (uint32_t m = 0; m < n; m++)
        any_prefix |= prefix_len(t->names[m]) > 0;
    if (!any_prefix) {
        int r = add_body(t, unprefixed, strlen(unprefixed), 0);
        if (r < 0)
            return r;
        t->bodies[0].count = n;
        return 0;
    }
    /* Stable grouping by body name in order of first appearance; markers with no prefix
     * belong to the body named after the stem (with any marker whose prefix is the stem). */
    uint32_t *order = malloc((n ? n : 1) * sizeof(*order));
    bool *placed = calloc(n ? n : 1, sizeof(*placed));
    char **names = malloc((n ? n : 1) * sizeof(*names));
    size_t n_values = (size_t)t->n_frames * n * 3;
    float *xyz = malloc((n_values ? n_values : 1) * sizeof(*xyz));
    int r = (!order || !placed || !names || !xyz) ? TF_E_NOMEM : 0;
    uint32_t k = 0;
    for (uint32_t m = 0; r == 0 && m < n; m++) {
        if (placed[m])
            continue;
        size_t blen;
        const char *bname = label_body(t->names[m], unprefixed, &blen);
        r = add_body(t, bname, blen, k);
        for (uint32_t j = m; r == 0 && j < n; j++) {
            size_t jlen;
            const char *jname = label_body(t->names[j], unprefixed, &jlen);
            if (placed[j] || jlen != blen || strncmp(jname, bname, blen) != 0)
                continue;
            placed[j] = true;
            order[k++] = j;
            t->bodies[t->n_bodies - 1].count++;
        }
    }
    if (r == 0) {
        for (uint32_t i = 0; i < n; i++) {
            char *old = t->names[order[i]];
            size_t pl = prefix_len(old);
            if (pl) {
                /* "Body: Marker" names "Marker": a writer puts no space after the ':'. */
                size_t skip = pl + 1;
                while (old[skip] == ' ' || old[skip] == '\t')
                    skip++;
                if (old[skip] == '\0') /* an all-blank name stays as it is */
                    skip = pl + 1;
                memmove(old, old + skip, strlen(old + skip) + 1);
            }
            names[i] = old;
        }
        for (uint32_t f = 0; f < t->n_frames; f++)
            for (uint32_t i = 0; i < n; i++)
                memcpy(xyz + ((size_t)f * n + i) * 3, tf_take_at(t, f, order[i]),
                       3 * sizeof(float));
        memcpy(t->names, names, n * sizeof(*names));
        free(t->xyz);
        t->xyz = xyz;
        xyz = NULL;
    }
    free(order);
    free(placed);
    free(names);
    free(xyz);
    return r;
}

/* Body b's label: its name trimmed of spaces, with tabs, line breaks and ':' as '_', cut
 * to TF_BODY_LABEL_MAX bytes, "BodyN" when that leaves nothing, and "_2", "_3" ... added
 * while an earlier body's label is the same. */
static char *body_label(const tf_take *t, uint32_t b, char *const *labels) {
    char base[TF_BODY_LABEL_MAX + 1];
    const char *s = t->bodies[b].name ? t->bodies[b].name : "";
    size_t n = 0;
    while (*s == ' ')
        s++;
    for (; *s && n < TF_BODY_LABEL_MAX; s++)
        base[n++] = (*s == '\t' || *s == '\r' || *s == '\n' || *s == ':') ? '_' : *s;
    while (n && base[n - 1] == ' ')
        n--;
    base[n] = '\0';
    if (n == 0)
        snprintf(base, sizeof(base), "Body%u", b + 1);
    char *label = malloc(sizeof(base) + 12);
    if (!label)
        return NULL;
    for (unsigned suffix = 1;; suffix++) {
        if (suffix == 1)
            snprintf(label, sizeof(base) + 12, "%s", base);
        else
            snprintf(label, sizeof(base) + 12, "%s_%u", base, suffix);
        bool taken = false;
        for (uint32_t i = 0; i < b && !taken; i++)
            taken = strcmp(labels[i], label) == 0;
        if (!taken)
            return label;
    }
}

int tf_take_body_labels(const tf_take *t, char ***ret) {
    *ret = NULL;
    bool needed = t->n_bodies > 1;
    for (uint32_t m = 0; !needed && t->n_bodies == 1 && m < t->n_markers; m++)
        needed = t->names && prefix_len(t->names[m]) > 0;
    if (!needed)
        return 0;
    char **labels = calloc(t->n_bodies, sizeof(*labels));
    if (!labels)
        return TF_E_NOMEM;
    for (uint32_t b = 0; b < t->n_bodies; b++)
        if (!(labels[b] = body_label(t, b, labels))) {
            tf_take_free_labels(labels, b);
            return TF_E_NOMEM;
        }
    *ret = labels;
    return 0;
}

void tf_take_free_labels(char **labels, uint32_t n) {
    for (uint32_t i = 0; labels && i < n; i++)
        free(labels[i]);
    free(labels);
}

static char *dup_str(const char *s) {
    if (!s)
        return NULL;
    size_t n = strlen(s) + 1;
    char *c = malloc(n);
    if (c)
        memcpy(c, s, n);
    return c;
}

int tf_take_copy(tf_take *dst, const tf_take *src) {
    tf_take t;
    tf_take_init(&t);
    int r = tf_take_alloc(&t, src->n_frames, src->n_markers);
    if (r < 0)
        return r;
    t.rate_hz = src->rate_hz;
    t.first_frame = src->first_frame;
    memcpy(t.units, src->units, sizeof(t.units));
    memcpy(t.xyz, src->xyz, (size_t)src->n_frames * src->n_markers * 3 * sizeof(float));
    for (uint32_t m = 0; m < src->n_markers; m++)
        if (src->names[m] && !(t.names[m] = dup_str(src->names[m])))
            r = TF_E_NOMEM;
    for (uint32_t b = 0; r == 0 && b < src->n_bodies; b++) {
        r = add_body(&t, src->bodies[b].name, strlen(src->bodies[b].name), src->bodies[b].first);
        if (r == 0)
            t.bodies[b].count = src->bodies[b].count;
    }
    if (r < 0) {
        tf_take_done(&t);
        return r;
    }
    *dst = t;
    return 0;
}

double tf_units_to_mm(const char *units) {
    if (strcmp(units, "m") == 0)
        return 1000.0;
    if (strcmp(units, "cm") == 0)
        return 10.0;
    return 1.0;
}

long tf_take_find(const tf_take *t, const char *name) {
    const char *colon = strchr(name, ':');
    for (uint32_t b = 0; b < t->n_bodies; b++) {
        const tf_take_body *body = &t->bodies[b];
        const char *mname = name;
        if (colon) {
            size_t bl = (size_t)(colon - name);
            if (strlen(body->name) != bl || strncmp(body->name, name, bl) != 0)
                continue;
            mname = colon + 1;
        }
        for (uint32_t m = body->first; m < body->first + body->count; m++)
            if (t->names[m] && strcmp(t->names[m], mname) == 0)
                return m;
    }
    return -1;
}

uint32_t tf_take_body_of(const tf_take *t, uint32_t marker) {
    for (uint32_t b = 0; b < t->n_bodies; b++)
        if (marker >= t->bodies[b].first && marker < t->bodies[b].first + t->bodies[b].count)
            return b;
    return 0;
}

void tf_take_gap_stats(const tf_take *t, uint32_t marker, tf_gap_stats *ret) {
    tf_gap_stats s = {0};
    bool seen_visible = false;
    uint32_t run = 0;
    for (uint32_t f = 0; f < t->n_frames; f++) {
        if (tf_take_missing(t, f, marker)) {
            s.missing++;
            run++;
            continue;
        }
        if (seen_visible && run > 0) {
            s.gaps++;
            s.gap_samples += run;
            if (run > s.longest)
                s.longest = run;
        }
        seen_visible = true;
        run = 0;
    }
    *ret = s;
}

int tf_take_cut(tf_take *t, uint32_t from, uint32_t to, uint32_t every) {
    if (every == 0 || from > to || to > t->n_frames)
        return TF_E_ARG;
    uint32_t n = (to - from + every - 1) / every;
    size_t row = (size_t)t->n_markers * 3;
    for (uint32_t i = 0; i < n; i++)
        memmove(t->xyz + i * row, t->xyz + (size_t)(from + i * every) * row,
                row * sizeof(float));
    t->n_frames = n;
    t->first_frame += (int32_t)from;
    t->rate_hz /= every;
    return 0;
}

static bool ends_with(const char *s, const char *ext) {
    size_t n = strlen(s), e = strlen(ext);
    if (n <= e)
        return false;
    for (size_t i = 0; i < e; i++) {
        char c = s[n - e + i];
        if (c >= 'A' && c <= 'Z')
            c = (char)(c - 'A' + 'a');
        if (c != ext[i])
            return false;
    }
    return true;
}

int tf_take_read(tf_take *ret, const uint8_t *buf, size_t len, const char *path,
                 tf_parse_err *err) {
    /* The stem names the body of a take whose labels carry no "Body:" prefix. */
    const char *base = strrchr(path, '/');
    base = base ? base + 1 : path;
    char stem[128];
    size_t n = strcspn(base, ".");
    if (n >= sizeof(stem))
        n = sizeof(stem) - 1;
    memcpy(stem, base, n);
    stem[n] = '\0';
    if (ends_with(path, ".trc"))
        return tf_trc_read(ret, buf, len, stem, err);
    if (ends_with(path, ".c3d"))
        return tf_c3d_read(ret, buf, len, stem, err);
    if (err) {
        err->code = TF_E_UNSUPPORTED;
        err->line = 0;
        err->offset = -1;
        snprintf(err->msg, sizeof(err->msg), "unknown take file extension (use .trc or .c3d)");
    }
    return TF_E_UNSUPPORTED;
}
