#include "clampless/cell.h"

#include "clampless/error.h"

#include <stdio.h>

int cl_config_tf(const cl_config *cfg, const char *key, cl_tf *out)
{
	double m[16];
	if (!cl_config_has(cfg, key))
		return 0;
	int rc = cl_config_doubles(cfg, key, m, 16);
	if (rc < 0)
		return rc;
	char what[256];
	snprintf(what, sizeof what, "%s: %s", cl_config_name(cfg), key);
	return cl_tf_from_m16(m, what, out);
}

int cl_cell_geometry_from_config(const cl_config *cfg, const char *section, cl_cell_geometry *out)
{
	static const char *const known[] = { "T_W_P", "T_T_L", "T_T_G", "T_W_A", "pallet_size",
					      "workspace_min", "workspace_max", "camera_calibration", NULL };
	const char *sec = section ? section : "cell";
	int rc = cl_config_check_keys(cfg, sec, known);
	if (rc < 0)
		return rc;
	cl_cell_geometry g = {
		.T_W_P = cl_tf_identity(), .T_T_L = cl_tf_identity(), .T_T_G = cl_tf_identity(), .T_W_A = cl_tf_identity(),
		.pallet_size = { 350, 260 }, .workspace_min = { -10, -10, -5 }, .workspace_max = { 360, 270, 150 },
	};
	static const char *const required[] = { "T_W_P", "T_T_L", "T_T_G", "T_W_A" };
	cl_tf *dst[] = { &g.T_W_P, &g.T_T_L, &g.T_T_G, &g.T_W_A };
	char key[128];
	for (int i = 0; i < 4; i++) {
		snprintf(key, sizeof key, "%s.%s", sec, required[i]);
		if ((rc = cl_config_require(cfg, key)) < 0 || (rc = cl_config_tf(cfg, key, dst[i])) < 0)
			return rc;
	}
	snprintf(key, sizeof key, "%s.pallet_size", sec);
	if ((rc = cl_config_doubles(cfg, key, g.pallet_size, 2)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.workspace_min", sec);
	if ((rc = cl_config_doubles(cfg, key, g.workspace_min, 3)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.workspace_max", sec);
	if ((rc = cl_config_doubles(cfg, key, g.workspace_max, 3)) < 0)
		return rc;
	for (int i = 0; i < 3; i++)
		if (!(g.workspace_min[i] < g.workspace_max[i]))
			return cl_errorf(-CL_ERANGE, "%s: %s.workspace_min must be below workspace_max on every axis",
					 cl_config_name(cfg), sec);
	if (!(g.pallet_size[0] > 0 && g.pallet_size[1] > 0))
		return cl_errorf(-CL_ERANGE, "%s: %s.pallet_size must be positive", cl_config_name(cfg), sec);
	*out = g;
	return 0;
}
