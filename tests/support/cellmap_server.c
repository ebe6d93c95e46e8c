/* The reference map server for tests (cellmap_server.h): libmodbus in a thread on 127.0.0.1. */
#include "cellmap_server.h"

#include "clampless/error.h"

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <modbus.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

struct cellmap_server {
	pthread_t thread;
	pthread_mutex_t lock;
	modbus_t *ctx;
	modbus_mapping_t *map;
	int listen_fd, client_fd;
	int stop_pipe[2];
	int port;
	int64_t t0_ns;

	enum cellmap_server_mode mode;
	int mode_arg;
	int move_ms;
	bool part_present, estop, pallet;
	bool drop_now;
	bool reads_fail; /* CMS_EXCEPTION_READS, armed */
	uint32_t garbage_state;

	/* robot */
	int state, fault;
	uint16_t ack_seq, done_seq, result;
	cl_tf pose, from, via, to;
	int code;
	bool via_used;
	int64_t move_t0_ns;
	uint16_t moving_seq;
	uint16_t last_hb;
	int64_t last_hb_ns;

	cl_tf home;
	struct cellmap_server_info info;
	uint8_t *times_taken; /* 65536 counters */
};

static int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static cl_tf lerp_tf(const cl_tf *a, const cl_tf *b, double s)
{
	cl_quat q = cl_quat_slerp(cl_tf_quat(a), cl_tf_quat(b), s);
	double t[3];
	for (int i = 0; i < 3; i++)
		t[i] = a->t[i] + s * (b->t[i] - a->t[i]);
	return cl_tf_from_quat(q, t);
}

static void close_client(cellmap_server *s)
{
	if (s->client_fd >= 0) {
		close(s->client_fd);
		s->client_fd = -1;
		modbus_set_socket(s->ctx, -1);
	}
}

/* Safe state of the map: stop, conveyor, laser and pallet release off; vacuum kept. */
static void fault(cellmap_server *s, int code)
{
	if (s->state == CL_STATE_FAULT)
		return;
	s->state = CL_STATE_FAULT;
	s->fault = code;
	uint8_t *c = s->map->tab_bits;
	c[CL_COIL_CONVEYOR] = c[CL_COIL_LASER] = c[CL_COIL_PALLET_RELEASE] = 0;
}

static void tick(cellmap_server *s)
{
	int64_t t = now_ns();
	uint16_t *hr = s->map->tab_registers;
	if (hr[CL_HR_HEARTBEAT] != s->last_hb) {
		s->last_hb = hr[CL_HR_HEARTBEAT];
		s->last_hb_ns = t;
	}
	if (hr[CL_HR_WATCHDOG_MS] && t - s->last_hb_ns > (int64_t)hr[CL_HR_WATCHDOG_MS] * 1000000)
		fault(s, CL_FAULT_WATCHDOG);
	if (s->estop)
		fault(s, CL_FAULT_ESTOP);
	if (s->state == CL_STATE_MOVING && s->move_ms > 0) {
		double f = (double)(t - s->move_t0_ns) / ((double)s->move_ms * 1e6);
		if (f >= 1.0) {
			s->pose = s->to;
			s->state = CL_STATE_DONE;
			s->done_seq = s->moving_seq;
		} else if (s->via_used) {
			s->pose = f < 0.5 ? lerp_tf(&s->from, &s->via, 2 * f) : lerp_tf(&s->via, &s->to, 2 * f - 1);
		} else {
			s->pose = lerp_tf(&s->from, &s->to, f);
		}
	}
	uint8_t *c = s->map->tab_bits, *di = s->map->tab_input_bits;
	di[CL_DI_VACUUM_OK] = c[CL_COIL_VACUUM] && s->part_present;
	di[CL_DI_PALLET_IN_POS] = s->pallet;
	di[CL_DI_FAULT] = s->state == CL_STATE_FAULT;
	di[CL_DI_ESTOP] = s->estop;
	di[CL_DI_ROBOT_READY] = s->state != CL_STATE_FAULT && !s->estop;

	uint16_t *ir = s->map->tab_input_registers;
	ir[CL_IR_MAGIC] = s->mode == CMS_WRONG_MAGIC ? 0x1234 : CL_CELLMAP_MAGIC;
	ir[CL_IR_VERSION] = CL_CELLMAP_VERSION;
	ir[CL_IR_STATE] = (uint16_t)s->state;
	ir[CL_IR_FAULT] = (uint16_t)s->fault;
	ir[CL_IR_ACK_SEQ] = s->ack_seq;
	ir[CL_IR_RESULT] = s->result;
	ir[CL_IR_DONE_SEQ] = s->done_seq;
	uint16_t in = 0, out = 0;
	for (int i = 0; i < CL_DI_COUNT; i++)
		in |= (uint16_t)((di[i] ? 1u : 0u) << i);
	for (int i = 0; i < CL_COIL_COUNT; i++)
		out |= (uint16_t)((c[i] ? 1u : 0u) << i);
	ir[CL_IR_INPUTS] = in;
	ir[CL_IR_OUTPUTS] = out;
	ir[CL_IR_HEARTBEAT_ECHO] = s->last_hb;
	cl_cellmap_put_u32(ir + CL_IR_TIME_MS, (uint32_t)((t - s->t0_ns) / 1000000));
	cl_cellmap_put_pose(ir + CL_IR_POSE, &s->pose);
	if (s->mode == CMS_BAD_POSE)
		ir[CL_IR_POSE] = 0x7FC0, ir[CL_IR_POSE + 1] = 0; /* quiet NaN */
}

static int judge(cellmap_server *s, int code, float speed, cl_tf *a, cl_tf *b)
{
	const uint16_t *hr = s->map->tab_registers;
	if (code <= CL_CMD_NONE || code >= CL_CMD_COUNT)
		return CL_RESULT_UNKNOWN_CMD;
	if (code == CL_CMD_ABORT || code == CL_CMD_RESET)
		return (code == CL_CMD_RESET && s->estop) ? CL_RESULT_NOT_READY : CL_RESULT_ACCEPTED;
	if (s->state == CL_STATE_FAULT || s->estop)
		return CL_RESULT_NOT_READY;
	if (s->state == CL_STATE_MOVING)
		return CL_RESULT_BUSY;
	if (!isfinite(speed) || speed <= 0)
		return CL_RESULT_BAD_ARG;
	if (code != CL_CMD_HOME && cl_cellmap_get_pose(hr + CL_HR_CMD_POSE_A, "A", a) < 0)
		return CL_RESULT_BAD_ARG;
	if (code == CL_CMD_SWEEP && cl_cellmap_get_pose(hr + CL_HR_CMD_POSE_B, "B", b) < 0)
		return CL_RESULT_BAD_ARG;
	return CL_RESULT_ACCEPTED;
}

/* After a write: take the command if CMD_SEQ is new (docs/modbus.md, handshake rule 1 and 2). */
static void take_command(cellmap_server *s)
{
	const uint16_t *hr = s->map->tab_registers;
	uint16_t seq = hr[CL_HR_CMD_SEQ];
	if (seq == 0 || seq == s->ack_seq)
		return;
	int code = hr[CL_HR_CMD_CODE];
	float speed = cl_cellmap_get_f32(hr + CL_HR_CMD_SPEED);
	cl_tf a = s->home, b = s->home;
	int r = judge(s, code, speed, &a, &b);
	if (s->times_taken[seq] < 255)
		s->times_taken[seq]++;
	s->info.exec_count_last = s->times_taken[seq];
	s->info.last_seq_taken = seq;
	s->ack_seq = seq;
	s->result = (uint16_t)r;
	if (r != CL_RESULT_ACCEPTED)
		return;
	s->info.executed++;
	if (code == CL_CMD_ABORT) {
		if (s->state == CL_STATE_MOVING)
			s->state = CL_STATE_DONE;
		s->done_seq = seq;
		return;
	}
	if (code == CL_CMD_RESET) {
		s->state = CL_STATE_IDLE;
		s->fault = CL_FAULT_NONE;
		s->done_seq = seq;
		s->last_hb_ns = now_ns();
		return;
	}
	s->from = s->pose;
	s->via_used = code == CL_CMD_SWEEP;
	s->via = a;
	s->to = code == CL_CMD_SWEEP ? b : a;
	s->code = code;
	s->moving_seq = seq;
	s->move_t0_ns = now_ns();
	s->state = CL_STATE_MOVING;
}

static bool writes_cmd_seq(const uint8_t *q, int len)
{
	if (len < 12)
		return false;
	int fc = q[7];
	int addr = q[8] << 8 | q[9];
	if (fc == 0x06)
		return addr == CL_HR_CMD_SEQ;
	int n = q[10] << 8 | q[11];
	return (fc == 0x10 || fc == 0x17) && addr <= CL_HR_CMD_SEQ && addr + n > CL_HR_CMD_SEQ;
}

/* FC16 applied by hand, for the mode that takes a command and then drops the link without a reply. */
static void apply_fc16(cellmap_server *s, const uint8_t *q, int len)
{
	int addr = q[8] << 8 | q[9], n = q[10] << 8 | q[11];
	if (q[7] != 0x10 || len < 13 + 2 * n || addr + n > CL_HR_COUNT)
		return;
	for (int i = 0; i < n; i++)
		s->map->tab_registers[addr + i] = (uint16_t)(q[13 + 2 * i] << 8 | q[14 + 2 * i]);
}

static void handle(cellmap_server *s, const uint8_t *q, int len)
{
	s->info.requests++;
	bool cmd = writes_cmd_seq(q, len);
	if (cmd)
		s->info.cmd_writes++;
	switch (s->mode) {
	case CMS_SILENT:
		return;
	case CMS_EXCEPTION:
		modbus_reply_exception(s->ctx, q, (unsigned)(s->mode_arg ? s->mode_arg : MODBUS_EXCEPTION_SLAVE_OR_SERVER_FAILURE));
		return;
	case CMS_EXCEPTION_READS:
		if (cmd)
			s->reads_fail = true;
		if (q[7] == 0x04 && s->reads_fail) {
			modbus_reply_exception(s->ctx, q, (unsigned)(s->mode_arg ? s->mode_arg : MODBUS_EXCEPTION_SLAVE_OR_SERVER_BUSY));
			return;
		}
		break;
	case CMS_GARBAGE:
	case CMS_GARBAGE_FRAMED: {
		uint8_t junk[300];
		int n = s->mode_arg > 0 && s->mode_arg <= 256 ? s->mode_arg : 16, k = 0;
		if (s->mode == CMS_GARBAGE_FRAMED) {
			/* transaction id, protocol 0 and unit echoed, a length that may lie, the request's function */
			memcpy(junk, q, 4);
			junk[4] = (uint8_t)((n + 2) >> 8);
			junk[5] = (uint8_t)(n + 2);
			junk[6] = q[6];
			junk[7] = q[7];
			k = 8;
		}
		for (int i = 0; i < n; i++) {
			s->garbage_state = s->garbage_state * 1103515245u + 12345u;
			junk[k + i] = (uint8_t)(s->garbage_state >> 16);
		}
		if (write(s->client_fd, junk, (size_t)(k + n)) < 0)
			close_client(s);
		return;
	}
	case CMS_DROP_BEFORE_CMD:
		if (cmd) {
			s->mode = CMS_NORMAL;
			close_client(s);
			return;
		}
		break;
	case CMS_DROP_AFTER_CMD:
		if (cmd) {
			s->mode = CMS_NORMAL;
			apply_fc16(s, q, len);
			take_command(s);
			close_client(s);
			return;
		}
		break;
	default:
		break;
	}
	tick(s);
	if (modbus_reply(s->ctx, q, len, s->map) < 0) {
		close_client(s);
		return;
	}
	if (q[7] == 0x06 || q[7] == 0x10 || q[7] == 0x17) {
		if (q[7] == 0x06 && (q[8] << 8 | q[9]) == CL_HR_WATCHDOG_MS)
			s->last_hb_ns = now_ns(); /* arming the watchdog starts its period */
		take_command(s);
	}
	tick(s);
}

static void *serve(void *p)
{
	cellmap_server *s = p;
	uint8_t q[MODBUS_TCP_MAX_ADU_LENGTH];
	for (;;) {
		struct pollfd pf[3] = { { s->stop_pipe[0], POLLIN, 0 }, { s->listen_fd, POLLIN, 0 }, { -1, POLLIN, 0 } };
		pthread_mutex_lock(&s->lock);
		if (s->drop_now) {
			s->drop_now = false;
			close_client(s);
		}
		pf[2].fd = s->client_fd;
		pthread_mutex_unlock(&s->lock);
		int rc = poll(pf, 3, 1);
		if (rc < 0 && errno != EINTR)
			break;
		if (pf[0].revents)
			break;
		pthread_mutex_lock(&s->lock);
		tick(s);
		if (pf[1].revents & POLLIN) {
			int c = accept(s->listen_fd, NULL, NULL);
			if (c >= 0) {
				close_client(s); /* one client: the newest wins */
				int one = 1;
				setsockopt(c, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
				s->client_fd = c;
				modbus_set_socket(s->ctx, c);
				s->info.connections++;
			}
		}
		if (pf[2].fd >= 0 && pf[2].fd == s->client_fd && (pf[2].revents & (POLLIN | POLLHUP | POLLERR))) {
			int n = modbus_receive(s->ctx, q);
			if (n > 0)
				handle(s, q, n);
			else if (n < 0)
				close_client(s);
		}
		pthread_mutex_unlock(&s->lock);
	}
	return NULL;
}

int cellmap_server_start(const cl_tf *home, cellmap_server **out)
{
	*out = NULL;
	cellmap_server *s = calloc(1, sizeof *s);
	if (!s)
		return -ENOMEM;
	s->times_taken = calloc(65536, 1);
	s->ctx = modbus_new_tcp("127.0.0.1", 0);
	s->map = modbus_mapping_new(CL_COIL_COUNT, CL_DI_COUNT, CL_HR_COUNT, CL_IR_COUNT);
	if (!s->times_taken || !s->ctx || !s->map)
		goto err;
	s->listen_fd = modbus_tcp_listen(s->ctx, 4);
	if (s->listen_fd < 0)
		goto err;
	struct sockaddr_in a;
	socklen_t al = sizeof a;
	if (getsockname(s->listen_fd, (struct sockaddr *)&a, &al) < 0)
		goto err_listen;
	s->port = ntohs(a.sin_port);
	if (pipe(s->stop_pipe) < 0)
		goto err_listen;
	pthread_mutex_init(&s->lock, NULL);
	s->client_fd = -1;
	s->t0_ns = now_ns();
	s->last_hb_ns = s->t0_ns;
	s->move_ms = 20;
	s->part_present = true;
	s->garbage_state = 12345;
	s->pose = home ? *home : cl_tf_identity();
	s->home = s->pose;
	tick(s);
	if (pthread_create(&s->thread, NULL, serve, s) != 0)
		goto err_pipe;
	*out = s;
	return 0;

err_pipe:
	close(s->stop_pipe[0]);
	close(s->stop_pipe[1]);
	pthread_mutex_destroy(&s->lock);
err_listen:
	close(s->listen_fd);
err:
	if (s->map)
		modbus_mapping_free(s->map);
	if (s->ctx)
		modbus_free(s->ctx);
	free(s->times_taken);
	free(s);
	return -EIO;
}

void cellmap_server_stop(cellmap_server *s)
{
	if (!s)
		return;
	if (write(s->stop_pipe[1], "x", 1) < 0) {
		/* cannot happen on a fresh pipe; the join below would hang, so say so */
		abort();
	}
	pthread_join(s->thread, NULL);
	close_client(s);
	close(s->listen_fd);
	close(s->stop_pipe[0]);
	close(s->stop_pipe[1]);
	pthread_mutex_destroy(&s->lock);
	modbus_mapping_free(s->map);
	modbus_free(s->ctx);
	free(s->times_taken);
	free(s);
}

int cellmap_server_port(const cellmap_server *s)
{
	return s->port;
}

void cellmap_server_set_mode(cellmap_server *s, enum cellmap_server_mode mode, int arg)
{
	pthread_mutex_lock(&s->lock);
	s->mode = mode;
	s->mode_arg = arg;
	s->reads_fail = false;
	tick(s);
	pthread_mutex_unlock(&s->lock);
}

void cellmap_server_set_move_ms(cellmap_server *s, int move_ms)
{
	pthread_mutex_lock(&s->lock);
	s->move_ms = move_ms;
	pthread_mutex_unlock(&s->lock);
}

void cellmap_server_set_input(cellmap_server *s, int di, bool on)
{
	pthread_mutex_lock(&s->lock);
	if (di == CL_DI_PALLET_IN_POS)
		s->pallet = on;
	else if (di == CL_DI_ESTOP)
		s->estop = on;
	tick(s);
	pthread_mutex_unlock(&s->lock);
}

void cellmap_server_set_part_present(cellmap_server *s, bool present)
{
	pthread_mutex_lock(&s->lock);
	s->part_present = present;
	tick(s);
	pthread_mutex_unlock(&s->lock);
}

void cellmap_server_drop(cellmap_server *s)
{
	pthread_mutex_lock(&s->lock);
	s->drop_now = true;
	pthread_mutex_unlock(&s->lock);
	/* wait until the server thread has done it, so the test's next step sees a closed link */
	for (int i = 0; i < 1000; i++) {
		pthread_mutex_lock(&s->lock);
		bool done = !s->drop_now;
		pthread_mutex_unlock(&s->lock);
		if (done)
			return;
		struct timespec ts = { 0, 1000000 };
		nanosleep(&ts, NULL);
	}
}

void cellmap_server_info(cellmap_server *s, struct cellmap_server_info *out)
{
	pthread_mutex_lock(&s->lock);
	tick(s);
	*out = s->info;
	out->ack_seq = s->ack_seq;
	out->done_seq = s->done_seq;
	out->state = s->state;
	out->fault = s->fault;
	out->coils = s->map->tab_input_registers[CL_IR_OUTPUTS];
	memcpy(out->hr, s->map->tab_registers, sizeof out->hr);
	out->pose = s->pose;
	out->client_nodelay = -1;
	if (s->client_fd >= 0) {
		int v = 0;
		socklen_t l = sizeof v;
		if (getsockopt(s->client_fd, IPPROTO_TCP, TCP_NODELAY, &v, &l) == 0)
			out->client_nodelay = v ? 1 : 0;
	}
	pthread_mutex_unlock(&s->lock);
}

int cellmap_server_times_taken(cellmap_server *s, uint16_t seq)
{
	pthread_mutex_lock(&s->lock);
	int n = s->times_taken[seq];
	pthread_mutex_unlock(&s->lock);
	return n;
}
