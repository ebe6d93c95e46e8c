#include "clampless/posesync.h"

#include "clampless/config.h"
#include "clampless/error.h"

#include <errno.h>
#include <math.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>

/* ---- pose history ---- */

enum { W_T, W_QW, W_QX, W_QY, W_QZ, W_X, W_Y, W_Z, N_WORDS };

/* One sample behind a sequence word: seq = k + 1 when it holds sample number k complete, 0 while written. */
struct slot {
	_Atomic uint64_t seq;
	_Atomic uint64_t w[N_WORDS];
};

struct sample {
	int64_t t;
	cl_quat q;
	double p[3];
};

struct cl_posesync {
	cl_posesync_params par;
	struct slot *slots;
	_Atomic uint64_t head; /* samples ever pushed; sample k lives in slot k % capacity */
	_Atomic uint64_t base; /* first sample number after the last reset */
	int64_t last_t;        /* writer only */
	int have_last;         /* writer only */
	_Atomic uint64_t samples_refused, frames_ok, frames_before, frames_after, frames_gap;
};

static uint64_t dbits(double d)
{
	uint64_t u;
	memcpy(&u, &d, sizeof u);
	return u;
}

static double bitsd(uint64_t u)
{
	double d;
	memcpy(&d, &u, sizeof d);
	return d;
}

void cl_posesync_params_default(cl_posesync_params *p)
{
	p->capacity = 4096;
	p->max_gap_ns = 20000000;
}

int cl_posesync_params_from_config(const cl_config *cfg, cl_posesync_params *p)
{
	long long cap;
	double gap_ms;
	int rc;
	static const char *const known[] = { "capacity", "max_gap_ms", NULL };
	if ((rc = cl_config_check_keys(cfg, "posesync", known)) < 0 ||
	    (rc = cl_config_int(cfg, "posesync.capacity", p->capacity, 2, 1 << 24, &cap)) < 0 ||
	    (rc = cl_config_double(cfg, "posesync.max_gap_ms", (double)p->max_gap_ns / 1e6, 0.001, 60000, &gap_ms)) < 0)
		return rc;
	p->capacity = (uint32_t)cap;
	p->max_gap_ns = (int64_t)llround(gap_ms * 1e6);
	return 0;
}

int cl_posesync_create(const cl_posesync_params *p, cl_posesync **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "posesync: NULL output");
	*out = NULL;
	cl_posesync_params par;
	cl_posesync_params_default(&par);
	if (p)
		par = *p;
	if (par.capacity < 2 || par.capacity > (1u << 24))
		return cl_errorf(-CL_ERANGE, "posesync: capacity %u is not in 2..16777216", par.capacity);
	if (par.max_gap_ns <= 0)
		return cl_errorf(-CL_ERANGE, "posesync: max_gap_ns must be > 0");
	cl_posesync *ps = calloc(1, sizeof *ps);
	if (!ps)
		return cl_errorf(-ENOMEM, "posesync: out of memory");
	ps->slots = calloc(par.capacity, sizeof *ps->slots);
	if (!ps->slots) {
		free(ps);
		return cl_errorf(-ENOMEM, "posesync: out of memory for %u samples", par.capacity);
	}
	ps->par = par;
	*out = ps;
	return 0;
}

void cl_posesync_destroy(cl_posesync *ps)
{
	if (!ps)
		return;
	free(ps->slots);
	free(ps);
}

static void count(_Atomic uint64_t *c)
{
	atomic_fetch_add_explicit(c, 1, memory_order_relaxed);
}

int cl_posesync_push(cl_posesync *ps, int64_t t_ns, const cl_tf *T_W_T)
{
	double m[16];
	cl_tf chk;
	cl_tf_to_m16(T_W_T, m);
	if (cl_tf_from_m16(m, "posesync: T_W_T sample", &chk) < 0) {
		count(&ps->samples_refused);
		return -CL_EINVAL;
	}
	if (ps->have_last && t_ns <= ps->last_t) {
		count(&ps->samples_refused);
		return cl_errorf(-CL_EINVAL, "posesync: sample at %lld ns is not after the last one at %lld ns",
				 (long long)t_ns, (long long)ps->last_t);
	}
	cl_quat q = cl_tf_quat(T_W_T);
	uint64_t k = atomic_load_explicit(&ps->head, memory_order_relaxed);
	struct slot *s = &ps->slots[k % ps->par.capacity];
	/* seqlock write: invalidate, then the data, then the new sequence (Boehm, "Can seqlocks get along with
	 * programming language memory models?", 2012) */
	atomic_store_explicit(&s->seq, 0, memory_order_relaxed);
	atomic_thread_fence(memory_order_release);
	uint64_t w[N_WORDS] = { (uint64_t)t_ns, dbits(q.w), dbits(q.x), dbits(q.y), dbits(q.z),
				dbits(T_W_T->t[0]), dbits(T_W_T->t[1]), dbits(T_W_T->t[2]) };
	for (int i = 0; i < N_WORDS; i++)
		atomic_store_explicit(&s->w[i], w[i], memory_order_relaxed);
	atomic_store_explicit(&s->seq, k + 1, memory_order_release);
	atomic_store_explicit(&ps->head, k + 1, memory_order_release);
	ps->last_t = t_ns;
	ps->have_last = 1;
	return 0;
}

void cl_posesync_reset(cl_posesync *ps)
{
	atomic_store_explicit(&ps->base, atomic_load_explicit(&ps->head, memory_order_relaxed),
			      memory_order_release);
	ps->have_last = 0;
}

/* Sample number k, if the slot still holds it. */
static int read_slot(const cl_posesync *ps, uint64_t k, struct sample *out)
{
	struct slot *s = &ps->slots[k % ps->par.capacity];
	uint64_t s1 = atomic_load_explicit(&s->seq, memory_order_acquire);
	if (s1 != k + 1)
		return -1;
	uint64_t w[N_WORDS];
	for (int i = 0; i < N_WORDS; i++)
		w[i] = atomic_load_explicit(&s->w[i], memory_order_relaxed);
	atomic_thread_fence(memory_order_acquire);
	if (atomic_load_explicit(&s->seq, memory_order_relaxed) != s1)
		return -1;
	out->t = (int64_t)w[W_T];
	out->q = (cl_quat){ bitsd(w[W_QW]), bitsd(w[W_QX]), bitsd(w[W_QY]), bitsd(w[W_QZ]) };
	out->p[0] = bitsd(w[W_X]);
	out->p[1] = bitsd(w[W_Y]);
	out->p[2] = bitsd(w[W_Z]);
	return 0;
}

/* The kept sample numbers [lo, hi). The oldest slot is the next to be overwritten, so it is left out. */
static void span(const cl_posesync *ps, uint64_t *lo, uint64_t *hi)
{
	cl_posesync *m = (cl_posesync *)ps;
	uint64_t h = atomic_load_explicit(&m->head, memory_order_acquire);
	uint64_t b = atomic_load_explicit(&m->base, memory_order_acquire);
	uint64_t cap = ps->par.capacity;
	uint64_t l = h >= cap - 1 ? h - (cap - 1) : 0;
	*lo = l > b ? l : b;
	*hi = h > *lo ? h : *lo;
}

static cl_tf to_tf(const struct sample *s)
{
	return cl_tf_from_quat(s->q, s->p);
}

enum { FOUND = 0, RETRY = 1 };

static int lookup(cl_posesync *ps, int64_t t, cl_tf *T)
{
	uint64_t lo, hi;
	span(ps, &lo, &hi);
	if (hi == lo) {
		count(&ps->frames_before);
		return cl_errorf(-CL_ERANGE, "posesync: no pose samples for the frame at %lld ns", (long long)t);
	}
	struct sample a, b;
	if (read_slot(ps, lo, &a) < 0 || read_slot(ps, hi - 1, &b) < 0)
		return RETRY;
	if (t < a.t) {
		count(&ps->frames_before);
		return cl_errorf(-CL_ERANGE, "posesync: frame at %lld ns is %.3f ms before the first pose sample",
				 (long long)t, (double)(a.t - t) / 1e6);
	}
	if (t > b.t) {
		count(&ps->frames_after);
		return cl_errorf(-CL_ERANGE, "posesync: frame at %lld ns is %.3f ms after the last pose sample",
				 (long long)t, (double)(t - b.t) / 1e6);
	}
	/* the last sample number i in [lo, hi) with t_i <= t */
	uint64_t i = lo, j = hi - 1;
	struct sample si = a, sj = b;
	if (t == b.t) {
		i = j;
		si = b;
	}
	while (j - i > 1) {
		uint64_t mid = i + (j - i) / 2;
		struct sample sm;
		if (read_slot(ps, mid, &sm) < 0)
			return RETRY;
		if (sm.t <= t) {
			i = mid;
			si = sm;
		} else {
			j = mid;
			sj = sm;
		}
	}
	if (i == j || t == si.t) {
		*T = to_tf(&si);
		count(&ps->frames_ok);
		return FOUND;
	}
	int64_t near = t - si.t < sj.t - t ? t - si.t : sj.t - t;
	if (near > ps->par.max_gap_ns) {
		count(&ps->frames_gap);
		return cl_errorf(-CL_EREFUSED,
				 "posesync: frame at %lld ns is %.3f ms from the nearest pose sample (limit %.3f ms)",
				 (long long)t, (double)near / 1e6, (double)ps->par.max_gap_ns / 1e6);
	}
	double s = (double)(t - si.t) / (double)(sj.t - si.t);
	double p[3];
	for (int k = 0; k < 3; k++)
		p[k] = si.p[k] + s * (sj.p[k] - si.p[k]);
	*T = cl_tf_from_quat(cl_quat_slerp(si.q, sj.q, s), p);
	count(&ps->frames_ok);
	return FOUND;
}

int cl_posesync_at(cl_posesync *ps, int64_t t_ns, cl_tf *T_W_T)
{
	for (int attempt = 0; attempt < 8; attempt++) {
		int rc = lookup(ps, t_ns, T_W_T);
		if (rc != RETRY)
			return rc;
	}
	return cl_errorf(-EAGAIN, "posesync: the pose history was overwritten while reading it 8 times (too short)");
}

void cl_posesync_get_stats(cl_posesync *ps, cl_posesync_stats *out)
{
	memset(out, 0, sizeof *out);
	uint64_t lo, hi;
	for (int attempt = 0; attempt < 8; attempt++) {
		span(ps, &lo, &hi);
		struct sample a, b;
		if (hi == lo)
			break;
		if (read_slot(ps, lo, &a) == 0 && read_slot(ps, hi - 1, &b) == 0) {
			out->t_first_ns = a.t;
			out->t_last_ns = b.t;
			break;
		}
	}
	out->samples = hi - lo;
	out->samples_refused = atomic_load_explicit(&ps->samples_refused, memory_order_relaxed);
	out->frames_ok = atomic_load_explicit(&ps->frames_ok, memory_order_relaxed);
	out->frames_before = atomic_load_explicit(&ps->frames_before, memory_order_relaxed);
	out->frames_after = atomic_load_explicit(&ps->frames_after, memory_order_relaxed);
	out->frames_gap = atomic_load_explicit(&ps->frames_gap, memory_order_relaxed);
}

/* ---- camera clock -> host clock ---- */

enum { RUNS = 8, MIN_FIT = 16 };

struct cl_clocksync {
	uint32_t window, n, next;
	int64_t latency;
	int64_t *cam, *host; /* ring of the last `window` pairs; n used, next = where the next one goes */
	int64_t c0;          /* camera time of the oldest pair kept: the fit's origin */
	double offset;       /* ns: h - c at c0 */
	double drift;        /* dimensionless */
	int have;
};

int cl_clocksync_create(uint32_t window, int64_t latency_ns, cl_clocksync **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "clocksync: NULL output");
	*out = NULL;
	if (window == 0)
		window = 512;
	if (window < MIN_FIT || window > 65536)
		return cl_errorf(-CL_ERANGE, "clocksync: window %u is not in %d..65536", window, MIN_FIT);
	if (latency_ns < 0)
		return cl_errorf(-CL_ERANGE, "clocksync: latency %lld ns is negative", (long long)latency_ns);
	cl_clocksync *cs = calloc(1, sizeof *cs);
	if (!cs)
		return cl_errorf(-ENOMEM, "clocksync: out of memory");
	cs->cam = calloc(window, sizeof *cs->cam);
	cs->host = calloc(window, sizeof *cs->host);
	if (!cs->cam || !cs->host) {
		cl_clocksync_destroy(cs);
		return cl_errorf(-ENOMEM, "clocksync: out of memory");
	}
	cs->window = window;
	cs->latency = latency_ns;
	*out = cs;
	return 0;
}

void cl_clocksync_destroy(cl_clocksync *cs)
{
	if (!cs)
		return;
	free(cs->cam);
	free(cs->host);
	free(cs);
}

static void refit(cl_clocksync *cs)
{
	uint32_t n = cs->n, first = (cs->next + cs->window - n) % cs->window;
	cs->c0 = cs->cam[first];
	if (n < MIN_FIT) {
		double best = INFINITY;
		for (uint32_t i = 0; i < n; i++) {
			uint32_t k = (first + i) % cs->window;
			double d = (double)(cs->host[k] - cs->cam[k]);
			if (d < best)
				best = d;
		}
		cs->offset = best;
		cs->drift = 0;
		return;
	}
	/* Lower envelope: per run, the least delayed pair; then a straight line through the 8 of them. A second
	 * pass picks the minima of the residual to the first line, so that the drift within a run does not pull
	 * the choice towards one end of it. */
	cs->drift = 0;
	cs->offset = 0;
	for (int pass = 0; pass < 2; pass++) {
		double xs[RUNS], ys[RUNS];
		for (int r = 0; r < RUNS; r++) {
			uint32_t a = (uint32_t)((uint64_t)n * r / RUNS), b = (uint32_t)((uint64_t)n * (r + 1) / RUNS);
			double best = INFINITY, bx = 0, by = 0;
			for (uint32_t i = a; i < b; i++) {
				uint32_t k = (first + i) % cs->window;
				double x = (double)(cs->cam[k] - cs->c0), y = (double)(cs->host[k] - cs->cam[k]);
				double res = y - (cs->offset + cs->drift * x);
				if (res < best) {
					best = res;
					bx = x;
					by = y;
				}
			}
			xs[r] = bx;
			ys[r] = by;
		}
		double mx = 0, my = 0;
		for (int r = 0; r < RUNS; r++) {
			mx += xs[r];
			my += ys[r];
		}
		mx /= RUNS;
		my /= RUNS;
		double sxx = 0, sxy = 0;
		for (int r = 0; r < RUNS; r++) {
			sxx += (xs[r] - mx) * (xs[r] - mx);
			sxy += (xs[r] - mx) * (ys[r] - my);
		}
		cs->drift = sxx > 0 ? sxy / sxx : 0;
		cs->offset = my - cs->drift * mx;
	}
}

int cl_clocksync_add(cl_clocksync *cs, int64_t cam_ns, int64_t host_ns)
{
	int rc = 0;
	if (cs->n && cam_ns < cs->cam[(cs->next + cs->window - 1) % cs->window]) {
		cs->n = 0;
		cs->next = 0;
		rc = cl_errorf(-CL_EINVAL, "clocksync: camera time went backwards to %lld ns: history cleared",
			       (long long)cam_ns);
	}
	cs->cam[cs->next] = cam_ns;
	cs->host[cs->next] = host_ns;
	cs->next = (cs->next + 1) % cs->window;
	if (cs->n < cs->window)
		cs->n++;
	refit(cs);
	cs->have = 1;
	return rc;
}

int cl_clocksync_to_host(const cl_clocksync *cs, int64_t cam_ns, int64_t *host_ns)
{
	if (!cs->have)
		return cl_errorf(-CL_ESTATE, "clocksync: no (camera, host) time pair yet");
	double dc = (double)(cam_ns - cs->c0);
	*host_ns = cam_ns + (int64_t)llround(cs->offset + cs->drift * dc) - cs->latency;
	return 0;
}

double cl_clocksync_drift_ppm(const cl_clocksync *cs)
{
	return cs->drift * 1e6;
}

uint32_t cl_clocksync_count(const cl_clocksync *cs)
{
	return cs->n;
}
