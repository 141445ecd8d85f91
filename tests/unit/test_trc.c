/* Unit tests of the TRC reader and writer: real files, round trips, errors. */
#include <dirent.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>

#include "tf_testfiles.h"
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <sys/stat.h>

#include "tf_error.h"
#include "tf_take.h"

/* ---- helpers ---- */

static void load_testdata(const char *name, blob *ret) {
    if (!load("TF_TESTDATA", name, ret)) {
        print_message("%s not found under $TF_TESTDATA\n", name);
        fail();
    }
}

/* A text as an exactly sized heap block without a terminating NUL. */
static blob text(const char *s) {
    blob b = {malloc(strlen(s) ? strlen(s) : 1), strlen(s)};
    assert_non_null(b.data);
    memcpy(b.data, s, b.len);
    return b;
}

static int read_blob(const blob *b, tf_take *t, tf_parse_err *err) {
    tf_take_init(t);
    return tf_trc_read(t, b->data, b->len, "stem", err);
}

static void read_ok(const blob *b, tf_take *t) {
    tf_parse_err err;
    int r = read_blob(b, t, &err);
    if (r != 0)
        print_message("read failed: %d %s\n", r, err.msg);
    assert_int_equal(r, 0);
}

static bool same_bits(float a, float b) {
    if (isnan(a) || isnan(b))
        return isnan(a) && isnan(b);
    return memcmp(&a, &b, sizeof(a)) == 0;
}

/* Same shape, same values bit for bit, NaN where the other has NaN. */
static void assert_same_values(const tf_take *a, const tf_take *b) {
    assert_int_equal(a->n_frames, b->n_frames);
    assert_int_equal(a->n_markers, b->n_markers);
    size_t n = (size_t)a->n_frames * a->n_markers * 3;
    for (size_t i = 0; i < n; i++)
        if (!same_bits(a->xyz[i], b->xyz[i])) {
            print_message("value %zu differs: %a vs %a\n", i, (double)a->xyz[i],
                          (double)b->xyz[i]);
            fail();
        }
}

static void assert_same_take(const tf_take *a, const tf_take *b) {
    assert_same_values(a, b);
    assert_true(a->rate_hz == b->rate_hz);
    assert_int_equal(a->first_frame, b->first_frame);
    assert_string_equal(a->units, b->units);
    for (uint32_t m = 0; m < a->n_markers; m++)
        assert_string_equal(a->names[m], b->names[m]);
    assert_int_equal(a->n_bodies, b->n_bodies);
    for (uint32_t i = 0; i < a->n_bodies; i++) {
        assert_string_equal(a->bodies[i].name, b->bodies[i].name);
        assert_int_equal(a->bodies[i].first, b->bodies[i].first);
        assert_int_equal(a->bodies[i].count, b->bodies[i].count);
    }
}

static void write_ok(const tf_take *t, tf_buf *out) {
    tf_buf_init(out);
    assert_int_equal(tf_trc_write(t, "out.trc", out), 0);
}

static float f32(const char *s) { return strtof(s, NULL); }

static void assert_xyz(const tf_take *t, uint32_t frame, const char *name, const char *x,
                       const char *y, const char *z) {
    long m = tf_take_find(t, name);
    assert_true(m >= 0);
    const float *p = tf_take_at(t, frame, (uint32_t)m);
    assert_true(same_bits(p[0], f32(x)));
    assert_true(same_bits(p[1], f32(y)));
    assert_true(same_bits(p[2], f32(z)));
}

/* A string copy of the written file's line `no` (1-based) without its line break. */
static char *line_of(const tf_buf *b, int no) {
    const char *p = (const char *)b->data, *end = p + b->len;
    for (int i = 1; i < no; i++) {
        const char *nl = memchr(p, '\n', (size_t)(end - p));
        assert_non_null(nl);
        p = nl + 1;
    }
    const char *nl = memchr(p, '\n', (size_t)(end - p));
    const char *e = nl ? nl : end;
    if (e > p && e[-1] == '\r')
        e--;
    char *s = malloc((size_t)(e - p) + 1);
    assert_non_null(s);
    memcpy(s, p, (size_t)(e - p));
    s[e - p] = '\0';
    return s;
}

/* The field (0-based) of a tab-separated line, as a new string. */
static char *field_of(const char *line, int idx) {
    const char *p = line;
    for (int i = 0; i < idx; i++) {
        p = strchr(p, '\t');
        assert_non_null(p);
        p++;
    }
    size_t n = strcspn(p, "\t");
    char *s = malloc(n + 1);
    assert_non_null(s);
    memcpy(s, p, n);
    s[n] = '\0';
    return s;
}

static void gap_sums(const tf_take *t, uint32_t *n, uint32_t *samples, uint32_t *longest) {
    *n = *samples = *longest = 0;
    for (uint32_t m = 0; m < t->n_markers; m++) {
        tf_gap_stats s;
        tf_take_gap_stats(t, m, &s);
        *n += s.gaps;
        *samples += s.gap_samples;
        if (s.longest > *longest)
            *longest = s.longest;
    }
}

/* ---- real files ---- */

typedef struct expect {
    const char *name;
    double rate;
    uint32_t frames, markers;
    int32_t first_frame;
    uint32_t gaps, gap_samples, longest;
} expect;

/* Figures from ../shared/data/README.md (tests/data/README.md repeats them). */
static const expect real_files[] = {
    {"Gait.trc", 100, 487, 66, 1, 70, 246, 28},
    {"Res16bits.trc", 100, 100, 44, 1, 3, 5, 3},
    {"walk_free_01.trc", 60, 73, 41, 185, 0, 0, 0},
    {"walk_free_02.trc", 60, 75, 41, 258, 0, 0, 0},
    {"walk_free_03.trc", 60, 73, 41, 333, 0, 0, 0},
    {"dataWithBlanksForMissingMarkers.trc", 250, 464, 40, 1, 0, 0, 0},
};

static void check_expect(const expect *x, const tf_take *t) {
    assert_true(t->rate_hz == x->rate);
    assert_int_equal(t->n_frames, x->frames);
    assert_int_equal(t->n_markers, x->markers);
    assert_int_equal(t->first_frame, x->first_frame);
    assert_string_equal(t->units, "mm");
    uint32_t n, s, l;
    gap_sums(t, &n, &s, &l);
    assert_int_equal(n, x->gaps);
    assert_int_equal(s, x->gap_samples);
    assert_int_equal(l, x->longest);
}

static void test_real_files_figures(void **state) {
    (void)state;
    for (size_t i = 0; i < sizeof(real_files) / sizeof(real_files[0]); i++) {
        blob b;
        load_testdata(real_files[i].name, &b);
        tf_take t;
        read_ok(&b, &t);
        check_expect(&real_files[i], &t);
        assert_int_equal(t.n_bodies, 1);
        assert_string_equal(t.bodies[0].name, "stem");
        tf_take_done(&t);
        free(b.data);
    }
}

static void test_values_match_file_text(void **state) {
    (void)state;
    blob b;
    tf_take t;

    load_testdata("Res16bits.trc", &b);
    read_ok(&b, &t);
    assert_xyz(&t, 0, "R.TETE", "221.49382", "-284.70554", "1509.52161");
    /* Line 12 (row 5) leaves L.MAINInt blank. */
    assert_true(tf_take_missing(&t, 5, (uint32_t)tf_take_find(&t, "L.MAINInt")));
    assert_false(tf_take_missing(&t, 4, (uint32_t)tf_take_find(&t, "L.MAINInt")));
    tf_take_done(&t);
    free(b.data);

    load_testdata("walk_free_01.trc", &b);
    read_ok(&b, &t);
    assert_xyz(&t, 0, "R.ASIS", "596.881230", "1044.682860", "118.560020");
    assert_xyz(&t, 0, "Top.Head", "600.791020", "1773.287600", "25.536920");
    tf_take_done(&t);
    free(b.data);

    /* Gait.trc: 33 names, NumMarkers 66; the rest are unnamed. Line 446 (frame 440) has
     * the first visible sample of the 34th marker; line 200 (frame 194) V.Sacral. */
    load_testdata("Gait.trc", &b);
    read_ok(&b, &t);
    assert_string_equal(t.names[0], "R.Shoulder");
    assert_string_equal(t.names[33], "Unnamed_34");
    assert_string_equal(t.names[65], "Unnamed_66");
    assert_xyz(&t, 439, "Unnamed_34", "-2160.40894", "130.37848", "1401.62415");
    assert_true(tf_take_missing(&t, 438, 33));
    assert_xyz(&t, 193, "V.Sacral", "1484.33752", "-23.53828", "935.48865");
    assert_xyz(&t, 193, "R.Ankle", "1202.50830", "107.37530", "81.48270");
    for (uint32_t m = 0; m < t.n_markers; m++)
        assert_true(tf_take_missing(&t, 0, m));
    tf_take_done(&t);
    free(b.data);

    /* The last line has no line break and its rows end in a space after the last tab. */
    load_testdata("dataWithBlanksForMissingMarkers.trc", &b);
    read_ok(&b, &t);
    assert_xyz(&t, 463, "LTH3", "1552.76050", "411.56931", "636.57843");
    assert_xyz(&t, 463, "RKJC", "1770.61169", "599.12988", "500.95572");
    assert_true(tf_take_missing(&t, 0, 0));
    tf_take_done(&t);
    free(b.data);
}

/* Every field of the file, split naively and converted by strtof, equals what the reader
 * stored (the fast number parser agrees with the C library), and blanks are missing. */
static void check_against_strtof(const char *name) {
    blob b;
    load_testdata(name, &b);
    tf_take t;
    read_ok(&b, &t);
    char *s = malloc(b.len + 1);
    assert_non_null(s);
    memcpy(s, b.data, b.len);
    s[b.len] = '\0';
    char *save = NULL;
    int no = 0;
    uint32_t row = 0;
    long checked = 0;
    for (char *line = strtok_r(s, "\n", &save); line; line = strtok_r(NULL, "\n", &save)) {
        if (++no <= 5 || strspn(line, " \t\r") == strlen(line))
            continue;
        line[strcspn(line, "\r")] = '\0';
        char *p = line;
        for (int field = 0;; field++) {
            char *tab = strchr(p, '\t');
            if (tab)
                *tab = '\0';
            uint32_t m = (uint32_t)(field - 2) / 3;
            if (field >= 2 && m < t.n_markers) {
                float got = tf_take_at(&t, row, m)[(field - 2) % 3];
                if (p[strspn(p, " ")] == '\0') {
                    assert_true(isnan(got));
                } else if (!tf_take_missing(&t, row, m)) {
                    assert_true(same_bits(got, strtof(p, NULL)));
                    checked++;
                }
            }
            if (!tab)
                break;
            p = tab + 1;
        }
        row++;
    }
    assert_int_equal(row, t.n_frames);
    assert_true(checked > 1000);
    free(s);
    tf_take_done(&t);
    free(b.data);
}

static void test_every_value_equals_strtof(void **state) {
    (void)state;
    check_against_strtof("Res16bits.trc");
    check_against_strtof("walk_free_01.trc");
    check_against_strtof("dataWithBlanksForMissingMarkers.trc");
}

static void test_round_trip_real_files(void **state) {
    (void)state;
    for (size_t i = 0; i < sizeof(real_files) / sizeof(real_files[0]); i++) {
        blob b;
        load_testdata(real_files[i].name, &b);
        tf_take t, u;
        read_ok(&b, &t);
        tf_buf out;
        write_ok(&t, &out);
        blob w = {out.data, out.len};
        read_ok(&w, &u);
        assert_same_take(&t, &u);
        check_expect(&real_files[i], &u);
        /* Writing what was read back gives the same bytes. */
        tf_buf again;
        write_ok(&u, &again);
        assert_int_equal(again.len, out.len);
        assert_memory_equal(again.data, out.data, out.len);
        tf_buf_done(&again);
        tf_buf_done(&out);
        tf_take_done(&u);
        tf_take_done(&t);
        free(b.data);
    }
}

/* The same file with LF and with CRLF line ends reads the same. */
static blob convert_eol(const blob *b, bool to_crlf) {
    blob r = {malloc(b->len * 2 + 1), 0};
    assert_non_null(r.data);
    for (size_t i = 0; i < b->len; i++) {
        if (b->data[i] == '\r')
            continue;
        if (b->data[i] == '\n' && to_crlf)
            r.data[r.len++] = '\r';
        r.data[r.len++] = b->data[i];
    }
    return r;
}

static void test_crlf_and_lf_read_the_same(void **state) {
    (void)state;
    static const char *const files[] = {"walk_free_01.trc", "Gait.trc",
                                        "dataWithBlanksForMissingMarkers.trc"};
    for (size_t i = 0; i < 3; i++) {
        blob b;
        load_testdata(files[i], &b);
        blob crlf = convert_eol(&b, true), lf = convert_eol(&b, false);
        assert_true(crlf.len != lf.len);
        tf_take t, a, c;
        read_ok(&b, &t);
        read_ok(&crlf, &c);
        read_ok(&lf, &a);
        assert_same_take(&t, &c);
        assert_same_take(&t, &a);
        tf_take_done(&t);
        tf_take_done(&c);
        tf_take_done(&a);
        free(crlf.data);
        free(lf.data);
        free(b.data);
    }
}

/* Every .trc under $TF_SHARED_DATA reads; the ones the README lists match its figures. */
static const expect shared_only[] = {
    {"Anto.trc", 100, 128, 34, 1, 0, 0, 0},
    {"SprintMotion.trc", 250, 788, 59, 1, 0, 0, 0},
};

static int read_tree(const char *dir, int depth) {
    DIR *d = opendir(dir);
    if (!d || depth > 3) {
        if (d)
            closedir(d);
        return 0;
    }
    int count = 0;
    struct dirent *e;
    while ((e = readdir(d)) != NULL) {
        if (e->d_name[0] == '.')
            continue;
        char path[4096];
        snprintf(path, sizeof(path), "%s/%s", dir, e->d_name);
        struct stat st;
        if (stat(path, &st) != 0)
            continue;
        if (S_ISDIR(st.st_mode)) {
            count += read_tree(path, depth + 1);
            continue;
        }
        size_t n = strlen(e->d_name);
        if (n < 4 || strcasecmp(e->d_name + n - 4, ".trc") != 0)
            continue;
        blob b;
        assert_true(load_path(path, &b));
        tf_take t;
        tf_parse_err err;
        int r = read_blob(&b, &t, &err);
        if (r != 0)
            print_message("%s: %s\n", path, err.msg);
        assert_int_equal(r, 0);
        assert_true(t.n_frames > 0 && t.n_markers > 0);
        for (size_t i = 0; i < sizeof(shared_only) / sizeof(shared_only[0]); i++)
            if (strcmp(e->d_name, shared_only[i].name) == 0)
                check_expect(&shared_only[i], &t);
        for (size_t i = 0; i < sizeof(real_files) / sizeof(real_files[0]); i++)
            if (strcmp(e->d_name, real_files[i].name) == 0)
                check_expect(&real_files[i], &t);
        tf_take_done(&t);
        free(b.data);
        count++;
    }
    closedir(d);
    return count;
}

static void test_every_shared_trc_reads(void **state) {
    (void)state;
    const char *dir = getenv("TF_SHARED_DATA");
    struct stat st;
    if (!dir || stat(dir, &st) != 0) {
        print_message("TF_SHARED_DATA absent; skipping\n");
        skip();
    }
    assert_true(read_tree(dir, 0) >= 8);
}

/* ---- synthetic files ---- */

#define HDR(file, rate, frames, markers, units)                                              \
    "PathFileType\t4\t(X/Y/Z)\t" file "\r\n"                                               \
    "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\t" \
    "OrigNumFrames\r\n" rate "\t" rate "\t" frames "\t" markers "\t" units "\t" rate          \
    "\t1\t" frames "\r\n"

static const char two_markers[] =
    HDR("two.trc", "120.00", "4", "2", "m")
    "Frame#\tTime\tA\t\t\tB\t\t\t\r\n"
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\t\r\n"
    "\r\n"
    "7\t0.000\t1.0\t2.0\t3.0\tNaN\tnan\t-NAN\t\r\n"
    "8\t0.008\t1.5\tnan\t3.5\t4\t5\t6\t\r\n"
    "9\t0.017\t\t2.5\t3.5\t-4e-1\t+5E+0\t6.25\t\r\n"
    "10\t0.025\t1\t2\t3\r\n";

static void test_nan_text_blanks_and_units(void **state) {
    (void)state;
    blob b = text(two_markers);
    tf_take t;
    read_ok(&b, &t);
    assert_string_equal(t.units, "m");
    assert_true(t.rate_hz == 120.0);
    assert_int_equal(t.n_frames, 4);
    assert_int_equal(t.first_frame, 7);
    assert_false(tf_take_missing(&t, 0, 0));
    assert_true(tf_take_missing(&t, 0, 1)); /* NaN nan -NAN */
    assert_true(tf_take_missing(&t, 1, 0)); /* one nan makes the whole marker missing */
    assert_false(tf_take_missing(&t, 1, 1));
    assert_true(tf_take_missing(&t, 2, 0)); /* one blank field */
    assert_false(tf_take_missing(&t, 3, 0));
    assert_true(tf_take_missing(&t, 3, 1)); /* the row ends before B */
    const float *p = tf_take_at(&t, 2, 1);
    assert_true(p[0] == -0.4f && p[1] == 5.0f && p[2] == 6.25f);
    for (int c = 0; c < 3; c++) {
        assert_true(isnan(tf_take_at(&t, 1, 0)[c]));
        assert_true(isnan(tf_take_at(&t, 2, 0)[c]));
    }
    tf_take_done(&t);
    free(b.data);
}

static void test_space_separated_file(void **state) {
    (void)state;
    blob b = text("PathFileType 4 (X/Y/Z) spaces.trc\n"
                  "DataRate CameraRate NumFrames NumMarkers Units\n"
                  "  50.0   50.0   2   2   mm\n"
                  "Frame# Time A B\n"
                  "X1 Y1 Z1 X2 Y2 Z2\n"
                  "\n"
                  "1  0.00  1.25 2.5 3.75   4 5 6\n"
                  "  2 0.02 -1 -2 -3 NaN 0 0  \n");
    tf_take t;
    read_ok(&b, &t);
    assert_int_equal(t.n_markers, 2);
    assert_int_equal(t.n_frames, 2);
    assert_string_equal(t.names[1], "B");
    assert_true(tf_take_at(&t, 0, 0)[2] == 3.75f);
    assert_true(tf_take_at(&t, 0, 1)[0] == 4.0f);
    assert_true(tf_take_at(&t, 1, 0)[1] == -2.0f);
    assert_true(tf_take_missing(&t, 1, 1));
    tf_take_done(&t);
    free(b.data);
}

/* EVaRT style: NumMarkers counts unnamed markers too; rows may stop early or run past
 * NumMarkers with unidentified points, which are dropped. */
static void test_unnamed_columns_and_short_rows(void **state) {
    (void)state;
    blob b = text(HDR("evart.trc", "100.00", "900", "3", "mm")
                  "Frame#\tTime\tHead\t\t\t\r\n"
                  "\t\tX1\tY1\tZ1\t\r\n"
                  "\r\n"
                  "1\t0.000\t1\t2\t3\t\r\n"
                  "2\t0.010\t\t\t\t4\t5\t6\t\t\t\t7\t8\t9\t10\t11\t12\t\r\n"
                  "3\t0.020\t1\t2\t3\t\t\t\t4\t5\t6\t\r\n");
    tf_take t;
    read_ok(&b, &t);
    assert_int_equal(t.n_frames, 3); /* the rows, not NumFrames 900 */
    assert_int_equal(t.n_markers, 3);
    assert_string_equal(t.names[0], "Head");
    assert_string_equal(t.names[1], "Unnamed_2");
    assert_string_equal(t.names[2], "Unnamed_3");
    assert_true(tf_take_missing(&t, 0, 1) && tf_take_missing(&t, 0, 2));
    assert_true(tf_take_missing(&t, 1, 0));
    assert_true(tf_take_at(&t, 1, 1)[2] == 6.0f);
    assert_true(tf_take_missing(&t, 1, 2));
    assert_true(tf_take_missing(&t, 2, 1));
    assert_true(tf_take_at(&t, 2, 2)[0] == 4.0f);
    tf_take_done(&t);
    free(b.data);
}

static void test_bodies_from_prefixes_round_trip(void **state) {
    (void)state;
    blob b = text(HDR("two.trc", "60", "2", "3", "mm")
                  "Frame#\tTime\tNurse:HEAD\t\t\tPatient:HEAD\t\t\tNurse:RSHO\t\t\t\r\n"
                  "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\tX3\tY3\tZ3\t\r\n"
                  "\r\n"
                  "1\t0\t1\t1\t1\t2\t2\t2\t3\t3\t3\t\r\n"
                  "2\t0.0167\t11\t11\t11\t\t\t\t13\t13\t13\t\r\n");
    tf_take t, u;
    read_ok(&b, &t);
    assert_int_equal(t.n_bodies, 2);
    assert_string_equal(t.bodies[0].name, "Nurse");
    assert_int_equal(t.bodies[0].count, 2);
    assert_int_equal(tf_take_find(&t, "Nurse:RSHO"), 1);
    assert_true(tf_take_at(&t, 1, 1)[0] == 13.0f);
    assert_true(tf_take_missing(&t, 1, 2));
    tf_buf out;
    write_ok(&t, &out);
    char *l4 = line_of(&out, 4);
    assert_string_equal(l4, "Frame#\tTime\tNurse:HEAD\t\t\tNurse:RSHO\t\t\tPatient:HEAD\t\t\t");
    free(l4);
    blob w = {out.data, out.len};
    read_ok(&w, &u);
    assert_same_take(&t, &u);
    tf_take_done(&u);
    tf_buf_done(&out);
    tf_take_done(&t);
    free(b.data);
}

/* ---- writer ---- */

static void make_take(tf_take *t, uint32_t frames, uint32_t markers) {
    tf_take_init(t);
    assert_int_equal(tf_take_alloc(t, frames, markers), 0);
    t->rate_hz = 100;
    t->first_frame = 1;
    memcpy(t->units, "mm", 3);
    for (uint32_t m = 0; m < markers; m++) {
        char name[32];
        snprintf(name, sizeof(name), "M%u", m + 1);
        t->names[m] = strdup(name);
        assert_non_null(t->names[m]);
    }
    assert_int_equal(tf_take_group_bodies(t, "stem"), 0);
}

static uint64_t rng_state = 0x9e3779b97f4a7c15ull;
static uint32_t rng(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

static void test_round_trip_any_float(void **state) {
    (void)state;
    static const float special[] = {0.0f,     -0.0f,         1.0f,        -1.0f,
                                    0.1f,     1e-3f,         1509.52161f, 123456789.0f,
                                    3.4028235e38f, -3.4028235e38f, 1.17549435e-38f, 1.4e-45f,
                                    -1.4e-45f, 8388607.5f,   16777216.0f, 0.3f};
    const uint32_t frames = 700, markers = 10;
    tf_take t, u;
    make_take(&t, frames, markers);
    size_t n = (size_t)frames * markers * 3;
    for (size_t i = 0; i < n; i++) {
        float v;
        if (i < sizeof(special) / sizeof(special[0])) {
            v = special[i];
        } else {
            do {
                uint32_t bits = rng();
                memcpy(&v, &bits, sizeof(v));
            } while (!isfinite(v));
        }
        t.xyz[i] = v;
    }
    /* Some missing markers, one of them with only a single NaN coordinate. */
    tf_take_at(&t, 3, 2)[0] = tf_take_at(&t, 3, 2)[1] = tf_take_at(&t, 3, 2)[2] = NAN;
    tf_take_at(&t, 4, 9)[1] = NAN;
    tf_buf out;
    write_ok(&t, &out);
    blob w = {out.data, out.len};
    read_ok(&w, &u);
    tf_take_at(&t, 4, 9)[0] = tf_take_at(&t, 4, 9)[2] = NAN; /* the reader's rule */
    assert_same_take(&t, &u);
    tf_take_done(&u);
    tf_buf_done(&out);
    tf_take_done(&t);
}

/* Values come out in fixed notation with the fewest decimals that read back: one decimal
 * fewer (correctly rounded by printf) would not. */
static void test_writer_fewest_decimals(void **state) {
    (void)state;
    static const float v[] = {1.5f, 100.0f, 0.1f, -0.0f, 0.0f, 0.001f, 123456789.0f, -2.25f};
    static const char *const want[] = {"1.5", "100", "0.1", "-0", "0", "0.001", "123456792",
                                       "-2.25"};
    const uint32_t markers = 300;
    tf_take t;
    make_take(&t, 1, markers);
    for (uint32_t i = 0; i < markers * 3; i++) {
        if (i < 8) {
            t.xyz[i] = v[i];
            continue;
        }
        /* Mocap-like magnitudes: up to +-5000 mm with a few decimals, and random floats. */
        if (i % 2)
            t.xyz[i] = (float)((double)(rng() % 10000000) / 1000.0 - 5000.0);
        else
            do {
                uint32_t bits = rng();
                memcpy(&t.xyz[i], &bits, sizeof(float));
            } while (!isfinite(t.xyz[i]));
    }
    tf_buf out;
    write_ok(&t, &out);
    char *row = line_of(&out, 7);
    for (uint32_t i = 0; i < markers * 3; i++) {
        char *f = field_of(row, 2 + (int)i);
        if (i < 8)
            assert_string_equal(f, want[i]);
        assert_null(strchr(f, 'e'));
        float back = strtof(f, NULL);
        assert_true(same_bits(back, t.xyz[i]));
        /* At most 9 significant digits: leading zeros (and an integer's trailing zeros)
         * do not count. */
        const char *d = f + (f[0] == '-');
        while (*d == '0' || *d == '.')
            d++;
        size_t sig = 0, zeros = 0;
        for (; *d; d++)
            if (*d != '.') {
                zeros = *d == '0' && !strchr(f, '.') ? zeros + 1 : 0;
                sig++;
            }
        assert_true(sig - zeros <= 9);
        const char *dot = strchr(f, '.');
        if (dot) {
            int p = (int)strlen(dot + 1);
            assert_true(p > 0 && f[strlen(f) - 1] != '0');
            char fewer[160];
            snprintf(fewer, sizeof(fewer), "%.*f", p - 1, (double)t.xyz[i]);
            assert_false(same_bits(strtof(fewer, NULL), t.xyz[i]));
        }
        free(f);
    }
    free(row);
    tf_buf_done(&out);
    tf_take_done(&t);
}

static void test_writer_header_and_missing_fields(void **state) {
    (void)state;
    tf_take t;
    make_take(&t, 3, 2);
    t.rate_hz = 250;
    t.first_frame = 0;
    memcpy(t.units, "m", 2);
    for (size_t i = 0; i < 18; i++)
        t.xyz[i] = (float)i;
    float *p = tf_take_at(&t, 1, 0);
    p[0] = p[1] = p[2] = NAN;
    tf_buf out;
    tf_buf_init(&out);
    assert_int_equal(tf_trc_write(&t, "walk.trc", &out), 0);
    static const char *const want[] = {
        "PathFileType\t4\t(X/Y/Z)\twalk.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\t"
        "OrigNumFrames",
        "250.00\t250.00\t3\t2\tm\t250.00\t0\t3",
        "Frame#\tTime\tM1\t\t\tM2\t\t\t",
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\t",
        "",
        "0\t0.000\t0\t1\t2\t3\t4\t5\t",
        "1\t0.004\t\t\t\t9\t10\t11\t",
        "2\t0.008\t12\t13\t14\t15\t16\t17\t",
    };
    for (int i = 0; i < 9; i++) {
        char *l = line_of(&out, i + 1);
        assert_string_equal(l, want[i]);
        free(l);
    }
    /* Frame numbers start at first_frame as the take has it, 0 included. */
    tf_take u;
    blob w = {out.data, out.len};
    read_ok(&w, &u);
    assert_int_equal(u.first_frame, 0);
    assert_same_values(&t, &u);
    tf_take_done(&u);

    /* Infinity cannot be written; the buffer is left as it was. */
    tf_buf_done(&out);
    tf_buf_init(&out);
    assert_int_equal(tf_buf_append(&out, "keep", 4), 0);
    tf_take_at(&t, 2, 1)[1] = INFINITY;
    assert_int_equal(tf_trc_write(&t, "walk.trc", &out), TF_E_RANGE);
    assert_int_equal(out.len, 4);
    t.rate_hz = 0;
    assert_int_equal(tf_trc_write(&t, "walk.trc", &out), TF_E_ARG);
    tf_buf_done(&out);
    tf_take_done(&t);
}

/* ---- bad input ---- */

static void expect_error(const char *s, int code, long line, const char *msg_part) {
    blob b = text(s);
    tf_take t;
    memset(&t, 0xA5, sizeof(t));
    tf_take before = t;
    tf_parse_err err;
    int r = tf_trc_read(&t, b.data, b.len, "stem", &err);
    if (r != code || err.line != line || !strstr(err.msg, msg_part))
        print_message("got %d line %ld: %s\n", r, err.line, err.msg);
    assert_int_equal(r, code);
    assert_int_equal(err.code, code);
    assert_int_equal(err.line, line);
    assert_non_null(strstr(err.msg, msg_part));
    assert_memory_equal(&t, &before, sizeof(t)); /* ret untouched on failure */
    free(b.data);
}

#define NAMES4                                                                             \
    "Frame#\tTime\tA\t\t\tB\t\t\tC\t\t\tD\t\t\t\r\n"                                        \
    "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\tX3\tY3\tZ3\tX4\tY4\tZ4\t\r\n"
#define GOOD_HEAD HDR("bad.trc", "100", "3", "4", "mm") NAMES4

static void test_bad_inputs(void **state) {
    (void)state;
    expect_error("", TF_E_TRUNCATED, 1, "empty");
    expect_error("Hello\tworld\n", TF_E_MAGIC, 1, "PathFileType");
    expect_error("PathFileType\t4\t(X/Y/Z)\tx.trc\r\nDataRate\tNumMarkers\r\n", TF_E_TRUNCATED,
                 3, "header values");
    expect_error(HDR("x.trc", "100", "3", "4", "mm") "Frame#\tTime\tA\t\t\t", TF_E_TRUNCATED, 5,
                 "X/Y/Z");
    expect_error(HDR("x.trc", "abc", "3", "4", "mm"), TF_E_SYNTAX, 3, "DataRate");
    expect_error(HDR("x.trc", "100", "3", "4000000000", "mm") NAMES4, TF_E_RANGE, 3,
                 "NumMarkers");
    expect_error(HDR("x.trc", "100", "3", "99999999999999999999", "mm") NAMES4, TF_E_RANGE,
                 3, "NumMarkers");
    expect_error(HDR("x.trc", "100", "3", "4.5", "mm") NAMES4, TF_E_SYNTAX, 3, "NumMarkers");
    expect_error(HDR("x.trc", "100", "3", "4", "millimetres") NAMES4, TF_E_NAME_LONG, 3,
                 "Units");
    expect_error(GOOD_HEAD "\r\n1\t0\t1\t2\t3\t4\t5\t6\t7\t8\t9\tabc\r\n", TF_E_SYNTAX, 7,
                 "field 12 is not a number: 'abc'");
    expect_error(GOOD_HEAD "\r\n1\t0\t1\t2\t3\r\n2\t0\t1\t2\t3,5\r\n", TF_E_SYNTAX, 8,
                 "field 5 is not a number: '3,5'");
    expect_error(GOOD_HEAD "1\t0\t1e39\r\n", TF_E_RANGE, 6, "field 3 is outside the float");
    expect_error(GOOD_HEAD "\r\n1.5\t0\t1\r\n", TF_E_SYNTAX, 7, "field 1 is not a whole frame");
    expect_error(GOOD_HEAD "\r\n\t0\t1\r\n", TF_E_SYNTAX, 7, "field 1 (Frame#) is empty");
    expect_error(GOOD_HEAD "\r\n1\t0\t1\t2\t3\t4\t5\t6\t7\t8\t9\t10\t11\t12\t\r\n"
                           "2\t0\t1\t2\t3\t4\t5\t6\t7\t8\t9\t10\t11\t12\t13\t\r\n",
                 TF_E_TRAILING, 8, "field 15 ('13') lies beyond the 4 markers");
    /* A small file that claims 100000 markers over many rows must not allocate them. */
    {
        size_t rows = 3000, n = 0;
        char *s = malloc(rows * 8 + 1024);
        assert_non_null(s);
        n += (size_t)sprintf(s, HDR("x.trc", "100", "3000", "100000", "mm")
                                "Frame#\tTime\tA\t\t\t\n\t\tX1\tY1\tZ1\n\n");
        for (size_t i = 0; i < rows; i++)
            n += (size_t)sprintf(s + n, "%zu\t0\n", i + 1);
        expect_error(s, TF_E_COUNT, 3, "more than");
        free(s);
    }
}

/* NumFrames is not trusted for sizes: 4 billion frames declared, two rows read. */
static void test_header_frame_count_ignored(void **state) {
    (void)state;
    blob b = text(HDR("x.trc", "100", "4294967295", "1", "mm")
                  "Frame#\tTime\tA\t\t\t\r\n\t\tX1\tY1\tZ1\t\r\n\r\n"
                  "1\t0\t1\t2\t3\r\n2\t0.01\t4\t5\t6\r\n");
    tf_take t;
    read_ok(&b, &t);
    assert_int_equal(t.n_frames, 2);
    tf_take_done(&t);
    free(b.data);
}

/* Prefixes of a real file (in exactly sized blocks) read or fail cleanly, with a line
 * number inside the file on failure; past the header, a prefix that ends at a line end
 * reads, and one cut inside a row is refused as cut off (or as a cut number) on its last
 * line, never read as a row with markers missing. */
static void test_truncated_files_never_crash(void **state) {
    (void)state;
    blob b;
    load_testdata("Res16bits.trc", &b);
    long lines = 0;
    for (size_t i = 0; i < b.len; i++)
        lines += b.data[i] == '\n';
    size_t header = 0;
    for (int nl = 0; header < b.len && nl < 6; header++)
        nl += b.data[header] == '\n';
    for (size_t n = 0; n <= b.len; n += n < 3000 ? 7 : 301) {
        blob c = {malloc(n ? n : 1), n};
        assert_non_null(c.data);
        memcpy(c.data, b.data, n);
        tf_take t;
        tf_parse_err err;
        int r = read_blob(&c, &t, &err);
        long last = 1;
        for (size_t i = 0; i < n; i++)
            last += c.data[i] == '\n';
        bool at_line_end = n > 0 && c.data[n - 1] == '\n';
        if (n > header && r == 0) {
            assert_true(t.n_frames >= 1 && t.n_markers == 44);
            tf_take_done(&t);
        } else if (n > header) {
            assert_false(at_line_end);
            assert_true(r == TF_E_TRUNCATED || r == TF_E_SYNTAX);
            assert_int_equal(err.line, last);
        } else if (r != 0) {
            assert_true(err.line >= 1 && err.line <= lines + 1);
            assert_true(err.msg[0] != '\0');
        } else {
            tf_take_done(&t);
        }
        free(c.data);
    }
    free(b.data);
}

/* Random byte edits of a small real file: whatever reads must write and read back the
 * same (the fuzz target's property, here on a fixed set of inputs). */
static void test_mutations_round_trip(void **state) {
    (void)state;
    blob b;
    load_testdata("walk_free_01.trc", &b);
    size_t cut = 0;
    for (int nl = 0; cut < b.len && nl < 9; cut++)
        nl += b.data[cut] == '\n';
    static const char alphabet[] = "\t\t\t \r\n0123456789.-+eEnNaA:x";
    int ok = 0;
    for (int i = 0; i < 1500; i++) {
        blob c = {malloc(cut), cut};
        assert_non_null(c.data);
        memcpy(c.data, b.data, cut);
        for (int k = 0, edits = 1 + (int)(rng() % 4); k < edits; k++)
            c.data[rng() % cut] = (uint8_t)alphabet[rng() % (sizeof(alphabet) - 1)];
        tf_take t, u;
        tf_parse_err err;
        if (read_blob(&c, &t, &err) == 0) {
            tf_buf out;
            write_ok(&t, &out);
            blob w = {out.data, out.len};
            read_ok(&w, &u);
            assert_same_values(&t, &u);
            tf_take_done(&u);
            tf_buf_done(&out);
            tf_take_done(&t);
            ok++;
        }
        free(c.data);
    }
    assert_true(ok > 100);
    free(b.data);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_real_files_figures),
        cmocka_unit_test(test_values_match_file_text),
        cmocka_unit_test(test_every_value_equals_strtof),
        cmocka_unit_test(test_round_trip_real_files),
        cmocka_unit_test(test_crlf_and_lf_read_the_same),
        cmocka_unit_test(test_every_shared_trc_reads),
        cmocka_unit_test(test_nan_text_blanks_and_units),
        cmocka_unit_test(test_space_separated_file),
        cmocka_unit_test(test_unnamed_columns_and_short_rows),
        cmocka_unit_test(test_bodies_from_prefixes_round_trip),
        cmocka_unit_test(test_round_trip_any_float),
        cmocka_unit_test(test_writer_fewest_decimals),
        cmocka_unit_test(test_writer_header_and_missing_fields),
        cmocka_unit_test(test_bad_inputs),
        cmocka_unit_test(test_header_frame_count_ignored),
        cmocka_unit_test(test_truncated_files_never_crash),
        cmocka_unit_test(test_mutations_round_trip),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
