/* BVH reader and writer: the CMU files in the data folder (when present) against the frame
   counts their README gives, a hand-made file checked field by field, write-read round trips,
   malformed inputs with their line numbers, every truncation, and allocator failures. */
#include "common.h"

static const char *SMALL =
    "HIERARCHY\n"
    "ROOT hip\n"
    "{\n"
    "\tOFFSET 0 1.5 -2\n"
    "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
    "\tJOINT knee\n"
    "\t{\n"
    "\t\tOFFSET 0 -0.5 0\n"
    "\t\tCHANNELS 3 Yrotation Xrotation Zrotation\n"
    "\t\tEnd Site\n"
    "\t\t{\n"
    "\t\t\tOFFSET 0 -0.4 0.1\n"
    "\t\t}\n"
    "\t}\n"
    "}\n"
    "MOTION\n"
    "Frames: 2\n"
    "Frame Time: 0.0333333\n"
    "1 2 3 4 5 6 7 8 9\n"
    "-1 -2 -3 -4 -5 -6 -7 -8 -9.5e-1\n";

static void test_small(void **state) {
  tplvm_motion *b = NULL;
  tplvm_parse_error e;
  (void)state;
  assert_int_equal(tplvm_bvh_parse(NULL, SMALL, strlen(SMALL), &b, &e), TPLVM_OK);
  assert_int_equal(b->n_joints, 2);
  assert_int_equal(b->n_channels, 9);
  assert_int_equal(b->n_frames, 2);
  assert_true(fabs(b->frame_time - 0.0333333) < 1e-15);
  assert_string_equal(b->joints[0].name, "hip");
  assert_string_equal(b->joints[1].name, "knee");
  assert_int_equal(b->joints[0].parent, -1);
  assert_int_equal(b->joints[1].parent, 0);
  assert_true(b->joints[0].offset[1] == 1.5 && b->joints[0].offset[2] == -2.0);
  assert_int_equal(b->joints[0].channel[3], TPLVM_CH_ZROT);
  assert_int_equal(b->joints[1].channel[0], TPLVM_CH_YROT);
  assert_int_equal(b->joints[1].first_channel, 6);
  assert_int_equal(b->joints[1].has_end, 1);
  assert_true(b->joints[1].end_offset[2] == 0.1);
  assert_true(b->motion[8] == 9.0 && b->motion[17] == -0.95);
  tplvm_motion_destroy(b);
}

static void test_crlf_and_roundtrip(void **state) {
  size_t n = strlen(SMALL), i, m = 0, sz, sz2;
  char *crlf = (char *)malloc(2 * n), *w, *w2;
  tplvm_motion *a = NULL, *b = NULL, *c = NULL;
  (void)state;
  for (i = 0; i < n; ++i) {
    if (SMALL[i] == '\n') crlf[m++] = '\r';
    crlf[m++] = SMALL[i];
  }
  assert_int_equal(tplvm_bvh_parse(NULL, SMALL, n, &a, NULL), TPLVM_OK);
  assert_int_equal(tplvm_bvh_parse(NULL, crlf, m, &b, NULL), TPLVM_OK);
  assert_memory_equal(a->motion, b->motion, sizeof(double) * 18);
  assert_memory_equal(a->joints, b->joints, sizeof(tplvm_joint) * 2);
  assert_int_equal(tplvm_bvh_write(a, NULL, 0, &sz), TPLVM_OK);
  w = (char *)malloc(sz);
  assert_int_equal(tplvm_bvh_write(a, w, sz - 1, &sz2), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_bvh_write(a, w, sz, &sz2), TPLVM_OK);
  assert_int_equal(sz, sz2);
  assert_int_equal(tplvm_bvh_parse(NULL, w, sz, &c, NULL), TPLVM_OK);
  assert_memory_equal(a->motion, c->motion, sizeof(double) * 18);
  assert_memory_equal(a->joints, c->joints, sizeof(tplvm_joint) * 2);
  w2 = (char *)malloc(sz); /* writing what was read gives the same bytes */
  assert_int_equal(tplvm_bvh_write(c, w2, sz, &sz2), TPLVM_OK);
  assert_memory_equal(w, w2, sz);
  tplvm_motion_destroy(a);
  tplvm_motion_destroy(b);
  tplvm_motion_destroy(c);
  free(crlf);
  free(w);
  free(w2);
}

/* replace the first occurrence of what in SMALL by with; expect a parse error at line */
static void expect_error(const char *what, const char *with, int line) {
  char buf[2048];
  const char *p = strstr(SMALL, what);
  tplvm_motion *b = (tplvm_motion *)(void *)buf; /* sentinel: must stay */
  tplvm_parse_error e;
  size_t pre;
  assert_non_null(p);
  pre = (size_t)(p - SMALL);
  memcpy(buf, SMALL, pre);
  strcpy(buf + pre, with);
  strcat(buf, p + strlen(what));
  e.line = -1;
  assert_int_equal(tplvm_bvh_parse(NULL, buf, strlen(buf), &b, &e), TPLVM_ERR_PARSE);
  if (e.line != line) fail_msg("'%s' -> '%s': line %d (%s), expected %d", what, with, e.line, e.what, line);
  assert_true(b == (tplvm_motion *)(void *)buf);
  assert_non_null(e.what);
}

static void test_malformed(void **state) {
  (void)state;
  expect_error("HIERARCHY", "HIERARCHIE", 1);
  expect_error("ROOT", "ROTO", 2);
  expect_error("Zrotation Xrotation Yrotation", "Zrotation Xrotation Wrotation", 5);
  expect_error("CHANNELS 3", "CHANNELS 7", 9);
  expect_error("CHANNELS 3", "CHANNELS 2.5", 9);
  expect_error("\tJOINT knee\n\t{", "\tJOINT knee\n\t(", 7);
  expect_error("OFFSET 0 -0.5 0", "OFFSET 0 -0.5 zero", 8);
  expect_error("End Site", "End Sight", 10);
  expect_error("MOTION", "MOTON", 16);
  expect_error("Frames: 2", "Frames: -2", 17);
  expect_error("Frame Time: 0.0333333", "Frame Time: 0", 18);
  expect_error("7 8 9\n", "7 8 x\n", 19);
  expect_error("-9.5e-1\n", "-9.5e-1 10\n", 20);
  expect_error("-8 -9.5e-1\n", "\n", 21);
  expect_error("Frames: 2", "Frames: 3", 21);
}

static void test_truncations(void **state) {
  size_t n = strlen(SMALL), len;
  (void)state;
  for (len = 0; len < n - 1; ++len) { /* every prefix short of the last value fails */
    char *cp = (char *)malloc(len ? len : 1);
    tplvm_motion *b = NULL;
    tplvm_result r;
    memcpy(cp, SMALL, len);
    r = tplvm_bvh_parse(NULL, cp, len, &b, NULL);
    if (r == TPLVM_OK) { /* only when the cut falls inside the final value's digits */
      assert_true(len >= n - 7);
      tplvm_motion_destroy(b);
    } else {
      assert_int_equal(r, TPLVM_ERR_PARSE);
      assert_null(b);
    }
    free(cp);
  }
}

static void test_alloc_sweep(void **state) {
  test_alloc al;
  long k;
  (void)state;
  for (k = 1; k < 20; ++k) {
    tplvm_context c = test_context(&al, TPLVM_BACKEND_DEFAULT);
    tplvm_motion *b = NULL;
    tplvm_result r;
    al.fail_at = k;
    r = tplvm_bvh_parse(&c, SMALL, strlen(SMALL), &b, NULL);
    if (r == TPLVM_OK) {
      tplvm_motion_destroy(b);
      assert_int_equal(al.live, 0);
      return;
    }
    assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
    assert_null(b);
    assert_int_equal(al.live, 0);
  }
  fail_msg("parse never succeeded");
}

static void test_cmu_files(void **state) {
  static const struct { const char *file; int frames; } F[] = {
    {"02/02_01", 344}, {"02/02_02", 299}, {"02/02_03", 174}, {"02/02_04", 484},
    {"07/07_01", 317}, {"07/07_02", 330}, {"07/07_03", 416}, {"08/08_01", 278},
    {"08/08_02", 310}, {"08/08_03", 354}, {"09/09_01", 149}, {"09/09_02", 131},
    {"09/09_03", 129}, {"09/09_04", 138}, {"09/09_05", 144}, {"09/09_06", 142},
    {"09/09_07", 139}, {"09/09_08", 129}, {"09/09_09", 153}, {"09/09_10", 133},
    {"12/12_01", 524}, {"12/12_02", 674}, {"13/13_11", 416}, {"13/13_13", 440},
    {"13/13_19", 427}, {"13/13_32", 337}};
  int i, found = 0;
  (void)state;
  for (i = 0; i < (int)(sizeof F / sizeof F[0]); ++i) {
    char path[1024];
    tplvm_motion *b = NULL, *c = NULL;
    tplvm_parse_error e;
    size_t sz;
    char *w;
    FILE *f;
    snprintf(path, sizeof path, "%s/cmu/bvh/%s.bvh", test_data_dir(), F[i].file);
    f = fopen(path, "rb");
    if (!f) continue;
    fclose(f);
    ++found;
    if (tplvm_bvh_load_file(NULL, path, &b, &e) != TPLVM_OK)
      fail_msg("%s: line %d: %s", path, e.line, e.what);
    assert_int_equal(b->n_frames, F[i].frames); /* the data README's counts (T-pose included) */
    assert_int_equal(b->n_joints, 43);
    assert_int_equal(b->n_channels, 132);
    assert_true(fabs(b->frame_time - 1.0 / 120.0) < 1e-6);
    assert_int_equal(tplvm_bvh_write(b, NULL, 0, &sz), TPLVM_OK);
    w = (char *)malloc(sz);
    assert_int_equal(tplvm_bvh_write(b, w, sz, &sz), TPLVM_OK);
    assert_int_equal(tplvm_bvh_parse(NULL, w, sz, &c, NULL), TPLVM_OK);
    assert_memory_equal(b->motion, c->motion, sizeof(double) * b->n_frames * b->n_channels);
    tplvm_motion_destroy(b);
    tplvm_motion_destroy(c);
    free(w);
  }
  if (!found) {
    printf("  CMU BVH files not found under %s/cmu/bvh; skipped\n", test_data_dir());
    skip();
  }
  printf("  %d CMU BVH files parsed with the README's frame counts and round-tripped exactly\n",
         found);
}

int tplvm_test_bvh(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_small),
    cmocka_unit_test(test_crlf_and_roundtrip),
    cmocka_unit_test(test_malformed),
    cmocka_unit_test(test_truncations),
    cmocka_unit_test(test_alloc_sweep),
    cmocka_unit_test(test_cmu_files),
  };
  return cmocka_run_group_tests_name("bvh", tests, NULL, NULL);
}
