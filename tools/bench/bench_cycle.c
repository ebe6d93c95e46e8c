/* The assembly cycle on the simulated cell: latency from the sweep's end to the first robot target, and where a
 * cycle's time goes. Runs tools/run.sh (cellsim + clamplessd, 8 parts a pallet) and reads the daemon's journal.
 * The baseline in the same run: the same pallets with the whole cloud matched after the sweep
 * (daemon.match_during_sweep = false), and the sweep itself. */
#include "clampless/journal.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define MAX_CYCLES 64

struct acc {
	int n;
	double latency[MAX_CYCLES], sweep[MAX_CYCLES], extract[MAX_CYCLES], match[MAX_CYCLES], robot[MAX_CYCLES],
		total[MAX_CYCLES], settle[MAX_CYCLES], plan[MAX_CYCLES];
	int placed, skipped;
};

static int on_record(json_t *rec, void *user)
{
	struct acc *a = user;
	if (strcmp(json_string_value(json_object_get(rec, "type")), "cycle_end") || a->n >= MAX_CYCLES)
		return 0;
	double lat = json_number_value(json_object_get(rec, "latency_ms"));
	a->latency[a->n] = lat >= 0 ? lat : NAN;
	a->sweep[a->n] = json_number_value(json_object_get(rec, "sweep_ms"));
	a->extract[a->n] = json_number_value(json_object_get(rec, "extract_ms"));
	/* the latency's own match (a cycle that rescanned later ends with that scan's match_ms) */
	json_t *fm = json_object_get(rec, "first_match_ms");
	a->match[a->n] = json_number_value(fm && json_number_value(fm) >= 0 ? fm : json_object_get(rec, "match_ms"));
	a->robot[a->n] = json_number_value(json_object_get(rec, "robot_ms"));
	a->total[a->n] = json_number_value(json_object_get(rec, "total_ms"));
	a->settle[a->n] = json_number_value(json_object_get(rec, "settle_ms"));
	a->plan[a->n] = json_number_value(json_object_get(rec, "plan_ms"));
	a->placed += (int)json_integer_value(json_object_get(rec, "placed"));
	a->skipped += (int)json_integer_value(json_object_get(rec, "skipped"));
	a->n++;
	return 0;
}

static int cmp(const void *x, const void *y)
{
	double a = *(const double *)x, b = *(const double *)y;
	return (a > b) - (a < b);
}

static double median(double *v, int n)
{
	double w[MAX_CYCLES];
	int m = 0;
	for (int i = 0; i < n; i++)
		if (!isnan(v[i]))
			w[m++] = v[i];
	if (!m)
		return NAN;
	qsort(w, (size_t)m, sizeof w[0], cmp);
	return m % 2 ? w[m / 2] : 0.5 * (w[m / 2 - 1] + w[m / 2]);
}

/* One run of tools/run.sh; 0 and *a filled when the cell ran. */
static int run_cell(const char *build, const char *cycles, const char *daemon_opts, struct acc *a)
{
	char journal[] = "/tmp/clampless-bench-cycle-XXXXXX";
	int fd = mkstemp(journal);
	if (fd < 0)
		return -1;
	close(fd);
	char cmd[1024];
	snprintf(cmd, sizeof cmd,
		 "CYCLES=%s PARTS=8 SEED=5 CLAMPLESS_LOG=warn JOURNAL_OUT=%s DAEMON_OPTS='%s' tools/run.sh %s > %s.log 2>&1",
		 cycles, journal, daemon_opts, build, journal);
	printf("bench_cycle: %s cycles of 8 parts on the simulated cell, daemon options '%s' (tools/run.sh, log in %s.log)\n",
	       cycles, daemon_opts, journal);
	fflush(stdout);
	int rc = system(cmd);
	memset(a, 0, sizeof *a);
	if (rc != 0 || cl_journal_read(journal, on_record, a, NULL) < 0 || a->n == 0) {
		fprintf(stderr, "bench_cycle: the simulated cell did not run (exit %d); see %s.log\n", rc, journal);
		return -1;
	}
	unlink(journal);
	return 0;
}

int main(void)
{
	const char *build = getenv("CL_BUILD") ? getenv("CL_BUILD") : "build";
	const char *cycles = getenv("BENCH_CYCLES") ? getenv("BENCH_CYCLES") : "4";
	const char *extra = getenv("DAEMON_OPTS") ? getenv("DAEMON_OPTS") : "";
	char opts_during[512], opts_after[512];
	snprintf(opts_during, sizeof opts_during, "%s", extra);
	snprintf(opts_after, sizeof opts_after, "%s -o daemon.match_during_sweep=false", extra);
	struct acc a, b;
	if (run_cell(build, cycles, opts_during, &a) < 0 || run_cell(build, cycles, opts_after, &b) < 0)
		return 1;
	double lat = median(a.latency, a.n), sweep = median(a.sweep, a.n), lat_b = median(b.latency, b.n);
	printf("%-40s %12s %12s\n", "cycle phase (median)", "during, ms", "after, ms");
	const char *names[] = { "sweep", "extraction + triangulation", "sweep end -> match start (settle)",
				"matching (after the sweep)", "match end -> first target (plan)", "sweep end -> first target",
				"robot motions", "whole cycle" };
	double *va[] = { a.sweep, a.extract, a.settle, a.match, a.plan, a.latency, a.robot, a.total };
	double *vb[] = { b.sweep, b.extract, b.settle, b.match, b.plan, b.latency, b.robot, b.total };
	for (int i = 0; i < 8; i++)
		printf("%-40s %12.1f %12.1f\n", names[i], median(va[i], a.n), median(vb[i], b.n));
	printf("(during: clusters the laser has passed are matched while it sweeps; after: the whole cloud after it)\n");
	printf("bench: cycle.latency_sweep_end_to_target_ms %.1f ms\n", lat);
	printf("bench: cycle.latency_whole_cloud_after_sweep_ms %.1f ms\n", lat_b);
	printf("bench: cycle.latency_speedup_vs_after_sweep %.2f x\n", lat_b / lat);
	printf("bench: cycle.latency_over_sweep %.3f x\n", lat / sweep);
	printf("bench: cycle.settle_ms %.1f ms\n", median(a.settle, a.n));
	printf("bench: cycle.plan_ms %.1f ms\n", median(a.plan, a.n));
	printf("bench: cycle.sweep_ms %.1f ms\n", sweep);
	printf("bench: cycle.extract_ms %.1f ms\n", median(a.extract, a.n));
	printf("bench: cycle.match_ms %.1f ms\n", median(a.match, a.n));
	printf("bench: cycle.robot_ms %.1f ms\n", median(a.robot, a.n));
	printf("bench: cycle.total_ms %.1f ms\n", median(a.total, a.n));
	printf("bench: cycle.parts_placed %d parts\n", a.placed);
	printf("bench: cycle.steps_skipped %d steps\n", a.skipped);
	return 0;
}
