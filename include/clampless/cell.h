/* The cell's fixed geometry, from the `cell` section of the configuration (config/sim.conf documents the keys).
 * Frames as DESIGN.md: W robot base, P pallet, T flange, L laser, G vacuum cup TCP, A assembly. */
#ifndef CLAMPLESS_CELL_H
#define CLAMPLESS_CELL_H

#include "clampless/config.h"
#include "clampless/pose.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_cell_geometry {
	cl_tf T_W_P;              /* pallet in robot base */
	cl_tf T_T_L;              /* laser plane frame in flange */
	cl_tf T_T_G;              /* vacuum cup TCP in flange */
	cl_tf T_W_A;              /* assembly frame in robot base */
	double pallet_size[2];    /* x, y extent of the pallet top, mm */
	double workspace_min[3];  /* box in P holding every valid measured point */
	double workspace_max[3];
} cl_cell_geometry;

/* Read section `section` ("cell"); every transform is checked to be rigid, errors name file, line and key.
 * `cell.camera_calibration` (the camera model file, calib.h) is read by its users, not here. */
int cl_cell_geometry_from_config(const cl_config *cfg, const char *section, cl_cell_geometry *out);

/* Read a transform key (16 numbers, row-major) into out; absent keeps *out. */
int cl_config_tf(const cl_config *cfg, const char *key, cl_tf *out);

#ifdef __cplusplus
}
#endif
#endif
