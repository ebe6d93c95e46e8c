/* clamplessctl stripe: render a synthetic laser-stripe frame with a known centre per column (the demo's and
 * the tests' input; clampless/stripe.h), and write the truth as CSV. */
#include "commands.h"

#include "clampless/error.h"
#include "clampless/image.h"
#include "clampless/stripe.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f,
		"usage: clamplessctl stripe OUT.pgm|OUT.png [options]\n"
		"  renders a laser stripe with a known sub-pixel centre per column (pixel-integrated Gaussian)\n"
		"  --width N --height N       frame size (1600 x 1200)\n"
		"  --v0 ROW --slope S --curvature C\n"
		"                             centre(u) = v0 + S (u - w/2) + C (u - w/2)^2 (v0 = h/2 + 0.3)\n"
		"  --sigma PX --peak COUNTS   cross-section (2.0, 200; a peak above 255 - ambient clips)\n"
		"  --ambient A --ambient-gu G --ambient-gv G   ambient A + G u + G v (10, 0, 0)\n"
		"  --noise SIGMA --shot GAIN --speckle FRAC    sensor and laser noise (2, 0, 0)\n"
		"  --gap U0:U1                columns [U0, U1) without the line (repeatable)\n"
		"  --reflection OFF:RATIO:U0:U1  a secondary peak OFF rows from the line (repeatable)\n"
		"  --rows                     the line crosses every row instead (a camera turned 90 deg)\n"
		"  --seed N                   noise seed (1)\n"
		"  --truth FILE               write column,row truth as CSV (row empty where there is no line)\n");
}

static int number(const char *opt, const char *s, double *out)
{
	char *end;
	errno = 0;
	double v = strtod(s, &end);
	if (errno || end == s || *end || !isfinite(v)) {
		fprintf(stderr, "clamplessctl stripe: %s: '%s' is not a number\n", opt, s);
		return -1;
	}
	*out = v;
	return 0;
}

int cmd_stripe(int argc, char **argv)
{
	const char *out = NULL, *truth_path = NULL;
	cl_stripe_spec s = cl_stripe_spec_default(1600, 1200);
	int v0_set = 0;
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
			usage(stdout);
			return 0;
		}
		if (!strcmp(a, "--rows")) {
			s.along_rows = 1;
			continue;
		}
		if (a[0] != '-') {
			if (out) {
				fprintf(stderr, "clamplessctl stripe: one output only ('%s' is extra)\n", a);
				return 2;
			}
			out = a;
			continue;
		}
		if (i + 1 >= argc) {
			fprintf(stderr, "clamplessctl stripe: %s needs a value\n", a);
			return 2;
		}
		const char *v = argv[++i];
		double x;
		if (!strcmp(a, "--truth")) {
			truth_path = v;
		} else if (!strcmp(a, "--gap")) {
			unsigned u0, u1;
			if (sscanf(v, "%u:%u", &u0, &u1) != 2 || u1 <= u0 || s.n_gaps >= CL_STRIPE_MAX_PARTS) {
				fprintf(stderr, "clamplessctl stripe: --gap '%s': expected U0:U1 with U0 < U1, at most %d\n",
					v, CL_STRIPE_MAX_PARTS);
				return 2;
			}
			s.gaps[s.n_gaps].u0 = u0;
			s.gaps[s.n_gaps++].u1 = u1;
		} else if (!strcmp(a, "--reflection")) {
			cl_stripe_reflection r = { 0 };
			if (sscanf(v, "%lf:%lf:%u:%u", &r.offset, &r.peak_ratio, &r.u0, &r.u1) != 4 || r.u1 <= r.u0 ||
			    !(r.peak_ratio > 0) || s.n_reflections >= CL_STRIPE_MAX_PARTS) {
				fprintf(stderr, "clamplessctl stripe: --reflection '%s': expected OFFSET:RATIO:U0:U1\n", v);
				return 2;
			}
			s.reflections[s.n_reflections++] = r;
		} else {
			static const char *const names[] = { "--width", "--height", "--v0",	"--slope",
							      "--curvature", "--sigma", "--peak", "--ambient",
							      "--ambient-gu", "--ambient-gv", "--noise", "--shot",
							      "--speckle",   "--seed",  NULL };
			int k = 0;
			while (names[k] && strcmp(names[k], a))
				k++;
			if (!names[k]) {
				fprintf(stderr, "clamplessctl stripe: unknown option '%s'\n", a);
				usage(stderr);
				return 2;
			}
			if (number(a, v, &x) < 0)
				return 2;
			if ((k <= 1 && !(x >= 1 && x <= 65535 && x == floor(x))) || (k == 13 && !(x >= 0)) ||
			    (k == 5 && !(x > 0))) {
				fprintf(stderr, "clamplessctl stripe: %s %s: out of range\n", a, v);
				return 2;
			}
			double *fields[] = { NULL, NULL, &s.v0, &s.slope, &s.curvature, &s.sigma, &s.peak, &s.ambient,
					     &s.ambient_gu, &s.ambient_gv, &s.noise_sigma, &s.shot_gain, &s.speckle,
					     NULL };
			if (k == 0)
				s.width = (uint32_t)x;
			else if (k == 1)
				s.height = (uint32_t)x;
			else if (k == 13)
				s.seed = (uint64_t)x;
			else
				*fields[k] = x;
			v0_set |= k == 2;
		}
	}
	if (!out) {
		usage(stderr);
		return 2;
	}
	if (!v0_set)
		s.v0 = (s.along_rows ? s.width : s.height) / 2.0 + 0.3;
	cl_image img;
	uint32_t n = s.along_rows ? s.height : s.width;
	double *truth = malloc(sizeof(double) * n);
	if (!truth || cl_image_init(&img, s.width, s.height) < 0) {
		fprintf(stderr, "clamplessctl stripe: out of memory\n");
		free(truth);
		return 1;
	}
	int rc = cl_stripe_render(&s, img.data, img.stride, truth);
	if (rc == 0)
		rc = cl_image_save(out, &img);
	if (rc < 0) {
		fprintf(stderr, "clamplessctl stripe: %s\n", cl_err_msg());
	} else if (truth_path) {
		FILE *f = fopen(truth_path, "w");
		if (!f) {
			fprintf(stderr, "clamplessctl stripe: %s: %s\n", truth_path, strerror(errno));
			rc = -1;
		} else {
			fprintf(f, "%s,%s\n", s.along_rows ? "row" : "column", s.along_rows ? "col" : "row");
			for (uint32_t i = 0; i < n; i++)
				if (isnan(truth[i]))
					fprintf(f, "%u,\n", i);
				else
					fprintf(f, "%u,%.6f\n", i, truth[i]);
			if (fclose(f) != 0) {
				fprintf(stderr, "clamplessctl stripe: %s: write failed\n", truth_path);
				rc = -1;
			}
		}
	}
	free(truth);
	cl_image_finish(&img);
	return rc < 0 ? 1 : 0;
}
