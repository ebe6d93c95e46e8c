/* A single-producer single-consumer ring of fixed-size slots, lock-free with C11 atomics.
 *
 * The acquisition thread produces (a cl_profile3d per frame, see triangulate.h), the processing thread consumes.
 * Capacity and slot size are fixed at creation; nothing allocates afterwards. The producer never blocks: when the
 * ring is full the item is dropped and counted (cl_ringbuf_dropped()). Items come out in the order they went in,
 * each exactly once.
 *
 * Two ways to use it, per side:
 *   zero-copy: p = cl_ringbuf_claim(rb); fill p; cl_ringbuf_publish(rb);   (producer)
 *              p = cl_ringbuf_peek(rb); read p; cl_ringbuf_release(rb);    (consumer)
 *   copying:   cl_ringbuf_push(rb, item, size) / cl_ringbuf_pop(rb, out, size).
 * A claim that returns NULL counted one drop. A claimed slot need not be published (the next claim returns it
 * again, counting no drop). Only one thread may call the producer functions, one the consumer functions; the
 * counters may be read from any thread. Slots are aligned to 64 bytes. */
#ifndef CLAMPLESS_RINGBUF_H
#define CLAMPLESS_RINGBUF_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_ringbuf cl_ringbuf;

/* capacity >= 1 slots of slot_size >= 1 bytes each (up to 1 GiB in all). */
int cl_ringbuf_create(size_t slot_size, uint32_t capacity, cl_ringbuf **out);
void cl_ringbuf_destroy(cl_ringbuf *rb);

size_t cl_ringbuf_slot_size(const cl_ringbuf *rb);
uint32_t cl_ringbuf_capacity(const cl_ringbuf *rb);

/* Producer. The free slot to fill, or NULL when the ring is full (one drop counted). */
void *cl_ringbuf_claim(cl_ringbuf *rb);
/* Make the claimed slot visible to the consumer. */
void cl_ringbuf_publish(cl_ringbuf *rb);
/* Copy `size` (<= slot size) bytes in. 0, or -CL_EFULL when full (counted, no message: hot path), or
 * -CL_EINVAL when size is too large. */
int cl_ringbuf_push(cl_ringbuf *rb, const void *item, size_t size);

/* Consumer. The oldest item, or NULL when empty. The pointer stays valid until cl_ringbuf_release(). */
const void *cl_ringbuf_peek(cl_ringbuf *rb);
void cl_ringbuf_release(cl_ringbuf *rb);
/* Copy the oldest item's first `size` bytes out and release it. 0, -CL_EEMPTY, or -CL_EINVAL. */
int cl_ringbuf_pop(cl_ringbuf *rb, void *out, size_t size);

/* Counters (any thread, a snapshot). */
uint64_t cl_ringbuf_pushed(const cl_ringbuf *rb);  /* items published so far */
uint64_t cl_ringbuf_dropped(const cl_ringbuf *rb); /* items refused because the ring was full */
uint32_t cl_ringbuf_count(const cl_ringbuf *rb);   /* items waiting */

#ifdef __cplusplus
}
#endif
#endif
