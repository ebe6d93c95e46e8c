/* Aravis on loopback: the frame rate the backend sustains at 1600x1200 Mono8 with no frame lost, and the CPU
 * it costs the receiving process (getrusage per frame: Aravis' stream thread plus our next/release).
 *
 * The camera is an arv_gv_fake_camera in a child process (so its sending does not count against us) with a
 * fill that costs nothing; the client asks for increasing frame rates. The baseline, measured in the same run,
 * is the cheapest way to take the same bytes off loopback: a plain UDP socket receiving 8 KiB datagrams from
 * a child that sends 1.92 MB "frames" at 100 Hz. The ratio says what Aravis' GVSP handling costs over that.
 *
 * It runs in a network namespace of its own (as test_camera_aravis does) so that no other fake camera on
 * 127.0.0.1:3956 answers; without root it shares the loopback under /tmp/clampless-gige-127.0.0.1.lock.
 *
 * bench: lines (tools/bench convention); exits 0 unless the camera cannot be set up. */
#include "clampless/camera.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/log.h"

#include <arpa/inet.h>
#include <arv.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <net/if.h>
#include <sched.h>
#include <sys/file.h>
#include <sys/ioctl.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#define W 1600
#define H 1200

static double now_s(void)
{
	return (double)cl_camera_now_ns() * 1e-9;
}

static double cpu_s(void)
{
	struct rusage r;
	getrusage(RUSAGE_SELF, &r);
	return (double)(r.ru_utime.tv_sec + r.ru_stime.tv_sec) + (double)(r.ru_utime.tv_usec + r.ru_stime.tv_usec) * 1e-6;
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

static void fill_nothing(ArvBuffer *b, void *d, guint32 e, guint32 g, ArvPixelFormat pf)
{
	(void)d;
	(void)e;
	(void)g;
	(void)pf;
	uint8_t *p = (uint8_t *)arv_buffer_get_data(b, NULL);
	p[0]++; /* a different frame each time, at no cost */
}

static pid_t camera_child(const char *serial)
{
	pid_t pid = fork();
	if (pid != 0)
		return pid;
	ArvGvFakeCamera *fc = arv_gv_fake_camera_new("127.0.0.1", serial);
	if (!fc || !arv_gv_fake_camera_is_running(fc))
		_exit(2);
	ArvFakeCamera *f = arv_gv_fake_camera_get_fake_camera(fc);
	arv_fake_camera_write_register(f, ARV_FAKE_CAMERA_REGISTER_WIDTH, W);
	arv_fake_camera_write_register(f, ARV_FAKE_CAMERA_REGISTER_HEIGHT, H);
	arv_fake_camera_set_fill_pattern(f, fill_nothing, NULL);
	for (;;)
		pause();
}

/* Baseline: a child sends `frames` bursts of W*H bytes in 8192-byte datagrams at 100 Hz; we receive. */
static double udp_baseline_cpu_per_frame(int frames, double *loss)
{
	int rx = socket(AF_INET, SOCK_DGRAM, 0);
	int big = 64 << 20;
	setsockopt(rx, SOL_SOCKET, SO_RCVBUF, &big, sizeof big);
	struct sockaddr_in a = { .sin_family = AF_INET };
	a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
	socklen_t al = sizeof a;
	if (bind(rx, (struct sockaddr *)&a, sizeof a) < 0 || getsockname(rx, (struct sockaddr *)&a, &al) < 0)
		return -1;
	struct timeval tv = { .tv_sec = 0, .tv_usec = 200000 };
	setsockopt(rx, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
	const size_t dg = 8192, per_frame = ((size_t)W * H + dg - 1) / dg;
	pid_t pid = fork();
	if (pid == 0) {
		int tx = socket(AF_INET, SOCK_DGRAM, 0);
		static char buf[8192];
		for (int f = 0; f < frames; f++) {
			double t0 = now_s();
			for (size_t i = 0; i < per_frame; i++)
				sendto(tx, buf, dg, 0, (struct sockaddr *)&a, sizeof a);
			double left = 0.01 - (now_s() - t0);
			if (left > 0)
				usleep((useconds_t)(left * 1e6));
		}
		_exit(0);
	}
	static char buf[65536];
	size_t got = 0;
	double c0 = cpu_s();
	while (recv(rx, buf, sizeof buf, 0) > 0)
		got++;
	double c1 = cpu_s();
	waitpid(pid, NULL, 0);
	close(rx);
	*loss = 1.0 - (double)got / (double)(per_frame * (size_t)frames);
	return (c1 - c0) / frames;
}

/* The conversions next() does for a non-Mono8 camera, per 1600x1200 frame, against a memcpy of the 8-bit
 * result (the least any conversion must cost). */
static void bench_conversions(void)
{
	const int reps = 100;
	uint8_t *src = malloc((size_t)W * H * 2), *dst = malloc((size_t)W * H);
	if (!src || !dst)
		return;
	for (size_t i = 0; i < (size_t)W * H * 2; i++)
		src[i] = (uint8_t)(i * 2654435761u >> 13);
	memset(dst, 0, (size_t)W * H); /* fault the pages in before timing */
	memcpy(dst, src, (size_t)W * H);
	double t0 = now_s();
	for (int r = 0; r < reps; r++) {
		memcpy(dst, src + (r & 1), (size_t)W * H);
		__asm__ volatile("" ::"r"(dst) : "memory");
	}
	double base = (now_s() - t0) / reps;
	printf("bench: camera_memcpy_frame %.3f ms\n", base * 1e3);
	static const enum cl_pixfmt fmts[] = { CL_PIX_MONO16, CL_PIX_MONO12, CL_PIX_MONO12P, CL_PIX_YUYV };
	for (size_t k = 0; k < sizeof fmts / sizeof fmts[0]; k++) {
		size_t row = cl_pixfmt_row_bytes(fmts[k], W);
		cl_pixfmt_to_mono8(fmts[k], src, row * H, row, W, H, dst, W); /* warm */
		t0 = now_s();
		for (int r = 0; r < reps; r++) {
			cl_pixfmt_to_mono8(fmts[k], src, row * H, row, W, H, dst, W);
			__asm__ volatile("" ::"r"(dst) : "memory");
		}
		double t = (now_s() - t0) / reps;
		printf("bench: camera_convert_%s %.3f ms\n", cl_pixfmt_name(fmts[k]), t * 1e3);
		printf("bench: camera_convert_%s_vs_memcpy %.2f ratio\n", cl_pixfmt_name(fmts[k]), t / base);
	}
	free(src);
	free(dst);
}

struct level {
	double target, fps, cpu_us, cpu_pct;
	uint64_t frames, lost, incomplete;
};

static int run_level(cl_camera *cam, double target, double seconds, struct level *out)
{
	int rc = cl_camera_control(cam, CL_CAMERA_FPS, target);
	if (rc < 0)
		return rc;
	if ((rc = cl_camera_start(cam)) < 0)
		return rc;
	cl_frame f;
	for (int i = 0; i < 10; i++) { /* warm-up: the stream thread, the caches, the first packets */
		if ((rc = cl_camera_next(cam, &f, 2000)) < 0)
			goto out;
		cl_camera_release(cam, &f);
	}
	cl_camera_stats s0, s1;
	cl_camera_stats_get(cam, &s0);
	double t0 = now_s(), c0 = cpu_s();
	uint64_t n = 0;
	while (now_s() - t0 < seconds) {
		rc = cl_camera_next(cam, &f, 1000);
		if (rc == -CL_ETIMEOUT)
			continue;
		if (rc < 0)
			goto out;
		volatile uint8_t touch = f.data[(size_t)(H / 2) * f.stride + W / 2]; /* the consumer reads it */
		(void)touch;
		cl_camera_release(cam, &f);
		n++;
	}
	double dt = now_s() - t0, dc = cpu_s() - c0;
	cl_camera_stats_get(cam, &s1);
	out->target = target;
	out->frames = n;
	out->fps = (double)n / dt;
	out->cpu_us = n ? dc / (double)n * 1e6 : 0;
	out->cpu_pct = dc / dt * 100;
	out->lost = s1.lost - s0.lost;
	out->incomplete = s1.incomplete - s0.incomplete;
	rc = 0;
out:
	cl_camera_stop(cam);
	return rc;
}

static int private_loopback(void)
{
	if (unshare(CLONE_NEWNET) < 0)
		return -1;
	int s = socket(AF_INET, SOCK_DGRAM, 0);
	struct ifreq ifr;
	memset(&ifr, 0, sizeof ifr);
	snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "lo");
	int rc = ioctl(s, SIOCGIFFLAGS, &ifr);
	ifr.ifr_flags |= IFF_UP | IFF_RUNNING;
	if (rc == 0)
		rc = ioctl(s, SIOCSIFFLAGS, &ifr);
	close(s);
	return rc;
}

int main(void)
{
	cl_log_set_level(CL_LOG_WARN);
	int lock = -1;
	if (private_loopback() == 0)
		goto ready;
	lock = open("/tmp/clampless-gige-127.0.0.1.lock", O_RDWR | O_CREAT, 0666);
	if (lock < 0 || flock(lock, LOCK_EX) < 0) {
		fprintf(stderr, "bench_camera: cannot take the loopback camera lock\n");
		return 1;
	}
	for (int i = 0; i < 300 && port_busy(); i++)
		usleep(100000);
	if (port_busy()) {
		fprintf(stderr, "bench_camera: 127.0.0.1:3956 is held by another process; skipped\n");
		return 0;
	}
ready:;
	bench_conversions();
	double loss = 0;
	double base = udp_baseline_cpu_per_frame(200, &loss);
	printf("bench: camera_udp_baseline_cpu_per_frame %.1f us\n", base * 1e6);
	printf("bench: camera_udp_baseline_loss %.4f ratio\n", loss);

	char serial[32];
	snprintf(serial, sizeof serial, "CLB%d", (int)getpid());
	pid_t child = camera_child(serial);
	for (int i = 0; i < 100 && !port_busy(); i++)
		usleep(20000);
	const int packet_sizes[] = { 8192, 1400 };
	int status = 0;
	for (int ps = 0; ps < 2 && status == 0; ps++) {
		char text[512];
		snprintf(text, sizeof text,
			 "camera = { backend = \"aravis\"; id = \"127.0.0.1\"; width = %d; height = %d; "
			 "pixel_format = \"Mono8\"; packet_size = %d; buffers = 16; };",
			 W, H, packet_sizes[ps]);
		cl_config *cfg = NULL;
		cl_camera *cam = NULL;
		if (cl_config_parse(text, "bench", &cfg) < 0 || cl_camera_open(NULL, cfg, "camera", &cam) < 0) {
			fprintf(stderr, "bench_camera: %s\n", cl_err_msg());
			cl_config_destroy(cfg);
			status = 1;
			break;
		}
		cl_config_destroy(cfg);
		static const double targets[] = { 25, 50, 100, 150, 200, 300, 400 };
		const int n_targets = ps == 0 ? 7 : 3;
		double sustained = 0, cpu_at_100 = 0;
		for (int t = 0; t < n_targets; t++) {
			struct level L;
			int rc = run_level(cam, targets[t], 2.0, &L);
			if (rc < 0) {
				fprintf(stderr, "bench_camera: %g fps: %s\n", targets[t], cl_err_msg());
				break;
			}
			printf("bench: camera_aravis_p%d_fps_at_%g %.1f fps\n", packet_sizes[ps], targets[t], L.fps);
			printf("bench: camera_aravis_p%d_dropped_at_%g %llu frames\n", packet_sizes[ps], targets[t],
			       (unsigned long long)(L.lost + L.incomplete));
			printf("bench: camera_aravis_p%d_cpu_per_frame_at_%g %.1f us\n", packet_sizes[ps], targets[t],
			       L.cpu_us);
			printf("bench: camera_aravis_p%d_cpu_at_%g %.1f %%\n", packet_sizes[ps], targets[t], L.cpu_pct);
			/* the fastest rate that came through with nothing dropped (above ~200 fps the fake
			 * camera's sender, not the receiver, sets the pace: fps_at_N falls short of N) */
			if (L.lost + L.incomplete == 0 && L.fps > sustained)
				sustained = L.fps;
			if (targets[t] == 100)
				cpu_at_100 = L.cpu_us;
			if (L.fps < targets[t] * 0.8)
				break; /* the sender or we are saturated: higher targets say nothing new */
		}
		printf("bench: camera_aravis_p%d_sustained_fps %.1f fps\n", packet_sizes[ps], sustained);
		if (base > 0 && cpu_at_100 > 0)
			printf("bench: camera_aravis_p%d_cpu_vs_udp_baseline %.2f ratio\n", packet_sizes[ps],
			       cpu_at_100 / (base * 1e6));
		cl_camera_close(cam);
	}
	kill(child, SIGKILL);
	waitpid(child, NULL, 0);
	return status;
}
