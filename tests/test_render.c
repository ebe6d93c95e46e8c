/* Renderer: the stripe lands where the camera model says; shadows and occlusion on a box; a sweep over the shipped
 * parts comes back through extraction and triangulation onto the true surfaces. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/bvh.h"
#include "clampless/error.h"
#include "clampless/laserline.h"
#include "clampless/render.h"
#include "clampless/scene.h"
#include "clampless/triangulate.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define W 1600
#define H 1200

static const double pallet[2] = { 350, 260 };
/* config/sim.conf's laser in the flange, and the sweep's flange pose: 300 mm up, tool axis down */
static const cl_tf T_T_L = { .r = { -0.5, 0, 0.8660254037844386, 0, 1, 0, -0.8660254037844386, 0, -0.5 },
			     .t = { 80, 0, 50 } };

static cl_tf laser_at(double flange_x)
{
	cl_tf T_P_T = { .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 }, .t = { flange_x, 130, 300 } };
	return cl_tf_mul(&T_P_T, &T_T_L);
}

/* flange x that puts the line on the pallet top at x0: 80 mm offset + 250 mm * tan 30 deg ahead */
static double flange_for_line(double x0)
{
	return x0 - 80 - 250 * tan(M_PI / 6);
}

static cl_mesh box(double x0, double y0, double z0, double x1, double y1, double z1)
{
	static const uint32_t f[12][3] = { { 0, 2, 1 }, { 0, 3, 2 }, { 4, 5, 6 }, { 4, 6, 7 }, { 0, 1, 5 }, { 0, 5, 4 },
					   { 1, 2, 6 }, { 1, 6, 5 }, { 2, 3, 7 }, { 2, 7, 6 }, { 3, 0, 4 }, { 3, 4, 7 } };
	double c[8][3] = { { x0, y0, z0 }, { x1, y0, z0 }, { x1, y1, z0 }, { x0, y1, z0 },
			   { x0, y0, z1 }, { x1, y0, z1 }, { x1, y1, z1 }, { x0, y1, z1 } };
	cl_mesh m = { .n_vertices = 8, .n_triangles = 12 };
	m.vertices = malloc(sizeof(float) * 24);
	m.triangles = malloc(sizeof(uint32_t) * 36);
	for (int i = 0; i < 8; i++)
		for (int k = 0; k < 3; k++)
			m.vertices[3 * i + k] = (float)c[i][k];
	memcpy(m.triangles, f, sizeof f);
	return m;
}

/* The image column where the laser's line at height z crosses image row v: walk the 3D line (plane cut with
 * z = const) until its projection is on row v (Newton), independently of the renderer's code. */
static double truth_u(const cl_camera_model *cam, const cl_tf *T_P_L, double z, double v)
{
	double n[3] = { T_P_L->r[2], T_P_L->r[5], T_P_L->r[8] };
	double d = n[0] * T_P_L->t[0] + n[1] * T_P_L->t[1] + n[2] * T_P_L->t[2];
	double l[3] = { n[1], -n[0], 0 }; /* n x z */
	double X0[3] = { (d - n[2] * z) / n[0], 0, z }, s = 0, uv[2] = { NAN, NAN };
	for (int it = 0; it < 40; it++) {
		double X[3] = { X0[0] + s * l[0], X0[1] + s * l[1], z }, X2[3] = { X[0] + 1e-3 * l[0], X[1] + 1e-3 * l[1], z };
		double uv2[2];
		cl_camera_project(cam, X, uv);
		cl_camera_project(cam, X2, uv2);
		s -= (uv[1] - v) / ((uv2[1] - uv[1]) / 1e-3);
	}
	return uv[0];
}

struct fixture {
	cl_camera_model cam;
	cl_scene *scene;
	cl_renderer *r;
	uint8_t *img;
	cl_profile prof;
	cl_laserline_params lp;
};

static struct fixture *fixture_new(int noisy)
{
	struct fixture *f = calloc(1, sizeof *f);
	cl_camera_model_default_cell(&f->cam);
	assert_int_equal(cl_scene_create(pallet, &f->scene), 0);
	cl_render_params p;
	cl_render_params_default(&p);
	if (!noisy)
		cl_render_params_noiseless(&p);
	assert_int_equal(cl_renderer_create(&f->cam, &p, &f->r), 0);
	f->img = malloc(W * H);
	assert_int_equal(cl_profile_init(&f->prof, H), 0);
	f->lp = cl_laserline_params_default();
	f->lp.along_rows = 1; /* the cell camera sees the line along its columns */
	return f;
}

static void fixture_free(struct fixture *f)
{
	cl_profile_finish(&f->prof);
	free(f->img);
	cl_renderer_destroy(f->r);
	cl_scene_destroy(f->scene);
	free(f);
}

static void stripe_on_flat_pallet_lands_on_the_camera_model(void **state)
{
	(void)state;
	for (int noisy = 0; noisy < 2; noisy++) {
		struct fixture *f = fixture_new(noisy);
		assert_int_equal(cl_renderer_set_scene(f->r, f->scene), 0);
		const double lines[] = { 20, 100, 175, 260, 340 };
		for (size_t k = 0; k < sizeof lines / sizeof lines[0]; k++) {
			cl_tf T = laser_at(flange_for_line(lines[k]));
			cl_render_stats st;
			assert_int_equal(cl_renderer_render(f->r, &T, k, f->img, W, &st), 0);
			assert_true(st.lit_seen > 1000);
			int n = cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof);
			assert_true(n > 1100); /* the pallet's 260 mm fill 1155 of the 1200 rows */
			double se = 0, mx = 0;
			int cnt = 0;
			for (uint32_t v = 0; v < H; v++) {
				if (!(f->prof.pts[v].flags & CL_LINE_FOUND))
					continue;
				double e = f->prof.pts[v].pos - truth_u(&f->cam, &T, 0, v);
				se += e * e;
				mx = fmax(mx, fabs(e));
				cnt++;
			}
			double rms = sqrt(se / cnt);
			print_message("line x=%.0f %s: %d rows, rms %.4f px, max %.4f px\n", lines[k],
				      noisy ? "noise" : "no noise", cnt, rms, mx);
			if (noisy) {
				assert_true(rms < 0.08);
				assert_true(mx < 0.4);
			} else {
				assert_true(rms < 0.01);
				assert_true(mx < 0.03);
			}
		}
		fixture_free(f);
	}
}

/* The image row where the laser's line at height z crosses column u (a line across the columns). */
static double truth_v(const cl_camera_model *cam, const cl_tf *T_P_L, double z, double u)
{
	double n[3] = { T_P_L->r[2], T_P_L->r[5], T_P_L->r[8] };
	double d = n[0] * T_P_L->t[0] + n[1] * T_P_L->t[1] + n[2] * T_P_L->t[2];
	double l[3] = { n[1], -n[0], 0 };
	double X0[3] = { 0, (d - n[2] * z) / n[1], z }, s = 0, uv[2] = { NAN, NAN };
	for (int it = 0; it < 40; it++) {
		double X[3] = { X0[0] + s * l[0], X0[1] + s * l[1], z }, X2[3] = { X[0] + 1e-3 * l[0], X[1] + 1e-3 * l[1], z };
		double uv2[2];
		cl_camera_project(cam, X, uv);
		cl_camera_project(cam, X2, uv2);
		s -= (uv[0] - u) / ((uv2[0] - uv[0]) / 1e-3);
	}
	return uv[1];
}

/* The flange turned 90 degrees about its axis (as the daemon may sweep): the line runs across the image's
 * columns and the renderer walks columns, splatting down them; extracted per column it lands on the model too. */
static void stripe_across_the_columns(void **state)
{
	(void)state;
	struct fixture *f = fixture_new(0);
	f->lp.along_rows = 0;
	cl_profile_finish(&f->prof);
	assert_int_equal(cl_profile_init(&f->prof, W), 0);
	assert_int_equal(cl_renderer_set_scene(f->r, f->scene), 0);
	const double ys[] = { 40, 130, 220 };
	for (size_t k = 0; k < 3; k++) {
		/* x_T along the pallet's y, y_T along its x: the fan spans x, the line lies along x */
		cl_tf T_P_T = { .r = { 0, 1, 0, 1, 0, 0, 0, 0, -1 }, .t = { 175, ys[k] - 80 - 250 * tan(M_PI / 6), 300 } };
		cl_tf T = cl_tf_mul(&T_P_T, &T_T_L);
		assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W, NULL), 0);
		int n = cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof);
		assert_true(n > 1500); /* the pallet's 350 mm fill 1555 of the 1600 columns */
		double se = 0, mx = 0;
		int cnt = 0;
		for (uint32_t u = 0; u < W; u++) {
			if (!(f->prof.pts[u].flags & CL_LINE_FOUND))
				continue;
			double e = f->prof.pts[u].pos - truth_v(&f->cam, &T, 0, u);
			se += e * e;
			mx = fmax(mx, fabs(e));
			cnt++;
		}
		print_message("line y=%.0f across the columns: %d columns, rms %.4f px, max %.4f px\n", ys[k], cnt,
			      sqrt(se / cnt), mx);
		assert_true(sqrt(se / cnt) < 0.01);
		assert_true(mx < 0.03);
	}
	fixture_free(f);
}

static int row_of_y(const cl_camera_model *cam, double y)
{
	double X[3] = { 175, y, 0 }, uv[2];
	cl_camera_project(cam, X, uv);
	return (int)lround(uv[1]);
}

static void shadow_and_occlusion_on_a_box(void **state)
{
	(void)state;
	struct fixture *f = fixture_new(0);
	/* a 40 x 40 x 50 mm box at x 40..80, y 110..150; the laser comes from -x, 30 deg off vertical */
	cl_mesh b = box(0, 0, 0, 40, 40, 50);
	assert_int_equal(cl_scene_add_model(f->scene, "box", &b), 0);
	cl_tf T_P_M = cl_tf_identity();
	T_P_M.t[0] = 40;
	T_P_M.t[1] = 110;
	assert_int_equal(cl_scene_add_part(f->scene, 0, &T_P_M), 0);
	assert_int_equal(cl_renderer_set_scene(f->r, f->scene), 0);
	int inside0 = row_of_y(&f->cam, 145), inside1 = row_of_y(&f->cam, 115); /* y up is v down */
	int out_a = row_of_y(&f->cam, 170), out_b = row_of_y(&f->cam, 90);

	/* shadow: the line on the pallet at x = 95 lies in the box's shadow (50 mm * tan 30 = 29 mm behind it);
	 * the plane meets the box top at x = 95 - 28.9 = 66.1 instead */
	cl_tf T = laser_at(flange_for_line(95));
	cl_render_stats st;
	assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W, &st), 0);
	assert_true(st.shadowed > 0);
	assert_true(cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof) > 0);
	for (int v = inside0; v <= inside1; v++) {
		const cl_line_point *pt = &f->prof.pts[v];
		assert_true(pt->flags & CL_LINE_FOUND);
		assert_false(pt->flags & CL_LINE_MULTI); /* one line only: the pallet's is in shadow */
		assert_true(fabs(pt->pos - truth_u(&f->cam, &T, 50, v)) < 0.03);
		/* nothing where the pallet's line would be */
		int u = (int)lround(truth_u(&f->cam, &T, 0, v));
		for (int du = -4; du <= 4; du++)
			assert_int_equal(f->img[(size_t)v * W + u + du], 8); /* the ambient */
	}
	for (int v = out_a - 5; v <= out_a + 5; v++)
		assert_true(fabs(f->prof.pts[v].pos - truth_u(&f->cam, &T, 0, v)) < 0.03);
	for (int v = out_b - 5; v <= out_b + 5; v++)
		assert_true(fabs(f->prof.pts[v].pos - truth_u(&f->cam, &T, 0, v)) < 0.03);

	/* occlusion: the line on the pallet at x = 37, just before the box, is lit, but the camera (at x = 175,
	 * 1250 mm up) looks over the box's top edge and cannot see the pallet between x = 34.4 and 40 */
	T = laser_at(flange_for_line(37));
	assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W, &st), 0);
	assert_true(st.occluded > 0);
	assert_true(cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof) > 0);
	for (int v = inside0; v <= inside1; v++)
		assert_false(f->prof.pts[v].flags & CL_LINE_FOUND);
	for (int v = out_a - 5; v <= out_a + 5; v++)
		assert_true(fabs(f->prof.pts[v].pos - truth_u(&f->cam, &T, 0, v)) < 0.03);

	/* the box's own top, seen and lit: the line at 50 mm height, 0.58 mm nearer the emitter a mm of height */
	T = laser_at(flange_for_line(60 + 50 * tan(M_PI / 6)));
	assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W, &st), 0);
	assert_true(cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof) > 0);
	for (int v = inside0; v <= inside1; v++)
		assert_true(fabs(f->prof.pts[v].pos - truth_u(&f->cam, &T, 50, v)) < 0.03);

	/* the laser off: ambient only, no line anywhere */
	assert_int_equal(cl_renderer_render(f->r, NULL, 0, f->img, W, &st), 0);
	assert_int_equal(cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof), 0);
	free(b.vertices);
	free(b.triangles);
	fixture_free(f);
}

/* A sweep over the shipped parts, noise-free: every triangulated point must be on a true surface. The error of a
 * point is its distance to where the camera ray through it meets the scene first. */
static void round_trip_sweep_onto_true_surfaces(void **state)
{
	(void)state;
	struct fixture *f = fixture_new(0);
	const char *files[] = { "config/models/plate.stl", "config/models/bracket.stl", "config/models/pin.stl" };
	for (int i = 0; i < 3; i++)
		if (cl_scene_load_model(f->scene, NULL, files[i]) < 0)
			fail_msg("%s (run the tests from the repository's top folder)", cl_err_msg());
	int models[6] = { 0, 1, 2, 0, 1, 2 };
	assert_int_equal(cl_scene_place_random(f->scene, models, 6, 3, 5.0), 6);
	assert_int_equal(cl_renderer_set_scene(f->r, f->scene), 0);
	float *tris;
	int32_t *owner;
	uint32_t nt;
	cl_bvh *bvh;
	assert_int_equal(cl_scene_triangles(f->scene, 1, &tris, &owner, &nt), 0);
	assert_int_equal(cl_bvh_create(tris, nt, &bvh), 0);
	cl_triangulate_params tp;
	cl_triangulate_params_default(&tp);
	cl_profile3d *p3 = malloc(cl_profile3d_size(H));
	p3->capacity = H;
	int total = 0, on_parts = 0, within = 0;
	double mx = 0, se = 0;
	const double *C = f->cam.T_P_C.t;
	for (double x = -235; x <= 165; x += 8) {
		cl_tf T = laser_at(x);
		assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W, NULL), 0);
		assert_true(cl_laserline_extract(&f->lp, f->img, W, H, W, &f->prof) >= 0);
		cl_plane pl = cl_plane_from_tf(&T);
		assert_true(cl_triangulate_profile(&f->cam, &tp, &pl, &f->prof, p3) >= 0);
		for (uint32_t i = 0; i < p3->n; i++) {
			double X[3] = { p3->pts[i].x, p3->pts[i].y, p3->pts[i].z };
			double d[3] = { X[0] - C[0], X[1] - C[1], X[2] - C[2] };
			cl_bvh_hit h;
			assert_true(cl_bvh_nearest(bvh, C, d, 0, 2, &h));
			double e = 0;
			for (int k = 0; k < 3; k++)
				e += (C[k] + h.t * d[k] - X[k]) * (C[k] + h.t * d[k] - X[k]);
			e = sqrt(e);
			total++;
			on_parts += owner[h.tri] >= 0;
			within += e <= 0.1;
			se += e * e;
			mx = fmax(mx, e);
		}
	}
	print_message("round trip: %d points (%d on parts), %.3f%% within 0.1 mm, rms %.4f mm, max %.3f mm\n", total,
		      on_parts, 100.0 * within / total, sqrt(se / total), mx);
	assert_true(total > 40000);
	assert_true(on_parts > 10000);
	assert_true(within >= 0.999 * total);
	assert_true(sqrt(se / total) < 0.01);
	assert_true(mx < 0.5);
	free(p3);
	cl_bvh_destroy(bvh);
	free(tris);
	free(owner);
	fixture_free(f);
}

/* The optional effects: speckle varies the line's brightness along it; a specular reflection off the pallet lands
 * on a box wall facing it and shows there, nowhere else. */
static void speckle_and_reflections(void **state)
{
	(void)state;
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	cl_scene *s;
	assert_int_equal(cl_scene_create(pallet, &s), 0);
	cl_mesh b = box(0, 0, 0, 40, 40, 40);
	assert_int_equal(cl_scene_add_model(s, "box", &b), 0);
	cl_tf T_P_M = cl_tf_identity();
	T_P_M.t[0] = 200;
	T_P_M.t[1] = 110;
	assert_int_equal(cl_scene_add_part(s, 0, &T_P_M), 0);
	cl_render_params p;
	cl_render_params_default(&p);
	cl_render_params_noiseless(&p);
	cl_renderer *plain, *spk, *refl;
	assert_int_equal(cl_renderer_create(&cam, &p, &plain), 0);
	p.speckle = 0.3;
	assert_int_equal(cl_renderer_create(&cam, &p, &spk), 0);
	p.speckle = 0;
	p.reflection = 0.5;
	assert_int_equal(cl_renderer_create(&cam, &p, &refl), 0);
	assert_int_equal(cl_renderer_set_scene(plain, s), 0);
	assert_int_equal(cl_renderer_set_scene(spk, s), 0);
	assert_int_equal(cl_renderer_set_scene(refl, s), 0);
	uint8_t *a = malloc(W * H), *c = malloc(W * H);
	cl_profile prof;
	assert_int_equal(cl_profile_init(&prof, H), 0);
	cl_laserline_params lp = cl_laserline_params_default();
	lp.along_rows = 1;
	cl_tf T = laser_at(flange_for_line(185)); /* 15 mm before the box's wall facing the laser */
	double rel_sd[2];
	cl_renderer *rs[2] = { plain, spk };
	for (int k = 0; k < 2; k++) {
		assert_int_equal(cl_renderer_render(rs[k], &T, 1, a, W, NULL), 0);
		assert_true(cl_laserline_extract(&lp, a, W, H, W, &prof) > 1000);
		double sum = 0, sum2 = 0;
		int n = 0;
		for (int v = row_of_y(&cam, 240); v < row_of_y(&cam, 170); v++) { /* pallet rows clear of the box */
			if (!(prof.pts[v].flags & CL_LINE_FOUND))
				continue; /* a deep speckle minimum */
			sum += prof.pts[v].peak;
			sum2 += prof.pts[v].peak * prof.pts[v].peak;
			n++;
		}
		double mean = sum / n;
		rel_sd[k] = sqrt(sum2 / n - mean * mean) / mean;
	}
	print_message("line brightness along the line: %.3f relative sd plain, %.3f with speckle 0.3\n", rel_sd[0],
		      rel_sd[1]);
	assert_true(rel_sd[0] < 0.06); /* the pixel phase and the 1/r fall-off */
	assert_true(rel_sd[1] > 0.15);
	cl_render_stats st;
	assert_int_equal(cl_renderer_render(plain, &T, 1, a, W, NULL), 0);
	assert_int_equal(cl_renderer_render(refl, &T, 1, c, W, &st), 0);
	assert_true(st.reflections > 20);
	/* the extra light is on the box's wall (x = 200, z 0..40, y 110..150), nowhere else */
	double wall_lo[3] = { 200, 110, 0 }, wall_hi[3] = { 200, 150, 40 }, uv_lo[2], uv_hi[2];
	cl_camera_project(&cam, wall_lo, uv_lo);
	cl_camera_project(&cam, wall_hi, uv_hi);
	int extra_on_wall = 0, extra_elsewhere = 0;
	for (int v = 0; v < H; v++)
		for (int u = 0; u < W; u++) {
			if (c[(size_t)v * W + u] <= a[(size_t)v * W + u] + 2)
				continue;
			int on = u >= fmin(uv_lo[0], uv_hi[0]) - 4 && u <= fmax(uv_lo[0], uv_hi[0]) + 4 &&
				 v >= fmin(uv_lo[1], uv_hi[1]) - 4 && v <= fmax(uv_lo[1], uv_hi[1]) + 4;
			extra_on_wall += on;
			extra_elsewhere += !on;
		}
	print_message("reflection: %u spots, %d brighter pixels on the wall, %d elsewhere\n", st.reflections,
		      extra_on_wall, extra_elsewhere);
	assert_true(extra_on_wall > 20);
	assert_int_equal(extra_elsewhere, 0);
	cl_profile_finish(&prof);
	free(a);
	free(c);
	free(b.vertices);
	free(b.triangles);
	cl_renderer_destroy(plain);
	cl_renderer_destroy(spk);
	cl_renderer_destroy(refl);
	cl_scene_destroy(s);
}

static void determinism_noise_and_bad_input(void **state)
{
	(void)state;
	struct fixture *f = fixture_new(1);
	uint8_t *img2 = malloc(W * H);
	cl_tf T = laser_at(0);
	assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W, NULL), -CL_EINVAL); /* no scene yet */
	assert_non_null(strstr(cl_err_msg(), "no scene"));
	assert_int_equal(cl_renderer_set_scene(f->r, f->scene), 0);
	assert_int_equal(cl_renderer_render(f->r, &T, 5, f->img, W, NULL), 0);
	assert_int_equal(cl_renderer_render(f->r, &T, 5, img2, W, NULL), 0);
	assert_memory_equal(f->img, img2, W * H); /* same frame number, same noise */
	assert_int_equal(cl_renderer_render(f->r, &T, 6, img2, W, NULL), 0);
	assert_memory_not_equal(f->img, img2, W * H);
	/* the background's noise has about the configured spread: ambient 8, read 1.5, shot 0.05 * 8 */
	assert_int_equal(cl_renderer_render(f->r, NULL, 7, img2, W, NULL), 0);
	double s = 0, s2 = 0;
	for (int i = 0; i < 100000; i++) {
		s += img2[i];
		s2 += (double)img2[i] * img2[i];
	}
	double mean = s / 100000, sd = sqrt(s2 / 100000 - mean * mean);
	assert_true(fabs(mean - 8) < 0.1);
	print_message("background mean %.3f sd %.3f\n", mean, sd);
	assert_true(sd > 1.5 && sd < 1.8); /* sqrt(1.5^2 + 0.4 + 1/12 quantisation) = 1.65 */
	assert_int_equal(cl_renderer_render(f->r, &T, 0, f->img, W - 1, NULL), -CL_EINVAL);
	assert_int_equal(cl_renderer_render(f->r, &T, 0, NULL, W, NULL), -CL_EINVAL);
	assert_int_equal(cl_renderer_render(NULL, &T, 0, f->img, W, NULL), -CL_EINVAL);
	cl_camera_model bad = f->cam;
	bad.fx = -1;
	cl_renderer *r;
	assert_true(cl_renderer_create(&bad, NULL, &r) < 0);
	cl_renderer_destroy(NULL);
	free(img2);
	fixture_free(f);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(stripe_on_flat_pallet_lands_on_the_camera_model),
		cmocka_unit_test(stripe_across_the_columns),
		cmocka_unit_test(shadow_and_occlusion_on_a_box),
		cmocka_unit_test(round_trip_sweep_onto_true_surfaces),
		cmocka_unit_test(speckle_and_reflections),
		cmocka_unit_test(determinism_noise_and_bad_input),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
