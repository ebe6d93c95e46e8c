/* The cell's Modbus TCP register map: robot, gripper, conveyor and laser, as docs/modbus.md describes it.
 *
 * One map shared by the client (drivers/io_modbus.c, in the daemon) and every server (cellsim, the tests'
 * map server, a real robot controller's Modbus adapter). Addresses are 0-based protocol addresses (the PDU
 * address, not the "4xxxx" reference numbers). All multi-register numbers are big-endian in both bytes and
 * words: the register at the lower address holds the high 16 bits ("ABCD" order, libmodbus'
 * modbus_set_float_abcd). Floats are IEEE 754 binary32.
 *
 * Poses on the wire are T_W_T: the tool flange T in the robot base W, 7 float32 in 14 registers:
 * x y z (mm) then the unit quaternion qw qx qy qz (Hamilton, pose.h).
 *
 * The handshake, in one paragraph (details in docs/modbus.md): the client writes the whole command block
 * (CL_HR_CMD_CODE .. CL_HR_CMD_SEQ) in ONE Write Multiple Registers request; the server takes the command
 * when that write leaves CL_HR_CMD_SEQ different from CL_IR_ACK_SEQ, and before it answers any later request it
 * sets CL_IR_ACK_SEQ = seq and CL_IR_RESULT to its verdict. A write whose seq equals CL_IR_ACK_SEQ does nothing, so a
 * client may repeat a command after a reconnect and it still runs at most once. CL_IR_DONE_SEQ becomes seq when
 * the command has finished. Sequence numbers run 1..65535 and wrap to 1; 0 means "none". */
#ifndef CLAMPLESS_CELLMAP_H
#define CLAMPLESS_CELLMAP_H

#include "clampless/pose.h"

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* CL_IR_MAGIC holds this ("CL" in ASCII), CL_IR_VERSION the map's version: a client refuses a peer that
 * answers anything else (wrong device, wrong unit id, a server speaking garbage). */
#define CL_CELLMAP_MAGIC 0x434C
#define CL_CELLMAP_VERSION 1

/* Default TCP port and unit id (Modbus Application Protocol v1.1b3, 4.1: port 502; cellsim and the tests use
 * a free port instead). */
#define CL_CELLMAP_PORT 502
#define CL_CELLMAP_UNIT_ID 1

/* Holding registers (FC03 read, FC06/FC16 write): written by the client. */
enum cl_cellmap_hr {
	CL_HR_CMD_CODE = 0,     /* enum cl_cellmap_cmd */
	CL_HR_CMD_SPEED = 1,    /* float32, 2 regs: TCP speed, mm/s (> 0) */
	CL_HR_CMD_POSE_A = 3,   /* 14 regs: target T_W_T (MOVE_LINEAR, MOVE_TO) or sweep start (SWEEP) */
	CL_HR_CMD_POSE_B = 17,  /* 14 regs: sweep end T_W_T (SWEEP only) */
	CL_HR_CMD_SEQ = 31,     /* u16 1..65535: written last in the block; a new value starts the command */
	CL_HR_HEARTBEAT = 32,   /* u16: the client changes it at least every watchdog period */
	CL_HR_WATCHDOG_MS = 33, /* u16: watchdog period in ms, 0 = off (the power-up value) */
	CL_HR_COUNT = 34        /* a server maps at least this many */
};
/* The command block, written in one FC16 request: CL_HR_CMD_CODE .. CL_HR_CMD_SEQ inclusive. */
#define CL_HR_CMD_FIRST CL_HR_CMD_CODE
#define CL_HR_CMD_NREGS (CL_HR_CMD_SEQ - CL_HR_CMD_CODE + 1)

/* Input registers (FC04 read): written by the server. The whole block is one read of CL_IR_COUNT registers
 * from 0: one poll, one round trip. A server updates it between requests, never halfway through a reply. */
enum cl_cellmap_ir {
	CL_IR_MAGIC = 0,           /* CL_CELLMAP_MAGIC */
	CL_IR_VERSION = 1,         /* CL_CELLMAP_VERSION */
	CL_IR_STATE = 2,           /* enum cl_cellmap_state */
	CL_IR_FAULT = 3,           /* enum cl_cellmap_fault, 0 unless state is FAULT */
	CL_IR_ACK_SEQ = 4,         /* u16: the last sequence number taken (accepted or rejected), 0 = none */
	CL_IR_RESULT = 5,          /* enum cl_cellmap_result: the verdict on CL_IR_ACK_SEQ */
	CL_IR_DONE_SEQ = 6,        /* u16: the last sequence number that finished, 0 = none */
	CL_IR_INPUTS = 7,          /* bit i = discrete input i (enum cl_cellmap_di), a copy for the one-read poll */
	CL_IR_OUTPUTS = 8,         /* bit i = coil i (enum cl_cellmap_coil) as the server holds it */
	CL_IR_HEARTBEAT_ECHO = 9,  /* u16: the last CL_HR_HEARTBEAT value the server saw */
	CL_IR_TIME_MS = 10,        /* u32, 2 regs: the robot's own clock when it sampled CL_IR_POSE, ms, wraps */
	CL_IR_POSE = 12,           /* 14 regs: the flange pose now, T_W_T */
	CL_IR_COUNT = 26
};

/* Coils (FC01 read, FC05/FC15 write): outputs the client sets. All 0 at power-up and in the safe state. */
enum cl_cellmap_coil {
	CL_COIL_VACUUM = 0,         /* 1 = vacuum on at the cup */
	CL_COIL_CONVEYOR = 1,       /* 1 = conveyor runs */
	CL_COIL_LASER = 2,          /* 1 = laser line on */
	CL_COIL_PALLET_RELEASE = 3, /* 1 = pallet stop retracted (the pallet leaves); the client clears it */
	CL_COIL_COUNT = 4
};

/* Discrete inputs (FC02 read): sensors; also copied into CL_IR_INPUTS. */
enum cl_cellmap_di {
	CL_DI_VACUUM_OK = 0,   /* 1 = vacuum at the cup reached its threshold (a part is held) */
	CL_DI_PALLET_IN_POS = 1, /* 1 = a pallet stands at the stop */
	CL_DI_ROBOT_READY = 2, /* 1 = robot in automatic mode, drives on, no fault, no e-stop: takes motions */
	CL_DI_FAULT = 3,       /* 1 = CL_IR_STATE is FAULT */
	CL_DI_ESTOP = 4,       /* 1 = emergency stop active (pressed or its circuit open) */
	CL_DI_COUNT = 5
};

enum cl_cellmap_cmd {
	CL_CMD_NONE = 0,
	CL_CMD_MOVE_LINEAR = 1, /* straight line of the flange to POSE_A at SPEED */
	CL_CMD_MOVE_TO = 2,     /* "go to" POSE_A, joint-interpolated, path free, SPEED caps the TCP speed */
	CL_CMD_SWEEP = 3,       /* go to POSE_A (as MOVE_TO), then a straight line to POSE_B at constant SPEED */
	CL_CMD_HOME = 4,        /* go to the robot's home position (poses ignored) */
	CL_CMD_ABORT = 5,       /* controlled stop now; the interrupted command never becomes DONE_SEQ */
	CL_CMD_RESET = 6,       /* clear a fault whose cause is gone; state becomes IDLE */
	CL_CMD_COUNT
};

enum cl_cellmap_state {
	CL_STATE_IDLE = 0,   /* power-up or after RESET; nothing executing */
	CL_STATE_MOVING = 1, /* executing the last accepted motion */
	CL_STATE_DONE = 2,   /* the last accepted command finished: its seq is CL_IR_DONE_SEQ */
	CL_STATE_FAULT = 3,  /* stopped; CL_IR_FAULT says why; only RESET (and ABORT) are accepted */
	CL_STATE_COUNT
};

enum cl_cellmap_fault {
	CL_FAULT_NONE = 0,
	CL_FAULT_ESTOP = 1,       /* emergency stop */
	CL_FAULT_WATCHDOG = 2,    /* CL_HR_HEARTBEAT did not change within CL_HR_WATCHDOG_MS */
	CL_FAULT_MOTION = 3,      /* a motion could not finish (collision, joint limit, singularity, drive) */
	CL_FAULT_VACUUM_LOST = 4, /* vacuum-ok dropped while the vacuum coil was on and a part was held */
	CL_FAULT_INTERNAL = 5,    /* controller error */
	CL_FAULT_COUNT
};

/* The server's verdict on the command it acknowledged. Only ACCEPTED starts anything; a rejection leaves the
 * state and any motion in progress as they were. */
enum cl_cellmap_result {
	CL_RESULT_ACCEPTED = 0,
	CL_RESULT_BUSY = 1,        /* a motion is in progress (only ABORT is taken while MOVING) */
	CL_RESULT_BAD_ARG = 2,     /* NaN, speed <= 0, quaternion norm off 1 by more than 1e-3 */
	CL_RESULT_UNREACHABLE = 3, /* target outside the robot's workspace or joint limits */
	CL_RESULT_NOT_READY = 4,   /* fault, e-stop or not in automatic: RESET first */
	CL_RESULT_UNKNOWN_CMD = 5, /* code not in enum cl_cellmap_cmd */
	CL_RESULT_COUNT
};

/* Names for messages and logs ("MOVE_LINEAR", "FAULT", ...); "?" for a value out of range. Never NULL. */
const char *cl_cellmap_cmd_name(int code);
const char *cl_cellmap_state_name(int state);
const char *cl_cellmap_fault_name(int fault);
const char *cl_cellmap_result_name(int result);

/* Encoding, ABCD order (high word at the lower address). */
void cl_cellmap_put_f32(uint16_t regs[2], float v);
float cl_cellmap_get_f32(const uint16_t regs[2]);
void cl_cellmap_put_u32(uint16_t regs[2], uint32_t v);
uint32_t cl_cellmap_get_u32(const uint16_t regs[2]);

/* A pose T_W_T into 14 registers: x y z qw qx qy qz as float32 (float32 keeps 0.1 um at 2 m). */
void cl_cellmap_put_pose(uint16_t regs[14], const cl_tf *T);
/* 14 registers into a pose. Error -CL_EFORMAT (cl_err_msg names `what`) when a number is NaN or infinite or
 * the quaternion's norm is off 1 by more than 1e-3; otherwise the quaternion is normalised. */
int cl_cellmap_get_pose(const uint16_t regs[14], const char *what, cl_tf *out);

/* Sequence numbers: the one after `seq` (1..65535, wrapping to 1, never 0). */
static inline uint16_t cl_cellmap_seq_next(uint16_t seq)
{
	return seq >= 0xFFFFu ? 1u : (uint16_t)(seq + 1u);
}

#ifdef __cplusplus
}
#endif
#endif
