/* Pictures: the top view marks the known part's outline where its pose puts it and the unexplained blob as
 * unknown; the frame picture draws the line on its rows and ticks the columns without one; detections JSON. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/view.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

/* A box mesh w x d x h, centred in x and y, z from 0 to h. */
static void box_mesh(cl_mesh *m, double w, double d, double h)
{
	assert_int_equal(cl_mesh_init(m, 8, 12), 0);
	for (int i = 0; i < 8; i++) {
		m->vertices[3 * i + 0] = (float)((i & 1 ? 0.5 : -0.5) * w);
		m->vertices[3 * i + 1] = (float)((i & 2 ? 0.5 : -0.5) * d);
		m->vertices[3 * i + 2] = (float)(i & 4 ? h : 0);
	}
	static const uint32_t t[36] = { 0, 2, 1, 1, 2, 3, 4, 5, 6, 5, 7, 6, 0, 1, 4, 1, 5, 4,
					2, 6, 3, 3, 6, 7, 0, 4, 2, 2, 4, 6, 1, 3, 5, 3, 7, 5 };
	memcpy(m->triangles, t, sizeof t);
}

static void push(cl_cloud *c, double x, double y, double z)
{
	float p[3] = { (float)x, (float)y, (float)z };
	assert_int_equal(cl_cloud_push(c, p, NULL), 0);
}

static const uint8_t *px(const cl_view_image *img, const cl_view_info *info, double x, double y)
{
	int u = (int)floor((x - info->x_min) / info->mm_per_px), v = (int)floor((info->y_max - y) / info->mm_per_px);
	assert_true(u >= 0 && v >= 0 && u < (int)img->width && v < (int)info->map_height);
	return img->data + ((size_t)v * img->width + (size_t)u) * 3;
}

/* Any pixel of colour (b, g, r) within radius px of (x, y). */
static int near_colour(const cl_view_image *img, const cl_view_info *info, double x, double y, int radius, int b, int g,
		       int r)
{
	int u0 = (int)floor((x - info->x_min) / info->mm_per_px), v0 = (int)floor((info->y_max - y) / info->mm_per_px);
	for (int v = v0 - radius; v <= v0 + radius; v++)
		for (int u = u0 - radius; u <= u0 + radius; u++) {
			if (u < 0 || v < 0 || u >= (int)img->width || v >= (int)info->map_height)
				continue;
			const uint8_t *p = img->data + ((size_t)v * img->width + (size_t)u) * 3;
			if (p[0] == b && p[1] == g && p[2] == r)
				return 1;
		}
	return 0;
}

static void scene(cl_cloud *c, const cl_tf *T_P_M)
{
	assert_int_equal(cl_cloud_init(c, 1 << 16, false), 0);
	for (double x = 0; x <= 200; x += 1)
		for (double y = 0; y <= 150; y += 1)
			push(c, x, y, 0);
	/* the box's top face at its pose */
	for (double a = -19.75; a < 20; a += 0.5)
		for (double b = -9.75; b < 10; b += 0.5) {
			double m[3] = { a, b, 10 }, q[3];
			cl_tf_apply(T_P_M, m, q);
			push(c, q[0], q[1], q[2]);
		}
	/* an unknown round blob, 5 mm high, at (150, 100) */
	for (double a = -8; a <= 8; a += 0.5)
		for (double b = -8; b <= 8; b += 0.5)
			if (a * a + b * b <= 64)
				push(c, 150 + a, 100 + b, 5);
}

static void draws_top_view(void **state)
{
	(void)state;
	double t[3] = { 60, 50, 0 };
	cl_tf T = cl_tf_from_rpy(0, 0, 30 * M_PI / 180, t);
	cl_cloud cloud;
	scene(&cloud, &T);
	cl_mesh box;
	box_mesh(&box, 40, 20, 10);
	cl_view_part part = { .name = "plate", .T_P_M = T, .confidence = 0.93, .mesh = &box };

	cl_view_params p;
	cl_view_params_default(&p);
	cl_view_image img;
	cl_view_info info;
	assert_int_equal(cl_view_top(&cloud, &part, 1, &p, &img, &info), 0);
	assert_float_equal(info.mm_per_px, 0.5, 1e-12);
	assert_true(img.width >= 400 && img.height > info.map_height);
	assert_int_equal(info.unknown_marked, 1);
	assert_float_equal(info.z_max, 10, 1e-6);
	/* the pallet is grey, the part's top is the top of the colour scale (turbo: dark red), the blob midway */
	const uint8_t *pal = px(&img, &info, 20, 130);
	assert_int_equal(pal[0], 60);
	assert_int_equal(pal[1], 60);
	double mt[3] = { -12, -7, 10 }, pt[3]; /* on the top face, clear of the label at the centre */
	cl_tf_apply(&T, mt, pt);
	const uint8_t *top = px(&img, &info, pt[0], pt[1]);
	assert_true(top[2] > 100 && top[0] < 60); /* red, little blue */
	const uint8_t *mid = px(&img, &info, 153, 96);
	assert_true(mid[1] > 150); /* the middle of turbo is green-yellow */
	/* the outline (green) passes through the box's corners as the pose puts them, not elsewhere */
	double corners[4][2] = { { 20, 10 }, { -20, 10 }, { -20, -10 }, { 20, -10 } };
	for (int k = 0; k < 4; k++) {
		double m[3] = { corners[k][0], corners[k][1], 0 }, q[3];
		cl_tf_apply(&T, m, q);
		assert_true(near_colour(&img, &info, q[0], q[1], 3, 80, 255, 80));
	}
	assert_false(near_colour(&img, &info, 150, 40, 6, 80, 255, 80));
	/* a box marks the blob (red) */
	assert_true(near_colour(&img, &info, 150 + 9, 100, 4, 40, 40, 255));
	char path[] = "/tmp/test_view_XXXXXX.png";
	int fd = mkstemps(path, 4);
	assert_true(fd >= 0);
	close(fd);
	assert_int_equal(cl_view_save_png(path, &img), 0);
	if (getenv("CL_VIEW_KEEP"))
		cl_view_save_png(getenv("CL_VIEW_KEEP"), &img);
	FILE *f = fopen(path, "rb");
	uint8_t hdr[24];
	assert_int_equal(fread(hdr, 1, 24, f), 24);
	fclose(f);
	assert_memory_equal(hdr, "\x89PNG\r\n\x1a\n", 8);
	uint32_t w = (uint32_t)hdr[16] << 24 | hdr[17] << 16 | hdr[18] << 8 | hdr[19];
	uint32_t h = (uint32_t)hdr[20] << 24 | hdr[21] << 16 | hdr[22] << 8 | hdr[23];
	assert_int_equal(w, img.width);
	assert_int_equal(h, img.height);
	unlink(path);
	assert_true(cl_view_save_png("/nonexistent-dir/x.png", &img) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent-dir/x.png"));
	cl_view_image_finish(&img);

	/* without the detection the part is one more unknown blob */
	assert_int_equal(cl_view_top(&cloud, NULL, 0, &p, &img, &info), 0);
	assert_int_equal(info.unknown_marked, 2);
	cl_view_image_finish(&img);
	/* a detection without its mesh: a marker, still drawn */
	part.mesh = NULL;
	part.ambiguous = true;
	assert_int_equal(cl_view_top(&cloud, &part, 1, &p, &img, &info), 0);
	assert_true(near_colour(&img, &info, 60, 50, 2, 0, 140, 255)); /* orange: ambiguous */
	cl_view_image_finish(&img);

	/* the same scene measured 0.9 mm high (a pallet a little off z = 0): still the pallet, not a blob */
	for (size_t i = 0; i < cloud.n; i++)
		cloud.xyz[3 * i + 2] += 0.9f;
	part.mesh = &box;
	part.ambiguous = false;
	part.T_P_M.t[2] += 0.9;
	assert_int_equal(cl_view_top(&cloud, &part, 1, &p, &img, &info), 0);
	assert_float_equal(info.pallet_z, 0.9, 0.01);
	assert_int_equal(info.unknown_marked, 1);
	pal = px(&img, &info, 20, 130);
	assert_int_equal(pal[0], 60);
	cl_view_image_finish(&img);

	/* a huge region is scaled down to max_side */
	p.x_min = -5000;
	p.x_max = 5000;
	p.y_min = 0;
	p.y_max = 100;
	assert_int_equal(cl_view_top(&cloud, NULL, 0, &p, &img, &info), 0);
	assert_true(img.width <= 4000);
	assert_true(info.mm_per_px > 2.4);
	cl_view_image_finish(&img);
	/* bad input */
	cl_cloud empty = { 0 };
	cl_view_params_default(&p);
	assert_int_equal(cl_view_top(&empty, NULL, 0, &p, &img, &info), -CL_EEMPTY);
	p.mm_per_px = 0;
	assert_int_equal(cl_view_top(&cloud, NULL, 0, &p, &img, &info), -CL_EINVAL);
	assert_int_equal(cl_view_top(NULL, NULL, 0, NULL, &img, &info), -CL_EINVAL);
	cl_mesh_finish(&box);
	cl_cloud_finish(&cloud);
}

static void parses_detections(void **state)
{
	(void)state;
	const char *ok = "{\"detections\":[{\"model\":\"pin\",\"T_P_M\":[1,0,0,10, 0,1,0,20, 0,0,1,3, 0,0,0,1],"
			 "\"confidence\":0.8,\"ambiguous\":false,\"file\":\"/x/pin.stl\"},"
			 "{\"model\":\"plate\",\"T_P_M\":[0,-1,0,0, 1,0,0,0, 0,0,1,0, 0,0,0,1],\"ambiguous\":true}],"
			 "\"unknown_clusters\":2,\"time_ms\":5}";
	cl_view_part *parts;
	int unknown = -1;
	assert_int_equal(cl_view_parts_parse(ok, strlen(ok), "d.json", &parts, &unknown), 2);
	assert_int_equal(unknown, 2);
	assert_string_equal(parts[0].name, "pin");
	assert_string_equal(parts[0].file, "/x/pin.stl");
	assert_float_equal(parts[0].T_P_M.t[0], 10, 1e-12);
	assert_float_equal(parts[0].T_P_M.t[1], 20, 1e-12);
	assert_float_equal(parts[0].confidence, 0.8, 1e-12);
	assert_true(parts[1].ambiguous);
	double x[3] = { 1, 0, 0 }, y[3];
	cl_tf_apply(&parts[1].T_P_M, x, y);
	assert_float_equal(y[1], 1, 1e-12); /* row-major: x goes to y */
	free(parts);
	const char *bad[] = { "nope", "{}", "{\"detections\":[{\"T_P_M\":[]}]}",
			      "{\"detections\":[{\"model\":\"a\",\"T_P_M\":[1,2,3]}]}",
			      "{\"detections\":[{\"model\":\"a\",\"T_P_M\":[2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}",
			      "{\"detections\":[{\"model\":\"a\",\"T_P_M\":[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1],"
			      "\"confidence\":\"high\"}]}" };
	for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
		assert_true(cl_view_parts_parse(bad[i], strlen(bad[i]), "d.json", &parts, NULL) < 0);
		assert_non_null(strstr(cl_err_msg(), "d.json"));
		assert_null(parts);
	}
}

static void draws_frame(void **state)
{
	(void)state;
	uint32_t w = 64, h = 48;
	uint8_t *pix = calloc((size_t)w * h, 1);
	for (uint32_t i = 0; i < w * h; i++)
		pix[i] = 30;
	cl_profile prof;
	assert_int_equal(cl_profile_init(&prof, w), 0);
	prof.n = w;
	for (uint32_t u = 0; u < w; u++) {
		bool gap = u >= 10 && u < 15;
		prof.pts[u] = (cl_line_point){ .pos = gap ? NAN : 20.3f + 0.1f * (float)u, .flags = gap ? 0 : CL_LINE_FOUND };
	}
	cl_view_image img;
	assert_int_equal(cl_view_frame(pix, w, h, w, &prof, &img), 0);
	assert_int_equal(img.width, w);
	assert_int_equal(img.height, h);
	for (uint32_t u = 0; u < w; u++) {
		const uint8_t *top = img.data + (size_t)u * 3, *bot = img.data + ((size_t)(h - 1) * w + u) * 3;
		bool gap = u >= 10 && u < 15;
		assert_int_equal(top[2] == 255 && top[1] == 0, gap);
		assert_int_equal(bot[2] == 255 && bot[1] == 0, gap);
		if (!gap) {
			int v = (int)lround(20.3 + 0.1 * u);
			const uint8_t *p = img.data + ((size_t)v * w + u) * 3;
			assert_int_equal(p[1], 255);
			assert_int_equal(p[0], 0);
			const uint8_t *q = img.data + ((size_t)(v + 3) * w + u) * 3; /* the frame itself, grey */
			assert_int_equal(q[0], 30);
			assert_int_equal(q[1], 30);
		}
	}
	cl_view_image_finish(&img);
	/* no profile: just the frame; bad input: an error */
	assert_int_equal(cl_view_frame(pix, w, h, w, NULL, &img), 0);
	assert_int_equal(img.data[0], 30);
	cl_view_image_finish(&img);
	assert_int_equal(cl_view_frame(pix, w, h, w - 1, &prof, &img), -CL_EINVAL);
	assert_int_equal(cl_view_frame(NULL, w, h, w, &prof, &img), -CL_EINVAL);
	cl_view_image_finish(NULL);
	cl_profile_finish(&prof);
	free(pix);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(draws_top_view),
		cmocka_unit_test(parses_detections),
		cmocka_unit_test(draws_frame),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
