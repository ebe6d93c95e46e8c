/* The camera model: projection, undistortion, rays, against known geometry. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/camera_model.h"
#include "clampless/error.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))

static void default_cell_geometry(void **state)
{
	(void)state;
	cl_camera_model m;
	cl_camera_model_default_cell(&m);
	assert_int_equal(cl_camera_model_check(&m, "default"), 0);
	assert_int_equal(m.width, 1600);
	assert_int_equal(m.height, 1200);
	assert_near(m.fx, 5555.5556, 1e-3);
	/* the pallet centre is on the optical axis: it lands on the principal point */
	double c[3] = { 175, 130, 0 }, uv[2];
	assert_int_equal(cl_camera_project(&m, c, uv), 0);
	assert_near(uv[0], m.cx, 1e-9);
	assert_near(uv[1], m.cy, 1e-9);
	/* the whole pallet (350 x 260) is inside the image, and x grows with u, y against v */
	double corners[4][3] = { { 0, 0, 0 }, { 350, 0, 0 }, { 0, 260, 0 }, { 350, 260, 0 } };
	for (int i = 0; i < 4; i++) {
		assert_int_equal(cl_camera_project(&m, corners[i], uv), 0);
		assert_true(uv[0] > 0 && uv[0] < m.width - 1);
		assert_true(uv[1] > 0 && uv[1] < m.height - 1);
	}
	double a[3] = { 200, 130, 0 }, b[3] = { 175, 150, 0 }, ua[2], ub[2];
	cl_camera_project(&m, a, ua);
	cl_camera_project(&m, b, ub);
	assert_true(ua[0] > m.cx);
	assert_true(ub[1] < m.cy);
	/* ~0.225 mm per pixel on the pallet top near the centre */
	assert_near(25.0 / (ua[0] - m.cx), 0.225, 0.002);
	/* behind the camera: refused */
	double up[3] = { 175, 130, 2000 };
	assert_int_equal(cl_camera_project(&m, up, uv), -CL_ERANGE);
	/* the cell's lens never folds over (r g(r) grows everywhere): even 80 deg off axis projects */
	double side[3] = { tan(80 * M_PI / 180), 0, 1 };
	assert_int_equal(cl_camera_project_c(&m, side, uv), 0);
	assert_true(uv[0] > 1e4);
	/* a lens that does: beyond the fold the point is refused rather than landing back in the image */
	cl_camera_model f = m;
	f.dist[0] = -0.5;
	f.dist[1] = 0;
	double in[3] = { 0.05, 0.02, 1 }, out[3] = { 2.0, 0.5, 1 }; /* r^2 = 0.003 and 4.25; fold at r^2 = 1/1.5 */
	assert_int_equal(cl_camera_project_c(&f, in, uv), 0);
	assert_int_equal(cl_camera_project_c(&f, out, uv), -CL_ERANGE);
	/* and its pixel, which only that folded point would explain, does not undistort to it */
	double xd, yd, xy[2];
	cl_camera_distort(&f, out[0], out[1], &xd, &yd);
	assert_int_equal(cl_camera_undistort(&f, f.fx * xd + f.cx, f.fy * yd + f.cy, xy), -CL_ERANGE);
	/* while a pixel inside the fold does */
	cl_camera_distort(&f, in[0], in[1], &xd, &yd);
	assert_int_equal(cl_camera_undistort(&f, f.fx * xd + f.cx, f.fy * yd + f.cy, xy), 0);
	assert_near(xy[0], in[0], 1e-12);
	assert_near(xy[1], in[1], 1e-12);
}

static void undistort_inverts_distort(void **state)
{
	(void)state;
	cl_camera_model m;
	cl_camera_model_default_cell(&m);
	/* a strong lens too, with all eight coefficients */
	cl_camera_model w = m;
	double k[8] = { -0.28, 0.09, 1e-3, -6e-4, -0.01, 0.02, -0.01, 0.005 };
	memcpy(w.dist, k, sizeof k);
	w.fx = w.fy = 1200;
	const cl_camera_model *ms[2] = { &m, &w };
	for (int c = 0; c < 2; c++) {
		double worst = 0;
		for (double v = 0; v < 1200; v += 37.3)
			for (double u = 0; u < 1600; u += 41.7) {
				double xy[2], xd, yd;
				assert_int_equal(cl_camera_undistort(ms[c], u, v, xy), 0);
				cl_camera_distort(ms[c], xy[0], xy[1], &xd, &yd);
				double du = ms[c]->fx * xd + ms[c]->cx - u, dv = ms[c]->fy * yd + ms[c]->cy - v;
				worst = fmax(worst, fmax(fabs(du), fabs(dv)));
			}
		assert_true(worst < 1e-7);
	}
	/* with no distortion undistort is the plain pinhole */
	cl_camera_model p = m;
	memset(p.dist, 0, sizeof p.dist);
	double xy[2];
	assert_int_equal(cl_camera_undistort(&p, 1000, 200, xy), 0);
	assert_near(xy[0], (1000 - p.cx) / p.fx, 1e-15);
	assert_near(xy[1], (200 - p.cy) / p.fy, 1e-15);
	assert_int_equal(cl_camera_undistort(&p, NAN, 200, xy), -CL_ERANGE);
}

static void project_then_ray_round_trip(void **state)
{
	(void)state;
	cl_camera_model m;
	cl_camera_model_default_cell(&m);
	/* tilt the camera so that the test does not rely on the default's axis-aligned pose */
	double t[3] = { 140, 90, 1180 };
	cl_tf tilt = cl_tf_from_rpy(M_PI + 0.08, -0.05, 0.3, t);
	m.T_P_C = tilt;
	double worst = 0;
	for (double x = 10; x < 340; x += 23)
		for (double y = 10; y < 250; y += 19)
			for (double z = 0; z <= 100; z += 50) {
				double p[3] = { x, y, z }, uv[2], o[3], d[3];
				assert_int_equal(cl_camera_project(&m, p, uv), 0);
				assert_int_equal(cl_camera_ray(&m, uv[0], uv[1], o, d), 0);
				assert_near(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], 1, 1e-12);
				/* the point lies on the ray: distance from the line */
				double v[3] = { p[0] - o[0], p[1] - o[1], p[2] - o[2] };
				double s = v[0] * d[0] + v[1] * d[1] + v[2] * d[2];
				assert_true(s > 0);
				double e = sqrt(pow(v[0] - s * d[0], 2) + pow(v[1] - s * d[1], 2) + pow(v[2] - s * d[2], 2));
				worst = fmax(worst, e);
			}
	assert_true(worst < 1e-6);
	/* ray_c agrees with ray rotated */
	double dc[3], o[3], dp[3], back[3];
	assert_int_equal(cl_camera_ray_c(&m, 321.25, 987.5, dc), 0);
	assert_int_equal(cl_camera_ray(&m, 321.25, 987.5, o, dp), 0);
	cl_tf inv = cl_tf_inv(&m.T_P_C);
	cl_tf_rotate(&inv, dp, back);
	for (int i = 0; i < 3; i++)
		assert_near(back[i], dc[i], 1e-12);
}

static void check_rejects_bad_models(void **state)
{
	(void)state;
	cl_camera_model m;
	cl_camera_model_default_cell(&m);
	cl_camera_model b = m;
	b.fx = -1;
	assert_int_equal(cl_camera_model_check(&b, "cam.yml"), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "cam.yml"));
	assert_non_null(strstr(cl_err_msg(), "fx"));
	b = m;
	b.dist[4] = NAN;
	assert_true(cl_camera_model_check(&b, "cam.yml") < 0);
	assert_non_null(strstr(cl_err_msg(), "distortion_coefficients"));
	b = m;
	b.T_P_C.r[0] = 2;
	assert_true(cl_camera_model_check(&b, "cam.yml") < 0);
	assert_non_null(strstr(cl_err_msg(), "T_P_C"));
	b = m;
	b.width = 0;
	assert_true(cl_camera_model_check(&b, "cam.yml") < 0);
	assert_true(cl_camera_model_check(NULL, "cam.yml") < 0);
}

static void undistort_map_matches_newton(void **state)
{
	(void)state;
	cl_camera_model m;
	cl_camera_model_default_cell(&m);
	cl_camera_model w = m;
	double k[8] = { -0.28, 0.09, 1e-3, -6e-4, -0.01, 0, 0, 0 };
	memcpy(w.dist, k, sizeof k);
	w.fx = w.fy = 1200;
	const cl_camera_model *ms[2] = { &m, &w };
	unsigned seed = 3;
	for (int c = 0; c < 2; c++) {
		cl_undistort_map *map;
		assert_int_equal(cl_undistort_map_create(ms[c], &map), 0);
		print_message("lens %d: grid step %u px, build error %.2g px\n", c, cl_undistort_map_step(map),
			      cl_undistort_map_max_err_px(map));
		assert_true(cl_undistort_map_max_err_px(map) < 1e-4);
		double worst = 0;
		for (int i = 0; i < 20000; i++) {
			double u = 1599.0 * rand_r(&seed) / RAND_MAX, v = 1199.0 * rand_r(&seed) / RAND_MAX;
			if (i < 4) { /* the corners */
				u = (i & 1) ? 1599 : 0;
				v = (i & 2) ? 1199 : 0;
			}
			double a[2], b[2];
			assert_int_equal(cl_camera_undistort(ms[c], u, v, a), 0);
			assert_int_equal(cl_undistort_map_lookup(map, u, v, b), 0);
			worst = fmax(worst, fmax(fabs(a[0] - b[0]) * ms[c]->fx, fabs(a[1] - b[1]) * ms[c]->fy));
		}
		assert_true(worst < 1e-4);
		/* outside the image: Newton, exactly */
		double a[2], b[2];
		assert_int_equal(cl_camera_undistort(ms[c], -3.5, 1250, a), 0);
		assert_int_equal(cl_undistort_map_lookup(map, -3.5, 1250, b), 0);
		assert_true(a[0] == b[0] && a[1] == b[1]);
		assert_int_equal(cl_undistort_map_lookup(map, NAN, 3, b), -CL_ERANGE);
		assert_int_equal(cl_undistort_map_camera(map)->fx, ms[c]->fx);
		cl_undistort_map_destroy(map);
	}
	cl_undistort_map_destroy(NULL);
	/* a lens whose polynomial folds over inside the image: refused, naming the coefficients */
	cl_camera_model f = m;
	f.dist[0] = 3.0;
	f.dist[1] = -400.0;
	cl_undistort_map *map;
	assert_true(cl_undistort_map_create(&f, &map) < 0);
	assert_null(map);
	assert_non_null(strstr(cl_err_msg(), "distortion_coefficients"));
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(default_cell_geometry),
		cmocka_unit_test(undistort_inverts_distort),
		cmocka_unit_test(project_then_ray_round_trip),
		cmocka_unit_test(check_rejects_bad_models),
		cmocka_unit_test(undistort_map_matches_newton),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
