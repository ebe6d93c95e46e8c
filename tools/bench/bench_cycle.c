/* The assembly cycle on the simulated cell: latency from the sweep's end to the first robot target, and where a
 * cycle's time goes. Runs tools/run.sh (cellsim + clamplessd, 8 parts a pallet) and reads the daemon's journal.
 * The baseline in the same run is the sweep itself: the latency is printed as a fraction of it too. */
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
		total[MAX_CYCLES];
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
	a->match[a->n] = json_number_value(json_object_get(rec, "match_ms"));
	a->robot[a->n] = json_number_value(json_object_get(rec, "robot_ms"));
	a->total[a->n] = json_number_value(json_object_get(rec, "total_ms"));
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

int main(void)
{
	const char *build = getenv("CL_BUILD") ? getenv("CL_BUILD") : "build";
	const char *cycles = getenv("BENCH_CYCLES") ? getenv("BENCH_CYCLES") : "4";
	char journal[] = "/tmp/clampless-bench-cycle-XXXXXX";
	int fd = mkstemp(journal);
	if (fd < 0)
		return 1;
	close(fd);
	char cmd[1024];
	snprintf(cmd, sizeof cmd,
		 "CYCLES=%s PARTS=8 SEED=5 CLAMPLESS_LOG=warn JOURNAL_OUT=%s tools/run.sh %s > %s.log 2>&1", cycles,
		 journal, build, journal);
	printf("bench_cycle: %s cycles of 8 parts on the simulated cell (tools/run.sh, log in %s.log)\n", cycles, journal);
	fflush(stdout);
	int rc = system(cmd);
	struct acc a = { 0 };
	if (rc != 0 || cl_journal_read(journal, on_record, &a, NULL) < 0 || a.n == 0) {
		fprintf(stderr, "bench_cycle: the simulated cell did not run (exit %d); see %s.log\n", rc, journal);
		return 1;
	}
	double lat = median(a.latency, a.n), sweep = median(a.sweep, a.n);
	printf("%-28s %10s\n", "cycle phase (median)", "ms");
	printf("%-28s %10.1f\n%-28s %10.1f\n%-28s %10.1f\n%-28s %10.1f\n%-28s %10.1f\n%-28s %10.1f\n", "sweep", sweep,
	       "extraction + triangulation", median(a.extract, a.n), "matching", median(a.match, a.n), "robot motions",
	       median(a.robot, a.n), "sweep end -> first target", lat, "whole cycle", median(a.total, a.n));
	printf("bench: cycle.latency_sweep_end_to_target_ms %.1f ms\n", lat);
	printf("bench: cycle.latency_over_sweep %.3f x\n", lat / sweep);
	printf("bench: cycle.sweep_ms %.1f ms\n", sweep);
	printf("bench: cycle.extract_ms %.1f ms\n", median(a.extract, a.n));
	printf("bench: cycle.match_ms %.1f ms\n", median(a.match, a.n));
	printf("bench: cycle.robot_ms %.1f ms\n", median(a.robot, a.n));
	printf("bench: cycle.total_ms %.1f ms\n", median(a.total, a.n));
	printf("bench: cycle.parts_placed %d parts\n", a.placed);
	printf("bench: cycle.steps_skipped %d steps\n", a.skipped);
	unlink(journal);
	return 0;
}
