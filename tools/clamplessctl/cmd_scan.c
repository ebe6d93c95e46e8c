/* clamplessctl scan: one sweep over the pallet and a match, commanded by hand (manual mode). */
#include "commands.h"
#include "daemon_client.h"

#include <stdio.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl scan [--json] [--socket PATH] [--timeout MS]\n"
		   "  the robot moves to the sweep's start, sweeps with the laser on, and the daemon matches the cloud;\n"
		   "  prints what was found. Needs the cell in manual mode (clamplessctl mode manual), no part on the\n"
		   "  gripper and no motion in flight. The scan then is the daemon's last one (cloud, view, detections).\n"
		   "  --json         the reply as JSON (its \"detections\" member is a detections file for `view`)\n" DC_OPTS_HELP
		   "  (default timeout 120000 ms)\n"
		   "exit status: 0 ok, 1 failure (also: not in manual mode, busy), 2 usage, 3 daemon not reachable\n");
}

int cmd_scan(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 120000);
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "scan", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t == 0) {
			fprintf(stderr, "clamplessctl scan: unknown argument '%s'\n", argv[i]);
			usage(stderr);
			return EXIT_USAGE;
		}
	}
	if (!o.json)
		fprintf(stderr, "scan: sweeping and matching (up to %d s) ...\n", o.timeout_ms / 1000);
	json_t *r = NULL;
	int rc = dc_request(&o, "scan", "scan", NULL, &r, NULL, NULL);
	if (rc != EXIT_OK)
		return rc;
	if (o.json) {
		dc_print_json(r);
		json_decref(r);
		return EXIT_OK;
	}
	json_t *d = json_object_get(r, "detections"), *list = json_object_get(d, "detections");
	printf("scan: %lld points in %.1f s sweep, %zu parts, %lld unknown clusters, matched in %.1f ms\n",
	       (long long)json_integer_value(json_object_get(r, "points")),
	       json_real_value(json_object_get(r, "sweep_ms")) / 1000, json_array_size(list),
	       (long long)json_integer_value(json_object_get(d, "unknown_clusters")),
	       json_real_value(json_object_get(d, "time_ms")));
	size_t i;
	json_t *x;
	json_array_foreach(list, i, x) {
		json_t *T = json_object_get(x, "T_P_M");
		printf("  %-12s at x %7.2f y %7.2f z %6.2f mm  confidence %.2f  rms %.3f mm  yaw free %.1f deg%s\n",
		       json_string_value(json_object_get(x, "model")), json_number_value(json_array_get(T, 3)),
		       json_number_value(json_array_get(T, 7)), json_number_value(json_array_get(T, 11)),
		       json_number_value(json_object_get(x, "confidence")), json_number_value(json_object_get(x, "rms_mm")),
		       json_number_value(json_object_get(x, "yaw_slack_deg")),
		       json_is_true(json_object_get(x, "ambiguous")) ? "  AMBIGUOUS" : "");
	}
	json_decref(r);
	return EXIT_OK;
}
