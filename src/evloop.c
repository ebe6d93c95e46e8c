#include "clampless/evloop.h"

#include "clampless/error.h"

#include <errno.h>
#include <signal.h>
#include <stdbool.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/eventfd.h>
#include <sys/signalfd.h>
#include <sys/timerfd.h>
#include <unistd.h>

enum kind { K_FD, K_TIMER, K_SIGNAL, K_WAKE };

struct handler {
	enum kind kind;
	int fd;
	int id;
	bool dead;
	union {
		cl_ev_fd_fn fd;
		cl_ev_timer_fn timer;
		cl_ev_signal_fn signal;
		cl_ev_wake_fn wake;
	} fn;
	void *user;
	struct handler *next;
};

#define MAX_SIGNALS 16

struct cl_evloop {
	int epfd;
	int sigfd;
	int wakefd;
	sigset_t sigs;
	struct {
		int signo;
		cl_ev_signal_fn fn;
		void *user;
	} sig[MAX_SIGNALS];
	int n_sig;
	struct handler *handlers;
	struct handler *wake_handler;
	int next_timer_id;
	bool stop;
	bool dispatching;
};

int cl_evloop_create(cl_evloop **out)
{
	cl_evloop *l = calloc(1, sizeof *l);
	if (!l)
		return cl_errorf(-ENOMEM, "evloop: out of memory");
	l->sigfd = l->wakefd = -1;
	sigemptyset(&l->sigs);
	/* 1 is just a hint for the kernel */
	l->epfd = epoll_create1(EPOLL_CLOEXEC);
	if (l->epfd < 0) {
		int e = errno;
		free(l);
		return cl_errorf(-e, "epoll_create1: %s", strerror(e));
	}
	*out = l;
	return 0;
}

static struct handler *find_fd(cl_evloop *l, int fd)
{
	for (struct handler *h = l->handlers; h; h = h->next)
		if (!h->dead && h->fd == fd)
			return h;
	return NULL;
}

static int add_handler(cl_evloop *l, struct handler *h, uint32_t events)
{
	struct epoll_event ev = { .events = events, .data.ptr = h };
	if (epoll_ctl(l->epfd, EPOLL_CTL_ADD, h->fd, &ev) < 0) {
		int e = errno, fd = h->fd;
		free(h);
		return cl_errorf(-e, "epoll_ctl add fd %d: %s", fd, strerror(e));
	}
	h->next = l->handlers;
	l->handlers = h;
	return 0;
}

/* Handlers are unlinked only outside dispatch, so a callback may delete any of them. */
static void reap(cl_evloop *l)
{
	struct handler **pp = &l->handlers;
	while (*pp) {
		struct handler *h = *pp;
		if (h->dead) {
			*pp = h->next;
			free(h);
		} else {
			pp = &h->next;
		}
	}
}

void cl_evloop_destroy(cl_evloop *l)
{
	if (!l)
		return;
	for (struct handler *h = l->handlers; h; h = h->next)
		if (h->kind != K_FD && !h->dead)
			close(h->fd);
	for (struct handler *h = l->handlers; h; h = h->next)
		h->dead = true;
	reap(l);
	if (l->n_sig)
		sigprocmask(SIG_UNBLOCK, &l->sigs, NULL);
	close(l->epfd);
	free(l);
}

int cl_evloop_add_fd(cl_evloop *l, int fd, uint32_t events, cl_ev_fd_fn fn, void *user)
{
	if (!l || fd < 0 || !fn)
		return cl_errorf(-CL_EINVAL, "evloop: bad add_fd arguments");
	if (find_fd(l, fd))
		return cl_errorf(-EEXIST, "evloop: fd %d already registered", fd);
	struct handler *h = calloc(1, sizeof *h);
	if (!h)
		return cl_errorf(-ENOMEM, "evloop: out of memory");
	*h = (struct handler){ .kind = K_FD, .fd = fd, .fn.fd = fn, .user = user };
	return add_handler(l, h, events);
}

int cl_evloop_mod_fd(cl_evloop *l, int fd, uint32_t events)
{
	struct handler *h = l ? find_fd(l, fd) : NULL;
	if (!h)
		return cl_errorf(-CL_ENOTFOUND, "evloop: fd %d not registered", fd);
	struct epoll_event ev = { .events = events, .data.ptr = h };
	if (epoll_ctl(l->epfd, EPOLL_CTL_MOD, fd, &ev) < 0)
		return cl_errorf(-errno, "epoll_ctl mod fd %d: %s", fd, strerror(errno));
	return 0;
}

int cl_evloop_del_fd(cl_evloop *l, int fd)
{
	struct handler *h = l ? find_fd(l, fd) : NULL;
	if (!h || h->kind != K_FD)
		return cl_errorf(-CL_ENOTFOUND, "evloop: fd %d not registered", fd);
	epoll_ctl(l->epfd, EPOLL_CTL_DEL, fd, NULL);
	h->dead = true;
	if (!l->dispatching)
		reap(l);
	return 0;
}

int cl_evloop_add_timer(cl_evloop *l, uint32_t period_ms, cl_ev_timer_fn fn, void *user)
{
	if (!l || !fn || period_ms == 0)
		return cl_errorf(-CL_EINVAL, "evloop: bad timer arguments");
	int fd = timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC);
	if (fd < 0)
		return cl_errorf(-errno, "timerfd_create: %s", strerror(errno));
	struct itimerspec its = {
		.it_interval = { period_ms / 1000, (long)(period_ms % 1000) * 1000000L },
		.it_value = { period_ms / 1000, (long)(period_ms % 1000) * 1000000L },
	};
	if (timerfd_settime(fd, 0, &its, NULL) < 0) {
		int e = errno;
		close(fd);
		return cl_errorf(-e, "timerfd_settime: %s", strerror(e));
	}
	struct handler *h = calloc(1, sizeof *h);
	if (!h) {
		close(fd);
		return cl_errorf(-ENOMEM, "evloop: out of memory");
	}
	*h = (struct handler){ .kind = K_TIMER, .fd = fd, .id = ++l->next_timer_id, .fn.timer = fn, .user = user };
	int id = h->id;
	int rc = add_handler(l, h, EPOLLIN);
	if (rc < 0) {
		close(fd);
		return rc;
	}
	return id;
}

int cl_evloop_del_timer(cl_evloop *l, int id)
{
	for (struct handler *h = l ? l->handlers : NULL; h; h = h->next)
		if (!h->dead && h->kind == K_TIMER && h->id == id) {
			epoll_ctl(l->epfd, EPOLL_CTL_DEL, h->fd, NULL);
			close(h->fd);
			h->dead = true;
			if (!l->dispatching)
				reap(l);
			return 0;
		}
	return cl_errorf(-CL_ENOTFOUND, "evloop: no timer %d", id);
}

int cl_evloop_add_signal(cl_evloop *l, int signo, cl_ev_signal_fn fn, void *user)
{
	if (!l || !fn || l->n_sig >= MAX_SIGNALS)
		return cl_errorf(-CL_EINVAL, "evloop: bad signal arguments");
	sigaddset(&l->sigs, signo);
	if (sigprocmask(SIG_BLOCK, &l->sigs, NULL) < 0)
		return cl_errorf(-errno, "sigprocmask: %s", strerror(errno));
	int fd = signalfd(l->sigfd, &l->sigs, SFD_NONBLOCK | SFD_CLOEXEC);
	if (fd < 0)
		return cl_errorf(-errno, "signalfd: %s", strerror(errno));
	if (l->sigfd < 0) {
		struct handler *h = calloc(1, sizeof *h);
		if (!h) {
			close(fd);
			return cl_errorf(-ENOMEM, "evloop: out of memory");
		}
		*h = (struct handler){ .kind = K_SIGNAL, .fd = fd };
		int rc = add_handler(l, h, EPOLLIN);
		if (rc < 0) {
			close(fd);
			return rc;
		}
		l->sigfd = fd;
	}
	l->sig[l->n_sig].signo = signo;
	l->sig[l->n_sig].fn = fn;
	l->sig[l->n_sig].user = user;
	l->n_sig++;
	return 0;
}

int cl_evloop_set_wake(cl_evloop *l, cl_ev_wake_fn fn, void *user)
{
	if (!l || !fn)
		return cl_errorf(-CL_EINVAL, "evloop: bad wake arguments");
	if (l->wakefd < 0) {
		int fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
		if (fd < 0)
			return cl_errorf(-errno, "eventfd: %s", strerror(errno));
		struct handler *h = calloc(1, sizeof *h);
		if (!h) {
			close(fd);
			return cl_errorf(-ENOMEM, "evloop: out of memory");
		}
		*h = (struct handler){ .kind = K_WAKE, .fd = fd };
		int rc = add_handler(l, h, EPOLLIN);
		if (rc < 0) {
			close(fd);
			return rc;
		}
		l->wakefd = fd;
		l->wake_handler = h;
	}
	l->wake_handler->fn.wake = fn;
	l->wake_handler->user = user;
	return 0;
}

void cl_evloop_wake(cl_evloop *l)
{
	uint64_t one = 1;
	if (l && l->wakefd >= 0) {
		ssize_t r = write(l->wakefd, &one, sizeof one);
		(void)r; /* a full counter already means "wake up" */
	}
}

static void dispatch(cl_evloop *l, struct handler *h, uint32_t events)
{
	uint64_t n;
	switch (h->kind) {
	case K_FD:
		h->fn.fd(l, h->fd, events, h->user);
		break;
	case K_TIMER:
		if (read(h->fd, &n, sizeof n) == sizeof n && n > 0)
			h->fn.timer(l, n, h->user);
		break;
	case K_WAKE:
		if (read(h->fd, &n, sizeof n) == sizeof n && h->fn.wake)
			h->fn.wake(l, h->user);
		break;
	case K_SIGNAL: {
		struct signalfd_siginfo si;
		while (read(h->fd, &si, sizeof si) == sizeof si)
			for (int i = 0; i < l->n_sig; i++)
				if ((int)si.ssi_signo == l->sig[i].signo)
					l->sig[i].fn(l, (int)si.ssi_signo, l->sig[i].user);
		break;
	}
	}
}

int cl_evloop_run_once(cl_evloop *l, int timeout_ms)
{
	struct epoll_event evs[32];
	int n = epoll_wait(l->epfd, evs, 32, timeout_ms);
	if (n < 0)
		return errno == EINTR ? 0 : cl_errorf(-errno, "epoll_wait: %s", strerror(errno));
	l->dispatching = true;
	for (int i = 0; i < n; i++) {
		struct handler *h = evs[i].data.ptr;
		if (!h->dead)
			dispatch(l, h, evs[i].events);
	}
	l->dispatching = false;
	reap(l);
	return n;
}

int cl_evloop_run(cl_evloop *l)
{
	l->stop = false;
	while (!l->stop) {
		int rc = cl_evloop_run_once(l, -1);
		if (rc < 0)
			return rc;
	}
	return 0;
}

void cl_evloop_stop(cl_evloop *l)
{
	if (l)
		l->stop = true;
}
