/* takefilld's entry point: options, config, the start-up ladder, signals, sd_notify and the
 * watchdog, and one cleanup path in reverse order. */
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "daemon.h"
#include "tf_error.h"
#include "tf_version.h"

enum { EXIT_OK = 0, EXIT_FAIL = 1, EXIT_USAGE = 2 };

static const char usage[] =
    "usage: takefilld [--config FILE] [--upstream tcp://HOST:PORT | sdk2://HOST[:REQUEST_PORT]]\n"
    "                 [--listen HOST:PORT] [--control PATH] [--solo BODY=FILE]...\n"
    "                 [--log-level error|warn|info|debug]\n"
    "       takefilld --check-config FILE\n"
    "       takefilld [--config FILE] [flags] --print-config\n"
    "\n"
    "The takefill daemon: takes a marker stream from a takefill server (tcp://) or a Cortex\n"
    "host (sdk2://), keeps the last seconds of every body in a ring, detects marker gaps,\n"
    "and serves the frames to TCP clients of takefill's native framing (and, when enabled,\n"
    "to stock Cortex SDK clients over SDK2 UDP). A Unix control socket answers status,\n"
    "spans, clients, config and reload requests (takefill status).\n"
    "\n"
    "options:\n"
    "  --config FILE          takefill.json (see config/takefill.example.json); without it\n"
    "                         every key has its default\n"
    "  --upstream URL         upstream.url: tcp://HOST:PORT or sdk2://IPv4[:REQUEST_PORT]\n"
    "  --listen HOST:PORT     downstream.listen (default 127.0.0.1:1511; port 0 = a free one)\n"
    "  --control PATH         control.path (default $RUNTIME_DIRECTORY/takefilld.sock, else\n"
    "                         /run/takefill/takefilld.sock)\n"
    "  --solo BODY=FILE       a solo take for BODY (repeatable)\n"
    "  --log-level LEVEL      log.level\n"
    "  --check-config FILE    validate FILE and exit 0 (valid) or 1 (the error, with its\n"
    "                         line, column and JSON path)\n"
    "  --print-config         print the effective config (file and flags) as JSON and exit\n"
    "  --help, --version\n"
    "\n"
    "Flags override the file, also after a reload. Once its listeners are bound it prints\n"
    "\"listening tcp HOST:PORT\" and \"control PATH\" on stdout (and \"relay HOST:PORT group\n"
    "ADDR:PORT\" with the relay on). SIGHUP reloads the config file (keys that cannot change\n"
    "live keep their value until a restart); SIGTERM or SIGINT stops it (exit 0). Under\n"
    "systemd it speaks the notify protocol (READY, STATUS, WATCHDOG, STOPPING).\n";

typedef struct main_opts {
    const char *config;
    const char *check;
    bool print_config, help, version;
    tf_override *ov;
    size_t n_ov;
} main_opts;

/* Loop-turn accounting for the watchdog: one daemon per process. */
static struct {
    uv_check_t turn;
    bool handles;           /* signals, watchdog timer and turn are initialised */
    uint64_t pinged_progress;
    uint64_t watchdog_ms;
} m;

/* ---- options ---- */

/* "--name VALUE" or "--name=VALUE" at argv[*i]; NULL when argv[*i] is another option. */
static const char *opt_value(int argc, char **argv, int *i, const char *name, bool *ret_err) {
    const char *a = argv[*i];
    size_t n = strlen(name);
    if (strncmp(a, name, n) != 0)
        return NULL;
    if (a[n] == '=')
        return a + n + 1;
    if (a[n] != '\0')
        return NULL;
    if (*i + 1 >= argc) {
        fprintf(stderr, "takefilld: %s needs a value (takefilld --help)\n", name);
        *ret_err = true;
        return NULL;
    }
    return argv[++*i];
}

static int parse_args(int argc, char **argv, main_opts *o) {
    static const struct {
        const char *flag, *path;
    } keyed[] = {
        {"--upstream", "upstream.url"}, {"--listen", "downstream.listen"},
        {"--control", "control.path"},  {"--solo", "solo"},
        {"--log-level", "log.level"},
    };
    memset(o, 0, sizeof(*o));
    o->ov = calloc((size_t)argc + 1, sizeof(*o->ov));
    if (!o->ov) {
        fprintf(stderr, "takefilld: out of memory\n");
        return TF_E_NOMEM;
    }
    for (int i = 1; i < argc; i++) {
        bool err = false, matched = false;
        const char *v;
        for (size_t k = 0; k < sizeof(keyed) / sizeof(keyed[0]) && !matched && !err; k++) {
            if ((v = opt_value(argc, argv, &i, keyed[k].flag, &err))) {
                o->ov[o->n_ov].path = keyed[k].path;
                o->ov[o->n_ov].value = v;
                o->n_ov++;
                matched = true;
            }
        }
        if (!matched && !err && (v = opt_value(argc, argv, &i, "--config", &err))) {
            o->config = v;
            matched = true;
        }
        if (!matched && !err && (v = opt_value(argc, argv, &i, "--check-config", &err))) {
            o->check = v;
            matched = true;
        }
        if (err)
            return TF_E_ARG;
        if (matched)
            continue;
        const char *a = argv[i];
        if (strcmp(a, "--print-config") == 0) {
            o->print_config = true;
        } else if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            o->help = true;
        } else if (strcmp(a, "--version") == 0) {
            o->version = true;
        } else {
            fprintf(stderr, "takefilld: unknown argument %s (takefilld --help)\n", a);
            return TF_E_ARG;
        }
    }
    return 0;
}

static int check_config(const char *path) {
    tf_config c;
    tf_config_init(&c);
    tf_config_err err;
    int r = tf_daemon_load_config(NULL, path, &c, &err);
    tf_config_done(&c);
    if (r < 0) {
        fprintf(stderr, "takefilld: %s\n", err.msg);
        return EXIT_FAIL;
    }
    printf("%s: ok\n", path);
    return EXIT_OK;
}

/* ---- stopping ---- */

static void up_done(tf_daemon *d) { d->up = NULL; }
static void down_done(tf_daemon *d) { d->down = NULL; }
static void relay_done(tf_daemon *d) { d->relay = NULL; }
static void ctl_done(tf_daemon *d) { d->ctl = NULL; }
static void filler_done(tf_daemon *d) { d->filler = NULL; }

static void close_if_open(uv_handle_t *h) {
    if (!uv_is_closing(h))
        uv_close(h, NULL);
}

/* Closes whatever is running, newest first; uv_run returns once every handle is gone.
 * Safe to call twice (a second signal, or the cleanup after a signal). */
static void stop_all(tf_daemon *d) {
    if (m.handles) {
        m.handles = false;
        close_if_open((uv_handle_t *)&d->sig_hup);
        close_if_open((uv_handle_t *)&d->sig_term);
        close_if_open((uv_handle_t *)&d->sig_int);
        close_if_open((uv_handle_t *)&d->watchdog);
        close_if_open((uv_handle_t *)&m.turn);
    }
    if (d->up)
        tf_upstream_close(d->up, up_done);
    /* Before downstream and the relay: its held frames go out to them first. */
    if (d->filler)
        tf_filler_close(d->filler, filler_done);
    if (d->relay)
        tf_relay_close(d->relay, relay_done);
    if (d->ctl)
        tf_control_close(d->ctl, ctl_done);
    if (d->down)
        tf_downstream_close(d->down, down_done);
}

static void on_stop_signal(uv_signal_t *s, int signum) {
    tf_daemon *d = s->data;
    if (d->stopping)
        return;
    d->stopping = true;
    tf_notify("STOPPING=1");
    tf_log(&d->log, TF_LOG_INFO, TF_LG_MAIN, "%s: stopping", signum == SIGINT ? "SIGINT" : "SIGTERM");
    stop_all(d);
}

static void on_hup(uv_signal_t *s, int signum) {
    tf_daemon *d = s->data;
    char why[1024];
    tf_notify("RELOADING=1");
    /* tf_daemon_reload logs the outcome and names the keys that need a restart. */
    int r = tf_daemon_reload(d, why, sizeof(why));
    char msg[1100];
    snprintf(msg, sizeof(msg), "READY=1\nSTATUS=%s", r == 0 ? "config reloaded" : why);
    tf_notify(msg);
}

/* ---- the watchdog ---- */

static void on_turn(uv_check_t *h) {
    tf_daemon *d = h->data;
    d->loop_progress++;
}

/* Pings only when the loop has turned since the last ping: a loop stuck in a callback never
 * gets here, and one that stopped turning for another reason gets no ping either. */
static void on_watchdog(uv_timer_t *t) {
    tf_daemon *d = t->data;
    if (d->loop_progress == m.pinged_progress) {
        tf_log(&d->log, TF_LOG_WARN, TF_LG_MAIN, "the loop made no progress: no watchdog ping");
        return;
    }
    m.pinged_progress = d->loop_progress;
    tf_notify("WATCHDOG=1");
}

/* ---- start-up ---- */

static const char *err_text(int r) { return r > -1000 ? uv_strerror(r) : tf_strerror(r); }

static int start_handles(tf_daemon *d) {
    uv_signal_init(d->loop, &d->sig_hup);
    uv_signal_init(d->loop, &d->sig_term);
    uv_signal_init(d->loop, &d->sig_int);
    uv_timer_init(d->loop, &d->watchdog);
    uv_check_init(d->loop, &m.turn);
    m.handles = true;
    d->sig_hup.data = d->sig_term.data = d->sig_int.data = d->watchdog.data = m.turn.data = d;
    int r = uv_signal_start(&d->sig_hup, on_hup, SIGHUP);
    if (r == 0)
        r = uv_signal_start(&d->sig_term, on_stop_signal, SIGTERM);
    if (r == 0)
        r = uv_signal_start(&d->sig_int, on_stop_signal, SIGINT);
    if (r == 0)
        r = uv_check_start(&m.turn, on_turn);
    uint64_t usec = tf_notify_watchdog_usec();
    if (r == 0 && usec) {
        /* Half the interval, as sd_watchdog_enabled(3) advises. */
        m.watchdog_ms = usec / 2000 ? usec / 2000 : 1;
        r = uv_timer_start(&d->watchdog, on_watchdog, m.watchdog_ms, m.watchdog_ms);
    }
    return r;
}

static void print_listeners(tf_daemon *d) {
    char a[128];
    tf_net_format(tf_downstream_addr(d->down), a, sizeof(a));
    printf("listening tcp %s\n", a);
    printf("control %s\n", tf_control_path(d->ctl));
    if (d->relay) {
        /* The relay's own status names its bound address and group. */
        cJSON *st = tf_relay_status(d->relay);
        const cJSON *addr = cJSON_GetObjectItemCaseSensitive(st, "address");
        const cJSON *group = cJSON_GetObjectItemCaseSensitive(st, "group");
        printf("relay %s group %s\n", cJSON_IsString(addr) ? addr->valuestring : "?",
               cJSON_IsString(group) ? group->valuestring : d->cfg.relay.group);
        cJSON_Delete(st);
    }
    fflush(stdout);
    tf_log(&d->log, TF_LOG_INFO, TF_LG_MAIN, "takefilld %s: downstream %s, control %s, upstream %s",
           TF_VERSION, a, tf_control_path(d->ctl), d->cfg.upstream.url);
}

int main(int argc, char **argv) {
    int code = EXIT_USAGE;
    main_opts o;
    uv_loop_t loop;
    tf_daemon *d = NULL;
    int r;
    if (parse_args(argc, argv, &o) < 0)
        goto out_opts;
    code = EXIT_OK;
    if (o.help) {
        fputs(usage, stdout);
        goto out_opts;
    }
    if (o.version) {
        printf("takefilld %s\n", TF_VERSION);
        goto out_opts;
    }
    if (o.check) {
        code = check_config(o.check);
        goto out_opts;
    }
    code = EXIT_FAIL;
    if (uv_loop_init(&loop) < 0)
        goto out_opts;
    d = calloc(1, sizeof(*d));
    if (!d) {
        fprintf(stderr, "takefilld: out of memory\n");
        goto out_loop;
    }
    tf_daemon_init(d, &loop);
    d->overrides = o.ov;
    d->n_overrides = o.n_ov;
    if (o.config && !(d->config_path = strdup(o.config)))
        goto out_daemon;
    tf_config_err err;
    if (tf_daemon_load_config(d, d->config_path, &d->cfg, &err) < 0) {
        fprintf(stderr, "takefilld: %s%s\n", err.line == 0 && o.n_ov ? "command line: " : "",
                err.msg);
        goto out_daemon;
    }
    if (o.print_config) {
        char *text = tf_config_print(&d->cfg);
        if (text) {
            fputs(text, stdout);
            free(text);
            code = EXIT_OK;
        }
        goto out_daemon;
    }
    int level = tf_log_level_parse(d->cfg.log.level);
    if (level >= 0)
        d->log.level = (tf_log_level)level;
    /* A client that vanishes mid-write must cost an EPIPE, not the process. */
    signal(SIGPIPE, SIG_IGN);

    if ((r = tf_upstream_new(d, &d->up)) < 0 || (r = tf_downstream_new(d, &d->down)) < 0 ||
        (r = tf_filler_new(d, &d->filler)) < 0 ||
        (d->cfg.relay.enabled && (r = tf_relay_new(d, &d->relay)) < 0) ||
        (r = tf_control_new(d, &d->ctl)) < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_MAIN, "setting up: %s", err_text(r));
        goto out_modules;
    }
    if ((r = tf_downstream_start(d->down)) < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_MAIN, "listening on %s: %s",
               d->cfg.downstream.listen, err_text(r));
        goto out_modules;
    }
    if ((r = tf_control_start(d->ctl)) < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_MAIN, "control socket: %s", err_text(r));
        goto out_modules;
    }
    if (d->relay && (r = tf_relay_start(d->relay)) < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_MAIN, "relay on %s:%u: %s", d->cfg.relay.interface,
               (unsigned)d->cfg.relay.request_port, err_text(r));
        goto out_modules;
    }
    if ((r = start_handles(d)) < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_MAIN, "signals and timers: %s", err_text(r));
        goto out_modules;
    }
    print_listeners(d);
    tf_notify("READY=1\nSTATUS=listening; upstream connecting");
    if ((r = tf_upstream_start(d->up)) < 0) {
        tf_log(&d->log, TF_LOG_ERROR, TF_LG_MAIN, "upstream: %s", err_text(r));
        goto out_modules;
    }
    code = EXIT_OK;
    uv_run(&loop, UV_RUN_DEFAULT);
    tf_log(&d->log, TF_LOG_INFO, TF_LG_MAIN, "stopped: %llu frames in, %llu released",
           (unsigned long long)d->counters.frames_in, (unsigned long long)d->counters.frames_live);
out_modules:
    /* Every module closes its handles; the loop runs until their close callbacks have. */
    stop_all(d);
    uv_run(&loop, UV_RUN_DEFAULT);
out_daemon:
    tf_daemon_done(d);
    free(d);
out_loop:
    if (uv_loop_close(&loop) == UV_EBUSY) {
        uv_run(&loop, UV_RUN_DEFAULT);
        uv_loop_close(&loop);
    }
out_opts:
    free(o.ov);
    return code;
}
