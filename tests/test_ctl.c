/* The control protocol: request parsing and its limits, reply builders, and the server against real Unix sockets
 * (malformed, unknown, too long, deferred answers, a client that vanishes mid-reply, a second client at once, a
 * slow client that never reads), the blocking client's timeouts, and the journal tail for `log`. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/ctl.h"
#include "clampless/error.h"
#include "clampless/journal.h"

#include <errno.h>
#include <poll.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

static const char *const cmds[] = { "echo", "big", "slow", "hang", "stats", NULL };

static int64_t now_ms(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000 + ts.tv_nsec / 1000000;
}

static void sleep_ms(int ms)
{
	struct timespec ts = { ms / 1000, (ms % 1000) * 1000000L };
	nanosleep(&ts, NULL);
}

/* ---- parsing ---- */

static int parse(const char *s, cl_ctl_req *r)
{
	return cl_ctl_request_parse(s, strlen(s), cmds, r);
}

static void expect_error(const char *line, const char *code)
{
	cl_ctl_req r;
	int rc = parse(line, &r);
	if (rc == 0 || !r.err_code || strcmp(r.err_code, code))
		fail_msg("'%s': expected %s, got rc %d code %s (%s)", line, code, rc, r.err_code ? r.err_code : "-",
			 cl_err_msg());
	assert_true(cl_err_msg()[0] != 0);
	cl_ctl_request_finish(&r);
}

static void parses_requests(void **state)
{
	(void)state;
	cl_ctl_req r;
	assert_int_equal(parse("{\"v\":1,\"id\":7,\"cmd\":\"echo\",\"args\":{\"a\":true}}\r", &r), 0);
	assert_string_equal(r.cmd, "echo");
	assert_int_equal(json_integer_value(r.id), 7);
	bool b = false;
	assert_int_equal(cl_ctl_arg_bool(&r, "a", false, &b), 0);
	assert_true(b);
	assert_int_equal(cl_ctl_arg_bool(&r, "missing", true, &b), 0);
	assert_true(b);
	long long n;
	assert_true(cl_ctl_arg_int(&r, "a", 0, 0, 10, &n) < 0); /* a boolean is not an integer */
	assert_non_null(strstr(cl_err_msg(), "args.a"));
	static const char *const known[] = { "b", NULL };
	assert_true(cl_ctl_args_check(&r, known) < 0);
	assert_non_null(strstr(cl_err_msg(), "args.a"));
	cl_ctl_request_finish(&r);

	/* no args: an empty object, no id */
	assert_int_equal(parse("{\"v\":1,\"cmd\":\"stats\"}", &r), 0);
	assert_null(r.id);
	assert_true(json_is_object(r.args));
	assert_int_equal(cl_ctl_arg_int(&r, "n", 5, 1, 9, &n), 0);
	assert_int_equal(n, 5);
	cl_ctl_request_finish(&r);

	assert_int_equal(parse("{\"v\":1,\"cmd\":\"echo\",\"args\":{\"n\":12,\"s\":\"x\"}}", &r), 0);
	assert_true(cl_ctl_arg_int(&r, "n", 0, 0, 10, &n) < 0); /* out of range */
	assert_int_equal(cl_ctl_arg_int(&r, "n", 0, 0, 100, &n), 0);
	assert_int_equal(n, 12);
	const char *s;
	assert_int_equal(cl_ctl_arg_string(&r, "s", NULL, &s), 0);
	assert_string_equal(s, "x");
	assert_true(cl_ctl_arg_string(&r, "n", NULL, &s) < 0);
	cl_ctl_request_finish(&r);

	/* the id survives an error after it was read */
	assert_true(parse("{\"v\":1,\"id\":\"abc\",\"cmd\":\"nosuch\"}", &r) < 0);
	assert_string_equal(r.err_code, CL_CTL_ERR_UNKNOWN);
	assert_string_equal(json_string_value(r.id), "abc");
	assert_non_null(strstr(cl_err_msg(), "nosuch"));
	cl_ctl_request_finish(&r);
}

static void rejects_malformed(void **state)
{
	(void)state;
	expect_error("", CL_CTL_ERR_BAD_JSON);
	expect_error("status", CL_CTL_ERR_BAD_JSON);
	expect_error("{\"v\":1,\"cmd\":\"echo\"", CL_CTL_ERR_BAD_JSON);
	expect_error("[1,2]", CL_CTL_ERR_BAD_JSON);
	expect_error("{\"cmd\":\"echo\"}", CL_CTL_ERR_BAD_VERSION);
	expect_error("{\"v\":2,\"cmd\":\"echo\"}", CL_CTL_ERR_BAD_VERSION);
	expect_error("{\"v\":\"1\",\"cmd\":\"echo\"}", CL_CTL_ERR_BAD_VERSION);
	expect_error("{\"v\":1}", CL_CTL_ERR_BAD_JSON);
	expect_error("{\"v\":1,\"cmd\":5}", CL_CTL_ERR_BAD_JSON);
	expect_error("{\"v\":1,\"cmd\":\"echo\",\"args\":[1]}", CL_CTL_ERR_BAD_ARGS);
	expect_error("{\"v\":1,\"cmd\":\"echo\",\"extra\":1}", CL_CTL_ERR_BAD_JSON);
	expect_error("{\"v\":1,\"cmd\":\"echo\",\"v\":1}", CL_CTL_ERR_BAD_JSON); /* duplicate key */
	expect_error("{\"v\":1,\"cmd\":\"e\xff\xfe\"}", CL_CTL_ERR_BAD_JSON);   /* not UTF-8 */
	expect_error("{\"v\":1,\"cmd\":\"rm -rf\"}", CL_CTL_ERR_UNKNOWN);
	/* nesting: 8 is allowed, 9 is not; brackets inside strings do not count */
	expect_error("{\"v\":1,\"cmd\":\"echo\",\"args\":{\"a\":[[[[[[[[1]]]]]]]]}}", CL_CTL_ERR_TOO_DEEP);
	cl_ctl_req r;
	assert_int_equal(parse("{\"v\":1,\"cmd\":\"echo\",\"args\":{\"a\":[[[[[[1]]]]]],\"s\":\"[[[[[[[[[[\"}}", &r), 0);
	cl_ctl_request_finish(&r);
	/* a million opening brackets: refused before the JSON parser recurses */
	size_t n = 1 << 20;
	char *deep = malloc(n + 1);
	memset(deep, '[', n);
	deep[n] = 0;
	assert_true(cl_ctl_request_parse(deep, CL_CTL_MAX_LINE, cmds, &r) < 0);
	assert_string_equal(r.err_code, CL_CTL_ERR_TOO_DEEP);
	cl_ctl_request_finish(&r);
	assert_true(cl_ctl_request_parse(deep, n, cmds, &r) < 0);
	assert_string_equal(r.err_code, CL_CTL_ERR_TOO_LONG);
	cl_ctl_request_finish(&r);
	free(deep);
	assert_true(cl_ctl_request_parse(NULL, 0, cmds, &r) < 0);
	cl_ctl_request_finish(&r);
}

/* Random byte mutations of valid requests: every outcome is a success or a named error, never a crash. */
static void survives_mutations(void **state)
{
	(void)state;
	const char *seeds[] = { "{\"v\":1,\"id\":3,\"cmd\":\"echo\",\"args\":{\"fresh\":true,\"n\":[1,{\"x\":\"y\"}]}}",
				"{\"v\":1,\"cmd\":\"stats\"}" };
	const char alphabet[] = "{}[]\":,\\ 01-eE.tfnu\x00\xff\xc3";
	unsigned seed = 12345;
	int ok = 0, bad = 0;
	char buf[256];
	for (int it = 0; it < 30000; it++) {
		const char *src = seeds[it % 2];
		size_t len = strlen(src);
		memcpy(buf, src, len);
		int muts = 1 + rand_r(&seed) % 4;
		for (int m = 0; m < muts; m++) {
			size_t pos = (size_t)rand_r(&seed) % len;
			int op = rand_r(&seed) % 3;
			char ch = alphabet[(size_t)rand_r(&seed) % (sizeof alphabet - 1)];
			if (op == 0)
				buf[pos] = ch;
			else if (op == 1 && len > 1) {
				memmove(buf + pos, buf + pos + 1, len - pos - 1);
				len--;
			} else if (len < sizeof buf - 1) {
				memmove(buf + pos + 1, buf + pos, len - pos);
				buf[pos] = ch;
				len++;
			}
		}
		cl_ctl_req r;
		if (cl_ctl_request_parse(buf, len, cmds, &r) == 0) {
			assert_non_null(r.cmd);
			assert_true(json_is_object(r.args));
			ok++;
		} else {
			assert_non_null(r.err_code);
			bad++;
		}
		cl_ctl_request_finish(&r);
	}
	assert_true(ok > 100);
	assert_true(bad > 100);
}

static void builds_replies(void **state)
{
	(void)state;
	json_t *id = json_integer(42);
	size_t len;
	char *line = cl_ctl_reply_ok(id, json_pack("{s:s}", "text", "two\nlines"), 100, &len);
	assert_non_null(line);
	assert_int_equal(strlen(line), len);
	assert_int_equal(line[len - 1], '\n');
	assert_null(memchr(line, '\n', len - 1)); /* one line, whatever the result holds */
	json_t *j = json_loadb(line, len - 1, 0, NULL);
	assert_non_null(j);
	assert_int_equal(json_integer_value(json_object_get(j, "v")), CL_CTL_VERSION);
	assert_int_equal(json_integer_value(json_object_get(j, "id")), 42);
	assert_true(json_is_true(json_object_get(j, "ok")));
	assert_int_equal(json_integer_value(json_object_get(j, "binary")), 100);
	assert_string_equal(json_string_value(json_object_get(json_object_get(j, "result"), "text")), "two\nlines");
	json_decref(j);
	free(line);
	line = cl_ctl_reply_error(NULL, CL_CTL_ERR_NOT_MANUAL, "bad \xff bytes", &len);
	assert_non_null(line);
	j = json_loadb(line, len - 1, 0, NULL);
	assert_non_null(j);
	assert_true(json_is_false(json_object_get(j, "ok")));
	assert_null(json_object_get(j, "id"));
	assert_string_equal(json_string_value(json_object_get(json_object_get(j, "error"), "code")),
			    CL_CTL_ERR_NOT_MANUAL);
	json_decref(j);
	free(line);
	json_decref(id);
}

/* ---- the server, on its own thread ---- */

struct srv {
	char dir[64], path[128];
	cl_evloop *loop;
	cl_ctl_server *s;
	pthread_t thread;
	atomic_bool run;
	/* deferred answer for "slow" */
	uint64_t slow_conn;
	json_t *slow_id;
	int slow_timer;
};

static void on_slow(cl_evloop *loop, uint64_t n, void *user)
{
	(void)n;
	struct srv *v = user;
	cl_ctl_send_ok(v->s, v->slow_conn, v->slow_id, json_pack("{s:b}", "slow", 1), NULL, 0);
	json_decref(v->slow_id);
	v->slow_id = NULL;
	cl_evloop_del_timer(loop, v->slow_timer);
	v->slow_timer = 0;
}

static int handler(cl_ctl_server *s, uint64_t conn, const cl_ctl_peer *peer, const cl_ctl_req *req, void *user)
{
	struct srv *v = user;
	if (!strcmp(req->cmd, "echo")) {
		json_t *r = json_deep_copy(req->args);
		json_object_set_new(r, "pid", json_integer(peer->pid));
		return cl_ctl_send_ok(s, conn, req->id, r, NULL, 0), 0;
	}
	if (!strcmp(req->cmd, "big")) {
		long long n;
		if (cl_ctl_arg_int(req, "bytes", 1024, 1, 64 << 20, &n) < 0)
			return cl_ctl_send_error(s, conn, req->id, CL_CTL_ERR_BAD_ARGS, "%s", cl_err_msg()), 0;
		uint8_t *b = malloc((size_t)n);
		for (long long i = 0; i < n; i++)
			b[i] = (uint8_t)(i * 7 + 3);
		cl_ctl_send_ok(s, conn, req->id, json_pack("{s:I}", "bytes", (json_int_t)n), b, (size_t)n);
		free(b);
		return 0;
	}
	if (!strcmp(req->cmd, "slow")) {
		v->slow_conn = conn;
		v->slow_id = req->id ? json_incref(req->id) : NULL;
		v->slow_timer = cl_evloop_add_timer(v->loop, 100, on_slow, v);
		return 1;
	}
	if (!strcmp(req->cmd, "hang"))
		return 1; /* never answered */
	if (!strcmp(req->cmd, "stats")) {
		cl_ctl_server_stats st;
		cl_ctl_server_get_stats(s, &st);
		return cl_ctl_send_ok(s, conn, req->id,
				      json_pack("{s:I, s:I, s:I, s:I, s:I, s:I, s:I}", "accepted", (json_int_t)st.accepted,
						"refused", (json_int_t)st.refused, "requests", (json_int_t)st.requests,
						"errors", (json_int_t)st.errors, "dropped_full", (json_int_t)st.dropped_full,
						"dropped_stall", (json_int_t)st.dropped_stall, "clients",
						(json_int_t)st.clients),
				      NULL, 0),
		       0;
	}
	return 0; /* unreachable: unknown commands never get here */
}

static void *loop_thread(void *arg)
{
	struct srv *v = arg;
	while (atomic_load(&v->run))
		cl_evloop_run_once(v->loop, 20);
	return NULL;
}

static void srv_start(struct srv *v, size_t max_clients, size_t max_out, int stall_ms)
{
	memset(v, 0, sizeof *v);
	snprintf(v->dir, sizeof v->dir, "/tmp/test_ctl.XXXXXX");
	assert_non_null(mkdtemp(v->dir));
	snprintf(v->path, sizeof v->path, "%s/run/ctl.sock", v->dir); /* run/ does not exist: created */
	assert_int_equal(cl_evloop_create(&v->loop), 0);
	cl_ctl_server_params p;
	cl_ctl_server_params_default(&p);
	p.path = v->path;
	p.commands = cmds;
	p.max_clients = max_clients;
	p.max_out_bytes = max_out;
	p.stall_ms = stall_ms;
	int rc = cl_ctl_server_create(v->loop, &p, handler, v, &v->s);
	if (rc < 0)
		fail_msg("server: %s", cl_err_msg());
	atomic_store(&v->run, true);
	assert_int_equal(pthread_create(&v->thread, NULL, loop_thread, v), 0);
}

static void srv_stop(struct srv *v)
{
	atomic_store(&v->run, false);
	pthread_join(v->thread, NULL);
	cl_ctl_server_destroy(v->s);
	json_decref(v->slow_id);
	cl_evloop_destroy(v->loop);
	struct stat sb;
	assert_int_equal(stat(v->path, &sb), -1); /* unlinked */
	char run[160];
	snprintf(run, sizeof run, "%s/run", v->dir);
	rmdir(run);
	rmdir(v->dir);
}

static cl_ctl_client *client(struct srv *v)
{
	cl_ctl_client *c;
	if (cl_ctl_connect(v->path, 1000, &c) < 0)
		fail_msg("connect: %s", cl_err_msg());
	return c;
}

static json_int_t stat_of(struct srv *v, const char *key)
{
	cl_ctl_client *c = client(v);
	json_t *r;
	assert_int_equal(cl_ctl_request(c, "stats", NULL, 2000, &r, NULL, NULL), 0);
	json_int_t x = json_integer_value(json_object_get(r, key));
	json_decref(r);
	cl_ctl_close(c);
	return x;
}

/* Raw line in, raw reply out on a connection. */
static json_t *raw(cl_ctl_client *c, const char *text, size_t len)
{
	assert_int_equal(cl_ctl_client_send_raw(c, text, len, 1000), 0);
	json_t *reply = NULL;
	if (cl_ctl_client_read_reply(c, 2000, &reply, NULL, NULL) < 0)
		fail_msg("no reply to raw request: %s", cl_err_msg());
	return reply;
}

static const char *err_code(json_t *reply)
{
	return json_string_value(json_object_get(json_object_get(reply, "error"), "code"));
}

static void serves_requests_and_errors(void **state)
{
	(void)state;
	struct srv v;
	srv_start(&v, 16, 64 << 20, 10000);
	struct stat sb;
	assert_int_equal(stat(v.path, &sb), 0);
	assert_true(S_ISSOCK(sb.st_mode));
	assert_int_equal(sb.st_mode & 0777, 0660);

	cl_ctl_client *c = client(&v);
	json_t *r;
	assert_int_equal(cl_ctl_request(c, "echo", json_pack("{s:s}", "hello", "cell"), 2000, &r, NULL, NULL), 0);
	assert_string_equal(json_string_value(json_object_get(r, "hello")), "cell");
	assert_int_equal(json_integer_value(json_object_get(r, "pid")), getpid()); /* SO_PEERCRED */
	json_decref(r);

	/* unknown command: an error reply, the connection stays */
	assert_int_equal(cl_ctl_request(c, "format_disk", NULL, 2000, &r, NULL, NULL), -CL_EREFUSED);
	assert_string_equal(cl_ctl_client_error_code(c), CL_CTL_ERR_UNKNOWN);
	assert_non_null(strstr(cl_err_msg(), "format_disk"));

	/* malformed lines, each answered, then a good one on the same connection */
	const char *bad[] = { "garbage\n", "{\"v\":1,\"cmd\":\"echo\"\n", "{\"v\":9,\"cmd\":\"echo\"}\n", "[]\n",
			      "{\"v\":1,\"cmd\":\"echo\",\"args\":{\"a\":[[[[[[[[[1]]]]]]]]]}}\n", "\xff\xfe\n" };
	const char *codes[] = { CL_CTL_ERR_BAD_JSON, CL_CTL_ERR_BAD_JSON, CL_CTL_ERR_BAD_VERSION, CL_CTL_ERR_BAD_JSON,
				CL_CTL_ERR_TOO_DEEP, CL_CTL_ERR_BAD_JSON };
	for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
		r = raw(c, bad[i], strlen(bad[i]));
		assert_true(json_is_false(json_object_get(r, "ok")));
		assert_string_equal(err_code(r), codes[i]);
		json_decref(r);
	}
	/* empty lines are ignored, not answered */
	r = raw(c, "\n\r\n{\"v\":1,\"id\":5,\"cmd\":\"echo\"}\n", 31);
	assert_true(json_is_true(json_object_get(r, "ok")));
	assert_int_equal(json_integer_value(json_object_get(r, "id")), 5);
	json_decref(r);

	/* too long: one error, the rest of the line skipped, the next line served */
	size_t n = 3 * CL_CTL_MAX_LINE;
	char *lng = malloc(n + 64);
	memset(lng, 'x', n);
	int k = snprintf(lng + n, 64, "\n{\"v\":1,\"id\":6,\"cmd\":\"echo\"}\n");
	r = raw(c, lng, n + (size_t)k);
	assert_string_equal(err_code(r), CL_CTL_ERR_TOO_LONG);
	json_decref(r);
	assert_int_equal(cl_ctl_client_read_reply(c, 2000, &r, NULL, NULL), 0);
	assert_int_equal(json_integer_value(json_object_get(r, "id")), 6);
	json_decref(r);
	free(lng);

	/* pipelined requests, one of them answered later: replies keep the order */
	const char *pipe3 = "{\"v\":1,\"id\":1,\"cmd\":\"slow\"}\n{\"v\":1,\"id\":2,\"cmd\":\"echo\"}\n"
			    "{\"v\":1,\"id\":3,\"cmd\":\"echo\"}\n";
	int64_t t0 = now_ms();
	r = raw(c, pipe3, strlen(pipe3));
	assert_int_equal(json_integer_value(json_object_get(r, "id")), 1);
	assert_true(now_ms() - t0 >= 90);
	json_decref(r);
	for (int id = 2; id <= 3; id++) {
		assert_int_equal(cl_ctl_client_read_reply(c, 2000, &r, NULL, NULL), 0);
		assert_int_equal(json_integer_value(json_object_get(r, "id")), id);
		json_decref(r);
	}

	/* a binary part arrives whole and intact */
	void *bin;
	size_t bl;
	assert_int_equal(cl_ctl_request(c, "big", json_pack("{s:i}", "bytes", 3000000), 5000, &r, &bin, &bl), 0);
	assert_int_equal(bl, 3000000);
	const uint8_t *b = bin;
	for (size_t i = 0; i < bl; i += 4999)
		assert_int_equal(b[i], (uint8_t)(i * 7 + 3));
	free(bin);
	json_decref(r);

	/* the client's timeout: a request never answered */
	t0 = now_ms();
	assert_int_equal(cl_ctl_request(c, "hang", NULL, 200, &r, NULL, NULL), -CL_ETIMEOUT);
	assert_true(now_ms() - t0 < 1000);
	cl_ctl_close(c);

	/* a client that sends and shuts its side still gets its answer */
	c = client(&v);
	const char *q = "{\"v\":1,\"id\":9,\"cmd\":\"echo\"}\n";
	assert_int_equal(cl_ctl_client_send_raw(c, q, strlen(q), 1000), 0);
	shutdown(cl_ctl_client_fd(c), SHUT_WR);
	assert_int_equal(cl_ctl_client_read_reply(c, 2000, &r, NULL, NULL), 0);
	assert_int_equal(json_integer_value(json_object_get(r, "id")), 9);
	json_decref(r);
	cl_ctl_close(c);

	assert_true(stat_of(&v, "errors") >= 8);
	srv_stop(&v);
}

static void survives_bad_clients(void **state)
{
	(void)state;
	struct srv v;
	srv_start(&v, 4, 8 << 20, 400);

	/* a second client at once: both served, interleaved */
	cl_ctl_client *a = client(&v), *b = client(&v);
	json_t *r;
	for (int i = 0; i < 5; i++) {
		assert_int_equal(cl_ctl_request(a, "echo", json_pack("{s:i}", "i", i), 2000, &r, NULL, NULL), 0);
		assert_int_equal(json_integer_value(json_object_get(r, "i")), i);
		json_decref(r);
		assert_int_equal(cl_ctl_request(b, "echo", json_pack("{s:i}", "i", -i), 2000, &r, NULL, NULL), 0);
		assert_int_equal(json_integer_value(json_object_get(r, "i")), -i);
		json_decref(r);
	}
	assert_int_equal(stat_of(&v, "clients"), 3);

	/* a client that disconnects mid-reply: asks for 6 MB, reads a little, goes */
	cl_ctl_client *d = client(&v);
	const char *q = "{\"v\":1,\"cmd\":\"big\",\"args\":{\"bytes\":6000000}}\n";
	assert_int_equal(cl_ctl_client_send_raw(d, q, strlen(q), 1000), 0);
	char tmp[1000];
	struct pollfd pf = { .fd = cl_ctl_client_fd(d), .events = POLLIN };
	assert_int_equal(poll(&pf, 1, 5000), 1); /* the reply starts coming */
	assert_true(recv(cl_ctl_client_fd(d), tmp, sizeof tmp, 0) > 0);
	cl_ctl_close(d);
	sleep_ms(50);
	assert_int_equal(cl_ctl_request(a, "echo", NULL, 2000, &r, NULL, NULL), 0);
	json_decref(r);
	assert_int_equal(stat_of(&v, "clients"), 3);

	/* a slow client that never reads: requests pile up past the 8 MB queue limit and it is dropped, while the
	 * other client is answered at once all along */
	cl_ctl_client *slow = client(&v);
	q = "{\"v\":1,\"cmd\":\"big\",\"args\":{\"bytes\":1000000}}\n";
	for (int i = 0; i < 12; i++) {
		if (cl_ctl_client_send_raw(slow, q, strlen(q), 1000) < 0)
			break; /* dropped already */
		int64_t t0 = now_ms();
		assert_int_equal(cl_ctl_request(a, "echo", NULL, 2000, &r, NULL, NULL), 0);
		assert_true(now_ms() - t0 < 2000); /* a blocked loop would never answer */
		json_decref(r);
	}
	sleep_ms(50);
	assert_int_equal(stat_of(&v, "dropped_full"), 1);

	/* a client that asks once for more than the socket holds and never reads: dropped after stall_ms */
	cl_ctl_client *st = client(&v);
	q = "{\"v\":1,\"cmd\":\"big\",\"args\":{\"bytes\":4000000}}\n";
	assert_int_equal(cl_ctl_client_send_raw(st, q, strlen(q), 1000), 0);
	int64_t t0 = now_ms();
	while (stat_of(&v, "dropped_stall") == 0 && now_ms() - t0 < 3000)
		sleep_ms(50);
	assert_int_equal(stat_of(&v, "dropped_stall"), 1);
	assert_true(now_ms() - t0 >= 300);

	/* max_clients = 4: a, b + 2 more; the fifth is told busy and closed */
	cl_ctl_client *e = client(&v), *f = client(&v), *g = client(&v);
	sleep_ms(50);
	assert_int_equal(cl_ctl_client_read_reply(g, 1000, &r, NULL, NULL), 0);
	assert_string_equal(err_code(r), CL_CTL_ERR_BUSY);
	json_decref(r);
	assert_true(cl_ctl_request(g, "echo", NULL, 500, &r, NULL, NULL) < 0);
	assert_int_equal(cl_ctl_request(e, "echo", NULL, 2000, &r, NULL, NULL), 0);
	json_decref(r);
	cl_ctl_close(e);
	cl_ctl_close(f);
	cl_ctl_close(g);
	cl_ctl_close(slow);
	cl_ctl_close(st);
	cl_ctl_close(a);
	cl_ctl_close(b);
	srv_stop(&v);
}

static void handles_socket_files(void **state)
{
	(void)state;
	struct srv v;
	srv_start(&v, 16, 1 << 20, 1000);
	/* a live socket is not taken over */
	cl_evloop *l2;
	assert_int_equal(cl_evloop_create(&l2), 0);
	cl_ctl_server_params p;
	cl_ctl_server_params_default(&p);
	p.path = v.path;
	cl_ctl_server *s2;
	assert_int_equal(cl_ctl_server_create(l2, &p, handler, NULL, &s2), -EADDRINUSE);
	assert_non_null(strstr(cl_err_msg(), v.path));
	srv_stop(&v);

	/* a stale socket file (nobody listening) is replaced */
	char dir[] = "/tmp/test_ctl_stale.XXXXXX";
	assert_non_null(mkdtemp(dir));
	char path[128];
	snprintf(path, sizeof path, "%s/ctl.sock", dir);
	int fd = socket(AF_UNIX, SOCK_STREAM, 0);
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	memcpy(a.sun_path, path, strlen(path) + 1);
	assert_int_equal(bind(fd, (struct sockaddr *)&a, sizeof a), 0);
	close(fd); /* the file stays, nobody listens */
	p.path = path;
	assert_int_equal(cl_ctl_server_create(l2, &p, handler, NULL, &s2), 0);
	cl_ctl_server_destroy(s2);
	/* a regular file is not touched */
	FILE *f = fopen(path, "w");
	fclose(f);
	assert_int_equal(cl_ctl_server_create(l2, &p, handler, NULL, &s2), -EEXIST);
	unlink(path);
	/* unknown group, path too long */
	p.group = "no-such-group-here";
	assert_int_equal(cl_ctl_server_create(l2, &p, handler, NULL, &s2), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "no-such-group-here"));
	p.group = NULL;
	char longp[200];
	memset(longp, 'a', sizeof longp - 1);
	longp[0] = '/';
	longp[sizeof longp - 1] = 0;
	p.path = longp;
	assert_int_equal(cl_ctl_server_create(l2, &p, handler, NULL, &s2), -ENAMETOOLONG);
	cl_evloop_destroy(l2);
	cl_ctl_server_destroy(NULL);
	rmdir(dir);

	/* nobody there: the client says so */
	cl_ctl_client *c;
	assert_int_equal(cl_ctl_connect(path, 200, &c), -ENOENT);
	assert_non_null(strstr(cl_err_msg(), path));
	cl_ctl_close(NULL);
}

/* ---- the journal tail ---- */

static void tails_the_journal(void **state)
{
	(void)state;
	char path[] = "/tmp/test_ctl_journal.XXXXXX";
	int fd = mkstemp(path);
	assert_true(fd >= 0);
	close(fd);
	cl_journal *j;
	assert_int_equal(cl_journal_open(path, &j, NULL), 0);
	cl_journal_append(j, "start", NULL);
	for (int c = 1; c <= 5; c++) {
		json_t *f = json_pack("{s:i, s:i, s:s}", "cycle", c, "step", 0, "outcome", "done"); /* not stolen */
		cl_journal_append(j, "cycle_begin", f);
		if (c < 5) { /* cycle 5 stays open */
			cl_journal_append(j, "placed", f);
			cl_journal_append(j, "cycle_end", f);
		}
		json_decref(f);
	}
	cl_journal_close(j);

	uint32_t torn = 99;
	json_t *t = cl_ctl_journal_tail(path, 2, &torn);
	assert_non_null(t);
	assert_int_equal(torn, 0);
	assert_int_equal(json_array_size(t), 4); /* cycle 4's three records, cycle 5's one */
	assert_int_equal(json_integer_value(json_object_get(json_array_get(t, 0), "cycle")), 4);
	assert_string_equal(json_string_value(json_object_get(json_array_get(t, 3), "type")), "cycle_begin");
	json_decref(t);
	t = cl_ctl_journal_tail(path, 100, NULL);
	assert_int_equal(json_array_size(t), 1 + 4 * 3 + 1);
	json_decref(t);
	unlink(path);
	assert_null(cl_ctl_journal_tail(path, 2, NULL));
	assert_non_null(strstr(cl_err_msg(), path));
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(parses_requests),      cmocka_unit_test(rejects_malformed),
		cmocka_unit_test(survives_mutations),   cmocka_unit_test(builds_replies),
		cmocka_unit_test(serves_requests_and_errors), cmocka_unit_test(survives_bad_clients),
		cmocka_unit_test(handles_socket_files), cmocka_unit_test(tails_the_journal),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
