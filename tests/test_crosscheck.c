/* Cross-check of the CMU trials that the data folder holds in both forms: the original Acclaim
   ASF/AMC (cmu/asf-amc) and the cgspeed BVH retargeted onto the Daz Aiko3 skeleton (cmu/bvh).
   The requirement under test: both forms give the same foot-contact frames within 2 frames and
   the same root path up to the BVH's uniform scale.

   Trials in both forms: 07_01, 07_02 and 09_06. BVH 07_03 has no AMC here (the data README
   leaves out Visdoom's copy, which is mislabelled), subject 35 has no BVH, and the other BVH
   subjects (02, 08, 12, 13) have no ASF/AMC.

   What the data shows. These figures were measured when the test was written; the test prints
   them again.
   - Frames. Frame 0 of the BVH is the added T-pose, so BVH frame k+1 is AMC frame k. The BVH's
     hip rotations are CMU's own root rotations. The ASF root's RX RY RZ (E = Rz Ry Rx) and the
     BVH's Zrotation Yrotation Xrotation (also E = Rz Ry Rx) give world rotation matrices that
     agree to 1e-6 at this offset (the BVH has 6 significant digits). One frame either way they
     differ by at least 2.5e-2. test_crosscheck_frames checks this. It fixes the frame offset.
     It also shows that the two files' world axes are the same (both Y up, same heading),
     because any rotation between the world frames would appear in every root rotation. So the
     path fit below has no rotation: a free yaw about Y came out below 0.05 degrees and barely
     changed the residual.
   - Root path: BVH hip = s * (ASF root) + t. The fit gives s = 5.58 BVH units per ASF unit for
     subject 07 and 5.43 for 09. One ASF unit is 0.45 inch, i.e. 0.056444 m (data README), so one
     BVH unit is 0.056444 / s m: 1.011 cm for 07 and 1.040 cm for 09. The BVH is in centimetres
     of the Aiko3 figure, which the retargeting made about 1% (07) and 4% (09) smaller than the
     subject. The translation t is needed: about (0, -7..-12, +3.5..+5) BVH units, because the
     Aiko3 hip sits lower and a few cm forward of the scaled CMU root. Without t the RMS
     residual is 2.0-2.4% of the path's extent; with t it is 0.48-0.53%.
   - The BVH's first ~5 frames after the T-pose are a transient in the legs (its ankles start
     10-15 cm lower than the ASF's and join them by about frame 4), so the contact analysis
     starts at AMC frame XC_SKIP.
   - Foot contacts come from the ankle heights: the ASF lfoot/rfoot joints (a bone's joint is at
     its start, so these are the ankles) and the BVH lFoot/rFoot. The toe points do not
     correspond: the BVH has no toe joint and its foot's end site is 12.7 cm from the ankle,
     the ASF's ltoes joint 11.3 cm and its tip 17 cm; toe and lowest-point signals gave
     contacts 3 to 100 frames apart. The floor is not level in the capture (the stance ankle
     height climbs about 6 cm over 07_01, in both files), so the height used is the height above
     the ground, the ground at frame k being the lowest ankle of either foot within
     +-XC_GROUND frames. A contact (heel strike) is tplvm_detect_contacts' downward crossing of
     XC_CUT_CM above that ground (level = cut / range). Both files use the same physical cut,
     converted by their units: ASF 2.54 / 0.45 cm per unit, BVH that divided by the path's s.
     Measured on the 3 trials with cuts of 4-8 cm, ground windows of +-30..60 frames and half
     windows of 15..45 frames, the largest difference is 1 frame. (The retargeted ankle's
     vertical velocity lags the AMC's by 1.0-1.7 frames by cross-correlation, yet at 6 cm the
     BVH's contacts come out 1 frame early as often as 1 late.) One fraction of each signal's
     own range instead (the library's level as it is, 0.25-0.45) gave largest differences of 2
     or 3 frames, the BVH always later: the retargeted swing is lower (about 10% in the walks),
     so the same fraction is a lower height and a later crossing. The same physical height is what
     "the same parameters for both" means here.
   Negative controls: the root rotations one frame off; the path fitted with the ASF lfoot
   instead of the root (about 7%, the threshold being 1.5%); the BVH shifted by 10 frames, which
   must fail the contact criterion. */
#include "common.h"

#define XC_SKIP 8          /* AMC frames left out of the contact analysis (BVH transient) */
#define XC_GROUND 40       /* ground: lowest ankle within +-40 frames (1/3 s) */
#define XC_CUT_CM 6.0      /* heel strike: the ankle comes down through 6 cm above the ground */
#define XC_HALF 30         /* one strike per foot per 30 frames at most (0.25 s) */
#define XC_END 3           /* contacts this close to the analysed range's ends need no partner */
#define XC_TOL 2           /* the requirement: within 2 frames */
#define XC_SHIFT 10        /* negative control: the BVH 10 frames late */
/* Root path threshold: RMS residual / path extent. Measured 0.48-0.53% with the (s, t) fit,
   2.0-2.4% with s alone and ~7% with the wrong joint. 1.5% leaves a factor of about 3 over the
   measured residual and a factor of about 4.6 under the wrong-joint control. */
#define XC_PATH_TOL 0.015

typedef struct xc_trial {
  const char *name, *asf, *amc, *bvh;
  int n;                     /* AMC frames (the BVH has n + 1); 0 when the files are absent */
  double unit_cm;            /* the ASF length unit in cm */
  double *root_a, *root_b;   /* n x 3: ASF root, BVH hip at BVH frame k + 1 */
  double *foot_a;            /* n x 3: ASF lfoot (the wrong-joint control) */
  double *rot_a, *rot_b;     /* root rotations: ASF n x 9, BVH (n + 1) x 9 (every BVH frame) */
  double *ank_a[2], *ank_b[2]; /* ankle heights, left then right: ASF n, BVH n + 1 */
} xc_trial;

static xc_trial XC[] = {
  {"07_01", "07/07-walk.asf", "07/07_01.amc", "07/07_01.bvh", 0, 0, NULL, NULL, NULL, NULL, NULL,
   {NULL, NULL}, {NULL, NULL}},
  {"07_02", "07/07-walk.asf", "07/07_02.amc", "07/07_02.bvh", 0, 0, NULL, NULL, NULL, NULL, NULL,
   {NULL, NULL}, {NULL, NULL}},
  {"09_06", "09/09-run.asf", "09/09_06-run.amc", "09/09_06.bvh", 0, 0, NULL, NULL, NULL, NULL,
   NULL, {NULL, NULL}, {NULL, NULL}},
};
#define XC_N ((int)(sizeof XC / sizeof XC[0]))
static int xc_loaded, xc_found;

static int xc_exists(const char *path) {
  FILE *f = fopen(path, "rb");
  if (!f) return 0;
  fclose(f);
  return 1;
}

static int xc_joint(const tplvm_motion *m, const char *name) {
  int j = tplvm_motion_find_joint(m, name);
  if (j < 0) fail_msg("no joint %s", name);
  return j;
}

static void xc_load_trial(xc_trial *t) {
  char pa[1024], pm[1024], pb[1024];
  tplvm_motion *s = NULL, *m = NULL, *b = NULL;
  tplvm_parse_info e;
  double *pos, *rot;
  int n, k, f, root_a, root_b, lfoot, ank_a[2], ank_b[2];
  snprintf(pa, sizeof pa, "%s/cmu/asf-amc/%s", test_data_dir(), t->asf);
  snprintf(pm, sizeof pm, "%s/cmu/asf-amc/%s", test_data_dir(), t->amc);
  snprintf(pb, sizeof pb, "%s/cmu/bvh/%s", test_data_dir(), t->bvh);
  if (!xc_exists(pa) || !xc_exists(pm) || !xc_exists(pb)) {
    printf("  %s: not both forms under %s/cmu; skipped\n", t->name, test_data_dir());
    return;
  }
  if (tplvm_asf_load_file(NULL, pa, &s, &e) != TPLVM_OK)
    fail_msg("%s: line %d: %s", pa, e.line, e.what);
  if (tplvm_amc_load_file(&s->ctx, s, pm, &m, &e) != TPLVM_OK)
    fail_msg("%s: line %d: %s", pm, e.line, e.what);
  if (tplvm_bvh_load_file(NULL, pb, &b, &e) != TPLVM_OK)
    fail_msg("%s: line %d: %s", pb, e.line, e.what);
  n = m->n_frames;
  assert_int_equal(b->n_frames, n + 1); /* the added T-pose (data README) */
  assert_true(fabs(m->frame_time - 1.0 / 120.0) < 1e-12);
  assert_true(fabs(b->frame_time - 1.0 / 120.0) < 1e-6);
  t->unit_cm = 2.54 / m->length_unit; /* :units length 0.45: one unit is 1/0.45 inch */
  root_a = xc_joint(m, "root");
  root_b = xc_joint(b, "hip");
  assert_int_equal(root_a, 0);
  assert_int_equal(root_b, 0);
  lfoot = ank_a[0] = xc_joint(m, "lfoot");
  ank_a[1] = xc_joint(m, "rfoot");
  ank_b[0] = xc_joint(b, "lFoot");
  ank_b[1] = xc_joint(b, "rFoot");
  t->root_a = (double *)malloc(sizeof(double) * 3 * (size_t)n);
  t->root_b = (double *)malloc(sizeof(double) * 3 * (size_t)n);
  t->foot_a = (double *)malloc(sizeof(double) * 3 * (size_t)n);
  t->rot_a = (double *)malloc(sizeof(double) * 9 * (size_t)n);
  t->rot_b = (double *)malloc(sizeof(double) * 9 * (size_t)(n + 1));
  for (f = 0; f < 2; ++f) {
    t->ank_a[f] = (double *)malloc(sizeof(double) * (size_t)n);
    t->ank_b[f] = (double *)malloc(sizeof(double) * (size_t)(n + 1));
  }
  pos = (double *)malloc(sizeof(double) * 3 * (size_t)(m->n_joints + b->n_joints));
  rot = (double *)malloc(sizeof(double) * 9 * (size_t)(m->n_joints + b->n_joints));
  for (k = 0; k < n; ++k) {
    assert_int_equal(tplvm_fk(m, m->motion + (size_t)k * m->n_channels, pos, rot), TPLVM_OK);
    memcpy(t->root_a + 3 * k, pos + 3 * root_a, sizeof(double) * 3);
    memcpy(t->foot_a + 3 * k, pos + 3 * lfoot, sizeof(double) * 3);
    memcpy(t->rot_a + 9 * k, rot + 9 * root_a, sizeof(double) * 9);
    for (f = 0; f < 2; ++f) t->ank_a[f][k] = pos[3 * ank_a[f] + 1];
  }
  for (k = 0; k <= n; ++k) {
    assert_int_equal(tplvm_fk(b, b->motion + (size_t)k * b->n_channels, pos, rot), TPLVM_OK);
    if (k) memcpy(t->root_b + 3 * (k - 1), pos + 3 * root_b, sizeof(double) * 3);
    memcpy(t->rot_b + 9 * k, rot + 9 * root_b, sizeof(double) * 9);
    for (f = 0; f < 2; ++f) t->ank_b[f][k] = pos[3 * ank_b[f] + 1];
  }
  free(pos);
  free(rot);
  tplvm_motion_destroy(s);
  tplvm_motion_destroy(m);
  tplvm_motion_destroy(b);
  t->n = n;
  ++xc_found;
}

/* Loads the trials once; prints a message and skips the test when none is present. */
static void xc_load(void) {
  int i;
  if (!xc_loaded) {
    xc_loaded = 1;
    for (i = 0; i < XC_N; ++i) xc_load_trial(&XC[i]);
  }
  if (!xc_found) {
    printf("  CMU trials in both ASF/AMC and BVH form not found under %s/cmu; skipped\n",
           test_data_dir());
    skip();
  }
}

static int xc_teardown(void **state) {
  int i, f;
  (void)state;
  for (i = 0; i < XC_N; ++i) {
    xc_trial *t = &XC[i];
    free(t->root_a);
    free(t->root_b);
    free(t->foot_a);
    free(t->rot_a);
    free(t->rot_b);
    t->root_a = t->root_b = t->foot_a = t->rot_a = t->rot_b = NULL;
    for (f = 0; f < 2; ++f) {
      free(t->ank_a[f]);
      free(t->ank_b[f]);
      t->ank_a[f] = t->ank_b[f] = NULL;
    }
    t->n = 0;
  }
  xc_loaded = xc_found = 0;
  return 0;
}

/* ---- frame correspondence ------------------------------------------------------------------ */

/* Largest entry difference of the root rotations, AMC frame k against BVH frame k + off. */
static double xc_rot_diff(const xc_trial *t, int off) {
  double mx = 0.0;
  int k, i;
  for (k = 0; k < t->n; ++k) {
    int kb = k + off;
    if (kb < 1 || kb > t->n) continue; /* BVH frame 0 is the T-pose */
    for (i = 0; i < 9; ++i) {
      double d = fabs(t->rot_a[9 * k + i] - t->rot_b[9 * kb + i]);
      if (d > mx) mx = d;
    }
  }
  return mx;
}

static void test_crosscheck_frames(void **state) {
  int i;
  (void)state;
  xc_load();
  for (i = 0; i < XC_N; ++i) {
    const xc_trial *t = &XC[i];
    double d0, dm, dp;
    if (!t->n) continue;
    d0 = xc_rot_diff(t, 1);
    dm = xc_rot_diff(t, 0);
    dp = xc_rot_diff(t, 2);
    printf("  %s: %d AMC frames = BVH frames 1..%d; root rotations agree to %.1e (%.1e, %.1e one "
           "frame off)\n", t->name, t->n, t->n, d0, dm, dp);
    assert_true(d0 < 1e-4);            /* same world axes, BVH frame k + 1 = AMC frame k */
    assert_true(dm > 1e-3 && dp > 1e-3); /* control: the offset is the only one that fits */
  }
}

/* ---- root path --------------------------------------------------------------------------- */

typedef struct xc_fit {
  double s, t[3];            /* b ~ s a + t */
  double rms;                /* RMS residual, b's units */
  double extent;             /* b's bounding-box diagonal */
  double length;             /* b's path length */
} xc_fit;

/* Least squares b_k ~ s a_k + t over n points (3 each): the similarity with no rotation. */
static xc_fit xc_path_fit(int n, const double *a, const double *b) {
  xc_fit r;
  double ma[3] = {0, 0, 0}, mb[3] = {0, 0, 0}, lo[3], hi[3], num = 0.0, den = 0.0, ss = 0.0;
  int k, i;
  for (k = 0; k < n; ++k)
    for (i = 0; i < 3; ++i) {
      ma[i] += a[3 * k + i] / n;
      mb[i] += b[3 * k + i] / n;
    }
  for (k = 0; k < n; ++k)
    for (i = 0; i < 3; ++i) {
      num += (a[3 * k + i] - ma[i]) * (b[3 * k + i] - mb[i]);
      den += (a[3 * k + i] - ma[i]) * (a[3 * k + i] - ma[i]);
    }
  r.s = num / den;
  for (i = 0; i < 3; ++i) {
    r.t[i] = mb[i] - r.s * ma[i];
    lo[i] = HUGE_VAL;
    hi[i] = -HUGE_VAL;
  }
  r.length = 0.0;
  for (k = 0; k < n; ++k) {
    double step = 0.0;
    for (i = 0; i < 3; ++i) {
      double e = b[3 * k + i] - r.s * a[3 * k + i] - r.t[i];
      ss += e * e;
      if (b[3 * k + i] < lo[i]) lo[i] = b[3 * k + i];
      if (b[3 * k + i] > hi[i]) hi[i] = b[3 * k + i];
      if (k) step += (b[3 * k + i] - b[3 * (k - 1) + i]) * (b[3 * k + i] - b[3 * (k - 1) + i]);
    }
    r.length += sqrt(step);
  }
  r.rms = sqrt(ss / n);
  r.extent = sqrt((hi[0] - lo[0]) * (hi[0] - lo[0]) + (hi[1] - lo[1]) * (hi[1] - lo[1]) +
                  (hi[2] - lo[2]) * (hi[2] - lo[2]));
  return r;
}

static void test_crosscheck_root_path(void **state) {
  int i;
  double s07 = 0.0;
  (void)state;
  xc_load();
  for (i = 0; i < XC_N; ++i) {
    const xc_trial *t = &XC[i];
    xc_fit r, w;
    if (!t->n) continue;
    r = xc_path_fit(t->n, t->root_a, t->root_b);
    w = xc_path_fit(t->n, t->foot_a, t->root_b);
    printf("  %s root path: s = %.4f BVH units per ASF unit (1 BVH unit = %.4f cm; README: 1 ASF "
           "unit = %.4f cm), t = (%.2f, %.2f, %.2f); RMS residual %.2f = %.2f%% of the extent "
           "%.1f (%.2f%% of the length %.1f); wrong joint (lfoot) %.2f%%\n",
           t->name, r.s, t->unit_cm / r.s, t->unit_cm, r.t[0], r.t[1], r.t[2], r.rms,
           100 * r.rms / r.extent, r.extent, 100 * r.rms / r.length, r.length,
           100 * w.rms / w.extent);
    assert_true(r.rms / r.extent < XC_PATH_TOL);
    assert_true(w.rms / w.extent > XC_PATH_TOL); /* control: the wrong joint fails */
    /* the BVH is in centimetres of the retargeted figure: within 10% of a real centimetre */
    assert_true(t->unit_cm / r.s > 0.9 && t->unit_cm / r.s < 1.1);
    /* one subject, one retargeting: one scale (07_01 and 07_02 agree to 0.13%) */
    if (strncmp(t->name, "07_", 3) == 0) {
      if (s07 > 0.0) assert_true(fabs(r.s / s07 - 1.0) < 0.01);
      else s07 = r.s;
    }
  }
}

/* ---- foot contacts ----------------------------------------------------------------------- */

/* Heel strikes c[0..n) of a foot from its ankle heights h and the other foot's o (n frames, in
   units of unit_cm centimetres): the height above the ground (the lowest ankle of either foot
   within +-XC_GROUND frames) coming down through XC_CUT_CM. */
static void xc_contacts(int n, const double *h, const double *o, double unit_cm, int *c) {
  double *d = (double *)malloc(sizeof(double) * (size_t)n), lo = HUGE_VAL, hi = -HUGE_VAL, level;
  int k, j;
  for (k = 0; k < n; ++k) {
    double g = HUGE_VAL;
    for (j = k - XC_GROUND; j <= k + XC_GROUND; ++j) {
      if (j < 0 || j >= n) continue;
      if (h[j] < g) g = h[j];
      if (o[j] < g) g = o[j];
    }
    d[k] = h[k] - g;
    if (d[k] < lo) lo = d[k];
    if (d[k] > hi) hi = d[k];
  }
  level = XC_CUT_CM / unit_cm / (hi - lo); /* cut = lo + level (hi - lo) = lo + XC_CUT_CM */
  assert_true(level > 0.0 && level < 1.0);
  assert_int_equal(tplvm_detect_contacts(n, d, 1, level, XC_HALF, c, NULL), TPLVM_OK);
  free(d);
}

typedef struct xc_match {
  int n_a, n_b;              /* contacts away from the ends */
  int unmatched;             /* of those, how many have no partner within XC_TOL */
  int max_diff;              /* largest distance to the nearest partner */
  int sum_diff;              /* sum of (BVH - ASF) over the ASF's contacts */
  char pairs[160];           /* "ASF/BVH" AMC frame numbers of the ASF's contacts */
} xc_match;

static int xc_nearest(int n, const int *c, int k) {
  int d;
  for (d = 0; d < n; ++d)
    if ((k + d < n && c[k + d]) || (k - d >= 0 && c[k - d])) return k + d < n && c[k + d] ? d : -d;
  return n; /* none */
}

static void xc_match_add(xc_match *m, int n, const int *ca, const int *cb, int first) {
  int k;
  for (k = XC_END; k < n - XC_END; ++k) {
    if (ca[k]) {
      int d = xc_nearest(n, cb, k);
      size_t len = strlen(m->pairs);
      if (len + 16 < sizeof m->pairs)
        snprintf(m->pairs + len, sizeof m->pairs - len, " %d/%d", first + k, first + k + d);
      m->n_a++;
      m->sum_diff += d;
      if (abs(d) > m->max_diff) m->max_diff = abs(d);
      if (abs(d) > XC_TOL) m->unmatched++;
    }
    if (cb[k]) {
      int d = xc_nearest(n, ca, k);
      m->n_b++;
      if (abs(d) > m->max_diff) m->max_diff = abs(d);
      if (abs(d) > XC_TOL) m->unmatched++;
    }
  }
}

/* Contacts of both feet in both forms, AMC frames XC_SKIP.. against BVH frames shift later
   than their own (shift 0: the true correspondence, BVH frame k + 1). foot: 0 left, 1 right. */
static xc_match xc_compare(const xc_trial *t, int foot, int shift, double scale) {
  int n = t->n - shift - XC_SKIP, *ca = (int *)malloc(sizeof(int) * (size_t)n),
      *cb = (int *)malloc(sizeof(int) * (size_t)n);
  const double *hb = t->ank_b[foot] + XC_SKIP + 1 + shift,
               *ob = t->ank_b[1 - foot] + XC_SKIP + 1 + shift;
  xc_match m;
  memset(&m, 0, sizeof m);
  xc_contacts(n, t->ank_a[foot] + XC_SKIP, t->ank_a[1 - foot] + XC_SKIP, t->unit_cm, ca);
  xc_contacts(n, hb, ob, t->unit_cm / scale, cb);
  xc_match_add(&m, n, ca, cb, XC_SKIP);
  free(ca);
  free(cb);
  return m;
}

static int xc_pass(const xc_match *m) { return m->unmatched == 0 && m->n_a == m->n_b; }

static void test_crosscheck_contacts(void **state) {
  int i, f;
  (void)state;
  xc_load();
  for (i = 0; i < XC_N; ++i) {
    const xc_trial *t = &XC[i];
    xc_fit r;
    xc_match m[2], c[2];
    if (!t->n) continue;
    r = xc_path_fit(t->n, t->root_a, t->root_b); /* the BVH's scale, for its units */
    for (f = 0; f < 2; ++f) {
      m[f] = xc_compare(t, f, 0, r.s);
      c[f] = xc_compare(t, f, XC_SHIFT, r.s);
    }
    printf("  %s contacts (AMC frames %d..%d): left %d ASF / %d BVH, right %d / %d; largest "
           "difference %d frame(s), mean BVH - ASF %+.2f frames; 10-frame shift control: "
           "largest %d, %d unmatched; left ASF/BVH frames%s, right%s\n",
           t->name, XC_SKIP, t->n - 1, m[0].n_a, m[0].n_b, m[1].n_a, m[1].n_b,
           m[0].max_diff > m[1].max_diff ? m[0].max_diff : m[1].max_diff,
           (double)(m[0].sum_diff + m[1].sum_diff) / (m[0].n_a + m[1].n_a),
           c[0].max_diff > c[1].max_diff ? c[0].max_diff : c[1].max_diff,
           c[0].unmatched + c[1].unmatched, m[0].pairs, m[1].pairs);
    for (f = 0; f < 2; ++f) {
      if (!xc_pass(&m[f]))
        fail_msg("%s %s foot: %d ASF and %d BVH contacts, %d without a partner within %d frames "
                 "(largest difference %d)", t->name, f ? "right" : "left", m[f].n_a, m[f].n_b,
                 m[f].unmatched, XC_TOL, m[f].max_diff);
      assert_true(m[f].n_a >= 1); /* not vacuous: every foot strikes in every trial */
    }
    /* control: the criterion notices a 10-frame error */
    assert_false(xc_pass(&c[0]) && xc_pass(&c[1]));
  }
}

int tplvm_test_crosscheck(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_crosscheck_frames),
    cmocka_unit_test(test_crosscheck_root_path),
    cmocka_unit_test(test_crosscheck_contacts),
  };
  return cmocka_run_group_tests_name("crosscheck", tests, NULL, xc_teardown);
}
