// bench_match: our matcher on the shared synthetic pallets (build-bench/scenes, written by tools/mkscenes),
// scored against their truth, side by side with the PCL baseline's row (pcl_result.json, written by
// bench_match_pcl in the same `make bench` run), then the paper's Fig. 6 redone (RMS residual and pose error
// against computation time for voxel sizes 1, 2, 4 mm and a range of hypothesis / ICP iteration counts) as a
// table and build-bench/fig6.png.
//
// Scoring (as bench_match_pcl): a detection is a true positive when its model is the truth's, its origin is within
// 10 mm of the truth's and its rotation within 10 deg of one of the truth's symmetric equivalents (docs/models.md);
// anything else is a false positive. Errors are over true positives (cl_match_pose_error: modulo symmetry), and
// apart over the "pickable" ones, not flagged ambiguous (the daemon never picks an ambiguous fit).
// Times: wall time of cl_match_run on 2 threads, and the process CPU time it used; of each scene the median of
// BENCH_REPEAT (3) runs, which must all give the same answer.
//
// usage: bench_match [SCENES_DIR] [--models DIR] [--max-scenes N] [--no-sweep]
#include "clampless/error.h"
#include "clampless/match.h"
#include "clampless/mesh.h"
#include "clampless/pose.h"

#include <jansson.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <string>
#include <vector>

namespace {

struct ModelDef {
	const char *name, *file, *sym;
};
// docs/models.md
const ModelDef model_defs[] = { { "plate", "plate.stl", "z:2,flip" }, { "bracket", "bracket.stl", "none" },
				{ "pin", "pin.stl", "z:2" } };

struct TruthPart {
	std::string model;
	cl_tf T;
	double unoccluded;
};

struct Scene {
	std::string name;
	cl_cloud cloud{};
	std::vector<TruthPart> parts;
};

struct Summary {
	std::vector<double> time_ms, cpu_ms, time8_ms, terr, rerr, rms;
	std::vector<double> terr_pick, rerr_pick; /* of detections not flagged ambiguous: the ones a cell would pick */
	std::vector<double> slack_truth;          /* the yaw each scene's data leave free at the truth, per part */
	int truth = 0, tp = 0, fp = 0, half = 0, half_tp = 0, unknown = 0, ambiguous = 0;
};

double quantile(std::vector<double> v, double q)
{
	if (v.empty())
		return NAN;
	std::sort(v.begin(), v.end());
	double k = q * (v.size() - 1);
	size_t i = (size_t)std::floor(k);
	if (i + 1 >= v.size())
		return v.back();
	return v[i] + (k - i) * (v[i + 1] - v[i]);
}

double cpu_now_ms()
{
	timespec ts;
	clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
	return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

bool load_scenes(const std::string &dir, int max_scenes, std::vector<Scene> &out)
{
	for (int k = 0; k < max_scenes; k++) {
		char base[64];
		snprintf(base, sizeof base, "scene_%02d", k);
		std::string ply = dir + "/" + base + ".ply", js = dir + "/" + base + ".json";
		FILE *f = fopen(ply.c_str(), "rb");
		if (!f)
			break;
		fclose(f);
		Scene s;
		s.name = base;
		if (cl_cloud_read_ply(ply.c_str(), &s.cloud) < 0) {
			fprintf(stderr, "bench_match: %s\n", cl_err_msg());
			return false;
		}
		json_error_t e;
		json_t *root = json_load_file(js.c_str(), 0, &e);
		if (!root) {
			fprintf(stderr, "bench_match: %s:%d: %s\n", js.c_str(), e.line, e.text);
			return false;
		}
		json_t *parts = json_object_get(root, "parts"), *unocc = json_object_get(root, "unoccluded_fraction");
		for (size_t i = 0; i < json_array_size(parts); i++) {
			json_t *p = json_array_get(parts, i), *T = json_object_get(p, "T_P_M");
			double m[16];
			for (int j = 0; j < 16; j++)
				m[j] = json_number_value(json_array_get(T, j));
			TruthPart tp;
			tp.model = json_string_value(json_object_get(p, "model"));
			if (cl_tf_from_m16(m, js.c_str(), &tp.T) < 0) {
				fprintf(stderr, "bench_match: %s\n", cl_err_msg());
				return false;
			}
			tp.unoccluded = unocc ? json_number_value(json_array_get(unocc, i)) : 1.0;
			s.parts.push_back(tp);
		}
		json_decref(root);
		out.push_back(std::move(s));
	}
	return true;
}

cl_match *make_matcher(const std::string &models_dir, const cl_match_params &p)
{
	cl_match *m = nullptr;
	if (cl_match_create(&p, &m) < 0) {
		fprintf(stderr, "bench_match: %s\n", cl_err_msg());
		return nullptr;
	}
	for (const ModelDef &d : model_defs) {
		double store[64][9];
		cl_match_symmetry sym;
		std::string path = models_dir + "/" + d.file;
		if (cl_match_symmetry_parse(d.sym, &sym, store) < 0 || cl_match_add_file(m, d.name, path.c_str(), &sym) < 0) {
			fprintf(stderr, "bench_match: %s\n", cl_err_msg());
			cl_match_destroy(m);
			return nullptr;
		}
	}
	return m;
}

/* Run every scene; per-detection scoring against the truth. */
int model_index(const cl_match *m, const std::string &name)
{
	for (int i = 0; i < cl_match_model_count(m); i++)
		if (name == cl_match_model_name(m, i))
			return i;
	return -1;
}

/* Two runs' answers alike, field by field (the matcher is deterministic for a given seed). */
bool same_answer(const cl_match_result &a, const cl_match_result &b)
{
	if (a.n_detections != b.n_detections || a.unknown_clusters != b.unknown_clusters)
		return false;
	for (size_t i = 0; i < a.n_detections; i++) {
		const cl_detection &x = a.detections[i], &y = b.detections[i];
		if (x.model != y.model || memcmp(&x.T_P_M, &y.T_P_M, sizeof x.T_P_M) != 0 || x.rms_mm != y.rms_mm ||
		    x.confidence != y.confidence || x.yaw_slack_deg != y.yaw_slack_deg || x.ambiguous != y.ambiguous)
			return false;
	}
	return true;
}

/* Each scene is matched `repeats` times (BENCH_REPEAT, 3 by default): its time is the median run's (this shared
 * machine's noise is larger than the differences worth measuring), and every run must give the first's answer. */
bool run_all(cl_match *m, const std::vector<Scene> &scenes, Summary &s, bool verbose)
{
	const int repeats = getenv("BENCH_REPEAT") ? std::max(1, atoi(getenv("BENCH_REPEAT"))) : 3;
	for (const Scene &sc : scenes) {
		cl_match_result r;
		std::vector<double> wall, cpus;
		for (int k = 0; k < repeats; k++) {
			cl_match_result rk;
			double c0 = cpu_now_ms();
			if (cl_match_run(m, &sc.cloud, k ? &rk : &r) < 0) {
				fprintf(stderr, "bench_match: %s: %s\n", sc.name.c_str(), cl_err_msg());
				return false;
			}
			cpus.push_back(cpu_now_ms() - c0);
			wall.push_back(k ? rk.time_ms : r.time_ms);
			if (k) {
				bool same = same_answer(r, rk);
				cl_match_result_finish(&rk);
				if (!same) {
					fprintf(stderr, "bench_match: %s: run %d answered differently from run 1 (not deterministic)\n",
						sc.name.c_str(), k + 1);
					cl_match_result_finish(&r);
					return false;
				}
			}
		}
		double cpu = quantile(cpus, 0.5);
		r.time_ms = quantile(wall, 0.5);
		s.time_ms.push_back(r.time_ms);
		s.cpu_ms.push_back(cpu);
		if (sc.parts.size() == 8)
			s.time8_ms.push_back(r.time_ms);
		s.unknown += r.unknown_clusters;
		std::vector<char> used(sc.parts.size(), 0);
		int tp = 0, fp = 0;
		for (size_t i = 0; i < r.n_detections; i++) {
			const cl_detection &d = r.detections[i];
			const char *name = cl_match_model_name(m, d.model);
			int best = -1;
			double bt = 1e9, ba = 0;
			for (size_t j = 0; j < sc.parts.size(); j++) {
				if (used[j] || sc.parts[j].model != name)
					continue;
				double a, t;
				cl_match_pose_error(m, d.model, &d.T_P_M, &sc.parts[j].T, &a, &t);
				if (t < 10 && a < 10 * M_PI / 180 && t < bt) {
					bt = t;
					ba = a;
					best = (int)j;
				}
			}
			s.ambiguous += d.ambiguous;
			if (best < 0) {
				fp++;
				if (verbose)
					printf("# %s: false positive %s at (%.1f, %.1f, %.1f) rms %.3f cov %.2f\n", sc.name.c_str(), name,
					       d.T_P_M.t[0], d.T_P_M.t[1], d.T_P_M.t[2], d.rms_mm, d.coverage);
				continue;
			}
			used[best] = 1;
			tp++;
			if (verbose)
				printf("# %s: %s err %.3f mm %.3f deg: d = (%.3f, %.3f, %.3f) rms %.3f cov %.2f conf %.2f "
				       "slack %.1f deg%s\n",
				       sc.name.c_str(), name, bt, ba * 180 / M_PI, d.T_P_M.t[0] - sc.parts[best].T.t[0],
				       d.T_P_M.t[1] - sc.parts[best].T.t[1], d.T_P_M.t[2] - sc.parts[best].T.t[2], d.rms_mm, d.coverage,
				       d.confidence, d.yaw_slack_deg, d.ambiguous ? " ambiguous" : "");
			s.terr.push_back(bt);
			s.rerr.push_back(ba * 180 / M_PI);
			if (!d.ambiguous) {
				s.terr_pick.push_back(bt);
				s.rerr_pick.push_back(ba * 180 / M_PI);
			}
			s.rms.push_back(d.rms_mm);
		}
		for (size_t j = 0; j < sc.parts.size(); j++) {
			double sl;
			if (cl_match_yaw_slack(m, model_index(m, sc.parts[j].model), &sc.cloud, &sc.parts[j].T, &sl) == 0)
				s.slack_truth.push_back(sl);
			if (sc.parts[j].unoccluded >= 0.5) {
				s.half++;
				s.half_tp += used[j];
			}
			if (!used[j] && verbose)
				printf("# %s: missed %s at (%.1f, %.1f), unoccluded %.2f\n", sc.name.c_str(), sc.parts[j].model.c_str(),
				       sc.parts[j].T.t[0], sc.parts[j].T.t[1], sc.parts[j].unoccluded);
		}
		s.truth += (int)sc.parts.size();
		s.tp += tp;
		s.fp += fp;
		if (verbose)
			printf("# %s: %zu parts, %d found, %d false, %d unknown clusters, %.1f ms (cpu %.1f ms)\n", sc.name.c_str(),
			       sc.parts.size(), tp, fp, r.unknown_clusters, r.time_ms, cpu);
		cl_match_result_finish(&r);
	}
	return true;
}

void print_summary(const char *prefix, const Summary &s)
{
	printf("bench: %s.scenes %zu count\n", prefix, s.time_ms.size());
	printf("bench: %s.parts %d count\n", prefix, s.truth);
	printf("bench: %s.ms_per_scene %.1f ms\n", prefix, quantile(s.time_ms, 0.5));
	printf("bench: %s.ms_per_scene_max %.1f ms\n", prefix, quantile(s.time_ms, 1.0));
	printf("bench: %s.ms_8parts %.1f ms\n", prefix, quantile(s.time8_ms, 0.5));
	printf("bench: %s.cpu_ms_per_scene %.1f ms\n", prefix, quantile(s.cpu_ms, 0.5));
	printf("bench: %s.trans_err_median %.4f mm\n", prefix, quantile(s.terr, 0.5));
	printf("bench: %s.trans_err_p95 %.4f mm\n", prefix, quantile(s.terr, 0.95));
	printf("bench: %s.trans_err_max %.4f mm\n", prefix, quantile(s.terr, 1.0));
	printf("bench: %s.rot_err_median %.4f deg\n", prefix, quantile(s.rerr, 0.5));
	printf("bench: %s.rot_err_p95 %.4f deg\n", prefix, quantile(s.rerr, 0.95));
	printf("bench: %s.rot_err_max %.4f deg\n", prefix, quantile(s.rerr, 1.0));
	printf("bench: %s.rms_median %.4f mm\n", prefix, quantile(s.rms, 0.5));
	printf("bench: %s.pickable_detections %zu count\n", prefix, s.terr_pick.size());
	printf("bench: %s.pickable_trans_err_median %.4f mm\n", prefix, quantile(s.terr_pick, 0.5));
	printf("bench: %s.pickable_trans_err_p95 %.4f mm\n", prefix, quantile(s.terr_pick, 0.95));
	printf("bench: %s.pickable_rot_err_median %.4f deg\n", prefix, quantile(s.rerr_pick, 0.5));
	printf("bench: %s.pickable_rot_err_p95 %.4f deg\n", prefix, quantile(s.rerr_pick, 0.95));
	/* what no fit can beat: how far the data let the truth turn (a pin on its end: degrees) */
	printf("bench: %s.yaw_slack_at_truth_median %.2f deg\n", prefix, quantile(s.slack_truth, 0.5));
	printf("bench: %s.yaw_slack_at_truth_p95 %.2f deg\n", prefix, quantile(s.slack_truth, 0.95));
	printf("bench: %s.recall %.1f %%\n", prefix, s.truth ? 100.0 * s.tp / s.truth : 0.0);
	printf("bench: %s.recall_half_visible %.1f %%\n", prefix, s.half ? 100.0 * s.half_tp / s.half : 0.0);
	printf("bench: %s.false_positives %d count\n", prefix, s.fp);
	printf("bench: %s.ambiguous %d count\n", prefix, s.ambiguous);
	printf("bench: %s.unknown_clusters %d count\n", prefix, s.unknown);
}

struct SweepRow {
	const char *who;
	double voxel;
	int hyp, icp;
	double time_ms, rms, terr, rerr, recall;
	int fp;
};

/* The Fig. 6 plot: RMS residual (left) and translation error (right) against time, log-log, one colour a voxel
 * size, circles ours, squares PCL. */
void plot_fig6(const std::vector<SweepRow> &rows, const std::string &path)
{
	const int W = 1200, H = 520, ml = 80, mr = 20, mt = 40, mb = 60, pw = (W - 3 * ml / 2 - mr) / 2;
	cv::Mat img(H, W, CV_8UC3, cv::Scalar(255, 255, 255));
	double t0 = 1, t1 = 1e5;
	auto color = [](double v) {
		return v < 1.5 ? cv::Scalar(200, 80, 0) : v < 3 ? cv::Scalar(0, 150, 0) : cv::Scalar(0, 0, 220);
	};
	for (int panel = 0; panel < 2; panel++) {
		int x0 = ml + panel * (pw + ml / 2), y0 = mt, ph = H - mt - mb;
		double e0 = 1e-3, e1 = 10;
		cv::rectangle(img, cv::Point(x0, y0), cv::Point(x0 + pw, y0 + ph), cv::Scalar(0, 0, 0), 1);
		auto X = [&](double t) { return x0 + (int)(pw * (std::log10(t) - std::log10(t0)) / (std::log10(t1) - std::log10(t0))); };
		auto Y = [&](double e) {
			e = std::max(e0, std::min(e1, e));
			return y0 + ph - (int)(ph * (std::log10(e) - std::log10(e0)) / (std::log10(e1) - std::log10(e0)));
		};
		for (double t = t0; t <= t1; t *= 10) {
			cv::line(img, cv::Point(X(t), y0 + ph), cv::Point(X(t), y0 + ph + 5), cv::Scalar(0, 0, 0));
			cv::putText(img, cv::format("%g", t), cv::Point(X(t) - 12, y0 + ph + 20), cv::FONT_HERSHEY_SIMPLEX, 0.4,
				    cv::Scalar(0, 0, 0));
		}
		for (double e = e0; e <= e1 * 1.001; e *= 10) {
			cv::line(img, cv::Point(x0 - 5, Y(e)), cv::Point(x0, Y(e)), cv::Scalar(0, 0, 0));
			cv::line(img, cv::Point(x0, Y(e)), cv::Point(x0 + pw, Y(e)), cv::Scalar(230, 230, 230));
			cv::putText(img, cv::format("%g", e), cv::Point(x0 - 50, Y(e) + 4), cv::FONT_HERSHEY_SIMPLEX, 0.4,
				    cv::Scalar(0, 0, 0));
		}
		cv::putText(img, "time per scene, ms (log)", cv::Point(x0 + pw / 2 - 90, H - 15), cv::FONT_HERSHEY_SIMPLEX, 0.5,
			    cv::Scalar(0, 0, 0));
		cv::putText(img, panel == 0 ? "RMS residual of the fits, mm (log)" : "median translation error, mm (log)",
			    cv::Point(x0, y0 - 12), cv::FONT_HERSHEY_SIMPLEX, 0.55, cv::Scalar(0, 0, 0));
		for (const SweepRow &r : rows) {
			double e = panel == 0 ? r.rms : r.terr;
			if (!std::isfinite(e) || !std::isfinite(r.time_ms))
				continue;
			cv::Point c(X(std::max(t0, r.time_ms)), Y(e));
			if (!strcmp(r.who, "ours"))
				cv::circle(img, c, 5, color(r.voxel), cv::FILLED);
			else
				cv::rectangle(img, c - cv::Point(5, 5), c + cv::Point(5, 5), color(r.voxel), 2);
		}
	}
	int lx = W - 300, ly = mt + 20;
	const char *lab[3] = { "voxel 1 mm", "voxel 2 mm", "voxel 4 mm" };
	const double vv[3] = { 1, 2, 4 };
	for (int i = 0; i < 3; i++) {
		cv::circle(img, cv::Point(lx, ly + 18 * i), 5, color(vv[i]), cv::FILLED);
		cv::putText(img, lab[i], cv::Point(lx + 12, ly + 18 * i + 5), cv::FONT_HERSHEY_SIMPLEX, 0.45, cv::Scalar(0, 0, 0));
	}
	cv::putText(img, "filled: clampless   open squares: PCL pipeline", cv::Point(lx - 120, ly + 60),
		    cv::FONT_HERSHEY_SIMPLEX, 0.45, cv::Scalar(0, 0, 0));
	cv::imwrite(path, img);
}

/* PCL rows for the plot: pcl_sweep.txt (bench_match_pcl --sweep output) when present, else the default row. */
void pcl_rows(const std::string &dir, std::vector<SweepRow> &rows)
{
	FILE *f = fopen((dir + "/pcl_sweep.txt").c_str(), "r");
	if (f) {
		char line[512];
		while (fgets(line, sizeof line, f)) {
			SweepRow r{};
			r.who = "pcl";
			if (sscanf(line, "pcl %lf %d %d %lf %lf %lf %lf %lf %d", &r.voxel, &r.hyp, &r.icp, &r.time_ms, &r.terr,
				   &r.rerr, &r.rms, &r.recall, &r.fp) == 9)
				rows.push_back(r);
		}
		fclose(f);
		return;
	}
	json_error_t e;
	json_t *root = json_load_file((dir + "/pcl_result.json").c_str(), 0, &e);
	if (!root)
		return;
	SweepRow r{};
	r.who = "pcl";
	json_t *p = json_object_get(root, "params");
	r.voxel = json_number_value(json_object_get(p, "voxel_mm"));
	r.hyp = (int)json_integer_value(json_object_get(p, "ransac_iterations"));
	r.icp = (int)json_integer_value(json_object_get(p, "icp_iterations"));
	r.time_ms = json_number_value(json_object_get(root, "time_per_scene_median_ms"));
	r.terr = json_number_value(json_object_get(root, "trans_err_median_mm"));
	r.rerr = json_number_value(json_object_get(root, "rot_err_median_deg"));
	r.recall = 100 * json_number_value(json_object_get(root, "recall"));
	r.fp = (int)json_integer_value(json_object_get(root, "false_positives"));
	std::vector<double> rms;
	json_t *sc = json_object_get(root, "scenes");
	for (size_t i = 0; i < json_array_size(sc); i++) {
		json_t *d = json_object_get(json_array_get(sc, i), "detections");
		for (size_t j = 0; j < json_array_size(d); j++)
			if (json_is_true(json_object_get(json_array_get(d, j), "correct")))
				rms.push_back(json_number_value(json_object_get(json_array_get(d, j), "rms_mm")));
	}
	r.rms = quantile(rms, 0.5);
	rows.push_back(r);
	json_decref(root);
}

} // namespace

int main(int argc, char **argv)
{
	const char *build = getenv("CL_BUILD") ? getenv("CL_BUILD") : "build-bench";
	std::string dir = std::string(build) + "/scenes", models_dir = "config/models";
	int max_scenes = 100;
	bool sweep = true, verbose = getenv("BENCH_VERBOSE") != nullptr;
	for (int i = 1; i < argc; i++) {
		std::string a = argv[i];
		if (a == "--models" && i + 1 < argc)
			models_dir = argv[++i];
		else if (a == "--max-scenes" && i + 1 < argc)
			max_scenes = atoi(argv[++i]);
		else if (a == "--no-sweep")
			sweep = false;
		else if (a == "-v")
			verbose = true;
		else if (a[0] != '-')
			dir = a;
		else {
			fprintf(stderr, "usage: bench_match [SCENES_DIR] [--models DIR] [--max-scenes N] [--no-sweep] [-v]\n");
			return 2;
		}
	}
	std::vector<Scene> scenes;
	if (!load_scenes(dir, max_scenes, scenes))
		return 1;
	if (scenes.empty()) {
		fprintf(stderr, "bench_match: no scenes in %s (make bench-scenes writes them)\n", dir.c_str());
		return 1;
	}
	cl_match_params p;
	cl_match_params_default(&p);
	cl_match *m = make_matcher(models_dir, p);
	if (!m)
		return 1;
	Summary s;
	if (!run_all(m, scenes, s, verbose))
		return 1;
	print_summary("match", s);
	cl_match_destroy(m);

	/* the PCL baseline's row, measured earlier in this `make bench` run on the same scenes */
	json_error_t e;
	json_t *pcl = json_load_file((dir + "/pcl_result.json").c_str(), 0, &e);
	char pcl_row[200] = "";
	if (pcl) {
		auto num = [&](const char *k) { return json_number_value(json_object_get(pcl, k)); };
		snprintf(pcl_row, sizeof pcl_row, "# PCL pipeline %9.1f  %7.4f / %7.4f  %7.4f / %7.4f  %5.1f %%  %lld\n",
			 num("time_per_scene_median_ms"), num("trans_err_median_mm"), num("trans_err_p95_mm"),
			 num("rot_err_median_deg"), num("rot_err_p95_deg"), 100 * num("recall"),
			 (long long)json_integer_value(json_object_get(pcl, "false_positives")));
		double pt = json_number_value(json_object_get(pcl, "time_per_scene_median_ms"));
		printf("bench: match.pcl_ms_per_scene %.1f ms\n", pt);
		printf("bench: match.pcl_trans_err_median %.4f mm\n",
		       json_number_value(json_object_get(pcl, "trans_err_median_mm")));
		printf("bench: match.pcl_rot_err_median %.4f deg\n", json_number_value(json_object_get(pcl, "rot_err_median_deg")));
		printf("bench: match.pcl_recall %.1f %%\n", 100 * json_number_value(json_object_get(pcl, "recall")));
		printf("bench: match.pcl_false_positives %lld count\n",
		       (long long)json_integer_value(json_object_get(pcl, "false_positives")));
		printf("bench: match.speedup_vs_pcl %.1f x\n", pt / quantile(s.time_ms, 0.5));
		json_decref(pcl);
	} else {
		printf("# no %s/pcl_result.json: run bench_match_pcl first for the comparison row\n", dir.c_str());
	}
	printf("# row            ms/scene  trans med/p95 mm   rot med/p95 deg   recall  FP\n");
	printf("# clampless    %9.1f  %7.4f / %7.4f  %7.4f / %7.4f  %5.1f %%  %d\n", quantile(s.time_ms, 0.5),
	       quantile(s.terr, 0.5), quantile(s.terr, 0.95), quantile(s.rerr, 0.5), quantile(s.rerr, 0.95),
	       s.truth ? 100.0 * s.tp / s.truth : 0.0, s.fp);
	fputs(pcl_row, stdout);

	if (!sweep)
		return 0;
	/* Fig. 6: voxel x (yaw hypotheses, ICP iterations), on the first 8 scenes (1 to 8 parts) */
	std::vector<Scene> sub(scenes.begin(), scenes.begin() + std::min<size_t>(8, scenes.size()));
	std::vector<SweepRow> rows;
	printf("# Fig. 6 sweep (first %zu scenes): who voxel_mm yaw_hyp icp_iter time_median_ms rms_median_mm "
	       "trans_med_mm rot_med_deg recall_pct fp\n",
	       sub.size());
	const int hyps[3] = { 4, 12, 24 }, icps[3] = { 3, 10, 30 };
	for (double v : { 1.0, 2.0, 4.0 })
		for (int k = 0; k < 3; k++) {
			cl_match_params q = p;
			q.voxel_mm = v;
			q.yaw_steps = hyps[k];
			q.icp_iterations = icps[k];
			cl_match *mq = make_matcher(models_dir, q);
			if (!mq)
				return 1;
			Summary ss;
			if (!run_all(mq, sub, ss, false))
				return 1;
			SweepRow r = { "ours", v, hyps[k], icps[k], quantile(ss.time_ms, 0.5), quantile(ss.rms, 0.5),
				       quantile(ss.terr, 0.5), quantile(ss.rerr, 0.5), ss.truth ? 100.0 * ss.tp / ss.truth : 0.0, ss.fp };
			rows.push_back(r);
			printf("fig6 ours %.0f %d %d %.1f %.4f %.4f %.4f %.1f %d\n", v, r.hyp, r.icp, r.time_ms, r.rms, r.terr, r.rerr,
			       r.recall, r.fp);
			fflush(stdout);
			cl_match_destroy(mq);
		}
	size_t n_ours = rows.size();
	pcl_rows(dir, rows);
	for (size_t i = n_ours; i < rows.size(); i++)
		printf("fig6 pcl %.0f %d %d %.1f %.4f %.4f %.4f %.1f %d\n", rows[i].voxel, rows[i].hyp, rows[i].icp,
		       rows[i].time_ms, rows[i].rms, rows[i].terr, rows[i].rerr, rows[i].recall, rows[i].fp);
	std::string png = std::string(build) + "/fig6.png";
	plot_fig6(rows, png);
	printf("# wrote %s\n", png.c_str());
	for (Scene &sc : scenes)
		cl_cloud_finish(&sc.cloud);
	return 0;
}
