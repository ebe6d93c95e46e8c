/* What camera backends share with src/camera.c; never included outside src/ and drivers/camera_*.c. */
#ifndef CLAMPLESS_CAMERA_PRIVATE_H
#define CLAMPLESS_CAMERA_PRIVATE_H

#include "clampless/camera.h"

/* Every backend's private struct begins with this. */
struct cl_camera {
	const struct cl_camera_ops *ops;
	int streaming; /* kept by the cl_camera_* wrappers */
};

#ifdef HAVE_ARAVIS
extern const struct cl_camera_ops cl_camera_aravis_ops;
#endif
extern const struct cl_camera_ops cl_camera_v4l2_ops;

#endif
