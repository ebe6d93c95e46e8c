#include "clampless/planner.h"

#include "clampless/error.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>

static const char *const move_names[CL_MOVE_COUNT] = { "approach", "pick", "lift", "place_above", "place", "retreat" };

const char *cl_plan_move_name(enum cl_plan_move m)
{
	return (unsigned)m < CL_MOVE_COUNT ? move_names[m] : "?";
}

int cl_planner_limits_from_config(const cl_config *cfg, const char *section, cl_planner_limits *out)
{
	static const char *const known[] = { "box_min", "box_max", "reach_min_mm", "reach_max_mm", "shoulder_z_mm",
					      "tilt_max_deg", NULL };
	const char *sec = section ? section : "planner";
	int rc = cl_config_check_keys(cfg, sec, known);
	if (rc < 0)
		return rc;
	/* Defaults: an IRB 140 class arm (810 mm reach, shoulder 352 mm above the base). */
	cl_planner_limits l = { .box_min = { -900, -900, -300 }, .box_max = { 900, 900, 900 }, .shoulder_z_mm = 352 };
	char key[128];
	double tilt_deg;
	snprintf(key, sizeof key, "%s.box_min", sec);
	if ((rc = cl_config_doubles(cfg, key, l.box_min, 3)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.box_max", sec);
	if ((rc = cl_config_doubles(cfg, key, l.box_max, 3)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.reach_min_mm", sec);
	if ((rc = cl_config_double(cfg, key, 150, 0, 5000, &l.reach_min_mm)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.reach_max_mm", sec);
	if ((rc = cl_config_double(cfg, key, 810, 1, 5000, &l.reach_max_mm)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.shoulder_z_mm", sec);
	if ((rc = cl_config_double(cfg, key, l.shoulder_z_mm, -2000, 2000, &l.shoulder_z_mm)) < 0)
		return rc;
	snprintf(key, sizeof key, "%s.tilt_max_deg", sec);
	if ((rc = cl_config_double(cfg, key, 30, 0, 90, &tilt_deg)) < 0)
		return rc;
	l.tilt_max_rad = tilt_deg * M_PI / 180;
	for (int i = 0; i < 3; i++)
		if (!(l.box_min[i] < l.box_max[i]))
			return cl_errorf(-CL_ERANGE, "%s: %s.box_min must be below box_max on every axis", cl_config_name(cfg), sec);
	if (!(l.reach_min_mm < l.reach_max_mm))
		return cl_errorf(-CL_ERANGE, "%s: %s.reach_min_mm must be below reach_max_mm", cl_config_name(cfg), sec);
	*out = l;
	return 0;
}

int cl_planner_check(const cl_planner_limits *lim, const cl_cell_geometry *cell, const cl_tf *T_W_T)
{
	if (!lim || !cell || !T_W_T)
		return cl_errorf(-CL_EINVAL, "planner: NULL argument");
	cl_tf T_W_G = cl_tf_mul(T_W_T, &cell->T_T_G);
	for (int i = 0; i < 3; i++) {
		double v = T_W_G.t[i];
		if (!isfinite(v) || v < lim->box_min[i] || v > lim->box_max[i])
			return cl_errorf(-CL_EREFUSED, "cup at (%.1f, %.1f, %.1f) mm is outside the workspace box on %c",
					 T_W_G.t[0], T_W_G.t[1], T_W_G.t[2], "xyz"[i]);
	}
	const double *f = T_W_T->t;
	double dz = f[2] - lim->shoulder_z_mm;
	double reach = sqrt(f[0] * f[0] + f[1] * f[1] + dz * dz);
	if (reach > lim->reach_max_mm || reach < lim->reach_min_mm)
		return cl_errorf(-CL_EREFUSED, "flange at (%.1f, %.1f, %.1f) mm is %.1f mm from the shoulder, outside [%.0f, %.0f]",
				 f[0], f[1], f[2], reach, lim->reach_min_mm, lim->reach_max_mm);
	/* The cup's axis is G's z column; straight down is -z of W. */
	double cz = -T_W_G.r[8];
	double tilt = acos(cz > 1 ? 1 : cz < -1 ? -1 : cz);
	if (tilt > lim->tilt_max_rad + 1e-9)
		return cl_errorf(-CL_EREFUSED, "cup tilted %.1f deg from vertical, limit %.1f deg", tilt * 180 / M_PI,
				 lim->tilt_max_rad * 180 / M_PI);
	return 0;
}

/* The cup pose shifted back along its own axis by d mm (above the grasp, for approach and retreat). */
static cl_tf back_off(const cl_tf *T_W_G, double d)
{
	double t[3] = { 0, 0, -d };
	cl_tf shift = cl_tf_from_quat((cl_quat){ 1, 0, 0, 0 }, t);
	return cl_tf_mul(T_W_G, &shift);
}

static double cross2(const double o[2], const double a[2], const double b[2])
{
	return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
}

static int cmp_xy(const void *pa, const void *pb)
{
	const double *a = pa, *b = pb;
	return a[0] < b[0] ? -1 : a[0] > b[0] ? 1 : a[1] < b[1] ? -1 : a[1] > b[1];
}

void cl_plan_part_set_footprint(cl_plan_part *part, const double lo[3], const double hi[3])
{
	double pts[8][2];
	part->top_z = -INFINITY;
	part->bbox_min[0] = part->bbox_min[1] = INFINITY;
	part->bbox_max[0] = part->bbox_max[1] = -INFINITY;
	for (int c = 0; c < 8; c++) {
		double m[3] = { c & 1 ? hi[0] : lo[0], c & 2 ? hi[1] : lo[1], c & 4 ? hi[2] : lo[2] }, q[3];
		cl_tf_apply(&part->T_P_M, m, q);
		part->top_z = fmax(part->top_z, q[2]);
		for (int k = 0; k < 2; k++) {
			pts[c][k] = q[k];
			part->bbox_min[k] = fmin(part->bbox_min[k], q[k]);
			part->bbox_max[k] = fmax(part->bbox_max[k], q[k]);
		}
	}
	/* Andrew's monotone chain: the convex hull of the eight projected corners */
	qsort(pts, 8, sizeof pts[0], cmp_xy);
	double h[16][2];
	int n = 0;
	for (int i = 0; i < 8; i++) {
		while (n >= 2 && cross2(h[n - 2], h[n - 1], pts[i]) <= 0)
			n--;
		h[n][0] = pts[i][0], h[n][1] = pts[i][1], n++;
	}
	for (int i = 6, lower = n + 1; i >= 0; i--) {
		while (n >= lower && cross2(h[n - 2], h[n - 1], pts[i]) <= 0)
			n--;
		h[n][0] = pts[i][0], h[n][1] = pts[i][1], n++;
	}
	n--; /* the last point repeats the first */
	part->n_footprint = n < 3 ? 0 : n > 8 ? 8 : n;
	for (int i = 0; i < part->n_footprint; i++)
		part->footprint[i][0] = h[i][0], part->footprint[i][1] = h[i][1];
}

/* A part's outline as a polygon: its hull, or its box. */
static int outline(const cl_plan_part *p, double out[8][2])
{
	if (p->n_footprint >= 3) {
		for (int i = 0; i < p->n_footprint; i++)
			out[i][0] = p->footprint[i][0], out[i][1] = p->footprint[i][1];
		return p->n_footprint;
	}
	double box[4][2] = { { p->bbox_min[0], p->bbox_min[1] }, { p->bbox_max[0], p->bbox_min[1] },
			     { p->bbox_max[0], p->bbox_max[1] }, { p->bbox_min[0], p->bbox_max[1] } };
	for (int i = 0; i < 4; i++)
		out[i][0] = box[i][0], out[i][1] = box[i][1];
	return 4;
}

/* Separating axis test of the two convex outlines: side by side parts, however rotated, do not overlap. */
static bool overlaps(const cl_plan_part *a, const cl_plan_part *b)
{
	double pa[8][2], pb[8][2];
	int na = outline(a, pa), nb = outline(b, pb);
	for (int pass = 0; pass < 2; pass++) {
		double(*p)[2] = pass ? pb : pa;
		int n = pass ? nb : na;
		for (int i = 0; i < n; i++) {
			const double *u = p[i], *v = p[(i + 1) % n];
			double ax = -(v[1] - u[1]), ay = v[0] - u[0];
			double amin = INFINITY, amax = -INFINITY, bmin = INFINITY, bmax = -INFINITY;
			for (int k = 0; k < na; k++) {
				double d = ax * pa[k][0] + ay * pa[k][1];
				amin = fmin(amin, d), amax = fmax(amax, d);
			}
			for (int k = 0; k < nb; k++) {
				double d = ax * pb[k][0] + ay * pb[k][1];
				bmin = fmin(bmin, d), bmax = fmax(bmax, d);
			}
			if (amax <= bmin || bmax <= amin)
				return false;
		}
	}
	return true;
}

static bool obstructed(const cl_plan_part *parts, int n, const uint8_t *taken, int i)
{
	for (int j = 0; j < n; j++)
		if (j != i && !(taken && taken[j]) && overlaps(&parts[i], &parts[j]) && parts[j].top_z > parts[i].top_z)
			return true;
	return false;
}

static int plan_with(const cl_planner_limits *lim, const cl_cell_geometry *cell, const cl_recipe_step *st,
		     const cl_plan_part *part, int g, cl_pick_plan *p)
{
	cl_tf inv_TG = cl_tf_inv(&cell->T_T_G);
	cl_tf T_W_M = cl_tf_mul(&cell->T_W_P, &part->T_P_M);
	cl_tf T_W_G = cl_tf_mul(&T_W_M, &st->grasps[g].T_M_G);
	cl_tf T_W_AM = cl_tf_mul(&cell->T_W_A, &st->T_A_M);
	cl_tf T_W_Gp = cl_tf_mul(&T_W_AM, &st->grasps[g].T_M_G);
	cl_tf cups[CL_MOVE_COUNT] = {
		back_off(&T_W_G, st->approach_mm), T_W_G, back_off(&T_W_G, st->approach_mm),
		back_off(&T_W_Gp, st->approach_mm), T_W_Gp, back_off(&T_W_Gp, st->retreat_mm),
	};
	for (int m = 0; m < CL_MOVE_COUNT; m++) {
		p->T_W_T[m] = cl_tf_mul(&cups[m], &inv_TG);
		int rc = cl_planner_check(lim, cell, &p->T_W_T[m]);
		if (rc < 0) {
			char why[400];
			snprintf(why, sizeof why, "%s", cl_err_msg());
			return cl_errorf(rc, "%s target refused: %s", move_names[m], why);
		}
	}
	p->T_W_G_pick = T_W_G;
	p->T_W_G_place = T_W_Gp;
	return 0;
}

int cl_planner_plan_step(const cl_planner_limits *lim, const cl_cell_geometry *cell, const cl_recipe *recipe,
			 int step, const cl_plan_part *parts, int n_parts, const uint8_t *taken, cl_pick_plan *out)
{
	if (!lim || !cell || !recipe || !out || (n_parts > 0 && !parts) || n_parts < 0)
		return cl_errorf(-CL_EINVAL, "planner: NULL argument");
	if (step < 0 || step >= recipe->n_steps)
		return cl_errorf(-CL_EINVAL, "planner: step %d is not in recipe %s", step, recipe->name);
	const cl_recipe_step *st = &recipe->steps[step];
	const char *model = recipe->models[st->model].name;
	/* candidates of this model, highest first (insertion sort: a pallet holds a handful of parts) */
	int order[256], n = 0, n_model = 0, n_ambiguous = 0, n_obstructed = 0;
	for (int i = 0; i < n_parts && n < 256; i++) {
		if (parts[i].model != st->model || (taken && taken[i]))
			continue;
		n_model++;
		if (parts[i].ambiguous) {
			n_ambiguous++;
			continue;
		}
		if (obstructed(parts, n_parts, taken, i)) {
			n_obstructed++;
			continue;
		}
		int k = n++;
		while (k > 0 && parts[order[k - 1]].top_z < parts[i].top_z) {
			order[k] = order[k - 1];
			k--;
		}
		order[k] = i;
	}
	if (n == 0) {
		if (n_model == 0)
			return cl_errorf(-CL_ENOTFOUND, "step %d: no %s found on the pallet", step, model);
		return cl_errorf(-CL_ENOTFOUND, "step %d: %d %s found, %d ambiguous, %d obstructed: none safe to pick", step,
				 n_model, model, n_ambiguous, n_obstructed);
	}
	char last[400] = "";
	for (int c = 0; c < n; c++)
		for (int g = 0; g < st->n_grasps; g++) {
			cl_pick_plan p = { .step = step, .part = order[c], .grasp = g };
			if (plan_with(lim, cell, st, &parts[order[c]], g, &p) == 0) {
				*out = p;
				return 0;
			}
			snprintf(last, sizeof last, "%s", cl_err_msg());
		}
	return cl_errorf(-CL_EREFUSED, "step %d: every %s candidate refused; last: %s", step, model, last);
}
