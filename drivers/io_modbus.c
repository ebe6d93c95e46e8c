/* Cell I/O over Modbus TCP (libmodbus 3.1.6 client): the client side of docs/modbus.md.
 *
 * One handle, one thread. Every request is bounded by response_timeout_ms; a link that fails (reset,
 * timeout, garbage) is closed at once, so a late reply can never be taken for the answer to a later request,
 * and reopened on a later call with a doubling delay. Commands carry sequence numbers the robot executes at
 * most once; a command whose write was cut off is resent under the same number only after the robot's
 * ACK_SEQ shows it did not take it, and never after its acknowledgement deadline. */
#include "cell_io_impl.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <errno.h>
#include <math.h>
#include <modbus.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

struct mb_io {
	struct cl_cell_io base;
	modbus_t *ctx;
	int fd; /* -1 while the link is down */

	char host[256];
	char port[8];
	int unit_id;
	int connect_timeout_ms, response_timeout_ms, heartbeat_ms, watchdog_ms, ack_timeout_ms;
	int reconnect_min_ms, reconnect_max_ms;

	int backoff_ms;          /* delay after the next failed attempt */
	int64_t next_attempt_ns; /* no reconnect before this */
	char down_reason[160];   /* why the link is down, for messages */

	uint16_t last_seq;       /* the last number this client used, 0 = none */
	uint16_t heartbeat;
	int64_t next_heartbeat_ns;

	/* The command written but not yet known to be acknowledged. */
	bool pending;
	uint16_t pending_seq;
	int64_t pending_deadline_ns;
	uint16_t pending_block[CL_HR_CMD_NREGS];

	struct cl_cell_status last; /* the last good status */
};

static struct mb_io *mb(cl_cell_io *io)
{
	return (struct mb_io *)io;
}

static int64_t now_ns(void)
{
	return cl_cell_io_now_ns();
}

static void sleep_ms(int ms)
{
	struct timespec ts = { ms / 1000, (long)(ms % 1000) * 1000000L };
	while (nanosleep(&ts, &ts) < 0 && errno == EINTR)
		;
}

static void set_timeout(modbus_t *ctx, int ms)
{
	modbus_set_response_timeout(ctx, (uint32_t)(ms / 1000), (uint32_t)(ms % 1000) * 1000u);
	/* gaps between the bytes of one reply: on a LAN they come in one segment, this only bounds a trickle */
	modbus_set_byte_timeout(ctx, (uint32_t)(ms / 1000), (uint32_t)(ms % 1000) * 1000u);
}

/* --- link state ---------------------------------------------------------------------------------------- */

static void link_down(struct mb_io *m, const char *why, bool failed_attempt)
{
	int old = m->fd;
	if (m->fd >= 0) {
		modbus_close(m->ctx);
		cl_warn("modbus %s:%s: link down: %s", m->host, m->port, why);
	}
	m->fd = -1;
	snprintf(m->down_reason, sizeof m->down_reason, "%s", why);
	int64_t t = now_ns();
	if (failed_attempt) {
		m->next_attempt_ns = t + (int64_t)m->backoff_ms * 1000000;
		m->backoff_ms = m->backoff_ms * 2 > m->reconnect_max_ms ? m->reconnect_max_ms : m->backoff_ms * 2;
	} else {
		/* a link that was up may come straight back (server restart): try at once, then back off */
		m->next_attempt_ns = t;
	}
	cl_cell_io_fd_changed(&m->base, old, -1);
}

static bool is_exception(int e)
{
	return e >= EMBXILFUN && e <= EMBXGTAR;
}

static bool is_garbage(int e)
{
	return e == EMBBADCRC || e == EMBBADDATA || e == EMBBADEXC || e == EMBMDATA || e == EMBBADSLAVE ||
	       e == EMBUNKEXC;
}

/* A libmodbus call failed with errno e while doing `what`: classify, drop the link unless the peer answered
 * a well-formed exception, and return the error. */
static int request_failed(struct mb_io *m, int e, const char *what)
{
	char why[200];
	snprintf(why, sizeof why, "%s: %s", what, modbus_strerror(e));
	if (is_exception(e)) {
		m->base.stats.exceptions++;
		return cl_errorf(-CL_EPROTO, "modbus %s:%s unit %d: %s: exception reply: %s", m->host, m->port,
				 m->unit_id, what, modbus_strerror(e));
	}
	int code;
	if (e == ETIMEDOUT) {
		m->base.stats.timeouts++;
		code = -CL_ETIMEOUT;
		snprintf(why, sizeof why, "%s: no reply within %d ms", what, m->response_timeout_ms);
	} else if (is_garbage(e)) {
		m->base.stats.garbage++;
		code = -CL_EPROTO;
	} else {
		code = -CL_EIO;
	}
	link_down(m, why, false);
	return cl_errorf(code, "modbus %s:%s: %s", m->host, m->port, why);
}

/* A reply that libmodbus accepted but whose content breaks the map: the peer is not a cell or is confused. */
static int garbage(struct mb_io *m, const char *why)
{
	m->base.stats.garbage++;
	link_down(m, why, false);
	return cl_errorf(-CL_EPROTO, "modbus %s:%s: %s", m->host, m->port, why);
}

/* --- status ---------------------------------------------------------------------------------------------- */

static bool finite_tf(const cl_tf *T);

/* Decode one status block; a message in `why` and -1 when it breaks the map. */
static int decode_status(const uint16_t r[CL_IR_COUNT], struct cl_cell_status *st, char *why, size_t n)
{
	if (r[CL_IR_MAGIC] != CL_CELLMAP_MAGIC || r[CL_IR_VERSION] != CL_CELLMAP_VERSION) {
		snprintf(why, n, "not a clampless cell map: magic 0x%04x version %u (want 0x%04x version %u)",
			 r[CL_IR_MAGIC], r[CL_IR_VERSION], CL_CELLMAP_MAGIC, CL_CELLMAP_VERSION);
		return -1;
	}
	if (r[CL_IR_STATE] >= CL_STATE_COUNT || r[CL_IR_FAULT] >= CL_FAULT_COUNT ||
	    r[CL_IR_RESULT] >= CL_RESULT_COUNT) {
		snprintf(why, n, "status out of range: state %u fault %u result %u", r[CL_IR_STATE], r[CL_IR_FAULT],
			 r[CL_IR_RESULT]);
		return -1;
	}
	if (cl_cellmap_get_pose(r + CL_IR_POSE, "flange pose (IR 12..25)", &st->T_W_T) < 0) {
		snprintf(why, n, "%s", cl_err_msg());
		return -1;
	}
	/* The bound the client puts on its own targets (check_cmd): a flange 1 km away is a broken peer. */
	if (!finite_tf(&st->T_W_T)) {
		snprintf(why, n, "flange pose (IR 12..25) out of range: (%g, %g, %g) mm", st->T_W_T.t[0], st->T_W_T.t[1],
			 st->T_W_T.t[2]);
		return -1;
	}
	st->state = r[CL_IR_STATE];
	st->fault = r[CL_IR_FAULT];
	st->ack_seq = r[CL_IR_ACK_SEQ];
	st->result = r[CL_IR_RESULT];
	st->done_seq = r[CL_IR_DONE_SEQ];
	st->inputs = r[CL_IR_INPUTS];
	st->outputs = r[CL_IR_OUTPUTS];
	st->heartbeat_echo = r[CL_IR_HEARTBEAT_ECHO];
	st->robot_ms = cl_cellmap_get_u32(r + CL_IR_TIME_MS);
	st->vacuum_ok = st->inputs & (1u << CL_DI_VACUUM_OK);
	st->pallet_in_pos = st->inputs & (1u << CL_DI_PALLET_IN_POS);
	st->robot_ready = st->inputs & (1u << CL_DI_ROBOT_READY);
	st->fault_active = st->inputs & (1u << CL_DI_FAULT);
	st->estop = st->inputs & (1u << CL_DI_ESTOP);
	return 0;
}

/* One FC04 read of the whole status; the link must be up. */
static int read_status(struct mb_io *m, struct cl_cell_status *st)
{
	uint16_t r[CL_IR_COUNT];
	int64_t t0 = now_ns();
	int rc = modbus_read_input_registers(m->ctx, 0, CL_IR_COUNT, r);
	int e = errno;
	int64_t t1 = now_ns();
	if (rc < 0)
		return request_failed(m, e, "read status (FC04 IR 0..25)");
	if (rc != CL_IR_COUNT)
		return garbage(m, "read status: short reply");
	struct cl_cell_status s;
	memset(&s, 0, sizeof s);
	char why[200];
	if (decode_status(r, &s, why, sizeof why) < 0)
		return garbage(m, why);
	s.host_ns = t1;
	s.rtt_ns = t1 - t0;
	m->last = s;
	*st = s;
	return 0;
}

/* --- commands -------------------------------------------------------------------------------------------- */

static uint16_t next_seq(const struct mb_io *m, uint16_t ack)
{
	/* never reuse a number this client has used (an abandoned write might still be taken), nor one the robot
	 * has taken: go past whichever is later */
	if (m->last_seq == 0)
		return cl_cellmap_seq_next(ack);
	unsigned d = (unsigned)((ack - m->last_seq + 65535u) % 65535u);
	bool ack_later = ack != 0 && d != 0 && d < 32768u;
	return cl_cellmap_seq_next(ack_later ? ack : m->last_seq);
}

/* Wait until the robot's ACK_SEQ shows the pending command, or its deadline. 0 acknowledged (verdict in st),
 * -CL_ETIMEOUT at the deadline (abandoned), another negative code on link loss (still pending). */
static int await_ack(struct mb_io *m, struct cl_cell_status *st)
{
	for (;;) {
		int rc = read_status(m, st);
		if (rc < 0)
			return rc;
		if (st->ack_seq == m->pending_seq) {
			m->pending = false;
			return 0;
		}
		if (now_ns() >= m->pending_deadline_ns) {
			m->pending = false;
			return cl_errorf(-CL_ETIMEOUT,
					 "modbus %s:%s: seq %u not acknowledged within %d ms (robot ack_seq %u); "
					 "abandoned, it will not be resent",
					 m->host, m->port, m->pending_seq, m->ack_timeout_ms, st->ack_seq);
		}
		sleep_ms(1); /* a PLC-style server takes one scan to latch the block */
	}
}

/* With the link up and a fresh status in st: settle a pending command that an exception reply left open. */
static void settle_pending(struct mb_io *m, const struct cl_cell_status *st)
{
	if (!m->pending)
		return;
	if (st->ack_seq == m->pending_seq) {
		m->pending = false;
	} else if (now_ns() >= m->pending_deadline_ns) {
		m->pending = false;
		cl_warn("modbus %s:%s: seq %u was not acknowledged in %d ms; abandoned, not resent", m->host, m->port,
			m->pending_seq, m->ack_timeout_ms);
	}
}

static int write_block(struct mb_io *m)
{
	int rc = modbus_write_registers(m->ctx, CL_HR_CMD_FIRST, CL_HR_CMD_NREGS, m->pending_block);
	if (rc < 0) {
		int e = errno;
		if (is_exception(e))
			m->pending = false; /* the server refused the write: nothing was taken */
		return request_failed(m, e, "write command block (FC16 HR 0..31)");
	}
	return 0;
}

/* --- connect ---------------------------------------------------------------------------------------------- */

/* Bring the link up now: connect, check the map, arm the watchdog, resume a pending command. The status read
 * on the way is returned in *st. */
static int connect_now(struct mb_io *m, struct cl_cell_status *st)
{
	set_timeout(m->ctx, m->connect_timeout_ms);
	if (modbus_connect(m->ctx) < 0) {
		char why[200];
		snprintf(why, sizeof why, "connect: %s", modbus_strerror(errno));
		link_down(m, why, true);
		return cl_errorf(-CL_EIO, "modbus %s:%s: %s (next attempt in %d ms)", m->host, m->port, why,
				 (int)((m->next_attempt_ns - now_ns()) / 1000000));
	}
	m->fd = modbus_get_socket(m->ctx);
	/* libmodbus sets it on its client socket too; make sure: a poll is one small write, never held back */
	int one = 1;
	setsockopt(m->fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
	set_timeout(m->ctx, m->response_timeout_ms);
	m->base.stats.reconnects++;

	int rc = read_status(m, st);
	if (rc < 0)
		goto fail;
	rc = modbus_write_register(m->ctx, CL_HR_WATCHDOG_MS, (uint16_t)m->watchdog_ms);
	if (rc < 0) {
		rc = request_failed(m, errno, "arm watchdog (FC06 HR 33)");
		goto fail;
	}
	m->heartbeat = (uint16_t)(st->heartbeat_echo + 1u);
	if (modbus_write_register(m->ctx, CL_HR_HEARTBEAT, m->heartbeat) < 0) {
		rc = request_failed(m, errno, "heartbeat (FC06 HR 32)");
		goto fail;
	}
	m->next_heartbeat_ns = now_ns() + (int64_t)m->heartbeat_ms * 1000000;

	if (m->pending) {
		if (st->ack_seq == m->pending_seq) {
			m->pending = false;
			cl_info("modbus %s:%s: seq %u was taken before the link dropped; not resent", m->host, m->port,
				m->pending_seq);
		} else if (now_ns() < m->pending_deadline_ns) {
			cl_info("modbus %s:%s: seq %u not taken (robot ack_seq %u); resending it", m->host, m->port,
				m->pending_seq, st->ack_seq);
			m->base.stats.resends++;
			rc = write_block(m);
			if (rc == 0)
				rc = await_ack(m, st);
			if (rc < 0 && m->fd < 0)
				goto fail;
			/* link still up: acknowledged, abandoned at its deadline, or an exception reply (the command
			 * stays pending and the next poll or send settles it) */
		} else {
			m->pending = false;
			cl_warn("modbus %s:%s: seq %u was not acknowledged in %d ms; abandoned, not resent", m->host,
				m->port, m->pending_seq, m->ack_timeout_ms);
		}
	}
	m->backoff_ms = m->reconnect_min_ms;
	cl_info("modbus %s:%s: link up (unit %d, robot %s, ack_seq %u, done_seq %u)", m->host, m->port, m->unit_id,
		cl_cellmap_state_name(st->state), st->ack_seq, st->done_seq);
	cl_cell_io_fd_changed(&m->base, -1, m->fd);
	return 0;

fail:
	/* the link came up but the peer failed the handshake: count it as a failed attempt, back off */
	if (m->fd >= 0) {
		link_down(m, cl_err_msg(), true);
	} else {
		m->next_attempt_ns = now_ns() + (int64_t)m->backoff_ms * 1000000;
		m->backoff_ms = m->backoff_ms * 2 > m->reconnect_max_ms ? m->reconnect_max_ms : m->backoff_ms * 2;
	}
	return rc;
}

/* Up already (0, *fresh = false), brought up now (0, *fresh = true, *st filled), or an error. */
static int ensure_link(struct mb_io *m, struct cl_cell_status *st, bool *fresh)
{
	*fresh = false;
	if (m->fd >= 0)
		return 0;
	int64_t t = now_ns();
	if (t < m->next_attempt_ns)
		return cl_errorf(-CL_EIO, "modbus %s:%s: link down (%s); next attempt in %lld ms", m->host, m->port,
				 m->down_reason, (long long)((m->next_attempt_ns - t + 999999) / 1000000));
	int rc = connect_now(m, st);
	if (rc < 0)
		return rc;
	*fresh = true;
	return 0;
}

/* --- ops ------------------------------------------------------------------------------------------------ */

static int mb_poll(cl_cell_io *io, struct cl_cell_status *st)
{
	struct mb_io *m = mb(io);
	io->stats.polls++;
	bool fresh;
	int rc = ensure_link(m, st, &fresh);
	if (rc < 0 || fresh) {
		if (rc < 0)
			io->stats.poll_errors++;
		return rc;
	}
	if (now_ns() >= m->next_heartbeat_ns) {
		m->heartbeat++;
		if (modbus_write_register(m->ctx, CL_HR_HEARTBEAT, m->heartbeat) < 0) {
			io->stats.poll_errors++;
			return request_failed(m, errno, "heartbeat (FC06 HR 32)");
		}
		m->next_heartbeat_ns = now_ns() + (int64_t)m->heartbeat_ms * 1000000;
	}
	rc = read_status(m, st);
	if (rc < 0) {
		io->stats.poll_errors++;
		return rc;
	}
	settle_pending(m, st);
	return 0;
}

static bool finite_tf(const cl_tf *T)
{
	for (int i = 0; i < 9; i++)
		if (!isfinite(T->r[i]))
			return false;
	for (int i = 0; i < 3; i++)
		if (!isfinite(T->t[i]) || fabs(T->t[i]) > 1e6)
			return false;
	return true;
}

static int check_cmd(const struct cl_cell_cmd *cmd)
{
	if (cmd->code <= CL_CMD_NONE || cmd->code >= CL_CMD_COUNT)
		return cl_errorf(-CL_EINVAL, "cell command: code %d is not a command (1..%d)", cmd->code,
				 CL_CMD_COUNT - 1);
	const char *name = cl_cellmap_cmd_name(cmd->code);
	bool moves = cmd->code == CL_CMD_MOVE_LINEAR || cmd->code == CL_CMD_MOVE_TO || cmd->code == CL_CMD_SWEEP ||
		     cmd->code == CL_CMD_HOME;
	if (moves && !(isfinite(cmd->speed_mm_s) && cmd->speed_mm_s > 0 && cmd->speed_mm_s < 1e5))
		return cl_errorf(-CL_EINVAL, "%s: speed_mm_s %g must be in (0, 1e5)", name, cmd->speed_mm_s);
	bool uses_a = cmd->code == CL_CMD_MOVE_LINEAR || cmd->code == CL_CMD_MOVE_TO || cmd->code == CL_CMD_SWEEP;
	if (uses_a && !finite_tf(&cmd->a))
		return cl_errorf(-CL_EINVAL, "%s: target pose a is not finite", name);
	if (cmd->code == CL_CMD_SWEEP && !finite_tf(&cmd->b))
		return cl_errorf(-CL_EINVAL, "%s: sweep end pose b is not finite", name);
	return 0;
}

static void encode_block(uint16_t blk[CL_HR_CMD_NREGS], const struct cl_cell_cmd *cmd, uint16_t seq)
{
	memset(blk, 0, sizeof(uint16_t) * CL_HR_CMD_NREGS);
	blk[CL_HR_CMD_CODE] = (uint16_t)cmd->code;
	bool moves = cmd->code != CL_CMD_ABORT && cmd->code != CL_CMD_RESET;
	cl_cellmap_put_f32(blk + CL_HR_CMD_SPEED, moves ? (float)cmd->speed_mm_s : 0.0f);
	cl_tf id = cl_tf_identity();
	bool uses_a = cmd->code == CL_CMD_MOVE_LINEAR || cmd->code == CL_CMD_MOVE_TO || cmd->code == CL_CMD_SWEEP;
	cl_cellmap_put_pose(blk + CL_HR_CMD_POSE_A, uses_a ? &cmd->a : &id);
	cl_cellmap_put_pose(blk + CL_HR_CMD_POSE_B, cmd->code == CL_CMD_SWEEP ? &cmd->b : &id);
	blk[CL_HR_CMD_SEQ] = seq;
}

static int verdict(struct mb_io *m, const struct cl_cell_status *st, int code, uint16_t seq)
{
	if (st->result == CL_RESULT_ACCEPTED)
		return 0;
	return cl_errorf(-CL_EREFUSED, "modbus %s:%s: robot rejected %s seq %u: %s (state %s, fault %s)", m->host,
			 m->port, cl_cellmap_cmd_name(code), seq, cl_cellmap_result_name(st->result),
			 cl_cellmap_state_name(st->state), cl_cellmap_fault_name(st->fault));
}

static int mb_send(cl_cell_io *io, const struct cl_cell_cmd *cmd, uint16_t *seq_out)
{
	struct mb_io *m = mb(io);
	*seq_out = 0;
	int rc = check_cmd(cmd);
	if (rc < 0)
		return rc;
	struct cl_cell_status st;
	bool fresh;
	rc = ensure_link(m, &st, &fresh);
	if (rc < 0)
		return rc;
	if (!fresh && (rc = read_status(m, &st)) < 0)
		return rc;
	settle_pending(m, &st);
	if (m->pending)
		/* an exception reply cut the last send short and its deadline has not passed: one at a time */
		return cl_errorf(-CL_ESTATE, "modbus %s:%s: seq %u is not yet acknowledged (robot ack_seq %u); %lld ms left",
				 m->host, m->port, m->pending_seq, st.ack_seq,
				 (long long)((m->pending_deadline_ns - now_ns()) / 1000000));
	io->stats.sends++;
	uint16_t seq = next_seq(m, st.ack_seq);
	*seq_out = seq;
	m->last_seq = seq;
	encode_block(m->pending_block, cmd, seq);
	m->pending = true;
	m->pending_seq = seq;
	m->pending_deadline_ns = now_ns() + (int64_t)m->ack_timeout_ms * 1000000;

	rc = write_block(m);
	if (rc == 0)
		rc = await_ack(m, &st);
	if (rc < 0 && m->pending && m->fd < 0) {
		/* the link dropped with the command in flight: reconnect once now; connect_now resumes the same seq
		 * (or finds it taken) */
		char first[256];
		snprintf(first, sizeof first, "%s", cl_err_msg());
		m->next_attempt_ns = 0;
		rc = connect_now(m, &st);
		if (rc < 0)
			return cl_errorf(rc, "%s seq %u: %s; reconnect: %s", cl_cellmap_cmd_name(cmd->code), seq, first,
					 cl_err_msg());
		if (m->pending)
			return cl_errorf(-CL_EIO, "%s seq %u: %s; unresolved after reconnect",
					 cl_cellmap_cmd_name(cmd->code), seq, first);
		if (st.ack_seq != seq)
			return cl_errorf(-CL_ETIMEOUT, "%s seq %u: %s; not acknowledged after reconnect (ack_seq %u)",
					 cl_cellmap_cmd_name(cmd->code), seq, first, st.ack_seq);
	} else if (rc < 0) {
		return rc;
	}
	return verdict(m, &st, cmd->code, seq);
}

static int mb_set_output(cl_cell_io *io, enum cl_cell_output out, bool on)
{
	struct mb_io *m = mb(io);
	struct cl_cell_status st;
	bool fresh;
	int rc = ensure_link(m, &st, &fresh);
	if (rc < 0)
		return rc;
	if (modbus_write_bit(m->ctx, (int)out, on ? 1 : 0) < 0) {
		char what[64];
		snprintf(what, sizeof what, "set coil %d (FC05)", (int)out);
		return request_failed(m, errno, what);
	}
	return 0;
}

static int mb_fd(const cl_cell_io *io)
{
	return ((const struct mb_io *)io)->fd;
}

static void mb_close(cl_cell_io *io)
{
	struct mb_io *m = mb(io);
	if (m->fd >= 0) {
		int old = m->fd;
		modbus_close(m->ctx);
		m->fd = -1;
		cl_cell_io_fd_changed(io, old, -1);
	}
	modbus_free(m->ctx);
	free(m);
}

static int cfg_int(const cl_config *cfg, const char *section, const char *key, long long def, long long lo,
		   long long hi, int *out)
{
	char k[160];
	snprintf(k, sizeof k, "%s.%s", section, key);
	long long v;
	int rc = cl_config_int(cfg, k, def, lo, hi, &v);
	if (rc < 0)
		return rc;
	*out = (int)v;
	return 0;
}

static int mb_open(const cl_config *cfg, const char *section, cl_cell_io **out)
{
	static const char *const known[] = { "backend",        "host",          "port",
					     "unit_id",        "connect_timeout_ms", "response_timeout_ms",
					     "poll_hz",        "heartbeat_ms",  "watchdog_ms",
					     "ack_timeout_ms", "reconnect_min_ms",   "reconnect_max_ms",
					     NULL };
	*out = NULL;
	int rc = cl_config_check_keys(cfg, section, known);
	if (rc < 0)
		return rc;
	struct mb_io *m = calloc(1, sizeof *m);
	if (!m)
		return cl_errorf(-ENOMEM, "modbus: out of memory");
	m->base.ops = &cl_cell_io_modbus_ops;
	m->fd = -1;

	char k[160];
	const char *host;
	int port;
	double poll_hz;
	snprintf(k, sizeof k, "%s.host", section);
	if ((rc = cl_config_string(cfg, k, "127.0.0.1", &host)) < 0)
		goto err_free;
	if (!host[0] || strlen(host) >= sizeof m->host) {
		rc = cl_errorf(-CL_ERANGE, "%s: %s: host must be 1..%zu characters", cl_config_name(cfg), k,
			       sizeof m->host - 1);
		goto err_free;
	}
	snprintf(m->host, sizeof m->host, "%s", host);
	snprintf(k, sizeof k, "%s.poll_hz", section);
	if ((rc = cl_config_double(cfg, k, 250.0, 0.1, 2000.0, &poll_hz)) < 0 ||
	    (rc = cfg_int(cfg, section, "port", CL_CELLMAP_PORT, 1, 65535, &port)) < 0 ||
	    (rc = cfg_int(cfg, section, "unit_id", CL_CELLMAP_UNIT_ID, 0, 255, &m->unit_id)) < 0 ||
	    (rc = cfg_int(cfg, section, "connect_timeout_ms", 1000, 1, 60000, &m->connect_timeout_ms)) < 0 ||
	    (rc = cfg_int(cfg, section, "response_timeout_ms", 100, 1, 60000, &m->response_timeout_ms)) < 0 ||
	    (rc = cfg_int(cfg, section, "heartbeat_ms", 100, 10, 60000, &m->heartbeat_ms)) < 0 ||
	    (rc = cfg_int(cfg, section, "watchdog_ms", 1000, 0, 65535, &m->watchdog_ms)) < 0 ||
	    (rc = cfg_int(cfg, section, "ack_timeout_ms", 500, 1, 60000, &m->ack_timeout_ms)) < 0 ||
	    (rc = cfg_int(cfg, section, "reconnect_min_ms", 100, 1, 60000, &m->reconnect_min_ms)) < 0 ||
	    (rc = cfg_int(cfg, section, "reconnect_max_ms", 5000, 1, 600000, &m->reconnect_max_ms)) < 0)
		goto err_free;
	if (m->watchdog_ms && m->watchdog_ms <= 2 * m->heartbeat_ms) {
		rc = cl_errorf(-CL_ERANGE, "%s: %s.watchdog_ms %d must exceed 2 x heartbeat_ms (%d) or be 0",
			       cl_config_name(cfg), section, m->watchdog_ms, m->heartbeat_ms);
		goto err_free;
	}
	if (m->reconnect_max_ms < m->reconnect_min_ms) {
		rc = cl_errorf(-CL_ERANGE, "%s: %s.reconnect_max_ms %d is below reconnect_min_ms %d",
			       cl_config_name(cfg), section, m->reconnect_max_ms, m->reconnect_min_ms);
		goto err_free;
	}
	snprintf(m->port, sizeof m->port, "%d", port);
	m->base.poll_period_ms = 1000.0 / poll_hz;
	m->backoff_ms = m->reconnect_min_ms;

	m->ctx = modbus_new_tcp_pi(m->host, m->port);
	if (!m->ctx) {
		rc = cl_errorf(-CL_EINVAL, "%s: %s: modbus_new_tcp_pi(%s, %s): %s", cl_config_name(cfg), section,
			       m->host, m->port, modbus_strerror(errno));
		goto err_free;
	}
	if (modbus_set_slave(m->ctx, m->unit_id) < 0) {
		rc = cl_errorf(-CL_EINVAL, "%s: %s.unit_id %d: %s", cl_config_name(cfg), section, m->unit_id,
			       modbus_strerror(errno));
		goto err_ctx;
	}
	modbus_set_error_recovery(m->ctx, MODBUS_ERROR_RECOVERY_NONE); /* reconnects are ours, bounded */
	snprintf(m->down_reason, sizeof m->down_reason, "not connected yet");

	struct cl_cell_status st;
	if (connect_now(m, &st) < 0)
		cl_warn("%s (will retry)", cl_err_msg());
	*out = &m->base;
	return 0;

err_ctx:
	modbus_free(m->ctx);
err_free:
	free(m);
	return rc;
}

const struct cl_cell_io_ops cl_cell_io_modbus_ops = {
	.name = "modbus",
	.open = mb_open,
	.close = mb_close,
	.poll = mb_poll,
	.send = mb_send,
	.set_output = mb_set_output,
	.fd = mb_fd,
};
