/* Helpers shared by the libFuzzer targets (tests/fuzz/fuzz_<input>.c, built by `make fuzz`).
 *
 * Most of clampless's readers take a path, as the daemon and clamplessctl call them: a target writes its input
 * to one temporary file of its own (mkstemps, removed at exit) and hands the reader that path. */
#ifndef CLAMPLESS_FUZZ_UTIL_H
#define CLAMPLESS_FUZZ_UTIL_H

#include "clampless/log.h"

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static char fuzz_path[64];

static inline void fuzz_unlink(void)
{
	if (fuzz_path[0])
		unlink(fuzz_path);
}

/* The input as a file named with `suffix` (".yml", ".stl", ...: some readers choose by the name); its path. */
static inline const char *fuzz_file(const uint8_t *data, size_t size, const char *suffix)
{
	if (!fuzz_path[0]) {
		snprintf(fuzz_path, sizeof fuzz_path, "/tmp/clampless-fuzz.XXXXXX%s", suffix);
		int fd = mkstemps(fuzz_path, (int)strlen(suffix));
		if (fd < 0) {
			perror("fuzz: mkstemps");
			abort();
		}
		close(fd);
		atexit(fuzz_unlink);
	}
	FILE *f = fopen(fuzz_path, "wb");
	if (!f || (size && fwrite(data, 1, size, f) != size) || fclose(f) != 0) {
		perror("fuzz: write");
		abort();
	}
	return fuzz_path;
}

/* The input as a NUL-terminated string (malloc'd: ASan sees a read past its end). */
static inline char *fuzz_string(const uint8_t *data, size_t size)
{
	char *s = malloc(size + 1);
	if (!s)
		abort();
	memcpy(s, data, size);
	s[size] = '\0';
	return s;
}

/* Errors are the expected answer to most inputs: keep the run's output to the fuzzer's own. */
static inline void fuzz_quiet(void)
{
	cl_log_set_level((enum cl_log_level)0); /* below CL_LOG_ERR: nothing passes */
}

#endif
