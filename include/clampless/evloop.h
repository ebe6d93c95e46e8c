/* The daemon's event loop: one epoll set owning the slow devices' file descriptors (Modbus, CAN, the control
 * socket), periodic timers (timerfd) and signals (signalfd). Single-threaded: every callback runs on the thread
 * that calls cl_evloop_run(). Other threads wake it with cl_evloop_wake() (an eventfd). Registration allocates;
 * dispatch does not. */
#ifndef CLAMPLESS_EVLOOP_H
#define CLAMPLESS_EVLOOP_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_evloop cl_evloop;

/* events: EPOLLIN, EPOLLOUT, EPOLLERR, EPOLLHUP as they came. */
typedef void (*cl_ev_fd_fn)(cl_evloop *loop, int fd, uint32_t events, void *user);
/* expirations: how many periods passed since the last call (> 1 when the loop was late). */
typedef void (*cl_ev_timer_fn)(cl_evloop *loop, uint64_t expirations, void *user);
typedef void (*cl_ev_signal_fn)(cl_evloop *loop, int signo, void *user);
typedef void (*cl_ev_wake_fn)(cl_evloop *loop, void *user);

int cl_evloop_create(cl_evloop **out);
/* Closes the loop's own fds (timers, signalfd, eventfd), not the ones added with add_fd. */
void cl_evloop_destroy(cl_evloop *loop);

int cl_evloop_add_fd(cl_evloop *loop, int fd, uint32_t events, cl_ev_fd_fn fn, void *user);
int cl_evloop_mod_fd(cl_evloop *loop, int fd, uint32_t events);
/* Safe to call from inside a callback, also for the fd being dispatched. */
int cl_evloop_del_fd(cl_evloop *loop, int fd);

/* A periodic timer; the first expiry after period_ms. Returns its id (> 0) or a negative error. */
int cl_evloop_add_timer(cl_evloop *loop, uint32_t period_ms, cl_ev_timer_fn fn, void *user);
int cl_evloop_del_timer(cl_evloop *loop, int id);

/* Deliver `signo` through the loop instead of asynchronously (it is blocked for the calling thread: call this
 * before starting other threads so they inherit the mask). */
int cl_evloop_add_signal(cl_evloop *loop, int signo, cl_ev_signal_fn fn, void *user);

/* A callback run on the loop's thread after any thread called cl_evloop_wake(). */
int cl_evloop_set_wake(cl_evloop *loop, cl_ev_wake_fn fn, void *user);
/* Async-signal-safe and thread-safe. */
void cl_evloop_wake(cl_evloop *loop);

/* Wait up to timeout_ms (-1: forever) and dispatch what is ready. Returns the number of callbacks run. */
int cl_evloop_run_once(cl_evloop *loop, int timeout_ms);
/* Run until cl_evloop_stop(). */
int cl_evloop_run(cl_evloop *loop);
void cl_evloop_stop(cl_evloop *loop);

#ifdef __cplusplus
}
#endif
#endif
