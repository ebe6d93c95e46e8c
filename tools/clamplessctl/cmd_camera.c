/* clamplessctl camera: open the camera of a configuration directly (not through the daemon), take frames and
 * say how they came: rate, drops, timestamps, brightness; optionally keep the last one as a PGM. For bringing
 * up a cell: is the camera there, does it stream cleanly at this packet size, is the exposure right. */
#include "commands.h"
#include "daemon_client.h"

#include "clampless/camera.h"
#include "clampless/config.h"
#include "clampless/error.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl camera [--config FILE] [--section NAME] [--frames N] [--exposure-us US]\n"
		   "                          [--save FILE.pgm]\n"
		   "  opens the camera directly (stop the daemon first: a GigE camera takes one controller), takes N\n"
		   "  frames (default 100) and prints the rate, the counters, the timestamp spacing and the brightness\n"
		   "  --config FILE     the cell configuration (default config/sim.conf)\n"
		   "  --section NAME    its camera group (default camera)\n"
		   "  --exposure-us US  set the exposure first\n"
		   "  --save FILE.pgm   write the last frame\n"
		   "exit status: 0 ok, 1 failure (no camera, frames dropped or timed out), 2 usage\n");
}

static int save_pgm(const char *path, const cl_frame *f)
{
	FILE *o = fopen(path, "wb");
	if (!o)
		return -1;
	fprintf(o, "P5\n%u %u\n255\n", f->width, f->height);
	for (uint32_t y = 0; y < f->height; y++)
		fwrite(f->data + (size_t)y * f->stride, 1, f->width, o);
	return fclose(o);
}

int cmd_camera(int argc, char **argv)
{
	const char *config = "config/sim.conf", *section = "camera", *save = NULL;
	long frames = 100;
	double exposure = -1;
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
			usage(stdout);
			return EXIT_OK;
		}
		if (i + 1 >= argc) {
			fprintf(stderr, "clamplessctl camera: '%s' needs a value or is unknown\n", a);
			usage(stderr);
			return EXIT_USAGE;
		}
		char *end = NULL;
		if (!strcmp(a, "--config"))
			config = argv[++i];
		else if (!strcmp(a, "--section"))
			section = argv[++i];
		else if (!strcmp(a, "--save"))
			save = argv[++i];
		else if (!strcmp(a, "--frames") && (frames = strtol(argv[++i], &end, 10), *end == 0 && frames > 0))
			;
		else if (!strcmp(a, "--exposure-us") && (exposure = strtod(argv[++i], &end), *end == 0 && exposure > 0))
			;
		else {
			fprintf(stderr, "clamplessctl camera: bad argument '%s %s'\n", a, argv[i]);
			usage(stderr);
			return EXIT_USAGE;
		}
	}
	cl_config *cfg = NULL;
	cl_camera *cam = NULL;
	int status = EXIT_FAIL;
	if (cl_config_load(config, &cfg) < 0 || cl_camera_open(NULL, cfg, section, &cam) < 0) {
		fprintf(stderr, "clamplessctl camera: %s\n", cl_err_msg());
		goto out;
	}
	if (exposure > 0 && cl_camera_control(cam, CL_CAMERA_EXPOSURE_US, exposure) < 0) {
		fprintf(stderr, "clamplessctl camera: %s\n", cl_err_msg());
		goto out;
	}
	if (cl_camera_start(cam) < 0) {
		fprintf(stderr, "clamplessctl camera: %s\n", cl_err_msg());
		goto out;
	}
	int64_t t_first = 0, t_prev = 0, t0 = cl_camera_now_ns();
	double gap_max = 0, mean_sum = 0;
	unsigned hist_sat = 0;
	long got = 0;
	cl_frame f;
	for (long n = 0; n < frames; n++) {
		int rc = cl_camera_next(cam, &f, 3000);
		if (rc < 0) {
			fprintf(stderr, "clamplessctl camera: frame %ld: %s\n", n, rc == -CL_ETIMEOUT ? "no frame in 3 s" : cl_err_msg());
			break;
		}
		if (got == 0)
			t_first = f.t_ns;
		else if ((double)(f.t_ns - t_prev) * 1e-6 > gap_max)
			gap_max = (double)(f.t_ns - t_prev) * 1e-6;
		t_prev = f.t_ns;
		uint64_t sum = 0;
		for (uint32_t y = 0; y < f.height; y += 8)
			for (uint32_t x = 0; x < f.width; x += 8) {
				uint8_t v = f.data[(size_t)y * f.stride + x];
				sum += v;
				hist_sat += v == 255;
			}
		mean_sum += (double)sum / (double)(((f.height + 7) / 8) * ((f.width + 7) / 8));
		got++;
		if (save && n == frames - 1 && save_pgm(save, &f) < 0)
			fprintf(stderr, "clamplessctl camera: cannot write %s\n", save);
		cl_camera_release(cam, &f);
	}
	double wall = (double)(cl_camera_now_ns() - t0) * 1e-9;
	cl_camera_stats st;
	cl_camera_stats_get(cam, &st);
	printf("camera %s (%s): %ld of %ld frames, %ux%u from %s\n", section, cl_camera_backend(cam), got, frames,
	       got ? f.width : 0, got ? f.height : 0, got ? cl_pixfmt_name(f.format) : "-");
	if (got > 1)
		printf("rate: %.1f fps by the camera's timestamps, %.1f fps received; longest gap %.1f ms\n",
		       (double)(got - 1) / ((double)(t_prev - t_first) * 1e-9), (double)got / wall, gap_max);
	if (got)
		printf("brightness: mean %.1f of 255, %u saturated samples (every 8th pixel)\n", mean_sum / (double)got,
		       hist_sat);
	printf("counters: complete %llu, incomplete %llu, lost %llu, resent packets %llu, timeouts %llu, id restarts %llu\n",
	       (unsigned long long)st.complete, (unsigned long long)st.incomplete, (unsigned long long)st.lost,
	       (unsigned long long)st.resent, (unsigned long long)st.timeouts, (unsigned long long)st.restarts);
	if (save && got == frames)
		printf("last frame: %s\n", save);
	status = got == frames && st.incomplete == 0 && st.lost == 0 ? EXIT_OK : EXIT_FAIL;
out:
	cl_camera_close(cam);
	cl_config_destroy(cfg);
	return status;
}
