/* SocketCAN: frame codecs, and the protocol through the transport seam (a socketpair carrying struct
 * can_frame); the AF_CAN path where the kernel has it (skipped here otherwise). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include "clampless/can.h"
#include "clampless/error.h"

#include <errno.h>
#include <linux/can/error.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

static int64_t mono_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

struct pair {
	cl_can *can;
	int peer; /* the bus side: the position source and the laser module write here */
};

static int setup(void **state)
{
	static struct pair p;
	int sv[2];
	if (socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv) < 0)
		return -1;
	if (cl_can_open_fd(sv[0], NULL, &p.can) < 0)
		return -1;
	p.peer = sv[1];
	*state = &p;
	return 0;
}

static int teardown(void **state)
{
	struct pair *p = *state;
	cl_can_close(p->can);
	close(p->peer);
	return 0;
}

static void put(struct pair *p, const struct can_frame *f)
{
	assert_int_equal(write(p->peer, f, sizeof *f), (ssize_t)sizeof *f);
}

static void put_pos(struct pair *p, int32_t um, uint16_t counter)
{
	struct can_frame f;
	struct cl_can_position pos = { .pos_um = um, .counter = counter, .flags = CL_CAN_POS_VALID | CL_CAN_POS_MOVING };
	cl_can_encode_position(&f, CL_CAN_ID_POSITION, &pos);
	put(p, &f);
}

static void test_codecs(void **state)
{
	(void)state;
	struct can_frame f;
	struct cl_can_position in = { .pos_um = -123456789, .counter = 0xBEEF, .flags = CL_CAN_POS_VALID }, out;
	cl_can_encode_position(&f, 0x1A0, &in);
	assert_int_equal(f.len, 8);
	/* little-endian on the wire: -123456789 = 0xF8A432EB */
	assert_int_equal(f.data[0], 0xEB);
	assert_int_equal(f.data[3], 0xF8);
	assert_int_equal(f.data[4], 0xEF);
	assert_int_equal(f.data[5], 0xBE);
	assert_int_equal(cl_can_decode_position(&f, &out), 0);
	assert_int_equal(out.pos_um, in.pos_um);
	assert_int_equal(out.counter, in.counter);
	assert_int_equal(out.flags, in.flags);
	f.len = 6;
	assert_int_equal(cl_can_decode_position(&f, &out), -CL_EPROTO);
	assert_non_null(strstr(cl_err_msg(), "length 6"));

	struct cl_can_laser l = { .on = true, .power_pct = 80, .fault = 0 }, lo;
	cl_can_encode_laser(&f, 0x0A1, &l);
	assert_int_equal(cl_can_decode_laser(&f, &lo), 0);
	assert_true(lo.on);
	assert_int_equal(lo.power_pct, 80);
	f.data[1] = 150;
	assert_int_equal(cl_can_decode_laser(&f, &lo), -CL_EPROTO);

	memset(&f, 0, sizeof f);
	f.can_id = CAN_ERR_FLAG | CAN_ERR_CRTL | CAN_ERR_BUSERROR;
	f.len = CAN_ERR_DLC;
	f.data[1] = CAN_ERR_CRTL_TX_PASSIVE;
	f.data[6] = 130;
	struct cl_can_error e;
	cl_can_decode_error(&f, &e);
	assert_true(e.error_passive);
	assert_false(e.bus_off);
	assert_int_equal(e.tx_errors, 130);
}

static void test_position_stream_timestamps_and_loss(void **state)
{
	struct pair *p = *state;
	struct cl_can_event ev;
	assert_int_equal(cl_can_recv(p->can, &ev), -CL_EEMPTY);

	int64_t t0 = mono_ns();
	put_pos(p, 1000, 7);
	int64_t t1 = mono_ns();
	assert_int_equal(cl_can_wait(p->can, 100), 0);
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_int_equal(ev.kind, CL_CAN_POSITION);
	assert_int_equal(ev.u.pos.pos_um, 1000);
	assert_true(ev.kernel_ts);
	/* the kernel's stamp, carried onto CLOCK_MONOTONIC, falls inside the write (to clock-step slack) */
	assert_true(ev.host_ns >= t0 - 200000 && ev.host_ns <= t1 + 200000);
	assert_int_equal(ev.lost, 0);

	/* 8, 9, then 12: two lost */
	put_pos(p, 1100, 8);
	put_pos(p, 1200, 9);
	put_pos(p, 1500, 12);
	int32_t want[3] = { 1100, 1200, 1500 };
	uint32_t lost[3] = { 0, 0, 2 };
	for (int i = 0; i < 3; i++) {
		assert_int_equal(cl_can_recv(p->can, &ev), 0);
		assert_int_equal(ev.u.pos.pos_um, want[i]);
		assert_int_equal(ev.lost, lost[i]);
	}
	/* wrap 65535 -> 0 is no loss */
	put_pos(p, 1600, 65535);
	put_pos(p, 1700, 0);
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_int_equal(ev.lost, 0);
	struct cl_can_stats s;
	cl_can_get_stats(p->can, &s);
	assert_int_equal(s.positions, 6);
	assert_int_equal(s.lost, 2); /* 12 -> 65535 is a step back (a restart), not 65522 lost */
}

/* 1 kHz for one second of samples, written as a source would: every one arrives, in order, stamps rising. */
static void test_one_khz_stream(void **state)
{
	struct pair *p = *state;
	struct cl_can_event ev;
	int64_t last = 0;
	int got = 0;
	for (int i = 0; i < 1000; i++) {
		put_pos(p, i * 100, (uint16_t)(100 + i)); /* 0.1 mm a sample: 100 mm/s */
		if (i % 16 == 15 || i == 999) {
			while (cl_can_recv(p->can, &ev) == 0) {
				assert_int_equal(ev.u.pos.pos_um, got * 100);
				assert_true(ev.host_ns >= last);
				if (got > 0)
					assert_int_equal(ev.lost, 0);
				last = ev.host_ns;
				got++;
			}
		}
	}
	assert_int_equal(got, 1000);
}

static void test_filters(void **state)
{
	struct pair *p = *state;
	struct can_frame f;
	memset(&f, 0, sizeof f);
	f.can_id = 0x123; /* foreign id */
	f.len = 8;
	put(p, &f);
	f.can_id = CL_CAN_ID_POSITION | CAN_RTR_FLAG; /* remote request for our id */
	put(p, &f);
	f.can_id = CL_CAN_ID_POSITION | CAN_EFF_FLAG; /* 29-bit id with the same low bits */
	put(p, &f);
	put_pos(p, 42, 1);
	struct cl_can_event ev;
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_int_equal(ev.kind, CL_CAN_POSITION);
	assert_int_equal(ev.u.pos.pos_um, 42);
	struct cl_can_stats s;
	cl_can_get_stats(p->can, &s);
	assert_int_equal(s.filtered, 3);
	assert_int_equal(s.frames, 1);
}

static void test_errors_and_bus_off(void **state)
{
	struct pair *p = *state;
	struct can_frame f;
	struct cl_can_event ev;
	memset(&f, 0, sizeof f);
	f.can_id = CAN_ERR_FLAG | CAN_ERR_CRTL;
	f.len = CAN_ERR_DLC;
	f.data[1] = CAN_ERR_CRTL_RX_WARNING;
	put(p, &f);
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_int_equal(ev.kind, CL_CAN_ERROR);
	assert_true(ev.u.err.warning);

	memset(&f, 0, sizeof f);
	f.can_id = CAN_ERR_FLAG | CAN_ERR_BUSOFF;
	f.len = CAN_ERR_DLC;
	f.data[6] = 255;
	put(p, &f);
	assert_int_equal(cl_can_recv(p->can, &ev), -CL_EIO);
	assert_non_null(strstr(cl_err_msg(), "bus-off"));
	assert_int_equal(ev.kind, CL_CAN_ERROR);
	assert_true(ev.u.err.bus_off);
	struct cl_can_stats s;
	cl_can_get_stats(p->can, &s);
	assert_true(s.bus_off);
	assert_int_equal(s.bus_off_events, 1);
	/* nothing goes out while bus-off */
	assert_int_equal(cl_can_laser_set(p->can, true, 50), -CL_EIO);
	/* the controller restarts */
	memset(&f, 0, sizeof f);
	f.can_id = CAN_ERR_FLAG | CAN_ERR_RESTARTED;
	f.len = CAN_ERR_DLC;
	put(p, &f);
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_true(ev.u.err.restarted);
	cl_can_get_stats(p->can, &s);
	assert_false(s.bus_off);
	assert_int_equal(cl_can_laser_set(p->can, true, 50), 0);
}

static void test_laser(void **state)
{
	struct pair *p = *state;
	assert_int_equal(cl_can_laser_set(p->can, true, 75), 0);
	struct can_frame f;
	assert_int_equal(read(p->peer, &f, sizeof f), (ssize_t)sizeof f);
	assert_int_equal(f.can_id, CL_CAN_ID_LASER_CMD);
	assert_int_equal(f.len, 2);
	assert_int_equal(f.data[0], 1);
	assert_int_equal(f.data[1], 75);
	assert_int_equal(cl_can_laser_set(p->can, true, 101), -CL_ERANGE);

	struct cl_can_laser st = { .on = true, .power_pct = 75, .fault = 0 };
	cl_can_encode_laser(&f, CL_CAN_ID_LASER_STATE, &st);
	put(p, &f);
	struct cl_can_event ev;
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	assert_int_equal(ev.kind, CL_CAN_LASER);
	assert_true(ev.u.laser.on);
	assert_int_equal(ev.u.laser.power_pct, 75);
}

static void test_malformed(void **state)
{
	struct pair *p = *state;
	uint8_t junk[5] = { 1, 2, 3, 4, 5 };
	assert_int_equal(write(p->peer, junk, sizeof junk), 5);
	struct cl_can_event ev;
	assert_int_equal(cl_can_recv(p->can, &ev), -CL_EPROTO);
	assert_non_null(strstr(cl_err_msg(), "5 bytes"));
	struct can_frame f;
	memset(&f, 0, sizeof f);
	f.can_id = CL_CAN_ID_POSITION;
	f.len = 12;
	put(p, &f);
	assert_int_equal(cl_can_recv(p->can, &ev), -CL_EPROTO);
	f.len = 4; /* our id, wrong length */
	put(p, &f);
	assert_int_equal(cl_can_recv(p->can, &ev), -CL_EPROTO);
	/* and the stream goes on */
	put_pos(p, 5, 1);
	assert_int_equal(cl_can_recv(p->can, &ev), 0);
	struct cl_can_stats s;
	cl_can_get_stats(p->can, &s);
	assert_int_equal(s.malformed, 3);
	/* the peer hangs up */
	close(p->peer);
	p->peer = -1;
	assert_int_equal(cl_can_recv(p->can, &ev), -CL_EIO);
	int sv[2];
	assert_int_equal(socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv), 0);
	p->peer = sv[1];
	close(sv[0]);
}

static void test_open_errors_and_config(void **state)
{
	(void)state;
	int sv[2];
	assert_int_equal(socketpair(AF_UNIX, SOCK_STREAM, 0, sv), 0);
	cl_can *c;
	assert_int_equal(cl_can_open_fd(sv[0], NULL, &c), -CL_EINVAL); /* a byte stream cannot carry frames */
	assert_non_null(strstr(cl_err_msg(), "datagram"));
	close(sv[1]);

	cl_config *cfg;
	assert_int_equal(cl_config_parse("can = { interface = \"can1\"; position_id = 0x181; error_frames = false; };",
					 "t.conf", &cfg),
			 0);
	struct cl_can_params pr;
	cl_can_params_default(&pr);
	assert_int_equal(cl_can_params_from_config(cfg, "can", &pr), 0);
	assert_string_equal(pr.ifname, "can1");
	assert_int_equal(pr.position_id, 0x181);
	assert_false(pr.error_frames);
	cl_config_destroy(cfg);
	assert_int_equal(cl_config_parse("can = { position_id = 0x0A1; };", "t.conf", &cfg), 0);
	cl_can_params_default(&pr);
	assert_int_equal(cl_can_params_from_config(cfg, "can", &pr), -CL_EINVAL);
	cl_config_destroy(cfg);
	assert_int_equal(cl_config_parse("can = { position_id = 0x800; };", "t.conf", &cfg), 0);
	cl_can_params_default(&pr);
	assert_true(cl_can_params_from_config(cfg, "can", &pr) < 0); /* beyond 11 bits */
	assert_non_null(strstr(cl_err_msg(), "can.position_id"));
	cl_config_destroy(cfg);
	assert_int_equal(cl_config_parse("can = { bitrate = 500000; };", "t.conf", &cfg), 0);
	assert_int_equal(cl_can_params_from_config(cfg, "can", &pr), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "can.bitrate: unknown key"));
	cl_config_destroy(cfg);

	/* error frames off: the seam drops them like the kernel would */
	assert_int_equal(socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv), 0);
	cl_can_params_default(&pr);
	pr.error_frames = false;
	assert_int_equal(cl_can_open_fd(sv[0], &pr, &c), 0);
	struct can_frame f;
	memset(&f, 0, sizeof f);
	f.can_id = CAN_ERR_FLAG | CAN_ERR_BUSOFF;
	f.len = 8;
	assert_int_equal(write(sv[1], &f, sizeof f), (ssize_t)sizeof f);
	struct cl_can_event ev;
	assert_int_equal(cl_can_recv(c, &ev), -CL_EEMPTY);
	cl_can_close(c);
	close(sv[1]);
	cl_can_close(NULL);
}

/* The real path: a raw AF_CAN socket on vcan0, where the kernel has one. */
static void test_af_can(void **state)
{
	(void)state;
	struct cl_can_params pr;
	cl_can_params_default(&pr);
	snprintf(pr.ifname, sizeof pr.ifname, "vcan0");
	cl_can *a;
	int rc = cl_can_open(&pr, &a);
	if (rc == -EAFNOSUPPORT || rc == -ENODEV || rc == -EPERM) {
		printf("  skipped: %s\n", cl_err_msg());
		skip();
	}
	assert_int_equal(rc, 0);
	cl_can *b;
	assert_int_equal(cl_can_open(&pr, &b), 0);
	struct can_frame f;
	struct cl_can_position pos = { .pos_um = 777, .counter = 1, .flags = CL_CAN_POS_VALID };
	cl_can_encode_position(&f, CL_CAN_ID_POSITION, &pos);
	assert_int_equal(cl_can_send(b, &f), 0);
	assert_int_equal(cl_can_wait(a, 200), 0);
	struct cl_can_event ev;
	assert_int_equal(cl_can_recv(a, &ev), 0);
	assert_int_equal(ev.u.pos.pos_um, 777);
	assert_true(ev.kernel_ts);
	cl_can_close(a);
	cl_can_close(b);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(test_codecs),
		cmocka_unit_test_setup_teardown(test_position_stream_timestamps_and_loss, setup, teardown),
		cmocka_unit_test_setup_teardown(test_one_khz_stream, setup, teardown),
		cmocka_unit_test_setup_teardown(test_filters, setup, teardown),
		cmocka_unit_test_setup_teardown(test_errors_and_bus_off, setup, teardown),
		cmocka_unit_test_setup_teardown(test_laser, setup, teardown),
		cmocka_unit_test_setup_teardown(test_malformed, setup, teardown),
		cmocka_unit_test(test_open_errors_and_config),
		cmocka_unit_test(test_af_can),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
