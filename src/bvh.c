#include "clampless/bvh.h"

#include "clampless/error.h"

#include <errno.h>
#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define LEAF_MAX 4
#define BINS 16
#define STACK_MAX 128

struct node {
	float lo[3], hi[3];
	uint32_t first; /* leaf: first triangle in order[]; inner: index of the left child (right = first + 1) */
	uint32_t count; /* triangles in a leaf, 0 for an inner node */
};

struct cl_bvh {
	uint32_t n;
	float *tris;      /* the caller's triangles, caller's order */
	uint32_t *order;  /* leaf ranges index this: order[k] is a caller index */
	struct node *nodes;
	uint32_t n_nodes;
	float *cent;      /* build-time centroids */
	float *box;       /* build-time triangle bounds, 6 floats each (lo, hi) */
};

/* plain comparisons: fminf/fmaxf are calls without -ffast-math, and inputs are checked finite */
static inline float minf(float a, float b)
{
	return a < b ? a : b;
}

static inline float maxf(float a, float b)
{
	return a > b ? a : b;
}

static void tri_bounds(const float *t, float lo[3], float hi[3])
{
	for (int k = 0; k < 3; k++) {
		lo[k] = minf(t[k], minf(t[3 + k], t[6 + k]));
		hi[k] = maxf(t[k], maxf(t[3 + k], t[6 + k]));
	}
}

static float area(const float lo[3], const float hi[3])
{
	float dx = hi[0] - lo[0], dy = hi[1] - lo[1], dz = hi[2] - lo[2];
	if (dx < 0 || dy < 0 || dz < 0)
		return 0;
	return dx * dy + dy * dz + dz * dx;
}

static inline void grow(float lo[3], float hi[3], const float blo[3], const float bhi[3])
{
	for (int k = 0; k < 3; k++) {
		lo[k] = minf(lo[k], blo[k]);
		hi[k] = maxf(hi[k], bhi[k]);
	}
}

static void empty_box(float lo[3], float hi[3])
{
	for (int k = 0; k < 3; k++) {
		lo[k] = FLT_MAX;
		hi[k] = -FLT_MAX;
	}
}

/* Binned SAH split of order[first, first+count) (Wald 2007); falls back to an index median when the
 * centroids coincide, so the tree stays balanced whatever the input. */
static void build(cl_bvh *b, uint32_t ni, uint32_t first, uint32_t count, int depth)
{
	struct node *nd = &b->nodes[ni];
	empty_box(nd->lo, nd->hi);
	float clo[3], chi[3];
	empty_box(clo, chi);
	for (uint32_t i = first; i < first + count; i++) {
		uint32_t t = b->order[i];
		grow(nd->lo, nd->hi, b->box + 6 * (size_t)t, b->box + 6 * (size_t)t + 3);
		grow(clo, chi, b->cent + 3 * (size_t)t, b->cent + 3 * (size_t)t);
	}
	if (count <= LEAF_MAX || depth >= STACK_MAX / 2 - 2) {
		nd->first = first;
		nd->count = count;
		return;
	}
	int best_axis = -1, best_bin = -1;
	float best_cost = FLT_MAX;
	for (int ax = 0; ax < 3; ax++) {
		float ext = chi[ax] - clo[ax];
		if (!(ext > 0))
			continue;
		uint32_t bc[BINS] = { 0 };
		float blo[BINS][3], bhi[BINS][3];
		for (int k = 0; k < BINS; k++)
			empty_box(blo[k], bhi[k]);
		float scale = BINS / ext;
		for (uint32_t i = first; i < first + count; i++) {
			uint32_t t = b->order[i];
			int k = (int)((b->cent[3 * (size_t)t + ax] - clo[ax]) * scale);
			k = k < 0 ? 0 : k >= BINS ? BINS - 1 : k;
			bc[k]++;
			grow(blo[k], bhi[k], b->box + 6 * (size_t)t, b->box + 6 * (size_t)t + 3);
		}
		float left_area[BINS], llo[3], lhi[3];
		uint32_t left_n[BINS], n = 0;
		empty_box(llo, lhi);
		for (int k = 0; k < BINS - 1; k++) {
			n += bc[k];
			grow(llo, lhi, blo[k], bhi[k]);
			left_n[k] = n;
			left_area[k] = area(llo, lhi);
		}
		float rlo[3], rhi[3];
		empty_box(rlo, rhi);
		n = 0;
		for (int k = BINS - 1; k > 0; k--) {
			n += bc[k];
			grow(rlo, rhi, blo[k], bhi[k]);
			float cost = left_area[k - 1] * (float)left_n[k - 1] + area(rlo, rhi) * (float)n;
			if (left_n[k - 1] > 0 && n > 0 && cost < best_cost) {
				best_cost = cost;
				best_axis = ax;
				best_bin = k;
			}
		}
	}
	uint32_t mid;
	if (best_axis < 0) {
		mid = first + count / 2;
	} else {
		float scale = BINS / (chi[best_axis] - clo[best_axis]);
		uint32_t i = first, j = first + count;
		while (i < j) {
			uint32_t t = b->order[i];
			int k = (int)((b->cent[3 * (size_t)t + best_axis] - clo[best_axis]) * scale);
			k = k < 0 ? 0 : k >= BINS ? BINS - 1 : k;
			if (k < best_bin) {
				i++;
			} else {
				j--;
				b->order[i] = b->order[j];
				b->order[j] = t;
			}
		}
		mid = i;
		if (mid == first || mid == first + count)
			mid = first + count / 2;
	}
	uint32_t left = b->n_nodes;
	b->n_nodes += 2;
	nd->first = left;
	nd->count = 0;
	build(b, left, first, mid - first, depth + 1);
	build(b, left + 1, mid, first + count - mid, depth + 1);
}

int cl_bvh_create(const float *tris, uint32_t n, cl_bvh **out)
{
	if (!out || (!tris && n))
		return cl_errorf(-CL_EINVAL, "cl_bvh_create: NULL argument");
	*out = NULL;
	for (uint32_t i = 0; i < n; i++)
		for (int k = 0; k < 9; k++)
			if (!isfinite(tris[9 * (size_t)i + k]))
				return cl_errorf(-CL_EFORMAT, "cl_bvh_create: triangle %u has a non-finite coordinate", i);
	cl_bvh *b = calloc(1, sizeof *b);
	if (!b)
		goto err_nomem;
	b->n = n;
	size_t nn = n ? 2 * (size_t)n : 1;
	b->tris = malloc(9 * sizeof(float) * (n ? n : 1));
	b->order = malloc(sizeof(uint32_t) * (n ? n : 1));
	b->nodes = malloc(sizeof(struct node) * nn);
	b->cent = malloc(3 * sizeof(float) * (n ? n : 1));
	b->box = malloc(6 * sizeof(float) * (n ? n : 1));
	if (!b->tris || !b->order || !b->nodes || !b->cent || !b->box)
		goto err_free;
	if (n)
		memcpy(b->tris, tris, 9 * sizeof(float) * n);
	for (uint32_t i = 0; i < n; i++) {
		b->order[i] = i;
		const float *t = tris + 9 * (size_t)i;
		for (int k = 0; k < 3; k++)
			b->cent[3 * (size_t)i + k] = (t[k] + t[3 + k] + t[6 + k]) / 3.0f;
		tri_bounds(t, b->box + 6 * (size_t)i, b->box + 6 * (size_t)i + 3);
	}
	b->n_nodes = 1;
	build(b, 0, 0, n, 0);
	free(b->cent);
	free(b->box);
	b->cent = NULL;
	b->box = NULL;
	*out = b;
	return 0;
err_free:
	cl_bvh_destroy(b);
err_nomem:
	return cl_errorf(-ENOMEM, "cl_bvh_create: out of memory for %u triangles", n);
}

void cl_bvh_destroy(cl_bvh *b)
{
	if (!b)
		return;
	free(b->tris);
	free(b->order);
	free(b->nodes);
	free(b->cent);
	free(b->box);
	free(b);
}

uint32_t cl_bvh_count(const cl_bvh *b)
{
	return b ? b->n : 0;
}

void cl_bvh_triangle(const cl_bvh *b, uint32_t i, float out[9])
{
	if (b && i < b->n)
		memcpy(out, b->tris + 9 * (size_t)i, 9 * sizeof(float));
}

void cl_bvh_bounds(const cl_bvh *b, float out[6])
{
	if (!b || !b->n) {
		out[0] = out[1] = out[2] = FLT_MAX;
		out[3] = out[4] = out[5] = -FLT_MAX;
		return;
	}
	memcpy(out, b->nodes[0].lo, 3 * sizeof(float));
	memcpy(out + 3, b->nodes[0].hi, 3 * sizeof(float));
}

/* Moeller-Trumbore in double: float vertices, but rays from 1.3 m away need better than float's 0.1 mm. */
static bool ray_tri(const float *tv, const double o[3], const double d[3], double tmin, double tmax,
		    double *t_out, double *u_out, double *v_out)
{
	double a[3] = { tv[0], tv[1], tv[2] };
	double e1[3] = { tv[3] - a[0], tv[4] - a[1], tv[5] - a[2] };
	double e2[3] = { tv[6] - a[0], tv[7] - a[1], tv[8] - a[2] };
	double p[3] = { d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0] };
	double det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
	if (fabs(det) < 1e-18)
		return false;
	double inv = 1.0 / det;
	double s[3] = { o[0] - a[0], o[1] - a[1], o[2] - a[2] };
	double u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) * inv;
	if (u < 0 || u > 1)
		return false;
	double q[3] = { s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0] };
	double v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) * inv;
	if (v < 0 || u + v > 1)
		return false;
	double t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) * inv;
	if (t < tmin || t > tmax)
		return false;
	*t_out = t;
	*u_out = u;
	*v_out = v;
	return true;
}

/* Slab test; returns the entry parameter or INFINITY when the box is missed within [tmin, tmax]. */
static double ray_box(const struct node *nd, const double o[3], const double inv[3], double tmin, double tmax)
{
	for (int k = 0; k < 3; k++) {
		double t0 = (nd->lo[k] - o[k]) * inv[k], t1 = (nd->hi[k] - o[k]) * inv[k];
		if (t0 > t1) {
			double s = t0;
			t0 = t1;
			t1 = s;
		}
		/* a zero direction component gives NaN (0 * inf) when o sits on the slab: treat as inside */
		if (t0 > tmin)
			tmin = t0;
		if (t1 < tmax)
			tmax = t1;
		if (tmin > tmax)
			return INFINITY;
	}
	return tmin;
}

static bool trace(const cl_bvh *b, const double o[3], const double d[3], double tmin, double tmax, bool any,
		  cl_bvh_hit *hit)
{
	if (!b || !b->n || !o || !d)
		return false;
	double inv[3];
	for (int k = 0; k < 3; k++)
		inv[k] = d[k] != 0 ? 1.0 / d[k] : copysign(1e300, d[k]);
	bool found = false;
	double best = tmax;
	uint32_t stack[STACK_MAX];
	int sp = 0;
	if (ray_box(&b->nodes[0], o, inv, tmin, best) == INFINITY)
		return false;
	stack[sp++] = 0;
	while (sp > 0) {
		const struct node *nd = &b->nodes[stack[--sp]];
		if (nd->count) {
			for (uint32_t i = nd->first; i < nd->first + nd->count; i++) {
				uint32_t ti = b->order[i];
				double t, u, v;
				if (ray_tri(b->tris + 9 * (size_t)ti, o, d, tmin, best, &t, &u, &v)) {
					found = true;
					best = t;
					if (hit) {
						hit->t = t;
						hit->u = u;
						hit->v = v;
						hit->tri = ti;
					}
					if (any)
						return true;
				}
			}
			continue;
		}
		uint32_t l = nd->first, r = l + 1;
		double tl = ray_box(&b->nodes[l], o, inv, tmin, best);
		double tr = ray_box(&b->nodes[r], o, inv, tmin, best);
		/* push the farther child first so the nearer one is searched first and shrinks `best` */
		if (tl > tr) {
			double s = tl;
			tl = tr;
			tr = s;
			uint32_t x = l;
			l = r;
			r = x;
		}
		if (tr != INFINITY)
			stack[sp++] = r;
		if (tl != INFINITY)
			stack[sp++] = l;
	}
	return found;
}

bool cl_bvh_nearest(const cl_bvh *b, const double o[3], const double d[3], double tmin, double tmax,
		    cl_bvh_hit *hit)
{
	return trace(b, o, d, tmin, tmax, false, hit);
}

bool cl_bvh_any(const cl_bvh *b, const double o[3], const double d[3], double tmin, double tmax)
{
	return trace(b, o, d, tmin, tmax, true, NULL);
}

uint32_t cl_bvh_plane_query(const cl_bvh *b, const double n[3], double d, uint32_t *out, uint32_t cap)
{
	if (!b || !b->n || !n)
		return 0;
	uint32_t count = 0, stack[STACK_MAX];
	int sp = 0;
	stack[sp++] = 0;
	while (sp > 0) {
		const struct node *nd = &b->nodes[stack[--sp]];
		/* the box straddles the plane when its extreme corners along n lie on both sides */
		double smin = 0, smax = 0;
		for (int k = 0; k < 3; k++) {
			double a = n[k] * nd->lo[k], c = n[k] * nd->hi[k];
			smin += a < c ? a : c;
			smax += a < c ? c : a;
		}
		if (smin > d || smax < d)
			continue;
		if (!nd->count) {
			stack[sp++] = nd->first;
			stack[sp++] = nd->first + 1;
			continue;
		}
		for (uint32_t i = nd->first; i < nd->first + nd->count; i++) {
			uint32_t ti = b->order[i];
			const float *t = b->tris + 9 * (size_t)ti;
			double s0 = n[0] * t[0] + n[1] * t[1] + n[2] * t[2] - d;
			double s1 = n[0] * t[3] + n[1] * t[4] + n[2] * t[5] - d;
			double s2 = n[0] * t[6] + n[1] * t[7] + n[2] * t[8] - d;
			double lo = fmin(s0, fmin(s1, s2)), hi = fmax(s0, fmax(s1, s2));
			if (lo <= 0 && hi >= 0) {
				if (out && count < cap)
					out[count] = ti;
				count++;
			}
		}
	}
	return count;
}
