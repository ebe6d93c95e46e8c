/* Calibration against known truth: camera model files (and their errors), intrinsics from checkerboard images
 * rendered through a known camera, the pallet pose from a board on the pallet, the laser plane from lines on
 * flat surfaces seen at known flange poses. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/calib.h"
#include "clampless/camera_model.h"
#include "clampless/error.h"
#include "clampless/image.h"
#include "clampless/log.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))
#define DEG (M_PI / 180)

/* ---- a temporary file with a given suffix (FileStorage picks the format by it) ---- */

static char tmp_path[64];

static const char *write_tmp(const char *suffix, const char *text)
{
	snprintf(tmp_path, sizeof tmp_path, "/tmp/test_calib_XXXXXX%s", suffix);
	int fd = mkstemps(tmp_path, (int)strlen(suffix));
	assert_true(fd >= 0);
	if (text) {
		size_t n = strlen(text);
		assert_int_equal(write(fd, text, n), (ssize_t)n);
	}
	close(fd);
	return tmp_path;
}

static void model_file_round_trip(void **state)
{
	(void)state;
	cl_camera_model m, back;
	cl_camera_model_default_cell(&m);
	m.dist[4] = 0.003;
	const char *p = write_tmp(".yml", NULL);
	assert_int_equal(cl_calib_save(p, &m, 1, 0.123), 0);
	assert_int_equal(cl_calib_load(p, &back, 0), 1);
	assert_int_equal(back.width, 1600);
	assert_int_equal(back.height, 1200);
	assert_true(back.fx == m.fx && back.fy == m.fy && back.cx == m.cx && back.cy == m.cy);
	for (int i = 0; i < 8; i++)
		assert_true(back.dist[i] == m.dist[i]);
	assert_near(cl_tf_dist_between(&back.T_P_C, &m.T_P_C), 0, 1e-12);
	assert_near(cl_tf_angle_between(&back.T_P_C, &m.T_P_C), 0, 1e-12);
	/* without the pose: required by default, optional when asked */
	assert_int_equal(cl_calib_save(p, &m, 0, -1), 0);
	assert_int_equal(cl_calib_load(p, &back, 0), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "T_P_C"));
	assert_non_null(strstr(cl_err_msg(), p));
	assert_int_equal(cl_calib_load(p, &back, 1), 0);
	cl_tf id = cl_tf_identity();
	assert_near(cl_tf_angle_between(&back.T_P_C, &id), 0, 0);
	unlink(p);
}

/* The file OpenCV's calibration sample writes, by hand, with one thing wrong at a time. */
static const char *good_yml = "%YAML:1.0\n"
			      "---\n"
			      "image_width: 1600\n"
			      "image_height: 1200\n"
			      "camera_matrix: !!opencv-matrix\n"
			      "   rows: 3\n"
			      "   cols: 3\n"
			      "   dt: d\n"
			      "   data: [ 5555.5, 0., 799.5, 0., 5555.5, 599.5, 0., 0., 1. ]\n"
			      "distortion_coefficients: !!opencv-matrix\n"
			      "   rows: 5\n"
			      "   cols: 1\n"
			      "   dt: d\n"
			      "   data: [ -0.06, 0.1, 2e-4, -1e-4, 0. ]\n"
			      "avg_reprojection_error: 0.05\n";

static void expect_load_error(const char *text, int pose_optional, const char *key, const char *what)
{
	const char *p = write_tmp(".yml", text);
	cl_camera_model m;
	int rc = cl_calib_load(p, &m, pose_optional);
	if (rc >= 0 || !strstr(cl_err_msg(), p) || !strstr(cl_err_msg(), key) || (what && !strstr(cl_err_msg(), what)))
		print_error("load gave %d, \"%s\"; wanted an error naming %s and %s\n", rc, cl_err_msg(), key,
			    what ? what : "");
	assert_true(rc < 0);
	assert_non_null(strstr(cl_err_msg(), p));
	assert_non_null(strstr(cl_err_msg(), key));
	if (what)
		assert_non_null(strstr(cl_err_msg(), what));
	unlink(p);
}

static char *replace(const char *text, const char *from, const char *to)
{
	static char buf[4096];
	const char *at = strstr(text, from);
	assert_non_null(at);
	snprintf(buf, sizeof buf, "%.*s%s%s", (int)(at - text), text, to, at + strlen(from));
	return buf;
}

static void model_file_errors(void **state)
{
	(void)state;
	/* the good one loads (no pose, optional) */
	const char *p = write_tmp(".yml", good_yml);
	cl_camera_model m;
	assert_int_equal(cl_calib_load(p, &m, 1), 0);
	assert_near(m.fx, 5555.5, 0);
	assert_near(m.dist[2], 2e-4, 0);
	unlink(p);
	expect_load_error(replace(good_yml, "image_width: 1600\n", ""), 1, "image_width", "missing");
	expect_load_error(replace(good_yml, "image_height: 1200", "image_height: big"), 1, "image_height", "integer");
	expect_load_error(replace(good_yml, "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 5555.5, 0., 799.5, 0., 5555.5, 599.5, 0., 0., 1. ]",
				  "   rows: 3\n   cols: 1\n   dt: d\n   data: [ 5555.5, 799.5, 599.5 ]"),
			  1, "camera_matrix", "3x3");
	expect_load_error(replace(good_yml, "5555.5, 599.5", ".nan, 599.5"), 1, "camera_matrix", "finite");
	expect_load_error(replace(good_yml, "[ -0.06, 0.1, 2e-4, -1e-4, 0. ]", "[ -0.06, .nan, 2e-4, -1e-4, 0. ]"), 1,
			  "distortion_coefficients", "finite");
	expect_load_error(replace(good_yml, "   rows: 5\n   cols: 1\n   dt: d\n   data: [ -0.06, 0.1, 2e-4, -1e-4, 0. ]",
				  "   rows: 3\n   cols: 1\n   dt: d\n   data: [ -0.06, 0.1, 2e-4 ]"),
			  1, "distortion_coefficients", "3x1");
	expect_load_error(replace(good_yml, "distortion_coefficients: !!opencv-matrix", "distortion_coeffs: !!opencv-matrix"),
			  1, "distortion_coefficients", "missing");
	expect_load_error(replace(good_yml, "5555.5, 0., 799.5, 0., 5555.5", "-5555.5, 0., 799.5, 0., 5555.5"), 1,
			  "camera_matrix", "> 0");
	/* the pose: required when asked, 4x4, rigid */
	expect_load_error(good_yml, 0, "T_P_C", "missing");
	char withpose[4096];
	snprintf(withpose, sizeof withpose, "%sT_P_C: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n"
		 "   data: [ 1., 0., 0., 175., 0., -1., 0., 130., 0., 0., -1., 1250., 0., 0., 0., 1. ]\n", good_yml);
	p = write_tmp(".yml", withpose);
	assert_int_equal(cl_calib_load(p, &m, 0), 1);
	assert_near(m.T_P_C.t[2], 1250, 0);
	unlink(p);
	expect_load_error(replace(withpose, "0., -1., 0., 130.", "0., -2., 0., 130."), 0, "T_P_C", "orthonormal");
	expect_load_error(replace(withpose, "rows: 4\n   cols: 4\n   dt: d\n   data: [ 1., 0., 0., 175., 0., -1., 0., 130., 0., 0., -1., 1250., 0., 0., 0., 1. ]",
				  "rows: 3\n   cols: 4\n   dt: d\n   data: [ 1., 0., 0., 175., 0., -1., 0., 130., 0., 0., -1., 1250. ]"),
			  0, "T_P_C", "4x4");
	/* not a FileStorage file at all, and no file */
	expect_load_error("this is not yaml: [ : ]\n\t{", 1, "", NULL);
	cl_camera_model mm;
	assert_true(cl_calib_load("/nonexistent/cam.yml", &mm, 1) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/cam.yml"));
	/* writing where one cannot, and image files that do not load: errors naming the file */
	cl_camera_model d;
	cl_camera_model_default_cell(&d);
	assert_true(cl_calib_save("/nonexistent/dir/cam.yml", &d, 1, -1) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/dir/cam.yml"));
	cl_calib_board b9 = { 9, 6, 20 };
	const char *files[3] = { "/nonexistent/a.png", "/nonexistent/b.png", "/nonexistent/c.png" };
	assert_true(cl_calib_camera_files(files, 3, &b9, 0, &d, NULL, NULL) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/a.png"));
	/* boards */
	cl_calib_board b;
	assert_int_equal(cl_calib_board_parse("9x6", 20, &b), 0);
	assert_int_equal(b.cols, 9);
	assert_int_equal(b.rows, 6);
	assert_true(cl_calib_board_parse("9x7", 20, &b) < 0); /* symmetric: ambiguous */
	assert_non_null(strstr(cl_err_msg(), "odd"));
	assert_true(cl_calib_board_parse("9*6", 20, &b) < 0);
	assert_non_null(strstr(cl_err_msg(), "9*6"));
	assert_true(cl_calib_board_parse("9x6", 0, &b) < 0);
}

/* ---- rendering a checkerboard through a known camera ---- */

enum { BLACK = 25, WHITE = 230, TABLE = 90 };

struct scene {
	const cl_camera_model *cam;
	const cl_undistort_map *map;
	const cl_calib_board *b;
	cl_tf T_C_B; /* board in camera */
	cl_tf T_B_C;
	int table;   /* 1: the board lies on a plain table (background), else on the dark background */
};

/* The grey level seen along pixel (u, v)'s ray: 0 black square, 1 white square or margin, 2 background. */
static int classify(const struct scene *s, double u, double v)
{
	double xy[2];
	if (cl_undistort_map_lookup(s->map, u, v, xy) < 0)
		return 2;
	/* ray (x, y, 1) in C into B: origin o = T_B_C.t, direction R_B_C (x, y, 1); cut z_B = 0 */
	const double *R = s->T_B_C.r, *o = s->T_B_C.t;
	double d[3] = { R[0] * xy[0] + R[1] * xy[1] + R[2], R[3] * xy[0] + R[4] * xy[1] + R[5],
			R[6] * xy[0] + R[7] * xy[1] + R[8] };
	if (fabs(d[2]) < 1e-12)
		return 2;
	double t = -o[2] / d[2];
	if (t <= 0)
		return 2;
	double X = o[0] + t * d[0], Y = o[1] + t * d[1], q = s->b->square_mm;
	/* squares from -q to cols*q (x) and -q to rows*q (y); a white margin of one square around them */
	if (X < -2 * q || Y < -2 * q || X > (s->b->cols + 1) * q || Y > (s->b->rows + 1) * q)
		return 2;
	if (X < -q || Y < -q || X > s->b->cols * q || Y > s->b->rows * q)
		return 1;
	long i = (long)floor(X / q), j = (long)floor(Y / q);
	return ((i + j) & 1) ? 1 : 0;
}

static const uint8_t level[3] = { BLACK, WHITE, TABLE };

/* A lens is never perfectly sharp: a Gaussian point spread of sigma px, separable, in place, over the
 * rectangle [x0, x1) x [y0, y1) (uniform outside it). */
static void blur(cl_image *img, double sigma, uint32_t x0, uint32_t y0, uint32_t x1, uint32_t y1)
{
	enum { R = 4 };
	float k[2 * R + 1], ks = 0;
	for (int i = -R; i <= R; i++)
		ks += k[i + R] = (float)exp(-0.5 * i * i / (sigma * sigma));
	for (int i = 0; i <= 2 * R; i++)
		k[i] /= ks;
	uint32_t W = x1 - x0, H = y1 - y0;
	float *a = malloc(sizeof(float) * W * H);
	assert_non_null(a);
	/* rows, then columns; the rectangle has a margin of R, so the taps stay inside it */
	for (uint32_t j = 0; j < H; j++) {
		const uint8_t *src = img->data + (size_t)(y0 + j) * img->stride + x0;
		for (uint32_t i = R; i + R < W; i++) {
			float s = 0;
			for (int d = -R; d <= R; d++)
				s += k[d + R] * src[(long)i + d];
			a[(size_t)j * W + i] = s;
		}
	}
	for (uint32_t j = R; j + R < H; j++)
		for (uint32_t i = R; i + R < W; i++) {
			float s = 0;
			for (int d = -R; d <= R; d++)
				s += k[d + R] * a[(size_t)(j + d) * W + i];
			img->data[(size_t)(y0 + j) * img->stride + x0 + i] = (uint8_t)(s + 0.5f);
		}
	free(a);
}

/* The pixel rectangle that holds the board (margin included), grown by `grow` px, clipped to the image. */
static void board_box(const struct scene *s, uint32_t grow, uint32_t box[4])
{
	double q = s->b->square_mm, lo[2] = { 1e9, 1e9 }, hi[2] = { -1e9, -1e9 };
	/* along the outline, so that distortion's bowing is inside the box too */
	for (int e = 0; e <= 400; e++) {
		double f = (e % 100) / 100.0, X, Y;
		double x0 = -2 * q, y0 = -2 * q, x1 = (s->b->cols + 1) * q, y1 = (s->b->rows + 1) * q;
		switch (e / 100) {
		case 0: X = x0 + f * (x1 - x0); Y = y0; break;
		case 1: X = x1; Y = y0 + f * (y1 - y0); break;
		case 2: X = x1 - f * (x1 - x0); Y = y1; break;
		default: X = x0; Y = y1 - f * (y1 - y0); break;
		}
		double pb[3] = { X, Y, 0 }, pc[3], uv[2];
		cl_tf_apply(&s->T_C_B, pb, pc);
		assert_int_equal(cl_camera_project_c(s->cam, pc, uv), 0);
		for (int i = 0; i < 2; i++) {
			lo[i] = fmin(lo[i], uv[i]);
			hi[i] = fmax(hi[i], uv[i]);
		}
	}
	double W = s->cam->width, H = s->cam->height;
	box[0] = (uint32_t)fmax(0, floor(lo[0]) - grow);
	box[1] = (uint32_t)fmax(0, floor(lo[1]) - grow);
	box[2] = (uint32_t)fmin(W, ceil(hi[0]) + grow + 1);
	box[3] = (uint32_t)fmin(H, ceil(hi[1]) + grow + 1);
}

/* The board through the camera: the pixels outside the board's box are the table; inside, a pixel whose
 * four corners see the same class is uniform, the others are supersampled; then the lens blur. */
static void render(const struct scene *s, cl_image *img)
{
	const cl_camera_model *c = s->cam;
	assert_int_equal(cl_image_init(img, c->width, c->height), 0);
	memset(img->data, TABLE, img->stride * img->height);
	uint32_t box[4];
	board_box(s, 12, box);
	uint32_t W = box[2] - box[0], H = box[3] - box[1];
	uint8_t *cls = malloc((size_t)(W + 1) * (H + 1));
	assert_non_null(cls);
	for (uint32_t j = 0; j <= H; j++)
		for (uint32_t i = 0; i <= W; i++)
			cls[(size_t)j * (W + 1) + i] = (uint8_t)classify(s, box[0] + i - 0.5, box[1] + j - 0.5);
	for (uint32_t j = 0; j < H; j++)
		for (uint32_t i = 0; i < W; i++) {
			const uint8_t *a = cls + (size_t)j * (W + 1) + i, *b = a + W + 1;
			uint8_t v;
			if (a[0] == a[1] && a[0] == b[0] && a[0] == b[1]) {
				v = level[a[0]];
			} else {
				/* a Fibonacci lattice of 89 samples: every sample has its own x and its own y, so an
				 * edge along the pixel grid is not quantised to the steps of a regular grid */
				int sum = 0;
				double u0 = box[0] + i - 0.5, v0 = box[1] + j - 0.5;
				for (int k = 0; k < 89; k++)
					sum += level[classify(s, u0 + (k + 0.5) / 89, v0 + ((k * 55) % 89 + 0.5) / 89)];
				v = (uint8_t)((sum + 44) / 89);
			}
			img->data[(size_t)(box[1] + j) * img->stride + box[0] + i] = v;
		}
	free(cls);
	blur(img, 1.2, box[0], box[1], box[2], box[3]);
}

/* The board's pose in C: its centre at (cx, cy, z) in C, turned by rx, ry (tilts) and rz (yaw). */
static cl_tf board_pose(const cl_calib_board *b, double cx, double cy, double z, double rx, double ry, double rz)
{
	cl_tf R = cl_tf_from_rpy(rx, ry, rz, NULL);
	double mid[3] = { (b->cols - 1) * b->square_mm / 2, (b->rows - 1) * b->square_mm / 2, 0 }, rm[3];
	cl_tf_rotate(&R, mid, rm);
	R.t[0] = cx - rm[0];
	R.t[1] = cy - rm[1];
	R.t[2] = z - rm[2];
	return R;
}

/* Every inner corner and the margin's corners in the image, at least `margin` px from the border. */
static int board_visible(const cl_camera_model *cam, const cl_calib_board *b, const cl_tf *T_C_B, double margin)
{
	double q = b->square_mm;
	double xs[2] = { -2 * q, (b->cols + 1) * q }, ys[2] = { -2 * q, (b->rows + 1) * q };
	for (int i = 0; i < 2; i++)
		for (int j = 0; j < 2; j++) {
			double pb[3] = { xs[i], ys[j], 0 }, pc[3], uv[2];
			cl_tf_apply(T_C_B, pb, pc);
			if (cl_camera_project_c(cam, pc, uv) < 0 || uv[0] < margin || uv[1] < margin ||
			    uv[0] > cam->width - 1 - margin || uv[1] > cam->height - 1 - margin)
				return 0;
		}
	return 1;
}

static void intrinsics_from_rendered_boards(void **state)
{
	(void)state;
	cl_camera_model truth;
	cl_camera_model_default_cell(&truth);
	cl_undistort_map *map;
	assert_int_equal(cl_undistort_map_create(&truth, &map), 0);
	cl_calib_board b = { 11, 8, 16.0 };
	/* views: tilted up to 40 deg about different axes, the board filling much of the field, off-centre */
	const double v[][6] = {
		{ 0, 0, 1100, 0, 0, 0 },          { 20, -10, 1150, 50 * DEG, 0, 0.1 },
		{ -15, 10, 1150, -50 * DEG, 0, -0.1 }, { 10, 15, 1150, 0, 50 * DEG, 0.2 },
		{ -10, -5, 1150, 0, -50 * DEG, 0 },  { 30, 20, 1200, 40 * DEG, 40 * DEG, 0.5 },
		{ -30, -20, 1200, -40 * DEG, -40 * DEG, -0.4 }, { 35, -25, 1250, 40 * DEG, -30 * DEG, 1.2 },
		{ -35, 25, 1250, -40 * DEG, 30 * DEG, -1.0 }, { 0, 0, 1300, 10 * DEG, -15 * DEG, M_PI / 2 },
		{ 50, 0, 1350, 0, 20 * DEG, 0.3 },    { -50, 10, 1350, 20 * DEG, 0, -0.3 },
	};
	enum { NV = sizeof v / sizeof v[0] };
	cl_image imgs[NV + 1];
	const char *names[NV + 1];
	char namebuf[NV + 1][32];
	double z[NV];
	for (int k = 0; k < NV; k++) {
		struct scene s = { .cam = &truth, .map = map, .b = &b };
		/* back off until the whole board is in the image */
		for (z[k] = v[k][2]; z[k] < 2000; z[k] += 25) {
			s.T_C_B = board_pose(&b, v[k][0], v[k][1], z[k], v[k][3], v[k][4], v[k][5]);
			if (board_visible(&truth, &b, &s.T_C_B, 10))
				break;
		}
		assert_true(board_visible(&truth, &b, &s.T_C_B, 10));
		s.T_B_C = cl_tf_inv(&s.T_C_B);
		render(&s, &imgs[k]);
		snprintf(namebuf[k], sizeof namebuf[k], "view%02d.png", k);
		names[k] = namebuf[k];
	}
	/* and one image without a board: rejected, by name */
	assert_int_equal(cl_image_init(&imgs[NV], truth.width, truth.height), 0);
	memset(imgs[NV].data, TABLE, imgs[NV].stride * imgs[NV].height);
	names[NV] = "empty.png";
	if (getenv("CL_TEST_CALIB_SAVE"))
		for (int k = 0; k <= NV; k++)
			cl_image_save(names[k], &imgs[k]);

	cl_camera_model est;
	memset(&est, 0, sizeof est);
	est.T_P_C = cl_tf_identity();
	cl_calib_view views[NV + 1];
	cl_calib_result res;
	cl_log_set_level(CL_LOG_ERR); /* the rejection's warning is expected */
	assert_int_equal(cl_calib_camera(imgs, names, NV + 1, &b, 0, &est, views, &res), 0);
	cl_log_set_level(CL_LOG_INFO);
	print_message("calib: rms %.4f px over %d views; fx %.3f (%.3f) fy %.3f (%.3f) cx %.3f (%.3f) cy %.3f (%.3f); "
		      "k1 %.4f k2 %.4f p1 %.2e p2 %.2e; std fx %.2f cx %.2f cy %.2f\n",
		      res.rms_px, res.n_used, est.fx, truth.fx, est.fy, truth.fy, est.cx, truth.cx, est.cy, truth.cy,
		      est.dist[0], est.dist[1], est.dist[2], est.dist[3], res.std_fx, res.std_cx, res.std_cy);
	assert_int_equal(res.n_used, NV);
	assert_int_equal(views[NV].found, 0);
	assert_true(isnan(views[NV].rms_px));
	for (int k = 0; k < NV; k++) {
		assert_int_equal(views[k].found, 1);
		assert_true(views[k].rms_px < 0.1);
	}
	assert_true(res.rms_px < 0.1);
	/* the bar: focal length and principal point within 0.1 % */
	assert_true(fabs(est.fx / truth.fx - 1) < 1e-3);
	assert_true(fabs(est.fy / truth.fy - 1) < 1e-3);
	assert_true(fabs(est.cx / truth.cx - 1) < 1e-3);
	assert_true(fabs(est.cy / truth.cy - 1) < 1e-3);
	assert_int_equal(est.width, 1600);
	/* the board poses come back too */
	for (int k = 0; k < NV; k++) {
		/* the corner order is canonical (calib.h), so the pose is the board's own */
		cl_tf T = board_pose(&b, v[k][0], v[k][1], z[k], v[k][3], v[k][4], v[k][5]);
		assert_true(cl_tf_angle_between(&T, &views[k].T_C_B) < 0.05 * DEG);
		assert_true(cl_tf_dist_between(&T, &views[k].T_C_B) < 2.0);
	}

	/* too few boards: an error that names the rejected image */
	cl_log_set_level(CL_LOG_ERR);
	assert_int_equal(cl_calib_camera(imgs + NV - 2, names + NV - 2, 3, &b, 0, &est, NULL, NULL), -CL_ENOTFOUND);
	cl_log_set_level(CL_LOG_INFO);
	assert_non_null(strstr(cl_err_msg(), "empty.png"));
	assert_non_null(strstr(cl_err_msg(), "2 of 3"));

	for (int k = 0; k <= NV; k++)
		cl_image_finish(&imgs[k]);
	cl_undistort_map_destroy(map);
}

static void pallet_pose_from_board(void **state)
{
	(void)state;
	cl_camera_model truth;
	cl_camera_model_default_cell(&truth);
	/* a slightly tilted, turned camera, so that no axis lines up by luck */
	double t[3] = { 180, 125, 1245 };
	truth.T_P_C = cl_tf_from_rpy(M_PI + 0.02, -0.015, 0.03, t);
	cl_undistort_map *map;
	assert_int_equal(cl_undistort_map_create(&truth, &map), 0);
	cl_calib_board b = { 11, 8, 20.0 };
	/* the board lies face up on the pallet, its first corner at (60, 220, 0), its x along the pallet's x and
	 * its y along the pallet's -y: B's z points down */
	double corner[3] = { 60, 220, 0 };
	cl_tf T_P_B = cl_tf_from_rpy(M_PI, 0, 0.05, corner);
	struct scene s = { .cam = &truth, .map = map, .b = &b };
	cl_tf T_C_P = cl_tf_inv(&truth.T_P_C);
	s.T_C_B = cl_tf_mul(&T_C_P, &T_P_B);
	s.T_B_C = cl_tf_inv(&s.T_C_B);
	assert_true(board_visible(&truth, &b, &s.T_C_B, 10));
	cl_image img;
	render(&s, &img);
	if (getenv("CL_TEST_CALIB_SAVE"))
		cl_image_save("pallet.png", &img);
	cl_camera_model est = truth;
	est.T_P_C = cl_tf_identity();
	double rms;
	assert_int_equal(cl_calib_pallet(&est, &img, &b, &T_P_B, &rms), 0);
	double dt = cl_tf_dist_between(&est.T_P_C, &truth.T_P_C), da = cl_tf_angle_between(&est.T_P_C, &truth.T_P_C);
	print_message("pallet: rms %.4f px, camera position error %.4f mm, angle error %.5f deg\n", rms, dt, da / DEG);
	assert_true(rms < 0.1);
	assert_true(dt < 0.5);
	assert_true(da < 0.01 * DEG);
	/* what matters downstream: the pallet top's points map to the right pixels */
	double pp[3] = { 300, 40, 0 }, u1[2], u2[2];
	cl_camera_project(&truth, pp, u1);
	cl_camera_project(&est, pp, u2);
	assert_near(u1[0], u2[0], 0.05);
	assert_near(u1[1], u2[1], 0.05);
	/* no board: not found */
	memset(img.data, TABLE, img.stride * img.height);
	assert_int_equal(cl_calib_pallet(&est, &img, &b, &T_P_B, &rms), -CL_ENOTFOUND);
	cl_image_finish(&img);
	cl_undistort_map_destroy(map);
}

/* ---- laser plane ---- */

static cl_tf T_P_W_cell(void)
{
	double m[16] = { 1, 0, 0, 350, 0, 1, 0, -130, 0, 0, 1, -100, 0, 0, 0, 1 };
	cl_tf T_W_P;
	assert_int_equal(cl_tf_from_m16(m, "T_W_P", &T_W_P), 0);
	return cl_tf_inv(&T_W_P);
}

static cl_tf T_T_L_cell(void)
{
	double m[16] = { -0.5, 0, 0.8660254037844386, 80, 0, 1, 0, 0, -0.8660254037844386, 0, -0.5, 50, 0, 0, 0, 1 };
	cl_tf T;
	assert_int_equal(cl_tf_from_m16(m, "T_T_L", &T), 0);
	return T;
}

/* The flange at (x, y, h) over the pallet (in P), tool down, tilted by (rx, ry) and turned by rz. */
static cl_tf flange(const cl_tf *T_P_W, double x, double y, double h, double rx, double ry, double rz)
{
	cl_tf T_W_P = cl_tf_inv(T_P_W);
	double p[3] = { x, y, h }, w[3];
	cl_tf_apply(&T_W_P, p, w);
	cl_tf down = cl_tf_from_rpy(M_PI + rx, ry, rz, NULL);
	cl_tf T = cl_tf_mul(&T_W_P, &down);
	for (int i = 0; i < 3; i++)
		T.t[i] = w[i];
	return T;
}

/* The laser line on z = height, seen by the camera: n pixels along it, optionally with noise (px). */
static uint32_t line_pixels(const cl_camera_model *cam, const cl_tf *T_P_W, const cl_tf *T_W_T, const cl_tf *T_T_L,
			    double height, double noise_px, unsigned *seed, double *uv, uint32_t max)
{
	cl_tf a = cl_tf_mul(T_P_W, T_W_T), T_P_L = cl_tf_mul(&a, T_T_L);
	cl_plane pl = cl_plane_from_tf(&T_P_L);
	uint32_t n = 0;
	for (double y = -20; y <= 280 && n < max; y += 2) {
		/* on the line: n.x x + n.y y + n.z h + d = 0 */
		double p[3] = { -(pl.n[1] * y + pl.n[2] * height + pl.d) / pl.n[0], y, height }, q[2];
		if (cl_camera_project(cam, p, q) < 0 || q[0] < 0 || q[1] < 0 || q[0] > cam->width - 1 ||
		    q[1] > cam->height - 1)
			continue;
		if (noise_px > 0) {
			double u1 = (rand_r(seed) + 1.0) / (RAND_MAX + 2.0), u2 = (rand_r(seed) + 1.0) / (RAND_MAX + 2.0);
			q[0] += noise_px * sqrt(-2 * log(u1)) * cos(2 * M_PI * u2);
		}
		uv[2 * n] = q[0];
		uv[2 * n + 1] = q[1];
		n++;
	}
	return n;
}

static void laser_plane_fit(void **state)
{
	(void)state;
	cl_camera_model cam;
	cl_camera_model_default_cell(&cam);
	cl_tf T_P_W = T_P_W_cell(), T_T_L = T_T_L_cell();
	cl_plane truth = cl_plane_from_tf(&T_T_L);
	/* four poses: two flange heights over the pallet, one over a 40 mm gauge block, one tilted */
	const double poses[][7] = {
		{ -60, 130, 300, 0, 0, 0, 0 },   { -40, 110, 340, 0, 0, 0, 0 },
		{ -80, 150, 300, 0, 0, 0, 40 },  { -50, 130, 320, 5 * DEG, -4 * DEG, 0.1, 0 },
	};
	static double uv[4][2 * 400];
	cl_laser_view views[4];
	unsigned seed = 11;
	for (int noisy = 0; noisy < 2; noisy++) {
		for (int k = 0; k < 4; k++) {
			cl_tf T_W_T = flange(&T_P_W, poses[k][0], poses[k][1], poses[k][2], poses[k][3], poses[k][4],
					     poses[k][5]);
			views[k] = (cl_laser_view){ .T_W_T = T_W_T, .height_mm = poses[k][6], .uv = uv[k] };
			views[k].n = line_pixels(&cam, &T_P_W, &T_W_T, &T_T_L, poses[k][6], noisy ? 0.1 : 0, &seed, uv[k],
						 400);
			assert_true(views[k].n > 80);
		}
		cl_laser_fit fit;
		assert_int_equal(cl_calib_laser(&cam, &T_P_W, views, 4, &fit), 0);
		double dot = fit.plane_T.n[0] * truth.n[0] + fit.plane_T.n[1] * truth.n[1] + fit.plane_T.n[2] * truth.n[2];
		double ang = acos(fmin(1, fabs(dot)));
		print_message("laser fit (%s): normal off by %.4f deg, d %.4f mm (truth %.4f), rms %.4f mm, max %.4f mm, "
			      "spread %.1f mm, %u points\n",
			      noisy ? "0.1 px noise" : "no noise", ang / DEG, fit.plane_T.d, truth.d, fit.rms_mm,
			      fit.max_mm, fit.spread_mm, fit.n_points);
		assert_false(fit.weak);
		assert_true(dot > 0); /* the same orientation as sim.conf's T_T_L (d <= 0) */
		if (!noisy) {
			assert_true(ang < 1e-6);
			assert_near(fit.plane_T.d, truth.d, 1e-4);
			assert_true(fit.rms_mm < 1e-4);
		} else {
			assert_true(ang < 0.05 * DEG);
			assert_near(fit.plane_T.d, truth.d, 0.1);
			assert_true(fit.rms_mm > 0.001 && fit.rms_mm < 0.1);
		}
		/* T_T_L: its z = 0 plane is the fitted plane, its y the fan direction (the flange's y here) */
		cl_plane back = cl_plane_from_tf(&fit.T_T_L);
		for (int i = 0; i < 3; i++)
			assert_near(back.n[i], fit.plane_T.n[i], 1e-12);
		assert_near(back.d, fit.plane_T.d, 1e-9);
		assert_true(fit.T_T_L.r[4] > 0.99);
	}
	/* three times the same pose over the same surface: the plane's tilt about the line is unconstrained */
	for (int k = 0; k < 3; k++) {
		cl_tf T_W_T = flange(&T_P_W, -60, 130, 300, 0, 0, 0);
		views[k] = (cl_laser_view){ .T_W_T = T_W_T, .height_mm = 0, .uv = uv[k] };
		views[k].n = line_pixels(&cam, &T_P_W, &T_W_T, &T_T_L, 0, 0, &seed, uv[k], 400);
	}
	cl_laser_fit fit;
	cl_log_set_level(CL_LOG_ERR);
	assert_int_equal(cl_calib_laser(&cam, &T_P_W, views, 3, &fit), 0);
	cl_log_set_level(CL_LOG_INFO);
	assert_true(fit.weak);
	assert_true(fit.spread_mm < 1);
	/* two views: refused */
	assert_int_equal(cl_calib_laser(&cam, &T_P_W, views, 2, &fit), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "three"));
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(model_file_round_trip),
		cmocka_unit_test(model_file_errors),
		cmocka_unit_test(intrinsics_from_rendered_boards),
		cmocka_unit_test(pallet_pose_from_board),
		cmocka_unit_test(laser_plane_fit),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
