/* cellsim's Modbus TCP server (libmodbus) for docs/modbus.md, and the control socket, in one select() thread.
 *
 * Every request is handled under the sim lock: first the simulation advances to now and the input registers and
 * discrete inputs are refreshed (so one read is one consistent snapshot), then a write to the holding registers
 * is applied and judged before the reply goes out (the handshake's rule 1), then the reply, then coil changes. */
#include "sim.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <errno.h>
#include <modbus.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#define MAX_CLIENTS 16
#define TICK_US 5000 /* the simulation advances at least this often without requests */

static struct {
	struct sim *sim;
	modbus_t *ctx;
	modbus_mapping_t *map;
	int listen_fd, ctl_fd;
	int clients[MAX_CLIENTS], n_clients;
	int ctl_clients[MAX_CLIENTS], n_ctl;
	char ctl_buf[MAX_CLIENTS][512];
	size_t ctl_len[MAX_CLIENTS];
	pthread_t thread;
	int running;
} srv = { .listen_fd = -1, .ctl_fd = -1 };

static void drop_client(int i)
{
	close(srv.clients[i]);
	srv.clients[i] = srv.clients[--srv.n_clients];
}

static void drop_all_clients(void)
{
	while (srv.n_clients)
		drop_client(srv.n_clients - 1);
}

static void refresh(struct sim *s, double now)
{
	sim_update(s, now);
	for (int i = 0; i < CL_COIL_COUNT; i++)
		srv.map->tab_bits[i] = s->coils[i];
	sim_fill_inputs(s, now, srv.map->tab_input_registers, srv.map->tab_input_bits);
}

static uint16_t be16(const uint8_t *p)
{
	return (uint16_t)(p[0] << 8 | p[1]);
}

/* Apply a holding-register write (FC06, FC16) to the mapping ahead of modbus_reply, which writes the same values
 * again, so the command is judged and acknowledged before the reply leaves. Out-of-range writes are left to
 * modbus_reply's exception. */
static void pre_apply_write(struct sim *s, const uint8_t *q, int len, double now)
{
	int h = modbus_get_header_length(srv.ctx);
	if (len < h + 5)
		return;
	int fc = q[h];
	uint16_t addr = be16(q + h + 1);
	if (fc == MODBUS_FC_WRITE_SINGLE_REGISTER) {
		if (addr >= CL_HR_COUNT)
			return;
		srv.map->tab_registers[addr] = be16(q + h + 3);
	} else if (fc == MODBUS_FC_WRITE_MULTIPLE_REGISTERS) {
		uint16_t n = be16(q + h + 3);
		if (len < h + 6 + 2 * n || addr + n > CL_HR_COUNT || q[h + 5] != 2 * n)
			return;
		for (uint16_t i = 0; i < n; i++)
			srv.map->tab_registers[addr + i] = be16(q + h + 6 + 2 * i);
	} else {
		return;
	}
	sim_hr_written(s, srv.map->tab_registers, now);
	sim_fill_inputs(s, now, srv.map->tab_input_registers, srv.map->tab_input_bits);
}

static void serve(struct sim *s, int i)
{
	uint8_t q[MODBUS_TCP_MAX_ADU_LENGTH];
	modbus_set_socket(srv.ctx, srv.clients[i]);
	int len = modbus_receive(srv.ctx, q);
	if (len == 0)
		return; /* a request for another unit id: ignored, as libmodbus does */
	if (len < 0) {
		drop_client(i);
		return;
	}
	pthread_mutex_lock(&s->lock);
	double now = sim_now(s);
	refresh(s, now);
	pre_apply_write(s, q, len, now);
	int r = modbus_reply(srv.ctx, q, len, srv.map);
	for (int c = 0; c < CL_COIL_COUNT; c++)
		if ((srv.map->tab_bits[c] != 0) != (s->coils[c] != 0))
			sim_coil(s, c, srv.map->tab_bits[c] != 0, now);
	pthread_mutex_unlock(&s->lock);
	if (r < 0)
		drop_client(i);
}

static void accept_client(struct sim *s)
{
	int fd = accept(srv.listen_fd, NULL, NULL);
	if (fd < 0)
		return;
	pthread_mutex_lock(&s->lock);
	bool refused = sim_now(s) < s->faults.drop_modbus_until;
	pthread_mutex_unlock(&s->lock);
	if (refused || srv.n_clients >= MAX_CLIENTS) {
		close(fd);
		return;
	}
	/* libmodbus' server leaves Nagle on: replies would wait for the client's delayed ACK (tens of ms) */
	int one = 1;
	setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
	srv.clients[srv.n_clients++] = fd;
}

static void ctl_accept(void)
{
	int fd = accept(srv.ctl_fd, NULL, NULL);
	if (fd < 0)
		return;
	if (srv.n_ctl >= MAX_CLIENTS) {
		close(fd);
		return;
	}
	srv.ctl_len[srv.n_ctl] = 0;
	srv.ctl_clients[srv.n_ctl++] = fd;
}

static void ctl_drop(int i)
{
	close(srv.ctl_clients[i]);
	srv.n_ctl--;
	srv.ctl_clients[i] = srv.ctl_clients[srv.n_ctl];
	memcpy(srv.ctl_buf[i], srv.ctl_buf[srv.n_ctl], srv.ctl_len[srv.n_ctl]);
	srv.ctl_len[i] = srv.ctl_len[srv.n_ctl];
}

static void ctl_read(struct sim *s, int i)
{
	char *buf = srv.ctl_buf[i];
	ssize_t n = read(srv.ctl_clients[i], buf + srv.ctl_len[i], sizeof srv.ctl_buf[i] - 1 - srv.ctl_len[i]);
	if (n <= 0) {
		ctl_drop(i);
		return;
	}
	srv.ctl_len[i] += (size_t)n;
	buf[srv.ctl_len[i]] = 0;
	char *nl;
	while ((nl = strchr(buf, '\n'))) {
		*nl = 0;
		char reply[512];
		sim_control(s, buf, reply, sizeof reply);
		if (write(srv.ctl_clients[i], reply, strlen(reply)) < 0) {
			ctl_drop(i);
			return;
		}
		size_t rest = srv.ctl_len[i] - (size_t)(nl + 1 - buf);
		memmove(buf, nl + 1, rest + 1);
		srv.ctl_len[i] = rest;
	}
	if (srv.ctl_len[i] >= sizeof srv.ctl_buf[i] - 1) {
		const char *msg = "error line too long\n";
		if (write(srv.ctl_clients[i], msg, strlen(msg)) < 0) {
		}
		ctl_drop(i);
	}
}

static void *loop(void *arg)
{
	struct sim *s = arg;
	while (!atomic_load(&s->quit)) {
		fd_set rd;
		FD_ZERO(&rd);
		int maxfd = srv.listen_fd;
		FD_SET(srv.listen_fd, &rd);
		if (srv.ctl_fd >= 0) {
			FD_SET(srv.ctl_fd, &rd);
			maxfd = srv.ctl_fd > maxfd ? srv.ctl_fd : maxfd;
		}
		for (int i = 0; i < srv.n_clients; i++) {
			FD_SET(srv.clients[i], &rd);
			maxfd = srv.clients[i] > maxfd ? srv.clients[i] : maxfd;
		}
		for (int i = 0; i < srv.n_ctl; i++) {
			FD_SET(srv.ctl_clients[i], &rd);
			maxfd = srv.ctl_clients[i] > maxfd ? srv.ctl_clients[i] : maxfd;
		}
		/* a CAN position stream runs at 1 kHz while a sweep is the motion */
		struct timeval tv = { 0, s->can_fd >= 0 && s->mo.code == CL_CMD_SWEEP ? 1000 : TICK_US };
		int n = select(maxfd + 1, &rd, NULL, NULL, &tv);
		if (n < 0 && errno != EINTR) {
			cl_err("cellsim: select: %s", strerror(errno));
			break;
		}
		pthread_mutex_lock(&s->lock);
		sim_update(s, sim_now(s));
		sim_can_send(s, sim_now(s));
		int drop = s->faults.drop_modbus_now;
		s->faults.drop_modbus_now = 0;
		pthread_mutex_unlock(&s->lock);
		if (drop) {
			cl_warn("cellsim: dropping %d Modbus connection(s) (fault switch)", srv.n_clients);
			drop_all_clients();
			continue;
		}
		if (atomic_exchange(&s->camera_stop_request, 0))
			camera_stop(s);
		if (n <= 0)
			continue;
		if (FD_ISSET(srv.listen_fd, &rd))
			accept_client(s);
		if (srv.ctl_fd >= 0 && FD_ISSET(srv.ctl_fd, &rd))
			ctl_accept();
		for (int i = srv.n_clients - 1; i >= 0; i--)
			if (i < srv.n_clients && FD_ISSET(srv.clients[i], &rd))
				serve(s, i);
		for (int i = srv.n_ctl - 1; i >= 0; i--)
			if (i < srv.n_ctl && FD_ISSET(srv.ctl_clients[i], &rd))
				ctl_read(s, i);
	}
	return NULL;
}

static int control_listen(const char *path)
{
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	if (strlen(path) >= sizeof a.sun_path)
		return cl_errorf(-CL_EINVAL, "control socket path too long: %s", path);
	strcpy(a.sun_path, path);
	unlink(path);
	int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
	if (fd < 0)
		return cl_errorf(-errno, "control socket: %s", strerror(errno));
	if (bind(fd, (struct sockaddr *)&a, sizeof a) < 0 || listen(fd, 4) < 0) {
		int e = errno;
		close(fd);
		return cl_errorf(-e, "control socket %s: %s", path, strerror(e));
	}
	return fd;
}

int modbus_server_start(struct sim *s, int port, int *bound_port)
{
	srv.sim = s;
	srv.ctx = modbus_new_tcp("127.0.0.1", port);
	if (!srv.ctx)
		return cl_errorf(-CL_EIO, "modbus_new_tcp: %s", modbus_strerror(errno));
	/* a client that sends half a request must not hold the server (and so the simulation) up for long */
	modbus_set_byte_timeout(srv.ctx, 0, 100000);
	modbus_set_indication_timeout(srv.ctx, 0, 100000);
	srv.map = modbus_mapping_new_start_address(0, CL_COIL_COUNT, 0, CL_DI_COUNT, 0, CL_HR_COUNT, 0, CL_IR_COUNT);
	if (!srv.map)
		return cl_errorf(-ENOMEM, "modbus mapping: %s", modbus_strerror(errno));
	/* a TCP server answers any unit id it is asked (unit ids route through gateways, docs/modbus.md) */
	srv.listen_fd = modbus_tcp_listen(srv.ctx, 4);
	if (srv.listen_fd < 0)
		return cl_errorf(-CL_EIO, "Modbus server on 127.0.0.1:%d: %s", port, modbus_strerror(errno));
	struct sockaddr_in a;
	socklen_t al = sizeof a;
	if (getsockname(srv.listen_fd, (struct sockaddr *)&a, &al) < 0)
		return cl_errorf(-errno, "getsockname: %s", strerror(errno));
	*bound_port = ntohs(a.sin_port);
	if (s->cfg.control_path[0]) {
		int fd = control_listen(s->cfg.control_path);
		if (fd < 0)
			return fd;
		srv.ctl_fd = fd;
	}
	pthread_mutex_lock(&s->lock);
	refresh(s, sim_now(s));
	pthread_mutex_unlock(&s->lock);
	if (pthread_create(&srv.thread, NULL, loop, s) != 0)
		return cl_errorf(-CL_EIO, "cellsim: cannot start the Modbus thread");
	srv.running = 1;
	return 0;
}

void modbus_server_stop(void)
{
	if (srv.running) {
		atomic_store(&srv.sim->quit, 1);
		pthread_join(srv.thread, NULL);
		srv.running = 0;
	}
	drop_all_clients();
	while (srv.n_ctl)
		ctl_drop(srv.n_ctl - 1);
	if (srv.ctl_fd >= 0) {
		close(srv.ctl_fd);
		unlink(srv.sim->cfg.control_path);
	}
	if (srv.listen_fd >= 0)
		close(srv.listen_fd);
	if (srv.map)
		modbus_mapping_free(srv.map);
	if (srv.ctx)
		modbus_free(srv.ctx);
	srv.ctx = NULL;
	srv.map = NULL;
	srv.listen_fd = srv.ctl_fd = -1;
}
