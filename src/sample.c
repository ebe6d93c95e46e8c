/* Mesh sampling and synthetic scans (sample.h). */
#include "clampless/sample.h"

#include "clampless/bvh.h"
#include "clampless/error.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* ---- random numbers: xoshiro256** seeded through splitmix64 (Blackman and Vigna) */

static uint64_t splitmix(uint64_t *x)
{
	uint64_t z = (*x += 0x9E3779B97F4A7C15ull);
	z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
	z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
	return z ^ (z >> 31);
}

void cl_rng_seed(cl_rng *r, uint64_t seed)
{
	uint64_t x = seed;
	for (int i = 0; i < 4; i++)
		r->s[i] = splitmix(&x);
}

static uint64_t rotl(uint64_t x, int k)
{
	return (x << k) | (x >> (64 - k));
}

uint64_t cl_rng_next(cl_rng *r)
{
	uint64_t *s = r->s;
	uint64_t out = rotl(s[1] * 5, 7) * 9, t = s[1] << 17;
	s[2] ^= s[0];
	s[3] ^= s[1];
	s[1] ^= s[2];
	s[0] ^= s[3];
	s[2] ^= t;
	s[3] = rotl(s[3], 45);
	return out;
}

double cl_rng_uniform(cl_rng *r)
{
	return (double)(cl_rng_next(r) >> 11) * 0x1.0p-53;
}

double cl_rng_gauss(cl_rng *r)
{
	/* Box-Muller; one of the pair is dropped, which keeps the generator's state simple */
	double u = 1.0 - cl_rng_uniform(r), v = cl_rng_uniform(r);
	return sqrt(-2.0 * log(u)) * cos(2.0 * M_PI * v);
}

/* ---- surface sampling */

static void tri_points(const cl_mesh *m, uint32_t t, double a[3], double b[3], double c[3])
{
	for (int k = 0; k < 3; k++) {
		a[k] = m->vertices[3 * (size_t)m->triangles[3 * (size_t)t] + k];
		b[k] = m->vertices[3 * (size_t)m->triangles[3 * (size_t)t + 1] + k];
		c[k] = m->vertices[3 * (size_t)m->triangles[3 * (size_t)t + 2] + k];
	}
}

/* Cumulative triangle areas (cdf[t] = area of triangles 0..t), total in *total. */
static int area_cdf(const cl_mesh *m, double **cdf_out, double *total)
{
	if (!m || m->n_triangles == 0 || m->n_vertices == 0)
		return cl_errorf(-CL_EINVAL, "sample: empty mesh");
	for (uint32_t t = 0; t < m->n_triangles; t++)
		for (int k = 0; k < 3; k++)
			if (m->triangles[3 * (size_t)t + k] >= m->n_vertices)
				return cl_errorf(-CL_EINVAL, "sample: triangle %u: vertex index out of range", t);
	double *cdf = malloc((size_t)m->n_triangles * sizeof *cdf);
	if (!cdf)
		return cl_errorf(-ENOMEM, "sample: out of memory");
	double s = 0;
	for (uint32_t t = 0; t < m->n_triangles; t++) {
		double a[3], b[3], c[3];
		tri_points(m, t, a, b, c);
		double u[3] = { b[0] - a[0], b[1] - a[1], b[2] - a[2] }, v[3] = { c[0] - a[0], c[1] - a[1], c[2] - a[2] };
		double x = u[1] * v[2] - u[2] * v[1], y = u[2] * v[0] - u[0] * v[2], z = u[0] * v[1] - u[1] * v[0];
		double ar = 0.5 * sqrt(x * x + y * y + z * z);
		s += isfinite(ar) ? ar : 0;
		cdf[t] = s;
	}
	if (!(s > 0)) {
		free(cdf);
		return cl_errorf(-CL_EINVAL, "sample: mesh has zero surface area");
	}
	*cdf_out = cdf;
	*total = s;
	return 0;
}

static uint32_t pick_tri(const double *cdf, uint32_t n, double x)
{
	uint32_t lo = 0, hi = n - 1;
	while (lo < hi) {
		uint32_t mid = lo + (hi - lo) / 2;
		if (cdf[mid] > x)
			hi = mid;
		else
			lo = mid + 1;
	}
	return lo;
}

/* n samples appended to out (which must have normals), face indices to tri (may be NULL). */
static int sample_into(const cl_mesh *m, const double *cdf, double total, size_t n, cl_rng *rng, cl_cloud *out,
		       uint32_t *tri)
{
	int rc = cl_cloud_reserve(out, out->n + n);
	if (rc < 0)
		return rc;
	float *fn = malloc((size_t)m->n_triangles * 3 * sizeof(float));
	if (!fn)
		return cl_errorf(-ENOMEM, "sample: out of memory");
	cl_mesh_face_normals(m, fn);
	for (size_t i = 0; i < n; i++) {
		uint32_t t = pick_tri(cdf, m->n_triangles, cl_rng_uniform(rng) * total);
		double a[3], b[3], c[3];
		tri_points(m, t, a, b, c);
		double r1 = sqrt(cl_rng_uniform(rng)), r2 = cl_rng_uniform(rng);
		float p[3];
		for (int k = 0; k < 3; k++)
			p[k] = (float)((1 - r1) * a[k] + r1 * (1 - r2) * b[k] + r1 * r2 * c[k]);
		cl_cloud_push(out, p, &fn[3 * (size_t)t]);
		if (tri)
			tri[i] = t;
	}
	free(fn);
	return 0;
}

int cl_sample_mesh(const cl_mesh *m, size_t n, uint64_t seed, cl_cloud *out, uint32_t **tri_out)
{
	memset(out, 0, sizeof *out);
	if (tri_out)
		*tri_out = NULL;
	double *cdf, total;
	int rc = area_cdf(m, &cdf, &total);
	if (rc < 0)
		return rc;
	uint32_t *tri = NULL;
	if (tri_out && !(tri = malloc((n + 1) * sizeof *tri))) {
		free(cdf);
		return cl_errorf(-ENOMEM, "sample: out of memory");
	}
	if ((rc = cl_cloud_init(out, n, true)) < 0)
		goto fail;
	cl_rng rng;
	cl_rng_seed(&rng, seed);
	if ((rc = sample_into(m, cdf, total, n, &rng, out, tri)) < 0)
		goto fail;
	free(cdf);
	if (tri_out)
		*tri_out = tri;
	return 0;
fail:
	cl_cloud_finish(out);
	free(tri);
	free(cdf);
	return rc;
}

/* ---- a hash grid of points, for the spacing test */

struct grid {
	double h;
	size_t mask;
	struct gcell {
		int64_t k[3];
		int32_t head; /* -1 free */
	} *cells;
	int32_t *next;
};

static uint64_t ghash(const int64_t k[3])
{
	uint64_t h = (uint64_t)k[0] * 0x9E3779B97F4A7C15ull;
	h ^= (uint64_t)k[1] * 0xC2B2AE3D27D4EB4Full + (h << 6) + (h >> 2);
	h ^= (uint64_t)k[2] * 0x165667B19E3779F9ull + (h << 6) + (h >> 2);
	return h ^ (h >> 29);
}

static struct gcell *gfind(struct grid *g, const int64_t k[3], bool insert)
{
	for (size_t i = ghash(k) & g->mask;; i = (i + 1) & g->mask) {
		struct gcell *c = &g->cells[i];
		if (c->head < 0)
			return insert ? c : NULL;
		if (c->k[0] == k[0] && c->k[1] == k[1] && c->k[2] == k[2])
			return c;
	}
}

int cl_sample_mesh_spacing(const cl_mesh *m, double spacing_mm, uint64_t seed, cl_cloud *out)
{
	memset(out, 0, sizeof *out);
	if (!(spacing_mm > 0) || !isfinite(spacing_mm))
		return cl_errorf(-CL_EINVAL, "sample: spacing %g mm must be > 0", spacing_mm);
	double *cdf, total;
	int rc = area_cdf(m, &cdf, &total);
	if (rc < 0)
		return rc;
	double nc = 6.0 * total / (spacing_mm * spacing_mm); /* candidates: about 6 per spacing^2 */
	if (nc > 2e8) {
		free(cdf);
		return cl_errorf(-CL_ERANGE, "sample: spacing %g mm on %.0f mm^2 gives too many points", spacing_mm,
				 total);
	}
	size_t n = (size_t)ceil(nc) + 1;
	cl_cloud cand;
	cl_rng rng;
	cl_rng_seed(&rng, seed);
	if ((rc = cl_cloud_init(&cand, n, true)) < 0) {
		free(cdf);
		return rc;
	}
	rc = sample_into(m, cdf, total, n, &rng, &cand, NULL);
	free(cdf);
	if (rc < 0) {
		cl_cloud_finish(&cand);
		return rc;
	}
	struct grid g = { .h = spacing_mm };
	size_t cap = 16;
	while (cap < n)
		cap <<= 1;
	g.mask = cap - 1;
	g.cells = malloc(cap * sizeof *g.cells);
	g.next = malloc(n * sizeof *g.next);
	if (!g.cells || !g.next || n > INT32_MAX || (rc = cl_cloud_init(out, n / 4 + 16, true)) < 0) {
		rc = rc < 0 ? rc : cl_errorf(-ENOMEM, "sample: out of memory");
		goto done;
	}
	for (size_t i = 0; i < cap; i++)
		g.cells[i].head = -1;
	double s2 = spacing_mm * spacing_mm;
	/* candidates are already in random order: accept greedily */
	for (size_t i = 0; i < n; i++) {
		const float *p = &cand.xyz[3 * i];
		int64_t k[3];
		for (int a = 0; a < 3; a++)
			k[a] = (int64_t)floor(p[a] / g.h);
		bool near = false;
		for (int dx = -1; dx <= 1 && !near; dx++)
			for (int dy = -1; dy <= 1 && !near; dy++)
				for (int dz = -1; dz <= 1 && !near; dz++) {
					int64_t kk[3] = { k[0] + dx, k[1] + dy, k[2] + dz };
					struct gcell *c = gfind(&g, kk, false);
					for (int32_t j = c ? c->head : -1; j >= 0; j = g.next[j]) {
						const float *q = &out->xyz[3 * (size_t)j];
						double d0 = p[0] - q[0], d1 = p[1] - q[1], d2 = p[2] - q[2];
						if (d0 * d0 + d1 * d1 + d2 * d2 < s2) {
							near = true;
							break;
						}
					}
				}
		if (near)
			continue;
		int32_t idx = (int32_t)out->n;
		if ((rc = cl_cloud_push(out, p, &cand.normals[3 * i])) < 0)
			goto done;
		struct gcell *c = gfind(&g, k, true);
		if (c->head < 0)
			memcpy(c->k, k, sizeof k);
		g.next[idx] = c->head;
		c->head = idx;
	}
	rc = 0;
done:
	if (rc < 0)
		cl_cloud_finish(out);
	free(g.cells);
	free(g.next);
	cl_cloud_finish(&cand);
	return rc;
}

/* ---- synthetic scans */

void cl_scan_params_default(cl_scan_params *p)
{
	memset(p, 0, sizeof *p);
	p->camera[0] = 175;
	p->camera[1] = 130;
	p->camera[2] = 1250;
	p->spacing_mm = 0.5;
	p->pallet = true;
	p->pallet_size[0] = 350;
	p->pallet_size[1] = 260;
	p->noise_sigma_mm = 0.05;
	p->max_incidence_deg = 80;
	p->n_holes = 0;
	p->hole_radius_mm = 3;
	p->outlier_fraction = 0;
	p->seed = 1;
}

void cl_scan_finish(cl_scan *s)
{
	if (!s)
		return;
	cl_cloud_finish(&s->cloud);
	free(s->label);
	free(s->n_sampled);
	free(s->n_visible);
	memset(s, 0, sizeof *s);
}

static int push_labelled(cl_scan *s, size_t *label_cap, const float p[3], const float n[3], int32_t label)
{
	if (s->cloud.n == *label_cap) {
		size_t nc = *label_cap ? 2 * *label_cap : 1024;
		int32_t *l = realloc(s->label, nc * sizeof *l);
		if (!l)
			return cl_errorf(-ENOMEM, "scan: out of memory");
		s->label = l;
		*label_cap = nc;
	}
	int rc = cl_cloud_push(&s->cloud, p, n);
	if (rc < 0)
		return rc;
	s->label[s->cloud.n - 1] = label;
	return 0;
}

static int check_params(const cl_scan_params *p)
{
	for (int k = 0; k < 3; k++)
		if (!isfinite(p->camera[k]))
			return cl_errorf(-CL_EINVAL, "scan: camera[%d] is not finite", k);
	if (!(p->spacing_mm > 0.01) || !isfinite(p->spacing_mm))
		return cl_errorf(-CL_EINVAL, "scan: spacing_mm %g must be > 0.01", p->spacing_mm);
	if (!(p->noise_sigma_mm >= 0) || !isfinite(p->noise_sigma_mm))
		return cl_errorf(-CL_EINVAL, "scan: noise_sigma_mm %g must be >= 0", p->noise_sigma_mm);
	if (!(p->max_incidence_deg > 0 && p->max_incidence_deg <= 90))
		return cl_errorf(-CL_EINVAL, "scan: max_incidence_deg %g must be in (0, 90]", p->max_incidence_deg);
	if (p->n_holes < 0 || p->n_holes > 10000)
		return cl_errorf(-CL_EINVAL, "scan: n_holes %d must be in [0, 10000]", p->n_holes);
	if (!(p->hole_radius_mm >= 0) || !isfinite(p->hole_radius_mm))
		return cl_errorf(-CL_EINVAL, "scan: hole_radius_mm %g must be >= 0", p->hole_radius_mm);
	double ll = sqrt(p->laser_dir[0] * p->laser_dir[0] + p->laser_dir[1] * p->laser_dir[1] +
			 p->laser_dir[2] * p->laser_dir[2]);
	if (!isfinite(ll) || (ll != 0 && fabs(ll - 1) > 1e-3))
		return cl_errorf(-CL_EINVAL, "scan: laser_dir must be a unit vector or zero (length %g)", ll);
	if (!(p->outlier_fraction >= 0 && p->outlier_fraction < 1))
		return cl_errorf(-CL_EINVAL, "scan: outlier_fraction %g must be in [0, 1)", p->outlier_fraction);
	if (p->pallet && !(p->pallet_size[0] > 0 && p->pallet_size[1] > 0 && isfinite(p->pallet_size[0]) &&
			   isfinite(p->pallet_size[1])))
		return cl_errorf(-CL_EINVAL, "scan: pallet_size %g x %g must be positive", p->pallet_size[0],
				 p->pallet_size[1]);
	return 0;
}

/* Lit by a parallel light from direction l (unit): facing it within the limit, nothing in the way (rays to
 * 10 m). */
static bool lit(const cl_bvh *bvh, const double l[3], const float p[3], const float n[3], double cos_max)
{
	if (l[0] * n[0] + l[1] * n[1] + l[2] * n[2] < cos_max)
		return false;
	double o[3] = { p[0], p[1], p[2] };
	return !cl_bvh_any(bvh, o, l, 0.01, 1e4);
}

/* Seen from the camera: facing it within the incidence limit, and nothing in between. */
static bool visible(const cl_bvh *bvh, const double cam[3], const float p[3], const float n[3], double cos_max)
{
	double d[3] = { cam[0] - p[0], cam[1] - p[1], cam[2] - p[2] };
	double len = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
	if (!(len > 0))
		return false;
	double c = (d[0] * n[0] + d[1] * n[1] + d[2] * n[2]) / len;
	if (c < cos_max)
		return false;
	/* start 0.01 mm off the surface (in units of |d|) so the point's own face does not count */
	double o[3] = { p[0], p[1], p[2] };
	return !cl_bvh_any(bvh, o, d, 0.01 / len, 1.0);
}

int cl_scan_synth(const cl_scan_part *parts, size_t n_parts, const cl_scan_params *p, cl_scan *out)
{
	memset(out, 0, sizeof *out);
	cl_scan_params def;
	if (!p) {
		cl_scan_params_default(&def);
		p = &def;
	}
	int rc = check_params(p);
	if (rc < 0)
		return rc;
	if (n_parts == 0 && !p->pallet)
		return cl_errorf(-CL_EINVAL, "scan: no parts and no pallet");
	if (n_parts && !parts)
		return cl_errorf(-CL_EINVAL, "scan: parts is NULL");
	/* all parts' triangles in P, for the occlusion rays */
	size_t nt = 0;
	for (size_t i = 0; i < n_parts; i++) {
		if (!parts[i].mesh || parts[i].mesh->n_triangles == 0)
			return cl_errorf(-CL_EINVAL, "scan: part %zu has no triangles", i);
		nt += parts[i].mesh->n_triangles;
	}
	if (nt > UINT32_MAX)
		return cl_errorf(-CL_ERANGE, "scan: too many triangles");
	float *tris = malloc((nt + 1) * 9 * sizeof(float));
	cl_bvh *bvh = NULL;
	cl_cloud tmp = { 0 };
	size_t label_cap = 0;
	if (!tris)
		return cl_errorf(-ENOMEM, "scan: out of memory");
	out->n_parts = n_parts;
	out->n_sampled = calloc(n_parts + 1, sizeof(size_t));
	out->n_visible = calloc(n_parts + 1, sizeof(size_t));
	if (!out->n_sampled || !out->n_visible) {
		rc = cl_errorf(-ENOMEM, "scan: out of memory");
		goto fail;
	}
	size_t k = 0;
	double zmax = 0, bmin[2] = { INFINITY, INFINITY }, bmax[2] = { -INFINITY, -INFINITY };
	for (size_t i = 0; i < n_parts; i++) {
		const cl_mesh *m = parts[i].mesh;
		for (uint32_t t = 0; t < m->n_triangles; t++, k++)
			for (int v = 0; v < 3; v++) {
				uint32_t vi = m->triangles[3 * (size_t)t + v];
				if (vi >= m->n_vertices) {
					rc = cl_errorf(-CL_EINVAL, "scan: part %zu triangle %u: index out of range", i, t);
					goto fail;
				}
				double a[3] = { m->vertices[3 * (size_t)vi], m->vertices[3 * (size_t)vi + 1],
						m->vertices[3 * (size_t)vi + 2] },
				       q[3];
				cl_tf_apply(&parts[i].T_P_M, a, q);
				for (int c = 0; c < 3; c++)
					tris[9 * k + 3 * v + c] = (float)q[c];
				zmax = fmax(zmax, q[2]);
				for (int c = 0; c < 2; c++) {
					bmin[c] = fmin(bmin[c], q[c]);
					bmax[c] = fmax(bmax[c], q[c]);
				}
			}
	}
	if ((rc = cl_bvh_create(tris, (uint32_t)nt, &bvh)) < 0)
		goto fail;
	if ((rc = cl_cloud_init(&out->cloud, 1024, true)) < 0)
		goto fail;
	cl_rng rng;
	cl_rng_seed(&rng, p->seed);
	double cos_max = cos(p->max_incidence_deg * M_PI / 180.0);
	bool laser = p->laser_dir[0] != 0 || p->laser_dir[1] != 0 || p->laser_dir[2] != 0;
	double dens = 1.0 / (p->spacing_mm * p->spacing_mm);
	for (size_t i = 0; i < n_parts; i++) {
		const cl_mesh *m = parts[i].mesh;
		double *cdf, total;
		if ((rc = area_cdf(m, &cdf, &total)) < 0)
			goto fail;
		size_t n = (size_t)llround(total * dens);
		memset(&tmp, 0, sizeof tmp);
		rc = cl_cloud_init(&tmp, n, true);
		if (rc == 0)
			rc = sample_into(m, cdf, total, n, &rng, &tmp, NULL);
		free(cdf);
		if (rc < 0)
			goto fail;
		cl_cloud_transform(&tmp, &parts[i].T_P_M);
		out->n_sampled[i] = tmp.n;
		for (size_t j = 0; j < tmp.n; j++)
			if (visible(bvh, p->camera, &tmp.xyz[3 * j], &tmp.normals[3 * j], cos_max) &&
			    (!laser || lit(bvh, p->laser_dir, &tmp.xyz[3 * j], &tmp.normals[3 * j], cos_max))) {
				if ((rc = push_labelled(out, &label_cap, &tmp.xyz[3 * j], &tmp.normals[3 * j], (int32_t)i)) < 0)
					goto fail;
				out->n_visible[i]++;
			}
		cl_cloud_finish(&tmp);
	}
	if (p->pallet) {
		size_t n = (size_t)llround(p->pallet_size[0] * p->pallet_size[1] * dens);
		static const float up[3] = { 0, 0, 1 };
		for (size_t j = 0; j < n; j++) {
			float q[3] = { (float)(cl_rng_uniform(&rng) * p->pallet_size[0]),
				       (float)(cl_rng_uniform(&rng) * p->pallet_size[1]), 0.0f };
			if (visible(bvh, p->camera, q, up, cos_max) && (!laser || lit(bvh, p->laser_dir, q, up, cos_max)) &&
			    (rc = push_labelled(out, &label_cap, q, up, CL_SCAN_PALLET)) < 0)
				goto fail;
		}
	}
	/* holes: discs around random kept points; a point is dropped when it is inside any disc */
	if (p->n_holes > 0 && p->hole_radius_mm > 0 && out->cloud.n > 0) {
		size_t nh = (size_t)p->n_holes;
		double(*hc)[3] = malloc(nh * sizeof *hc);
		if (!hc) {
			rc = cl_errorf(-ENOMEM, "scan: out of memory");
			goto fail;
		}
		for (size_t h = 0; h < nh; h++) {
			/* prefer centres on parts, where holes matter: up to 8 draws to land on one */
			size_t j = 0;
			for (int tries = 0; tries < 8; tries++) {
				j = (size_t)(cl_rng_uniform(&rng) * out->cloud.n);
				if (out->label[j] >= 0)
					break;
			}
			for (int c = 0; c < 3; c++)
				hc[h][c] = out->cloud.xyz[3 * j + c];
		}
		double r2 = p->hole_radius_mm * p->hole_radius_mm;
		size_t w = 0;
		for (size_t j = 0; j < out->cloud.n; j++) {
			const float *q = &out->cloud.xyz[3 * j];
			bool in = false;
			for (size_t h = 0; h < nh && !in; h++) {
				double d0 = q[0] - hc[h][0], d1 = q[1] - hc[h][1], d2 = q[2] - hc[h][2];
				in = d0 * d0 + d1 * d1 + d2 * d2 < r2;
			}
			if (in) {
				if (out->label[j] >= 0)
					out->n_visible[out->label[j]]--;
				continue;
			}
			memmove(&out->cloud.xyz[3 * w], q, 3 * sizeof(float));
			memmove(&out->cloud.normals[3 * w], &out->cloud.normals[3 * j], 3 * sizeof(float));
			out->label[w] = out->label[j];
			w++;
		}
		out->cloud.n = w;
		free(hc);
	}
	/* noise along the camera ray */
	if (p->noise_sigma_mm > 0)
		for (size_t j = 0; j < out->cloud.n; j++) {
			float *q = &out->cloud.xyz[3 * j];
			double d[3] = { q[0] - p->camera[0], q[1] - p->camera[1], q[2] - p->camera[2] };
			double len = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
			double e = p->noise_sigma_mm * cl_rng_gauss(&rng) / (len > 0 ? len : 1);
			for (int c = 0; c < 3; c++)
				q[c] = (float)(q[c] + e * d[c]);
		}
	/* outliers: laser reflections and stray light, in the box around the parts */
	if (p->outlier_fraction > 0 && out->cloud.n > 0) {
		size_t no = (size_t)llround(p->outlier_fraction / (1 - p->outlier_fraction) * (double)out->cloud.n);
		/* over the whole pallet when it is scanned, so the outliers' density does not grow as the parts
		 * get fewer (a lone pin under 1 % of a pallet's points would sit in a cloud of them) */
		if (n_parts == 0 || p->pallet) {
			bmin[0] = bmin[1] = 20;
			bmax[0] = p->pallet_size[0] - 20;
			bmax[1] = p->pallet_size[1] - 20;
		}
		for (size_t j = 0; j < no; j++) {
			float q[3], nn[3];
			q[0] = (float)(bmin[0] - 20 + cl_rng_uniform(&rng) * (bmax[0] - bmin[0] + 40));
			q[1] = (float)(bmin[1] - 20 + cl_rng_uniform(&rng) * (bmax[1] - bmin[1] + 40));
			q[2] = (float)(1 + cl_rng_uniform(&rng) * (zmax + 9));
			double g[3] = { cl_rng_gauss(&rng), cl_rng_gauss(&rng), cl_rng_gauss(&rng) };
			double l = sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
			for (int c = 0; c < 3; c++)
				nn[c] = (float)(l > 0 ? g[c] / l : (c == 2));
			if ((rc = push_labelled(out, &label_cap, q, nn, CL_SCAN_OUTLIER)) < 0)
				goto fail;
		}
	}
	if (!out->label && !(out->label = malloc(sizeof *out->label))) {
		rc = cl_errorf(-ENOMEM, "scan: out of memory");
		goto fail;
	}
	cl_bvh_destroy(bvh);
	free(tris);
	return 0;
fail:
	cl_cloud_finish(&tmp);
	cl_bvh_destroy(bvh);
	free(tris);
	cl_scan_finish(out);
	return rc;
}
