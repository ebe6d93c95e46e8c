/* Pictures for people: the pallet's scan seen from above with the parts found on it, and a camera frame with
 * its extracted laser line. Drawn with OpenCV; used by `clamplessctl view` and `clamplessctl frame`, offline
 * from files as well as from the daemon's last scan.
 *
 * Top view: x to the right, y up, in the pallet frame P (mm). Each pixel shows the highest point that falls in
 * it, coloured by height (turbo colour map, low = blue, high = red); pallet points are dark grey, pixels without
 * points black. The pallet's level is the most common height within 5 mm of z = 0 (so a pallet measured a
 * little off z = 0 is still the pallet); "above the pallet" is above that level + pallet_eps_mm. Gaps between
 * sweep profiles narrower than fill_mm are filled from their neighbours. Each detected part's model silhouette
 * is outlined at its pose (green: confident, yellow: confidence below 0.5, orange: ambiguous, i.e. not picked)
 * with its name and confidence and its model x/y axes; blobs rising min_blob_height_mm above the pallet that no
 * outline covers (rejected or unknown clusters) get a red box and "?". A strip at the bottom gives the colour scale and the counts. */
#ifndef CLAMPLESS_VIEW_H
#define CLAMPLESS_VIEW_H

#include "clampless/laserline.h"
#include "clampless/mesh.h"
#include "clampless/pose.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* A colour picture: 3 bytes a pixel in B, G, R order, rows top first, stride 3 * width. */
typedef struct cl_view_image {
	uint32_t width, height;
	uint8_t *data; /* owned (malloc); cl_view_image_finish frees */
} cl_view_image;

void cl_view_image_finish(cl_view_image *img);
/* Write a PNG; -CL_EIO naming the path when it cannot be written. */
int cl_view_save_png(const char *path, const cl_view_image *img);

/* One detection to draw. */
typedef struct cl_view_part {
	char name[64];
	cl_tf T_P_M;
	double confidence;
	bool ambiguous;
	char file[512];      /* the model's file, when the detections say (may be "") */
	const cl_mesh *mesh; /* the model in M, mm; NULL: a cross and the label only */
} cl_view_part;

typedef struct cl_view_params {
	double mm_per_px;       /* default 0.5 (grows when the picture would exceed max_side px) */
	double margin_mm;       /* around the extent of the cloud and parts; default 10 */
	double x_min, y_min, x_max, y_max; /* region in P, mm; all 0: the extent */
	double z_min, z_max;    /* colour range, mm; equal: from pallet_eps_mm to the 99.5th percentile */
	double pallet_eps_mm;   /* default 0.5 */
	double fill_mm;         /* gaps up to this wide are filled; default 4 */
	double min_blob_mm2;    /* uncovered blobs smaller than this are not marked; default 30 */
	double min_blob_height_mm; /* only what rises this far above the pallet can be a blob; default 2 */
	uint32_t max_side;      /* default 4000 px */
} cl_view_params;

void cl_view_params_default(cl_view_params *p);

/* What was drawn, and where: pixel (u, v) of the map (v < map_height) has its centre at
 * x = x_min + (u + 0.5) * mm_per_px, y = y_max - (v + 0.5) * mm_per_px. */
typedef struct cl_view_info {
	double mm_per_px, x_min, y_max, z_min, z_max;
	double pallet_z;       /* the pallet's measured level, mm (0 when it could not be told) */
	uint32_t map_height;   /* rows of the map; the legend strip follows */
	int unknown_marked;    /* uncovered blobs marked */
	size_t points_drawn;
} cl_view_info;

/* Render the top view. `parts` may be NULL when n_parts is 0. *out is allocated here. Errors: -CL_EINVAL (NULL
 * cloud or out, bad params), -CL_EEMPTY (no finite point and no part: nothing to frame), -ENOMEM. */
int cl_view_top(const cl_cloud *cloud, const cl_view_part *parts, size_t n_parts, const cl_view_params *p,
		cl_view_image *out, cl_view_info *info);

/* Parse detections JSON: the `clamplessctl match` format (cl_match_result_json) or the daemon's `detections`
 * reply: {"detections":[{"model":NAME, "T_P_M":[16 numbers, row-major], "confidence":C, "ambiguous":B,
 * "file":PATH?}...], "unknown_clusters":N}. *parts is malloc'd (free()), mesh NULL. Returns the count or a
 * negative error naming `name` and the field. unknown_clusters may be NULL. */
int cl_view_parts_parse(const char *text, size_t len, const char *name, cl_view_part **parts, int *unknown_clusters);

/* The frame picture: the 8-bit frame in grey, the line's sub-pixel centres drawn on it (green; yellow where
 * saturated, cyan where several peaks were seen), and every column without a line marked by a red tick at the
 * top and bottom edges (rows, for a profile along_rows). `prof` has an entry per column (row); may be NULL. */
int cl_view_frame(const uint8_t *pixels, uint32_t width, uint32_t height, size_t stride, const cl_profile *prof,
		  cl_view_image *out);

/* Colours, B G R, for tests and documents. */
#define CL_VIEW_LINE_B 0
#define CL_VIEW_LINE_G 255
#define CL_VIEW_LINE_R 0
#define CL_VIEW_NOLINE_B 0
#define CL_VIEW_NOLINE_G 0
#define CL_VIEW_NOLINE_R 255
#define CL_VIEW_TICK_PX 6 /* height of a no-line tick */

#ifdef __cplusplus
}
#endif
#endif
