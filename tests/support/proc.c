#include "proc.h"

#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

const char *test_build_dir(void)
{
	const char *b = getenv("CL_BUILD");
	return b && *b ? b : "build";
}

bool test_have_program(const char *name)
{
	char path[512];
	snprintf(path, sizeof path, "%s/%s", test_build_dir(), name);
	return access(path, X_OK) == 0;
}

int test_proc_start(struct test_proc *p, const char *dir, const char *name, const char *const *args)
{
	memset(p, 0, sizeof *p);
	snprintf(p->out_path, sizeof p->out_path, "%s/%s.%d.out", dir, name, (int)getpid());
	snprintf(p->err_path, sizeof p->err_path, "%s/%s.%d.err", dir, name, (int)getpid());
	static int serial;
	serial++;
	snprintf(p->out_path + strlen(p->out_path), sizeof p->out_path - strlen(p->out_path), ".%d", serial);
	snprintf(p->err_path + strlen(p->err_path), sizeof p->err_path - strlen(p->err_path), ".%d", serial);
	char prog[512];
	snprintf(prog, sizeof prog, "%s/%s", test_build_dir(), name);
	const char *argv[64];
	int n = 0;
	argv[n++] = prog;
	for (int i = 0; args && args[i] && n < 63; i++)
		argv[n++] = args[i];
	argv[n] = NULL;
	fflush(NULL);
	pid_t pid = fork();
	if (pid < 0)
		return -1;
	if (pid == 0) {
		int o = open(p->out_path, O_WRONLY | O_CREAT | O_TRUNC, 0644);
		int e = open(p->err_path, O_WRONLY | O_CREAT | O_TRUNC, 0644);
		if (o < 0 || e < 0)
			_exit(127);
		dup2(o, 1);
		dup2(e, 2);
		sigset_t none;
		sigemptyset(&none);
		sigprocmask(SIG_SETMASK, &none, NULL);
		execv(prog, (char *const *)argv);
		_exit(127);
	}
	p->pid = pid;
	return 0;
}

static void sleep_ms(int ms)
{
	struct timespec ts = { ms / 1000, (long)(ms % 1000) * 1000000L };
	nanosleep(&ts, NULL);
}

static bool alive(struct test_proc *p)
{
	if (p->reaped)
		return false;
	int st;
	pid_t r = waitpid(p->pid, &st, WNOHANG);
	if (r == p->pid) {
		p->reaped = true;
		p->status = st;
		return false;
	}
	return true;
}

int test_proc_wait_line(struct test_proc *p, bool err, const char *needle, int timeout_ms, char *line, int size)
{
	for (int waited = 0; waited <= timeout_ms; waited += 20) {
		FILE *f = fopen(err ? p->err_path : p->out_path, "r");
		if (f) {
			char buf[4096];
			while (fgets(buf, sizeof buf, f))
				if (strstr(buf, needle)) {
					if (line)
						snprintf(line, (size_t)size, "%s", buf);
					fclose(f);
					return 0;
				}
			fclose(f);
		}
		if (!alive(p))
			return -1;
		sleep_ms(20);
	}
	return -1;
}

int test_proc_wait_exit(struct test_proc *p, int timeout_ms, int *status)
{
	for (int waited = 0; waited <= timeout_ms; waited += 20) {
		if (!alive(p)) {
			if (status)
				*status = p->status;
			return 0;
		}
		sleep_ms(20);
	}
	return -1;
}

int test_proc_stop(struct test_proc *p, int sig, int timeout_ms)
{
	if (!p->pid)
		return -1;
	if (alive(p))
		kill(p->pid, sig);
	if (test_proc_wait_exit(p, timeout_ms, NULL) < 0) {
		kill(p->pid, SIGKILL);
		test_proc_wait_exit(p, 5000, NULL);
		return -1;
	}
	return WIFEXITED(p->status) ? WEXITSTATUS(p->status) : -1;
}

int test_count_lines(const char *path, const char *needle)
{
	FILE *f = fopen(path, "r");
	if (!f)
		return 0;
	char buf[8192];
	int n = 0;
	while (fgets(buf, sizeof buf, f))
		n += strstr(buf, needle) != NULL;
	fclose(f);
	return n;
}
