/* clamplessctl cloud: the last sweep's point cloud, as PLY. */
#include "commands.h"
#include "daemon_client.h"

#include "clampless/error.h"
#include "clampless/mesh.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl cloud --out FILE.ply [--above-pallet] [--ascii] [--json] [--socket PATH]\n"
		   "  the last scan's cloud (the cycle's or a manual scan's) in the pallet frame P, mm\n"
		   "  --out FILE.ply   where to write it (binary little-endian PLY unless --ascii)\n"
		   "  --above-pallet   only the points above the pallet (z > the matcher's pallet_eps_mm); default: raw\n"
		   "  --ascii          ASCII PLY\n"
		   "  --json           print the cloud's metadata as JSON\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure (also: no scan yet), 2 usage, 3 daemon not reachable\n");
}

int cmd_cloud(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 10000);
	const char *out = NULL;
	bool above = false, ascii = false;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "cloud", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if (!strcmp(argv[i], "--above-pallet")) {
			above = true;
		} else if (!strcmp(argv[i], "--ascii")) {
			ascii = true;
		} else if (!strcmp(argv[i], "--out")) {
			if (i + 1 >= argc) {
				fprintf(stderr, "clamplessctl cloud: --out needs a file name\n");
				return EXIT_USAGE;
			}
			out = argv[++i];
		} else {
			fprintf(stderr, "clamplessctl cloud: unknown argument '%s'\n", argv[i]);
			usage(stderr);
			return EXIT_USAGE;
		}
	}
	if (!out) {
		fprintf(stderr, "clamplessctl cloud: --out FILE.ply is needed\n");
		usage(stderr);
		return EXIT_USAGE;
	}
	json_t *r = NULL;
	void *bin = NULL;
	size_t len = 0;
	int rc = dc_request(&o, "cloud", "cloud", json_pack("{s:b}", "above_pallet", above), &r, &bin, &len);
	if (rc != EXIT_OK)
		return rc;
	json_int_t n = json_integer_value(json_object_get(r, "points"));
	if (n < 0 || (size_t)n * 12 != len) {
		fprintf(stderr, "clamplessctl cloud: the daemon's cloud does not add up (%lld points, %zu bytes)\n",
			(long long)n, len);
		json_decref(r);
		free(bin);
		return EXIT_FAIL;
	}
	cl_cloud c = { .n = (size_t)n, .capacity = (size_t)n, .xyz = bin, .normals = NULL };
	rc = cl_cloud_write_ply(out, &c, ascii ? CL_PLY_ASCII : CL_PLY_BINARY_LE);
	if (rc < 0) {
		fprintf(stderr, "clamplessctl cloud: %s\n", cl_err_msg());
	} else if (o.json) {
		json_object_set_new(r, "out", json_string(out));
		dc_print_json(r);
	} else {
		printf("%lld points (%s scan, cycle %lld%s) -> %s\n", (long long)n,
		       json_string_value(json_object_get(r, "source")), (long long)json_integer_value(json_object_get(r, "cycle")),
		       above ? ", above the pallet" : "", out);
	}
	json_decref(r);
	free(bin);
	return rc < 0 ? EXIT_FAIL : EXIT_OK;
}
