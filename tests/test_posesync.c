/* Pose synchronisation: interpolation at and between samples, slerp across the 180-degree wrap, refusals
 * outside the span and across gaps, a writer and a reader thread at once, and the camera clock alignment. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/posesync.h"

#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))
#define MS 1000000ll

#include "support/alloc_count.h" /* n_alloc counts the library's allocations */

static const double Z[3] = { 0, 0, 1 };

static cl_tf pose(double yaw_deg, double x, double y, double z)
{
	double t[3] = { x, y, z };
	return cl_tf_from_axis_angle(Z, yaw_deg * M_PI / 180, t);
}

static cl_posesync *make(uint32_t cap, int64_t gap)
{
	int before = n_alloc;
	cl_posesync_params p;
	cl_posesync_params_default(&p);
	p.capacity = cap;
	p.max_gap_ns = gap;
	cl_posesync *ps;
	assert_int_equal(cl_posesync_create(&p, &ps), 0);
	assert_true(n_alloc > before); /* the counter sees the library's allocations */
	return ps;
}

static void at_and_between_samples(void **state)
{
	(void)state;
	cl_posesync *ps = make(64, 20 * MS);
	/* 10 ms apart: flange moving +100 mm/s in x, turning 10 deg per sample about z (around a tilted base) */
	double axis[3] = { 0.3, -0.2, 0.9 };
	for (int i = 0; i < 10; i++) {
		double t[3] = { 100 + i, 50, 300 };
		cl_tf T = cl_tf_from_axis_angle(axis, (5 + 10 * i) * M_PI / 180, t);
		assert_int_equal(cl_posesync_push(ps, 1000 * MS + i * 10 * MS, &T), 0);
	}
	cl_tf got;
	int a0 = n_alloc;
	/* at a sample: that sample */
	for (int i = 0; i < 10; i++) {
		double t[3] = { 100 + i, 50, 300 };
		cl_tf want = cl_tf_from_axis_angle(axis, (5 + 10 * i) * M_PI / 180, t);
		assert_int_equal(cl_posesync_at(ps, 1000 * MS + i * 10 * MS, &got), 0);
		assert_near(cl_tf_angle_between(&got, &want), 0, 1e-9);
		assert_near(cl_tf_dist_between(&got, &want), 0, 1e-9);
	}
	/* between: linear in translation, constant-rate rotation about the fixed axis (slerp is exact there) */
	for (int k = 0; k < 90; k++) {
		double f = k / 10.0; /* sample index, fractional */
		int64_t t = 1000 * MS + (int64_t)llround(f * 10 * MS);
		double tt[3] = { 100 + f, 50, 300 };
		cl_tf want = cl_tf_from_axis_angle(axis, (5 + 10 * f) * M_PI / 180, tt);
		assert_int_equal(cl_posesync_at(ps, t, &got), 0);
		assert_near(cl_tf_angle_between(&got, &want), 0, 1e-9);
		assert_near(cl_tf_dist_between(&got, &want), 0, 1e-9);
	}
	assert_int_equal(n_alloc, a0); /* lookups allocate nothing */
	cl_posesync_stats st;
	cl_posesync_get_stats(ps, &st);
	assert_int_equal(st.samples, 10);
	assert_int_equal(st.frames_ok, 100);
	assert_int_equal(st.t_first_ns, 1000 * MS);
	assert_int_equal(st.t_last_ns, 1090 * MS);
	cl_posesync_destroy(ps);
	cl_posesync_destroy(NULL);
}

static void slerp_across_the_wrap(void **state)
{
	(void)state;
	cl_posesync *ps = make(16, 100 * MS);
	/* +170 deg then -170 deg about z: the short way passes through 180, not through 0 */
	cl_tf a = pose(170, 0, 0, 0), b = pose(-170, 10, 0, 0);
	assert_int_equal(cl_posesync_push(ps, 0, &a), 0);
	assert_int_equal(cl_posesync_push(ps, 100 * MS, &b), 0);
	cl_tf got, want = pose(180, 5, 0, 0);
	assert_int_equal(cl_posesync_at(ps, 50 * MS, &got), 0);
	assert_near(cl_tf_angle_between(&got, &want), 0, 1e-9);
	assert_near(cl_tf_dist_between(&got, &want), 0, 1e-9);
	want = pose(175, 2.5, 0, 0);
	assert_int_equal(cl_posesync_at(ps, 25 * MS, &got), 0);
	assert_near(cl_tf_angle_between(&got, &want), 0, 1e-9);
	/* and a pair whose quaternions have opposite signs for nearby rotations (w ~ 0 at 180 deg) */
	cl_tf c = pose(179, 0, 0, 0), d = pose(181, 0, 0, 0);
	cl_posesync_reset(ps);
	assert_int_equal(cl_posesync_push(ps, 0, &c), 0);
	assert_int_equal(cl_posesync_push(ps, 10 * MS, &d), 0);
	assert_int_equal(cl_posesync_at(ps, 5 * MS, &got), 0);
	want = pose(180, 0, 0, 0);
	assert_near(cl_tf_angle_between(&got, &want), 0, 1e-9);
	cl_posesync_destroy(ps);
}

static void refusals_are_counted(void **state)
{
	(void)state;
	cl_posesync *ps = make(8, 5 * MS);
	cl_tf got, T = pose(0, 0, 0, 0);
	/* no samples yet */
	assert_int_equal(cl_posesync_at(ps, 0, &got), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "no pose samples"));
	for (int i = 0; i < 5; i++)
		assert_int_equal(cl_posesync_push(ps, (int64_t)i * 4 * MS, &T), 0);
	/* a 20 ms hole, then more samples */
	assert_int_equal(cl_posesync_push(ps, 36 * MS, &T), 0);
	assert_int_equal(cl_posesync_at(ps, -1, &got), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "before"));
	assert_int_equal(cl_posesync_at(ps, 36 * MS + 1, &got), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "after"));
	/* in the hole: 10 ms from both sides, over the 5 ms limit */
	assert_int_equal(cl_posesync_at(ps, 26 * MS, &got), -CL_EREFUSED);
	assert_non_null(strstr(cl_err_msg(), "nearest pose sample"));
	/* near its edges: within 5 ms of a sample, interpolated */
	assert_int_equal(cl_posesync_at(ps, 20 * MS, &got), 0);
	assert_int_equal(cl_posesync_at(ps, 32 * MS, &got), 0);
	/* out of order and not-a-pose samples */
	assert_int_equal(cl_posesync_push(ps, 36 * MS, &T), -CL_EINVAL);
	assert_int_equal(cl_posesync_push(ps, 30 * MS, &T), -CL_EINVAL);
	cl_tf bad = T;
	bad.t[1] = NAN;
	assert_int_equal(cl_posesync_push(ps, 40 * MS, &bad), -CL_EINVAL);
	cl_posesync_stats st;
	cl_posesync_get_stats(ps, &st);
	assert_int_equal(st.frames_before, 2);
	assert_int_equal(st.frames_after, 1);
	assert_int_equal(st.frames_gap, 1);
	assert_int_equal(st.frames_ok, 2);
	assert_int_equal(st.samples_refused, 3);
	/* capacity 8 keeps the newest 7: the oldest fall out of the span */
	for (int i = 0; i < 10; i++)
		assert_int_equal(cl_posesync_push(ps, 40 * MS + (int64_t)i * MS, &T), 0);
	cl_posesync_get_stats(ps, &st);
	assert_int_equal(st.samples, 7);
	assert_int_equal(st.t_first_ns, 43 * MS);
	assert_int_equal(st.t_last_ns, 49 * MS);
	assert_int_equal(cl_posesync_at(ps, 42 * MS, &got), -CL_ERANGE);
	assert_int_equal(cl_posesync_at(ps, 43 * MS, &got), 0);
	/* reset forgets all; time may start over */
	cl_posesync_reset(ps);
	assert_int_equal(cl_posesync_at(ps, 45 * MS, &got), -CL_ERANGE);
	assert_int_equal(cl_posesync_push(ps, 1 * MS, &T), 0);
	assert_int_equal(cl_posesync_at(ps, 1 * MS, &got), 0);
	cl_posesync_destroy(ps);
	/* bad parameters */
	cl_posesync_params p;
	cl_posesync_params_default(&p);
	p.capacity = 1;
	assert_int_equal(cl_posesync_create(&p, &ps), -CL_ERANGE);
	assert_null(ps);
}

/* A writer thread streams a known trajectory at 1 kHz-like spacing into a short history while a reader asks
 * for poses inside the moving span: every answer must be exact, refusals only at the span's edges. */
#define N_SAMPLES 200000
struct conc {
	cl_posesync *ps;
	_Atomic int64_t t_last;
	_Atomic int done;
};

static cl_tf traj(int64_t t)
{
	double s = (double)t * 1e-9; /* seconds */
	double tr[3] = { 100 * s, -20 * s, 300 };
	return cl_tf_from_axis_angle(Z, fmod(0.5 * s, 2 * M_PI), tr);
}

static void *writer(void *arg)
{
	struct conc *c = arg;
	for (int64_t i = 0; i < N_SAMPLES; i++) {
		int64_t t = i * MS;
		cl_tf T = traj(t);
		if (cl_posesync_push(c->ps, t, &T) != 0)
			abort();
		atomic_store(&c->t_last, t);
		if (i % 256 == 0)
			sched_yield();
	}
	atomic_store(&c->done, 1);
	return NULL;
}

static void writer_and_reader_threads(void **state)
{
	(void)state;
	struct conc c = { .ps = make(64, 2 * MS) };
	atomic_init(&c.t_last, -1);
	pthread_t th;
	assert_int_equal(pthread_create(&th, NULL, writer, &c), 0);
	uint64_t ok = 0, edge = 0, wrong = 0, n = 0;
	unsigned seed = 1;
	while (!atomic_load(&c.done)) {
		int64_t last = atomic_load(&c.t_last);
		if (last < 0)
			continue;
		/* somewhere in the last 40 ms: inside the 63-sample span unless the writer races ahead */
		int64_t t = last - (int64_t)(rand_r(&seed) % 40000) * 1000;
		if (t < 0)
			continue;
		cl_tf got;
		int rc = cl_posesync_at(c.ps, t, &got);
		n++;
		if (rc == 0) {
			cl_tf want = traj(t);
			if (cl_tf_angle_between(&got, &want) > 1e-9 || cl_tf_dist_between(&got, &want) > 1e-6)
				wrong++;
			ok++;
		} else if (rc == -CL_ERANGE || rc == -EAGAIN) {
			edge++;
		} else {
			wrong++;
		}
	}
	pthread_join(th, NULL);
	assert_int_equal(wrong, 0);
	assert_true(ok > n / 2);
	(void)edge;
	cl_posesync_destroy(c.ps);
}

/* Camera clock 80 ppm fast with an offset of 3.7 s, frames every 10 ms, arrival delay 0.4 ms minimum plus an
 * exponential tail (mean 0.5 ms) plus rare 20 ms stalls. */
static void clock_alignment(void **state)
{
	(void)state;
	cl_clocksync *cs;
	const int64_t latency = 400000;
	assert_int_equal(cl_clocksync_create(256, latency, &cs), 0);
	int64_t dummy;
	assert_int_equal(cl_clocksync_to_host(cs, 0, &dummy), -CL_ESTATE);
	unsigned seed = 7;
	double drift = 80e-6, worst = 0, sum = 0, naive_sum = 0;
	int n_eval = 0;
	for (int i = 0; i < 3000; i++) {
		int64_t host_true = 5000000000ll + (int64_t)i * 10 * MS; /* exposure, host clock */
		int64_t cam = (int64_t)llround((double)(host_true - 1300000000ll) * (1 + drift));
		double u = (rand_r(&seed) + 1.0) / ((double)RAND_MAX + 2.0);
		int64_t delay = (int64_t)(-log(u) * 500000);
		if (rand_r(&seed) % 100 == 0)
			delay += 20 * MS;
		assert_int_equal(cl_clocksync_add(cs, cam, host_true + latency + delay), 0);
		if (i >= 300) {
			int64_t h;
			assert_int_equal(cl_clocksync_to_host(cs, cam, &h), 0);
			double e = fabs((double)(h - host_true));
			worst = fmax(worst, e);
			sum += e;
			naive_sum += (double)delay; /* the arrival time minus the latency, taken as it is */
			n_eval++;
		}
	}
	print_message("drift %.3f ppm, mean error %.1f us, worst %.1f us (arrival time alone: mean %.1f us)\n",
		      cl_clocksync_drift_ppm(cs), sum / n_eval / 1e3, worst / 1e3, naive_sum / n_eval / 1e3);
	/* The camera clock runs 80 ppm fast: host = cam / (1 + 80e-6), the fit sees about -80 ppm. Over a 2.56 s
	 * window the slope is good to ~10 ppm; the time itself to tens of microseconds (at the sweep's 100 mm/s,
	 * 100 us is 0.01 mm), against half a millisecond for the arrival time alone. */
	assert_near(cl_clocksync_drift_ppm(cs), -drift / (1 + drift) * 1e6, 15);
	assert_true(worst < 100000);
	assert_true(sum / n_eval < 30000);
	assert_true(sum < naive_sum / 10);
	assert_int_equal(cl_clocksync_count(cs), 256);
	/* a camera reset: time goes backwards, history starts over */
	assert_int_equal(cl_clocksync_add(cs, 1000, 6000000000ll), -CL_EINVAL);
	assert_int_equal(cl_clocksync_count(cs), 1);
	int64_t h;
	assert_int_equal(cl_clocksync_to_host(cs, 1000, &h), 0);
	assert_int_equal(h, 6000000000ll - latency);
	cl_clocksync_destroy(cs);
	cl_clocksync_destroy(NULL);
	assert_true(cl_clocksync_create(4, 0, &cs) < 0);
}

static void params_from_config(void **state)
{
	(void)state;
	cl_config *c;
	assert_int_equal(cl_config_parse("posesync = { capacity = 1000; max_gap_ms = 7.5; };\n", "cell.conf", &c), 0);
	cl_posesync_params p;
	cl_posesync_params_default(&p);
	assert_int_equal(cl_posesync_params_from_config(c, &p), 0);
	assert_int_equal(p.capacity, 1000);
	assert_int_equal(p.max_gap_ns, 7500000);
	cl_config_destroy(c);
	assert_int_equal(cl_config_parse("posesync = { capacity = 1; };\n", "cell.conf", &c), 0);
	assert_true(cl_posesync_params_from_config(c, &p) < 0);
	assert_non_null(strstr(cl_err_msg(), "posesync.capacity"));
	cl_config_destroy(c);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(at_and_between_samples),
		cmocka_unit_test(slerp_across_the_wrap),
		cmocka_unit_test(refusals_are_counted),
		cmocka_unit_test(writer_and_reader_threads),
		cmocka_unit_test(clock_alignment),
		cmocka_unit_test(params_from_config),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
