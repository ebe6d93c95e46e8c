/* Child processes for integration tests: start a program with its output in files, wait for a line, stop it.
 * Programs are found in $CL_BUILD (default "build"). */
#ifndef CL_TEST_PROC_H
#define CL_TEST_PROC_H

#include <stdbool.h>
#include <sys/types.h>

struct test_proc {
	pid_t pid;
	char out_path[256], err_path[256];
	int status; /* wait status once reaped */
	bool reaped;
};

/* The build folder ($CL_BUILD or "build"), and whether program `name` is built there. */
const char *test_build_dir(void);
bool test_have_program(const char *name);

/* Start build/<name> with argv (NULL-terminated, without argv[0]); stdout and stderr go to files under dir. */
int test_proc_start(struct test_proc *p, const char *dir, const char *name, const char *const *args);
/* Wait until a line of stdout (or stderr when err) contains `needle`; copy the line to line (may be NULL).
 * 0, or -1 after timeout_ms or when the process ended first. */
int test_proc_wait_line(struct test_proc *p, bool err, const char *needle, int timeout_ms, char *line, int size);
/* Wait for the process to exit by itself: 0 and *status, -1 on timeout. */
int test_proc_wait_exit(struct test_proc *p, int timeout_ms, int *status);
/* Send sig, wait up to timeout_ms, then SIGKILL. Returns the exit status (-1 when killed). */
int test_proc_stop(struct test_proc *p, int sig, int timeout_ms);
/* Count lines of a file containing needle. */
int test_count_lines(const char *path, const char *needle);

#endif
