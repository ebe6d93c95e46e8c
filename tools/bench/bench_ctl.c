/* The control socket's cost: a small request's round trip and a cloud-sized binary reply through cl_ctl (server
 * on an event loop, blocking client), each against the bare Unix socket doing the same transfer in the same run;
 * and the top view of a 300k-point scan against one plain pass over its points. */
#include "clampless/ctl.h"
#include "clampless/error.h"
#include "clampless/view.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

static double now_s(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int cmp(const void *a, const void *b)
{
	double x = *(const double *)a, y = *(const double *)b;
	return x < y ? -1 : x > y;
}

#define BIG (3600000u) /* a 300k-point cloud, f32 xyz */

static uint8_t *big_payload;
static json_t *status_like;

static int handler(cl_ctl_server *s, uint64_t conn, const cl_ctl_peer *peer, const cl_ctl_req *req, void *user)
{
	(void)peer;
	(void)user;
	if (!strcmp(req->cmd, "big"))
		cl_ctl_send_ok(s, conn, req->id, json_pack("{s:i}", "points", BIG / 12), big_payload, BIG);
	else
		cl_ctl_send_ok(s, conn, req->id, json_deep_copy(status_like), NULL, 0);
	return 0;
}

static atomic_bool run;
static void *loop_thread(void *arg)
{
	while (atomic_load(&run))
		cl_evloop_run_once(arg, 20);
	return NULL;
}

/* the bare socket: echo one line back (small), or answer a line with BIG bytes */
static void *raw_peer(void *arg)
{
	int fd = *(int *)arg;
	char buf[4096];
	for (;;) {
		ssize_t n = read(fd, buf, sizeof buf);
		if (n <= 0)
			return NULL;
		if (buf[0] == 'B') {
			size_t off = 0;
			while (off < BIG) {
				ssize_t k = write(fd, big_payload + off, BIG - off);
				if (k <= 0)
					return NULL;
				off += (size_t)k;
			}
		} else {
			static char reply[2300];
			memset(reply, 'x', sizeof reply);
			reply[sizeof reply - 1] = '\n';
			if (write(fd, reply, sizeof reply) != (ssize_t)sizeof reply)
				return NULL;
		}
	}
}

static void read_n(int fd, size_t n)
{
	static uint8_t sink[1 << 16];
	while (n) {
		ssize_t k = read(fd, sink, n < sizeof sink ? n : sizeof sink);
		if (k <= 0)
			return;
		n -= (size_t)k;
	}
}

int main(void)
{
	big_payload = malloc(BIG);
	for (size_t i = 0; i < BIG; i++)
		big_payload[i] = (uint8_t)i;
	/* a reply the size of `status`'s (about 2.3 KB of JSON) */
	status_like = json_object();
	for (int g = 0; g < 12; g++) {
		json_t *o = json_object();
		for (int k = 0; k < 9; k++) {
			char key[16];
			snprintf(key, sizeof key, "counter_%d", k);
			json_object_set_new(o, key, json_integer(123456789 + k));
		}
		char name[16];
		snprintf(name, sizeof name, "group_%d", g);
		json_object_set_new(status_like, name, o);
	}

	char dir[] = "/tmp/bench_ctl.XXXXXX", path[64];
	if (!mkdtemp(dir))
		return 1;
	snprintf(path, sizeof path, "%s/ctl.sock", dir);
	cl_evloop *loop;
	cl_ctl_server *srv;
	cl_ctl_server_params p;
	cl_ctl_server_params_default(&p);
	p.path = path;
	if (cl_evloop_create(&loop) < 0 || cl_ctl_server_create(loop, &p, handler, NULL, &srv) < 0) {
		fprintf(stderr, "bench_ctl: %s\n", cl_err_msg());
		return 1;
	}
	atomic_store(&run, true);
	pthread_t th;
	pthread_create(&th, NULL, loop_thread, loop);
	cl_ctl_client *c;
	if (cl_ctl_connect(path, 1000, &c) < 0) {
		fprintf(stderr, "bench_ctl: %s\n", cl_err_msg());
		return 1;
	}

	int sv[2];
	socketpair(AF_UNIX, SOCK_STREAM, 0, sv);
	pthread_t rt;
	pthread_create(&rt, NULL, raw_peer, &sv[1]);

	enum { N = 2000, NB = 20 };
	static double t_ctl[N], t_raw[N];
	for (int i = 0; i < N; i++) {
		double t0 = now_s();
		json_t *r;
		if (cl_ctl_request(c, "status", NULL, 2000, &r, NULL, NULL) < 0)
			return 1;
		json_decref(r);
		t_ctl[i] = now_s() - t0;
		t0 = now_s();
		const char q[] = "{\"v\":1,\"id\":1,\"cmd\":\"status\",\"args\":{}}\n";
		if (write(sv[0], q, sizeof q - 1) < 0)
			return 1;
		read_n(sv[0], 2300);
		t_raw[i] = now_s() - t0;
	}
	qsort(t_ctl, N, sizeof *t_ctl, cmp);
	qsort(t_raw, N, sizeof *t_raw, cmp);
	printf("bench: ctl_status_roundtrip_median %.1f us\n", t_ctl[N / 2] * 1e6);
	printf("bench: ctl_status_roundtrip_raw_socket_median %.1f us\n", t_raw[N / 2] * 1e6);
	printf("bench: ctl_status_roundtrip_ratio %.2f x\n", t_ctl[N / 2] / t_raw[N / 2]);

	double tb = 0, tr = 0;
	for (int i = 0; i < NB; i++) {
		double t0 = now_s();
		void *bin;
		size_t len;
		json_t *r;
		if (cl_ctl_request(c, "big", NULL, 5000, &r, &bin, &len) < 0 || len != BIG)
			return 1;
		json_decref(r);
		free(bin);
		tb += now_s() - t0;
		t0 = now_s();
		if (write(sv[0], "B\n", 2) != 2)
			return 1;
		read_n(sv[0], BIG);
		tr += now_s() - t0;
	}
	printf("bench: ctl_cloud_3.6MB_transfer %.0f MB/s\n", NB * BIG / tb / 1e6);
	printf("bench: ctl_cloud_3.6MB_raw_socket %.0f MB/s\n", NB * BIG / tr / 1e6);
	printf("bench: ctl_cloud_transfer_time_ratio %.2f x (ctl over raw socket)\n", tb / tr);
	cl_ctl_close(c);
	close(sv[0]);
	pthread_join(rt, NULL);
	close(sv[1]);
	atomic_store(&run, false);
	pthread_join(th, NULL);
	cl_ctl_server_destroy(srv);
	cl_evloop_destroy(loop);
	rmdir(dir);

	/* the top view of a 300k-point scan: a 400 x 300 mm pallet at 0.7 mm spacing, four 60 x 40 x 8 boxes */
	cl_cloud cloud;
	cl_cloud_init(&cloud, 300000, false);
	for (double x = 0; x < 400; x += 0.7)
		for (double y = 0; y < 300; y += 0.7) {
			int box = ((int)(x / 100) % 2 == 0) && ((int)(y / 75) % 2 == 0) && (x - 100 * (int)(x / 100)) < 60 &&
				  (y - 75 * (int)(y / 75)) < 40;
			float q[3] = { (float)x, (float)y, box ? 8.0f : 0.0f };
			cl_cloud_push(&cloud, q, NULL);
		}
	cl_view_params vp;
	cl_view_params_default(&vp);
	double best_view = 1e9, best_pass = 1e9;
	volatile double sink = 0;
	for (int rep = 0; rep < 5; rep++) {
		double t0 = now_s();
		cl_view_image img;
		cl_view_info info;
		if (cl_view_top(&cloud, NULL, 0, &vp, &img, &info) < 0)
			return 1;
		cl_view_image_finish(&img);
		double t = now_s() - t0;
		best_view = t < best_view ? t : best_view;
		t0 = now_s();
		double s = 0;
		for (size_t i = 0; i < cloud.n; i++)
			s += cloud.xyz[3 * i + 2];
		sink += s;
		t = now_s() - t0;
		best_pass = t < best_pass ? t : best_pass;
	}
	printf("bench: view_top_%zuk_points %.1f ms\n", cloud.n / 1000, best_view * 1e3);
	printf("bench: view_top_vs_one_pass_over_points %.0f x\n", best_view / best_pass);
	cl_cloud_finish(&cloud);
	json_decref(status_like);
	free(big_payload);
	return 0;
}
