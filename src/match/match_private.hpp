/* The matcher's insides (C++17, Eigen): model data, the preprocessed scene, ICP, and the per-cluster search.
 * Not a public interface: include/clampless/match.h is. */
#ifndef CLAMPLESS_MATCH_PRIVATE_HPP
#define CLAMPLESS_MATCH_PRIVATE_HPP

#include "clampless/match.h"

/* Eigen 3.4's AVX/AVX-512 bfloat16 paths have unused variables, and GCC 12 takes its AVX-512 reductions'
 * _mm256_undefined_pd() for an uninitialised read: -march=native (the bench build) on an AVX-512 machine would
 * stop on either */
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wunused-variable"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <Eigen/Dense>
#pragma GCC diagnostic pop

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

namespace clm {

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;

/* A rigid transform T_a_b: p_a = R p_b + t. */
struct Pose {
	Mat3 R = Mat3::Identity();
	Vec3 t = Vec3::Zero();
	Pose inverse() const
	{
		Pose o;
		o.R = R.transpose();
		o.t = -(o.R * t);
		return o;
	}
	Pose operator*(const Pose &b) const
	{
		Pose o;
		o.R = R * b.R;
		o.t = R * b.t + t;
		return o;
	}
	Vec3 operator*(const Vec3 &p) const { return R * p + t; }
};

Pose pose_from_tf(const cl_tf &T);
cl_tf tf_from_pose(const Pose &P);
double rot_angle(const Mat3 &R); /* angle of R, [0, pi] */
Mat3 rot_z(double a);
/* Re-orthonormalise (drift after many small updates). */
Mat3 orthonormalize(const Mat3 &R);

/* Closest-sample grid over the model's bounding box plus a margin: for each cell, the index of the model
 * sample nearest the cell's centre (seeded from the samples, spread by two raster passes), -1 outside the
 * box. Owns its array. */
struct ClosestGrid {
	float ox = 0, oy = 0, oz = 0, cell = 1, inv = 1;
	int nx = 0, ny = 0, nz = 0;
	std::vector<int32_t> idx;
	bool inside(float x, float y, float z) const
	{
		float fx = (x - ox) * inv, fy = (y - oy) * inv, fz = (z - oz) * inv;
		return fx >= 0 && fy >= 0 && fz >= 0 && fx < nx && fy < ny && fz < nz;
	}
	int32_t lookup(float x, float y, float z) const
	{
		float fx = (x - ox) * inv, fy = (y - oy) * inv, fz = (z - oz) * inv;
		if (!(fx >= 0 && fy >= 0 && fz >= 0))
			return -1;
		int ix = (int)fx, iy = (int)fy, iz = (int)fz;
		if (ix >= nx || iy >= ny || iz >= nz)
			return -1;
		return idx[((size_t)iz * ny + iy) * nx + ix];
	}
};

/* One way the model rests on the pallet: frame S has z up, the face at z = 0, the centre of mass above the
 * origin. A resting part is T_P_M = Trans(x, y, 0) Rz(yaw) T_S_M. */
struct RestFace {
	Pose T_S_M;
	double height;      /* top of the part above the face */
	double top_cx, top_cy; /* centroid of the top-view footprint in S */
	double top_angle;   /* principal axis of the footprint in S, rad */
	double aniso;       /* ratio of the footprint's principal extents (>= 1) */
	double area;        /* supporting face area, mm^2 */
	/* A line contact (a facet of a cylinder's side, the mesh's stand-in for a curve): the line's direction in M.
	 * The facets only approximate where a round part settles, so the fit may roll it about the line. Zero for a
	 * true face. */
	Vec3 roll_M = Vec3::Zero();
	/* top-view height map in S (cell = the matcher's voxel): for translation votes on fragments */
	double mx0 = 0, my0 = 0, mcell = 1;
	int mw = 0, mh = 0, mcells = 0;
	std::vector<float> map;
	std::vector<float> cz, cx, cy; /* the defined cells sorted by height: height, centre x, centre y */
	std::vector<uint8_t> cin;       /* of those, 1 when all four neighbours are defined (not on the outline) */
	std::vector<int32_t> cix, ciy;  /* their cell indices: the translation vote's inner loop */
};

struct Model {
	std::string name;
	std::vector<float> pts, nrm; /* dense surface samples with unit outward normals, M */
	std::vector<float> hm;       /* samples thinned to one a hm_cell cube for height maps, M */
	double hm_cell = 1;          /* mm: half the matcher's voxel, at most 1, so that every voxel-sized cell of a
				      * top view the part covers holds a sample (a 1 mm voxel left holes) */
	ClosestGrid grid;
	std::vector<int32_t> nbr;    /* the 8 nearest samples of each sample (FLANN kd-tree, at load) */
	std::vector<uint8_t> edge;   /* 1: a sample within ~1 mm of a sharp edge (a neighbour's normal > 30 deg off) */
	std::vector<uint8_t> near_edge; /* the edge band grown to ~2 mm: beyond it a facet's plane is the closest */
	std::vector<uint8_t> flat;   /* 1: all 8 neighbours on this sample's plane (a large flat facet) */
	std::vector<uint32_t> stri;  /* mesh models: the triangle each sample lies on */
	std::vector<float> tris;     /* mesh models: 9 floats a triangle (M), for exact closest points */
	std::vector<float> tnrm;     /* each triangle's face normal (b - a) x (c - a), unnormalised, and its length */
	std::vector<float> tplane;   /* each triangle's plane: unit normal and offset, so n . q - d bounds q's distance */
	double lat_mm = 0;           /* lateral slack of a grid lookup (half a cell diagonal + sample spacing) */
	std::vector<RestFace> faces;
	Vec3 centroid = Vec3::Zero(); /* of the samples */
	Mat3 pca = Mat3::Identity();  /* principal axes (columns, largest first, det +1) */
	Vec3 pca_val = Vec3::Zero();
	Vec3 com = Vec3::Zero();
	double radius = 0;            /* max sample distance from centroid */
	double radius_xy = 0;         /* max over rest faces of the footprint radius */
	double area = 0;
	std::vector<Mat3> sym;        /* equivalent rotations about sym_center, identity first */
	bool sym_cont = false;
	Vec3 sym_axis = Vec3::UnitZ();
	Vec3 sym_center = Vec3::Zero();
};

/* Build a model from samples with normals (M): grid, PCA, thinned height-map samples. faces must be set by
 * the caller (mesh: planar groups; cloud: normal bins). */
int model_finish(Model &m, double spacing);
int model_from_mesh(Model &m, const cl_mesh *mesh);
int model_from_cloud(Model &m, const cl_cloud *cloud);
int model_set_symmetry(Model &m, const cl_match_symmetry *sym);
/* The faces' top-view height maps at `cell` mm. */
void model_face_maps(Model &m, double cell);

/* The pose T S (S among the model's symmetries, about its centre) whose rotation is nearest to Rref. */
Pose nearest_equivalent(const Model &m, const Pose &T, const Mat3 &Rref);
/* Distance between two poses of one model, modulo its symmetry: angle (rad) and translation (mm). */
void sym_distance(const Model &m, const Pose &a, const Pose &b, double *angle, double *trans);

/* Correspondence of a point q (model frame) on the model: signed point-to-plane distance, the robust
 * distance used for weights and inlier tests, and the sample normal. False when q is outside the grid. */
struct Corr {
	float dpl, dist;
	const float *n;
};
inline bool corr(const Model &m, float qx, float qy, float qz, Corr *c)
{
	int32_t i = m.grid.lookup(qx, qy, qz);
	if (i < 0)
		return false;
	const float *s = &m.pts[3 * (size_t)i], *n = &m.nrm[3 * (size_t)i];
	float dx = qx - s[0], dy = qy - s[1], dz = qz - s[2];
	float dpl = n[0] * dx + n[1] * dy + n[2] * dz;
	float de = std::sqrt(dx * dx + dy * dy + dz * dz);
	float ex = de - (float)m.lat_mm;
	if (ex < 0)
		ex = 0;
	c->dpl = dpl;
	c->dist = std::sqrt(dpl * dpl + ex * ex);
	c->n = n;
	return true;
}

/* The sample nearest to q (model frame): the grid's guess, then a descent over the neighbour graph. -1 when q is
 * outside the grid. */
inline int32_t nearest_sample(const Model &m, float qx, float qy, float qz, int32_t start = -1)
{
	int32_t i = start >= 0 ? start : m.grid.lookup(qx, qy, qz);
	if (i < 0)
		return -1;
	auto d2 = [&](int32_t k) {
		const float *s = &m.pts[3 * (size_t)k];
		float dx = qx - s[0], dy = qy - s[1], dz = qz - s[2];
		return dx * dx + dy * dy + dz * dz;
	};
	float best = d2(i);
	for (int step = 0; step < 16; step++) {
		int32_t bi = i;
		const int32_t *nb = &m.nbr[8 * (size_t)i];
		for (int k = 0; k < 8; k++) {
			float d = d2(nb[k]);
			if (d < best) {
				best = d;
				bi = nb[k];
			}
		}
		if (bi == i)
			break;
		i = bi;
	}
	return i;
}

/* The exact closest point on a mesh model's surface to q (M): over the triangles of the nearest sample and its
 * neighbours. hint (optional, in and out): the nearest sample of the same point at the previous ICP iteration,
 * where the search starts instead of the grid (the pose moved little: a step or two of descent, no grid miss);
 * -1 at first. *c the point, *n the unit direction of the distance gradient (the face normal inside a face, from
 * c to q on an edge or a vertex), *d the signed distance along n. False outside the grid or for a cloud model. */
bool closest_on_mesh(const Model &m, const float q[3], float c[3], float n[3], float *d, int32_t *hint = nullptr);

/* Open-addressing hash from a voxel key to a voxel index. */
struct VoxHash {
	std::vector<uint64_t> keys; /* 0 = empty; stored as key + 1 */
	std::vector<int32_t> vals;
	uint64_t mask = 0;
	void reserve(size_t n);
	/* Index for key, inserting `next` when absent (then *inserted = true). */
	int32_t insert(uint64_t key, int32_t next, bool *inserted);
	int32_t find(uint64_t key) const;
};

inline uint64_t vox_key(int64_t ix, int64_t iy, int64_t iz)
{
	const int64_t off = 1 << 20;
	return (uint64_t)(ix + off) | ((uint64_t)(iy + off) << 21) | ((uint64_t)(iz + off) << 42);
}

/* The scene after pallet removal, downsampling, outlier removal and clustering. Frame Q: the pallet frame, or
 * the fitted pallet plane's frame (T_P_Q) when fitting. */
struct Scene {
	Pose T_P_Q;
	double voxel = 2;
	std::vector<float> raw;       /* kept points (Q), grouped by voxel */
	std::vector<uint32_t> vstart; /* voxel v's raw points: [vstart[v], vstart[v + 1]) */
	std::vector<float> vc;        /* voxel centroids */
	std::vector<int32_t> vix;     /* voxel integer coordinates, 3 per voxel */
	std::vector<int32_t> vcluster; /* cluster of each voxel, -1 outlier or noise */
	VoxHash hash;
	std::vector<std::vector<int32_t>> clusters; /* voxel ids, clusters >= min size, largest first */
	/* Height map (top view, cell = voxel): highest kept point or pallet point per cell, NaN when none. */
	double hx0 = 0, hy0 = 0;
	int hnx = 0, hny = 0;
	std::vector<float> hmax;
	float height(int ix, int iy) const
	{
		if (ix < 0 || iy < 0 || ix >= hnx || iy >= hny)
			return NAN;
		return hmax[(size_t)iy * hnx + ix];
	}
};

/* The outlier test's references (point-weighted medians of a voxel's 3x3x3 block and own point counts). A scan
 * matched while it is taken fixes them once enough of it is in, so that a cluster's voxels come out the same
 * in every later build of the growing cloud. */
struct OutlierRef {
	bool set = false;
	double block = 0, count = 0;
	size_t voxels = 0; /* voxels of the build that measured them */
};

/* ref: NULL, or used when set, else filled with this build's values. */
int scene_build(Scene &s, const cl_match_params &p, const cl_cloud *cloud, OutlierRef *ref = nullptr);

/* Does the model at the pose whose inverse is Ti (T_M_Q) explain voxel v: its centroid within max(2 mm, a voxel)
 * of the surface? */
inline bool explains_voxel(const Model &m, const Scene &s, const Pose &Ti, int32_t v)
{
	const float *pv = &s.vc[3 * (size_t)v];
	Vec3 q = Ti * Vec3(pv[0], pv[1], pv[2]);
	Corr c;
	return corr(m, (float)q[0], (float)q[1], (float)q[2], &c) && c.dist <= std::max(2.0, s.voxel);
}

/* ICP (point-to-plane, Tukey-weighted, trimmed at a distance that shrinks from dmax0 to dmax1 over the
 * iterations) of points (Q, 3 floats each, every `step`-th of n) to the model; T is T_Q_M, updated in place.
 * rest: a part resting on that face moves by yaw about z and x, y only (roll: and rolls about a line contact,
 * RestFace::roll_M); nullptr: all six degrees of freedom. alpha >= 0: exact nearest samples
 * (nearest_sample; else the grid's), and alpha > 0 adds point-to-point error of that weight at sharp edges. Returns the number of
 * correspondences of the last iteration. held (optional): how well the last iteration's points hold the part in
 * x, y: the smaller over the larger eigenvalue of their normal equations' x, y block (0: free to slide one way,
 * as a lying pin whose ends are hidden; 1: held alike every way). */
int icp(const Model &m, const float *pts, size_t n, size_t step, Pose &T, int iters, double dmax0, double dmax1,
	const RestFace *rest, double alpha, bool roll = false, double *held = nullptr);

/* A point p's signed distance to the model's surface at the pose whose inverse is Ti, and its direction (M): exact
 * on a mesh; on a cloud model the closest-sample grid's (its lateral slack blurs the outline: the yaw slack comes
 * out wider, never narrower). False outside the model's grid. */
bool surface_offset(const Model &m, const Pose &Ti, const float p[3], float *d, float n[3]);
/* How far a fit (T_Q_M on points in Q) turns about the vertical, each way, before its points near the outline fit it
 * clearly worse, each turned pose shifted in x, y to suit them best: the yaw the data leave free (deg; probes
 * 0.1 .. 12.8 doubling, 0 when the first is told apart; 0 for a part round about a vertical axis). At most 256
 * points, evenly: a few milliseconds a part.
 * centred (optional): T turned to the middle of the free range (T itself when it is in the middle). */
double yaw_slack(const Model &m, const std::vector<float> &pts, const Pose &T, Pose *centred = nullptr);

/* The resting face a pose came from (face >= 0), or nullptr for a free pose. */
inline const RestFace *rest_of(const Model &m, int face)
{
	return face >= 0 ? &m.faces[(size_t)face] : nullptr;
}

/* Soft inlier score: sum over points of max(0, 1 - (d / tau)^2); d from the closest-sample grid, or with exact
 * the exact distance to a mesh model's surface (the grid's lateral slack blurs an outline by a millimetre). */
double soft_score(const Model &m, const float *pts, size_t n, size_t step, const Pose &T, double tau,
		  bool exact = false);

/* The checks of a pose against the scene's height map. */
struct ViewCheck {
	int footprint = 0, covered = 0, see_through = 0, boundary = 0, continued = 0;
	double min_z = 0; /* the part's lowest point (Q) */
	double coverage() const { return footprint ? (double)covered / footprint : 0; }
	double see_frac() const { return footprint ? (double)see_through / footprint : 1; }
	double cont_frac() const { return boundary ? (double)continued / boundary : 0; }
};
void view_check(const Model &m, const Scene &s, const Pose &T, ViewCheck *out);

struct ClusterResult {
	bool done = false;  /* match_cluster ran on it, or it is a piece */
	bool piece = false; /* not matched: a piece of a part a larger cluster's detection explains */
	std::vector<cl_detection> dets;
	std::vector<double> held;                    /* of each detection: how well its points hold it in x, y */
	std::vector<std::vector<int32_t>> leftovers; /* unexplained components (voxel ids) */
};

struct Matcher;
void match_cluster(const Matcher &mt, const Scene &s, int ci, ClusterResult *out);

struct Matcher {
	cl_match_params p;
	std::vector<Model> models;
};

} // namespace clm

struct cl_match {
	clm::Matcher mt;
};

#endif
