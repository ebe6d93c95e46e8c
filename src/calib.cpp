/* Calibration with OpenCV's calib3d: camera model files, intrinsics, pallet pose, laser plane. */
#include "clampless/calib.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/core/persistence.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cctype>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

namespace {

/* A matrix key: present, a matrix, of one of the accepted sizes, every element finite. */
int read_matrix(const cv::FileStorage &fs, const char *path, const char *key, cv::Mat &out)
{
	cv::FileNode n = fs[key];
	if (n.empty() || n.isNone())
		return cl_errorf(-CL_ENOTFOUND, "%s: missing key %s", path, key);
	cv::Mat m;
	try {
		/* OpenCV allocates rows x cols before it reads the data: a lying size is gigabytes. Ours are <= 4x4 or
		 * 1x14 / 14x1. */
		cv::FileNode nr = n["rows"], nc = n["cols"];
		if (!n.isMap() || !nr.isInt() || !nc.isInt() || (int)nr < 1 || (int)nc < 1 || (int)nr > 16 ||
		    (int)nc > 16)
			return cl_errorf(-CL_EFORMAT, "%s: %s: expected an !!opencv-matrix with rows and cols in 1..16", path,
					 key);
		n >> m;
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EFORMAT, "%s: %s: not a matrix (%s)", path, key, e.msg.c_str());
	}
	if (m.empty())
		return cl_errorf(-CL_EFORMAT, "%s: %s: expected an !!opencv-matrix (rows, cols, dt, data)", path, key);
	if (m.channels() != 1)
		return cl_errorf(-CL_EFORMAT, "%s: %s: expected a single-channel matrix", path, key);
	m.convertTo(out, CV_64F);
	for (int r = 0; r < out.rows; r++)
		for (int c = 0; c < out.cols; c++)
			if (!std::isfinite(out.at<double>(r, c)))
				return cl_errorf(-CL_EFORMAT, "%s: %s: element (%d, %d) is not a finite number", path, key,
						 r, c);
	return 0;
}

int read_size(const cv::FileStorage &fs, const char *path, const char *key, uint32_t *out)
{
	cv::FileNode n = fs[key];
	if (n.empty() || n.isNone())
		return cl_errorf(-CL_ENOTFOUND, "%s: missing key %s", path, key);
	if (!n.isInt())
		return cl_errorf(-CL_EFORMAT, "%s: %s: expected an integer", path, key);
	int v = (int)n;
	if (v < 1 || v > 65535)
		return cl_errorf(-CL_ERANGE, "%s: %s: %d is not in 1..65535", path, key, v);
	*out = (uint32_t)v;
	return 0;
}

cv::Mat as_mat(const cl_image &img)
{
	return cv::Mat((int)img.height, (int)img.width, CV_8UC1, img.data, img.stride);
}

cl_tf tf_from_rt(const cv::Mat &rvec, const cv::Mat &tvec)
{
	cv::Mat R;
	cv::Rodrigues(rvec, R);
	cl_tf T;
	for (int i = 0; i < 3; i++) {
		for (int j = 0; j < 3; j++)
			T.r[3 * i + j] = R.at<double>(i, j);
		T.t[i] = tvec.at<double>(i);
	}
	return T;
}

std::vector<cv::Point3f> board_points(const cl_calib_board &b)
{
	std::vector<cv::Point3f> p;
	for (int j = 0; j < b.rows; j++)
		for (int i = 0; i < b.cols; i++)
			p.emplace_back((float)(i * b.square_mm), (float)(j * b.square_mm), 0.0f);
	return p;
}

int check_board(const cl_calib_board *b)
{
	if (!b || b->cols < 3 || b->rows < 3 || b->cols > 100 || b->rows > 100 || !(b->square_mm > 0) ||
	    !std::isfinite(b->square_mm))
		return cl_errorf(-CL_EINVAL, "calib: board must have 3..100 inner corners each way and a square > 0 mm");
	if ((b->cols + b->rows) % 2 == 0)
		return cl_errorf(-CL_EINVAL,
				 "calib: board %dx%d: one of the inner-corner counts must be odd and the other even, "
				 "or its orientation is ambiguous",
				 b->cols, b->rows);
	return 0;
}

/* Mean grey level of a 5x5 patch around (x, y); -1 outside the image. */
double patch_mean(const cv::Mat &m, cv::Point2f p)
{
	int x = (int)std::lround(p.x), y = (int)std::lround(p.y);
	if (x < 2 || y < 2 || x >= m.cols - 2 || y >= m.rows - 2)
		return -1;
	double s = 0;
	for (int j = -2; j <= 2; j++)
		for (int i = -2; i <= 2; i++)
			s += m.at<uint8_t>(y + j, x + i);
	return s / 25;
}

bool find_corners(const cv::Mat &m, const cl_calib_board &b, std::vector<cv::Point2f> &corners)
{
	/* The classic quad detector first (~40 ms on 1600x1200), the sector-based one when it fails (~1 s, more
	 * robust to blur and glare; its ACCURACY mode costs seconds an image and gains nothing after
	 * cornerSubPix on sharp images). */
	cv::Size ps(b.cols, b.rows);
	try {
		if (!cv::findChessboardCorners(m, ps, corners,
					       cv::CALIB_CB_ADAPTIVE_THRESH | cv::CALIB_CB_NORMALIZE_IMAGE |
						       cv::CALIB_CB_FAST_CHECK) &&
		    !cv::findChessboardCornersSB(m, ps, corners, cv::CALIB_CB_NORMALIZE_IMAGE))
			return false;
		/* the refinement window: a third of the smallest corner spacing, 3 .. 15 px half-size */
		double sp = 1e9;
		for (int j = 0; j < b.rows; j++)
			for (int i = 0; i + 1 < b.cols; i++)
				sp = std::min(sp, (double)cv::norm(corners[(size_t)(j * b.cols + i)] -
								   corners[(size_t)(j * b.cols + i + 1)]));
		int w = std::max(3, std::min(15, (int)(sp / 3)));
		cv::cornerSubPix(m, corners, cv::Size(w, w), cv::Size(-1, -1),
				 cv::TermCriteria(cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 100, 1e-4));
	} catch (const cv::Exception &) {
		return false;
	}
	/* It may number the corners from either end (opencv issue 22083). With one count odd and the other even
	 * the board's two corner squares at the ends of the diagonal have different colours: make the first
	 * corner the one whose outer square is the black one. */
	int n = b.cols * b.rows;
	cv::Point2f c0 = corners[0], c11 = corners[(size_t)b.cols + 1];
	cv::Point2f cl = corners[(size_t)n - 1], cl11 = corners[(size_t)n - 2 - b.cols];
	double g0 = patch_mean(m, 1.5f * c0 - 0.5f * c11), gl = patch_mean(m, 1.5f * cl - 0.5f * cl11);
	if (g0 >= 0 && gl >= 0 && gl < g0)
		std::reverse(corners.begin(), corners.end());
	return true;
}

void set_intrinsics(cl_camera_model *m, const cv::Mat &K, const cv::Mat &D, cv::Size size)
{
	m->width = (uint32_t)size.width;
	m->height = (uint32_t)size.height;
	m->fx = K.at<double>(0, 0);
	m->fy = K.at<double>(1, 1);
	m->cx = K.at<double>(0, 2);
	m->cy = K.at<double>(1, 2);
	std::memset(m->dist, 0, sizeof m->dist);
	for (int i = 0; i < (int)D.total() && i < 8; i++)
		m->dist[i] = D.at<double>(i);
}

cv::Mat camera_matrix(const cl_camera_model &m)
{
	return (cv::Mat_<double>(3, 3) << m.fx, 0, m.cx, 0, m.fy, m.cy, 0, 0, 1);
}

cv::Mat dist_coeffs(const cl_camera_model &m)
{
	bool rational = m.dist[5] != 0 || m.dist[6] != 0 || m.dist[7] != 0;
	cv::Mat D(1, rational ? 8 : 5, CV_64F);
	for (int i = 0; i < D.cols; i++)
		D.at<double>(i) = m.dist[i];
	return D;
}

} // namespace

extern "C" {

static int load_model(const char *path, cl_camera_model *out, int pose_optional);

/* No exception may leave a C entry point (std::terminate): OpenCV's FileStorage throws cv::Exception and, on
 * some malformed files, std::length_error and the like. */
int cl_calib_load(const char *path, cl_camera_model *out, int pose_optional)
{
	try {
		return load_model(path, out, pose_optional);
	} catch (const std::exception &e) {
		return cl_errorf(-CL_EFORMAT, "%s: not a readable camera file: %s", path ? path : "calib", e.what());
	} catch (...) {
		return cl_errorf(-CL_EFORMAT, "%s: not a readable camera file", path ? path : "calib");
	}
}

/* OpenCV 4.6's YAML parser never returns on some malformed files (fuzz_calib found one: an indented key, then a
 * line like "abc-"). So a YAML camera file is first checked line by line against the shapes FileStorage writes:
 * comments, "key: value" at the top level, indented "key: value" inside a mapping (a matrix's rows, cols, dt,
 * data), and continuation lines of an open [ ... ] list. Anything else is refused with its line number, before
 * OpenCV sees the file. */
static bool is_key_line(const char *l, const char *end)
{
	const char *p = l;
	if (p == end || !(std::isalpha((unsigned char)*p) || *p == '_'))
		return false;
	while (p < end && (std::isalnum((unsigned char)*p) || *p == '_' || *p == '-'))
		p++;
	return p < end && *p == ':' && (p + 1 == end || p[1] == ' ' || p[1] == '\t');
}

static int yaml_precheck(const char *path, const std::string &text)
{
	int depth = 0; /* open [ and { of a flow list or map */
	size_t pos = 0;
	for (int line = 1; pos < text.size(); line++) {
		size_t nl = text.find('\n', pos);
		if (nl == std::string::npos)
			nl = text.size();
		const char *b = text.data() + pos, *e = text.data() + nl;
		pos = nl + 1;
		if (e > b && e[-1] == '\r')
			e--;
		for (const char *c = b; c < e; c++)
			if (*c == '\0' || ((unsigned char)*c < 0x20 && *c != '\t'))
				return cl_errorf(-CL_EFORMAT, "%s:%d: control character in a YAML camera file", path, line);
		const char *t = b;
		while (t < e && (*t == ' ' || *t == '\t'))
			t++;
		bool ok;
		if (depth > 0)
			ok = true; /* inside a flow list: its own brackets are counted below */
		else if (t == e || *t == '#')
			ok = true;
		else if (line == 1)
			ok = e - b >= 5 && std::strncmp(b, "%YAML", 5) == 0;
		else if (e - b == 3 && std::strncmp(b, "---", 3) == 0)
			ok = true;
		else
			ok = is_key_line(t, e);
		if (!ok)
			return cl_errorf(-CL_EFORMAT,
					 "%s:%d: not a line of a camera file (expected \"key: value\", a matrix's indented "
					 "\"rows: N\" / \"data: [ ... ]\", or a comment)",
					 path, line);
		bool quoted = false;
		for (const char *c = t; c < e; c++) {
			if (*c == '"')
				quoted = !quoted;
			else if (quoted)
				continue;
			else if (*c == '#' && depth == 0 && (c == t || c[-1] == ' '))
				break;
			else if (*c == '[' || *c == '{')
				depth++;
			else if (*c == ']' || *c == '}') {
				if (--depth < 0)
					return cl_errorf(-CL_EFORMAT, "%s:%d: unbalanced '%c'", path, line, *c);
			}
		}
		if (depth > 64)
			return cl_errorf(-CL_EFORMAT, "%s:%d: lists nested too deep", path, line);
	}
	if (depth != 0)
		return cl_errorf(-CL_EFORMAT, "%s: a [ ... ] list is not closed at the end of the file", path);
	return 0;
}

static int load_model(const char *path, cl_camera_model *out, int pose_optional)
{
	if (!path || !out)
		return cl_errorf(-CL_EINVAL, "calib: no file given");
	FILE *f = std::fopen(path, "r");
	if (!f)
		return cl_errorf(-errno, "%s: cannot open: %s", path, std::strerror(errno));
	std::string text;
	{
		char buf[65536];
		size_t k;
		while ((k = std::fread(buf, 1, sizeof buf, f)) > 0) {
			text.append(buf, k);
			if (text.size() > (16u << 20)) {
				std::fclose(f);
				return cl_errorf(-CL_EFORMAT, "%s: larger than 16 MB: not a camera file", path);
			}
		}
	}
	std::fclose(f);
	/* YAML (what clamplessctl calib writes) is checked first; XML and JSON go to OpenCV as they are */
	size_t first = text.find_first_not_of(" \t\r\n");
	if (first != std::string::npos && text[first] != '<' && text[first] != '{') {
		int rc = yaml_precheck(path, text);
		if (rc < 0)
			return rc;
	}
	cv::FileStorage fs;
	try {
		if (!fs.open(path, cv::FileStorage::READ))
			return cl_errorf(-CL_EFORMAT, "%s: not an OpenCV FileStorage file (YAML, XML or JSON)", path);
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EFORMAT, "%s: not a readable FileStorage file: %s", path, e.msg.c_str());
	}
	/* fs[key] throws (an abort through this C entry point) when the top level is not a map. */
	try {
		if (!fs.root().isMap())
			return cl_errorf(-CL_EFORMAT, "%s: the top level is not a map of keys (image_width, camera_matrix, ...)",
					 path);
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EFORMAT, "%s: not a readable FileStorage file: %s", path, e.msg.c_str());
	}
	cl_camera_model m;
	std::memset(&m, 0, sizeof m);
	m.T_P_C = cl_tf_identity();
	int rc;
	if ((rc = read_size(fs, path, "image_width", &m.width)) < 0 ||
	    (rc = read_size(fs, path, "image_height", &m.height)) < 0)
		return rc;
	cv::Mat K, D;
	if ((rc = read_matrix(fs, path, "camera_matrix", K)) < 0)
		return rc;
	if (K.rows != 3 || K.cols != 3)
		return cl_errorf(-CL_EFORMAT, "%s: camera_matrix: expected a 3x3 matrix, got %dx%d", path, K.rows, K.cols);
	double fx = K.at<double>(0, 0), fy = K.at<double>(1, 1);
	if (!(fx > 0) || !(fy > 0))
		return cl_errorf(-CL_ERANGE, "%s: camera_matrix: fx and fy must be > 0 (got %g, %g)", path, fx, fy);
	if (std::fabs(K.at<double>(0, 1)) > 1e-9 * fx)
		return cl_errorf(-CL_EUNSUPPORTED, "%s: camera_matrix: skew (element (0, 1) = %g) is not supported", path,
				 K.at<double>(0, 1));
	if (K.at<double>(1, 0) != 0 || K.at<double>(2, 0) != 0 || K.at<double>(2, 1) != 0 || K.at<double>(2, 2) != 1)
		return cl_errorf(-CL_EFORMAT, "%s: camera_matrix: last row must be 0 0 1 and element (1, 0) 0", path);
	if ((rc = read_matrix(fs, path, "distortion_coefficients", D)) < 0)
		return rc;
	int nd = (int)D.total();
	if ((D.rows != 1 && D.cols != 1) || (nd != 4 && nd != 5 && nd != 8 && nd != 12 && nd != 14))
		return cl_errorf(-CL_EFORMAT, "%s: distortion_coefficients: expected 1xN or Nx1 with N = 4, 5, 8 (or 12, "
				 "14 with the extra terms 0), got %dx%d", path, D.rows, D.cols);
	for (int i = 8; i < nd; i++)
		if (D.at<double>(i) != 0)
			return cl_errorf(-CL_EUNSUPPORTED, "%s: distortion_coefficients: element %d (thin prism / tilt "
					 "model) is not supported unless 0", path, i);
	m.fx = fx;
	m.fy = fy;
	m.cx = K.at<double>(0, 2);
	m.cy = K.at<double>(1, 2);
	for (int i = 0; i < nd && i < 8; i++)
		m.dist[i] = D.at<double>(i);
	int has_pose = 0;
	cv::FileNode pn = fs["T_P_C"];
	if (!pn.empty() && !pn.isNone()) {
		cv::Mat T;
		if ((rc = read_matrix(fs, path, "T_P_C", T)) < 0)
			return rc;
		if (T.rows != 4 || T.cols != 4)
			return cl_errorf(-CL_EFORMAT, "%s: T_P_C: expected a 4x4 matrix, got %dx%d", path, T.rows, T.cols);
		double m16[16];
		for (int i = 0; i < 16; i++)
			m16[i] = T.at<double>(i / 4, i % 4);
		std::string what = std::string(path) + ": T_P_C";
		if ((rc = cl_tf_from_m16(m16, what.c_str(), &m.T_P_C)) < 0)
			return rc;
		has_pose = 1;
	} else if (!pose_optional) {
		return cl_errorf(-CL_ENOTFOUND, "%s: missing key T_P_C (the camera's pose on the pallet: run "
				 "`clamplessctl calib pallet`)", path);
	}
	if ((rc = cl_camera_model_check(&m, path)) < 0)
		return rc;
	*out = m;
	return has_pose;
}

int cl_calib_save(const char *path, const cl_camera_model *m, int with_pose, double rms_px)
{
	if (!path || !m)
		return cl_errorf(-CL_EINVAL, "calib: no file or model given");
	int rc = cl_camera_model_check(m, path);
	if (rc < 0)
		return rc;
	/* our own check first: OpenCV would print its own complaint to stderr */
	FILE *f = std::fopen(path, "w");
	if (!f)
		return cl_errorf(-errno, "%s: cannot open for writing: %s", path, std::strerror(errno));
	std::fclose(f);
	try {
		cv::FileStorage fs(path, cv::FileStorage::WRITE);
		if (!fs.isOpened())
			return cl_errorf(-CL_EIO, "%s: cannot open for writing", path);
		fs.writeComment("clampless camera model (OpenCV pinhole + distortion); T_P_C maps camera points into "
				"the pallet frame, mm");
		fs << "image_width" << (int)m->width;
		fs << "image_height" << (int)m->height;
		fs << "camera_matrix" << camera_matrix(*m);
		fs << "distortion_coefficients" << dist_coeffs(*m);
		if (with_pose) {
			double m16[16];
			cl_tf_to_m16(&m->T_P_C, m16);
			fs << "T_P_C" << cv::Mat(4, 4, CV_64F, m16).clone();
		}
		if (rms_px >= 0)
			fs << "avg_reprojection_error" << rms_px;
		fs.release();
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EIO, "%s: cannot write: %s", path, e.msg.c_str());
	}
	return 0;
}

int cl_calib_board_parse(const char *text, double square_mm, cl_calib_board *out)
{
	int c, r, n = 0;
	if (!text || std::sscanf(text, "%dx%d%n", &c, &r, &n) != 2 || text[n] != '\0')
		return cl_errorf(-CL_EINVAL, "calib: board \"%s\": expected COLSxROWS inner corners, e.g. 9x6",
				 text ? text : "");
	cl_calib_board b = { c, r, square_mm };
	int rc = check_board(&b);
	if (rc < 0)
		return rc;
	*out = b;
	return 0;
}

int cl_calib_camera(const cl_image *imgs, const char *const *names, int n, const cl_calib_board *board,
		    unsigned flags, cl_camera_model *model, cl_calib_view *views, cl_calib_result *res)
{
	int rc = check_board(board);
	if (rc < 0)
		return rc;
	if (!imgs || n < 1 || !model)
		return cl_errorf(-CL_EINVAL, "calib camera: no images");
	std::vector<std::vector<cv::Point3f>> obj;
	std::vector<std::vector<cv::Point2f>> pix;
	std::vector<int> used;
	std::string rejected;
	const std::vector<cv::Point3f> bp = board_points(*board);
	cv::Size size((int)imgs[0].width, (int)imgs[0].height);
	char nb[32];
	for (int i = 0; i < n; i++) {
		const char *name = names && names[i] ? names[i] : (std::snprintf(nb, sizeof nb, "image %d", i), nb);
		if (views) {
			views[i].found = 0;
			views[i].rms_px = NAN;
			views[i].T_C_B = cl_tf_identity();
		}
		if (!imgs[i].data || (int)imgs[i].width != size.width || (int)imgs[i].height != size.height)
			return cl_errorf(-CL_EINVAL, "calib camera: %s is %ux%u, the first image %dx%d: one camera, one size",
					 name, imgs[i].width, imgs[i].height, size.width, size.height);
		std::vector<cv::Point2f> corners;
		if (!find_corners(as_mat(imgs[i]), *board, corners)) {
			cl_warn("calib camera: %s: board %dx%d not found, image rejected", name, board->cols, board->rows);
			rejected += rejected.empty() ? name : std::string(", ") + name;
			continue;
		}
		obj.push_back(bp);
		pix.push_back(corners);
		used.push_back(i);
	}
	if (used.size() < 3)
		return cl_errorf(-CL_ENOTFOUND, "calib camera: board found in %zu of %d images (3 needed); rejected: %s",
				 used.size(), n, rejected.empty() ? "none" : rejected.c_str());
	int cvflags = 0;
	if (!(flags & CL_CALIB_K3))
		cvflags |= cv::CALIB_FIX_K3;
	if (flags & CL_CALIB_RATIONAL)
		cvflags |= cv::CALIB_RATIONAL_MODEL;
	if (!(flags & CL_CALIB_TANGENTIAL))
		cvflags |= cv::CALIB_ZERO_TANGENT_DIST;
	cv::Mat K, D, std_in, std_ex, per_view;
	std::vector<cv::Mat> rvecs, tvecs;
	double rms;
	try {
		rms = cv::calibrateCamera(obj, pix, size, K, D, rvecs, tvecs, std_in, std_ex, per_view, cvflags,
					  cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 200, 1e-14));
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_ERANGE, "calib camera: calibration failed: %s", e.msg.c_str());
	}
	K.convertTo(K, CV_64F);
	D.convertTo(D, CV_64F);
	cl_camera_model m = *model;
	set_intrinsics(&m, K, D, size);
	if ((rc = cl_camera_model_check(&m, "calib camera result")) < 0)
		return rc;
	*model = m;
	for (size_t k = 0; k < used.size(); k++)
		if (views) {
			views[used[k]].found = 1;
			views[used[k]].rms_px = per_view.at<double>((int)k);
			views[used[k]].T_C_B = tf_from_rt(rvecs[k], tvecs[k]);
		}
	if (res) {
		res->rms_px = rms;
		res->n_used = (int)used.size();
		res->std_fx = std_in.at<double>(0);
		res->std_fy = std_in.at<double>(1);
		res->std_cx = std_in.at<double>(2);
		res->std_cy = std_in.at<double>(3);
	}
	return 0;
}

int cl_calib_camera_files(const char *const *paths, int n, const cl_calib_board *board, unsigned flags,
			  cl_camera_model *model, cl_calib_view *views, cl_calib_result *res)
{
	if (!paths || n < 1)
		return cl_errorf(-CL_EINVAL, "calib camera: no image files");
	std::vector<cl_image> imgs((size_t)n);
	int rc = 0, loaded = 0;
	for (; loaded < n; loaded++) {
		if ((rc = cl_image_load(paths[loaded], &imgs[(size_t)loaded])) < 0)
			break;
	}
	if (rc == 0)
		rc = cl_calib_camera(imgs.data(), paths, n, board, flags, model, views, res);
	for (int i = 0; i < loaded; i++)
		cl_image_finish(&imgs[(size_t)i]);
	return rc;
}

int cl_calib_pallet(cl_camera_model *model, const cl_image *img, const cl_calib_board *board, const cl_tf *T_P_B,
		    double *rms_px)
{
	int rc = check_board(board);
	if (rc < 0)
		return rc;
	if (!model || !img || !img->data || !T_P_B)
		return cl_errorf(-CL_EINVAL, "calib pallet: NULL argument");
	if ((rc = cl_camera_model_check(model, "calib pallet camera")) < 0)
		return rc;
	if (img->width != model->width || img->height != model->height)
		return cl_errorf(-CL_EINVAL, "calib pallet: image %ux%u, camera model %ux%u", img->width, img->height,
				 model->width, model->height);
	std::vector<cv::Point2f> corners;
	if (!find_corners(as_mat(*img), *board, corners))
		return cl_errorf(-CL_ENOTFOUND, "calib pallet: board %dx%d not found in the image", board->cols,
				 board->rows);
	std::vector<cv::Point3f> bp = board_points(*board);
	cv::Mat K = camera_matrix(*model), D = dist_coeffs(*model), rvec, tvec;
	try {
		/* IPPE: the analytic planar solution, unambiguous for a board seen this steeply; then LM */
		if (!cv::solvePnP(bp, corners, K, D, rvec, tvec, false, cv::SOLVEPNP_IPPE))
			return cl_errorf(-CL_ERANGE, "calib pallet: solvePnP found no pose");
		cv::solvePnPRefineLM(bp, corners, K, D, rvec, tvec,
				     cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 100, 1e-14));
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_ERANGE, "calib pallet: solvePnP failed: %s", e.msg.c_str());
	}
	std::vector<cv::Point2f> re;
	cv::projectPoints(bp, rvec, tvec, K, D, re);
	double s = 0;
	for (size_t i = 0; i < re.size(); i++) {
		double du = re[i].x - corners[i].x, dv = re[i].y - corners[i].y;
		s += du * du + dv * dv;
	}
	double rms = std::sqrt(s / (double)re.size());
	cl_tf T_C_B = tf_from_rt(rvec, tvec), T_B_C = cl_tf_inv(&T_C_B);
	model->T_P_C = cl_tf_mul(T_P_B, &T_B_C);
	if (rms_px)
		*rms_px = rms;
	if (rms > 0.5)
		cl_warn("calib pallet: reprojection RMS %.3f px is high: check the intrinsics and the board", rms);
	return 0;
}

int cl_calib_laser(const cl_camera_model *cam, const cl_tf *T_P_W, const cl_laser_view *views, int n_views,
		   cl_laser_fit *out)
{
	if (!cam || !T_P_W || !views || !out)
		return cl_errorf(-CL_EINVAL, "calib laser: NULL argument");
	if (n_views < 3)
		return cl_errorf(-CL_EINVAL, "calib laser: %d views; three or more robot poses are needed", n_views);
	int rc = cl_camera_model_check(cam, "calib laser camera");
	if (rc < 0)
		return rc;
	std::vector<cv::Vec3d> pts;
	std::vector<size_t> first; /* where each view's points start */
	for (int k = 0; k < n_views; k++) {
		const cl_laser_view &v = views[k];
		if (v.n && !v.uv)
			return cl_errorf(-CL_EINVAL, "calib laser: view %d has no points", k);
		if (!std::isfinite(v.height_mm))
			return cl_errorf(-CL_EINVAL, "calib laser: view %d: height is not finite", k);
		cl_tf T_P_T = cl_tf_mul(T_P_W, &v.T_W_T), T_T_P = cl_tf_inv(&T_P_T);
		cl_plane surf = { { 0, 0, 1 }, -v.height_mm };
		first.push_back(pts.size());
		for (uint32_t i = 0; i < v.n; i++) {
			double pP[3], pT[3];
			if (cl_triangulate_pixel(cam, &surf, v.uv[2 * i], v.uv[2 * i + 1], pP, NULL) < 0)
				return cl_errorf(-CL_ERANGE, "calib laser: view %d point %u (%g, %g): its ray does not meet "
						 "the surface z = %g mm", k, i, v.uv[2 * i], v.uv[2 * i + 1], v.height_mm);
			cl_tf_apply(&T_T_P, pP, pT);
			pts.emplace_back(pT[0], pT[1], pT[2]);
		}
	}
	first.push_back(pts.size());
	if (pts.size() < 3)
		return cl_errorf(-CL_EINVAL, "calib laser: %zu points in all; at least 3 needed", pts.size());
	/* total least squares: the plane through the centroid, normal = the covariance's least eigenvector */
	cv::Vec3d c(0, 0, 0);
	for (const auto &p : pts)
		c += p;
	c *= 1.0 / (double)pts.size();
	cv::Matx33d C = cv::Matx33d::zeros();
	for (const auto &p : pts) {
		cv::Vec3d d = p - c;
		C += d * d.t();
	}
	C *= 1.0 / (double)pts.size();
	cv::Mat evals, evecs;
	cv::eigen(cv::Mat(C), evals, evecs); /* descending */
	cv::Vec3d nrm(evecs.at<double>(2, 0), evecs.at<double>(2, 1), evecs.at<double>(2, 2));
	double d = -nrm.dot(c);
	if (d > 0) {
		nrm = -nrm;
		d = -d;
	}
	/* the line direction: each view's principal direction, signs aligned, summed, put in the plane */
	cv::Vec3d dir(0, 0, 0);
	for (int k = 0; k < n_views; k++) {
		size_t a = first[(size_t)k], b = first[(size_t)k + 1];
		if (b - a < 2)
			continue;
		cv::Vec3d vc(0, 0, 0);
		for (size_t i = a; i < b; i++)
			vc += pts[i];
		vc *= 1.0 / (double)(b - a);
		cv::Matx33d Cv = cv::Matx33d::zeros();
		for (size_t i = a; i < b; i++) {
			cv::Vec3d e = pts[i] - vc;
			Cv += e * e.t();
		}
		cv::Mat ev, ex;
		cv::eigen(cv::Mat(Cv), ev, ex);
		cv::Vec3d l(ex.at<double>(0, 0), ex.at<double>(0, 1), ex.at<double>(0, 2));
		if (l[1] < 0 || (l[1] == 0 && l.dot(dir) < 0))
			l = -l;
		dir += l;
	}
	dir -= nrm * nrm.dot(dir);
	if (cv::norm(dir) < 1e-9) {
		/* no view had a line: any direction in the plane */
		cv::Vec3d ax = std::fabs(nrm[0]) < 0.9 ? cv::Vec3d(1, 0, 0) : cv::Vec3d(0, 1, 0);
		dir = ax - nrm * nrm.dot(ax);
	}
	dir *= 1.0 / cv::norm(dir);
	if (dir[1] < 0)
		dir = -dir;
	cv::Vec3d xax = dir.cross(nrm);
	double s2 = 0, mx = 0, sp = 0, spm = 0;
	for (const auto &p : pts) {
		double e = nrm.dot(p) + d;
		s2 += e * e;
		mx = std::max(mx, std::fabs(e));
		spm += xax.dot(p);
	}
	spm /= (double)pts.size();
	for (const auto &p : pts)
		sp += (xax.dot(p) - spm) * (xax.dot(p) - spm);
	cl_laser_fit f;
	std::memset(&f, 0, sizeof f);
	for (int i = 0; i < 3; i++)
		f.plane_T.n[i] = nrm[i];
	f.plane_T.d = d;
	cv::Vec3d o = -d * nrm; /* foot of the perpendicular from T's origin */
	for (int i = 0; i < 3; i++) {
		f.T_T_L.r[3 * i + 0] = xax[i];
		f.T_T_L.r[3 * i + 1] = dir[i];
		f.T_T_L.r[3 * i + 2] = nrm[i];
		f.T_T_L.t[i] = o[i];
	}
	f.n_points = (uint32_t)pts.size();
	f.rms_mm = std::sqrt(s2 / (double)pts.size());
	f.max_mm = mx;
	f.spread_mm = std::sqrt(sp / (double)pts.size());
	f.weak = f.spread_mm < 10.0;
	if (f.weak)
		cl_warn("calib laser: the %d poses are too alike: the lines spread only %.2f mm across their direction "
			"in the tool frame (10 mm or more needed); vary the flange height or tilt, or add a gauge block",
			n_views, f.spread_mm);
	*out = f;
	return 0;
}

} // extern "C"
