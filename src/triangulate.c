#include "clampless/triangulate.h"

#include "clampless/config.h"
#include "clampless/error.h"

#include <math.h>
#include <string.h>

cl_plane cl_plane_from_tf(const cl_tf *T)
{
	cl_plane pl = { .n = { T->r[2], T->r[5], T->r[8] } };
	pl.d = -(pl.n[0] * T->t[0] + pl.n[1] * T->t[1] + pl.n[2] * T->t[2]);
	return pl;
}

void cl_triangulate_params_default(cl_triangulate_params *p)
{
	memset(p, 0, sizeof *p);
	p->min_angle_deg = 10.0;
	/* Contrast alone never brings a found stripe below 63 (it is at least min_contrast, a quarter of full
	 * credit); below 16 the stripe is lopsided, one flank cut off (grazing light on a pin's side, an edge
	 * half in shadow), and its centre is pulled aside: the cell's sweep test saw such points 0.6-2.3 mm off. */
	p->min_quality = 16;
	for (int i = 0; i < 3; i++) {
		p->ws_min[i] = -INFINITY;
		p->ws_max[i] = INFINITY;
	}
}

int cl_triangulate_params_from_config(const cl_config *cfg, cl_triangulate_params *p)
{
	int rc;
	long long q;
	if ((rc = cl_config_doubles(cfg, "cell.workspace_min", p->ws_min, 3)) < 0 ||
	    (rc = cl_config_doubles(cfg, "cell.workspace_max", p->ws_max, 3)) < 0 ||
	    (rc = cl_config_double(cfg, "triangulate.min_angle_deg", p->min_angle_deg, 0, 89, &p->min_angle_deg)) < 0 ||
	    (rc = cl_config_int(cfg, "triangulate.min_quality", p->min_quality, 0, 255, &q)) < 0)
		return rc;
	p->min_quality = (uint8_t)q;
	static const char *const known[] = { "min_angle_deg", "min_quality", NULL };
	if ((rc = cl_config_check_keys(cfg, "triangulate", known)) < 0)
		return rc;
	for (int i = 0; i < 3; i++)
		if (!(p->ws_min[i] < p->ws_max[i]))
			return cl_errorf(-CL_ERANGE, "%s: cell.workspace_min[%d] = %g is not below workspace_max[%d] = %g",
					 cl_config_name(cfg), i, p->ws_min[i], i, p->ws_max[i]);
	return 0;
}

/* The plane carried into C, where rays are (x, y, 1): n_C . p_C + d_C = 0. */
static void plane_in_camera(const cl_camera_model *cam, const cl_plane *pl, double n_c[3], double *d_c)
{
	const double *r = cam->T_P_C.r, *t = cam->T_P_C.t;
	for (int i = 0; i < 3; i++)
		n_c[i] = r[i] * pl->n[0] + r[3 + i] * pl->n[1] + r[6 + i] * pl->n[2];
	*d_c = pl->d + pl->n[0] * t[0] + pl->n[1] * t[1] + pl->n[2] * t[2];
}

/* Cut ray (x, y, 1) of C with the plane; the point back in P. */
static inline int cut(const cl_camera_model *cam, const double n_c[3], double d_c, double x, double y,
		      double p_P[3], double *sin_angle)
{
	double den = n_c[0] * x + n_c[1] * y + n_c[2];
	double s = -d_c / den; /* ray parameter: p_C = s (x, y, 1) */
	if (!(s > 0) || !isfinite(s))
		return -CL_ERANGE;
	*sin_angle = fabs(den) / sqrt(x * x + y * y + 1);
	double pc[3] = { s * x, s * y, s };
	cl_tf_apply(&cam->T_P_C, pc, p_P);
	return 0;
}

int cl_triangulate_pixel(const cl_camera_model *cam, const cl_plane *laser_P, double u, double v, double p_P[3],
			 double *sin_angle)
{
	double n_c[3], d_c, xy[2], sa;
	plane_in_camera(cam, laser_P, n_c, &d_c);
	int rc = cl_camera_undistort(cam, u, v, xy);
	if (rc < 0)
		return rc;
	rc = cut(cam, n_c, d_c, xy[0], xy[1], p_P, &sa);
	if (rc == 0 && sin_angle)
		*sin_angle = sa;
	return rc;
}

int cl_triangulate_profile(const cl_camera_model *cam, const cl_triangulate_params *params,
			   const cl_plane *laser_P, const cl_profile *in, cl_profile3d *out)
{
	if (!cam || !params || !laser_P || !in || !out || (in->n && !in->pts))
		return cl_errorf(-CL_EINVAL, "triangulate: NULL argument");
	if (in->n > out->capacity)
		return cl_errorf(-CL_ERANGE, "triangulate: profile of %u entries does not fit an output of %u points",
				 in->n, out->capacity);
	if (in->n > 65536)
		return cl_errorf(-CL_ERANGE, "triangulate: profile of %u entries: the column index is 16 bits", in->n);
	const cl_undistort_map *map = params->map;
	if (map) {
		const cl_camera_model *mc = cl_undistort_map_camera(map);
		if (mc->fx != cam->fx || mc->fy != cam->fy || mc->cx != cam->cx || mc->cy != cam->cy ||
		    mc->width != cam->width || mc->height != cam->height || memcmp(mc->dist, cam->dist, sizeof cam->dist))
			return cl_errorf(-CL_EINVAL, "triangulate: the undistortion map was built for other intrinsics");
	}
	/* a plane from the pose stream: finite, and a unit normal for the angle test */
	cl_plane pl = *laser_P;
	double nn = sqrt(pl.n[0] * pl.n[0] + pl.n[1] * pl.n[1] + pl.n[2] * pl.n[2]);
	if (!(nn > 1e-9) || !isfinite(nn) || !isfinite(pl.d))
		return cl_errorf(-CL_EINVAL, "triangulate: laser plane (%g, %g, %g; %g) is not a plane", pl.n[0], pl.n[1],
				 pl.n[2], pl.d);
	for (int i = 0; i < 3; i++)
		pl.n[i] /= nn;
	pl.d /= nn;
	out->frame_id = in->frame_id;
	out->t_ns = in->t_ns;
	out->n_in = in->n;
	out->laser_P = pl;
	double n_c[3], d_c;
	plane_in_camera(cam, &pl, n_c, &d_c);
	double sin_min = sin(params->min_angle_deg * (M_PI / 180)), sin2_min = sin_min * sin_min;
	/* Below twice the limit the depth error grows as 1 / sin: the quality says so. */
	double sin_full = sin(fmin(2 * params->min_angle_deg, 90.0) * (M_PI / 180));
	double sin2_full = sin_full * sin_full, inv_full = sin_full > 0 ? 1 / sin_full : 0;
	/* Local copies: the uint8_t stores below may alias anything, which would make the compiler reload every
	 * value reached through a pointer on each point. */
	double lo[3], hi[3], R[9], T[3];
	memcpy(lo, params->ws_min, sizeof lo);
	memcpy(hi, params->ws_max, sizeof hi);
	memcpy(R, cam->T_P_C.r, sizeof R);
	memcpy(T, cam->T_P_C.t, sizeof T);
	const cl_line_point *src = in->pts;
	cl_point3 *dst = out->pts;
	const uint32_t n_in = in->n;
	const int along_rows = in->along_rows;
	const uint8_t min_q = params->min_quality;
	cl_tri_counts drop = { 0 };
	uint32_t k = 0;
	for (uint32_t i = 0; i < n_in; i++) {
		const cl_line_point *lp = &src[i];
		if (!(lp->flags & CL_LINE_FOUND) || lp->quality < min_q) {
			drop.no_line++;
			continue;
		}
		double u = (double)i, v = lp->pos;
		if (along_rows) {
			u = lp->pos;
			v = (double)i;
		}
		double xy[2];
		if (!isfinite(lp->pos) ||
		    (map ? cl_undistort_map_lookup(map, u, v, xy) : cl_camera_undistort(cam, u, v, xy)) < 0) {
			drop.invalid++;
			continue;
		}
		/* ray (x, y, 1) in C; angle test squared, so no root or division unless the point is kept */
		double x = xy[0], y = xy[1], r2 = x * x + y * y + 1;
		double den = n_c[0] * x + n_c[1] * y + n_c[2];
		/* in front of the camera (s = -d_c / den > 0) and not grazing, tested before dividing */
		if (!(d_c * den < 0) || den * den < sin2_min * r2) {
			drop.grazing++;
			continue;
		}
		double s = -d_c / den;
		double p0 = s * (R[0] * x + R[1] * y + R[2]) + T[0];
		double p1 = s * (R[3] * x + R[4] * y + R[5]) + T[1];
		double p2 = s * (R[6] * x + R[7] * y + R[8]) + T[2];
		if (!(p0 >= lo[0] && p0 <= hi[0] && p1 >= lo[1] && p1 <= hi[1] && p2 >= lo[2] && p2 <= hi[2])) {
			drop.outside++;
			continue;
		}
		uint8_t q = lp->quality;
		if (den * den < sin2_full * r2)
			q = (uint8_t)(q * (fabs(den) / sqrt(r2)) * inv_full + 0.5);
		dst[k++] = (cl_point3){ .x = (float)p0, .y = (float)p1, .z = (float)p2, .col = (uint16_t)i,
					.quality = q, .flags = lp->flags };
	}
	out->dropped = drop;
	out->n = k;
	return (int)k;
}

int cl_triangulate_scan_rows(const cl_camera_model *cam, const cl_plane *pl, double z_P)
{
	/* the line: n . p + d = 0 and p.z = z_P; direction n x z */
	const double *n = pl->n;
	double dir[3] = { n[1], -n[0], 0 }, dn = sqrt(dir[0] * dir[0] + dir[1] * dir[1]);
	if (!(dn > 1e-9))
		return cl_errorf(-CL_ERANGE, "triangulate: the laser plane is parallel to the surface z = %g", z_P);
	dir[0] /= dn;
	dir[1] /= dn;
	/* its point nearest the optical axis' foot on that surface */
	double o[3], a[3];
	if (cl_camera_ray(cam, cam->cx, cam->cy, o, a) < 0 || fabs(a[2]) < 1e-9)
		return cl_errorf(-CL_ERANGE, "triangulate: the optical axis does not meet the surface z = %g", z_P);
	double s = (z_P - o[2]) / a[2], f[3] = { o[0] + s * a[0], o[1] + s * a[1], z_P };
	/* move f onto the line along the in-surface normal of the line, (n.x, n.y) */
	double m2 = n[0] * n[0] + n[1] * n[1], e = n[0] * f[0] + n[1] * f[1] + n[2] * z_P + pl->d;
	double p0[3] = { f[0] - e * n[0] / m2, f[1] - e * n[1] / m2, z_P };
	double pa[3] = { p0[0] - 20 * dir[0], p0[1] - 20 * dir[1], z_P }, pb[3] = { p0[0] + 20 * dir[0], p0[1] + 20 * dir[1], z_P };
	double ua[2], ub[2];
	if (cl_camera_project(cam, pa, ua) < 0 || cl_camera_project(cam, pb, ub) < 0)
		return cl_errorf(-CL_ERANGE, "triangulate: the laser line on z = %g is not in front of the camera", z_P);
	return fabs(ub[1] - ua[1]) > fabs(ub[0] - ua[0]) ? 1 : 0;
}

void cl_sweep_cover_init(cl_sweep_cover *c, const double start[3], const double end[3])
{
	memset(c, 0, sizeof *c);
	double l = 0;
	for (int k = 0; k < 3; k++) {
		c->o[k] = start[k];
		c->u[k] = end[k] - start[k];
		l += c->u[k] * c->u[k];
	}
	c->length = sqrt(l);
	for (int k = 0; k < 3 && c->length > 0; k++)
		c->u[k] /= c->length;
}

void cl_sweep_cover_add(cl_sweep_cover *c, const cl_plane *pl)
{
	/* the plane n . x + d = 0 moved by s u: n . x + d - s (n . u) = 0, so s = (n . o + d) / (n . u) */
	double nu = pl->n[0] * c->u[0] + pl->n[1] * c->u[1] + pl->n[2] * c->u[2];
	if (fabs(nu) < 1e-6)
		return;
	double s = (pl->n[0] * c->o[0] + pl->n[1] * c->o[1] + pl->n[2] * c->o[2] + pl->d) / nu;
	if (!isfinite(s))
		return;
	if (c->n == 0)
		c->first = s;
	else if (fabs(s - c->last) > c->max_gap)
		c->max_gap = fabs(s - c->last);
	c->last = s;
	c->n++;
}

double cl_sweep_cover_gap(const cl_sweep_cover *c)
{
	return c->max_gap;
}
