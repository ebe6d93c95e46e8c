/* clamplessctl view: the scan seen from above, coloured by height, with the detected parts' outlines. */
#include "commands.h"
#include "daemon_client.h"

#include "clampless/error.h"
#include "clampless/mesh.h"
#include "clampless/recipe.h"
#include "clampless/view.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAX_MODELS 64

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl view --out FILE.png [--cloud FILE.ply [--detections FILE.json]]\n"
		   "                         [--recipe FILE] [--model NAME=FILE]... [--mm-per-px X]\n"
		   "                         [--region X0,Y0,X1,Y1] [--z-range LO,HI] [--json] [--socket PATH]\n"
		   "  the last scan seen from above (pallet frame, x right, y up), coloured by height, each detected part's\n"
		   "  model outline at its pose with its name and confidence (green; yellow: confidence < 0.5; orange:\n"
		   "  ambiguous, not picked), blobs no part explains boxed red with '?'.\n"
		   "  Without --cloud it asks the daemon for its last scan and detections; with --cloud it works offline on\n"
		   "  files (the detections as `clamplessctl match` writes them, or as `clamplessctl scan --json` prints).\n"
		   "  Models come from --model, else the recipe's list (--recipe), else each detection's \"file\".\n"
		   "  --mm-per-px X       picture scale, default 0.5 (coarser when the picture would pass 4000 px)\n"
		   "  --region X0,Y0,X1,Y1  the part of the pallet to draw, mm (default: the cloud's extent)\n"
		   "  --z-range LO,HI     colour scale, mm (default: the pallet to the 99.5th percentile height)\n"
		   "  --json              print what was drawn as JSON\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure, 2 usage, 3 daemon not reachable\n");
}

static int read_file(const char *path, char **text, size_t *len)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	size_t cap = 65536, n = 0;
	char *buf = malloc(cap);
	size_t k;
	while (buf && (k = fread(buf + n, 1, cap - n, f)) > 0) {
		n += k;
		if (n == cap) {
			char *nb = cap < (256u << 20) ? realloc(buf, cap *= 2) : NULL;
			if (!nb) {
				free(buf);
				buf = NULL;
			}
			buf = nb;
		}
	}
	int bad = ferror(f);
	fclose(f);
	if (!buf || bad) {
		free(buf);
		return cl_errorf(bad ? -CL_EIO : -ENOMEM, "%s: cannot read it", path);
	}
	*text = buf;
	*len = n;
	return 0;
}

static int pair(const char *s, int n, double *out)
{
	char *end;
	for (int k = 0; k < n; k++) {
		out[k] = strtod(s, &end);
		if (end == s || (k < n - 1 && *end != ',') || (k == n - 1 && *end))
			return -1;
		s = end + 1;
	}
	return 0;
}

struct model_file {
	char name[64];
	const char *file;
	cl_mesh mesh;
	int loaded; /* 1 ok, -1 failed */
};

int cmd_view(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 10000);
	const char *out = NULL, *cloud_path = NULL, *det_path = NULL, *recipe_path = NULL;
	struct model_file models[MAX_MODELS];
	int n_models = 0;
	cl_view_params vp;
	cl_view_params_default(&vp);
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "view", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if (strcmp(a, "--out") && strcmp(a, "--cloud") && strcmp(a, "--detections") && strcmp(a, "--recipe") &&
		    strcmp(a, "--model") && strcmp(a, "--mm-per-px") && strcmp(a, "--region") && strcmp(a, "--z-range")) {
			fprintf(stderr, "clamplessctl view: unknown argument '%s'\n", a);
			usage(stderr);
			return EXIT_USAGE;
		}
		if (i + 1 >= argc) {
			fprintf(stderr, "clamplessctl view: %s needs a value\n", a);
			return EXIT_USAGE;
		}
		const char *v = argv[++i];
		if (!strcmp(a, "--out")) {
			out = v;
		} else if (!strcmp(a, "--cloud")) {
			cloud_path = v;
		} else if (!strcmp(a, "--detections")) {
			det_path = v;
		} else if (!strcmp(a, "--recipe")) {
			recipe_path = v;
		} else if (!strcmp(a, "--model")) {
			const char *eq = strchr(v, '=');
			if (!eq || eq == v || !eq[1] || eq - v >= 64 || n_models == MAX_MODELS) {
				fprintf(stderr, "clamplessctl view: --model '%s': expected NAME=FILE\n", v);
				return EXIT_USAGE;
			}
			memset(&models[n_models], 0, sizeof models[n_models]);
			memcpy(models[n_models].name, v, (size_t)(eq - v));
			models[n_models++].file = eq + 1;
		} else if (!strcmp(a, "--mm-per-px")) {
			if (pair(v, 1, &vp.mm_per_px) < 0 || !(vp.mm_per_px > 0.01 && vp.mm_per_px < 100)) {
				fprintf(stderr, "clamplessctl view: --mm-per-px '%s': expected a number in (0.01, 100)\n", v);
				return EXIT_USAGE;
			}
		} else if (!strcmp(a, "--region")) {
			double r[4];
			if (pair(v, 4, r) < 0 || !(r[2] > r[0]) || !(r[3] > r[1])) {
				fprintf(stderr, "clamplessctl view: --region '%s': expected X0,Y0,X1,Y1 with X1 > X0, Y1 > Y0\n", v);
				return EXIT_USAGE;
			}
			vp.x_min = r[0], vp.y_min = r[1], vp.x_max = r[2], vp.y_max = r[3];
		} else {
			double z[2];
			if (pair(v, 2, z) < 0 || !(z[1] > z[0])) {
				fprintf(stderr, "clamplessctl view: --z-range '%s': expected LO,HI with HI > LO\n", v);
				return EXIT_USAGE;
			}
			vp.z_min = z[0], vp.z_max = z[1];
		}
	}
	if (!out || (det_path && !cloud_path)) {
		fprintf(stderr, "clamplessctl view: %s\n", !out ? "--out FILE.png is needed" : "--detections goes with --cloud");
		usage(stderr);
		return EXIT_USAGE;
	}

	int code = EXIT_FAIL;
	cl_cloud cloud = { 0 };
	cl_view_part *parts = NULL;
	int n_parts = 0, unknown_clusters = 0;
	char *text = NULL;
	size_t text_len = 0;
	void *bin = NULL;
	json_t *dets = NULL;
	cl_recipe *recipe = NULL;
	int rc;
	if (cloud_path) {
		fprintf(stderr, "view: reading %s ...\n", cloud_path);
		if ((rc = cl_cloud_read_ply(cloud_path, &cloud)) < 0)
			goto fail;
		fprintf(stderr, "view: %zu points\n", cloud.n);
		if (det_path) {
			if ((rc = read_file(det_path, &text, &text_len)) < 0)
				goto fail;
			if ((rc = n_parts = cl_view_parts_parse(text, text_len, det_path, &parts, &unknown_clusters)) < 0)
				goto fail;
		}
	} else {
		size_t len = 0;
		json_t *cr = NULL;
		code = dc_request(&o, "view", "cloud", NULL, &cr, &bin, &len);
		if (code != EXIT_OK)
			goto out;
		json_int_t n = json_integer_value(json_object_get(cr, "points"));
		json_decref(cr);
		if (n < 0 || (size_t)n * 12 != len) {
			fprintf(stderr, "clamplessctl view: the daemon's cloud does not add up\n");
			code = EXIT_FAIL;
			goto out;
		}
		cloud = (cl_cloud){ .n = (size_t)n, .capacity = (size_t)n, .xyz = bin };
		bin = NULL;
		code = dc_request(&o, "view", "detections", NULL, &dets, NULL, NULL);
		if (code != EXIT_OK)
			goto out;
		code = EXIT_FAIL;
		text = json_dumps(dets, 0);
		if (!text || (rc = n_parts = cl_view_parts_parse(text, strlen(text), "the daemon's detections", &parts,
							     &unknown_clusters)) < 0)
			goto fail;
	}
	/* models: --model, then the recipe, then the detections' own files */
	if (recipe_path) {
		if ((rc = cl_recipe_load(recipe_path, &recipe)) < 0)
			goto fail;
		for (int i = 0; i < recipe->n_models && n_models < MAX_MODELS; i++) {
			bool have = false;
			for (int k = 0; k < n_models && !have; k++)
				have = !strcmp(models[k].name, recipe->models[i].name);
			if (!have) {
				memset(&models[n_models], 0, sizeof models[n_models]);
				snprintf(models[n_models].name, sizeof models[n_models].name, "%s", recipe->models[i].name);
				models[n_models++].file = recipe->models[i].file;
			}
		}
	}
	for (int i = 0; i < n_parts; i++) {
		int k = 0;
		while (k < n_models && strcmp(models[k].name, parts[i].name))
			k++;
		if (k == n_models && parts[i].file[0] && n_models < MAX_MODELS) {
			memset(&models[n_models], 0, sizeof models[n_models]);
			snprintf(models[n_models].name, sizeof models[n_models].name, "%s", parts[i].name);
			models[n_models++].file = parts[i].file;
		}
		if (k == n_models)
			continue;
		if (!models[k].loaded) {
			fprintf(stderr, "view: model %s from %s\n", models[k].name, models[k].file);
			if (cl_mesh_read(models[k].file, &models[k].mesh) < 0) {
				fprintf(stderr, "clamplessctl view: %s (drawn as a cross)\n", cl_err_msg());
				models[k].loaded = -1;
			} else {
				models[k].loaded = 1;
			}
		}
		if (models[k].loaded > 0)
			parts[i].mesh = &models[k].mesh;
	}
	int without = 0;
	for (int i = 0; i < n_parts; i++)
		without += !parts[i].mesh;
	fprintf(stderr, "view: rendering %zu points and %d parts ...\n", cloud.n, n_parts);
	cl_view_image img;
	cl_view_info info;
	if ((rc = cl_view_top(&cloud, parts, (size_t)n_parts, &vp, &img, &info)) < 0)
		goto fail;
	rc = cl_view_save_png(out, &img);
	uint32_t W = img.width, H = img.height;
	cl_view_image_finish(&img);
	if (rc < 0)
		goto fail;
	if (o.json) {
		json_t *j = json_pack("{s:s, s:i, s:i, s:f, s:f, s:f, s:f, s:f, s:I, s:i, s:i, s:i, s:i}", "out", out, "width",
				      (int)W, "height", (int)H, "mm_per_px", info.mm_per_px, "x_min", info.x_min, "y_max",
				      info.y_max, "z_min", info.z_min, "z_max", info.z_max, "points", (json_int_t)cloud.n,
				      "parts", n_parts, "parts_without_model", without, "unknown_marked", info.unknown_marked,
				      "unknown_clusters", unknown_clusters);
		dc_print_json(j);
		json_decref(j);
	} else {
		printf("view: %zu points, %d parts drawn%s, %d unexplained blobs marked (matcher: %d unknown clusters), "
		       "%ux%u px at %.2f mm/px -> %s\n",
		       cloud.n, n_parts, without ? " (some without their model)" : "", info.unknown_marked, unknown_clusters, W,
		       H, info.mm_per_px, out);
	}
	code = EXIT_OK;
	goto out;
fail:
	fprintf(stderr, "clamplessctl view: %s\n", cl_err_msg());
	code = EXIT_FAIL;
out:
	for (int k = 0; k < n_models; k++)
		if (models[k].loaded > 0)
			cl_mesh_finish(&models[k].mesh);
	cl_recipe_destroy(recipe);
	json_decref(dets);
	free(text);
	free(parts);
	free(bin);
	cl_cloud_finish(&cloud);
	return code;
}
