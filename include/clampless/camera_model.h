/* The camera model: OpenCV's pinhole with distortion (k1 k2 p1 p2 k3 [k4 k5 k6]), and its pose on the pallet.
 *
 * Frames: C is the camera (x right, y down, z along the optical axis, as OpenCV), P the pallet. Pixel
 * convention as laserline.h: the centre of pixel (u, v) is at (u, v). Units mm, rad. */
#ifndef CLAMPLESS_CAMERA_MODEL_H
#define CLAMPLESS_CAMERA_MODEL_H

#include "clampless/pose.h"

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_camera_model {
	uint32_t width, height; /* pixels */
	double fx, fy, cx, cy;  /* pixels */
	double dist[8];         /* k1 k2 p1 p2 k3 k4 k5 k6, OpenCV order; unused ones 0 */
	cl_tf T_P_C;            /* camera pose on the pallet */
} cl_camera_model;

#ifdef __cplusplus
}
#endif
#endif
