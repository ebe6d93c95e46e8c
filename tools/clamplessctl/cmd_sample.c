/* clamplessctl sample: sample a model mesh to a point cloud, at a pose, optionally as the camera would see it. */
#include "commands.h"

#include "clampless/error.h"
#include "clampless/mesh.h"
#include "clampless/pose.h"
#include "clampless/sample.h"

#include <errno.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int usage(FILE *f, int rc)
{
	fprintf(f,
		"usage: clamplessctl sample MODEL.stl|MODEL.ply --out CLOUD.ply [options]\n"
		"  --pose X,Y,Z,ROLL,PITCH,YAW   T_P_M from mm and degrees (R = Rz Ry Rx); default identity\n"
		"  --T 16 comma-separated numbers  T_P_M row-major instead\n"
		"  --n N             N points, area-weighted (default: 1 per mm^2 of surface)\n"
		"  --spacing MM      Poisson-disk-like, no two points closer than MM (instead of --n)\n"
		"  --visible         keep only what a camera sees (cl_scan_synth; --spacing is then the mean spacing,\n"
		"                    default 0.5), on an empty pallet that is not itself sampled\n"
		"  --camera X,Y,Z    viewpoint in P for --visible (default 175,130,1250)\n"
		"  --noise MM        Gaussian noise along the ray for --visible (default 0)\n"
		"  --seed N          (default 1)\n"
		"  --ascii           ASCII PLY (default binary little-endian)\n"
		"  --no-normals      write x y z only\n");
	return rc;
}

static int parse_list(const char *opt, const char *s, double *out, int n)
{
	const char *p = s;
	for (int i = 0; i < n; i++) {
		char *e;
		errno = 0;
		out[i] = strtod(p, &e);
		if (e == p || errno || !isfinite(out[i]) || (i + 1 < n ? *e != ',' : *e != 0)) {
			fprintf(stderr, "clamplessctl sample: %s: expected %d comma-separated numbers, got '%s'\n", opt, n, s);
			return -1;
		}
		p = e + 1;
	}
	return 0;
}

int cmd_sample(int argc, char **argv)
{
	const char *model = NULL, *out = NULL;
	double n_pts = 0, spacing = 0, noise = 0, seed = 1, cam[3] = { 175, 130, 1250 };
	bool visible = false, ascii = false, normals = true;
	cl_tf T = cl_tf_identity();
	for (int i = 1; i < argc; i++) {
		const char *a = argv[i];
		if (!strcmp(a, "-h") || !strcmp(a, "--help"))
			return usage(stdout, 0);
		if (!strcmp(a, "--visible")) {
			visible = true;
			continue;
		}
		if (!strcmp(a, "--ascii")) {
			ascii = true;
			continue;
		}
		if (!strcmp(a, "--no-normals")) {
			normals = false;
			continue;
		}
		if (a[0] != '-') {
			if (model)
				return usage(stderr, 2);
			model = a;
			continue;
		}
		if (i + 1 >= argc) {
			fprintf(stderr, "clamplessctl sample: %s needs a value\n", a);
			return usage(stderr, 2);
		}
		const char *v = argv[++i];
		double m[16];
		int bad = 0;
		if (!strcmp(a, "--out")) {
			out = v;
		} else if (!strcmp(a, "--pose")) {
			if (!(bad = parse_list(a, v, m, 6))) {
				double t[3] = { m[0], m[1], m[2] };
				T = cl_tf_from_rpy(m[3] * M_PI / 180, m[4] * M_PI / 180, m[5] * M_PI / 180, t);
			}
		} else if (!strcmp(a, "--T")) {
			if (!(bad = parse_list(a, v, m, 16)) && cl_tf_from_m16(m, "--T", &T) < 0) {
				fprintf(stderr, "clamplessctl sample: %s\n", cl_err_msg());
				bad = 1;
			}
		} else if (!strcmp(a, "--camera")) {
			bad = parse_list(a, v, cam, 3);
		} else if (!strcmp(a, "--n")) {
			bad = parse_list(a, v, &n_pts, 1) || !(n_pts >= 1 && n_pts <= 1e8);
		} else if (!strcmp(a, "--spacing")) {
			bad = parse_list(a, v, &spacing, 1) || !(spacing > 0.01);
		} else if (!strcmp(a, "--noise")) {
			bad = parse_list(a, v, &noise, 1) || !(noise >= 0);
		} else if (!strcmp(a, "--seed")) {
			bad = parse_list(a, v, &seed, 1) || !(seed >= 0);
		} else {
			fprintf(stderr, "clamplessctl sample: unknown option '%s'\n", a);
			return usage(stderr, 2);
		}
		if (bad) {
			fprintf(stderr, "clamplessctl sample: bad value for %s: '%s'\n", a, v);
			return usage(stderr, 2);
		}
	}
	if (!model || !out)
		return usage(stderr, 2);
	cl_mesh mesh;
	if (cl_mesh_read(model, &mesh) < 0) {
		fprintf(stderr, "clamplessctl sample: %s\n", cl_err_msg());
		return 1;
	}
	cl_cloud cloud = { 0 };
	int rc;
	if (visible) {
		cl_scan_params p;
		cl_scan_params_default(&p);
		memcpy(p.camera, cam, sizeof cam);
		p.pallet = false;
		p.noise_sigma_mm = noise;
		p.seed = (uint64_t)seed;
		if (spacing > 0)
			p.spacing_mm = spacing;
		cl_scan_part part = { &mesh, T };
		cl_scan s;
		rc = cl_scan_synth(&part, 1, &p, &s);
		if (rc == 0) {
			cloud = s.cloud; /* take the cloud over */
			memset(&s.cloud, 0, sizeof s.cloud);
			fprintf(stderr, "clamplessctl sample: %zu of %zu samples visible (%.1f %%)\n", s.n_visible[0],
				s.n_sampled[0], 100.0 * s.n_visible[0] / (s.n_sampled[0] ? s.n_sampled[0] : 1));
			cl_scan_finish(&s);
		}
	} else {
		if (spacing > 0)
			rc = cl_sample_mesh_spacing(&mesh, spacing, (uint64_t)seed, &cloud);
		else
			rc = cl_sample_mesh(&mesh, n_pts > 0 ? (size_t)n_pts : (size_t)ceil(cl_mesh_area(&mesh)), (uint64_t)seed,
					    &cloud, NULL);
		if (rc == 0)
			cl_cloud_transform(&cloud, &T);
	}
	cl_mesh_finish(&mesh);
	if (rc == 0) {
		float *nrm = cloud.normals;
		if (!normals)
			cloud.normals = NULL;
		rc = cl_cloud_write_ply(out, &cloud, ascii ? CL_PLY_ASCII : CL_PLY_BINARY_LE);
		cloud.normals = nrm;
	}
	if (rc < 0) {
		fprintf(stderr, "clamplessctl sample: %s\n", cl_err_msg());
		cl_cloud_finish(&cloud);
		return 1;
	}
	printf("%s: %zu points\n", out, cloud.n);
	cl_cloud_finish(&cloud);
	return 0;
}
