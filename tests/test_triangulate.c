/* Triangulation against known truth: points on the laser plane are projected through the camera model (the
 * forward, distorting path), made into a profile, and triangulated back (the undistorting path). */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/camera_model.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/triangulate.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))

#include "support/alloc_count.h" /* n_alloc counts the library's allocations */

/* The simulated cell's geometry (config/sim.conf): pallet in the robot base, laser in the flange. */
static cl_tf T_P_L_at(double flange_x_P)
{
	double m_wp[16] = { 1, 0, 0, 350, 0, 1, 0, -130, 0, 0, 1, -100, 0, 0, 0, 1 };
	double m_tl[16] = { -0.5, 0, 0.8660254037844386, 80, 0, 1, 0, 0, -0.8660254037844386, 0, -0.5, 50, 0, 0, 0, 1 };
	cl_tf T_W_P, T_T_L;
	assert_int_equal(cl_tf_from_m16(m_wp, "T_W_P", &T_W_P), 0);
	assert_int_equal(cl_tf_from_m16(m_tl, "T_T_L", &T_T_L), 0);
	cl_tf T_P_W = cl_tf_inv(&T_W_P);
	/* flange 300 mm above the pallet, tool axis pointing down (180 deg about x) */
	double fp[3] = { flange_x_P, 130, 300 }, fw[3];
	cl_tf_apply(&T_W_P, fp, fw);
	cl_tf T_W_T = cl_tf_from_rpy(M_PI, 0, 0, fw);
	cl_tf a = cl_tf_mul(&T_P_W, &T_W_T);
	return cl_tf_mul(&a, &T_T_L);
}

/* The point of the line {plane} ∩ {z = h} that projects onto image row `row` (bisection on the line's y,
 * using only the forward projection). Returns 0 when the row sees that line. */
static int point_on_row(const cl_camera_model *m, const cl_plane *pl, double h, double row, double X[3])
{
	/* the line: n.x x + n.y y + n.z h + d = 0, solved for x given y */
	double lo = -200, hi = 460, uv[2];
	double p_lo[3], p_hi[3];
#define AT(Y, P)                                                                                                \
	do {                                                                                                    \
		(P)[1] = (Y);                                                                                   \
		(P)[2] = h;                                                                                     \
		(P)[0] = -(pl->n[1] * (Y) + pl->n[2] * h + pl->d) / pl->n[0];                                    \
	} while (0)
	AT(lo, p_lo);
	AT(hi, p_hi);
	cl_camera_project(m, p_lo, uv);
	double v_lo = uv[1] - row;
	cl_camera_project(m, p_hi, uv);
	double v_hi = uv[1] - row;
	if (v_lo * v_hi > 0)
		return -1;
	for (int it = 0; it < 200; it++) {
		double mid = 0.5 * (lo + hi), pm[3];
		AT(mid, pm);
		cl_camera_project(m, pm, uv);
		double vm = uv[1] - row;
		if ((vm < 0) == (v_lo < 0)) {
			lo = mid;
			v_lo = vm;
		} else {
			hi = mid;
		}
	}
	AT(0.5 * (lo + hi), X);
#undef AT
	return 0;
}

static cl_profile3d *alloc3d(uint32_t cap)
{
	cl_profile3d *p = calloc(1, cl_profile3d_size(cap));
	assert_non_null(p);
	p->capacity = cap;
	return p;
}

/* The cell's layout: the line runs along the image columns, so profiles run along rows. Surfaces at three
 * heights (pallet top, 25 mm, 60 mm) make a stepped profile; the triangulated points must land on the truth. */
static void round_trip_along_rows(void **state)
{
	(void)state;
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	cl_tf T_P_L = T_P_L_at(-50);
	cl_plane pl = cl_plane_from_tf(&T_P_L);
	cl_line_point pts[1200];
	double truth[1200][3];
	cl_profile prof = { .n = 1200, .capacity = 1200, .along_rows = 1, .frame_id = 77, .t_ns = 123456789, .pts = pts };
	int n_found = 0;
	for (int v = 0; v < 1200; v++) {
		double h = v < 400 ? 0 : v < 800 ? 25 : 60, X[3], uv[2];
		pts[v] = (cl_line_point){ .pos = NAN, .quality = 0, .flags = 0 };
		if (point_on_row(&cam, &pl, h, v, X) < 0)
			continue;
		cl_camera_project(&cam, X, uv);
		assert_near(uv[1], v, 1e-6);
		if (uv[0] < 0 || uv[0] > cam.width - 1)
			continue;
		pts[v] = (cl_line_point){ .pos = (float)uv[0], .peak = 200, .width = 3, .quality = 200, .flags = CL_LINE_FOUND };
		memcpy(truth[v], X, sizeof X);
		n_found++;
	}
	assert_true(n_found > 1100);
	cl_triangulate_params par;
	cl_triangulate_params_default(&par);
	cl_profile3d *out = alloc3d(1600);
	int a0 = n_alloc;
	int n = cl_triangulate_profile(&cam, &par, &pl, &prof, out);
	assert_int_equal(n_alloc, a0); /* the acquisition path allocates nothing */
	assert_int_equal(n, n_found);
	assert_int_equal(out->frame_id, 77);
	assert_int_equal(out->t_ns, 123456789);
	assert_int_equal(out->n_in, 1200);
	assert_int_equal(out->dropped.no_line, 1200 - n_found);
	double worst = 0;
	for (int i = 0; i < n; i++) {
		const cl_point3 *p = &out->pts[i];
		const double *t = truth[p->col];
		double e = sqrt(pow(p->x - t[0], 2) + pow(p->y - t[1], 2) + pow(p->z - t[2], 2));
		worst = fmax(worst, e);
		assert_int_equal(p->flags, CL_LINE_FOUND);
		assert_true(p->quality > 0 && p->quality <= 200);
		if (i)
			assert_true(p->col > out->pts[i - 1].col);
	}
	print_message("round trip along rows: %d points, worst %.2g mm (Newton)\n", n, worst);
	assert_true(worst < 1e-3);

	/* the same through the precomputed undistortion */
	cl_undistort_map *map;
	int before = n_alloc;
	assert_int_equal(cl_undistort_map_create(&cam, &map), 0);
	assert_true(n_alloc > before); /* the counter sees the library's allocations */
	par.map = map;
	a0 = n_alloc;
	assert_int_equal(cl_triangulate_profile(&cam, &par, &pl, &prof, out), n_found);
	assert_int_equal(n_alloc, a0);
	worst = 0;
	for (int i = 0; i < n_found; i++) {
		const cl_point3 *p = &out->pts[i];
		const double *t = truth[p->col];
		worst = fmax(worst, sqrt(pow(p->x - t[0], 2) + pow(p->y - t[1], 2) + pow(p->z - t[2], 2)));
	}
	print_message("round trip along rows: worst %.2g mm (undistortion map)\n", worst);
	assert_true(worst < 1e-3);
	/* a map of other intrinsics is refused */
	cl_camera_model other = cam;
	other.dist[0] = -0.061;
	assert_int_equal(cl_triangulate_profile(&other, &par, &pl, &prof, out), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "undistortion map"));
	cl_undistort_map_destroy(map);
	par.map = NULL;

	/* the single-pixel call, in double precision, is exact to far better */
	int v = 600;
	double X[3], uv[2], p[3], sa;
	assert_int_equal(point_on_row(&cam, &pl, 25, v, X), 0);
	cl_camera_project(&cam, X, uv);
	assert_int_equal(cl_triangulate_pixel(&cam, &pl, uv[0], uv[1], p, &sa), 0);
	for (int i = 0; i < 3; i++)
		assert_near(p[i], X[i], 1e-6);
	/* the camera looks down, the laser plane leans 30 deg off the vertical: the ray meets it at about 30 deg */
	assert_near(asin(sa) * 180 / M_PI, 30, 2);
	free(out);
}

/* A line across the image's rows (laser turned 90 deg): a profile per column, under a tilted camera. */
static void round_trip_along_columns(void **state)
{
	(void)state;
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	double t[3] = { 150, 140, 1200 };
	cam.T_P_C = cl_tf_from_rpy(M_PI + 0.05, 0.04, 0.1, t);
	/* a plane containing the x direction and leaning 35 deg out of the vertical */
	double a = 35 * M_PI / 180;
	cl_plane pl = { .n = { 0, cos(a), sin(a) }, .d = 0 };
	pl.d = -(pl.n[1] * 130 + pl.n[2] * 0);
	cl_line_point pts[1600];
	cl_profile prof = { .n = 1600, .capacity = 1600, .along_rows = 0, .pts = pts };
	/* truth: for column u pick a point by bisection along x on plane ∩ {z = h}, h a ramp */
	double truth[1600][3];
	int n_found = 0;
	for (int u = 0; u < 1600; u++) {
		double h = 40.0 * u / 1600, lo = -100, hi = 450, uv[2];
		double X[3];
		pts[u] = (cl_line_point){ .pos = NAN };
		for (int it = 0; it < 200; it++) {
			double mid = 0.5 * (lo + hi);
			X[0] = mid;
			X[2] = h;
			X[1] = -(pl.n[2] * h + pl.d) / pl.n[1];
			cl_camera_project(&cam, X, uv);
			double du = uv[0] - u;
			X[0] = lo;
			double ul[2];
			cl_camera_project(&cam, X, ul);
			if ((du < 0) == (ul[0] - u < 0))
				lo = mid;
			else
				hi = mid;
		}
		X[0] = 0.5 * (lo + hi);
		cl_camera_project(&cam, X, uv);
		if (fabs(uv[0] - u) > 1e-6 || uv[1] < 0 || uv[1] > 1199)
			continue;
		pts[u] = (cl_line_point){ .pos = (float)uv[1], .quality = 255, .flags = CL_LINE_FOUND };
		memcpy(truth[u], X, sizeof X);
		n_found++;
	}
	assert_true(n_found > 1500);
	cl_triangulate_params par;
	cl_triangulate_params_default(&par);
	cl_profile3d *out = alloc3d(1600);
	int n = cl_triangulate_profile(&cam, &par, &pl, &prof, out);
	assert_int_equal(n, n_found);
	double worst = 0;
	for (int i = 0; i < n; i++) {
		const cl_point3 *p = &out->pts[i];
		const double *tr = truth[p->col];
		worst = fmax(worst, sqrt(pow(p->x - tr[0], 2) + pow(p->y - tr[1], 2) + pow(p->z - tr[2], 2)));
	}
	print_message("round trip along columns (tilted camera): %d points, worst %.2g mm\n", n, worst);
	assert_true(worst < 1e-3);
	free(out);
}

static void rejections_are_counted(void **state)
{
	(void)state;
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	cl_tf T_P_L = T_P_L_at(-50);
	cl_plane pl = cl_plane_from_tf(&T_P_L);
	cl_line_point pts[100];
	cl_profile prof = { .n = 100, .capacity = 100, .along_rows = 1, .pts = pts };
	for (int v = 0; v < 100; v++) {
		double X[3], uv[2];
		assert_int_equal(point_on_row(&cam, &pl, 10, 500 + v, X), 0);
		cl_camera_project(&cam, X, uv);
		pts[v] = (cl_line_point){ .pos = (float)uv[0], .quality = 100, .flags = CL_LINE_FOUND };
	}
	/* remap the profile onto rows 500.. by shifting: use along_rows with index = row, so build rows 500..599 */
	cl_line_point big[600];
	for (int v = 0; v < 600; v++)
		big[v] = v >= 500 ? pts[v - 500] : (cl_line_point){ .pos = NAN };
	prof.pts = big;
	prof.n = 600;
	big[510].pos = NAN;      /* found but NaN: invalid */
	big[511].pos = INFINITY; /* invalid */
	big[512].quality = 3;    /* below min_quality */
	big[513].flags = 0;      /* not found */
	cl_triangulate_params par;
	cl_triangulate_params_default(&par);
	par.min_quality = 10;
	/* a box that keeps only y >= the middle of this stretch */
	double X[3];
	point_on_row(&cam, &pl, 10, 550, X);
	par.ws_min[1] = -INFINITY;
	par.ws_max[1] = X[1] + 1e-3; /* image v grows against P's y: rows 500..549 have y > X[1] */
	cl_profile3d *out = alloc3d(600);
	int n = cl_triangulate_profile(&cam, &par, &pl, &prof, out);
	assert_true(n >= 0);
	assert_int_equal(out->dropped.invalid, 2);
	assert_int_equal(out->dropped.no_line, 500 + 2);
	assert_int_equal(out->dropped.outside, 50 - 4); /* the 4 bad entries are among rows 500..549 */
	assert_int_equal(out->dropped.grazing, 0);
	assert_int_equal(n, 50);
	for (int i = 0; i < n; i++)
		assert_true(out->pts[i].y <= par.ws_max[1] + 1e-4);

	/* a plane through the camera centre: every ray grazes (or lies in) it */
	double nrm[3] = { 1, 0, 0 };
	cl_plane graze = { .n = { nrm[0], nrm[1], nrm[2] }, .d = -cam.T_P_C.t[0] - 0.01 };
	cl_triangulate_params_default(&par);
	for (int v = 500; v < 600; v++)
		big[v] = (cl_line_point){ .pos = 799.5f, .quality = 100, .flags = CL_LINE_FOUND };
	n = cl_triangulate_profile(&cam, &par, &graze, &prof, out);
	assert_int_equal(n, 0);
	assert_int_equal(out->dropped.grazing, 100);
	/* behind the camera: a plane above it */
	cl_plane above = { .n = { 0, 0, 1 }, .d = -2000 };
	n = cl_triangulate_profile(&cam, &par, &above, &prof, out);
	assert_int_equal(n, 0);
	assert_int_equal(out->dropped.grazing, 100);

	/* a plane given with a scaled normal is the same plane; a NaN or zero normal is refused */
	cl_tf T_P_L2 = T_P_L_at(-50);
	cl_plane unit = cl_plane_from_tf(&T_P_L2), scaled = unit;
	for (int i = 0; i < 3; i++)
		scaled.n[i] *= 3;
	scaled.d *= 3;
	for (int v = 500; v < 600; v++) {
		double X[3], uv[2];
		point_on_row(&cam, &unit, 10, v, X);
		cl_camera_project(&cam, X, uv);
		big[v] = (cl_line_point){ .pos = (float)uv[0], .quality = 100, .flags = CL_LINE_FOUND };
	}
	assert_int_equal(cl_triangulate_profile(&cam, &par, &scaled, &prof, out), 100);
	assert_near(out->pts[0].z, 10, 1e-3);
	cl_plane bad = unit;
	bad.n[1] = NAN;
	assert_int_equal(cl_triangulate_profile(&cam, &par, &bad, &prof, out), -CL_EINVAL);
	bad = (cl_plane){ .n = { 0, 0, 0 }, .d = 1 };
	assert_int_equal(cl_triangulate_profile(&cam, &par, &bad, &prof, out), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "laser plane"));

	/* output too small: an error with a message, no write past capacity */
	out->capacity = 10;
	assert_int_equal(cl_triangulate_profile(&cam, &par, &pl, &prof, out), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "600"));
	assert_true(cl_triangulate_profile(NULL, &par, &pl, &prof, out) < 0);
	free(out);
}

static void which_way_to_scan(void **state)
{
	(void)state;
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	/* the cell's sweep: the line runs along the pallet's y, the image's columns: scan rows */
	for (double x = -200; x <= 100; x += 100) {
		cl_tf T_P_L = T_P_L_at(x);
		cl_plane pl = cl_plane_from_tf(&T_P_L);
		assert_int_equal(cl_triangulate_scan_rows(&cam, &pl, 0), 1);
		assert_int_equal(cl_triangulate_scan_rows(&cam, &pl, 50), 1);
	}
	/* a line along the pallet's x runs along the image's rows: scan columns */
	double a = 35 * M_PI / 180;
	cl_plane across = { .n = { 0, cos(a), sin(a) }, .d = -cos(a) * 130 };
	assert_int_equal(cl_triangulate_scan_rows(&cam, &across, 0), 0);
	/* a plane parallel to the surface has no line on it */
	cl_plane flat = { .n = { 0, 0, 1 }, .d = -10 };
	assert_int_equal(cl_triangulate_scan_rows(&cam, &flat, 0), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "parallel"));
}

/* The sweep's coverage from the profiles' planes: the flange moves along x, the laser plane with it. */
static void sweep_coverage(void **state)
{
	(void)state;
	double a[3] = { -200, 130, 300 }, b[3] = { 100, 130, 300 };
	cl_sweep_cover c;
	cl_sweep_cover_init(&c, a, b);
	assert_true(fabs(c.length - 300) < 1e-9);
	assert_true(cl_sweep_cover_gap(&c) == 0);
	int a0 = n_alloc;
	/* a frame every mm, then 7 frames lost (an 8 mm stretch), then every mm again */
	for (double x = -200; x <= 100; x += 1) {
		if (x > -50 && x < -42)
			continue;
		cl_tf T = T_P_L_at(x);
		cl_plane pl = cl_plane_from_tf(&T);
		cl_sweep_cover_add(&c, &pl);
	}
	assert_int_equal(n_alloc, a0); /* the loop's side: nothing allocated */
	assert_int_equal(c.n, 294);
	assert_true(fabs(cl_sweep_cover_gap(&c) - 8) < 1e-6);
	assert_true(fabs(fabs(c.last - c.first) - 300) < 1e-6);
	/* a plane along the sweep is no profile of it */
	cl_plane along = { .n = { 0, 1, 0 }, .d = -130 };
	cl_sweep_cover_add(&c, &along);
	assert_int_equal(c.n, 294);
}

static void params_from_config(void **state)
{
	(void)state;
	cl_config *c;
	assert_int_equal(cl_config_parse("cell = { workspace_min = [ -10.0, -10.0, -5.0 ];\n"
					  " workspace_max = [ 360.0, 270.0, 120.0 ]; };\n"
					  "triangulate = { min_angle_deg = 12.5; };\n",
					  "cell.conf", &c),
			 0);
	cl_triangulate_params p;
	cl_triangulate_params_default(&p);
	assert_int_equal(cl_triangulate_params_from_config(c, &p), 0);
	assert_near(p.ws_min[2], -5, 0);
	assert_near(p.ws_max[0], 360, 0);
	assert_near(p.min_angle_deg, 12.5, 0);
	cl_config_destroy(c);
	assert_int_equal(cl_config_parse("triangulate = { min_angel_deg = 12.5; };\n", "cell.conf", &c), 0);
	assert_true(cl_triangulate_params_from_config(c, &p) < 0);
	assert_non_null(strstr(cl_err_msg(), "min_angel_deg"));
	cl_config_destroy(c);
	assert_int_equal(cl_config_parse("cell = { workspace_min = [ 0.0, 0.0, 5.0 ]; workspace_max = [ 1.0, 1.0, 1.0 ]; };\n",
					  "cell.conf", &c),
			 0);
	assert_true(cl_triangulate_params_from_config(c, &p) < 0);
	assert_non_null(strstr(cl_err_msg(), "workspace_min[2]"));
	cl_config_destroy(c);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(round_trip_along_rows),
		cmocka_unit_test(round_trip_along_columns),
		cmocka_unit_test(rejections_are_counted),
		cmocka_unit_test(which_way_to_scan),
		cmocka_unit_test(sweep_coverage),
		cmocka_unit_test(params_from_config),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
