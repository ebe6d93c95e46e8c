/* Shared by the subcommands that talk to clamplessd (daemon_client.h). */
#include "daemon_client.h"

#include "clampless/ctl.h"
#include "clampless/error.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void dc_opts_init(struct dc_opts *o, int timeout_ms)
{
	const char *env = getenv("CLAMPLESS_CTL_SOCKET");
	o->socket = env && env[0] ? env : CL_CTL_DEFAULT_SOCKET;
	o->timeout_ms = timeout_ms;
	o->json = false;
}

int dc_opt(struct dc_opts *o, const char *prog, int argc, char **argv, int *i)
{
	const char *a = argv[*i];
	if (!strcmp(a, "--json")) {
		o->json = true;
		return 1;
	}
	if (strcmp(a, "--socket") && strcmp(a, "--timeout"))
		return 0;
	if (*i + 1 >= argc) {
		fprintf(stderr, "clamplessctl %s: %s needs a value\n", prog, a);
		return -1;
	}
	const char *v = argv[++*i];
	if (!strcmp(a, "--socket")) {
		o->socket = v;
		return 1;
	}
	char *end;
	long ms = strtol(v, &end, 10);
	if (*end || ms < 1 || ms > 3600000) {
		fprintf(stderr, "clamplessctl %s: --timeout: '%s' is not a number of milliseconds in [1, 3600000]\n", prog, v);
		return -1;
	}
	o->timeout_ms = (int)ms;
	return 1;
}

int dc_request(const struct dc_opts *o, const char *prog, const char *cmd, json_t *args, json_t **result, void **bin,
	       size_t *bin_len)
{
	cl_ctl_client *c;
	int rc = cl_ctl_connect(o->socket, o->timeout_ms, &c);
	if (rc < 0) {
		json_decref(args);
		fprintf(stderr, "clamplessctl %s: daemon not reachable: %s\n", prog, cl_err_msg());
		return EXIT_UNREACHABLE;
	}
	rc = cl_ctl_request(c, cmd, args, o->timeout_ms, result, bin, bin_len);
	int code = EXIT_OK;
	if (rc == -CL_EREFUSED) {
		fprintf(stderr, "clamplessctl %s: %s (%s)\n", prog, cl_err_msg(), cl_ctl_client_error_code(c));
		code = EXIT_FAIL;
	} else if (rc == -CL_ETIMEOUT || rc == -ECONNRESET || rc == -EPIPE) {
		fprintf(stderr, "clamplessctl %s: daemon not reachable: %s\n", prog, cl_err_msg());
		code = EXIT_UNREACHABLE;
	} else if (rc < 0) {
		fprintf(stderr, "clamplessctl %s: %s\n", prog, cl_err_msg());
		code = EXIT_FAIL;
	}
	cl_ctl_close(c);
	return code;
}

void dc_print_json(const json_t *j)
{
	char *s = json_dumps(j, JSON_INDENT(2) | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10));
	if (s)
		printf("%s\n", s);
	free(s);
}
