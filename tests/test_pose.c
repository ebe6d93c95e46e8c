/* Rigid transforms and quaternions. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/pose.h"

#include <math.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))

static void compose_and_invert(void **state)
{
	(void)state;
	double t1[3] = { 10, -20, 30 }, t2[3] = { 1, 2, 3 };
	cl_tf a = cl_tf_from_rpy(0.3, -0.7, 2.1, t1), b = cl_tf_from_rpy(-1.2, 0.4, -0.2, t2);
	cl_tf ab = cl_tf_mul(&a, &b);
	double p[3] = { 5, 6, 7 }, q[3], r[3], s[3];
	cl_tf_apply(&b, p, q);
	cl_tf_apply(&a, q, r);
	cl_tf_apply(&ab, p, s);
	for (int i = 0; i < 3; i++)
		assert_near(r[i], s[i], 1e-9);
	cl_tf ai = cl_tf_inv(&a), id = cl_tf_mul(&a, &ai);
	cl_tf I = cl_tf_identity();
	assert_near(cl_tf_angle_between(&id, &I), 0, 1e-7);
	assert_near(cl_tf_dist_between(&id, &I), 0, 1e-9);
	double z[3] = { 0, 0, 1 }, rz[3];
	cl_tf rot = cl_tf_from_axis_angle(z, M_PI / 2, NULL);
	double x[3] = { 1, 0, 0 };
	cl_tf_rotate(&rot, x, rz);
	assert_near(rz[0], 0, 1e-12);
	assert_near(rz[1], 1, 1e-12);
	assert_near(cl_tf_angle_between(&rot, &I), M_PI / 2, 1e-9);
}

static void quaternions(void **state)
{
	(void)state;
	cl_tf a = cl_tf_from_rpy(0.3, -0.7, 2.1, NULL);
	cl_quat q = cl_tf_quat(&a);
	cl_tf b = cl_tf_from_quat(q, NULL);
	assert_near(cl_tf_angle_between(&a, &b), 0, 1e-7);
	/* rotations near 180 degrees take the other branches of the conversion */
	double axes[3][3] = { { 1, 0, 0 }, { 0, 1, 0 }, { 0.6, 0, 0.8 } };
	for (int i = 0; i < 3; i++) {
		cl_tf r = cl_tf_from_axis_angle(axes[i], M_PI - 1e-3, NULL);
		cl_quat rq = cl_tf_quat(&r);
		cl_tf back = cl_tf_from_quat(rq, NULL);
		assert_near(cl_tf_angle_between(&r, &back), 0, 1e-7);
	}
	/* slerp takes the short way round: from +170 to -170 degrees about z passes through 180 */
	double z[3] = { 0, 0, 1 };
	cl_tf p = cl_tf_from_axis_angle(z, 170 * M_PI / 180, NULL), m = cl_tf_from_axis_angle(z, -170 * M_PI / 180, NULL);
	cl_quat mid = cl_quat_slerp(cl_tf_quat(&p), cl_tf_quat(&m), 0.5);
	cl_tf half = cl_tf_from_quat(mid, NULL), want = cl_tf_from_axis_angle(z, M_PI, NULL);
	assert_near(cl_tf_angle_between(&half, &want), 0, 1e-7);
	cl_quat end = cl_quat_slerp(cl_tf_quat(&p), cl_tf_quat(&m), 1.0);
	cl_tf e = cl_tf_from_quat(end, NULL);
	assert_near(cl_tf_angle_between(&e, &m), 0, 1e-7);
}

static void m16_validation(void **state)
{
	(void)state;
	double t[3] = { 1, 2, 3 };
	cl_tf a = cl_tf_from_rpy(0.1, 0.2, 0.3, t), b;
	double m[16];
	cl_tf_to_m16(&a, m);
	assert_int_equal(cl_tf_from_m16(m, "T_P_M", &b), 0);
	assert_near(cl_tf_angle_between(&a, &b), 0, 1e-9);
	m[5] *= 2;
	assert_int_equal(cl_tf_from_m16(m, "T_P_M", &b), -CL_EFORMAT);
	cl_tf_to_m16(&a, m);
	m[3] = NAN;
	assert_int_equal(cl_tf_from_m16(m, "T_P_M", &b), -CL_EFORMAT);
	cl_tf_to_m16(&a, m);
	m[15] = 2;
	assert_int_equal(cl_tf_from_m16(m, "T_P_M", &b), -CL_EFORMAT);
	double refl[16] = { -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1 };
	assert_int_equal(cl_tf_from_m16(refl, "T_P_M", &b), -CL_EFORMAT);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(compose_and_invert),
		cmocka_unit_test(quaternions),
		cmocka_unit_test(m16_validation),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
