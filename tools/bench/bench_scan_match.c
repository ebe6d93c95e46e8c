/* bench_scan_match: the matcher on the cell's own kind of scan. Random pallets (the shipped models, 1 to 8 parts)
 * are swept as the daemon sweeps them: each frame rendered by cellsim's renderer with the true camera, its laser
 * line extracted, triangulated with the calibrated camera (config/camera_sim.yml) through the undistortion map,
 * the profiles gathered into one cloud, matched, and scored against the pallet's truth. bench_match's synthetic
 * clouds sample the models directly; these carry what a scan does: shadows, occlusion splitting parts into
 * pieces, edges blurred by the stripe's width, lopsided stripes, the calibration's residual.
 *
 * Two rows: parts as the cell lays them (sim.rest = upright: the face the recipe grips from up) and on any
 * stable face (standing pins, brackets on their backs). Same figures as bench_match, `bench: scan_match.*`. */
#include "clampless/calib.h"
#include "clampless/camera_model.h"
#include "clampless/cell.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/laserline.h"
#include "clampless/log.h"
#include "clampless/match.h"
#include "clampless/render.h"
#include "clampless/scene.h"
#include "clampless/triangulate.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#define MAX_SAMPLES 1024

static const struct {
	const char *name, *file, *sym;
} models[] = { { "plate", "config/models/plate.stl", "z:2,flip" },
	       { "bracket", "config/models/bracket.stl", "none" },
	       { "pin", "config/models/pin.stl", "z:2" } };
enum { N_MODELS = 3 };

struct row {
	const char *name;
	int scenes, parts, parts_seen, found, missed, missed_seen, fp, ambiguous, unknown, n_t, n_pick, n_time8;
	double terr[MAX_SAMPLES], rerr[MAX_SAMPLES], pick_r[MAX_SAMPLES], pick_t[MAX_SAMPLES], time_ms[MAX_SAMPLES],
		time8[MAX_SAMPLES];
	double points;
	int model_of[MAX_SAMPLES]; /* the model of terr/rerr[i] */
};

static double now_ms(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

static int cmp_d(const void *a, const void *b)
{
	double x = *(const double *)a, y = *(const double *)b;
	return x < y ? -1 : x > y;
}

static double quantile(const double *v, int n, double q)
{
	if (n <= 0)
		return NAN;
	double *s = malloc(sizeof *s * (size_t)n);
	memcpy(s, v, sizeof *s * (size_t)n);
	qsort(s, (size_t)n, sizeof *s, cmp_d);
	double k = q * (n - 1);
	int i = (int)floor(k);
	double r = i + 1 < n ? s[i] + (k - i) * (s[i + 1] - s[i]) : s[n - 1];
	free(s);
	return r;
}

struct cell {
	cl_config *cfg;
	cl_cell_geometry geo;
	cl_camera_model cam_true, cam_cal;
	cl_undistort_map *map;
	cl_triangulate_params tri;
	cl_laserline_params line;
	cl_renderer *renderer;
	cl_scene *scene;
	double sweep_start[2], sweep_end[2], sweep_height, sweep_yaw, step_mm;
	uint8_t *img;
	cl_profile prof;
	cl_profile3d *p3;
};

static int cell_open(struct cell *c)
{
	char path[512];
	const char *rel;
	double yaw_deg, speed, fps;
	cl_render_params rp;
	cl_render_params_default(&rp);
	int rc;
	if ((rc = cl_config_load("config/sim.conf", &c->cfg)) < 0 ||
	    (rc = cl_cell_geometry_from_config(c->cfg, "cell", &c->geo)) < 0 ||
	    (rc = cl_config_string(c->cfg, "cell.camera_calibration", "camera_sim.yml", &rel)) < 0 ||
	    (rc = cl_config_resolve_path(c->cfg, rel, path, sizeof path)) < 0 ||
	    (rc = cl_calib_load(path, &c->cam_cal, 0)) < 0 ||
	    (rc = cl_config_doubles(c->cfg, "sweep.start", c->sweep_start, 2)) < 0 ||
	    (rc = cl_config_doubles(c->cfg, "sweep.end", c->sweep_end, 2)) < 0 ||
	    (rc = cl_config_double(c->cfg, "sweep.height", 300, 50, 2000, &c->sweep_height)) < 0 ||
	    (rc = cl_config_double(c->cfg, "sweep.yaw_deg", 0, -360, 360, &yaw_deg)) < 0 ||
	    (rc = cl_config_double(c->cfg, "sweep.speed_mm_s", 100, 1, 2000, &speed)) < 0 ||
	    (rc = cl_config_double(c->cfg, "camera.fps", 100, 1, 1000, &fps)) < 0 ||
	    (rc = cl_render_params_from_config(c->cfg, "sim.render", &rp)) < 0)
		return rc;
	c->sweep_yaw = yaw_deg * M_PI / 180;
	c->step_mm = speed / fps;
	cl_camera_model_default_cell(&c->cam_true); /* what cellsim renders with; the daemon has the calibration */
	cl_triangulate_params_default(&c->tri);
	c->line = cl_laserline_params_default();
	if ((rc = cl_triangulate_params_from_config(c->cfg, &c->tri)) < 0 ||
	    (rc = cl_laserline_params_from_config(c->cfg, "laserline", &c->line)) < 0 ||
	    (rc = cl_undistort_map_create(&c->cam_cal, &c->map)) < 0)
		return rc;
	c->tri.map = c->map;
	if ((rc = cl_renderer_create(&c->cam_true, &rp, &c->renderer)) < 0 ||
	    (rc = cl_scene_create(c->geo.pallet_size, &c->scene)) < 0)
		return rc;
	for (int i = 0; i < N_MODELS; i++)
		if ((rc = cl_scene_load_model(c->scene, models[i].name, models[i].file)) < 0)
			return rc;
	uint32_t w = c->cam_true.width, h = c->cam_true.height;
	c->img = malloc((size_t)w * h);
	uint32_t cap = c->line.along_rows ? h : w;
	c->p3 = malloc(cl_profile3d_size(cap));
	if (!c->img || !c->p3 || cl_profile_init(&c->prof, cap) < 0)
		return cl_errorf(-ENOMEM, "bench_scan_match: out of memory");
	c->p3->capacity = cap;
	return 0;
}

static void cell_close(struct cell *c)
{
	cl_profile_finish(&c->prof);
	free(c->p3);
	free(c->img);
	cl_scene_destroy(c->scene);
	cl_renderer_destroy(c->renderer);
	cl_undistort_map_destroy(c->map);
	cl_config_destroy(c->cfg);
}

/* The daemon's sweep over the scene, frame by frame, into one cloud. */
static int sweep(struct cell *c, uint64_t frame0, cl_cloud *cloud, double *frame_ms)
{
	int rc = cl_renderer_set_scene(c->renderer, c->scene);
	if (rc < 0)
		return rc;
	cloud->n = 0;
	double dx = c->sweep_end[0] - c->sweep_start[0], dy = c->sweep_end[1] - c->sweep_start[1];
	int frames = (int)floor(hypot(dx, dy) / c->step_mm) + 1;
	double t0 = now_ms();
	for (int k = 0; k < frames; k++) {
		double f = frames > 1 ? (double)k / (frames - 1) : 0;
		double t[3] = { c->sweep_start[0] + f * dx, c->sweep_start[1] + f * dy, c->sweep_height };
		cl_tf T_P_T = cl_tf_from_rpy(M_PI, 0, c->sweep_yaw, t), T_W_T = cl_tf_mul(&c->geo.T_W_P, &T_P_T);
		cl_tf T_P_L = cl_render_laser_pose(&c->geo.T_W_P, &T_W_T, &c->geo.T_T_L);
		if ((rc = cl_renderer_render(c->renderer, &T_P_L, frame0 + (uint64_t)k, c->img, c->cam_true.width, NULL)) < 0 ||
		    (rc = cl_laserline_extract(&c->line, c->img, c->cam_true.width, c->cam_true.height, c->cam_true.width,
					       &c->prof)) < 0)
			return rc;
		cl_plane laser = cl_plane_from_tf(&T_P_L);
		if ((rc = cl_triangulate_profile(&c->cam_cal, &c->tri, &laser, &c->prof, c->p3)) < 0)
			return rc;
		if ((rc = cl_cloud_reserve(cloud, cloud->n + c->p3->n)) < 0)
			return rc;
		for (uint32_t i = 0; i < c->p3->n; i++) {
			float *q = &cloud->xyz[3 * (cloud->n + i)];
			q[0] = c->p3->pts[i].x;
			q[1] = c->p3->pts[i].y;
			q[2] = c->p3->pts[i].z;
		}
		cloud->n += c->p3->n;
	}
	*frame_ms = (now_ms() - t0) / frames;
	return frames;
}

static cl_match *make_matcher(void)
{
	cl_match_params p;
	cl_match_params_default(&p);
	cl_match *m;
	if (cl_match_create(&p, &m) < 0)
		return NULL;
	for (int i = 0; i < N_MODELS; i++) {
		double store[64][9];
		cl_match_symmetry sym;
		if (cl_match_symmetry_parse(models[i].sym, &sym, store) < 0 ||
		    cl_match_add_file(m, models[i].name, models[i].file, &sym) < 0) {
			cl_match_destroy(m);
			return NULL;
		}
	}
	return m;
}

/* Scan points on a part: above the pallet (z > 1 mm) and inside its model's bounding box grown by 1 mm, in its
 * true pose. A part the laser or the camera never reached (outside the fan, in another's shadow) has none. */
static int points_on(const cl_scene *sc, int part, const cl_cloud *cloud)
{
	const cl_scene_part *pt = &sc->parts[part];
	const cl_mesh *mesh = &sc->models[pt->model].mesh;
	float lo[3] = { 1e30f, 1e30f, 1e30f }, hi[3] = { -1e30f, -1e30f, -1e30f };
	for (uint32_t i = 0; i < mesh->n_vertices; i++)
		for (int d = 0; d < 3; d++) {
			lo[d] = fminf(lo[d], mesh->vertices[3 * i + d] - 1);
			hi[d] = fmaxf(hi[d], mesh->vertices[3 * i + d] + 1);
		}
	cl_tf Ti = cl_tf_inv(&pt->T_P_M);
	int n = 0;
	for (size_t i = 0; i < cloud->n; i++) {
		const float *p = &cloud->xyz[3 * i];
		if (!(p[2] > 1))
			continue;
		double q[3], pp[3] = { p[0], p[1], p[2] };
		cl_tf_apply(&Ti, pp, q);
		if (q[0] >= lo[0] && q[0] <= hi[0] && q[1] >= lo[1] && q[1] <= hi[1] && q[2] >= lo[2] && q[2] <= hi[2])
			n++;
	}
	return n;
}

/* Each truth part against the unused detection of its model nearest to it (within 10 mm); what is left over is
 * a false positive. Parts with fewer than SEEN_POINTS scan points on them count apart (not seen). */
#define SEEN_POINTS 1000
static void score(const cl_match *m, const cl_scene *sc, const cl_cloud *cloud, const cl_match_result *r,
		  struct row *row)
{
	char used[256] = { 0 };
	for (int i = 0; i < sc->n_parts; i++) {
		const cl_scene_part *pt = &sc->parts[i];
		int best = -1;
		double best_t = 10, best_a = 0;
		for (size_t k = 0; k < r->n_detections && k < sizeof used; k++) {
			if (used[k] || strcmp(models[r->detections[k].model].name, sc->models[pt->model].name))
				continue;
			double a, t;
			if (cl_match_pose_error(m, r->detections[k].model, &r->detections[k].T_P_M, &pt->T_P_M, &a, &t) < 0)
				continue;
			if (t < best_t) {
				best_t = t;
				best_a = a;
				best = (int)k;
			}
		}
		row->parts++;
		int seen = points_on(sc, i, cloud);
		if (seen >= SEEN_POINTS)
			row->parts_seen++;
		if (best < 0) {
			row->missed++;
			row->missed_seen += seen >= SEEN_POINTS;
			const cl_tf *T = &pt->T_P_M;
			printf("#   missed: %s at (%.1f, %.1f, %.1f), its z axis (%.2f, %.2f, %.2f), %d scan points on it\n",
			       sc->models[pt->model].name, T->t[0], T->t[1], T->t[2], T->r[2], T->r[5], T->r[8], seen);
			continue;
		}
		if (best_t > 1 || best_a > 2 * M_PI / 180)
			printf("#   off: %s at (%.1f, %.1f, %.1f), z axis (%.2f, %.2f, %.2f): %.2f mm %.2f deg%s\n",
			       sc->models[pt->model].name, pt->T_P_M.t[0], pt->T_P_M.t[1], pt->T_P_M.t[2], pt->T_P_M.r[2],
			       pt->T_P_M.r[5], pt->T_P_M.r[8], best_t, best_a * 180 / M_PI,
			       r->detections[best].ambiguous ? " (ambiguous)" : "");
		used[best] = 1;
		row->found++;
		if (row->n_t < MAX_SAMPLES) {
			row->model_of[row->n_t] = r->detections[best].model;
			row->terr[row->n_t] = best_t;
			row->rerr[row->n_t++] = best_a * 180 / M_PI;
		}
		if (r->detections[best].ambiguous)
			row->ambiguous++;
		else if (row->n_pick < MAX_SAMPLES) {
			row->pick_t[row->n_pick] = best_t;
			row->pick_r[row->n_pick++] = best_a * 180 / M_PI;
		}
	}
	for (size_t k = 0; k < r->n_detections && k < sizeof used; k++)
		if (!used[k]) {
			row->fp++;
			const cl_tf *T = &r->detections[k].T_P_M;
			printf("#   false: %s at (%.1f, %.1f, %.1f)%s\n", models[r->detections[k].model].name, T->t[0], T->t[1],
			       T->t[2], r->detections[k].ambiguous ? " (ambiguous)" : "");
		}
	row->unknown += r->unknown_clusters;
}

static const char *save_dir; /* --save DIR: each pallet's cloud (PLY) and truth (scene JSON), for clamplessctl */

static int run_row(struct cell *c, cl_match *m, struct row *row, int upright, int pallets, int verbose)
{
	cl_cloud cloud;
	if (cl_cloud_init(&cloud, 1 << 18, false) < 0)
		return -1;
	double frame_ms_sum = 0;
	int frames = 0;
	for (int k = 0; k < pallets; k++) {
		int n = 1 + k % 8, mods[8];
		uint64_t x = 0x9E3779B97F4A7C15ull * (uint64_t)(k + 1 + 1000 * upright);
		for (int i = 0; i < n; i++) {
			x ^= x >> 33;
			x *= 0xff51afd7ed558ccdull;
			x ^= x >> 33;
			mods[i] = (int)(x % N_MODELS);
		}
		cl_scene_clear_parts(c->scene);
		c->scene->rest_upright = upright;
		/* a full pallet (no room for another upright plate) is scanned with the parts it holds */
		if (cl_scene_place_random(c->scene, mods, n, (uint64_t)(k + 1 + 1000 * upright), 5.0) < 0 &&
		    c->scene->n_parts == 0) {
			fprintf(stderr, "bench_scan_match: pallet %d: %s\n", k, cl_err_msg());
			continue;
		}
		n = c->scene->n_parts;
		double fms;
		int nf = sweep(c, (uint64_t)k * 100000, &cloud, &fms);
		if (nf < 0) {
			fprintf(stderr, "bench_scan_match: pallet %d: %s\n", k, cl_err_msg());
			cl_cloud_finish(&cloud);
			return -1;
		}
		if (save_dir) {
			char path[600];
			snprintf(path, sizeof path, "%s/%s_%02d.ply", save_dir, row->name, k);
			if (cl_cloud_write_ply(path, &cloud, CL_PLY_BINARY_LE) < 0)
				fprintf(stderr, "bench_scan_match: %s\n", cl_err_msg());
			snprintf(path, sizeof path, "%s/%s_%02d.json", save_dir, row->name, k);
			if (cl_scene_write_json(c->scene, path) < 0)
				fprintf(stderr, "bench_scan_match: %s\n", cl_err_msg());
		}
		frame_ms_sum += fms * nf;
		frames += nf;
		cl_match_result r;
		if (cl_match_run(m, &cloud, &r) < 0) {
			fprintf(stderr, "bench_scan_match: pallet %d: %s\n", k, cl_err_msg());
			cl_cloud_finish(&cloud);
			return -1;
		}
		int before_missed = row->missed, before_fp = row->fp;
		score(m, c->scene, &cloud, &r, row);
		row->scenes++;
		row->points += (double)cloud.n;
		if (row->scenes <= MAX_SAMPLES)
			row->time_ms[row->scenes - 1] = r.time_ms;
		if (n == 8 && row->n_time8 < MAX_SAMPLES)
			row->time8[row->n_time8++] = r.time_ms;
		if (verbose || row->missed != before_missed || row->fp != before_fp)
			printf("# %s pallet %2d: %d parts, %zu points, %d clusters: %zu detections, missed %d, false %d, "
			       "%.1f ms\n", row->name, k, n, cloud.n, r.n_clusters, r.n_detections, row->missed - before_missed,
			       row->fp - before_fp, r.time_ms);
		cl_match_result_finish(&r);
	}
	printf("# %s: %d frames, rendered + extracted + triangulated in %.2f ms a frame\n", row->name, frames,
	       frames ? frame_ms_sum / frames : 0);
	cl_cloud_finish(&cloud);
	return 0;
}

/* Errors of one model's detections (the row's medians and p95 hide which part they come from). */
static void print_model_errors(const struct row *r)
{
	for (int mi = 0; mi < N_MODELS; mi++) {
		double t[MAX_SAMPLES], a[MAX_SAMPLES];
		int n = 0;
		for (int i = 0; i < r->n_t; i++)
			if (r->model_of[i] == mi) {
				t[n] = r->terr[i];
				a[n++] = r->rerr[i];
			}
		printf("# %-8s %-8s %3d found: trans med/p95/max %.4f / %.4f / %.4f mm, rot med/p95/max %.4f / %.4f / %.4f deg\n",
		       r->name, models[mi].name, n, quantile(t, n, 0.5), quantile(t, n, 0.95), quantile(t, n, 1.0),
		       quantile(a, n, 0.5), quantile(a, n, 0.95), quantile(a, n, 1.0));
	}
}

static void print_row(const struct row *r, const char *prefix)
{
	int ns = r->scenes < MAX_SAMPLES ? r->scenes : MAX_SAMPLES;
	printf("bench: %s.scenes %d count\n", prefix, r->scenes);
	printf("bench: %s.parts %d count\n", prefix, r->parts);
	printf("bench: %s.points_per_scene %.0f points\n", prefix, r->scenes ? r->points / r->scenes : 0);
	printf("bench: %s.ms_per_scene %.1f ms\n", prefix, quantile(r->time_ms, ns, 0.5));
	printf("bench: %s.ms_8parts %.1f ms\n", prefix, quantile(r->time8, r->n_time8, 0.5));
	printf("bench: %s.trans_err_median %.4f mm\n", prefix, quantile(r->terr, r->n_t, 0.5));
	printf("bench: %s.trans_err_p95 %.4f mm\n", prefix, quantile(r->terr, r->n_t, 0.95));
	printf("bench: %s.rot_err_median %.4f deg\n", prefix, quantile(r->rerr, r->n_t, 0.5));
	printf("bench: %s.rot_err_p95 %.4f deg\n", prefix, quantile(r->rerr, r->n_t, 0.95));
	printf("bench: %s.pickable_trans_err_p95 %.4f mm\n", prefix, quantile(r->pick_t, r->n_pick, 0.95));
	printf("bench: %s.pickable_rot_err_p95 %.4f deg\n", prefix, quantile(r->pick_r, r->n_pick, 0.95));
	printf("bench: %s.recall %.1f %%\n", prefix, r->parts ? 100.0 * r->found / r->parts : 0);
	printf("bench: %s.parts_seen %d count\n", prefix, r->parts_seen);
	printf("bench: %s.recall_seen %.1f %%\n", prefix,
	       r->parts_seen ? 100.0 * (r->parts_seen - r->missed_seen) / r->parts_seen : 0);
	printf("bench: %s.false_positives %d count\n", prefix, r->fp);
	printf("bench: %s.ambiguous %d count\n", prefix, r->ambiguous);
	printf("bench: %s.unknown_clusters %d count\n", prefix, r->unknown);
}

int main(int argc, char **argv)
{
	int pallets = 16, verbose = 0;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--pallets") && i + 1 < argc)
			pallets = atoi(argv[++i]);
		else if (!strcmp(argv[i], "--save") && i + 1 < argc)
			save_dir = argv[++i];
		else if (!strcmp(argv[i], "-v"))
			verbose = 1;
		else {
			fprintf(stderr, "usage: bench_scan_match [--pallets N] [--save DIR] [-v]   (run from the repository's top)\n");
			return 2;
		}
	}
	if (getenv("BENCH_SCAN_PALLETS"))
		pallets = atoi(getenv("BENCH_SCAN_PALLETS"));
	if (save_dir && mkdir(save_dir, 0777) < 0 && errno != EEXIST) {
		fprintf(stderr, "bench_scan_match: --save %s: %s\n", save_dir, strerror(errno));
		return 1;
	}
	cl_log_set_level(CL_LOG_WARN);
	static struct cell c;
	if (cell_open(&c) < 0) {
		fprintf(stderr, "bench_scan_match: %s\n", cl_err_msg());
		return 1;
	}
	cl_match *m = make_matcher();
	if (!m) {
		fprintf(stderr, "bench_scan_match: %s\n", cl_err_msg());
		cell_close(&c);
		return 1;
	}
	static struct row up = { .name = "upright" }, any = { .name = "any_face" };
	int rc = run_row(&c, m, &up, 1, pallets, verbose);
	if (rc == 0)
		rc = run_row(&c, m, &any, 0, pallets, verbose);
	if (rc == 0) {
		print_model_errors(&up);
		print_model_errors(&any);
		print_row(&up, "scan_match");
		print_row(&any, "scan_match.any_face");
		printf("# row (rendered scans)  ms/scene  trans med/p95 mm   rot med/p95 deg   recall (seen)     FP  ambiguous\n");
		const struct row *rows[2] = { &up, &any };
		for (int i = 0; i < 2; i++) {
			const struct row *r = rows[i];
			int ns = r->scenes < MAX_SAMPLES ? r->scenes : MAX_SAMPLES;
			printf("# %-20s %8.1f   %.4f / %.4f   %.4f / %.4f   %5.1f %% (%5.1f %%)  %d  %d\n", r->name,
			       quantile(r->time_ms, ns, 0.5), quantile(r->terr, r->n_t, 0.5), quantile(r->terr, r->n_t, 0.95),
			       quantile(r->rerr, r->n_t, 0.5), quantile(r->rerr, r->n_t, 0.95),
			       r->parts ? 100.0 * r->found / r->parts : 0,
			       r->parts_seen ? 100.0 * (r->parts_seen - r->missed_seen) / r->parts_seen : 0, r->fp, r->ambiguous);
		}
	}
	cl_match_destroy(m);
	cell_close(&c);
	return rc == 0 ? 0 : 1;
}
