/* libFuzzer: the model readers (clampless/mesh.h): STL binary and ASCII and PLY meshes by cl_mesh_read, and
 * PLY point clouds by cl_cloud_read_ply, each on the same file, then the checks a model load runs. */
#include "clampless/mesh.h"
#include "fuzz_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
	fuzz_quiet();
	const char *path = fuzz_file(data, size, ".model");
	cl_mesh m;
	if (cl_mesh_read(path, &m) == 0) {
		cl_mesh_stats st;
		double lo[3], hi[3], c[3];
		(void)cl_mesh_check(&m, &st);
		(void)cl_mesh_bbox(&m, lo, hi);
		(void)cl_mesh_area(&m);
		(void)cl_mesh_volume(&m);
		cl_mesh_centroid(&m, c);
		cl_mesh_finish(&m);
	}
	cl_cloud cl;
	if (cl_cloud_read_ply(path, &cl) == 0)
		cl_cloud_finish(&cl);
	return 0;
}
