/* The SPSC ring: order, no loss, no duplication across two threads; exact drop counts on overflow.
 * CL_RINGBUF_ITEMS sets the two-thread item count (default 20 million; `make tsan` runs fewer). */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/ringbuf.h"
#include "clampless/triangulate.h"

#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "support/alloc_count.h" /* n_alloc counts the library's allocations */

static uint64_t n_items(void)
{
	const char *e = getenv("CL_RINGBUF_ITEMS");
	return e && *e ? strtoull(e, NULL, 10) : 20000000ull;
}

static void single_thread_basics(void **state)
{
	(void)state;
	cl_ringbuf *rb;
	int before = n_alloc;
	assert_int_equal(cl_ringbuf_create(sizeof(uint64_t), 5, &rb), 0);
	assert_true(n_alloc > before); /* the counter sees the library's allocations */
	assert_int_equal(cl_ringbuf_capacity(rb), 5);
	assert_int_equal(cl_ringbuf_slot_size(rb), 8);
	uint64_t v;
	assert_int_equal(cl_ringbuf_pop(rb, &v, sizeof v), -CL_EEMPTY);
	assert_null(cl_ringbuf_peek(rb));
	for (uint64_t i = 0; i < 8; i++) {
		int rc = cl_ringbuf_push(rb, &i, sizeof i);
		assert_int_equal(rc, i < 5 ? 0 : -CL_EFULL);
	}
	assert_int_equal(cl_ringbuf_dropped(rb), 3);
	assert_int_equal(cl_ringbuf_pushed(rb), 5);
	assert_int_equal(cl_ringbuf_count(rb), 5);
	for (uint64_t i = 0; i < 5; i++) {
		assert_int_equal(cl_ringbuf_pop(rb, &v, sizeof v), 0);
		assert_int_equal(v, i);
	}
	assert_int_equal(cl_ringbuf_count(rb), 0);
	/* wrap around many times with a partly full ring; no allocation after create */
	int a0 = n_alloc;
	uint64_t next_in = 100, next_out = 100;
	for (int round = 0; round < 1000; round++) {
		for (int k = 0; k < 3; k++, next_in++)
			assert_int_equal(cl_ringbuf_push(rb, &next_in, sizeof next_in), 0);
		for (int k = 0; k < 3; k++, next_out++) {
			assert_int_equal(cl_ringbuf_pop(rb, &v, sizeof v), 0);
			assert_int_equal(v, next_out);
		}
	}
	assert_int_equal(n_alloc, a0);
	/* a claim that is not published is handed out again, and counts no drop */
	void *a = cl_ringbuf_claim(rb), *b = cl_ringbuf_claim(rb);
	assert_ptr_equal(a, b);
	assert_int_equal(cl_ringbuf_count(rb), 0);
	assert_int_equal(cl_ringbuf_dropped(rb), 3);
	/* slots are cache-line aligned */
	assert_int_equal((uintptr_t)a % 64, 0);
	/* bad arguments */
	char big[16] = { 0 };
	assert_int_equal(cl_ringbuf_push(rb, big, sizeof big), -CL_EINVAL);
	assert_int_equal(cl_ringbuf_pop(rb, big, sizeof big), -CL_EINVAL);
	cl_ringbuf_destroy(rb);
	cl_ringbuf_destroy(NULL);
	assert_true(cl_ringbuf_create(0, 4, &rb) < 0);
	assert_null(rb);
	assert_true(cl_ringbuf_create(8, 0, &rb) < 0);
	assert_true(cl_ringbuf_create((size_t)1 << 26, 1000, &rb) < 0);
	assert_non_null(strstr(cl_err_msg(), "1 GiB"));
}

struct run {
	cl_ringbuf *rb;
	uint64_t n;
	int wait_when_full;     /* 1: the producer waits for room (no drop may happen); 0: it drops */
	uint64_t accepted;      /* producer: items the ring took */
	uint64_t refused;       /* producer: items it refused */
	uint64_t accepted_hash; /* producer: sum of the accepted values times an odd constant */
	_Atomic int done;
};

static void *producer(void *arg)
{
	struct run *r = arg;
	uint32_t cap = cl_ringbuf_capacity(r->rb);
	for (uint64_t i = 0; i < r->n; i++) {
		if (r->wait_when_full)
			while (cl_ringbuf_count(r->rb) >= cap)
				sched_yield();
		if (cl_ringbuf_push(r->rb, &i, sizeof i) == 0) {
			r->accepted++;
			r->accepted_hash += i * 0x9e3779b97f4a7c15ull;
		} else {
			r->refused++;
		}
	}
	atomic_store(&r->done, 1);
	return NULL;
}

static void consume(struct run *r, uint64_t *received, uint64_t *hash, int *in_order)
{
	uint64_t got = 0, h = 0, last = 0, spins = 0;
	int ok = 1;
	for (;;) {
		const uint64_t *p = cl_ringbuf_peek(r->rb);
		if (!p) {
			if (atomic_load(&r->done) && !cl_ringbuf_peek(r->rb))
				break;
			if (++spins % 64 == 0)
				sched_yield();
			continue;
		}
		uint64_t v = *p;
		cl_ringbuf_release(r->rb);
		if (r->wait_when_full ? v != got : (got && v <= last))
			ok = 0;
		last = v;
		h += v * 0x9e3779b97f4a7c15ull;
		got++;
	}
	*received = got;
	*hash = h;
	*in_order = ok;
}

static void two_threads_no_overflow(void **state)
{
	(void)state;
	struct run r = { .n = n_items(), .wait_when_full = 1 };
	assert_int_equal(cl_ringbuf_create(sizeof(uint64_t), 1024, &r.rb), 0);
	pthread_t th;
	assert_int_equal(pthread_create(&th, NULL, producer, &r), 0);
	uint64_t got, hash;
	int in_order;
	consume(&r, &got, &hash, &in_order);
	pthread_join(th, NULL);
	assert_true(in_order);
	assert_int_equal(got, r.n);
	assert_int_equal(r.refused, 0);
	assert_int_equal(cl_ringbuf_dropped(r.rb), 0);
	assert_int_equal(cl_ringbuf_pushed(r.rb), r.n);
	assert_int_equal(hash, r.accepted_hash);
	cl_ringbuf_destroy(r.rb);
}

static void two_threads_overflow_counted(void **state)
{
	(void)state;
	/* a tiny ring and a producer that never waits: many drops, every one counted, the rest in order */
	struct run r = { .n = n_items() / 4, .wait_when_full = 0 };
	assert_int_equal(cl_ringbuf_create(sizeof(uint64_t), 16, &r.rb), 0);
	pthread_t th;
	assert_int_equal(pthread_create(&th, NULL, producer, &r), 0);
	uint64_t got, hash;
	int in_order;
	consume(&r, &got, &hash, &in_order);
	pthread_join(th, NULL);
	assert_true(in_order);
	assert_int_equal(got, r.accepted);
	assert_int_equal(hash, r.accepted_hash); /* exactly the accepted items came out */
	assert_int_equal(cl_ringbuf_dropped(r.rb), r.refused);
	assert_int_equal(r.accepted + r.refused, r.n);
	printf("overflow run: %llu of %llu items dropped\n", (unsigned long long)r.refused, (unsigned long long)r.n);
	cl_ringbuf_destroy(r.rb);
}

/* Whole triangulated profiles, zero-copy on both sides. */
struct prof_run {
	cl_ringbuf *rb;
	uint32_t n;
	_Atomic int done;
};

static void *profile_producer(void *arg)
{
	struct prof_run *r = arg;
	for (uint32_t i = 0; i < r->n; i++) {
		cl_profile3d *p;
		while (!(p = cl_ringbuf_claim(r->rb)))
			sched_yield();
		p->capacity = 1600;
		p->frame_id = i;
		p->t_ns = (int64_t)i * 1000;
		p->n = 1 + i % 1600;
		for (uint32_t k = 0; k < p->n; k += 97)
			p->pts[k] = (cl_point3){ .x = (float)i, .y = (float)k, .z = 1, .col = (uint16_t)k, .quality = 9 };
		p->pts[p->n - 1] = (cl_point3){ .x = (float)i, .col = (uint16_t)(p->n - 1) };
		cl_ringbuf_publish(r->rb);
	}
	atomic_store(&r->done, 1);
	return NULL;
}

static void profiles_through_the_ring(void **state)
{
	(void)state;
	struct prof_run r = { .n = 20000 };
	assert_int_equal(cl_ringbuf_create(cl_profile3d_size(1600), 8, &r.rb), 0);
	pthread_t th;
	assert_int_equal(pthread_create(&th, NULL, profile_producer, &r), 0);
	uint32_t next = 0;
	int bad = 0;
	while (next < r.n) {
		const cl_profile3d *p = cl_ringbuf_peek(r.rb);
		if (!p) {
			sched_yield();
			continue;
		}
		if (p->frame_id != next || p->t_ns != (int64_t)next * 1000 || p->n != 1 + next % 1600 ||
		    p->pts[p->n - 1].x != (float)next || p->pts[p->n - 1].col != p->n - 1)
			bad++;
		for (uint32_t k = 0; k + 1 < p->n; k += 97)
			if (p->pts[k].x != (float)next || p->pts[k].col != k)
				bad++;
		cl_ringbuf_release(r.rb);
		next++;
	}
	pthread_join(th, NULL);
	assert_int_equal(bad, 0);
	/* the producer waited on claim, and each NULL claim is a counted drop: pushed is exact */
	assert_int_equal(cl_ringbuf_pushed(r.rb), r.n);
	assert_null(cl_ringbuf_peek(r.rb));
	cl_ringbuf_destroy(r.rb);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(single_thread_basics),
		cmocka_unit_test(two_threads_no_overflow),
		cmocka_unit_test(two_threads_overflow_counted),
		cmocka_unit_test(profiles_through_the_ring),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
