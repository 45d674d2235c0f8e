/* BVH reader and writer: the CMU files in the data folder (when present) against the frame
   counts their README gives, a hand-made file checked field by field, write-read round trips,
   malformed inputs with their line numbers, every truncation, and allocator failures. */
#include "common.h"
#include "ref.h"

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
  tplvm_parse_info e;
  (void)state;
  assert_int_equal(tplvm_bvh_load(NULL, SMALL, strlen(SMALL), &b, &e), TPLVM_OK);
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
  assert_int_equal(tplvm_bvh_load(NULL, SMALL, n, &a, NULL), TPLVM_OK);
  assert_int_equal(tplvm_bvh_load(NULL, crlf, m, &b, NULL), TPLVM_OK);
  assert_memory_equal(a->motion, b->motion, sizeof(double) * 18);
  assert_memory_equal(a->joints, b->joints, sizeof(tplvm_joint) * 2);
  assert_int_equal(tplvm_bvh_save(a, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &sz), TPLVM_OK);
  w = (char *)malloc(sz);
  assert_int_equal(tplvm_bvh_save(a, TPLVM_BVH_OWN_CHANNELS, w, sz - 1, &sz2), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_bvh_save(a, TPLVM_BVH_OWN_CHANNELS, w, sz, &sz2), TPLVM_OK);
  assert_int_equal(sz, sz2);
  assert_int_equal(tplvm_bvh_load(NULL, w, sz, &c, NULL), TPLVM_OK);
  assert_memory_equal(a->motion, c->motion, sizeof(double) * 18);
  assert_memory_equal(a->joints, c->joints, sizeof(tplvm_joint) * 2);
  w2 = (char *)malloc(sz); /* writing what was read gives the same bytes */
  assert_int_equal(tplvm_bvh_save(c, TPLVM_BVH_OWN_CHANNELS, w2, sz, &sz2), TPLVM_OK);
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
  tplvm_parse_info e;
  size_t pre;
  assert_non_null(p);
  pre = (size_t)(p - SMALL);
  memcpy(buf, SMALL, pre);
  strcpy(buf + pre, with);
  strcat(buf, p + strlen(what));
  e.line = -1;
  assert_int_equal(tplvm_bvh_load(NULL, buf, strlen(buf), &b, &e), TPLVM_ERR_PARSE);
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
  expect_error("OFFSET 0 -0.5 0", "OFFSET 0 -0.5 2e300", 8); /* FK sums would overflow */
  expect_error("OFFSET 0 -0.4 0.1", "OFFSET 0 -1e301 0.1", 12);
  expect_error("ROOT hip", "ROOT hip_with_a_name_of_sixty_four_characters_that_readers_cut_offXYZ", 2);
  { /* two joints with one name: their own code, the line in err, outputs untouched */
    char buf[2048], *p;
    tplvm_motion *b = (tplvm_motion *)(void *)buf;
    tplvm_parse_info e;
    strcpy(buf, SMALL);
    p = strstr(buf, "JOINT knee");
    memcpy(p + 6, "hip ", 4);
    assert_int_equal(tplvm_bvh_load(NULL, buf, strlen(buf), &b, &e), TPLVM_ERR_JOINT_NAME);
    assert_int_equal(e.line, 6);
    assert_true(b == (tplvm_motion *)(void *)buf);
  }
}

static void test_truncations(void **state) {
  size_t n = strlen(SMALL), len;
  (void)state;
  for (len = 0; len < n - 1; ++len) { /* every prefix short of the last value fails */
    char *cp = (char *)malloc(len ? len : 1);
    tplvm_motion *b = NULL;
    tplvm_result r;
    memcpy(cp, SMALL, len);
    r = tplvm_bvh_load(NULL, cp, len, &b, NULL);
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
    r = tplvm_bvh_load(&c, SMALL, strlen(SMALL), &b, NULL);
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
    tplvm_parse_info e;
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
    assert_int_equal(tplvm_bvh_save(b, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &sz), TPLVM_OK);
    w = (char *)malloc(sz);
    assert_int_equal(tplvm_bvh_save(b, TPLVM_BVH_OWN_CHANNELS, w, sz, &sz), TPLVM_OK);
    assert_int_equal(tplvm_bvh_load(NULL, w, sz, &c, NULL), TPLVM_OK);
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

/* Joints with 0, 1 and 2 rotation channels, a lone position channel off the root, an end site
   on a joint with children: what tools refuse unless the writer pads it. */
static const char *SPARSE =
    "HIERARCHY\n"
    "ROOT hips\n{\n OFFSET 0 1 0\n CHANNELS 4 Yposition Zrotation Xrotation Yrotation\n"
    " JOINT knee\n {\n  OFFSET 0.1 -0.5 0\n  CHANNELS 1 Xrotation\n"
    "  JOINT ankle\n  {\n   OFFSET 0 -0.45 0.02\n   CHANNELS 2 Zrotation Yrotation\n"
    "   JOINT toe\n   {\n    OFFSET 0 -0.05 0.12\n    End Site\n    {\n     OFFSET 0 0 0.05\n    }\n   }\n"
    "  }\n }\n"
    " JOINT neck\n {\n  OFFSET 0 0.6 0\n  CHANNELS 2 Yposition Xrotation\n"
    "  JOINT head\n  {\n   OFFSET 0 0.1 0.01\n   CHANNELS 3 Yrotation Xrotation Zrotation\n"
    "   End Site\n   {\n    OFFSET 0 0.2 0\n   }\n  }\n"
    "  End Site\n  {\n   OFFSET 0.05 0 0\n  }\n }\n}\n"
    "MOTION\nFrames: 3\nFrame Time: 0.04\n"
    "1.0 10 20 30 15 -25 40 0.05 12 7 -8 9\n"
    "1.1 -10 25 35 35 -20 45 -0.02 14 -7 8 -9\n"
    "0.9 170 -95 185 -60 75 -140 0.1 -30 100 -120 60\n";

/* largest distance between the world positions of same-named joints over every frame */
static double fk_distance(const tplvm_motion *a, const tplvm_motion *b) {
  double pa[3 * 16], ra[9 * 16], pb[3 * 16], rb[9 * 16], worst = 0.0;
  int f, j, c;
  assert_true(a->n_joints <= 16 && a->n_joints == b->n_joints && a->n_frames == b->n_frames);
  for (f = 0; f < a->n_frames; ++f) {
    assert_int_equal(tplvm_fk(a, a->motion + (size_t)f * a->n_channels, pa, ra), TPLVM_OK);
    assert_int_equal(tplvm_fk(b, b->motion + (size_t)f * b->n_channels, pb, rb), TPLVM_OK);
    for (j = 0; j < a->n_joints; ++j) {
      int k = tplvm_motion_find_joint(b, a->joints[j].name);
      double d = 0.0;
      assert_true(k >= 0);
      for (c = 0; c < 3; ++c) d += (pa[3 * j + c] - pb[3 * k + c]) * (pa[3 * j + c] - pb[3 * k + c]);
      for (c = 0; c < 9; ++c) worst = fmax(worst, fabs(ra[9 * j + c] - rb[9 * k + c]));
      worst = fmax(worst, sqrt(d));
    }
  }
  return worst;
}

static char *write_bvh(const tplvm_motion *m, unsigned flags, size_t *n) {
  char *w;
  assert_int_equal(tplvm_bvh_save(m, flags, NULL, 0, n), TPLVM_OK);
  w = (char *)malloc(*n);
  assert_non_null(w);
  assert_int_equal(tplvm_bvh_save(m, flags, w, *n, n), TPLVM_OK);
  return w;
}

/* No channels: the frame count is still bounded by the input (one byte a frame at least). */
static void test_zero_channel_frames(void **state) {
  const char *big = "HIERARCHY ROOT r { OFFSET 0 0 0 CHANNELS 0 } MOTION Frames: 1000000000 Frame Time: 0.1";
  const char *ok = "HIERARCHY ROOT r { OFFSET 0 0 0 CHANNELS 0 } MOTION Frames: 3 Frame Time: 0.1\n\n\n";
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  (void)state;
  assert_int_equal(tplvm_bvh_load(NULL, big, strlen(big), &m, &e), TPLVM_ERR_PARSE);
  assert_null(m);
  assert_int_equal(tplvm_bvh_load(NULL, ok, strlen(ok), &m, &e), TPLVM_OK);
  assert_int_equal(m->n_frames, 3);
  tplvm_motion_destroy(m);
}

static void test_portable_writer(void **state) {
  tplvm_motion *a = NULL, *b = NULL, *c = NULL;
  size_t n, n2;
  char *w, *own;
  const char *why;
  int j;
  (void)state;
  assert_int_equal(tplvm_bvh_load(NULL, SPARSE, strlen(SPARSE), &a, NULL), TPLVM_OK);
  assert_int_equal(a->n_channels, 12);
  /* the skeleton's own layout breaks the importers' rules; the default does not */
  own = write_bvh(a, TPLVM_BVH_OWN_CHANNELS, &n2);
  assert_non_null(ref_bvh_importer_rules(own, n2));
  w = write_bvh(a, TPLVM_BVH_PORTABLE, &n);
  why = ref_bvh_importer_rules(w, n);
  if (why) fail_msg("portable BVH breaks an importer rule: %s\n%.*s", why, (int)n, w);
  assert_int_equal(tplvm_bvh_load(NULL, w, n, &b, NULL), TPLVM_OK);
  assert_int_equal(b->n_joints, a->n_joints);
  assert_int_equal(b->n_channels, 6 + 3 * 4 + 6); /* neck keeps positions: 3 + 3 */
  for (j = 1; j < b->n_joints; ++j) assert_true(b->joints[j].n_channels == 3 || b->joints[j].n_channels == 6);
  CHECK_LE(fk_distance(a, b), 1e-12, "portable BVH: same world positions and rotations");
  /* written again, the portable form is a fixed point */
  assert_int_equal(tplvm_bvh_load(NULL, own, n2, &c, NULL), TPLVM_OK);
  assert_memory_equal(c->motion, a->motion, sizeof(double) * 36);
  tplvm_motion_destroy(c);
  free(own);
  own = write_bvh(b, TPLVM_BVH_PORTABLE, &n2);
  assert_true(n2 == n);
  assert_memory_equal(own, w, n);
  printf("  portable BVH: %d channels padded to %d, importer rules kept, FK unchanged (<= 1e-12)\n",
         a->n_channels, b->n_channels);
  free(own);
  free(w);
  tplvm_motion_destroy(b);
  /* storage not depth first: root, A, B, A's child; frames must follow the written order */
  {
    tplvm_joint jt[4];
    double mo[2 * 12];
    tplvm_motion m;
    const char *nm[4] = {"root", "a", "b", "a1"};
    int par[4] = {-1, 0, 0, 1}, i;
    memset(&m, 0, sizeof m);
    memset(jt, 0, sizeof jt);
    for (j = 0; j < 4; ++j) {
      strcpy(jt[j].name, nm[j]);
      jt[j].parent = par[j];
      jt[j].offset[0] = 0.1 * j;
      jt[j].offset[1] = j ? 0.3 : 1.0;
      jt[j].axis[0] = jt[j].axis[4] = jt[j].axis[8] = 1.0;
      jt[j].n_channels = 3;
      jt[j].channel[0] = TPLVM_CH_ZROT; jt[j].channel[1] = TPLVM_CH_XROT; jt[j].channel[2] = TPLVM_CH_YROT;
      jt[j].first_channel = 3 * j;
    }
    jt[3].has_end = jt[2].has_end = 1;
    jt[3].end_offset[1] = 0.2;
    for (i = 0; i < 24; ++i) mo[i] = 7.0 * sin(1.3 * i + 0.2) * (1 + i % 5);
    m.joints = jt;
    m.n_joints = 4;
    m.n_channels = 12;
    m.n_frames = 2;
    m.frame_time = 0.1;
    m.motion = mo;
    m.length_unit = 1.0;
    for (i = 0; i < 2; ++i) {
      w = write_bvh(&m, i ? TPLVM_BVH_OWN_CHANNELS : TPLVM_BVH_PORTABLE, &n);
      assert_int_equal(tplvm_bvh_load(NULL, w, n, &b, NULL), TPLVM_OK);
      assert_string_equal(b->joints[2].name, "a1"); /* read back depth first */
      CHECK_LE(fk_distance(&m, b), 1e-12, "BVH of a skeleton stored breadth first");
      tplvm_motion_destroy(b);
      free(w);
    }
    /* refusals, each with its code */
    jt[2].channel[2] = TPLVM_CH_ZROT; /* b: Z X Z */
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_PORTABLE, NULL, 0, &n), TPLVM_ERR_REPEATED_AXIS);
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &n), TPLVM_OK);
    assert_int_equal(tplvm_motion_to_bvh(&m.ctx, &m, TPLVM_UNIT_KEEP, &b), TPLVM_OK); /* converts it */
    w = write_bvh(b, TPLVM_BVH_PORTABLE, &n);
    assert_null(ref_bvh_importer_rules(w, n));
    assert_int_equal(tplvm_bvh_load(NULL, w, n, &c, NULL), TPLVM_OK);
    CHECK_LE(fk_distance(&m, c), 1e-9, "repeated axis converted to Z Y X");
    assert_int_equal(tplvm_motion_to_bvh(&m.ctx, &m, TPLVM_UNIT_METRES, &c), TPLVM_ERR_UNKNOWN_UNIT);
    tplvm_motion_destroy(c);
    tplvm_motion_destroy(b);
    free(w);
    jt[2].channel[2] = TPLVM_CH_YROT;
    { /* a repeated position axis (FK adds the two; the fuzzer's find): refused, converted */
      tplvm_channel keep0 = jt[0].channel[0], keep1 = jt[0].channel[1];
      jt[0].channel[0] = jt[0].channel[1] = TPLVM_CH_XPOS; /* root: X X Yrot */
      assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_PORTABLE, NULL, 0, &n), TPLVM_ERR_REPEATED_AXIS);
      assert_int_equal(tplvm_motion_to_bvh(&m.ctx, &m, TPLVM_UNIT_KEEP, &b), TPLVM_OK);
      w = write_bvh(b, TPLVM_BVH_PORTABLE, &n);
      assert_null(ref_bvh_importer_rules(w, n));
      assert_int_equal(tplvm_bvh_load(NULL, w, n, &c, NULL), TPLVM_OK);
      CHECK_LE(fk_distance(&m, c), 1e-9, "repeated position axis converted to X Y Z");
      tplvm_motion_destroy(c);
      tplvm_motion_destroy(b);
      free(w);
      jt[0].channel[0] = keep0;
      jt[0].channel[1] = keep1;
    }
    assert_int_equal(tplvm_bvh_save(&m, 2u, NULL, 0, &n), TPLVM_ERR_INVALID_ENUM);
    strcpy(jt[1].name, "two words");
    assert_int_equal(tplvm_bvh_save(&m, 0, NULL, 0, &n), TPLVM_ERR_JOINT_NAME);
    jt[1].name[0] = 0;
    assert_int_equal(tplvm_bvh_save(&m, 0, NULL, 0, &n), TPLVM_ERR_JOINT_NAME);
    strcpy(jt[1].name, "a{");
    assert_int_equal(tplvm_bvh_save(&m, 0, NULL, 0, &n), TPLVM_ERR_JOINT_NAME);
    strcpy(jt[1].name, "a\"");
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_PORTABLE, NULL, 0, &n), TPLVM_ERR_JOINT_NAME);
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &n), TPLVM_OK);
    strcpy(jt[1].name, "b"); /* twice: importers key joints by name */
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_PORTABLE, NULL, 0, &n), TPLVM_ERR_JOINT_NAME);
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &n), TPLVM_OK);
  }
  /* a chain deeper than the reader takes is refused, one level less is written and read */
  {
    static tplvm_joint chain[300];
    double zero[3 * 300] = {0};
    tplvm_motion m;
    for (j = 0; j < 300; ++j) {
      memset(&chain[j], 0, sizeof chain[j]);
      snprintf(chain[j].name, sizeof chain[j].name, "j%d", j);
      chain[j].parent = j - 1;
      chain[j].offset[1] = 0.01;
      chain[j].axis[0] = chain[j].axis[4] = chain[j].axis[8] = 1.0;
    }
    memset(&m, 0, sizeof m);
    m.joints = chain;
    m.n_frames = 1;
    m.frame_time = 0.1;
    m.motion = zero;
    m.n_joints = 258; /* depths 0 .. 257 */
    assert_int_equal(tplvm_bvh_save(&m, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &n), TPLVM_ERR_TOO_DEEP);
    m.n_joints = 257;
    w = write_bvh(&m, TPLVM_BVH_OWN_CHANNELS, &n);
    assert_int_equal(tplvm_bvh_load(NULL, w, n, &b, NULL), TPLVM_OK);
    assert_int_equal(b->n_joints, 257);
    tplvm_motion_destroy(b);
    free(w);
  }
  tplvm_motion_destroy(a);
}

int tplvm_test_bvh(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_small),
    cmocka_unit_test(test_crlf_and_roundtrip),
    cmocka_unit_test(test_malformed),
    cmocka_unit_test(test_truncations),
    cmocka_unit_test(test_alloc_sweep),
    cmocka_unit_test(test_cmu_files),
    cmocka_unit_test(test_portable_writer),
    cmocka_unit_test(test_zero_channel_frames),
  };
  return cmocka_run_group_tests_name("bvh", tests, NULL, NULL);
}
