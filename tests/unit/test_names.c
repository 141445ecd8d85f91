/* Names written in two places must agree: config/ cannot include core/, so the fill method
 * names the config accepts are a second list; this test ties it to TF_FILL_METHOD_MAP. */
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <setjmp.h>
#include <cmocka.h>

#include "tf_config.h"
#include "tf_fill.h"

static void test_config_accepts_every_fill_method(void **state) {
    (void)state;
    for (int m = 0; m < TF_FILL_N_METHODS; m++) {
        tf_config c;
        tf_config_init(&c);
        tf_config_defaults(&c);
        tf_config_err err;
        const char *name = tf_fill_method_name((tf_fill_method)m);
        assert_int_equal(tf_config_set(&c, "fill.method", name, &err), 0);
        assert_string_equal(c.fill.method, name);
        tf_config_done(&c);
    }
}

static void test_config_refuses_other_methods(void **state) {
    (void)state;
    tf_config c;
    tf_config_init(&c);
    tf_config_defaults(&c);
    tf_config_err err;
    assert_true(tf_config_set(&c, "fill.method", "fast", &err) < 0);
    tf_config_done(&c);
}

static void test_config_default_method_is_a_fill_method(void **state) {
    (void)state;
    tf_config c;
    tf_config_init(&c);
    tf_config_defaults(&c);
    tf_fill_method m;
    assert_int_equal(tf_fill_method_parse(c.fill.method, &m), 0);
    assert_int_equal(m, TF_FILL_AUTO);
    tf_config_done(&c);
}

int main(void) {
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_config_accepts_every_fill_method),
        cmocka_unit_test(test_config_refuses_other_methods),
        cmocka_unit_test(test_config_default_method_is_a_fill_method),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
