/* Unit tests of the C3D reader and writer: real files of every vendor and processor type,
 * synthetic files from an encoder written here, round trips, and damaged input. */
#include <dirent.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_error.h"
#include "tf_take.h"

/* ---- helpers ---- */

static uint8_t *load_path(const char *path, size_t *ret_len) {
    FILE *f = fopen(path, "rb");
    if (!f)
        return NULL;
    uint8_t *buf = NULL;
    size_t len = 0, cap = 0;
    for (;;) {
        if (len == cap) {
            cap = cap ? cap * 2 : 1 << 16;
            uint8_t *p = realloc(buf, cap);
            assert_non_null(p);
            buf = p;
        }
        size_t n = fread(buf + len, 1, cap - len, f);
        len += n;
        if (n == 0)
            break;
    }
    fclose(f);
    *ret_len = len;
    return buf;
}

/* A file from $TF_TESTDATA; the test fails when it is not there. */
static uint8_t *load_testdata(const char *name, size_t *ret_len) {
    const char *dir = getenv("TF_TESTDATA");
    assert_non_null(dir);
    char path[4096];
    snprintf(path, sizeof(path), "%s/%s", dir, name);
    uint8_t *buf = load_path(path, ret_len);
    if (!buf)
        fail_msg("cannot read %s", path);
    return buf;
}

/* A file from $TF_SHARED_DATA, or NULL when the shared data is absent. */
static uint8_t *load_shared(const char *name, size_t *ret_len) {
    const char *dir = getenv("TF_SHARED_DATA");
    if (!dir)
        return NULL;
    char path[4096];
    snprintf(path, sizeof(path), "%s/%s", dir, name);
    return load_path(path, ret_len);
}

static void read_ok(tf_take *t, const uint8_t *buf, size_t len, const char *stem) {
    tf_parse_err err = {0};
    int r = tf_c3d_read(t, buf, len, stem, &err);
    if (r != 0)
        fail_msg("tf_c3d_read(%s) = %d at byte %ld: %s", stem, r, err.offset, err.msg);
}

typedef struct gap_sum {
    uint32_t n, samples, longest;
} gap_sum;

static gap_sum gaps_of(const tf_take *t) {
    gap_sum s = {0};
    for (uint32_t m = 0; m < t->n_markers; m++) {
        tf_gap_stats g;
        tf_take_gap_stats(t, m, &g);
        s.n += g.gaps;
        s.samples += g.gap_samples;
        if (g.longest > s.longest)
            s.longest = g.longest;
    }
    return s;
}

static uint32_t fbits(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof(u));
    return u;
}

static float bitsf(uint32_t u) {
    float f;
    memcpy(&f, &u, sizeof(f));
    return f;
}

/* Every value bit for bit, and the same missing pattern (NaN in all three coordinates). */
static void assert_same_values(const tf_take *a, const tf_take *b) {
    assert_int_equal(a->n_frames, b->n_frames);
    assert_int_equal(a->n_markers, b->n_markers);
    for (uint32_t f = 0; f < a->n_frames; f++)
        for (uint32_t m = 0; m < a->n_markers; m++) {
            const float *p = tf_take_at(a, f, m), *q = tf_take_at(b, f, m);
            assert_int_equal(tf_take_missing(a, f, m), tf_take_missing(b, f, m));
            if (tf_take_missing(a, f, m)) {
                assert_true(isnan(q[1]) && isnan(q[2]));
                continue;
            }
            for (int c = 0; c < 3; c++)
                if (fbits(p[c]) != fbits(q[c]))
                    fail_msg("frame %u marker %u coordinate %d: %.9g vs %.9g", f, m, c,
                             (double)p[c], (double)q[c]);
        }
}

static uint16_t le16_at(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }

static const void *find_bytes(const uint8_t *hay, size_t n, const char *needle) {
    size_t k = strlen(needle);
    for (size_t i = 0; i + k <= n; i++)
        if (memcmp(hay + i, needle, k) == 0)
            return hay + i;
    return NULL;
}

static void assert_error_report(int r, const tf_parse_err *err, size_t len) {
    assert_true(r < 0);
    assert_int_equal(err->code, r);
    assert_int_equal(err->line, 0);
    assert_true(err->offset >= 0 && (size_t)err->offset <= len);
    assert_true(strlen(err->msg) > 10);
}

/* ---- expected figures (from ../shared/data/README.md) ---- */

typedef struct expect {
    const char *file;
    double rate;
    uint32_t frames, markers;
    const char *units;
    uint32_t gaps, gap_samples, longest;
} expect;

static const expect testdata_files[] = {
    {"Res16bits.c3d", 100, 100, 44, "mm", 3, 5, 3},
    {"Gait.c3d", 100, 487, 33, "mm", 0, 0, 0},
    {"Eb015pr.c3d", 50, 450, 26, "mm", 1, 12, 12},
    {"evart.c3d", 60, 243, 22, "mm", 3, 15, 12},
    {"MACsample.c3d", 60, 180, 33, "mm", 0, 0, 0},
    {"Walking_Hybrid_1_2.c3d", 240, 599, 25, "mm", 4, 231, 105},
    {"Sample_Jump2.c3d", 120, 264, 51, "mm", 0, 0, 0},
    {"kinematics_tennis_serve_nan.c3d", 50, 1092, 39, "m", 10, 145, 42},
};

static const expect shared_files[] = {
    {"btkdata/Gait.c3d", 100, 487, 33, "mm", 0, 0, 0},
    {"btkdata/Res16bits.c3d", 100, 100, 44, "mm", 3, 5, 3},
    {"btkdata/FunctionalWalk.c3d", 120, 438, 146, "mm", 12, 801, 75},
    {"btkdata/mocap36.c3d", 100, 1380, 36, "mm", 0, 0, 0},
    {"btkdata/Eb015pr.c3d", 50, 450, 26, "mm", 1, 12, 12},
    {"c3dorg/Walk1.c3d", 60, 151, 49, "mm", 0, 0, 0},
    {"c3dorg/Sample_Jump2.c3d", 120, 264, 51, "mm", 0, 0, 0},
    {"c3dorg/newwalk.c3d", 60, 360, 25, "mm", 0, 0, 0},
    {"c3dorg/MACsample.c3d", 60, 180, 33, "mm", 0, 0, 0},
    {"c3dorg/evart.c3d", 60, 243, 22, "mm", 3, 15, 12},
    {"c3dorg/Walking_Hybrid_1_1.c3d", 240, 672, 25, "mm", 3, 129, 72},
    {"c3dorg/Walking_Hybrid_1_2.c3d", 240, 599, 25, "mm", 4, 231, 105},
    {"c3dorg/Walking_Hybrid_1_3.c3d", 240, 626, 25, "mm", 5, 184, 59},
    {"c3dorg/Walking_Hybrid_1_4.c3d", 240, 649, 25, "mm", 4, 207, 89},
    {"c3dorg/Walking_Hybrid_1_5.c3d", 240, 646, 25, "mm", 7, 311, 83},
    {"c3dorg/gait-raw.c3d", 50, 142, 27, "mm", 1, 1, 1},
    {"c3dorg/ART-Human_2persons_integer.c3d", 60, 972, 126, "mm", 0, 0, 0},
    {"opensim-core/walking2.c3d", 250, 1249, 44, "mm", 0, 0, 0},
    {"opensim-core/walking5.c3d", 250, 1103, 40, "mm", 0, 0, 0},
    {"opensim-core/test_walking.c3d", 250, 806, 40, "mm", 0, 0, 0},
    {"kineticstoolkit/kinematics_tennis_serve.c3d", 50, 1092, 39, "m", 0, 0, 0},
    {"kineticstoolkit/kinematics_tennis_serve_nan.c3d", 50, 1092, 39, "m", 10, 145, 42},
    {"kineticstoolkit/kinematics_tennis_serve_2players.c3d", 50, 599, 78, "m", 0, 0, 0},
    {"kineticstoolkit/kinematics_basket_sprint.c3d", 120, 3678, 26, "m", 780, 15828, 1760},
    {"kineticstoolkit/kinematics_racing_propulsion.c3d", 69.993, 700, 41, "m", 224, 2077, 290},
    {"ezc3d/Vicon.c3d", 100, 580, 51, "mm", 34, 305, 71},
};

static void check_expect(const expect *e, const tf_take *t) {
    if (fabs(t->rate_hz - e->rate) > 1e-3)
        fail_msg("%s: rate %g, want %g", e->file, t->rate_hz, e->rate);
    if (t->n_frames != e->frames || t->n_markers != e->markers)
        fail_msg("%s: %u frames x %u markers, want %u x %u", e->file, t->n_frames, t->n_markers,
                 e->frames, e->markers);
    if (strcmp(t->units, e->units) != 0)
        fail_msg("%s: units '%s', want '%s'", e->file, t->units, e->units);
    gap_sum g = gaps_of(t);
    if (g.n != e->gaps || g.samples != e->gap_samples || g.longest != e->longest)
        fail_msg("%s: gaps %u / %u / %u, want %u / %u / %u", e->file, g.n, g.samples, g.longest,
                 e->gaps, e->gap_samples, e->longest);
    for (uint32_t m = 0; m < t->n_markers; m++)
        assert_true(t->names[m] && t->names[m][0] && t->names[m][0] != ' ');
    uint32_t in_bodies = 0;
    for (uint32_t b = 0; b < t->n_bodies; b++)
        in_bodies += t->bodies[b].count;
    assert_int_equal(in_bodies, t->n_markers);
}

/* ---- real files ---- */

static void test_testdata_figures(void **state) {
    (void)state;
    for (size_t i = 0; i < sizeof(testdata_files) / sizeof(testdata_files[0]); i++) {
        size_t len;
        uint8_t *buf = load_testdata(testdata_files[i].file, &len);
        tf_take t;
        read_ok(&t, buf, len, "stem");
        check_expect(&testdata_files[i], &t);
        tf_take_done(&t);
        free(buf);
    }
}

static const float *point_of(const tf_take *t, uint32_t frame, const char *name) {
    long m = tf_take_find(t, name);
    if (m < 0)
        fail_msg("no marker %s", name);
    return tf_take_at(t, frame, (uint32_t)m);
}

static void expect_point(const tf_take *t, uint32_t frame, const char *name, float x, float y,
                         float z) {
    const float *p = point_of(t, frame, name);
    if (fbits(p[0]) != fbits(x) || fbits(p[1]) != fbits(y) || fbits(p[2]) != fbits(z))
        fail_msg("%s frame %u: (%.9g %.9g %.9g), want (%.9g %.9g %.9g)", name, frame,
                 (double)p[0], (double)p[1], (double)p[2], (double)x, (double)y, (double)z);
}

/* Values decoded independently by a few lines of Python (struct.unpack on the same bytes:
 * IEEE little/big endian, VAX F-float halves swapped and divided by 4, int16 times the
 * scale rounded to float32). */
static void test_spot_values(void **state) {
    (void)state;
    size_t len;
    tf_take t;
    uint8_t *buf;

    buf = load_testdata("Eb015pr.c3d", &len); /* Intel float, Vicon */
    read_ok(&t, buf, len, "Eb015pr");
    assert_int_equal(t.first_frame, 1);
    expect_point(&t, 0, "RFT1", 248.58334350585938f, 226.83334350585938f, 37.41666793823242f);
    assert_true(tf_take_missing(&t, 449, (uint32_t)tf_take_find(&t, "pv4")));
    tf_take_done(&t);
    free(buf);

    buf = load_testdata("Gait.c3d", &len); /* DEC int16, EVaRT */
    read_ok(&t, buf, len, "Gait");
    expect_point(&t, 200, "RSHO", 1287.323486328125f, 113.47137451171875f, 1359.6474609375f);
    expect_point(&t, 200, "PX", 1175.19140625f, -29.46535301208496f, 1111.572998046875f);
    tf_take_done(&t);
    free(buf);

    buf = load_testdata("evart.c3d", &len); /* DEC int16 */
    read_ok(&t, buf, len, "evart");
    expect_point(&t, 100, "LASI", -86.85877990722656f, 111.51985931396484f, 1034.198486328125f);
    tf_take_done(&t);
    free(buf);

    /* MIPS int16. The header's scale (0.0551) is used, not POINT:SCALE (0.0215): with it
     * the shoulder is 1.45 m high and the heel-toe distance 19 cm. */
    buf = load_testdata("MACsample.c3d", &len);
    read_ok(&t, buf, len, "MACsample");
    expect_point(&t, 90, "RSHO", 1218.397216796875f, 89.39432525634766f, 1448.4967041015625f);
    expect_point(&t, 90, "RTOE", 1592.2330322265625f, 191.90570068359375f, 93.91364288330078f);
    tf_take_done(&t);
    free(buf);

    buf = load_testdata("Sample_Jump2.c3d", &len);
    read_ok(&t, buf, len, "Sample_Jump2");
    expect_point(&t, 100, "RASI", 669.0905151367188f, 305.6180725097656f, 1244.6348876953125f);
    tf_take_done(&t);
    free(buf);

    /* Qualisys: x = y = z = 0 with residual 65535.0 is missing; a visible point beside it. */
    buf = load_testdata("Walking_Hybrid_1_2.c3d", &len);
    read_ok(&t, buf, len, "Walking_Hybrid_1_2");
    assert_int_equal(t.first_frame, 602);
    assert_true(isnan(point_of(&t, 101, "R_THIGH_1")[0]));
    assert_true(isnan(point_of(&t, 101, "R_SHANK_1")[2]));
    expect_point(&t, 500, "R_THIGH_1", 1146.2996826171875f, -72.10163116455078f,
                 608.0125732421875f);
    tf_take_done(&t);
    free(buf);

    /* kineticstoolkit: NaN coordinates, metres, "Derrick:" prefixes become a body. */
    buf = load_testdata("kinematics_tennis_serve_nan.c3d", &len);
    read_ok(&t, buf, len, "serve");
    assert_string_equal(t.units, "m");
    assert_int_equal(t.n_bodies, 1);
    assert_string_equal(t.bodies[0].name, "Derrick");
    assert_true(isnan(point_of(&t, 134, "Derrick:RSHO")[1]));
    expect_point(&t, 500, "LASI", -0.45295050740242004f, 2.0788843631744385f,
                 0.8303491473197937f);
    tf_take_done(&t);
    free(buf);
}

static void roundtrip(const uint8_t *buf, size_t len, const char *stem) {
    tf_take a, b;
    read_ok(&a, buf, len, stem);
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(&a, &out), 0);
    assert_int_equal(out.len % 512, 0);
    read_ok(&b, out.data, out.len, stem);
    assert_same_values(&a, &b);
    assert_true(fbits((float)a.rate_hz) == fbits((float)b.rate_hz));
    assert_int_equal(a.first_frame, b.first_frame);
    assert_string_equal(a.units, b.units);
    /* One body is written without prefixes (the convention for single-subject files), so
     * it reads back named after the stem; several keep their names. */
    assert_int_equal(a.n_bodies, b.n_bodies);
    if (a.n_bodies == 1)
        assert_string_equal(b.bodies[0].name, stem);
    for (uint32_t i = 0; i < a.n_bodies; i++) {
        if (a.n_bodies > 1)
            assert_string_equal(a.bodies[i].name, b.bodies[i].name);
        assert_int_equal(a.bodies[i].first, b.bodies[i].first);
        assert_int_equal(a.bodies[i].count, b.bodies[i].count);
    }
    for (uint32_t m = 0; m < a.n_markers; m++)
        assert_string_equal(a.names[m], b.names[m]);
    tf_buf_done(&out);
    tf_take_done(&a);
    tf_take_done(&b);
}

static void test_roundtrip_real_files(void **state) {
    (void)state;
    for (size_t i = 0; i < sizeof(testdata_files) / sizeof(testdata_files[0]); i++) {
        size_t len;
        uint8_t *buf = load_testdata(testdata_files[i].file, &len);
        roundtrip(buf, len, "stem");
        free(buf);
    }
}

/* Two bodies: labels become "Body:Marker" in the file; one body: plain names. */
static void test_writer_labels_by_bodies(void **state) {
    (void)state;
    size_t len;
    uint8_t *buf = load_shared("kineticstoolkit/kinematics_tennis_serve_2players.c3d", &len);
    if (!buf) {
        skip();
        return;
    }
    tf_take t;
    read_ok(&t, buf, len, "players");
    assert_int_equal(t.n_bodies, 2);
    assert_string_equal(t.bodies[0].name, "Derrick");
    assert_string_equal(t.bodies[1].name, "Viktor");
    assert_int_equal(t.bodies[1].count, 39);
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(&t, &out), 0);
    assert_non_null(find_bytes(out.data, out.len, "Viktor:C7"));
    roundtrip(buf, len, "players");
    tf_take_done(&t);
    tf_buf_done(&out);
    free(buf);

    buf = load_testdata("Sample_Jump2.c3d", &len);
    read_ok(&t, buf, len, "jump");
    assert_int_equal(t.n_bodies, 1);
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(&t, &out), 0);
    assert_null(find_bytes(out.data, out.len, "jump:"));
    assert_non_null(find_bytes(out.data, out.len, "RASI"));
    tf_take_done(&t);
    tf_buf_done(&out);
    free(buf);
}


/* The header and the parameter section of a written file agree with each other and with
 * the C3D layout (checked here by hand, not through the reader). */
static void test_writer_layout(void **state) {
    (void)state;
    size_t len;
    uint8_t *buf = load_testdata("Eb015pr.c3d", &len);
    tf_take t;
    read_ok(&t, buf, len, "Eb015pr");
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(&t, &out), 0);
    const uint8_t *h = out.data;
    assert_int_equal(h[0], 2);
    assert_int_equal(h[1], 0x50);
    assert_int_equal(le16_at(h + 2), 26);
    assert_int_equal(le16_at(h + 4), 0);
    assert_int_equal(le16_at(h + 6), 1);
    assert_int_equal(le16_at(h + 8), 450);
    assert_true(bitsf((uint32_t)le16_at(h + 12) | (uint32_t)le16_at(h + 14) << 16) < 0.0f);
    assert_true(bitsf((uint32_t)le16_at(h + 20) | (uint32_t)le16_at(h + 22) << 16) == 50.0f);
    uint16_t data_start = le16_at(h + 16);
    const uint8_t *ph = h + 512;
    assert_int_equal(ph[1], 0x50);
    assert_int_equal(ph[3], 84);
    assert_int_equal(data_start, 2 + ph[2]);
    assert_int_equal(out.len, (size_t)(data_start - 1) * 512 + ((450 * 26 * 16 + 511) / 512) * 512);
    /* Every entry: walk the chain and find POINT:DATA_START; the last link is 0. */
    size_t pos = 512 + 4;
    int point_id = 0, found_data_start = 0, found_desc = 0, entries = 0;
    for (;;) {
        int8_t nl = (int8_t)out.data[pos];
        int8_t id = (int8_t)out.data[pos + 1];
        assert_true(nl > 0);
        const char *name = (const char *)out.data + pos + 2;
        uint16_t next = le16_at(out.data + pos + 2 + nl);
        if (id < 0 && nl == 5 && memcmp(name, "POINT", 5) == 0)
            point_id = -id;
        if (id == point_id && nl == 10 && memcmp(name, "DATA_START", 10) == 0) {
            const uint8_t *q = out.data + pos + 4 + nl;
            assert_int_equal((int8_t)q[0], 2);
            assert_int_equal(le16_at(q + 2), data_start);
            found_data_start = 1;
        }
        if (id == point_id && nl == 12 && memcmp(name, "DESCRIPTIONS", 12) == 0)
            found_desc = 1;
        entries++;
        if (next == 0)
            break;
        pos += 2 + (size_t)nl + next;
        assert_true(pos < (size_t)(data_start - 1) * 512);
    }
    assert_true(found_data_start && found_desc && entries > 10);
    /* A missing point is 0, 0, 0 with residual -1. */
    uint32_t m = (uint32_t)tf_take_find(&t, "pv4");
    const uint8_t *p = out.data + (size_t)(data_start - 1) * 512 + ((size_t)449 * 26 + m) * 16;
    static const uint8_t missing[16] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x80, 0xbf};
    assert_memory_equal(p, missing, 16);
    tf_buf_done(&out);
    tf_take_done(&t);
    free(buf);
}

/* A take built here: marker m at frame f is (m + f/4, -f, 1000 + m), missing when
 * (f + 3m) % 11 == 5. */
static void make_take(tf_take *t, uint32_t frames, uint32_t markers, uint32_t bodies) {
    tf_take_init(t);
    assert_int_equal(tf_take_alloc(t, frames, markers), 0);
    t->rate_hz = 120;
    t->first_frame = 1;
    memcpy(t->units, "mm", 3);
    for (uint32_t m = 0; m < markers; m++) {
        char name[64];
        if (bodies > 1)
            snprintf(name, sizeof(name), "B%u:M%u", m % bodies, m);
        else
            snprintf(name, sizeof(name), "M%u", m);
        t->names[m] = strdup(name);
        assert_non_null(t->names[m]);
    }
    for (uint32_t f = 0; f < frames; f++)
        for (uint32_t m = 0; m < markers; m++) {
            if ((f + 3 * m) % 11 == 5)
                continue;
            float *p = tf_take_at(t, f, m);
            p[0] = (float)m + (float)f / 4.0f;
            p[1] = -(float)f;
            p[2] = 1000.0f + (float)m;
        }
    assert_int_equal(tf_take_group_bodies(t, "made"), 0);
}

static void write_read(const tf_take *t, tf_take *ret) {
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(t, &out), 0);
    read_ok(ret, out.data, out.len, "made");
    tf_buf_done(&out);
}

static void test_writer_labels2(void **state) {
    (void)state;
    tf_take t, b;
    make_take(&t, 20, 300, 1);
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(&t, &out), 0);
    assert_non_null(find_bytes(out.data, out.len, "LABELS2"));
    tf_buf_done(&out);
    write_read(&t, &b);
    assert_same_values(&t, &b);
    for (uint32_t m = 0; m < 300; m++)
        assert_string_equal(t.names[m], b.names[m]);
    tf_take_done(&t);
    tf_take_done(&b);

    /* 3 bodies: prefixes survive the trip; a single-body take reads back under the stem. */
    make_take(&t, 10, 9, 3);
    write_read(&t, &b);
    assert_int_equal(b.n_bodies, 3);
    assert_string_equal(b.bodies[2].name, "B2");
    assert_true(tf_take_find(&b, "B1:M4") >= 0);
    assert_same_values(&t, &b);
    tf_take_done(&t);
    tf_take_done(&b);
}

/* More frames than the header's 16 bits hold: TRIAL:ACTUAL_*_FIELD carries them. */
static void test_long_frames_roundtrip(void **state) {
    (void)state;
    tf_take t, b;
    make_take(&t, 70000, 1, 1);
    write_read(&t, &b);
    assert_int_equal(b.n_frames, 70000);
    assert_int_equal(b.first_frame, 1);
    assert_same_values(&t, &b);
    tf_take_done(&b);

    t.first_frame = 100000; /* past 16 bits itself */
    write_read(&t, &b);
    assert_int_equal(b.first_frame, 100000);
    assert_int_equal(b.n_frames, 70000);
    tf_take_done(&b);

    assert_int_equal(tf_take_cut(&t, 0, 10, 1), 0);
    t.first_frame = 65530; /* the last frame (65539) does not fit the header */
    write_read(&t, &b);
    assert_int_equal(b.first_frame, 65530);
    assert_int_equal(b.n_frames, 10);
    assert_same_values(&t, &b);
    tf_take_done(&b);
    tf_take_done(&t);
}

/* ---- synthetic files from an independent encoder ---- */

typedef struct syn {
    int proc;                  /* 84 Intel, 85 DEC, 86 MIPS */
    bool is_float;
    float scale;               /* int storage: value = word * scale */
    uint16_t points;
    uint16_t analog_used, analog_spf;
    float rate;
    uint32_t frames;           /* frames of data written */
    uint16_t h_first, h_last;
    int frames_type;           /* POINT:FRAMES: 0 absent, 2 int16, 4 float */
    uint32_t frames_value;
    bool trial;
    uint32_t t_start, t_end;
    bool lowercase_groups;     /* "point", "analog": group names matched in any case */
} syn;

typedef struct enc {
    uint8_t *b;
    size_t len, cap;
    int proc;
    size_t link;
} enc;

static void e_raw(enc *e, const void *p, size_t n) {
    if (e->len + n > e->cap) {
        e->cap = (e->len + n) * 2 + 1024;
        e->b = realloc(e->b, e->cap);
        assert_non_null(e->b);
    }
    memcpy(e->b + e->len, p, n);
    e->len += n;
}

static void e_u8(enc *e, uint8_t v) { e_raw(e, &v, 1); }

static void enc_u16(int proc, uint8_t *p, uint16_t v) {
    if (proc == 86) {
        p[0] = (uint8_t)(v >> 8);
        p[1] = (uint8_t)v;
    } else {
        p[0] = (uint8_t)v;
        p[1] = (uint8_t)(v >> 8);
    }
}

/* IEEE little or big endian, or VAX F-float: four times the IEEE value, 16-bit halves
 * swapped (test values stay far from the exponent limits). */
static void enc_f32(int proc, uint8_t *p, float v) {
    uint32_t u = fbits(v);
    if (proc == 86) {
        p[0] = (uint8_t)(u >> 24);
        p[1] = (uint8_t)(u >> 16);
        p[2] = (uint8_t)(u >> 8);
        p[3] = (uint8_t)u;
    } else if (proc == 85) {
        u = v == 0.0f ? 0 : fbits(v * 4.0f);
        p[0] = (uint8_t)(u >> 16);
        p[1] = (uint8_t)(u >> 24);
        p[2] = (uint8_t)u;
        p[3] = (uint8_t)(u >> 8);
    } else {
        p[0] = (uint8_t)u;
        p[1] = (uint8_t)(u >> 8);
        p[2] = (uint8_t)(u >> 16);
        p[3] = (uint8_t)(u >> 24);
    }
}

static void e_u16(enc *e, uint16_t v) {
    uint8_t p[2];
    enc_u16(e->proc, p, v);
    e_raw(e, p, 2);
}

static void e_f32(enc *e, float v) {
    uint8_t p[4];
    enc_f32(e->proc, p, v);
    e_raw(e, p, 4);
}

static void e_head(enc *e, int id, const char *name) {
    e_u8(e, (uint8_t)strlen(name));
    e_u8(e, (uint8_t)(int8_t)id);
    e_raw(e, name, strlen(name));
    e->link = e->len;
    e_u16(e, 0);
}

static void e_tail(enc *e) {
    e_u8(e, 0); /* empty description */
    enc_u16(e->proc, e->b + e->link, (uint16_t)(e->len - e->link));
}

static void e_group(enc *e, int id, const char *name) {
    e_head(e, -id, name);
    e_tail(e);
}

static void e_param_i16(enc *e, int gid, const char *name, const uint16_t *v, int n) {
    e_head(e, gid, name);
    e_u8(e, 2);
    e_u8(e, n > 1 ? 1 : 0);
    if (n > 1)
        e_u8(e, (uint8_t)n);
    for (int i = 0; i < n; i++)
        e_u16(e, v[i]);
    e_tail(e);
}

static void e_param_f32(enc *e, int gid, const char *name, float v) {
    e_head(e, gid, name);
    e_u8(e, 4);
    e_u8(e, 0);
    e_f32(e, v);
    e_tail(e);
}

static void e_param_labels(enc *e, int gid, uint16_t n) {
    e_head(e, gid, "LABELS");
    e_u8(e, (uint8_t)-1);
    e_u8(e, 2);
    e_u8(e, 6);
    e_u8(e, (uint8_t)n);
    for (uint16_t m = 0; m < n; m++) {
        char l[8];
        snprintf(l, sizeof(l), "P%-5u", (unsigned)m);
        e_raw(e, l, 6);
    }
    e_tail(e);
}

static float syn_value(const syn *s, uint32_t f, uint32_t m, int c, int16_t *word) {
    int16_t w = c == 0   ? (int16_t)(100 * m + f % 1000 + 1)
                : c == 1 ? (int16_t)(-(int)(f % 1000) - 1)
                         : (int16_t)(2000 + m);
    if (word)
        *word = w;
    if (s->is_float)
        return (float)w / 4.0f;
    return (float)w * s->scale;
}

static bool syn_missing(uint32_t f, uint32_t m) { return (f + 2 * m) % 9 == 4; }

/* A whole C3D file by the specification, written without the code under test. */
static uint8_t *syn_build(const syn *s, size_t *ret_len) {
    enc e = {.proc = s->proc};
    e_raw(&e, (uint8_t[512]){0}, 512);
    e_u8(&e, 1);
    e_u8(&e, 0x50);
    e_u8(&e, 0); /* block count, patched */
    e_u8(&e, (uint8_t)s->proc);
    e_group(&e, 1, s->lowercase_groups ? "point" : "POINT");
    e_group(&e, 2, s->lowercase_groups ? "analog" : "ANALOG");
    if (s->trial)
        e_group(&e, 3, "TRIAL");
    uint16_t v[2] = {s->points, 0};
    e_param_i16(&e, 1, "USED", v, 1);
    e_param_f32(&e, 1, "SCALE", s->is_float ? -s->scale : s->scale);
    e_param_f32(&e, 1, "RATE", s->rate);
    size_t ds_at = e.len + 4 + 10 + 2; /* value of DATA_START, patched */
    e_param_i16(&e, 1, "DATA_START", v, 1);
    if (s->frames_type == 2) {
        v[0] = (uint16_t)s->frames_value;
        e_param_i16(&e, 1, "FRAMES", v, 1);
    } else if (s->frames_type == 4) {
        e_param_f32(&e, 1, "FRAMES", (float)s->frames_value);
    }
    e_param_labels(&e, 1, s->points);
    v[0] = s->analog_used;
    e_param_i16(&e, 2, "USED", v, 1);
    e_param_f32(&e, 2, "RATE", s->rate * s->analog_spf);
    if (s->trial) {
        uint16_t w[2] = {(uint16_t)s->t_start, (uint16_t)(s->t_start >> 16)};
        e_param_i16(&e, 3, "ACTUAL_START_FIELD", w, 2);
        w[0] = (uint16_t)s->t_end;
        w[1] = (uint16_t)(s->t_end >> 16);
        e_param_i16(&e, 3, "ACTUAL_END_FIELD", w, 2);
    }
    enc_u16(s->proc, e.b + e.link, 0);
    while (e.len % 512)
        e_u8(&e, 0);
    uint16_t data_start = (uint16_t)(e.len / 512 + 1);
    e.b[512 + 2] = (uint8_t)(e.len / 512 - 1);
    enc_u16(s->proc, e.b + ds_at, data_start);

    uint8_t *h = e.b;
    h[0] = 2;
    h[1] = 0x50;
    enc_u16(s->proc, h + 2, s->points);
    enc_u16(s->proc, h + 4, (uint16_t)(s->analog_used * s->analog_spf));
    enc_u16(s->proc, h + 6, s->h_first);
    enc_u16(s->proc, h + 8, s->h_last);
    enc_f32(s->proc, h + 12, s->is_float ? -s->scale : s->scale);
    enc_u16(s->proc, h + 16, data_start);
    enc_u16(s->proc, h + 18, s->analog_spf);
    enc_f32(s->proc, h + 20, s->rate);

    for (uint32_t f = 0; f < s->frames; f++) {
        for (uint32_t m = 0; m < s->points; m++) {
            bool miss = syn_missing(f, m);
            for (int c = 0; c < 3; c++) {
                int16_t w;
                float x = syn_value(s, f, m, c, &w);
                if (s->is_float)
                    e_f32(&e, miss ? 0.0f : x);
                else
                    e_u16(&e, miss ? 0 : (uint16_t)w);
            }
            if (s->is_float)
                e_f32(&e, miss ? -1.0f : 3.0f);
            else
                e_u16(&e, miss ? 0xffff : 3);
        }
        /* Analog samples: large junk a reader that does not skip them would take for
         * coordinates. */
        for (uint32_t a = 0; a < (uint32_t)s->analog_used * s->analog_spf; a++) {
            if (s->is_float)
                e_f32(&e, 12345.0f);
            else
                e_u16(&e, 0x7777);
        }
    }
    *ret_len = e.len;
    return e.b;
}

static void check_syn(const syn *s, const tf_take *t) {
    assert_int_equal(t->n_frames, s->frames);
    assert_int_equal(t->n_markers, s->points);
    assert_true(fabs(t->rate_hz - s->rate) < 1e-9);
    for (uint32_t m = 0; m < s->points; m++) {
        char want[8];
        snprintf(want, sizeof(want), "P%u", (unsigned)m);
        assert_string_equal(t->names[m], want);
    }
    for (uint32_t f = 0; f < s->frames; f++)
        for (uint32_t m = 0; m < s->points; m++) {
            const float *p = tf_take_at(t, f, m);
            if (syn_missing(f, m)) {
                assert_true(isnan(p[0]) && isnan(p[1]) && isnan(p[2]));
                continue;
            }
            for (int c = 0; c < 3; c++)
                if (fbits(p[c]) != fbits(syn_value(s, f, m, c, NULL)))
                    fail_msg("proc %d float %d: frame %u marker %u c %d: %.9g want %.9g", s->proc,
                             s->is_float, f, m, c, (double)p[c],
                             (double)syn_value(s, f, m, c, NULL));
        }
}

static void test_synthetic_processors(void **state) {
    (void)state;
    static const int procs[3] = {84, 85, 86};
    for (int i = 0; i < 3; i++)
        for (int fl = 0; fl < 2; fl++) {
            syn s = {.proc = procs[i],
                     .is_float = fl,
                     .scale = fl ? 1.0f : 0.0625f,
                     .points = 5,
                     .analog_used = 3,
                     .analog_spf = 4,
                     .rate = 60,
                     .frames = 40,
                     .h_first = 7,
                     .h_last = 46,
                     .frames_type = 2,
                     .frames_value = 40,
                     .lowercase_groups = i == 2};
            size_t len;
            uint8_t *buf = syn_build(&s, &len);
            tf_take t;
            read_ok(&t, buf, len, "syn");
            check_syn(&s, &t);
            assert_int_equal(t.first_frame, 7);
            tf_take_done(&t);
            free(buf);
        }
}

/* POINT:FRAMES as an int16 above 32767 (read unsigned), as a float, and the TRIAL pair,
 * when the header's last frame is saturated at 65535. */
static void test_long_frame_counts_variants(void **state) {
    (void)state;
    syn s = {.proc = 84,
             .is_float = true,
             .scale = 1.0f,
             .points = 1,
             .rate = 100,
             .frames = 65500,
             .h_first = 100,
             .h_last = 65535,
             .frames_type = 2,
             .frames_value = 65500};
    size_t len;
    uint8_t *buf = syn_build(&s, &len);
    tf_take t;
    read_ok(&t, buf, len, "syn");
    check_syn(&s, &t);
    assert_int_equal(t.first_frame, 100);
    tf_take_done(&t);
    free(buf);

    s.frames = s.frames_value = 70001;
    s.h_first = 1;
    s.frames_type = 4;
    buf = syn_build(&s, &len);
    read_ok(&t, buf, len, "syn");
    check_syn(&s, &t);
    tf_take_done(&t);
    free(buf);

    s.frames_type = 0;
    s.trial = true;
    s.t_start = 200000;
    s.t_end = 200000 + 70001 - 1;
    buf = syn_build(&s, &len);
    read_ok(&t, buf, len, "syn");
    check_syn(&s, &t);
    assert_int_equal(t.first_frame, 200000);
    tf_take_done(&t);
    free(buf);
}

/* Each missing-marker convention on its own, on points patched into synthetic files. */
static void patch_point(uint8_t *buf, uint32_t f, uint32_t m, const float v[4]) {
    size_t off = (size_t)(le16_at(buf + 16) - 1) * 512 + ((size_t)f * 5 + m) * 16;
    for (int c = 0; c < 4; c++) {
        uint32_t u = fbits(v[c]);
        for (int k = 0; k < 4; k++)
            buf[off + 4 * (size_t)c + (size_t)k] = (uint8_t)(u >> (8 * k));
    }
}

static void patch_point16(uint8_t *buf, uint32_t f, uint32_t m, const int16_t v[4]) {
    size_t off = (size_t)(le16_at(buf + 16) - 1) * 512 + ((size_t)f * 5 + m) * 8;
    for (int c = 0; c < 4; c++) {
        buf[off + 2 * (size_t)c] = (uint8_t)v[c];
        buf[off + 2 * (size_t)c + 1] = (uint8_t)((uint16_t)v[c] >> 8);
    }
}

static void test_missing_conventions(void **state) {
    (void)state;
    syn s = {.proc = 84, .is_float = true, .scale = 1, .points = 5, .rate = 100, .frames = 4,
             .h_first = 1, .h_last = 4};
    size_t len;
    uint8_t *buf = syn_build(&s, &len);
    patch_point(buf, 0, 0, (const float[4]){0, 0, 0, 3});            /* zeros (Qualisys) */
    patch_point(buf, 0, 1, (const float[4]){1, 2, 3, 65535});        /* word 0xFFFF = -1 */
    patch_point(buf, 0, 2, (const float[4]){1, 2, 3, 24597});        /* cameras + residual */
    patch_point(buf, 0, 3, (const float[4]){1, 2, 3, -1});           /* residual -1 */
    patch_point(buf, 1, 0, (const float[4]){NAN, 2, 3, 0});          /* NaN (kineticstoolkit) */
    patch_point(buf, 1, 1, (const float[4]){1, INFINITY, 3, 0});     /* not a coordinate */
    patch_point(buf, 1, 2, (const float[4]){0, 0, 5, 0});            /* on two axes: visible */
    patch_point(buf, 1, 3, (const float[4]){7, 8, 9, NAN});          /* no residual: visible */
    tf_take t;
    read_ok(&t, buf, len, "conv");
    assert_true(tf_take_missing(&t, 0, 0));
    assert_true(tf_take_missing(&t, 0, 1));
    assert_false(tf_take_missing(&t, 0, 2));
    assert_true(tf_take_at(&t, 0, 2)[2] == 3.0f);
    assert_true(tf_take_missing(&t, 0, 3));
    assert_true(tf_take_missing(&t, 1, 0));
    assert_true(isnan(tf_take_at(&t, 1, 0)[2])); /* all three NaN */
    assert_true(tf_take_missing(&t, 1, 1));
    assert_false(tf_take_missing(&t, 1, 2));
    assert_true(tf_take_at(&t, 1, 2)[2] == 5.0f);
    assert_false(tf_take_missing(&t, 1, 3));
    tf_take_done(&t);
    free(buf);

    s.is_float = false;
    s.scale = 0.5f;
    buf = syn_build(&s, &len);
    patch_point16(buf, 0, 0, (const int16_t[4]){0, 0, 0, 5});
    patch_point16(buf, 0, 1, (const int16_t[4]){10, 20, 30, -2});
    patch_point16(buf, 0, 2, (const int16_t[4]){0, 0, 1, 0});
    patch_point16(buf, 0, 3, (const int16_t[4]){-10, 20, 30, 0x1234});
    read_ok(&t, buf, len, "conv");
    assert_true(tf_take_missing(&t, 0, 0));
    assert_true(tf_take_missing(&t, 0, 1));
    assert_false(tf_take_missing(&t, 0, 2));
    assert_true(tf_take_at(&t, 0, 2)[2] == 0.5f);
    assert_false(tf_take_missing(&t, 0, 3));
    assert_true(tf_take_at(&t, 0, 3)[0] == -5.0f);
    tf_take_done(&t);
    free(buf);
}

/* ---- damaged input ---- */

static void expect_fail(const uint8_t *buf, size_t len, int code) {
    tf_take t;
    tf_take_init(&t);
    t.n_frames = 12345; /* ret stays untouched on failure */
    tf_parse_err err = {0};
    int r = tf_c3d_read(&t, buf, len, "bad", &err);
    if (r == 0)
        fail_msg("a damaged file of %zu bytes was read (%u frames)", len, t.n_frames);
    assert_error_report(r, &err, len);
    if (code)
        assert_int_equal(r, code);
    assert_int_equal(t.n_frames, 12345);
    assert_null(t.xyz);
}

/* Where the frames end according to the header, computed here independently. */
static size_t data_end(const uint8_t *b) {
    int proc = b[(b[0] - 1) * 512 + 3];
    uint16_t np = proc == 86 ? (uint16_t)(b[2] << 8 | b[3]) : le16_at(b + 2);
    uint16_t na = proc == 86 ? (uint16_t)(b[4] << 8 | b[5]) : le16_at(b + 4);
    uint16_t first = proc == 86 ? (uint16_t)(b[6] << 8 | b[7]) : le16_at(b + 6);
    uint16_t last = proc == 86 ? (uint16_t)(b[8] << 8 | b[9]) : le16_at(b + 8);
    uint16_t ds = proc == 86 ? (uint16_t)(b[16] << 8 | b[17]) : le16_at(b + 16);
    uint8_t sign = proc == 86 ? b[12] : proc == 85 ? b[13] : b[15];
    size_t word = (sign & 0x80) ? 4 : 2;
    return (size_t)(ds - 1) * 512 + (size_t)(last - first + 1) * (np * 4u + na) * word;
}

static void test_truncated(void **state) {
    (void)state;
    static const char *const files[] = {"Res16bits.c3d", "Gait.c3d", "MACsample.c3d",
                                        "kinematics_tennis_serve_nan.c3d"};
    for (size_t i = 0; i < sizeof(files) / sizeof(files[0]); i++) {
        size_t len;
        uint8_t *buf = load_testdata(files[i], &len);
        size_t end = data_end(buf);
        assert_true(end <= len);
        for (size_t cut = 0; cut < len; cut += cut < 6000 ? 37 : 4999) {
            uint8_t *copy = malloc(cut ? cut : 1); /* exact size: ASan sees any overread */
            assert_non_null(copy);
            memcpy(copy, buf, cut);
            if (cut < end) {
                expect_fail(copy, cut, 0);
            } else {
                tf_take t;
                read_ok(&t, copy, cut, "cut");
                tf_take_done(&t);
            }
            free(copy);
        }
        expect_fail(buf, end - 1, TF_E_TRUNCATED);
        free(buf);
    }
}

static uint8_t *small_file(size_t *ret_len) {
    tf_take t;
    make_take(&t, 6, 4, 1);
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_c3d_write(&t, &out), 0);
    tf_take_done(&t);
    *ret_len = out.len;
    return out.data;
}

/* Offset of the data of POINT:<name> in a file this writer made (group POINT is id 1). */
static size_t param_data(const uint8_t *b, const char *name) {
    size_t pos = 512 + 4, nl = strlen(name);
    for (;;) {
        size_t n = (size_t)abs((int8_t)b[pos]);
        uint16_t next = le16_at(b + pos + 2 + n);
        if ((int8_t)b[pos + 1] == 1 && n == nl && memcmp(b + pos + 2, name, n) == 0)
            return pos + 4 + n; /* type byte */
        assert_true(next != 0);
        pos += 2 + n + next;
    }
}

static void test_corrupted(void **state) {
    (void)state;
    size_t len;
    uint8_t *orig = small_file(&len);
    uint8_t *b = malloc(len);
    assert_non_null(b);
    tf_take t;

    memcpy(b, orig, len);
    read_ok(&t, b, len, "ok");
    tf_take_done(&t);

#define RESET() memcpy(b, orig, len)
    RESET();
    b[1] = 0x51;
    expect_fail(b, len, TF_E_MAGIC);
    RESET();
    b[0] = 200; /* parameter block past the end */
    expect_fail(b, len, TF_E_TRUNCATED);
    RESET();
    b[0] = 1; /* parameters inside the header */
    expect_fail(b, len, TF_E_RANGE);
    RESET();
    b[512 + 3] = 99; /* processor type */
    expect_fail(b, len, TF_E_UNSUPPORTED);
    /* The first group's link word pointing into itself, then far past the end. */
    RESET();
    b[512 + 4 + 2 + 5] = 1;
    b[512 + 4 + 2 + 5 + 1] = 0;
    expect_fail(b, len, TF_E_SYNTAX);
    RESET();
    b[512 + 4 + 2 + 5] = 0xff;
    b[512 + 4 + 2 + 5 + 1] = 0x7f;
    b[512 + 2] = 200; /* and a block count that lets the chain go there */
    expect_fail(b, len, TF_E_TRUNCATED);
    /* LABELS announcing 255 x 255 characters. */
    RESET();
    size_t q = param_data(b, "LABELS");
    b[q + 2] = 255;
    b[q + 3] = 255;
    expect_fail(b, len, TF_E_COUNT);
    /* An unknown parameter type on a parameter the reader needs. */
    RESET();
    b[param_data(b, "USED")] = 3;
    expect_fail(b, len, TF_E_SYNTAX);
    /* Absurd counts: 65535 points, a data start past the end, 0 points, 4 billion frames. */
    RESET();
    q = param_data(b, "USED");
    b[q + 2] = b[q + 3] = 0xff;
    expect_fail(b, len, TF_E_TRUNCATED);
    RESET();
    q = param_data(b, "DATA_START");
    b[q + 2] = b[q + 3] = 0xff;
    expect_fail(b, len, TF_E_TRUNCATED);
    RESET();
    q = param_data(b, "USED");
    b[q + 2] = b[q + 3] = 0;
    expect_fail(b, len, TF_E_UNSUPPORTED);
    RESET();
    b[8] = b[9] = 0xff; /* last frame 65535: POINT:FRAMES decides */
    q = param_data(b, "FRAMES");
    b[q + 2] = b[q + 3] = 0xff;
    expect_fail(b, len, TF_E_TRUNCATED);
    RESET();
    b[6] = 10; /* first frame after the last, and no other count that fits */
    b[7] = 0;
    b[8] = 2;
    b[9] = 0;
    q = param_data(b, "FRAMES");
    b[q + 2] = b[q + 3] = 0xff;
    expect_fail(b, len, TF_E_TRUNCATED);
    RESET();
    q = param_data(b, "RATE");
    memcpy(b + q + 2, (uint8_t[4]){0, 0, 0xc0, 0x7f}, 4); /* NaN rate ... */
    memset(b + 20, 0, 4);                                 /* ... and none in the header */
    expect_fail(b, len, TF_E_RANGE);
#undef RESET
    free(b);
    free(orig);
}

/* Header saturated, TRIAL announcing 2^32 - 1 frames or a float POINT:FRAMES of 1e9. */
static void test_absurd_frame_counts(void **state) {
    (void)state;
    syn s = {.proc = 84, .is_float = true, .scale = 1, .points = 2, .rate = 50, .frames = 30,
             .h_first = 1, .h_last = 65535, .trial = true, .t_start = 0, .t_end = 0xffffffffu};
    size_t len;
    uint8_t *buf = syn_build(&s, &len);
    expect_fail(buf, len, TF_E_RANGE);
    free(buf);
    s.t_start = 1;
    buf = syn_build(&s, &len);
    expect_fail(buf, len, TF_E_TRUNCATED);
    free(buf);
    s.trial = false;
    s.frames_type = 4;
    s.frames_value = 1000000000;
    buf = syn_build(&s, &len);
    expect_fail(buf, len, TF_E_TRUNCATED);
    free(buf);
    s.frames_type = 2;
    s.frames_value = 40000;
    s.h_last = 20000;
    buf = syn_build(&s, &len); /* header says 20000 frames, there are 30 */
    expect_fail(buf, len, TF_E_TRUNCATED);
    free(buf);
}

/* Byte flips anywhere in the header and parameters: an error or a take, never a crash
 * (the sanitizer build checks the reads). */
static void test_random_corruption(void **state) {
    (void)state;
    size_t len;
    uint8_t *orig = load_testdata("evart.c3d", &len);
    size_t head = 512 * 9 + 600; /* header, parameters and the first frames */
    uint8_t *b = malloc(len);
    assert_non_null(b);
    uint32_t x = 12345;
    int ok = 0, bad = 0;
    for (int round = 0; round < 400; round++) {
        memcpy(b, orig, len);
        for (int k = 0; k < 1 + round % 4; k++) {
            x = x * 1103515245u + 12345u;
            b[(x >> 8) % head] = (uint8_t)(x >> 24);
        }
        tf_take t;
        tf_parse_err err = {0};
        int r = tf_c3d_read(&t, b, len, "flip", &err);
        if (r == 0) {
            ok++;
            for (uint32_t f = 0; f < t.n_frames; f++)
                for (uint32_t m = 0; m < t.n_markers; m++) {
                    const float *p = tf_take_at(&t, f, m);
                    assert_true(tf_take_missing(&t, f, m) ||
                                (isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2])));
                }
            tf_take_done(&t);
        } else {
            bad++;
            assert_error_report(r, &err, len);
        }
    }
    assert_true(ok > 0 && bad > 0);
    free(b);
    free(orig);
}

/* ---- the shared data set ---- */

static void test_shared_data(void **state) {
    (void)state;
    const char *dir = getenv("TF_SHARED_DATA");
    DIR *top = dir ? opendir(dir) : NULL;
    if (!top) {
        print_message("TF_SHARED_DATA (%s) absent: skipped\n", dir ? dir : "unset");
        skip();
        return;
    }
    int read = 0;
    struct dirent *d;
    while ((d = readdir(top)) != NULL) {
        if (d->d_name[0] == '.')
            continue;
        char sub[4096];
        snprintf(sub, sizeof(sub), "%s/%s", dir, d->d_name);
        DIR *in = opendir(sub);
        if (!in)
            continue;
        struct dirent *f;
        while ((f = readdir(in)) != NULL) {
            size_t n = strlen(f->d_name);
            if (n < 4 || strcmp(f->d_name + n - 4, ".c3d") != 0)
                continue;
            char rel[1024], path[8192];
            snprintf(rel, sizeof(rel), "%s/%s", d->d_name, f->d_name);
            snprintf(path, sizeof(path), "%s/%s", dir, rel);
            size_t len;
            uint8_t *buf = load_path(path, &len);
            assert_non_null(buf);
            tf_take t;
            read_ok(&t, buf, len, f->d_name);
            const expect *e = NULL;
            for (size_t i = 0; i < sizeof(shared_files) / sizeof(shared_files[0]); i++)
                if (strcmp(shared_files[i].file, rel) == 0)
                    e = &shared_files[i];
            if (e)
                check_expect(e, &t);
            else
                print_message("%s: not in the README table; read only\n", rel);
            tf_take_done(&t);
            roundtrip(buf, len, f->d_name);
            free(buf);
            read++;
        }
        closedir(in);
    }
    closedir(top);
    assert_true(read >= 1);
}

/* mocap36.c3d's POINT:LABELS has a description length byte that overruns its entry; the
 * labels must still read. */
static void test_mocap36_labels(void **state) {
    (void)state;
    size_t len;
    uint8_t *buf = load_shared("btkdata/mocap36.c3d", &len);
    if (!buf) {
        skip();
        return;
    }
    tf_take t;
    read_ok(&t, buf, len, "mocap36");
    assert_string_equal(t.names[0], "Skeleton_Hip2");
    assert_int_equal(t.n_markers, 36);
    tf_take_done(&t);
    free(buf);
}

/* ---- TRC and C3D of the same trial ---- */

/* Res16bits.trc and Res16bits.c3d come from one Cortex 2.4 trial. The C3D labels are cut
 * to 4 characters, so markers are matched by position. The TRC prints 5 decimals of the
 * same float32 values (at most 5e-6 off). Where a float's spacing exceeds 1e-5 the nearest
 * float to the decimal is the C3D value itself; below, the two differ by at most 5e-6 plus
 * half a spacing. So 1e-5 mm bounds them (7.6e-6 measured). */
static void test_trc_matches_c3d(void **state) {
    (void)state;
    size_t lc, lt;
    uint8_t *c = load_testdata("Res16bits.c3d", &lc);
    uint8_t *r = load_testdata("Res16bits.trc", &lt);
    tf_take a, b;
    read_ok(&a, c, lc, "Res16bits");
    tf_parse_err err = {0};
    int rc = tf_trc_read(&b, r, lt, "Res16bits", &err);
    if (rc != 0)
        fail_msg("tf_trc_read = %d at line %ld: %s", rc, err.line, err.msg);
    assert_int_equal(a.n_frames, b.n_frames);
    assert_int_equal(a.n_markers, b.n_markers);
    assert_true(fabs(a.rate_hz - b.rate_hz) < 1e-9);
    double worst = 0;
    for (uint32_t f = 0; f < a.n_frames; f++)
        for (uint32_t m = 0; m < a.n_markers; m++) {
            assert_int_equal(tf_take_missing(&a, f, m), tf_take_missing(&b, f, m));
            if (tf_take_missing(&a, f, m))
                continue;
            for (int k = 0; k < 3; k++) {
                double d = fabs((double)tf_take_at(&a, f, m)[k] - (double)tf_take_at(&b, f, m)[k]);
                if (d > worst)
                    worst = d;
            }
        }
    print_message("Res16bits TRC vs C3D: largest difference %.3g mm\n", worst);
    assert_true(worst <= 1e-5);
    tf_take_done(&a);
    tf_take_done(&b);
    free(c);
    free(r);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_testdata_figures),
        cmocka_unit_test(test_spot_values),
        cmocka_unit_test(test_roundtrip_real_files),
        cmocka_unit_test(test_writer_labels_by_bodies),
        cmocka_unit_test(test_writer_layout),
        cmocka_unit_test(test_writer_labels2),
        cmocka_unit_test(test_long_frames_roundtrip),
        cmocka_unit_test(test_synthetic_processors),
        cmocka_unit_test(test_long_frame_counts_variants),
        cmocka_unit_test(test_missing_conventions),
        cmocka_unit_test(test_truncated),
        cmocka_unit_test(test_corrupted),
        cmocka_unit_test(test_absurd_frame_counts),
        cmocka_unit_test(test_random_corruption),
        cmocka_unit_test(test_shared_data),
        cmocka_unit_test(test_mocap36_labels),
        cmocka_unit_test(test_trc_matches_c3d),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
