/* SocketCAN: the sweep's position stream and the laser module over raw CAN (can.h, docs/can.md).
 *
 * The AF_CAN path is the real one; the fd path carries the same struct can_frame messages over any datagram
 * socket (the tests' socketpair) and applies the kernel's filter rule in software, so the protocol code above the
 * socket is the same for both. */
#include "clampless/can.h"

#include "clampless/error.h"

#include <errno.h>
#include <fcntl.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

struct cl_can {
	int fd;
	bool af_can;
	struct cl_can_params p;
	struct can_filter filt[2];
	can_err_mask_t err_mask;
	bool have_counter;
	uint16_t last_counter;
	int64_t rt_off_ns, rt_off_at_ns; /* CLOCK_REALTIME - CLOCK_MONOTONIC, and when it was measured */
	struct cl_can_stats stats;
};

void cl_can_params_default(struct cl_can_params *p)
{
	memset(p, 0, sizeof *p);
	snprintf(p->ifname, sizeof p->ifname, "can0");
	p->position_id = CL_CAN_ID_POSITION;
	p->laser_cmd_id = CL_CAN_ID_LASER_CMD;
	p->laser_state_id = CL_CAN_ID_LASER_STATE;
	p->error_frames = true;
	p->position_scale_mm = 0.001;
}

int cl_can_params_from_config(const cl_config *cfg, const char *section, struct cl_can_params *p)
{
	static const char *const known[] = { "interface",      "position_id",  "laser_cmd_id",      "laser_state_id",
					     "extended_ids",   "error_frames", "position_scale_mm", NULL };
	int rc = cl_config_check_keys(cfg, section, known);
	if (rc < 0)
		return rc;
	char k[160];
	const char *ifname;
	snprintf(k, sizeof k, "%s.interface", section);
	if ((rc = cl_config_string(cfg, k, p->ifname, &ifname)) < 0)
		return rc;
	if (!ifname[0] || strlen(ifname) >= sizeof p->ifname)
		return cl_errorf(-CL_ERANGE, "%s: %s: interface name must be 1..%zu characters", cl_config_name(cfg), k,
				 sizeof p->ifname - 1);
	if (ifname != p->ifname)
		snprintf(p->ifname, sizeof p->ifname, "%s", ifname);
	snprintf(k, sizeof k, "%s.extended_ids", section);
	if ((rc = cl_config_bool(cfg, k, p->extended_ids, &p->extended_ids)) < 0)
		return rc;
	long long max_id = p->extended_ids ? CAN_EFF_MASK : CAN_SFF_MASK;
	static const char *const ids[3] = { "position_id", "laser_cmd_id", "laser_state_id" };
	uint32_t *dst[3] = { &p->position_id, &p->laser_cmd_id, &p->laser_state_id };
	for (int i = 0; i < 3; i++) {
		long long v;
		snprintf(k, sizeof k, "%s.%s", section, ids[i]);
		if ((rc = cl_config_int(cfg, k, *dst[i], 0, max_id, &v)) < 0)
			return rc;
		*dst[i] = (uint32_t)v;
	}
	snprintf(k, sizeof k, "%s.error_frames", section);
	if ((rc = cl_config_bool(cfg, k, p->error_frames, &p->error_frames)) < 0)
		return rc;
	snprintf(k, sizeof k, "%s.position_scale_mm", section);
	if ((rc = cl_config_double(cfg, k, p->position_scale_mm, 1e-9, 1e3, &p->position_scale_mm)) < 0)
		return rc;
	if (p->position_id == p->laser_state_id || p->position_id == p->laser_cmd_id ||
	    p->laser_cmd_id == p->laser_state_id)
		return cl_errorf(-CL_EINVAL, "%s: %s: position_id, laser_cmd_id and laser_state_id must differ",
				 cl_config_name(cfg), section);
	return 0;
}

/* --- codecs ---------------------------------------------------------------------------------------------- */

static uint32_t wire_id(uint32_t id, bool ext)
{
	return ext ? (id & CAN_EFF_MASK) | CAN_EFF_FLAG : id & CAN_SFF_MASK;
}

static void put_le32(uint8_t *b, uint32_t v)
{
	b[0] = (uint8_t)v, b[1] = (uint8_t)(v >> 8), b[2] = (uint8_t)(v >> 16), b[3] = (uint8_t)(v >> 24);
}

static uint32_t get_le32(const uint8_t *b)
{
	return (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 | (uint32_t)b[3] << 24;
}

void cl_can_encode_position(struct can_frame *f, uint32_t id, const struct cl_can_position *p)
{
	memset(f, 0, sizeof *f);
	f->can_id = id;
	f->len = 8;
	put_le32(f->data, (uint32_t)p->pos_um);
	f->data[4] = (uint8_t)p->counter;
	f->data[5] = (uint8_t)(p->counter >> 8);
	f->data[6] = p->flags;
}

int cl_can_decode_position(const struct can_frame *f, struct cl_can_position *out)
{
	if (f->can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG))
		return cl_errorf(-CL_EPROTO, "CAN position frame 0x%x: an error or remote frame", f->can_id);
	if (f->len != 8)
		return cl_errorf(-CL_EPROTO, "CAN position frame 0x%x: length %u, want 8", f->can_id, f->len);
	out->pos_um = (int32_t)get_le32(f->data);
	out->counter = (uint16_t)(f->data[4] | f->data[5] << 8);
	out->flags = f->data[6];
	return 0;
}

void cl_can_encode_laser(struct can_frame *f, uint32_t id, const struct cl_can_laser *l)
{
	memset(f, 0, sizeof *f);
	f->can_id = id;
	f->len = 3;
	f->data[0] = l->on ? 1 : 0;
	f->data[1] = l->power_pct;
	f->data[2] = l->fault;
}

int cl_can_decode_laser(const struct can_frame *f, struct cl_can_laser *out)
{
	if (f->can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG))
		return cl_errorf(-CL_EPROTO, "CAN laser frame 0x%x: an error or remote frame", f->can_id);
	if (f->len < 2 || f->len > 8)
		return cl_errorf(-CL_EPROTO, "CAN laser frame 0x%x: length %u, want 2..8", f->can_id, f->len);
	if (f->data[0] > 1 || f->data[1] > 100)
		return cl_errorf(-CL_EPROTO, "CAN laser frame 0x%x: on %u power %u%% out of range", f->can_id,
				 f->data[0], f->data[1]);
	out->on = f->data[0];
	out->power_pct = f->data[1];
	out->fault = f->len >= 3 ? f->data[2] : 0;
	return 0;
}

void cl_can_decode_error(const struct can_frame *f, struct cl_can_error *out)
{
	memset(out, 0, sizeof *out);
	out->class_mask = f->can_id & CAN_ERR_MASK;
	out->ctrl = f->data[1];
	out->prot = f->data[2];
	out->tx_errors = f->data[6];
	out->rx_errors = f->data[7];
	out->bus_off = out->class_mask & CAN_ERR_BUSOFF;
	out->restarted = out->class_mask & CAN_ERR_RESTARTED;
	if (out->class_mask & CAN_ERR_CRTL) {
		out->error_passive = out->ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE);
		out->warning = out->ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING);
	}
}

/* --- open ------------------------------------------------------------------------------------------------ */

static void make_filters(struct cl_can *c)
{
	uint32_t mask = (c->p.extended_ids ? CAN_EFF_MASK : CAN_SFF_MASK) | CAN_EFF_FLAG | CAN_RTR_FLAG;
	c->filt[0].can_id = wire_id(c->p.position_id, c->p.extended_ids);
	c->filt[0].can_mask = mask;
	c->filt[1].can_id = wire_id(c->p.laser_state_id, c->p.extended_ids);
	c->filt[1].can_mask = mask;
	c->err_mask = c->p.error_frames ? (CAN_ERR_TX_TIMEOUT | CAN_ERR_LOSTARB | CAN_ERR_CRTL | CAN_ERR_PROT |
					   CAN_ERR_TRX | CAN_ERR_ACK | CAN_ERR_BUSOFF | CAN_ERR_BUSERROR |
					   CAN_ERR_RESTARTED)
					: 0;
}

static int alloc_handle(const struct cl_can_params *p, struct cl_can **out)
{
	struct cl_can_params def;
	if (!p) {
		cl_can_params_default(&def);
		p = &def;
	}
	struct cl_can *c = calloc(1, sizeof *c);
	if (!c)
		return cl_errorf(-ENOMEM, "can: out of memory");
	c->fd = -1;
	c->p = *p;
	make_filters(c);
	*out = c;
	return 0;
}

int cl_can_open(const struct cl_can_params *p, cl_can **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "can_open: NULL out");
	*out = NULL;
	struct cl_can *c;
	int rc = alloc_handle(p, &c);
	if (rc < 0)
		return rc;
	c->af_can = true;
	c->fd = socket(PF_CAN, SOCK_RAW | SOCK_NONBLOCK | SOCK_CLOEXEC, CAN_RAW);
	if (c->fd < 0) {
		rc = -errno;
		cl_errorf(rc, "can %s: socket(AF_CAN, SOCK_RAW, CAN_RAW): %s%s", c->p.ifname, strerror(errno),
			  errno == EAFNOSUPPORT ? " (no SocketCAN in this kernel: modprobe can-raw, or vcan)" : "");
		goto err_free;
	}
	unsigned idx = if_nametoindex(c->p.ifname);
	if (!idx) {
		rc = cl_errorf(-ENODEV, "can %s: no such interface", c->p.ifname);
		goto err_close;
	}
	int one = 1;
	if (setsockopt(c->fd, SOL_CAN_RAW, CAN_RAW_FILTER, c->filt, sizeof c->filt) < 0 ||
	    setsockopt(c->fd, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &c->err_mask, sizeof c->err_mask) < 0 ||
	    setsockopt(c->fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one) < 0) {
		rc = cl_errorf(-errno, "can %s: setsockopt (filters, error mask, timestamps): %s", c->p.ifname,
			       strerror(errno));
		goto err_close;
	}
	struct sockaddr_can addr = { .can_family = AF_CAN, .can_ifindex = (int)idx };
	if (bind(c->fd, (struct sockaddr *)&addr, sizeof addr) < 0) {
		rc = cl_errorf(-errno, "can %s: bind: %s", c->p.ifname, strerror(errno));
		goto err_close;
	}
	*out = c;
	return 0;

err_close:
	close(c->fd);
err_free:
	free(c);
	return rc;
}

int cl_can_open_fd(int fd, const struct cl_can_params *p, cl_can **out)
{
	if (!out) {
		if (fd >= 0)
			close(fd);
		return cl_errorf(-CL_EINVAL, "can_open_fd: NULL out");
	}
	*out = NULL;
	if (fd < 0)
		return cl_errorf(-CL_EINVAL, "can_open_fd: bad fd %d", fd);
	int type = 0;
	socklen_t tl = sizeof type;
	if (getsockopt(fd, SOL_SOCKET, SO_TYPE, &type, &tl) < 0 || (type != SOCK_SEQPACKET && type != SOCK_DGRAM)) {
		close(fd);
		return cl_errorf(-CL_EINVAL, "can_open_fd: fd %d is not a datagram socket (one can_frame a message)", fd);
	}
	struct cl_can *c;
	int rc = alloc_handle(p, &c);
	if (rc < 0) {
		close(fd);
		return rc;
	}
	c->fd = fd;
	int fl = fcntl(fd, F_GETFL);
	int one = 1;
	if (fl < 0 || fcntl(fd, F_SETFL, fl | O_NONBLOCK) < 0) {
		rc = cl_errorf(-errno, "can_open_fd: O_NONBLOCK: %s", strerror(errno));
		close(fd);
		free(c);
		return rc;
	}
	setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof one); /* without it: stamped at read */
	*out = c;
	return 0;
}

void cl_can_close(cl_can *c)
{
	if (!c)
		return;
	if (c->fd >= 0)
		close(c->fd);
	free(c);
}

int cl_can_fd(const cl_can *c)
{
	return c ? c->fd : -1;
}

/* --- receive --------------------------------------------------------------------------------------------- */

static int64_t ts_ns(const struct timespec *t)
{
	return (int64_t)t->tv_sec * 1000000000 + t->tv_nsec;
}

/* CLOCK_REALTIME - CLOCK_MONOTONIC, for carrying the kernel's stamps over. Read between two monotonic readings,
 * best of three; a measurement is only taken when its bracket is tight or the kept one is a second old, so a
 * preemption between the clock reads (tens of us to ms on a loaded machine) never makes stamps jump back. */
static int64_t realtime_offset(struct cl_can *c, int64_t mono_now)
{
	int64_t best_b = INT64_MAX, off = 0;
	for (int i = 0; i < 3; i++) {
		struct timespec m1, r, m2;
		clock_gettime(CLOCK_MONOTONIC, &m1);
		clock_gettime(CLOCK_REALTIME, &r);
		clock_gettime(CLOCK_MONOTONIC, &m2);
		int64_t b = ts_ns(&m2) - ts_ns(&m1);
		if (b < best_b) {
			best_b = b;
			off = ts_ns(&r) - (ts_ns(&m1) + ts_ns(&m2)) / 2;
		}
	}
	if (c->rt_off_at_ns == 0 || best_b < 20000 || mono_now - c->rt_off_at_ns > 1000000000) {
		c->rt_off_ns = off;
		c->rt_off_at_ns = mono_now;
	}
	return c->rt_off_ns;
}

/* The kernel's rule (net/can/af_can.c): a frame passes a filter when (id & mask) == (filter id & mask). */
static bool passes(const struct cl_can *c, const struct can_frame *f)
{
	if (f->can_id & CAN_ERR_FLAG)
		return (f->can_id & c->err_mask & CAN_ERR_MASK) != 0;
	for (int i = 0; i < 2; i++)
		if ((f->can_id & c->filt[i].can_mask) == (c->filt[i].can_id & c->filt[i].can_mask))
			return true;
	return false;
}

int cl_can_recv(cl_can *c, struct cl_can_event *ev)
{
	if (!c || !ev)
		return cl_errorf(-CL_EINVAL, "can_recv: NULL argument");
	/* bounded: at most this many skipped frames a call, so a flood of foreign ids cannot hold the loop */
	for (int tries = 0; tries < 64; tries++) {
		struct can_frame f;
		union {
			char buf[CMSG_SPACE(sizeof(struct timespec)) + CMSG_SPACE(sizeof(uint32_t))];
			struct cmsghdr align;
		} ctl;
		struct iovec iov = { &f, sizeof f };
		struct msghdr msg = { .msg_iov = &iov, .msg_iovlen = 1, .msg_control = ctl.buf,
				      .msg_controllen = sizeof ctl.buf };
		ssize_t n = recvmsg(c->fd, &msg, MSG_DONTWAIT);
		if (n < 0) {
			if (errno == EAGAIN || errno == EWOULDBLOCK)
				return -CL_EEMPTY;
			if (errno == EINTR)
				continue;
			return cl_errorf(-errno, "can %s: recvmsg: %s", c->p.ifname, strerror(errno));
		}
		if (n == 0 && !c->af_can)
			return cl_errorf(-CL_EIO, "can seam: peer closed");
		if ((size_t)n != sizeof f || (msg.msg_flags & MSG_TRUNC)) {
			c->stats.malformed++;
			return cl_errorf(-CL_EPROTO, "can %s: message of %zd bytes, want %zu (a struct can_frame)",
					 c->p.ifname, n, sizeof f);
		}
		struct timespec mono;
		clock_gettime(CLOCK_MONOTONIC, &mono);
		memset(ev, 0, sizeof *ev);
		ev->host_ns = ts_ns(&mono);
		for (struct cmsghdr *cm = CMSG_FIRSTHDR(&msg); cm; cm = CMSG_NXTHDR(&msg, cm)) {
			if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS) {
				struct timespec k;
				memcpy(&k, CMSG_DATA(cm), sizeof k);
				/* the kernel stamps in CLOCK_REALTIME: carry it over by the clocks' offset */
				ev->host_ns = ts_ns(&k) - realtime_offset(c, ts_ns(&mono));
				ev->kernel_ts = true;
			}
		}
		if (f.len > CAN_MAX_DLEN) {
			c->stats.malformed++;
			return cl_errorf(-CL_EPROTO, "can %s: frame 0x%x with length %u > 8", c->p.ifname, f.can_id,
					 f.len);
		}
		if (!passes(c, &f)) {
			c->stats.filtered++;
			continue;
		}
		c->stats.frames++;
		ev->frame = f;
		if (f.can_id & CAN_ERR_FLAG) {
			ev->kind = CL_CAN_ERROR;
			cl_can_decode_error(&f, &ev->u.err);
			c->stats.errors++;
			if (ev->u.err.restarted)
				c->stats.bus_off = false;
			if (ev->u.err.bus_off) {
				c->stats.bus_off = true;
				c->stats.bus_off_events++;
				return cl_errorf(-CL_EIO, "can %s: controller bus-off (tx errors %u, rx errors %u)",
						 c->p.ifname, ev->u.err.tx_errors, ev->u.err.rx_errors);
			}
			return 0;
		}
		c->stats.bus_off = false; /* traffic again: the controller is back on the bus */
		uint32_t id = f.can_id & (c->p.extended_ids ? CAN_EFF_MASK : CAN_SFF_MASK);
		if (id == c->p.position_id) {
			int rc = cl_can_decode_position(&f, &ev->u.pos);
			if (rc < 0) {
				c->stats.malformed++;
				return rc;
			}
			ev->kind = CL_CAN_POSITION;
			if (c->have_counter) {
				uint16_t gap = (uint16_t)(ev->u.pos.counter - c->last_counter);
				ev->lost = gap > 0 && gap < 32768 ? gap - 1u : 0; /* a step back: the source restarted */
			}
			c->have_counter = true;
			c->last_counter = ev->u.pos.counter;
			c->stats.positions++;
			c->stats.lost += ev->lost;
			return 0;
		}
		if (id == c->p.laser_state_id) {
			int rc = cl_can_decode_laser(&f, &ev->u.laser);
			if (rc < 0) {
				c->stats.malformed++;
				return rc;
			}
			ev->kind = CL_CAN_LASER;
			c->stats.laser++;
			return 0;
		}
		ev->kind = CL_CAN_OTHER;
		c->stats.other++;
		return 0;
	}
	return -CL_EEMPTY;
}

int cl_can_wait(cl_can *c, int timeout_ms)
{
	if (!c)
		return cl_errorf(-CL_EINVAL, "can_wait: NULL handle");
	struct pollfd pf = { c->fd, POLLIN, 0 };
	int rc;
	do
		rc = poll(&pf, 1, timeout_ms);
	while (rc < 0 && errno == EINTR);
	if (rc < 0)
		return cl_errorf(-errno, "can %s: poll: %s", c->p.ifname, strerror(errno));
	if (rc == 0)
		return cl_errorf(-CL_ETIMEOUT, "can %s: nothing within %d ms", c->p.ifname, timeout_ms);
	return 0;
}

int cl_can_send(cl_can *c, const struct can_frame *f)
{
	if (!c || !f)
		return cl_errorf(-CL_EINVAL, "can_send: NULL argument");
	if (f->len > CAN_MAX_DLEN)
		return cl_errorf(-CL_EINVAL, "can_send: length %u > 8", f->len);
	if (c->stats.bus_off)
		return cl_errorf(-CL_EIO, "can %s: bus-off, not sending 0x%x", c->p.ifname, f->can_id);
	ssize_t n = send(c->fd, f, sizeof *f, MSG_DONTWAIT | MSG_NOSIGNAL);
	if (n < 0) {
		if (errno == EAGAIN || errno == ENOBUFS)
			return cl_errorf(-CL_EFULL, "can %s: transmit queue full, 0x%x dropped", c->p.ifname, f->can_id);
		return cl_errorf(-errno, "can %s: send 0x%x: %s", c->p.ifname, f->can_id, strerror(errno));
	}
	if ((size_t)n != sizeof *f)
		return cl_errorf(-CL_EIO, "can %s: short send of 0x%x", c->p.ifname, f->can_id);
	return 0;
}

int cl_can_laser_set(cl_can *c, bool on, int power_pct)
{
	if (!c)
		return cl_errorf(-CL_EINVAL, "can_laser_set: NULL handle");
	if (power_pct < 0 || power_pct > 100)
		return cl_errorf(-CL_ERANGE, "can_laser_set: power %d%% not in [0, 100]", power_pct);
	struct can_frame f;
	struct cl_can_laser l = { .on = on, .power_pct = (uint8_t)power_pct };
	cl_can_encode_laser(&f, wire_id(c->p.laser_cmd_id, c->p.extended_ids), &l);
	f.len = 2;
	return cl_can_send(c, &f);
}

void cl_can_get_stats(const cl_can *c, struct cl_can_stats *out)
{
	if (!out)
		return;
	if (!c)
		memset(out, 0, sizeof *out);
	else
		*out = c->stats;
}
