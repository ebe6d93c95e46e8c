// bench_kdtree: is nanoflann at least 2x faster than FLANN on the matcher's own kd-tree work? The project's
// rule is to switch libraries only if the replacement measures at least 2x faster on our work, so this times
// the place src/match uses a FLANN kd-tree, redone on synthetic data of the same size and shape, with each
// library configured as we would use it:
//
//   A. model load (src/match/model.cpp, the neighbour graph): a kd-tree over the model's surface samples
//      (flann::L2<float>, KDTreeSingleIndexParams(12)) and a 32-NN query for every sample, single thread.
//      Here: 50 000 random samples on the surface of a 120 x 80 x 8 mm box.
//   (B, the both-ways fine ICP's scene side, went with that ICP in session 10: the exact ICP alone fits both
//   benchmarks better. The kd-tree it had used, then a bucket grid 2.6x faster, went with it.)
//
// nanoflann: KDTreeSingleIndexAdaptor over a std::vector<float> of xyz, L2_Simple_Adaptor, DIM = 3 at compile
// time, the same leaf size as FLANN's (12), exact search (eps 0) like FLANN's single kd-tree.
// Both libraries get the same data; their results must agree (every neighbour's distance to 1e-5 mm, rank by
// rank, and each reported distance must be the true distance to the reported index; different indices at
// equal distances are ties, counted but allowed). Any mismatch: exit 1.
// Times: median of 9 repetitions (the libraries alternate) of the whole workload, kd-tree build
// included, std::chrono::steady_clock; query buffers and query points are prepared outside the timed region.
// Data: std::mt19937 seeded 1, so runs are repeatable.
//
// usage: bench_kdtree (no arguments; prints bench: lines, then a verdict line)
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

	const double fa = median(ta.flann), na = median(ta.nano);
	const double sa = fa / na;
	printf("# NANOFLANN_VERSION 0x%x, FLANN_VERSION_ %s\n", NANOFLANN_VERSION, FLANN_VERSION_);
	printf("# A: %zu model samples, %d-NN each, leaf 12, median of %d\n", nm, MODEL_K, reps_a);
	printf("bench: kdtree.flann_model_knn32_ms %.1f ms\n", fa);
	printf("bench: kdtree.nanoflann_model_knn32_ms %.1f ms\n", na);
	printf("bench: kdtree.model_speedup %.2f x\n", sa);
	printf("bench: kdtree.flann_model_build_ms %.2f ms\n", median(ta.flann_build));
	printf("bench: kdtree.nanoflann_model_build_ms %.2f ms\n", median(ta.nano_build));
	printf("bench: kdtree.queries_compared %ld count\n", check.compared);
	printf("bench: kdtree.index_ties %ld count\n", check.ties);
	printf("bench: kdtree.mismatches %ld count\n", check.mismatches);
	if (check.mismatches) {
		printf("# kdtree: FLANN and nanoflann disagree on %ld of %ld queries: the timings compare different "
		       "work\n",
		       check.mismatches, check.compared);
		return 1;
	}
	printf("# kdtree: nanoflann is %.2fx FLANN on model load (%s the 2x bar): %s\n", sa,
	       sa >= 2 ? "clears" : "does not clear", sa >= 2 ? "it clears the bar" : "keep FLANN");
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
