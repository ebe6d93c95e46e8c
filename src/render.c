#include "clampless/render.h"

#include "clampless/bvh.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/stripe.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define EPS_MM 0.002       /* shadow / occlusion rays start and stop this far from the surface point */
#define PIECE_PX 4.0       /* a cut segment is walked in pieces at most this long in the image */
#define MIN_SIN 0.02       /* the sheet's footprint is capped where the surface is nearly in the plane */
#define NOISE_TABLE (1u << 18)
#define SPLAT_REACH(sigma) (5 * (sigma) + 2) /* what cl_stripe_add_gaussian touches, and a pixel more */

struct cl_renderer {
	cl_camera_model cam;
	cl_render_params p;
	cl_bvh *bvh;
	int32_t *owner;   /* per triangle: -1 pallet, else part index */
	float *normals;   /* per triangle, unit, outward */
	uint32_t n_tris;
	uint32_t *cut;    /* plane query result, n_tris entries */
	float *acc;       /* the stripe light in float counts, width x height; 0 outside [row_lo, row_hi] */
	int32_t *row_lo, *row_hi; /* per row, the columns the stripes touched this frame (lo > hi: none) */
	float *gauss;     /* NOISE_TABLE samples of N(0, 1) for the fast noise */
	int has_scene;
};

void cl_render_params_default(cl_render_params *p)
{
	*p = (cl_render_params){
		.axis_L = { -1, 0, 0 },
		.fan_deg = 100,
		.beam_sigma_mm = 0.2,
		.blur_px = 0.6,
		.peak = 180,
		.ref_dist_mm = 250,
		.albedo_pallet = 0.8,
		.albedo_parts = 1.0,
		.ambient = 8,
		.noise_sigma = 1.5,
		.shot_gain = 0.05,
		.speckle = 0,
		.reflection = 0,
		.exact_noise = 0,
		.seed = 1,
	};
}

void cl_render_params_noiseless(cl_render_params *p)
{
	p->noise_sigma = 0;
	p->shot_gain = 0;
	p->speckle = 0;
}

int cl_render_params_from_config(const cl_config *cfg, const char *section, cl_render_params *p)
{
	if (!cfg || !section || !p)
		return cl_errorf(-CL_EINVAL, "cl_render_params_from_config: NULL argument");
	static const char *const known[] = { "axis_L", "fan_deg", "beam_sigma_mm", "blur_px", "peak", "ref_dist_mm",
					     "albedo_pallet", "albedo_parts", "ambient", "ambient_gu", "ambient_gv",
					     "noise_sigma", "shot_gain", "speckle", "reflection", "exact_noise", "seed",
					     NULL };
	if (!cl_config_has(cfg, section))
		return 0;
	int r = cl_config_check_keys(cfg, section, known);
	if (r < 0)
		return r;
	char key[256];
#define DBL(field, lo, hi)                                                                         \
	do {                                                                                       \
		snprintf(key, sizeof key, "%s.%s", section, #field);                               \
		if ((r = cl_config_double(cfg, key, p->field, lo, hi, &p->field)) < 0)            \
			return r;                                                                  \
	} while (0)
	DBL(fan_deg, 1, 179);
	DBL(beam_sigma_mm, 0.001, 10);
	DBL(blur_px, 0, 10);
	DBL(peak, 0, 10000);
	DBL(ref_dist_mm, 1, 10000);
	DBL(albedo_pallet, 0, 1);
	DBL(albedo_parts, 0, 1);
	DBL(ambient, 0, 255);
	DBL(ambient_gu, -1, 1);
	DBL(ambient_gv, -1, 1);
	DBL(noise_sigma, 0, 100);
	DBL(shot_gain, 0, 100);
	DBL(speckle, 0, 10);
	DBL(reflection, 0, 10);
#undef DBL
	snprintf(key, sizeof key, "%s.exact_noise", section);
	bool exact = p->exact_noise;
	if ((r = cl_config_bool(cfg, key, exact, &exact)) < 0)
		return r;
	p->exact_noise = exact;
	snprintf(key, sizeof key, "%s.axis_L", section);
	double ax[3] = { p->axis_L[0], p->axis_L[1], p->axis_L[2] };
	if ((r = cl_config_doubles(cfg, key, ax, 3)) < 0)
		return r;
	if (fabs(ax[2]) > 1e-6 || hypot(ax[0], ax[1]) < 1e-6)
		return cl_errorf(-CL_ERANGE, "%s: %s: must be a direction in the laser plane (z = 0), got %g %g %g",
				 cl_config_name(cfg), key, ax[0], ax[1], ax[2]);
	memcpy(p->axis_L, ax, sizeof ax);
	long long seed = (long long)p->seed;
	snprintf(key, sizeof key, "%s.seed", section);
	if ((r = cl_config_int(cfg, key, seed, 0, INT64_MAX, &seed)) < 0)
		return r;
	p->seed = (uint64_t)seed;
	return 0;
}

int cl_renderer_create(const cl_camera_model *cam, const cl_render_params *p, cl_renderer **out)
{
	if (!cam || !out)
		return cl_errorf(-CL_EINVAL, "cl_renderer_create: NULL argument");
	*out = NULL;
	int r = cl_camera_model_check(cam, "renderer camera");
	if (r < 0)
		return r;
	cl_renderer *rd = calloc(1, sizeof *rd);
	if (!rd)
		return cl_errorf(-ENOMEM, "cl_renderer_create: out of memory");
	rd->cam = *cam;
	if (p)
		rd->p = *p;
	else
		cl_render_params_default(&rd->p);
	rd->acc = calloc((size_t)cam->width * cam->height, sizeof(float));
	rd->row_lo = malloc(sizeof(int32_t) * cam->height);
	rd->row_hi = malloc(sizeof(int32_t) * cam->height);
	rd->gauss = malloc(sizeof(float) * NOISE_TABLE);
	if (!rd->acc || !rd->row_lo || !rd->row_hi || !rd->gauss) {
		cl_renderer_destroy(rd);
		return cl_errorf(-ENOMEM, "cl_renderer_create: out of memory for a %ux%u frame", cam->width, cam->height);
	}
	for (uint32_t v = 0; v < cam->height; v++) {
		rd->row_lo[v] = (int32_t)cam->width;
		rd->row_hi[v] = -1;
	}
	cl_rng g;
	cl_rng_seed(&g, rd->p.seed ^ 0x6E6F697365ull);
	for (uint32_t i = 0; i < NOISE_TABLE; i++)
		rd->gauss[i] = (float)cl_rng_normal(&g);
	*out = rd;
	return 0;
}

static void drop_scene(cl_renderer *r)
{
	cl_bvh_destroy(r->bvh);
	free(r->owner);
	free(r->normals);
	free(r->cut);
	r->bvh = NULL;
	r->owner = NULL;
	r->normals = NULL;
	r->cut = NULL;
	r->n_tris = 0;
	r->has_scene = 0;
}

void cl_renderer_destroy(cl_renderer *r)
{
	if (!r)
		return;
	drop_scene(r);
	free(r->acc);
	free(r->row_lo);
	free(r->row_hi);
	free(r->gauss);
	free(r);
}

const cl_camera_model *cl_renderer_camera(const cl_renderer *r)
{
	return r ? &r->cam : NULL;
}

int cl_renderer_set_scene(cl_renderer *r, const cl_scene *s)
{
	if (!r || !s)
		return cl_errorf(-CL_EINVAL, "cl_renderer_set_scene: NULL argument");
	float *tris;
	int32_t *owner;
	uint32_t n;
	int ret = cl_scene_triangles(s, 1, &tris, &owner, &n);
	if (ret < 0)
		return ret;
	cl_bvh *bvh;
	float *normals = malloc(3 * sizeof(float) * n);
	uint32_t *cut = malloc(sizeof(uint32_t) * n);
	if (!normals || !cut) {
		ret = cl_errorf(-ENOMEM, "cl_renderer_set_scene: out of memory");
		goto err;
	}
	for (uint32_t i = 0; i < n; i++) {
		const float *t = tris + 9 * (size_t)i;
		double e1[3] = { t[3] - t[0], t[4] - t[1], t[5] - t[2] }, e2[3] = { t[6] - t[0], t[7] - t[1], t[8] - t[2] };
		double c[3] = { e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0] };
		double l = sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
		for (int k = 0; k < 3; k++)
			normals[3 * i + k] = l > 0 ? (float)(c[k] / l) : 0.0f;
	}
	if ((ret = cl_bvh_create(tris, n, &bvh)) < 0)
		goto err;
	free(tris);
	drop_scene(r);
	r->bvh = bvh;
	r->owner = owner;
	r->normals = normals;
	r->cut = cut;
	r->n_tris = n;
	r->has_scene = 1;
	return 0;
err:
	free(tris);
	free(owner);
	free(normals);
	free(cut);
	return ret;
}

cl_tf cl_render_laser_pose(const cl_tf *T_W_P, const cl_tf *T_W_T, const cl_tf *T_T_L)
{
	cl_tf T_P_W = cl_tf_inv(T_W_P), T_P_T = cl_tf_mul(&T_P_W, T_W_T);
	return cl_tf_mul(&T_P_T, T_T_L);
}

/* ---- the per-frame work ---- */

struct frame {
	cl_renderer *r;
	double n[3], d;      /* laser plane n . p = d in P */
	double E[3];         /* emitter */
	double axis[3];      /* fan centre direction */
	double cos_half_fan;
	double C[3];         /* camera centre */
	cl_rng rng;
	cl_render_stats st;
};

static double dot3(const double a[3], const double b[3])
{
	return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

static void cross3(const double a[3], const double b[3], double o[3])
{
	o[0] = a[1] * b[2] - a[2] * b[1];
	o[1] = a[2] * b[0] - a[0] * b[2];
	o[2] = a[0] * b[1] - a[1] * b[0];
}

static int visible_to_camera(const struct frame *f, const double X[3], const double N[3])
{
	double c[3] = { f->C[0] - X[0], f->C[1] - X[1], f->C[2] - X[2] };
	if (dot3(N, c) <= 0)
		return 0;
	double len = sqrt(dot3(c, c));
	return !cl_bvh_any(f->r->bvh, X, c, EPS_MM / len, 1 - EPS_MM / len);
}

/* Note the columns [u0, u1] of rows [v0, v1] as touched, so the final pass reads and clears them. */
static void touch(cl_renderer *r, double u0, double u1, double v0, double v1)
{
	int a = (int)floor(u0), b = (int)ceil(u1), c = (int)floor(v0), d = (int)ceil(v1);
	int W = (int)r->cam.width, H = (int)r->cam.height;
	a = a < 0 ? 0 : a;
	b = b > W - 1 ? W - 1 : b;
	c = c < 0 ? 0 : c;
	d = d > H - 1 ? H - 1 : d;
	for (int v = c; v <= d; v++) {
		if (a < r->row_lo[v])
			r->row_lo[v] = a;
		if (b > r->row_hi[v])
			r->row_hi[v] = b;
	}
}

/* A 2D spot (a reflection landing on another surface). */
static void spot(struct frame *f, double u, double v, double sigma, double peak)
{
	const cl_camera_model *cam = &f->r->cam;
	int v0 = (int)floor(v - 3 * sigma), v1 = (int)ceil(v + 3 * sigma);
	for (int row = v0; row <= v1; row++) {
		if (row < 0 || row >= (int)cam->height)
			continue;
		double a = peak * exp(-(row - v) * (row - v) / (2 * sigma * sigma));
		cl_stripe_add_gaussian(f->r->acc + (size_t)row * cam->width, 1, cam->width, u, sigma, a);
	}
	touch(f->r, u - SPLAT_REACH(sigma), u + SPLAT_REACH(sigma), v0, v1);
}

static void reflect(struct frame *f, const double X[3], const double N[3], const double wi[3], double peak)
{
	double k = 2 * dot3(wi, N), rd[3] = { wi[0] - k * N[0], wi[1] - k * N[1], wi[2] - k * N[2] };
	cl_bvh_hit h;
	if (!cl_bvh_nearest(f->r->bvh, X, rd, EPS_MM, 1e5, &h))
		return;
	double Y[3] = { X[0] + h.t * rd[0], X[1] + h.t * rd[1], X[2] + h.t * rd[2] };
	const float *nf = f->r->normals + 3 * (size_t)h.tri;
	double N2[3] = { nf[0], nf[1], nf[2] };
	double cos2 = -dot3(N2, rd);
	if (cos2 <= 0 || !visible_to_camera(f, Y, N2))
		return;
	double uv[2];
	if (cl_camera_project(&f->r->cam, Y, uv) < 0)
		return;
	spot(f, uv[0], uv[1], fmax(1.0, f->r->p.blur_px * 2), f->r->p.reflection * peak * cos2);
	f->st.reflections++;
}

/* One step of the stripe: surface point X on triangle ti; the stripe crosses image row `line` (along_rows) or
 * column `line`, and its image runs with slope `slope` (du/dv in rows mode, dv/du in columns mode). */
static void sample(struct frame *f, uint32_t ti, const double X[3], int along_rows, int line, double slope)
{
	cl_renderer *r = f->r;
	const cl_render_params *p = &r->p;
	const cl_camera_model *cam = &r->cam;
	f->st.samples++;
	const float *nf = r->normals + 3 * (size_t)ti;
	double N[3] = { nf[0], nf[1], nf[2] };
	double w[3] = { f->E[0] - X[0], f->E[1] - X[1], f->E[2] - X[2] };
	double dist = sqrt(dot3(w, w));
	if (dist <= 0) {
		f->st.shadowed++;
		return;
	}
	double wn[3] = { w[0] / dist, w[1] / dist, w[2] / dist };
	double cos_i = dot3(N, wn);
	if (cos_i <= 0 || -dot3(wn, f->axis) < f->cos_half_fan ||
	    cl_bvh_any(r->bvh, X, w, EPS_MM / dist, 1 - EPS_MM / dist)) {
		f->st.shadowed++;
		return;
	}
	if (!visible_to_camera(f, X, N)) {
		f->st.occluded++;
		return;
	}
	double uv[2];
	if (cl_camera_project(cam, X, uv) < 0) {
		f->st.occluded++;
		return;
	}
	/* across the stripe on the surface: t, in the surface and perpendicular to the line N x n */
	double l[3], t[3];
	cross3(N, f->n, l);
	double ll = sqrt(dot3(l, l));
	if (ll < 1e-9)
		return; /* the surface lies in the plane */
	for (int k = 0; k < 3; k++)
		l[k] /= ll;
	cross3(N, l, t);
	double sin_a = fmax(fabs(dot3(t, f->n)), MIN_SIN);
	double sigma_s = p->beam_sigma_mm / sin_a;
	const double hstep = 0.05;
	double Xt[3] = { X[0] + hstep * t[0], X[1] + hstep * t[1], X[2] + hstep * t[2] }, uvt[2];
	if (cl_camera_project(cam, Xt, uvt) < 0)
		return;
	double ju = (uvt[0] - uv[0]) / hstep, jv = (uvt[1] - uv[1]) / hstep;
	double centre, dpx_ds;
	if (along_rows) {
		centre = uv[0] + (line - uv[1]) * slope;
		dpx_ds = ju - jv * slope;
	} else {
		centre = uv[1] + (line - uv[0]) * slope;
		dpx_ds = jv - ju * slope;
	}
	double sigma_px = sigma_s * fabs(dpx_ds);
	double sigma = sqrt(sigma_px * sigma_px + p->blur_px * p->blur_px);
	if (!(sigma > 0.05))
		sigma = 0.05;
	double albedo = r->owner[ti] < 0 ? p->albedo_pallet : p->albedo_parts;
	double radiance = p->peak * albedo * cos_i * (p->ref_dist_mm / dist);
	if (p->speckle > 0)
		radiance *= fmax(0.0, 1 + p->speckle * cl_rng_normal(&f->rng));
	double peak = radiance * (sigma_px > 0 ? fmin(1.0, sigma_px / sigma) : 1.0);
	if (along_rows) {
		cl_stripe_add_gaussian(r->acc + (size_t)line * cam->width, 1, cam->width, centre, sigma, peak);
		touch(r, centre - SPLAT_REACH(sigma), centre + SPLAT_REACH(sigma), line, line);
	} else {
		cl_stripe_add_gaussian(r->acc + line, (ptrdiff_t)cam->width, cam->height, centre, sigma, peak);
		touch(r, line, line, centre - SPLAT_REACH(sigma), centre + SPLAT_REACH(sigma));
	}
	f->st.lit_seen++;
	if (p->reflection > 0) {
		double wi[3] = { -wn[0], -wn[1], -wn[2] };
		reflect(f, X, N, wi, radiance);
	}
}

/* Walk the cut segment P0-P1 of triangle ti one image row or column at a time. */
static void walk_segment(struct frame *f, uint32_t ti, const double P0[3], const double P1[3])
{
	const cl_camera_model *cam = &f->r->cam;
	double a[2], b[2];
	if (cl_camera_project(cam, P0, a) < 0 || cl_camera_project(cam, P1, b) < 0)
		return;
	double len = hypot(b[0] - a[0], b[1] - a[1]);
	int pieces = (int)ceil(len / PIECE_PX);
	if (pieces < 1)
		pieces = 1;
	if (pieces > 100000)
		return; /* absurd projection: a point near the camera plane */
	double A[3], B[3] = { P0[0], P0[1], P0[2] }, pa[2], pb[2] = { a[0], a[1] };
	for (int k = 1; k <= pieces; k++) {
		memcpy(A, B, sizeof A);
		memcpy(pa, pb, sizeof pa);
		double s = (double)k / pieces;
		for (int c = 0; c < 3; c++)
			B[c] = P0[c] + s * (P1[c] - P0[c]);
		if (k == pieces)
			memcpy(pb, b, sizeof pb);
		else if (cl_camera_project(cam, B, pb) < 0)
			return;
		double du = pb[0] - pa[0], dv = pb[1] - pa[1];
		int along_rows = fabs(dv) > fabs(du);
		/* half-open [lo, hi) in the walked coordinate, so two pieces sharing an end never draw it twice */
		double lo = along_rows ? fmin(pa[1], pb[1]) : fmin(pa[0], pb[0]);
		double hi = along_rows ? fmax(pa[1], pb[1]) : fmax(pa[0], pb[0]);
		int limit = along_rows ? (int)cam->height : (int)cam->width;
		int i0 = (int)ceil(lo), i1 = (int)ceil(hi) - 1;
		if (i0 < 0)
			i0 = 0;
		if (i1 > limit - 1)
			i1 = limit - 1;
		double da = along_rows ? dv : du, slope = along_rows ? du / dv : dv / du;
		double start = along_rows ? pa[1] : pa[0];
		if (da == 0)
			continue;
		for (int i = i0; i <= i1; i++) {
			double q = (i - start) / da;
			double X[3] = { A[0] + q * (B[0] - A[0]), A[1] + q * (B[1] - A[1]), A[2] + q * (B[2] - A[2]) };
			sample(f, ti, X, along_rows, i, slope);
		}
	}
}

static void cut_triangle(struct frame *f, uint32_t ti)
{
	float t[9];
	cl_bvh_triangle(f->r->bvh, ti, t);
	double v[3][3], s[3];
	for (int i = 0; i < 3; i++) {
		for (int k = 0; k < 3; k++)
			v[i][k] = t[3 * i + k];
		s[i] = dot3(f->n, v[i]) - f->d;
	}
	double pts[3][3];
	int np = 0;
	for (int i = 0; i < 3 && np < 2; i++) {
		int j = (i + 1) % 3;
		if (s[i] == 0) {
			memcpy(pts[np++], v[i], sizeof v[i]);
		} else if ((s[i] < 0 && s[j] > 0) || (s[i] > 0 && s[j] < 0)) {
			double q = s[i] / (s[i] - s[j]);
			for (int k = 0; k < 3; k++)
				pts[np][k] = v[i][k] + q * (v[j][k] - v[i][k]);
			np++;
		}
	}
	if (np < 2)
		return;
	walk_segment(f, ti, pts[0], pts[1]);
}

static inline uint8_t clip_u8(float x)
{
	return x <= 0 ? 0 : x >= 254.5f ? 255 : (uint8_t)(x + 0.5f);
}

/* Ambient, noise and 8 bits in one pass; the noise is drawn from a table of N(0, 1) samples at a random offset
 * per row (the table is 256 Ki samples, so rows and frames do not repeat visibly). stripe.h's per-pixel
 * cl_stripe_add_noise costs 30-60 ms a frame here, more than the frame period. The stripe pixels are read and
 * cleared on the way. */
static void finish_fast(cl_renderer *r, cl_rng *rng, uint8_t *img, size_t stride)
{
	const cl_render_params *p = &r->p;
	const uint32_t W = r->cam.width, H = r->cam.height;
	const float read2 = (float)(p->noise_sigma * p->noise_sigma), shot = (float)p->shot_gain;
	const int noisy = p->noise_sigma > 0 || p->shot_gain > 0;
	for (uint32_t v = 0; v < H; v++) {
		uint8_t *out = img + (size_t)v * stride;
		float *acc = r->acc + (size_t)v * W;
		const float base = (float)(p->ambient + p->ambient_gv * v), gu = (float)p->ambient_gu;
		const float sbg = sqrtf(read2 + shot * fmaxf(base, 0));
		uint32_t off = (uint32_t)(cl_rng_next(rng) & (NOISE_TABLE - 1));
		const float *g = r->gauss;
		int32_t lo = r->row_lo[v], hi = r->row_hi[v];
		if (!noisy) {
			for (uint32_t u = 0; u < W; u++)
				out[u] = clip_u8(base + gu * (float)u);
		} else if (gu == 0 && off + W <= NOISE_TABLE) {
			const float *gr = g + off;
			for (uint32_t u = 0; u < W; u++)
				out[u] = clip_u8(base + sbg * gr[u]);
		} else {
			for (uint32_t u = 0; u < W; u++) {
				float a = base + gu * (float)u;
				out[u] = clip_u8(a + sqrtf(read2 + shot * fmaxf(a, 0)) * g[(off + u) & (NOISE_TABLE - 1)]);
			}
		}
		for (int32_t u = lo; u <= hi; u++) {
			float a = base + gu * (float)u, s = a + acc[u];
			float n = noisy ? sqrtf(read2 + shot * fmaxf(s, 0)) * g[(off + (uint32_t)u) & (NOISE_TABLE - 1)] : 0;
			out[u] = clip_u8(s + n);
			acc[u] = 0;
		}
		r->row_lo[v] = (int32_t)W;
		r->row_hi[v] = -1;
	}
}

/* The same with stripe.h's independent per-pixel noise (exact_noise = true): slow, for statistics. */
static void finish_exact(cl_renderer *r, cl_rng *rng, uint8_t *img, size_t stride)
{
	const cl_render_params *p = &r->p;
	const uint32_t W = r->cam.width, H = r->cam.height;
	cl_stripe_add_ambient(r->acc, W, H, W, p->ambient, p->ambient_gu, p->ambient_gv);
	if (p->noise_sigma > 0 || p->shot_gain > 0)
		cl_stripe_add_noise(r->acc, W, H, W, p->noise_sigma, p->shot_gain, rng);
	cl_stripe_to_u8(r->acc, W, H, W, img, stride);
	memset(r->acc, 0, sizeof(float) * W * H);
	for (uint32_t v = 0; v < H; v++) {
		r->row_lo[v] = (int32_t)W;
		r->row_hi[v] = -1;
	}
}

int cl_renderer_render(cl_renderer *r, const cl_tf *T_P_L, uint64_t frame_no, uint8_t *img, size_t stride,
		       cl_render_stats *stats)
{
	if (!r || !img || stride < r->cam.width)
		return cl_errorf(-CL_EINVAL, "cl_renderer_render: NULL image or stride %zu < width %u", stride,
				 r ? r->cam.width : 0);
	if (!r->has_scene)
		return cl_errorf(-CL_EINVAL, "cl_renderer_render: no scene set (cl_renderer_set_scene)");
	const cl_camera_model *cam = &r->cam;
	const cl_render_params *p = &r->p;
	struct frame f = { .r = r };
	cl_rng_seed(&f.rng, p->seed ^ (frame_no * 0x9E3779B97F4A7C15ull));
	if (T_P_L) {
		for (int k = 0; k < 3; k++) {
			f.n[k] = T_P_L->r[3 * k + 2];
			f.E[k] = T_P_L->t[k];
			f.C[k] = cam->T_P_C.t[k];
		}
		f.d = dot3(f.n, f.E);
		cl_tf_rotate(T_P_L, p->axis_L, f.axis);
		double al = sqrt(dot3(f.axis, f.axis));
		for (int k = 0; k < 3; k++)
			f.axis[k] /= al;
		f.cos_half_fan = cos(p->fan_deg * M_PI / 360.0);
		uint32_t n = cl_bvh_plane_query(r->bvh, f.n, f.d, r->cut, r->n_tris);
		f.st.triangles_cut = n;
		for (uint32_t i = 0; i < n && i < r->n_tris; i++)
			cut_triangle(&f, r->cut[i]);
	}
	if (p->exact_noise)
		finish_exact(r, &f.rng, img, stride);
	else
		finish_fast(r, &f.rng, img, stride);
	if (stats)
		*stats = f.st;
	return 0;
}
