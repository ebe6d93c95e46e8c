/* Allocation counter for the tests that prove a path allocates nothing. Include it in exactly one file of a test
 * the Makefile links with -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=aligned_alloc
 * (TEST_LDFLAGS_test_<module>): every allocation made by the library's code then passes here and counts. A header,
 * not a tests/support .c file (those are linked into every test), because only these tests have __real_ symbols. */
#ifndef CL_TEST_ALLOC_COUNT_H
#define CL_TEST_ALLOC_COUNT_H

#include <stddef.h>

static int n_alloc;
void *__real_malloc(size_t n);
void *__real_calloc(size_t n, size_t m);
void *__real_realloc(void *p, size_t n);
void *__real_aligned_alloc(size_t a, size_t n);
void *__wrap_malloc(size_t n)
{
	n_alloc++;
	return __real_malloc(n);
}
void *__wrap_calloc(size_t n, size_t m)
{
	n_alloc++;
	return __real_calloc(n, m);
}
void *__wrap_realloc(void *p, size_t n)
{
	n_alloc++;
	return __real_realloc(p, n);
}
void *__wrap_aligned_alloc(size_t a, size_t n)
{
	n_alloc++;
	return __real_aligned_alloc(a, n);
}

#endif
