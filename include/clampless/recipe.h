/* Recipes: what the cell builds (docs/recipes.md). A recipe is read once, checked whole, and then immutable;
 * a reload builds a new one and swaps it in only when it loaded cleanly. */
#ifndef CLAMPLESS_RECIPE_H
#define CLAMPLESS_RECIPE_H

#include "clampless/pose.h"

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CL_RECIPE_NAME_MAX 64
#define CL_RECIPE_MAX_GRASPS 8

typedef struct cl_recipe_model {
	char name[CL_RECIPE_NAME_MAX];
	char file[512];     /* resolved against the recipe's folder */
	char symmetry[128]; /* as docs/matcher.md; "" when none */
} cl_recipe_model;

typedef struct cl_recipe_grasp {
	char name[CL_RECIPE_NAME_MAX];
	cl_tf T_M_G; /* the cup's pose in the part's frame */
} cl_recipe_grasp;

typedef struct cl_recipe_step {
	int model;                    /* index into cl_recipe.models */
	int n_grasps;
	cl_recipe_grasp grasps[CL_RECIPE_MAX_GRASPS];
	cl_tf T_A_M;                  /* place pose in the assembly frame */
	double approach_mm, retreat_mm;
} cl_recipe_step;

typedef struct cl_recipe {
	char name[CL_RECIPE_NAME_MAX];
	char path[512];
	int n_models, n_steps;
	cl_recipe_model *models;
	cl_recipe_step *steps;
} cl_recipe;

/* Read and check a recipe file; every error names the file and the field. */
int cl_recipe_load(const char *path, cl_recipe **out);
/* The same from text; `name` stands for the file in messages and relative model paths resolve against it. */
int cl_recipe_parse(const char *text, size_t len, const char *name, cl_recipe **out);
void cl_recipe_destroy(cl_recipe *r);
/* Index of the model called `name`, or -1. */
int cl_recipe_model_index(const cl_recipe *r, const char *name);

#ifdef __cplusplus
}
#endif
#endif
