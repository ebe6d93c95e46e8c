#include "clampless/camera_model.h"

#include "clampless/error.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void cl_camera_model_default_cell(cl_camera_model *m)
{
	memset(m, 0, sizeof *m);
	m->width = 1600;
	m->height = 1200;
	m->fx = m->fy = 25.0 / 0.0045; /* 25 mm lens, 4.5 um pixel pitch */
	m->cx = 799.5;                  /* image centre in the pixel-centre convention */
	m->cy = 599.5;
	m->dist[0] = -0.06; /* radial only: a 25 mm machine-vision lens has no decentering worth a parameter */
	m->dist[1] = 0.10;
	/* x_C = x_P, y_C = -y_P, z_C = -z_P: looking down, image x along the pallet's x */
	m->T_P_C = (cl_tf){ .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 }, .t = { 175.0, 130.0, 1250.0 } };
}

int cl_camera_model_check(const cl_camera_model *m, const char *what)
{
	const char *w = what ? what : "camera model";
	if (!m)
		return cl_errorf(-CL_EINVAL, "%s: no camera model", w);
	if (m->width == 0 || m->height == 0 || m->width > 65535 || m->height > 65535)
		return cl_errorf(-CL_ERANGE, "%s: image size %ux%u is not in 1..65535", w, m->width, m->height);
	if (!isfinite(m->fx) || !isfinite(m->fy) || !(m->fx > 0) || !(m->fy > 0))
		return cl_errorf(-CL_ERANGE, "%s: camera_matrix: fx, fy must be finite and > 0 (got %g, %g)", w, m->fx,
				 m->fy);
	if (!isfinite(m->cx) || !isfinite(m->cy))
		return cl_errorf(-CL_ERANGE, "%s: camera_matrix: cx, cy must be finite", w);
	for (int i = 0; i < 8; i++)
		if (!isfinite(m->dist[i]))
			return cl_errorf(-CL_ERANGE, "%s: distortion_coefficients: element %d is not finite", w, i);
	double m16[16];
	cl_tf_to_m16(&m->T_P_C, m16);
	char tw[300];
	snprintf(tw, sizeof tw, "%s: T_P_C", w);
	cl_tf tmp;
	return cl_tf_from_m16(m16, tw, &tmp);
}

/* The radial factor g(r2) and its derivative dg/dr2; the rational part only when k4..k6 are used. */
static inline void radial(const double *k, double r2, double *g, double *dg)
{
	double a = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
	double da = k[0] + r2 * (2 * k[1] + r2 * 3 * k[4]);
	if (k[5] == 0 && k[6] == 0 && k[7] == 0) {
		*g = a;
		*dg = da;
		return;
	}
	double b = 1 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]));
	double db = k[5] + r2 * (2 * k[6] + r2 * 3 * k[7]);
	double ib = 1 / b;
	*g = a * ib;
	*dg = (da * b - a * db) * ib * ib;
}

void cl_camera_distort(const cl_camera_model *m, double x, double y, double *xd, double *yd)
{
	const double *k = m->dist;
	double r2 = x * x + y * y, g, dg;
	radial(k, r2, &g, &dg);
	*xd = x * g + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x);
	*yd = y * g + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y;
}

int cl_camera_project_c(const cl_camera_model *m, const double p[3], double uv[2])
{
	if (!(p[2] > 0))
		return -CL_ERANGE;
	const double *k = m->dist;
	double iz = 1 / p[2], x = p[0] * iz, y = p[1] * iz;
	double r2 = x * x + y * y, g, dg;
	radial(k, r2, &g, &dg);
	/* d(r g) / dr = g + 2 r2 dg: where it is not positive the polynomial has folded over, and a point
	 * far outside the field would land back inside the image */
	if (!(g + 2 * r2 * dg > 0))
		return -CL_ERANGE;
	uv[0] = m->fx * (x * g + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x)) + m->cx;
	uv[1] = m->fy * (y * g + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y) + m->cy;
	return 0;
}

int cl_camera_project(const cl_camera_model *m, const double p_P[3], double uv[2])
{
	/* p_C = R^T (p_P - t) */
	const double *r = m->T_P_C.r, *t = m->T_P_C.t;
	double d0 = p_P[0] - t[0], d1 = p_P[1] - t[1], d2 = p_P[2] - t[2];
	double pc[3] = { r[0] * d0 + r[3] * d1 + r[6] * d2, r[1] * d0 + r[4] * d1 + r[7] * d2,
			 r[2] * d0 + r[5] * d1 + r[8] * d2 };
	return cl_camera_project_c(m, pc, uv);
}

/* One Newton step on F(x, y) = distort(x, y) - (xd, yd), analytic Jacobian (symmetric). The step taken is
 * left in *step (|dx| + |dy|), the radial slope d(r g)/dr at the point it started from in *slope; -1 when the
 * Jacobian is singular. */
static inline int newton_step(const double *k, double xd, double yd, double *px, double *py, double *step,
			      double *slope)
{
	double x = *px, y = *py;
	double r2 = x * x + y * y, g, dg;
	radial(k, r2, &g, &dg);
	*slope = g + 2 * r2 * dg;
	double fx = x * g + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x) - xd;
	double fy = y * g + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y - yd;
	double j00 = g + 2 * x * x * dg + 2 * k[2] * y + 6 * k[3] * x;
	double j01 = 2 * x * y * dg + 2 * k[2] * x + 2 * k[3] * y;
	double j11 = g + 2 * y * y * dg + 6 * k[2] * y + 2 * k[3] * x;
	double det = j00 * j11 - j01 * j01;
	if (!(fabs(det) > 1e-12))
		return -1;
	double id = 1 / det;
	double dx = (j11 * fx - j01 * fy) * id, dy = (j00 * fy - j01 * fx) * id;
	*px = x - dx;
	*py = y - dy;
	*step = fabs(dx) + fabs(dy);
	return 0;
}

int cl_camera_undistort(const cl_camera_model *m, double u, double v, double xy[2])
{
	const double *k = m->dist;
	double xd = (u - m->cx) / m->fx, yd = (v - m->cy) / m->fy;
	if (!isfinite(xd) || !isfinite(yd))
		return -CL_ERANGE;
	/* Newton, quadratic: once a step is below 1e-8 the error left is ~1e-16 (|F''| / |F'| is O(1) over the
	 * image), so that step is the last. First guess: the first-order inverse of the radial term. */
	double rd2 = xd * xd + yd * yd, g0 = 1 - k[0] * rd2;
	double x = xd * g0, y = yd * g0, step, slope;
	for (int it = 0; it < 20; it++) {
		if (newton_step(k, xd, yd, &x, &y, &step, &slope) < 0)
			return -CL_ERANGE;
		if (step < 1e-8) {
			/* a root beyond the fold is another point's: refuse it (see cl_camera_project_c); the slope
			 * from before this last, tiny step is the root's */
			if (!(slope > 0))
				return -CL_ERANGE;
			xy[0] = x;
			xy[1] = y;
			return 0;
		}
	}
	/* Not converged: only where distort() is not one-to-one. Accept a tiny residual, never a wrong root. */
	double xc, yc;
	cl_camera_distort(m, x, y, &xc, &yc);
	if (!(fabs(xc - xd) + fabs(yc - yd) < 1e-12))
		return -CL_ERANGE;
	xy[0] = x;
	xy[1] = y;
	return 0;
}

int cl_camera_ray_c(const cl_camera_model *m, double u, double v, double dir_C[3])
{
	double xy[2];
	int rc = cl_camera_undistort(m, u, v, xy);
	if (rc < 0)
		return rc;
	double in = 1 / sqrt(xy[0] * xy[0] + xy[1] * xy[1] + 1);
	dir_C[0] = xy[0] * in;
	dir_C[1] = xy[1] * in;
	dir_C[2] = in;
	return 0;
}

int cl_camera_ray(const cl_camera_model *m, double u, double v, double origin_P[3], double dir_P[3])
{
	double dc[3];
	int rc = cl_camera_ray_c(m, u, v, dc);
	if (rc < 0)
		return rc;
	cl_tf_rotate(&m->T_P_C, dc, dir_P);
	for (int i = 0; i < 3; i++)
		origin_P[i] = m->T_P_C.t[i];
	return 0;
}

/* ---- precomputed undistortion ---- */

struct cl_undistort_map {
	cl_camera_model cam;
	uint32_t step, gw, gh; /* node (i, j) sits at pixel (i * step, j * step); gw x gh nodes */
	double inv_step, inv_fx, inv_fy, max_err_px;
	int polish;             /* 1: one Newton step after the interpolation (lenses a 1 px grid cannot follow) */
	float *corr;            /* 2 per node: undistorted minus distorted, normalised */
};

static inline void map_interp(const cl_undistort_map *mp, double u, double v, double xy[2])
{
	double gx = u * mp->inv_step, gy = v * mp->inv_step;
	uint32_t i = (uint32_t)gx, j = (uint32_t)gy;
	if (i > mp->gw - 2)
		i = mp->gw - 2;
	if (j > mp->gh - 2)
		j = mp->gh - 2;
	double fx = gx - i, fy = gy - j;
	const float *a = mp->corr + 2 * ((size_t)j * mp->gw + i), *b = a + 2 * mp->gw;
	double cx = (1 - fy) * ((1 - fx) * a[0] + fx * a[2]) + fy * ((1 - fx) * b[0] + fx * b[2]);
	double cy = (1 - fy) * ((1 - fx) * a[1] + fx * a[3]) + fy * ((1 - fx) * b[1] + fx * b[3]);
	double xd = (u - mp->cam.cx) * mp->inv_fx, yd = (v - mp->cam.cy) * mp->inv_fy;
	xy[0] = xd + cx;
	xy[1] = yd + cy;
	if (mp->polish) {
		double st, slope;
		if (newton_step(mp->cam.dist, xd, yd, &xy[0], &xy[1], &st, &slope) < 0 || !(slope > 0))
			xy[0] = NAN;
	}
}

/* Fill the grid at `step`; the largest error (px) at the cells' centres and edge midpoints, or < 0 when a
 * node does not undistort. */
static double map_fill(cl_undistort_map *mp, uint32_t step)
{
	const cl_camera_model *m = &mp->cam;
	mp->step = step;
	mp->inv_step = 1.0 / step;
	mp->gw = (m->width - 1 + step - 1) / step + 1;
	mp->gh = (m->height - 1 + step - 1) / step + 1;
	if (mp->gw < 2)
		mp->gw = 2;
	if (mp->gh < 2)
		mp->gh = 2;
	for (uint32_t j = 0; j < mp->gh; j++)
		for (uint32_t i = 0; i < mp->gw; i++) {
			double u = (double)i * step, v = (double)j * step, xy[2];
			if (cl_camera_undistort(m, u, v, xy) < 0)
				return -1;
			float *c = mp->corr + 2 * ((size_t)j * mp->gw + i);
			c[0] = (float)(xy[0] - (u - m->cx) * mp->inv_fx);
			c[1] = (float)(xy[1] - (v - m->cy) * mp->inv_fy);
		}
	double worst = 0;
	const double probe[3][2] = { { 0.5, 0.5 }, { 0.5, 0 }, { 0, 0.5 } };
	for (uint32_t j = 0; j + 1 < mp->gh; j++)
		for (uint32_t i = 0; i + 1 < mp->gw; i++)
			for (int k = 0; k < 3; k++) {
				double u = (i + probe[k][0]) * step, v = (j + probe[k][1]) * step, a[2], b[2];
				if (cl_camera_undistort(m, u, v, a) < 0)
					return -1;
				map_interp(mp, u, v, b);
				double e = fmax(fabs(a[0] - b[0]) * m->fx, fabs(a[1] - b[1]) * m->fy);
				if (e > worst)
					worst = e;
			}
	return worst;
}

int cl_undistort_map_create(const cl_camera_model *m, cl_undistort_map **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "undistort map: NULL output");
	*out = NULL;
	int rc = cl_camera_model_check(m, "undistort map");
	if (rc < 0)
		return rc;
	cl_undistort_map *mp = calloc(1, sizeof *mp);
	if (!mp)
		return cl_errorf(-ENOMEM, "undistort map: out of memory");
	mp->cam = *m;
	mp->inv_fx = 1 / m->fx;
	mp->inv_fy = 1 / m->fy;
	/* room for the finest grid, 1 px */
	mp->corr = malloc(sizeof(float) * 2 * ((size_t)m->width + 1) * ((size_t)m->height + 1));
	if (!mp->corr) {
		free(mp);
		return cl_errorf(-ENOMEM, "undistort map: out of memory for %ux%u", m->width, m->height);
	}
	/* the interpolation error goes with the step squared: from the 16 px grid's error, start at the step
	 * that should do, and halve while it does not */
	double e16 = map_fill(mp, 16);
	if (e16 < 0)
		goto err_fold;
	mp->max_err_px = e16;
	uint32_t step = 16;
	while (step > 2 && e16 * (double)(step * step) / 256 > 0.5e-4)
		step /= 2;
	for (; mp->max_err_px >= 1e-4 && step >= 2; step /= 2) {
		double e = map_fill(mp, step);
		if (e < 0)
			goto err_fold;
		mp->max_err_px = e;
	}
	if (mp->max_err_px >= 1e-4) {
		/* the grid alone cannot follow this lens: interpolate a first guess on a 4 px grid and polish it
		 * with one Newton step (quadratic: 1e-2 px becomes far below 1e-4 px) */
		mp->polish = 1;
		double e = map_fill(mp, 4);
		if (e < 0)
			goto err_fold;
		mp->max_err_px = e;
	}
	*out = mp;
	return 0;
err_fold:
	cl_undistort_map_destroy(mp);
	return cl_errorf(-CL_ERANGE, "undistort map: the distortion folds over inside the %ux%u image (a pixel does "
			 "not undistort): check distortion_coefficients", m->width, m->height);
}

void cl_undistort_map_destroy(cl_undistort_map *map)
{
	if (!map)
		return;
	free(map->corr);
	free(map);
}

int cl_undistort_map_lookup(const cl_undistort_map *mp, double u, double v, double xy[2])
{
	if (!(u >= 0 && v >= 0 && u <= mp->cam.width - 1 && v <= mp->cam.height - 1))
		return cl_camera_undistort(&mp->cam, u, v, xy); /* also catches NaN */
	map_interp(mp, u, v, xy);
	return isfinite(xy[0]) ? 0 : -CL_ERANGE;
}

uint32_t cl_undistort_map_step(const cl_undistort_map *map)
{
	return map->step;
}

double cl_undistort_map_max_err_px(const cl_undistort_map *map)
{
	return map->max_err_px;
}

const cl_camera_model *cl_undistort_map_camera(const cl_undistort_map *map)
{
	return &map->cam;
}
