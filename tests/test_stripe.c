/* The synthetic stripe generator: its truth is what the extractor's tests stand on, so check it on its own. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/stripe.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static void rng_is_deterministic_and_normal(void **state)
{
	(void)state;
	cl_rng a, b;
	cl_rng_seed(&a, 42);
	cl_rng_seed(&b, 42);
	for (int i = 0; i < 1000; i++)
		assert_int_equal(cl_rng_next(&a), cl_rng_next(&b));
	cl_rng_seed(&b, 43);
	assert_int_not_equal(cl_rng_next(&a), cl_rng_next(&b));
	/* the first xoshiro256** output for splitmix64(0)-seeded state is fixed across machines */
	cl_rng_seed(&a, 0);
	uint64_t first = cl_rng_next(&a);
	cl_rng_seed(&a, 0);
	assert_int_equal(cl_rng_next(&a), first);

	double s = 0, ss = 0, u = 0;
	const int n = 200000;
	cl_rng_seed(&a, 7);
	for (int i = 0; i < n; i++) {
		double x = cl_rng_normal(&a);
		s += x;
		ss += x * x;
		double y = cl_rng_uniform(&a);
		assert_true(y >= 0 && y < 1);
		u += y;
	}
	assert_true(fabs(s / n) < 0.01);
	assert_true(fabs(ss / n - 1) < 0.02);
	assert_true(fabs(u / n - 0.5) < 0.005);
}

static void gaussian_is_pixel_integrated(void **state)
{
	(void)state;
	const double sigmas[] = { 0.5, 1.0, 2.0, 4.25 };
	for (int k = 0; k < 4; k++)
		for (double c = 40.0; c < 41.0; c += 0.125) {
			float line[100] = { 0 };
			cl_stripe_add_gaussian(line, 1, 100, c, sigmas[k], 100.0);
			double sum = 0, m1 = 0;
			for (int i = 0; i < 100; i++) {
				sum += line[i];
				m1 += line[i] * i;
				assert_true(line[i] >= 0);
				if (fabs(i - c) > 5 * sigmas[k] + 1.5)
					assert_true(line[i] == 0); /* untouched beyond the reach */
			}
			/* area: a sigma sqrt(2 pi) (the tails beyond 5 sigma are below 1e-6) */
			assert_true(fabs(sum - 100.0 * sigmas[k] * sqrt(2 * M_PI)) < 1e-3 * sum);
			/* the mean of a pixel-integrated Gaussian is its centre, but for the sampling's ripple
			 * (~exp(-2 pi^2 sigma^2) / pi: 2e-3 at sigma 0.5, 1e-9 at sigma 1) and float rounding */
			assert_true(fabs(m1 / sum - c) < (sigmas[k] < 1 ? 3e-3 : 1e-4));
		}
	/* a wide stripe's sampled peak is the peak */
	float line[60] = { 0 };
	cl_stripe_add_gaussian(line, 1, 60, 30.0, 4.0, 200.0);
	assert_true(fabs(line[30] - 200.0 * (4.0 * sqrt(M_PI / 2)) * erf(0.5 / (4.0 * M_SQRT2)) * 2) < 1e-3);
	assert_true(line[30] > 199.0 && line[30] < 200.0);
	/* a strided column, clipped at the line's ends */
	float img[10 * 3] = { 0 };
	cl_stripe_add_gaussian(img + 1, 3, 10, 0.0, 1.0, 50.0);
	assert_true(img[1] > 30 && img[0] == 0 && img[2] == 0);
	assert_true(img[1 + 3] > img[1 + 6]);
	/* nonsense leaves the line alone */
	cl_stripe_add_gaussian(line, 1, 60, NAN, 1, 1);
	cl_stripe_add_gaussian(line, 1, 60, 3, 0, 1);
	cl_stripe_add_gaussian(NULL, 1, 60, 3, 1, 1);
}

static void noise_and_ambient(void **state)
{
	(void)state;
	enum { W = 256, H = 256 };
	static float f[W * H];
	static uint8_t b[W * H];
	memset(f, 0, sizeof f);
	cl_stripe_add_ambient(f, W, H, W, 10, 0.5, 0.25);
	assert_true(f[0] == 10.0f);
	assert_true(fabs(f[3 * W + 4] - (10 + 0.5 * 4 + 0.25 * 3)) < 1e-5);
	cl_rng r;
	cl_rng_seed(&r, 3);
	memset(f, 0, sizeof f);
	cl_stripe_add_ambient(f, W, H, W, 100, 0, 0);
	cl_stripe_add_noise(f, W, H, W, 3.0, 0.1, &r); /* variance 9 + 0.1 * 100 = 19 */
	double s = 0, ss = 0;
	for (int i = 0; i < W * H; i++) {
		s += f[i];
		ss += (f[i] - 100) * (f[i] - 100);
	}
	assert_true(fabs(s / (W * H) - 100) < 0.1);
	assert_true(fabs(ss / (W * H) - 19) < 0.5);

	memset(b, 0, sizeof b);
	cl_stripe_add_ambient_u8(b, W, H, W, 50.4, 1.0, 0);
	assert_int_equal(b[0], 50);
	assert_int_equal(b[W - 1], 255); /* 305: clipped */
	memset(b, 60, sizeof b);
	cl_stripe_add_noise_u8(b, W, H, W, 4.0, 0, &r);
	s = ss = 0;
	for (int i = 0; i < W * H; i++) {
		s += b[i];
		ss += (b[i] - 60.0) * (b[i] - 60.0);
	}
	assert_true(fabs(s / (W * H) - 60) < 0.1);
	assert_true(fabs(ss / (W * H) - (16 + 1.0 / 12)) < 0.6); /* plus rounding's 1/12 */

	float g[4] = { -3.0f, 12.5f, 254.6f, 900.0f };
	uint8_t o[4];
	cl_stripe_to_u8(g, 4, 1, 4, o, 4);
	assert_int_equal(o[0], 0);
	assert_int_equal(o[1], 13);
	assert_int_equal(o[2], 255);
	assert_int_equal(o[3], 255);
}

static void render_truth_gaps_reflections(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(200, 100);
	s.v0 = 50.0;
	s.slope = 0.1;
	s.curvature = 0.001;
	s.noise_sigma = 0;
	s.ambient = 0;
	s.n_gaps = 1;
	s.gaps[0].u0 = 20, s.gaps[0].u1 = 30;
	s.n_reflections = 1;
	s.reflections[0] = (cl_stripe_reflection){ .offset = 30, .peak_ratio = 0.5, .u0 = 20, .u1 = 40 };
	uint8_t *img = malloc(210 * 100);
	double truth[200];
	assert_int_equal(cl_stripe_render(&s, img, 210, truth), 0);
	for (uint32_t u = 0; u < 200; u++) {
		double x = u - 100.0, want = 50.0 + 0.1 * x + 0.001 * x * x;
		if (u >= 20 && u < 30) {
			assert_true(isnan(truth[u]));
			assert_true(isnan(cl_stripe_centre(&s, u)));
		} else {
			assert_true(fabs(truth[u] - want) < 1e-12);
		}
		/* the brightest pixel is the one nearest the centre (noise-free), and the column's centroid near it */
		int best = 0;
		double sum = 0, m1 = 0;
		for (int v = 0; v < 100; v++) {
			if (img[v * 210 + u] > img[best * 210 + u])
				best = v;
			if (fabs(v - want) < 12) {
				sum += img[v * 210 + u];
				m1 += v * img[v * 210 + u];
			}
		}
		if (u >= 20 && u < 30) {
			/* only the reflection, 30 rows below the hidden line, at half the peak */
			assert_true(fabs(best - (want + 30)) <= 1);
			assert_true(img[best * 210 + u] > 90 && img[best * 210 + u] < 110);
			assert_true(sum < 1e-9);
		} else {
			assert_true(fabs(best - want) <= 1.0); /* 8-bit ties: the first of two */
			assert_true(fabs(m1 / sum - want) < 0.05); /* 8-bit rounding only */
		}
	}
	assert_true(isnan(cl_stripe_centre(&s, 200)));
	assert_true(isnan(cl_stripe_centre(NULL, 0)));
	free(img);
}

static void render_is_deterministic_and_saturates(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(64, 48);
	s.peak = 500; /* clips */
	s.speckle = 0.2;
	s.shot_gain = 0.1;
	uint8_t a[64 * 48], b[64 * 48];
	assert_int_equal(cl_stripe_render(&s, a, 64, NULL), 0);
	assert_int_equal(cl_stripe_render(&s, b, 64, NULL), 0);
	assert_memory_equal(a, b, sizeof a);
	int sat = 0;
	for (size_t i = 0; i < sizeof a; i++)
		sat += a[i] == 255;
	assert_true(sat >= 64 * 2); /* at least two clipped rows' worth */
	s.seed = 2;
	assert_int_equal(cl_stripe_render(&s, b, 64, NULL), 0);
	assert_memory_not_equal(a, b, sizeof a);

	/* the stripe along rows: entry i is row i and its centre a column */
	cl_stripe_spec t = cl_stripe_spec_default(48, 64);
	t.along_rows = 1;
	t.v0 = 20.0;
	t.noise_sigma = 0;
	double truth[64];
	assert_int_equal(cl_stripe_render(&t, a, 48, truth), 0);
	assert_true(truth[63] == 20.0);
	for (int v = 0; v < 64; v++) {
		int best = 0;
		for (int u = 0; u < 48; u++)
			if (a[v * 48 + u] > a[v * 48 + best])
				best = u;
		assert_int_equal(best, 20);
	}
}

static void bad_arguments(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(10, 10);
	uint8_t img[100];
	assert_int_equal(cl_stripe_render(NULL, img, 10, NULL), -CL_EINVAL);
	assert_int_equal(cl_stripe_render(&s, NULL, 10, NULL), -CL_EINVAL);
	assert_int_equal(cl_stripe_render(&s, img, 9, NULL), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "stride 9 < width 10"));
	s.sigma = 0;
	assert_int_equal(cl_stripe_render(&s, img, 10, NULL), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "sigma"));
	s = cl_stripe_spec_default(0, 10);
	assert_int_equal(cl_stripe_render(&s, img, 10, NULL), -CL_EINVAL);
	s = cl_stripe_spec_default(10, 10);
	s.n_gaps = 99;
	assert_int_equal(cl_stripe_render(&s, img, 10, NULL), -CL_EINVAL);
	assert_int_equal(cl_stripe_write_pgm("/nonexistent-dir/x.pgm", img, 10, 10, 10), -ENOENT);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent-dir/x.pgm"));
	assert_int_equal(cl_stripe_write_pgm("x.pgm", img, 10, 10, 5), -CL_EINVAL);
}

static void writes_pgm(void **state)
{
	(void)state;
	char path[] = "/tmp/test_stripe.XXXXXX";
	int fd = mkstemp(path);
	assert_true(fd >= 0);
	close(fd);
	uint8_t img[3 * 8];
	for (int i = 0; i < 24; i++)
		img[i] = (uint8_t)(i * 10);
	assert_int_equal(cl_stripe_write_pgm(path, img, 5, 3, 8), 0); /* 5 of each 8 bytes */
	FILE *f = fopen(path, "rb");
	assert_non_null(f);
	char buf[64];
	size_t n = fread(buf, 1, sizeof buf, f);
	fclose(f);
	unlink(path);
	const char *hdr = "P5\n5 3\n255\n";
	assert_int_equal(n, strlen(hdr) + 15);
	assert_memory_equal(buf, hdr, strlen(hdr));
	const uint8_t *px = (const uint8_t *)buf + strlen(hdr);
	assert_int_equal(px[0], 0);
	assert_int_equal(px[4], 40);
	assert_int_equal(px[5], 80); /* row 1 starts at byte 8 of the source */
	assert_int_equal(px[14], 200);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(rng_is_deterministic_and_normal),
		cmocka_unit_test(gaussian_is_pixel_integrated),
		cmocka_unit_test(noise_and_ambient),
		cmocka_unit_test(render_truth_gaps_reflections),
		cmocka_unit_test(render_is_deterministic_and_saturates),
		cmocka_unit_test(bad_arguments),
		cmocka_unit_test(writes_pgm),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
