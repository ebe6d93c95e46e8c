/* clamplessctl frame: the daemon's last (or a fresh) camera frame with its extracted laser line drawn on it. */
#include "commands.h"
#include "daemon_client.h"

#include "clampless/error.h"
#include "clampless/image.h"
#include "clampless/view.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl frame --out FILE.png [--fresh] [--raw FILE.png|.pgm] [--json] [--socket PATH]\n"
		   "  the last camera frame the daemon scanned, with the extracted line drawn on it (green; yellow where\n"
		   "  saturated, cyan where several peaks were seen) and the columns without a line ticked red at the top\n"
		   "  and bottom edges. Frames are kept only while the laser sweeps (a cycle's scan or `clamplessctl scan`).\n"
		   "  --out FILE.png   the picture\n"
		   "  --fresh          wait for the next scanned frame instead of the last one kept\n"
		   "  --raw FILE       also write the untouched 8-bit frame (.png or .pgm)\n"
		   "  --json           print the frame's metadata as JSON\n" DC_OPTS_HELP
		   "exit status: 0 ok, 1 failure (also: no frame yet), 2 usage, 3 daemon not reachable\n");
}

int cmd_frame(int argc, char **argv)
{
	struct dc_opts o;
	dc_opts_init(&o, 5000);
	const char *out = NULL, *raw = NULL;
	bool fresh = false;
	for (int i = 1; i < argc; i++) {
		if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		int t = dc_opt(&o, "frame", argc, argv, &i);
		if (t < 0)
			return EXIT_USAGE;
		if (t)
			continue;
		if (!strcmp(argv[i], "--fresh")) {
			fresh = true;
		} else if (!strcmp(argv[i], "--out") || !strcmp(argv[i], "--raw")) {
			if (i + 1 >= argc) {
				fprintf(stderr, "clamplessctl frame: %s needs a file name\n", argv[i]);
				return EXIT_USAGE;
			}
			*(!strcmp(argv[i], "--out") ? &out : &raw) = argv[i + 1];
			i++;
		} else {
			fprintf(stderr, "clamplessctl frame: unknown argument '%s'\n", argv[i]);
			usage(stderr);
			return EXIT_USAGE;
		}
	}
	if (!out) {
		fprintf(stderr, "clamplessctl frame: --out FILE.png is needed\n");
		usage(stderr);
		return EXIT_USAGE;
	}
	json_t *r = NULL;
	void *bin = NULL;
	size_t len = 0;
	int rc = dc_request(&o, "frame", "frame",
			    json_pack("{s:b, s:i}", "fresh", fresh, "timeout_ms", o.timeout_ms > 1000 ? o.timeout_ms - 500 : o.timeout_ms),
			    &r, &bin, &len);
	if (rc != EXIT_OK)
		return rc;
	json_int_t w = json_integer_value(json_object_get(r, "width")), h = json_integer_value(json_object_get(r, "height"));
	json_int_t n = json_integer_value(json_object_get(r, "profile_n"));
	if (w <= 0 || h <= 0 || n < 0 || n > 65536 || (size_t)(w * h + n * 5) != len) {
		fprintf(stderr, "clamplessctl frame: the daemon's frame does not add up (%lldx%lld, %lld profile entries, %zu bytes)\n",
			(long long)w, (long long)h, (long long)n, len);
		json_decref(r);
		free(bin);
		return EXIT_FAIL;
	}
	const uint8_t *pix = bin;
	cl_profile prof;
	cl_profile_init(&prof, n > 0 ? (uint32_t)n : 1);
	prof.n = (uint32_t)n;
	prof.along_rows = json_is_true(json_object_get(r, "along_rows"));
	uint32_t found = 0;
	for (json_int_t i = 0; i < n; i++) {
		float pos;
		memcpy(&pos, pix + w * h + i * 4, 4);
		prof.pts[i] = (cl_line_point){ .pos = pos, .flags = pix[w * h + n * 4 + i] };
		if (!isfinite(pos))
			prof.pts[i].flags &= (uint8_t)~CL_LINE_FOUND;
		found += (prof.pts[i].flags & CL_LINE_FOUND) != 0;
	}
	cl_view_image img;
	rc = cl_view_frame(pix, (uint32_t)w, (uint32_t)h, (size_t)w, &prof, &img);
	if (rc == 0)
		rc = cl_view_save_png(out, &img);
	cl_view_image_finish(&img);
	if (rc == 0 && raw) {
		cl_image im = { .width = (uint32_t)w, .height = (uint32_t)h, .stride = (size_t)w, .data = (uint8_t *)pix };
		rc = cl_image_save(raw, &im);
	}
	if (rc < 0) {
		fprintf(stderr, "clamplessctl frame: %s\n", cl_err_msg());
	} else if (o.json) {
		json_object_set_new(r, "line_found", json_integer(found));
		json_object_set_new(r, "out", json_string(out));
		dc_print_json(r);
	} else {
		printf("frame %lld: %lldx%lld, %.1f s old, line in %u of %lld %s -> %s\n",
		       (long long)json_integer_value(json_object_get(r, "frame_id")), (long long)w, (long long)h,
		       json_real_value(json_object_get(r, "age_ms")) / 1000, found, (long long)n, prof.along_rows ? "rows" : "columns",
		       out);
	}
	cl_profile_finish(&prof);
	json_decref(r);
	free(bin);
	return rc < 0 ? EXIT_FAIL : EXIT_OK;
}
