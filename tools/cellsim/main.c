/* cellsim: the simulated cell. A GigE Vision camera and a Modbus TCP robot, gripper and conveyor on loopback,
 * with the true pose of every part; docs/cellsim.md. */
#include "sim.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <errno.h>
#include <getopt.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>


static void usage(FILE *f)
{
	fprintf(f,
		"usage: cellsim --config FILE [--scene FILE | --seed N] [--modbus-port P] [--truth FILE] [--report FILE]\n"
		"               [--control PATH] [--parts N] [--fps F] [--packet-loss R] [--fault NAME]... [--no-camera]\n"
		"               [--set KEY=VALUE]...\n"
		"  --config FILE     the cell configuration (config/sim.conf): cell geometry, sim, modbus sections\n"
		"  --scene FILE      the first pallet from a scene JSON file instead of a random one\n"
		"  --seed N          seed of the random pallets (default sim.seed)\n"
		"  --modbus-port P   Modbus TCP port on 127.0.0.1 (default modbus.port; 0 = a free one, printed)\n"
		"  --truth FILE      write the true part poses of the pallet at the stop here (rewritten per pallet)\n"
		"  --report FILE     at exit, the picks and places with their errors, as JSON\n"
		"  --control PATH    a Unix socket taking fault commands at run time (docs/cellsim.md)\n"
		"  --fault NAME      switch a fault on from the start: stall, vacuum_loss, camera_stop_mid_sweep, estop,\n"
		"                    nudge, camera_slow\n"
		"  --no-camera       no GigE Vision camera (Modbus only)\n"
		"  --can-fd N        send the CAN position stream (docs/can.md) on inherited datagram socket N\n"
		"  --set KEY=VALUE   override a configuration key (sim.render.noise_sigma=0, sim.laser_always_on=true)\n"
		"Prints 'cellsim: ready camera=ADDR serial=S modbus=127.0.0.1:PORT ...' when ready; SIGINT/SIGTERM end it.\n");
}

int main(int argc, char **argv)
{
	static const struct option opts[] = {
		{ "config", required_argument, NULL, 'c' },   { "scene", required_argument, NULL, 's' },
		{ "seed", required_argument, NULL, 'S' },     { "modbus-port", required_argument, NULL, 'p' },
		{ "truth", required_argument, NULL, 't' },    { "report", required_argument, NULL, 'r' },
		{ "control", required_argument, NULL, 'C' },  { "parts", required_argument, NULL, 'n' },
		{ "fps", required_argument, NULL, 'f' },      { "packet-loss", required_argument, NULL, 'l' },
		{ "fault", required_argument, NULL, 'F' },    { "no-camera", no_argument, NULL, 'N' },
		{ "set", required_argument, NULL, 'o' },      { "help", no_argument, NULL, 'h' },
		{ "can-fd", required_argument, NULL, 'K' },
		{ 0 } };
	const char *config = NULL, *scene = NULL, *report = NULL, *control = NULL, *truth = NULL;
	long long seed = -1, port = -1, parts = -1, can_fd = -1;
	double fps = -1, loss = -1;
	bool no_camera = false;
	const char *faults[8], *sets[32];
	int n_faults = 0, n_sets = 0;
	int c;
	char *end;
	while ((c = getopt_long(argc, argv, "h", opts, NULL)) != -1) {
		switch (c) {
		case 'c': config = optarg; break;
		case 's': scene = optarg; break;
		case 't': truth = optarg; break;
		case 'r': report = optarg; break;
		case 'C': control = optarg; break;
		case 'N': no_camera = true; break;
		case 'o':
			if (n_sets < 32)
				sets[n_sets++] = optarg;
			break;
		case 'F':
			if (n_faults < 8)
				faults[n_faults++] = optarg;
			break;
		case 'S': case 'p': case 'n': case 'K':
			errno = 0;
			long long v = strtoll(optarg, &end, 10);
			if (errno || *end || v < 0 || (c == 'p' && v > 65535)) {
				fprintf(stderr, "cellsim: --%s: expected a non-negative integer, got '%s'\n",
					c == 'S' ? "seed" : c == 'p' ? "modbus-port" : c == 'K' ? "can-fd" : "parts", optarg);
				return 2;
			}
			*(c == 'S' ? &seed : c == 'p' ? &port : c == 'K' ? &can_fd : &parts) = v;
			break;
		case 'f': case 'l':
			*(c == 'f' ? &fps : &loss) = strtod(optarg, &end);
			if (*end || (c == 'f' ? !(fps > 0 && fps <= 200) : !(loss >= 0 && loss <= 1))) {
				fprintf(stderr, "cellsim: --%s: out of range: '%s'\n", c == 'f' ? "fps" : "packet-loss", optarg);
				return 2;
			}
			break;
		case 'h': usage(stdout); return 0;
		default: usage(stderr); return 2;
		}
	}
	if (!config || optind < argc || (scene && seed >= 0)) {
		if (scene && seed >= 0)
			fprintf(stderr, "cellsim: --scene and --seed exclude each other\n");
		usage(stderr);
		return 2;
	}
	cl_config *cfg;
	if (cl_config_load(config, &cfg) < 0) {
		fprintf(stderr, "cellsim: %s\n", cl_err_msg());
		return 1;
	}
	/* every thread inherits the blocked signals; main takes them with sigwait */
	sigset_t sigs;
	sigemptyset(&sigs);
	sigaddset(&sigs, SIGINT);
	sigaddset(&sigs, SIGTERM);
	pthread_sigmask(SIG_BLOCK, &sigs, NULL);
	signal(SIGPIPE, SIG_IGN);

	static struct sim s;
	if (truth)
		snprintf(s.truth_path, sizeof s.truth_path, "%s", truth);
	int rc = 1, bound = 0;
	/* command-line settings go in before the pallet is built */
	char ov[64];
	if (seed >= 0) {
		snprintf(ov, sizeof ov, "sim.seed=%lld", seed);
		if (cl_config_override(cfg, ov) < 0)
			goto err_cfg;
	}
	for (int i = 0; i < n_sets; i++)
		if (cl_config_override(cfg, sets[i]) < 0)
			goto err_cfg;
	if (parts >= 0) {
		snprintf(ov, sizeof ov, "sim.parts=%lld", parts);
		if (cl_config_override(cfg, ov) < 0)
			goto err_cfg;
	}
	if (sim_init(&s, cfg, scene) < 0)
		goto err_sim;
	s.can_fd = (int)can_fd;
	if (fps > 0)
		s.cfg.fps = fps;
	if (loss >= 0)
		s.cfg.packet_loss = loss;
	if (control)
		snprintf(s.cfg.control_path, sizeof s.cfg.control_path, "%s", control);
	for (int i = 0; i < n_faults; i++) {
		bool *f = !strcmp(faults[i], "stall") ? &s.faults.stall
			: !strcmp(faults[i], "vacuum_loss") ? &s.faults.vacuum_loss
			: !strcmp(faults[i], "camera_stop_mid_sweep") ? &s.faults.camera_stop_mid_sweep
			: !strcmp(faults[i], "estop") ? &s.faults.estop
			: !strcmp(faults[i], "nudge") ? &s.faults.nudge
			: !strcmp(faults[i], "camera_slow") ? &s.faults.camera_slow : NULL;
		if (!f) {
			cl_errorf(-CL_EINVAL, "--fault: unknown fault '%s' (stall, vacuum_loss, camera_stop_mid_sweep, estop, nudge, "
				  "camera_slow)",
				  faults[i]);
			goto err_sim;
		}
		*f = true;
	}
	if (modbus_server_start(&s, port >= 0 ? (int)port : s.cfg.port, &bound) < 0)
		goto err_sim;
	if (!no_camera && camera_start(&s) < 0)
		goto err_modbus;
	printf("cellsim: ready camera=%s serial=%s modbus=127.0.0.1:%d control=%s parts=%d pallet=%d fps=%.1f\n",
	       no_camera ? "none" : s.cfg.address, s.cfg.serial, bound, s.cfg.control_path[0] ? s.cfg.control_path : "none",
	       s.scene->n_parts, s.pallet, s.cfg.fps);
	fflush(stdout);
	int sig;
	sigwait(&sigs, &sig);
	cl_info("cellsim: %s, stopping", sig == SIGINT ? "SIGINT" : "SIGTERM");
	rc = 0;
	camera_stop(&s);
err_modbus:
	modbus_server_stop();
	camera_shutdown();
	if (rc == 0) {
		char *json = sim_report_json(&s);
		if (report && json) {
			FILE *f = fopen(report, "w");
			if (!f || fputs(json, f) < 0 || fclose(f) != 0) {
				fprintf(stderr, "cellsim: %s: %s\n", report, strerror(errno));
				rc = 1;
			}
		}
		free(json);
		sim_report_human(&s, stdout);
		fflush(stdout);
	}
err_sim:
	if (rc)
		fprintf(stderr, "cellsim: %s\n", cl_err_msg());
	sim_finish(&s);
	cl_config_destroy(cfg);
	return rc;
err_cfg:
	fprintf(stderr, "cellsim: %s\n", cl_err_msg());
	cl_config_destroy(cfg);
	return 1;
}
