/* The cell simulator's renderer: ms per 1600x1200 frame of a pallet with 8 of the shipped parts over a sweep,
 * against the same frame with the laser off (ambient, noise and 8-bit conversion of every pixel: the part no
 * scene can avoid), and against the frame period the camera runs at.
 * Also the BVH build and the ray throughput. One figure a line: `bench: <name> <value> <unit>`. */
#include "clampless/bvh.h"
#include "clampless/camera_model.h"
#include "clampless/error.h"
#include "clampless/render.h"
#include "clampless/scene.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

enum { W = 1600, H = 1200 };

static double now_ms(void)
{
	struct timespec t;
	clock_gettime(CLOCK_MONOTONIC, &t);
	return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

static int cmp_double(const void *a, const void *b)
{
	double x = *(const double *)a, y = *(const double *)b;
	return x < y ? -1 : x > y;
}

static double median(double *v, int n)
{
	qsort(v, (size_t)n, sizeof *v, cmp_double);
	return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

int main(void)
{
	const double pallet[2] = { 350, 260 };
	cl_scene *s;
	const char *files[] = { "config/models/plate.stl", "config/models/bracket.stl", "config/models/pin.stl" };
	if (cl_scene_create(pallet, &s) < 0)
		return 1;
	for (int i = 0; i < 3; i++)
		if (cl_scene_load_model(s, NULL, files[i]) < 0) {
			fprintf(stderr, "bench_render: %s (run from the repository's top folder)\n", cl_err_msg());
			return 1;
		}
	int models[8] = { 0, 1, 2, 0, 1, 2, 0, 1 };
	if (cl_scene_place_random(s, models, 8, 11, 5.0) != 8) {
		fprintf(stderr, "bench_render: %s\n", cl_err_msg());
		return 1;
	}
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	cl_render_params p;
	cl_render_params_default(&p);
	cl_renderer *r;
	if (cl_renderer_create(&cam, &p, &r) < 0)
		return 1;
	double t0 = now_ms();
	cl_renderer_set_scene(r, s);
	double build_ms = now_ms() - t0;
	uint8_t *img = malloc(W * H);
	const cl_tf T_T_L = { .r = { -0.5, 0, 0.8660254037844386, 0, 1, 0, -0.8660254037844386, 0, -0.5 }, .t = { 80, 0, 50 } };
	enum { N = 100 };
	double ms[N], base[N];
	unsigned long rays = 0;
	for (int i = 0; i < N; i++) {
		cl_tf T_P_T = { .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 }, .t = { -235 + 4.0 * i, 130, 300 } };
		cl_tf T_P_L = cl_tf_mul(&T_P_T, &T_T_L);
		cl_render_stats st;
		t0 = now_ms();
		cl_renderer_render(r, &T_P_L, (uint64_t)i, img, W, &st);
		ms[i] = now_ms() - t0;
		rays += st.samples + st.lit_seen; /* a shadow ray per step, an occlusion ray per lit one (upper bound) */
		t0 = now_ms();
		cl_renderer_render(r, NULL, (uint64_t)i, img, W, NULL); /* the laser off: the whole-frame pass alone */
		base[i] = now_ms() - t0;
	}
	double m = median(ms, N), b = median(base, N), worst = ms[N - 1];
	/* rays alone: shadow rays from the pallet to an emitter, through the parts */
	float *tris;
	int32_t *owner;
	uint32_t nt;
	cl_bvh *bvh;
	cl_scene_triangles(s, 1, &tris, &owner, &nt);
	cl_bvh_create(tris, nt, &bvh);
	const int NR = 200000;
	int hits = 0;
	t0 = now_ms();
	for (int i = 0; i < NR; i++) {
		double o[3] = { 175 + 160 * sin(i * 0.37), 130 + 120 * cos(i * 0.11), 0.01 }, d[3] = { 0, 0, 1 };
		cl_bvh_hit h;
		hits += cl_bvh_nearest(bvh, o, d, 0, 1e4, &h);
	}
	double ray_ns = (now_ms() - t0) * 1e6 / NR;
	printf("bench: render.ms_per_frame %.3f ms\n", m);
	printf("bench: render.ms_per_frame_max %.3f ms\n", worst);
	printf("bench: render.laser_off_ms %.3f ms\n", b);
	printf("bench: render.ratio_to_laser_off %.2f x\n", m / b);
	printf("bench: render.frame_budget_at_100fps %.2f x\n", m / 10.0);
	printf("bench: render.bvh_build_ms %.3f ms\n", build_ms);
	printf("bench: render.triangles %u count\n", nt);
	printf("bench: render.ns_per_ray %.1f ns\n", ray_ns);
	printf("bench: render.rays_per_frame %.0f count\n", (double)rays / N);
	(void)hits;
	cl_bvh_destroy(bvh);
	free(tris);
	free(owner);
	free(img);
	cl_renderer_destroy(r);
	cl_scene_destroy(s);
	return 0;
}
