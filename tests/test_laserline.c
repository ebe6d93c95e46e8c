/* Laser-line extraction on synthetic stripes with known centres (clampless/stripe.h), and the
 * `clamplessctl extract` command on files. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/laserline.h"
#include "clampless/stripe.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/wait.h>
#include <unistd.h>

/* A frame, its truth and its profile. */
typedef struct frame {
	uint32_t w, h;
	size_t stride;
	uint8_t *img;
	double *truth;
	cl_profile prof;
	int found;
} frame;

static void frame_render(frame *f, const cl_stripe_spec *s, size_t stride)
{
	f->w = s->width;
	f->h = s->height;
	f->stride = stride;
	f->img = malloc(stride * s->height);
	uint32_t n = s->along_rows ? s->height : s->width;
	f->truth = malloc(sizeof(double) * n);
	assert_non_null(f->img);
	assert_non_null(f->truth);
	memset(f->img, 0xAA, stride * s->height); /* padding must not be read as pixels */
	assert_int_equal(cl_stripe_render(s, f->img, stride, f->truth), 0);
	assert_int_equal(cl_profile_init(&f->prof, n), 0);
}

static int frame_extract(frame *f, const cl_laserline_params *p)
{
	f->found = cl_laserline_extract(p, f->img, f->w, f->h, f->stride, &f->prof);
	return f->found;
}

static void frame_free(frame *f)
{
	free(f->img);
	free(f->truth);
	cl_profile_finish(&f->prof);
}

/* Error statistics over the columns where the truth has a line. Asserts every such column found and no
 * line where the truth has none. */
static void errors(const frame *f, double *rms, double *maxe)
{
	double ss = 0, mx = 0;
	int m = 0;
	for (uint32_t i = 0; i < f->prof.n; i++) {
		const cl_line_point *q = &f->prof.pts[i];
		if (isnan(f->truth[i])) {
			if (q->flags & CL_LINE_FOUND)
				fail_msg("entry %u: a line at %.3f where there is none", i, q->pos);
			assert_true(isnan(q->pos));
			continue;
		}
		if (!(q->flags & CL_LINE_FOUND))
			fail_msg("entry %u: no line found, truth %.3f", i, f->truth[i]);
		double d = q->pos - f->truth[i];
		ss += d * d;
		mx = fabs(d) > mx ? fabs(d) : mx;
		m++;
	}
	*rms = m ? sqrt(ss / m) : 0;
	*maxe = mx;
}

static void accuracy_widths_noise_tilts(void **state)
{
	(void)state;
	const double sigmas[] = { 0.9, 1.5, 2.0, 3.0, 4.25 }; /* FWHM 2.1 .. 10 px */
	const double noises[] = { 0.0, 2.0, 5.0 };
	const double slopes[] = { 0.0, 0.13, -0.4 };
	/* tolerances (px), from the bench's measurements with margin: noise 0 / 2 / 5 counts */
	const double tol_rms[] = { 0.012, 0.035, 0.085 }, tol_max[] = { 0.03, 0.14, 0.35 };
	cl_laserline_params p = cl_laserline_params_default();
	for (int a = 0; a < 5; a++)
		for (int b = 0; b < 3; b++)
			for (int c = 0; c < 3; c++) {
				cl_stripe_spec s = cl_stripe_spec_default(400, 300);
				s.sigma = sigmas[a];
				s.noise_sigma = noises[b];
				s.slope = slopes[c];
				s.v0 = 150.37;
				s.seed = 100 + (uint64_t)(a * 9 + b * 3 + c);
				frame f;
				frame_render(&f, &s, 400);
				assert_int_equal(frame_extract(&f, &p), 400);
				double rms, mx;
				errors(&f, &rms, &mx);
				if (rms > tol_rms[b] || mx > tol_max[b])
					fail_msg("sigma %.2f noise %.0f slope %.2f: rms %.4f (tol %.3f) max %.4f (tol %.3f)",
						 sigmas[a], noises[b], slopes[c], rms, tol_rms[b], mx, tol_max[b]);
				/* the width is the FWHM, 2.3548 sigma */
				double fw = f.prof.pts[200].width;
				if (fabs(fw - 2.3548 * s.sigma) > 0.15 * 2.3548 * s.sigma + 0.3)
					fail_msg("sigma %.2f: width %.2f", s.sigma, fw);
				assert_true(fabs(f.prof.pts[200].peak - 200) < 30 || s.sigma < 1);
				frame_free(&f);
			}
}

static void curved_line_and_ambient_gradient(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(640, 480);
	s.v0 = 300.2;
	s.slope = 0.1;
	s.curvature = -0.0009; /* a bow of ~92 rows over the width */
	s.ambient = 5;
	s.ambient_gu = 0.12; /* 5 .. 82 counts across */
	s.ambient_gv = 0.05; /* and 24 more down */
	s.noise_sigma = 2;
	s.shot_gain = 0.05; /* ~20 electrons a count: shot noise sigma 3.5 at the peak */
	frame f;
	frame_render(&f, &s, 640);
	cl_laserline_params p = cl_laserline_params_default();
	assert_int_equal(frame_extract(&f, &p), 640);
	double rms, mx;
	errors(&f, &rms, &mx);
	if (rms > 0.05 || mx > 0.2)
		fail_msg("curved + ambient: rms %.4f max %.4f", rms, mx);
	frame_free(&f);
}

static void speckle(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(500, 200);
	s.speckle = 0.10;
	s.sigma = 2.5;
	frame f;
	frame_render(&f, &s, 500);
	cl_laserline_params p = cl_laserline_params_default();
	assert_int_equal(frame_extract(&f, &p), 500);
	double rms, mx;
	errors(&f, &rms, &mx);
	if (rms > 0.12 || mx > 0.5)
		fail_msg("speckle 15%%: rms %.4f max %.4f", rms, mx);
	frame_free(&f);
}

static void no_false_lines(void **state)
{
	(void)state;
	cl_laserline_params p = cl_laserline_params_default();
	/* pure noise and ambient: no stripe at all (a gap over every column) */
	struct {
		double ambient, gu, gv, noise, shot;
	} cases[] = {
		{ 0, 0, 0, 0, 0 },        /* black */
		{ 20, 0, 0, 5, 0 },       /* noise sigma 5 */
		{ 40, 0, 0, 6, 0 },       /* noise sigma 6 */
		{ 2, 0.2, 0.1, 3, 0.05 }, /* ambient 2 .. 440 (clipped) with shot noise */
		{ 250, 0, 0, 4, 0 },      /* a bright, partly clipped wall */
		{ 128, -0.05, 0.08, 2, 0 },
	};
	for (size_t k = 0; k < sizeof cases / sizeof cases[0]; k++)
		for (uint64_t seed = 1; seed <= 3; seed++) {
			cl_stripe_spec s = cl_stripe_spec_default(800, 600);
			s.n_gaps = 1;
			s.gaps[0].u0 = 0;
			s.gaps[0].u1 = 800;
			s.ambient = cases[k].ambient;
			s.ambient_gu = cases[k].gu;
			s.ambient_gv = cases[k].gv;
			s.noise_sigma = cases[k].noise;
			s.shot_gain = cases[k].shot;
			s.seed = seed;
			frame f;
			frame_render(&f, &s, 800);
			int n = frame_extract(&f, &p);
			if (n != 0)
				fail_msg("case %zu seed %llu: %d false lines", k, (unsigned long long)seed, n);
			for (uint32_t i = 0; i < 800; i++) {
				assert_true(isnan(f.prof.pts[i].pos));
				assert_int_equal(f.prof.pts[i].flags, 0);
			}
			frame_free(&f);
		}
}

static void gaps_and_dark_columns(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(600, 400);
	s.slope = 0.2;
	s.n_gaps = 3;
	s.gaps[0].u0 = 0, s.gaps[0].u1 = 10;
	s.gaps[1].u0 = 200, s.gaps[1].u1 = 201;
	s.gaps[2].u0 = 400, s.gaps[2].u1 = 480;
	s.noise_sigma = 3;
	frame f;
	frame_render(&f, &s, 600);
	cl_laserline_params p = cl_laserline_params_default();
	assert_int_equal(frame_extract(&f, &p), 600 - 10 - 1 - 80);
	double rms, mx;
	errors(&f, &rms, &mx); /* also: no line in a gap */
	assert_true(rms < 0.05);
	assert_int_equal(cl_profile_count(&f.prof), 509);
	frame_free(&f);
}

static void saturation(void **state)
{
	(void)state;
	const double peaks[] = { 300, 600, 2000 }; /* flat tops of ~1.6, 3, 4.5 sigma */
	for (int k = 0; k < 3; k++) {
		cl_stripe_spec s = cl_stripe_spec_default(300, 200);
		s.peak = peaks[k];
		s.sigma = 2.0;
		s.slope = 0.07;
		s.noise_sigma = 2;
		frame f;
		frame_render(&f, &s, 300);
		cl_laserline_params p = cl_laserline_params_default();
		assert_int_equal(frame_extract(&f, &p), 300);
		double rms, mx;
		errors(&f, &rms, &mx);
		if (rms > 0.05 || mx > 0.2)
			fail_msg("peak %.0f: rms %.4f max %.4f", peaks[k], rms, mx);
		int sat = 0;
		for (uint32_t i = 0; i < 300; i++)
			sat += (f.prof.pts[i].flags & CL_LINE_SATURATED) != 0;
		assert_int_equal(sat, 300);
		frame_free(&f);
	}
}

static void reflections(void **state)
{
	(void)state;
	cl_laserline_params p = cl_laserline_params_default();
	/* a glint brighter than the line, one weaker, and one right beside it, over parts of the frame */
	cl_stripe_spec s = cl_stripe_spec_default(800, 400);
	s.slope = 0.05;
	s.v0 = 180.4;
	s.noise_sigma = 2;
	s.n_reflections = 3;
	s.reflections[0] = (cl_stripe_reflection){ .offset = 70, .peak_ratio = 1.2, .sigma = 3, .u0 = 100, .u1 = 250 };
	s.reflections[1] = (cl_stripe_reflection){ .offset = -45, .peak_ratio = 0.6, .u0 = 400, .u1 = 460 };
	s.reflections[2] = (cl_stripe_reflection){ .offset = 25, .peak_ratio = 0.9, .u0 = 600, .u1 = 700 };
	frame f;
	frame_render(&f, &s, 800);
	assert_int_equal(frame_extract(&f, &p), 800);
	double rms, mx;
	errors(&f, &rms, &mx);
	if (rms > 0.04 || mx > 0.15)
		fail_msg("reflections: rms %.4f max %.4f", rms, mx);
	for (uint32_t i = 0; i < 800; i++) {
		int in = (i >= 100 && i < 250) || (i >= 400 && i < 460) || (i >= 600 && i < 700);
		int multi = (f.prof.pts[i].flags & CL_LINE_MULTI) != 0;
		if (in != multi)
			fail_msg("column %u: MULTI %d, reflection %d", i, multi, in);
		if (multi)
			assert_true(f.prof.pts[i].quality <= 128);
	}
	frame_free(&f);

	/* a weaker reflection over the whole frame: no column is unambiguous, the brightest is taken */
	cl_stripe_spec t = cl_stripe_spec_default(300, 300);
	t.n_reflections = 1;
	t.reflections[0] = (cl_stripe_reflection){ .offset = -60, .peak_ratio = 0.5, .u0 = 0, .u1 = 300 };
	frame g;
	frame_render(&g, &t, 300);
	assert_int_equal(frame_extract(&g, &p), 300);
	errors(&g, &rms, &mx);
	assert_true(mx < 0.1);
	frame_free(&g);

	/* a glint brighter than the line at the very first columns: the right neighbours decide */
	cl_stripe_spec r = cl_stripe_spec_default(300, 300);
	r.n_reflections = 1;
	r.reflections[0] = (cl_stripe_reflection){ .offset = 50, .peak_ratio = 1.25, .u0 = 0, .u1 = 40 };
	frame h;
	frame_render(&h, &r, 300);
	assert_int_equal(frame_extract(&h, &p), 300);
	errors(&h, &rms, &mx);
	assert_true(mx < 0.1);
	frame_free(&h);
}

/* the cell's frame, a glint across the boundary of the two strips of columns (832 for 1200 rows) */
static void reflection_across_strips(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(1600, 1200);
	s.slope = 0.12;
	s.curvature = 3e-5;
	s.n_reflections = 1;
	s.reflections[0] = (cl_stripe_reflection){ .offset = -70, .peak_ratio = 1.3, .u0 = 790, .u1 = 900 };
	frame f;
	frame_render(&f, &s, 1600);
	cl_laserline_params p = cl_laserline_params_default();
	assert_int_equal(frame_extract(&f, &p), 1600);
	double rms, mx;
	errors(&f, &rms, &mx);
	if (mx > 0.15)
		fail_msg("glint across strips: max error %.4f", mx);
	for (uint32_t i = 780; i < 910; i++)
		assert_int_equal((f.prof.pts[i].flags & CL_LINE_MULTI) != 0, i >= 790 && i < 900);
	frame_free(&f);
}

static void first_and_last_rows(void **state)
{
	(void)state;
	cl_laserline_params p = cl_laserline_params_default();
	/* the centre on row 0.4 and on row h - 1.3: half the stripe cut off */
	const double centres[] = { 0.4, 1.5, 118.7, 119.0 - 0.2 };
	for (int k = 0; k < 4; k++) {
		cl_stripe_spec s = cl_stripe_spec_default(200, 120);
		s.v0 = centres[k];
		s.sigma = 1.5;
		s.noise_sigma = 1;
		frame f;
		frame_render(&f, &s, 200);
		assert_int_equal(frame_extract(&f, &p), 200);
		double rms, mx;
		errors(&f, &rms, &mx);
		if (rms > 0.1 || mx > 0.3)
			fail_msg("centre %.2f: rms %.4f max %.4f", centres[k], rms, mx);
		int border = 0;
		for (uint32_t i = 0; i < 200; i++)
			border += (f.prof.pts[i].flags & CL_LINE_BORDER) != 0;
		assert_int_equal(border, 200);
		frame_free(&f);
	}
	/* a stripe a few rows in is no border case */
	cl_stripe_spec s = cl_stripe_spec_default(200, 120);
	s.v0 = 8.0;
	frame f;
	frame_render(&f, &s, 200);
	assert_int_equal(frame_extract(&f, &p), 200);
	for (uint32_t i = 0; i < 200; i++)
		assert_false(f.prof.pts[i].flags & CL_LINE_BORDER);
	frame_free(&f);
}

static void odd_sizes_and_strides(void **state)
{
	(void)state;
	cl_laserline_params p = cl_laserline_params_default();
	struct {
		uint32_t w, h;
		size_t stride;
	} sz[] = { { 37, 23, 41 }, { 1, 50, 1 }, { 3, 40, 64 }, { 2500, 60, 2503 }, { 129, 9, 130 }, { 64, 4096, 64 } };
	for (size_t k = 0; k < sizeof sz / sizeof sz[0]; k++) {
		cl_stripe_spec s = cl_stripe_spec_default(sz[k].w, sz[k].h);
		s.v0 = sz[k].h / 2.0 + 0.25;
		s.slope = sz[k].w > 1 ? 2.0 / sz[k].w : 0;
		s.sigma = 1.5;
		frame f;
		frame_render(&f, &s, sz[k].stride);
		int n = frame_extract(&f, &p);
		if (n != (int)sz[k].w)
			fail_msg("%ux%u stride %zu: %d of %u", sz[k].w, sz[k].h, sz[k].stride, n, sz[k].w);
		double rms, mx;
		errors(&f, &rms, &mx);
		if (mx > 0.1)
			fail_msg("%ux%u: max error %.4f", sz[k].w, sz[k].h, mx);
		frame_free(&f);
	}
}

static void along_rows(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(300, 500);
	s.along_rows = 1;
	s.v0 = 140.6;
	s.slope = -0.1;
	s.noise_sigma = 2;
	s.n_reflections = 1;
	s.reflections[0] = (cl_stripe_reflection){ .offset = 40, .peak_ratio = 1.3, .u0 = 200, .u1 = 260 };
	frame f;
	frame_render(&f, &s, 301);
	cl_laserline_params p = cl_laserline_params_default();
	p.along_rows = 1;
	assert_int_equal(frame_extract(&f, &p), 500);
	assert_int_equal(f.prof.n, 500);
	assert_int_equal(f.prof.along_rows, 1);
	double rms, mx;
	errors(&f, &rms, &mx);
	if (rms > 0.035 || mx > 0.15)
		fail_msg("rows: rms %.4f max %.4f", rms, mx);
	assert_true(f.prof.pts[230].flags & CL_LINE_MULTI);
	frame_free(&f);
}

static void every_estimator(void **state)
{
	(void)state;
	cl_stripe_spec s = cl_stripe_spec_default(300, 200);
	s.sigma = 2.0;
	s.slope = 0.031;
	s.noise_sigma = 1;
	frame f;
	frame_render(&f, &s, 300);
	for (int e = 0; e < CL_LASERLINE_N_ESTIMATORS; e++) {
		cl_laserline_params p = cl_laserline_params_default();
		p.estimator = e;
		assert_int_equal(frame_extract(&f, &p), 300);
		double rms, mx;
		errors(&f, &rms, &mx);
		if (rms > 0.05)
			fail_msg("%s: rms %.4f", cl_laserline_estimator_name(e), rms);
	}
	assert_string_equal(cl_laserline_estimator_name(CL_LASERLINE_GAUSSFIT), "gaussfit");
	assert_string_equal(cl_laserline_estimator_name(99), "?");
	frame_free(&f);
}

static void bad_arguments(void **state)
{
	(void)state;
	cl_laserline_params p = cl_laserline_params_default();
	uint8_t img[64 * 10] = { 0 };
	cl_profile prof;
	assert_int_equal(cl_profile_init(&prof, 64), 0);
	assert_int_equal(cl_laserline_extract(NULL, img, 64, 10, 64, &prof), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "params"));
	assert_int_equal(cl_laserline_extract(&p, NULL, 64, 10, 64, &prof), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "image"));
	assert_int_equal(cl_laserline_extract(&p, img, 64, 10, 64, NULL), -CL_EINVAL);
	assert_int_equal(cl_laserline_extract(&p, img, 0, 10, 64, &prof), -CL_EINVAL);
	assert_int_equal(cl_laserline_extract(&p, img, 64, 0, 64, &prof), -CL_EINVAL);
	assert_int_equal(cl_laserline_extract(&p, img, 64, 10, 63, &prof), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "stride 63 < width 64"));
	assert_int_equal(cl_laserline_extract(&p, img, 65, 9, 65, &prof), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "holds 64 entries"));
	p.along_rows = 1;
	assert_int_equal(cl_laserline_extract(&p, img, 10, 64, 10, &prof), 0); /* 64 rows fit */
	assert_int_equal(cl_laserline_extract(&p, img, 10, 65, 10, &prof), -CL_ERANGE);
	p = cl_laserline_params_default();
	p.estimator = 42;
	assert_int_equal(cl_laserline_extract(&p, img, 64, 10, 64, &prof), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "estimator"));
	p = cl_laserline_params_default();
	p.min_contrast = 0;
	assert_int_equal(cl_laserline_params_check(&p), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "min_contrast"));
	p = cl_laserline_params_default();
	p.max_width = 100; /* more than the window holds */
	assert_int_equal(cl_laserline_params_check(&p), -CL_EINVAL);
	p = cl_laserline_params_default();
	p.max_half_width = 1000;
	assert_int_equal(cl_laserline_params_check(&p), -CL_EINVAL);
	assert_int_equal(cl_laserline_params_check(NULL), -CL_EINVAL);
	cl_profile_finish(&prof);
	assert_null(prof.pts);
	cl_profile_finish(&prof); /* twice is fine */
	cl_profile_finish(NULL);
	assert_int_equal(cl_profile_init(&prof, 0), -CL_EINVAL);
	assert_int_equal(cl_profile_init(NULL, 5), -CL_EINVAL);
	assert_int_equal(cl_profile_count(NULL), 0);
	cl_profile zero = { 0 };
	p = cl_laserline_params_default();
	assert_int_equal(cl_laserline_extract(&p, img, 64, 10, 64, &zero), -CL_ERANGE);
}

static void params_from_config(void **state)
{
	(void)state;
	cl_config *c;
	assert_int_equal(cl_config_parse("laserline = {\n  estimator = \"cog\";\n  min_contrast = 30.0;\n"
					 "  max_half_width = 20;\n  along_rows = true;\n};\n",
					 "cell.conf", &c),
			 0);
	cl_laserline_params p;
	assert_int_equal(cl_laserline_params_from_config(c, "laserline", &p), 0);
	assert_int_equal(p.estimator, CL_LASERLINE_COG);
	assert_true(p.min_contrast == 30.0);
	assert_int_equal(p.max_half_width, 20);
	assert_int_equal(p.along_rows, 1);
	assert_true(p.threshold_frac == cl_laserline_params_default().threshold_frac);
	cl_config_destroy(c);

	/* absent group: the defaults */
	assert_int_equal(cl_config_parse("camera = { };\n", "cell.conf", &c), 0);
	assert_int_equal(cl_laserline_params_from_config(c, "laserline", &p), 0);
	assert_int_equal(p.estimator, CL_LASERLINE_GAUSSFIT);
	cl_config_destroy(c);

	assert_int_equal(cl_config_parse("laserline = {\n  min_contrst = 30.0;\n};\n", "cell.conf", &c), 0);
	assert_int_equal(cl_laserline_params_from_config(c, "laserline", &p), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "cell.conf:2: laserline.min_contrst: unknown key"));
	cl_config_destroy(c);

	assert_int_equal(cl_config_parse("laserline = {\n\n  estimator = \"steger\";\n};\n", "cell.conf", &c), 0);
	assert_true(cl_laserline_params_from_config(c, "laserline", &p) < 0);
	assert_non_null(strstr(cl_err_msg(), "cell.conf:3: laserline.estimator"));
	cl_config_destroy(c);

	assert_int_equal(cl_config_parse("laserline = { min_width = 9.0; max_width = 5.0; };\n", "cell.conf", &c),
			 0);
	assert_int_equal(cl_laserline_params_from_config(c, "laserline", &p), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "max_width"));
	cl_config_destroy(c);

	assert_int_equal(cl_config_parse("laserline = { saturation = 300; };\n", "cell.conf", &c), 0);
	assert_true(cl_laserline_params_from_config(c, "laserline", &p) < 0);
	assert_non_null(strstr(cl_err_msg(), "laserline.saturation"));
	cl_config_destroy(c);
	assert_int_equal(cl_laserline_params_from_config(NULL, "laserline", &p), -CL_EINVAL);
}

/* --- clamplessctl extract ------------------------------------------------------------------------------- */

static char tmpdir[64];

static int setup_dir(void **state)
{
	(void)state;
	strcpy(tmpdir, "/tmp/test_laserline.XXXXXX");
	return mkdtemp(tmpdir) ? 0 : -1;
}

static int teardown_dir(void **state)
{
	(void)state;
	char cmd[128];
	snprintf(cmd, sizeof cmd, "rm -rf '%s'", tmpdir);
	return system(cmd) == 0 ? 0 : -1;
}

/* Run clamplessctl with args; stdout and stderr captured into files; returns the exit status. */
static int run_ctl(const char *args, char *out, size_t out_size, char *err, size_t err_size)
{
	const char *build = getenv("CL_BUILD") ? getenv("CL_BUILD") : "build";
	char cmd[1024], po[128], pe[128];
	snprintf(po, sizeof po, "%s/stdout", tmpdir);
	snprintf(pe, sizeof pe, "%s/stderr", tmpdir);
	snprintf(cmd, sizeof cmd, "%s/clamplessctl %s >'%s' 2>'%s'", build, args, po, pe);
	int st = system(cmd);
	const char *paths[2] = { po, pe };
	char *bufs[2] = { out, err };
	size_t sizes[2] = { out_size, err_size };
	for (int k = 0; k < 2; k++) {
		FILE *f = fopen(paths[k], "r");
		assert_non_null(f);
		size_t n = fread(bufs[k], 1, sizes[k] - 1, f);
		bufs[k][n] = 0;
		fclose(f);
	}
	return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
}

static int count_lines(const char *s)
{
	int n = 0;
	for (; *s; s++)
		n += *s == '\n';
	return n;
}

static void extract_command(void **state)
{
	(void)state;
	static char out[1 << 20], err[4096];
	cl_stripe_spec s = cl_stripe_spec_default(120, 80);
	s.v0 = 33.25;
	s.n_gaps = 1;
	s.gaps[0].u0 = 50, s.gaps[0].u1 = 60;
	uint8_t *img = malloc(120 * 80);
	double truth[120];
	assert_int_equal(cl_stripe_render(&s, img, 120, truth), 0);
	char path[128], args[512];
	snprintf(path, sizeof path, "%s/stripe.pgm", tmpdir);
	assert_int_equal(cl_stripe_write_pgm(path, img, 120, 80, 120), 0);

	snprintf(args, sizeof args, "extract '%s'", path);
	assert_int_equal(run_ctl(args, out, sizeof out, err, sizeof err), 0);
	assert_int_equal(strncmp(out, "column,row,peak,width,quality\n", 30), 0);
	assert_int_equal(count_lines(out), 121);
	/* every line: column, then row (empty in the gap) */
	const char *l = strchr(out, '\n') + 1;
	for (int u = 0; u < 120; u++) {
		int col;
		char rest[128];
		assert_int_equal(sscanf(l, "%d,%127[^\n]", &col, rest), 2);
		assert_int_equal(col, u);
		if (u >= 50 && u < 60) {
			assert_int_equal(strncmp(rest, ",,,0", 4), 0);
		} else {
			double row, peak, width;
			int q;
			assert_int_equal(sscanf(rest, "%lf,%lf,%lf,%d", &row, &peak, &width, &q), 4);
			assert_true(fabs(row - truth[u]) < 0.1);
			assert_true(peak > 150 && width > 3 && width < 6 && q > 100);
		}
		l = strchr(l, '\n') + 1;
	}

	/* --out FILE */
	char csv[128];
	snprintf(csv, sizeof csv, "%s/line.csv", tmpdir);
	snprintf(args, sizeof args, "extract '%s' --out '%s'", path, csv);
	assert_int_equal(run_ctl(args, out, sizeof out, err, sizeof err), 0);
	assert_string_equal(out, "");
	FILE *f = fopen(csv, "r");
	assert_non_null(f);
	char line[256];
	assert_non_null(fgets(line, sizeof line, f));
	assert_string_equal(line, "column,row,peak,width,quality\n");
	fclose(f);

	/* --help */
	assert_int_equal(run_ctl("extract --help", out, sizeof out, err, sizeof err), 0);
	assert_non_null(strstr(out, "usage: clamplessctl extract IMAGE"));

	/* errors: one line on stderr, non-zero exit */
	struct {
		const char *name, *content;
		size_t len;
		const char *expect;
	} bad[] = {
		{ "missing.pgm", NULL, 0, "No such file" },
		{ "truncated.pgm", "P5\n120 80\n255\n\x01\x02\x03", 17, "truncated PGM" },
		{ "text.png", "this is not an image\n", 21, "not a PGM or PNG" },
		{ "deep.pgm", "P5\n2 2\n65535\n\x00\x01\x00\x02\x00\x03\x00\x04", 21, "16-bit" },
		{ "colour.ppm", "P6\n1 1\n255\n\x10\x20\x30", 14, "colour image" },
		{ "empty.png", "", 0, "empty file" },
	};
	for (size_t k = 0; k < sizeof bad / sizeof bad[0]; k++) {
		char p2[160];
		snprintf(p2, sizeof p2, "%s/%s", tmpdir, bad[k].name);
		if (bad[k].content) {
			FILE *g = fopen(p2, "wb");
			assert_non_null(g);
			assert_int_equal(fwrite(bad[k].content, 1, bad[k].len, g), bad[k].len);
			fclose(g);
		}
		snprintf(args, sizeof args, "extract '%s'", p2);
		int rc = run_ctl(args, out, sizeof out, err, sizeof err);
		if (rc == 0 || !strstr(err, bad[k].expect) || count_lines(err) != 1 || !strstr(err, bad[k].name))
			fail_msg("%s: exit %d, stderr '%s'", bad[k].name, rc, err);
	}
	assert_int_equal(run_ctl("extract", out, sizeof out, err, sizeof err), 2);
	assert_int_equal(run_ctl("extract a.pgm --bogus", out, sizeof out, err, sizeof err), 2);
	free(img);
}

/* clamplessctl stripe renders what extract then finds, with the truth beside it */
static void stripe_command(void **state)
{
	(void)state;
	static char out[1 << 16], err[4096];
	char args[768];
	snprintf(args, sizeof args,
		 "stripe '%s/s.png' --width 200 --height 100 --v0 40.3 --slope 0.05 --gap 10:20 "
		 "--reflection 30:1.3:50:80 --truth '%s/t.csv'",
		 tmpdir, tmpdir);
	assert_int_equal(run_ctl(args, out, sizeof out, err, sizeof err), 0);
	snprintf(args, sizeof args, "extract '%s/s.png' --out '%s/l.csv'", tmpdir, tmpdir);
	assert_int_equal(run_ctl(args, out, sizeof out, err, sizeof err), 0);
	char pt[160], pl[160];
	snprintf(pt, sizeof pt, "%s/t.csv", tmpdir);
	snprintf(pl, sizeof pl, "%s/l.csv", tmpdir);
	FILE *ft = fopen(pt, "r"), *fl = fopen(pl, "r");
	assert_non_null(ft);
	assert_non_null(fl);
	char a[256], b[256];
	assert_non_null(fgets(a, sizeof a, ft));
	assert_string_equal(a, "column,row\n");
	assert_non_null(fgets(b, sizeof b, fl));
	int n = 0;
	while (fgets(a, sizeof a, ft) && fgets(b, sizeof b, fl)) {
		int ca, cb;
		char ra[64] = "", rb[64] = "";
		assert_true(sscanf(a, "%d,%63[^,\n]", &ca, ra) >= 1);
		assert_true(sscanf(b, "%d,%63[^,\n]", &cb, rb) >= 1);
		assert_int_equal(ca, n);
		assert_int_equal(cb, n);
		if (n >= 10 && n < 20) {
			assert_string_equal(ra, "");
			assert_int_equal(strncmp(b + strcspn(b, ","), ",,", 2), 0); /* no line */
		} else {
			assert_true(fabs(atof(ra) - atof(rb)) < 0.1); /* also under the brighter glint */
		}
		n++;
	}
	assert_int_equal(n, 200);
	fclose(ft);
	fclose(fl);
	assert_int_equal(run_ctl("stripe --help", out, sizeof out, err, sizeof err), 0);
	assert_non_null(strstr(out, "usage: clamplessctl stripe"));
	assert_int_equal(run_ctl("stripe x.pgm --sigma fat", out, sizeof out, err, sizeof err), 2);
	assert_non_null(strstr(err, "--sigma: 'fat' is not a number"));
	assert_int_equal(run_ctl("stripe x.pgm --gap 9:3", out, sizeof out, err, sizeof err), 2);
	snprintf(args, sizeof args, "stripe '%s/x.bmp'", tmpdir);
	assert_int_equal(run_ctl(args, out, sizeof out, err, sizeof err), 1);
	assert_non_null(strstr(err, ".pgm or .png"));
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(accuracy_widths_noise_tilts),
		cmocka_unit_test(curved_line_and_ambient_gradient),
		cmocka_unit_test(speckle),
		cmocka_unit_test(no_false_lines),
		cmocka_unit_test(gaps_and_dark_columns),
		cmocka_unit_test(saturation),
		cmocka_unit_test(reflections),
		cmocka_unit_test(reflection_across_strips),
		cmocka_unit_test(first_and_last_rows),
		cmocka_unit_test(odd_sizes_and_strides),
		cmocka_unit_test(along_rows),
		cmocka_unit_test(every_estimator),
		cmocka_unit_test(bad_arguments),
		cmocka_unit_test(params_from_config),
		cmocka_unit_test_setup_teardown(extract_command, setup_dir, teardown_dir),
		cmocka_unit_test_setup_teardown(stripe_command, setup_dir, teardown_dir),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
