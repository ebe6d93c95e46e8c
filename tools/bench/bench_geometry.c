/* Geometry speed on one core: undistort + triangulate a 1600-column profile (and the cell's 1200-row one),
 * points per second, projection and undistortion per point, a profile through the ring; each against the
 * cost of copying the same profile, measured in the same run (the machine is shared: read the ratios). */
#include "clampless/camera_model.h"
#include "clampless/posesync.h"
#include "clampless/ringbuf.h"
#include "clampless/triangulate.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static double now_s(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int cmp_d(const void *a, const void *b)
{
	double x = *(const double *)a, y = *(const double *)b;
	return (x > y) - (x < y);
}

/* The fastest of `reps` timed batches of `inner` calls, in seconds per call. */
#define TIME_BEST(result, reps, inner, ...)                                                                  \
	do {                                                                                                   \
		double ts_[reps];                                                                              \
		for (int r_ = 0; r_ < (reps); r_++) {                                                          \
			double t0_ = now_s();                                                                  \
			for (int i_ = 0; i_ < (inner); i_++) {                                                 \
				__VA_ARGS__;                                                                        \
			}                                                                                      \
			ts_[r_] = (now_s() - t0_) / (inner);                                                   \
		}                                                                                              \
		qsort(ts_, (reps), sizeof(double), cmp_d);                                                     \
		(result) = ts_[0]; /* the fastest batch: least disturbed by the other tenants */                                                                    \
	} while (0)

static volatile double sink;

int main(void)
{
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	/* a laser plane across the image rows (line along u): one crossing per column, 1600 columns */
	double a = 35 * M_PI / 180;
	cl_plane pl = { .n = { 0, cos(a), sin(a) }, .d = -cos(a) * 130 };
	cl_line_point *pts = calloc(1600, sizeof *pts);
	cl_profile prof = { .n = 1600, .capacity = 1600, .along_rows = 0, .pts = pts };
	for (int u = 0; u < 1600; u++) {
		/* where this column sees the plane on a 0..40 mm ramp: cut the column's centre ray family */
		double best = 600, bd = 1e9;
		for (double v = 0; v < 1200; v += 0.5) {
			double p[3];
			if (cl_triangulate_pixel(&cam, &pl, u, v, p, NULL) == 0) {
				double d = fabs(p[2] - 40.0 * u / 1600);
				if (d < bd) {
					bd = d;
					best = v;
				}
			}
		}
		pts[u] = (cl_line_point){ .pos = (float)best, .peak = 200, .width = 3, .quality = 200,
					  .flags = CL_LINE_FOUND };
	}
	cl_triangulate_params par;
	cl_triangulate_params_default(&par);
	cl_profile3d *out = calloc(1, cl_profile3d_size(1600));
	out->capacity = 1600;
	int kept = cl_triangulate_profile(&cam, &par, &pl, &prof, out);
	if (kept < 1500) {
		fprintf(stderr, "bench_geometry: only %d of 1600 points triangulated\n", kept);
		return 1;
	}

	double t_copy, t_tri, t_tri0, t_proj, t_und, t_ring;
	cl_line_point *copy = calloc(1600, sizeof *copy);
	TIME_BEST(t_copy, 101, 200, {
		memcpy(copy, pts, 1600 * sizeof *pts);
		sink += copy[i_ % 1600].pos;
	});
	TIME_BEST(t_tri, 101, 20, { sink += cl_triangulate_profile(&cam, &par, &pl, &prof, out); });
	/* through the precomputed undistortion map */
	cl_undistort_map *map;
	double t0 = now_s();
	if (cl_undistort_map_create(&cam, &map) < 0)
		return 1;
	double t_map_build = now_s() - t0, t_tri_map, t_und_map;
	cl_triangulate_params par_map = par;
	par_map.map = map;
	TIME_BEST(t_tri_map, 101, 20, { sink += cl_triangulate_profile(&cam, &par_map, &pl, &prof, out); });
	TIME_BEST(t_und_map, 101, 20000, {
		double xy[2];
		cl_undistort_map_lookup(map, (double)(i_ % 1600), 10.5 + (i_ & 1023), xy);
		sink += xy[0];
	});
	/* without distortion: the Newton steps' share */
	cl_camera_model pin = cam;
	memset(pin.dist, 0, sizeof pin.dist);
	TIME_BEST(t_tri0, 101, 20, { sink += cl_triangulate_profile(&pin, &par, &pl, &prof, out); });
	TIME_BEST(t_proj, 101, 20000, {
		double p[3] = { 100 + (i_ & 127), 50 + (i_ & 63), 10 }, uv[2];
		cl_camera_project(&cam, p, uv);
		sink += uv[0];
	});
	TIME_BEST(t_und, 101, 20000, {
		double xy[2];
		cl_camera_undistort(&cam, (double)(i_ % 1600), 10.5 + (i_ & 1023), xy);
		sink += xy[0];
	});
	/* the cell's layout: 1200 rows */
	cl_line_point *rows = calloc(1200, sizeof *rows);
	cl_profile rprof = { .n = 1200, .capacity = 1200, .along_rows = 1, .pts = rows };
	for (int v = 0; v < 1200; v++)
		rows[v] = (cl_line_point){ .pos = 700.0f + 0.05f * v, .quality = 200, .flags = CL_LINE_FOUND };
	double t_rows;
	TIME_BEST(t_rows, 101, 20, { sink += cl_triangulate_profile(&cam, &par, &pl, &rprof, out); });
	/* triangulate straight into a ring slot, consume it by copying it out */
	cl_ringbuf *rb;
	if (cl_ringbuf_create(cl_profile3d_size(1600), 64, &rb) < 0)
		return 1;
	cl_profile3d *back = calloc(1, cl_profile3d_size(1600));
	TIME_BEST(t_ring, 101, 20, {
		cl_profile3d *slot = cl_ringbuf_claim(rb);
		slot->capacity = 1600;
		cl_triangulate_profile(&cam, &par, &pl, &prof, slot);
		cl_ringbuf_publish(rb);
		const cl_profile3d *got = cl_ringbuf_peek(rb);
		memcpy(back, got, cl_profile3d_size(got->n));
		cl_ringbuf_release(rb);
		sink += back->n;
	});

	/* the per-frame pose: a 1 kHz history of 4096 samples, a lookup between two of them */
	cl_posesync *ps;
	cl_posesync_params pp;
	cl_posesync_params_default(&pp);
	if (cl_posesync_create(&pp, &ps) < 0)
		return 1;
	double z[3] = { 0, 0, 1 };
	for (int i = 0; i < 4096; i++) {
		double tr[3] = { 0.1 * i, 0, 300 };
		cl_tf T = cl_tf_from_axis_angle(z, 1e-3 * i, tr);
		cl_posesync_push(ps, (int64_t)i * 1000000, &T);
	}
	double t_pose, t_clk;
	TIME_BEST(t_pose, 101, 2000, {
		cl_tf T;
		cl_posesync_at(ps, 1000000000ll + (int64_t)(i_ % 1000) * 1777777, &T);
		sink += T.t[0];
	});
	cl_clocksync *cs;
	if (cl_clocksync_create(512, 0, &cs) < 0)
		return 1;
	int64_t cam_t = 0;
	TIME_BEST(t_clk, 101, 200, {
		cam_t += 10000000;
		cl_clocksync_add(cs, cam_t, cam_t + 5000000 + (i_ * 7919) % 300000);
		int64_t h;
		cl_clocksync_to_host(cs, cam_t, &h);
		sink += (double)h;
	});
	cl_clocksync_destroy(cs);
	cl_posesync_destroy(ps);

	printf("bench: geometry_copy_profile_1600 %.3f us\n", t_copy * 1e6);
	printf("bench: geometry_triangulate_profile_1600 %.3f us\n", t_tri * 1e6);
	printf("bench: geometry_triangulate_vs_copy %.1f x\n", t_tri / t_copy);
	printf("bench: geometry_triangulate_points_per_s %.3g points/s\n", kept / t_tri);
	printf("bench: geometry_triangulate_profile_1600_map %.3f us\n", t_tri_map * 1e6);
	printf("bench: geometry_triangulate_map_vs_copy %.1f x\n", t_tri_map / t_copy);
	printf("bench: geometry_triangulate_map_points_per_s %.3g points/s\n", kept / t_tri_map);
	printf("bench: geometry_map_speedup_vs_newton %.2f x\n", t_tri / t_tri_map);
	printf("bench: geometry_undistort_map_build %.1f ms\n", t_map_build * 1e3);
	printf("bench: geometry_undistort_map_point %.1f ns\n", t_und_map * 1e9);
	printf("bench: geometry_triangulate_profile_1600_nodist %.3f us\n", t_tri0 * 1e6);
	printf("bench: geometry_triangulate_profile_1200_rows %.3f us\n", t_rows * 1e6);
	printf("bench: geometry_undistort_point %.1f ns\n", t_und * 1e9);
	printf("bench: geometry_project_point %.1f ns\n", t_proj * 1e9);
	printf("bench: geometry_triangulate_into_ring_and_out %.3f us\n", t_ring * 1e6);
	printf("bench: geometry_posesync_lookup %.1f ns\n", t_pose * 1e9);
	printf("bench: geometry_clocksync_add_and_map_512 %.2f us\n", t_clk * 1e6);
	printf("bench: geometry_frame_budget_share_100fps %.2f %%\n", (t_tri + t_pose + t_clk) / 0.01 * 100);
	cl_undistort_map_destroy(map);
	cl_ringbuf_destroy(rb);
	free(back);
	free(rows);
	free(copy);
	free(out);
	free(pts);
	return sink == 12345.678 ? 2 : 0;
}
