/* Feature vectors: tplvm_features_* on CMU BVH files (when present) and on synthetic motions
   built here (Y-up, Z-up, X-up, and an ASF-like root with an axis frame and reversed order).
   Encode-decode round trips (with dropped channels, without normalisation, absolute root),
   the heading-invariant root features against a computation written here from their
   definition, invariance to a turn about the up axis and a horizontal shift, angle
   unwrapping across +-180, the normalisation statistics, and errors and allocator failures. */
#include "ref.h"

#define FT_PI 3.14159265358979323846

/* ---- reference helpers (rotation matrices: ref.h, row-major, column vectors, degrees) ---- */

static double ft_maxdiff(const double *a, const double *b, int n) {
  double d = 0.0;
  int i;
  for (i = 0; i < n; ++i)
    if (!(fabs(a[i] - b[i]) <= d)) d = fabs(a[i] - b[i]);
  return d;
}
/* a - b folded into (-180, 180] */
static double ang_diff(double a, double b) {
  double d = fmod(a - b, 360.0);
  if (d > 180.0) d -= 360.0;
  if (d <= -180.0) d += 360.0;
  return d;
}
static double wrap180(double a) { return ang_diff(a, 0.0); }

/* R = R_ax0(e0) R_ax1(e1) R_ax2(e2) */
static void euler_compose(const int *ax, const double *e, double *r) {
  double t[9];
  ref_rot3(ax[0], e[0], r);
  ref_rot3(ax[1], e[1], t);
  ref_m3mul(r, t, r);
  ref_rot3(ax[2], e[2], t);
  ref_m3mul(r, t, r);
}
/* Tait-Bryan angles of R for three distinct axes (i, j, k): R[i][k] = s sin e1 with s = +1
   for a cyclic order, -1 otherwise; checked by composing them back. */
static void euler_of(const double *r, const int *ax, double *e) {
  int i = ax[0], j = ax[1], k = ax[2];
  double s = ((j - i + 3) % 3 == 1) ? 1.0 : -1.0, v = s * r[i * 3 + k], back[9];
  if (v > 1.0) v = 1.0;
  if (v < -1.0) v = -1.0;
  e[1] = asin(v) * 180.0 / FT_PI;
  e[0] = atan2(-s * r[j * 3 + k], r[k * 3 + k]) * 180.0 / FT_PI;
  e[2] = atan2(-s * r[i * 3 + j], r[i * 3 + i]) * 180.0 / FT_PI;
  euler_compose(ax, e, back);
  if (ft_maxdiff(back, r, 9) > 1e-12) fail_msg("test Euler decomposition failed (near gimbal lock?)");
}

/* The world rotation of joint j relative to its parent, from the documented convention. */
static void joint_local(const tplvm_joint *jt, const double *fr, double *l) {
  double e[9], r[9], ct[9];
  int rc[6], n = 0, c;
  ref_m3eye(e);
  for (c = 0; c < jt->n_channels; ++c)
    if (jt->channel[c] >= TPLVM_CH_XROT) rc[n++] = c;
  for (c = 0; c < n; ++c) {
    int k = jt->rot_reversed ? rc[n - 1 - c] : rc[c];
    ref_rot3((int)jt->channel[k] - TPLVM_CH_XROT, fr[jt->first_channel + k], r);
    ref_m3mul(e, r, e);
  }
  ref_m3transpose(jt->axis, ct);
  ref_m3mul(jt->axis, e, l);
  ref_m3mul(l, ct, l);
}

/* ---- motions ---- */

static void free_motion(tplvm_motion *m) {
  if (!m) return;
  free(m->joints);
  free(m->motion);
  free(m);
}

static tplvm_motion *copy_motion(const tplvm_motion *m) {
  tplvm_motion *c = (tplvm_motion *)malloc(sizeof *c);
  size_t n = (size_t)m->n_frames * m->n_channels;
  *c = *m;
  memset(&c->ctx, 0, sizeof c->ctx);
  c->joints = (tplvm_joint *)malloc((size_t)m->n_joints * sizeof(tplvm_joint));
  memcpy(c->joints, m->joints, (size_t)m->n_joints * sizeof(tplvm_joint));
  c->motion = (double *)malloc((n + 1) * sizeof(double));
  memcpy(c->motion, m->motion, n * sizeof(double));
  return c;
}

static double skel_size(const tplvm_motion *m) {
  double s = 0.0;
  int j;
  for (j = 0; j < m->n_joints; ++j)
    s += sqrt(m->joints[j].offset[0] * m->joints[j].offset[0] +
              m->joints[j].offset[1] * m->joints[j].offset[1] +
              m->joints[j].offset[2] * m->joints[j].offset[2]);
  return s > 1.0 ? s : 1.0;
}

static void add_joint(tplvm_motion *m, const char *name, int parent, const double *off, int nch,
                      const tplvm_channel *ch) {
  tplvm_joint *jt = &m->joints[m->n_joints++];
  int c;
  memset(jt, 0, sizeof *jt);
  strcpy(jt->name, name);
  jt->parent = parent;
  memcpy(jt->offset, off, sizeof jt->offset);
  jt->n_channels = nch;
  for (c = 0; c < nch; ++c) jt->channel[c] = ch[c];
  jt->first_channel = m->n_channels;
  m->n_channels += nch;
  ref_m3eye(jt->axis);
}

enum { S_ROOT, S_SPINE, S_NECK, S_LLEG, S_KNEE, S_FOOT, S_RLEG, S_NJ = 7, S_NC = 22 };
#define S_KNEE_CH 15 /* the knee's one channel */
#define S_FOOTPOS_CH 16 /* the foot's position channel */

static const double KNEE_START[4] = {170.0, 179.0, -178.0, -170.0};

/* A synthetic motion with up axis u (0 x, 1 y, 2 z): the root walks a curve whose heading goes
   from h0 through +-180 at `rate` degrees a frame, tilted a little, the channels of the
   other joints swing widely, the knee's goes 170, 179, -178, -170, ... (stored folded into
   (-180, 180] as files have it). rot: the root's rotation channels (axes 0..2) in data order.
   asf: the root and the spine get an axis frame and the root ASF order. */
static tplvm_motion *make_synth(int u, const int *rot, int n_frames, double h0, double rate,
                                int asf, unsigned seed) {
  tplvm_motion *m = (tplvm_motion *)calloc(1, sizeof *m);
  tplvm_channel root_ch[6], ch[3];
  int fw = (u + 1) % 3, sd = (u + 2) % 3, f, c, ax[3];
  double o[3], px = 0.0, py = 0.0, ph[3] = {0.3, 1.1, 2.0};
  test_rng g;
  g.s = 0x9E3779B97F4A7C15ull ^ seed;
  m->joints = (tplvm_joint *)calloc(S_NJ, sizeof(tplvm_joint));
  m->frame_time = 1.0 / 30.0;
  m->length_unit = 1.0;
  for (c = 0; c < 3; ++c) root_ch[c] = (tplvm_channel)c;
  for (c = 0; c < 3; ++c) root_ch[3 + c] = (tplvm_channel)(TPLVM_CH_XROT + rot[c]);
#define OFF(a, b, cc) (o[u] = (a), o[fw] = (b), o[sd] = (cc), o)
  add_joint(m, "root", -1, OFF(0.9, 0.1, -0.2), 6, root_ch);
  ch[0] = TPLVM_CH_ZROT; ch[1] = TPLVM_CH_XROT; ch[2] = TPLVM_CH_YROT;
  add_joint(m, "spine", S_ROOT, OFF(0.5, 0.05, 0), 3, ch);
  ch[0] = TPLVM_CH_YROT; ch[1] = TPLVM_CH_XROT; ch[2] = TPLVM_CH_ZROT;
  add_joint(m, "neck", S_SPINE, OFF(0.6, 0, 0.02), 3, ch);
  m->joints[S_NECK].has_end = 1;
  m->joints[S_NECK].end_offset[u] = 0.2;
  ch[0] = TPLVM_CH_XROT; ch[1] = TPLVM_CH_YROT; ch[2] = TPLVM_CH_ZROT;
  add_joint(m, "lleg", S_ROOT, OFF(-0.1, 0, 0.15), 3, ch);
  ch[0] = TPLVM_CH_XROT;
  add_joint(m, "knee", S_LLEG, OFF(-0.45, 0.01, 0), 1, ch);
  ch[0] = TPLVM_CH_XPOS; ch[1] = TPLVM_CH_ZROT; ch[2] = TPLVM_CH_XROT;
  add_joint(m, "foot", S_KNEE, OFF(-0.45, 0, 0), 3, ch);
  m->joints[S_FOOT].has_end = 1;
  m->joints[S_FOOT].end_offset[fw] = 0.12;
  ch[0] = TPLVM_CH_ZROT; ch[1] = TPLVM_CH_YROT; ch[2] = TPLVM_CH_XROT;
  add_joint(m, "rleg", S_ROOT, OFF(-0.1, 0, -0.15), 3, ch);
#undef OFF
  assert_int_equal(m->n_channels, S_NC);
  assert_int_equal(m->joints[S_KNEE].first_channel, S_KNEE_CH);
  assert_int_equal(m->joints[S_FOOT].first_channel, S_FOOTPOS_CH);
  if (asf) {
    double a[9], b[9];
    ref_rot3(0, 12, a); ref_rot3(2, -30, b); ref_m3mul(a, b, m->joints[S_ROOT].axis);
    m->joints[S_ROOT].rot_reversed = 1;
    ref_rot3(1, 25, m->joints[S_SPINE].axis);
    m->joints[S_SPINE].rot_reversed = 1;
  }
  m->n_frames = n_frames;
  m->motion = (double *)malloc(((size_t)n_frames * S_NC + 1) * sizeof(double));
  for (c = 0; c < 3; ++c) ax[c] = rot[c];
  if (m->joints[S_ROOT].rot_reversed) { ax[0] = rot[2]; ax[2] = rot[0]; }
  for (f = 0; f < n_frames; ++f) {
    double *fr = m->motion + (size_t)f * S_NC, t = f * 0.05, h = h0 + rate * f, r[9], a[9], e[3];
    double ct[9], p[3], step = 0.04 + 0.01 * sin(t);
    /* R_root = R_up(h) R_fw(tilt) R_sd(tilt), then into the root's channels */
    ref_rot3(u, h, r);
    ref_rot3(fw, 8.0 * sin(1.3 * t + ph[0]), a);
    ref_m3mul(r, a, r);
    ref_rot3(sd, 6.0 * cos(0.7 * t + ph[1]), a);
    ref_m3mul(r, a, r);
    ref_m3transpose(m->joints[S_ROOT].axis, ct); /* E = C^T R C */
    ref_m3mul(ct, r, a);
    ref_m3mul(a, m->joints[S_ROOT].axis, a);
    euler_of(a, ax, e);
    if (m->joints[S_ROOT].rot_reversed)
      for (c = 0; c < 3; ++c) fr[3 + c] = e[2 - c];
    else
      for (c = 0; c < 3; ++c) fr[3 + c] = e[c];
    /* walk forward along the heading */
    px += step * cos(h * FT_PI / 180.0);
    py += step * sin(h * FT_PI / 180.0);
    p[fw] = 2.0 + px;
    p[sd] = -1.0 + py;
    p[u] = 0.9 + 0.03 * sin(2.0 * t + ph[2]);
    for (c = 0; c < 3; ++c) fr[c] = p[c] - m->joints[S_ROOT].offset[c];
    for (c = 6; c < S_NC; ++c) /* wide swings, stored folded as files have them */
      fr[c] = wrap180((60.0 + 9.0 * (c % 7)) * sin((0.4 + 0.1 * (c % 5)) * t + c) +
                      (c % 4 == 0 ? 150.0 : 0.0) + 0.5 * test_normal(&g));
    fr[S_KNEE_CH] = f < 4 ? KNEE_START[f] : wrap180(190.0 + 8.0 * (f - 3));
    fr[S_FOOTPOS_CH] = 0.05 * sin(t);
  }
  return m;
}

/* the same motion turned by deg about the up axis and shifted horizontally by (dfw, dsd) */
static tplvm_motion *turn_motion(const tplvm_motion *m, int u, double deg, double dfw,
                                 double dsd) {
  tplvm_motion *c = copy_motion(m);
  const tplvm_joint *root = &m->joints[0];
  int f, k, rc[3], n = 0, ax[3], pos_at[3] = {-1, -1, -1};
  double ru[9], ct[9];
  ref_rot3(u, deg, ru);
  ref_m3transpose(root->axis, ct);
  for (k = 0; k < root->n_channels; ++k) {
    if (root->channel[k] >= TPLVM_CH_XROT) rc[n++] = k;
    else pos_at[root->channel[k]] = root->first_channel + k;
  }
  assert_int_equal(n, 3);
  for (k = 0; k < 3; ++k) {
    int kk = root->rot_reversed ? rc[2 - k] : rc[k];
    ax[k] = (int)root->channel[kk] - TPLVM_CH_XROT;
  }
  for (f = 0; f < m->n_frames; ++f) {
    const double *src = m->motion + (size_t)f * m->n_channels;
    double *dst = c->motion + (size_t)f * m->n_channels, l[9], e[3], p[3];
    joint_local(root, src, l);
    ref_m3mul(ru, l, l);               /* R' = R_up(deg) R */
    ref_m3mul(ct, l, l);               /* E' = C^T R' C */
    ref_m3mul(l, root->axis, l);
    euler_of(l, ax, e);
    for (k = 0; k < 3; ++k) dst[root->first_channel + (root->rot_reversed ? rc[2 - k] : rc[k])] = e[k];
    for (k = 0; k < 3; ++k) p[k] = root->offset[k] + src[pos_at[k]];
    ref_m3vec(ru, p, p);              /* p' = R_up(deg) p + shift */
    p[(u + 1) % 3] += dfw;
    p[(u + 2) % 3] += dsd;
    for (k = 0; k < 3; ++k) dst[pos_at[k]] = p[k] - root->offset[k];
  }
  {
    double a[3 * 64], b[3 * 64], ra[9 * 64], rb[9 * 64];
    /* check: the turned root is R_up(deg) times the original one */
    assert_int_equal(tplvm_fk(m, m->motion, a, ra), TPLVM_OK);
    assert_int_equal(tplvm_fk(c, c->motion, b, rb), TPLVM_OK);
    ref_m3mul(ru, ra, ra);
    CHECK_LE(ft_maxdiff(ra, rb, 9), 1e-12, "turned root rotation");
  }
  return c;
}

/* ---- round trips ---- */

typedef struct rt_report {
  double rot, pos, fk, root_jump; /* worst: rotation channels (mod 360), positions, FK, step */
} rt_report;

/* Encode m with f, decode from its frame-0 root state (or start when given), and compare:
   non-root rotation channels mod 360, position channels, dropped channels against want_drop
   (when drop), root channels (absolute: as angles mod 360), world positions by tplvm_fk.
   want: the motion the decode should give (m unless given). */
static void round_trip(const tplvm_features *f, const tplvm_motion *m, const tplvm_motion *want,
                       const tplvm_root_state *start, int absolute, const unsigned char *drop,
                       const double *drop_mean, rt_report *rep) {
  int dim = tplvm_features_dim(f), nc = m->n_channels, T = m->n_frames, nj = m->n_joints, t, c, j;
  size_t ldy = (size_t)dim + 2, ldc = (size_t)nc + 1;
  double *y = (double *)malloc((size_t)T * ldy * sizeof(double));
  double *ch = (double *)malloc((size_t)T * ldc * sizeof(double));
  double *ref = (double *)malloc((size_t)nc * sizeof(double));
  double *pa = (double *)malloc(3 * (size_t)nj * sizeof(double)), *pb = (double *)malloc(3 * (size_t)nj * sizeof(double));
  double *ra = (double *)malloc(9 * (size_t)nj * sizeof(double)), *rb = (double *)malloc(9 * (size_t)nj * sizeof(double));
  double size = skel_size(m);
  tplvm_root_state s0;
  if (!want) want = m;
  assert_int_equal(tplvm_features_encode(f, m, y, ldy), TPLVM_OK);
  if (!absolute && !start) {
    assert_int_equal(tplvm_features_root_state(f, want, 0, &s0), TPLVM_OK);
    start = &s0;
  }
  assert_int_equal(tplvm_features_decode(f, T, y, ldy, absolute ? NULL : start, ch, ldc), TPLVM_OK);
  for (t = 0; t < T; ++t) {
    const double *o = want->motion + (size_t)t * nc, *d = ch + (size_t)t * ldc;
    memcpy(ref, o, (size_t)nc * sizeof(double));
    for (j = 0; j < nj; ++j) {
      const tplvm_joint *jt = &m->joints[j];
      for (c = 0; c < jt->n_channels; ++c) {
        int k = jt->first_channel + c, rotch = jt->channel[c] >= TPLVM_CH_XROT;
        double e;
        if (j == 0 && !absolute) {
          if (rotch) {
            if (t) rep->root_jump = fmax(rep->root_jump, fabs(d[k] - d[k - (ptrdiff_t)ldc]));
            continue; /* the root's angles: compared through FK */
          }
          e = fabs(d[k] - o[k]) / size; /* root position */
          rep->pos = fmax(rep->pos, e);
          continue;
        }
        if (drop && drop[k]) {
          e = fabs(d[k] - drop_mean[k]) / (1.0 + fabs(drop_mean[k]));
          rep->pos = fmax(rep->pos, e);
          ref[k] = drop_mean[k];
          continue;
        }
        e = rotch ? fabs(ang_diff(d[k], o[k])) : fabs(d[k] - o[k]) / size;
        if (rotch) rep->rot = fmax(rep->rot, e);
        else rep->pos = fmax(rep->pos, e);
      }
    }
    assert_int_equal(tplvm_fk(want, ref, pa, ra), TPLVM_OK);
    assert_int_equal(tplvm_fk(want, d, pb, rb), TPLVM_OK);
    rep->fk = fmax(rep->fk, ft_maxdiff(pa, pb, 3 * nj) / size);
    rep->fk = fmax(rep->fk, ft_maxdiff(ra, rb, 9 * nj));
  }
  free(y); free(ch); free(ref); free(pa); free(pb); free(ra); free(rb);
}

static void check_report(const rt_report *r, const char *what, double rot_tol) {
  CHECK_LE(r->rot, rot_tol, what);
  CHECK_LE(r->pos, 1e-9, what);
  CHECK_LE(r->fk, 1e-8, what);
}

static tplvm_features *make_features(const tplvm_features_desc *d, int n, tplvm_motion **ms) {
  tplvm_features *f = NULL;
  tplvm_result r = tplvm_features_create(NULL, d, n, (const tplvm_motion *const *)ms, &f);
  if (r != TPLVM_OK) fail_msg("tplvm_features_create: %s", tplvm_result_string(r));
  return f;
}

static void channel_means(int n, tplvm_motion **ms, double *mean) {
  int i, t, c, nc = ms[0]->n_channels;
  long total = 0;
  for (c = 0; c < nc; ++c) mean[c] = 0.0;
  for (i = 0; i < n; ++i)
    for (t = 0; t < ms[i]->n_frames; ++t, ++total)
      for (c = 0; c < nc; ++c) mean[c] += ms[i]->motion[(size_t)t * nc + c];
  for (c = 0; c < nc; ++c) mean[c] /= (double)total;
}

static void test_roundtrip_cmu(void **state) {
  static const char *names[3] = {"02/02_01", "07/07_01", "09/09_01"};
  tplvm_motion *ms[3];
  tplvm_features_desc d;
  tplvm_features *f;
  unsigned char drop[132];
  double mean[132];
  rt_report rep;
  int i, n = 0, c;
  (void)state;
  for (i = 0; i < 3; ++i) {
    tplvm_motion *m = test_load_cmu_bvh(names[i]);
    if (m) ms[n++] = m;
  }
  if (!n) skip();
  assert_int_equal(ms[0]->n_channels, 132);
  memset(&d, 0, sizeof d);
  /* default: heading-invariant root, normalised */
  f = make_features(&d, n, ms);
  assert_int_equal(tplvm_features_dim(f), 132 - 6 + 7);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < n; ++i) round_trip(f, ms[i], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "CMU, default", 1e-9);
  printf("  CMU (%d files) default: angles to %.2g deg, positions %.2g, FK %.2g\n", n, rep.rot,
         rep.pos, rep.fk);
  tplvm_features_destroy(f);
  /* drop every 5th non-root channel: they come back as their training mean */
  for (c = 0; c < 132; ++c) drop[c] = (unsigned char)(c >= 6 && c % 5 == 2);
  d.drop = drop;
  f = make_features(&d, n, ms);
  assert_int_equal(tplvm_features_dim(f), 132 - 6 + 7 - 25);
  channel_means(n, ms, mean);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < n; ++i) round_trip(f, ms[i], NULL, NULL, 0, drop, mean, &rep);
  check_report(&rep, "CMU, dropped channels", 1e-9);
  tplvm_features_destroy(f);
  /* no normalisation */
  d.drop = NULL;
  d.no_normalise = 1;
  f = make_features(&d, n, ms);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < n; ++i) round_trip(f, ms[i], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "CMU, no_normalise", 1e-9);
  tplvm_features_destroy(f);
  /* absolute root, with drops */
  d.no_normalise = 0;
  d.absolute_root = 1;
  drop[3] = 1; /* a root channel may be dropped in absolute mode */
  d.drop = drop;
  f = make_features(&d, n, ms);
  assert_int_equal(tplvm_features_dim(f), 132 - 25 - 1);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < n; ++i) round_trip(f, ms[i], NULL, NULL, 1, drop, mean, &rep);
  check_report(&rep, "CMU, absolute root with drops", 1e-9);
  tplvm_features_destroy(f);
  for (i = 0; i < n; ++i) tplvm_motion_destroy(ms[i]);
}

/* The raw (no_normalise) heading features of m against their definition computed here. */
static void check_raw_definition(const tplvm_features *f, const tplvm_motion *m, int u,
                                 const int *ax) {
  int T = m->n_frames, dim = tplvm_features_dim(f), fw = (u + 1) % 3, sd = (u + 2) % 3, t, c;
  double *y = (double *)malloc((size_t)T * dim * sizeof(double)), hp = 0.0, pp[3] = {0, 0, 0};
  double worst = 0.0;
  const tplvm_joint *root = &m->joints[0];
  assert_int_equal(tplvm_features_encode(f, m, y, (size_t)dim), TPLVM_OK);
  for (t = 0; t < T; ++t) {
    const double *fr = m->motion + (size_t)t * m->n_channels, *row = y + (size_t)t * dim;
    double r[9], ru[9], tilt[9], et[9], p[3], fa[3], h;
    tplvm_root_state st;
    joint_local(root, fr, r);
    fa[0] = r[fw]; fa[1] = r[3 + fw]; fa[2] = r[6 + fw]; /* the forward axis R e_fw */
    h = atan2(fa[sd], fa[fw]) * 180.0 / FT_PI;
    ref_rot3(u, -h, ru);
    ref_m3mul(ru, r, tilt);
    euler_compose(ax, row + 4, et);
    worst = fmax(worst, ft_maxdiff(et, tilt, 9));
    for (c = 0; c < 3; ++c) p[c] = root->offset[c] + fr[c];
    worst = fmax(worst, fabs(row[2] - p[u]));
    if (t) {
      double dfw = p[fw] - pp[fw], dsd = p[sd] - pp[sd], ch = cos(hp * FT_PI / 180.0),
             sh = sin(hp * FT_PI / 180.0);
      worst = fmax(worst, fabs(row[0] - (ch * dfw + sh * dsd)));
      worst = fmax(worst, fabs(row[1] - (-sh * dfw + ch * dsd)));
      worst = fmax(worst, fabs(row[3] - wrap180(h - hp)));
      if (t == 1) /* the first frame repeats the second's differences */
        for (c = 0; c < 4; ++c)
          if (c != 2) worst = fmax(worst, fabs(y[c] - row[c]));
    }
    assert_int_equal(tplvm_features_root_state(f, m, t, &st), TPLVM_OK);
    worst = fmax(worst, fabs(ang_diff(st.heading, h)));
    worst = fmax(worst, fabs(st.position[fw] - p[fw]) + fabs(st.position[sd] - p[sd]));
    /* the rest: channels in order, unwrapped */
    assert_int_equal(dim, 7 + m->n_channels - 6);
    for (c = 6; c < m->n_channels; ++c)
      worst = fmax(worst, c == S_FOOTPOS_CH ? fabs(row[7 + c - 6] - fr[c])
                                            : fabs(ang_diff(row[7 + c - 6], fr[c])));
    hp = h;
    memcpy(pp, p, sizeof p);
  }
  CHECK_LE(worst, 1e-9, "raw heading features against their definition");
  free(y);
}

static void test_roundtrip_synthetic(void **state) {
  static const int yxz[3] = {1, 0, 2}, zxy[3] = {2, 0, 1}, xyz[3] = {0, 1, 2}, zyx[3] = {2, 1, 0};
  tplvm_motion *ms[3];
  tplvm_features_desc d;
  tplvm_features *f;
  unsigned char drop[S_NC];
  double mean[S_NC];
  rt_report rep;
  int i, c;
  (void)state;
  memset(&d, 0, sizeof d);
  /* Y-up, root Y X Z; two motions, one heading through +-180 */
  ms[0] = make_synth(1, yxz, 150, 120.0, 1.3, 0, 1);
  ms[1] = make_synth(1, yxz, 90, -60.0, -2.1, 0, 2);
  f = make_features(&d, 2, ms);
  assert_int_equal(tplvm_features_dim(f), S_NC - 6 + 7);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < 2; ++i) round_trip(f, ms[i], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "synthetic Y-up", 1e-9);
  CHECK_LE(rep.root_jump, 20.0, "synthetic Y-up: decoded root angles continuous");
  tplvm_features_destroy(f);
  d.no_normalise = 1;
  f = make_features(&d, 2, ms);
  check_raw_definition(f, ms[0], 1, yxz);
  check_raw_definition(f, ms[1], 1, yxz);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < 2; ++i) round_trip(f, ms[i], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "synthetic Y-up, no_normalise", 1e-9);
  tplvm_features_destroy(f);
  /* dropped channels, including the foot's position channel */
  d.no_normalise = 0;
  for (c = 0; c < S_NC; ++c) drop[c] = (unsigned char)(c == 7 || c == S_KNEE_CH || c == S_FOOTPOS_CH);
  d.drop = drop;
  f = make_features(&d, 2, ms);
  assert_int_equal(tplvm_features_dim(f), S_NC - 6 + 7 - 3);
  channel_means(2, ms, mean);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < 2; ++i) round_trip(f, ms[i], NULL, NULL, 0, drop, mean, &rep);
  check_report(&rep, "synthetic Y-up, dropped channels", 1e-9);
  tplvm_features_destroy(f);
  /* absolute root */
  d.drop = NULL;
  d.absolute_root = 1;
  f = make_features(&d, 2, ms);
  assert_int_equal(tplvm_features_dim(f), S_NC);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < 2; ++i) round_trip(f, ms[i], NULL, NULL, 1, NULL, NULL, &rep);
  check_report(&rep, "synthetic Y-up, absolute root", 1e-9);
  tplvm_features_destroy(f);
  free_motion(ms[0]);
  free_motion(ms[1]);

  /* Z-up skeleton, root Z X Y, up = TPLVM_UP_Z */
  d.absolute_root = 0;
  d.up = TPLVM_UP_Z;
  ms[0] = make_synth(2, zxy, 160, 150.0, 1.7, 0, 3);
  ms[1] = make_synth(2, zxy, 70, 0.0, 0.4, 0, 4);
  f = make_features(&d, 2, ms);
  memset(&rep, 0, sizeof rep);
  for (i = 0; i < 2; ++i) round_trip(f, ms[i], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "synthetic Z-up", 1e-9);
  CHECK_LE(rep.root_jump, 20.0, "synthetic Z-up: decoded root angles continuous");
  tplvm_features_destroy(f);
  d.no_normalise = 1;
  f = make_features(&d, 2, ms);
  check_raw_definition(f, ms[0], 2, zxy);
  tplvm_features_destroy(f);
  free_motion(ms[0]);
  free_motion(ms[1]);

  /* X-up, root X Y Z */
  d.no_normalise = 0;
  d.up = TPLVM_UP_X;
  ms[0] = make_synth(0, xyz, 120, -170.0, -1.1, 0, 5);
  f = make_features(&d, 1, ms);
  memset(&rep, 0, sizeof rep);
  round_trip(f, ms[0], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "synthetic X-up", 1e-9);
  tplvm_features_destroy(f);
  d.no_normalise = 1;
  f = make_features(&d, 1, ms);
  check_raw_definition(f, ms[0], 0, xyz);
  tplvm_features_destroy(f);
  free_motion(ms[0]);

  /* ASF-like root (axis frame, reversed order), Y-up */
  d.no_normalise = 0;
  d.up = TPLVM_UP_Y;
  ms[0] = make_synth(1, zyx, 130, 100.0, 2.0, 1, 6);
  f = make_features(&d, 1, ms);
  memset(&rep, 0, sizeof rep);
  round_trip(f, ms[0], NULL, NULL, 0, NULL, NULL, &rep);
  check_report(&rep, "synthetic ASF-like root", 1e-9);
  tplvm_features_destroy(f);
  {
    tplvm_motion *b = NULL;
    assert_int_equal(tplvm_motion_to_bvh(&ms[0]->ctx, ms[0], TPLVM_UNIT_KEEP, &b), TPLVM_OK); /* and its BVH conversion */
    ms[1] = b;
    f = make_features(&d, 1, ms + 1);
    memset(&rep, 0, sizeof rep);
    round_trip(f, b, NULL, NULL, 0, NULL, NULL, &rep);
    check_report(&rep, "synthetic ASF-like, converted to BVH", 1e-9);
    tplvm_features_destroy(f);
    tplvm_motion_destroy(b);
  }
  free_motion(ms[0]);
}

/* ---- heading invariance ---- */

static void heading_case(tplvm_motion *m, int u, const char *what) {
  tplvm_motion *r = turn_motion(m, u, 37.0, 3.5, -1.25), *ms[1];
  tplvm_features_desc d;
  tplvm_features *f;
  tplvm_root_state s0, s1;
  int dim, T = m->n_frames;
  double *ya, *yb, diff;
  rt_report rep;
  memset(&d, 0, sizeof d);
  d.up = u == 1 ? TPLVM_UP_Y : u == 2 ? TPLVM_UP_Z : TPLVM_UP_X;
  ms[0] = m;
  f = make_features(&d, 1, ms);
  dim = tplvm_features_dim(f);
  ya = (double *)malloc((size_t)T * dim * sizeof(double));
  yb = (double *)malloc((size_t)T * dim * sizeof(double));
  assert_int_equal(tplvm_features_encode(f, m, ya, (size_t)dim), TPLVM_OK);
  assert_int_equal(tplvm_features_encode(f, r, yb, (size_t)dim), TPLVM_OK);
  diff = ft_maxdiff(ya, yb, T * dim);
  CHECK_LE(diff, 1e-9, what);
  /* the root states differ by the turn */
  assert_int_equal(tplvm_features_root_state(f, m, 0, &s0), TPLVM_OK);
  assert_int_equal(tplvm_features_root_state(f, r, 0, &s1), TPLVM_OK);
  CHECK_LE(fabs(ang_diff(s1.heading, s0.heading + 37.0)), 1e-9, what);
  /* decoding from the turned start gives the turned motion */
  memset(&rep, 0, sizeof rep);
  round_trip(f, m, r, &s1, 0, NULL, NULL, &rep);
  check_report(&rep, what, 1e-9);
  tplvm_features_destroy(f);
  free(ya);
  free(yb);
  free_motion(r);
}

static void test_heading_invariance(void **state) {
  static const int yxz[3] = {1, 0, 2}, zxy[3] = {2, 0, 1};
  tplvm_motion *m, *c;
  (void)state;
  m = make_synth(1, yxz, 120, 160.0, 1.5, 0, 11);
  heading_case(m, 1, "synthetic Y-up turned by 37 degrees");
  free_motion(m);
  m = make_synth(2, zxy, 120, -20.0, -1.5, 0, 12);
  heading_case(m, 2, "synthetic Z-up turned by 37 degrees");
  free_motion(m);
  m = make_synth(1, zxy, 100, 10.0, 2.5, 1, 13);
  heading_case(m, 1, "synthetic ASF-like root turned by 37 degrees");
  free_motion(m);
  m = test_load_cmu_bvh("08/08_01");
  if (!m) skip();
  c = copy_motion(m);
  tplvm_motion_destroy(m);
  heading_case(c, 1, "CMU 08_01 turned by 37 degrees");
  free_motion(c);
}

/* ---- wrap-around ---- */

static void test_wraparound(void **state) {
  static const int yxz[3] = {1, 0, 2};
  tplvm_motion *m = make_synth(1, yxz, 100, 150.0, 1.5, 0, 21), *ms[1];
  tplvm_features_desc d;
  tplvm_features *f;
  int dim, T = m->n_frames, t, kf, crossed_pos = 0, crossed_neg = 0, pass;
  double *y, *mean, *scale, jump = 0.0, dh = 0.0, want;
  (void)state;
  ms[0] = m;
  for (pass = 0; pass < 2; ++pass) { /* normalised and not */
    memset(&d, 0, sizeof d);
    d.no_normalise = pass;
    f = make_features(&d, 1, ms);
    dim = tplvm_features_dim(f);
    kf = 7 + S_KNEE_CH - 6; /* the knee's feature */
    y = (double *)malloc((size_t)T * dim * sizeof(double));
    mean = (double *)malloc((size_t)dim * sizeof(double));
    scale = (double *)malloc((size_t)dim * sizeof(double));
    assert_int_equal(tplvm_features_encode(f, m, y, (size_t)dim), TPLVM_OK);
    assert_int_equal(tplvm_features_normalisation(f, mean, scale), TPLVM_OK);
    for (t = 0; t < T; ++t) {
      double v = y[(size_t)t * dim + kf] * scale[kf] + mean[kf];
      want = t < 4 ? (t == 0 ? 170.0 : t == 1 ? 179.0 : t == 2 ? 182.0 : 190.0) : 190.0 + 8.0 * (t - 3);
      CHECK_LE(fabs(v - want), 1e-9, "knee: 170, 179, -178, -170, ... unwrapped");
      if (t) {
        double prev = y[(size_t)(t - 1) * dim + kf] * scale[kf] + mean[kf];
        jump = fmax(jump, fabs(v - prev));
        dh = fmax(dh, fabs(y[(size_t)t * dim + 3] * scale[3] + mean[3]));
      }
    }
    CHECK_LE(jump, 180.0, "knee: largest step between frames");
    CHECK_LE(dh, 2.0, "d_heading while the heading crosses +-180 (1.5 degrees a frame)");
    free(y); free(mean); free(scale);
    tplvm_features_destroy(f);
  }
  /* the motion's heading did cross +-180 */
  for (t = 0; t < T; ++t) {
    double h = 150.0 + 1.5 * t;
    if (h > 175.0 && h < 180.0) crossed_pos = 1;
    if (h > 180.0 && h < 185.0) crossed_neg = 1;
  }
  assert_true(crossed_pos && crossed_neg);
  { /* the stored root angles do jump by ~360 (the heading channel is folded) */
    double big = 0.0;
    for (t = 1; t < T; ++t) big = fmax(big, fabs(m->motion[t * S_NC + 3] - m->motion[(t - 1) * S_NC + 3]));
    assert_true(big > 300.0);
  }
  free_motion(m);
}

/* ---- normalisation ---- */

static void norm_case(int n, tplvm_motion **ms, const tplvm_features_desc *desc, const char *what) {
  tplvm_features_desc d = *desc;
  tplvm_features *fn, *fr;
  int dim, i, t, c, nconst = 0;
  long total = 0;
  double *mean, *scale, *s1, *s2, *m1, *m2, *y, *raw;
  fn = make_features(&d, n, ms);
  d.no_normalise = 1;
  fr = make_features(&d, n, ms);
  dim = tplvm_features_dim(fn);
  assert_int_equal(tplvm_features_dim(fr), dim);
  mean = (double *)calloc((size_t)dim, sizeof(double));
  scale = (double *)calloc((size_t)dim, sizeof(double));
  s1 = (double *)calloc((size_t)dim, sizeof(double));
  s2 = (double *)calloc((size_t)dim, sizeof(double));
  m1 = (double *)calloc((size_t)dim, sizeof(double));
  m2 = (double *)calloc((size_t)dim, sizeof(double));
  assert_int_equal(tplvm_features_normalisation(fr, mean, scale), TPLVM_OK);
  for (c = 0; c < dim; ++c) assert_true(mean[c] == 0.0 && scale[c] == 1.0);
  assert_int_equal(tplvm_features_normalisation(fn, mean, scale), TPLVM_OK);
  for (i = 0; i < n; ++i) total += ms[i]->n_frames;
  /* means, then centred second moments, of the raw and of the normalised features */
  for (i = 0; i < 2 * n; ++i) {
    const tplvm_motion *m = ms[i % n];
    int T = m->n_frames;
    y = (double *)malloc((size_t)T * dim * sizeof(double));
    raw = (double *)malloc((size_t)T * dim * sizeof(double));
    assert_int_equal(tplvm_features_encode(fn, m, y, (size_t)dim), TPLVM_OK);
    assert_int_equal(tplvm_features_encode(fr, m, raw, (size_t)dim), TPLVM_OK);
    for (t = 0; t < T; ++t)
      for (c = 0; c < dim; ++c) {
        double v = raw[(size_t)t * dim + c], w = y[(size_t)t * dim + c];
        if (i < n) {
          s1[c] += v / (double)total;
          m1[c] += w / (double)total;
          CHECK_LE(fabs(w - (v - mean[c]) / scale[c]), 1e-9, what);
        } else {
          s2[c] += (v - s1[c]) * (v - s1[c]) / (double)total;
          m2[c] += (w - m1[c]) * (w - m1[c]) / (double)total;
        }
      }
    free(y);
    free(raw);
  }
  for (c = 0; c < dim; ++c) {
    double sd = sqrt(s2[c]);
    CHECK_LE(fabs(mean[c] - s1[c]), 1e-9 * (1.0 + fabs(s1[c])), what);
    CHECK_LE(fabs(m1[c]), 1e-9, what);
    if (sd > 1e-6 * (1.0 + fabs(s1[c]))) {
      CHECK_LE(fabs(scale[c] - sd) / sd, 1e-9, what);
      CHECK_LE(fabs(sqrt(m2[c]) - 1.0), 1e-9, what);
    } else if (sd < 1e-10 * (1.0 + fabs(s1[c]))) { /* constant */
      ++nconst;
      assert_true(scale[c] == 1.0);
      CHECK_LE(sqrt(m2[c]), 1e-10 * (1.0 + fabs(s1[c])), what);
    } else { /* nearly constant: either rule is fine */
      assert_true(scale[c] == 1.0 || fabs(scale[c] - sd) <= 1e-9 * sd);
    }
  }
  printf("  %s: %d features, %d constant\n", what, dim, nconst);
  free(mean); free(scale); free(s1); free(s2); free(m1); free(m2);
  tplvm_features_destroy(fn);
  tplvm_features_destroy(fr);
}

static void test_normalisation(void **state) {
  static const int yxz[3] = {1, 0, 2};
  tplvm_motion *ms[3];
  tplvm_features_desc d;
  int i, n = 0;
  (void)state;
  memset(&d, 0, sizeof d);
  ms[0] = make_synth(1, yxz, 80, 30.0, 1.0, 0, 31);
  ms[1] = make_synth(1, yxz, 50, -100.0, -3.0, 0, 32);
  for (i = 0; i < 50; ++i) ms[1]->motion[i * S_NC + 10] = 12.5; /* a constant channel */
  for (i = 0; i < 80; ++i) ms[0]->motion[i * S_NC + 10] = 12.5;
  norm_case(2, ms, &d, "synthetic, heading root");
  d.absolute_root = 1;
  norm_case(2, ms, &d, "synthetic, absolute root");
  free_motion(ms[0]);
  free_motion(ms[1]);
  d.absolute_root = 0;
  ms[0] = test_load_cmu_bvh("12/12_01");
  if (ms[0]) ++n;
  ms[n] = test_load_cmu_bvh("13/13_11");
  if (ms[n]) ++n;
  if (!n) skip();
  norm_case(n, ms, &d, "CMU");
  for (i = 0; i < n; ++i) tplvm_motion_destroy(ms[i]);
}

/* A CMU-like root (Z Y X channels, Y up) facing +-x has its Y channel near +-90, the gimbal
   lock of its own Euler order, which the decode has to solve for. Exactly at the lock any split
   is right; a hair away the pose is still well defined and must come back. */
static void test_gimbal_root(void **state) {
  static const int zyx[3] = {2, 1, 0};
  static const double away[] = {1e-2, 1e-3, 1e-4, 8e-5, 5e-5, 1e-5, 1e-6, 1e-7, 0};
  const int na = (int)(sizeof away / sizeof away[0]), T = 4 * na;
  tplvm_motion *m = make_synth(1, zyx, T, 0.0, 0.0, 0, 51), *ms[1];
  tplvm_features_desc d;
  tplvm_features *f;
  rt_report rep;
  int t;
  (void)state;
  for (t = 0; t < T; ++t) { /* realistic small tilts and large ones, facing +x and -x */
    double *fr = m->motion + (size_t)t * S_NC, big = (t / na) % 2 ? 1.0 : 0.0;
    fr[3] = big ? 30.0 : 3.0;
    fr[4] = (t / (2 * na) ? -1.0 : 1.0) * (90.0 - away[t % na]);
    fr[5] = big ? -50.0 : -4.0;
  }
  memset(&d, 0, sizeof d);
  ms[0] = m;
  f = make_features(&d, 1, ms);
  memset(&rep, 0, sizeof rep);
  round_trip(f, m, NULL, NULL, 0, NULL, NULL, &rep);
  if (rep.fk > 1e-8)
    printf("  root Z Y X near (z, +-90, x): decoded poses off by %.3g of the skeleton size\n", rep.fk),
        fflush(stdout);
  tplvm_features_destroy(f);
  free_motion(m);
  check_report(&rep, "CMU-like root near its gimbal lock", 1e-9);
}

/* ---- errors ---- */

static void test_errors(void **state) {
  static const int yxz[3] = {1, 0, 2};
  tplvm_motion *m = make_synth(1, yxz, 20, 0.0, 1.0, 0, 41), *o = make_synth(1, yxz, 10, 0.0, 1.0, 0, 42);
  tplvm_motion *ms[2], bad;
  tplvm_features *f = NULL, *sentinel = (tplvm_features *)(void *)&bad, *out;
  tplvm_features_desc d;
  tplvm_joint badj[S_NJ];
  tplvm_root_state st;
  unsigned char drop[S_NC];
  double y[20 * 40], ch[20 * S_NC], sch[20 * S_NC];
  test_alloc al;
  tplvm_context ctx;
  long k, calls;
  int dim, c;
  (void)state;
  memset(&d, 0, sizeof d);
  ms[0] = m;
  ms[1] = o;
#define EXPECT_CREATE(n, list, code)                                                   \
  do {                                                                                 \
    out = sentinel;                                                                    \
    assert_int_equal(tplvm_features_create(NULL, &d, (n), (const tplvm_motion *const *)(list), &out), (code)); \
    assert_true(out == sentinel);                                                      \
  } while (0)
  EXPECT_CREATE(0, ms, TPLVM_ERR_INVALID_SIZE);
  EXPECT_CREATE(-1, ms, TPLVM_ERR_INVALID_SIZE);
  EXPECT_CREATE(2, NULL, TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_create(NULL, NULL, 2, (const tplvm_motion *const *)ms, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_create(NULL, &d, 2, (const tplvm_motion *const *)ms, NULL), TPLVM_ERR_NULL_ARGUMENT);
  /* bad options */
  d.up = (tplvm_up_axis)3;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_ENUM);
  d.up = (tplvm_up_axis)-1;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_ENUM);
  d.up = TPLVM_UP_Y;
  d.absolute_root = 2;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_FLAG);
  d.absolute_root = 0;
  d.no_normalise = -1;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_FLAG);
  d.no_normalise = 0;
  /* dropping a root channel in heading mode; every channel in absolute mode */
  memset(drop, 0, sizeof drop);
  drop[1] = 1;
  d.drop = drop;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_DROP);
  drop[1] = 0;
  drop[4] = 1;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_DROP);
  memset(drop, 1, sizeof drop);
  d.absolute_root = 1;
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_DROP);
  d.absolute_root = 0;
  d.drop = NULL;
  /* skeleton mismatch: another channel type, another channel count, another parent */
  memcpy(badj, o->joints, sizeof badj);
  o->joints[S_SPINE].channel[1] = TPLVM_CH_YROT;
  EXPECT_CREATE(2, ms, TPLVM_ERR_SKELETON_MISMATCH);
  memcpy(o->joints, badj, sizeof badj);
  o->n_channels = S_NC - 1;
  o->joints[S_RLEG].n_channels = 2;
  EXPECT_CREATE(2, ms, TPLVM_ERR_SKELETON_MISMATCH);
  o->n_channels = S_NC;
  memcpy(o->joints, badj, sizeof badj);
  o->joints[S_RLEG].parent = S_SPINE;
  EXPECT_CREATE(2, ms, TPLVM_ERR_SKELETON_MISMATCH);
  memcpy(o->joints, badj, sizeof badj);
  o->n_joints = S_NJ - 1; /* its channels no longer add up: malformed rather than different */
  EXPECT_CREATE(2, ms, TPLVM_ERR_INVALID_SKELETON);
  o->n_joints = S_NJ;
  /* NaN in a motion */
  o->motion[5 * S_NC + 9] = NAN;
  EXPECT_CREATE(2, ms, TPLVM_ERR_NOT_FINITE);
  o->motion[5 * S_NC + 9] = 1.0;
  o->motion[9 * S_NC + 1] = INFINITY; /* in a root channel */
  EXPECT_CREATE(2, ms, TPLVM_ERR_NOT_FINITE);
  o->motion[9 * S_NC + 1] = 0.0;
  /* no frames at all */
  {
    int nf = m->n_frames;
    m->n_frames = 0;
    EXPECT_CREATE(1, ms, TPLVM_ERR_INVALID_SIZE);
    m->n_frames = nf;
  }
  /* a root with only rotation channels, or a repeated one, in heading mode */
  {
    tplvm_motion *r = copy_motion(m), *rl[1];
    rl[0] = r;
    for (c = 0; c < 3; ++c) r->joints[0].channel[c] = (tplvm_channel)(TPLVM_CH_XROT + c);
    r->joints[0].n_channels = 3;
    for (c = 1; c < S_NJ; ++c) r->joints[c].first_channel -= 3;
    r->n_channels = S_NC - 3;
    EXPECT_CREATE(1, rl, TPLVM_ERR_ROOT_CHANNELS);
    d.absolute_root = 1; /* fine with the root kept as it is */
    out = NULL;
    assert_int_equal(tplvm_features_create(NULL, &d, 1, (const tplvm_motion *const *)rl, &out), TPLVM_OK);
    assert_int_equal(tplvm_features_root_state(out, r, 0, &st), TPLVM_ERR_ROOT_CHANNELS);
    tplvm_features_destroy(out);
    d.absolute_root = 0;
    free_motion(r);
    r = copy_motion(m);
    rl[0] = r;
    r->joints[0].channel[5] = r->joints[0].channel[3];
    EXPECT_CREATE(1, rl, TPLVM_ERR_ROOT_CHANNELS);
    free_motion(r);
  }
  /* a working one, then encode / root_state / decode errors with outputs untouched */
  f = make_features(&d, 2, ms);
  dim = tplvm_features_dim(f);
  assert_true(dim <= 40);
  assert_int_equal(tplvm_features_dim(NULL), 0);
  o->joints[S_SPINE].channel[1] = TPLVM_CH_YROT;
  for (k = 0; k < 20 * 40; ++k) y[k] = -55.0;
  assert_int_equal(tplvm_features_encode(f, o, y, (size_t)dim), TPLVM_ERR_SKELETON_MISMATCH);
  assert_int_equal(tplvm_features_root_state(f, o, 0, &st), TPLVM_ERR_SKELETON_MISMATCH);
  memcpy(o->joints, badj, sizeof badj);
  o->motion[3 * S_NC + 12] = NAN;
  assert_int_equal(tplvm_features_encode(f, o, y, (size_t)dim), TPLVM_ERR_NOT_FINITE);
  o->motion[3 * S_NC + 12] = 0.0;
  assert_int_equal(tplvm_features_encode(f, o, y, (size_t)dim - 1), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_features_encode(NULL, o, y, (size_t)dim), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_encode(f, NULL, y, (size_t)dim), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_encode(f, o, NULL, (size_t)dim), TPLVM_ERR_NULL_ARGUMENT);
  for (k = 0; k < 20 * 40; ++k) assert_true(y[k] == -55.0);
  assert_int_equal(tplvm_features_root_state(f, o, -1, &st), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_features_root_state(f, o, o->n_frames, &st), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_features_root_state(f, o, 0, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_normalisation(f, NULL, y), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_encode(f, m, y, (size_t)dim), TPLVM_OK);
  for (k = 0; k < 20 * S_NC; ++k) sch[k] = ch[k] = -66.0;
  assert_int_equal(tplvm_features_decode(f, 0, y, (size_t)dim, NULL, ch, S_NC), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_features_decode(f, 20, y, (size_t)dim - 1, NULL, ch, S_NC), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_features_decode(f, 20, y, (size_t)dim, NULL, ch, S_NC - 1), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_features_decode(NULL, 20, y, (size_t)dim, NULL, ch, S_NC), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_decode(f, 20, NULL, (size_t)dim, NULL, ch, S_NC), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_features_decode(f, 20, y, (size_t)dim, NULL, NULL, S_NC), TPLVM_ERR_NULL_ARGUMENT);
  y[17 * dim + 5] = NAN;
  assert_int_equal(tplvm_features_decode(f, 20, y, (size_t)dim, NULL, ch, S_NC), TPLVM_ERR_NOT_FINITE);
  y[17 * dim + 5] = 0.0;
  st.position[0] = st.position[1] = st.position[2] = 0.0;
  st.heading = NAN;
  assert_int_equal(tplvm_features_decode(f, 20, y, (size_t)dim, &st, ch, S_NC), TPLVM_ERR_NOT_FINITE);
  assert_memory_equal(ch, sch, sizeof ch);
  tplvm_features_destroy(f);
  tplvm_features_destroy(NULL);

  /* allocator failures in create: no leak, *out untouched */
  for (k = 1; k < 20; ++k) {
    tplvm_result r;
    ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
    al.fail_at = k;
    out = sentinel;
    r = tplvm_features_create(&ctx, &d, 2, (const tplvm_motion *const *)ms, &out);
    if (r == TPLVM_OK) {
      assert_true(k > 1);
      break;
    }
    assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
    assert_true(out == sentinel);
    assert_int_equal(al.live, 0);
  }
  assert_true(k < 20);
  /* the object lives on the counting allocator: decode allocates nothing */
  assert_int_equal(tplvm_features_encode(out, m, y, (size_t)dim), TPLVM_OK);
  calls = al.calls;
  assert_int_equal(al.live, 1);
  assert_int_equal(tplvm_features_decode(out, 20, y, (size_t)dim, NULL, ch, S_NC), TPLVM_OK);
  assert_int_equal(tplvm_features_root_state(out, m, 3, &st), TPLVM_OK);
  assert_int_equal(tplvm_features_decode(out, 20, y, (size_t)dim, &st, ch, S_NC), TPLVM_OK);
  assert_int_equal(al.calls, calls);
  assert_int_equal(al.live, 1);
  tplvm_features_destroy(out);
  assert_int_equal(al.live, 0);
  /* the failures left nothing allocated on the default allocator either: error paths only */
  free_motion(m);
  free_motion(o);
#undef EXPECT_CREATE
}

int tplvm_test_features(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_roundtrip_cmu),
    cmocka_unit_test(test_roundtrip_synthetic),
    cmocka_unit_test(test_heading_invariance),
    cmocka_unit_test(test_wraparound),
    cmocka_unit_test(test_normalisation),
    cmocka_unit_test(test_gimbal_root),
    cmocka_unit_test(test_errors),
  };
  return cmocka_run_group_tests_name("features", tests, NULL, NULL);
}
