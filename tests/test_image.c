/* Image files: round trips through PGM and PNG, and a clear error for every kind of wrong file. The PNGs of
 * other kinds (16-bit, colour) are written here byte by byte, with stored (uncompressed) deflate blocks, so
 * the test needs no encoder of its own kind to make them. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/image.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static char dir[64];

static int setup(void **state)
{
	(void)state;
	strcpy(dir, "/tmp/test_image.XXXXXX");
	return mkdtemp(dir) ? 0 : -1;
}

static int teardown(void **state)
{
	(void)state;
	char cmd[128];
	snprintf(cmd, sizeof cmd, "rm -rf '%s'", dir);
	return system(cmd) == 0 ? 0 : -1;
}

static const char *path_of(const char *name)
{
	static char p[4][160];
	static int k;
	k = (k + 1) % 4;
	snprintf(p[k], sizeof p[k], "%s/%s", dir, name);
	return p[k];
}

static void write_bytes(const char *path, const void *data, size_t n)
{
	FILE *f = fopen(path, "wb");
	assert_non_null(f);
	assert_int_equal(fwrite(data, 1, n, f), n);
	fclose(f);
}

static size_t read_bytes(const char *path, uint8_t *buf, size_t cap)
{
	FILE *f = fopen(path, "rb");
	assert_non_null(f);
	size_t n = fread(buf, 1, cap, f);
	fclose(f);
	return n;
}

/* --- a minimal PNG writer (ISO/IEC 15948): CRC-32 per chunk, zlib stream of stored blocks --- */

static uint32_t crc32_of(const uint8_t *p, size_t n, uint32_t c)
{
	c = ~c;
	for (size_t i = 0; i < n; i++) {
		c ^= p[i];
		for (int k = 0; k < 8; k++)
			c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1)));
	}
	return ~c;
}

static uint8_t *put32(uint8_t *o, uint32_t v)
{
	o[0] = (uint8_t)(v >> 24), o[1] = (uint8_t)(v >> 16), o[2] = (uint8_t)(v >> 8), o[3] = (uint8_t)v;
	return o + 4;
}

static uint8_t *chunk(uint8_t *o, const char *type, const uint8_t *data, uint32_t n)
{
	o = put32(o, n);
	memcpy(o, type, 4);
	if (n)
		memcpy(o + 4, data, n);
	uint32_t c = crc32_of(o, 4 + n, 0);
	return put32(o + 4 + n, c);
}

/* A w x h PNG of bit depth `depth` and colour type `colour` (0 grey, 2 RGB); every sample = value. */
static size_t make_png(uint8_t *out, uint32_t w, uint32_t h, int depth, int colour, int value)
{
	int ch = colour == 2 ? 3 : 1, bps = depth / 8;
	size_t rowlen = 1 + (size_t)w * ch * bps, raw_n = rowlen * h;
	uint8_t *raw = calloc(raw_n, 1), *z = malloc(raw_n + 64);
	for (uint32_t v = 0; v < h; v++)
		for (size_t i = 1; i < rowlen; i++)
			raw[v * rowlen + i] = (uint8_t)(bps == 2 && (i - 1) % 2 == 0 ? value >> 8 : value);
	/* zlib: CMF/FLG, one final stored block (raw_n < 65536 here), Adler-32 */
	size_t zn = 0;
	z[zn++] = 0x78, z[zn++] = 0x01;
	z[zn++] = 1;
	z[zn++] = (uint8_t)raw_n, z[zn++] = (uint8_t)(raw_n >> 8);
	z[zn++] = (uint8_t)~raw_n, z[zn++] = (uint8_t)(~raw_n >> 8);
	memcpy(z + zn, raw, raw_n);
	zn += raw_n;
	uint32_t a = 1, b = 0;
	for (size_t i = 0; i < raw_n; i++)
		a = (a + raw[i]) % 65521, b = (b + a) % 65521;
	put32(z + zn, b << 16 | a);
	zn += 4;
	uint8_t *o = out;
	memcpy(o, "\x89PNG\r\n\x1a\n", 8);
	o += 8;
	uint8_t ihdr[13];
	put32(ihdr, w);
	put32(ihdr + 4, h);
	ihdr[8] = (uint8_t)depth, ihdr[9] = (uint8_t)colour, ihdr[10] = ihdr[11] = ihdr[12] = 0;
	o = chunk(o, "IHDR", ihdr, 13);
	o = chunk(o, "IDAT", z, (uint32_t)zn);
	o = chunk(o, "IEND", NULL, 0);
	free(raw);
	free(z);
	return (size_t)(o - out);
}

static void init_and_finish(void **state)
{
	(void)state;
	cl_image im;
	assert_int_equal(cl_image_init(&im, 33, 7), 0);
	assert_int_equal(im.stride, 64);
	assert_non_null(im.data);
	for (size_t i = 0; i < im.stride * im.height; i++)
		assert_int_equal(im.data[i], 0);
	cl_image_finish(&im);
	assert_null(im.data);
	cl_image_finish(&im);
	cl_image_finish(NULL);
	assert_int_equal(cl_image_init(&im, 0, 7), -CL_EINVAL);
	assert_int_equal(cl_image_init(NULL, 1, 1), -CL_EINVAL);
}

static void round_trips(void **state)
{
	(void)state;
	const char *names[] = { "a.pgm", "b.png", "C.PNG" };
	for (int k = 0; k < 3; k++) {
		cl_image im, back;
		assert_int_equal(cl_image_init(&im, 37, 11), 0);
		for (uint32_t v = 0; v < 11; v++)
			for (uint32_t u = 0; u < 37; u++)
				im.data[v * im.stride + u] = (uint8_t)(u * 7 + v * 13);
		assert_int_equal(cl_image_save(path_of(names[k]), &im), 0);
		assert_int_equal(cl_image_load(path_of(names[k]), &back), 0);
		assert_int_equal(back.width, 37);
		assert_int_equal(back.height, 11);
		for (uint32_t v = 0; v < 11; v++)
			assert_memory_equal(back.data + v * back.stride, im.data + v * im.stride, 37);
		cl_image_finish(&im);
		cl_image_finish(&back);
	}
	/* an ASCII PGM with a comment */
	const char *p2 = "P2\n# made by hand\n3 2\n255\n0 10 20\n30 40 255\n";
	write_bytes(path_of("ascii.pgm"), p2, strlen(p2));
	cl_image im;
	assert_int_equal(cl_image_load(path_of("ascii.pgm"), &im), 0);
	assert_int_equal(im.width, 3);
	assert_int_equal(im.data[im.stride + 2], 255);
	assert_int_equal(im.data[1], 10);
	cl_image_finish(&im);
	/* a hand-made 8-bit grey PNG decodes too (the writer above is a fair PNG writer) */
	static uint8_t png[1 << 16];
	size_t n = make_png(png, 5, 4, 8, 0, 77);
	write_bytes(path_of("grey8.png"), png, n);
	assert_int_equal(cl_image_load(path_of("grey8.png"), &im), 0);
	assert_int_equal(im.width, 5);
	assert_int_equal(im.data[3 * im.stride + 4], 77);
	cl_image_finish(&im);
}

static void expect_error(const char *name, int code, const char *text)
{
	cl_image im;
	memset(&im, 0x5a, sizeof im);
	int rc = cl_image_load(path_of(name), &im);
	if (rc != code || !strstr(cl_err_msg(), text) || !strstr(cl_err_msg(), name) || strchr(cl_err_msg(), '\n'))
		fail_msg("%s: rc %d (want %d), message '%s' (want '%s')", name, rc, code, cl_err_msg(), text);
	assert_null(im.data); /* zeroed on error */
}

static void bad_files(void **state)
{
	(void)state;
	static uint8_t png[1 << 16];
	expect_error("missing.png", -ENOENT, "No such file");
	write_bytes(path_of("empty.pgm"), "", 0);
	expect_error("empty.pgm", -CL_EFORMAT, "empty file");
	write_bytes(path_of("text.png"), "hello, world\n", 13);
	expect_error("text.png", -CL_EFORMAT, "not a PGM or PNG");
	/* a JPEG's first bytes */
	write_bytes(path_of("photo.jpg"), "\xff\xd8\xff\xe0\x00\x10JFIF", 10);
	expect_error("photo.jpg", -CL_EFORMAT, "not a PGM or PNG");

	/* PGM: truncated pixels, truncated header, 16-bit, colour, bitmap */
	write_bytes(path_of("short.pgm"), "P5\n10 10\n255\n0123456789", 23);
	expect_error("short.pgm", -CL_EFORMAT, "truncated PGM: 10 of 100");
	write_bytes(path_of("hdr.pgm"), "P5\n10 ", 6);
	expect_error("hdr.pgm", -CL_EFORMAT, "malformed PGM header");
	write_bytes(path_of("deep.pgm"), "P5\n1 1\n65535\n\x01\x02", 15);
	expect_error("deep.pgm", -CL_EUNSUPPORTED, "16-bit");
	write_bytes(path_of("rgb.ppm"), "P6\n1 1\n255\nabc", 14);
	expect_error("rgb.ppm", -CL_EUNSUPPORTED, "colour image");
	write_bytes(path_of("bits.pbm"), "P4\n8 1\n\xff", 8);
	expect_error("bits.pbm", -CL_EFORMAT, "PBM");

	/* PNG: 16-bit grey, RGB, truncated in the middle, signature only, corrupt data */
	size_t n = make_png(png, 4, 4, 16, 0, 1000);
	write_bytes(path_of("deep.png"), png, n);
	expect_error("deep.png", -CL_EUNSUPPORTED, "16-bit");
	n = make_png(png, 4, 4, 8, 2, 100);
	write_bytes(path_of("rgb.png"), png, n);
	expect_error("rgb.png", -CL_EUNSUPPORTED, "colour image (PNG RGB)");
	n = make_png(png, 40, 40, 8, 0, 100);
	write_bytes(path_of("cut.png"), png, n / 2);
	expect_error("cut.png", -CL_EFORMAT, "truncated PNG");
	write_bytes(path_of("sig.png"), png, 8);
	expect_error("sig.png", -CL_EFORMAT, "truncated PNG");
	png[60] ^= 0xff; /* inside IDAT: the CRC no longer matches */
	png[61] ^= 0xff;
	write_bytes(path_of("corrupt.png"), png, n);
	expect_error("corrupt.png", -CL_EFORMAT, "corrupt");

	/* a real PNG written by us, then cut: still caught */
	cl_image im;
	assert_int_equal(cl_image_init(&im, 64, 64), 0);
	assert_int_equal(cl_image_save(path_of("ok.png"), &im), 0);
	size_t m = read_bytes(path_of("ok.png"), png, sizeof png);
	write_bytes(path_of("ok-cut.png"), png, m - 5);
	expect_error("ok-cut.png", -CL_EFORMAT, "truncated PNG");

	assert_int_equal(cl_image_save(path_of("x.bmp"), &im), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), ".pgm or .png"));
	assert_int_equal(cl_image_save("/nonexistent-dir/x.png", &im), -CL_EIO);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent-dir/x.png"));
	cl_image_finish(&im);
	assert_int_equal(cl_image_save(path_of("y.png"), &im), -CL_EINVAL); /* empty */
	assert_int_equal(cl_image_load(NULL, &im), -CL_EINVAL);
	assert_int_equal(cl_image_load("x.png", NULL), -CL_EINVAL);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(init_and_finish),
		cmocka_unit_test(round_trips),
		cmocka_unit_test(bad_files),
	};
	return cmocka_run_group_tests(tests, setup, teardown);
}
