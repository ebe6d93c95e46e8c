/* libFuzzer: the configuration parser (libconfig text, clampless/config.h) and its typed getters and
 * overrides, as the daemon reads config/sim.conf and `-o key=value`. */
#include "clampless/config.h"
#include "fuzz_util.h"

#include <stdbool.h>

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	/* The first line, when it holds '=', is one -o override applied after the parse. */
	const uint8_t *nl = memchr(data, '\n', size);
	size_t olen = nl ? (size_t)(nl - data) : 0;
	char *ovr = (olen && memchr(data, '=', olen)) ? fuzz_string(data, olen) : NULL;
	char *text = fuzz_string(data, size);
	cl_config *cfg = NULL;
	if (cl_config_parse(text, "fuzz.conf", &cfg) == 0) {
		if (ovr)
			(void)cl_config_override(cfg, ovr);
		long long i;
		double d, v[7];
		bool b;
		const char *s;
		int e;
		static const char *const modes[] = { "auto", "manual", NULL };
		static const char *const known[] = { "port", "host", "speed", NULL };
		(void)cl_config_int(cfg, "modbus.port", 502, 1, 65535, &i);
		(void)cl_config_double(cfg, "daemon.move_speed_mm_s", 100, 0.1, 5000, &d);
		(void)cl_config_bool(cfg, "daemon.dry_run", false, &b);
		(void)cl_config_string(cfg, "camera.id", "cam", &s);
		(void)cl_config_enum(cfg, "daemon.mode", modes, 0, &e);
		(void)cl_config_doubles(cfg, "planner.workspace_min", v, 3);
		(void)cl_config_doubles(cfg, "T_W_P", v, 7);
		(void)cl_config_check_keys(cfg, "modbus", known);
		(void)cl_config_has(cfg, "a.b.c");
		char path[256];
		(void)cl_config_resolve_path(cfg, "models/part.stl", path, sizeof path);
		cl_config_destroy(cfg);
	}
	free(text);
	free(ovr);
	return 0;
}
