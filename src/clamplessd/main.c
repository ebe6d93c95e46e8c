/* clamplessd: the cell controller daemon. See docs/daemon.md. */
#include "ctl.h"
#include "daemon.h"

#include "clampless/calib.h"
#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/notify.h"
#include "clampless/version.h"

#include <errno.h>
#include <math.h>
#include <getopt.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/mman.h>
#include <unistd.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessd --config FILE [-o key=value]... [--cycles N] [--check]\n"
		   "  --config FILE   cell configuration (libconfig format), e.g. /etc/clampless/clampless.conf\n"
		   "  -o key=value    override one setting, e.g. -o modbus.port=1502 (repeatable)\n"
		   "  --cycles N      stop after N cycles (0: run until stopped)\n"
		   "  --check         load and check the configuration, recipe and models, then exit\n"
		   "Signals: SIGTERM/SIGINT stop at a safe point (twice: at once), SIGHUP reloads recipe and models\n"
		   "between cycles (a bad file is rejected and the old one kept).\n");
}

/* ---- models and recipe ---- */

void daemon_free_models(cl_recipe *recipe, cl_match *matcher, cl_mesh *meshes)
{
	if (meshes && recipe)
		for (int i = 0; i < recipe->n_models; i++)
			cl_mesh_finish(&meshes[i]);
	free(meshes);
	cl_match_destroy(matcher);
	cl_recipe_destroy(recipe);
}

int daemon_load_recipe(struct daemon *d, cl_recipe **out_recipe, cl_match **out_matcher, cl_mesh **out_meshes)
{
	const char *rel;
	char path[512];
	int rc = cl_config_string(d->cfg, "daemon.recipe", NULL, &rel);
	if (rc == 0 && !rel)
		rc = cl_config_require(d->cfg, "daemon.recipe");
	if (rc < 0 || (rc = cl_config_resolve_path(d->cfg, rel, path, sizeof path)) < 0)
		return rc;
	cl_recipe *recipe = NULL;
	cl_match *matcher = NULL;
	cl_mesh *meshes = NULL;
	if ((rc = cl_recipe_load(path, &recipe)) < 0)
		return rc;
	if ((rc = cl_match_create(&d->match_params, &matcher)) < 0)
		goto err;
	meshes = calloc((size_t)recipe->n_models, sizeof *meshes);
	if (!meshes) {
		rc = cl_errorf(-ENOMEM, "out of memory");
		goto err;
	}
	for (int i = 0; i < recipe->n_models; i++) {
		const cl_recipe_model *m = &recipe->models[i];
		double store[64][9];
		cl_match_symmetry sym = { 0 };
		if (m->symmetry[0] && (rc = cl_match_symmetry_parse(m->symmetry, &sym, store)) < 0)
			goto err;
		if ((rc = cl_mesh_read(m->file, &meshes[i])) < 0)
			goto err;
		if ((rc = cl_match_add_mesh(matcher, m->name, &meshes[i], m->symmetry[0] ? &sym : NULL)) < 0)
			goto err;
	}
	*out_recipe = recipe;
	*out_matcher = matcher;
	*out_meshes = meshes;
	cl_info("recipe %s (%s): %d steps, %d models", recipe->name, path, recipe->n_steps, recipe->n_models);
	return 0;
err:
	daemon_free_models(recipe, matcher, meshes);
	return rc;
}

int daemon_reload(struct daemon *d)
{
	cl_notify_reloading();
	cl_recipe *r;
	cl_match *m;
	cl_mesh *meshes;
	int rc = daemon_load_recipe(d, &r, &m, &meshes);
	if (rc < 0) {
		cl_err("reload rejected, keeping recipe %s: %s", d->recipe->name, cl_err_msg());
		if (d->journal) {
			json_t *why = json_pack("{s:s, s:I}", "why", cl_err_msg(), "cycle", (json_int_t)d->cycle);
			cl_journal_append(d->journal, "reload_rejected", why); /* append copies; it does not take why */
			json_decref(why);
		}
	} else {
		cycle_match_stop(d); /* between cycles nothing runs; a scan session belongs to the old matcher */
		cl_match_scan_destroy(d->scan);
		d->scan = NULL;
		daemon_free_models(d->recipe, d->matcher, d->meshes);
		d->recipe = r;
		d->matcher = m;
		d->meshes = meshes;
		cl_notice("reloaded: recipe %s", r->name);
	}
	cl_notify_ready("reloaded");
	return rc;
}

/* ---- configuration ---- */

static int load_settings(struct daemon *d)
{
	static const char *const known[] = { "recipe", "journal", "cycles", "poll_ms", "settle_ms", "vacuum_timeout_ms",
					      "motion_timeout_ms", "move_speed_mm_s", "approach_speed_mm_s", "ring_slots",
					      "rt_priority", "mlockall", "alarm_reset_s", "pose_wait_ms", "scan_dir", "ctl_socket", "pose_time", "camera_between_scans",
					      "ctl_group", "match_during_sweep", "pose_source", "max_profile_gap_mm", NULL };
	int rc;
	if ((rc = cl_config_check_keys(d->cfg, "daemon", known)) < 0)
		return rc;
	if ((rc = cl_cell_geometry_from_config(d->cfg, "cell", &d->cell)) < 0 ||
	    (rc = cl_planner_limits_from_config(d->cfg, "planner", &d->limits)) < 0)
		return rc;
	cl_triangulate_params_default(&d->tri);
	if ((rc = cl_triangulate_params_from_config(d->cfg, &d->tri)) < 0)
		return rc;
	d->line = cl_laserline_params_default();
	if ((rc = cl_laserline_params_from_config(d->cfg, "laserline", &d->line)) < 0)
		return rc;
	cl_match_params_default(&d->match_params);
	long long v;
	double x;
	static const char *const sweep_keys[] = { "height", "yaw_deg", "start", "end", "speed_mm_s", NULL };
	double yaw_deg;
	if ((rc = cl_config_check_keys(d->cfg, "sweep", sweep_keys)) < 0 ||
	    (rc = cl_config_require(d->cfg, "sweep.start")) < 0 || (rc = cl_config_require(d->cfg, "sweep.end")) < 0 ||
	    (rc = cl_config_doubles(d->cfg, "sweep.start", d->sweep_start, 2)) < 0 ||
	    (rc = cl_config_doubles(d->cfg, "sweep.end", d->sweep_end, 2)) < 0 ||
	    (rc = cl_config_double(d->cfg, "sweep.height", 300, 50, 2000, &d->sweep_height)) < 0 ||
	    (rc = cl_config_double(d->cfg, "sweep.yaw_deg", 0, -360, 360, &yaw_deg)) < 0 ||
	    (rc = cl_config_double(d->cfg, "sweep.speed_mm_s", 100, 1, 2000, &d->sweep_speed)) < 0)
		return rc;
	d->sweep_yaw = yaw_deg * M_PI / 180;
	if ((rc = cl_config_double(d->cfg, "daemon.move_speed_mm_s", 500, 1, 5000, &d->move_speed)) < 0 ||
	    (rc = cl_config_double(d->cfg, "daemon.approach_speed_mm_s", 150, 1, 5000, &d->approach_speed)) < 0 ||
	    (rc = cl_config_double(d->cfg, "daemon.alarm_reset_s", 0, 0, 86400, &d->alarm_reset_s)) < 0)
		return rc;
	/* by default the matcher's clustering radius: a longer stretch unseen cuts a part in pieces */
	if ((rc = cl_config_double(d->cfg, "daemon.max_profile_gap_mm", cl_match_cluster_radius(&d->match_params), 0.1,
				   1000, &d->max_profile_gap_mm)) < 0)
		return rc;
	d->scan_speed = d->sweep_speed;
	if ((rc = cl_config_int(d->cfg, "daemon.settle_ms", 150, 0, 10000, &v)) < 0)
		return rc;
	d->settle_ms = (int)v;
	if ((rc = cl_config_int(d->cfg, "daemon.vacuum_timeout_ms", 1000, 10, 60000, &v)) < 0)
		return rc;
	d->vacuum_timeout_ms = (int)v;
	if ((rc = cl_config_int(d->cfg, "daemon.motion_timeout_ms", 30000, 0, 600000, &v)) < 0)
		return rc;
	d->motion_timeout_ms = (int)v;
	if ((rc = cl_config_int(d->cfg, "daemon.cycles", 0, 0, 1000000000, &v)) < 0)
		return rc;
	if (d->max_cycles == 0)
		d->max_cycles = (int)v;
	if ((rc = cl_config_double(d->cfg, "daemon.pose_wait_ms", 100, 1, 10000, &x)) < 0)
		return rc;
	d->acq.pose_wait_ns = (int64_t)(x * 1e6);
	if ((rc = cl_config_int(d->cfg, "daemon.rt_priority", 0, 0, 99, &v)) < 0)
		return rc;
	d->acq.rt_priority = (int)v;
	static const char *const pose_times[] = { "arrival", "robot_clock", NULL };
	int pose_time;
	if ((rc = cl_config_enum(d->cfg, "daemon.pose_time", pose_times, 1, &pose_time)) < 0)
		return rc;
	d->pose_time_robot_clock = pose_time == 1;
	/* stop: the camera streams from a scan's approach to its end only (matching gets the CPU and the link);
	 * stream: always (a camera slow to restart) */
	static const char *const between[] = { "stop", "stream", NULL };
	int keep_streaming;
	if ((rc = cl_config_enum(d->cfg, "daemon.camera_between_scans", between, 0, &keep_streaming)) < 0)
		return rc;
	d->acq.stop_between_scans = keep_streaming == 0;
	/* the clusters the laser has left behind are matched while it sweeps (cl_match_scan): what is left after
	 * it is the last clusters, not the whole pallet */
	if ((rc = cl_config_bool(d->cfg, "daemon.match_during_sweep", true, &d->match_during_sweep)) < 0)
		return rc;
	const char *scan_dir;
	if ((rc = cl_config_string(d->cfg, "daemon.scan_dir", "", &scan_dir)) < 0)
		return rc;
	if (*scan_dir && (rc = cl_config_resolve_path(d->cfg, scan_dir, d->scan_dir, sizeof d->scan_dir)) < 0)
		return rc;
	return 0;
}

static int load_camera_model(struct daemon *d)
{
	const char *rel;
	int rc = cl_config_string(d->cfg, "cell.camera_calibration", NULL, &rel);
	if (rc < 0)
		return rc;
	if (!rel) {
		cl_warn("%s: no cell.camera_calibration: using the simulated cell's nominal camera", cl_config_name(d->cfg));
		cl_camera_model_default_cell(&d->camera_model);
		return 0;
	}
	char path[512];
	if ((rc = cl_config_resolve_path(d->cfg, rel, path, sizeof path)) < 0)
		return rc;
	rc = cl_calib_load(path, &d->camera_model, 0); /* > 0: what it read; only an error matters */
	return rc < 0 ? rc : 0;
}

/* ---- the loop's callbacks ---- */

static void on_tick(cl_evloop *loop, uint64_t n, void *user)
{
	(void)loop;
	(void)n;
	cycle_tick(user);
}

static void on_wake(cl_evloop *loop, void *user)
{
	(void)loop;
	cycle_match_done(user);
}

static void on_signal(cl_evloop *loop, int signo, void *user)
{
	struct daemon *d = user;
	if (signo == SIGHUP) {
		cl_notice("SIGHUP: reloading recipe and models between cycles");
		d->reload_requested = true;
		return;
	}
	if (d->stop_requested || d->state == ST_WAIT_PALLET || d->state == ST_START || d->state == ST_ALARM ||
	    d->state == ST_FAULT_WAIT) {
		cl_notice("%s: stopping now", strsignal(signo));
		cl_evloop_stop(loop);
	} else {
		cl_notice("%s: stopping after the current step (again to stop at once)", strsignal(signo));
	}
	d->stop_requested = true;
	cl_notify_stopping();
}

static void on_cell_fd(cl_evloop *loop, int fd, uint32_t events, void *user)
{
	(void)user;
	/* Replies are read inside the poll; readability outside one means the peer closed or sent junk: the next
	 * poll finds out and reconnects. Stop watching it until then so the loop does not spin. */
	if (events & (EPOLLHUP | EPOLLERR | EPOLLIN))
		cl_evloop_del_fd(loop, fd);
}

static void on_cell_fd_change(cl_cell_io *io, int old_fd, int new_fd, void *user)
{
	(void)io;
	struct daemon *d = user;
	if (old_fd >= 0)
		cl_evloop_del_fd(d->loop, old_fd);
	if (new_fd >= 0)
		cl_evloop_add_fd(d->loop, new_fd, EPOLLRDHUP, on_cell_fd, d);
}

/* The CAN position stream: what arrived goes into the pose history (a bus-off or a socket error resets it). */
static void on_can(cl_evloop *loop, int fd, uint32_t events, void *user)
{
	(void)loop;
	(void)fd;
	(void)events;
	struct daemon *d = user;
	if (cl_pose_source_feed(d->pose_can, d->poses) < 0 && d->can_feed_errors++ % 1000 == 0)
		cl_warn("CAN pose source: %s (%llu errors)", cl_err_msg(), (unsigned long long)d->can_feed_errors);
}

/* daemon.pose_source = "can": the `can` section's interface, or "fd:N", a datagram socket inherited from the
 * parent carrying one struct can_frame a message (the simulated cell and its tests; docs/can.md). */
static int open_can(struct daemon *d)
{
	struct cl_can_params p;
	cl_can_params_default(&p);
	int rc = cl_can_params_from_config(d->cfg, "can", &p);
	if (rc < 0)
		return rc;
	if (!strncmp(p.ifname, "fd:", 3)) {
		char *end;
		long fd = strtol(p.ifname + 3, &end, 10);
		if (*end || end == p.ifname + 3 || fd < 0 || fd > 65535)
			return cl_errorf(-CL_EINVAL, "can.interface = \"%s\": expected an interface name or fd:N", p.ifname);
		rc = cl_can_open_fd((int)fd, &p, &d->can);
	} else {
		rc = cl_can_open(&p, &d->can);
	}
	if (rc < 0)
		return rc;
	d->can_scale_mm = p.position_scale_mm;
	if ((rc = cl_pose_source_open_can(d->can, NULL, &d->pose_can)) < 0 ||
	    (rc = cl_evloop_add_fd(d->loop, cl_can_fd(d->can), EPOLLIN, on_can, d)) < 0)
		return rc;
	cl_notice("poses from the CAN position stream on %s", p.ifname);
	return 0;
}

/* ---- main ---- */

int main(int argc, char **argv)
{
	static const struct option opts[] = {
		{ "config", required_argument, NULL, 'c' }, { "cycles", required_argument, NULL, 'n' },
		{ "check", no_argument, NULL, 'k' },        { "help", no_argument, NULL, 'h' },
		{ "version", no_argument, NULL, 'V' },      { NULL, 0, NULL, 0 },
	};
	struct daemon *d = calloc(1, sizeof *d);
	if (!d)
		return 1;
	const char *overrides[64];
	int n_over = 0, c;
	bool check_only = false;
	while ((c = getopt_long(argc, argv, "c:o:n:h", opts, NULL)) != -1) {
		switch (c) {
		case 'c':
			d->config_path = optarg;
			break;
		case 'o':
			if (n_over < 64)
				overrides[n_over++] = optarg;
			break;
		case 'n':
			d->max_cycles = atoi(optarg);
			break;
		case 'k':
			check_only = true;
			break;
		case 'V':
			printf("clamplessd %s (%s)\n", CL_VERSION, cl_build_backends());
			return 0;
		case 'h':
			usage(stdout);
			return 0;
		default:
			usage(stderr);
			return 2;
		}
	}
	if (!d->config_path) {
		usage(stderr);
		return 2;
	}
	int rc = cl_config_load(d->config_path, &d->cfg);
	for (int i = 0; rc == 0 && i < n_over; i++)
		rc = cl_config_override(d->cfg, overrides[i]);
	if (rc == 0)
		rc = load_settings(d);
	if (rc == 0)
		rc = load_camera_model(d);
	if (rc == 0)
		rc = daemon_load_recipe(d, &d->recipe, &d->matcher, &d->meshes);
	if (rc < 0 || check_only) {
		if (rc < 0)
			cl_err("%s", cl_err_msg());
		else
			printf("%s: configuration, camera model, recipe %s and %d models are fine\n", d->config_path,
			       d->recipe->name, d->recipe->n_models);
		daemon_free_models(d->recipe, d->matcher, d->meshes);
		cl_config_destroy(d->cfg);
		free(d);
		return rc < 0 ? 1 : 0;
	}
	bool want_lock = false;
	cl_config_bool(d->cfg, "daemon.mlockall", false, &want_lock);
	if (want_lock && mlockall(MCL_CURRENT | MCL_FUTURE) < 0)
		cl_warn("mlockall: %s: memory stays pageable", strerror(errno));
	if (d->acq.rt_priority > 0) {
		struct sched_param sp = { .sched_priority = d->acq.rt_priority };
		if (sched_setscheduler(0, SCHED_FIFO, &sp) < 0) {
			cl_warn("real-time priority %d refused (%s): acquisition runs at normal priority", d->acq.rt_priority,
				strerror(errno));
			d->acq.rt_priority = 0;
		} else {
			sp.sched_priority = 0;
			sched_setscheduler(0, SCHED_OTHER, &sp); /* only the acquisition thread runs real-time */
		}
	}

	/* journal */
	const char *jrel;
	char jpath[512];
	cl_journal_state js;
	if ((rc = cl_config_string(d->cfg, "daemon.journal", "/var/lib/clampless/journal.log", &jrel)) < 0 ||
	    (rc = cl_config_resolve_path(d->cfg, jrel, jpath, sizeof jpath)) < 0 ||
	    (rc = cl_journal_open(jpath, &d->journal, &js)) < 0) {
		cl_err("%s", cl_err_msg());
		return 1;
	}
	d->journal_path = jpath;
	if (js.torn)
		cl_warn("journal %s: %u torn record(s) ignored", jpath, js.torn);

	/* the loop first: signals are blocked before any thread starts, so threads inherit the mask */
	if ((rc = cl_evloop_create(&d->loop)) < 0 || (rc = cl_evloop_add_signal(d->loop, SIGTERM, on_signal, d)) < 0 ||
	    (rc = cl_evloop_add_signal(d->loop, SIGINT, on_signal, d)) < 0 ||
	    (rc = cl_evloop_add_signal(d->loop, SIGHUP, on_signal, d)) < 0 ||
	    (rc = cl_evloop_set_wake(d->loop, on_wake, d)) < 0) {
		cl_err("%s", cl_err_msg());
		return 1;
	}
	signal(SIGPIPE, SIG_IGN);

	/* devices */
	cl_posesync_params pp;
	cl_posesync_params_default(&pp);
	long long slots;
	if ((rc = cl_posesync_params_from_config(d->cfg, &pp)) < 0 || (rc = cl_posesync_create(&pp, &d->poses)) < 0 ||
	    (rc = cl_clocksync_create(0, 0, &d->robot_clock)) < 0 ||
	    (rc = cl_config_int(d->cfg, "daemon.ring_slots", 512, 4, 65536, &slots)) < 0 ||
	    (rc = cl_ringbuf_create(cl_profile3d_size(d->camera_model.width > d->camera_model.height ? d->camera_model.width
											   : d->camera_model.height),
				    (uint32_t)slots, &d->ring)) < 0 ||
	    (rc = cl_cloud_init(&d->cloud, 1 << 16, false)) < 0) {
		cl_err("%s", cl_err_msg());
		return 1;
	}
	if ((rc = cl_cell_io_open_config(d->cfg, "modbus", &d->io)) < 0) {
		cl_err("cell I/O: %s", cl_err_msg());
		return 1;
	}
	cl_cell_io_set_fd_callback(d->io, on_cell_fd_change, d);
	static const char *const pose_sources[] = { "modbus", "can", NULL };
	int pose_source;
	if ((rc = cl_config_enum(d->cfg, "daemon.pose_source", pose_sources, 0, &pose_source)) < 0 ||
	    (pose_source == 1 && (rc = open_can(d)) < 0)) {
		cl_err("pose source: %s", cl_err_msg());
		return 1;
	}
	if ((rc = cl_camera_open(NULL, d->cfg, "camera", &d->acq.cam)) < 0) {
		cl_err("camera: %s", cl_err_msg());
		return 1;
	}
	/* a per-pixel undistortion table: triangulation 2.3x faster on the acquisition path (bench_geometry) */
	cl_undistort_map *umap = NULL;
	if (cl_undistort_map_create(&d->camera_model, &umap) == 0)
		d->tri.map = umap;
	else
		cl_warn("undistortion map: %s: undistorting by iteration", cl_err_msg());
	d->acq.model = &d->camera_model;
	d->acq.tri = &d->tri;
	d->acq.line = &d->line;
	d->acq.cell = &d->cell;
	d->acq.poses = d->poses;
	d->acq.ring = d->ring;
	if ((rc = acq_start(&d->acq)) < 0) {
		cl_err("acquisition: %s", cl_err_msg());
		return 1;
	}

	cycle_init(d, &js);
	if ((rc = ctl_open(d)) < 0) {
		cl_err("control socket: %s", cl_err_msg());
		return 1;
	}
	long long poll_ms = 0;
	cl_config_int(d->cfg, "daemon.poll_ms", 0, 0, 1000, &poll_ms);
	if (poll_ms == 0)
		poll_ms = (long long)(cl_cell_io_poll_period_ms(d->io) + 0.5);
	if (poll_ms < 1)
		poll_ms = 1;
	d->poll_timer = cl_evloop_add_timer(d->loop, (uint32_t)poll_ms, on_tick, d);
	uint64_t wd = cl_notify_watchdog_usec();
	d->watchdog = wd > 0;
	d->watchdog_period_ns = (int64_t)wd * 1000;
	d->link_up = true;
	cl_notice("clamplessd %s: recipe %s, camera %s, polling the cell every %lld ms%s", CL_VERSION, d->recipe->name,
		  cl_camera_backend(d->acq.cam), poll_ms, d->watchdog ? ", systemd watchdog on" : "");
	cl_notify_ready("waiting for the robot");

	rc = cl_evloop_run(d->loop);

	/* safe state on the way out */
	cl_notice("stopping: %llu cycles, %llu parts placed, %llu skipped, %llu alarms", (unsigned long long)d->cycles_done,
		  (unsigned long long)d->parts_placed, (unsigned long long)d->parts_skipped, (unsigned long long)d->alarms);
	cycle_match_stop(d);
	cl_match_scan_destroy(d->scan);
	atomic_store(&d->acq.scanning, false);
	cl_cell_io_set_output(d->io, CL_OUT_LASER, false);
	cl_cell_io_set_output(d->io, CL_OUT_CONVEYOR, false);
	if (!d->holding)
		cl_cell_io_set_output(d->io, CL_OUT_VACUUM, false);
	ctl_close(d);
	acq_stop(&d->acq);
	cl_camera_close(d->acq.cam);
	cl_cell_io_close(d->io);
	cl_pose_source_close(d->pose_can);
	cl_can_close(d->can);
	cl_match_result_finish(&d->match_result);
	cl_cloud_finish(&d->cloud);
	cl_cloud_finish(&d->snap);
	cl_ringbuf_destroy(d->ring);
	cl_undistort_map_destroy(umap);
	cl_clocksync_destroy(d->robot_clock);
	cl_posesync_destroy(d->poses);
	cl_evloop_destroy(d->loop);
	cl_journal_close(d->journal);
	daemon_free_models(d->recipe, d->matcher, d->meshes);
	cl_config_destroy(d->cfg);
	free(d);
	return rc < 0 ? 1 : 0;
}
