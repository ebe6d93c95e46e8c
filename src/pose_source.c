/* Pose sources feeding pose synchronisation: the Modbus status poll and the CAN position stream
 * (pose_source.h). */
#include "clampless/pose_source.h"

#include "clampless/error.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

struct cl_pose_source {
	const struct cl_pose_source_ops *ops;
	cl_cell_io *io;
	cl_can *can;
	bool have_line, have_last;
	struct cl_pose_line line;
	struct cl_cell_status last;
	struct cl_pose_source_stats stats;
};

int cl_pose_line_init(struct cl_pose_line *line, const cl_tf *a, const cl_tf *b, double scale_mm, double origin_mm)
{
	if (!line || !a || !b)
		return cl_errorf(-CL_EINVAL, "pose_line_init: NULL argument");
	double d[3], n2 = 0;
	for (int i = 0; i < 3; i++) {
		d[i] = b->t[i] - a->t[i];
		n2 += d[i] * d[i];
	}
	double len = sqrt(n2);
	if (!isfinite(len) || len < 1.0)
		return cl_errorf(-CL_EINVAL, "pose line: a and b are %g mm apart, want a finite length >= 1 mm", len);
	if (!(isfinite(scale_mm) && scale_mm > 0) || !isfinite(origin_mm))
		return cl_errorf(-CL_EINVAL, "pose line: scale_mm %g must be > 0 and origin_mm %g finite", scale_mm,
				 origin_mm);
	line->a = *a;
	line->b = *b;
	for (int i = 0; i < 3; i++)
		line->dir[i] = d[i] / len;
	line->length_mm = len;
	line->scale_mm = scale_mm;
	line->origin_mm = origin_mm;
	return 0;
}

cl_tf cl_pose_line_at(const struct cl_pose_line *line, int32_t pos)
{
	double s = (double)pos * line->scale_mm - line->origin_mm;
	if (s < 0)
		s = 0;
	if (s > line->length_mm)
		s = line->length_mm;
	double t[3];
	for (int i = 0; i < 3; i++)
		t[i] = line->a.t[i] + s * line->dir[i];
	cl_quat q = cl_quat_slerp(cl_tf_quat(&line->a), cl_tf_quat(&line->b), s / line->length_mm);
	return cl_tf_from_quat(q, t);
}

void cl_pose_sample_from_status(const struct cl_cell_status *st, struct cl_pose_sample *out)
{
	out->host_ns = st->host_ns - st->rtt_ns / 2;
	out->T_W_T = st->T_W_T;
}

/* --- modbus ---------------------------------------------------------------------------------------------- */

static int mb_fd(const cl_pose_source *src)
{
	return cl_cell_io_fd(src->io);
}

static int mb_read(cl_pose_source *src, struct cl_pose_sample *out, int max)
{
	if (max < 1)
		return 0;
	struct cl_cell_status st;
	int rc = cl_cell_io_poll(src->io, &st);
	if (rc < 0)
		return rc;
	bool repeated = src->have_last && st.robot_ms == src->last.robot_ms;
	src->last = st;
	src->have_last = true;
	if (repeated) {
		/* the robot has not sampled its pose since the last poll: a second stamp would misdate it */
		src->stats.repeated++;
		return 0;
	}
	cl_pose_sample_from_status(&st, out);
	src->stats.samples++;
	return 1;
}

static void src_close(cl_pose_source *src)
{
	free(src);
}

const struct cl_pose_source_ops cl_pose_source_modbus_ops = {
	.name = "modbus",
	.fd = mb_fd,
	.read = mb_read,
	.close = src_close,
};

/* --- can --------------------------------------------------------------------------------------------------- */

static int can_fd(const cl_pose_source *src)
{
	return cl_can_fd(src->can);
}

static int can_read(cl_pose_source *src, struct cl_pose_sample *out, int max)
{
	int n = 0;
	for (int tries = 0; n < max && tries < 2 * max + 64; tries++) {
		struct cl_can_event ev;
		int rc = cl_can_recv(src->can, &ev);
		if (rc == -CL_EEMPTY)
			break;
		if (rc == -CL_EPROTO)
			continue; /* a malformed frame, counted by the CAN handle */
		if (rc < 0)
			return rc; /* bus-off or the socket failed */
		if (ev.kind != CL_CAN_POSITION)
			continue;
		if (!src->have_line || !(ev.u.pos.flags & CL_CAN_POS_VALID) ||
		    (ev.u.pos.flags & CL_CAN_POS_DEVICE_ERROR)) {
			src->stats.invalid++;
			continue;
		}
		out[n].host_ns = ev.host_ns;
		out[n].T_W_T = cl_pose_line_at(&src->line, ev.u.pos.pos_um);
		n++;
	}
	src->stats.samples += (uint64_t)n;
	return n;
}

const struct cl_pose_source_ops cl_pose_source_can_ops = {
	.name = "can",
	.fd = can_fd,
	.read = can_read,
	.close = src_close,
};

/* --- common ------------------------------------------------------------------------------------------------ */

static int alloc_src(const struct cl_pose_source_ops *ops, cl_pose_source **out)
{
	cl_pose_source *s = calloc(1, sizeof *s);
	if (!s)
		return cl_errorf(-ENOMEM, "pose source: out of memory");
	s->ops = ops;
	*out = s;
	return 0;
}

int cl_pose_source_open_modbus(cl_cell_io *io, cl_pose_source **out)
{
	if (!io || !out)
		return cl_errorf(-CL_EINVAL, "pose_source_open_modbus: NULL argument");
	int rc = alloc_src(&cl_pose_source_modbus_ops, out);
	if (rc == 0)
		(*out)->io = io;
	return rc;
}

int cl_pose_source_open_can(cl_can *can, const struct cl_pose_line *line, cl_pose_source **out)
{
	if (!can || !out)
		return cl_errorf(-CL_EINVAL, "pose_source_open_can: NULL argument");
	int rc = alloc_src(&cl_pose_source_can_ops, out);
	if (rc < 0)
		return rc;
	(*out)->can = can;
	return cl_pose_source_set_line(*out, line);
}

int cl_pose_source_set_line(cl_pose_source *src, const struct cl_pose_line *line)
{
	if (!src)
		return cl_errorf(-CL_EINVAL, "pose_source_set_line: NULL source");
	if (src->ops != &cl_pose_source_can_ops)
		return cl_errorf(-CL_EUNSUPPORTED, "pose source '%s' has no sweep line", src->ops->name);
	src->have_line = line != NULL;
	if (line)
		src->line = *line;
	return 0;
}

void cl_pose_source_close(cl_pose_source *src)
{
	if (src)
		src->ops->close(src);
}

int cl_pose_source_fd(const cl_pose_source *src)
{
	return src ? src->ops->fd(src) : -1;
}

int cl_pose_source_read(cl_pose_source *src, struct cl_pose_sample *out, int max)
{
	if (!src || !out)
		return cl_errorf(-CL_EINVAL, "pose_source_read: NULL argument");
	return src->ops->read(src, out, max);
}

int cl_pose_source_feed(cl_pose_source *src, cl_posesync *ps)
{
	if (!src || !ps)
		return cl_errorf(-CL_EINVAL, "pose_source_feed: NULL argument");
	struct cl_pose_sample buf[64];
	int pushed = 0;
	for (int round = 0; round < 16; round++) {
		int n = src->ops->read(src, buf, 64);
		if (n < 0) {
			cl_posesync_reset(ps);
			src->stats.resets++;
			return n;
		}
		for (int i = 0; i < n; i++) {
			if (cl_posesync_push(ps, buf[i].host_ns, &buf[i].T_W_T) < 0)
				src->stats.refused++;
			else
				pushed++;
		}
		if (n < 64)
			break;
	}
	return pushed;
}

void cl_pose_source_get_stats(const cl_pose_source *src, struct cl_pose_source_stats *out)
{
	if (!out)
		return;
	if (!src)
		memset(out, 0, sizeof *out);
	else
		*out = src->stats;
}

int cl_pose_source_last_status(const cl_pose_source *src, struct cl_cell_status *out)
{
	if (!src || !out)
		return cl_errorf(-CL_EINVAL, "pose_source_last_status: NULL argument");
	if (src->ops != &cl_pose_source_modbus_ops)
		return cl_errorf(-CL_EUNSUPPORTED, "pose source '%s' has no cell status", src->ops->name);
	if (!src->have_last)
		return -CL_EEMPTY;
	*out = src->last;
	return 0;
}
