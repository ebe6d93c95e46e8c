/* Scene: mass properties, stable faces, random stable non-overlapping placement, scene JSON. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include "clampless/error.h"
#include "clampless/scene.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define assert_near(a, b, tol) assert_true(fabs((double)(a) - (double)(b)) <= (tol))

/* A hexahedron from 8 corners (bottom 0..3 CCW seen from above, top 4..7 above them), outward faces. */
static cl_mesh hexa(const double c[8][3])
{
	static const uint32_t f[12][3] = { { 0, 2, 1 }, { 0, 3, 2 }, { 4, 5, 6 }, { 4, 6, 7 }, { 0, 1, 5 }, { 0, 5, 4 },
					   { 1, 2, 6 }, { 1, 6, 5 }, { 2, 3, 7 }, { 2, 7, 6 }, { 3, 0, 4 }, { 3, 4, 7 } };
	cl_mesh m = { .n_vertices = 8, .n_triangles = 12 };
	m.vertices = malloc(sizeof(float) * 24);
	m.triangles = malloc(sizeof(uint32_t) * 36);
	for (int i = 0; i < 8; i++)
		for (int k = 0; k < 3; k++)
			m.vertices[3 * i + k] = (float)c[i][k];
	memcpy(m.triangles, f, sizeof f);
	return m;
}

static cl_mesh box(double x0, double y0, double z0, double x1, double y1, double z1)
{
	double c[8][3] = { { x0, y0, z0 }, { x1, y0, z0 }, { x1, y1, z0 }, { x0, y1, z0 },
			   { x0, y0, z1 }, { x1, y0, z1 }, { x1, y1, z1 }, { x0, y1, z1 } };
	return hexa(c);
}

static void mesh_free(cl_mesh *m)
{
	free(m->vertices);
	free(m->triangles);
}

static const double pallet[2] = { 350, 260 };

static void mass_properties_and_stable_faces(void **state)
{
	(void)state;
	cl_scene *s;
	assert_int_equal(cl_scene_create(pallet, &s), 0);
	cl_mesh b = box(-10, 0, 0, 90, 60, 10); /* 100 x 60 x 10, origin off-centre */
	int i = cl_scene_add_model(s, "slab", &b);
	assert_int_equal(i, 0);
	const cl_scene_model *md = &s->models[0];
	assert_near(md->volume, 100.0 * 60 * 10, 1e-6);
	assert_near(md->com[0], 40, 1e-9);
	assert_near(md->com[1], 30, 1e-9);
	assert_near(md->com[2], 5, 1e-9);
	assert_int_equal(md->n_stable, 6); /* a box rests on any face */
	/* most likely: flat (either big face), with the centre of mass 5 mm up */
	assert_near(md->stable[0].com_height, 5, 1e-9);
	assert_near(md->stable[0].contact_area, 6000, 1e-6);
	assert_near(md->stable[0].margin, 30, 1e-9);
	assert_true(md->stable[0].weight > md->stable[5].weight);
	for (int k = 0; k < md->n_stable; k++) {
		/* T_S_M puts the centre of mass on the z axis at com_height and the face on z = 0 */
		double c[3];
		cl_tf_apply(&md->stable[k].T_S_M, md->com, c);
		assert_near(c[0], 0, 1e-9);
		assert_near(c[1], 0, 1e-9);
		assert_near(c[2], md->stable[k].com_height, 1e-9);
		double zmin = 1e9;
		for (int v = 0; v < 8; v++) {
			double p[3] = { md->mesh.vertices[3 * v], md->mesh.vertices[3 * v + 1], md->mesh.vertices[3 * v + 2] }, q[3];
			cl_tf_apply(&md->stable[k].T_S_M, p, q);
			zmin = fmin(zmin, q[2]);
		}
		assert_near(zmin, 0, 1e-9);
		double m16[16];
		cl_tf_to_m16(&md->stable[k].T_S_M, m16);
		cl_tf chk;
		assert_int_equal(cl_tf_from_m16(m16, "T_S_M", &chk), 0); /* a proper rotation */
	}

	/* a parallelepiped sheared 30 mm over a 10 mm base: its centre of mass overhangs the bottom and top
	 * faces, so it can rest only on the four sides */
	double sh[8][3] = { { 0, 0, 0 }, { 10, 0, 0 }, { 10, 10, 0 }, { 0, 10, 0 },
			    { 30, 0, 10 }, { 40, 0, 10 }, { 40, 10, 10 }, { 30, 10, 10 } };
	cl_mesh p = hexa(sh);
	assert_int_equal(cl_scene_add_model(s, "leaning", &p), 1);
	md = &s->models[1];
	assert_near(md->com[0], 20, 1e-9);
	assert_int_equal(md->n_stable, 4);
	for (int k = 0; k < md->n_stable; k++) {
		double down[3] = { 0, 0, 1 }, n[3];
		/* the face normal in M that points down in S is row 2 of R, negated: never +-z here */
		n[0] = -md->stable[k].T_S_M.r[6];
		n[1] = -md->stable[k].T_S_M.r[7];
		n[2] = -md->stable[k].T_S_M.r[8];
		assert_true(fabs(n[0] * down[0] + n[1] * down[1] + n[2] * down[2]) < 0.99);
	}
	mesh_free(&p);

	/* errors: duplicate name, inside-out mesh, empty mesh, bad index */
	assert_int_equal(cl_scene_add_model(s, "slab", &b), -CL_EINVAL);
	assert_non_null(strstr(cl_err_msg(), "slab"));
	for (int t = 0; t < 12; t++) {
		uint32_t x = b.triangles[3 * t + 1];
		b.triangles[3 * t + 1] = b.triangles[3 * t + 2];
		b.triangles[3 * t + 2] = x;
	}
	assert_int_equal(cl_scene_add_model(s, "inside_out", &b), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "inside_out"));
	b.triangles[5] = 99;
	assert_int_equal(cl_scene_add_model(s, "bad_index", &b), -CL_EFORMAT);
	assert_non_null(strstr(cl_err_msg(), "vertex 99"));
	cl_mesh empty = { 0 };
	assert_int_equal(cl_scene_add_model(s, "empty", &empty), -CL_EFORMAT);
	assert_int_equal(s->n_models, 2);
	assert_int_equal(cl_scene_model_index(s, "leaning"), 1);
	assert_int_equal(cl_scene_model_index(s, "nope"), -CL_ENOTFOUND);
	assert_non_null(strstr(cl_err_msg(), "nope"));
	mesh_free(&b);
	cl_scene_destroy(s);
	cl_scene_destroy(NULL);
}

/* the contact set of a placed part: vertices at z = 0; the centre of mass must be inside their hull */
static void check_resting(const cl_scene *s, int i)
{
	const cl_scene_part *pt = &s->parts[i];
	const cl_scene_model *md = &s->models[pt->model];
	double zmin = 1e9, c[3];
	double low[64][2];
	int nl = 0;
	cl_tf_apply(&pt->T_P_M, md->com, c);
	for (uint32_t v = 0; v < md->mesh.n_vertices; v++) {
		double p[3] = { md->mesh.vertices[3 * v], md->mesh.vertices[3 * v + 1], md->mesh.vertices[3 * v + 2] }, q[3];
		cl_tf_apply(&pt->T_P_M, p, q);
		zmin = fmin(zmin, q[2]);
		assert_true(q[0] >= -1e-6 && q[0] <= s->pallet_size[0] + 1e-6);
		assert_true(q[1] >= -1e-6 && q[1] <= s->pallet_size[1] + 1e-6);
		if (fabs(q[2]) < 1e-6 && nl < 64) {
			low[nl][0] = q[0];
			low[nl][1] = q[1];
			nl++;
		}
	}
	assert_near(zmin, 0, 1e-6);
	assert_true(nl >= 3);
	/* inside the bounding box of the contact points at least (a box's contact face is a rectangle) */
	double lo[2] = { 1e9, 1e9 }, hi[2] = { -1e9, -1e9 };
	for (int k = 0; k < nl; k++)
		for (int a = 0; a < 2; a++) {
			lo[a] = fmin(lo[a], low[k][a]);
			hi[a] = fmax(hi[a], low[k][a]);
		}
	assert_true(c[0] > lo[0] && c[0] < hi[0] && c[1] > lo[1] && c[1] < hi[1]);
}

static void random_placement(void **state)
{
	(void)state;
	cl_scene *s, *s2;
	assert_int_equal(cl_scene_create(pallet, &s), 0);
	assert_int_equal(cl_scene_create(pallet, &s2), 0);
	cl_mesh a = box(0, 0, 0, 80, 50, 8), b = box(-20, -5, 0, 20, 5, 30);
	assert_int_equal(cl_scene_add_model(s, "plate", &a), 0);
	assert_int_equal(cl_scene_add_model(s, "bar", &b), 1);
	assert_int_equal(cl_scene_add_model(s2, "plate", &a), 0);
	assert_int_equal(cl_scene_add_model(s2, "bar", &b), 1);
	int models[8] = { 0, 1, 0, 1, 0, 1, 0, 1 };
	assert_int_equal(cl_scene_place_random(s, models, 8, 42, 5.0), 8);
	assert_int_equal(s->n_parts, 8);
	for (int i = 0; i < 8; i++) {
		check_resting(s, i);
		for (int j = 0; j < i; j++)
			assert_int_equal(cl_scene_parts_overlap(s, i, j, 5.0), 0);
	}
	/* the same seed, the same scene; another seed, another one */
	assert_int_equal(cl_scene_place_random(s2, models, 8, 42, 5.0), 8);
	for (int i = 0; i < 8; i++)
		assert_near(cl_tf_dist_between(&s->parts[i].T_P_M, &s2->parts[i].T_P_M), 0, 0);
	cl_scene_clear_parts(s2);
	assert_int_equal(cl_scene_place_random(s2, models, 8, 43, 5.0), 8);
	assert_true(cl_tf_dist_between(&s->parts[0].T_P_M, &s2->parts[0].T_P_M) > 1e-3);

	/* the overlap test itself: two plates on top of each other overlap, 100 mm apart they do not */
	cl_scene_clear_parts(s2);
	cl_tf T = cl_tf_identity();
	cl_scene_add_part(s2, 0, &T);
	T.t[0] = 40;
	cl_scene_add_part(s2, 0, &T);
	T.t[0] = 200;
	cl_scene_add_part(s2, 0, &T);
	assert_int_equal(cl_scene_parts_overlap(s2, 0, 1, 0), 1);
	assert_int_equal(cl_scene_parts_overlap(s2, 0, 2, 0), 0);
	assert_int_equal(cl_scene_parts_overlap(s2, 0, 2, 150), 1); /* closer than the clearance */

	/* a full pallet says so instead of stacking parts */
	int many[60];
	for (int i = 0; i < 60; i++)
		many[i] = 0;
	cl_scene_clear_parts(s2);
	assert_int_equal(cl_scene_place_random(s2, many, 60, 1, 5.0), -CL_EFULL);
	assert_non_null(strstr(cl_err_msg(), "plate"));
	assert_true(s2->n_parts > 5 && s2->n_parts < 60);
	int bad = 7;
	assert_int_equal(cl_scene_place_random(s2, &bad, 1, 1, 5.0), -CL_ERANGE);

	mesh_free(&a);
	mesh_free(&b);
	cl_scene_destroy(s);
	cl_scene_destroy(s2);
}

static void json_round_trip_and_errors(void **state)
{
	(void)state;
	cl_scene *s, *r;
	assert_int_equal(cl_scene_create(pallet, &s), 0);
	assert_int_equal(cl_scene_create(pallet, &r), 0);
	cl_mesh a = box(0, 0, 0, 80, 50, 8);
	assert_int_equal(cl_scene_add_model(s, "plate", &a), 0);
	assert_int_equal(cl_scene_add_model(r, "plate", &a), 0);
	int models[5] = { 0, 0, 0, 0, 0 };
	assert_int_equal(cl_scene_place_random(s, models, 5, 7, 2.0), 5);

	char path[] = "/tmp/test_scene_XXXXXX";
	int fd = mkstemp(path);
	assert_true(fd >= 0);
	close(fd);
	assert_int_equal(cl_scene_write_json(s, path), 0);
	assert_int_equal(cl_scene_read_json(r, path), 5);
	for (int i = 0; i < 5; i++) {
		assert_int_equal(r->parts[i].model, 0);
		for (int k = 0; k < 9; k++)
			assert_true(r->parts[i].T_P_M.r[k] == s->parts[i].T_P_M.r[k]); /* exact: %.17g */
		for (int k = 0; k < 3; k++)
			assert_true(r->parts[i].T_P_M.t[k] == s->parts[i].T_P_M.t[k]);
	}
	unlink(path);

	cl_scene_clear_parts(r);
	const char *id = "[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]";
	char txt[512];
	snprintf(txt, sizeof txt, "{\"parts\": [{\"model\": \"plate\", \"T_P_M\": %s}]}", id);
	assert_int_equal(cl_scene_parse_json(r, txt, "ok.json"), 1);
	assert_int_equal(cl_scene_parse_json(r, "{\"parts\": []}", "e.json"), 0);
	struct {
		const char *text, *needle;
		int code;
	} bad[] = {
		{ "{\"parts\": [\n{\"model\": \"plate\",,}]}", "x.json:2", -CL_EFORMAT },
		{ "[]", "top level", -CL_EFORMAT },
		{ "{\"part\": []}", "missing key \"parts\"", -CL_EFORMAT },
		{ "{\"parts\": [{\"model\": \"pin\", \"T_P_M\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}", "parts[0].model: no model called 'pin'", -CL_ENOTFOUND },
		{ "{\"parts\": [{\"model\": \"plate\", \"T_P_M\": [1,0,0,0, 0,1,0,0, 0,0,1,0]}]}", "parts[0].T_P_M: expected an array of 16", -CL_EFORMAT },
		{ "{\"parts\": [{\"model\": \"plate\", \"T_P_M\": [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}", "parts[0].T_P_M: rotation", -CL_EFORMAT },
		{ "{\"parts\": [{\"model\": \"plate\", \"T_P_M\": [1,0,0,\"x\", 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}", "parts[0].T_P_M[3]", -CL_EFORMAT },
		{ "{\"parts\": [{\"model\": 3, \"T_P_M\": []}]}", "parts[0].model: expected a string", -CL_EFORMAT },
		{ "{\"parts\": [{\"model\": \"plate\"}]}", "parts[0].T_P_M: missing", -CL_EFORMAT },
		{ "{\"parts\": [{\"model\": \"plate\", \"T_P_M\": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], \"pose\": 1}]}", "unknown key \"pose\"", -CL_EFORMAT },
	};
	for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
		int before = r->n_parts;
		assert_int_equal(cl_scene_parse_json(r, bad[i].text, "x.json"), bad[i].code);
		if (!strstr(cl_err_msg(), bad[i].needle))
			fail_msg("case %zu: message '%s' lacks '%s'", i, cl_err_msg(), bad[i].needle);
		assert_int_equal(r->n_parts, before); /* nothing half-read */
	}
	assert_true(cl_scene_read_json(r, "/nonexistent/scene.json") < 0);
	assert_non_null(strstr(cl_err_msg(), "/nonexistent/scene.json"));

	/* the renderer's triangle soup: pallet box first, then the parts, in P */
	float *tris;
	int32_t *owner;
	uint32_t n;
	assert_int_equal(cl_scene_triangles(s, 1, &tris, &owner, &n), 0);
	assert_int_equal(n, 12 + 5 * 12);
	assert_int_equal(owner[0], -1);
	assert_int_equal(owner[12], 0);
	assert_int_equal(owner[n - 1], 4);
	free(tris);
	free(owner);

	mesh_free(&a);
	cl_scene_destroy(s);
	cl_scene_destroy(r);
}

int main(void)
{
	const struct CMUnitTest tests[] = {
		cmocka_unit_test(mass_properties_and_stable_faces),
		cmocka_unit_test(random_placement),
		cmocka_unit_test(json_round_trip_and_errors),
	};
	return cmocka_run_group_tests(tests, NULL, NULL);
}
