/* Synthetic laser stripes with a known sub-pixel centre: for the tests, the benchmark and the cell simulator's
 * renderer.
 *
 * Pixel convention as laserline.h: the centre of pixel (u, v) is at (u, v). A stripe of centre c, sigma s
 * and peak a is the continuous profile a * exp(-(x - c)^2 / (2 s^2)) across the line, and a pixel gets its
 * mean over the pixel's extent [i - 0.5, i + 0.5] (a sensor integrates over its pixel), so the rendered
 * stripe's true centre is exactly c and its FWHM 2.3548 s (less a hair for the integration when s < 1).
 *
 * Deterministic: the same spec and seed give the same bytes on every machine (cl_rng, xoshiro256**). */
#ifndef CLAMPLESS_STRIPE_H
#define CLAMPLESS_STRIPE_H

#include "clampless/sample.h"

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The random generator is sample.h's cl_rng (xoshiro256**, seeded through splitmix64): one generator for
 * the whole project. cl_rng_normal() is the name the renderers use for its standard normal (cl_rng_gauss). */
double cl_rng_normal(cl_rng *rng); /* mean 0, sigma 1 */

/* --- primitives (what the cell simulator's renderer reuses) --------------------------------------------- */

/* Add a pixel-integrated Gaussian of centre `centre`, sigma `sigma` (px, > 0) and peak `peak` (counts) to
 * the n samples line[0], line[step], ... (a column of a row-major float image: line = img + u, step =
 * stride; a row: step = 1). Only samples within centre +- (5 sigma + 1) are touched. */
void cl_stripe_add_gaussian(float *line, ptrdiff_t step, uint32_t n, double centre, double sigma, double peak);

/* Add ambient light level + gu * u + gv * v (counts) to a float image (stride in floats). */
void cl_stripe_add_ambient(float *img, uint32_t width, uint32_t height, size_t stride, double level, double gu,
			   double gv);

/* Add sensor noise to a float image: Gaussian read noise of `sigma` counts plus shot noise of variance
 * `shot_gain` * signal (signal = the pixel's value, counts; 0 turns it off). */
void cl_stripe_add_noise(float *img, uint32_t width, uint32_t height, size_t stride, double sigma,
			 double shot_gain, cl_rng *rng);

/* The same two on an 8-bit image (stride in bytes), rounding and clipping at 0 and 255. */
void cl_stripe_add_ambient_u8(uint8_t *img, uint32_t width, uint32_t height, size_t stride, double level,
			      double gu, double gv);
void cl_stripe_add_noise_u8(uint8_t *img, uint32_t width, uint32_t height, size_t stride, double sigma,
			    double shot_gain, cl_rng *rng);

/* Float image to 8 bits: round to nearest, clip to [0, 255] (255 is the sensor's saturation). */
void cl_stripe_to_u8(const float *src, uint32_t width, uint32_t height, size_t src_stride, uint8_t *dst,
		     size_t dst_stride);

/* --- a whole frame ----------------------------------------------------------------------------------------- */

#define CL_STRIPE_MAX_PARTS 8

typedef struct cl_stripe_reflection {
	double offset;     /* rows from the true centre (columns when along_rows) */
	double peak_ratio; /* its peak over the stripe's peak (> 1: brighter than the line, a specular glint) */
	double sigma;      /* px; 0: the stripe's own */
	uint32_t u0, u1;   /* the columns [u0, u1) it covers (rows when along_rows) */
} cl_stripe_reflection;

typedef struct cl_stripe_spec {
	uint32_t width, height; /* pixels */
	uint8_t along_rows;     /* 0: the line crosses every column (centre is a row); 1: every row */
	/* centre(i) = v0 + slope * (i - n/2) + curvature * (i - n/2)^2, i the column (row when along_rows),
	 * n the number of columns (rows); or centres[i] when centres is set (NAN: no line there) */
	double v0, slope, curvature;
	const double *centres;
	double sigma;        /* stripe sigma, px (FWHM = 2.3548 sigma) */
	double peak;         /* counts above ambient; above 255 - ambient the top clips (saturation) */
	double ambient;      /* ambient level (counts) at pixel (0, 0) */
	double ambient_gu;   /* its gradient, counts per column */
	double ambient_gv;   /* counts per row */
	double noise_sigma;  /* Gaussian read noise, counts */
	double shot_gain;    /* shot noise variance per count of signal; 0 off */
	double speckle;      /* laser speckle: each stripe pixel times (1 + speckle * N(0,1)), clipped at 0 */
	uint32_t n_gaps;     /* columns (rows) [u0, u1) without the line: shadows, dark surfaces */
	struct {
		uint32_t u0, u1;
	} gaps[CL_STRIPE_MAX_PARTS];
	uint32_t n_reflections;
	cl_stripe_reflection reflections[CL_STRIPE_MAX_PARTS];
	uint64_t seed;
} cl_stripe_spec;

/* A spec with the cell's usual stripe: horizontal at the middle row, sigma 2 px, peak 200, ambient 10, noise
 * 2 counts, seed 1. */
cl_stripe_spec cl_stripe_spec_default(uint32_t width, uint32_t height);

/* The true centre at column i (row when along_rows); NAN in a gap or where centres[i] is NAN. */
double cl_stripe_centre(const cl_stripe_spec *spec, uint32_t i);

/* Render the frame into img (stride bytes a row, stride >= width). truth, when not NULL, receives the true
 * centre for every column (row) — width (height) entries. Returns 0, -CL_EINVAL (NULL, zero size, stride <
 * width, sigma <= 0, too many gaps or reflections) or -ENOMEM. Allocates two lines of floats. */
int cl_stripe_render(const cl_stripe_spec *spec, uint8_t *img, size_t stride, double *truth);

/* Write an 8-bit image as binary PGM (P5, maxval 255). Returns 0 or -errno with the path in the message. */
int cl_stripe_write_pgm(const char *path, const uint8_t *img, uint32_t width, uint32_t height, size_t stride);

#ifdef __cplusplus
}
#endif
#endif
