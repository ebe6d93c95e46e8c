/* Sub-pixel laser-line extraction, one line crossing per column (or per row, for a rotated camera).
 *
 * Pixel convention: the centre of pixel (u, v) is at (u, v), 0-based; u is the column, v the row. A line
 * position of 10.0 means the stripe's centre is on the centre of row 10, 9.5 on the border of rows 9 and 10.
 *
 * How a column is read (docs/laserline.md has the evidence behind each choice):
 *  1. Locate: one row-major pass over the frame keeps, per column, the maximum of every block of 16 rows
 *     (32, 64.. for frames over 4080 rows), the brightest block and the brightest block not next to it.
 *     Nothing but a max per pixel; the block maxima live on the stack, in strips of columns (64 KiB).
 *  2. Measure, in a window of +-max_half_width rows around the column's brightest pixel: the background is a
 *     straight line through the mean of 3 pixels at each end of the window (the lower end alone when the two
 *     differ by more than 8 + 0.15 * contrast counts, e.g. a reflection at one end); the stripe is the run of
 *     pixels around the peak more than threshold_frac * peak above it. A line needs a [1 2 1]/4-smoothed
 *     peak at least min_contrast counts above the background and a full width at half maximum in
 *     [min_width, max_width]; otherwise the column has no line (pos = NAN, flags 0).
 *  3. Estimator (params.estimator; default CL_LASERLINE_GAUSSFIT): a weighted least-squares Gaussian
 *     (parabola through ln intensity, weights intensity^2) over that run. Bias, measured on noise-free
 *     pixel-integrated Gaussian stripes swept through every sub-pixel phase (tools/bench/bench_laserline.c):
 *     at most 0.005 px at sigma 1 px, 0.006 px at sigma 1.5 and 2, 0.008 px at sigma 3, 0.011 px at
 *     sigma 4.25 (FWHM 10 px). It also has the lowest noise of the six estimators at these widths (bench
 *     lines laserline.*.rms_px). Saturated peaks use the centre of gravity of the run (a clipped plateau
 *     stays symmetric), flagged SATURATED; a stripe cut by the first or last row uses the fit over its visible
 *     part, flagged BORDER.
 *  4. Several peaks (reflections on shiny parts): when the second brightest block (or a block next to the
 *     brightest, outside the stripe's run) holds a pixel at least max(min_contrast, multi_ratio * peak)
 *     above the background, every peak of the column is measured (peaks closer than max_half_width rows count
 *     as one, the brighter). The rule: take the peak nearest to the line predicted from the neighbours, by
 *     linear interpolation between the nearest found column on the left (unambiguous or already resolved)
 *     and the nearest unambiguous column on the right in the same strip of columns; from one side when only
 *     one exists; the brightest peak when none does. Such columns carry CL_LINE_MULTI and half the quality.
 *  Quality: 255 * min(1, smoothed contrast / (4 min_contrast)) * symmetry of the half-maximum crossings about
 *  the centre, times 0.75 when saturated, 0.5 at a border, 0.5 with several peaks.
 *
 * cl_laserline_extract() allocates nothing, takes no lock and does not log: it runs on the acquisition path. */
#ifndef CLAMPLESS_LASERLINE_H
#define CLAMPLESS_LASERLINE_H

#include <stddef.h>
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

/* Allocate room for `capacity` entries (the camera's width, or height when scanning rows); n = 0.
 * Returns 0, -CL_EINVAL (NULL, capacity 0) or -ENOMEM. */
int cl_profile_init(cl_profile *p, uint32_t capacity);
/* Free the entries; the struct is left zeroed. NULL and a zeroed profile are no-ops. */
void cl_profile_finish(cl_profile *p);
/* Number of entries with CL_LINE_FOUND. */
uint32_t cl_profile_count(const cl_profile *p);

/* Sub-pixel estimators, for comparison; CL_LASERLINE_GAUSSFIT is the default (see above). */
enum cl_laserline_estimator {
	CL_LASERLINE_COG = 0,     /* centre of gravity of (y - threshold) over the run */
	CL_LASERLINE_GAUSS3,      /* 3-point Gaussian (log-parabola through the peak and its neighbours) */
	CL_LASERLINE_PARABOLA3,   /* 3-point parabola */
	CL_LASERLINE_GAUSSFIT,    /* weighted least-squares log-parabola over the thresholded run */
	CL_LASERLINE_BLAIS_RIOUX, /* zero crossing of the 4th-order derivative filter (Blais & Rioux 1986) */
	CL_LASERLINE_DOG,         /* zero crossing of the derivative-of-Gaussian matched to the width (Steger) */
	CL_LASERLINE_N_ESTIMATORS
};

/* Name of an estimator as in the config file ("cog", "gauss3", "parabola3", "gaussfit", "blais_rioux",
 * "dog"); "?" when out of range. */
const char *cl_laserline_estimator_name(int estimator);

typedef struct cl_laserline_params {
	uint8_t along_rows;      /* 0: one crossing per column (default); 1: per row (a camera turned 90 deg) */
	int estimator;           /* enum cl_laserline_estimator, default CL_LASERLINE_GAUSSFIT */
	double min_contrast;     /* counts above the background for a line (smoothed peak), default 25: no false
				  * line up to noise sigma ~6 counts; keep it >= 4x the sensor's noise sigma */
	double threshold_frac;   /* run threshold, fraction of the peak above background, default 0.2 */
	uint32_t max_half_width; /* window half size, rows; must hold the stripe and some background, default 16 */
	double min_width;        /* FWHM limits, px: narrower is a noise spike, wider is not a laser; 1.2 .. 16 */
	double max_width;
	double multi_ratio;      /* a second peak counts when at least this fraction of the first, default 0.25 */
	uint32_t saturation;     /* pixel value counted as clipped, default 255 */
} cl_laserline_params;

/* The defaults above. */
cl_laserline_params cl_laserline_params_default(void);

/* Read group `section` (e.g. "laserline") of a configuration, keys named as the fields above ("estimator" by
 * name); absent keys keep the defaults, unknown keys and out-of-range values are errors naming file, line and
 * key. `cfg` is a `cl_config *` (clampless/config.h). */
struct cl_config;
int cl_laserline_params_from_config(const struct cl_config *cfg, const char *section, cl_laserline_params *out);

/* Check the parameters; -CL_EINVAL with the field named when one is out of range. */
int cl_laserline_params_check(const cl_laserline_params *p);

/* Extract the line from an 8-bit mono image (row-major, `stride` bytes between rows' starts). Writes
 * out->n = width (or height when p->along_rows) entries and sets out->along_rows; out->frame_id and
 * out->t_ns are left for the caller. Returns the number of entries with a line (>= 0), or -CL_EINVAL
 * (NULL, zero size, stride < width, bad params) / -CL_ERANGE (out->capacity too small). */
int cl_laserline_extract(const cl_laserline_params *p, const uint8_t *img, uint32_t width, uint32_t height,
			 size_t stride, cl_profile *out);

#ifdef __cplusplus
}
#endif
#endif
