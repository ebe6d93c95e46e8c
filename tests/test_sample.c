/* Mesh sampling and synthetic scans, against shapes whose answers are known: boxes and the shipped plate. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/mesh.h"
#include "clampless/sample.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))

/* A box [x0,x0+a] x [y0,y0+b] x [z0,z0+c], 12 triangles wound outwards. */
static void make_box(cl_mesh *m, float a, float b, float c)
{
	assert_int_equal(cl_mesh_init(m, 8, 12), 0);
	for (int i = 0; i < 8; i++) {
		m->vertices[3 * i] = (i & 1) ? a : 0;
		m->vertices[3 * i + 1] = (i & 2) ? b : 0;
		m->vertices[3 * i + 2] = (i & 4) ? c : 0;
	}
	static const uint32_t t[36] = { 0, 2, 1, 1, 2, 3, 4, 5, 6, 5, 7, 6, 0, 1, 4, 1, 5, 4,
					2, 6, 3, 3, 6, 7, 0, 4, 2, 2, 4, 6, 1, 3, 5, 3, 7, 5 };
	memcpy(m->triangles, t, sizeof t);
}

/* Distance from p to the surface of the box [0,a] x [0,b] x [0,c] (p inside or on it). */
static double box_surface_dist(const float *p, double a, double b, double c)
{
	double d[6] = { fabs(p[0]), fabs(p[0] - a), fabs(p[1]), fabs(p[1] - b), fabs(p[2]), fabs(p[2] - c) };
	double m = d[0];
	for (int i = 1; i < 6; i++)
		m = fmin(m, d[i]);
	return m;
}

static void area_weighted(void **state)
{
	(void)state;
	cl_mesh m;
	make_box(&m, 10, 20, 30);
	cl_cloud c;
	uint32_t *tri;
	const size_t n = 66000; /* total area 2200 mm^2: 30 points per mm^2 */
	assert_int_equal(cl_sample_mesh(&m, n, 7, &c, &tri), 0);
	assert_int_equal(c.n, n);
	assert_non_null(c.normals);
	size_t per_face[6] = { 0 };
	float fn[36];
	cl_mesh_face_normals(&m, fn);
	for (size_t i = 0; i < n; i++) {
		const float *p = &c.xyz[3 * i];
		assert_true(p[0] >= -1e-4 && p[0] <= 10 + 1e-4 && p[1] >= -1e-4 && p[1] <= 20 + 1e-4 && p[2] >= -1e-4 &&
			    p[2] <= 30 + 1e-4);
		assert_true(box_surface_dist(p, 10, 20, 30) < 1e-4);
		assert_true(tri[i] < 12);
		per_face[tri[i] / 2]++;
		/* normal is the face's */
		for (int k = 0; k < 3; k++)
			assert_near(c.normals[3 * i + k], fn[3 * tri[i] + k], 1e-6);
	}
	/* faces: z=0 and z=c are 200 mm^2, y faces 300, x faces 600: expected share area / 2200 */
	static const double area[6] = { 200, 200, 300, 300, 600, 600 };
	for (int f = 0; f < 6; f++) {
		double want = n * area[f] / 2200, sd = sqrt(want);
		assert_true(fabs((double)per_face[f] - want) < 5 * sd);
	}
	/* uniform within a face: the top face's quadrants get a quarter each */
	size_t quad[4] = { 0 }, top = 0;
	for (size_t i = 0; i < n; i++)
		if (tri[i] / 2 == 1) {
			const float *p = &c.xyz[3 * i];
			quad[(p[0] > 5) + 2 * (p[1] > 10)]++;
			top++;
		}
	for (int q = 0; q < 4; q++)
		assert_true(fabs((double)quad[q] - top / 4.0) < 5 * sqrt(top / 4.0));
	/* deterministic for a seed, different across seeds */
	cl_cloud d;
	assert_int_equal(cl_sample_mesh(&m, n, 7, &d, NULL), 0);
	assert_memory_equal(c.xyz, d.xyz, 3 * n * sizeof(float));
	cl_cloud_finish(&d);
	assert_int_equal(cl_sample_mesh(&m, n, 8, &d, NULL), 0);
	assert_true(memcmp(c.xyz, d.xyz, 3 * n * sizeof(float)) != 0);
	cl_cloud_finish(&d);
	cl_cloud_finish(&c);
	free(tri);
	/* errors */
	cl_mesh empty = { 0 };
	assert_true(cl_sample_mesh(&empty, 10, 1, &c, NULL) < 0);
	assert_null(c.xyz);
	assert_true(cl_sample_mesh_spacing(&m, 0, 1, &c) < 0);
	assert_true(cl_sample_mesh_spacing(&m, NAN, 1, &c) < 0);
	cl_mesh_finish(&m);
}

static void spaced(void **state)
{
	(void)state;
	cl_mesh m;
	make_box(&m, 10, 20, 30);
	const double s = 1.0;
	cl_cloud c;
	assert_int_equal(cl_sample_mesh_spacing(&m, s, 3, &c), 0);
	/* density about 0.7 / s^2 */
	double dens = c.n / 2200.0;
	assert_true(dens > 0.55 && dens < 0.9);
	/* no two closer than s */
	double dmin = 1e9;
	for (size_t i = 0; i < c.n; i++)
		for (size_t j = i + 1; j < c.n; j++) {
			const float *p = &c.xyz[3 * i], *q = &c.xyz[3 * j];
			double d = hypot(hypot(p[0] - q[0], p[1] - q[1]), p[2] - q[2]);
			dmin = fmin(dmin, d);
		}
	assert_true(dmin >= s * (1 - 1e-6));
	/* no gap: every point of a dense random sample has a spaced sample within 2 s */
	cl_cloud r;
	assert_int_equal(cl_sample_mesh(&m, 3000, 11, &r, NULL), 0);
	double worst = 0;
	for (size_t i = 0; i < r.n; i++) {
		double best = 1e9;
		for (size_t j = 0; j < c.n; j++) {
			const float *p = &r.xyz[3 * i], *q = &c.xyz[3 * j];
			best = fmin(best, hypot(hypot(p[0] - q[0], p[1] - q[1]), p[2] - q[2]));
		}
		worst = fmax(worst, best);
	}
	assert_true(worst < 2 * s);
	for (size_t i = 0; i < c.n; i++)
		assert_true(box_surface_dist(&c.xyz[3 * i], 10, 20, 30) < 1e-4);
	cl_cloud_finish(&r);
	cl_cloud_finish(&c);
	cl_mesh_finish(&m);
}

static void scan_params(cl_scan_params *p)
{
	cl_scan_params_default(p);
	p->spacing_mm = 1.0;
	p->pallet_size[0] = 100;
	p->pallet_size[1] = 100;
	p->camera[0] = 50;
	p->camera[1] = 50;
	p->camera[2] = 1250;
	p->noise_sigma_mm = 0;
}

static void scan_one_box(void **state)
{
	(void)state;
	cl_mesh box;
	make_box(&box, 20, 20, 10);
	double t[3] = { 40, 40, 0 };
	cl_scan_part part = { &box, cl_tf_from_rpy(0, 0, 0, t) };
	cl_scan_params p;
	scan_params(&p);
	cl_scan s;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	/* top face (400 mm^2) of 1600 mm^2 total: the sides are seen at about 89 degrees (> 80), the bottom faces
	 * away */
	assert_int_equal(s.n_parts, 1);
	double frac = (double)s.n_visible[0] / s.n_sampled[0];
	assert_near(frac, 400.0 / 1600, 0.03);
	assert_near(s.n_sampled[0], 1600, 1);
	size_t n_pallet = 0;
	for (size_t i = 0; i < s.cloud.n; i++) {
		const float *q = &s.cloud.xyz[3 * i];
		if (s.label[i] == 0) {
			assert_near(q[2], 10, 1e-4); /* only the top */
			assert_near(s.cloud.normals[3 * i + 2], 1, 1e-6);
		} else {
			assert_int_equal(s.label[i], CL_SCAN_PALLET);
			n_pallet++;
			assert_near(q[2], 0, 0);
			/* nothing under the box (its shadow from the camera is within 0.2 mm of its footprint) */
			assert_false(q[0] > 40.2 && q[0] < 59.8 && q[1] > 40.2 && q[1] < 59.8);
		}
	}
	/* the pallet minus the box's footprint: 9600 mm^2 at 1 point per mm^2 */
	assert_true(fabs((double)n_pallet - 9600) < 5 * sqrt(9600));
	/* deterministic */
	cl_scan s2;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s2), 0);
	assert_int_equal(s2.cloud.n, s.cloud.n);
	assert_memory_equal(s2.cloud.xyz, s.cloud.xyz, 3 * s.cloud.n * sizeof(float));
	assert_memory_equal(s2.label, s.label, s.cloud.n * sizeof(int32_t));
	cl_scan_finish(&s2);
	cl_scan_finish(&s);
	/* a camera off to the side sees the box's side facing it */
	p.camera[0] = 1000;
	p.camera[2] = 600;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	size_t side = 0;
	for (size_t i = 0; i < s.cloud.n; i++)
		if (s.label[i] == 0 && fabs(s.cloud.xyz[3 * i] - 60) < 1e-4)
			side++;
	assert_true(fabs((double)side - 200) < 5 * sqrt(200)); /* the x = 60 face, 20 x 10 mm */
	cl_scan_finish(&s);
	cl_mesh_finish(&box);
}

static void scan_occlusion(void **state)
{
	(void)state;
	/* a small box under a wide slab held above it: the box is not visible at all, nor the pallet below */
	cl_mesh box, slab;
	make_box(&box, 10, 10, 10);
	make_box(&slab, 60, 60, 4);
	double tb[3] = { 45, 45, 0 }, ts[3] = { 20, 20, 30 };
	cl_scan_part parts[2] = { { &box, cl_tf_from_rpy(0, 0, 0, tb) }, { &slab, cl_tf_from_rpy(0, 0, 0, ts) } };
	cl_scan_params p;
	scan_params(&p);
	cl_scan s;
	assert_int_equal(cl_scan_synth(parts, 2, &p, &s), 0);
	assert_true(s.n_sampled[0] > 500);
	assert_int_equal(s.n_visible[0], 0);
	assert_near((double)s.n_visible[1] / s.n_sampled[1], 3600.0 / (2 * 3600 + 4 * 240), 0.02);
	for (size_t i = 0; i < s.cloud.n; i++) {
		const float *q = &s.cloud.xyz[3 * i];
		assert_int_not_equal(s.label[i], 0);
		if (s.label[i] == CL_SCAN_PALLET)
			assert_false(q[0] > 21 && q[0] < 79 && q[1] > 21 && q[1] < 79);
	}
	cl_scan_finish(&s);
	/* the same box beside the slab is seen */
	double tb2[3] = { 85, 5, 0 };
	parts[0].T_P_M = cl_tf_from_rpy(0, 0, 0, tb2);
	assert_int_equal(cl_scan_synth(parts, 2, &p, &s), 0);
	assert_true(s.n_visible[0] > 80);
	cl_scan_finish(&s);
	cl_mesh_finish(&box);
	cl_mesh_finish(&slab);
}

static void scan_laser_shadow(void **state)
{
	(void)state;
	/* a 40 mm tall box lit from 30 deg off vertical towards -x: its shadow on the pallet reaches 40 tan 30 =
	 * 23.1 mm past its +x face, and nothing of the pallet in it is measured; the lit side is */
	cl_mesh box;
	make_box(&box, 20, 20, 40);
	double t[3] = { 40, 40, 0 };
	cl_scan_part part = { &box, cl_tf_from_rpy(0, 0, 0, t) };
	cl_scan_params p;
	scan_params(&p);
	p.laser_dir[0] = -0.5;
	p.laser_dir[2] = sqrt(0.75);
	cl_scan s;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	size_t behind = 0, front = 0, top = 0;
	for (size_t i = 0; i < s.cloud.n; i++) {
		const float *q = &s.cloud.xyz[3 * i];
		if (s.label[i] == 0) {
			assert_near(q[2], 40, 1e-4);
			top++;
		} else if (q[1] > 41 && q[1] < 59) {
			if (q[0] > 60.5 && q[0] < 82.5)
				behind++;
			if (q[0] > 17.5 && q[0] < 39.5)
				front++;
		}
	}
	assert_int_equal(behind, 0);
	assert_true(front > 300); /* 22 x 18 mm at 1 point per mm^2 */
	assert_true(top > 300);
	cl_scan_finish(&s);
	/* without the laser test the shadow is measured */
	p.laser_dir[0] = p.laser_dir[2] = 0;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	behind = 0;
	for (size_t i = 0; i < s.cloud.n; i++) {
		const float *q = &s.cloud.xyz[3 * i];
		if (s.label[i] < 0 && q[1] > 41 && q[1] < 59 && q[0] > 60.5 && q[0] < 82.5)
			behind++;
	}
	assert_true(behind > 300);
	cl_scan_finish(&s);
	p.laser_dir[0] = 1;
	p.laser_dir[2] = 1;
	assert_true(cl_scan_synth(&part, 1, &p, &s) < 0);
	assert_non_null(strstr(cl_err_msg(), "laser_dir"));
	cl_mesh_finish(&box);
}

static void scan_noise_holes_outliers(void **state)
{
	(void)state;
	cl_mesh plate;
	assert_int_equal(cl_mesh_read("config/models/plate.stl", &plate), 0);
	/* the plate resting on its bottom face at the pallet centre, rotated 30 degrees */
	double t[3] = { 175, 130, 4 };
	cl_scan_part part = { &plate, cl_tf_from_rpy(0, 0, M_PI / 6, t) };
	cl_scan_params p;
	cl_scan_params_default(&p);
	p.spacing_mm = 0.7;
	p.pallet = false;
	p.noise_sigma_mm = 0.05;
	cl_scan s;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	/* the top face at z = 8: mean and spread of z along the (nearly vertical) ray */
	double sum = 0, sum2 = 0;
	size_t n = 0;
	for (size_t i = 0; i < s.cloud.n; i++)
		if (s.label[i] == 0 && s.cloud.normals[3 * i + 2] > 0.99) {
			double e = s.cloud.xyz[3 * i + 2] - 8.0;
			sum += e;
			sum2 += e * e;
			n++;
		}
	assert_true(n > 10000);
	double mean = sum / n, sd = sqrt(sum2 / n - mean * mean);
	assert_near(mean, 0, 0.003);
	assert_near(sd, 0.05, 0.003);
	/* the top face is 120 x 80 minus the holes; the hole walls are seen only at grazing angles */
	double top = 120.0 * 80 - 4 * M_PI * 25;
	assert_near(n, top / (0.7 * 0.7), 5 * sqrt(top / 0.49));
	size_t clean = s.cloud.n;
	cl_scan_finish(&s);
	/* holes: 6 discs of 3 mm radius take at most 6 * pi * 9 mm^2 of points, and at least something */
	p.n_holes = 6;
	p.hole_radius_mm = 3;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	double lost = (double)clean - s.cloud.n;
	assert_true(lost > 0.5 * M_PI * 9 / 0.49);
	assert_true(lost < 6 * M_PI * 9 / 0.49 * 1.3);
	assert_int_equal(s.n_visible[0], s.cloud.n);
	size_t holed = s.cloud.n;
	cl_scan_finish(&s);
	/* outliers: 5 % of the final cloud, all off the surface box in z between 1 and 18 mm */
	p.outlier_fraction = 0.05;
	assert_int_equal(cl_scan_synth(&part, 1, &p, &s), 0);
	size_t no = 0;
	for (size_t i = 0; i < s.cloud.n; i++)
		if (s.label[i] == CL_SCAN_OUTLIER) {
			no++;
			assert_true(s.cloud.xyz[3 * i + 2] >= 1 && s.cloud.xyz[3 * i + 2] <= 18.001);
			double l = hypot(hypot(s.cloud.normals[3 * i], s.cloud.normals[3 * i + 1]), s.cloud.normals[3 * i + 2]);
			assert_near(l, 1, 1e-5);
		}
	assert_int_equal(s.cloud.n - no, holed);
	assert_near((double)no / s.cloud.n, 0.05, 0.001);
	cl_scan_finish(&s);
	/* bad parameters */
	p.outlier_fraction = 1;
	assert_true(cl_scan_synth(&part, 1, &p, &s) < 0);
	assert_non_null(strstr(cl_err_msg(), "outlier_fraction"));
	assert_null(s.label);
	p.outlier_fraction = 0;
	p.spacing_mm = NAN;
	assert_true(cl_scan_synth(&part, 1, &p, &s) < 0);
	assert_non_null(strstr(cl_err_msg(), "spacing_mm"));
	p.spacing_mm = 1;
	p.noise_sigma_mm = -1;
	assert_true(cl_scan_synth(&part, 1, &p, &s) < 0);
	p.noise_sigma_mm = 0;
	cl_mesh none = { 0 };
	cl_scan_part bad = { &none, cl_tf_identity() };
	assert_true(cl_scan_synth(&bad, 1, &p, &s) < 0);
	assert_non_null(strstr(cl_err_msg(), "part 0"));
	assert_true(cl_scan_synth(NULL, 0, &p, &s) < 0);
	cl_scan_finish(&s);
	cl_scan_finish(NULL);
	cl_mesh_finish(&plate);
}

static void rng(void **state)
{
	(void)state;
	cl_rng r;
	cl_rng_seed(&r, 42);
	double s = 0, s2 = 0, u = 0;
	const int n = 200000;
	for (int i = 0; i < n; i++) {
		double g = cl_rng_gauss(&r);
		s += g;
		s2 += g * g;
		double x = cl_rng_uniform(&r);
		assert_true(x >= 0 && x < 1);
		u += x;
	}
	assert_near(s / n, 0, 0.01);
	assert_near(s2 / n, 1, 0.01);
	assert_near(u / n, 0.5, 0.005);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(area_weighted), cmocka_unit_test(spaced),
		cmocka_unit_test(scan_one_box),  cmocka_unit_test(scan_occlusion),
		cmocka_unit_test(scan_laser_shadow), cmocka_unit_test(scan_noise_holes_outliers),
		cmocka_unit_test(rng),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
