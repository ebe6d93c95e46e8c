/* clamplessctl against a real clamplessd on cellsim: status counters, protocol errors, two clients at once, the
 * manual-mode gate, a manual scan with a fresh frame taken during it, the cloud (PLY with points on the true parts),
 * the top view from the daemon and offline (PNGs decoded), the log, a client that vanishes mid-reply and one that
 * never reads.
 *
 * cellsim starts with the e-stop pressed, so the cycle stays in `start` and the test owns the cell: manual mode,
 * e-stop off, `clamplessctl reset` (robot reset), scan. Skipped, with the reason, when build/cellsim or
 * build/clamplessd is missing, when the daemon does not open its control socket (ctl_open not wired yet), or
 * when another process holds the GigE Vision port. $CL_CLAMPLESSD names another daemon binary to test. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/ctl.h"
#include "clampless/error.h"
#include "clampless/mesh.h"
#include "clampless/recipe.h"

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>
#include <zlib.h>

#define CONFIG "config/sim.conf"

static struct {
	const char *skip;
	char skip_buf[256];
	char build[128], daemon[256], ctl[300];
	char dir[64], sock[128], simctl[128], truth[128], journal[128], dlog[128], simlog[128];
	pid_t sim, d;
	int lock;
	json_t *scan; /* the manual scan's reply */
} T;

static double now_s(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static void sleep_ms(int ms)
{
	struct timespec ts = { ms / 1000, (ms % 1000) * 1000000L };
	nanosleep(&ts, NULL);
}

static char *slurp(const char *path, size_t *len)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		return NULL;
	fseek(f, 0, SEEK_END);
	long n = ftell(f);
	fseek(f, 0, SEEK_SET);
	char *b = malloc((size_t)n + 1);
	size_t got = fread(b, 1, (size_t)n, f);
	fclose(f);
	b[got] = 0;
	if (len)
		*len = got;
	return b;
}

/* Run clamplessctl with `args`; stdout and stderr into out. Returns the exit status. */
static int ctl(char *out, size_t n, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
static int ctl(char *out, size_t n, const char *fmt, ...)
{
	char args[1024], cmd[2048];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(args, sizeof args, fmt, ap);
	va_end(ap);
	snprintf(cmd, sizeof cmd, "CLAMPLESS_CTL_SOCKET=%s %s %s 2>&1", T.sock, T.ctl, args);
	FILE *p = popen(cmd, "r");
	assert_non_null(p);
	size_t len = 0;
	size_t k;
	while (len + 1 < n && (k = fread(out + len, 1, n - 1 - len, p)) > 0)
		len += k;
	out[len] = 0;
	char sink[4096];
	while (fread(sink, 1, sizeof sink, p) > 0) {
	}
	int st = pclose(p);
	return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
}

static json_t *ctl_json(const char *fmt, const char *arg)
{
	static char out[1 << 20];
	int rc = ctl(out, sizeof out, fmt, arg);
	if (rc != 0)
		fail_msg("clamplessctl %s -> %d: %s", arg, rc, out);
	json_error_t e;
	json_t *j = json_loads(out, 0, &e);
	if (!j)
		fail_msg("clamplessctl %s: not JSON (%s): %.300s", arg, e.text, out);
	return j;
}

static int sim_command(const char *line)
{
	int fd = socket(AF_UNIX, SOCK_STREAM, 0);
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	memcpy(a.sun_path, T.simctl, strlen(T.simctl) + 1);
	if (connect(fd, (struct sockaddr *)&a, sizeof a) < 0) {
		close(fd);
		return -1;
	}
	char buf[256];
	int n = snprintf(buf, sizeof buf, "%s\n", line);
	if (write(fd, buf, (size_t)n) != n) {
		close(fd);
		return -1;
	}
	ssize_t r = read(fd, buf, sizeof buf - 1);
	close(fd);
	return r > 2 && !strncmp(buf, "ok", 2) ? 0 : -1;
}

/* Decode a PNG for real (chunks, CRCs, inflate, row filters): 0 and its size and channels. */
static int png_decode(const char *path, uint32_t *w, uint32_t *h, int *channels)
{
	size_t len;
	uint8_t *b = (uint8_t *)slurp(path, &len);
	if (!b || len < 8 || memcmp(b, "\x89PNG\r\n\x1a\n", 8)) {
		free(b);
		return -1;
	}
	size_t off = 8, idat_len = 0;
	uint8_t *idat = NULL;
	int ch = 0, ok = 0;
	while (off + 12 <= len) {
		uint32_t n = (uint32_t)b[off] << 24 | b[off + 1] << 16 | b[off + 2] << 8 | b[off + 3];
		if (off + 12 + n > len)
			break;
		const uint8_t *type = b + off + 4, *data = b + off + 8;
		uint32_t crc = (uint32_t)data[n] << 24 | data[n + 1] << 16 | data[n + 2] << 8 | data[n + 3];
		if (crc32(0, type, n + 4) != crc)
			break;
		if (!memcmp(type, "IHDR", 4)) {
			*w = (uint32_t)data[0] << 24 | data[1] << 16 | data[2] << 8 | data[3];
			*h = (uint32_t)data[4] << 24 | data[5] << 16 | data[6] << 8 | data[7];
			ch = data[9] == 0 ? 1 : data[9] == 2 ? 3 : data[9] == 6 ? 4 : 0;
			if (data[8] != 8 || data[12] != 0)
				ch = 0;
		} else if (!memcmp(type, "IDAT", 4)) {
			idat = realloc(idat, idat_len + n);
			memcpy(idat + idat_len, data, n);
			idat_len += n;
		} else if (!memcmp(type, "IEND", 4)) {
			ok = 1;
			break;
		}
		off += 12 + n;
	}
	int rc = -1;
	if (ok && ch && idat) {
		uLongf want = (uLongf)*h * (1 + (uLongf)*w * (uLongf)ch), got = want;
		uint8_t *raw = malloc(want + 1);
		if (uncompress(raw, &got, idat, idat_len) == Z_OK && got == want) {
			rc = 0;
			for (uint32_t r = 0; r < *h && rc == 0; r++)
				if (raw[(size_t)r * (1 + *w * (uint32_t)ch)] > 4)
					rc = -1; /* row filter type out of range */
		}
		free(raw);
	}
	*channels = ch;
	free(idat);
	free(b);
	return rc;
}

/* ---- the processes ---- */

static pid_t spawn(const char *log, char *const argv[])
{
	pid_t p = fork();
	if (p == 0) {
		int fd = open(log, O_WRONLY | O_CREAT | O_TRUNC, 0644);
		dup2(fd, 1);
		dup2(fd, 2);
		execv(argv[0], argv);
		_exit(127);
	}
	return p;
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

static int skip_with(const char *why)
{
	snprintf(T.skip_buf, sizeof T.skip_buf, "%s", why);
	T.skip = T.skip_buf;
	fprintf(stderr, "test_ctl_daemon: SKIPPED: %s\n", why);
	return 0;
}

static int setup(void **state)
{
	(void)state;
	const char *b = getenv("CL_BUILD") ? getenv("CL_BUILD") : "build";
	snprintf(T.build, sizeof T.build, "%s", b);
	snprintf(T.daemon, sizeof T.daemon, "%s", getenv("CL_CLAMPLESSD") ? getenv("CL_CLAMPLESSD") : "");
	if (!T.daemon[0])
		snprintf(T.daemon, sizeof T.daemon, "%s/clamplessd", b);
	snprintf(T.ctl, sizeof T.ctl, "%s/clamplessctl", b);
	char sim[160];
	snprintf(sim, sizeof sim, "%s/cellsim", b);
	if (access(sim, X_OK) || access(T.daemon, X_OK) || access(T.ctl, X_OK))
		return skip_with("build/cellsim, build/clamplessd or build/clamplessctl is missing (make all)");

	T.lock = open("/tmp/clampless-gige-127.0.0.1.lock", O_RDWR | O_CREAT, 0666);
	if (T.lock < 0 || flock(T.lock, LOCK_EX) < 0)
		return -1;
	for (int i = 0; i < 100 && port_busy(); i++)
		sleep_ms(100);
	if (port_busy())
		return skip_with("127.0.0.1:3956 (GigE Vision) is held by a process outside the lock");

	snprintf(T.dir, sizeof T.dir, "/tmp/test_ctl_daemon_XXXXXX");
	if (!mkdtemp(T.dir))
		return -1;
	snprintf(T.sock, sizeof T.sock, "%s/run/ctl.sock", T.dir);
	snprintf(T.simctl, sizeof T.simctl, "%s/sim.sock", T.dir);
	snprintf(T.truth, sizeof T.truth, "%s/truth.json", T.dir);
	snprintf(T.journal, sizeof T.journal, "%s/journal.log", T.dir);
	snprintf(T.dlog, sizeof T.dlog, "%s/daemon.log", T.dir);
	snprintf(T.simlog, sizeof T.simlog, "%s/sim.log", T.dir);

	char *sargv[] = { sim, "--config", CONFIG, "--modbus-port", "0", "--seed", "6", "--control", T.simctl,
			  "--truth", T.truth, "--fault", "estop", NULL };
	T.sim = spawn(T.simlog, sargv);
	int port = 0;
	for (double t0 = now_s(); now_s() - t0 < 20 && !port; sleep_ms(100)) {
		char *log = slurp(T.simlog, NULL);
		char *m = log ? strstr(log, "modbus=127.0.0.1:") : NULL;
		if (m && strchr(m, '\n'))
			port = atoi(m + strlen("modbus=127.0.0.1:"));
		free(log);
		if (waitpid(T.sim, NULL, WNOHANG) == T.sim) {
			T.sim = 0;
			break;
		}
	}
	if (!port) {
		fprintf(stderr, "cellsim did not get ready: see %s\n", T.simlog);
		return -1;
	}
	char o_port[64], o_journal[200], o_sock[200];
	snprintf(o_port, sizeof o_port, "modbus.port=%d", port);
	snprintf(o_journal, sizeof o_journal, "daemon.journal=%s", T.journal);
	snprintf(o_sock, sizeof o_sock, "daemon.ctl_socket=%s", T.sock);
	char *dargv[] = { T.daemon, "--config", CONFIG, "-o", o_port, "-o", o_journal, "-o", o_sock,
			  "-o", "ctl.max_output_mb=8", "-o", "ctl.stall_ms=2000", NULL };
	T.d = spawn(T.dlog, dargv);
	for (double t0 = now_s(); now_s() - t0 < 25; sleep_ms(100)) {
		cl_ctl_client *c;
		if (cl_ctl_connect(T.sock, 200, &c) == 0) {
			cl_ctl_close(c);
			return 0;
		}
		char *log = slurp(T.dlog, NULL);
		bool exited = waitpid(T.d, NULL, WNOHANG) == T.d;
		bool no_key = log && strstr(log, "ctl_socket") && exited;
		bool no_ctl = log && strstr(log, "polling the cell") && !strstr(log, "control socket");
		free(log);
		if (exited)
			T.d = 0;
		if (no_key || no_ctl)
			return skip_with("this clamplessd does not open the control socket (ctl_open / daemon.ctl_socket "
					 "not wired in src/clamplessd/main.c yet)");
		if (exited) {
			fprintf(stderr, "clamplessd exited: see %s\n", T.dlog);
			return -1;
		}
	}
	fprintf(stderr, "clamplessd did not open %s within 25 s: see %s\n", T.sock, T.dlog);
	return -1;
}

static void stop(pid_t *p, int sig)
{
	if (*p <= 0)
		return;
	kill(*p, sig);
	for (int i = 0; i < 50; i++) {
		if (i == 5)
			kill(*p, sig); /* the daemon stops after its current step, or at once when told twice */
		if (waitpid(*p, NULL, WNOHANG) == *p) {
			*p = 0;
			return;
		}
		sleep_ms(100);
	}
	kill(*p, SIGKILL);
	waitpid(*p, NULL, 0);
	*p = 0;
}

static int teardown(void **state)
{
	(void)state;
	stop(&T.d, SIGTERM);
	stop(&T.sim, SIGTERM);
	json_decref(T.scan);
	if (T.dir[0] && getenv("CL_KEEP")) {
		fprintf(stderr, "test_ctl_daemon: kept %s\n", T.dir);
	} else if (T.dir[0]) {
		char cmd[128];
		snprintf(cmd, sizeof cmd, "rm -rf %s", T.dir);
		if (system(cmd) != 0)
			fprintf(stderr, "could not remove %s\n", T.dir);
	}
	if (T.lock > 0)
		close(T.lock);
	return 0;
}

#define SKIP_IF_NEEDED()                                              \
	do {                                                          \
		if (T.skip) {                                         \
			print_message("skipped: %s\n", T.skip);       \
			skip();                                       \
		}                                                     \
	} while (0)

/* ---- the tests ---- */

static void status_reports_counters(void **state)
{
	(void)state;
	SKIP_IF_NEEDED();
	sleep_ms(500); /* some frames and polls */
	json_t *s = ctl_json("status --json%s", "");
	assert_string_equal(json_string_value(json_object_get(s, "state")), "start"); /* e-stop: waiting for the robot */
	assert_false(json_is_true(json_object_get(s, "manual")));
	json_t *cam = json_object_get(s, "camera"), *mb = json_object_get(s, "modbus"), *acq = json_object_get(s, "acquisition");
	assert_string_equal(json_string_value(json_object_get(cam, "backend")), "aravis");
	/* found at start (it streamed), then stopped: no scan is running or coming */
	assert_true(json_is_true(json_object_get(cam, "ok")));
	assert_true(json_is_true(json_object_get(cam, "stopped_between_scans")));
	assert_false(json_is_true(json_object_get(cam, "streaming")));
	assert_non_null(json_object_get(cam, "lost"));
	assert_non_null(json_object_get(acq, "frames"));
	assert_true(json_is_true(json_object_get(mb, "link_up")));
	assert_true(json_integer_value(json_object_get(mb, "polls")) > 10);
	assert_int_equal(json_integer_value(json_object_get(mb, "poll_errors")), 0);
	assert_non_null(json_object_get(mb, "reconnects"));
	assert_non_null(json_object_get(json_object_get(s, "ring"), "overflows"));
	assert_true(json_integer_value(json_object_get(json_object_get(s, "posesync"), "samples")) > 10);
	assert_true(json_is_true(json_object_get(json_object_get(json_object_get(s, "io"), "inputs"), "estop")));
	json_decref(s);
	char out[8192];
	assert_int_equal(ctl(out, sizeof out, "status"), 0);
	assert_non_null(strstr(out, "start for"));
	assert_non_null(strstr(out, "modbus"));
	assert_non_null(strstr(out, "reconnects"));
	assert_int_equal(ctl(out, sizeof out, "version --daemon"), 0);
	assert_non_null(strstr(out, "daemon: clamplessd"));
	assert_non_null(strstr(out, "aravis"));
	assert_int_equal(ctl(out, sizeof out, "status --bogus"), 2);
	assert_int_equal(ctl(out, sizeof out, "status --socket %s/nothing.sock", T.dir), 3);
}

static void answers_bad_requests_and_two_clients(void **state)
{
	(void)state;
	SKIP_IF_NEEDED();
	cl_ctl_client *a, *b;
	assert_int_equal(cl_ctl_connect(T.sock, 1000, &a), 0);
	assert_int_equal(cl_ctl_connect(T.sock, 1000, &b), 0);
	const char *bad[] = { "this is not json\n", "{\"v\":1,\"cmd\":\"launch_missiles\"}\n", "{\"v\":7,\"cmd\":\"status\"}\n",
			      "{\"v\":1,\"cmd\":\"frame\",\"args\":{\"fresh\":\"yes\"}}\n" };
	const char *codes[] = { CL_CTL_ERR_BAD_JSON, CL_CTL_ERR_UNKNOWN, CL_CTL_ERR_BAD_VERSION, CL_CTL_ERR_BAD_ARGS };
	for (int i = 0; i < 4; i++) {
		assert_int_equal(cl_ctl_client_send_raw(a, bad[i], strlen(bad[i]), 1000), 0);
		json_t *r;
		assert_int_equal(cl_ctl_client_read_reply(a, 2000, &r, NULL, NULL), 0);
		assert_true(json_is_false(json_object_get(r, "ok")));
		assert_string_equal(json_string_value(json_object_get(json_object_get(r, "error"), "code")), codes[i]);
		json_decref(r);
		/* the other client, at the same time, is served */
		assert_int_equal(cl_ctl_request(b, "version", NULL, 2000, &r, NULL, NULL), 0);
		assert_int_equal(json_integer_value(json_object_get(r, "protocol")), CL_CTL_VERSION);
		json_decref(r);
	}
	char big[3 * CL_CTL_MAX_LINE];
	memset(big, '{', sizeof big);
	big[sizeof big - 1] = '\n';
	assert_int_equal(cl_ctl_client_send_raw(a, big, sizeof big, 1000), 0);
	json_t *r;
	assert_int_equal(cl_ctl_client_read_reply(a, 2000, &r, NULL, NULL), 0);
	assert_string_equal(json_string_value(json_object_get(json_object_get(r, "error"), "code")), CL_CTL_ERR_TOO_LONG);
	json_decref(r);
	assert_int_equal(cl_ctl_request(a, "status", NULL, 2000, &r, NULL, NULL), 0); /* still usable */
	json_decref(r);
	cl_ctl_close(a);
	cl_ctl_close(b);
}

static void manual_mode_gates_motion_and_outputs(void **state)
{
	(void)state;
	SKIP_IF_NEEDED();
	char out[8192];
	assert_int_equal(ctl(out, sizeof out, "scan"), 1);
	assert_non_null(strstr(out, "manual mode"));
	assert_int_equal(ctl(out, sizeof out, "io set laser on"), 1);
	assert_non_null(strstr(out, "not_manual"));
	assert_int_equal(ctl(out, sizeof out, "io set warp_drive on"), 1);
	assert_int_equal(ctl(out, sizeof out, "io set laser maybe"), 2);
	assert_int_equal(ctl(out, sizeof out, "mode manual"), 0);
	assert_non_null(strstr(out, "manual"));
	assert_int_equal(ctl(out, sizeof out, "io set conveyor on"), 0);
	json_t *io = ctl_json("io --json%s", "");
	json_decref(io);
	assert_int_equal(ctl(out, sizeof out, "io set conveyor off"), 0);
	/* e-stop still pressed: a reset is refused, a scan too */
	assert_int_equal(ctl(out, sizeof out, "reset"), 1);
	assert_non_null(strstr(out, "e-stop"));
	assert_int_equal(ctl(out, sizeof out, "scan"), 1);
	assert_non_null(strstr(out, "busy"));
	/* released: the robot reset clears the fault */
	assert_int_equal(sim_command("estop off"), 0);
	sleep_ms(200);
	assert_int_equal(ctl(out, sizeof out, "reset"), 0);
	assert_non_null(strstr(out, "robot reset"));
	double t0 = now_s();
	bool ready = false;
	while (!ready && now_s() - t0 < 5) {
		json_t *j = ctl_json("io --json%s", "");
		ready = json_is_true(json_object_get(json_object_get(j, "inputs"), "robot_ready"));
		json_decref(j);
		if (!ready)
			sleep_ms(100);
	}
	assert_true(ready);
}

static void manual_scan_frame_cloud_view(void **state)
{
	(void)state;
	SKIP_IF_NEEDED();
	char scan_out[128], out[8192];
	snprintf(scan_out, sizeof scan_out, "%s/scan.json", T.dir);
	/* the scan in the background; meanwhile a fresh frame (a second client whose answer waits for the sweep)
	 * and a status that must come at once (the daemon's loop does not wait for either) */
	char cmd[1024];
	snprintf(cmd, sizeof cmd, "CLAMPLESS_CTL_SOCKET=%s %s scan --json --timeout 40000 > %s 2>&1", T.sock, T.ctl, scan_out);
	pid_t p = fork();
	if (p == 0) {
		execl("/bin/sh", "sh", "-c", cmd, (char *)NULL);
		_exit(127);
	}
	bool running = false;
	for (double t1 = now_s(); !running && now_s() - t1 < 5; sleep_ms(50)) {
		double t0 = now_s();
		cl_ctl_client *c;
		assert_int_equal(cl_ctl_connect(T.sock, 1000, &c), 0);
		json_t *r;
		assert_int_equal(cl_ctl_request(c, "status", NULL, 2000, &r, NULL, NULL), 0);
		assert_true(now_s() - t0 < 3.0); /* a stalled loop would never answer */
		running = strcmp(json_string_value(json_object_get(json_object_get(r, "ctl"), "manual_scan")), "idle") != 0;
		json_decref(r);
		cl_ctl_close(c);
	}
	assert_true(running);

	char frame[128];
	snprintf(frame, sizeof frame, "%s/frame.png", T.dir);
	assert_int_equal(ctl(out, sizeof out, "frame --fresh --timeout 15000 --json --out %s", frame), 0);
	json_t *fj = json_loads(out, 0, NULL);
	assert_non_null(fj);
	assert_int_equal(json_integer_value(json_object_get(fj, "width")), 1600);
	assert_int_equal(json_integer_value(json_object_get(fj, "height")), 1200);
	json_decref(fj);
	uint32_t w, h;
	int ch;
	assert_int_equal(png_decode(frame, &w, &h, &ch), 0);
	assert_int_equal(w, 1600);
	assert_int_equal(h, 1200);
	assert_int_equal(ch, 3);

	int st;
	assert_int_equal(waitpid(p, &st, 0), p);
	/* after the sweep, the last frame kept is one the line crosses */
	assert_int_equal(ctl(out, sizeof out, "frame --json --out %s", frame), 0);
	fj = json_loads(out, 0, NULL);
	assert_non_null(fj);
	assert_true(json_integer_value(json_object_get(fj, "line_found")) > 100);
	json_decref(fj);
	assert_int_equal(png_decode(frame, &w, &h, &ch), 0);
	char *sj = slurp(scan_out, NULL);
	if (!WIFEXITED(st) || WEXITSTATUS(st) != 0)
		fail_msg("clamplessctl scan: %s", sj);
	T.scan = json_loads(sj, 0, NULL);
	free(sj);
	assert_non_null(T.scan);
	json_int_t points = json_integer_value(json_object_get(T.scan, "points"));
	assert_true(points > 50000);
	json_t *dets = json_object_get(T.scan, "detections");
	assert_true(json_array_size(json_object_get(dets, "detections")) >= 1);
	/* the camera was started for the scan and stopped after it */
	json_t *s = ctl_json("status --json%s", "");
	json_t *acq = json_object_get(s, "acquisition");
	assert_true(json_integer_value(json_object_get(acq, "resumes")) >= 1);
	assert_true(json_integer_value(json_object_get(acq, "scanned")) > 50);
	assert_int_equal(json_integer_value(json_object_get(acq, "camera_errors")), 0);
	json_decref(s);

	/* the cloud: a PLY with the scan's points, and points on every true part */
	char ply[128];
	snprintf(ply, sizeof ply, "%s/cloud.ply", T.dir);
	assert_int_equal(ctl(out, sizeof out, "cloud --out %s", ply), 0);
	cl_cloud cloud;
	assert_int_equal(cl_cloud_read_ply(ply, &cloud), 0);
	assert_int_equal(cloud.n, (size_t)points);
	json_t *truth = json_load_file(T.truth, 0, NULL);
	assert_non_null(truth);
	cl_recipe *recipe;
	assert_int_equal(cl_recipe_load("config/recipes/demo.json", &recipe), 0);
	size_t i;
	json_t *part;
	json_array_foreach(json_object_get(truth, "parts"), i, part) {
		const char *model = json_string_value(json_object_get(part, "model"));
		int mi = cl_recipe_model_index(recipe, model);
		assert_true(mi >= 0);
		cl_mesh mesh;
		assert_int_equal(cl_mesh_read(recipe->models[mi].file, &mesh), 0);
		double m16[16];
		for (int k = 0; k < 16; k++)
			m16[k] = json_number_value(json_array_get(json_object_get(part, "T_P_M"), (size_t)k));
		cl_tf T_P_M;
		assert_int_equal(cl_tf_from_m16(m16, "truth", &T_P_M), 0);
		double lo[2] = { 1e9, 1e9 }, hi[2] = { -1e9, -1e9 };
		for (uint32_t v = 0; v < mesh.n_vertices; v++) {
			double pm[3] = { mesh.vertices[3 * v], mesh.vertices[3 * v + 1], mesh.vertices[3 * v + 2] }, pp[3];
			cl_tf_apply(&T_P_M, pm, pp);
			for (int k = 0; k < 2; k++) {
				lo[k] = pp[k] < lo[k] ? pp[k] : lo[k];
				hi[k] = pp[k] > hi[k] ? pp[k] : hi[k];
			}
		}
		size_t on = 0;
		for (size_t q = 0; q < cloud.n; q++) {
			const float *x = cloud.xyz + 3 * q;
			if (x[2] > 1.5f && x[0] > lo[0] + 2 && x[0] < hi[0] - 2 && x[1] > lo[1] + 2 && x[1] < hi[1] - 2)
				on++;
		}
		if (on < 50)
			fail_msg("true part %zu (%s) at (%.1f, %.1f): only %zu cloud points on it", i, model, T_P_M.t[0],
				 T_P_M.t[1], on);
		cl_mesh_finish(&mesh);
	}
	cl_recipe_destroy(recipe);
	json_decref(truth);
	cl_cloud_finish(&cloud);

	/* the view, from the daemon and offline from the files; both decode, same size */
	char png[128], png2[128], det[128];
	snprintf(png, sizeof png, "%s/view.png", T.dir);
	snprintf(png2, sizeof png2, "%s/view2.png", T.dir);
	snprintf(det, sizeof det, "%s/detections.json", T.dir);
	assert_int_equal(json_dump_file(dets, det, 0), 0);
	assert_int_equal(ctl(out, sizeof out, "view --json --out %s", png), 0);
	json_t *vj = json_loads(strchr(out, '{'), 0, NULL); /* progress lines come first (stderr) */
	assert_non_null(vj);
	assert_int_equal(json_integer_value(json_object_get(vj, "parts")),
			 (json_int_t)json_array_size(json_object_get(dets, "detections")));
	assert_int_equal(json_integer_value(json_object_get(vj, "parts_without_model")), 0);
	assert_int_equal(png_decode(png, &w, &h, &ch), 0);
	assert_int_equal(w, json_integer_value(json_object_get(vj, "width")));
	assert_int_equal(h, json_integer_value(json_object_get(vj, "height")));
	assert_int_equal(ch, 3);
	assert_true(w > 400 && h > 300);
	json_decref(vj);
	assert_int_equal(ctl(out, sizeof out, "view --out %s --cloud %s --detections %s --recipe config/recipes/demo.json", png2,
			     ply, det),
			 0);
	assert_non_null(strstr(out, "reading")); /* progress */
	uint32_t w2, h2;
	assert_int_equal(png_decode(png2, &w2, &h2, &ch), 0);
	assert_int_equal(w2, w);
	assert_int_equal(h2, h);
	assert_int_equal(ctl(out, sizeof out, "view --out %s --detections %s", png2, det), 2);
}

static void log_shows_the_manual_actions(void **state)
{
	(void)state;
	SKIP_IF_NEEDED();
	json_t *recs = ctl_json("log --json --cycles %s", "2");
	assert_true(json_array_size(recs) >= 3);
	int mode = 0, scan = 0, reset = 0;
	size_t i;
	json_t *x;
	json_array_foreach(recs, i, x) {
		const char *what = json_string_value(json_object_get(x, "what"));
		if (!what)
			continue;
		mode += !strcmp(what, "mode_manual");
		scan += !strcmp(what, "scan");
		reset += !strcmp(what, "robot_reset");
		assert_int_equal(json_integer_value(json_object_get(x, "uid")), getuid());
	}
	assert_int_equal(mode, 1);
	assert_int_equal(scan, 1);
	assert_int_equal(reset, 1);
	char arg[200];
	snprintf(arg, sizeof arg, "--journal %s --cycles 2", T.journal);
	json_t *file = ctl_json("log --json %s", arg);
	assert_int_equal(json_array_size(file), json_array_size(recs));
	json_decref(file);
	json_decref(recs);
}

static void vanishing_and_slow_clients_cannot_stall_it(void **state)
{
	(void)state;
	SKIP_IF_NEEDED();
	/* a client that asks for the cloud (megabytes) and goes after a few bytes */
	cl_ctl_client *c;
	assert_int_equal(cl_ctl_connect(T.sock, 1000, &c), 0);
	const char *q = "{\"v\":1,\"cmd\":\"cloud\"}\n";
	assert_int_equal(cl_ctl_client_send_raw(c, q, strlen(q), 1000), 0);
	char buf[200];
	struct pollfd pf = { .fd = cl_ctl_client_fd(c), .events = POLLIN };
	assert_int_equal(poll(&pf, 1, 10000), 1); /* the reply starts coming */
	assert_true(recv(cl_ctl_client_fd(c), buf, sizeof buf, 0) > 0);
	cl_ctl_close(c);
	/* a client that keeps asking and never reads: dropped at ctl.max_output_mb = 8 */
	cl_ctl_client *slow;
	assert_int_equal(cl_ctl_connect(T.sock, 1000, &slow), 0);
	for (int i = 0; i < 6; i++) {
		if (cl_ctl_client_send_raw(slow, q, strlen(q), 1000) < 0)
			break;
		double t0 = now_s();
		json_t *r;
		assert_int_equal(cl_ctl_connect(T.sock, 1000, &c), 0);
		assert_int_equal(cl_ctl_request(c, "status", NULL, 2000, &r, NULL, NULL), 0);
		assert_true(now_s() - t0 < 3.0); /* a stalled loop would never answer */
		json_decref(r);
		cl_ctl_close(c);
	}
	sleep_ms(100);
	json_t *s = ctl_json("status --json%s", "");
	json_t *ctlg = json_object_get(s, "ctl");
	assert_int_equal(json_integer_value(json_object_get(ctlg, "dropped_full")), 1);
	assert_true(json_integer_value(json_object_get(ctlg, "errors")) >= 5);
	json_decref(s);
	cl_ctl_close(slow);

	/* back to automatic */
	char out[4096];
	assert_int_equal(ctl(out, sizeof out, "mode auto"), 0);
	s = ctl_json("status --json%s", "");
	assert_false(json_is_true(json_object_get(s, "manual")));
	json_decref(s);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(status_reports_counters),
		cmocka_unit_test(answers_bad_requests_and_two_clients),
		cmocka_unit_test(manual_mode_gates_motion_and_outputs),
		cmocka_unit_test(manual_scan_frame_cloud_view),
		cmocka_unit_test(log_shows_the_manual_actions),
		cmocka_unit_test(vanishing_and_slow_clients_cannot_stall_it),
	};
	return cmocka_run_group_tests(tests, setup, teardown);
}
