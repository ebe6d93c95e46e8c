#include "clampless/pose.h"

#include "clampless/error.h"

#include <math.h>

cl_tf cl_tf_identity(void)
{
	return (cl_tf){ .r = { 1, 0, 0, 0, 1, 0, 0, 0, 1 }, .t = { 0, 0, 0 } };
}

cl_tf cl_tf_mul(const cl_tf *a, const cl_tf *b)
{
	cl_tf c;
	for (int i = 0; i < 3; i++) {
		for (int j = 0; j < 3; j++)
			c.r[3 * i + j] = a->r[3 * i] * b->r[j] + a->r[3 * i + 1] * b->r[3 + j] +
					 a->r[3 * i + 2] * b->r[6 + j];
		c.t[i] = a->r[3 * i] * b->t[0] + a->r[3 * i + 1] * b->t[1] + a->r[3 * i + 2] * b->t[2] + a->t[i];
	}
	return c;
}

cl_tf cl_tf_inv(const cl_tf *a)
{
	cl_tf c;
	for (int i = 0; i < 3; i++)
		for (int j = 0; j < 3; j++)
			c.r[3 * i + j] = a->r[3 * j + i];
	for (int i = 0; i < 3; i++)
		c.t[i] = -(c.r[3 * i] * a->t[0] + c.r[3 * i + 1] * a->t[1] + c.r[3 * i + 2] * a->t[2]);
	return c;
}

void cl_tf_rotate(const cl_tf *T, const double v[3], double out[3])
{
	double x = v[0], y = v[1], z = v[2];
	for (int i = 0; i < 3; i++)
		out[i] = T->r[3 * i] * x + T->r[3 * i + 1] * y + T->r[3 * i + 2] * z;
}

void cl_tf_apply(const cl_tf *T, const double p[3], double out[3])
{
	cl_tf_rotate(T, p, out);
	for (int i = 0; i < 3; i++)
		out[i] += T->t[i];
}

int cl_tf_from_m16(const double m[16], const char *what, cl_tf *out)
{
	const char *w = what ? what : "transform";
	for (int i = 0; i < 16; i++)
		if (!isfinite(m[i]))
			return cl_errorf(-CL_EFORMAT, "%s: element %d is not a finite number", w, i);
	if (m[12] != 0 || m[13] != 0 || m[14] != 0 || m[15] != 1)
		return cl_errorf(-CL_EFORMAT, "%s: last row must be 0 0 0 1", w);
	cl_tf T;
	for (int i = 0; i < 3; i++) {
		for (int j = 0; j < 3; j++)
			T.r[3 * i + j] = m[4 * i + j];
		T.t[i] = m[4 * i + 3];
	}
	/* R * R^T = I and det R = +1: anything else is a reflection or a scaled matrix, not a pose. */
	for (int i = 0; i < 3; i++)
		for (int j = 0; j < 3; j++) {
			double d = T.r[3 * i] * T.r[3 * j] + T.r[3 * i + 1] * T.r[3 * j + 1] + T.r[3 * i + 2] * T.r[3 * j + 2];
			if (fabs(d - (i == j)) > 1e-6)
				return cl_errorf(-CL_EFORMAT, "%s: rotation part is not orthonormal", w);
		}
	const double *r = T.r;
	double det = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6]) +
		     r[2] * (r[3] * r[7] - r[4] * r[6]);
	if (det < 0)
		return cl_errorf(-CL_EFORMAT, "%s: rotation part is a reflection (det -1)", w);
	*out = T;
	return 0;
}

void cl_tf_to_m16(const cl_tf *T, double m[16])
{
	for (int i = 0; i < 3; i++) {
		for (int j = 0; j < 3; j++)
			m[4 * i + j] = T->r[3 * i + j];
		m[4 * i + 3] = T->t[i];
	}
	m[12] = m[13] = m[14] = 0;
	m[15] = 1;
}

cl_quat cl_quat_normalize(cl_quat q)
{
	double n = sqrt(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z);
	if (!(n > 0))
		return (cl_quat){ 1, 0, 0, 0 };
	return (cl_quat){ q.w / n, q.x / n, q.y / n, q.z / n };
}

cl_quat cl_quat_mul(cl_quat a, cl_quat b)
{
	return (cl_quat){
		a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
		a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
		a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
		a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
	};
}

cl_tf cl_tf_from_quat(cl_quat q, const double t[3])
{
	q = cl_quat_normalize(q);
	double w = q.w, x = q.x, y = q.y, z = q.z;
	cl_tf T = { .r = {
			    1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
			    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
			    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
		    } };
	for (int i = 0; i < 3; i++)
		T.t[i] = t ? t[i] : 0;
	return T;
}

cl_quat cl_tf_quat(const cl_tf *T)
{
	/* Shepperd's method: pick the largest diagonal term so the square root is well conditioned. */
	const double *r = T->r;
	double tr = r[0] + r[4] + r[8];
	cl_quat q;
	if (tr > 0) {
		double s = sqrt(tr + 1.0) * 2;
		q = (cl_quat){ 0.25 * s, (r[7] - r[5]) / s, (r[2] - r[6]) / s, (r[3] - r[1]) / s };
	} else if (r[0] > r[4] && r[0] > r[8]) {
		double s = sqrt(1.0 + r[0] - r[4] - r[8]) * 2;
		q = (cl_quat){ (r[7] - r[5]) / s, 0.25 * s, (r[1] + r[3]) / s, (r[2] + r[6]) / s };
	} else if (r[4] > r[8]) {
		double s = sqrt(1.0 + r[4] - r[0] - r[8]) * 2;
		q = (cl_quat){ (r[2] - r[6]) / s, (r[1] + r[3]) / s, 0.25 * s, (r[5] + r[7]) / s };
	} else {
		double s = sqrt(1.0 + r[8] - r[0] - r[4]) * 2;
		q = (cl_quat){ (r[3] - r[1]) / s, (r[2] + r[6]) / s, (r[5] + r[7]) / s, 0.25 * s };
	}
	if (q.w < 0)
		q = (cl_quat){ -q.w, -q.x, -q.y, -q.z };
	return cl_quat_normalize(q);
}

cl_tf cl_tf_from_axis_angle(const double axis[3], double angle, const double t[3])
{
	double n = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
	if (!(n > 0))
		return cl_tf_from_quat((cl_quat){ 1, 0, 0, 0 }, t);
	double s = sin(angle / 2) / n;
	return cl_tf_from_quat((cl_quat){ cos(angle / 2), axis[0] * s, axis[1] * s, axis[2] * s }, t);
}

cl_tf cl_tf_from_rpy(double roll, double pitch, double yaw, const double t[3])
{
	cl_quat qx = { cos(roll / 2), sin(roll / 2), 0, 0 };
	cl_quat qy = { cos(pitch / 2), 0, sin(pitch / 2), 0 };
	cl_quat qz = { cos(yaw / 2), 0, 0, sin(yaw / 2) };
	return cl_tf_from_quat(cl_quat_mul(qz, cl_quat_mul(qy, qx)), t);
}

cl_quat cl_quat_slerp(cl_quat a, cl_quat b, double s)
{
	double d = a.w * b.w + a.x * b.x + a.y * b.y + a.z * b.z;
	/* q and -q are one rotation: take the short way round. */
	if (d < 0) {
		b = (cl_quat){ -b.w, -b.x, -b.y, -b.z };
		d = -d;
	}
	double wa, wb;
	if (d > 0.9995) { /* nearly parallel: linear interpolation is exact to rounding and avoids 0/0 */
		wa = 1 - s;
		wb = s;
	} else {
		double th = acos(d), st = sin(th);
		wa = sin((1 - s) * th) / st;
		wb = sin(s * th) / st;
	}
	return cl_quat_normalize((cl_quat){ wa * a.w + wb * b.w, wa * a.x + wb * b.x, wa * a.y + wb * b.y,
					   wa * a.z + wb * b.z });
}

double cl_tf_angle_between(const cl_tf *a, const cl_tf *b)
{
	/* R = Ra^T Rb; atan2 of its skew part's norm and (trace - 1) / 2 stays accurate near 0 and pi,
	 * where acos of the trace alone loses half the digits. */
	double R[9];
	for (int i = 0; i < 3; i++)
		for (int j = 0; j < 3; j++)
			R[3 * i + j] = a->r[i] * b->r[j] + a->r[3 + i] * b->r[3 + j] + a->r[6 + i] * b->r[6 + j];
	double sx = R[7] - R[5], sy = R[2] - R[6], sz = R[3] - R[1];
	double s = 0.5 * sqrt(sx * sx + sy * sy + sz * sz);
	double c = 0.5 * (R[0] + R[4] + R[8] - 1);
	return atan2(s, c);
}

double cl_tf_dist_between(const cl_tf *a, const cl_tf *b)
{
	double dx = a->t[0] - b->t[0], dy = a->t[1] - b->t[1], dz = a->t[2] - b->t[2];
	return sqrt(dx * dx + dy * dy + dz * dz);
}
