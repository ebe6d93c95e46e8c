/* Modbus TCP on loopback: round-trip latency of one register write + one status read, median and p99 (target:
 * median under 1 ms), and the highest status + pose polling rate that holds.
 *
 * Peer: the reference map server (tests/support/cellmap_server.c, compiled in here: benchmarks link only the
 * library) in a thread on 127.0.0.1. Baseline, measured in the same run: a raw TCP ping-pong of the same sizes
 * over loopback (TCP_NODELAY both sides), so the ratio says what libmodbus and the map cost over the kernel's
 * own round trip on this (shared, noisy) machine.
 *
 * "Holds" for a polling rate: for 1 s of polls on an absolute schedule every poll succeeds and at most 1 % of
 * the slots are missed (see rate_holds). */
#include "../../tests/support/cellmap_server.c"

#include "clampless/cell_io.h"
#include "clampless/config.h"
#include "clampless/log.h"

#include <arpa/inet.h>
#include <sched.h>
#include <stdio.h>

static int cmp_i64(const void *a, const void *b)
{
	int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
	return (x > y) - (x < y);
}

static double pct_us(int64_t *v, int n, double p)
{
	qsort(v, (size_t)n, sizeof v[0], cmp_i64);
	int i = (int)(p * (n - 1) + 0.5);
	return (double)v[i] / 1000.0;
}

/* --- baseline: raw TCP request/reply of Modbus sizes ----------------------------------------------------- */

static void *echo_thread(void *p)
{
	int lfd = *(int *)p;
	int c = accept(lfd, NULL, NULL);
	if (c < 0)
		return NULL;
	int one = 1;
	setsockopt(c, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
	uint8_t buf[256];
	for (;;) {
		ssize_t n = read(c, buf, 12);
		if (n <= 0)
			break;
		/* answer with a status-sized reply (9 + 2 * 26 bytes) */
		memset(buf, 0, 61);
		if (write(c, buf, 61) != 61)
			break;
	}
	close(c);
	return NULL;
}

static int baseline_tcp(int n, double *median_us, double *p99_us)
{
	int lfd = socket(AF_INET, SOCK_STREAM, 0);
	struct sockaddr_in a = { .sin_family = AF_INET, .sin_addr.s_addr = htonl(INADDR_LOOPBACK) };
	socklen_t al = sizeof a;
	if (lfd < 0 || bind(lfd, (struct sockaddr *)&a, sizeof a) < 0 || listen(lfd, 1) < 0 ||
	    getsockname(lfd, (struct sockaddr *)&a, &al) < 0)
		return -1;
	pthread_t th;
	pthread_create(&th, NULL, echo_thread, &lfd);
	int c = socket(AF_INET, SOCK_STREAM, 0);
	if (connect(c, (struct sockaddr *)&a, sizeof a) < 0)
		return -1;
	int one = 1;
	setsockopt(c, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
	int64_t *v = malloc(sizeof(int64_t) * (size_t)n);
	uint8_t buf[256] = { 0 };
	for (int i = 0; i < n; i++) {
		int64_t t0 = now_ns();
		if (write(c, buf, 12) != 12)
			return -1;
		size_t got = 0;
		while (got < 61) {
			ssize_t r = read(c, buf + got, 61 - got);
			if (r <= 0)
				return -1;
			got += (size_t)r;
		}
		v[i] = now_ns() - t0;
	}
	*median_us = pct_us(v, n, 0.5);
	*p99_us = pct_us(v, n, 0.99);
	free(v);
	close(c);
	pthread_join(th, NULL);
	close(lfd);
	return 0;
}

/* --- the Modbus round trip ------------------------------------------------------------------------------- */

static int modbus_rtt(int port, int n, double *median_us, double *p99_us, double *rw_median_us)
{
	char ps[8];
	snprintf(ps, sizeof ps, "%d", port);
	modbus_t *ctx = modbus_new_tcp_pi("127.0.0.1", ps);
	if (!ctx || modbus_connect(ctx) < 0)
		return -1;
	int64_t *v = malloc(sizeof(int64_t) * (size_t)n), *w = malloc(sizeof(int64_t) * (size_t)n);
	uint16_t r[CL_IR_COUNT];
	for (int i = 0; i < n; i++) {
		int64_t t0 = now_ns();
		if (modbus_write_register(ctx, CL_HR_HEARTBEAT, (uint16_t)i) < 0)
			return -1;
		int64_t t1 = now_ns();
		if (modbus_read_input_registers(ctx, 0, CL_IR_COUNT, r) != CL_IR_COUNT)
			return -1;
		int64_t t2 = now_ns();
		v[i] = t2 - t1; /* one read: the poll */
		w[i] = t2 - t0; /* write + read */
	}
	*median_us = pct_us(v, n, 0.5);
	*p99_us = pct_us(v, n, 0.99);
	*rw_median_us = pct_us(w, n, 0.5);
	double rw_p99 = pct_us(w, n, 0.99);
	printf("bench: modbus_write_read_p99 %.1f us\n", rw_p99);
	free(v);
	free(w);
	modbus_close(ctx);
	modbus_free(ctx);
	return 0;
}

/* Poll through the driver at hz on an absolute schedule for duration_ms. It holds when every poll succeeds
 * and at most 1 % of the slots are missed (a poll that starts a whole period late, or overruns into the next
 * slot, misses it; missed slots are not made up). [out] achieved rate, missed fraction, p99 start lateness. */
static int rate_holds(cl_cell_io *io, double hz, int duration_ms, double *achieved_hz, double *missed,
		      double *p99_late_us)
{
	int64_t period = (int64_t)(1e9 / hz), t0 = now_ns(), next = t0, end = t0 + (int64_t)duration_ms * 1000000;
	long slots = (long)((end - t0) / period) + 1, polls = 0, errors = 0, skipped = 0;
	int64_t *late = malloc(sizeof(int64_t) * (size_t)slots);
	while (next < end && polls < slots) {
		struct timespec ts = { (time_t)(next / 1000000000), (long)(next % 1000000000) };
		clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
		late[polls] = now_ns() - next;
		struct cl_cell_status st;
		if (cl_cell_io_poll(io, &st) < 0)
			errors++;
		polls++;
		next += period;
		int64_t now = now_ns();
		while (next + period <= now) {
			next += period;
			skipped++;
		}
	}
	double secs = (double)(now_ns() - t0) / 1e9;
	*achieved_hz = (double)polls / secs;
	*missed = (double)skipped / (double)(polls + skipped);
	*p99_late_us = pct_us(late, (int)polls, 0.99);
	free(late);
	return errors == 0 && *missed <= 0.01;
}

static double rate_ladder(cl_cell_io *io)
{
	static const double rates[] = { 250, 500, 1000, 2000, 4000, 8000, 16000 };
	double best = 0;
	for (size_t i = 0; i < sizeof rates / sizeof rates[0]; i++) {
		double got, missed, late;
		int ok = rate_holds(io, rates[i], 1000, &got, &missed, &late);
		printf("  poll at %5.0f Hz: achieved %7.1f Hz, %.2f %% slots missed, p99 start %6.1f us late: %s\n",
		       rates[i], got, 100.0 * missed, late, ok ? "holds" : "does not hold");
		if (!ok)
			break;
		best = rates[i];
	}
	return best;
}

int main(void)
{
	cl_log_set_level(CL_LOG_ERR);
	cellmap_server *srv;
	if (cellmap_server_start(NULL, &srv) < 0) {
		fprintf(stderr, "bench_modbus: cannot start the map server\n");
		return 1;
	}
	int port = cellmap_server_port(srv);
	const int n = 5000;

	double base_med, base_p99;
	if (baseline_tcp(n, &base_med, &base_p99) < 0) {
		fprintf(stderr, "bench_modbus: baseline failed\n");
		return 1;
	}
	double med, p99, rw_med;
	if (modbus_rtt(port, n, &med, &p99, &rw_med) < 0) {
		fprintf(stderr, "bench_modbus: modbus round trip failed: %s\n", modbus_strerror(errno));
		return 1;
	}
	printf("bench: tcp_loopback_rtt_median %.1f us\n", base_med);
	printf("bench: tcp_loopback_rtt_p99 %.1f us\n", base_p99);
	printf("bench: modbus_read_status_median %.1f us\n", med);
	printf("bench: modbus_read_status_p99 %.1f us\n", p99);
	printf("bench: modbus_write_read_median %.1f us\n", rw_med);
	printf("bench: modbus_read_vs_tcp_ratio %.2f x\n", med / base_med);
	printf("bench: modbus_write_read_median_under_1ms %d bool\n", rw_med < 1000.0);

	char text[256];
	snprintf(text, sizeof text,
		 "modbus = { host = \"127.0.0.1\"; port = %d; response_timeout_ms = 100; heartbeat_ms = 100;"
		 " watchdog_ms = 0; };",
		 port);
	cl_config *cfg;
	cl_cell_io *io;
	if (cl_config_parse(text, "bench", &cfg) < 0 || cl_cell_io_open("modbus", cfg, "modbus", &io) < 0) {
		fprintf(stderr, "bench_modbus: %s\n", cl_err_msg());
		return 1;
	}
	/* driver polls back to back: the ceiling */
	int64_t t0 = now_ns();
	int k;
	for (k = 0; now_ns() - t0 < 500000000LL; k++) {
		struct cl_cell_status st;
		if (cl_cell_io_poll(io, &st) < 0) {
			fprintf(stderr, "bench_modbus: poll: %s\n", cl_err_msg());
			return 1;
		}
	}
	printf("bench: cell_io_poll_back_to_back %.0f Hz\n", k / ((double)(now_ns() - t0) / 1e9));

	printf("bench: cell_io_poll_rate_that_holds %.0f Hz\n", rate_ladder(io));
	/* the same with the polling thread at real-time priority (as root), as a cell PC would run it */
	struct sched_param sp = { .sched_priority = 10 };
	if (pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0)
		printf("bench: cell_io_poll_rate_that_holds_fifo %.0f Hz\n", rate_ladder(io));
	else
		printf("  (SCHED_FIFO not allowed: no real-time figure)\n");
	cl_cell_io_close(io);
	cl_config_destroy(cfg);
	cellmap_server_stop(srv);
	return 0;
}
