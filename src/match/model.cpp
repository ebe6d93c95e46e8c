/* Matcher models: surface samples with normals, the closest-sample grid, resting faces, symmetry. */
#include "match_private.hpp"

#include "clampless/error.h"

#include <flann/flann.hpp>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <new>

namespace clm {

Pose pose_from_tf(const cl_tf &T)
{
	Pose P;
	for (int i = 0; i < 3; i++) {
		for (int j = 0; j < 3; j++)
			P.R(i, j) = T.r[3 * i + j];
		P.t[i] = T.t[i];
	}
	return P;
}

cl_tf tf_from_pose(const Pose &P)
{
	cl_tf T;
	Mat3 R = orthonormalize(P.R);
	for (int i = 0; i < 3; i++) {
		for (int j = 0; j < 3; j++)
			T.r[3 * i + j] = R(i, j);
		T.t[i] = P.t[i];
	}
	return T;
}

double rot_angle(const Mat3 &R)
{
	double c = (R.trace() - 1) / 2;
	return std::acos(std::max(-1.0, std::min(1.0, c)));
}

Mat3 rot_z(double a)
{
	Mat3 R;
	double c = std::cos(a), s = std::sin(a);
	R << c, -s, 0, s, c, 0, 0, 0, 1;
	return R;
}

Mat3 orthonormalize(const Mat3 &R)
{
	Eigen::JacobiSVD<Mat3> svd(R, Eigen::ComputeFullU | Eigen::ComputeFullV);
	Mat3 O = svd.matrixU() * svd.matrixV().transpose();
	if (O.determinant() < 0) {
		Mat3 U = svd.matrixU();
		U.col(2) = -U.col(2);
		O = U * svd.matrixV().transpose();
	}
	return O;
}

/* ---- sampling ---- */

/* Samples on a triangle at spacing <= h: a grid in the frame of its longest edge, plus the centroid when the
 * triangle is too small to hold a grid point. */
static void sample_triangle(const Vec3 &a0, const Vec3 &b0, const Vec3 &c0, double h, std::vector<float> &pts,
			    std::vector<float> &nrm, std::vector<uint32_t> &stri, uint32_t tri)
{
	Vec3 v[3] = { a0, b0, c0 };
	Vec3 n = (b0 - a0).cross(c0 - a0);
	double nn = n.norm();
	if (!(nn > 1e-12))
		return;
	n /= nn;
	int k = 0;
	double best = -1;
	for (int i = 0; i < 3; i++) {
		double l = (v[(i + 1) % 3] - v[i]).squaredNorm();
		if (l > best) {
			best = l;
			k = i;
		}
	}
	Vec3 a = v[k], b = v[(k + 1) % 3], c = v[(k + 2) % 3];
	double L = (b - a).norm();
	Vec3 u = (b - a) / L, w = n.cross(u);
	double cu = (c - a).dot(u), cw = (c - a).dot(w);
	if (cw < 0) {
		w = -w;
		cw = -cw;
	}
	int ni = std::max(1, (int)std::ceil(L / h)), nj = std::max(1, (int)std::ceil(cw / h));
	size_t before = pts.size();
	auto push = [&](const Vec3 &p) {
		for (int d = 0; d < 3; d++) {
			pts.push_back((float)p[d]);
			nrm.push_back((float)n[d]);
		}
		stri.push_back(tri);
	};
	for (int i = 0; i < ni; i++) {
		double x = (i + 0.5) * L / ni;
		double ymax = x <= cu ? (cu > 0 ? cw * x / cu : cw) : (L - cu > 0 ? cw * (L - x) / (L - cu) : cw);
		for (int j = 0; j < nj; j++) {
			double y = (j + 0.5) * cw / nj;
			if (y > ymax)
				break;
			push(a + x * u + y * w);
		}
	}
	if (pts.size() == before)
		push((a + b + c) / 3);
}

/* ---- exact closest points ---- */

/* Closest point on triangle abc to p (Ericson, Real-Time Collision Detection, 5.1.5); *inside when it lies in
 * the face's interior (not on an edge or a vertex). */
static inline void closest_tri(const float *a, const float *b, const float *c, const float *p, float out[3], bool *inside)
{
	float ab[3], ac[3], ap[3];
	for (int i = 0; i < 3; i++) {
		ab[i] = b[i] - a[i];
		ac[i] = c[i] - a[i];
		ap[i] = p[i] - a[i];
	}
	auto dot = [](const float *x, const float *y) { return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]; };
	*inside = false;
	float d1 = dot(ab, ap), d2 = dot(ac, ap);
	if (d1 <= 0 && d2 <= 0) {
		memcpy(out, a, 3 * sizeof(float));
		return;
	}
	float bp[3] = { p[0] - b[0], p[1] - b[1], p[2] - b[2] };
	float d3 = dot(ab, bp), d4 = dot(ac, bp);
	if (d3 >= 0 && d4 <= d3) {
		memcpy(out, b, 3 * sizeof(float));
		return;
	}
	float vc = d1 * d4 - d3 * d2;
	if (vc <= 0 && d1 >= 0 && d3 <= 0) {
		float v = d1 / (d1 - d3);
		for (int i = 0; i < 3; i++)
			out[i] = a[i] + v * ab[i];
		return;
	}
	float cp[3] = { p[0] - c[0], p[1] - c[1], p[2] - c[2] };
	float d5 = dot(ab, cp), d6 = dot(ac, cp);
	if (d6 >= 0 && d5 <= d6) {
		memcpy(out, c, 3 * sizeof(float));
		return;
	}
	float vb = d5 * d2 - d1 * d6;
	if (vb <= 0 && d2 >= 0 && d6 <= 0) {
		float w = d2 / (d2 - d6);
		for (int i = 0; i < 3; i++)
			out[i] = a[i] + w * ac[i];
		return;
	}
	float va = d3 * d6 - d5 * d4;
	if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
		float w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
		for (int i = 0; i < 3; i++)
			out[i] = b[i] + w * (c[i] - b[i]);
		return;
	}
	float den = 1 / (va + vb + vc), v = vb * den, w = vc * den;
	for (int i = 0; i < 3; i++)
		out[i] = a[i] + ab[i] * v + ac[i] * w;
	*inside = true;
}

/* The face normals and planes of m.tris. The normal is computed as closest_on_mesh did it in place, so the
 * answers stay the same to the last bit. */
static void face_planes(Model &m)
{
	const size_t nt = m.tris.size() / 9;
	m.tnrm.resize(4 * nt);
	m.tplane.resize(4 * nt);
	for (size_t t = 0; t < nt; t++) {
		const float *T = &m.tris[9 * t];
		float fn[3] = { (T[4] - T[1]) * (T[8] - T[2]) - (T[5] - T[2]) * (T[7] - T[1]),
				(T[5] - T[2]) * (T[6] - T[0]) - (T[3] - T[0]) * (T[8] - T[2]),
				(T[3] - T[0]) * (T[7] - T[1]) - (T[4] - T[1]) * (T[6] - T[0]) };
		float fl = std::sqrt(fn[0] * fn[0] + fn[1] * fn[1] + fn[2] * fn[2]);
		float *o = &m.tnrm[4 * t], *pl = &m.tplane[4 * t];
		memcpy(o, fn, sizeof fn);
		o[3] = fl;
		double u[3] = { fn[0] / (fl > 0 ? (double)fl : 1.0), fn[1] / (fl > 0 ? (double)fl : 1.0),
				fn[2] / (fl > 0 ? (double)fl : 1.0) };
		for (int i = 0; i < 3; i++)
			pl[i] = (float)u[i];
		pl[3] = (float)(u[0] * T[0] + u[1] * T[1] + u[2] * T[2]);
	}
}

bool closest_on_mesh(const Model &m, const float q[3], float c[3], float n[3], float *d, int32_t *hint)
{
	if (m.stri.empty())
		return false;
	int32_t si;
	if (hint && *hint >= 0) {
		if (!m.grid.inside(q[0], q[1], q[2]))
			return false;
		si = *hint;
		if (!m.flat[si] || m.near_edge[si]) /* on a flat facet's interior it still is (the pose moved little) */
			si = nearest_sample(m, q[0], q[1], q[2], si);
	} else {
		si = m.grid.lookup(q[0], q[1], q[2]);
		if (si < 0)
			return false;
		/* on a large flat facet, away from edges, the grid's sample is as good as the nearest: same plane */
		if (!m.flat[si] || m.near_edge[si])
			si = nearest_sample(m, q[0], q[1], q[2]);
	}
	if (hint)
		*hint = si;
	if (!m.near_edge[si]) {
		/* inside a face, away from its edges: the sample's own facet is the closest; its plane is exact */
		const float *sp = &m.pts[3 * (size_t)si], *sn = &m.nrm[3 * (size_t)si];
		float dd = sn[0] * (q[0] - sp[0]) + sn[1] * (q[1] - sp[1]) + sn[2] * (q[2] - sp[2]);
		for (int i = 0; i < 3; i++) {
			n[i] = sn[i];
			c[i] = q[i] - dd * sn[i];
		}
		*d = dd;
		return true;
	}
	uint32_t cand[9];
	int nc = 0;
	cand[nc++] = m.stri[si];
	for (int k = 0; k < 8; k++) {
		uint32_t t = m.stri[m.nbr[8 * (size_t)si + k]];
		bool dup = false;
		for (int j = 0; j < nc; j++)
			dup |= cand[j] == t;
		if (!dup)
			cand[nc++] = t;
	}
	float best = 1e30f;
	bool bin = false;
	uint32_t bt = cand[0];
	for (int j = 0; j < nc; j++) {
		/* q's distance to the triangle's plane bounds its distance to the triangle: a triangle whose plane is
		 * farther than the best so far cannot be closer. The 0.1 um margin is 25 times the rounding of either
		 * distance at the models' sizes, so the answer is the one testing every triangle gives. */
		const float *pl = &m.tplane[4 * (size_t)cand[j]];
		const float gap = std::fabs(pl[0] * q[0] + pl[1] * q[1] + pl[2] * q[2] - pl[3]) - 1e-4f;
		if (gap > 0 && gap * gap > best)
			continue;
		const float *T = &m.tris[9 * (size_t)cand[j]];
		float o[3];
		bool in;
		closest_tri(T, T + 3, T + 6, q, o, &in);
		float dd = (q[0] - o[0]) * (q[0] - o[0]) + (q[1] - o[1]) * (q[1] - o[1]) + (q[2] - o[2]) * (q[2] - o[2]);
		if (dd < best) {
			best = dd;
			bin = in;
			bt = cand[j];
			memcpy(c, o, sizeof o);
		}
	}
	float e[3] = { q[0] - c[0], q[1] - c[1], q[2] - c[2] }, l = std::sqrt(best);
	const float *fn = &m.tnrm[4 * (size_t)bt], fl = fn[3];
	if (bin || l < 1e-5f) {
		for (int i = 0; i < 3; i++)
			n[i] = fn[i] / (fl > 0 ? fl : 1);
		*d = n[0] * e[0] + n[1] * e[1] + n[2] * e[2];
	} else {
		/* beyond an edge or a vertex: the distance gradient points from the surface to q; outside or inside
		 * follows the face normal */
		float sgn = fn[0] * e[0] + fn[1] * e[1] + fn[2] * e[2] >= 0 ? 1.f : -1.f;
		for (int i = 0; i < 3; i++)
			n[i] = sgn * e[i] / l;
		*d = sgn * l;
	}
	return true;
}

/* ---- closest-sample grid ---- */

static int build_grid(Model &m, double spacing)
{
	size_t n = m.pts.size() / 3;
	Vec3 lo = Vec3::Constant(1e300), hi = Vec3::Constant(-1e300);
	for (size_t i = 0; i < n; i++)
		for (int d = 0; d < 3; d++) {
			lo[d] = std::min(lo[d], (double)m.pts[3 * i + d]);
			hi[d] = std::max(hi[d], (double)m.pts[3 * i + d]);
		}
	double margin = 12.0;
	lo.array() -= margin;
	hi.array() += margin;
	Vec3 ext = hi - lo;
	double cell = 1.0;
	/* keep the grid under ~8 M cells (32 MB) for large parts */
	while (std::ceil(ext[0] / cell) * std::ceil(ext[1] / cell) * std::ceil(ext[2] / cell) > 8e6)
		cell *= 1.25;
	ClosestGrid &g = m.grid;
	g.ox = (float)lo[0];
	g.oy = (float)lo[1];
	g.oz = (float)lo[2];
	g.cell = (float)cell;
	g.inv = (float)(1.0 / cell);
	g.nx = (int)std::ceil(ext[0] / cell);
	g.ny = (int)std::ceil(ext[1] / cell);
	g.nz = (int)std::ceil(ext[2] / cell);
	size_t nc = (size_t)g.nx * g.ny * g.nz;
	try {
		g.idx.assign(nc, -1);
	} catch (const std::bad_alloc &) {
		return cl_errorf(-ENOMEM, "match: model %s: out of memory for a %zu-cell grid", m.name.c_str(), nc);
	}
	std::vector<float> best(nc, 1e30f);
	auto centre = [&](int ix, int iy, int iz, float *c) {
		c[0] = g.ox + (ix + 0.5f) * g.cell;
		c[1] = g.oy + (iy + 0.5f) * g.cell;
		c[2] = g.oz + (iz + 0.5f) * g.cell;
	};
	for (size_t i = 0; i < n; i++) {
		const float *p = &m.pts[3 * i];
		int ix = (int)((p[0] - g.ox) * g.inv), iy = (int)((p[1] - g.oy) * g.inv), iz = (int)((p[2] - g.oz) * g.inv);
		size_t ci = ((size_t)iz * g.ny + iy) * g.nx + ix;
		float c[3];
		centre(ix, iy, iz, c);
		float d = (p[0] - c[0]) * (p[0] - c[0]) + (p[1] - c[1]) * (p[1] - c[1]) + (p[2] - c[2]) * (p[2] - c[2]);
		if (d < best[ci]) {
			best[ci] = d;
			g.idx[ci] = (int32_t)i;
		}
	}
	/* two raster passes (forward with the 13 earlier neighbours, backward with the 13 later), twice */
	int offs[13][3], k = 0;
	for (int dz = -1; dz <= 1; dz++)
		for (int dy = -1; dy <= 1; dy++)
			for (int dx = -1; dx <= 1; dx++)
				if (dz < 0 || (dz == 0 && (dy < 0 || (dy == 0 && dx < 0)))) {
					offs[k][0] = dx;
					offs[k][1] = dy;
					offs[k][2] = dz;
					k++;
				}
	for (int round = 0; round < 2; round++)
		for (int dir = 0; dir < 2; dir++) {
			int sgn = dir == 0 ? 1 : -1;
			for (int zz = 0; zz < g.nz; zz++) {
				int iz = dir == 0 ? zz : g.nz - 1 - zz;
				for (int yy = 0; yy < g.ny; yy++) {
					int iy = dir == 0 ? yy : g.ny - 1 - yy;
					for (int xx = 0; xx < g.nx; xx++) {
						int ix = dir == 0 ? xx : g.nx - 1 - xx;
						size_t ci = ((size_t)iz * g.ny + iy) * g.nx + ix;
						float c[3];
						centre(ix, iy, iz, c);
						for (int o = 0; o < 13; o++) {
							int jx = ix + sgn * offs[o][0], jy = iy + sgn * offs[o][1],
							    jz = iz + sgn * offs[o][2];
							if (jx < 0 || jy < 0 || jz < 0 || jx >= g.nx || jy >= g.ny || jz >= g.nz)
								continue;
							int32_t s = g.idx[((size_t)jz * g.ny + jy) * g.nx + jx];
							if (s < 0 || s == g.idx[ci])
								continue;
							const float *p = &m.pts[3 * (size_t)s];
							float d = (p[0] - c[0]) * (p[0] - c[0]) + (p[1] - c[1]) * (p[1] - c[1]) +
								  (p[2] - c[2]) * (p[2] - c[2]);
							if (d < best[ci]) {
								best[ci] = d;
								g.idx[ci] = s;
							}
						}
					}
				}
			}
		}
	m.lat_mm = 0.87 * cell + 0.5 * spacing;
	return 0;
}

/* The first of the samples in each cell of side `cell` (mm). */
static std::vector<float> thinned(const std::vector<float> &pts, double cell)
{
	const size_t n = pts.size() / 3;
	const double inv = 1 / cell;
	VoxHash h;
	h.reserve(n);
	std::vector<float> out;
	for (size_t i = 0; i < n; i++) {
		const float *p = &pts[3 * i];
		bool ins = false;
		h.insert(vox_key((int64_t)std::floor(p[0] * inv), (int64_t)std::floor(p[1] * inv), (int64_t)std::floor(p[2] * inv)),
			 0, &ins);
		if (ins)
			out.insert(out.end(), p, p + 3);
	}
	return out;
}

int model_finish(Model &m, double spacing)
{
	size_t n = m.pts.size() / 3;
	if (n < 10)
		return cl_errorf(-CL_EINVAL, "match: model %s: too few surface samples (%zu)", m.name.c_str(), n);
	Vec3 c = Vec3::Zero();
	for (size_t i = 0; i < n; i++)
		c += Vec3(m.pts[3 * i], m.pts[3 * i + 1], m.pts[3 * i + 2]);
	c /= (double)n;
	Mat3 C = Mat3::Zero();
	double r = 0;
	for (size_t i = 0; i < n; i++) {
		Vec3 d = Vec3(m.pts[3 * i], m.pts[3 * i + 1], m.pts[3 * i + 2]) - c;
		C += d * d.transpose();
		r = std::max(r, d.norm());
	}
	C /= (double)n;
	Eigen::SelfAdjointEigenSolver<Mat3> es(C);
	Mat3 U;
	U.col(0) = es.eigenvectors().col(2);
	U.col(1) = es.eigenvectors().col(1);
	U.col(2) = U.col(0).cross(U.col(1));
	m.centroid = c;
	m.pca = U;
	m.pca_val = Vec3(es.eigenvalues()[2], es.eigenvalues()[1], es.eigenvalues()[0]);
	m.radius = r;
	if (r > 2000)
		return cl_errorf(-CL_ERANGE, "match: model %s: %.0f mm across, larger than 2 m (not in mm?)",
				 m.name.c_str(), 2 * r);
	/* thinned samples for height maps */
	m.hm = thinned(m.pts, m.hm_cell);
	/* the neighbour graph: 8 nearest samples each (the sample itself excluded), and the edge flags from the
	 * samples within 1 mm */
	{
		const int k = 32;
		flann::Matrix<float> data(m.pts.data(), n, 3);
		flann::Index<flann::L2<float>> index(data, flann::KDTreeSingleIndexParams(12));
		index.buildIndex();
		std::vector<int> ids(n * k);
		std::vector<float> d2(n * k);
		flann::Matrix<int> mi(ids.data(), n, k);
		flann::Matrix<float> md(d2.data(), n, k);
		flann::SearchParams sp;
		sp.cores = 1;
		index.knnSearch(data, mi, md, k, sp);
		m.nbr.resize(8 * n);
		m.edge.assign(n, 0);
		const float cos30 = 0.866f, r2 = 0.3f;
		for (size_t i = 0; i < n; i++) {
			const float *ni = &m.nrm[3 * i];
			for (int j = 0; j < k; j++) {
				int o = ids[i * k + j];
				if (o < 0 || d2[i * k + j] > r2)
					continue;
				const float *no = &m.nrm[3 * (size_t)o];
				if (ni[0] * no[0] + ni[1] * no[1] + ni[2] * no[2] < cos30) {
					m.edge[i] = 1;
					break;
				}
			}
			int w = 0;
			for (int j = 0; j < k && w < 8; j++)
				if (ids[i * k + j] != (int)i && ids[i * k + j] >= 0)
					m.nbr[8 * i + w++] = ids[i * k + j];
			while (w < 8)
				m.nbr[8 * i + w++] = (int32_t)i;
		}
		/* flat: every neighbour on the same plane (a curved surface's facets differ by degrees) */
		m.flat.assign(n, 1);
		for (size_t i = 0; i < n; i++) {
			const float *ni = &m.nrm[3 * i], *pi = &m.pts[3 * i];
			for (int j = 0; j < 8 && m.flat[i]; j++) {
				const float *no = &m.nrm[3 * (size_t)m.nbr[8 * i + j]], *po = &m.pts[3 * (size_t)m.nbr[8 * i + j]];
				float off = ni[0] * (po[0] - pi[0]) + ni[1] * (po[1] - pi[1]) + ni[2] * (po[2] - pi[2]);
				if (ni[0] * no[0] + ni[1] * no[1] + ni[2] * no[2] < 0.99996f || std::fabs(off) > 1e-3f)
					m.flat[i] = 0;
			}
		}
		/* near an edge: the edge band grown by four steps over the neighbour graph (about 2 mm: farther than a
		 * grid cell's sample can be from the query's face) */
		m.near_edge = m.edge;
		for (int round = 0; round < 4; round++) {
			std::vector<uint8_t> grown(m.near_edge);
			for (size_t i = 0; i < n; i++)
				if (!grown[i])
					for (int j = 0; j < 8; j++)
						if (m.near_edge[m.nbr[8 * i + j]]) {
							grown[i] = 1;
							break;
						}
			m.near_edge.swap(grown);
		}
	}
	return build_grid(m, spacing);
}

/* The top-view footprint statistics of a resting face (centroid, principal axis, anisotropy, height). */
static void face_footprint(const Model &m, RestFace &f)
{
	size_t n = m.hm.size() / 3;
	double top = -1e300, sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
	/* top view on a 1 mm grid: one (the highest) sample per cell */
	VoxHash h;
	h.reserve(n);
	std::vector<Vec3> tops;
	for (size_t i = 0; i < n; i++) {
		Vec3 q = f.T_S_M * Vec3(m.hm[3 * i], m.hm[3 * i + 1], m.hm[3 * i + 2]);
		top = std::max(top, q[2]);
		bool ins = false;
		int32_t k = h.insert(vox_key((int64_t)std::floor(q[0]), (int64_t)std::floor(q[1]), 0), (int32_t)tops.size(),
				     &ins);
		if (ins)
			tops.push_back(q);
		else if (q[2] > tops[k][2])
			tops[k] = q;
	}
	for (const Vec3 &q : tops) {
		sx += q[0];
		sy += q[1];
	}
	double k = (double)std::max<size_t>(1, tops.size());
	sx /= k;
	sy /= k;
	double rmax = 0;
	for (const Vec3 &q : tops) {
		double dx = q[0] - sx, dy = q[1] - sy;
		sxx += dx * dx;
		syy += dy * dy;
		sxy += dx * dy;
		rmax = std::max(rmax, std::hypot(dx, dy));
	}
	f.height = top;
	f.top_cx = sx;
	f.top_cy = sy;
	f.top_angle = 0.5 * std::atan2(2 * sxy, sxx - syy);
	double tr = sxx + syy, det = sxx * syy - sxy * sxy;
	double disc = std::sqrt(std::max(0.0, tr * tr / 4 - det));
	double l1 = tr / 2 + disc, l2 = std::max(1e-9, tr / 2 - disc);
	f.aniso = std::sqrt(l1 / l2);
	(void)rmax;
}

static double footprint_radius(const Model &m, const RestFace &f)
{
	double r = 0;
	for (size_t i = 0; i < m.hm.size() / 3; i++) {
		Vec3 q = f.T_S_M * Vec3(m.hm[3 * i], m.hm[3 * i + 1], m.hm[3 * i + 2]);
		r = std::max(r, std::hypot(q[0] - f.top_cx, q[1] - f.top_cy));
	}
	return r;
}

/* Frame S of a face with outward normal n at support offset h (n . p = h on the face), com above the origin. */
static Pose face_frame(const Vec3 &n, double h, const Vec3 &com, const Mat3 &pca)
{
	Vec3 z = -n;
	/* x: the model's main axis projected on the face, for a reproducible frame */
	Vec3 x = pca.col(0) - pca.col(0).dot(z) * z;
	if (x.norm() < 1e-6)
		x = pca.col(1) - pca.col(1).dot(z) * z;
	x.normalize();
	Vec3 y = z.cross(x);
	Pose T;
	T.R.row(0) = x.transpose();
	T.R.row(1) = y.transpose();
	T.R.row(2) = z.transpose();
	Vec3 c = T.R * com;
	T.t = Vec3(-c[0], -c[1], h);
	return T;
}

static double cross2(const Eigen::Vector2d &o, const Eigen::Vector2d &a, const Eigen::Vector2d &b)
{
	return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
}

/* Convex hull (monotone chain), counter-clockwise. */
static std::vector<Eigen::Vector2d> hull2(std::vector<Eigen::Vector2d> p)
{
	std::sort(p.begin(), p.end(), [](const Eigen::Vector2d &a, const Eigen::Vector2d &b) {
		return a[0] < b[0] || (a[0] == b[0] && a[1] < b[1]);
	});
	if (p.size() < 3)
		return p;
	std::vector<Eigen::Vector2d> h(2 * p.size());
	size_t k = 0;
	for (size_t i = 0; i < p.size(); i++) {
		while (k >= 2 && cross2(h[k - 2], h[k - 1], p[i]) <= 0)
			k--;
		h[k++] = p[i];
	}
	for (size_t i = p.size() - 1, t = k + 1; i > 0; i--) {
		while (k >= t && cross2(h[k - 2], h[k - 1], p[i - 1]) <= 0)
			k--;
		h[k++] = p[i - 1];
	}
	h.resize(k - 1);
	return h;
}

/* Distance of the origin inside the convex polygon (negative outside), and its area. */
static double inside_margin(const std::vector<Eigen::Vector2d> &h, double *area)
{
	*area = 0;
	if (h.size() < 3)
		return -1;
	double m = 1e300;
	for (size_t i = 0; i < h.size(); i++) {
		const Eigen::Vector2d &a = h[i], &b = h[(i + 1) % h.size()];
		*area += 0.5 * (a[0] * b[1] - a[1] * b[0]);
		Eigen::Vector2d e = b - a;
		double l = e.norm();
		if (l < 1e-12)
			continue;
		m = std::min(m, (e[0] * (-a[1]) - e[1] * (-a[0])) / l);
	}
	return m;
}

/* The width of a convex polygon (its smallest extent over its edges' normals), and the direction of the edge
 * that gives it (the contact line's, for a thin one). */
static double contact_width(const std::vector<Eigen::Vector2d> &h, Eigen::Vector2d *along)
{
	double best = 1e300;
	*along = Eigen::Vector2d(1, 0);
	for (size_t i = 0; i < h.size(); i++) {
		Eigen::Vector2d e = h[(i + 1) % h.size()] - h[i];
		double l = e.norm();
		if (l < 1e-9)
			continue;
		e /= l;
		double w = 0;
		for (const Eigen::Vector2d &q : h)
			w = std::max(w, std::fabs(e[0] * (q[1] - h[i][1]) - e[1] * (q[0] - h[i][0])));
		if (w < best) {
			best = w;
			*along = e;
		}
	}
	return h.size() < 3 ? 0 : best;
}

static void keep_best_faces(Model &m, size_t max_faces)
{
	std::stable_sort(m.faces.begin(), m.faces.end(),
			 [](const RestFace &a, const RestFace &b) { return a.area > b.area; });
	if (m.faces.size() > max_faces)
		m.faces.resize(max_faces);
	m.radius_xy = 0;
	for (RestFace &f : m.faces) {
		face_footprint(m, f);
		m.radius_xy = std::max(m.radius_xy, footprint_radius(m, f));
	}
}

int model_from_mesh(Model &m, const cl_mesh *mesh)
{
	if (!mesh || !mesh->vertices || !mesh->triangles || mesh->n_triangles == 0 || mesh->n_vertices < 3)
		return cl_errorf(-CL_EINVAL, "match: model %s: empty mesh", m.name.c_str());
	for (uint32_t i = 0; i < 3 * mesh->n_vertices; i++)
		if (!std::isfinite(mesh->vertices[i]))
			return cl_errorf(-CL_EFORMAT, "match: model %s: vertex %u is not finite", m.name.c_str(), i / 3);
	for (uint32_t i = 0; i < 3 * mesh->n_triangles; i++)
		if (mesh->triangles[i] >= mesh->n_vertices)
			return cl_errorf(-CL_EFORMAT, "match: model %s: triangle %u uses vertex %u of %u", m.name.c_str(),
					 i / 3, mesh->triangles[i], mesh->n_vertices);
	auto V = [&](uint32_t i) {
		return Vec3(mesh->vertices[3 * i], mesh->vertices[3 * i + 1], mesh->vertices[3 * i + 2]);
	};
	double area = 0;
	for (uint32_t t = 0; t < mesh->n_triangles; t++) {
		const uint32_t *tr = &mesh->triangles[3 * t];
		area += 0.5 * (V(tr[1]) - V(tr[0])).cross(V(tr[2]) - V(tr[0])).norm();
	}
	if (!(area > 1e-6))
		return cl_errorf(-CL_EINVAL, "match: model %s: mesh has no area", m.name.c_str());
	m.area = area;
	/* ~300k samples at most, never coarser than needed for 1 mm cells */
	double h = std::max(0.35, std::sqrt(area / 300000.0));
	m.pts.clear();
	m.nrm.clear();
	m.stri.clear();
	m.tris.clear();
	for (uint32_t t = 0; t < mesh->n_triangles; t++) {
		const uint32_t *tr = &mesh->triangles[3 * t];
		sample_triangle(V(tr[0]), V(tr[1]), V(tr[2]), h, m.pts, m.nrm, m.stri, t);
		for (int k = 0; k < 3; k++)
			for (int d = 0; d < 3; d++)
				m.tris.push_back(mesh->vertices[3 * tr[k] + d]);
	}
	face_planes(m);
	double com[3];
	cl_mesh_centroid(mesh, com);
	m.com = Vec3(com[0], com[1], com[2]);
	int rc = model_finish(m, h);
	if (rc < 0)
		return rc;

	/* resting faces: planar groups of triangles (normals within 1 degree, one plane) on the convex hull whose
	 * contact polygon holds the centre of mass's projection */
	struct Group {
		Vec3 n;
		double h, area;
	};
	std::vector<Group> groups;
	const double cos1 = std::cos(M_PI / 180);
	std::vector<std::pair<double, uint32_t>> order;
	for (uint32_t t = 0; t < mesh->n_triangles; t++) {
		const uint32_t *tr = &mesh->triangles[3 * t];
		double a = 0.5 * (V(tr[1]) - V(tr[0])).cross(V(tr[2]) - V(tr[0])).norm();
		order.push_back({ -a, t });
	}
	std::sort(order.begin(), order.end());
	for (const auto &o : order) {
		const uint32_t *tr = &mesh->triangles[3 * o.second];
		Vec3 n = (V(tr[1]) - V(tr[0])).cross(V(tr[2]) - V(tr[0]));
		double a = 0.5 * n.norm();
		if (a < 1e-9)
			continue;
		n.normalize();
		double hh = n.dot(V(tr[0]));
		bool found = false;
		for (Group &g : groups)
			if (g.n.dot(n) > cos1 && std::fabs(g.h - hh) < 0.05) {
				g.area += a;
				found = true;
				break;
			}
		if (!found)
			groups.push_back({ n, hh, a });
	}
	for (const Group &g : groups) {
		if (g.area < 0.002 * area)
			continue;
		double hmax = -1e300;
		for (uint32_t i = 0; i < mesh->n_vertices; i++)
			hmax = std::max(hmax, g.n.dot(V(i)));
		if (hmax > g.h + 0.01)
			continue; /* not on the convex hull: the part cannot rest on it */
		Pose T = face_frame(g.n, g.h, m.com, m.pca);
		std::vector<Eigen::Vector2d> contact;
		for (uint32_t i = 0; i < mesh->n_vertices; i++)
			if (g.n.dot(V(i)) > g.h - 0.01) {
				Vec3 q = T * V(i);
				contact.push_back(Eigen::Vector2d(q[0], q[1]));
			}
		std::vector<Eigen::Vector2d> hull = hull2(contact);
		double carea = 0, margin = inside_margin(hull, &carea);
		if (margin <= 0)
			continue;
		RestFace f{};
		f.T_S_M = T;
		f.area = carea;
		Eigen::Vector2d along;
		if (contact_width(hull, &along) < 1.0) /* 1 mm: a 128-facet 16 mm cylinder's facets are 0.4 mm */
			f.roll_M = T.R.transpose() * Vec3(along[0], along[1], 0);
		m.faces.push_back(f);
	}
	keep_best_faces(m, 12);
	return 0;
}

int model_from_cloud(Model &m, const cl_cloud *cloud)
{
	if (!cloud || !cloud->xyz || cloud->n < 10)
		return cl_errorf(-CL_EINVAL, "match: model %s: cloud has fewer than 10 points", m.name.c_str());
	size_t n = cloud->n;
	for (size_t i = 0; i < 3 * n; i++)
		if (!std::isfinite(cloud->xyz[i]))
			return cl_errorf(-CL_EFORMAT, "match: model %s: point %zu is not finite", m.name.c_str(), i / 3);
	m.pts.assign(cloud->xyz, cloud->xyz + 3 * n);
	m.nrm.assign(3 * n, 0.f);
	Vec3 c = Vec3::Zero();
	for (size_t i = 0; i < n; i++)
		c += Vec3(m.pts[3 * i], m.pts[3 * i + 1], m.pts[3 * i + 2]);
	c /= (double)n;
	if (cloud->normals) {
		for (size_t i = 0; i < 3 * n; i++)
			m.nrm[i] = cloud->normals[i];
	} else {
		/* normals from the 12 nearest neighbours (FLANN kd-tree), oriented away from the centroid */
		const int k = 12;
		flann::Matrix<float> data(m.pts.data(), n, 3);
		flann::Index<flann::L2<float>> index(data, flann::KDTreeSingleIndexParams(12));
		index.buildIndex();
		std::vector<int> ids(n * k);
		std::vector<float> d2(n * k);
		flann::Matrix<int> mi(ids.data(), n, k);
		flann::Matrix<float> md(d2.data(), n, k);
		flann::SearchParams sp;
		sp.cores = 1;
		index.knnSearch(data, mi, md, k, sp);
		for (size_t i = 0; i < n; i++) {
			Vec3 mu = Vec3::Zero();
			for (int j = 0; j < k; j++)
				mu += Vec3(m.pts[3 * ids[i * k + j]], m.pts[3 * ids[i * k + j] + 1], m.pts[3 * ids[i * k + j] + 2]);
			mu /= k;
			Mat3 C = Mat3::Zero();
			for (int j = 0; j < k; j++) {
				Vec3 d = Vec3(m.pts[3 * ids[i * k + j]], m.pts[3 * ids[i * k + j] + 1],
					      m.pts[3 * ids[i * k + j] + 2]) - mu;
				C += d * d.transpose();
			}
			Eigen::SelfAdjointEigenSolver<Mat3> es(C);
			Vec3 nv = es.eigenvectors().col(0);
			if (nv.dot(Vec3(m.pts[3 * i], m.pts[3 * i + 1], m.pts[3 * i + 2]) - c) < 0)
				nv = -nv;
			for (int d = 0; d < 3; d++)
				m.nrm[3 * i + d] = (float)nv[d];
		}
	}
	for (size_t i = 0; i < n; i++) {
		float *nv = &m.nrm[3 * i];
		float l = std::sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2]);
		if (!(l > 1e-6f))
			return cl_errorf(-CL_EFORMAT, "match: model %s: normal of point %zu is zero", m.name.c_str(), i);
		for (int d = 0; d < 3; d++)
			nv[d] /= l;
	}
	/* mean spacing: the median nearest-sample distance is costly; estimate from the bbox and the count */
	m.com = c;
	int rc = model_finish(m, 0.5);
	if (rc < 0)
		return rc;
	/* area estimate: 1 mm^2 per sample thinned to one a 1 mm cell */
	m.area = (double)(thinned(m.pts, 1.0).size() / 3);
	/* resting faces from normal bins (~6 degrees): a bin holding >= 3 % of the points whose points lie on
	 * the support plane of their mean normal */
	VoxHash bins;
	bins.reserve(n);
	std::vector<Vec3> bsum;
	std::vector<int> bcount;
	const double q = 10.0; /* bin size ~ 1/q rad */
	for (size_t i = 0; i < n; i++) {
		const float *nv = &m.nrm[3 * i];
		bool ins = false;
		int32_t b = bins.insert(vox_key((int64_t)std::lround(nv[0] * q), (int64_t)std::lround(nv[1] * q),
						(int64_t)std::lround(nv[2] * q)),
					(int32_t)bsum.size(), &ins);
		if (ins) {
			bsum.push_back(Vec3::Zero());
			bcount.push_back(0);
		}
		bsum[b] += Vec3(nv[0], nv[1], nv[2]);
		bcount[b]++;
	}
	for (size_t b = 0; b < bsum.size(); b++) {
		if (bcount[b] < 0.03 * (double)n)
			continue;
		Vec3 nv = bsum[b].normalized();
		double hmax = -1e300;
		for (size_t i = 0; i < n; i++)
			hmax = std::max(hmax, nv.dot(Vec3(m.pts[3 * i], m.pts[3 * i + 1], m.pts[3 * i + 2])));
		RestFace f{};
		f.T_S_M = face_frame(nv, hmax, m.com, m.pca);
		f.area = bcount[b];
		m.faces.push_back(f);
	}
	keep_best_faces(m, 8);
	return 0;
}

void model_face_maps(Model &m, double cell)
{
	size_t n = m.hm.size() / 3;
	for (RestFace &f : m.faces) {
		std::vector<Vec3> q(n);
		double x0 = 1e300, y0 = 1e300, x1 = -1e300, y1 = -1e300;
		for (size_t i = 0; i < n; i++) {
			q[i] = f.T_S_M * Vec3(m.hm[3 * i], m.hm[3 * i + 1], m.hm[3 * i + 2]);
			x0 = std::min(x0, q[i][0]);
			y0 = std::min(y0, q[i][1]);
			x1 = std::max(x1, q[i][0]);
			y1 = std::max(y1, q[i][1]);
		}
		f.mcell = cell;
		f.mx0 = x0;
		f.my0 = y0;
		f.mw = (int)std::floor((x1 - x0) / cell) + 1;
		f.mh = (int)std::floor((y1 - y0) / cell) + 1;
		f.map.assign((size_t)f.mw * f.mh, NAN);
		for (const Vec3 &p : q) {
			int ix = (int)((p[0] - x0) / cell), iy = (int)((p[1] - y0) / cell);
			float &h = f.map[(size_t)iy * f.mw + ix];
			if (!(h >= p[2]))
				h = (float)p[2];
		}
		f.mcells = 0;
		std::vector<std::pair<float, int>> order;
		for (size_t i = 0; i < f.map.size(); i++)
			if (!std::isnan(f.map[i]))
				order.push_back({ f.map[i], (int)i });
		f.mcells = (int)order.size();
		std::sort(order.begin(), order.end());
		f.cz.clear();
		f.cx.clear();
		f.cy.clear();
		f.cin.clear();
		f.cix.clear();
		f.ciy.clear();
		auto defined = [&](int ix, int iy) {
			return ix >= 0 && iy >= 0 && ix < f.mw && iy < f.mh && !std::isnan(f.map[(size_t)iy * f.mw + ix]);
		};
		for (const auto &o : order) {
			int ix = o.second % f.mw, iy = o.second / f.mw;
			f.cin.push_back(defined(ix - 1, iy) && defined(ix + 1, iy) && defined(ix, iy - 1) && defined(ix, iy + 1));
			f.cz.push_back(o.first);
			f.cx.push_back((float)(f.mx0 + (o.second % f.mw + 0.5) * cell));
			f.cy.push_back((float)(f.my0 + (o.second / f.mw + 0.5) * cell));
			f.cix.push_back(ix);
			f.ciy.push_back(iy);
		}
	}
}

/* ---- symmetry ---- */

static Mat3 axis_rot(const Vec3 &a, double ang)
{
	return Eigen::AngleAxisd(ang, a.normalized()).toRotationMatrix();
}

int model_set_symmetry(Model &m, const cl_match_symmetry *sym)
{
	m.sym.assign(1, Mat3::Identity());
	m.sym_cont = false;
	if (!sym)
		return 0;
	if (sym->n_rotations < 0 || (sym->n_rotations > 0 && !sym->rotations))
		return cl_errorf(-CL_EINVAL, "match: model %s: symmetry: bad rotation list", m.name.c_str());
	for (int i = 0; i < sym->n_rotations; i++) {
		Mat3 R;
		for (int r = 0; r < 3; r++)
			for (int c = 0; c < 3; c++)
				R(r, c) = sym->rotations[i][3 * r + c];
		if (!R.allFinite() || (R * R.transpose() - Mat3::Identity()).norm() > 1e-6 ||
		    std::fabs(R.determinant() - 1) > 1e-6)
			return cl_errorf(-CL_EINVAL, "match: model %s: symmetry rotation %d is not a rotation",
					 m.name.c_str(), i);
		if ((R - Mat3::Identity()).norm() > 1e-9)
			m.sym.push_back(R);
	}
	if (sym->continuous) {
		Vec3 a(sym->axis[0], sym->axis[1], sym->axis[2]);
		if (!a.allFinite() || a.norm() < 1e-9)
			return cl_errorf(-CL_EINVAL, "match: model %s: symmetry axis is zero", m.name.c_str());
		m.sym_cont = true;
		m.sym_axis = a.normalized();
	}
	m.sym_center = Vec3(sym->center[0], sym->center[1], sym->center[2]);
	if (!m.sym_center.allFinite())
		return cl_errorf(-CL_EINVAL, "match: model %s: symmetry centre is not finite", m.name.c_str());
	return 0;
}

Pose nearest_equivalent(const Model &m, const Pose &T, const Mat3 &Rref)
{
	Mat3 best = T.R;
	double bt = -1e300;
	for (const Mat3 &S : m.sym) {
		Mat3 A = T.R * S;
		if (m.sym_cont) {
			/* maximise trace(Rref^T A Rot(a, phi)) over phi */
			const Vec3 &a = m.sym_axis;
			Mat3 B = Rref.transpose() * A, K;
			K << 0, -a[2], a[1], a[2], 0, -a[0], -a[1], a[0], 0;
			double aa = a.dot(B * a);
			double phi = std::atan2((B * K).trace(), B.trace() - aa);
			A = A * axis_rot(a, phi);
		}
		double t = (Rref.transpose() * A).trace();
		if (t > bt) {
			bt = t;
			best = A;
		}
	}
	/* T S with S = Trans(c) Rs Trans(-c): the centre c stays where T puts it */
	Pose out;
	out.R = best;
	out.t = T.R * m.sym_center + T.t - best * m.sym_center;
	return out;
}

void sym_distance(const Model &m, const Pose &a, const Pose &b, double *angle, double *trans)
{
	Pose A = nearest_equivalent(m, a, b.R);
	*angle = rot_angle(b.R.transpose() * A.R);
	*trans = (A.t - b.t).norm();
}

/* ---- the voxel hash ---- */

void VoxHash::reserve(size_t n)
{
	size_t cap = 16;
	while (cap < 2 * n + 16)
		cap <<= 1;
	keys.assign(cap, 0);
	vals.assign(cap, -1);
	mask = cap - 1;
}

static inline uint64_t mix(uint64_t k)
{
	k ^= k >> 33;
	k *= 0xff51afd7ed558ccdULL;
	k ^= k >> 33;
	return k;
}

int32_t VoxHash::insert(uint64_t key, int32_t next, bool *inserted)
{
	uint64_t k = key + 1;
	for (uint64_t i = mix(k) & mask;; i = (i + 1) & mask) {
		if (keys[i] == k) {
			*inserted = false;
			return vals[i];
		}
		if (keys[i] == 0) {
			keys[i] = k;
			vals[i] = next;
			*inserted = true;
			return next;
		}
	}
}

int32_t VoxHash::find(uint64_t key) const
{
	uint64_t k = key + 1;
	if (keys.empty())
		return -1;
	for (uint64_t i = mix(k) & mask;; i = (i + 1) & mask) {
		if (keys[i] == k)
			return vals[i];
		if (keys[i] == 0)
			return -1;
	}
}

} // namespace clm
