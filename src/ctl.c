/* The control socket's protocol, server and client (include/clampless/ctl.h, docs/ctl.md). */
#include "clampless/ctl.h"

#include "clampless/error.h"
#include "clampless/journal.h"
#include "clampless/log.h"

#include <errno.h>
#include <fcntl.h>
#include <grp.h>
#include <limits.h>
#include <poll.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#define MAX_REPLY_LINE (16u << 20) /* a reply line longer than this is not ours */
#define MAX_BINARY ((size_t)1 << 30)

static int64_t mono_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* ---- requests ---- */

/* Nesting depth of JSON text, strings skipped; stops counting once past `limit`. */
static int json_depth(const char *s, size_t len, int limit)
{
	int depth = 0, max = 0;
	bool in_str = false, esc = false;
	for (size_t i = 0; i < len && max <= limit; i++) {
		char c = s[i];
		if (in_str) {
			if (esc)
				esc = false;
			else if (c == '\\')
				esc = true;
			else if (c == '"')
				in_str = false;
		} else if (c == '"') {
			in_str = true;
		} else if (c == '[' || c == '{') {
			if (++depth > max)
				max = depth;
		} else if (c == ']' || c == '}') {
			depth--;
		}
	}
	return max;
}

static int req_fail(cl_ctl_req *req, const char *code, int rc, const char *fmt, ...)
	__attribute__((format(printf, 4, 5)));
static int req_fail(cl_ctl_req *req, const char *code, int rc, const char *fmt, ...)
{
	char msg[512];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(msg, sizeof msg, fmt, ap);
	va_end(ap);
	req->err_code = code;
	return cl_errorf(rc, "%s", msg);
}

int cl_ctl_request_parse(const char *line, size_t len, const char *const *commands, cl_ctl_req *req)
{
	if (!req)
		return cl_errorf(-CL_EINVAL, "ctl: no request");
	memset(req, 0, sizeof *req);
	if (!line)
		return req_fail(req, CL_CTL_ERR_BAD_JSON, -CL_EINVAL, "empty request");
	if (len && line[len - 1] == '\r')
		len--;
	if (len > CL_CTL_MAX_LINE)
		return req_fail(req, CL_CTL_ERR_TOO_LONG, -CL_ERANGE, "request of %zu bytes; at most %d", len,
				CL_CTL_MAX_LINE);
	if (json_depth(line, len, CL_CTL_MAX_DEPTH) > CL_CTL_MAX_DEPTH)
		return req_fail(req, CL_CTL_ERR_TOO_DEEP, -CL_ERANGE, "request nested deeper than %d", CL_CTL_MAX_DEPTH);
	json_error_t jerr;
	req->root = json_loadb(line, len, JSON_REJECT_DUPLICATES, &jerr);
	if (!req->root)
		return req_fail(req, CL_CTL_ERR_BAD_JSON, -CL_EFORMAT, "not JSON: %s at column %d", jerr.text, jerr.column);
	if (!json_is_object(req->root))
		return req_fail(req, CL_CTL_ERR_BAD_JSON, -CL_EFORMAT, "a request is a JSON object");
	req->id = json_object_get(req->root, "id");
	json_t *v = json_object_get(req->root, "v");
	if (!v)
		return req_fail(req, CL_CTL_ERR_BAD_VERSION, -CL_EPROTO, "no \"v\": the protocol version %d is expected",
				CL_CTL_VERSION);
	if (!json_is_integer(v) || json_integer_value(v) != CL_CTL_VERSION)
		return req_fail(req, CL_CTL_ERR_BAD_VERSION, -CL_EPROTO, "\"v\": protocol version %d is spoken here",
				CL_CTL_VERSION);
	json_t *cmd = json_object_get(req->root, "cmd");
	if (!cmd)
		return req_fail(req, CL_CTL_ERR_BAD_JSON, -CL_EFORMAT, "no \"cmd\"");
	if (!json_is_string(cmd))
		return req_fail(req, CL_CTL_ERR_BAD_JSON, -CL_EFORMAT, "\"cmd\": expected a string");
	const char *name = json_string_value(cmd);
	if (commands) {
		bool known = false;
		for (size_t i = 0; commands[i] && !known; i++)
			known = !strcmp(commands[i], name);
		if (!known)
			return req_fail(req, CL_CTL_ERR_UNKNOWN, -CL_ENOTFOUND, "unknown command \"%.64s\"", name);
	}
	req->cmd = name;
	json_t *args = json_object_get(req->root, "args");
	if (args && !json_is_object(args))
		return req_fail(req, CL_CTL_ERR_BAD_ARGS, -CL_EINVAL, "\"args\": expected an object");
	if (!args) {
		args = json_object();
		if (!args || json_object_set_new(req->root, "args", args) < 0)
			return req_fail(req, CL_CTL_ERR_FAILED, -ENOMEM, "out of memory");
	}
	req->args = args;
	static const char *const top[] = { "v", "id", "cmd", "args", NULL };
	const char *key;
	json_t *val;
	json_object_foreach(req->root, key, val) {
		bool ok = false;
		for (int i = 0; top[i] && !ok; i++)
			ok = !strcmp(top[i], key);
		if (!ok)
			return req_fail(req, CL_CTL_ERR_BAD_JSON, -CL_EFORMAT, "unknown member \"%.64s\" (args go in \"args\")",
					key);
	}
	return 0;
}

void cl_ctl_request_finish(cl_ctl_req *req)
{
	if (!req)
		return;
	json_decref(req->root);
	memset(req, 0, sizeof *req);
}

static json_t *arg(const cl_ctl_req *req, const char *key)
{
	return req && req->args ? json_object_get(req->args, key) : NULL;
}

int cl_ctl_arg_bool(const cl_ctl_req *req, const char *key, bool def, bool *out)
{
	json_t *v = arg(req, key);
	if (!v) {
		*out = def;
		return 0;
	}
	if (!json_is_boolean(v))
		return cl_errorf(-CL_EINVAL, "args.%s: expected true or false", key);
	*out = json_is_true(v);
	return 0;
}

int cl_ctl_arg_int(const cl_ctl_req *req, const char *key, long long def, long long min, long long max,
		   long long *out)
{
	json_t *v = arg(req, key);
	if (!v) {
		*out = def;
		return 0;
	}
	if (!json_is_integer(v))
		return cl_errorf(-CL_EINVAL, "args.%s: expected an integer in [%lld, %lld]", key, min, max);
	long long x = json_integer_value(v);
	if (x < min || x > max)
		return cl_errorf(-CL_EINVAL, "args.%s: %lld is outside [%lld, %lld]", key, x, min, max);
	*out = x;
	return 0;
}

int cl_ctl_arg_string(const cl_ctl_req *req, const char *key, const char *def, const char **out)
{
	json_t *v = arg(req, key);
	if (!v) {
		*out = def;
		return 0;
	}
	if (!json_is_string(v))
		return cl_errorf(-CL_EINVAL, "args.%s: expected a string", key);
	*out = json_string_value(v);
	return 0;
}

int cl_ctl_args_check(const cl_ctl_req *req, const char *const *known)
{
	if (!req || !req->args)
		return 0;
	const char *key;
	json_t *val;
	json_object_foreach(req->args, key, val) {
		bool ok = false;
		for (int i = 0; known && known[i] && !ok; i++)
			ok = !strcmp(known[i], key);
		if (!ok)
			return cl_errorf(-CL_EINVAL, "args.%.64s: unknown argument for \"%s\"", key, req->cmd ? req->cmd : "?");
	}
	return 0;
}

/* ---- replies ---- */

static char *dump_line(json_t *root, size_t *len)
{
	char *s = root ? json_dumps(root, JSON_COMPACT | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10)) : NULL;
	json_decref(root);
	if (!s)
		return NULL;
	size_t n = strlen(s);
	char *line = realloc(s, n + 2);
	if (!line) {
		free(s);
		return NULL;
	}
	line[n] = '\n';
	line[n + 1] = 0;
	if (len)
		*len = n + 1;
	return line;
}

char *cl_ctl_reply_ok(const json_t *id, json_t *result, size_t binary_len, size_t *len)
{
	json_t *root = json_object();
	if (!root) {
		json_decref(result);
		return NULL;
	}
	json_object_set_new(root, "v", json_integer(CL_CTL_VERSION));
	if (id)
		json_object_set(root, "id", (json_t *)id);
	json_object_set_new(root, "ok", json_true());
	json_object_set_new(root, "result", result ? result : json_object());
	if (binary_len)
		json_object_set_new(root, "binary", json_integer((json_int_t)binary_len));
	return dump_line(root, len);
}

char *cl_ctl_reply_error(const json_t *id, const char *code, const char *message, size_t *len)
{
	json_t *root = json_object();
	if (!root)
		return NULL;
	json_object_set_new(root, "v", json_integer(CL_CTL_VERSION));
	if (id)
		json_object_set(root, "id", (json_t *)id);
	json_object_set_new(root, "ok", json_false());
	json_t *e = json_object();
	json_object_set_new(e, "code", json_string(code ? code : CL_CTL_ERR_FAILED));
	/* json_string refuses invalid UTF-8: a message quoting a client's bytes must still go out */
	json_t *m = json_string(message ? message : "");
	json_object_set_new(e, "message", m ? m : json_string("(message not UTF-8)"));
	json_object_set_new(root, "error", e);
	return dump_line(root, len);
}

/* ---- server ---- */

struct conn {
	uint64_t id;
	int fd;
	bool dead;      /* closed; unlinked and freed outside dispatch */
	bool deferred;  /* a request waits for its answer: read no further requests */
	bool discarding; /* the rest of a too-long line is being skipped */
	bool eof;        /* the client shut its side: answer what it asked, then close */
	cl_ctl_peer peer;
	char in[CL_CTL_MAX_LINE + 2];
	size_t in_len;
	uint8_t *out;
	size_t out_off, out_len, out_cap;
	int64_t progress_ns; /* last time output went out (or the queue became non-empty) */
	uint32_t events;     /* what the loop watches now */
	struct conn *next;
};

struct cl_ctl_server {
	cl_evloop *loop;
	int fd;
	int timer;
	char path[sizeof(((struct sockaddr_un *)0)->sun_path)];
	cl_ctl_server_params p;
	cl_ctl_handler_fn fn;
	void *user;
	struct conn *conns;
	uint64_t next_id;
	cl_ctl_server_stats st;
	int dispatching; /* >0 while inside conn processing: freeing is deferred to reap() */
};

void cl_ctl_server_params_default(cl_ctl_server_params *p)
{
	memset(p, 0, sizeof *p);
	p->path = CL_CTL_DEFAULT_SOCKET;
	p->mode = 0660;
	p->max_clients = 16;
	p->max_out_bytes = (size_t)64 << 20;
	p->stall_ms = 10000;
}

static struct conn *find_conn(cl_ctl_server *s, uint64_t id)
{
	for (struct conn *c = s->conns; c; c = c->next)
		if (c->id == id && !c->dead)
			return c;
	return NULL;
}

static void conn_kill(cl_ctl_server *s, struct conn *c)
{
	if (c->dead)
		return;
	cl_evloop_del_fd(s->loop, c->fd);
	close(c->fd);
	c->fd = -1;
	c->dead = true;
	free(c->out);
	c->out = NULL;
	c->out_len = c->out_off = c->out_cap = 0;
	s->st.clients--;
}

static void reap(cl_ctl_server *s)
{
	if (s->dispatching)
		return;
	struct conn **pp = &s->conns;
	while (*pp) {
		struct conn *c = *pp;
		if (c->dead) {
			*pp = c->next;
			free(c);
		} else {
			pp = &c->next;
		}
	}
}

static void conn_watch(cl_ctl_server *s, struct conn *c)
{
	if (c->dead)
		return;
	if (c->eof && !c->deferred && c->out_len == c->out_off) {
		conn_kill(s, c); /* all answered */
		return;
	}
	uint32_t ev = 0;
	if (!c->deferred && !c->eof)
		ev |= EPOLLIN | EPOLLRDHUP;
	if (c->out_len > c->out_off)
		ev |= EPOLLOUT;
	if (ev != c->events && cl_evloop_mod_fd(s->loop, c->fd, ev) == 0)
		c->events = ev;
}

/* Write what the socket takes now. 0, or -1 when the client went away (killed). */
static int conn_flush(cl_ctl_server *s, struct conn *c)
{
	while (c->out_off < c->out_len) {
		ssize_t n = send(c->fd, c->out + c->out_off, c->out_len - c->out_off, MSG_NOSIGNAL | MSG_DONTWAIT);
		if (n > 0) {
			c->out_off += (size_t)n;
			c->progress_ns = mono_ns();
			continue;
		}
		if (n < 0 && errno == EINTR)
			continue;
		if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK))
			break;
		conn_kill(s, c); /* EPIPE, ECONNRESET: vanished mid-reply */
		return -1;
	}
	if (c->out_off == c->out_len) {
		c->out_off = c->out_len = 0;
		if (c->out_cap > (1u << 20)) { /* do not keep a big frame's buffer for an idle client */
			free(c->out);
			c->out = NULL;
			c->out_cap = 0;
		}
	}
	conn_watch(s, c);
	return 0;
}

static int conn_queue(cl_ctl_server *s, struct conn *c, const void *a, size_t na, const void *b, size_t nb)
{
	size_t pending = c->out_len - c->out_off;
	if (pending + na + nb > s->p.max_out_bytes) {
		cl_warn("ctl: client %llu (pid %d) dropped: %zu bytes of replies not read (limit %zu)",
			(unsigned long long)c->id, (int)c->peer.pid, pending + na + nb, s->p.max_out_bytes);
		s->st.dropped_full++;
		conn_kill(s, c);
		return cl_errorf(-CL_EFULL, "ctl: client's output queue over its limit: dropped");
	}
	if (c->out_off > 0 && c->out_len + na + nb > c->out_cap) { /* compact before growing */
		memmove(c->out, c->out + c->out_off, pending);
		c->out_len = pending;
		c->out_off = 0;
	}
	if (c->out_len + na + nb > c->out_cap) {
		size_t cap = c->out_cap ? c->out_cap : 4096;
		while (cap < c->out_len + na + nb)
			cap *= 2;
		uint8_t *p = realloc(c->out, cap);
		if (!p) {
			conn_kill(s, c);
			return cl_errorf(-ENOMEM, "ctl: out of memory for a reply");
		}
		c->out = p;
		c->out_cap = cap;
	}
	if (pending == 0)
		c->progress_ns = mono_ns();
	if (na)
		memcpy(c->out + c->out_len, a, na);
	c->out_len += na;
	if (nb)
		memcpy(c->out + c->out_len, b, nb);
	c->out_len += nb;
	return conn_flush(s, c) < 0 ? -ENOTCONN : 0;
}

static void conn_answered(cl_ctl_server *s, struct conn *c);

int cl_ctl_send_ok(cl_ctl_server *s, uint64_t conn, const json_t *id, json_t *result, const void *bin, size_t bin_len)
{
	struct conn *c = s ? find_conn(s, conn) : NULL;
	if (!c) {
		json_decref(result);
		return cl_errorf(-ENOTCONN, "ctl: client %llu is gone", (unsigned long long)conn);
	}
	size_t len;
	char *line = cl_ctl_reply_ok(id, result, bin ? bin_len : 0, &len);
	if (!line)
		return cl_errorf(-ENOMEM, "ctl: out of memory for a reply");
	int rc = conn_queue(s, c, line, len, bin, bin ? bin_len : 0);
	free(line);
	if (rc == 0)
		conn_answered(s, c);
	return rc;
}

int cl_ctl_send_error(cl_ctl_server *s, uint64_t conn, const json_t *id, const char *code, const char *fmt, ...)
{
	struct conn *c = s ? find_conn(s, conn) : NULL;
	if (!c)
		return cl_errorf(-ENOTCONN, "ctl: client %llu is gone", (unsigned long long)conn);
	char msg[1024];
	va_list ap;
	va_start(ap, fmt);
	vsnprintf(msg, sizeof msg, fmt, ap);
	va_end(ap);
	size_t len;
	char *line = cl_ctl_reply_error(id, code, msg, &len);
	if (!line)
		return cl_errorf(-ENOMEM, "ctl: out of memory for a reply");
	s->st.errors++;
	int rc = conn_queue(s, c, line, len, NULL, 0);
	free(line);
	if (rc == 0)
		conn_answered(s, c);
	return rc;
}

static void handle_line(cl_ctl_server *s, struct conn *c, const char *line, size_t len)
{
	cl_ctl_req req;
	s->st.requests++;
	c->deferred = true; /* until answered: a send inside the handler clears it */
	if (cl_ctl_request_parse(line, len, s->p.commands, &req) < 0) {
		char msg[512];
		snprintf(msg, sizeof msg, "%s", cl_err_msg());
		cl_ctl_send_error(s, c->id, req.id, req.err_code, "%s", msg);
		cl_ctl_request_finish(&req);
		return;
	}
	uint64_t id = c->id;
	int rc = s->fn ? s->fn(s, id, &c->peer, &req, s->user) : 0;
	if (rc <= 0 && find_conn(s, id) && c->deferred) /* the handler forgot to answer */
		cl_ctl_send_error(s, id, req.id, CL_CTL_ERR_FAILED, "%s: no answer", req.cmd);
	cl_ctl_request_finish(&req);
}

/* Handle the complete lines in the input buffer, as long as the previous one is answered. */
static void conn_process(cl_ctl_server *s, struct conn *c)
{
	size_t start = 0;
	while (!c->dead && !c->deferred && start < c->in_len) {
		char *nl = memchr(c->in + start, '\n', c->in_len - start);
		if (!nl)
			break;
		size_t len = (size_t)(nl - (c->in + start));
		if (c->discarding) {
			c->discarding = false; /* the end of the too-long line: the next one is heard again */
		} else if (len > 0 && !(len == 1 && c->in[start] == '\r')) {
			handle_line(s, c, c->in + start, len);
		}
		start += len + 1;
	}
	if (c->dead)
		return;
	memmove(c->in, c->in + start, c->in_len - start);
	c->in_len -= start;
	if (!c->deferred && c->in_len > CL_CTL_MAX_LINE) { /* no newline within the limit */
		if (!c->discarding) {
			s->st.requests++;
			cl_ctl_send_error(s, c->id, NULL, CL_CTL_ERR_TOO_LONG,
					  "request line longer than %d bytes; skipped up to its newline", CL_CTL_MAX_LINE);
		}
		c->discarding = true;
		c->in_len = 0;
	}
}

static void conn_answered(cl_ctl_server *s, struct conn *c)
{
	if (!c->deferred)
		return;
	c->deferred = false;
	if (s->dispatching == 0) {
		/* a deferred answer from outside the fd callback: go on with requests already buffered */
		s->dispatching++;
		conn_process(s, c);
		s->dispatching--;
		reap(s);
	}
	conn_watch(s, c);
}

static void on_conn(cl_evloop *loop, int fd, uint32_t events, void *user)
{
	(void)loop;
	cl_ctl_server *s = user;
	struct conn *c = NULL;
	for (struct conn *x = s->conns; x; x = x->next)
		if (x->fd == fd && !x->dead)
			c = x;
	if (!c)
		return;
	s->dispatching++;
	if (events & EPOLLOUT)
		conn_flush(s, c);
	if (!c->dead && (events & EPOLLIN) && !c->deferred) {
		/* bounded work per wake-up so one chatty client cannot starve the loop */
		for (int rounds = 0; rounds < 16 && !c->dead && !c->deferred; rounds++) {
			size_t room = sizeof c->in - c->in_len;
			ssize_t n = recv(c->fd, c->in + c->in_len, room, MSG_DONTWAIT);
			if (n > 0) {
				c->in_len += (size_t)n;
				conn_process(s, c);
				continue;
			}
			if (n < 0 && errno == EINTR)
				continue;
			if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK))
				break;
			if (n == 0) { /* shut its side (or gone: the next write tells) */
				c->eof = true;
				break;
			}
			conn_kill(s, c); /* an error: the client is gone, what it had coming goes with it */
			break;
		}
	}
	if (!c->dead && (events & (EPOLLHUP | EPOLLERR)))
		conn_kill(s, c);
	else if (!c->dead && (events & EPOLLRDHUP) && !(events & EPOLLIN))
		c->eof = true;
	if (!c->dead)
		conn_watch(s, c);
	s->dispatching--;
	reap(s);
}

static void on_accept(cl_evloop *loop, int fd, uint32_t events, void *user)
{
	(void)events;
	cl_ctl_server *s = user;
	for (int i = 0; i < 16; i++) {
		int cfd = accept4(fd, NULL, NULL, SOCK_NONBLOCK | SOCK_CLOEXEC);
		if (cfd < 0) {
			if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)
				cl_warn("ctl: accept: %s", strerror(errno));
			return;
		}
		if (s->st.clients >= s->p.max_clients) {
			size_t len;
			char *line = cl_ctl_reply_error(NULL, CL_CTL_ERR_BUSY, "too many clients", &len);
			if (line && send(cfd, line, len, MSG_NOSIGNAL | MSG_DONTWAIT) < 0) {
				/* nothing to do: the connection closes anyway */
			}
			free(line);
			close(cfd);
			s->st.refused++;
			continue;
		}
		struct conn *c = calloc(1, sizeof *c);
		if (!c) {
			close(cfd);
			continue;
		}
		c->fd = cfd;
		c->id = ++s->next_id;
		struct ucred cr;
		socklen_t crl = sizeof cr;
		if (getsockopt(cfd, SOL_SOCKET, SO_PEERCRED, &cr, &crl) == 0) {
			c->peer.pid = cr.pid;
			c->peer.uid = cr.uid;
			c->peer.gid = cr.gid;
		}
		c->events = EPOLLIN | EPOLLRDHUP;
		if (cl_evloop_add_fd(loop, cfd, c->events, on_conn, s) < 0) {
			cl_warn("ctl: %s", cl_err_msg());
			close(cfd);
			free(c);
			continue;
		}
		c->next = s->conns;
		s->conns = c;
		s->st.accepted++;
		s->st.clients++;
	}
}

static void on_timer(cl_evloop *loop, uint64_t n, void *user)
{
	(void)loop;
	(void)n;
	cl_ctl_server *s = user;
	int64_t now = mono_ns();
	for (struct conn *c = s->conns; c; c = c->next) {
		if (c->dead || c->out_len == c->out_off)
			continue;
		if ((now - c->progress_ns) / 1000000 >= s->p.stall_ms) {
			cl_warn("ctl: client %llu (pid %d) dropped: took none of its %zu pending bytes for %d ms",
				(unsigned long long)c->id, (int)c->peer.pid, c->out_len - c->out_off, s->p.stall_ms);
			s->st.dropped_stall++;
			conn_kill(s, c);
		}
	}
	reap(s);
}

static int prepare_path(const char *path)
{
	struct stat sb;
	if (lstat(path, &sb) == 0) {
		if (!S_ISSOCK(sb.st_mode))
			return cl_errorf(-EEXIST, "%s: exists and is not a socket; not touching it", path);
		/* a socket file: live (another daemon) or stale (a dead one)? */
		int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
		if (fd < 0)
			return cl_errorf(-errno, "socket: %s", strerror(errno));
		struct sockaddr_un a = { .sun_family = AF_UNIX };
		memcpy(a.sun_path, path, strlen(path) + 1);
		int live = connect(fd, (struct sockaddr *)&a, sizeof a) == 0;
		close(fd);
		if (live)
			return cl_errorf(-EADDRINUSE, "%s: another process serves this socket (a second daemon?)", path);
		if (unlink(path) < 0)
			return cl_errorf(-errno, "%s: cannot remove the stale socket: %s", path, strerror(errno));
		return 0;
	}
	/* create the folder (one level: /run/clampless) when missing */
	char dir[sizeof(((struct sockaddr_un *)0)->sun_path)];
	snprintf(dir, sizeof dir, "%s", path);
	char *slash = strrchr(dir, '/');
	if (slash && slash != dir) {
		*slash = 0;
		if (mkdir(dir, 0755) < 0 && errno != EEXIST)
			return cl_errorf(-errno, "%s: cannot create the socket's folder: %s", dir, strerror(errno));
	}
	return 0;
}

int cl_ctl_server_create(cl_evloop *loop, const cl_ctl_server_params *p, cl_ctl_handler_fn fn, void *user,
			 cl_ctl_server **out)
{
	if (!loop || !out)
		return cl_errorf(-CL_EINVAL, "ctl: no loop or output");
	cl_ctl_server_params def;
	cl_ctl_server_params_default(&def);
	if (!p)
		p = &def;
	const char *path = p->path && p->path[0] ? p->path : CL_CTL_DEFAULT_SOCKET;
	struct sockaddr_un addr = { .sun_family = AF_UNIX };
	if (strlen(path) >= sizeof addr.sun_path)
		return cl_errorf(-ENAMETOOLONG, "%s: socket path longer than %zu bytes", path, sizeof addr.sun_path - 1);
	memcpy(addr.sun_path, path, strlen(path) + 1);
	gid_t gid = (gid_t)-1;
	if (p->group && p->group[0]) {
		struct group gr, *res = NULL;
		char buf[4096];
		if (getgrnam_r(p->group, &gr, buf, sizeof buf, &res) != 0 || !res)
			return cl_errorf(-CL_ENOTFOUND, "ctl socket group \"%s\": no such group", p->group);
		gid = gr.gr_gid;
	}
	int rc = prepare_path(path);
	if (rc < 0)
		return rc;
	cl_ctl_server *s = calloc(1, sizeof *s);
	if (!s)
		return cl_errorf(-ENOMEM, "ctl: out of memory");
	s->p = *p;
	if (!s->p.mode)
		s->p.mode = def.mode;
	if (!s->p.max_clients)
		s->p.max_clients = def.max_clients;
	if (!s->p.max_out_bytes)
		s->p.max_out_bytes = def.max_out_bytes;
	if (s->p.stall_ms <= 0)
		s->p.stall_ms = def.stall_ms;
	snprintf(s->path, sizeof s->path, "%s", path);
	s->p.path = s->path;
	s->loop = loop;
	s->fn = fn;
	s->user = user;
	s->timer = -1;
	s->fd = socket(AF_UNIX, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
	if (s->fd < 0) {
		rc = cl_errorf(-errno, "socket: %s", strerror(errno));
		goto err_free;
	}
	if (bind(s->fd, (struct sockaddr *)&addr, sizeof addr) < 0) {
		rc = cl_errorf(-errno, "%s: bind: %s", path, strerror(errno));
		goto err_close;
	}
	/* permissions before listen(): nobody can connect in between */
	if (chmod(path, s->p.mode & 0777) < 0) {
		rc = cl_errorf(-errno, "%s: chmod %o: %s", path, s->p.mode & 0777, strerror(errno));
		goto err_unlink;
	}
	if (gid != (gid_t)-1 && chown(path, (uid_t)-1, gid) < 0) {
		rc = cl_errorf(-errno, "%s: chown to group %s: %s", path, p->group, strerror(errno));
		goto err_unlink;
	}
	if (listen(s->fd, 16) < 0) {
		rc = cl_errorf(-errno, "%s: listen: %s", path, strerror(errno));
		goto err_unlink;
	}
	if ((rc = cl_evloop_add_fd(loop, s->fd, EPOLLIN, on_accept, s)) < 0)
		goto err_unlink;
	int period = s->p.stall_ms < 1000 ? (s->p.stall_ms + 3) / 4 : 250;
	if ((s->timer = cl_evloop_add_timer(loop, (uint32_t)(period > 0 ? period : 1), on_timer, s)) < 0) {
		rc = s->timer;
		cl_evloop_del_fd(loop, s->fd);
		goto err_unlink;
	}
	*out = s;
	return 0;
err_unlink:
	unlink(path);
err_close:
	close(s->fd);
err_free:
	free(s);
	return rc;
}

void cl_ctl_server_destroy(cl_ctl_server *s)
{
	if (!s)
		return;
	for (struct conn *c = s->conns; c; c = c->next)
		conn_kill(s, c);
	s->dispatching = 0;
	reap(s);
	if (s->timer > 0)
		cl_evloop_del_timer(s->loop, s->timer);
	cl_evloop_del_fd(s->loop, s->fd);
	close(s->fd);
	unlink(s->path);
	free(s);
}

void cl_ctl_server_get_stats(const cl_ctl_server *s, cl_ctl_server_stats *out)
{
	if (s)
		*out = s->st;
	else
		memset(out, 0, sizeof *out);
}

/* ---- client ---- */

struct cl_ctl_client {
	int fd;
	char path[sizeof(((struct sockaddr_un *)0)->sun_path)];
	uint64_t next_id;
	char *buf; /* bytes read past the last reply */
	size_t len, cap;
	char err_code[32];
};

static int wait_fd(int fd, short what, int64_t deadline_ns)
{
	for (;;) {
		int64_t left = (deadline_ns - mono_ns()) / 1000000;
		if (left < 0)
			return -CL_ETIMEOUT;
		struct pollfd pf = { .fd = fd, .events = what };
		int n = poll(&pf, 1, left > INT_MAX ? INT_MAX : (int)left + 1);
		if (n > 0)
			return 0;
		if (n == 0)
			continue; /* rechecked against the deadline */
		if (errno != EINTR)
			return -errno;
	}
}

int cl_ctl_connect(const char *path, int timeout_ms, cl_ctl_client **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "ctl: no output");
	if (!path || !path[0])
		path = CL_CTL_DEFAULT_SOCKET;
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	if (strlen(path) >= sizeof a.sun_path)
		return cl_errorf(-ENAMETOOLONG, "%s: socket path too long", path);
	memcpy(a.sun_path, path, strlen(path) + 1);
	cl_ctl_client *c = calloc(1, sizeof *c);
	if (!c)
		return cl_errorf(-ENOMEM, "out of memory");
	snprintf(c->path, sizeof c->path, "%s", path);
	c->fd = socket(AF_UNIX, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
	if (c->fd < 0) {
		int e = errno;
		free(c);
		return cl_errorf(-e, "socket: %s", strerror(e));
	}
	int64_t deadline = mono_ns() + (int64_t)(timeout_ms > 0 ? timeout_ms : 1) * 1000000;
	for (;;) {
		if (connect(c->fd, (struct sockaddr *)&a, sizeof a) == 0)
			break;
		int e = errno;
		if (e == EINTR)
			continue;
		if (e == EAGAIN && mono_ns() < deadline) { /* backlog full: the daemon is busy; try again shortly */
			struct timespec ts = { 0, 10000000 };
			nanosleep(&ts, NULL);
			continue;
		}
		close(c->fd);
		free(c);
		if (e == EAGAIN)
			return cl_errorf(-CL_ETIMEOUT, "%s: the daemon does not accept connections (timed out)", path);
		return cl_errorf(-e, "%s: cannot connect to the daemon: %s", path, strerror(e));
	}
	*out = c;
	return 0;
}

void cl_ctl_close(cl_ctl_client *c)
{
	if (!c)
		return;
	close(c->fd);
	free(c->buf);
	free(c);
}

int cl_ctl_client_fd(const cl_ctl_client *c)
{
	return c ? c->fd : -1;
}

const char *cl_ctl_client_error_code(const cl_ctl_client *c)
{
	return c ? c->err_code : "";
}

static int send_all(cl_ctl_client *c, const void *buf, size_t len, int64_t deadline)
{
	const char *p = buf;
	while (len) {
		ssize_t n = send(c->fd, p, len, MSG_NOSIGNAL | MSG_DONTWAIT);
		if (n > 0) {
			p += n;
			len -= (size_t)n;
			continue;
		}
		if (n < 0 && errno == EINTR)
			continue;
		if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
			int rc = wait_fd(c->fd, POLLOUT, deadline);
			if (rc < 0)
				return cl_errorf(rc, "%s: sending the request: %s", c->path,
						 rc == -CL_ETIMEOUT ? "timed out" : strerror(-rc));
			continue;
		}
		int e = errno;
		return cl_errorf(-e, "%s: the daemon went away: %s", c->path, strerror(e));
	}
	return 0;
}

int cl_ctl_client_send_raw(cl_ctl_client *c, const void *buf, size_t len, int timeout_ms)
{
	if (!c)
		return cl_errorf(-CL_EINVAL, "ctl: no client");
	return send_all(c, buf, len, mono_ns() + (int64_t)timeout_ms * 1000000);
}

/* Make at least `want` bytes available in c->buf, reading with the deadline. */
static int fill(cl_ctl_client *c, size_t want, int64_t deadline)
{
	if (want > c->cap) {
		size_t cap = c->cap ? c->cap : 65536;
		while (cap < want)
			cap *= 2;
		char *p = realloc(c->buf, cap);
		if (!p)
			return cl_errorf(-ENOMEM, "out of memory for a reply of %zu bytes", want);
		c->buf = p;
		c->cap = cap;
	}
	while (c->len < want) {
		ssize_t n = recv(c->fd, c->buf + c->len, c->cap - c->len, MSG_DONTWAIT);
		if (n > 0) {
			c->len += (size_t)n;
			continue;
		}
		if (n == 0)
			return cl_errorf(-ECONNRESET, "%s: the daemon closed the connection", c->path);
		if (errno == EINTR)
			continue;
		if (errno == EAGAIN || errno == EWOULDBLOCK) {
			int rc = wait_fd(c->fd, POLLIN, deadline);
			if (rc < 0)
				return cl_errorf(rc, "%s: no reply: %s", c->path, rc == -CL_ETIMEOUT ? "timed out" : strerror(-rc));
			continue;
		}
		int e = errno;
		return cl_errorf(-e, "%s: reading the reply: %s", c->path, strerror(e));
	}
	return 0;
}

static void consume(cl_ctl_client *c, size_t n)
{
	memmove(c->buf, c->buf + n, c->len - n);
	c->len -= n;
}

static int read_reply(cl_ctl_client *c, int64_t deadline, json_t **reply, void **bin, size_t *bin_len)
{
	if (bin)
		*bin = NULL;
	if (bin_len)
		*bin_len = 0;
	size_t scanned = 0;
	char *nl;
	for (;;) {
		nl = c->len > scanned ? memchr(c->buf + scanned, '\n', c->len - scanned) : NULL;
		if (nl)
			break;
		scanned = c->len;
		if (c->len >= MAX_REPLY_LINE)
			return cl_errorf(-CL_EPROTO, "%s: reply line longer than %u bytes", c->path, MAX_REPLY_LINE);
		int rc = fill(c, c->len + 1, deadline);
		if (rc < 0)
			return rc;
	}
	size_t line_len = (size_t)(nl - c->buf);
	json_error_t jerr;
	json_t *root = json_loadb(c->buf, line_len, 0, &jerr);
	consume(c, line_len + 1);
	if (!root || !json_is_object(root)) {
		json_decref(root);
		return cl_errorf(-CL_EPROTO, "%s: reply is not a JSON object", c->path);
	}
	json_t *v = json_object_get(root, "v");
	if (!json_is_integer(v) || json_integer_value(v) != CL_CTL_VERSION) {
		json_decref(root);
		return cl_errorf(-CL_EPROTO, "%s: reply of another protocol version (%d spoken here)", c->path,
				 CL_CTL_VERSION);
	}
	json_t *b = json_object_get(root, "binary");
	if (b) {
		if (!json_is_integer(b) || json_integer_value(b) <= 0 || (size_t)json_integer_value(b) > MAX_BINARY) {
			json_decref(root);
			return cl_errorf(-CL_EPROTO, "%s: reply with a bad \"binary\" length", c->path);
		}
		size_t n = (size_t)json_integer_value(b);
		int rc = fill(c, n, deadline);
		if (rc < 0) {
			json_decref(root);
			return rc;
		}
		if (bin) {
			void *p = malloc(n);
			if (!p) {
				json_decref(root);
				return cl_errorf(-ENOMEM, "out of memory for %zu bytes", n);
			}
			memcpy(p, c->buf, n);
			*bin = p;
			if (bin_len)
				*bin_len = n;
		}
		consume(c, n);
	}
	*reply = root;
	return 0;
}

int cl_ctl_client_read_reply(cl_ctl_client *c, int timeout_ms, json_t **reply, void **bin, size_t *bin_len)
{
	if (!c || !reply)
		return cl_errorf(-CL_EINVAL, "ctl: no client or output");
	return read_reply(c, mono_ns() + (int64_t)timeout_ms * 1000000, reply, bin, bin_len);
}

int cl_ctl_request(cl_ctl_client *c, const char *cmd, json_t *args, int timeout_ms, json_t **result, void **bin,
		   size_t *bin_len)
{
	if (result)
		*result = NULL;
	if (bin)
		*bin = NULL;
	if (bin_len)
		*bin_len = 0;
	if (!c || !cmd) {
		json_decref(args);
		return cl_errorf(-CL_EINVAL, "ctl: no client or command");
	}
	c->err_code[0] = 0;
	int64_t deadline = mono_ns() + (int64_t)timeout_ms * 1000000;
	uint64_t id = ++c->next_id;
	json_t *req = json_pack("{s:i, s:I, s:s, s:o}", "v", CL_CTL_VERSION, "id", (json_int_t)id, "cmd", cmd, "args",
				args ? args : json_object());
	size_t len;
	char *line = dump_line(req, &len);
	if (!line)
		return cl_errorf(-ENOMEM, "out of memory");
	int rc = send_all(c, line, len, deadline);
	free(line);
	if (rc < 0)
		return rc;
	json_t *reply = NULL;
	void *b = NULL;
	size_t bl = 0;
	for (;;) {
		if ((rc = read_reply(c, deadline, &reply, &b, &bl)) < 0)
			return rc;
		json_t *rid = json_object_get(reply, "id");
		if (json_is_integer(rid) && (uint64_t)json_integer_value(rid) == id)
			break;
		/* an answer to an earlier request we gave up on: skip it */
		json_decref(reply);
		free(b);
		reply = NULL;
		b = NULL;
	}
	json_t *ok = json_object_get(reply, "ok");
	if (!json_is_boolean(ok)) {
		json_decref(reply);
		free(b);
		return cl_errorf(-CL_EPROTO, "%s: reply without \"ok\"", c->path);
	}
	if (!json_is_true(ok)) {
		json_t *e = json_object_get(reply, "error");
		const char *code = json_string_value(json_object_get(e, "code"));
		const char *msg = json_string_value(json_object_get(e, "message"));
		snprintf(c->err_code, sizeof c->err_code, "%s", code ? code : CL_CTL_ERR_FAILED);
		rc = cl_errorf(-CL_EREFUSED, "%s", msg ? msg : "error without a message");
		json_decref(reply);
		free(b);
		return rc;
	}
	if (result) {
		*result = json_incref(json_object_get(reply, "result"));
	}
	json_decref(reply);
	if (bin) {
		*bin = b;
		if (bin_len)
			*bin_len = bl;
	} else {
		free(b);
	}
	return 0;
}

/* ---- the journal ---- */

struct tail {
	json_t **cycles; /* ring of n arrays, one per cycle (the first may hold records before any cycle) */
	int n, head, used;
};

static int tail_fn(json_t *rec, void *user)
{
	struct tail *t = user;
	const char *type = json_string_value(json_object_get(rec, "type"));
	if (t->used == 0 || (type && !strcmp(type, "cycle_begin"))) {
		int slot = (t->head + t->used) % t->n;
		if (t->used == t->n) { /* full: the oldest cycle goes */
			slot = t->head;
			t->head = (t->head + 1) % t->n;
			json_decref(t->cycles[slot]);
		} else {
			t->used++;
		}
		t->cycles[slot] = json_array();
	}
	int last = (t->head + t->used - 1) % t->n;
	json_array_append(t->cycles[last], rec);
	return 0;
}

json_t *cl_ctl_journal_tail(const char *path, int n_cycles, uint32_t *torn)
{
	if (n_cycles < 1)
		n_cycles = 1;
	if (n_cycles > 10000)
		n_cycles = 10000;
	struct tail t = { .n = n_cycles };
	t.cycles = calloc((size_t)n_cycles, sizeof *t.cycles);
	if (!t.cycles) {
		cl_errorf(-ENOMEM, "out of memory");
		return NULL;
	}
	int64_t rc = cl_journal_read(path, tail_fn, &t, torn);
	json_t *out = rc < 0 ? NULL : json_array();
	for (int i = 0; i < t.used; i++) {
		json_t *a = t.cycles[(t.head + i) % t.n];
		if (out)
			json_array_extend(out, a);
		json_decref(a);
	}
	free(t.cycles);
	return out;
}
