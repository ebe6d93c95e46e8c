/* Pose sources: where the flange pose samples T_W_T that feed pose synchronisation (posesync.h) come from.
 *
 * "modbus": the cell I/O's status poll (cell_io.h), a few hundred Hz; each poll is one sample, stamped at the
 * middle of its round trip on CLOCK_MONOTONIC (the robot samples its pose while it answers; the robot's own ms
 * clock is too coarse to time a sweep by, so it only tells a fresh pose from a repeated one).
 * "can": the SocketCAN position stream (can.h), up to 1 kHz, stamped by the kernel; a position along the current
 * sweep line (struct cl_pose_line) becomes a pose on that line.
 *
 * The daemon's event loop owns both: it calls cl_pose_source_feed when the fd is readable (CAN) or on its poll
 * timer (Modbus), and feed pushes what arrived into a cl_posesync. A lost link or a bus-off resets the history
 * (cl_posesync_reset) so interpolation never bridges the gap. One thread a source; nothing here allocates
 * after open. */
#ifndef CLAMPLESS_POSE_SOURCE_H
#define CLAMPLESS_POSE_SOURCE_H

#include "clampless/can.h"
#include "clampless/cell_io.h"
#include "clampless/pose.h"
#include "clampless/posesync.h"

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

struct cl_pose_sample {
	int64_t host_ns; /* CLOCK_MONOTONIC */
	cl_tf T_W_T;
};

/* A straight sweep from flange pose a to b (T_W_T): position s mm from a lies at a's translation + s * unit(b - a),
 * orientation slerped from a's to b's by s / |b - a| (equal on a pure sweep). */
struct cl_pose_line {
	cl_tf a, b;
	double dir[3];     /* unit(b - a) */
	double length_mm;  /* |b - a| */
	double scale_mm;   /* mm per unit of the stream's position (can params' position_scale_mm) */
	double origin_mm;  /* the stream's position that corresponds to a, mm */
};
/* -CL_EINVAL when a and b are closer than 1 mm or not finite, or scale_mm <= 0. */
int cl_pose_line_init(struct cl_pose_line *line, const cl_tf *a, const cl_tf *b, double scale_mm, double origin_mm);
/* The pose at stream position pos (units); positions beyond the ends are clamped to a or b. */
cl_tf cl_pose_line_at(const struct cl_pose_line *line, int32_t pos);

/* The sample of a Modbus status: its pose at the middle of the round trip. */
void cl_pose_sample_from_status(const struct cl_cell_status *st, struct cl_pose_sample *out);

typedef struct cl_pose_source cl_pose_source;

struct cl_pose_source_ops {
	const char *name;
	/* The fd to watch (-1 when none yet / link down; the Modbus source is timer-driven). */
	int (*fd)(const cl_pose_source *src);
	/* Take up to max samples that have arrived, oldest first: the count (0 when none), or a negative error
	 * (link lost, bus-off) after which the caller should reset its history. Never blocks beyond the bound
	 * of the underlying call (one Modbus round trip). */
	int (*read)(cl_pose_source *src, struct cl_pose_sample *out, int max);
	void (*close)(cl_pose_source *src);
};

extern const struct cl_pose_source_ops cl_pose_source_modbus_ops;
extern const struct cl_pose_source_ops cl_pose_source_can_ops;

/* io stays the caller's (not closed by the source); each read is one cl_cell_io_poll. */
int cl_pose_source_open_modbus(cl_cell_io *io, cl_pose_source **out);
/* can stays the caller's. line may be NULL until the first sweep is known (positions are then dropped, counted). */
int cl_pose_source_open_can(cl_can *can, const struct cl_pose_line *line, cl_pose_source **out);
/* A new sweep line for the CAN source (NULL: none; positions are dropped). -CL_EUNSUPPORTED for Modbus. */
int cl_pose_source_set_line(cl_pose_source *src, const struct cl_pose_line *line);
void cl_pose_source_close(cl_pose_source *src); /* NULL: no-op */

int cl_pose_source_fd(const cl_pose_source *src);
int cl_pose_source_read(cl_pose_source *src, struct cl_pose_sample *out, int max);

/* Read what has arrived and push it into ps: the number pushed, or the read's error (ps is then reset).
 * A sample posesync refuses (not later than the last) is counted, not an error. */
int cl_pose_source_feed(cl_pose_source *src, cl_posesync *ps);

struct cl_pose_source_stats {
	uint64_t samples;     /* delivered */
	uint64_t repeated;    /* Modbus: same robot_ms as the last poll, dropped */
	uint64_t invalid;     /* CAN: not VALID, DEVICE_ERROR, or no line set: dropped */
	uint64_t refused;     /* posesync refused them */
	uint64_t resets;      /* histories reset after an error */
};
void cl_pose_source_get_stats(const cl_pose_source *src, struct cl_pose_source_stats *out);
/* Modbus: the status of the last successful read (the daemon's state machine uses the same poll). -CL_EEMPTY
 * before the first; -CL_EUNSUPPORTED for CAN. */
int cl_pose_source_last_status(const cl_pose_source *src, struct cl_cell_status *out);

#ifdef __cplusplus
}
#endif
#endif
