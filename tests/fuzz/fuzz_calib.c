/* libFuzzer: the camera model file reader (cl_calib_load: OpenCV FileStorage YAML). */
#include "clampless/calib.h"
#include "fuzz_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	const char *path = fuzz_file(data, size, ".yml");
	cl_camera_model m;
	(void)cl_calib_load(path, &m, 1);
	(void)cl_calib_load(path, &m, 0);
	return 0;
}
