/* clamplessd's shared state: the devices, the acquisition thread, the cycle's state machine, the journal.
 * Private to the daemon. Threads: the event-loop thread owns everything except `acq`, whose hot fields the
 * acquisition thread writes (atomics) and the match worker, which owns its job until it signals done. */
#ifndef CLAMPLESSD_DAEMON_H
#define CLAMPLESSD_DAEMON_H

#include "clampless/camera.h"
#include "clampless/can.h"
#include "clampless/camera_model.h"
#include "clampless/cell.h"
#include "clampless/cell_io.h"
#include "clampless/config.h"
#include "clampless/evloop.h"
#include "clampless/journal.h"
#include "clampless/laserline.h"
#include "clampless/match.h"
#include "clampless/mesh.h"
#include "clampless/planner.h"
#include "clampless/pose_source.h"
#include "clampless/posesync.h"
#include "clampless/recipe.h"
#include "clampless/ringbuf.h"
#include "clampless/triangulate.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdbool.h>
#include <stdint.h>

/* ---- acquisition (acquire.c) ---- */

#define ACQ_PENDING 8 /* frames waiting for the pose stream to pass their timestamp */

struct acq_counters {
	atomic_uint_fast64_t frames;       /* frames taken from the camera */
	atomic_uint_fast64_t scanned;      /* frames extracted while scanning */
	atomic_uint_fast64_t pushed;       /* 3D profiles into the ring */
	atomic_uint_fast64_t no_pose;      /* refused by pose synchronisation */
	atomic_uint_fast64_t pose_late;    /* pose stream never passed the frame within the wait limit */
	atomic_uint_fast64_t ring_full;    /* dropped: consumer too slow */
	atomic_uint_fast64_t camera_errors; /* -CL_EIO from the camera (lost) */
	atomic_uint_fast64_t reopen_ok;
	atomic_uint_fast64_t resumes;      /* camera started again for a scan after a pause */
	atomic_uint_fast64_t extract_ns;   /* time spent extracting + triangulating, for the breakdown */
	atomic_int_fast64_t last_frame_ns; /* host time of the last frame scanned */
};

struct acquisition {
	pthread_t thread;
	bool started;
	atomic_bool run;      /* thread keeps going */
	atomic_bool scanning; /* frames are turned into profiles (laser on, sweep running) */
	atomic_bool camera_ok;
	atomic_bool reopen_request; /* set by the loop: stop and start the camera again */
	/* Between scans the camera is stopped (stop_between_scans): it streams while scanning, and until
	 * stream_until_ns (host time), which the loop sets when a scan is coming. */
	bool stop_between_scans;
	atomic_int_fast64_t stream_until_ns;
	atomic_bool streaming; /* the camera is started (the thread's to change) */
	struct acq_counters c;
	cl_camera *cam;
	const cl_camera_model *model;
	const cl_triangulate_params *tri;
	const cl_laserline_params *line;
	const cl_cell_geometry *cell;
	cl_posesync *poses;
	cl_ringbuf *ring;
	int64_t pose_wait_ns; /* how long a frame may wait for the pose stream */
	int rt_priority;      /* SCHED_FIFO priority, 0 = normal */
	/* the thread's own preallocated work space */
	cl_profile pending[ACQ_PENDING];
	int n_pending;
	/* diagnostics: the last scanned frame and its profile, copied on request without allocating */
	atomic_bool snap_request, snap_ready;
	uint8_t *snap_pixels;
	uint32_t snap_width, snap_height;
	cl_profile snap_profile;
};

int acq_start(struct acquisition *a);
/* A scan is coming: have the camera streaming for the next 10 s (or stop it now, for_ms 0). */
void acq_stream_for(struct acquisition *a, int for_ms);
void acq_stop(struct acquisition *a);

/* ---- the cycle (cycle.c) ---- */

enum cycle_state {
	ST_START,         /* waiting for the robot to be ready after start-up */
	ST_WAIT_PALLET,   /* conveyor runs until a pallet is in position */
	ST_SCAN_GOTO,     /* robot to the sweep's start, laser off */
	ST_SCAN_SWEEP,    /* laser on, sweeping, acquiring */
	ST_SCAN_SETTLE,   /* sweep done: the last frames' poses arrive, then laser off */
	ST_MATCH,         /* the matcher works on the cloud */
	ST_NEXT_STEP,     /* plan the next recipe step */
	ST_MOVE,          /* a motion of the current pick-and-place is under way */
	ST_VACUUM_ON,     /* waiting for vacuum-ok */
	ST_VACUUM_OFF,    /* waiting for vacuum-ok to drop */
	ST_HOME,          /* all steps done: robot back clear of the pallet */
	ST_RELEASE,       /* pallet leaves */
	ST_FAULT_WAIT,    /* robot fault or e-stop: safe state, waiting for it to clear */
	ST_ALARM,         /* a failure that needs a person: safe state, waiting for a reset */
	ST_STOPPED,       /* stopping at a safe point */
	ST_COUNT
};

const char *cycle_state_name(enum cycle_state s);
struct daemon;
/* The flange over the pallet at (x, y) in P, sweep height, axis down, turned by the sweep's yaw: T_W_T. */
cl_tf cycle_sweep_pose(const struct daemon *d, const double xy[2]);
/* A sweep from flange pose a to b is about to start: the CAN pose source maps its positions onto that line. */
void cycle_sweep_line(struct daemon *d, const cl_tf *a, const cl_tf *b);

struct cycle_times {
	int64_t t_begin, t_sweep_start, t_sweep_end, t_match_start, t_match_end, t_first_target, t_end;
	double latency_ms; /* from the end of the sweep whose scan planned the first target to that target (set
			    * with t_first_target; -1 when no sweep had ended); a later rescan moves t_sweep_end, not this */
	double settle_ms, first_match_ms, plan_ms; /* its parts: sweep end to match start, the match, match end to that
						   * target (match_ms is the cycle's last scan's) */
	int64_t last_profile_ns; /* the newest profile taken into the cloud (its frame's time) */
	int64_t robot_ns; /* time robot motions took */
	double extract_ms, match_ms; /* extract_ms: the acquisition's running total when the cycle began */
	uint64_t camera_errors_at_start;
	uint64_t camera_frames_at_goto; /* the camera's frame count when the scan was asked for */
	uint64_t frames, points;
	cl_tri_counts dropped; /* why profile entries gave no point, summed over the scan */
	cl_sweep_cover cover;  /* how the scan's profiles cover its sweep */
	uint64_t no_pose_at_start; /* the acquisition's frames-without-a-pose count when the scan began */
};

#define MAX_PARTS 64

struct daemon {
	cl_config *cfg;
	const char *config_path;
	cl_evloop *loop;
	cl_cell_io *io;
	cl_journal *journal;
	cl_recipe *recipe;
	cl_match *matcher;
	cl_mesh *meshes; /* per recipe model, for footprints */
	cl_cell_geometry cell;
	cl_planner_limits limits;
	cl_camera_model camera_model;
	cl_triangulate_params tri;
	cl_laserline_params line;
	cl_match_params match_params;
	cl_posesync *poses;
	/* daemon.pose_source = "can": the sweep's poses come from the CAN position stream (docs/can.md), not the
	 * Modbus poll; pose_can is NULL otherwise */
	cl_can *can;
	cl_pose_source *pose_can;
	double can_scale_mm;
	uint64_t can_feed_errors;
	cl_clocksync *robot_clock;
	bool pose_time_robot_clock; /* daemon.pose_time: stamp poses by the robot's clock, not their arrival */
	uint32_t robot_ms_last;
	int64_t robot_ms_high;
	const char *journal_path;
	char scan_dir[512]; /* daemon.scan_dir: each scan's cloud is written there as PLY ("": not kept) */
	cl_ringbuf *ring;
	struct acquisition acq;
	int poll_timer;

	/* configuration of the cycle */
	double sweep_height, sweep_start[2], sweep_end[2], sweep_yaw, sweep_speed, move_speed, approach_speed;
	double scan_speed;         /* this cycle's sweep speed: sweep_speed, lowered after a scan too sparse */
	double max_profile_gap_mm; /* daemon.max_profile_gap_mm: a scan with a longer stretch unseen is rescanned */
	int vacuum_timeout_ms, settle_ms, motion_timeout_ms;
	int max_cycles;       /* stop after this many cycles (0: run forever) */
	double alarm_reset_s; /* leave ALARM by itself after this long (0: wait for a person) */
	bool watchdog;
	int64_t watchdog_period_ns, last_watchdog_ns;

	/* the cycle */
	enum cycle_state state, resume_state;
	int64_t state_since_ns;
	uint64_t cycle;
	char pallet[64];
	bool cycle_open;
	int rescans;
	bool sparse_redone; /* this look at the pallet was already redone for a scan too sparse */
	int scans_in_cycle; /* this cycle's scans so far (each rescan counts) */
	struct cl_cell_status st;
	bool st_valid;
	bool link_up;
	/* the motion in flight */
	bool move_active, move_unsure;
	uint16_t move_seq;
	struct cl_cell_cmd move_cmd;
	int64_t move_sent_ns;
	/* the cloud of the current scan */
	cl_cloud cloud;
	/* matching, on a worker thread: during the sweep the clusters the laser has left behind (MATCH_UPDATE, on a
	 * copy of the cloud so far), after it the whole cloud (MATCH_FINISH), reusing those */
	pthread_t match_thread;
	atomic_bool match_done;
	bool match_running;
	enum { MATCH_UPDATE, MATCH_FINISH } match_job;
	bool finish_pending; /* the sweep ended while an update ran: the finish starts when it is done */
	int match_rc;
	cl_match_result match_result;
	bool match_during_sweep;  /* daemon.match_during_sweep */
	cl_match_scan *scan;      /* for `scan_for`; NULL when not matching during the sweep */
	const cl_match *scan_for;
	cl_cloud snap;            /* the update's copy of the cloud */
	double snap_ahead[4];     /* its newest profile's laser plane, positive ahead */
	cl_plane last_plane;      /* the newest profile's, and whether there is one */
	bool have_plane;
	int64_t last_update_ns;
	int updates, early_clusters; /* this scan's updates, and the clusters they matched */
	cl_plan_part parts[MAX_PARTS];
	int n_parts;
	uint8_t taken[MAX_PARTS];
	/* recipe progress */
	uint8_t step_done[CL_JOURNAL_MAX_STEPS];
	uint8_t step_placed[CL_JOURNAL_MAX_STEPS];
	uint8_t step_missed[CL_JOURNAL_MAX_STEPS]; /* a pick of this step found no vacuum-ok (rescanned once) */
	bool looked_again; /* this cycle rescanned once for a step it could not plan */
	int step;          /* the step being worked on */
	cl_pick_plan plan;
	int move_index;    /* CL_MOVE_* of plan being executed */
	bool holding;      /* a part is on the cup */
	struct cycle_times times;
	/* totals */
	uint64_t cycles_done, parts_placed, parts_skipped, alarms, faults, link_losses;
	bool stop_requested, reload_requested;
	char alarm_why[256];
	/* ctl: the control socket's state (src/clamplessd/ctl.c) */
	bool manual;     /* an operator has the cell: the cycle pauses, I/O and motions come from requests */
	bool alarm_reset_requested;
	struct ctl *ctl;
};

int cycle_init(struct daemon *d, const cl_journal_state *js);
/* One tick of the poll timer: poll the cell, feed the pose stream, advance the state machine. */
void cycle_tick(struct daemon *d);
/* The match worker finished (called on the loop thread). */
void cycle_match_done(struct daemon *d);
/* Wait for the match worker (cancelling an update) and forget a scan matched during its sweep. */
void cycle_match_stop(struct daemon *d);
/* Reload models and recipe between cycles; keeps the old ones on failure. */
int daemon_reload(struct daemon *d);
int daemon_load_recipe(struct daemon *d, cl_recipe **recipe, cl_match **matcher, cl_mesh **meshes);
void daemon_free_models(cl_recipe *recipe, cl_match *matcher, cl_mesh *meshes);

#endif
