/* Rigid transforms and unit quaternions, in double precision.
 *
 * `T_a_b` maps points of frame b into frame a: p_a = R * p_b + t (DESIGN.md "Frames and units"), so
 * cl_tf_mul(T_a_b, T_b_c) = T_a_c. Millimetres and radians. On files and wires a transform is 16 numbers,
 * row-major, last row 0 0 0 1. Quaternions are (w, x, y, z), Hamilton convention, unit norm. */
#ifndef CLAMPLESS_POSE_H
#define CLAMPLESS_POSE_H

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_tf {
	double r[9]; /* rotation, row-major */
	double t[3]; /* translation, mm */
} cl_tf;

typedef struct cl_quat {
	double w, x, y, z;
} cl_quat;

cl_tf cl_tf_identity(void);
cl_tf cl_tf_mul(const cl_tf *a, const cl_tf *b);
cl_tf cl_tf_inv(const cl_tf *a);
/* out = T * p (point) */
void cl_tf_apply(const cl_tf *T, const double p[3], double out[3]);
/* out = R * v (direction) */
void cl_tf_rotate(const cl_tf *T, const double v[3], double out[3]);

/* From 16 row-major numbers; an error (cl_err_msg names `what`) when any is NaN, the last row is not
 * 0 0 0 1, or the rotation is not orthonormal with det +1 to within 1e-6. */
int cl_tf_from_m16(const double m[16], const char *what, cl_tf *out);
void cl_tf_to_m16(const cl_tf *T, double m[16]);

cl_tf cl_tf_from_quat(cl_quat q, const double t[3]);
cl_quat cl_tf_quat(const cl_tf *T);
/* Rotation about a unit axis by angle (rad), then translation t. */
cl_tf cl_tf_from_axis_angle(const double axis[3], double angle, const double t[3]);
/* Roll about x, pitch about y, yaw about z, applied in that order (R = Rz * Ry * Rx). */
cl_tf cl_tf_from_rpy(double roll, double pitch, double yaw, const double t[3]);

cl_quat cl_quat_normalize(cl_quat q);
cl_quat cl_quat_mul(cl_quat a, cl_quat b);
/* Shortest-arc spherical interpolation, s in [0, 1]: s = 0 gives a, s = 1 gives b (or -b, the same rotation). */
cl_quat cl_quat_slerp(cl_quat a, cl_quat b, double s);

/* Rotation angle of a^-1 * b, in [0, pi]; and the distance between the translations. */
double cl_tf_angle_between(const cl_tf *a, const cl_tf *b);
double cl_tf_dist_between(const cl_tf *a, const cl_tf *b);

#ifdef __cplusplus
}
#endif
#endif
