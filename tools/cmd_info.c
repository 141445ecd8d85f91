/* takefill info: what a take file holds, and where its markers go missing. */
#include <cjson/cJSON.h>
#include <getopt.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cli.h"
#include "tf_error.h"

static const char usage[] =
    "usage: takefill info FILE [--json]\n"
    "\n"
    "Prints the rate, frame count, units, bodies and markers of a TRC or C3D take, and per\n"
    "marker the missing samples and the interior gaps (missing runs with a visible sample\n"
    "on each side): how many, how many samples in all, and the longest.\n"
    "\n"
    "  --json    one JSON object: rate_hz, frames, units, first_frame, bodies[].name,\n"
    "            bodies[].markers[].{name, missing, gaps, gap_samples, longest_gap}, totals\n"
    "  -h, --help\n";

static cJSON *info_json(const char *path, const tf_take *t) {
    cJSON *root = cJSON_CreateObject();
    if (!root)
        return NULL;
    cJSON_AddStringToObject(root, "file", path);
    cJSON_AddNumberToObject(root, "rate_hz", t->rate_hz);
    cJSON_AddNumberToObject(root, "frames", t->n_frames);
    cJSON_AddStringToObject(root, "units", t->units);
    cJSON_AddNumberToObject(root, "first_frame", t->first_frame);
    cJSON_AddNumberToObject(root, "markers", t->n_markers);
    cJSON *bodies = cJSON_AddArrayToObject(root, "bodies");
    tf_gap_stats total = {0};
    for (uint32_t b = 0; bodies && b < t->n_bodies; b++) {
        cJSON *body = cJSON_CreateObject();
        cJSON_AddItemToArray(bodies, body);
        cJSON_AddStringToObject(body, "name", t->bodies[b].name);
        cJSON *markers = cJSON_AddArrayToObject(body, "markers");
        for (uint32_t m = t->bodies[b].first; markers && m < t->bodies[b].first + t->bodies[b].count;
             m++) {
            tf_gap_stats s;
            tf_take_gap_stats(t, m, &s);
            cJSON *mk = cJSON_CreateObject();
            cJSON_AddItemToArray(markers, mk);
            cJSON_AddStringToObject(mk, "name", t->names[m] ? t->names[m] : "");
            cJSON_AddNumberToObject(mk, "missing", s.missing);
            cJSON_AddNumberToObject(mk, "gaps", s.gaps);
            cJSON_AddNumberToObject(mk, "gap_samples", s.gap_samples);
            cJSON_AddNumberToObject(mk, "longest_gap", s.longest);
            total.missing += s.missing;
            total.gaps += s.gaps;
            total.gap_samples += s.gap_samples;
            if (s.longest > total.longest)
                total.longest = s.longest;
        }
    }
    cJSON *tot = cJSON_AddObjectToObject(root, "totals");
    cJSON_AddNumberToObject(tot, "missing", total.missing);
    cJSON_AddNumberToObject(tot, "gaps", total.gaps);
    cJSON_AddNumberToObject(tot, "gap_samples", total.gap_samples);
    cJSON_AddNumberToObject(tot, "longest_gap", total.longest);
    return root;
}

static void info_text(const char *path, const tf_take *t) {
    double secs = t->rate_hz > 0 ? t->n_frames / t->rate_hz : 0;
    printf("%s: %g Hz, %u frames (%.2f s), units %s, first frame %d, %u markers in %u bod%s\n",
           path, t->rate_hz, t->n_frames, secs, t->units, t->first_frame, t->n_markers,
           t->n_bodies, t->n_bodies == 1 ? "y" : "ies");
    tf_gap_stats total = {0};
    for (uint32_t b = 0; b < t->n_bodies; b++) {
        printf("\nbody %s (%u markers)\n", t->bodies[b].name, t->bodies[b].count);
        printf("  %-24s %8s %6s %12s %8s\n", "marker", "missing", "gaps", "gap samples",
               "longest");
        for (uint32_t m = t->bodies[b].first; m < t->bodies[b].first + t->bodies[b].count; m++) {
            tf_gap_stats s;
            tf_take_gap_stats(t, m, &s);
            printf("  %-24s %8u %6u %12u %8u\n", t->names[m] ? t->names[m] : "", s.missing,
                   s.gaps, s.gap_samples, s.longest);
            total.missing += s.missing;
            total.gaps += s.gaps;
            total.gap_samples += s.gap_samples;
            if (s.longest > total.longest)
                total.longest = s.longest;
        }
    }
    printf("\ntotal: %u missing samples; %u interior gaps, %u samples, longest %u frames\n",
           total.missing, total.gaps, total.gap_samples, total.longest);
}

static int run(int argc, char **argv) {
    static const struct option opts[] = {{"json", no_argument, NULL, 'j'}, {0}};
    int json = 0, c;
    optind = 1;
    while ((c = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        if (c != 'j') {
            fputs(usage, stderr);
            return TF_EXIT_USAGE;
        }
        json = 1;
    }
    if (optind != argc - 1) {
        fputs(usage, stderr);
        return TF_EXIT_USAGE;
    }
    const char *path = argv[optind];
    tf_take t;
    tf_take_init(&t);
    if (tf_cli_load_take("info", path, &t) < 0)
        return TF_EXIT_FAIL;
    int rc = TF_EXIT_OK;
    if (json) {
        cJSON *root = info_json(path, &t);
        char *text = root ? cJSON_PrintUnformatted(root) : NULL;
        if (text)
            puts(text);
        else
            rc = TF_EXIT_FAIL;
        free(text);
        cJSON_Delete(root);
    } else {
        info_text(path, &t);
    }
    tf_take_done(&t);
    return rc;
}

const tf_cmd tf_cmd_info = {"info", run, "rate, frames, bodies, markers and gaps of a take file",
                            usage};
