/* Triangle meshes (models, scene parts) and point clouds, in mm, with their file readers and writers.
 *
 * Readers: STL (binary and ASCII) and PLY (ASCII, binary little- and big-endian) meshes; PLY clouds with
 * x y z and optional nx ny nz. A truncated file, a header that lies about its counts, NaN coordinates, zero
 * triangles: an error whose message names the file and what is wrong. */
#ifndef CLAMPLESS_MESH_H
#define CLAMPLESS_MESH_H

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

#ifdef __cplusplus
}
#endif
#endif
