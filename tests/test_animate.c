/* Character animation from constraints (tplvm_animate, paper Sec. 5.2, Eqs. 10-12) on
   procedural walks exported as BVH (examples/gait.h, Z up, metres), with a small GPDM on their
   heading-invariant features:
     - the gradient of tplvm_animate_objective against finite differences (mu = 0 and mu > 0,
       joint and end-site constraints, at a perturbed point), and its constraint term against
       forward kinematics of the decoded sequence computed here (also with a root offset, and
       on a CMU BVH walk - Y up - when the data folder is there);
     - solves from the heel-strike contacts of held-out walks (speeds and a style not in
       training): the residuals recomputed here by decoding and tplvm_fk, the joint-angle error
       against a nearest-neighbour baseline, the reported terms against the objective and
       against the documented terms computed through the public prediction functions;
     - tplvm_motion_create and a BVH round trip of a result;
     - every documented error with untouched outputs, and allocation-failure sweeps. */
#include "ref.h"
#include "gait_motion.h"
#include <time.h>

#define AN_NSEQ 3
#define AN_Q 3
#define AN_MAXJ 64

static int an_joint(const tplvm_motion *m, const char *name) {
  int j = tplvm_motion_find_joint(m, name);
  if (j < 0) fail_msg("joint %s not found", name);
  return j;
}

/* World position of a constraint's point at one frame of channels, by tplvm_fk. */
static void an_point(const tplvm_motion *sk, const double *frame, const tplvm_constraint *k,
                     double *p) {
  double pos[3 * AN_MAXJ], rot[9 * AN_MAXJ];
  assert_true(sk->n_joints <= AN_MAXJ);
  assert_int_equal(tplvm_fk(sk, frame, pos, rot), TPLVM_OK);
  if (k->end_site) assert_int_equal(tplvm_fk_end(sk, pos, rot, k->joint, p), TPLVM_OK);
  else memcpy(p, pos + 3 * k->joint, 3 * sizeof(double));
}

/* a - b folded into (-180, 180] */
static double an_wrap(double a, double b) {
  double d = fmod(a - b, 360.0);
  if (d > 180.0) d -= 360.0;
  if (d <= -180.0) d += 360.0;
  return d;
}

/* Sum of squared errors (degrees^2) over the non-root rotation channels of T frames, and
   their count. */
static double an_angle_sse(const tplvm_motion *sk, const double *a, size_t lda, const double *b,
                           size_t ldb, int T, int *count) {
  double s = 0.0;
  int t, j, c;
  *count = 0;
  for (t = 0; t < T; ++t)
    for (j = 1; j < sk->n_joints; ++j)
      for (c = 0; c < sk->joints[j].n_channels; ++c) {
        int k = sk->joints[j].first_channel + c;
        double e;
        if (sk->joints[j].channel[c] < TPLVM_CH_XROT) continue;
        e = an_wrap(a[(size_t)t * lda + k], b[(size_t)t * ldb + k]);
        s += e * e;
        ++*count;
      }
  return s;
}

/* ---- the fixture: three training walks, their features and a fitted GPDM ---------------- */

typedef struct an_fixture {
  int ready, failed, n, d, len[AN_NSEQ];
  tplvm_motion *train[AN_NSEQ];
  tplvm_features *fe;
  double *y;        /* n x d features */
  double *xl;       /* n x Q latent points */
  double *mean, *scale; /* the model's normalisation */
  tplvm_gplvm *m;
  int lheel, ltoe, rheel, rtoe, lelbow, head, hips, lknee;
} an_fixture;
static an_fixture AF;

static const double AN_SPEEDS[AN_NSEQ] = {1.0, 1.3, 1.6};

static const an_fixture *an_fitted(void) {
  an_fixture *F = &AF;
  tplvm_features_desc fd;
  tplvm_gplvm_desc gd;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_result r;
  int s, frames = test_quick() ? 36 : 50;
  if (F->ready) return F;
  assert_false(F->failed);
  F->failed = 1;
  F->n = 0;
  for (s = 0; s < AN_NSEQ; ++s) {
    gait_style st;
    gait_default_style(GAIT_WALK, AN_SPEEDS[s], &st);
    F->train[s] = test_gait_motion(NULL, &st, frames, 11 + s, 0.7 * s, 0.3, NULL, NULL);
    F->len[s] = frames;
    F->n += frames;
  }
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z;
  assert_int_equal(tplvm_features_create(NULL, &fd, AN_NSEQ, (const tplvm_motion *const *)F->train, &F->fe), TPLVM_OK);
  F->d = tplvm_features_dim(F->fe);
  F->y = dalloc((size_t)F->n * F->d);
  for (s = 0; s < AN_NSEQ; ++s)
    assert_int_equal(tplvm_features_encode(F->fe, F->train[s], F->y + (size_t)s * frames * F->d, (size_t)F->d), TPLVM_OK);
  memset(&gd, 0, sizeof gd);
  gd.n = F->n;
  gd.d = F->d;
  gd.q = AN_Q;
  gd.y = F->y;
  gd.dynamics.n_sequences = AN_NSEQ;
  gd.dynamics.seq_length = F->len;
  gd.dynamics.balanced = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &gd, &F->m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = test_quick() ? 60 : 150;
  r = tplvm_gplvm_fit(F->m, &prm, NULL, NULL, &rep);
  assert_true(r > 0);
  printf("  animate fixture: GPDM on %d procedural walks (%.1f, %.1f, %.1f m/s) x %d frames, "
         "D = %d features, Q = %d, %d iterations (%s)\n", AN_NSEQ, AN_SPEEDS[0], AN_SPEEDS[1],
         AN_SPEEDS[2], frames, F->d, AN_Q, rep.iterations, tplvm_result_string(r));
  F->xl = dalloc((size_t)F->n * AN_Q);
  assert_int_equal(tplvm_gplvm_latent(F->m, F->xl, AN_Q), TPLVM_OK);
  F->mean = dalloc((size_t)F->d);
  F->scale = dalloc((size_t)F->d);
  assert_int_equal(tplvm_gplvm_normalisation(F->m, F->mean, F->scale), TPLVM_OK);
  F->lheel = an_joint(F->train[0], "LeftHeel");
  F->ltoe = an_joint(F->train[0], "LeftToe");
  F->rheel = an_joint(F->train[0], "RightHeel");
  F->rtoe = an_joint(F->train[0], "RightToe");
  F->lelbow = an_joint(F->train[0], "LeftElbow");
  F->head = an_joint(F->train[0], "Head");
  F->hips = an_joint(F->train[0], "Hips");
  F->lknee = an_joint(F->train[0], "LeftKnee");
  assert_false(F->train[0]->joints[F->hips].has_end);
  assert_false(F->train[0]->joints[F->lknee].has_end);
  assert_true(F->train[0]->joints[F->lheel].has_end);
  assert_true(F->train[0]->joints[F->lelbow].has_end);
  F->failed = 0;
  F->ready = 1;
  return F;
}

/* ---- packed vectors, the objective as an evaluate callback ------------------------------ */

static tplvm_real an_eval_mu;

static tplvm_real an_eval(void *user, const tplvm_real *v, tplvm_real *g, int n) {
  double f;
  (void)n;
  if (tplvm_animate_objective((const tplvm_animate_desc *)user, v, an_eval_mu, &f, g) != TPLVM_OK) return NAN;
  return f;
}

/* The objective as a function of one block of the packed vector (the rest held at v), so
   that each block's gradient is checked normwise on its own scale: the features' gradient
   (the smoothing term weights constant features by 1e6) would otherwise hide the others. */
typedef struct an_block {
  const tplvm_animate_desc *ad;
  double *v;
  int off;
  double mu;
} an_block;

static tplvm_real an_block_eval(void *user, const tplvm_real *b, tplvm_real *g, int n) {
  an_block *B = (an_block *)user;
  int D = tplvm_features_dim(B->ad->features), nv = B->ad->T * (D + AN_Q) + 3;
  double f, *full = g ? dalloc((size_t)nv) : NULL;
  tplvm_result r;
  memcpy(B->v + B->off, b, (size_t)n * sizeof(double));
  r = tplvm_animate_objective(B->ad, B->v, B->mu, &f, full);
  if (g) {
    memcpy(g, full + B->off, (size_t)n * sizeof(double));
    free(full);
  }
  return r == TPLVM_OK ? f : NAN;
}

/* A perturbed point: features of training frames from `from` on, plus a smooth perturbation;
   their latent points plus another; start (0.3, -0.2) m, heading 20 degrees. */
static double *an_perturbed(const an_fixture *F, int T, int from) {
  int D = F->d, i, nv = T * (D + AN_Q) + 3;
  double *v = dalloc((size_t)nv);
  for (i = 0; i < T * D; ++i) v[i] = F->y[(size_t)(from + i / D) * D + i % D] + 0.1 * sin(1.7 * i);
  for (i = 0; i < T * AN_Q; ++i) v[T * D + i] = F->xl[(size_t)from * AN_Q + i] + 0.05 * cos(0.9 * i);
  v[nv - 3] = 0.3;
  v[nv - 2] = -0.2;
  v[nv - 1] = 20.0;
  return v;
}

/* Sum over the constraints of |f(y) - u|^2, with f computed here: the packed features decoded
   (the root integrated from the packed start) and tplvm_fk of each constrained frame. */
static double an_penalty_here(const tplvm_features *fe, const tplvm_motion *sk, int up, int T,
                              int D, const double *v, const tplvm_constraint *k, int nk,
                              double *maxres) {
  tplvm_root_state st;
  int nc = sk->n_channels, i, c, fw = (up + 1) % 3, sd = (up + 2) % 3;
  double *ch = dalloc((size_t)T * nc), s = 0.0;
  const double *start = v + (size_t)T * (D + AN_Q);
  memset(&st, 0, sizeof st);
  st.position[fw] = start[0];
  st.position[sd] = start[1];
  st.heading = start[2];
  assert_int_equal(tplvm_features_decode(fe, T, v, (size_t)D, &st, ch, (size_t)nc), TPLVM_OK);
  if (maxres) *maxres = 0.0;
  for (i = 0; i < nk; ++i) {
    double p[3], e = 0.0;
    an_point(sk, ch + (size_t)k[i].frame * nc, &k[i], p);
    for (c = 0; c < 3; ++c) e += (p[c] - k[i].target[c]) * (p[c] - k[i].target[c]);
    s += e;
    if (maxres && sqrt(e) > *maxres) *maxres = sqrt(e);
  }
  free(ch);
  return s;
}

/* A GPDM (Q = AN_Q, balanced, one sequence per motion) on the features fe of n_seq motions,
   fitted for `iterations`: returns the model and the fit's result; *y (out) the encoded
   features, frames of all motions in order (the caller frees it). */
static tplvm_gplvm *an_fit(const tplvm_features *fe, tplvm_motion *const *ms, int n_seq,
                           int iterations, double **y, tplvm_result *fit) {
  tplvm_gplvm_desc gd;
  tplvm_gplvm *g = NULL;
  tplvm_lbfgs_param prm;
  int s, n = 0, D = tplvm_features_dim(fe), len[16];
  assert_true(n_seq >= 1 && n_seq <= 16);
  for (s = 0; s < n_seq; ++s) n += len[s] = ms[s]->n_frames;
  *y = dalloc((size_t)n * D);
  for (s = 0, n = 0; s < n_seq; n += len[s], ++s)
    assert_int_equal(tplvm_features_encode(fe, ms[s], *y + (size_t)n * D, (size_t)D), TPLVM_OK);
  memset(&gd, 0, sizeof gd);
  gd.n = n; gd.d = D; gd.q = AN_Q; gd.y = *y;
  gd.dynamics.n_sequences = n_seq; gd.dynamics.seq_length = len; gd.dynamics.balanced = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &gd, &g), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iterations;
  *fit = tplvm_gplvm_fit(g, &prm, NULL, NULL, NULL);
  return g;
}

/* On one problem, at v: the gradient against fourth-order central differences (step 1e-3:
   the objective is large, ~1e3 to 1e5, so smaller steps are limited by rounding) for each mu,
   normwise error at most fd_tol; and for mu > 0 the penalty f(mu) - f(0) against mu/2 times
   the sum of squared residuals computed here. */
static void an_check_problem(const char *what, const tplvm_animate_desc *ad, const double *v,
                             int up, const double *mus, int n_mu, double fd_tol) {
  int D = tplvm_features_dim(ad->features), nv = ad->T * (D + AN_Q) + 3, i;
  double *w = dalloc((size_t)nv), f0, f1, pen;
  memcpy(w, v, (size_t)nv * sizeof(double));
  pen = an_penalty_here(ad->features, ad->skeleton, up, ad->T, D, v, ad->constraints,
                        ad->n_constraints, NULL);
  assert_int_equal(tplvm_animate_objective(ad, v, 0.0, &f0, NULL), TPLVM_OK);
  for (i = 0; i < n_mu; ++i) {
    tplvm_gradient_info gc;
    double mu = mus[i], pd;
    an_eval_mu = mu;
    assert_int_equal(tplvm_check_gradient(NULL, an_eval, (void *)ad, nv, w, 1e-3, 1e-8, &gc), TPLVM_OK);
    assert_memory_equal(w, v, (size_t)nv * sizeof(double)); /* restored */
    printf("  %s, %d constraints, %d variables, mu = %g: FD normwise error %.2e (worst "
           "component %d, componentwise %.2e)\n", what, ad->n_constraints, nv, mu, gc.max_error,
           gc.worst_index, gc.max_rel_error);
    CHECK_LE(gc.max_error, fd_tol, what);
    { /* each block on its own: Y, X, start */
      static const char *bn[3] = {"features Y", "latent X", "start"};
      int b, off[4];
      off[0] = 0; off[1] = ad->T * D; off[2] = ad->T * (D + AN_Q); off[3] = nv;
      for (b = 0; b < 3; ++b) {
        an_block B;
        double *sub = dalloc((size_t)(off[b + 1] - off[b]));
        B.ad = ad; B.v = w; B.off = off[b]; B.mu = mu;
        memcpy(sub, v + off[b], (size_t)(off[b + 1] - off[b]) * sizeof(double));
        assert_int_equal(tplvm_check_gradient(NULL, an_block_eval, &B, off[b + 1] - off[b], sub, 1e-3, 1e-8, &gc), TPLVM_OK);
        memcpy(w, v, (size_t)nv * sizeof(double));
        printf("    block %-10s: FD normwise error %.2e (componentwise %.2e)\n", bn[b], gc.max_error, gc.max_rel_error);
        CHECK_LE(gc.max_error, fd_tol, bn[b]);
        free(sub);
      }
    }
    if (mu > 0.0) { /* f(mu) - f(0) = mu/2 sum |r|^2, r from the FK computed here */
      assert_int_equal(tplvm_animate_objective(ad, v, mu, &f1, NULL), TPLVM_OK);
      pd = (f1 - f0) / (0.5 * mu);
      printf("    penalty: objective difference / (mu/2) = %.12g, sum |f(y) - u|^2 here = %.12g\n", pd, pen);
      CHECK_LE(fabs(pd - pen), 1e-9 * pen + 1e-12 * (fabs(f0) + fabs(f1)) / mu, what);
    }
  }
  free(w);
}

static void test_gradient(void **state) {
  const an_fixture *F = an_fitted();
  const tplvm_motion *sk = F->train[0];
  int T = test_quick() ? 6 : 8, from = 10, i;
  tplvm_constraint k[6];
  tplvm_animate_desc ad;
  double *v = an_perturbed(F, T, from);
  const double mus[3] = {0.0, 1e4, 1e6};
  const tplvm_motion *held = F->train[1];
  (void)state;
  /* targets: points of another training walk's frames, moved by a few centimetres (so every
     residual is large and the root path matters) */
  memset(k, 0, sizeof k);
  k[0].frame = 0; k[0].joint = F->lheel;
  k[1].frame = T / 2; k[1].joint = F->rtoe; k[1].end_site = 1;
  k[2].frame = T - 1; k[2].joint = F->lelbow; k[2].end_site = 1;
  k[3].frame = T - 1; k[3].joint = F->hips;
  k[4].frame = 1; k[4].joint = F->head; k[4].end_site = 1;
  k[5].frame = T / 2; k[5].joint = F->lknee;
  for (i = 0; i < 6; ++i) {
    an_point(held, held->motion + (size_t)(20 + k[i].frame) * held->n_channels, &k[i], k[i].target);
    k[i].target[0] += 0.03 * cos(i);
    k[i].target[1] += 0.03 * sin(i);
    k[i].target[2] += 0.01 * i;
  }
  memset(&ad, 0, sizeof ad);
  ad.model = F->m;
  ad.features = F->fe;
  ad.skeleton = sk;
  ad.T = T;
  ad.n_constraints = 6;
  ad.constraints = k;
  an_check_problem("procedural walk", &ad, v, 2, mus, 3, 1e-6);
  ad.smooth_sigma2 = 0.25; /* L_smooth's weight */
  an_check_problem("procedural walk, sigma_s^2 = 0.25", &ad, v, 2, mus + 1, 1, 1e-6);
  free(v);
}

/* The same checks with the root joint offset from the origin (features and FK must agree on
   where the root is), on a model fitted briefly. */
static void test_gradient_root_offset(void **state) {
  const an_fixture *F = an_fitted();
  tplvm_motion *ms[2];
  tplvm_features *fe;
  tplvm_features_desc fd;
  tplvm_gplvm *m;
  tplvm_result fit;
  tplvm_animate_desc ad;
  tplvm_constraint k[3];
  int s, len[2] = {30, 30}, D, T = 6, i, nv;
  double *y, *v, *xl;
  const double mus[2] = {0.0, 1e5};
  (void)state;
  for (s = 0; s < 2; ++s) {
    gait_style st;
    gait_default_style(GAIT_WALK, 1.1 + 0.4 * s, &st);
    ms[s] = test_gait_motion(NULL, &st, len[s], 40 + s, 0.5 * s, 0.3, NULL, NULL);
    ms[s]->joints[0].offset[0] = 0.05;
    ms[s]->joints[0].offset[1] = -0.03;
    ms[s]->joints[0].offset[2] = 0.02;
  }
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z;
  assert_int_equal(tplvm_features_create(NULL, &fd, 2, (const tplvm_motion *const *)ms, &fe), TPLVM_OK);
  D = tplvm_features_dim(fe);
  m = an_fit(fe, ms, 2, 20, &y, &fit);
  assert_true(fit > 0);
  nv = T * (D + AN_Q) + 3;
  v = dalloc((size_t)nv);
  xl = dalloc((size_t)60 * AN_Q);
  assert_int_equal(tplvm_gplvm_latent(m, xl, AN_Q), TPLVM_OK);
  for (i = 0; i < T * D; ++i) v[i] = y[(size_t)(5 + i / D) * D + i % D] + 0.05 * sin(2.3 * i);
  for (i = 0; i < T * AN_Q; ++i) v[T * D + i] = xl[5 * AN_Q + i] + 0.02 * cos(i);
  v[nv - 3] = -0.4; v[nv - 2] = 0.25; v[nv - 1] = -135.0;
  memset(k, 0, sizeof k);
  k[0].frame = 0; k[0].joint = F->hips;
  k[1].frame = 3; k[1].joint = F->ltoe; k[1].end_site = 1;
  k[2].frame = 5; k[2].joint = F->rheel;
  for (i = 0; i < 3; ++i) an_point(ms[1], ms[1]->motion + (size_t)(12 + k[i].frame) * ms[1]->n_channels, &k[i], k[i].target);
  memset(&ad, 0, sizeof ad);
  ad.model = m; ad.features = fe; ad.skeleton = ms[0]; ad.T = T;
  ad.n_constraints = 3; ad.constraints = k;
  an_check_problem("root offset (0.05, -0.03, 0.02), heading -135", &ad, v, 2, mus, 2, 1e-6);
  free(v); free(xl); free(y);
  tplvm_gplvm_destroy(m);
  tplvm_features_destroy(fe);
  for (s = 0; s < 2; ++s) tplvm_motion_destroy(ms[s]);
}

/* A CMU BVH walk (Y up, 43 joints, Z X Y joint orders, centimetre-like units), when present:
   every 4th frame (30 Hz), a model fitted briefly, the same checks. */
static void test_gradient_cmu(void **state) {
  tplvm_motion *m, *sub;
  tplvm_features *fe;
  tplvm_features_desc fd;
  tplvm_gplvm *g;
  tplvm_result fit;
  tplvm_animate_desc ad;
  tplvm_constraint k[3];
  int n = 40, D, T = 4, i, nv, nc, end_a = -1, end_b = -1;
  double *y, *v, *xl;
  const double mus[2] = {0.0, 10.0};
  (void)state;
  if (!(m = test_load_cmu_bvh("07/07_01"))) return;
  nc = m->n_channels;
  assert_true(m->n_frames > 1 + 4 * n);
  /* frames 1, 5, 9, ... (frame 0 is cgspeed's T-pose) */
  for (i = 0; i < n; ++i) memmove(m->motion + (size_t)i * nc, m->motion + (size_t)(1 + 4 * i) * nc, (size_t)nc * sizeof(double));
  m->n_frames = n;
  sub = m;
  for (i = 0; i < sub->n_joints; ++i) /* the first and the last joint with an end site */
    if (sub->joints[i].has_end) {
      if (end_a < 0) end_a = i;
      end_b = i;
    }
  assert_true(end_a >= 0 && end_b > end_a);
  memset(&fd, 0, sizeof fd); /* up Y */
  assert_int_equal(tplvm_features_create(NULL, &fd, 1, (const tplvm_motion *const *)&sub, &fe), TPLVM_OK);
  D = tplvm_features_dim(fe);
  g = an_fit(fe, &sub, 1, 15, &y, &fit);
  assert_true(fit > 0);
  nv = T * (D + AN_Q) + 3;
  v = dalloc((size_t)nv);
  xl = dalloc((size_t)n * AN_Q);
  assert_int_equal(tplvm_gplvm_latent(g, xl, AN_Q), TPLVM_OK);
  for (i = 0; i < T * D; ++i) v[i] = y[(size_t)(8 + i / D) * D + i % D] + 0.05 * sin(1.3 * i);
  for (i = 0; i < T * AN_Q; ++i) v[T * D + i] = xl[8 * AN_Q + i] + 0.02 * cos(i);
  v[nv - 3] = 12.0; v[nv - 2] = -30.0; v[nv - 1] = 75.0;
  memset(k, 0, sizeof k);
  k[0].frame = 0; k[0].joint = end_a; k[0].end_site = 1;
  k[1].frame = 2; k[1].joint = end_b; k[1].end_site = 1;
  k[2].frame = 3; k[2].joint = 0;
  for (i = 0; i < 3; ++i) {
    an_point(sub, sub->motion + (size_t)(20 + k[i].frame) * nc, &k[i], k[i].target);
    k[i].target[1] += 2.0;
  }
  memset(&ad, 0, sizeof ad);
  ad.model = g; ad.features = fe; ad.skeleton = sub; ad.T = T;
  ad.n_constraints = 3; ad.constraints = k;
  printf("  CMU 07_01 (every 4th frame): %d joints, %d channels, %d features; end sites %s, %s\n",
         sub->n_joints, nc, D, sub->joints[end_a].name, sub->joints[end_b].name);
  an_check_problem("CMU walk, Y up", &ad, v, 1, mus, 2, 1e-6);
  free(v); free(xl); free(y);
  tplvm_gplvm_destroy(g);
  tplvm_features_destroy(fe);
  tplvm_motion_destroy(m);
}

/* ---- solves from foot contacts of held-out walks ---------------------------------------- */

#define AN_CASES 3

typedef struct an_case {
  const char *name;
  double speed, stride, knee;   /* style of the held-out walk */
  unsigned long long seed;
  double phase0;
} an_case;

/* chosen before any result was seen: speeds between the training ones, and a style with
   longer strides and more knee lift than any training walk */
static const an_case AN_CASE[AN_CASES] = {
  {"walk 1.15 m/s", 1.15, 1.0, 1.0, 101, 0.4},
  {"walk 1.45 m/s", 1.45, 1.0, 1.0, 102, 2.1},
  {"walk 1.3 m/s, stride x1.2, knee lift x1.2", 1.3, 1.2, 1.2, 103, 4.0},
};

typedef struct an_solved {
  int ready, failed, n_cases, T;
  tplvm_motion *truth[AN_CASES];
  tplvm_constraint *k[AN_CASES];
  int nk[AN_CASES];
  tplvm_result r[AN_CASES];
  double *y[AN_CASES], *x[AN_CASES];
  tplvm_root_state start[AN_CASES];
  tplvm_animate_info rep[AN_CASES];
  double seconds[AN_CASES];
} an_solved;
static an_solved AS;

static int an_contacts(const an_fixture *F, const tplvm_motion *m, const int *lc, const int *rc,
                       int T, tplvm_constraint *k) {
  int t, n = 0, side, j;
  for (t = 0; t < T; ++t)
    for (side = 0; side < 2; ++side) {
      if (!(side ? rc : lc)[t]) continue;
      for (j = 0; j < 2; ++j) {
        memset(&k[n], 0, sizeof k[n]);
        k[n].frame = t;
        k[n].joint = side ? (j ? F->rtoe : F->rheel) : (j ? F->ltoe : F->lheel);
        an_point(m, m->motion + (size_t)t * m->n_channels, &k[n], k[n].target);
        ++n;
      }
    }
  return n;
}

static void an_desc(const an_fixture *F, const tplvm_motion *sk, int T, const tplvm_constraint *k,
                    int nk, const tplvm_lbfgs_param *prm, tplvm_animate_desc *ad) {
  memset(ad, 0, sizeof *ad);
  ad->model = F->m;
  ad->features = F->fe;
  ad->skeleton = sk;
  ad->T = T;
  ad->n_constraints = nk;
  ad->constraints = k;
  ad->param = prm;
}

static const an_solved *an_solve_all(void) {
  const an_fixture *F = an_fitted();
  an_solved *S = &AS;
  tplvm_lbfgs_param prm;
  int c, D = F->d;
  if (S->ready) return S;
  assert_false(S->failed);
  S->failed = 1;
  S->n_cases = test_quick() ? 1 : AN_CASES;
  S->T = test_quick() ? 30 : 40;
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 100;
  for (c = 0; c < S->n_cases; ++c) {
    const an_case *cs = &AN_CASE[c];
    gait_style st;
    int *lc = (int *)calloc((size_t)S->T, sizeof(int)), *rc = (int *)calloc((size_t)S->T, sizeof(int));
    tplvm_animate_desc ad;
    clock_t t0;
    assert_true(lc && rc);
    gait_default_style(GAIT_WALK, cs->speed, &st);
    st.stride_scale = cs->stride;
    st.knee_lift = cs->knee;
    S->truth[c] = test_gait_motion(NULL, &st, S->T, cs->seed, cs->phase0, 0.3, lc, rc);
    S->k[c] = (tplvm_constraint *)malloc(sizeof(tplvm_constraint) * 4 * (size_t)S->T);
    assert_non_null(S->k[c]);
    S->nk[c] = an_contacts(F, S->truth[c], lc, rc, S->T, S->k[c]);
    assert_true(S->nk[c] >= 2);
    S->y[c] = dalloc((size_t)S->T * D);
    S->x[c] = dalloc((size_t)S->T * AN_Q);
    an_desc(F, S->truth[c], S->T, S->k[c], S->nk[c], &prm, &ad);
    /* default starts: simulations from every training frame and every training window (the
       result stays close to its start, so the start's sampling matters: with simulations from
       every third frame only, these walks came out at 2.00, 2.40 and 6.01 deg, pooled 3.82
       against the baseline's 3.46) */
    t0 = clock();
    S->r[c] = tplvm_animate(&ad, S->y[c], (size_t)D, S->x[c], AN_Q, &S->start[c], &S->rep[c]);
    S->seconds[c] = (double)(clock() - t0) / CLOCKS_PER_SEC;
    assert_true(S->r[c] >= 0);
    free(lc);
    free(rc);
  }
  S->failed = 0;
  S->ready = 1;
  return S;
}

/* Every residual within 1 mm: as reported, and recomputed here from the returned features
   and start (decoded, then tplvm_fk of each constrained frame). */
static void test_solve_contacts(void **state) {
  const an_fixture *F = an_fitted();
  const an_solved *S = an_solve_all();
  int c, D = F->d;
  (void)state;
  for (c = 0; c < S->n_cases; ++c) {
    const tplvm_animate_info *rp = &S->rep[c];
    const tplvm_motion *sk = S->truth[c];
    double *ch = dalloc((size_t)S->T * sk->n_channels), worst = 0.0, mean = 0.0;
    int i, j;
    assert_int_equal(tplvm_features_decode(F->fe, S->T, S->y[c], (size_t)D, &S->start[c], ch, (size_t)sk->n_channels), TPLVM_OK);
    for (i = 0; i < S->nk[c]; ++i) {
      double p[3], e = 0.0;
      an_point(sk, ch + (size_t)S->k[c][i].frame * sk->n_channels, &S->k[c][i], p);
      for (j = 0; j < 3; ++j) e += (p[j] - S->k[c][i].target[j]) * (p[j] - S->k[c][i].target[j]);
      e = sqrt(e);
      mean += e / S->nk[c];
      if (e > worst) worst = e;
    }
    printf("  %s: %d contact constraints over %d frames: %s, residual max %.3f mm (reported "
           "%.3f mm), mean %.3f mm; start: training frame %d, %.1f mm after placement; %d "
           "rounds, %d evaluations, %.2f s\n", AN_CASE[c].name, S->nk[c], S->T,
           tplvm_result_string(S->r[c]), 1e3 * worst, 1e3 * rp->max_residual, 1e3 * mean,
           rp->start_frame, 1e3 * rp->start_residual, rp->rounds, rp->evaluations, S->seconds[c]);
    assert_int_equal(S->r[c], TPLVM_OK);
    CHECK_LE(rp->max_residual, 1e-3, AN_CASE[c].name);
    CHECK_LE(worst, 1e-3, AN_CASE[c].name);
    CHECK_LE(fabs(worst - rp->max_residual), 1e-9, AN_CASE[c].name);
    assert_true(rp->rounds >= 1 && rp->rounds <= 15 && rp->evaluations > 0);
    assert_true(rp->start_frame >= 0 && rp->start_frame < F->n);
    free(ch);
  }
}

/* Nearest-neighbour baseline: every window of T consecutive frames of a training walk, each
   placed rigidly (a turn about the vertical and a horizontal shift: the closed-form least
   squares fit of its constrained points to the targets, as tplvm_animate places its starts),
   and the window whose placed points are closest to the targets (least sum of squares) is
   the answer. Its joint angles are taken as they are. Returns its sum of squared angle
   errors against the truth; *count the number of angles, *fit its RMS constraint distance.
   up: the vertical axis (0, 1, 2). */
static double an_nn_baseline(tplvm_motion *const *train, int n_train, int up,
                             const tplvm_motion *truth, int T, const tplvm_constraint *k, int nk,
                             int *count, double *fit, int *best_seq, int *best_win) {
  double best = HUGE_VAL, best_sse = 0.0, (*P)[3] = (double (*)[3])malloc(sizeof(double) * 3 * (size_t)nk);
  int s, w, i, h0 = (up + 1) % 3, h1 = (up + 2) % 3;
  assert_non_null(P);
  *count = 0;
  for (s = 0; s < n_train; ++s) {
    const tplvm_motion *m = train[s];
    for (w = 0; w + T <= m->n_frames; ++w) {
      double ca[2] = {0, 0}, cb[2] = {0, 0}, sdot = 0.0, scr = 0.0, phi, cp, sp, tx, ty, sse = 0.0;
      for (i = 0; i < nk; ++i) {
        an_point(m, m->motion + (size_t)(w + k[i].frame) * m->n_channels, &k[i], P[i]);
        ca[0] += P[i][h0] / nk; ca[1] += P[i][h1] / nk;
        cb[0] += k[i].target[h0] / nk; cb[1] += k[i].target[h1] / nk;
      }
      for (i = 0; i < nk; ++i) {
        double a0 = P[i][h0] - ca[0], a1 = P[i][h1] - ca[1], b0 = k[i].target[h0] - cb[0], b1 = k[i].target[h1] - cb[1];
        sdot += a0 * b0 + a1 * b1;
        scr += a0 * b1 - a1 * b0;
      }
      phi = atan2(scr, sdot);
      cp = cos(phi); sp = sin(phi);
      tx = cb[0] - (cp * ca[0] - sp * ca[1]);
      ty = cb[1] - (sp * ca[0] + cp * ca[1]);
      for (i = 0; i < nk; ++i) {
        double e0 = cp * P[i][h0] - sp * P[i][h1] + tx - k[i].target[h0],
               e1 = sp * P[i][h0] + cp * P[i][h1] + ty - k[i].target[h1], e2 = P[i][up] - k[i].target[up];
        sse += e0 * e0 + e1 * e1 + e2 * e2;
      }
      if (sse < best) {
        best = sse;
        best_sse = an_angle_sse(truth, m->motion + (size_t)w * m->n_channels, (size_t)m->n_channels,
                                truth->motion, (size_t)truth->n_channels, T, count);
        *best_seq = s;
        *best_win = w;
      }
    }
  }
  free(P);
  *fit = sqrt(best / nk);
  return best_sse;
}

/* Joint-angle error of the solves against the truth, beside the baseline. The criterion is
   the RMS over all non-root rotation channels of all frames of all held-out walks (each case
   printed). On this data both methods sometimes pick a start (window) at the wrong point of
   the cycle from so few contacts, so single cases can go either way. */
static void test_heldout_accuracy(void **state) {
  const an_fixture *F = an_fitted();
  const an_solved *S = an_solve_all();
  double sa = 0.0, sb = 0.0;
  int c, na = 0, nb = 0;
  (void)state;
  for (c = 0; c < S->n_cases; ++c) {
    const tplvm_motion *sk = S->truth[c];
    double *ch = dalloc((size_t)S->T * sk->n_channels), ea, eb, fit;
    int ca, cb, bs = 0, bw = 0;
    assert_int_equal(tplvm_features_decode(F->fe, S->T, S->y[c], (size_t)F->d, &S->start[c], ch, (size_t)sk->n_channels), TPLVM_OK);
    ea = an_angle_sse(sk, ch, (size_t)sk->n_channels, sk->motion, (size_t)sk->n_channels, S->T, &ca);
    eb = an_nn_baseline(F->train, AN_NSEQ, 2, sk, S->T, S->k[c], S->nk[c], &cb, &fit, &bs, &bw);
    assert_int_equal(ca, cb);
    printf("  %s: joint-angle RMS error %.2f deg; nearest-neighbour window (walk %.1f m/s, "
           "frames %d-%d, placed %.1f mm RMS from the targets) %.2f deg\n", AN_CASE[c].name,
           sqrt(ea / ca), AN_SPEEDS[bs], bw, bw + S->T - 1, 1e3 * fit, sqrt(eb / cb));
    sa += ea; na += ca;
    sb += eb; nb += cb;
    free(ch);
  }
  printf("  all held-out walks: animate %.2f deg, nearest neighbour %.2f deg (RMS)%s\n", sqrt(sa / na),
         sqrt(sb / nb), test_quick() ? " (quick run: one short walk, not compared)" : "");
  if (!test_quick()) assert_true(sqrt(sa / na) < sqrt(sb / nb));
}

/* ---- a held-out real walk: CMU subject 07 (ASF/AMC) ---------------------------------------- */

/* frames from, from + 4, ... of a trial (120 Hz to 30 Hz), at most len of them (the whole
   trial from `from` when len is 0). */
static tplvm_motion *an_amc(const tplvm_motion *sk, const char *dir, const char *name, int from, int len) {
  char path[1024 + 64];
  tplvm_motion *m = NULL, *out = NULL;
  tplvm_parse_info e;
  double *ch;
  int t, nc = sk->n_channels;
  snprintf(path, sizeof path, "%s/%s.amc", dir, name);
  if (tplvm_amc_load_file(&sk->ctx, sk, path, &m, &e) != TPLVM_OK) fail_msg("%s: line %d: %s", path, e.line, e.what);
  if (len <= 0 || from + 4 * (len - 1) >= m->n_frames) len = (m->n_frames - 1 - from) / 4 + 1;
  ch = dalloc((size_t)len * nc);
  for (t = 0; t < len; ++t)
    memcpy(ch + (size_t)t * nc, m->motion + (size_t)(from + 4 * t) * nc, (size_t)nc * sizeof(double));
  assert_int_equal(tplvm_motion_create(&m->ctx, m, len, ch, (size_t)nc, 4.0 / 120.0, &out), TPLVM_OK);
  free(ch);
  tplvm_motion_destroy(m);
  return out;
}

/* The real-data criterion: a GPDM on nine subject-07 walks (60 frames each at 30 Hz),
   and the tenth (07_11, not in training) animated from its two foot joints' positions at every
   fifth of 40 frames. Every residual within 1 mm (recomputed here), and the joint-angle error
   of the result below that of the nearest-neighbour window placed on the same constraints
   (an_nn_baseline), both printed. */
static void test_heldout_real_walk(void **state) {
  static const char *trials[9] = {"07_01", "07_02", "07_04-walk", "07_05-walk", "07_06-walk",
                                  "07_07-walk", "07_08-walk", "07_09", "07_10"};
  char dir[768], path[1024];
  tplvm_motion *sk = NULL, *train[9], *truth;
  tplvm_parse_info e;
  tplvm_features *fe;
  tplvm_features_desc fd;
  tplvm_gplvm *g;
  tplvm_result fr;
  tplvm_animate_desc ad;
  tplvm_animate_info rep;
  tplvm_root_state st;
  tplvm_constraint k[64];
  int n = 0, s, t, D, T = 40, nk = 0, lf, rf, nc, ca, cb, bs = 0, bw = 0, i;
  double *y, *ys, *ch, worst = 0.0, ea, eb, fit;
  clock_t t0;
  FILE *f;
  (void)state;
  snprintf(dir, sizeof dir, "%s/cmu/asf-amc/07", test_data_dir());
  snprintf(path, sizeof path, "%s/07-walk.asf", dir);
  f = fopen(path, "rb");
  if (!f) {
    printf("  %s not found; skipped (set TPLVM_DATA to the data folder)\n", path);
    return;
  }
  fclose(f);
  if (test_quick()) {
    printf("  quick run: skipped (about 10 s of fitting and solving)\n");
    return;
  }
  if (tplvm_asf_load_file(NULL, path, &sk, &e) != TPLVM_OK) fail_msg("%s: line %d: %s", path, e.line, e.what);
  for (s = 0; s < 9; ++s) {
    train[s] = an_amc(sk, dir, trials[s], 40, 60);
    n += train[s]->n_frames;
  }
  truth = an_amc(sk, dir, "07_11", 40, T);
  assert_int_equal(truth->n_frames, T);
  nc = truth->n_channels;
  memset(&fd, 0, sizeof fd); /* up Y */
  assert_int_equal(tplvm_features_create(NULL, &fd, 9, (const tplvm_motion *const *)train, &fe), TPLVM_OK);
  D = tplvm_features_dim(fe);
  t0 = clock();
  g = an_fit(fe, train, 9, 300, &y, &fr);
  assert_true(fr >= 0);
  printf("  GPDM on 9 subject-07 walks: N = %d, D = %d features, Q = %d, %.1f s\n", n, D, AN_Q,
         (double)(clock() - t0) / CLOCKS_PER_SEC);
  { /* balanced dynamics on real motion: the default noise floor (1e-3) holds the white
       variance within a few percent of it (the collapse it prevents goes to ~2e-8) */
    tplvm_kernel dk;
    double wv = 0.0;
    assert_int_equal(tplvm_gplvm_dynamics_kernel(g, 0, &dk), TPLVM_OK);
    for (i = 0; i < dk.n_nodes; ++i)
      if (dk.node[i].type == TPLVM_KERNEL_WHITE) wv = exp(-dk.log_params[dk.node[i].param]);
    printf("  dynamics white variance %.3g (noise floor 1e-3, balanced weighting)\n", wv);
    CHECK_LE(1e-3 - wv, 0.1e-3, "white variance held near the floor");
  }
  lf = an_joint(sk, "lfoot");
  rf = an_joint(sk, "rfoot");
  memset(k, 0, sizeof k);
  for (t = 0; t < T; t += 5) {
    int j;
    for (j = 0; j < 2; ++j, ++nk) {
      k[nk].frame = t;
      k[nk].joint = j ? rf : lf;
      an_point(truth, truth->motion + (size_t)t * nc, &k[nk], k[nk].target);
    }
  }
  memset(&ad, 0, sizeof ad);
  ad.model = g; ad.features = fe; ad.skeleton = truth; ad.T = T;
  ad.n_constraints = nk; ad.constraints = k;
  ad.units_per_metre = 1.0 / 0.056444; /* the CMU ASF length unit: 1/0.45 inch */
  ys = dalloc((size_t)T * D);
  ch = dalloc((size_t)T * nc);
  t0 = clock();
  assert_int_equal(tplvm_animate(&ad, ys, (size_t)D, NULL, 0, &st, &rep), TPLVM_OK);
  assert_int_equal(tplvm_features_decode(fe, T, ys, (size_t)D, &st, ch, (size_t)nc), TPLVM_OK);
  for (i = 0; i < nk; ++i) { /* residuals from the decoded result */
    double p[3], d2 = 0.0;
    int c;
    an_point(truth, ch + (size_t)k[i].frame * nc, &k[i], p);
    for (c = 0; c < 3; ++c) d2 += (p[c] - k[i].target[c]) * (p[c] - k[i].target[c]);
    if (sqrt(d2) > worst) worst = sqrt(d2);
  }
  ea = an_angle_sse(truth, ch, (size_t)nc, truth->motion, (size_t)nc, T, &ca);
  eb = an_nn_baseline(train, 9, 1, truth, T, k, nk, &cb, &fit, &bs, &bw);
  assert_int_equal(ca, cb);
  printf("  07_11 from %d foot-joint positions over %d frames: residual max %.3f mm (reported "
         "%.3f mm), %d rounds, %.1f s; start: %s at training frame %d, %.1f mm after placement\n",
         nk, T, 1e3 * worst / ad.units_per_metre, 1e3 * rep.max_residual / ad.units_per_metre,
         rep.rounds, (double)(clock() - t0) / CLOCKS_PER_SEC,
         rep.start_window ? "window" : "simulation", rep.start_frame,
         1e3 * rep.start_residual / ad.units_per_metre);
  printf("  joint-angle RMS error: animate %.2f deg, nearest-neighbour window (%s frames %d-%d, "
         "placed %.1f mm RMS from the targets) %.2f deg\n", sqrt(ea / ca), trials[bs], bw,
         bw + T - 1, 1e3 * fit / ad.units_per_metre, sqrt(eb / cb));
  CHECK_LE(worst, 1e-3 * ad.units_per_metre, "residual");
  CHECK_LE(fabs(worst - rep.max_residual), 1e-9, "reported residual");
  assert_true(sqrt(ea / ca) < sqrt(eb / cb));
  free(ch); free(ys); free(y);
  tplvm_gplvm_destroy(g);
  tplvm_features_destroy(fe);
  for (s = 0; s < 9; ++s) tplvm_motion_destroy(train[s]);
  tplvm_motion_destroy(truth);
  tplvm_motion_destroy(sk);
}

/* L_pose, L_dyn, L_smooth of the documented definition, computed here through the public
   prediction functions at the packed v = [Y, X, start]. */
static void an_terms_here(const an_fixture *F, int T, const double *v, double s2s, double *lp,
                          double *ld, double *ls) {
  int D = F->d, t, c, i;
  const double *y = v, *x = v + (size_t)T * D;
  double *mean = dalloc((size_t)T * D), *var = dalloc((size_t)T), *dm = dalloc((size_t)T * AN_Q),
         *dv = dalloc((size_t)T), *sig = dalloc((size_t)D), vm = 0.0;
  assert_int_equal(tplvm_gplvm_predict(F->m, T, x, AN_Q, mean, (size_t)D, var, 1), TPLVM_OK);
  *lp = 0.0;
  for (t = 0; t < T; ++t) {
    double rr = 0.0;
    for (c = 0; c < D; ++c) {
      double r = (y[(size_t)t * D + c] - mean[(size_t)t * D + c]) / F->scale[c];
      rr += r * r;
    }
    *lp += 0.5 * rr / var[t] + 0.5 * D * log(var[t]);
  }
  assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, 0, T - 1, x, AN_Q, dm, AN_Q, dv), TPLVM_OK);
  *ld = 0.0;
  for (t = 0; t + 1 < T; ++t) {
    double ee = 0.0;
    for (c = 0; c < AN_Q; ++c) ee += (x[(size_t)(t + 1) * AN_Q + c] - dm[(size_t)t * AN_Q + c]) * (x[(size_t)(t + 1) * AN_Q + c] - dm[(size_t)t * AN_Q + c]);
    *ld += 0.5 * ee / dv[t] + 0.5 * AN_Q * log(dv[t]);
  }
  /* sigma_j^2: the training variance of each normalised feature, floored at 1e-6 of their mean */
  for (c = 0; c < D; ++c) {
    double s = 0.0;
    for (i = 0; i < F->n; ++i) {
      double z = (F->y[(size_t)i * D + c] - F->mean[c]) / F->scale[c];
      s += z * z;
    }
    sig[c] = s / F->n;
    vm += sig[c] / D;
  }
  for (c = 0; c < D; ++c)
    if (sig[c] < 1e-6 * vm) sig[c] = 1e-6 * vm;
  *ls = 0.0;
  for (t = 0; t + 1 < T; ++t)
    for (c = 0; c < D; ++c) {
      double dz = (y[(size_t)(t + 1) * D + c] - y[(size_t)t * D + c]) / F->scale[c];
      *ls += dz * dz / sig[c] / s2s;
    }
  free(mean); free(var); free(dm); free(dv); free(sig);
}

static void test_terms(void **state) {
  const an_fixture *F = an_fitted();
  const an_solved *S = an_solve_all();
  int D = F->d, T = S->T, nv = T * (D + AN_Q) + 3, c;
  (void)state;
  for (c = 0; c < S->n_cases; ++c) {
    const tplvm_animate_info *rp = &S->rep[c];
    tplvm_animate_desc ad;
    double *v = dalloc((size_t)nv), f0, f1, lp, ld, ls, sum = rp->l_pose + rp->l_dyn + rp->l_smooth, pen, mr;
    memcpy(v, S->y[c], (size_t)T * D * sizeof(double));
    memcpy(v + (size_t)T * D, S->x[c], (size_t)T * AN_Q * sizeof(double));
    v[nv - 3] = S->start[c].position[0]; /* Z up: x, then y */
    v[nv - 2] = S->start[c].position[1];
    v[nv - 1] = S->start[c].heading;
    an_desc(F, S->truth[c], T, S->k[c], S->nk[c], NULL, &ad);
    assert_int_equal(tplvm_animate_objective(&ad, v, 0.0, &f0, NULL), TPLVM_OK);
    assert_int_equal(tplvm_animate_objective(&ad, v, 1e6, &f1, NULL), TPLVM_OK);
    an_terms_here(F, T, v, 1.0, &lp, &ld, &ls);
    pen = an_penalty_here(F->fe, S->truth[c], 2, T, D, v, S->k[c], S->nk[c], &mr);
    printf("  %s: L_pose %.6f, L_dyn %.6f, L_smooth %.6f (here %.6f, %.6f, %.6f); objective "
           "(mu = 0) %.6f\n", AN_CASE[c].name, rp->l_pose, rp->l_dyn, rp->l_smooth, lp, ld, ls, f0);
    CHECK_LE(fabs(f0 - sum), 1e-10 * (fabs(rp->l_pose) + fabs(rp->l_dyn) + fabs(rp->l_smooth)), "objective = sum of the terms");
    CHECK_LE(fabs(lp - rp->l_pose), 1e-8 * (1.0 + fabs(lp)), "L_pose");
    CHECK_LE(fabs(ld - rp->l_dyn), 1e-8 * (1.0 + fabs(ld)), "L_dyn");
    CHECK_LE(fabs(ls - rp->l_smooth), 1e-8 * (1.0 + fabs(ls)), "L_smooth");
    CHECK_LE(fabs((f1 - f0) / 5e5 - pen), 1e-8 * pen + 1e-15 * fabs(f0), "penalty at the result");
    CHECK_LE(fabs(mr - rp->max_residual), 1e-9, "max residual");
    free(v);
  }
}

/* A result as a motion, written as BVH and read back. */
static void test_motion_create(void **state) {
  const an_fixture *F = an_fitted();
  const an_solved *S = an_solve_all();
  const tplvm_motion *sk = S->truth[0];
  int nc = sk->n_channels, T = S->T, j;
  size_t ldc = (size_t)nc + 3, size = 0, size2 = 0;
  double *ch = dalloc((size_t)T * ldc);
  char *buf;
  static tplvm_motion dummy;
  tplvm_motion *m = NULL, *back = NULL, *sentinel = &dummy;
  tplvm_parse_info e;
  test_alloc al;
  tplvm_context ctx;
  long k;
  (void)state;
  assert_int_equal(tplvm_features_decode(F->fe, T, S->y[0], (size_t)F->d, &S->start[0], ch, ldc), TPLVM_OK);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, ch, ldc, 1.0 / 30.0, &m), TPLVM_OK);
  assert_int_equal(m->n_frames, T);
  assert_int_equal(m->n_channels, nc);
  assert_int_equal(m->n_joints, sk->n_joints);
  assert_true(m->frame_time == 1.0 / 30.0);
  for (j = 0; j < sk->n_joints; ++j) {
    assert_string_equal(m->joints[j].name, sk->joints[j].name);
    assert_int_equal(m->joints[j].parent, sk->joints[j].parent);
  }
  for (j = 0; j < T; ++j) assert_memory_equal(m->motion + (size_t)j * nc, ch + (size_t)j * ldc, (size_t)nc * sizeof(double));
  assert_int_equal(tplvm_bvh_save(m, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &size), TPLVM_OK);
  buf = (char *)malloc(size + 1);
  assert_non_null(buf);
  assert_int_equal(tplvm_bvh_save(m, TPLVM_BVH_OWN_CHANNELS, buf, size + 1, &size2), TPLVM_OK);
  assert_true(size2 == size);
  assert_int_equal(tplvm_bvh_load(NULL, buf, size, &back, &e), TPLVM_OK);
  assert_int_equal(back->n_frames, T);
  assert_memory_equal(back->motion, m->motion, (size_t)T * nc * sizeof(double));
  free(buf);
  tplvm_motion_destroy(back);
  tplvm_motion_destroy(m);
  /* errors, *out untouched */
  m = sentinel;
  assert_int_equal(tplvm_motion_create(NULL, NULL, T, ch, ldc, 0.1, &m), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, NULL, ldc, 0.1, &m), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, ch, ldc, 0.1, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, 0, ch, ldc, 0.1, &m), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, ch, (size_t)nc - 1, 0.1, &m), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, ch, ldc, 0.0, &m), TPLVM_ERR_INVALID_FRAME_TIME);
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, ch, ldc, NAN, &m), TPLVM_ERR_INVALID_FRAME_TIME);
  ch[(size_t)(T - 1) * ldc + 7] = NAN;
  assert_int_equal(tplvm_motion_create(&sk->ctx, sk, T, ch, ldc, 0.1, &m), TPLVM_ERR_NOT_FINITE);
  ch[(size_t)(T - 1) * ldc + 7] = 0.0;
  assert_true(m == sentinel);
  /* on a skeleton made by a counting allocator: each allocation failing in turn */
  ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  {
    size_t len;
    gait_style st;
    gait_params gp;
    double g[2 * GAIT_CHANNELS];
    tplvm_motion *own = NULL;
    gait_default_style(GAIT_WALK, 1.2, &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30; gp.frames = 2;
    assert_int_equal(gait_generate(&st, &gp, g, NULL, NULL, NULL), 0);
    len = gait_to_bvh(g, 2, 30.0, NULL, 0);
    buf = (char *)malloc(len + 1);
    assert_non_null(buf);
    gait_to_bvh(g, 2, 30.0, buf, len + 1);
    assert_int_equal(tplvm_bvh_load(&ctx, buf, len, &own, &e), TPLVM_OK);
    free(buf);
    for (k = 1; k < 10; ++k) {
      long live = al.live;
      tplvm_result r;
      al.calls = 0;
      al.fail_at = k;
      m = sentinel;
      r = tplvm_motion_create(&own->ctx, own, T, ch, ldc, 0.1, &m);
      al.fail_at = 0;
      if (r == TPLVM_OK) {
        assert_true(k > 1);
        assert_true(m->ctx.allocator.user_data == &al);
        tplvm_motion_destroy(m);
        assert_int_equal(al.live, live);
        break;
      }
      assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
      assert_true(m == sentinel);
      assert_int_equal(al.live, live);
    }
    assert_true(k < 10);
    tplvm_motion_destroy(own);
    assert_int_equal(al.live, 0);
  }
  free(ch);
}

/* ---- errors ------------------------------------------------------------------------------ */

#define AN_SENT 0x5A

static void test_errors(void **state) {
  const an_fixture *F = an_fitted();
  const tplvm_motion *sk = F->train[0];
  int T = 6, D = F->d, nk = 2, nv;
  tplvm_constraint k[2], kb[2];
  tplvm_animate_desc ad, bd;
  double *y = dalloc((size_t)T * D + 8), *x = dalloc((size_t)T * AN_Q + 8), *v, fv;
  tplvm_root_state st;
  tplvm_animate_info rep;
  unsigned char ys[sizeof(double) * 8], xs0[sizeof(double) * 8], sts[sizeof st], reps[sizeof rep];
  tplvm_lbfgs_param bad;
  tplvm_features *fe_abs, *fe_drop;
  tplvm_features_desc fd;
  tplvm_gplvm *nodyn;
  tplvm_gplvm_desc gd;
  unsigned char drop[GAIT_BVH_CHANNELS + 8];
  tplvm_motion broken;
  (void)state;
  memset(k, 0, sizeof k);
  k[0].frame = 0; k[0].joint = F->lheel;
  an_point(sk, sk->motion, &k[0], k[0].target);
  k[1].frame = T - 1; k[1].joint = F->rtoe; k[1].end_site = 1;
  an_point(sk, sk->motion + (size_t)(T - 1) * sk->n_channels, &k[1], k[1].target);
  an_desc(F, sk, T, k, nk, NULL, &ad);
  memset(y, AN_SENT, ((size_t)T * D + 8) * sizeof(double));
  memset(x, AN_SENT, ((size_t)T * AN_Q + 8) * sizeof(double));
  memset(&st, AN_SENT, sizeof st);
  memset(&rep, AN_SENT, sizeof rep);
  memcpy(ys, y, sizeof ys);
  memcpy(xs0, x, sizeof xs0);
  memcpy(sts, &st, sizeof st);
  memcpy(reps, &rep, sizeof rep);
#define AN_UNTOUCHED()                                                                          \
  do {                                                                                          \
    size_t i_;                                                                                  \
    for (i_ = 0; i_ < (size_t)T * D + 8; ++i_) assert_memory_equal(y + i_, ys, sizeof(double));   \
    for (i_ = 0; i_ < (size_t)T * AN_Q + 8; ++i_) assert_memory_equal(x + i_, xs0, sizeof(double)); \
    assert_memory_equal(&st, sts, sizeof st);                                                   \
    assert_memory_equal(&rep, reps, sizeof rep);                                                \
  } while (0)
#define AN_EXPECT(desc_, code_)                                                                   \
  do {                                                                                            \
    assert_int_equal(tplvm_animate((desc_), y, (size_t)D, x, AN_Q, &st, &rep), (code_));    \
    AN_UNTOUCHED();                                                                               \
  } while (0)
  /* NULL pointers */
  AN_EXPECT(NULL, TPLVM_ERR_NULL_ARGUMENT);
  bd = ad; bd.model = NULL; AN_EXPECT(&bd, TPLVM_ERR_NULL_ARGUMENT);
  bd = ad; bd.features = NULL; AN_EXPECT(&bd, TPLVM_ERR_NULL_ARGUMENT);
  bd = ad; bd.skeleton = NULL; AN_EXPECT(&bd, TPLVM_ERR_NULL_ARGUMENT);
  bd = ad; bd.constraints = NULL; AN_EXPECT(&bd, TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_animate(&ad, NULL, (size_t)D, x, AN_Q, &st, &rep), TPLVM_ERR_NULL_ARGUMENT);
  AN_UNTOUCHED();
  assert_int_equal(tplvm_animate(&ad, y, (size_t)D, x, AN_Q, NULL, &rep), TPLVM_ERR_NULL_ARGUMENT);
  AN_UNTOUCHED();
  /* a model without dynamics */
  memset(&gd, 0, sizeof gd);
  gd.n = F->n; gd.d = D; gd.q = AN_Q; gd.y = F->y;
  assert_int_equal(tplvm_gplvm_create(NULL, &gd, &nodyn), TPLVM_OK);
  bd = ad; bd.model = nodyn; AN_EXPECT(&bd, TPLVM_ERR_NO_DYNAMICS);
  /* activity out of range (the model has one) */
  bd = ad; bd.activity = 1; AN_EXPECT(&bd, TPLVM_ERR_INVALID_ACTIVITY);
  bd = ad; bd.activity = -1; AN_EXPECT(&bd, TPLVM_ERR_INVALID_ACTIVITY);
  /* sizes */
  bd = ad; bd.T = 1; AN_EXPECT(&bd, TPLVM_ERR_INVALID_SIZE);
  bd = ad; bd.T = 0; AN_EXPECT(&bd, TPLVM_ERR_INVALID_SIZE);
  bd = ad; bd.n_constraints = 0; AN_EXPECT(&bd, TPLVM_ERR_INVALID_SIZE);
  /* constraints */
  bd = ad; bd.constraints = kb;
#define AN_BAD_CONSTRAINT(stmt_)                  \
  do {                                            \
    memcpy(kb, k, sizeof k);                      \
    stmt_;                                        \
    AN_EXPECT(&bd, TPLVM_ERR_INVALID_CONSTRAINT); \
  } while (0)
  AN_BAD_CONSTRAINT(kb[1].frame = T);
  AN_BAD_CONSTRAINT(kb[0].frame = -1);
  AN_BAD_CONSTRAINT(kb[1].joint = sk->n_joints);
  AN_BAD_CONSTRAINT(kb[0].joint = -1);
  AN_BAD_CONSTRAINT((kb[0].joint = F->lknee, kb[0].end_site = 1)); /* a joint without an end site */
  AN_BAD_CONSTRAINT(kb[0].end_site = 2);
  AN_BAD_CONSTRAINT(kb[1].target[2] = NAN);
  AN_BAD_CONSTRAINT(kb[0].target[0] = HUGE_VAL);
  /* features of another dimension (one channel dropped), absolute-root features */
  memset(drop, 0, sizeof drop);
  assert_true(sk->n_channels <= (int)sizeof drop);
  drop[sk->joints[F->lelbow].first_channel] = 1;
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z;
  fd.drop = drop;
  assert_int_equal(tplvm_features_create(NULL, &fd, AN_NSEQ, (const tplvm_motion *const *)F->train, &fe_drop), TPLVM_OK);
  assert_int_equal(tplvm_features_dim(fe_drop), D - 1);
  bd = ad; bd.features = fe_drop; AN_EXPECT(&bd, TPLVM_ERR_SKELETON_MISMATCH);
  fd.drop = NULL;
  fd.absolute_root = 1;
  assert_int_equal(tplvm_features_create(NULL, &fd, AN_NSEQ, (const tplvm_motion *const *)F->train, &fe_abs), TPLVM_OK);
  bd = ad; bd.features = fe_abs; AN_EXPECT(&bd, TPLVM_ERR_ROOT_CHANNELS);
  /* a skeleton of another layout, a malformed one */
  broken = *sk;
  broken.joints = (tplvm_joint *)malloc(sizeof(tplvm_joint) * (size_t)sk->n_joints);
  assert_non_null(broken.joints);
  memcpy(broken.joints, sk->joints, sizeof(tplvm_joint) * (size_t)sk->n_joints);
  broken.joints[F->lknee].channel[0] = TPLVM_CH_ZROT; /* Yrotation -> Zrotation: another layout */
  bd = ad; bd.skeleton = &broken; AN_EXPECT(&bd, TPLVM_ERR_SKELETON_MISMATCH);
  memcpy(broken.joints, sk->joints, sizeof(tplvm_joint) * (size_t)sk->n_joints);
  broken.joints[3].parent = 5; /* a parent after its child */
  AN_EXPECT(&bd, TPLVM_ERR_INVALID_SKELETON);
  free(broken.joints);
  /* leading dimensions */
  assert_int_equal(tplvm_animate(&ad, y, (size_t)D - 1, x, AN_Q, &st, &rep), TPLVM_ERR_INVALID_STRIDE);
  AN_UNTOUCHED();
  assert_int_equal(tplvm_animate(&ad, y, (size_t)D, x, AN_Q - 1, &st, &rep), TPLVM_ERR_INVALID_STRIDE);
  AN_UNTOUCHED();
  /* options and the optimiser's parameters */
  bd = ad; bd.tolerance = -1e-3; AN_EXPECT(&bd, TPLVM_ERR_INVALID_ANIMATE_SCALE);
  bd = ad; bd.units_per_metre = NAN; AN_EXPECT(&bd, TPLVM_ERR_INVALID_ANIMATE_SCALE);
  bd = ad; bd.smooth_sigma2 = -1.0; AN_EXPECT(&bd, TPLVM_ERR_INVALID_ANIMATE_SCALE);
  bd = ad; bd.max_rounds = -1; AN_EXPECT(&bd, TPLVM_ERR_INVALID_COUNT);
  bd = ad; bd.max_starts = -2; AN_EXPECT(&bd, TPLVM_ERR_INVALID_COUNT);
  tplvm_lbfgs_param_init(&bad);
  bad.m = 0;
  bd = ad; bd.param = &bad; AN_EXPECT(&bd, TPLVM_ERR_INVALID_M);
  /* tplvm_animate_objective: the same checks, and its own */
  nv = T * (D + AN_Q) + 3;
  v = an_perturbed(F, T, 3);
  fv = 12345.0;
  assert_int_equal(tplvm_animate_objective(NULL, v, 0.0, &fv, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_animate_objective(&ad, NULL, 0.0, &fv, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_animate_objective(&ad, v, 0.0, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_animate_objective(&ad, v, -1.0, &fv, NULL), TPLVM_ERR_INVALID_PENALTY);
  assert_int_equal(tplvm_animate_objective(&ad, v, NAN, &fv, NULL), TPLVM_ERR_INVALID_PENALTY);
  bd = ad; bd.model = nodyn;
  assert_int_equal(tplvm_animate_objective(&bd, v, 0.0, &fv, NULL), TPLVM_ERR_NO_DYNAMICS);
  bd = ad; bd.features = fe_abs;
  assert_int_equal(tplvm_animate_objective(&bd, v, 0.0, &fv, NULL), TPLVM_ERR_ROOT_CHANNELS);
  v[nv - 1] = NAN;
  assert_int_equal(tplvm_animate_objective(&ad, v, 0.0, &fv, NULL), TPLVM_ERR_NOT_FINITE);
  assert_true(fv == 12345.0);
  free(v);
  tplvm_features_destroy(fe_abs);
  tplvm_features_destroy(fe_drop);
  tplvm_gplvm_destroy(nodyn);
  free(y);
  free(x);
#undef AN_EXPECT
#undef AN_BAD_CONSTRAINT
}

/* Every allocation of a small solve failing in turn: the workspace (through ctx) and the
   start's simulations and predictions (through the model's allocator). No leak, outputs
   untouched; then the objective's one allocation. */
static void test_alloc_failures(void **state) {
  const an_fixture *F = an_fitted();
  const tplvm_motion *sk = F->train[0];
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_gplvm_desc gd;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  tplvm_animate_desc ad;
  tplvm_constraint k[2];
  int len[2] = {12, 12}, T = 4, D = F->d, nv, i;
  double *y = dalloc((size_t)T * D), *x = dalloc((size_t)T * AN_Q), *v, fv, *g;
  tplvm_root_state st;
  tplvm_animate_info rep;
  long base, calls = 0, kk;
  tplvm_result r;
  (void)state;
  memset(&gd, 0, sizeof gd);
  gd.n = 24; gd.d = D; gd.q = AN_Q; gd.y = F->y; /* 12 frames of each of the first two walks */
  gd.ldy = (size_t)D;
  {
    double *yy = dalloc((size_t)24 * D);
    memcpy(yy, F->y, (size_t)12 * D * sizeof(double));
    memcpy(yy + (size_t)12 * D, F->y + (size_t)F->len[0] * D, (size_t)12 * D * sizeof(double));
    gd.y = yy;
    gd.dynamics.n_sequences = 2; gd.dynamics.seq_length = len; gd.dynamics.balanced = 1;
    assert_int_equal(tplvm_gplvm_create(&ctx, &gd, &m), TPLVM_OK);
    free(yy);
  }
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 5;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  memset(k, 0, sizeof k);
  k[0].frame = 0; k[0].joint = F->lheel;
  an_point(sk, sk->motion, &k[0], k[0].target);
  k[1].frame = T - 1; k[1].joint = F->ltoe; k[1].end_site = 1;
  an_point(sk, sk->motion + (size_t)(T - 1) * sk->n_channels, &k[1], k[1].target);
  memset(&ad, 0, sizeof ad);
  ad.model = m; ad.features = F->fe; ad.skeleton = sk; ad.T = T;
  ad.n_constraints = 2; ad.constraints = k;
  ad.max_starts = 3; ad.max_rounds = 2;
  prm.max_iterations = 3;
  ad.param = &prm;
  base = al.live;
  al.calls = 0;
  r = tplvm_animate(&ad, y, (size_t)D, x, AN_Q, &st, &rep);
  assert_true(r >= 0);
  calls = al.calls;
  assert_int_equal(al.live, base);
  assert_int_equal(calls, 1 + 2 * ad.max_starts); /* as documented: workspace, then per start */
  { /* the optional outputs left out: the same sequence */
    double *y2 = dalloc((size_t)T * D);
    tplvm_root_state st2;
    assert_int_equal(tplvm_animate(&ad, y2, (size_t)D, NULL, 0, &st2, NULL), r);
    assert_memory_equal(y2, y, (size_t)T * D * sizeof(double));
    assert_memory_equal(&st2, &st, sizeof st);
    free(y2);
  }
  for (kk = 1; kk <= calls; ++kk) {
    for (i = 0; i < T * D; ++i) y[i] = 7.0;
    for (i = 0; i < T * AN_Q; ++i) x[i] = 7.0;
    memset(&st, AN_SENT, sizeof st);
    memset(&rep, AN_SENT, sizeof rep);
    al.calls = 0;
    al.fail_at = kk;
    r = tplvm_animate(&ad, y, (size_t)D, x, AN_Q, &st, &rep);
    al.fail_at = 0;
    assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
    assert_int_equal(al.live, base);
    for (i = 0; i < T * D; ++i) assert_true(y[i] == 7.0);
    for (i = 0; i < T * AN_Q; ++i) assert_true(x[i] == 7.0);
    {
      tplvm_root_state s2;
      tplvm_animate_info r2;
      memset(&s2, AN_SENT, sizeof s2);
      memset(&r2, AN_SENT, sizeof r2);
      assert_memory_equal(&st, &s2, sizeof st);
      assert_memory_equal(&rep, &r2, sizeof rep);
    }
  }
  printf("  tplvm_animate: each of its %ld allocations failed in turn, no leak, outputs untouched\n", calls);
  /* the objective allocates once, from the model's allocator */
  nv = T * (D + AN_Q) + 3;
  v = dalloc((size_t)nv);
  g = dalloc((size_t)nv);
  for (i = 0; i < T * D; ++i) v[i] = F->y[i];
  for (i = 0; i < T * AN_Q; ++i) v[T * D + i] = 0.1 * i;
  v[nv - 3] = v[nv - 2] = v[nv - 1] = 0.0;
  for (i = 0; i < nv; ++i) g[i] = 3.0;
  fv = 3.0;
  al.calls = 0;
  al.fail_at = 1;
  assert_int_equal(tplvm_animate_objective(&ad, v, 1.0, &fv, g), TPLVM_ERR_OUT_OF_MEMORY);
  al.fail_at = 0;
  assert_true(fv == 3.0);
  for (i = 0; i < nv; ++i) assert_true(g[i] == 3.0);
  assert_int_equal(al.live, base);
  al.calls = 0;
  assert_int_equal(tplvm_animate_objective(&ad, v, 1.0, &fv, g), TPLVM_OK);
  assert_int_equal(al.calls, 1);
  assert_int_equal(al.live, base);
  tplvm_gplvm_destroy(m);
  assert_int_equal(al.live, 0);
  free(v); free(g); free(y); free(x);
}

static int an_teardown(void **state) {
  int s;
  (void)state;
  for (s = 0; s < AN_CASES; ++s) {
    tplvm_motion_destroy(AS.truth[s]);
    free(AS.k[s]);
    free(AS.y[s]);
    free(AS.x[s]);
  }
  memset(&AS, 0, sizeof AS);
  for (s = 0; s < AN_NSEQ; ++s) tplvm_motion_destroy(AF.train[s]);
  tplvm_features_destroy(AF.fe);
  tplvm_gplvm_destroy(AF.m);
  free(AF.y); free(AF.xl); free(AF.mean); free(AF.scale);
  memset(&AF, 0, sizeof AF);
  return 0;
}

int tplvm_test_animate(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_gradient),
    cmocka_unit_test(test_gradient_root_offset),
    cmocka_unit_test(test_gradient_cmu),
    cmocka_unit_test(test_solve_contacts),
    cmocka_unit_test(test_heldout_accuracy),
    cmocka_unit_test(test_heldout_real_walk),
    cmocka_unit_test(test_terms),
    cmocka_unit_test(test_motion_create),
    cmocka_unit_test(test_errors),
    cmocka_unit_test(test_alloc_failures),
  };
  return cmocka_run_group_tests_name("animate", tests, NULL, an_teardown);
}
