/* The configuration reader: values, defaults, and errors that name file, line and key. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/config.h"
#include "clampless/error.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char *text = "camera = {\n"
			  "  backend = \"aravis\";\n"
			  "  exposure_us = 800;\n"
			  "  gain = 2.5;\n"
			  "  free_run = true;\n"
			  "};\n"
			  "modbus = { port = 1502; name = 42; };\n"
			  "plane = [0.0, 0.0, 1.0, -5.5];\n";

static void values_and_defaults(void **state)
{
	(void)state;
	cl_config *c;
	assert_int_equal(cl_config_parse(text, "cell.conf", &c), 0);
	long long i;
	double d;
	bool b;
	const char *s;
	assert_int_equal(cl_config_int(c, "camera.exposure_us", 0, 1, 100000, &i), 0);
	assert_int_equal(i, 800);
	assert_int_equal(cl_config_double(c, "camera.gain", 0, 0, 10, &d), 0);
	assert_true(d == 2.5);
	/* an integer is a fine number */
	assert_int_equal(cl_config_double(c, "camera.exposure_us", 0, 0, 1e6, &d), 0);
	assert_true(d == 800);
	assert_int_equal(cl_config_bool(c, "camera.free_run", false, &b), 0);
	assert_true(b);
	assert_int_equal(cl_config_string(c, "camera.backend", NULL, &s), 0);
	assert_string_equal(s, "aravis");
	assert_int_equal(cl_config_int(c, "camera.missing", 7, 0, 10, &i), 0);
	assert_int_equal(i, 7);
	double plane[4];
	assert_int_equal(cl_config_doubles(c, "plane", plane, 4), 0);
	assert_true(plane[3] == -5.5 && plane[2] == 1.0);
	static const char *const backends[] = { "v4l2", "aravis", NULL };
	int which;
	assert_int_equal(cl_config_enum(c, "camera.backend", backends, 0, &which), 0);
	assert_int_equal(which, 1);
	cl_config_destroy(c);
}

static void errors_name_file_line_key(void **state)
{
	(void)state;
	cl_config *c;
	assert_int_equal(cl_config_parse(text, "cell.conf", &c), 0);
	long long i;
	const char *s;
	double d;
	assert_int_equal(cl_config_int(c, "modbus.port", 502, 1, 1000, &i), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "cell.conf:7: modbus.port"));
	assert_int_equal(cl_config_string(c, "modbus.name", NULL, &s), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "modbus.name"));
	assert_int_equal(cl_config_double(c, "camera.backend", 0, 0, 1, &d), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "cell.conf:2: camera.backend"));
	double four[3];
	assert_int_equal(cl_config_doubles(c, "plane", four, 3), -CL_EFORMAT);
	assert_int_equal(cl_config_require(c, "robot.speed"), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "robot.speed"));
	static const char *const known[] = { "backend", "exposure_us", "gain", NULL };
	assert_int_equal(cl_config_check_keys(c, "camera", known), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "cell.conf:5: camera.free_run: unknown key"));
	static const char *const choices[] = { "v4l2", NULL };
	int which;
	assert_int_equal(cl_config_enum(c, "camera.backend", choices, 0, &which), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "\"aravis\" is not one of \"v4l2\""));
	cl_config_destroy(c);
}

static void syntax_errors_and_files(void **state)
{
	(void)state;
	cl_config *c = (cl_config *)1;
	assert_int_equal(cl_config_parse("a = 1;\nb = ;\n", "bad.conf", &c), -CL_EFORMAT);
	assert_null(c);
	assert_non_null(strstr(cl_err_msg(), "bad.conf:2:"));
	assert_int_equal(cl_config_load("/nonexistent/cell.conf", &c), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/cell.conf"));
	assert_int_equal(cl_config_load(NULL, &c), -CL_EINVAL);
	char path[] = "/tmp/cl_test_config_XXXXXX";
	int fd = mkstemp(path);
	assert_true(fd >= 0);
	FILE *f = fdopen(fd, "w");
	fputs("x = 1.5e400;\n", f); /* overflows to inf: must not become a silent huge number */
	fclose(f);
	int rc = cl_config_load(path, &c);
	if (rc == 0) {
		double d;
		assert_int_equal(cl_config_double(c, "x", 0, -1e9, 1e9, &d), -CL_EFORMAT);
		cl_config_destroy(c);
	}
	char out[256];
	assert_int_equal(cl_config_parse("a = 1;", "/etc/clampless/cell.conf", &c), 0);
	assert_int_equal(cl_config_resolve_path(c, "models/plate.stl", out, sizeof out), 0);
	assert_string_equal(out, "/etc/clampless/models/plate.stl");
	assert_int_equal(cl_config_resolve_path(c, "/abs.stl", out, sizeof out), 0);
	assert_string_equal(out, "/abs.stl");
	cl_config_destroy(c);
	remove(path);
	cl_config_destroy(NULL);
}

static void overrides(void **state)
{
	(void)state;
	cl_config *c;
	assert_int_equal(cl_config_parse(text, "cell.conf", &c), 0);
	long long i;
	double d;
	const char *s;
	assert_int_equal(cl_config_override(c, "modbus.port=1600"), 0);
	assert_int_equal(cl_config_int(c, "modbus.port", 0, 1, 65535, &i), 0);
	assert_int_equal(i, 1600);
	assert_int_equal(cl_config_override(c, "camera.gain=3"), 0); /* an integer into a float key */
	assert_int_equal(cl_config_double(c, "camera.gain", 0, 0, 10, &d), 0);
	assert_true(d == 3);
	assert_int_equal(cl_config_override(c, "camera.backend=\"v4l2\""), 0);
	assert_int_equal(cl_config_string(c, "camera.backend", NULL, &s), 0);
	assert_string_equal(s, "v4l2");
	assert_int_equal(cl_config_override(c, "sim.fault.drop=true"), 0); /* new groups made on the way */
	bool b = false;
	assert_int_equal(cl_config_bool(c, "sim.fault.drop", false, &b), 0);
	assert_true(b);
	assert_int_equal(cl_config_override(c, "modbus.port=fast"), -CL_EFORMAT);
	assert_int_equal(cl_config_override(c, "noequals"), -CL_EINVAL);
	assert_int_equal(cl_config_override(c, "camera.backend.x=1"), -CL_EINVAL);
	cl_config_destroy(c);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(values_and_defaults),
		cmocka_unit_test(errors_name_file_line_key),
		cmocka_unit_test(syntax_errors_and_files),
		cmocka_unit_test(overrides),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
