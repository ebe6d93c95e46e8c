/* Triangle meshes (models, scene parts) and point clouds, in mm, with their file readers and writers.
 *
 * Readers: STL (binary and ASCII) and PLY (ASCII, binary little- and big-endian) meshes; PLY clouds with
 * x y z and optional nx ny nz. A truncated file, a header that lies about its counts, NaN coordinates, zero
 * triangles: an error whose message names the file and what is wrong.
 *
 * Ownership: a cl_mesh / cl_cloud owns its arrays (malloc). The readers and _init fill a struct the caller
 * owns; _finish frees the arrays and zeroes the struct (and is a no-op on a zeroed struct or NULL). On error a
 * reader leaves *out zeroed, so _finish is always safe. */
#ifndef CLAMPLESS_MESH_H
#define CLAMPLESS_MESH_H

#include "clampless/pose.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_mesh {
	uint32_t n_vertices, n_triangles;
	float *vertices;     /* 3 per vertex, mm */
	uint32_t *triangles; /* 3 vertex indices per triangle, counter-clockwise seen from outside */
} cl_mesh;

typedef struct cl_cloud {
	size_t n, capacity;
	float *xyz;     /* 3 per point, mm */
	float *normals; /* 3 per point, unit; NULL when the cloud has none */
} cl_cloud;

/* ---- meshes ---- */

/* Allocate room for n_vertices and n_triangles (contents uninitialised). */
int cl_mesh_init(cl_mesh *m, uint32_t n_vertices, uint32_t n_triangles);
void cl_mesh_finish(cl_mesh *m);

/* Read an STL (binary or ASCII, told apart by content and size) or PLY mesh (by the "ply" magic); any other
 * content is an error. STL vertices are welded (cl_mesh_weld, 1e-5 mm) so the mesh has shared vertices.
 * Polygons in a PLY are fanned into triangles. A non-watertight or non-manifold result is accepted with a
 * cl_warn naming the file and the edge counts (cl_mesh_check). */
int cl_mesh_read(const char *path, cl_mesh *out);
/* Binary STL (80-byte header from `header`, may be NULL) or ASCII STL ("solid NAME"). Facet normals from
 * cl_mesh_face_normals. */
int cl_mesh_write_stl(const char *path, const cl_mesh *m, bool ascii, const char *header);
/* PLY mesh, ascii or binary little-endian: vertex x y z float, face list uchar int vertex_indices. */
int cl_mesh_write_ply(const char *path, const cl_mesh *m, bool ascii);

/* Edge statistics of a mesh: watertight and manifold means boundary == nonmanifold == misoriented == 0. */
typedef struct cl_mesh_stats {
	uint32_t n_edges;       /* distinct undirected edges */
	uint32_t n_boundary;    /* edges used by one triangle (holes in the surface) */
	uint32_t n_nonmanifold; /* edges used by three or more triangles */
	uint32_t n_misoriented; /* two-triangle edges walked the same way by both (inconsistent winding) */
	uint32_t n_degenerate;  /* triangles with a repeated index or zero area */
} cl_mesh_stats;
int cl_mesh_check(const cl_mesh *m, cl_mesh_stats *out);

/* Axis-aligned bounding box of the vertices. Error on an empty mesh. */
int cl_mesh_bbox(const cl_mesh *m, double min[3], double max[3]);
/* Total surface area, mm^2. */
double cl_mesh_area(const cl_mesh *m);
/* Signed enclosed volume, mm^3 (positive for a closed mesh wound counter-clockwise from outside). */
double cl_mesh_volume(const cl_mesh *m);
/* Volume centroid (centre of mass of a solid of uniform density); falls back to the area centroid when the
 * volume is near zero (open mesh). */
void cl_mesh_centroid(const cl_mesh *m, double c[3]);
/* Unit normal of each triangle (3 floats per triangle into `normals`, caller-sized n_triangles*3); a degenerate
 * triangle gets (0, 0, 0). */
void cl_mesh_face_normals(const cl_mesh *m, float *normals);
/* Merge vertices closer than tol_mm (>= 0), renumber the triangles, drop triangles that became degenerate
 * (repeated index) and vertices no triangle uses. Returns the number of vertices removed, or an error. */
int cl_mesh_weld(cl_mesh *m, double tol_mm);
/* Apply T to every vertex (the mesh then lives in T's target frame). */
void cl_mesh_transform(cl_mesh *m, const cl_tf *T);
/* Deep copy; dst is initialised here. */
int cl_mesh_copy(cl_mesh *dst, const cl_mesh *src);

/* ---- point clouds ---- */

/* Empty cloud with room for `capacity` points; with_normals allocates the normals array too. */
int cl_cloud_init(cl_cloud *c, size_t capacity, bool with_normals);
void cl_cloud_finish(cl_cloud *c);
/* Grow the capacity to at least n (never shrinks). */
int cl_cloud_reserve(cl_cloud *c, size_t n);
/* Append a point; `normal` is ignored when the cloud has no normals, and (0, 0, 1) is stored when it has and
 * `normal` is NULL. Grows the arrays as needed (not for the acquisition path). */
int cl_cloud_push(cl_cloud *c, const float xyz[3], const float normal[3]);
/* Append all of src (normals kept when both have them). */
int cl_cloud_append(cl_cloud *dst, const cl_cloud *src);
/* p := T p, n := R n. */
void cl_cloud_transform(cl_cloud *c, const cl_tf *T);

/* Read a PLY point cloud: element "vertex" with float or double x y z, optional nx ny nz (all three or none),
 * any other properties and elements skipped; ASCII, binary little- or big-endian. NaN/Inf coordinates, a
 * truncated body, or trailing data beyond the declared counts (in ASCII) are errors naming the file. */
int cl_cloud_read_ply(const char *path, cl_cloud *out);

enum cl_ply_format { CL_PLY_ASCII = 0, CL_PLY_BINARY_LE = 1 };
/* Write x y z (float) and, when the cloud has normals, nx ny nz. */
int cl_cloud_write_ply(const char *path, const cl_cloud *c, enum cl_ply_format fmt);

#ifdef __cplusplus
}
#endif
#endif
