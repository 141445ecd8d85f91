/* takefilld's log: levels and groups to stderr (journald picks it up), and a rate limiter
 * for anything that can happen per frame: at 120 Hz one unguarded line is 432,000 an hour. */
#ifndef TF_DLOG_H
#define TF_DLOG_H

#include <stdbool.h>
#include <stdint.h>

#define TF_LOG_LEVEL_MAP(X) X(ERROR, "error", 3) X(WARN, "warn", 4) X(INFO, "info", 6) X(DEBUG, "debug", 7)
typedef enum tf_log_level {
#define TF_LOG_LEVEL_ENUM(name, text, prio) TF_LOG_##name,
    TF_LOG_LEVEL_MAP(TF_LOG_LEVEL_ENUM)
#undef TF_LOG_LEVEL_ENUM
} tf_log_level;

#define TF_LOG_GROUP_MAP(X) X(MAIN, "main") X(UPSTREAM, "upstream") X(SPANS, "spans") \
    X(MATCH, "match") X(FANOUT, "fanout") X(RELAY, "relay") X(CTL, "ctl")
typedef enum tf_log_group {
#define TF_LOG_GROUP_ENUM(name, text) TF_LG_##name,
    TF_LOG_GROUP_MAP(TF_LOG_GROUP_ENUM)
#undef TF_LOG_GROUP_ENUM
} tf_log_group;

typedef struct tf_dlog {
    tf_log_level level;
    bool prefix_prio; /* "<N>" syslog priority prefixes, for journald (JOURNAL_STREAM set) */
} tf_dlog;

/* At most `burst` lines per `interval_ns`; the first line after a quiet interval says how
 * many were suppressed. */
typedef struct tf_ratelimit {
    uint64_t interval_ns;
    uint32_t burst;
    uint64_t begin_ns;
    uint32_t n;
    uint64_t suppressed;
} tf_ratelimit;
#define TF_RATELIMIT_INIT(interval_ns, burst) {(interval_ns), (burst), 0, 0, 0}

void tf_dlog_init(tf_dlog *l, tf_log_level level);
/* "error", "warn", "info", "debug" -> level; -1 when unknown. */
int tf_log_level_parse(const char *name);
const char *tf_log_group_name(tf_log_group g);
void tf_log(const tf_dlog *l, tf_log_level level, tf_log_group g, const char *fmt, ...)
    __attribute__((format(printf, 4, 5)));
/* The same through a limiter; now_ns from uv_hrtime(). */
void tf_log_rl(const tf_dlog *l, tf_ratelimit *rl, uint64_t now_ns, tf_log_level level,
               tf_log_group g, const char *fmt, ...) __attribute__((format(printf, 6, 7)));

#endif
