/* A simulated pallet: the models it knows (by name) and the parts lying on it, each a model at a pose T_P_M.
 *
 * Frames as DESIGN.md: P is the pallet (origin at its corner, z up, top at z = 0, x in [0, size_x], y in
 * [0, size_y]); M a model. A part at rest lies on one of its model's stable faces: a face of the mesh on the
 * model's supporting plane whose contact polygon (the convex hull of the mesh's vertices on that plane) holds
 * the centre of mass's projection (uniform density). Mesh faces that agree in normal to within 1 degree form
 * one candidate face.
 *
 * Scene files are JSON: {"parts": [{"model": "NAME", "T_P_M": [16 numbers, row-major]}]}; the truth cellsim
 * writes has the same format. */
#ifndef CLAMPLESS_SCENE_H
#define CLAMPLESS_SCENE_H

#include "clampless/mesh.h"
#include "clampless/pose.h"

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CL_SCENE_NAME_MAX 64

/* One way a model can rest on a plane. S is the resting frame: z up, the contact face at z = 0, the centre of
 * mass on the z axis. A part at rest on the pallet is T_P_M = Trans(x, y, 0) * Rz(yaw) * T_S_M. */
typedef struct cl_scene_stable {
	cl_tf T_S_M;
	double com_height;  /* centre of mass above the face, mm */
	double margin;      /* distance from the centre of mass's projection to the contact polygon's edge, mm */
	double contact_area; /* area of the contact polygon, mm^2 */
	double weight;      /* relative chance of landing this way: the energy to tip it over (mm), see scene.c */
} cl_scene_stable;

typedef struct cl_scene_model {
	char name[CL_SCENE_NAME_MAX];
	cl_mesh mesh;       /* owned copy */
	double volume;      /* mm^3 */
	double com[3];      /* centre of mass in M, uniform density */
	double radius;      /* largest distance of a vertex from the centre of mass, mm */
	int n_stable;
	cl_scene_stable *stable; /* most likely first */
} cl_scene_model;

typedef struct cl_scene_part {
	int model;   /* index into models */
	cl_tf T_P_M;
} cl_scene_part;

typedef struct cl_scene {
	double pallet_size[2];
	double pallet_thickness; /* mm below z = 0, for rendering the pallet as a box */
	int n_models, cap_models;
	cl_scene_model *models;
	int n_parts, cap_parts;
	cl_scene_part *parts;
	int rest_upright; /* cl_scene_place_random lays parts with M's z axis up where that is a stable face */
} cl_scene;

/* An empty scene on a pallet of size_x x size_y mm (the `cell.pallet_size`). */
int cl_scene_create(const double pallet_size[2], cl_scene **out);
void cl_scene_destroy(cl_scene *s);

/* Add a model under `name` (copies the mesh; computes its volume, centre of mass and stable faces) and return
 * its index. Errors: a name already taken or too long, an empty mesh, indices out of range, a mesh that encloses
 * no volume (open, or faces pointing inwards), a mesh with no stable face. */
int cl_scene_add_model(cl_scene *s, const char *name, const cl_mesh *mesh);
/* Read an STL or PLY file (mesh.h) and add it; name NULL takes the file's base name without extension. */
int cl_scene_load_model(cl_scene *s, const char *name, const char *path);
/* Add every model of a recipe (recipe.h) under its recipe name, from its file. Returns the count added. */
struct cl_recipe;
int cl_scene_load_recipe_models(cl_scene *s, const struct cl_recipe *r);
/* Index of the model called `name`, or -CL_ENOTFOUND (the message names it). */
int cl_scene_model_index(const cl_scene *s, const char *name);

/* Append one part; returns its index. */
int cl_scene_add_part(cl_scene *s, int model, const cl_tf *T_P_M);
/* Remove all parts (models stay). */
void cl_scene_clear_parts(cl_scene *s);

/* Append n parts of the given models (models[i] for part i), each resting on a stable face drawn by weight, at
 * a uniform random yaw and position, inside the pallet and at least clearance_mm from every other part's
 * footprint (the convex hull of its vertices seen from above). Deterministic for a seed. Returns n, or
 * -CL_EFULL when a part finds no free place after many tries (the parts placed so far stay). */
int cl_scene_place_random(cl_scene *s, const int *models, int n, uint64_t seed, double clearance_mm);

/* Footprints overlap, or come closer than clearance_mm. */
int cl_scene_parts_overlap(const cl_scene *s, int a, int b, double clearance_mm);

/* Scene JSON. Reading appends the file's parts; every model must be loaded already. Errors name the file, and
 * the line (syntax) or the part and field ("scene.json: parts[2].T_P_M: ..."). */
int cl_scene_read_json(cl_scene *s, const char *path);
int cl_scene_parse_json(cl_scene *s, const char *text, const char *name);
int cl_scene_write_json(const cl_scene *s, const char *path);
/* The same text as a malloc'd string (the caller frees it), or NULL when out of memory. */
char *cl_scene_to_json(const cl_scene *s);

/* The triangles of the whole scene in P (9 floats each), for cl_bvh_create: the pallet as a box (top at z = 0,
 * pallet_thickness deep) when with_pallet, then every part. owner[i] is -1 for the pallet, else the part index.
 * Both arrays are malloc'd for the caller. */
int cl_scene_triangles(const cl_scene *s, int with_pallet, float **tris, int32_t **owner, uint32_t *n);

#ifdef __cplusplus
}
#endif
#endif
