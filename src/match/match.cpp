/* The matcher's C interface: models, the run over clusters on a thread pool, merging, JSON. */
#include "match_private.hpp"

#include "clampless/error.h"
#include "clampless/log.h"

#include <jansson.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <new>
#include <numeric>
#include <system_error>
#include <thread>

using namespace clm;

extern "C" {

void cl_match_params_default(cl_match_params *p)
{
	if (!p)
		return;
	*p = cl_match_params{};
	p->voxel_mm = 2.0;
	p->pallet_eps_mm = 0.5;
	p->pallet_fit_plane = false;
	p->outlier_ratio = 0.1;
	p->cluster_radius_mm = 0;
	p->min_cluster_voxels = 15;
	p->yaw_steps = 12;
	p->keep_hypotheses = 3;
	p->icp_iterations = 10;
	p->refine_max_points = 1000;
	p->inlier_mm = 0.5;
	p->max_rms_mm = 0.2;
	p->min_coverage = 0.3;
	p->max_see_through = 0.08;
	p->max_continuation = 0.6;
	p->max_lift_mm = 3.0;
	p->ambiguity_margin = 0.03;
	p->max_yaw_slack_deg = 1;
	p->threads = 2;
	p->seed = 1;
}

double cl_match_cluster_radius(const cl_match_params *p)
{
	return p->cluster_radius_mm > 0 ? p->cluster_radius_mm : 1.5 * p->voxel_mm;
}

static int check_params(const cl_match_params *p)
{
#define RANGE(f, lo, hi)                                                                                          \
	if (!(p->f >= (lo) && p->f <= (hi)))                                                                      \
		return cl_errorf(-CL_ERANGE, "match: params." #f " = %g: expected a value in [%g, %g]", (double)p->f, \
				 (double)(lo), (double)(hi));
	RANGE(voxel_mm, 0.2, 50);
	RANGE(pallet_eps_mm, 0, 100);
	RANGE(outlier_ratio, 0, 1);
	RANGE(cluster_radius_mm, 0, 100);
	RANGE(min_cluster_voxels, 1, 1000000);
	RANGE(yaw_steps, 0, 360);
	RANGE(keep_hypotheses, 1, 100);
	RANGE(icp_iterations, 0, 1000);
	RANGE(refine_max_points, 100, 100000000);
	RANGE(inlier_mm, 0.01, 20);
	RANGE(max_rms_mm, 0.001, 20);
	RANGE(min_coverage, 0, 1);
	RANGE(max_see_through, 0, 1);
	RANGE(max_continuation, 0, 1);
	RANGE(max_lift_mm, 0, 10000);
	RANGE(ambiguity_margin, 0, 1);
	RANGE(max_yaw_slack_deg, 0, 180);
	RANGE(threads, 1, 64);
#undef RANGE
	return 0;
}

int cl_match_symmetry_parse(const char *spec, cl_match_symmetry *out, double (*store)[9])
{
	if (!spec || !out || !store)
		return cl_errorf(-CL_EINVAL, "match: symmetry: NULL argument");
	*out = cl_match_symmetry{};
	out->rotations = store;
	char buf[64];
	if (strlen(spec) >= sizeof buf)
		return cl_errorf(-CL_EINVAL, "symmetry '%s': too long", spec);
	strcpy(buf, spec);
	char *at = strchr(buf, '@');
	if (at) {
		char *e1, *e2, *e3;
		out->center[0] = strtod(at + 1, &e1);
		if (*e1 == ',')
			out->center[1] = strtod(e1 + 1, &e2);
		if (*e1 != ',' || *e2 != ',')
			return cl_errorf(-CL_EINVAL, "symmetry '%s': after '@' expected X,Y,Z", spec);
		out->center[2] = strtod(e2 + 1, &e3);
		if (*e3 || e3 == e2 + 1 || !std::isfinite(out->center[0] + out->center[1] + out->center[2]))
			return cl_errorf(-CL_EINVAL, "symmetry '%s': after '@' expected X,Y,Z", spec);
		*at = 0;
	}
	bool flip = false;
	char *comma = strchr(buf, ',');
	if (comma) {
		if (strcmp(comma + 1, "flip") != 0)
			return cl_errorf(-CL_EINVAL, "symmetry '%s': after ',' expected 'flip'", spec);
		flip = true;
		*comma = 0;
	}
	std::vector<Mat3> rots;
	if (!strcmp(buf, "none") || !buf[0]) {
		rots.push_back(Mat3::Identity());
	} else {
		if (!strchr("xyz", buf[0]) || buf[1] != ':')
			return cl_errorf(-CL_EINVAL, "symmetry '%s': expected none, AXIS:N or AXIS:inf (AXIS x, y or z)", spec);
		Vec3 a = Vec3::Zero();
		a[buf[0] - 'x'] = 1;
		if (!strcmp(buf + 2, "inf")) {
			out->continuous = true;
			out->axis[0] = a[0];
			out->axis[1] = a[1];
			out->axis[2] = a[2];
			rots.push_back(Mat3::Identity());
		} else {
			char *end;
			long n = strtol(buf + 2, &end, 10);
			if (*end || n < 1 || n > 32)
				return cl_errorf(-CL_EINVAL, "symmetry '%s': the fold must be an integer in [1, 32] or inf", spec);
			for (long k = 0; k < n; k++)
				rots.push_back(Mat3(Eigen::AngleAxisd(2 * M_PI * k / n, a)));
		}
	}
	if (flip) {
		/* 180 degrees about an axis perpendicular to the symmetry axis (x, or z for an x axis) */
		Vec3 f = out->continuous && out->axis[0] == 1 ? Vec3::UnitZ() : Vec3::UnitX();
		if (!out->continuous && buf[0] == 'x')
			f = Vec3::UnitZ();
		size_t n0 = rots.size();
		for (size_t k = 0; k < n0; k++)
			rots.push_back(Mat3(Eigen::AngleAxisd(M_PI, f)) * rots[k]);
	}
	int k = 0;
	for (const Mat3 &R : rots) {
		if ((R - Mat3::Identity()).norm() < 1e-9)
			continue;
		for (int r = 0; r < 3; r++)
			for (int c = 0; c < 3; c++)
				store[k][3 * r + c] = R(r, c);
		k++;
	}
	out->n_rotations = k;
	return 0;
}

int cl_match_create(const cl_match_params *params, cl_match **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "match: NULL out");
	*out = nullptr;
	cl_match_params p;
	if (params)
		p = *params;
	else
		cl_match_params_default(&p);
	int rc = check_params(&p);
	if (rc < 0)
		return rc;
	cl_match *m = new (std::nothrow) cl_match;
	if (!m)
		return cl_errorf(-ENOMEM, "match: out of memory");
	m->mt.p = p;
	*out = m;
	return 0;
}

void cl_match_destroy(cl_match *m)
{
	delete m;
}

static int add_model(cl_match *m, const char *name, const cl_match_symmetry *sym, const cl_mesh *mesh,
		     const cl_cloud *cloud)
{
	if (!m || !name)
		return cl_errorf(-CL_EINVAL, "match: NULL matcher or model name");
	size_t len = strlen(name);
	if (len == 0 || len > 63)
		return cl_errorf(-CL_EINVAL, "match: model name '%s': must be 1 to 63 characters", name);
	for (const Model &x : m->mt.models)
		if (x.name == name)
			return cl_errorf(-CL_EINVAL, "match: model name '%s' is already taken", name);
	try {
		Model md;
		md.name = name;
		md.hm_cell = std::min(1.0, 0.5 * m->mt.p.voxel_mm);
		int rc = model_set_symmetry(md, sym);
		if (rc < 0)
			return rc;
		rc = mesh ? model_from_mesh(md, mesh) : model_from_cloud(md, cloud);
		if (rc < 0)
			return rc;
		model_face_maps(md, m->mt.p.voxel_mm);
		m->mt.models.push_back(std::move(md));
	} catch (const std::bad_alloc &) {
		return cl_errorf(-ENOMEM, "match: model %s: out of memory", name);
	}
	return (int)m->mt.models.size() - 1;
}

int cl_match_add_mesh(cl_match *m, const char *name, const cl_mesh *mesh, const cl_match_symmetry *sym)
{
	if (!mesh)
		return cl_errorf(-CL_EINVAL, "match: model %s: NULL mesh", name ? name : "?");
	return add_model(m, name, sym, mesh, nullptr);
}

int cl_match_add_cloud(cl_match *m, const char *name, const cl_cloud *cloud, const cl_match_symmetry *sym)
{
	if (!cloud)
		return cl_errorf(-CL_EINVAL, "match: model %s: NULL cloud", name ? name : "?");
	return add_model(m, name, sym, nullptr, cloud);
}

int cl_match_add_file(cl_match *m, const char *name, const char *path, const cl_match_symmetry *sym)
{
	if (!m || !path)
		return cl_errorf(-CL_EINVAL, "match: NULL matcher or path");
	cl_mesh mesh{};
	int rc = cl_mesh_read(path, &mesh);
	if (rc >= 0) {
		rc = cl_match_add_mesh(m, name, &mesh, sym);
		cl_mesh_finish(&mesh);
		return rc;
	}
	/* a PLY without faces is a scanned cloud */
	char first[4] = { 0 };
	FILE *f = fopen(path, "rb");
	if (f) {
		size_t got = fread(first, 1, 3, f);
		(void)got;
		fclose(f);
	}
	if (memcmp(first, "ply", 3) != 0)
		return rc;
	std::string mesh_err = cl_err_msg();
	cl_cloud cloud{};
	int rc2 = cl_cloud_read_ply(path, &cloud);
	if (rc2 < 0) {
		cl_errorf(rc, "%s", mesh_err.c_str());
		return rc;
	}
	rc2 = cl_match_add_cloud(m, name, &cloud, sym);
	cl_cloud_finish(&cloud);
	return rc2;
}

int cl_match_model_count(const cl_match *m)
{
	return m ? (int)m->mt.models.size() : 0;
}

const char *cl_match_model_name(const cl_match *m, int model)
{
	if (!m || model < 0 || model >= (int)m->mt.models.size())
		return nullptr;
	return m->mt.models[model].name.c_str();
}

cl_tf cl_match_canonical(const cl_match *m, int model, const cl_tf *T_P_M)
{
	if (!m || !T_P_M || model < 0 || model >= (int)m->mt.models.size())
		return T_P_M ? *T_P_M : cl_tf_identity();
	return tf_from_pose(nearest_equivalent(m->mt.models[model], pose_from_tf(*T_P_M), Mat3::Identity()));
}

int cl_match_pose_error(const cl_match *m, int model, const cl_tf *est, const cl_tf *truth, double *angle,
			double *trans_mm)
{
	if (!m || !est || !truth || model < 0 || model >= (int)m->mt.models.size())
		return cl_errorf(-CL_EINVAL, "match: pose error: bad model %d or NULL pose", model);
	double a, t;
	sym_distance(m->mt.models[model], pose_from_tf(*est), pose_from_tf(*truth), &a, &t);
	if (angle)
		*angle = a;
	if (trans_mm)
		*trans_mm = t;
	return 0;
}

int cl_match_yaw_slack(const cl_match *m, int model, const cl_cloud *cloud, const cl_tf *T_P_M, double *deg)
{
	if (!m || !cloud || !T_P_M || !deg || model < 0 || model >= (int)m->mt.models.size())
		return cl_errorf(-CL_EINVAL, "match: yaw slack: bad model %d or NULL argument", model);
	const Model &md = m->mt.models[model];
	const Pose T = pose_from_tf(*T_P_M), Ti = T.inverse();
	const Vec3 c = T * md.centroid;
	const double r2 = (md.radius + 3) * (md.radius + 3);
	/* the points the matcher would have: above the pallet, on the part (within 1 mm of its surface) */
	std::vector<float> pts;
	for (size_t i = 0; i < cloud->n; i++) {
		const float *p = &cloud->xyz[3 * i];
		if (!(p[2] > m->mt.p.pallet_eps_mm) || (Vec3(p[0], p[1], p[2]) - c).squaredNorm() > r2)
			continue;
		float d, n[3];
		if (surface_offset(md, Ti, p, &d, n) && std::fabs(d) <= 1)
			pts.insert(pts.end(), p, p + 3);
	}
	*deg = yaw_slack(md, pts, T);
	return 0;
}

void cl_match_result_finish(cl_match_result *r)
{
	if (!r)
		return;
	free(r->detections);
	memset(r, 0, sizeof *r);
}

/* A detection placed in the scene: its model and T_M_Q, for explains_voxel. */
typedef std::pair<const Model *, Pose> Placed;
static Placed placed(const Matcher &mt, const Scene &s, const cl_detection &d)
{
	return { &mt.models[d.model], (s.T_P_Q.inverse() * pose_from_tf(d.T_P_M)).inverse() };
}

static bool any_explains(const Scene &s, const std::vector<Placed> &by, int32_t v)
{
	for (const Placed &b : by)
		if (explains_voxel(*b.first, s, b.second, v))
			return true;
	return false;
}

/* A part split by occlusion lies in two clusters (an upright bracket's base and the top of its wall, cut
 * apart by the inner wall no camera above sees), and each piece alone leads to the whole part: two full fits of
 * one part, of which the merge keeps one. So a cluster close to a larger one waits for it, and is not matched
 * when the larger one's clear detections already explain all of it but a remainder too small to be a part
 * (fewer voxels than min_cluster_voxels, where match_cluster stops too). An ambiguous detection, or one its
 * points let slide, explains nothing here: the piece's own fit may be the right one. The decision depends only
 * on the larger cluster's result, never on timing: the answer is the same on any thread count.
 * deps[k]: the clusters todo[k] waits for (larger ones in todo, or ones already done). */
static std::vector<std::vector<int>> piece_deps(const Scene &s, const std::vector<int> &todo,
						const std::vector<ClusterResult> &res)
{
	const size_t nc = s.clusters.size();
	std::vector<double> box(4 * nc);
	for (size_t ci = 0; ci < nc; ci++) {
		double *b = &box[4 * ci];
		b[0] = b[1] = 1e300;
		b[2] = b[3] = -1e300;
		for (int32_t v : s.clusters[ci]) {
			const float *p = &s.vc[3 * (size_t)v];
			b[0] = std::min(b[0], (double)p[0]);
			b[1] = std::min(b[1], (double)p[1]);
			b[2] = std::max(b[2], (double)p[0]);
			b[3] = std::max(b[3], (double)p[1]);
		}
	}
	/* pieces lie close: a wall's top above its base (on the 24 benchmark pallets their boxes in x, y overlap), or
	 * two ends of a part with the shadow of another between them (a 25 mm wall seen 25 degrees off vertical
	 * hides 12 mm). A wider reach would make most clusters wait for the plates beside them. */
	const double reach = 12.0;
	std::vector<char> in_todo(nc, 0);
	for (int ci : todo)
		in_todo[ci] = 1;
	std::vector<std::vector<int>> deps(todo.size());
	for (size_t k = 0; k < todo.size(); k++) {
		const int j = todo[k];
		const double *bj = &box[4 * (size_t)j];
		/* clusters are sorted largest first: the larger ones come before j */
		for (int i = 0; i < j; i++) {
			if (!in_todo[i] && !res[i].done)
				continue; /* not matched in this call: nothing to wait for */
			const double *bi = &box[4 * (size_t)i];
			if (bj[0] <= bi[2] + reach && bi[0] <= bj[2] + reach && bj[1] <= bi[3] + reach && bi[1] <= bj[3] + reach)
				deps[k].push_back(i);
		}
	}
	return deps;
}

/* Are all but fewer than min_cluster_voxels of cluster ci explained by the clear detections of its deps? */
static bool explained_by(const Matcher &mt, const Scene &s, int ci, const std::vector<int> &deps,
			 const std::vector<ClusterResult> &res)
{
	std::vector<Placed> by;
	for (int i : deps)
		for (size_t k = 0; k < res[i].dets.size(); k++) {
			const cl_detection &d = res[i].dets[k];
			/* a fit free to slide one way (a lying pin with an end hidden: its points hold it along the axis
			 * at 0.015 of across it, or less) explains the other piece wherever it slid to: the piece's own
			 * fit and the merge decide */
			if (!d.ambiguous && res[i].held[k] >= 0.05)
				by.push_back(placed(mt, s, d));
		}
	if (by.empty())
		return false;
	size_t left = 0;
	for (int32_t v : s.clusters[ci])
		if (!any_explains(s, by, v) && ++left >= (size_t)mt.p.min_cluster_voxels)
			return false;
	return true;
}

/* Match the clusters `todo` of s into res[ci], on `threads` workers, each taking the first cluster whose deps
 * are done; stops taking clusters once *cancel. */
static void match_clusters(const Matcher &mt, const Scene &s, const std::vector<int> &todo,
			   std::vector<ClusterResult> &res, int threads, const std::atomic<bool> *cancel)
{
	const int nt_todo = (int)todo.size();
	const std::vector<std::vector<int>> deps = piece_deps(s, todo, res);
	std::vector<char> taken(nt_todo, 0), finished(s.clusters.size(), 0);
	for (size_t ci = 0; ci < s.clusters.size(); ci++)
		finished[ci] = res[ci].done;
	int n_taken = 0, first_free = 0;
	std::mutex mu;
	std::condition_variable cv;
	auto worker = [&]() {
		std::unique_lock<std::mutex> lk(mu);
		for (;;) {
			if ((cancel && cancel->load()) || n_taken == nt_todo)
				break;
			int k = -1;
			for (int q = first_free; q < nt_todo && k < 0; q++) {
				if (taken[q])
					continue;
				bool ready = true;
				for (int i : deps[q])
					ready = ready && finished[i];
				if (ready)
					k = q;
			}
			if (k < 0) {
				cv.wait(lk); /* a cluster being matched is what the rest wait for: it will notify */
				continue;
			}
			taken[k] = 1;
			n_taken++;
			while (first_free < nt_todo && taken[first_free])
				first_free++;
			lk.unlock();
			const int ci = todo[k];
			auto t0 = std::chrono::steady_clock::now();
			const bool skip = !deps[k].empty() && explained_by(mt, s, ci, deps[k], res);
			if (!skip)
				match_cluster(mt, s, ci, &res[ci]);
			res[ci].piece = skip;
			res[ci].done = true;
			const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
			if (skip)
				cl_debug("match: cluster %d (%zu voxels): a piece of a part found in a larger cluster (%.1f ms)",
					 ci, s.clusters[ci].size(), ms);
			else
				cl_debug("match: cluster %d (%zu voxels): %zu detections in %.1f ms", ci, s.clusters[ci].size(),
					 res[ci].dets.size(), ms);
			lk.lock();
			finished[ci] = 1;
			cv.notify_all();
		}
	};
	int nt = std::max(1, std::min(threads, nt_todo));
	std::vector<std::thread> th;
	for (int i = 1; i < nt; i++) {
		try {
			th.emplace_back(worker);
		} catch (const std::system_error &) {
			break; /* no thread to be had: the caller's worker takes what is left */
		}
	}
	worker();
	for (std::thread &t : th)
		t.join();
}

/* The clusters' results into one answer: split parts merged, interpenetrating fits resolved, unknowns counted. */
static int merge_results(const Matcher &mt, const Scene &s, const std::vector<ClusterResult> &res,
			 cl_match_result *out)
{
	int nc = (int)s.clusters.size();
	std::vector<cl_detection> dets;
	for (const ClusterResult &r : res)
		for (const cl_detection &d : r.dets)
			dets.push_back(d);
	std::vector<char> drop(dets.size(), 0);
	/* a's surface against b's, both as placed: the fraction of a's samples inside b by more than 1 mm, and the
	 * fraction on b's surface (within 1 mm) or inside it */
	auto overlap = [&](const cl_detection &a, const cl_detection &b, double *inside, double *shared) {
		const Model &ma = mt.models[a.model], &mb = mt.models[b.model];
		Pose T = pose_from_tf(b.T_P_M).inverse() * pose_from_tf(a.T_P_M); /* a's model frame into b's */
		size_t n = ma.hm.size() / 3, step = std::max<size_t>(1, n / 2000), tot = 0, in = 0, on = 0;
		for (size_t i = 0; i < n; i += step, tot++) {
			Vec3 q = T * Vec3(ma.hm[3 * i], ma.hm[3 * i + 1], ma.hm[3 * i + 2]);
			Corr c;
			if (!corr(mb, (float)q[0], (float)q[1], (float)q[2], &c))
				continue;
			if (c.dpl < -1.0f)
				in++;
			else if (c.dist <= 1.0f)
				on++;
		}
		*inside = tot ? (double)in / tot : 0.0;
		*shared = tot ? (double)(in + on) / tot : 0.0;
	};
	auto near = [&](const cl_detection &a, const cl_detection &b) {
		const Vec3 ta(a.T_P_M.t[0], a.T_P_M.t[1], a.T_P_M.t[2]), tb(b.T_P_M.t[0], b.T_P_M.t[1], b.T_P_M.t[2]);
		return (ta - tb).norm() <= 2 * (mt.models[a.model].radius + mt.models[b.model].radius);
	};
	const Pose T_Q_P = s.T_P_Q.inverse();
	/* raw points of both detections' clusters within inlier_mm of a detection's surface: a count both poses are
	 * judged on alike (each fit's own inliers come from its own point set) */
	auto inliers_on = [&](const cl_detection &d, const cl_detection &a, const cl_detection &b) {
		const Model &m = mt.models[d.model];
		const Pose Ti = (T_Q_P * pose_from_tf(d.T_P_M)).inverse();
		std::vector<int> cls{ a.cluster };
		if (b.cluster != a.cluster)
			cls.push_back(b.cluster);
		size_t total = 0;
		for (int ci : cls)
			for (int32_t v : s.clusters[ci])
				total += s.vstart[v + 1] - s.vstart[v];
		const size_t step = std::max<size_t>(1, total / 8000);
		size_t k = 0, n = 0;
		for (int ci : cls)
			for (int32_t v : s.clusters[ci])
				for (uint32_t i = s.vstart[v]; i < s.vstart[v + 1]; i++) {
					if (k++ % step)
						continue;
					Vec3 q = Ti * Vec3(s.raw[3 * (size_t)i], s.raw[3 * (size_t)i + 1], s.raw[3 * (size_t)i + 2]);
					Corr c;
					if (corr(m, (float)q[0], (float)q[1], (float)q[2], &c) && std::fabs(c.dpl) <= mt.p.inlier_mm &&
					    c.dist <= 1.0f)
						n++;
				}
		return n;
	};
	/* the weaker of two: an ambiguous fit before a clear one, then the one with fewer inliers */
	auto drop_weaker = [&](size_t i, size_t j) {
		if (dets[i].ambiguous != dets[j].ambiguous)
			drop[dets[i].ambiguous ? i : j] = 1;
		else if (dets[j].n_inliers > dets[i].n_inliers)
			drop[i] = 1;
		else
			drop[j] = 1;
	};
	/* one detection for a part found in two clusters (the stronger): the same pose, or one that
	 * lies mostly on the other's surface (a lying pin seen in two pieces, one piece's fit slid along the axis
	 * by 5 mm: coaxial, each inside the other by nothing, so the solids test below passes it) */
	for (size_t i = 0; i < dets.size(); i++)
		for (size_t j = i + 1; j < dets.size(); j++) {
			if (drop[i] || drop[j] || dets[i].model != dets[j].model || !near(dets[i], dets[j]))
				continue;
			double a, t;
			sym_distance(mt.models[dets[i].model], pose_from_tf(dets[i].T_P_M), pose_from_tf(dets[j].T_P_M), &a, &t);
			if (a > 5 * M_PI / 180)
				continue;
			if (t <= 4.0) { /* the same pose found twice */
				drop_weaker(i, j);
				continue;
			}
			double in_ij, sh_ij, in_ji, sh_ji;
			overlap(dets[i], dets[j], &in_ij, &sh_ij);
			overlap(dets[j], dets[i], &in_ji, &sh_ji);
			if (std::max(sh_ij, sh_ji) <= 0.6)
				continue;
			/* one part at two poses: the one that explains more of the points both fits stand on stays */
			size_t ni = inliers_on(dets[i], dets[i], dets[j]), nj = inliers_on(dets[j], dets[i], dets[j]);
			if (ni == nj)
				drop_weaker(i, j);
			else
				drop[ni < nj ? i : j] = 1;
		}
	/* solids cannot interpenetrate: of two detections that do (more than 5 % of one's surface more than 1 mm
	 * inside the other), the weaker goes */
	for (size_t i = 0; i < dets.size(); i++)
		for (size_t j = i + 1; j < dets.size(); j++) {
			if (drop[i] || drop[j] || !near(dets[i], dets[j]))
				continue;
			double in_ij, sh_ij, in_ji, sh_ji;
			overlap(dets[i], dets[j], &in_ij, &sh_ij);
			overlap(dets[j], dets[i], &in_ji, &sh_ji);
			if (std::max(in_ij, in_ji) > 0.05)
				drop_weaker(i, j);
		}
	/* an ambiguous fit of points that clear fits already account for is a second reading of the same part (a
	 * split bracket's base fitted on its own at a pose 15 mm off, while its wall's top gave the true one): of
	 * the voxels of its cluster it explains, 80 % or more explained by clear detections as well, it goes */
	for (size_t i = 0; i < dets.size(); i++) {
		if (drop[i] || !dets[i].ambiguous)
			continue;
		std::vector<Placed> clear;
		for (size_t j = 0; j < dets.size(); j++)
			if (j != i && !drop[j] && !dets[j].ambiguous && near(dets[i], dets[j]))
				clear.push_back(placed(mt, s, dets[j]));
		if (clear.empty())
			continue;
		const Placed me = placed(mt, s, dets[i]);
		size_t mine = 0, shared = 0;
		for (int32_t v : s.clusters[dets[i].cluster])
			if (explains_voxel(*me.first, s, me.second, v)) {
				mine++;
				shared += any_explains(s, clear, v);
			}
		if (mine > 0 && shared >= 0.8 * mine)
			drop[i] = 1;
	}
	std::vector<cl_detection> kept;
	for (size_t i = 0; i < dets.size(); i++)
		if (!drop[i])
			kept.push_back(dets[i]);
	/* leftovers explained by some detection (a split part's other half) are not unknown */
	std::vector<Placed> kept_at;
	for (const cl_detection &d : kept)
		kept_at.push_back(placed(mt, s, d));
	int unknown = 0;
	for (const ClusterResult &r : res)
		for (const auto &lv : r.leftovers) {
			size_t explained = 0;
			for (int32_t v : lv)
				explained += any_explains(s, kept_at, v);
			if (explained < lv.size() / 2)
				unknown++;
		}
	out->n_detections = kept.size();
	if (!kept.empty()) {
		out->detections = (cl_detection *)malloc(kept.size() * sizeof(cl_detection));
		if (!out->detections)
			return cl_errorf(-ENOMEM, "match: out of memory for %zu detections", kept.size());
		memcpy(out->detections, kept.data(), kept.size() * sizeof(cl_detection));
	}
	out->n_clusters = nc;
	out->unknown_clusters = unknown;
	for (const ClusterResult &r : res)
		out->clusters_pieces += r.piece;
	out->n_points_used = s.raw.size() / 3;
	return 0;
}

static double ms_since(std::chrono::steady_clock::time_point t0)
{
	return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

static int run(cl_match *m, const cl_cloud *cloud, cl_match_result *out)
{
	const Matcher &mt = m->mt;
	Scene s;
	auto t0 = std::chrono::steady_clock::now();
	int rc = scene_build(s, mt.p, cloud);
	if (rc < 0)
		return rc;
	cl_debug("match: scene of %zu points: %zu voxels, %zu clusters in %.1f ms", cloud->n, s.vcluster.size(),
		 s.clusters.size(), ms_since(t0));
	std::vector<int> todo(s.clusters.size());
	std::iota(todo.begin(), todo.end(), 0);
	std::vector<ClusterResult> res(todo.size());
	auto t1 = std::chrono::steady_clock::now();
	match_clusters(mt, s, todo, res, mt.p.threads, nullptr);
	auto t2 = std::chrono::steady_clock::now();
	rc = merge_results(mt, s, res, out);
	cl_debug("match: clusters %.1f ms, merge %.1f ms", ms_since(t1) - ms_since(t2), ms_since(t2));
	return rc;
}

int cl_match_run(cl_match *m, const cl_cloud *cloud, cl_match_result *out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "match: NULL result");
	memset(out, 0, sizeof *out);
	if (!m || !cloud)
		return cl_errorf(-CL_EINVAL, "match: NULL matcher or cloud");
	if (m->mt.models.empty())
		return cl_errorf(-CL_ESTATE, "match: no models loaded");
	if (cloud->n > 0 && !cloud->xyz)
		return cl_errorf(-CL_EINVAL, "match: cloud of %zu points has no coordinates", cloud->n);
	auto t0 = std::chrono::steady_clock::now();
	int rc;
	try {
		rc = run(m, cloud, out);
	} catch (const std::bad_alloc &) {
		rc = cl_errorf(-ENOMEM, "match: out of memory");
	}
	if (rc < 0) {
		cl_match_result_finish(out);
		return rc;
	}
	out->time_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
	return 0;
}

/* ---- matching a scan while it is taken ---- */

/* A cluster matched during the scan, known by its voxels (sorted keys: the same in every build of the cloud). */
struct ScanCluster {
	uint64_t hash = 0;
	std::vector<uint64_t> keys;
	ClusterResult res;                          /* leftovers emptied: kept as keys below */
	std::vector<std::vector<uint64_t>> leftover_keys;
};

struct cl_match_scan {
	cl_match *m = nullptr;
	OutlierRef ref;
	std::vector<ScanCluster> done;
	std::atomic<bool> cancel{ false };
};

static uint64_t cluster_keys(const Scene &s, const std::vector<int32_t> &vox, std::vector<uint64_t> &keys)
{
	keys.clear();
	for (int32_t v : vox)
		keys.push_back(vox_key(s.vix[3 * (size_t)v], s.vix[3 * (size_t)v + 1], s.vix[3 * (size_t)v + 2]));
	std::sort(keys.begin(), keys.end());
	uint64_t h = 1469598103934665603ULL; /* FNV-1a over the keys */
	for (uint64_t k : keys)
		h = (h ^ k) * 1099511628211ULL;
	return h;
}

static const ScanCluster *find_done(const cl_match_scan *sc, uint64_t h, const std::vector<uint64_t> &keys)
{
	for (const ScanCluster &c : sc->done)
		if (c.hash == h && c.keys == keys)
			return &c;
	return nullptr;
}

/* Can no later profile add a point within the cluster's reach? Its box grown by the margin, from the pallet up
 * to the tallest model's height, wholly behind the plane. */
static bool cluster_complete(const Matcher &mt, const Scene &s, const std::vector<int32_t> &vox, const double a[4])
{
	double lo[3] = { 1e300, 1e300, 1e300 }, hi[3] = { -1e300, -1e300, -1e300 };
	for (int32_t v : vox)
		for (int d = 0; d < 3; d++) {
			lo[d] = std::min(lo[d], (double)s.vc[3 * (size_t)v + d]);
			hi[d] = std::max(hi[d], (double)s.vc[3 * (size_t)v + d]);
		}
	double rad = cl_match_cluster_radius(&mt.p);
	double margin = 10 + rad + s.voxel, top = 0;
	for (const Model &m : mt.models) {
		if (m.faces.empty())
			top = std::max(top, 2 * m.radius);
		for (const RestFace &f : m.faces)
			top = std::max(top, f.height);
	}
	lo[2] = std::min(lo[2], 0.0);
	hi[2] = std::max(hi[2], top);
	for (int d = 0; d < 3; d++) {
		lo[d] -= margin;
		hi[d] += margin;
	}
	for (int c = 0; c < 8; c++) {
		double x = c & 1 ? hi[0] : lo[0], y = c & 2 ? hi[1] : lo[1], z = c & 4 ? hi[2] : lo[2];
		if (!(a[0] * x + a[1] * y + a[2] * z + a[3] < 0))
			return false;
	}
	return true;
}

int cl_match_scan_create(cl_match *m, cl_match_scan **out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "match: scan: NULL out");
	*out = nullptr;
	if (!m)
		return cl_errorf(-CL_EINVAL, "match: scan: NULL matcher");
	cl_match_scan *sc = new (std::nothrow) cl_match_scan;
	if (!sc)
		return cl_errorf(-ENOMEM, "match: scan: out of memory");
	sc->m = m;
	*out = sc;
	return 0;
}

void cl_match_scan_destroy(cl_match_scan *sc)
{
	delete sc;
}

void cl_match_scan_reset(cl_match_scan *sc)
{
	if (!sc)
		return;
	sc->ref = OutlierRef();
	sc->done.clear();
	sc->cancel = false;
}

void cl_match_scan_cancel(cl_match_scan *sc)
{
	if (sc)
		sc->cancel = true;
}

static int scan_update(cl_match_scan *sc, const cl_cloud *cloud, const double a[4])
{
	const Matcher &mt = sc->m->mt;
	Scene s;
	OutlierRef ref = sc->ref;
	int rc = scene_build(s, mt.p, cloud, &ref);
	if (rc < 0)
		return rc;
	/* the references, once a few parts' worth of surface is in (a plate's top is ~2400 voxels) */
	if (!sc->ref.set) {
		if (ref.voxels < 2000)
			return 0;
		ref.set = true;
		sc->ref = ref;
	}
	std::vector<int> todo;
	std::vector<uint64_t> keys;
	for (int ci = 0; ci < (int)s.clusters.size(); ci++)
		if (cluster_complete(mt, s, s.clusters[ci], a) && !find_done(sc, cluster_keys(s, s.clusters[ci], keys), keys))
			todo.push_back(ci);
	std::vector<ClusterResult> res(s.clusters.size());
	match_clusters(mt, s, todo, res, 1, &sc->cancel);
	int matched = 0;
	for (int ci : todo) {
		if (!res[ci].done)
			continue;
		ScanCluster c;
		c.hash = cluster_keys(s, s.clusters[ci], c.keys);
		for (const auto &lv : res[ci].leftovers) {
			std::vector<uint64_t> k;
			for (int32_t v : lv)
				k.push_back(vox_key(s.vix[3 * (size_t)v], s.vix[3 * (size_t)v + 1], s.vix[3 * (size_t)v + 2]));
			c.leftover_keys.push_back(std::move(k));
		}
		res[ci].leftovers.clear();
		c.res = std::move(res[ci]);
		sc->done.push_back(std::move(c));
		matched++;
	}
	return matched;
}

int cl_match_scan_update(cl_match_scan *sc, const cl_cloud *cloud, const double ahead[4])
{
	if (!sc || !cloud || !ahead)
		return cl_errorf(-CL_EINVAL, "match: scan update: NULL argument");
	if (sc->m->mt.models.empty())
		return cl_errorf(-CL_ESTATE, "match: no models loaded");
	if (cloud->n > 0 && !cloud->xyz)
		return cl_errorf(-CL_EINVAL, "match: cloud of %zu points has no coordinates", cloud->n);
	if (!std::isfinite(ahead[0] + ahead[1] + ahead[2] + ahead[3]))
		return cl_errorf(-CL_EINVAL, "match: scan update: the plane ahead is not finite");
	if (sc->m->mt.p.pallet_fit_plane || sc->cancel)
		return 0;
	try {
		return scan_update(sc, cloud, ahead);
	} catch (const std::bad_alloc &) {
		return cl_errorf(-ENOMEM, "match: scan update: out of memory");
	}
}

static int scan_finish(cl_match_scan *sc, const cl_cloud *cloud, cl_match_result *out)
{
	const Matcher &mt = sc->m->mt;
	Scene s;
	OutlierRef ref = sc->ref;
	int rc = scene_build(s, mt.p, cloud, sc->ref.set ? &ref : nullptr);
	if (rc < 0)
		return rc;
	int nc = (int)s.clusters.size(), reused = 0;
	std::vector<ClusterResult> res(nc);
	std::vector<int> todo;
	std::vector<uint64_t> keys;
	for (int ci = 0; ci < nc; ci++) {
		const ScanCluster *c = sc->ref.set ? find_done(sc, cluster_keys(s, s.clusters[ci], keys), keys) : nullptr;
		if (!c) {
			todo.push_back(ci);
			continue;
		}
		res[ci] = c->res;
		for (cl_detection &d : res[ci].dets)
			d.cluster = ci;
		for (const auto &lk : c->leftover_keys) {
			std::vector<int32_t> lv;
			for (uint64_t k : lk) {
				int32_t v = s.hash.find(k);
				if (v >= 0)
					lv.push_back(v);
			}
			res[ci].leftovers.push_back(std::move(lv));
		}
		reused++;
	}
	match_clusters(mt, s, todo, res, mt.p.threads, nullptr);
	rc = merge_results(mt, s, res, out);
	out->clusters_reused = reused;
	return rc;
}

int cl_match_scan_finish(cl_match_scan *sc, const cl_cloud *cloud, cl_match_result *out)
{
	if (!out)
		return cl_errorf(-CL_EINVAL, "match: NULL result");
	memset(out, 0, sizeof *out);
	if (!sc || !cloud)
		return cl_errorf(-CL_EINVAL, "match: scan finish: NULL argument");
	if (sc->m->mt.models.empty())
		return cl_errorf(-CL_ESTATE, "match: no models loaded");
	if (cloud->n > 0 && !cloud->xyz)
		return cl_errorf(-CL_EINVAL, "match: cloud of %zu points has no coordinates", cloud->n);
	auto t0 = std::chrono::steady_clock::now();
	int rc;
	try {
		rc = scan_finish(sc, cloud, out);
	} catch (const std::bad_alloc &) {
		rc = cl_errorf(-ENOMEM, "match: out of memory");
	}
	if (rc < 0) {
		cl_match_result_finish(out);
		return rc;
	}
	out->time_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
	return 0;
}

char *cl_match_result_json(const cl_match *m, const cl_match_result *r)
{
	if (!m || !r)
		return nullptr;
	json_t *root = json_object(), *arr = json_array();
	for (size_t i = 0; i < r->n_detections; i++) {
		const cl_detection &d = r->detections[i];
		json_t *o = json_object(), *T = json_array();
		double m16[16];
		cl_tf_to_m16(&d.T_P_M, m16);
		for (int k = 0; k < 16; k++)
			json_array_append_new(T, json_real(m16[k]));
		const char *name = cl_match_model_name(m, d.model);
		json_object_set_new(o, "model", json_string(name ? name : "?"));
		json_object_set_new(o, "T_P_M", T);
		json_object_set_new(o, "rms_mm", json_real(d.rms_mm));
		json_object_set_new(o, "inliers", json_real(d.inlier_frac));
		json_object_set_new(o, "coverage", json_real(d.coverage));
		json_object_set_new(o, "confidence", json_real(d.confidence));
		json_object_set_new(o, "yaw_slack_deg", json_real(d.yaw_slack_deg));
		json_object_set_new(o, "ambiguous", json_boolean(d.ambiguous));
		json_array_append_new(arr, o);
	}
	json_object_set_new(root, "detections", arr);
	json_object_set_new(root, "unknown_clusters", json_integer(r->unknown_clusters));
	json_object_set_new(root, "n_clusters", json_integer(r->n_clusters));
	json_object_set_new(root, "cluster_pieces", json_integer(r->clusters_pieces));
	json_object_set_new(root, "time_ms", json_real(r->time_ms));
	char *s = json_dumps(root, JSON_REAL_PRECISION(10) | JSON_PRESERVE_ORDER);
	json_decref(root);
	return s;
}

} // extern "C"
