/* clamplessctl match: find the known parts in a point cloud file (offline), print the detections as JSON. */
#include "commands.h"

#include "clampless/error.h"
#include "clampless/match.h"
#include "clampless/mesh.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAX_MODELS 32

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl match CLOUD.ply --model NAME=FILE [--model NAME=FILE ...] [--sym NAME=SPEC]\n"
		   "                         [--voxel MM] [--threads N] [--out FILE]\n"
		   "  CLOUD.ply: x y z (and optional normals) in the pallet frame, mm, pallet top at z = 0\n"
		   "  FILE: an STL or PLY mesh in mm, or a PLY point cloud of a scanned part\n"
		   "  SPEC: the model's symmetry, e.g. z:2,flip  z:inf  y:2@25,0,5 (see docs/matcher.md)\n"
		   "  prints {\"detections\": [...], \"unknown_clusters\": N, \"n_clusters\": C, \"cluster_pieces\": P,\n"
		   "          \"time_ms\": T} (to FILE with --out; P: clusters that were pieces of a part found in a larger one)\n");
}

struct model_arg {
	const char *name, *file, *sym;
};

int cmd_match(int argc, char **argv)
{
	const char *cloud_path = NULL, *out_path = NULL;
	struct model_arg models[MAX_MODELS];
	int n_models = 0;
	cl_match_params p;
	cl_match_params_default(&p);
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
			usage(stdout);
			return 0;
		}
		if (!strcmp(a, "--model") || !strcmp(a, "--sym") || !strcmp(a, "--out") || !strcmp(a, "--voxel") ||
		    !strcmp(a, "--threads")) {
			if (i + 1 >= argc) {
				fprintf(stderr, "clamplessctl match: %s needs a value\n", a);
				return 2;
			}
			const char *v = argv[++i];
			if (!strcmp(a, "--out")) {
				out_path = v;
			} else if (!strcmp(a, "--voxel") || !strcmp(a, "--threads")) {
				char *end;
				double x = strtod(v, &end);
				if (*end || end == v) {
					fprintf(stderr, "clamplessctl match: %s '%s': not a number\n", a, v);
					return 2;
				}
				if (!strcmp(a, "--voxel"))
					p.voxel_mm = x;
				else
					p.threads = (int)x;
			} else {
				const char *eq = strchr(v, '=');
				if (!eq || eq == v || !eq[1]) {
					fprintf(stderr, "clamplessctl match: %s '%s': expected NAME=%s\n", a, v,
						!strcmp(a, "--model") ? "FILE" : "SPEC");
					return 2;
				}
				size_t nl = (size_t)(eq - v);
				if (!strcmp(a, "--model")) {
					if (n_models == MAX_MODELS) {
						fprintf(stderr, "clamplessctl match: more than %d models\n", MAX_MODELS);
						return 2;
					}
					char *name = strndup(v, nl);
					if (!name)
						return 1;
					models[n_models].name = name;
					models[n_models].file = eq + 1;
					models[n_models].sym = NULL;
					n_models++;
				} else {
					int found = 0;
					for (int k = 0; k < n_models; k++)
						if (strlen(models[k].name) == nl && !strncmp(models[k].name, v, nl)) {
							models[k].sym = eq + 1;
							found = 1;
						}
					if (!found) {
						fprintf(stderr, "clamplessctl match: --sym '%s': no --model of that name before it\n", v);
						return 2;
					}
				}
			}
		} else if (a[0] == '-') {
			fprintf(stderr, "clamplessctl match: unknown option '%s'\n", a);
			usage(stderr);
			return 2;
		} else if (!cloud_path) {
			cloud_path = a;
		} else {
			fprintf(stderr, "clamplessctl match: more than one cloud ('%s' and '%s')\n", cloud_path, a);
			return 2;
		}
	}
	int rc = 2;
	cl_match *m = NULL;
	cl_cloud cloud = { 0 };
	cl_match_result r = { 0 };
	char *js = NULL;
	if (!cloud_path || n_models == 0) {
		fprintf(stderr, "clamplessctl match: %s\n", !cloud_path ? "no cloud file" : "no --model");
		usage(stderr);
		goto out;
	}
	rc = 1;
	if (cl_match_create(&p, &m) < 0) {
		fprintf(stderr, "clamplessctl match: %s\n", cl_err_msg());
		goto out;
	}
	for (int k = 0; k < n_models; k++) {
		double store[64][9];
		cl_match_symmetry sym;
		if (cl_match_symmetry_parse(models[k].sym ? models[k].sym : "none", &sym, store) < 0 ||
		    cl_match_add_file(m, models[k].name, models[k].file, &sym) < 0) {
			fprintf(stderr, "clamplessctl match: %s\n", cl_err_msg());
			goto out;
		}
	}
	if (cl_cloud_read_ply(cloud_path, &cloud) < 0) {
		fprintf(stderr, "clamplessctl match: %s\n", cl_err_msg());
		goto out;
	}
	if (cl_match_run(m, &cloud, &r) < 0) {
		fprintf(stderr, "clamplessctl match: %s: %s\n", cloud_path, cl_err_msg());
		goto out;
	}
	js = cl_match_result_json(m, &r);
	if (!js) {
		fprintf(stderr, "clamplessctl match: out of memory\n");
		goto out;
	}
	if (out_path) {
		FILE *f = fopen(out_path, "w");
		if (!f) {
			fprintf(stderr, "clamplessctl match: %s: %s\n", out_path, strerror(errno));
			goto out;
		}
		int bad = fprintf(f, "%s\n", js) < 0;
		bad |= fclose(f) != 0;
		if (bad) {
			fprintf(stderr, "clamplessctl match: %s: write failed\n", out_path);
			goto out;
		}
	} else {
		printf("%s\n", js);
	}
	rc = 0;
out:
	free(js);
	cl_match_result_finish(&r);
	cl_cloud_finish(&cloud);
	cl_match_destroy(m);
	for (int k = 0; k < n_models; k++)
		free((char *)models[k].name);
	return rc;
}
