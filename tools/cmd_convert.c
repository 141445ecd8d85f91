/* takefill convert: TRC <-> C3D by extension, with optional cutting and decimation. */
#include <getopt.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cli.h"
#include "tf_error.h"

static const char usage[] =
    "usage: takefill convert IN OUT [--frames A:B] [--every N]\n"
    "\n"
    "Writes the take IN to OUT; the format of each follows its extension (.trc or .c3d).\n"
    "Missing markers stay missing (blank fields in TRC, residual -1 in C3D).\n"
    "\n"
    "  --frames A:B  keep rows A to B-1 (0-based row indices; A or B may be left out:\n"
    "                '100:' from row 100 to the end, ':500' the first 500 rows)\n"
    "  --every N     keep every N-th of those rows (the rate becomes rate/N)\n"
    "  -h, --help\n";

static int parse_range(const char *s, uint32_t n_frames, uint32_t *from, uint32_t *to) {
    const char *colon = strchr(s, ':');
    if (!colon)
        return TF_E_ARG;
    char a[32] = "", b[32] = "";
    size_t la = (size_t)(colon - s), lb = strlen(colon + 1);
    if (la >= sizeof(a) || lb >= sizeof(b))
        return TF_E_ARG;
    memcpy(a, s, la);
    memcpy(b, colon + 1, lb + 1);
    long va = 0, vb = n_frames;
    if (*a && tf_cli_parse_long(a, 0, n_frames, &va) < 0)
        return TF_E_ARG;
    if (*b && tf_cli_parse_long(b, 0, n_frames, &vb) < 0)
        return TF_E_ARG;
    if (va >= vb)
        return TF_E_ARG;
    *from = (uint32_t)va;
    *to = (uint32_t)vb;
    return 0;
}

static int run(int argc, char **argv) {
    static const struct option opts[] = {
        {"frames", required_argument, NULL, 'f'}, {"every", required_argument, NULL, 'e'}, {0}};
    const char *range = NULL;
    long every = 1;
    int c;
    optind = 1;
    while ((c = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        if (c == 'f') {
            range = optarg;
        } else if (c == 'e' && tf_cli_parse_long(optarg, 1, 1000000, &every) == 0) {
            continue;
        } else {
            if (c == 'e')
                tf_cli_error("convert", "--every takes a whole number >= 1, not '%s'", optarg);
            fputs(usage, stderr);
            return TF_EXIT_USAGE;
        }
    }
    if (optind != argc - 2) {
        fputs(usage, stderr);
        return TF_EXIT_USAGE;
    }
    const char *in = argv[optind], *out = argv[optind + 1];
    tf_take t;
    tf_take_init(&t);
    if (tf_cli_load_take("convert", in, &t) < 0)
        return TF_EXIT_FAIL;
    uint32_t from = 0, to = t.n_frames;
    int rc = TF_EXIT_OK;
    if (range && parse_range(range, t.n_frames, &from, &to) < 0) {
        tf_cli_error("convert", "--frames '%s': want A:B with 0 <= A < B <= %u", range,
                     t.n_frames);
        rc = TF_EXIT_USAGE;
    } else if (tf_take_cut(&t, from, to, (uint32_t)every) < 0 ||
               tf_cli_save_take("convert", out, &t) < 0) {
        rc = TF_EXIT_FAIL;
    }
    tf_take_done(&t);
    return rc;
}

const tf_cmd tf_cmd_convert = {"convert", run, "TRC <-> C3D, with cutting and decimation",
                               usage};
