/* clamplessd against cellsim, end to end: a full cycle, and every failure path the cell must survive.
 *
 * Each test starts a cellsim (a GigE Vision camera and a Modbus robot on loopback, faults switched through its
 * control socket) and a clamplessd on config/sim.conf, in a network namespace of this test's own when it runs as
 * root (so no other camera on the machine holds the GigE Vision port). The robot runs fast; the checks read
 * cellsim's report (the truth: what was picked and placed, and how far from target) and the daemon's journal. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/ctl.h"
#include "clampless/error.h"
#include "clampless/journal.h"
#include "support/proc.h"

#include <jansson.h>
#include <net/if.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <time.h>
#include <sys/wait.h>
#include <unistd.h>

struct cell {
	char dir[128];
	char sim_sock[100], ctl_sock[100], journal[200], report[200], truth[200], recipe[200];
	const char *scene; /* the first pallet (cellsim --scene); NULL: tests/data/scene_three.json */
	const char *sim_can_fd; /* cellsim --can-fd (its end of a socketpair); NULL: no CAN stream */
	int port;
	struct test_proc sim, daemon;
};

static bool have_programs;
static struct cell *current; /* stopped by the teardown when a test fails halfway */

static int private_network(void)
{
	if (geteuid() != 0 || unshare(CLONE_NEWNET) < 0)
		return -1;
	int fd = socket(AF_INET, SOCK_DGRAM, 0);
	struct ifreq ifr;
	memset(&ifr, 0, sizeof ifr);
	snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "lo");
	int rc = -1;
	if (fd >= 0 && ioctl(fd, SIOCGIFFLAGS, &ifr) == 0) {
		ifr.ifr_flags |= IFF_UP | IFF_RUNNING;
		rc = ioctl(fd, SIOCSIFFLAGS, &ifr);
	}
	if (fd >= 0)
		close(fd);
	return rc;
}

static int group_setup(void **state)
{
	(void)state;
	have_programs = test_have_program("cellsim") && test_have_program("clamplessd");
	if (private_network() < 0)
		fprintf(stderr, "test_daemon: not root or no network namespaces: sharing this machine's loopback\n");
	return 0;
}

/* Fast robot, a sweep that still gives ~1 mm profile spacing; one cycle unless the test says otherwise. */
static const char *const sim_fast[] = { "--set", "sim.robot.speed_max_mm_s=4000", "--set", "sim.conveyor.leave_s=0.2",
					"--set", "sim.conveyor.transfer_s=0.3", NULL };

static void cell_init(struct cell *c, const char *name)
{
	memset(c, 0, sizeof *c);
	snprintf(c->dir, sizeof c->dir, "/tmp/cl_test_daemon_%s_XXXXXX", name);
	assert_non_null(mkdtemp(c->dir));
	snprintf(c->sim_sock, sizeof c->sim_sock, "%.80s/sim.sock", c->dir);
	snprintf(c->ctl_sock, sizeof c->ctl_sock, "%.80s/ctl.sock", c->dir);
	snprintf(c->journal, sizeof c->journal, "%s/journal.log", c->dir);
	snprintf(c->report, sizeof c->report, "%s/report.json", c->dir);
	snprintf(c->truth, sizeof c->truth, "%s/truth.json", c->dir);
	snprintf(c->recipe, sizeof c->recipe, "config/recipes/demo.json");
}

static int teardown(void **state)
{
	(void)state;
	if (current) {
		test_proc_stop(&current->daemon, SIGKILL, 5000);
		test_proc_stop(&current->sim, SIGKILL, 5000);
		current = NULL;
	}
	return 0;
}

static void start_sim(struct cell *c, int seed, const char *fault)
{
	current = c;
	char seed_s[32];
	snprintf(seed_s, sizeof seed_s, "sim.seed=%d", seed); /* the later pallets, and the sensor noise */
	/* a known pallet (three parts lying as the recipe expects), so the checks do not hang on a random layout */
	const char *args[40] = { "--config", "config/sim.conf", "--modbus-port", "0", "--control", c->sim_sock,
				 "--report", c->report, "--truth", c->truth, "--scene",
				 c->scene ? c->scene : "tests/data/scene_three.json",
				 "--set", seed_s };
	int n = 14;
	for (int i = 0; sim_fast[i]; i++)
		args[n++] = sim_fast[i];
	if (fault) {
		args[n++] = "--fault";
		args[n++] = fault;
	}
	if (c->sim_can_fd) {
		args[n++] = "--can-fd";
		args[n++] = c->sim_can_fd;
	}
	args[n] = NULL;
	assert_int_equal(test_proc_start(&c->sim, c->dir, "cellsim", args), 0);
	char line[512];
	if (test_proc_wait_line(&c->sim, false, "cellsim: ready", 20000, line, sizeof line) < 0)
		fail_msg("cellsim did not start; see %s", c->sim.err_path);
	const char *m = strstr(line, "modbus=127.0.0.1:");
	assert_non_null(m);
	c->port = atoi(m + strlen("modbus=127.0.0.1:"));
	assert_true(c->port > 0);
}

static void start_daemon(struct cell *c, int cycles, const char *const *extra)
{
	static char port_o[64], journal_o[256], ctl_o[256], cycles_s[16], recipe_o[256];
	snprintf(port_o, sizeof port_o, "modbus.port=%d", c->port);
	snprintf(journal_o, sizeof journal_o, "daemon.journal=%s", c->journal);
	snprintf(ctl_o, sizeof ctl_o, "daemon.ctl_socket=%s", c->ctl_sock);
	snprintf(recipe_o, sizeof recipe_o, "daemon.recipe=%s%s", c->recipe[0] == '/' ? "" : "../", c->recipe);
	snprintf(cycles_s, sizeof cycles_s, "%d", cycles);
	const char *args[40] = { "--config", "config/sim.conf", "--cycles", cycles_s, "-o", port_o, "-o", journal_o,
				 "-o", ctl_o, "-o", recipe_o, "-o", "daemon.move_speed_mm_s=3000", "-o",
				 "daemon.approach_speed_mm_s=1000" };
	int n = 16;
	for (int i = 0; extra && extra[i]; i++)
		args[n++] = extra[i];
	args[n] = NULL;
	assert_int_equal(test_proc_start(&c->daemon, c->dir, "clamplessd", args), 0);
}

/* Send one line to cellsim's control socket; the reply must start with "ok". */
static void sim_cmd(struct cell *c, const char *cmd)
{
	int fd = socket(AF_UNIX, SOCK_STREAM, 0);
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	snprintf(a.sun_path, sizeof a.sun_path, "%s", c->sim_sock);
	assert_int_equal(connect(fd, (struct sockaddr *)&a, sizeof a), 0);
	char line[256], reply[512] = "";
	snprintf(line, sizeof line, "%s\n", cmd);
	assert_int_equal(write(fd, line, strlen(line)), (ssize_t)strlen(line));
	ssize_t r = read(fd, reply, sizeof reply - 1);
	close(fd);
	assert_true(r > 0);
	reply[r] = 0;
	if (strncmp(reply, "ok", 2) != 0)
		fail_msg("cellsim control '%s': %s", cmd, reply);
}

static int daemon_wait(struct cell *c, int timeout_ms)
{
	int st;
	if (test_proc_wait_exit(&c->daemon, timeout_ms, &st) < 0)
		return -1;
	return WIFEXITED(st) ? WEXITSTATUS(st) : 128 + WTERMSIG(st);
}

static json_t *stop_sim_report(struct cell *c)
{
	test_proc_stop(&c->sim, SIGTERM, 10000);
	json_error_t e;
	json_t *r = json_load_file(c->report, 0, &e);
	if (!r)
		fail_msg("cellsim report %s: %s", c->report, e.text);
	return r;
}

/* The common test: one cycle on the test pallet (scene: NULL for scene_three.json) with a cellsim fault (or NULL),
 * the daemon left to finish it; cellsim's report. */
static json_t *one_cycle(struct cell *c, const char *name, const char *scene, const char *fault)
{
	cell_init(c, name);
	c->scene = scene;
	start_sim(c, 11, fault);
	start_daemon(c, 1, NULL);
	assert_int_equal(daemon_wait(c, 120000), 0);
	return stop_sim_report(c);
}

static int events(json_t *report, const char *kind)
{
	json_t *ev = json_object_get(report, "events"), *e;
	size_t i;
	int n = 0;
	json_array_foreach(ev, i, e) n += !strcmp(json_string_value(json_object_get(e, "event")), kind);
	return n;
}

/* A place event of a part of this model. */
static bool place_of(json_t *report, const char *model)
{
	json_t *ev = json_object_get(report, "events"), *e;
	size_t i;
	json_array_foreach(ev, i, e) {
		const char *m = json_string_value(json_object_get(e, "model"));
		if (!strcmp(json_string_value(json_object_get(e, "event")), "place") && m && !strcmp(m, model))
			return true;
	}
	return false;
}

/* No part of the pallet was placed twice (cellsim counts each place of each part). */
static void assert_no_double_place(json_t *report)
{
	json_t *ev = json_object_get(report, "events"), *e;
	size_t i;
	int placed[4096] = { 0 };
	json_array_foreach(ev, i, e) {
		if (strcmp(json_string_value(json_object_get(e, "event")), "place"))
			continue;
		int pallet = (int)json_integer_value(json_object_get(e, "pallet"));
		int part = (int)json_integer_value(json_object_get(e, "part"));
		int k = (pallet % 64) * 64 + (part % 64);
		if (placed[k]++)
			fail_msg("part %d of pallet %d placed twice", part, pallet);
	}
}

struct jcount {
	const char *type;
	int n;
	int ok;
};

static int jcount_fn(json_t *rec, void *user)
{
	struct jcount *c = user;
	if (!strcmp(json_string_value(json_object_get(rec, "type")), c->type)) {
		c->n++;
		c->ok += json_is_true(json_object_get(rec, "ok"));
	}
	return 0;
}

static int journal_count(struct cell *c, const char *type, int *ok)
{
	struct jcount jc = { .type = type };
	cl_journal_read(c->journal, jcount_fn, &jc, NULL);
	if (ok)
		*ok = jc.ok;
	return jc.n;
}

/* The first scan's match: how many clusters it had, and how many of them were matched during the sweep. */
struct jmatch {
	int n, clusters, during;
};

static int jmatch_fn(json_t *rec, void *user)
{
	struct jmatch *m = user;
	if (!strcmp(json_string_value(json_object_get(rec, "type")), "detections") && m->n++ == 0) {
		m->clusters = (int)json_integer_value(json_object_get(rec, "clusters"));
		m->during = (int)json_integer_value(json_object_get(rec, "clusters_during_sweep"));
	}
	return 0;
}

/* The scans whose clouds were used: a scan too sparse is redone (the daemon's "redone"), and that look counts once. */
static int scans_used(struct cell *c)
{
	return journal_count(c, "scan", NULL) - test_count_lines(c->journal, "\"redone\":true");
}

/* Wait until the journal holds n records of a type. */
static int journal_wait(struct cell *c, const char *type, int n, int timeout_ms)
{
	for (int t = 0; t < timeout_ms; t += 50) {
		if (journal_count(c, type, NULL) >= n)
			return 0;
		struct timespec ts = { 0, 50000000 };
		nanosleep(&ts, NULL);
	}
	return -1;
}

#define SKIP_WITHOUT_PROGRAMS()                                                                   \
	do {                                                                                      \
		if (!have_programs) {                                                             \
			fprintf(stderr, "skipped: build/cellsim or build/clamplessd not built\n"); \
			skip();                                                                   \
		}                                                                                 \
	} while (0)

static void full_cycle_places_within_tolerance(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	json_t *r = one_cycle(&c, "full", NULL, NULL);
	int placed_ok = 0;
	assert_int_equal(journal_count(&c, "cycle_end", NULL), 1);
	journal_count(&c, "placed", &placed_ok);
	json_t *sum = json_object_get(r, "summary");
	int places = (int)json_integer_value(json_object_get(sum, "placed"));
	fprintf(stderr, "full cycle: %d placed (daemon says %d), place error mean %.3f mm / %.3f deg, max %.3f mm / %.3f deg\n",
		places, placed_ok, json_number_value(json_object_get(sum, "place_err_mm_mean")),
		json_number_value(json_object_get(sum, "place_err_deg_mean")),
		json_number_value(json_object_get(sum, "place_err_mm_max")),
		json_number_value(json_object_get(sum, "place_err_deg_max")));
	/* Every part lies as the recipe expects and clearly in view: every step is placed, within tolerance and as
	 * the daemon journals it; nothing skipped, no target refused. */
	int skipped = journal_count(&c, "skipped", NULL);
	fprintf(stderr, "full cycle: %d of 3 steps skipped (part not found)\n", skipped);
	assert_int_equal(skipped, 0);
	assert_int_equal(places, 3);
	assert_true(place_of(r, "plate"));
	assert_true(place_of(r, "bracket"));
	assert_true(place_of(r, "pin"));
	assert_int_equal(test_count_lines(c.journal, "refused"), 0);
	assert_int_equal(places, placed_ok); /* the daemon's record and the truth agree */
	/* the parts the laser passed first were matched while it swept on; the one it passed last after it */
	struct jmatch jm = { 0 };
	cl_journal_read(c.journal, jmatch_fn, &jm, NULL);
	fprintf(stderr, "full cycle: %d of %d clusters matched during the sweep\n", jm.during, jm.clusters);
	assert_true(jm.during >= 1 && jm.during < jm.clusters);
	assert_int_equal(events(r, "drop"), 0);
	assert_true(json_number_value(json_object_get(sum, "place_err_mm_max")) < 1.0);
	assert_true(json_number_value(json_object_get(sum, "place_err_deg_max")) < 2.5);
	assert_no_double_place(r);
	json_decref(r);
}

/* The sweep's poses from the CAN position stream (daemon.pose_source = "can", docs/can.md) instead of the Modbus
 * poll: cellsim sends the flange's position along the sweep line at 1 kHz on its end of a socketpair, the daemon
 * reads the other through the CAN driver's datagram seam (can.interface = "fd:N"; this kernel has no AF_CAN).
 * Without those positions no frame has a pose and the scan is empty: a placed cycle proves they were used. */
static void can_pose_source_full_cycle(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c;
	cell_init(&c, "can");
	int sv[2];
	assert_int_equal(socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv), 0);
	static char sim_fd[16], iface_o[64];
	snprintf(sim_fd, sizeof sim_fd, "%d", sv[0]);
	snprintf(iface_o, sizeof iface_o, "can.interface=fd:%d", sv[1]);
	c.sim_can_fd = sim_fd;
	start_sim(&c, 11, NULL);
	const char *extra[] = { "-o", "daemon.pose_source=can", "-o", iface_o, NULL };
	start_daemon(&c, 1, extra);
	close(sv[0]);
	close(sv[1]);
	assert_int_equal(daemon_wait(&c, 90000), 0);
	json_t *r = stop_sim_report(&c);
	json_t *sum = json_object_get(r, "summary");
	int placed_ok = 0;
	journal_count(&c, "placed", &placed_ok);
	fprintf(stderr, "CAN poses: %d placed, place error max %.3f mm / %.3f deg\n", placed_ok,
		json_number_value(json_object_get(sum, "place_err_mm_max")),
		json_number_value(json_object_get(sum, "place_err_deg_max")));
	assert_true(test_count_lines(c.daemon.err_path, "poses from the CAN position stream on fd:") == 1);
	/* the poses are what this test is about (full_cycle demands every part placed): a step the matcher flagged
	 * ambiguous on both looks is refused, not picked (a pin in one ASan CI run), and nothing else is skipped */
	int skipped = journal_count(&c, "skipped", NULL);
	assert_true(skipped <= 1);
	assert_int_equal(test_count_lines(c.journal, "ambiguous, 0 obstructed: none safe to pick"), skipped);
	assert_int_equal((int)json_integer_value(json_object_get(sum, "placed")), 3 - skipped);
	assert_int_equal(placed_ok, 3 - skipped);
	assert_true(json_number_value(json_object_get(sum, "place_err_mm_max")) < 1.0);
	assert_true(json_number_value(json_object_get(sum, "place_err_deg_max")) < 2.5);
	assert_no_double_place(r);
	json_decref(r);
}

/* The first pick slips and shoves the plate 5 mm (cellsim's nudge): the scan is stale, so the daemon looks again
 * and picks the plate where it lies now; nothing is skipped. */
static void missed_pick_rescans_and_picks_where_it_lies(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	json_t *r = one_cycle(&c, "nudge", NULL, "nudge");
	int picked_ok = 0, placed_ok = 0;
	int picks = journal_count(&c, "picked", &picked_ok);
	journal_count(&c, "placed", &placed_ok);
	json_t *sum = json_object_get(r, "summary");
	/* the latency is the first scan's, however many rescans the cycle took later */
	assert_int_equal(test_count_lines(c.journal, "\"latency_ms\":-"), 0);
	fprintf(stderr, "nudged pick: %d picks (%d ok), %d scans, %d placed, place error max %.3f mm\n", picks, picked_ok,
		journal_count(&c, "scan", NULL), placed_ok, json_number_value(json_object_get(sum, "place_err_mm_max")));
	/* the nudge makes one miss and a rescan; a scan's own bad fit can make one more, looked at again the same way
	 * (a lying pin's fit slid 1.8 mm along its axis in one CI run: 5 picks, 3 ok, 3 scans) */
	int misses = picks - picked_ok, rescans = test_count_lines(c.daemon.err_path, "missed pick: rescanning");
	assert_int_equal(test_count_lines(c.sim.err_path, "pick slipped (fault nudge)"), 1);
	assert_true(rescans >= 1 && rescans <= misses && misses <= 2);
	/* a scan that missed a part also gets its one more look before any pick (a plate unfound, once in CI) */
	int looks = test_count_lines(c.daemon.err_path, "rescanning the pallet once before skipping");
	assert_true(looks <= 1);
	assert_int_equal(scans_used(&c), 1 + rescans + looks);
	assert_int_equal(journal_count(&c, "skipped", NULL), 0);
	assert_int_equal((int)json_integer_value(json_object_get(sum, "placed")), 3);
	assert_int_equal(placed_ok, 3);
	assert_true(json_number_value(json_object_get(sum, "place_err_mm_max")) < 1.0);
	assert_no_double_place(r);
	json_decref(r);
}

/* The camera is stopped between scans; one that vanishes meanwhile (power-cycled while the robot picks) and comes
 * back is started again for the next pallet's scan, which completes: no camera trouble, no alarm. */
static void camera_power_cycled_between_scans(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "camidle");
	start_sim(&c, 11, NULL);
	start_daemon(&c, 2, NULL);
	if (journal_wait(&c, "picked", 1, 60000) < 0) /* the first scan is done: the camera is stopped now */
		fail_msg("no pick; see %s", c.daemon.err_path);
	sim_cmd(&c, "camera_stop now");
	struct timespec ts = { 0, 500000000 };
	nanosleep(&ts, NULL);
	sim_cmd(&c, "camera_start");
	assert_int_equal(daemon_wait(&c, 120000), 0);
	json_t *r = stop_sim_report(&c);
	int scans = journal_count(&c, "scan", NULL), ends = journal_count(&c, "cycle_end", NULL);
	fprintf(stderr, "camera power-cycled between scans: %d cycles, %d scans, %d alarms\n", ends, scans,
		journal_count(&c, "alarm", NULL));
	assert_int_equal(ends, 2);
	assert_true(scans >= 2); /* one a pallet, and one after a missed pick (if the matcher missed one) */
	assert_int_equal(test_count_lines(c.journal, "\"camera_lost\":true"), 0);
	assert_int_equal(test_count_lines(c.journal, "\"rescan\":1"), 0); /* no scan was redone for the camera */
	assert_int_equal(journal_count(&c, "alarm", NULL), 0);
	assert_no_double_place(r);
	json_decref(r);
}

/* The pallet lacks the pin the recipe's last step needs: the daemon looks once more, then skips that step and
 * finishes the cycle (a part that is not there costs one sweep, and is never "found"). */
static void missing_part_looked_for_once_then_skipped(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	json_t *r = one_cycle(&c, "nopin", "tests/data/scene_no_pin.json", NULL);
	int placed_ok = 0;
	journal_count(&c, "placed", &placed_ok);
	int scans = scans_used(&c), skipped = journal_count(&c, "skipped", NULL);
	fprintf(stderr, "no pin on the pallet: %d scans, %d placed, %d skipped\n", scans, placed_ok, skipped);
	assert_int_equal(test_count_lines(c.daemon.err_path, "rescanning the pallet once before skipping"), 1);
	assert_int_equal(scans, 2);
	assert_int_equal(skipped, 1);
	assert_int_equal(test_count_lines(c.journal, "no pin found"), 1);
	assert_int_equal(placed_ok, 2);
	assert_int_equal(journal_count(&c, "cycle_end", NULL), 1);
	assert_no_double_place(r);
	json_decref(r);
}

/* The first step's part is not on the pallet: its rescan starts in the tick the match ends. The control
 * socket must still hold the matched scan (it once kept the cloud the rescan had just emptied, through a null
 * pointer), and the other steps go on. */
static void first_step_missing_keeps_its_scan(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "noplate");
	c.scene = "tests/data/scene_no_plate.json";
	start_sim(&c, 11, NULL);
	static char sd[256]; /* the scans stay beside the logs: a failed look is judged on them */
	snprintf(sd, sizeof sd, "daemon.scan_dir=%s", c.dir);
	const char *const ex[] = { "-o", sd, NULL };
	start_daemon(&c, 1, ex);
	if (test_proc_wait_line(&c.daemon, true, "rescanning the pallet once before skipping", 90000, NULL, 0) < 0)
		fail_msg("no rescan for the missing plate; see %s", c.daemon.err_path);
	cl_ctl_client *cc;
	assert_int_equal(cl_ctl_connect(c.ctl_sock, 2000, &cc), 0);
	json_t *r;
	void *bin = NULL;
	size_t bin_len = 0;
	if (cl_ctl_request(cc, "cloud", NULL, 5000, &r, &bin, &bin_len) != 0)
		fail_msg("cloud: %s (%s)", cl_err_msg(), cl_ctl_client_error_code(cc));
	json_int_t points = json_integer_value(json_object_get(r, "points"));
	fprintf(stderr, "first step missing: the kept scan has %lld points (%s, cycle %lld)\n", (long long)points,
		json_string_value(json_object_get(r, "source")), (long long)json_integer_value(json_object_get(r, "cycle")));
	assert_true(points > 50000);
	assert_int_equal(bin_len, (size_t)points * 3 * sizeof(float));
	assert_string_equal(json_string_value(json_object_get(r, "source")), "cycle");
	json_decref(r);
	free(bin);
	cl_ctl_close(cc);
	assert_int_equal(daemon_wait(&c, 120000), 0);
	json_t *rep = stop_sim_report(&c);
	int placed_ok = 0;
	journal_count(&c, "placed", &placed_ok);
	fprintf(stderr, "first step missing: %d placed, %d skipped, %d scans\n", placed_ok,
		journal_count(&c, "skipped", NULL), journal_count(&c, "scan", NULL));
	assert_int_equal(test_count_lines(c.journal, "no plate found"), 1); /* skipped once, after one more look */
	assert_true(placed_ok >= 1); /* the steps after it go on (full_cycle demands every part placed) */
	assert_no_double_place(rep);
	json_decref(rep);
}

static void modbus_dropped_mid_cycle_resumes(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "modbus");
	start_sim(&c, 11, NULL);
	start_daemon(&c, 1, NULL);
	if (journal_wait(&c, "plan", 1, 60000) < 0)
		fail_msg("no pick planned; see %s", c.daemon.err_path);
	sim_cmd(&c, "drop_modbus 800");
	assert_int_equal(daemon_wait(&c, 90000), 0);
	json_t *r = stop_sim_report(&c);
	assert_true(test_count_lines(c.daemon.err_path, "cell link lost") >= 1);
	int placed_ok = 0;
	journal_count(&c, "placed", &placed_ok);
	assert_true(placed_ok >= 1);
	assert_int_equal((int)json_integer_value(json_object_get(json_object_get(r, "summary"), "placed")), placed_ok);
	assert_no_double_place(r);
	json_decref(r);
}

static void camera_stopped_mid_sweep_rescans(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "camera");
	start_sim(&c, 11, "camera_stop_mid_sweep");
	start_daemon(&c, 1, NULL);
	if (test_proc_wait_line(&c.daemon, true, "rescanning once", 60000, NULL, 0) < 0)
		fail_msg("the broken scan was not noticed; see %s", c.daemon.err_path);
	sim_cmd(&c, "camera_start"); /* the camera is back (power-cycled): the rescan must find it */
	assert_int_equal(daemon_wait(&c, 120000), 0);
	json_t *r = stop_sim_report(&c);
	assert_true(journal_count(&c, "scan", NULL) >= 2); /* the broken one, then the rescan */
	assert_true(test_count_lines(c.daemon.err_path, "rescanning once") >= 1);
	assert_no_double_place(r);
	json_decref(r);
}

/* The scans' records: how sparse each was and how fast it swept. */
struct jscans {
	int n;
	double gap[4], speed[4];
	bool sparse[4];
};

static int jscans_fn(json_t *rec, void *user)
{
	struct jscans *j = user;
	if (!strcmp(json_string_value(json_object_get(rec, "type")), "scan") && j->n < 4) {
		j->gap[j->n] = json_number_value(json_object_get(rec, "max_gap_mm"));
		j->speed[j->n] = json_number_value(json_object_get(rec, "speed_mm_s"));
		j->sparse[j->n] = json_is_true(json_object_get(rec, "sparse"));
		j->n++;
	}
	return 0;
}

/* The camera keeps a quarter of its rate during the first sweep (a saturated link): ~4 mm between profiles. The
 * daemon must not match that scan as if it were whole: it rescans, slower, and places everything from that. */
static void slow_camera_rescans_slower(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	json_t *r = one_cycle(&c, "slowcam", NULL, "camera_slow");
	struct jscans js = { 0 };
	cl_journal_read(c.journal, jscans_fn, &js, NULL);
	fprintf(stderr, "slow camera: %d scans:", js.n);
	for (int i = 0; i < js.n; i++)
		fprintf(stderr, " %.2f mm gap at %.0f mm/s%s", js.gap[i], js.speed[i], js.sparse[i] ? " (sparse)" : "");
	fprintf(stderr, "\n");
	assert_int_equal(js.n, 2);
	assert_true(js.sparse[0] && js.gap[0] > 3.0 && js.speed[0] == 100.0);
	assert_true(js.speed[1] < 0.9 * js.speed[0]);
	assert_true(test_count_lines(c.daemon.err_path, "scan too sparse") == 1);
	json_t *sum = json_object_get(r, "summary");
	if (!js.sparse[1]) {
		assert_true(js.gap[1] <= 3.0);
		assert_int_equal(json_integer_value(json_object_get(sum, "placed")), 3);
	} else {
		/* The slowed redo's frames came at the camera's full rate, but a machine this loaded (ASan) can still
		 * lose a few in a row: then it is matched as it is, never a third sweep. */
		fprintf(stderr, "slow camera: the redo had a hole as well (frames lost on a loaded machine)\n");
		assert_int_equal(test_count_lines(c.daemon.err_path, "the rescan is too sparse as well"), 1);
	}
	assert_int_equal(journal_count(&c, "alarm", NULL), 0);
	assert_no_double_place(r);
	json_decref(r);
}

static void vacuum_lost_in_transfer_alarms(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "vacuum");
	start_sim(&c, 11, "vacuum_loss");
	start_daemon(&c, 1, NULL);
	if (journal_wait(&c, "alarm", 1, 90000) < 0)
		fail_msg("no alarm after the vacuum was lost; see %s", c.daemon.err_path);
	assert_true(test_count_lines(c.daemon.err_path, "vacuum lost") >= 1);
	/* in alarm the robot stands still and nothing more is placed */
	test_proc_stop(&c.daemon, SIGTERM, 10000);
	json_t *r = stop_sim_report(&c);
	assert_true(events(r, "drop") >= 1);
	assert_no_double_place(r);
	json_decref(r);
}

static void killed_and_restarted_continues_from_journal(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "restart");
	start_sim(&c, 11, NULL);
	start_daemon(&c, 1, NULL);
	if (journal_wait(&c, "picked", 1, 60000) < 0)
		fail_msg("nothing picked; see %s", c.daemon.err_path);
	test_proc_stop(&c.daemon, SIGKILL, 5000); /* mid-transfer: a part on the cup */
	start_daemon(&c, 1, NULL);
	assert_int_equal(daemon_wait(&c, 90000), 0);
	json_t *r = stop_sim_report(&c);
	assert_true(test_count_lines(c.daemon.err_path, "was open at start-up") >= 1);
	int placed_ok = 0;
	journal_count(&c, "placed", &placed_ok);
	assert_int_equal(journal_count(&c, "cycle_end", NULL), 1);
	assert_int_equal((int)json_integer_value(json_object_get(json_object_get(r, "summary"), "placed")), placed_ok);
	assert_int_equal(events(r, "drop"), 0);
	assert_no_double_place(r);
	json_decref(r);
}

static void bad_recipe_on_sighup_is_rejected(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "sighup");
	/* a copy of the recipe in the test's folder, its model paths made absolute */
	snprintf(c.recipe, sizeof c.recipe, "%.150s/recipe.json", c.dir);
	char cwd[256], cmd[1024];
	assert_non_null(getcwd(cwd, sizeof cwd));
	snprintf(cmd, sizeof cmd, "sed 's|\\.\\./models/|%s/config/models/|' config/recipes/demo.json > %s", cwd, c.recipe);
	assert_int_equal(system(cmd), 0);
	start_sim(&c, 11, NULL);
	start_daemon(&c, 1, NULL);
	if (test_proc_wait_line(&c.daemon, true, "clamplessd 0", 30000, NULL, 0) < 0)
		fail_msg("daemon did not start; see %s", c.daemon.err_path);
	FILE *f = fopen(c.recipe, "w");
	fputs("{\"recipe\": \"broken\", \"models\": {", f); /* torn */
	fclose(f);
	kill(c.daemon.pid, SIGHUP);
	assert_int_equal(daemon_wait(&c, 90000), 0);
	json_t *r = stop_sim_report(&c);
	assert_true(test_count_lines(c.daemon.err_path, "reload rejected, keeping recipe demo") >= 1);
	assert_int_equal(journal_count(&c, "reload_rejected", NULL), 1);
	assert_int_equal(journal_count(&c, "cycle_end", NULL), 1);
	json_decref(r);
}

static void notify_socket_gets_ready_and_watchdog(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c; /* static: the teardown stops its processes after the test returns */
	cell_init(&c, "notify");
	char path[100];
	snprintf(path, sizeof path, "%.80s/notify.sock", c.dir);
	int fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	snprintf(a.sun_path, sizeof a.sun_path, "%s", path);
	assert_int_equal(bind(fd, (struct sockaddr *)&a, sizeof a), 0);
	struct timeval tv = { 1, 0 };
	setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
	start_sim(&c, 11, NULL);
	setenv("NOTIFY_SOCKET", path, 1);
	setenv("WATCHDOG_USEC", "400000", 1);
	start_daemon(&c, 1, NULL);
	unsetenv("NOTIFY_SOCKET");
	unsetenv("WATCHDOG_USEC");
	bool ready = false;
	int watchdogs = 0;
	for (int i = 0; i < 60 && !(ready && watchdogs >= 3); i++) {
		char msg[512];
		ssize_t n = recv(fd, msg, sizeof msg - 1, 0);
		if (n <= 0)
			continue;
		msg[n] = 0;
		ready |= strstr(msg, "READY=1") != NULL;
		watchdogs += strstr(msg, "WATCHDOG=1") != NULL;
	}
	close(fd);
	test_proc_stop(&c.daemon, SIGTERM, 20000);
	json_t *r = stop_sim_report(&c);
	json_decref(r);
	assert_true(ready);
	assert_true(watchdogs >= 3);
}

/* The real-cell template that `make install` puts at /etc/clampless/clampless.conf: it names its missing camera
 * calibration (a fresh install, before `clamplessctl calib`), and passes --check once there is one. */
static void installed_template_checks(void **state)
{
	(void)state;
	SKIP_WITHOUT_PROGRAMS();
	static struct cell c;
	cell_init(&c, "template");
	struct test_proc p;
	int status = 0;
	const char *bare[] = { "--config", "config/clampless.conf", "--check", NULL };
	assert_int_equal(test_proc_start(&p, c.dir, "clamplessd", bare), 0);
	assert_int_equal(test_proc_wait_exit(&p, 30000, &status), 0);
	assert_true(WIFEXITED(status) && WEXITSTATUS(status) != 0);
	assert_true(test_count_lines(p.err_path, "config/camera.yml: cannot open") >= 1);
	const char *calibrated[] = { "--config", "config/clampless.conf", "-o", "cell.camera_calibration=\"camera_sim.yml\"",
				     "--check", NULL };
	assert_int_equal(test_proc_start(&p, c.dir, "clamplessd", calibrated), 0);
	assert_int_equal(test_proc_wait_exit(&p, 30000, &status), 0);
	assert_true(WIFEXITED(status) && WEXITSTATUS(status) == 0);
	assert_true(test_count_lines(p.out_path, "are fine") + test_count_lines(p.err_path, "are fine") >= 1);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test_teardown(full_cycle_places_within_tolerance, teardown),
		cmocka_unit_test_teardown(missed_pick_rescans_and_picks_where_it_lies, teardown),
		cmocka_unit_test_teardown(can_pose_source_full_cycle, teardown),
		cmocka_unit_test_teardown(camera_power_cycled_between_scans, teardown),
		cmocka_unit_test_teardown(missing_part_looked_for_once_then_skipped, teardown),
		cmocka_unit_test_teardown(first_step_missing_keeps_its_scan, teardown),
		cmocka_unit_test_teardown(modbus_dropped_mid_cycle_resumes, teardown),
		cmocka_unit_test_teardown(camera_stopped_mid_sweep_rescans, teardown),
		cmocka_unit_test_teardown(slow_camera_rescans_slower, teardown),
		cmocka_unit_test_teardown(vacuum_lost_in_transfer_alarms, teardown),
		cmocka_unit_test_teardown(killed_and_restarted_continues_from_journal, teardown),
		cmocka_unit_test_teardown(bad_recipe_on_sighup_is_rejected, teardown),
		cmocka_unit_test_teardown(notify_socket_gets_ready_and_watchdog, teardown),
		cmocka_unit_test(installed_template_checks),
	};
	/* CL_TEST_FILTER=name runs one test (while debugging) */
	if (getenv("CL_TEST_FILTER"))
		cmocka_set_test_filter(getenv("CL_TEST_FILTER"));
	return cmocka_run_group_tests(tests, group_setup, NULL);
}
