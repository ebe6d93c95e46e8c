/* Private to cell I/O backends: the handle's common head. A backend's own struct starts with it. */
#ifndef CLAMPLESS_CELL_IO_IMPL_H
#define CLAMPLESS_CELL_IO_IMPL_H

#include "clampless/cell_io.h"

struct cl_cell_io {
	const struct cl_cell_io_ops *ops; /* doubles as the type tag */
	cl_cell_io_fd_fn fd_fn;
	void *fd_user;
	double poll_period_ms;
	struct cl_cell_io_stats stats;
};

/* A backend calls this when its socket changes. */
static inline void cl_cell_io_fd_changed(cl_cell_io *io, int old_fd, int new_fd)
{
	if (io->fd_fn && old_fd != new_fd)
		io->fd_fn(io, old_fd, new_fd, io->fd_user);
}

#endif
