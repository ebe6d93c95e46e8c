/* clamplessctl calib: camera intrinsics, the camera's pose on the pallet, the laser plane in the tool frame.
 * The procedures are in docs/calibration.md. */
#include "commands.h"

#include "clampless/calib.h"
#include "clampless/camera_model.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/image.h"
#include "clampless/laserline.h"
#include "clampless/log.h"
#include "clampless/pose.h"

#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define DEG (M_PI / 180)

static void usage(FILE *f)
{
	fprintf(f,
		"usage: clamplessctl calib camera --board COLSxROWS --square MM [--out FILE] [--tangential] [--k3]\n"
		"                                 [--rational] IMAGE...\n"
		"         intrinsics from checkerboard images (PGM/PNG, 8-bit mono); prints each image's RMS\n"
		"         reprojection error, names the images where the board was not found, writes the camera\n"
		"         model (OpenCV FileStorage YAML, without T_P_C) to FILE (default camera.yml)\n"
		"       clamplessctl calib pallet --camera FILE --board COLSxROWS --square MM\n"
		"                                 (--board-at X,Y,Z[,YAW_DEG] | --T_P_B 16 numbers) [--out FILE] IMAGE\n"
		"         the camera's pose on the pallet from one image of the board lying face up on it; --board-at\n"
		"         is where the inner corner next to the board's black corner square lies on the pallet (mm)\n"
		"         and how far the board's x is turned from the pallet's x (deg); writes FILE (default: the\n"
		"         camera file) with T_P_C\n"
		"       clamplessctl calib laser --camera FILE --config CELL.conf --views VIEWS.json\n"
		"         the laser plane in the tool frame from lines on flat surfaces at >= 3 robot poses; VIEWS.json:\n"
		"         {\"views\": [{\"T_W_T\": [16 numbers], \"height_mm\": H, \"image\": \"f.png\" | \"uv\": [[u, v], ...]}]}\n"
		"         (T_W_T as the robot reported it; image paths relative to the JSON file); prints T_T_L to\n"
		"         paste into the cell's configuration, the residuals in mm, and a warning when the poses are\n"
		"         too alike\n"
		"       clamplessctl calib show FILE      print and check a camera model file\n"
		"       clamplessctl calib default FILE   write the simulated cell's camera (config/camera_sim.yml)\n");
}

static int fail(const char *what)
{
	fprintf(stderr, "clamplessctl calib %s: %s\n", what, cl_err_msg());
	return 1;
}

static void print_model(const cl_camera_model *m, int with_pose)
{
	printf("image %ux%u\nfx %.4f fy %.4f cx %.4f cy %.4f (px)\n", m->width, m->height, m->fx, m->fy, m->cx, m->cy);
	printf("distortion k1 %.6g k2 %.6g p1 %.6g p2 %.6g k3 %.6g k4 %.6g k5 %.6g k6 %.6g\n", m->dist[0], m->dist[1],
	       m->dist[2], m->dist[3], m->dist[4], m->dist[5], m->dist[6], m->dist[7]);
	if (with_pose) {
		const cl_tf *T = &m->T_P_C;
		printf("T_P_C = [ %.9f, %.9f, %.9f, %.4f,\n          %.9f, %.9f, %.9f, %.4f,\n"
		       "          %.9f, %.9f, %.9f, %.4f,\n          0, 0, 0, 1 ]\n",
		       T->r[0], T->r[1], T->r[2], T->t[0], T->r[3], T->r[4], T->r[5], T->t[1], T->r[6], T->r[7], T->r[8],
		       T->t[2]);
		/* where the optical axis meets the pallet top: a quick plausibility check */
		double o[3], d[3];
		if (cl_camera_ray(m, m->cx, m->cy, o, d) == 0 && fabs(d[2]) > 1e-9)
			printf("optical axis meets the pallet top (z = 0) at x %.2f y %.2f mm, from %.1f mm away\n",
			       o[0] - o[2] / d[2] * d[0], o[1] - o[2] / d[2] * d[1], -o[2] / d[2]);
	}
}

/* "a,b,c" -> n numbers */
static int parse_numbers(const char *s, double *out, int min_n, int max_n)
{
	int n = 0;
	const char *p = s;
	while (*p && n < max_n) {
		char *end;
		double v = strtod(p, &end);
		if (end == p || !isfinite(v))
			return -1;
		out[n++] = v;
		p = end;
		while (*p == ',' || *p == ' ')
			p++;
	}
	return *p || n < min_n ? -1 : n;
}

static int board_args(const char *board_s, const char *square_s, cl_calib_board *b, const char *what)
{
	if (!board_s || !square_s) {
		fprintf(stderr, "clamplessctl calib %s: --board COLSxROWS and --square MM are required\n", what);
		return 2;
	}
	char *end;
	double sq = strtod(square_s, &end);
	if (*end || !(sq > 0)) {
		fprintf(stderr, "clamplessctl calib %s: --square '%s': expected a size in mm > 0\n", what, square_s);
		return 2;
	}
	if (cl_calib_board_parse(board_s, sq, b) < 0) {
		fprintf(stderr, "clamplessctl calib %s: %s\n", what, cl_err_msg());
		return 2;
	}
	return 0;
}

static int calib_camera(int argc, char **argv)
{
	const char *board_s = NULL, *square_s = NULL, *out = "camera.yml";
	unsigned flags = 0;
	const char **files = calloc((size_t)argc, sizeof *files);
	int nf = 0;
	if (!files)
		return 1;
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if ((!strcmp(a, "--board") || !strcmp(a, "--square") || !strcmp(a, "--out")) && i + 1 < argc) {
			*(!strcmp(a, "--board") ? &board_s : !strcmp(a, "--square") ? &square_s : &out) = argv[++i];
		} else if (!strcmp(a, "--tangential")) {
			flags |= CL_CALIB_TANGENTIAL;
		} else if (!strcmp(a, "--k3")) {
			flags |= CL_CALIB_K3;
		} else if (!strcmp(a, "--rational")) {
			flags |= CL_CALIB_RATIONAL;
		} else if (a[0] == '-') {
			fprintf(stderr, "clamplessctl calib camera: unknown or incomplete option '%s'\n", a);
			free(files);
			return 2;
		} else {
			files[nf++] = a;
		}
	}
	cl_calib_board b;
	int rc = board_args(board_s, square_s, &b, "camera");
	if (rc || nf < 3) {
		if (!rc)
			fprintf(stderr, "clamplessctl calib camera: %d images given; at least 3 are needed (15-25 advised)\n",
				nf);
		free(files);
		return 2;
	}
	cl_camera_model m;
	memset(&m, 0, sizeof m);
	m.T_P_C = cl_tf_identity();
	cl_calib_view *views = calloc((size_t)nf, sizeof *views);
	cl_calib_result res;
	if (!views) {
		free(files);
		return 1;
	}
	rc = cl_calib_camera_files(files, nf, &b, flags, &m, views, &res);
	if (rc < 0) {
		free(views);
		free(files);
		return fail("camera");
	}
	for (int i = 0; i < nf; i++) {
		if (views[i].found)
			printf("%s: rms %.4f px, board %.0f mm away\n", files[i], views[i].rms_px, views[i].T_C_B.t[2]);
		else
			printf("%s: board not found, rejected\n", files[i]);
	}
	printf("used %d of %d images, rms %.4f px\n", res.n_used, nf, res.rms_px);
	print_model(&m, 0);
	printf("standard deviations: fx %.3f fy %.3f cx %.3f cy %.3f px\n", res.std_fx, res.std_fy, res.std_cx,
	       res.std_cy);
	if (res.rms_px > 0.5)
		printf("warning: rms above 0.5 px: blurred or moving images, or a board that is not flat\n");
	rc = cl_calib_save(out, &m, 0, res.rms_px);
	free(views);
	free(files);
	if (rc < 0)
		return fail("camera");
	printf("wrote %s (run `clamplessctl calib pallet` next for T_P_C)\n", out);
	return 0;
}

static int calib_pallet(int argc, char **argv)
{
	const char *board_s = NULL, *square_s = NULL, *cam_path = NULL, *out = NULL, *at_s = NULL, *tpb_s = NULL,
		   *image = NULL;
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		const char **dst = !strcmp(a, "--board") ? &board_s : !strcmp(a, "--square") ? &square_s :
				   !strcmp(a, "--camera") ? &cam_path : !strcmp(a, "--out") ? &out :
				   !strcmp(a, "--board-at") ? &at_s : !strcmp(a, "--T_P_B") ? &tpb_s : NULL;
		if (dst && i + 1 < argc) {
			*dst = argv[++i];
		} else if (a[0] == '-' && !(a[1] >= '0' && a[1] <= '9')) {
			fprintf(stderr, "clamplessctl calib pallet: unknown or incomplete option '%s'\n", a);
			return 2;
		} else if (!image) {
			image = a;
		} else {
			fprintf(stderr, "clamplessctl calib pallet: one image only ('%s' is extra)\n", a);
			return 2;
		}
	}
	cl_calib_board b;
	int rc = board_args(board_s, square_s, &b, "pallet");
	if (rc)
		return rc;
	if (!cam_path || !image || (!at_s == !tpb_s)) {
		fprintf(stderr, "clamplessctl calib pallet: --camera FILE, one of --board-at / --T_P_B, and an image "
				"are required\n");
		return 2;
	}
	cl_tf T_P_B;
	double v[16];
	if (at_s) {
		int n = parse_numbers(at_s, v, 3, 4);
		if (n < 0) {
			fprintf(stderr, "clamplessctl calib pallet: --board-at '%s': expected X,Y,Z[,YAW_DEG]\n", at_s);
			return 2;
		}
		/* face up: B's z points down into the pallet, B's x turned by yaw from the pallet's x */
		T_P_B = cl_tf_from_rpy(M_PI, 0, n == 4 ? v[3] * DEG : 0, v);
	} else if (parse_numbers(tpb_s, v, 16, 16) < 0 || cl_tf_from_m16(v, "--T_P_B", &T_P_B) < 0) {
		fprintf(stderr, "clamplessctl calib pallet: --T_P_B: expected 16 numbers of a rigid transform%s%s\n",
			cl_err_msg()[0] ? ": " : "", cl_err_msg());
		return 2;
	}
	cl_camera_model m;
	if (cl_calib_load(cam_path, &m, 1) < 0)
		return fail("pallet");
	cl_image img;
	if (cl_image_load(image, &img) < 0)
		return fail("pallet");
	double rms;
	rc = cl_calib_pallet(&m, &img, &b, &T_P_B, &rms);
	cl_image_finish(&img);
	if (rc < 0)
		return fail("pallet");
	printf("%s: board found, reprojection rms %.4f px\n", image, rms);
	print_model(&m, 1);
	if (!out)
		out = cam_path;
	if (cl_calib_save(out, &m, 1, rms) < 0)
		return fail("pallet");
	printf("wrote %s\n", out);
	return 0;
}

static int json_m16(json_t *a, const char *what, cl_tf *T)
{
	double m[16];
	if (!json_is_array(a) || json_array_size(a) != 16)
		return cl_errorf(-CL_EFORMAT, "%s: expected 16 numbers", what);
	for (size_t i = 0; i < 16; i++) {
		json_t *e = json_array_get(a, i);
		if (!json_is_number(e))
			return cl_errorf(-CL_EFORMAT, "%s: element %zu is not a number", what, i);
		m[i] = json_number_value(e);
	}
	return cl_tf_from_m16(m, what, T);
}

/* One view's pixels: inline "uv" pairs, or the line extracted from "image". uv is malloc'd. */
static int view_pixels(json_t *v, const char *vname, const char *json_path, const cl_laserline_params *lp,
		       const cl_camera_model *cam, double **uv, uint32_t *n)
{
	json_t *juv = json_object_get(v, "uv"), *jimg = json_object_get(v, "image");
	*uv = NULL;
	*n = 0;
	if (json_is_array(juv)) {
		size_t k = json_array_size(juv);
		*uv = malloc(sizeof(double) * 2 * (k ? k : 1));
		if (!*uv)
			return -12;
		for (size_t i = 0; i < k; i++) {
			json_t *p = json_array_get(juv, i);
			if (!json_is_array(p) || json_array_size(p) != 2 || !json_is_number(json_array_get(p, 0)) ||
			    !json_is_number(json_array_get(p, 1)))
				return cl_errorf(-CL_EFORMAT, "%s: %s.uv[%zu]: expected [u, v]", json_path, vname, i);
			(*uv)[2 * i] = json_number_value(json_array_get(p, 0));
			(*uv)[2 * i + 1] = json_number_value(json_array_get(p, 1));
		}
		*n = (uint32_t)k;
		return 0;
	}
	if (!json_is_string(jimg))
		return cl_errorf(-CL_EFORMAT, "%s: %s: needs \"uv\" or \"image\"", json_path, vname);
	char path[1024];
	const char *rel = json_string_value(jimg), *slash = strrchr(json_path, '/');
	if (rel[0] == '/' || !slash)
		snprintf(path, sizeof path, "%s", rel);
	else
		snprintf(path, sizeof path, "%.*s/%s", (int)(slash - json_path), json_path, rel);
	cl_image img;
	int rc = cl_image_load(path, &img);
	if (rc < 0)
		return rc;
	if (img.width != cam->width || img.height != cam->height) {
		cl_image_finish(&img);
		return cl_errorf(-CL_EFORMAT, "%s: %ux%u, the camera model is %ux%u", path, img.width, img.height,
				 cam->width, cam->height);
	}
	cl_profile prof;
	uint32_t cap = lp->along_rows ? img.height : img.width;
	if ((rc = cl_profile_init(&prof, cap)) < 0) {
		cl_image_finish(&img);
		return rc;
	}
	rc = cl_laserline_extract(lp, img.data, img.width, img.height, img.stride, &prof);
	cl_image_finish(&img);
	if (rc >= 0) {
		*uv = malloc(sizeof(double) * 2 * cap);
		if (!*uv)
			rc = -12;
	}
	if (rc >= 0) {
		for (uint32_t i = 0; i < prof.n; i++) {
			const cl_line_point *p = &prof.pts[i];
			if (!(p->flags & CL_LINE_FOUND) || (p->flags & CL_LINE_MULTI))
				continue; /* a reflection's choice is not for calibration */
			(*uv)[2 * *n] = prof.along_rows ? p->pos : i;
			(*uv)[2 * *n + 1] = prof.along_rows ? i : p->pos;
			(*n)++;
		}
		printf("%s: %u line points\n", path, *n);
		rc = 0;
	}
	cl_profile_finish(&prof);
	return rc;
}

static int calib_laser(int argc, char **argv)
{
	const char *cam_path = NULL, *cfg_path = NULL, *views_path = NULL;
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		const char **dst = !strcmp(a, "--camera") ? &cam_path : !strcmp(a, "--config") ? &cfg_path :
				   !strcmp(a, "--views") ? &views_path : NULL;
		if (dst && i + 1 < argc) {
			*dst = argv[++i];
		} else {
			fprintf(stderr, "clamplessctl calib laser: unknown or incomplete option '%s'\n", a);
			return 2;
		}
	}
	if (!cam_path || !cfg_path || !views_path) {
		fprintf(stderr, "clamplessctl calib laser: --camera, --config and --views are required\n");
		return 2;
	}
	cl_camera_model cam;
	if (cl_calib_load(cam_path, &cam, 0) < 0)
		return fail("laser");
	cl_config *cfg;
	if (cl_config_load(cfg_path, &cfg) < 0)
		return fail("laser");
	double m16[16];
	cl_tf T_W_P;
	cl_laserline_params lp = cl_laserline_params_default();
	int rc;
	if ((rc = cl_config_require(cfg, "cell.T_W_P")) < 0 || (rc = cl_config_doubles(cfg, "cell.T_W_P", m16, 16)) < 0 ||
	    (rc = cl_tf_from_m16(m16, "cell.T_W_P", &T_W_P)) < 0 ||
	    (cl_config_has(cfg, "laserline") && (rc = cl_laserline_params_from_config(cfg, "laserline", &lp)) < 0)) {
		cl_config_destroy(cfg);
		return fail("laser");
	}
	cl_config_destroy(cfg);
	cl_tf T_P_W = cl_tf_inv(&T_W_P);
	json_error_t jerr;
	json_t *root = json_load_file(views_path, 0, &jerr);
	if (!root) {
		fprintf(stderr, "clamplessctl calib laser: %s:%d: %s\n", views_path, jerr.line, jerr.text);
		return 1;
	}
	json_t *jv = json_object_get(root, "views");
	size_t nv = json_is_array(jv) ? json_array_size(jv) : 0;
	if (!nv) {
		fprintf(stderr, "clamplessctl calib laser: %s: expected {\"views\": [ ... ]}\n", views_path);
		json_decref(root);
		return 1;
	}
	cl_laser_view *views = calloc(nv, sizeof *views);
	double **uvs = calloc(nv, sizeof *uvs);
	rc = views && uvs ? 0 : -12;
	for (size_t k = 0; k < nv && rc >= 0; k++) {
		json_t *v = json_array_get(jv, k);
		char vname[32];
		snprintf(vname, sizeof vname, "views[%zu]", k);
		char what[80];
		snprintf(what, sizeof what, "%s: %s.T_W_T", views_path, vname);
		json_t *h = json_object_get(v, "height_mm");
		if (!json_is_object(v) || (rc = json_m16(json_object_get(v, "T_W_T"), what, &views[k].T_W_T)) < 0)
			break;
		if (!json_is_number(h)) {
			rc = cl_errorf(-CL_EFORMAT, "%s: %s.height_mm: expected a number (mm)", views_path, vname);
			break;
		}
		views[k].height_mm = json_number_value(h);
		rc = view_pixels(v, vname, views_path, &lp, &cam, &uvs[k], &views[k].n);
		views[k].uv = uvs[k];
	}
	json_decref(root);
	cl_laser_fit fit;
	if (rc >= 0)
		rc = cl_calib_laser(&cam, &T_P_W, views, (int)nv, &fit);
	for (size_t k = 0; uvs && k < nv; k++)
		free(uvs[k]);
	free(uvs);
	free(views);
	if (rc < 0)
		return fail("laser");
	printf("laser plane in T: n = (%.9f, %.9f, %.9f), d = %.4f mm\n", fit.plane_T.n[0], fit.plane_T.n[1],
	       fit.plane_T.n[2], fit.plane_T.d);
	printf("residuals over %u points: rms %.4f mm, max %.4f mm; spread across the line %.1f mm\n", fit.n_points,
	       fit.rms_mm, fit.max_mm, fit.spread_mm);
	if (fit.weak)
		printf("warning: the poses are too alike to fix the plane's tilt about the line: vary the flange height "
		       "or tilt, or add a gauge block\n");
	const cl_tf *T = &fit.T_T_L;
	printf("T_T_L = [ %.12f, %.12f, %.12f, %.4f,\n          %.12f, %.12f, %.12f, %.4f,\n"
	       "          %.12f, %.12f, %.12f, %.4f,\n          0.0, 0.0, 0.0, 1.0 ];\n",
	       T->r[0], T->r[1], T->r[2], T->t[0], T->r[3], T->r[4], T->r[5], T->t[1], T->r[6], T->r[7], T->r[8], T->t[2]);
	return fit.weak ? 1 : 0;
}

int cmd_calib(int argc, char **argv)
{
	if (argc < 2 || !strcmp(argv[1], "--help") || !strcmp(argv[1], "-h")) {
		usage(argc < 2 ? stderr : stdout);
		return argc < 2 ? 2 : 0;
	}
	const char *sub = argv[1];
	if (!strcmp(sub, "camera"))
		return calib_camera(argc - 1, argv + 1);
	if (!strcmp(sub, "pallet"))
		return calib_pallet(argc - 1, argv + 1);
	if (!strcmp(sub, "laser"))
		return calib_laser(argc - 1, argv + 1);
	if (!strcmp(sub, "show") || !strcmp(sub, "default")) {
		if (argc != 3) {
			usage(stderr);
			return 2;
		}
		cl_camera_model m;
		if (!strcmp(sub, "default")) {
			cl_camera_model_default_cell(&m);
			if (cl_calib_save(argv[2], &m, 1, -1) < 0)
				return fail(sub);
			printf("wrote %s\n", argv[2]);
			return 0;
		}
		int has = cl_calib_load(argv[2], &m, 1);
		if (has < 0)
			return fail(sub);
		print_model(&m, has);
		if (!has)
			printf("no T_P_C yet: run `clamplessctl calib pallet`\n");
		return 0;
	}
	fprintf(stderr, "clamplessctl calib: unknown subcommand '%s'\n", sub);
	usage(stderr);
	return 2;
}
