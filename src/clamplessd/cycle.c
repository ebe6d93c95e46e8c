/* The assembly cycle: a state machine advanced on every poll of the cell, on the event-loop thread.
 *
 * Wait for a pallet -> go to the sweep start -> laser on, sweep, acquire -> laser off -> match -> for each
 * recipe step: plan, approach, pick, vacuum on, vacuum ok?, lift, place above, place, vacuum off, retreat ->
 * home -> release the pallet. Every transition is logged; every step that changes the world is journaled
 * (fsync'd) before the next begins, so a restart knows what was placed. Recovery is one rule: anything that
 * made the pallet's picture stale (a fault, a lost link, a restart) rescans it, keeping the steps already
 * placed. A part on the cup is finished first. */
#include "daemon.h"
#include "ctl.h"

#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/notify.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char *const state_names[ST_COUNT] = {
	[ST_START] = "start", [ST_WAIT_PALLET] = "wait_pallet", [ST_SCAN_GOTO] = "scan_goto",
	[ST_SCAN_SWEEP] = "scan_sweep", [ST_SCAN_SETTLE] = "scan_settle", [ST_MATCH] = "match",
	[ST_NEXT_STEP] = "next_step", [ST_MOVE] = "move", [ST_VACUUM_ON] = "vacuum_on", [ST_VACUUM_OFF] = "vacuum_off",
	[ST_HOME] = "home", [ST_RELEASE] = "release", [ST_FAULT_WAIT] = "fault_wait", [ST_ALARM] = "alarm",
	[ST_STOPPED] = "stopped",
};

/* A move index past the plan's: "back up to the approach pose, then plan again" after a failed grip. */
#define MOVE_BACK_UP CL_MOVE_COUNT

const char *cycle_state_name(enum cycle_state s)
{
	return (unsigned)s < ST_COUNT ? state_names[s] : "?";
}

static int64_t now_ns(void)
{
	return cl_cell_io_now_ns();
}

static void set_state(struct daemon *d, enum cycle_state s)
{
	if (d->state == s)
		return;
	cl_info("cycle %llu: %s -> %s", (unsigned long long)d->cycle, state_names[d->state], state_names[s]);
	d->state = s;
	d->state_since_ns = now_ns();
	cl_notify_status("cycle %llu: %s", (unsigned long long)d->cycle, state_names[s]);
}

static double since_ms(const struct daemon *d)
{
	return (double)(now_ns() - d->state_since_ns) / 1e6;
}

static void alarm_now(struct daemon *d, const char *fmt, ...) __attribute__((format(printf, 2, 3)));

/* Append a journal record; a journal that cannot be written stops the cell (it could not prove later what it
 * did). `fields` is stolen. */
static void jrec(struct daemon *d, const char *type, json_t *fields)
{
	if (!fields)
		fields = json_object();
	json_object_set_new(fields, "cycle", json_integer((json_int_t)d->cycle));
	int64_t rc = cl_journal_append(d->journal, type, fields);
	json_decref(fields);
	if (rc < 0 && d->state != ST_ALARM) {
		cl_err("journal: %s", cl_err_msg());
		alarm_now(d, "journal cannot be written");
	}
}

static json_t *tf_json(const cl_tf *T)
{
	double m[16];
	cl_tf_to_m16(T, m);
	json_t *a = json_array();
	for (int i = 0; i < 16; i++)
		json_array_append_new(a, json_real(m[i]));
	return a;
}

static void output(struct daemon *d, enum cl_cell_output o, bool on)
{
	if (cl_cell_io_set_output(d->io, o, on) < 0)
		cl_warn("set output %d=%d: %s", (int)o, (int)on, cl_err_msg());
}

/* Laser and conveyor off; the vacuum stays as it is while a part is held (dropping it is worse). */
static void safe_outputs(struct daemon *d)
{
	atomic_store(&d->acq.scanning, false);
	output(d, CL_OUT_LASER, false);
	output(d, CL_OUT_CONVEYOR, false);
	if (!d->holding)
		output(d, CL_OUT_VACUUM, false);
}

static void alarm_now(struct daemon *d, const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(d->alarm_why, sizeof d->alarm_why, fmt, ap);
	va_end(ap);
	cl_err("ALARM: %s", d->alarm_why);
	d->alarms++;
	if (d->move_active && d->st_valid && d->st.state == CL_STATE_MOVING) {
		struct cl_cell_cmd abort_cmd = { .code = CL_CMD_ABORT };
		uint16_t seq;
		cl_cell_io_send(d->io, &abort_cmd, &seq);
	}
	d->move_active = false;
	safe_outputs(d);
	set_state(d, ST_ALARM);
	jrec(d, "alarm", json_pack("{s:s, s:i}", "why", d->alarm_why, "step", d->step));
}

/* ---- motions ---- */

static void send_move(struct daemon *d, int code, const cl_tf *a, const cl_tf *b, double speed)
{
	d->move_cmd = (struct cl_cell_cmd){ .code = code, .speed_mm_s = speed, .a = *a, .b = b ? *b : *a };
	d->move_active = true;
	d->move_unsure = false;
	d->move_sent_ns = now_ns();
	int rc = cl_cell_io_send(d->io, &d->move_cmd, &d->move_seq);
	if (rc == -CL_EREFUSED) {
		d->move_active = false;
		alarm_now(d, "robot refused %s: %s", cl_cellmap_cmd_name(code), cl_err_msg());
		return;
	}
	if (rc < 0) {
		/* The link failed mid-send: the robot may or may not have it. Polls will tell (ack_seq). */
		cl_warn("send %s seq %u: %s; waiting for the link", cl_cellmap_cmd_name(code), d->move_seq, cl_err_msg());
		d->move_unsure = true;
	}
	if (d->journal && d->cycle_open)
		jrec(d, "target", json_pack("{s:i, s:i, s:s, s:o}", "step", d->step, "motion_seq", d->move_seq, "kind",
					   cl_cellmap_cmd_name(code), "T_W_T", tf_json(a)));
}

/* 1 done, 0 pending, -1 failed. */
static int move_progress(struct daemon *d)
{
	if (!d->move_active)
		return 1;
	if (d->move_unsure) {
		if (d->st.ack_seq != d->move_seq) {
			/* it never arrived: send it again (the driver numbers it anew; the robot runs a number at most once) */
			int rc = cl_cell_io_send(d->io, &d->move_cmd, &d->move_seq);
			if (rc == -CL_EREFUSED) {
				d->move_active = false;
				return -1;
			}
			if (rc < 0)
				return 0;
		}
		d->move_unsure = false;
	}
	enum cl_cell_outcome o = cl_cell_io_cmd_outcome(&d->st, d->move_seq);
	if (o == CL_OUTCOME_PENDING) {
		if (d->motion_timeout_ms > 0 && (now_ns() - d->move_sent_ns) / 1000000 > d->motion_timeout_ms) {
			alarm_now(d, "%s seq %u did not finish within %d ms (robot stalled?)", cl_cellmap_cmd_name(d->move_cmd.code),
				  d->move_seq, d->motion_timeout_ms);
			return -1;
		}
		return 0;
	}
	d->move_active = false;
	d->times.robot_ns += now_ns() - d->move_sent_ns;
	return o == CL_OUTCOME_DONE ? 1 : -1;
}

/* The flange over the pallet at (x, y), sweep height: its axis pointing down (180 degrees about x), turned by
 * the sweep's yaw about the vertical. */
cl_tf cycle_sweep_pose(const struct daemon *d, const double xy[2])
{
	double t[3] = { xy[0], xy[1], d->sweep_height };
	cl_tf T_P_T = cl_tf_from_rpy(M_PI, 0, d->sweep_yaw, t);
	return cl_tf_mul(&d->cell.T_W_P, &T_P_T);
}

/* ---- scanning ---- */

static void drain_ring(struct daemon *d)
{
	const cl_profile3d *p;
	while ((p = cl_ringbuf_peek(d->ring))) {
		if (cl_cloud_reserve(&d->cloud, d->cloud.n + p->n) == 0)
			for (uint32_t i = 0; i < p->n; i++) {
				float xyz[3] = { p->pts[i].x, p->pts[i].y, p->pts[i].z };
				cl_cloud_push(&d->cloud, xyz, NULL);
			}
		d->times.frames++;
		if (p->n > 0)
			cl_sweep_cover_add(&d->times.cover, &p->laser_P);
		if (p->t_ns > d->times.last_profile_ns)
			d->times.last_profile_ns = p->t_ns;
		d->last_plane = p->laser_P;
		d->have_plane = true;
		d->times.dropped.no_line += p->dropped.no_line;
		d->times.dropped.invalid += p->dropped.invalid;
		d->times.dropped.grazing += p->dropped.grazing;
		d->times.dropped.outside += p->dropped.outside;
		cl_ringbuf_release(d->ring);
	}
}

static void match_begin_scan(struct daemon *d);

static void start_scan(struct daemon *d)
{
	drain_ring(d); /* whatever was left over from before */
	match_begin_scan(d);
	d->scans_in_cycle++;
	d->cloud.n = 0;
	d->times.frames = 0;
	d->times.last_profile_ns = 0;
	memset(&d->times.dropped, 0, sizeof d->times.dropped);
	double a_P[3] = { d->sweep_start[0], d->sweep_start[1], d->sweep_height },
	       b_P[3] = { d->sweep_end[0], d->sweep_end[1], d->sweep_height };
	cl_sweep_cover_init(&d->times.cover, a_P, b_P);
	d->times.no_pose_at_start = atomic_load(&d->acq.c.no_pose) + atomic_load(&d->acq.c.pose_late);
	acq_stream_for(&d->acq, 10000); /* the camera starts while the robot goes to the sweep's start */
	d->times.camera_frames_at_goto = atomic_load(&d->acq.c.frames);
	cl_tf a = cycle_sweep_pose(d, d->sweep_start);
	set_state(d, ST_SCAN_GOTO);
	send_move(d, CL_CMD_MOVE_TO, &a, NULL, d->move_speed);
}

/* A fresh look at the pallet mid-cycle (the old picture is stale): the camera-trouble retry count starts over. */
static void rescan_pallet(struct daemon *d)
{
	d->rescans = 0;
	d->sparse_redone = false;
	start_scan(d);
}

/* ---- matching: the clusters behind the laser while it sweeps, the rest after it ---- */

#define MATCH_UPDATE_EVERY_NS 200000000 /* a sweep of 3 s gets ~15 looks */

static void *match_worker(void *arg)
{
	struct daemon *d = arg;
	if (d->match_job == MATCH_UPDATE)
		d->match_rc = cl_match_scan_update(d->scan, &d->snap, d->snap_ahead);
	else if (d->scan)
		d->match_rc = cl_match_scan_finish(d->scan, &d->cloud, &d->match_result);
	else
		d->match_rc = cl_match_run(d->matcher, &d->cloud, &d->match_result);
	atomic_store(&d->match_done, true);
	cl_evloop_wake(d->loop);
	return NULL;
}

static bool match_launch(struct daemon *d, int job)
{
	d->match_job = job;
	atomic_store(&d->match_done, false);
	int rc = pthread_create(&d->match_thread, NULL, match_worker, d);
	if (rc != 0) {
		alarm_now(d, "cannot start the matcher thread: %s", strerror(rc));
		return false;
	}
	d->match_running = true;
	return true;
}

void cycle_match_stop(struct daemon *d)
{
	if (d->match_running) {
		cl_match_scan_cancel(d->scan);
		pthread_join(d->match_thread, NULL);
		d->match_running = false;
	}
	d->finish_pending = false;
	if (d->scan && d->scan_for != d->matcher) { /* reloaded: a scan session belongs to one matcher */
		cl_match_scan_destroy(d->scan);
		d->scan = NULL;
	}
}

/* A new scan: a session for it when matching during the sweep (the old one's updates are stopped first). */
static void match_begin_scan(struct daemon *d)
{
	cycle_match_stop(d);
	d->have_plane = false;
	d->last_update_ns = 0;
	d->updates = d->early_clusters = 0;
	d->snap.n = 0;
	if (!d->match_during_sweep)
		return;
	if (!d->scan) {
		if (cl_match_scan_create(d->matcher, &d->scan) < 0) {
			cl_warn("matching during the sweep is off for this scan: %s", cl_err_msg());
			return;
		}
		d->scan_for = d->matcher;
	}
	cl_match_scan_reset(d->scan);
}

/* Mid-sweep, every MATCH_UPDATE_EVERY_NS while the worker is free: the cloud so far, and its newest profile's
 * laser plane turned to face the way the sweep goes (the points ahead of it are still to come). */
static void match_update_maybe(struct daemon *d, int64_t now)
{
	if (!d->scan || d->match_running || !d->have_plane || d->cloud.n == d->snap.n ||
	    now - d->last_update_ns < MATCH_UPDATE_EVERY_NS)
		return;
	if (cl_cloud_reserve(&d->snap, d->cloud.capacity) < 0) /* as the cloud grows: by doubling */
		return;
	memcpy(d->snap.xyz, d->cloud.xyz, d->cloud.n * 3 * sizeof(float));
	d->snap.n = d->cloud.n;
	const double *n = d->last_plane.n;
	double u[3] = { d->sweep_end[0] - d->sweep_start[0], d->sweep_end[1] - d->sweep_start[1], 0 };
	/* the sweep's direction is given for the flange in P; the plane moves with it */
	double sgn = n[0] * u[0] + n[1] * u[1] + n[2] * u[2] >= 0 ? 1 : -1;
	for (int k = 0; k < 3; k++)
		d->snap_ahead[k] = sgn * n[k];
	d->snap_ahead[3] = sgn * d->last_plane.d;
	d->last_update_ns = now;
	match_launch(d, MATCH_UPDATE);
}

static void start_match(struct daemon *d)
{
	d->times.t_match_start = now_ns();
	cl_match_result_finish(&d->match_result);
	set_state(d, ST_MATCH);
	if (d->match_running) { /* an update is still on the worker: cut it short, then finish */
		cl_match_scan_cancel(d->scan);
		d->finish_pending = true;
		return;
	}
	match_launch(d, MATCH_FINISH);
}

/* The detections as the planner needs them: footprints and heights from each model's mesh. */
static void build_parts(struct daemon *d)
{
	d->n_parts = 0;
	memset(d->taken, 0, sizeof d->taken);
	for (size_t i = 0; i < d->match_result.n_detections && d->n_parts < MAX_PARTS; i++) {
		const cl_detection *det = &d->match_result.detections[i];
		const char *name = cl_match_model_name(d->matcher, det->model);
		int model = cl_recipe_model_index(d->recipe, name);
		if (model < 0)
			continue;
		cl_plan_part *p = &d->parts[d->n_parts++];
		*p = (cl_plan_part){ .model = model, .T_P_M = det->T_P_M, .ambiguous = det->ambiguous,
				     .confidence = det->confidence };
		double lo[3], hi[3];
		cl_mesh_bbox(&d->meshes[model], lo, hi);
		cl_plan_part_set_footprint(p, lo, hi);
	}
}

void cycle_match_done(struct daemon *d)
{
	if (!d->match_running || !atomic_load(&d->match_done))
		return;
	pthread_join(d->match_thread, NULL);
	d->match_running = false;
	if (d->match_job == MATCH_UPDATE) {
		d->updates++;
		if (d->match_rc > 0)
			d->early_clusters += d->match_rc;
		else if (d->match_rc < 0)
			cl_warn("matching during the sweep: %s", cl_err_msg()); /* the finish matches it all */
		if (d->finish_pending) {
			d->finish_pending = false;
			match_launch(d, MATCH_FINISH);
		}
		return;
	}
	d->times.t_match_end = now_ns();
	d->times.match_ms = (double)(d->times.t_match_end - d->times.t_match_start) / 1e6;
	if (d->match_rc < 0) {
		alarm_now(d, "matcher failed: %s", cl_err_msg());
		return;
	}
	build_parts(d);
	ctl_scan_matched(d);
	json_t *list = json_array();
	for (size_t i = 0; i < d->match_result.n_detections; i++) {
		const cl_detection *det = &d->match_result.detections[i];
		json_array_append_new(list, json_pack("{s:s, s:o, s:f, s:f, s:f, s:f, s:b}", "model",
						      cl_match_model_name(d->matcher, det->model), "T_P_M", tf_json(&det->T_P_M),
						      "rms_mm", det->rms_mm, "coverage", det->coverage, "confidence",
						      det->confidence, "yaw_slack_deg", det->yaw_slack_deg, "ambiguous",
						      det->ambiguous));
	}
	cl_info("cycle %llu: %zu detections, %d unknown clusters, matched in %.1f ms after the sweep (%d of %d clusters "
		"during it, in %d looks; %d pieces of parts found in larger clusters)", (unsigned long long)d->cycle,
		d->match_result.n_detections, d->match_result.unknown_clusters, d->times.match_ms,
		d->match_result.clusters_reused, d->match_result.n_clusters, d->updates, d->match_result.clusters_pieces);
	jrec(d, "detections", json_pack("{s:o, s:i, s:f, s:i, s:i, s:i}", "list", list, "unknown_clusters",
					 d->match_result.unknown_clusters, "match_ms", d->times.match_ms, "clusters",
					 d->match_result.n_clusters, "clusters_during_sweep", d->match_result.clusters_reused,
					 "cluster_pieces", d->match_result.clusters_pieces));
	set_state(d, ST_NEXT_STEP);
}

/* ---- pick and place ---- */

static void begin_move(struct daemon *d, int index)
{
	d->move_index = index;
	if (index == MOVE_BACK_UP) {
		send_move(d, CL_CMD_MOVE_LINEAR, &d->plan.T_W_T[CL_MOVE_APPROACH], NULL, d->approach_speed);
	} else {
		bool linear = index == CL_MOVE_PICK || index == CL_MOVE_LIFT || index == CL_MOVE_PLACE || index == CL_MOVE_RETREAT;
		if (!d->times.t_first_target) {
			d->times.t_first_target = now_ns();
			d->times.latency_ms = d->times.t_sweep_end ? (double)(d->times.t_first_target - d->times.t_sweep_end) / 1e6 : -1;
			d->times.settle_ms = (double)(d->times.t_match_start - d->times.t_sweep_end) / 1e6;
			d->times.plan_ms = (double)(d->times.t_first_target - d->times.t_match_end) / 1e6;
			d->times.first_match_ms = d->times.match_ms;
		}
		send_move(d, linear ? CL_CMD_MOVE_LINEAR : CL_CMD_MOVE_TO, &d->plan.T_W_T[index], NULL,
			  linear ? d->approach_speed : d->move_speed);
	}
	if (d->state != ST_ALARM)
		set_state(d, ST_MOVE);
}

static json_t *plan_json(const cl_pick_plan *p)
{
	json_t *t = json_array();
	for (int m = 0; m < CL_MOVE_COUNT; m++)
		json_array_append_new(t, tf_json(&p->T_W_T[m]));
	return t;
}

static void next_step(struct daemon *d)
{
	if (d->stop_requested) {
		cl_notice("stopping between steps, as asked");
		set_state(d, ST_STOPPED);
		return;
	}
	int s = 0;
	while (s < d->recipe->n_steps && d->step_done[s])
		s++;
	if (s == d->recipe->n_steps) {
		cl_tf home = cycle_sweep_pose(d, d->sweep_start);
		set_state(d, ST_HOME);
		send_move(d, CL_CMD_MOVE_TO, &home, NULL, d->move_speed);
		return;
	}
	d->step = s;
	int rc = cl_planner_plan_step(&d->limits, &d->cell, d->recipe, s, d->parts, d->n_parts, d->taken, &d->plan);
	if (rc < 0 && !d->looked_again) {
		/* Missing, ambiguous or obstructed on this scan: one more look before giving up (another scan's
		 * noise and frames often settle an ambiguous fit). Once a cycle: a part that is not there costs
		 * one sweep, not one a step. */
		d->looked_again = true;
		cl_warn("cycle %llu: step %d: %s: rescanning the pallet once before skipping it", (unsigned long long)d->cycle,
			s, cl_err_msg());
		rescan_pallet(d);
		return;
	}
	if (rc < 0) {
		cl_warn("cycle %llu: step %d skipped: %s", (unsigned long long)d->cycle, s, cl_err_msg());
		d->step_done[s] = 1;
		d->parts_skipped++;
		jrec(d, "skipped", json_pack("{s:i, s:s}", "step", s, "why", cl_err_msg()));
		return;
	}
	d->taken[d->plan.part] = 1;
	cl_info("cycle %llu: step %d: %s part %d (confidence %.2f), grasp %d", (unsigned long long)d->cycle, s,
		d->recipe->models[d->recipe->steps[s].model].name, d->plan.part, d->parts[d->plan.part].confidence,
		d->plan.grasp);
	jrec(d, "plan", json_pack("{s:i, s:i, s:i, s:o}", "step", s, "part", d->plan.part, "grasp", d->plan.grasp,
				  "targets", plan_json(&d->plan)));
	begin_move(d, CL_MOVE_APPROACH);
}

static void move_done(struct daemon *d)
{
	switch (d->move_index) {
	case CL_MOVE_APPROACH:
		begin_move(d, CL_MOVE_PICK);
		break;
	case CL_MOVE_PICK:
		output(d, CL_OUT_VACUUM, true);
		set_state(d, ST_VACUUM_ON);
		break;
	case CL_MOVE_LIFT:
		begin_move(d, CL_MOVE_PLACE_ABOVE);
		break;
	case CL_MOVE_PLACE_ABOVE:
		begin_move(d, CL_MOVE_PLACE);
		break;
	case CL_MOVE_PLACE:
		output(d, CL_OUT_VACUUM, false);
		set_state(d, ST_VACUUM_OFF);
		break;
	case CL_MOVE_RETREAT:
		d->step_done[d->step] = 1;
		d->step_placed[d->step] = 1;
		d->parts_placed++;
		jrec(d, "placed", json_pack("{s:i, s:b, s:o}", "step", d->step, "ok", 1, "T_W_G", tf_json(&d->plan.T_W_G_place)));
		set_state(d, ST_NEXT_STEP);
		break;
	case MOVE_BACK_UP:
		/* The first miss of a step makes the picture stale: the cup may have nudged the part, or the fit was
		 * off on that scan. A fresh look before trying other parts; a second miss goes to the next candidate. */
		if (!d->step_missed[d->step]) {
			d->step_missed[d->step] = 1;
			cl_warn("cycle %llu: step %d: missed pick: rescanning the pallet", (unsigned long long)d->cycle, d->step);
			rescan_pallet(d);
		} else {
			set_state(d, ST_NEXT_STEP);
		}
		break;
	}
}

/* ---- faults ---- */

static bool in_transfer(const struct daemon *d)
{
	return d->holding && (d->state == ST_MOVE || d->state == ST_FAULT_WAIT) && d->move_index >= CL_MOVE_LIFT &&
	       d->move_index <= CL_MOVE_PLACE;
}

static void enter_fault(struct daemon *d)
{
	d->faults++;
	cl_warn("robot %s (fault %s): safe state, waiting for it to clear", d->st.estop ? "e-stop" : "fault",
		cl_cellmap_fault_name(d->st.fault));
	d->resume_state = d->state;
	d->move_active = false;
	safe_outputs(d);
	jrec(d, "fault", json_pack("{s:s, s:b, s:i}", "fault", cl_cellmap_fault_name(d->st.fault), "estop", d->st.estop,
				   "step", d->step));
	set_state(d, ST_FAULT_WAIT);
}

/* After a fault or an alarm the world may have changed: finish a held part, else rescan (if mid-cycle). */
static void resume(struct daemon *d)
{
	if (d->holding) {
		begin_move(d, CL_MOVE_LIFT);
	} else if (d->cycle_open) {
		rescan_pallet(d);
	} else {
		set_state(d, ST_WAIT_PALLET);
	}
}

/* RESET clears a robot fault whose cause is gone; at most one every 200 ms (state_since is its clock). */
static void send_reset(struct daemon *d)
{
	struct cl_cell_cmd reset = { .code = CL_CMD_RESET };
	uint16_t seq;
	if (cl_cell_io_send(d->io, &reset, &seq) < 0)
		cl_warn("robot reset: %s", cl_err_msg());
	d->state_since_ns = now_ns() - (int64_t)(d->state == ST_ALARM ? d->alarm_reset_s * 1e9 : 0);
}

/* ---- the tick ---- */

void cycle_sweep_line(struct daemon *d, const cl_tf *a, const cl_tf *b)
{
	if (!d->pose_can)
		return;
	struct cl_pose_line line;
	if (cl_pose_line_init(&line, a, b, d->can_scale_mm, 0) < 0 || cl_pose_source_set_line(d->pose_can, &line) < 0)
		cl_warn("CAN pose source: sweep line: %s", cl_err_msg());
	cl_posesync_reset(d->poses); /* positions on the old line must not bridge into the new one */
}

static void feed_pose(struct daemon *d)
{
	if (d->pose_can)
		return; /* the CAN stream feeds the poses (main.c: on_can) */
	/* The pose was sampled within the request's round trip: its middle is the sample's time when the robot
	 * samples on request (daemon.pose_time = "arrival"). A controller that publishes poses on its own cycle
	 * stamps them with its millisecond clock ("robot_clock"): that clock, unwrapped to 64 bits, is mapped onto
	 * ours by the lower envelope of (robot clock, round-trip middle) pairs. */
	int64_t mid = d->st.host_ns - d->st.rtt_ns / 2;
	int64_t host = mid;
	if (d->pose_time_robot_clock) {
		if (d->st.robot_ms < d->robot_ms_last && d->robot_ms_last - d->st.robot_ms > 0x80000000u)
			d->robot_ms_high += (int64_t)1 << 32; /* the u32 millisecond clock wrapped (every 49 days) */
		d->robot_ms_last = d->st.robot_ms;
		int64_t robot_ns = (d->robot_ms_high + d->st.robot_ms) * 1000000;
		if (cl_clocksync_add(d->robot_clock, robot_ns, mid) < 0)
			cl_posesync_reset(d->poses); /* the robot clock jumped back: old samples must not bridge it */
		if (cl_clocksync_to_host(d->robot_clock, robot_ns, &host) < 0)
			host = mid;
		else
			host += 500000; /* whole-millisecond stamps: the sample lies on average half a tick after its stamp */
	}
	cl_posesync_push(d->poses, host, &d->st.T_W_T);
}

void cycle_tick(struct daemon *d)
{
	struct cl_cell_status st;
	int rc = cl_cell_io_poll(d->io, &st);
	int64_t now = now_ns();
	if (d->watchdog && now - d->last_watchdog_ns > d->watchdog_period_ns / 2) {
		cl_notify_watchdog();
		d->last_watchdog_ns = now;
	}
	if (rc < 0) {
		if (d->link_up) {
			d->link_up = false;
			d->link_losses++;
			cl_warn("cell link lost: %s; pausing the cycle until it is back", cl_err_msg());
			cl_posesync_reset(d->poses);
			if (d->state == ST_SCAN_SWEEP || d->state == ST_SCAN_SETTLE)
				atomic_store(&d->acq.scanning, false);
		}
		return;
	}
	if (!d->link_up) {
		d->link_up = true;
		cl_notice("cell link up");
		if (d->state == ST_SCAN_SWEEP || d->state == ST_SCAN_SETTLE) {
			/* the sweep's pose stream has a hole: scan again once the robot is done */
			d->st = st;
			d->st_valid = true;
			d->move_active = d->move_active && cl_cell_io_cmd_outcome(&st, d->move_seq) == CL_OUTCOME_PENDING;
			if (!d->move_active)
				start_scan(d);
			else
				set_state(d, ST_SCAN_SETTLE);
			return;
		}
	}
	d->st = st;
	d->st_valid = true;
	feed_pose(d);

	if (d->state != ST_SCAN_SWEEP && d->state != ST_SCAN_SETTLE && d->state != ST_MATCH)
		drain_ring(d);
	if (d->manual)
		return; /* an operator has the cell (clamplessctl mode manual): the cycle waits where it is */

	/* global conditions first */
	bool robot_fault = st.estop || st.state == CL_STATE_FAULT;
	if (robot_fault && st.fault == CL_FAULT_VACUUM_LOST && d->state != ST_ALARM) {
		d->holding = false;
		alarm_now(d, "vacuum lost in transfer (robot reports it), step %d", d->step);
		return;
	}
	if (robot_fault && d->state != ST_FAULT_WAIT && d->state != ST_ALARM && d->state != ST_STOPPED &&
	    d->state != ST_START) {
		enter_fault(d);
		return;
	}
	if (in_transfer(d) && !st.vacuum_ok && d->state == ST_MOVE) {
		d->holding = false;
		jrec(d, "placed", json_pack("{s:i, s:b, s:s}", "step", d->step, "ok", 0, "why", "vacuum lost in transfer"));
		d->step_done[d->step] = 1;
		alarm_now(d, "vacuum lost in transfer, step %d", d->step);
		return;
	}

	int mp;
	switch (d->state) {
	case ST_START:
		if (st.state == CL_STATE_FAULT && !st.estop) {
			/* e.g. its watchdog tripped while no daemon was running: the cause is gone now that we are here */
			if (since_ms(d) > 200) {
				cl_notice("robot in fault %s at start-up: resetting it", cl_cellmap_fault_name(st.fault));
				send_reset(d);
			}
			break;
		}
		if (st.state == CL_STATE_MOVING || robot_fault || !st.robot_ready)
			break; /* let a motion from before the restart finish, and the robot come up */
		if (d->cycle_open) {
			cl_notice("cycle %llu was open at start-up: %s", (unsigned long long)d->cycle,
				  d->holding ? "finishing the held part" : "rescanning the pallet");
			if (d->holding && !st.vacuum_ok) {
				d->holding = false;
				jrec(d, "placed", json_pack("{s:i, s:b, s:s}", "step", d->step, "ok", 0, "why",
							    "part not on the cup after restart"));
				d->step_done[d->step] = 1;
			}
			resume(d);
		} else {
			set_state(d, ST_WAIT_PALLET);
		}
		break;
	case ST_WAIT_PALLET:
		if (d->stop_requested) {
			set_state(d, ST_STOPPED);
			break;
		}
		if (d->reload_requested) {
			d->reload_requested = false;
			daemon_reload(d);
		}
		if (!st.pallet_in_pos) {
			if (!(st.outputs & (1u << CL_COIL_CONVEYOR)))
				output(d, CL_OUT_CONVEYOR, true);
			break;
		}
		output(d, CL_OUT_CONVEYOR, false);
		d->cycle++;
		d->cycle_open = true;
		snprintf(d->pallet, sizeof d->pallet, "pallet-%llu", (unsigned long long)d->cycle);
		memset(d->step_done, 0, sizeof d->step_done);
		memset(d->step_placed, 0, sizeof d->step_placed);
		memset(d->step_missed, 0, sizeof d->step_missed);
		d->looked_again = false;
		d->scans_in_cycle = 0;
		memset(&d->times, 0, sizeof d->times);
		d->times.t_begin = now;
		d->times.extract_ms = (double)atomic_load(&d->acq.c.extract_ns) / 1e6; /* the counter's value now */
		d->rescans = 0;
		d->sparse_redone = false;
		d->scan_speed = d->sweep_speed;
		jrec(d, "cycle_begin", json_pack("{s:s, s:s}", "recipe", d->recipe->name, "pallet", d->pallet));
		start_scan(d);
		break;
	case ST_SCAN_GOTO:
		if ((mp = move_progress(d)) == 0)
			break;
		if (mp < 0)
			break; /* a fault: handled above on the next tick */
		/* the camera (started again for this scan) has sent a frame; one that does not within 3 s is
		 * lost, and the sweep's end says so (camera trouble: rescan once, then ALARM) */
		if (atomic_load(&d->acq.c.frames) == d->times.camera_frames_at_goto && since_ms(d) < 3000)
			break;
		output(d, CL_OUT_LASER, true);
		atomic_store(&d->acq.scanning, true);
		d->times.t_sweep_start = now;
		d->times.camera_errors_at_start = atomic_load(&d->acq.c.camera_errors);
		{
			cl_tf a = cycle_sweep_pose(d, d->sweep_start), b = cycle_sweep_pose(d, d->sweep_end);
			cycle_sweep_line(d, &a, &b);
			set_state(d, ST_SCAN_SWEEP);
			send_move(d, CL_CMD_SWEEP, &a, &b, d->scan_speed);
		}
		break;
	case ST_SCAN_SWEEP:
		drain_ring(d);
		match_update_maybe(d, now);
		if ((mp = move_progress(d)) == 0)
			break;
		if (mp < 0)
			break;
		d->times.t_sweep_end = now;
		set_state(d, ST_SCAN_SETTLE);
		break;
	case ST_SCAN_SETTLE:
		drain_ring(d);
		if (d->move_active && move_progress(d) == 0)
			break;
		/* done when a frame taken after the robot stopped is in the cloud (every earlier one has its pose by
		 * then: poses arrive in time order); settle_ms bounds the wait (frames that stopped coming) */
		if (since_ms(d) < d->settle_ms && d->times.last_profile_ns < d->times.t_sweep_end)
			break;
		atomic_store(&d->acq.scanning, false);
		acq_stream_for(&d->acq, 0);
		output(d, CL_OUT_LASER, false);
		drain_ring(d);
		{
			/* The camera failed during the sweep when it said so, or when its frames stopped before the sweep
			 * ended (a camera that vanished without a word yet). */
			int64_t last_frame = atomic_load(&d->acq.c.last_frame_ns);
			bool frames_stopped = last_frame < d->times.t_sweep_end - 250000000;
			bool camera_trouble = atomic_load(&d->acq.c.camera_errors) != d->times.camera_errors_at_start ||
					      !atomic_load(&d->acq.camera_ok) || frames_stopped;
			if (camera_trouble)
				atomic_store(&d->acq.reopen_request, true);
			double sweep_s = (double)(d->times.t_sweep_end - d->times.t_sweep_start) / 1e9;
			double gap = cl_sweep_cover_gap(&d->times.cover);
			bool sparse = !camera_trouble && d->times.frames > 0 && gap > d->max_profile_gap_mm;
			bool redo = sparse && !d->sparse_redone; /* once a look: see below */
			const cl_tri_counts *dr = &d->times.dropped;
			cl_info("cycle %llu: sweep %.2f s at %.0f mm/s, %llu profiles (largest gap %.2f mm, span %.1f of %.1f mm), "
				"%zu points (dropped: %u no line, %u invalid, %u grazing, %u outside the workspace; %llu frames "
				"without a pose)%s",
				(unsigned long long)d->cycle, sweep_s, d->scan_speed, (unsigned long long)d->times.frames,
				d->times.cover.max_gap, fabs(d->times.cover.last - d->times.cover.first), d->times.cover.length,
				d->cloud.n, dr->no_line, dr->invalid, dr->grazing, dr->outside,
				(unsigned long long)(atomic_load(&d->acq.c.no_pose) + atomic_load(&d->acq.c.pose_late) -
						     d->times.no_pose_at_start),
				camera_trouble ? ", camera lost during it" : "");
			jrec(d, "scan", json_pack("{s:I, s:I, s:f, s:f, s:b, s:b, s:b, s:i}", "profiles",
						  (json_int_t)d->times.frames, "points", (json_int_t)d->cloud.n, "max_gap_mm", gap,
						  "speed_mm_s", d->scan_speed, "camera_lost", camera_trouble, "sparse", sparse,
						  "redone", redo, "rescan", d->rescans));
			if (camera_trouble || d->times.frames == 0) {
				if (d->rescans++ < 1) {
					cl_warn("cycle %llu: scan incomplete (camera lost mid-sweep): rescanning once",
						(unsigned long long)d->cycle);
					start_scan(d);
				} else {
					alarm_now(d, "camera lost mid-sweep twice: no usable scan");
				}
				break;
			}
			if (redo) {
				/* A stretch of the pallet unseen (frames lost, or slower than the sweep needs): parts seen in
				 * slices fall apart and fit wrongly. Once more; slower when the frames came too slowly on
				 * average (a saturated link: the rest of the cycle at that speed, so that the rate this scan
				 * had leaves half the limit), at the same speed after a one-off hole. */
				const cl_sweep_cover *cv = &d->times.cover;
				double pitch = cv->n > 1 ? fabs(cv->last - cv->first) / (double)(cv->n - 1) : gap;
				double v = d->scan_speed * fmin(1.0, 0.5 * d->max_profile_gap_mm / pitch);
				if (v < d->sweep_speed / 10)
					v = d->sweep_speed / 10;
				cl_warn("cycle %llu: scan too sparse (a %.2f mm stretch unseen, limit %.2f; %llu profiles, %.2f mm "
					"apart on average): rescanning at %.0f mm/s",
					(unsigned long long)d->cycle, gap, d->max_profile_gap_mm, (unsigned long long)d->times.frames,
					pitch, v);
				d->scan_speed = v;
				d->sparse_redone = true;
				start_scan(d);
				break;
			}
			if (sparse) /* twice: the matcher's own checks (coverage, ambiguity) judge what it saw */
				cl_warn("cycle %llu: the rescan is too sparse as well (a %.2f mm stretch unseen): matching it as it is",
					(unsigned long long)d->cycle, gap);
		}
		d->times.points = d->cloud.n;
		if (d->scan_dir[0]) {
			char path[700];
			if (d->scans_in_cycle <= 1)
				snprintf(path, sizeof path, "%s/scan-%06llu.ply", d->scan_dir, (unsigned long long)d->cycle);
			else /* a rescan's cloud beside the first: the two are what a failed look is judged on */
				snprintf(path, sizeof path, "%s/scan-%06llu-%d.ply", d->scan_dir, (unsigned long long)d->cycle,
					 d->scans_in_cycle);
			if (cl_cloud_write_ply(path, &d->cloud, CL_PLY_BINARY_LE) < 0)
				cl_warn("saving the scan: %s", cl_err_msg());
		}
		start_match(d);
		break;
	case ST_MATCH:
		break; /* cycle_match_done() moves on */
	case ST_NEXT_STEP:
		next_step(d);
		break;
	case ST_MOVE:
		if ((mp = move_progress(d)) == 1)
			move_done(d);
		else if (mp < 0 && d->state == ST_MOVE && !robot_fault)
			alarm_now(d, "%s failed (result %s), step %d", cl_plan_move_name(d->move_index),
				  cl_cellmap_result_name(st.result), d->step);
		break;
	case ST_VACUUM_ON:
		if (st.vacuum_ok) {
			d->holding = true;
			jrec(d, "picked", json_pack("{s:i, s:b, s:i, s:o}", "step", d->step, "ok", 1, "grasp", d->plan.grasp,
						   "targets", plan_json(&d->plan)));
			begin_move(d, CL_MOVE_LIFT);
		} else if (since_ms(d) > d->vacuum_timeout_ms) {
			output(d, CL_OUT_VACUUM, false);
			cl_warn("cycle %llu: step %d: no vacuum-ok within %d ms: backing off, trying another part",
				(unsigned long long)d->cycle, d->step, d->vacuum_timeout_ms);
			jrec(d, "picked", json_pack("{s:i, s:b, s:s}", "step", d->step, "ok", 0, "why", "no vacuum-ok"));
			begin_move(d, MOVE_BACK_UP);
		}
		break;
	case ST_VACUUM_OFF:
		if (!st.vacuum_ok || since_ms(d) > d->vacuum_timeout_ms) {
			d->holding = false;
			begin_move(d, CL_MOVE_RETREAT);
		}
		break;
	case ST_HOME:
		if ((mp = move_progress(d)) == 0 || mp < 0)
			break;
		output(d, CL_OUT_PALLET_RELEASE, true);
		output(d, CL_OUT_CONVEYOR, true);
		set_state(d, ST_RELEASE);
		break;
	case ST_RELEASE:
		if (st.pallet_in_pos && since_ms(d) < 10000)
			break;
		output(d, CL_OUT_PALLET_RELEASE, false);
		d->times.t_end = now;
		{
			struct cycle_times *t = &d->times;
			int placed = 0, skipped = 0;
			for (int s = 0; s < d->recipe->n_steps; s++)
				placed += d->step_placed[s], skipped += !d->step_placed[s];
			double sweep_ms = (double)(t->t_sweep_end - t->t_sweep_start) / 1e6;
			double latency_ms = t->t_first_target ? t->latency_ms : -1;
			cl_notice("cycle %llu done: %d placed, %d skipped; sweep %.0f ms, extraction %.1f ms, matching %.1f ms after "
				  "the sweep (%d of %d clusters during it), robot %.0f ms, sweep end to first target %.1f ms (its match "
				  "%.1f ms), total %.0f ms",
				  (unsigned long long)d->cycle, placed, skipped, sweep_ms,
				  (double)atomic_load(&d->acq.c.extract_ns) / 1e6 - t->extract_ms, t->match_ms,
				  d->match_result.clusters_reused, d->match_result.n_clusters, (double)t->robot_ns / 1e6, latency_ms,
				  t->t_first_target ? t->first_match_ms : -1.0, (double)(t->t_end - t->t_begin) / 1e6);
			jrec(d, "cycle_end", json_pack("{s:s, s:i, s:i, s:f, s:f, s:f, s:f, s:f, s:f, s:f, s:f, s:f}", "outcome",
						       "done", "placed", placed, "skipped", skipped, "sweep_ms", sweep_ms, "extract_ms",
						       (double)atomic_load(&d->acq.c.extract_ns) / 1e6 - t->extract_ms, "match_ms",
						       t->match_ms, "robot_ms", (double)t->robot_ns / 1e6, "latency_ms", latency_ms,
						       "settle_ms", t->t_first_target ? t->settle_ms : -1.0, "first_match_ms",
						       t->t_first_target ? t->first_match_ms : -1.0, "plan_ms",
						       t->t_first_target ? t->plan_ms : -1.0, "total_ms", (double)(t->t_end - t->t_begin) / 1e6));
		}
		d->cycle_open = false;
		d->cycles_done++;
		if (d->reload_requested) { /* between cycles: now */
			d->reload_requested = false;
			daemon_reload(d);
		}
		if (d->max_cycles > 0 && d->cycles_done >= (uint64_t)d->max_cycles) {
			cl_notice("%llu cycles done, as asked: stopping", (unsigned long long)d->cycles_done);
			set_state(d, ST_STOPPED);
		} else {
			set_state(d, ST_WAIT_PALLET);
		}
		break;
	case ST_FAULT_WAIT:
		if (st.estop)
			break;
		if (st.state == CL_STATE_FAULT) {
			if (since_ms(d) > 200)
				send_reset(d);
			break;
		}
		if (!st.robot_ready)
			break;
		cl_notice("robot fault cleared: resuming");
		resume(d);
		break;
	case ST_ALARM:
		if (d->alarm_reset_requested || (d->alarm_reset_s > 0 && since_ms(d) > d->alarm_reset_s * 1000)) {
			if (st.state == CL_STATE_FAULT) {
				if (since_ms(d) > d->alarm_reset_s * 1000 + 200)
					send_reset(d);
				break;
			}
			if (!st.robot_ready || st.state == CL_STATE_MOVING)
				break;
			cl_notice("alarm reset (%s): %s", d->alarm_reset_requested ? "by request" : "automatic", d->alarm_why);
			d->alarm_reset_requested = false;
			jrec(d, "alarm_reset", json_pack("{s:s}", "why", d->alarm_why));
			d->holding = false;
			output(d, CL_OUT_VACUUM, false);
			resume(d);
		}
		break;
	case ST_STOPPED:
		cl_evloop_stop(d->loop);
		break;
	case ST_COUNT:
		break;
	}
}

/* The targets of the pick whose part is on the cup, from the journal's last "picked" record of that step. */
struct recover_ctx {
	struct daemon *d;
	uint64_t cycle;
	bool found;
};

static int recover_fn(json_t *rec, void *user)
{
	struct recover_ctx *c = user;
	const char *type = json_string_value(json_object_get(rec, "type"));
	if (!type || strcmp(type, "picked") || (uint64_t)json_integer_value(json_object_get(rec, "cycle")) != c->cycle ||
	    json_integer_value(json_object_get(rec, "step")) != c->d->step || !json_is_true(json_object_get(rec, "ok")))
		return 0;
	json_t *targets = json_object_get(rec, "targets");
	if (json_array_size(targets) != CL_MOVE_COUNT)
		return 0;
	for (int m = 0; m < CL_MOVE_COUNT; m++) {
		json_t *a = json_array_get(targets, (size_t)m);
		double v[16];
		if (json_array_size(a) != 16)
			return 0;
		for (int i = 0; i < 16; i++)
			v[i] = json_number_value(json_array_get(a, (size_t)i));
		if (cl_tf_from_m16(v, "journal targets", &c->d->plan.T_W_T[m]) < 0)
			return 0;
	}
	c->d->plan.step = c->d->step;
	c->d->plan.grasp = (int)json_integer_value(json_object_get(rec, "grasp"));
	c->found = true;
	return 0;
}

int cycle_init(struct daemon *d, const cl_journal_state *js)
{
	d->state = ST_START;
	d->state_since_ns = now_ns();
	d->cycle = js->last_cycle;
	d->cycle_open = js->cycle_open;
	snprintf(d->pallet, sizeof d->pallet, "%s", js->pallet);
	if (d->cycle_open) {
		for (int s = 0; s < CL_JOURNAL_MAX_STEPS; s++) {
			d->step_done[s] = js->done[s];
			d->step_placed[s] = js->placed[s];
			if (js->picked[s]) {
				d->holding = true;
				d->step = s;
			}
		}
		int placed = 0;
		for (int s = 0; s < CL_JOURNAL_MAX_STEPS; s++)
			placed += js->placed[s];
		if (d->holding) {
			struct recover_ctx c = { .d = d, .cycle = d->cycle };
			cl_journal_read(d->journal_path, recover_fn, &c, NULL);
			if (!c.found) {
				cl_warn("journal: step %d was picked but its targets are not in the journal: rescanning", d->step);
				d->holding = false;
			}
		}
		cl_notice("journal: cycle %llu open (pallet %s): %d step(s) placed before the restart%s",
			  (unsigned long long)d->cycle, d->pallet, placed, d->holding ? ", a part on the cup" : "");
	}
	return 0;
}
