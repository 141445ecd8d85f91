/* takefill: the command-line tool. One binary, one subcommand per file, a table here. */
#include <stdio.h>
#include <string.h>

#include "cli.h"
#include "tf_version.h"

static const tf_cmd *const commands[] = {
    &tf_cmd_info, &tf_cmd_convert, &tf_cmd_replay, &tf_cmd_record,
    &tf_cmd_fill, &tf_cmd_eval, &tf_cmd_status, &tf_cmd_bench, &tf_cmd_probe,
};
#define N_COMMANDS (sizeof(commands) / sizeof(commands[0]))

static void print_overview(FILE *out) {
    fprintf(out,
            "takefill %s: fill long marker occlusions in Motion Analysis takes from a solo take\n"
            "\n"
            "usage: takefill COMMAND [ARGS...]\n"
            "       takefill help COMMAND\n"
            "       takefill --version\n"
            "\n"
            "commands:\n",
            TF_VERSION);
    for (size_t i = 0; i < N_COMMANDS; i++)
        fprintf(out, "  %-9s %s\n", commands[i]->name, commands[i]->summary);
}

static const tf_cmd *find_command(const char *name) {
    for (size_t i = 0; i < N_COMMANDS; i++)
        if (strcmp(commands[i]->name, name) == 0)
            return commands[i];
    return NULL;
}

int main(int argc, char **argv) {
    if (argc < 2) {
        print_overview(stderr);
        return TF_EXIT_USAGE;
    }
    const char *name = argv[1];
    if (strcmp(name, "--version") == 0 || strcmp(name, "version") == 0) {
        printf("takefill %s\n", TF_VERSION);
        return TF_EXIT_OK;
    }
    if (strcmp(name, "-h") == 0 || strcmp(name, "--help") == 0 ||
        (strcmp(name, "help") == 0 && argc == 2)) {
        print_overview(stdout);
        return TF_EXIT_OK;
    }
    if (strcmp(name, "help") == 0) {
        const tf_cmd *c = find_command(argv[2]);
        if (!c) {
            fprintf(stderr, "takefill help: no command '%s' (takefill help lists them)\n",
                    argv[2]);
            return TF_EXIT_USAGE;
        }
        fputs(c->usage, stdout);
        return TF_EXIT_OK;
    }
    const tf_cmd *c = find_command(name);
    if (!c) {
        fprintf(stderr, "takefill: no command '%s' (takefill help lists them)\n", name);
        return TF_EXIT_USAGE;
    }
    if (tf_cli_want_help(c, argc - 1, argv + 1))
        return TF_EXIT_OK;
    return c->run(argc - 1, argv + 1);
}
