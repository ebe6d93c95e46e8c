// bench_match_pcl: the paper's pipeline in PCL, the baseline our matcher is measured against (issue 5).
//
// Per scene (build-bench/scenes/scene_NN.ply + .json, written by tools/mkscenes): pass-through pallet removal
// (z > pallet_eps), voxel grid (2 mm, the paper's choice), radius outlier removal, Euclidean clusters; then per
// cluster and per model: PCA initial alignment (the four proper sign choices of the principal axes), FPFH +
// SampleConsensusPrerejective (PCL's alignment tutorial parameters, scaled to the voxel), each hypothesis refined by
// IterativeClosestPoint (coarse on the voxelised cluster, fine on the cluster's full-resolution points), the best
// (inlier fraction, then RMS) kept if it explains the cluster. Normals and FPFH use PCL's OpenMP variants on
// 2 threads, as our matcher gets 2 cores. Models are the shipped meshes, sampled once before timing starts.
//
// Alignment runs scene -> model (the cluster is a partial view; every scene point has a true partner on the
// model, not the other way round), and T_P_M is its inverse.
//
// Scoring (shared with bench_match): a detection is a true positive when its model is the truth's, its origin is
// within 10 mm of the truth's and its rotation within 10 deg of one of the truth's symmetric equivalents
// (docs/models.md); anything else is a false positive. Errors are over true positives.
//
// usage: bench_match_pcl [SCENES_DIR] [--voxel MM] [--ransac N] [--icp N] [--max-scenes N] [--sweep]
//   prints `bench: pcl_<name> <value> <unit>` lines and writes SCENES_DIR/pcl_result.json; --sweep prints the
//   Fig. 6 table (voxel 1, 2, 4 mm x RANSAC 1000/5000 x ICP 10/30, first 8 scenes) instead, and writes it to
//   SCENES_DIR/pcl_sweep.txt for bench_match's plot (`make bench-pcl-sweep`: slow, not part of `make bench`).
#include "clampless/error.h"
#include "clampless/mesh.h"
#include "clampless/pose.h"
#include "clampless/sample.h"

#include <jansson.h>

#include <pcl/common/transforms.h>
#include <pcl/console/print.h>
#include <pcl/features/fpfh_omp.h>
#include <pcl/features/normal_3d_omp.h>
#include <pcl/filters/passthrough.h>
#include <pcl/filters/radius_outlier_removal.h>
#include <pcl/filters/voxel_grid.h>
#include <pcl/kdtree/kdtree_flann.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/registration/icp.h>
#include <pcl/registration/sample_consensus_prerejective.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/extract_clusters.h>

#include <Eigen/Dense>

#include <algorithm>
#include <chrono>
#include <ctime>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

using Cloud = pcl::PointCloud<pcl::PointXYZ>;
using Normals = pcl::PointCloud<pcl::Normal>;
using Features = pcl::PointCloud<pcl::FPFHSignature33>;

namespace {

struct Params {
	double voxel = 2.0;        // mm, the paper's
	double pallet_eps = 0.5;   // mm above the pallet top
	int ransac_iterations = 5000;
	int icp_iterations = 30;   // per stage (coarse, fine)
	double inlier_mm = 1.0;    // a scene point within this of the model is explained by it
	double min_inliers = 0.7;  // accept a fit explaining this fraction of its cluster, and covering this
	                           // fraction of the model surface facing the camera
	int threads = 2;
	double camera[3] = { 175, 130, 1250 };
	bool verbose = false;
};

struct Model {
	std::string name;
	std::vector<Eigen::Matrix3d> symmetries; // rotations about M's origin that map the solid onto itself
	Cloud::Ptr dense;                        // ICP target, ~0.35 mm spacing
	Cloud::Ptr coarse;                       // voxelised, FPFH target
	Normals::Ptr coarse_normals;
	Features::Ptr features;
	pcl::search::KdTree<pcl::PointXYZ>::Ptr dense_tree, coarse_tree;
	Eigen::Vector3d centroid;
	Eigen::Matrix3d axes; // principal axes, columns, largest variance first
	double extent = 0;    // largest principal half-extent
};

struct Truth {
	std::string model;
	cl_tf T_P_M;
	double unoccluded = 1, visible = 0;
};

struct Detection {
	std::string model;
	cl_tf T_P_M;
	double inliers = 0, rms = 0;
};

double cpu_ms()
{
	struct timespec ts;
	clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
	return 1e3 * (double)ts.tv_sec + 1e-6 * (double)ts.tv_nsec;
}

double now_ms()
{
	return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

Eigen::Matrix3d rot_x180()
{
	Eigen::Matrix3d r;
	r << 1, 0, 0, 0, -1, 0, 0, 0, -1;
	return r;
}

Eigen::Matrix3d rot_z180()
{
	Eigen::Matrix3d r;
	r << -1, 0, 0, 0, -1, 0, 0, 0, 1;
	return r;
}

// Symmetry groups as docs/models.md declares them.
std::vector<Eigen::Matrix3d> symmetries_of(const std::string &name)
{
	std::vector<Eigen::Matrix3d> s = { Eigen::Matrix3d::Identity() };
	if (name == "plate") {
		s.push_back(rot_x180());
		s.push_back(rot_z180());
		s.push_back(rot_x180() * rot_z180());
	} else if (name == "pin") {
		s.push_back(rot_z180());
	}
	return s;
}

Cloud::Ptr to_pcl(const cl_cloud &c)
{
	Cloud::Ptr out(new Cloud);
	out->resize(c.n);
	for (size_t i = 0; i < c.n; i++)
		(*out)[i] = pcl::PointXYZ(c.xyz[3 * i], c.xyz[3 * i + 1], c.xyz[3 * i + 2]);
	return out;
}

Cloud::Ptr voxelise(const Cloud::Ptr &in, double leaf)
{
	Cloud::Ptr out(new Cloud);
	pcl::VoxelGrid<pcl::PointXYZ> vg;
	vg.setInputCloud(in);
	vg.setLeafSize((float)leaf, (float)leaf, (float)leaf);
	vg.filter(*out);
	return out;
}

Normals::Ptr normals_of(const Cloud::Ptr &c, double radius, const Params &p, bool view)
{
	Normals::Ptr n(new Normals);
	pcl::NormalEstimationOMP<pcl::PointXYZ, pcl::Normal> ne(p.threads);
	ne.setInputCloud(c);
	ne.setRadiusSearch(radius);
	if (view)
		ne.setViewPoint((float)p.camera[0], (float)p.camera[1], (float)p.camera[2]);
	ne.compute(*n);
	return n;
}

Features::Ptr fpfh_of(const Cloud::Ptr &c, const Normals::Ptr &n, double radius, const Params &p)
{
	Features::Ptr f(new Features);
	pcl::FPFHEstimationOMP<pcl::PointXYZ, pcl::Normal, pcl::FPFHSignature33> fe(p.threads);
	fe.setInputCloud(c);
	fe.setInputNormals(n);
	fe.setRadiusSearch(radius);
	fe.compute(*f);
	return f;
}

void pca(const Cloud &c, Eigen::Vector3d &centroid, Eigen::Matrix3d &axes, double &extent)
{
	centroid.setZero();
	for (const auto &q : c)
		centroid += Eigen::Vector3d(q.x, q.y, q.z);
	centroid /= (double)c.size();
	Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
	for (const auto &q : c) {
		Eigen::Vector3d d = Eigen::Vector3d(q.x, q.y, q.z) - centroid;
		cov += d * d.transpose();
	}
	Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(cov);
	// eigenvalues ascending: largest first, made right-handed
	axes.col(0) = es.eigenvectors().col(2);
	axes.col(1) = es.eigenvectors().col(1);
	axes.col(2) = axes.col(0).cross(axes.col(1));
	extent = 0;
	for (const auto &q : c)
		extent = std::max(extent, std::fabs((Eigen::Vector3d(q.x, q.y, q.z) - centroid).dot(axes.col(0))));
}

int load_model(const std::string &dir, const std::string &name, const Params &p, Model &m)
{
	std::string path = dir + "/" + name + ".stl";
	cl_mesh mesh;
	int rc = cl_mesh_read(path.c_str(), &mesh);
	if (rc < 0)
		return rc;
	cl_cloud dense;
	rc = cl_sample_mesh_spacing(&mesh, 0.35, 1, &dense);
	cl_mesh_finish(&mesh);
	if (rc < 0)
		return rc;
	m.name = name;
	m.symmetries = symmetries_of(name);
	m.dense = to_pcl(dense);
	m.dense_tree.reset(new pcl::search::KdTree<pcl::PointXYZ>);
	m.dense_tree->setInputCloud(m.dense);
	m.coarse = voxelise(m.dense, p.voxel);
	m.coarse_tree.reset(new pcl::search::KdTree<pcl::PointXYZ>);
	m.coarse_tree->setInputCloud(m.coarse);
	// the coarse points' normals: the true outward normal of the nearest dense sample (mesh face normals)
	m.coarse_normals.reset(new Normals);
	std::vector<int> idx(1);
	std::vector<float> d2(1);
	for (const auto &q : *m.coarse) {
		pcl::Normal n(0, 0, 1);
		if (m.dense_tree->nearestKSearch(q, 1, idx, d2) == 1) {
			const float *v = &dense.normals[3 * (size_t)idx[0]];
			n = pcl::Normal(v[0], v[1], v[2]);
		}
		m.coarse_normals->push_back(n);
	}
	cl_cloud_finish(&dense);
	double e;
	pca(*m.dense, m.centroid, m.axes, e);
	m.extent = e;
	m.features = fpfh_of(m.coarse, m.coarse_normals, 5 * p.voxel, p);
	return 0;
}

// Fraction of src points (transformed by T) within inlier_mm of the model, and their RMS distance.
void score(const Cloud &src, const Eigen::Matrix4f &T, const Model &m, double inlier_mm, double &frac, double &rms)
{
	Cloud moved;
	pcl::transformPointCloud(src, moved, T);
	std::vector<int> idx(1);
	std::vector<float> d2(1);
	size_t in = 0;
	double s = 0;
	for (const auto &q : moved) {
		if (m.dense_tree->nearestKSearch(q, 1, idx, d2) == 1 && d2[0] <= inlier_mm * inlier_mm) {
			in++;
			s += d2[0];
		}
	}
	frac = moved.empty() ? 0 : (double)in / moved.size();
	rms = in ? std::sqrt(s / in) : 1e9;
}

// ICP of src onto the model: against its voxelised points (coarse stages) or its dense samples (fine stage).
Eigen::Matrix4f icp(const Cloud::Ptr &src, const Model &m, bool dense, const Eigen::Matrix4f &guess, double max_dist,
		    int iters)
{
	pcl::IterativeClosestPoint<pcl::PointXYZ, pcl::PointXYZ> icp;
	icp.setInputSource(src);
	icp.setInputTarget(dense ? m.dense : m.coarse);
	icp.setSearchMethodTarget(dense ? m.dense_tree : m.coarse_tree, true);
	icp.setMaxCorrespondenceDistance(max_dist);
	icp.setMaximumIterations(iters);
	icp.setTransformationEpsilon(1e-8);
	icp.setEuclideanFitnessEpsilon(1e-6);
	Cloud out;
	icp.align(out, guess);
	return icp.getFinalTransformation();
}

// What every model's fit of one cluster shares: its PCA frame and FPFH features, computed once.
struct ClusterFeatures {
	Eigen::Vector3d centroid;
	Eigen::Matrix3d axes;
	double extent = 0;
	Normals::Ptr normals;
	Features::Ptr features;
};

ClusterFeatures cluster_features(const Cloud::Ptr &coarse, const Params &p)
{
	ClusterFeatures cf;
	pca(*coarse, cf.centroid, cf.axes, cf.extent);
	cf.normals = normals_of(coarse, 2.5 * p.voxel, p, true);
	cf.features = fpfh_of(coarse, cf.normals, 5 * p.voxel, p);
	return cf;
}

// The pallet constraint: a part at rest touches the pallet. The lowest model point under the pose (T maps scene
// into model) must lie within tol of z = 0, or the pose floats or sinks (a plate matched upside down on its own
// top face floats by its thickness).
bool on_pallet(const Eigen::Matrix4f &T_M_P, const Model &m, double tol)
{
	Eigen::Matrix4f T_P_M = T_M_P.inverse();
	float zmin = 1e30f;
	for (const auto &q : *m.coarse)
		zmin = std::min(zmin, T_P_M(2, 0) * q.x + T_P_M(2, 1) * q.y + T_P_M(2, 2) * q.z + T_P_M(2, 3));
	return std::fabs(zmin) <= tol;
}

// The other direction: of the model's voxels that face the camera under the pose, the fraction with a cluster
// voxel within one voxel. A plate's top face explains every point of a bracket's flat top (forward inliers 1.0),
// but most of the plate's own visible face would then be missing. (Self-occlusion is ignored: it only lowers
// the coverage of concave parts.)
double coverage(const Eigen::Matrix4f &T_M_P, const Model &m, const pcl::search::KdTree<pcl::PointXYZ> &cluster_tree,
		const Params &p)
{
	Eigen::Matrix4f T_P_M = T_M_P.inverse();
	Eigen::Vector3f cam((float)p.camera[0], (float)p.camera[1], (float)p.camera[2]);
	std::vector<int> idx(1);
	std::vector<float> d2(1);
	size_t facing = 0, seen = 0;
	for (size_t i = 0; i < m.coarse->size(); i++) {
		const auto &q = (*m.coarse)[i];
		const auto &n = (*m.coarse_normals)[i];
		Eigen::Vector3f x = T_P_M.block<3, 3>(0, 0) * Eigen::Vector3f(q.x, q.y, q.z) + T_P_M.block<3, 1>(0, 3);
		Eigen::Vector3f nn = T_P_M.block<3, 3>(0, 0) * Eigen::Vector3f(n.normal_x, n.normal_y, n.normal_z);
		Eigen::Vector3f v = (cam - x).normalized();
		if (nn.dot(v) < 0.3f) // the scan keeps surfaces within about 70-80 deg of the ray
			continue;
		facing++;
		pcl::PointXYZ px(x[0], x[1], x[2]);
		if (cluster_tree.nearestKSearch(px, 1, idx, d2) == 1 && d2[0] <= p.voxel * p.voxel)
			seen++;
	}
	return facing ? (double)seen / facing : 0;
}

// One cluster against one model, on the voxelised points: the best T_M_P (scene -> model) and its score.
void fit(const Cloud::Ptr &coarse, const ClusterFeatures &cf, const pcl::search::KdTree<pcl::PointXYZ> &tree,
	 const Model &m, const Params &p, Eigen::Matrix4f &best, double &best_frac, double &best_rms)
{
	std::vector<Eigen::Matrix4f> hyp;
	// PCA: model axes onto cluster axes, four proper sign choices
	for (int s = 0; s < 4; s++) {
		Eigen::Matrix3d a = cf.axes;
		if (s & 1)
			a.col(0) = -a.col(0);
		if (s & 2)
			a.col(1) = -a.col(1);
		a.col(2) = a.col(0).cross(a.col(1));
		Eigen::Matrix3d R = m.axes * a.transpose(); // scene -> model
		Eigen::Matrix4f T = Eigen::Matrix4f::Identity();
		T.block<3, 3>(0, 0) = R.cast<float>();
		T.block<3, 1>(0, 3) = (m.centroid - R * cf.centroid).cast<float>();
		hyp.push_back(T);
		// a partial view's centroid lies on the side facing the camera, not at the solid's centroid: also try
		// the view centroid on the model's extreme towards the camera
		Eigen::Vector3d v = (Eigen::Vector3d(p.camera[0], p.camera[1], p.camera[2]) - cf.centroid).normalized();
		Eigen::Vector3d u = R * v;
		double h = 0;
		for (const auto &q : *m.coarse)
			h = std::max(h, (Eigen::Vector3d(q.x, q.y, q.z) - m.centroid).dot(u));
		T.block<3, 1>(0, 3) = (m.centroid + h * u - R * cf.centroid).cast<float>();
		hyp.push_back(T);
	}
	// FPFH + SampleConsensusPrerejective (PCL's tutorial settings, with its leaf = our voxel)
	pcl::SampleConsensusPrerejective<pcl::PointXYZ, pcl::PointXYZ, pcl::FPFHSignature33> scp;
	scp.setInputSource(coarse);
	scp.setSourceFeatures(cf.features);
	scp.setInputTarget(m.coarse);
	scp.setTargetFeatures(m.features);
	scp.setMaximumIterations(p.ransac_iterations);
	scp.setNumberOfSamples(3);
	scp.setCorrespondenceRandomness(5);
	scp.setSimilarityThreshold(0.9f);
	scp.setMaxCorrespondenceDistance(2.5f * (float)p.voxel);
	scp.setInlierFraction(0.25f);
	Cloud aligned;
	scp.align(aligned);
	if (scp.hasConverged())
		hyp.push_back(scp.getFinalTransformation());
	best_frac = -1;
	best_rms = 1e9;
	best = hyp[0];
	// hypotheses are refined and scored on at most 1500 of the cluster's voxels
	Cloud::Ptr sub(new Cloud);
	size_t step = coarse->size() / 1500 + 1;
	for (size_t i = 0; i < coarse->size(); i += step)
		sub->push_back((*coarse)[i]);
	for (const auto &h : hyp) {
		Eigen::Matrix4f T = icp(sub, m, false, h, 3 * p.voxel, p.icp_iterations);
		T = icp(sub, m, false, T, p.voxel, p.icp_iterations);
		double frac, rms;
		score(*sub, T, m, p.inlier_mm, frac, rms);
		if (!on_pallet(T, m, 0.75 * p.voxel))
			frac = 0;
		else
			frac = std::min(frac, coverage(T, m, tree, p)); // both directions must agree
		if (frac > best_frac + 1e-3 || (frac > best_frac - 1e-3 && rms < best_rms)) {
			best = T;
			best_frac = frac;
			best_rms = rms;
		}
	}
}

std::vector<Detection> run_pipeline(const Cloud::Ptr &scene, const std::vector<Model> &models, const Params &p,
				    int *n_clusters)
{
	Cloud::Ptr above(new Cloud);
	pcl::PassThrough<pcl::PointXYZ> pt;
	pt.setInputCloud(scene);
	pt.setFilterFieldName("z");
	pt.setFilterLimits((float)p.pallet_eps, 1e6f);
	pt.filter(*above);
	Cloud::Ptr vox = voxelise(above, p.voxel);
	Cloud::Ptr clean(new Cloud);
	pcl::RadiusOutlierRemoval<pcl::PointXYZ> ror;
	ror.setInputCloud(vox);
	ror.setRadiusSearch(2.5 * p.voxel);
	ror.setMinNeighborsInRadius(8); /* a surface has ~20 voxels within 2.5 voxels; 1 % outliers about 3 */
	ror.filter(*clean);
	pcl::search::KdTree<pcl::PointXYZ>::Ptr tree(new pcl::search::KdTree<pcl::PointXYZ>);
	tree->setInputCloud(clean);
	std::vector<pcl::PointIndices> clusters;
	pcl::EuclideanClusterExtraction<pcl::PointXYZ> ec;
	ec.setClusterTolerance(2 * p.voxel);
	ec.setMinClusterSize(30);
	ec.setMaxClusterSize(1000000);
	ec.setSearchMethod(tree);
	ec.setInputCloud(clean);
	ec.extract(clusters);
	*n_clusters = (int)clusters.size();
	// full-resolution points to their cluster: the nearest voxel point's, within one voxel
	std::vector<int> label(clean->size(), -1);
	for (size_t c = 0; c < clusters.size(); c++)
		for (int i : clusters[c].indices)
			label[(size_t)i] = (int)c;
	std::vector<Cloud::Ptr> full(clusters.size());
	for (auto &f : full)
		f.reset(new Cloud);
	std::vector<int> idx(1);
	std::vector<float> d2(1);
	for (const auto &q : *above)
		if (tree->nearestKSearch(q, 1, idx, d2) == 1 && d2[0] <= p.voxel * p.voxel && label[(size_t)idx[0]] >= 0)
			full[(size_t)label[(size_t)idx[0]]]->push_back(q);
	std::vector<Detection> out;
	for (size_t c = 0; c < clusters.size(); c++) {
		Cloud::Ptr coarse(new Cloud);
		for (int i : clusters[c].indices)
			coarse->push_back((*clean)[(size_t)i]);
		ClusterFeatures cf = cluster_features(coarse, p);
		pcl::search::KdTree<pcl::PointXYZ> ctree;
		ctree.setInputCloud(coarse);
		int best_m = -1;
		Eigen::Matrix4f best_T = Eigen::Matrix4f::Identity();
		double best_frac = -1, best_rms = 1e9;
		for (size_t mi = 0; mi < models.size(); mi++) {
			Eigen::Matrix4f T;
			double frac, rms;
			fit(coarse, cf, ctree, models[mi], p, T, frac, rms);
			if (frac > best_frac + 1e-3 || (frac > best_frac - 1e-3 && rms < best_rms)) {
				best_m = (int)mi;
				best_T = T;
				best_frac = frac;
				best_rms = rms;
			}
		}
		// fine: the best model on (at most 10000 of) the cluster's full-resolution points, tight correspondences
		if (best_m >= 0 && best_frac >= p.min_inliers) {
			Cloud::Ptr fine(new Cloud);
			size_t step = full[c]->size() / 10000 + 1;
			for (size_t i = 0; i < full[c]->size(); i += step)
				fine->push_back((*full[c])[i]);
			const Model &m = models[(size_t)best_m];
			best_T = icp(fine, m, true, best_T, 1.0, p.icp_iterations);
			score(*fine, best_T, m, p.inlier_mm, best_frac, best_rms);
			best_frac = std::min(best_frac, coverage(best_T, m, ctree, p));
		}
		if (p.verbose) {
			Eigen::Matrix4d T = best_T.cast<double>().inverse();
			fprintf(stderr, "  cluster %zu: %zu voxels, %zu points: best %s inliers %.3f rms %.3f at (%.1f %.1f %.1f)\n",
				c, coarse->size(), full[c]->size(), best_m >= 0 ? models[(size_t)best_m].name.c_str() : "-",
				best_frac, best_rms, T(0, 3), T(1, 3), T(2, 3));
		}
		if (best_m < 0 || best_frac < p.min_inliers)
			continue; // unknown cluster
		Eigen::Matrix4d T_P_M = best_T.cast<double>().inverse();
		Detection d;
		d.model = models[(size_t)best_m].name;
		for (int i = 0; i < 3; i++) {
			for (int j = 0; j < 3; j++)
				d.T_P_M.r[3 * i + j] = T_P_M(i, j);
			d.T_P_M.t[i] = T_P_M(i, 3);
		}
		d.inliers = best_frac;
		d.rms = best_rms;
		out.push_back(d);
	}
	return out;
}

int read_truth(const std::string &path, std::vector<Truth> &out)
{
	json_error_t e;
	json_t *root = json_load_file(path.c_str(), 0, &e);
	if (!root)
		return cl_errorf(-CL_EFORMAT, "%s:%d: %s", path.c_str(), e.line, e.text);
	json_t *parts = json_object_get(root, "parts"), *unocc = json_object_get(root, "unoccluded_fraction"),
	       *vis = json_object_get(root, "visible_fraction");
	size_t i;
	json_t *p;
	int rc = 0;
	if (!json_is_array(parts))
		rc = cl_errorf(-CL_EFORMAT, "%s: no \"parts\" array", path.c_str());
	json_array_foreach(parts, i, p) {
		if (rc < 0)
			break;
		Truth t;
		json_t *m = json_object_get(p, "model"), *T = json_object_get(p, "T_P_M");
		if (!json_is_string(m) || !json_is_array(T) || json_array_size(T) != 16) {
			rc = cl_errorf(-CL_EFORMAT, "%s: parts[%zu]: needs model and 16 T_P_M numbers", path.c_str(), i);
			break;
		}
		t.model = json_string_value(m);
		double v[16];
		for (int k = 0; k < 16; k++)
			v[k] = json_number_value(json_array_get(T, (size_t)k));
		if ((rc = cl_tf_from_m16(v, path.c_str(), &t.T_P_M)) < 0)
			break;
		if (json_is_array(unocc))
			t.unoccluded = json_number_value(json_array_get(unocc, i));
		if (json_is_array(vis))
			t.visible = json_number_value(json_array_get(vis, i));
		out.push_back(t);
	}
	json_decref(root);
	return rc;
}

// Rotation error modulo the model's symmetries, degrees.
double rot_err_deg(const Truth &t, const Detection &d, const Model &m)
{
	double best = 1e9;
	for (const auto &S : m.symmetries) {
		cl_tf Ts = cl_tf_identity();
		for (int i = 0; i < 3; i++)
			for (int j = 0; j < 3; j++)
				Ts.r[3 * i + j] = S(i, j);
		cl_tf eq = cl_tf_mul(&t.T_P_M, &Ts);
		best = std::min(best, cl_tf_angle_between(&eq, &d.T_P_M) * 180 / M_PI);
	}
	return best;
}

double quantile(std::vector<double> v, double q)
{
	if (v.empty())
		return NAN;
	std::sort(v.begin(), v.end());
	double x = q * (double)(v.size() - 1);
	size_t i = (size_t)x;
	double f = x - (double)i;
	return i + 1 < v.size() ? v[i] * (1 - f) + v[i + 1] * f : v[i];
}

struct Summary {
	std::vector<double> time_ms, time8_ms, cpu_ms, terr, rerr;
	int truth = 0, tp = 0, fp = 0, clusters = 0;
	double rms_sum = 0;
};

int run_all(const std::string &dir, const std::vector<Model> &models, const Params &p, int max_scenes, Summary &s,
	    json_t *per_scene)
{
	for (int k = 0; k < max_scenes; k++) {
		char name[64];
		snprintf(name, sizeof name, "/scene_%02d", k);
		std::string ply = dir + name + ".ply", truth_path = dir + name + ".json";
		FILE *f = fopen(ply.c_str(), "rb");
		if (!f)
			break;
		fclose(f);
		cl_cloud c;
		int rc = cl_cloud_read_ply(ply.c_str(), &c);
		if (rc < 0)
			return rc;
		Cloud::Ptr scene = to_pcl(c);
		cl_cloud_finish(&c);
		std::vector<Truth> truth;
		if ((rc = read_truth(truth_path, truth)) < 0)
			return rc;
		int nc = 0;
		double t0 = now_ms(), c0 = cpu_ms();
		std::vector<Detection> det = run_pipeline(scene, models, p, &nc);
		double dt = now_ms() - t0, dc = cpu_ms() - c0;
		s.time_ms.push_back(dt);
		s.cpu_ms.push_back(dc);
		if (truth.size() == 8)
			s.time8_ms.push_back(dt);
		s.clusters += nc;
		// greedy matching: each detection to the nearest unmatched truth part of its model
		std::vector<bool> used(truth.size(), false);
		int tp = 0, fp = 0;
		json_t *jd = json_array();
		for (const auto &d : det) {
			const Model *m = nullptr;
			for (const auto &mm : models)
				if (mm.name == d.model)
					m = &mm;
			int bi = -1;
			double bd = 1e9;
			for (size_t i = 0; i < truth.size(); i++)
				if (!used[i] && truth[i].model == d.model) {
					double dd = cl_tf_dist_between(&truth[i].T_P_M, &d.T_P_M);
					if (dd < bd)
						bd = dd, bi = (int)i;
				}
			double re = bi >= 0 ? rot_err_deg(truth[(size_t)bi], d, *m) : 1e9;
			bool ok = bi >= 0 && bd <= 10.0 && re <= 10.0;
			if (p.verbose)
				fprintf(stderr, "  detection %s: nearest truth %d at %.2f mm, %.2f deg\n", d.model.c_str(), bi, bd, re);
			if (ok) {
				used[(size_t)bi] = true;
				tp++;
				s.terr.push_back(bd);
				s.rerr.push_back(re);
				s.rms_sum += d.rms;
			} else {
				fp++;
			}
			double m16[16];
			cl_tf_to_m16(&d.T_P_M, m16);
			json_t *jm = json_array();
			for (double v : m16)
				json_array_append_new(jm, json_real(v));
			json_array_append_new(jd, json_pack("{s:s, s:o, s:f, s:f, s:b, s:f, s:f}", "model", d.model.c_str(),
							    "T_P_M", jm, "inliers", d.inliers, "rms_mm", d.rms, "correct",
							    ok, "trans_err_mm", ok ? bd : -1.0, "rot_err_deg", ok ? re : -1.0));
		}
		s.truth += (int)truth.size();
		s.tp += tp;
		s.fp += fp;
		if (per_scene)
			json_array_append_new(per_scene, json_pack("{s:s, s:f, s:i, s:i, s:i, s:i, s:o}", "scene", name + 1,
								   "time_ms", dt, "parts", (int)truth.size(), "clusters",
								   nc, "correct", tp, "false_positives", fp,
								   "detections", jd));
		else
			json_decref(jd);
		fprintf(stderr, "%s: %zu parts, %d clusters, %zu detections, %d correct, %d false, %.0f ms (cpu %.0f ms)\n",
			name + 1, truth.size(), nc, det.size(), tp, fp, dt, dc);
	}
	return 0;
}

void print_row(const char *prefix, const Summary &s)
{
	printf("bench: %s_scenes %zu count\n", prefix, s.time_ms.size());
	printf("bench: %s_parts %d count\n", prefix, s.truth);
	printf("bench: %s_time_per_scene_median %.1f ms\n", prefix, quantile(s.time_ms, 0.5));
	printf("bench: %s_time_per_scene_max %.1f ms\n", prefix, quantile(s.time_ms, 1.0));
	printf("bench: %s_time_8parts_median %.1f ms\n", prefix, quantile(s.time8_ms, 0.5));
	printf("bench: %s_cpu_per_scene_median %.1f ms\n", prefix, quantile(s.cpu_ms, 0.5));
	printf("bench: %s_trans_err_median %.4f mm\n", prefix, quantile(s.terr, 0.5));
	printf("bench: %s_trans_err_p95 %.4f mm\n", prefix, quantile(s.terr, 0.95));
	printf("bench: %s_trans_err_max %.4f mm\n", prefix, quantile(s.terr, 1.0));
	printf("bench: %s_rot_err_median %.4f deg\n", prefix, quantile(s.rerr, 0.5));
	printf("bench: %s_rot_err_p95 %.4f deg\n", prefix, quantile(s.rerr, 0.95));
	printf("bench: %s_rot_err_max %.4f deg\n", prefix, quantile(s.rerr, 1.0));
	printf("bench: %s_recall %.1f %%\n", prefix, s.truth ? 100.0 * s.tp / s.truth : 0.0);
	printf("bench: %s_false_positives %d count\n", prefix, s.fp);
	fflush(stdout);
}

int usage(FILE *f, int rc)
{
	fprintf(f, "usage: bench_match_pcl [SCENES_DIR] [--voxel MM] [--ransac N] [--icp N] [--max-scenes N] "
		   "[--sweep]\n  SCENES_DIR defaults to $CL_BUILD/scenes (build-bench/scenes), made by mkscenes\n");
	return rc;
}

} // namespace

int main(int argc, char **argv)
{
	Params p;
	pcl::console::setVerbosityLevel(pcl::console::L_ALWAYS); // ICP's "not enough correspondences" is a verdict
	const char *b = getenv("CL_BUILD");
	std::string dir = std::string(b && *b ? b : "build-bench") + "/scenes", models_dir = "config/models";
	int max_scenes = 100;
	bool sweep = false;
	for (int i = 1; i < argc; i++) {
		std::string a = argv[i];
		auto num = [&](double lo, double hi) {
			if (i + 1 >= argc) {
				fprintf(stderr, "bench_match_pcl: %s needs a value\n", a.c_str());
				exit(usage(stderr, 2));
			}
			char *e;
			double v = strtod(argv[++i], &e);
			if (*e || !(v >= lo && v <= hi)) {
				fprintf(stderr, "bench_match_pcl: %s: expected a number in [%g, %g]\n", a.c_str(), lo, hi);
				exit(usage(stderr, 2));
			}
			return v;
		};
		if (a == "--voxel")
			p.voxel = num(0.2, 20);
		else if (a == "--ransac")
			p.ransac_iterations = (int)num(1, 1e7);
		else if (a == "--icp")
			p.icp_iterations = (int)num(1, 1000);
		else if (a == "--max-scenes")
			max_scenes = (int)num(1, 100);
		else if (a == "--sweep")
			sweep = true;
		else if (a == "--verbose")
			p.verbose = true;
		else if (a == "-h" || a == "--help")
			return usage(stdout, 0);
		else if (a[0] == '-')
			return usage(stderr, 2);
		else
			dir = a;
	}
	static const char *const names[] = { "plate", "bracket", "pin" };
	auto load_all = [&](const Params &pp, std::vector<Model> &ms) {
		ms.clear();
		for (const char *n : names) {
			Model m;
			if (load_model(models_dir, n, pp, m) < 0) {
				fprintf(stderr, "bench_match_pcl: %s\n", cl_err_msg());
				return false;
			}
			ms.push_back(m);
		}
		return true;
	};
	std::vector<Model> models;
	if (sweep) {
		// Fig. 6 of the paper, redone: accuracy and residual against time, voxel x iterations
		std::string sweep_path = dir + "/pcl_sweep.txt";
		FILE *sf = fopen(sweep_path.c_str(), "w");
		if (!sf) {
			fprintf(stderr, "bench_match_pcl: %s: %s\n", sweep_path.c_str(), strerror(errno));
			return 1;
		}
		const char *hdr = "# PCL pipeline sweep: voxel_mm ransac_iter icp_iter time_median_ms trans_med_mm rot_med_deg "
				  "rms_mean_mm recall_pct fp\n";
		fputs(hdr, stdout);
		fputs(hdr, sf);
		if (max_scenes > 8)
			max_scenes = 8; // 12 runs of the pipeline: the first 8 scenes (1 to 8 parts)
		for (double v : { 1.0, 2.0, 4.0 })
			for (int it : { 1000, 5000 })
				for (int ic : { 10, 30 }) {
					Params q = p;
					q.voxel = v;
					q.ransac_iterations = it;
					q.icp_iterations = ic;
					Summary s;
					if (!load_all(q, models) || run_all(dir, models, q, max_scenes, s, nullptr) < 0) {
						fprintf(stderr, "bench_match_pcl: %s\n", cl_err_msg());
						fclose(sf);
						return 1;
					}
					char row[256];
					snprintf(row, sizeof row, "pcl %.0f %d %d %.1f %.4f %.4f %.4f %.1f %d\n", v, it, ic,
						 quantile(s.time_ms, 0.5), quantile(s.terr, 0.5), quantile(s.rerr, 0.5),
						 s.tp ? s.rms_sum / s.tp : NAN, s.truth ? 100.0 * s.tp / s.truth : 0.0, s.fp);
					fputs(row, stdout);
					fputs(row, sf);
					fflush(stdout);
					fflush(sf);
				}
		fclose(sf);
		return 0;
	}
	if (!load_all(p, models))
		return 1;
	Summary s;
	json_t *per_scene = json_array();
	if (run_all(dir, models, p, max_scenes, s, per_scene) < 0) {
		fprintf(stderr, "bench_match_pcl: %s\n", cl_err_msg());
		json_decref(per_scene);
		return 1;
	}
	if (s.time_ms.empty()) {
		fprintf(stderr, "bench_match_pcl: no scenes in %s (run mkscenes first)\n", dir.c_str());
		json_decref(per_scene);
		return 1;
	}
	print_row("pcl", s);
	auto num = [](double v) { return std::isfinite(v) ? json_real(v) : json_null(); };
	json_t *root = json_object();
	json_object_set_new(root, "scenes", per_scene);
	json_object_set_new(root, "time_per_scene_median_ms", num(quantile(s.time_ms, 0.5)));
	json_object_set_new(root, "time_8parts_median_ms", num(quantile(s.time8_ms, 0.5)));
	json_object_set_new(root, "cpu_per_scene_median_ms", num(quantile(s.cpu_ms, 0.5)));
	json_object_set_new(root, "trans_err_median_mm", num(quantile(s.terr, 0.5)));
	json_object_set_new(root, "trans_err_p95_mm", num(quantile(s.terr, 0.95)));
	json_object_set_new(root, "rot_err_median_deg", num(quantile(s.rerr, 0.5)));
	json_object_set_new(root, "rot_err_p95_deg", num(quantile(s.rerr, 0.95)));
	json_object_set_new(root, "recall", num(s.truth ? (double)s.tp / s.truth : 0.0));
	json_object_set_new(root, "parts", json_integer(s.truth));
	json_object_set_new(root, "correct", json_integer(s.tp));
	json_object_set_new(root, "false_positives", json_integer(s.fp));
	json_object_set_new(root, "params", json_pack("{s:f, s:i, s:i, s:f, s:i}", "voxel_mm", p.voxel, "ransac_iterations",
						      p.ransac_iterations, "icp_iterations", p.icp_iterations,
						      "min_inliers", p.min_inliers, "threads", p.threads));
	std::string out = dir + "/pcl_result.json";
	if (json_dump_file(root, out.c_str(), JSON_INDENT(1)) < 0)
		fprintf(stderr, "bench_match_pcl: cannot write %s\n", out.c_str());
	json_decref(root);
	return 0;
}
