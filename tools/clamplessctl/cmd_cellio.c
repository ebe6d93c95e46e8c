/* clamplessctl io: the cell's inputs and outputs; in manual mode, switch an output. */
#include "commands.h"
#include "daemon_client.h"

#include <stdio.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl io [--json] [--socket PATH]\n"
		   "       clamplessctl io set OUTPUT on|off [--socket PATH]\n"
		   "  the cell's I/O through the daemon (`clamplessctl modbus` talks to Modbus directly, for commissioning).\n"
		   "  without arguments: the inputs (vacuum_ok, pallet_in_pos, robot_ready, fault, estop), the outputs\n"
		   "  and the robot's state, from the daemon's last poll.\n"
		   "  set: switch OUTPUT (vacuum, conveyor, laser, pallet_release); needs manual mode (clamplessctl mode\n"
		   "  manual); logged and journaled by the daemon.\n"
		   "  --json         the reply as JSON\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure (also: not in manual mode), 2 usage, 3 daemon not reachable\n");
}

static void bits(const char *title, const json_t *g)
{
	printf("%-8s", title);
	const char *key;
	json_t *v;
	json_object_foreach((json_t *)g, key, v) printf(" %s=%s", key, json_is_true(v) ? "on" : "off");
	printf("\n");
}

int cmd_cellio(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 3000);
	const char *pos[3];
	int n_pos = 0;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "io", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if (argv[i][0] == '-' || n_pos == 3) {
			fprintf(stderr, "clamplessctl io: unexpected argument '%s'\n", argv[i]);
			usage(stderr);
			return EXIT_USAGE;
		}
		pos[n_pos++] = argv[i];
	}
	if (n_pos == 0) {
		json_t *r = NULL;
		int rc = dc_request(&o, "io", "io", NULL, &r, NULL, NULL);
		if (rc != EXIT_OK)
			return rc;
		if (o.json) {
			dc_print_json(r);
		} else {
			bits("inputs", json_object_get(r, "inputs"));
			bits("outputs", json_object_get(r, "outputs"));
			printf("robot    %s, fault %s, ack_seq %lld, done_seq %lld (polled %.0f ms ago)\n",
			       json_string_value(json_object_get(r, "robot_state")),
			       json_string_value(json_object_get(r, "robot_fault")),
			       (long long)json_integer_value(json_object_get(r, "ack_seq")),
			       (long long)json_integer_value(json_object_get(r, "done_seq")),
			       json_number_value(json_object_get(r, "age_ms")));
		}
		json_decref(r);
		return EXIT_OK;
	}
	if (n_pos != 3 || strcmp(pos[0], "set") || (strcmp(pos[2], "on") && strcmp(pos[2], "off"))) {
		fprintf(stderr, "clamplessctl io: expected 'io set OUTPUT on|off'\n");
		usage(stderr);
		return EXIT_USAGE;
	}
	json_t *r = NULL;
	int rc = dc_request(&o, "io", "io_set", json_pack("{s:s, s:b}", "output", pos[1], "on", !strcmp(pos[2], "on")), &r,
			    NULL, NULL);
	if (rc != EXIT_OK)
		return rc;
	if (o.json)
		dc_print_json(r);
	else
		printf("%s %s\n", pos[1], pos[2]);
	json_decref(r);
	return EXIT_OK;
}
