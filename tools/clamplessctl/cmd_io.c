/* clamplessctl modbus: talk to the cell's Modbus server directly (not through the daemon): status, a pose stream,
 * motions, outputs. For commissioning a cell and for looking at cellsim; never while the daemon drives the
 * same robot (two clients would share one sequence space: safe, but confusing). */
#include "commands.h"

#include "clampless/cell_io.h"
#include "clampless/error.h"
#include "clampless/log.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static void usage(FILE *f)
{
	fprintf(f,
		"usage: clamplessctl modbus [--config FILE] [--section NAME] [--port P] [--timeout MS] COMMAND\n"
		"  status                          one poll: state, sequence numbers, inputs, outputs, flange pose\n"
		"  watch [N]                       N polls (default 100) at the configured poll_hz, one line each\n"
		"  linear|to X Y Z QW QX QY QZ [SPEED]   MOVE_LINEAR / MOVE_TO the flange pose T_W_T (mm), wait\n"
		"  sweep X Y Z QW QX QY QZ X Y Z QW QX QY QZ SPEED   SWEEP from A to B at SPEED mm/s, wait\n"
		"  home [SPEED] | abort | reset    the other commands, wait for them\n"
		"  out vacuum|conveyor|laser|release on|off\n"
		"Defaults: --config config/sim.conf --section modbus --timeout 30000 (ms, for motions).\n");
}

static void print_status(const struct cl_cell_status *st)
{
	cl_quat q = cl_tf_quat(&st->T_W_T);
	printf("state %s fault %s ack %u (%s) done %u  in:%s%s%s%s%s  out:0x%x  robot_ms %u rtt %.0f us\n",
	       cl_cellmap_state_name(st->state), cl_cellmap_fault_name(st->fault), st->ack_seq,
	       cl_cellmap_result_name(st->result), st->done_seq, st->vacuum_ok ? " vacuum_ok" : "",
	       st->pallet_in_pos ? " pallet" : "", st->robot_ready ? " ready" : "", st->fault_active ? " FAULT" : "",
	       st->estop ? " ESTOP" : "", st->outputs, st->robot_ms, st->rtt_ns / 1e3);
	printf("T_W_T xyz %.3f %.3f %.3f  q %.6f %.6f %.6f %.6f\n", st->T_W_T.t[0], st->T_W_T.t[1], st->T_W_T.t[2],
	       q.w, q.x, q.y, q.z);
}

static int parse_pose(char **v, cl_tf *out)
{
	double x[7];
	for (int i = 0; i < 7; i++) {
		char *end;
		x[i] = strtod(v[i], &end);
		if (*end || !isfinite(x[i])) {
			fprintf(stderr, "clamplessctl modbus: '%s' is not a number\n", v[i]);
			return -1;
		}
	}
	double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
	if (fabs(n - 1.0) > 1e-3) {
		fprintf(stderr, "clamplessctl modbus: quaternion norm %.6f is not 1\n", n);
		return -1;
	}
	cl_quat q = { x[3] / n, x[4] / n, x[5] / n, x[6] / n };
	*out = cl_tf_from_quat(q, x);
	return 0;
}

static int parse_speed(const char *s, double *out)
{
	char *end;
	*out = strtod(s, &end);
	if (*end || !(*out > 0)) {
		fprintf(stderr, "clamplessctl modbus: speed '%s' must be a number > 0 (mm/s)\n", s);
		return -1;
	}
	return 0;
}

static int run(cl_cell_io *io, int argc, char **argv, int timeout_ms)
{
	const char *c = argv[0];
	struct cl_cell_status st;
	if (!strcmp(c, "status")) {
		if (cl_cell_io_poll(io, &st) < 0)
			return -1;
		print_status(&st);
		return 0;
	}
	if (!strcmp(c, "watch")) {
		int n = argc > 1 ? atoi(argv[1]) : 100;
		double period = cl_cell_io_poll_period_ms(io);
		for (int i = 0; i < n; i++) {
			if (cl_cell_io_poll(io, &st) == 0) {
				cl_quat q = cl_tf_quat(&st.T_W_T);
				printf("%.6f %u %s %.3f %.3f %.3f %.6f %.6f %.6f %.6f\n", st.host_ns / 1e9, st.robot_ms,
				       cl_cellmap_state_name(st.state), st.T_W_T.t[0], st.T_W_T.t[1], st.T_W_T.t[2], q.w,
				       q.x, q.y, q.z);
			} else {
				printf("# %s\n", cl_err_msg());
			}
			struct timespec ts = { 0, (long)(period * 1e6) };
			nanosleep(&ts, NULL);
		}
		return 0;
	}
	struct cl_cell_cmd cmd = { .speed_mm_s = 100.0 };
	cmd.a = cmd.b = cl_tf_identity();
	if (!strcmp(c, "linear") || !strcmp(c, "to")) {
		if (argc < 8 || parse_pose(argv + 1, &cmd.a) < 0 || (argc > 8 && parse_speed(argv[8], &cmd.speed_mm_s) < 0))
			return -2;
		cmd.code = !strcmp(c, "linear") ? CL_CMD_MOVE_LINEAR : CL_CMD_MOVE_TO;
	} else if (!strcmp(c, "sweep")) {
		if (argc < 16 || parse_pose(argv + 1, &cmd.a) < 0 || parse_pose(argv + 8, &cmd.b) < 0 ||
		    parse_speed(argv[15], &cmd.speed_mm_s) < 0)
			return -2;
		cmd.code = CL_CMD_SWEEP;
	} else if (!strcmp(c, "home")) {
		if (argc > 1 && parse_speed(argv[1], &cmd.speed_mm_s) < 0)
			return -2;
		cmd.code = CL_CMD_HOME;
	} else if (!strcmp(c, "abort")) {
		cmd.code = CL_CMD_ABORT;
	} else if (!strcmp(c, "reset")) {
		cmd.code = CL_CMD_RESET;
	} else if (!strcmp(c, "out")) {
		static const char *const names[CL_OUT_COUNT] = { "vacuum", "conveyor", "laser", "release" };
		if (argc < 3 || (strcmp(argv[2], "on") && strcmp(argv[2], "off")))
			return -2;
		for (int i = 0; i < CL_OUT_COUNT; i++)
			if (!strcmp(argv[1], names[i]))
				return cl_cell_io_set_output(io, (enum cl_cell_output)i, !strcmp(argv[2], "on"));
		fprintf(stderr, "clamplessctl modbus: unknown output '%s' (vacuum, conveyor, laser, release)\n", argv[1]);
		return -2;
	} else {
		fprintf(stderr, "clamplessctl modbus: unknown command '%s'\n", c);
		return -2;
	}
	int rc = cl_cell_io_move_wait(io, &cmd, timeout_ms, &st);
	print_status(&st);
	return rc;
}

int cmd_io(int argc, char **argv)
{
	const char *config = "config/sim.conf", *section = "modbus";
	int port = 0, timeout_ms = 30000, i = 1;
	for (; i < argc && argv[i][0] == '-'; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return 0;
		}
		if (i + 1 >= argc) {
			usage(stderr);
			return 2;
		}
		if (!strcmp(argv[i], "--config"))
			config = argv[++i];
		else if (!strcmp(argv[i], "--section"))
			section = argv[++i];
		else if (!strcmp(argv[i], "--port"))
			port = atoi(argv[++i]);
		else if (!strcmp(argv[i], "--timeout"))
			timeout_ms = atoi(argv[++i]);
		else {
			usage(stderr);
			return 2;
		}
	}
	if (i >= argc) {
		usage(stderr);
		return 2;
	}
	cl_config *cfg;
	if (cl_config_load(config, &cfg) < 0) {
		fprintf(stderr, "clamplessctl modbus: %s\n", cl_err_msg());
		return 1;
	}
	if (port > 0) {
		/* --port (cellsim on a free port): that host and port, every other key at its default */
		char text[512];
		const char *host = "127.0.0.1";
		char key[128];
		snprintf(key, sizeof key, "%s.host", section);
		cl_config_string(cfg, key, host, &host);
		snprintf(text, sizeof text, "%s = { host = \"%s\"; port = %d; };", section, host, port);
		cl_config_destroy(cfg);
		if (cl_config_parse(text, "--port", &cfg) < 0) {
			fprintf(stderr, "clamplessctl modbus: %s\n", cl_err_msg());
			return 1;
		}
	}
	cl_cell_io *io;
	if (cl_cell_io_open_config(cfg, section, &io) < 0) {
		fprintf(stderr, "clamplessctl modbus: %s\n", cl_err_msg());
		cl_config_destroy(cfg);
		return 1;
	}
	int rc = run(io, argc - i, argv + i, timeout_ms);
	if (rc == -2)
		usage(stderr);
	else if (rc < 0)
		fprintf(stderr, "clamplessctl modbus: %s\n", cl_err_msg());
	cl_cell_io_close(io);
	cl_config_destroy(cfg);
	return rc == 0 ? 0 : rc == -2 ? 2 : 1;
}
