/* Recipes: a good one loads; every bad field is named. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/recipe.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

static const char *good =
	"{\"recipe\": \"demo\", \"version\": 1,\n"
	" \"models\": {\"plate\": {\"file\": \"../models/plate.stl\"}, \"pin\": {\"file\": \"/abs/pin.stl\", \"symmetry\": \"z:2\"}},\n"
	" \"steps\": [\n"
	"  {\"model\": \"plate\", \"grasps\": [{\"name\": \"top\", \"T_M_G\": [1,0,0,0, 0,-1,0,0, 0,0,-1,8, 0,0,0,1]}],\n"
	"   \"T_A_M\": [1,0,0,10, 0,1,0,20, 0,0,1,0, 0,0,0,1], \"approach_mm\": 60},\n"
	"  {\"model\": \"pin\", \"grasps\": [{\"T_M_G\": [1,0,0,0, 0,-1,0,0, 0,0,-1,8, 0,0,0,1]},\n"
	"                                  {\"T_M_G\": [-1,0,0,0, 0,1,0,0, 0,0,-1,8, 0,0,0,1]}],\n"
	"   \"T_A_M\": [1,0,0,0, 0,1,0,0, 0,0,1,8, 0,0,0,1]}\n"
	" ]}\n";

static void loads_good_recipe(void **state)
{
	(void)state;
	cl_recipe *r;
	assert_int_equal(cl_recipe_parse(good, strlen(good), "/etc/clampless/recipes/demo.json", &r), 0);
	assert_string_equal(r->name, "demo");
	assert_int_equal(r->n_models, 2);
	assert_int_equal(r->n_steps, 2);
	int plate = cl_recipe_model_index(r, "plate");
	assert_true(plate >= 0);
	assert_string_equal(r->models[plate].file, "/etc/clampless/recipes/../models/plate.stl");
	int pin = cl_recipe_model_index(r, "pin");
	assert_string_equal(r->models[pin].file, "/abs/pin.stl");
	assert_string_equal(r->models[pin].symmetry, "z:2");
	assert_int_equal(r->steps[0].model, plate);
	assert_string_equal(r->steps[0].grasps[0].name, "top");
	assert_true(r->steps[0].T_A_M.t[1] == 20);
	assert_true(r->steps[0].approach_mm == 60);
	assert_true(r->steps[0].retreat_mm == 50); /* default */
	assert_int_equal(r->steps[1].n_grasps, 2);
	assert_true(fabs(r->steps[1].grasps[1].T_M_G.r[0] + 1) < 1e-12);
	assert_int_equal(cl_recipe_model_index(r, "nothing"), -1);
	cl_recipe_destroy(r);
	cl_recipe_destroy(NULL);
}

static void expect_error(const char *text, const char *needle)
{
	cl_recipe *r = (cl_recipe *)1;
	assert_int_equal(cl_recipe_parse(text, strlen(text), "bad.json", &r), -CL_EFORMAT);
	assert_null(r);
	if (!strstr(cl_err_msg(), needle))
		fail_msg("message '%s' lacks '%s'", cl_err_msg(), needle);
}

static void bad_fields_are_named(void **state)
{
	(void)state;
	expect_error("{\"recipe\": \"x\",", "bad.json:1:");
	expect_error("[1,2]", "(top)");
	expect_error("{\"models\": {}}", "recipe");
	expect_error("{\"recipe\": \"x\", \"models\": {}}", "models");
	expect_error("{\"recipe\": \"x\", \"version\": 2, \"models\": {\"a\": {\"file\": \"a.stl\"}}, \"steps\": []}", "version");
	expect_error("{\"recipe\": \"x\", \"models\": {\"a\": {\"file\": \"a.stl\"}}, \"steps\": []}", "steps");
	expect_error("{\"recipe\": \"x\", \"models\": {\"a\": {\"file\": \"a.stl\"}}, \"steps\": [{\"model\": \"b\"}]}",
		     "steps[0].model");
	expect_error("{\"recipe\": \"x\", \"models\": {\"a\": {\"file\": \"a.stl\"}}, \"steps\": [{\"model\": \"a\", "
		     "\"grasps\": [{\"T_M_G\": [1,0,0]}]}]}",
		     "steps[0].grasps[0].T_M_G");
	/* a scaled rotation is not a pose */
	expect_error("{\"recipe\": \"x\", \"models\": {\"a\": {\"file\": \"a.stl\"}}, \"steps\": [{\"model\": \"a\", "
		     "\"grasps\": [{\"T_M_G\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}], "
		     "\"T_A_M\": [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}",
		     "steps[0].T_A_M: rotation part is not orthonormal");
	expect_error("{\"recipe\": \"x\", \"models\": {\"a\": {\"file\": \"a.stl\"}}, \"steps\": [{\"model\": \"a\", "
		     "\"grasps\": [{\"T_M_G\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}], "
		     "\"T_A_M\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], \"approach_mm\": -5}]}",
		     "steps[0].approach_mm");
	expect_error("{\"recipe\": \"x\", \"recipe\": \"y\"}", "bad.json:1:");
	cl_recipe *r;
	assert_true(cl_recipe_load("/nonexistent/recipe.json", &r) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/recipe.json"));
	assert_int_equal(cl_recipe_parse(NULL, 0, "x", &r), -CL_EINVAL);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(loads_good_recipe),
		cmocka_unit_test(bad_fields_are_named),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
