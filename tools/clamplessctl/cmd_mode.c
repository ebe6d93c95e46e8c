/* clamplessctl mode / reset: hand the cell to an operator and back; acknowledge an alarm. */
#include "commands.h"
#include "daemon_client.h"

#include <stdio.h>
#include <string.h>

static void usage_mode(FILE *f)
{
	fprintf(f, "usage: clamplessctl mode [manual|auto] [--json] [--socket PATH]\n"
		   "  without an argument: prints the mode. manual: the cycle pauses where it is (the motion in flight\n"
		   "  finishes) and scan / io set are allowed; auto: the cycle goes on (refused while a manual scan runs).\n"
		   "  Logged and journaled by the daemon with who asked.\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure, 2 usage, 3 daemon not reachable\n");
}

static void usage_reset(FILE *f)
{
	fprintf(f, "usage: clamplessctl reset [--socket PATH]\n"
		   "  acknowledge the daemon's alarm once its cause is cleared: the cycle leaves ALARM. In manual mode,\n"
		   "  outside an alarm: reset a robot fault (after the e-stop is released)\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure (also: not in alarm), 2 usage, 3 daemon not reachable\n");
}

static int parse(const char *prog, int argc, char **argv, struct dc_opts *o, const char **arg,
		 void (*usage)(FILE *), int *done)
{
	*done = 0;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			*done = 1;
			return EXIT_OK;
		}
		int t = dc_opt(o, prog, argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if (arg && !*arg && argv[i][0] != '-') {
			*arg = argv[i];
			continue;
		}
		fprintf(stderr, "clamplessctl %s: unexpected argument '%s'\n", prog, argv[i]);
		usage(stderr);
		return EXIT_USAGE;
	}
	return EXIT_OK;
}

int cmd_mode(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 3000);
	const char *want = NULL;
	int done, rc = parse("mode", argc, argv, &o, &want, usage_mode, &done);
	if (rc != EXIT_OK || done)
		return rc;
	if (want && strcmp(want, "manual") && strcmp(want, "auto")) {
		fprintf(stderr, "clamplessctl mode: '%s': expected manual or auto\n", want);
		return EXIT_USAGE;
	}
	json_t *r = NULL;
	rc = dc_request(&o, "mode", "mode", want ? json_pack("{s:b}", "manual", !strcmp(want, "manual")) : NULL, &r, NULL,
			NULL);
	if (rc != EXIT_OK)
		return rc;
	if (o.json)
		dc_print_json(r);
	else
		printf("%s%s%s\n", json_is_true(json_object_get(r, "manual")) ? "manual" : "auto",
		       json_object_get(r, "state") ? ", cycle state " : "",
		       json_object_get(r, "state") ? json_string_value(json_object_get(r, "state")) : "");
	json_decref(r);
	return EXIT_OK;
}

int cmd_reset(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 3000);
	int done, rc = parse("reset", argc, argv, &o, NULL, usage_reset, &done);
	if (rc != EXIT_OK || done)
		return rc;
	json_t *r = NULL;
	rc = dc_request(&o, "reset", "reset", NULL, &r, NULL, NULL);
	if (rc != EXIT_OK)
		return rc;
	if (json_object_get(r, "robot_reset"))
		printf("robot reset sent (seq %lld)\n", (long long)json_integer_value(json_object_get(r, "seq")));
	else
		printf("alarm reset: %s\n", json_string_value(json_object_get(r, "alarm")));
	json_decref(r);
	return EXIT_OK;
}
