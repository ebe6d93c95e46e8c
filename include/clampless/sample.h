/* Point sampling of meshes, and synthetic scans of parts on a pallet with known truth.
 *
 * Frames and units as DESIGN.md: a mesh is in its model frame M (mm); a placed part is a mesh at T_P_M; scans
 * are in the pallet frame P (z up, pallet top z = 0). Everything here is deterministic for a given seed (the
 * same seed gives bit-identical output on one build), allocates, and is meant for tests, benchmarks, model
 * loading and the simulator: never for the acquisition path.
 *
 * Output clouds are initialised here (cl_cloud_init) and owned by the caller (cl_cloud_finish); on error the
 * output is left zeroed. */
#ifndef CLAMPLESS_SAMPLE_H
#define CLAMPLESS_SAMPLE_H

#include "clampless/mesh.h"
#include "clampless/pose.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* n points drawn uniformly over the surface (a triangle is chosen with probability proportional to its area,
 * then a uniform point in it), each with its face's outward unit normal. Errors: an empty mesh or zero area.
 * If tri_out is not NULL it receives a malloc'd array of n triangle indices (the face each point is on). */
int cl_sample_mesh(const cl_mesh *m, size_t n, uint64_t seed, cl_cloud *out, uint32_t **tri_out);

/* Poisson-disk-like sampling: no two points closer than spacing_mm, and (up to boundary effects) no gap on the
 * surface wider than about 2 x spacing_mm: dense uniform candidates thinned greedily in random order. About
 * 0.7 / spacing_mm^2 points per mm^2. */
int cl_sample_mesh_spacing(const cl_mesh *m, double spacing_mm, uint64_t seed, cl_cloud *out);

/* A deterministic uniform random generator (xoshiro256**), exposed so tests and benchmarks draw the same
 * numbers as the sampler does. */
typedef struct cl_rng {
	uint64_t s[4];
} cl_rng;
void cl_rng_seed(cl_rng *r, uint64_t seed);
uint64_t cl_rng_next(cl_rng *r);
double cl_rng_uniform(cl_rng *r);  /* [0, 1) */
double cl_rng_gauss(cl_rng *r);    /* standard normal */

/* ---- synthetic scans */

typedef struct cl_scan_part {
	const cl_mesh *mesh; /* in M; not owned */
	cl_tf T_P_M;
} cl_scan_part;

typedef struct cl_scan_params {
	double camera[3];          /* the viewpoint in P, mm; default (175, 130, 1250): above the pallet centre */
	double spacing_mm;         /* mean distance between neighbouring samples: density 1 / spacing^2; 0.5 */
	bool pallet;               /* sample the pallet top (z = 0) too, where the camera sees it; true */
	double pallet_size[2];     /* x, y extent of the pallet top from P's origin, mm; 350 x 260 */
	double noise_sigma_mm;     /* Gaussian noise along the camera ray, mm; 0.05 */
	double max_incidence_deg;  /* a surface seen more obliquely than this is not measured; 80 */
	double laser_dir[3];       /* unit direction from the surface towards the laser (parallel light, P), for
	                              laser shadows: a point is kept only if that ray is free too and the surface
	                              faces it within max_incidence_deg; (0, 0, 0) = no laser test (default). The
	                              cell's laser leans 30 deg towards -x: (-0.5, 0, 0.866) */
	int n_holes;               /* dropouts: discs of hole_radius_mm removed around random visible points; 0 */
	double hole_radius_mm;     /* 3 */
	double outlier_fraction;   /* fraction of the final cloud that is outliers, uniform from 1 mm above the
	                              pallet to 10 mm over the tallest part, over the pallet when it is scanned,
	                              else over the parts' box with a 20 mm margin; 0 */
	uint64_t seed;             /* 1 */
} cl_scan_params;

void cl_scan_params_default(cl_scan_params *p);

/* A synthetic scan and its truth. */
typedef struct cl_scan {
	cl_cloud cloud;            /* P, mm; normals are the true surface normals (outliers: random unit) */
	int32_t *label;            /* one a point: the part index, CL_SCAN_PALLET or CL_SCAN_OUTLIER */
	size_t n_parts;
	size_t *n_sampled;         /* a part: samples drawn on its whole surface */
	size_t *n_visible;         /* a part: samples kept (seen by the camera, not in a hole) */
} cl_scan;

enum { CL_SCAN_PALLET = -1, CL_SCAN_OUTLIER = -2 };

/* Sample every part's surface (density 1 / spacing^2), keep what the camera sees: the surface faces the camera
 * (within max_incidence_deg) and the segment from the point to the camera hits no part (ray cast against all
 * parts' triangles, a BVH), and, with laser_dir set, the laser reaches it; add noise along the ray, cut holes,
 * add outliers. The visible fraction of part i is
 * n_visible[i] / n_sampled[i]. Errors: no parts and no pallet, bad parameters (NaN, negative, fraction >= 1),
 * a part without triangles. */
int cl_scan_synth(const cl_scan_part *parts, size_t n_parts, const cl_scan_params *p, cl_scan *out);
void cl_scan_finish(cl_scan *s);

#ifdef __cplusplus
}
#endif
#endif
