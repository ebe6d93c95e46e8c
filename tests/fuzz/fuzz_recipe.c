/* libFuzzer: the recipe parser (clampless/recipe.h), as the daemon reads recipes/<name>.conf. */
#include "clampless/recipe.h"
#include "fuzz_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	cl_recipe *r = NULL;
	if (cl_recipe_parse((const char *)data, size, "/nonexistent/recipes/fuzz.conf", &r) == 0) {
		for (int i = 0; i < r->n_models; i++)
			(void)cl_recipe_model_index(r, r->models[i].name);
		(void)cl_recipe_model_index(r, "");
		cl_recipe_destroy(r);
	}
	return 0;
}
