/* Unit tests of the config schema: defaults, the shipped example, every key's bounds and
 * types, unknown keys, syntax errors with their line and column, comments, the solo section,
 * command-line overrides, print/parse round trips and the not-live diff. */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tf_config.h"
#include "tf_error.h"

/* ---- helpers ---- */

static int parse(const char *text, tf_config *c, tf_config_err *err) {
    return tf_config_parse(c, text, strlen(text), NULL, err);
}

/* {"sec": {"name": VALUE}} for the key path "sec.name", or {"solo": VALUE}. */
static void key_json(char *out, size_t cap, const char *path, const char *value) {
    const char *dot = strchr(path, '.');
    if (!dot) {
        snprintf(out, cap, "{\"%s\": %s}", path, value);
        return;
    }
    snprintf(out, cap, "{\"%.*s\": {\"%s\": %s}}", (int)(dot - path), path, dot + 1, value);
}

static void expect_error(const char *text, int code, const char *path, const char *in_msg) {
    tf_config c;
    tf_config_err err;
    tf_config_init(&c);
    int r = parse(text, &c, &err);
    if (r != code)
        fail_msg("%s: got %d (%s), want %d", text, r, err.msg, code);
    assert_int_equal(err.code, code);
    if (strcmp(err.path, path) != 0)
        fail_msg("%s: path \"%s\", want \"%s\" (%s)", text, err.path, path, err.msg);
    if (!strstr(err.msg, in_msg))
        fail_msg("%s: message \"%s\" lacks \"%s\"", text, err.msg, in_msg);
    if (path[0] && !strstr(err.msg, path))
        fail_msg("message \"%s\" does not name \"%s\"", err.msg, path);
    tf_config_done(&c);
}

static void expect_ok(const char *text, tf_config *c) {
    tf_config_err err;
    int r = parse(text, c, &err);
    if (r != 0)
        fail_msg("%s: %s", text, err.msg);
}

static char *read_text(const char *path, size_t *ret_len) {
    *ret_len = 0;
    FILE *f = fopen(path, "rb");
    if (!f)
        return NULL;
    char *buf = malloc(1 << 20);
    assert_non_null(buf);
    size_t n = fread(buf, 1, (1 << 20) - 1, f);
    fclose(f);
    buf[n] = '\0';
    *ret_len = n;
    return buf;
}

/* The example lives in config/, two levels above tests/data. */
static char *read_example(size_t *ret_len) {
    const char *env = getenv("TF_CONFIG_EXAMPLE");
    const char *data = getenv("TF_TESTDATA");
    char path[4096];
    if (env)
        snprintf(path, sizeof(path), "%s", env);
    else if (data)
        snprintf(path, sizeof(path), "%s/../../config/takefill.example.json", data);
    else
        snprintf(path, sizeof(path), "config/takefill.example.json");
    char *t = read_text(path, ret_len);
    if (!t)
        fail_msg("cannot read the example config %s (set TF_TESTDATA or TF_CONFIG_EXAMPLE)",
                 path);
    return t;
}

/* ---- defaults and the table ---- */

static void test_defaults(void **state) {
    (void)state;
    tf_config c;
    tf_config_init(&c);
    /* The values the design fixes, written out here rather than read from the table. */
    assert_string_equal(c.upstream.url, "tcp://127.0.0.1:1510");
    assert_string_equal(c.upstream.interface, "127.0.0.1");
    assert_string_equal(c.upstream.group, "225.1.1.1:1001");
    assert_int_equal(c.upstream.bodydefs_retries, 3);
    assert_int_equal(c.upstream.bodydefs_retry_ms, 500);
    assert_int_equal(c.upstream.stall_ms, 1000);
    assert_int_equal(c.upstream.reconnect_min_ms, 100);
    assert_int_equal(c.upstream.reconnect_max_ms, 5000);
    assert_int_equal(c.upstream.max_payload, 1048576);
    assert_string_equal(c.downstream.listen, "127.0.0.1:1511");
    assert_int_equal(c.downstream.max_clients, 64);
    assert_int_equal(c.downstream.queue_limit, 4194304);
    assert_int_equal(c.downstream.heartbeat_ms, 1000);
    assert_false(c.relay.enabled);
    assert_string_equal(c.relay.interface, "127.0.0.1");
    assert_int_equal(c.relay.request_port, 1512);
    assert_string_equal(c.relay.group, "225.1.1.2:1001");
    assert_string_equal(c.control.path, "");
    assert_int_equal(c.control.max_request, 65536);
    assert_int_equal(c.ring.seconds, 120);
    assert_int_equal(c.ring.rate_hz, 120);
    assert_int_equal(c.limits.max_bodies, 100);
    assert_int_equal(c.limits.max_markers, 1000);
    assert_string_equal(c.fill.method, "auto");
    assert_int_equal(c.fill.short_max, 12);
    assert_true(c.fill.context_max_s == 2.0);
    assert_true(c.fill.k == 2.0);
    assert_true(c.fill.latency_budget_s == 3.0);
    assert_int_equal(c.fill.jobs_max, 2);
    assert_string_equal(c.log.level, "info");
    assert_int_equal(c.n_solo, 0);

    /* An empty object is the defaults; so is defaults() after changes. */
    tf_config d;
    tf_config_init(&d);
    expect_ok("{}", &d);
    assert_true(tf_config_equal(&c, &d));
    expect_ok("{\"ring\": {\"seconds\": 60}, \"solo\": {\"A\": {\"file\": \"a.trc\"}}}", &d);
    assert_false(tf_config_equal(&c, &d));
    tf_config_defaults(&d);
    assert_true(tf_config_equal(&c, &d));

    /* done leaves a zeroed struct, and accepts one again. */
    tf_config_done(&d);
    tf_config_done(&d);
    tf_config_done(NULL);
    tf_config_done(&c);
}

static void test_table(void **state) {
    (void)state;
    size_t n = tf_config_n_keys();
    assert_int_equal(n, 31);
    assert_null(tf_config_key_at(n));
    assert_string_equal(tf_config_key_at(n - 1)->path, "solo");
    /* Exactly the keys the design says need a restart. */
    static const char *const not_live[] = {"downstream.listen", "relay.enabled",
                                           "relay.request_port", "control.path",
                                           "ring.seconds",       "ring.rate_hz"};
    size_t n_not_live = 0;
    tf_config def, c;
    tf_config_init(&def);
    tf_config_init(&c);
    for (size_t i = 0; i < n; i++) {
        const tf_config_key *k = tf_config_key_at(i);
        assert_non_null(k->path);
        assert_true(k->desc && k->desc[0]);
        assert_true(k->bounds && k->bounds[0]);
        assert_ptr_equal(tf_config_key_find(k->path), k);
        bool listed = false;
        for (size_t j = 0; j < sizeof(not_live) / sizeof(not_live[0]); j++)
            listed |= strcmp(not_live[j], k->path) == 0;
        if (listed != !k->live)
            fail_msg("%s: live is %d", k->path, k->live);
        n_not_live += !k->live;
        /* The default text is JSON that parses to the default. */
        char text[512];
        key_json(text, sizeof(text), k->path, k->def);
        expect_ok(text, &c);
        if (!tf_config_equal(&c, &def))
            fail_msg("%s: default text %s is not the default", k->path, k->def);
    }
    assert_int_equal(n_not_live, 6);
    assert_null(tf_config_key_find("upstream"));
    assert_null(tf_config_key_find("upstream.nope"));
    assert_null(tf_config_key_find(NULL));
    tf_config_done(&c);
    tf_config_done(&def);
}

/* ---- the shipped example ---- */

static void test_example_is_defaults(void **state) {
    (void)state;
    size_t len;
    char *text = read_example(&len);
    tf_config c, def;
    tf_config_err err;
    tf_config_init(&def);
    tf_config_init(&c);
    int r = tf_config_parse(&c, text, len, "takefill.example.json", &err);
    if (r != 0)
        fail_msg("%s", err.msg);
    assert_true(tf_config_equal(&c, &def));
    assert_int_equal(tf_config_diff(&c, &def, NULL, 0), 0);

    /* Every key of the table appears in it. The example's comments are whole lines, so
     * dropping them gives plain JSON for cJSON without using the code under test. */
    char *plain = malloc(len + 1);
    assert_non_null(plain);
    size_t n = 0;
    for (const char *line = text; *line;) {
        const char *end = strchr(line, '\n');
        size_t l = end ? (size_t)(end - line + 1) : strlen(line);
        const char *p = line + strspn(line, " ");
        if (strncmp(p, "//", 2) != 0) {
            memcpy(plain + n, line, l);
            n += l;
        }
        line += l;
    }
    plain[n] = '\0';
    cJSON *root = cJSON_Parse(plain);
    assert_non_null(root);
    for (size_t i = 0; i < tf_config_n_keys(); i++) {
        const tf_config_key *k = tf_config_key_at(i);
        char sec[32];
        const char *dot = strchr(k->path, '.');
        const cJSON *v;
        if (dot) {
            snprintf(sec, sizeof(sec), "%.*s", (int)(dot - k->path), k->path);
            v = cJSON_GetObjectItemCaseSensitive(
                cJSON_GetObjectItemCaseSensitive(root, sec), dot + 1);
        } else {
            v = cJSON_GetObjectItemCaseSensitive(root, k->path);
        }
        if (!v)
            fail_msg("the example lacks %s", k->path);

        /* Above each key, a comment block that names it, gives its bounds and, when it
         * cannot change live, says so; the key line holds the default as the table
         * writes it. */
        char head[64], key_line[600];
        snprintf(head, sizeof(head), "// %s: ", k->path);
        const char *c0 = strstr(text, head);
        if (!c0)
            fail_msg("the example has no comment \"%s\"", head);
        const char *block_end = c0;
        for (;;) {
            const char *nl = strchr(block_end, '\n');
            assert_non_null(nl);
            const char *next = nl + 1 + strspn(nl + 1, " ");
            block_end = next;
            if (strncmp(next, "//", 2) != 0)
                break;
        }
        size_t block_len = (size_t)(block_end - c0);
        char *block = malloc(block_len + 1);
        assert_non_null(block);
        memcpy(block, c0, block_len);
        block[block_len] = '\0';
        if (!strstr(block, k->bounds))
            fail_msg("%s: the comment lacks the bounds \"%s\"", k->path, k->bounds);
        if (!k->live && !strstr(block, "restart"))
            fail_msg("%s: the comment does not say it needs a restart", k->path);
        if (k->live && strstr(block, "restart"))
            fail_msg("%s: the comment says restart, but it is live", k->path);
        free(block);
        snprintf(key_line, sizeof(key_line), "\"%s\": %s", dot ? dot + 1 : k->path, k->def);
        if (strncmp(block_end, key_line, strlen(key_line)) != 0 ||
            !strchr(",\n", block_end[strlen(key_line)]))
            fail_msg("%s: the line after its comment is not %s", k->path, key_line);
    }
    cJSON_Delete(root);
    free(plain);
    free(text);
    tf_config_done(&c);
    tf_config_done(&def);
}

/* ---- bounds and types of every key ---- */

static void test_bounds_every_key(void **state) {
    (void)state;
    for (size_t i = 0; i < tf_config_n_keys(); i++) {
        const tf_config_key *k = tf_config_key_at(i);
        char text[512], path[64], v[64];
        snprintf(path, sizeof(path), "$.%s", k->path);
        bool uint = strcmp(k->type, "uint") == 0, dbl = strcmp(k->type, "double") == 0;
        if (uint || dbl) {
            /* The bounds text is what the parser enforces. */
            char b[64], *end;
            snprintf(b, sizeof(b), "%s", k->bounds);
            char *dots = strstr(b, "..");
            assert_non_null(dots);
            *dots = '\0';
            double lo = strtod(b, &end);
            assert_true(*end == '\0');
            double hi = strtod(dots + 2, &end);
            assert_true(*end == '\0');
            assert_true(hi <= 4294967295.0);
            double below = uint ? lo - 1 : lo - 0.001, above = uint ? hi + 1 : hi + 0.001;
            snprintf(v, sizeof(v), "%.17g", below);
            key_json(text, sizeof(text), k->path, v);
            expect_error(text, TF_E_RANGE, path, "is below the minimum");
            snprintf(v, sizeof(v), "%.17g", above);
            key_json(text, sizeof(text), k->path, v);
            expect_error(text, TF_E_RANGE, path, "is above the maximum");
            /* Both ends are accepted, and stored. */
            tf_config c;
            tf_config_init(&c);
            for (int end_i = 0; end_i < 2; end_i++) {
                double want = end_i ? hi : lo;
                /* reconnect_max_ms may not be below reconnect_min_ms: keep the other one
                 * out of the way. */
                if (strcmp(k->path, "upstream.reconnect_max_ms") == 0 && want < 100)
                    want = 100;
                snprintf(v, sizeof(v), "%.17g", want);
                key_json(text, sizeof(text), k->path, v);
                if (strcmp(k->path, "upstream.reconnect_min_ms") == 0)
                    snprintf(text, sizeof(text),
                             "{\"upstream\": {\"reconnect_max_ms\": 600000, "
                             "\"reconnect_min_ms\": %s}}",
                             v);
                expect_ok(text, &c);
                cJSON *j = tf_config_to_json(&c);
                assert_non_null(j);
                char sec[32];
                const char *dot = strchr(k->path, '.');
                snprintf(sec, sizeof(sec), "%.*s", (int)(dot - k->path), k->path);
                const cJSON *got = cJSON_GetObjectItemCaseSensitive(
                    cJSON_GetObjectItemCaseSensitive(j, sec), dot + 1);
                assert_true(cJSON_IsNumber(got));
                if (got->valuedouble != want)
                    fail_msg("%s: stored %g, want %g", k->path, got->valuedouble, want);
                cJSON_Delete(j);
            }
            tf_config_done(&c);
            key_json(text, sizeof(text), k->path, "\"12\"");
            expect_error(text, TF_E_ARG, path, "expected a number, not a string");
            key_json(text, sizeof(text), k->path, "true");
            expect_error(text, TF_E_ARG, path, "expected a number, not a boolean");
            if (uint) {
                snprintf(v, sizeof(v), "%.17g", hi > lo + 1 ? lo + 0.5 : lo);
                key_json(text, sizeof(text), k->path, v);
                if (hi > lo + 1)
                    expect_error(text, TF_E_ARG, path, "is not a whole number");
            }
        } else if (strcmp(k->type, "string") == 0) {
            key_json(text, sizeof(text), k->path, "1");
            expect_error(text, TF_E_ARG, path, "expected a string, not a number");
            key_json(text, sizeof(text), k->path, "null");
            expect_error(text, TF_E_ARG, path, "expected a string, not null");
            key_json(text, sizeof(text), k->path, "[\"a\"]");
            expect_error(text, TF_E_ARG, path, "expected a string, not an array");
        } else if (strcmp(k->type, "bool") == 0) {
            key_json(text, sizeof(text), k->path, "1");
            expect_error(text, TF_E_ARG, path, "expected true or false, not a number");
            key_json(text, sizeof(text), k->path, "\"true\"");
            expect_error(text, TF_E_ARG, path, "expected true or false, not a string");
        } else {
            assert_string_equal(k->type, "object");
            key_json(text, sizeof(text), k->path, "[]");
            expect_error(text, TF_E_ARG, path, "expected an object, not an array");
        }
    }
    /* A section must be an object too. */
    expect_error("{\"upstream\": 5}", TF_E_ARG, "$.upstream", "expected an object, not a number");
    expect_error("[]", TF_E_ARG, "$", "expected an object, not an array");
    expect_error("\"x\"", TF_E_ARG, "$", "expected an object, not a string");
}

static void test_value_messages(void **state) {
    (void)state;
    tf_config c;
    tf_config_err err;
    tf_config_init(&c);
    const char *text = "{\n  \"upstream\": {\n    \"stall_ms\": 5\n  }\n}\n";
    assert_int_equal(parse(text, &c, &err), TF_E_RANGE);
    assert_string_equal(err.reason, "5 is below the minimum 10");
    assert_string_equal(err.path, "$.upstream.stall_ms");
    assert_int_equal(err.line, 3);
    assert_int_equal(err.column, 17);
    assert_string_equal(err.msg,
                        "line 3, column 17: $.upstream.stall_ms: 5 is below the minimum 10");
    /* With a file name, the message starts with it. */
    assert_int_equal(tf_config_parse(&c, text, strlen(text), "takefill.json", &err), TF_E_RANGE);
    assert_string_equal(err.msg, "takefill.json: line 3, column 17: $.upstream.stall_ms: "
                                 "5 is below the minimum 10");

    text = "{\"fill\": {\"k\": 1, \"method\": \"fast\"}}";
    assert_int_equal(parse(text, &c, &err), TF_E_ARG);
    assert_string_equal(err.path, "$.fill.method");
    assert_string_equal(err.reason,
                        "\"fast\" is not one of linear, spline, rigid, pca, paper, solo, auto");
    assert_int_equal(err.line, 1);
    assert_int_equal(err.column, 29);
    expect_error("{\"fill\": {\"k\": 10.5}}", TF_E_RANGE, "$.fill.k",
                 "10.5 is above the maximum 10");
    expect_error("{\"log\": {\"level\": \"trace\"}}", TF_E_ARG, "$.log.level",
                 "\"trace\" is not one of error, warn, info, debug");
    expect_error("{\"upstream\": {\"stall_ms\": 1e999}}", TF_E_RANGE, "$.upstream.stall_ms",
                 "inf is above the maximum 600000");
    /* A relation between keys is checked on the final values. */
    expect_error("{\"upstream\": {\"reconnect_min_ms\": 6000}}", TF_E_RANGE,
                 "$.upstream.reconnect_max_ms", "5000 is below upstream.reconnect_min_ms (6000)");
    assert_int_equal(parse("{\"upstream\": {\"reconnect_min_ms\": 6000}}", &c, &err), TF_E_RANGE);
    assert_int_equal(err.line, 0); /* the offending value is a default, not in the text */
    text = "{\"upstream\": {\"stall_ms\": 100,\n \"reconnect_max_ms\": 50}}";
    assert_int_equal(parse(text, &c, &err), TF_E_RANGE);
    assert_string_equal(err.msg, "line 2, column 22: $.upstream.reconnect_max_ms: "
                                 "50 is below upstream.reconnect_min_ms (100)");
    expect_ok("{\"upstream\": {\"reconnect_min_ms\": 6000, \"reconnect_max_ms\": 6000}}", &c);
    assert_int_equal(c.upstream.reconnect_min_ms, 6000);

    /* Every enum value is taken. */
    static const char *const methods[] = {"linear", "spline", "rigid", "pca",
                                          "paper",  "solo",   "auto"};
    for (size_t i = 0; i < 7; i++) {
        char t[128];
        snprintf(t, sizeof(t), "{\"fill\": {\"method\": \"%s\"}}", methods[i]);
        expect_ok(t, &c);
        assert_string_equal(c.fill.method, methods[i]);
    }
    static const char *const levels[] = {"error", "warn", "info", "debug"};
    for (size_t i = 0; i < 4; i++) {
        char t[128];
        snprintf(t, sizeof(t), "{\"log\": {\"level\": \"%s\"}}", levels[i]);
        expect_ok(t, &c);
        assert_string_equal(c.log.level, levels[i]);
    }
    expect_error("{\"fill\": {\"method\": \"Auto\"}}", TF_E_ARG, "$.fill.method", "is not one of");
    expect_error("{\"fill\": {\"method\": \"\"}}", TF_E_ARG, "$.fill.method", "is not one of");
    tf_config_done(&c);
}

/* ---- string validators ---- */

static void test_addresses(void **state) {
    (void)state;
    static const struct {
        const char *path, *value;
        bool ok;
    } cases[] = {
        {"upstream.url", "tcp://127.0.0.1:1510", true},
        {"upstream.url", "tcp://capture-pc.lab:1510", true},
        {"upstream.url", "tcp://[::1]:1510", true},
        {"upstream.url", "sdk2://10.1.2.3", true},
        {"upstream.url", "sdk2://10.1.2.3:1600", true},
        {"upstream.url", "sdk2://255.255.255.255", true},
        {"upstream.url", "ftp://x:1", false},
        {"upstream.url", "TCP://x:1", false},
        {"upstream.url", "tcp://", false},
        {"upstream.url", "tcp://host", false},
        {"upstream.url", "tcp://host:0", false},
        {"upstream.url", "tcp://host:65536", false},
        {"upstream.url", "tcp://host:15a", false},
        {"upstream.url", "tcp://host:", false},
        {"upstream.url", "tcp://:1510", false},
        {"upstream.url", "tcp://-bad.host:1", false},
        {"upstream.url", "tcp://a..b:1", false},
        {"upstream.url", "tcp://999.1.1.1:1", false},
        {"upstream.url", "tcp://::1:1510", false},
        {"upstream.url", "tcp://[::1:1510", false},
        {"upstream.url", "tcp://[::1]x", false},
        {"upstream.url", "sdk2://cortex.lab", false},
        {"upstream.url", "sdk2://[::1]:1510", false},
        {"upstream.url", "sdk2://10.1.2.3:0", false},
        {"downstream.listen", "0.0.0.0:0", true},
        {"downstream.listen", "[::]:1511", true},
        {"downstream.listen", "localhost:1511", false},
        {"downstream.listen", "127.0.0.1", false},
        {"downstream.listen", "127.0.0.1:70000", false},
        {"upstream.group", "239.255.0.1:5000", true},
        {"upstream.group", "224.0.0.0:1", true},
        {"upstream.group", "10.0.0.1:1001", false},
        {"upstream.group", "240.0.0.1:1001", false},
        {"upstream.group", "225.1.1.1", false},
        {"upstream.group", "225.1.1.1:0", false},
        {"relay.group", "225.1.1.3:1001", true},
        {"relay.group", "223.255.255.255:1001", false},
        {"upstream.interface", "0.0.0.0", true},
        {"upstream.interface", "1.2.3", false},
        {"upstream.interface", "::1", false},
        {"relay.interface", "localhost", false},
        {"relay.interface", "192.168.1.20", true},
        {"control.path", "/run/user/1000/t.sock", true},
        {"control.path", "", true},
    };
    tf_config c;
    tf_config_init(&c);
    for (size_t i = 0; i < sizeof(cases) / sizeof(cases[0]); i++) {
        char text[512], v[300], path[64];
        snprintf(v, sizeof(v), "\"%s\"", cases[i].value);
        key_json(text, sizeof(text), cases[i].path, v);
        snprintf(path, sizeof(path), "$.%s", cases[i].path);
        if (cases[i].ok) {
            expect_ok(text, &c);
        } else {
            expect_error(text, TF_E_ARG, path, v);
        }
        /* The command line takes the same values. */
        tf_config_err err;
        int r = tf_config_set(&c, cases[i].path, cases[i].value, &err);
        if ((r == 0) != cases[i].ok)
            fail_msg("set %s=%s: %d %s", cases[i].path, cases[i].value, r, err.msg);
    }
    /* A socket path has room for 107 bytes. */
    char long_path[110];
    memset(long_path, 'a', 108);
    long_path[0] = '/';
    long_path[108] = '\0';
    tf_config_err err;
    assert_int_equal(tf_config_set(&c, "control.path", long_path, &err), TF_E_ARG);
    assert_non_null(strstr(err.msg, "longer than 107 bytes"));
    long_path[107] = '\0';
    assert_int_equal(tf_config_set(&c, "control.path", long_path, &err), 0);
    assert_string_equal(c.control.path, long_path);

    /* The splitters give the daemon what was validated. */
    tf_upstream_mode mode;
    tf_config_addr a;
    assert_int_equal(tf_config_split_url("sdk2://10.1.2.3", &mode, &a), 0);
    assert_int_equal(mode, TF_UPSTREAM_SDK2);
    assert_string_equal(a.host, "10.1.2.3");
    assert_int_equal(a.port, 1510);
    assert_int_equal(tf_config_split_url("tcp://[::1]:7000", &mode, &a), 0);
    assert_int_equal(mode, TF_UPSTREAM_TCP);
    assert_string_equal(a.host, "::1");
    assert_int_equal(a.port, 7000);
    a.port = 42;
    assert_int_equal(tf_config_split_url("udp://x:1", &mode, &a), TF_E_ARG);
    assert_int_equal(a.port, 42);
    assert_int_equal(tf_config_split_hostport("127.0.0.1:0", &a), 0);
    assert_string_equal(a.host, "127.0.0.1");
    assert_int_equal(a.port, 0);
    assert_int_equal(tf_config_split_hostport("x:1", &a), TF_E_ARG);
    tf_config_done(&c);
}

/* ---- unknown and duplicate keys ---- */

static void test_unknown_keys(void **state) {
    (void)state;
    tf_config c;
    tf_config_err err;
    tf_config_init(&c);
    const char *text = "{\n  \"upstrem\": {}\n}";
    assert_int_equal(parse(text, &c, &err), TF_E_NOTFOUND);
    assert_string_equal(err.msg, "line 2, column 3: $.upstrem: unknown key");
    text = "{\"upstream\": {\"url\": \"tcp://h:1\",\n \"stal_ms\": 100}}";
    assert_int_equal(parse(text, &c, &err), TF_E_NOTFOUND);
    assert_string_equal(err.path, "$.upstream.stal_ms");
    assert_string_equal(err.reason, "unknown key");
    assert_int_equal(err.line, 2);
    assert_int_equal(err.column, 2);
    /* Keys that are not identifiers are quoted in the path. */
    expect_error("{\"fill\": {\"a b\": 1}}", TF_E_NOTFOUND, "$.fill[\"a b\"]", "unknown key");
    expect_error("{\"fill\": {\"q\\\"\": 1}}", TF_E_NOTFOUND, "$.fill[\"q\\\"\"]", "unknown key");
    expect_error("{\"url\": \"tcp://h:1\"}", TF_E_NOTFOUND, "$.url", "unknown key");
    expect_error("{\"Upstream\": {}}", TF_E_NOTFOUND, "$.Upstream", "unknown key");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a.trc\", \"flie\": 1}}}", TF_E_NOTFOUND,
                 "$.solo.A.flie", "unknown key");
    /* A key given twice is an error, not a silent choice. */
    expect_error("{\"ring\": {\"seconds\": 10, \"seconds\": 20}}", TF_E_ARG, "$.ring.seconds",
                 "duplicate key");
    expect_error("{\"ring\": {}, \"fill\": {}, \"ring\": {}}", TF_E_ARG, "$.ring",
                 "duplicate key");
    expect_error("{\"solo\": {}, \"solo\": {}}", TF_E_ARG, "$.solo", "duplicate key");
    /* The second of the two is the one located. */
    text = "{\"ring\": {\"seconds\": 10,\n\"seconds\": 20}}";
    assert_int_equal(parse(text, &c, &err), TF_E_ARG);
    assert_int_equal(err.line, 2);
    assert_int_equal(err.column, 1);
    tf_config_done(&c);
}

/* ---- syntax and comments ---- */

static void expect_syntax(const char *text, long line, long col, const char *in_msg) {
    tf_config c;
    tf_config_err err;
    tf_config_init(&c);
    int r = parse(text, &c, &err);
    if (r != TF_E_SYNTAX || err.line != line || err.column != col)
        fail_msg("%s: got %d at %ld:%ld (%s), want syntax error at %ld:%ld", text, r, err.line,
                 err.column, err.msg, line, col);
    assert_string_equal(err.path, "");
    char where[64];
    snprintf(where, sizeof(where), "line %ld, column %ld: ", line, col);
    assert_true(strncmp(err.msg, where, strlen(where)) == 0);
    if (!strstr(err.msg, in_msg))
        fail_msg("\"%s\" lacks \"%s\"", err.msg, in_msg);
    tf_config_done(&c);
}

static void test_syntax_errors(void **state) {
    (void)state;
    expect_syntax("{\n  \"upstream\": {\n    \"stall_ms\": 100,\n  }\n}", 4, 3, "syntax error");
    expect_syntax("{\"ring\" 1}", 1, 9, "syntax error");
    expect_syntax("{\"ring\": {\"seconds\": 1}} x", 1, 26, "text after the end");
    expect_syntax("", 1, 1, "syntax error");
    expect_syntax("  \n // only a comment\n", 3, 1, "no JSON object");
    /* Comments keep offsets: the error after them is where the file has it. */
    expect_syntax("// a comment line\n/* a block\n   comment */ {\n"
                  "  \"ring\": {\"seconds\": 1,,}\n}",
                  4, 25, "syntax error");
    expect_syntax("{ /* x */ \"ring\" /* y */ : { \"seconds\": tru } }", 1, 41, "syntax error");
    expect_syntax("{\n  /* never closed\n}", 2, 3, "unterminated comment");
    expect_syntax("{\"control\": {\"path\": \"a\tb\"}}", 1, 24, "control character");
    expect_syntax("{\"control\": {\"path\": \"a\\u0000b\"}}", 1, 24, "\\u0000");
    /* Strict JSON, each fault at its own character. */
    expect_syntax("{\"ring\": {\"seconds\": 012}}", 1, 22, "bad number");
    expect_syntax("{\"ring\": {\"seconds\": 1.}}", 1, 22, "bad number");
    expect_syntax("{\"ring\": {\"seconds\": -}}", 1, 22, "bad number");
    expect_syntax("{\"ring\": {\"seconds\": +1}}", 1, 22, "expected a value");
    expect_syntax("{\"ring\": {\"seconds\": }}", 1, 22, "expected a value");
    expect_syntax("{\"ring\": {\"seconds\" 1}}", 1, 21, "expected ':'");
    expect_syntax("{\"ring\": {seconds: 1}}", 1, 11, "expected a string key");
    expect_syntax("{\"ring\": {\"seconds\": 1 \"rate_hz\": 2}}", 1, 24, "expected ',' or '}'");
    expect_syntax("{\"a\": [1, 2,]}", 1, 13, "expected a value");
    expect_syntax("{\"a\": [1 2]}", 1, 10, "expected ',' or ']'");
    expect_syntax("{\"control\": {\"path\": \"abc}}", 1, 22, "unterminated string");
    expect_syntax("{\"control\": {\"path\": \"a\\xb\"}}", 1, 24, "bad escape");
    expect_syntax("{\"control\": {\"path\": \"a\\u12g4\"}}", 1, 24, "bad escape");
    expect_syntax("{\"control\": {\"path\": \"a\\ud800b\"}}", 1, 24, "unpaired surrogate");
    expect_syntax("{\"control\": {\"path\": \"a\\udc00\"}}", 1, 24, "unpaired surrogate");
    expect_syntax("{\"ring\": {\n", 2, 1, "unexpected end of file");
    expect_syntax("{\"ring\": nul}", 1, 10, "expected a value");
    expect_syntax("{\"ring\":\v{}}", 1, 9, "expected a value");
    char deep[200];
    size_t n = (size_t)snprintf(deep, sizeof(deep), "{\"x\": ");
    for (int i = 0; i < 64; i++)
        deep[n++] = '[';
    deep[n] = '\0';
    expect_syntax(deep, 1, 70, "nested too deeply"); /* the root and 63 arrays fit */
    n = (size_t)snprintf(deep, sizeof(deep), "{\"x\": ");
    for (int i = 0; i < 63; i++)
        deep[n++] = '[';
    for (int i = 0; i < 63; i++)
        deep[n++] = ']';
    deep[n++] = '}';
    deep[n] = '\0';
    expect_error(deep, TF_E_NOTFOUND, "$.x", "unknown key");
    /* A pair of surrogates is one character, and fine. */
    tf_config ok;
    tf_config_init(&ok);
    expect_ok("{\"control\": {\"path\": \"\\ud83d\\ude00\"}}", &ok);
    assert_string_equal(ok.control.path, "\xf0\x9f\x98\x80");
    tf_config_done(&ok);

    static const char nul[] = "{\"ring\":\0{}}";
    tf_config c;
    tf_config_err err;
    tf_config_init(&c);
    assert_int_equal(tf_config_parse(&c, nul, sizeof(nul) - 1, NULL, &err), TF_E_SYNTAX);
    assert_int_equal(err.column, 9);
    assert_non_null(strstr(err.msg, "NUL"));
    tf_config_done(&c);
}

static void test_comments(void **state) {
    (void)state;
    tf_config c;
    tf_config_init(&c);
    /* Comment markers inside strings are text. */
    expect_ok("{\"upstream\": {\"url\": \"tcp://x.example:1510\"}, // real comment\n"
              " \"control\": {\"path\": \"/tmp/a/*b*/c//d\"}}",
              &c);
    assert_string_equal(c.upstream.url, "tcp://x.example:1510");
    assert_string_equal(c.control.path, "/tmp/a/*b*/c//d");
    /* An escaped quote does not end a string, so the // after it is text too. */
    expect_ok("{\"solo\": {\"A\": {\"file\": \"a\\\"//b.trc\"}}}", &c);
    assert_string_equal(c.solo[0].file, "a\"//b.trc");
    /* Quotes inside comments are not strings; comments between tokens and at the end. */
    expect_ok("/* \"{ */ { // don't \"quote\"\n \"ring\" /**/ : /* * / */ {\"seconds\": 7}"
              "} // end",
              &c);
    assert_int_equal(c.ring.seconds, 7);
    expect_ok("{\"ring\": {\"seconds\": 8}}/* end */", &c);
    assert_int_equal(c.ring.seconds, 8);
    /* CRLF files, a UTF-8 byte order mark, and a lone '/' is still an error. */
    expect_ok("\xef\xbb\xbf{\r\n\"ring\": {\"seconds\": 9}\r\n}\r\n", &c);
    assert_int_equal(c.ring.seconds, 9);
    expect_syntax("{\"ring\": / {}}", 1, 10, "syntax error");
    tf_config_done(&c);
}

/* ---- solo ---- */

static void test_solo(void **state) {
    (void)state;
    tf_config c;
    tf_config_init(&c);
    expect_ok("{\"solo\": {\n"
              "  \"Alice\": {\"file\": \"/data/alice.trc\",\n"
              "            \"markers\": {\"LHEE\": \"Alice:L.Heel\",\n"
              "                        \"RHEE\": \"Alice:R.Heel\"}},\n"
              "  \"Bob\": {\"file\": \"bob.c3d\"},\n"
              "  \"Bob-2\": {\"markers\": {}, \"file\": \"bob2.c3d\"}\n"
              "}}",
              &c);
    assert_int_equal(c.n_solo, 3);
    assert_string_equal(c.solo[0].body, "Alice");
    assert_string_equal(c.solo[0].file, "/data/alice.trc");
    assert_int_equal(c.solo[0].n_markers, 2);
    assert_string_equal(c.solo[0].markers[0].stream, "LHEE");
    assert_string_equal(c.solo[0].markers[0].file, "Alice:L.Heel");
    assert_string_equal(c.solo[0].markers[1].stream, "RHEE");
    assert_string_equal(c.solo[0].markers[1].file, "Alice:R.Heel");
    assert_string_equal(c.solo[1].body, "Bob");
    assert_int_equal(c.solo[1].n_markers, 0);
    assert_string_equal(c.solo[2].body, "Bob-2");
    assert_string_equal(c.solo[2].file, "bob2.c3d");

    expect_error("{\"solo\": {\"A\": {\"markers\": {}}}}", TF_E_ARG, "$.solo.A",
                 "the key \"file\" is required");
    expect_error("{\"solo\": {\"A\": \"a.trc\"}}", TF_E_ARG, "$.solo.A",
                 "expected an object, not a string");
    expect_error("{\"solo\": {\"A\": {\"file\": 3}}}", TF_E_ARG, "$.solo.A.file",
                 "expected a string, not a number");
    expect_error("{\"solo\": {\"A\": {\"file\": \"\"}}}", TF_E_ARG, "$.solo.A.file",
                 "empty file name");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a\", \"file\": \"b\"}}}", TF_E_ARG,
                 "$.solo.A.file", "duplicate key");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a\"}, \"B\": {\"file\": \"b\"}, \"A\": {}}}",
                 TF_E_ARG, "$.solo.A", "duplicate key");
    expect_error("{\"solo\": {\"\": {\"file\": \"a\"}}}", TF_E_ARG, "$.solo[\"\"]",
                 "empty body name");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a\", \"markers\": []}}}", TF_E_ARG,
                 "$.solo.A.markers", "expected an object, not an array");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a\", \"markers\": {\"M\": 1}}}}", TF_E_ARG,
                 "$.solo.A.markers.M", "expected a string, not a number");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a\", \"markers\": {\"M\": \"\"}}}}", TF_E_ARG,
                 "$.solo.A.markers.M", "empty marker name");
    expect_error("{\"solo\": {\"A\": {\"file\": \"a\", \"markers\": "
                 "{\"M\": \"x\", \"N\": \"y\", \"Z\": \"z\", \"N\": \"w\", \"M\": \"v\"}}}}",
                 TF_E_ARG, "$.solo.A.markers.N", "duplicate key");

    /* Names follow the stream's limit of 127 bytes. */
    char text[8192], name[200];
    memset(name, 'n', 128);
    name[128] = '\0';
    snprintf(text, sizeof(text), "{\"solo\": {\"%s\": {\"file\": \"a\"}}}", name);
    expect_error(text, TF_E_NAME_LONG, "$.solo[\"nnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnnn...\"]",
                 "longer than 127 bytes");
    name[127] = '\0';
    snprintf(text, sizeof(text), "{\"solo\": {\"%s\": {\"file\": \"a\"}}}", name);
    expect_ok(text, &c);
    assert_int_equal(strlen(c.solo[0].body), 127);

    /* 100 bodies are taken, the 101st is refused and named. */
    size_t cap = 200000;
    char *big = malloc(cap);
    assert_non_null(big);
    for (int n_bodies = 100; n_bodies <= 101; n_bodies++) {
        size_t n = (size_t)snprintf(big, cap, "{\"solo\": {");
        for (int i = 0; i < n_bodies; i++)
            n += (size_t)snprintf(big + n, cap - n, "%s\"B%d\": {\"file\": \"b%d.trc\"}",
                                  i ? ", " : "", i, i);
        snprintf(big + n, cap - n, "}}");
        if (n_bodies == 100) {
            expect_ok(big, &c);
            assert_int_equal(c.n_solo, 100);
            assert_string_equal(c.solo[99].body, "B99");
        } else {
            expect_error(big, TF_E_BODIES, "$.solo.B100", "more than 100 solo bodies");
        }
    }
    /* 1000 markers are taken, 1001 are refused. */
    for (int n_markers = 1000; n_markers <= 1001; n_markers++) {
        size_t n =
            (size_t)snprintf(big, cap, "{\"solo\": {\"A\": {\"file\": \"a\", \"markers\": {");
        for (int i = 0; i < n_markers; i++)
            n += (size_t)snprintf(big + n, cap - n, "%s\"M%d\": \"F%d\"", i ? ", " : "", i, i);
        snprintf(big + n, cap - n, "}}}}");
        if (n_markers == 1000) {
            expect_ok(big, &c);
            assert_int_equal(c.solo[0].n_markers, 1000);
            assert_string_equal(c.solo[0].markers[999].file, "F999");
        } else {
            expect_error(big, TF_E_MARKERS, "$.solo.A.markers", "more than 1000 markers");
        }
    }
    free(big);
    tf_config_done(&c);
}

/* ---- command-line overrides ---- */

static void test_set(void **state) {
    (void)state;
    tf_config c, before;
    tf_config_err err;
    tf_config_init(&c);
    tf_config_init(&before);
    assert_int_equal(tf_config_set(&c, "upstream.url", "sdk2://192.168.1.5", &err), 0);
    assert_string_equal(c.upstream.url, "sdk2://192.168.1.5");
    assert_int_equal(tf_config_set(&c, "downstream.listen", "0.0.0.0:2000", &err), 0);
    assert_string_equal(c.downstream.listen, "0.0.0.0:2000");
    assert_int_equal(tf_config_set(&c, "control.path", "/tmp/t.sock", &err), 0);
    assert_string_equal(c.control.path, "/tmp/t.sock");
    assert_int_equal(tf_config_set(&c, "fill.k", "2.5", &err), 0);
    assert_true(c.fill.k == 2.5);
    assert_int_equal(tf_config_set(&c, "fill.context_max_s", "0", &err), 0);
    assert_true(c.fill.context_max_s == 0.0);
    assert_int_equal(tf_config_set(&c, "relay.enabled", "true", &err), 0);
    assert_true(c.relay.enabled);
    assert_int_equal(tf_config_set(&c, "ring.seconds", "60", &err), 0);
    assert_int_equal(c.ring.seconds, 60);
    assert_int_equal(tf_config_set(&c, "fill.method", "spline", &err), 0);
    assert_string_equal(c.fill.method, "spline");
    /* Setting a string twice, and back to its default, owns and frees correctly. */
    assert_int_equal(tf_config_set(&c, "upstream.url", "tcp://127.0.0.1:1510", &err), 0);
    assert_int_equal(tf_config_set(&c, "log.level", "debug", &err), 0);
    assert_int_equal(tf_config_set(&c, "log.level", "warn", &err), 0);
    assert_string_equal(c.log.level, "warn");

    tf_config_copy(&before, &c);
    static const struct {
        const char *path, *value;
        int code;
        const char *msg;
    } bad[] = {
        {"upstream.nope", "1", TF_E_NOTFOUND, "$.upstream.nope: unknown key"},
        {"upstream", "1", TF_E_NOTFOUND, "$.upstream: unknown key"},
        {"upstream.stall_ms", "5", TF_E_RANGE, "$.upstream.stall_ms: 5 is below the minimum 10"},
        {"upstream.stall_ms", "600001", TF_E_RANGE, "is above the maximum 600000"},
        {"upstream.stall_ms", "99999999999999999999", TF_E_RANGE, "is above the maximum"},
        {"upstream.stall_ms", "-1", TF_E_RANGE, "-1 is below the minimum 10"},
        {"upstream.stall_ms", "12.5", TF_E_ARG, "12.5 is not a whole number"},
        {"upstream.stall_ms", "abc", TF_E_ARG, "\"abc\": expected a number"},
        {"upstream.stall_ms", "", TF_E_ARG, "expected a number"},
        {"upstream.stall_ms", " 100", TF_E_ARG, "expected a number"},
        {"upstream.stall_ms", "0x100", TF_E_ARG, "expected a number"},
        {"fill.k", "inf", TF_E_ARG, "expected a number"},
        {"fill.k", "nan", TF_E_ARG, "expected a number"},
        {"fill.k", "1e", TF_E_ARG, "expected a number"},
        {"fill.k", "11", TF_E_RANGE, "11 is above the maximum 10"},
        {"relay.enabled", "yes", TF_E_ARG, "\"yes\": expected true or false"},
        {"upstream.url", "tcp://h", TF_E_ARG, "$.upstream.url: \"tcp://h\" has no port"},
        {"fill.method", "fast", TF_E_ARG, "\"fast\" is not one of linear"},
        {"upstream.reconnect_min_ms", "6000", TF_E_RANGE,
         "$.upstream.reconnect_min_ms: 6000 is above upstream.reconnect_max_ms (5000)"},
        {"upstream.reconnect_max_ms", "50", TF_E_RANGE,
         "$.upstream.reconnect_max_ms: 50 is below upstream.reconnect_min_ms (100)"},
        {"solo", "A=a.trc", TF_E_ARG, "$.solo: is a section"},
    };
    for (size_t i = 0; i < sizeof(bad) / sizeof(bad[0]); i++) {
        int r = tf_config_set(&c, bad[i].path, bad[i].value, &err);
        if (r != bad[i].code || err.code != r || !strstr(err.msg, bad[i].msg))
            fail_msg("set %s=%s: %d \"%s\", want %d \"%s\"", bad[i].path, bad[i].value, r,
                     err.msg, bad[i].code, bad[i].msg);
        assert_int_equal(err.line, 0);
        /* A refused override leaves the config as it was. */
        assert_true(tf_config_equal(&c, &before));
    }
    assert_int_equal(tf_config_set(&c, NULL, "1", &err), TF_E_ARG);
    assert_int_equal(tf_config_set(&c, "fill.k", NULL, NULL), TF_E_ARG);
    tf_config_done(&c);
    tf_config_done(&before);
}

static void test_add_solo(void **state) {
    (void)state;
    tf_config c, before;
    tf_config_err err;
    tf_config_init(&c);
    tf_config_init(&before);
    expect_ok("{\"solo\": {\"A\": {\"file\": \"a.trc\", \"markers\": {\"M\": \"N\"}}}}", &c);
    assert_int_equal(tf_config_add_solo(&c, "B", "b.c3d", &err), 0);
    assert_int_equal(c.n_solo, 2);
    assert_string_equal(c.solo[1].body, "B");
    assert_string_equal(c.solo[1].file, "b.c3d");
    /* Giving A again replaces its file; the old marker map belonged to the old file. */
    assert_int_equal(tf_config_add_solo(&c, "A", "a2.trc", &err), 0);
    assert_int_equal(c.n_solo, 2);
    assert_string_equal(c.solo[0].body, "A");
    assert_string_equal(c.solo[0].file, "a2.trc");
    assert_int_equal(c.solo[0].n_markers, 0);

    tf_config_copy(&before, &c);
    assert_int_equal(tf_config_add_solo(&c, "", "x.trc", &err), TF_E_ARG);
    assert_string_equal(err.path, "$.solo[\"\"]");
    assert_int_equal(tf_config_add_solo(&c, "C", "", &err), TF_E_ARG);
    assert_string_equal(err.msg, "$.solo.C: empty file name");
    assert_int_equal(tf_config_add_solo(&c, NULL, "x", &err), TF_E_ARG);
    assert_true(tf_config_equal(&c, &before));
    for (int i = 2; i < 100; i++) {
        char b[16];
        snprintf(b, sizeof(b), "S%d", i);
        assert_int_equal(tf_config_add_solo(&c, b, "s.trc", &err), 0);
    }
    assert_int_equal(c.n_solo, 100);
    assert_int_equal(tf_config_add_solo(&c, "Z", "z.trc", &err), TF_E_BODIES);
    assert_string_equal(err.msg, "$.solo.Z: more than 100 solo bodies");
    assert_int_equal(c.n_solo, 100);
    /* Replacing one of the 100 is still allowed. */
    assert_int_equal(tf_config_add_solo(&c, "S50", "t.trc", &err), 0);
    tf_config_done(&c);
    tf_config_done(&before);
}

/* ---- printing, copying, comparing ---- */

static void test_round_trip(void **state) {
    (void)state;
    tf_config c, d, e;
    tf_config_err err;
    tf_config_init(&c);
    tf_config_init(&d);
    tf_config_init(&e);
    /* Defaults print to every key and parse back to the defaults. */
    char *text = tf_config_print(&c);
    assert_non_null(text);
    assert_int_equal(text[strlen(text) - 1], '\n');
    assert_int_equal(parse(text, &d, &err), 0);
    assert_true(tf_config_equal(&c, &d));
    free(text);

    expect_ok("{\"upstream\": {\"url\": \"sdk2://10.0.0.2:1600\", \"stall_ms\": 2500},"
              " \"downstream\": {\"listen\": \"[::1]:0\"}, \"relay\": {\"enabled\": true},"
              " \"fill\": {\"k\": 0.1, \"context_max_s\": 1e-9, \"latency_budget_s\": 599.999999},"
              " \"control\": {\"path\": \"/tmp/\\u00e9\\\\x\"},"
              " \"solo\": {\"Al\\\"ice\": {\"file\": \"a\\nb.trc\","
              "                        \"markers\": {\"L\\/HEE\": \"\\u0001\"}},"
              "          \"Bob\": {\"file\": \"bob.c3d\"}}}",
              &c);
    assert_string_equal(c.control.path, "/tmp/\xc3\xa9\\x");
    assert_string_equal(c.solo[0].body, "Al\"ice");
    assert_string_equal(c.solo[0].markers[0].stream, "L/HEE");
    text = tf_config_print(&c);
    assert_non_null(text);
    assert_int_equal(parse(text, &d, &err), 0);
    assert_true(tf_config_equal(&c, &d));
    assert_true(d.fill.k == 0.1);
    assert_true(d.fill.context_max_s == 1e-9);
    free(text);

    /* to_json holds every key of the table with the effective value. */
    cJSON *j = tf_config_to_json(&c);
    assert_non_null(j);
    for (size_t i = 0; i < tf_config_n_keys(); i++) {
        const char *path = tf_config_key_at(i)->path, *dot = strchr(path, '.');
        char sec[32];
        snprintf(sec, sizeof(sec), "%.*s", dot ? (int)(dot - path) : (int)strlen(path), path);
        const cJSON *s = cJSON_GetObjectItemCaseSensitive(j, sec);
        assert_non_null(s);
        if (dot)
            assert_non_null(cJSON_GetObjectItemCaseSensitive(s, dot + 1));
    }
    assert_string_equal(
        cJSON_GetObjectItemCaseSensitive(cJSON_GetObjectItemCaseSensitive(j, "upstream"), "url")
            ->valuestring,
        "sdk2://10.0.0.2:1600");
    assert_true(cJSON_IsTrue(
        cJSON_GetObjectItemCaseSensitive(cJSON_GetObjectItemCaseSensitive(j, "relay"), "enabled")));
    cJSON_Delete(j);

    /* Copy is deep and equal; a change shows in equal and in diff. */
    assert_int_equal(tf_config_copy(&e, &c), 0);
    assert_true(tf_config_equal(&e, &c));
    assert_ptr_not_equal(e.solo, c.solo);
    assert_ptr_not_equal(e.upstream.url, c.upstream.url);
    assert_int_equal(tf_config_copy(&e, &e), 0);
    tf_config_done(&c);
    assert_true(tf_config_equal(&e, &d));
    assert_int_equal(tf_config_set(&e, "fill.k", "0.2", &err), 0);
    assert_false(tf_config_equal(&e, &d));
    assert_int_equal(tf_config_add_solo(&e, "Bob", "bob.c3d", &err), 0);
    assert_int_equal(tf_config_set(&e, "fill.k", "0.1", &err), 0);
    assert_true(tf_config_equal(&e, &d));
    e.solo[0].markers[0].file[0] = 'x';
    assert_false(tf_config_equal(&e, &d));

    /* A failed parse leaves its destination as it was. */
    tf_config_copy(&c, &d);
    assert_int_equal(parse("{\"ring\": {\"seconds\": 0}}", &d, &err), TF_E_RANGE);
    assert_true(tf_config_equal(&c, &d));
    assert_int_equal(parse("{\"ring\": {", &d, &err), TF_E_SYNTAX);
    assert_true(tf_config_equal(&c, &d));
    /* A successful one replaces every key, starting from the defaults. */
    assert_int_equal(parse("{\"ring\": {\"seconds\": 5}}", &d, &err), 0);
    assert_int_equal(d.ring.seconds, 5);
    assert_int_equal(d.n_solo, 0);
    assert_string_equal(d.upstream.url, "tcp://127.0.0.1:1510");
    /* A zeroed struct is a valid destination. */
    tf_config z;
    memset(&z, 0, sizeof(z));
    assert_int_equal(tf_config_copy(&z, &c), 0);
    assert_true(tf_config_equal(&z, &c));
    tf_config_done(&z);
    memset(&z, 0, sizeof(z));
    assert_int_equal(parse("{}", &z, &err), 0);
    tf_config_done(&z);
    tf_config_done(&c);
    tf_config_done(&d);
    tf_config_done(&e);
}

static void test_diff_not_live(void **state) {
    (void)state;
    tf_config a, b;
    tf_config_init(&a);
    tf_config_init(&b);
    const char *paths[8];
    assert_int_equal(tf_config_diff_not_live(&a, &b, paths, 8), 0);
    assert_int_equal(tf_config_diff(&a, &b, paths, 8), 0);
    expect_ok("{\"ring\": {\"seconds\": 30}, \"downstream\": {\"listen\": \"127.0.0.1:2000\","
              " \"max_clients\": 3}, \"control\": {\"path\": \"/tmp/x.sock\"},"
              " \"upstream\": {\"url\": \"tcp://10.0.0.1:1510\"}, \"fill\": {\"k\": 1},"
              " \"solo\": {\"A\": {\"file\": \"a.trc\"}}}",
              &b);
    assert_int_equal(tf_config_diff_not_live(&a, &b, paths, 8), 3);
    assert_string_equal(paths[0], "downstream.listen");
    assert_string_equal(paths[1], "control.path");
    assert_string_equal(paths[2], "ring.seconds");
    /* The count is the whole count even when the array is short. */
    paths[1] = NULL;
    assert_int_equal(tf_config_diff_not_live(&a, &b, paths, 1), 3);
    assert_string_equal(paths[0], "downstream.listen");
    assert_null(paths[1]);
    assert_int_equal(tf_config_diff_not_live(&a, &b, NULL, 0), 3);
    assert_int_equal(tf_config_diff(&a, &b, paths, 8), 7);
    assert_string_equal(paths[0], "upstream.url");
    assert_string_equal(paths[2], "downstream.max_clients");
    assert_string_equal(paths[6], "solo");
    /* A reload keeps the running values of those keys, and takes the live ones. */
    tf_config kept;
    tf_config_init(&kept);
    assert_int_equal(tf_config_copy(&kept, &b), 0);
    assert_int_equal(tf_config_keep_not_live(&kept, &a), 0);
    assert_int_equal(tf_config_diff_not_live(&a, &kept, paths, 8), 0);
    assert_int_equal(kept.ring.seconds, 120);
    assert_string_equal(kept.control.path, "");
    assert_string_equal(kept.downstream.listen, "127.0.0.1:1511");
    assert_int_equal(kept.downstream.max_clients, 3);
    assert_true(kept.fill.k == 1.0);
    assert_int_equal(kept.n_solo, 1);
    assert_int_equal(tf_config_diff(&b, &kept, paths, 8), 3);
    assert_int_equal(tf_config_keep_not_live(&kept, &kept), 0);
    tf_config_done(&kept);
    /* Only live keys changed: nothing needs a restart. */
    expect_ok("{\"upstream\": {\"url\": \"tcp://10.0.0.1:1510\"}, \"fill\": {\"k\": 1}}", &b);
    assert_int_equal(tf_config_diff_not_live(&a, &b, paths, 8), 0);
    assert_int_equal(tf_config_diff(&a, &b, paths, 8), 2);
    expect_ok("{\"relay\": {\"enabled\": true, \"request_port\": 0}, \"ring\": {\"rate_hz\": 240}}",
              &b);
    assert_int_equal(tf_config_diff_not_live(&a, &b, paths, 8), 3);
    assert_string_equal(paths[0], "relay.enabled");
    assert_string_equal(paths[1], "relay.request_port");
    assert_string_equal(paths[2], "ring.rate_hz");
    tf_config_done(&a);
    tf_config_done(&b);
}

static void test_size_cap(void **state) {
    (void)state;
    /* A valid object padded with spaces: only its size can make it fail. */
    size_t n = TF_CONFIG_MAX_FILE + 1;
    char *text = malloc(n);
    assert_non_null(text);
    memset(text, ' ', n);
    memcpy(text, "{\"ring\": {\"seconds\": 5}}", 24);
    tf_config c;
    tf_config_err err;
    tf_config_init(&c);
    assert_int_equal(tf_config_parse(&c, text, n, "big.json", &err), TF_E_TOO_LARGE);
    assert_int_equal(err.code, TF_E_TOO_LARGE);
    assert_string_equal(err.msg, "big.json: the file is 1048577 bytes, more than the limit of "
                                 "1048576");
    assert_int_equal(c.ring.seconds, 120);
    assert_int_equal(tf_config_parse(&c, text, n - 1, "big.json", &err), 0);
    assert_int_equal(c.ring.seconds, 5);
    free(text);
    tf_config_done(&c);
}

/* ---- cJSON out of memory ---- */

static long allocs_left = -1; /* -1: no limit */

static void *limited_malloc(size_t n) {
    if (allocs_left == 0)
        return NULL;
    if (allocs_left > 0)
        allocs_left--;
    return malloc(n);
}

/* Every cJSON allocation failing in turn: each path returns NULL or TF_E_NOMEM and frees
 * what it built (the sanitizer build reports any leak). */
static void test_cjson_no_memory(void **state) {
    (void)state;
    tf_config c, d;
    tf_config_err err;
    tf_config_init(&c);
    tf_config_init(&d);
    const char *text = "{\"ring\": {\"seconds\": 9}, \"solo\": {\"A\": {\"file\": \"a\","
                       " \"markers\": {\"M\": \"N\", \"O\": \"P\"}}, \"B\": {\"file\": \"b\"}}}";
    expect_ok(text, &c);
    cJSON_Hooks hooks = {limited_malloc, free};
    cJSON_InitHooks(&hooks);
    long n;
    for (n = 0;; n++) {
        allocs_left = n;
        cJSON *j = tf_config_to_json(&c);
        if (j) {
            cJSON_Delete(j);
            break;
        }
    }
    assert_true(n > 40); /* every key is a node: the loop really went through them */
    for (n = 0;; n++) {
        allocs_left = n;
        char *t = tf_config_print(&c);
        if (t) {
            free(t);
            break;
        }
    }
    for (n = 0;; n++) {
        allocs_left = n;
        int r = parse(text, &d, &err);
        if (r == 0)
            break;
        assert_int_equal(r, TF_E_NOMEM);
        assert_int_equal(d.ring.seconds, 120); /* untouched */
    }
    allocs_left = -1;
    cJSON_InitHooks(NULL);
    assert_true(tf_config_equal(&c, &d));
    tf_config_done(&c);
    tf_config_done(&d);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_defaults),
        cmocka_unit_test(test_table),
        cmocka_unit_test(test_example_is_defaults),
        cmocka_unit_test(test_bounds_every_key),
        cmocka_unit_test(test_value_messages),
        cmocka_unit_test(test_addresses),
        cmocka_unit_test(test_unknown_keys),
        cmocka_unit_test(test_syntax_errors),
        cmocka_unit_test(test_comments),
        cmocka_unit_test(test_solo),
        cmocka_unit_test(test_set),
        cmocka_unit_test(test_add_solo),
        cmocka_unit_test(test_round_trip),
        cmocka_unit_test(test_diff_not_live),
        cmocka_unit_test(test_size_cap),
        cmocka_unit_test(test_cjson_no_memory),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
