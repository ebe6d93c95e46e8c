/* Scene preprocessing: pallet removal, voxels, outlier removal, Euclidean clustering, the height map. */
#include "match_private.hpp"

#include "clampless/error.h"

#include <algorithm>
#include <cerrno>
#include <numeric>
#include <random>
#include <system_error>
#include <thread>

namespace clm {

/* fn(begin, end, part) over [0, n) in `parts` contiguous pieces, each on its own thread (the caller's the
 * first); few items stay on the caller's, and so does a piece whose thread cannot be started. The pieces must
 * not allocate (an exception there would end the process) and write only what is theirs. */
template <class F> static void split_run(size_t n, int parts, size_t min_piece, F fn)
{
	parts = (int)std::max<size_t>(1, std::min<size_t>((size_t)std::max(1, parts), n / min_piece));
	std::vector<std::thread> th;
	th.reserve((size_t)parts - 1);
	int k = 1;
	for (; k < parts; k++) {
		try {
			th.emplace_back([&fn, n, parts, k] { fn(n * k / parts, n * (k + 1) / parts, k); });
		} catch (const std::system_error &) {
			break;
		}
	}
	for (int j = k; j < parts; j++)
		fn(n * j / parts, n * (j + 1) / parts, j);
	fn(0, n / parts, 0);
	for (std::thread &t : th)
		t.join();
}

/* The pallet plane by RANSAC on a subsample (normal within 25 degrees of z), refined by least squares. */
static Pose fit_pallet(const cl_cloud *c, double eps, uint64_t seed)
{
	std::mt19937_64 rng(seed ^ 0x9e3779b97f4a7c15ULL);
	std::vector<Vec3> sub;
	size_t n = c->n, step = std::max<size_t>(1, n / 20000);
	for (size_t i = 0; i < n; i += step) {
		Vec3 p(c->xyz[3 * i], c->xyz[3 * i + 1], c->xyz[3 * i + 2]);
		if (p.allFinite())
			sub.push_back(p);
	}
	Pose T_P_Q;
	if (sub.size() < 3)
		return T_P_Q;
	std::uniform_int_distribution<size_t> pick(0, sub.size() - 1);
	Vec3 bn = Vec3::UnitZ();
	double bd = 0;
	size_t bestc = 0;
	for (int it = 0; it < 200; it++) {
		const Vec3 &a = sub[pick(rng)], &b = sub[pick(rng)], &d = sub[pick(rng)];
		Vec3 nv = (b - a).cross(d - a);
		if (nv.norm() < 1e-9)
			continue;
		nv.normalize();
		if (nv[2] < 0)
			nv = -nv;
		if (nv[2] < std::cos(25 * M_PI / 180))
			continue;
		double off = nv.dot(a);
		size_t cnt = 0;
		for (const Vec3 &p : sub)
			cnt += std::fabs(nv.dot(p) - off) <= eps;
		if (cnt > bestc) {
			bestc = cnt;
			bn = nv;
			bd = off;
		}
	}
	Vec3 mu = Vec3::Zero();
	size_t k = 0;
	for (const Vec3 &p : sub)
		if (std::fabs(bn.dot(p) - bd) <= eps) {
			mu += p;
			k++;
		}
	if (k >= 3) {
		mu /= (double)k;
		Mat3 C = Mat3::Zero();
		for (const Vec3 &p : sub)
			if (std::fabs(bn.dot(p) - bd) <= eps)
				C += (p - mu) * (p - mu).transpose();
		Eigen::SelfAdjointEigenSolver<Mat3> es(C);
		Vec3 nv = es.eigenvectors().col(0);
		if (nv[2] < 0)
			nv = -nv;
		bn = nv;
		bd = nv.dot(mu);
	}
	/* Q: z along the plane normal, x as close to P's x as possible, origin the foot of P's origin */
	Vec3 z = bn, x = (Vec3::UnitX() - Vec3::UnitX().dot(z) * z).normalized(), y = z.cross(x);
	T_P_Q.R.col(0) = x;
	T_P_Q.R.col(1) = y;
	T_P_Q.R.col(2) = z;
	T_P_Q.t = bd * z;
	return T_P_Q;
}

static int uf_find(std::vector<int32_t> &p, int32_t i)
{
	while (p[i] != i) {
		p[i] = p[p[i]];
		i = p[i];
	}
	return i;
}

int scene_build(Scene &s, const cl_match_params &prm, const cl_cloud *cloud, OutlierRef *ref)
{
	const double vox = prm.voxel_mm, inv = 1.0 / vox, eps = prm.pallet_eps_mm;
	s.voxel = vox;
	s.T_P_Q = prm.pallet_fit_plane ? fit_pallet(cloud, eps, prm.seed) : Pose();
	const Pose T_Q_P = s.T_P_Q.inverse();
	const bool ident = !prm.pallet_fit_plane;
	size_t n = cloud->n;
	std::vector<int32_t> pv(n, -2); /* voxel of each point; -1 pallet, -2 invalid */
	std::vector<uint32_t> cnt;
	std::vector<double> sum;
	/* a surface voxel holds ~16 points of a typical scan and the pallet none: grown below when short */
	s.hash.reserve(std::min<size_t>(n / 16 + 1024, 1u << 22));
	const double lim = (1 << 20) - 2;
	auto toq = [&](size_t i, float q[3]) {
		const float *p = &cloud->xyz[3 * i];
		if (ident) {
			q[0] = p[0];
			q[1] = p[1];
			q[2] = p[2];
		} else {
			Vec3 v = T_Q_P * Vec3(p[0], p[1], p[2]);
			q[0] = (float)v[0];
			q[1] = (float)v[1];
			q[2] = (float)v[2];
		}
	};
	size_t cap = s.hash.keys.size() / 2 - 8;
	/* a scan's consecutive points mostly share a voxel: the run's key spares the hash, and the run's count and
	 * sums stay in registers until it ends (adding into the arrays point by point waits on the last store) */
	uint64_t run_key = ~(uint64_t)0;
	int32_t run_v = -1;
	uint32_t run_n = 0;
	double run_s[3] = { 0, 0, 0 };
	auto end_run = [&]() {
		if (run_v < 0)
			return;
		cnt[(size_t)run_v] += run_n;
		for (int d = 0; d < 3; d++)
			sum[3 * (size_t)run_v + d] += run_s[d];
	};
	for (size_t i = 0; i < n; i++) {
		float q[3];
		toq(i, q);
		if (!(std::isfinite(q[0]) && std::isfinite(q[1]) && std::isfinite(q[2])))
			continue;
		if (q[2] <= eps) {
			pv[i] = -1;
			continue;
		}
		double fx = std::floor(q[0] * inv), fy = std::floor(q[1] * inv), fz = std::floor(q[2] * inv);
		if (std::fabs(fx) > lim || std::fabs(fy) > lim || std::fabs(fz) > lim)
			continue;
		const uint64_t key = vox_key((int64_t)fx, (int64_t)fy, (int64_t)fz);
		if (key != run_key) {
			end_run();
			if (cnt.size() >= cap) { /* more voxels than the table was sized for: grow it */
				VoxHash h2;
				h2.reserve(2 * cnt.size());
				for (size_t k = 0; k < s.hash.keys.size(); k++)
					if (s.hash.keys[k]) {
						bool ins;
						h2.insert(s.hash.keys[k] - 1, s.hash.vals[k], &ins);
					}
				s.hash = std::move(h2);
				cap = s.hash.keys.size() / 2 - 8;
			}
			bool ins = false;
			run_v = s.hash.insert(key, (int32_t)cnt.size(), &ins);
			run_key = key;
			run_n = 0;
			run_s[0] = run_s[1] = run_s[2] = 0;
			if (ins) {
				cnt.push_back(0);
				sum.insert(sum.end(), { 0.0, 0.0, 0.0 });
				s.vix.insert(s.vix.end(), { (int32_t)fx, (int32_t)fy, (int32_t)fz });
			}
		}
		run_n++;
		run_s[0] += q[0];
		run_s[1] += q[1];
		run_s[2] += q[2];
		pv[i] = run_v;
	}
	end_run();
	size_t nv = cnt.size();
	s.vc.resize(3 * nv);
	for (size_t v = 0; v < nv; v++)
		for (int d = 0; d < 3; d++)
			s.vc[3 * v + d] = (float)(sum[3 * v + d] / cnt[v]);
	/* raw points grouped by voxel (counting sort) */
	s.vstart.assign(nv + 1, 0);
	for (size_t v = 0; v < nv; v++)
		s.vstart[v + 1] = s.vstart[v] + cnt[v];
	s.raw.resize(3 * (size_t)s.vstart[nv]);
	{
		std::vector<uint32_t> fill(s.vstart.begin(), s.vstart.end() - 1);
		for (size_t i = 0; i < n; i++)
			if (pv[i] >= 0) {
				float q[3];
				toq(i, q);
				uint32_t k = fill[pv[i]]++;
				s.raw[3 * (size_t)k] = q[0];
				s.raw[3 * (size_t)k + 1] = q[1];
				s.raw[3 * (size_t)k + 2] = q[2];
			}
	}
	const double rad = cl_match_cluster_radius(&prm), rad2 = rad * rad;
	/* the voxels by column (x, y), each column's by height: a voxel's 26 neighbours are then in 9 short runs,
	 * found with 9 look-ups a column instead of 27 a voxel */
	VoxHash colhash;
	colhash.reserve(nv);
	std::vector<int32_t> vcol(nv);
	std::vector<uint32_t> cstart(1, 0);
	for (size_t v = 0; v < nv; v++) {
		bool ins;
		vcol[v] = colhash.insert(vox_key(s.vix[3 * v], s.vix[3 * v + 1], 0), (int32_t)cstart.size() - 1, &ins);
		if (ins)
			cstart.push_back(0);
		cstart[(size_t)vcol[v] + 1]++;
	}
	const size_t ncol = cstart.size() - 1;
	for (size_t c = 0; c < ncol; c++)
		cstart[c + 1] += cstart[c];
	std::vector<int32_t> cvox(nv);
	{
		std::vector<uint32_t> fill(cstart.begin(), cstart.end() - 1);
		for (size_t v = 0; v < nv; v++)
			cvox[fill[(size_t)vcol[v]]++] = (int32_t)v;
	}
	auto vz = [&](int32_t v) { return s.vix[3 * (size_t)v + 2]; };
	for (size_t c = 0; c < ncol; c++) /* a column holds a few voxels: insertion sort */
		for (uint32_t a = cstart[c] + 1; a < cstart[c + 1]; a++)
			for (uint32_t b = a; b > cstart[c] && vz(cvox[b - 1]) > vz(cvox[b]); b--)
				std::swap(cvox[b - 1], cvox[b]);
	/* outliers: too few raw points in the 3x3x3 block around a voxel, relative to the median block; and, while
	 * there, each voxel's 13 forward neighbours (half the 26: each pair once) within the cluster radius, for
	 * the clustering below */
	std::vector<uint32_t> block(nv, 0);
	std::vector<int32_t> fwd(13 * nv, -1);
	split_run(ncol, prm.threads, 256, [&](size_t b0, size_t e0, int) {
		for (size_t c = b0; c < e0; c++) {
			const int32_t cx = s.vix[3 * (size_t)cvox[cstart[c]]], cy = s.vix[3 * (size_t)cvox[cstart[c]] + 1];
			int32_t nb[9];
			uint32_t lo[9];
			for (int j = 0; j < 9; j++) {
				nb[j] = colhash.find(vox_key(cx + j % 3 - 1, cy + j / 3 - 1, 0));
				lo[j] = nb[j] >= 0 ? cstart[(size_t)nb[j]] : 0;
			}
			for (uint32_t a = cstart[c]; a < cstart[c + 1]; a++) {
				const int32_t v = cvox[a], z = vz(v);
				const float *pc = &s.vc[3 * (size_t)v];
				uint32_t b = 0;
				int nf = 0;
				for (int j = 0; j < 9; j++) {
					if (nb[j] < 0)
						continue;
					const int dx = j % 3 - 1, dy = j / 3 - 1;
					const uint32_t end = cstart[(size_t)nb[j] + 1];
					while (lo[j] < end && vz(cvox[lo[j]]) < z - 1) /* heights rise with a */
						lo[j]++;
					for (uint32_t k = lo[j]; k < end; k++) {
						const int32_t u = cvox[k], dz = vz(u) - z;
						if (dz > 1)
							break;
						b += cnt[(size_t)u];
						if (!(dz > 0 || (dz == 0 && (dy > 0 || (dy == 0 && dx > 0)))))
							continue;
						const float *pu = &s.vc[3 * (size_t)u];
						double d2 = (pc[0] - pu[0]) * (pc[0] - pu[0]) + (pc[1] - pu[1]) * (pc[1] - pu[1]) +
							    (pc[2] - pu[2]) * (pc[2] - pu[2]);
						if (d2 <= rad2)
							fwd[13 * (size_t)v + nf++] = u;
					}
				}
				block[(size_t)v] = b;
			}
		}
	});
	/* and voxels holding too few points of their own (stray points beside a surface). The references are
	 * point-weighted medians (the population of the voxel a typical point lies in), so that scattered
	 * outliers, each alone in its voxel, cannot drag the reference down however many voxels they fill. */
	auto weighted_median = [&](const std::vector<uint32_t> &val) {
		/* the values are point counts (at most n): a histogram of the weights, not a sort */
		uint32_t vmax = 0;
		uint64_t total = 0;
		for (size_t v = 0; v < nv; v++) {
			vmax = std::max(vmax, val[v]);
			total += cnt[v];
		}
		std::vector<uint64_t> w((size_t)vmax + 1, 0);
		for (size_t v = 0; v < nv; v++)
			w[val[v]] += cnt[v];
		uint64_t acc = 0;
		for (uint32_t x = 0; x <= vmax; x++) {
			acc += w[x];
			if (2 * acc >= total)
				return (double)x;
		}
		return 0.0;
	};
	double med, medc;
	if (ref && ref->set) {
		med = ref->block;
		medc = ref->count;
	} else {
		med = nv ? weighted_median(block) : 0;
		medc = nv ? weighted_median(cnt) : 0;
		if (ref) {
			ref->block = med;
			ref->count = medc;
			ref->voxels = nv;
		}
	}
	const double bmin = std::max(3.0, prm.outlier_ratio * med), cmin = prm.outlier_ratio * medc;
	s.vcluster.assign(nv, -1);
	std::vector<int32_t> parent(nv);
	std::iota(parent.begin(), parent.end(), 0);
	std::vector<char> good(nv);
	for (size_t v = 0; v < nv; v++)
		good[v] = block[v] >= bmin && cnt[v] >= cmin;
	for (size_t v = 0; v < nv; v++) {
		if (!good[v])
			continue;
		for (int k = 0; k < 13; k++) {
			int32_t u = fwd[13 * v + k];
			if (u < 0)
				break;
			if (!good[u])
				continue;
			int a = uf_find(parent, (int32_t)v), b = uf_find(parent, u);
			if (a != b)
				parent[std::max(a, b)] = std::min(a, b);
		}
	}
	std::vector<int32_t> root_cluster(nv, -1);
	std::vector<std::vector<int32_t>> groups;
	for (size_t v = 0; v < nv; v++) {
		if (!good[v])
			continue;
		int r = uf_find(parent, (int32_t)v);
		if (root_cluster[r] < 0) {
			root_cluster[r] = (int32_t)groups.size();
			groups.emplace_back();
		}
		groups[root_cluster[r]].push_back((int32_t)v);
	}
	std::stable_sort(groups.begin(), groups.end(),
			 [](const std::vector<int32_t> &a, const std::vector<int32_t> &b) { return a.size() > b.size(); });
	s.clusters.clear();
	for (auto &g : groups) {
		if ((int)g.size() < prm.min_cluster_voxels)
			continue;
		for (int32_t v : g)
			s.vcluster[v] = (int32_t)s.clusters.size();
		s.clusters.push_back(std::move(g));
	}
	/* height map over the kept voxels (and a margin), from kept points and pallet points */
	double lo[2] = { 1e300, 1e300 }, hi[2] = { -1e300, -1e300 };
	for (size_t v = 0; v < nv; v++)
		if (s.vcluster[v] >= 0)
			for (int d = 0; d < 2; d++) {
				lo[d] = std::min(lo[d], (double)s.vc[3 * v + d]);
				hi[d] = std::max(hi[d], (double)s.vc[3 * v + d]);
			}
	s.hnx = s.hny = 0;
	s.hmax.clear();
	if (lo[0] > hi[0])
		return 0;
	const double margin = 20;
	s.hx0 = std::floor((lo[0] - margin) * inv) * vox;
	s.hy0 = std::floor((lo[1] - margin) * inv) * vox;
	s.hnx = (int)std::ceil((hi[0] + margin - s.hx0) * inv) + 1;
	s.hny = (int)std::ceil((hi[1] + margin - s.hy0) * inv) + 1;
	if ((double)s.hnx * s.hny > 64e6)
		return cl_errorf(-CL_ERANGE, "match: the parts span %.0f x %.0f mm: more than the height map holds",
				 hi[0] - lo[0], hi[1] - lo[1]);
	s.hmax.assign((size_t)s.hnx * s.hny, NAN);
	auto put = [&](const float *q) {
		int ix = (int)std::floor((q[0] - s.hx0) * inv), iy = (int)std::floor((q[1] - s.hy0) * inv);
		if (ix < 0 || iy < 0 || ix >= s.hnx || iy >= s.hny)
			return;
		float &h = s.hmax[(size_t)iy * s.hnx + ix];
		h = !(h >= q[2]) ? q[2] : h; /* a select, not a branch (with the scan's noise a coin toss); NaN: none yet */
	};
	for (size_t v = 0; v < nv; v++)
		if (s.vcluster[v] >= 0)
			for (uint32_t k = s.vstart[v]; k < s.vstart[v + 1]; k++)
				put(&s.raw[3 * (size_t)k]);
	for (size_t i = 0; i < n; i++)
		if (pv[i] == -1) {
			float q[3];
			toq(i, q);
			put(q);
		}
	return 0;
}

} // namespace clm
