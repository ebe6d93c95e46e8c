/* SocketCAN: the optional fast position stream of the sweep and the laser module (docs/can.md).
 *
 * A position source on the bus (an encoder on the sweep axis, or the robot controller) sends one frame a sample,
 * up to 1 kHz: the position along the sweep line in micrometres, a sample counter and flags. The laser module
 * takes on/off commands and reports its state. Frames are classic CAN 2.0 (8 data bytes), little-endian
 * (CANopen's byte order); ids are configurable (`can` section) and default to the ones below.
 *
 * Two transports, one protocol: cl_can_open binds a raw AF_CAN socket to an interface (the real path: kernel
 * receive filters, error frames, kernel receive timestamps); cl_can_open_fd takes any datagram socket whose
 * messages are whole `struct can_frame`s (a socketpair in tests, since this kernel has no AF_CAN) and applies
 * the same filters in software. Both take receive timestamps from the kernel (SO_TIMESTAMPNS), mapped onto
 * CLOCK_MONOTONIC. Receiving never blocks and never allocates: the event loop calls cl_can_recv when the fd is
 * readable. One thread a handle. */
#ifndef CLAMPLESS_CAN_H
#define CLAMPLESS_CAN_H

#include "clampless/config.h"

#include <linux/can.h>
#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Default ids (11-bit). */
#define CL_CAN_ID_LASER_CMD 0x0A0   /* host -> laser module */
#define CL_CAN_ID_LASER_STATE 0x0A1 /* laser module -> host, on change and every 100 ms */
#define CL_CAN_ID_POSITION 0x1A0    /* position source -> host, every sample (up to 1 kHz) */

/* Position frame flags (byte 6). */
enum { CL_CAN_POS_VALID = 1u << 0, CL_CAN_POS_MOVING = 1u << 1, CL_CAN_POS_DEVICE_ERROR = 1u << 2 };

struct cl_can_position {
	int32_t pos_um;   /* bytes 0..3: position along the sweep line, um, signed */
	uint16_t counter; /* bytes 4..5: sample counter, +1 a sample, wraps */
	uint8_t flags;    /* byte 6: CL_CAN_POS_* */
};

/* Laser module state (bytes 0..2 of LASER_STATE; LASER_CMD carries on and power_pct in bytes 0..1). */
struct cl_can_laser {
	bool on;
	uint8_t power_pct; /* 0..100 */
	uint8_t fault;     /* 0 none, 1 over-temperature, 2 interlock open, 3 diode failure */
};

/* Error frame, decoded (linux/can/error.h). */
struct cl_can_error {
	uint32_t class_mask; /* can_id & CAN_ERR_MASK: CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_PROT, ... */
	uint8_t ctrl;        /* data[1]: CAN_ERR_CRTL_* */
	uint8_t prot;        /* data[2]: CAN_ERR_PROT_* */
	uint8_t tx_errors, rx_errors; /* data[6], data[7] */
	bool bus_off, error_passive, warning, restarted;
};

enum cl_can_kind { CL_CAN_POSITION = 1, CL_CAN_LASER = 2, CL_CAN_ERROR = 3, CL_CAN_OTHER = 4 };

struct cl_can_event {
	int64_t host_ns; /* CLOCK_MONOTONIC of the kernel's receive timestamp (or of the read, if none) */
	bool kernel_ts;  /* host_ns came from the kernel */
	enum cl_can_kind kind;
	struct can_frame frame; /* as received */
	uint32_t lost;          /* POSITION: samples missing before this one (counter gap) */
	union {
		struct cl_can_position pos;
		struct cl_can_laser laser;
		struct cl_can_error err;
	} u;
};

struct cl_can_params {
	char ifname[16];          /* AF_CAN interface, "can0" */
	uint32_t position_id;     /* CL_CAN_ID_POSITION */
	uint32_t laser_cmd_id;    /* CL_CAN_ID_LASER_CMD */
	uint32_t laser_state_id;  /* CL_CAN_ID_LASER_STATE */
	bool extended_ids;        /* ids are 29-bit (CAN_EFF_FLAG) */
	bool error_frames;        /* ask the kernel for error frames (default true) */
	double position_scale_mm; /* mm per unit of pos_um as the device sends it: 0.001 */
};

void cl_can_params_default(struct cl_can_params *p);
/* Keys of `section` (docs/can.md): interface, position_id, laser_cmd_id, laser_state_id, extended_ids,
 * error_frames, position_scale_mm. Unknown keys are an error naming them. */
int cl_can_params_from_config(const cl_config *cfg, const char *section, struct cl_can_params *p);

typedef struct cl_can cl_can;

/* Raw AF_CAN socket on p->ifname, receive filters for the position and laser-state ids, error frames, kernel
 * timestamps, non-blocking. -EAFNOSUPPORT (message says so) where the kernel has no CAN; -ENODEV for an
 * unknown interface. */
int cl_can_open(const struct cl_can_params *p, cl_can **out);
/* The transport seam: fd is a datagram socket (SOCK_SEQPACKET or SOCK_DGRAM) carrying one struct can_frame a
 * message. The handle owns fd from then on (closes it, also on error). */
int cl_can_open_fd(int fd, const struct cl_can_params *p, cl_can **out);
void cl_can_close(cl_can *c); /* NULL: no-op */
int cl_can_fd(const cl_can *c);

/* Take one frame that passes the filters. 0 and *ev filled; -CL_EEMPTY when nothing waits; -CL_EIO when the
 * controller is bus-off (the event is still filled: kind ERROR); -CL_EPROTO for a short or oversized message
 * (counted, skipped); -errno from the socket. Frames that fail the filters are counted and skipped. */
int cl_can_recv(cl_can *c, struct cl_can_event *ev);
/* Wait up to timeout_ms for the fd to be readable (for CLI and tests; the daemon uses its event loop). */
int cl_can_wait(cl_can *c, int timeout_ms);

int cl_can_send(cl_can *c, const struct can_frame *f);
/* LASER_CMD: on/off and power (0..100 %). -CL_EIO while bus-off. */
int cl_can_laser_set(cl_can *c, bool on, int power_pct);

struct cl_can_stats {
	uint64_t frames, positions, lost, laser, errors, other, filtered, malformed, bus_off_events;
	bool bus_off; /* the last error frame said bus-off, and no frame has been received since */
};
void cl_can_get_stats(const cl_can *c, struct cl_can_stats *out);

/* Frame codecs (pure; the position source's and the tests' side too). Decoders check the id and the length:
 * -CL_EPROTO names what is wrong. */
void cl_can_encode_position(struct can_frame *f, uint32_t id, const struct cl_can_position *p);
int cl_can_decode_position(const struct can_frame *f, struct cl_can_position *out);
void cl_can_encode_laser(struct can_frame *f, uint32_t id, const struct cl_can_laser *l);
int cl_can_decode_laser(const struct can_frame *f, struct cl_can_laser *out);
/* Error frame (can_id has CAN_ERR_FLAG) into *out. */
void cl_can_decode_error(const struct can_frame *f, struct cl_can_error *out);

#ifdef __cplusplus
}
#endif
#endif
