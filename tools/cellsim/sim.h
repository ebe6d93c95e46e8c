/* cellsim's private interface: the simulated cell's state, shared by the Modbus server, the camera and the
 * control socket. One mutex (sim.lock) guards everything below it; the camera thread renders outside it. */
#ifndef CELLSIM_SIM_H
#define CELLSIM_SIM_H

#include "clampless/camera_model.h"
#include "clampless/cell.h"
#include "clampless/cellmap.h"
#include "clampless/config.h"
#include "clampless/recipe.h"
#include "clampless/render.h"
#include "clampless/scene.h"

#include <pthread.h>
#include <stdio.h>
#include <stdatomic.h>
#include <stdbool.h>
#include <stdint.h>

#define SIM_MAX_GRASPS 64
#define SIM_MAX_EVENTS 1024

/* Where a part is. */
enum part_where { PART_ON_PALLET, PART_HELD, PART_PLACED, PART_DROPPED, PART_GONE };

struct sim_part {
	int model;
	cl_tf T_P_M;      /* on the pallet, or where it was placed / dropped (in P) */
	cl_tf T_G_M;      /* while held: the part in the cup's frame, fixed at the pick */
	enum part_where where;
	int pallet;       /* which pallet it came on (1, 2, ...) */
};

/* A motion the robot executes: up to two straight segments (a sweep's approach, then the pass). */
struct motion {
	bool active;
	uint16_t seq;
	int code;
	int n_seg;
	struct {
		double t0, t1; /* sim seconds */
		cl_tf a, b;    /* T_W_T at t0 and t1 */
	} seg[2];
};

/* One line of the report. */
struct event {
	enum { EV_PICK, EV_PICK_FAILED, EV_PLACE, EV_DROP } kind;
	double t_s;
	int part, model, pallet;
	char grasp[CL_RECIPE_NAME_MAX];
	double err_mm, err_deg;   /* pick: cup vs the nearest grasp; place: placed vs target (modulo symmetry) */
	cl_tf T_A_M, target_T_A_M; /* place */
};

struct faults {
	bool stall;             /* the robot freezes mid-motion and stays MOVING */
	bool vacuum_loss;       /* the next transfer drops its part half-way (FAULT VACUUM_LOST) */
	bool camera_stop_mid_sweep; /* the camera stops half-way through the next sweep */
	bool estop;             /* emergency stop pressed */
	bool nudge;             /* the next pick slips: the part under the cup slides 5 mm, turns 4 deg, is not picked */
	bool camera_slow;       /* during the next sweep the camera keeps a quarter of its frame rate */
	double drop_modbus_until; /* sim seconds: connections are closed and refused until then */
	int drop_modbus_now;    /* pending: close every connection at once */
};

struct sim_config {
	char serial[64], address[64];
	double fps;
	double packet_loss;       /* GVSP lost-packet ratio 0..1 */
	double pick_tol_mm, pick_tol_deg;
	double vacuum_delay_s;
	double speed_max_mm_s, rot_speed_deg_s, approach_speed_mm_s, reach_mm;
	cl_tf home_T_W_T;
	double conveyor_leave_s, conveyor_transfer_s;
	int parts;
	uint64_t seed;
	double clearance_mm;
	int rest_upright; /* sim.rest = "upright": parts lie as drawn (M's z up) */
	bool laser_always_on;
	int port;
	char control_path[256];
};

struct sim {
	pthread_mutex_t lock;
	struct sim_config cfg;
	cl_cell_geometry geo;
	cl_camera_model cam;
	cl_render_params render;
	cl_recipe *recipe;      /* may be NULL */
	cl_scene *scene;        /* models, and the parts of the current pallet (for placement and truth) */
	double t0_mono;         /* CLOCK_MONOTONIC seconds at start: sim time 0 */

	/* parts of every pallet so far */
	struct sim_part *parts;
	int n_parts, cap_parts;
	int pallet;             /* current pallet number, 1.. */
	bool pallet_in_pos;
	double pallet_left_at;  /* sim time the pallet left, or -1 */
	double release_since;   /* sim time release + conveyor went on, or -1 */
	atomic_int scene_version; /* bumped whenever a part moves: the camera rebuilds its BVH */

	/* robot */
	int state, fault;
	uint16_t ack_seq, done_seq;
	int result;
	cl_tf pose;             /* T_W_T when not moving */
	struct motion mo;
	double stall_at;        /* sim time of a stall, or -1 */
	uint16_t heartbeat;     /* the last CL_HR_HEARTBEAT value seen */
	uint16_t watchdog_ms;   /* CL_HR_WATCHDOG_MS */
	double heartbeat_t;     /* sim time the heartbeat last changed */
	/* gripper */
	bool vacuum_on, vacuum_ok;
	double vacuum_on_t;
	int held;               /* part index, or -1 */
	double transfer_start;  /* sim time the current held move started */
	/* coils as last seen */
	uint8_t coils[CL_COIL_COUNT];
	struct faults faults;

	/* symmetry rotations and grasps per model (scene model index) */
	struct model_extra {
		int n_sym;             /* rotations, identity first */
		double sym[65][9];
		int n_grasps;
		char grasp_name[SIM_MAX_GRASPS][CL_RECIPE_NAME_MAX];
		cl_tf T_M_G[SIM_MAX_GRASPS];
	} *extra;

	struct event *events;
	int n_events, events_dropped;

	/* the CAN position stream (--can-fd: a datagram socket, one struct can_frame a message; docs/can.md):
	 * the flange's position along the last SWEEP's line at 1 kHz while that sweep is the robot's motion */
	int can_fd;
	uint16_t can_counter;
	double can_last_t;
	uint64_t can_sent, can_send_errors;

	/* camera */
	atomic_int camera_running;
	atomic_int camera_stop_request;  /* set under lock, acted on outside it */
	atomic_int camera_slow_now;      /* the camera_slow fault's sweep is on: each frame takes four periods */
	atomic_ulong frames, frames_late, frames_laser;
	double render_ms_sum, render_ms_max;

	/* files */
	char truth_path[1024];
	atomic_int quit;
};

/* sim.c */
double sim_now(const struct sim *s);
/* Load the cell from the configuration and build the first pallet (scene_file or a random one from seed). */
int sim_init(struct sim *s, const cl_config *cfg, const char *scene_file);
void sim_finish(struct sim *s);
/* Advance time-driven state (motions finishing, vacuum, watchdog, conveyor, faults). Call with lock held. */
void sim_update(struct sim *s, double now);
/* Send the position frame due at now (on --can-fd; nothing when none is due). Called under the lock. */
void sim_can_send(struct sim *s, double now);
/* The flange pose at sim time t (lock held). */
cl_tf sim_pose_at(const struct sim *s, double t);
/* A coil changed (lock held). */
void sim_coil(struct sim *s, int coil, bool on, double now);
/* Fill the input registers and discrete inputs (lock held). */
void sim_fill_inputs(struct sim *s, double now, uint16_t *ir, uint8_t *di);
/* The holding registers were written (lock held): heartbeat, watchdog, and a new command when CMD_SEQ moved. */
void sim_hr_written(struct sim *s, const uint16_t *hr, double now);
int sim_write_truth(struct sim *s);
/* The report as JSON (malloc'd) and the human summary on f. */
char *sim_report_json(struct sim *s);
void sim_report_human(struct sim *s, FILE *f);
/* A control command line ("stall on"); the reply goes into out. Lock NOT held. */
void sim_control(struct sim *s, const char *line, char *out, size_t out_size);
void camera_shutdown(void);

/* modbus.c: the server thread. */
int modbus_server_start(struct sim *s, int port, int *bound_port);
void modbus_server_stop(void);

/* camera.c */
int camera_start(struct sim *s);
void camera_stop(struct sim *s);
void camera_set_packet_loss(struct sim *s, double ratio);

#endif
