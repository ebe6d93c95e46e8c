#include "clampless/scene.h"

#include "clampless/error.h"
#include "clampless/log.h"
#include "clampless/recipe.h"

#include <errno.h>
#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define FACE_ANGLE_DEG 1.0  /* mesh faces this close in normal form one candidate resting face */
#define CONTACT_TOL 0.05    /* mm: a vertex this close to the supporting plane touches it */
#define MIN_MARGIN 0.5      /* mm: a centre of mass closer than this to the contact edge tips over */
#define MIN_CONTACT_AREA 1.0 /* mm^2 */
#define PLACE_TRIES 4000

/* ---- small vector helpers ---- */

static double dot3(const double a[3], const double b[3])
{
	return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

static void cross3(const double a[3], const double b[3], double out[3])
{
	double x = a[1] * b[2] - a[2] * b[1], y = a[2] * b[0] - a[0] * b[2], z = a[0] * b[1] - a[1] * b[0];
	out[0] = x;
	out[1] = y;
	out[2] = z;
}

static double norm3(const double a[3])
{
	return sqrt(dot3(a, a));
}

static void vert(const cl_mesh *m, uint32_t i, double out[3])
{
	out[0] = m->vertices[3 * (size_t)i];
	out[1] = m->vertices[3 * (size_t)i + 1];
	out[2] = m->vertices[3 * (size_t)i + 2];
}

/* ---- random numbers: splitmix64, so a seed gives the same scene on every machine ---- */

static uint64_t rng_next(uint64_t *s)
{
	uint64_t z = (*s += 0x9E3779B97F4A7C15ull);
	z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
	z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
	return z ^ (z >> 31);
}

static double rng_unit(uint64_t *s)
{
	return (double)(rng_next(s) >> 11) * (1.0 / 9007199254740992.0);
}

/* ---- 2D convex hull (Andrew's monotone chain), counter-clockwise, no collinear points ---- */

static int cmp_pt(const void *a, const void *b)
{
	const double *p = a, *q = b;
	if (p[0] != q[0])
		return p[0] < q[0] ? -1 : 1;
	return (p[1] > q[1]) - (p[1] < q[1]);
}

static double turn(const double *o, const double *a, const double *b)
{
	return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
}

/* pts: n xy pairs, sorted in place; hull: room for 2 n + 1 pairs. Returns the hull's vertex count. */
static int hull2d(double *pts, int n, double *hull)
{
	if (n < 3) {
		memcpy(hull, pts, 2 * sizeof(double) * (size_t)n);
		return n;
	}
	qsort(pts, (size_t)n, 2 * sizeof(double), cmp_pt);
	int k = 0;
	for (int i = 0; i < n; i++) {
		while (k >= 2 && turn(hull + 2 * (k - 2), hull + 2 * (k - 1), pts + 2 * i) <= 1e-12)
			k--;
		memcpy(hull + 2 * k++, pts + 2 * i, 2 * sizeof(double));
	}
	for (int i = n - 2, lo = k + 1; i >= 0; i--) {
		while (k >= lo && turn(hull + 2 * (k - 2), hull + 2 * (k - 1), pts + 2 * i) <= 1e-12)
			k--;
		memcpy(hull + 2 * k++, pts + 2 * i, 2 * sizeof(double));
	}
	return k - 1;
}

static double poly_area(const double *h, int n)
{
	double a = 0;
	for (int i = 0; i < n; i++) {
		const double *p = h + 2 * i, *q = h + 2 * ((i + 1) % n);
		a += p[0] * q[1] - q[0] * p[1];
	}
	return 0.5 * a;
}

/* Signed distance of point c to the edges of a CCW convex polygon: positive inside (the smallest). */
static double poly_margin(const double *h, int n, const double c[2], double *edge_dist)
{
	double m = INFINITY;
	for (int i = 0; i < n; i++) {
		const double *p = h + 2 * i, *q = h + 2 * ((i + 1) % n);
		double ex = q[0] - p[0], ey = q[1] - p[1], len = hypot(ex, ey);
		if (len <= 0)
			continue;
		double d = (ex * (c[1] - p[1]) - ey * (c[0] - p[0])) / len;
		if (d < m)
			m = d;
	}
	if (edge_dist)
		*edge_dist = m;
	return m;
}

/* ---- mass properties and stable faces ---- */

static int mass_properties(cl_scene_model *md)
{
	const cl_mesh *m = &md->mesh;
	double vol = 0, c[3] = { 0, 0, 0 };
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		double a[3], b[3], d[3], bxd[3];
		vert(m, m->triangles[3 * t], a);
		vert(m, m->triangles[3 * t + 1], b);
		vert(m, m->triangles[3 * t + 2], d);
		cross3(b, d, bxd);
		double v = dot3(a, bxd) / 6.0; /* signed tetrahedron with the origin (divergence theorem) */
		vol += v;
		for (int k = 0; k < 3; k++)
			c[k] += v * (a[k] + b[k] + d[k]) / 4.0;
	}
	if (!(vol > 1e-9))
		return cl_errorf(-CL_EFORMAT,
				 "model %s: the mesh encloses no volume (%.3g mm^3): open, or its faces point inwards",
				 md->name, vol);
	md->volume = vol;
	for (int k = 0; k < 3; k++)
		md->com[k] = c[k] / vol;
	md->radius = 0;
	for (uint32_t i = 0; i < m->n_vertices; i++) {
		double p[3];
		vert(m, i, p);
		double d[3] = { p[0] - md->com[0], p[1] - md->com[1], p[2] - md->com[2] };
		md->radius = fmax(md->radius, norm3(d));
	}
	return 0;
}

static int cmp_stable(const void *a, const void *b)
{
	const cl_scene_stable *p = a, *q = b;
	return (p->weight < q->weight) - (p->weight > q->weight);
}

/* For each distinct face normal of the mesh: is the face on the supporting plane, and does the centre of mass
 * project inside the contact polygon? The weight is the potential energy needed to tip the part over its
 * nearest contact edge, sqrt(h^2 + d^2) - h: a flat plate lands flat far more often than on its rim. */
static int stable_faces(cl_scene_model *md)
{
	const cl_mesh *m = &md->mesh;
	uint32_t nt = m->n_triangles, nv = m->n_vertices;
	double *normals = malloc(sizeof(double) * 3 * nt);
	double *cl = malloc(sizeof(double) * 4 * nt); /* cluster: summed area-weighted normal, area */
	int *tri_cluster = malloc(sizeof(int) * nt);
	double *pts = malloc(sizeof(double) * 2 * nv), *hull = malloc(sizeof(double) * (4 * (size_t)nv + 2));
	int ncl = 0, ret = 0;
	if (!normals || !cl || !tri_cluster || !pts || !hull) {
		ret = cl_errorf(-ENOMEM, "model %s: out of memory", md->name);
		goto out;
	}
	const double cos_tol = cos(FACE_ANGLE_DEG * M_PI / 180.0);
	for (uint32_t t = 0; t < nt; t++) {
		double a[3], b[3], c[3], e1[3], e2[3], n[3];
		vert(m, m->triangles[3 * t], a);
		vert(m, m->triangles[3 * t + 1], b);
		vert(m, m->triangles[3 * t + 2], c);
		for (int k = 0; k < 3; k++) {
			e1[k] = b[k] - a[k];
			e2[k] = c[k] - a[k];
		}
		cross3(e1, e2, n);
		double len = norm3(n);
		tri_cluster[t] = -1;
		if (len < 1e-9)
			continue;
		for (int k = 0; k < 3; k++)
			normals[3 * t + k] = n[k] / len;
		int found = -1;
		for (int i = 0; i < ncl; i++) {
			double *q = cl + 4 * i, ql = norm3(q);
			if (dot3(q, normals + 3 * t) >= cos_tol * ql) {
				found = i;
				break;
			}
		}
		if (found < 0) {
			found = ncl++;
			memset(cl + 4 * found, 0, 4 * sizeof(double));
		}
		for (int k = 0; k < 3; k++)
			cl[4 * found + k] += 0.5 * n[k];
		cl[4 * found + 3] += 0.5 * len;
		tri_cluster[t] = found;
	}
	md->stable = calloc((size_t)(ncl ? ncl : 1), sizeof(cl_scene_stable));
	if (!md->stable) {
		ret = cl_errorf(-ENOMEM, "model %s: out of memory", md->name);
		goto out;
	}
	md->n_stable = 0;
	for (int i = 0; i < ncl; i++) {
		double n[3] = { cl[4 * i], cl[4 * i + 1], cl[4 * i + 2] }, ln = norm3(n);
		if (ln < 1e-12)
			continue;
		for (int k = 0; k < 3; k++)
			n[k] /= ln;
		/* supporting plane along n: the part rests with n pointing down */
		double h = -INFINITY;
		for (uint32_t v = 0; v < nv; v++) {
			double p[3];
			vert(m, v, p);
			h = fmax(h, dot3(p, n));
		}
		/* the face must lie on that plane, not inside the part (the inner face of an L) */
		int on_plane = 0;
		for (uint32_t t = 0; t < nt && !on_plane; t++) {
			if (tri_cluster[t] != i)
				continue;
			int ok = 1;
			for (int j = 0; j < 3; j++) {
				double p[3];
				vert(m, m->triangles[3 * t + j], p);
				ok &= dot3(p, n) >= h - CONTACT_TOL;
			}
			on_plane = ok;
		}
		if (!on_plane)
			continue;
		/* in-plane basis with (e1, e2, -n) right-handed, so S's z is -n */
		double e1[3], e2[3], mn[3] = { -n[0], -n[1], -n[2] };
		double ref[3] = { 1, 0, 0 };
		if (fabs(n[0]) > 0.9)
			ref[0] = 0, ref[1] = 1;
		cross3(ref, mn, e2);
		double l2 = norm3(e2);
		for (int k = 0; k < 3; k++)
			e2[k] /= l2;
		cross3(e2, mn, e1);
		int np = 0;
		for (uint32_t v = 0; v < nv; v++) {
			double p[3];
			vert(m, v, p);
			if (dot3(p, n) >= h - CONTACT_TOL) {
				pts[2 * np] = dot3(p, e1);
				pts[2 * np + 1] = dot3(p, e2);
				np++;
			}
		}
		int nh = hull2d(pts, np, hull);
		if (nh < 3)
			continue;
		double area = poly_area(hull, nh);
		double c2[2] = { dot3(md->com, e1), dot3(md->com, e2) };
		double margin = poly_margin(hull, nh, c2, NULL);
		if (area < MIN_CONTACT_AREA || margin < MIN_MARGIN)
			continue;
		cl_scene_stable *st = &md->stable[md->n_stable++];
		double H = h - dot3(md->com, n);
		for (int k = 0; k < 3; k++) {
			st->T_S_M.r[k] = e1[k];
			st->T_S_M.r[3 + k] = e2[k];
			st->T_S_M.r[6 + k] = mn[k];
		}
		st->T_S_M.t[0] = -c2[0];
		st->T_S_M.t[1] = -c2[1];
		st->T_S_M.t[2] = h;
		st->com_height = H;
		st->margin = margin;
		st->contact_area = area;
		st->weight = sqrt(H * H + margin * margin) - H;
	}
	if (!md->n_stable) {
		ret = cl_errorf(-CL_EFORMAT, "model %s: no stable resting face found (%d candidate faces)", md->name, ncl);
		goto out;
	}
	qsort(md->stable, (size_t)md->n_stable, sizeof(cl_scene_stable), cmp_stable);
out:
	free(normals);
	free(cl);
	free(tri_cluster);
	free(pts);
	free(hull);
	return ret;
}

/* ---- scene ---- */

int cl_scene_create(const double pallet_size[2], cl_scene **out)
{
	if (!pallet_size || !out)
		return cl_errorf(-CL_EINVAL, "cl_scene_create: NULL argument");
	if (!(pallet_size[0] > 0 && pallet_size[1] > 0 && isfinite(pallet_size[0]) && isfinite(pallet_size[1])))
		return cl_errorf(-CL_ERANGE, "cl_scene_create: pallet size %g x %g mm is not positive", pallet_size[0],
				 pallet_size[1]);
	cl_scene *s = calloc(1, sizeof *s);
	if (!s)
		return cl_errorf(-ENOMEM, "cl_scene_create: out of memory");
	s->pallet_size[0] = pallet_size[0];
	s->pallet_size[1] = pallet_size[1];
	s->pallet_thickness = 20.0;
	*out = s;
	return 0;
}

static void model_free(cl_scene_model *md)
{
	free(md->mesh.vertices);
	free(md->mesh.triangles);
	free(md->stable);
}

void cl_scene_destroy(cl_scene *s)
{
	if (!s)
		return;
	for (int i = 0; i < s->n_models; i++)
		model_free(&s->models[i]);
	free(s->models);
	free(s->parts);
	free(s);
}

int cl_scene_add_model(cl_scene *s, const char *name, const cl_mesh *mesh)
{
	if (!s || !name || !mesh)
		return cl_errorf(-CL_EINVAL, "cl_scene_add_model: NULL argument");
	if (!*name || strlen(name) >= CL_SCENE_NAME_MAX)
		return cl_errorf(-CL_EINVAL, "model name '%s' is empty or longer than %d characters", name,
				 CL_SCENE_NAME_MAX - 1);
	for (int i = 0; i < s->n_models; i++)
		if (!strcmp(s->models[i].name, name))
			return cl_errorf(-CL_EINVAL, "model name '%s' is already taken", name);
	if (!mesh->n_triangles || !mesh->n_vertices || !mesh->vertices || !mesh->triangles)
		return cl_errorf(-CL_EFORMAT, "model %s: the mesh has no triangles", name);
	for (size_t i = 0; i < 3 * (size_t)mesh->n_triangles; i++)
		if (mesh->triangles[i] >= mesh->n_vertices)
			return cl_errorf(-CL_EFORMAT, "model %s: triangle %zu uses vertex %u of %u", name, i / 3,
					 mesh->triangles[i], mesh->n_vertices);
	for (size_t i = 0; i < 3 * (size_t)mesh->n_vertices; i++)
		if (!isfinite(mesh->vertices[i]))
			return cl_errorf(-CL_EFORMAT, "model %s: vertex %zu is not finite", name, i / 3);
	if (s->n_models == s->cap_models) {
		int cap = s->cap_models ? 2 * s->cap_models : 4;
		cl_scene_model *nm = realloc(s->models, sizeof *nm * (size_t)cap);
		if (!nm)
			return cl_errorf(-ENOMEM, "model %s: out of memory", name);
		s->models = nm;
		s->cap_models = cap;
	}
	cl_scene_model *md = &s->models[s->n_models];
	memset(md, 0, sizeof *md);
	snprintf(md->name, sizeof md->name, "%s", name);
	md->mesh.n_vertices = mesh->n_vertices;
	md->mesh.n_triangles = mesh->n_triangles;
	md->mesh.vertices = malloc(3 * sizeof(float) * mesh->n_vertices);
	md->mesh.triangles = malloc(3 * sizeof(uint32_t) * mesh->n_triangles);
	int ret;
	if (!md->mesh.vertices || !md->mesh.triangles) {
		ret = cl_errorf(-ENOMEM, "model %s: out of memory", name);
		goto err;
	}
	memcpy(md->mesh.vertices, mesh->vertices, 3 * sizeof(float) * mesh->n_vertices);
	memcpy(md->mesh.triangles, mesh->triangles, 3 * sizeof(uint32_t) * mesh->n_triangles);
	if ((ret = mass_properties(md)) < 0 || (ret = stable_faces(md)) < 0)
		goto err;
	return s->n_models++;
err:
	model_free(md);
	return ret;
}

int cl_scene_load_model(cl_scene *s, const char *name, const char *path)
{
	if (!s || !path)
		return cl_errorf(-CL_EINVAL, "cl_scene_load_model: NULL argument");
	char base[CL_SCENE_NAME_MAX];
	if (!name) {
		const char *b = strrchr(path, '/');
		b = b ? b + 1 : path;
		size_t len = strcspn(b, ".");
		if (len >= sizeof base)
			return cl_errorf(-CL_EINVAL, "%s: file name too long for a model name", path);
		memcpy(base, b, len);
		base[len] = 0;
		name = base;
	}
	cl_mesh m;
	int r = cl_mesh_read(path, &m);
	if (r < 0)
		return r;
	r = cl_scene_add_model(s, name, &m);
	cl_mesh_finish(&m);
	if (r < 0 && !strstr(cl_err_msg(), path)) {
		char msg[512];
		snprintf(msg, sizeof msg, "%s", cl_err_msg());
		cl_errorf(r, "%s: %s", path, msg);
	}
	return r;
}

int cl_scene_load_recipe_models(cl_scene *s, const cl_recipe *r)
{
	if (!s || !r)
		return cl_errorf(-CL_EINVAL, "cl_scene_load_recipe_models: NULL argument");
	for (int i = 0; i < r->n_models; i++) {
		int rc = cl_scene_load_model(s, r->models[i].name, r->models[i].file);
		if (rc < 0)
			return rc;
	}
	return r->n_models;
}

int cl_scene_model_index(const cl_scene *s, const char *name)
{
	if (!s || !name)
		return cl_errorf(-CL_EINVAL, "cl_scene_model_index: NULL argument");
	for (int i = 0; i < s->n_models; i++)
		if (!strcmp(s->models[i].name, name))
			return i;
	return cl_errorf(-CL_ENOTFOUND, "no model called '%s' (%d loaded)", name, s->n_models);
}

int cl_scene_add_part(cl_scene *s, int model, const cl_tf *T_P_M)
{
	if (!s || !T_P_M)
		return cl_errorf(-CL_EINVAL, "cl_scene_add_part: NULL argument");
	if (model < 0 || model >= s->n_models)
		return cl_errorf(-CL_ERANGE, "cl_scene_add_part: model index %d out of range (%d models)", model,
				 s->n_models);
	if (s->n_parts == s->cap_parts) {
		int cap = s->cap_parts ? 2 * s->cap_parts : 8;
		cl_scene_part *np = realloc(s->parts, sizeof *np * (size_t)cap);
		if (!np)
			return cl_errorf(-ENOMEM, "cl_scene_add_part: out of memory");
		s->parts = np;
		s->cap_parts = cap;
	}
	s->parts[s->n_parts].model = model;
	s->parts[s->n_parts].T_P_M = *T_P_M;
	return s->n_parts++;
}

void cl_scene_clear_parts(cl_scene *s)
{
	if (s)
		s->n_parts = 0;
}

/* ---- footprints and placement ---- */

/* Convex hull of a model's vertices under T, seen from above; hull needs 2 (2 nv + 1) doubles. */
static int footprint(const cl_scene_model *md, const cl_tf *T, double *pts, double *hull)
{
	for (uint32_t v = 0; v < md->mesh.n_vertices; v++) {
		double p[3], q[3];
		vert(&md->mesh, v, p);
		cl_tf_apply(T, p, q);
		pts[2 * v] = q[0];
		pts[2 * v + 1] = q[1];
	}
	return hull2d(pts, (int)md->mesh.n_vertices, hull);
}

/* Separating axis test for two CCW convex polygons: separated by at least gap along some edge normal. */
static int polys_overlap(const double *a, int na, const double *b, int nb, double gap)
{
	for (int pass = 0; pass < 2; pass++) {
		const double *p = pass ? b : a, *q = pass ? a : b;
		int np = pass ? nb : na, nq = pass ? na : nb;
		for (int i = 0; i < np; i++) {
			const double *e0 = p + 2 * i, *e1 = p + 2 * ((i + 1) % np);
			double nx = e1[1] - e0[1], ny = -(e1[0] - e0[0]), l = hypot(nx, ny);
			if (l <= 0)
				continue;
			nx /= l;
			ny /= l; /* outward normal of a CCW polygon */
			double pmax = -INFINITY, qmin = INFINITY;
			for (int k = 0; k < np; k++)
				pmax = fmax(pmax, p[2 * k] * nx + p[2 * k + 1] * ny);
			for (int k = 0; k < nq; k++)
				qmin = fmin(qmin, q[2 * k] * nx + q[2 * k + 1] * ny);
			if (qmin - pmax >= gap)
				return 0;
		}
	}
	return 1;
}

int cl_scene_parts_overlap(const cl_scene *s, int a, int b, double clearance_mm)
{
	if (!s || a < 0 || b < 0 || a >= s->n_parts || b >= s->n_parts)
		return cl_errorf(-CL_EINVAL, "cl_scene_parts_overlap: bad part index");
	const cl_scene_model *ma = &s->models[s->parts[a].model], *mb = &s->models[s->parts[b].model];
	size_t na = ma->mesh.n_vertices, nb = mb->mesh.n_vertices;
	double *buf = malloc(sizeof(double) * (2 * na + 2 * (2 * na + 1) + 2 * nb + 2 * (2 * nb + 1)));
	if (!buf)
		return cl_errorf(-ENOMEM, "cl_scene_parts_overlap: out of memory");
	double *pa = buf, *ha = pa + 2 * na, *pb = ha + 2 * (2 * na + 1), *hb = pb + 2 * nb;
	int ka = footprint(ma, &s->parts[a].T_P_M, pa, ha);
	int kb = footprint(mb, &s->parts[b].T_P_M, pb, hb);
	int r = polys_overlap(ha, ka, hb, kb, clearance_mm);
	free(buf);
	return r;
}

struct placed {
	double *hull;
	int n;
	double lo[2], hi[2];
};

int cl_scene_place_random(cl_scene *s, const int *models, int n, uint64_t seed, double clearance_mm)
{
	if (!s || (n > 0 && !models) || n < 0 || !(clearance_mm >= 0))
		return cl_errorf(-CL_EINVAL, "cl_scene_place_random: bad argument");
	for (int i = 0; i < n; i++)
		if (models[i] < 0 || models[i] >= s->n_models)
			return cl_errorf(-CL_ERANGE, "cl_scene_place_random: part %d: model index %d out of range", i,
					 models[i]);
	int total = s->n_parts + n, ret = n;
	struct placed *pl = calloc((size_t)(total ? total : 1), sizeof *pl);
	if (!pl)
		return cl_errorf(-ENOMEM, "cl_scene_place_random: out of memory");
	size_t maxv = 0;
	for (int i = 0; i < s->n_models; i++)
		maxv = s->models[i].mesh.n_vertices > maxv ? s->models[i].mesh.n_vertices : maxv;
	double *pts = malloc(sizeof(double) * 2 * maxv);
	if (!pts) {
		free(pl);
		return cl_errorf(-ENOMEM, "cl_scene_place_random: out of memory");
	}
	int np = 0;
	/* the parts already on the pallet are obstacles too */
	for (int i = 0; i < s->n_parts; i++, np++) {
		const cl_scene_model *md = &s->models[s->parts[i].model];
		pl[np].hull = malloc(sizeof(double) * 2 * (2 * md->mesh.n_vertices + 1));
		if (!pl[np].hull) {
			ret = cl_errorf(-ENOMEM, "cl_scene_place_random: out of memory");
			goto out;
		}
		pl[np].n = footprint(md, &s->parts[i].T_P_M, pts, pl[np].hull);
	}
	for (int i = 0; i < np; i++) {
		pl[i].lo[0] = pl[i].lo[1] = INFINITY;
		pl[i].hi[0] = pl[i].hi[1] = -INFINITY;
		for (int k = 0; k < pl[i].n; k++)
			for (int c = 0; c < 2; c++) {
				pl[i].lo[c] = fmin(pl[i].lo[c], pl[i].hull[2 * k + c]);
				pl[i].hi[c] = fmax(pl[i].hi[c], pl[i].hull[2 * k + c]);
			}
	}
	uint64_t rng = seed;
	for (int i = 0; i < n; i++) {
		const cl_scene_model *md = &s->models[models[i]];
		double *hull = malloc(sizeof(double) * 2 * (2 * md->mesh.n_vertices + 1));
		if (!hull) {
			ret = cl_errorf(-ENOMEM, "cl_scene_place_random: out of memory");
			goto out;
		}
		double wsum = 0;
		for (int k = 0; k < md->n_stable; k++)
			wsum += md->stable[k].weight;
		int placed = 0;
		for (int tr = 0; tr < PLACE_TRIES && !placed; tr++) {
			double w = rng_unit(&rng) * wsum;
			int k = 0;
			while (k < md->n_stable - 1 && w >= md->stable[k].weight) {
				w -= md->stable[k].weight;
				k++;
			}
			if (s->rest_upright) /* the face the part is drawn standing on, when it is a stable one */
				for (int u = 0; u < md->n_stable; u++)
					if (md->stable[u].T_S_M.r[8] > 0.999) {
						k = u;
						break;
					}
			double yaw = 2 * M_PI * rng_unit(&rng), z[3] = { 0, 0, 1 };
			cl_tf Rz = cl_tf_from_axis_angle(z, yaw, NULL);
			cl_tf T = cl_tf_mul(&Rz, &md->stable[k].T_S_M);
			int nh = footprint(md, &T, pts, hull);
			double lo[2] = { INFINITY, INFINITY }, hi[2] = { -INFINITY, -INFINITY };
			for (int v = 0; v < nh; v++)
				for (int c = 0; c < 2; c++) {
					lo[c] = fmin(lo[c], hull[2 * v + c]);
					hi[c] = fmax(hi[c], hull[2 * v + c]);
				}
			/* a translation range that keeps the footprint on the pallet */
			double span[2], off[2];
			int fits = 1;
			for (int c = 0; c < 2; c++) {
				span[c] = s->pallet_size[c] - 2 * clearance_mm - (hi[c] - lo[c]);
				fits &= span[c] > 0;
			}
			if (!fits)
				continue;
			for (int c = 0; c < 2; c++)
				off[c] = clearance_mm - lo[c] + span[c] * rng_unit(&rng);
			for (int v = 0; v < nh; v++) {
				hull[2 * v] += off[0];
				hull[2 * v + 1] += off[1];
			}
			for (int c = 0; c < 2; c++) {
				lo[c] += off[c];
				hi[c] += off[c];
			}
			int clash = 0;
			for (int j = 0; j < np && !clash; j++) {
				if (lo[0] > pl[j].hi[0] + clearance_mm || hi[0] < pl[j].lo[0] - clearance_mm ||
				    lo[1] > pl[j].hi[1] + clearance_mm || hi[1] < pl[j].lo[1] - clearance_mm)
					continue;
				clash = polys_overlap(hull, nh, pl[j].hull, pl[j].n, clearance_mm);
			}
			if (clash)
				continue;
			T.t[0] += off[0];
			T.t[1] += off[1];
			int r = cl_scene_add_part(s, models[i], &T);
			if (r < 0) {
				free(hull);
				ret = r;
				goto out;
			}
			pl[np].hull = hull;
			pl[np].n = nh;
			memcpy(pl[np].lo, lo, sizeof lo);
			memcpy(pl[np].hi, hi, sizeof hi);
			np++;
			placed = 1;
		}
		if (!placed) {
			free(hull);
			ret = cl_errorf(-CL_EFULL, "scene: part %d (%s) found no free place on the %gx%g mm pallet after %d tries",
					i, md->name, s->pallet_size[0], s->pallet_size[1], PLACE_TRIES);
			goto out;
		}
	}
out:
	for (int i = 0; i < np; i++)
		free(pl[i].hull);
	free(pl);
	free(pts);
	return ret;
}

/* ---- JSON ---- */

static int parse_root(cl_scene *s, json_t *root, const char *name)
{
	if (!json_is_object(root))
		return cl_errorf(-CL_EFORMAT, "%s: the top level must be an object {\"parts\": [...]}", name);
	json_t *parts = json_object_get(root, "parts");
	if (!parts)
		return cl_errorf(-CL_EFORMAT, "%s: missing key \"parts\"", name);
	if (!json_is_array(parts))
		return cl_errorf(-CL_EFORMAT, "%s: \"parts\" must be an array", name);
	int first = s->n_parts;
	size_t i;
	json_t *p;
	json_array_foreach(parts, i, p) {
		int ret;
		if (!json_is_object(p)) {
			ret = cl_errorf(-CL_EFORMAT, "%s: parts[%zu]: expected an object", name, i);
			goto err;
		}
		const char *key;
		json_t *val;
		json_object_foreach(p, key, val) {
			if (strcmp(key, "model") && strcmp(key, "T_P_M")) {
				ret = cl_errorf(-CL_EFORMAT, "%s: parts[%zu]: unknown key \"%s\" (expected model, T_P_M)",
						name, i, key);
				goto err;
			}
		}
		json_t *jm = json_object_get(p, "model"), *jt = json_object_get(p, "T_P_M");
		if (!json_is_string(jm)) {
			ret = cl_errorf(-CL_EFORMAT, "%s: parts[%zu].model: %s", name, i,
					jm ? "expected a string" : "missing");
			goto err;
		}
		int model = -1;
		for (int k = 0; k < s->n_models; k++)
			if (!strcmp(s->models[k].name, json_string_value(jm)))
				model = k;
		if (model < 0) {
			ret = cl_errorf(-CL_ENOTFOUND, "%s: parts[%zu].model: no model called '%s' is loaded", name, i,
					json_string_value(jm));
			goto err;
		}
		if (!json_is_array(jt) || json_array_size(jt) != 16) {
			ret = cl_errorf(-CL_EFORMAT, "%s: parts[%zu].T_P_M: %s", name, i,
					!jt ? "missing" : "expected an array of 16 numbers, row-major");
			goto err;
		}
		double m[16];
		for (size_t k = 0; k < 16; k++) {
			json_t *e = json_array_get(jt, k);
			if (!json_is_number(e)) {
				ret = cl_errorf(-CL_EFORMAT, "%s: parts[%zu].T_P_M[%zu]: expected a number", name, i, k);
				goto err;
			}
			m[k] = json_number_value(e);
		}
		char what[128];
		snprintf(what, sizeof what, "%s: parts[%zu].T_P_M", name, i);
		cl_tf T;
		if ((ret = cl_tf_from_m16(m, what, &T)) < 0)
			goto err;
		if ((ret = cl_scene_add_part(s, model, &T)) < 0)
			goto err;
		continue;
err:
		s->n_parts = first; /* all or nothing */
		return ret;
	}
	return (int)json_array_size(parts);
}

int cl_scene_parse_json(cl_scene *s, const char *text, const char *name)
{
	if (!s || !text)
		return cl_errorf(-CL_EINVAL, "cl_scene_parse_json: NULL argument");
	const char *nm = name ? name : "scene";
	json_error_t e;
	json_t *root = json_loads(text, 0, &e);
	if (!root)
		return cl_errorf(-CL_EFORMAT, "%s:%d: %s", nm, e.line, e.text);
	int r = parse_root(s, root, nm);
	json_decref(root);
	return r;
}

int cl_scene_read_json(cl_scene *s, const char *path)
{
	if (!s || !path)
		return cl_errorf(-CL_EINVAL, "cl_scene_read_json: NULL argument");
	json_error_t e;
	json_t *root = json_load_file(path, 0, &e);
	if (!root) {
		FILE *f = fopen(path, "rb");
		if (!f)
			return cl_errorf(-errno, "%s: %s", path, strerror(errno));
		fclose(f);
		return cl_errorf(-CL_EFORMAT, "%s:%d: %s", path, e.line, e.text);
	}
	int r = parse_root(s, root, path);
	json_decref(root);
	return r;
}

char *cl_scene_to_json(const cl_scene *s)
{
	if (!s)
		return NULL;
	/* one part a line, numbers with 17 significant digits so a round trip is exact */
	size_t cap = 64 + (size_t)s->n_parts * (CL_SCENE_NAME_MAX + 16 * 26 + 40), len = 0;
	char *buf = malloc(cap);
	if (!buf)
		return NULL;
	len += (size_t)snprintf(buf + len, cap - len, "{\"parts\": [");
	for (int i = 0; i < s->n_parts; i++) {
		double m[16];
		cl_tf_to_m16(&s->parts[i].T_P_M, m);
		len += (size_t)snprintf(buf + len, cap - len, "%s\n  {\"model\": \"%s\", \"T_P_M\": [", i ? "," : "",
					s->models[s->parts[i].model].name);
		for (int k = 0; k < 16; k++)
			len += (size_t)snprintf(buf + len, cap - len, "%s%.17g", k ? ", " : "", m[k] == 0 ? 0.0 : m[k]);
		len += (size_t)snprintf(buf + len, cap - len, "]}");
	}
	snprintf(buf + len, cap - len, "%s]}\n", s->n_parts ? "\n" : "");
	return buf;
}

int cl_scene_write_json(const cl_scene *s, const char *path)
{
	if (!s || !path)
		return cl_errorf(-CL_EINVAL, "cl_scene_write_json: NULL argument");
	char *txt = cl_scene_to_json(s);
	if (!txt)
		return cl_errorf(-ENOMEM, "%s: out of memory", path);
	char tmp[4096];
	snprintf(tmp, sizeof tmp, "%s.tmp", path);
	FILE *f = fopen(tmp, "w");
	if (!f) {
		int e = errno;
		free(txt);
		return cl_errorf(-e, "%s: %s", tmp, strerror(e));
	}
	int ok = fputs(txt, f) >= 0;
	ok &= fclose(f) == 0;
	free(txt);
	/* written beside and renamed, so a reader never sees half a truth file */
	if (!ok || rename(tmp, path) < 0) {
		int e = errno ? errno : EIO;
		unlink(tmp);
		return cl_errorf(-e, "%s: write failed: %s", path, strerror(e));
	}
	return 0;
}

/* ---- triangles for the renderer ---- */

int cl_scene_triangles(const cl_scene *s, int with_pallet, float **tris, int32_t **owner, uint32_t *n)
{
	if (!s || !tris || !owner || !n)
		return cl_errorf(-CL_EINVAL, "cl_scene_triangles: NULL argument");
	size_t total = with_pallet ? 12 : 0;
	for (int i = 0; i < s->n_parts; i++)
		total += s->models[s->parts[i].model].mesh.n_triangles;
	float *t = malloc(9 * sizeof(float) * (total ? total : 1));
	int32_t *o = malloc(sizeof(int32_t) * (total ? total : 1));
	if (!t || !o) {
		free(t);
		free(o);
		return cl_errorf(-ENOMEM, "cl_scene_triangles: out of memory for %zu triangles", total);
	}
	size_t k = 0;
	if (with_pallet) {
		double X = s->pallet_size[0], Y = s->pallet_size[1], Z = -s->pallet_thickness;
		/* 8 corners; faces counter-clockwise seen from outside */
		double c[8][3] = { { 0, 0, Z }, { X, 0, Z }, { X, Y, Z }, { 0, Y, Z },
				   { 0, 0, 0 }, { X, 0, 0 }, { X, Y, 0 }, { 0, Y, 0 } };
		static const int f[12][3] = { { 4, 5, 6 }, { 4, 6, 7 }, { 0, 2, 1 }, { 0, 3, 2 },
					      { 0, 1, 5 }, { 0, 5, 4 }, { 1, 2, 6 }, { 1, 6, 5 },
					      { 2, 3, 7 }, { 2, 7, 6 }, { 3, 0, 4 }, { 3, 4, 7 } };
		for (int i = 0; i < 12; i++, k++) {
			for (int v = 0; v < 3; v++)
				for (int a = 0; a < 3; a++)
					t[9 * k + 3 * v + a] = (float)c[f[i][v]][a];
			o[k] = -1;
		}
	}
	for (int i = 0; i < s->n_parts; i++) {
		const cl_mesh *m = &s->models[s->parts[i].model].mesh;
		for (uint32_t j = 0; j < m->n_triangles; j++, k++) {
			for (int v = 0; v < 3; v++) {
				double p[3], q[3];
				vert(m, m->triangles[3 * j + v], p);
				cl_tf_apply(&s->parts[i].T_P_M, p, q);
				for (int a = 0; a < 3; a++)
					t[9 * k + 3 * v + a] = (float)q[a];
			}
			o[k] = i;
		}
	}
	*tris = t;
	*owner = o;
	*n = (uint32_t)total;
	return 0;
}
