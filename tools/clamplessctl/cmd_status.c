/* clamplessctl status: the cycle's state, the devices and their counters, the last cycle's summary. */
#include "commands.h"
#include "daemon_client.h"

#include <stdio.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl status [--json] [--socket PATH] [--timeout MS]\n"
		   "  the cycle's state, the devices with their counters (camera frames and lost frames, acquisition,\n"
		   "  ring-buffer overflows, Modbus errors and reconnects, pose sync, CAN), the I/O, totals and the last\n"
		   "  cycle's summary\n"
		   "  --json         the daemon's reply as JSON (for scripts; members as in docs/ctl.md)\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure, 2 usage, 3 daemon not reachable\n");
}

/* "key value, key value" for every scalar member of a group. */
static void group(const char *title, const json_t *g)
{
	if (!json_is_object(g))
		return;
	printf("%-11s", title);
	const char *key;
	json_t *v;
	int n = 0;
	json_object_foreach((json_t *)g, key, v) {
		if (json_is_object(v) || json_is_array(v))
			continue;
		printf("%s%s ", n++ ? ", " : "", key);
		if (json_is_integer(v))
			printf("%lld", (long long)json_integer_value(v));
		else if (json_is_real(v))
			printf("%.1f", json_real_value(v));
		else if (json_is_boolean(v))
			printf("%s", json_is_true(v) ? "yes" : "no");
		else if (json_is_string(v))
			printf("%s", json_string_value(v));
		else
			printf("-");
	}
	printf("\n");
}

static void bits(const char *title, const json_t *g)
{
	printf("%s:", title);
	const char *key;
	json_t *v;
	int on = 0;
	json_object_foreach((json_t *)g, key, v) if (json_is_true(v)) printf(" %s", key), on++;
	printf("%s", on ? "" : " (none)");
}

int cmd_status(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 3000);
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "status", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t == 0) {
			fprintf(stderr, "clamplessctl status: unknown argument '%s'\n", argv[i]);
			usage(stderr);
			return EXIT_USAGE;
		}
	}
	json_t *r = NULL;
	int rc = dc_request(&o, "status", "status", NULL, &r, NULL, NULL);
	if (rc != EXIT_OK)
		return rc;
	if (o.json) {
		dc_print_json(r);
		json_decref(r);
		return EXIT_OK;
	}
	printf("clamplessd %s, recipe %s: cycle %lld, %s for %.1f s%s%s\n", json_string_value(json_object_get(r, "version")),
	       json_string_value(json_object_get(r, "recipe")), (long long)json_integer_value(json_object_get(r, "cycle")),
	       json_string_value(json_object_get(r, "state")), json_real_value(json_object_get(r, "state_for_s")),
	       json_is_true(json_object_get(r, "manual")) ? ", MANUAL mode (cycle paused)" : "",
	       json_is_true(json_object_get(r, "stopping")) ? ", stopping" : "");
	const char *alarm = json_string_value(json_object_get(r, "alarm"));
	if (alarm && alarm[0])
		printf("ALARM      %s\n", alarm);
	group("camera", json_object_get(r, "camera"));
	group("acquire", json_object_get(r, "acquisition"));
	group("ring", json_object_get(r, "ring"));
	group("modbus", json_object_get(r, "modbus"));
	group("posesync", json_object_get(r, "posesync"));
	group("can", json_object_get(r, "can"));
	json_t *io = json_object_get(r, "io");
	printf("%-11s", "io");
	bits("in", json_object_get(io, "inputs"));
	printf(" | ");
	bits("out", json_object_get(io, "outputs"));
	printf(" | robot %s, fault %s\n", json_string_value(json_object_get(io, "robot_state")),
	       json_string_value(json_object_get(io, "robot_fault")));
	group("totals", json_object_get(r, "totals"));
	group("last cycle", json_object_get(r, "last_cycle"));
	group("ctl", json_object_get(r, "ctl"));
	json_decref(r);
	return EXIT_OK;
}
