/* Back-constraints (paper Eq. 3, Sec. 4.2) and the transition similarity (Eq. 9): the mapping
   X_c = K_c a_c + a_c0 against our own matrix-vector products, the packed layout, the
   objective and its gradient against an unconstrained model at the implied X (chain rule
   computed here), finite-difference gradients over the constraint kinds and priors, Eq. 9
   against a direct double sum, the topology a cylinder constraint imposes on periodic data,
   and the error and allocation-failure paths. */
#include "ref.h"


static const tplvm_backend BACKENDS[] = {
  TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC,
#ifdef TPLVM_USE_OPENBLAS
  TPLVM_BACKEND_OPENBLAS,
#endif
};
#define NBACKENDS ((int)(sizeof BACKENDS / sizeof BACKENDS[0]))
static const char *BACKEND_NAMES[] = {"default", "builtin", "plainc", "openblas"};

static char sentinel_object;
#define SENTINEL_MODEL ((tplvm_gplvm *)(void *)&sentinel_object)
#define MAX_SWEEP 500
static const double TWO_PI = 6.283185307179586;

static double absmax(const double *a, int n) {
  double m = 0.0;
  int i;
  for (i = 0; i < n; ++i)
    if (fabs(a[i]) > m) m = fabs(a[i]);
  return m;
}

/* ---- data: two sequences round one loop in pose space, at two speeds -------------------- */

/* len[s] frames with phase ph0[s] + 2 pi t / period[s]; pose y = A f(phase) + offset s b +
   noise, f = (cos, sin, h2 cos 2., h2 sin 2.); t (optional) gets frame times, sequence s
   starting at 100 s. */
static void make_loop(int d, const int *len, const double *period, const double *ph0,
                      double h2, double offset, double noise, uint64_t seed, double *y,
                      double *phase, double *t) {
  test_rng r;
  double *A = dalloc((size_t)d * 4), *b = dalloc((size_t)d);
  int s, k, j, i = 0;
  r.s = seed;
  for (j = 0; j < d * 4; ++j) A[j] = test_normal(&r) / sqrt(2.0);
  for (j = 0; j < d; ++j) b[j] = test_normal(&r) / sqrt((double)d);
  for (s = 0; s < 2; ++s)
    for (k = 0; k < len[s]; ++k, ++i) {
      double ph = ph0[s] + TWO_PI * k / period[s], f[4];
      f[0] = cos(ph); f[1] = sin(ph); f[2] = h2 * cos(2 * ph); f[3] = h2 * sin(2 * ph);
      phase[i] = ph;
      if (t) t[i] = 100.0 * s + k;
      for (j = 0; j < d; ++j)
        y[i * d + j] = A[j * 4] * f[0] + A[j * 4 + 1] * f[1] + A[j * 4 + 2] * f[2] +
                       A[j * 4 + 3] * f[3] + offset * s * b[j] + noise * test_normal(&r);
    }
  free(A);
  free(b);
}

/* K(F, F) of RBF(1, gamma) on n x dim features, through the library (an input here) */
static void rbf_matrix(int n, int dim, const double *f, double gamma, double *k) {
  tplvm_kernel kr;
  tplvm_kernel_init(&kr);
  assert_int_equal(tplvm_kernel_add_rbf(&kr, 1.0, gamma, NULL), TPLVM_OK);
  assert_int_equal(tplvm_kernel_matrix(NULL, &kr, n, dim, f, (size_t)dim, k, (size_t)n),
                   TPLVM_OK);
}

/* ---- the small fixture: n = 20, d = 6, q <= 3, sequences of 12 and 8 frames ------------- */

enum { BN = 20, BD = 6, BK = 4 };
static const int B_LEN[2] = {12, 8};
enum { K_FREE, K_Y, K_Y2, K_COS, K_SIN, K_TR_Y, K_PROD, K_GATE, K_COUNT };
static const char *K_NAMES[] = {"free", "rbf(Y)", "rbf(Y) wide", "rbf(cos)", "rbf(sin)",
                                "transition + rbf(Y)", "rbf(Y) .* rbf(cos)",
                                "transition + rbf(Y) .* gate"};

static struct bc_fixture {
  int ready;
  double y[BN * BD], phase[BN], t[BN], cph[BN], sph[BN], xinit[BN * 3];
  double k[K_COUNT][BN * BN];
  int nbr[BN * BK];
  double w[BN * BK];
} F;

static void fixture(void) {
  static const double PER[2] = {12.0, 8.0}, PH0[2] = {0.3, 1.1};
  double md = 0.0, s[4] = {4.0, 10.0, 104.0, 106.0};
  int set[4] = {0, 1, 0, 1};
  int i, j, c;
  tplvm_lle_cov cov;
  if (F.ready) return;
  make_loop(BD, B_LEN, PER, PH0, 0.5, 0.6, 0.05, 0xbc01ull, F.y, F.phase, F.t);
  for (i = 0; i < BN; ++i) {
    F.cph[i] = cos(F.phase[i]);
    F.sph[i] = sin(F.phase[i]);
  }
  for (i = 0; i < BN; ++i)
    for (j = 0; j < BN; ++j)
      for (c = 0; c < BD; ++c) md += (F.y[i * BD + c] - F.y[j * BD + c]) * (F.y[i * BD + c] - F.y[j * BD + c]);
  md /= (double)BN * (BN - 1);
  memset(F.k, 0, sizeof F.k);
  rbf_matrix(BN, BD, F.y, 2.0 / md, F.k[K_Y]);
  rbf_matrix(BN, BD, F.y, 0.5 / md, F.k[K_Y2]);
  rbf_matrix(BN, 1, F.cph, 4.0, F.k[K_COS]);
  rbf_matrix(BN, 1, F.sph, 4.0, F.k[K_SIN]);
  assert_int_equal(tplvm_transition_similarity(BN, F.t, 4, s, set, 0.5, F.k[K_TR_Y], BN),
                   TPLVM_OK);
  assert_int_equal(tplvm_transition_gate(BN, F.t, 4, s, 0.5, F.k[K_GATE], BN), TPLVM_OK);
  for (i = 0; i < BN * BN; ++i) {
    F.k[K_GATE][i] = F.k[K_GATE][i] * F.k[K_Y][i] + F.k[K_TR_Y][i];
    F.k[K_TR_Y][i] += F.k[K_Y][i];
    F.k[K_PROD][i] = F.k[K_Y][i] * F.k[K_COS][i];
  }
  for (i = 0; i < BN; ++i) { /* a smooth start: loop coordinates plus a data channel */
    F.xinit[i * 3] = 1.1 * cos(F.phase[i]) + 0.2 * F.y[i * BD];
    F.xinit[i * 3 + 1] = 0.9 * sin(F.phase[i]) - 0.1 * F.y[i * BD + 1];
    F.xinit[i * 3 + 2] = 0.5 * F.y[i * BD + 2] + 0.3 * (i >= B_LEN[0]);
  }
  memset(&cov, 0, sizeof cov);
  cov.n_nodes = 1;
  cov.node[0].type = TPLVM_COV_EUCLIDEAN;
  cov.node[0].a = cov.node[0].b = -1;
  cov.node[0].f = F.y;
  cov.node[0].ldf = BD;
  cov.node[0].dim = BD;
  assert_int_equal(tplvm_lle_weights(NULL, BN, &cov, BK, -1.0, F.nbr, F.w), TPLVM_OK);
  F.ready = 1;
}

/* one configuration of a back-constrained model on the fixture */
typedef struct bc_case {
  const char *name;
  int q;
  int kind[3];      /* K_* per latent dimension */
  int dyn;          /* GPDM dynamics over the two sequences (default dynamics kernel) */
  int ll;           /* locally linear prior on the free dimensions */
  int linear;       /* pose kernel RBF + LINEAR + WHITE instead of the default */
  int xinit;        /* start from F.xinit instead of PCA */
  double lambda;    /* x_prior_precision */
  int bias_matters; /* the objective is not translation invariant: dL/da_c0 != 0 */
} bc_case;

typedef struct bc_setup {
  tplvm_gplvm_desc desc;
  const double *bck[3];
  const int *lln[3];
  const double *llw[3];
  tplvm_kernel kern;
  int nbc, slot[3];
} bc_setup;

/* Fill s (not to be copied afterwards: desc points into it). */
static void bc_setup_init(bc_setup *s, const bc_case *c) {
  int i;
  fixture();
  memset(s, 0, sizeof *s);
  s->desc.n = BN; s->desc.d = BD; s->desc.q = c->q; s->desc.y = F.y; s->desc.ldy = BD;
  for (i = 0; i < c->q; ++i) {
    s->bck[i] = c->kind[i] == K_FREE ? NULL : F.k[c->kind[i]];
    s->slot[i] = c->kind[i] == K_FREE ? -1 : s->nbc++;
    if (c->ll && c->kind[i] == K_FREE) {
      s->lln[i] = F.nbr;
      s->llw[i] = F.w;
    }
  }
  s->desc.bc_k = s->bck;
  if (c->ll) {
    s->desc.ll_nbr = s->lln;
    s->desc.ll_w = s->llw;
    s->desc.ll_k = BK;
    s->desc.ll_sigma2 = 0.5;
  }
  if (c->dyn) {
    s->desc.dynamics.n_sequences = 2;
    s->desc.dynamics.seq_length = B_LEN;
  }
  if (c->linear) {
    int r0, l0, s0, w0;
    tplvm_kernel_init(&s->kern);
    assert_int_equal(tplvm_kernel_add_rbf(&s->kern, 1.0, 1.0, &r0), 0);
    assert_int_equal(tplvm_kernel_add_linear(&s->kern, 0.5, &l0), 0);
    assert_int_equal(tplvm_kernel_add_sum(&s->kern, r0, l0, &s0), 0);
    assert_int_equal(tplvm_kernel_add_white(&s->kern, 100.0, &w0), 0);
    assert_int_equal(tplvm_kernel_add_sum(&s->kern, s0, w0, NULL), 0);
    s->desc.kernel = &s->kern;
  }
  if (c->xinit) s->desc.x_init = F.xinit;
  s->desc.x_prior_precision = c->lambda;
}

static tplvm_gplvm *bc_make(const tplvm_context *ctx, const bc_setup *s) {
  tplvm_gplvm *m = NULL;
  tplvm_result r = tplvm_gplvm_create(ctx, &s->desc, &m);
  if (r != TPLVM_OK) fail_msg("create: %d (%s)", (int)r, tplvm_result_string(r));
  assert_non_null(m);
  return m;
}

/* Eq. 3 here: x_ic = sum_j K_c(i,j) p[j q + c] + bias (constrained), p[i q + c] (free);
   sc (optional) gets sum_j |K_ij a_j| + |bias|, the size of the rounding. */
static void implied_x(const bc_setup *s, const double *p, int np, double *x, double *sc) {
  int q = s->desc.q, i, j, c;
  for (c = 0; c < q; ++c)
    for (i = 0; i < BN; ++i) {
      double acc, mag;
      if (!s->bck[c]) {
        x[i * q + c] = p[i * q + c];
        if (sc) sc[i * q + c] = fabs(p[i * q + c]);
        continue;
      }
      acc = p[np - s->nbc + s->slot[c]];
      mag = fabs(acc);
      for (j = 0; j < BN; ++j) {
        acc += s->bck[c][i * BN + j] * p[j * q + c];
        mag += fabs(s->bck[c][i * BN + j] * p[j * q + c]);
      }
      x[i * q + c] = acc;
      if (sc) sc[i * q + c] = mag;
    }
}

static tplvm_real model_eval(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return HUGE_VAL;
  return f;
}

/* parameters away from the start: a, biases and log hyperparameters perturbed */
static void perturb(const bc_setup *s, double *p, int np, uint64_t seed) {
  test_rng r;
  int i, nq = BN * s->desc.q;
  r.s = seed;
  for (i = 0; i < nq; ++i) p[i] += 0.15 * test_normal(&r) * (fabs(p[i]) > 1.0 ? fabs(p[i]) : 1.0);
  for (i = nq; i < np - s->nbc; ++i) p[i] += 0.2 * test_normal(&r);
  for (i = np - s->nbc; i < np; ++i) p[i] += 0.5 + 0.5 * test_normal(&r);
}

/* ---- 1. the mapping and the packed layout ------------------------------------------------ */

static void test_mapping(void **state) {
  static const bc_case CASES[] = {
    {"cylinder, PCA start", 3, {K_COS, K_SIN, K_FREE}, 0, 0, 0, 0, 0.0, 0},
    {"rbf(Y) on dimension 1, x_init", 3, {K_FREE, K_Y, K_FREE}, 0, 0, 0, 1, 0.0, 0},
    {"cylinder, dynamics, LL prior, x_init", 3, {K_COS, K_SIN, K_FREE}, 1, 1, 0, 1, 0.0, 1},
    {"all constrained, linear pose kernel", 2, {K_Y, K_PROD, K_FREE}, 0, 0, 1, 0, 0.0, 1},
  };
  int ci, i, c;
  (void)state;
  for (ci = 0; ci < (int)(sizeof CASES / sizeof CASES[0]); ++ci) {
    const bc_case *cs = &CASES[ci];
    bc_setup s, su;
    test_alloc al;
    tplvm_context ctx = test_context(&al, TPLVM_BACKEND_BUILTIN);
    tplvm_gplvm *m, *mu;
    tplvm_kernel k, dk;
    int q = cs->q, nq = BN * cs->q, np, ndyn = 0, sl;
    double *p, *p2, *x = dalloc((size_t)nq), *xr = dalloc((size_t)nq), *sc = dalloc((size_t)nq);
    double *xu = dalloc((size_t)nq), worst = 0.0;
    test_rng r = {0x3a9ull + (uint64_t)ci};
    bc_setup_init(&s, cs);
    m = bc_make(&ctx, &s);
    /* num_params = N Q + pose kernel params (+ dynamics params) + one bias per constrained dim */
    assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
    if (cs->dyn) {
      assert_int_equal(tplvm_gplvm_dynamics_kernel(m, 0, &dk), TPLVM_OK);
      ndyn = dk.n_params;
      assert_int_equal(ndyn, 4); /* the documented default RBF + LINEAR + WHITE */
    }
    np = tplvm_gplvm_num_params(m);
    assert_int_equal(np, nq + k.n_params + ndyn + s.nbc);
    p = dalloc((size_t)np);
    p2 = dalloc((size_t)np);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    for (i = 0; i < k.n_params; ++i) assert_true(p[nq + i] == k.log_params[i]);
    for (i = 0; i < ndyn; ++i) assert_true(p[nq + k.n_params + i] == dk.log_params[i]);
    /* after create: latent = K_c a_c + a_c0 (constrained), = packed entries (free) */
    assert_int_equal(tplvm_gplvm_latent(m, x, (size_t)q), TPLVM_OK);
    implied_x(&s, p, np, xr, sc);
    for (i = 0; i < nq; ++i) {
      double e = fabs(x[i] - xr[i]) / (sc[i] > 1.0 ? sc[i] : 1.0);
      if (e > worst) worst = e;
    }
    CHECK_LE(worst, 1e-12, cs->name);
    for (i = 0; i < BN; ++i)
      for (c = 0; c < q; ++c)
        if (!s.bck[c]) assert_true(x[i * q + c] == p[i * q + c]);
    /* the start: free columns are the PCA / x_init ones; constrained ones a fit to them */
    su = s;
    su.desc.bc_k = NULL;
    su.desc.ll_nbr = NULL; su.desc.ll_w = NULL; su.desc.ll_k = 0;
    su.desc.kernel = cs->linear ? &su.kern : NULL;
    mu = bc_make(&ctx, &su);
    assert_int_equal(tplvm_gplvm_latent(mu, xu, (size_t)q), TPLVM_OK);
    tplvm_gplvm_destroy(mu);
    for (c = 0; c < q; ++c) {
      double res = 0.0, tot = 0.0, mu0 = 0.0;
      if (!s.bck[c]) {
        for (i = 0; i < BN; ++i) assert_true(x[i * q + c] == xu[i * q + c]);
        continue;
      }
      for (i = 0; i < BN; ++i) mu0 += xu[i * q + c] / BN;
      for (i = 0; i < BN; ++i) {
        res += (x[i * q + c] - xu[i * q + c]) * (x[i * q + c] - xu[i * q + c]);
        tot += (xu[i * q + c] - mu0) * (xu[i * q + c] - mu0);
      }
      /* a least-squares fit does better than the best constant (its own bias alone) */
      if (!(res < tot)) fail_msg("[%s] dim %d: start residual %.3g >= variance %.3g", cs->name, c, res, tot);
      printf("  [%s] dim %d (%s): start fit explains %.1f%% of the %s column\n", cs->name, c,
             K_NAMES[cs->kind[c]], 100.0 * (1.0 - res / tot), cs->xinit ? "x_init" : "PCA");
    }
    /* set_params with arbitrary a, biases and hyperparameters: the latent positions follow */
    for (i = 0; i < nq; ++i) p2[i] = 2.0 * test_normal(&r);
    for (i = nq; i < np - s.nbc; ++i) p2[i] = p[i] + 0.1 * test_normal(&r);
    for (i = np - s.nbc; i < np; ++i) p2[i] = 3.0 * test_normal(&r);
    assert_int_equal(tplvm_gplvm_set_params(m, p2), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_latent(m, x, (size_t)q), TPLVM_OK);
    implied_x(&s, p2, np, xr, sc);
    worst = 0.0;
    for (i = 0; i < nq; ++i) {
      double e = fabs(x[i] - xr[i]) / (sc[i] > 1.0 ? sc[i] : 1.0);
      if (e > worst) worst = e;
    }
    CHECK_LE(worst, 1e-12, cs->name);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    assert_memory_equal(p, p2, (size_t)np * sizeof(double)); /* round trip */
    assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
    for (i = 0; i < k.n_params; ++i) assert_true(k.log_params[i] == p2[nq + i]);
    if (cs->dyn) {
      assert_int_equal(tplvm_gplvm_dynamics_kernel(m, 0, &dk), TPLVM_OK);
      for (i = 0; i < ndyn; ++i) assert_true(dk.log_params[i] == p2[nq + k.n_params + i]);
    }
    /* the biases are the last nbc entries, in dimension order: bias s shifts only its column */
    for (sl = 0; sl < s.nbc; ++sl) {
      double *x0 = dalloc((size_t)nq);
      memcpy(x0, x, (size_t)nq * sizeof(double));
      memcpy(p, p2, (size_t)np * sizeof(double));
      p[np - s.nbc + sl] += 2.5;
      assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_latent(m, x0, (size_t)q), TPLVM_OK);
      for (i = 0; i < BN; ++i)
        for (c = 0; c < q; ++c) {
          double want = x[i * q + c] + (s.slot[c] == sl ? 2.5 : 0.0);
          if (!(fabs(x0[i * q + c] - want) <= 1e-12 * (sc[i * q + c] > 1.0 ? sc[i * q + c] : 1.0) + 1e-12))
            fail_msg("[%s] bias %d: x[%d][%d] = %.17g, want %.17g", cs->name, sl, i, c,
                     x0[i * q + c], want);
        }
      free(x0);
    }
    printf("  mapping [%s]: %d params (%d biases), X = K a + a0 to %.1e\n", cs->name, np,
           s.nbc, worst);
    tplvm_gplvm_destroy(m);
    assert_int_equal(al.live, 0);
    free(p); free(p2); free(x); free(xr); free(sc); free(xu);
  }
}

/* ---- 2. objective and gradient equal the unconstrained model's at the implied X ---------- */

static const bc_case EQ_CASES[] = {
  {"cylinder", 3, {K_COS, K_SIN, K_FREE}, 0, 0, 0, 0, 0.0, 0},
  {"rbf(Y) both dims", 2, {K_Y, K_Y2, K_FREE}, 0, 0, 0, 0, 0.0, 0},
  {"transition + rbf(Y)", 3, {K_TR_Y, K_FREE, K_FREE}, 0, 0, 0, 0, 0.0, 0},
  {"product", 3, {K_PROD, K_SIN, K_FREE}, 0, 0, 0, 0, 0.0, 0},
  {"cylinder, gated transition + rbf(Y), GPDM", 3, {K_COS, K_SIN, K_GATE}, 1, 0, 0, 0, 0.0, 1},
  {"cylinder, x prior", 3, {K_COS, K_SIN, K_FREE}, 0, 0, 0, 0, 0.7, 1},
  {"cylinder, LL prior on dim 2", 3, {K_COS, K_SIN, K_FREE}, 0, 1, 0, 0, 0.0, 0},
  {"cylinder, GPDM", 3, {K_COS, K_SIN, K_FREE}, 1, 0, 0, 0, 0.0, 1},
  {"cylinder, linear pose kernel", 3, {K_COS, K_SIN, K_FREE}, 0, 0, 1, 0, 0.0, 1},
  {"everything", 3, {K_PROD, K_TR_Y, K_FREE}, 1, 1, 1, 1, 0.4, 1},
};
#define N_EQ_CASES ((int)(sizeof EQ_CASES / sizeof EQ_CASES[0]))

static void test_objective_equivalence(void **state) {
  int ci, bi, i, c, j;
  double wf = 0.0, wg = 0.0;
  (void)state;
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (ci = 0; ci < N_EQ_CASES; ++ci) {
      const bc_case *cs = &EQ_CASES[ci];
      bc_setup s, su;
      test_alloc al;
      tplvm_context ctx = test_context(&al, BACKENDS[bi]);
      tplvm_gplvm *m, *mu;
      int q = cs->q, nq = BN * q, np, npu;
      double *p, *g, *pu, *gu, *x, fb, fu, gmax, e;
      bc_setup_init(&s, cs);
      m = bc_make(&ctx, &s);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np); g = dalloc((size_t)np);
      x = dalloc((size_t)nq);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      perturb(&s, p, np, 0x51ull + (uint64_t)ci);
      assert_int_equal(tplvm_gplvm_objective(m, p, &fb, g), TPLVM_OK);
      implied_x(&s, p, np, x, NULL);
      su = s;
      su.desc.bc_k = NULL;
      su.desc.x_init = x;
      su.desc.kernel = cs->linear ? &su.kern : NULL;
      su.desc.ll_nbr = s.desc.ll_nbr ? su.lln : NULL;
      su.desc.ll_w = s.desc.ll_w ? su.llw : NULL;
      mu = bc_make(&ctx, &su);
      npu = tplvm_gplvm_num_params(mu);
      assert_int_equal(npu, np - s.nbc);
      pu = dalloc((size_t)npu); gu = dalloc((size_t)npu);
      memcpy(pu, x, (size_t)nq * sizeof(double));
      memcpy(pu + nq, p + nq, (size_t)(npu - nq) * sizeof(double));
      assert_int_equal(tplvm_gplvm_objective(mu, pu, &fu, gu), TPLVM_OK);
      e = fabs(fb - fu) / fabs(fu);
      if (e > wf) wf = e;
      if (!(e <= 1e-10))
        fail_msg("[%s, %s] objective %.17g vs unconstrained %.17g", cs->name,
                 BACKEND_NAMES[BACKENDS[bi]], fb, fu);
      /* chain rule here: dL/da_c = K_c^T dL/dx_c, dL/da_c0 = sum_i dL/dx_ic */
      gmax = absmax(gu, npu);
      for (c = 0; c < q; ++c) {
        const double *kc = s.bck[c];
        for (j = 0; j < BN; ++j) {
          double want = 0.0, mag = 0.0;
          if (!kc) {
            want = gu[j * q + c];
            mag = fabs(want);
          } else
            for (i = 0; i < BN; ++i) {
              want += kc[i * BN + j] * gu[i * q + c];
              mag += fabs(kc[i * BN + j] * gu[i * q + c]);
            }
          e = fabs(g[j * q + c] - want) / (mag + 1e-3 * gmax);
          if (e > wg) wg = e;
          if (!(e <= 1e-9))
            fail_msg("[%s, %s] dL/da[%d][%d] = %.17g, want %.17g", cs->name,
                     BACKEND_NAMES[BACKENDS[bi]], j, c, g[j * q + c], want);
        }
        if (kc) {
          double want = 0.0, mag = 0.0, gb = g[np - s.nbc + s.slot[c]];
          for (i = 0; i < BN; ++i) {
            want += gu[i * q + c];
            mag += fabs(gu[i * q + c]);
          }
          e = fabs(gb - want) / (mag + 1e-3 * gmax);
          if (e > wg) wg = e;
          if (!(e <= 1e-9))
            fail_msg("[%s, %s] dL/da0 (dim %d) = %.17g, want %.17g", cs->name,
                     BACKEND_NAMES[BACKENDS[bi]], c, gb, want);
        }
      }
      for (i = nq; i < npu; ++i) {
        e = fabs(g[i] - gu[i]) / (fabs(gu[i]) + 1e-3 * gmax);
        if (e > wg) wg = e;
        if (!(e <= 1e-9))
          fail_msg("[%s, %s] hyperparameter gradient %d: %.17g vs %.17g", cs->name,
                   BACKEND_NAMES[BACKENDS[bi]], i - nq, g[i], gu[i]);
      }
      tplvm_gplvm_destroy(mu);
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
      free(p); free(g); free(pu); free(gu); free(x);
    }
  printf("  objective at (a, a0) vs unconstrained at K a + a0: %d cases x %d backends, largest"
         " relative difference %.1e (objective), %.1e (chain-rule gradient)\n", N_EQ_CASES,
         NBACKENDS, wf, wg);
}

/* The gate of tplvm_transition_gate against its definition; K_Y o G + K_trans positive
   semi-definite; two transition frames of one set get equal rows, so a back-constrained
   dimension puts them at one latent position whatever its coefficients; errors. */
static void test_transition_gate(void **state) {
  enum { TN = 9, TS = 3, LD = TN + 2 };
  static const double t[TN] = {0.0, 0.7, 1.5, 2.0, 3.1, 4.4, 5.0, 6.2, 8.0};
  static const double s[TS] = {0.0, 3.1, 8.0}; /* frames 0, 4 and 8 */
  static const int set[TS] = {0, 0, 1};
  const double gamma = 4.0; /* set 1 is e^-48 away from set 0: rows 0 and 4 agree */
  double g[TN * LD], kt[TN * TN], ky[TN * TN], ch[TN * TN], keep[TN * LD], tn[TN], sn[TS];
  double worst = 0.0, md = 0.0, a[TN], x[TN];
  int i, j, m;
  (void)state;
  for (i = 0; i < TN * LD; ++i) g[i] = -99.0;
  assert_int_equal(tplvm_transition_gate(TN, t, TS, s, gamma, g, LD), TPLVM_OK);
  for (i = 0; i < TN; ++i)
    for (j = 0; j < TN; ++j) {
      double wi = 0.0, wj = 0.0, e;
      for (m = 0; m < TS; ++m) {
        wi = fmax(wi, exp(-0.5 * gamma * (t[i] - s[m]) * (t[i] - s[m])));
        wj = fmax(wj, exp(-0.5 * gamma * (t[j] - s[m]) * (t[j] - s[m])));
      }
      e = fabs(g[i * LD + j] - (1.0 - wi) * (1.0 - wj));
      if (e > worst) worst = e;
    }
  CHECK_LE(worst, 1e-15, "gate vs (1 - w_i)(1 - w_j)");
  for (i = 0; i < TN; ++i) {
    for (j = TN; j < LD; ++j) assert_true(g[i * LD + j] == -99.0); /* padding untouched */
    assert_true(g[0 * LD + i] == 0.0 && g[i * LD + 4] == 0.0); /* transition rows vanish */
  }
  rbf_matrix(TN, 1, t, 0.3, ky);
  assert_int_equal(tplvm_transition_similarity(TN, t, TS, s, set, gamma, kt, TN), TPLVM_OK);
  for (i = 0; i < TN; ++i)
    for (j = 0; j < TN; ++j) ky[i * TN + j] = ky[i * TN + j] * g[i * LD + j] + kt[i * TN + j];
  for (i = 0; i < TN; ++i) md += ky[i * TN + i] / TN;
  for (i = 0; i < TN * TN; ++i) ch[i] = ky[i] + (i % (TN + 1) == 0 ? 1e-10 * md : 0.0);
  assert_int_equal(ref_chol(TN, ch), 0);
  /* frames 0 and 4 (set 0) map to one point for any a; others generally not */
  for (i = 0; i < TN; ++i) a[i] = sin(1.7 * i + 0.3);
  for (i = 0; i < TN; ++i) {
    x[i] = 0.0;
    for (j = 0; j < TN; ++j) x[i] += ky[i * TN + j] * a[j];
  }
  printf("  transition gate: definition to %.1e; gated + Eq. 9 PSD; set members at %.2e apart,"
         " other frames %.2e\n", worst, fabs(x[0] - x[4]), fabs(x[0] - x[5]));
  CHECK_LE(fabs(x[0] - x[4]), 1e-12 * (fabs(x[0]) + 1.0), "one set, one position");
  CHECK_LE(1e-3, fabs(x[0] - x[5]), "a frame outside the set is elsewhere");
  for (i = 0; i < TN * LD; ++i) keep[i] = g[i] = -7.0;
  memcpy(tn, t, sizeof tn);
  memcpy(sn, s, sizeof sn);
#define EXPECT_TG(call, want) do { \
    assert_int_equal((call), (want)); \
    assert_memory_equal(g, keep, sizeof g); } while (0)
  EXPECT_TG(tplvm_transition_gate(TN, NULL, TS, s, gamma, g, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, NULL, gamma, g, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, s, gamma, NULL, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TG(tplvm_transition_gate(0, t, TS, s, gamma, g, LD), TPLVM_ERR_INVALID_SIZE);
  EXPECT_TG(tplvm_transition_gate(TN, t, 0, s, gamma, g, LD), TPLVM_ERR_INVALID_SIZE);
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, s, 0.0, g, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, s, NAN, g, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, s, INFINITY, g, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, s, gamma, g, TN - 1), TPLVM_ERR_INVALID_STRIDE);
  tn[3] = NAN;
  EXPECT_TG(tplvm_transition_gate(TN, tn, TS, s, gamma, g, LD), TPLVM_ERR_NOT_FINITE);
  sn[1] = -INFINITY;
  EXPECT_TG(tplvm_transition_gate(TN, t, TS, sn, gamma, g, LD), TPLVM_ERR_NOT_FINITE);
#undef EXPECT_TG
}

/* ---- 3. finite-difference gradients ------------------------------------------------------ */

/* Fourth-order central difference along entry i with step 1e-2 max(1, |p_i|): a bias moves
   all n points of a column, and the objective's rounding noise (~1e-12 |f| with the GPDM
   terms) would dominate a 1e-4 step; the truncation error at 1e-2 is far below 1e-6. */
static double fd4(tplvm_gplvm *m, double *p, int i) {
  double h = 1e-2 * (fabs(p[i]) > 1.0 ? fabs(p[i]) : 1.0), x0 = p[i], f[4];
  static const double off[4] = {-2.0, -1.0, 1.0, 2.0};
  int t;
  for (t = 0; t < 4; ++t) {
    p[i] = x0 + off[t] * h;
    assert_int_equal(tplvm_gplvm_objective(m, p, &f[t], NULL), TPLVM_OK);
  }
  p[i] = x0;
  return (f[0] - 8.0 * f[1] + 8.0 * f[2] - f[3]) / (12.0 * h);
}

static void test_gradient_fd(void **state) {
  int ci, bi, i, bad = 0;
  double worst_norm = 0.0, worst_comp = 0.0, worst_bias = 0.0, worst_zero = 0.0;
  (void)state;
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (ci = 0; ci < N_EQ_CASES; ++ci) {
      const bc_case *cs = &EQ_CASES[ci];
      bc_setup s;
      test_alloc al;
      tplvm_context ctx = test_context(&al, BACKENDS[bi]);
      tplvm_gplvm *m;
      tplvm_gradient_info chk;
      int np;
      double *p, *g, f, gmax;
      bc_setup_init(&s, cs);
      m = bc_make(&ctx, &s);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np); g = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      perturb(&s, p, np, 0xfd0ull + (uint64_t)ci);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
      gmax = absmax(g, np);
      /* The criterion is normwise over every entry: max_i |g_i - fd_i| / |g|_inf <= 1e-6
         (tplvm_check_gradient's max_error, step 1e-4). The componentwise ratio (floor
         1e-3 |g|_inf) is only reported: with the GPDM terms the objective's rounding noise
         (~1e-12 |f|) over a 1e-4 step reaches 1e-5 of the smaller entries. */
      assert_int_equal(tplvm_check_gradient(NULL, model_eval, m, np, p, 0.0, 1e-3 * gmax, &chk),
                       TPLVM_OK);
      if (!(chk.max_error <= 1e-6)) {
        print_error("gradient [%s, %s]: max_error %.3g, max_rel_error %.3g (floor %.2g), worst"
                    " index %d of %d\n", cs->name, BACKEND_NAMES[BACKENDS[bi]], chk.max_error,
                    chk.max_rel_error, 1e-3 * gmax, chk.worst_index, np);
        bad++;
      }
      if (chk.max_error > worst_norm) worst_norm = chk.max_error;
      if (chk.max_rel_error > worst_comp) worst_comp = chk.max_rel_error;
      /* the biases on their own: zero by translation invariance, else against our own FD */
      for (i = np - s.nbc; i < np; ++i) {
        if (!cs->bias_matters) {
          double z = fabs(g[i]) / gmax;
          if (z > worst_zero) worst_zero = z;
          if (!(z <= 1e-9)) {
            print_error("[%s, %s] translation invariant, but dL/da0 = %.3g (|g| %.3g)\n",
                        cs->name, BACKEND_NAMES[BACKENDS[bi]], g[i], gmax);
            bad++;
          }
        } else {
          double fd = fd4(m, p, i), e = fabs(g[i] - fd) / fabs(fd);
          if (!(fabs(g[i]) > 1e-4 * gmax)) {
            print_error("[%s] the bias was meant to matter: dL/da0 = %.3g\n", cs->name, g[i]);
            bad++;
          }
          if (e > worst_bias) worst_bias = e;
          if (!(e <= 1e-6)) {
            print_error("[%s, %s] dL/da0 = %.12g, FD %.12g\n", cs->name,
                        BACKEND_NAMES[BACKENDS[bi]], g[i], fd);
            bad++;
          }
        }
      }
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
      free(p); free(g);
    }
  printf("  gradient checks: %d cases x %d backends, %d failing; largest normwise %.1e (<= 1e-6),"
         " componentwise (floor 1e-3 |g|inf, reported only) %.1e, bias vs own FD %.1e, |dL/da0|/|g|inf where"
         " invariant %.1e\n", N_EQ_CASES, NBACKENDS, bad, worst_norm, worst_comp, worst_bias,
         worst_zero);
  assert_int_equal(bad, 0);
}

/* ---- 4. transition similarity (Eq. 9) ---------------------------------------------------- */

static double ref_trans(double ti, double tj, int ns, const double *s, const int *set,
                        double gamma) {
  double acc = 0.0;
  int a, b;
  for (a = 0; a < ns; ++a)
    for (b = 0; b < ns; ++b)
      if (set[a] == set[b])
        acc += exp(-0.5 * gamma * (ti - s[a]) * (ti - s[a])) *
               exp(-0.5 * gamma * (tj - s[b]) * (tj - s[b]));
  return acc;
}

static void test_transition_similarity(void **state) {
  enum { TN = 9, TS = 6, LD = TN + 3 };
  static const double t[TN] = {0.0, 0.7, 1.5, 2.0, 3.1, 4.4, 5.0, 6.2, 8.0};
  static const double s[TS] = {0.5, 2.2, 3.0, 4.9, 6.0, 7.5};
  static const int set[TS] = {0, 2, 0, 1, 2, 0};
  const double gamma = 1.3;
  double k[TN * LD], ref[TN * TN], ch[TN * TN], md = 0.0, worst = 0.0, keep[TN * LD];
  double tn[TN], sn[TS];
  int setb[TS], i, j;
  (void)state;
  for (i = 0; i < TN * LD; ++i) k[i] = -99.0;
  assert_int_equal(tplvm_transition_similarity(TN, t, TS, s, set, gamma, k, LD), TPLVM_OK);
  for (i = 0; i < TN; ++i)
    for (j = 0; j < TN; ++j) {
      double e;
      ref[i * TN + j] = ref_trans(t[i], t[j], TS, s, set, gamma);
      e = fabs(k[i * LD + j] - ref[i * TN + j]);
      if (e > worst) worst = e;
      assert_true(k[i * LD + j] == k[j * LD + i]); /* exactly symmetric */
    }
  for (i = 0; i < TN; ++i)
    for (j = TN; j < LD; ++j) assert_true(k[i * LD + j] == -99.0); /* padding untouched */
  CHECK_LE(worst, 1e-12, "Eq. 9 vs the double sum");
  /* positive semi-definite: Cholesky with jitter 1e-10 mean diag */
  for (i = 0; i < TN; ++i) md += ref[i * TN + i] / TN;
  for (i = 0; i < TN; ++i)
    for (j = 0; j < TN; ++j) ch[i * TN + j] = k[i * LD + j] + (i == j ? 1e-10 * md : 0.0);
  assert_int_equal(ref_chol(TN, ch), 0);
  /* one set, one transition: the rank-one k(t_i, s) k(t_j, s) */
  assert_int_equal(tplvm_transition_similarity(TN, t, 1, s + 1, set, gamma, k, TN), TPLVM_OK);
  for (i = 0; i < TN; ++i)
    for (j = 0; j < TN; ++j) {
      double want = exp(-0.5 * gamma * ((t[i] - s[1]) * (t[i] - s[1]) + (t[j] - s[1]) * (t[j] - s[1])));
      assert_true(fabs(k[i * TN + j] - want) <= 1e-15);
    }
  printf("  transition similarity: Eq. 9 to %.1e, symmetric, PSD (Cholesky with 1e-10 jitter)\n",
         worst);
  /* errors: result code, output untouched */
  for (i = 0; i < TN * LD; ++i) keep[i] = k[i] = -7.0;
  memcpy(tn, t, sizeof tn);
  memcpy(sn, s, sizeof sn);
  memcpy(setb, set, sizeof setb);
#define EXPECT_TS(call, want) do { \
    assert_int_equal((call), (want)); \
    assert_memory_equal(k, keep, sizeof k); } while (0)
  EXPECT_TS(tplvm_transition_similarity(TN, NULL, TS, s, set, gamma, k, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, NULL, set, gamma, k, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, NULL, gamma, k, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, set, gamma, NULL, LD), TPLVM_ERR_NULL_ARGUMENT);
  EXPECT_TS(tplvm_transition_similarity(0, t, TS, s, set, gamma, k, LD), TPLVM_ERR_INVALID_SIZE);
  EXPECT_TS(tplvm_transition_similarity(-3, t, TS, s, set, gamma, k, LD), TPLVM_ERR_INVALID_SIZE);
  EXPECT_TS(tplvm_transition_similarity(TN, t, 0, s, set, gamma, k, LD), TPLVM_ERR_INVALID_SIZE);
  EXPECT_TS(tplvm_transition_similarity(TN, t, -1, s, set, gamma, k, LD), TPLVM_ERR_INVALID_SIZE);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, set, 0.0, k, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, set, -1.0, k, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, set, NAN, k, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, set, INFINITY, k, LD), TPLVM_ERR_INVALID_HYPERPARAMETER);
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, set, gamma, k, TN - 1), TPLVM_ERR_INVALID_STRIDE);
  setb[3] = -1;
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, s, setb, gamma, k, LD), TPLVM_ERR_INVALID_TRANSITION_SET);
  setb[3] = 1;
  tn[4] = NAN;
  EXPECT_TS(tplvm_transition_similarity(TN, tn, TS, s, set, gamma, k, LD), TPLVM_ERR_NOT_FINITE);
  tn[4] = t[4];
  sn[5] = INFINITY;
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, sn, set, gamma, k, LD), TPLVM_ERR_NOT_FINITE);
  sn[5] = NAN;
  EXPECT_TS(tplvm_transition_similarity(TN, t, TS, sn, set, gamma, k, LD), TPLVM_ERR_NOT_FINITE);
#undef EXPECT_TS
  assert_int_equal(tplvm_transition_similarity(TN, tn, TS, s, setb, gamma, k, LD), TPLVM_OK);
}

/* ---- 5. topology: a cylinder constraint keeps the loop a loop ---------------------------- */

/* |mean exp(i(angle - phase))| of the points' angle around their centroid in dimensions
   (0, 1), the larger over both orientations (a mirrored latent plane is the same topology) */
static double circ_corr(int n, int q, const double *x, const double *phase) {
  double c0 = 0.0, c1 = 0.0, re[2] = {0.0, 0.0}, im[2] = {0.0, 0.0}, r0, r1;
  int i;
  for (i = 0; i < n; ++i) {
    c0 += x[i * q] / n;
    c1 += x[i * q + 1] / n;
  }
  for (i = 0; i < n; ++i) {
    double a = atan2(x[i * q + 1] - c1, x[i * q] - c0);
    re[0] += cos(a - phase[i]) / n; im[0] += sin(a - phase[i]) / n;
    re[1] += cos(a + phase[i]) / n; im[1] += sin(a + phase[i]) / n;
  }
  r0 = sqrt(re[0] * re[0] + im[0] * im[0]);
  r1 = sqrt(re[1] * re[1] + im[1] * im[1]);
  return r0 > r1 ? r0 : r1;
}

static void test_topology(void **state) {
  enum { TD = 8, TQ = 3 };
  int len[2], n, i, iters = test_quick() ? 60 : 200;
  double per[2], ph0[2] = {0.4, 2.0};
  double *y, *ph, *cp, *sp, *kc, *ks, *x;
  const double *bck[TQ];
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  double rb, ru, r0;
  (void)state;
  /* slow: 2 cycles of 24 frames; fast: 2 cycles of 12 frames; the fast one sits elsewhere */
  per[0] = 24.0; per[1] = 12.0;
  len[0] = 48; len[1] = 24;
  n = len[0] + len[1];
  y = dalloc((size_t)n * TD); ph = dalloc((size_t)n); cp = dalloc((size_t)n);
  sp = dalloc((size_t)n); kc = dalloc((size_t)n * n); ks = dalloc((size_t)n * n);
  x = dalloc((size_t)n * TQ);
  make_loop(TD, len, per, ph0, 0.8, 2.5, 0.05, 0x7070ull, y, ph, NULL);
  for (i = 0; i < n; ++i) {
    cp[i] = cos(ph[i]);
    sp[i] = sin(ph[i]);
  }
  rbf_matrix(n, 1, cp, 4.0, kc);
  rbf_matrix(n, 1, sp, 4.0, ks);
  bck[0] = kc; bck[1] = ks; bck[2] = NULL;
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = TD; desc.q = TQ; desc.y = y; desc.ldy = TD;
  /* unconstrained */
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_latent(m, x, TQ), TPLVM_OK);
  r0 = circ_corr(n, TQ, x, ph);
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, &rep) > 0);
  assert_int_equal(tplvm_gplvm_latent(m, x, TQ), TPLVM_OK);
  ru = circ_corr(n, TQ, x, ph);
  tplvm_gplvm_destroy(m);
  /* back-constrained: dims 0, 1 by RBFs on cos and sin of the phase, dim 2 free */
  desc.bc_k = bck;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, &rep) > 0);
  assert_int_equal(tplvm_gplvm_latent(m, x, TQ), TPLVM_OK);
  rb = circ_corr(n, TQ, x, ph);
  tplvm_gplvm_destroy(m);
  printf("  topology (N %d, D %d, %d iterations, %d done): circular correlation of the angle in"
         " dims (0,1) with the phase: back-constrained %.3f, unconstrained %.3f (PCA start %.3f)\n",
         n, TD, iters, rep.iterations, rb, ru, r0);
  CHECK_LE(0.95, rb, "back-constrained circular correlation >= 0.95");
  free(y); free(ph); free(cp); free(sp); free(kc); free(ks); free(x);
}

/* ---- 6. errors and allocation failures --------------------------------------------------- */

static void expect_create(const tplvm_gplvm_desc *desc, tplvm_result want, int line) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_result r = tplvm_gplvm_create(&ctx, desc, &m);
  if (r != want || m != SENTINEL_MODEL || al.live != 0) {
    print_error("create (line %d): got %d (%s), want %d; out %s; %ld live allocations\n", line,
                (int)r, tplvm_result_string(r), (int)want,
                m == SENTINEL_MODEL ? "untouched" : "CHANGED", al.live);
    _fail(__FILE__, line);
  }
}
#define EXPECT_CREATE(desc, want) expect_create((desc), (want), __LINE__)

static void test_errors(void **state) {
  bc_setup s;
  static const bc_case cyl = {"cylinder", 3, {K_COS, K_SIN, K_FREE}, 0, 0, 0, 0, 0.0, 0};
  const double *none[3] = {NULL, NULL, NULL}, *bad[3];
  double *kb = dalloc(BN * BN), *p, *p0, *x0, *x1, f = -5.0, *g;
  tplvm_gplvm *m;
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_BUILTIN);
  int np, i;
  (void)state;
  bc_setup_init(&s, &cyl);
  memcpy(kb, F.k[K_SIN], BN * BN * sizeof(double));
  bad[0] = F.k[K_COS]; bad[1] = kb; bad[2] = NULL;
  s.desc.bc_k = bad;
  kb[7 * BN + 3] = NAN;
  EXPECT_CREATE(&s.desc, TPLVM_ERR_NOT_FINITE);
  kb[7 * BN + 3] = F.k[K_SIN][7 * BN + 3];
  kb[BN * BN - 1] = -INFINITY; /* the very last entry is read too */
  EXPECT_CREATE(&s.desc, TPLVM_ERR_NOT_FINITE);
  kb[BN * BN - 1] = F.k[K_SIN][BN * BN - 1];
  s.desc.bc_k = none;
  EXPECT_CREATE(&s.desc, TPLVM_ERR_NO_DIMENSION);
  s.desc.bc_k = s.bck;
  { /* q = 64 works with back-constraints, q = 65 does not */
    enum { WN = 4, WD = 65 };
    double yw[WN * WD], kw[WN * WN];
    const double *bw[WD];
    tplvm_gplvm_desc dw;
    test_rng r = {0x64ull};
    for (i = 0; i < WN * WD; ++i) yw[i] = test_normal(&r);
    rbf_matrix(WN, WD, yw, 0.01, kw);
    for (i = 0; i < WD; ++i) bw[i] = NULL;
    bw[63] = kw;
    memset(&dw, 0, sizeof dw);
    dw.n = WN; dw.d = WD; dw.q = 64; dw.y = yw; dw.ldy = WD; dw.bc_k = bw;
    assert_int_equal(tplvm_gplvm_create(&ctx, &dw, &m), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_num_params(m), WN * 64 + 3 + 1);
    tplvm_gplvm_destroy(m);
    assert_int_equal(al.live, 0);
    dw.q = 65;
    bw[63] = NULL;
    bw[64] = kw;
    EXPECT_CREATE(&dw, TPLVM_ERR_INVALID_LATENT_DIM);
    bw[64] = NULL;
    bw[0] = kw;
    EXPECT_CREATE(&dw, TPLVM_ERR_INVALID_LATENT_DIM);
  }
  /* NaN bias: objective and set_params fail, model and outputs unchanged */
  m = bc_make(&ctx, &s);
  np = tplvm_gplvm_num_params(m);
  p = dalloc((size_t)np); p0 = dalloc((size_t)np); g = dalloc((size_t)np);
  x0 = dalloc(BN * 3); x1 = dalloc(BN * 3);
  assert_int_equal(tplvm_gplvm_get_params(m, p0), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_latent(m, x0, 3), TPLVM_OK);
  memcpy(p, p0, (size_t)np * sizeof(double));
  p[np - 1] = NAN;
  for (i = 0; i < np; ++i) g[i] = -5.0;
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_ERR_NOT_FINITE);
  assert_true(f == -5.0);
  for (i = 0; i < np; ++i) assert_true(g[i] == -5.0);
  assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_ERR_NOT_FINITE);
  p[np - 1] = p0[np - 1];
  p[5 * 3 + 1] = INFINITY; /* an a entry */
  assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_memory_equal(p, p0, (size_t)np * sizeof(double));
  assert_int_equal(tplvm_gplvm_latent(m, x1, 3), TPLVM_OK);
  assert_memory_equal(x0, x1, BN * 3 * sizeof(double));
  tplvm_gplvm_destroy(m);
  assert_int_equal(al.live, 0);
  free(kb); free(p); free(p0); free(g); free(x0); free(x1);
}

/* Every allocation of create, a 3-iteration fit and predict fails in turn: OUT_OF_MEMORY,
   *out / parameters / outputs untouched, no leak; the objective allocates nothing. */
static void test_alloc_sweep(void **state) {
  static const bc_case CASES[] = {
    {"cylinder, PCA", 3, {K_COS, K_SIN, K_FREE}, 0, 0, 0, 0, 0.0, 0},
    {"GPDM, LL prior, x_init", 3, {K_PROD, K_TR_Y, K_FREE}, 1, 1, 0, 1, 0.3, 1},
  };
  double xs[4 * 3], mean[4 * BD], var[4];
  tplvm_lbfgs_param prm;
  int ci, bi, i;
  (void)state;
  for (i = 0; i < 4 * 3; ++i) xs[i] = 0.25 * i - 1.0;
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 3;
  for (ci = 0; ci < 2; ++ci)
    for (bi = 0; bi < NBACKENDS; ++bi) {
      bc_setup s;
      long k;
      int done = 0, failures = 0;
      bc_setup_init(&s, &CASES[ci]);
      for (k = 1; k <= MAX_SWEEP && !done; ++k) {
        test_alloc al;
        tplvm_context ctx = test_context(&al, BACKENDS[bi]);
        tplvm_gplvm *m = SENTINEL_MODEL;
        tplvm_result r;
        double f, *p0, *p1;
        long calls;
        int np, stage = 0;
        al.fail_at = k;
        r = tplvm_gplvm_create(&ctx, &s.desc, &m);
        if (r < 0) {
          assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
          assert_true(m == SENTINEL_MODEL);
          assert_int_equal(al.live, 0);
          failures++;
          continue;
        }
        np = tplvm_gplvm_num_params(m);
        p0 = dalloc((size_t)np);
        p1 = dalloc((size_t)np);
        assert_int_equal(tplvm_gplvm_get_params(m, p0), TPLVM_OK);
        calls = al.calls;
        assert_int_equal(tplvm_gplvm_objective(m, p0, &f, NULL), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(m, p0, &f, p1), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_set_params(m, p0), TPLVM_OK);
        assert_int_equal(al.calls, calls); /* no allocation, not even a failed one */
        r = tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL);
        if (r < 0) {
          assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
          assert_int_equal(tplvm_gplvm_get_params(m, p1), TPLVM_OK);
          assert_memory_equal(p0, p1, (size_t)np * sizeof(double));
          stage = 1;
        } else {
          assert_true(r > 0);
        }
        if (!stage) {
          for (i = 0; i < 4 * BD; ++i) mean[i] = -5.0;
          for (i = 0; i < 4; ++i) var[i] = -5.0;
          r = tplvm_gplvm_predict(m, 4, xs, 3, mean, BD, var, 1);
          if (r < 0) {
            assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
            for (i = 0; i < 4 * BD; ++i) assert_true(mean[i] == -5.0);
            for (i = 0; i < 4; ++i) assert_true(var[i] == -5.0);
            stage = 2;
          } else {
            assert_int_equal(r, TPLVM_OK);
            for (i = 0; i < 4; ++i) assert_true(var[i] > 0.0);
            done = 1;
          }
        }
        if (stage) failures++;
        tplvm_gplvm_destroy(m);
        assert_int_equal(al.live, 0);
        free(p0);
        free(p1);
      }
      assert_true(done);
      assert_true(failures >= 4); /* model, workspace (+ tables, PCA scratch), fit, predict */
      printf("  create+fit+predict with back-constraints (%s, %s): %d allocation failures"
             " handled\n", CASES[ci].name, BACKEND_NAMES[BACKENDS[bi]], failures);
    }
}

/* Back-constraints by rectangular n x s matrices (bc_cols): the kernel against s chosen frames,
   for large N. Checked: finite differences (exact and sparse models), bc_cols = n equal to the
   square form bit for bit, x = K a + a0 from the packed parameters, a save and load, the
   errors, and that a sparse model with them forms no N x N block. */
static void test_rect_columns(void **state) {
  enum { N = 40, D = 5, S = 9 };
  double y[N * D], kr[N * S], ksq[N * N], lat[N * 2];
  const double *bck[2];
  test_rng r = {0xbc5ull};
  int i, j, c, t, np;
  (void)state;
  for (i = 0; i < N; ++i)
    for (j = 0; j < D; ++j) y[i * D + j] = sin(0.2 * i * (j + 1)) + 0.1 * test_normal(&r);
  for (i = 0; i < N; ++i)
    for (j = 0; j < N; ++j) {
      double r2 = 0.0;
      for (c = 0; c < D; ++c) r2 += (y[i * D + c] - y[j * D + c]) * (y[i * D + c] - y[j * D + c]);
      ksq[i * N + j] = exp(-0.5 * r2);
    }
  for (i = 0; i < N; ++i) /* the columns of frames 0, 4, 8, ... */
    for (j = 0; j < S; ++j) kr[i * S + j] = ksq[i * N + j * 4];
  bck[0] = kr;
  bck[1] = NULL;
  for (t = 0; t <= 3; ++t) {
    tplvm_gplvm_desc de;
    tplvm_gplvm *m = NULL, *m2 = NULL;
    tplvm_gradient_info gi;
    double *p, *g, *g2, f, f2, worst = 0.0;
    unsigned char *buf;
    size_t sz;
    memset(&de, 0, sizeof de);
    de.n = N; de.d = D; de.q = 2; de.y = y; de.bc_k = bck; de.bc_cols = S;
    if (t) {
      de.sparse.type = (tplvm_sparse_type)t;
      de.sparse.m = 8;
    }
    assert_int_equal(tplvm_gplvm_create(NULL, &de, &m), TPLVM_OK);
    np = tplvm_gplvm_num_params(m);
    assert_int_equal(np, N * 2 + 3 + 1 + (t ? 8 * 2 : 0));
    p = dalloc((size_t)np); g = dalloc((size_t)np); g2 = dalloc((size_t)np);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    for (i = S * 2; i < N * 2; i += 2) assert_true(p[i] == 0.0); /* unused rows start at 0 */
    for (i = 0; i < np; ++i) p[i] += 0.03 * test_normal(&r);
    assert_int_equal(tplvm_check_gradient(NULL, model_eval, m, np, p, 1e-5, 1e-6, &gi), TPLVM_OK);
    assert_true(gi.max_error < 1e-6);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
    for (i = S * 2; i < N * 2; i += 2) assert_true(g[i] == 0.0); /* and carry no gradient */
    assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_latent(m, lat, 2), TPLVM_OK);
    for (i = 0; i < N; ++i) { /* x_i0 = sum_m<S K[i][m] a_m + a_0 */
      double x = p[np - 1];
      for (j = 0; j < S; ++j) x += kr[i * S + j] * p[j * 2];
      worst = fabs(x - lat[i * 2]) > worst ? fabs(x - lat[i * 2]) : worst;
      assert_true(lat[i * 2 + 1] == p[i * 2 + 1]);
    }
    assert_true(worst < 1e-12);
    buf = test_model_saved(m, &sz);
    assert_int_equal(tplvm_gplvm_load(NULL, buf, sz, &m2), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_objective(m2, p, &f2, g2), TPLVM_OK);
    assert_true(f2 == f);
    assert_memory_equal(g, g2, (size_t)np * sizeof(double));
    printf("  bc_cols = %d of %d (%s): gradient max_error %.1e, x = K a + a0 to %.0e, saved "
           "(%zu bytes) and loaded bitwise\n", S, N,
           t == 0 ? "exact" : t == 1 ? "DTC" : t == 2 ? "FITC" : "VFE", gi.max_error, worst, sz);
    free(buf); free(p); free(g); free(g2);
    tplvm_gplvm_destroy(m2);
    tplvm_gplvm_destroy(m);
  }
  { /* bc_cols = n is the square form; the errors */
    tplvm_gplvm_desc de;
    tplvm_gplvm *ma = NULL, *mb = NULL;
    double fa, fb, *p;
    int ph[2] = {TPLVM_PHASE_COS, TPLVM_PHASE_NONE};
    double phase[N];
    const double *bsq[2];
    bsq[0] = ksq;
    bsq[1] = NULL;
    memset(&de, 0, sizeof de);
    de.n = N; de.d = D; de.q = 2; de.y = y; de.bc_k = bsq;
    assert_int_equal(tplvm_gplvm_create(NULL, &de, &ma), TPLVM_OK);
    de.bc_cols = N;
    assert_int_equal(tplvm_gplvm_create(NULL, &de, &mb), TPLVM_OK);
    np = tplvm_gplvm_num_params(ma);
    p = dalloc((size_t)np);
    tplvm_gplvm_get_params(ma, p);
    assert_int_equal(tplvm_gplvm_objective(ma, p, &fa, NULL), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_objective(mb, p, &fb, NULL), TPLVM_OK);
    assert_true(fa == fb);
    free(p);
    tplvm_gplvm_destroy(ma);
    tplvm_gplvm_destroy(mb);
    de.bc_k = bck;
    de.bc_cols = -1;
    EXPECT_CREATE(&de, TPLVM_ERR_INVALID_BC_COLS);
    de.bc_cols = N + 1;
    EXPECT_CREATE(&de, TPLVM_ERR_INVALID_BC_COLS);
    de.bc_cols = S;
    de.bc_k = NULL;
    EXPECT_CREATE(&de, TPLVM_ERR_INVALID_BC_COLS);
    for (i = 0; i < N; ++i) phase[i] = 0.3 * i;
    de.bc_k = NULL;
    de.bc_phase = ph;
    de.phase = phase;
    de.n_phase = N;
    de.phase_gamma = 1.0;
    EXPECT_CREATE(&de, TPLVM_ERR_INVALID_BC_COLS); /* no bc_k */
    bck[0] = NULL;
    bck[1] = kr;
    de.bc_k = bck;
    EXPECT_CREATE(&de, TPLVM_ERR_INVALID_BC_COLS); /* with a learnt phase */
    bck[0] = kr;
    bck[1] = NULL;
  }
  { /* a sparse model back-constrained on 64 of 3000 frames: no N x N block allocated */
    enum { BN = 3000, BS = 64 };
    double *yb = dalloc((size_t)BN * 4), *kb = dalloc((size_t)BN * BS);
    const double *kk[2];
    test_alloc al;
    tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
    tplvm_gplvm_desc de;
    tplvm_gplvm *m = NULL;
    double *p, f;
    for (i = 0; i < BN; ++i)
      for (j = 0; j < 4; ++j) yb[i * 4 + j] = sin(0.01 * i * (j + 1)) + 0.05 * test_normal(&r);
    for (i = 0; i < BN; ++i)
      for (j = 0; j < BS; ++j) {
        double r2 = 0.0;
        for (c = 0; c < 4; ++c) {
          double e = yb[i * 4 + c] - yb[(j * (BN / BS)) * 4 + c];
          r2 += e * e;
        }
        kb[i * BS + j] = exp(-0.5 * r2);
      }
    kk[0] = kb;
    kk[1] = NULL;
    memset(&de, 0, sizeof de);
    de.n = BN; de.d = 4; de.q = 2; de.y = yb; de.bc_k = kk; de.bc_cols = BS;
    de.sparse.type = TPLVM_SPARSE_FITC;
    de.sparse.m = 30;
    assert_int_equal(tplvm_gplvm_create(&ctx, &de, &m), TPLVM_OK);
    p = dalloc((size_t)tplvm_gplvm_num_params(m));
    tplvm_gplvm_get_params(m, p);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, p), TPLVM_OK);
    printf("  sparse FITC, N = %d back-constrained on %d columns: %.1f MB live (one N x N "
           "matrix: %.0f MB)\n", BN, BS, (double)al.bytes / 1e6, 8e-6 * BN * BN);
    assert_true((double)al.bytes < 0.25 * 8.0 * BN * BN);
    free(p); free(yb); free(kb);
    tplvm_gplvm_destroy(m);
  }
}

int tplvm_test_bc(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_mapping),
    cmocka_unit_test(test_objective_equivalence),
    cmocka_unit_test(test_gradient_fd),
    cmocka_unit_test(test_transition_similarity),
    cmocka_unit_test(test_transition_gate),
    cmocka_unit_test(test_topology),
    cmocka_unit_test(test_errors),
    cmocka_unit_test(test_rect_columns),
    cmocka_unit_test(test_alloc_sweep),
  };
  return cmocka_run_group_tests_name("bc", tests, NULL, NULL);
}
