/* Cell I/O: the robot's motion handshake, its flange pose, the gripper's vacuum, the conveyor, the laser.
 *
 * A backend is an ops table picked by name in the configuration; "modbus" (drivers/io_modbus.c) speaks the
 * register map of docs/modbus.md over Modbus TCP. The daemon runs it from its one event-loop thread: every call
 * returns within a bound set by the configuration (response_timeout_ms per request, ack_timeout_ms for a send,
 * connect_timeout_ms for a reconnect attempt), none sleeps beyond that, none is thread-safe: one thread a handle.
 *
 * Poses are T_W_T: the tool flange T in the robot base W, mm and unit quaternions (pose.h).
 *
 * Link loss is not fatal. Every call that finds the link down, or loses it, returns -CL_EIO (or -CL_ETIMEOUT)
 * with a message, and the handle reconnects on a later call, with a delay that doubles from reconnect_min_ms to
 * reconnect_max_ms; a call made before the delay is up returns -CL_EIO at once without touching the network. On
 * reconnect it checks the peer's map magic and version and resumes the command handshake so that a command the
 * robot has already taken is never sent again under a new number (docs/modbus.md "The handshake"). A peer that
 * answers garbage (wrong magic or version, values out of range, a non-finite pose) is disconnected and the
 * call returns -CL_EPROTO. A Modbus exception reply returns -CL_EPROTO naming the exception; the link stays. */
#ifndef CLAMPLESS_CELL_IO_H
#define CLAMPLESS_CELL_IO_H

#include "clampless/cellmap.h"
#include "clampless/config.h"
#include "clampless/pose.h"

#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_cell_io cl_cell_io;

/* The outputs a client sets (the map's coils). */
enum cl_cell_output {
	CL_OUT_VACUUM = CL_COIL_VACUUM,
	CL_OUT_CONVEYOR = CL_COIL_CONVEYOR,
	CL_OUT_LASER = CL_COIL_LASER,
	CL_OUT_PALLET_RELEASE = CL_COIL_PALLET_RELEASE,
	CL_OUT_COUNT = CL_COIL_COUNT
};

/* One poll: the robot's status, the cell's inputs and outputs and the flange pose, from ONE read. */
struct cl_cell_status {
	int64_t host_ns;    /* CLOCK_MONOTONIC when the reply arrived, ns */
	int64_t rtt_ns;     /* request sent to reply arrived: the pose was sampled inside this window */
	uint32_t robot_ms;  /* the robot's own clock when it sampled the pose (CL_IR_TIME_MS), wraps */
	cl_tf T_W_T;        /* flange pose at robot_ms */
	int state;          /* enum cl_cellmap_state */
	int fault;          /* enum cl_cellmap_fault */
	int result;         /* enum cl_cellmap_result: verdict on ack_seq */
	uint16_t ack_seq;   /* last sequence number the robot took */
	uint16_t done_seq;  /* last sequence number that finished */
	uint16_t inputs;    /* bit CL_DI_* */
	uint16_t outputs;   /* bit CL_COIL_* as the server holds them */
	uint16_t heartbeat_echo;
	/* Decoded inputs, for readability. */
	bool vacuum_ok, pallet_in_pos, robot_ready, fault_active, estop;
};

/* A motion command. Poses are T_W_T; b is used by SWEEP only. */
struct cl_cell_cmd {
	int code;          /* enum cl_cellmap_cmd */
	double speed_mm_s; /* > 0 for MOVE_LINEAR, MOVE_TO, SWEEP, HOME */
	cl_tf a, b;
};

/* What became of a command, from a status (see cl_cell_io_cmd_outcome). */
enum cl_cell_outcome {
	CL_OUTCOME_PENDING = 0, /* taken, not finished */
	CL_OUTCOME_DONE = 1,    /* DONE_SEQ == seq */
	CL_OUTCOME_FAILED = -1, /* FAULT, or superseded (ACK_SEQ moved past it) while DONE_SEQ != seq */
};

/* A backend. Every op but fd may be NULL when the backend lacks it ("not supported", -CL_EUNSUPPORTED). */
struct cl_cell_io_ops {
	const char *name;
	/* Read the backend's keys from `section` of cfg and connect. A backend that cannot reach its peer yet
	 * still opens (the link comes up on a later call) unless the configuration itself is wrong. */
	int (*open)(const cl_config *cfg, const char *section, cl_cell_io **out);
	void (*close)(cl_cell_io *io);
	/* One round trip: fill *st. Also writes the heartbeat when it is due (a second request, every
	 * heartbeat_ms), and reconnects when the link is down and its delay is up. */
	int (*poll)(cl_cell_io *io, struct cl_cell_status *st);
	/* Write the command under the next sequence number (stored in *seq first, even on failure) and return once
	 * the robot acknowledged it: 0 if accepted, -CL_EREFUSED (the robot's verdict named) if rejected. On link
	 * loss it reconnects once at once and resumes the same seq; past ack_timeout_ms it gives up and the
	 * command is abandoned, never resent (if the robot did take it, later polls show ack_seq == *seq). The
	 * command's completion is the caller's to watch, on later polls (cl_cell_io_cmd_outcome). */
	int (*send)(cl_cell_io *io, const struct cl_cell_cmd *cmd, uint16_t *seq);
	int (*set_output)(cl_cell_io *io, enum cl_cell_output out, bool on);
	/* The socket to watch for readability / hang-up in an event loop, -1 while the link is down. It changes on
	 * reconnect: see cl_cell_io_set_fd_callback. Between calls no reply is outstanding, so the fd turning
	 * readable means the peer closed the link or sent bytes unasked: call poll, which finds out and reports. */
	int (*fd)(const cl_cell_io *io);
};

extern const struct cl_cell_io_ops cl_cell_io_modbus_ops;

/* Open backend `backend` ("modbus"), reading section `section` (e.g. "modbus") of cfg. */
int cl_cell_io_open(const char *backend, const cl_config *cfg, const char *section, cl_cell_io **out);
/* Open with the backend named by `section.backend` (default "modbus"). */
int cl_cell_io_open_config(const cl_config *cfg, const char *section, cl_cell_io **out);
void cl_cell_io_close(cl_cell_io *io); /* NULL: no-op */

const struct cl_cell_io_ops *cl_cell_io_backend(const cl_cell_io *io);
int cl_cell_io_poll(cl_cell_io *io, struct cl_cell_status *st);
int cl_cell_io_send(cl_cell_io *io, const struct cl_cell_cmd *cmd, uint16_t *seq);
int cl_cell_io_set_output(cl_cell_io *io, enum cl_cell_output out, bool on);
int cl_cell_io_fd(const cl_cell_io *io);

/* Called with the old and the new fd (-1 for none) whenever the backend's socket changes, so an event loop
 * can move its registration. Called from inside the op that reconnects or disconnects. */
typedef void (*cl_cell_io_fd_fn)(cl_cell_io *io, int old_fd, int new_fd, void *user);
void cl_cell_io_set_fd_callback(cl_cell_io *io, cl_cell_io_fd_fn fn, void *user);

/* The configured poll period (1000 / poll_hz), ms; what the daemon's timer should use. */
double cl_cell_io_poll_period_ms(const cl_cell_io *io);

/* Link and protocol counters since open. */
struct cl_cell_io_stats {
	uint64_t polls, poll_errors, sends, timeouts, exceptions, garbage, reconnects, resends;
	bool link_up;
};
void cl_cell_io_stats(const cl_cell_io *io, struct cl_cell_io_stats *out);

/* Outcome of command `seq` judged from a status (pure function). */
enum cl_cell_outcome cl_cell_io_cmd_outcome(const struct cl_cell_status *st, uint16_t seq);

/* Blocking helpers for the CLI and tests (the daemon does not use these: it watches polls from its loop).
 * move_wait: send, then poll every poll period until the command is done (0), failed (-CL_EREFUSED naming
 * the state, fault and result) or timeout_ms has passed (-CL_ETIMEOUT); link drops inside are ridden out.
 * [out] st (may be NULL): the last status. */
int cl_cell_io_move_wait(cl_cell_io *io, const struct cl_cell_cmd *cmd, int timeout_ms, struct cl_cell_status *st);
/* Poll until (inputs & mask) == (want & mask) or timeout_ms (-CL_ETIMEOUT). */
int cl_cell_io_wait_inputs(cl_cell_io *io, uint16_t mask, uint16_t want, int timeout_ms, struct cl_cell_status *st);

/* CLOCK_MONOTONIC now, ns. */
int64_t cl_cell_io_now_ns(void);

#ifdef __cplusplus
}
#endif
#endif
