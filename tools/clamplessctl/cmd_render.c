/* clamplessctl render: one frame of the simulated cell's camera, offline (render.h). */
#include "commands.h"

#include "clampless/camera_model.h"
#include "clampless/cell.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/image.h"
#include "clampless/recipe.h"
#include "clampless/render.h"
#include "clampless/scene.h"

#include <getopt.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f,
		"usage: clamplessctl render --scene FILE (--laser-pose M16 | --flange-pose M16 | --sweep-x X) --out FILE\n"
		"                          [--config FILE] [--noiseless] [--seed N]\n"
		"  renders the frame the simulated cell's camera sees of the laser line on the scene's parts\n"
		"  --scene FILE        scene JSON {\"parts\": [{\"model\": NAME, \"T_P_M\": [16]}]}; models from the recipe\n"
		"  --laser-pose M16    T_P_L: the laser frame in the pallet frame, 16 numbers row-major (commas or spaces)\n"
		"  --flange-pose M16   T_W_T: the flange in the robot base; the laser follows from cell.T_W_P, cell.T_T_L\n"
		"  --sweep-x X         the flange at x = X mm in P, at sweep.height and sweep.y, tool axis down\n"
		"  --out FILE          .pgm or .png\n"
		"  --config FILE       cell configuration, default config/sim.conf (cell, sweep, sim.recipe, sim.render)\n"
		"  --noiseless         no read, shot or speckle noise\n"
		"  --seed N            noise seed (default sim.render.seed)\n");
}

static int parse_m16(const char *s, const char *what, cl_tf *out)
{
	double m[16];
	int n = 0;
	const char *p = s;
	while (*p && n < 16) {
		while (*p == ' ' || *p == ',' || *p == '[' || *p == ']' || *p == '\t')
			p++;
		if (!*p)
			break;
		char *end;
		m[n] = strtod(p, &end);
		if (end == p)
			return cl_errorf(-CL_EFORMAT, "%s: '%s' is not a number", what, p);
		n++;
		p = end;
	}
	while (*p == ' ' || *p == ']' || *p == '\t')
		p++;
	if (n != 16 || *p)
		return cl_errorf(-CL_EFORMAT, "%s: expected 16 numbers (row-major 4x4), got %d%s", what, n,
				 *p ? " and more" : "");
	return cl_tf_from_m16(m, what, out);
}

int cmd_render(int argc, char **argv)
{
	static const struct option opts[] = {
		{ "scene", required_argument, NULL, 's' },       { "laser-pose", required_argument, NULL, 'l' },
		{ "flange-pose", required_argument, NULL, 'f' }, { "sweep-x", required_argument, NULL, 'x' },
		{ "out", required_argument, NULL, 'o' },         { "config", required_argument, NULL, 'c' },
		{ "noiseless", no_argument, NULL, 'n' },         { "seed", required_argument, NULL, 'S' },
		{ "help", no_argument, NULL, 'h' },              { 0 } };
	const char *scene_path = NULL, *out = NULL, *config = "config/sim.conf", *laser = NULL, *flange = NULL;
	const char *sweep_x = NULL, *seed = NULL;
	int noiseless = 0, c;
	optind = 1;
	while ((c = getopt_long(argc, argv, "h", opts, NULL)) != -1) {
		switch (c) {
		case 's': scene_path = optarg; break;
		case 'l': laser = optarg; break;
		case 'f': flange = optarg; break;
		case 'x': sweep_x = optarg; break;
		case 'o': out = optarg; break;
		case 'c': config = optarg; break;
		case 'n': noiseless = 1; break;
		case 'S': seed = optarg; break;
		case 'h': usage(stdout); return 0;
		default: usage(stderr); return 2;
		}
	}
	if (!scene_path || !out || optind < argc || (!!laser + !!flange + !!sweep_x) != 1) {
		fprintf(stderr, "clamplessctl render: need --scene, --out and one of --laser-pose, --flange-pose, --sweep-x\n");
		usage(stderr);
		return 2;
	}
	int rc = 1;
	cl_config *cfg = NULL;
	cl_recipe *recipe = NULL;
	cl_scene *scene = NULL;
	cl_renderer *r = NULL;
	cl_image img = { 0 };
	cl_cell_geometry geo;
	cl_render_params p;
	cl_camera_model cam;
	const char *rp;
	char path[1024];
	if (cl_config_load(config, &cfg) < 0 || cl_cell_geometry_from_config(cfg, "cell", &geo) < 0)
		goto out;
	cl_render_params_default(&p);
	if (cl_render_params_from_config(cfg, "sim.render", &p) < 0)
		goto out;
	if (noiseless)
		cl_render_params_noiseless(&p);
	if (seed) {
		char *end;
		p.seed = strtoull(seed, &end, 10);
		if (*end) {
			fprintf(stderr, "clamplessctl render: --seed: not a number: '%s'\n", seed);
			rc = 2;
			goto out;
		}
	}
	if (cl_config_string(cfg, "sim.recipe", NULL, &rp) < 0)
		goto out;
	if (!rp && cl_config_string(cfg, "daemon.recipe", NULL, &rp) < 0)
		goto out;
	if (!rp) {
		cl_errorf(-CL_ENOTFOUND, "%s: sim.recipe: missing (the scene's models come from the recipe)", config);
		goto out;
	}
	if (cl_config_resolve_path(cfg, rp, path, sizeof path) < 0 || cl_recipe_load(path, &recipe) < 0)
		goto out;
	if (cl_scene_create(geo.pallet_size, &scene) < 0 || cl_scene_load_recipe_models(scene, recipe) < 0 ||
	    cl_scene_read_json(scene, scene_path) < 0)
		goto out;
	cl_tf T_P_L;
	if (laser) {
		if (parse_m16(laser, "--laser-pose", &T_P_L) < 0)
			goto out;
	} else {
		cl_tf T_W_T;
		if (flange) {
			if (parse_m16(flange, "--flange-pose", &T_W_T) < 0)
				goto out;
		} else {
			char *end;
			double x = strtod(sweep_x, &end), h = 300, y = geo.pallet_size[1] / 2;
			if (*end) {
				fprintf(stderr, "clamplessctl render: --sweep-x: not a number: '%s'\n", sweep_x);
				rc = 2;
				goto out;
			}
			if (cl_config_double(cfg, "sweep.height", h, 1, 5000, &h) < 0 ||
			    cl_config_double(cfg, "sweep.y", y, -1e4, 1e4, &y) < 0)
				goto out;
			cl_tf T_P_T = { .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 }, .t = { x, y, h } };
			T_W_T = cl_tf_mul(&geo.T_W_P, &T_P_T);
		}
		T_P_L = cl_render_laser_pose(&geo.T_W_P, &T_W_T, &geo.T_T_L);
	}
	cl_camera_model_default_cell(&cam);
	if (cl_renderer_create(&cam, &p, &r) < 0 || cl_renderer_set_scene(r, scene) < 0 ||
	    cl_image_init(&img, cam.width, cam.height) < 0)
		goto out;
	cl_render_stats st;
	if (cl_renderer_render(r, &T_P_L, 0, img.data, img.stride, &st) < 0 || cl_image_save(out, &img) < 0)
		goto out;
	printf("%s: %ux%u, %d parts, %u triangles cut, %u stripe steps drawn, %u shadowed, %u occluded\n", out,
	       cam.width, cam.height, scene->n_parts, st.triangles_cut, st.lit_seen, st.shadowed, st.occluded);
	rc = 0;
out:
	if (rc == 1)
		fprintf(stderr, "clamplessctl render: %s\n", cl_err_msg());
	cl_image_finish(&img);
	cl_renderer_destroy(r);
	cl_scene_destroy(scene);
	cl_recipe_destroy(recipe);
	cl_config_destroy(cfg);
	return rc;
}
