#include "clampless/ringbuf.h"

#include "clampless/error.h"

#include <stdalign.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>

#define LINE 64

/* head and tail count items since creation (64 bits: no wrap in practice); slot = count % capacity. Each side
 * keeps its own counter on its own cache line plus a cached copy of the other's, so the common case touches
 * no shared line (Vyukov / Rigtorp SPSC queue). */
struct cl_ringbuf {
	alignas(LINE) _Atomic uint64_t head; /* written by the producer: next item to publish */
	uint64_t tail_cache;                 /* producer's last view of tail */
	_Atomic uint64_t dropped;            /* written by the producer only */
	alignas(LINE) _Atomic uint64_t tail; /* written by the consumer: next item to take */
	uint64_t head_cache;                 /* consumer's last view of head */
	alignas(LINE) size_t slot_size, stride;
	uint32_t capacity;
	unsigned char *slots;
};

int cl_ringbuf_create(size_t slot_size, uint32_t capacity, cl_ringbuf **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "ringbuf: NULL output");
	*out = NULL;
	if (slot_size == 0 || capacity == 0)
		return cl_errorf(-CL_EINVAL, "ringbuf: slot size %zu and capacity %u must both be >= 1", slot_size,
				 capacity);
	size_t stride = (slot_size + LINE - 1) / LINE * LINE;
	if (stride > ((size_t)1 << 30) / capacity)
		return cl_errorf(-CL_ERANGE, "ringbuf: %u slots of %zu bytes exceed 1 GiB", capacity, slot_size);
	cl_ringbuf *rb = aligned_alloc(LINE, sizeof *rb);
	if (!rb)
		return cl_errorf(-12, "ringbuf: out of memory");
	memset(rb, 0, sizeof *rb);
	rb->slots = aligned_alloc(LINE, stride * capacity);
	if (!rb->slots) {
		free(rb);
		return cl_errorf(-12, "ringbuf: out of memory for %u slots of %zu bytes", capacity, slot_size);
	}
	/* touch every page now, so the acquisition thread never takes a first-touch page fault */
	memset(rb->slots, 0, stride * capacity);
	atomic_init(&rb->head, 0);
	atomic_init(&rb->tail, 0);
	atomic_init(&rb->dropped, 0);
	rb->slot_size = slot_size;
	rb->stride = stride;
	rb->capacity = capacity;
	*out = rb;
	return 0;
}

void cl_ringbuf_destroy(cl_ringbuf *rb)
{
	if (!rb)
		return;
	free(rb->slots);
	free(rb);
}

size_t cl_ringbuf_slot_size(const cl_ringbuf *rb)
{
	return rb->slot_size;
}

uint32_t cl_ringbuf_capacity(const cl_ringbuf *rb)
{
	return rb->capacity;
}

static inline unsigned char *slot(const cl_ringbuf *rb, uint64_t i)
{
	return rb->slots + (size_t)(i % rb->capacity) * rb->stride;
}

void *cl_ringbuf_claim(cl_ringbuf *rb)
{
	uint64_t h = atomic_load_explicit(&rb->head, memory_order_relaxed);
	if (h - rb->tail_cache >= rb->capacity) {
		/* acquire: the consumer's reads of that slot happened before we overwrite it */
		rb->tail_cache = atomic_load_explicit(&rb->tail, memory_order_acquire);
		if (h - rb->tail_cache >= rb->capacity) {
			atomic_store_explicit(&rb->dropped,
					      atomic_load_explicit(&rb->dropped, memory_order_relaxed) + 1,
					      memory_order_relaxed);
			return NULL;
		}
	}
	return slot(rb, h);
}

void cl_ringbuf_publish(cl_ringbuf *rb)
{
	uint64_t h = atomic_load_explicit(&rb->head, memory_order_relaxed);
	/* release: the slot's contents are visible before the new head */
	atomic_store_explicit(&rb->head, h + 1, memory_order_release);
}

int cl_ringbuf_push(cl_ringbuf *rb, const void *item, size_t size)
{
	if (size > rb->slot_size)
		return -CL_EINVAL;
	void *p = cl_ringbuf_claim(rb);
	if (!p)
		return -CL_EFULL;
	memcpy(p, item, size);
	cl_ringbuf_publish(rb);
	return 0;
}

const void *cl_ringbuf_peek(cl_ringbuf *rb)
{
	uint64_t t = atomic_load_explicit(&rb->tail, memory_order_relaxed);
	if (t == rb->head_cache) {
		rb->head_cache = atomic_load_explicit(&rb->head, memory_order_acquire);
		if (t == rb->head_cache)
			return NULL;
	}
	return slot(rb, t);
}

void cl_ringbuf_release(cl_ringbuf *rb)
{
	uint64_t t = atomic_load_explicit(&rb->tail, memory_order_relaxed);
	atomic_store_explicit(&rb->tail, t + 1, memory_order_release);
}

int cl_ringbuf_pop(cl_ringbuf *rb, void *out, size_t size)
{
	if (size > rb->slot_size)
		return -CL_EINVAL;
	const void *p = cl_ringbuf_peek(rb);
	if (!p)
		return -CL_EEMPTY;
	memcpy(out, p, size);
	cl_ringbuf_release(rb);
	return 0;
}

uint64_t cl_ringbuf_pushed(const cl_ringbuf *rb)
{
	return atomic_load_explicit(&((cl_ringbuf *)rb)->head, memory_order_relaxed);
}

uint64_t cl_ringbuf_dropped(const cl_ringbuf *rb)
{
	return atomic_load_explicit(&((cl_ringbuf *)rb)->dropped, memory_order_relaxed);
}

uint32_t cl_ringbuf_count(const cl_ringbuf *rb)
{
	cl_ringbuf *m = (cl_ringbuf *)rb;
	uint64_t t = atomic_load_explicit(&m->tail, memory_order_acquire);
	uint64_t h = atomic_load_explicit(&m->head, memory_order_acquire);
	return h > t ? (uint32_t)(h - t) : 0;
}
