#include "clampless/recipe.h"

#include "clampless/error.h"

#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <errno.h>

static int field_err(const char *file, const char *field, const char *what)
{
	return cl_errorf(-CL_EFORMAT, "%s: %s: %s", file, field, what);
}

static int get_tf(const char *file, const char *field, json_t *v, cl_tf *out)
{
	if (!json_is_array(v) || json_array_size(v) != 16)
		return field_err(file, field, "expected an array of 16 numbers (row-major 4x4)");
	double m[16];
	for (size_t i = 0; i < 16; i++) {
		json_t *e = json_array_get(v, i);
		if (!json_is_number(e))
			return field_err(file, field, "expected an array of 16 numbers (row-major 4x4)");
		m[i] = json_number_value(e);
	}
	char what[256];
	snprintf(what, sizeof what, "%s: %s", file, field);
	return cl_tf_from_m16(m, what, out);
}

static int get_name(const char *file, const char *field, json_t *v, char *out, size_t size)
{
	const char *s = json_string_value(v);
	if (!s || !*s)
		return field_err(file, field, "expected a non-empty string");
	if (strlen(s) >= size)
		return field_err(file, field, "too long");
	snprintf(out, size, "%s", s);
	return 0;
}

static int get_offset(const char *file, const char *field, json_t *v, double *out)
{
	if (!v) {
		*out = 50;
		return 0;
	}
	if (!json_is_number(v) || !(json_number_value(v) >= 0) || json_number_value(v) > 500)
		return field_err(file, field, "expected a number of mm in [0, 500]");
	*out = json_number_value(v);
	return 0;
}

static int parse_models(cl_recipe *r, json_t *models)
{
	const char *file = r->path;
	if (!json_is_object(models) || json_object_size(models) == 0)
		return field_err(file, "models", "expected an object with at least one model");
	r->n_models = (int)json_object_size(models);
	r->models = calloc((size_t)r->n_models, sizeof *r->models);
	if (!r->models)
		return cl_errorf(-ENOMEM, "%s: out of memory", file);
	const char *key;
	json_t *m;
	int i = 0;
	const char *slash = strrchr(file, '/');
	json_object_foreach(models, key, m) {
		cl_recipe_model *rm = &r->models[i++];
		char field[160];
		snprintf(field, sizeof field, "models.%s", key);
		if (strlen(key) >= sizeof rm->name || !*key)
			return field_err(file, field, "model name empty or too long");
		snprintf(rm->name, sizeof rm->name, "%s", key);
		if (!json_is_object(m))
			return field_err(file, field, "expected an object with \"file\"");
		snprintf(field, sizeof field, "models.%s.file", key);
		char rel[400];
		int rc = get_name(file, field, json_object_get(m, "file"), rel, sizeof rel);
		if (rc < 0)
			return rc;
		int n = (rel[0] == '/' || !slash) ? snprintf(rm->file, sizeof rm->file, "%s", rel)
						  : snprintf(rm->file, sizeof rm->file, "%.*s/%s", (int)(slash - file), file, rel);
		if (n < 0 || (size_t)n >= sizeof rm->file)
			return field_err(file, field, "path too long");
		json_t *sym = json_object_get(m, "symmetry");
		if (sym) {
			snprintf(field, sizeof field, "models.%s.symmetry", key);
			rc = get_name(file, field, sym, rm->symmetry, sizeof rm->symmetry);
			if (rc < 0)
				return rc;
		}
	}
	return 0;
}

static int parse_step(cl_recipe *r, int index, json_t *s)
{
	const char *file = r->path;
	cl_recipe_step *st = &r->steps[index];
	char field[160];
	snprintf(field, sizeof field, "steps[%d]", index);
	if (!json_is_object(s))
		return field_err(file, field, "expected an object");
	char model[CL_RECIPE_NAME_MAX];
	snprintf(field, sizeof field, "steps[%d].model", index);
	int rc = get_name(file, field, json_object_get(s, "model"), model, sizeof model);
	if (rc < 0)
		return rc;
	st->model = cl_recipe_model_index(r, model);
	if (st->model < 0)
		return field_err(file, field, "names no model in \"models\"");
	json_t *grasps = json_object_get(s, "grasps");
	snprintf(field, sizeof field, "steps[%d].grasps", index);
	if (!json_is_array(grasps) || json_array_size(grasps) == 0 || json_array_size(grasps) > CL_RECIPE_MAX_GRASPS)
		return field_err(file, field, "expected an array of 1 to 8 grasps");
	st->n_grasps = (int)json_array_size(grasps);
	for (int g = 0; g < st->n_grasps; g++) {
		json_t *gj = json_array_get(grasps, (size_t)g);
		cl_recipe_grasp *gr = &st->grasps[g];
		snprintf(field, sizeof field, "steps[%d].grasps[%d]", index, g);
		if (!json_is_object(gj))
			return field_err(file, field, "expected an object with \"T_M_G\"");
		json_t *name = json_object_get(gj, "name");
		if (name) {
			snprintf(field, sizeof field, "steps[%d].grasps[%d].name", index, g);
			if ((rc = get_name(file, field, name, gr->name, sizeof gr->name)) < 0)
				return rc;
		} else {
			snprintf(gr->name, sizeof gr->name, "grasp%d", g);
		}
		snprintf(field, sizeof field, "steps[%d].grasps[%d].T_M_G", index, g);
		if ((rc = get_tf(file, field, json_object_get(gj, "T_M_G"), &gr->T_M_G)) < 0)
			return rc;
	}
	snprintf(field, sizeof field, "steps[%d].T_A_M", index);
	if ((rc = get_tf(file, field, json_object_get(s, "T_A_M"), &st->T_A_M)) < 0)
		return rc;
	snprintf(field, sizeof field, "steps[%d].approach_mm", index);
	if ((rc = get_offset(file, field, json_object_get(s, "approach_mm"), &st->approach_mm)) < 0)
		return rc;
	snprintf(field, sizeof field, "steps[%d].retreat_mm", index);
	return get_offset(file, field, json_object_get(s, "retreat_mm"), &st->retreat_mm);
}

int cl_recipe_parse(const char *text, size_t len, const char *name, cl_recipe **out)
{
	if (!text || !out)
		return cl_errorf(-CL_EINVAL, "recipe: no text given");
	*out = NULL;
	const char *file = name ? name : "(recipe)";
	json_error_t jerr;
	json_t *root = json_loadb(text, len, JSON_REJECT_DUPLICATES, &jerr);
	if (!root)
		return cl_errorf(-CL_EFORMAT, "%s:%d:%d: %s", file, jerr.line, jerr.column, jerr.text);
	cl_recipe *r = calloc(1, sizeof *r);
	int rc = -ENOMEM;
	if (!r)
		goto err_root;
	snprintf(r->path, sizeof r->path, "%s", file);
	if (!json_is_object(root)) {
		rc = field_err(file, "(top)", "expected an object");
		goto err_recipe;
	}
	json_t *ver = json_object_get(root, "version");
	if (ver && (!json_is_integer(ver) || json_integer_value(ver) != 1)) {
		rc = field_err(file, "version", "only version 1 is known");
		goto err_recipe;
	}
	if ((rc = get_name(file, "recipe", json_object_get(root, "recipe"), r->name, sizeof r->name)) < 0)
		goto err_recipe;
	if ((rc = parse_models(r, json_object_get(root, "models"))) < 0)
		goto err_recipe;
	json_t *steps = json_object_get(root, "steps");
	if (!json_is_array(steps) || json_array_size(steps) == 0 || json_array_size(steps) > 256) {
		rc = field_err(file, "steps", "expected an array of 1 to 256 steps");
		goto err_recipe;
	}
	r->n_steps = (int)json_array_size(steps);
	r->steps = calloc((size_t)r->n_steps, sizeof *r->steps);
	if (!r->steps) {
		rc = -ENOMEM;
		goto err_recipe;
	}
	for (int i = 0; i < r->n_steps; i++)
		if ((rc = parse_step(r, i, json_array_get(steps, (size_t)i))) < 0)
			goto err_recipe;
	json_decref(root);
	*out = r;
	return 0;

err_recipe:
	cl_recipe_destroy(r);
err_root:
	json_decref(root);
	return rc;
}

int cl_recipe_load(const char *path, cl_recipe **out)
{
	if (!path || !out)
		return cl_errorf(-CL_EINVAL, "recipe: no file given");
	*out = NULL;
	FILE *f = fopen(path, "rb");
	if (!f)
		return cl_errorf(-CL_ENOTFOUND, "%s: cannot open: %s", path, strerror(errno));
	char *buf = NULL;
	size_t len = 0, cap = 0;
	int rc = 0;
	for (;;) {
		if (len + 4096 > cap) {
			if (cap > (16u << 20)) { /* a recipe is a few KiB; refuse to read a log file by mistake */
				rc = cl_errorf(-CL_EFORMAT, "%s: larger than 16 MiB, not a recipe", path);
				break;
			}
			cap = cap ? 2 * cap : 65536;
			char *nb = realloc(buf, cap);
			if (!nb) {
				rc = cl_errorf(-ENOMEM, "%s: out of memory", path);
				break;
			}
			buf = nb;
		}
		size_t n = fread(buf + len, 1, cap - len, f);
		len += n;
		if (n == 0)
			break;
	}
	if (rc == 0 && ferror(f))
		rc = cl_errorf(-CL_EIO, "%s: read error", path);
	fclose(f);
	if (rc == 0)
		rc = cl_recipe_parse(buf, len, path, out);
	free(buf);
	return rc;
}

void cl_recipe_destroy(cl_recipe *r)
{
	if (!r)
		return;
	free(r->models);
	free(r->steps);
	free(r);
}

int cl_recipe_model_index(const cl_recipe *r, const char *name)
{
	for (int i = 0; r && name && i < r->n_models; i++)
		if (strcmp(r->models[i].name, name) == 0)
			return i;
	return -1;
}
