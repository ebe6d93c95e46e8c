/* Meshes and clouds: readers on good files (from our writers and written by hand), on every kind of bad file,
 * and the helpers on shapes with known answers. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/mesh.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))

static char tmpdir[256];

static const char *tpath(const char *name)
{
	static char p[8][512];
	static int i;
	i = (i + 1) % 8;
	snprintf(p[i], sizeof p[i], "%s/%s", tmpdir, name);
	return p[i];
}

static void write_bytes(const char *path, const void *data, size_t n)
{
	FILE *f = fopen(path, "wb");
	assert_non_null(f);
	if (n)
		assert_int_equal(fwrite(data, 1, n, f), n);
	fclose(f);
}

static void write_text(const char *path, const char *text)
{
	write_bytes(path, text, strlen(text));
}

static unsigned char *read_bytes(const char *path, size_t *n)
{
	FILE *f = fopen(path, "rb");
	assert_non_null(f);
	fseek(f, 0, SEEK_END);
	long sz = ftell(f);
	fseek(f, 0, SEEK_SET);
	unsigned char *b = malloc((size_t)sz + 1);
	assert_int_equal(fread(b, 1, (size_t)sz, f), (size_t)sz);
	fclose(f);
	*n = (size_t)sz;
	return b;
}

/* The failing read names the file and says `what`. */
static void expect_mesh_error(const char *path, const char *what)
{
	cl_mesh m;
	int rc = cl_mesh_read(path, &m);
	if (rc >= 0 || !strstr(cl_err_msg(), path) || !strstr(cl_err_msg(), what))
		print_error("file %s: rc %d, message '%s', wanted '%s'\n", path, rc, cl_err_msg(), what);
	assert_true(rc < 0);
	assert_non_null(strstr(cl_err_msg(), path));
	assert_non_null(strstr(cl_err_msg(), what));
	assert_null(m.vertices);
	assert_int_equal(m.n_triangles, 0);
	cl_mesh_finish(&m);
}

static void expect_cloud_error(const char *path, const char *what)
{
	cl_cloud c;
	int rc = cl_cloud_read_ply(path, &c);
	if (rc >= 0 || !strstr(cl_err_msg(), path) || !strstr(cl_err_msg(), what))
		print_error("file %s: rc %d, message '%s', wanted '%s'\n", path, rc, cl_err_msg(), what);
	assert_true(rc < 0);
	assert_non_null(strstr(cl_err_msg(), path));
	assert_non_null(strstr(cl_err_msg(), what));
	assert_null(c.xyz);
	cl_cloud_finish(&c);
}

/* A box [0,a] x [0,b] x [0,c], 8 shared vertices, 12 triangles wound outwards. */
static void make_box(cl_mesh *m, float a, float b, float c)
{
	assert_int_equal(cl_mesh_init(m, 8, 12), 0);
	for (int i = 0; i < 8; i++) {
		m->vertices[3 * i] = (i & 1) ? a : 0;
		m->vertices[3 * i + 1] = (i & 2) ? b : 0;
		m->vertices[3 * i + 2] = (i & 4) ? c : 0;
	}
	static const uint32_t t[36] = { 0, 2, 1, 1, 2, 3, /* z = 0, normal -z */
					4, 5, 6, 5, 7, 6, /* z = c */
					0, 1, 4, 1, 5, 4, /* y = 0 */
					2, 6, 3, 3, 6, 7, /* y = b */
					0, 4, 2, 2, 4, 6, /* x = 0 */
					1, 3, 5, 3, 7, 5 /* x = a */ };
	memcpy(m->triangles, t, sizeof t);
}

static void box_helpers(void **state)
{
	(void)state;
	cl_mesh m;
	make_box(&m, 10, 20, 30);
	cl_mesh_stats st;
	assert_int_equal(cl_mesh_check(&m, &st), 0);
	assert_int_equal(st.n_edges, 18);
	assert_int_equal(st.n_boundary, 0);
	assert_int_equal(st.n_nonmanifold, 0);
	assert_int_equal(st.n_misoriented, 0);
	assert_near(cl_mesh_area(&m), 2 * (200 + 300 + 600), 1e-6);
	assert_near(cl_mesh_volume(&m), 6000, 1e-6);
	double c[3], lo[3], hi[3];
	cl_mesh_centroid(&m, c);
	assert_near(c[0], 5, 1e-9);
	assert_near(c[1], 10, 1e-9);
	assert_near(c[2], 15, 1e-9);
	assert_int_equal(cl_mesh_bbox(&m, lo, hi), 0);
	assert_near(hi[2], 30, 0);
	assert_near(lo[0], 0, 0);
	float n[36];
	cl_mesh_face_normals(&m, n);
	assert_near(n[2], -1, 1e-7); /* bottom */
	assert_near(n[3 * 2 + 2], 1, 1e-7); /* top */
	assert_near(n[3 * 10], 1, 1e-7); /* x = a */
	/* flip one triangle: two misoriented edges... three, one per edge of it */
	uint32_t s = m.triangles[1];
	m.triangles[1] = m.triangles[2];
	m.triangles[2] = s;
	assert_int_equal(cl_mesh_check(&m, &st), 0);
	assert_int_equal(st.n_misoriented, 3);
	/* transform moves the box */
	m.triangles[2] = m.triangles[1];
	m.triangles[1] = s;
	double t[3] = { 100, 0, 0 };
	cl_tf T = cl_tf_from_rpy(0, 0, M_PI / 2, t);
	cl_mesh_transform(&m, &T);
	assert_int_equal(cl_mesh_bbox(&m, lo, hi), 0);
	assert_near(lo[0], 80, 1e-5);
	assert_near(hi[0], 100, 1e-5);
	assert_near(hi[1], 10, 1e-5);
	assert_near(cl_mesh_volume(&m), 6000, 1e-2);
	cl_mesh_finish(&m);
	cl_mesh_finish(&m); /* twice is fine */
	cl_mesh_finish(NULL);
	assert_true(cl_mesh_bbox(&m, lo, hi) < 0);
}

static void weld(void **state)
{
	(void)state;
	/* two triangles of a quad as a soup: 6 vertices, 2 of them duplicated within 1e-6, one 1e-3 away */
	cl_mesh m;
	assert_int_equal(cl_mesh_init(&m, 6, 2), 0);
	float v[18] = { 0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 0, 1e-6f, 1, 1, 0, 0, 1, 0 };
	memcpy(m.vertices, v, sizeof v);
	for (uint32_t i = 0; i < 6; i++)
		m.triangles[i] = i;
	assert_int_equal(cl_mesh_weld(&m, 1e-5), 2);
	assert_int_equal(m.n_vertices, 4);
	assert_int_equal(m.n_triangles, 2);
	cl_mesh_stats st;
	assert_int_equal(cl_mesh_check(&m, &st), 0);
	assert_int_equal(st.n_edges, 5);
	assert_int_equal(st.n_boundary, 4);
	cl_mesh_finish(&m);
	/* a tolerance below the gap keeps them apart */
	assert_int_equal(cl_mesh_init(&m, 6, 2), 0);
	v[11] = 1e-3f;
	memcpy(m.vertices, v, sizeof v);
	for (uint32_t i = 0; i < 6; i++)
		m.triangles[i] = i;
	assert_int_equal(cl_mesh_weld(&m, 1e-4), 1);
	assert_int_equal(m.n_vertices, 5);
	/* a triangle collapsed by welding is dropped */
	cl_mesh_finish(&m);
	assert_int_equal(cl_mesh_init(&m, 3, 1), 0);
	float d[9] = { 0, 0, 0, 1e-7f, 0, 0, 1, 1, 1 };
	memcpy(m.vertices, d, sizeof d);
	for (uint32_t i = 0; i < 3; i++)
		m.triangles[i] = i;
	assert_int_equal(cl_mesh_weld(&m, 1e-5), 3);
	assert_int_equal(m.n_triangles, 0);
	assert_int_equal(m.n_vertices, 0);
	assert_true(cl_mesh_weld(&m, -1) < 0);
	cl_mesh_finish(&m);
}

static void same_box(const cl_mesh *r)
{
	assert_int_equal(r->n_vertices, 8);
	assert_int_equal(r->n_triangles, 12);
	assert_near(cl_mesh_volume(r), 6000, 1e-3);
	cl_mesh_stats st;
	assert_int_equal(cl_mesh_check(r, &st), 0);
	assert_int_equal(st.n_boundary + st.n_nonmanifold + st.n_misoriented, 0);
}

static void round_trips(void **state)
{
	(void)state;
	cl_mesh m, r;
	make_box(&m, 10, 20, 30);
	const char *p = tpath("box_bin.stl");
	assert_int_equal(cl_mesh_write_stl(p, &m, false, "solid-looking header must not fool the reader"), 0);
	size_t n;
	unsigned char *b = read_bytes(p, &n);
	assert_int_equal(n, 84 + 50 * 12);
	free(b);
	assert_int_equal(cl_mesh_read(p, &r), 0);
	same_box(&r);
	cl_mesh_finish(&r);
	p = tpath("box_ascii.stl");
	assert_int_equal(cl_mesh_write_stl(p, &m, true, "box"), 0);
	assert_int_equal(cl_mesh_read(p, &r), 0);
	same_box(&r);
	cl_mesh_finish(&r);
	p = tpath("box_ascii.ply");
	assert_int_equal(cl_mesh_write_ply(p, &m, true), 0);
	assert_int_equal(cl_mesh_read(p, &r), 0);
	same_box(&r);
	assert_memory_equal(r.triangles, m.triangles, 36 * sizeof(uint32_t)); /* PLY keeps the indices */
	cl_mesh_finish(&r);
	p = tpath("box_bin.ply");
	assert_int_equal(cl_mesh_write_ply(p, &m, false), 0);
	assert_int_equal(cl_mesh_read(p, &r), 0);
	same_box(&r);
	assert_memory_equal(r.vertices, m.vertices, 24 * sizeof(float));
	cl_mesh_finish(&r);
	/* a binary STL whose header starts with "solid" (as some CAD exporters write) is still binary */
	p = tpath("box_solid_header.stl");
	assert_int_equal(cl_mesh_write_stl(p, &m, false, NULL), 0);
	b = read_bytes(p, &n);
	memcpy(b, "solid box", 9);
	write_bytes(p, b, n);
	free(b);
	assert_int_equal(cl_mesh_read(p, &r), 0);
	same_box(&r);
	cl_mesh_finish(&r);
	cl_mesh_finish(&m);
}

static void hand_written(void **state)
{
	(void)state;
	cl_mesh r;
	/* ASCII STL: a tetrahedron, with CRLF and odd spacing */
	const char *p = tpath("tet.stl");
	write_text(p, "solid tet made by hand\r\n"
		      "facet normal 0 0 -1\r\n outer loop\r\n  vertex 0 0 0\r\n  vertex 0 1 0\r\n  vertex 1 0 0\r\n"
		      " endloop\r\nendfacet\r\n"
		      "facet normal 0 -1 0\n outer loop\n vertex 0 0 0\n vertex 1 0 0\n vertex 0 0 1\n endloop\nendfacet\n"
		      "facet normal -1 0 0\n outer loop\n vertex 0 0 0\n vertex 0 0 1\n vertex 0 1 0\n endloop\nendfacet\n"
		      "facet normal 1 1 1\n outer loop\n vertex 1 0 0\n vertex 0 1 0\n vertex 0 0 1\n endloop\nendfacet\n"
		      "endsolid tet\n");
	assert_int_equal(cl_mesh_read(p, &r), 0);
	assert_int_equal(r.n_vertices, 4);
	assert_int_equal(r.n_triangles, 4);
	assert_near(cl_mesh_volume(&r), 1.0 / 6, 1e-7);
	cl_mesh_finish(&r);
	/* ASCII PLY with a quad (fanned), extra vertex properties and an extra element after the faces */
	p = tpath("quadbox.ply");
	write_text(p, "ply\nformat ascii 1.0\ncomment unit cube as quads\nelement vertex 8\n"
		      "property float x\nproperty uchar red\nproperty float y\nproperty float z\nproperty double quality\n"
		      "element face 6\nproperty uchar flags\nproperty list uchar int vertex_indices\n"
		      "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n"
		      "0 255 0 0 0.5\n1 255 0 0 0.5\n0 255 1 0 0.5\n1 255 1 0 0.5\n"
		      "0 255 0 1 0.5\n1 255 0 1 0.5\n0 255 1 1 0.5\n1 255 1 1 0.5\n"
		      "0 4 0 2 3 1\n0 4 4 5 7 6\n0 4 0 1 5 4\n0 4 2 6 7 3\n0 4 0 4 6 2\n0 4 1 3 7 5\n"
		      "0 1\n");
	assert_int_equal(cl_mesh_read(p, &r), 0);
	assert_int_equal(r.n_vertices, 8);
	assert_int_equal(r.n_triangles, 12);
	assert_near(cl_mesh_volume(&r), 1, 1e-6);
	cl_mesh_finish(&r);
	/* binary big-endian PLY: double vertices, ushort count list with uint indices */
	p = tpath("be.ply");
	{
		const char *hdr = "ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\n"
				  "property double y\nproperty double z\nelement face 4\n"
				  "property list ushort uint vertex_indices\nend_header\n";
		unsigned char buf[1024];
		size_t n = strlen(hdr);
		memcpy(buf, hdr, n);
		double v[12] = { 0, 0, 0, 2, 0, 0, 0, 2, 0, 0, 0, 2 };
		for (int i = 0; i < 12; i++) {
			uint64_t u;
			memcpy(&u, &v[i], 8);
			for (int k = 0; k < 8; k++)
				buf[n++] = (unsigned char)(u >> (56 - 8 * k));
		}
		uint32_t f[4][3] = { { 0, 2, 1 }, { 0, 1, 3 }, { 0, 3, 2 }, { 1, 2, 3 } };
		for (int i = 0; i < 4; i++) {
			buf[n++] = 0;
			buf[n++] = 3;
			for (int k = 0; k < 3; k++) {
				buf[n++] = 0, buf[n++] = 0, buf[n++] = 0;
				buf[n++] = (unsigned char)f[i][k];
			}
		}
		write_bytes(p, buf, n);
	}
	assert_int_equal(cl_mesh_read(p, &r), 0);
	assert_int_equal(r.n_triangles, 4);
	assert_near(cl_mesh_volume(&r), 8.0 / 6, 1e-6);
	assert_near(r.vertices[3], 2, 0);
	cl_mesh_finish(&r);
}

static void bad_meshes(void **state)
{
	(void)state;
	cl_mesh m;
	make_box(&m, 10, 20, 30);
	const char *good = tpath("good.stl");
	assert_int_equal(cl_mesh_write_stl(good, &m, false, NULL), 0);
	size_t n;
	unsigned char *b = read_bytes(good, &n);

	const char *p = tpath("missing.stl");
	expect_mesh_error(p, "No such file");
	p = tpath("empty.stl");
	write_bytes(p, "", 0);
	expect_mesh_error(p, "empty");
	p = tpath("trunc.stl");
	write_bytes(p, b, n - 7);
	expect_mesh_error(p, "says 12 triangles");
	p = tpath("lying.stl");
	{
		unsigned char *c = malloc(n);
		memcpy(c, b, n);
		c[80] = 13; /* one more than there are */
		write_bytes(p, c, n);
		expect_mesh_error(p, "says 13 triangles");
		free(c);
	}
	p = tpath("zero.stl");
	{
		unsigned char z[84] = { 0 };
		write_bytes(p, z, 84);
		expect_mesh_error(p, "zero triangles");
	}
	p = tpath("nan.stl");
	{
		unsigned char *c = malloc(n);
		memcpy(c, b, n);
		float nan = NAN;
		memcpy(c + 84 + 50 * 5 + 12 + 4, &nan, 4); /* triangle 5, first vertex y */
		write_bytes(p, c, n);
		expect_mesh_error(p, "triangle 5: non-finite");
		free(c);
	}
	p = tpath("short.stl");
	write_text(p, "hello");
	expect_mesh_error(p, "not an STL");
	p = tpath("magic.stl");
	{
		unsigned char junk[300];
		for (int i = 0; i < 300; i++)
			junk[i] = (unsigned char)(i * 7 + 1);
		write_bytes(p, junk, 300);
		expect_mesh_error(p, "triangles");
	}
	p = tpath("ascii_trunc.stl");
	write_text(p, "solid x\nfacet normal 0 0 1\n outer loop\n vertex 0 0 0\n vertex 1 0 0\n");
	expect_mesh_error(p, "truncated in facet 0");
	p = tpath("ascii_nan.stl");
	write_text(p, "solid x\nfacet normal 0 0 1\n outer loop\n vertex 0 0 0\n vertex nan 0 0\n vertex 0 1 0\n"
		      " endloop\nendfacet\nendsolid x\n");
	expect_mesh_error(p, ":5: facet 0: non-finite");
	p = tpath("ascii_empty.stl");
	write_text(p, "solid x\nendsolid x\n");
	expect_mesh_error(p, "zero triangles");
	p = tpath("ascii_noend.stl");
	write_text(p, "solid x\nfacet normal 0 0 1\n outer loop\n vertex 0 0 0\n vertex 1 0 0\n vertex 0 1 0\n"
		      " endloop\nendfacet\n");
	expect_mesh_error(p, "before 'endsolid'");
	p = tpath("ascii_quad.stl");
	write_text(p, "solid x\nfacet normal 0 0 1\n outer loop\n vertex 0 0 0\n vertex 1 0 0\n vertex 0 1 0\n"
		      " vertex 1 1 0\n endloop\nendfacet\nendsolid x\n");
	expect_mesh_error(p, "expected 'endloop'");

	static const char *hdr = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
				 "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
	char txt[1024];
	p = tpath("ply_range.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "face 0: vertex index 3 out of range");
	p = tpath("ply_neg.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "out of range");
	p = tpath("ply_few.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 0 0\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "truncated, or the header lies");
	p = tpath("ply_few2.ply"); /* enough bytes to pass the size check, too few values */
	snprintf(txt, sizeof txt, "%s0 0 0\n1 0 0\n0 1 0\n                            \n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "face 0: line ends early");
	p = tpath("ply_more.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 2 1\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "beyond the element counts");
	p = tpath("ply_nan.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "vertex 1: non-finite coordinate y");
	p = tpath("ply_twovert.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 0 0\n0 1 0\n2 0 1\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "face 0 has 2 vertices");
	p = tpath("ply_row.ply");
	snprintf(txt, sizeof txt, "%s0 0 0 7\n1 0 0\n0 1 0\n3 0 1 2\n", hdr);
	write_text(p, txt);
	expect_mesh_error(p, "more values than the header declares");
	p = tpath("ply_noend.ply");
	write_text(p, "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n");
	expect_mesh_error(p, "end_header");
	p = tpath("ply_fmt.ply");
	write_text(p, "ply\nformat binary_middle_endian 1.0\nend_header\n");
	expect_mesh_error(p, "unknown PLY format");
	p = tpath("ply_huge.ply");
	write_text(p, "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n"
		      "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
		      "end_header\n\x01\x02");
	expect_mesh_error(p, "header lies");
	p = tpath("ply_zero.ply");
	write_text(p, "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
		      "element face 0\nproperty list uchar int vertex_indices\nend_header\n");
	expect_mesh_error(p, "zero faces");
	p = tpath("ply_cloud.ply");
	write_text(p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
		      "end_header\n0 0 0\n");
	expect_mesh_error(p, "no 'face' element");
	/* binary PLY mesh cut short */
	p = tpath("ply_bin_trunc.ply");
	assert_int_equal(cl_mesh_write_ply(p, &m, false), 0);
	{
		size_t k;
		unsigned char *c = read_bytes(p, &k);
		write_bytes(p, c, k - 5);
		free(c);
		expect_mesh_error(p, "truncated in face");
	}
	free(b);
	cl_mesh_finish(&m);
}

static void non_manifold_warns(void **state)
{
	(void)state;
	/* an open box (top removed) and a fin sharing an edge: read with a warning, counted */
	cl_mesh m;
	make_box(&m, 1, 1, 1);
	m.n_triangles = 10;
	memmove(&m.triangles[6], &m.triangles[12], 24 * sizeof(uint32_t)); /* drop z = 1 */
	const char *p = tpath("open.ply");
	assert_int_equal(cl_mesh_write_ply(p, &m, true), 0);
	cl_log_set_level(CL_LOG_ERR); /* the warning itself is expected */
	cl_mesh r;
	assert_int_equal(cl_mesh_read(p, &r), 0);
	cl_mesh_stats st;
	assert_int_equal(cl_mesh_check(&r, &st), 0);
	assert_int_equal(st.n_boundary, 4);
	assert_int_equal(st.n_nonmanifold, 0);
	cl_mesh_finish(&r);
	cl_mesh_finish(&m);
	/* three triangles on one edge */
	assert_int_equal(cl_mesh_init(&m, 5, 3), 0);
	float v[15] = { 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, -1, 0, 0, 0, 1 };
	uint32_t t[9] = { 0, 1, 2, 1, 0, 3, 0, 1, 4 };
	memcpy(m.vertices, v, sizeof v);
	memcpy(m.triangles, t, sizeof t);
	assert_int_equal(cl_mesh_check(&m, &st), 0);
	assert_int_equal(st.n_nonmanifold, 1);
	assert_int_equal(st.n_boundary, 6);
	p = tpath("fin.stl");
	assert_int_equal(cl_mesh_write_stl(p, &m, false, NULL), 0);
	assert_int_equal(cl_mesh_read(p, &r), 0);
	assert_int_equal(cl_mesh_check(&r, &st), 0);
	assert_int_equal(st.n_nonmanifold, 1);
	cl_log_set_level(CL_LOG_INFO);
	cl_mesh_finish(&r);
	cl_mesh_finish(&m);
}

static void clouds(void **state)
{
	(void)state;
	cl_cloud c;
	assert_int_equal(cl_cloud_init(&c, 0, true), 0);
	for (int i = 0; i < 1000; i++) {
		float p[3] = { i * 0.123456789f, -i * 1e-3f, 1e4f + i }, n[3] = { 0, 0.6f, 0.8f };
		assert_int_equal(cl_cloud_push(&c, p, n), 0);
	}
	assert_int_equal(c.n, 1000);
	const char *pa = tpath("c_ascii.ply"), *pb = tpath("c_bin.ply");
	assert_int_equal(cl_cloud_write_ply(pa, &c, CL_PLY_ASCII), 0);
	assert_int_equal(cl_cloud_write_ply(pb, &c, CL_PLY_BINARY_LE), 0);
	cl_cloud r;
	assert_int_equal(cl_cloud_read_ply(pa, &r), 0);
	assert_int_equal(r.n, 1000);
	assert_non_null(r.normals);
	assert_memory_equal(r.xyz, c.xyz, 3000 * sizeof(float)); /* %.9g round-trips a float exactly */
	cl_cloud_finish(&r);
	assert_int_equal(cl_cloud_read_ply(pb, &r), 0);
	assert_memory_equal(r.xyz, c.xyz, 3000 * sizeof(float));
	assert_near(r.normals[3 * 999 + 2], 0.8f, 1e-7);
	cl_cloud_finish(&r);
	/* without normals */
	cl_cloud q;
	assert_int_equal(cl_cloud_init(&q, 4, false), 0);
	assert_int_equal(cl_cloud_append(&q, &c), 0);
	assert_null(q.normals);
	assert_int_equal(q.n, 1000);
	double t[3] = { 1, 2, 3 };
	cl_tf T = cl_tf_from_rpy(0, 0, M_PI, t);
	cl_cloud_transform(&c, &T);
	assert_near(c.xyz[3 * 10], 1 - 10 * 0.123456789, 1e-3);
	assert_near(c.normals[3 * 10 + 1], -0.6, 1e-6);
	assert_int_equal(cl_cloud_write_ply(pb, &q, CL_PLY_BINARY_LE), 0);
	assert_int_equal(cl_cloud_read_ply(pb, &r), 0);
	assert_null(r.normals);
	assert_int_equal(r.n, 1000);
	cl_cloud_finish(&r);
	cl_cloud_finish(&q);
	cl_cloud_finish(&c);
	cl_cloud_finish(NULL);

	/* by hand: an element before the vertices, a list in the vertex, double coordinates, extra properties,
	 * unnormalised normals, and a face element after (a mesh PLY read as a cloud) */
	const char *p = tpath("hand.ply");
	write_text(p, "ply\nformat ascii 1.0\nobj_info scanner 7\nelement camera 1\nproperty float view_px\n"
		      "element vertex 3\nproperty double x\nproperty double y\nproperty double z\nproperty uchar intensity\n"
		      "property list uchar float extra\nproperty float nz\nproperty float nx\nproperty float ny\n"
		      "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
		      "1.5\n1.25 2.5 3.75 200 2 9 9 2 0 0\n4 5 6 0 0 0 0 3\n7 8 9 1 1 1 0 0 0\n3 0 1 2\n");
	assert_int_equal(cl_cloud_read_ply(p, &r), 0);
	assert_int_equal(r.n, 3);
	assert_near(r.xyz[0], 1.25, 0);
	assert_near(r.xyz[5], 6, 0);
	assert_near(r.normals[2], 1, 1e-7); /* (nx ny nz) = (0 0 2) made unit */
	assert_near(r.normals[4], 1, 1e-7); /* (0 3 0) */
	assert_near(r.normals[6], 0, 0);    /* zero stays zero */
	cl_cloud_finish(&r);
	/* binary big-endian cloud with double coordinates and an int property between them */
	p = tpath("be_cloud.ply");
	{
		const char *hdr = "ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\n"
				  "property int id\nproperty double y\nproperty double z\nend_header\n";
		unsigned char buf[512];
		size_t n = strlen(hdr);
		memcpy(buf, hdr, n);
		double v[2][3] = { { 1, 2, 3 }, { -4, 5.5, 1e3 } };
		for (int i = 0; i < 2; i++)
			for (int k = 0; k < 3; k++) {
				uint64_t u;
				memcpy(&u, &v[i][k], 8);
				for (int b = 0; b < 8; b++)
					buf[n++] = (unsigned char)(u >> (56 - 8 * b));
				if (k == 0)
					for (int b = 0; b < 4; b++)
						buf[n++] = (unsigned char)(b == 3 ? i : 0);
			}
		write_bytes(p, buf, n);
	}
	assert_int_equal(cl_cloud_read_ply(p, &r), 0);
	assert_int_equal(r.n, 2);
	assert_near(r.xyz[3], -4, 0);
	assert_near(r.xyz[4], 5.5, 0);
	assert_near(r.xyz[5], 1000, 0);
	assert_null(r.normals);
	cl_cloud_finish(&r);
}

static void bad_clouds(void **state)
{
	(void)state;
	static const char *hdr = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
				 "property float z\nend_header\n";
	char txt[1024];
	const char *p = tpath("bc_nan.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 inf 0\n", hdr);
	write_text(p, txt);
	expect_cloud_error(p, "vertex 1: non-finite coordinate y");
	p = tpath("bc_trunc.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n", hdr);
	write_text(p, txt);
	expect_cloud_error(p, "truncated, or the header lies");
	p = tpath("bc_trunc2.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 1 1", hdr);
	write_text(p, txt);
	{ /* no newline after the last row is still a complete file */
		cl_cloud c;
		assert_int_equal(cl_cloud_read_ply(p, &c), 0);
		assert_int_equal(c.n, 2);
		cl_cloud_finish(&c);
	}
	p = tpath("bc_trunc3.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 1\n\n\n\n", hdr);
	write_text(p, txt);
	expect_cloud_error(p, "vertex 1: line ends early");
	p = tpath("bc_more.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 1 1\n2 2 2\n", hdr);
	write_text(p, txt);
	expect_cloud_error(p, "beyond the element counts");
	p = tpath("bc_short_row.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 1\n", hdr);
	write_text(p, txt);
	expect_cloud_error(p, "header lies");
	p = tpath("bc_word.ply");
	snprintf(txt, sizeof txt, "%s0 0 0\n1 one 1\n", hdr);
	write_text(p, txt);
	expect_cloud_error(p, "not a number");
	p = tpath("bc_partial_n.ply");
	write_text(p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
		      "property float nx\nend_header\n0 0 0 1\n");
	expect_cloud_error(p, "only some of the three");
	p = tpath("bc_noz.ply");
	write_text(p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n");
	expect_cloud_error(p, "no property 'z'");
	p = tpath("bc_magic.ply");
	write_text(p, "plyx\nformat ascii 1.0\nend_header\n");
	expect_cloud_error(p, "no 'ply' magic");
	p = tpath("bc_empty.ply");
	write_bytes(p, "", 0);
	expect_cloud_error(p, "empty");
	p = tpath("bc_novertex.ply");
	write_text(p, "ply\nformat ascii 1.0\nelement point 1\nproperty float x\nend_header\n0\n");
	expect_cloud_error(p, "no 'vertex' element");
	p = tpath("bc_bin_trunc.ply");
	{
		cl_cloud c;
		assert_int_equal(cl_cloud_init(&c, 4, true), 0);
		float q[3] = { 1, 2, 3 };
		for (int i = 0; i < 10; i++)
			cl_cloud_push(&c, q, NULL);
		assert_int_equal(cl_cloud_write_ply(p, &c, CL_PLY_BINARY_LE), 0);
		cl_cloud_finish(&c);
		size_t n;
		unsigned char *b = read_bytes(p, &n);
		write_bytes(p, b, n - 1);
		expect_cloud_error(p, "holds only 239 bytes after the header (truncated");
		b[n - 1] = 0;
		unsigned char *b2 = malloc(n + 3);
		memcpy(b2, b, n);
		memset(b2 + n, 0, 3);
		write_bytes(p, b2, n + 3);
		expect_cloud_error(p, "3 bytes beyond");
		free(b);
		free(b2);
	}
	p = tpath("bc_lying.ply");
	write_text(p, "ply\nformat binary_little_endian 1.0\nelement vertex 1000000\nproperty float x\n"
		      "property float y\nproperty float z\nend_header\n0123456789ab");
	expect_cloud_error(p, "header lies");
}

static void shipped_models(void **state)
{
	(void)state;
	static const struct {
		const char *path;
		double volume, lo[3], hi[3];
	} models[] = {
		{ "config/models/plate.stl", (120.0 * 80 - 4 * M_PI * 25) * 8, { -60, -40, -4 }, { 60, 40, 4 } },
		{ "config/models/bracket.stl", (60.0 * 8 + 8 * 37) * 40, { 0, -20, 0 }, { 60, 20, 45 } },
		{ "config/models/pin.stl", 0, { -25, -8, -8 }, { 25, 8, 5 } },
	};
	for (size_t i = 0; i < sizeof models / sizeof models[0]; i++) {
		cl_mesh m;
		assert_int_equal(cl_mesh_read(models[i].path, &m), 0);
		cl_mesh_stats st;
		assert_int_equal(cl_mesh_check(&m, &st), 0);
		assert_int_equal(st.n_boundary + st.n_nonmanifold + st.n_misoriented + st.n_degenerate, 0);
		double vol = cl_mesh_volume(&m), want = models[i].volume;
		if (want == 0) { /* pin: cylinder r 8 minus the segment beyond z = 5 */
			double a = 2 * acos(5.0 / 8);
			want = (M_PI * 64 - 32 * (a - sin(a))) * 50;
		}
		assert_near(vol, want, 0.002 * want);
		double lo[3], hi[3];
		assert_int_equal(cl_mesh_bbox(&m, lo, hi), 0);
		for (int k = 0; k < 3; k++) {
			assert_near(lo[k], models[i].lo[k], 0.005); /* the pin's facets sag 2.4 um */
			assert_near(hi[k], models[i].hi[k], 0.005);
		}
		cl_mesh_finish(&m);
	}
}

/* Every prefix of a good file, and the good file with bytes flipped, reads cleanly or fails with a message
 * naming the file: never a crash (this runs under ASan/UBSan in `make check SAN=1`). */
static void every_truncation(void **state)
{
	(void)state;
	cl_mesh m;
	make_box(&m, 1, 2, 3);
	const char *src[4] = { tpath("t_bin.stl"), tpath("t_ascii.stl"), tpath("t_bin.ply"), tpath("t_ascii.ply") };
	assert_int_equal(cl_mesh_write_stl(src[0], &m, false, NULL), 0);
	assert_int_equal(cl_mesh_write_stl(src[1], &m, true, NULL), 0);
	assert_int_equal(cl_mesh_write_ply(src[2], &m, false), 0);
	assert_int_equal(cl_mesh_write_ply(src[3], &m, true), 0);
	cl_mesh_finish(&m);
	const char *cut = tpath("cut.bin");
	unsigned seed = 12345;
	cl_log_set_level(CL_LOG_ERR);
	for (int f = 0; f < 4; f++) {
		size_t n;
		unsigned char *b = read_bytes(src[f], &n);
		for (size_t len = 0; len < n; len++) {
			write_bytes(cut, b, len);
			cl_mesh r;
			int rc = cl_mesh_read(cut, &r);
			if (rc < 0)
				assert_non_null(strstr(cl_err_msg(), cut));
			else
				assert_true(r.n_triangles > 0 && r.n_triangles <= 12); /* an ASCII cut at a facet boundary */
			cl_mesh_finish(&r);
			cl_cloud c = { 0 };
			if (f >= 2 && cl_cloud_read_ply(cut, &c) < 0)
				assert_non_null(strstr(cl_err_msg(), cut));
			cl_cloud_finish(&c);
		}
		for (int k = 0; k < 300; k++) {
			unsigned char *c = malloc(n);
			memcpy(c, b, n);
			for (int j = 0; j < 3; j++) {
				seed = seed * 1103515245u + 12345u;
				c[(seed >> 8) % n] ^= (unsigned char)(1u << ((seed >> 4) & 7));
			}
			write_bytes(cut, c, n);
			cl_mesh r;
			if (cl_mesh_read(cut, &r) < 0 && !strstr(cl_err_msg(), cut))
				fail_msg("file %d flip %d: message without the file name: %s", f, k, cl_err_msg());
			cl_mesh_finish(&r);
			free(c);
		}
		free(b);
	}
	cl_log_set_level(CL_LOG_INFO);
}

static int setup(void **state)
{
	(void)state;
	snprintf(tmpdir, sizeof tmpdir, "/tmp/test_mesh_XXXXXX");
	return mkdtemp(tmpdir) ? 0 : -1;
}

static int teardown(void **state)
{
	(void)state;
	char cmd[512];
	snprintf(cmd, sizeof cmd, "rm -rf '%s'", tmpdir);
	return system(cmd) == 0 ? 0 : -1;
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(box_helpers),   cmocka_unit_test(weld),
		cmocka_unit_test(round_trips),   cmocka_unit_test(hand_written),
		cmocka_unit_test(bad_meshes),    cmocka_unit_test(non_manifold_warns),
		cmocka_unit_test(clouds),        cmocka_unit_test(bad_clouds),
		cmocka_unit_test(shipped_models), cmocka_unit_test(every_truncation),
	};
	return cmocka_run_group_tests(tests, setup, teardown);
}
