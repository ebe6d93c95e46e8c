/* Top view of a scan with its detections, and a frame with its laser line (include/clampless/view.h). */
#include "clampless/view.h"

#include "clampless/error.h"

#include <jansson.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

namespace {

/* Hand the Mat's pixels to a cl_view_image (copied into malloc'd memory, the C side frees). */
int to_image(const cv::Mat &m, cl_view_image *out)
{
	size_t n = (size_t)m.cols * m.rows * 3;
	auto *p = static_cast<uint8_t *>(malloc(n ? n : 1));
	if (!p)
		return cl_errorf(-ENOMEM, "view: out of memory for a %dx%d picture", m.cols, m.rows);
	for (int r = 0; r < m.rows; r++)
		memcpy(p + (size_t)r * m.cols * 3, m.ptr(r), (size_t)m.cols * 3);
	out->width = (uint32_t)m.cols;
	out->height = (uint32_t)m.rows;
	out->data = p;
	return 0;
}

void label(cv::Mat &img, const std::string &text, cv::Point at, const cv::Scalar &colour, double scale = 0.45)
{
	int base = 0;
	cv::Size sz = cv::getTextSize(text, cv::FONT_HERSHEY_SIMPLEX, scale, 1, &base);
	cv::Point org(std::clamp(at.x - sz.width / 2, 0, std::max(0, img.cols - sz.width)),
		      std::clamp(at.y, sz.height + 2, std::max(sz.height + 2, img.rows - base - 2)));
	cv::rectangle(img, org + cv::Point(-2, base + 1), org + cv::Point(sz.width + 2, -sz.height - 2),
		      cv::Scalar(0, 0, 0), cv::FILLED);
	cv::putText(img, text, org, cv::FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv::LINE_AA);
}

struct mapping {
	double x0, y1, s; /* x_min, y_max, mm per px */
	cv::Point2f px(double x, double y) const
	{
		return cv::Point2f((float)((x - x0) / s - 0.5), (float)((y1 - y) / s - 0.5));
	}
};

/* The model's silhouette seen from above, at its pose, as a mask. */
void silhouette(const cl_mesh *mesh, const cl_tf &T, const mapping &m, cv::Mat &mask)
{
	std::vector<cv::Point> tri(3);
	for (uint32_t t = 0; t < mesh->n_triangles; t++) {
		for (int k = 0; k < 3; k++) {
			const float *v = mesh->vertices + 3 * (size_t)mesh->triangles[3 * t + k];
			double pm[3] = { v[0], v[1], v[2] }, pp[3];
			cl_tf_apply(&T, pm, pp);
			cv::Point2f q = m.px(pp[0], pp[1]);
			tri[k] = cv::Point((int)std::lround(q.x * 16), (int)std::lround(q.y * 16)); /* 4 bits of sub-pixel */
		}
		cv::fillConvexPoly(mask, tri, cv::Scalar(255), cv::LINE_8, 4);
	}
}

} // namespace

extern "C" {

void cl_view_image_finish(cl_view_image *img)
{
	if (!img)
		return;
	free(img->data);
	memset(img, 0, sizeof *img);
}

int cl_view_save_png(const char *path, const cl_view_image *img)
{
	if (!path || !img || !img->data || !img->width || !img->height)
		return cl_errorf(-CL_EINVAL, "view: nothing to save");
	cv::Mat m((int)img->height, (int)img->width, CV_8UC3, img->data);
	bool ok = false;
	try {
		ok = cv::imwrite(path, m);
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EIO, "%s: %s", path, e.what());
	}
	if (!ok)
		return cl_errorf(-CL_EIO, "%s: cannot write the picture (folder missing, not writable, or not .png?)", path);
	return 0;
}

void cl_view_params_default(cl_view_params *p)
{
	memset(p, 0, sizeof *p);
	p->mm_per_px = 0.5;
	p->margin_mm = 10;
	p->pallet_eps_mm = 0.5;
	p->fill_mm = 4;
	p->min_blob_mm2 = 30;
	p->min_blob_height_mm = 2;
	p->max_side = 4000;
}

int cl_view_top(const cl_cloud *cloud, const cl_view_part *parts, size_t n_parts, const cl_view_params *pp,
		cl_view_image *out, cl_view_info *info)
{
	if (!cloud || !out || (n_parts && !parts))
		return cl_errorf(-CL_EINVAL, "view: no cloud or output");
	memset(out, 0, sizeof *out);
	cl_view_params p;
	cl_view_params_default(&p);
	if (pp)
		p = *pp;
	if (!(p.mm_per_px > 0) || !(p.margin_mm >= 0) || !(p.fill_mm >= 0) || p.max_side < 64 ||
	    !(p.min_blob_height_mm >= 0))
		return cl_errorf(-CL_EINVAL,
				 "view: mm_per_px must be > 0, margin_mm, fill_mm and min_blob_height_mm >= 0, max_side >= 64");
	try {
		/* the region */
		double x0 = p.x_min, y0 = p.y_min, x1 = p.x_max, y1 = p.y_max;
		bool auto_region = !(x0 || y0 || x1 || y1);
		/* the pallet's level: the most common height within +-5 mm of z = 0 (most points of a scan are pallet),
		 * when it holds a tenth of the points; a pallet measured a little off z = 0 is still the pallet */
		double pallet_z = 0;
		{
			std::vector<size_t> bins(41, 0);
			size_t total = 0;
			for (size_t i = 0; i < cloud->n; i++) {
				float z = cloud->xyz[3 * i + 2];
				if (!std::isfinite(z))
					continue;
				total++;
				int b = (int)std::lround(z / 0.25) + 20;
				if (b >= 0 && b < 41)
					bins[(size_t)b]++;
			}
			size_t best = 20;
			for (size_t b = 0; b < bins.size(); b++)
				if (bins[b] > bins[best])
					best = b;
			if (total && bins[best] * 10 >= total) {
				/* refine: the mean of the points in the best bin and its neighbours */
				double sum = 0;
				size_t n = 0;
				for (size_t i = 0; i < cloud->n; i++) {
					float z = cloud->xyz[3 * i + 2];
					if (std::isfinite(z) && std::fabs(z - ((double)best - 20) * 0.25) <= 0.375) {
						sum += z;
						n++;
					}
				}
				pallet_z = n ? sum / (double)n : 0;
			}
		}
		double pallet_top = pallet_z + p.pallet_eps_mm;
		std::vector<float> zs;
		zs.reserve(cloud->n);
		double lo[2] = { INFINITY, INFINITY }, hi[2] = { -INFINITY, -INFINITY };
		for (size_t i = 0; i < cloud->n; i++) {
			const float *q = cloud->xyz + 3 * i;
			if (!std::isfinite(q[0]) || !std::isfinite(q[1]) || !std::isfinite(q[2]))
				continue;
			for (int k = 0; k < 2; k++) {
				lo[k] = std::min(lo[k], (double)q[k]);
				hi[k] = std::max(hi[k], (double)q[k]);
			}
			if (q[2] > pallet_top)
				zs.push_back(q[2]);
		}
		for (size_t i = 0; i < n_parts; i++) {
			const cl_tf &T = parts[i].T_P_M;
			double o[3] = { 0, 0, 0 }, w[3];
			cl_tf_apply(&T, o, w);
			double r = 5;
			if (parts[i].mesh && parts[i].mesh->n_vertices) {
				double mn[3], mx[3];
				cl_mesh_bbox(parts[i].mesh, mn, mx);
				for (int k = 0; k < 3; k++)
					r = std::max(r, std::max(std::fabs(mn[k]), std::fabs(mx[k])));
				r *= std::sqrt(3.0);
			}
			for (int k = 0; k < 2; k++) {
				lo[k] = std::min(lo[k], w[k] - r);
				hi[k] = std::max(hi[k], w[k] + r);
			}
		}
		if (auto_region) {
			if (!(lo[0] <= hi[0]))
				return cl_errorf(-CL_EEMPTY, "view: no finite point and no part: nothing to draw");
			x0 = lo[0] - p.margin_mm;
			y0 = lo[1] - p.margin_mm;
			x1 = hi[0] + p.margin_mm;
			y1 = hi[1] + p.margin_mm;
		}
		if (!(x1 > x0) || !(y1 > y0))
			return cl_errorf(-CL_EINVAL, "view: empty region x [%g, %g] y [%g, %g]", x0, x1, y0, y1);
		double s = p.mm_per_px;
		while ((x1 - x0) / s > p.max_side || (y1 - y0) / s > p.max_side)
			s *= 1.25;
		int W = std::max(1, (int)std::ceil((x1 - x0) / s)), H = std::max(1, (int)std::ceil((y1 - y0) / s));
		mapping m{ x0, y1, s };

		double zmin = p.z_min, zmax = p.z_max;
		if (!(zmax > zmin)) {
			zmin = pallet_top;
			zmax = zmin + 1;
			if (!zs.empty()) {
				size_t k = std::min(zs.size() - 1, (size_t)((double)zs.size() * 0.995));
				std::nth_element(zs.begin(), zs.begin() + (long)k, zs.end());
				zmax = std::max(zmin + 1, (double)zs[k]);
			}
		}

		/* height map: highest point per pixel */
		cv::Mat height(H, W, CV_32F, cv::Scalar(-INFINITY));
		size_t drawn = 0;
		for (size_t i = 0; i < cloud->n; i++) {
			const float *q = cloud->xyz + 3 * i;
			if (!std::isfinite(q[0]) || !std::isfinite(q[1]) || !std::isfinite(q[2]))
				continue;
			int u = (int)std::floor((q[0] - x0) / s), v = (int)std::floor((y1 - q[1]) / s);
			if (u < 0 || v < 0 || u >= W || v >= H)
				continue;
			float &h = height.at<float>(v, u);
			h = std::max(h, q[2]);
			drawn++;
		}
		/* fill gaps between profiles from the neighbours (max), a pixel ring at a time */
		int rings = (int)std::ceil(p.fill_mm / (2 * s));
		for (int it = 0; it < rings; it++) {
			cv::Mat grown;
			cv::dilate(height, grown, cv::Mat::ones(3, 3, CV_8U));
			cv::Mat empty = height == -INFINITY;
			grown.copyTo(height, empty);
		}
		cv::Mat have = height > -INFINITY;
		cv::Mat above = height > pallet_top;

		/* colours */
		cv::Mat norm;
		height.convertTo(norm, CV_32F, 1.0 / (zmax - zmin), -zmin / (zmax - zmin));
		cv::Mat level;
		cv::Mat clipped = cv::min(cv::max(norm, 0.0), 1.0);
		clipped.convertTo(level, CV_8U, 255.0);
		cv::Mat map;
		cv::applyColorMap(level, map, cv::COLORMAP_TURBO);
		cv::Mat img(H, W, CV_8UC3, cv::Scalar(0, 0, 0));
		img.setTo(cv::Scalar(60, 60, 60), have);
		map.copyTo(img, above);

		/* parts */
		cv::Mat covered(H, W, CV_8U, cv::Scalar(0));
		struct text {
			std::string s;
			cv::Point at;
			cv::Scalar c;
		};
		std::vector<text> texts;
		for (size_t i = 0; i < n_parts; i++) {
			const cl_view_part &pt = parts[i];
			cv::Scalar colour = pt.ambiguous ? cv::Scalar(0, 140, 255)
				: pt.confidence < 0.5  ? cv::Scalar(0, 230, 255)
						       : cv::Scalar(80, 255, 80);
			double o[3] = { 0, 0, 0 }, w[3];
			cl_tf_apply(&pt.T_P_M, o, w);
			cv::Point2f c = m.px(w[0], w[1]);
			cv::Point centre((int)std::lround(c.x), (int)std::lround(c.y));
			if (pt.mesh && pt.mesh->n_triangles) {
				cv::Mat mask(H, W, CV_8U, cv::Scalar(0));
				silhouette(pt.mesh, pt.T_P_M, m, mask);
				covered |= mask;
				std::vector<std::vector<cv::Point>> contours;
				cv::findContours(mask, contours, cv::RETR_EXTERNAL, cv::CHAIN_APPROX_SIMPLE);
				cv::drawContours(img, contours, -1, colour, 2, cv::LINE_8);
				cv::Rect bb = cv::boundingRect(mask);
				if (bb.area() > 0) /* the label goes under the outline, not over the part */
					centre = cv::Point(bb.x + bb.width / 2, bb.y + bb.height + 16);
			} else {
				cv::drawMarker(img, centre, colour, cv::MARKER_CROSS, 16, 2);
				centre.y += 22;
			}
			/* the model's x (red) and y (green) axes, 10 mm */
			for (int k = 0; k < 2; k++) {
				double a[3] = { k == 0 ? 10.0 : 0.0, k == 1 ? 10.0 : 0.0, 0 }, b[3];
				cl_tf_apply(&pt.T_P_M, a, b);
				cv::line(img, c, m.px(b[0], b[1]), k == 0 ? cv::Scalar(60, 60, 255) : cv::Scalar(60, 255, 60), 1,
					 cv::LINE_AA);
			}
			char buf[128];
			snprintf(buf, sizeof buf, "%s %.2f%s", pt.name[0] ? pt.name : "?", pt.confidence,
				 pt.ambiguous ? " ambiguous" : "");
			texts.push_back({ buf, centre, colour });
		}

		/* blobs above the pallet that no outline explains */
		cv::Mat explained;
		int grow = std::max(1, (int)std::ceil(3.0 / s));
		cv::dilate(covered, explained, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(2 * grow + 1, 2 * grow + 1)));
		/* a blob must rise min_blob_height_mm above the pallet: a patch of pallet measured a little high is not
		 * a part (it shows in the colours, not as a box) */
		cv::Mat tall = height > pallet_top + p.min_blob_height_mm;
		cv::Mat loose = tall & ~explained;
		cv::morphologyEx(loose, loose, cv::MORPH_OPEN, cv::Mat::ones(3, 3, CV_8U)); /* speckle is not a part */
		cv::Mat labels, stats, cents;
		int nl = cv::connectedComponentsWithStats(loose, labels, stats, cents, 8, CV_32S);
		int unknown = 0;
		for (int l = 1; l < nl; l++) {
			double area_mm2 = stats.at<int>(l, cv::CC_STAT_AREA) * s * s;
			if (area_mm2 < p.min_blob_mm2)
				continue;
			cv::Rect r(stats.at<int>(l, cv::CC_STAT_LEFT), stats.at<int>(l, cv::CC_STAT_TOP),
				   stats.at<int>(l, cv::CC_STAT_WIDTH), stats.at<int>(l, cv::CC_STAT_HEIGHT));
			cv::rectangle(img, r - cv::Point(2, 2) + cv::Size(4, 4), cv::Scalar(40, 40, 255), 2);
			texts.push_back({ "?", cv::Point(r.x + r.width / 2, r.y - 4), cv::Scalar(40, 40, 255) });
			unknown++;
		}
		for (const text &t : texts)
			label(img, t.s, t.at, t.c);

		/* legend strip: colour scale and counts */
		int strip = 28;
		cv::Mat full(H + strip, std::max(W, 420), CV_8UC3, cv::Scalar(30, 30, 30));
		img.copyTo(full(cv::Rect(0, 0, W, H)));
		int bar_w = std::min(160, full.cols / 3);
		for (int u = 0; u < bar_w; u++) {
			cv::Mat one(1, 1, CV_8U, cv::Scalar(u * 255 / std::max(1, bar_w - 1))), c3;
			cv::applyColorMap(one, c3, cv::COLORMAP_TURBO);
			cv::line(full, cv::Point(4 + u, H + 6), cv::Point(4 + u, H + 20), cv::Scalar(c3.at<cv::Vec3b>(0, 0)));
		}
		char buf[200];
		snprintf(buf, sizeof buf, "z %.1f..%.1f mm  pallet at %.2f mm  %.2f mm/px  %zu parts  %d unknown", zmin, zmax,
			 pallet_z, s, n_parts, unknown);
		cv::putText(full, buf, cv::Point(bar_w + 12, H + 19), cv::FONT_HERSHEY_SIMPLEX, 0.42, cv::Scalar(230, 230, 230),
			    1, cv::LINE_AA);
		int rc = to_image(full, out);
		if (rc < 0)
			return rc;
		if (info) {
			info->mm_per_px = s;
			info->x_min = x0;
			info->y_max = y1;
			info->z_min = zmin;
			info->z_max = zmax;
			info->pallet_z = pallet_z;
			info->map_height = (uint32_t)H;
			info->unknown_marked = unknown;
			info->points_drawn = drawn;
		}
		return 0;
	} catch (const cv::Exception &e) {
		cl_view_image_finish(out);
		return cl_errorf(-CL_EINVAL, "view: %s", e.what());
	} catch (const std::bad_alloc &) {
		cl_view_image_finish(out);
		return cl_errorf(-ENOMEM, "view: out of memory");
	}
}

int cl_view_parts_parse(const char *text, size_t len, const char *name, cl_view_part **parts, int *unknown_clusters)
{
	if (!name)
		name = "detections";
	if (!text || !parts)
		return cl_errorf(-CL_EINVAL, "%s: no text", name);
	*parts = nullptr;
	json_error_t jerr;
	json_t *root = json_loadb(text, len, 0, &jerr);
	if (!root)
		return cl_errorf(-CL_EFORMAT, "%s:%d: not JSON: %s", name, jerr.line, jerr.text);
	json_t *list = json_object_get(root, "detections");
	if (!json_is_array(list)) {
		json_decref(root);
		return cl_errorf(-CL_EFORMAT, "%s: no \"detections\" array", name);
	}
	size_t n = json_array_size(list);
	auto *out = static_cast<cl_view_part *>(calloc(n ? n : 1, sizeof(cl_view_part)));
	if (!out) {
		json_decref(root);
		return cl_errorf(-ENOMEM, "out of memory");
	}
	int rc = 0;
	for (size_t i = 0; i < n && rc == 0; i++) {
		json_t *d = json_array_get(list, i);
		const char *model = json_string_value(json_object_get(d, "model"));
		json_t *T = json_object_get(d, "T_P_M");
		json_t *conf = json_object_get(d, "confidence");
		json_t *amb = json_object_get(d, "ambiguous");
		const char *file = json_string_value(json_object_get(d, "file"));
		if (!model) {
			rc = cl_errorf(-CL_EFORMAT, "%s: detections[%zu].model: expected a string", name, i);
			break;
		}
		if (!json_is_array(T) || json_array_size(T) != 16) {
			rc = cl_errorf(-CL_EFORMAT, "%s: detections[%zu].T_P_M: expected 16 numbers", name, i);
			break;
		}
		double m16[16];
		for (int k = 0; k < 16; k++) {
			json_t *x = json_array_get(T, (size_t)k);
			if (!json_is_number(x)) {
				rc = cl_errorf(-CL_EFORMAT, "%s: detections[%zu].T_P_M[%d]: not a number", name, i, k);
				break;
			}
			m16[k] = json_number_value(x);
		}
		if (rc < 0)
			break;
		char what[64];
		snprintf(what, sizeof what, "detections[%zu].T_P_M", i);
		if ((rc = cl_tf_from_m16(m16, what, &out[i].T_P_M)) < 0) {
			rc = cl_errorf(rc, "%s: %s", name, cl_err_msg());
			break;
		}
		if (conf && !json_is_number(conf)) {
			rc = cl_errorf(-CL_EFORMAT, "%s: detections[%zu].confidence: not a number", name, i);
			break;
		}
		if (amb && !json_is_boolean(amb)) {
			rc = cl_errorf(-CL_EFORMAT, "%s: detections[%zu].ambiguous: expected true or false", name, i);
			break;
		}
		snprintf(out[i].name, sizeof out[i].name, "%s", model);
		snprintf(out[i].file, sizeof out[i].file, "%s", file ? file : "");
		out[i].confidence = conf ? json_number_value(conf) : 0;
		out[i].ambiguous = json_is_true(amb);
	}
	if (rc == 0 && unknown_clusters) {
		json_t *u = json_object_get(root, "unknown_clusters");
		*unknown_clusters = json_is_integer(u) ? (int)json_integer_value(u) : 0;
	}
	json_decref(root);
	if (rc < 0) {
		free(out);
		return rc;
	}
	*parts = out;
	return (int)n;
}

int cl_view_frame(const uint8_t *pixels, uint32_t width, uint32_t height, size_t stride, const cl_profile *prof,
		  cl_view_image *out)
{
	if (!pixels || !out || !width || !height || stride < width)
		return cl_errorf(-CL_EINVAL, "frame picture: no pixels, zero size or stride < width");
	memset(out, 0, sizeof *out);
	try {
		cv::Mat grey((int)height, (int)width, CV_8U, const_cast<uint8_t *>(pixels), stride), img;
		cv::cvtColor(grey, img, cv::COLOR_GRAY2BGR);
		if (prof) {
			bool rows = prof->along_rows;
			uint32_t n = std::min(prof->n, rows ? height : width);
			const cv::Scalar none(CL_VIEW_NOLINE_B, CL_VIEW_NOLINE_G, CL_VIEW_NOLINE_R);
			int tick = CL_VIEW_TICK_PX;
			for (uint32_t i = 0; i < n; i++) {
				const cl_line_point &q = prof->pts[i];
				bool found = (q.flags & CL_LINE_FOUND) && std::isfinite(q.pos);
				if (!found) {
					/* ticks on both edges, so a gap shows whichever end one looks at */
					if (!rows) {
						cv::line(img, cv::Point((int)i, 0), cv::Point((int)i, tick - 1), none);
						cv::line(img, cv::Point((int)i, (int)height - tick), cv::Point((int)i, (int)height - 1), none);
					} else {
						cv::line(img, cv::Point(0, (int)i), cv::Point(tick - 1, (int)i), none);
						cv::line(img, cv::Point((int)width - tick, (int)i), cv::Point((int)width - 1, (int)i), none);
					}
					continue;
				}
				cv::Vec3b c(CL_VIEW_LINE_B, CL_VIEW_LINE_G, CL_VIEW_LINE_R);
				if (q.flags & CL_LINE_SATURATED)
					c = cv::Vec3b(0, 255, 255);
				else if (q.flags & CL_LINE_MULTI)
					c = cv::Vec3b(255, 255, 0);
				int at = (int)std::lround(q.pos);
				int u = rows ? at : (int)i, v = rows ? (int)i : at;
				if (u >= 0 && v >= 0 && u < (int)width && v < (int)height)
					img.at<cv::Vec3b>(v, u) = c;
			}
		}
		return to_image(img, out);
	} catch (const cv::Exception &e) {
		cl_view_image_finish(out);
		return cl_errorf(-CL_EINVAL, "frame picture: %s", e.what());
	} catch (const std::bad_alloc &) {
		cl_view_image_finish(out);
		return cl_errorf(-ENOMEM, "frame picture: out of memory");
	}
}

} // extern "C"
