/* The planner: pick order, obstruction, ambiguity, and targets refused (never clipped) outside the limits. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/planner.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static cl_cell_geometry cell;
static cl_planner_limits lim;
static cl_recipe *recipe;

static const char *recipe_text =
	"{\"recipe\": \"t\", \"models\": {\"plate\": {\"file\": \"plate.stl\"}, \"pin\": {\"file\": \"pin.stl\"}},\n"
	" \"steps\": [\n"
	"  {\"model\": \"plate\", \"grasps\": [{\"T_M_G\": [1,0,0,0, 0,-1,0,0, 0,0,-1,8, 0,0,0,1]}],\n"
	"   \"T_A_M\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], \"approach_mm\": 60},\n"
	/* the pin's first grasp tilts the cup 60 degrees (refused), its second is vertical */
	"  {\"model\": \"pin\", \"grasps\": [{\"T_M_G\": [1,0,0,0, 0,-0.5,0.8660254037844386,0, 0,-0.8660254037844386,-0.5,8, 0,0,0,1]},\n"
	"                                  {\"T_M_G\": [1,0,0,0, 0,-1,0,0, 0,0,-1,10, 0,0,0,1]}],\n"
	"   \"T_A_M\": [1,0,0,20, 0,1,0,0, 0,0,1,8, 0,0,0,1]}\n"
	" ]}\n";

static int setup(void **state)
{
	(void)state;
	char path[512];
	snprintf(path, sizeof path, "%s/config/sim.conf", getenv("CL_SRCDIR") ? getenv("CL_SRCDIR") : ".");
	cl_config *cfg;
	if (cl_config_load(path, &cfg) < 0) {
		fprintf(stderr, "%s\n", cl_err_msg());
		return -1;
	}
	int rc = cl_cell_geometry_from_config(cfg, "cell", &cell);
	if (rc == 0)
		rc = cl_planner_limits_from_config(cfg, "planner", &lim);
	if (rc < 0)
		fprintf(stderr, "%s\n", cl_err_msg());
	cl_config_destroy(cfg);
	if (rc == 0)
		rc = cl_recipe_parse(recipe_text, strlen(recipe_text), "t.json", &recipe);
	return rc;
}

static int teardown(void **state)
{
	(void)state;
	cl_recipe_destroy(recipe);
	return 0;
}

static cl_plan_part part_at(int model, double x, double y, double top)
{
	double t[3] = { x, y, 0 };
	cl_plan_part p = { .model = model, .T_P_M = cl_tf_from_quat((cl_quat){ 1, 0, 0, 0 }, t), .top_z = top,
			   .bbox_min = { x - 30, y - 20 }, .bbox_max = { x + 30, y + 20 }, .confidence = 0.9 };
	return p;
}

static void highest_unobstructed_first(void **state)
{
	(void)state;
	cl_plan_part parts[4] = {
		part_at(0, 60, 60, 8),    /* low, free */
		part_at(0, 200, 100, 8),  /* under part 2: obstructed */
		part_at(1, 210, 110, 20), /* a pin lying on it */
		part_at(0, 290, 200, 12), /* highest free plate, but ambiguous */
	};
	parts[3].ambiguous = true;
	cl_pick_plan p;
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 0, parts, 4, NULL, &p), 0);
	assert_int_equal(p.part, 0);
	/* the cup at the grasp sits on the part's top face, 8 mm above its origin, axis down */
	cl_tf T_W_M = cl_tf_mul(&cell.T_W_P, &parts[0].T_P_M);
	assert_true(fabs(p.T_W_G_pick.t[2] - (T_W_M.t[2] + 8)) < 1e-9);
	assert_true(fabs(p.T_W_G_pick.r[8] + 1) < 1e-12);
	/* approach is 60 mm straight above the pick, for the flange as for the cup */
	assert_true(fabs(p.T_W_T[CL_MOVE_APPROACH].t[2] - p.T_W_T[CL_MOVE_PICK].t[2] - 60) < 1e-9);
	assert_true(fabs(p.T_W_T[CL_MOVE_APPROACH].t[0] - p.T_W_T[CL_MOVE_PICK].t[0]) < 1e-9);
	/* the place is the recipe's pose in the assembly frame */
	cl_tf want = cl_tf_mul(&cell.T_W_A, &recipe->steps[0].T_A_M);
	cl_tf grasp = recipe->steps[0].grasps[0].T_M_G;
	want = cl_tf_mul(&want, &grasp);
	assert_true(cl_tf_dist_between(&want, &p.T_W_G_place) < 1e-9);
	/* with part 0 placed and the pin lifted off it, the plate that was under the pin is next */
	uint8_t taken[4] = { 1, 0, 1, 0 };
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 0, parts, 4, taken, &p), 0);
	assert_int_equal(p.part, 1);
	/* only the ambiguous one left: refused with the reason */
	uint8_t taken2[4] = { 1, 1, 1, 0 };
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 0, parts, 4, taken2, &p), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "1 ambiguous"));
}

static void grasp_alternatives_and_refusals(void **state)
{
	(void)state;
	cl_plan_part parts[1] = { part_at(1, 150, 130, 20) };
	cl_pick_plan p;
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 1, parts, 1, NULL, &p), 0);
	assert_int_equal(p.grasp, 1); /* the tilted grasp was refused */
	/* a part outside the robot's reach: every target refused, nothing clipped */
	cl_plan_part far[1] = { part_at(1, 2000, 130, 20) };
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 1, far, 1, NULL, &p), -CL_EREFUSED);
	assert_non_null(strstr(cl_err_msg(), "refused"));
	/* no part of the model at all */
	cl_plan_part plates[1] = { part_at(0, 100, 100, 8) };
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 1, plates, 1, NULL, &p), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "no pin"));
	/* a flange target below the box */
	double t[3] = { 500, 0, -900 };
	cl_tf low = cl_tf_from_rpy(M_PI, 0, 0, t);
	assert_int_equal(cl_planner_check(&lim, &cell, &low), -CL_EREFUSED);
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 5, parts, 1, NULL, &p), -CL_EINVAL);
	assert_int_equal(cl_planner_plan_step(NULL, &cell, recipe, 0, parts, 1, NULL, &p), -CL_EINVAL);
}

static void rotated_neighbours_do_not_obstruct(void **state)
{
	(void)state;
	/* a plate turned 45 degrees and a pin beside it, higher: their bounding boxes overlap, their outlines do not */
	const double plate_lo[3] = { -60, -40, -4 }, plate_hi[3] = { 60, 40, 4 };
	const double pin_lo[3] = { -25, -8, -8 }, pin_hi[3] = { 25, 8, 5 };
	double tp[3] = { 100, 130, 4 }, tq[3] = { 185, 130, 8 };
	cl_plan_part parts[2] = { { .model = 0, .T_P_M = cl_tf_from_rpy(0, 0, M_PI / 4, tp) },
				  { .model = 1, .T_P_M = cl_tf_from_rpy(0, 0, M_PI / 4, tq) } };
	cl_plan_part_set_footprint(&parts[0], plate_lo, plate_hi);
	cl_plan_part_set_footprint(&parts[1], pin_lo, pin_hi);
	assert_int_equal(parts[0].n_footprint, 4);
	assert_true(fabs(parts[0].top_z - 8) < 1e-9);
	assert_true(parts[0].bbox_max[0] > parts[1].bbox_min[0]); /* the boxes overlap */
	cl_pick_plan p;
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 0, parts, 2, NULL, &p), 0);
	assert_int_equal(p.part, 0);
	/* slide the pin onto the plate: now it is in the way */
	parts[1].T_P_M.t[0] = 120;
	cl_plan_part_set_footprint(&parts[1], pin_lo, pin_hi);
	assert_int_equal(cl_planner_plan_step(&lim, &cell, recipe, 0, parts, 2, NULL, &p), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "1 obstructed"));
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(highest_unobstructed_first),
		cmocka_unit_test(grasp_alternatives_and_refusals),
		cmocka_unit_test(rotated_neighbours_do_not_obstruct),
	};
	return cmocka_run_group_tests(tests, setup, teardown);
}
