/* mkmodels: generate the shipped test parts (config/models/NAME.stl) from their dimensions, reproducibly.
 *
 * Every part is a prism: a 2D profile (triangulated here, counter-clockwise) extruded along its third axis, so
 * each mesh is watertight by construction; the program checks it (no boundary, non-manifold or misoriented
 * edges), compares the enclosed volume with the analytic one, writes binary STL and reads it back.
 * Frames, origins and symmetries: docs/models.md.
 *
 * usage: mkmodels [OUTDIR]   (default config/models) */
#include "clampless/error.h"
#include "clampless/mesh.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define MAXV 4096
#define MAXT 8192

struct profile {
	int nv, nt;
	double v[MAXV][2];
	int t[MAXT][3];
};

static int add_v(struct profile *p, double x, double y)
{
	for (int i = 0; i < p->nv; i++) /* weld: cells that share an edge compute it from the same numbers */
		if (fabs(p->v[i][0] - x) < 1e-9 && fabs(p->v[i][1] - y) < 1e-9)
			return i;
	if (p->nv == MAXV) {
		fprintf(stderr, "mkmodels: profile too large\n");
		exit(1);
	}
	p->v[p->nv][0] = x;
	p->v[p->nv][1] = y;
	return p->nv++;
}

static void add_t(struct profile *p, int a, int b, int c)
{
	if (p->nt == MAXT) {
		fprintf(stderr, "mkmodels: profile too large\n");
		exit(1);
	}
	double cr = (p->v[b][0] - p->v[a][0]) * (p->v[c][1] - p->v[a][1]) -
		    (p->v[b][1] - p->v[a][1]) * (p->v[c][0] - p->v[a][0]);
	if (cr <= 0) {
		fprintf(stderr, "mkmodels: internal error: triangle not counter-clockwise\n");
		exit(1);
	}
	p->t[p->nt][0] = a;
	p->t[p->nt][1] = b;
	p->t[p->nt][2] = c;
	p->nt++;
}

/* A rectangle [x0,x1] x [y0,y1] with a round hole of radius r at its centre: m points a side on the outline,
 * each joined radially to a point on the circle (so the hole has 4m sides, denser where the side is near). */
static void cell_with_hole(struct profile *p, double x0, double y0, double x1, double y1, double r, int m)
{
	double cx = 0.5 * (x0 + x1), cy = 0.5 * (y0 + y1);
	int n = 4 * m, b[4 * 256], c[4 * 256];
	for (int i = 0; i < n; i++) {
		int side = i / m, j = i % m;
		double s = (double)j / m, x, y;
		switch (side) {
		case 0: x = x0 + (x1 - x0) * s, y = y0; break;
		case 1: x = x1, y = y0 + (y1 - y0) * s; break;
		case 2: x = x1 - (x1 - x0) * s, y = y1; break;
		default: x = x0, y = y1 - (y1 - y0) * s; break;
		}
		b[i] = add_v(p, x, y);
		double a = atan2(y - cy, x - cx);
		c[i] = add_v(p, cx + r * cos(a), cy + r * sin(a));
	}
	for (int i = 0; i < n; i++) {
		int k = (i + 1) % n;
		add_t(p, b[i], b[k], c[k]);
		add_t(p, b[i], c[k], c[i]);
	}
}

/* Extrude along w from w0 to w1; (u, v, w) maps to model coordinates through the proper rotation `axes`
 * (row i gives model axis i as a combination of u, v, w), then `off` is added. */
static int extrude(const struct profile *p, double w0, double w1, const double axes[9], const double off[3],
		   cl_mesh *m)
{
	/* boundary edges: a directed edge whose reverse no triangle has */
	int nb = 0;
	static int be[3 * MAXT][2];
	for (int t = 0; t < p->nt; t++)
		for (int k = 0; k < 3; k++) {
			int a = p->t[t][k], b = p->t[t][(k + 1) % 3];
			int shared = 0;
			for (int s = 0; s < p->nt && !shared; s++)
				for (int q = 0; q < 3; q++)
					if (p->t[s][q] == b && p->t[s][(q + 1) % 3] == a)
						shared = 1;
			if (!shared) {
				be[nb][0] = a;
				be[nb][1] = b;
				nb++;
			}
		}
	int rc = cl_mesh_init(m, 2 * (uint32_t)p->nv, 2 * (uint32_t)p->nt + 2 * (uint32_t)nb);
	if (rc < 0)
		return rc;
	for (int i = 0; i < 2 * p->nv; i++) {
		double uvw[3] = { p->v[i % p->nv][0], p->v[i % p->nv][1], i < p->nv ? w0 : w1 };
		for (int k = 0; k < 3; k++)
			m->vertices[3 * i + k] =
				(float)(axes[3 * k] * uvw[0] + axes[3 * k + 1] * uvw[1] + axes[3 * k + 2] * uvw[2] + off[k]);
	}
	uint32_t *t = m->triangles, n = (uint32_t)p->nv;
	for (int i = 0; i < p->nt; i++) {
		uint32_t a = (uint32_t)p->t[i][0], b = (uint32_t)p->t[i][1], c = (uint32_t)p->t[i][2];
		*t++ = a + n, *t++ = b + n, *t++ = c + n; /* top, seen from +w */
		*t++ = a, *t++ = c, *t++ = b;             /* bottom, reversed */
	}
	for (int i = 0; i < nb; i++) {
		uint32_t a = (uint32_t)be[i][0], b = (uint32_t)be[i][1];
		*t++ = a, *t++ = b, *t++ = b + n;
		*t++ = a, *t++ = b + n, *t++ = a + n;
	}
	return 0;
}

static int finish(const char *dir, const char *name, cl_mesh *m, double volume_expect)
{
	char path[4096];
	snprintf(path, sizeof path, "%s/%s.stl", dir, name);
	cl_mesh_stats st;
	int rc = cl_mesh_check(m, &st);
	if (rc < 0)
		return rc;
	double vol = cl_mesh_volume(m), bmin[3], bmax[3];
	cl_mesh_bbox(m, bmin, bmax);
	if (st.n_boundary || st.n_nonmanifold || st.n_misoriented || st.n_degenerate)
		return cl_errorf(-CL_EFORMAT, "%s: not watertight: %u boundary, %u non-manifold, %u misoriented, %u degenerate",
				 name, st.n_boundary, st.n_nonmanifold, st.n_misoriented, st.n_degenerate);
	if (fabs(vol - volume_expect) > 0.01 * volume_expect)
		return cl_errorf(-CL_ERANGE, "%s: volume %.1f mm^3, expected %.1f", name, vol, volume_expect);
	char hdr[80];
	snprintf(hdr, sizeof hdr, "clampless %s, mm, generated by tools/mkmodels", name);
	if ((rc = cl_mesh_write_stl(path, m, false, hdr)) < 0)
		return rc;
	cl_mesh back;
	if ((rc = cl_mesh_read(path, &back)) < 0)
		return rc;
	int same = back.n_vertices == m->n_vertices && back.n_triangles == m->n_triangles;
	cl_mesh_finish(&back);
	if (!same)
		return cl_errorf(-CL_EFORMAT, "%s: read back a different mesh", path);
	printf("%-8s %5u vertices %5u triangles  area %8.1f mm^2  volume %9.1f mm^3 (analytic %9.1f)  "
	       "bbox [%.1f %.1f %.1f] .. [%.1f %.1f %.1f]  -> %s\n",
	       name, m->n_vertices, m->n_triangles, cl_mesh_area(m), vol, volume_expect, bmin[0], bmin[1], bmin[2],
	       bmax[0], bmax[1], bmax[2], path);
	return 0;
}

/* plate: 120 x 80 x 8 mm, four through holes of 10 mm diameter at (+-30, +-20); origin at the centroid, x along
 * the 120 mm side, z through the thickness. */
static int make_plate(const char *dir)
{
	static struct profile p;
	memset(&p, 0, sizeof p);
	const double r = 5.0;
	for (int i = 0; i < 2; i++)
		for (int j = 0; j < 2; j++)
			cell_with_hole(&p, -60 + 60 * i, -40 + 40 * j, 60 * i, 40 * j, r, 24);
	static const double axes[9] = { 1, 0, 0, 0, 1, 0, 0, 0, 1 }, off[3] = { 0, 0, 0 };
	cl_mesh m;
	int rc = extrude(&p, -4, 4, axes, off, &m);
	if (rc < 0)
		return rc;
	/* the holes are polygons: their area is the sum of the radial triangles */
	double area2d = 0;
	for (int t = 0; t < p.nt; t++) {
		const double *a = p.v[p.t[t][0]], *b = p.v[p.t[t][1]], *c = p.v[p.t[t][2]];
		area2d += 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]));
	}
	double hole_area = 120.0 * 80.0 - area2d;
	if (fabs(hole_area - 4 * M_PI * r * r) > 0.01 * 4 * M_PI * r * r)
		return cl_errorf(-CL_ERANGE, "plate: hole area %.2f, expected about %.2f", hole_area, 4 * M_PI * r * r);
	rc = finish(dir, "plate", &m, (120.0 * 80.0 - 4 * M_PI * r * r) * 8.0);
	cl_mesh_finish(&m);
	return rc;
}

/* bracket: an L of 8 mm thick steel, base leg 60 mm long (x), upright leg 45 mm high (z), 40 mm wide (y);
 * origin at the outer corner of the L, halfway across its width. */
static int make_bracket(const char *dir)
{
	static struct profile p;
	memset(&p, 0, sizeof p);
	int a = add_v(&p, 0, 0), b = add_v(&p, 60, 0), c = add_v(&p, 60, 8), d = add_v(&p, 8, 8),
	    e = add_v(&p, 8, 45), f = add_v(&p, 0, 45);
	add_t(&p, a, b, c);
	add_t(&p, a, c, d);
	add_t(&p, a, d, e);
	add_t(&p, a, e, f);
	/* (u, v, w) -> (x, y, z) = (u, -w, v): a proper rotation */
	static const double axes[9] = { 1, 0, 0, 0, 0, -1, 0, 1, 0 }, off[3] = { 0, 0, 0 };
	cl_mesh m;
	int rc = extrude(&p, -20, 20, axes, off, &m);
	if (rc < 0)
		return rc;
	rc = finish(dir, "bracket", &m, (60.0 * 8 + 8.0 * 37) * 40.0);
	cl_mesh_finish(&m);
	return rc;
}

/* pin: a cylinder of 16 mm diameter, 50 mm long, with a flat 3 mm deep along its whole length; origin on the
 * axis at mid-length, x along the axis, z the flat's outward normal (the flat is the plane z = 5). */
static int make_pin(const char *dir)
{
	static struct profile p;
	memset(&p, 0, sizeof p);
	const double r = 8.0, h = 5.0;
	const int n = 128; /* facets of the full circle: chord error r (1 - cos(pi / n)) = 2.4 um */
	double a1 = asin(h / r), a2 = M_PI - a1; /* the flat's ends */
	int centre = add_v(&p, 0, 0), prev = add_v(&p, r * cos(a2), r * sin(a2)), first = prev;
	double span = 2 * M_PI - (a2 - a1);
	int steps = (int)ceil(span / (2 * M_PI / n));
	for (int i = 1; i <= steps; i++) {
		double a = a2 + span * i / steps;
		int q = add_v(&p, r * cos(a), r * sin(a));
		add_t(&p, centre, prev, q);
		prev = q;
	}
	add_t(&p, centre, prev, first); /* the flat */
	/* (u, v, w) -> (x, y, z) = (w, u, v): cyclic, proper */
	static const double axes[9] = { 0, 0, 1, 1, 0, 0, 0, 1, 0 }, off[3] = { 0, 0, 0 };
	cl_mesh m;
	int rc = extrude(&p, -25, 25, axes, off, &m);
	if (rc < 0)
		return rc;
	double seg = r * r * (a2 - a1 - sin(a2 - a1)) / 2; /* circular segment cut off by the flat */
	rc = finish(dir, "pin", &m, (M_PI * r * r - seg) * 50.0);
	cl_mesh_finish(&m);
	return rc;
}

int main(int argc, char **argv)
{
	const char *dir = argc > 1 ? argv[1] : "config/models";
	if (argc > 2 || (argc == 2 && (!strcmp(argv[1], "-h") || !strcmp(argv[1], "--help")))) {
		printf("usage: mkmodels [OUTDIR]   writes plate.stl, bracket.stl, pin.stl (default config/models)\n");
		return argc > 2 ? 2 : 0;
	}
	if (make_plate(dir) < 0 || make_bracket(dir) < 0 || make_pin(dir) < 0) {
		fprintf(stderr, "mkmodels: %s\n", cl_err_msg());
		return 1;
	}
	return 0;
}
