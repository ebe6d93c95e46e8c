/* Cell I/O: backend selection, dispatch and the blocking helpers (cell_io.h). */
#include "cell_io_impl.h"

#include "clampless/error.h"

#include <errno.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

static const struct cl_cell_io_ops *const backends[] = { &cl_cell_io_modbus_ops };
#define NBACKENDS (sizeof backends / sizeof backends[0])

int64_t cl_cell_io_now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

int cl_cell_io_open(const char *backend, const cl_config *cfg, const char *section, cl_cell_io **out)
{
	if (!backend || !cfg || !section || !out)
		return cl_errorf(-CL_EINVAL, "cell_io_open: NULL argument");
	*out = NULL;
	for (size_t i = 0; i < NBACKENDS; i++) {
		if (strcmp(backends[i]->name, backend))
			continue;
		if (!backends[i]->open)
			return cl_errorf(-CL_EUNSUPPORTED, "cell I/O backend '%s' cannot open", backend);
		return backends[i]->open(cfg, section, out);
	}
	char known[128] = "";
	for (size_t i = 0; i < NBACKENDS; i++)
		snprintf(known + strlen(known), sizeof known - strlen(known), "%s%s", i ? ", " : "",
			 backends[i]->name);
	return cl_errorf(-CL_ENOTFOUND, "%s: %s.backend: unknown cell I/O backend '%s' (known: %s)",
			 cl_config_name(cfg), section, backend, known);
}

int cl_cell_io_open_config(const cl_config *cfg, const char *section, cl_cell_io **out)
{
	if (!cfg || !section || !out)
		return cl_errorf(-CL_EINVAL, "cell_io_open_config: NULL argument");
	char key[128];
	snprintf(key, sizeof key, "%s.backend", section);
	const char *name;
	int rc = cl_config_string(cfg, key, "modbus", &name);
	if (rc < 0)
		return rc;
	return cl_cell_io_open(name, cfg, section, out);
}

void cl_cell_io_close(cl_cell_io *io)
{
	if (io && io->ops->close)
		io->ops->close(io);
}

const struct cl_cell_io_ops *cl_cell_io_backend(const cl_cell_io *io)
{
	return io ? io->ops : NULL;
}

#define DISPATCH(io, op, ...)                                                                                   \
	do {                                                                                                    \
		if (!(io))                                                                                      \
			return cl_errorf(-CL_EINVAL, "cell_io: NULL handle");                                   \
		if (!(io)->ops->op)                                                                             \
			return cl_errorf(-CL_EUNSUPPORTED, "cell I/O backend '%s' has no " #op, (io)->ops->name); \
		return (io)->ops->op(__VA_ARGS__);                                                              \
	} while (0)

int cl_cell_io_poll(cl_cell_io *io, struct cl_cell_status *st)
{
	if (!st)
		return cl_errorf(-CL_EINVAL, "cell_io_poll: NULL status");
	DISPATCH(io, poll, io, st);
}

int cl_cell_io_send(cl_cell_io *io, const struct cl_cell_cmd *cmd, uint16_t *seq)
{
	if (!cmd || !seq)
		return cl_errorf(-CL_EINVAL, "cell_io_send: NULL argument");
	DISPATCH(io, send, io, cmd, seq);
}

int cl_cell_io_set_output(cl_cell_io *io, enum cl_cell_output out, bool on)
{
	if ((int)out < 0 || out >= CL_OUT_COUNT)
		return cl_errorf(-CL_EINVAL, "cell_io_set_output: output %d out of range [0, %d)", (int)out,
				 CL_OUT_COUNT);
	DISPATCH(io, set_output, io, out, on);
}

int cl_cell_io_fd(const cl_cell_io *io)
{
	return (io && io->ops->fd) ? io->ops->fd(io) : -1;
}

void cl_cell_io_set_fd_callback(cl_cell_io *io, cl_cell_io_fd_fn fn, void *user)
{
	if (!io)
		return;
	io->fd_fn = fn;
	io->fd_user = user;
}

double cl_cell_io_poll_period_ms(const cl_cell_io *io)
{
	return io ? io->poll_period_ms : 0.0;
}

void cl_cell_io_stats(const cl_cell_io *io, struct cl_cell_io_stats *out)
{
	if (!out)
		return;
	if (!io) {
		memset(out, 0, sizeof *out);
		return;
	}
	*out = io->stats;
	out->link_up = cl_cell_io_fd(io) >= 0;
}

/* seq a is "after" b in 1..65535 wrapping arithmetic (half the space ahead counts as after). */
static bool seq_after(uint16_t a, uint16_t b)
{
	if (a == 0 || b == 0)
		return a != 0 && b == 0;
	unsigned d = (unsigned)((a - b + 65535u) % 65535u);
	return d != 0 && d < 32768u;
}

enum cl_cell_outcome cl_cell_io_cmd_outcome(const struct cl_cell_status *st, uint16_t seq)
{
	if (st->done_seq == seq)
		return CL_OUTCOME_DONE;
	if (st->ack_seq == seq)
		return (st->result != CL_RESULT_ACCEPTED || st->state == CL_STATE_FAULT) ? CL_OUTCOME_FAILED
											   : CL_OUTCOME_PENDING;
	/* a later command was taken (e.g. ABORT) while this one never finished */
	if (seq_after(st->ack_seq, seq) || seq_after(st->done_seq, seq))
		return CL_OUTCOME_FAILED;
	return CL_OUTCOME_PENDING; /* not taken yet */
}

static void sleep_ms(double ms)
{
	if (ms <= 0)
		return;
	struct timespec ts = { (time_t)(ms / 1000.0), (long)((ms - 1000.0 * (time_t)(ms / 1000.0)) * 1e6) };
	while (nanosleep(&ts, &ts) < 0 && errno == EINTR)
		;
}

static double period_ms(const cl_cell_io *io)
{
	double p = io->poll_period_ms;
	return p > 0 ? p : 4.0;
}

int cl_cell_io_move_wait(cl_cell_io *io, const struct cl_cell_cmd *cmd, int timeout_ms, struct cl_cell_status *st)
{
	struct cl_cell_status local;
	if (!st)
		st = &local;
	memset(st, 0, sizeof *st);
	if (!io || !cmd)
		return cl_errorf(-CL_EINVAL, "cell_io_move_wait: NULL argument");
	int64_t deadline = cl_cell_io_now_ns() + (int64_t)timeout_ms * 1000000;
	uint16_t seq = 0;
	int rc = cl_cell_io_send(io, cmd, &seq);
	if (rc < 0)
		return rc;
	char last_err[256] = "";
	for (;;) {
		rc = cl_cell_io_poll(io, st);
		if (rc == 0) {
			enum cl_cell_outcome o = cl_cell_io_cmd_outcome(st, seq);
			if (o == CL_OUTCOME_DONE)
				return 0;
			if (o == CL_OUTCOME_FAILED)
				return cl_errorf(-CL_EREFUSED,
						 "%s seq %u failed: state %s, fault %s, ack %u (%s), done %u",
						 cl_cellmap_cmd_name(cmd->code), seq, cl_cellmap_state_name(st->state),
						 cl_cellmap_fault_name(st->fault), st->ack_seq,
						 cl_cellmap_result_name(st->result), st->done_seq);
		} else {
			snprintf(last_err, sizeof last_err, "%s", cl_err_msg());
		}
		if (cl_cell_io_now_ns() >= deadline)
			return cl_errorf(-CL_ETIMEOUT, "%s seq %u not done within %d ms%s%s",
					 cl_cellmap_cmd_name(cmd->code), seq, timeout_ms, last_err[0] ? ": " : "",
					 last_err);
		sleep_ms(period_ms(io));
	}
}

int cl_cell_io_wait_inputs(cl_cell_io *io, uint16_t mask, uint16_t want, int timeout_ms, struct cl_cell_status *st)
{
	struct cl_cell_status local;
	if (!st)
		st = &local;
	memset(st, 0, sizeof *st);
	if (!io)
		return cl_errorf(-CL_EINVAL, "cell_io_wait_inputs: NULL handle");
	int64_t deadline = cl_cell_io_now_ns() + (int64_t)timeout_ms * 1000000;
	char last_err[256] = "";
	for (;;) {
		int rc = cl_cell_io_poll(io, st);
		if (rc == 0 && (st->inputs & mask) == (want & mask))
			return 0;
		if (rc < 0)
			snprintf(last_err, sizeof last_err, "%s", cl_err_msg());
		if (cl_cell_io_now_ns() >= deadline)
			return cl_errorf(-CL_ETIMEOUT, "inputs 0x%04x (mask 0x%04x) not reached within %d ms, last 0x%04x%s%s",
					 want & mask, mask, timeout_ms, st->inputs, last_err[0] ? ": " : "", last_err);
		sleep_ms(period_ms(io));
	}
}
