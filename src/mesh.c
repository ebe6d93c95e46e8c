/* Meshes and clouds: STL / PLY readers and writers, welding, edge checks, and small geometry helpers. */
#include "clampless/mesh.h"

#include "clampless/error.h"
#include "clampless/log.h"

#include <ctype.h>
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

/* Coordinates beyond a kilometre are garbage (a corrupt or wrongly scaled file), not a part. */
#define COORD_MAX_MM 1e6

/* ---------------------------------------------------------------------------------------------------------
 * whole-file buffer */

struct buf {
	const char *path;
	unsigned char *data; /* NUL-terminated one past size, so text parsing can use strtod */
	size_t size;
};

static int slurp(const char *path, struct buf *b)
{
	memset(b, 0, sizeof *b);
	b->path = path;
	if (!path)
		return cl_errorf(-CL_EINVAL, "mesh: no file name");
	FILE *f = fopen(path, "rb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	struct stat st;
	if (fstat(fileno(f), &st) < 0) {
		int e = errno;
		fclose(f);
		return cl_errorf(-e, "%s: %s", path, strerror(e));
	}
	if (!S_ISREG(st.st_mode)) {
		fclose(f);
		return cl_errorf(-CL_EFORMAT, "%s: not a regular file", path);
	}
	b->size = (size_t)st.st_size;
	b->data = malloc(b->size + 1);
	if (!b->data) {
		fclose(f);
		return cl_errorf(-ENOMEM, "%s: out of memory for %zu bytes", path, b->size);
	}
	if (b->size && fread(b->data, 1, b->size, f) != b->size) {
		int e = ferror(f) ? EIO : 0;
		fclose(f);
		free(b->data);
		b->data = NULL;
		return cl_errorf(e ? -e : -CL_EFORMAT, "%s: short read", path);
	}
	b->data[b->size] = 0;
	fclose(f);
	if (b->size == 0) {
		free(b->data);
		b->data = NULL;
		return cl_errorf(-CL_EFORMAT, "%s: empty file", path);
	}
	return 0;
}

static void buf_free(struct buf *b)
{
	free(b->data);
	b->data = NULL;
}

static int host_is_le(void)
{
	const uint16_t one = 1;
	unsigned char c;
	memcpy(&c, &one, 1);
	return c == 1;
}

/* Reverse a 2-, 4- or 8-byte value in place (other sizes are left alone). Spelt out per size: the loop form
 * makes GCC 12 at -O3 warn about writes past the 8-byte buffers it is given. */
static void swap_bytes(void *p, size_t n)
{
	unsigned char *c = p, t;
#define SWAP(i, j) (t = c[i], c[i] = c[j], c[j] = t)
	switch (n) {
	case 2: SWAP(0, 1); break;
	case 4: SWAP(0, 3); SWAP(1, 2); break;
	case 8: SWAP(0, 7); SWAP(1, 6); SWAP(2, 5); SWAP(3, 4); break;
	default: break;
	}
#undef SWAP
}

/* ---------------------------------------------------------------------------------------------------------
 * meshes: memory and helpers */

int cl_mesh_init(cl_mesh *m, uint32_t n_vertices, uint32_t n_triangles)
{
	memset(m, 0, sizeof *m);
	m->vertices = malloc(((size_t)n_vertices * 3 + 1) * sizeof(float));
	m->triangles = malloc(((size_t)n_triangles * 3 + 1) * sizeof(uint32_t));
	if (!m->vertices || !m->triangles) {
		free(m->vertices);
		free(m->triangles);
		memset(m, 0, sizeof *m);
		return cl_errorf(-ENOMEM, "mesh: out of memory for %u vertices, %u triangles", n_vertices,
				 n_triangles);
	}
	m->n_vertices = n_vertices;
	m->n_triangles = n_triangles;
	return 0;
}

void cl_mesh_finish(cl_mesh *m)
{
	if (!m)
		return;
	free(m->vertices);
	free(m->triangles);
	memset(m, 0, sizeof *m);
}

int cl_mesh_copy(cl_mesh *dst, const cl_mesh *src)
{
	int rc = cl_mesh_init(dst, src->n_vertices, src->n_triangles);
	if (rc < 0)
		return rc;
	memcpy(dst->vertices, src->vertices, (size_t)src->n_vertices * 3 * sizeof(float));
	memcpy(dst->triangles, src->triangles, (size_t)src->n_triangles * 3 * sizeof(uint32_t));
	return 0;
}

static void vget(const cl_mesh *m, uint32_t i, double p[3])
{
	for (int k = 0; k < 3; k++)
		p[k] = m->vertices[3 * (size_t)i + k];
}

static void tri_cross(const cl_mesh *m, uint32_t t, double c[3])
{
	double a[3], b[3], d[3];
	vget(m, m->triangles[3 * (size_t)t], a);
	vget(m, m->triangles[3 * (size_t)t + 1], b);
	vget(m, m->triangles[3 * (size_t)t + 2], d);
	double u[3] = { b[0] - a[0], b[1] - a[1], b[2] - a[2] };
	double v[3] = { d[0] - a[0], d[1] - a[1], d[2] - a[2] };
	c[0] = u[1] * v[2] - u[2] * v[1];
	c[1] = u[2] * v[0] - u[0] * v[2];
	c[2] = u[0] * v[1] - u[1] * v[0];
}

int cl_mesh_bbox(const cl_mesh *m, double min[3], double max[3])
{
	if (!m || m->n_vertices == 0)
		return cl_errorf(-CL_EINVAL, "mesh: bounding box of an empty mesh");
	for (int k = 0; k < 3; k++)
		min[k] = max[k] = m->vertices[k];
	for (uint32_t i = 1; i < m->n_vertices; i++)
		for (int k = 0; k < 3; k++) {
			double x = m->vertices[3 * (size_t)i + k];
			if (x < min[k])
				min[k] = x;
			if (x > max[k])
				max[k] = x;
		}
	return 0;
}

double cl_mesh_area(const cl_mesh *m)
{
	double a = 0;
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		double c[3];
		tri_cross(m, t, c);
		a += 0.5 * sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
	}
	return a;
}

double cl_mesh_volume(const cl_mesh *m)
{
	double v = 0;
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		double a[3], b[3], c[3];
		vget(m, m->triangles[3 * (size_t)t], a);
		vget(m, m->triangles[3 * (size_t)t + 1], b);
		vget(m, m->triangles[3 * (size_t)t + 2], c);
		v += a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) +
		     a[2] * (b[0] * c[1] - b[1] * c[0]);
	}
	return v / 6.0;
}

void cl_mesh_centroid(const cl_mesh *m, double cen[3])
{
	double vol = 0, cv[3] = { 0, 0, 0 }, area = 0, ca[3] = { 0, 0, 0 };
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		double a[3], b[3], c[3], cr[3];
		vget(m, m->triangles[3 * (size_t)t], a);
		vget(m, m->triangles[3 * (size_t)t + 1], b);
		vget(m, m->triangles[3 * (size_t)t + 2], c);
		double v = (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) +
			    a[2] * (b[0] * c[1] - b[1] * c[0])) / 6.0;
		tri_cross(m, t, cr);
		double ar = 0.5 * sqrt(cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]);
		vol += v;
		area += ar;
		for (int k = 0; k < 3; k++) {
			cv[k] += v * (a[k] + b[k] + c[k]) / 4.0; /* tetrahedron with the origin */
			ca[k] += ar * (a[k] + b[k] + c[k]) / 3.0;
		}
	}
	double bmin[3], bmax[3];
	bool has_box = cl_mesh_bbox(m, bmin, bmax) == 0;
	double diag = has_box ? hypot(hypot(bmax[0] - bmin[0], bmax[1] - bmin[1]), bmax[2] - bmin[2]) : 0;
	for (int k = 0; k < 3; k++) {
		if (fabs(vol) > 1e-9 * diag * diag * diag && diag > 0)
			cen[k] = cv[k] / vol;
		else
			cen[k] = area > 0 ? ca[k] / area : 0;
	}
}

void cl_mesh_face_normals(const cl_mesh *m, float *normals)
{
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		double c[3];
		tri_cross(m, t, c);
		double l = sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
		for (int k = 0; k < 3; k++)
			normals[3 * (size_t)t + k] = l > 0 ? (float)(c[k] / l) : 0.0f;
	}
}

void cl_mesh_transform(cl_mesh *m, const cl_tf *T)
{
	for (uint32_t i = 0; i < m->n_vertices; i++) {
		double p[3], q[3];
		vget(m, i, p);
		cl_tf_apply(T, p, q);
		for (int k = 0; k < 3; k++)
			m->vertices[3 * (size_t)i + k] = (float)q[k];
	}
}

/* ---- welding: a hash grid of cell size tol; a vertex merges with the first kept vertex within tol in its
 * own or one of the 26 neighbouring cells. */

struct cell {
	int64_t k[3];
	uint32_t head; /* first kept vertex in the cell, UINT32_MAX when the slot is free */
};

static uint64_t cell_hash(const int64_t k[3])
{
	uint64_t h = (uint64_t)k[0] * 0x9E3779B97F4A7C15ull;
	h ^= (uint64_t)k[1] * 0xC2B2AE3D27D4EB4Full + (h << 6) + (h >> 2);
	h ^= (uint64_t)k[2] * 0x165667B19E3779F9ull + (h << 6) + (h >> 2);
	return h ^ (h >> 31);
}

static struct cell *cell_find(struct cell *cells, size_t mask, const int64_t k[3], bool insert)
{
	for (size_t i = cell_hash(k) & mask;; i = (i + 1) & mask) {
		struct cell *c = &cells[i];
		if (c->head == UINT32_MAX)
			return insert ? c : NULL;
		if (c->k[0] == k[0] && c->k[1] == k[1] && c->k[2] == k[2])
			return c;
	}
}

int cl_mesh_weld(cl_mesh *m, double tol_mm)
{
	if (!(tol_mm >= 0) || !isfinite(tol_mm))
		return cl_errorf(-CL_EINVAL, "mesh weld: tolerance %g must be >= 0", tol_mm);
	uint32_t n = m->n_vertices;
	if (n == 0)
		return 0;
	double h = tol_mm > 1e-9 ? tol_mm : 1e-9;
	size_t cap = 16;
	while (cap < 2 * (size_t)n)
		cap <<= 1;
	struct cell *cells = malloc(cap * sizeof *cells);
	uint32_t *next = malloc((size_t)n * sizeof *next);   /* chain of kept vertices in a cell */
	uint32_t *remap = malloc((size_t)n * sizeof *remap); /* old index -> representative old index */
	uint32_t *newidx = malloc((size_t)n * sizeof *newidx);
	float *nvtx = malloc(((size_t)n * 3 + 1) * sizeof(float));
	if (!cells || !next || !remap || !newidx || !nvtx) {
		free(nvtx);
		free(cells);
		free(next);
		free(remap);
		free(newidx);
		return cl_errorf(-ENOMEM, "mesh weld: out of memory for %u vertices", n);
	}
	for (size_t i = 0; i < cap; i++)
		cells[i].head = UINT32_MAX;
	double tol2 = tol_mm * tol_mm;
	int rc = 0;
	for (uint32_t i = 0; i < n; i++) {
		const float *p = &m->vertices[3 * (size_t)i];
		int64_t k[3];
		for (int a = 0; a < 3; a++) {
			double q = floor(p[a] / h);
			if (!(fabs(q) < 4e18)) {
				rc = cl_errorf(-CL_ERANGE, "mesh weld: vertex %u coordinate %g out of range", i, p[a]);
				goto out;
			}
			k[a] = (int64_t)q;
		}
		uint32_t found = UINT32_MAX;
		for (int dx = -1; dx <= 1 && found == UINT32_MAX; dx++)
			for (int dy = -1; dy <= 1 && found == UINT32_MAX; dy++)
				for (int dz = -1; dz <= 1 && found == UINT32_MAX; dz++) {
					int64_t kk[3] = { k[0] + dx, k[1] + dy, k[2] + dz };
					struct cell *c = cell_find(cells, cap - 1, kk, false);
					for (uint32_t j = c ? c->head : UINT32_MAX; j != UINT32_MAX; j = next[j]) {
						const float *q = &m->vertices[3 * (size_t)j];
						double d0 = p[0] - q[0], d1 = p[1] - q[1], d2 = p[2] - q[2];
						if (d0 * d0 + d1 * d1 + d2 * d2 <= tol2) {
							found = j;
							break;
						}
					}
				}
		if (found != UINT32_MAX) {
			remap[i] = found;
			continue;
		}
		remap[i] = i;
		struct cell *c = cell_find(cells, cap - 1, k, true);
		if (c->head == UINT32_MAX) {
			memcpy(c->k, k, sizeof k);
			next[i] = UINT32_MAX;
		} else {
			next[i] = c->head;
		}
		c->head = i;
	}
	/* renumber: keep only representatives that a non-degenerate triangle uses */
	uint32_t nt = 0;
	for (uint32_t i = 0; i < n; i++)
		newidx[i] = UINT32_MAX;
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		uint32_t a = remap[m->triangles[3 * (size_t)t]], b = remap[m->triangles[3 * (size_t)t + 1]],
			 c = remap[m->triangles[3 * (size_t)t + 2]];
		if (a == b || b == c || a == c)
			continue;
		m->triangles[3 * (size_t)nt] = a;
		m->triangles[3 * (size_t)nt + 1] = b;
		m->triangles[3 * (size_t)nt + 2] = c;
		nt++;
	}
	uint32_t nv = 0;
	for (uint32_t t = 0; t < nt; t++)
		for (int k = 0; k < 3; k++) {
			uint32_t o = m->triangles[3 * (size_t)t + k];
			if (newidx[o] == UINT32_MAX)
				newidx[o] = nv++;
			m->triangles[3 * (size_t)t + k] = newidx[o];
		}
	/* compact into a fresh array: the order of first use is not the order of the old indices */
	for (uint32_t i = 0; i < n; i++)
		if (newidx[i] != UINT32_MAX)
			memcpy(&nvtx[3 * (size_t)newidx[i]], &m->vertices[3 * (size_t)i], 3 * sizeof(float));
	free(m->vertices);
	m->vertices = nvtx;
	nvtx = NULL;
	rc = (int)(n - nv);
	m->n_vertices = nv;
	m->n_triangles = nt;
out:
	free(nvtx);
	free(cells);
	free(next);
	free(remap);
	free(newidx);
	return rc;
}

/* ---- edge statistics */

struct edge {
	uint32_t a, b; /* a < b */
	uint32_t fwd;  /* 1 when the triangle walks a -> b */
};

static int edge_cmp(const void *x, const void *y)
{
	const struct edge *p = x, *q = y;
	if (p->a != q->a)
		return p->a < q->a ? -1 : 1;
	if (p->b != q->b)
		return p->b < q->b ? -1 : 1;
	return 0;
}

int cl_mesh_check(const cl_mesh *m, cl_mesh_stats *st)
{
	memset(st, 0, sizeof *st);
	size_t ne = (size_t)m->n_triangles * 3;
	struct edge *e = malloc((ne + 1) * sizeof *e);
	if (!e)
		return cl_errorf(-ENOMEM, "mesh check: out of memory for %zu edges", ne);
	size_t k = 0;
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		const uint32_t *v = &m->triangles[3 * (size_t)t];
		double c[3];
		tri_cross(m, t, c);
		if (v[0] == v[1] || v[1] == v[2] || v[0] == v[2] || (c[0] == 0 && c[1] == 0 && c[2] == 0)) {
			st->n_degenerate++;
			continue;
		}
		for (int i = 0; i < 3; i++) {
			uint32_t a = v[i], b = v[(i + 1) % 3];
			e[k++] = a < b ? (struct edge){ a, b, 1 } : (struct edge){ b, a, 0 };
		}
	}
	qsort(e, k, sizeof *e, edge_cmp);
	for (size_t i = 0; i < k;) {
		size_t j = i + 1;
		while (j < k && e[j].a == e[i].a && e[j].b == e[i].b)
			j++;
		st->n_edges++;
		if (j - i == 1)
			st->n_boundary++;
		else if (j - i > 2)
			st->n_nonmanifold++;
		else if (e[i].fwd == e[i + 1].fwd)
			st->n_misoriented++;
		i = j;
	}
	free(e);
	return 0;
}

/* Common checks once a mesh is in memory: indices in range, finite coordinates, edge warnings. */
static int mesh_validate(const char *path, cl_mesh *m)
{
	if (m->n_triangles == 0)
		return cl_errorf(-CL_EFORMAT, "%s: zero triangles", path);
	for (uint32_t i = 0; i < m->n_vertices; i++)
		for (int k = 0; k < 3; k++)
			if (!isfinite(m->vertices[3 * (size_t)i + k]))
				return cl_errorf(-CL_EFORMAT, "%s: vertex %u has a non-finite coordinate (%g)", path, i,
						 m->vertices[3 * (size_t)i + k]);
	for (uint32_t t = 0; t < m->n_triangles; t++)
		for (int k = 0; k < 3; k++)
			if (m->triangles[3 * (size_t)t + k] >= m->n_vertices)
				return cl_errorf(-CL_EFORMAT, "%s: face %u: vertex index %u out of range (%u vertices)",
						 path, t, m->triangles[3 * (size_t)t + k], m->n_vertices);
	cl_mesh_stats st;
	int rc = cl_mesh_check(m, &st);
	if (rc < 0)
		return rc;
	if (st.n_degenerate == m->n_triangles)
		return cl_errorf(-CL_EFORMAT, "%s: all %u triangles are degenerate (zero area)", path, m->n_triangles);
	if (st.n_boundary || st.n_nonmanifold || st.n_misoriented)
		cl_warn("%s: mesh is not a closed manifold: %u boundary edges, %u non-manifold edges, %u edges with "
			"inconsistent winding, %u degenerate triangles",
			path, st.n_boundary, st.n_nonmanifold, st.n_misoriented, st.n_degenerate);
	return 0;
}

/* ---------------------------------------------------------------------------------------------------------
 * STL */

static float rd_f32le(const unsigned char *p)
{
	float f;
	memcpy(&f, p, 4);
	if (!host_is_le())
		swap_bytes(&f, 4);
	return f;
}

static uint32_t rd_u32le(const unsigned char *p)
{
	return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static int stl_binary(const struct buf *b, cl_mesh *m)
{
	uint32_t n = rd_u32le(b->data + 80);
	if (n == 0)
		return cl_errorf(-CL_EFORMAT, "%s: binary STL with zero triangles", b->path);
	if (n > UINT32_MAX / 3)
		return cl_errorf(-CL_EFORMAT, "%s: binary STL claims %u triangles, too many", b->path, n);
	int rc = cl_mesh_init(m, 3 * n, n);
	if (rc < 0)
		return rc;
	for (uint32_t t = 0; t < n; t++) {
		const unsigned char *f = b->data + 84 + 50 * (size_t)t + 12; /* skip the facet normal */
		for (int k = 0; k < 9; k++) {
			float x = rd_f32le(f + 4 * k);
			if (!isfinite(x)) {
				cl_mesh_finish(m);
				return cl_errorf(-CL_EFORMAT, "%s: triangle %u: non-finite coordinate (%g)", b->path, t, x);
			}
			if (fabs(x) > COORD_MAX_MM) {
				cl_mesh_finish(m);
				return cl_errorf(-CL_ERANGE, "%s: triangle %u: coordinate %g mm out of range (|x| <= %g)",
						 b->path, t, x, COORD_MAX_MM);
			}
			m->vertices[9 * (size_t)t + k] = x;
		}
		for (int k = 0; k < 3; k++)
			m->triangles[3 * (size_t)t + k] = 3 * t + k;
	}
	return 0;
}

struct lex {
	const struct buf *b;
	const char *p;
	int line;
};

/* Next whitespace-separated token into tok; false at end of file. */
static bool lex_word(struct lex *l, char *tok, size_t n)
{
	while (*l->p && isspace((unsigned char)*l->p)) {
		if (*l->p == '\n')
			l->line++;
		l->p++;
	}
	if (!*l->p)
		return false;
	size_t i = 0;
	while (*l->p && !isspace((unsigned char)*l->p)) {
		if (i + 1 < n)
			tok[i++] = *l->p;
		l->p++;
	}
	tok[i] = 0;
	return true;
}

static int lex_expect(struct lex *l, const char *want, uint32_t facet)
{
	char tok[64];
	if (!lex_word(l, tok, sizeof tok))
		return cl_errorf(-CL_EFORMAT, "%s:%d: truncated in facet %u: expected '%s', got end of file", l->b->path,
				 l->line, facet, want);
	if (strcmp(tok, want))
		return cl_errorf(-CL_EFORMAT, "%s:%d: facet %u: expected '%s', got '%.40s'", l->b->path, l->line,
				 facet, want, tok);
	return 0;
}

static int lex_number(struct lex *l, uint32_t facet, double *out)
{
	char tok[64];
	if (!lex_word(l, tok, sizeof tok))
		return cl_errorf(-CL_EFORMAT, "%s:%d: truncated in facet %u: expected a number", l->b->path, l->line,
				 facet);
	char *end;
	errno = 0;
	double v = strtod(tok, &end);
	if (end == tok || *end)
		return cl_errorf(-CL_EFORMAT, "%s:%d: facet %u: expected a number, got '%.40s'", l->b->path, l->line,
				 facet, tok);
	if (!isfinite(v))
		return cl_errorf(-CL_EFORMAT, "%s:%d: facet %u: non-finite coordinate '%.40s'", l->b->path, l->line,
				 facet, tok);
	if (fabs(v) > COORD_MAX_MM)
		return cl_errorf(-CL_ERANGE, "%s:%d: facet %u: coordinate %g mm out of range (|x| <= %g)", l->b->path,
				 l->line, facet, v, COORD_MAX_MM);
	*out = v;
	return 0;
}

static int stl_ascii(const struct buf *b, cl_mesh *m)
{
	struct lex l = { b, (const char *)b->data, 1 };
	char tok[64];
	if (memchr(b->data, 0, b->size))
		return cl_errorf(-CL_EFORMAT, "%s: starts with 'solid' but holds binary data and its size (%zu bytes) "
					      "does not match its triangle count",
				 b->path, b->size);
	lex_word(&l, tok, sizeof tok); /* "solid" */
	/* the solid's name runs to the end of the line */
	while (*l.p && *l.p != '\n')
		l.p++;
	size_t cap = 1024, nt = 0;
	float *v = malloc(cap * 9 * sizeof(float));
	if (!v)
		return cl_errorf(-ENOMEM, "%s: out of memory", b->path);
	int rc = 0;
	for (;;) {
		if (!lex_word(&l, tok, sizeof tok)) {
			rc = cl_errorf(-CL_EFORMAT, "%s:%d: truncated: end of file before 'endsolid' (%zu facets read)",
				       b->path, l.line, nt);
			goto fail;
		}
		if (!strcmp(tok, "endsolid"))
			break;
		if (strcmp(tok, "facet")) {
			rc = cl_errorf(-CL_EFORMAT, "%s:%d: expected 'facet' or 'endsolid', got '%.40s'", b->path, l.line,
				       tok);
			goto fail;
		}
		if (nt == cap) {
			if (cap > UINT32_MAX / 6) {
				rc = cl_errorf(-CL_EFORMAT, "%s: too many facets", b->path);
				goto fail;
			}
			float *nv = realloc(v, cap * 2 * 9 * sizeof(float));
			if (!nv) {
				rc = cl_errorf(-ENOMEM, "%s: out of memory", b->path);
				goto fail;
			}
			v = nv;
			cap *= 2;
		}
		double x = 0;
		uint32_t f = (uint32_t)nt;
		if ((rc = lex_expect(&l, "normal", f)) < 0)
			goto fail;
		for (int k = 0; k < 3; k++) {
			char *end;
			if (!lex_word(&l, tok, sizeof tok)) {
				rc = cl_errorf(-CL_EFORMAT, "%s:%d: truncated in facet %u", b->path, l.line, f);
				goto fail;
			}
			strtod(tok, &end); /* a normal may be written as "nan" by some exporters: we recompute it */
			if (end == tok) {
				rc = cl_errorf(-CL_EFORMAT, "%s:%d: facet %u: bad normal '%.40s'", b->path, l.line, f,
					       tok);
				goto fail;
			}
		}
		if ((rc = lex_expect(&l, "outer", f)) < 0 || (rc = lex_expect(&l, "loop", f)) < 0)
			goto fail;
		for (int i = 0; i < 3; i++) {
			if ((rc = lex_expect(&l, "vertex", f)) < 0)
				goto fail;
			for (int k = 0; k < 3; k++) {
				if ((rc = lex_number(&l, f, &x)) < 0)
					goto fail;
				v[9 * nt + 3 * i + k] = (float)x;
			}
		}
		if ((rc = lex_expect(&l, "endloop", f)) < 0 || (rc = lex_expect(&l, "endfacet", f)) < 0)
			goto fail;
		nt++;
	}
	if (nt == 0) {
		rc = cl_errorf(-CL_EFORMAT, "%s: ASCII STL with zero triangles", b->path);
		goto fail;
	}
	m->n_vertices = (uint32_t)(3 * nt);
	m->n_triangles = (uint32_t)nt;
	m->vertices = v;
	m->triangles = malloc(3 * nt * sizeof(uint32_t));
	if (!m->triangles) {
		memset(m, 0, sizeof *m);
		rc = cl_errorf(-ENOMEM, "%s: out of memory", b->path);
		goto fail;
	}
	for (size_t i = 0; i < 3 * nt; i++)
		m->triangles[i] = (uint32_t)i;
	return 0;
fail:
	free(v);
	return rc;
}

static int read_stl(const struct buf *b, cl_mesh *m)
{
	size_t i = 0;
	while (i < b->size && isspace(b->data[i]))
		i++;
	bool solid = b->size - i >= 5 && !memcmp(b->data + i, "solid", 5);
	int rc;
	if (b->size >= 84 && 84 + 50 * (uint64_t)rd_u32le(b->data + 80) == b->size)
		rc = stl_binary(b, m);
	else if (solid)
		rc = stl_ascii(b, m);
	else if (b->size < 84)
		return cl_errorf(-CL_EFORMAT, "%s: not an STL, PLY or ASCII STL file: %zu bytes, too short for a binary "
					      "STL header",
				 b->path, b->size);
	else
		return cl_errorf(-CL_EFORMAT,
				 "%s: binary STL says %u triangles (%llu bytes) but the file has %zu bytes (truncated, "
				 "or not an STL)",
				 b->path, rd_u32le(b->data + 80), 84 + 50 * (unsigned long long)rd_u32le(b->data + 80),
				 b->size);
	if (rc < 0)
		return rc;
	uint32_t before = m->n_vertices;
	rc = cl_mesh_weld(m, 1e-5);
	if (rc < 0) {
		char msg[256];
		snprintf(msg, sizeof msg, "%s", cl_err_msg());
		cl_mesh_finish(m);
		return cl_errorf(rc, "%s: %s", b->path, msg);
	}
	cl_debug("%s: STL %u triangles, %u -> %u vertices after welding", b->path, m->n_triangles, before,
		 m->n_vertices);
	return 0;
}

static int write_all(FILE *f, const void *p, size_t n)
{
	return fwrite(p, 1, n, f) == n ? 0 : -1;
}

static int close_checked(FILE *f, const char *path, int rc)
{
	if (ferror(f) && rc == 0)
		rc = cl_errorf(-EIO, "%s: write failed", path);
	if (fclose(f) != 0 && rc == 0)
		rc = cl_errorf(-errno, "%s: %s", path, strerror(errno));
	return rc;
}

static void wr_f32le(unsigned char *p, float x)
{
	memcpy(p, &x, 4);
	if (!host_is_le())
		swap_bytes(p, 4);
}

int cl_mesh_write_stl(const char *path, const cl_mesh *m, bool ascii, const char *header)
{
	if (!m || m->n_triangles == 0)
		return cl_errorf(-CL_EINVAL, "%s: refusing to write a mesh with zero triangles", path);
	float *nrm = malloc((size_t)m->n_triangles * 3 * sizeof(float));
	if (!nrm)
		return cl_errorf(-ENOMEM, "%s: out of memory", path);
	cl_mesh_face_normals(m, nrm);
	FILE *f = fopen(path, ascii ? "w" : "wb");
	if (!f) {
		free(nrm);
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	}
	int rc = 0;
	if (ascii) {
		const char *name = header && *header ? header : "clampless";
		fprintf(f, "solid %s\n", name);
		for (uint32_t t = 0; t < m->n_triangles; t++) {
			fprintf(f, "  facet normal %.7g %.7g %.7g\n    outer loop\n", nrm[3 * t], nrm[3 * t + 1],
				nrm[3 * t + 2]);
			for (int k = 0; k < 3; k++) {
				const float *v = &m->vertices[3 * (size_t)m->triangles[3 * (size_t)t + k]];
				fprintf(f, "      vertex %.9g %.9g %.9g\n", v[0], v[1], v[2]);
			}
			fprintf(f, "    endloop\n  endfacet\n");
		}
		fprintf(f, "endsolid %s\n", name);
	} else {
		unsigned char h[84] = { 0 };
		/* a binary header must not start with "solid", or naive readers take it for ASCII */
		snprintf((char *)h, 80, "%s", header ? header : "clampless binary STL, mm");
		if (!strncmp((char *)h, "solid", 5))
			h[0] = 'S';
		h[80] = (unsigned char)(m->n_triangles & 0xff);
		h[81] = (unsigned char)(m->n_triangles >> 8 & 0xff);
		h[82] = (unsigned char)(m->n_triangles >> 16 & 0xff);
		h[83] = (unsigned char)(m->n_triangles >> 24 & 0xff);
		rc = write_all(f, h, 84);
		for (uint32_t t = 0; t < m->n_triangles && rc == 0; t++) {
			unsigned char r[50] = { 0 };
			for (int k = 0; k < 3; k++)
				wr_f32le(r + 4 * k, nrm[3 * t + k]);
			for (int i = 0; i < 3; i++) {
				const float *v = &m->vertices[3 * (size_t)m->triangles[3 * (size_t)t + i]];
				for (int k = 0; k < 3; k++)
					wr_f32le(r + 12 + 12 * i + 4 * k, v[k]);
			}
			rc = write_all(f, r, 50);
		}
		if (rc < 0)
			rc = cl_errorf(-EIO, "%s: write failed", path);
	}
	free(nrm);
	return close_checked(f, path, rc);
}

/* ---------------------------------------------------------------------------------------------------------
 * PLY */

enum ptype { P_NONE, P_I8, P_U8, P_I16, P_U16, P_I32, P_U32, P_F32, P_F64 };
enum pfmt { PLY_ASCII, PLY_LE, PLY_BE };

#define PLY_MAX_PROPS 64
#define PLY_MAX_ELEMS 16
#define PLY_MAX_LIST 1024

struct ply_prop {
	char name[48];
	enum ptype type;  /* item type */
	enum ptype count; /* P_NONE for a scalar, else the list count type */
};

struct ply_elem {
	char name[48];
	uint64_t count;
	int n_props;
	struct ply_prop props[PLY_MAX_PROPS];
};

struct ply {
	const struct buf *b;
	enum pfmt fmt;
	int n_elems;
	struct ply_elem elems[PLY_MAX_ELEMS];
	/* body cursor */
	size_t pos;
	int line;
};

static enum ptype ptype_parse(const char *s)
{
	static const struct {
		const char *name;
		enum ptype t;
	} names[] = {
		{ "char", P_I8 },     { "int8", P_I8 },     { "uchar", P_U8 },    { "uint8", P_U8 },
		{ "short", P_I16 },   { "int16", P_I16 },   { "ushort", P_U16 },  { "uint16", P_U16 },
		{ "int", P_I32 },     { "int32", P_I32 },   { "uint", P_U32 },    { "uint32", P_U32 },
		{ "float", P_F32 },   { "float32", P_F32 }, { "double", P_F64 },  { "float64", P_F64 },
	};
	for (size_t i = 0; i < sizeof names / sizeof names[0]; i++)
		if (!strcmp(s, names[i].name))
			return names[i].t;
	return P_NONE;
}

static size_t ptype_size(enum ptype t)
{
	static const size_t sz[] = { 0, 1, 1, 2, 2, 4, 4, 4, 8 };
	return sz[t];
}

static int ply_header(const struct buf *b, struct ply *ply)
{
	memset(ply, 0, sizeof *ply);
	ply->b = b;
	const char *s = (const char *)b->data, *end = s + b->size;
	int line = 0;
	bool have_format = false;
	char ln[256];
	for (;;) {
		const char *nl = memchr(s, '\n', (size_t)(end - s));
		if (!nl)
			return cl_errorf(-CL_EFORMAT, "%s:%d: PLY header has no 'end_header' (truncated?)", b->path,
					 line + 1);
		line++;
		size_t len = (size_t)(nl - s);
		if (len && s[len - 1] == '\r')
			len--;
		if (len >= sizeof ln)
			return cl_errorf(-CL_EFORMAT, "%s:%d: PLY header line too long", b->path, line);
		memcpy(ln, s, len);
		ln[len] = 0;
		s = nl + 1;
		char w[4][48];
		int nw = 0;
		char *save = NULL;
		for (char *t = strtok_r(ln, " \t", &save); t; t = strtok_r(NULL, " \t", &save)) {
			if (nw < 4)
				snprintf(w[nw], sizeof w[nw], "%s", t);
			nw++;
		}
		if (line == 1) {
			if (nw != 1 || strcmp(w[0], "ply"))
				return cl_errorf(-CL_EFORMAT, "%s: not a PLY file (no 'ply' magic)", b->path);
			continue;
		}
		if (nw == 0 || !strcmp(w[0], "comment") || !strcmp(w[0], "obj_info"))
			continue;
		if (!strcmp(w[0], "end_header"))
			break;
		if (!strcmp(w[0], "format")) {
			if (nw != 3)
				return cl_errorf(-CL_EFORMAT, "%s:%d: bad format line", b->path, line);
			if (!strcmp(w[1], "ascii"))
				ply->fmt = PLY_ASCII;
			else if (!strcmp(w[1], "binary_little_endian"))
				ply->fmt = PLY_LE;
			else if (!strcmp(w[1], "binary_big_endian"))
				ply->fmt = PLY_BE;
			else
				return cl_errorf(-CL_EFORMAT, "%s:%d: unknown PLY format '%s'", b->path, line, w[1]);
			have_format = true;
		} else if (!strcmp(w[0], "element")) {
			if (nw != 3)
				return cl_errorf(-CL_EFORMAT, "%s:%d: expected 'element NAME COUNT'", b->path, line);
			if (ply->n_elems == PLY_MAX_ELEMS)
				return cl_errorf(-CL_EFORMAT, "%s:%d: more than %d elements", b->path, line,
						 PLY_MAX_ELEMS);
			char *e;
			errno = 0;
			unsigned long long c = strtoull(w[2], &e, 10);
			if (*e || e == w[2] || w[2][0] == '-' || errno)
				return cl_errorf(-CL_EFORMAT, "%s:%d: element '%s': bad count '%s'", b->path, line, w[1],
						 w[2]);
			struct ply_elem *el = &ply->elems[ply->n_elems++];
			snprintf(el->name, sizeof el->name, "%s", w[1]);
			el->count = c;
		} else if (!strcmp(w[0], "property")) {
			if (ply->n_elems == 0)
				return cl_errorf(-CL_EFORMAT, "%s:%d: property before any element", b->path, line);
			struct ply_elem *el = &ply->elems[ply->n_elems - 1];
			if (el->n_props == PLY_MAX_PROPS)
				return cl_errorf(-CL_EFORMAT, "%s:%d: more than %d properties", b->path, line,
						 PLY_MAX_PROPS);
			struct ply_prop *p = &el->props[el->n_props];
			if (nw == 3) {
				p->count = P_NONE;
				p->type = ptype_parse(w[1]);
				snprintf(p->name, sizeof p->name, "%s", w[2]);
				if (p->type == P_NONE)
					return cl_errorf(-CL_EFORMAT, "%s:%d: unknown property type '%s'", b->path, line,
							 w[1]);
			} else if (nw == 5 && !strcmp(w[1], "list")) {
				p->count = ptype_parse(w[2]);
				p->type = ptype_parse(w[3]);
				if (p->count == P_NONE || p->type == P_NONE || p->count == P_F32 || p->count == P_F64)
					return cl_errorf(-CL_EFORMAT, "%s:%d: bad list property types '%s %s'", b->path,
							 line, w[2], w[3]);
				p->name[0] = 0; /* filled below */
			} else {
				return cl_errorf(-CL_EFORMAT, "%s:%d: expected 'property TYPE NAME' or 'property list "
							      "COUNT_TYPE ITEM_TYPE NAME'",
						 b->path, line);
			}
			el->n_props++;
			if (p->count != P_NONE) {
				/* strtok_r cut ln into words; the fifth starts after the fourth's terminator */
				const char *t = ln;
				for (int i = 0; i < 4; i++) {
					t += strlen(t) + 1;
					while (*t == ' ' || *t == '\t' || *t == 0)
						t++;
				}
				snprintf(p->name, sizeof p->name, "%s", t);
			}
		} else {
			return cl_errorf(-CL_EFORMAT, "%s:%d: unknown PLY header keyword '%s'", b->path, line, w[0]);
		}
	}
	if (!have_format)
		return cl_errorf(-CL_EFORMAT, "%s: PLY header has no format line", b->path);
	ply->pos = (size_t)(s - (const char *)b->data);
	ply->line = line + 1;
	/* Counts that cannot fit in the file: a lying header must not make us allocate gigabytes. */
	size_t left = b->size - ply->pos;
	for (int i = 0; i < ply->n_elems; i++) {
		struct ply_elem *el = &ply->elems[i];
		uint64_t min_row = 0;
		for (int k = 0; k < el->n_props; k++)
			min_row += ply->fmt == PLY_ASCII ? 2 : ptype_size(el->props[k].count ? el->props[k].count
										    : el->props[k].type);
		/* (the last ASCII row may lack its newline) */
		if (min_row && el->count > (left + (ply->fmt == PLY_ASCII)) / min_row)
			return cl_errorf(-CL_EFORMAT,
					 "%s: header declares %llu '%s' elements but the file holds only %zu bytes after the "
					 "header (truncated, or the header lies)",
					 b->path, (unsigned long long)el->count, el->name, left);
	}
	return 0;
}

static int ply_find_elem(const struct ply *ply, const char *name)
{
	for (int i = 0; i < ply->n_elems; i++)
		if (!strcmp(ply->elems[i].name, name))
			return i;
	return -1;
}

static int ply_find_prop(const struct ply_elem *el, const char *name)
{
	for (int i = 0; i < el->n_props; i++)
		if (!strcmp(el->props[i].name, name))
			return i;
	return -1;
}

/* One value at the cursor. ASCII values may not cross a line end: a row is one line. */
static int ply_value(struct ply *ply, enum ptype t, const struct ply_elem *el, uint64_t row, double *out)
{
	const struct buf *b = ply->b;
	if (ply->fmt == PLY_ASCII) {
		const char *p = (const char *)b->data + ply->pos;
		while (*p == ' ' || *p == '\t' || *p == '\r')
			p++;
		if (*p == '\n' || *p == 0)
			return cl_errorf(-CL_EFORMAT, "%s:%d: %s %llu: %s (fewer values than the header declares)",
					 b->path, ply->line, el->name, (unsigned long long)row,
					 *p ? "line ends early" : "truncated");
		char *e;
		double v = strtod(p, &e);
		if (e == p || !(*e == ' ' || *e == '\t' || *e == '\r' || *e == '\n' || *e == 0))
			return cl_errorf(-CL_EFORMAT, "%s:%d: %s %llu: not a number: '%.20s'", b->path, ply->line,
					 el->name, (unsigned long long)row, p);
		ply->pos = (size_t)(e - (const char *)b->data);
		*out = v;
		return 0;
	}
	size_t sz = ptype_size(t);
	if (b->size - ply->pos < sz)
		return cl_errorf(-CL_EFORMAT, "%s: truncated in %s %llu of %llu (byte %zu of %zu)", b->path, el->name,
				 (unsigned long long)row, (unsigned long long)el->count, ply->pos, b->size);
	unsigned char raw[8];
	memcpy(raw, b->data + ply->pos, sz);
	ply->pos += sz;
	if ((ply->fmt == PLY_LE) != host_is_le())
		swap_bytes(raw, sz);
	switch (t) {
	case P_I8: { int8_t x; memcpy(&x, raw, 1); *out = x; break; }
	case P_U8: { uint8_t x; memcpy(&x, raw, 1); *out = x; break; }
	case P_I16: { int16_t x; memcpy(&x, raw, 2); *out = x; break; }
	case P_U16: { uint16_t x; memcpy(&x, raw, 2); *out = x; break; }
	case P_I32: { int32_t x; memcpy(&x, raw, 4); *out = x; break; }
	case P_U32: { uint32_t x; memcpy(&x, raw, 4); *out = x; break; }
	case P_F32: { float x; memcpy(&x, raw, 4); *out = x; break; }
	case P_F64: { double x; memcpy(&x, raw, 8); *out = x; break; }
	default: return cl_errorf(-CL_EFORMAT, "%s: bad property type", b->path);
	}
	return 0;
}

/* One row of element el: scalar values into vals[prop] (NaN for lists), the list of prop `list_prop` (or
 * -1) into list[] with its length in *n_list. Other lists are read and dropped. */
static int ply_row(struct ply *ply, const struct ply_elem *el, uint64_t row, double *vals, int list_prop,
		   double *list, int *n_list)
{
	int rc;
	for (int k = 0; k < el->n_props; k++) {
		const struct ply_prop *p = &el->props[k];
		if (p->count == P_NONE) {
			if ((rc = ply_value(ply, p->type, el, row, &vals[k])) < 0)
				return rc;
			continue;
		}
		double c;
		if ((rc = ply_value(ply, p->count, el, row, &c)) < 0)
			return rc;
		if (!(c >= 0 && c <= PLY_MAX_LIST) || c != floor(c))
			return cl_errorf(-CL_EFORMAT, "%s:%d: %s %llu: bad list length %g", ply->b->path, ply->line,
					 el->name, (unsigned long long)row, c);
		vals[k] = NAN;
		for (int i = 0; i < (int)c; i++) {
			double v;
			if ((rc = ply_value(ply, p->type, el, row, &v)) < 0)
				return rc;
			if (k == list_prop)
				list[i] = v;
		}
		if (k == list_prop)
			*n_list = (int)c;
	}
	if (ply->fmt == PLY_ASCII) {
		const char *p = (const char *)ply->b->data + ply->pos;
		while (*p == ' ' || *p == '\t' || *p == '\r')
			p++;
		if (*p && *p != '\n')
			return cl_errorf(-CL_EFORMAT, "%s:%d: %s %llu: more values than the header declares ('%.20s')",
					 ply->b->path, ply->line, el->name, (unsigned long long)row, p);
		if (*p == '\n') {
			p++;
			ply->line++;
		}
		ply->pos = (size_t)(p - (const char *)ply->b->data);
	}
	return 0;
}

static int ply_check_end(struct ply *ply)
{
	const struct buf *b = ply->b;
	if (ply->fmt == PLY_ASCII) {
		const char *p = (const char *)b->data + ply->pos;
		while (*p && isspace((unsigned char)*p))
			p++;
		if (*p)
			return cl_errorf(-CL_EFORMAT, "%s:%d: data beyond the element counts the header declares", b->path,
					 ply->line);
	} else if (ply->pos != b->size) {
		return cl_errorf(-CL_EFORMAT, "%s: %zu bytes beyond the element counts the header declares", b->path,
				 b->size - ply->pos);
	}
	return 0;
}

static int ply_xyz_props(const struct ply *ply, const struct ply_elem *el, int idx[3], const char *const names[3],
			 bool required)
{
	int found = 0;
	for (int k = 0; k < 3; k++) {
		idx[k] = ply_find_prop(el, names[k]);
		if (idx[k] >= 0) {
			if (el->props[idx[k]].count != P_NONE)
				return cl_errorf(-CL_EFORMAT, "%s: vertex property '%s' is a list", ply->b->path, names[k]);
			found++;
		}
	}
	if (found == 3 || (!required && found == 0))
		return found == 3;
	int miss = idx[0] < 0 ? 0 : idx[1] < 0 ? 1 : 2;
	return cl_errorf(-CL_EFORMAT, "%s: vertex element has no property '%s' (%s)", ply->b->path, names[miss],
			 found ? "only some of the three are present" : "missing");
}

static int read_ply_mesh(const struct buf *b, cl_mesh *m)
{
	struct ply ply;
	int rc = ply_header(b, &ply);
	if (rc < 0)
		return rc;
	int ev = ply_find_elem(&ply, "vertex"), ef = ply_find_elem(&ply, "face");
	if (ev < 0)
		return cl_errorf(-CL_EFORMAT, "%s: PLY has no 'vertex' element", b->path);
	if (ef < 0)
		return cl_errorf(-CL_EFORMAT, "%s: PLY has no 'face' element (a point cloud, not a mesh?)", b->path);
	int xyz[3];
	static const char *const xyz_names[3] = { "x", "y", "z" };
	if ((rc = ply_xyz_props(&ply, &ply.elems[ev], xyz, xyz_names, true)) < 0)
		return rc;
	struct ply_elem *fe = &ply.elems[ef];
	int fl = ply_find_prop(fe, "vertex_indices");
	if (fl < 0)
		fl = ply_find_prop(fe, "vertex_index");
	if (fl < 0 || fe->props[fl].count == P_NONE)
		return cl_errorf(-CL_EFORMAT, "%s: face element has no 'vertex_indices' list", b->path);
	if (ply.elems[ev].count > UINT32_MAX || fe->count > UINT32_MAX / 2)
		return cl_errorf(-CL_EFORMAT, "%s: too many vertices or faces", b->path);
	if (fe->count == 0)
		return cl_errorf(-CL_EFORMAT, "%s: zero faces", b->path);
	uint32_t nv = (uint32_t)ply.elems[ev].count;
	size_t tcap = fe->count + 16, nt = 0;
	if ((rc = cl_mesh_init(m, nv, 0)) < 0)
		return rc;
	free(m->triangles);
	m->triangles = malloc(tcap * 3 * sizeof(uint32_t));
	double vals[PLY_MAX_PROPS], list[PLY_MAX_LIST];
	if (!m->triangles) {
		rc = cl_errorf(-ENOMEM, "%s: out of memory", b->path);
		goto fail;
	}
	for (int e = 0; e < ply.n_elems; e++) {
		struct ply_elem *el = &ply.elems[e];
		for (uint64_t r = 0; r < el->count; r++) {
			int n_list = 0;
			if ((rc = ply_row(&ply, el, r, vals, e == ef ? fl : -1, list, &n_list)) < 0)
				goto fail;
			if (e == ev) {
				for (int k = 0; k < 3; k++) {
					double x = vals[xyz[k]];
					if (!isfinite(x) || fabs(x) > COORD_MAX_MM) {
						rc = cl_errorf(-CL_EFORMAT, "%s: vertex %llu: %s coordinate %s = %g",
							       b->path, (unsigned long long)r,
							       isfinite(x) ? "out-of-range" : "non-finite", xyz_names[k], x);
						goto fail;
					}
					m->vertices[3 * r + k] = (float)x;
				}
			} else if (e == ef) {
				if (n_list < 3) {
					rc = cl_errorf(-CL_EFORMAT, "%s: face %llu has %d vertices (at least 3 needed)",
						       b->path, (unsigned long long)r, n_list);
					goto fail;
				}
				for (int i = 0; i < n_list; i++)
					if (!(list[i] >= 0 && list[i] < nv) || list[i] != floor(list[i])) {
						rc = cl_errorf(-CL_EFORMAT,
							       "%s: face %llu: vertex index %g out of range (%u vertices)",
							       b->path, (unsigned long long)r, list[i], nv);
						goto fail;
					}
				if (nt + (size_t)n_list - 2 > tcap) {
					size_t ncap = 2 * tcap + (size_t)n_list;
					if (ncap > UINT32_MAX) {
						rc = cl_errorf(-CL_EFORMAT, "%s: too many triangles", b->path);
						goto fail;
					}
					uint32_t *nt2 = realloc(m->triangles, ncap * 3 * sizeof(uint32_t));
					if (!nt2) {
						rc = cl_errorf(-ENOMEM, "%s: out of memory", b->path);
						goto fail;
					}
					m->triangles = nt2;
					tcap = ncap;
				}
				for (int i = 1; i + 1 < n_list; i++) { /* fan */
					m->triangles[3 * nt] = (uint32_t)list[0];
					m->triangles[3 * nt + 1] = (uint32_t)list[i];
					m->triangles[3 * nt + 2] = (uint32_t)list[i + 1];
					nt++;
				}
			}
		}
	}
	if ((rc = ply_check_end(&ply)) < 0)
		goto fail;
	m->n_triangles = (uint32_t)nt;
	return 0;
fail:
	cl_mesh_finish(m);
	return rc;
}

int cl_mesh_read(const char *path, cl_mesh *out)
{
	memset(out, 0, sizeof *out);
	struct buf b;
	int rc = slurp(path, &b);
	if (rc < 0)
		return rc;
	if (b.size >= 4 && !memcmp(b.data, "ply", 3) && (b.data[3] == '\n' || b.data[3] == '\r'))
		rc = read_ply_mesh(&b, out);
	else
		rc = read_stl(&b, out);
	buf_free(&b);
	if (rc < 0)
		return rc;
	if ((rc = mesh_validate(path, out)) < 0) {
		cl_mesh_finish(out);
		return rc;
	}
	return 0;
}

int cl_mesh_write_ply(const char *path, const cl_mesh *m, bool ascii)
{
	FILE *f = fopen(path, ascii ? "w" : "wb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	fprintf(f,
		"ply\nformat %s 1.0\ncomment clampless mesh, mm\nelement vertex %u\nproperty float x\nproperty float y\n"
		"property float z\nelement face %u\nproperty list uchar int vertex_indices\nend_header\n",
		ascii ? "ascii" : "binary_little_endian", m->n_vertices, m->n_triangles);
	int rc = 0;
	for (uint32_t i = 0; i < m->n_vertices && rc == 0; i++) {
		const float *v = &m->vertices[3 * (size_t)i];
		if (ascii) {
			fprintf(f, "%.9g %.9g %.9g\n", v[0], v[1], v[2]);
		} else {
			unsigned char r[12];
			for (int k = 0; k < 3; k++)
				wr_f32le(r + 4 * k, v[k]);
			rc = write_all(f, r, 12);
		}
	}
	for (uint32_t t = 0; t < m->n_triangles && rc == 0; t++) {
		const uint32_t *v = &m->triangles[3 * (size_t)t];
		if (ascii) {
			fprintf(f, "3 %u %u %u\n", v[0], v[1], v[2]);
		} else {
			unsigned char r[13] = { 3 };
			for (int k = 0; k < 3; k++) {
				uint32_t x = v[k];
				r[1 + 4 * k] = (unsigned char)(x & 0xff);
				r[2 + 4 * k] = (unsigned char)(x >> 8 & 0xff);
				r[3 + 4 * k] = (unsigned char)(x >> 16 & 0xff);
				r[4 + 4 * k] = (unsigned char)(x >> 24 & 0xff);
			}
			rc = write_all(f, r, 13);
		}
	}
	if (rc < 0)
		rc = cl_errorf(-EIO, "%s: write failed", path);
	return close_checked(f, path, rc);
}

/* ---------------------------------------------------------------------------------------------------------
 * clouds */

int cl_cloud_init(cl_cloud *c, size_t capacity, bool with_normals)
{
	memset(c, 0, sizeof *c);
	if (capacity < 16)
		capacity = 16;
	c->xyz = malloc(capacity * 3 * sizeof(float));
	c->normals = with_normals ? malloc(capacity * 3 * sizeof(float)) : NULL;
	if (!c->xyz || (with_normals && !c->normals)) {
		free(c->xyz);
		free(c->normals);
		memset(c, 0, sizeof *c);
		return cl_errorf(-ENOMEM, "cloud: out of memory for %zu points", capacity);
	}
	c->capacity = capacity;
	return 0;
}

void cl_cloud_finish(cl_cloud *c)
{
	if (!c)
		return;
	free(c->xyz);
	free(c->normals);
	memset(c, 0, sizeof *c);
}

int cl_cloud_reserve(cl_cloud *c, size_t n)
{
	if (n <= c->capacity)
		return 0;
	if (n > SIZE_MAX / (3 * sizeof(float)))
		return cl_errorf(-ENOMEM, "cloud: %zu points is too many", n);
	float *x = realloc(c->xyz, n * 3 * sizeof(float));
	if (!x)
		return cl_errorf(-ENOMEM, "cloud: out of memory for %zu points", n);
	c->xyz = x;
	if (c->normals) {
		float *nn = realloc(c->normals, n * 3 * sizeof(float));
		if (!nn)
			return cl_errorf(-ENOMEM, "cloud: out of memory for %zu normals", n);
		c->normals = nn;
	}
	c->capacity = n;
	return 0;
}

int cl_cloud_push(cl_cloud *c, const float xyz[3], const float normal[3])
{
	if (c->n == c->capacity) {
		int rc = cl_cloud_reserve(c, c->capacity ? 2 * c->capacity : 64);
		if (rc < 0)
			return rc;
	}
	memcpy(&c->xyz[3 * c->n], xyz, 3 * sizeof(float));
	if (c->normals) {
		static const float up[3] = { 0, 0, 1 };
		memcpy(&c->normals[3 * c->n], normal ? normal : up, 3 * sizeof(float));
	}
	c->n++;
	return 0;
}

int cl_cloud_append(cl_cloud *dst, const cl_cloud *src)
{
	int rc = cl_cloud_reserve(dst, dst->n + src->n);
	if (rc < 0)
		return rc;
	for (size_t i = 0; i < src->n; i++)
		cl_cloud_push(dst, &src->xyz[3 * i], src->normals ? &src->normals[3 * i] : NULL);
	return 0;
}

void cl_cloud_transform(cl_cloud *c, const cl_tf *T)
{
	for (size_t i = 0; i < c->n; i++) {
		double p[3] = { c->xyz[3 * i], c->xyz[3 * i + 1], c->xyz[3 * i + 2] }, q[3];
		cl_tf_apply(T, p, q);
		for (int k = 0; k < 3; k++)
			c->xyz[3 * i + k] = (float)q[k];
		if (c->normals) {
			double n[3] = { c->normals[3 * i], c->normals[3 * i + 1], c->normals[3 * i + 2] };
			cl_tf_rotate(T, n, q);
			for (int k = 0; k < 3; k++)
				c->normals[3 * i + k] = (float)q[k];
		}
	}
}

int cl_cloud_read_ply(const char *path, cl_cloud *out)
{
	memset(out, 0, sizeof *out);
	struct buf b;
	int rc = slurp(path, &b);
	if (rc < 0)
		return rc;
	struct ply ply;
	if ((rc = ply_header(&b, &ply)) < 0)
		goto out;
	int ev = ply_find_elem(&ply, "vertex");
	if (ev < 0) {
		rc = cl_errorf(-CL_EFORMAT, "%s: PLY has no 'vertex' element", path);
		goto out;
	}
	static const char *const xyz_names[3] = { "x", "y", "z" }, *const n_names[3] = { "nx", "ny", "nz" };
	int xyz[3], nrm[3];
	if ((rc = ply_xyz_props(&ply, &ply.elems[ev], xyz, xyz_names, true)) < 0)
		goto out;
	if ((rc = ply_xyz_props(&ply, &ply.elems[ev], nrm, n_names, false)) < 0)
		goto out;
	bool with_n = rc == 1;
	size_t n = (size_t)ply.elems[ev].count;
	if ((rc = cl_cloud_init(out, n, with_n)) < 0)
		goto out;
	double vals[PLY_MAX_PROPS];
	for (int e = 0; e < ply.n_elems; e++) {
		struct ply_elem *el = &ply.elems[e];
		for (uint64_t r = 0; r < el->count; r++) {
			if ((rc = ply_row(&ply, el, r, vals, -1, NULL, NULL)) < 0)
				goto fail;
			if (e != ev)
				continue;
			float p[3], q[3];
			for (int k = 0; k < 3; k++) {
				double x = vals[xyz[k]];
				if (!isfinite(x) || fabs(x) > COORD_MAX_MM) {
					rc = cl_errorf(-CL_EFORMAT, "%s: vertex %llu: %s coordinate %s = %g", path,
						       (unsigned long long)r, isfinite(x) ? "out-of-range" : "non-finite",
						       xyz_names[k], x);
					goto fail;
				}
				p[k] = (float)x;
				q[k] = with_n ? (float)vals[nrm[k]] : 0.0f;
			}
			if (with_n) {
				double l = sqrt((double)q[0] * q[0] + (double)q[1] * q[1] + (double)q[2] * q[2]);
				if (!isfinite(l)) {
					rc = cl_errorf(-CL_EFORMAT, "%s: vertex %llu: non-finite normal", path,
						       (unsigned long long)r);
					goto fail;
				}
				/* a zero normal stays zero: "unknown"; others are made unit */
				for (int k = 0; k < 3 && l > 0; k++)
					q[k] = (float)(q[k] / l);
			}
			cl_cloud_push(out, p, with_n ? q : NULL);
		}
	}
	if ((rc = ply_check_end(&ply)) < 0)
		goto fail;
	rc = 0;
	goto out;
fail:
	cl_cloud_finish(out);
out:
	buf_free(&b);
	return rc;
}

int cl_cloud_write_ply(const char *path, const cl_cloud *c, enum cl_ply_format fmt)
{
	if (fmt != CL_PLY_ASCII && fmt != CL_PLY_BINARY_LE)
		return cl_errorf(-CL_EINVAL, "%s: unknown PLY format %d", path, (int)fmt);
	bool ascii = fmt == CL_PLY_ASCII;
	FILE *f = fopen(path, ascii ? "w" : "wb");
	if (!f)
		return cl_errorf(-errno, "%s: %s", path, strerror(errno));
	fprintf(f, "ply\nformat %s 1.0\ncomment clampless cloud, mm\nelement vertex %zu\n",
		ascii ? "ascii" : "binary_little_endian", c->n);
	fprintf(f, "property float x\nproperty float y\nproperty float z\n");
	if (c->normals)
		fprintf(f, "property float nx\nproperty float ny\nproperty float nz\n");
	fprintf(f, "end_header\n");
	int rc = 0;
	int per = c->normals ? 6 : 3;
	for (size_t i = 0; i < c->n && rc == 0; i++) {
		float v[6];
		memcpy(v, &c->xyz[3 * i], 3 * sizeof(float));
		if (c->normals)
			memcpy(v + 3, &c->normals[3 * i], 3 * sizeof(float));
		if (ascii) {
			for (int k = 0; k < per; k++)
				fprintf(f, k + 1 < per ? "%.9g " : "%.9g\n", v[k]);
		} else {
			unsigned char r[24];
			for (int k = 0; k < per; k++)
				wr_f32le(r + 4 * k, v[k]);
			rc = write_all(f, r, 4 * (size_t)per);
		}
	}
	if (rc < 0)
		rc = cl_errorf(-EIO, "%s: write failed", path);
	return close_checked(f, path, rc);
}
