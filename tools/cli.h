/* Shared pieces of the takefill command: the subcommand table and small helpers for files,
 * takes and addresses. Only tools/ and daemon/ do I/O. */
#ifndef TF_CLI_H
#define TF_CLI_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "tf_take.h"

typedef struct tf_cmd {
    const char *name;
    int (*run)(int argc, char **argv); /* argv[0] is the command name */
    const char *summary;               /* one line for `takefill help` */
    const char *usage;                 /* the whole help text for `takefill help NAME` */
} tf_cmd;

extern const tf_cmd tf_cmd_info, tf_cmd_convert, tf_cmd_replay, tf_cmd_record, tf_cmd_bench,
    tf_cmd_fill, tf_cmd_eval, tf_cmd_status, tf_cmd_probe;

/* `takefill bench match` (tools/bench_match.c): argv[0] is "match". */
int tf_bench_match(int argc, char **argv);
extern const char tf_bench_match_usage[];

/* Exit codes: 0 success, 1 failure at run time, 2 bad usage. */
enum { TF_EXIT_OK = 0, TF_EXIT_FAIL = 1, TF_EXIT_USAGE = 2 };

/* Prints "takefill CMD: <message>" on stderr. */
void tf_cli_error(const char *cmd, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
/* When argv holds -h or --help, prints the command's usage and returns 1. */
int tf_cli_want_help(const tf_cmd *cmd, int argc, char **argv);

/* "--name VALUE" or "--name=VALUE" at argv[*i]: returns the value and advances *i past it.
 * NULL when argv[*i] is not that option, or, with *ret_err set and a message printed, when
 * the value is missing. */
const char *tf_cli_opt_value(const char *cmd, int argc, char **argv, int *i, const char *name,
                             bool *ret_err);

/* Whole file into memory; 0 or -errno. */
int tf_cli_read_file(const char *path, uint8_t **ret_data, size_t *ret_len);
/* Atomic write: path.tmp then rename. 0 or -errno. */
int tf_cli_write_file(const char *path, const void *data, size_t len);
/* Reads a TRC or C3D take; on failure prints "PATH:LINE: ..." or "PATH: byte N: ..." with
 * the command's name and returns a negative code. */
int tf_cli_load_take(const char *cmd, const char *path, tf_take *ret);
/* Writes a take as TRC or C3D by the extension of path; prints its own error. */
int tf_cli_save_take(const char *cmd, const char *path, const tf_take *t);
/* The file name without directories and extension, into out. */
void tf_cli_stem(const char *path, char *out, size_t cap);
/* "HOST:PORT" (PORT 0..65535; "[::1]:P" for IPv6). 0 or TF_E_ARG. */
int tf_cli_parse_hostport(const char *s, char *host, size_t host_cap, int *ret_port);
/* The clients' shared options: --connect HOST:PORT (port 1..65535) and --channel
 * live|corrected (0 / 1). 0, or the error printed as `takefill CMD: ...` and TF_E_ARG. */
int tf_cli_parse_connect(const char *cmd, const char *v, char *host, size_t host_cap,
                         int *ret_port);
int tf_cli_parse_channel(const char *cmd, const char *v, uint32_t *ret_channel);
/* Strict number parsing: the whole string must be a number within [lo, hi]. */
int tf_cli_parse_double(const char *s, double lo, double hi, double *ret);
int tf_cli_parse_long(const char *s, long lo, long hi, long *ret);

#endif
