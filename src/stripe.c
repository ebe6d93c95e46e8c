/* Synthetic laser stripes (clampless/stripe.h). */
#include "clampless/stripe.h"

#include "clampless/error.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

double cl_rng_normal(cl_rng *rng)
{
	return cl_rng_gauss(rng);
}

void cl_stripe_add_gaussian(float *line, ptrdiff_t step, uint32_t n, double centre, double sigma, double peak)
{
	if (!line || n == 0 || !(sigma > 0) || !isfinite(centre) || !isfinite(peak))
		return;
	double reach = 5 * sigma + 1;
	double lo = ceil(centre - reach), hi = floor(centre + reach);
	if (lo < 0)
		lo = 0;
	if (hi > n - 1)
		hi = n - 1;
	/* mean of the Gaussian over [i - 0.5, i + 0.5]: a s sqrt(pi/2) (erf(b) - erf(a)) */
	const double k = 1.0 / (sigma * M_SQRT2), scale = peak * sigma * sqrt(M_PI / 2);
	double ea = erf((lo - 0.5 - centre) * k);
	for (double i = lo; i <= hi; i++) {
		double eb = erf((i + 0.5 - centre) * k);
		line[(ptrdiff_t)i * step] += (float)(scale * (eb - ea));
		ea = eb;
	}
}

void cl_stripe_add_ambient(float *img, uint32_t width, uint32_t height, size_t stride, double level, double gu,
			   double gv)
{
	if (!img)
		return;
	for (uint32_t v = 0; v < height; v++)
		for (uint32_t u = 0; u < width; u++)
			img[v * stride + u] += (float)(level + gu * u + gv * v);
}

static double noisy(double x, double sigma, double shot_gain, cl_rng *rng)
{
	double var = sigma * sigma + (shot_gain > 0 && x > 0 ? shot_gain * x : 0);
	return var > 0 ? x + sqrt(var) * cl_rng_normal(rng) : x;
}

void cl_stripe_add_noise(float *img, uint32_t width, uint32_t height, size_t stride, double sigma,
			 double shot_gain, cl_rng *rng)
{
	if (!img || !rng)
		return;
	for (uint32_t v = 0; v < height; v++)
		for (uint32_t u = 0; u < width; u++)
			img[v * stride + u] = (float)noisy(img[v * stride + u], sigma, shot_gain, rng);
}

static uint8_t clip8(double x)
{
	x = floor(x + 0.5);
	return x <= 0 ? 0 : x >= 255 ? 255 : (uint8_t)x;
}

void cl_stripe_add_ambient_u8(uint8_t *img, uint32_t width, uint32_t height, size_t stride, double level,
			      double gu, double gv)
{
	if (!img)
		return;
	for (uint32_t v = 0; v < height; v++)
		for (uint32_t u = 0; u < width; u++)
			img[v * stride + u] = clip8(img[v * stride + u] + level + gu * u + gv * v);
}

void cl_stripe_add_noise_u8(uint8_t *img, uint32_t width, uint32_t height, size_t stride, double sigma,
			    double shot_gain, cl_rng *rng)
{
	if (!img || !rng)
		return;
	for (uint32_t v = 0; v < height; v++)
		for (uint32_t u = 0; u < width; u++)
			img[v * stride + u] = clip8(noisy(img[v * stride + u], sigma, shot_gain, rng));
}

void cl_stripe_to_u8(const float *src, uint32_t width, uint32_t height, size_t src_stride, uint8_t *dst,
		     size_t dst_stride)
{
	if (!src || !dst)
		return;
	for (uint32_t v = 0; v < height; v++)
		for (uint32_t u = 0; u < width; u++)
			dst[v * dst_stride + u] = clip8(src[v * src_stride + u]);
}

cl_stripe_spec cl_stripe_spec_default(uint32_t width, uint32_t height)
{
	cl_stripe_spec s;
	memset(&s, 0, sizeof s);
	s.width = width;
	s.height = height;
	s.v0 = height / 2.0 + 0.3;
	s.sigma = 2.0;
	s.peak = 200;
	s.ambient = 10;
	s.noise_sigma = 2.0;
	s.seed = 1;
	return s;
}

static double nominal_centre(const cl_stripe_spec *spec, uint32_t i)
{
	uint32_t n = spec->along_rows ? spec->height : spec->width;
	if (spec->centres)
		return spec->centres[i];
	double x = i - n / 2.0;
	return spec->v0 + spec->slope * x + spec->curvature * x * x;
}

double cl_stripe_centre(const cl_stripe_spec *spec, uint32_t i)
{
	if (!spec || i >= (spec->along_rows ? spec->height : spec->width))
		return NAN;
	for (uint32_t g = 0; g < spec->n_gaps && g < CL_STRIPE_MAX_PARTS; g++)
		if (i >= spec->gaps[g].u0 && i < spec->gaps[g].u1)
			return NAN;
	return nominal_centre(spec, i);
}

int cl_stripe_render(const cl_stripe_spec *spec, uint8_t *img, size_t stride, double *truth)
{
	if (!spec || !img)
		return cl_errorf(-CL_EINVAL, "stripe: NULL %s", !spec ? "spec" : "image");
	if (spec->width == 0 || spec->height == 0)
		return cl_errorf(-CL_EINVAL, "stripe: empty image %ux%u", spec->width, spec->height);
	if (stride < spec->width)
		return cl_errorf(-CL_EINVAL, "stripe: stride %zu < width %u", stride, spec->width);
	if (!(spec->sigma > 0))
		return cl_errorf(-CL_EINVAL, "stripe: sigma %g must be > 0", spec->sigma);
	if (spec->n_gaps > CL_STRIPE_MAX_PARTS || spec->n_reflections > CL_STRIPE_MAX_PARTS)
		return cl_errorf(-CL_EINVAL, "stripe: %u gaps / %u reflections, at most %d each", spec->n_gaps,
				 spec->n_reflections, CL_STRIPE_MAX_PARTS);
	const uint32_t n = spec->along_rows ? spec->height : spec->width; /* lines across the stripe */
	const uint32_t len = spec->along_rows ? spec->width : spec->height;
	float *amb = malloc(sizeof(float) * len), *las = malloc(sizeof(float) * len);
	if (!amb || !las) {
		free(amb);
		free(las);
		return cl_errorf(-ENOMEM, "stripe: out of memory");
	}
	cl_rng rng;
	cl_rng_seed(&rng, spec->seed);
	for (uint32_t i = 0; i < n; i++) {
		double c = cl_stripe_centre(spec, i);
		if (truth)
			truth[i] = c;
		for (uint32_t k = 0; k < len; k++) {
			uint32_t u = spec->along_rows ? k : i, v = spec->along_rows ? i : k;
			amb[k] = (float)(spec->ambient + spec->ambient_gu * u + spec->ambient_gv * v);
			las[k] = 0;
		}
		double a = spec->peak;
		if (!isnan(c))
			cl_stripe_add_gaussian(las, 1, len, c, spec->sigma, a);
		double base = nominal_centre(spec, i); /* reflections stay where a gap hides the line */
		for (uint32_t r = 0; r < spec->n_reflections; r++) {
			const cl_stripe_reflection *R = &spec->reflections[r];
			if (i < R->u0 || i >= R->u1 || isnan(base))
				continue;
			cl_stripe_add_gaussian(las, 1, len, base + R->offset, R->sigma > 0 ? R->sigma : spec->sigma,
					       a * R->peak_ratio);
		}
		for (uint32_t k = 0; k < len; k++) {
			double s = las[k];
			if (spec->speckle > 0 && s > 0) {
				s *= 1 + spec->speckle * cl_rng_normal(&rng);
				if (s < 0)
					s = 0;
			}
			double x = noisy(amb[k] + s, spec->noise_sigma, spec->shot_gain, &rng);
			size_t at = spec->along_rows ? (size_t)i * stride + k : (size_t)k * stride + i;
			img[at] = clip8(x);
		}
	}
	free(amb);
	free(las);
	return 0;
}

int cl_stripe_write_pgm(const char *path, const uint8_t *img, uint32_t width, uint32_t height, size_t stride)
{
	if (!path || !img || width == 0 || height == 0 || stride < width)
		return cl_errorf(-CL_EINVAL, "stripe: write_pgm: bad arguments");
	FILE *f = fopen(path, "wb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	int rc = 0;
	if (fprintf(f, "P5\n%u %u\n255\n", width, height) < 0)
		rc = -EIO;
	for (uint32_t v = 0; v < height && !rc; v++)
		if (fwrite(img + v * stride, 1, width, f) != width)
			rc = -EIO;
	if (fclose(f) != 0 && !rc)
		rc = -errno;
	if (rc)
		return cl_errorf(rc, "%s: write failed: %s", path, strerror(-rc));
	return 0;
}
