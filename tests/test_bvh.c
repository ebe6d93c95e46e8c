/* Triangle BVH: nearest hit, any hit and plane queries against brute force on random soups. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/bvh.h"
#include "clampless/error.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

static double urand(unsigned *s)
{
	*s = *s * 1103515245u + 12345u;
	return ((*s >> 8) & 0xffffff) / 16777216.0;
}

/* n small triangles scattered in a 100 mm cube */
static float *soup(uint32_t n, unsigned seed)
{
	float *t = malloc(9 * sizeof(float) * n);
	for (uint32_t i = 0; i < n; i++) {
		double c[3] = { 100 * urand(&seed), 100 * urand(&seed), 100 * urand(&seed) };
		for (int v = 0; v < 3; v++)
			for (int k = 0; k < 3; k++)
				t[9 * i + 3 * v + k] = (float)(c[k] + 8 * (urand(&seed) - 0.5));
	}
	return t;
}

/* the same test as the tree's, without the tree */
static bool brute(const float *tris, uint32_t n, const double o[3], const double d[3], double tmax, double *t_best,
		  uint32_t *tri)
{
	bool found = false;
	*t_best = tmax;
	for (uint32_t i = 0; i < n; i++) {
		const float *tv = tris + 9 * i;
		double e1[3], e2[3], s[3];
		for (int k = 0; k < 3; k++) {
			e1[k] = tv[3 + k] - tv[k];
			e2[k] = tv[6 + k] - tv[k];
			s[k] = o[k] - tv[k];
		}
		double p[3] = { d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0] };
		double det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
		if (fabs(det) < 1e-18)
			continue;
		double u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) / det;
		double q[3] = { s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0] };
		double v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) / det;
		double t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / det;
		if (u < 0 || v < 0 || u + v > 1 || t < 0 || t > *t_best)
			continue;
		*t_best = t;
		*tri = i;
		found = true;
	}
	return found;
}

static void nearest_matches_brute_force(void **state)
{
	(void)state;
	const uint32_t n = 3000;
	float *tris = soup(n, 7);
	cl_bvh *b;
	assert_int_equal(cl_bvh_create(tris, n, &b), 0);
	assert_int_equal(cl_bvh_count(b), n);
	unsigned s = 99;
	int hits = 0;
	for (int r = 0; r < 2000; r++) {
		double o[3] = { -50 + 200 * urand(&s), -50 + 200 * urand(&s), -50 + 200 * urand(&s) };
		double tgt[3] = { 100 * urand(&s), 100 * urand(&s), 100 * urand(&s) };
		double d[3] = { tgt[0] - o[0], tgt[1] - o[1], tgt[2] - o[2] };
		double len = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
		for (int k = 0; k < 3; k++)
			d[k] /= len;
		if (r % 7 == 0) /* axis-aligned rays exercise the zero-direction slabs */
			d[0] = d[1] = 0, d[2] = 1;
		double tb;
		uint32_t ib = 0;
		bool fb = brute(tris, n, o, d, 1e9, &tb, &ib);
		cl_bvh_hit h;
		bool f = cl_bvh_nearest(b, o, d, 0, 1e9, &h);
		assert_int_equal(f, fb);
		assert_int_equal(cl_bvh_any(b, o, d, 0, 1e9), fb);
		if (f) {
			hits++;
			assert_true(fabs(h.t - tb) < 1e-7 * (1 + tb));
			/* the hit point from barycentrics is on the ray */
			float tv[9];
			cl_bvh_triangle(b, h.tri, tv);
			for (int k = 0; k < 3; k++) {
				double p = (1 - h.u - h.v) * tv[k] + h.u * tv[3 + k] + h.v * tv[6 + k];
				assert_true(fabs(p - (o[k] + h.t * d[k])) < 1e-6);
			}
			/* a shadow ray stopping short of the nearest hit sees nothing */
			assert_false(cl_bvh_any(b, o, d, 0, tb * 0.999));
		}
	}
	assert_true(hits > 500); /* the test must exercise hits, not only misses */
	cl_bvh_destroy(b);
	free(tris);
}

static void plane_query_matches_brute_force(void **state)
{
	(void)state;
	const uint32_t n = 2000;
	float *tris = soup(n, 3);
	cl_bvh *b;
	assert_int_equal(cl_bvh_create(tris, n, &b), 0);
	uint32_t *idx = malloc(sizeof(uint32_t) * n);
	char *seen = calloc(n, 1);
	double nrm[3] = { 0.5, -0.3, 0.8 };
	double l = sqrt(0.25 + 0.09 + 0.64);
	for (int k = 0; k < 3; k++)
		nrm[k] /= l;
	for (double d = -10; d < 150; d += 17.3) {
		uint32_t want = 0;
		memset(seen, 0, n);
		for (uint32_t i = 0; i < n; i++) {
			double lo = 1e9, hi = -1e9;
			for (int v = 0; v < 3; v++) {
				const float *p = tris + 9 * i + 3 * v;
				double s = nrm[0] * p[0] + nrm[1] * p[1] + nrm[2] * p[2] - d;
				lo = fmin(lo, s);
				hi = fmax(hi, s);
			}
			if (lo <= 0 && hi >= 0) {
				want++;
				seen[i] = 1;
			}
		}
		uint32_t got = cl_bvh_plane_query(b, nrm, d, idx, n);
		assert_int_equal(got, want);
		for (uint32_t i = 0; i < got; i++) {
			assert_true(seen[idx[i]]);
			seen[idx[i]] = 0; /* each exactly once */
		}
		/* a short buffer still reports the full count */
		if (want > 3)
			assert_int_equal(cl_bvh_plane_query(b, nrm, d, idx, 3), want);
	}
	free(seen);
	free(idx);
	cl_bvh_destroy(b);
	free(tris);
}

static void empty_degenerate_and_bad_input(void **state)
{
	(void)state;
	cl_bvh *b = NULL;
	double o[3] = { 0, 0, -1 }, d[3] = { 0, 0, 1 }, n[3] = { 0, 0, 1 };
	assert_int_equal(cl_bvh_create(NULL, 0, &b), 0);
	assert_false(cl_bvh_nearest(b, o, d, 0, 10, NULL));
	assert_int_equal(cl_bvh_plane_query(b, n, 0, NULL, 0), 0);
	cl_bvh_destroy(b);
	cl_bvh_destroy(NULL);

	float deg[9] = { 0, 0, 0, 1, 1, 0, 2, 2, 0 }; /* collinear: zero area */
	assert_int_equal(cl_bvh_create(deg, 1, &b), 0);
	assert_false(cl_bvh_any(b, o, d, 0, 10));
	cl_bvh_destroy(b);

	float nan_tri[18] = { 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, NAN, 1, 0 };
	assert_int_equal(cl_bvh_create(nan_tri, 2, &b), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "triangle 1"));
	assert_int_equal(cl_bvh_create(NULL, 3, &b), -CL_EINVAL);
	assert_int_equal(cl_bvh_create(deg, 1, NULL), -CL_EINVAL);

	/* many triangles with one centroid: the build must still terminate and answer */
	float *same = malloc(9 * sizeof(float) * 100);
	for (int i = 0; i < 100; i++) {
		float t[9] = { -1, -1, 0, 1, -1, 0, 0, 1, 0 };
		memcpy(same + 9 * i, t, sizeof t);
	}
	assert_int_equal(cl_bvh_create(same, 100, &b), 0);
	cl_bvh_hit h;
	assert_true(cl_bvh_nearest(b, o, d, 0, 10, &h));
	assert_true(fabs(h.t - 1) < 1e-12);
	assert_int_equal(cl_bvh_plane_query(b, n, 0, NULL, 0), 100);
	cl_bvh_destroy(b);
	free(same);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(nearest_matches_brute_force),
		cmocka_unit_test(plane_query_matches_brute_force),
		cmocka_unit_test(empty_degenerate_and_bad_input),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
