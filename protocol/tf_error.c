/* tf_strerror() and tf_error_name(), generated from TF_ERROR_MAP. */
#include "tf_error.h"

#include <string.h>

const char *tf_strerror(int code) {
    switch (code) {
    case 0:
        return "success";
#define TF_ERROR_TEXT(name, value, text) \
    case value:                          \
        return text;
        TF_ERROR_MAP(TF_ERROR_TEXT)
#undef TF_ERROR_TEXT
    default:
        break;
    }
    if (code < 0 && code > -1000)
        return strerror(-code);
    return "unknown error";
}

const char *tf_error_name(int code) {
    switch (code) {
    case 0:
        return "ok";
#define TF_ERROR_NAME(name, value, text) \
    case value:                          \
        return #name;
        TF_ERROR_MAP(TF_ERROR_NAME)
#undef TF_ERROR_NAME
    default:
        return "errno";
    }
}
