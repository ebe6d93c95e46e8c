/* libFuzzer: image loading as `clamplessctl extract` does it: cl_image_load (PGM/PNG through OpenCV), then the
 * laser line of the image with the default extractor, along columns and along rows. */
#include "clampless/image.h"
#include "clampless/laserline.h"
#include "fuzz_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	const char *path = fuzz_file(data, size, ".img");
	cl_image img;
	if (cl_image_load(path, &img) < 0)
		return 0;
	for (int rows = 0; rows < 2; rows++) {
		cl_laserline_params p = cl_laserline_params_default();
		p.along_rows = rows;
		cl_profile prof;
		if (cl_profile_init(&prof, rows ? img.height : img.width) == 0) {
			(void)cl_laserline_extract(&p, img.data, img.width, img.height, img.stride, &prof);
			cl_profile_finish(&prof);
		}
	}
	cl_image_finish(&img);
	return 0;
}
