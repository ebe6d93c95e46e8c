/* The simulated cell's state machine: robot motions, gripper, conveyor, faults, truth and report. */
#include "sim.h"

#include "clampless/can.h"
#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/match.h"

#include <errno.h>
#include <sys/socket.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define DEG (M_PI / 180.0)

static double mono_s(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return ts.tv_sec + ts.tv_nsec * 1e-9;
}

double sim_now(const struct sim *s)
{
	return mono_s() - s->t0_mono;
}

/* ---- configuration ---- */

static int cfg_d(const cl_config *cfg, const char *key, double def, double lo, double hi, double *out)
{
	return cl_config_double(cfg, key, def, lo, hi, out);
}

static int read_config(struct sim *s, const cl_config *cfg)
{
	static const char *const sim_keys[] = { "recipe", "parts", "seed", "clearance_mm", "rest", "pick_tol_mm", "pick_tol_deg",
						"vacuum_delay_ms", "laser_always_on", "control", "camera", "robot",
						"conveyor", "render", "faults", NULL };
	static const char *const cam_keys[] = { "serial", "address", "fps", "packet_loss", NULL };
	static const char *const rest_modes[] = { "any", "upright", NULL }; /* sim.rest: faces drawn by weight, or M's z up */
	static const char *const robot_keys[] = { "speed_max_mm_s", "rot_speed_deg_s", "approach_speed_mm_s",
						  "reach_mm", "home", NULL };
	static const char *const conv_keys[] = { "leave_s", "transfer_s", NULL };
	static const char *const fault_keys[] = { "stall", "vacuum_loss", "camera_stop_mid_sweep", "estop", "nudge",
						  "camera_slow", NULL };
	struct sim_config *c = &s->cfg;
	int r;
	if ((r = cl_config_check_keys(cfg, "sim", sim_keys)) < 0 || (r = cl_config_check_keys(cfg, "sim.camera", cam_keys)) < 0 ||
	    (r = cl_config_check_keys(cfg, "sim.robot", robot_keys)) < 0 ||
	    (r = cl_config_check_keys(cfg, "sim.conveyor", conv_keys)) < 0 ||
	    (r = cl_config_check_keys(cfg, "sim.faults", fault_keys)) < 0)
		return r;
	if ((r = cl_cell_geometry_from_config(cfg, "cell", &s->geo)) < 0)
		return r;
	const char *str;
	if ((r = cl_config_string(cfg, "sim.camera.serial", "CLSIM0001", &str)) < 0)
		return r;
	snprintf(c->serial, sizeof c->serial, "%s", str);
	if ((r = cl_config_string(cfg, "sim.camera.address", "127.0.0.1", &str)) < 0)
		return r;
	snprintf(c->address, sizeof c->address, "%s", str);
	if ((r = cl_config_string(cfg, "sim.control", "", &str)) < 0)
		return r;
	snprintf(c->control_path, sizeof c->control_path, "%s", str);
	long long v;
	double ms;
	bool b;
	if ((r = cfg_d(cfg, "sim.camera.fps", 50, 0.1, 200, &c->fps)) < 0 ||
	    (r = cfg_d(cfg, "sim.camera.packet_loss", 0, 0, 1, &c->packet_loss)) < 0 ||
	    (r = cfg_d(cfg, "sim.pick_tol_mm", 1.0, 0.001, 100, &c->pick_tol_mm)) < 0 ||
	    (r = cfg_d(cfg, "sim.pick_tol_deg", 3.0, 0.001, 90, &c->pick_tol_deg)) < 0 ||
	    (r = cfg_d(cfg, "sim.vacuum_delay_ms", 50, 0, 10000, &ms)) < 0 ||
	    (r = cfg_d(cfg, "sim.clearance_mm", 5, 0, 100, &c->clearance_mm)) < 0 ||
	    (r = cl_config_enum(cfg, "sim.rest", rest_modes, 0, &c->rest_upright)) < 0 ||
	    (r = cfg_d(cfg, "sim.robot.speed_max_mm_s", 2000, 1, 10000, &c->speed_max_mm_s)) < 0 ||
	    (r = cfg_d(cfg, "sim.robot.rot_speed_deg_s", 180, 1, 3600, &c->rot_speed_deg_s)) < 0 ||
	    (r = cfg_d(cfg, "sim.robot.approach_speed_mm_s", 500, 1, 10000, &c->approach_speed_mm_s)) < 0 ||
	    (r = cfg_d(cfg, "sim.robot.reach_mm", 810, 10, 10000, &c->reach_mm)) < 0 ||
	    (r = cfg_d(cfg, "sim.conveyor.leave_s", 1.0, 0, 600, &c->conveyor_leave_s)) < 0 ||
	    (r = cfg_d(cfg, "sim.conveyor.transfer_s", 2.0, 0, 600, &c->conveyor_transfer_s)) < 0)
		return r;
	c->vacuum_delay_s = ms / 1000.0;
	if ((r = cl_config_int(cfg, "sim.parts", 6, 0, 64, &v)) < 0)
		return r;
	c->parts = (int)v;
	if ((r = cl_config_int(cfg, "sim.seed", 1, 0, INT64_MAX, &v)) < 0)
		return r;
	c->seed = (uint64_t)v;
	if ((r = cl_config_bool(cfg, "sim.laser_always_on", false, &c->laser_always_on)) < 0)
		return r;
	if ((r = cl_config_int(cfg, "modbus.port", CL_CELLMAP_PORT, 0, 65535, &v)) < 0)
		return r;
	c->port = (int)v;
	/* home: the flange 400 mm above the pallet's centre, tool axis down */
	cl_tf T_P_T = { .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 },
			.t = { s->geo.pallet_size[0] / 2, s->geo.pallet_size[1] / 2, 400 } };
	c->home_T_W_T = cl_tf_mul(&s->geo.T_W_P, &T_P_T);
	if ((r = cl_config_tf(cfg, "sim.robot.home", &c->home_T_W_T)) < 0)
		return r;
	struct { const char *key; bool *dst; } fk[] = {
		{ "sim.faults.stall", &s->faults.stall },
		{ "sim.faults.vacuum_loss", &s->faults.vacuum_loss },
		{ "sim.faults.camera_stop_mid_sweep", &s->faults.camera_stop_mid_sweep },
		{ "sim.faults.estop", &s->faults.estop },
		{ "sim.faults.nudge", &s->faults.nudge },
		{ "sim.faults.camera_slow", &s->faults.camera_slow },
	};
	for (size_t i = 0; i < sizeof fk / sizeof fk[0]; i++) {
		if ((r = cl_config_bool(cfg, fk[i].key, *fk[i].dst, &b)) < 0)
			return r;
		*fk[i].dst = b;
	}
	cl_render_params_default(&s->render);
	if ((r = cl_render_params_from_config(cfg, "sim.render", &s->render)) < 0)
		return r;
	return 0;
}

/* ---- models: symmetry and grasps ---- */

static int model_extras(struct sim *s)
{
	s->extra = calloc((size_t)s->scene->n_models, sizeof *s->extra);
	if (!s->extra)
		return cl_errorf(-ENOMEM, "cellsim: out of memory");
	for (int m = 0; m < s->scene->n_models; m++) {
		struct model_extra *x = &s->extra[m];
		static const double I[9] = { 1, 0, 0, 0, 1, 0, 0, 0, 1 };
		memcpy(x->sym[0], I, sizeof I);
		x->n_sym = 1;
		const char *name = s->scene->models[m].name;
		int rm = s->recipe ? cl_recipe_model_index(s->recipe, name) : -1;
		if (rm >= 0 && s->recipe->models[rm].symmetry[0]) {
			cl_match_symmetry sym;
			double store[64][9];
			int r = cl_match_symmetry_parse(s->recipe->models[rm].symmetry, &sym, store);
			if (r < 0)
				return r;
			for (int k = 0; k < sym.n_rotations && x->n_sym < 65; k++)
				memcpy(x->sym[x->n_sym++], sym.rotations[k], sizeof(double) * 9);
			if (sym.continuous)
				cl_warn("cellsim: model %s: continuous symmetry is measured at its sampled rotations only", name);
		}
		for (int st = 0; rm >= 0 && st < s->recipe->n_steps; st++) {
			const cl_recipe_step *step = &s->recipe->steps[st];
			if (step->model != rm)
				continue;
			for (int g = 0; g < step->n_grasps && x->n_grasps < SIM_MAX_GRASPS; g++) {
				snprintf(x->grasp_name[x->n_grasps], CL_RECIPE_NAME_MAX, "%s", step->grasps[g].name);
				x->T_M_G[x->n_grasps++] = step->grasps[g].T_M_G;
			}
		}
		if (!x->n_grasps) {
			/* no recipe grasp: the top face's centre, cup axis pointing down into it */
			double lo[3], hi[3];
			cl_mesh_bbox(&s->scene->models[m].mesh, lo, hi);
			x->T_M_G[0] = (cl_tf){ .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 },
					       .t = { (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] } };
			snprintf(x->grasp_name[0], CL_RECIPE_NAME_MAX, "top-centre");
			x->n_grasps = 1;
		}
	}
	return 0;
}

/* ---- pallets ---- */

static int add_sim_part(struct sim *s, int model, const cl_tf *T)
{
	if (s->n_parts == s->cap_parts) {
		int cap = s->cap_parts ? 2 * s->cap_parts : 16;
		struct sim_part *p = realloc(s->parts, sizeof *p * (size_t)cap);
		if (!p)
			return cl_errorf(-ENOMEM, "cellsim: out of memory");
		s->parts = p;
		s->cap_parts = cap;
	}
	s->parts[s->n_parts] = (struct sim_part){ .model = model, .T_P_M = *T, .where = PART_ON_PALLET,
						  .pallet = s->pallet };
	return s->n_parts++;
}

/* The renderer's scene: the parts on the pallet now, and the ones placed (they stay out of the camera's view on
 * the assembly table, but are real geometry). Held parts ride on the gripper, which is not drawn either. */
static void sync_scene(struct sim *s)
{
	cl_scene_clear_parts(s->scene);
	for (int i = 0; i < s->n_parts; i++)
		if (s->parts[i].where == PART_ON_PALLET || s->parts[i].where == PART_PLACED ||
		    s->parts[i].where == PART_DROPPED)
			cl_scene_add_part(s->scene, s->parts[i].model, &s->parts[i].T_P_M);
	atomic_fetch_add(&s->scene_version, 1);
}

/* A new pallet of random parts (pallet number s->pallet), written to the truth file. */
static int new_pallet(struct sim *s, const char *scene_file)
{
	cl_scene_clear_parts(s->scene);
	int r;
	if (scene_file) {
		if ((r = cl_scene_read_json(s->scene, scene_file)) < 0)
			return r;
	} else if (s->cfg.parts > 0) {
		int *models = malloc(sizeof(int) * (size_t)s->cfg.parts);
		if (!models)
			return cl_errorf(-ENOMEM, "cellsim: out of memory");
		uint64_t x = s->cfg.seed * 0x9E3779B97F4A7C15ull + (uint64_t)s->pallet;
		for (int i = 0; i < s->cfg.parts; i++) {
			x ^= x >> 33;
			x *= 0xff51afd7ed558ccdull;
			x ^= x >> 33;
			models[i] = (int)(x % (uint64_t)s->scene->n_models);
		}
		s->scene->rest_upright = s->cfg.rest_upright;
		r = cl_scene_place_random(s->scene, models, s->cfg.parts, s->cfg.seed + (uint64_t)s->pallet - 1,
					  s->cfg.clearance_mm);
		free(models);
		if (r < 0)
			return r;
	}
	int n = s->scene->n_parts;
	cl_scene_part *tmp = malloc(sizeof *tmp * (size_t)(n ? n : 1));
	if (!tmp)
		return cl_errorf(-ENOMEM, "cellsim: out of memory");
	memcpy(tmp, s->scene->parts, sizeof *tmp * (size_t)n);
	for (int i = 0; i < n; i++)
		if ((r = add_sim_part(s, tmp[i].model, &tmp[i].T_P_M)) < 0) {
			free(tmp);
			return r;
		}
	free(tmp);
	s->pallet_in_pos = true;
	if ((r = sim_write_truth(s)) < 0)
		return r;
	sync_scene(s);
	return 0;
}

int sim_write_truth(struct sim *s)
{
	if (!s->truth_path[0])
		return 0;
	/* the truth of the pallet now at the stop: its parts as they arrived */
	int r = 0;
	/* share the models' names without recomputing them: a shallow view of the scene */
	cl_scene view = *s->scene;
	view.parts = NULL;
	view.n_parts = view.cap_parts = 0;
	for (int i = 0; i < s->n_parts; i++)
		if (s->parts[i].pallet == s->pallet && s->parts[i].where == PART_ON_PALLET)
			if ((r = cl_scene_add_part(&view, s->parts[i].model, &s->parts[i].T_P_M)) < 0)
				break;
	if (r >= 0)
		r = cl_scene_write_json(&view, s->truth_path);
	free(view.parts);
	return r < 0 ? r : 0;
}

int sim_init(struct sim *s, const cl_config *cfg, const char *scene_file)
{
	int r;
	pthread_mutex_init(&s->lock, NULL);
	s->t0_mono = mono_s();
	s->held = -1;
	s->can_fd = -1;
	s->stall_at = -1;
	s->pallet_left_at = -1;
	s->release_since = -1;
	s->pallet = 1;
	if ((r = read_config(s, cfg)) < 0)
		return r;
	cl_camera_model_default_cell(&s->cam);
	s->pose = s->cfg.home_T_W_T;
	s->state = CL_STATE_IDLE;
	if ((r = cl_scene_create(s->geo.pallet_size, &s->scene)) < 0)
		return r;
	const char *recipe;
	if ((r = cl_config_string(cfg, "sim.recipe", NULL, &recipe)) < 0)
		return r;
	if (!recipe && (r = cl_config_string(cfg, "daemon.recipe", NULL, &recipe)) < 0)
		return r;
	if (!recipe)
		return cl_errorf(-CL_ENOTFOUND, "%s: sim.recipe: missing (the simulated parts are the recipe's models)",
				 cl_config_name(cfg));
	char path[1024];
	if ((r = cl_config_resolve_path(cfg, recipe, path, sizeof path)) < 0 || (r = cl_recipe_load(path, &s->recipe)) < 0)
		return r;
	if ((r = cl_scene_load_recipe_models(s->scene, s->recipe)) < 0)
		return r;
	if ((r = model_extras(s)) < 0)
		return r;
	s->events = calloc(SIM_MAX_EVENTS, sizeof *s->events);
	if (!s->events)
		return cl_errorf(-ENOMEM, "cellsim: out of memory");
	return new_pallet(s, scene_file);
}

void sim_finish(struct sim *s)
{
	cl_scene_destroy(s->scene);
	cl_recipe_destroy(s->recipe);
	free(s->parts);
	free(s->extra);
	free(s->events);
	pthread_mutex_destroy(&s->lock);
}

static struct event *add_event(struct sim *s, int kind, double now)
{
	if (s->n_events >= SIM_MAX_EVENTS) {
		s->events_dropped++;
		return NULL;
	}
	struct event *e = &s->events[s->n_events++];
	memset(e, 0, sizeof *e);
	e->kind = kind;
	e->t_s = now;
	e->part = -1;
	return e;
}

/* ---- robot ---- */

static cl_tf interp(const cl_tf *a, const cl_tf *b, double u)
{
	cl_quat qa = cl_tf_quat(a), qb = cl_tf_quat(b), q = cl_quat_slerp(qa, qb, u);
	double t[3];
	for (int k = 0; k < 3; k++)
		t[k] = a->t[k] + u * (b->t[k] - a->t[k]);
	return cl_tf_from_quat(q, t);
}

cl_tf sim_pose_at(const struct sim *s, double t)
{
	if (!s->mo.active)
		return s->pose;
	if (s->stall_at >= 0 && t > s->stall_at)
		t = s->stall_at;
	for (int i = 0; i < s->mo.n_seg; i++) {
		if (t <= s->mo.seg[i].t1) {
			double d = s->mo.seg[i].t1 - s->mo.seg[i].t0;
			double u = d > 0 ? (t - s->mo.seg[i].t0) / d : 1;
			u = u < 0 ? 0 : u > 1 ? 1 : u;
			return interp(&s->mo.seg[i].a, &s->mo.seg[i].b, u);
		}
	}
	return s->mo.seg[s->mo.n_seg - 1].b;
}

void sim_can_send(struct sim *s, double now)
{
	if (s->can_fd < 0 || s->mo.code != CL_CMD_SWEEP || s->mo.n_seg < 1 || now - s->can_last_t < 0.001)
		return;
	s->can_last_t = now;
	/* the sweep's line is its last segment (the first, when there are two, is the move to its start) */
	const cl_tf *a = &s->mo.seg[s->mo.n_seg - 1].a, *b = &s->mo.seg[s->mo.n_seg - 1].b;
	cl_tf T = sim_pose_at(s, now);
	double len = 0, pos = 0;
	for (int k = 0; k < 3; k++)
		len += (b->t[k] - a->t[k]) * (b->t[k] - a->t[k]);
	len = sqrt(len);
	if (len < 1)
		return;
	for (int k = 0; k < 3; k++)
		pos += (T.t[k] - a->t[k]) * (b->t[k] - a->t[k]) / len;
	struct cl_can_position p = { .pos_um = (int32_t)lround(pos * 1000), .counter = s->can_counter++,
				     .flags = CL_CAN_POS_VALID | (s->mo.active ? CL_CAN_POS_MOVING : 0) };
	struct can_frame f;
	cl_can_encode_position(&f, CL_CAN_ID_POSITION, &p);
	if (send(s->can_fd, &f, sizeof f, MSG_DONTWAIT | MSG_NOSIGNAL) < 0)
		s->can_send_errors++;
	else
		s->can_sent++;
}

static double move_time(const struct sim *s, const cl_tf *a, const cl_tf *b, double speed)
{
	double v = fmin(speed, s->cfg.speed_max_mm_s);
	double t = cl_tf_dist_between(a, b) / v;
	double tr = cl_tf_angle_between(a, b) / (s->cfg.rot_speed_deg_s * DEG);
	return fmax(fmax(t, tr), 1e-3);
}

static void stop_motion(struct sim *s, double now)
{
	if (s->mo.active) {
		s->pose = sim_pose_at(s, now);
		s->mo.active = false;
	}
	s->stall_at = -1;
}

static void go_fault(struct sim *s, int fault, double now)
{
	stop_motion(s, now);
	s->state = CL_STATE_FAULT;
	s->fault = fault;
}

static int judge(struct sim *s, const uint16_t *hr, double now, uint16_t seq)
{
	int code = hr[CL_HR_CMD_CODE];
	if (code <= CL_CMD_NONE || code >= CL_CMD_COUNT)
		return CL_RESULT_UNKNOWN_CMD;
	if (code == CL_CMD_ABORT) {
		stop_motion(s, now);
		if (s->state != CL_STATE_FAULT)
			s->state = CL_STATE_DONE;
		s->done_seq = seq;
		return CL_RESULT_ACCEPTED;
	}
	if (s->mo.active)
		return CL_RESULT_BUSY;
	bool wd_stale = s->watchdog_ms && now - s->heartbeat_t > s->watchdog_ms / 1000.0;
	if (code == CL_CMD_RESET) {
		if (s->faults.estop || wd_stale)
			return CL_RESULT_NOT_READY;
		s->state = CL_STATE_IDLE;
		s->fault = CL_FAULT_NONE;
		s->done_seq = seq;
		return CL_RESULT_ACCEPTED;
	}
	if (s->state == CL_STATE_FAULT || s->faults.estop)
		return CL_RESULT_NOT_READY;
	float speed = cl_cellmap_get_f32(hr + CL_HR_CMD_SPEED);
	if (!isfinite(speed) || !(speed > 0))
		return CL_RESULT_BAD_ARG;
	cl_tf a = s->cfg.home_T_W_T, b = a;
	if (code != CL_CMD_HOME && cl_cellmap_get_pose(hr + CL_HR_CMD_POSE_A, "POSE_A", &a) < 0)
		return CL_RESULT_BAD_ARG;
	if (code == CL_CMD_SWEEP && cl_cellmap_get_pose(hr + CL_HR_CMD_POSE_B, "POSE_B", &b) < 0)
		return CL_RESULT_BAD_ARG;
	const cl_tf *targets[2] = { &a, &b };
	for (int i = 0; i < (code == CL_CMD_SWEEP ? 2 : 1); i++) {
		const double *t = targets[i]->t;
		if (sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]) > s->cfg.reach_mm)
			return CL_RESULT_UNREACHABLE;
	}
	struct motion *m = &s->mo;
	memset(m, 0, sizeof *m);
	m->seq = seq;
	m->code = code;
	cl_tf from = s->pose;
	double t0 = now;
	m->seg[0].t0 = t0;
	m->seg[0].a = from;
	m->seg[0].b = a;
	if (code == CL_CMD_SWEEP) {
		/* the approach as MOVE_TO at the robot's approach speed, then the pass at constant SPEED */
		m->seg[0].t1 = t0 + move_time(s, &from, &a, fmax(speed, s->cfg.approach_speed_mm_s));
		m->seg[1].t0 = m->seg[0].t1;
		m->seg[1].t1 = m->seg[1].t0 + move_time(s, &a, &b, speed);
		m->seg[1].a = a;
		m->seg[1].b = b;
		m->n_seg = 2;
	} else {
		m->seg[0].t1 = t0 + move_time(s, &from, &a, speed);
		m->n_seg = 1;
	}
	m->active = true;
	s->stall_at = s->faults.stall ? now : -1;
	s->state = CL_STATE_MOVING;
	if (s->held >= 0)
		s->transfer_start = now;
	return CL_RESULT_ACCEPTED;
}

void sim_hr_written(struct sim *s, const uint16_t *hr, double now)
{
	if (hr[CL_HR_HEARTBEAT] != s->heartbeat) {
		s->heartbeat = hr[CL_HR_HEARTBEAT];
		s->heartbeat_t = now;
	}
	if (hr[CL_HR_WATCHDOG_MS] != s->watchdog_ms) {
		s->watchdog_ms = hr[CL_HR_WATCHDOG_MS];
		s->heartbeat_t = now; /* the period starts when it is set */
	}
	uint16_t seq = hr[CL_HR_CMD_SEQ];
	if (seq == 0 || seq == s->ack_seq)
		return; /* rule 2: a command runs at most once */
	sim_update(s, now);
	s->result = judge(s, hr, now, seq);
	s->ack_seq = seq;
	cl_debug("cellsim: seq %u %s -> %s", seq, cl_cellmap_cmd_name(hr[CL_HR_CMD_CODE]),
		 cl_cellmap_result_name(s->result));
}

/* ---- gripper ---- */

static double axis_angle(const cl_tf *a, const cl_tf *b)
{
	double c = a->r[2] * b->r[2] + a->r[5] * b->r[5] + a->r[8] * b->r[8];
	return acos(c > 1 ? 1 : c < -1 ? -1 : c);
}

static cl_tf T_P_G_at(const struct sim *s, double now)
{
	cl_tf T_W_T = sim_pose_at(s, now), T_P_W = cl_tf_inv(&s->geo.T_W_P);
	cl_tf T_W_G = cl_tf_mul(&T_W_T, &s->geo.T_T_G);
	return cl_tf_mul(&T_P_W, &T_W_G);
}

/* The vacuum went on: a part is held when the cup sits on one of its grasps (any symmetric equivalent) to within
 * pick_tol_mm in position and pick_tol_deg in the cup's axis (a cup grips at any turn about its axis). */
static void try_pick(struct sim *s, double now)
{
	if (!s->pallet_in_pos)
		return;
	cl_tf G = T_P_G_at(s, now);
	int best = -1, best_g = -1;
	double best_mm = INFINITY, best_deg = INFINITY;
	for (int i = 0; i < s->n_parts; i++) {
		struct sim_part *p = &s->parts[i];
		if (p->where != PART_ON_PALLET || p->pallet != s->pallet)
			continue;
		const struct model_extra *x = &s->extra[p->model];
		for (int k = 0; k < x->n_sym; k++) {
			cl_tf S = { .t = { 0, 0, 0 } };
			memcpy(S.r, x->sym[k], sizeof S.r);
			cl_tf T = cl_tf_mul(&p->T_P_M, &S);
			for (int g = 0; g < x->n_grasps; g++) {
				cl_tf C = cl_tf_mul(&T, &x->T_M_G[g]);
				double mm = cl_tf_dist_between(&C, &G), deg = axis_angle(&C, &G) / DEG;
				bool ok = mm <= s->cfg.pick_tol_mm && deg <= s->cfg.pick_tol_deg;
				bool best_ok = best >= 0 && best_mm <= s->cfg.pick_tol_mm && best_deg <= s->cfg.pick_tol_deg;
				if ((ok && !best_ok) || (ok == best_ok && mm < best_mm)) {
					best = i;
					best_g = g;
					best_mm = mm;
					best_deg = deg;
				}
			}
		}
	}
	bool ok = best >= 0 && best_mm <= s->cfg.pick_tol_mm && best_deg <= s->cfg.pick_tol_deg;
	bool slip = ok && s->faults.nudge;
	struct event *e = add_event(s, ok && !slip ? EV_PICK : EV_PICK_FAILED, now);
	if (e && best >= 0) {
		e->part = best;
		e->model = s->parts[best].model;
		e->pallet = s->parts[best].pallet;
		snprintf(e->grasp, sizeof e->grasp, "%s", s->extra[e->model].grasp_name[best_g]);
		e->err_mm = best_mm;
		e->err_deg = best_deg;
	}
	if (!ok) {
		cl_info("cellsim: vacuum on, no part at the cup (nearest grasp %.2f mm, %.2f deg off)", best_mm, best_deg);
		return;
	}
	struct sim_part *p = &s->parts[best];
	if (slip) {
		/* one shot: the cup lands on the part's edge and shoves it instead of sealing (turned about the
		 * grasp point, then slid along the pallet's x); the scan the daemon took no longer shows where it is */
		s->faults.nudge = false;
		double z[3] = { 0, 0, 1 }, off[3] = { p->T_P_M.t[0] - G.t[0], p->T_P_M.t[1] - G.t[1], p->T_P_M.t[2] - G.t[2] };
		cl_tf R = cl_tf_from_axis_angle(z, 4 * DEG, NULL), T = cl_tf_mul(&R, &p->T_P_M);
		cl_tf_apply(&R, off, T.t); /* about the cup: R t + (G - R G) */
		for (int k = 0; k < 3; k++)
			T.t[k] += G.t[k];
		T.t[0] += 5;
		p->T_P_M = T;
		cl_warn("cellsim: pick slipped (fault nudge): part %d shoved 5 mm, 4 deg", best);
		sync_scene(s);
		return;
	}
	cl_tf Gi = cl_tf_inv(&G);
	p->T_G_M = cl_tf_mul(&Gi, &p->T_P_M);
	p->where = PART_HELD;
	s->held = best;
	s->transfer_start = now;
	sync_scene(s);
	cl_info("cellsim: picked part %d (%s) by grasp %s, %.3f mm / %.3f deg off", best,
		s->scene->models[p->model].name, s->extra[p->model].grasp_name[best_g], best_mm, best_deg);
}

/* Where the held part is now, in P. */
static cl_tf held_T_P_M(const struct sim *s, double now)
{
	cl_tf G = T_P_G_at(s, now);
	return cl_tf_mul(&G, &s->parts[s->held].T_G_M);
}

static void place(struct sim *s, double now)
{
	struct sim_part *p = &s->parts[s->held];
	p->T_P_M = held_T_P_M(s, now);
	p->where = PART_PLACED;
	cl_tf T_W_M = cl_tf_mul(&s->geo.T_W_P, &p->T_P_M), T_A_W = cl_tf_inv(&s->geo.T_W_A);
	cl_tf T_A_M = cl_tf_mul(&T_A_W, &T_W_M);
	struct event *e = add_event(s, EV_PLACE, now);
	if (e) {
		e->part = s->held;
		e->model = p->model;
		e->pallet = p->pallet;
		e->T_A_M = T_A_M;
		e->err_mm = e->err_deg = INFINITY;
		/* against every step of this model and every symmetric equivalent: the nearest target */
		const struct model_extra *x = &s->extra[p->model];
		int rm = cl_recipe_model_index(s->recipe, s->scene->models[p->model].name);
		for (int st = 0; st < s->recipe->n_steps; st++) {
			if (s->recipe->steps[st].model != rm)
				continue;
			for (int k = 0; k < x->n_sym; k++) {
				cl_tf S = { .t = { 0, 0, 0 } };
				memcpy(S.r, x->sym[k], sizeof S.r);
				cl_tf T = cl_tf_mul(&s->recipe->steps[st].T_A_M, &S);
				double deg = cl_tf_angle_between(&T, &T_A_M) / DEG, mm = cl_tf_dist_between(&T, &T_A_M);
				if (deg + mm < e->err_deg + e->err_mm) {
					e->err_deg = deg;
					e->err_mm = mm;
					e->target_T_A_M = s->recipe->steps[st].T_A_M;
				}
			}
		}
		cl_info("cellsim: placed part %d (%s): %.3f mm, %.3f deg from the target", e->part,
			s->scene->models[p->model].name, e->err_mm, e->err_deg);
	}
	s->held = -1;
	sync_scene(s);
}

/* A dropped part falls: onto the pallet when its centre of mass is above it, resting on the stable face nearest
 * to the way it was turned, with its heading kept; elsewhere it is gone (on the floor, out of the cell). */
static void settle(struct sim *s, struct sim_part *p)
{
	const cl_scene_model *md = &s->scene->models[p->model];
	double c[3];
	cl_tf_apply(&p->T_P_M, md->com, c);
	if (!s->pallet_in_pos || c[0] < 0 || c[1] < 0 || c[0] > s->geo.pallet_size[0] || c[1] > s->geo.pallet_size[1]) {
		p->where = PART_GONE;
		return;
	}
	/* the pallet's down direction in M, against each stable face's down normal (row 2 of R_S_M, negated) */
	double down[3] = { -p->T_P_M.r[2], -p->T_P_M.r[5], -p->T_P_M.r[8] };
	int best = 0;
	double best_dot = -2;
	for (int k = 0; k < md->n_stable; k++) {
		const double *r = md->stable[k].T_S_M.r;
		double d = -(r[6] * down[0] + r[7] * down[1] + r[8] * down[2]);
		if (d > best_dot) {
			best_dot = d;
			best = k;
		}
	}
	cl_tf S = md->stable[best].T_S_M, Si = cl_tf_inv(&S), R = cl_tf_mul(&p->T_P_M, &Si);
	double yaw = atan2(R.r[3], R.r[0]), z[3] = { 0, 0, 1 };
	cl_tf Rz = cl_tf_from_axis_angle(z, yaw, NULL), T = cl_tf_mul(&Rz, &S);
	double c2[3];
	cl_tf_apply(&T, md->com, c2);
	T.t[0] += c[0] - c2[0];
	T.t[1] += c[1] - c2[1];
	p->T_P_M = T;
	p->where = PART_DROPPED;
}

static void drop(struct sim *s, double now)
{
	struct sim_part *p = &s->parts[s->held];
	p->T_P_M = held_T_P_M(s, now);
	settle(s, p);
	struct event *e = add_event(s, EV_DROP, now);
	if (e) {
		e->part = s->held;
		e->model = p->model;
		e->pallet = p->pallet;
	}
	cl_warn("cellsim: vacuum lost: part %d dropped", s->held);
	s->held = -1;
	s->vacuum_ok = false;
	sync_scene(s);
}

void sim_coil(struct sim *s, int coil, bool on, double now)
{
	if (coil < 0 || coil >= CL_COIL_COUNT || s->coils[coil] == on)
		return;
	s->coils[coil] = on;
	if (coil != CL_COIL_VACUUM)
		return;
	s->vacuum_on = on;
	if (on) {
		s->vacuum_on_t = now;
		if (s->held < 0)
			try_pick(s, now);
	} else {
		s->vacuum_ok = false;
		if (s->held >= 0)
			place(s, now);
	}
}

/* ---- time ---- */

void sim_update(struct sim *s, double now)
{
	/* e-stop */
	if (s->faults.estop && !(s->state == CL_STATE_FAULT && s->fault == CL_FAULT_ESTOP))
		go_fault(s, CL_FAULT_ESTOP, now);
	/* stall switched on while moving / off again: freeze, then resume where it stood */
	if (s->mo.active) {
		if (s->faults.stall && s->stall_at < 0) {
			s->stall_at = now;
		} else if (!s->faults.stall && s->stall_at >= 0) {
			double dt = now - s->stall_at;
			for (int i = 0; i < s->mo.n_seg; i++) {
				s->mo.seg[i].t0 += dt;
				s->mo.seg[i].t1 += dt;
			}
			s->stall_at = -1;
		}
	}
	/* faults during a motion */
	if (s->mo.active && s->stall_at < 0) {
		double t_start = s->mo.seg[0].t0, t_end = s->mo.seg[s->mo.n_seg - 1].t1;
		if (s->faults.vacuum_loss && s->held >= 0 && now >= s->transfer_start + 0.5 * (t_end - s->transfer_start)) {
			s->faults.vacuum_loss = false; /* one shot */
			drop(s, now);
			go_fault(s, CL_FAULT_VACUUM_LOST, now);
		} else if (s->faults.camera_stop_mid_sweep && s->mo.code == CL_CMD_SWEEP && s->mo.n_seg == 2 &&
			   now >= 0.5 * (s->mo.seg[1].t0 + s->mo.seg[1].t1)) {
			s->faults.camera_stop_mid_sweep = false;
			atomic_store(&s->camera_stop_request, 1);
			cl_warn("cellsim: camera stopped mid-sweep (fault switch)");
		}
		if (s->faults.camera_slow && s->mo.code == CL_CMD_SWEEP) {
			s->faults.camera_slow = false; /* one sweep */
			atomic_store(&s->camera_slow_now, 1);
			cl_warn("cellsim: camera slowed to a quarter of its rate for this sweep (fault switch)");
		}
		(void)t_start;
	}
	/* a motion finishing */
	if (s->mo.active && s->stall_at < 0 && now >= s->mo.seg[s->mo.n_seg - 1].t1) {
		s->pose = s->mo.seg[s->mo.n_seg - 1].b;
		s->mo.active = false;
		if (s->mo.code == CL_CMD_SWEEP)
			atomic_store(&s->camera_slow_now, 0);
		s->done_seq = s->mo.seq;
		s->state = CL_STATE_DONE;
	}
	/* vacuum builds up once a part seals the cup */
	if (s->vacuum_on && s->held >= 0 && !s->vacuum_ok && now - s->vacuum_on_t >= s->cfg.vacuum_delay_s)
		s->vacuum_ok = true;
	/* watchdog: the safe state keeps the vacuum (dropping a held part is not safe) */
	if (s->watchdog_ms && now - s->heartbeat_t > s->watchdog_ms / 1000.0 && s->state != CL_STATE_FAULT) {
		go_fault(s, CL_FAULT_WATCHDOG, now);
		s->coils[CL_COIL_CONVEYOR] = s->coils[CL_COIL_LASER] = s->coils[CL_COIL_PALLET_RELEASE] = 0;
		cl_warn("cellsim: watchdog: no heartbeat for %u ms, safe state", s->watchdog_ms);
	}
	/* conveyor: release + run takes the pallet away, run without release brings the next */
	if (s->pallet_in_pos) {
		if (s->coils[CL_COIL_PALLET_RELEASE] && s->coils[CL_COIL_CONVEYOR]) {
			if (s->release_since < 0)
				s->release_since = now;
			if (now - s->release_since >= s->cfg.conveyor_leave_s) {
				s->pallet_in_pos = false;
				s->pallet_left_at = now;
				s->release_since = -1;
				for (int i = 0; i < s->n_parts; i++)
					if (s->parts[i].where == PART_ON_PALLET || s->parts[i].where == PART_DROPPED)
						s->parts[i].where = PART_GONE; /* they leave with the pallet */
				sync_scene(s);
				cl_info("cellsim: pallet %d left", s->pallet);
			}
		} else {
			s->release_since = -1;
		}
	} else if (s->coils[CL_COIL_CONVEYOR] && !s->coils[CL_COIL_PALLET_RELEASE] &&
		   now - s->pallet_left_at >= s->cfg.conveyor_transfer_s) {
		s->pallet++;
		if (new_pallet(s, NULL) < 0)
			cl_err("cellsim: pallet %d: %s", s->pallet, cl_err_msg());
		else {
			int n = 0;
			for (int i = 0; i < s->n_parts; i++)
				n += s->parts[i].pallet == s->pallet;
			cl_info("cellsim: pallet %d in position (%d parts)", s->pallet, n);
		}
	}
}

void sim_fill_inputs(struct sim *s, double now, uint16_t *ir, uint8_t *di)
{
	bool ready = s->state != CL_STATE_FAULT && !s->faults.estop;
	di[CL_DI_VACUUM_OK] = s->vacuum_ok;
	di[CL_DI_PALLET_IN_POS] = s->pallet_in_pos;
	di[CL_DI_ROBOT_READY] = ready;
	di[CL_DI_FAULT] = s->state == CL_STATE_FAULT;
	di[CL_DI_ESTOP] = s->faults.estop;
	uint16_t in = 0, out = 0;
	for (int i = 0; i < CL_DI_COUNT; i++)
		in |= (uint16_t)(di[i] ? 1u << i : 0);
	for (int i = 0; i < CL_COIL_COUNT; i++)
		out |= (uint16_t)(s->coils[i] ? 1u << i : 0);
	ir[CL_IR_MAGIC] = CL_CELLMAP_MAGIC;
	ir[CL_IR_VERSION] = CL_CELLMAP_VERSION;
	ir[CL_IR_STATE] = (uint16_t)s->state;
	ir[CL_IR_FAULT] = (uint16_t)(s->state == CL_STATE_FAULT ? s->fault : 0);
	ir[CL_IR_ACK_SEQ] = s->ack_seq;
	ir[CL_IR_RESULT] = (uint16_t)s->result;
	ir[CL_IR_DONE_SEQ] = s->done_seq;
	ir[CL_IR_INPUTS] = in;
	ir[CL_IR_OUTPUTS] = out;
	ir[CL_IR_HEARTBEAT_ECHO] = s->heartbeat;
	cl_cellmap_put_u32(ir + CL_IR_TIME_MS, (uint32_t)(uint64_t)(now * 1000.0));
	cl_tf T = sim_pose_at(s, now);
	cl_cellmap_put_pose(ir + CL_IR_POSE, &T);
}

/* ---- report ---- */

static void m16(char *buf, size_t n, const cl_tf *T)
{
	double m[16];
	cl_tf_to_m16(T, m);
	size_t len = 0;
	for (int k = 0; k < 16 && len < n; k++)
		len += (size_t)snprintf(buf + len, n - len, "%s%.6f", k ? ", " : "", m[k] == 0 ? 0.0 : m[k]);
}

struct stats {
	int picks, failed, places, drops;
	double mm_sum, mm_max, deg_sum, deg_max;
};

static struct stats tally(const struct sim *s)
{
	struct stats st = { 0 };
	for (int i = 0; i < s->n_events; i++) {
		const struct event *e = &s->events[i];
		st.picks += e->kind == EV_PICK;
		st.failed += e->kind == EV_PICK_FAILED;
		st.drops += e->kind == EV_DROP;
		if (e->kind == EV_PLACE && isfinite(e->err_mm)) {
			st.places++;
			st.mm_sum += e->err_mm;
			st.deg_sum += e->err_deg;
			st.mm_max = fmax(st.mm_max, e->err_mm);
			st.deg_max = fmax(st.deg_max, e->err_deg);
		}
	}
	return st;
}

static const char *event_kind(int k)
{
	return k == EV_PICK ? "pick" : k == EV_PICK_FAILED ? "pick_failed" : k == EV_PLACE ? "place" : "drop";
}

char *sim_report_json(struct sim *s)
{
	size_t cap = 4096 + (size_t)s->n_events * 1024, len = 0;
	char *b = malloc(cap);
	if (!b)
		return NULL;
#define OUT(...) len += (size_t)snprintf(b + len, len < cap ? cap - len : 0, __VA_ARGS__)
	struct stats st = tally(s);
	unsigned long frames = atomic_load(&s->frames);
	OUT("{\n  \"pallets\": %d,\n  \"events\": [", s->pallet);
	for (int i = 0; i < s->n_events; i++) {
		const struct event *e = &s->events[i];
		OUT("%s\n    {\"event\": \"%s\", \"t_s\": %.3f, \"part\": %d, \"pallet\": %d", i ? "," : "", event_kind(e->kind),
		    e->t_s, e->part, e->pallet);
		if (e->part >= 0)
			OUT(", \"model\": \"%s\"", s->scene->models[e->model].name);
		if (e->kind == EV_PICK || (e->kind == EV_PICK_FAILED && e->part >= 0))
			OUT(", \"grasp\": \"%s\", \"grasp_err_mm\": %.4f, \"grasp_err_deg\": %.4f", e->grasp, e->err_mm,
			    e->err_deg);
		if (e->kind == EV_PLACE) {
			char a[512], t[512];
			m16(a, sizeof a, &e->T_A_M);
			m16(t, sizeof t, &e->target_T_A_M);
			if (isfinite(e->err_mm))
				OUT(", \"err_mm\": %.4f, \"err_deg\": %.4f, \"T_A_M\": [%s], \"target_T_A_M\": [%s]", e->err_mm,
				    e->err_deg, a, t);
			else
				OUT(", \"err_mm\": null, \"err_deg\": null, \"T_A_M\": [%s]", a);
		}
		OUT("}");
	}
	OUT("%s],\n  \"summary\": {\"picked\": %d, \"pick_failed\": %d, \"placed\": %d, \"dropped\": %d, "
	    "\"place_err_mm_mean\": %.4f, \"place_err_mm_max\": %.4f, \"place_err_deg_mean\": %.4f, "
	    "\"place_err_deg_max\": %.4f, \"events_dropped\": %d},\n",
	    s->n_events ? "\n  " : "", st.picks, st.failed, st.places, st.drops, st.places ? st.mm_sum / st.places : 0,
	    st.mm_max, st.places ? st.deg_sum / st.places : 0, st.deg_max, s->events_dropped);
	OUT("  \"camera\": {\"frames\": %lu, \"frames_with_laser\": %lu, \"late\": %lu, \"render_ms_mean\": %.3f, "
	    "\"render_ms_max\": %.3f}\n}\n",
	    frames, atomic_load(&s->frames_laser), atomic_load(&s->frames_late),
	    frames ? s->render_ms_sum / (double)frames : 0, s->render_ms_max);
#undef OUT
	return b;
}

void sim_report_human(struct sim *s, FILE *f)
{
	struct stats st = tally(s);
	fprintf(f, "cellsim report: %d pallet(s); %d picked, %d failed pick(s), %d placed, %d dropped\n", s->pallet,
		st.picks, st.failed, st.places, st.drops);
	for (int i = 0; i < s->n_events; i++) {
		const struct event *e = &s->events[i];
		const char *model = e->part >= 0 ? s->scene->models[e->model].name : "-";
		if (e->kind == EV_PLACE)
			fprintf(f, "  %8.3f s  place   part %d (%s): %.3f mm, %.3f deg from target\n", e->t_s, e->part, model,
				e->err_mm, e->err_deg);
		else if (e->kind == EV_PICK)
			fprintf(f, "  %8.3f s  pick    part %d (%s) grasp %s: %.3f mm, %.3f deg\n", e->t_s, e->part, model,
				e->grasp, e->err_mm, e->err_deg);
		else if (e->kind == EV_PICK_FAILED)
			fprintf(f, "  %8.3f s  missed  nearest part %d (%s): %.3f mm, %.3f deg\n", e->t_s, e->part, model,
				e->err_mm, e->err_deg);
		else
			fprintf(f, "  %8.3f s  dropped part %d (%s)\n", e->t_s, e->part, model);
	}
	if (st.places)
		fprintf(f, "  place error: mean %.3f mm / %.3f deg, max %.3f mm / %.3f deg\n", st.mm_sum / st.places,
			st.deg_sum / st.places, st.mm_max, st.deg_max);
	unsigned long frames = atomic_load(&s->frames);
	fprintf(f, "  camera: %lu frames (%lu with the laser on), %lu rendered late, render %.2f ms mean, %.2f ms max\n",
		frames, atomic_load(&s->frames_laser), atomic_load(&s->frames_late),
		frames ? s->render_ms_sum / (double)frames : 0, s->render_ms_max);
}

/* ---- control ---- */

static int onoff(const char *arg, bool *out)
{
	if (!strcmp(arg, "on") || !strcmp(arg, "1"))
		*out = true;
	else if (!strcmp(arg, "off") || !strcmp(arg, "0"))
		*out = false;
	else
		return -1;
	return 0;
}

void sim_control(struct sim *s, const char *line, char *out, size_t n)
{
	char cmd[64] = "", arg[64] = "";
	if (sscanf(line, "%63s %63s", cmd, arg) < 1) {
		snprintf(out, n, "error empty command\n");
		return;
	}
	bool b;
	double now = sim_now(s);
	if (!strcmp(cmd, "camera_stop") && !strcmp(arg, "now")) {
		camera_stop(s);
		snprintf(out, n, "ok camera stopped\n");
		return;
	}
	if (!strcmp(cmd, "camera_start")) {
		int r = camera_start(s);
		snprintf(out, n, r < 0 ? "error %s\n" : "ok camera running\n", cl_err_msg());
		return;
	}
	if (!strcmp(cmd, "packet_loss")) {
		char *end;
		double v = strtod(arg, &end);
		if (!*arg || *end || !(v >= 0 && v <= 1)) {
			snprintf(out, n, "error packet_loss: expected a ratio in [0, 1], got '%s'\n", arg);
			return;
		}
		camera_set_packet_loss(s, v);
		snprintf(out, n, "ok packet_loss %g\n", v);
		return;
	}
	pthread_mutex_lock(&s->lock);
	sim_update(s, now);
	if (!strcmp(cmd, "stall") && onoff(arg, &b) == 0) {
		s->faults.stall = b;
		sim_update(s, now);
		snprintf(out, n, "ok stall %s\n", b ? "on" : "off");
	} else if (!strcmp(cmd, "vacuum_loss") && onoff(arg, &b) == 0) {
		s->faults.vacuum_loss = b;
		snprintf(out, n, "ok vacuum_loss %s\n", b ? "armed" : "off");
	} else if (!strcmp(cmd, "camera_stop") && (!strcmp(arg, "mid_sweep") || !strcmp(arg, "off"))) {
		s->faults.camera_stop_mid_sweep = !strcmp(arg, "mid_sweep");
		snprintf(out, n, "ok camera_stop %s\n", arg);
	} else if (!strcmp(cmd, "camera_slow") && onoff(arg, &b) == 0) {
		s->faults.camera_slow = b;
		snprintf(out, n, "ok camera_slow %s\n", b ? "armed" : "off");
	} else if (!strcmp(cmd, "nudge") && onoff(arg, &b) == 0) {
		s->faults.nudge = b;
		snprintf(out, n, "ok nudge %s\n", b ? "armed" : "off");
	} else if (!strcmp(cmd, "estop") && onoff(arg, &b) == 0) {
		s->faults.estop = b;
		sim_update(s, now);
		snprintf(out, n, "ok estop %s\n", b ? "on" : "off");
	} else if (!strcmp(cmd, "drop_modbus")) {
		double ms = *arg ? strtod(arg, NULL) : 0;
		s->faults.drop_modbus_now = 1;
		s->faults.drop_modbus_until = now + (ms > 0 ? ms / 1000.0 : 0);
		snprintf(out, n, "ok drop_modbus %g ms\n", ms > 0 ? ms : 0);
	} else if (!strcmp(cmd, "status")) {
		cl_tf T = sim_pose_at(s, now);
		snprintf(out, n, "ok state=%s fault=%s ack=%u done=%u held=%d vacuum_ok=%d pallet=%d in_pos=%d "
			 "pose=%.3f,%.3f,%.3f frames=%lu camera=%s\n",
			 cl_cellmap_state_name(s->state), cl_cellmap_fault_name(s->state == CL_STATE_FAULT ? s->fault : 0),
			 s->ack_seq, s->done_seq, s->held, s->vacuum_ok, s->pallet, s->pallet_in_pos, T.t[0], T.t[1],
			 T.t[2], atomic_load(&s->frames), atomic_load(&s->camera_running) ? "running" : "stopped");
	} else {
		snprintf(out, n, "error unknown command '%s' (stall on|off, vacuum_loss on|off, camera_stop now|mid_sweep|off, "
			 "camera_start, camera_slow on|off, packet_loss R, drop_modbus [ms], estop on|off, nudge on|off, status)\n", line);
	}
	pthread_mutex_unlock(&s->lock);
}
