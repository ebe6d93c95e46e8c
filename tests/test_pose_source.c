/* Pose sources: the sweep line mapping, the CAN stream (through the socketpair seam) and the Modbus poll
 * (against the reference map server) feeding a real posesync history. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/pose_source.h"
#include "support/cellmap_server.h"

#include <linux/can/error.h>
#include <math.h>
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

static cl_tf down_at(double x, double y, double z)
{
	const double ax[3] = { 1, 0, 0 }, t[3] = { x, y, z };
	return cl_tf_from_axis_angle(ax, M_PI, t);
}

static void test_line(void **state)
{
	(void)state;
	cl_tf a = down_at(115, 0, 200), b = down_at(515, 0, 200);
	struct cl_pose_line line;
	assert_int_equal(cl_pose_line_init(&line, &a, &b, 0.001, 10.0), 0);
	cl_tf p = cl_pose_line_at(&line, 110000); /* 110 mm - origin 10 mm = 100 mm along */
	assert_true(fabs(p.t[0] - 215.0) < 1e-9 && fabs(p.t[1]) < 1e-9 && fabs(p.t[2] - 200.0) < 1e-9);
	assert_true(cl_tf_angle_between(&p, &a) < 1e-9);
	p = cl_pose_line_at(&line, -5000000); /* before the start: clamped to a */
	assert_true(cl_tf_dist_between(&p, &a) < 1e-9);
	p = cl_pose_line_at(&line, 999000000);
	assert_true(cl_tf_dist_between(&p, &b) < 1e-9);
	/* a rotation change along the line is slerped by the fraction travelled */
	const double z[3] = { 0, 0, 1 }, o[3] = { 0, 0, 0 };
	cl_tf r = cl_tf_from_axis_angle(z, 0.2, o);
	cl_tf b2 = cl_tf_mul(&r, &b);
	b2.t[0] = 515, b2.t[1] = 0, b2.t[2] = 200;
	assert_int_equal(cl_pose_line_init(&line, &a, &b2, 0.001, 0.0), 0);
	p = cl_pose_line_at(&line, 200000);
	assert_true(fabs(cl_tf_angle_between(&p, &a) - 0.1) < 1e-9);
	assert_int_equal(cl_pose_line_init(&line, &a, &a, 0.001, 0), -CL_EINVAL);
	assert_int_equal(cl_pose_line_init(&line, &a, &b, 0, 0), -CL_EINVAL);

	struct cl_cell_status st = { .host_ns = 1000000, .rtt_ns = 200000, .T_W_T = a };
	struct cl_pose_sample s;
	cl_pose_sample_from_status(&st, &s);
	assert_int_equal(s.host_ns, 900000);
}

static void put_pos(int fd, int32_t um, uint16_t counter, uint8_t flags)
{
	struct can_frame f;
	struct cl_can_position pos = { .pos_um = um, .counter = counter, .flags = flags };
	cl_can_encode_position(&f, CL_CAN_ID_POSITION, &pos);
	assert_int_equal(write(fd, &f, sizeof f), (ssize_t)sizeof f);
}

static void test_can_source_feeds_posesync(void **state)
{
	(void)state;
	int sv[2];
	assert_int_equal(socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv), 0);
	cl_can *can;
	assert_int_equal(cl_can_open_fd(sv[0], NULL, &can), 0);
	cl_pose_source *src;
	assert_int_equal(cl_pose_source_open_can(can, NULL, &src), 0);
	cl_posesync_params pp;
	cl_posesync_params_default(&pp);
	cl_posesync *ps;
	assert_int_equal(cl_posesync_create(&pp, &ps), 0);

	/* no line yet: positions are dropped, counted */
	put_pos(sv[1], 0, 1, CL_CAN_POS_VALID);
	assert_int_equal(cl_pose_source_feed(src, ps), 0);
	struct cl_pose_source_stats s;
	cl_pose_source_get_stats(src, &s);
	assert_int_equal(s.invalid, 1);

	cl_tf a = down_at(115, 130, 200), b = down_at(515, 130, 200);
	struct cl_pose_line line;
	assert_int_equal(cl_pose_line_init(&line, &a, &b, 0.001, 0.0), 0);
	assert_int_equal(cl_pose_source_set_line(src, &line), 0);
	/* ten samples 1 ms apart, 0.1 mm each (100 mm/s); one not VALID, dropped */
	for (int i = 0; i < 10; i++) {
		put_pos(sv[1], 100 * i, (uint16_t)(2 + i), i == 5 ? 0 : CL_CAN_POS_VALID);
		sleep_ms(1);
	}
	assert_int_equal(cl_pose_source_feed(src, ps), 9);
	cl_posesync_stats pst;
	cl_posesync_get_stats(ps, &pst);
	assert_int_equal(pst.samples, 9);
	/* the pose at the time of the last sample is that sample's position on the line */
	cl_tf at;
	assert_int_equal(cl_posesync_at(ps, pst.t_last_ns, &at), 0);
	assert_true(fabs(at.t[0] - (115.0 + 0.9)) < 1e-6);
	assert_true(fabs(at.t[1] - 130.0) < 1e-9);
	/* halfway between two stamps: between their positions */
	int64_t mid = (pst.t_first_ns + pst.t_last_ns) / 2;
	assert_int_equal(cl_posesync_at(ps, mid, &at), 0);
	assert_true(at.t[0] > 115.0 && at.t[0] < 115.9);

	/* bus-off: feed fails, the history is reset so nothing bridges the gap */
	struct can_frame f;
	memset(&f, 0, sizeof f);
	f.can_id = CAN_ERR_FLAG | CAN_ERR_BUSOFF;
	f.len = 8;
	assert_int_equal(write(sv[1], &f, sizeof f), (ssize_t)sizeof f);
	assert_int_equal(cl_pose_source_feed(src, ps), -CL_EIO);
	cl_posesync_get_stats(ps, &pst);
	assert_int_equal(pst.t_last_ns, 0);
	cl_pose_source_get_stats(src, &s);
	assert_int_equal(s.resets, 1);
	assert_int_equal(cl_pose_source_last_status(src, &(struct cl_cell_status){ 0 }), -CL_EUNSUPPORTED);

	cl_pose_source_close(src);
	cl_can_close(can);
	close(sv[1]);
	cl_posesync_destroy(ps);
}

static void test_modbus_source_feeds_posesync(void **state)
{
	(void)state;
	cl_tf home = down_at(400, 0, 500);
	cellmap_server *srv;
	assert_int_equal(cellmap_server_start(&home, &srv), 0);
	char text[512];
	snprintf(text, sizeof text,
		 "modbus = { port = %d; response_timeout_ms = 200; heartbeat_ms = 20; watchdog_ms = 1000;"
		 " reconnect_min_ms = 20; reconnect_max_ms = 100; poll_hz = 500.0; };",
		 cellmap_server_port(srv));
	cl_config *cfg;
	cl_cell_io *io;
	assert_int_equal(cl_config_parse(text, "t.conf", &cfg), 0);
	assert_int_equal(cl_cell_io_open("modbus", cfg, "modbus", &io), 0);
	cl_pose_source *src;
	assert_int_equal(cl_pose_source_open_modbus(io, &src), 0);
	assert_true(cl_pose_source_fd(src) >= 0);
	cl_posesync_params pp;
	cl_posesync_params_default(&pp);
	cl_posesync *ps;
	assert_int_equal(cl_posesync_create(&pp, &ps), 0);

	/* a 200 ms linear move, polled at ~500 Hz: the history follows the robot */
	cellmap_server_set_move_ms(srv, 200);
	struct cl_cell_cmd mv = { .code = CL_CMD_MOVE_LINEAR, .speed_mm_s = 500.0, .a = down_at(500, 0, 500) };
	uint16_t seq;
	assert_int_equal(cl_cell_io_send(io, &mv, &seq), 0);
	int pushed = 0;
	struct cl_cell_status st;
	for (int i = 0; i < 200; i++) {
		int n = cl_pose_source_feed(src, ps);
		assert_true(n >= 0);
		pushed += n;
		assert_int_equal(cl_pose_source_last_status(src, &st), 0);
		if (cl_cell_io_cmd_outcome(&st, seq) == CL_OUTCOME_DONE)
			break;
		sleep_ms(2);
	}
	assert_int_equal(cl_cell_io_cmd_outcome(&st, seq), CL_OUTCOME_DONE);
	assert_true(pushed >= 20); /* ~100 on an idle machine */
	cl_posesync_stats pst;
	cl_posesync_get_stats(ps, &pst);
	/* somewhere mid-move the interpolated pose lies between start and target, on the line */
	cl_tf at;
	assert_int_equal(cl_posesync_at(ps, (pst.t_first_ns + pst.t_last_ns) / 2, &at), 0);
	assert_true(at.t[0] > 400.0 && at.t[0] < 500.0);
	assert_true(fabs(at.t[1]) < 1e-3 && fabs(at.t[2] - 500.0) < 1e-3);

	/* the link drops: the feed's error resets the history */
	cellmap_server_set_mode(srv, CMS_SILENT, 0);
	assert_true(cl_pose_source_feed(src, ps) < 0);
	cl_posesync_get_stats(ps, &pst);
	assert_int_equal(pst.t_last_ns, 0);
	assert_int_equal(cl_pose_source_set_line(src, NULL), -CL_EUNSUPPORTED);

	cl_pose_source_close(src);
	cl_posesync_destroy(ps);
	cl_cell_io_close(io);
	cl_config_destroy(cfg);
	cellmap_server_stop(srv);
}

int main(void)
{
	cl_log_set_level(CL_LOG_ERR);
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(test_line),
		cmocka_unit_test(test_can_source_feeds_posesync),
		cmocka_unit_test(test_modbus_source_feeds_posesync),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
