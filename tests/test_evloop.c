/* The event loop: fds, timers, signals, wake-ups from other threads, deletion from inside a callback. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/evloop.h"

#include <pthread.h>
#include <signal.h>
#include <sys/epoll.h>
#include <time.h>
#include <unistd.h>

static int fd_calls, timer_calls, signal_calls, wake_calls;
static uint64_t timer_expired;

static void on_fd(cl_evloop *l, int fd, uint32_t events, void *user)
{
	(void)user;
	char c;
	assert_true(events & EPOLLIN);
	assert_int_equal(read(fd, &c, 1), 1);
	fd_calls++;
	cl_evloop_del_fd(l, fd); /* one-shot: deleting itself mid-dispatch is allowed */
}

static void on_timer(cl_evloop *l, uint64_t n, void *user)
{
	(void)user;
	timer_calls++;
	timer_expired += n;
	if (timer_expired >= 3)
		cl_evloop_stop(l);
}

static void on_signal(cl_evloop *l, int signo, void *user)
{
	(void)l;
	(void)user;
	assert_int_equal(signo, SIGUSR1);
	signal_calls++;
}

static void on_wake(cl_evloop *l, void *user)
{
	(void)l;
	(void)user;
	wake_calls++;
}

static void *waker(void *arg)
{
	struct timespec ts = { 0, 5000000 };
	nanosleep(&ts, NULL);
	cl_evloop_wake(arg);
	return NULL;
}

static void dispatches_everything(void **state)
{
	(void)state;
	cl_evloop *l;
	assert_int_equal(cl_evloop_create(&l), 0);
	int p[2];
	assert_int_equal(pipe(p), 0);
	assert_int_equal(cl_evloop_add_fd(l, p[0], EPOLLIN, on_fd, NULL), 0);
	assert_true(cl_evloop_add_fd(l, p[0], EPOLLIN, on_fd, NULL) < 0); /* twice: refused */
	assert_int_equal(write(p[1], "xy", 2), 2);
	assert_int_equal(cl_evloop_run_once(l, 100), 1);
	assert_int_equal(fd_calls, 1);
	/* deleted: the second byte no longer dispatches */
	assert_int_equal(cl_evloop_run_once(l, 10), 0);
	assert_int_equal(fd_calls, 1);

	assert_int_equal(cl_evloop_add_signal(l, SIGUSR1, on_signal, NULL), 0);
	kill(getpid(), SIGUSR1);
	assert_true(cl_evloop_run_once(l, 100) >= 1);
	assert_int_equal(signal_calls, 1);

	assert_int_equal(cl_evloop_set_wake(l, on_wake, NULL), 0);
	pthread_t th;
	pthread_create(&th, NULL, waker, l);
	assert_true(cl_evloop_run_once(l, 1000) >= 1);
	pthread_join(th, NULL);
	assert_int_equal(wake_calls, 1);

	int id = cl_evloop_add_timer(l, 5, on_timer, NULL);
	assert_true(id > 0);
	assert_int_equal(cl_evloop_run(l), 0);
	assert_true(timer_expired >= 3);
	assert_int_equal(cl_evloop_del_timer(l, id), 0);
	assert_true(cl_evloop_del_timer(l, id) < 0);
	assert_true(cl_evloop_del_fd(l, 12345) < 0);
	close(p[0]);
	close(p[1]);
	cl_evloop_destroy(l);
	cl_evloop_destroy(NULL);
}

int main(void)
{
	const struct CMUnitTest tests[] = { cmocka_unit_test(dispatches_everything) };
	return cmocka_run_group_tests(tests, NULL, NULL);
}
