/* The camera model: OpenCV's pinhole with distortion (k1 k2 p1 p2 k3 [k4 k5 k6]), and its pose on the pallet.
 *
 * Frames: C is the camera (x right, y down, z along the optical axis, as OpenCV), P the pallet. Pixel
 * convention as laserline.h: the centre of pixel (u, v) is at (u, v). Units mm, rad.
 *
 * The distortion is OpenCV's (calib3d "Detailed description"), on normalised coordinates (x, y) = (X/Z, Y/Z):
 *   r2 = x^2 + y^2, g = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
 *   x' = x g + 2 p1 x y + p2 (r2 + 2 x^2),   y' = y g + p1 (r2 + 2 y^2) + 2 p2 x y
 *   u = fx x' + cx,   v = fy y' + cy
 * so a model calibrated by OpenCV (or written by cv::FileStorage, see calib.h) is used as is.
 *
 * Undistortion inverts this by Newton's method on the 2x2 system (converged to 1e-12 in normalised
 * coordinates, ~1e-8 px, in a few steps for lenses like the cell's), not by OpenCV's fixed-point iteration,
 * whose fixed number of steps leaves a residual that grows with the distortion. Projection, undistortion, rays
 * and map lookups are pure, allocate nothing and take no lock: safe on the acquisition path (only building an
 * undistortion map allocates). */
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

/* The simulated cell's camera, shared by cellsim and the tests (config/camera_sim.yml holds the same numbers):
 * 1600x1200, 25 mm lens on 4.5 um pixels (fx = fy = 25 / 0.0045 = 5555.6 px), principal point at the image
 * centre (799.5, 599.5), a mild radial distortion (k1 = -0.06, k2 = 0.10, others 0), 1250 mm above
 * the centre of the 350 x 260 mm pallet (175, 130, 1250 in P) looking straight down, image x along the
 * pallet's x, image y along the pallet's -y. The field of view on the pallet top is 360 x 270 mm (0.225 mm per
 * pixel). The sweep's laser line runs along the pallet's y, that is along the image's columns: the extractor
 * scans rows (cl_profile.along_rows = 1, 1200 entries a profile). */
void cl_camera_model_default_cell(cl_camera_model *m);

/* 0 when the model is usable: size > 0, fx, fy > 0 and finite, cx, cy, dist finite, T_P_C a rigid transform.
 * Otherwise an error whose message names `what` (e.g. a file name) and the field. */
int cl_camera_model_check(const cl_camera_model *m, const char *what);

/* Normalised undistorted (x, y) -> distorted (xd, yd), the formula above. */
void cl_camera_distort(const cl_camera_model *m, double x, double y, double *xd, double *yd);

/* Point in C -> pixel (u, v) with distortion. -CL_ERANGE (no message: hot path) when the point is not in
 * front of the camera (Z <= 0), or lies beyond the radius where the radial polynomial stops growing (there a
 * point far outside the field would fold back into the image); uv then undefined. A pixel outside the image is
 * not an error. */
int cl_camera_project_c(const cl_camera_model *m, const double p_C[3], double uv[2]);
/* Point in P -> pixel, through T_P_C. Same returns. */
int cl_camera_project(const cl_camera_model *m, const double p_P[3], double uv[2]);

/* Pixel (u, v) -> undistorted normalised (x, y) in C (the ray through it is (x, y, 1)). -CL_ERANGE (no
 * message) when Newton does not converge: the pixel is where the distortion polynomial folds over (far outside
 * the calibrated field), or u, v are not finite. */
int cl_camera_undistort(const cl_camera_model *m, double u, double v, double xy[2]);
/* Pixel -> unit direction of its ray in C. Same returns. */
int cl_camera_ray_c(const cl_camera_model *m, double u, double v, double dir_C[3]);
/* Pixel -> its ray in P: origin (the camera centre, T_P_C's translation) and unit direction. Same returns. */
int cl_camera_ray(const cl_camera_model *m, double u, double v, double origin_P[3], double dir_P[3]);

/* A precomputed undistortion for the hot path: the correction (undistorted - distorted normalised coordinates)
 * on a grid of nodes every `step` pixels over the image, bilinearly interpolated. The interpolation error goes
 * with step^2: the step is the power of two from 16 down to 2 px predicted from the 16 px grid's error to stay
 * below 0.5e-4 px, halved until the error, checked against cl_camera_undistort() at every cell's centre and
 * edge midpoints, is below 1e-4 px. The cell's lens gets a 4 px grid (1 MB, 2e-5 px = 0.005 um on the pallet).
 * A lens that even a 2 px grid cannot follow (strong wide-angle distortion) gets a 4 px grid as the first guess
 * and one Newton step after it. Building takes a few ms to ~100 ms.
 * The map copies the intrinsics it was built from: rebuild it when they change. */
typedef struct cl_undistort_map cl_undistort_map;

int cl_undistort_map_create(const cl_camera_model *m, cl_undistort_map **out);
void cl_undistort_map_destroy(cl_undistort_map *map);
/* As cl_camera_undistort(); pixels outside [0, width-1] x [0, height-1] go through Newton. */
int cl_undistort_map_lookup(const cl_undistort_map *map, double u, double v, double xy[2]);
/* The grid step (px) chosen and the largest interpolation error seen when building (px). */
uint32_t cl_undistort_map_step(const cl_undistort_map *map);
/* The model it was built from (a copy owned by the map). */
const cl_camera_model *cl_undistort_map_camera(const cl_undistort_map *map);
double cl_undistort_map_max_err_px(const cl_undistort_map *map);

#ifdef __cplusplus
}
#endif
#endif
