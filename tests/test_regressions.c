/* Regressions: every input the fuzzers (tests/fuzz/, `make fuzz`) found to crash, leak or misbehave, kept as a
 * test of what clampless must answer instead. The inputs are inline (the originals, as libFuzzer wrote them, are
 * in tests/fuzz/regressions/; the fixed ones are also in the seed corpora, so `make fuzz` replays them). */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

/* The Modbus client's status decoding is static: reach it as tests/fuzz/fuzz_modbus.c does. */
#include "../drivers/io_modbus.c"

#include "clampless/calib.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/log.h"

#include <stdio.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

/* libconfig 1.5 leaks its scanner's string buffer on a string cut off by a syntax error (see
 * tests/fuzz/lsan.supp): not ours, so LeakSanitizer (make check SAN=1) is told to ignore it. */
const char *__lsan_default_suppressions(void);
const char *__lsan_default_suppressions(void)
{
	return "leak:strbuf_append\nleak:libconfig_yylex\n";
}

static char *write_temp(const void *data, size_t n, const char *suffix)
{
	char *path = malloc(64);
	assert_non_null(path);
	snprintf(path, 64, "/tmp/clampless-regress.XXXXXX%s", suffix);
	int fd = mkstemps(path, (int)strlen(suffix));
	assert_true(fd >= 0);
	assert_int_equal(write(fd, data, n), (ssize_t)n);
	close(fd);
	return path;
}

/* fuzz_calib: a camera file whose top level is not a map made OpenCV throw out of cl_calib_load (an uncaught
 * C++ exception through a C entry point: abort). Now -CL_EFORMAT naming the file and the fault. */
static void calib_root_not_map(void **state)
{
	(void)state;
	static const unsigned char crash[] = "%YAML:1.0\n--\0\0\0\0\0" "1.0\n--\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0"
					     "\0\0\0\0\0\0\0\0\0\0a: [ 1., 2., 3\016 ]\n";
	static const char seq[] = "%YAML:1.0\n---\n- 1\n- 2\n";
	static const char scalar[] = "%YAML:1.0\n---\n42\n";
	const struct {
		const void *data;
		size_t n;
	} cases[] = { { crash, sizeof crash - 1 }, { seq, sizeof seq - 1 }, { scalar, sizeof scalar - 1 } };
	for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
		char *path = write_temp(cases[i].data, cases[i].n, ".yml");
		cl_camera_model m;
		int rc = cl_calib_load(path, &m, 1);
		assert_true(rc < 0);
		assert_non_null(strstr(cl_err_msg(), path));
		unlink(path);
		free(path);
	}
}

/* fuzz_calib: a mangled camera file on which OpenCV's FileStorage threw std::length_error (not a cv::Exception)
 * out of cl_calib_load: abort. Now no exception leaves the C entry point. */
static void calib_std_exception(void **state)
{
	(void)state;
	static const char yml[] = "%YAML:1.0\n"
				"---\n"
				"# clera poinTs into &he pallet freme, mm\n"
				"image_width: 6400\n"
				"image_height: 1200\n"
				"camera_matrix: !!opencv-matrix\n"
				"   rows: 3\n"
				"   cols: ls: 3\n"
				"   dt: d\n"
				"   : [ 5.5555555555555557e+03, 0., 7.99500001, 0., 0., 0   cols:";
	char *path = write_temp(yml, sizeof yml - 1, ".yml");
	cl_camera_model m;
	assert_true(cl_calib_load(path, &m, 1) < 0);
	assert_true(cl_calib_load(path, &m, 0) < 0);
	assert_non_null(strstr(cl_err_msg(), path));
	unlink(path);
	free(path);
}

static void put_f32(uint16_t *r, float v)
{
	cl_cellmap_put_f32(r, v);
}

static void status_block(uint16_t r[CL_IR_COUNT], const float pose[7])
{
	memset(r, 0, sizeof(uint16_t) * CL_IR_COUNT);
	r[CL_IR_MAGIC] = CL_CELLMAP_MAGIC;
	r[CL_IR_VERSION] = CL_CELLMAP_VERSION;
	r[CL_IR_STATE] = CL_STATE_IDLE;
	for (int i = 0; i < 7; i++)
		put_f32(r + CL_IR_POSE + 2 * i, pose[i]);
}

/* fuzz_modbus: a status block with the flange at z = 3.9e35 mm (finite floats, a unit quaternion) decoded as
 * a valid pose, although the client refuses to send any target beyond 1e6 mm. Now the block is garbage. */
static void modbus_status_pose_out_of_range(void **state)
{
	(void)state;
	/* The fuzzer's block, word for word (big-endian registers as on the wire). */
	static const uint16_t crash[CL_IR_COUNT] = { 17228, 1, 1, 0, 3, 0, 3, 21, 5, 66, 51200, 67, 18432,
						     67, 38400, 63, 31382, 0, 16256, 16, 0, 0, 0, 0, 0, 0 };
	struct cl_cell_status st;
	char why[256];
	assert_int_equal(decode_status(crash, &st, why, sizeof why), -1);
	assert_non_null(strstr(why, "out of range"));

	uint16_t r[CL_IR_COUNT];
	const float far[7] = { 100, 200, 2e6f, 1, 0, 0, 0 };
	status_block(r, far);
	assert_int_equal(decode_status(r, &st, why, sizeof why), -1);
	/* The bound is the client's own: 1e6 mm still decodes, and to the pose sent. */
	const float edge[7] = { -1e6f, 0, 300, 1, 0, 0, 0 };
	status_block(r, edge);
	assert_int_equal(decode_status(r, &st, why, sizeof why), 0);
	assert_true(st.T_W_T.t[0] == -1e6 && st.T_W_T.t[2] == 300);
	assert_true(st.state == CL_STATE_IDLE);
}

/* fuzz_config: a string literal cut off by the end of a line (`mode = "fast"; };` inside an unterminated
 * `"non = ...`) leaked inside libconfig. clampless must still answer with the file and line. */
static void config_unterminated_string(void **state)
{
	(void)state;
	static const char text[] = "modbus = { port = 70000; host = 5; };\n"
				   "daemocnclude \"non = { mode = \"fast\"; };\n";
	cl_config *cfg = NULL;
	int rc = cl_config_parse(text, "fuzz.conf", &cfg);
	assert_true(rc < 0);
	assert_null(cfg);
	assert_non_null(strstr(cl_err_msg(), "fuzz.conf:2"));
	/* a run of quotes: libconfig's lexer leaked a token's copy */
	assert_true(cl_config_parse("\"\"\"\"\"\"\"\"\"\"\"\"\"\"\n", "quotes.conf", &cfg) < 0);
	assert_null(cfg);
	assert_non_null(strstr(cl_err_msg(), "quotes.conf:"));
}

/* fuzz_calib: a matrix whose rows field is garbage read as a huge count: OpenCV allocated rows x cols (16 GB)
 * before reading the three numbers of data. Now refused before OpenCV decodes the matrix. */
static void calib_matrix_size_lies(void **state)
{
	(void)state;
	static const char yml[] = "%YAML:1.0\n---\nimage_width: 10\nimage_height: 10\n"
				  "camera_matrix: !!opencv-matrix\n   rows: 2000000000\n   cols: 3\n   dt: d\n"
				  "   data: [ 1., 2., 3. ]\n";
	char *path = write_temp(yml, sizeof yml - 1, ".yml");
	cl_camera_model m;
	assert_int_equal(cl_calib_load(path, &m, 1), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "camera_matrix"));
	assert_non_null(strstr(cl_err_msg(), "rows and cols"));
	unlink(path);
	free(path);
}

/* fuzz_calib: OpenCV 4.6's FileStorage::open never returned on a 403-byte mangled camera file (reduced: an
 * indented key, then a line like "abc-"; tests/fuzz/regressions/calib_opencv_slow_open.yml). Now the YAML is
 * checked line by line first and the bad line named; OpenCV never sees it. */
static void calib_opencv_endless_parse(void **state)
{
	(void)state;
	static const char reduced[] = "%YAML:1.0\n s:3\nncv-\n";
	char *path = write_temp(reduced, sizeof reduced - 1, ".yml");
	cl_camera_model m;
	assert_int_equal(cl_calib_load(path, &m, 1), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), path));
	assert_non_null(strstr(cl_err_msg(), ":2:"));
	unlink(path);
	free(path);
	assert_int_equal(cl_calib_load("tests/fuzz/regressions/calib_opencv_slow_open.yml", &m, 1),
			 -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "calib_opencv_slow_open.yml:6:"));
	/* what the check lets through: comments, blank lines, a list over several lines, CRLF line ends */
	static const char fine[] = "%YAML:1.0\r\n---\r\n# a comment\r\n\r\nimage_width: 64 # trailing\r\n"
				   "image_height: 48\r\ncamera_matrix: !!opencv-matrix\r\n   rows: 3\r\n   cols: 3\r\n"
				   "   dt: d\r\n   data: [ 100., 0., 31.5,\r\n       0., 100., 23.5,\r\n"
				   "       0., 0., 1. ]\r\ndistortion_coefficients: !!opencv-matrix\r\n   rows: 1\r\n"
				   "   cols: 5\r\n   dt: d\r\n   data: [ 0., 0., 0., 0., 0. ]\r\n";
	path = write_temp(fine, sizeof fine - 1, ".yml");
	assert_int_equal(cl_calib_load(path, &m, 1), 0);
	assert_int_equal(m.width, 64);
	assert_true(fabs(m.fx - 100.0) < 1e-12);
	unlink(path);
	free(path);
	/* an unclosed list runs to the end of the file */
	static const char open_list[] = "%YAML:1.0\nimage_width: 64\nimage_height: 48\nx: [ 1, 2,\n";
	path = write_temp(open_list, sizeof open_list - 1, ".yml");
	assert_int_equal(cl_calib_load(path, &m, 1), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "not closed"));
	unlink(path);
	free(path);
}

int main(void)
{
	cl_log_set_level(CL_LOG_ERR);
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(calib_root_not_map),
		cmocka_unit_test(calib_matrix_size_lies),
		cmocka_unit_test(calib_std_exception),
		cmocka_unit_test(calib_opencv_endless_parse),
		cmocka_unit_test(modbus_status_pose_out_of_range),
		cmocka_unit_test(config_unterminated_string),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
