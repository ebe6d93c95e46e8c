/* clamplessctl: diagnostics and offline tools for a clampless cell. */
#include "commands.h"

#include "clampless/log.h"

#include <stdio.h>
#include <string.h>

struct command {
	const char *name;
	int (*run)(int argc, char **argv);
	const char *summary;
};

static const struct command commands[] = {
	{ "version", cmd_version, "print the version and the backends built in" },
	{ "match", cmd_match, "find the known parts in a PLY cloud (offline), print the detections as JSON" },
	{ "sample", cmd_sample, "sample a model mesh to a PLY cloud at a pose, optionally only what a camera sees" },
	{ "extract", cmd_extract, "find the laser line in a PGM/PNG image, write CSV" },
	{ "stripe", cmd_stripe, "render a synthetic laser-stripe frame and its truth" },
	{ "calib", cmd_calib, "calibrate: camera intrinsics, camera on the pallet, laser plane in the tool" },
	{ "render", cmd_render, "render the simulated camera's frame of a scene for a laser pose" },
	{ "modbus", cmd_io, "talk to the cell's Modbus server directly (no daemon): status, pose stream, moves, outputs" },
	{ "status", cmd_status, "the daemon: cycle state, device counters, last cycle (--json for scripts)" },
	{ "frame", cmd_frame, "the daemon's last camera frame with the extracted line drawn on it, as PNG" },
	{ "cloud", cmd_cloud, "the daemon's last scan's point cloud, as PLY" },
	{ "view", cmd_view, "top view of a scan with the detected parts (from the daemon, or offline from files)" },
	{ "scan", cmd_scan, "the daemon sweeps and matches once (manual mode)" },
	{ "io", cmd_cellio, "the cell's inputs and outputs through the daemon; set one in manual mode" },
	{ "mode", cmd_mode, "the daemon's mode: manual (cycle paused, operator drives) or auto" },
	{ "reset", cmd_reset, "acknowledge the daemon's alarm" },
	{ "log", cmd_log, "the journal's last cycles (from the daemon or the journal file)" },
	{ "camera", cmd_camera, "open the configured camera directly, take frames: rate, drops, brightness, a PGM" },
};

static void usage(FILE *f)
{
	fprintf(f, "usage: clamplessctl COMMAND [ARGS...]   (clamplessctl COMMAND --help for its options)\n\n");
	for (size_t i = 0; i < sizeof commands / sizeof commands[0]; i++)
		fprintf(f, "  %-10s %s\n", commands[i].name, commands[i].summary);
}

int main(int argc, char **argv)
{
	if (argc < 2) {
		usage(stderr);
		return 2;
	}
	if (!strcmp(argv[1], "--help") || !strcmp(argv[1], "-h") || !strcmp(argv[1], "help")) {
		usage(stdout);
		return 0;
	}
	for (size_t i = 0; i < sizeof commands / sizeof commands[0]; i++)
		if (!strcmp(argv[1], commands[i].name))
			return commands[i].run(argc - 1, argv + 1);
	fprintf(stderr, "clamplessctl: unknown command '%s'\n", argv[1]);
	usage(stderr);
	return 2;
}
