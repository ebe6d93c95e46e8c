/* clamplessctl extract: the laser line of an image file, as CSV. */
#include "commands.h"

#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/image.h"
#include "clampless/laserline.h"
#include "clampless/log.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static int cmp_double(const void *a, const void *b)
{
	double x = *(const double *)a, y = *(const double *)b;
	return x < y ? -1 : x > y;
}

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl extract IMAGE [--out FILE] [--config FILE] [--rows] [--repeat N]\n"
		   "  finds the laser line in an 8-bit mono PGM or PNG image, one crossing per column, and writes\n"
		   "  CSV: column,row,peak,width,quality (row empty where the column has no line)\n"
		   "  --out FILE     write the CSV there instead of standard output\n"
		   "  --config FILE  take the extractor's parameters from the file's laserline { ... } group\n"
		   "  --rows         one crossing per row (a camera turned 90 deg); the first field is then the row\n"
		   "  --repeat N     extract N times and log the median time (the first run pays for cold caches)\n");
}

int cmd_extract(int argc, char **argv)
{
	const char *in = NULL, *out_path = NULL, *cfg_path = NULL;
	int rows = 0;
	long repeat = 1;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return 0;
		} else if (!strcmp(argv[i], "--out") || !strcmp(argv[i], "--config")) {
			if (i + 1 >= argc) {
				fprintf(stderr, "clamplessctl extract: %s needs a file name\n", argv[i]);
				return 2;
			}
			*(!strcmp(argv[i], "--out") ? &out_path : &cfg_path) = argv[i + 1];
			i++;
		} else if (!strcmp(argv[i], "--rows")) {
			rows = 1;
		} else if (!strcmp(argv[i], "--repeat")) {
			char *end = NULL;
			repeat = i + 1 < argc ? strtol(argv[i + 1], &end, 10) : 0;
			if (!end || *end || repeat < 1 || repeat > 100000) {
				fprintf(stderr, "clamplessctl extract: --repeat needs a count in [1, 100000]\n");
				return 2;
			}
			i++;
		} else if (argv[i][0] == '-' && argv[i][1]) {
			fprintf(stderr, "clamplessctl extract: unknown option '%s'\n", argv[i]);
			usage(stderr);
			return 2;
		} else if (!in) {
			in = argv[i];
		} else {
			fprintf(stderr, "clamplessctl extract: one image only ('%s' is extra)\n", argv[i]);
			return 2;
		}
	}
	if (!in) {
		usage(stderr);
		return 2;
	}

	cl_laserline_params p = cl_laserline_params_default();
	if (cfg_path) {
		cl_config *cfg;
		if (cl_config_load(cfg_path, &cfg) < 0) {
			fprintf(stderr, "clamplessctl extract: %s\n", cl_err_msg());
			return 1;
		}
		int rc = cl_laserline_params_from_config(cfg, "laserline", &p);
		cl_config_destroy(cfg);
		if (rc < 0) {
			fprintf(stderr, "clamplessctl extract: %s\n", cl_err_msg());
			return 1;
		}
	}
	if (rows)
		p.along_rows = 1;

	cl_image img;
	if (cl_image_load(in, &img) < 0) {
		fprintf(stderr, "clamplessctl extract: %s\n", cl_err_msg());
		return 1;
	}
	cl_profile prof;
	int rc = cl_profile_init(&prof, p.along_rows ? img.height : img.width);
	double ms = 0;
	double *times = rc == 0 ? malloc(sizeof(double) * (size_t)repeat) : NULL;
	if (rc == 0 && !times)
		rc = cl_errorf(-ENOMEM, "out of memory");
	for (long k = 0; rc >= 0 && k < repeat; k++) {
		struct timespec t0, t1;
		clock_gettime(CLOCK_MONOTONIC, &t0);
		rc = cl_laserline_extract(&p, img.data, img.width, img.height, img.stride, &prof);
		clock_gettime(CLOCK_MONOTONIC, &t1);
		times[k] = (t1.tv_sec - t0.tv_sec) * 1e3 + (t1.tv_nsec - t0.tv_nsec) * 1e-6;
	}
	if (rc >= 0) {
		qsort(times, (size_t)repeat, sizeof *times, cmp_double);
		ms = times[repeat / 2];
	}
	free(times);
	if (rc < 0) {
		fprintf(stderr, "clamplessctl extract: %s: %s\n", in, cl_err_msg());
		cl_profile_finish(&prof);
		cl_image_finish(&img);
		return 1;
	}
	int found = rc;
	FILE *f = out_path ? fopen(out_path, "w") : stdout;
	if (!f) {
		fprintf(stderr, "clamplessctl extract: %s: %s\n", out_path, strerror(errno));
		cl_profile_finish(&prof);
		cl_image_finish(&img);
		return 1;
	}
	fprintf(f, "column,row,peak,width,quality\n");
	for (uint32_t i = 0; i < prof.n; i++) {
		const cl_line_point *q = &prof.pts[i];
		if (q->flags & CL_LINE_FOUND)
			fprintf(f, "%u,%.4f,%.1f,%.2f,%u\n", i, q->pos, q->peak, q->width, q->quality);
		else
			fprintf(f, "%u,,,,0\n", i);
	}
	int bad = ferror(f);
	if (out_path && fclose(f) != 0)
		bad = 1;
	else if (!out_path && fflush(f) != 0)
		bad = 1;
	if (bad) {
		fprintf(stderr, "clamplessctl extract: %s: write failed\n", out_path ? out_path : "stdout");
		rc = 1;
	} else {
		cl_info("extract: %s: %ux%u, line in %d of %u %s, %.3f ms%s (%s)", in, img.width, img.height, found,
			prof.n, p.along_rows ? "rows" : "columns", ms, repeat > 1 ? " median" : "",
			cl_laserline_estimator_name(p.estimator));
		rc = 0;
	}
	cl_profile_finish(&prof);
	cl_image_finish(&img);
	return rc;
}
