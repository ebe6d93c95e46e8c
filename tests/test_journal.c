/* The cycle journal: records survive a restart, a torn last record is cut, nothing placed is forgotten. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/journal.h"

#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

static char *tmp_journal(void)
{
	static char path[64];
	snprintf(path, sizeof path, "/tmp/cl_test_journal_XXXXXX");
	int fd = mkstemp(path);
	assert_true(fd >= 0);
	close(fd);
	return path;
}

static void step_record(cl_journal *j, const char *type, int cycle, int step, int ok)
{
	json_t *f = json_pack("{s:i, s:i, s:b}", "cycle", cycle, "step", step, "ok", ok);
	assert_true(cl_journal_append(j, type, f) > 0);
	json_decref(f);
}

static void recovers_open_cycle(void **state)
{
	(void)state;
	const char *path = tmp_journal();
	cl_journal *j;
	cl_journal_state s;
	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	assert_int_equal(s.records, 0);
	json_t *f = json_pack("{s:i, s:s, s:s}", "cycle", 1, "recipe", "demo", "pallet", "P-001");
	assert_int_equal(cl_journal_append(j, "cycle_begin", f), 1);
	json_decref(f);
	f = json_pack("{s:i, s:i, s:i, s:s}", "cycle", 1, "step", 0, "motion_seq", 17, "kind", "pick");
	assert_int_equal(cl_journal_append(j, "target", f), 2);
	json_decref(f);
	step_record(j, "picked", 1, 0, 1);
	step_record(j, "placed", 1, 0, 1);
	step_record(j, "picked", 1, 1, 1);
	cl_journal_close(j);

	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	assert_int_equal(s.records, 5);
	assert_int_equal(s.last_seq, 5);
	assert_int_equal(s.torn, 0);
	assert_true(s.cycle_open);
	assert_int_equal(s.last_cycle, 1);
	assert_string_equal(s.pallet, "P-001");
	assert_int_equal(s.last_motion_seq, 17);
	assert_int_equal(s.placed[0], 1);
	assert_int_equal(s.placed[1], 0);
	assert_int_equal(s.picked[1], 1); /* holding step 1's part when it stopped */
	/* appends continue the numbering */
	f = json_pack("{s:i, s:s}", "cycle", 1, "outcome", "done");
	assert_int_equal(cl_journal_append(j, "cycle_end", f), 6);
	json_decref(f);
	cl_journal_close(j);
	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	assert_false(s.cycle_open);
	cl_journal_close(j);
	unlink(path);
}

static int count_fn(json_t *rec, void *user)
{
	int *last = user;
	int seq = (int)json_integer_value(json_object_get(rec, "seq"));
	assert_true(seq > *last);
	*last = seq;
	return 0;
}

static void torn_last_record_is_cut(void **state)
{
	(void)state;
	const char *path = tmp_journal();
	cl_journal *j;
	cl_journal_state s;
	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	for (int i = 0; i < 3; i++)
		step_record(j, "placed", 1, i, 1);
	cl_journal_close(j);
	/* a kill in the middle of a write: half a line, no newline */
	FILE *f = fopen(path, "a");
	fputs("{\"seq\":4,\"t\":1.0,\"type\":\"placed\",\"step\":3,\"ok\":tr", f);
	fclose(f);
	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	assert_int_equal(s.records, 3);
	assert_int_equal(s.torn, 1);
	assert_int_equal(s.placed[3], 0);
	step_record(j, "placed", 1, 3, 1); /* lands on a clean line */
	cl_journal_close(j);
	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	assert_int_equal(s.records, 4);
	assert_int_equal(s.torn, 0);
	assert_int_equal(s.placed[3], 1);
	cl_journal_close(j);

	/* a flipped byte in the middle: that record is skipped, the others kept */
	int fd = open(path, O_RDWR);
	assert_true(fd >= 0);
	assert_int_equal(pwrite(fd, "X", 1, 5), 1);
	close(fd);
	int last = 0;
	uint32_t torn = 0;
	assert_int_equal(cl_journal_read(path, count_fn, &last, &torn), 3);
	assert_int_equal(torn, 1);
	unlink(path);
}

static void killed_writer_loses_nothing_acknowledged(void **state)
{
	(void)state;
	const char *path = tmp_journal();
	int pipefd[2];
	assert_int_equal(pipe(pipefd), 0);
	pid_t pid = fork();
	assert_true(pid >= 0);
	if (pid == 0) {
		close(pipefd[0]);
		cl_journal *j;
		if (cl_journal_open(path, &j, NULL) < 0)
			_exit(1);
		for (int i = 0;; i++) {
			json_t *f = json_pack("{s:i, s:s}", "i", i, "pad", "................................................");
			int64_t seq = cl_journal_append(j, "tick", f);
			json_decref(f);
			if (seq < 0)
				_exit(2);
			/* tell the parent which seq is acknowledged (on disk) */
			if (write(pipefd[1], &seq, sizeof seq) != sizeof seq)
				_exit(3);
		}
	}
	close(pipefd[1]);
	int64_t acked = 0, v;
	while (acked < 200 && read(pipefd[0], &v, sizeof v) == sizeof v)
		acked = v;
	kill(pid, SIGKILL);
	while (read(pipefd[0], &v, sizeof v) == sizeof v)
		acked = v;
	close(pipefd[0]);
	waitpid(pid, NULL, 0);
	cl_journal *j;
	cl_journal_state s;
	assert_int_equal(cl_journal_open(path, &j, &s), 0);
	assert_true(s.torn <= 1);
	assert_true((int64_t)s.last_seq >= acked);
	assert_int_equal(s.records, s.last_seq);
	cl_journal_close(j);
	unlink(path);
}

static void bad_arguments(void **state)
{
	(void)state;
	cl_journal *j;
	assert_int_equal(cl_journal_open(NULL, &j, NULL), -CL_EINVAL);
	assert_true(cl_journal_open("/nonexistent/dir/journal", &j, NULL) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/dir/journal"));
	assert_true(cl_journal_append(NULL, "x", NULL) < 0);
	assert_null(cl_journal_parse_line("garbage", 7));
	assert_null(cl_journal_parse_line("{\"seq\":1,\"type\":\"x\"} #00000000", 31));
	cl_journal_close(NULL);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(recovers_open_cycle),
		cmocka_unit_test(torn_last_record_is_cut),
		cmocka_unit_test(killed_writer_loses_nothing_acknowledged),
		cmocka_unit_test(bad_arguments),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
