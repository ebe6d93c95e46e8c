/* What the subcommands that talk to clamplessd share: the --socket/--timeout/--json options, one request with
 * the exit codes scripts rely on (commands.h), and writing the payloads. */
#ifndef CLAMPLESSCTL_DAEMON_CLIENT_H
#define CLAMPLESSCTL_DAEMON_CLIENT_H

#include <jansson.h>
#include <stdbool.h>
#include <stddef.h>

/* Exit codes (commands.h): 0 ok, 1 failure (also an error reply), 2 usage, 3 daemon not reachable. */
enum { EXIT_OK = 0, EXIT_FAIL = 1, EXIT_USAGE = 2, EXIT_UNREACHABLE = 3 };

struct dc_opts {
	const char *socket; /* --socket, else $CLAMPLESS_CTL_SOCKET, else /run/clampless/ctl.sock */
	int timeout_ms;     /* --timeout MS */
	bool json;          /* --json */
};

void dc_opts_init(struct dc_opts *o, int timeout_ms);
/* Consume argv[*i] (and its value) when it is one of the common options: 1 taken, 0 not ours, -1 bad usage
 * (message printed). */
int dc_opt(struct dc_opts *o, const char *prog, int argc, char **argv, int *i);
#define DC_OPTS_HELP                                                                                          \
	"  --socket PATH  the daemon's control socket (default $CLAMPLESS_CTL_SOCKET or /run/clampless/ctl.sock)\n" \
	"  --timeout MS   give up waiting for the daemon after MS milliseconds\n"

/* One request; prints the failure on stderr as "clamplessctl PROG: message" and returns the exit code. */
int dc_request(const struct dc_opts *o, const char *prog, const char *cmd, json_t *args, json_t **result, void **bin,
	       size_t *bin_len);

/* Print a JSON value to stdout, indented, with a newline. */
void dc_print_json(const json_t *j);

#endif
