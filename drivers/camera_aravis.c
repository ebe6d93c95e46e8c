/* Aravis camera backend: GigE Vision and USB3 Vision cameras through libaravis-0.8.
 *
 * The settings are read once at open() and kept, so that start() can reopen a camera that was lost (the
 * device's "control-lost" signal: heartbeat or GVCP failure) without the configuration file.
 *
 * Acquisition path: next() pops from Aravis' output queue (a GAsyncQueue shared with Aravis' own stream
 * thread only; Aravis gives no other way to receive), checks the buffer, converts when the pixel format is not
 * Mono8 into a buffer allocated at start(), and maps the timestamp. Nothing of ours allocates, locks or logs.
 * The stream thread is Aravis'; with `realtime = true` it asks for SCHED_FIFO in its INIT callback. */
#ifdef HAVE_ARAVIS

#include "camera_private.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <arpa/inet.h>
#include <arv.h>
#include <errno.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <time.h>

#define MAX_BUFFERS 64

static const char *const trigger_names[] = { "freerun", "software", "line", NULL };
/* Where the camera's timestamps live: its own free-running clock (mapped by cl_camclock), the host's
 * CLOCK_REALTIME or CLOCK_TAI (a camera synchronised to the host by PTP, or Aravis' fake camera, which stamps
 * with the host's real time), or none usable (the host time the frame's first packet arrived). */
enum { TS_CAMERA, TS_REALTIME, TS_TAI, TS_ARRIVAL };
static const char *const timestamp_names[] = { "camera", "realtime", "tai", "arrival", NULL };

struct settings {
	char id[128];
	char trigger_source[32];
	int width, height, offset_x, offset_y;
	enum cl_pixfmt format;
	double fps, exposure_us, gain_db; /* < 0: leave the camera's own */
	int trigger;
	int timestamp;
	int n_buffers;
	int packet_size; /* 0: negotiate */
	int packet_delay_ns;
	int packet_resend;
	int packet_timeout_us, frame_retention_us;
	int socket_buffer_size; /* 0: auto (the payload) */
	int packet_socket;
	int realtime, realtime_priority;
	double max_drift_ppm;
};

struct slot {
	ArvBuffer *ab;
	uint8_t *conv; /* 8-bit image when the device's format is not Mono8 */
	struct cam_aravis *owner;
};

struct cam_aravis {
	struct cl_camera base;
	struct settings s;
	ArvCamera *cam;
	ArvStream *stream;
	gulong lost_handler;
	atomic_int lost;
	atomic_int rt_state; /* 0 not yet, 1 realtime, -1 refused */
	struct slot slots[MAX_BUFFERS];
	int n_slots;
	size_t payload;
	cl_camclock clock;
	cl_frame_counter counter;
	unsigned id_bits; /* 16 (GigE Vision 1.x block ids) or 64 (extended ids, USB3 Vision) */
	guint64 resent_base; /* resent packets of earlier streams */
	_Atomic uint64_t complete, incomplete, lost_frames, resent, timeouts, reopened, restarts;
};

static int gerr(GError **e, int code, const struct cam_aravis *a, const char *what)
{
	int rc = cl_errorf(code, "camera aravis \"%s\": %s: %s", a->s.id, what, *e ? (*e)->message : "failed");
	g_clear_error(e);
	return rc;
}

static int read_settings(const cl_config *cfg, const char *sec, struct settings *s)
{
	static const char *const known[] = { "backend", "id", "width", "height", "offset_x", "offset_y",
					     "pixel_format", "fps", "exposure_us", "gain_db", "trigger",
					     "trigger_source", "buffers", "packet_size", "packet_delay_ns",
					     "packet_resend", "packet_timeout_us", "frame_retention_us",
					     "socket_buffer_size", "packet_socket", "realtime", "realtime_priority",
					     "timestamp", "timestamp_max_drift_ppm", NULL };
	int rc = cl_config_check_keys(cfg, sec, known);
	if (rc < 0)
		return rc;
	char k[160];
#define KEY(name) (snprintf(k, sizeof k, "%s%s%s", sec, *sec ? "." : "", name), k)
	const char *str = NULL;
	long long v;
	bool b;
	if ((rc = cl_config_require(cfg, KEY("id"))) < 0 || (rc = cl_config_string(cfg, k, NULL, &str)) < 0)
		return rc;
	if (!*str || strlen(str) >= sizeof s->id)
		return cl_errorf(-CL_ERANGE, "%s: %s: expected a device id, address or serial of 1..%zu characters",
				 cl_config_name(cfg), k, sizeof s->id - 1);
	snprintf(s->id, sizeof s->id, "%s", str);
#define INT(name, def, lo, hi, dst)                                                                            \
	do {                                                                                                   \
		if ((rc = cl_config_int(cfg, KEY(name), def, lo, hi, &v)) < 0)                                 \
			return rc;                                                                             \
		dst = (int)v;                                                                                  \
	} while (0)
	INT("width", 1600, 1, 65535, s->width);
	INT("height", 1200, 1, 65535, s->height);
	INT("offset_x", 0, 0, 65535, s->offset_x);
	INT("offset_y", 0, 0, 65535, s->offset_y);
	INT("buffers", 8, 2, MAX_BUFFERS, s->n_buffers);
	INT("packet_size", 0, 0, 65000, s->packet_size);
	INT("packet_delay_ns", 0, 0, 100000000, s->packet_delay_ns);
	INT("packet_timeout_us", 20000, 100, 10000000, s->packet_timeout_us);
	INT("frame_retention_us", 100000, 1000, 10000000, s->frame_retention_us);
	INT("socket_buffer_size", 0, 0, 1 << 30, s->socket_buffer_size);
	INT("realtime_priority", 10, 1, 99, s->realtime_priority);
	if (s->packet_size && s->packet_size < 576)
		return cl_errorf(-CL_ERANGE, "%s: %s.packet_size: %d is below 576 (0 negotiates)", cl_config_name(cfg),
				 sec, s->packet_size);
	if ((rc = cl_config_string(cfg, KEY("pixel_format"), "Mono8", &str)) < 0)
		return rc;
	int f = cl_pixfmt_parse(str);
	if (f < 0 || f == CL_PIX_YUYV)
		return cl_errorf(-CL_ERANGE,
				 "%s: %s: \"%s\" is not one of Mono8, Mono10, Mono12, Mono16, Mono10Packed, Mono12Packed",
				 cl_config_name(cfg), k, str);
	s->format = (enum cl_pixfmt)f;
	if ((rc = cl_config_double(cfg, KEY("fps"), -1, 0.01, 10000, &s->fps)) < 0)
		return rc;
	if ((rc = cl_config_double(cfg, KEY("exposure_us"), -1, 1, 1e8, &s->exposure_us)) < 0)
		return rc;
	if ((rc = cl_config_double(cfg, KEY("gain_db"), -1, 0, 100, &s->gain_db)) < 0)
		return rc;
	if ((rc = cl_config_double(cfg, KEY("timestamp_max_drift_ppm"), 100, 0.1, 10000, &s->max_drift_ppm)) < 0)
		return rc;
	if ((rc = cl_config_enum(cfg, KEY("trigger"), trigger_names, CL_TRIGGER_FREERUN, &s->trigger)) < 0)
		return rc;
	if ((rc = cl_config_enum(cfg, KEY("timestamp"), timestamp_names, TS_CAMERA, &s->timestamp)) < 0)
		return rc;
	if ((rc = cl_config_string(cfg, KEY("trigger_source"), "Line0", &str)) < 0)
		return rc;
	snprintf(s->trigger_source, sizeof s->trigger_source, "%s", str);
	if ((rc = cl_config_bool(cfg, KEY("packet_resend"), true, &b)) < 0)
		return rc;
	s->packet_resend = b;
	if ((rc = cl_config_bool(cfg, KEY("packet_socket"), true, &b)) < 0)
		return rc;
	s->packet_socket = b;
	if ((rc = cl_config_bool(cfg, KEY("realtime"), false, &b)) < 0)
		return rc;
	s->realtime = b;
#undef INT
#undef KEY
	return 0;
}

static ArvPixelFormat arv_format(enum cl_pixfmt f)
{
	switch (f) {
	case CL_PIX_MONO10:
		return ARV_PIXEL_FORMAT_MONO_10;
	case CL_PIX_MONO12:
		return ARV_PIXEL_FORMAT_MONO_12;
	case CL_PIX_MONO16:
		return ARV_PIXEL_FORMAT_MONO_16;
	case CL_PIX_MONO10P:
		return ARV_PIXEL_FORMAT_MONO_10_PACKED;
	case CL_PIX_MONO12P:
		return ARV_PIXEL_FORMAT_MONO_12_PACKED;
	default:
		return ARV_PIXEL_FORMAT_MONO_8;
	}
}

static void on_control_lost(ArvDevice *dev, gpointer data)
{
	(void)dev;
	struct cam_aravis *a = data;
	atomic_store(&a->lost, 1);
}

/* Find the device. An IPv4 address or Aravis' own "<vendor>-<model>-<serial>" id opens directly; anything
 * else is matched, after one discovery, against each device's serial number, model, MAC and address. */
static ArvCamera *find_camera(const char *id, GError **err)
{
	struct in_addr ip;
	if (inet_pton(AF_INET, id, &ip) == 1)
		return arv_camera_new(id, err);
	arv_update_device_list();
	for (unsigned i = 0; i < arv_get_n_devices(); i++) {
		const char *dev = arv_get_device_id(i), *serial = arv_get_device_serial_nbr(i);
		const char *addr = arv_get_device_address(i), *model = arv_get_device_model(i);
		const char *phys = arv_get_device_physical_id(i);
		if ((dev && strcmp(dev, id) == 0) || (serial && strcmp(serial, id) == 0) ||
		    (addr && strcmp(addr, id) == 0) || (model && strcmp(model, id) == 0) ||
		    (phys && strcasecmp(phys, id) == 0))
			return arv_camera_new(dev, err);
	}
	g_set_error(err, ARV_DEVICE_ERROR, ARV_DEVICE_ERROR_NOT_FOUND, "no device with this id, serial, model, MAC "
		    "or address among the %u discovered", arv_get_n_devices());
	return NULL;
}

static int set_trigger(struct cam_aravis *a, int mode)
{
	GError *e = NULL;
	if (mode == CL_TRIGGER_FREERUN)
		arv_camera_clear_triggers(a->cam, &e);
	else
		arv_camera_set_trigger(a->cam, mode == CL_TRIGGER_SOFTWARE ? "Software" : a->s.trigger_source, &e);
	if (e)
		return gerr(&e, -CL_EUNSUPPORTED, a, "trigger");
	a->s.trigger = mode;
	return 0;
}

static int set_float(struct cam_aravis *a, int which, double v)
{
	GError *e = NULL;
	double lo = 0, hi = 0;
	const char *what = which == CL_CAMERA_EXPOSURE_US ? "exposure_us" : which == CL_CAMERA_GAIN_DB ? "gain_db" : "fps";
	gboolean avail = which == CL_CAMERA_EXPOSURE_US ? arv_camera_is_exposure_time_available(a->cam, &e)
		       : which == CL_CAMERA_GAIN_DB	? arv_camera_is_gain_available(a->cam, &e)
						     : arv_camera_is_frame_rate_available(a->cam, &e);
	if (e)
		return gerr(&e, -CL_EIO, a, what);
	if (!avail)
		return cl_errorf(-CL_EUNSUPPORTED, "camera aravis \"%s\": the device has no %s control", a->s.id, what);
	if (which == CL_CAMERA_EXPOSURE_US)
		arv_camera_get_exposure_time_bounds(a->cam, &lo, &hi, &e);
	else if (which == CL_CAMERA_GAIN_DB)
		arv_camera_get_gain_bounds(a->cam, &lo, &hi, &e);
	else
		arv_camera_get_frame_rate_bounds(a->cam, &lo, &hi, &e);
	if (e)
		return gerr(&e, -CL_EIO, a, what);
	if (v < lo || v > hi)
		return cl_errorf(-CL_ERANGE, "camera aravis \"%s\": %s %g outside the device's [%g, %g]", a->s.id, what,
				 v, lo, hi);
	if (which == CL_CAMERA_EXPOSURE_US)
		arv_camera_set_exposure_time(a->cam, v, &e);
	else if (which == CL_CAMERA_GAIN_DB)
		arv_camera_set_gain(a->cam, v, &e);
	else
		arv_camera_set_frame_rate(a->cam, v, &e);
	if (e)
		return gerr(&e, -CL_EIO, a, what);
	if (which == CL_CAMERA_EXPOSURE_US)
		a->s.exposure_us = v;
	else if (which == CL_CAMERA_GAIN_DB)
		a->s.gain_db = v;
	else
		a->s.fps = v;
	return 0;
}

static void disconnect(struct cam_aravis *a)
{
	if (!a->cam)
		return;
	if (a->lost_handler)
		g_signal_handler_disconnect(arv_camera_get_device(a->cam), a->lost_handler);
	a->lost_handler = 0;
	g_clear_object(&a->cam);
}

/* Open the device and apply every setting. */
static int connect_camera(struct cam_aravis *a)
{
	GError *e = NULL;
	const struct settings *s = &a->s;
	a->cam = find_camera(s->id, &e);
	if (!a->cam) {
		int rc = cl_errorf(-CL_ENOTFOUND, "camera aravis \"%s\": not found: %s", s->id, e ? e->message : "");
		g_clear_error(&e);
		return rc;
	}
	atomic_store(&a->lost, 0);
	a->lost_handler = g_signal_connect(arv_camera_get_device(a->cam), "control-lost", G_CALLBACK(on_control_lost), a);
	int rc;
	arv_camera_set_pixel_format(a->cam, arv_format(s->format), &e);
	if (e) {
		rc = gerr(&e, -CL_EUNSUPPORTED, a, cl_pixfmt_name(s->format));
		goto err;
	}
	/* Offsets to 0 first so that a larger region fits while it is being set. */
	arv_camera_set_region(a->cam, 0, 0, s->width, s->height, &e);
	if (!e && (s->offset_x || s->offset_y))
		arv_camera_set_region(a->cam, s->offset_x, s->offset_y, s->width, s->height, &e);
	if (e) {
		rc = gerr(&e, -CL_ERANGE, a, "region");
		goto err;
	}
	int x, y, w, h;
	arv_camera_get_region(a->cam, &x, &y, &w, &h, &e);
	if (e || w != s->width || h != s->height || x != s->offset_x || y != s->offset_y) {
		rc = cl_errorf(-CL_ERANGE, "camera aravis \"%s\": region %dx%d+%d+%d not taken (device has %dx%d+%d+%d)",
			       s->id, s->width, s->height, s->offset_x, s->offset_y, w, h, x, y);
		g_clear_error(&e);
		goto err;
	}
	if ((rc = set_trigger(a, s->trigger)) < 0)
		goto err;
	if (s->fps > 0 && (rc = set_float(a, CL_CAMERA_FPS, s->fps)) < 0)
		goto err;
	if (s->exposure_us > 0 && (rc = set_float(a, CL_CAMERA_EXPOSURE_US, s->exposure_us)) < 0)
		goto err;
	if (s->gain_db >= 0 && (rc = set_float(a, CL_CAMERA_GAIN_DB, s->gain_db)) < 0)
		goto err;
	if (arv_camera_is_gv_device(a->cam)) {
		if (!s->packet_socket)
			arv_camera_gv_set_stream_options(a->cam, ARV_GV_STREAM_OPTION_PACKET_SOCKET_DISABLED);
		if (s->packet_size)
			arv_camera_gv_set_packet_size(a->cam, s->packet_size, &e);
		else
			arv_camera_gv_auto_packet_size(a->cam, &e); /* largest that passes the path, by test packets */
		if (e) {
			rc = gerr(&e, -CL_EIO, a, "packet size");
			goto err;
		}
		if (s->packet_delay_ns)
			arv_camera_gv_set_packet_delay(a->cam, s->packet_delay_ns, &e);
		if (e) {
			rc = gerr(&e, -CL_EUNSUPPORTED, a, "packet_delay_ns");
			goto err;
		}
	}
	a->payload = arv_camera_get_payload(a->cam, &e);
	if (e || a->payload == 0) {
		rc = e ? gerr(&e, -CL_EIO, a, "payload") : cl_errorf(-CL_EIO, "camera aravis \"%s\": payload 0", s->id);
		goto err;
	}
	return 0;
err:
	disconnect(a);
	return rc;
}

static int aravis_open(const cl_config *cfg, const char *section, cl_camera **out)
{
	struct cam_aravis *a = calloc(1, sizeof *a);
	if (!a)
		return cl_errorf(-ENOMEM, "camera aravis: out of memory");
	int rc = read_settings(cfg, section, &a->s);
	if (rc == 0)
		rc = connect_camera(a);
	if (rc < 0) {
		free(a);
		return rc;
	}
	cl_info("camera aravis: %s %s (serial %s), %dx%d %s, payload %zu bytes%s", arv_camera_get_vendor_name(a->cam, NULL),
		arv_camera_get_model_name(a->cam, NULL), arv_camera_get_device_serial_number(a->cam, NULL), a->s.width,
		a->s.height, cl_pixfmt_name(a->s.format), a->payload,
		arv_camera_is_gv_device(a->cam) ? "" : " (USB3 Vision)");
	if (arv_camera_is_gv_device(a->cam))
		cl_info("camera aravis: packet size %u bytes", arv_camera_gv_get_packet_size(a->cam, NULL));
	*out = &a->base;
	return 0;
}

static void stream_cb(void *data, ArvStreamCallbackType type, ArvBuffer *buffer)
{
	(void)buffer;
	struct cam_aravis *a = data;
	if (type == ARV_STREAM_CALLBACK_TYPE_INIT && a->s.realtime)
		atomic_store(&a->rt_state, arv_make_thread_realtime(a->s.realtime_priority) ? 1 : -1);
}

static void free_stream(struct cam_aravis *a)
{
	if (a->stream) {
		if (ARV_IS_GV_STREAM(a->stream)) {
			guint64 resent = 0, missing = 0;
			arv_gv_stream_get_statistics(ARV_GV_STREAM(a->stream), &resent, &missing);
			a->resent_base += resent;
		}
		g_clear_object(&a->stream); /* joins the stream thread, frees the buffers */
	}
	for (int i = 0; i < a->n_slots; i++) {
		free(a->slots[i].conv);
		a->slots[i].conv = NULL;
		a->slots[i].ab = NULL; /* owned and freed by the stream */
	}
	a->n_slots = 0;
}

static int aravis_start(cl_camera *cam)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	GError *e = NULL;
	int rc;
	if (atomic_load(&a->lost) || !a->cam) {
		disconnect(a);
		if ((rc = connect_camera(a)) < 0)
			return rc;
		atomic_fetch_add(&a->reopened, 1);
		cl_notice("camera aravis \"%s\": reopened", a->s.id);
	}
	atomic_store(&a->rt_state, 0);
	a->stream = arv_camera_create_stream(a->cam, stream_cb, a, &e);
	if (!a->stream)
		return gerr(&e, -CL_EIO, a, "create stream");
	if (ARV_IS_GV_STREAM(a->stream)) {
		g_object_set(a->stream, "packet-resend",
			     a->s.packet_resend ? ARV_GV_STREAM_PACKET_RESEND_ALWAYS : ARV_GV_STREAM_PACKET_RESEND_NEVER,
			     "packet-timeout", (guint)a->s.packet_timeout_us, "frame-retention",
			     (guint)a->s.frame_retention_us, NULL);
		if (a->s.socket_buffer_size)
			g_object_set(a->stream, "socket-buffer", ARV_GV_STREAM_SOCKET_BUFFER_FIXED, "socket-buffer-size",
				     a->s.socket_buffer_size, NULL);
		else
			g_object_set(a->stream, "socket-buffer", ARV_GV_STREAM_SOCKET_BUFFER_AUTO, NULL);
	}
	size_t conv = a->s.format == CL_PIX_MONO8 ? 0 : (size_t)a->s.width * a->s.height;
	for (int i = 0; i < a->s.n_buffers; i++) {
		struct slot *sl = &a->slots[i];
		sl->owner = a;
		if (conv && !(sl->conv = malloc(conv))) {
			rc = cl_errorf(-ENOMEM, "camera aravis \"%s\": out of memory for %d buffers", a->s.id, a->s.n_buffers);
			a->n_slots = i;
			goto err;
		}
		sl->ab = arv_buffer_new_full(a->payload, NULL, sl, NULL);
		arv_stream_push_buffer(a->stream, sl->ab);
		a->n_slots = i + 1;
	}
	memset(&a->counter, 0, sizeof a->counter);
	a->id_bits = arv_camera_is_gv_device(a->cam) ? 16 : 64; /* USB3 Vision block ids are 64-bit */
	if (a->id_bits == 16 && arv_camera_is_feature_available(a->cam, "GevGVSPExtendedIDMode", NULL)) {
		const char *mode = arv_camera_get_string(a->cam, "GevGVSPExtendedIDMode", NULL);
		if (mode && strcmp(mode, "On") == 0)
			a->id_bits = 64;
	}
	cl_camclock_init(&a->clock, a->s.max_drift_ppm, 0);
	arv_camera_set_acquisition_mode(a->cam, ARV_ACQUISITION_MODE_CONTINUOUS, &e);
	if (!e)
		arv_camera_start_acquisition(a->cam, &e);
	if (e) {
		rc = gerr(&e, -CL_EIO, a, "start acquisition");
		goto err;
	}
	if (a->s.realtime) {
		for (int i = 0; i < 100 && atomic_load(&a->rt_state) == 0; i++)
			g_usleep(1000);
		if (atomic_load(&a->rt_state) < 0)
			cl_warn("camera aravis \"%s\": stream thread: SCHED_FIFO %d refused (needs CAP_SYS_NICE)", a->s.id,
				a->s.realtime_priority);
	}
	return 0;
err:
	free_stream(a);
	return rc;
}

static int bad_frame(struct cam_aravis *a, ArvBuffer *b)
{
	atomic_fetch_add_explicit(&a->incomplete, 1, memory_order_relaxed);
	arv_stream_push_buffer(a->stream, b);
	return 0;
}

static int aravis_next(cl_camera *cam, cl_frame *out, int timeout_ms)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	int64_t deadline = cl_camera_now_ns() + (int64_t)timeout_ms * 1000000;
	for (;;) {
		if (atomic_load_explicit(&a->lost, memory_order_relaxed))
			return cl_errorf(-CL_EIO, "camera aravis \"%s\": control lost", a->s.id);
		int64_t left_us = (deadline - cl_camera_now_ns()) / 1000;
		if (left_us <= 0) {
			atomic_fetch_add_explicit(&a->timeouts, 1, memory_order_relaxed);
			return -CL_ETIMEOUT;
		}
		/* In slices, so that a lost camera is noticed while waiting. */
		ArvBuffer *b = arv_stream_timeout_pop_buffer(a->stream, (guint64)(left_us < 100000 ? left_us : 100000));
		if (!b)
			continue;
		struct slot *sl = (struct slot *)arv_buffer_get_user_data(b);
		int64_t gap = 0;
		const uint64_t restarts = a->counter.restarts;
		uint64_t id = cl_frame_counter_next(&a->counter, arv_buffer_get_frame_id(b), a->id_bits, 1, &gap);
		if (a->counter.restarts != restarts)
			atomic_fetch_add_explicit(&a->restarts, 1, memory_order_relaxed);
		if (gap)
			atomic_fetch_add_explicit(&a->lost_frames, (uint64_t)gap, memory_order_relaxed); /* -1 wraps: a decrement */
		if (ARV_IS_GV_STREAM(a->stream)) {
			guint64 resent = 0, missing = 0;
			arv_gv_stream_get_statistics(ARV_GV_STREAM(a->stream), &resent, &missing);
			atomic_store_explicit(&a->resent, a->resent_base + resent, memory_order_relaxed);
		}
		ArvBufferPayloadType pt = arv_buffer_get_payload_type(b);
		if (arv_buffer_get_status(b) != ARV_BUFFER_STATUS_SUCCESS || sl == NULL || sl->owner != a ||
		    (pt != ARV_BUFFER_PAYLOAD_TYPE_IMAGE && pt != ARV_BUFFER_PAYLOAD_TYPE_EXTENDED_CHUNK_DATA &&
		     pt != ARV_BUFFER_PAYLOAD_TYPE_CHUNK_DATA)) {
			bad_frame(a, b);
			continue;
		}
		size_t size = 0;
		const uint8_t *data = arv_buffer_get_image_data(b, &size);
		int w = arv_buffer_get_image_width(b), h = arv_buffer_get_image_height(b);
		gint px = 0, py = 0;
		arv_buffer_get_image_padding(b, &px, &py);
		if (!data || w != a->s.width || h != a->s.height ||
		    arv_buffer_get_image_pixel_format(b) != arv_format(a->s.format) || px < 0) {
			bad_frame(a, b);
			continue;
		}
		size_t row = cl_pixfmt_row_bytes(a->s.format, (uint32_t)w), stride = row + (size_t)px;
		if (size < (size_t)(h - 1) * stride + row) {
			bad_frame(a, b);
			continue;
		}
		if (a->s.format == CL_PIX_MONO8) {
			out->data = data;
			out->stride = stride;
		} else {
			cl_pixfmt_to_mono8(a->s.format, data, size, stride, (uint32_t)w, (uint32_t)h, sl->conv, (size_t)w);
			out->data = sl->conv;
			out->stride = (size_t)w;
		}
		out->width = (uint32_t)w;
		out->height = (uint32_t)h;
		out->format = a->s.format;
		out->frame_id = id;
		/* The system timestamp is the host's CLOCK_REALTIME when the frame's first packet arrived. */
		int64_t host = cl_camera_clock_to_mono_ns(CLOCK_REALTIME, (int64_t)arv_buffer_get_system_timestamp(b));
		int64_t cam_ts = (int64_t)arv_buffer_get_timestamp(b);
		switch (a->s.timestamp) {
		case TS_REALTIME:
			out->t_ns = cam_ts ? cl_camera_clock_to_mono_ns(CLOCK_REALTIME, cam_ts) : host;
			break;
		case TS_TAI:
			out->t_ns = cam_ts ? cl_camera_clock_to_mono_ns(CLOCK_TAI, cam_ts) : host;
			break;
		case TS_ARRIVAL:
			out->t_ns = host;
			break;
		default:
			out->t_ns = cl_camclock_map(&a->clock, cam_ts, host);
		}
		out->buffer = (uint32_t)(sl - a->slots);
		atomic_fetch_add_explicit(&a->complete, 1, memory_order_relaxed);
		return 0;
	}
}

static void aravis_release(cl_camera *cam, const cl_frame *f)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	if (f->buffer < (uint32_t)a->n_slots && a->stream)
		arv_stream_push_buffer(a->stream, a->slots[f->buffer].ab);
}

static int aravis_stop(cl_camera *cam)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	int rc = 0;
	if (a->cam && !atomic_load(&a->lost)) {
		GError *e = NULL;
		arv_camera_stop_acquisition(a->cam, &e);
		if (e)
			rc = gerr(&e, -CL_EIO, a, "stop acquisition");
	}
	free_stream(a);
	return rc;
}

static void aravis_close(cl_camera *cam)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	free_stream(a);
	disconnect(a);
	free(a);
}

static int aravis_control(cl_camera *cam, enum cl_camera_control what, double value)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	if (!a->cam || atomic_load(&a->lost))
		return cl_errorf(-CL_EIO, "camera aravis \"%s\": control lost", a->s.id);
	GError *e = NULL;
	switch (what) {
	case CL_CAMERA_EXPOSURE_US:
	case CL_CAMERA_GAIN_DB:
	case CL_CAMERA_FPS:
		return set_float(a, what, value);
	case CL_CAMERA_TRIGGER:
		if (value != CL_TRIGGER_FREERUN && value != CL_TRIGGER_SOFTWARE && value != CL_TRIGGER_LINE)
			return cl_errorf(-CL_ERANGE, "camera aravis \"%s\": trigger mode %g is not 0, 1 or 2", a->s.id, value);
		return set_trigger(a, (int)value);
	case CL_CAMERA_SOFTWARE_TRIGGER:
		if (a->s.trigger != CL_TRIGGER_SOFTWARE)
			return cl_errorf(-CL_ESTATE, "camera aravis \"%s\": software trigger outside software trigger mode",
					 a->s.id);
		arv_camera_software_trigger(a->cam, &e);
		return e ? gerr(&e, -CL_EIO, a, "software trigger") : 0;
	}
	return cl_errorf(-CL_EUNSUPPORTED, "camera aravis: unknown control %d", (int)what);
}

static void aravis_stats(const cl_camera *cam, cl_camera_stats *out)
{
	struct cam_aravis *a = (struct cam_aravis *)cam;
	out->complete = atomic_load_explicit(&a->complete, memory_order_relaxed);
	out->incomplete = atomic_load_explicit(&a->incomplete, memory_order_relaxed);
	out->lost = atomic_load_explicit(&a->lost_frames, memory_order_relaxed);
	out->resent = atomic_load_explicit(&a->resent, memory_order_relaxed);
	out->timeouts = atomic_load_explicit(&a->timeouts, memory_order_relaxed);
	out->reopened = atomic_load_explicit(&a->reopened, memory_order_relaxed);
	out->restarts = atomic_load_explicit(&a->restarts, memory_order_relaxed);
}

const struct cl_camera_ops cl_camera_aravis_ops = {
	.name = "aravis",
	.open = aravis_open,
	.start = aravis_start,
	.next = aravis_next,
	.release = aravis_release,
	.stop = aravis_stop,
	.close = aravis_close,
	.control = aravis_control,
	.stats = aravis_stats,
};

#endif /* HAVE_ARAVIS */
