/* The acquisition thread: camera frame -> laser line -> pose at the frame's time -> 3D profile -> ring.
 *
 * It blocks on the camera only. Nothing here allocates, locks or logs: the event loop reads the counters. A
 * frame newer than the last robot pose sample waits (in a small preallocated queue) until the pose stream has
 * passed it, so its pose is interpolated, never extrapolated; one that waits longer than pose_wait_ns is
 * dropped and counted. Between scans the camera is stopped (daemon.camera_between_scans): starting it again
 * allocates its buffers, before a scan's sweep begins, never during one. */
#include "daemon.h"

#include "clampless/error.h"

#include <errno.h>
#include <sched.h>
#include <string.h>
#include <time.h>

static int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* Triangulate the queued profiles whose pose is known; keep the ones the pose stream has not reached yet. */
static void resolve_pending(struct acquisition *a, bool flush)
{
	cl_posesync_stats ps;
	cl_posesync_get_stats(a->poses, &ps);
	int64_t now = now_ns();
	int keep = 0;
	for (int i = 0; i < a->n_pending; i++) {
		cl_profile *p = &a->pending[i];
		if (!flush && ps.t_last_ns < p->t_ns && now - p->t_ns < a->pose_wait_ns) {
			if (keep != i) {
				cl_profile tmp = a->pending[keep];
				a->pending[keep] = *p;
				*p = tmp;
			}
			keep++;
			continue;
		}
		cl_tf T_W_T;
		int rc = ps.t_last_ns >= p->t_ns ? cl_posesync_at(a->poses, p->t_ns, &T_W_T) : -CL_ERANGE;
		if (rc < 0) {
			atomic_fetch_add(ps.t_last_ns < p->t_ns ? &a->c.pose_late : &a->c.no_pose, 1);
			continue;
		}
		int64_t t0 = now_ns();
		cl_tf T_P_W = cl_tf_inv(&a->cell->T_W_P);
		cl_tf T_P_T = cl_tf_mul(&T_P_W, &T_W_T);
		cl_tf T_P_L = cl_tf_mul(&T_P_T, &a->cell->T_T_L);
		cl_plane laser = cl_plane_from_tf(&T_P_L);
		cl_profile3d *slot = cl_ringbuf_claim(a->ring);
		if (!slot) {
			atomic_fetch_add(&a->c.ring_full, 1);
			continue;
		}
		slot->capacity = (uint32_t)((cl_ringbuf_slot_size(a->ring) - sizeof(cl_profile3d)) / sizeof(cl_point3));
		if (cl_triangulate_profile(a->model, a->tri, &laser, p, slot) >= 0) {
			cl_ringbuf_publish(a->ring);
			atomic_fetch_add(&a->c.pushed, 1);
		}
		atomic_fetch_add(&a->c.extract_ns, (uint_fast64_t)(now_ns() - t0));
	}
	a->n_pending = keep;
}

static void snapshot(struct acquisition *a, const cl_frame *f, const cl_profile *p)
{
	if (!atomic_load(&a->snap_request) || f->width > a->snap_width || f->height > a->snap_height)
		return;
	for (uint32_t r = 0; r < f->height; r++)
		memcpy(a->snap_pixels + (size_t)r * f->width, f->data + (size_t)r * f->stride, f->width);
	a->snap_width = f->width;
	a->snap_height = f->height;
	uint32_t n = p->n < a->snap_profile.capacity ? p->n : a->snap_profile.capacity;
	memcpy(a->snap_profile.pts, p->pts, n * sizeof *p->pts);
	a->snap_profile.n = n;
	a->snap_profile.along_rows = p->along_rows;
	a->snap_profile.frame_id = p->frame_id;
	a->snap_profile.t_ns = p->t_ns;
	atomic_store(&a->snap_request, false);
	atomic_store(&a->snap_ready, true);
}

static void *acq_main(void *arg)
{
	struct acquisition *a = arg;
	if (a->rt_priority > 0) {
		struct sched_param sp = { .sched_priority = a->rt_priority };
		pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp); /* refused without CAP_SYS_NICE: checked at start */
	}
	int backoff_ms = 50;
	while (atomic_load(&a->run)) {
		if (atomic_exchange(&a->reopen_request, false))
			atomic_store(&a->camera_ok, false); /* the loop saw the frames stop: reopen as after an error */
		if (a->stop_between_scans && atomic_load(&a->camera_ok) && !atomic_load(&a->scanning) &&
		    now_ns() >= atomic_load(&a->stream_until_ns)) {
			/* No scan running or coming: pause. A lost camera is still reopened (then paused), so the
			 * status tells whether it is there; one lost while paused shows when it is started again. */
			if (a->streaming) {
				cl_camera_stop(a->cam);
				a->streaming = false;
			}
			struct timespec ts = { 0, 5000000 };
			nanosleep(&ts, NULL);
			resolve_pending(a, false);
			continue;
		}
		if (!atomic_load(&a->camera_ok) || !a->streaming) {
			/* Paused, or lost: stop and start again (re)opens it (camera.h); wait between failed tries. */
			bool resume = atomic_load(&a->camera_ok);
			cl_camera_stop(a->cam);
			a->streaming = cl_camera_start(a->cam) == 0;
			if (a->streaming) {
				atomic_store(&a->camera_ok, true);
				atomic_fetch_add(resume ? &a->c.resumes : &a->c.reopen_ok, 1);
				backoff_ms = 50;
			} else {
				atomic_store(&a->camera_ok, false);
				struct timespec ts = { backoff_ms / 1000, (backoff_ms % 1000) * 1000000L };
				nanosleep(&ts, NULL);
				backoff_ms = backoff_ms < 1000 ? backoff_ms * 2 : 1000;
			}
			continue;
		}
		cl_frame f;
		int rc = cl_camera_next(a->cam, &f, 10);
		if (rc == -CL_ETIMEOUT) {
			resolve_pending(a, false);
			continue;
		}
		if (rc < 0) {
			atomic_fetch_add(&a->c.camera_errors, 1);
			atomic_store(&a->camera_ok, false);
			a->streaming = false;
			continue;
		}
		atomic_fetch_add(&a->c.frames, 1);
		if (atomic_load(&a->scanning)) {
			if (a->n_pending == ACQ_PENDING) /* the oldest has waited longest: give it up */
				resolve_pending(a, true);
			cl_profile *p = &a->pending[a->n_pending];
			int64_t t0 = now_ns();
			if (cl_laserline_extract(a->line, f.data, f.width, f.height, f.stride, p) >= 0) {
				p->frame_id = f.frame_id;
				p->t_ns = f.t_ns;
				a->n_pending++;
				atomic_fetch_add(&a->c.scanned, 1);
				atomic_store(&a->c.last_frame_ns, f.t_ns);
				snapshot(a, &f, p);
			}
			atomic_fetch_add(&a->c.extract_ns, (uint_fast64_t)(now_ns() - t0));
		}
		cl_camera_release(a->cam, &f);
		resolve_pending(a, false);
	}
	return NULL;
}

int acq_start(struct acquisition *a)
{
	uint32_t cap = a->model->width > a->model->height ? a->model->width : a->model->height;
	for (int i = 0; i < ACQ_PENDING; i++)
		if (cl_profile_init(&a->pending[i], cap) < 0)
			return cl_errorf(-ENOMEM, "acquisition: out of memory");
	if (cl_profile_init(&a->snap_profile, cap) < 0)
		return cl_errorf(-ENOMEM, "acquisition: out of memory");
	a->snap_width = a->model->width;
	a->snap_height = a->model->height;
	a->snap_pixels = calloc((size_t)a->snap_width * a->snap_height, 1);
	if (!a->snap_pixels)
		return cl_errorf(-ENOMEM, "acquisition: out of memory");
	int rc = cl_camera_start(a->cam); /* the camera is there at start, or the status says it is not */
	atomic_store(&a->camera_ok, rc == 0);
	a->streaming = rc == 0;
	if (rc < 0)
		atomic_fetch_add(&a->c.camera_errors, 1);
	atomic_store(&a->run, true);
	rc = pthread_create(&a->thread, NULL, acq_main, a);
	if (rc != 0)
		return cl_errorf(-rc, "acquisition: cannot start thread: %s", strerror(rc));
	a->started = true;
	return 0;
}

void acq_stream_for(struct acquisition *a, int for_ms)
{
	atomic_store(&a->stream_until_ns, for_ms > 0 ? now_ns() + (int64_t)for_ms * 1000000 : 0);
}

void acq_stop(struct acquisition *a)
{
	if (a->started) {
		atomic_store(&a->run, false);
		pthread_join(a->thread, NULL);
		a->started = false;
		cl_camera_stop(a->cam);
	}
	for (int i = 0; i < ACQ_PENDING; i++)
		cl_profile_finish(&a->pending[i]);
	cl_profile_finish(&a->snap_profile);
	free(a->snap_pixels);
	a->snap_pixels = NULL;
}
