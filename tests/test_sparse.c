/* Sparse approximations (tplvm_sparse_desc; NOTES: sparse approximations): the DTC, FITC and
   VFE objectives against an independent dense computation (tests/ref.h: the N x N matrices
   Q_ff, Lambda and C formed and factored plainly), the packed layout and the inducing inputs'
   starts, finite-difference gradients (learnt and fixed inducing inputs, sparse dynamics,
   back-constraints, the locally linear prior, jitter), the exact model recovered with M = N
   and Z = X, prediction (pose and dynamics) against the dense reference after a fit, fits
   that keep fixed inducing inputs and move learnt ones, the error paths and an
   allocation-failure sweep, save and load, the runtime of a sparse GPDM, inference of
   missing channels, and the memory of a large sparse model against an N x N bound. */
#include "ref.h"

static const tplvm_backend BACKENDS[] = {
  TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC,
#ifdef TPLVM_USE_OPENBLAS
  TPLVM_BACKEND_OPENBLAS,
#endif
};
#define NBACKENDS ((int)(sizeof BACKENDS / sizeof BACKENDS[0]))
static const char *BACKEND_NAMES[] = {"default", "builtin", "plainc", "openblas"};
static const char *TYPE_NAMES[] = {"exact", "DTC", "FITC", "VFE"};
static const tplvm_sparse_type TYPES[3] = {TPLVM_SPARSE_DTC, TPLVM_SPARSE_FITC,
                                           TPLVM_SPARSE_VFE};

static const double LN2PI = 1.8378770664093454836;

static char sentinel_object;
#define SENTINEL_MODEL ((tplvm_gplvm *)(void *)&sentinel_object)
#define SENTINEL_RT ((tplvm_runtime *)(void *)&sentinel_object)
#define MAX_SWEEP 600

static double relerr(double a, double b) {
  double d = fabs(a - b), s = fabs(b) > 1.0 ? fabs(b) : 1.0;
  return d != d ? HUGE_VAL : d / s;
}
/* max_i |a_i - b_i| / max(1, |b_i|) */
static double maxrel(int n, const double *a, const double *b) {
  double w = 0.0;
  int i;
  for (i = 0; i < n; ++i) {
    double e = relerr(a[i], b[i]);
    if (e > w) w = e;
  }
  return w;
}
static double maxabs(int n, const double *a) {
  double w = 0.0;
  int i;
  for (i = 0; i < n; ++i)
    if (fabs(a[i]) > w) w = fabs(a[i]);
  return w;
}
static double dist(int q, const double *a, const double *b) {
  double s = 0.0;
  int c;
  for (c = 0; c < q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
  return sqrt(s);
}

static tplvm_real model_eval(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return HUGE_VAL;
  return f;
}

/* ---- independent pieces: exact GP terms, pairs, the normalised data ------------------------ */


/* The pair inputs (frame indices) of activity a, sequences of len[] in row order with
   activities act[], into in[]; returns their number. */
static int pairs_of(int nseq, const int *len, const int *act, int a, int *in) {
  int s, t, start = 0, np = 0;
  for (s = 0; s < nseq; start += len[s], ++s) {
    if (act[s] != a) continue;
    for (t = 0; t + 1 < len[s]; ++t) in[np++] = start + t;
  }
  return np;
}

/* (Y - mean) / scale with the model's own normalisation */
static void normalised_y(const tplvm_gplvm *m, int n, int d, const double *y, double *yn) {
  double *mu = dalloc((size_t)d), *sc = dalloc((size_t)d);
  int i, j;
  assert_int_equal(tplvm_gplvm_normalisation(m, mu, sc), TPLVM_OK);
  for (i = 0; i < n; ++i)
    for (j = 0; j < d; ++j) yn[i * d + j] = (y[i * d + j] - mu[j]) / sc[j];
  free(mu);
  free(sc);
}

/* ---- kernels ---------------------------------------------------------------------------- */

enum { K_RBF, K_RBF_LIN, K_RBF_BIAS };
static const char *KERNEL_NAMES[] = {"RBF+WHITE", "(RBF+LINEAR)+WHITE", "(RBF+BIAS)+WHITE"};

static void rbf_white(tplvm_kernel *k, double t1, double t2, double t3) {
  assert_int_equal(tplvm_kernel_init_rbf_white(k, t1, t2, t3), TPLVM_OK);
}
/* pose kernels: SUM(white-free part, WHITE(20)) at the root */
static void make_kernel(int kind, tplvm_kernel *k) {
  int r0, o0, s0, w0;
  if (kind == K_RBF) {
    rbf_white(k, 1.1, 0.9, 20.0);
    return;
  }
  tplvm_kernel_init(k);
  assert_int_equal(tplvm_kernel_add_rbf(k, 1.1, 0.9, &r0), TPLVM_OK);
  if (kind == K_RBF_LIN) assert_int_equal(tplvm_kernel_add_linear(k, 0.3, &o0), TPLVM_OK);
  else assert_int_equal(tplvm_kernel_add_bias(k, 0.5, &o0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, r0, o0, &s0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(k, 20.0, &w0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, s0, w0, NULL), TPLVM_OK);
}
/* the documented default dynamics kernel: RBF(1, 1) + LINEAR(1) + WHITE(100) */
static void default_dyn_kernel(tplvm_kernel *k) {
  int r0, l0, s0, w0;
  tplvm_kernel_init(k);
  assert_int_equal(tplvm_kernel_add_rbf(k, 1.0, 1.0, &r0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_linear(k, 1.0, &l0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, r0, l0, &s0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(k, 100.0, &w0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, s0, w0, NULL), TPLVM_OK);
}

/* ---- the small configurations: N = 25, D = 4, Q = 2, three sequences, two activities -------- */

enum { SN = 25, SD = 4, SQ = 2, SM = 7, SACT = 2, SNSEQ = 3, SLLK = 4 };
static const int S_LEN[SNSEQ] = {9, 8, 8};
static const int S_ACT[SNSEQ] = {0, 1, 0};

static void small_data(double *y, double *x) {
  test_rng r = {0x5a7e5ull};
  int i, j;
  for (i = 0; i < SN; ++i)
    for (j = 0; j < SD; ++j) y[i * SD + j] = sin(0.7 * i + j) + 0.3 * test_normal(&r) + j;
  for (i = 0; i < SN * SQ; ++i) x[i] = test_normal(&r);
}
/* well-separated latent points: a 5 x 5 grid of spacing 1.3, slightly perturbed, in an order
   that walks the grid (so consecutive frames are neighbours) */
static void grid_latent(double *x) {
  int i;
  for (i = 0; i < SN; ++i) {
    int row = i / 5, col = (row & 1) ? 4 - i % 5 : i % 5;
    x[i * SQ] = 1.3 * (col - 2) + 0.05 * sin(1.0 + i);
    x[i * SQ + 1] = 1.3 * (row - 2) + 0.05 * cos(2.0 + 3.0 * i);
  }
}

typedef struct sp_case {
  const char *name;
  tplvm_sparse_type type;
  int m, dyn_m, fix;
  int kern;        /* K_* pose kernel */
  int dyn;         /* dynamics over S_LEN / S_ACT (two activities) */
  int dyn_default; /* 1: the default dynamics kernel (NULL); 0: RBF(0.8, 1.3) + WHITE(50) */
  int diff, balanced;
  int bc;          /* latent dimension 0 back-constrained by an RBF on Y */
  int ll;          /* the locally linear prior on the free latent dimensions */
  int no_prior, constants, scale, given_z;
  double jitter, lambda, floor; /* floor: the dynamics noise floor as in the desc */
} sp_case;

typedef struct sp_setup {
  tplvm_gplvm_desc desc;
  tplvm_kernel k, dk;
  double y[SN * SD], x[SN * SQ], z[SN * SQ], bck[SN * SN];
  const double *bcp[SQ];
  int nbr[SN * SLLK];
  double w[SN * SLLK];
  const int *lln[SQ];
  const double *llw[SQ];
} sp_setup;

/* Fill s for case c (not to be copied afterwards: desc points into it). grid: the latent
   start is grid_latent instead of random points. The given z (given_z) is a spread of
   perturbed latent points, m x Q. */
static void sp_setup_init(sp_setup *s, const sp_case *c, int grid) {
  int i;
  memset(s, 0, sizeof *s);
  small_data(s->y, s->x);
  if (grid) grid_latent(s->x);
  make_kernel(c->kern, &s->k);
  if (c->dyn_default) default_dyn_kernel(&s->dk);
  else rbf_white(&s->dk, 0.8, 1.3, 50.0);
  for (i = 0; i < SN * SQ; ++i) s->z[i] = s->x[((i / SQ) * 3 % SN) * SQ + i % SQ] + 0.1 * sin(0.3 + i);
  s->desc.n = SN; s->desc.d = SD; s->desc.q = SQ; s->desc.y = s->y; s->desc.ldy = SD;
  s->desc.kernel = &s->k;
  s->desc.x_init = s->x;
  s->desc.x_prior_precision = c->lambda;
  s->desc.scale_data = c->scale;
  s->desc.no_hyper_prior = c->no_prior;
  s->desc.include_constants = c->constants;
  if (c->dyn) {
    s->desc.dynamics.n_sequences = SNSEQ;
    s->desc.dynamics.seq_length = S_LEN;
    s->desc.dynamics.seq_activity = S_ACT;
    s->desc.dynamics.n_activities = SACT;
    s->desc.dynamics.kernel = c->dyn_default ? NULL : &s->dk;
    s->desc.dynamics.differences = c->diff;
    s->desc.dynamics.balanced = c->balanced;
    s->desc.dynamics.noise_floor = c->floor;
  }
  if (c->bc) {
    tplvm_kernel kr;
    tplvm_kernel_init(&kr);
    assert_int_equal(tplvm_kernel_add_rbf(&kr, 1.0, 0.3, NULL), TPLVM_OK);
    assert_int_equal(tplvm_kernel_matrix(NULL, &kr, SN, SD, s->y, SD, s->bck, SN), TPLVM_OK);
    s->bcp[0] = s->bck;
    s->desc.bc_k = s->bcp;
  }
  if (c->ll) {
    tplvm_lle_cov cov;
    memset(&cov, 0, sizeof cov);
    cov.n_nodes = 1;
    cov.node[0].type = TPLVM_COV_EUCLIDEAN;
    cov.node[0].a = cov.node[0].b = -1;
    cov.node[0].f = s->y;
    cov.node[0].ldf = SD;
    cov.node[0].dim = SD;
    assert_int_equal(tplvm_lle_weights(NULL, SN, &cov, SLLK, -1.0, s->nbr, s->w), TPLVM_OK);
    for (i = 0; i < SQ; ++i)
      if (!(c->bc && i == 0)) {
        s->lln[i] = s->nbr;
        s->llw[i] = s->w;
      }
    s->desc.ll_nbr = s->lln;
    s->desc.ll_w = s->llw;
    s->desc.ll_k = SLLK;
    s->desc.ll_sigma2 = 0.5;
  }
  s->desc.sparse.type = c->type;
  s->desc.sparse.m = c->m;
  s->desc.sparse.z = c->given_z ? s->z : NULL;
  s->desc.sparse.dyn_m = c->dyn_m;
  s->desc.sparse.fix_inducing = c->fix;
  s->desc.sparse.jitter = c->jitter;
}

static tplvm_gplvm *sp_create(const tplvm_context *ctx, const sp_setup *s) {
  tplvm_gplvm *m = NULL;
  tplvm_result r = tplvm_gplvm_create(ctx, &s->desc, &m);
  if (r != TPLVM_OK) fail_msg("create: %d (%s)", (int)r, tplvm_result_string(r));
  assert_non_null(m);
  return m;
}

/* inducing counts of activity a: min(dyn_m, its pairs) */
static int dyn_count(const sp_case *c, int a) {
  int in[SN], np = pairs_of(SNSEQ, S_LEN, S_ACT, a, in);
  return c->dyn_m < np ? c->dyn_m : np;
}
/* the documented packed length */
static int expected_params(const sp_case *c, const sp_setup *s) {
  int n = SN * SQ + s->k.n_params, a;
  if (c->dyn) n += SACT * s->dk.n_params;
  if (!c->fix) {
    n += c->m * SQ;
    if (c->dyn)
      for (a = 0; a < SACT; ++a) n += dyn_count(c, a) * SQ;
  }
  return n + (c->bc ? 1 : 0);
}
/* the documented starts: the pose GP's at latent rows floor(k n / m) (or the given z); each
   activity's at its pair inputs floor(k n_a / m_a), in its pair order */
static void start_pose_z(const sp_case *c, const sp_setup *s, double *z) {
  int k;
  if (c->given_z) {
    memcpy(z, s->z, (size_t)c->m * SQ * sizeof(double));
    return;
  }
  for (k = 0; k < c->m; ++k)
    memcpy(z + k * SQ, s->x + ((size_t)k * SN / c->m) * SQ, SQ * sizeof(double));
}
static int start_dyn_z(const sp_case *c, const double *x, int a, double *z) {
  int in[SN], np = pairs_of(SNSEQ, S_LEN, S_ACT, a, in), ma = dyn_count(c, a), k;
  for (k = 0; k < ma; ++k)
    memcpy(z + k * SQ, x + in[(size_t)k * np / ma] * SQ, SQ * sizeof(double));
  return ma;
}

/* The objective at packed p from the header's formulas, for a case without back-constraints
   or the locally linear prior and without an active noise floor: the pose term (sparse by
   ref_sparse_term or exact), sum ln theta, lambda/2 |X|^2, the constants, and the dynamics
   (each activity sparse or exact, sum ln alpha, the first frames' prior). Fixed inducing
   inputs are the documented starts; learnt ones are read from p in the documented order. */
static double ref_objective(const sp_case *c, const sp_setup *s, const tplvm_gplvm *m,
                            const double *p) {
  const double *x = p;
  double *yn = dalloc((size_t)SN * SD), *zs = dalloc((size_t)SN * SQ);
  double *xin = dalloc((size_t)SN * SQ), *zo = dalloc((size_t)SN * SQ), f, xx = 0.0;
  double w = c->balanced ? (double)SD / SQ : 1.0;
  tplvm_kernel kp = s->k, dka[SACT];
  int off = SN * SQ, i, a, st, start;
  assert_false(c->bc || c->ll);
  normalised_y(m, SN, SD, s->y, yn);
  memcpy(kp.log_params, p + off, (size_t)kp.n_params * sizeof(double));
  off += kp.n_params;
  if (c->dyn)
    for (a = 0; a < SACT; ++a) {
      dka[a] = s->dk;
      memcpy(dka[a].log_params, p + off, (size_t)dka[a].n_params * sizeof(double));
      off += dka[a].n_params;
    }
  if (c->m > 0) {
    if (c->fix) start_pose_z(c, s, zs);
    else {
      memcpy(zs, p + off, (size_t)c->m * SQ * sizeof(double));
      off += c->m * SQ;
    }
    f = ref_sparse_term(&kp, c->type, SN, SQ, x, SD, yn, c->m, zs, c->jitter, 1.0);
  } else {
    f = ref_exact_term(&kp, SN, SQ, x, SD, yn, 1.0);
  }
  if (!c->no_prior)
    for (i = 0; i < kp.n_params; ++i) f += kp.log_params[i];
  for (i = 0; i < SN * SQ; ++i) xx += x[i] * x[i];
  if (c->lambda > 0.0) f += 0.5 * c->lambda * xx;
  if (c->constants) {
    f += 0.5 * SN * SD * LN2PI;
    if (c->lambda > 0.0) f += 0.5 * SN * SQ * (LN2PI - log(c->lambda));
  }
  if (c->dyn) {
    for (a = 0; a < SACT; ++a) {
      int in[SN], np = pairs_of(SNSEQ, S_LEN, S_ACT, a, in), r, q, ma = c->dyn_m ? dyn_count(c, a) : 0;
      if (!c->no_prior)
        for (i = 0; i < dka[a].n_params; ++i) f += dka[a].log_params[i];
      for (r = 0; r < np; ++r)
        for (q = 0; q < SQ; ++q) {
          xin[r * SQ + q] = x[in[r] * SQ + q];
          zo[r * SQ + q] = x[(in[r] + 1) * SQ + q] - (c->diff ? x[in[r] * SQ + q] : 0.0);
        }
      if (ma > 0) {
        if (c->fix) start_dyn_z(c, s->x, a, zs);
        else {
          memcpy(zs, p + off, (size_t)ma * SQ * sizeof(double));
          off += ma * SQ;
        }
        f += ref_sparse_term(&dka[a], c->type, np, SQ, xin, SQ, zo, ma, zs, c->jitter, w);
      } else {
        f += ref_exact_term(&dka[a], np, SQ, xin, SQ, zo, w);
      }
      if (c->constants) f += 0.5 * np * SQ * LN2PI;
    }
    for (st = 0, start = 0; st < SNSEQ; start += S_LEN[st], ++st) {
      for (i = 0; i < SQ; ++i) f += 0.5 * x[start * SQ + i] * x[start * SQ + i];
      if (c->constants) f += 0.5 * SQ * LN2PI;
    }
  }
  assert_int_equal(off, tplvm_gplvm_num_params(m));
  free(yn); free(zs); free(xin); free(zo);
  return f;
}

/* ---- 0. the reference itself -------------------------------------------------------------- */

/* The dense reference is what the library is checked against, so it is checked first, on its
   own: with M = N, Z = X and no jitter every type gives the exact term and the exact GP's
   posterior (ref_gp); with fewer inducing inputs the VFE objective is above the exact one (it
   is the negative of a lower bound). */
static void test_reference_self_check(void **state) {
  double y[SN * SD], x[SN * SQ], yc[SN * SD], mu[SD], xs[SQ] = {0.3, -0.4}, mean[SD];
  double fe, fr[4], worst = 0.0, gap;
  tplvm_kernel k;
  ref_gp g;
  int t, i, j, kind;
  (void)state;
  small_data(y, x);
  grid_latent(x);
  for (j = 0; j < SD; ++j) {
    double s = 0.0;
    for (i = 0; i < SN; ++i) s += y[i * SD + j];
    for (i = 0; i < SN; ++i) yc[i * SD + j] = y[i * SD + j] - s / SN;
  }
  for (kind = 0; kind < 3; ++kind) {
    make_kernel(kind, &k);
    fe = ref_exact_term(&k, SN, SQ, x, SD, yc, 1.0);
    for (t = 1; t <= 3; ++t) {
      fr[t] = ref_sparse_term(&k, t, SN, SQ, x, SD, yc, SN, x, -1.0, 1.0);
      if (relerr(fr[t], fe) > worst) worst = relerr(fr[t], fe);
    }
    ref_gp_init(&g, &k, SN, SQ, x, SD, yc);
    for (t = 1; t <= 3; ++t) {
      double v = ref_sparse_predict(&k, t, SN, SQ, x, SD, yc, SN, x, -1.0, xs, mean, 0);
      double ve = ref_gp_point(&g, xs, mu) - ref_sparse_noise(&k, SQ, xs);
      if (maxrel(SD, mean, mu) > worst) worst = maxrel(SD, mean, mu);
      if (relerr(v, ve) > worst) worst = relerr(v, ve);
    }
    ref_gp_free(&g);
  }
  printf("  reference at M = N, Z = X: largest relative difference to the exact term and"
         " posterior %.2g\n", worst);
  CHECK_LE(worst, 1e-9, "dense sparse reference at M = N vs exact");
  /* on random points with 7 inducing inputs: VFE >= exact (the negative of a lower bound) */
  small_data(y, x);
  make_kernel(K_RBF, &k);
  fe = ref_exact_term(&k, SN, SQ, x, SD, yc, 1.0);
  for (t = 1; t <= 3; ++t) fr[t] = ref_sparse_term(&k, t, SN, SQ, x, SD, yc, SM, x, 0.0, 1.0);
  gap = fr[TPLVM_SPARSE_VFE] - fe;
  printf("  7 of 25 inducing: exact %.6g, DTC %.6g, FITC %.6g, VFE %.6g (VFE - exact %.4g)\n",
         fe, fr[1], fr[2], fr[3], gap);
  assert_true(gap > 0.0);
}

/* ---- 1. the objective against the reference --------------------------------------------- */

static void check_objective_case(const sp_case *c, int bi, double *worst) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, BACKENDS[bi]);
  sp_setup *s = (sp_setup *)malloc(sizeof *s);
  test_rng r = {0x0b1ull};
  tplvm_gplvm *m;
  double *p, *g, f0, f1, fr, zs[SN * SQ], zl[SN * SQ];
  int np, pass, i, mm, a;
  char where[400];
  assert_non_null(s);
  sp_setup_init(s, c, 0);
  m = sp_create(&ctx, s);
  np = tplvm_gplvm_num_params(m);
  assert_int_equal(np, expected_params(c, s));
  p = dalloc((size_t)np);
  g = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  /* the packed start: X, the kernels, then the inducing inputs at their documented starts */
  assert_memory_equal(p, s->x, sizeof s->x);
  for (i = 0; i < s->k.n_params; ++i) assert_true(p[SN * SQ + i] == s->k.log_params[i]);
  mm = -1;
  assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, zl, SQ), TPLVM_OK);
  assert_int_equal(mm, c->m);
  if (c->m > 0) {
    start_pose_z(c, s, zs);
    assert_memory_equal(zl, zs, (size_t)c->m * SQ * sizeof(double));
    if (!c->fix)
      assert_memory_equal(p + SN * SQ + s->k.n_params + (c->dyn ? SACT * s->dk.n_params : 0), zs,
                          (size_t)c->m * SQ * sizeof(double));
  }
  if (c->dyn) {
    int off = SN * SQ + s->k.n_params + SACT * s->dk.n_params + (c->fix ? 0 : c->m * SQ);
    for (a = 0; a < SACT; ++a) {
      int ma = c->dyn_m ? start_dyn_z(c, s->x, a, zs) : 0;
      assert_int_equal(tplvm_gplvm_inducing(m, a, &mm, zl, SQ), TPLVM_OK);
      assert_int_equal(mm, ma);
      assert_memory_equal(zl, zs, (size_t)ma * SQ * sizeof(double));
      if (!c->fix) {
        assert_memory_equal(p + off, zs, (size_t)ma * SQ * sizeof(double));
        off += ma * SQ;
      }
    }
  }
  for (pass = 0; pass < 2; ++pass) {
    if (pass == 1) /* move everything: X, hyperparameters, inducing inputs */
      for (i = 0; i < np; ++i) p[i] += (i < SN * SQ ? 0.2 : 0.15) * test_normal(&r);
    fr = ref_objective(c, s, m, p);
    al.calls = 0;
    assert_int_equal(tplvm_gplvm_objective(m, p, &f0, NULL), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f1, g), TPLVM_OK);
    assert_int_equal(al.calls, 0); /* the objective allocates nothing */
    snprintf(where, sizeof where, "%s, %s, pass %d: lib %.15g ref %.15g", c->name,
             BACKEND_NAMES[BACKENDS[bi]], pass, f0, fr);
    if (relerr(f0, fr) > *worst) *worst = relerr(f0, fr);
    CHECK_LE(relerr(f0, fr), 1e-9, where);
    CHECK_LE(relerr(f1, fr), 1e-9, where);
  }
  free(p); free(g);
  tplvm_gplvm_destroy(m);
  assert_int_equal(al.live, 0);
  free(s);
}

static void test_objective_reference(void **state) {
  static const sp_case BASE[] = {
    /* name type m dyn_m fix kern dyn dyn_default diff balanced bc ll no_prior constants scale
       given_z jitter lambda floor */
    {"pose", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0.0, 0.0, 0.0},
    {"pose, linear", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF_LIN, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0.0, 0.0, 0.0},
    {"pose, bias", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF_BIAS, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0.0, 0.0, 0.0},
    {"pose, hyper prior", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF_LIN, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0},
    {"given z, fixed, jitter 0.01, scaled, lambda, constants", TPLVM_SPARSE_DTC, SM, 0, 1, K_RBF, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0.01, 0.7, 0.0},
    {"no jitter, m = 12", TPLVM_SPARSE_DTC, 12, 0, 0, K_RBF_BIAS, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, -1.0, 0.0, 0.0},
    {"pose + dynamics (dyn_m 10 > run's 7 pairs)", TPLVM_SPARSE_DTC, SM, 10, 0, K_RBF, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, -1.0},
    {"pose + dynamics, fixed, differences, balanced, constants", TPLVM_SPARSE_DTC, SM, 5, 1, K_RBF, 1, 1, 1, 1, 0, 0, 0, 1, 0, 0, 0.0, 0.0, -1.0},
    {"dynamics only (pose exact), default dynamics kernel", TPLVM_SPARSE_DTC, 0, 6, 0, K_RBF_LIN, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, -1.0},
    {"pose only with dynamics (dynamics exact)", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, -1.0},
  };
  enum { NB = (int)(sizeof BASE / sizeof BASE[0]) };
  double worst = 0.0;
  int bi, t, ci, kind;
  (void)state;
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (t = 0; t < 3; ++t)
      for (ci = 0; ci < NB; ++ci) {
        sp_case c = BASE[ci];
        char name[160];
        c.type = TYPES[t];
        snprintf(name, sizeof name, "%s: %s, %s", TYPE_NAMES[c.type], c.name, KERNEL_NAMES[c.kern]);
        c.name = name;
        check_objective_case(&c, bi, &worst);
      }
  printf("  objective vs the dense reference: %d configurations x 3 types x %d backends, at the"
         " start and moved: largest relative error %.2g\n", NB, NBACKENDS, worst);
  /* the hyper prior adds sum ln theta; include_constants adds N D/2 ln 2 pi (both sparse) */
  for (t = 0; t < 3; ++t)
    for (kind = 0; kind < 3; ++kind) {
      sp_case c = BASE[0];
      sp_setup *s = (sp_setup *)malloc(sizeof *s);
      tplvm_gplvm *m0, *m1, *m2;
      double *p, f0, f1, f2, want = 0.0;
      int i, np;
      char where[160];
      assert_non_null(s);
      c.type = TYPES[t];
      c.kern = kind;
      sp_setup_init(s, &c, 0);
      m0 = sp_create(NULL, s);
      s->desc.no_hyper_prior = 0;
      m1 = sp_create(NULL, s);
      s->desc.no_hyper_prior = 1;
      s->desc.include_constants = 1;
      m2 = sp_create(NULL, s);
      np = tplvm_gplvm_num_params(m0);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m0, p), TPLVM_OK);
      for (i = SN * SQ; i < np; ++i) p[i] += 0.1 * sin(1.0 + i);
      for (i = 0; i < s->k.n_params; ++i) want += p[SN * SQ + i];
      assert_int_equal(tplvm_gplvm_objective(m0, p, &f0, NULL), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(m1, p, &f1, NULL), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(m2, p, &f2, NULL), TPLVM_OK);
      snprintf(where, sizeof where, "%s %s: with prior - without %.12g, sum ln theta %.12g",
               TYPE_NAMES[c.type], KERNEL_NAMES[kind], f1 - f0, want);
      CHECK_LE(fabs((f1 - f0) - want), 1e-9 * (1.0 + fabs(f0)), where);
      snprintf(where, sizeof where, "%s %s: constants add %.12g, N D/2 ln 2pi %.12g",
               TYPE_NAMES[c.type], KERNEL_NAMES[kind], f2 - f0, 0.5 * SN * SD * LN2PI);
      CHECK_LE(fabs((f2 - f0) - 0.5 * SN * SD * LN2PI), 1e-9 * (1.0 + fabs(f0)), where);
      free(p);
      tplvm_gplvm_destroy(m0);
      tplvm_gplvm_destroy(m1);
      tplvm_gplvm_destroy(m2);
      free(s);
    }
  CHECK_LE(worst, 1e-9, "objective vs reference");
}

/* The pose GP's default start from a PCA start: latent rows floor(k n / m) of the PCA
   positions the model starts from. */
static void test_default_start_pca(void **state) {
  sp_case c = {"pca", TPLVM_SPARSE_FITC, SM, 0, 0, K_RBF, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0.0, 0.0, 0.0};
  sp_setup *s = (sp_setup *)malloc(sizeof *s);
  tplvm_gplvm *m;
  double x[SN * SQ], z[SN * SQ];
  int mm = -1, k;
  (void)state;
  assert_non_null(s);
  sp_setup_init(s, &c, 0);
  s->desc.x_init = NULL;
  m = sp_create(NULL, s);
  assert_int_equal(tplvm_gplvm_latent(m, x, SQ), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, z, SQ), TPLVM_OK);
  assert_int_equal(mm, SM);
  for (k = 0; k < SM; ++k)
    assert_memory_equal(z + k * SQ, x + ((size_t)k * SN / SM) * SQ, SQ * sizeof(double));
  printf("  PCA start: the %d inducing inputs are latent rows floor(k %d / %d), bitwise\n", SM, SN,
         SM);
  tplvm_gplvm_destroy(m);
  free(s);
}

/* ---- 2. gradients ------------------------------------------------------------------------ */

static void test_gradient_fd(void **state) {
  static const sp_case BASE[] = {
    /* name type m dyn_m fix kern dyn dyn_default diff balanced bc ll no_prior constants scale
       given_z jitter lambda floor */
    {"pose, learnt Z", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0},
    {"pose, fixed given Z", TPLVM_SPARSE_DTC, SM, 0, 1, K_RBF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0.0, 0.0, 0.0},
    {"pose, linear, jitter 0.05", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF_LIN, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.05, 0.0, 0.0},
    {"pose, bias, no jitter, no prior, constants, lambda", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF_BIAS, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0, -1.0, 0.6, 0.0},
    {"pose + dynamics sparse", TPLVM_SPARSE_DTC, SM, 5, 0, K_RBF, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0},
    {"pose + dynamics sparse, fixed", TPLVM_SPARSE_DTC, SM, 5, 1, K_RBF, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0},
    {"dynamics only, differences, balanced, jitter 0.02", TPLVM_SPARSE_DTC, 0, 6, 0, K_RBF, 1, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0.02, 0.0, 0.0},
    {"dynamics (dyn_m 10 > 7 pairs), noise floor 0.05 active", TPLVM_SPARSE_DTC, SM, 10, 0, K_RBF_LIN, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.05},
    {"back-constrained dimension 0", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0},
    {"back-constraint + dynamics sparse + lambda + scaled", TPLVM_SPARSE_DTC, SM, 5, 0, K_RBF, 1, 1, 0, 0, 1, 0, 0, 0, 1, 0, 0.0, 0.4, 0.0},
    {"LL prior", TPLVM_SPARSE_DTC, SM, 0, 0, K_RBF, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0.0, 0.0, 0.0},
    {"LL prior + dynamics sparse, fixed", TPLVM_SPARSE_DTC, SM, 5, 1, K_RBF_LIN, 1, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0.0, 0.0, 0.0},
  };
  enum { NB = (int)(sizeof BASE / sizeof BASE[0]) };
  double worst = 0.0;
  int t, ci, i, bad = 0, count = 0;
  (void)state;
  for (t = 0; t < 3; ++t)
    for (ci = 0; ci < NB; ++ci) {
      sp_case c = BASE[ci];
      sp_setup *s = (sp_setup *)malloc(sizeof *s);
      test_alloc al;
      tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
      test_rng r = {0x9a7ull + (uint64_t)ci * 7 + (uint64_t)t};
      tplvm_gradient_info chk;
      tplvm_gplvm *m;
      double *p, f;
      int np;
      assert_non_null(s);
      c.type = TYPES[t];
      sp_setup_init(s, &c, 0);
      m = sp_create(&ctx, s);
      np = tplvm_gplvm_num_params(m);
      if (np != expected_params(&c, s)) {
        print_error("num_params [%s %s]: %d, want %d\n", TYPE_NAMES[c.type], c.name, np,
                    expected_params(&c, s));
        bad++;
      }
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      for (i = 0; i < SN * SQ; ++i) p[i] += 0.3 * test_normal(&r);
      for (i = SN * SQ; i < np; ++i) p[i] += 0.15 * test_normal(&r);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
      /* step 3e-5: the default 1e-4 leaves fourth-order truncation errors of ~1e-6 along the
         back-constrained coordinates (their entries move whole rows of X) */
      assert_int_equal(tplvm_check_gradient(NULL, model_eval, m, np, p, 3e-5, 1e-6, &chk), TPLVM_OK);
      if (!(chk.max_error <= 1e-6)) { /* report every failing case, then fail */
        print_error("gradient [%s, %s]: max_error %.3g > 1e-6, worst index %d of %d\n",
                    TYPE_NAMES[c.type], c.name, chk.max_error, chk.worst_index, np);
        bad++;
      }
      if (chk.max_error > worst) worst = chk.max_error;
      count++;
      free(p);
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
      free(s);
    }
  printf("  gradient checks: %d cases (3 types x %d configurations), %d failing, largest"
         " max_error %.2g\n", count, NB, bad, worst);
  assert_int_equal(bad, 0);
}

/* ---- 3. M = N, Z = X: the exact model ---------------------------------------------------- */

/* With every point an inducing input at its own position and no jitter, Q_ff = K_ff: DTC and
   FITC are the exact terms and VFE's trace vanishes. Moreover dQ_ff = dK_ff there for any
   change of X or of the hyperparameters (K_uu^-1 K_uf = I), and dQ_ff/dZ = 0: with fixed
   inducing inputs the whole gradient is the exact one; with learnt ones the X and
   hyperparameter blocks are, and the inducing block vanishes. */
static void test_exact_limit(void **state) {
  static const sp_case BASE[] = {
    /* name type m dyn_m fix kern dyn dyn_default diff balanced bc ll no_prior constants scale
       given_z jitter lambda floor */
    {"pose, fixed", TPLVM_SPARSE_DTC, SN, 0, 1, K_RBF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, -1.0, 0.0, 0.0},
    {"pose, learnt", TPLVM_SPARSE_DTC, SN, 0, 0, K_RBF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, -1.0, 0.0, 0.0},
    {"pose, linear, fixed", TPLVM_SPARSE_DTC, SN, 0, 1, K_RBF_LIN, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, -1.0, 0.0, 0.0},
    {"dynamics only, fixed", TPLVM_SPARSE_DTC, 0, 20, 1, K_RBF, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1.0, 0.0, 0.0},
    {"dynamics only, learnt, default kernel", TPLVM_SPARSE_DTC, 0, 20, 0, K_RBF, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, -1.0, 0.0, 0.0},
    {"pose + dynamics, fixed, differences", TPLVM_SPARSE_DTC, SN, 20, 1, K_RBF, 1, 0, 1, 0, 0, 0, 0, 0, 0, 1, -1.0, 0.0, 0.0},
  };
  enum { NB = (int)(sizeof BASE / sizeof BASE[0]) };
  double wf = 0.0, wg = 0.0, wz = 0.0;
  int t, ci, i;
  (void)state;
  for (t = 0; t < 3; ++t)
    for (ci = 0; ci < NB; ++ci) {
      sp_case c = BASE[ci];
      sp_setup *s = (sp_setup *)malloc(sizeof *s);
      tplvm_gplvm *ms, *me;
      double *ps, *pe, *gs, *ge, fs, fe, gmax, eg, ez = 0.0;
      int nps, npe, nx;
      char where[200];
      assert_non_null(s);
      c.type = TYPES[t];
      sp_setup_init(s, &c, 1);
      memcpy(s->z, s->x, sizeof s->x); /* z = the starting latent points */
      ms = sp_create(NULL, s);
      memset(&s->desc.sparse, 0, sizeof s->desc.sparse);
      me = sp_create(NULL, s);
      nps = tplvm_gplvm_num_params(ms);
      npe = tplvm_gplvm_num_params(me);
      nx = npe; /* X, the kernels: the exact model's whole vector, the sparse one's start */
      assert_int_equal(nps, npe + (c.fix ? 0 : (c.m + (c.dyn_m ? dyn_count(&c, 0) + dyn_count(&c, 1) : 0)) * SQ));
      ps = dalloc((size_t)nps); pe = dalloc((size_t)npe);
      gs = dalloc((size_t)nps); ge = dalloc((size_t)npe);
      assert_int_equal(tplvm_gplvm_get_params(ms, ps), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_get_params(me, pe), TPLVM_OK);
      assert_memory_equal(ps, pe, (size_t)nx * sizeof(double));
      assert_int_equal(tplvm_gplvm_objective(ms, ps, &fs, gs), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(me, pe, &fe, ge), TPLVM_OK);
      gmax = maxabs(npe, ge);
      eg = 0.0;
      for (i = 0; i < nx; ++i)
        if (fabs(gs[i] - ge[i]) / (gmax > 1.0 ? gmax : 1.0) > eg) eg = fabs(gs[i] - ge[i]) / (gmax > 1.0 ? gmax : 1.0);
      if (nps > nx) ez = maxabs(nps - nx, gs + nx) / (gmax > 1.0 ? gmax : 1.0);
      snprintf(where, sizeof where, "%s, %s: sparse %.15g exact %.15g; gradient %.3g, inducing"
               " block %.3g (of |g| %.3g)", TYPE_NAMES[c.type], c.name, fs, fe, eg, ez, gmax);
      if (relerr(fs, fe) > wf) wf = relerr(fs, fe);
      if (eg > wg) wg = eg;
      if (ez > wz) wz = ez;
      CHECK_LE(relerr(fs, fe), 1e-8, where);
      CHECK_LE(eg, 1e-7, where);
      CHECK_LE(ez, 1e-6, where);
      free(ps); free(pe); free(gs); free(ge);
      tplvm_gplvm_destroy(ms);
      tplvm_gplvm_destroy(me);
      free(s);
    }
  printf("  M = N, Z = X, no jitter (%d configurations x 3 types): objective vs exact %.2g;"
         " gradient (X, hyperparameters) vs exact %.2g; inducing block %.2g, relative to |g|\n",
         NB, wf, wg, wz);
}

/* ---- 4. fits, prediction against the reference ------------------------------------------- */

enum { PN = 40, PD = 6, PQ = 2, PM = 8 };

/* a noisy 1-D curve in PD channels */
static void curve_data(double *y) {
  test_rng r = {0xc0a1ull};
  int i, j;
  for (i = 0; i < PN; ++i) {
    double t = 6.0 * i / PN;
    for (j = 0; j < PD; ++j)
      y[i * PD + j] = sin(t + 0.7 * j) * (1.0 + 0.2 * j) + 0.3 * cos(2.0 * t - j) +
                      0.05 * test_normal(&r) + 0.5 * j;
  }
}

/* the model's current state: X (n x q), kernel, Z, normalised Y */
static void check_predict(const tplvm_gplvm *m, tplvm_sparse_type type, double jitter, int n,
                          int d, int q, const double *y, const double *xs, int nxs,
                          double *we_mean, double *we_var) {
  double *x = dalloc((size_t)n * q), *z = dalloc((size_t)n * q), *yn = dalloc((size_t)n * d);
  double *mean = dalloc((size_t)nxs * d), *var = dalloc((size_t)nxs), *varn = dalloc((size_t)nxs);
  double *mr = dalloc((size_t)d), *mu = dalloc((size_t)d), *sc = dalloc((size_t)d);
  tplvm_kernel k;
  int mm, j, c, noise;
  assert_int_equal(tplvm_gplvm_latent(m, x, q), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, z, q), TPLVM_OK);
  assert_true(mm > 0 && mm <= n);
  assert_int_equal(tplvm_gplvm_normalisation(m, mu, sc), TPLVM_OK);
  normalised_y(m, n, d, y, yn);
  assert_int_equal(tplvm_gplvm_predict(m, nxs, xs, q, mean, d, var, 0), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, nxs, xs, q, NULL, d, varn, 1), TPLVM_OK);
  for (j = 0; j < nxs; ++j)
    for (noise = 0; noise < 2; ++noise) {
      double vr = ref_sparse_predict(&k, type, n, q, x, d, yn, mm, z, jitter, xs + j * q, mr, noise);
      double v = noise ? varn[j] : var[j], e = fabs(v - vr) / vr;
      if (e > *we_var) *we_var = e;
      for (c = 0; c < d && !noise; ++c) {
        e = relerr(mean[j * d + c], mr[c] * sc[c] + mu[c]);
        if (e > *we_mean) *we_mean = e;
      }
    }
  free(x); free(z); free(yn); free(mean); free(var); free(varn); free(mr); free(mu); free(sc);
}

/* d, e: each type, fixed and learnt: a short fit lowers the objective; fixed inducing inputs
   stay bitwise, learnt ones move; prediction equals the reference on the fitted state. */
static void test_fit_predict(void **state) {
  double y[PN * PD], xs[6 * PQ], wm = 0.0, wv = 0.0;
  int t, fix, i;
  (void)state;
  curve_data(y);
  for (t = 0; t < 3; ++t)
    for (fix = 0; fix < 2; ++fix) {
      tplvm_gplvm_desc desc;
      tplvm_gplvm *m = NULL;
      tplvm_lbfgs_param prm;
      tplvm_lbfgs_info rep;
      tplvm_result res;
      double *p, f0, f1, z0[PM * PQ], z1[PM * PQ], x[PN * PQ], moved;
      int np, mm;
      memset(&desc, 0, sizeof desc);
      desc.n = PN; desc.d = PD; desc.q = PQ; desc.y = y; desc.ldy = PD;
      desc.scale_data = 1;
      desc.sparse.type = TYPES[t];
      desc.sparse.m = PM;
      desc.sparse.fix_inducing = fix;
      assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f0, NULL), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, z0, PQ), TPLVM_OK);
      assert_int_equal(mm, PM);
      tplvm_lbfgs_param_init(&prm);
      prm.max_iterations = 30;
      res = tplvm_gplvm_fit(m, &prm, NULL, NULL, &rep);
      assert_true(res > 0);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f1, NULL), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, z1, PQ), TPLVM_OK);
      moved = 0.0;
      for (i = 0; i < PM * PQ; ++i)
        if (fabs(z1[i] - z0[i]) > moved) moved = fabs(z1[i] - z0[i]);
      printf("  %s, %s inducing inputs: fit %.6g -> %.6g in %d iterations (%s); inducing"
             " inputs moved by up to %.3g\n", TYPE_NAMES[TYPES[t]], fix ? "fixed" : "learnt", f0,
             f1, rep.iterations, tplvm_result_string(res), moved);
      assert_true(f1 < f0 - 1.0);
      if (fix) assert_memory_equal(z0, z1, sizeof z0);
      else assert_true(moved > 1e-3);
      if (!fix) /* the learnt ones are the packed vector's last block */
        assert_memory_equal(p + np - PM * PQ, z1, sizeof z1);
      /* prediction at training points, between them and far away */
      assert_int_equal(tplvm_gplvm_latent(m, x, PQ), TPLVM_OK);
      for (i = 0; i < PQ; ++i) {
        xs[i] = x[3 * PQ + i];
        xs[PQ + i] = x[17 * PQ + i];
        xs[2 * PQ + i] = 0.5 * (x[20 * PQ + i] + x[21 * PQ + i]);
        xs[3 * PQ + i] = z1[2 * PQ + i];
        xs[4 * PQ + i] = x[30 * PQ + i] + 0.3 * (i ? 1.0 : -1.0);
        xs[5 * PQ + i] = 8.0 + i;
      }
      check_predict(m, TYPES[t], 0.0, PN, PD, PQ, y, xs, 6, &wm, &wv);
      free(p);
      tplvm_gplvm_destroy(m);
    }
  printf("  predict after the fits vs the dense reference (6 points each): mean %.2g, variance"
         " %.2g (relative)\n", wm, wv);
  CHECK_LE(wm, 1e-8, "predict mean vs reference");
  CHECK_LE(wv, 1e-8, "predict variance vs reference");
}

/* ---- the fitted sparse GPDM shared by the save, runtime and inference tests --------------- */

enum { FD = 12, FQ = 3, FSEQ = 4, FACT = 2, FM = 24, FDM = 16 };

typedef struct gen {
  double A[FD * 4], B[FD * 4], off[FD];
  test_rng r;
} gen;
static void gen_init(gen *g) {
  int j;
  g->r.s = 0x5ba25ull;
  for (j = 0; j < FD * 4; ++j) g->A[j] = test_normal(&g->r) / sqrt(2.0);
  for (j = 0; j < FD * 4; ++j) g->B[j] = test_normal(&g->r) / sqrt(2.0);
  for (j = 0; j < FD; ++j) g->off[j] = 1.5 * test_normal(&g->r);
}
/* walk (activity 0): period 20 frames; run (activity 1): 1.6 times bigger, period 13,
   elsewhere in pose space */
static void gen_seq(gen *g, int act, int frames, double noise, double *y) {
  double ph0 = 6.283185307179586 * test_uniform(&g->r);
  int t, j, c;
  for (t = 0; t < frames; ++t) {
    double ph = ph0 + 6.283185307179586 * t / (act ? 13.0 : 20.0), f[4];
    f[0] = cos(ph); f[1] = sin(ph); f[2] = 0.4 * cos(2 * ph); f[3] = 0.4 * sin(2 * ph);
    for (j = 0; j < FD; ++j) {
      const double *M = act ? g->B : g->A;
      double v = act ? g->off[j] : 0.0;
      for (c = 0; c < 4; ++c) v += (act ? 1.6 : 1.0) * M[j * 4 + c] * f[c];
      y[t * FD + j] = v + noise * test_normal(&g->r);
    }
  }
}

typedef struct fixture {
  int ready, failed, n, len[FSEQ], act[FSEQ], start[FSEQ], ht;
  double *y, *hy[FACT], f_start, f_end, spread;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m;
} fixture;
static fixture FX;

static void fixture_desc(fixture *F, tplvm_gplvm_desc *desc) {
  memset(desc, 0, sizeof *desc);
  desc->n = F->n; desc->d = FD; desc->q = FQ; desc->y = F->y; desc->ldy = FD;
  desc->dynamics.n_sequences = FSEQ;
  desc->dynamics.seq_length = F->len;
  desc->dynamics.seq_activity = F->act;
  desc->dynamics.n_activities = FACT;
  desc->sparse.type = TPLVM_SPARSE_VFE;
  desc->sparse.m = FM;
  desc->sparse.dyn_m = FDM;
}

static const fixture *fitted(void) {
  fixture *F = &FX;
  int quick = test_quick(), s, a, i, c;
  gen g;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_result res;
  double *p, *x, cen[FQ] = {0, 0, 0};
  if (F->ready) return F;
  assert_false(F->failed);
  F->failed = 1;
  gen_init(&g);
  F->n = 0;
  for (s = 0; s < FSEQ; ++s) {
    F->len[s] = quick ? 26 : 32;
    F->act[s] = s & 1;
    F->start[s] = F->n;
    F->n += F->len[s];
  }
  F->y = dalloc((size_t)F->n * FD);
  for (s = 0; s < FSEQ; ++s) gen_seq(&g, F->act[s], F->len[s], 0.05, F->y + F->start[s] * FD);
  F->ht = 16;
  for (a = 0; a < FACT; ++a) {
    F->hy[a] = dalloc((size_t)F->ht * FD);
    gen_seq(&g, a, F->ht, 0.05, F->hy[a]);
  }
  fixture_desc(F, &F->desc);
  assert_int_equal(tplvm_gplvm_create(NULL, &F->desc, &F->m), TPLVM_OK);
  p = dalloc((size_t)tplvm_gplvm_num_params(F->m));
  assert_int_equal(tplvm_gplvm_get_params(F->m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(F->m, p, &F->f_start, NULL), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = quick ? 40 : 80;
  res = tplvm_gplvm_fit(F->m, &prm, NULL, NULL, &rep);
  assert_true(res > 0);
  assert_int_equal(tplvm_gplvm_get_params(F->m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(F->m, p, &F->f_end, NULL), TPLVM_OK);
  free(p);
  x = dalloc((size_t)F->n * FQ);
  assert_int_equal(tplvm_gplvm_latent(F->m, x, FQ), TPLVM_OK);
  for (i = 0; i < F->n; ++i)
    for (c = 0; c < FQ; ++c) cen[c] += x[i * FQ + c] / F->n;
  F->spread = 0.0;
  for (i = 0; i < F->n; ++i) F->spread += dist(FQ, x + i * FQ, cen) * dist(FQ, x + i * FQ, cen) / F->n;
  F->spread = sqrt(F->spread);
  free(x);
  printf("  sparse GPDM fixture (VFE, N = %d, D = %d, Q = %d, M = %d, dyn_m = %d, 2 activities):"
         " objective %.6g -> %.6g in %d iterations (%s); latent spread %.3f\n", F->n, FD, FQ, FM,
         FDM, F->f_start, F->f_end, rep.iterations, tplvm_result_string(res), F->spread);
  assert_true(F->f_end < F->f_start - 1.0);
  F->failed = 0;
  F->ready = 1;
  return F;
}

static int fixture_teardown(void **state) {
  int a;
  (void)state;
  tplvm_gplvm_destroy(FX.m);
  free(FX.y);
  for (a = 0; a < FACT; ++a) free(FX.hy[a]);
  memset(&FX, 0, sizeof FX);
  return 0;
}

/* The fixture's one-step predictions of each sparse activity against the reference on its
   pair inputs, outputs and inducing inputs (the NOTES' prediction, white noise included, as
   tplvm_gplvm_dynamics_predict's variance); its fit moved the learnt inducing inputs. */
static void test_fit_dynamics_predict(void **state) {
  const fixture *F = fitted();
  double *x = dalloc((size_t)F->n * FQ), *xin = dalloc((size_t)F->n * FQ);
  double *zo = dalloc((size_t)F->n * FQ), z[FDM * FQ], xs[4 * FQ], mean[4 * FQ], var[4];
  double mr[FQ], wm = 0.0, wv = 0.0;
  int a, j, c, in[256];
  (void)state;
  assert_true(F->n <= 256);
  assert_int_equal(tplvm_gplvm_latent(F->m, x, FQ), TPLVM_OK);
  for (a = 0; a < FACT; ++a) {
    tplvm_kernel dk;
    int np = pairs_of(FSEQ, F->len, F->act, a, in), ma, r;
    assert_int_equal(tplvm_gplvm_dynamics_kernel(F->m, a, &dk), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_inducing(F->m, a, &ma, z, FQ), TPLVM_OK);
    assert_int_equal(ma, FDM < np ? FDM : np);
    for (r = 0; r < np; ++r)
      for (c = 0; c < FQ; ++c) {
        xin[r * FQ + c] = x[in[r] * FQ + c];
        zo[r * FQ + c] = x[(in[r] + 1) * FQ + c];
      }
    for (j = 0; j < 4; ++j)
      for (c = 0; c < FQ; ++c)
        xs[j * FQ + c] = j < 3 ? xin[(5 + 9 * j) * FQ + c] + 0.05 * j : 4.0 + c;
    assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, 4, xs, FQ, mean, FQ, var), TPLVM_OK);
    for (j = 0; j < 4; ++j) {
      double vr = ref_sparse_predict(&dk, TPLVM_SPARSE_VFE, np, FQ, xin, FQ, zo, ma, z, 0.0,
                                     xs + j * FQ, mr, 1);
      if (maxrel(FQ, mean + j * FQ, mr) > wm) wm = maxrel(FQ, mean + j * FQ, mr);
      if (fabs(var[j] - vr) / vr > wv) wv = fabs(var[j] - vr) / vr;
    }
  }
  printf("  dynamics_predict of the sparse activities vs the dense reference: mean %.2g,"
         " variance %.2g\n", wm, wv);
  CHECK_LE(wm, 1e-8, "dynamics_predict mean vs reference");
  CHECK_LE(wv, 1e-8, "dynamics_predict variance vs reference");
  free(x); free(xin); free(zo);
}

/* ---- 5. errors ---------------------------------------------------------------------------- */

static void expect_create(const tplvm_gplvm_desc *desc, tplvm_result want, int line) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_result r = tplvm_gplvm_create(&ctx, desc, &m);
  if (r != want || m != SENTINEL_MODEL || al.calls != 0 || al.live != 0) {
    print_error("create (line %d): got %d (%s), want %d (%s); out %s; %ld allocations, %ld"
                " live\n", line, (int)r, tplvm_result_string(r), (int)want,
                tplvm_result_string(want), m == SENTINEL_MODEL ? "untouched" : "CHANGED",
                al.calls, al.live);
    if (r == TPLVM_OK && m != SENTINEL_MODEL) tplvm_gplvm_destroy(m);
    _fail(__FILE__, line);
  }
}
#define EXPECT_CREATE(desc, want) expect_create((desc), (want), __LINE__)

static void test_create_errors(void **state) {
  sp_case c = {"errors", TPLVM_SPARSE_DTC, SM, 5, 0, K_RBF, 1, 1, 0, 0, 0, 0, 0, 0, 0, 1, 0.0, 0.0, 0.0};
  sp_setup *s = (sp_setup *)malloc(sizeof *s);
  tplvm_gplvm_desc base, d;
  tplvm_kernel kbad;
  double zbad[SN * SQ];
  int r0, w0, s0, b0, l0, s1;
  tplvm_gplvm *m = NULL;
  (void)state;
  assert_non_null(s);
  sp_setup_init(s, &c, 0);
  base = s->desc;
  /* the base and the valid edges create */
  assert_int_equal(tplvm_gplvm_create(NULL, &base, &m), TPLVM_OK);
  tplvm_gplvm_destroy(m);
  d = base; d.sparse.m = SN; d.sparse.z = NULL; d.sparse.dyn_m = SN;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_gplvm_destroy(m);
  d = base; d.sparse.m = 0; d.sparse.z = NULL; /* dynamics sparse alone */
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_gplvm_destroy(m);
  d = base; d.sparse.jitter = -1.0; d.sparse.fix_inducing = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_gplvm_destroy(m);
  /* the type */
  d = base; d.sparse.type = TPLVM_SPARSE_TYPE_COUNT; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ENUM);
  d = base; d.sparse.type = (tplvm_sparse_type)-1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ENUM);
  d = base; d.sparse.type = (tplvm_sparse_type)99; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ENUM);
  /* counts */
  d = base; d.sparse.m = -1; d.sparse.z = NULL; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.m = SN + 1; d.sparse.z = NULL; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.dyn_m = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.dyn_m = SN + 1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.type = TPLVM_SPARSE_NONE; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.type = TPLVM_SPARSE_NONE; d.sparse.dyn_m = 0; d.sparse.z = NULL;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.type = TPLVM_SPARSE_NONE; d.sparse.m = 0; d.sparse.z = NULL;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; d.sparse.m = 0; d.sparse.dyn_m = 0; d.sparse.z = NULL;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  /* NONE: every other field must be zero ("given without a sparse type") */
  d = base; memset(&d.sparse, 0, sizeof d.sparse); d.sparse.z = s->z;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; memset(&d.sparse, 0, sizeof d.sparse); d.sparse.fix_inducing = 1;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; memset(&d.sparse, 0, sizeof d.sparse); d.sparse.jitter = 0.1;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  d = base; memset(&d.sparse, 0, sizeof d.sparse); /* all zero: the exact model */
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_gplvm_destroy(m);
  d = base; memset(&d.dynamics, 0, sizeof d.dynamics); /* dyn_m without dynamics */
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_INDUCING);
  /* kernels: the white-free part plus one WHITE leaf at the root */
  tplvm_kernel_init(&kbad);
  assert_int_equal(tplvm_kernel_add_rbf(&kbad, 1.0, 1.0, NULL), TPLVM_OK);
  d = base; d.kernel = &kbad; EXPECT_CREATE(&d, TPLVM_ERR_SPARSE_KERNEL); /* RBF alone */
  tplvm_kernel_init(&kbad);
  assert_int_equal(tplvm_kernel_add_rbf(&kbad, 1.0, 1.0, &r0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&kbad, 10.0, &w0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_product(&kbad, r0, w0, NULL), TPLVM_OK);
  d = base; d.kernel = &kbad; EXPECT_CREATE(&d, TPLVM_ERR_SPARSE_KERNEL); /* RBF * WHITE */
  tplvm_kernel_init(&kbad);
  assert_int_equal(tplvm_kernel_add_white(&kbad, 10.0, NULL), TPLVM_OK);
  d = base; d.kernel = &kbad; EXPECT_CREATE(&d, TPLVM_ERR_SPARSE_KERNEL); /* WHITE alone */
  tplvm_kernel_init(&kbad); /* (RBF + WHITE) + WHITE: the part besides the root's WHITE is not white-free */
  assert_int_equal(tplvm_kernel_add_rbf(&kbad, 1.0, 1.0, &r0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&kbad, 10.0, &w0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&kbad, r0, w0, &s0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&kbad, 20.0, &w0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&kbad, s0, w0, NULL), TPLVM_OK);
  d = base; d.kernel = &kbad; EXPECT_CREATE(&d, TPLVM_ERR_SPARSE_KERNEL);
  tplvm_kernel_init(&kbad); /* (RBF + BIAS) + (LINEAR + WHITE): the WHITE is not at the root */
  assert_int_equal(tplvm_kernel_add_rbf(&kbad, 1.0, 1.0, &r0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_bias(&kbad, 1.0, &b0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_linear(&kbad, 1.0, &l0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&kbad, 10.0, &w0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&kbad, r0, b0, &s0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&kbad, l0, w0, &s1), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&kbad, s0, s1, NULL), TPLVM_OK);
  d = base; d.kernel = &kbad; EXPECT_CREATE(&d, TPLVM_ERR_SPARSE_KERNEL);
  tplvm_kernel_init(&kbad); /* a sparse dynamics GP's kernel follows the same rule */
  assert_int_equal(tplvm_kernel_add_rbf(&kbad, 1.0, 1.0, NULL), TPLVM_OK);
  d = base; d.dynamics.kernel = &kbad; EXPECT_CREATE(&d, TPLVM_ERR_SPARSE_KERNEL);
  /* jitter */
  d = base; d.sparse.jitter = NAN; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_JITTER);
  d = base; d.sparse.jitter = INFINITY; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_JITTER);
  d = base; d.sparse.jitter = -INFINITY; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_JITTER);
  /* the given inputs */
  memcpy(zbad, s->z, sizeof zbad);
  zbad[3] = NAN;
  d = base; d.sparse.z = zbad; EXPECT_CREATE(&d, TPLVM_ERR_NOT_FINITE);
  zbad[3] = 0.0;
  zbad[SM * SQ - 1] = -INFINITY;
  d = base; d.sparse.z = zbad; EXPECT_CREATE(&d, TPLVM_ERR_NOT_FINITE);
  zbad[SM * SQ - 1] = 0.0;
  zbad[SM * SQ] = NAN; /* past the m x q inputs: not read */
  d = base; d.sparse.z = zbad;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_gplvm_destroy(m);
  /* the flag */
  d = base; d.sparse.fix_inducing = 2; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  d = base; d.sparse.fix_inducing = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  printf("  create: the sparse fields' errors return their codes, out untouched, no"
         " allocation\n");
  free(s);
}

static void test_inducing_calls(void **state) {
  sp_case c = {"inducing", TPLVM_SPARSE_FITC, SM, 5, 0, K_RBF, 1, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0.0, 0.0, 0.0};
  sp_setup *s = (sp_setup *)malloc(sizeof *s);
  enum { LDZ = SQ + 2 };
  tplvm_gplvm_desc d;
  tplvm_gplvm *m, *plain = NULL, *exact = NULL, *exact_dyn = NULL, *dynonly = NULL;
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  double z[SN * LDZ], zt[SN * SQ];
  int mm, k, a, i;
  long calls;
  (void)state;
  assert_non_null(s);
  sp_setup_init(s, &c, 0);
  m = sp_create(&ctx, s);
  calls = al.calls;
  /* errors: outputs untouched */
  fill(z, SN * LDZ, -7.0);
  mm = -5;
  assert_int_equal(tplvm_gplvm_inducing(m, -2, &mm, z, SQ), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_gplvm_inducing(m, SACT, &mm, z, SQ), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_gplvm_inducing(m, 99, &mm, z, SQ), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_gplvm_inducing(NULL, -1, &mm, z, SQ), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_inducing(m, -1, NULL, z, SQ), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, z, SQ - 1), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_gplvm_inducing(m, 0, &mm, z, 0), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(mm, -5);
  assert_true(all_equal(z, SN * LDZ, -7.0));
  /* the count alone, then padded rows: the padding untouched */
  assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, NULL, 0), TPLVM_OK);
  assert_int_equal(mm, SM);
  assert_int_equal(tplvm_gplvm_inducing(m, -1, &mm, z, LDZ), TPLVM_OK);
  for (k = 0; k < SM; ++k) {
    assert_memory_equal(z + k * LDZ, s->z + k * SQ, SQ * sizeof(double));
    assert_true(z[k * LDZ + SQ] == -7.0 && z[k * LDZ + SQ + 1] == -7.0);
  }
  for (a = 0; a < SACT; ++a) {
    int ma = start_dyn_z(&c, s->x, a, zt);
    mm = -5;
    assert_int_equal(tplvm_gplvm_inducing(m, a, &mm, NULL, 0), TPLVM_OK);
    assert_int_equal(mm, ma);
    assert_int_equal(tplvm_gplvm_inducing(m, a, &mm, z, LDZ), TPLVM_OK);
    for (k = 0; k < ma; ++k) assert_memory_equal(z + k * LDZ, zt + k * SQ, SQ * sizeof(double));
  }
  assert_int_equal(al.calls, calls); /* no allocation */
  /* a sparse model without dynamics: gp >= 0 has none */
  d = s->desc;
  memset(&d.dynamics, 0, sizeof d.dynamics);
  d.sparse.dyn_m = 0;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &plain), TPLVM_OK);
  mm = -5;
  assert_int_equal(tplvm_gplvm_inducing(plain, 0, &mm, z, SQ), TPLVM_ERR_NO_DYNAMICS);
  assert_int_equal(mm, -5);
  assert_int_equal(tplvm_gplvm_inducing(plain, -1, &mm, NULL, 0), TPLVM_OK);
  assert_int_equal(mm, SM);
  /* exact models: 0 inducing inputs, z untouched */
  d = s->desc;
  memset(&d.sparse, 0, sizeof d.sparse);
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &exact_dyn), TPLVM_OK);
  memset(&d.dynamics, 0, sizeof d.dynamics);
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &exact), TPLVM_OK);
  fill(z, SN * LDZ, -7.0);
  mm = -5;
  assert_int_equal(tplvm_gplvm_inducing(exact, -1, &mm, z, SQ), TPLVM_OK);
  assert_int_equal(mm, 0);
  assert_int_equal(tplvm_gplvm_inducing(exact, 0, &mm, z, SQ), TPLVM_ERR_NO_DYNAMICS);
  for (i = -1; i < SACT; ++i) {
    mm = -5;
    assert_int_equal(tplvm_gplvm_inducing(exact_dyn, i, &mm, z, SQ), TPLVM_OK);
    assert_int_equal(mm, 0);
  }
  assert_true(all_equal(z, SN * LDZ, -7.0));
  /* dynamics sparse alone: the pose GP exact */
  d = s->desc;
  d.sparse.m = 0;
  d.sparse.z = NULL;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &dynonly), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_inducing(dynonly, -1, &mm, z, SQ), TPLVM_OK);
  assert_int_equal(mm, 0);
  assert_int_equal(tplvm_gplvm_inducing(dynonly, 1, &mm, z, SQ), TPLVM_OK);
  assert_int_equal(mm, dyn_count(&c, 1));
  printf("  tplvm_gplvm_inducing: errors leave outputs untouched; counts (pose %d, activities"
         " %d, %d; 0 for exact GPs); strides; no allocation\n", SM, dyn_count(&c, 0),
         dyn_count(&c, 1));
  tplvm_gplvm_destroy(m);
  tplvm_gplvm_destroy(plain);
  tplvm_gplvm_destroy(exact);
  tplvm_gplvm_destroy(exact_dyn);
  tplvm_gplvm_destroy(dynonly);
  assert_int_equal(al.live, 0);
  free(s);
}

/* Every allocation of create (sparse GPDM, PCA start, default inducing starts), a short fit,
   predict and the runtime fails in turn: OUT_OF_MEMORY, outputs untouched, no leak; the
   objective allocates nothing. */
typedef struct sweep_user {
  const tplvm_gplvm_desc *desc;
  int stages[5];
} sweep_user;

static tplvm_result sweep_attempt(tplvm_context *ctx, test_alloc *al, void *user) {
  sweep_user *u = (sweep_user *)user;
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_runtime *rt = SENTINEL_RT;
  tplvm_lbfgs_param prm;
  double *p0, *p1, xs[3 * SQ], mean[3 * SD], var[3], f;
  tplvm_result r;
  long calls;
  int np, i;
  r = tplvm_gplvm_create(ctx, u->desc, &m);
  if (r < 0) {
    assert_true(m == SENTINEL_MODEL);
    u->stages[0]++;
    return r;
  }
  np = tplvm_gplvm_num_params(m);
  p0 = dalloc((size_t)np);
  p1 = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p0), TPLVM_OK);
  calls = al->calls;
  assert_int_equal(tplvm_gplvm_objective(m, p0, &f, NULL), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m, p0, &f, p1), TPLVM_OK);
  assert_int_equal(al->calls, calls); /* no allocation, not even a failed one */
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 3;
  r = tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL);
  if (r < 0) {
    assert_int_equal(tplvm_gplvm_get_params(m, p1), TPLVM_OK);
    assert_memory_equal(p0, p1, (size_t)np * sizeof(double));
    u->stages[1]++;
    goto done;
  }
  for (i = 0; i < 3 * SQ; ++i) xs[i] = 0.3 * i - 0.6;
  fill(mean, 3 * SD, -5.0);
  fill(var, 3, -5.0);
  r = tplvm_gplvm_predict(m, 3, xs, SQ, mean, SD, var, 1);
  if (r < 0) {
    assert_true(all_equal(mean, 3 * SD, -5.0));
    assert_true(all_equal(var, 3, -5.0));
    u->stages[2]++;
    goto done;
  }
  r = tplvm_runtime_from_model(ctx, m, &rt);
  if (r < 0) {
    assert_true(rt == SENTINEL_RT);
    u->stages[3]++;
    goto done;
  }
  tplvm_runtime_destroy(rt);
  r = TPLVM_OK;
done:
  tplvm_gplvm_destroy(m);
  free(p0);
  free(p1);
  return r;
}

static void test_alloc_sweep(void **state) {
  sp_case c = {"sweep", TPLVM_SPARSE_DTC, SM, 5, 0, K_RBF, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0};
  sp_setup *s = (sp_setup *)malloc(sizeof *s);
  int bi, t;
  (void)state;
  assert_non_null(s);
  for (t = 0; t < 3; ++t)
    for (bi = 0; bi < NBACKENDS; ++bi) {
      sweep_user u;
      int failures;
      c.type = TYPES[t];
      sp_setup_init(s, &c, 0);
      s->desc.x_init = NULL; /* PCA */
      memset(&u, 0, sizeof u);
      u.desc = &s->desc;
      failures = test_fail_each_alloc(BACKENDS[bi], MAX_SWEEP, sweep_attempt, &u);
      printf("  sparse GPDM (%s, %s) create+objective+fit+predict+runtime: %d allocation"
             " failures handled (create %d, fit %d, predict %d, runtime %d)\n",
             TYPE_NAMES[c.type], BACKEND_NAMES[BACKENDS[bi]], failures, u.stages[0], u.stages[1],
             u.stages[2], u.stages[3]);
      assert_true(u.stages[0] >= 1 && u.stages[1] >= 1 && u.stages[2] >= 1 && u.stages[3] >= 1);
    }
  free(s);
}

/* ---- 6. save and load --------------------------------------------------------------------- */

static void check_reload(const char *name, tplvm_gplvm *m, int d, int q, int nact,
                         int continue_fit) {
  size_t n, n2;
  unsigned char *b = test_model_saved(m, &n), *b2;
  tplvm_gplvm *l = NULL;
  int np = tplvm_gplvm_num_params(m), gp, mm, ml;
  double *p = dalloc((size_t)np), *p2 = dalloc((size_t)np), *g = dalloc((size_t)np);
  double *g2 = dalloc((size_t)np), f, f2, *z, *z2, xs[4 * FQ], v[4], v2[4];
  assert_true(q <= FQ);
  assert_int_equal(tplvm_gplvm_load(NULL, b, n, &l), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_num_params(l), np);
  b2 = test_model_saved(l, &n2);
  assert_true(n2 == n);
  assert_memory_equal(b, b2, n);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_get_params(l, p2), TPLVM_OK);
  assert_memory_equal(p, p2, sizeof(double) * np);
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(l, p, &f2, g2), TPLVM_OK);
  assert_memory_equal(&f, &f2, sizeof f);
  assert_memory_equal(g, g2, sizeof(double) * np);
  for (gp = -1; gp < nact; ++gp) {
    assert_int_equal(tplvm_gplvm_inducing(m, gp, &mm, NULL, 0), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_inducing(l, gp, &ml, NULL, 0), TPLVM_OK);
    assert_int_equal(mm, ml);
    z = dalloc((size_t)(mm ? mm : 1) * q);
    z2 = dalloc((size_t)(mm ? mm : 1) * q);
    assert_int_equal(tplvm_gplvm_inducing(m, gp, &mm, z, (size_t)q), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_inducing(l, gp, &ml, z2, (size_t)q), TPLVM_OK);
    assert_memory_equal(z, z2, (size_t)mm * q * sizeof(double));
    free(z);
    free(z2);
  }
  {
    double *mu = dalloc((size_t)4 * d), *mu2 = dalloc((size_t)4 * d);
    int i;
    for (i = 0; i < 4 * q; ++i) xs[i] = 0.7 * sin(1.1 * i);
    assert_int_equal(tplvm_gplvm_predict(m, 4, xs, (size_t)q, mu, (size_t)d, v, 1), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(l, 4, xs, (size_t)q, mu2, (size_t)d, v2, 1), TPLVM_OK);
    assert_memory_equal(mu, mu2, sizeof(double) * 4 * d);
    assert_memory_equal(v, v2, sizeof v);
    free(mu);
    free(mu2);
  }
  if (continue_fit) { /* a continued fit: from the reloaded model as from the original */
    tplvm_lbfgs_param prm;
    tplvm_lbfgs_param_init(&prm);
    prm.max_iterations = 10;
    assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
    assert_true(tplvm_gplvm_fit(l, &prm, NULL, NULL, NULL) > 0);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_get_params(l, p2), TPLVM_OK);
    assert_memory_equal(p, p2, sizeof(double) * np);
  }
  printf("  %-44s %7lu bytes: same bytes, objective %.6g and gradient bitwise, inducing inputs"
         " and predictions equal%s\n", name, (unsigned long)n, f,
         continue_fit ? ", 10 more iterations equal" : "");
  tplvm_gplvm_destroy(l);
  free(b); free(b2); free(p); free(p2); free(g); free(g2);
}

static void test_save_load(void **state) {
  const fixture *F = fitted();
  int t;
  (void)state;
  check_reload("fitted sparse GPDM (VFE, learnt inducing)", F->m, FD, FQ, FACT, 0);
  for (t = 0; t < 3; ++t) {
    sp_case c = {"saved", TPLVM_SPARSE_DTC, SM, 5, 1, K_RBF_LIN, 1, 1, 1, 0, 0, 0, 0, 0, 1, 1, 0.02, 0.0, 0.0};
    sp_setup *s = (sp_setup *)malloc(sizeof *s);
    tplvm_gplvm *m;
    tplvm_lbfgs_param prm;
    char name[96];
    int fix;
    assert_non_null(s);
    for (fix = 0; fix < 2; ++fix) {
      c.type = TYPES[t];
      c.fix = fix;
      sp_setup_init(s, &c, 0);
      m = sp_create(NULL, s);
      tplvm_lbfgs_param_init(&prm);
      prm.max_iterations = 5;
      assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
      snprintf(name, sizeof name, "sparse GPDM (%s, %s given z, jitter 0.02)", TYPE_NAMES[c.type],
               fix ? "fixed" : "learnt");
      check_reload(name, m, SD, SQ, SACT, 1);
      tplvm_gplvm_destroy(m);
    }
    free(s);
  }
}

/* ---- 7. the runtime of a sparse GPDM ----------------------------------------------------- */

static tplvm_runtime_state *state_new(const tplvm_runtime *rt, void **mem) {
  size_t size = tplvm_runtime_state_size(rt);
  tplvm_runtime_state *st = NULL;
  *mem = balloc(size);
  assert_int_equal(tplvm_runtime_state_init(rt, *mem, size, &st), TPLVM_OK);
  assert_non_null(st);
  return st;
}

static void test_runtime(void **state) {
  const fixture *F = fitted();
  tplvm_runtime *rt = NULL, *rt2 = NULL;
  tplvm_runtime_info info;
  tplvm_runtime_state *st, *st2;
  void *mem, *mem2;
  unsigned char *b, *b2;
  size_t size, size2;
  double *x = dalloc((size_t)F->n * FQ), *pts, e_pose = 0.0, e_x = 0.0, e_w = 0.0, e_p = 0.0;
  int npts = 0, i, a, c, qq, dd, mm;
  (void)state;
  assert_int_equal(tplvm_gplvm_latent(F->m, x, FQ), TPLVM_OK);
  assert_int_equal(tplvm_runtime_from_model(NULL, F->m, &rt), TPLVM_OK);
  assert_int_equal(tplvm_runtime_query(rt, &info), TPLVM_OK);
  printf("  runtime of the sparse GPDM: n = %d (inducing inputs %d, frames %d), d = %d, q = %d,"
         " %d activities, state %lu bytes\n", info.n, FM, F->n, info.d, info.q,
         info.n_activities, (unsigned long)info.state_bytes);
  assert_int_equal(info.n, FM);
  assert_int_equal(tplvm_runtime_dims(rt, &qq, &dd, &mm), info.n);
  assert_true(qq == FQ && dd == FD && mm == FACT && info.n_activities == FACT);
  st = state_new(rt, &mem);
  pts = dalloc((size_t)((F->n + 2) / 3 + 12) * FQ);
  for (i = 0; i < F->n; i += 3, ++npts) memcpy(pts + npts * FQ, x + i * FQ, FQ * sizeof(double));
  for (i = 0; i < 12; ++i, ++npts)
    for (c = 0; c < FQ; ++c)
      pts[npts * FQ + c] = x[(7 * i % F->n) * FQ + c] + (i < 10 ? 0.2 : 3.0) * F->spread * sin(1.0 + i + c);
  for (i = 0; i < npts; ++i) {
    const double *xi = pts + i * FQ;
    double pose[FD], pm[FD], xn[FQ], xr[FQ], w[FACT], wm[FACT], mu[FACT * FQ], e;
    assert_int_equal(tplvm_runtime_pose(rt, st, xi, pose), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(F->m, 1, xi, FQ, pm, FD, NULL, 0), TPLVM_OK);
    if ((e = maxrel(FD, pose, pm)) > e_pose) e_pose = e;
    assert_int_equal(tplvm_runtime_step(rt, st, xi, xn, w, pose), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_mixture_weights(F->m, xi, wm), TPLVM_OK);
    for (c = 0; c < FQ; ++c) xr[c] = 0.0;
    for (a = 0; a < FACT; ++a) {
      assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, 1, xi, FQ, mu + a * FQ, FQ, NULL),
                       TPLVM_OK);
      for (c = 0; c < FQ; ++c) xr[c] += wm[a] * mu[a * FQ + c];
    }
    if ((e = maxrel(FQ, xn, xr)) > e_x) e_x = e;
    if ((e = maxrel(FACT, w, wm)) > e_w) e_w = e;
    assert_int_equal(tplvm_gplvm_predict(F->m, 1, xn, FQ, pm, FD, NULL, 0), TPLVM_OK);
    if ((e = maxrel(FD, pose, pm)) > e_p) e_p = e;
  }
  printf("  at %d points: runtime_pose vs predict %.2g; step: x_next vs the mixture of"
         " dynamics_predict means %.2g, weights vs mixture_weights %.2g, pose at x_next vs"
         " predict %.2g\n", npts, e_pose, e_x, e_w, e_p);
  CHECK_LE(e_pose, 1e-10, "runtime_pose vs predict");
  CHECK_LE(e_x, 1e-9, "step x_next vs the mixture of dynamics means");
  CHECK_LE(e_w, 1e-11, "step weights vs mixture_weights");
  CHECK_LE(e_p, 1e-10, "step pose vs predict at x_next");
  /* save, load: the same bytes again, the same steps bitwise */
  b = test_runtime_saved(rt, &size);
  assert_int_equal(tplvm_runtime_load(NULL, b, size, &rt2), TPLVM_OK);
  b2 = test_runtime_saved(rt2, &size2);
  assert_true(size2 == size);
  assert_memory_equal(b, b2, size);
  st2 = state_new(rt2, &mem2);
  for (i = 0; i < npts; ++i) {
    double xa[FQ], xb[FQ], wa[FACT], wb[FACT], pa[FD], pb[FD];
    assert_int_equal(tplvm_runtime_step(rt, st, pts + i * FQ, xa, wa, pa), TPLVM_OK);
    assert_int_equal(tplvm_runtime_step(rt2, st2, pts + i * FQ, xb, wb, pb), TPLVM_OK);
    assert_memory_equal(xa, xb, sizeof xa);
    assert_memory_equal(wa, wb, sizeof wa);
    assert_memory_equal(pa, pb, sizeof pa);
  }
  { /* a 200-step trajectory */
    double ta[FQ], tb[FQ];
    memcpy(ta, x, sizeof ta);
    memcpy(tb, x, sizeof tb);
    for (i = 0; i < 200; ++i) {
      double na[FQ], nb[FQ];
      assert_int_equal(tplvm_runtime_step(rt, st, ta, na, NULL, NULL), TPLVM_OK);
      assert_int_equal(tplvm_runtime_step(rt2, st2, tb, nb, NULL, NULL), TPLVM_OK);
      assert_memory_equal(na, nb, sizeof na);
      memcpy(ta, na, sizeof na);
      memcpy(tb, nb, sizeof nb);
    }
    assert_true(isfinite(ta[0]) && isfinite(ta[1]) && isfinite(ta[2]));
  }
  assert_int_equal(tplvm_runtime_query(rt2, &info), TPLVM_OK);
  assert_int_equal(info.n, FM);
  printf("  runtime saved (%lu bytes), loaded, saved again identically; steps and a 200-step"
         " trajectory bitwise the same\n", (unsigned long)size);
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  free(mem); free(mem2); free(b); free(b2); free(x); free(pts);
}

/* ---- 8. inference of missing channels ----------------------------------------------------- */

static int missing_channel(int a, int c) { return (c + a) % 3 == 0; } /* a third of them */

static double infer_obj_eval(void *user, const double *x, double *g, int n) {
  const void **u = (const void **)user;
  double f;
  (void)n;
  if (tplvm_gplvm_infer_objective((const tplvm_gplvm *)u[0], (const tplvm_infer_desc *)u[1], x,
                                  FQ, &f, g) < 0)
    return HUGE_VAL;
  return f;
}

/* the documented inference objective with the sparse posterior (tests/ref.h): per frame
   sum_obs (y_d - mu_d)^2 / (2 s^2) + n_obs/2 ln s^2 in normalised units, s^2 with the noise;
   with activity a the one-step terms of its sparse dynamics GP */
static double ref_infer_objective(const fixture *F, int T, const double *xs, const double *y,
                                  int act) {
  double *x = dalloc((size_t)F->n * FQ), *yn = dalloc((size_t)F->n * FD), *z = dalloc((size_t)F->n * FQ);
  double *xin = dalloc((size_t)F->n * FQ), *zo = dalloc((size_t)F->n * FQ);
  double mu[FD], mean[FD], sc[FD], f = 0.0;
  tplvm_kernel k;
  int mm, t, c, in[256];
  assert_int_equal(tplvm_gplvm_latent(F->m, x, FQ), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_kernel(F->m, &k), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_inducing(F->m, -1, &mm, z, FQ), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_normalisation(F->m, mu, sc), TPLVM_OK);
  normalised_y(F->m, F->n, FD, F->y, yn);
  for (t = 0; t < T; ++t) {
    double s2 = ref_sparse_predict(&k, TPLVM_SPARSE_VFE, F->n, FQ, x, FD, yn, mm, z, 0.0,
                                   xs + t * FQ, mean, 1), rr = 0.0, nobs = 0.0;
    for (c = 0; c < FD; ++c) {
      double r;
      if (y[t * FD + c] != y[t * FD + c]) continue;
      r = (y[t * FD + c] - mu[c]) / sc[c] - mean[c];
      rr += r * r;
      nobs += 1.0;
    }
    f += 0.5 * rr / s2 + 0.5 * nobs * log(s2);
  }
  if (act >= 0) {
    tplvm_kernel dk;
    int np = pairs_of(FSEQ, F->len, F->act, act, in), r, ma;
    assert_int_equal(tplvm_gplvm_dynamics_kernel(F->m, act, &dk), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_inducing(F->m, act, &ma, z, FQ), TPLVM_OK);
    for (r = 0; r < np; ++r)
      for (c = 0; c < FQ; ++c) {
        xin[r * FQ + c] = x[in[r] * FQ + c];
        zo[r * FQ + c] = x[(in[r] + 1) * FQ + c];
      }
    for (t = 0; t + 1 < T; ++t) {
      double m1[FQ], ee = 0.0;
      double s2 = ref_sparse_predict(&dk, TPLVM_SPARSE_VFE, np, FQ, xin, FQ, zo, ma, z, 0.0,
                                     xs + t * FQ, m1, 1);
      for (c = 0; c < FQ; ++c) ee += (xs[(t + 1) * FQ + c] - m1[c]) * (xs[(t + 1) * FQ + c] - m1[c]);
      f += 0.5 * ee / s2 + 0.5 * FQ * log(s2);
    }
  }
  free(x); free(yn); free(z); free(xin); free(zo);
  return f;
}

static void test_inference(void **state) {
  enum { T = 8 };
  const fixture *F = fitted();
  double *y = dalloc((size_t)F->ht * FD), *x = dalloc((size_t)F->ht * FQ);
  double *yf = dalloc((size_t)F->ht * FD), xl[T * FQ], xt[256 * FQ], ymean[FD];
  double se = 0.0, se_mean = 0.0, cnt = 0.0, worst_g = 0.0, worst_f = 0.0;
  tplvm_infer_desc desc;
  tplvm_gradient_info chk;
  tplvm_lbfgs_info rep;
  const void *u[2];
  int a, act, t, c, i;
  (void)state;
  assert_true(F->n <= 256);
  assert_int_equal(tplvm_gplvm_latent(F->m, xt, FQ), TPLVM_OK);
  for (c = 0; c < FD; ++c) {
    ymean[c] = 0.0;
    for (i = 0; i < F->n; ++i) ymean[c] += F->y[i * FD + c] / F->n;
  }
  /* the objective's gradient by finite differences, and its value by the reference */
  for (a = 0; a < FACT; ++a)
    for (act = -1; act <= a; act += a + 1) {
      double f, fr;
      for (t = 0; t < T; ++t)
        for (c = 0; c < FD; ++c)
          y[t * FD + c] = missing_channel(a, c) ? NAN : F->hy[a][(t + 2) * FD + c];
      for (t = 0; t < T; ++t) /* near training frames of the activity, off any optimum */
        for (c = 0; c < FQ; ++c)
          xl[t * FQ + c] = xt[(F->start[a] + 4 + t) * FQ + c] + 0.03 * sin(1.0 + 3.7 * (t * FQ + c));
      memset(&desc, 0, sizeof desc);
      desc.T = T; desc.y = y; desc.ldy = FD; desc.activity = act;
      assert_int_equal(tplvm_gplvm_infer_objective(F->m, &desc, xl, FQ, &f, NULL), TPLVM_OK);
      fr = ref_infer_objective(F, T, xl, y, act);
      if (relerr(f, fr) > worst_f) worst_f = relerr(f, fr);
      u[0] = F->m; u[1] = &desc;
      assert_int_equal(tplvm_check_gradient(NULL, infer_obj_eval, (void *)u, T * FQ, xl, 1e-5,
                                            1e-6, &chk), TPLVM_OK);
      if (chk.max_error > worst_g) worst_g = chk.max_error;
      printf("    infer objective, %s frames, activity %d: %.8g (reference %.8g), gradient"
             " max_error %.2g\n", a ? "run" : "walk", act, f, fr, chk.max_error);
    }
  CHECK_LE(worst_f, 1e-9, "infer_objective vs the sparse reference");
  CHECK_LE(worst_g, 1e-6, "infer_objective gradient vs finite differences");
  /* held-out frames with a third of the channels missing: better than the data mean */
  for (a = 0; a < FACT; ++a)
    for (act = -1; act <= a; act += a + 1) {
      int T2 = F->ht;
      for (t = 0; t < T2; ++t)
        for (c = 0; c < FD; ++c) y[t * FD + c] = missing_channel(a, c) ? NAN : F->hy[a][t * FD + c];
      fill(x, (size_t)T2 * FQ, NAN);
      assert_true(tplvm_gplvm_infer(F->m, T2, y, FD, act, NULL, x, FQ, yf, FD, &rep) > 0);
      for (t = 0; t < T2; ++t)
        for (c = 0; c < FD; ++c) {
          double e, em;
          if (!missing_channel(a, c)) {
            assert_memory_equal(&yf[t * FD + c], &y[t * FD + c], sizeof(double));
            continue;
          }
          e = yf[t * FD + c] - F->hy[a][t * FD + c];
          em = ymean[c] - F->hy[a][t * FD + c];
          se += e * e;
          se_mean += em * em;
          cnt += 1.0;
        }
    }
  printf("  missing channels of held-out frames (%d of %d channels, 2 x %d frames, independent"
         " and joint): RMS error %.4f, predicting the data mean %.4f\n", (FD + 2) / 3, FD, F->ht,
         sqrt(se / cnt), sqrt(se_mean / cnt));
  CHECK_LE(sqrt(se / cnt), 0.8 * sqrt(se_mean / cnt), "inference vs the data mean");
  free(y); free(x); free(yf);
}

/* ---- 9. memory -------------------------------------------------------------------------- */

typedef struct peak_alloc {
  test_alloc a;
  size_t peak;
} peak_alloc;
static void *peak_alloc_fn(size_t size, void *user) {
  peak_alloc *m = (peak_alloc *)user;
  void *p = test_alloc_fn(size, &m->a);
  if (m->a.bytes > m->peak) m->peak = m->a.bytes;
  return p;
}
static void peak_free_fn(void *ptr, void *user) { test_free_fn(ptr, &((peak_alloc *)user)->a); }

static void test_memory(void **state) {
  enum { MN = 3000, MD = 10, MQ = 2, MM = 40 };
  double *y = dalloc((size_t)MN * MD), *p, *g, f;
  double bound = 30.0 * MN * MM * 8 + 64.0 * MN * 8 + 1048576.0, dense = (double)MN * MN * 8;
  test_rng r = {0x3e3e3ull};
  int i, j, t, np;
  (void)state;
  for (i = 0; i < MN; ++i) {
    double u = 6.0 * i / MN, v = cos(3.0 * u);
    for (j = 0; j < MD; ++j) y[i * MD + j] = sin(u + j) * v + 0.3 * cos(u * j) + 0.05 * test_normal(&r);
  }
  assert_true(bound < dense);
  for (t = 0; t < 3; ++t) {
    peak_alloc pa;
    tplvm_context ctx;
    tplvm_gplvm_desc desc;
    tplvm_gplvm *m = NULL;
    memset(&pa, 0, sizeof pa);
    memset(&ctx, 0, sizeof ctx);
    ctx.allocator.alloc_fn = peak_alloc_fn;
    ctx.allocator.free_fn = peak_free_fn;
    ctx.allocator.user_data = &pa;
    memset(&desc, 0, sizeof desc);
    desc.n = MN; desc.d = MD; desc.q = MQ; desc.y = y; desc.ldy = MD;
    desc.sparse.type = TYPES[t];
    desc.sparse.m = MM;
    assert_int_equal(tplvm_gplvm_create(&ctx, &desc, &m), TPLVM_OK);
    np = tplvm_gplvm_num_params(m);
    assert_int_equal(np, MN * MQ + 3 + MM * MQ);
    p = dalloc((size_t)np);
    g = dalloc((size_t)np);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
    assert_true(isfinite(f));
    printf("  %s, N = %d, D = %d, Q = %d, M = %d: peak %.2f MB over create + objective with"
           " gradient; bound 30 N M + 64 N doubles + 1 MiB = %.2f MB; one N x N matrix %.1f MB\n",
           TYPE_NAMES[TYPES[t]], MN, MD, MQ, MM, pa.peak / 1e6, bound / 1e6, dense / 1e6);
    CHECK_LE((double)pa.peak, bound, "peak bytes of a sparse model");
    tplvm_gplvm_destroy(m);
    assert_int_equal(pa.a.live, 0);
    free(p);
    free(g);
  }
  free(y);
}

int tplvm_test_sparse(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_reference_self_check),
    cmocka_unit_test(test_objective_reference),
    cmocka_unit_test(test_default_start_pca),
    cmocka_unit_test(test_gradient_fd),
    cmocka_unit_test(test_exact_limit),
    cmocka_unit_test(test_fit_predict),
    cmocka_unit_test(test_fit_dynamics_predict),
    cmocka_unit_test(test_create_errors),
    cmocka_unit_test(test_inducing_calls),
    cmocka_unit_test(test_alloc_sweep),
    cmocka_unit_test(test_save_load),
    cmocka_unit_test(test_runtime),
    cmocka_unit_test(test_inference),
    cmocka_unit_test(test_memory),
  };
  return cmocka_run_group_tests_name("sparse", tests, NULL, fixture_teardown);
}
