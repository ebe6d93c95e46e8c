/* clamplessctl version: this build's version and backends, and the running daemon's when asked. */
#include "commands.h"
#include "daemon_client.h"

#include "clampless/camera.h"
#include "clampless/ctl.h"
#include "clampless/version.h"

#include <stdio.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl version [--daemon] [--json] [--socket PATH]\n"
		   "  prints the version, the protocol version and the device backends built in (camera backends apart)\n"
		   "  --daemon       also ask the running daemon for its version, backends, camera, recipe and models\n"
		   "  --json         as JSON\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure, 2 usage, 3 daemon not reachable (with --daemon)\n");
}

int cmd_version(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 3000);
	bool daemon = false;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "version", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if (!strcmp(argv[i], "--daemon")) {
			daemon = true;
			continue;
		}
		fprintf(stderr, "clamplessctl version: unknown argument '%s'\n", argv[i]);
		usage(stderr);
		return EXIT_USAGE;
	}
	json_t *d = NULL;
	int rc = daemon ? dc_request(&o, "version", "version", NULL, &d, NULL, NULL) : EXIT_OK;
	if (o.json) {
		json_t *j = json_pack("{s:s, s:i, s:s, s:s}", "version", CL_VERSION, "protocol", CL_CTL_VERSION, "backends",
				      cl_build_backends(), "camera_backends", cl_camera_backends());
		if (d)
			json_object_set(j, "daemon", d);
		dc_print_json(j);
		json_decref(j);
	} else {
		printf("clamplessctl %s (control protocol %d)\nbackends: %s\ncamera backends: %s\n", CL_VERSION, CL_CTL_VERSION,
		       cl_build_backends(), cl_camera_backends());
		if (d) {
			printf("daemon: clamplessd %s (protocol %lld), backends: %s, camera %s, recipe %s, models:",
			       json_string_value(json_object_get(d, "version")),
			       (long long)json_integer_value(json_object_get(d, "protocol")),
			       json_string_value(json_object_get(d, "backends")), json_string_value(json_object_get(d, "camera")),
			       json_string_value(json_object_get(d, "recipe")));
			size_t i;
			json_t *m;
			json_array_foreach(json_object_get(d, "models"), i, m) printf(" %s", json_string_value(m));
			printf("\n");
		}
	}
	json_decref(d);
	return rc;
}
