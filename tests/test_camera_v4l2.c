/* The V4L2 backend against a fake video device behind its system-call seam (cl_camera_v4l2_set_sys), and the
 * camera helpers every backend shares: pixel conversion, the camera-clock mapping, frame id unwrapping.
 *
 * The fake device implements the mmap streaming protocol (REQBUFS, QUERYBUF, mmap, QBUF, DQBUF, STREAMON/OFF,
 * poll) with a queue of buffers the driver hands in and a queue of filled buffers it hands back, and can be
 * told to fail: EAGAIN, EIO, ENODEV (unplugged), a short buffer, a buffer flagged as an error, dropped
 * sequence numbers. malloc/calloc/realloc are wrapped (-Wl,--wrap) to prove that next() and release() never
 * allocate. */
#include "clampless/camera.h"
#include "clampless/config.h"
#include "clampless/error.h"

#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <errno.h>
#include <linux/videodev2.h>
#include <math.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

/* ---- allocation counting ---- */

void *__real_malloc(size_t n);
void *__real_calloc(size_t n, size_t m);
void *__real_realloc(void *p, size_t n);
static int counting, allocs;
void *__wrap_malloc(size_t n)
{
	allocs += counting;
	return __real_malloc(n);
}
void *__wrap_calloc(size_t n, size_t m)
{
	allocs += counting;
	return __real_calloc(n, m);
}
void *__wrap_realloc(void *p, size_t n)
{
	allocs += counting;
	return __real_realloc(p, n);
}

/* ---- the fake device ---- */

#define FAKE_FD 42
#define FAKE_MAXBUF 8
#define PAD 32 /* bytes of padding at the end of each row: stride != width */

enum { B_USER, B_QUEUED, B_DONE };

static struct fake {
	int present;  /* the node exists */
	int unplugged; /* every call fails ENODEV */
	int is_open;
	int capture;  /* claims video capture + streaming */
	uint32_t max_width;
	uint32_t width, height, fourcc, bytesperline, sizeimage;
	int streaming;
	int n;
	struct {
		uint8_t *mem;
		size_t len;
		int state;
		uint32_t bytesused, flags, seq;
		struct timeval ts;
	} b[FAKE_MAXBUF];
	int queued[FAKE_MAXBUF], nq; /* FIFO of queued buffers */
	int done[FAKE_MAXBUF], nd;   /* FIFO of filled buffers */
	uint32_t seq;
	int auto_produce; /* poll fills the next queued buffer, like a camera that always has a frame */
	int eagain, eio;  /* the next DQBUFs fail so, this many times */
	int short_next, error_next;
	uint32_t fps_num, fps_den;
	int exposure_abs, exposure_auto, gain;
	int maps, unmaps, opens, closes;
	int64_t last_ts_ns;
} fk;

static int64_t now_ns(void)
{
	struct timespec t;
	clock_gettime(CLOCK_MONOTONIC, &t);
	return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

static uint8_t pat(uint32_t k, uint32_t x, uint32_t y)
{
	return (uint8_t)((x + 5 * y + 11 * k) % 253);
}

static size_t bpp_row(uint32_t fourcc, uint32_t w)
{
	return fourcc == V4L2_PIX_FMT_GREY ? w : 2 * (size_t)w;
}

/* Fill the oldest queued buffer with frame `seq`'s pattern in the device's format. */
static int produce(void)
{
	if (!fk.streaming || fk.nq == 0)
		return -1;
	int i = fk.queued[0];
	memmove(fk.queued, fk.queued + 1, (size_t)--fk.nq * sizeof(int));
	uint8_t *m = fk.b[i].mem;
	uint32_t k = fk.seq;
	for (uint32_t y = 0; y < fk.height; y++) {
		uint8_t *r = m + (size_t)y * fk.bytesperline;
		for (uint32_t x = 0; x < fk.width; x++) {
			uint8_t v = pat(k, x, y);
			switch (fk.fourcc) {
			case V4L2_PIX_FMT_GREY:
				r[x] = v;
				break;
			case V4L2_PIX_FMT_Y16:
				r[2 * x] = (uint8_t)(x * 7); /* low byte: dropped by the conversion */
				r[2 * x + 1] = v;
				break;
			case V4L2_PIX_FMT_Y10: {
				unsigned w = (unsigned)v << 2 | (x & 3);
				r[2 * x] = (uint8_t)w;
				r[2 * x + 1] = (uint8_t)(w >> 8);
				break;
			}
			case V4L2_PIX_FMT_YUYV:
				r[2 * x] = v;
				r[2 * x + 1] = (uint8_t)(128 + (x & 1)); /* chroma */
				break;
			}
		}
	}
	fk.b[i].bytesused = fk.short_next ? fk.sizeimage / 2 : fk.sizeimage;
	fk.b[i].flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_SOE |
			(fk.error_next ? V4L2_BUF_FLAG_ERROR : 0);
	fk.short_next = fk.error_next = 0;
	fk.b[i].seq = fk.seq++;
	int64_t t = now_ns() - 2000000; /* exposed 2 ms ago */
	fk.last_ts_ns = t - t % 1000;
	fk.b[i].ts.tv_sec = t / 1000000000;
	fk.b[i].ts.tv_usec = (t % 1000000000) / 1000;
	fk.b[i].state = B_DONE;
	fk.done[fk.nd++] = i;
	return i;
}

static void fake_reset(void)
{
	for (int i = 0; i < FAKE_MAXBUF; i++)
		free(fk.b[i].mem);
	memset(&fk, 0, sizeof fk);
	fk.present = 1;
	fk.capture = 1;
	fk.max_width = 4096;
	fk.fps_num = 1;
	fk.fps_den = 30;
	fk.exposure_auto = V4L2_EXPOSURE_APERTURE_PRIORITY;
}

static int f_open(const char *path, int flags)
{
	(void)flags;
	if (strcmp(path, "/dev/video7") != 0 || !fk.present) {
		errno = ENOENT;
		return -1;
	}
	if (fk.is_open) {
		errno = EBUSY;
		return -1;
	}
	fk.is_open = 1;
	fk.unplugged = 0;
	fk.streaming = 0; /* a fresh open of a (re)plugged device */
	fk.opens++;
	return FAKE_FD;
}

static int f_close(int fd)
{
	if (fd != FAKE_FD || !fk.is_open) {
		errno = EBADF;
		return -1;
	}
	fk.is_open = 0;
	fk.streaming = 0;
	fk.closes++;
	return 0;
}

static void free_bufs(void)
{
	for (int i = 0; i < fk.n; i++) {
		free(fk.b[i].mem);
		fk.b[i].mem = NULL;
	}
	fk.n = fk.nq = fk.nd = 0;
}

static int f_ioctl(int fd, unsigned long req, void *arg)
{
	if (fd != FAKE_FD || !fk.is_open) {
		errno = EBADF;
		return -1;
	}
	if (fk.unplugged) {
		errno = ENODEV;
		return -1;
	}
	switch (req) {
	case VIDIOC_QUERYCAP: {
		struct v4l2_capability *c = arg;
		memset(c, 0, sizeof *c);
		snprintf((char *)c->card, sizeof c->card, "fake");
		c->device_caps = fk.capture ? V4L2_CAP_VIDEO_CAPTURE | V4L2_CAP_STREAMING : V4L2_CAP_VIDEO_OUTPUT;
		c->capabilities = c->device_caps | V4L2_CAP_DEVICE_CAPS;
		return 0;
	}
	case VIDIOC_S_FMT: {
		struct v4l2_format *f = arg;
		if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || fk.n) {
			errno = fk.n ? EBUSY : EINVAL;
			return -1;
		}
		uint32_t fc = f->fmt.pix.pixelformat;
		if (fc != V4L2_PIX_FMT_GREY && fc != V4L2_PIX_FMT_Y16 && fc != V4L2_PIX_FMT_Y10 && fc != V4L2_PIX_FMT_YUYV)
			fc = V4L2_PIX_FMT_YUYV; /* what drivers do: adjust, not refuse */
		fk.fourcc = f->fmt.pix.pixelformat = fc;
		fk.width = f->fmt.pix.width = f->fmt.pix.width > fk.max_width ? fk.max_width : f->fmt.pix.width;
		fk.height = f->fmt.pix.height;
		fk.bytesperline = f->fmt.pix.bytesperline = (uint32_t)bpp_row(fc, fk.width) + PAD;
		fk.sizeimage = f->fmt.pix.sizeimage = fk.bytesperline * fk.height;
		return 0;
	}
	case VIDIOC_G_PARM:
	case VIDIOC_S_PARM: {
		struct v4l2_streamparm *p = arg;
		if (req == VIDIOC_S_PARM) {
			fk.fps_num = p->parm.capture.timeperframe.numerator;
			fk.fps_den = p->parm.capture.timeperframe.denominator;
		}
		memset(&p->parm, 0, sizeof p->parm);
		p->parm.capture.capability = V4L2_CAP_TIMEPERFRAME;
		p->parm.capture.timeperframe.numerator = fk.fps_num;
		p->parm.capture.timeperframe.denominator = fk.fps_den;
		return 0;
	}
	case VIDIOC_QUERYCTRL: {
		struct v4l2_queryctrl *q = arg;
		if (q->id == V4L2_CID_EXPOSURE_ABSOLUTE) {
			q->minimum = 1;
			q->maximum = 10000;
		} else if (q->id == V4L2_CID_GAIN) {
			q->minimum = 0;
			q->maximum = 100;
		} else {
			errno = EINVAL;
			return -1;
		}
		q->flags = 0;
		return 0;
	}
	case VIDIOC_S_CTRL: {
		struct v4l2_control *c = arg;
		if (c->id == V4L2_CID_EXPOSURE_ABSOLUTE)
			fk.exposure_abs = c->value;
		else if (c->id == V4L2_CID_EXPOSURE_AUTO)
			fk.exposure_auto = c->value;
		else if (c->id == V4L2_CID_GAIN)
			fk.gain = c->value;
		else {
			errno = EINVAL;
			return -1;
		}
		return 0;
	}
	case VIDIOC_REQBUFS: {
		struct v4l2_requestbuffers *r = arg;
		if (r->memory != V4L2_MEMORY_MMAP || fk.streaming) {
			errno = fk.streaming ? EBUSY : EINVAL;
			return -1;
		}
		free_bufs();
		if (r->count > FAKE_MAXBUF)
			r->count = FAKE_MAXBUF;
		fk.n = (int)r->count;
		for (int i = 0; i < fk.n; i++) {
			fk.b[i].len = fk.sizeimage;
			fk.b[i].mem = calloc(1, fk.sizeimage);
			fk.b[i].state = B_USER;
		}
		return 0;
	}
	case VIDIOC_QUERYBUF: {
		struct v4l2_buffer *b = arg;
		if (b->index >= (uint32_t)fk.n) {
			errno = EINVAL;
			return -1;
		}
		b->length = (uint32_t)fk.b[b->index].len;
		b->m.offset = b->index * 0x100000u;
		return 0;
	}
	case VIDIOC_QBUF: {
		struct v4l2_buffer *b = arg;
		if (b->index >= (uint32_t)fk.n || fk.b[b->index].state != B_USER) {
			errno = EINVAL;
			return -1;
		}
		fk.b[b->index].state = B_QUEUED;
		fk.queued[fk.nq++] = (int)b->index;
		return 0;
	}
	case VIDIOC_DQBUF: {
		struct v4l2_buffer *b = arg;
		if (fk.eagain) {
			fk.eagain--;
			errno = EAGAIN;
			return -1;
		}
		if (fk.eio) {
			fk.eio--;
			errno = EIO;
			return -1;
		}
		if (!fk.streaming || fk.nd == 0) {
			errno = fk.streaming ? EAGAIN : EINVAL;
			return -1;
		}
		int i = fk.done[0];
		memmove(fk.done, fk.done + 1, (size_t)--fk.nd * sizeof(int));
		fk.b[i].state = B_USER;
		b->index = (uint32_t)i;
		b->bytesused = fk.b[i].bytesused;
		b->flags = fk.b[i].flags;
		b->sequence = fk.b[i].seq;
		b->timestamp = fk.b[i].ts;
		b->field = V4L2_FIELD_NONE;
		return 0;
	}
	case VIDIOC_STREAMON:
		fk.streaming = 1;
		return 0;
	case VIDIOC_STREAMOFF:
		fk.streaming = 0;
		for (int i = 0; i < fk.n; i++)
			fk.b[i].state = B_USER;
		fk.nq = fk.nd = 0;
		return 0;
	}
	errno = ENOTTY;
	return -1;
}

static void *f_mmap(void *addr, size_t len, int prot, int flags, int fd, long off)
{
	(void)addr;
	(void)prot;
	(void)flags;
	uint32_t i = (uint32_t)(off / 0x100000);
	if (fd != FAKE_FD || off % 0x100000 || i >= (uint32_t)fk.n || len > fk.b[i].len) {
		errno = EINVAL;
		return MAP_FAILED;
	}
	fk.maps++;
	return fk.b[i].mem;
}

static int f_munmap(void *addr, size_t len)
{
	(void)addr;
	(void)len;
	fk.unmaps++;
	return 0;
}

static int f_poll(struct pollfd *p, unsigned long n, int timeout_ms)
{
	assert_int_equal(n, 1);
	p->revents = 0;
	if (fk.unplugged) {
		p->revents = POLLERR | POLLHUP;
		return 1;
	}
	if (fk.nd == 0 && fk.auto_produce)
		produce();
	if (fk.nd > 0 || fk.eagain || fk.eio) {
		p->revents = POLLIN;
		return 1;
	}
	if (timeout_ms > 0)
		usleep((useconds_t)(timeout_ms > 20 ? 20 : timeout_ms) * 1000);
	return 0;
}

static const struct cl_v4l2_sys fake_sys = {
	.open = f_open, .close = f_close, .ioctl = f_ioctl, .mmap = f_mmap, .munmap = f_munmap, .poll = f_poll,
};

static int setup(void **state)
{
	(void)state;
	fake_reset();
	cl_camera_v4l2_set_sys(&fake_sys);
	return 0;
}

static int teardown(void **state)
{
	(void)state;
	cl_camera_v4l2_set_sys(NULL);
	fk.is_open = 0;
	free_bufs();
	return 0;
}

static int open_cam(cl_camera **cam, const char *fmt, ...)
{
	char body[800], text[1000];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(body, sizeof body, fmt, ap);
	va_end(ap);
	snprintf(text, sizeof text, "camera = { backend = \"v4l2\"; device = \"/dev/video7\"; %s };\n", body);
	cl_config *cfg = NULL;
	if (cl_config_parse(text, "v4l2.conf", &cfg) < 0)
		fail_msg("config: %s", cl_err_msg());
	int rc = cl_camera_open(NULL, cfg, "camera", cam);
	cl_config_destroy(cfg);
	return rc;
}

static int frame_is(const cl_frame *f, uint32_t k, uint32_t w, uint32_t h)
{
	if (f->width != w || f->height != h)
		return 0;
	for (uint32_t y = 0; y < h; y++)
		for (uint32_t x = 0; x < w; x++)
			if (f->data[(size_t)y * f->stride + x] != pat(k, x, y))
				return 0;
	return 1;
}

/* ---- the shared helpers ---- */

static void test_pixfmt(void **state)
{
	(void)state;
	assert_int_equal(cl_pixfmt_parse("mono12packed"), CL_PIX_MONO12P);
	assert_int_equal(cl_pixfmt_parse("RGB8"), -1);
	assert_string_equal(cl_pixfmt_name(CL_PIX_MONO16), "Mono16");
	assert_int_equal(cl_pixfmt_row_bytes(CL_PIX_MONO12P, 5), 8);
	assert_int_equal(cl_pixfmt_row_bytes(CL_PIX_YUYV, 4), 8);

	uint8_t dst[2 * 8];
	/* Mono10: 0..1023 -> >> 2, above saturates */
	const uint16_t m10[4] = { 0, 4, 1023, 2000 };
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO10, m10, sizeof m10, sizeof m10, 4, 1, dst, 4), 0);
	assert_memory_equal(dst, ((uint8_t[]){ 0, 1, 255, 255 }), 4);
	const uint16_t m12[3] = { 16, 4095, 4096 };
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO12, m12, sizeof m12, sizeof m12, 3, 1, dst, 3), 0);
	assert_memory_equal(dst, ((uint8_t[]){ 1, 255, 255 }), 3);
	const uint16_t m16[2] = { 0x12ff, 0xab00 };
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO16, m16, sizeof m16, sizeof m16, 2, 1, dst, 2), 0);
	assert_memory_equal(dst, ((uint8_t[]){ 0x12, 0xab }), 2);
	/* Mono12Packed: p0 = 0xabc, p1 = 0x123 -> bytes ab, 3c, 12; 8 bits: ab, 12 */
	const uint8_t p12[6] = { 0xab, 0x3c, 0x12, 0x00, 0x00, 0xff };
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO12P, p12, 6, 6, 4, 1, dst, 4), 0);
	assert_memory_equal(dst, ((uint8_t[]){ 0xab, 0x12, 0x00, 0xff }), 4);
	const uint8_t yuyv[8] = { 10, 128, 20, 129, 30, 127, 40, 130 };
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_YUYV, yuyv, 8, 8, 4, 1, dst, 4), 0);
	assert_memory_equal(dst, ((uint8_t[]){ 10, 20, 30, 40 }), 4);
	/* strides: 2 rows of 3 Mono8 pixels with 2 bytes of padding, into a 4-byte stride */
	const uint8_t m8[10] = { 1, 2, 3, 99, 99, 4, 5, 6, 99, 99 };
	memset(dst, 0, sizeof dst);
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO8, m8, 8, 5, 3, 2, dst, 4), 0); /* last row's padding absent */
	assert_memory_equal(dst, ((uint8_t[]){ 1, 2, 3, 0, 4, 5, 6, 0 }), 8);
	/* short: -CL_EFORMAT and nothing written */
	memset(dst, 7, sizeof dst);
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO16, m16, 3, 4, 2, 1, dst, 2), -CL_EFORMAT);
	assert_int_equal(dst[0], 7);
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_MONO8, m8, 10, 2, 3, 2, dst, 4), -CL_EINVAL); /* stride < row */
	assert_int_equal(cl_pixfmt_to_mono8(CL_PIX_COUNT, m8, 10, 5, 3, 2, dst, 4), -CL_EINVAL);

	/* every width (the word-at-a-time paths and their tails) against the definition, pixel by pixel */
	static uint8_t src[2 * 64 * 3], out[64 * 3];
	uint64_t seed = 7;
	for (size_t i = 0; i < sizeof src; i++) {
		seed = seed * 6364136223846793005ULL + 1;
		src[i] = (uint8_t)(seed >> 56);
	}
	for (int fmt = 0; fmt < CL_PIX_COUNT; fmt++)
		for (uint32_t w = 1; w <= 64; w++) {
			size_t row = cl_pixfmt_row_bytes((enum cl_pixfmt)fmt, w);
			assert_int_equal(cl_pixfmt_to_mono8((enum cl_pixfmt)fmt, src, 3 * row, row, w, 3, out, w), 0);
			for (uint32_t y = 0; y < 3; y++)
				for (uint32_t x = 0; x < w; x++) {
					const uint8_t *r = src + y * row;
					unsigned v16 = (unsigned)r[2 * x] | (unsigned)r[2 * x + 1] << 8, want;
					switch (fmt) {
					case CL_PIX_MONO8: want = r[x]; break;
					case CL_PIX_MONO10: want = v16 >= 1024 ? 255 : v16 >> 2; break;
					case CL_PIX_MONO12: want = v16 >= 4096 ? 255 : v16 >> 4; break;
					case CL_PIX_MONO16: want = v16 >> 8; break;
					case CL_PIX_YUYV: want = r[2 * x]; break;
					default: want = r[(x / 2) * 3 + (x % 2) * 2]; break; /* packed: the high bytes */
					}
					if (out[y * w + x] != want)
						fail_msg("%s width %u: pixel (%u, %u) = %u, want %u", cl_pixfmt_name((enum cl_pixfmt)fmt), w,
							 x, y, out[y * w + x], want);
				}
		}
}

static uint64_t lcg(uint64_t *s)
{
	*s = *s * 6364136223846793005ULL + 1442695040888963407ULL;
	return *s >> 33;
}

/* A camera clock 37 s off the host, running 40 ppm fast, frames at 100 Hz, transport delays of 1 ms plus up to
 * 3 ms of jitter (one frame in 20 delayed by 30 ms): after a second the mapping is within the delay floor plus
 * the drift it may accumulate, and never follows the delay spikes. */
static void test_camclock(void **state)
{
	(void)state;
	cl_camclock c;
	cl_camclock_init(&c, 100, 0);
	uint64_t seed = 1;
	const int64_t host0 = 5000000000LL, off = -37000000000LL;
	double worst = 0;
	for (int i = 0; i < 3000; i++) {
		int64_t host_exp = host0 + (int64_t)i * 10000000;                         /* true host time */
		int64_t cam = (int64_t)((double)(host_exp + off) * (1.0 + 40e-6)) - off;   /* camera clock */
		cam += 123456789;
		int64_t delay = 1000000 + (int64_t)(lcg(&seed) % 3000000) + (i % 20 == 7 ? 30000000 : 0);
		int64_t t = cl_camclock_map(&c, cam, host_exp + delay);
		if (i >= 100) {
			double err = (double)(t - host_exp) * 1e-6; /* ms */
			if (fabs(err) > worst)
				worst = fabs(err);
			assert_true(t >= host_exp + 900000);   /* never earlier than the delay floor allows */
			assert_true(t <= host_exp + 2500000);  /* within 1.5 ms above the 1 ms floor */
		}
	}
	printf("camclock: worst error %.3f ms (delay floor 1 ms, jitter 3 ms, spikes 30 ms)\n", worst);
	assert_int_equal(c.resets, 0);
	/* the camera restarts its clock: the mapping starts over */
	int64_t t = cl_camclock_map(&c, 1000, host0 + 40000000000LL);
	assert_int_equal(t, host0 + 40000000000LL);
	assert_int_equal(c.resets, 1);
	/* no camera clock: the host time */
	assert_int_equal(cl_camclock_map(&c, 0, 777), 777);
	/* realtime -> monotonic */
	struct timespec r;
	clock_gettime(CLOCK_REALTIME, &r);
	int64_t m = cl_camera_clock_to_mono_ns(CLOCK_REALTIME, (int64_t)r.tv_sec * 1000000000 + r.tv_nsec);
	assert_true(llabs(m - cl_camera_now_ns()) < 50000000);
}

static void test_frame_counter(void **state)
{
	(void)state;
	cl_frame_counter c = { 0 };
	int64_t gap;
	/* GigE Vision 1.x: 16 bits, 0 never sent */
	assert_int_equal(cl_frame_counter_next(&c, 65534, 16, 1, &gap), 65534);
	assert_int_equal(gap, 0);
	assert_int_equal(cl_frame_counter_next(&c, 65535, 16, 1, &gap), 65535);
	assert_int_equal(cl_frame_counter_next(&c, 1, 16, 1, &gap), 65536);
	assert_int_equal(gap, 0);
	assert_int_equal(cl_frame_counter_next(&c, 4, 16, 1, &gap), 65539); /* 2, 3 lost */
	assert_int_equal(gap, 2);
	assert_int_equal(cl_frame_counter_next(&c, 3, 16, 1, &gap), 65538); /* 3 finished late */
	assert_int_equal(gap, -1);
	assert_int_equal(cl_frame_counter_next(&c, 5, 16, 1, &gap), 65540);
	assert_int_equal(gap, 0);
	assert_int_equal(cl_frame_counter_next(&c, 5, 16, 1, &gap), 65540); /* repeated */
	assert_int_equal(gap, 0);
	/* far further back than buffers can be in flight: the counter restarted (a first frame's damaged id, or an
	 * acquisition restart), not 400 late frames: counting goes on from the newest id, nothing lost */
	cl_frame_counter r = { 0 };
	cl_frame_counter_next(&r, 500, 16, 1, &gap);
	assert_int_equal(cl_frame_counter_next(&r, 100, 16, 1, &gap), 501);
	assert_int_equal(gap, 0);
	assert_int_equal(r.restarts, 1);
	assert_int_equal(cl_frame_counter_next(&r, 101, 16, 1, &gap), 502);
	assert_int_equal(gap, 0);
	assert_int_equal(cl_frame_counter_next(&r, 104, 16, 1, &gap), 505); /* 102, 103 lost */
	assert_int_equal(gap, 2);
	assert_int_equal(cl_frame_counter_next(&r, 103, 16, 1, &gap), 504); /* late, within the window */
	assert_int_equal(gap, -1);
	assert_int_equal(r.restarts, 1);
	/* a lost wrap: 65534 -> 2 skips 65535 and 1 */
	cl_frame_counter d = { 0 };
	cl_frame_counter_next(&d, 65534, 16, 1, &gap);
	assert_int_equal(cl_frame_counter_next(&d, 2, 16, 1, &gap), 65537);
	assert_int_equal(gap, 2);
	/* V4L2: 32 bits with 0 */
	cl_frame_counter e = { 0 };
	cl_frame_counter_next(&e, 0xffffffffu, 32, 0, &gap);
	assert_int_equal(cl_frame_counter_next(&e, 0, 32, 0, &gap), 0x100000000ULL);
	assert_int_equal(gap, 0);
}

static void test_registry(void **state)
{
	(void)state;
	assert_non_null(strstr(cl_camera_backends(), "v4l2"));
	cl_config *cfg = NULL;
	assert_int_equal(cl_config_parse("camera = { device = \"/dev/video7\"; };", "x.conf", &cfg), 0);
	cl_camera *cam = NULL;
	/* no backend key */
	assert_int_not_equal(cl_camera_open(NULL, cfg, "camera", &cam), 0);
	assert_non_null(strstr(cl_err_msg(), "camera.backend"));
	assert_int_equal(cl_camera_open("nope", cfg, "camera", &cam), -CL_ENOTFOUND);
	assert_int_equal(cl_camera_open("v4l2", NULL, "camera", &cam), -CL_EINVAL);
	cl_config_destroy(cfg);
}

/* ---- the driver ---- */

static void test_stream_grey(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "width = 640; height = 480; pixel_format = \"GREY\"; buffers = 4; fps = 60.0;"),
			 0);
	assert_string_equal(cl_camera_backend(cam), "v4l2");
	assert_int_equal(fk.fps_den / fk.fps_num, 60);
	assert_int_equal(cl_camera_start(cam), 0);
	assert_int_equal(fk.n, 4);
	assert_int_equal(fk.maps, 4);
	assert_int_equal(fk.nq, 4);
	cl_frame f;
	assert_int_equal(cl_camera_next(cam, &f, 30), -CL_ETIMEOUT); /* nothing yet */
	fk.auto_produce = 1;
	allocs = 0;
	for (uint32_t k = 0; k < 20; k++) {
		counting = 1;
		int rc = cl_camera_next(cam, &f, 100);
		counting = 0;
		assert_int_equal(rc, 0);
		assert_int_equal(f.frame_id, k);
		assert_int_equal(f.stride, 640 + PAD); /* the driver's bytesperline, no copy */
		assert_int_equal(f.format, CL_PIX_MONO8);
		assert_int_equal(f.t_ns, fk.last_ts_ns); /* the driver's monotonic timestamp, unchanged */
		assert_true(frame_is(&f, k, 640, 480));
		counting = 1;
		cl_camera_release(cam, &f);
		counting = 0;
	}
	assert_int_equal(allocs, 0); /* the acquisition path never allocates */
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.complete, 20);
	assert_int_equal(st.incomplete + st.lost, 0);
	assert_int_equal(st.timeouts, 1);
	assert_int_equal(cl_camera_stop(cam), 0);
	assert_int_equal(fk.unmaps, 4);
	assert_int_equal(fk.n, 0); /* REQBUFS(0) */
	cl_camera_close(cam);
	assert_int_equal(fk.closes, 1);
}

static void convert_case(const char *fmt, uint32_t fourcc, enum cl_pixfmt pf)
{
	fake_reset();
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "width = 320; height = 200; pixel_format = \"%s\";", fmt), 0);
	assert_int_equal(fk.fourcc, fourcc);
	allocs = 0;
	counting = 1;
	assert_int_equal(cl_camera_start(cam), 0);
	counting = 0;
	assert_true(allocs > 0); /* start allocates the conversion buffers: the counting is live */
	fk.auto_produce = 1;
	for (uint32_t k = 0; k < 5; k++) {
		cl_frame f;
		counting = 1;
		allocs = 0;
		assert_int_equal(cl_camera_next(cam, &f, 100), 0);
		counting = 0;
		assert_int_equal(allocs, 0);
		assert_int_equal(f.format, pf);
		assert_int_equal(f.stride, 320);
		if (!frame_is(&f, k, 320, 200))
			fail_msg("%s frame %u converted wrong", fmt, k);
		cl_camera_release(cam, &f);
	}
	cl_camera_close(cam);
}

static void test_formats(void **state)
{
	(void)state;
	convert_case("Y16", V4L2_PIX_FMT_Y16, CL_PIX_MONO16);
	convert_case("Y10", V4L2_PIX_FMT_Y10, CL_PIX_MONO10);
	convert_case("YUYV", V4L2_PIX_FMT_YUYV, CL_PIX_YUYV);
}

/* EAGAIN waits on, EIO drops one, a flagged or short buffer is dropped, dropped sequence numbers count as lost:
 * only intact frames come out, and every sequence number is accounted for once. */
static void test_errors_in_stream(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "width = 64; height = 48; buffers = 4;"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	cl_frame f;
	produce();
	fk.eagain = 2;
	assert_int_equal(cl_camera_next(cam, &f, 200), 0); /* after two EAGAIN */
	assert_int_equal(f.frame_id, 0);
	cl_camera_release(cam, &f);

	fk.eio = 1;
	produce();
	assert_int_equal(cl_camera_next(cam, &f, 200), 0);
	assert_int_equal(f.frame_id, 1);
	assert_true(frame_is(&f, 1, 64, 48));
	cl_camera_release(cam, &f);

	fk.short_next = 1;
	produce(); /* 2: short */
	fk.error_next = 1;
	produce(); /* 3: flagged */
	fk.seq += 3; /* 4, 5, 6 dropped by the driver */
	produce();   /* 7 */
	assert_int_equal(cl_camera_next(cam, &f, 200), 0);
	assert_int_equal(f.frame_id, 7);
	assert_true(frame_is(&f, 7, 64, 48));
	cl_camera_release(cam, &f);
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.complete, 3);
	assert_int_equal(st.incomplete, 3); /* the EIO, the short one, the flagged one */
	assert_int_equal(st.lost, 3);
	assert_int_equal(st.restarts, 0);
	assert_int_equal(fk.nq, 4); /* every dropped buffer went back to the driver */

	/* holding every buffer is the caller's error, said as such */
	cl_frame held[4];
	fk.auto_produce = 1;
	for (int i = 0; i < 4; i++)
		assert_int_equal(cl_camera_next(cam, &held[i], 100), 0);
	assert_int_equal(cl_camera_next(cam, &f, 10), -CL_ESTATE);
	assert_non_null(strstr(cl_err_msg(), "release"));
	for (int i = 0; i < 4; i++)
		cl_camera_release(cam, &held[i]);
	assert_int_equal(cl_camera_next(cam, &f, 100), 0);
	cl_camera_release(cam, &f);

	/* EIO again and again: the device is gone */
	fk.auto_produce = 0;
	fk.eio = 100;
	assert_int_equal(cl_camera_next(cam, &f, 500), -CL_EIO);
	cl_camera_close(cam);
}

/* The device's sequence starts over mid-stream (a reset): the next id, nothing lost, one restart counted (and a
 * short step back is a late frame instead: test_frame_counter). */
static void test_sequence_restart(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "width = 64; height = 48; buffers = 4;"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	cl_frame f;
	fk.seq = 1000;
	for (int i = 0; i < 2; i++) {
		produce();
		assert_int_equal(cl_camera_next(cam, &f, 200), 0);
		assert_int_equal(f.frame_id, (uint64_t)(1000 + i));
		cl_camera_release(cam, &f);
	}
	fk.seq = 0;
	for (int i = 0; i < 2; i++) {
		produce();
		assert_int_equal(cl_camera_next(cam, &f, 200), 0);
		assert_int_equal(f.frame_id, (uint64_t)(1002 + i)); /* the ids go on */
		cl_camera_release(cam, &f);
	}
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.complete, 4);
	assert_int_equal(st.lost, 0);
	assert_int_equal(st.restarts, 1);
	cl_camera_close(cam);
}

static void test_unplugged_and_reopened(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "width = 64; height = 48; exposure_us = 2000.0;"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	fk.auto_produce = 1;
	cl_frame f;
	assert_int_equal(cl_camera_next(cam, &f, 100), 0);
	cl_camera_release(cam, &f);
	/* unplugged mid-sweep: the node goes away */
	fk.unplugged = 1;
	fk.present = 0;
	assert_int_equal(cl_camera_next(cam, &f, 100), -CL_EIO);
	assert_int_equal(cl_camera_next(cam, &f, 100), -CL_EIO);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_GAIN_DB, 3), -CL_EIO);
	cl_camera_stop(cam);
	fk.is_open = 0; /* the kernel let go of the old node */
	free_bufs();
	assert_int_equal(cl_camera_start(cam), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "/dev/video7"));
	/* plugged back in */
	fk.present = 1;
	assert_int_equal(cl_camera_start(cam), 0);
	assert_int_equal(fk.exposure_abs, 20); /* settings applied again: 2000 us in 100 us units */
	fk.auto_produce = 1;
	assert_int_equal(cl_camera_next(cam, &f, 100), 0);
	assert_true(frame_is(&f, fk.seq - 1, 64, 48));
	cl_camera_release(cam, &f);
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.reopened, 1);
	assert_int_equal(st.complete, 2);
	cl_camera_close(cam);
}

static void test_open_errors(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	fk.present = 0;
	assert_int_equal(open_cam(&cam, "width = 64; height = 48;"), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "/dev/video7"));
	fk.present = 1;
	fk.capture = 0;
	assert_int_equal(open_cam(&cam, "width = 64; height = 48;"), -CL_EUNSUPPORTED);
	assert_int_equal(fk.is_open, 0); /* closed again */
	fk.capture = 1;
	fk.max_width = 1280; /* the driver shrinks the width */
	assert_int_equal(open_cam(&cam, "width = 1600; height = 1200;"), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "1280x1200"));
	assert_int_equal(fk.is_open, 0);
	assert_int_not_equal(open_cam(&cam, "width = 64; pixel_format = \"MJPG\";"), 0);
	assert_non_null(strstr(cl_err_msg(), "camera.pixel_format"));
	assert_int_not_equal(open_cam(&cam, "width = 64; exposure = 3;"), 0);
	assert_non_null(strstr(cl_err_msg(), "exposure"));
	assert_null(cam);
}

static void test_controls(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "width = 64; height = 48;"), 0);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_EXPOSURE_US, 5000), 0);
	assert_int_equal(fk.exposure_abs, 50);
	assert_int_equal(fk.exposure_auto, V4L2_EXPOSURE_MANUAL);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_EXPOSURE_US, 5e6), -CL_ERANGE);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_GAIN_DB, 12), 0);
	assert_int_equal(fk.gain, 12);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_GAIN_DB, 101), -CL_ERANGE);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_FPS, 15), 0);
	assert_int_equal(fk.fps_den / fk.fps_num, 15);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_TRIGGER, CL_TRIGGER_FREERUN), 0);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_TRIGGER, CL_TRIGGER_SOFTWARE), -CL_EUNSUPPORTED);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_SOFTWARE_TRIGGER, 0), -CL_EUNSUPPORTED);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_FPS, NAN), -CL_ERANGE);
	cl_camera_close(cam);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(test_pixfmt),
		cmocka_unit_test(test_camclock),
		cmocka_unit_test(test_frame_counter),
		cmocka_unit_test(test_registry),
		cmocka_unit_test_setup_teardown(test_stream_grey, setup, teardown),
		cmocka_unit_test_setup_teardown(test_formats, setup, teardown),
		cmocka_unit_test_setup_teardown(test_errors_in_stream, setup, teardown),
		cmocka_unit_test_setup_teardown(test_sequence_restart, setup, teardown),
		cmocka_unit_test_setup_teardown(test_unplugged_and_reopened, setup, teardown),
		cmocka_unit_test_setup_teardown(test_open_errors, setup, teardown),
		cmocka_unit_test_setup_teardown(test_controls, setup, teardown),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
