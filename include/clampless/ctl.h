/* The control socket's protocol (docs/ctl.md): line-delimited JSON over a Unix stream socket, shared by the
 * daemon (server side) and clamplessctl (client side).
 *
 * Request:  {"v":1, "id":ANY, "cmd":"status", "args":{...}}\n      ("id" and "args" optional)
 * Reply:    {"v":1, "id":ANY, "ok":true, "result":{...}[, "binary":N]}\n  then exactly N raw bytes when "binary"
 *           {"v":1, "id":ANY, "ok":false, "error":{"code":"unknown_command", "message":"..."}}\n
 * Big payloads (frame pixels, cloud points) follow the JSON line as one length-prefixed binary part; the result
 * says how it is laid out. Replies come in request order, one per request.
 *
 * Limits: a request line longer than CL_CTL_MAX_LINE bytes, nested deeper than CL_CTL_MAX_DEPTH, not JSON, of
 * another version, naming an unknown command or with arguments of the wrong type gets an error reply whose
 * code names the fault; the connection stays usable. Nothing here aborts on any input (tests/test_ctl.c).
 *
 * Server (cl_ctl_server): a listening socket and its clients on a cl_evloop; every socket non-blocking, each
 * client with a bounded input buffer and a bounded output queue: a client whose queue would pass
 * max_out_bytes, or that reads nothing of a pending reply for stall_ms, is dropped (counted), so a slow or
 * vanished client never stalls the loop. Handlers run on the loop thread and may answer later (deferred).
 *
 * Client (cl_ctl_client): blocking, with timeouts, for clamplessctl and tests. */
#ifndef CLAMPLESS_CTL_H
#define CLAMPLESS_CTL_H

#include "clampless/evloop.h"

#include <jansson.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <sys/types.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CL_CTL_VERSION 1
#define CL_CTL_MAX_LINE 4096 /* bytes of one request line, newline excluded */
#define CL_CTL_MAX_DEPTH 8   /* nesting of arrays and objects in a request */
#define CL_CTL_DEFAULT_SOCKET "/run/clampless/ctl.sock"

/* Error codes of a reply ("error":{"code":...}). */
#define CL_CTL_ERR_BAD_JSON "bad_json"          /* not JSON, not an object, or a member of the wrong type */
#define CL_CTL_ERR_BAD_VERSION "bad_version"    /* "v" missing or not CL_CTL_VERSION */
#define CL_CTL_ERR_TOO_LONG "too_long"          /* line longer than CL_CTL_MAX_LINE */
#define CL_CTL_ERR_TOO_DEEP "too_deep"          /* nested deeper than CL_CTL_MAX_DEPTH */
#define CL_CTL_ERR_UNKNOWN "unknown_command"
#define CL_CTL_ERR_BAD_ARGS "bad_args"          /* an argument of the wrong type or range, or unknown */
#define CL_CTL_ERR_NOT_MANUAL "not_manual"      /* needs the cell in manual mode */
#define CL_CTL_ERR_BUSY "busy"                  /* the cell cannot do it now (state named in the message) */
#define CL_CTL_ERR_UNAVAILABLE "unavailable"    /* nothing to give yet (no scan, no frame) */
#define CL_CTL_ERR_FAILED "failed"              /* the operation was tried and failed */

/* ---- requests ---- */

typedef struct cl_ctl_req {
	json_t *root;          /* the parsed line, owned (cl_ctl_request_finish) */
	const char *cmd;       /* borrowed from root; NULL when the parse failed before it */
	json_t *id;            /* borrowed; NULL when absent */
	json_t *args;          /* borrowed; an empty object when absent */
	const char *err_code;  /* on failure: one of CL_CTL_ERR_*, message in cl_err_msg() */
} cl_ctl_req;

/* Parse one request line (without its newline; may hold a trailing '\r'). `commands` is the NULL-terminated
 * list of known command names (NULL: accept any). 0, or a negative code with req->err_code and cl_err_msg()
 * set; req->id is kept when it could be read, so the error reply can carry it. Always finish the request. */
int cl_ctl_request_parse(const char *line, size_t len, const char *const *commands, cl_ctl_req *req);
void cl_ctl_request_finish(cl_ctl_req *req);

/* Typed arguments: absent -> the default; wrong type or out of range -> -CL_EINVAL naming "args.KEY". */
int cl_ctl_arg_bool(const cl_ctl_req *req, const char *key, bool def, bool *out);
int cl_ctl_arg_int(const cl_ctl_req *req, const char *key, long long def, long long min, long long max,
		   long long *out);
/* The string is borrowed from the request. */
int cl_ctl_arg_string(const cl_ctl_req *req, const char *key, const char *def, const char **out);
/* -CL_EINVAL naming the first member of args not in `known` (NULL-terminated). */
int cl_ctl_args_check(const cl_ctl_req *req, const char *const *known);

/* ---- replies (the text of one line, newline included, malloc'd; NULL on out of memory) ---- */

/* `result` is stolen (NULL: an empty object); binary_len > 0 adds "binary":binary_len. */
char *cl_ctl_reply_ok(const json_t *id, json_t *result, size_t binary_len, size_t *len);
char *cl_ctl_reply_error(const json_t *id, const char *code, const char *message, size_t *len);

/* ---- server ---- */

typedef struct cl_ctl_server cl_ctl_server;

typedef struct cl_ctl_server_params {
	const char *path;       /* socket path (<= 107 bytes); its folder is created when missing */
	unsigned mode;          /* permission bits of the socket, default 0660 */
	const char *group;      /* group owning the socket; NULL or "" keeps the process's */
	size_t max_clients;     /* further connections are accepted and closed at once (counted); default 16 */
	size_t max_out_bytes;   /* per client output queue limit; default 64 MiB */
	int stall_ms;           /* drop a client that takes none of its pending output for this long; default 10000 */
	const char *const *commands; /* known commands (NULL-terminated); others get unknown_command */
} cl_ctl_server_params;

void cl_ctl_server_params_default(cl_ctl_server_params *p);

/* Who is on the other end (SO_PEERCRED), for the log of mutating requests. */
typedef struct cl_ctl_peer {
	pid_t pid;
	uid_t uid;
	gid_t gid;
} cl_ctl_peer;

/* A request arrived on connection `conn` (an id, never reused). Answer with cl_ctl_send_* before returning
 * 0, or return 1 to answer later (the connection's further requests wait until then; the answer may find
 * the connection gone: -ENOTCONN). */
typedef int (*cl_ctl_handler_fn)(cl_ctl_server *s, uint64_t conn, const cl_ctl_peer *peer, const cl_ctl_req *req,
				 void *user);

/* Bind and listen (a stale socket file left by a dead daemon is replaced; a live one is -EADDRINUSE), register
 * on `loop`. Errors name the path. */
int cl_ctl_server_create(cl_evloop *loop, const cl_ctl_server_params *p, cl_ctl_handler_fn fn, void *user,
			 cl_ctl_server **out);
/* Close every client and the socket, unlink the path. NULL: no-op. */
void cl_ctl_server_destroy(cl_ctl_server *s);

/* Queue a reply; `bin` (bin_len bytes, copied) follows the line. `result` is stolen. 0, -ENOTCONN when the
 * connection is gone, -CL_EFULL when the client's queue would pass its limit (the client is then dropped). */
int cl_ctl_send_ok(cl_ctl_server *s, uint64_t conn, const json_t *id, json_t *result, const void *bin, size_t bin_len);
int cl_ctl_send_error(cl_ctl_server *s, uint64_t conn, const json_t *id, const char *code, const char *fmt, ...)
	__attribute__((format(printf, 5, 6)));

typedef struct cl_ctl_server_stats {
	uint64_t accepted, refused;  /* connections taken; turned away at max_clients */
	uint64_t requests, errors;   /* requests handled; error replies sent */
	uint64_t dropped_full;       /* clients dropped: output queue over its limit */
	uint64_t dropped_stall;      /* clients dropped: took no output for stall_ms */
	uint64_t clients;            /* connected now */
} cl_ctl_server_stats;
void cl_ctl_server_get_stats(const cl_ctl_server *s, cl_ctl_server_stats *out);

/* ---- client ---- */

typedef struct cl_ctl_client cl_ctl_client;

/* Connect to the socket at path. -ENOENT / -ECONNREFUSED / -EACCES / -CL_ETIMEOUT: the daemon is not
 * reachable (message names the path). */
int cl_ctl_connect(const char *path, int timeout_ms, cl_ctl_client **out);
void cl_ctl_close(cl_ctl_client *c);

/* Send one request (args stolen, may be NULL) and wait up to timeout_ms for its whole reply.
 * 0: *result (owned by the caller, may be NULL) and the binary part, if any, in *bin / *bin_len (malloc'd,
 * owned by the caller; both may be NULL when not wanted).
 * -CL_EREFUSED: the daemon answered an error; its code in cl_ctl_client_error_code(), message in cl_err_msg().
 * -CL_ETIMEOUT, -CL_EPROTO (a reply that is not the protocol), -EPIPE/-ECONNRESET (the daemon went away). */
int cl_ctl_request(cl_ctl_client *c, const char *cmd, json_t *args, int timeout_ms, json_t **result, void **bin,
		   size_t *bin_len);
/* The code of the last error reply ("" when none). */
const char *cl_ctl_client_error_code(const cl_ctl_client *c);
/* Send raw bytes (for tests of malformed requests); -errno. */
int cl_ctl_client_send_raw(cl_ctl_client *c, const void *buf, size_t len, int timeout_ms);
/* Read one reply line into *reply (owned by the caller) and its binary part as cl_ctl_request does. */
int cl_ctl_client_read_reply(cl_ctl_client *c, int timeout_ms, json_t **reply, void **bin, size_t *bin_len);
/* The connection's socket. */
int cl_ctl_client_fd(const cl_ctl_client *c);

/* ---- the journal, for `log` ---- */

/* The records of the last `n_cycles` cycles (from the one whose cycle_begin is n_cycles-th from the end, plus
 * any records after it) of the journal file at path, as a new JSON array; *torn gets the torn lines skipped.
 * Reads the whole file. NULL on error (message set). */
json_t *cl_ctl_journal_tail(const char *path, int n_cycles, uint32_t *torn);

#ifdef __cplusplus
}
#endif
#endif
