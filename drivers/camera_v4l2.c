/* V4L2 camera backend (UVC and other video capture devices): memory-mapped streaming.
 *
 * open: QUERYCAP (capture + streaming), S_FMT (size, GREY / Y10 / Y12 / Y16 / YUYV), S_PARM (frame rate),
 * controls. start: REQBUFS, QUERYBUF + mmap each buffer, QBUF all, STREAMON. next: poll, DQBUF, checks, the
 * timestamp (the driver's CLOCK_MONOTONIC one), conversion to 8 bits when needed. release: QBUF.
 *
 * Every device call goes through `struct cl_v4l2_sys` (camera.h): a function-pointer seam rather than
 * -Wl,--wrap because it is explicit in the code, works the same in static, shared and LTO builds, and cuts only
 * this driver's calls: a --wrap=ioctl would also catch every other module's ioctl linked into the same test.
 *
 * Errors on the acquisition path: EAGAIN (spurious wake-up) waits again; EIO (the driver's "temporary
 * problem", or a buffer flagged V4L2_BUF_FLAG_ERROR) drops the frame and counts it, and after 8 in a row
 * reports -CL_EIO; ENODEV (unplugged) reports -CL_EIO at once. A short buffer (bytesused below the image)
 * is dropped and counted. After -CL_EIO, stop() and start() reopen the device node. */
#include "camera_private.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <errno.h>
#include <fcntl.h>
#include <linux/videodev2.h>
#include <poll.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <unistd.h>

#define MAX_BUFFERS 32
#define EIO_LIMIT 8 /* consecutive EIO before the device counts as lost */

/* ---- the seam, by default the real calls ---- */

static int sys_open(const char *path, int flags)
{
	return open(path, flags);
}
static int sys_ioctl(int fd, unsigned long req, void *arg)
{
	return ioctl(fd, req, arg);
}
static void *sys_mmap(void *addr, size_t len, int prot, int flags, int fd, long off)
{
	return mmap(addr, len, prot, flags, fd, (off_t)off);
}
static int sys_poll(struct pollfd *fds, unsigned long n, int timeout)
{
	return poll(fds, (nfds_t)n, timeout);
}

static const struct cl_v4l2_sys libc_sys = {
	.open = sys_open, .close = close, .ioctl = sys_ioctl, .mmap = sys_mmap, .munmap = munmap, .poll = sys_poll,
};
static const struct cl_v4l2_sys *current_sys = &libc_sys;

void cl_camera_v4l2_set_sys(const struct cl_v4l2_sys *sys)
{
	current_sys = sys ? sys : &libc_sys;
}

/* ---- the camera ---- */

static const char *const format_names[] = { "GREY", "Y10", "Y12", "Y16", "YUYV", NULL };
static const uint32_t format_fourcc[] = { V4L2_PIX_FMT_GREY, V4L2_PIX_FMT_Y10, V4L2_PIX_FMT_Y12, V4L2_PIX_FMT_Y16,
					  V4L2_PIX_FMT_YUYV };
static const enum cl_pixfmt format_pix[] = { CL_PIX_MONO8, CL_PIX_MONO10, CL_PIX_MONO12, CL_PIX_MONO16, CL_PIX_YUYV };

struct vbuf {
	void *map;
	size_t length;
	uint8_t *conv; /* 8-bit image, when the format is not GREY */
	int queued;
};

struct cam_v4l2 {
	struct cl_camera base;
	const struct cl_v4l2_sys *sys;
	char device[256];
	int fd;
	int width, height, format; /* format: index in format_names */
	double fps, exposure_us, gain;  /* < 0: leave the device's own */
	int n_buffers;
	uint32_t bytesperline, sizeimage;
	struct vbuf bufs[MAX_BUFFERS];
	int n_bufs;
	int streaming;
	atomic_int lost;
	int eio_run;
	cl_frame_counter counter;
	_Atomic uint64_t complete, incomplete, lost_frames, timeouts, reopened, restarts;
};

static int xioctl(struct cam_v4l2 *v, unsigned long req, void *arg)
{
	int rc;
	do
		rc = v->sys->ioctl(v->fd, req, arg);
	while (rc < 0 && errno == EINTR);
	if (rc < 0 && errno == ENODEV)
		atomic_store(&v->lost, 1);
	return rc;
}

static int fail(struct cam_v4l2 *v, const char *what)
{
	int e = errno;
	return cl_errorf(e == ENODEV ? -CL_EIO : -e, "camera v4l2 %s: %s: %s", v->device, what, strerror(e));
}

static int set_control(struct cam_v4l2 *v, uint32_t id, const char *what, double value, int32_t *applied)
{
	struct v4l2_queryctrl q = { .id = id };
	if (xioctl(v, VIDIOC_QUERYCTRL, &q) < 0 || (q.flags & V4L2_CTRL_FLAG_DISABLED)) {
		if (errno == ENODEV)
			return fail(v, what);
		return cl_errorf(-CL_EUNSUPPORTED, "camera v4l2 %s: the device has no %s control", v->device, what);
	}
	double r = value < 0 ? value - 0.5 : value + 0.5;
	if (r < q.minimum || r > (double)q.maximum + 0.5)
		return cl_errorf(-CL_ERANGE, "camera v4l2 %s: %s %g outside the device's [%d, %d]", v->device, what, value,
				 q.minimum, q.maximum);
	struct v4l2_control c = { .id = id, .value = (int32_t)r };
	if (xioctl(v, VIDIOC_S_CTRL, &c) < 0)
		return fail(v, what);
	if (applied)
		*applied = c.value;
	return 0;
}

static int set_exposure(struct cam_v4l2 *v, double us)
{
	struct v4l2_control manual = { .id = V4L2_CID_EXPOSURE_AUTO, .value = V4L2_EXPOSURE_MANUAL };
	(void)xioctl(v, VIDIOC_S_CTRL, &manual); /* a device without auto exposure refuses: fine */
	/* V4L2_CID_EXPOSURE_ABSOLUTE counts 100 us units (V4L2 camera control reference) */
	int rc = set_control(v, V4L2_CID_EXPOSURE_ABSOLUTE, "exposure", us / 100.0, NULL);
	if (rc == 0)
		v->exposure_us = us;
	return rc;
}

static int set_fps(struct cam_v4l2 *v, double fps)
{
	struct v4l2_streamparm p = { .type = V4L2_BUF_TYPE_VIDEO_CAPTURE };
	if (xioctl(v, VIDIOC_G_PARM, &p) < 0)
		return fail(v, "G_PARM");
	if (!(p.parm.capture.capability & V4L2_CAP_TIMEPERFRAME))
		return cl_errorf(-CL_EUNSUPPORTED, "camera v4l2 %s: the device has no frame rate control", v->device);
	p.parm.capture.timeperframe.numerator = 1000;
	p.parm.capture.timeperframe.denominator = (uint32_t)(fps * 1000.0 + 0.5);
	if (xioctl(v, VIDIOC_S_PARM, &p) < 0)
		return fail(v, "S_PARM (frame rate)");
	const struct v4l2_fract *t = &p.parm.capture.timeperframe;
	double got = t->numerator ? (double)t->denominator / t->numerator : 0;
	if (got < fps * 0.99 || got > fps * 1.01)
		return cl_errorf(-CL_ERANGE, "camera v4l2 %s: asked %g fps, the device gives %g", v->device, fps, got);
	v->fps = fps;
	return 0;
}

static void close_fd(struct cam_v4l2 *v)
{
	if (v->fd >= 0)
		v->sys->close(v->fd);
	v->fd = -1;
}

/* Open the node and apply the format, frame rate and controls. */
static int connect_device(struct cam_v4l2 *v)
{
	v->fd = v->sys->open(v->device, O_RDWR | O_NONBLOCK | O_CLOEXEC);
	if (v->fd < 0) {
		int e = errno;
		return cl_errorf(e == ENOENT || e == ENODEV || e == ENXIO ? -CL_ENOTFOUND : -e, "camera v4l2 %s: open: %s",
				 v->device, strerror(e));
	}
	atomic_store(&v->lost, 0);
	v->eio_run = 0;
	int rc;
	struct v4l2_capability cap;
	memset(&cap, 0, sizeof cap);
	if (xioctl(v, VIDIOC_QUERYCAP, &cap) < 0) {
		rc = errno == ENOTTY ? cl_errorf(-CL_EUNSUPPORTED, "camera v4l2 %s: not a V4L2 device", v->device)
				     : fail(v, "QUERYCAP");
		goto err;
	}
	uint32_t caps = (cap.capabilities & V4L2_CAP_DEVICE_CAPS) ? cap.device_caps : cap.capabilities;
	if (!(caps & V4L2_CAP_VIDEO_CAPTURE) || !(caps & V4L2_CAP_STREAMING)) {
		rc = cl_errorf(-CL_EUNSUPPORTED, "camera v4l2 %s (%.32s): no video capture with streaming I/O", v->device,
			       (const char *)cap.card);
		goto err;
	}
	struct v4l2_format f;
	memset(&f, 0, sizeof f);
	f.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
	f.fmt.pix.width = (uint32_t)v->width;
	f.fmt.pix.height = (uint32_t)v->height;
	f.fmt.pix.pixelformat = format_fourcc[v->format];
	f.fmt.pix.field = V4L2_FIELD_NONE;
	if (xioctl(v, VIDIOC_S_FMT, &f) < 0) {
		rc = fail(v, "S_FMT");
		goto err;
	}
	/* the driver adjusts what it cannot do: say what it gave */
	if (f.fmt.pix.width != (uint32_t)v->width || f.fmt.pix.height != (uint32_t)v->height ||
	    f.fmt.pix.pixelformat != format_fourcc[v->format]) {
		uint32_t fc = f.fmt.pix.pixelformat;
		rc = cl_errorf(-CL_ERANGE, "camera v4l2 %s: asked %dx%d %s, the device gives %ux%u %c%c%c%c", v->device,
			       v->width, v->height, format_names[v->format], f.fmt.pix.width, f.fmt.pix.height,
			       (char)(fc & 0xff), (char)(fc >> 8 & 0xff), (char)(fc >> 16 & 0xff), (char)(fc >> 24));
		goto err;
	}
	size_t row = cl_pixfmt_row_bytes(format_pix[v->format], (uint32_t)v->width);
	v->bytesperline = f.fmt.pix.bytesperline ? f.fmt.pix.bytesperline : (uint32_t)row;
	if (v->bytesperline < row) {
		rc = cl_errorf(-CL_EPROTO, "camera v4l2 %s: bytesperline %u < %zu", v->device, v->bytesperline, row);
		goto err;
	}
	v->sizeimage = (uint32_t)((size_t)(v->height - 1) * v->bytesperline + row);
	if (v->fps > 0 && (rc = set_fps(v, v->fps)) < 0)
		goto err;
	if (v->exposure_us > 0 && (rc = set_exposure(v, v->exposure_us)) < 0)
		goto err;
	if (v->gain >= 0 && (rc = set_control(v, V4L2_CID_GAIN, "gain", v->gain, NULL)) < 0)
		goto err;
	return 0;
err:
	close_fd(v);
	return rc;
}

static int v4l2_open(const cl_config *cfg, const char *sec, cl_camera **out)
{
	static const char *const known[] = { "backend", "device", "width", "height", "pixel_format", "fps",
					     "exposure_us", "gain", "buffers", NULL };
	int rc = cl_config_check_keys(cfg, sec, known);
	if (rc < 0)
		return rc;
	struct cam_v4l2 *v = calloc(1, sizeof *v);
	if (!v)
		return cl_errorf(-ENOMEM, "camera v4l2: out of memory");
	v->fd = -1;
	v->sys = current_sys;
	char k[160];
#define KEY(name) (snprintf(k, sizeof k, "%s%s%s", sec, *sec ? "." : "", name), k)
	const char *str;
	long long n;
	if ((rc = cl_config_string(cfg, KEY("device"), "/dev/video0", &str)) < 0)
		goto err;
	if (!*str || strlen(str) >= sizeof v->device) {
		rc = cl_errorf(-CL_ERANGE, "%s: %s: expected a device path", cl_config_name(cfg), k);
		goto err;
	}
	snprintf(v->device, sizeof v->device, "%s", str);
	if ((rc = cl_config_int(cfg, KEY("width"), 1600, 1, 16384, &n)) < 0)
		goto err;
	v->width = (int)n;
	if ((rc = cl_config_int(cfg, KEY("height"), 1200, 1, 16384, &n)) < 0)
		goto err;
	v->height = (int)n;
	if ((rc = cl_config_int(cfg, KEY("buffers"), 4, 2, MAX_BUFFERS, &n)) < 0)
		goto err;
	v->n_buffers = (int)n;
	if ((rc = cl_config_enum(cfg, KEY("pixel_format"), format_names, 0, &v->format)) < 0)
		goto err;
	if ((rc = cl_config_double(cfg, KEY("fps"), -1, 0.1, 10000, &v->fps)) < 0 ||
	    (rc = cl_config_double(cfg, KEY("exposure_us"), -1, 1, 1e8, &v->exposure_us)) < 0 ||
	    (rc = cl_config_double(cfg, KEY("gain"), -1, 0, 1e6, &v->gain)) < 0)
		goto err;
#undef KEY
	if ((rc = connect_device(v)) < 0)
		goto err;
	cl_info("camera v4l2 %s: %dx%d %s, %u bytes a row", v->device, v->width, v->height, format_names[v->format],
		v->bytesperline);
	*out = &v->base;
	return 0;
err:
	free(v);
	return rc;
}

static void unmap_all(struct cam_v4l2 *v)
{
	for (int i = 0; i < v->n_bufs; i++) {
		if (v->bufs[i].map && v->bufs[i].map != MAP_FAILED)
			v->sys->munmap(v->bufs[i].map, v->bufs[i].length);
		free(v->bufs[i].conv);
		memset(&v->bufs[i], 0, sizeof v->bufs[i]);
	}
	v->n_bufs = 0;
}

static int v4l2_stop(cl_camera *cam);

static int v4l2_start(cl_camera *cam)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	int rc;
	if (atomic_load(&v->lost) || v->fd < 0) {
		close_fd(v);
		if ((rc = connect_device(v)) < 0)
			return rc;
		atomic_fetch_add(&v->reopened, 1);
		cl_notice("camera v4l2 %s: reopened", v->device);
	}
	struct v4l2_requestbuffers req = { .count = (uint32_t)v->n_buffers, .type = V4L2_BUF_TYPE_VIDEO_CAPTURE,
					   .memory = V4L2_MEMORY_MMAP };
	if (xioctl(v, VIDIOC_REQBUFS, &req) < 0)
		return fail(v, "REQBUFS");
	if (req.count < 2 || req.count > MAX_BUFFERS) {
		rc = cl_errorf(-CL_EPROTO, "camera v4l2 %s: REQBUFS gave %u buffers (need 2..%d)", v->device, req.count,
			       MAX_BUFFERS);
		goto err;
	}
	for (uint32_t i = 0; i < req.count; i++) {
		struct v4l2_buffer b = { .index = i, .type = V4L2_BUF_TYPE_VIDEO_CAPTURE, .memory = V4L2_MEMORY_MMAP };
		if (xioctl(v, VIDIOC_QUERYBUF, &b) < 0) {
			rc = fail(v, "QUERYBUF");
			goto err;
		}
		struct vbuf *vb = &v->bufs[i];
		v->n_bufs = (int)i + 1;
		if (b.length < v->sizeimage) {
			rc = cl_errorf(-CL_EPROTO, "camera v4l2 %s: buffer %u holds %u bytes, an image is %u", v->device, i,
				       b.length, v->sizeimage);
			goto err;
		}
		vb->length = b.length;
		vb->map = v->sys->mmap(NULL, b.length, PROT_READ | PROT_WRITE, MAP_SHARED, v->fd, (long)b.m.offset);
		if (vb->map == MAP_FAILED) {
			vb->map = NULL;
			rc = fail(v, "mmap");
			goto err;
		}
		if (v->format != 0 && !(vb->conv = malloc((size_t)v->width * v->height))) {
			rc = cl_errorf(-ENOMEM, "camera v4l2 %s: out of memory", v->device);
			goto err;
		}
	}
	for (int i = 0; i < v->n_bufs; i++) {
		struct v4l2_buffer b = { .index = (uint32_t)i, .type = V4L2_BUF_TYPE_VIDEO_CAPTURE,
					 .memory = V4L2_MEMORY_MMAP };
		if (xioctl(v, VIDIOC_QBUF, &b) < 0) {
			rc = fail(v, "QBUF");
			goto err;
		}
		v->bufs[i].queued = 1;
	}
	int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
	if (xioctl(v, VIDIOC_STREAMON, &type) < 0) {
		rc = fail(v, "STREAMON");
		goto err;
	}
	v->streaming = 1;
	memset(&v->counter, 0, sizeof v->counter);
	return 0;
err:
	v4l2_stop(cam);
	return rc;
}

static void requeue(struct cam_v4l2 *v, uint32_t index)
{
	struct v4l2_buffer b = { .index = index, .type = V4L2_BUF_TYPE_VIDEO_CAPTURE, .memory = V4L2_MEMORY_MMAP };
	if (xioctl(v, VIDIOC_QBUF, &b) == 0)
		v->bufs[index].queued = 1;
}

static int v4l2_next(cl_camera *cam, cl_frame *out, int timeout_ms)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	int64_t deadline = cl_camera_now_ns() + (int64_t)timeout_ms * 1000000;
	for (;;) {
		if (atomic_load_explicit(&v->lost, memory_order_relaxed))
			return cl_errorf(-CL_EIO, "camera v4l2 %s: device lost", v->device);
		int64_t left = deadline - cl_camera_now_ns();
		if (left <= 0) {
			atomic_fetch_add_explicit(&v->timeouts, 1, memory_order_relaxed);
			return -CL_ETIMEOUT;
		}
		int queued = 0;
		for (int i = 0; i < v->n_bufs; i++)
			queued += v->bufs[i].queued;
		if (!queued)
			return cl_errorf(-CL_ESTATE, "camera v4l2 %s: all %d buffers are held: release frames", v->device,
					 v->n_bufs);
		struct pollfd p = { .fd = v->fd, .events = POLLIN };
		int n = v->sys->poll(&p, 1, (int)((left + 999999) / 1000000));
		if (n < 0) {
			if (errno == EINTR)
				continue;
			return cl_errorf(-CL_EIO, "camera v4l2 %s: poll: %s", v->device, strerror(errno));
		}
		if (n == 0)
			continue; /* the deadline check above says timeout */
		struct v4l2_buffer b = { .type = V4L2_BUF_TYPE_VIDEO_CAPTURE, .memory = V4L2_MEMORY_MMAP };
		if (xioctl(v, VIDIOC_DQBUF, &b) < 0) {
			int e = errno;
			if (e == EAGAIN && !(p.revents & (POLLERR | POLLHUP | POLLNVAL)))
				continue;
			if (e == EAGAIN) {
				atomic_store(&v->lost, 1); /* drivers signal a disconnect with POLLERR | POLLHUP */
				return cl_errorf(-CL_EIO, "camera v4l2 %s: poll reports an error, nothing to dequeue",
						 v->device);
			}
			if (e == EIO && ++v->eio_run < EIO_LIMIT) {
				atomic_fetch_add_explicit(&v->incomplete, 1, memory_order_relaxed);
				continue;
			}
			if (e != ENODEV && e != EIO)
				return cl_errorf(-CL_EIO, "camera v4l2 %s: DQBUF: %s", v->device, strerror(e));
			atomic_store(&v->lost, 1);
			return cl_errorf(-CL_EIO, "camera v4l2 %s: DQBUF: %s", v->device,
					 e == EIO ? "I/O error, 8 times in a row" : strerror(e));
		}
		v->eio_run = 0;
		if (b.index >= (uint32_t)v->n_bufs) {
			atomic_fetch_add_explicit(&v->incomplete, 1, memory_order_relaxed);
			continue; /* not ours: the driver broke the protocol; nothing to give back */
		}
		v->bufs[b.index].queued = 0;
		int64_t gap = 0;
		const uint64_t restarts = v->counter.restarts;
		uint64_t id = cl_frame_counter_next(&v->counter, b.sequence, 32, 0, &gap);
		if (v->counter.restarts != restarts)
			atomic_fetch_add_explicit(&v->restarts, 1, memory_order_relaxed);
		if (gap)
			atomic_fetch_add_explicit(&v->lost_frames, (uint64_t)gap, memory_order_relaxed);
		if ((b.flags & V4L2_BUF_FLAG_ERROR) || b.bytesused < v->sizeimage) {
			atomic_fetch_add_explicit(&v->incomplete, 1, memory_order_relaxed);
			requeue(v, b.index);
			continue;
		}
		struct vbuf *vb = &v->bufs[b.index];
		enum cl_pixfmt pf = format_pix[v->format];
		if (pf == CL_PIX_MONO8) {
			out->data = vb->map;
			out->stride = v->bytesperline;
		} else {
			cl_pixfmt_to_mono8(pf, vb->map, b.bytesused, v->bytesperline, (uint32_t)v->width,
					   (uint32_t)v->height, vb->conv, (size_t)v->width);
			out->data = vb->conv;
			out->stride = (size_t)v->width;
		}
		int64_t t = (int64_t)b.timestamp.tv_sec * 1000000000 + (int64_t)b.timestamp.tv_usec * 1000;
		if ((b.flags & V4L2_BUF_FLAG_TIMESTAMP_MASK) != V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC)
			t = cl_camera_now_ns(); /* no usable driver timestamp: the time it was dequeued */
		else if ((b.flags & V4L2_BUF_FLAG_TSTAMP_SRC_MASK) == V4L2_BUF_FLAG_TSTAMP_SRC_EOF && v->exposure_us > 0)
			t -= (int64_t)(v->exposure_us * 1000.0); /* end of frame: back to the start of exposure */
		out->t_ns = t;
		out->width = (uint32_t)v->width;
		out->height = (uint32_t)v->height;
		out->format = pf;
		out->frame_id = id;
		out->buffer = b.index;
		atomic_fetch_add_explicit(&v->complete, 1, memory_order_relaxed);
		return 0;
	}
}

static void v4l2_release(cl_camera *cam, const cl_frame *f)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	if (f->buffer < (uint32_t)v->n_bufs && !v->bufs[f->buffer].queued && v->streaming)
		requeue(v, f->buffer);
}

static int v4l2_stop(cl_camera *cam)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	int rc = 0;
	if (v->fd >= 0 && !atomic_load(&v->lost)) {
		int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
		if (v->streaming && xioctl(v, VIDIOC_STREAMOFF, &type) < 0)
			rc = fail(v, "STREAMOFF");
	}
	v->streaming = 0;
	unmap_all(v);
	if (v->fd >= 0 && !atomic_load(&v->lost)) {
		struct v4l2_requestbuffers req = { .count = 0, .type = V4L2_BUF_TYPE_VIDEO_CAPTURE,
						   .memory = V4L2_MEMORY_MMAP };
		(void)xioctl(v, VIDIOC_REQBUFS, &req); /* frees the driver's buffers; old drivers refuse 0 */
	}
	return rc;
}

static void v4l2_close(cl_camera *cam)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	if (v->n_bufs)
		v4l2_stop(cam);
	close_fd(v);
	free(v);
}

static int v4l2_control(cl_camera *cam, enum cl_camera_control what, double value)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	if (v->fd < 0 || atomic_load(&v->lost))
		return cl_errorf(-CL_EIO, "camera v4l2 %s: device lost", v->device);
	switch (what) {
	case CL_CAMERA_EXPOSURE_US:
		return set_exposure(v, value);
	case CL_CAMERA_GAIN_DB: {
		int rc = set_control(v, V4L2_CID_GAIN, "gain", value, NULL);
		if (rc == 0)
			v->gain = value;
		return rc;
	}
	case CL_CAMERA_FPS:
		return set_fps(v, value);
	case CL_CAMERA_TRIGGER:
		if (value == CL_TRIGGER_FREERUN)
			return 0; /* V4L2 capture is always free-running */
		return cl_errorf(-CL_EUNSUPPORTED, "camera v4l2 %s: V4L2 has no trigger modes", v->device);
	case CL_CAMERA_SOFTWARE_TRIGGER:
		return cl_errorf(-CL_EUNSUPPORTED, "camera v4l2 %s: V4L2 has no software trigger", v->device);
	}
	return cl_errorf(-CL_EUNSUPPORTED, "camera v4l2: unknown control %d", (int)what);
}

static void v4l2_stats(const cl_camera *cam, cl_camera_stats *out)
{
	struct cam_v4l2 *v = (struct cam_v4l2 *)cam;
	out->complete = atomic_load_explicit(&v->complete, memory_order_relaxed);
	out->incomplete = atomic_load_explicit(&v->incomplete, memory_order_relaxed);
	out->lost = atomic_load_explicit(&v->lost_frames, memory_order_relaxed);
	out->timeouts = atomic_load_explicit(&v->timeouts, memory_order_relaxed);
	out->reopened = atomic_load_explicit(&v->reopened, memory_order_relaxed);
	out->restarts = atomic_load_explicit(&v->restarts, memory_order_relaxed);
}

const struct cl_camera_ops cl_camera_v4l2_ops = {
	.name = "v4l2",
	.open = v4l2_open,
	.start = v4l2_start,
	.next = v4l2_next,
	.release = v4l2_release,
	.stop = v4l2_stop,
	.close = v4l2_close,
	.control = v4l2_control,
	.stats = v4l2_stats,
};
