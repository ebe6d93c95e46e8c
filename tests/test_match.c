/* The matcher on synthetic scans with known truth: parts made in code (extrusions, boxes, a cylinder), scanned
 * by an orthographic z-buffer along a slightly tilted view (so two side walls are seen), with noise, holes,
 * outliers, occlusion strips; poses, counts, symmetry, ambiguity and bad input checked. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/match.h"
#include "clampless/mesh.h"
#include "clampless/pose.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define DEG (M_PI / 180)

/* ---- meshes made in code ---- */

static int mesh_alloc(cl_mesh *m, uint32_t nv, uint32_t nt)
{
	memset(m, 0, sizeof *m);
	m->vertices = calloc(3 * (size_t)nv, sizeof(float));
	m->triangles = calloc(3 * (size_t)nt, sizeof(uint32_t));
	m->n_vertices = nv;
	m->n_triangles = nt;
	return m->vertices && m->triangles ? 0 : -1;
}

static void mesh_free(cl_mesh *m)
{
	free(m->vertices);
	free(m->triangles);
	memset(m, 0, sizeof *m);
}

static double cross2(const double *a, const double *b, const double *c)
{
	return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
}

/* Extrude a simple counter-clockwise polygon (n points, xy) from z = 0 to z = h; caps by ear clipping. */
static void mesh_extrude(cl_mesh *m, const double (*poly)[2], int n, double h)
{
	assert_int_equal(mesh_alloc(m, 2 * n, 2 * (n - 2) + 2 * n), 0);
	for (int i = 0; i < n; i++) {
		m->vertices[3 * i] = (float)poly[i][0];
		m->vertices[3 * i + 1] = (float)poly[i][1];
		m->vertices[3 * i + 2] = 0;
		m->vertices[3 * (n + i)] = (float)poly[i][0];
		m->vertices[3 * (n + i) + 1] = (float)poly[i][1];
		m->vertices[3 * (n + i) + 2] = (float)h;
	}
	int idx[64], k = n, t = 0;
	for (int i = 0; i < n; i++)
		idx[i] = i;
	while (k > 3) {
		int found = 0;
		for (int i = 0; i < k && !found; i++) {
			int a = idx[(i + k - 1) % k], b = idx[i], c = idx[(i + 1) % k];
			if (cross2(poly[a], poly[b], poly[c]) <= 1e-12)
				continue;
			int inside = 0;
			for (int j = 0; j < k; j++) {
				int p = idx[j];
				if (p == a || p == b || p == c)
					continue;
				if (cross2(poly[a], poly[b], poly[p]) >= 0 && cross2(poly[b], poly[c], poly[p]) >= 0 &&
				    cross2(poly[c], poly[a], poly[p]) >= 0)
					inside = 1;
			}
			if (inside)
				continue;
			/* top cap counter-clockwise seen from above, bottom reversed */
			uint32_t *tt = &m->triangles[3 * t++];
			tt[0] = n + a, tt[1] = n + b, tt[2] = n + c;
			tt = &m->triangles[3 * t++];
			tt[0] = c, tt[1] = b, tt[2] = a;
			for (int j = i; j < k - 1; j++)
				idx[j] = idx[j + 1];
			k--;
			found = 1;
		}
		assert_true(found);
	}
	uint32_t *tt = &m->triangles[3 * t++];
	tt[0] = n + idx[0], tt[1] = n + idx[1], tt[2] = n + idx[2];
	tt = &m->triangles[3 * t++];
	tt[0] = idx[2], tt[1] = idx[1], tt[2] = idx[0];
	for (int i = 0; i < n; i++) {
		int j = (i + 1) % n;
		tt = &m->triangles[3 * t++];
		tt[0] = i, tt[1] = j, tt[2] = n + j;
		tt = &m->triangles[3 * t++];
		tt[0] = i, tt[1] = n + j, tt[2] = n + i;
	}
	m->n_triangles = t;
}

static void mesh_apply(cl_mesh *m, const cl_tf *T)
{
	for (uint32_t i = 0; i < m->n_vertices; i++) {
		double p[3] = { m->vertices[3 * i], m->vertices[3 * i + 1], m->vertices[3 * i + 2] }, q[3];
		cl_tf_apply(T, p, q);
		for (int d = 0; d < 3; d++)
			m->vertices[3 * i + d] = (float)q[d];
	}
}

/* An L bracket: legs 60 and 40 mm, 12 mm thick, 25 mm wide (extruded), no symmetry. */
static void mesh_bracket(cl_mesh *m)
{
	const double L[6][2] = { { 0, 0 }, { 60, 0 }, { 60, 12 }, { 12, 12 }, { 12, 40 }, { 0, 40 } };
	mesh_extrude(m, L, 6, 25);
}

/* A box centred on its origin in x, y, from z = 0 (2-fold about z when sx != sy, 4-fold about x/y flips). */
static void mesh_box(cl_mesh *m, double sx, double sy, double sz)
{
	const double P[4][2] = { { -sx / 2, -sy / 2 }, { sx / 2, -sy / 2 }, { sx / 2, sy / 2 }, { -sx / 2, sy / 2 } };
	mesh_extrude(m, P, 4, sz);
}

/* A step block (T-ish outline): asymmetric in the top view. */
static void mesh_step(cl_mesh *m)
{
	const double P[8][2] = { { 0, 0 }, { 50, 0 }, { 50, 15 }, { 35, 15 }, { 35, 30 }, { 15, 30 }, { 15, 15 }, { 0, 15 } };
	mesh_extrude(m, P, 8, 10);
}

/* An n-gon prism (a cylinder) of radius r, height h, about z through the origin. */
static void mesh_cylinder(cl_mesh *m, double r, double h, int n)
{
	double P[64][2];
	for (int i = 0; i < n; i++) {
		P[i][0] = r * cos(2 * M_PI * i / n);
		P[i][1] = r * sin(2 * M_PI * i / n);
	}
	mesh_extrude(m, (const double(*)[2])P, n, h);
}

/* A UV sphere of radius r centred at (0, 0, r). */
static void mesh_sphere(cl_mesh *m, double r, int nu, int nv)
{
	assert_int_equal(mesh_alloc(m, nu * (nv - 1) + 2, 2 * nu * (nv - 1)), 0);
	uint32_t k = 0, t = 0;
	for (int j = 1; j < nv; j++)
		for (int i = 0; i < nu; i++) {
			double th = M_PI * j / nv, ph = 2 * M_PI * i / nu;
			m->vertices[3 * k] = (float)(r * sin(th) * cos(ph));
			m->vertices[3 * k + 1] = (float)(r * sin(th) * sin(ph));
			m->vertices[3 * k + 2] = (float)(r + r * cos(th));
			k++;
		}
	uint32_t top = k++, bot = k++;
	m->vertices[3 * top + 2] = (float)(2 * r);
	m->vertices[3 * bot + 2] = 0;
	for (int i = 0; i < nu; i++) {
		int i2 = (i + 1) % nu;
		uint32_t *tt = &m->triangles[3 * t++];
		tt[0] = top, tt[1] = i, tt[2] = i2;
		for (int j = 0; j < nv - 2; j++) {
			uint32_t a = j * nu + i, b = j * nu + i2, c = (j + 1) * nu + i, d = (j + 1) * nu + i2;
			tt = &m->triangles[3 * t++];
			tt[0] = a, tt[1] = c, tt[2] = d;
			tt = &m->triangles[3 * t++];
			tt[0] = a, tt[1] = d, tt[2] = b;
		}
		tt = &m->triangles[3 * t++];
		tt[0] = bot, tt[1] = (nv - 2) * nu + i2, tt[2] = (nv - 2) * nu + i;
	}
	m->n_triangles = t;
}

/* ---- the scan simulator ---- */

typedef struct part {
	const cl_mesh *mesh;
	cl_tf T_P_M;
} part;

static uint64_t rng_state;
static double urand(void)
{
	rng_state ^= rng_state << 13;
	rng_state ^= rng_state >> 7;
	rng_state ^= rng_state << 17;
	return (double)(rng_state >> 11) / 9007199254740992.0;
}
static double grand(void)
{
	double u = urand() + 1e-300, v = urand();
	return sqrt(-2 * log(u)) * cos(2 * M_PI * v);
}

typedef struct scan_opts {
	double pitch;       /* mm between rays */
	double tilt_deg;    /* view tilt from vertical, towards +x+y */
	double noise;       /* sigma, mm */
	double outliers;    /* fraction of extra random points */
	double hole_frac;   /* fraction of points dropped in random discs */
	double cut_x0, cut_x1; /* drop points with cut_x0 < x < cut_x1 (occlusion strip) when cut_x1 > cut_x0 */
} scan_opts;

/* Rasterise the parts and the pallet (z = 0, around the parts) along the view direction; one point per ray. */
static void scan(const part *parts, int np, const scan_opts *o, cl_cloud *out)
{
	double t = o->tilt_deg * DEG;
	double d[3] = { sin(t) * M_SQRT1_2, sin(t) * M_SQRT1_2, -cos(t) };
	double e1[3] = { M_SQRT1_2, -M_SQRT1_2, 0 }, e2[3];
	e2[0] = d[1] * e1[2] - d[2] * e1[1];
	e2[1] = d[2] * e1[0] - d[0] * e1[2];
	e2[2] = d[0] * e1[1] - d[1] * e1[0];
	/* triangles in P */
	size_t nt = 2;
	for (int i = 0; i < np; i++)
		nt += parts[i].mesh->n_triangles;
	double (*tri)[9] = malloc(nt * sizeof *tri);
	double lo[3] = { 1e9, 1e9, 1e9 }, hi[3] = { -1e9, -1e9, -1e9 };
	size_t k = 0;
	for (int i = 0; i < np; i++) {
		const cl_mesh *m = parts[i].mesh;
		for (uint32_t j = 0; j < m->n_triangles; j++, k++)
			for (int v = 0; v < 3; v++) {
				uint32_t vi = m->triangles[3 * j + v];
				double p[3] = { m->vertices[3 * vi], m->vertices[3 * vi + 1], m->vertices[3 * vi + 2] };
				cl_tf_apply(&parts[i].T_P_M, p, &tri[k][3 * v]);
				for (int a = 0; a < 3; a++) {
					lo[a] = fmin(lo[a], tri[k][3 * v + a]);
					hi[a] = fmax(hi[a], tri[k][3 * v + a]);
				}
			}
	}
	double x0 = lo[0] - 15, y0 = lo[1] - 15, x1 = hi[0] + 15, y1 = hi[1] + 15;
	double pal[4][3] = { { x0, y0, 0 }, { x1, y0, 0 }, { x1, y1, 0 }, { x0, y1, 0 } };
	for (int a = 0; a < 3; a++) {
		tri[k][a] = pal[0][a], tri[k][3 + a] = pal[1][a], tri[k][6 + a] = pal[2][a];
		tri[k + 1][a] = pal[0][a], tri[k + 1][3 + a] = pal[2][a], tri[k + 1][6 + a] = pal[3][a];
	}
	/* image plane bounds */
	double u0 = 1e9, v0 = 1e9, u1 = -1e9, v1 = -1e9;
	for (size_t i = 0; i < nt; i++)
		for (int v = 0; v < 3; v++) {
			const double *p = &tri[i][3 * v];
			double u = p[0] * e1[0] + p[1] * e1[1] + p[2] * e1[2], w = p[0] * e2[0] + p[1] * e2[1] + p[2] * e2[2];
			u0 = fmin(u0, u), u1 = fmax(u1, u), v0 = fmin(v0, w), v1 = fmax(v1, w);
		}
	int W = (int)((u1 - u0) / o->pitch) + 2, H = (int)((v1 - v0) / o->pitch) + 2;
	double *zb = malloc((size_t)W * H * sizeof(double));
	for (size_t i = 0; i < (size_t)W * H; i++)
		zb[i] = INFINITY;
	for (size_t i = 0; i < nt; i++) {
		double U[3], V[3], D[3];
		for (int v = 0; v < 3; v++) {
			const double *p = &tri[i][3 * v];
			U[v] = (p[0] * e1[0] + p[1] * e1[1] + p[2] * e1[2] - u0) / o->pitch;
			V[v] = (p[0] * e2[0] + p[1] * e2[1] + p[2] * e2[2] - v0) / o->pitch;
			D[v] = p[0] * d[0] + p[1] * d[1] + p[2] * d[2];
		}
		double area = (U[1] - U[0]) * (V[2] - V[0]) - (U[2] - U[0]) * (V[1] - V[0]);
		if (fabs(area) < 1e-12)
			continue;
		int ia = (int)floor(fmin(U[0], fmin(U[1], U[2]))), ib = (int)ceil(fmax(U[0], fmax(U[1], U[2])));
		int ja = (int)floor(fmin(V[0], fmin(V[1], V[2]))), jb = (int)ceil(fmax(V[0], fmax(V[1], V[2])));
		for (int jj = ja < 0 ? 0 : ja; jj <= jb && jj < H; jj++)
			for (int ii = ia < 0 ? 0 : ia; ii <= ib && ii < W; ii++) {
				double pu = ii, pv = jj;
				double w0 = ((U[1] - pu) * (V[2] - pv) - (U[2] - pu) * (V[1] - pv)) / area;
				double w1 = ((U[2] - pu) * (V[0] - pv) - (U[0] - pu) * (V[2] - pv)) / area;
				double w2 = 1 - w0 - w1;
				if (w0 < 0 || w1 < 0 || w2 < 0)
					continue;
				double depth = w0 * D[0] + w1 * D[1] + w2 * D[2];
				double *z = &zb[(size_t)jj * W + ii];
				if (depth < *z)
					*z = depth;
			}
	}
	/* holes: random discs of 2 mm radius until hole_frac of the image is covered */
	int nholes = (int)(o->hole_frac * (W * o->pitch) * (H * o->pitch) / (M_PI * 4));
	assert_int_equal(cl_cloud_init(out, (size_t)W * H / 2 + 1024, false), 0);
	double hc[4096][2];
	if (nholes > 4096)
		nholes = 4096;
	for (int i = 0; i < nholes; i++) {
		hc[i][0] = urand() * W;
		hc[i][1] = urand() * H;
	}
	double hr = 2.0 / o->pitch;
	for (int jj = 0; jj < H; jj++)
		for (int ii = 0; ii < W; ii++) {
			double depth = zb[(size_t)jj * W + ii];
			if (!isfinite(depth))
				continue;
			int holed = 0;
			for (int h = 0; h < nholes && !holed; h++)
				holed = (ii - hc[h][0]) * (ii - hc[h][0]) + (jj - hc[h][1]) * (jj - hc[h][1]) < hr * hr;
			if (holed)
				continue;
			double u = u0 + ii * o->pitch, w = v0 + jj * o->pitch, p[3];
			for (int a = 0; a < 3; a++)
				p[a] = u * e1[a] + w * e2[a] + depth * d[a] + o->noise * grand();
			if (o->cut_x1 > o->cut_x0 && p[0] > o->cut_x0 && p[0] < o->cut_x1)
				continue;
			float f[3] = { (float)p[0], (float)p[1], (float)p[2] };
			assert_int_equal(cl_cloud_push(out, f, NULL), 0);
		}
	size_t nout = (size_t)(o->outliers * out->n);
	for (size_t i = 0; i < nout; i++) {
		float f[3] = { (float)(lo[0] + urand() * (hi[0] - lo[0])), (float)(lo[1] + urand() * (hi[1] - lo[1])),
			       (float)(urand() * (hi[2] + 20)) };
		assert_int_equal(cl_cloud_push(out, f, NULL), 0);
	}
	free(zb);
	free(tri);
}

static scan_opts default_scan(void)
{
	scan_opts o = { .pitch = 0.4, .tilt_deg = 20, .noise = 0.05 };
	return o;
}

/* A resting pose: the mesh's z = 0 face on the pallet, yaw, at (x, y). */
static cl_tf rest(double yaw_deg, double x, double y)
{
	double t[3] = { x, y, 0 };
	return cl_tf_from_rpy(0, 0, yaw_deg * DEG, t);
}

/* The detection of `model` nearest to truth, or NULL. */
static const cl_detection *find_det(const cl_match_result *r, int model, const cl_tf *truth)
{
	const cl_detection *best = NULL;
	double bd = 1e9;
	for (size_t i = 0; i < r->n_detections; i++) {
		if (r->detections[i].model != model)
			continue;
		double d = cl_tf_dist_between(&r->detections[i].T_P_M, truth);
		if (d < bd) {
			bd = d;
			best = &r->detections[i];
		}
	}
	return best;
}

static void expect_pose(const cl_match *m, const cl_match_result *r, int model, const cl_tf *truth, double tol_mm,
			double tol_deg)
{
	const cl_detection *d = find_det(r, model, truth);
	if (!d) {
		fail_msg("model %d not found at (%.1f, %.1f)", model, truth->t[0], truth->t[1]);
		return;
	}
	double ang, tr;
	assert_int_equal(cl_match_pose_error(m, model, &d->T_P_M, truth, &ang, &tr), 0);
	if (tr > tol_mm || ang > tol_deg * DEG)
		fail_msg("model %d at (%.1f, %.1f): error %.3f mm %.3f deg (tolerance %.2f mm %.2f deg)", model,
			 truth->t[0], truth->t[1], tr, ang / DEG, tol_mm, tol_deg);
	assert_false(d->ambiguous);
	assert_true(d->confidence > 0 && d->confidence <= 1);
	assert_true(d->rms_mm < 0.15);
}

/* ---- fixtures ---- */

typedef struct fixture {
	cl_mesh bracket, box, step, cyl, sphere, bigbox;
	cl_match *m;
	int i_bracket, i_box, i_step, i_cyl;
} fixture;

static int setup(void **state)
{
	fixture *f = calloc(1, sizeof *f);
	mesh_bracket(&f->bracket);
	mesh_box(&f->box, 50, 30, 15);
	mesh_step(&f->step);
	mesh_cylinder(&f->cyl, 15, 30, 48);
	mesh_sphere(&f->sphere, 18, 32, 16);
	mesh_box(&f->bigbox, 45, 45, 22);
	cl_match_params p;
	cl_match_params_default(&p);
	assert_int_equal(cl_match_create(&p, &f->m), 0);
	double store[64][9];
	cl_match_symmetry sym;
	f->i_bracket = cl_match_add_mesh(f->m, "bracket", &f->bracket, NULL);
	/* the box's origin is in the middle of its bottom face: its symmetry centre is 7.5 mm above */
	assert_int_equal(cl_match_symmetry_parse("z:2,flip@0,0,7.5", &sym, store), 0);
	f->i_box = cl_match_add_mesh(f->m, "box", &f->box, &sym);
	/* the step block's outline is mirror-symmetric about x = 25: turned over about that line it is itself */
	assert_int_equal(cl_match_symmetry_parse("y:2@25,0,5", &sym, store), 0);
	f->i_step = cl_match_add_mesh(f->m, "step", &f->step, &sym);
	assert_int_equal(cl_match_symmetry_parse("z:inf,flip@0,0,15", &sym, store), 0);
	f->i_cyl = cl_match_add_mesh(f->m, "cylinder", &f->cyl, &sym);
	assert_int_equal(f->i_bracket, 0);
	assert_int_equal(f->i_box, 1);
	assert_int_equal(f->i_step, 2);
	assert_int_equal(f->i_cyl, 3);
	*state = f;
	return 0;
}

static int teardown(void **state)
{
	fixture *f = *state;
	cl_match_destroy(f->m);
	mesh_free(&f->bracket);
	mesh_free(&f->box);
	mesh_free(&f->step);
	mesh_free(&f->cyl);
	mesh_free(&f->sphere);
	mesh_free(&f->bigbox);
	free(f);
	return 0;
}

static void run_scan(fixture *f, const part *parts, int np, const scan_opts *o, cl_match_result *r)
{
	cl_cloud c;
	scan(parts, np, o, &c);
	int rc = cl_match_run(f->m, &c, r);
	if (rc < 0)
		fail_msg("cl_match_run: %s", cl_err_msg());
	cl_cloud_finish(&c);
}

/* ---- tests ---- */

static void one_part_each_model(void **state)
{
	fixture *f = *state;
	rng_state = 12345;
	const cl_mesh *meshes[4] = { &f->bracket, &f->box, &f->step, &f->cyl };
	const double yaws[4] = { 33, -71, 140, 10 };
	for (int i = 0; i < 4; i++) {
		part pt = { meshes[i], rest(yaws[i], 100 + 7 * i, 80 - 3 * i) };
		scan_opts o = default_scan();
		cl_match_result r;
		run_scan(f, &pt, 1, &o, &r);
		if (r.n_detections != 1)
			fail_msg("model %d: %zu detections, %d unknown", i, r.n_detections, r.unknown_clusters);
		assert_int_equal(r.detections[0].model, i);
		expect_pose(f->m, &r, i, &pt.T_P_M, 0.1, 0.1);
		assert_int_equal(r.unknown_clusters, 0);
		cl_match_result_finish(&r);
	}
}

/* A finer voxel than the default (1 mm, Fig. 6's finest): the shipped plate, bracket and pin, each found where it
 * is. The models' height-map samples were once thinned to one a mm, which at a 1 mm voxel left holes in a
 * part's own top view (a plate turned 1.3 deg: bands of empty cells), so its outline cells looked continued by
 * the scan and the plate's fit was refused. */
static void fine_voxel_shipped_models(void **state)
{
	(void)state;
	rng_state = 4242;
	cl_match_params p;
	cl_match_params_default(&p);
	p.voxel_mm = 1;
	cl_match *m;
	assert_int_equal(cl_match_create(&p, &m), 0);
	const char *names[3] = { "plate", "bracket", "pin" }, *files[3] = { "config/models/plate.stl",
									  "config/models/bracket.stl",
									  "config/models/pin.stl" };
	for (int i = 0; i < 3; i++)
		if (cl_match_add_file(m, names[i], files[i], NULL) != i)
			fail_msg("%s", cl_err_msg());
	const double yaws[3] = { 1.26, 33, 140 };
	for (int i = 0; i < 3; i++) {
		cl_mesh mesh;
		if (cl_mesh_read(files[i], &mesh) < 0)
			fail_msg("%s", cl_err_msg());
		double lo[3], hi[3];
		assert_int_equal(cl_mesh_bbox(&mesh, lo, hi), 0);
		part pt = { &mesh, rest(yaws[i], 120, 110) };
		pt.T_P_M.t[2] = -lo[2]; /* on its z-min face */
		scan_opts o = default_scan();
		cl_cloud c;
		scan(&pt, 1, &o, &c);
		cl_match_result r;
		if (cl_match_run(m, &c, &r) < 0)
			fail_msg("cl_match_run: %s", cl_err_msg());
		cl_cloud_finish(&c);
		if (r.n_detections != 1 || r.detections[0].model != i)
			fail_msg("%s at a 1 mm voxel: %zu detections, %d unknown", names[i], r.n_detections, r.unknown_clusters);
		double ang, tr;
		assert_int_equal(cl_match_pose_error(m, i, &r.detections[0].T_P_M, &pt.T_P_M, &ang, &tr), 0);
		if (tr > 0.2)
			fail_msg("%s at a 1 mm voxel: error %.3f mm %.3f deg", names[i], tr, ang / DEG);
		cl_match_result_finish(&r);
		cl_mesh_finish(&mesh);
	}
	cl_match_destroy(m);
}

static void pallet_with_noise_holes_outliers(void **state)
{
	fixture *f = *state;
	rng_state = 777;
	part pts[5] = {
		{ &f->bracket, rest(15, 40, 40) },  { &f->box, rest(100, 150, 50) }, { &f->step, rest(-120, 60, 140) },
		{ &f->cyl, rest(0, 160, 140) },     { &f->bracket, rest(200, 260, 80) },
	};
	scan_opts o = default_scan();
	o.outliers = 0.05;
	o.hole_frac = 0.05;
	cl_match_result r;
	run_scan(f, pts, 5, &o, &r);
	if (r.n_detections != 5)
		fail_msg("%zu detections of 5, %d unknown", r.n_detections, r.unknown_clusters);
	const int models[5] = { 0, 1, 2, 3, 0 };
	for (int i = 0; i < 5; i++)
		expect_pose(f->m, &r, models[i], &pts[i].T_P_M, 0.2, 0.2);
	assert_int_equal(r.unknown_clusters, 0);
	/* the JSON names the models and holds 16 numbers a pose */
	char *js = cl_match_result_json(f->m, &r);
	assert_non_null(js);
	assert_non_null(strstr(js, "\"model\": \"bracket\""));
	assert_non_null(strstr(js, "\"unknown_clusters\": 0"));
	free(js);
	cl_match_result_finish(&r);
}

static void touching_parts(void **state)
{
	fixture *f = *state;
	rng_state = 99;
	/* two boxes side by side along x with no gap (offset 10 mm in y, so each shows an end wall), and a
	 * bracket whose short leg touches the second box's end */
	part pts[3] = { { &f->box, rest(0, 100, 100) }, { &f->box, rest(0, 150, 110) }, { &f->bracket, rest(90, 215, 100) } };
	scan_opts o = default_scan();
	cl_match_result r;
	run_scan(f, pts, 3, &o, &r);
	if (r.n_detections != 3)
		fail_msg("%zu detections of 3 (clusters %d, unknown %d)", r.n_detections, r.n_clusters, r.unknown_clusters);
	/* touching hides a wall of each box: their yaw rests on fewer edges, hence the wider tolerance */
	for (int i = 0; i < 3; i++)
		expect_pose(f->m, &r, i < 2 ? f->i_box : f->i_bracket, &pts[i].T_P_M, 0.3, 0.6);
	assert_int_equal(r.unknown_clusters, 0);
	cl_match_result_finish(&r);
}

static void split_by_occlusion(void **state)
{
	fixture *f = *state;
	rng_state = 5;
	part pt = { &f->bracket, rest(0, 100, 100) };
	scan_opts o = default_scan();
	o.cut_x0 = 125;
	o.cut_x1 = 131; /* a 6 mm strip across the long leg: two clusters */
	cl_match_result r;
	run_scan(f, &pt, 1, &o, &r);
	assert_true(r.n_clusters >= 2);
	assert_int_equal(r.n_detections, 1);
	expect_pose(f->m, &r, f->i_bracket, &pt.T_P_M, 0.2, 0.2);
	assert_int_equal(r.unknown_clusters, 0);
	/* the larger piece's detection explains the other: it is not fitted again, and the JSON says so */
	assert_int_equal(r.clusters_pieces, r.n_clusters - 1);
	char *js = cl_match_result_json(f->m, &r);
	char want[64];
	snprintf(want, sizeof want, "\"n_clusters\": %d, \"cluster_pieces\": %d", r.n_clusters, r.clusters_pieces);
	assert_non_null(js);
	assert_non_null(strstr(js, want));
	free(js);
	cl_match_result_finish(&r);
}

/* A box in the corner of the split bracket's L, 6 mm from its long leg, within the piece rule's 12 mm reach: the
 * bracket's detection does not explain the box's cluster, so the box is matched. */
static void part_beside_a_split_part(void **state)
{
	fixture *f = *state;
	rng_state = 6;
	part pts[2] = { { &f->bracket, rest(0, 100, 100) }, { &f->box, rest(90, 150, 143) } };
	scan_opts o = default_scan();
	o.cut_x0 = 125;
	o.cut_x1 = 131;
	cl_match_result r;
	run_scan(f, pts, 2, &o, &r);
	assert_int_equal(r.n_detections, 2);
	expect_pose(f->m, &r, f->i_bracket, &pts[0].T_P_M, 0.2, 0.2);
	expect_pose(f->m, &r, f->i_box, &pts[1].T_P_M, 0.2, 0.2);
	assert_int_equal(r.clusters_pieces, 1);
	assert_int_equal(r.unknown_clusters, 0);
	cl_match_result_finish(&r);
}

/* One part of cellsim's pallet in a clamplessd scan, cropped (tests/data/scan_*.ply), matched against the shipped
 * models: a single detection within tolerance of cellsim's truth (x, y, z, yaw). */
/* A matcher with the shipped models and symmetries: plate 0, bracket 1, pin 2 (config/recipes/demo.json). */
static cl_match *shipped_matcher(void)
{
	cl_match_params p;
	cl_match_params_default(&p);
	cl_match *m;
	assert_int_equal(cl_match_create(&p, &m), 0);
	double store[64][9];
	cl_match_symmetry sym;
	assert_int_equal(cl_match_symmetry_parse("z:2,flip", &sym, store), 0);
	if (cl_match_add_file(m, "plate", "config/models/plate.stl", &sym) < 0 ||
	    cl_match_add_file(m, "bracket", "config/models/bracket.stl", NULL) < 0)
		fail_msg("%s", cl_err_msg());
	assert_int_equal(cl_match_symmetry_parse("z:2", &sym, store), 0);
	if (cl_match_add_file(m, "pin", "config/models/pin.stl", &sym) < 0)
		fail_msg("%s", cl_err_msg());
	return m;
}

static void expect_one_from_scan(const char *ply, const char *model, const double truth_xyz_yaw[4], double tol_mm,
				 double tol_deg, int pieces)
{
	cl_match *m = shipped_matcher();
	int mi = !strcmp(model, "plate") ? 0 : !strcmp(model, "bracket") ? 1 : 2;
	cl_cloud c;
	if (cl_cloud_read_ply(ply, &c) < 0)
		fail_msg("%s", cl_err_msg());
	cl_match_result r;
	assert_int_equal(cl_match_run(m, &c, &r), 0);
	assert_true(r.n_clusters >= 2);
	assert_int_equal(r.n_detections, 1);
	assert_int_equal(r.detections[0].model, mi);
	cl_tf truth = rest(truth_xyz_yaw[3], truth_xyz_yaw[0], truth_xyz_yaw[1]);
	truth.t[2] = truth_xyz_yaw[2];
	expect_pose(m, &r, mi, &truth, tol_mm, tol_deg);
	assert_int_equal(r.unknown_clusters, 0);
	assert_int_equal(r.clusters_pieces, pieces);
	cl_match_result_finish(&r);
	cl_cloud_finish(&c);
	cl_match_destroy(m);
}

/* A lying pin in two clusters. Each piece's fit is a pin; the shorter one's slid 5.3 mm along the axis, where
 * its surface lies on the other's: they are one part, and the stronger fit (the true one) is kept. The larger
 * piece's points hold its pin only weakly along the axis (icp's held under 0.05), so that fit explains no other
 * piece: the smaller piece is fitted too, and the merge chooses. */
static void pin_in_two_pieces_from_a_scan(void **state)
{
	(void)state;
	const double truth[4] = { 270, 185, 8, 70 };
	expect_one_from_scan("tests/data/scan_pin_in_two_pieces.ply", "pin", truth, 0.5, 2.0, 0);
}

/* An upright bracket whose inner wall the camera cannot see: its base, the wall's top and a sliver apart. The
 * base alone fitted a pose 6 mm and 5 degrees off (clean enough to pass, not clean); with the neighbouring
 * clusters' voxels it is found where it is. */
static void upright_bracket_in_pieces_from_a_scan(void **state)
{
	(void)state;
	const double truth[4] = { 215, 45, 0, -35 };
	expect_one_from_scan("tests/data/scan_upright_bracket_in_pieces.ply", "bracket", truth, 0.5, 0.5, 2);
}

/* Two upright brackets from a rendered scan (bench_scan_match's upright pallet 15, cropped). The left one's
 * inner wall is hidden: its base, a cluster of its own, fits a bracket 15 mm off that a rival scores better
 * (ambiguous), while its wall's top gives the true pose. The ambiguous fit explains only voxels the clear one
 * explains too: it is a second reading of the same part, and goes. */
static void ambiguous_second_reading_dropped(void **state)
{
	(void)state;
	cl_match *m = shipped_matcher();
	cl_cloud c;
	if (cl_cloud_read_ply("tests/data/scan_bracket_base_misfit.ply", &c) < 0)
		fail_msg("%s", cl_err_msg());
	cl_match_result r;
	assert_int_equal(cl_match_run(m, &c, &r), 0);
	if (r.n_detections != 2)
		fail_msg("%zu detections of 2 brackets", r.n_detections);
	const double truth[2][3] = { { 70.517, 192.954, 149.04 }, { 107.230, 164.587, 63.48 } };
	for (int i = 0; i < 2; i++) {
		cl_tf T = rest(truth[i][2], truth[i][0], truth[i][1]);
		expect_pose(m, &r, 1, &T, 0.5, 0.5);
	}
	for (size_t i = 0; i < r.n_detections; i++)
		assert_false(r.detections[i].ambiguous);
	assert_int_equal(r.unknown_clusters, 0);
	cl_match_result_finish(&r);
	cl_cloud_finish(&c);
	cl_match_destroy(m);
}

/* A pin lying on its side with its flat straight up, as a real round pin settles (its centre of mass under its
 * axis). The mesh's 128-facet cylinder rests on a facet whose normal is 1.4 degrees off that: held to the facet,
 * the fit was rolled 1.4 degrees (the flat's edges 0.15 mm off) on every daemon scan of the cell's test pallet.
 * The fine stages let a line contact roll: the flat the camera sees sets it. */
static void lying_pin_rolls_to_its_flat(void **state)
{
	(void)state;
	rng_state = 4242;
	cl_mesh pin;
	if (cl_mesh_read("config/models/pin.stl", &pin) < 0)
		fail_msg("%s", cl_err_msg());
	cl_match *m = shipped_matcher();
	for (int k = 0; k < 3; k++) {
		const double yaw[3] = { 70, -25, 160 };
		part pt = { &pin, rest(yaw[k], 150 + 40 * k, 120) };
		pt.T_P_M.t[2] = 8; /* the axis 8 mm up: the cylinder's lowest line on the pallet */
		scan_opts o = default_scan();
		cl_cloud c;
		scan(&pt, 1, &o, &c);
		cl_match_result r;
		assert_int_equal(cl_match_run(m, &c, &r), 0);
		assert_int_equal(r.n_detections, 1);
		assert_int_equal(r.detections[0].model, 2);
		expect_pose(m, &r, 2, &pt.T_P_M, 0.1, 0.3);
		cl_match_result_finish(&r);
		cl_cloud_finish(&c);
	}
	cl_match_destroy(m);
	cl_mesh_finish(&pin);
}

/* A pin standing on its end, seen at 20 deg: its yaw shows only in the flat. Turned away from the camera, the flat
 * is only the chord of the top disc, whose few edge points leave the yaw free by degrees: the fit must say so
 * (yaw_slack_deg, ambiguous), and the data at the truth say the same. Turned towards it, the flat's face fixes
 * the yaw: a pick. */
static void standing_pin_yaw_left_free(void **state)
{
	(void)state;
	rng_state = 5150;
	cl_mesh pin;
	if (cl_mesh_read("config/models/pin.stl", &pin) < 0)
		fail_msg("%s", cl_err_msg());
	cl_match *m = shipped_matcher();
	/* the camera looks along +x+y: the flat (M's +z) faces away at 70 deg, towards it at 250 (off the scan's grid rows,
	 * which along the chord would draw its edge exactly) */
	const double flat_deg[2] = { 70, 250 };
	for (int k = 0; k < 2; k++) {
		double c = cos(flat_deg[k] * DEG), s = sin(flat_deg[k] * DEG);
		/* columns: M's x (the axis) up, M's y = z x x, M's z (the flat's normal) level */
		double M16[16] = { 0, s, c, 150, 0, -c, s, 120, 1, 0, 0, 25, 0, 0, 0, 1 };
		part pt;
		pt.mesh = &pin;
		assert_int_equal(cl_tf_from_m16(M16, "test", &pt.T_P_M), 0);
		scan_opts o = default_scan();
		cl_cloud cl;
		scan(&pt, 1, &o, &cl);
		cl_match_result r;
		assert_int_equal(cl_match_run(m, &cl, &r), 0);
		assert_int_equal(r.n_detections, 1);
		const cl_detection *d = &r.detections[0];
		assert_int_equal(d->model, 2);
		double truth_slack;
		assert_int_equal(cl_match_yaw_slack(m, 2, &cl, &pt.T_P_M, &truth_slack), 0);
		double ang, tr;
		assert_int_equal(cl_match_pose_error(m, 2, &d->T_P_M, &pt.T_P_M, &ang, &tr), 0);
		if (k == 0) {
			if (d->yaw_slack_deg <= 1 || truth_slack <= 1 || !d->ambiguous)
				fail_msg("flat away: yaw slack %.1f deg (at the truth %.1f), ambiguous %d, error %.2f deg",
					 d->yaw_slack_deg, truth_slack, d->ambiguous, ang / DEG);
			/* found, and reported in the middle of its free range: within the slack of the truth */
			if (!(tr < 10 && ang / DEG <= d->yaw_slack_deg))
				fail_msg("flat away: error %.2f mm %.2f deg, yaw slack %.1f deg", tr, ang / DEG, d->yaw_slack_deg);
		} else {
			if (d->yaw_slack_deg > 0.4 || truth_slack > 0.4)
				fail_msg("flat in view: yaw slack %.1f deg (at the truth %.1f)", d->yaw_slack_deg, truth_slack);
			expect_pose(m, &r, 2, &pt.T_P_M, 0.1, 0.2);
		}
		cl_match_result_finish(&r);
		cl_cloud_finish(&cl);
	}
	cl_match_destroy(m);
	cl_mesh_finish(&pin);
}

static void partial_view(void **state)
{
	fixture *f = *state;
	rng_state = 6;
	/* a third of the step block hidden */
	part pt = { &f->step, rest(30, 100, 100) };
	scan_opts o = default_scan();
	o.cut_x0 = 120;
	o.cut_x1 = 200;
	cl_match_result r;
	run_scan(f, &pt, 1, &o, &r);
	assert_int_equal(r.n_detections, 1);
	expect_pose(f->m, &r, f->i_step, &pt.T_P_M, 0.2, 0.2);
	assert_true(r.detections[0].coverage < 0.9);
	cl_match_result_finish(&r);
}

static void symmetric_parts_canonical(void **state)
{
	fixture *f = *state;
	rng_state = 8;
	/* the box at yaw 170 is the box at yaw -10: the canonical answer is the latter (nearest identity) */
	part pts[2] = { { &f->box, rest(170, 100, 100) }, { &f->cyl, rest(77, 200, 100) } };
	scan_opts o = default_scan();
	cl_match_result r;
	run_scan(f, pts, 2, &o, &r);
	assert_int_equal(r.n_detections, 2);
	expect_pose(f->m, &r, f->i_box, &pts[0].T_P_M, 0.2, 0.2);
	expect_pose(f->m, &r, f->i_cyl, &pts[1].T_P_M, 0.2, 0.2);
	const cl_detection *b = find_det(&r, f->i_box, &pts[0].T_P_M);
	cl_tf want = rest(-10, 100, 100);
	assert_true(cl_tf_angle_between(&b->T_P_M, &want) < 0.3 * DEG);
	/* the cylinder's canonical pose has no yaw left */
	const cl_detection *c = find_det(&r, f->i_cyl, &pts[1].T_P_M);
	cl_tf I = cl_tf_identity();
	assert_true(cl_tf_angle_between(&c->T_P_M, &I) < 0.3 * DEG);
	cl_tf cz = cl_match_canonical(f->m, f->i_cyl, &pts[1].T_P_M);
	assert_true(cl_tf_angle_between(&cz, &I) < 1e-6);
	cl_match_result_finish(&r);
}

static void unknown_shapes(void **state)
{
	fixture *f = *state;
	rng_state = 11;
	part pts[2] = { { &f->sphere, rest(0, 60, 60) }, { &f->bigbox, rest(25, 160, 60) } };
	scan_opts o = default_scan();
	cl_match_result r;
	run_scan(f, pts, 2, &o, &r);
	if (r.n_detections != 0)
		fail_msg("false detection: model %d, rms %.3f coverage %.2f", r.detections[0].model, r.detections[0].rms_mm,
			 r.detections[0].coverage);
	assert_int_equal(r.unknown_clusters, 2);
	cl_match_result_finish(&r);
}

static void ambiguous_view(void **state)
{
	(void)state;
	/* a block whose only asymmetry (a notch in one end, under the top) is hidden from a camera straight above */
	const double prof[6][2] = { { -30, 0 }, { 24, 0 }, { 24, 5 }, { 30, 5 }, { 30, 18 }, { -30, 18 } };
	cl_mesh m;
	mesh_extrude(&m, prof, 6, 40);
	/* the profile was in xy; make it the xz cross-section: 90 degrees about x, then centre it in y */
	double Rr[16] = { 1, 0, 0, 0, 0, 0, -1, 20, 0, 1, 0, 0, 0, 0, 0, 1 };
	cl_tf T;
	assert_int_equal(cl_tf_from_m16(Rr, "test", &T), 0);
	mesh_apply(&m, &T);
	cl_match *mt;
	cl_match_params p;
	cl_match_params_default(&p);
	assert_int_equal(cl_match_create(&p, &mt), 0);
	assert_int_equal(cl_match_add_mesh(mt, "notched", &m, NULL), 0);
	rng_state = 3;
	part pt = { &m, rest(20, 100, 100) };
	scan_opts o = default_scan();
	o.tilt_deg = 0;
	cl_cloud c;
	scan(&pt, 1, &o, &c);
	cl_match_result r;
	assert_int_equal(cl_match_run(mt, &c, &r), 0);
	assert_int_equal(r.n_detections, 1);
	assert_true(r.detections[0].ambiguous);
	cl_match_result_finish(&r);
	cl_cloud_finish(&c);
	cl_match_destroy(mt);
	mesh_free(&m);
}

static void deterministic_across_threads(void **state)
{
	fixture *f = *state;
	part pts[3] = { { &f->bracket, rest(15, 40, 40) }, { &f->box, rest(100, 150, 50) }, { &f->step, rest(-120, 60, 140) } };
	scan_opts o = default_scan();
	o.outliers = 0.05;
	rng_state = 21;
	cl_cloud c;
	scan(pts, 3, &o, &c);
	cl_match_result r1, r2;
	assert_int_equal(cl_match_run(f->m, &c, &r1), 0);
	cl_match_params p;
	cl_match_params_default(&p);
	p.threads = 1;
	cl_match *m1;
	assert_int_equal(cl_match_create(&p, &m1), 0);
	assert_true(cl_match_add_mesh(m1, "bracket", &f->bracket, NULL) >= 0);
	double store[64][9];
	cl_match_symmetry sym;
	assert_int_equal(cl_match_symmetry_parse("z:2,flip@0,0,7.5", &sym, store), 0);
	assert_true(cl_match_add_mesh(m1, "box", &f->box, &sym) >= 0);
	assert_int_equal(cl_match_symmetry_parse("y:2@25,0,5", &sym, store), 0);
	assert_true(cl_match_add_mesh(m1, "step", &f->step, &sym) >= 0);
	assert_int_equal(cl_match_symmetry_parse("z:inf,flip@0,0,15", &sym, store), 0);
	assert_true(cl_match_add_mesh(m1, "cylinder", &f->cyl, &sym) >= 0);
	assert_int_equal(cl_match_run(m1, &c, &r2), 0);
	assert_int_equal(r1.n_detections, r2.n_detections);
	for (size_t i = 0; i < r1.n_detections; i++) {
		assert_int_equal(r1.detections[i].model, r2.detections[i].model);
		assert_memory_equal(&r1.detections[i].T_P_M, &r2.detections[i].T_P_M, sizeof(cl_tf));
	}
	cl_match_result_finish(&r1);
	cl_match_result_finish(&r2);
	cl_match_destroy(m1);
	cl_cloud_finish(&c);
}

static int cmp_x(const void *a, const void *b)
{
	float x = ((const float *)a)[0], y = ((const float *)b)[0];
	return (x > y) - (x < y);
}

/* A scan matched while it is taken: the laser (a plane x = c, sweeping towards +x) has left the first parts
 * behind long before it ends; their clusters are matched early and reused, and the answer is the one matching
 * the whole cloud gives. A plane that lies (it claims parts it has only half passed) costs time, not the answer:
 * their clusters grow afterwards and are matched again. */
static void matched_while_scanned(void **state)
{
	fixture *f = *state;
	rng_state = 777;
	part pts[5] = {
		{ &f->bracket, rest(15, 40, 40) },  { &f->box, rest(100, 150, 50) }, { &f->step, rest(-120, 60, 140) },
		{ &f->cyl, rest(0, 160, 140) },     { &f->bracket, rest(200, 260, 80) },
	};
	const int models[5] = { 0, 1, 2, 3, 0 };
	scan_opts o = default_scan();
	o.outliers = 0.05;
	cl_cloud c;
	scan(pts, 5, &o, &c);
	qsort(c.xyz, c.n, 3 * sizeof(float), cmp_x); /* in the order the laser meets them */
	cl_match_result whole;
	assert_int_equal(cl_match_run(f->m, &c, &whole), 0);
	assert_int_equal(whole.n_detections, 5);
	assert_int_equal(whole.clusters_reused, 0);

	for (int liar = 0; liar < 2; liar++) {
		cl_match_scan *sc;
		assert_int_equal(cl_match_scan_create(f->m, &sc), 0);
		int matched = 0;
		for (double at = 60; at <= 260; at += 20) {
			cl_cloud part_cloud = c;
			part_cloud.n = 0;
			while (part_cloud.n < c.n && c.xyz[3 * part_cloud.n] < at)
				part_cloud.n++;
			/* the liar says the laser is 60 mm further than it is */
			double ahead[4] = { 1, 0, 0, -(at + (liar ? 60 : 0)) };
			int rc = cl_match_scan_update(sc, &part_cloud, ahead);
			if (rc < 0)
				fail_msg("update at x = %.0f: %s", at, cl_err_msg());
			matched += rc;
		}
		cl_match_result r;
		assert_int_equal(cl_match_scan_finish(sc, &c, &r), 0);
		if (r.n_detections != 5)
			fail_msg("liar %d: %zu detections of 5, %d unknown", liar, r.n_detections, r.unknown_clusters);
		for (int i = 0; i < 5; i++)
			expect_pose(f->m, &r, models[i], &pts[i].T_P_M, 0.2, 0.2);
		assert_int_equal(r.unknown_clusters, 0);
		/* the parts at x = 40 and 60 at least were left behind early; the one at 260 only at the end */
		if (r.clusters_reused < 2 || r.clusters_reused > 4)
			fail_msg("liar %d: %d clusters reused (matched early: %d)", liar, r.clusters_reused, matched);
		if (liar)
			assert_true(matched > r.clusters_reused); /* some early matches were of clusters still growing */
		/* each detection as the whole cloud's match has it */
		for (size_t i = 0; i < r.n_detections; i++) {
			const cl_detection *d = find_det(&whole, r.detections[i].model, &r.detections[i].T_P_M);
			assert_non_null(d);
			double ang, tr;
			cl_match_pose_error(f->m, d->model, &r.detections[i].T_P_M, &d->T_P_M, &ang, &tr);
			if (tr > 0.02 || ang > 0.02 * DEG)
				fail_msg("liar %d: detection %zu %.4f mm %.4f deg from the whole cloud's", liar, i, tr, ang / DEG);
		}
		cl_match_result_finish(&r);

		/* cancelled: later updates do nothing, the finish still gives the whole answer */
		cl_match_scan_reset(sc);
		cl_match_scan_cancel(sc);
		assert_int_equal(cl_match_scan_update(sc, &c, (double[4]){ 1, 0, 0, -1000 }), 0);
		assert_int_equal(cl_match_scan_finish(sc, &c, &r), 0);
		assert_int_equal(r.n_detections, 5);
		assert_int_equal(r.clusters_reused, 0);
		cl_match_result_finish(&r);
		cl_match_scan_destroy(sc);
	}
	/* bad arguments */
	cl_match_scan *sc;
	assert_int_equal(cl_match_scan_create(NULL, &sc), -CL_EINVAL);
	assert_int_equal(cl_match_scan_create(f->m, &sc), 0);
	assert_int_equal(cl_match_scan_update(sc, &c, (double[4]){ NAN, 0, 0, 0 }), -CL_EINVAL);
	assert_int_equal(cl_match_scan_update(sc, &c, NULL), -CL_EINVAL);
	cl_match_scan_destroy(sc);
	cl_match_result_finish(&whole);
	cl_cloud_finish(&c);
}

static void bad_input(void **state)
{
	fixture *f = *state;
	cl_match_params p;
	cl_match_params_default(&p);
	p.voxel_mm = -1;
	cl_match *m = (cl_match *)1;
	assert_int_equal(cl_match_create(&p, &m), -CL_ERANGE);
	assert_null(m);
	assert_non_null(strstr(cl_err_msg(), "voxel_mm"));
	cl_match_destroy(NULL);
	cl_match_result_finish(NULL);
	assert_int_equal(cl_match_create(NULL, &m), 0);
	/* no models yet */
	cl_cloud c;
	assert_int_equal(cl_cloud_init(&c, 16, false), 0);
	cl_match_result r;
	assert_int_equal(cl_match_run(m, &c, &r), -CL_ESTATE);
	assert_int_equal(cl_match_run(NULL, &c, &r), -CL_EINVAL);
	assert_int_equal(cl_match_run(m, NULL, &r), -CL_EINVAL);
	assert_int_equal(cl_match_run(m, &c, NULL), -CL_EINVAL);
	/* bad models */
	assert_true(cl_match_add_mesh(m, "", &f->box, NULL) < 0);
	assert_true(cl_match_add_mesh(m, "x", NULL, NULL) < 0);
	cl_mesh bad;
	mesh_box(&bad, 10, 10, 10);
	bad.vertices[4] = NAN;
	assert_int_equal(cl_match_add_mesh(m, "nan", &bad, NULL), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "nan"));
	bad.vertices[4] = 0;
	bad.triangles[5] = 999;
	assert_int_equal(cl_match_add_mesh(m, "idx", &bad, NULL), -CL_EFORMAT);
	mesh_free(&bad);
	cl_mesh empty = { 0 };
	assert_true(cl_match_add_mesh(m, "empty", &empty, NULL) < 0);
	assert_int_equal(cl_match_add_mesh(m, "box", &f->box, NULL), 0);
	/* the yaw probe: a bad model or a missing argument is an error; no points leave the yaw wholly free */
	cl_tf I = cl_tf_identity();
	double slack = -1;
	assert_int_equal(cl_match_yaw_slack(m, 7, &c, &I, &slack), -CL_EINVAL);
	assert_int_equal(cl_match_yaw_slack(m, 0, NULL, &I, &slack), -CL_EINVAL);
	assert_int_equal(cl_match_yaw_slack(m, 0, &c, &I, NULL), -CL_EINVAL);
	assert_int_equal(cl_match_yaw_slack(m, 0, &c, &I, &slack), 0);
	assert_true(slack >= 12.8);
	assert_true(cl_match_add_mesh(m, "box", &f->box, NULL) < 0); /* name taken */
	assert_non_null(strstr(cl_err_msg(), "taken"));
	double rot[1][9] = { { 2, 0, 0, 0, 1, 0, 0, 0, 1 } };
	cl_match_symmetry sym = { .n_rotations = 1, .rotations = rot };
	assert_true(cl_match_add_mesh(m, "box2", &f->box, &sym) < 0);
	double store[64][9];
	assert_true(cl_match_symmetry_parse("q:3", &sym, store) < 0);
	assert_true(cl_match_symmetry_parse("z:0", &sym, store) < 0);
	assert_true(cl_match_symmetry_parse("z:4,twist", &sym, store) < 0);
	assert_int_equal(cl_match_symmetry_parse("z:4,flip", &sym, store), 0);
	assert_int_equal(sym.n_rotations, 7);
	/* files: missing, truncated, empty */
	assert_true(cl_match_add_file(m, "f", "/nonexistent/part.stl", NULL) < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/part.stl"));
	char path[] = "/tmp/test_match_XXXXXX";
	int fd = mkstemp(path);
	assert_true(fd >= 0);
	const char *trunc = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
			    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n";
	assert_int_equal(write(fd, trunc, strlen(trunc)), (ssize_t)strlen(trunc));
	close(fd);
	assert_true(cl_match_add_file(m, "f", path, NULL) < 0);
	assert_non_null(strstr(cl_err_msg(), path));
	unlink(path);
	/* empty and all-NaN clouds: no detections, no error */
	assert_int_equal(cl_match_run(m, &c, &r), 0);
	assert_int_equal(r.n_detections, 0);
	cl_match_result_finish(&r);
	float nanp[3] = { NAN, NAN, NAN };
	for (int i = 0; i < 10; i++)
		assert_int_equal(cl_cloud_push(&c, nanp, NULL), 0);
	assert_int_equal(cl_match_run(m, &c, &r), 0);
	assert_int_equal(r.n_detections, 0);
	assert_int_equal(r.unknown_clusters, 0);
	cl_match_result_finish(&r);
	cl_tf e = cl_tf_identity();
	assert_int_equal(cl_match_pose_error(m, 7, &e, &e, NULL, NULL), -CL_EINVAL);
	assert_null(cl_match_model_name(m, 5));
	cl_cloud_finish(&c);
	cl_match_destroy(m);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(bad_input),
		cmocka_unit_test(one_part_each_model),
		cmocka_unit_test(fine_voxel_shipped_models),
		cmocka_unit_test(pallet_with_noise_holes_outliers),
		cmocka_unit_test(touching_parts),
		cmocka_unit_test(split_by_occlusion),
		cmocka_unit_test(part_beside_a_split_part),
		cmocka_unit_test(pin_in_two_pieces_from_a_scan),
		cmocka_unit_test(upright_bracket_in_pieces_from_a_scan),
		cmocka_unit_test(ambiguous_second_reading_dropped),
		cmocka_unit_test(lying_pin_rolls_to_its_flat),
		cmocka_unit_test(standing_pin_yaw_left_free),
		cmocka_unit_test(partial_view),
		cmocka_unit_test(symmetric_parts_canonical),
		cmocka_unit_test(unknown_shapes),
		cmocka_unit_test(ambiguous_view),
		cmocka_unit_test(deterministic_across_threads),
		cmocka_unit_test(matched_while_scanned),
	};
	/* CL_TEST_FILTER=name runs one test (while debugging) */
	if (getenv("CL_TEST_FILTER"))
		cmocka_set_test_filter(getenv("CL_TEST_FILTER"));
	return cmocka_run_group_tests(tests, setup, teardown);
}
