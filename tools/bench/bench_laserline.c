/* Laser-line extraction: time per 1600x1200 frame against the time to read the frame once, and the
 * sub-pixel error of every estimator against the generator's truth (bias on noise-free stripes, RMS and
 * max at three noise levels). One figure a line: `bench: <name> <value> <unit>`. */
#include "clampless/laserline.h"
#include "clampless/stripe.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

enum { W = 1600, H = 1200, NFRAMES = 8 };

static double now_ms(void)
{
	struct timespec t;
	clock_gettime(CLOCK_MONOTONIC, &t);
	return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

static int cmp_double(const void *a, const void *b)
{
	double x = *(const double *)a, y = *(const double *)b;
	return x < y ? -1 : x > y;
}

static double median(double *v, int n)
{
	qsort(v, (size_t)n, sizeof *v, cmp_double);
	return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/* The baseline: read every byte of the frame once (a plain sum; the compiler vectorises it). */
static uint64_t byte_sum(const uint8_t *img, size_t n)
{
	uint64_t total = 0;
	for (size_t i = 0; i < n; i += 4096) {
		uint32_t acc = 0;
		size_t end = i + 4096 < n ? i + 4096 : n;
		for (size_t k = i; k < end; k++)
			acc += img[k];
		total += acc;
	}
	return total;
}

static volatile uint64_t sink;

/* Median ms of `runs` extractions cycling over the frames (so they come from memory, not L1/L2). */
static double time_extract(const cl_laserline_params *p, uint8_t **frames, uint32_t w, uint32_t h, int runs,
			   cl_profile *prof)
{
	double *t = malloc(sizeof(double) * (size_t)runs);
	for (int i = 0; i < 2 * NFRAMES; i++)
		cl_laserline_extract(p, frames[i % NFRAMES], w, h, w, prof);
	for (int i = 0; i < runs; i++) {
		double t0 = now_ms();
		int n = cl_laserline_extract(p, frames[i % NFRAMES], w, h, w, prof);
		t[i] = now_ms() - t0;
		sink += (uint64_t)n;
	}
	double m = median(t, runs);
	free(t);
	return m;
}

static double time_sum(uint8_t **frames, size_t n, int runs)
{
	double *t = malloc(sizeof(double) * (size_t)runs);
	for (int i = 0; i < 2 * NFRAMES; i++)
		sink += byte_sum(frames[i % NFRAMES], n);
	for (int i = 0; i < runs; i++) {
		double t0 = now_ms();
		sink += byte_sum(frames[i % NFRAMES], n);
		t[i] = now_ms() - t0;
	}
	double m = median(t, runs);
	free(t);
	return m;
}

/* Error over `nseeds` frames of w x h with the given stripe: rms and max over found columns, plus the count
 * of columns missed. The slope sweeps the centre through every sub-pixel phase. */
static void accuracy(int estimator, double sigma, double noise, int nseeds, double *rms, double *maxe, int *missed)
{
	const uint32_t w = 1600, h = 160;
	uint8_t *img = malloc((size_t)w * h);
	double *truth = malloc(sizeof(double) * w);
	cl_profile prof;
	cl_profile_init(&prof, w);
	cl_laserline_params p = cl_laserline_params_default();
	p.estimator = estimator;
	double ss = 0, mx = 0;
	long m = 0;
	*missed = 0;
	for (int s = 0; s < nseeds; s++) {
		cl_stripe_spec sp = cl_stripe_spec_default(w, h);
		sp.sigma = sigma;
		sp.peak = 200;
		sp.noise_sigma = noise;
		sp.v0 = 80.0 + 0.173 * s;
		sp.slope = 7.0 / w; /* 7 rows over the width: every phase, many times */
		sp.seed = 1000 + (uint64_t)s;
		cl_stripe_render(&sp, img, w, truth);
		cl_laserline_extract(&p, img, w, h, w, &prof);
		for (uint32_t u = 0; u < w; u++) {
			if (!(prof.pts[u].flags & CL_LINE_FOUND)) {
				(*missed)++;
				continue;
			}
			double d = prof.pts[u].pos - truth[u];
			ss += d * d;
			mx = fabs(d) > mx ? fabs(d) : mx;
			m++;
		}
	}
	*rms = m ? sqrt(ss / (double)m) : NAN;
	*maxe = mx;
	cl_profile_finish(&prof);
	free(img);
	free(truth);
}

int main(void)
{
	const cl_laserline_params def = cl_laserline_params_default();
	const char *defname = cl_laserline_estimator_name(def.estimator);
	uint8_t *frames[NFRAMES];
	cl_profile prof;
	cl_profile_init(&prof, W > H ? W : H);

	/* the cell's frame: a tilted, slightly bowed stripe, sigma 2, peak 200, noise 2, ambient 10 */
	for (int i = 0; i < NFRAMES; i++) {
		frames[i] = aligned_alloc(64, (size_t)W * H);
		cl_stripe_spec s = cl_stripe_spec_default(W, H);
		s.v0 = 300 + 80 * i;
		s.slope = 0.05 * (i - 3.5);
		s.curvature = 2e-5;
		s.seed = 10 + (uint64_t)i;
		cl_stripe_render(&s, frames[i], W, NULL);
	}
	const int runs = 400;
	double t_sum = time_sum(frames, (size_t)W * H, runs);
	double t_ex = time_extract(&def, frames, W, H, runs, &prof);
	double t_sum2 = time_sum(frames, (size_t)W * H, runs); /* again: the machine is shared */
	if (t_sum2 < t_sum)
		t_sum = t_sum2;
	printf("bench: laserline.ms_per_frame %.3f ms\n", t_ex);
	printf("bench: laserline.memread_ms %.3f ms\n", t_sum);
	printf("bench: laserline.ratio_to_memread %.2f x\n", t_ex / t_sum);
	printf("bench: laserline.found_per_frame %u columns\n", cl_profile_count(&prof));
	/* the split: pass 1 alone (a contrast no column reaches, so no column is measured) */
	cl_laserline_params only_pass1 = def;
	only_pass1.min_contrast = 255;
	double t_p1 = time_extract(&only_pass1, frames, W, H, runs, &prof);
	printf("bench: laserline.pass1_ms %.3f ms\n", t_p1);
	printf("bench: laserline.per_column_ns %.1f ns\n", (t_ex - t_p1) * 1e6 / W);

	/* every estimator on the same frames */
	for (int e = 0; e < CL_LASERLINE_N_ESTIMATORS; e++) {
		cl_laserline_params p = def;
		p.estimator = e;
		printf("bench: laserline.%s.ms_per_frame %.3f ms\n", cl_laserline_estimator_name(e),
		       time_extract(&p, frames, W, H, 100, &prof));
	}

	/* a hard frame: reflections on a third of the columns, a strong ambient gradient, gaps, noise 3 */
	for (int i = 0; i < NFRAMES; i++) {
		cl_stripe_spec s = cl_stripe_spec_default(W, H);
		s.v0 = 400 + 50 * i;
		s.slope = 0.1;
		s.ambient = 5;
		s.ambient_gu = 0.03;
		s.ambient_gv = 0.04;
		s.noise_sigma = 3;
		s.n_reflections = 2;
		s.reflections[0] = (cl_stripe_reflection){ .offset = 60, .peak_ratio = 1.2, .u0 = 200, .u1 = 500 };
		s.reflections[1] = (cl_stripe_reflection){ .offset = -30, .peak_ratio = 0.6, .u0 = 900, .u1 = 1150 };
		s.n_gaps = 1;
		s.gaps[0].u0 = 1300, s.gaps[0].u1 = 1400;
		s.seed = 50 + (uint64_t)i;
		cl_stripe_render(&s, frames[i], W, NULL);
	}
	printf("bench: laserline.hard_frame.ms_per_frame %.3f ms\n", time_extract(&def, frames, W, H, 200, &prof));

	/* a camera turned 90 deg: one crossing per row of a 1200 x 1600 frame */
	for (int i = 0; i < NFRAMES; i++) {
		cl_stripe_spec s = cl_stripe_spec_default(H, W);
		s.along_rows = 1;
		s.v0 = 300 + 60 * i;
		s.slope = 0.05;
		s.seed = 70 + (uint64_t)i;
		cl_stripe_render(&s, frames[i], H, NULL);
	}
	cl_laserline_params pr = def;
	pr.along_rows = 1;
	printf("bench: laserline.rows.ms_per_frame %.3f ms\n", time_extract(&pr, frames, H, W, 200, &prof));

	/* bias: noise-free stripes swept through every sub-pixel phase; max |error| */
	const double bias_sigmas[] = { 1.0, 1.5, 2.0, 3.0, 4.25 };
	for (int e = 0; e < CL_LASERLINE_N_ESTIMATORS; e++)
		for (int k = 0; k < 5; k++) {
			double rms, mx;
			int missed;
			accuracy(e, bias_sigmas[k], 0.0, 1, &rms, &mx, &missed);
			printf("bench: laserline.%s.bias_px.sigma%.2g %.4f px\n", cl_laserline_estimator_name(e),
			       bias_sigmas[k], mx);
		}

	/* noise: peak 200, sigma 1.5, 2 and 3 px pooled, at noise sigma 1, 2 and 5 counts */
	const double noises[] = { 1, 2, 5 }, sigmas[] = { 1.5, 2.0, 3.0 };
	for (int e = 0; e < CL_LASERLINE_N_ESTIMATORS; e++)
		for (int k = 0; k < 3; k++) {
			double ss = 0, mx = 0;
			int missed_all = 0;
			for (int j = 0; j < 3; j++) {
				double rms, m;
				int missed;
				accuracy(e, sigmas[j], noises[k], 4, &rms, &m, &missed);
				ss += rms * rms;
				mx = m > mx ? m : mx;
				missed_all += missed;
			}
			const char *name = cl_laserline_estimator_name(e);
			int is_def = e == def.estimator;
			if (is_def) {
				printf("bench: laserline.rms_px.noise%.0f %.4f px\n", noises[k], sqrt(ss / 3));
				printf("bench: laserline.max_px.noise%.0f %.4f px\n", noises[k], mx);
				printf("bench: laserline.missed.noise%.0f %d columns\n", noises[k], missed_all);
			} else {
				printf("bench: laserline.%s.rms_px.noise%.0f %.4f px\n", name, noises[k], sqrt(ss / 3));
				printf("bench: laserline.%s.max_px.noise%.0f %.4f px\n", name, noises[k], mx);
			}
		}
	printf("bench: laserline.estimator %s (default)\n", defname);
	for (int i = 0; i < NFRAMES; i++)
		free(frames[i]);
	cl_profile_finish(&prof);
	return 0;
}
