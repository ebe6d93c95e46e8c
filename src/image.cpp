/* 8-bit mono image files through OpenCV (clampless/image.h). The header checks come before OpenCV sees the
 * bytes so that a 16-bit, colour or truncated file gets a message that says so, not a generic decode failure. */
#include "clampless/image.h"

#include "clampless/error.h"

#include <opencv2/core.hpp>
#include <opencv2/core/utils/logger.hpp>
#include <opencv2/imgcodecs.hpp>

#include <cctype>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <strings.h>
#include <vector>

extern "C" int cl_image_init(cl_image *img, uint32_t width, uint32_t height)
{
	if (!img)
		return cl_errorf(-CL_EINVAL, "image: NULL");
	memset(img, 0, sizeof *img);
	if (width == 0 || height == 0)
		return cl_errorf(-CL_EINVAL, "image: empty size %ux%u", width, height);
	size_t stride = ((size_t)width + 63) & ~(size_t)63;
	img->data = static_cast<uint8_t *>(calloc(height, stride));
	if (!img->data)
		return cl_errorf(-ENOMEM, "image: %ux%u: out of memory", width, height);
	img->width = width;
	img->height = height;
	img->stride = stride;
	return 0;
}

extern "C" void cl_image_finish(cl_image *img)
{
	if (!img)
		return;
	free(img->data);
	memset(img, 0, sizeof *img);
}

static int read_file(const char *path, std::vector<uint8_t> &buf)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	uint8_t chunk[65536];
	size_t got;
	while ((got = fread(chunk, 1, sizeof chunk, f)) > 0)
		buf.insert(buf.end(), chunk, chunk + got);
	int err = ferror(f) ? errno : 0;
	fclose(f);
	if (err)
		return cl_errorf(-err, "%s: %s", path, strerror(err));
	return 0;
}

static uint32_t be32(const uint8_t *p)
{
	return (uint32_t)p[0] << 24 | (uint32_t)p[1] << 16 | (uint32_t)p[2] << 8 | p[3];
}

/* CRC-32 (ISO 3309, as PNG uses it), bitwise: a file is read once */
static uint32_t crc32_of(const uint8_t *p, size_t n)
{
	uint32_t c = 0xffffffffu;
	for (size_t i = 0; i < n; i++) {
		c ^= p[i];
		for (int k = 0; k < 8; k++)
			c = (c >> 1) ^ (0xedb88320u & (0u - (c & 1)));
	}
	return ~c;
}

static int check_png(const char *path, const std::vector<uint8_t> &b)
{
	/* PNG spec (ISO/IEC 15948) 5.2-5.3, 11.2.2: signature, then IHDR: width, height, bit depth, colour type */
	if (b.size() < 33 || memcmp(&b[12], "IHDR", 4) != 0)
		return cl_errorf(-CL_EFORMAT, "%s: truncated PNG (no complete IHDR)", path);
	unsigned depth = b[24], colour = b[25];
	if (colour != 0) {
		const char *what = colour == 2 ? "RGB" : colour == 3 ? "palette" : colour == 4 ? "grey+alpha"
							: colour == 6 ? "RGBA" : "unknown colour type";
		return cl_errorf(-CL_EUNSUPPORTED, "%s: colour image (PNG %s); an 8-bit mono image is expected", path,
				 what);
	}
	if (depth == 16)
		return cl_errorf(-CL_EUNSUPPORTED, "%s: 16-bit image; an 8-bit mono image is expected", path);
	/* walk the chunks (length, type, data, CRC-32 of type and data; 5.3): a cut file or a flipped byte is
	 * caught here, with its place, rather than by libpng, which would print to stderr */
	size_t at = 8;
	for (;;) {
		if (at + 12 > b.size())
			return cl_errorf(-CL_EFORMAT, "%s: truncated PNG (chunk at byte %zu cut short)", path, at);
		uint32_t len = be32(&b[at]);
		if (len > b.size() - at - 12)
			return cl_errorf(-CL_EFORMAT, "%s: truncated PNG (chunk %.4s at byte %zu needs %u bytes)", path,
					 (const char *)&b[at + 4], at, len);
		if (crc32_of(&b[at + 4], 4 + (size_t)len) != be32(&b[at + 8 + len]))
			return cl_errorf(-CL_EFORMAT, "%s: corrupt PNG (CRC error in chunk %.4s at byte %zu)", path,
					 (const char *)&b[at + 4], at);
		bool end = memcmp(&b[at + 4], "IEND", 4) == 0;
		at += 12 + (size_t)len;
		if (end)
			break;
	}
	return 0;
}

/* Next header token of a PNM file, skipping whitespace and # comments; -1 at the end. */
static long pnm_number(const std::vector<uint8_t> &b, size_t &at)
{
	for (;;) {
		while (at < b.size() && isspace(b[at]))
			at++;
		if (at < b.size() && b[at] == '#') {
			while (at < b.size() && b[at] != '\n')
				at++;
			continue;
		}
		break;
	}
	if (at >= b.size() || !isdigit(b[at]))
		return -1;
	long v = 0;
	while (at < b.size() && isdigit(b[at]) && v < 100000000)
		v = v * 10 + (b[at++] - '0');
	return v;
}

static int check_pnm(const char *path, const std::vector<uint8_t> &b)
{
	char kind = (char)b[1];
	if (kind == '3' || kind == '6')
		return cl_errorf(-CL_EUNSUPPORTED, "%s: colour image (PPM P%c); an 8-bit mono image is expected", path,
				 kind);
	if (kind == '1' || kind == '4')
		return cl_errorf(-CL_EFORMAT, "%s: a PBM bitmap (P%c), not a PGM or PNG image", path, kind);
	size_t at = 2;
	long w = pnm_number(b, at), h = pnm_number(b, at), maxval = pnm_number(b, at);
	if (w <= 0 || h <= 0 || maxval <= 0)
		return cl_errorf(-CL_EFORMAT, "%s: truncated or malformed PGM header", path);
	if (maxval > 255)
		return cl_errorf(-CL_EUNSUPPORTED, "%s: 16-bit image (PGM maxval %ld); an 8-bit mono image is expected",
				 path, maxval);
	if (kind == '5') {
		size_t need = (size_t)w * (size_t)h, have = b.size() > at + 1 ? b.size() - at - 1 : 0;
		if (have < need)
			return cl_errorf(-CL_EFORMAT, "%s: truncated PGM: %zu of %zu pixel bytes (%ldx%ld)", path, have,
					 need, w, h);
	}
	return 0;
}

extern "C" int cl_image_load(const char *path, cl_image *img)
{
	if (!path || !img)
		return cl_errorf(-CL_EINVAL, "image: NULL %s", !path ? "path" : "image");
	memset(img, 0, sizeof *img);
	std::vector<uint8_t> b;
	int rc = read_file(path, b);
	if (rc < 0)
		return rc;
	static const uint8_t png_sig[8] = { 0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n' };
	if (b.size() >= 8 && memcmp(b.data(), png_sig, 8) == 0)
		rc = check_png(path, b);
	else if (b.size() >= 2 && b[0] == 'P' && b[1] >= '1' && b[1] <= '6')
		rc = check_pnm(path, b);
	else
		rc = cl_errorf(-CL_EFORMAT, "%s: not a PGM or PNG image%s", path, b.empty() ? " (empty file)" : "");
	if (rc < 0)
		return rc;
	cv::Mat m;
	try {
		cv::utils::logging::setLogLevel(cv::utils::logging::LOG_LEVEL_SILENT);
		m = cv::imdecode(cv::Mat(1, (int)b.size(), CV_8UC1, b.data()), cv::IMREAD_UNCHANGED);
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EFORMAT, "%s: cannot decode: %s", path, e.what());
	}
	if (m.empty())
		return cl_errorf(-CL_EFORMAT, "%s: corrupt or truncated image (OpenCV cannot decode it)", path);
	if (m.depth() != CV_8U)
		return cl_errorf(-CL_EUNSUPPORTED, "%s: %d-bit image; an 8-bit mono image is expected", path,
				 m.depth() == CV_16U || m.depth() == CV_16S ? 16 : 32);
	if (m.channels() != 1)
		return cl_errorf(-CL_EUNSUPPORTED, "%s: colour image (%d channels); an 8-bit mono image is expected",
				 path, m.channels());
	if ((rc = cl_image_init(img, (uint32_t)m.cols, (uint32_t)m.rows)) < 0)
		return rc;
	for (int v = 0; v < m.rows; v++)
		memcpy(img->data + (size_t)v * img->stride, m.ptr<uint8_t>(v), (size_t)m.cols);
	return 0;
}

extern "C" int cl_image_save(const char *path, const cl_image *img)
{
	if (!path || !img || !img->data || img->width == 0 || img->height == 0 || img->stride < img->width)
		return cl_errorf(-CL_EINVAL, "image: save: NULL or empty image");
	const char *dot = strrchr(path, '.');
	std::vector<int> params;
	if (dot && !strcasecmp(dot, ".pgm"))
		params = { cv::IMWRITE_PXM_BINARY, 1 };
	else if (!(dot && !strcasecmp(dot, ".png")))
		return cl_errorf(-CL_EINVAL, "%s: unknown image type; the name must end in .pgm or .png", path);
	try {
		cv::Mat m((int)img->height, (int)img->width, CV_8UC1, img->data, img->stride);
		if (!cv::imwrite(path, m, params))
			return cl_errorf(-CL_EIO, "%s: cannot write the image", path);
	} catch (const cv::Exception &e) {
		return cl_errorf(-CL_EIO, "%s: cannot write: %s", path, e.what());
	}
	return 0;
}
