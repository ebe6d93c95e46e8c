/* Triangulation: a laser-line profile, the camera and the laser plane at the frame's time -> 3D points in P.
 *
 * Each profile entry's pixel (u = index, v = pos; swapped when the profile runs along rows) is undistorted to
 * its ray in P (camera_model.h) and cut with the laser plane. A point is kept when the line was found, its
 * coordinates are finite, the ray meets the plane in front of the camera at no less than a grazing-angle
 * limit, and the point lies inside the workspace box; every other entry is counted by why it was dropped.
 * The laser plane in P for a frame is T_P_W * T_W_T(t) * T_T_L's z = 0 plane (cl_plane_from_tf()).
 *
 * Nothing here allocates or locks: cl_triangulate_profile() runs on the acquisition thread, writing straight
 * into a ring-buffer slot (ringbuf.h) if the caller wishes. */
#ifndef CLAMPLESS_TRIANGULATE_H
#define CLAMPLESS_TRIANGULATE_H

#include "clampless/camera_model.h"
#include "clampless/laserline.h"
#include "clampless/pose.h"

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

struct cl_config;

/* The plane n . p + d = 0, n unit, in the frame the caller says (P for triangulation). */
typedef struct cl_plane {
	double n[3];
	double d; /* mm */
} cl_plane;

/* The z = 0 plane of frame L given T_X_L: normal = L's z axis in X, through L's origin. */
cl_plane cl_plane_from_tf(const cl_tf *T_X_L);

/* One measured point. 16 bytes. */
typedef struct cl_point3 {
	float x, y, z;   /* mm, in P */
	uint16_t col;    /* the profile index it came from: image column u (row v when along_rows) */
	uint8_t quality; /* 0..255: the line point's quality, scaled down for rays near the grazing limit */
	uint8_t flags;   /* the line point's cl_line_flag bits */
} cl_point3;

/* Why entries were dropped, per profile. */
typedef struct cl_tri_counts {
	uint32_t no_line;  /* CL_LINE_FOUND not set, or quality below min_quality */
	uint32_t invalid;  /* NaN/inf position, or a pixel that does not undistort */
	uint32_t grazing;  /* ray meets the plane at less than min_angle_deg, or behind the camera */
	uint32_t outside;  /* outside the workspace box */
} cl_tri_counts;

/* A triangulated profile; fixed-size so that it fits a ring-buffer slot. Allocate cl_profile3d_size(cap)
 * bytes (e.g. as the ring's slot size) and set capacity = cap before the first use. */
typedef struct cl_profile3d {
	uint64_t frame_id;   /* the source profile's */
	int64_t t_ns;        /* the source profile's timestamp, host CLOCK_MONOTONIC */
	uint32_t n;          /* points kept, pts[0 .. n) in profile order */
	uint32_t capacity;   /* points pts[] can hold */
	uint32_t n_in;       /* entries in the source profile */
	cl_tri_counts dropped;
	cl_plane laser_P;    /* the plane used */
	cl_point3 pts[];
} cl_profile3d;

/* Bytes for a cl_profile3d holding `capacity` points. */
static inline size_t cl_profile3d_size(uint32_t capacity)
{
	return sizeof(cl_profile3d) + (size_t)capacity * sizeof(cl_point3);
}

typedef struct cl_triangulate_params {
	double min_angle_deg; /* rays meeting the laser plane at less than this are dropped (grazing); default 10 */
	double ws_min[3];     /* workspace box in P, mm; default: unbounded */
	double ws_max[3];
	uint8_t min_quality;  /* line points below this quality are dropped; default 16 (lopsided) */
	/* Optional: the camera's precomputed undistortion (camera_model.h), 3x faster than Newton per point and
	 * within 1e-4 px of it. It must have been built from the same intrinsics (checked: -CL_EINVAL). Not owned.
	 * NULL (the default): Newton per point. */
	const cl_undistort_map *map;
} cl_triangulate_params;

void cl_triangulate_params_default(cl_triangulate_params *p);
/* Reads cell.workspace_min, cell.workspace_max (3 numbers each, mm) and triangulate.min_angle_deg,
 * triangulate.min_quality; absent keys keep *p's values. Errors name file, line and key. */
int cl_triangulate_params_from_config(const struct cl_config *cfg, cl_triangulate_params *p);

/* One pixel -> the point where its ray meets the plane (in the plane's frame, which must be P's, the frame of
 * cam->T_P_C). *sin_angle (may be NULL) gets the sine of the angle between ray and plane. -CL_ERANGE (no
 * message) when the pixel does not undistort, the ray is parallel to the plane or meets it behind the camera. */
int cl_triangulate_pixel(const cl_camera_model *cam, const cl_plane *laser_P, double u, double v, double p_P[3],
			 double *sin_angle);

/* Which way the laser line runs in the image, so that the extractor can be set up to cross it: cuts the plane
 * with the surface z = z_P in P, projects a stretch of that line around where it is nearest the optical axis,
 * and returns 1 when it runs more along the image's columns than its rows (scan rows: cl_profile.along_rows =
 * 1, laserline's params.along_rows), 0 when along the rows (scan columns), or -CL_ERANGE (with a message) when
 * the line is not in front of the camera or the plane is parallel to the surface. The simulated cell's sweep
 * gives 1. */
int cl_triangulate_scan_rows(const cl_camera_model *cam, const cl_plane *laser_P, double z_P);

/* The whole profile, into *out (out->capacity >= in->n, else -CL_ERANGE with a message). Returns the number of
 * points kept (out->n), or a negative code for bad arguments (-CL_EINVAL also for a laser plane with a NaN or a
 * zero normal; a normal that is not unit is normalised). Fills frame_id, t_ns, n_in, dropped, laser_P. */
int cl_triangulate_profile(const cl_camera_model *cam, const cl_triangulate_params *params,
			   const cl_plane *laser_P, const cl_profile *in, cl_profile3d *out);

/* How well a sweep's profiles cover it: the laser plane moves with the flange by translation along the sweep, so
 * each profile's plane says how far the sweep had come when its frame was taken. A camera that delivers fewer
 * frames than its rate (a loaded link, lost frames) leaves stretches of the pallet unseen, which split parts into
 * pieces the matcher may fit wrongly: the daemon rescans slower. No allocation: the acquisition's profiles are
 * added one by one, in time order. */
typedef struct cl_sweep_cover {
	double o[3], u[3]; /* a point on the sweep's line and its unit direction, in the planes' frame */
	double length;     /* the sweep's travel, mm */
	double first, last; /* where the first and the last profile were along the sweep, mm (from any origin) */
	double max_gap;    /* the largest travel between two consecutive profiles, mm */
	uint64_t n;        /* profiles added */
} cl_sweep_cover;

/* A sweep from start to end (3 numbers each, the flange's positions in the planes' frame). */
void cl_sweep_cover_init(cl_sweep_cover *c, const double start[3], const double end[3]);

/* One more profile's laser plane (add only profiles that saw the line: one that saw nothing covers nothing). A
 * plane parallel to the sweep (it cannot sweep anything) is ignored. */
void cl_sweep_cover_add(cl_sweep_cover *c, const cl_plane *laser);

/* The longest stretch of the sweep between two consecutive profiles, mm (0 with fewer than two). Its ends are
 * not judged: there the line may fall off the pallet, and frames that stop early are the camera's fault, which
 * the daemon tells by their times. */
double cl_sweep_cover_gap(const cl_sweep_cover *c);

#ifdef __cplusplus
}
#endif
#endif
