/* Cell I/O over Modbus TCP: the register map's encoding, and drivers/io_modbus.c against the reference map
 * server (tests/support/cellmap_server.c) on a free loopback port, well-behaved and misbehaving. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include "clampless/cell_io.h"
#include "clampless/cellmap.h"
#include "clampless/error.h"
#include "clampless/evloop.h"
#include "clampless/log.h"
#include "support/cellmap_server.h"
#include "support/proc.h"

#include <arpa/inet.h>
#include <sys/epoll.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdlib.h>
#include <netinet/tcp.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

static void sleep_ms(int ms)
{
	struct timespec ts = { ms / 1000, (long)(ms % 1000) * 1000000L };
	nanosleep(&ts, NULL);
}

static int64_t ms_since(int64_t t0)
{
	return (cl_cell_io_now_ns() - t0) / 1000000;
}

/* ---- the map's encoding --------------------------------------------------------------------------------- */

static void test_f32_word_order(void **state)
{
	(void)state;
	uint16_t r[2];
	cl_cellmap_put_f32(r, 1.0f);
	assert_int_equal(r[0], 0x3F80);
	assert_int_equal(r[1], 0x0000);
	cl_cellmap_put_f32(r, -235.5f);
	assert_int_equal(r[0], 0xC36B);
	assert_int_equal(r[1], 0x8000);
	assert_true(cl_cellmap_get_f32(r) == -235.5f);
	cl_cellmap_put_u32(r, 0x12345678u);
	assert_int_equal(r[0], 0x1234);
	assert_int_equal(r[1], 0x5678);
	assert_int_equal(cl_cellmap_get_u32(r), 0x12345678u);
}

static void test_pose_roundtrip(void **state)
{
	(void)state;
	const double axis[3] = { 0.3, -0.5, 0.81 }, t[3] = { 512.25, -130.5, 299.75 };
	double n = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
	const double u[3] = { axis[0] / n, axis[1] / n, axis[2] / n };
	cl_tf T = cl_tf_from_axis_angle(u, 2.9, t), back;
	uint16_t r[14];
	cl_cellmap_put_pose(r, &T);
	assert_true(cl_cellmap_get_f32(r + 6) >= 0); /* qw >= 0 on the wire */
	assert_int_equal(cl_cellmap_get_pose(r, "test", &back), 0);
	assert_true(cl_tf_dist_between(&T, &back) < 1e-4);   /* float32 at 0.5 m: ~30 nm */
	assert_true(cl_tf_angle_between(&T, &back) < 1e-6);

	uint16_t bad[14];
	memcpy(bad, r, sizeof bad);
	bad[2] = 0x7FC0; /* y = NaN */
	bad[3] = 0;
	assert_int_equal(cl_cellmap_get_pose(bad, "target", &back), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "target: y"));
	memcpy(bad, r, sizeof bad);
	cl_cellmap_put_f32(bad + 6, 0.5f); /* qw off: norm != 1 */
	assert_int_equal(cl_cellmap_get_pose(bad, "target", &back), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "quaternion norm"));
	assert_string_equal(cl_cellmap_cmd_name(CL_CMD_SWEEP), "SWEEP");
	assert_string_equal(cl_cellmap_result_name(99), "?");
}

static void test_outcome(void **state)
{
	(void)state;
	struct cl_cell_status st;
	memset(&st, 0, sizeof st);
	st.ack_seq = 7, st.done_seq = 6, st.state = CL_STATE_MOVING;
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 7), CL_OUTCOME_PENDING);
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 8), CL_OUTCOME_PENDING); /* not taken yet */
	st.done_seq = 7, st.state = CL_STATE_DONE;
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 7), CL_OUTCOME_DONE);
	st.ack_seq = 8, st.done_seq = 8; /* 7 done earlier, then 8 (ABORT) */
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 6), CL_OUTCOME_FAILED);
	st.ack_seq = 9, st.result = CL_RESULT_BUSY;
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 9), CL_OUTCOME_FAILED);
	st.ack_seq = 10, st.result = 0, st.state = CL_STATE_FAULT;
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 10), CL_OUTCOME_FAILED);
	/* across the wrap: 65535 -> 1 */
	st.ack_seq = 1, st.done_seq = 1, st.state = CL_STATE_DONE, st.result = 0;
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 65535), CL_OUTCOME_FAILED);
	assert_int_equal(cl_cell_io_cmd_outcome(&st, 2), CL_OUTCOME_PENDING);
	assert_int_equal(cl_cellmap_seq_next(65535), 1);
	assert_int_equal(cl_cellmap_seq_next(0), 1);
}

/* ---- the client against the map server ------------------------------------------------------------------ */

struct fix {
	cellmap_server *srv;
	cl_config *cfg;
	cl_cell_io *io;
	cl_tf home;
	int fd_changes, last_new_fd;
};

static int open_cfg(struct fix *f, int port, const char *extra)
{
	char text[1024];
	snprintf(text, sizeof text,
		 "modbus = { host = \"127.0.0.1\"; port = %d; unit_id = 1; response_timeout_ms = 200;\n"
		 "  connect_timeout_ms = 500; heartbeat_ms = 20; watchdog_ms = 600; ack_timeout_ms = 500;\n"
		 "  reconnect_min_ms = 20; reconnect_max_ms = 160; poll_hz = 500.0; %s };\n",
		 port, extra ? extra : "");
	int rc = cl_config_parse(text, "test.conf", &f->cfg);
	if (rc < 0)
		return rc;
	return cl_cell_io_open("modbus", f->cfg, "modbus", &f->io);
}

static void on_fd(cl_cell_io *io, int old_fd, int new_fd, void *user)
{
	(void)io;
	(void)old_fd;
	struct fix *f = user;
	f->fd_changes++;
	f->last_new_fd = new_fd;
}

static int setup(void **state)
{
	static struct fix f;
	memset(&f, 0, sizeof f);
	const double t[3] = { 400.0, 0.0, 500.0 }, x[3] = { 1, 0, 0 };
	f.home = cl_tf_from_axis_angle(x, M_PI, t); /* tool pointing down */
	if (cellmap_server_start(&f.home, &f.srv) < 0)
		return -1;
	if (open_cfg(&f, cellmap_server_port(f.srv), NULL) < 0) {
		fprintf(stderr, "open: %s\n", cl_err_msg());
		return -1;
	}
	cl_cell_io_set_fd_callback(f.io, on_fd, &f);
	*state = &f;
	return 0;
}

static int teardown(void **state)
{
	struct fix *f = *state;
	cl_cell_io_close(f->io);
	cl_config_destroy(f->cfg);
	cellmap_server_stop(f->srv);
	return 0;
}

static void test_poll_reads_pose_and_map(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	int64_t before = cl_cell_io_now_ns();
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	assert_true(st.host_ns >= before && st.host_ns <= cl_cell_io_now_ns());
	assert_true(st.rtt_ns > 0 && st.rtt_ns < 60 * 1000000LL);
	assert_int_equal(st.state, CL_STATE_IDLE);
	assert_true(st.robot_ready);
	assert_false(st.estop);
	assert_true(cl_tf_dist_between(&st.T_W_T, &f->home) < 1e-4);
	assert_true(cl_tf_angle_between(&st.T_W_T, &f->home) < 1e-6);
	/* the robot's clock advances between polls */
	sleep_ms(15);
	struct cl_cell_status st2;
	assert_int_equal(cl_cell_io_poll(f->io, &st2), 0);
	assert_true(st2.robot_ms - st.robot_ms >= 10);
	assert_true(st2.host_ns > st.host_ns);
	/* Nagle off on the client socket: a poll is one small segment, never held back */
	int fd = cl_cell_io_fd(f->io), v = 0;
	socklen_t l = sizeof v;
	assert_true(fd >= 0);
	assert_int_equal(getsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &v, &l), 0);
	assert_true(v != 0);
	/* the client armed the server's watchdog from the configuration */
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.hr[CL_HR_WATCHDOG_MS], 600);
	assert_int_equal(si.client_nodelay, 1);
	assert_true(fabs(cl_cell_io_poll_period_ms(f->io) - 2.0) < 1e-9);
}

static void test_move_linear_once(void **state)
{
	struct fix *f = *state;
	struct cl_cell_cmd cmd = { .code = CL_CMD_MOVE_LINEAR, .speed_mm_s = 100.0 };
	const double t[3] = { 450.0, -60.0, 320.0 }, z[3] = { 0, 0, 1 };
	cl_tf turn = cl_tf_from_axis_angle(z, 0.4, t);
	cmd.a = cl_tf_mul(&turn, &f->home);
	cmd.a.t[0] = 450.0, cmd.a.t[1] = -60.0, cmd.a.t[2] = 320.0;
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_move_wait(f->io, &cmd, 2000, &st), 0);
	assert_int_equal(st.state, CL_STATE_DONE);
	assert_int_equal(st.done_seq, st.ack_seq);
	assert_true(cl_tf_dist_between(&st.T_W_T, &cmd.a) < 1e-3);
	assert_true(cl_tf_angle_between(&st.T_W_T, &cmd.a) < 1e-5);
	uint16_t first = st.done_seq;
	assert_int_equal(cellmap_server_times_taken(f->srv, first), 1);

	/* the next command gets the next number; a sweep ends at b */
	struct cl_cell_cmd sw = { .code = CL_CMD_SWEEP, .speed_mm_s = 100.0, .a = f->home, .b = f->home };
	sw.b.t[0] += 400.0;
	assert_int_equal(cl_cell_io_move_wait(f->io, &sw, 2000, &st), 0);
	assert_int_equal(st.done_seq, cl_cellmap_seq_next(first));
	assert_true(cl_tf_dist_between(&st.T_W_T, &sw.b) < 1e-3);
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.cmd_writes, 2);
	assert_int_equal(si.executed, 2);
}

static void test_outputs_and_inputs(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_VACUUM, true), 0);
	assert_int_equal(cl_cell_io_wait_inputs(f->io, 1u << CL_DI_VACUUM_OK, 1u << CL_DI_VACUUM_OK, 500, &st), 0);
	assert_true(st.vacuum_ok);
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_CONVEYOR, true), 0);
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_LASER, true), 0);
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	assert_int_equal(st.outputs, (1u << CL_COIL_VACUUM) | (1u << CL_COIL_CONVEYOR) | (1u << CL_COIL_LASER));
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_VACUUM, false), 0);
	assert_int_equal(cl_cell_io_wait_inputs(f->io, 1u << CL_DI_VACUUM_OK, 0, 500, &st), 0);
	/* no part under the cup: vacuum-ok never comes, the wait says so */
	cellmap_server_set_part_present(f->srv, false);
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_VACUUM, true), 0);
	assert_int_equal(cl_cell_io_wait_inputs(f->io, 1u << CL_DI_VACUUM_OK, 1u << CL_DI_VACUUM_OK, 50, &st),
			 -CL_ETIMEOUT);
	assert_non_null(strstr(cl_err_msg(), "not reached"));
	cellmap_server_set_input(f->srv, CL_DI_PALLET_IN_POS, true);
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	assert_true(st.pallet_in_pos);
	assert_int_equal(cl_cell_io_set_output(f->io, (enum cl_cell_output)9, true), -CL_EINVAL);
}

static void test_rejections(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	uint16_t seq;
	/* client-side checks never reach the wire */
	struct cl_cell_cmd bad = { .code = CL_CMD_MOVE_LINEAR, .speed_mm_s = -1, .a = f->home };
	assert_int_equal(cl_cell_io_send(f->io, &bad, &seq), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "speed_mm_s"));
	bad.speed_mm_s = 10, bad.a.t[1] = NAN;
	assert_int_equal(cl_cell_io_send(f->io, &bad, &seq), -CL_EINVAL);
	bad.code = 42;
	assert_int_equal(cl_cell_io_send(f->io, &bad, &seq), -CL_EINVAL);

	/* busy: a stalled motion, then a second one is refused with the robot's reason */
	cellmap_server_set_move_ms(f->srv, 0);
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_TO, .speed_mm_s = 200.0, .a = f->home };
	mv.a.t[2] -= 50;
	uint16_t moving;
	assert_int_equal(cl_cell_io_send(f->io, &mv, &moving), 0);
	assert_int_equal(cl_cell_io_send(f->io, &mv, &seq), -CL_EREFUSED);
	assert_non_null(strstr(cl_err_msg(), "BUSY"));
	/* ABORT is taken while moving; the aborted motion is then failed, never done */
	struct cl_cell_cmd ab = { .code = CL_CMD_ABORT };
	assert_int_equal(cl_cell_io_move_wait(f->io, &ab, 500, &st), 0);
	assert_int_equal(cl_cell_io_cmd_outcome(&st, moving), CL_OUTCOME_FAILED);

	/* e-stop: the robot faults and refuses motions; RESET is refused while it is pressed, taken after */
	cellmap_server_set_move_ms(f->srv, 20);
	cellmap_server_set_input(f->srv, CL_DI_ESTOP, true);
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	assert_true(st.estop && st.fault_active);
	assert_int_equal(st.fault, CL_FAULT_ESTOP);
	assert_int_equal(cl_cell_io_move_wait(f->io, &mv, 500, &st), -CL_EREFUSED);
	assert_non_null(strstr(cl_err_msg(), "NOT_READY"));
	struct cl_cell_cmd rs = { .code = CL_CMD_RESET };
	assert_int_equal(cl_cell_io_send(f->io, &rs, &seq), -CL_EREFUSED);
	cellmap_server_set_input(f->srv, CL_DI_ESTOP, false);
	assert_int_equal(cl_cell_io_move_wait(f->io, &rs, 500, &st), 0);
	assert_int_equal(st.state, CL_STATE_IDLE);
	assert_int_equal(cl_cell_io_move_wait(f->io, &mv, 1000, &st), 0);
	/* every sequence number was taken once */
	for (uint16_t s = 1; s <= st.ack_seq; s++)
		assert_int_equal(cellmap_server_times_taken(f->srv, s), 1);
}

/* The connection drops after the robot took the command but before its reply: the client reconnects, sees
 * ACK_SEQ == seq and does not send it again. */
static void test_drop_after_take_not_repeated(void **state)
{
	struct fix *f = *state;
	struct cl_cell_io_stats s0, s1;
	cl_cell_io_stats(f->io, &s0);
	int fd_changes = f->fd_changes;
	cellmap_server_set_mode(f->srv, CMS_DROP_AFTER_CMD, 0);
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_LINEAR, .speed_mm_s = 50.0, .a = f->home };
	mv.a.t[0] += 10;
	uint16_t seq;
	assert_int_equal(cl_cell_io_send(f->io, &mv, &seq), 0);
	assert_int_equal(cellmap_server_times_taken(f->srv, seq), 1);
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.cmd_writes, 1); /* written once, never again */
	assert_int_equal(si.connections, 2);
	cl_cell_io_stats(f->io, &s1);
	assert_int_equal(s1.resends - s0.resends, 0);
	assert_int_equal(s1.reconnects - s0.reconnects, 1);
	assert_true(f->fd_changes >= fd_changes + 2); /* down, then up again */
	assert_true(f->last_new_fd >= 0);
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_wait_inputs(f->io, 0, 0, 10, &st), 0);
	for (int i = 0; i < 200 && cl_cell_io_cmd_outcome(&st, seq) == CL_OUTCOME_PENDING; i++) {
		sleep_ms(2);
		assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	}
	assert_int_equal(cl_cell_io_cmd_outcome(&st, seq), CL_OUTCOME_DONE);
	assert_int_equal(cellmap_server_times_taken(f->srv, seq), 1);
}

/* The connection drops before the robot took the block: the client resends the same seq, and it runs once. */
static void test_drop_before_take_resent_same_seq(void **state)
{
	struct fix *f = *state;
	struct cl_cell_io_stats s0, s1;
	cl_cell_io_stats(f->io, &s0);
	cellmap_server_set_mode(f->srv, CMS_DROP_BEFORE_CMD, 0);
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_LINEAR, .speed_mm_s = 50.0, .a = f->home };
	mv.a.t[1] += 10;
	uint16_t seq;
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	uint16_t ack_before = st.ack_seq;
	assert_int_equal(cl_cell_io_send(f->io, &mv, &seq), 0);
	assert_int_equal(seq, cl_cellmap_seq_next(ack_before));
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.cmd_writes, 2); /* the lost write and the resend, same seq */
	assert_int_equal(si.hr[CL_HR_CMD_SEQ], seq);
	assert_int_equal(cellmap_server_times_taken(f->srv, seq), 1);
	assert_int_equal(si.executed, 1);
	cl_cell_io_stats(f->io, &s1);
	assert_int_equal(s1.resends - s0.resends, 1);
}

/* A reconnecting client numbers its commands after the robot's ACK_SEQ: a fresh client (a daemon restart)
 * never reuses a number the robot has taken. */
static void test_new_client_continues_numbering(void **state)
{
	struct fix *f = *state;
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_TO, .speed_mm_s = 50.0, .a = f->home };
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_move_wait(f->io, &mv, 1000, &st), 0);
	uint16_t last = st.done_seq;
	cl_cell_io_close(f->io);
	f->io = NULL;
	assert_int_equal(cl_cell_io_open("modbus", f->cfg, "modbus", &f->io), 0);
	uint16_t seq;
	assert_int_equal(cl_cell_io_send(f->io, &mv, &seq), 0);
	assert_int_equal(seq, cl_cellmap_seq_next(last));
	assert_int_equal(cellmap_server_times_taken(f->srv, seq), 1);
}

static void test_exception_reply(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	cellmap_server_set_mode(f->srv, CMS_EXCEPTION, 4);
	assert_int_equal(cl_cell_io_poll(f->io, &st), -CL_EPROTO);
	assert_non_null(strstr(cl_err_msg(), "exception"));
	assert_true(cl_cell_io_fd(f->io) >= 0); /* a well-formed exception keeps the link */
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_LASER, true), -CL_EPROTO);
	uint16_t seq;
	struct cl_cell_cmd ab = { .code = CL_CMD_ABORT };
	assert_true(cl_cell_io_send(f->io, &ab, &seq) < 0);
	cellmap_server_set_mode(f->srv, CMS_NORMAL, 0);
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	struct cl_cell_io_stats s;
	cl_cell_io_stats(f->io, &s);
	assert_true(s.exceptions >= 2);
}

/* The write is taken but the status read that should show the acknowledgement gets an exception: the send
 * fails, one at a time holds, and the next good poll settles it (taken once, never resent). */
static void test_exception_after_write(void **state)
{
	struct fix *f = *state;
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_TO, .speed_mm_s = 50.0, .a = f->home };
	uint16_t seq, seq2;
	cellmap_server_set_mode(f->srv, CMS_EXCEPTION_READS, 6);
	assert_int_equal(cl_cell_io_send(f->io, &mv, &seq), -CL_EPROTO);
	assert_non_null(strstr(cl_err_msg(), "busy"));
	assert_int_equal(cellmap_server_times_taken(f->srv, seq), 1);
	cellmap_server_set_mode(f->srv, CMS_NORMAL, 0);
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	assert_int_equal(st.ack_seq, seq);
	for (int i = 0; i < 100 && cl_cell_io_cmd_outcome(&st, seq) == CL_OUTCOME_PENDING; i++) {
		sleep_ms(2);
		assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
	}
	assert_int_equal(cl_cell_io_send(f->io, &mv, &seq2), 0);
	assert_int_equal(seq2, cl_cellmap_seq_next(seq));
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.cmd_writes, 2);
	assert_int_equal(cellmap_server_times_taken(f->srv, seq), 1);
}

static void test_silent_server_times_out(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	cellmap_server_set_mode(f->srv, CMS_SILENT, 0);
	int64_t t0 = cl_cell_io_now_ns();
	assert_int_equal(cl_cell_io_poll(f->io, &st), -CL_ETIMEOUT);
	int64_t took = ms_since(t0);
	assert_true(took >= 190 && took < 1000); /* bounded by response_timeout_ms = 200 */
	assert_non_null(strstr(cl_err_msg(), "no reply"));
	assert_int_equal(cl_cell_io_fd(f->io), -1);
	/* reconnects (the server accepts) but the silent peer fails the handshake: then back-off, and a call
	 * inside the delay returns at once */
	assert_true(cl_cell_io_poll(f->io, &st) < 0);
	t0 = cl_cell_io_now_ns();
	assert_int_equal(cl_cell_io_poll(f->io, &st), -CL_EIO);
	assert_true(ms_since(t0) < 5);
	assert_non_null(strstr(cl_err_msg(), "next attempt"));
	cellmap_server_set_mode(f->srv, CMS_NORMAL, 0);
	int rc = -1;
	for (int i = 0; i < 100 && rc < 0; i++) {
		sleep_ms(5);
		rc = cl_cell_io_poll(f->io, &st);
	}
	assert_int_equal(rc, 0);
}

static void test_garbage_and_wrong_map(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	cellmap_server_set_mode(f->srv, CMS_GARBAGE, 40);
	int rc = cl_cell_io_poll(f->io, &st);
	assert_true(rc == -CL_EPROTO || rc == -CL_ETIMEOUT || rc == -CL_EIO);
	assert_int_equal(cl_cell_io_fd(f->io), -1);
	cellmap_server_set_mode(f->srv, CMS_GARBAGE, 3); /* short garbage */
	sleep_ms(30);
	assert_true(cl_cell_io_poll(f->io, &st) < 0);

	cellmap_server_set_mode(f->srv, CMS_WRONG_MAGIC, 0);
	sleep_ms(200);
	assert_int_equal(cl_cell_io_poll(f->io, &st), -CL_EPROTO);
	assert_non_null(strstr(cl_err_msg(), "not a clampless cell map"));
	cellmap_server_set_mode(f->srv, CMS_BAD_POSE, 0);
	sleep_ms(200);
	assert_int_equal(cl_cell_io_poll(f->io, &st), -CL_EPROTO);
	assert_non_null(strstr(cl_err_msg(), "flange pose"));
	/* and no command goes out to a peer that fails the checks */
	struct cellmap_server_info si0, si1;
	cellmap_server_info(f->srv, &si0);
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_TO, .speed_mm_s = 50.0, .a = f->home };
	uint16_t seq;
	sleep_ms(200);
	assert_true(cl_cell_io_send(f->io, &mv, &seq) < 0);
	cellmap_server_info(f->srv, &si1);
	assert_int_equal(si1.cmd_writes, si0.cmd_writes);
	struct cl_cell_io_stats s;
	cl_cell_io_stats(f->io, &s);
	assert_true(s.garbage >= 3);
	cellmap_server_set_mode(f->srv, CMS_NORMAL, 0);
	rc = -1;
	for (int i = 0; i < 100 && rc < 0; i++) {
		sleep_ms(5);
		rc = cl_cell_io_poll(f->io, &st);
	}
	assert_int_equal(rc, 0);
}

/* Many garbage replies of every length, raw and inside a well-formed MBAP header: every call returns an error
 * in bounded time, nothing crashes (run it under SAN=1), and the client comes back when the server does. */
static void test_garbage_fuzz(void **state)
{
	struct fix *f = *state;
	cl_config *cfg;
	cl_cell_io *io;
	char text[512];
	snprintf(text, sizeof text,
		 "modbus = { port = %d; response_timeout_ms = 20; connect_timeout_ms = 100; heartbeat_ms = 20;"
		 " watchdog_ms = 0; ack_timeout_ms = 50; reconnect_min_ms = 1; reconnect_max_ms = 1; };",
		 cellmap_server_port(f->srv));
	assert_int_equal(cl_config_parse(text, "fuzz.conf", &cfg), 0);
	assert_int_equal(cl_cell_io_open("modbus", cfg, "modbus", &io), 0);
	struct cl_cell_status st;
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_TO, .speed_mm_s = 50.0, .a = f->home };
	int errors = 0;
	for (int round = 0; round < 60; round++) {
		int len = 1 + (round * 37) % 200;
		cellmap_server_set_mode(f->srv, round % 2 ? CMS_GARBAGE_FRAMED : CMS_GARBAGE, len);
		sleep_ms(2); /* past the 1 ms back-off */
		int64_t t0 = cl_cell_io_now_ns();
		int rc = (round % 3 == 0) ? cl_cell_io_send(io, &mv, &(uint16_t){ 0 })
			 : (round % 3 == 1) ? cl_cell_io_poll(io, &st)
					    : cl_cell_io_set_output(io, CL_OUT_LASER, true);
		assert_true(ms_since(t0) < 1000);
		/* a framed reply may happen to be a valid answer to a write: it must never pass for a status */
		if (rc < 0)
			errors++;
		else
			assert_true(round % 3 != 1);
	}
	assert_true(errors >= 40);
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.executed, 0); /* the robot never saw a command block it could take */
	cellmap_server_set_mode(f->srv, CMS_NORMAL, 0);
	int rc = -1;
	for (int i = 0; i < 50 && rc < 0; i++) {
		sleep_ms(2);
		rc = cl_cell_io_poll(io, &st);
	}
	assert_int_equal(rc, 0);
	cl_cell_io_close(io);
	cl_config_destroy(cfg);
}

static void test_cable_pulled_and_watchdog(void **state)
{
	struct fix *f = *state;
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_CONVEYOR, true), 0);
	assert_int_equal(cl_cell_io_set_output(f->io, CL_OUT_VACUUM, true), 0);
	cellmap_server_drop(f->srv);
	int rc = cl_cell_io_poll(f->io, &st);
	/* the first call finds the link gone (or already reconnects): never a crash, a clear answer */
	if (rc < 0)
		assert_non_null(strstr(cl_err_msg(), "modbus 127.0.0.1"));
	/* no polls for longer than the watchdog (600 ms): the server goes to its safe state, keeping the vacuum */
	sleep_ms(1200);
	struct cellmap_server_info si;
	cellmap_server_info(f->srv, &si);
	assert_int_equal(si.state, CL_STATE_FAULT);
	assert_int_equal(si.fault, CL_FAULT_WATCHDOG);
	assert_int_equal(si.coils & (1u << CL_COIL_CONVEYOR), 0);
	assert_true(si.coils & (1u << CL_COIL_VACUUM));
	rc = -1;
	for (int i = 0; i < 50 && rc < 0; i++) {
		rc = cl_cell_io_poll(f->io, &st);
		sleep_ms(5);
	}
	assert_int_equal(rc, 0);
	assert_int_equal(st.fault, CL_FAULT_WATCHDOG);
	struct cl_cell_cmd rs = { .code = CL_CMD_RESET };
	assert_int_equal(cl_cell_io_move_wait(f->io, &rs, 500, &st), 0);
	/* with polls at their rate the heartbeat keeps the watchdog quiet */
	for (int i = 0; i < 150; i++) {
		assert_int_equal(cl_cell_io_poll(f->io, &st), 0);
		sleep_ms(2);
	}
	assert_int_equal(st.state, CL_STATE_IDLE);
	assert_true(st.heartbeat_echo != 0);
}

/* The daemon's way: the socket in an epoll loop, moved by the fd callback; a server hang-up wakes the loop, the
 * poll in the callback reports it, and the reconnect registers the new socket. */
struct loop_fix {
	cl_evloop *loop;
	cl_cell_io *io;
	int wakes, poll_errors, registered_fd;
};

static void on_readable(cl_evloop *loop, int fd, uint32_t events, void *user)
{
	(void)loop;
	(void)fd;
	(void)events;
	struct loop_fix *lf = user;
	lf->wakes++;
	struct cl_cell_status st;
	if (cl_cell_io_poll(lf->io, &st) < 0)
		lf->poll_errors++;
}

static void move_registration(cl_cell_io *io, int old_fd, int new_fd, void *user)
{
	(void)io;
	struct loop_fix *lf = user;
	if (old_fd >= 0)
		cl_evloop_del_fd(lf->loop, old_fd);
	if (new_fd >= 0)
		cl_evloop_add_fd(lf->loop, new_fd, EPOLLIN | EPOLLRDHUP, on_readable, lf);
	lf->registered_fd = new_fd;
}

static void test_event_loop_registration(void **state)
{
	struct fix *f = *state;
	struct loop_fix lf = { .io = f->io, .registered_fd = -1 };
	assert_int_equal(cl_evloop_create(&lf.loop), 0);
	cl_cell_io_set_fd_callback(f->io, move_registration, &lf);
	move_registration(f->io, -1, cl_cell_io_fd(f->io), &lf);
	/* quiet link: nothing wakes the loop */
	assert_int_equal(cl_evloop_run_once(lf.loop, 50), 0);
	assert_int_equal(lf.wakes, 0);
	cellmap_server_drop(f->srv);
	for (int i = 0; i < 20 && lf.wakes == 0; i++)
		cl_evloop_run_once(lf.loop, 50);
	assert_true(lf.wakes >= 1);
	/* the poll in the callback found the hang-up (and may already have reconnected) */
	struct cl_cell_status st;
	int rc = -1;
	for (int i = 0; i < 50 && rc < 0; i++) {
		rc = cl_cell_io_poll(f->io, &st);
		if (rc < 0)
			sleep_ms(5);
	}
	assert_int_equal(rc, 0);
	assert_true(lf.registered_fd >= 0);
	assert_int_equal(lf.registered_fd, cl_cell_io_fd(f->io));
	assert_int_equal(cl_evloop_run_once(lf.loop, 20), 0); /* the new socket is quiet again */
	cl_cell_io_set_fd_callback(f->io, on_fd, f);
	cl_evloop_destroy(lf.loop);
}

static void test_no_server(void **state)
{
	(void)state;
	/* a port nobody listens on: bind one, read it back, close it */
	int s = socket(AF_INET, SOCK_STREAM, 0);
	struct sockaddr_in a = { .sin_family = AF_INET, .sin_addr.s_addr = htonl(INADDR_LOOPBACK) };
	socklen_t al = sizeof a;
	assert_int_equal(bind(s, (struct sockaddr *)&a, sizeof a), 0);
	assert_int_equal(getsockname(s, (struct sockaddr *)&a, &al), 0);
	int port = ntohs(a.sin_port);
	close(s);
	struct fix f;
	memset(&f, 0, sizeof f);
	cl_log_set_level(CL_LOG_ERR);
	assert_int_equal(open_cfg(&f, port, NULL), 0); /* opens; the link comes up later */
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_poll(f.io, &st), -CL_EIO);
	assert_non_null(strstr(cl_err_msg(), "next attempt"));
	/* each failed attempt doubles the delay to the next, 20 -> 40 -> 80 -> 160, then stays at the cap; calls in
	 * between return at once without touching the network */
	int delays[6], nd = 0, quick = 0, calls = 0;
	int64_t t0 = cl_cell_io_now_ns();
	while (nd < 6 && ms_since(t0) < 5000) {
		int64_t c0 = cl_cell_io_now_ns();
		assert_int_equal(cl_cell_io_poll(f.io, &st), -CL_EIO);
		calls++;
		if (ms_since(c0) < 50)
			quick++;
		/* an attempt's message, not the "link down (...); next attempt in" of a call inside the delay */
		const char *m = strstr(cl_err_msg(), "link down") ? NULL : strstr(cl_err_msg(), "connect: ");
		const char *n = m ? strstr(m, "next attempt in ") : NULL;
		if (n)
			delays[nd++] = atoi(n + strlen("next attempt in "));
		sleep_ms(1);
	}
	assert_int_equal(nd, 6);
	assert_true(delays[0] >= 30 && delays[0] <= 40); /* the first retry (20) was made by the poll above */
	assert_true(delays[1] >= 70 && delays[1] <= 80);
	assert_true(delays[2] >= 150 && delays[2] <= 160);
	assert_true(delays[3] >= 150 && delays[3] <= 160 && delays[5] <= 160);
	assert_true(calls > nd * 2 && quick >= calls - 2);
	struct cl_cell_io_stats st1;
	cl_cell_io_stats(f.io, &st1);
	assert_false(st1.link_up);
	uint16_t seq;
	struct cl_cell_cmd ab = { .code = CL_CMD_ABORT };
	assert_int_equal(cl_cell_io_send(f.io, &ab, &seq), -CL_EIO);
	cl_cell_io_close(f.io);
	cl_config_destroy(f.cfg);
}

static void test_config_errors(void **state)
{
	(void)state;
	struct fix f;
	memset(&f, 0, sizeof f);
	assert_int_equal(open_cfg(&f, 1502, "respons_timeout_ms = 5;"), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "modbus.respons_timeout_ms: unknown key"));
	cl_config_destroy(f.cfg);
	memset(&f, 0, sizeof f);
	cl_config_parse("modbus = { port = 70000; };", "t.conf", &f.cfg);
	assert_true(cl_cell_io_open("modbus", f.cfg, "modbus", &f.io) < 0);
	assert_non_null(strstr(cl_err_msg(), "modbus.port"));
	cl_config_destroy(f.cfg);
	cl_config_parse("modbus = { heartbeat_ms = 100; watchdog_ms = 150; };", "t.conf", &f.cfg);
	assert_int_equal(cl_cell_io_open("modbus", f.cfg, "modbus", &f.io), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "watchdog_ms"));
	assert_int_equal(cl_cell_io_open("profinet", f.cfg, "modbus", &f.io), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "known: modbus"));
	cl_config_destroy(f.cfg);
	cl_cell_io_close(NULL);
	struct cl_cell_status st;
	assert_int_equal(cl_cell_io_poll(NULL, &st), -CL_EINVAL);
}

/* The same client against cellsim's server (tools/cellsim, the simulated cell that implements docs/modbus.md):
 * the map checks pass, a move completes to its target, outputs and inputs round-trip. */
static void test_against_cellsim(void **state)
{
	(void)state;
	if (!test_have_program("cellsim")) {
		printf("  skipped: %s/cellsim is not built\n", test_build_dir());
		skip();
	}
	char dir[] = "/tmp/test_io_modbus_XXXXXX";
	assert_non_null(mkdtemp(dir));
	struct test_proc sim;
	const char *args[] = { "--config", "config/sim.conf", "--modbus-port", "0", "--no-camera", "--seed", "3", NULL };
	assert_int_equal(test_proc_start(&sim, dir, "cellsim", args), 0);
	char line[512];
	assert_int_equal(test_proc_wait_line(&sim, false, "cellsim: ready", 20000, line, sizeof line), 0);
	char *m = strstr(line, "modbus=127.0.0.1:");
	assert_non_null(m);
	int port = atoi(m + strlen("modbus=127.0.0.1:"));
	assert_true(port > 0);

	struct fix f;
	memset(&f, 0, sizeof f);
	assert_int_equal(open_cfg(&f, port, NULL), 0);
	struct cl_cell_status st;
	int rc = -1;
	for (int i = 0; i < 50 && rc < 0; i++) {
		rc = cl_cell_io_poll(f.io, &st);
		if (rc < 0)
			sleep_ms(20);
	}
	assert_int_equal(rc, 0);
	assert_true(st.robot_ready);
	/* 20 mm straight up from where the robot stands, same orientation */
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_LINEAR, .speed_mm_s = 200.0, .a = st.T_W_T };
	mv.a.t[2] += 20.0;
	assert_int_equal(cl_cell_io_move_wait(f.io, &mv, 5000, &st), 0);
	assert_true(cl_tf_dist_between(&st.T_W_T, &mv.a) < 0.01);
	assert_true(cl_tf_angle_between(&st.T_W_T, &mv.a) < 1e-4);
	assert_int_equal(cl_cell_io_set_output(f.io, CL_OUT_LASER, true), 0);
	assert_int_equal(cl_cell_io_poll(f.io, &st), 0);
	assert_true(st.outputs & (1u << CL_COIL_LASER));
	assert_int_equal(cl_cell_io_set_output(f.io, CL_OUT_LASER, false), 0);
	/* a fresh client continues the numbering after the robot's ack */
	uint16_t last = st.ack_seq, seq;
	cl_cell_io_close(f.io);
	assert_int_equal(cl_cell_io_open("modbus", f.cfg, "modbus", &f.io), 0);
	mv.a.t[2] -= 20.0;
	assert_int_equal(cl_cell_io_send(f.io, &mv, &seq), 0);
	assert_int_equal(seq, cl_cellmap_seq_next(last));
	cl_cell_io_close(f.io);
	cl_config_destroy(f.cfg);
	test_proc_stop(&sim, SIGTERM, 5000);
	unlink(sim.out_path);
	unlink(sim.err_path);
	rmdir(dir);
}

int main(void)
{
	cl_log_set_level(CL_LOG_ERR);
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(test_f32_word_order),
		cmocka_unit_test(test_pose_roundtrip),
		cmocka_unit_test(test_outcome),
		cmocka_unit_test_setup_teardown(test_poll_reads_pose_and_map, setup, teardown),
		cmocka_unit_test_setup_teardown(test_move_linear_once, setup, teardown),
		cmocka_unit_test_setup_teardown(test_outputs_and_inputs, setup, teardown),
		cmocka_unit_test_setup_teardown(test_rejections, setup, teardown),
		cmocka_unit_test_setup_teardown(test_drop_after_take_not_repeated, setup, teardown),
		cmocka_unit_test_setup_teardown(test_drop_before_take_resent_same_seq, setup, teardown),
		cmocka_unit_test_setup_teardown(test_new_client_continues_numbering, setup, teardown),
		cmocka_unit_test_setup_teardown(test_exception_reply, setup, teardown),
		cmocka_unit_test_setup_teardown(test_exception_after_write, setup, teardown),
		cmocka_unit_test_setup_teardown(test_silent_server_times_out, setup, teardown),
		cmocka_unit_test_setup_teardown(test_garbage_and_wrong_map, setup, teardown),
		cmocka_unit_test_setup_teardown(test_garbage_fuzz, setup, teardown),
		cmocka_unit_test_setup_teardown(test_cable_pulled_and_watchdog, setup, teardown),
		cmocka_unit_test_setup_teardown(test_event_loop_registration, setup, teardown),
		cmocka_unit_test(test_no_server),
		cmocka_unit_test(test_config_errors),
		cmocka_unit_test(test_against_cellsim),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
