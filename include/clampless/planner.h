/* The planner: from a recipe step and the pallet's detections to the robot's flange targets, every one checked
 * against the robot's workspace box, its reach and the gripper's tilt limit before it may be sent. A target
 * outside is refused (the step is skipped with the reason), never clipped.
 *
 * Pick order within a step: the highest unobstructed part of the step's model first (a part is obstructed when
 * another part's footprint overlaps its own and lies higher), never one flagged ambiguous. Steps themselves go in
 * the recipe's order, which is the assembly's. */
#ifndef CLAMPLESS_PLANNER_H
#define CLAMPLESS_PLANNER_H

#include "clampless/cell.h"
#include "clampless/config.h"
#include "clampless/pose.h"
#include "clampless/recipe.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_planner_limits {
	double box_min[3], box_max[3]; /* where the cup TCP may go, in W, mm */
	double reach_min_mm, reach_max_mm; /* flange distance from the base frame's z axis line through the shoulder */
	double shoulder_z_mm;          /* height of the shoulder joint above W's origin */
	double tilt_max_rad;           /* largest angle between the cup's axis and straight down */
} cl_planner_limits;

/* Section `planner`: box_min, box_max, reach_min_mm, reach_max_mm, shoulder_z_mm, tilt_max_deg. */
int cl_planner_limits_from_config(const cl_config *cfg, const char *section, cl_planner_limits *out);

/* One detected part as the planner sees it. */
typedef struct cl_plan_part {
	int model;           /* recipe model index */
	cl_tf T_P_M;         /* its pose on the pallet */
	double top_z;        /* highest point, mm in P */
	double bbox_min[2], bbox_max[2]; /* footprint's bounding box in P (x, y) */
	int n_footprint;                 /* 0: the box above is the footprint */
	double footprint[8][2];          /* else its convex outline seen from above, counter-clockwise, in P */
	bool ambiguous;      /* the matcher could not tell two poses apart: never picked */
	double confidence;
} cl_plan_part;

/* The six flange targets (T_W_T) of one pick and place, in the order they are sent. */
enum cl_plan_move { CL_MOVE_APPROACH, CL_MOVE_PICK, CL_MOVE_LIFT, CL_MOVE_PLACE_ABOVE, CL_MOVE_PLACE, CL_MOVE_RETREAT,
		    CL_MOVE_COUNT };

typedef struct cl_pick_plan {
	int step, part, grasp;
	cl_tf T_W_T[CL_MOVE_COUNT];
	cl_tf T_W_G_pick, T_W_G_place; /* the cup at the grasp and at the place, for the record */
} cl_pick_plan;

/* Fill part->footprint (and the box) with the convex outline, seen from above, of the model box lo..hi (in M)
 * placed at part->T_P_M. */
void cl_plan_part_set_footprint(cl_plan_part *part, const double lo[3], const double hi[3]);

/* Name of a move ("approach", "pick", ...). */
const char *cl_plan_move_name(enum cl_plan_move m);

/* 0 when the flange target T_W_T (with the cup at T_W_T * T_T_G) is inside all limits; -CL_EREFUSED with the
 * reason in cl_err_msg() otherwise. */
int cl_planner_check(const cl_planner_limits *lim, const cl_cell_geometry *cell, const cl_tf *T_W_T);

/* Plan recipe step `step` from the parts not yet taken (taken[i] != 0). Returns 0 with *out filled, -CL_ENOTFOUND
 * when no usable part of the model is there (cl_err_msg says why: missing, only ambiguous, obstructed), or
 * -CL_EREFUSED when every candidate's targets break a limit. Tries each candidate part (highest first) with
 * each of its grasp alternatives, taking the first whose six targets all pass. */
int cl_planner_plan_step(const cl_planner_limits *lim, const cl_cell_geometry *cell, const cl_recipe *recipe,
			 int step, const cl_plan_part *parts, int n_parts, const uint8_t *taken, cl_pick_plan *out);

#ifdef __cplusplus
}
#endif
#endif
