/* The matcher: finds every known part in a point cloud of the pallet and reports its pose T_P_M.
 *
 * Frames and units as DESIGN.md: the cloud is in the pallet frame P (mm, z up, pallet top at z = 0), a model
 * in its own frame M; a detection's T_P_M maps model points into P. Angles in radians unless named _deg.
 *
 * Pipeline (docs/matcher.md): pallet removal (z <= pallet_eps_mm, or within pallet_eps_mm of a fitted plane),
 * voxel downsampling (voxel_mm), outlier removal (voxels whose 3x3x3 neighbourhood holds too few raw points),
 * Euclidean clustering (cluster_radius_mm), then per cluster on a thread pool: hypotheses from the model's
 * resting faces x yaw (the pallet constraint) and from PCA frames (the four proper sign choices), each scored
 * on a subsample after a short ICP, the best refined by point-to-plane ICP (Tukey-weighted, trimmed) on the
 * full-resolution points near the part, then checked against the scene's height map (coverage, see-through
 * and continuation tests). A cluster may hold several parts (their inliers are removed in turn); a part split
 * into two clusters gives one detection; a cluster that no model explains counts as unknown.
 *
 * Models are meshes (sampled once, at load, to points with normals) or scanned clouds, with a precomputed
 * closest-point grid for O(1) correspondence lookups. A model may declare symmetries; a symmetric part's
 * equivalent poses are reported as one canonical pose (cl_match_canonical).
 *
 * Threads: a cl_match is used by one thread at a time; cl_match_run starts its own workers (params.threads)
 * and joins them before returning. No global state: two matchers are independent. Results are deterministic
 * for a given seed, whatever the number of threads. */
#ifndef CLAMPLESS_MATCH_H
#define CLAMPLESS_MATCH_H

#include "clampless/mesh.h"
#include "clampless/pose.h"

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct cl_match cl_match;

typedef struct cl_match_params {
	double voxel_mm;            /* downsampling voxel for search and clustering; default 2 */
	double pallet_eps_mm;       /* points with z <= eps (or within eps of the fitted plane) are pallet; 0.5 */
	bool pallet_fit_plane;      /* fit the pallet plane (tilted pallet) instead of z = 0; false */
	double outlier_ratio;       /* a voxel is an outlier when its 3x3x3 neighbourhood holds fewer raw points
	                               than this times the median neighbourhood; 0.1 */
	double cluster_radius_mm;   /* voxel centroids closer than this join one cluster; 0 = 1.5 voxel */
	int min_cluster_voxels;     /* smaller clusters are noise, neither matched nor counted; 15 */
	int yaw_steps;              /* yaw hypotheses per resting face besides the PCA ones (RANSAC-style
	                               sweep); 12 */
	int keep_hypotheses;        /* hypotheses refined by full ICP per model and seed; 3 */
	int icp_iterations;         /* coarse ICP iterations per kept hypothesis; 10 (the fine stage adds 9) */
	int refine_max_points;      /* full-resolution points the final ICP uses away from the model's edges (near them: all); 1000 */
	double inlier_mm;           /* a point within this of the model surface is an inlier; 0.5 */
	double max_rms_mm;          /* reject a fit whose inlier RMS is larger; 0.2 */
	double min_coverage;        /* reject a fit covering less of the model's visible footprint; 0.3 */
	double max_see_through;     /* reject when more of the footprint shows the scene below the model; 0.08 */
	double max_continuation;    /* reject when the scene surface continues past more of the outline; 0.6 */
	double max_lift_mm;         /* reject a pose whose lowest point is farther than this from the pallet (parts
	                               rest on it; one lying on another part is not reported); 3 */
	double ambiguity_margin;    /* ambiguous when the second-best distinct pose scores >= (1 - margin) *
	                               best; 0.03 */
	double max_yaw_slack_deg;   /* ambiguous when the fit turns this far about the vertical with its points
	                               fitting as well (cl_detection.yaw_slack_deg); 1 */
	int threads;                /* worker threads; default 2 */
	uint64_t seed;              /* for the pallet plane's RANSAC; default 1 */
} cl_match_params;

void cl_match_params_default(cl_match_params *p);

/* The clustering radius these parameters give (cluster_radius_mm, or 1.5 voxels when it is 0): surfaces farther
 * apart than this are separate clusters, so a scan with a longer stretch unseen cuts parts in pieces. */
double cl_match_cluster_radius(const cl_match_params *p);

/* A model's symmetries: rotations R (row-major, in M, about the point `center` of M) such that the model
 * rotated by R is the same solid; identity is implied. `continuous` adds every rotation about `axis` (through
 * `center`, unit or not). Of all equivalent poses T_P_M * S the matcher reports the one whose rotation is
 * nearest to the identity in P (model axes as close as possible to the pallet's). */
typedef struct cl_match_symmetry {
	int n_rotations;
	const double (*rotations)[9];
	bool continuous;
	double axis[3];
	double center[3]; /* mm, in M; zero: M's origin */
} cl_match_symmetry;

/* Parse a symmetry spec: "none", "A:N" (N-fold about M's axis A, one of x y z), "A:inf" (continuous about A),
 * optionally followed by ",flip" (adds 180 degrees about x, or z for A = x: a part whose two ends are alike),
 * and "@X,Y,Z" for the centre (default M's origin): "z:2,flip@0,0,7.5". The rotations live in `store` (room
 * for 64). Error (message names spec) when malformed. */
int cl_match_symmetry_parse(const char *spec, cl_match_symmetry *out, double (*store)[9]);

int cl_match_create(const cl_match_params *params, cl_match **out);
void cl_match_destroy(cl_match *m);

/* Add a model from a mesh (mm, in M; closed, counter-clockwise from outside): sampled to points with normals,
 * its resting faces and closest-point grid precomputed. Returns the model's index (0, 1, ...). Errors: name
 * empty, too long (63) or taken, empty or degenerate mesh, NaN vertices, a part larger than 2 m. */
int cl_match_add_mesh(cl_match *m, const char *name, const cl_mesh *mesh, const cl_match_symmetry *sym);
/* Add a model from a scanned cloud (mm, in M); normals are estimated (FLANN kNN) when it has none and
 * oriented away from the cloud's centroid. Resting faces come from its large planar patches. */
int cl_match_add_cloud(cl_match *m, const char *name, const cl_cloud *cloud, const cl_match_symmetry *sym);
/* Read FILE (STL/PLY mesh, or a PLY point cloud when it has no faces) and add it. */
int cl_match_add_file(cl_match *m, const char *name, const char *path, const cl_match_symmetry *sym);

int cl_match_model_count(const cl_match *m);
/* The model's name (owned by m), or NULL when out of range. */
const char *cl_match_model_name(const cl_match *m, int model);
/* The canonical representative of T_P_M among the model's symmetric equivalents (T_P_M itself when the
 * model has no symmetry or the index is out of range). */
cl_tf cl_match_canonical(const cl_match *m, int model, const cl_tf *T_P_M);
/* Error of an estimated pose against the truth, modulo the model's symmetry: the smallest rotation angle (rad)
 * over the equivalent poses, and the translation distance (mm). -CL_EINVAL for a bad model index. */
int cl_match_pose_error(const cl_match *m, int model, const cl_tf *est, const cl_tf *truth, double *angle,
			double *trans_mm);

/* The yaw a cloud leaves free at a pose (deg, probed as cl_detection.yaw_slack_deg is, on the cloud's points above
 * the pallet within 1 mm of the model there): at the truth, the bound any fit of that cloud has. Benchmarks. */
int cl_match_yaw_slack(const cl_match *m, int model, const cl_cloud *cloud, const cl_tf *T_P_M, double *deg);

typedef struct cl_detection {
	int model;           /* index into the matcher's models */
	cl_tf T_P_M;         /* canonical pose */
	double rms_mm;       /* RMS point-to-surface distance of the inliers */
	double inlier_frac;  /* inliers / scene points in the model's neighbourhood */
	int n_inliers;       /* full-resolution inlier points */
	double coverage;     /* fraction of the model's top-view footprint that the scan measured */
	double confidence;   /* 0..1: coverage, inlier fraction, rms, the margin over the next pose, the yaw slack */
	double margin;       /* 1 - second-best / best score, over distinct poses and models (1 when none) */
	double yaw_slack_deg; /* how far the fit turns about the vertical before its points fit it worse: the
	                         data's own bound on the yaw (a part seen from above has it from its outline; a pin
	                         on its end, from the chord of its flat). Probed 0.1 to 12.8 deg each way, doubling;
	                         0 when even 0.1 deg is told apart, 12.8 when none is */
	bool ambiguous;      /* margin < ambiguity_margin or yaw_slack_deg > max_yaw_slack_deg: do not pick */
	int cluster;         /* the cluster it was found in */
} cl_detection;

typedef struct cl_match_result {
	size_t n_detections;
	cl_detection *detections; /* owned; free with cl_match_result_finish */
	int n_clusters;           /* clusters searched */
	int unknown_clusters;     /* clusters (or leftovers of clusters) that no model explains */
	int clusters_reused;      /* clusters matched while the scan was taken (cl_match_scan_finish), 0 otherwise */
	int clusters_pieces;      /* clusters not matched: pieces of a part a larger cluster's detection explains */
	size_t n_points_used;     /* points above the pallet and not outliers */
	double time_ms;           /* wall time of cl_match_run */
} cl_match_result;

/* Match a cloud (in P). *out is filled (zeroed first); on error it stays empty. Errors: NULL arguments, no
 * models, NaN-only or empty cloud is not an error (no detections), out of memory. */
int cl_match_run(cl_match *m, const cl_cloud *cloud, cl_match_result *out);
void cl_match_result_finish(cl_match_result *r);

/* Matching a scan while it is being taken: the clusters the laser has left behind are matched during the sweep,
 * so that only those it swept last remain when it ends. The cloud grows by whole profiles (each call's cloud
 * begins with the previous call's points); `ahead` is the newest profile's laser plane, oriented so that
 * ahead[0..2] . p + ahead[3] > 0 (mm, in P) holds for the points still to come, and is <= 0 for every point
 * already measured or never to be (the plane sweeps monotonically). A cluster counts as complete when its box,
 * grown by a margin (10 mm and the clustering radius) and raised to the tallest model's height, is behind the
 * plane. Its match is kept by the voxels it holds: the finish reuses it for a cluster holding the same voxels
 * and matches every other one. The outlier test's references are fixed at the first update that holds enough
 * voxels, so the final clusters are those of one consistent build. With pallet_fit_plane (a plane fitted to the
 * whole cloud) nothing is matched early.
 *
 * Threads: one thread at a time calls update and finish (each runs like cl_match_run: the update on one worker
 * thread, so that acquisition keeps a core; the finish on params.threads); cl_match_scan_cancel may be called
 * from any thread and makes a running and every later update of this scan return at the next cluster. The
 * matcher must outlive the scan and not change while it runs. */
typedef struct cl_match_scan cl_match_scan;
int cl_match_scan_create(cl_match *m, cl_match_scan **out);
void cl_match_scan_destroy(cl_match_scan *s);
/* Forget everything: a new scan begins. */
void cl_match_scan_reset(cl_match_scan *s);
/* Match the complete clusters of the scan so far that are not matched yet; returns how many it matched. */
int cl_match_scan_update(cl_match_scan *s, const cl_cloud *cloud, const double ahead[4]);
void cl_match_scan_cancel(cl_match_scan *s);
/* The whole scan: as cl_match_run, reusing the clusters matched during it (out->clusters_reused). */
int cl_match_scan_finish(cl_match_scan *s, const cl_cloud *cloud, cl_match_result *out);

/* The result as JSON text (the `clamplessctl match` format), malloc'd for the caller; NULL when out of memory. */
char *cl_match_result_json(const cl_match *m, const cl_match_result *r);

#ifdef __cplusplus
}
#endif
#endif
