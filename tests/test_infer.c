/* Inference of new frames (tplvm_gplvm_infer): missing channels of held-out sequences against
   a nearest-neighbour baseline, independently and jointly under an activity's dynamics; the
   inferred latent points against an independent computation of the documented objective
   (its own kernel evaluation and Cholesky); y_full; training frames recovered; strides; the
   error paths with untouched outputs; an allocation-failure sweep. */
#include "ref.h"


static double dist(int q, const double *a, const double *b) {
  double s = 0.0;
  int c;
  for (c = 0; c < q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
  return sqrt(s);
}

/* The independent reference (kernels from the header's definitions, Cholesky, a GP on
   them: ref_k, ref_gp_*) is in tests/ref.h. */

/* ---- data: two noisy loops in D = 12 channels ------------------------------------------ */

enum { D = 12, Q = 3, NSEQ = 4, NACT = 2, MAXD = 16 };

typedef struct gen {
  double A[D * 4], B[D * 4], off[D];
  test_rng r;
} gen;

static void gen_init(gen *g) {
  int j;
  g->r.s = 0x1f3a5ull;
  for (j = 0; j < D * 4; ++j) g->A[j] = test_normal(&g->r) / sqrt(2.0);
  for (j = 0; j < D * 4; ++j) g->B[j] = test_normal(&g->r) / sqrt(2.0);
  for (j = 0; j < D; ++j) g->off[j] = 1.5 * test_normal(&g->r);
}

/* walk (activity 0): period 20 frames; run (activity 1): 1.6 times bigger, period 13,
   elsewhere in pose space. clean (optional) gets the noise-free frames. */
static void gen_seq(gen *g, int act, int frames, double noise, double *y, double *clean) {
  double ph0 = 6.283185307179586 * test_uniform(&g->r);
  int t, j, c;
  for (t = 0; t < frames; ++t) {
    double ph = ph0 + 6.283185307179586 * t / (act ? 13.0 : 20.0), f[4];
    f[0] = cos(ph); f[1] = sin(ph); f[2] = 0.4 * cos(2 * ph); f[3] = 0.4 * sin(2 * ph);
    for (j = 0; j < D; ++j) {
      const double *M = act ? g->B : g->A;
      double v = act ? g->off[j] : 0.0;
      for (c = 0; c < 4; ++c) v += (act ? 1.6 : 1.0) * M[j * 4 + c] * f[c];
      if (clean) clean[t * D + j] = v;
      y[t * D + j] = v + noise * test_normal(&g->r);
    }
  }
}

/* ---- the fitted fixture ---------------------------------------------------------------- */

typedef struct fixture {
  int ready, failed, n, len[NSEQ], act[NSEQ], start[NSEQ], ht; /* ht: held-out length */
  double *y, *x, *ymean, spread;
  double *hy[NACT], *hclean[NACT]; /* held-out sequences of each activity */
  test_alloc al;                   /* the model's allocator (counting; never fails unless told) */
  tplvm_context ctx;
  tplvm_gplvm *m;
  tplvm_kernel k, dk[NACT];
  ref_gp pose;                     /* pose GP: training latents -> centred data */
  ref_gp dyn[NACT];                /* each activity's dynamics GP */
} fixture;
static fixture FX;

static const double NOISE = 0.05;

static const fixture *fitted(void) {
  fixture *F = &FX;
  static const int LEN_FULL[NSEQ] = {50, 44, 56, 42}, LEN_QUICK[NSEQ] = {36, 30, 40, 32};
  int quick = test_quick(), s, i, j, a;
  gen g;
  tplvm_gplvm_desc desc;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_result res;
  double *yc, *xin, *z, mean_lib[D], scale_lib[D];
  if (F->ready) return F;
  assert_false(F->failed);
  F->failed = 1;
  gen_init(&g);
  F->n = 0;
  for (s = 0; s < NSEQ; ++s) {
    F->len[s] = quick ? LEN_QUICK[s] : LEN_FULL[s];
    F->act[s] = s & 1;
    F->start[s] = F->n;
    F->n += F->len[s];
  }
  F->y = dalloc((size_t)F->n * D);
  for (s = 0; s < NSEQ; ++s) gen_seq(&g, F->act[s], F->len[s], NOISE, F->y + F->start[s] * D, NULL);
  F->ht = quick ? 20 : 30;
  for (a = 0; a < NACT; ++a) {
    F->hy[a] = dalloc((size_t)F->ht * D);
    F->hclean[a] = dalloc((size_t)F->ht * D);
    gen_seq(&g, a, F->ht, NOISE, F->hy[a], F->hclean[a]);
  }
  memset(&desc, 0, sizeof desc);
  desc.n = F->n; desc.d = D; desc.q = Q; desc.y = F->y; desc.ldy = D;
  desc.dynamics.n_sequences = NSEQ;
  desc.dynamics.seq_length = F->len;
  desc.dynamics.seq_activity = F->act;
  desc.dynamics.n_activities = NACT;
  F->ctx = test_context(&F->al, TPLVM_BACKEND_DEFAULT);
  assert_int_equal(tplvm_gplvm_create(&F->ctx, &desc, &F->m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = quick ? 60 : 150;
  res = tplvm_gplvm_fit(F->m, &prm, NULL, NULL, &rep);
  assert_true(res > 0);
  printf("  infer fixture: GPDM fit N = %d, D = %d, Q = %d, 2 activities, %d iterations (%s)\n",
         F->n, D, Q, rep.iterations, tplvm_result_string(res));
  F->x = dalloc((size_t)F->n * Q);
  assert_int_equal(tplvm_gplvm_latent(F->m, F->x, Q), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_kernel(F->m, &F->k), TPLVM_OK);
  for (a = 0; a < NACT; ++a)
    assert_int_equal(tplvm_gplvm_dynamics_kernel(F->m, a, &F->dk[a]), TPLVM_OK);
  /* the data mean, computed here (no scaling: the model only centres) */
  F->ymean = dalloc(D);
  for (j = 0; j < D; ++j) {
    double sacc = 0.0;
    for (i = 0; i < F->n; ++i) sacc += F->y[i * D + j];
    F->ymean[j] = sacc / F->n;
  }
  assert_int_equal(tplvm_gplvm_normalisation(F->m, mean_lib, scale_lib), TPLVM_OK);
  for (j = 0; j < D; ++j) {
    CHECK_LE(fabs(mean_lib[j] - F->ymean[j]), 1e-12 * (1.0 + fabs(F->ymean[j])), "data mean");
    assert_true(scale_lib[j] == 1.0);
  }
  yc = dalloc((size_t)F->n * D);
  for (i = 0; i < F->n; ++i)
    for (j = 0; j < D; ++j) yc[i * D + j] = F->y[i * D + j] - F->ymean[j];
  ref_gp_init(&F->pose, &F->k, F->n, Q, F->x, D, yc);
  free(yc);
  /* dynamics: the pairs (x_t, x_t+1) inside each sequence of the activity, in row order */
  xin = dalloc((size_t)F->n * Q);
  z = dalloc((size_t)F->n * Q);
  for (a = 0; a < NACT; ++a) {
    int np = 0, t;
    for (s = 0; s < NSEQ; ++s) {
      if (F->act[s] != a) continue;
      for (t = 0; t + 1 < F->len[s]; ++t, ++np) {
        memcpy(xin + np * Q, F->x + (F->start[s] + t) * Q, Q * sizeof(double));
        memcpy(z + np * Q, F->x + (F->start[s] + t + 1) * Q, Q * sizeof(double));
      }
    }
    ref_gp_init(&F->dyn[a], &F->dk[a], np, Q, xin, Q, z);
  }
  free(xin);
  free(z);
  {
    double cen[Q] = {0, 0, 0};
    int c;
    for (i = 0; i < F->n; ++i)
      for (c = 0; c < Q; ++c) cen[c] += F->x[i * Q + c] / F->n;
    F->spread = 0.0;
    for (i = 0; i < F->n; ++i) {
      double dd = dist(Q, F->x + i * Q, cen);
      F->spread += dd * dd / F->n;
    }
    F->spread = sqrt(F->spread);
  }
  F->failed = 0;
  F->ready = 1;
  return F;
}

static int fixture_teardown(void **state) {
  int a;
  (void)state;
  tplvm_gplvm_destroy(FX.m);
  if (FX.ready) assert_int_equal(FX.al.live, 0);
  free(FX.y); free(FX.x); free(FX.ymean);
  for (a = 0; a < NACT; ++a) {
    free(FX.hy[a]); free(FX.hclean[a]);
    if (FX.dyn[a].xin) ref_gp_free(&FX.dyn[a]);
  }
  if (FX.pose.xin) ref_gp_free(&FX.pose);
  memset(&FX, 0, sizeof FX);
  return 0;
}

/* ---- the documented objective, computed independently ---------------------------------- */

/* One frame's pose term at x: sum_obs (y_d - mu_d)^2 / (2 s^2) + n_obs/2 ln s^2, normalised
   units (data minus the mean; no lambda prior in these models). */
static double ref_pose_term(const fixture *F, const double *x, const double *y) {
  double mu[D], s2, rr = 0.0, nobs = 0.0;
  int c;
  s2 = ref_gp_point(&F->pose, x, mu);
  for (c = 0; c < D; ++c) {
    double r;
    if (y[c] != y[c]) continue;
    r = (y[c] - F->ymean[c]) - mu[c];
    rr += r * r;
    nobs += 1.0;
  }
  return 0.5 * rr / s2 + 0.5 * nobs * log(s2);
}

/* The whole objective of T frames (activity -1: independent; a >= 0: plus the one-step terms
   sum_t |x_t+1 - mu_a(x_t)|^2 / (2 s_a^2(x_t)) + Q/2 ln s_a^2(x_t)). */
static double ref_objective(const fixture *F, int T, const double *xs, const double *y, int act) {
  double f = 0.0;
  int t, c;
  for (t = 0; t < T; ++t) f += ref_pose_term(F, xs + t * Q, y + t * D);
  if (act >= 0)
    for (t = 0; t + 1 < T; ++t) {
      double mu[Q], s2, ee = 0.0;
      s2 = ref_gp_point(&F->dyn[act], xs + t * Q, mu);
      for (c = 0; c < Q; ++c) ee += (xs[(t + 1) * Q + c] - mu[c]) * (xs[(t + 1) * Q + c] - mu[c]);
      f += 0.5 * ee / s2 + 0.5 * Q * log(s2);
    }
  return f;
}

/* Nearest training frame in the observed channels (Euclidean, data units). */
static int nearest_frame(const fixture *F, const double *y) {
  double best = HUGE_VAL;
  int i, c, bi = -1;
  for (i = 0; i < F->n; ++i) {
    double s = 0.0;
    for (c = 0; c < D; ++c)
      if (y[c] == y[c]) s += (y[c] - F->y[i * D + c]) * (y[c] - F->y[i * D + c]);
    if (s < best) { best = s; bi = i; }
  }
  assert_true(bi >= 0);
  return bi;
}

/* Fourth-order central-difference gradient of the reference objective at xs into g (T x Q);
   the joint objective is stiff (one-step variances ~1e-6), so second order is not enough. */
static void ref_gradient(const fixture *F, int T, const double *xs, const double *y, int act,
                         double *g) {
  double *xp = dalloc((size_t)T * Q), h = 1e-5;
  int i;
  memcpy(xp, xs, (size_t)T * Q * sizeof(double));
  for (i = 0; i < T * Q; ++i) {
    double f1, f_1, f2, f_2;
    xp[i] = xs[i] + h;
    f1 = ref_objective(F, T, xp, y, act);
    xp[i] = xs[i] - h;
    f_1 = ref_objective(F, T, xp, y, act);
    xp[i] = xs[i] + 2.0 * h;
    f2 = ref_objective(F, T, xp, y, act);
    xp[i] = xs[i] - 2.0 * h;
    f_2 = ref_objective(F, T, xp, y, act);
    xp[i] = xs[i];
    g[i] = (8.0 * (f1 - f_1) - (f2 - f_2)) / (12.0 * h);
  }
  free(xp);
}

static double norm2(size_t n, const double *v) {
  double s = 0.0;
  size_t i;
  for (i = 0; i < n; ++i) s += v[i] * v[i];
  return sqrt(s);
}

/* Checks the inferred xs against the reference objective: the reported value and gradient
   norm at xs are the reference's, xs is no worse than the documented start (the nearest
   frames' latent points) and, unless the run hit its iteration limit, a local minimum
   (coordinate probes of +-h do not decrease it). */
static void check_minimum(const fixture *F, int T, const double *xs, const double *y, int act,
                          const tplvm_lbfgs_info *rep, const char *where) {
  double *xp = dalloc((size_t)T * Q), *x0 = dalloc((size_t)T * Q), *g = dalloc((size_t)T * Q);
  double f, f0, worst = 0.0, h = 1e-3 * F->spread, gn;
  int t, c, sgn;
  f = ref_objective(F, T, xs, y, act);
  for (t = 0; t < T; ++t)
    memcpy(x0 + t * Q, F->x + nearest_frame(F, y + t * D) * Q, Q * sizeof(double));
  f0 = ref_objective(F, T, x0, y, act);
  ref_gradient(F, T, xs, y, act, g);
  gn = norm2((size_t)T * Q, g);
  memcpy(xp, xs, (size_t)T * Q * sizeof(double));
  for (t = 0; t < T; ++t)
    for (c = 0; c < Q; ++c)
      for (sgn = -1; sgn <= 1; sgn += 2) {
        double fp;
        xp[t * Q + c] = xs[t * Q + c] + sgn * h;
        fp = ref_objective(F, T, xp, y, act);
        xp[t * Q + c] = xs[t * Q + c];
        if (f - fp > worst) worst = f - fp;
      }
  printf("    %s: %s after %d iterations; reference objective %.8g at the result (reported"
         " %.8g), %.6g at the start; |g| %.3g (reported %.3g); largest decrease by a probe of"
         " %.2g: %.3g\n", where, tplvm_result_string(rep->status), rep->iterations, f, rep->fx,
         f0, gn, rep->gnorm, h, worst);
  assert_true(isfinite(f));
  CHECK_LE(fabs(rep->fx - f), 1e-9 * (1.0 + fabs(f)), where);
  CHECK_LE(fabs(rep->gnorm - gn), 1e-3 * gn + 1e-5, where);
  CHECK_LE(f, f0 + 1e-9 * (1.0 + fabs(f0)), where);
  if (rep->status != TPLVM_STOP_MAX_ITERATIONS) CHECK_LE(worst, 1e-6 * (1.0 + fabs(f)), where);
  free(xp);
  free(x0);
  free(g);
}

/* ---- 1. missing channels of held-out sequences ------------------------------------------ */

static int missing_channel(int a, int c) { return (c + a) % 3 == 0; } /* a third of them */

static void test_missing_data(void **state) {
  const fixture *F = fitted();
  int T = F->ht, a, t, c, mode;
  double *y = dalloc((size_t)T * D), *x = dalloc((size_t)T * Q), *yf = dalloc((size_t)T * D);
  double se_nn = 0.0, se_nn_clean = 0.0, se[2] = {0, 0}, se_clean[2] = {0, 0}, cnt = 0.0;
  double rms_nn, rms[2];
  (void)state;
  for (a = 0; a < NACT; ++a) {
    /* observed copy with a third of the channels removed */
    for (t = 0; t < T; ++t)
      for (c = 0; c < D; ++c) y[t * D + c] = missing_channel(a, c) ? NAN : F->hy[a][t * D + c];
    /* baseline: the nearest training frame in the observed channels */
    for (t = 0; t < T; ++t) {
      int i = nearest_frame(F, y + t * D);
      for (c = 0; c < D; ++c) {
        double e, ec;
        if (!missing_channel(a, c)) continue;
        e = F->y[i * D + c] - F->hy[a][t * D + c];
        ec = F->y[i * D + c] - F->hclean[a][t * D + c];
        se_nn += e * e;
        se_nn_clean += ec * ec;
        cnt += 1.0;
      }
    }
    for (mode = 0; mode < 2; ++mode) {
      int act = mode ? a : -1;
      char where[96];
      tplvm_lbfgs_info rep;
      tplvm_result r;
      fill(x, (size_t)T * Q, NAN);
      fill(yf, (size_t)T * D, NAN);
      rep.status = TPLVM_OK;
      rep.iterations = -1;
      r = tplvm_gplvm_infer(F->m, T, y, D, act, NULL, x, Q, yf, D, &rep);
      assert_true(r > 0);
      assert_true(rep.status == r);
      assert_true(rep.iterations >= 1);
      for (t = 0; t < T * Q; ++t) assert_true(isfinite(x[t]));
      for (t = 0; t < T; ++t) {
        double mu[D];
        ref_gp_point(&F->pose, x + t * Q, mu);
        for (c = 0; c < D; ++c) {
          double v = yf[t * D + c], e, ec;
          assert_true(isfinite(v));
          if (!missing_channel(a, c)) { /* observed: copied exactly */
            assert_memory_equal(&v, &y[t * D + c], sizeof v);
            continue;
          }
          /* missing: the posterior mean at x, against the independent GP */
          CHECK_LE(fabs(v - (mu[c] + F->ymean[c])), 1e-8 * (1.0 + fabs(v)), "y_full mean");
          e = v - F->hy[a][t * D + c];
          ec = v - F->hclean[a][t * D + c];
          se[mode] += e * e;
          se_clean[mode] += ec * ec;
        }
      }
      sprintf(where, "%s held-out sequence, %s", a ? "run" : "walk",
              mode ? "joint under its activity" : "frames independent");
      check_minimum(F, T, x, y, act, &rep, where);
    }
  }
  rms_nn = sqrt(se_nn / cnt);
  rms[0] = sqrt(se[0] / cnt);
  rms[1] = sqrt(se[1] / cnt);
  printf("  missing channels (4 of %d, 2 x %d held-out frames): RMS error vs the held-out"
         " values: GP-LVM independent %.4f, joint (dynamics) %.4f, nearest-neighbour %.4f"
         " (noise %.2f)\n", D, T, rms[0], rms[1], rms_nn, NOISE);
  printf("  against the noise-free values: independent %.4f, joint %.4f, nearest-neighbour"
         " %.4f\n", sqrt(se_clean[0] / cnt), sqrt(se_clean[1] / cnt), sqrt(se_nn_clean / cnt));
  CHECK_LE(rms[0], rms_nn, "independent inference beats the nearest neighbour");
  CHECK_LE(rms[1], rms_nn, "joint inference beats the nearest neighbour");
  CHECK_LE(sqrt(se_clean[0] / cnt), sqrt(se_nn_clean / cnt), "independent, noise-free truth");
  CHECK_LE(sqrt(se_clean[1] / cnt), sqrt(se_nn_clean / cnt), "joint, noise-free truth");
  free(y);
  free(x);
  free(yf);
}

/* ---- 2. training frames, fully observed ------------------------------------------------- */

static void test_training_frames(void **state) {
  const fixture *F = fitted();
  int T = 0, t, c, i, idx[64];
  double y[64 * D], x[64 * Q], yf[64 * D], dmax = 0.0, dsum = 0.0, pe = 0.0, pe0 = 0.0;
  tplvm_lbfgs_info rep;
  (void)state;
  for (i = 3; i < F->n && T < 64; i += 7) idx[T++] = i;
  for (t = 0; t < T; ++t) memcpy(y + t * D, F->y + idx[t] * D, D * sizeof(double));
  assert_true(tplvm_gplvm_infer(F->m, T, y, D, -1, NULL, x, Q, yf, D, &rep) > 0);
  assert_memory_equal(yf, y, (size_t)T * D * sizeof(double)); /* nothing missing */
  for (t = 0; t < T; ++t) {
    double mu[D], mu0[D], dd = dist(Q, x + t * Q, F->x + idx[t] * Q);
    if (dd > dmax) dmax = dd;
    dsum += dd / T;
    ref_gp_point(&F->pose, x + t * Q, mu);
    ref_gp_point(&F->pose, F->x + idx[t] * Q, mu0);
    for (c = 0; c < D; ++c) {
      double e = mu[c] + F->ymean[c] - y[t * D + c], e0 = mu0[c] + F->ymean[c] - y[t * D + c];
      pe += e * e / (T * D);
      pe0 += e0 * e0 / (T * D);
    }
  }
  pe = sqrt(pe);
  pe0 = sqrt(pe0);
  printf("  %d training frames re-inferred: latent distance to the training point mean %.4f,"
         " largest %.4f (spread %.3f); pose RMS at the result %.4f, at the training point"
         " %.4f\n", T, dsum, dmax, F->spread, pe, pe0);
  check_minimum(F, T, x, y, -1, &rep, "training frames");
  CHECK_LE(dmax, 0.25 * F->spread, "inferred latent point near the training point");
  CHECK_LE(dsum, 0.1 * F->spread, "mean latent distance");
  CHECK_LE(pe, 2.0 * NOISE, "pose reproduces the frame");
  CHECK_LE(pe, pe0 * 1.0001 + 1e-12, "pose at least as good as the training point's");
}

/* ---- 3. variants: one observed channel, random masks, strides, param ------------------- */

static void test_variants(void **state) {
  enum { T = 8, LDY = D + 3, LDX = Q + 2, LDF = D + 1 };
  const fixture *F = fitted();
  double y[T * D], ys[T * LDY], x[T * Q], xs[T * LDX], yf[T * D], yfs[T * LDF];
  double y1[D], x1[Q], yf1[D];
  test_rng r = {0x77aull};
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  int t, c, act;
  (void)state;
  /* random masks, at least one observed channel per frame, on the held-out run sequence */
  for (t = 0; t < T; ++t) {
    int seen = 0;
    for (c = 0; c < D; ++c) {
      int miss = test_uniform(&r) < 0.5;
      y[t * D + c] = miss ? NAN : F->hy[1][t * D + c];
      seen += !miss;
    }
    if (!seen) y[t * D + t % D] = F->hy[1][t * D + t % D];
  }
  fill(ys, T * LDY, -3.0);
  for (t = 0; t < T; ++t) memcpy(ys + t * LDY, y + t * D, D * sizeof(double));
  for (act = -1; act <= 1; act += 2) {
    fill(x, T * Q, 0.0);
    fill(xs, T * LDX, -9.0);
    fill(yfs, T * LDF, -9.0);
    assert_true(tplvm_gplvm_infer(F->m, T, y, D, act, NULL, x, Q, yf, D, &rep) > 0);
    assert_true(tplvm_gplvm_infer(F->m, T, ys, LDY, act, NULL, xs, LDX, yfs, LDF, NULL) > 0);
    for (t = 0; t < T; ++t) { /* same result, padding untouched */
      assert_memory_equal(xs + t * LDX, x + t * Q, Q * sizeof(double));
      assert_true(xs[t * LDX + Q] == -9.0 && xs[t * LDX + Q + 1] == -9.0);
      assert_memory_equal(yfs + t * LDF, yf + t * D, D * sizeof(double));
      assert_true(yfs[t * LDF + D] == -9.0);
      for (c = 0; c < D; ++c) assert_true(isfinite(yf[t * D + c]));
    }
    check_minimum(F, T, x, y, act, &rep,
                  act < 0 ? "random masks, independent" : "random masks, joint (run)");
    /* without y_full, x is the same */
    fill(xs, T * Q, 0.0);
    assert_true(tplvm_gplvm_infer(F->m, T, y, D, act, NULL, xs, Q, NULL, 0, NULL) > 0);
    assert_memory_equal(xs, x, T * Q * sizeof(double));
  }
  /* one frame with a single observed channel */
  fill(y1, D, NAN);
  y1[5] = F->hy[0][5];
  assert_true(tplvm_gplvm_infer(F->m, 1, y1, D, -1, NULL, x1, Q, yf1, D, &rep) > 0);
  for (c = 0; c < Q; ++c) assert_true(isfinite(x1[c]));
  assert_true(yf1[5] == y1[5]);
  for (c = 0; c < D; ++c) assert_true(isfinite(yf1[c]));
  check_minimum(F, 1, x1, y1, -1, &rep, "one observed channel");
  /* T = 1 with an activity: no one-step term, the same as independent */
  assert_true(tplvm_gplvm_infer(F->m, 1, y1, D, 0, NULL, xs, Q, NULL, 0, NULL) > 0);
  CHECK_LE(dist(Q, xs, x1), 1e-12, "T = 1 under an activity");
  /* a param with few iterations stops there */
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 2;
  assert_int_equal(tplvm_gplvm_infer(F->m, T, y, D, 1, &prm, x, Q, NULL, 0, &rep),
                   TPLVM_STOP_MAX_ITERATIONS);
  assert_int_equal(rep.iterations, 2);
}

/* tplvm_gplvm_infer_objective against the reference objective and its finite differences;
   tplvm_gplvm_infer_from weighs its starts: the result is never above the best start, the
   best start is the one run from, a caller's start at the optimum wins and stays, the
   optimum in reverse frame order loses; its errors leave x untouched. */
static double infer_obj_eval(void *user, const double *x, double *g, int n) {
  const void **u = (const void **)user;
  double f;
  (void)n;
  if (tplvm_gplvm_infer_objective((const tplvm_gplvm *)u[0], (const tplvm_infer_desc *)u[1], x,
                                  Q, &f, g) < 0)
    return HUGE_VAL;
  return f;
}

static void test_starts_and_objective(void **state) {
  enum { T = 12 };
  const fixture *F = fitted();
  double y[T * D], x[T * Q], x2[T * Q], xf[T * Q], g[T * Q], gr[T * Q], f, fr, worst = 0.0;
  tplvm_infer_desc desc;
  tplvm_infer_info rep, rep2;
  tplvm_gradient_info chk;
  const void *u[2];
  int a, act, t, c, k;
  (void)state;
  for (a = 0; a < NACT; ++a)
    for (act = -1; act <= a; act += a + 1) {
      for (t = 0; t < T; ++t)
        for (c = 0; c < D; ++c)
          y[t * D + c] = missing_channel(a, c) ? NAN : F->hy[a][(t + 3) * D + c];
      memset(&desc, 0, sizeof desc);
      desc.T = T; desc.y = y; desc.ldy = D; desc.activity = act;
      assert_true(tplvm_gplvm_infer_from(F->m, &desc, x, Q, NULL, 0, &rep) > 0);
      /* the result is no worse than any start tried, and the start run from is the best */
      for (k = 0; k < TPLVM_INFER_START_COUNT; ++k) {
        if (rep.f_start[k] != rep.f_start[k]) continue;
        assert_true(rep.f <= rep.f_start[k]);
        assert_true(rep.f_start[rep.start] <= rep.f_start[k]);
      }
      assert_true(rep.f_start[TPLVM_INFER_START_NEAREST] == rep.f_start[TPLVM_INFER_START_NEAREST]);
      assert_true((rep.f_start[TPLVM_INFER_START_FRAMES] == rep.f_start[TPLVM_INFER_START_FRAMES]) == (act >= 0));
      assert_true(rep.f_start[TPLVM_INFER_START_GIVEN] != rep.f_start[TPLVM_INFER_START_GIVEN]);
      /* the objective at the result: the reported value, the reference's, its gradient */
      assert_int_equal(tplvm_gplvm_infer_objective(F->m, &desc, x, Q, &f, g), TPLVM_OK);
      fr = ref_objective(F, T, x, y, act);
      CHECK_LE(fabs(f - rep.f), 1e-9 * (1.0 + fabs(f)), "infer_objective at x vs report.f");
      CHECK_LE(fabs(f - fr), 1e-9 * (1.0 + fabs(f)), "infer_objective vs reference");
      for (t = 0; t < T * Q; ++t) x2[t] = x[t] + 0.05 * sin(1.0 + 3.7 * t); /* off the optimum */
      assert_int_equal(tplvm_gplvm_infer_objective(F->m, &desc, x2, Q, &f, g), TPLVM_OK);
      ref_gradient(F, T, x2, y, act, gr);
      for (t = 0; t < T * Q; ++t) {
        double e = fabs(g[t] - gr[t]) / (1.0 + fabs(gr[t]));
        worst = e > worst ? e : worst;
      }
      u[0] = F->m; u[1] = &desc;
      assert_int_equal(tplvm_check_gradient(NULL, infer_obj_eval, (void *)u, T * Q, x2, 1e-5, 1e-6, &chk), TPLVM_OK);
      CHECK_LE(chk.max_error, 1e-6, "infer_objective gradient vs finite differences");
      /* a caller's start at the result wins (objective at most the others') and stays */
      desc.x_start = x; desc.ld_start = Q;
      assert_true(tplvm_gplvm_infer_from(F->m, &desc, x2, Q, NULL, 0, &rep2) > 0);
      assert_int_equal(rep2.start, TPLVM_INFER_START_GIVEN);
      assert_true(rep2.f <= rep.f + 1e-9 * (1.0 + fabs(rep.f)));
      CHECK_LE(dist(T * Q, x, x2), 1e-3, "a start at the optimum stays there");
      /* the result in reverse frame order (each frame at another frame's pose) loses */
      for (t = 0; t < T; ++t) memcpy(xf + t * Q, x + (T - 1 - t) * Q, Q * sizeof(double));
      desc.x_start = xf;
      assert_true(tplvm_gplvm_infer_from(F->m, &desc, x2, Q, NULL, 0, &rep2) > 0);
      assert_true(rep2.start != TPLVM_INFER_START_GIVEN);
      assert_true(rep2.f_start[TPLVM_INFER_START_GIVEN] > rep2.f_start[rep2.start]);
      /* errors: the caller's x untouched */
      memcpy(x2, x, sizeof x2);
      xf[5] = NAN;
      assert_int_equal(tplvm_gplvm_infer_from(F->m, &desc, x2, Q, NULL, 0, &rep2), TPLVM_ERR_NOT_FINITE);
      desc.ld_start = Q - 1;
      assert_int_equal(tplvm_gplvm_infer_from(F->m, &desc, x2, Q, NULL, 0, &rep2), TPLVM_ERR_INVALID_STRIDE);
      assert_int_equal(tplvm_gplvm_infer_objective(F->m, &desc, x, Q, &f, g), TPLVM_ERR_INVALID_STRIDE);
      desc.x_start = NULL;
      assert_int_equal(tplvm_gplvm_infer_objective(F->m, &desc, x, Q - 1, &f, g), TPLVM_ERR_INVALID_STRIDE);
      assert_int_equal(tplvm_gplvm_infer_objective(F->m, &desc, x, Q, NULL, g), TPLVM_ERR_NULL_ARGUMENT);
      assert_int_equal(tplvm_gplvm_infer_from(F->m, NULL, x2, Q, NULL, 0, &rep2), TPLVM_ERR_NULL_ARGUMENT);
      assert_memory_equal(x2, x, sizeof x2);
      printf("  activity %d for a %s take: start %s won (nearest %.6g, frames %.6g), result %.6g\n",
             act, a ? "second" : "first",
             rep.start == TPLVM_INFER_START_FRAMES ? "frames" : "nearest",
             rep.f_start[TPLVM_INFER_START_NEAREST], rep.f_start[TPLVM_INFER_START_FRAMES], rep.f);
    }
  printf("  infer_objective gradient vs the reference's differences: largest error %.2g\n", worst);
  CHECK_LE(worst, 5e-5, "infer_objective gradient vs reference (its differences' accuracy)");
}

/* The first L-BFGS iteration moves along -g from the start: with max_iterations = 1 the step
   x1 - x0 (x0: the start the report names, found here) must be parallel to minus the
   reference objective's gradient at x0, in both modes; the reported value is the reference
   objective at x1. A wrong gradient of the library's objective shows up as an angle. */
static void test_first_step_direction(void **state) {
  enum { T = 10 };
  const fixture *F = fitted();
  double y[T * D], x0[T * Q], x1[T * Q], g[T * Q], dx[T * Q], cosv, worst = 0.0;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_infer_desc desc;
  tplvm_infer_info irep;
  int a, act, t, c, i;
  (void)state;
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 1;
  for (a = 0; a < NACT; ++a)
    for (act = -1; act <= a; act += a + 1) { /* -1, then the sequence's own activity */
      for (t = 0; t < T; ++t)
        for (c = 0; c < D; ++c)
          y[t * D + c] = missing_channel(a, c) ? NAN : F->hy[a][(t + 5) * D + c];
      memset(&desc, 0, sizeof desc);
      desc.T = T; desc.y = y; desc.ldy = D; desc.activity = act; desc.param = &prm;
      assert_int_equal(tplvm_gplvm_infer_from(F->m, &desc, x1, Q, NULL, 0, &irep),
                       TPLVM_STOP_MAX_ITERATIONS);
      rep = irep.lbfgs;
      if (irep.start == TPLVM_INFER_START_NEAREST) {
        for (t = 0; t < T; ++t)
          memcpy(x0 + t * Q, F->x + nearest_frame(F, y + t * D) * Q, Q * sizeof(double));
      } else { /* a sequence starting from its frames inferred one by one (same param) */
        assert_int_equal(irep.start, TPLVM_INFER_START_FRAMES);
        assert_true(act >= 0);
        assert_true(tplvm_gplvm_infer(F->m, T, y, D, -1, &prm, x0, Q, NULL, 0, NULL) > 0);
      }
      ref_gradient(F, T, x0, y, act, g);
      cosv = 0.0;
      for (i = 0; i < T * Q; ++i) {
        dx[i] = x1[i] - x0[i];
        cosv -= dx[i] * g[i];
      }
      cosv /= norm2(T * Q, dx) * norm2(T * Q, g);
      if (1.0 - cosv > worst) worst = 1.0 - cosv;
      CHECK_LE(1.0 - cosv, 1e-6, act < 0 ? "first step along -g, independent" : "first step along -g, joint");
      CHECK_LE(fabs(rep.fx - ref_objective(F, T, x1, y, act)), 1e-9 * (1.0 + fabs(rep.fx)),
               "reported objective after one iteration");
    }
  printf("  first L-BFGS step against the reference gradient at the start: largest 1 - cos"
         " %.3g\n", worst);
}

/* ---- 4. errors ------------------------------------------------------------------------ */

enum { EBUF = 16 * 32 };
static double EX[EBUF], EYF[EBUF];

static void expect_infer(const tplvm_gplvm *m, int T, const double *y, size_t ldy, int act,
                         const tplvm_lbfgs_param *prm, double *x, size_t ldx, double *yf,
                         size_t ldyf, tplvm_result want, int line) {
  tplvm_lbfgs_info rep, rep0;
  tplvm_result r;
  memset(&rep, 0x5a, sizeof rep);
  rep0 = rep;
  fill(EX, EBUF, -7.0);
  fill(EYF, EBUF, -7.0);
  r = tplvm_gplvm_infer(m, T, y, ldy, act, prm, x, ldx, yf, ldyf, &rep);
  if (r != want) {
    print_error("infer returned %d (%s), expected %d (%s)\n", (int)r, tplvm_result_string(r),
                (int)want, tplvm_result_string(want));
    _fail(__FILE__, line);
  }
  if (!all_equal(EX, EBUF, -7.0) || !all_equal(EYF, EBUF, -7.0) ||
      memcmp(&rep, &rep0, sizeof rep)) {
    print_error("infer wrote an output on error %d\n", (int)want);
    _fail(__FILE__, line);
  }
}
#define EXPECT_INFER(m, T, y, ldy, act, prm, x, ldx, yf, ldyf, want) \
  expect_infer((m), (T), (y), (ldy), (act), (prm), (x), (ldx), (yf), (ldyf), (want), __LINE__)

static void test_errors(void **state) {
  const fixture *F = fitted();
  double y[4 * D], ybad[4 * D];
  tplvm_gplvm_desc desc;
  tplvm_gplvm *plain = NULL;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  const tplvm_gplvm *m = F->m;
  int c, t;
  long calls;
  (void)state;
  memcpy(y, F->hy[0], sizeof y);
  for (t = 0; t < 4; ++t) y[t * D + 1] = NAN;
  calls = FX.al.calls;
  /* sizes and pointers */
  EXPECT_INFER(m, 0, y, D, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_SIZE);
  EXPECT_INFER(m, -3, y, D, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_SIZE);
  EXPECT_INFER(m, 0, y, D, 0, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_SIZE);
  EXPECT_INFER(NULL, 4, y, D, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_INFER(m, 4, NULL, D, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_INFER(m, 4, y, D, -1, NULL, NULL, Q, EYF, D, TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_INFER(m, 4, y, D, 1, NULL, NULL, Q, NULL, 0, TPLVM_ERR_NULL_ARGUMENT);
  /* strides */
  EXPECT_INFER(m, 4, y, D - 1, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_STRIDE);
  EXPECT_INFER(m, 4, y, 0, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_STRIDE);
  EXPECT_INFER(m, 4, y, D, -1, NULL, EX, Q - 1, EYF, D, TPLVM_ERR_INVALID_STRIDE);
  EXPECT_INFER(m, 4, y, D, 0, NULL, EX, 0, EYF, D, TPLVM_ERR_INVALID_STRIDE);
  EXPECT_INFER(m, 4, y, D, -1, NULL, EX, Q, EYF, D - 1, TPLVM_ERR_INVALID_STRIDE);
  EXPECT_INFER(m, 4, y, D, 1, NULL, EX, Q, EYF, 0, TPLVM_ERR_INVALID_STRIDE);
  /* a frame with every channel missing: the first, the last */
  memcpy(ybad, y, sizeof y);
  fill(ybad, D, NAN);
  EXPECT_INFER(m, 4, ybad, D, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_NO_OBSERVED);
  memcpy(ybad, y, sizeof y);
  fill(ybad + 3 * D, D, NAN);
  EXPECT_INFER(m, 4, ybad, D, 1, NULL, EX, Q, EYF, D, TPLVM_ERR_NO_OBSERVED);
  EXPECT_INFER(m, 1, ybad + 3 * D, D, -1, NULL, EX, Q, NULL, 0, TPLVM_ERR_NO_OBSERVED);
  /* Inf, either sign, anywhere */
  memcpy(ybad, y, sizeof y);
  ybad[2 * D + 7] = INFINITY;
  EXPECT_INFER(m, 4, ybad, D, -1, NULL, EX, Q, EYF, D, TPLVM_ERR_NOT_FINITE);
  ybad[2 * D + 7] = -INFINITY;
  EXPECT_INFER(m, 4, ybad, D, 0, NULL, EX, Q, EYF, D, TPLVM_ERR_NOT_FINITE);
  memcpy(ybad, y, sizeof y);
  fill(ybad + D, D, NAN);
  ybad[D + 4] = INFINITY; /* the frame's only non-NaN value is Inf */
  {
    tplvm_result r = tplvm_gplvm_infer(m, 4, ybad, D, -1, NULL, EX, Q, NULL, 0, NULL);
    assert_true(r == TPLVM_ERR_NOT_FINITE || r == TPLVM_ERR_NO_OBSERVED);
  }
  /* activities */
  EXPECT_INFER(m, 4, y, D, NACT, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_ACTIVITY);
  EXPECT_INFER(m, 4, y, D, TPLVM_MAX_ACTIVITIES, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_ACTIVITY);
  EXPECT_INFER(m, 4, y, D, -2, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_ACTIVITY);
  /* an invalid L-BFGS parameter */
  tplvm_lbfgs_param_init(&prm);
  prm.m = 0;
  EXPECT_INFER(m, 4, y, D, -1, &prm, EX, Q, EYF, D, TPLVM_ERR_INVALID_M);
  tplvm_lbfgs_param_init(&prm);
  prm.ftol = 0.7;
  EXPECT_INFER(m, 4, y, D, 1, &prm, EX, Q, EYF, D, TPLVM_ERR_INVALID_FTOL);
  /* argument errors allocate nothing */
  assert_int_equal(FX.al.calls, calls);
  /* Inf in the padding of a strided y is not read */
  {
    double yp[4 * (D + 2)];
    fill(yp, 4 * (D + 2), INFINITY);
    for (t = 0; t < 4; ++t) memcpy(yp + t * (D + 2), y + t * D, D * sizeof(double));
    assert_true(tplvm_gplvm_infer(m, 4, yp, D + 2, -1, NULL, EX, Q, NULL, 0, NULL) > 0);
  }
  /* a model without dynamics: activity -1 works, any activity >= 0 is NO_DYNAMICS */
  memset(&desc, 0, sizeof desc);
  desc.n = F->n; desc.d = D; desc.q = Q; desc.y = F->y; desc.x_init = F->x;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &plain), TPLVM_OK);
  EXPECT_INFER(plain, 4, y, D, 0, NULL, EX, Q, EYF, D, TPLVM_ERR_NO_DYNAMICS);
  EXPECT_INFER(plain, 4, y, D, 1, NULL, EX, Q, EYF, D, TPLVM_ERR_NO_DYNAMICS);
  EXPECT_INFER(plain, 4, y, D, -2, NULL, EX, Q, EYF, D, TPLVM_ERR_INVALID_ACTIVITY);
  fill(EX, EBUF, NAN);
  assert_true(tplvm_gplvm_infer(plain, 4, y, D, -1, NULL, EX, Q, EYF, D, &rep) > 0);
  for (c = 0; c < 4 * Q; ++c) assert_true(isfinite(EX[c]));
  for (t = 0; t < 4; ++t)
    for (c = 0; c < D; ++c) {
      assert_true(isfinite(EYF[t * D + c]));
      if (c != 1) assert_true(EYF[t * D + c] == y[t * D + c]);
    }
  tplvm_gplvm_destroy(plain);
}

/* ---- 5. allocation failures ------------------------------------------------------------ */

static void test_alloc_sweep(void **state) {
  enum { T = 6 };
  const fixture *F = fitted();
  double y[T * D], x[T * Q], yf[T * D], x_ok[T * Q], yf_ok[T * D];
  int t, act;
  (void)state;
  memcpy(y, F->hy[1], sizeof y);
  for (t = 0; t < T; ++t) y[t * D + (t % D)] = NAN;
  for (act = -1; act <= 1; act += 2) {
    long k, live0 = FX.al.live;
    int failures = 0, done = 0;
    assert_true(tplvm_gplvm_infer(F->m, T, y, D, act, NULL, x_ok, Q, yf_ok, D, NULL) > 0);
    for (k = 1; k <= 50 && !done; ++k) {
      tplvm_lbfgs_info rep, rep0;
      tplvm_result r;
      memset(&rep, 0x5a, sizeof rep);
      rep0 = rep;
      fill(x, T * Q, -7.0);
      fill(yf, T * D, -7.0);
      FX.al.fail_at = FX.al.calls + k;
      r = tplvm_gplvm_infer(F->m, T, y, D, act, NULL, x, Q, yf, D, &rep);
      FX.al.fail_at = 0;
      assert_int_equal(FX.al.live, live0);
      if (r < 0) {
        assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
        assert_true(all_equal(x, T * Q, -7.0));
        assert_true(all_equal(yf, T * D, -7.0));
        assert_memory_equal(&rep, &rep0, sizeof rep);
        failures++;
      } else {
        assert_true(r > 0);
        assert_memory_equal(x, x_ok, sizeof x); /* the same result as without the sweep */
        assert_memory_equal(yf, yf_ok, sizeof yf);
        done = 1;
      }
    }
    assert_true(done);
    assert_true(failures >= 1);
    printf("  infer (%s): %d allocation failure(s) handled\n",
           act < 0 ? "independent" : "joint", failures);
  }
}

int tplvm_test_infer(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_missing_data),
    cmocka_unit_test(test_training_frames),
    cmocka_unit_test(test_variants),
    cmocka_unit_test(test_first_step_direction),
    cmocka_unit_test(test_starts_and_objective),
    cmocka_unit_test(test_errors),
    cmocka_unit_test(test_alloc_sweep),
  };
  return cmocka_run_group_tests_name("infer", tests, NULL, fixture_teardown);
}
