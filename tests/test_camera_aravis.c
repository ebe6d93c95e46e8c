/* The Aravis backend against real GigE Vision peers on 127.0.0.1: an in-process arv_gv_fake_camera whose fill
 * pattern encodes the frame number in every pixel (so a frame with any stale or missing packet is caught), and
 * the arv-fake-gv-camera-0.8 program (aravis-tools) started as a child, killed mid-stream and started again.
 *
 * A GigE Vision camera listens on UDP port 3956 of its address, and every fake camera binds 127.0.0.1:3956
 * with address reuse: two on one loopback answer each other's clients. So the test first moves into a network
 * namespace of its own (unshare(CLONE_NEWNET), root only) whose loopback nobody else sees; without the
 * privilege it falls back to the shared loopback, takes /tmp/clampless-gige-127.0.0.1.lock and waits for the
 * port to be free. */
#include "clampless/camera.h"
#include "clampless/config.h"
#include "clampless/error.h"

#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#ifdef HAVE_ARAVIS
#include <arv.h>
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <net/if.h>
#include <sched.h>
#include <sys/file.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#define W 1600
#define H 1200

static char serial[32];
/* What a test holds, so that a failing one does not leave a camera on the port for the next. */
static ArvGvFakeCamera *held_fake;
static cl_camera *held_cam;
static pid_t held_pid;

static int teardown(void **state)
{
	(void)state;
	cl_camera_close(held_cam);
	held_cam = NULL;
	if (held_fake)
		g_object_unref(held_fake);
	held_fake = NULL;
	if (held_pid > 0) {
		kill(held_pid, SIGKILL);
		waitpid(held_pid, NULL, 0);
	}
	held_pid = 0;
	return 0;
}

static int port_busy(void)
{
	int s = socket(AF_INET, SOCK_DGRAM, 0);
	struct sockaddr_in a = { .sin_family = AF_INET, .sin_port = htons(3956) };
	a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
	int busy = bind(s, (struct sockaddr *)&a, sizeof a) < 0 && errno == EADDRINUSE;
	close(s);
	return busy;
}

/* Before each test: nobody else's camera on the port (a cellsim started meanwhile, outside the lock). */
static int setup(void **state)
{
	(void)state;
	for (int i = 0; i < 300 && port_busy(); i++)
		usleep(100000);
	if (port_busy()) {
		fprintf(stderr, "127.0.0.1:3956 is held by another process for 30 s; cannot test\n");
		return -1;
	}
	return 0;
}

/* A loopback of our own: a new network namespace, its lo brought up (127.0.0.1 comes with it). Must run before
 * any thread exists, since the namespace is per thread and inherited by the threads created after. */
static int private_loopback(void)
{
	if (unshare(CLONE_NEWNET) < 0)
		return -errno;
	int s = socket(AF_INET, SOCK_DGRAM, 0);
	struct ifreq ifr;
	memset(&ifr, 0, sizeof ifr);
	snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "lo");
	int rc = ioctl(s, SIOCGIFFLAGS, &ifr);
	ifr.ifr_flags |= IFF_UP | IFF_RUNNING;
	if (rc == 0)
		rc = ioctl(s, SIOCSIFFLAGS, &ifr);
	close(s);
	return rc < 0 ? -errno : 0;
}

static int group_setup(void **state)
{
	(void)state;
	snprintf(serial, sizeof serial, "CLT%d", (int)getpid());
	if (private_loopback() == 0)
		return 0;
	fprintf(stderr, "no private network namespace (not root?): sharing 127.0.0.1 under a lock\n");
	int fd = open("/tmp/clampless-gige-127.0.0.1.lock", O_RDWR | O_CREAT, 0666);
	if (fd < 0 || flock(fd, LOCK_EX) < 0)
		return -1;
	/* the fd stays open (and locked) until the process ends */
	for (int i = 0; i < 200 && port_busy(); i++)
		usleep(100000);
	if (port_busy()) {
		fprintf(stderr, "127.0.0.1:3956 is held by a process outside the lock; cannot test\n");
		return -1;
	}
	return 0;
}

/* ---- the known pattern ---- */

#define NFILL 4096
struct pattern {
	atomic_ulong k;                /* frames drawn */
	_Atomic int64_t fill_ns[NFILL]; /* CLOCK_MONOTONIC when frame k was drawn (just after the camera stamped it) */
};

static uint8_t pat(uint64_t k, uint32_t x, uint32_t y)
{
	if (y == k % H)
		return 255; /* the stripe */
	return (uint8_t)((x + 3 * y + 7 * k) % 251);
}

/* Row 0 starts with k, little-endian, then the pattern. */
static void fill(ArvBuffer *b, void *data, guint32 exposure_us, guint32 gain, ArvPixelFormat pf)
{
	(void)exposure_us;
	(void)gain;
	struct pattern *p = data;
	uint64_t k = atomic_fetch_add(&p->k, 1);
	atomic_store(&p->fill_ns[k % NFILL], cl_camera_now_ns());
	uint8_t *d = (uint8_t *)arv_buffer_get_data(b, NULL); /* 0.8.26 reports size 0 here; the memory is there */
	uint32_t w = (uint32_t)arv_buffer_get_image_width(b), h = (uint32_t)arv_buffer_get_image_height(b);
	int wide = pf == ARV_PIXEL_FORMAT_MONO_16;
	for (uint32_t y = 0; y < h; y++)
		for (uint32_t x = 0; x < w; x++) {
			uint8_t v = (y == 0 && x < 8) ? (uint8_t)(k >> (8 * x)) : pat(k, x, y);
			if (wide) {
				d[2 * ((size_t)y * w + x)] = (uint8_t)(0x5a ^ x); /* low byte: noise the conversion drops */
				d[2 * ((size_t)y * w + x) + 1] = v;
			} else {
				d[(size_t)y * w + x] = v;
			}
		}
}

/* The frame is exactly the pattern of the number it carries. Returns that number, or -1. */
static int64_t check_frame(const cl_frame *f)
{
	if (f->width != W || f->height != H || f->stride < W)
		return -1;
	uint64_t k = 0;
	for (int i = 0; i < 8; i++)
		k |= (uint64_t)f->data[i] << (8 * i);
	for (uint32_t y = 0; y < H; y++) {
		const uint8_t *r = f->data + (size_t)y * f->stride;
		for (uint32_t x = y == 0 ? 8 : 0; x < W; x++)
			if (r[x] != pat(k, x, y))
				return -1;
	}
	return (int64_t)k;
}

/* arv-fake-gv-camera's own pattern: (x + y + its frame counter) % 255 at gain 0, exposure 10 ms. */
static int check_ramp(const cl_frame *f)
{
	unsigned c = f->data[0];
	for (uint32_t y = 0; y < f->height; y++) {
		const uint8_t *r = f->data + (size_t)y * f->stride;
		for (uint32_t x = 0; x < f->width; x++)
			if (r[x] != (c + x + y) % 255)
				return -1;
	}
	return 0;
}

static cl_config *config(const char *fmt, ...)
{
	char body[1024], text[1200];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(body, sizeof body, fmt, ap);
	va_end(ap);
	snprintf(text, sizeof text, "camera = { backend = \"aravis\"; %s };\n", body);
	cl_config *cfg = NULL;
	int rc = cl_config_parse(text, "test.conf", &cfg);
	if (rc < 0)
		fail_msg("config: %s", cl_err_msg());
	return cfg;
}

/* Open the camera the config text describes; tries > 1: again every 300 ms until it opens (a freshly spawned
 * camera program binds its port before it answers every request, as the daemon's retries allow: one CI run
 * under ASan saw "read_memory timeout" on the first try). */
static int open_tries(cl_camera **cam, int tries, const char *fmt, va_list ap)
{
	char body[1024];
	vsnprintf(body, sizeof body, fmt, ap);
	int rc = -1;
	for (int i = 0; i < tries && rc < 0; i++) {
		if (i)
			usleep(300000);
		cl_config *cfg = config("%s", body);
		rc = cl_camera_open(NULL, cfg, "camera", cam);
		cl_config_destroy(cfg);
	}
	held_cam = rc == 0 ? *cam : NULL;
	return rc;
}

static int open_cam(cl_camera **cam, const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	int rc = open_tries(cam, 1, fmt, ap);
	va_end(ap);
	return rc;
}

static int open_cam_retry(cl_camera **cam, const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	int rc = open_tries(cam, 10, fmt, ap);
	va_end(ap);
	return rc;
}

static ArvGvFakeCamera *fake_start(struct pattern *p)
{
	ArvGvFakeCamera *fc = arv_gv_fake_camera_new("127.0.0.1", serial);
	assert_non_null(fc);
	assert_true(arv_gv_fake_camera_is_running(fc));
	ArvFakeCamera *f = arv_gv_fake_camera_get_fake_camera(fc);
	atomic_store(&p->k, 0);
	arv_fake_camera_set_fill_pattern(f, fill, p);
	held_fake = fc;
	return fc;
}

/* ---- tests ---- */

static void test_config_errors(void **state)
{
	(void)state;
	cl_camera *cam = (cl_camera *)1;
	cl_config *cfg = config("id = \"x\";");
	assert_int_equal(cl_camera_open("gopro", cfg, "camera", &cam), -CL_ENOTFOUND);
	assert_null(cam);
	assert_non_null(strstr(cl_err_msg(), "gopro"));
	cl_config_destroy(cfg);

	assert_int_equal(open_cam(&cam, "width = 1600;"), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "camera.id"));
	assert_int_not_equal(open_cam(&cam, "id = \"x\"; widht = 1600;"), 0);
	assert_non_null(strstr(cl_err_msg(), "widht"));
	assert_int_equal(open_cam(&cam, "id = \"x\"; pixel_format = \"RGB8\";"), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "camera.pixel_format"));
	assert_int_equal(open_cam(&cam, "id = \"x\"; packet_size = 100;"), -CL_ERANGE);
	assert_non_null(strstr(cl_err_msg(), "packet_size"));
	assert_int_not_equal(open_cam(&cam, "id = \"x\"; buffers = 1;"), 0);
	assert_non_null(strstr(cl_err_msg(), "camera.buffers"));
	assert_int_not_equal(open_cam(&cam, "id = \"x\"; trigger = \"sometimes\";"), 0);
	assert_non_null(strstr(cl_err_msg(), "camera.trigger"));

	/* the wrappers refuse out-of-order calls on NULL */
	cl_frame f;
	assert_int_equal(cl_camera_next(NULL, &f, 0), -CL_EINVAL);
	assert_int_equal(cl_camera_start(NULL), -CL_EINVAL);
	cl_camera_close(NULL);
}

static void test_not_found(void **state)
{
	(void)state;
	cl_camera *cam = NULL;
	/* nothing answers on 127.0.0.1 now (group setup made sure) */
	assert_int_equal(open_cam(&cam, "id = \"127.0.0.1\";"), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "127.0.0.1"));
	assert_null(cam);
}

/* Every frame intact and in order, ids unwrapped across the 16-bit GVSP wrap, timestamps on the host clock. */
static void test_stream_intact(void **state)
{
	(void)state;
	static struct pattern p;
	ArvGvFakeCamera *fc = fake_start(&p);
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "id = \"%s\"; width = 1600; height = 1200; fps = 100.0; buffers = 8;", "127.0.0.1"), 0);
	assert_string_equal(cl_camera_backend(cam), "aravis");
	cl_frame f;
	assert_int_equal(cl_camera_next(cam, &f, 10), -CL_ESTATE); /* not started */
	assert_int_equal(cl_camera_start(cam), 0);
	assert_int_equal(cl_camera_start(cam), -CL_ESTATE);
	const int n = 160; /* the fake camera's ids start at 65401: this crosses 65535 -> 1 */
	uint64_t first_id = 0, prev_id = 0;
	int64_t prev_t = 0, prev_k = -1, worst_lag = 0;
	for (int i = 0; i < n; i++) {
		int rc = cl_camera_next(cam, &f, 2000);
		assert_int_equal(rc, 0);
		int64_t now = cl_camera_now_ns();
		int64_t k = check_frame(&f);
		if (k < 0)
			fail_msg("frame %d (id %llu) is not intact", i, (unsigned long long)f.frame_id);
		assert_int_equal(f.format, CL_PIX_MONO8);
		if (i == 0) {
			first_id = f.frame_id;
		} else {
			assert_true(k > prev_k);
			/* no frame was skipped by us: ids advance as the camera's drawing counter does */
			assert_int_equal(f.frame_id - prev_id, (uint64_t)(k - prev_k));
			assert_true(f.t_ns > prev_t);
		}
		/* exposure time on CLOCK_MONOTONIC: in the past, and recent */
		assert_true(f.t_ns <= now);
		assert_true(now - f.t_ns < 500000000);
		/* the camera-clock mapping is late by at most the shortest fill + transport delay seen */
		int64_t lag = f.t_ns - atomic_load(&p.fill_ns[k % NFILL]);
		if (i >= 20 && lag > worst_lag)
			worst_lag = lag;
		if (i >= 20 && (lag < -1000000 || lag > 30000000))
			fail_msg("frame %d: mapped timestamp %.3f ms off the time it was drawn", i, lag * 1e-6);
		prev_id = f.frame_id;
		prev_t = f.t_ns;
		prev_k = k;
		cl_camera_release(cam, &f);
	}
	assert_true(prev_id > 65535 || first_id + n - 1 <= 65535); /* unwrapped, not folded back */
	printf("timestamp = camera: latest %.3f ms after the instant the frame was drawn\n", worst_lag * 1e-6);
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.complete, (uint64_t)n);
	assert_int_equal(st.reopened, 0);
	/* on a busy machine the kernel may drop a datagram at 190 MB/s: such a frame is counted, not delivered */
	assert_true(st.incomplete + st.lost <= (uint64_t)n / 10);
	assert_true(st.incomplete + st.lost + (uint64_t)n >= prev_id - first_id + 1);
	/* controls: in range works, out of range says so */
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_EXPOSURE_US, 5000), 0);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_EXPOSURE_US, 1e12), -CL_ERANGE);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_FPS, 50), 0);
	assert_int_equal(cl_camera_control(cam, CL_CAMERA_SOFTWARE_TRIGGER, 0), -CL_ESTATE);
	assert_int_equal(cl_camera_stop(cam), 0);
	cl_camera_close(cam);
	held_cam = NULL;
	g_object_unref(fc);
	held_fake = NULL;
}

/* A camera on the host's real-time clock (the fake camera stamps with it; a PTP-synchronised camera does too):
 * the timestamp is exact, not a delay estimate. */
static void test_timestamp_realtime(void **state)
{
	(void)state;
	static struct pattern p;
	ArvGvFakeCamera *fc = fake_start(&p);
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "id = \"127.0.0.1\"; fps = 50.0; timestamp = \"realtime\";"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	double worst = 0;
	for (int i = 0; i < 10; i++) {
		cl_frame f;
		assert_int_equal(cl_camera_next(cam, &f, 2000), 0);
		int64_t k = check_frame(&f);
		assert_true(k >= 0);
		double err = (double)(atomic_load(&p.fill_ns[k % NFILL]) - f.t_ns) * 1e-6;
		if (fabs(err) > worst)
			worst = fabs(err);
		assert_true(err > -0.01 && err < 1.0); /* stamped just before it was drawn */
		cl_camera_release(cam, &f);
	}
	printf("timestamp = realtime: worst %.3f ms from the instant the frame was drawn\n", worst);
	cl_camera_close(cam);
	held_cam = NULL;
	g_object_unref(fc);
	held_fake = NULL;
}

static void test_software_trigger(void **state)
{
	(void)state;
	static struct pattern p;
	ArvGvFakeCamera *fc = fake_start(&p);
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "id = \"%s\"; trigger = \"software\"; buffers = 4;", "127.0.0.1"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	cl_frame f;
	assert_int_equal(cl_camera_next(cam, &f, 300), -CL_ETIMEOUT); /* no trigger, no frame */
	for (int i = 0; i < 3; i++) {
		assert_int_equal(cl_camera_control(cam, CL_CAMERA_SOFTWARE_TRIGGER, 0), 0);
		assert_int_equal(cl_camera_next(cam, &f, 2000), 0);
		assert_true(check_frame(&f) >= 0);
		cl_camera_release(cam, &f);
	}
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.complete, 3);
	assert_true(st.timeouts >= 1);
	cl_camera_close(cam);
	held_cam = NULL;
	g_object_unref(fc);
	held_fake = NULL;
}

/* Mono16 on the wire, 8 bits (the high byte) to the caller. */
static void test_mono16(void **state)
{
	(void)state;
	static struct pattern p;
	ArvGvFakeCamera *fc = fake_start(&p);
	cl_camera *cam = NULL;
	assert_int_equal(open_cam(&cam, "id = \"%s\"; pixel_format = \"Mono16\"; fps = 50.0;", "127.0.0.1"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	for (int i = 0; i < 10; i++) {
		cl_frame f;
		assert_int_equal(cl_camera_next(cam, &f, 2000), 0);
		assert_int_equal(f.format, CL_PIX_MONO16);
		assert_int_equal(f.stride, W);
		if (check_frame(&f) < 0)
			fail_msg("Mono16 frame %d not intact after conversion", i);
		cl_camera_release(cam, &f);
	}
	cl_camera_close(cam);
	held_cam = NULL;
	g_object_unref(fc);
	held_fake = NULL;
}

struct tally {
	cl_camera_stats s0;
	uint64_t id0;
};

/* Under packet loss: whatever arrives is intact, and every frame between the first and the last one received
 * is accounted for exactly once (complete, incomplete or lost). */
static void stream_lossy(cl_camera *cam, int n, int (*check)(const cl_frame *), cl_camera_stats *d)
{
	cl_camera_stats s0, s1;
	cl_frame f;
	uint64_t id0 = 0, id1 = 0;
	for (int i = 0; i < n; i++) {
		int rc = cl_camera_next(cam, &f, 3000);
		assert_int_equal(rc, 0);
		if (check(&f) < 0)
			fail_msg("frame %llu under packet loss reached the caller corrupt", (unsigned long long)f.frame_id);
		if (i == 0) {
			cl_camera_stats_get(cam, &s0);
			id0 = f.frame_id;
		}
		id1 = f.frame_id;
		cl_camera_release(cam, &f);
	}
	cl_camera_stats_get(cam, &s1);
	d->complete = s1.complete - s0.complete;
	d->incomplete = s1.incomplete - s0.incomplete;
	d->lost = s1.lost - s0.lost;
	d->resent = s1.resent;
	assert_int_equal(d->complete, (uint64_t)n - 1);
	assert_int_equal(d->complete + d->incomplete + d->lost, id1 - id0);
}

static int check_pattern(const cl_frame *f)
{
	return check_frame(f) < 0 ? -1 : 0;
}

static void test_packet_loss(void **state)
{
	(void)state;
	static struct pattern p;
	ArvGvFakeCamera *fc = fake_start(&p);
	g_object_set(fc, "gvsp-lost-ratio", 0.001, NULL); /* 1 packet in 1000: 1 frame of 235 packets in 5 */
	cl_camera *cam = NULL;
	cl_camera_stats d;
	assert_int_equal(open_cam(&cam, "id = \"%s\"; fps = 50.0; packet_size = 8192; packet_resend = true;", "127.0.0.1"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	stream_lossy(cam, 40, check_pattern, &d);
	printf("resend on:  %llu complete, %llu incomplete, %llu lost, %llu packets resent\n",
	       (unsigned long long)d.complete, (unsigned long long)d.incomplete, (unsigned long long)d.lost,
	       (unsigned long long)d.resent);
	/* Aravis' fake cameras (0.8.26) do not answer resend requests, so here a hole drops the frame */
	assert_true(d.incomplete + d.lost > 0);
	cl_camera_close(cam);
	held_cam = NULL;

	/* without resend, frames with a hole are dropped, never delivered; 3 packets in 1000 over ~60 frames make a
	 * lossless run (which would prove nothing) about e^-40 unlikely */
	g_object_set(fc, "gvsp-lost-ratio", 0.003, NULL);
	assert_int_equal(open_cam(&cam, "id = \"%s\"; fps = 50.0; packet_size = 8192; packet_resend = false;", "127.0.0.1"), 0);
	assert_int_equal(cl_camera_start(cam), 0);
	stream_lossy(cam, 30, check_pattern, &d);
	printf("resend off: %llu complete, %llu incomplete, %llu lost\n", (unsigned long long)d.complete,
	       (unsigned long long)d.incomplete, (unsigned long long)d.lost);
	assert_true(d.incomplete + d.lost > 0);
	cl_camera_close(cam);
	held_cam = NULL;
	g_object_unref(fc);
	held_fake = NULL;
}

/* ---- the arv-fake-gv-camera-0.8 program ---- */

static pid_t spawn_fake(const char *lost_per_thousand)
{
	pid_t pid = fork();
	assert_true(pid >= 0);
	if (pid == 0) {
		int devnull = open("/dev/null", O_WRONLY);
		dup2(devnull, 1);
		dup2(devnull, 2);
		if (lost_per_thousand)
			execlp("arv-fake-gv-camera-0.8", "arv-fake-gv-camera-0.8", "-i", "127.0.0.1", "-s", serial, "-r",
			       lost_per_thousand, (char *)NULL);
		else
			execlp("arv-fake-gv-camera-0.8", "arv-fake-gv-camera-0.8", "-i", "127.0.0.1", "-s", serial,
			       (char *)NULL);
		_exit(127);
	}
	held_pid = pid;
	for (int i = 0; i < 100 && !port_busy(); i++)
		usleep(20000);
	return pid;
}

static void kill_fake(pid_t pid)
{
	kill(pid, SIGKILL);
	waitpid(pid, NULL, 0);
	held_pid = 0;
}

static void test_program_killed_and_reopened(void **state)
{
	(void)state;
	if (access("/usr/bin/arv-fake-gv-camera-0.8", X_OK) != 0)
		skip();
	pid_t pid = spawn_fake(NULL);
	cl_camera *cam = NULL;
	/* by serial number: found through discovery */
	int rc = open_cam_retry(&cam, "id = \"%s\"; width = 1600; height = 1200; fps = 30.0;", serial);
	if (rc < 0) {
		kill_fake(pid);
		fail_msg("open: %s", cl_err_msg());
	}
	assert_int_equal(cl_camera_start(cam), 0);
	cl_frame f;
	for (int i = 0; i < 10; i++) {
		assert_int_equal(cl_camera_next(cam, &f, 2000), 0);
		assert_int_equal(check_ramp(&f), 0);
		cl_camera_release(cam, &f);
	}
	/* the camera dies mid-sweep */
	kill_fake(pid);
	int64_t t0 = cl_camera_now_ns();
	do {
		rc = cl_camera_next(cam, &f, 500);
		if (rc == 0)
			cl_camera_release(cam, &f); /* frames already in flight */
	} while ((rc == 0 || rc == -CL_ETIMEOUT) && cl_camera_now_ns() - t0 < 20000000000LL);
	assert_int_equal(rc, -CL_EIO);
	printf("camera loss reported after %.1f s: %s\n", (cl_camera_now_ns() - t0) * 1e-9, cl_err_msg());
	assert_int_equal(cl_camera_next(cam, &f, 10), -CL_EIO); /* and stays reported */
	cl_camera_stop(cam);
	/* still gone: start says so, the caller retries */
	rc = cl_camera_start(cam);
	assert_true(rc == -CL_ENOTFOUND || rc == -CL_EIO);
	/* back: start reopens it */
	pid = spawn_fake(NULL);
	rc = cl_camera_start(cam);
	if (rc < 0) {
		kill_fake(pid);
		fail_msg("reopen: %s", cl_err_msg());
	}
	for (int i = 0; i < 5; i++) {
		assert_int_equal(cl_camera_next(cam, &f, 2000), 0);
		assert_int_equal(check_ramp(&f), 0);
		cl_camera_release(cam, &f);
	}
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	assert_int_equal(st.reopened, 1);
	assert_true(st.complete >= 15);
	cl_camera_close(cam);
	held_cam = NULL;
	kill_fake(pid);
}

static void test_program_packet_loss(void **state)
{
	(void)state;
	if (access("/usr/bin/arv-fake-gv-camera-0.8", X_OK) != 0)
		skip();
	pid_t pid = spawn_fake("1"); /* 1 packet in 1000 */
	cl_camera *cam = NULL;
	int rc = open_cam_retry(&cam, "id = \"127.0.0.1\"; width = 1600; height = 1200; fps = 30.0; packet_size = 8192;");
	if (rc < 0) {
		kill_fake(pid);
		fail_msg("open: %s", cl_err_msg());
	}
	assert_int_equal(cl_camera_start(cam), 0);
	cl_camera_stats d;
	stream_lossy(cam, 30, check_ramp, &d);
	printf("arv-fake-gv-camera -r 1: %llu complete, %llu incomplete, %llu lost, %llu packets resent\n",
	       (unsigned long long)d.complete, (unsigned long long)d.incomplete, (unsigned long long)d.lost,
	       (unsigned long long)d.resent);
	assert_true(d.incomplete + d.lost > 0);
	cl_camera_close(cam);
	held_cam = NULL;
	kill_fake(pid);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test_setup_teardown(test_config_errors, setup, teardown),
		cmocka_unit_test_setup_teardown(test_not_found, setup, teardown),
		cmocka_unit_test_setup_teardown(test_stream_intact, setup, teardown),
		cmocka_unit_test_setup_teardown(test_timestamp_realtime, setup, teardown),
		cmocka_unit_test_setup_teardown(test_software_trigger, setup, teardown),
		cmocka_unit_test_setup_teardown(test_mono16, setup, teardown),
		cmocka_unit_test_setup_teardown(test_packet_loss, setup, teardown),
		cmocka_unit_test_setup_teardown(test_program_killed_and_reopened, setup, teardown),
		cmocka_unit_test_setup_teardown(test_program_packet_loss, setup, teardown),
	};
	return cmocka_run_group_tests(tests, group_setup, NULL);
}

#else /* no Aravis in this build */

static void test_not_built(void **state)
{
	(void)state;
	skip();
}

int main(void)
{
	const struct CMUnitTest tests[] = { cmocka_unit_test(test_not_built) };
	return cmocka_run_group_tests(tests, NULL, NULL);
}
#endif
