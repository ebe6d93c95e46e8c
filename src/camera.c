#include "camera_private.h"

#include "clampless/error.h"

#include <stdio.h>
#include <string.h>
#include <strings.h>
#include <time.h>

static const struct cl_camera_ops *const backends[] = {
#ifdef HAVE_ARAVIS
	&cl_camera_aravis_ops,
#endif
	&cl_camera_v4l2_ops,
};
#define N_BACKENDS (sizeof backends / sizeof backends[0])

const char *cl_camera_backends(void)
{
	return ""
#ifdef HAVE_ARAVIS
	       "aravis "
#endif
	       "v4l2";
}

int cl_camera_open(const char *backend, const cl_config *cfg, const char *section, cl_camera **out)
{
	if (!cfg || !section || !out)
		return cl_errorf(-CL_EINVAL, "camera: open needs a configuration, a section and an [out] pointer");
	*out = NULL;
	char key[128];
	if (!backend) {
		snprintf(key, sizeof key, "%s%sbackend", section, *section ? "." : "");
		int rc = cl_config_require(cfg, key);
		if (rc < 0)
			return rc;
		rc = cl_config_string(cfg, key, NULL, &backend);
		if (rc < 0)
			return rc;
	}
	for (size_t i = 0; i < N_BACKENDS; i++) {
		if (!backends[i] || strcmp(backends[i]->name, backend) != 0)
			continue;
		cl_camera *cam = NULL;
		int rc = backends[i]->open(cfg, section, &cam);
		if (rc < 0)
			return rc;
		cam->ops = backends[i];
		cam->streaming = 0;
		*out = cam;
		return 0;
	}
	if (strcmp(backend, "aravis") == 0)
		return cl_errorf(-CL_EUNSUPPORTED, "%s: %s.backend: \"aravis\" is not in this build (no aravis-0.8)",
				 cl_config_name(cfg), section);
	return cl_errorf(-CL_ENOTFOUND, "%s: %s.backend: unknown camera backend \"%s\" (have: %s)",
			 cl_config_name(cfg), section, backend, cl_camera_backends());
}

int cl_camera_start(cl_camera *cam)
{
	if (!cam)
		return cl_errorf(-CL_EINVAL, "camera: start(NULL)");
	if (cam->streaming)
		return cl_errorf(-CL_ESTATE, "camera %s: already started", cam->ops->name);
	int rc = cam->ops->start(cam);
	if (rc == 0)
		cam->streaming = 1;
	return rc;
}

int cl_camera_next(cl_camera *cam, cl_frame *out, int timeout_ms)
{
	if (!cam || !out)
		return cl_errorf(-CL_EINVAL, "camera: next needs a camera and an [out] frame");
	if (!cam->streaming)
		return cl_errorf(-CL_ESTATE, "camera %s: next before start", cam->ops->name);
	if (timeout_ms < 0)
		timeout_ms = 0;
	return cam->ops->next(cam, out, timeout_ms);
}

void cl_camera_release(cl_camera *cam, const cl_frame *frame)
{
	if (cam && frame && cam->streaming)
		cam->ops->release(cam, frame);
}

int cl_camera_stop(cl_camera *cam)
{
	if (!cam)
		return cl_errorf(-CL_EINVAL, "camera: stop(NULL)");
	if (!cam->streaming)
		return 0;
	cam->streaming = 0;
	return cam->ops->stop(cam);
}

void cl_camera_close(cl_camera *cam)
{
	if (!cam)
		return;
	if (cam->streaming) {
		cam->streaming = 0;
		(void)cam->ops->stop(cam);
	}
	cam->ops->close(cam);
}

int cl_camera_control(cl_camera *cam, enum cl_camera_control what, double value)
{
	if (!cam)
		return cl_errorf(-CL_EINVAL, "camera: control(NULL)");
	if (!cam->ops->control)
		return cl_errorf(-CL_EUNSUPPORTED, "camera %s: no controls", cam->ops->name);
	if (value != value)
		return cl_errorf(-CL_ERANGE, "camera %s: control value is NaN", cam->ops->name);
	return cam->ops->control(cam, what, value);
}

void cl_camera_stats_get(const cl_camera *cam, cl_camera_stats *out)
{
	if (!out)
		return;
	memset(out, 0, sizeof *out);
	if (cam && cam->ops->stats)
		cam->ops->stats(cam, out);
}

const char *cl_camera_backend(const cl_camera *cam)
{
	return cam ? cam->ops->name : "";
}

/* ---- pixel formats ---- */

static const char *const pixfmt_names[CL_PIX_COUNT] = {
	[CL_PIX_MONO8] = "Mono8",	[CL_PIX_MONO10] = "Mono10",	    [CL_PIX_MONO12] = "Mono12",
	[CL_PIX_MONO16] = "Mono16",	[CL_PIX_MONO10P] = "Mono10Packed", [CL_PIX_MONO12P] = "Mono12Packed",
	[CL_PIX_YUYV] = "YUYV",
};

const char *cl_pixfmt_name(enum cl_pixfmt fmt)
{
	return (unsigned)fmt < CL_PIX_COUNT ? pixfmt_names[fmt] : "?";
}

int cl_pixfmt_parse(const char *name)
{
	for (int i = 0; name && i < CL_PIX_COUNT; i++)
		if (strcasecmp(name, pixfmt_names[i]) == 0)
			return i;
	return -1;
}

size_t cl_pixfmt_row_bytes(enum cl_pixfmt fmt, uint32_t width)
{
	switch (fmt) {
	case CL_PIX_MONO8:
		return width;
	case CL_PIX_MONO10:
	case CL_PIX_MONO12:
	case CL_PIX_MONO16:
	case CL_PIX_YUYV:
		return (size_t)width * 2;
	case CL_PIX_MONO10P:
	case CL_PIX_MONO12P:
		return ((size_t)width * 3 + 1) / 2; /* 12 bits a pixel, a lone last pixel takes 2 bytes */
	default:
		return 0;
	}
}

#if __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the 16-bit pixel conversions below read little-endian words"
#endif

/* Four 16-bit lanes (each < 256) -> their four low bytes, packed. */
static inline uint32_t pack_lanes(uint64_t x)
{
	x = (x | x >> 8) & 0x0000ffff0000ffffULL;
	return (uint32_t)(x | x >> 16);
}

/* 16-bit little-endian containers of `bits` bits: keep the top 8, saturate above the range. Four pixels a
 * 64-bit word (the compiler does not vectorise the byte gathers at -O2). */
static void row_u16(const uint8_t *restrict s, uint8_t *restrict d, uint32_t w, unsigned bits)
{
	const unsigned shift = bits - 8;
	const uint64_t lane = 0x0001000100010001ULL, keep = (0xffffULL >> shift) * lane;
	uint32_t x = 0;
	for (; x + 4 <= w; x += 4) {
		uint64_t a;
		memcpy(&a, s + 2 * x, 8);
		a = (a >> shift) & keep;                        /* each lane now < 2^(16 - shift) */
		uint64_t hi = (a >> 8) & (0xff * lane);          /* nonzero where the lane exceeds 255 */
		uint64_t over = ((hi + 0xff * lane) >> 8) & lane; /* 1 in those lanes */
		uint32_t o = pack_lanes((a & 0xff * lane) | over * 0xff);
		memcpy(d + x, &o, 4);
	}
	for (; x < w; x++) {
		unsigned v = ((unsigned)s[2 * x] | (unsigned)s[2 * x + 1] << 8) >> shift;
		d[x] = (uint8_t)(v < 255 ? v : 255);
	}
}

static void row_high_byte(const uint8_t *restrict s, uint8_t *restrict d, uint32_t w)
{
	uint32_t x = 0;
	for (; x + 4 <= w; x += 4) {
		uint64_t a;
		memcpy(&a, s + 2 * x, 8);
		uint32_t o = pack_lanes((a >> 8) & 0x00ff00ff00ff00ffULL);
		memcpy(d + x, &o, 4);
	}
	for (; x < w; x++)
		d[x] = s[2 * x + 1];
}

static void row_even_byte(const uint8_t *restrict s, uint8_t *restrict d, uint32_t w)
{
	uint32_t x = 0;
	for (; x + 4 <= w; x += 4) {
		uint64_t a;
		memcpy(&a, s + 2 * x, 8);
		uint32_t o = pack_lanes(a & 0x00ff00ff00ff00ffULL);
		memcpy(d + x, &o, 4);
	}
	for (; x < w; x++)
		d[x] = s[2 * x];
}

/* GigE Vision packed 10/12 bits: byte 0 = p0's high 8 bits, byte 1 = both pixels' low bits, byte 2 = p1's high 8
 * bits (GigE Vision 2.0, pixel format annex). */
static void row_packed(const uint8_t *restrict s, uint8_t *restrict d, uint32_t w)
{
	uint32_t x = 0;
	for (; x + 1 < w; x += 2, s += 3) {
		d[x] = s[0];
		d[x + 1] = s[2];
	}
	if (x < w)
		d[x] = s[0];
}

int cl_pixfmt_to_mono8(enum cl_pixfmt fmt, const void *src, size_t src_size, size_t src_stride, uint32_t width,
		       uint32_t height, uint8_t *dst, size_t dst_stride)
{
	if ((unsigned)fmt >= CL_PIX_COUNT || !src || !dst || dst_stride < width)
		return cl_errorf(-CL_EINVAL, "pixel conversion: bad format or buffers");
	size_t row = cl_pixfmt_row_bytes(fmt, width);
	if (height == 0 || width == 0)
		return 0;
	if (src_stride < row)
		return cl_errorf(-CL_EINVAL, "pixel conversion: %s stride %zu < row of %zu bytes", pixfmt_names[fmt],
				 src_stride, row);
	size_t need = (size_t)(height - 1) * src_stride + row;
	if (src_size < need)
		return cl_errorf(-CL_EFORMAT, "pixel conversion: %s %ux%u needs %zu bytes, got %zu", pixfmt_names[fmt],
				 width, height, need, src_size);
	const uint8_t *s = src;
	if (fmt == CL_PIX_MONO8 && src_stride == dst_stride) {
		memcpy(dst, s, need);
		return 0;
	}
	for (uint32_t y = 0; y < height; y++, s += src_stride, dst += dst_stride) {
		switch (fmt) {
		case CL_PIX_MONO8:
			memcpy(dst, s, width);
			break;
		case CL_PIX_MONO10:
			row_u16(s, dst, width, 10);
			break;
		case CL_PIX_MONO12:
			row_u16(s, dst, width, 12);
			break;
		case CL_PIX_MONO16:
			row_high_byte(s, dst, width);
			break;
		case CL_PIX_MONO10P:
		case CL_PIX_MONO12P:
			row_packed(s, dst, width);
			break;
		case CL_PIX_YUYV:
			row_even_byte(s, dst, width);
			break;
		default:
			break;
		}
	}
	return 0;
}

/* ---- clocks ---- */

int64_t cl_camera_now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

int64_t cl_camera_clock_to_mono_ns(int clock_id, int64_t ns)
{
	struct timespec m, r;
	/* vDSO calls, no system call: fine on the acquisition path. */
	clock_gettime(CLOCK_MONOTONIC, &m);
	clock_gettime((clockid_t)clock_id, &r);
	int64_t off = ((int64_t)r.tv_sec - m.tv_sec) * 1000000000 + (r.tv_nsec - m.tv_nsec);
	return ns - off;
}

void cl_camclock_init(cl_camclock *c, double max_drift_ppm, int64_t reset_ns)
{
	memset(c, 0, sizeof *c);
	c->max_drift_ppm = max_drift_ppm > 0 ? max_drift_ppm : 100.0;
	c->reset_ns = reset_ns > 0 ? reset_ns : 1000000000;
}

int64_t cl_camclock_map(cl_camclock *c, int64_t cam_ns, int64_t host_ns)
{
	if (cam_ns == 0)
		return host_ns;
	int64_t d = host_ns - cam_ns;
	if (c->valid) {
		int64_t dt = cam_ns - c->last_cam_ns;
		int64_t creep = dt > 0 ? (int64_t)((double)dt * c->max_drift_ppm * 1e-6) : 0;
		int64_t est = c->offset_ns + creep;
		if (dt < 0 || d < est - c->reset_ns || d > est + c->reset_ns) {
			c->valid = 0; /* the camera's clock jumped: start over */
			c->resets++;
		} else {
			c->offset_ns = d < est ? d : est;
		}
	}
	if (!c->valid) {
		c->offset_ns = d;
		c->valid = 1;
	}
	c->last_cam_ns = cam_ns;
	return cam_ns + c->offset_ns;
}

uint64_t cl_frame_counter_next(cl_frame_counter *c, uint64_t raw, unsigned bits, int skip_zero, int64_t *gap)
{
	int64_t g = 0;
	uint64_t id;
	if (!c->seen) {
		c->ext = bits >= 64 ? raw : raw & (((uint64_t)1 << bits) - 1);
		id = c->ext;
	} else {
		uint64_t mask = bits >= 64 ? ~(uint64_t)0 : ((uint64_t)1 << bits) - 1;
		raw &= mask;
		uint64_t fwd = (raw - c->last_raw) & mask, back = (c->last_raw - raw) & mask;
		if (skip_zero && raw < c->last_raw && fwd > 0)
			fwd--; /* the counter went ..., max, 1, ...: 0 is never sent */
		if (skip_zero && raw > c->last_raw && back > 0)
			back--;
		if (fwd == 0) {
			id = c->ext; /* the same frame again */
		} else if (back < fwd && back <= CL_FRAME_LATE_MAX) {
			/* a frame older than the last one: finished late (timed out after its successor), it was
			 * counted in the gap before that successor */
			id = c->ext - back;
			g = -1;
			raw = c->last_raw;
		} else if (back < fwd) {
			/* further back than frames can be in flight: the counter started over (an acquisition
			 * restart, or a damaged first frame's id); carry on from here, nothing counted lost */
			c->ext++;
			id = c->ext;
			c->restarts++;
		} else {
			c->ext += fwd;
			id = c->ext;
			g = (int64_t)fwd - 1;
		}
	}
	c->last_raw = raw;
	c->seen = 1;
	if (gap)
		*gap = g;
	return id;
}
