/* cellsim end to end: the program is started on free ports (Modbus on port 0, the GigE Vision camera on
 * 127.0.0.1) and driven the way the daemon drives a cell: a libmodbus client speaks docs/modbus.md, the Aravis
 * backend of camera.h receives its frames, the control socket flips the fault switches, and the report it writes
 * at SIGTERM is checked against what the test did. Tests run in order and share the one simulator. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/bvh.h"
#include "clampless/camera.h"
#include "clampless/cell.h"
#include "clampless/cellmap.h"
#include "clampless/config.h"
#include "clampless/error.h"
#include "clampless/laserline.h"
#include "clampless/recipe.h"
#include "clampless/render.h"
#include "clampless/scene.h"
#include "clampless/triangulate.h"

#include <errno.h>
#include <fcntl.h>
#include <jansson.h>
#include <math.h>
#include <modbus.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#define CONFIG "config/sim.conf"
#define SEED "6"

static struct {
	int camera; /* cellsim runs its camera (the GigE Vision port was free) */
	cl_camera *cam; /* the one open, so that a failed test does not leave it holding the device */
	pid_t pid;
	int out_fd;
	int port;
	char dir[32], ctl[64], truth[64], report[64];
	modbus_t *mb;
	cl_config *cfg;
	cl_cell_geometry geo;
	cl_recipe *recipe;
	cl_scene *scene; /* the truth */
	uint16_t seq;
} T;

static double now_s(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void sleep_ms(int ms)
{
	usleep((useconds_t)ms * 1000);
}

/* ---- the simulator process ---- */

static int start_sim(void)
{
	const char *build = getenv("CL_BUILD") ? getenv("CL_BUILD") : "build";
	char exe[256];
	snprintf(exe, sizeof exe, "%s/cellsim", build);
	int p[2];
	if (pipe(p) < 0)
		return -1;
	T.pid = fork();
	if (T.pid == 0) {
		dup2(p[1], 1);
		close(p[0]);
		execl(exe, exe, "--config", CONFIG, "--modbus-port", "0", "--seed", SEED, "--control", T.ctl, "--truth",
		      T.truth, "--report", T.report, "--set", "sim.conveyor.leave_s=0.3", "--set",
		      "sim.conveyor.transfer_s=0.6", T.camera ? NULL : "--no-camera", (char *)NULL);
		fprintf(stderr, "exec %s: %s\n", exe, strerror(errno));
		_exit(127);
	}
	close(p[1]);
	T.out_fd = p[0];
	/* the ready line, within 20 s */
	char line[512];
	size_t len = 0;
	double t0 = now_s();
	while (now_s() - t0 < 20) {
		struct pollfd pf = { .fd = T.out_fd, .events = POLLIN };
		if (poll(&pf, 1, 200) <= 0)
			continue;
		ssize_t n = read(T.out_fd, line + len, sizeof line - 1 - len);
		if (n <= 0)
			break;
		len += (size_t)n;
		line[len] = 0;
		char *r = strstr(line, "cellsim: ready ");
		char *m = r ? strstr(r, "modbus=127.0.0.1:") : NULL;
		if (m && strchr(m, '\n')) {
			T.port = atoi(m + strlen("modbus=127.0.0.1:"));
			return T.port > 0 ? 0 : -1;
		}
	}
	fprintf(stderr, "cellsim did not get ready: '%.*s'\n", (int)len, line);
	return -1;
}

static int mb_connect(void)
{
	if (T.mb) {
		modbus_close(T.mb);
		modbus_free(T.mb);
	}
	T.mb = modbus_new_tcp("127.0.0.1", T.port);
	modbus_set_slave(T.mb, CL_CELLMAP_UNIT_ID);
	modbus_set_response_timeout(T.mb, 1, 0);
	return modbus_connect(T.mb);
}

static int gvcp_port_busy(void)
{
	int s = socket(AF_INET, SOCK_DGRAM, 0);
	struct sockaddr_in a = { .sin_family = AF_INET, .sin_port = htons(3956) };
	a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
	int busy = bind(s, (struct sockaddr *)&a, sizeof a) < 0 && errno == EADDRINUSE;
	close(s);
	return busy;
}

static int group_setup(void **state)
{
	(void)state;
	/* the GigE Vision control port 3956 on 127.0.0.1 is one per host: take the tests' lock (test_camera_aravis)
	 * and wait for the port; a process outside the lock holding it leaves this run without the camera */
	int fd = open("/tmp/clampless-gige-127.0.0.1.lock", O_RDWR | O_CREAT, 0666);
	if (fd < 0 || flock(fd, LOCK_EX) < 0)
		return -1;
	for (int i = 0; i < 100 && gvcp_port_busy(); i++)
		sleep_ms(100);
	T.camera = !gvcp_port_busy();
	if (!T.camera)
		fprintf(stderr, "test_cellsim: 127.0.0.1:3956 is held by a process outside the lock: no camera this run\n");
	snprintf(T.dir, sizeof T.dir, "/tmp/test_cellsim_XXXXXX");
	if (!mkdtemp(T.dir))
		return -1;
	snprintf(T.ctl, sizeof T.ctl, "%s/ctl", T.dir);
	snprintf(T.truth, sizeof T.truth, "%s/truth.json", T.dir);
	snprintf(T.report, sizeof T.report, "%s/report.json", T.dir);
	if (cl_config_load(CONFIG, &T.cfg) < 0 || cl_cell_geometry_from_config(T.cfg, "cell", &T.geo) < 0 ||
	    cl_recipe_load("config/recipes/demo.json", &T.recipe) < 0) {
		fprintf(stderr, "%s\n", cl_err_msg());
		return -1;
	}
	if (start_sim() < 0 || mb_connect() < 0)
		return -1;
	if (cl_scene_create(T.geo.pallet_size, &T.scene) < 0)
		return -1;
	for (int i = 0; i < T.recipe->n_models; i++)
		if (cl_scene_load_model(T.scene, T.recipe->models[i].name, T.recipe->models[i].file) < 0)
			return -1;
	if (cl_scene_read_json(T.scene, T.truth) < 6) {
		fprintf(stderr, "truth: %s\n", cl_err_msg());
		return -1;
	}
	return 0;
}

static int group_teardown(void **state)
{
	(void)state;
	cl_camera_close(T.cam);
	if (T.pid > 0) {
		kill(T.pid, SIGKILL);
		waitpid(T.pid, NULL, 0);
	}
	if (T.mb) {
		modbus_close(T.mb);
		modbus_free(T.mb);
	}
	unlink(T.truth);
	unlink(T.report);
	unlink(T.ctl);
	rmdir(T.dir);
	cl_scene_destroy(T.scene);
	cl_recipe_destroy(T.recipe);
	cl_config_destroy(T.cfg);
	return 0;
}

/* One control-socket command; the reply line. */
static void ctl(const char *cmd, char *reply, size_t n)
{
	int fd = socket(AF_UNIX, SOCK_STREAM, 0);
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	snprintf(a.sun_path, sizeof a.sun_path, "%s", T.ctl);
	assert_int_equal(connect(fd, (struct sockaddr *)&a, sizeof a), 0);
	char line[256];
	snprintf(line, sizeof line, "%s\n", cmd);
	assert_true(write(fd, line, strlen(line)) == (ssize_t)strlen(line));
	size_t len = 0;
	while (len < n - 1) {
		ssize_t r = read(fd, reply + len, n - 1 - len);
		if (r <= 0)
			break;
		len += (size_t)r;
		if (memchr(reply, '\n', len))
			break;
	}
	reply[len] = 0;
	close(fd);
	if (strncmp(reply, "ok", 2))
		fail_msg("control '%s': %s", cmd, reply);
}

/* ---- the map ---- */

struct status {
	uint16_t ir[CL_IR_COUNT];
	cl_tf pose;
};

static void status(struct status *st)
{
	assert_int_equal(modbus_read_input_registers(T.mb, 0, CL_IR_COUNT, st->ir), CL_IR_COUNT);
	assert_int_equal(cl_cellmap_get_pose(st->ir + CL_IR_POSE, "pose", &st->pose), 0);
}

/* Write the whole command block in one FC16, the way docs/modbus.md says; returns its seq. */
static uint16_t command(int code, double speed, const cl_tf *a, const cl_tf *b, uint16_t seq)
{
	uint16_t blk[CL_HR_CMD_NREGS] = { 0 };
	blk[CL_HR_CMD_CODE] = (uint16_t)code;
	cl_cellmap_put_f32(blk + CL_HR_CMD_SPEED, (float)speed);
	cl_tf id = cl_tf_identity();
	cl_cellmap_put_pose(blk + CL_HR_CMD_POSE_A, a ? a : &id);
	cl_cellmap_put_pose(blk + CL_HR_CMD_POSE_B, b ? b : &id);
	blk[CL_HR_CMD_SEQ] = seq;
	assert_int_equal(modbus_write_registers(T.mb, CL_HR_CMD_FIRST, CL_HR_CMD_NREGS, blk), CL_HR_CMD_NREGS);
	return seq;
}

/* A new command: acknowledged by the time the write's reply came (rule 1). Returns the result. */
static int send_cmd(int code, double speed, const cl_tf *a, const cl_tf *b)
{
	struct status st;
	status(&st);
	T.seq = cl_cellmap_seq_next(st.ir[CL_IR_ACK_SEQ]);
	command(code, speed, a, b, T.seq);
	status(&st);
	assert_int_equal(st.ir[CL_IR_ACK_SEQ], T.seq);
	return st.ir[CL_IR_RESULT];
}

static void wait_done(uint16_t seq, double timeout_s)
{
	struct status st;
	double t0 = now_s();
	do {
		status(&st);
		if (st.ir[CL_IR_DONE_SEQ] == seq) {
			assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_DONE);
			return;
		}
		assert_int_not_equal(st.ir[CL_IR_STATE], CL_STATE_FAULT);
		sleep_ms(10);
	} while (now_s() - t0 < timeout_s);
	fail_msg("seq %u not done within %.1f s (state %u)", seq, timeout_s, st.ir[CL_IR_STATE]);
}

static void move(int code, const cl_tf *target, double speed)
{
	assert_int_equal(send_cmd(code, speed, target, NULL), CL_RESULT_ACCEPTED);
	wait_done(T.seq, 10);
}

static int input(int di)
{
	uint8_t v[CL_DI_COUNT];
	assert_int_equal(modbus_read_input_bits(T.mb, 0, CL_DI_COUNT, v), CL_DI_COUNT);
	return v[di];
}

static void coil(int c, int on)
{
	assert_int_equal(modbus_write_bit(T.mb, c, on), 1);
}

static void map_and_handshake(void **state)
{
	(void)state;
	struct status st;
	status(&st);
	assert_int_equal(st.ir[CL_IR_MAGIC], CL_CELLMAP_MAGIC);
	assert_int_equal(st.ir[CL_IR_VERSION], CL_CELLMAP_VERSION);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_IDLE);
	assert_true(input(CL_DI_PALLET_IN_POS));
	assert_true(input(CL_DI_ROBOT_READY));
	assert_false(input(CL_DI_VACUUM_OK));
	assert_int_equal(st.ir[CL_IR_INPUTS], (1 << CL_DI_PALLET_IN_POS) | (1 << CL_DI_ROBOT_READY));
	/* home: 400 mm above the pallet's centre, tool down */
	assert_true(fabs(st.pose.t[2] - (T.geo.T_W_P.t[2] + 400)) < 1e-3);
	uint32_t t_a = cl_cellmap_get_u32(st.ir + CL_IR_TIME_MS);
	sleep_ms(50);
	status(&st);
	uint32_t t_b = cl_cellmap_get_u32(st.ir + CL_IR_TIME_MS);
	assert_true(t_b - t_a >= 40 && t_b - t_a < 1000); /* the robot's clock runs in ms */

	/* a straight move: acknowledged before the reply, moving on a straight line, done at the target */
	cl_tf start = st.pose, target = st.pose;
	target.t[0] += 100;
	target.t[1] -= 50;
	assert_int_equal(send_cmd(CL_CMD_MOVE_LINEAR, 250, &target, NULL), CL_RESULT_ACCEPTED);
	uint16_t seq = T.seq;
	status(&st);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_MOVING);
	/* the same block again with the same seq: nothing (rule 2); a new one while moving: BUSY */
	command(CL_CMD_MOVE_LINEAR, 250, &start, NULL, seq);
	status(&st);
	assert_int_equal(st.ir[CL_IR_ACK_SEQ], seq);
	assert_int_equal(st.ir[CL_IR_RESULT], CL_RESULT_ACCEPTED);
	sleep_ms(150);
	status(&st);
	double along = (st.pose.t[0] - start.t[0]) / 100.0;
	assert_true(along > 0.05 && along < 0.95);
	assert_true(fabs((start.t[1] - st.pose.t[1]) / 50.0 - along) < 1e-3); /* on the line */
	assert_int_equal(send_cmd(CL_CMD_MOVE_LINEAR, 250, &start, NULL), CL_RESULT_BUSY);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_MOVING); /* a rejection changes nothing */
	wait_done(seq, 5);
	status(&st);
	assert_true(cl_tf_dist_between(&st.pose, &target) < 1e-3);
	/* the done command written again after a "reconnect": still not run twice */
	assert_int_equal(mb_connect(), 0);
	uint16_t done = st.ir[CL_IR_DONE_SEQ], ack = st.ir[CL_IR_ACK_SEQ];
	command(CL_CMD_MOVE_LINEAR, 250, &start, NULL, ack);
	status(&st);
	assert_int_equal(st.ir[CL_IR_DONE_SEQ], done);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_DONE);
	assert_true(cl_tf_dist_between(&st.pose, &target) < 1e-3);

	/* rejections: a zero speed, an unknown code, out of reach, a quaternion that is not unit */
	assert_int_equal(send_cmd(CL_CMD_MOVE_LINEAR, 0, &start, NULL), CL_RESULT_BAD_ARG);
	assert_int_equal(send_cmd(77, 100, &start, NULL), CL_RESULT_UNKNOWN_CMD);
	cl_tf far = start;
	far.t[0] = 5000;
	assert_int_equal(send_cmd(CL_CMD_MOVE_TO, 100, &far, NULL), CL_RESULT_UNREACHABLE);
	uint16_t blk[CL_HR_CMD_NREGS] = { 0 };
	blk[CL_HR_CMD_CODE] = CL_CMD_MOVE_TO;
	cl_cellmap_put_f32(blk + CL_HR_CMD_SPEED, 100);
	cl_cellmap_put_pose(blk + CL_HR_CMD_POSE_A, &start);
	cl_cellmap_put_f32(blk + CL_HR_CMD_POSE_A + 6, 2.0f); /* qw = 2 */
	status(&st);
	blk[CL_HR_CMD_SEQ] = T.seq = cl_cellmap_seq_next(st.ir[CL_IR_ACK_SEQ]);
	assert_int_equal(modbus_write_registers(T.mb, 0, CL_HR_CMD_NREGS, blk), CL_HR_CMD_NREGS);
	status(&st);
	assert_int_equal(st.ir[CL_IR_RESULT], CL_RESULT_BAD_ARG);
	/* outside the map: an exception, not a crash */
	uint16_t r[4];
	assert_int_equal(modbus_read_input_registers(T.mb, CL_IR_COUNT, 4, r), -1);
	assert_int_equal(mb_connect(), 0);

	/* ABORT mid-motion: stops there, the aborted command never done */
	assert_int_equal(send_cmd(CL_CMD_MOVE_LINEAR, 100, &start, NULL), CL_RESULT_ACCEPTED);
	uint16_t moving = T.seq;
	sleep_ms(100);
	assert_int_equal(send_cmd(CL_CMD_ABORT, 1, NULL, NULL), CL_RESULT_ACCEPTED);
	status(&st);
	assert_int_equal(st.ir[CL_IR_DONE_SEQ], T.seq);
	assert_int_not_equal(st.ir[CL_IR_DONE_SEQ], moving);
	cl_tf stopped = st.pose;
	sleep_ms(100);
	status(&st);
	assert_true(cl_tf_dist_between(&st.pose, &stopped) < 1e-6);
	assert_true(cl_tf_dist_between(&st.pose, &start) > 10);
	move(CL_CMD_HOME, NULL, 1000);
}

/* ---- pick and place ---- */

/* The flange pose that puts the cup on grasp g of part i: T_W_P * T_P_M * T_M_G * inv(T_T_G), shifted back
 * along the cup's axis by `back` mm. */
static cl_tf flange_for(const cl_tf *T_P_G, double back)
{
	cl_tf T_P_Gb = *T_P_G;
	for (int k = 0; k < 3; k++)
		T_P_Gb.t[k] -= back * T_P_G->r[3 * k + 2];
	cl_tf T_W_G = cl_tf_mul(&T.geo.T_W_P, &T_P_Gb), T_G_T = cl_tf_inv(&T.geo.T_T_G);
	return cl_tf_mul(&T_W_G, &T_G_T);
}

/* A part of `model` (or any) lying so that one of its grasps points the cup straight down; skip parts in *used. */
static int graspable(int *grasp_step, int *grasp_index, cl_tf *T_P_G, int skip)
{
	for (int i = 0; i < T.scene->n_parts; i++) {
		if (i == skip)
			continue;
		int rm = cl_recipe_model_index(T.recipe, T.scene->models[T.scene->parts[i].model].name);
		for (int st = 0; st < T.recipe->n_steps; st++) {
			if (T.recipe->steps[st].model != rm)
				continue;
			for (int g = 0; g < T.recipe->steps[st].n_grasps; g++) {
				cl_tf C = cl_tf_mul(&T.scene->parts[i].T_P_M, &T.recipe->steps[st].grasps[g].T_M_G);
				if (C.r[8] < -0.999) {
					*grasp_step = st;
					*grasp_index = g;
					*T_P_G = C;
					return i;
				}
			}
		}
	}
	return -1;
}

static int picked_part = -1;

static void pick_and_place(void **state)
{
	(void)state;
	int st, g;
	cl_tf T_P_G;
	int part = graspable(&st, &g, &T_P_G, -1);
	assert_true(part >= 0);
	picked_part = part;
	/* a miss first: 5 mm beside the grasp, the vacuum never comes */
	cl_tf miss = T_P_G;
	miss.t[0] += 5;
	cl_tf above = flange_for(&miss, 60), at = flange_for(&miss, 0);
	move(CL_CMD_MOVE_TO, &above, 1500);
	move(CL_CMD_MOVE_LINEAR, &at, 500);
	coil(CL_COIL_VACUUM, 1);
	sleep_ms(150);
	assert_false(input(CL_DI_VACUUM_OK));
	coil(CL_COIL_VACUUM, 0);
	/* the grasp itself */
	above = flange_for(&T_P_G, 60);
	at = flange_for(&T_P_G, 0);
	move(CL_CMD_MOVE_LINEAR, &above, 500);
	move(CL_CMD_MOVE_LINEAR, &at, 200);
	coil(CL_COIL_VACUUM, 1);
	double t0 = now_s();
	while (!input(CL_DI_VACUUM_OK) && now_s() - t0 < 1)
		sleep_ms(5);
	assert_true(input(CL_DI_VACUUM_OK));
	assert_true(now_s() - t0 >= 0.04); /* sim.vacuum_delay_ms = 50 */
	move(CL_CMD_MOVE_LINEAR, &above, 500);
	/* to the recipe's place pose: T_W_A * T_A_M * T_M_G * inv(T_T_G) */
	const cl_recipe_step *step = &T.recipe->steps[st];
	cl_tf T_W_M = cl_tf_mul(&T.geo.T_W_A, &step->T_A_M), T_W_G = cl_tf_mul(&T_W_M, &step->grasps[g].T_M_G);
	cl_tf T_G_T = cl_tf_inv(&T.geo.T_T_G), place = cl_tf_mul(&T_W_G, &T_G_T), place_above = place;
	place_above.t[2] += 60;
	move(CL_CMD_MOVE_TO, &place_above, 1500);
	move(CL_CMD_MOVE_LINEAR, &place, 200);
	coil(CL_COIL_VACUUM, 0);
	assert_false(input(CL_DI_VACUUM_OK));
	move(CL_CMD_MOVE_LINEAR, &place_above, 500);
}

/* ---- faults ---- */

static void faults(void **state)
{
	(void)state;
	char reply[512];
	struct status st;
	/* stall: the pose freezes and the robot stays MOVING; released, it finishes */
	move(CL_CMD_HOME, NULL, 1500);
	status(&st);
	cl_tf target = st.pose;
	target.t[1] += 120;
	assert_int_equal(send_cmd(CL_CMD_MOVE_LINEAR, 300, &target, NULL), CL_RESULT_ACCEPTED);
	uint16_t seq = T.seq;
	sleep_ms(100);
	ctl("stall on", reply, sizeof reply);
	status(&st);
	cl_tf frozen = st.pose;
	sleep_ms(200);
	status(&st);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_MOVING);
	assert_true(cl_tf_dist_between(&st.pose, &frozen) < 1e-6);
	assert_true(cl_tf_dist_between(&st.pose, &target) > 10);
	ctl("stall off", reply, sizeof reply);
	wait_done(seq, 5);

	/* a dropped connection: requests fail, reconnects are refused for 300 ms, then the robot is where it was */
	ctl("drop_modbus 300", reply, sizeof reply);
	sleep_ms(50);
	uint16_t r[CL_IR_COUNT];
	assert_int_equal(modbus_read_input_registers(T.mb, 0, CL_IR_COUNT, r), -1);
	double t0 = now_s();
	int ok = -1;
	while (now_s() - t0 < 3 && ok < 0) {
		if (mb_connect() == 0)
			ok = modbus_read_input_registers(T.mb, 0, CL_IR_COUNT, r);
		if (ok < 0)
			sleep_ms(50);
	}
	assert_int_equal(ok, CL_IR_COUNT);
	assert_true(now_s() - t0 > 0.2);
	assert_int_equal(r[CL_IR_DONE_SEQ], seq); /* the handshake state survives the connection */

	/* e-stop: FAULT, motions refused, RESET refused until released */
	ctl("estop on", reply, sizeof reply);
	status(&st);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_FAULT);
	assert_int_equal(st.ir[CL_IR_FAULT], CL_FAULT_ESTOP);
	assert_true(input(CL_DI_ESTOP));
	assert_false(input(CL_DI_ROBOT_READY));
	assert_int_equal(send_cmd(CL_CMD_HOME, 500, NULL, NULL), CL_RESULT_NOT_READY);
	assert_int_equal(send_cmd(CL_CMD_RESET, 1, NULL, NULL), CL_RESULT_NOT_READY);
	ctl("estop off", reply, sizeof reply);
	assert_int_equal(send_cmd(CL_CMD_RESET, 1, NULL, NULL), CL_RESULT_ACCEPTED);
	status(&st);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_IDLE);
	assert_int_equal(st.ir[CL_IR_DONE_SEQ], T.seq);

	/* the watchdog: no heartbeat for 150 ms -> safe state (conveyor and laser off, vacuum kept) */
	coil(CL_COIL_LASER, 1);
	assert_int_equal(modbus_write_register(T.mb, CL_HR_WATCHDOG_MS, 150), 1);
	sleep_ms(300);
	status(&st);
	assert_int_equal(st.ir[CL_IR_STATE], CL_STATE_FAULT);
	assert_int_equal(st.ir[CL_IR_FAULT], CL_FAULT_WATCHDOG);
	assert_false(st.ir[CL_IR_OUTPUTS] & (1 << CL_COIL_LASER));
	assert_int_equal(modbus_write_register(T.mb, CL_HR_WATCHDOG_MS, 0), 1);
	assert_int_equal(send_cmd(CL_CMD_RESET, 1, NULL, NULL), CL_RESULT_ACCEPTED);

	/* vacuum lost mid-transfer: the part drops, FAULT VACUUM_LOST, the move never done */
	int step, g;
	cl_tf T_P_G;
	int part = graspable(&step, &g, &T_P_G, picked_part);
	assert_true(part >= 0);
	cl_tf above = flange_for(&T_P_G, 60), at = flange_for(&T_P_G, 0);
	move(CL_CMD_MOVE_TO, &above, 1500);
	move(CL_CMD_MOVE_LINEAR, &at, 500);
	coil(CL_COIL_VACUUM, 1);
	sleep_ms(100);
	assert_true(input(CL_DI_VACUUM_OK));
	ctl("vacuum_loss on", reply, sizeof reply);
	cl_tf high = above;
	high.t[2] += 150;
	assert_int_equal(send_cmd(CL_CMD_MOVE_LINEAR, 300, &high, NULL), CL_RESULT_ACCEPTED);
	seq = T.seq;
	t0 = now_s();
	do {
		status(&st);
		sleep_ms(10);
	} while (st.ir[CL_IR_STATE] != CL_STATE_FAULT && now_s() - t0 < 3);
	assert_int_equal(st.ir[CL_IR_FAULT], CL_FAULT_VACUUM_LOST);
	assert_int_not_equal(st.ir[CL_IR_DONE_SEQ], seq);
	assert_false(input(CL_DI_VACUUM_OK));
	coil(CL_COIL_VACUUM, 0);
	assert_int_equal(send_cmd(CL_CMD_RESET, 1, NULL, NULL), CL_RESULT_ACCEPTED);
	move(CL_CMD_HOME, NULL, 1500);

	/* garbage and half requests on a raw connection: the server drops that client and serves the others */
	int raw = socket(AF_INET, SOCK_STREAM, 0);
	struct sockaddr_in sa = { .sin_family = AF_INET, .sin_port = htons((uint16_t)T.port) };
	sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
	assert_int_equal(connect(raw, (struct sockaddr *)&sa, sizeof sa), 0);
	uint8_t junk[300];
	for (size_t i = 0; i < sizeof junk; i++)
		junk[i] = (uint8_t)(i * 37 + 11);
	assert_true(write(raw, junk, sizeof junk) == (ssize_t)sizeof junk);
	assert_true(write(raw, "\x00\x01\x00\x00\x00\x06\x01", 7) == 7); /* a header without its PDU */
	status(&st);
	assert_int_equal(st.ir[CL_IR_MAGIC], CL_CELLMAP_MAGIC);
	close(raw);

	/* control errors are replies, not crashes */
	int fd = socket(AF_UNIX, SOCK_STREAM, 0);
	struct sockaddr_un a = { .sun_family = AF_UNIX };
	snprintf(a.sun_path, sizeof a.sun_path, "%s", T.ctl);
	assert_int_equal(connect(fd, (struct sockaddr *)&a, sizeof a), 0);
	assert_true(write(fd, "warp 9\n", 7) == 7);
	ssize_t n = read(fd, reply, sizeof reply - 1);
	assert_true(n > 0);
	reply[n] = 0;
	assert_non_null(strstr(reply, "error unknown command"));
	close(fd);
}

/* ---- the conveyor ---- */

static void conveyor_cycle(void **state)
{
	(void)state;
	assert_true(input(CL_DI_PALLET_IN_POS));
	struct stat st0;
	assert_int_equal(stat(T.truth, &st0), 0);
	char before[4096];
	FILE *f = fopen(T.truth, "r");
	size_t n0 = fread(before, 1, sizeof before - 1, f);
	fclose(f);
	before[n0] = 0;
	/* release + run: gone after sim.conveyor.leave_s (0.3 s here) */
	coil(CL_COIL_PALLET_RELEASE, 1);
	coil(CL_COIL_CONVEYOR, 1);
	sleep_ms(100);
	assert_true(input(CL_DI_PALLET_IN_POS));
	double t0 = now_s();
	while (input(CL_DI_PALLET_IN_POS) && now_s() - t0 < 3)
		sleep_ms(20);
	assert_false(input(CL_DI_PALLET_IN_POS));
	/* release off, still running: the next pallet after sim.conveyor.transfer_s (0.6 s here), with a new truth */
	coil(CL_COIL_PALLET_RELEASE, 0);
	t0 = now_s();
	while (!input(CL_DI_PALLET_IN_POS) && now_s() - t0 < 5)
		sleep_ms(20);
	assert_true(input(CL_DI_PALLET_IN_POS));
	assert_true(now_s() - t0 > 0.4);
	coil(CL_COIL_CONVEYOR, 0);
	char after[4096];
	f = fopen(T.truth, "r");
	size_t n1 = fread(after, 1, sizeof after - 1, f);
	fclose(f);
	after[n1] = 0;
	assert_true(n1 > 100);
	assert_string_not_equal(before, after);
	/* the new truth reads back: six parts of the recipe's models */
	cl_scene_clear_parts(T.scene);
	assert_int_equal(cl_scene_read_json(T.scene, T.truth), 6);
}

/* ---- the camera ---- */

static int next_frame(cl_camera *cam, cl_frame *f, int timeout_ms)
{
	return cl_camera_next(cam, f, timeout_ms);
}

/* Open the backend on cellsim's camera; a GVCP timeout on a machine busy with builds is retried. */
static cl_camera *open_camera(void)
{
	cl_camera *cam = NULL;
	cl_camera_close(T.cam);
	T.cam = NULL;
	for (int k = 0; k < 10; k++) {
		if (cl_camera_open("aravis", T.cfg, "camera", &cam) == 0)
			return T.cam = cam;
		print_message("camera open: %s (retrying)\n", cl_err_msg());
		sleep_ms(300);
	}
	fail_msg("camera: %s", cl_err_msg());
	return NULL;
}

/* The camera came back: the caller's recovery of camera.h (stop, start; again while next() says -CL_EIO, which
 * is how the backend learns that the old device is gone) until a frame arrives. */
static void recover(cl_camera *cam)
{
	for (int attempt = 0; attempt < 10; attempt++) {
		cl_camera_stop(cam);
		int r = -1;
		for (int k = 0; k < 20 && r < 0; k++) {
			r = cl_camera_start(cam);
			if (r < 0)
				sleep_ms(250);
		}
		assert_int_equal(r, 0);
		cl_frame f;
		r = next_frame(cam, &f, 3000);
		if (r == 0) {
			cl_camera_release(cam, &f);
			return;
		}
		print_message("after the camera came back: %s; stop and start again\n", cl_strerror(r));
	}
	fail_msg("the camera did not come back");
}

static void camera_frames(void **state)
{
	(void)state;
	if (!T.camera) {
		print_message("skipped: another process holds the GigE Vision port 127.0.0.1:3956\n");
		skip();
	}
	char reply[512];
	cl_camera *cam = open_camera();
	if (cl_camera_start(cam) < 0)
		fail_msg("camera start: %s", cl_err_msg());
	/* the flange over the pallet for a line at x = 200 on the pallet top, and the laser on */
	cl_tf T_P_T = { .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 }, .t = { 200 - 80 - 250 * tan(M_PI / 6), 130, 300 } };
	cl_tf T_W_T = cl_tf_mul(&T.geo.T_W_P, &T_P_T);
	move(CL_CMD_MOVE_TO, &T_W_T, 1500);
	coil(CL_COIL_LASER, 1);
	int64_t t_on = cl_camera_now_ns();
	cl_camera_model cm;
	cl_camera_model_default_cell(&cm);
	cl_tf T_P_L = cl_render_laser_pose(&T.geo.T_W_P, &T_W_T, &T.geo.T_T_L);
	cl_plane plane = cl_plane_from_tf(&T_P_L);
	cl_laserline_params lp = cl_laserline_params_default();
	lp.along_rows = 1;
	cl_profile prof;
	assert_int_equal(cl_profile_init(&prof, 1200), 0);
	int good = 0, stale = 0;
	for (int k = 0; k < 10; k++) {
		cl_frame f;
		int r = next_frame(cam, &f, 2000);
		if (r < 0)
			fail_msg("frame %d: %s", k, cl_err_msg());
		if (f.t_ns < t_on + 5000000 && stale < 40) {
			/* exposed before the laser went on: queued while the robot moved */
			cl_camera_release(cam, &f);
			stale++;
			k--;
			continue;
		}
		assert_int_equal(f.width, 1600);
		assert_int_equal(f.height, 1200);
		int n = cl_laserline_extract(&lp, f.data, f.width, f.height, f.stride, &prof);
		cl_camera_release(cam, &f);
		/* triangulated with the plane of the pose the robot holds: on the pallet top (z = 0) or a part */
		int on_pallet = 0, found = 0;
		for (uint32_t v = 0; v < prof.n; v++) {
			if (!(prof.pts[v].flags & CL_LINE_FOUND))
				continue;
			double p[3];
			if (cl_triangulate_pixel(&cm, &plane, prof.pts[v].pos, v, p, NULL) < 0)
				continue;
			found++;
			on_pallet += fabs(p[2]) < 0.1;
		}
		print_message("frame %d: %d rows, %d triangulated, %d on the pallet\n", k, n, found, on_pallet);
		if (n > 600 && on_pallet > 0.5 * found)
			good++;
	}
	assert_true(good >= 8);
	/* laser off: frames without a line */
	coil(CL_COIL_LASER, 0);
	int64_t t_off = cl_camera_now_ns();
	cl_frame f;
	for (int k = 0; k < 3; k++) {
		assert_int_equal(next_frame(cam, &f, 2000), 0);
		int n = cl_laserline_extract(&lp, f.data, f.width, f.height, f.stride, &prof);
		int64_t t = f.t_ns;
		cl_camera_release(cam, &f);
		if (t < t_off + 5000000) {
			k--;
			continue;
		}
		assert_int_equal(n, 0);
	}
	/* packet loss switched on: the driver recovers (resends) or drops frames, never hands out a torn one */
	ctl("packet_loss 0.005", reply, sizeof reply);
	cl_camera_stats before, after;
	cl_camera_stats_get(cam, &before);
	for (int k = 0; k < 12; k++) {
		int r = next_frame(cam, &f, 2000);
		if (r == 0)
			cl_camera_release(cam, &f);
	}
	cl_camera_stats_get(cam, &after);
	print_message("0.5%% packet loss: %llu complete, %llu resent packets, %llu incomplete\n",
		      (unsigned long long)(after.complete - before.complete),
		      (unsigned long long)(after.resent - before.resent),
		      (unsigned long long)(after.incomplete - before.incomplete));
	assert_true(after.resent + after.incomplete + after.lost > before.resent + before.incomplete + before.lost);
	ctl("packet_loss 0", reply, sizeof reply);

	/* the camera stopping half-way through a sweep's pass (the fault switch armed) */
	cl_tf a = T_W_T, b = T_W_T;
	b.t[0] += 200;
	ctl("camera_stop mid_sweep", reply, sizeof reply);
	coil(CL_COIL_LASER, 1);
	assert_int_equal(send_cmd(CL_CMD_SWEEP, 400, &a, &b), CL_RESULT_ACCEPTED);
	uint16_t sweep = T.seq;
	double t_sweep = now_s();
	int r = 0, during = 0;
	double t_last = t_sweep;
	while (r == 0 && now_s() - t_sweep < 3) {
		r = next_frame(cam, &f, 400);
		if (r == 0) {
			during++;
			t_last = now_s();
			cl_camera_release(cam, &f);
		}
	}
	print_message("mid-sweep stop: %d frames, the last %.2f s into the sweep, then %s\n", during,
		      t_last - t_sweep, cl_strerror(r));
	assert_true(r == -CL_EIO || r == -CL_ETIMEOUT);
	/* the pass takes 0.5 s and the camera goes at its middle: frames for a while, none after 0.5 s */
	assert_true(during >= 3);
	assert_true(t_last - t_sweep > 0.1 && t_last - t_sweep < 0.5);
	wait_done(sweep, 5);
	coil(CL_COIL_LASER, 0);
	ctl("camera_start", reply, sizeof reply);
	recover(cam);

	/* the camera stopped by the fault switch: no more frames; started again, the backend reopens it */
	ctl("camera_stop now", reply, sizeof reply);
	r = 0;
	for (int k = 0; k < 20 && r == 0; k++) { /* the frames already queued come first */
		r = next_frame(cam, &f, 400);
		if (r == 0)
			cl_camera_release(cam, &f);
	}
	assert_true(r == -CL_EIO || r == -CL_ETIMEOUT);
	ctl("camera_start", reply, sizeof reply);
	recover(cam);
	cl_camera_stats stats;
	cl_camera_stats_get(cam, &stats);
	assert_true(stats.complete >= 14);
	cl_profile_finish(&prof);
	cl_camera_close(cam);
	T.cam = NULL;
}

/* ---- a scan: frames and polled poses as the daemon gets them ---- */

struct poll {
	int64_t t_ns; /* host time of the pose sample: the middle of the request's round trip */
	int64_t rtt_ns;
	cl_tf pose;
};

/* Distance from p to a triangle (closest point by regions, Ericson, Real-Time Collision Detection 5.1.5). */
static double point_triangle(const double p[3], const float *t)
{
	double a[3] = { t[0], t[1], t[2] }, b[3] = { t[3], t[4], t[5] }, c[3] = { t[6], t[7], t[8] }, q[3];
	double ab[3], ac[3], ap[3], bp[3], cp[3];
	for (int k = 0; k < 3; k++) {
		ab[k] = b[k] - a[k];
		ac[k] = c[k] - a[k];
		ap[k] = p[k] - a[k];
		bp[k] = p[k] - b[k];
		cp[k] = p[k] - c[k];
	}
#define DOT(u, v) ((u)[0] * (v)[0] + (u)[1] * (v)[1] + (u)[2] * (v)[2])
	double d1 = DOT(ab, ap), d2 = DOT(ac, ap), d3 = DOT(ab, bp), d4 = DOT(ac, bp), d5 = DOT(ab, cp), d6 = DOT(ac, cp);
#undef DOT
	double va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;
	if (d1 <= 0 && d2 <= 0) {
		memcpy(q, a, sizeof q);
	} else if (d3 >= 0 && d4 <= d3) {
		memcpy(q, b, sizeof q);
	} else if (vc <= 0 && d1 >= 0 && d3 <= 0) {
		double v = d1 / (d1 - d3);
		for (int k = 0; k < 3; k++)
			q[k] = a[k] + v * ab[k];
	} else if (d6 >= 0 && d5 <= d6) {
		memcpy(q, c, sizeof q);
	} else if (vb <= 0 && d2 >= 0 && d6 <= 0) {
		double w = d2 / (d2 - d6);
		for (int k = 0; k < 3; k++)
			q[k] = a[k] + w * ac[k];
	} else if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
		double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
		for (int k = 0; k < 3; k++)
			q[k] = b[k] + w * (c[k] - b[k]);
	} else {
		double den = 1 / (va + vb + vc), v = vb * den, w = vc * den;
		for (int k = 0; k < 3; k++)
			q[k] = a[k] + ab[k] * v + ac[k] * w;
	}
	return sqrt((p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1]) + (p[2] - q[2]) * (p[2] - q[2]));
}

/* Distance from X to the true surfaces, from above: the nearest hit along the camera ray and the axes, both
 * ways. Along the camera ray alone, a point at a depth edge (the line's centre seen just past an occluding
 * edge, half its Gaussian behind it) would count the occluder's depth. */
static double surface_distance(const cl_bvh *bvh, const double X[3], const double ray[3])
{
	double l = sqrt(ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]), best = INFINITY;
	double dirs[8][3] = { { ray[0] / l, ray[1] / l, ray[2] / l }, { -ray[0] / l, -ray[1] / l, -ray[2] / l },
			      { 0, 0, 1 }, { 0, 0, -1 }, { 1, 0, 0 }, { -1, 0, 0 }, { 0, 1, 0 }, { 0, -1, 0 } };
	for (int k = 0; k < 8; k++) {
		cl_bvh_hit h;
		if (cl_bvh_nearest(bvh, X, dirs[k], 0, best, &h))
			best = h.t;
	}
	if (best <= 0.1)
		return best;
	/* the rays can slip past an edge that X sits on (a 8 mm plate's top rim): the exact distance, by brute force */
	for (uint32_t i = 0; i < cl_bvh_count(bvh); i++) {
		float t[9];
		cl_bvh_triangle(bvh, i, t);
		best = fmin(best, point_triangle(X, t));
	}
	return best;
}

/* A sweep over the pallet with the laser on; every frame is extracted, its laser plane taken from the flange
 * poses polled over Modbus meanwhile (interpolated at the frame's timestamp), triangulated, and each point
 * compared with the true surfaces (exact point-to-triangle distance). This checks that a frame shows the laser where the robot
 * was at that frame's time: 1 ms of error would be 0.1 mm at the sweep's 100 mm/s. */
/* The speed (along x) from poll a to poll b. */
static double speed_x(const struct poll *a, const struct poll *b)
{
	return (b->pose.t[0] - a->pose.t[0]) / (double)(b->t_ns - a->t_ns);
}

/* Whether the flange moved at one speed from poll i - 1 to poll i + 2, so that a line from poll i to i + 1
 * is where it was in between. */
static int steady_between(const struct poll *p, int n, int i)
{
	if (i < 1 || i + 2 >= n)
		return 0;
	double v = speed_x(&p[i], &p[i + 1]), before = speed_x(&p[i - 1], &p[i]), after = speed_x(&p[i + 1], &p[i + 2]);
	return v != 0 && fabs(before - v) < 0.05 * fabs(v) && fabs(after - v) < 0.05 * fabs(v);
}

static void sweep_scan_onto_true_surfaces(void **state)
{
	(void)state;
	if (!T.camera) {
		print_message("skipped: another process holds the GigE Vision port 127.0.0.1:3956\n");
		skip();
	}
	cl_camera *cam = open_camera();
	if (cl_camera_start(cam) < 0)
		fail_msg("camera start: %s", cl_err_msg());
	cl_tf Pa = { .r = { 1, 0, 0, 0, -1, 0, 0, 0, -1 }, .t = { -150, 130, 300 } }, Pb = Pa;
	Pb.t[0] = 50; /* the line sweeps the pallet from x = 74 to 274 */
	cl_tf A = cl_tf_mul(&T.geo.T_W_P, &Pa), B = cl_tf_mul(&T.geo.T_W_P, &Pb);
	move(CL_CMD_MOVE_TO, &A, 1500);
	coil(CL_COIL_LASER, 1);
	enum { MAXP = 8000, MAXF = 400 };
	struct poll *polls = malloc(sizeof *polls * MAXP);
	cl_profile *profs = calloc(MAXF, sizeof *profs);
	int np = 0, nf = 0;
	cl_laserline_params lp = cl_laserline_params_default();
	lp.along_rows = 1;
	assert_int_equal(send_cmd(CL_CMD_SWEEP, 100, &A, &B), CL_RESULT_ACCEPTED); /* sweep.speed_mm_s */
	uint16_t seq = T.seq;
	struct status st;
	int64_t t_start = cl_camera_now_ns();
	for (;;) {
		int64_t t0 = cl_camera_now_ns();
		status(&st);
		int64_t t1 = cl_camera_now_ns();
		if (np < MAXP)
			polls[np++] = (struct poll){ (t0 + t1) / 2, t1 - t0, st.pose };
		if (st.ir[CL_IR_DONE_SEQ] == seq || t1 - t_start > 8000000000LL)
			break;
		cl_frame f;
		if (cl_camera_next(cam, &f, 2) == 0) {
			if (nf < MAXF && f.t_ns > t_start) {
				cl_profile_init(&profs[nf], f.height);
				cl_laserline_extract(&lp, f.data, f.width, f.height, f.stride, &profs[nf]);
				profs[nf].t_ns = f.t_ns;
				nf++;
			}
			cl_camera_release(cam, &f);
		}
	}
	assert_int_equal(st.ir[CL_IR_DONE_SEQ], seq);
	coil(CL_COIL_LASER, 0);
	cl_camera_close(cam);
	T.cam = NULL;

	/* keep the polls whose round trip was short: their sample time is known to +- rtt / 2 (0.2 ms: 0.02 mm) */
	int kept = 0;
	for (int i = 0; i < np; i++)
		if (polls[i].rtt_ns < 400000)
			polls[kept++] = polls[i];
	print_message("scan: %d of %d polls with a round trip under 0.4 ms\n", kept, np);
	np = kept;
	/* the truth, as the renderer sees it: the parts on the pallet now */
	float *tris;
	int32_t *owner;
	uint32_t nt;
	cl_bvh *bvh;
	assert_int_equal(cl_scene_triangles(T.scene, 1, &tris, &owner, &nt), 0);
	assert_int_equal(cl_bvh_create(tris, nt, &bvh), 0);
	cl_camera_model cm;
	cl_camera_model_default_cell(&cm);
	cl_triangulate_params tp;
	cl_triangulate_params_default(&tp);
	cl_profile3d *p3 = malloc(cl_profile3d_size(1200));
	p3->capacity = 1200;
	int used = 0, total = 0, within = 0, on_parts = 0, unsteady = 0;
	double se = 0, mx = 0, worst_frame = 0;
	for (int i = 0; i < nf; i++) {
		int k = 1;
		while (k < np && polls[k].t_ns < profs[i].t_ns)
			k++;
		if (k >= np || polls[k - 1].t_ns > profs[i].t_ns)
			continue; /* outside the polled span */
		if (!steady_between(polls, np, k - 1)) {
			unsteady++; /* across a start or stop the line between two polls cuts the corner */
			continue;
		}
		double u = (double)(profs[i].t_ns - polls[k - 1].t_ns) / (double)(polls[k].t_ns - polls[k - 1].t_ns);
		cl_tf T_W_T = polls[k - 1].pose;
		for (int c = 0; c < 3; c++)
			T_W_T.t[c] += u * (polls[k].pose.t[c] - polls[k - 1].pose.t[c]);
		cl_tf T_P_L = cl_render_laser_pose(&T.geo.T_W_P, &T_W_T, &T.geo.T_T_L);
		cl_plane pl = cl_plane_from_tf(&T_P_L);
		if (cl_triangulate_profile(&cm, &tp, &pl, &profs[i], p3) < 0)
			continue;
		used++;
		const double *C = cm.T_P_C.t;
		double fe = 0;
		int fn = 0;
		for (uint32_t j = 0; j < p3->n; j++) {
			double X[3] = { p3->pts[j].x, p3->pts[j].y, p3->pts[j].z }, d[3];
			for (int c = 0; c < 3; c++)
				d[c] = X[c] - C[c];
			cl_bvh_hit h;
			if (!cl_bvh_nearest(bvh, C, d, 0, 2, &h))
				continue;
			double e = surface_distance(bvh, X, d);
			total++;
			within += e <= 0.1;
			if (e > 0.25 && getenv("CELLSIM_TEST_VERBOSE")) {
				const cl_line_point *lpt = &profs[i].pts[p3->pts[j].col];
				print_message("  outlier frame %d row %u: u %.2f peak %.1f width %.2f q %u flags %x, %.1f mm off, "
					      "at %.1f %.1f %.1f\n", i, p3->pts[j].col, lpt->pos, lpt->peak, lpt->width,
					      lpt->quality, lpt->flags, e, X[0], X[1], X[2]);
			}
			fe += e;
			fn++;
			on_parts += owner[h.tri] >= 0;
			se += e * e;
			mx = fmax(mx, e);
		}
		if (fn > 100)
			worst_frame = fmax(worst_frame, fe / fn);
		if (getenv("CELLSIM_TEST_VERBOSE") && fn && fe / fn > 0.02)
			print_message("frame %d at %.1f ms, x %.2f: mean error %.3f mm over %d points; polls %.1f / %.1f ms, "
				      "x %.2f / %.2f\n", i, (profs[i].t_ns - t_start) * 1e-6, T_W_T.t[0], fn ? fe / fn : 0, fn,
				      (polls[k - 1].t_ns - t_start) * 1e-6, (polls[k].t_ns - t_start) * 1e-6,
				      polls[k - 1].pose.t[0], polls[k].pose.t[0]);
	}
	if (getenv("CELLSIM_TEST_VERBOSE")) {
		char cmd[256];
		snprintf(cmd, sizeof cmd, "cp %s /tmp/test_cellsim_sweep_truth.json", T.truth);
		if (system(cmd) != 0)
			print_message("could not keep the truth\n");
	}
	print_message("scan: %d frames (%d with a pose, %d at a start or stop), %d polls, %d points (%d on parts): %.2f%% within 0.1 mm, "
		      "rms %.4f mm, max %.3f mm, worst frame mean %.4f mm\n",
		      nf, used, unsteady, np, total, on_parts, 100.0 * within / (total ? total : 1), sqrt(se / (total ? total : 1)),
		      mx, worst_frame);
	assert_true(used >= 40);
	assert_true(total > 30000);
	assert_true(on_parts > 1000);
	/* noise on (the default render), timing through the polls (+-0.2 ms, 0.02 mm) */
	assert_true(within >= 0.99 * total);
	assert_true(sqrt(se / total) < 0.05);
	/* a frame stamped 0.3 ms off would sit 0.03 mm off on average */
	assert_true(worst_frame < 0.03);
	/* the triangulator drops lopsided stripes by default (triangulate.min_quality 16); the rest are close */
	assert_true(mx < 0.5);
	for (int i = 0; i < nf; i++)
		cl_profile_finish(&profs[i]);
	free(profs);
	free(polls);
	free(p3);
	cl_bvh_destroy(bvh);
	free(tris);
	free(owner);
}

/* ---- the report ---- */

static void report_at_exit(void **state)
{
	(void)state;
	kill(T.pid, SIGTERM);
	int wst;
	assert_int_equal(waitpid(T.pid, &wst, 0), T.pid);
	T.pid = 0;
	assert_true(WIFEXITED(wst));
	assert_int_equal(WEXITSTATUS(wst), 0);
	json_error_t e;
	json_t *root = json_load_file(T.report, 0, &e);
	if (!root)
		fail_msg("%s:%d: %s", T.report, e.line, e.text);
	assert_int_equal(json_integer_value(json_object_get(root, "pallets")), 2); /* the conveyor brought one */
	json_t *sum = json_object_get(root, "summary");
	assert_int_equal(json_integer_value(json_object_get(sum, "picked")), 2);
	assert_int_equal(json_integer_value(json_object_get(sum, "placed")), 1);
	assert_int_equal(json_integer_value(json_object_get(sum, "dropped")), 1);
	assert_true(json_integer_value(json_object_get(sum, "pick_failed")) >= 1);
	/* a perfect grasp and place, through float32 poses on the wire */
	double mm = json_number_value(json_object_get(sum, "place_err_mm_max"));
	double deg = json_number_value(json_object_get(sum, "place_err_deg_max"));
	print_message("place error %.5f mm, %.5f deg\n", mm, deg);
	assert_true(mm < 0.01);
	assert_true(deg < 0.01);
	json_t *ev = json_object_get(root, "events");
	size_t i;
	json_t *x;
	int places = 0;
	json_array_foreach(ev, i, x) {
		if (strcmp(json_string_value(json_object_get(x, "event")), "place"))
			continue;
		places++;
		assert_int_equal(json_integer_value(json_object_get(x, "part")), picked_part);
		assert_int_equal(json_array_size(json_object_get(x, "T_A_M")), 16);
	}
	assert_int_equal(places, 1);
	json_t *camj = json_object_get(root, "camera");
	if (T.camera)
		assert_true(json_integer_value(json_object_get(camj, "frames_with_laser")) >= 10);
	print_message("camera: %lld frames, render %.2f ms mean, %.2f ms max, %lld late\n",
		      json_integer_value(json_object_get(camj, "frames")),
		      json_number_value(json_object_get(camj, "render_ms_mean")),
		      json_number_value(json_object_get(camj, "render_ms_max")),
		      json_integer_value(json_object_get(camj, "late")));
	json_decref(root);
	/* and the human summary on stdout */
	char buf[8192];
	size_t len = 0;
	ssize_t n;
	while ((n = read(T.out_fd, buf + len, sizeof buf - 1 - len)) > 0)
		len += (size_t)n;
	buf[len] = 0;
	assert_non_null(strstr(buf, "cellsim report:"));
	assert_non_null(strstr(buf, "place error"));
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(map_and_handshake),
		cmocka_unit_test(pick_and_place),
		cmocka_unit_test(faults),
		cmocka_unit_test(camera_frames),
		cmocka_unit_test(conveyor_cycle),
		cmocka_unit_test(sweep_scan_onto_true_surfaces),
		cmocka_unit_test(report_at_exit),
	};
	return cmocka_run_group_tests(tests, group_setup, group_teardown);
}
