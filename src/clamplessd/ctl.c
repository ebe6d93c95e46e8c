/* clamplessd's control socket: the handlers of docs/ctl.md on the daemon's state. Runs on the loop thread. */
#include "ctl.h"

#include "daemon.h"

#include "clampless/ctl.h"
#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/version.h"

#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#define TICK_MS 50
#define FRAME_WAITERS 8
#define SNAP_EVERY_NS 250000000 /* while sweeping, keep a copy of a scanned frame this fresh */
#define JOURNAL_READ_MAX (64LL << 20) /* `log` reads at most this much journal on the loop */

enum manual_scan { MS_IDLE, MS_GOTO, MS_SWEEP, MS_SETTLE, MS_DRAIN, MS_MATCH };
static const char *const ms_names[] = { "idle", "goto", "sweep", "settle", "drain", "match" };

struct frame_wait {
	uint64_t conn;
	json_t *id;
	int64_t deadline_ns;
	uint64_t after; /* served by the first frame copied after this count */
};

struct ctl {
	struct daemon *d;
	cl_ctl_server *srv;
	int timer;
	/* the last scanned frame, copied out of d->acq.snap_* (the acquisition thread's) */
	uint8_t *pixels;
	uint32_t width, height;
	float *pos;
	uint8_t *flags;
	uint32_t n_prof;
	uint8_t along_rows;
	uint64_t frame_id;
	int64_t frame_t_ns;
	bool have_frame;
	uint64_t n_frames; /* frames copied so far */
	uint32_t kept_found; /* columns with a line in the kept frame */
	int64_t armed_ns;
	struct frame_wait waiters[FRAME_WAITERS];
	int n_waiters;
	/* the last scan: its cloud and detections (from the cycle, or a manual scan) */
	cl_cloud cloud;
	json_t *detections; /* {"detections":[...], "unknown_clusters":..., ...} */
	bool have_scan;
	uint64_t scan_cycle;
	const char *scan_source;
	/* a manual scan */
	enum manual_scan ms;
	uint64_t ms_conn;
	json_t *ms_id;
	uint16_t ms_seq;
	int64_t ms_since_ns;
	int64_t ms_sweep_ns;
	pthread_t ms_thread;
	atomic_bool ms_done;
	int ms_rc;
	cl_match_result ms_result;
	char ms_err[256];
};

static const char *const commands[] = { "version", "status", "frame", "cloud", "detections", "log", "io",
					"io_set", "mode", "scan", "reset", NULL };

static int64_t now_ns(void)
{
	return cl_cell_io_now_ns();
}

static double ms_between(int64_t a, int64_t b)
{
	return a && b && b >= a ? (double)(b - a) / 1e6 : 0;
}

/* ---- helpers ---- */

static void journal(struct daemon *d, const char *what, const cl_ctl_peer *peer, json_t *extra)
{
	json_t *f = extra ? extra : json_object();
	json_object_set_new(f, "what", json_string(what));
	json_object_set_new(f, "pid", json_integer(peer ? peer->pid : 0));
	json_object_set_new(f, "uid", json_integer(peer ? peer->uid : 0));
	if (d->journal)
		cl_journal_append(d->journal, "manual", f);
	json_decref(f);
}

static const char *const output_names[] = { [CL_OUT_VACUUM] = "vacuum", [CL_OUT_CONVEYOR] = "conveyor",
					    [CL_OUT_LASER] = "laser", [CL_OUT_PALLET_RELEASE] = "pallet_release" };

static json_t *io_json(const struct daemon *d)
{
	const struct cl_cell_status *st = &d->st;
	json_t *out = json_object(), *in = json_object();
	for (int i = 0; i < CL_OUT_COUNT; i++)
		json_object_set_new(out, output_names[i], json_boolean(st->outputs >> i & 1));
	json_object_set_new(in, "vacuum_ok", json_boolean(st->vacuum_ok));
	json_object_set_new(in, "pallet_in_pos", json_boolean(st->pallet_in_pos));
	json_object_set_new(in, "robot_ready", json_boolean(st->robot_ready));
	json_object_set_new(in, "fault", json_boolean(st->fault_active));
	json_object_set_new(in, "estop", json_boolean(st->estop));
	double m16[16];
	cl_tf_to_m16(&st->T_W_T, m16);
	json_t *T = json_array();
	for (int k = 0; k < 16; k++)
		json_array_append_new(T, json_real(m16[k]));
	return json_pack("{s:b, s:f, s:o, s:o, s:s, s:s, s:i, s:i, s:o}", "valid", d->st_valid, "age_ms",
			 d->st_valid ? (double)(now_ns() - st->host_ns) / 1e6 : -1.0, "inputs", in, "outputs", out,
			 "robot_state", cl_cellmap_state_name(st->state), "robot_fault", cl_cellmap_fault_name(st->fault),
			 "ack_seq", st->ack_seq, "done_seq", st->done_seq, "T_W_T", T);
}

/* The matcher's result as the `clamplessctl match` JSON, each detection with its model's file. */
static json_t *detections_json(struct daemon *d, const cl_match_result *r)
{
	char *text = cl_match_result_json(d->matcher, r);
	json_t *j = text ? json_loads(text, 0, NULL) : NULL;
	free(text);
	if (!j)
		return NULL;
	json_t *list = json_object_get(j, "detections");
	for (size_t i = 0; i < json_array_size(list) && i < r->n_detections; i++) {
		const char *name = cl_match_model_name(d->matcher, r->detections[i].model);
		int mi = name ? cl_recipe_model_index(d->recipe, name) : -1;
		if (mi >= 0)
			json_object_set_new(json_array_get(list, i), "file", json_string(d->recipe->models[mi].file));
		json_object_set_new(json_array_get(list, i), "margin", json_real(r->detections[i].margin));
	}
	json_object_set_new(j, "points_used", json_integer((json_int_t)r->n_points_used));
	return j;
}

static int keep_scan(struct ctl *c, const char *source)
{
	struct daemon *d = c->d;
	if (cl_cloud_reserve(&c->cloud, d->cloud.n) < 0)
		return -ENOMEM;
	if (d->cloud.n) /* an empty sweep's cloud may have no buffer yet */
		memcpy(c->cloud.xyz, d->cloud.xyz, d->cloud.n * 3 * sizeof(float));
	c->cloud.n = d->cloud.n;
	c->have_scan = true;
	c->scan_cycle = d->cycle;
	c->scan_source = source;
	return 0;
}

/* ---- frames ---- */

static void take_snapshot(struct ctl *c)
{
	struct acquisition *a = &c->d->acq;
	/* the buffers are the acquisition thread's while a request is armed; after it cleared it, ours */
	if (atomic_load(&a->snap_request) || !atomic_load(&a->snap_ready))
		return;
	uint32_t w = a->snap_width, h = a->snap_height, n = a->snap_profile.n;
	/* the line runs out of the picture at a sweep's ends: as "the last frame" keep the last one that shows a good
	 * part of it (at least half the columns of the kept one), unless someone waits for the next frame whatever it
	 * shows, or the kept one is from an earlier sweep */
	uint32_t found = cl_profile_count(&a->snap_profile);
	bool keep_old = found < c->kept_found / 2 && c->have_frame && c->n_waiters == 0 &&
			a->snap_profile.t_ns - c->frame_t_ns < 5000000000LL;
	if (!keep_old && (size_t)w * h <= (size_t)c->d->camera_model.width * c->d->camera_model.height) {
		memcpy(c->pixels, a->snap_pixels, (size_t)w * h);
		c->width = w;
		c->height = h;
		uint32_t cap = c->d->camera_model.width > c->d->camera_model.height ? c->d->camera_model.width
										       : c->d->camera_model.height;
		if (n > cap)
			n = cap;
		for (uint32_t i = 0; i < n; i++) {
			const cl_line_point *p = &a->snap_profile.pts[i];
			c->pos[i] = p->flags & CL_LINE_FOUND ? p->pos : NAN;
			c->flags[i] = p->flags;
		}
		c->n_prof = n;
		c->along_rows = a->snap_profile.along_rows;
		c->frame_id = a->snap_profile.frame_id;
		c->frame_t_ns = a->snap_profile.t_ns;
		c->have_frame = true;
		c->kept_found = found;
		c->n_frames++;
	}
	atomic_store(&a->snap_ready, false);
}

static void arm_snapshot(struct ctl *c)
{
	if (!atomic_load(&c->d->acq.snap_request)) {
		atomic_store(&c->d->acq.snap_request, true);
		c->armed_ns = now_ns();
	}
}

static void send_frame(struct ctl *c, uint64_t conn, const json_t *id)
{
	size_t npix = (size_t)c->width * c->height, n = c->n_prof;
	size_t total = npix + n * sizeof(float) + n;
	uint8_t *buf = malloc(total);
	if (!buf) {
		cl_ctl_send_error(c->srv, conn, id, CL_CTL_ERR_FAILED, "out of memory for the frame");
		return;
	}
	memcpy(buf, c->pixels, npix);
	memcpy(buf + npix, c->pos, n * sizeof(float));
	memcpy(buf + npix + n * sizeof(float), c->flags, n);
	json_t *r = json_pack("{s:i, s:i, s:I, s:I, s:f, s:i, s:b, s:s}", "width", c->width, "height", c->height,
			      "frame_id", (json_int_t)c->frame_id, "t_ns", (json_int_t)c->frame_t_ns, "age_ms",
			      (double)(now_ns() - c->frame_t_ns) / 1e6, "profile_n", (int)n, "along_rows",
			      c->along_rows != 0, "layout",
			      "u8 pixels[width*height] row-major, f32 pos[profile_n] (NaN: no line), u8 flags[profile_n]");
	cl_ctl_send_ok(c->srv, conn, id, r, buf, total);
	free(buf);
}

/* ---- manual scan ---- */


static void *ms_match(void *arg)
{
	struct ctl *c = arg;
	c->ms_rc = cl_match_run(c->d->matcher, &c->cloud, &c->ms_result);
	if (c->ms_rc < 0)
		snprintf(c->ms_err, sizeof c->ms_err, "%s", cl_err_msg());
	atomic_store(&c->ms_done, true);
	return NULL;
}

static void ms_finish(struct ctl *c, const char *code, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
static void ms_finish(struct ctl *c, const char *code, const char *fmt, ...)
{
	struct daemon *d = c->d;
	atomic_store(&d->acq.scanning, false);
	if (cl_cell_io_set_output(d->io, CL_OUT_LASER, false) < 0)
		cl_warn("ctl: laser off: %s", cl_err_msg());
	char msg[512];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(msg, sizeof msg, fmt, ap);
	va_end(ap);
	cl_warn("ctl: manual scan failed in %s: %s", ms_names[c->ms], msg);
	cl_ctl_send_error(c->srv, c->ms_conn, c->ms_id, code, "scan (%s): %s", ms_names[c->ms], msg);
	json_decref(c->ms_id);
	c->ms_id = NULL;
	c->ms = MS_IDLE;
}

static int ms_send(struct ctl *c, int code, const cl_tf *a, const cl_tf *b, double speed)
{
	struct daemon *d = c->d;
	struct cl_cell_cmd cmd = { .code = code, .speed_mm_s = speed, .a = *a, .b = b ? *b : *a };
	int rc = cl_cell_io_send(d->io, &cmd, &c->ms_seq);
	if (rc < 0) {
		ms_finish(c, CL_CTL_ERR_FAILED, "%s: %s", cl_cellmap_cmd_name(code), cl_err_msg());
		return rc;
	}
	c->ms_since_ns = now_ns();
	return 0;
}

/* 1 done, 0 pending, -1 failed (answered). */
static int ms_motion(struct ctl *c)
{
	struct daemon *d = c->d;
	enum cl_cell_outcome o = cl_cell_io_cmd_outcome(&d->st, c->ms_seq);
	if (o == CL_OUTCOME_DONE)
		return 1;
	if (o == CL_OUTCOME_FAILED || d->st.estop) {
		ms_finish(c, CL_CTL_ERR_FAILED, "robot: %s, fault %s", cl_cellmap_state_name(d->st.state),
			  cl_cellmap_fault_name(d->st.fault));
		return -1;
	}
	int limit = d->motion_timeout_ms > 0 ? d->motion_timeout_ms : 60000;
	if ((now_ns() - c->ms_since_ns) / 1000000 > limit) {
		struct cl_cell_cmd abort_cmd = { .code = CL_CMD_ABORT };
		uint16_t seq;
		cl_cell_io_send(d->io, &abort_cmd, &seq);
		ms_finish(c, CL_CTL_ERR_FAILED, "motion seq %u did not finish within %d ms", c->ms_seq, limit);
		return -1;
	}
	return 0;
}

static void ms_step(struct ctl *c)
{
	struct daemon *d = c->d;
	int rc;
	switch (c->ms) {
	case MS_IDLE:
		return;
	case MS_GOTO:
		if ((rc = ms_motion(c)) <= 0)
			return;
		if (cl_cell_io_set_output(d->io, CL_OUT_LASER, true) < 0) {
			ms_finish(c, CL_CTL_ERR_FAILED, "laser on: %s", cl_err_msg());
			return;
		}
		d->cloud.n = 0; /* the cycle's drain (still running in manual mode) fills it from the ring */
		atomic_store(&d->acq.scanning, true);
		{
			cl_tf a = cycle_sweep_pose(d, d->sweep_start), b = cycle_sweep_pose(d, d->sweep_end);
			cycle_sweep_line(d, &a, &b);
			if (ms_send(c, CL_CMD_SWEEP, &a, &b, d->sweep_speed) < 0)
				return;
		}
		c->ms_sweep_ns = now_ns();
		c->ms = MS_SWEEP;
		return;
	case MS_SWEEP:
		if ((rc = ms_motion(c)) <= 0)
			return;
		c->ms = MS_SETTLE;
		c->ms_since_ns = now_ns();
		c->ms_sweep_ns = now_ns() - c->ms_sweep_ns;
		return;
	case MS_SETTLE: /* the last frames' poses arrive */
		if ((now_ns() - c->ms_since_ns) / 1000000 < d->settle_ms)
			return;
		atomic_store(&d->acq.scanning, false);
		acq_stream_for(&d->acq, 0);
		cl_cell_io_set_output(d->io, CL_OUT_LASER, false);
		c->ms = MS_DRAIN;
		c->ms_since_ns = now_ns();
		return;
	case MS_DRAIN: /* the cycle's tick empties the ring into d->cloud */
		if (cl_ringbuf_count(d->ring) > 0 && (now_ns() - c->ms_since_ns) / 1000000 < 2000)
			return;
		if (keep_scan(c, "manual") < 0) {
			ms_finish(c, CL_CTL_ERR_FAILED, "out of memory for the cloud");
			return;
		}
		json_decref(c->detections);
		c->detections = NULL;
		atomic_store(&c->ms_done, false);
		cl_match_result_finish(&c->ms_result);
		if ((rc = pthread_create(&c->ms_thread, NULL, ms_match, c)) != 0) {
			ms_finish(c, CL_CTL_ERR_FAILED, "cannot start the matcher: %s", strerror(rc));
			return;
		}
		c->ms = MS_MATCH;
		return;
	case MS_MATCH:
		if (!atomic_load(&c->ms_done))
			return;
		pthread_join(c->ms_thread, NULL);
		c->ms = MS_IDLE;
		if (c->ms_rc < 0) {
			cl_ctl_send_error(c->srv, c->ms_conn, c->ms_id, CL_CTL_ERR_FAILED, "scan: matcher: %s", c->ms_err);
		} else {
			c->detections = detections_json(d, &c->ms_result);
			cl_notice("ctl: manual scan: %zu points, %zu detections, %d unknown clusters", c->cloud.n,
				  c->ms_result.n_detections, c->ms_result.unknown_clusters);
			json_t *r = json_pack("{s:I, s:f, s:O*}", "points", (json_int_t)c->cloud.n, "sweep_ms",
					      (double)c->ms_sweep_ns / 1e6, "detections", c->detections);
			cl_ctl_send_ok(c->srv, c->ms_conn, c->ms_id, r, NULL, 0);
		}
		cl_match_result_finish(&c->ms_result);
		json_decref(c->ms_id);
		c->ms_id = NULL;
		return;
	}
}

static int start_scan(struct ctl *c, uint64_t conn, const cl_ctl_req *req, const cl_ctl_peer *peer)
{
	struct daemon *d = c->d;
	const char *why = NULL;
	if (c->ms != MS_IDLE)
		why = "a manual scan is already running";
	else if (d->match_running)
		why = "the matcher is running";
	else if (d->move_active)
		why = "a motion of the cycle is in flight";
	else if (d->holding)
		why = "a part is on the gripper";
	else if (d->state == ST_SCAN_GOTO || d->state == ST_SCAN_SWEEP || d->state == ST_SCAN_SETTLE ||
		 d->state == ST_MATCH)
		why = "the cycle was paused in its own scan";
	else if (!d->st_valid || !d->link_up)
		why = "no link to the robot";
	else if (d->st.estop || d->st.state == CL_STATE_FAULT)
		why = "the robot is in fault or e-stop";
	else if (!atomic_load(&d->acq.camera_ok))
		why = "the camera is lost";
	if (why)
		return cl_ctl_send_error(c->srv, conn, req->id, CL_CTL_ERR_BUSY, "scan: %s (cycle state %s)", why,
					 cycle_state_name(d->state)),
		       0;
	cl_notice("ctl: manual scan by pid %d uid %u", (int)peer->pid, (unsigned)peer->uid);
	journal(d, "scan", peer, NULL);
	c->ms_conn = conn;
	c->ms_id = req->id ? json_incref(req->id) : NULL;
	c->ms = MS_GOTO;
	acq_stream_for(&d->acq, 10000); /* the camera starts while the robot goes to the sweep's start */
	cl_tf a = cycle_sweep_pose(d, d->sweep_start);
	if (ms_send(c, CL_CMD_MOVE_TO, &a, NULL, d->move_speed) < 0)
		return 0; /* answered */
	return 1;
}

static void on_tick(cl_evloop *loop, uint64_t n, void *user)
{
	(void)loop;
	(void)n;
	struct ctl *c = user;
	struct daemon *d = c->d;
	int64_t now = now_ns();
	take_snapshot(c);
	if (c->have_frame || c->n_waiters) {
		for (int i = 0; i < c->n_waiters;) {
			struct frame_wait *w = &c->waiters[i];
			if (c->n_frames > w->after) {
				send_frame(c, w->conn, w->id);
			} else if (now > w->deadline_ns) {
				cl_ctl_send_error(c->srv, w->conn, w->id, CL_CTL_ERR_UNAVAILABLE,
						  "no frame was scanned in time: frames are kept only while the laser sweeps "
						  "(cycle state %s); `clamplessctl scan` in manual mode makes one",
						  cycle_state_name(d->state));
			} else {
				i++;
				continue;
			}
			json_decref(w->id);
			*w = c->waiters[--c->n_waiters];
		}
	}
	if (c->n_waiters || (atomic_load(&d->acq.scanning) && now - c->armed_ns > SNAP_EVERY_NS))
		arm_snapshot(c);
	ms_step(c);
}

void ctl_scan_matched(struct daemon *d)
{
	struct ctl *c = d->ctl;
	if (!c || c->ms != MS_IDLE) /* a manual scan's own cloud and detections stay */
		return;
	if (keep_scan(c, "cycle") == 0) {
		json_decref(c->detections);
		c->detections = detections_json(d, &d->match_result);
	}
}

/* ---- the requests ---- */

static json_t *status_json(struct ctl *c)
{
	struct daemon *d = c->d;
	cl_camera_stats cs = { 0 };
	if (d->acq.cam)
		cl_camera_stats_get(d->acq.cam, &cs);
	const struct acq_counters *a = &d->acq.c;
	struct cl_cell_io_stats ms = { 0 };
	if (d->io)
		cl_cell_io_stats(d->io, &ms);
	cl_posesync_stats ps = { 0 };
	if (d->poses)
		cl_posesync_get_stats(d->poses, &ps);
	cl_ctl_server_stats ss;
	cl_ctl_server_get_stats(c->srv, &ss);
	const struct cycle_times *t = &d->times;
	json_t *camera = json_pack("{s:s, s:b, s:b, s:b, s:I, s:I, s:I, s:I, s:I, s:I, s:I}", "backend",
				   d->acq.cam ? cl_camera_backend(d->acq.cam) : "none", "ok", atomic_load(&d->acq.camera_ok),
				   "streaming", atomic_load(&d->acq.streaming), "stopped_between_scans", d->acq.stop_between_scans,
				   "frames", (json_int_t)cs.complete, "incomplete", (json_int_t)cs.incomplete, "lost",
				   (json_int_t)cs.lost, "resent", (json_int_t)cs.resent, "timeouts", (json_int_t)cs.timeouts,
				   "reopened", (json_int_t)cs.reopened, "restarts", (json_int_t)cs.restarts);
	json_t *acq = json_pack("{s:I, s:I, s:I, s:I, s:I, s:I, s:I, s:I, s:I, s:f, s:b, s:i}", "frames",
				(json_int_t)atomic_load(&a->frames), "scanned", (json_int_t)atomic_load(&a->scanned), "pushed",
				(json_int_t)atomic_load(&a->pushed), "no_pose", (json_int_t)atomic_load(&a->no_pose),
				"pose_late", (json_int_t)atomic_load(&a->pose_late), "ring_full",
				(json_int_t)atomic_load(&a->ring_full), "camera_errors",
				(json_int_t)atomic_load(&a->camera_errors), "reopen_ok", (json_int_t)atomic_load(&a->reopen_ok),
				"resumes", (json_int_t)atomic_load(&a->resumes),
				"extract_ms", (double)atomic_load(&a->extract_ns) / 1e6, "scanning",
				atomic_load(&d->acq.scanning), "rt_priority", d->acq.rt_priority);
	json_t *ring = json_pack("{s:i, s:i, s:I, s:I}", "capacity", d->ring ? (int)cl_ringbuf_capacity(d->ring) : 0,
				 "waiting", d->ring ? (int)cl_ringbuf_count(d->ring) : 0, "pushed",
				 (json_int_t)(d->ring ? cl_ringbuf_pushed(d->ring) : 0), "overflows",
				 (json_int_t)(d->ring ? cl_ringbuf_dropped(d->ring) : 0));
	json_t *modbus = json_pack("{s:b, s:I, s:I, s:I, s:I, s:I, s:I, s:I, s:I, s:I}", "link_up", ms.link_up, "polls",
				   (json_int_t)ms.polls, "poll_errors", (json_int_t)ms.poll_errors, "sends",
				   (json_int_t)ms.sends, "timeouts", (json_int_t)ms.timeouts, "exceptions",
				   (json_int_t)ms.exceptions, "garbage", (json_int_t)ms.garbage, "reconnects",
				   (json_int_t)ms.reconnects, "resends", (json_int_t)ms.resends, "link_losses",
				   (json_int_t)d->link_losses);
	json_t *pose = json_pack("{s:I, s:I, s:I, s:I, s:I, s:I, s:f}", "samples", (json_int_t)ps.samples,
				 "samples_refused", (json_int_t)ps.samples_refused, "frames_ok", (json_int_t)ps.frames_ok,
				 "frames_before", (json_int_t)ps.frames_before, "frames_after", (json_int_t)ps.frames_after,
				 "frames_gap", (json_int_t)ps.frames_gap, "span_ms",
				 (double)(ps.t_last_ns - ps.t_first_ns) / 1e6);
	json_t *totals = json_pack("{s:I, s:I, s:I, s:I, s:I}", "cycles", (json_int_t)d->cycles_done, "parts_placed",
				   (json_int_t)d->parts_placed, "parts_skipped", (json_int_t)d->parts_skipped, "alarms",
				   (json_int_t)d->alarms, "faults", (json_int_t)d->faults);
	json_t *last = json_pack("{s:I, s:s, s:I, s:I, s:f, s:f, s:f, s:f, s:f}", "cycle", (json_int_t)d->cycle, "pallet",
				 d->pallet, "frames", (json_int_t)t->frames, "points", (json_int_t)t->points, "sweep_ms",
				 ms_between(t->t_sweep_start, t->t_sweep_end), "match_ms", t->match_ms, "robot_ms",
				 (double)t->robot_ns / 1e6, "first_target_ms", t->t_first_target ? t->latency_ms : -1.0,
				 "total_ms", ms_between(t->t_begin, t->t_end ? t->t_end : 0));
	json_object_set_new(last, "dropped",
			    json_pack("{s:i, s:i, s:i, s:i}", "no_line", (int)t->dropped.no_line, "invalid", (int)t->dropped.invalid,
				      "grazing", (int)t->dropped.grazing, "outside", (int)t->dropped.outside));
	if (c->detections) {
		json_object_set_new(last, "detections",
				    json_integer((json_int_t)json_array_size(json_object_get(c->detections, "detections"))));
		json_object_set(last, "unknown_clusters", json_object_get(c->detections, "unknown_clusters"));
		json_object_set_new(last, "scan_source", json_string(c->scan_source));
		json_object_set_new(last, "scan_cycle", json_integer((json_int_t)c->scan_cycle));
	}
	json_t *ctl = json_pack("{s:I, s:I, s:I, s:I, s:I, s:I, s:I, s:s}", "clients", (json_int_t)ss.clients, "accepted",
				(json_int_t)ss.accepted, "refused", (json_int_t)ss.refused, "requests",
				(json_int_t)ss.requests, "errors", (json_int_t)ss.errors, "dropped_full",
				(json_int_t)ss.dropped_full, "dropped_stall", (json_int_t)ss.dropped_stall, "manual_scan",
				ms_names[c->ms]);
	return json_pack("{s:s, s:s, s:f, s:I, s:b, s:s, s:b, s:s, s:o, s:o, s:o, s:o, s:o, s:{s:b}, s:o, s:o, s:o, s:o}",
			 "version", CL_VERSION, "state", cycle_state_name(d->state), "state_for_s",
			 (double)(now_ns() - d->state_since_ns) / 1e9, "cycle", (json_int_t)d->cycle, "manual", d->manual,
			 "alarm", d->state == ST_ALARM ? d->alarm_why : "", "stopping", d->stop_requested, "recipe",
			 d->recipe ? d->recipe->name : "", "camera", camera, "acquisition", acq, "ring", ring, "modbus",
			 modbus, "posesync", pose, "can", "configured", false, "io", io_json(d), "totals", totals,
			 "last_cycle", last, "ctl", ctl);
}

static int parse_output(const char *name)
{
	for (int i = 0; i < CL_OUT_COUNT; i++)
		if (name && !strcmp(name, output_names[i]))
			return i;
	return -1;
}

static int bad_args(struct ctl *c, uint64_t conn, const cl_ctl_req *req)
{
	char msg[512];
	snprintf(msg, sizeof msg, "%s", cl_err_msg());
	cl_ctl_send_error(c->srv, conn, req->id, CL_CTL_ERR_BAD_ARGS, "%s", msg);
	return 0;
}

static int handle(cl_ctl_server *s, uint64_t conn, const cl_ctl_peer *peer, const cl_ctl_req *req, void *user)
{
	struct ctl *c = user;
	struct daemon *d = c->d;
	const char *cmd = req->cmd;
	static const char *const none[] = { NULL };

	if (!strcmp(cmd, "version")) {
		if (cl_ctl_args_check(req, none) < 0)
			return bad_args(c, conn, req);
		json_t *models = json_array();
		for (int i = 0; d->recipe && i < d->recipe->n_models; i++)
			json_array_append_new(models, json_string(d->recipe->models[i].name));
		return cl_ctl_send_ok(s, conn, req->id,
				      json_pack("{s:s, s:i, s:s, s:s, s:s, s:s, s:o}", "version", CL_VERSION, "protocol",
						CL_CTL_VERSION, "backends", cl_build_backends(), "camera_backends",
						cl_camera_backends(), "camera", d->acq.cam ? cl_camera_backend(d->acq.cam) : "none",
						"recipe", d->recipe ? d->recipe->name : "", "models", models),
				      NULL, 0),
		       0;
	}
	if (!strcmp(cmd, "status")) {
		if (cl_ctl_args_check(req, none) < 0)
			return bad_args(c, conn, req);
		return cl_ctl_send_ok(s, conn, req->id, status_json(c), NULL, 0), 0;
	}
	if (!strcmp(cmd, "io")) {
		if (cl_ctl_args_check(req, none) < 0)
			return bad_args(c, conn, req);
		return cl_ctl_send_ok(s, conn, req->id, io_json(d), NULL, 0), 0;
	}
	if (!strcmp(cmd, "frame")) {
		static const char *const known[] = { "fresh", "timeout_ms", NULL };
		bool fresh;
		long long tmo;
		if (cl_ctl_args_check(req, known) < 0 || cl_ctl_arg_bool(req, "fresh", false, &fresh) < 0 ||
		    cl_ctl_arg_int(req, "timeout_ms", 3000, 0, 60000, &tmo) < 0)
			return bad_args(c, conn, req);
		take_snapshot(c);
		if (!fresh && c->have_frame) {
			send_frame(c, conn, req->id);
			return 0;
		}
		if (c->n_waiters == FRAME_WAITERS)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BUSY, "frame: %d clients wait for one already",
						 FRAME_WAITERS),
			       0;
		arm_snapshot(c);
		struct frame_wait *w = &c->waiters[c->n_waiters++];
		w->after = c->n_frames;
		w->conn = conn;
		w->id = req->id ? json_incref(req->id) : NULL;
		w->deadline_ns = now_ns() + tmo * 1000000;
		return 1;
	}
	if (!strcmp(cmd, "cloud")) {
		static const char *const known[] = { "above_pallet", NULL };
		bool above;
		if (cl_ctl_args_check(req, known) < 0 || cl_ctl_arg_bool(req, "above_pallet", false, &above) < 0)
			return bad_args(c, conn, req);
		if (!c->have_scan)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_UNAVAILABLE,
						 "no scan yet (cycle state %s)", cycle_state_name(d->state)),
			       0;
		float *xyz = c->cloud.xyz;
		size_t n = c->cloud.n;
		float *tmp = NULL;
		if (above) {
			tmp = malloc(n * 3 * sizeof(float) + 1);
			if (!tmp)
				return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_FAILED, "out of memory"), 0;
			size_t k = 0;
			for (size_t i = 0; i < n; i++)
				if (isfinite(xyz[3 * i + 2]) && xyz[3 * i + 2] > d->match_params.pallet_eps_mm) {
					memcpy(tmp + 3 * k, xyz + 3 * i, 3 * sizeof(float));
					k++;
				}
			xyz = tmp;
			n = k;
		}
		json_t *r = json_pack("{s:I, s:s, s:I, s:b, s:f, s:s, s:s}", "points", (json_int_t)n, "source",
				      c->scan_source, "cycle", (json_int_t)c->scan_cycle, "above_pallet", above,
				      "pallet_eps_mm", d->match_params.pallet_eps_mm, "frame", "P (pallet), mm", "layout",
				      "f32 xyz[points][3], little-endian");
		cl_ctl_send_ok(s, conn, req->id, r, n ? xyz : NULL, n * 3 * sizeof(float));
		free(tmp);
		return 0;
	}
	if (!strcmp(cmd, "detections")) {
		if (cl_ctl_args_check(req, none) < 0)
			return bad_args(c, conn, req);
		if (!c->detections)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_UNAVAILABLE, "nothing matched yet (cycle state %s)",
						 cycle_state_name(d->state)),
			       0;
		json_t *r = json_deep_copy(c->detections);
		json_object_set_new(r, "source", json_string(c->scan_source));
		json_object_set_new(r, "cycle", json_integer((json_int_t)c->scan_cycle));
		return cl_ctl_send_ok(s, conn, req->id, r, NULL, 0), 0;
	}
	if (!strcmp(cmd, "log")) {
		static const char *const known[] = { "cycles", NULL };
		long long n;
		if (cl_ctl_args_check(req, known) < 0 || cl_ctl_arg_int(req, "cycles", 3, 1, 1000, &n) < 0)
			return bad_args(c, conn, req);
		/* the tail is read on the loop's thread: a journal of years is for the file reader, not the daemon */
		struct stat sb;
		if (d->journal_path && stat(d->journal_path, &sb) == 0 && sb.st_size > JOURNAL_READ_MAX)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BUSY,
						 "journal %s is %lld MB: read it directly (clamplessctl log --journal %s)",
						 d->journal_path, (long long)(sb.st_size >> 20), d->journal_path),
			       0;
		uint32_t torn = 0;
		json_t *recs = d->journal_path ? cl_ctl_journal_tail(d->journal_path, (int)n, &torn) : NULL;
		if (!recs)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_FAILED, "journal: %s",
						 d->journal_path ? cl_err_msg() : "none"),
			       0;
		return cl_ctl_send_ok(s, conn, req->id,
				      json_pack("{s:s, s:i, s:o}", "journal", d->journal_path, "torn", (int)torn, "records", recs),
				      NULL, 0),
		       0;
	}
	if (!strcmp(cmd, "mode")) {
		static const char *const known[] = { "manual", NULL };
		bool manual;
		if (cl_ctl_args_check(req, known) < 0 || cl_ctl_arg_bool(req, "manual", d->manual, &manual) < 0)
			return bad_args(c, conn, req);
		if (!json_object_get(req->args, "manual"))
			return cl_ctl_send_ok(s, conn, req->id, json_pack("{s:b}", "manual", d->manual), NULL, 0), 0;
		if (!manual && c->ms != MS_IDLE)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BUSY, "a manual scan is running (%s)",
						 ms_names[c->ms]),
			       0;
		if (manual != d->manual) {
			cl_notice("ctl: %s mode by pid %d uid %u (cycle state %s)", manual ? "manual" : "automatic",
				  (int)peer->pid, (unsigned)peer->uid, cycle_state_name(d->state));
			journal(d, manual ? "mode_manual" : "mode_auto", peer,
				json_pack("{s:s}", "state", cycle_state_name(d->state)));
			if (!manual && d->state != ST_SCAN_SWEEP && d->state != ST_SCAN_SETTLE) {
				/* hand the cell back as the cycle expects it: laser off unless it is mid-scan */
				atomic_store(&d->acq.scanning, false);
				cl_cell_io_set_output(d->io, CL_OUT_LASER, false);
			}
			d->manual = manual;
		}
		return cl_ctl_send_ok(s, conn, req->id,
				      json_pack("{s:b, s:s}", "manual", d->manual, "state", cycle_state_name(d->state)), NULL,
				      0),
		       0;
	}
	if (!strcmp(cmd, "reset")) {
		if (cl_ctl_args_check(req, none) < 0)
			return bad_args(c, conn, req);
		if (d->manual && d->st_valid && d->st.state == CL_STATE_FAULT && d->state != ST_ALARM) {
			/* an operator at the cell clears a robot fault (once the e-stop is released) */
			if (d->st.estop)
				return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BUSY,
							 "the e-stop is active: release it first"),
				       0;
			cl_notice("ctl: robot reset (fault %s) by pid %d uid %u", cl_cellmap_fault_name(d->st.fault),
				  (int)peer->pid, (unsigned)peer->uid);
			journal(d, "robot_reset", peer, json_pack("{s:s}", "fault", cl_cellmap_fault_name(d->st.fault)));
			struct cl_cell_cmd cmd = { .code = CL_CMD_RESET };
			uint16_t seq;
			if (cl_cell_io_send(d->io, &cmd, &seq) < 0)
				return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_FAILED, "robot reset: %s", cl_err_msg()), 0;
			return cl_ctl_send_ok(s, conn, req->id, json_pack("{s:s, s:i}", "robot_reset", "sent", "seq", seq), NULL,
					      0),
			       0;
		}
		if (d->state != ST_ALARM)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BUSY,
						 "not in alarm (cycle state %s) and, in manual mode, no robot fault to reset",
						 cycle_state_name(d->state)),
			       0;
		cl_notice("ctl: alarm reset requested by pid %d uid %u: %s", (int)peer->pid, (unsigned)peer->uid, d->alarm_why);
		journal(d, "alarm_reset", peer, json_pack("{s:s}", "alarm", d->alarm_why));
		d->alarm_reset_requested = true;
		return cl_ctl_send_ok(s, conn, req->id, json_pack("{s:s}", "alarm", d->alarm_why), NULL, 0), 0;
	}
	/* the rest move the robot or switch outputs: manual mode only */
	if (!d->manual)
		return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_NOT_MANUAL,
					 "%s needs the cell in manual mode (clamplessctl mode manual); cycle state %s", cmd,
					 cycle_state_name(d->state)),
		       0;
	if (!strcmp(cmd, "io_set")) {
		static const char *const known[] = { "output", "on", NULL };
		const char *name;
		bool on;
		if (cl_ctl_args_check(req, known) < 0 || cl_ctl_arg_string(req, "output", NULL, &name) < 0 ||
		    cl_ctl_arg_bool(req, "on", false, &on) < 0)
			return bad_args(c, conn, req);
		int o = parse_output(name);
		if (o < 0 || !json_object_get(req->args, "on"))
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BAD_ARGS,
						 "io_set needs args.output (vacuum, conveyor, laser, pallet_release) and args.on"),
			       0;
		if (o == CL_OUT_LASER && c->ms != MS_IDLE)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BUSY, "a manual scan drives the laser"), 0;
		cl_notice("ctl: output %s %s by pid %d uid %u", name, on ? "on" : "off", (int)peer->pid, (unsigned)peer->uid);
		journal(d, "io_set", peer, json_pack("{s:s, s:b}", "output", name, "on", on));
		if (cl_cell_io_set_output(d->io, (enum cl_cell_output)o, on) < 0)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_FAILED, "%s: %s", name, cl_err_msg()), 0;
		return cl_ctl_send_ok(s, conn, req->id, json_pack("{s:s, s:b}", "output", name, "on", on), NULL, 0), 0;
	}
	if (!strcmp(cmd, "scan")) {
		if (cl_ctl_args_check(req, none) < 0)
			return bad_args(c, conn, req);
		return start_scan(c, conn, req, peer);
	}
	return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_UNKNOWN, "%s: not served here", cmd), 0;
}

/* ---- open / close ---- */

int ctl_open(struct daemon *d)
{
	struct ctl *c = calloc(1, sizeof *c);
	if (!c)
		return cl_errorf(-ENOMEM, "ctl: out of memory");
	c->d = d;
	c->timer = -1;
	cl_ctl_server_params p;
	cl_ctl_server_params_default(&p);
	p.commands = commands;
	const char *group = NULL;
	long long max_clients, stall_ms, max_out_mb;
	static const char *const known[] = { "max_clients", "stall_ms", "max_output_mb", NULL };
	int rc;
	if ((rc = cl_config_string(d->cfg, "daemon.ctl_socket", CL_CTL_DEFAULT_SOCKET, &p.path)) < 0 ||
	    (rc = cl_config_string(d->cfg, "daemon.ctl_group", NULL, &group)) < 0 ||
	    (cl_config_has(d->cfg, "ctl") && (rc = cl_config_check_keys(d->cfg, "ctl", known)) < 0) ||
	    (rc = cl_config_int(d->cfg, "ctl.max_clients", 16, 1, 1024, &max_clients)) < 0 ||
	    (rc = cl_config_int(d->cfg, "ctl.stall_ms", 10000, 100, 600000, &stall_ms)) < 0 ||
	    (rc = cl_config_int(d->cfg, "ctl.max_output_mb", 64, 1, 4096, &max_out_mb)) < 0)
		goto err;
	p.group = group;
	p.max_clients = (size_t)max_clients;
	p.stall_ms = (int)stall_ms;
	p.max_out_bytes = (size_t)max_out_mb << 20;
	uint32_t w = d->camera_model.width, h = d->camera_model.height, cap = w > h ? w : h;
	c->pixels = malloc((size_t)w * h + 1);
	c->pos = malloc(cap * sizeof(float) + 1);
	c->flags = malloc(cap + 1);
	if (!c->pixels || !c->pos || !c->flags) {
		rc = cl_errorf(-ENOMEM, "ctl: out of memory");
		goto err;
	}
	if ((rc = cl_ctl_server_create(d->loop, &p, handle, c, &c->srv)) < 0)
		goto err;
	if ((c->timer = cl_evloop_add_timer(d->loop, TICK_MS, on_tick, c)) < 0) {
		rc = c->timer;
		goto err;
	}
	d->ctl = c;
	cl_info("control socket %s (mode 0660%s%s)", p.path, group ? ", group " : "", group ? group : "");
	return 0;
err:
	cl_ctl_server_destroy(c->srv);
	free(c->pixels);
	free(c->pos);
	free(c->flags);
	free(c);
	return rc;
}

void ctl_close(struct daemon *d)
{
	struct ctl *c = d ? d->ctl : NULL;
	if (!c)
		return;
	if (c->ms == MS_MATCH)
		pthread_join(c->ms_thread, NULL);
	if (c->ms != MS_IDLE) {
		atomic_store(&d->acq.scanning, false);
		cl_cell_io_set_output(d->io, CL_OUT_LASER, false);
	}
	cl_match_result_finish(&c->ms_result);
	json_decref(c->ms_id);
	for (int i = 0; i < c->n_waiters; i++)
		json_decref(c->waiters[i].id);
	if (c->timer > 0)
		cl_evloop_del_timer(d->loop, c->timer);
	cl_ctl_server_destroy(c->srv);
	json_decref(c->detections);
	cl_cloud_finish(&c->cloud);
	free(c->pixels);
	free(c->pos);
	free(c->flags);
	free(c);
	d->ctl = NULL;
}
