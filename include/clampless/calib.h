/* Calibration: the camera model's file, the camera's intrinsics from checkerboard images, the camera's pose on
 * the pallet (T_P_C) from one image of a board lying on it, and the laser plane in the tool frame from lines on
 * flat surfaces at known heights. OpenCV (calib3d) inside; the procedures are in docs/calibration.md.
 *
 * Camera model file: OpenCV FileStorage YAML, the keys OpenCV's own calibration sample writes, so the file
 * interoperates with the tools integrators already use:
 *   image_width, image_height           integers
 *   camera_matrix                       3x3 !!opencv-matrix (fx 0 cx; 0 fy cy; 0 0 1)
 *   distortion_coefficients             4, 5 or 8 numbers (k1 k2 p1 p2 [k3 [k4 k5 k6]]), 1xN or Nx1;
 *                                       12 or 14 (thin prism, tilt) only when the extra ones are 0
 *   T_P_C                               4x4 (clampless's: the camera pose on the pallet), absent until
 *                                       `calib pallet` wrote it
 *   avg_reprojection_error              written by `calib camera` / `calib pallet`, ignored on reading
 * A missing key, a matrix of the wrong size or type, a NaN, a non-rigid T_P_C: an error that names the file and
 * the key ("cam.yml: camera_matrix: expected a 3x3 matrix, got 3x1").
 *
 * Board: a checkerboard with cols x rows INNER corners (OpenCV's patternSize) of square_mm squares; one of cols
 * and rows odd, the other even, so that its two diagonal corner squares differ in colour and its frame is
 * unambiguous. Board frame B: origin at the inner corner next to the board's BLACK corner square (the detector
 * may report either end; the order is turned round when needed), x along the `cols` direction, y along the
 * `rows` direction, z = x cross y (into the board, away from a camera that faces it). */
#ifndef CLAMPLESS_CALIB_H
#define CLAMPLESS_CALIB_H

#include "clampless/camera_model.h"
#include "clampless/image.h"
#include "clampless/pose.h"
#include "clampless/triangulate.h"

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Read a camera model file. T_P_C is required unless `pose_optional`; when absent it is set to identity.
 * Returns 1 when the file held T_P_C, 0 when not (only with pose_optional), or a negative code. */
int cl_calib_load(const char *path, cl_camera_model *out, int pose_optional);
/* Write one; with_pose = 0 leaves T_P_C out. rms_px >= 0 is written as avg_reprojection_error. */
int cl_calib_save(const char *path, const cl_camera_model *m, int with_pose, double rms_px);

typedef struct cl_calib_board {
	int cols, rows;   /* inner corners along a row, along a column */
	double square_mm; /* side of a square */
} cl_calib_board;

/* A "COLSxROWS" string ("9x6") and a square size into a board; an error naming the text when malformed. */
int cl_calib_board_parse(const char *text, double square_mm, cl_calib_board *out);

/* What is estimated besides fx fy cx cy k1 k2. The default (0) suits lenses of 12 mm and longer, like the
 * cell's 25 mm: over a narrow field the tangential terms p1 p2 trade against the principal point (with them
 * free, test_calib measures cx's standard deviation at 1.3 px on a 16 deg field) and k3 against k1 k2. */
enum cl_calib_flags {
	CL_CALIB_TANGENTIAL = 1 << 0, /* also estimate p1 p2 (decentred or tilted lens elements) */
	CL_CALIB_K3 = 1 << 1,         /* also estimate k3 */
	CL_CALIB_RATIONAL = 1 << 2,   /* also estimate k4 k5 k6 (wide-angle lenses) */
};

/* One image's outcome. */
typedef struct cl_calib_view {
	int found;     /* 1: the board was found and the view used */
	double rms_px; /* this view's reprojection RMS with the final model; NAN when not found */
	cl_tf T_C_B;   /* board pose in the camera, when found */
} cl_calib_view;

typedef struct cl_calib_result {
	double rms_px;     /* over every corner of the used views */
	int n_used;        /* views where the board was found */
	double std_fx, std_fy, std_cx, std_cy; /* the estimates' standard deviations, px (from calib3d) */
} cl_calib_result;

/* Intrinsics from n images of the board (8-bit grey; `names` for messages, may be NULL). Needs the board in at
 * least 3 images; every image where it is not found is logged with its name (cl_warn) and marked in views[i]
 * (views may be NULL). On success model's intrinsics and size are set and its T_P_C left as it was.
 * Errors: -CL_EINVAL (bad board, images of different sizes, naming the image), -CL_ENOTFOUND (board found in
 * fewer than 3 images: the message says how many and which were rejected). */
int cl_calib_camera(const cl_image *imgs, const char *const *names, int n, const cl_calib_board *board,
		    unsigned flags, cl_camera_model *model, cl_calib_view *views, cl_calib_result *res);

/* The same on image files (PGM or PNG, read with image.h); a file that does not load is an error naming it. */
int cl_calib_camera_files(const char *const *paths, int n, const cl_calib_board *board, unsigned flags,
			  cl_camera_model *model, cl_calib_view *views, cl_calib_result *res);

/* The camera's pose on the pallet from one image of the board lying on it, with T_P_B the board's frame on the
 * pallet (where its first inner corner sits and how it is turned; for a board lying face up with its x along
 * the pallet's x, B's z points down: T_P_B = rotation of 180 deg about x, then the corner's position).
 * solvePnP (IPPE for the planar start, then Levenberg-Marquardt), sets model->T_P_C and *rms_px (may be NULL)
 * to the reprojection RMS. -CL_ENOTFOUND when the board is not found in the image. */
int cl_calib_pallet(cl_camera_model *model, const cl_image *img, const cl_calib_board *board, const cl_tf *T_P_B,
		    double *rms_px);

/* One sweep's line on a flat surface: the flange pose when the frame was taken, the surface's height in P
 * (z = height_mm: 0 for the pallet top, a gauge block's height), and the line's pixels (u, v). */
typedef struct cl_laser_view {
	cl_tf T_W_T;
	double height_mm;
	const double *uv; /* 2 per point */
	uint32_t n;
} cl_laser_view;

typedef struct cl_laser_fit {
	cl_plane plane_T;    /* n . p + d = 0 in T, d <= 0 (T's origin on the negative side) */
	cl_tf T_T_L;         /* L: z = the plane's normal, y = the lines' mean direction (y . T's y >= 0), origin = the
	                      * foot of the perpendicular from T's origin (the emitter's position along the plane
	                      * is not observable from lines) */
	double rms_mm, max_mm;  /* point-to-plane residuals in T */
	uint32_t n_points;
	double spread_mm;    /* the points' standard deviation across the line direction, in the plane: the lever
	                      * arm that fixes the plane's tilt about the line */
	int weak;            /* 1: the poses are too alike to constrain the plane (spread_mm < 10 mm) */
} cl_laser_fit;

/* Least-squares plane through every view's points carried into T: each pixel's ray (cam, T_P_C) cut with
 * z = height_mm in P, then T_T_W = (T_P_W * T_W_T)^-1. Needs n_views >= 3 (-CL_EINVAL otherwise). When the
 * poses are too alike it still fits, sets weak = 1 and logs a warning saying so. */
int cl_calib_laser(const cl_camera_model *cam, const cl_tf *T_P_W, const cl_laser_view *views, int n_views,
		   cl_laser_fit *out);

#ifdef __cplusplus
}
#endif
#endif
