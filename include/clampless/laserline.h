/* Sub-pixel laser-line extraction, one line crossing per column (or per row, for a rotated camera).
 *
 * Pixel convention: the centre of pixel (u, v) is at (u, v), 0-based; u is the column, v the row. A line
 * position of 10.0 means the stripe's centre is on the centre of row 10, 9.5 on the border of rows 9 and 10.
 *
 * The estimator, its bias, and the rule that picks among several peaks in a column are stated with
 * cl_laserline_extract() below (filled in by the implementation). */
#ifndef CLAMPLESS_LASERLINE_H
#define CLAMPLESS_LASERLINE_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

enum cl_line_flag {
	CL_LINE_FOUND = 1 << 0,     /* a line was found in this column; otherwise pos is NAN */
	CL_LINE_SATURATED = 1 << 1, /* the peak is clipped at full scale; centre from the plateau */
	CL_LINE_MULTI = 1 << 2,     /* more than one peak; the chosen one is by the stated rule */
	CL_LINE_BORDER = 1 << 3,    /* the stripe touches the first or last row: centre less certain */
};

/* One column's crossing. */
typedef struct cl_line_point {
	float pos;       /* sub-pixel row of the stripe's centre (column, when scanning rows); NAN if none */
	float peak;      /* peak intensity above the local background, counts */
	float width;     /* full width at half maximum, pixels */
	uint8_t quality; /* 0 (worst) .. 255 (best): contrast and shape, for weighting and thresholds */
	uint8_t flags;   /* enum cl_line_flag */
} cl_line_point;

/* A profile: one entry per column of the frame. Points are owned by the profile (see _init/_finish). */
typedef struct cl_profile {
	uint32_t n;        /* entries used: the image's width (or height when scanning rows) */
	uint32_t capacity; /* entries allocated */
	uint8_t along_rows; /* 0: entry i is column u = i, pos is v; 1: entry i is row v = i, pos is u */
	uint64_t frame_id;
	int64_t t_ns;      /* frame timestamp, host CLOCK_MONOTONIC, ns */
	cl_line_point *pts;
} cl_profile;

#ifdef __cplusplus
}
#endif
#endif
