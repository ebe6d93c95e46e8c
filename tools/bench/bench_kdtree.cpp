// bench_kdtree: is nanoflann at least 2x faster than FLANN on the matcher's own kd-tree work? The project's
// rule is to switch libraries only if the replacement measures at least 2x faster on our work, so this times
// the two places src/match uses a FLANN kd-tree, redone on synthetic data of the same size and shape, with each
// library configured as we would use it:
//
//   A. model load (src/match/model.cpp, the neighbour graph): a kd-tree over the model's surface samples
//      (flann::L2<float>, KDTreeSingleIndexParams(12)) and a 32-NN query for every sample, single thread.
//      Here: 50 000 random samples on the surface of a 120 x 80 x 8 mm box.
//   B. the fine ICP's scene side (src/match/fit.cpp, icp_both_ways): a kd-tree over the part's scene points
//      (flann::L2_Simple<float>, KDTreeSingleIndexParams(10), after the copy FLANN's non-const Matrix needs),
//      200 2-NN queries once (the scan's spacing), then 8 rounds of 1-NN queries for 1 500 outline samples
//      near the points. Build cost counts: this happens once per fitted part. Here: 80 x 50 points on the top
//      face of a plate at 0.5 mm spacing with 0.05 mm noise in z, queried by samples of its outline moved by
//      a pose that converges round by round, as ICP's does.
//
// nanoflann: KDTreeSingleIndexAdaptor over a std::vector<float> of xyz, L2_Simple_Adaptor, DIM = 3 at compile
// time, the same leaf size as FLANN's (12 for A, 10 for B), exact search (eps 0) like FLANN's single kd-tree.
// Both libraries get the same data; their results must agree (every neighbour's distance to 1e-5 mm, rank by
// rank, and each reported distance must be the true distance to the reported index; different indices at
// equal distances are ties, counted but allowed). Any mismatch: exit 1.
// B once more with clm::PointGrid (src/match/match_private.hpp), the bucket grid that replaced FLANN in
// icp_both_ways: the same queries against FLANN's answers, each the same distance where FLANN's nearest is
// within the ICP's 1 mm reach and "none" only where it is beyond the grid's cube; timed against FLANN, build
// included (bench: kdtree.grid_icp_scene_speedup). FLANN stays at model load (A).
// Times: median of the repetitions (A 9, B 101; the libraries alternate) of the whole workload, kd-tree build
// included, std::chrono::steady_clock; query buffers and query points are prepared outside the timed region.
// Data: std::mt19937 seeded 1, so runs are repeatable.
//
// usage: bench_kdtree (no arguments; prints bench: lines, then a verdict line)
#include "../../src/match/match_private.hpp" /* clm::PointGrid */

#include <flann/flann.hpp>
#include <nanoflann.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <exception>
#include <random>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point t0)
{
	return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

double median(std::vector<double> v)
{
	if (v.empty())
		return NAN;
	std::sort(v.begin(), v.end());
	size_t h = v.size() / 2;
	return v.size() % 2 ? v[h] : 0.5 * (v[h - 1] + v[h]);
}

/* nanoflann's dataset interface over packed xyz */
struct Cloud {
	const std::vector<float> &xyz;
	size_t kdtree_get_point_count() const { return xyz.size() / 3; }
	float kdtree_get_pt(size_t i, size_t d) const { return xyz[3 * i + d]; }
	template <class BBox> bool kdtree_get_bbox(BBox &) const { return false; }
};
using NanoTree = nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<float, Cloud>, Cloud, 3, uint32_t>;

/* k neighbours per query from both libraries, row-major; FLANN's distances and nanoflann's are squared */
struct Result {
	std::vector<int> fi;
	std::vector<float> fd;
	std::vector<uint32_t> ni;
	std::vector<float> nd;
	void resize(size_t nq, size_t k)
	{
		fi.assign(nq * k, -1);
		fd.assign(nq * k, 0.f);
		ni.assign(nq * k, 0);
		nd.assign(nq * k, 0.f);
	}
};

struct Check {
	long compared = 0, mismatches = 0, ties = 0;
	long grid_compared = 0, grid_mismatches = 0;
};

double true_dist(const std::vector<float> &data, const float *q, size_t i)
{
	double s = 0;
	for (int d = 0; d < 3; d++) {
		double e = (double)q[d] - data[3 * i + d];
		s += e * e;
	}
	return std::sqrt(s);
}

/* Rank by rank: both distances within tol of each other and of the true distance to the index reported. */
void compare(const std::vector<float> &data, const std::vector<float> &queries, size_t k, const Result &r,
	     Check &c, const char *what)
{
	const double tol = 1e-5;
	const size_t nq = queries.size() / 3, n = data.size() / 3;
	for (size_t q = 0; q < nq; q++) {
		const float *qp = &queries[3 * q];
		bool bad = false, tie = false;
		for (size_t j = 0; j < k; j++) {
			size_t o = q * k + j;
			int fi = r.fi[o];
			uint32_t ni = r.ni[o];
			if (fi < 0 || (size_t)fi >= n || ni >= n) {
				bad = true;
				break;
			}
			double df = std::sqrt((double)r.fd[o]), dn = std::sqrt((double)r.nd[o]);
			if (std::fabs(df - dn) > tol || std::fabs(df - true_dist(data, qp, (size_t)fi)) > tol ||
			    std::fabs(dn - true_dist(data, qp, ni)) > tol) {
				bad = true;
				break;
			}
			if ((uint32_t)fi != ni)
				tie = true;
		}
		c.compared++;
		if (bad) {
			if (c.mismatches < 5)
				fprintf(stderr, "bench_kdtree: %s: query %zu: FLANN and nanoflann disagree\n", what, q);
			c.mismatches++;
		} else if (tie) {
			c.ties++;
		}
	}
}

/* ---- A: model load ---- */

std::vector<float> box_surface(std::mt19937 &rng, size_t n, float sx, float sy, float sz)
{
	const float hx = sx / 2, hy = sy / 2, hz = sz / 2;
	const double axy = sx * sy, axz = sx * sz, ayz = sy * sz, tot = 2 * (axy + axz + ayz);
	std::uniform_real_distribution<double> u01(0, 1);
	std::uniform_real_distribution<float> ux(-hx, hx), uy(-hy, hy), uz(-hz, hz);
	std::vector<float> p;
	p.reserve(3 * n);
	for (size_t i = 0; i < n; i++) {
		double a = u01(rng) * tot;
		float x, y, z;
		if (a < 2 * axy) {
			x = ux(rng), y = uy(rng), z = a < axy ? -hz : hz;
		} else if (a < 2 * (axy + axz)) {
			x = ux(rng), z = uz(rng), y = a < 2 * axy + axz ? -hy : hy;
		} else {
			y = uy(rng), z = uz(rng), x = a < 2 * (axy + axz) + ayz ? -hx : hx;
		}
		p.insert(p.end(), { x, y, z });
	}
	return p;
}

const int MODEL_K = 32;

/* Returns the whole workload's ms; *build_ms the kd-tree's part of it. */
double flann_model(std::vector<float> &pts, Result &r, double *build_ms)
{
	const size_t n = pts.size() / 3;
	Clock::time_point t0 = Clock::now();
	flann::Matrix<float> data(pts.data(), n, 3);
	flann::Index<flann::L2<float>> index(data, flann::KDTreeSingleIndexParams(12));
	index.buildIndex();
	*build_ms = ms_since(t0);
	flann::Matrix<int> mi(r.fi.data(), n, MODEL_K);
	flann::Matrix<float> md(r.fd.data(), n, MODEL_K);
	flann::SearchParams sp;
	sp.cores = 1;
	index.knnSearch(data, mi, md, MODEL_K, sp);
	return ms_since(t0);
}

double nano_model(const std::vector<float> &pts, Result &r, double *build_ms)
{
	const size_t n = pts.size() / 3;
	Clock::time_point t0 = Clock::now();
	Cloud cloud{ pts };
	NanoTree index(3, cloud,
		       nanoflann::KDTreeSingleIndexAdaptorParams(12, nanoflann::KDTreeSingleIndexAdaptorFlags::None));
	*build_ms = ms_since(t0);
	for (size_t i = 0; i < n; i++)
		index.knnSearch(&pts[3 * i], MODEL_K, &r.ni[i * MODEL_K], &r.nd[i * MODEL_K]);
	return ms_since(t0);
}

/* ---- B: the fine ICP's scene side ---- */

const int ICP_ROUNDS = 8;

struct IcpData {
	std::vector<float> scene;		     /* the part's scene points */
	std::vector<float> q2;			     /* the 2-NN queries (every n/200-th scene point) */
	std::vector<float> rounds[ICP_ROUNDS]; /* each round's outline samples, placed by that round's pose */
};

IcpData icp_data(std::mt19937 &rng)
{
	IcpData D;
	const int nx = 80, ny = 50;
	const float h = 0.5f, ztop = 8.f;
	std::normal_distribution<float> zn(0.f, 0.05f);
	for (int j = 0; j < ny; j++)
		for (int i = 0; i < nx; i++)
			D.scene.insert(D.scene.end(), { i * h, j * h, ztop + zn(rng) });
	const size_t n = D.scene.size() / 3;
	/* as fit.cpp: min(n, 200) queries at a stride of n / that */
	size_t ns = std::min<size_t>(n, 200), st = std::max<size_t>(1, n / ns);
	for (size_t i = 0; i < n && D.q2.size() < 3 * ns; i += st)
		D.q2.insert(D.q2.end(), &D.scene[3 * i], &D.scene[3 * i] + 3);
	/* the model's outline on its top face (the grid's extent plus half a spacing), 1 500 samples with a little
	 * jitter (surface samples near an edge, not on it) */
	const float x0 = -h / 2, y0 = -h / 2, x1 = (nx - 0.5f) * h, y1 = (ny - 0.5f) * h;
	const float w = x1 - x0, l = y1 - y0, per = 2 * (w + l);
	const int nout = 1500;
	std::uniform_real_distribution<float> jit(-0.05f, 0.05f);
	std::vector<float> outline;
	for (int s = 0; s < nout; s++) {
		float t = per * (s + 0.5f) / nout, x, y;
		if (t < w)
			x = x0 + t, y = y0;
		else if (t < w + l)
			x = x1, y = y0 + (t - w);
		else if (t < 2 * w + l)
			x = x1 - (t - w - l), y = y1;
		else
			x = x0, y = y1 - (t - 2 * w - l);
		outline.insert(outline.end(), { x + jit(rng), y + jit(rng), ztop + jit(rng) });
	}
	/* ICP converging: the pose error halves each round, from 0.6 deg of yaw and (0.6, -0.4, 0.05) mm */
	const float cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
	for (int r = 0; r < ICP_ROUNDS; r++) {
		double f = std::ldexp(1.0, -r), yaw = 0.6 * M_PI / 180 * f, c = std::cos(yaw), s = std::sin(yaw);
		double tx = 0.6 * f, ty = -0.4 * f, tz = 0.05 * f;
		for (int k = 0; k < nout; k++) {
			double x = outline[3 * k] - cx, y = outline[3 * k + 1] - cy;
			D.rounds[r].insert(D.rounds[r].end(), { (float)(cx + c * x - s * y + tx), (float)(cy + s * x + c * y + ty),
								(float)(outline[3 * k + 2] + tz) });
		}
	}
	return D;
}

struct IcpResult {
	Result nn2, nn1[ICP_ROUNDS];
	void resize(const IcpData &D)
	{
		nn2.resize(D.q2.size() / 3, 2);
		for (int r = 0; r < ICP_ROUNDS; r++)
			nn1[r].resize(D.rounds[r].size() / 3, 1);
	}
};

double flann_icp(const IcpData &D, IcpResult &R, double *build_ms)
{
	const size_t n = D.scene.size() / 3;
	Clock::time_point t0 = Clock::now();
	std::vector<float> data(D.scene); /* fit.cpp's copy: FLANN's Matrix wants a non-const pointer */
	flann::Matrix<float> dm(data.data(), n, 3);
	flann::Index<flann::L2_Simple<float>> kd(dm, flann::KDTreeSingleIndexParams(10));
	kd.buildIndex();
	*build_ms = ms_since(t0);
	flann::SearchParams sp(-1);
	sp.cores = 1;
	{
		size_t nq = D.q2.size() / 3;
		flann::Matrix<float> qm(const_cast<float *>(D.q2.data()), nq, 3);
		flann::Matrix<int> im(R.nn2.fi.data(), nq, 2);
		flann::Matrix<float> dmm(R.nn2.fd.data(), nq, 2);
		kd.knnSearch(qm, im, dmm, 2, sp);
	}
	for (int r = 0; r < ICP_ROUNDS; r++) {
		size_t nq = D.rounds[r].size() / 3;
		flann::Matrix<float> qm(const_cast<float *>(D.rounds[r].data()), nq, 3);
		flann::Matrix<int> im(R.nn1[r].fi.data(), nq, 1);
		flann::Matrix<float> dmm(R.nn1[r].fd.data(), nq, 1);
		kd.knnSearch(qm, im, dmm, 1, sp);
	}
	return ms_since(t0);
}

double nano_icp(const IcpData &D, IcpResult &R, double *build_ms)
{
	Clock::time_point t0 = Clock::now();
	Cloud cloud{ D.scene };
	NanoTree kd(3, cloud, nanoflann::KDTreeSingleIndexAdaptorParams(10, nanoflann::KDTreeSingleIndexAdaptorFlags::None));
	*build_ms = ms_since(t0);
	size_t nq2 = D.q2.size() / 3;
	for (size_t i = 0; i < nq2; i++)
		kd.knnSearch(&D.q2[3 * i], 2, &R.nn2.ni[2 * i], &R.nn2.nd[2 * i]);
	for (int r = 0; r < ICP_ROUNDS; r++) {
		const std::vector<float> &q = D.rounds[r];
		size_t nq = q.size() / 3;
		for (size_t i = 0; i < nq; i++)
			kd.knnSearch(&q[3 * i], 1, &R.nn1[r].ni[i], &R.nn1[r].nd[i]);
	}
	return ms_since(t0);
}

/* B with the matcher's own bucket grid (fit.cpp's icp_both_ways since it replaced FLANN there): nearest within
 * the search reach only, 1 mm (2 x the default inlier distance 0.5 mm), which is all the ICP asks for. */
const float GRID_REACH = 1.0f;

double grid_icp(const IcpData &D, IcpResult &R, double *build_ms)
{
	Clock::time_point t0 = Clock::now();
	clm::PointGrid g;
	g.build(D.scene.data(), D.scene.size() / 3, GRID_REACH);
	*build_ms = ms_since(t0);
	const size_t n2 = D.q2.size() / 3, st = std::max<size_t>(1, (D.scene.size() / 3) / n2);
	for (size_t i = 0; i < n2; i++) /* the 2-NN's second: the nearest other point (the queries are points) */
		R.nn2.ni[2 * i + 1] = (uint32_t)g.nearest(&D.q2[3 * i], &R.nn2.nd[2 * i + 1], (int64_t)(i * st));
	for (int r = 0; r < ICP_ROUNDS; r++) {
		const std::vector<float> &q = D.rounds[r];
		for (size_t i = 0; i < q.size() / 3; i++)
			R.nn1[r].ni[i] = (uint32_t)g.nearest(&q[3 * i], &R.nn1[r].nd[i]);
	}
	return ms_since(t0);
}

/* The grid against FLANN's answers (fd): the same distance where FLANN's is within the reach, none found
 * where it is beyond the grid's cube side. */
void compare_grid(const IcpData &D, const IcpResult &R, const clm::PointGrid &g, Check &c)
{
	const float side2 = g.h2, reach2 = GRID_REACH * GRID_REACH;
	auto one = [&](const float *q, float fd, uint32_t gi, float gd, const char *what, size_t k) {
		c.grid_compared++;
		bool found = (int32_t)gi >= 0, ok;
		if (fd <= reach2)
			ok = found && std::fabs(std::sqrt((double)gd) - std::sqrt((double)fd)) <= 1e-5 &&
			     std::fabs(std::sqrt((double)gd) - true_dist(D.scene, q, gi)) <= 1e-5;
		else
			ok = !found ? fd > side2 : std::fabs(std::sqrt((double)gd) - std::sqrt((double)fd)) <= 1e-5;
		if (!ok) {
			if (c.grid_mismatches < 5)
				fprintf(stderr, "bench_kdtree: %s: query %zu: FLANN and the grid disagree\n", what, k);
			c.grid_mismatches++;
		}
	};
	for (size_t i = 0; i < D.q2.size() / 3; i++)
		one(&D.q2[3 * i], R.nn2.fd[2 * i + 1], R.nn2.ni[2 * i + 1], R.nn2.nd[2 * i + 1], "icp 2-NN", i);
	for (int r = 0; r < ICP_ROUNDS; r++)
		for (size_t i = 0; i < D.rounds[r].size() / 3; i++)
			one(&D.rounds[r][3 * i], R.nn1[r].fd[i], R.nn1[r].ni[i], R.nn1[r].nd[i], "icp 1-NN", i);
}

struct Times {
	std::vector<double> flann, nano, flann_build, nano_build;
};

int run()
{
	std::mt19937 rng(1);
	Check check;

	/* A */
	std::vector<float> model = box_surface(rng, 50000, 120.f, 80.f, 8.f);
	const size_t nm = model.size() / 3;
	Result ra;
	ra.resize(nm, MODEL_K);
	Times ta;
	double b;
	flann_model(model, ra, &b); /* first runs: the check, and a warm-up */
	nano_model(model, ra, &b);
	compare(model, model, MODEL_K, ra, check, "model knn32");
	const int reps_a = 9;
	for (int i = 0; i < reps_a; i++) {
		double bf, bn;
		ta.flann.push_back(flann_model(model, ra, &bf));
		ta.nano.push_back(nano_model(model, ra, &bn));
		ta.flann_build.push_back(bf);
		ta.nano_build.push_back(bn);
	}

	/* B */
	IcpData D = icp_data(rng);
	IcpResult rb;
	rb.resize(D);
	flann_icp(D, rb, &b);
	nano_icp(D, rb, &b);
	compare(D.scene, D.q2, 2, rb.nn2, check, "icp 2-NN");
	for (int r = 0; r < ICP_ROUNDS; r++)
		compare(D.scene, D.rounds[r], 1, rb.nn1[r], check, "icp 1-NN");
	Times tb;
	const int reps_b = 101;
	for (int i = 0; i < reps_b; i++) {
		double bf, bn;
		tb.flann.push_back(flann_icp(D, rb, &bf));
		tb.nano.push_back(nano_icp(D, rb, &bn));
		tb.flann_build.push_back(bf);
		tb.nano_build.push_back(bn);
	}
	/* the grid: checked against FLANN's answers, then timed against FLANN alternately */
	{
		flann_icp(D, rb, &b);
		grid_icp(D, rb, &b);
		clm::PointGrid g;
		g.build(D.scene.data(), D.scene.size() / 3, GRID_REACH);
		compare_grid(D, rb, g, check);
	}
	std::vector<double> tg, tf2;
	for (int i = 0; i < reps_b; i++) {
		double bg;
		tf2.push_back(flann_icp(D, rb, &bg));
		tg.push_back(grid_icp(D, rb, &bg));
	}
	size_t nout = 0;
	for (int r = 0; r < ICP_ROUNDS; r++)
		nout += D.rounds[r].size() / 3;

	const double fa = median(ta.flann), na = median(ta.nano), fb = median(tb.flann), nb = median(tb.nano);
	const double sa = fa / na, sb = fb / nb;
	printf("# NANOFLANN_VERSION 0x%x, FLANN_VERSION_ %s\n", NANOFLANN_VERSION, FLANN_VERSION_);
	printf("# A: %zu model samples, %d-NN each, leaf 12, median of %d; B: %zu scene points, leaf 10, %zu 2-NN + "
	       "%zu 1-NN in %d rounds, median of %d\n",
	       nm, MODEL_K, reps_a, D.scene.size() / 3, D.q2.size() / 3, nout, ICP_ROUNDS, reps_b);
	printf("bench: kdtree.flann_model_knn32_ms %.1f ms\n", fa);
	printf("bench: kdtree.nanoflann_model_knn32_ms %.1f ms\n", na);
	printf("bench: kdtree.model_speedup %.2f x\n", sa);
	printf("bench: kdtree.flann_model_build_ms %.2f ms\n", median(ta.flann_build));
	printf("bench: kdtree.nanoflann_model_build_ms %.2f ms\n", median(ta.nano_build));
	printf("bench: kdtree.flann_icp_scene_ms %.3f ms\n", fb);
	printf("bench: kdtree.nanoflann_icp_scene_ms %.3f ms\n", nb);
	printf("bench: kdtree.icp_scene_speedup %.2f x\n", sb);
	printf("bench: kdtree.flann_icp_scene_build_ms %.3f ms\n", median(tb.flann_build));
	printf("bench: kdtree.nanoflann_icp_scene_build_ms %.3f ms\n", median(tb.nano_build));
	const double gb = median(tg), fb2 = median(tf2);
	printf("bench: kdtree.grid_icp_scene_ms %.3f ms\n", gb);
	printf("bench: kdtree.grid_icp_scene_speedup %.2f x\n", fb2 / gb);
	printf("bench: kdtree.grid_queries_compared %ld count\n", check.grid_compared);
	printf("bench: kdtree.grid_mismatches %ld count\n", check.grid_mismatches);
	printf("bench: kdtree.queries_compared %ld count\n", check.compared);
	printf("bench: kdtree.index_ties %ld count\n", check.ties);
	printf("bench: kdtree.mismatches %ld count\n", check.mismatches);
	if (check.grid_mismatches) {
		printf("# kdtree: FLANN and the grid disagree on %ld of %ld queries\n", check.grid_mismatches,
		       check.grid_compared);
		return 1;
	}
	if (check.mismatches) {
		printf("# kdtree: FLANN and nanoflann disagree on %ld of %ld queries: the timings compare different "
		       "work\n",
		       check.mismatches, check.compared);
		return 1;
	}
	printf("# kdtree: the bucket grid is %.2fx FLANN on the ICP scene side, same answers within its reach (%s the "
	       "2x bar): icp_both_ways uses it\n",
	       fb2 / gb, fb2 / gb >= 2 ? "clears" : "does not clear");
	const bool ok_a = sa >= 2, ok_b = sb >= 2;
	printf("# kdtree: nanoflann is %.2fx FLANN on model load (%s the 2x bar) and %.2fx on the ICP scene side "
	       "(%s the 2x bar): %s\n",
	       sa, ok_a ? "clears" : "does not clear", sb, ok_b ? "clears" : "does not clear",
	       ok_a && ok_b ? "it clears the bar on both workloads"
	       : ok_a || ok_b ? "it clears the bar on one workload only"
			      : "it clears the bar on neither workload: keep FLANN");
	return 0;
}

} // namespace

int main()
{
	try {
		return run();
	} catch (const std::exception &e) {
		fprintf(stderr, "bench_kdtree: %s\n", e.what());
	} catch (...) {
		fprintf(stderr, "bench_kdtree: unknown exception\n");
	}
	return 1;
}
