#include "clampless/camera_model.h"

#include "clampless/error.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

void cl_camera_model_default_cell(cl_camera_model *m)
{
	memset(m, 0, sizeof *m);
	m->width = 1600;
	m->height = 1200;
	m->fx = m->fy = 25.0 / 0.0045; /* 25 mm lens, 4.5 um pixel pitch */
	m->cx = 799.5;                  /* image centre in the pixel-centre convention */
	m->cy = 599.5;
	m->dist[0] = -0.06;
	m->dist[1] = 0.10;
	m->dist[2] = 2e-4;
	m->dist[3] = -1e-4;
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

/* The radial factor g(r2) and its derivative dg/dr2. */
static inline void radial(const double *k, double r2, double *g, double *dg)
{
	double a = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
	double da = k[0] + r2 * (2 * k[1] + r2 * 3 * k[4]);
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
	double iz = 1 / p[2], xd, yd;
	cl_camera_distort(m, p[0] * iz, p[1] * iz, &xd, &yd);
	uv[0] = m->fx * xd + m->cx;
	uv[1] = m->fy * yd + m->cy;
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

int cl_camera_undistort(const cl_camera_model *m, double u, double v, double xy[2])
{
	const double *k = m->dist;
	double xd = (u - m->cx) / m->fx, yd = (v - m->cy) / m->fy;
	if (!isfinite(xd) || !isfinite(yd))
		return -CL_ERANGE;
	double x = xd, y = yd;
	/* Newton on F(x, y) = distort(x, y) - (xd, yd), analytic Jacobian; quadratic convergence from the
	 * distorted point as the first guess. */
	for (int it = 0; it < 20; it++) {
		double r2 = x * x + y * y, g, dg;
		radial(k, r2, &g, &dg);
		double fx = x * g + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x) - xd;
		double fy = y * g + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y - yd;
		double j00 = g + 2 * x * x * dg + 2 * k[2] * y + 6 * k[3] * x;
		double j01 = 2 * x * y * dg + 2 * k[2] * x + 2 * k[3] * y;
		double j11 = g + 2 * y * y * dg + 6 * k[2] * y + 2 * k[3] * x;
		double det = j00 * j11 - j01 * j01; /* the Jacobian is symmetric */
		if (!(fabs(det) > 1e-12))
			return -CL_ERANGE;
		double dx = (j11 * fx - j01 * fy) / det, dy = (j00 * fy - j01 * fx) / det;
		x -= dx;
		y -= dy;
		if (fabs(dx) + fabs(dy) < 1e-13) {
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
