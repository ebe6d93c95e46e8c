#include "clampless/config.h"

#include "clampless/error.h"

#include <libconfig.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#include <errno.h>

struct cl_config {
	config_t cfg;
	char name[256];
};

static int finish_parse(cl_config *c, int ok)
{
	if (ok == CONFIG_TRUE)
		return 0;
	int rc = cl_errorf(-CL_EFORMAT, "%s:%d: %s", c->name, config_error_line(&c->cfg),
			   config_error_text(&c->cfg) ? config_error_text(&c->cfg) : "syntax error");
	return rc;
}

static int create(const char *name, cl_config **out)
{
	cl_config *c = calloc(1, sizeof *c);
	if (!c)
		return cl_errorf(-ENOMEM, "out of memory");
	config_init(&c->cfg);
	snprintf(c->name, sizeof c->name, "%s", name ? name : "(config)");
	*out = c;
	return 0;
}

int cl_config_load(const char *path, cl_config **out)
{
	if (!path || !out)
		return cl_errorf(-CL_EINVAL, "config: no file given");
	*out = NULL;
	FILE *f = fopen(path, "r");
	if (!f)
		return cl_errorf(-CL_ENOTFOUND, "%s: cannot open: %s", path, strerror(errno));
	cl_config *c = NULL;
	int rc = create(path, &c);
	if (rc == 0) {
		rc = finish_parse(c, config_read(&c->cfg, f));
		if (rc < 0)
			cl_config_destroy(c);
		else
			*out = c;
	}
	fclose(f);
	return rc;
}

int cl_config_parse(const char *text, const char *name, cl_config **out)
{
	if (!text || !out)
		return cl_errorf(-CL_EINVAL, "config: no text given");
	*out = NULL;
	cl_config *c = NULL;
	int rc = create(name, &c);
	if (rc < 0)
		return rc;
	rc = finish_parse(c, config_read_string(&c->cfg, text));
	if (rc < 0)
		cl_config_destroy(c);
	else
		*out = c;
	return rc;
}

void cl_config_destroy(cl_config *cfg)
{
	if (!cfg)
		return;
	config_destroy(&cfg->cfg);
	free(cfg);
}

const char *cl_config_name(const cl_config *cfg)
{
	return cfg ? cfg->name : "(config)";
}

int cl_config_resolve_path(const cl_config *cfg, const char *rel, char *out, size_t out_size)
{
	if (!rel || !out || out_size == 0)
		return cl_errorf(-CL_EINVAL, "config: bad path argument");
	const char *slash = cfg ? strrchr(cfg->name, '/') : NULL;
	int n;
	if (rel[0] == '/' || !slash)
		n = snprintf(out, out_size, "%s", rel);
	else
		n = snprintf(out, out_size, "%.*s/%s", (int)(slash - cfg->name), cfg->name, rel);
	if (n < 0 || (size_t)n >= out_size)
		return cl_errorf(-CL_ERANGE, "%s: path too long: %s", cl_config_name(cfg), rel);
	return 0;
}

static config_setting_t *lookup(const cl_config *cfg, const char *key)
{
	if (!cfg || !key)
		return NULL;
	return config_lookup((config_t *)&cfg->cfg, key);
}

static int line_of(const config_setting_t *s)
{
	return s ? config_setting_source_line(s) : 0;
}

static int bad(const cl_config *cfg, const config_setting_t *s, const char *key, const char *what)
{
	return cl_errorf(-CL_EFORMAT, "%s:%d: %s: %s", cfg->name, line_of(s), key, what);
}

bool cl_config_has(const cl_config *cfg, const char *key)
{
	return lookup(cfg, key) != NULL;
}

int cl_config_require(const cl_config *cfg, const char *key)
{
	if (lookup(cfg, key))
		return 0;
	return cl_errorf(-CL_ENOTFOUND, "%s: missing required key %s", cl_config_name(cfg), key);
}

static int number_of(const config_setting_t *s, double *v)
{
	switch (config_setting_type(s)) {
	case CONFIG_TYPE_INT:
		*v = (double)config_setting_get_int(s);
		return 0;
	case CONFIG_TYPE_INT64:
		*v = (double)config_setting_get_int64(s);
		return 0;
	case CONFIG_TYPE_FLOAT:
		*v = config_setting_get_float(s);
		return 0;
	default:
		return -1;
	}
}

int cl_config_int(const cl_config *cfg, const char *key, long long def, long long min, long long max,
		  long long *out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "config: NULL out for %s", key ? key : "?");
	config_setting_t *s = lookup(cfg, key);
	if (!s) {
		*out = def;
		return 0;
	}
	char what[160];
	int t = config_setting_type(s);
	if (t != CONFIG_TYPE_INT && t != CONFIG_TYPE_INT64) {
		snprintf(what, sizeof what, "expected an integer in [%lld, %lld]", min, max);
		return bad(cfg, s, key, what);
	}
	long long v = config_setting_get_int64(s);
	if (t == CONFIG_TYPE_INT)
		v = config_setting_get_int(s);
	if (v < min || v > max) {
		snprintf(what, sizeof what, "%lld is outside [%lld, %lld]", v, min, max);
		return bad(cfg, s, key, what);
	}
	*out = v;
	return 0;
}

int cl_config_double(const cl_config *cfg, const char *key, double def, double min, double max, double *out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "config: NULL out for %s", key ? key : "?");
	config_setting_t *s = lookup(cfg, key);
	if (!s) {
		*out = def;
		return 0;
	}
	char what[160];
	double v;
	if (number_of(s, &v) < 0 || !isfinite(v)) {
		snprintf(what, sizeof what, "expected a finite number in [%g, %g]", min, max);
		return bad(cfg, s, key, what);
	}
	if (v < min || v > max) {
		snprintf(what, sizeof what, "%g is outside [%g, %g]", v, min, max);
		return bad(cfg, s, key, what);
	}
	*out = v;
	return 0;
}

int cl_config_bool(const cl_config *cfg, const char *key, bool def, bool *out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "config: NULL out for %s", key ? key : "?");
	config_setting_t *s = lookup(cfg, key);
	if (!s) {
		*out = def;
		return 0;
	}
	if (config_setting_type(s) != CONFIG_TYPE_BOOL)
		return bad(cfg, s, key, "expected true or false");
	*out = config_setting_get_bool(s) != 0;
	return 0;
}

int cl_config_string(const cl_config *cfg, const char *key, const char *def, const char **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "config: NULL out for %s", key ? key : "?");
	config_setting_t *s = lookup(cfg, key);
	if (!s) {
		*out = def;
		return 0;
	}
	if (config_setting_type(s) != CONFIG_TYPE_STRING)
		return bad(cfg, s, key, "expected a string in double quotes");
	*out = config_setting_get_string(s);
	return 0;
}

int cl_config_enum(const cl_config *cfg, const char *key, const char *const *choices, int def, int *out)
{
	const char *v = NULL;
	int rc = cl_config_string(cfg, key, NULL, &v);
	if (rc < 0)
		return rc;
	if (!v) {
		*out = def;
		return 0;
	}
	char what[256];
	int n = snprintf(what, sizeof what, "\"%s\" is not one of", v);
	for (int i = 0; choices[i]; i++) {
		if (strcmp(v, choices[i]) == 0) {
			*out = i;
			return 0;
		}
		if (n > 0 && (size_t)n < sizeof what)
			n += snprintf(what + n, sizeof what - (size_t)n, " \"%s\"", choices[i]);
	}
	return bad(cfg, lookup(cfg, key), key, what);
}

int cl_config_doubles(const cl_config *cfg, const char *key, double *out, int n)
{
	config_setting_t *s = lookup(cfg, key);
	if (!s)
		return 0;
	char what[128];
	if (!config_setting_is_aggregate(s) || config_setting_length(s) != n) {
		snprintf(what, sizeof what, "expected a list of %d numbers", n);
		return bad(cfg, s, key, what);
	}
	for (int i = 0; i < n; i++) {
		double v;
		config_setting_t *e = config_setting_get_elem(s, (unsigned)i);
		if (number_of(e, &v) < 0 || !isfinite(v)) {
			snprintf(what, sizeof what, "element %d is not a finite number", i);
			return bad(cfg, e, key, what);
		}
		out[i] = v;
	}
	return 0;
}

int cl_config_check_keys(const cl_config *cfg, const char *section, const char *const *known)
{
	if (!cfg)
		return cl_errorf(-CL_EINVAL, "config: NULL");
	config_setting_t *g = (section && *section) ? lookup(cfg, section) : config_root_setting(&cfg->cfg);
	if (!g)
		return 0;
	if (!config_setting_is_group(g))
		return bad(cfg, g, section, "expected a group { ... }");
	for (int i = 0; i < config_setting_length(g); i++) {
		config_setting_t *m = config_setting_get_elem(g, (unsigned)i);
		const char *name = config_setting_name(m);
		bool ok = false;
		for (int k = 0; known[k] && !ok; k++)
			ok = strcmp(known[k], name) == 0;
		if (!ok)
			return cl_errorf(-CL_EFORMAT, "%s:%d: %s%s%s: unknown key", cfg->name, line_of(m),
					 section && *section ? section : "", section && *section ? "." : "", name);
	}
	return 0;
}

/* The value's type as libconfig would read it: integer, float, boolean, else string. */
static int value_type(const char *v, long long *i, double *d)
{
	char *end;
	errno = 0;
	*i = strtoll(v, &end, 0);
	if (*v && !*end && errno == 0)
		return CONFIG_TYPE_INT64;
	*d = strtod(v, &end);
	if (*v && !*end && isfinite(*d))
		return CONFIG_TYPE_FLOAT;
	if (!strcmp(v, "true") || !strcmp(v, "false"))
		return CONFIG_TYPE_BOOL;
	return CONFIG_TYPE_STRING;
}

int cl_config_override(cl_config *cfg, const char *assignment)
{
	if (!cfg || !assignment)
		return cl_errorf(-CL_EINVAL, "config: no override given");
	const char *eq = strchr(assignment, '=');
	if (!eq || eq == assignment || (size_t)(eq - assignment) >= 256)
		return cl_errorf(-CL_EINVAL, "override '%s': expected key=value", assignment);
	char key[256], val[512];
	snprintf(key, sizeof key, "%.*s", (int)(eq - assignment), assignment);
	snprintf(val, sizeof val, "%s", eq + 1);
	size_t vl = strlen(val);
	bool quoted = vl >= 2 && val[0] == '"' && val[vl - 1] == '"';
	if (quoted) {
		memmove(val, val + 1, vl - 2);
		val[vl - 2] = 0;
	}
	long long iv = 0;
	double dv = 0;
	int type = quoted ? CONFIG_TYPE_STRING : value_type(val, &iv, &dv);
	config_setting_t *s = config_lookup(&cfg->cfg, key);
	if (!s) {
		/* create the groups down to the key */
		config_setting_t *g = config_root_setting(&cfg->cfg);
		char *part = key, *dot;
		while ((dot = strchr(part, '.'))) {
			*dot = 0;
			config_setting_t *next = config_setting_get_member(g, part);
			if (!next)
				next = config_setting_add(g, part, CONFIG_TYPE_GROUP);
			if (!next || !config_setting_is_group(next))
				return cl_errorf(-CL_EINVAL, "override '%s': %s is not a group", assignment, part);
			*dot = '.';
			g = next;
			part = dot + 1;
		}
		s = config_setting_add(g, part, type);
		if (!s)
			return cl_errorf(-CL_EINVAL, "override '%s': bad key", assignment);
	}
	int ok = CONFIG_FALSE;
	switch (config_setting_type(s)) {
	case CONFIG_TYPE_INT:
		if (type == CONFIG_TYPE_INT64 && iv >= INT32_MIN && iv <= INT32_MAX)
			ok = config_setting_set_int(s, (int)iv);
		break;
	case CONFIG_TYPE_INT64:
		if (type == CONFIG_TYPE_INT64)
			ok = config_setting_set_int64(s, iv);
		break;
	case CONFIG_TYPE_FLOAT:
		if (type == CONFIG_TYPE_INT64)
			ok = config_setting_set_float(s, (double)iv);
		else if (type == CONFIG_TYPE_FLOAT)
			ok = config_setting_set_float(s, dv);
		break;
	case CONFIG_TYPE_BOOL:
		if (type == CONFIG_TYPE_BOOL)
			ok = config_setting_set_bool(s, !strcmp(val, "true"));
		break;
	case CONFIG_TYPE_STRING:
		ok = config_setting_set_string(s, val);
		break;
	default:
		break;
	}
	if (ok != CONFIG_TRUE)
		return cl_errorf(-CL_EFORMAT, "override '%s': value does not fit the key's type", assignment);
	return 0;
}
