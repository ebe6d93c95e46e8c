/* libFuzzer: the CAN frame decoder (drivers/can_socketcan.c) through its transport seam: the input is cut into
 * datagrams (a length byte, then that many bytes) sent over a SOCK_SEQPACKET socketpair to a handle opened with
 * cl_can_open_fd, and cl_can_recv takes them until the socket is empty: short, oversized, filtered, error and
 * well-formed frames of every id. The decode functions also run directly on each whole frame. */
#include "clampless/can.h"
#include "clampless/error.h"
#include "fuzz_util.h"

#include <sys/socket.h>

static int tx = -1;
static cl_can *can;

static void setup(const uint8_t *first)
{
	int sv[2];
	if (socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv) < 0)
		abort();
	struct cl_can_params p;
	cl_can_params_default(&p);
	/* The first input's first byte picks 11- or 29-bit ids for the run (both paths get corpus entries). */
	p.extended_ids = first && (*first & 0x80);
	if (cl_can_open_fd(sv[1], &p, &can) < 0)
		abort();
	tx = sv[0];
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	if (!can)
		setup(size ? data : NULL);
	size_t i = 0;
	int sent = 0;
	while (i < size && sent < 64) {
		size_t n = data[i++] % 40; /* up to 39 bytes: short, exact (16) and oversized messages */
		if (n > size - i)
			n = size - i;
		uint8_t buf[40] = { 0 };
		memcpy(buf, data + i, n);
		i += n;
		if (send(tx, buf, n, 0) < 0)
			break;
		sent++;
		if (n == sizeof(struct can_frame)) {
			struct can_frame f;
			memcpy(&f, buf, sizeof f);
			struct cl_can_position pos;
			struct cl_can_laser las;
			struct cl_can_error err;
			(void)cl_can_decode_position(&f, &pos);
			(void)cl_can_decode_laser(&f, &las);
			cl_can_decode_error(&f, &err);
		}
	}
	struct cl_can_event ev;
	for (int k = 0; k < 2 * sent + 2; k++) {
		int rc = cl_can_recv(can, &ev);
		if (rc == -CL_EEMPTY)
			break;
	}
	return 0;
}
