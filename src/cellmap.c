/* The Modbus register map's encodings and names (docs/modbus.md). */
#include "clampless/cellmap.h"

#include "clampless/error.h"

#include <math.h>
#include <string.h>

static const char *name_of(const char *const *names, int n, int v)
{
	return (v >= 0 && v < n && names[v]) ? names[v] : "?";
}

const char *cl_cellmap_cmd_name(int code)
{
	static const char *const names[CL_CMD_COUNT] = { "NONE", "MOVE_LINEAR", "MOVE_TO", "SWEEP",
							 "HOME", "ABORT",       "RESET" };
	return name_of(names, CL_CMD_COUNT, code);
}

const char *cl_cellmap_state_name(int state)
{
	static const char *const names[CL_STATE_COUNT] = { "IDLE", "MOVING", "DONE", "FAULT" };
	return name_of(names, CL_STATE_COUNT, state);
}

const char *cl_cellmap_fault_name(int fault)
{
	static const char *const names[CL_FAULT_COUNT] = { "NONE",   "ESTOP",       "WATCHDOG",
							   "MOTION", "VACUUM_LOST", "INTERNAL" };
	return name_of(names, CL_FAULT_COUNT, fault);
}

const char *cl_cellmap_result_name(int result)
{
	static const char *const names[CL_RESULT_COUNT] = { "ACCEPTED",    "BUSY",      "BAD_ARG",
							    "UNREACHABLE", "NOT_READY", "UNKNOWN_CMD" };
	return name_of(names, CL_RESULT_COUNT, result);
}

void cl_cellmap_put_u32(uint16_t regs[2], uint32_t v)
{
	regs[0] = (uint16_t)(v >> 16);
	regs[1] = (uint16_t)(v & 0xFFFFu);
}

uint32_t cl_cellmap_get_u32(const uint16_t regs[2])
{
	return ((uint32_t)regs[0] << 16) | regs[1];
}

void cl_cellmap_put_f32(uint16_t regs[2], float v)
{
	uint32_t u;
	memcpy(&u, &v, sizeof u); /* IEEE 754 binary32 on every target we build for */
	cl_cellmap_put_u32(regs, u);
}

float cl_cellmap_get_f32(const uint16_t regs[2])
{
	uint32_t u = cl_cellmap_get_u32(regs);
	float v;
	memcpy(&v, &u, sizeof v);
	return v;
}

void cl_cellmap_put_pose(uint16_t regs[14], const cl_tf *T)
{
	cl_quat q = cl_tf_quat(T);
	/* One hemisphere on the wire (qw >= 0), so equal rotations look equal in a register dump. */
	if (q.w < 0) {
		q.w = -q.w;
		q.x = -q.x;
		q.y = -q.y;
		q.z = -q.z;
	}
	const double v[7] = { T->t[0], T->t[1], T->t[2], q.w, q.x, q.y, q.z };
	for (int i = 0; i < 7; i++)
		cl_cellmap_put_f32(regs + 2 * i, (float)v[i]);
}

int cl_cellmap_get_pose(const uint16_t regs[14], const char *what, cl_tf *out)
{
	static const char *const field[7] = { "x", "y", "z", "qw", "qx", "qy", "qz" };
	double v[7];
	for (int i = 0; i < 7; i++) {
		v[i] = cl_cellmap_get_f32(regs + 2 * i);
		if (!isfinite(v[i]))
			return cl_errorf(-CL_EFORMAT, "%s: %s is not a finite number (registers 0x%04x 0x%04x)",
					 what, field[i], regs[2 * i], regs[2 * i + 1]);
	}
	double n = sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]);
	if (fabs(n - 1.0) > 1e-3)
		return cl_errorf(-CL_EFORMAT, "%s: quaternion norm %.6g is not 1 (w %g x %g y %g z %g)", what, n,
				 v[3], v[4], v[5], v[6]);
	cl_quat q = { v[3] / n, v[4] / n, v[5] / n, v[6] / n };
	*out = cl_tf_from_quat(q, v);
	return 0;
}
