/* Forward kinematics: tplvm_fk, tplvm_fk_end, tplvm_fk_jacobian and tplvm_motion_to_bvh
   against a reference written here with explicit rotation matrices (not the library's
   helpers): known poses on a hand-made BVH, bone lengths and orthonormal rotations on every
   frame of a CMU file and on random poses, central-difference Jacobians (BVH and an in-memory
   ASF-like skeleton with axis frames and reversed order), the ASF-to-BVH conversion, argument
   errors and allocator failures. */
#include "ref.h"
#include "../examples/gait.h"

/* ---- reference: explicit matrices (ref.h), row-major, column-vector convention, degrees ---- */

#define FK_PI 3.14159265358979323846

static void fr_rot(tplvm_channel ch, double deg, double *r) { /* a rotation channel's matrix */
  ref_rot3((int)ch - TPLVM_CH_XROT, deg, r);
}

/* Reference FK from the documented convention. flip = 1 reverses BVH's composition order
   (used only to show the tests can tell the orders apart). */
static void ref_fk_order(const tplvm_motion *m, const double *frame, double *pos, double *rot,
                         int flip) {
  int j, c;
  for (j = 0; j < m->n_joints; ++j) {
    const tplvm_joint *jt = &m->joints[j];
    double e[9], r[9], ct[9], l[9], o[3], w[3];
    int rc[6], n = 0, rev = jt->rot_reversed ^ flip;
    ref_m3eye(e);
    for (c = 0; c < jt->n_channels; ++c)
      if (jt->channel[c] >= TPLVM_CH_XROT) rc[n++] = c;
    for (c = 0; c < n; ++c) { /* E = R1 R2 R3 (BVH) or R3 R2 R1 (ASF) */
      int k = rev ? rc[n - 1 - c] : rc[c];
      fr_rot(jt->channel[k], frame[jt->first_channel + k], r);
      ref_m3mul(e, r, e);
    }
    ref_m3transpose(jt->axis, ct);
    ref_m3mul(jt->axis, e, l);
    ref_m3mul(l, ct, l);
    memcpy(o, jt->offset, sizeof o);
    for (c = 0; c < jt->n_channels; ++c)
      if (jt->channel[c] <= TPLVM_CH_ZPOS) o[jt->channel[c]] += frame[jt->first_channel + c];
    if (jt->parent < 0) {
      memcpy(rot + 9 * j, l, sizeof l);
      memcpy(pos + 3 * j, o, sizeof o);
    } else {
      ref_m3mul(rot + 9 * jt->parent, l, rot + 9 * j);
      ref_m3vec(rot + 9 * jt->parent, o, w);
      for (c = 0; c < 3; ++c) pos[3 * j + c] = pos[3 * jt->parent + c] + w[c];
    }
  }
}
static void ref_fk(const tplvm_motion *m, const double *frame, double *pos, double *rot) {
  ref_fk_order(m, frame, pos, rot, 0);
}

static double max_abs_diff(const double *a, const double *b, int n) {
  double d = 0.0;
  int i;
  for (i = 0; i < n; ++i)
    if (!(fabs(a[i] - b[i]) <= d)) d = fabs(a[i] - b[i]);
  return d;
}
static double norm3(const double *v) { return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }

/* sum of |offsets|: the skeleton's size, the scale of position tolerances */
static double skel_size(const tplvm_motion *m) {
  double s = 0.0;
  int j;
  for (j = 0; j < m->n_joints; ++j) s += norm3(m->joints[j].offset);
  return s > 1.0 ? s : 1.0;
}

/* ---- hand-made BVH ---- */

static const char *HAND =
    "HIERARCHY\n"
    "ROOT hip\n"
    "{\n"
    "  OFFSET 1 2 3\n"
    "  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n"
    "  JOINT a\n"
    "  {\n"
    "    OFFSET 1 0 0\n"
    "    CHANNELS 3 Zrotation Xrotation Yrotation\n"
    "    JOINT b\n"
    "    {\n"
    "      OFFSET 0 2 0\n"
    "      CHANNELS 3 Xrotation Yrotation Zrotation\n"
    "      End Site\n"
    "      {\n"
    "        OFFSET 0 0 1.5\n"
    "      }\n"
    "    }\n"
    "  }\n"
    "  JOINT c\n"
    "  {\n"
    "    OFFSET -1 0.5 0\n"
    "    CHANNELS 2 Zrotation Xrotation\n"
    "    JOINT d\n"
    "    {\n"
    "      OFFSET 0 -1 0.25\n"
    "      CHANNELS 4 Xposition Zposition Yrotation Xrotation\n"
    "      JOINT e\n"
    "      {\n"
    "        OFFSET 0.5 0 0\n"
    "        CHANNELS 0\n"
    "        End Site\n"
    "        {\n"
    "          OFFSET 0 0 -0.75\n"
    "        }\n"
    "      }\n"
    "    }\n"
    "  }\n"
    "}\n"
    "MOTION\n"
    "Frames: 5\n"
    "Frame Time: 0.01\n"
    /* hip: pos xyz, rot z y x | a: z x y | b: x y z | c: z x | d: xpos zpos yrot xrot */
    "0 0 0 0 0 0  0 0 0  0 0 0  0 0  0 0 0 0\n"
    "0 0 0 90 0 0  0 0 0  0 0 0  0 0  0 0 0 0\n"
    "0 0 0 0 0 0  90 90 0  0 0 0  0 0  0 0 0 0\n"
    "10 20 30 0 0 0  0 0 0  0 0 0  90 0  0.5 -0.25 0 0\n"
    "-3 1.5 2 33 -47 112  30 40 50  30 40 50  -75 20  0.3 -0.2 65 -140\n";

enum { H_HIP, H_A, H_B, H_C, H_D, H_E, H_NJ = 6, H_NC = 18 };

static tplvm_motion *load_hand(void) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  if (tplvm_bvh_load(NULL, HAND, strlen(HAND), &m, &e) != TPLVM_OK)
    fail_msg("hand-made BVH: line %d: %s", e.line, e.what);
  assert_int_equal(m->n_joints, H_NJ);
  assert_int_equal(m->n_channels, H_NC);
  assert_int_equal(m->n_frames, 5);
  return m;
}

static void expect_vec(const double *got, double x, double y, double z, double tol,
                       const char *what) {
  double want[3];
  want[0] = x; want[1] = y; want[2] = z;
  if (max_abs_diff(got, want, 3) > tol)
    fail_msg("%s: got (%.12g, %.12g, %.12g), expected (%g, %g, %g)", what, got[0], got[1], got[2],
             x, y, z);
}

static void test_known_poses(void **state) {
  tplvm_motion *m = load_hand();
  double pos[3 * H_NJ], rot[9 * H_NJ], rp[3 * H_NJ], rr[9 * H_NJ], end[3], id[9], d[3];
  const double *fr;
  int j;
  (void)state;
  ref_m3eye(id);
  assert_int_equal(tplvm_motion_find_joint(m, "d"), H_D);
  assert_int_equal(tplvm_motion_find_joint(m, "hip"), H_HIP);
  assert_int_equal(tplvm_motion_find_joint(m, "nope"), -1);
  assert_int_equal(tplvm_motion_find_joint(NULL, "d"), -1);
  assert_int_equal(tplvm_motion_find_joint(m, NULL), -1);

  /* frame 0, zero pose: positions are the cumulative offsets, rotations the identity */
  fr = m->motion;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  expect_vec(pos + 3 * H_HIP, 1, 2, 3, 0.0, "zero pose hip");
  expect_vec(pos + 3 * H_A, 2, 2, 3, 0.0, "zero pose a");
  expect_vec(pos + 3 * H_B, 2, 4, 3, 0.0, "zero pose b");
  expect_vec(pos + 3 * H_C, 0, 2.5, 3, 0.0, "zero pose c");
  expect_vec(pos + 3 * H_D, 0, 1.5, 3.25, 0.0, "zero pose d");
  expect_vec(pos + 3 * H_E, 0.5, 1.5, 3.25, 0.0, "zero pose e");
  for (j = 0; j < H_NJ; ++j) assert_true(max_abs_diff(rot + 9 * j, id, 9) == 0.0);
  assert_int_equal(tplvm_fk_end(m, pos, rot, H_B, end), TPLVM_OK);
  expect_vec(end, 2, 4, 4.5, 0.0, "zero pose end of b");
  assert_int_equal(tplvm_fk_end(m, pos, rot, H_E, end), TPLVM_OK);
  expect_vec(end, 0.5, 1.5, 2.5, 0.0, "zero pose end of e");

  /* frame 1: Zrotation 90 at the root turns a's offset (1,0,0) into (0,1,0) */
  fr = m->motion + H_NC;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  expect_vec(pos + 3 * H_HIP, 1, 2, 3, 1e-15, "root Z90 hip");
  expect_vec(pos + 3 * H_A, 1, 3, 3, 1e-15, "root Z90 a");
  expect_vec(pos + 3 * H_B, -1, 3, 3, 1e-15, "root Z90 b");       /* (0,2,0) -> (-2,0,0) */
  expect_vec(pos + 3 * H_C, 0.5, 1, 3, 1e-15, "root Z90 c");      /* (-1,.5,0) -> (-.5,-1,0) */
  for (j = 0; j < H_NJ; ++j) {
    double rz[9];
    ref_rot3(2, 90, rz);
    assert_true(max_abs_diff(rot + 9 * j, rz, 9) < 1e-15);
  }

  /* frame 2: a has Zrotation 90 then Xrotation 90, listed first outermost: E = Rz Rx, so b's
     offset (0,2,0) -> Rx: (0,0,2) -> Rz: (0,0,2); the other order would give (-2,0,0) */
  fr = m->motion + 2 * H_NC;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  expect_vec(pos + 3 * H_A, 2, 2, 3, 1e-15, "a Z90 X90: a");
  expect_vec(pos + 3 * H_B, 2, 2, 5, 1e-15, "a Z90 X90: b");
  assert_int_equal(tplvm_fk_end(m, pos, rot, H_B, end), TPLVM_OK);
  expect_vec(end, 3.5, 2, 5, 1e-15, "a Z90 X90: end of b"); /* (0,0,1.5) -> (0,-1.5,0) -> (1.5,0,0) */

  /* frame 3: position channels add to the offset (root, and d's X and Z position) */
  fr = m->motion + 3 * H_NC;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  expect_vec(pos + 3 * H_HIP, 11, 22, 33, 1e-14, "root position channels");
  expect_vec(pos + 3 * H_C, 10, 22.5, 33, 1e-14, "c");
  expect_vec(pos + 3 * H_D, 11, 23, 33, 1e-14, "d: c's Z90 turns (0.5,-1,0) into (1,0.5,0)");
  expect_vec(pos + 3 * H_E, 11, 23.5, 33, 1e-14, "e");
  assert_int_equal(tplvm_fk_end(m, pos, rot, H_E, end), TPLVM_OK);
  expect_vec(end, 11, 23.5, 32.25, 1e-14, "end of e");

  /* frame 4: general angles, a in Z X Y order and b in X Y Z with the same values: the
     reference agrees, and the reversed composition order (which it must not be) does not */
  fr = m->motion + 4 * H_NC;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  ref_fk(m, fr, rp, rr);
  CHECK_LE(max_abs_diff(pos, rp, 3 * H_NJ), 1e-13, "frame 4 positions");
  CHECK_LE(max_abs_diff(rot, rr, 9 * H_NJ), 1e-14, "frame 4 rotations");
  ref_fk_order(m, fr, rp, rr, 1);
  for (j = 0; j < 3; ++j) d[j] = pos[3 * H_B + j] - rp[3 * H_B + j];
  assert_true(norm3(d) > 0.1);
  for (j = 0; j < 3; ++j) d[j] = pos[3 * H_E + j] - rp[3 * H_E + j];
  assert_true(norm3(d) > 0.1);
  ref_fk(m, fr, rp, rr);
  for (j = 0; j < H_NJ; ++j) {
    double want[3];
    if (!m->joints[j].has_end) {
      assert_int_equal(tplvm_fk_end(m, pos, rot, j, end), TPLVM_ERR_NO_SUCH_JOINT);
      continue;
    }
    ref_m3vec(rr + 9 * j, m->joints[j].end_offset, want);
    want[0] += rp[3 * j]; want[1] += rp[3 * j + 1]; want[2] += rp[3 * j + 2];
    assert_int_equal(tplvm_fk_end(m, pos, rot, j, end), TPLVM_OK);
    CHECK_LE(max_abs_diff(end, want, 3), 1e-13, m->joints[j].name);
  }
  tplvm_motion_destroy(m);
}

/* random angles in [-180, 180) and positions in [-2, 2) */
static void random_frame(const tplvm_motion *m, test_rng *g, double *fr) {
  int j, c;
  for (j = 0; j < m->n_joints; ++j)
    for (c = 0; c < m->joints[j].n_channels; ++c)
      fr[m->joints[j].first_channel + c] = m->joints[j].channel[c] >= TPLVM_CH_XROT
                                               ? 360.0 * test_uniform(g) - 180.0
                                               : 4.0 * test_uniform(g) - 2.0;
}

static int has_position_channel(const tplvm_joint *jt) {
  int c;
  for (c = 0; c < jt->n_channels; ++c)
    if (jt->channel[c] <= TPLVM_CH_ZPOS) return 1;
  return 0;
}

/* bone lengths on one frame; returns the worst relative error; also checks the library
   against the reference, and end-site lengths */
static double check_frame(const tplvm_motion *m, const double *fr, double *pos, double *rot,
                          double *rp, double *rr, double *worst_ref) {
  double worst = 0.0, size = skel_size(m), d[3], e;
  int j, c;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  ref_fk(m, fr, rp, rr);
  e = max_abs_diff(pos, rp, 3 * m->n_joints) / size;
  if (e > *worst_ref) *worst_ref = e;
  e = max_abs_diff(rot, rr, 9 * m->n_joints);
  if (e > *worst_ref) *worst_ref = e;
  for (j = 0; j < m->n_joints; ++j) {
    const tplvm_joint *jt = &m->joints[j];
    double want;
    if (jt->parent >= 0 && !has_position_channel(jt)) {
      for (c = 0; c < 3; ++c) d[c] = pos[3 * j + c] - pos[3 * jt->parent + c];
      want = norm3(jt->offset);
      e = fabs(norm3(d) - want) / (want > 1e-3 ? want : 1e-3);
      if (e > worst) worst = e;
    }
    if (jt->has_end) {
      double end[3];
      assert_int_equal(tplvm_fk_end(m, pos, rot, j, end), TPLVM_OK);
      for (c = 0; c < 3; ++c) d[c] = end[c] - pos[3 * j + c];
      want = norm3(jt->end_offset);
      e = fabs(norm3(d) - want) / (want > 1e-3 ? want : 1e-3);
      if (e > worst) worst = e;
    }
  }
  return worst;
}

static void test_bone_lengths(void **state) {
  tplvm_motion *h = load_hand(), *m = test_load_cmu_bvh("02/02_01");
  double pos[3 * 64], rot[9 * 64], rp[3 * 64], rr[9 * 64], fr[H_NC], worst = 0.0, wref = 0.0;
  test_rng g = {0x1234567u};
  int f, k;
  (void)state;
  for (k = 0; k < 200; ++k) { /* random poses of the hand-made skeleton */
    random_frame(h, &g, fr);
    worst = fmax(worst, check_frame(h, fr, pos, rot, rp, rr, &wref));
  }
  CHECK_LE(worst, 1e-9, "hand-made, random poses: bone lengths");
  CHECK_LE(wref, 1e-12, "hand-made, random poses: against the reference");
  /* joint d has position channels: its distance to c is |o + t| */
  {
    double d[3], o[3];
    int c;
    assert_int_equal(tplvm_fk(h, fr, pos, rot), TPLVM_OK);
    for (c = 0; c < 3; ++c) { d[c] = pos[3 * H_D + c] - pos[3 * H_C + c]; o[c] = h->joints[H_D].offset[c]; }
    o[0] += fr[14];
    o[2] += fr[15];
    CHECK_LE(fabs(norm3(d) - norm3(o)), 1e-12, "d with position channels");
  }
  tplvm_motion_destroy(h);
  if (!m) skip();
  assert_true(m->n_joints <= 64);
  worst = wref = 0.0;
  for (f = 0; f < m->n_frames; ++f)
    worst = fmax(worst, check_frame(m, m->motion + (size_t)f * m->n_channels, pos, rot, rp, rr, &wref));
  CHECK_LE(worst, 1e-9, "CMU 02_01, every frame: bone lengths");
  CHECK_LE(wref, 1e-12, "CMU 02_01, every frame: against the reference");
  printf("  CMU 02_01: %d frames, bone lengths to %.2g, reference FK to %.2g\n", m->n_frames,
         worst, wref);
  tplvm_motion_destroy(m);
}

static double orthonormal_error(const double *r) {
  double rt[9], p[9], id[9], det;
  ref_m3eye(id);
  ref_m3transpose(r, rt);
  ref_m3mul(r, rt, p);
  det = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6]) +
        r[2] * (r[3] * r[7] - r[4] * r[6]);
  return fmax(max_abs_diff(p, id, 9), fabs(det - 1.0));
}

static void test_orthonormal(void **state) {
  tplvm_motion *h = load_hand(), *m = test_load_cmu_bvh("09/09_01");
  double pos[3 * 64], rot[9 * 64], fr[H_NC], worst = 0.0;
  test_rng g = {0xfeedbeefu};
  int f, j, k;
  (void)state;
  for (k = 0; k < 200; ++k) {
    random_frame(h, &g, fr);
    assert_int_equal(tplvm_fk(h, fr, pos, rot), TPLVM_OK);
    for (j = 0; j < H_NJ; ++j) worst = fmax(worst, orthonormal_error(rot + 9 * j));
  }
  CHECK_LE(worst, 1e-13, "hand-made, random poses: |R R^T - I|, |det R - 1|");
  tplvm_motion_destroy(h);
  if (!m) skip();
  worst = 0.0;
  for (f = 0; f < m->n_frames; ++f) {
    assert_int_equal(tplvm_fk(m, m->motion + (size_t)f * m->n_channels, pos, rot), TPLVM_OK);
    for (j = 0; j < m->n_joints; ++j) worst = fmax(worst, orthonormal_error(rot + 9 * j));
  }
  CHECK_LE(worst, 1e-13, "CMU 09_01, every frame: |R R^T - I|, |det R - 1|");
  tplvm_motion_destroy(m);
}

/* ---- an ASF-like skeleton built in memory: axis frames, reversed order ---- */

enum { A_ROOT, A_FEMUR, A_TIBIA, A_FOOT, A_SPINE, A_HEAD, A_HAND, A_PLAIN, A_NJ = 8, A_NC = 20 };

static void axis_of(double z, double y, double x, double *r) { /* Rz(z) Ry(y) Rx(x) */
  double a[9], b[9];
  ref_rot3(2, z, r);
  ref_rot3(1, y, a);
  ref_rot3(0, x, b);
  ref_m3mul(r, a, r);
  ref_m3mul(r, b, r);
}

static void set_joint(tplvm_joint *jt, const char *name, int parent, double ox, double oy,
                      double oz, int rev, int nch, const tplvm_channel *ch, int *first) {
  int c;
  memset(jt, 0, sizeof *jt);
  strcpy(jt->name, name);
  jt->parent = parent;
  jt->offset[0] = ox; jt->offset[1] = oy; jt->offset[2] = oz;
  jt->rot_reversed = rev;
  jt->n_channels = nch;
  for (c = 0; c < nch; ++c) jt->channel[c] = ch[c];
  jt->first_channel = *first;
  *first += nch;
  ref_m3eye(jt->axis);
}

/* The skeleton with frames n_frames of a smooth motion that goes through large angles (the
   femur's rx ramps through 600 degrees). joints and motion come from malloc; ctx as given. */
static tplvm_motion *make_asf_like(const tplvm_context *ctx, int n_frames) {
  static const tplvm_channel root_ch[6] = {TPLVM_CH_XPOS, TPLVM_CH_YPOS, TPLVM_CH_ZPOS,
                                           TPLVM_CH_XROT, TPLVM_CH_YROT, TPLVM_CH_ZROT};
  static const tplvm_channel xyz[3] = {TPLVM_CH_XROT, TPLVM_CH_YROT, TPLVM_CH_ZROT};
  static const tplvm_channel xz[2] = {TPLVM_CH_XROT, TPLVM_CH_ZROT};
  static const tplvm_channel zxy[3] = {TPLVM_CH_ZROT, TPLVM_CH_XROT, TPLVM_CH_YROT};
  static const tplvm_channel yxz[3] = {TPLVM_CH_YROT, TPLVM_CH_XROT, TPLVM_CH_ZROT};
  static const tplvm_channel yx[2] = {TPLVM_CH_YROT, TPLVM_CH_XROT};
  tplvm_motion *m = (tplvm_motion *)calloc(1, sizeof *m);
  tplvm_joint *J = (tplvm_joint *)calloc(A_NJ, sizeof *J);
  int nc = 0, f, c;
  if (ctx) m->ctx = *ctx;
  m->n_joints = A_NJ;
  m->joints = J;
  m->frame_time = 1.0 / 120.0;
  m->length_unit = 1.0;
  set_joint(&J[A_ROOT], "root", -1, 0.1, 0.9, -0.2, 1, 6, root_ch, &nc);
  axis_of(10, -25, 5, J[A_ROOT].axis);
  set_joint(&J[A_FEMUR], "femur", A_ROOT, 0.8, -0.2, 0.1, 1, 3, xyz, &nc);
  axis_of(20, -35, 10, J[A_FEMUR].axis);
  set_joint(&J[A_TIBIA], "tibia", A_FEMUR, 0, -2, 0.3, 1, 1, xyz, &nc);
  axis_of(-15, 0, 40, J[A_TIBIA].axis);
  set_joint(&J[A_FOOT], "foot", A_TIBIA, 0.1, -1.8, 0, 1, 2, xz, &nc);
  axis_of(0, 60, -20, J[A_FOOT].axis);
  J[A_FOOT].has_end = 1;
  J[A_FOOT].end_offset[1] = -0.3;
  J[A_FOOT].end_offset[2] = 0.6;
  set_joint(&J[A_SPINE], "spine", A_ROOT, 0, 0.5, 0, 0, 3, zxy, &nc);
  axis_of(0, 0, 15, J[A_SPINE].axis); /* axis frame, BVH order */
  set_joint(&J[A_HEAD], "head", A_SPINE, 0, 1.2, 0.1, 1, 3, yxz, &nc); /* identity axis, ASF order */
  J[A_HEAD].has_end = 1;
  J[A_HEAD].end_offset[1] = 0.4;
  set_joint(&J[A_HAND], "hand", A_SPINE, 0.9, 0.3, 0, 0, 0, NULL, &nc); /* axis, no dof */
  axis_of(70, 10, 0, J[A_HAND].axis);
  J[A_HAND].has_end = 1;
  J[A_HAND].end_offset[0] = 0.5;
  set_joint(&J[A_PLAIN], "plain", A_SPINE, -0.9, 0.3, 0, 0, 2, yx, &nc); /* plain BVH joint */
  J[A_PLAIN].has_end = 1;
  J[A_PLAIN].end_offset[0] = -0.5;
  assert_int_equal(nc, A_NC);
  m->n_channels = nc;
  m->n_frames = n_frames;
  m->motion = (double *)malloc(((size_t)n_frames * nc + 1) * sizeof(double));
  for (f = 0; f < n_frames; ++f) {
    double *fr = m->motion + (size_t)f * nc, t = (double)f / (n_frames > 1 ? n_frames - 1 : 1);
    fr[0] = 3.0 * sin(2.0 * FK_PI * t);
    fr[1] = 0.1 * cos(6.0 * FK_PI * t);
    fr[2] = 5.0 * t;
    fr[3] = 30.0 * sin(2.0 * FK_PI * t);
    fr[4] = -170.0 + 340.0 * t; /* root turns around */
    fr[5] = 20.0 * cos(4.0 * FK_PI * t);
    fr[6] = -200.0 + 600.0 * t; /* femur rx: through 600 degrees */
    fr[7] = 25.0 * sin(2.0 * FK_PI * t);
    fr[8] = 15.0 * cos(2.0 * FK_PI * t);
    fr[9] = 160.0 * sin(FK_PI * t); /* tibia */
    for (c = 10; c < nc; ++c) fr[c] = (40.0 + 7.0 * c) * sin(2.0 * FK_PI * t * (1 + c % 3) + 0.3 * c);
  }
  return m;
}

static void free_hand_made(tplvm_motion *m) {
  free(m->joints);
  free(m->motion);
  free(m);
}

/* central differences of the positions of sel against the analytic Jacobian */
static double jacobian_error(const tplvm_motion *m, const double *frame, int n_sel,
                             const int *sel) {
  int nc = m->n_channels, nj = m->n_joints, k, s, c;
  size_t ldj = (size_t)nc + 3;
  double *jac = (double *)malloc(3 * (size_t)n_sel * ldj * sizeof(double));
  double *pos = (double *)malloc(3 * (size_t)nj * sizeof(double));
  double *rot = (double *)malloc(9 * (size_t)nj * sizeof(double));
  double *pp = (double *)malloc(3 * (size_t)nj * sizeof(double));
  double *pm = (double *)malloc(3 * (size_t)nj * sizeof(double));
  double *fr = (double *)malloc((size_t)nc * sizeof(double));
  double worst = 0.0, jmax = 0.0;
  for (k = 0; k < 3 * n_sel * (int)ldj; ++k) jac[k] = -777.0;
  memcpy(fr, frame, (size_t)nc * sizeof(double));
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_OK);
  assert_int_equal(tplvm_fk_jacobian(m, fr, pos, rot, n_sel, sel, jac, ldj), TPLVM_OK);
  for (s = 0; s < 3 * n_sel; ++s) {
    for (k = 0; k < nc; ++k) jmax = fmax(jmax, fabs(jac[s * ldj + k]));
    for (k = nc; k < (int)ldj; ++k) assert_true(jac[s * ldj + k] == -777.0); /* padding kept */
  }
  for (k = 0; k < nc; ++k) {
    double h = 1e-3, v = fr[k];
    fr[k] = v + h;
    assert_int_equal(tplvm_fk(m, fr, pp, rot), TPLVM_OK);
    fr[k] = v - h;
    assert_int_equal(tplvm_fk(m, fr, pm, rot), TPLVM_OK);
    fr[k] = v;
    for (s = 0; s < n_sel; ++s)
      for (c = 0; c < 3; ++c) {
        double fd = (pp[3 * sel[s] + c] - pm[3 * sel[s] + c]) / (2.0 * h);
        double e = fabs(fd - jac[(size_t)(3 * s + c) * ldj + k]);
        if (!(e <= worst)) worst = e;
      }
  }
  free(jac); free(pos); free(rot); free(pp); free(pm); free(fr);
  assert_true(jmax > 0.0);
  return worst / jmax;
}

static void test_jacobian(void **state) {
  tplvm_motion *h = load_hand(), *a = make_asf_like(NULL, 40), *m = test_load_cmu_bvh("07/07_01");
  int all[A_NJ], k, f;
  double fr[A_NC], worst = 0.0;
  test_rng g = {0xabcdefu};
  (void)state;
  for (k = 0; k < A_NJ; ++k) all[k] = A_NJ - 1 - k; /* every joint, in reverse order */
  for (k = 0; k < 10; ++k) {
    random_frame(h, &g, fr);
    worst = fmax(worst, jacobian_error(h, fr, H_NJ, all + (A_NJ - H_NJ)));
    random_frame(a, &g, fr);
    worst = fmax(worst, jacobian_error(a, fr, A_NJ, all));
  }
  for (f = 0; f < a->n_frames; f += 7) worst = fmax(worst, jacobian_error(a, a->motion + f * A_NC, A_NJ, all));
  { /* one joint at a time: rows of sel[0] first, each row the same as in the full call */
    int one = A_FOOT;
    worst = fmax(worst, jacobian_error(a, a->motion + 5 * A_NC, 1, &one));
  }
  CHECK_LE(worst, 1e-6, "hand-made and ASF-like: central differences vs analytic");
  printf("  Jacobian vs central differences: hand-made and ASF-like %.2g", worst);
  tplvm_motion_destroy(h);
  free_hand_made(a);
  if (!m) {
    printf("\n");
    skip();
  }
  {
    const char *names[] = {"hip", "lHand", "rFoot", "head", "rThumb2", "lShin"};
    int sel[6];
    double w = 0.0;
    for (k = 0; k < 6; ++k) {
      sel[k] = tplvm_motion_find_joint(m, names[k]);
      assert_true(sel[k] >= 0);
    }
    for (k = 0; k < 8; ++k) {
      f = 1 + (int)(test_uniform(&g) * (m->n_frames - 1));
      w = fmax(w, jacobian_error(m, m->motion + (size_t)f * m->n_channels, 6, sel));
    }
    CHECK_LE(w, 1e-6, "CMU 07_01, random frames: central differences vs analytic");
    printf(", CMU 07_01 %.2g", w);
  }
  tplvm_motion_destroy(m);
  printf(" (relative to the largest entry)\n");
}

/* ---- tplvm_motion_to_bvh ---- */

static void compare_fk(const tplvm_motion *a, const tplvm_motion *b, double *wpos, double *wrot) {
  double pa[3 * A_NJ], ra[9 * A_NJ], pb[3 * A_NJ], rb[9 * A_NJ], ea[3], eb[3], size = skel_size(a);
  int f, j;
  assert_int_equal(a->n_frames, b->n_frames);
  assert_int_equal(a->n_joints, b->n_joints);
  for (f = 0; f < a->n_frames; ++f) {
    assert_int_equal(tplvm_fk(a, a->motion + (size_t)f * a->n_channels, pa, ra), TPLVM_OK);
    assert_int_equal(tplvm_fk(b, b->motion + (size_t)f * b->n_channels, pb, rb), TPLVM_OK);
    *wpos = fmax(*wpos, max_abs_diff(pa, pb, 3 * a->n_joints) / size);
    *wrot = fmax(*wrot, max_abs_diff(ra, rb, 9 * a->n_joints));
    for (j = 0; j < a->n_joints; ++j)
      if (a->joints[j].has_end) {
        assert_int_equal(tplvm_fk_end(a, pa, ra, j, ea), TPLVM_OK);
        assert_int_equal(tplvm_fk_end(b, pb, rb, j, eb), TPLVM_OK);
        *wpos = fmax(*wpos, max_abs_diff(ea, eb, 3) / size);
      }
  }
}

static void test_to_bvh(void **state) {
  tplvm_motion *a = make_asf_like(NULL, 201), *b = NULL, *c = NULL;
  double wpos = 0.0, wrot = 0.0, jump = 0.0, big = 0.0;
  size_t sz;
  char *text;
  int j, k, f;
  (void)state;
  { /* the in-memory motion agrees with the reference FK (so the comparison means something) */
    double p[3 * A_NJ], r[9 * A_NJ], rp[3 * A_NJ], rr[9 * A_NJ];
    for (f = 0; f < a->n_frames; f += 10) {
      assert_int_equal(tplvm_fk(a, a->motion + f * A_NC, p, r), TPLVM_OK);
      ref_fk(a, a->motion + f * A_NC, rp, rr);
      CHECK_LE(max_abs_diff(p, rp, 3 * A_NJ) + max_abs_diff(r, rr, 9 * A_NJ), 1e-12, "ASF-like vs reference");
    }
  }
  assert_int_equal(tplvm_bvh_save(a, TPLVM_BVH_PORTABLE, NULL, 0, &sz), TPLVM_ERR_NOT_BVH_READY);
  assert_int_equal(tplvm_motion_to_bvh(&a->ctx, a, TPLVM_UNIT_KEEP, &b), TPLVM_OK);
  /* layout: position channels as they were, then Z Y X; plain joints untouched */
  {
    static const int want_n[A_NJ] = {6, 3, 3, 3, 3, 3, 0, 2};
    int first = 0;
    assert_int_equal(b->n_joints, A_NJ);
    for (j = 0; j < A_NJ; ++j) {
      const tplvm_joint *s = &a->joints[j], *d = &b->joints[j];
      double id[9];
      ref_m3eye(id);
      assert_string_equal(d->name, s->name);
      assert_int_equal(d->parent, s->parent);
      assert_memory_equal(d->offset, s->offset, sizeof d->offset);
      assert_int_equal(d->has_end, s->has_end);
      assert_int_equal(d->n_channels, want_n[j]);
      assert_int_equal(d->first_channel, first);
      assert_int_equal(d->rot_reversed, 0);
      assert_true(max_abs_diff(d->axis, id, 9) == 0.0);
      first += d->n_channels;
      if (j == A_PLAIN) {
        assert_int_equal(d->channel[0], TPLVM_CH_YROT);
        assert_int_equal(d->channel[1], TPLVM_CH_XROT);
      } else if (d->n_channels >= 3) {
        k = d->n_channels - 3;
        assert_int_equal(d->channel[k], TPLVM_CH_ZROT);
        assert_int_equal(d->channel[k + 1], TPLVM_CH_YROT);
        assert_int_equal(d->channel[k + 2], TPLVM_CH_XROT);
      }
    }
    assert_int_equal(b->n_channels, first);
    assert_int_equal(b->joints[A_ROOT].channel[0], TPLVM_CH_XPOS);
    assert_int_equal(b->joints[A_ROOT].channel[2], TPLVM_CH_ZPOS);
  }
  compare_fk(a, b, &wpos, &wrot);
  CHECK_LE(wpos, 1e-9, "to_bvh: world positions, every frame");
  CHECK_LE(wrot, 1e-9, "to_bvh: world rotations, every frame");
  /* continuous angles although the motion goes through large ones */
  for (j = 0; j < A_NJ; ++j) {
    const tplvm_joint *d = &b->joints[j];
    for (k = 0; k < d->n_channels; ++k) {
      int ch = d->first_channel + k;
      if (d->channel[k] < TPLVM_CH_XROT) continue;
      for (f = 0; f < b->n_frames; ++f) {
        big = fmax(big, fabs(b->motion[f * b->n_channels + ch]));
        if (f) jump = fmax(jump, fabs(b->motion[f * b->n_channels + ch] - b->motion[(f - 1) * b->n_channels + ch]));
      }
    }
  }
  CHECK_LE(jump, 180.0, "to_bvh: largest angle change between frames");
  assert_true(big > 200.0); /* the ramp went past 180: unwrapped, not folded back */
  printf("  to_bvh: poses to %.2g, largest step %.3g degrees, largest angle %.4g\n",
         fmax(wpos, wrot), jump, big);
  /* the converted motion is writable and reads back to the same poses */
  assert_int_equal(tplvm_bvh_save(b, TPLVM_BVH_PORTABLE, NULL, 0, &sz), TPLVM_OK);
  text = (char *)malloc(sz);
  assert_int_equal(tplvm_bvh_save(b, TPLVM_BVH_PORTABLE, text, sz, &sz), TPLVM_OK);
  assert_null(ref_bvh_importer_rules(text, sz)); /* joints with 0 or 2 dof padded to three */
  assert_int_equal(tplvm_bvh_load(NULL, text, sz, &c, NULL), TPLVM_OK);
  wpos = wrot = 0.0;
  compare_fk(a, c, &wpos, &wrot);
  CHECK_LE(wpos + wrot, 1e-9, "to_bvh, written and read back");
  free(text);
  tplvm_motion_destroy(c);
  c = NULL;
  /* lengths in metres and centimetres: the same poses scaled, angles untouched */
  {
    double pa[3 * A_NJ], ra[9 * A_NJ], pm[3 * A_NJ], rm[9 * A_NJ], werr = 0.0;
    tplvm_motion *mm = NULL, *cm = NULL;
    int u;
    a->metres_per_unit = 0.0254 / 0.45; /* CMU's :units length 0.45 */
    for (u = 0; u < 2; ++u) {
      double s = u ? 100.0 * a->metres_per_unit : a->metres_per_unit;
      tplvm_motion **dst = u ? &cm : &mm;
      assert_int_equal(tplvm_motion_to_bvh(&a->ctx, a, u ? TPLVM_UNIT_CENTIMETRES : TPLVM_UNIT_METRES, dst), TPLVM_OK);
      assert_true((*dst)->length_unit == 1.0 && (*dst)->metres_per_unit == (u ? 0.01 : 1.0));
      for (f = 0; f < a->n_frames; f += 7) {
        assert_int_equal(tplvm_fk(a, a->motion + (size_t)f * A_NC, pa, ra), TPLVM_OK);
        assert_int_equal(tplvm_fk(*dst, (*dst)->motion + (size_t)f * (*dst)->n_channels, pm, rm), TPLVM_OK);
        for (k = 0; k < 3 * A_NJ; ++k) werr = fmax(werr, fabs(pa[k] * s - pm[k]) / (skel_size(a) * s));
        for (k = 0; k < 9 * A_NJ; ++k) werr = fmax(werr, fabs(ra[k] - rm[k]));
      }
    }
    CHECK_LE(werr, 1e-9, "to_bvh in metres and centimetres: scaled poses");
    assert_int_equal(tplvm_motion_to_bvh(&a->ctx, a, (tplvm_length_unit)7, &c), TPLVM_ERR_INVALID_ENUM);
    a->metres_per_unit = 0.0;
    assert_int_equal(tplvm_motion_to_bvh(&a->ctx, a, TPLVM_UNIT_METRES, &c), TPLVM_ERR_UNKNOWN_UNIT);
    assert_null(c);
    tplvm_motion_destroy(mm);
    tplvm_motion_destroy(cm);
  }
  /* a BVH motion converts to itself */
  tplvm_motion_destroy(b);
  {
    tplvm_motion *h = load_hand();
    assert_int_equal(tplvm_motion_to_bvh(&h->ctx, h, TPLVM_UNIT_KEEP, &c), TPLVM_OK);
    assert_int_equal(c->n_channels, h->n_channels);
    assert_memory_equal(c->joints, h->joints, sizeof(tplvm_joint) * H_NJ);
    assert_memory_equal(c->motion, h->motion, sizeof(double) * H_NC * h->n_frames);
    tplvm_motion_destroy(c);
    tplvm_motion_destroy(h);
  }
  free_hand_made(a);
}

/* Conversion at and near gimbal lock of Z Y X (middle angle +-90): a joint in ASF order
   with identity axis has E = Rz Ry Rx, so its converted angles are exactly the degenerate
   case. Exactly at the lock any split of the outer angles is right; a hair away from it the
   rotation is still well defined and must come back to rounding. */
static void test_to_bvh_gimbal(void **state) {
  static const tplvm_channel root_ch[6] = {TPLVM_CH_XPOS, TPLVM_CH_YPOS, TPLVM_CH_ZPOS,
                                           TPLVM_CH_XROT, TPLVM_CH_YROT, TPLVM_CH_ZROT};
  static const double away[] = {0, 1e-7, 1e-6, 1e-5, 5e-5, 8e-5, 1e-4, 1e-3, 1e-2};
  const int nf = 2 * (int)(sizeof away / sizeof away[0]);
  tplvm_motion *a = (tplvm_motion *)calloc(1, sizeof *a), *b = NULL;
  tplvm_joint *J = (tplvm_joint *)calloc(3, sizeof *J);
  double pa[9], ra[27], pb[9], rb[27], worst_at = 0.0, worst_near = 0.0, wf = 0.0;
  int nc = 0, f, c, wi = 0;
  (void)state;
  a->joints = J;
  a->n_joints = 3;
  a->frame_time = 0.01;
  set_joint(&J[0], "root", -1, 0, 1, 0, 1, 6, root_ch, &nc);
  set_joint(&J[1], "arm", 0, 1, 0.5, 0.2, 1, 3, root_ch + 3, &nc);
  set_joint(&J[2], "hand", 1, 0.3, -0.6, 0.9, 0, 0, NULL, &nc);
  J[2].has_end = 1;
  J[2].end_offset[2] = 0.4;
  a->n_channels = nc;
  a->n_frames = nf;
  a->motion = (double *)calloc((size_t)nf * nc, sizeof(double));
  for (f = 0; f < nf; ++f) { /* x, y, z channels: E = Rz(z) Ry(y) Rx(x) */
    double y = (f % 2 ? -1.0 : 1.0) * (90.0 - away[f / 2]);
    double *fr = a->motion + f * nc;
    fr[0] = 0.1 * f; fr[1] = 0.2; fr[2] = -0.05 * f;
    fr[3] = 30.0; fr[4] = y; fr[5] = -50.0;
    fr[6] = -20.0; fr[7] = -y; fr[8] = 70.0;
  }
  assert_int_equal(tplvm_motion_to_bvh(&a->ctx, a, TPLVM_UNIT_KEEP, &b), TPLVM_OK);
  for (f = 0; f < nf; ++f) {
    double e;
    assert_int_equal(tplvm_fk(a, a->motion + f * nc, pa, ra), TPLVM_OK);
    assert_int_equal(tplvm_fk(b, b->motion + f * b->n_channels, pb, rb), TPLVM_OK);
    e = fmax(max_abs_diff(pa, pb, 9), max_abs_diff(ra, rb, 27));
    if (away[f / 2] == 0.0) worst_at = fmax(worst_at, e);
    else if (e > worst_near) { worst_near = e; wf = a->motion[f * nc + 4]; wi = f; }
  }
  if (worst_near > 1e-9) {
    printf("  to_bvh near gimbal lock: root x y z = 30 %.10g -50 gives |pose - converted| = %.3g;"
           " converted root z y x:", wf, worst_near);
    for (c = 3; c < 6; ++c) printf(" %.10g", b->motion[wi * b->n_channels + c]);
    printf("\n");
    fflush(stdout);
  }
  tplvm_motion_destroy(b);
  free_hand_made(a);
  CHECK_LE(worst_at, 1e-12, "to_bvh exactly at gimbal lock: world poses");
  CHECK_LE(worst_near, 1e-9, "to_bvh within 1e-2 degrees of gimbal lock: world poses");
}

/* ---- errors ---- */

static void test_errors(void **state) {
  tplvm_motion *m = load_hand(), *a, *out, bad;
  double fr[H_NC], pos[3 * H_NJ], rot[9 * H_NJ], jac[3 * 2 * H_NC], end[3];
  double spos[3 * H_NJ], srot[9 * H_NJ], sjac[3 * 2 * H_NC];
  int sel[2] = {H_B, H_E}, k;
  test_alloc al;
  (void)state;
  memcpy(fr, m->motion + 4 * H_NC, sizeof fr);
  for (k = 0; k < 3 * H_NJ; ++k) spos[k] = pos[k] = -1234.5;
  for (k = 0; k < 9 * H_NJ; ++k) srot[k] = rot[k] = -1234.5;
  for (k = 0; k < 6 * H_NC; ++k) sjac[k] = jac[k] = -1234.5;
  /* tplvm_fk */
  assert_int_equal(tplvm_fk(NULL, fr, pos, rot), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_fk(m, NULL, pos, rot), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_fk(m, fr, NULL, rot), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_fk(m, fr, pos, NULL), TPLVM_ERR_NULL_ARGUMENT);
  bad = *m;
  bad.joints = NULL;
  assert_int_equal(tplvm_fk(&bad, fr, pos, rot), TPLVM_ERR_NULL_ARGUMENT);
  fr[7] = NAN;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_ERR_NOT_FINITE);
  fr[7] = INFINITY;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_ERR_NOT_FINITE);
  fr[7] = 40.0;
  fr[H_NC - 1] = -INFINITY;
  assert_int_equal(tplvm_fk(m, fr, pos, rot), TPLVM_ERR_NOT_FINITE);
  fr[H_NC - 1] = -140.0;
  assert_memory_equal(pos, spos, sizeof pos);
  assert_memory_equal(rot, srot, sizeof rot);
  /* tplvm_fk_end */
  {
    double p2[3 * H_NJ], r2[9 * H_NJ];
    assert_int_equal(tplvm_fk(m, fr, p2, r2), TPLVM_OK);
    end[0] = end[1] = end[2] = -99.0;
    assert_int_equal(tplvm_fk_end(m, p2, r2, -1, end), TPLVM_ERR_NO_SUCH_JOINT);
    assert_int_equal(tplvm_fk_end(m, p2, r2, H_NJ, end), TPLVM_ERR_NO_SUCH_JOINT);
    assert_int_equal(tplvm_fk_end(m, p2, r2, H_A, end), TPLVM_ERR_NO_SUCH_JOINT); /* no end site */
    assert_int_equal(tplvm_fk_end(NULL, p2, r2, H_B, end), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_end(m, NULL, r2, H_B, end), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_end(m, p2, NULL, H_B, end), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_end(m, p2, r2, H_B, NULL), TPLVM_ERR_NULL_ARGUMENT);
    assert_true(end[0] == -99.0 && end[1] == -99.0 && end[2] == -99.0);
    /* tplvm_fk_jacobian */
    assert_int_equal(tplvm_fk_jacobian(NULL, fr, p2, r2, 2, sel, jac, H_NC), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_jacobian(m, NULL, p2, r2, 2, sel, jac, H_NC), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_jacobian(m, fr, NULL, r2, 2, sel, jac, H_NC), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, NULL, 2, sel, jac, H_NC), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 2, NULL, jac, H_NC), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 2, sel, NULL, H_NC), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 0, sel, jac, H_NC), TPLVM_ERR_INVALID_SIZE);
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 2, sel, jac, H_NC - 1), TPLVM_ERR_INVALID_STRIDE);
    sel[1] = H_NJ;
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 2, sel, jac, H_NC), TPLVM_ERR_NO_SUCH_JOINT);
    sel[1] = -1;
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 2, sel, jac, H_NC), TPLVM_ERR_NO_SUCH_JOINT);
    assert_memory_equal(jac, sjac, sizeof jac); /* not even sel[0]'s rows were written */
    sel[1] = H_E;
    assert_int_equal(tplvm_fk_jacobian(m, fr, p2, r2, 2, sel, jac, H_NC), TPLVM_OK);
  }
  /* tplvm_motion_to_bvh */
  out = (tplvm_motion *)(void *)&bad; /* sentinel */
  assert_int_equal(tplvm_motion_to_bvh(NULL, NULL, TPLVM_UNIT_KEEP, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_motion_to_bvh(&m->ctx, m, TPLVM_UNIT_KEEP, NULL), TPLVM_ERR_NULL_ARGUMENT);
  bad = *m;
  bad.motion = NULL;
  assert_int_equal(tplvm_motion_to_bvh(&bad.ctx, &bad, TPLVM_UNIT_KEEP, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_true(out == (tplvm_motion *)(void *)&bad);
  tplvm_motion_destroy(m);
  /* allocator failures: every allocation in turn, no leak, *out untouched */
  for (k = 1; k < 20; ++k) {
    tplvm_context c = test_context(&al, TPLVM_BACKEND_DEFAULT);
    tplvm_result r;
    a = make_asf_like(&c, 12);
    al.fail_at = k;
    out = (tplvm_motion *)(void *)&bad;
    r = tplvm_motion_to_bvh(&a->ctx, a, TPLVM_UNIT_KEEP, &out);
    if (r == TPLVM_OK) {
      double wpos = 0.0, wrot = 0.0;
      assert_true(k > 1);
      compare_fk(a, out, &wpos, &wrot);
      CHECK_LE(wpos + wrot, 1e-9, "to_bvh with the counting allocator");
      tplvm_motion_destroy(out);
      assert_int_equal(al.live, 0);
      free_hand_made(a);
      break;
    }
    assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
    assert_true(out == (tplvm_motion *)(void *)&bad);
    assert_int_equal(al.live, 0);
    free_hand_made(a);
  }
  assert_true(k < 20);
}

/* The procedural skeleton exported as BVH (examples/gait.h) against the generator's own
   forward kinematics (a second, independent implementation with its own sign conventions):
   every joint of every frame of a walk and a run, the root translation aside. */
static void test_gait_bvh(void **state) {
  static const char *names[GAIT_JOINTS] = {
      "Hips", "Spine", "Neck", "Head", "LeftHip", "LeftKnee", "LeftAnkle", "LeftHeel", "LeftToe",
      "*LeftToe", "LeftShoulder", "LeftElbow", "*LeftElbow", "RightHip", "RightKnee",
      "RightAnkle", "RightHeel", "RightToe", "*RightToe", "RightShoulder", "RightElbow",
      "*RightElbow"};
  enum { NF = 90 };
  static double ch[NF * GAIT_CHANNELS];
  double worst = 0.0;
  int a, f, j, c;
  (void)state;
  for (a = 0; a < 2; ++a) {
    gait_style st;
    gait_params gp;
    tplvm_motion *m;
    size_t len;
    char *txt;
    gait_default_style(a ? GAIT_RUN : GAIT_WALK, a ? 3.2 : 1.3, &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30; gp.frames = NF; gp.seed = 5 + a; gp.noise = 1.0; gp.phase0 = 0.4;
    assert_int_equal(gait_generate(&st, &gp, ch, NULL, NULL, NULL), 0);
    len = gait_to_bvh(ch, NF, 30.0, NULL, 0);
    txt = (char *)malloc(len + 1);
    assert_non_null(txt);
    assert_int_equal(gait_to_bvh(ch, NF, 30.0, txt, len + 1), len);
    assert_int_equal(tplvm_bvh_load(NULL, txt, len, &m, NULL), TPLVM_OK);
    free(txt);
    assert_int_equal(m->n_channels, GAIT_BVH_CHANNELS);
    for (f = 0; f < NF; ++f) {
      double xyz[3 * GAIT_JOINTS], pos[3 * 64], rot[9 * 64];
      assert_int_equal(tplvm_fk(m, m->motion + (size_t)f * m->n_channels, pos, rot), TPLVM_OK);
      gait_joint_positions(ch + (size_t)f * GAIT_CHANNELS, xyz);
      for (j = 0; j < GAIT_JOINTS; ++j) {
        double p[3];
        int jj = tplvm_motion_find_joint(m, names[j][0] == '*' ? names[j] + 1 : names[j]);
        assert_true(jj >= 0);
        if (names[j][0] == '*') assert_int_equal(tplvm_fk_end(m, pos, rot, jj, p), TPLVM_OK);
        else memcpy(p, pos + 3 * jj, sizeof p);
        for (c = 0; c < 2; ++c) p[c] -= pos[c]; /* the generator keeps the root at x = y = 0 */
        for (c = 0; c < 3; ++c) worst = fmax(worst, fabs(p[c] - xyz[3 * j + c]));
      }
    }
    tplvm_motion_destroy(m);
  }
  printf("  gait BVH export vs the generator's FK: largest joint distance %.2g m (channels printed"
         " with 9 digits)\n", worst);
  CHECK_LE(worst, 1e-6, "gait BVH export");
}

int tplvm_test_fk(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_known_poses),
    cmocka_unit_test(test_bone_lengths),
    cmocka_unit_test(test_orthonormal),
    cmocka_unit_test(test_jacobian),
    cmocka_unit_test(test_to_bvh),
    cmocka_unit_test(test_to_bvh_gimbal),
    cmocka_unit_test(test_errors),
    cmocka_unit_test(test_gait_bvh),
  };
  return cmocka_run_group_tests_name("fk", tests, NULL, NULL);
}
