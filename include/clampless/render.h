/* The frame the cell's camera sees of the laser line on a simulated pallet (cellsim, tests, `clamplessctl render`).
 *
 * Model. The laser is a fan from a point emitter at L's origin, in L's z = 0 plane, centred on the direction
 * `axis_L` and `fan_deg` wide, with a Gaussian sheet profile of `beam_sigma_mm` across the plane. The renderer
 * cuts the plane with the scene's triangles (a BVH plane query), walks each cut segment in steps of one image
 * column or row (whichever the segment's image runs along), and for each step's surface point X:
 *  - lit: X within the fan, the surface facing the emitter, and no triangle between X and the emitter (shadow ray);
 *  - seen: the surface facing the camera, and no triangle between X and the camera centre (occlusion ray);
 *  - then adds to the pixels across the stripe at that step a pixel-integrated Gaussian (stripe.h) centred
 *    exactly on X's projection through the camera model (distortion included): sub-pixel truth by construction.
 *    Its width is the sheet's footprint on the surface, beam_sigma_mm / |sin(angle of surface and plane)|,
 *    projected into the image, with the optics' blur_px added in quadrature (energy kept); its peak is
 *    peak * albedo * cos(incidence) * (ref_dist_mm / distance to the emitter) (a line laser spreads in one
 *    dimension), times 1 + speckle * N(0, 1) when speckle is on.
 *  - reflections (reflection > 0): the specular ray from X to the next surface Y adds a spot there, when the
 *    camera sees Y, of `reflection` times the stripe's peak.
 * Then ambient light (level + gradient), sensor noise (Gaussian read noise + shot noise), rounding and clipping
 * to 8 bits (255 = saturation). With every noise term 0 a frame is a pure function of scene and laser pose.
 *
 * Cost: tens of thousands of rays at most, a few ms for 1600x1200 with 8 parts, most of it the per-pixel noise
 * and conversion. cl_renderer_render allocates nothing (scratch is made by _create and _set_scene); one renderer
 * is for one thread at a time. */
#ifndef CLAMPLESS_RENDER_H
#define CLAMPLESS_RENDER_H

#include "clampless/camera_model.h"
#include "clampless/pose.h"
#include "clampless/scene.h"

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

struct cl_config;

typedef struct cl_render_params {
	double axis_L[3];      /* the fan's centre direction in L (in its z = 0 plane); default (-1, 0, 0) */
	double fan_deg;        /* full fan angle, default 100 */
	double beam_sigma_mm;  /* sheet thickness, 1 sigma, default 0.2 */
	double blur_px;        /* optics' blur, 1 sigma, px, default 0.6 */
	double peak;           /* counts for a white surface lit head-on at ref_dist_mm, default 180 */
	double ref_dist_mm;    /* default 250 (the sweep's emitter height) */
	double albedo_pallet;  /* 0..1, default 0.8 */
	double albedo_parts;   /* 0..1, default 1.0 */
	double ambient;        /* counts everywhere, default 8 */
	double ambient_gu;     /* counts per column, default 0 */
	double ambient_gv;     /* counts per row, default 0 */
	double noise_sigma;    /* Gaussian read noise, counts, default 1.5 */
	double shot_gain;      /* shot-noise variance per count of signal, default 0.05 */
	double speckle;        /* relative sigma of multiplicative speckle along the stripe, default 0 (off) */
	double reflection;     /* fraction of the stripe's peak in a specular reflection, default 0 (off) */
	int exact_noise;       /* 1: independent per-pixel noise (stripe.h, ~50 ms a frame); 0 (default): drawn
				* from a table of Gaussian samples at random offsets, ~2 ms */
	uint64_t seed;         /* noise seed; each frame mixes in its frame number */
} cl_render_params;

void cl_render_params_default(cl_render_params *p);
/* Keys of group `section` (e.g. "sim.render") named as the fields; absent keys keep *p, unknown keys and
 * out-of-range values are errors naming file, line and key (docs/cellsim.md lists them). */
int cl_render_params_from_config(const struct cl_config *cfg, const char *section, cl_render_params *p);
/* Noise terms (noise_sigma, shot_gain, speckle) set to 0. */
void cl_render_params_noiseless(cl_render_params *p);

typedef struct cl_renderer cl_renderer;

/* A renderer for a camera (copied). Allocates the frame's scratch. */
int cl_renderer_create(const cl_camera_model *cam, const cl_render_params *p, cl_renderer **out);
void cl_renderer_destroy(cl_renderer *r);
/* (Re)build the scene's BVH in P (the pallet box and every part); call again whenever a part moves. */
int cl_renderer_set_scene(cl_renderer *r, const cl_scene *s);

/* Per-frame counters, for tests and diagnostics. */
typedef struct cl_render_stats {
	uint32_t triangles_cut; /* triangles the laser plane crosses */
	uint32_t samples;       /* stripe steps tried */
	uint32_t lit_seen;      /* steps drawn */
	uint32_t shadowed;      /* steps the laser does not reach (shadow ray blocked, outside the fan, back face) */
	uint32_t occluded;      /* steps the camera does not see (occlusion ray blocked, back face) */
	uint32_t reflections;   /* reflection spots drawn */
} cl_render_stats;

/* Render the frame for the laser frame T_P_L (NULL: laser off, ambient and noise only) into img (width x
 * height of the camera, `stride` bytes a row). frame_no varies the noise from frame to frame. stats may be
 * NULL. Returns 0 or -CL_EINVAL (NULL, stride < width, no scene set). */
int cl_renderer_render(cl_renderer *r, const cl_tf *T_P_L, uint64_t frame_no, uint8_t *img, size_t stride,
		       cl_render_stats *stats);

/* The camera the renderer uses. */
const cl_camera_model *cl_renderer_camera(const cl_renderer *r);

/* The laser frame in P for a flange pose: T_P_L = inv(T_W_P) * T_W_T * T_T_L. */
cl_tf cl_render_laser_pose(const cl_tf *T_W_P, const cl_tf *T_W_T, const cl_tf *T_T_L);

#ifdef __cplusplus
}
#endif
#endif
