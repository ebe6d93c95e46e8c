/* Sub-pixel laser-line extraction: the rules are stated in clampless/laserline.h, the evidence in
 * docs/laserline.md. Nothing here allocates; the per-column state lives on the stack, in strips. */
#include "clampless/laserline.h"

#include "clampless/config.h"
#include "clampless/error.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#if defined(__SSE2__) || defined(__AVX2__)
#include <immintrin.h>
#endif

/* Columns handled per pass-1 strip at most (4 bytes of state each on the stack), and the stack bytes for the
 * strip's block maxima: a 1600x1200 frame (75 blocks of 16 rows) goes in two strips. */
#define STRIP 2048
#define BM_BYTES 65536
/* Candidate peaks kept when a column is scanned for all of them. */
#define MAX_CANDS 8

static const char *const estimator_names[] = { "cog", "gauss3", "parabola3", "gaussfit", "blais_rioux", "dog",
					       NULL };

const char *cl_laserline_estimator_name(int estimator)
{
	if (estimator < 0 || estimator >= CL_LASERLINE_N_ESTIMATORS)
		return "?";
	return estimator_names[estimator];
}

int cl_profile_init(cl_profile *p, uint32_t capacity)
{
	if (!p)
		return cl_errorf(-CL_EINVAL, "cl_profile_init: NULL profile");
	memset(p, 0, sizeof *p);
	if (capacity == 0)
		return cl_errorf(-CL_EINVAL, "cl_profile_init: capacity 0");
	p->pts = calloc(capacity, sizeof *p->pts);
	if (!p->pts)
		return cl_errorf(-ENOMEM, "cl_profile_init: %u entries: out of memory", capacity);
	p->capacity = capacity;
	return 0;
}

void cl_profile_finish(cl_profile *p)
{
	if (!p)
		return;
	free(p->pts);
	memset(p, 0, sizeof *p);
}

uint32_t cl_profile_count(const cl_profile *p)
{
	uint32_t c = 0;
	if (!p || !p->pts)
		return 0;
	for (uint32_t i = 0; i < p->n; i++)
		c += (p->pts[i].flags & CL_LINE_FOUND) != 0;
	return c;
}

cl_laserline_params cl_laserline_params_default(void)
{
	cl_laserline_params p = {
		.along_rows = 0,
		.estimator = CL_LASERLINE_GAUSSFIT,
		.min_contrast = 25.0,
		.threshold_frac = 0.2,
		.max_half_width = 16,
		.min_width = 1.2,
		.max_width = 16.0,
		.multi_ratio = 0.25,
		.saturation = 255,
	};
	return p;
}

int cl_laserline_params_check(const cl_laserline_params *p)
{
	if (!p)
		return cl_errorf(-CL_EINVAL, "laserline: NULL params");
	if (p->estimator < 0 || p->estimator >= CL_LASERLINE_N_ESTIMATORS)
		return cl_errorf(-CL_EINVAL, "laserline: estimator %d is not one of 0..%d", p->estimator,
				 CL_LASERLINE_N_ESTIMATORS - 1);
	if (!(p->min_contrast >= 1.0 && p->min_contrast <= 255.0))
		return cl_errorf(-CL_EINVAL, "laserline: min_contrast %g not in [1, 255]", p->min_contrast);
	if (!(p->threshold_frac >= 0.0 && p->threshold_frac <= 0.9))
		return cl_errorf(-CL_EINVAL, "laserline: threshold_frac %g not in [0, 0.9]", p->threshold_frac);
	if (p->max_half_width < 4 || p->max_half_width > 128)
		return cl_errorf(-CL_EINVAL, "laserline: max_half_width %u not in [4, 128]", p->max_half_width);
	if (!(p->min_width >= 0.0 && p->max_width > p->min_width && p->max_width <= 2.0 * p->max_half_width))
		return cl_errorf(-CL_EINVAL,
				 "laserline: min_width %g / max_width %g: need 0 <= min < max <= 2 * max_half_width",
				 p->min_width, p->max_width);
	if (!(p->multi_ratio > 0.0 && p->multi_ratio <= 1.0))
		return cl_errorf(-CL_EINVAL, "laserline: multi_ratio %g not in (0, 1]", p->multi_ratio);
	if (p->saturation < 1 || p->saturation > 255)
		return cl_errorf(-CL_EINVAL, "laserline: saturation %u not in [1, 255]", p->saturation);
	return 0;
}

int cl_laserline_params_from_config(const struct cl_config *cfg, const char *section, cl_laserline_params *out)
{
	static const char *const known[] = { "along_rows",  "estimator",  "min_contrast", "threshold_frac",
					     "max_half_width", "min_width", "max_width",  "multi_ratio",
					     "saturation",  NULL };
	if (!cfg || !section || !out)
		return cl_errorf(-CL_EINVAL, "laserline: NULL argument");
	cl_laserline_params p = cl_laserline_params_default();
	char key[128];
	int rc;
	bool b;
	long long i;
#define KEY(name) (snprintf(key, sizeof key, "%s%s" name, section, *section ? "." : ""), key)
	if ((rc = cl_config_check_keys(cfg, section, known)) < 0)
		return rc;
	if ((rc = cl_config_bool(cfg, KEY("along_rows"), false, &b)) < 0)
		return rc;
	p.along_rows = b;
	if ((rc = cl_config_enum(cfg, KEY("estimator"), estimator_names, p.estimator, &p.estimator)) < 0)
		return rc;
	if ((rc = cl_config_double(cfg, KEY("min_contrast"), p.min_contrast, 1, 255, &p.min_contrast)) < 0 ||
	    (rc = cl_config_double(cfg, KEY("threshold_frac"), p.threshold_frac, 0, 0.9, &p.threshold_frac)) < 0)
		return rc;
	if ((rc = cl_config_int(cfg, KEY("max_half_width"), p.max_half_width, 4, 128, &i)) < 0)
		return rc;
	p.max_half_width = (uint32_t)i;
	if ((rc = cl_config_double(cfg, KEY("min_width"), p.min_width, 0, 256, &p.min_width)) < 0 ||
	    (rc = cl_config_double(cfg, KEY("max_width"), p.max_width, 0.5, 256, &p.max_width)) < 0 ||
	    (rc = cl_config_double(cfg, KEY("multi_ratio"), p.multi_ratio, 0.01, 1, &p.multi_ratio)) < 0)
		return rc;
	if ((rc = cl_config_int(cfg, KEY("saturation"), p.saturation, 1, 255, &i)) < 0)
		return rc;
	p.saturation = (uint32_t)i;
#undef KEY
	if ((rc = cl_laserline_params_check(&p)) < 0)
		return cl_errorf(rc, "%s: %s: %s", cl_config_name(cfg), section, cl_err_msg());
	*out = p;
	return 0;
}

/* One line of pixels across the stripe: a column (step = stride) or a row (step = 1). */
typedef struct line1d {
	const uint8_t *p;
	ptrdiff_t step;
	int n;
} line1d;

static inline int px(const line1d *L, int i)
{
	return L->p[(ptrdiff_t)i * L->step];
}

/* A measured peak. */
typedef struct cand {
	float pos, peak, width;
	float bg;     /* background at the peak */
	int r;        /* brightest pixel */
	int lo, hi;   /* the run above threshold */
	uint8_t quality, flags;
} cand;

/* Centre of gravity of (y - t) over the run. */
static double est_cog(const double *y, int lo, int hi, double t, int base)
{
	double sw = 0, swi = 0;
	for (int i = lo; i <= hi; i++) {
		double w = y[i - base] - t;
		if (w > 0) {
			sw += w;
			swi += w * i;
		}
	}
	return sw > 0 ? swi / sw : NAN;
}

/* ln y for the fit, from a table at 1/8 count: the rounding (1/16 count at most) is far below a sensor's
 * noise, and a table lookup is what makes the fit affordable on every column. Filled before main(). */
#define LN_STEPS 8
static float ln_table[256 * LN_STEPS + 1];

/* 1 / (2 W - 2), the distance between the background's two ends, for every window half size W */
static double inv_span[129];

__attribute__((constructor)) static void fill_ln_table(void)
{
	for (int w = 2; w <= 128; w++)
		inv_span[w] = 1.0 / (2 * w - 2);
	ln_table[0] = logf(0.5f / LN_STEPS);
	for (int i = 1; i <= 256 * LN_STEPS; i++)
		ln_table[i] = logf((float)i / LN_STEPS);
}

static inline float table_ln(double y)
{
	int i = (int)(y * LN_STEPS + 0.5);
	return ln_table[i > 256 * LN_STEPS ? 256 * LN_STEPS : i];
}

/* Weighted least squares of ln y = a + b x + c x^2 over the run, weights y^2 (var ln y ~ noise^2 / y^2). */
static double est_gaussfit(const double *y, int lo, int hi, int r, int base)
{
	double s0 = 0, s1 = 0, s2 = 0, s3 = 0, s4 = 0, t0 = 0, t1 = 0, t2 = 0;
	int m = 0;
	for (int i = lo; i <= hi; i++) {
		double v = y[i - base];
		if (v <= 0.5)
			continue;
		double x = i - r, x2 = x * x, w = v * v, wl = w * table_ln(v), wx = w * x, wx2 = w * x2;
		s0 += w;
		s1 += wx;
		s2 += wx2;
		s3 += wx2 * x;
		s4 += wx2 * x2;
		t0 += wl;
		t1 += wl * x;
		t2 += wl * x2;
		m++;
	}
	double s[5] = { s0, s1, s2, s3, s4 }, t[3] = { t0, t1, t2 };
	if (m < 3)
		return NAN;
	/* normal equations [s0 s1 s2; s1 s2 s3; s2 s3 s4] (a b c) = t, by Cramer's rule */
	double A[3][3] = { { s[0], s[1], s[2] }, { s[1], s[2], s[3] }, { s[2], s[3], s[4] } };
	double det = A[0][0] * (A[1][1] * A[2][2] - A[1][2] * A[2][1]) -
		     A[0][1] * (A[1][0] * A[2][2] - A[1][2] * A[2][0]) +
		     A[0][2] * (A[1][0] * A[2][1] - A[1][1] * A[2][0]);
	if (fabs(det) < 1e-12)
		return NAN;
	double db = A[0][0] * (t[1] * A[2][2] - A[1][2] * t[2]) - t[0] * (A[1][0] * A[2][2] - A[1][2] * A[2][0]) +
		    A[0][2] * (A[1][0] * t[2] - t[1] * A[2][0]);
	double dc = A[0][0] * (A[1][1] * t[2] - t[1] * A[2][1]) - A[0][1] * (A[1][0] * t[2] - t[1] * A[2][0]) +
		    t[0] * (A[1][0] * A[2][1] - A[1][1] * A[2][0]);
	/* centre -b / 2c = -db / 2dc; the parabola must open downwards: c = dc / det < 0 */
	if (!(dc * det < 0))
		return NAN;
	return r - db / (2 * dc);
}

/* Measure the peak whose brightest pixel lies in rows [seed_lo, seed_hi] (clipped to the line). Returns 1 and
 * fills *c when it is a line by the rules of laserline.h, else 0 (c->bg still set). */
static int analyse(const cl_laserline_params *P, const line1d *L, int seed_lo, int seed_hi, cand *c)
{
	const int n = L->n, W = (int)P->max_half_width;
	if (seed_lo < 0)
		seed_lo = 0;
	if (seed_hi > n - 1)
		seed_hi = n - 1;
	int r = seed_lo, vmax = px(L, seed_lo);
	for (int i = seed_lo + 1; i <= seed_hi; i++) {
		int v = px(L, i), gt = v > vmax; /* written for cmov: the first maximum, no branch */
		r = gt ? i : r;
		vmax = gt ? v : vmax;
	}
	/* a seed on a flank climbs to the top */
	for (int k = 0; k < W; k++) {
		if (r + 1 < n && px(L, r + 1) > vmax)
			vmax = px(L, ++r);
		else if (r > 0 && px(L, r - 1) > vmax)
			vmax = px(L, --r);
		else
			break;
	}
	/* a flat top (saturation): take the middle of the plateau */
	int ps = r, pe = r;
	while (ps > 0 && r - ps < 2 * W && px(L, ps - 1) == vmax)
		ps--;
	while (pe + 1 < n && pe - r < 2 * W && px(L, pe + 1) == vmax)
		pe++;
	r = (ps + pe) / 2;
	c->r = r;
	c->bg = 0;
	if (vmax < P->min_contrast)
		return 0;

	/* background: straight line through the means of 3 pixels at each end of the window */
	int a0 = r - W, b0 = r + W - 2;
	int has_a = a0 >= 0, has_b = b0 + 2 <= n - 1;
	double ma = 0, mb = 0;
	if (has_a)
		ma = (px(L, a0) + px(L, a0 + 1) + px(L, a0 + 2)) * (1.0 / 3);
	if (has_b)
		mb = (px(L, b0) + px(L, b0 + 1) + px(L, b0 + 2)) * (1.0 / 3);
	if (!has_a && !has_b) {
		/* a line shorter than the window: its lowest pixel */
		int mn = 255;
		for (int i = 0; i < n; i++)
			if (px(L, i) < mn)
				mn = px(L, i);
		ma = mb = mn;
		has_a = has_b = 1;
		a0 = r - W;
		b0 = r + W - 2;
	} else if (!has_a) {
		ma = mb;
	} else if (!has_b) {
		mb = ma;
	}
	/* a difference beyond what ambient light does over a window (e.g. a reflection's flank at one end):
	 * trust the lower end alone */
	double lowv = ma < mb ? ma : mb;
	if (fabs(ma - mb) > 8.0 + 0.15 * (vmax - lowv))
		ma = mb = lowv;
	double xa = a0 + 1; /* where the lower end mean sits; the upper one is 2 W - 2 further */
	double slope = (mb - ma) * inv_span[W]; /* xb - xa = 2 W - 2 */
#define BG(i) (ma + slope * ((i) - xa))
	double bg = BG(r);
	c->bg = (float)bg;
	double ypk = vmax - bg;
	/* contrast on the [1 2 1]/4 smoothed peak: a single noisy pixel does not make a line */
	int vm = r > 0 ? px(L, r - 1) : vmax, vp = r + 1 < n ? px(L, r + 1) : vmax;
	double cs = (vm + 2.0 * vmax + vp) / 4.0 - bg;
	if (cs < P->min_contrast)
		return 0;

	/* the run above threshold, and the half-maximum crossings, walking out from the peak */
	const double t = P->threshold_frac * ypk, half = 0.5 * ypk, stop = t < half ? t : half;
	double y[2 * 128 + 3];
	const int base = r - W - 1;
	y[r - base] = ypk;
	int lo = r, hi = r, border = 0;
	double xl = NAN, xr = NAN;
	int i;
	for (i = r - 1; i >= r - W; i--) {
		if (i < 0) {
			border = 1;
			break;
		}
		double v = px(L, i) - BG(i);
		y[i - base] = v;
		if (v > t)
			lo = i;
		if (isnan(xl) && v <= half)
			xl = i + (half - v) / (y[i + 1 - base] - v);
		if (v <= stop)
			break;
	}
	if (i < r - W)
		return 0; /* still bright at the window's end: too wide for a laser */
	for (i = r + 1; i <= r + W; i++) {
		if (i >= n) {
			border = 1;
			break;
		}
		double v = px(L, i) - BG(i);
		y[i - base] = v;
		if (v > t)
			hi = i;
		if (isnan(xr) && v <= half)
			xr = i - (half - v) / (y[i - 1 - base] - v);
		if (v <= stop)
			break;
	}
	if (i > r + W)
		return 0;
#undef BG
	const int saturated = vmax >= (int)P->saturation;
	double pos = NAN;
	if (border || saturated || P->estimator == CL_LASERLINE_COG) {
		pos = (border && !saturated) ? est_gaussfit(y, lo, hi, r, base) : NAN;
		if (isnan(pos))
			pos = est_cog(y, lo, hi, t, base);
	} else if (P->estimator == CL_LASERLINE_GAUSSFIT) {
		pos = est_gaussfit(y, lo, hi, r, base);
	} else {
		/* the estimators that need r +- 3 inside the run's buffer */
		double g[7];
		int ok = r - 3 >= 0 && r + 3 < n;
		for (int k = -3; ok && k <= 3; k++)
			g[k + 3] = px(L, r + k) - (ma + slope * (r + k - xa));
		if (ok && P->estimator == CL_LASERLINE_GAUSS3 && g[2] > 0.5 && g[4] > 0.5) {
			double lm = log(g[2]), l0 = log(g[3]), lp = log(g[4]), den = lm - 2 * l0 + lp;
			if (den < 0)
				pos = r + 0.5 * (lm - lp) / den;
		} else if (ok && P->estimator == CL_LASERLINE_PARABOLA3) {
			double den = g[2] - 2 * g[3] + g[4];
			if (den < 0)
				pos = r + 0.5 * (g[2] - g[4]) / den;
		} else if (ok && P->estimator == CL_LASERLINE_BLAIS_RIOUX) {
			/* f(i) = y(i+1) + y(i+2) - y(i-1) - y(i-2), negated: rises through zero at the centre */
			double fm = g[0] + g[1] - g[3] - g[4], f0 = g[1] + g[2] - g[4] - g[5],
			       fp = g[2] + g[3] - g[5] - g[6];
			if (fm <= 0 && f0 > 0)
				pos = r - 1 + fm / (fm - f0);
			else if (f0 <= 0 && fp > 0)
				pos = r + f0 / (f0 - fp);
		} else if (P->estimator == CL_LASERLINE_DOG && !isnan(xl) && !isnan(xr)) {
			/* derivative of a Gaussian of the stripe's own sigma, at r-1, r, r+1; zero crossing */
			double s = (xr - xl) / 2.3548, d[3];
			int K = (int)ceil(3 * s);
			for (int k = 0; k < 3; k++) {
				int x = r - 1 + k;
				double acc = 0;
				for (int j = x - K; j <= x + K; j++) {
					int jj = j < 0 ? 0 : j >= n ? n - 1 : j;
					double tt = x - j;
					acc += (px(L, jj) - (ma + slope * (jj - xa))) * (-tt) * exp(-tt * tt / (2 * s * s));
				}
				d[k] = acc; /* proportional to the smoothed signal's derivative at x */
			}
			if (d[0] > 0 && d[1] <= 0)
				pos = r - 1 + d[0] / (d[0] - d[1]);
			else if (d[1] > 0 && d[2] <= 0)
				pos = r + d[1] / (d[1] - d[2]);
		}
		if (isnan(pos))
			pos = est_cog(y, lo, hi, t, base);
	}
	if (isnan(pos) || pos < -0.5 || pos > n - 0.5)
		return 0;

	/* width: half-maximum crossings; a cut stripe mirrors its visible flank */
	double width;
	if (!isnan(xl) && !isnan(xr))
		width = xr - xl;
	else if (!isnan(xl))
		width = 2 * (pos - xl);
	else if (!isnan(xr))
		width = 2 * (xr - pos);
	else
		return 0;
	if (width < P->min_width || width > P->max_width)
		return 0;

	/* quality: contrast (full at 4x min_contrast) times symmetry, less for saturation and borders */
	double qc = cs / (4.0 * P->min_contrast);
	if (qc > 1)
		qc = 1;
	double qs = 1.0;
	if (!isnan(xl) && !isnan(xr)) {
		qs = 1.0 - fabs((pos - xl) - (xr - pos)) / width;
		if (qs < 0)
			qs = 0;
	}
	double q = 255.0 * qc * qs;
	if (saturated)
		q *= 0.75;
	if (border)
		q *= 0.5;
	c->pos = (float)pos;
	c->peak = (float)ypk;
	c->width = (float)width;
	c->lo = lo;
	c->hi = hi;
	c->flags = (uint8_t)(CL_LINE_FOUND | (saturated ? CL_LINE_SATURATED : 0) | (border ? CL_LINE_BORDER : 0));
	c->quality = (uint8_t)(q < 1 ? 1 : q);
	return 1;
}

/* The block maxima of one line: bm[k * step] is its brightest pixel in [k B, k B + B). */
typedef struct blocks {
	const uint8_t *bm;
	ptrdiff_t step;
	int nb, B;
} blocks;

static inline int bmax(const blocks *K, int k)
{
	return K->bm[(ptrdiff_t)k * K->step];
}

/* Every peak of a line, up to MAX_CANDS, in order; peaks closer than max_half_width count as one (the
 * brighter). Only blocks brighter than the blocks two away by min_contrast are looked at. */
static int scan_all(const cl_laserline_params *P, const line1d *L, const blocks *K, cand *cs)
{
	const int W = (int)P->max_half_width;
	int k = 0;
	for (int b = 0; b < K->nb && k < MAX_CANDS; b++) {
		int v = bmax(K, b);
		if (v < P->min_contrast)
			continue;
		int low = 256;
		if (b >= 2)
			low = bmax(K, b - 2);
		if (b + 2 < K->nb && bmax(K, b + 2) < low)
			low = bmax(K, b + 2);
		if (low < 256 && v - low < P->min_contrast)
			continue;
		cand c;
		if (!analyse(P, L, b * K->B, b * K->B + K->B - 1, &c))
			continue;
		if (k > 0 && abs(c.r - cs[k - 1].r) < W) {
			if (c.peak > cs[k - 1].peak)
				cs[k - 1] = c;
		} else {
			cs[k++] = c;
		}
	}
	return k;
}

static void store(cl_line_point *pt, const cand *c, int multi)
{
	pt->pos = c->pos;
	pt->peak = c->peak;
	pt->width = c->width;
	pt->flags = (uint8_t)(c->flags | (multi ? CL_LINE_MULTI : 0));
	pt->quality = multi ? (uint8_t)(c->quality / 2 ? c->quality / 2 : 1) : c->quality;
}

static void store_none(cl_line_point *pt)
{
	pt->pos = NAN;
	pt->peak = 0;
	pt->width = 0;
	pt->quality = 0;
	pt->flags = 0;
}

/* A line given its summary: brightest value m1 in block b1, the brightest in a block not next to it m2 in b2
 * (b2 < 0: none). Stores the brightest peak; MULTI when there are more (resolve() picks among them). */
static void measure(const cl_laserline_params *P, const line1d *L, const blocks *K, int m1, int b1, int m2,
		    int b2, cl_line_point *pt)
{
	cand c;
	if (m1 < P->min_contrast) {
		store_none(pt);
		return;
	}
	const int B = K->B;
	int ok = analyse(P, L, b1 * B, b1 * B + B - 1, &c);
	double need = c.bg + (ok && P->multi_ratio * c.peak > P->min_contrast ? P->multi_ratio * c.peak
									      : P->min_contrast);
	int scan = b2 >= 0 && m2 >= need;
	if (ok && !scan) {
		/* a peak in a block next to the brightest one escapes the block summary: look at the rows of
		 * such a block when it is bright enough to hold one, and only at max_half_width or more from
		 * the peak (closer peaks count as one with it) */
		const int W = (int)P->max_half_width;
		int a = b1 * B, b = b1 * B + B, mo = 0;
		if (b1 > 0 && bmax(K, b1 - 1) >= need)
			a -= B;
		if (b1 + 1 < K->nb && bmax(K, b1 + 1) >= need)
			b += B;
		if (b > L->n)
			b = L->n;
		for (int i = a; i <= c.r - W; i++)
			mo = px(L, i) > mo ? px(L, i) : mo;
		for (int i = c.r + W > a ? c.r + W : a; i < b; i++)
			mo = px(L, i) > mo ? px(L, i) : mo;
		scan = mo >= need;
	}
	if (scan) {
		cand cs[MAX_CANDS];
		int k = scan_all(P, L, K, cs), best = 0;
		for (int i = 1; i < k; i++)
			if (cs[i].peak > cs[best].peak)
				best = i;
		if (k > 0)
			store(pt, &cs[best], k > 1);
		else
			store_none(pt);
		return;
	}
	if (ok)
		store(pt, &c, 0);
	else
		store_none(pt);
}

/* The multi-peak rule for entry i: the peak nearest the line predicted from the nearest found entry on the
 * left (unambiguous, or already resolved) and the nearest unambiguous one on the right, before `limit`. */
static void resolve(const cl_laserline_params *P, cl_line_point *pts, int i, int limit, const line1d *L,
		    const blocks *K)
{
	int l = i - 1, r = i + 1;
	while (l >= 0 && !(pts[l].flags & CL_LINE_FOUND))
		l--;
	while (r < limit && (!(pts[r].flags & CL_LINE_FOUND) || (pts[r].flags & CL_LINE_MULTI)))
		r++;
	int has_l = l >= 0, has_r = r < limit;
	if (!has_l && !has_r)
		return; /* no guide: the brightest, already stored */
	double pred;
	if (has_l && has_r)
		pred = pts[l].pos + (pts[r].pos - pts[l].pos) * (double)(i - l) / (double)(r - l);
	else
		pred = has_l ? pts[l].pos : pts[r].pos;
	cand cs[MAX_CANDS];
	int k = scan_all(P, L, K, cs), best = -1;
	double bd = INFINITY;
	for (int j = 0; j < k; j++) {
		double d = fabs(cs[j].pos - pred);
		if (d < bd) {
			bd = d;
			best = j;
		}
	}
	if (best >= 0)
		store(&pts[i], &cs[best], k > 1);
}

/* Rows per block so that a line has at most 255 blocks. */
static int block_rows(uint32_t len)
{
	int B = 16;
	while ((len + (uint32_t)B - 1) / (uint32_t)B > 255)
		B *= 2;
	return B;
}

/* bm = max(bm, a, b), bytewise: the whole of pass 1's per-pixel work. Written with SSE2 / AVX2 so that it is
 * vector code at -O2 too (the compiler's own vectoriser only does it at -O3). */
static void max_rows(uint8_t *restrict bm, const uint8_t *a, const uint8_t *b, uint32_t w)
{
	uint32_t x = 0;
#if defined(__AVX2__)
	for (; x + 32 <= w; x += 32) {
		__m256i v = _mm256_max_epu8(_mm256_loadu_si256((const __m256i *)(a + x)),
					    _mm256_loadu_si256((const __m256i *)(b + x)));
		__m256i *d = (__m256i *)(bm + x);
		_mm256_storeu_si256(d, _mm256_max_epu8(_mm256_loadu_si256(d), v));
	}
#endif
#if defined(__SSE2__)
	for (; x + 16 <= w; x += 16) {
		__m128i v = _mm_max_epu8(_mm_loadu_si128((const __m128i *)(a + x)),
					 _mm_loadu_si128((const __m128i *)(b + x)));
		__m128i *d = (__m128i *)(bm + x);
		_mm_storeu_si128(d, _mm_max_epu8(_mm_loadu_si128(d), v));
	}
#endif
	for (; x < w; x++) {
		uint8_t v = a[x] > b[x] ? a[x] : b[x];
		bm[x] = v > bm[x] ? v : bm[x];
	}
}

#if defined(__SSE2__)
static inline __m128i blend16(__m128i mask, __m128i a, __m128i b)
{
	return _mm_or_si128(_mm_and_si128(mask, a), _mm_andnot_si128(mask, b));
}
#endif

/* Keep, per column, the brightest block (m1 in b1) and the brightest one not next to it (m2 in b2), given
 * block blk's maxima bm. */
static void top2(uint8_t *m1, uint8_t *b1, uint8_t *m2, uint8_t *b2, const uint8_t *bm, uint32_t w, uint32_t blk)
{
	const uint8_t bk = (uint8_t)blk, bprev = (uint8_t)(blk - 1);
	uint32_t x = 0;
#if defined(__SSE2__)
	const __m128i vbk = _mm_set1_epi8((char)bk), vprev = _mm_set1_epi8((char)bprev), ones = _mm_set1_epi8(-1);
	const __m128i notfirst = blk > 0 ? ones : _mm_setzero_si128();
	for (; x + 16 <= w; x += 16) {
		__m128i v = _mm_loadu_si128((const __m128i *)(bm + x)), M1 = _mm_loadu_si128((const __m128i *)(m1 + x)),
			B1 = _mm_loadu_si128((const __m128i *)(b1 + x)), M2 = _mm_loadu_si128((const __m128i *)(m2 + x)),
			B2 = _mm_loadu_si128((const __m128i *)(b2 + x));
		__m128i adj = _mm_and_si128(_mm_cmpeq_epi8(B1, vprev), notfirst);
		/* unsigned v > M: max(v, M) != M */
		__m128i gt1 = _mm_andnot_si128(_mm_cmpeq_epi8(_mm_max_epu8(v, M1), M1), ones);
		__m128i gt2 = _mm_andnot_si128(_mm_cmpeq_epi8(_mm_max_epu8(v, M2), M2), ones);
		__m128i c2 = _mm_andnot_si128(adj, gt2);
		_mm_storeu_si128((__m128i *)(m2 + x), blend16(gt1, blend16(adj, M2, M1), blend16(c2, v, M2)));
		_mm_storeu_si128((__m128i *)(b2 + x), blend16(gt1, blend16(adj, B2, B1), blend16(c2, vbk, B2)));
		_mm_storeu_si128((__m128i *)(m1 + x), blend16(gt1, v, M1));
		_mm_storeu_si128((__m128i *)(b1 + x), blend16(gt1, vbk, B1));
	}
#endif
	for (; x < w; x++) {
		uint8_t v = bm[x], M1 = m1[x], B1 = b1[x], M2 = m2[x], B2 = b2[x];
		int adj = blk > 0 && B1 == bprev;
		int gt1 = v > M1, gt2 = v > M2;
		m2[x] = gt1 ? (adj ? M2 : M1) : (gt2 && !adj ? v : M2);
		b2[x] = gt1 ? (adj ? B2 : B1) : (gt2 && !adj ? bk : B2);
		m1[x] = gt1 ? v : M1;
		b1[x] = gt1 ? bk : B1;
	}
}

/* Columns [u0, u0 + w) of the frame: pass 1 (row-major: per-block maxima, and the brightest two blocks of
 * every column), then every column's measurement, then the multi-peak rule. bmimg holds nb x w bytes. */
static void columns(const cl_laserline_params *P, const uint8_t *img, uint32_t height, size_t stride, uint32_t u0,
		    uint32_t w, uint8_t *bmimg, cl_line_point *pts)
{
	uint8_t m1[STRIP], b1[STRIP], m2[STRIP], b2[STRIP];
	const int B = block_rows(height);
	const int nb = (int)((height + (uint32_t)B - 1) / (uint32_t)B);
	memset(m1, 0, w);
	memset(m2, 0, w);
	memset(b1, 0, w);
	memset(b2, 255, w);
	for (uint32_t r0 = 0, blk = 0; r0 < height; r0 += (uint32_t)B, blk++) {
		uint32_t r1 = r0 + (uint32_t)B < height ? r0 + (uint32_t)B : height;
		uint8_t *bm = bmimg + blk * w;
		memcpy(bm, img + r0 * stride + u0, w);
		uint32_t r = r0 + 1;
		for (; r + 1 < r1; r += 2)
			max_rows(bm, img + r * stride + u0, img + (r + 1) * stride + u0, w);
		if (r < r1)
			max_rows(bm, img + r * stride + u0, img + r * stride + u0, w);
		top2(m1, b1, m2, b2, bm, w, blk);
	}
	for (uint32_t x = 0; x < w; x++) {
		line1d L = { img + u0 + x, (ptrdiff_t)stride, (int)height };
		blocks K = { bmimg + x, (ptrdiff_t)w, nb, B };
		/* b2 stays 255 (none) only while no second block was ever brighter than zero */
		int nb2 = b2[x] == 255 && m2[x] == 0 ? -1 : b2[x];
		measure(P, &L, &K, m1[x], b1[x], m2[x], nb2, &pts[u0 + x]);
	}
	for (uint32_t x = 0; x < w; x++) {
		if (!(pts[u0 + x].flags & CL_LINE_MULTI))
			continue;
		line1d L = { img + u0 + x, (ptrdiff_t)stride, (int)height };
		blocks K = { bmimg + x, (ptrdiff_t)w, nb, B };
		resolve(P, pts, (int)(u0 + x), (int)(u0 + w), &L, &K);
	}
}

/* Block maxima of a contiguous row; returns their number. */
static int row_blocks(const uint8_t *row, uint32_t width, int B, uint8_t *rb)
{
	int nb = 0;
	uint32_t i0 = 0;
#if defined(__SSE2__)
	/* 16 bytes at a time, a horizontal max in four shifts; B is a multiple of 16 */
	for (; i0 + (uint32_t)B <= width; i0 += (uint32_t)B, nb++) {
		__m128i v = _mm_loadu_si128((const __m128i *)(row + i0));
		for (int k = 16; k < B; k += 16)
			v = _mm_max_epu8(v, _mm_loadu_si128((const __m128i *)(row + i0 + k)));
		v = _mm_max_epu8(v, _mm_srli_si128(v, 8));
		v = _mm_max_epu8(v, _mm_srli_si128(v, 4));
		v = _mm_max_epu8(v, _mm_srli_si128(v, 2));
		v = _mm_max_epu8(v, _mm_srli_si128(v, 1));
		rb[nb] = (uint8_t)_mm_cvtsi128_si32(v);
	}
#endif
	for (; i0 < width; i0 += (uint32_t)B, nb++) {
		uint32_t end = i0 + (uint32_t)B < width ? i0 + (uint32_t)B : width;
		uint8_t v = 0;
		for (uint32_t i = i0; i < end; i++)
			v = row[i] > v ? row[i] : v;
		rb[nb] = v;
	}
	return nb;
}

/* One crossing per row: the same summary, computed row by row (rows are contiguous). */
static void rows(const cl_laserline_params *P, const uint8_t *img, uint32_t width, uint32_t height, size_t stride,
		 cl_line_point *pts)
{
	uint8_t rb[256];
	const int B = block_rows(width);
	for (uint32_t v = 0; v < height; v++) {
		const uint8_t *row = img + v * stride;
		int nb = row_blocks(row, width, B, rb);
		int m1 = 0, b1 = 0, m2 = 0, b2 = -1;
		for (int blk = 0; blk < nb; blk++) {
			int x = rb[blk], adj = blk > 0 && b1 == blk - 1;
			if (x > m1) {
				if (!adj) {
					m2 = m1;
					b2 = b1;
				}
				m1 = x;
				b1 = blk;
			} else if (x > m2 && !adj) {
				m2 = x;
				b2 = blk;
			}
		}
		line1d L = { row, 1, (int)width };
		blocks K = { rb, 1, nb, B };
		measure(P, &L, &K, m1, b1, m2, b2, &pts[v]);
	}
	for (uint32_t v = 0; v < height; v++) {
		if (!(pts[v].flags & CL_LINE_MULTI))
			continue;
		const uint8_t *row = img + v * stride;
		line1d L = { row, 1, (int)width };
		blocks K = { rb, 1, row_blocks(row, width, B, rb), B };
		resolve(P, pts, (int)v, (int)height, &L, &K);
	}
}

int cl_laserline_extract(const cl_laserline_params *p, const uint8_t *img, uint32_t width, uint32_t height,
			 size_t stride, cl_profile *out)
{
	int rc;
	if (!p || !img || !out)
		return cl_errorf(-CL_EINVAL, "laserline: NULL %s", !p ? "params" : !img ? "image" : "profile");
	if ((rc = cl_laserline_params_check(p)) < 0)
		return rc;
	if (width == 0 || height == 0)
		return cl_errorf(-CL_EINVAL, "laserline: empty image %ux%u", width, height);
	if (stride < width)
		return cl_errorf(-CL_EINVAL, "laserline: stride %zu < width %u", stride, width);
	uint32_t n = p->along_rows ? height : width;
	if (!out->pts || out->capacity < n)
		return cl_errorf(-CL_ERANGE, "laserline: profile holds %u entries, the image needs %u",
				 out->pts ? out->capacity : 0, n);
	out->n = n;
	out->along_rows = p->along_rows;
	if (p->along_rows) {
		rows(p, img, width, height, stride, out->pts);
	} else {
		/* the strip's block maxima live on the stack: as many columns as BM_BYTES holds */
		uint8_t bmimg[BM_BYTES];
		const uint32_t B = (uint32_t)block_rows(height), nb = (height + B - 1) / B;
		uint32_t sw = BM_BYTES / nb;
		sw = sw > STRIP ? STRIP : sw & ~63u;
		for (uint32_t u0 = 0; u0 < width; u0 += sw)
			columns(p, img, height, stride, u0, width - u0 < sw ? width - u0 : sw, bmimg, out->pts);
	}
	return (int)cl_profile_count(out);
}
