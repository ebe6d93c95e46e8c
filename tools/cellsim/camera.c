/* cellsim's camera: a GigE Vision device on loopback (Aravis' fake camera) whose frames are rendered laser lines.
 *
 * The fake camera's own thread calls fill() for every frame, after stamping the buffer with the time it starts
 * filling (CLOCK_REALTIME in Aravis 0.8): the frame shows the laser where the simulated robot held it at that
 * instant. Rendering takes a few ms (render.h), well inside the default 50 fps frame period. */
#include "sim.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <arpa/inet.h>
#include <arv.h>
#include <dlfcn.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define GVCP_PORT 3956 /* GigE Vision 2.0, 7.1: the device's control port */

/* Aravis binds the GVCP port with SO_REUSEADDR, so a second fake camera on the same address starts "fine" and
 * clients reach whichever answers first. Bind without it first: a taken port is then an error. */
static int gvcp_port_free(const char *address)
{
	struct sockaddr_in a = { .sin_family = AF_INET, .sin_port = htons(GVCP_PORT) };
	if (inet_pton(AF_INET, address, &a.sin_addr) != 1)
		return 1; /* an interface name: let Aravis resolve it */
	int fd = socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
	if (fd < 0)
		return 1;
	int ok = bind(fd, (struct sockaddr *)&a, sizeof a) == 0 || errno != EADDRINUSE;
	close(fd);
	return ok;
}

static struct {
	ArvGvFakeCamera *gv;
	ArvFakeCamera *fake;
	cl_renderer *renderer;
	int scene_version;
	/* the last laser-off frame: the scene is still while the laser is off, so it is rendered once a scene and
	 * copied after that (its sensor noise frozen); a frame's rendering would otherwise take a third of a core
	 * at 100 fps from the daemon it simulates a camera for */
	uint8_t *dark;
	int dark_version;
	double packet_loss;
	pthread_mutex_t lock; /* start/stop from the control and Modbus threads */
} cam = { .scene_version = -1, .dark_version = -1, .lock = PTHREAD_MUTEX_INITIALIZER };

/* Aravis 0.8.26's fake camera waits for its next frame time in a loop around g_poll, its timeout computed as
 * (next frame time - now) in unsigned arithmetic and capped at 100 ms: when the frame time passes between the
 * loop's check and that computation (likely in the last millisecond, where it polls with timeout 0 again and
 * again) the difference wraps and it sleeps 100 ms. About 1 % of frames at 100 fps came 110 ms late: an 11 mm
 * stretch of the sweep unseen every second. A real camera runs on its own clock, so cellsim, whose camera it is,
 * bounds that thread's poll by the time to its next frame (the executable's g_poll comes first in the lookup,
 * Makefile: --export-dynamic-symbol). That thread is its only caller here (cellsim runs no GLib main loop). */
gint g_poll(GPollFD *fds, guint nfds, gint timeout);
static gint (*real_g_poll)(GPollFD *, guint, gint);
static _Atomic(ArvFakeCamera *) poll_camera; /* the fake camera whose thread's polls are bounded */

gint g_poll(GPollFD *fds, guint nfds, gint timeout)
{
	if (!real_g_poll)
		real_g_poll = (gint(*)(GPollFD *, guint, gint))dlsym(RTLD_NEXT, "g_poll");
	ArvFakeCamera *fc = atomic_load(&poll_camera);
	guint32 period = 0;
	if (fc && timeout > 0 && arv_fake_camera_get_acquisition_status(fc) &&
	    arv_fake_camera_read_register(fc, ARV_FAKE_CAMERA_REGISTER_ACQUISITION_FRAME_PERIOD_US, &period) &&
	    period > 0) {
		guint64 to_next = arv_fake_camera_get_sleep_time_for_next_frame(fc, NULL); /* us, in (0, period] */
		if (period - to_next < 1000)
			timeout = 0; /* a frame time passed under a millisecond ago: that frame is due now */
		else if ((to_next + 999) / 1000 < (guint64)timeout)
			timeout = (gint)((to_next + 999) / 1000);
	}
	return real_g_poll(fds, nfds, timeout);
}

static double clock_s(clockid_t id)
{
	struct timespec ts;
	clock_gettime(id, &ts);
	return ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* The buffer's timestamp on our CLOCK_MONOTONIC: Aravis stamps real time; accept a monotonic stamp too. */
static double frame_time_mono(ArvBuffer *buffer)
{
	double mono = clock_s(CLOCK_MONOTONIC), real = clock_s(CLOCK_REALTIME);
	double ts = (double)arv_buffer_get_timestamp(buffer) * 1e-9;
	if (fabs(ts - real) < 10)
		return mono - (real - ts);
	if (fabs(ts - mono) < 10)
		return ts;
	return mono;
}

static void fill(ArvBuffer *buffer, void *data, guint32 exposure_us, guint32 gain, ArvPixelFormat fmt)
{
	(void)exposure_us;
	(void)gain;
	struct sim *s = data;
	/* Aravis 0.8.26 reports size 0 here; the buffer holds the payload of the width, height and format registers */
	uint8_t *img = (uint8_t *)arv_buffer_get_data(buffer, NULL);
	gint w = arv_buffer_get_image_width(buffer), h = arv_buffer_get_image_height(buffer);
	double t_frame = frame_time_mono(buffer) - s->t0_mono, t_start = clock_s(CLOCK_MONOTONIC);
	atomic_fetch_add(&s->frames, 1);
	const cl_camera_model *cm = cl_renderer_camera(cam.renderer);
	if (!img || w <= 0 || h <= 0)
		return;
	if (fmt != ARV_PIXEL_FORMAT_MONO_8 || w != (gint)cm->width || h != (gint)cm->height) {
		/* a region or format the simulated sensor does not render: a black frame, never garbage */
		memset(img, 0, (size_t)w * (size_t)h * ARV_PIXEL_FORMAT_BIT_PER_PIXEL(fmt) / 8);
		return;
	}
	int v = atomic_load(&s->scene_version);
	if (v != cam.scene_version) {
		/* a snapshot of the parts under the lock; the BVH (~10 ms) is built outside it, so the Modbus thread
		 * never waits for it. The models are immutable after start and shared. */
		pthread_mutex_lock(&s->lock);
		cl_scene view = *s->scene;
		view.parts = malloc(sizeof *view.parts * (size_t)(view.n_parts ? view.n_parts : 1));
		if (view.parts)
			memcpy(view.parts, s->scene->parts, sizeof *view.parts * (size_t)view.n_parts);
		view.cap_parts = view.n_parts;
		v = atomic_load(&s->scene_version);
		pthread_mutex_unlock(&s->lock);
		if (!view.parts || cl_renderer_set_scene(cam.renderer, &view) < 0)
			cl_err("cellsim: camera: cannot rebuild the scene: %s", cl_err_msg());
		else
			cam.scene_version = v;
		free(view.parts);
	}
	pthread_mutex_lock(&s->lock);
	cl_tf T_W_T = sim_pose_at(s, t_frame);
	bool laser = s->coils[CL_COIL_LASER] || s->cfg.laser_always_on;
	cl_tf T_P_L = cl_render_laser_pose(&s->geo.T_W_P, &T_W_T, &s->geo.T_T_L);
	pthread_mutex_unlock(&s->lock);
	uint64_t n = atomic_load(&s->frames);
	size_t bytes = (size_t)w * (size_t)h;
	if (!laser && cam.dark && cam.dark_version == cam.scene_version) {
		memcpy(img, cam.dark, bytes);
	} else {
		cl_renderer_render(cam.renderer, laser ? &T_P_L : NULL, n, img, (size_t)w, NULL);
		if (!laser) {
			if (!cam.dark)
				cam.dark = malloc(bytes);
			if (cam.dark) {
				memcpy(cam.dark, img, bytes);
				cam.dark_version = cam.scene_version;
			}
		}
	}
	if (laser)
		atomic_fetch_add(&s->frames_laser, 1);
	guint32 period_us = 0;
	if (!cam.fake || !arv_fake_camera_read_register(cam.fake, ARV_FAKE_CAMERA_REGISTER_ACQUISITION_FRAME_PERIOD_US,
							 &period_us) || !period_us)
		period_us = (guint32)(1e6 / s->cfg.fps);
	if (atomic_load(&s->camera_slow_now)) {
		/* a saturated link: this frame holds the camera three periods more (the next comes on the fourth) */
		struct timespec ts = { 0, (long)period_us * 3000L };
		nanosleep(&ts, NULL);
	}
	double ms = (clock_s(CLOCK_MONOTONIC) - t_start) * 1e3;
	pthread_mutex_lock(&s->lock);
	s->render_ms_sum += ms;
	if (ms > s->render_ms_max)
		s->render_ms_max = ms;
	pthread_mutex_unlock(&s->lock);
	/* late: longer than the frame period the client asked for (AcquisitionFrameRate), or ours */
	if (ms * 1e3 > period_us)
		atomic_fetch_add(&s->frames_late, 1);
}

int camera_start(struct sim *s)
{
	pthread_mutex_lock(&cam.lock);
	int r = 0;
	if (cam.gv)
		goto out;
	if (!cam.renderer && (r = cl_renderer_create(&s->cam, &s->render, &cam.renderer)) < 0)
		goto out;
	cam.scene_version = -1;
	if (!gvcp_port_free(s->cfg.address)) {
		r = cl_errorf(-EADDRINUSE, "%s:%d (GigE Vision control) is taken by another camera or cellsim",
			      s->cfg.address, GVCP_PORT);
		goto out;
	}
	cam.gv = arv_gv_fake_camera_new(s->cfg.address, s->cfg.serial);
	if (!cam.gv || !arv_gv_fake_camera_is_running(cam.gv)) {
		if (cam.gv)
			g_object_unref(cam.gv);
		cam.gv = NULL;
		r = cl_errorf(-CL_EIO, "the GigE Vision fake camera did not start on %s (port 3956 taken?)",
			      s->cfg.address);
		goto out;
	}
	ArvFakeCamera *fc = arv_gv_fake_camera_get_fake_camera(cam.gv);
	arv_fake_camera_write_register(fc, ARV_FAKE_CAMERA_REGISTER_WIDTH, s->cam.width);
	arv_fake_camera_write_register(fc, ARV_FAKE_CAMERA_REGISTER_HEIGHT, s->cam.height);
	arv_fake_camera_write_register(fc, ARV_FAKE_CAMERA_REGISTER_PIXEL_FORMAT, ARV_PIXEL_FORMAT_MONO_8);
	arv_fake_camera_write_register(fc, ARV_FAKE_CAMERA_REGISTER_ACQUISITION_FRAME_PERIOD_US,
				       (guint32)lround(1e6 / s->cfg.fps));
	cam.fake = fc;
	arv_fake_camera_set_fill_pattern(fc, fill, s);
	atomic_store(&poll_camera, fc);
	cam.packet_loss = s->cfg.packet_loss;
	g_object_set(cam.gv, "gvsp-lost-ratio", cam.packet_loss, NULL);
	atomic_store(&s->camera_running, 1);
	cl_info("cellsim: camera %s on %s, %ux%u Mono8, %.1f fps, packet loss %g", s->cfg.serial, s->cfg.address,
		s->cam.width, s->cam.height, s->cfg.fps, cam.packet_loss);
out:
	pthread_mutex_unlock(&cam.lock);
	return r;
}

void camera_stop(struct sim *s)
{
	pthread_mutex_lock(&cam.lock);
	if (cam.gv) {
		atomic_store(&poll_camera, NULL);
		g_object_unref(cam.gv); /* joins the fake camera's threads and closes its sockets */
		cam.gv = NULL;
		cam.fake = NULL;
		cl_warn("cellsim: camera stopped");
	}
	atomic_store(&s->camera_running, 0);
	pthread_mutex_unlock(&cam.lock);
}

void camera_set_packet_loss(struct sim *s, double ratio)
{
	pthread_mutex_lock(&cam.lock);
	s->cfg.packet_loss = ratio;
	cam.packet_loss = ratio;
	if (cam.gv)
		g_object_set(cam.gv, "gvsp-lost-ratio", ratio, NULL);
	pthread_mutex_unlock(&cam.lock);
}

void camera_shutdown(void)
{
	cl_renderer_destroy(cam.renderer);
	cam.renderer = NULL;
	free(cam.dark);
	cam.dark = NULL;
	cam.dark_version = -1;
}
