/* A small Modbus TCP server on 127.0.0.1 that speaks docs/modbus.md, for tests and the Modbus benchmark.
 *
 * It is a reference peer, not the simulator (tools/cellsim/ is): a robot that moves to a commanded target in
 * move_ms (linear in time, then stops), a vacuum whose vacuum-ok follows the coil, settable inputs (pallet,
 * e-stop), the heartbeat watchdog with the map's safe state, and switches that make it misbehave the way real
 * peers do: exception replies, silence, a connection dropped in the middle of the command handshake, garbage
 * bytes, a wrong map. It runs in its own thread on a free port (bound to port 0 and read back); one client at a
 * time (a new connection replaces the old one, as a robot controller does). All calls are thread-safe. */
#ifndef TESTS_SUPPORT_CELLMAP_SERVER_H
#define TESTS_SUPPORT_CELLMAP_SERVER_H

#include "clampless/cellmap.h"

#include <stdbool.h>
#include <stdint.h>

typedef struct cellmap_server cellmap_server;

enum cellmap_server_mode {
	CMS_NORMAL = 0,
	CMS_EXCEPTION,      /* every request: exception reply with code `arg` (e.g. 4 SERVER DEVICE FAILURE) */
	CMS_SILENT,         /* read requests, never answer */
	CMS_GARBAGE,        /* answer every request with `arg` (default 16) pseudo-random bytes */
	CMS_GARBAGE_FRAMED, /* a reply with the request's own MBAP header and function, then `arg` random bytes */
	CMS_WRONG_MAGIC,    /* a well-formed map with the wrong magic */
	CMS_DROP_BEFORE_CMD, /* on the next command-block write: close the connection without taking it (once) */
	CMS_DROP_AFTER_CMD, /* on the next command-block write: take the command, close before replying (once) */
	CMS_BAD_POSE,       /* the flange pose registers hold NaN */
	CMS_EXCEPTION_READS, /* after the next command-block write, status reads (FC04) answer exception `arg` */
};

/* Start on 127.0.0.1, a free port. The robot starts IDLE at `home` (identity pose if NULL). */
int cellmap_server_start(const cl_tf *home, cellmap_server **out);
void cellmap_server_stop(cellmap_server *s); /* NULL: no-op */
int cellmap_server_port(const cellmap_server *s);

void cellmap_server_set_mode(cellmap_server *s, enum cellmap_server_mode mode, int arg);
/* Motion time of every move (default 20 ms); 0 = stall: motions never finish. */
void cellmap_server_set_move_ms(cellmap_server *s, int move_ms);
/* Set a discrete input the robot does not drive itself (CL_DI_PALLET_IN_POS, CL_DI_ESTOP; e-stop faults). */
void cellmap_server_set_input(cellmap_server *s, int di, bool on);
/* Whether vacuum-ok follows the vacuum coil (a part is under the cup); default true. */
void cellmap_server_set_part_present(cellmap_server *s, bool present);
/* Close the current client connection now (a cable pulled). */
void cellmap_server_drop(cellmap_server *s);

struct cellmap_server_info {
	int connections;        /* accepted so far */
	int requests;           /* requests received */
	int cmd_writes;         /* command-block writes received (including dropped and repeated ones) */
	int executed;           /* commands taken and accepted */
	int exec_count_last;    /* how many times the last taken seq was taken (must stay 1) */
	uint16_t ack_seq, done_seq, last_seq_taken;
	int state, fault;
	uint16_t coils;          /* bit CL_COIL_* */
	uint16_t hr[CL_HR_COUNT]; /* holding registers as the server holds them */
	cl_tf pose;              /* the flange pose now */
	int client_nodelay;      /* TCP_NODELAY on the accepted socket: 1, 0, or -1 (none connected) */
};
void cellmap_server_info(cellmap_server *s, struct cellmap_server_info *out);
/* Times seq was taken (executed or rejected) since start: the at-most-once check. */
int cellmap_server_times_taken(cellmap_server *s, uint16_t seq);

#endif
