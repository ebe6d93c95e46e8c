/* libFuzzer: the control socket's request parser (cl_ctl_request_parse) and the typed argument getters a
 * handler calls, on one request line as the server cuts it from the socket. */
#include "clampless/ctl.h"
#include "fuzz_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	static const char *const cmds[] = { "status", "scan", "frame", "cycle", "reload", "jog", NULL };
	static const char *const known[] = { "count", "on", "name", NULL };
	/* The parser takes (line, len): hand it an exact-size heap copy so a read past len is caught. */
	char *line = malloc(size ? size : 1);
	if (!line)
		abort();
	memcpy(line, data, size);
	for (int any = 0; any < 2; any++) {
		cl_ctl_req req;
		if (cl_ctl_request_parse(line, size, any ? NULL : cmds, &req) == 0) {
			bool b;
			long long i;
			const char *s;
			(void)cl_ctl_arg_bool(&req, "on", false, &b);
			(void)cl_ctl_arg_int(&req, "count", 1, 1, 1000, &i);
			(void)cl_ctl_arg_string(&req, "name", "x", &s);
			(void)cl_ctl_args_check(&req, known);
		}
		cl_ctl_request_finish(&req);
	}
	free(line);
	return 0;
}
