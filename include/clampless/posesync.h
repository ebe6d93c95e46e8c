/* Pose synchronisation: which flange pose T_W_T the robot had at a camera frame's timestamp, and the camera
 * clock mapped onto the host's CLOCK_MONOTONIC.
 *
 * Pose history. The robot reports timestamped flange poses T_W_T (Modbus polling, a CAN stream), the writer
 * side pushes them in time order into a fixed-capacity history; the acquisition thread asks for the pose at
 * each frame's time. The pose is interpolated between the two samples around t: linear in translation, slerp
 * in rotation (cl_quat_slerp, the short way round). A frame before the first kept sample or after the last one
 * is refused (-CL_ERANGE), never extrapolated; one farther than max_gap from its nearest sample is refused
 * (-CL_EREFUSED); each refusal is counted.
 * Threads: one writer (push, reset) and any number of readers (at, stats), never blocking each other. Each
 * history slot is a seqlock (a sequence word around the sample, all C11 atomics): a reader that catches a slot
 * being overwritten retries; a writer never waits. Nothing allocates after create.
 *
 * Clock alignment (cl_clocksync). A camera stamps each frame with its own clock c (ns); the host sees the frame
 * arrive at h (CLOCK_MONOTONIC, ns). Then h = c + offset + drift * (c - c0) + latency + delay, where latency is
 * the fixed minimum time from the stamp to the host having the frame (the camera's transfer time; a constant
 * from the datasheet or measured once, default 0) and delay >= 0 is random (network, interrupts, scheduling).
 * The estimator keeps the last `window` pairs, splits them into 8 equal runs, takes in each the pair with the
 * least h - c (the least delayed frame: the lower envelope), and fits offset and drift by least squares through
 * those 8 points; a second pass picks the runs' minima of the residual to that line and fits again. Until 16
 * pairs are in it uses drift 0 and the least h - c seen. The host time of the stamp is
 * then c + offset + drift * (c - c0) - latency. A camera without its own timestamps passes c = h (its arrival
 * time) and gets back h - latency. One thread (the acquisition thread) uses a cl_clocksync; it allocates only
 * in create. */
#ifndef CLAMPLESS_POSESYNC_H
#define CLAMPLESS_POSESYNC_H

#include "clampless/pose.h"

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

struct cl_config;

typedef struct cl_posesync cl_posesync;

typedef struct cl_posesync_params {
	uint32_t capacity;  /* samples kept, >= 2; default 4096 (4 s at 1 kHz, 40 s at 100 Hz) */
	int64_t max_gap_ns; /* refuse a frame farther than this from its nearest sample; default 20 ms */
} cl_posesync_params;

void cl_posesync_params_default(cl_posesync_params *p);
/* Keys posesync.capacity and posesync.max_gap_ms; absent keys keep *p's values. */
int cl_posesync_params_from_config(const struct cl_config *cfg, cl_posesync_params *p);

int cl_posesync_create(const cl_posesync_params *p, cl_posesync **out);
void cl_posesync_destroy(cl_posesync *ps);

/* Writer. Append the flange pose at host time t_ns. -CL_EINVAL (counted) when t_ns is not later than the
 * last sample's, or the pose is not a finite rigid transform. The oldest sample falls out when full. */
int cl_posesync_push(cl_posesync *ps, int64_t t_ns, const cl_tf *T_W_T);
/* Writer. Forget every sample (e.g. after the robot link was lost: the old history must not bridge the gap). */
void cl_posesync_reset(cl_posesync *ps);

/* Reader. The flange pose at t_ns into *T_W_T. 0; -CL_ERANGE outside the kept span (or no samples);
 * -CL_EREFUSED farther than max_gap_ns from the nearest sample; -EAGAIN if the writer overwrote the samples
 * needed during eight tries (a history far too short for the frame rate). Each refusal is counted. */
int cl_posesync_at(cl_posesync *ps, int64_t t_ns, cl_tf *T_W_T);

typedef struct cl_posesync_stats {
	uint64_t samples;         /* pushed and kept */
	uint64_t samples_refused; /* out of order or not finite */
	uint64_t frames_ok;
	uint64_t frames_before; /* before the first kept sample, or no samples */
	uint64_t frames_after;  /* after the last sample */
	uint64_t frames_gap;    /* too far from a sample */
	int64_t t_first_ns, t_last_ns; /* the span now kept; both 0 when empty */
} cl_posesync_stats;

void cl_posesync_get_stats(cl_posesync *ps, cl_posesync_stats *out);

/* Camera clock -> host clock, as described above. */
typedef struct cl_clocksync cl_clocksync;

/* window: pairs kept (16 .. 65536; 0 means 512). latency_ns: the fixed minimum stamp-to-host latency. */
int cl_clocksync_create(uint32_t window, int64_t latency_ns, cl_clocksync **out);
void cl_clocksync_destroy(cl_clocksync *cs);
/* Add a frame's (camera stamp, host arrival) pair. -CL_EINVAL when the camera stamp goes backwards (the
 * camera was reset: the history is cleared and this pair starts a new one). */
int cl_clocksync_add(cl_clocksync *cs, int64_t cam_ns, int64_t host_ns);
/* The host time of a camera stamp. -CL_ESTATE before the first pair. */
int cl_clocksync_to_host(const cl_clocksync *cs, int64_t cam_ns, int64_t *host_ns);
/* The current estimate: drift in parts per million, offset in ns at camera time c0 (the window's first pair). */
double cl_clocksync_drift_ppm(const cl_clocksync *cs);
uint32_t cl_clocksync_count(const cl_clocksync *cs);

#ifdef __cplusplus
}
#endif
#endif
