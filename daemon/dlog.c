/* takefilld's log lines and rate limiter. */
#include "dlog.h"

#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const struct {
    const char *name;
    int prio;
} levels[] = {
#define TF_LOG_LEVEL_ROW(name, text, prio) {text, prio},
    TF_LOG_LEVEL_MAP(TF_LOG_LEVEL_ROW)
#undef TF_LOG_LEVEL_ROW
};

static const char *const groups[] = {
#define TF_LOG_GROUP_ROW(name, text) text,
    TF_LOG_GROUP_MAP(TF_LOG_GROUP_ROW)
#undef TF_LOG_GROUP_ROW
};

void tf_dlog_init(tf_dlog *l, tf_log_level level) {
    l->level = level;
    l->prefix_prio = getenv("JOURNAL_STREAM") != NULL;
}

int tf_log_level_parse(const char *name) {
    for (size_t i = 0; i < sizeof(levels) / sizeof(levels[0]); i++)
        if (strcmp(levels[i].name, name) == 0)
            return (int)i;
    return -1;
}

const char *tf_log_group_name(tf_log_group g) {
    return (size_t)g < sizeof(groups) / sizeof(groups[0]) ? groups[g] : "?";
}

static void vlog(const tf_dlog *l, tf_log_level level, tf_log_group g, uint64_t suppressed,
                 const char *fmt, va_list ap) {
    char line[1024];
    int n = 0;
    if (l->prefix_prio)
        n = snprintf(line, sizeof(line), "<%d>", levels[level].prio);
    n += snprintf(line + n, sizeof(line) - (size_t)n, "takefilld %s %s: ", levels[level].name,
                  tf_log_group_name(g));
    if (n < (int)sizeof(line))
        n += vsnprintf(line + n, sizeof(line) - (size_t)n, fmt, ap);
    if (n >= (int)sizeof(line))
        n = (int)sizeof(line) - 1;
    if (suppressed)
        n += snprintf(line + n, sizeof(line) - (size_t)n, " (%llu suppressed)",
                      (unsigned long long)suppressed);
    if (n >= (int)sizeof(line))
        n = (int)sizeof(line) - 1;
    /* One write per line so lines from a crashing process never interleave mid-line. */
    line[n] = '\n';
    fwrite(line, 1, (size_t)n + 1, stderr);
}

void tf_log(const tf_dlog *l, tf_log_level level, tf_log_group g, const char *fmt, ...) {
    if (level > l->level)
        return;
    va_list ap;
    va_start(ap, fmt);
    vlog(l, level, g, 0, fmt, ap);
    va_end(ap);
}

void tf_log_rl(const tf_dlog *l, tf_ratelimit *rl, uint64_t now_ns, tf_log_level level,
               tf_log_group g, const char *fmt, ...) {
    if (level > l->level)
        return;
    if (rl->begin_ns == 0 || now_ns - rl->begin_ns >= rl->interval_ns) {
        rl->begin_ns = now_ns ? now_ns : 1;
        rl->n = 0;
    }
    if (rl->n >= rl->burst) {
        rl->suppressed++;
        return;
    }
    rl->n++;
    uint64_t s = rl->suppressed;
    rl->suppressed = 0;
    va_list ap;
    va_start(ap, fmt);
    vlog(l, level, g, s, fmt, ap);
    va_end(ap);
}
