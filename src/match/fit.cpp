/* The per-cluster search: hypotheses (resting faces x yaw, PCA frames), scoring, ICP, the view checks. */
#include "match_private.hpp"

#include "clampless/log.h"

#include <algorithm>
#include <cstdlib>
#include <random>
#include <unordered_map>

namespace clm {

typedef Eigen::Matrix<double, 6, 6> Mat6;
typedef Eigen::Matrix<double, 6, 1> Vec6;

/* One step of a point-to-plane ICP from its normal equations (H: the upper triangle of J^T W J, row by row;
 * g = J^T W r; the unknowns a rotation omega about c and a translation v). rest: a part lying on that face moves
 * by yaw about z and x, y only; with roll, on a line contact (a cylinder on its side) it may also roll about the
 * line (the fine stages: the coarse ones keep the facet, whose roll is near enough there). Applies the step to T
 * (T_Q_M). 1 when the step is below 0.1 um and 1e-6 rad (converged), -1 when the system gave no
 * finite step, else 0. */
static int gauss_newton_step(const double H[21], const double g[6], const RestFace *rest, bool roll, const Vec3 &c,
			     Pose &T)
{
	Mat6 A;
	int k = 0;
	for (int a = 0; a < 6; a++)
		for (int b = a; b < 6; b++) {
			A(a, b) = H[k];
			A(b, a) = H[k];
			k++;
		}
	Vec6 gv;
	for (int a = 0; a < 6; a++)
		gv[a] = g[a];
	Vec6 x = Vec6::Zero();
	if (rest) {
		/* the motions it may make, as columns of B: solve in their span */
		Eigen::Matrix<double, 6, 4> B = Eigen::Matrix<double, 6, 4>::Zero();
		B(2, 0) = B(3, 1) = B(4, 2) = 1;
		int nb = 3;
		if (roll && rest->roll_M.squaredNorm() > 0) {
			Vec3 a = T.R * rest->roll_M;
			a[2] = 0; /* resting, the line is level */
			if (a.norm() > 0.5) {
				B.block<3, 1>(0, 3) = a.normalized();
				nb = 4;
			}
		}
		/* sized at most 6 x 4 on the stack: no allocation in the ICP's inner step */
		Eigen::Matrix<double, 6, Eigen::Dynamic, 0, 6, 4> Bk = B.leftCols(nb);
		Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, 4, 4> Ak = Bk.transpose() * A * Bk;
		Eigen::Matrix<double, Eigen::Dynamic, 1, 0, 4, 1> gk = Bk.transpose() * gv;
		Ak.diagonal().array() += 1e-6 * Ak.trace() / nb + 1e-12;
		x = Bk * Ak.ldlt().solve(gk);
	} else {
		A.diagonal().array() += 1e-6 * A.trace() / 6 + 1e-12;
		x = A.ldlt().solve(gv);
	}
	if (!x.allFinite())
		return -1;
	/* minimising sum w (r - J x)^2 gives J^T J x = J^T r */
	Vec3 w = x.head<3>(), v = x.tail<3>();
	double ang = w.norm();
	Mat3 Rd = ang > 1e-12 ? Mat3(Eigen::AngleAxisd(ang, w / ang)) : Mat3::Identity();
	T.R = Rd * T.R;
	T.t = Rd * (T.t - c) + c + v;
	return ang < 1e-6 && v.norm() < 1e-4 ? 1 : 0;
}

int icp(const Model &m, const float *pts, size_t n, size_t step, Pose &T, int iters, double dmax0, double dmax1,
	const RestFace *rest, double alpha, bool roll, double *held)
{
	int used = 0;
	if (step < 1)
		step = 1;
	/* rotations about the points' centroid keep the normal equations well conditioned */
	Vec3 c = Vec3::Zero();
	size_t nc = 0;
	for (size_t i = 0; i < n; i += step, nc++)
		c += Vec3(pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
	if (nc == 0)
		return 0;
	c /= (double)nc;
	const float cx = (float)c[0], cy = (float)c[1], cz = (float)c[2];
	std::vector<int32_t> hints;
	if (alpha >= 0 && !m.stri.empty())
		hints.assign(nc, -1);
	for (int it = 0; it < iters; it++) {
		double dmax = iters > 1 ? dmax0 * std::pow(dmax1 / dmax0, (double)it / (iters - 1)) : dmax1;
		Pose Ti = T.inverse(); /* T_M_Q */
		float R[9], t[3], Rq[9];
		for (int r = 0; r < 3; r++) {
			for (int k = 0; k < 3; k++) {
				R[3 * r + k] = (float)Ti.R(r, k);
				Rq[3 * r + k] = (float)T.R(r, k);
			}
			t[r] = (float)Ti.t[r];
		}
		const float inv2 = (float)(1.0 / (dmax * dmax)), dm = (float)dmax;
		double H[21] = { 0 }, g[6] = { 0 };
		used = 0;
		for (size_t i = 0, j = 0; i < n; i += step, j++) {
			const float *p = &pts[3 * i];
			float qx = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + t[0];
			float qy = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + t[1];
			float qz = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2];
			Corr cr;
			float ex = 0, ey = 0, ez = 0; /* p - s in Q, for the point-to-point part */
			bool p2p = false;
			float nex[3];
			if (alpha >= 0 && !m.stri.empty()) {
				/* exact: the closest point on the mesh, the distance gradient as the normal */
				float qq[3] = { qx, qy, qz }, cpt[3], d;
				if (!closest_on_mesh(m, qq, cpt, nex, &d, &hints[j]))
					continue;
				cr.n = nex;
				cr.dpl = d;
				cr.dist = std::fabs(d);
			} else if (alpha >= 0) {
				int32_t si = nearest_sample(m, qx, qy, qz);
				if (si < 0)
					continue;
				p2p = alpha > 0 && m.edge[si];
				const float *sp = &m.pts[3 * (size_t)si];
				cr.n = &m.nrm[3 * (size_t)si];
				float dx = qx - sp[0], dy = qy - sp[1], dz = qz - sp[2];
				cr.dpl = cr.n[0] * dx + cr.n[1] * dy + cr.n[2] * dz;
				cr.dist = std::sqrt(dx * dx + dy * dy + dz * dz);
				ex = Rq[0] * dx + Rq[1] * dy + Rq[2] * dz;
				ey = Rq[3] * dx + Rq[4] * dy + Rq[5] * dz;
				ez = Rq[6] * dx + Rq[7] * dy + Rq[8] * dz;
			} else if (!corr(m, qx, qy, qz, &cr)) {
				continue;
			}
			if (cr.dist > dm)
				continue;
			float u = 1 - cr.dist * cr.dist * inv2, w = u * u;
			const float *nm = cr.n;
			/* the normal in Q; the model moves by (omega about c, v): r' = r - ((p - c) x n) . omega - n . v */
			float nx = Rq[0] * nm[0] + Rq[1] * nm[1] + Rq[2] * nm[2];
			float ny = Rq[3] * nm[0] + Rq[4] * nm[1] + Rq[5] * nm[2];
			float nz = Rq[6] * nm[0] + Rq[7] * nm[1] + Rq[8] * nm[2];
			float px = p[0] - cx, py = p[1] - cy, pz = p[2] - cz;
			float wp = w;
			float J[6] = { py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx, nx, ny, nz };
			int k = 0;
			for (int a = 0; a < 6; a++) {
				float wa = wp * J[a];
				for (int b = a; b < 6; b++)
					H[k++] += wa * J[b];
				g[a] += wa * cr.dpl;
			}
			if (p2p) {
				/* point to point near the model's sharp edges (the outline of a face seen from above, a hole's
				 * rim): e' = e - omega x (p - c) - v, rows of [-[a]x, I]. Only there: on a face's interior its
				 * zero-mean tangential residual would only hold the pose where it is. */
				float wq = w * (float)alpha;
				const float Je[3][6] = { { 0, pz, -py, 1, 0, 0 }, { -pz, 0, px, 0, 1, 0 }, { py, -px, 0, 0, 0, 1 } };
				const float e[3] = { ex, ey, ez };
				for (int r = 0; r < 3; r++) {
					k = 0;
					for (int a = 0; a < 6; a++) {
						float wa = wq * Je[r][a];
						for (int b = a; b < 6; b++)
							H[k++] += wa * Je[r][b];
						g[a] += wa * e[r];
					}
				}
			}
			used++;
		}
		if (held) {
			/* H packs the upper triangle row by row over (omega, v): (3,3), (3,4), (4,4) are v's x, y block */
			const double a = H[15], b = H[16], d = H[18], tr = a + d;
			const double disc = std::sqrt(std::max(0.0, tr * tr / 4 - (a * d - b * b)));
			*held = tr > 0 ? (tr / 2 - disc) / (tr / 2 + disc) : 0;
		}
		if (used < 6)
			break;
		if (gauss_newton_step(H, g, rest, roll, c, T) != 0)
			break;
	}
	T.R = orthonormalize(T.R);
	return used;
}

double soft_score(const Model &m, const float *pts, size_t n, size_t step, const Pose &T, double tau, bool exact)
{
	exact = exact && !m.stri.empty(); /* a cloud model has no mesh: its grid is as exact as it gets */
	Pose Ti = T.inverse();
	float R[9], t[3];
	for (int r = 0; r < 3; r++) {
		for (int c = 0; c < 3; c++)
			R[3 * r + c] = (float)Ti.R(r, c);
		t[r] = (float)Ti.t[r];
	}
	const float inv2 = (float)(1.0 / (tau * tau));
	double s = 0;
	if (step < 1)
		step = 1;
	for (size_t i = 0; i < n; i += step) {
		const float *p = &pts[3 * i];
		float q[3] = { R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + t[0], R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + t[1],
			       R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2] };
		float dist;
		if (exact) {
			float c[3], nm[3];
			if (!closest_on_mesh(m, q, c, nm, &dist))
				continue;
		} else {
			Corr c;
			if (!corr(m, q[0], q[1], q[2], &c))
				continue;
			dist = c.dist;
		}
		float u = 1 - dist * dist * inv2;
		if (u > 0)
			s += u;
	}
	return s;
}

void view_check(const Model &m, const Scene &s, const Pose &T, ViewCheck *out)
{
	*out = ViewCheck();
	if (s.hnx == 0)
		return;
	const double inv = 1.0 / s.voxel;
	size_t n = m.hm.size() / 3;
	/* each sample's cell and height (the cell from its float coordinates, as it always was) */
	std::vector<int32_t> cxy(2 * n);
	std::vector<float> qz(n);
	int x0 = 1 << 30, y0 = 1 << 30, x1 = -(1 << 30), y1 = -(1 << 30);
	out->min_z = 1e300;
	for (size_t i = 0; i < n; i++) {
		Vec3 p = T * Vec3(m.hm[3 * i], m.hm[3 * i + 1], m.hm[3 * i + 2]);
		out->min_z = std::min(out->min_z, p[2]);
		const float qx = (float)p[0], qy = (float)p[1];
		qz[i] = (float)p[2];
		int ix = (int)std::floor((qx - s.hx0) * inv), iy = (int)std::floor((qy - s.hy0) * inv);
		cxy[2 * i] = ix;
		cxy[2 * i + 1] = iy;
		x0 = std::min(x0, ix);
		y0 = std::min(y0, iy);
		x1 = std::max(x1, ix);
		y1 = std::max(y1, iy);
	}
	x0--;
	y0--;
	x1++;
	y1++;
	int w = x1 - x0 + 1, h = y1 - y0 + 1;
	if (w <= 0 || h <= 0 || (double)w * h > 4e6)
		return;
	std::vector<float> hm((size_t)w * h, NAN);
	for (size_t i = 0; i < n; i++) {
		float &c = hm[(size_t)(cxy[2 * i + 1] - y0) * w + (cxy[2 * i] - x0)];
		if (!(c >= qz[i]))
			c = qz[i];
	}
	auto M = [&](int x, int y) -> float {
		if (x < 0 || y < 0 || x >= w || y >= h)
			return NAN;
		return hm[(size_t)y * w + x];
	};
	const int dx4[4] = { 1, -1, 0, 0 }, dy4[4] = { 0, 0, 1, -1 };
	int interior = 0, int_cov = 0, all_cov = 0;
	for (int y = 0; y < h; y++)
		for (int x = 0; x < w; x++) {
			float hmv = M(x, y);
			if (std::isnan(hmv))
				continue;
			out->footprint++;
			float hs = s.height(x + x0, y + y0);
			bool inner = true;
			for (int k = 0; k < 4; k++) {
				if (!std::isnan(M(x + dx4[k], y + dy4[k])))
					continue;
				inner = false;
				out->boundary++;
				float hn = s.height(x + dx4[k] + x0, y + dy4[k] + y0);
				if (hn >= hmv - 1.5f)
					out->continued++;
			}
			bool cov = !std::isnan(hs) && std::fabs(hs - hmv) <= 1.5f;
			all_cov += cov;
			if (inner) {
				interior++;
				int_cov += cov;
				if (!std::isnan(hs) && hs < hmv - 3.0f)
					out->see_through++;
			}
		}
	/* coverage and see-through on the interior (edge cells straddle the outline); all cells for tiny parts */
	if (interior >= 10) {
		out->covered = int_cov;
		out->footprint = interior;
	} else {
		out->covered = all_cov;
	}
}

namespace {

struct Cand {
	int model;
	Pose T; /* T_Q_M */
	double score;
	int face; /* the resting face it came from (refined on it: x, y, yaw), -1 for a PCA frame (free) */
};

/* The view check of a resting-face pose, quick enough for every hypothesis: the face's top-view cells against
 * the scene's height map. min(1, coverage / 0.6) * (1 - see-through fraction of the inner cells). Hypotheses
 * that explain every point of a fragment tie on their soft score; this is what tells them apart. */
double quick_view(const RestFace &f, const Scene &s, const Pose &T_Q_M)
{
	if (s.hnx == 0 || f.cz.empty())
		return 1;
	const Pose P = T_Q_M * f.T_S_M.inverse(); /* T_Q_S: a yaw and a translation */
	const double c = P.R(0, 0), sn = P.R(1, 0), inv = 1.0 / s.voxel;
	int cov = 0, see = 0, inner = 0;
	const size_t n = f.cz.size();
	for (size_t k = 0; k < n; k++) {
		double x = P.t[0] + c * f.cx[k] - sn * f.cy[k], y = P.t[1] + sn * f.cx[k] + c * f.cy[k], z = P.t[2] + f.cz[k];
		float hs = s.height((int)std::floor((x - s.hx0) * inv), (int)std::floor((y - s.hy0) * inv));
		if (std::isnan(hs))
			continue;
		cov += std::fabs(hs - z) <= 1.5;
		if (f.cin[k]) {
			inner++;
			see += hs < z - 3.0;
		}
	}
	return std::min(1.0, cov / (0.6 * n)) * (1 - (inner ? (double)see / inner : 0));
}

/* The lowest point of the model at T (over a subsample of its surface). */
double lowest(const Model &m, const Pose &T)
{
	size_t n = m.hm.size() / 3, step = std::max<size_t>(1, n / 600);
	double z = 1e300;
	const Vec3 r = T.R.row(2).transpose();
	for (size_t i = 0; i < n; i += step)
		z = std::min(z, r[0] * m.hm[3 * i] + r[1] * m.hm[3 * i + 1] + r[2] * m.hm[3 * i + 2]);
	return z + T.t[2];
}

struct RegionStats {
	Vec3 c;
	Mat3 U; /* principal axes, largest first, det +1 */
	double cx, cy, angle, aniso, top;
	size_t ncells; /* top-view cells */
};

RegionStats region_stats(const Scene &s, const std::vector<int32_t> &vox)
{
	RegionStats r;
	Vec3 c = Vec3::Zero();
	double top = -1e300;
	for (int32_t v : vox) {
		Vec3 p(s.vc[3 * v], s.vc[3 * v + 1], s.vc[3 * v + 2]);
		c += p;
		top = std::max(top, p[2]);
	}
	c /= (double)std::max<size_t>(1, vox.size());
	Mat3 C = Mat3::Zero();
	for (int32_t v : vox) {
		Vec3 d = Vec3(s.vc[3 * v], s.vc[3 * v + 1], s.vc[3 * v + 2]) - c;
		C += d * d.transpose();
	}
	Eigen::SelfAdjointEigenSolver<Mat3> es(C);
	r.U.col(0) = es.eigenvectors().col(2);
	r.U.col(1) = es.eigenvectors().col(1);
	r.U.col(2) = r.U.col(0).cross(r.U.col(1));
	r.c = c;
	/* the top: a high percentile, not the maximum (a stray point above the part must not set it) */
	{
		std::vector<float> zs;
		zs.reserve(vox.size());
		for (int32_t v : vox)
			zs.push_back(s.vc[3 * (size_t)v + 2]);
		size_t k = (size_t)(0.97 * (zs.size() - 1));
		std::nth_element(zs.begin(), zs.begin() + k, zs.end());
		top = zs.empty() ? top : zs[k];
	}
	r.top = top;
	/* the top view: one point per xy cell (the highest voxel), like the model's footprint statistics; walls
	 * seen from the side would otherwise weigh the visible edges twice */
	std::vector<std::pair<uint64_t, int32_t>> cells;
	cells.reserve(vox.size());
	for (int32_t v : vox)
		cells.push_back({ ((uint64_t)(uint32_t)s.vix[3 * (size_t)v] << 32) | (uint32_t)s.vix[3 * (size_t)v + 1], v });
	std::sort(cells.begin(), cells.end());
	std::vector<Eigen::Vector2d> tops;
	for (size_t i = 0; i < cells.size();) {
		size_t j = i;
		int32_t bv = cells[i].second;
		for (; j < cells.size() && cells[j].first == cells[i].first; j++)
			if (s.vc[3 * (size_t)cells[j].second + 2] > s.vc[3 * (size_t)bv + 2])
				bv = cells[j].second;
		tops.push_back(Eigen::Vector2d(s.vc[3 * (size_t)bv], s.vc[3 * (size_t)bv + 1]));
		i = j;
	}
	r.ncells = tops.size();
	Eigen::Vector2d m2 = Eigen::Vector2d::Zero();
	for (const auto &t : tops)
		m2 += t;
	m2 /= (double)std::max<size_t>(1, tops.size());
	double sxx = 0, syy = 0, sxy = 0;
	for (const auto &t : tops) {
		sxx += (t[0] - m2[0]) * (t[0] - m2[0]);
		syy += (t[1] - m2[1]) * (t[1] - m2[1]);
		sxy += (t[0] - m2[0]) * (t[1] - m2[1]);
	}
	r.cx = m2[0];
	r.cy = m2[1];
	r.angle = 0.5 * std::atan2(2 * sxy, sxx - syy);
	double tr = sxx + syy, det = sxx * syy - sxy * sxy, disc = std::sqrt(std::max(0.0, tr * tr / 4 - det));
	r.aniso = std::sqrt((tr / 2 + disc) / std::max(1e-9, tr / 2 - disc));
	return r;
}

bool distinct(const Model &m, const Pose &a, const Pose &b, double ang_rad, double trans_mm)
{
	double ang, tr;
	sym_distance(m, a, b, &ang, &tr);
	return ang > ang_rad || tr > trans_mm;
}

/* Voxel centroids of a set, as a packed array. */
std::vector<float> centroids(const Scene &s, const std::vector<int32_t> &vox, size_t max_n)
{
	size_t step = std::max<size_t>(1, (vox.size() + max_n - 1) / max_n);
	std::vector<float> out;
	out.reserve(3 * (vox.size() / step + 1));
	for (size_t i = 0; i < vox.size(); i += step)
		out.insert(out.end(), &s.vc[3 * (size_t)vox[i]], &s.vc[3 * (size_t)vox[i]] + 3);
	return out;
}

/* Translation votes for a fragment (a region smaller than the face's footprint): each point votes for the
 * offsets that put it on a map cell of its height; the peak, refined by the 3x3 mean around it. The points
 * are already rotated into the face's frame by -yaw. */
static bool vote_offset(const RestFace &f, const std::vector<Vec3> &pr, double *tx, double *ty)
{
	double px0 = 1e300, py0 = 1e300, px1 = -1e300, py1 = -1e300;
	for (const Vec3 &p : pr) {
		px0 = std::min(px0, p[0]);
		py0 = std::min(py0, p[1]);
		px1 = std::max(px1, p[0]);
		py1 = std::max(py1, p[1]);
	}
	const double c = f.mcell;
	double ax0 = px0 - (f.mx0 + f.mw * c) - c, ay0 = py0 - (f.my0 + f.mh * c) - c;
	int aw = (int)((px1 - f.mx0 - ax0) / c) + 3, ah = (int)((py1 - f.my0 - ay0) / c) + 3;
	if (aw <= 0 || ah <= 0 || (double)aw * ah > 4e6)
		return false;
	std::vector<uint16_t> acc((size_t)aw * ah, 0);
	const double ic = 1.0 / c;
	const int32_t *cix = f.cix.data(), *ciy = f.ciy.data();
	uint16_t *a = acc.data();
	for (const Vec3 &p : pr) {
		/* only the map cells of this point's height (the cells are sorted by height) */
		size_t lo = std::lower_bound(f.cz.begin(), f.cz.end(), (float)p[2] - 1.5f) - f.cz.begin();
		size_t hi = std::upper_bound(f.cz.begin(), f.cz.end(), (float)p[2] + 1.5f) - f.cz.begin();
		/* cell (ix, iy)'s centre on p is the offset p - centre, in accumulator cell (bx - ix, by - iy): an integer
		 * subtraction a vote. The box above keeps every vote a cell inside the accumulator: bx - ix lies in
		 * [1, aw - 2] (bx >= mw, ix < mw) */
		const int bx = (int)((p[0] - ax0 - f.mx0) * ic - 0.5), by = (int)((p[1] - ay0 - f.my0) * ic - 0.5);
		const int64_t base = (int64_t)by * aw + bx;
		/* a large face at one height (a plate's top): a spread subset of its cells votes as well (the peak and
		 * the background thin alike), at a fraction of the cost */
		const size_t stride = std::max<size_t>(1, (hi - lo) / 400);
		for (size_t k = lo; k < hi; k += stride)
			a[base - ((int64_t)ciy[k] * aw + cix[k])]++;
	}
	/* the peak of the 3x3 box sums: each row's 3-wide sums once, then three rows of those added */
	std::vector<int> row3((size_t)aw * ah, 0);
	for (int j = 0; j < ah; j++) {
		const uint16_t *r = &acc[(size_t)j * aw];
		int *o = &row3[(size_t)j * aw];
		for (int i = 1; i + 1 < aw; i++)
			o[i] = r[i - 1] + r[i] + r[i + 1];
	}
	int best = -1, bi = 0, bj = 0;
	for (int j = 1; j + 1 < ah; j++) {
		const int *r0 = &row3[(size_t)(j - 1) * aw], *r1 = r0 + aw, *r2 = r1 + aw;
		for (int i = 1; i + 1 < aw; i++) {
			int sum = r0[i] + r1[i] + r2[i];
			if (sum > best) {
				best = sum;
				bi = i;
				bj = j;
			}
		}
	}
	if (best <= 0)
		return false;
	double sx = 0, sy = 0, sw = 0;
	for (int dj = -1; dj <= 1; dj++)
		for (int di = -1; di <= 1; di++) {
			double w = acc[(size_t)(bj + dj) * aw + bi + di];
			sx += w * (ax0 + (bi + di + 0.5) * c);
			sy += w * (ay0 + (bj + dj + 0.5) * c);
			sw += w;
		}
	*tx = sx / sw;
	*ty = sy / sw;
	return true;
}

/* Hypotheses for one model on one region, each after a short ICP on a subsample, best first, distinct. */
void hypotheses(const Matcher &mt, int mi, const Scene &s, const std::vector<int32_t> &region, const RegionStats &rs,
		const std::vector<float> &sub, std::vector<Cand> &out, bool vote_all)
{
	const Model &m = mt.models[mi];
	const cl_match_params &p = mt.p;
	size_t ns = sub.size() / 3;
	const double vox = s.voxel, tau = std::max(1.0, 0.5 * vox);
	size_t rcells = rs.ncells; /* to tell a whole part from a fragment */
	std::vector<Cand> c;
	auto add = [&](const Pose &T, int face) {
		Pose X = T;
		bool planar = face >= 0;
		icp(m, sub.data(), ns, 1, X, 4, 4 * vox, 1.5 * vox, rest_of(m, face), -1);
		double sc = soft_score(m, sub.data(), ns, 1, X, tau);
		if (planar)
			sc *= quick_view(m.faces[face], s, X);
		/* the resting-face prior already here: of two near-identical poses the distinct-pose filter below
		 * keeps one, and a free one (a pin rolled about its axis) must not displace the resting one */
		if (!planar)
			sc *= 0.97;
		c.push_back({ mi, X, sc, face });
	};
	for (size_t fi = 0; fi < m.faces.size(); fi++) {
		const RestFace &f = m.faces[fi];
		bool fragment = vote_all || (double)rcells < 0.8 * f.mcells;
		if (vote_all) {
			/* several parts: the face's top height must be well populated somewhere in the region */
			int at = 0;
			for (int32_t v : region)
				at += std::fabs(s.vc[3 * (size_t)v + 2] - f.height) < 1.0;
			if (at < 0.1 * f.mcells)
				continue;
		} else if (std::fabs(f.height - rs.top) > std::max(2.5, 0.08 * f.height)) {
			/* lower than the face's top: a fragment of it only when the region's heights are heights the face
			 * has (an upright bracket's base leg, cut off from its upright's top by the wall no camera above
			 * sees) */
			if (rs.top > f.height + 2.5 || f.cz.empty() || (double)rcells > 1.1 * f.mcells)
				continue;
			size_t on = 0, tot = 0;
			for (size_t i = 0; i < region.size(); i += std::max<size_t>(1, region.size() / 200), tot++) {
				float z = s.vc[3 * (size_t)region[i] + 2];
				auto it = std::lower_bound(f.cz.begin(), f.cz.end(), z - 1.0f);
				on += it != f.cz.end() && *it <= z + 1.0f;
			}
			if (on < 0.9 * tot)
				continue;
			fragment = true;
		}
		std::vector<double> yaws;
		double y0 = rs.angle - f.top_angle;
		if (f.aniso > 1.15 && rs.aniso > 1.1) {
			yaws.push_back(y0);
			yaws.push_back(y0 + M_PI);
		}
		/* a round footprint says nothing about yaw: a finer sweep */
		int steps = f.aniso > 1.15 ? p.yaw_steps : std::max(3 * p.yaw_steps, 8);
		if (fragment)
			steps = std::max(steps, 24); /* a fragment's principal axis says little */
		for (int k = 0; k < steps; k++)
			yaws.push_back(y0 + (k + 0.5) * 2 * M_PI / steps);
		std::vector<Vec3> pr;
		std::vector<Pose> starts;
		for (double yaw : yaws) {
			Pose T;
			T.R = rot_z(yaw);
			if (fragment) {
				Mat3 Ri = T.R.transpose();
				pr.clear();
				size_t want = vote_all ? 120 : 64;
				for (size_t i = 0; i < region.size(); i += std::max<size_t>(1, region.size() / want))
					pr.push_back(Ri * Vec3(s.vc[3 * (size_t)region[i]], s.vc[3 * (size_t)region[i] + 1],
							       s.vc[3 * (size_t)region[i] + 2]));
				double tx, ty;
				if (!vote_offset(f, pr, &tx, &ty))
					continue;
				T.t = T.R * Vec3(tx, ty, 0);
			} else {
				Vec3 tc = T.R * Vec3(f.top_cx, f.top_cy, 0);
				T.t = Vec3(rs.cx - tc[0], rs.cy - tc[1], 0);
			}
			starts.push_back(T * f.T_S_M);
		}
		/* the short ICP only from the starts that already explain most (scored at twice the voxel): the
		 * others are other yaws of the same placement. Not on a round footprint: its yaw shows only after
		 * the ICP (a standing pin's flat). */
		const size_t keep = f.aniso < 1.15 ? starts.size() : 6;
		std::vector<std::pair<double, size_t>> pre;
		for (size_t k = 0; k < starts.size(); k++)
			pre.push_back({ -soft_score(m, sub.data(), ns, 1, starts[k], 2 * vox), k });
		std::stable_sort(pre.begin(), pre.end());
		for (size_t k = 0; k < pre.size() && k < keep; k++)
			add(starts[pre[k].second], (int)fi);
		starts.clear();
	}
	/* PCA frames: the four proper sign choices */
	const double sg[4][3] = { { 1, 1, 1 }, { 1, -1, -1 }, { -1, 1, -1 }, { -1, -1, 1 } };
	for (int k = 0; k < 4; k++) {
		Mat3 D = Vec3(sg[k][0], sg[k][1], sg[k][2]).asDiagonal();
		Pose T;
		T.R = rs.U * D * m.pca.transpose();
		T.t = rs.c - T.R * m.centroid;
		add(T, -1);
	}
	std::stable_sort(c.begin(), c.end(), [](const Cand &a, const Cand &b) { return a.score > b.score; });
	int kept = 0;
	for (const Cand &x : c) {
		bool dup = false;
		for (const Cand &y : out)
			if (y.model == mi && !distinct(m, x.T, y.T, 5 * M_PI / 180, 3.0)) {
				dup = true;
				break;
			}
		if (dup)
			continue;
		out.push_back(x);
		if (++kept >= p.keep_hypotheses)
			break;
	}
}

/* Full-resolution points near a pose: raw points of kept voxels whose centroid lies within 3 mm of the model.
 * Voxels near the model's sharp edges keep all their points (the outline is what fixes a part seen from above
 * in x, y and yaw: thinning it would widen the gaps the outline term reads); the others are thinned to about
 * max_n points. */
std::vector<float> near_points(const Model &m, const Scene &s, const Pose &T, size_t max_n)
{
	Pose Ti = T.inverse();
	Vec3 cq = T * m.centroid;
	double r2 = (m.radius + 3) * (m.radius + 3);
	std::vector<int32_t> vs;
	std::vector<char> at_edge;
	size_t inner = 0, edge = 0;
	size_t nv = s.vcluster.size();
	for (size_t v = 0; v < nv; v++) {
		if (s.vcluster[v] < 0)
			continue;
		const float *p = &s.vc[3 * v];
		double dx = p[0] - cq[0], dy = p[1] - cq[1], dz = p[2] - cq[2];
		if (dx * dx + dy * dy + dz * dz > r2)
			continue;
		Vec3 q = Ti * Vec3(p[0], p[1], p[2]);
		Corr c;
		if (!corr(m, (float)q[0], (float)q[1], (float)q[2], &c) || c.dist > 3.0f)
			continue;
		int32_t si = m.grid.lookup((float)q[0], (float)q[1], (float)q[2]);
		bool e = si >= 0 && !m.near_edge.empty() && m.near_edge[si];
		vs.push_back((int32_t)v);
		at_edge.push_back(e);
		(e ? edge : inner) += s.vstart[v + 1] - s.vstart[v];
	}
	size_t step = std::max<size_t>(1, (inner + max_n - 1) / std::max<size_t>(1, max_n));
	std::vector<float> out;
	out.reserve(3 * (inner / step + edge + 1));
	size_t k = 0;
	for (size_t j = 0; j < vs.size(); j++) {
		int32_t v = vs[j];
		for (uint32_t i = s.vstart[v]; i < s.vstart[v + 1]; i++)
			if (at_edge[j] || k++ % step == 0)
				out.insert(out.end(), &s.raw[3 * (size_t)i], &s.raw[3 * (size_t)i] + 3);
	}
	return out;
}

struct Fine {
	Pose T;
	std::vector<float> pts;
	double rms = 0, frac = 0, soft = 0;
	double held = 1; /* how well the points hold the part in x, y (icp's held) */
	int inliers = 0;
	ViewCheck vc;
};

} // namespace

bool surface_offset(const Model &m, const Pose &Ti, const float p[3], float *d, float n[3])
{
	Vec3 q = Ti * Vec3(p[0], p[1], p[2]);
	float qq[3] = { (float)q[0], (float)q[1], (float)q[2] }, c[3];
	if (!m.stri.empty())
		return closest_on_mesh(m, qq, c, n, d);
	Corr cr;
	if (!corr(m, qq[0], qq[1], qq[2], &cr))
		return false;
	*d = cr.dpl < 0 ? -cr.dist : cr.dist;
	memcpy(n, cr.n, 3 * sizeof(float));
	return true;
}

double yaw_slack(const Model &m, const std::vector<float> &pts, const Pose &T, Pose *centred)
{
	if (centred)
		*centred = T;
	const size_t n = pts.size() / 3;
	const float on_part = 0.5f; /* mm: a point of the part (and the cap of a point's squared distance) */
	const double limit = 12.8;  /* deg: the widest probe */
	if (n < 10)
		return limit;
	/* a part round about a vertical axis has no yaw to fix: every turn is the same pose */
	if (m.sym_cont && std::fabs((T.R * m.sym_axis).normalized()[2]) > std::cos(M_PI / 180))
		return 0;
	/* the points near the outline (their grid sample in the model's edge band), at most max_sel of them evenly
	 * (each then stands for `weight`), and their distance now */
	const size_t max_sel = 256;
	const Pose Ti = T.inverse();
	std::vector<size_t> band;
	Vec3 c = Vec3::Zero();
	for (size_t i = 0; i < n; i++) {
		const float *p = &pts[3 * i];
		c += Vec3(p[0], p[1], p[2]);
		Vec3 q = Ti * Vec3(p[0], p[1], p[2]);
		int32_t si = m.grid.lookup((float)q[0], (float)q[1], (float)q[2]);
		if (si >= 0 && m.near_edge[si])
			band.push_back(i);
	}
	c /= (double)n;
	const size_t stride = std::max<size_t>(1, (band.size() + max_sel - 1) / max_sel);
	std::vector<float> sel;
	std::vector<double> d0;
	for (size_t j = 0; j < band.size(); j += stride) {
		const float *p = &pts[3 * band[j]];
		float d, nm[3];
		if (!surface_offset(m, Ti, p, &d, nm) || std::fabs(d) > on_part)
			continue;
		sel.insert(sel.end(), p, p + 3);
		d0.push_back((double)d * d);
	}
	const double weight = (double)stride;
	/* a turn is told apart when its points' squared distances grow by more than 9 sigma^2 (the 3-sigma
	 * likelihood ratio of one parameter), sigma the fit's own residual there: a noisy outline holds the yaw
	 * less tightly than a clean one */
	double ss = 0;
	for (double d2 : d0)
		ss += d2;
	const double sigma2 = std::max(d0.empty() ? 0.0 : ss / (double)d0.size(), 0.02 * 0.02);
	const double cap2 = (double)on_part * on_part;
	/* the turned pose's squared distances grown, after the shift in x, y that suits it best (a turn about the
	 * wrong centre would show a shift the points refuse, not the turn) */
	auto grown = [&](Pose &X) {
		double g = 0;
		for (int it = 0; it < 3; it++) {
			const Pose Xi = X.inverse();
			double A[3] = { 0, 0, 0 }, b[2] = { 0, 0 };
			g = 0;
			for (size_t k = 0; k < d0.size(); k++) {
				float d, nm[3];
				if (!surface_offset(m, Xi, &sel[3 * k], &d, nm)) {
					g += cap2 - d0[k];
					continue;
				}
				g += std::min(cap2, (double)d * d) - d0[k];
				if (std::fabs(d) > 2 * on_part)
					continue;
				Vec3 nq = X.R * Vec3(nm[0], nm[1], nm[2]);
				double u = 1 - (double)d * d / (4 * cap2), w = u * u;
				A[0] += w * nq[0] * nq[0];
				A[1] += w * nq[0] * nq[1];
				A[2] += w * nq[1] * nq[1];
				b[0] += w * nq[0] * d;
				b[1] += w * nq[1] * d;
			}
			if (it == 2)
				break;
			double reg = 1e-6 * (A[0] + A[2]) + 1e-9, a0 = A[0] + reg, a2 = A[2] + reg;
			double det = a0 * a2 - A[1] * A[1];
			double vx = (a2 * b[0] - A[1] * b[1]) / det, vy = (a0 * b[1] - A[1] * b[0]) / det;
			if (!std::isfinite(vx) || !std::isfinite(vy))
				break;
			X.t[0] += vx;
			X.t[1] += vy;
		}
		return g * weight;
	};
	auto turned = [&](double deg) {
		Pose X = T;
		Mat3 Rz = rot_z(deg * M_PI / 180);
		X.R = Rz * T.R;
		X.t = Rz * (T.t - c) + c;
		return X;
	};
	double side[2] = { limit, limit };
	for (int sgn = 0; sgn < 2; sgn++)
		for (double deg = 0.1; deg <= limit; deg *= 2) {
			Pose X = turned(sgn ? -deg : deg);
			if (grown(X) > 9 * sigma2) {
				side[sgn] = deg / 2 < 0.1 ? 0 : deg / 2;
				break;
			}
		}
	/* the middle of the free range, settled in x, y like each probe: where the fit ended inside a flat valley
	 * is chance, its middle the least wrong (the free range's ends are known to a factor of 2) */
	if (centred && side[0] != side[1]) {
		*centred = turned(0.5 * (side[0] - side[1]));
		grown(*centred);
	}
	return std::max(side[0], side[1]);
}

namespace {

typedef std::vector<std::pair<int, Pose>> Found; /* the cluster's detections so far: model, T_Q_M */

/* Drop the points that lie on a part already found (within 0.3 mm of its surface, exactly): a touching
 * neighbour's edge would otherwise pull this part's outline towards it. */
void drop_owned(const Matcher &mt, const Found &found, std::vector<float> &pts)
{
	for (const auto &fd : found) {
		const Model &o = mt.models[fd.first];
		const Pose Oi = fd.second.inverse();
		const Vec3 oc = fd.second * o.centroid;
		const double r2 = (o.radius + 1) * (o.radius + 1);
		size_t w = 0;
		for (size_t i = 0; i < pts.size(); i += 3) {
			Vec3 p(pts[i], pts[i + 1], pts[i + 2]);
			bool owned = false;
			if ((p - oc).squaredNorm() <= r2) {
				float d, n[3];
				owned = surface_offset(o, Oi, &pts[i], &d, n) && std::fabs(d) < 0.3f;
			}
			if (!owned) {
				pts[w] = pts[i];
				pts[w + 1] = pts[i + 1];
				pts[w + 2] = pts[i + 2];
				w += 3;
			}
		}
		pts.resize(w);
	}
}

/* The fine stage from a pose near the truth: exact closest points on the mesh (the grid's lateral slack blurs
 * the outline by a millimetre), six steps, then the fit's statistics on the points near the result. Six: the
 * steps still move the pose by 0.02 mm at the fourth, and both benchmarks' errors fall up to the sixth (the
 * rendered scans' translation median 0.036 mm after 4, 0.030 after 5, 0.029 after 6); from the seventh on, a
 * standing pin whose flat the camera does not see turns on along its free yaw, past 10 degrees on one pallet. */
void polish(const Matcher &mt, int mi, const Scene &s, int face, const Found &found, Fine &f)
{
	const Model &m = mt.models[mi];
	const cl_match_params &p = mt.p;
	size_t n = f.pts.size() / 3;
	const RestFace *rest = rest_of(m, face);
	icp(m, f.pts.data(), n, 1, f.T, 6, 1.0, std::max(0.3, p.inlier_mm), rest, 0, true, &f.held);
	/* the points near the refined pose, once more */
	f.pts = near_points(m, s, f.T, (size_t)p.refine_max_points);
	drop_owned(mt, found, f.pts);
	n = f.pts.size() / 3;
	Pose Ti = f.T.inverse();
	double ss = 0;
	int in = 0;
	for (size_t i = 0; i < n; i++) {
		Vec3 q = Ti * Vec3(f.pts[3 * i], f.pts[3 * i + 1], f.pts[3 * i + 2]);
		Corr c;
		if (!corr(m, (float)q[0], (float)q[1], (float)q[2], &c) || c.dist > p.inlier_mm)
			continue;
		ss += (double)c.dpl * c.dpl;
		in++;
	}
	f.inliers = in;
	f.rms = in ? std::sqrt(ss / in) : 1e9;
	f.frac = n ? (double)in / n : 0;
	view_check(m, s, f.T, &f.vc);
}

void refine(const Matcher &mt, int mi, const Scene &s, const Pose &T0, int face, const Found &found, Fine &f)
{
	const Model &m = mt.models[mi];
	const cl_match_params &p = mt.p;
	const bool planar = face >= 0;
	f.T = T0;
	f.pts = near_points(m, s, f.T, (size_t)p.refine_max_points);
	drop_owned(mt, found, f.pts);
	size_t n = f.pts.size() / 3;
	bool scanned = planar && m.faces[face].aniso < 1.15 && n >= 50;
	if (scanned) {
		/* a round footprint (a pin on its end): its yaw hangs on a small feature (the flat) that the coarse
		 * stages, on voxel centroids, see only to ~10 degrees, and the fine ICP's basin is a few. Starts
		 * 2.5 degrees apart about the part's axis, each refined exactly on the full-resolution points. */
		const size_t step = std::max<size_t>(1, n / 300);
		Vec3 axis_pt = Vec3::Zero(); /* the points' centroid: the footprint's, whatever the model's */
		for (size_t i = 0; i < n; i++)
			axis_pt += Vec3(f.pts[3 * i], f.pts[3 * i + 1], f.pts[3 * i + 2]);
		axis_pt /= (double)n;
		auto turned = [&](const Pose &T, double deg) {
			Pose X = T;
			Mat3 Rz = rot_z(deg * M_PI / 180);
			X.R = Rz * X.R;
			X.t = Rz * (X.t - axis_pt) + axis_pt;
			return X;
		};
		/* the whole turn (the coarse stages can put the flat on the wrong side): 24 directions, each after a
		 * short exact ICP on a few points; the best two refined from three starts each */
		const size_t coarse = std::max<size_t>(1, n / 150);
		std::vector<std::pair<double, int>> turn;
		for (int k = 0; k < 24; k++) {
			Pose X = turned(f.T, 15.0 * k);
			icp(m, f.pts.data(), n, coarse, X, 3, 1.5, 0.6, &m.faces[face], 0);
			turn.push_back({ -soft_score(m, f.pts.data(), n, coarse, X, p.inlier_mm, true), k });
		}
		std::sort(turn.begin(), turn.end());
		Pose best_T = f.T;
		double best_s = -1;
		for (size_t t = 0; t < 2 && t < turn.size(); t++)
			for (int k = -1; k <= 1; k++) {
				Pose X = turned(f.T, 15.0 * turn[t].second + 5.0 * k);
				icp(m, f.pts.data(), n, step, X, 5, 1.5, std::max(0.3, p.inlier_mm), &m.faces[face], 0);
				double sc = soft_score(m, f.pts.data(), n, step, X, p.inlier_mm, true);
				if (sc > best_s) {
					best_s = sc;
					best_T = X;
				}
			}
		f.T = best_T;
	}
	/* the closest-sample grid first: its lateral slack widens the basin (after a yaw scan, which ran exact,
	 * it would only blur the outline the scan found) */
	if (!scanned)
		icp(m, f.pts.data(), n, 1, f.T, 6, 1.5, std::max(0.3, p.inlier_mm), rest_of(m, face), -1);
	polish(mt, mi, s, face, found, f);
}

/* A detection's pose and fit statistics from a fine fit (its model, margin and ambiguity set). */
void set_fit(const Matcher &mt, const Scene &s, const Fine &f, cl_detection *d)
{
	const cl_match_params &p = mt.p;
	Pose centred;
	d->yaw_slack_deg = yaw_slack(mt.models[d->model], f.pts, f.T, &centred);
	/* a yaw the data leave free by more than the cell accepts: the fit is never picked, and the middle of its
	 * free range is the better estimate for the log (within that range the points cannot tell) */
	const bool free_yaw = d->yaw_slack_deg > p.max_yaw_slack_deg;
	Pose TP = nearest_equivalent(mt.models[d->model], s.T_P_Q * (free_yaw ? centred : f.T), Mat3::Identity());
	d->T_P_M = tf_from_pose(TP);
	d->rms_mm = f.rms;
	d->inlier_frac = f.frac;
	d->n_inliers = f.inliers;
	d->coverage = f.vc.coverage();
	d->ambiguous = d->margin < p.ambiguity_margin || d->yaw_slack_deg > p.max_yaw_slack_deg;
	double cf = std::min(1.0, d->coverage / 0.6) * d->inlier_frac * std::exp(-std::pow(d->rms_mm / (2 * p.max_rms_mm), 2)) *
		    std::min(1.0, d->margin / (3 * std::max(1e-6, p.ambiguity_margin))) *
		    std::min(1.0, p.max_yaw_slack_deg / std::max(1e-6, d->yaw_slack_deg));
	d->confidence = std::max(0.0, std::min(1.0, cf));
}

/* The comparable score of a pose on a fixed point set: soft inliers less the see-through cells (in points). */
double final_score(const Model &m, const Scene &s, const std::vector<float> &pts, const Pose &T, double tau,
		   const ViewCheck &ref)
{
	ViewCheck vc;
	view_check(m, s, T, &vc);
	double per_cell = ref.covered ? (double)(pts.size() / 3) / ref.covered : 1;
	return soft_score(m, pts.data(), pts.size() / 3, 1, T, tau) - per_cell * vc.see_through;
}

std::vector<std::vector<int32_t>> components(const Scene &s, const std::vector<int32_t> &vox, int min_size)
{
	std::unordered_map<int32_t, int> local;
	for (size_t i = 0; i < vox.size(); i++)
		local[vox[i]] = (int)i;
	std::vector<int> comp(vox.size(), -1);
	std::vector<std::vector<int32_t>> out;
	std::vector<int> stack;
	for (size_t i = 0; i < vox.size(); i++) {
		if (comp[i] >= 0)
			continue;
		std::vector<int32_t> cur;
		comp[i] = 1;
		stack.push_back((int)i);
		while (!stack.empty()) {
			int k = stack.back();
			stack.pop_back();
			cur.push_back(vox[k]);
			const int32_t *c = &s.vix[3 * (size_t)vox[k]];
			for (int dz = -1; dz <= 1; dz++)
				for (int dy = -1; dy <= 1; dy++)
					for (int dx = -1; dx <= 1; dx++) {
						int32_t u = s.hash.find(vox_key(c[0] + dx, c[1] + dy, c[2] + dz));
						if (u < 0)
							continue;
						auto it = local.find(u);
						if (it == local.end() || comp[it->second] >= 0)
							continue;
						comp[it->second] = 1;
						stack.push_back(it->second);
					}
		}
		if ((int)cur.size() >= min_size)
			out.push_back(std::move(cur));
	}
	return out;
}

/* How many voxels of the set a model at T_Q_M explains (centroid within max(2 mm, a voxel) of its surface). */
size_t explained(const Model &m, const Scene &s, const Pose &T, const std::vector<int32_t> &set)
{
	Pose Ti = T.inverse();
	size_t n = 0;
	for (int32_t v : set)
		n += explains_voxel(m, s, Ti, v);
	return n;
}

/* The set and the voxels of other clusters within the model's radius of its centroid. */
std::vector<int32_t> with_neighbours(const Model &m, const Scene &s, int ci, const std::vector<int32_t> &set)
{
	const double r = m.radius;
	Vec3 c = Vec3::Zero();
	for (int32_t v : set)
		c += Vec3(s.vc[3 * (size_t)v], s.vc[3 * (size_t)v + 1], s.vc[3 * (size_t)v + 2]);
	c /= (double)std::max<size_t>(1, set.size());
	std::vector<int32_t> out(set);
	for (size_t v = 0; v < s.vcluster.size(); v++) {
		int32_t k = s.vcluster[v];
		if (k < 0 || k == ci)
			continue;
		Vec3 p(s.vc[3 * v], s.vc[3 * v + 1], s.vc[3 * v + 2]);
		if ((p - c).squaredNorm() <= r * r)
			out.push_back((int32_t)v);
	}
	return out;
}

} // namespace

void match_cluster(const Matcher &mt, const Scene &s, int ci, ClusterResult *out)
{
	const cl_match_params &p = mt.p;
	const std::vector<int32_t> &all = s.clusters[ci];
	std::vector<char> active(all.size(), 1);
	const double vox = s.voxel;
	Found found;
	std::vector<int> found_face;
	for (int round = 0; round < 16; round++) {
		std::vector<int32_t> A;
		for (size_t i = 0; i < all.size(); i++)
			if (active[i])
				A.push_back(all[i]);
		if ((int)A.size() < p.min_cluster_voxels)
			break;
		/* hypotheses from the whole set; when none is acceptable and the set may hold several parts, from local
		 * regions around random seeds as well (touching parts) */
		std::vector<Cand> cands;
		int chosen = -1, fallback = -1;
		Fine best, fallback_fit;
		std::vector<int32_t> joined; /* pass 2's set */
		for (int pass = 0; pass < 3 && chosen < 0; pass++) {
			/* pass 2: when the set fits a model but not cleanly, that model again on the set with the other
			 * clusters' voxels within its reach (a part split by occlusion: an upright bracket whose inner
			 * wall is hidden leaves its base and the wall's top apart, and the base alone fits a pose slid
			 * along it); only a clean fit of it is taken */
			if (pass == 2 && (fallback < 0 ||
					  (joined = with_neighbours(mt.models[cands[fallback].model], s, ci, A)).size() == A.size()))
				break;
			const std::vector<int32_t> &region = pass == 2 ? joined : A;
			size_t before = cands.size();
			/* the region's statistics and its 150 centroids for the short ICPs: once for all models */
			bool have_stats = false;
			RegionStats rs;
			std::vector<float> sub;
			for (int mi = 0; mi < (int)mt.models.size(); mi++) {
				const Model &m = mt.models[mi];
				if (pass == 2 && mi != cands[fallback].model)
					continue;
				/* pass 1 votes for the translation over the whole set (a Hough search over the model's
				 * footprint): it finds a part among others that centroids and principal axes cannot */
				if (pass == 1 && (double)A.size() < 1.3 * 0.6 * m.area / (vox * vox))
					continue;
				/* a set too small to cover min_coverage of the model's smallest top view (in voxels, with slack
				 * for walls and the band a neighbour's removal takes) cannot be accepted as this model: a
				 * plate's leftover stray voxels are not searched for plates */
				int min_cells = 0;
				for (const RestFace &f : m.faces)
					min_cells = min_cells ? std::min(min_cells, f.mcells) : f.mcells;
				if ((double)region.size() < 0.7 * p.min_coverage * min_cells)
					continue;
				if (!have_stats) {
					rs = region_stats(s, region);
					sub = centroids(s, region, 150);
					have_stats = true;
				}
				hypotheses(mt, mi, s, region, rs, sub, cands, pass == 1);
			}
			if (cands.size() == before)
				continue;
			/* coarse ICP on the whole set in two rounds: a few iterations for every new hypothesis, then the
			 * full count for the best few (over all models), scored there */
			std::vector<Cand> nc(cands.begin() + before, cands.end());
			cands.resize(before);
			std::vector<float> cs = centroids(s, region, 1000);
			size_t ncs = cs.size() / 3;
			const double tau = std::max(1.0, 0.5 * vox);
			for (Cand &c : nc) {
				icp(mt.models[c.model], cs.data(), ncs, 2, c.T, 4, 2 * vox, 1.5 * tau, rest_of(mt.models[c.model], c.face), -1);
				c.score = soft_score(mt.models[c.model], cs.data(), ncs, 2, c.T, tau);
				if (c.face >= 0)
					c.score *= quick_view(mt.models[c.model].faces[c.face], s, c.T);
				/* parts rest on the pallet: a floating or sunken pose is no candidate */
				if (std::fabs(lowest(mt.models[c.model], c.T)) > p.max_lift_mm + 2 * vox)
					c.score = -1;
			}
			std::stable_sort(nc.begin(), nc.end(), [](const Cand &a, const Cand &b) { return a.score > b.score; });
			if (nc.size() > (size_t)p.keep_hypotheses + 1)
				nc.resize((size_t)p.keep_hypotheses + 1);
			while (!nc.empty() && nc.back().score < 0)
				nc.pop_back();
			for (Cand &c : nc) {
				icp(mt.models[c.model], cs.data(), ncs, 2, c.T, p.icp_iterations, 1.5 * tau, tau,
				    rest_of(mt.models[c.model], c.face), -1);
				c.score = soft_score(mt.models[c.model], cs.data(), ncs, 1, c.T, tau);
				/* rank by what the model explains and how much of its own top view the scan shows: a large
				 * model over a small part explains every point but covers little */
				ViewCheck vc;
				view_check(mt.models[c.model], s, c.T, &vc);
				c.score *= std::min(1.0, vc.coverage() / 0.6) * (1 - vc.see_frac());
				/* the prior that a part lies on one of its resting faces: a free pose must explain clearly
				 * more to win (a round part's roll, say, is free to fit the noise) */
				if (c.face < 0)
					c.score *= 0.97;
				if (std::fabs(vc.min_z) > p.max_lift_mm + vox)
					c.score = 0;
			}
			std::stable_sort(nc.begin(), nc.end(), [](const Cand &a, const Cand &b) { return a.score > b.score; });
			if (cl_log_get_level() >= CL_LOG_DEBUG)
				for (size_t k = 0; k < nc.size(); k++)
					cl_debug("match: cluster %d round %d pass %d cand %zu: model %d score %.1f of %zu t %.2f %.2f %.2f",
						 ci, round, pass, k, nc[k].model, nc[k].score, ncs, nc[k].T.t[0], nc[k].T.t[1], nc[k].T.t[2]);
			/* the best acceptable of the first few */
			for (int k = 0; k < (int)nc.size() && k < 3; k++) {
				Fine f;
				refine(mt, nc[k].model, s, nc[k].T, nc[k].face, found, f);
				cl_debug("match: cluster %d cand %d fine: rms %.3f inliers %d frac %.2f cov %.2f see %.2f cont %.2f z %.2f",
					 ci, k, f.rms, f.inliers, f.frac, f.vc.coverage(), f.vc.see_frac(), f.vc.cont_frac(), f.vc.min_z);
				if (f.rms <= p.max_rms_mm && f.vc.coverage() >= p.min_coverage &&
				    f.vc.see_frac() <= p.max_see_through && f.vc.cont_frac() <= p.max_continuation &&
				    std::fabs(f.vc.min_z) <= p.max_lift_mm && f.inliers >= 50) {
					/* pass 0's hypotheses come from the whole set's centroid and axes: on a set of several
					 * touching parts a pose straddling two can pass, less cleanly than a part's own. Such
					 * a fit waits for pass 1's votes and is taken only when they find nothing. */
					bool clean = f.frac >= 0.93 && f.vc.see_frac() <= 0.02;
					/* pass 2's fit must be of this set's part, not only of a neighbour's: most of the set
					 * on it (an unknown object beside a plate stays unknown) */
					if (pass == 2 && explained(mt.models[nc[k].model], s, f.T, A) < 0.5 * A.size())
						continue;
					if ((pass == 0 || pass == 2) && !clean) {
						if (fallback < 0) {
							fallback = (int)cands.size() + k;
							fallback_fit = std::move(f);
						}
						continue;
					}
					chosen = (int)cands.size() + k;
					best = std::move(f);
					break;
				}
			}
			cands.insert(cands.end(), nc.begin(), nc.end());
		}
		if (chosen < 0 && fallback >= 0) {
			chosen = fallback;
			best = std::move(fallback_fit);
		}
		if (chosen < 0) {
			auto comps = components(s, A, p.min_cluster_voxels);
			for (auto &c : comps)
				out->leftovers.push_back(std::move(c));
			break;
		}
		const Model &bm = mt.models[cands[chosen].model];
		/* voxels this detection explains */
		Pose Bi = best.T.inverse();
		std::vector<char> expl(all.size(), 0);
		int n_expl = 0;
		for (size_t i = 0; i < all.size(); i++) {
			if (active[i] && explains_voxel(bm, s, Bi, all[i])) {
				expl[i] = 1;
				n_expl++;
			}
		}
		/* ambiguity: the best other candidate that is a distinct pose (or another model) explaining the same
		 * voxels, refined and scored on the same points */
		double s1 = final_score(bm, s, best.pts, best.T, p.inlier_mm, best.vc), s2 = 0;
		for (int k = 0; k < (int)cands.size(); k++) {
			if (k == chosen)
				continue;
			const Cand &c = cands[k];
			const Model &cm = mt.models[c.model];
			if (c.model == cands[chosen].model && !distinct(bm, c.T, best.T, 3 * M_PI / 180, 2.0))
				continue;
			Pose Ci = c.T.inverse();
			int shared = 0, mine = 0;
			for (size_t i = 0; i < all.size(); i++) {
				if (active[i] && explains_voxel(cm, s, Ci, all[i])) {
					mine++;
					shared += expl[i];
				}
			}
			if (mine == 0 || shared < 0.5 * mine)
				continue;
			Pose T2 = c.T;
			icp(cm, best.pts.data(), best.pts.size() / 3, 2, T2, 6, 1.5, std::max(0.3, p.inlier_mm), rest_of(cm, c.face), -1);
			if (c.model == cands[chosen].model && !distinct(bm, T2, best.T, 3 * M_PI / 180, 2.0))
				continue;
			/* a pose sunk into the pallet is no rival (a pin on its flat, rolled about its axis, fits the
			 * visible half of the cylinder as well, but its flat's edge would be under the pallet's top) */
			if (lowest(cm, T2) < -0.25)
				continue;
			s2 = std::max(s2, final_score(cm, s, best.pts, T2, p.inlier_mm, best.vc));
			break;
		}
		cl_debug("match: cluster %d: s1 %.1f s2 %.1f", ci, s1, s2);
		cl_detection d{};
		d.model = cands[chosen].model;
		d.margin = s1 > 0 ? std::max(0.0, std::min(1.0, 1 - s2 / s1)) : 0;
		d.cluster = ci;
		set_fit(mt, s, best, &d);
		out->dets.push_back(d);
		out->held.push_back(best.held);
		found.push_back({ cands[chosen].model, best.T });
		found_face.push_back(cands[chosen].face);
		if (n_expl == 0)
			break;
		for (size_t i = 0; i < all.size(); i++)
			if (expl[i])
				active[i] = 0;
	}
	/* touching parts: each was fitted knowing only the parts found before it, so a neighbour found later may
	 * have lent it its edge. Once all are known, each is polished again without its neighbours' points. */
	if (found.size() > 1) {
		size_t first = out->dets.size() - found.size();
		for (size_t i = 0; i < found.size(); i++) {
			Found others;
			for (size_t j = 0; j < found.size(); j++)
				if (j != i)
					others.push_back(found[j]);
			Fine f;
			f.T = found[i].second;
			const Model &m = mt.models[found[i].first];
			f.pts = near_points(m, s, f.T, (size_t)p.refine_max_points);
			drop_owned(mt, others, f.pts);
			polish(mt, found[i].first, s, found_face[i], others, f);
			if (f.rms <= p.max_rms_mm && f.inliers >= 50) {
				found[i].second = f.T;
				set_fit(mt, s, f, &out->dets[first + i]);
				out->held[first + i] = f.held;
			}
		}
	}
}

} // namespace clm
