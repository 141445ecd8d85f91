/* Helpers shared by the takefill subcommands. */
#include "cli.h"

#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <unistd.h>

#include "tf_error.h"

void tf_cli_error(const char *cmd, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fprintf(stderr, "takefill %s: ", cmd);
    vfprintf(stderr, fmt, ap);
    fputc('\n', stderr);
    va_end(ap);
}

int tf_cli_want_help(const tf_cmd *cmd, int argc, char **argv) {
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--") == 0)
            break;
        if (strcmp(argv[i], "-h") == 0 || strcmp(argv[i], "--help") == 0) {
            fputs(cmd->usage, stdout);
            return 1;
        }
    }
    return 0;
}

const char *tf_cli_opt_value(const char *cmd, int argc, char **argv, int *i, const char *name,
                             bool *ret_err) {
    size_t n = strlen(name);
    const char *a = argv[*i];
    if (strncmp(a, name, n) != 0)
        return NULL;
    if (a[n] == '=')
        return a + n + 1;
    if (a[n] != '\0')
        return NULL;
    if (*i + 1 >= argc) {
        tf_cli_error(cmd, "%s needs a value", name);
        *ret_err = true;
        return NULL;
    }
    return argv[++*i];
}

int tf_cli_read_file(const char *path, uint8_t **ret_data, size_t *ret_len) {
    FILE *f = fopen(path, "rb");
    if (!f)
        return -errno;
    uint8_t *buf = NULL;
    size_t len = 0, cap = 0;
    int r = 0;
    for (;;) {
        if (len == cap) {
            size_t ncap = cap ? cap * 2 : 1 << 16;
            uint8_t *p = realloc(buf, ncap);
            if (!p) {
                r = -ENOMEM;
                break;
            }
            buf = p;
            cap = ncap;
        }
        size_t n = fread(buf + len, 1, cap - len, f);
        len += n;
        if (n == 0) {
            if (ferror(f))
                r = -EIO;
            break;
        }
    }
    fclose(f);
    if (r < 0) {
        free(buf);
        return r;
    }
    *ret_data = buf;
    *ret_len = len;
    return 0;
}

int tf_cli_write_file(const char *path, const void *data, size_t len) {
    char tmp[PATH_MAX];
    if ((size_t)snprintf(tmp, sizeof(tmp), "%s.tmp", path) >= sizeof(tmp))
        return -ENAMETOOLONG;
    int fd = open(tmp, O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (fd < 0)
        return -errno;
    const uint8_t *p = data;
    while (len > 0) {
        ssize_t n = write(fd, p, len);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0) {
            int e = -errno;
            close(fd);
            unlink(tmp);
            return e;
        }
        p += n;
        len -= (size_t)n;
    }
    if (close(fd) != 0 || rename(tmp, path) != 0) {
        int e = -errno;
        unlink(tmp);
        return e;
    }
    return 0;
}

void tf_cli_stem(const char *path, char *out, size_t cap) {
    const char *base = strrchr(path, '/');
    base = base ? base + 1 : path;
    const char *dot = strrchr(base, '.');
    size_t n = dot && dot != base ? (size_t)(dot - base) : strlen(base);
    if (n >= cap)
        n = cap - 1;
    memcpy(out, base, n);
    out[n] = '\0';
}

int tf_cli_load_take(const char *cmd, const char *path, tf_take *ret) {
    uint8_t *data;
    size_t len;
    int r = tf_cli_read_file(path, &data, &len);
    if (r < 0) {
        tf_cli_error(cmd, "%s: %s", path, tf_strerror(r));
        return r;
    }
    tf_parse_err err = {0};
    r = tf_take_read(ret, data, len, path, &err);
    free(data);
    if (r < 0) {
        const char *msg = err.msg[0] ? err.msg : tf_strerror(r);
        if (err.line > 0)
            tf_cli_error(cmd, "%s:%ld: %s", path, err.line, msg);
        else if (err.offset >= 0)
            tf_cli_error(cmd, "%s: byte %ld: %s", path, err.offset, msg);
        else
            tf_cli_error(cmd, "%s: %s", path, msg);
    }
    return r;
}

static int has_ext(const char *path, const char *ext) {
    size_t n = strlen(path), e = strlen(ext);
    return n > e && strcasecmp(path + n - e, ext) == 0;
}

int tf_cli_save_take(const char *cmd, const char *path, const tf_take *t) {
    tf_buf out;
    tf_buf_init(&out);
    int r;
    if (has_ext(path, ".trc")) {
        const char *base = strrchr(path, '/');
        r = tf_trc_write(t, base ? base + 1 : path, &out);
    } else if (has_ext(path, ".c3d")) {
        r = tf_c3d_write(t, &out);
    } else {
        tf_cli_error(cmd, "%s: unknown extension (use .trc or .c3d)", path);
        return TF_E_ARG;
    }
    if (r == 0)
        r = tf_cli_write_file(path, out.data, out.len);
    if (r < 0)
        tf_cli_error(cmd, "%s: %s", path, tf_strerror(r));
    tf_buf_done(&out);
    return r;
}

int tf_cli_parse_long(const char *s, long lo, long hi, long *ret) {
    if (!s || !*s)
        return TF_E_ARG;
    char *end;
    errno = 0;
    long v = strtol(s, &end, 10);
    if (errno || *end || v < lo || v > hi)
        return TF_E_ARG;
    *ret = v;
    return 0;
}

int tf_cli_parse_double(const char *s, double lo, double hi, double *ret) {
    if (!s || !*s)
        return TF_E_ARG;
    char *end;
    errno = 0;
    double v = strtod(s, &end);
    if (errno || *end || !(v >= lo && v <= hi))
        return TF_E_ARG;
    *ret = v;
    return 0;
}

int tf_cli_parse_hostport(const char *s, char *host, size_t host_cap, int *ret_port) {
    const char *colon;
    const char *h = s;
    size_t hlen;
    if (s[0] == '[') {
        const char *close = strchr(s, ']');
        if (!close || close[1] != ':')
            return TF_E_ARG;
        h = s + 1;
        hlen = (size_t)(close - h);
        colon = close + 1;
    } else {
        colon = strrchr(s, ':');
        if (!colon)
            return TF_E_ARG;
        hlen = (size_t)(colon - s);
    }
    long port;
    if (hlen == 0 || hlen >= host_cap || tf_cli_parse_long(colon + 1, 0, 65535, &port) < 0)
        return TF_E_ARG;
    memcpy(host, h, hlen);
    host[hlen] = '\0';
    *ret_port = (int)port;
    return 0;
}

int tf_cli_parse_connect(const char *cmd, const char *v, char *host, size_t host_cap,
                         int *ret_port) {
    int port = 0;
    if (tf_cli_parse_hostport(v, host, host_cap, &port) < 0 || port == 0) {
        tf_cli_error(cmd, "--connect %s: expected HOST:PORT", v);
        return TF_E_ARG;
    }
    *ret_port = port;
    return 0;
}

int tf_cli_parse_channel(const char *cmd, const char *v, uint32_t *ret_channel) {
    if (strcmp(v, "live") == 0 || strcmp(v, "corrected") == 0) {
        *ret_channel = v[0] == 'c';
        return 0;
    }
    tf_cli_error(cmd, "--channel %s: expected live or corrected", v);
    return TF_E_ARG;
}
