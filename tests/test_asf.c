/* Acclaim ASF/AMC reader: the CMU files in the data folder (when present) against the frame
   counts their README gives and against Lawrence's preprocessed 35_01 rows, a hand-made
   skeleton and motion checked field by field (axis frames, radians, limits, depth-first order,
   end sites, forward kinematics), malformed inputs with their line numbers, every truncation,
   NULL arguments, bounded memory and allocator failures. */
#include "common.h"

static const char *ASF =
    "# tiny skeleton\n"                      /*  1 */
    ":version 1.10\n"
    ":name tiny\n"
    ":units\n"
    "  mass 1.0\n"                           /*  5 */
    "  length 0.5\n"
    "  angle deg\n"
    ":documentation\n"
    "  free text, even begin and end\n"
    ":root\n"                                /* 10 */
    "   order RX RY RZ TX TY TZ\n"
    "   axis XYZ\n"
    "   position 1 2 3\n"
    "   orientation 0 90 0\n"
    ":bonedata\n"                            /* 15 */
    "  begin\n"
    "    id 1\n"
    "    name hip\n"
    "    direction 1 0 0\n"
    "    length 2\n"                         /* 20 */
    "    axis 0 0 0 XYZ\n"
    "  end\n"
    "  begin\n"
    "    id 2\n"
    "    name thigh\n"                       /* 25 */
    "    direction 0 -1 0\n"
    "    length 4\n"
    "    axis 0 0 90 XYZ\n"
    "    dof rx rz\n"
    "    limits (-90 10)\n"                  /* 30 */
    "           (-45.5 45)\n"
    "  end\n"
    "  begin\n"
    "    name shin\n"
    "    direction 0 0 1\n"                  /* 35 */
    "    length 3\n"
    "    axis 90 0 90 XYZ\n"
    "    dof ry\n"
    "    limits (-inf inf)\n"
    "  end\n"                                /* 40 */
    "  begin\n"
    "    id 4\n"
    "    name arm\n"
    "    direction 0 1 0\n"
    "    length 1\n"                         /* 45 */
    "    axis 90 0 90 ZYX\n"
    "    dof rz ry rx tx\n"
    "    limits (-10 10) (-20 20)\n"
    "           (-30 30) (-0.5 0.5)\n"
    "  end\n"                                /* 50 */
    ":hierarchy\n"
    "  begin\n"
    "    root arm hip\n"
    "    hip thigh\n"
    "    thigh shin\n"                       /* 55 */
    "  end\n";                               /* the end of the input: line 57 */

static const char *AMC =
    "#!OML:ASF tiny.asf\n"                   /*  1 */
    ":FULLY-SPECIFIED\n"
    ":DEGREES\n"
    "1\n"
    "root 1 2 3 4 5 6\n"                     /*  5 */
    "thigh 7 8\n"
    "arm 9 10 11 12\n"
    "shin 13\n"
    "2\n"
    "shin -13\n"                             /* 10 */
    "hip\n"
    "arm -9 -10 -11 -12\n"
    "root -1 -2 -3 -4 -5 -6\n"
    "thigh -7 -8\n";                         /* the end of the input: line 15 */

/* text with the first occurrence of what replaced by with (to_end: and all that follows) */
static char *replaced(const char *text, const char *what, const char *with, int to_end) {
  const char *p = strstr(text, what);
  size_t pre, n;
  char *s;
  if (!p) fail_msg("'%s' not in the text", what);
  pre = (size_t)(p - text);
  n = pre + strlen(with) + (to_end ? 0 : strlen(p + strlen(what))) + 1;
  s = (char *)malloc(n);
  memcpy(s, text, pre);
  strcpy(s + pre, with);
  if (!to_end) strcat(s, p + strlen(what));
  return s;
}

static char *crlf(const char *text, size_t *len) {
  size_t n = strlen(text), i, m = 0;
  char *s = (char *)malloc(2 * n + 1);
  for (i = 0; i < n; ++i) {
    if (text[i] == '\n') s[m++] = '\r';
    s[m++] = text[i];
  }
  *len = m;
  return s;
}

static tplvm_motion *parse_skeleton(const char *text) {
  tplvm_motion *s = NULL;
  tplvm_parse_info e;
  if (tplvm_asf_load(NULL, text, strlen(text), &s, &e) != TPLVM_OK)
    fail_msg("asf: line %d: %s", e.line, e.what);
  return s;
}

static void check_matrix(const double *got, const double *want, double tol, const char *what) {
  int i;
  for (i = 0; i < 9; ++i)
    if (!(fabs(got[i] - want[i]) <= tol))
      fail_msg("%s: entry %d is %.17g, expected %.17g", what, i, got[i], want[i]);
}

static void test_asf_small(void **state) {
  static const double ry90[9] = {0, 0, 1, 0, 1, 0, -1, 0, 0};       /* root: orientation 0 90 0 */
  static const double rz90[9] = {0, -1, 0, 1, 0, 0, 0, 0, 1};       /* axis 0 0 90 XYZ */
  static const double rz_rx[9] = {0, 0, 1, 1, 0, 0, 0, 1, 0};       /* 90 0 90 XYZ: Rz Rx */
  static const double rx_rz[9] = {0, -1, 0, 0, 0, -1, 1, 0, 0};     /* 90 0 90 ZYX: Rx Rz */
  static const double id[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  tplvm_motion *s = NULL;
  tplvm_parse_info e;
  const tplvm_joint *J;
  (void)state;
  e.line = -1;
  assert_int_equal(tplvm_asf_load(NULL, ASF, strlen(ASF), &s, &e), TPLVM_OK);
  assert_int_equal(e.line, 0);
  assert_int_equal(s->n_joints, 5);
  assert_int_equal(s->n_channels, 13);
  assert_int_equal(s->n_frames, 0);
  assert_non_null(s->motion);
  assert_true(s->length_unit == 0.5);
  assert_true(fabs(s->frame_time - 1.0 / 120.0) < 1e-15);
  J = s->joints;
  /* depth first, children in :hierarchy order (arm before hip although listed after it) */
  assert_string_equal(J[0].name, "root");
  assert_string_equal(J[1].name, "arm");
  assert_string_equal(J[2].name, "hip");
  assert_string_equal(J[3].name, "thigh");
  assert_string_equal(J[4].name, "shin");
  assert_int_equal(J[0].parent, -1);
  assert_int_equal(J[1].parent, 0);
  assert_int_equal(J[2].parent, 0);
  assert_int_equal(J[3].parent, 2);
  assert_int_equal(J[4].parent, 3);
  assert_int_equal(tplvm_motion_find_joint(s, "shin"), 4);
  /* root: channels in `order` order, offset = position, C from orientation */
  assert_int_equal(J[0].n_channels, 6);
  assert_int_equal(J[0].channel[0], TPLVM_CH_XROT);
  assert_int_equal(J[0].channel[2], TPLVM_CH_ZROT);
  assert_int_equal(J[0].channel[3], TPLVM_CH_XPOS);
  assert_int_equal(J[0].channel[5], TPLVM_CH_ZPOS);
  assert_true(J[0].offset[0] == 1 && J[0].offset[1] == 2 && J[0].offset[2] == 3);
  check_matrix(J[0].axis, ry90, 0.0, "root axis");
  assert_int_equal(J[0].has_end, 0);
  /* arm: child of the root, so at the root (offset 0); a leaf: its tip is the end site */
  assert_int_equal(J[1].first_channel, 6);
  assert_int_equal(J[1].n_channels, 4);
  assert_int_equal(J[1].channel[0], TPLVM_CH_ZROT);
  assert_int_equal(J[1].channel[1], TPLVM_CH_YROT);
  assert_int_equal(J[1].channel[2], TPLVM_CH_XROT);
  assert_int_equal(J[1].channel[3], TPLVM_CH_XPOS);
  assert_true(J[1].offset[0] == 0 && J[1].offset[1] == 0 && J[1].offset[2] == 0);
  assert_int_equal(J[1].has_end, 1);
  assert_true(J[1].end_offset[0] == 0 && J[1].end_offset[1] == 1 && J[1].end_offset[2] == 0);
  check_matrix(J[1].axis, rx_rz, 0.0, "arm axis (ZYX)");
  assert_true(J[1].limits[0][0] == -10 && J[1].limits[0][1] == 10);
  assert_true(J[1].limits[2][0] == -30 && J[1].limits[2][1] == 30);
  assert_true(J[1].limits[3][0] == -0.5 && J[1].limits[3][1] == 0.5);
  /* hip: no dof, not a leaf */
  assert_int_equal(J[2].n_channels, 0);
  assert_int_equal(J[2].first_channel, 10);
  assert_int_equal(J[2].has_end, 0);
  check_matrix(J[2].axis, id, 0.0, "hip axis");
  /* thigh: offset = hip's direction x length */
  assert_int_equal(J[3].first_channel, 10);
  assert_int_equal(J[3].n_channels, 2);
  assert_int_equal(J[3].channel[0], TPLVM_CH_XROT);
  assert_int_equal(J[3].channel[1], TPLVM_CH_ZROT);
  assert_true(J[3].offset[0] == 2 && J[3].offset[1] == 0 && J[3].offset[2] == 0);
  check_matrix(J[3].axis, rz90, 0.0, "thigh axis");
  assert_true(J[3].limits[0][0] == -90 && J[3].limits[0][1] == 10);
  assert_true(J[3].limits[1][0] == -45.5 && J[3].limits[1][1] == 45);
  assert_int_equal(J[3].has_end, 0);
  /* shin: offset = thigh's direction x length; leaf */
  assert_int_equal(J[4].first_channel, 12);
  assert_int_equal(J[4].channel[0], TPLVM_CH_YROT);
  assert_true(J[4].offset[0] == 0 && J[4].offset[1] == -4 && J[4].offset[2] == 0);
  assert_int_equal(J[4].has_end, 1);
  assert_true(J[4].end_offset[0] == 0 && J[4].end_offset[1] == 0 && J[4].end_offset[2] == 3);
  check_matrix(J[4].axis, rz_rx, 0.0, "shin axis (XYZ)");
  assert_true(isinf(J[4].limits[0][0]) && J[4].limits[0][0] < 0);
  assert_true(isinf(J[4].limits[0][1]) && J[4].limits[0][1] > 0);
  {
    int j;
    for (j = 0; j < 5; ++j) assert_int_equal(J[j].rot_reversed, 1);
  }
  tplvm_motion_destroy(s);
}

/* The same skeleton in radians: angles and rotation limits come out in degrees. */
static void test_asf_radians(void **state) {
  static const char *sub[][2] = {
    {"angle deg", "angle rad"},
    {"orientation 0 90 0", "orientation 0 1.5707963267948966 0"},
    {"axis 0 0 90 XYZ", "axis 0 0 1.5707963267948966 XYZ"},
    {"axis 90 0 90 XYZ", "axis 1.5707963267948966 0 1.5707963267948966 XYZ"},
    {"axis 90 0 90 ZYX", "axis 1.5707963267948966 0 1.5707963267948966 ZYX"},
    {"limits (-90 10)", "limits (-1.5707963267948966 0.17453292519943295)"},
    {"(-10 10) (-20 20)", "(-0.1 0.1) (-0.2 0.2)"}};
  static const double rz90[9] = {0, -1, 0, 1, 0, 0, 0, 0, 1};
  static const double ry90[9] = {0, 0, 1, 0, 1, 0, -1, 0, 0};
  const double k = 180.0 / 3.14159265358979323846;
  char *t = NULL;
  size_t i;
  tplvm_motion *d, *r;
  (void)state;
  for (i = 0; i < sizeof sub / sizeof sub[0]; ++i) {
    char *u = replaced(t ? t : ASF, sub[i][0], sub[i][1], 0);
    free(t);
    t = u;
  }
  d = parse_skeleton(ASF);
  r = parse_skeleton(t);
  check_matrix(r->joints[0].axis, ry90, 1e-15, "root axis");
  check_matrix(r->joints[3].axis, rz90, 1e-15, "thigh axis");
  assert_true(fabs(r->joints[3].limits[0][0] + 90.0) < 1e-12);
  assert_true(fabs(r->joints[3].limits[0][1] - 10.0) < 1e-12);
  assert_true(r->joints[3].limits[1][0] == -45.5 * k); /* radians as given, in degrees */
  assert_true(fabs(r->joints[1].limits[0][1] - 0.1 * k) < 1e-12);
  assert_true(fabs(r->joints[1].limits[1][0] + 0.2 * k) < 1e-12);
  assert_true(r->joints[1].limits[3][0] == -0.5); /* tx: a length, not converted */
  assert_true(r->joints[1].limits[3][1] == 0.5);
  assert_true(isinf(r->joints[4].limits[0][1]));
  for (i = 0; i < 5; ++i) { /* the rest is as in degrees */
    assert_memory_equal(r->joints[i].offset, d->joints[i].offset, sizeof d->joints[i].offset);
    assert_int_equal(r->joints[i].first_channel, d->joints[i].first_channel);
  }
  check_matrix(r->joints[1].axis, d->joints[1].axis, 1e-15, "arm axis");
  check_matrix(r->joints[4].axis, d->joints[4].axis, 1e-15, "shin axis");
  tplvm_motion_destroy(d);
  tplvm_motion_destroy(r);
  free(t);
}

static void test_amc_small(void **state) {
  static const double row0[13] = {1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 7, 8, 13};
  tplvm_motion *s = parse_skeleton(ASF), *m = NULL, *mr = NULL, *mc = NULL, *sc = NULL;
  const double k = 180.0 / 3.14159265358979323846;
  tplvm_parse_info e;
  char *rad, *a, *b;
  size_t la, lb;
  int c;
  (void)state;
  e.line = -1;
  assert_int_equal(tplvm_amc_load(&s->ctx, s, AMC, strlen(AMC), &m, &e), TPLVM_OK);
  assert_int_equal(e.line, 0);
  assert_int_equal(m->n_frames, 2);
  assert_int_equal(m->n_channels, 13);
  assert_int_equal(m->n_joints, 5);
  assert_true(fabs(m->frame_time - 1.0 / 120.0) < 1e-15);
  assert_true(m->length_unit == 0.5);
  assert_memory_equal(m->joints, s->joints, 5 * sizeof(tplvm_joint)); /* a copy */
  assert_true(m->joints != s->joints);
  for (c = 0; c < 13; ++c) {
    assert_true(m->motion[c] == row0[c]);
    assert_true(m->motion[13 + c] == -row0[c]);
  }
  /* :RADIANS: rotation values become degrees, position values stay */
  rad = replaced(AMC, ":DEGREES", ":RADIANS", 0);
  assert_int_equal(tplvm_amc_load(&s->ctx, s, rad, strlen(rad), &mr, NULL), TPLVM_OK);
  for (c = 0; c < 13; ++c) {
    int pos = (c >= 3 && c <= 5) || c == 9; /* root TX TY TZ, arm tx */
    double want = pos ? row0[c] : row0[c] * k;
    if (!(mr->motion[c] == want)) fail_msg("channel %d: %.17g, expected %.17g", c, mr->motion[c], want);
  }
  /* CRLF files give the same skeleton and motion */
  a = crlf(ASF, &la);
  b = crlf(AMC, &lb);
  assert_int_equal(tplvm_asf_load(NULL, a, la, &sc, NULL), TPLVM_OK);
  assert_memory_equal(sc->joints, s->joints, 5 * sizeof(tplvm_joint));
  assert_int_equal(tplvm_amc_load(&sc->ctx, sc, b, lb, &mc, NULL), TPLVM_OK);
  assert_int_equal(mc->n_frames, 2);
  assert_memory_equal(mc->motion, m->motion, 26 * sizeof(double));
  tplvm_motion_destroy(s);
  tplvm_motion_destroy(m);
  tplvm_motion_destroy(mr);
  tplvm_motion_destroy(mc);
  tplvm_motion_destroy(sc);
  free(rad);
  free(a);
  free(b);
}

/* The axis frames mean what the ASF says: thigh's rx turns about its local x axis, which
   `axis 0 0 90` puts on the world y axis. */
static void test_asf_fk(void **state) {
  tplvm_motion *s = parse_skeleton(ASF);
  double f[13], pos[15], rot[45], end[3];
  (void)state;
  memset(f, 0, sizeof f);
  assert_int_equal(tplvm_fk(s, f, pos, rot), TPLVM_OK);
  assert_true(pos[3 * 3 + 0] == 3 && pos[3 * 3 + 1] == 2 && pos[3 * 3 + 2] == 3); /* thigh */
  assert_true(pos[3 * 4 + 0] == 3 && pos[3 * 4 + 1] == -2 && pos[3 * 4 + 2] == 3); /* shin */
  assert_int_equal(tplvm_fk_end(s, pos, rot, 4, end), TPLVM_OK);
  assert_true(end[0] == 3 && end[1] == -2 && end[2] == 6);
  f[10] = 90.0; /* thigh rx: a quarter turn about world y moves the shin tip from +z to +x */
  assert_int_equal(tplvm_fk(s, f, pos, rot), TPLVM_OK);
  assert_int_equal(tplvm_fk_end(s, pos, rot, 4, end), TPLVM_OK);
  assert_true(fabs(end[0] - 6) < 1e-12 && fabs(end[1] + 2) < 1e-12 && fabs(end[2] - 3) < 1e-12);
  tplvm_motion_destroy(s);
}

typedef struct bad_case { const char *what, *with; int line, to_end; } bad_case;

static void expect_bad(const char *base, const bad_case *c, const tplvm_motion *skel) {
  char *t = replaced(base, c->what, c->with, c->to_end);
  tplvm_motion *m = (tplvm_motion *)(void *)t; /* sentinel: must stay */
  tplvm_parse_info e;
  tplvm_result r;
  e.line = -1;
  e.what = NULL;
  r = skel ? tplvm_amc_load(&skel->ctx, skel, t, strlen(t), &m, &e) : tplvm_asf_load(NULL, t, strlen(t), &m, &e);
  if (r != TPLVM_ERR_PARSE)
    fail_msg("'%s' -> '%s': result %d, expected a parse error", c->what, c->with, (int)r);
  if (e.line != c->line)
    fail_msg("'%s' -> '%s': line %d (%s), expected %d", c->what, c->with, e.line, e.what, c->line);
  assert_true(m == (tplvm_motion *)(void *)t);
  assert_non_null(e.what);
#ifndef TPLVM_NO_STRINGS
  assert_true(e.what[0] != 0);
#endif
  free(t);
}

static void test_asf_malformed(void **state) {
  static char longname[80];
  const bad_case cases[] = {
    {"# tiny skeleton\n", "tiny skeleton\n", 1, 0},
    {"length 0.5", "length 0", 6, 0},
    {"length 0.5", "length half", 6, 0},
    {"angle deg", "angle grad", 7, 0},
    {"angle deg", "angle", 7, 0},
    {":root\n", "", 56, 0},                                   /* no :root: at the end */
    {"order RX RY RZ TX TY TZ", "order RX RY RW TX TY TZ", 11, 0},
    {"order RX RY RZ TX TY TZ", "order RX RY RX", 11, 0},
    {"order RX RY RZ TX TY TZ", "order", 11, 0},
    {"   axis XYZ\n", "   axis XY\n", 12, 0},
    {"   axis XYZ\n", "   axes XYZ\n", 12, 0},
    {"position 1 2 3", "position 1 2", 13, 0},
    {"orientation 0 90 0", "orientation 0 90 0 5", 14, 0},
    {"orientation 0 90 0", "orientation 0 90 0\n   position 0 0 0", 15, 0},
    {":bonedata\n", ":root\n:bonedata\n", 15, 0},
    {":bonedata\n", ":hierarchy\n:bonedata\n", 15, 0},
    {":bonedata\n", "", 15, 0},                               /* begin inside :root */
    {":bonedata", "", 15, 1},                                 /* missing :bonedata */
    {"  begin\n    id 1", "  begin here\n    id 1", 16, 0},
    {"    id 1\n", "    id one\n", 17, 0},
    {"    name hip\n", "", 21, 0},                            /* at the bone's end */
    {"    direction 1 0 0\n", "", 21, 0},
    {"    length 2\n", "", 21, 0},
    {"direction 1 0 0", "direction 1 0", 19, 0},
    {"length 2\n", "length 2x\n", 20, 0},
    {"length 2\n", "length 2 3\n", 20, 0},
    {"  end\n  begin\n    id 2", "  begin\n    id 2", 22, 0},
    {"    id 2\n", "    colour red\n", 24, 0},
    {"    id 2\n", "    id 2\n    id 3\n", 25, 0},
    {"length 4", "length -4", 27, 0},
    {"axis 0 0 90 XYZ", "axis 0 0 90 XYY", 28, 0},
    {"axis 0 0 90 XYZ", "axis 0 0 XYZ", 28, 0},
    {"axis 0 0 90 XYZ", "axis 0 0 90", 28, 0},
    {"dof rx rz", "dof rx rw", 29, 0},
    {"dof rx rz", "dof rx rx", 29, 0},
    {"dof rx rz", "dof rx l", 29, 0},
    {"dof rx rz", "dof", 29, 0},
    {"           (-45.5 45)\n", "", 30, 0},                  /* 1 pair for 2 dof */
    {"(-45.5 45)", "(-45.5 45) (1 2)", 30, 0},                /* 3 pairs for 2 dof */
    {"limits (-90 10)", "limits (-90 10", 30, 0},
    {"limits (-90 10)", "limits -90 10", 30, 0},
    {"(-45.5 45)", "(-45.5 x)", 31, 0},
    {"limits (-inf inf)", "limits (-inf)", 39, 0},
    {"    limits (-inf inf)\n", "    limits (-inf inf)\n    dof rx\n", 40, 0},
    {"name shin", "name thigh", 34, 0},
    {"name shin", "name root", 34, 0},
    {"name shin", longname, 34, 0},
    {"name shin", "name shin bone", 34, 0},
    {"direction 0 0 1\n    length 3", "direction 1e300 1 0\n    length 1e10", 34, 0}, /* offset inf */
    {"direction 0 -1 0", "direction 0 -1e300 0", 25, 0},    /* 4e300 */
    {"position 1 2 3", "position 1 2 -1e301", 13, 0},
    {"    dof rz ry rx tx\n    limits (-10 10) (-20 20)\n           (-30 30) (-0.5 0.5)\n  end\n",
     "    dof rz ry rx tx\n", 48, 0},                         /* :hierarchy inside a bone */
    {":hierarchy", "", 51, 1},                                /* missing :hierarchy */
    {":hierarchy", "  begin\n    name extra\n", 53, 1},       /* a bone open at the end */
    {"  begin\n    root", "    root", 52, 0},
    {"    thigh shin\n", "    thigh knee\n", 55, 0},          /* unknown child */
    {"    thigh shin\n", "    knee shin\n", 55, 0},           /* unknown parent */
    {"    thigh shin\n", "    thigh shin\n    hip shin\n", 56, 0}, /* two parents */
    {"    hip thigh\n    thigh shin\n", "    thigh shin\n    shin thigh\n", 55, 0}, /* cycle */
    {"    thigh shin\n", "    shin shin\n", 55, 0},           /* its own parent */
    {"    hip thigh\n", "    hip thigh root\n", 54, 0},
    {"    thigh shin\n", "", 34, 0},                          /* shin not in the hierarchy */
    {"    thigh shin\n", "    thigh\n", 55, 0},
    {"    thigh shin\n  end\n", "    thigh shin\n", 56, 0},   /* no end: at the end */
    {"    thigh shin\n  end\n", "    thigh shin\n:skin\n", 56, 0},
    {"    thigh shin\n  end\n", "    thigh shin\n  end\n  junk\n", 57, 0},
  };
  size_t i;
  (void)state;
  strcpy(longname, "name ");
  memset(longname + 5, 'a', 64);
  longname[69] = 0;
  for (i = 0; i < sizeof cases / sizeof cases[0]; ++i) expect_bad(ASF, &cases[i], NULL);
}

static void test_amc_malformed(void **state) {
  static const bad_case cases[] = {
    {"thigh 7 8\n", "thigh 7\n", 6, 0},                       /* fewer values than dof */
    {"thigh 7 8\n", "thigh 7 8 9\n", 6, 0},                   /* more */
    {"hip\n", "hip 0\n", 11, 0},                              /* values for a bone without dof */
    {"shin 13\n", "knee 13\n", 8, 0},                         /* unknown bone */
    {"shin 13\n", "Shin 13\n", 8, 0},                         /* names are case sensitive */
    {"\n2\n", "\n3\n", 9, 0},                                 /* a gap */
    {"\n2\n", "\n1\n", 9, 0},
    {"\n2\n", "\n2 3\n", 9, 0},
    {"\n2\n", "\n10000000002\n", 9, 0},                       /* ten digits */
    {":DEGREES\n1\n", ":DEGREES\n0\n", 4, 0},                 /* frames start at 1 */
    {":DEGREES\n1\n", ":DEGREES\n", 4, 0},                    /* values before a frame */
    {"shin 13\n", "shin 13\nshin 13\n", 9, 0},                /* twice in a frame */
    {"thigh 7 8\n", "thigh 7 8\nthigh 1 2\n", 7, 0},
    {"shin 13\n", "", 4, 0},                                  /* frame 1 lacks shin */
    {"thigh -7 -8\n", "", 9, 0},                              /* the last frame lacks thigh */
    {"shin 13\n", "shin 1e\n", 8, 0},
    {"root 1 2 3", "root 1 2 x", 5, 0},
    {"\n2\n", "\n:RADIANS\n2\n", 9, 0},                       /* header after the frames */
  };
  tplvm_motion *s = parse_skeleton(ASF);
  char *t;
  size_t i;
  bad_case big = {"shin 13\n", "shin 1e308\n", 8, 0};
  (void)state;
  for (i = 0; i < sizeof cases / sizeof cases[0]; ++i) expect_bad(AMC, &cases[i], s);
  t = replaced(AMC, ":DEGREES", ":RADIANS", 0); /* 1e308 rad is no angle in degrees */
  expect_bad(t, &big, s);
  free(t);
  { /* names are keys: a skeleton whose joints share a name is refused, outputs untouched */
    tplvm_motion *d = parse_skeleton(ASF), *m = (tplvm_motion *)(void *)s;
    tplvm_parse_info e;
    assert_true(d->n_joints > 3);
    strcpy(d->joints[3].name, d->joints[1].name);
    assert_int_equal(tplvm_amc_load(&d->ctx, d, AMC, strlen(AMC), &m, &e), TPLVM_ERR_JOINT_NAME);
    assert_true(m == (tplvm_motion *)(void *)s);
    tplvm_motion_destroy(d);
  }
  tplvm_motion_destroy(s);
}

/* Every prefix of the small files: a clean result either way, nothing leaked. */
static void test_truncations(void **state) {
  tplvm_motion *s = parse_skeleton(ASF);
  int which;
  (void)state;
  for (which = 0; which < 2; ++which) {
    const char *text = which ? AMC : ASF;
    size_t n = strlen(text), len;
    for (len = 0; len <= n; ++len) {
      char *cp = (char *)malloc(len ? len : 1); /* exactly sized: ASan sees any overread */
      test_alloc al;
      tplvm_context c = test_context(&al, TPLVM_BACKEND_DEFAULT);
      tplvm_motion *m = NULL, *sk = NULL;
      tplvm_result r;
      memcpy(cp, text, len);
      if (which) { /* the AMC against a skeleton made with the counting allocator */
        assert_int_equal(tplvm_asf_load(&c, ASF, strlen(ASF), &sk, NULL), TPLVM_OK);
        r = tplvm_amc_load(&sk->ctx, sk, cp, len, &m, NULL);
      } else {
        r = tplvm_asf_load(&c, cp, len, &m, NULL);
      }
      if (r == TPLVM_OK) tplvm_motion_destroy(m);
      else {
        assert_int_equal(r, TPLVM_ERR_PARSE);
        assert_null(m);
      }
      if (len == n) assert_int_equal(r, TPLVM_OK);
      tplvm_motion_destroy(sk);
      assert_int_equal(al.live, 0);
      free(cp);
    }
  }
  tplvm_motion_destroy(s);
}

static void test_null_arguments(void **state) {
  tplvm_motion *s = parse_skeleton(ASF), bad, *sentinel = (tplvm_motion *)(void *)&bad;
  tplvm_motion *m = sentinel;
  tplvm_joint joints[5];
  char path[1024];
  (void)state;
  assert_int_equal(tplvm_asf_load(NULL, NULL, 0, &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_asf_load(NULL, ASF, strlen(ASF), NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_amc_load(NULL, NULL, AMC, strlen(AMC), &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_amc_load(&s->ctx, s, NULL, 0, &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_amc_load(&s->ctx, s, AMC, strlen(AMC), NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  bad = *s; /* skeletons that cannot be read into */
  bad.joints = NULL;
  assert_int_equal(tplvm_amc_load(&bad.ctx, &bad, AMC, strlen(AMC), &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  bad = *s;
  bad.n_joints = 0;
  assert_int_equal(tplvm_amc_load(&bad.ctx, &bad, AMC, strlen(AMC), &m, NULL), TPLVM_ERR_INVALID_SIZE);
  memcpy(joints, s->joints, sizeof joints);
  joints[4].first_channel = 12 + 1; /* past n_channels */
  bad = *s;
  bad.joints = joints;
  assert_int_equal(tplvm_amc_load(&bad.ctx, &bad, AMC, strlen(AMC), &m, NULL), TPLVM_ERR_INVALID_SIZE);
  assert_true(m == sentinel);
  assert_int_equal(tplvm_asf_load_file(NULL, NULL, &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_amc_load_file(NULL, NULL, "x.amc", &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_amc_load_file(&s->ctx, s, NULL, &m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  snprintf(path, sizeof path, "%s/no/such/file.asf", test_data_dir());
  assert_int_equal(tplvm_asf_load_file(NULL, path, &m, NULL), TPLVM_ERR_IO);
  assert_int_equal(tplvm_amc_load_file(&s->ctx, s, path, &m, NULL), TPLVM_ERR_IO);
  assert_true(m == sentinel);
  /* an empty motion is a motion: no frames */
  assert_int_equal(tplvm_amc_load(&s->ctx, s, "", 0, &m, NULL), TPLVM_OK);
  assert_int_equal(m->n_frames, 0);
  assert_non_null(m->motion);
  tplvm_motion_destroy(m);
  tplvm_motion_destroy(s);
}

/* A skeleton of n bones in a chain and an AMC of f frames for it. */
static char *chain_asf(int n) {
  char *t = (char *)malloc((size_t)n * 160 + 400), *p = t;
  int i;
  p += sprintf(p, ":units\n  angle deg\n:root\n  order TX TY TZ RX RY RZ\n:bonedata\n");
  for (i = 0; i < n; ++i)
    p += sprintf(p, "  begin\n    name b%d\n    direction 0 1 0\n    length 1\n"
                    "    axis 0 0 %d XYZ\n    dof rx rz\n  end\n", i, i);
  p += sprintf(p, ":hierarchy\n  begin\n    root b0\n");
  for (i = 1; i < n; ++i) p += sprintf(p, "    b%d b%d\n", i - 1, i);
  sprintf(p, "  end\n");
  return t;
}

static char *chain_amc(int n, int f) {
  char *t = (char *)malloc((size_t)f * ((size_t)n * 16 + 40) + 64), *p = t;
  int i, k;
  p += sprintf(p, ":FULLY-SPECIFIED\n:DEGREES\n");
  for (k = 1; k <= f; ++k) {
    p += sprintf(p, "%d\nroot 0 1 2 3 4 %d\n", k, k);
    for (i = n - 1; i >= 0; --i) p += sprintf(p, "b%d %d -%d\n", i, k, i);
  }
  return t;
}

static void test_alloc_sweep(void **state) {
  char *asf = chain_asf(40), *amc = chain_amc(40, 40); /* both grow their arrays */
  const char *asfs[2], *amcs[2];
  int t;
  (void)state;
  asfs[0] = ASF;
  amcs[0] = AMC;
  asfs[1] = asf;
  amcs[1] = amc;
  for (t = 0; t < 2; ++t) {
    test_alloc al, as;
    tplvm_motion *s = NULL, *m = NULL, *sentinel = (tplvm_motion *)(void *)&al;
    tplvm_context cs = test_context(&as, TPLVM_BACKEND_DEFAULT);
    tplvm_parse_info e;
    long k;
    int done = 0;
    for (k = 1; k < 100 && !done; ++k) {
      tplvm_context c = test_context(&al, TPLVM_BACKEND_DEFAULT);
      tplvm_result r;
      al.fail_at = k;
      m = sentinel;
      r = tplvm_asf_load(&c, asfs[t], strlen(asfs[t]), &m, &e);
      if (r == TPLVM_OK) {
        assert_int_equal(m->n_joints, t ? 41 : 5);
        tplvm_motion_destroy(m);
        done = 1;
      } else {
        assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
        assert_true(m == sentinel);
        assert_int_equal(e.line, 0);
      }
      assert_int_equal(al.live, 0);
    }
    assert_true(done);
    /* AMC: the allocations go to the skeleton's allocator */
    assert_int_equal(tplvm_asf_load(&cs, asfs[t], strlen(asfs[t]), &s, NULL), TPLVM_OK);
    done = 0;
    for (k = 1; k < 100 && !done; ++k) {
      long live = as.live;
      tplvm_result r;
      as.calls = 0;
      as.fail_at = k;
      m = sentinel;
      r = tplvm_amc_load(&s->ctx, s, amcs[t], strlen(amcs[t]), &m, &e);
      if (r == TPLVM_OK) {
        assert_int_equal(m->n_frames, t ? 40 : 2);
        assert_true(as.live > live);
        tplvm_motion_destroy(m);
        done = 1;
      } else {
        assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
        assert_true(m == sentinel);
      }
      assert_int_equal(as.live, live);
    }
    assert_true(done);
    tplvm_motion_destroy(s);
    assert_int_equal(as.live, 0);
  }
  free(asf);
  free(amc);
}

/* Peak memory stays within a small multiple of the input, also for hostile inputs. */
typedef struct peak_alloc { test_alloc a; size_t peak; } peak_alloc;
static void *peak_alloc_fn(size_t size, void *user) {
  peak_alloc *p = (peak_alloc *)user;
  void *q = test_alloc_fn(size, &p->a);
  if (p->a.bytes > p->peak) p->peak = p->a.bytes;
  return q;
}
static void peak_free_fn(void *ptr, void *user) { test_free_fn(ptr, &((peak_alloc *)user)->a); }

static void test_bounded_memory(void **state) {
  peak_alloc pa;
  tplvm_context c;
  tplvm_motion *s = NULL, *m = NULL;
  char *asf = chain_asf(1023), *amc = chain_amc(3, 2000), *many;
  size_t n = 200000, i;
  (void)state;
  memset(&c, 0, sizeof c);
  memset(&pa, 0, sizeof pa);
  c.allocator.alloc_fn = peak_alloc_fn;
  c.allocator.free_fn = peak_free_fn;
  c.allocator.user_data = &pa;
  /* the largest skeleton: 1023 bones and the root */
  assert_int_equal(tplvm_asf_load(&c, asf, strlen(asf), &s, NULL), TPLVM_OK);
  assert_int_equal(s->n_joints, 1024);
  assert_true(pa.peak < 16 * strlen(asf));
  tplvm_motion_destroy(s);
  free(asf);
  asf = chain_asf(3);
  assert_int_equal(tplvm_asf_load(&c, asf, strlen(asf), &s, NULL), TPLVM_OK);
  /* a long motion */
  pa.peak = pa.a.bytes;
  assert_int_equal(tplvm_amc_load(&s->ctx, s, amc, strlen(amc), &m, NULL), TPLVM_OK);
  assert_int_equal(m->n_frames, 2000);
  assert_true(pa.peak < 8 * strlen(amc) + 65536);
  tplvm_motion_destroy(m);
  /* many frame numbers with no values: fails at once, allocating little */
  many = (char *)malloc(n);
  for (i = 0; i + 1 < n; i += 2) { many[i] = '1'; many[i + 1] = '\n'; }
  pa.peak = pa.a.bytes;
  m = NULL;
  assert_int_equal(tplvm_amc_load(&s->ctx, s, many, n, &m, NULL), TPLVM_ERR_PARSE);
  assert_true(pa.peak < 65536);
  /* a skeleton with too many bones is refused */
  free(asf);
  asf = chain_asf(1024);
  assert_int_equal(tplvm_asf_load(&c, asf, strlen(asf), &m, NULL), TPLVM_ERR_PARSE);
  tplvm_motion_destroy(s);
  assert_int_equal(pa.a.live, 0);
  free(asf);
  free(amc);
  free(many);
}

static int joint_has(const tplvm_joint *j, tplvm_channel ch) {
  int c;
  for (c = 0; c < j->n_channels; ++c)
    if (j->channel[c] == ch) return c;
  return -1;
}

/* Lawrence's cmu35WalkJog rows 1..90 are 35_01 frames 1, 5, 9, ... in channel_names order. */
static int check_lawrence(const tplvm_motion *m) {
  char path[1024], name[128];
  FILE *fn, *fy;
  int col[62], c, r;
  snprintf(path, sizeof path, "%s/cmu/lawrence-preprocessed/text/channel_names.txt", test_data_dir());
  if (!(fn = fopen(path, "r"))) return 0;
  for (c = 0; c < 62; ++c) {
    char *dot;
    int j, k;
    if (fscanf(fn, "%127s", name) != 1) fail_msg("channel_names.txt: short");
    dot = strchr(name, '.');
    assert_non_null(dot);
    *dot = 0;
    j = tplvm_motion_find_joint(m, name);
    assert_true(j >= 0);
    k = joint_has(&m->joints[j], (tplvm_channel)((dot[1] == 't' ? TPLVM_CH_XPOS : TPLVM_CH_XROT) + (dot[2] - 'x')));
    assert_true(k >= 0);
    col[c] = m->joints[j].first_channel + k;
  }
  fclose(fn);
  snprintf(path, sizeof path, "%s/cmu/lawrence-preprocessed/text/Y.txt", test_data_dir());
  if (!(fy = fopen(path, "r"))) return 0;
  for (r = 0; r < 90; ++r)
    for (c = 0; c < 62; ++c) {
      double v;
      if (fscanf(fy, "%lf", &v) != 1) fail_msg("Y.txt: short");
      if (v != m->motion[(size_t)(4 * r) * 62 + col[c]])
        fail_msg("Y row %d column %d: %.17g, AMC %.17g", r, c, v, m->motion[(size_t)(4 * r) * 62 + col[c]]);
    }
  fclose(fy);
  return 1;
}

static void test_cmu_files(void **state) {
  static const struct { const char *asf, *amc; int frames; } F[] = {
    {"35/35.asf", "35/35_01.amc", 358},
    {"07/07-walk.asf", "07/07_01.amc", 316}, {"07/07-walk.asf", "07/07_02.amc", 329},
    {"07/07-walk.asf", "07/07_09.amc", 306}, {"07/07-walk.asf", "07/07_10.amc", 301},
    {"07/07-walk.asf", "07/07_11.amc", 315}, {"07/07-walk.asf", "07/07_04-walk.amc", 449},
    {"07/07-walk.asf", "07/07_05-walk.amc", 517}, {"07/07-walk.asf", "07/07_06-walk.amc", 417},
    {"07/07-walk.asf", "07/07_07-walk.amc", 379}, {"07/07-walk.asf", "07/07_08-walk.amc", 362},
    {"09/09-run.asf", "09/09_06-run.amc", 141}};
  int i, found = 0, lawrence = 0;
  (void)state;
  for (i = 0; i < (int)(sizeof F / sizeof F[0]); ++i) {
    char pa[1024], pm[1024];
    tplvm_motion *s = NULL, *m = NULL;
    tplvm_parse_info e;
    const tplvm_joint *J;
    int j, c, nch = 0, ends = 0;
    FILE *f;
    snprintf(pa, sizeof pa, "%s/cmu/asf-amc/%s", test_data_dir(), F[i].asf);
    snprintf(pm, sizeof pm, "%s/cmu/asf-amc/%s", test_data_dir(), F[i].amc);
    if (!(f = fopen(pm, "rb"))) continue;
    fclose(f);
    ++found;
    if (tplvm_asf_load_file(NULL, pa, &s, &e) != TPLVM_OK) fail_msg("%s: line %d: %s", pa, e.line, e.what);
    if (tplvm_amc_load_file(&s->ctx, s, pm, &m, &e) != TPLVM_OK) fail_msg("%s: line %d: %s", pm, e.line, e.what);
    assert_int_equal(m->n_frames, F[i].frames); /* the data README's counts */
    assert_int_equal(s->n_joints, 31);          /* 30 bones and the root */
    assert_int_equal(s->n_channels, 62);
    assert_int_equal(m->n_channels, 62);
    assert_true(s->length_unit == 0.45);
    assert_true(fabs(m->frame_time - 1.0 / 120.0) < 1e-15);
    J = s->joints;
    assert_string_equal(J[0].name, "root");
    assert_int_equal(J[0].n_channels, 6);
    for (c = 0; c < 6; ++c) assert_int_equal(J[0].channel[c], (tplvm_channel)c); /* TX .. RZ */
    for (j = 0; j < 31; ++j) { /* depth first: parents first, each subtree contiguous */
      int k;
      assert_int_equal(J[j].first_channel, nch);
      nch += J[j].n_channels;
      ends += J[j].has_end;
      if (j) assert_true(J[j].parent >= 0 && J[j].parent < j);
      for (k = j + 1; k < 31; ++k) {
        int a = k;
        while (a > j) a = J[a].parent;
        if (a != j) break; /* left j's subtree: nothing later may be in it */
      }
      for (; k < 31; ++k) {
        int a = k;
        while (a > j) a = J[a].parent;
        assert_true(a != j);
      }
    }
    assert_int_equal(ends, 7); /* ltoes rtoes head lfingers lthumb rfingers rthumb */
    assert_int_equal(J[tplvm_motion_find_joint(s, "lhipjoint")].n_channels, 0);
    if (strcmp(F[i].amc, "35/35_01.amc") == 0) { /* frame 1 as the file has it */
      int lf = tplvm_motion_find_joint(s, "lfemur"), lt = tplvm_motion_find_joint(s, "ltibia");
      assert_true(m->motion[0] == 4.40047 && m->motion[5] == -7.42612);
      assert_true(m->motion[J[lf].first_channel] == -27.9936);
      assert_true(m->motion[J[lf].first_channel + 2] == -9.04925);
      assert_true(m->motion[J[lt].first_channel] == 22.5608);
      assert_int_equal(J[lt].parent, lf);
      assert_true(fabs(J[lt].offset[0] - 0.34202 * 7.41015) < 1e-12); /* lfemur's dir x len */
      lawrence = check_lawrence(m);
    }
    tplvm_motion_destroy(s);
    tplvm_motion_destroy(m);
  }
  if (!found) {
    printf("  CMU ASF/AMC files not found under %s/cmu/asf-amc; skipped\n", test_data_dir());
    skip();
  }
  printf("  %d CMU AMC files parsed with the README's frame counts%s\n", found,
         lawrence ? "; 35_01 matches Lawrence's 90 preprocessed rows exactly" : "");
}

/* tplvm_amc_load allocates the whole result, frames included, from the context it is given,
   not from the skeleton's: the skeleton's allocator sees no call, and destroying the result
   returns every byte to the caller's. */
static void test_amc_context(void **state) {
  test_alloc as, am;
  tplvm_context cs = test_context(&as, TPLVM_BACKEND_DEFAULT), cm = test_context(&am, TPLVM_BACKEND_DEFAULT);
  tplvm_motion *s = NULL, *m = NULL;
  long skel_calls;
  (void)state;
  assert_int_equal(tplvm_asf_load(&cs, ASF, strlen(ASF), &s, NULL), TPLVM_OK);
  skel_calls = as.calls;
  assert_int_equal(tplvm_amc_load(&cm, s, AMC, strlen(AMC), &m, NULL), TPLVM_OK);
  assert_int_equal(as.calls, skel_calls);
  assert_true(am.calls > 0);
  assert_true(m->ctx.allocator.user_data == &am);
  assert_int_equal(m->n_frames, 2);
  tplvm_motion_destroy(m);
  assert_int_equal(am.live, 0);
  tplvm_motion_destroy(s);
  assert_int_equal(as.live, 0);
}

int tplvm_test_asf(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_asf_small),
    cmocka_unit_test(test_asf_radians),
    cmocka_unit_test(test_amc_small),
    cmocka_unit_test(test_asf_fk),
    cmocka_unit_test(test_asf_malformed),
    cmocka_unit_test(test_amc_malformed),
    cmocka_unit_test(test_truncations),
    cmocka_unit_test(test_null_arguments),
    cmocka_unit_test(test_alloc_sweep),
    cmocka_unit_test(test_bounded_memory),
    cmocka_unit_test(test_cmu_files),
    cmocka_unit_test(test_amc_context),
  };
  return cmocka_run_group_tests_name("asf", tests, NULL, NULL);
}
