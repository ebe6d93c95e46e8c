/* Cameras: one interface, several backends (Aravis for GigE Vision / USB3 Vision, V4L2 for UVC), picked by name.
 *
 * Life of a camera:  cl_camera_open -> [cl_camera_control] -> cl_camera_start -> { cl_camera_next ->
 * cl_camera_release }* -> cl_camera_stop -> cl_camera_close.
 *
 * - open() reads the camera's configuration section (docs/cameras.md lists every key), finds the device and
 *   applies the settings; it may block for seconds (device discovery) and allocates.
 * - start() preallocates every frame buffer and starts streaming. It allocates; next() never does.
 * - next() is the acquisition path: it never allocates, logs or blocks other than waiting for the next frame
 *   (at most timeout_ms). It only hands out complete, intact frames: a frame with missing or malformed data
 *   is dropped and counted (cl_camera_stats.incomplete), never returned. Every frame is 8-bit mono after
 *   conversion (Mono10/12/16, packed Mono10/12, Y16, YUYV luma); its timestamp is the camera's exposure
 *   timestamp carried onto the host's CLOCK_MONOTONIC (cl_camclock below).
 * - release() gives a frame's buffer back; the caller holds at most `buffers - 1` frames at once, and must
 *   release every frame before stop().
 * - A device that vanishes (cable pulled, camera power-cycled, USB unplug) makes next() return -CL_EIO.
 *   Recovery is the caller's: stop(), then start() again. start() on a lost device reopens it with the
 *   settings of open() (counted in stats.reopened) and returns -CL_ENOTFOUND or -CL_EIO while it is still
 *   gone, so the caller retries with a back-off. Backends never reopen behind the caller's back.
 *
 * Threads: one thread drives a camera (the acquisition thread). control() and stats() may be called from
 * another thread while next() waits; stats() reads counters that are updated without locks (each one exact,
 * the set not a snapshot). */
#ifndef CLAMPLESS_CAMERA_H
#define CLAMPLESS_CAMERA_H

#include <stddef.h>
#include <stdint.h>

#include "clampless/config.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_camera cl_camera;

/* Source pixel formats the backends convert to 8-bit mono. */
enum cl_pixfmt {
	CL_PIX_MONO8,   /* 1 byte a pixel */
	CL_PIX_MONO10,  /* 10 bits in a little-endian uint16 (GenICam Mono10, V4L2 Y10) */
	CL_PIX_MONO12,  /* 12 bits in a little-endian uint16 (Mono12, V4L2 Y12) */
	CL_PIX_MONO16,  /* 16 bits little-endian (Mono16, V4L2 Y16) */
	CL_PIX_MONO10P, /* GigE Vision Mono10Packed: 2 pixels in 3 bytes */
	CL_PIX_MONO12P, /* GigE Vision Mono12Packed: 2 pixels in 3 bytes */
	CL_PIX_YUYV,    /* YUV 4:2:2, Y0 U Y1 V; the luma is kept */
	CL_PIX_COUNT
};

/* One frame as handed to the caller. Valid until release(); the data belongs to the camera. */
typedef struct cl_frame {
	const uint8_t *data;    /* 8-bit mono, row r at data + r * stride */
	uint32_t width, height; /* pixels */
	size_t stride;          /* bytes from one row to the next (>= width) */
	enum cl_pixfmt format;  /* the device's pixel format this frame was converted from */
	uint64_t frame_id;      /* the camera's frame counter (GVSP block id / V4L2 sequence), unwrapped to 64 bit */
	int64_t t_ns;           /* exposure timestamp on the host's CLOCK_MONOTONIC, ns */
	uint32_t buffer;        /* the backend's buffer index, for release() */
} cl_frame;

enum cl_camera_control {
	CL_CAMERA_EXPOSURE_US,     /* exposure time, microseconds */
	CL_CAMERA_GAIN_DB,         /* analog gain, dB (GenICam Gain; V4L2 gain in the device's units) */
	CL_CAMERA_FPS,             /* frame rate in free run, frames per second */
	CL_CAMERA_TRIGGER,         /* enum cl_camera_trigger, as a double */
	CL_CAMERA_SOFTWARE_TRIGGER /* fire one frame in CL_TRIGGER_SOFTWARE mode; value ignored */
};

enum cl_camera_trigger {
	CL_TRIGGER_FREERUN = 0,  /* the camera runs at its frame rate */
	CL_TRIGGER_SOFTWARE = 1, /* one frame a CL_CAMERA_SOFTWARE_TRIGGER */
	CL_TRIGGER_LINE = 2      /* one frame a rising edge on the hardware trigger line (Line0 by default) */
};

/* Counters since open(); they survive stop()/start() and reopening. */
typedef struct cl_camera_stats {
	uint64_t complete;   /* frames handed to the caller */
	uint64_t incomplete; /* frames received but dropped: missing packets, wrong size, bad status */
	uint64_t lost;       /* frames never received (gaps in frame_id, no free buffer on the host) */
	uint64_t resent;     /* packets recovered by a resend request (GigE Vision) */
	uint64_t timeouts;   /* next() calls that timed out */
	uint64_t reopened;   /* times start() reconnected a lost device */
	uint64_t restarts;   /* frame ids that jumped back past CL_FRAME_LATE_MAX: the camera's counter restarted
			      * mid-stream (a reset, a power dip), not late frames */
} cl_camera_stats;

/* A backend. Its private struct starts with `const struct cl_camera_ops *ops`; the pointer is also its type
 * tag. A NULL control means the backend has no controls. The cl_camera_* wrappers below check arguments and
 * states; backends may assume they are called in the order above. */
struct cl_camera_ops {
	const char *name; /* "aravis", "v4l2" */
	int (*open)(const cl_config *cfg, const char *section, cl_camera **out);
	int (*start)(cl_camera *cam);
	int (*next)(cl_camera *cam, cl_frame *out, int timeout_ms);
	void (*release)(cl_camera *cam, const cl_frame *frame);
	int (*stop)(cl_camera *cam);
	void (*close)(cl_camera *cam);
	int (*control)(cl_camera *cam, enum cl_camera_control what, double value);
	void (*stats)(const cl_camera *cam, cl_camera_stats *out);
};

/* Open a camera. `backend` names one ("aravis", "v4l2"); NULL reads it from the key `<section>.backend`.
 * `section` is the configuration group, e.g. "camera". Errors: -CL_ENOTFOUND (no such backend or device),
 * -CL_EUNSUPPORTED (backend not in this build), config errors naming file:line:key. */
int cl_camera_open(const char *backend, const cl_config *cfg, const char *section, cl_camera **out);
int cl_camera_start(cl_camera *cam);
/* 0 and *out filled; -CL_ETIMEOUT when no complete frame came within timeout_ms; -CL_EIO when the device is
 * gone (stop, then start to reopen); -CL_ESTATE when not started. */
int cl_camera_next(cl_camera *cam, cl_frame *out, int timeout_ms);
void cl_camera_release(cl_camera *cam, const cl_frame *frame);
int cl_camera_stop(cl_camera *cam);
/* Stops first when streaming. NULL does nothing. */
void cl_camera_close(cl_camera *cam);
/* -CL_EUNSUPPORTED when the backend or device lacks the control, -CL_ERANGE when value is outside its bounds. */
int cl_camera_control(cl_camera *cam, enum cl_camera_control what, double value);
void cl_camera_stats_get(const cl_camera *cam, cl_camera_stats *out);
/* The backend's name ("aravis"). */
const char *cl_camera_backend(const cl_camera *cam);
/* Space-separated names of the camera backends in this build. */
const char *cl_camera_backends(void);

/* ---- helpers shared by the backends (and usable by anyone) ---- */

/* "Mono8", "Mono10", "Mono12", "Mono16", "Mono10Packed", "Mono12Packed", "YUYV". */
const char *cl_pixfmt_name(enum cl_pixfmt fmt);
/* Index of a name above (case-insensitive), or -1. */
int cl_pixfmt_parse(const char *name);
/* Bytes of one packed row of `width` pixels (no padding). */
size_t cl_pixfmt_row_bytes(enum cl_pixfmt fmt, uint32_t width);

/* Convert one image to 8-bit mono: Mono10/12/16 keep their 8 most significant bits (values above the format's
 * range saturate at 255), packed formats likewise, YUYV keeps Y. `src_size` is how many bytes arrived; a
 * short image (src_size < (height - 1) * src_stride + row_bytes) is -CL_EFORMAT and writes nothing. No
 * allocation; dst holds height rows of dst_stride >= width bytes. Mono8 with equal strides is a memcpy. */
int cl_pixfmt_to_mono8(enum cl_pixfmt fmt, const void *src, size_t src_size, size_t src_stride, uint32_t width,
		       uint32_t height, uint8_t *dst, size_t dst_stride);

/* Camera clock -> host CLOCK_MONOTONIC.
 *
 * Each frame gives a pair (camera timestamp, host time when its first packet arrived). Their difference is the
 * clock offset plus a transport delay that is never negative and is usually near its minimum; the mapping
 * follows the smallest recent difference (a minimum filter), letting it rise by at most `max_drift_ppm` of
 * the elapsed camera time, so it tracks a camera clock running fast or slow without following delay jitter.
 * A jump larger than `reset_ns` (camera reset, clock set) restarts it. No allocation, O(1). */
typedef struct cl_camclock {
	int64_t offset_ns;   /* host - camera, current estimate */
	int64_t last_cam_ns; /* previous camera timestamp */
	double max_drift_ppm;
	int64_t reset_ns;
	uint64_t resets;     /* restarts after a jump (the first sample is not counted) */
	int valid;
} cl_camclock;

void cl_camclock_init(cl_camclock *c, double max_drift_ppm, int64_t reset_ns);
/* The host time of camera time cam_ns, after learning from the pair (cam_ns, host_ns). A camera without a
 * clock passes cam_ns = 0: the host time is returned unchanged. */
int64_t cl_camclock_map(cl_camclock *c, int64_t cam_ns, int64_t host_ns);

/* Current CLOCK_MONOTONIC, ns. */
int64_t cl_camera_now_ns(void);
/* An instant on another host clock (CLOCK_REALTIME, CLOCK_TAI; ns) carried to CLOCK_MONOTONIC with the two
 * clocks' current offset. */
int64_t cl_camera_clock_to_mono_ns(int clock_id, int64_t ns);

/* Frame counter unwrapping: `bits` is the counter's width (16 for GigE Vision 1.x block ids, which skip 0 when
 * `skip_zero`; 32 for V4L2 sequence; 64 for none). Returns the 64-bit id and, in *gap, how many ids were
 * skipped since the newest one so far (0 for consecutive frames and on the first call), or -1 for a frame
 * older than the newest (it finished late, and was counted in an earlier gap: subtract it there). */
/* A jump back by more than CL_FRAME_LATE_MAX ids is no late frame (no stream holds that many buffers): the
 * counter restarted; the frame gets the next id, gap 0, and `restarts` counts it. */
#define CL_FRAME_LATE_MAX 64
typedef struct cl_frame_counter {
	uint64_t last_raw, ext;
	uint64_t restarts;
	int seen;
} cl_frame_counter;
uint64_t cl_frame_counter_next(cl_frame_counter *c, uint64_t raw, unsigned bits, int skip_zero, int64_t *gap);

/* ---- the V4L2 backend's system-call seam ----
 * The V4L2 driver makes every call to the device through this table, so a test can put a fake device behind
 * it (this kernel has no video devices). A camera takes the table current at its open() and keeps it. NULL
 * restores the real libc calls. Not for the acquisition path: set it before opening. */
struct pollfd;
struct cl_v4l2_sys {
	int (*open)(const char *path, int flags);
	int (*close)(int fd);
	int (*ioctl)(int fd, unsigned long request, void *arg);
	void *(*mmap)(void *addr, size_t length, int prot, int flags, int fd, long offset);
	int (*munmap)(void *addr, size_t length);
	int (*poll)(struct pollfd *fds, unsigned long nfds, int timeout_ms);
};
void cl_camera_v4l2_set_sys(const struct cl_v4l2_sys *sys);

#ifdef __cplusplus
}
#endif
#endif
