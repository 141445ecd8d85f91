/* Error codes shared by every layer: 0 is success, -errno is a system error, and the
 * project's own failures live in a negative range of their own below -1000. */
#ifndef TF_ERROR_H
#define TF_ERROR_H

/* X(name, value, text). The names reach logs and status JSON through tf_error_name(), so
 * they never drift from the code. */
#define TF_ERROR_MAP(X)                                                              \
    X(TF_E_TRUNCATED, -1001, "input ends before the field it announces")            \
    X(TF_E_COUNT, -1002, "count does not fit the bytes that remain")                \
    X(TF_E_BODIES, -1003, "more bodies than the limit (100)")                        \
    X(TF_E_MARKERS, -1004, "more markers in a body than the limit (1000)")           \
    X(TF_E_STRING, -1005, "string not terminated inside the payload")                \
    X(TF_E_NAME_LONG, -1006, "name longer than the limit")                           \
    X(TF_E_MAGIC, -1007, "bad magic")                                                \
    X(TF_E_VERSION, -1008, "unsupported version")                                    \
    X(TF_E_TOO_LARGE, -1009, "payload larger than the receiver's limit")             \
    X(TF_E_TRAILING, -1010, "bytes left over after the last field")                  \
    X(TF_E_TAG, -1011, "malformed tagged block")                                     \
    X(TF_E_TYPE, -1012, "unexpected packet type")                                    \
    X(TF_E_NOMEM, -1013, "out of memory")                                            \
    X(TF_E_SYNTAX, -1014, "syntax error")                                            \
    X(TF_E_UNSUPPORTED, -1015, "unsupported file variant")                           \
    X(TF_E_RANGE, -1016, "value out of range")                                       \
    X(TF_E_NOSPACE, -1017, "output buffer too small")                                \
    X(TF_E_ARG, -1018, "invalid argument")                                           \
    X(TF_E_NOTFOUND, -1019, "not found")                                             \
    X(TF_E_FULL, -1020, "queue full")

enum tf_error {
#define TF_ERROR_ENUM(name, value, text) name = value,
    TF_ERROR_MAP(TF_ERROR_ENUM)
#undef TF_ERROR_ENUM
};

/* A human sentence for any code: one of ours, or -errno. Never NULL. */
const char *tf_strerror(int code);
/* The enum's name ("TF_E_COUNT") for ours, "errno" for system errors, "ok" for 0. */
const char *tf_error_name(int code);

#endif
