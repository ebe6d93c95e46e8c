/* mkscenes: the shared synthetic pallets for the matcher benchmarks (ours and the PCL baseline).
 *
 * Scene k (k = 0 .. count-1) holds 1 + k % max_parts parts, models drawn at random from the shipped ones, each
 * resting on a stable face at a random position and yaw, 5 mm apart (cl_scene_place_random). Its scan is
 * cl_scan_synth: the camera above the pallet centre at 1250 mm, the surface sampled at `spacing` (density
 * 1/spacing^2), what the camera sees kept (partial views: tops and the sides facing the camera), Gaussian noise
 * along the ray, a few holes per part and a fraction of outliers. Deterministic for a seed.
 *
 * Writes DIR/scene_NN.ply (binary little-endian, x y z only: a scanner measures no normals) and
 * DIR/scene_NN.json, the truth:
 *   {"parts": [{"model": "NAME", "T_P_M": [16 numbers, row-major]}],      <- the scene.h format
 *    "visible_fraction": [per part: visible samples / samples on its whole surface],
 *    "unoccluded_fraction": [per part: visible samples / those visible with the part alone, no holes],
 *    "visible_points": [per part], "points": N, "seed": S, "scan": {...}}
 * plus DIR/index.json listing the scenes and the parameters.
 *
 * usage: mkscenes [--out DIR] [--count N] [--seed S] [--models DIR] [--max-parts N] [--spacing MM]
 *                 [--noise MM] [--holes N_PER_PART] [--outliers FRACTION] [--laser-shadow] */
#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/mesh.h"
#include "clampless/sample.h"
#include "clampless/scene.h"

#include <errno.h>
#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

static const char *const model_names[] = { "plate", "bracket", "pin" };
#define N_MODELS 3

struct opts {
	const char *out, *models;
	int count, max_parts, holes;
	bool laser_shadow;
	unsigned long long seed;
	double spacing, noise, outliers;
};

static int usage(FILE *f, int rc)
{
	fprintf(f, "usage: mkscenes [--out DIR] [--count N] [--seed S] [--models DIR] [--max-parts N]\n"
		   "                [--spacing MM] [--noise MM] [--holes N_PER_PART] [--outliers FRACTION]\n"
		   "                [--laser-shadow]   (also drop what the cell's tilted laser cannot reach)\n"
		   "  defaults: --out build-bench/scenes --count 24 --seed 1 --models config/models --max-parts 8\n"
		   "            --spacing 0.5 --noise 0.05 --holes 1 --outliers 0.01\n");
	return rc;
}

static int parse_num(const char *opt, const char *s, double lo, double hi, double *out)
{
	char *e;
	errno = 0;
	double v = strtod(s, &e);
	if (e == s || *e || errno || !(v >= lo && v <= hi)) {
		fprintf(stderr, "mkscenes: %s: expected a number in [%g, %g], got '%s'\n", opt, lo, hi, s);
		return -1;
	}
	*out = v;
	return 0;
}

static int mkdirs(const char *dir)
{
	char p[4096];
	snprintf(p, sizeof p, "%s", dir);
	for (char *c = p + 1; *c; c++)
		if (*c == '/') {
			*c = 0;
			if (mkdir(p, 0777) < 0 && errno != EEXIST)
				return cl_errorf(-errno, "%s: %s", p, strerror(errno));
			*c = '/';
		}
	if (mkdir(p, 0777) < 0 && errno != EEXIST)
		return cl_errorf(-errno, "%s: %s", p, strerror(errno));
	return 0;
}

static json_t *scan_json(const cl_scan_params *sp)
{
	return json_pack("{s:[f,f,f], s:[f,f,f], s:f, s:f, s:f, s:i, s:f, s:f, s:[f,f]}", "camera", sp->camera[0],
			 sp->camera[1], sp->camera[2], "laser_dir", sp->laser_dir[0], sp->laser_dir[1], sp->laser_dir[2],
			 "spacing_mm", sp->spacing_mm, "noise_sigma_mm",
			 sp->noise_sigma_mm, "max_incidence_deg", sp->max_incidence_deg, "n_holes", sp->n_holes,
			 "hole_radius_mm", sp->hole_radius_mm, "outlier_fraction", sp->outlier_fraction,
			 "pallet_size", sp->pallet_size[0], sp->pallet_size[1]);
}

static int one_scene(const struct opts *o, cl_scene *s, int k, json_t *index)
{
	/* a generator a scene, so scene k does not depend on how many come before it */
	cl_rng rng;
	cl_rng_seed(&rng, o->seed * 1000003ull + (unsigned long long)k);
	int n = 1 + k % o->max_parts, models[64];
	for (int i = 0; i < n; i++)
		models[i] = (int)(cl_rng_next(&rng) % N_MODELS);
	int rc = -1;
	for (int attempt = 0; attempt < 20; attempt++) {
		cl_scene_clear_parts(s);
		rc = cl_scene_place_random(s, models, n, cl_rng_next(&rng), 5.0);
		if (rc >= 0)
			break;
	}
	if (rc < 0)
		return rc;
	cl_scan_part parts[64];
	for (int i = 0; i < s->n_parts; i++) {
		parts[i].mesh = &s->models[s->parts[i].model].mesh;
		parts[i].T_P_M = s->parts[i].T_P_M;
	}
	cl_scan_params sp;
	cl_scan_params_default(&sp);
	sp.pallet_size[0] = s->pallet_size[0];
	sp.pallet_size[1] = s->pallet_size[1];
	sp.camera[0] = s->pallet_size[0] / 2;
	sp.camera[1] = s->pallet_size[1] / 2;
	sp.spacing_mm = o->spacing;
	sp.noise_sigma_mm = o->noise;
	sp.n_holes = o->holes * n;
	sp.hole_radius_mm = 3;
	sp.outlier_fraction = o->outliers;
	sp.seed = cl_rng_next(&rng);
	if (o->laser_shadow) { /* the cell's laser leans 30 deg towards -x (config/sim.conf T_T_L) */
		sp.laser_dir[0] = -0.5;
		sp.laser_dir[2] = sqrt(0.75);
	}
	cl_scan scan;
	if ((rc = cl_scan_synth(parts, (size_t)n, &sp, &scan)) < 0)
		return rc;
	/* each part alone, noise-free, no holes: what the camera could see of it, for the occlusion ratio */
	size_t alone[64];
	for (int i = 0; i < n; i++) {
		cl_scan_params ap = sp;
		ap.pallet = false;
		ap.n_holes = 0;
		ap.outlier_fraction = 0;
		ap.noise_sigma_mm = 0;
		cl_scan a;
		if ((rc = cl_scan_synth(&parts[i], 1, &ap, &a)) < 0) {
			cl_scan_finish(&scan);
			return rc;
		}
		alone[i] = a.n_visible[0];
		cl_scan_finish(&a);
	}
	/* the file carries no normals, as a scanner's cloud */
	cl_cloud xyz = scan.cloud;
	xyz.normals = NULL;
	char path[4096];
	snprintf(path, sizeof path, "%s/scene_%02d.ply", o->out, k);
	rc = cl_cloud_write_ply(path, &xyz, CL_PLY_BINARY_LE);
	json_t *root = json_object(), *jp = json_array(), *vf = json_array(), *vp = json_array(), *uf = json_array();
	for (int i = 0; i < n && rc == 0; i++) {
		double m[16];
		cl_tf_to_m16(&s->parts[i].T_P_M, m);
		json_t *jm = json_array();
		for (int j = 0; j < 16; j++)
			json_array_append_new(jm, json_real(m[j]));
		json_array_append_new(jp, json_pack("{s:s, s:o}", "model", s->models[s->parts[i].model].name, "T_P_M", jm));
		json_array_append_new(vf, json_real((double)scan.n_visible[i] / (double)scan.n_sampled[i]));
		json_array_append_new(vp, json_integer((json_int_t)scan.n_visible[i]));
		json_array_append_new(uf, json_real(alone[i] ? fmin(1.0, (double)scan.n_visible[i] / (double)alone[i]) : 0.0));
	}
	json_object_set_new(root, "parts", jp);
	json_object_set_new(root, "visible_fraction", vf);
	json_object_set_new(root, "visible_points", vp);
	json_object_set_new(root, "unoccluded_fraction", uf);
	json_object_set_new(root, "points", json_integer((json_int_t)scan.cloud.n));
	json_object_set_new(root, "seed", json_integer((json_int_t)o->seed));
	json_object_set_new(root, "scan", scan_json(&sp));
	if (rc == 0) {
		snprintf(path, sizeof path, "%s/scene_%02d.json", o->out, k);
		if (json_dump_file(root, path, JSON_INDENT(1) | JSON_REAL_PRECISION(17)) < 0)
			rc = cl_errorf(-EIO, "%s: cannot write", path);
	}
	char cloud_name[64], truth_name[64];
	snprintf(cloud_name, sizeof cloud_name, "scene_%02d.ply", k);
	snprintf(truth_name, sizeof truth_name, "scene_%02d.json", k);
	json_array_append_new(index, json_pack("{s:s, s:s, s:i, s:I}", "cloud", cloud_name, "truth", truth_name,
					       "parts", n, "points", (json_int_t)scan.cloud.n));
	printf("scene_%02d: %d parts, %zu points, visible", k, n, scan.cloud.n);
	for (int i = 0; i < n; i++)
		printf(" %s %.2f/%.2f", s->models[s->parts[i].model].name, (double)scan.n_visible[i] / scan.n_sampled[i],
		       alone[i] ? (double)scan.n_visible[i] / alone[i] : 0.0);
	printf("\n");
	json_decref(root);
	cl_scan_finish(&scan);
	return rc;
}

int main(int argc, char **argv)
{
	struct opts o = { .out = "build-bench/scenes", .models = "config/models", .count = 24, .max_parts = 8,
			  .holes = 1, .seed = 1, .spacing = 0.5, .noise = 0.05, .outliers = 0.01 };
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if (!strcmp(a, "-h") || !strcmp(a, "--help"))
			return usage(stdout, 0);
		if (!strcmp(a, "--laser-shadow")) {
			o.laser_shadow = true;
			continue;
		}
		if (i + 1 >= argc) {
			fprintf(stderr, "mkscenes: %s needs a value\n", a);
			return usage(stderr, 2);
		}
		const char *v = argv[++i];
		double x = 0;
		int bad = 0;
		if (!strcmp(a, "--out"))
			o.out = v;
		else if (!strcmp(a, "--models"))
			o.models = v;
		else if (!strcmp(a, "--count"))
			bad = parse_num(a, v, 1, 100, &x), o.count = (int)x;
		else if (!strcmp(a, "--max-parts"))
			bad = parse_num(a, v, 1, 64, &x), o.max_parts = (int)x;
		else if (!strcmp(a, "--holes"))
			bad = parse_num(a, v, 0, 100, &x), o.holes = (int)x;
		else if (!strcmp(a, "--seed"))
			bad = parse_num(a, v, 0, 1e15, &x), o.seed = (unsigned long long)x;
		else if (!strcmp(a, "--spacing"))
			bad = parse_num(a, v, 0.05, 10, &x), o.spacing = x;
		else if (!strcmp(a, "--noise"))
			bad = parse_num(a, v, 0, 5, &x), o.noise = x;
		else if (!strcmp(a, "--outliers"))
			bad = parse_num(a, v, 0, 0.5, &x), o.outliers = x;
		else {
			fprintf(stderr, "mkscenes: unknown option '%s'\n", a);
			return usage(stderr, 2);
		}
		if (bad)
			return usage(stderr, 2);
	}
	static const double pallet[2] = { 350, 260 }; /* cell.pallet_size in config/sim.conf */
	cl_scene *s;
	if (cl_scene_create(pallet, &s) < 0 || mkdirs(o.out) < 0)
		goto fail;
	for (int i = 0; i < N_MODELS; i++) {
		char path[4096];
		snprintf(path, sizeof path, "%s/%s.stl", o.models, model_names[i]);
		if (cl_scene_load_model(s, model_names[i], path) < 0)
			goto fail;
	}
	json_t *index = json_array();
	struct timespec t0, t1;
	clock_gettime(CLOCK_MONOTONIC, &t0);
	for (int k = 0; k < o.count; k++)
		if (one_scene(&o, s, k, index) < 0) {
			json_decref(index);
			goto fail;
		}
	clock_gettime(CLOCK_MONOTONIC, &t1);
	json_t *root = json_pack("{s:o, s:I, s:i, s:f, s:f, s:i, s:f, s:s}", "scenes", index, "seed", (json_int_t)o.seed,
				 "max_parts", o.max_parts, "spacing_mm", o.spacing, "noise_sigma_mm", o.noise,
				 "holes_per_part", o.holes, "outlier_fraction", o.outliers, "models", o.models);
	char path[4096];
	snprintf(path, sizeof path, "%s/index.json", o.out);
	int rc = json_dump_file(root, path, JSON_INDENT(1));
	json_decref(root);
	if (rc < 0) {
		cl_errorf(-EIO, "%s: cannot write", path);
		goto fail;
	}
	printf("mkscenes: %d scenes in %s (%.1f s)\n", o.count, o.out,
	       (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec));
	cl_scene_destroy(s);
	return 0;
fail:
	fprintf(stderr, "mkscenes: %s\n", cl_err_msg());
	return 1;
}
