/* A bounding volume hierarchy over a triangle soup, for ray casting (the cell simulator's renderer, visibility).
 *
 * Built once from a copy of the caller's triangles (binned surface-area heuristic, up to 4 triangles a leaf);
 * queries are read-only, allocation-free and thread-safe on a built tree. Triangles keep the index the caller
 * gave them (0..n-1), whatever order the tree stores them in. Coordinates in mm, any frame the caller likes
 * (the renderer uses the pallet frame P). Rays are o + t * d with t in [tmin, tmax]; d need not be unit (t is
 * then in units of |d|). Hits include both sides of a triangle (no back-face culling). */
#ifndef CLAMPLESS_BVH_H
#define CLAMPLESS_BVH_H

#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_bvh cl_bvh;

typedef struct cl_bvh_hit {
	double t;     /* ray parameter of the hit */
	double u, v;  /* barycentric coordinates: p = (1-u-v) * a + u * b + v * c */
	uint32_t tri; /* the caller's triangle index */
} cl_bvh_hit;

/* Build from n triangles, 9 floats each (a, b, c vertices, xyz). The triangles are copied. n = 0 builds an
 * empty tree that nothing hits. Degenerate (zero-area) triangles are kept and never hit. Errors: NULL
 * arguments, NaN or infinite coordinates (the message names the triangle), no memory. */
int cl_bvh_create(const float *tris, uint32_t n, cl_bvh **out);
void cl_bvh_destroy(cl_bvh *bvh);

uint32_t cl_bvh_count(const cl_bvh *bvh);
/* Triangle i (the caller's index) as 9 floats. */
void cl_bvh_triangle(const cl_bvh *bvh, uint32_t i, float out[9]);
/* Bounds of everything, [min xyz, max xyz]; an empty tree gives min > max. */
void cl_bvh_bounds(const cl_bvh *bvh, float out[6]);

/* Nearest hit with t in [tmin, tmax]: true and *hit filled, or false. */
bool cl_bvh_nearest(const cl_bvh *bvh, const double o[3], const double d[3], double tmin, double tmax,
		    cl_bvh_hit *hit);
/* Any hit with t in [tmin, tmax] (shadow rays): stops at the first one found. */
bool cl_bvh_any(const cl_bvh *bvh, const double o[3], const double d[3], double tmin, double tmax);

/* Triangles that the plane n . p = d crosses or touches (some vertex on each side, or on it), in no particular
 * order: writes up to cap indices to out and returns how many there are in all (which may exceed cap). */
uint32_t cl_bvh_plane_query(const cl_bvh *bvh, const double n[3], double d, uint32_t *out, uint32_t cap);

#ifdef __cplusplus
}
#endif
#endif
