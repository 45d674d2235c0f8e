/* Error paths: create's argument and data checks, objective failures, allocation-failure
   sweeps over every allocating entry point, allocation-free iterations, result strings. */
#include "common.h"

static const tplvm_backend BACKENDS[] = {
  TPLVM_BACKEND_BUILTIN,
#ifdef TPLVM_USE_OPENBLAS
  TPLVM_BACKEND_OPENBLAS,
#endif
};
#define NBACKENDS ((int)(sizeof BACKENDS / sizeof BACKENDS[0]))

static char sentinel_object;
#define SENTINEL_MODEL ((tplvm_gplvm *)(void *)&sentinel_object)
#define MAX_SWEEP 500

enum { N = 12, D = 4, Q = 2 };

static void make_data(double *y, double *x) {
  test_rng r = {0xe770ull};
  int i;
  for (i = 0; i < N * D; ++i) y[i] = test_normal(&r) + 0.5 * (i % D);
  for (i = 0; i < N * Q; ++i) x[i] = test_normal(&r);
}

static void base_desc(tplvm_gplvm_desc *desc, const double *y) {
  memset(desc, 0, sizeof *desc);
  desc->n = N; desc->d = D; desc->q = Q; desc->y = y; desc->ldy = D;
}

/* create must fail with want, leave *out alone and allocate nothing */
static void expect_create(const tplvm_gplvm_desc *desc, tplvm_result want, int line) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_result r = tplvm_gplvm_create(&ctx, desc, &m);
  if (r != want || m != SENTINEL_MODEL || al.calls != 0 || al.live != 0) {
    print_error("create (line %d): got %d (%s), want %d; out %s; %ld allocations\n", line,
                (int)r, tplvm_result_string(r), (int)want,
                m == SENTINEL_MODEL ? "untouched" : "CHANGED", al.calls);
    _fail(__FILE__, line);
  }
}
#define EXPECT_CREATE(desc, want) expect_create((desc), (want), __LINE__)

static void test_create_errors(void **state) {
  double y[N * D], x[N * Q], ypad[N * (D + 2)];
  tplvm_gplvm_desc desc, d2;
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_kernel k;
  tplvm_context badctx;
  int i, j;
  (void)state;
  make_data(y, x);
  base_desc(&desc, y);
  assert_int_equal(tplvm_gplvm_create(NULL, NULL, &m), TPLVM_ERR_NULL_ARGUMENT);
  assert_true(m == SENTINEL_MODEL);
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, NULL), TPLVM_ERR_NULL_ARGUMENT);
  d2 = desc; d2.y = NULL; EXPECT_CREATE(&d2, TPLVM_ERR_NULL_ARGUMENT);
  d2 = desc; d2.n = 1; EXPECT_CREATE(&d2, TPLVM_ERR_TOO_FEW_POINTS);
  d2 = desc; d2.n = 0; EXPECT_CREATE(&d2, TPLVM_ERR_TOO_FEW_POINTS);
  d2 = desc; d2.n = -4; EXPECT_CREATE(&d2, TPLVM_ERR_TOO_FEW_POINTS);
  d2 = desc; d2.q = 0; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_LATENT_DIM);
  d2 = desc; d2.q = -1; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_LATENT_DIM);
  d2 = desc; d2.q = D + 1; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_LATENT_DIM);
  d2 = desc; d2.d = 0; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_SIZE);
  d2 = desc; d2.ldy = D - 1; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_STRIDE);
  d2 = desc; d2.scale_data = 2; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_FLAG);
  d2 = desc; d2.scale_data = -1; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_FLAG);
  d2 = desc; d2.no_hyper_prior = 2; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_FLAG);
  d2 = desc; d2.include_constants = 7; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_FLAG);
  d2 = desc; d2.x_prior_precision = -1.0; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_VARIANCE);
  d2 = desc; d2.x_prior_precision = NAN; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_VARIANCE);
  d2 = desc; d2.x_prior_precision = INFINITY; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_VARIANCE);
  /* non-finite data, in the first, a middle and the last entry */
  for (i = 0; i < 3; ++i) {
    int at = i == 0 ? 0 : i == 1 ? (N * D) / 2 + 1 : N * D - 1;
    double keep = y[at];
    y[at] = NAN; EXPECT_CREATE(&desc, TPLVM_ERR_NOT_FINITE);
    y[at] = INFINITY; EXPECT_CREATE(&desc, TPLVM_ERR_NOT_FINITE);
    y[at] = -INFINITY; EXPECT_CREATE(&desc, TPLVM_ERR_NOT_FINITE);
    y[at] = keep;
    keep = x[at % (N * Q)];
    d2 = desc; d2.x_init = x;
    x[at % (N * Q)] = NAN; EXPECT_CREATE(&d2, TPLVM_ERR_NOT_FINITE);
    x[at % (N * Q)] = keep;
  }
  /* invalid kernels */
  tplvm_kernel_init(&k);
  d2 = desc; d2.kernel = &k; EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_init_rbf_white(&k, 1.0, 1.0, 10.0), TPLVM_OK);
  k.node[2].b = 5;
  EXPECT_CREATE(&d2, TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_init_rbf_white(&k, 1.0, 1.0, 10.0), TPLVM_OK);
  k.log_params[1] = NAN;
  EXPECT_CREATE(&d2, TPLVM_ERR_NOT_FINITE);
  /* a backend that is not compiled in */
  {
    test_alloc al;
    badctx = test_context(&al, TPLVM_BACKEND_COUNT);
    m = SENTINEL_MODEL;
    assert_int_equal(tplvm_gplvm_create(&badctx, &desc, &m), TPLVM_ERR_INVALID_BACKEND);
    assert_true(m == SENTINEL_MODEL);
    assert_int_equal(al.calls, 0);
#ifndef TPLVM_USE_OPENBLAS
    badctx = test_context(&al, TPLVM_BACKEND_OPENBLAS);
    assert_int_equal(tplvm_gplvm_create(&badctx, &desc, &m), TPLVM_ERR_INVALID_BACKEND);
    assert_true(m == SENTINEL_MODEL);
    assert_int_equal(al.calls, 0);
#endif
  }
  /* NaN in the padding of a strided Y is not data: accepted */
  for (i = 0; i < N; ++i)
    for (j = 0; j < D + 2; ++j) ypad[i * (D + 2) + j] = j < D ? y[i * D + j] : NAN;
  d2 = desc; d2.y = ypad; d2.ldy = D + 2;
  {
    test_alloc al;
    tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
    m = NULL;
    assert_int_equal(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_OK);
    assert_non_null(m);
    tplvm_gplvm_destroy(m);
    assert_int_equal(al.live, 0);
  }
  tplvm_gplvm_destroy(NULL); /* fine */
}

static void test_objective_errors(void **state) {
  double y[N * D], x[N * Q], *p, *g, f;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m;
  tplvm_kernel k;
  int np, i, bi;
  (void)state;
  make_data(y, x);
  base_desc(&desc, y);
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  np = tplvm_gplvm_num_params(m);
  p = dalloc((size_t)np);
  g = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  for (i = 0; i < 3; ++i) { /* NaN in X, NaN in the last latent entry, Inf in ln theta */
    int at = i == 0 ? 0 : i == 1 ? N * Q - 1 : np - 1, j;
    double keep = p[at];
    p[at] = i == 2 ? INFINITY : NAN;
    f = 42.0;
    fill(g, (size_t)np, 42.0);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_ERR_NOT_FINITE);
    assert_true(f == 42.0);
    for (j = 0; j < np; ++j) assert_true(g[j] == 42.0);
    assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_ERR_NOT_FINITE);
    p[at] = keep;
  }
  p[np - 1] = 800.0; /* exp overflows: refused */
  f = 42.0;
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_ERR_NOT_FINITE);
  assert_true(f == 42.0);
  assert_int_equal(tplvm_gplvm_objective(m, NULL, &f, g), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_objective(m, p, NULL, g), TPLVM_ERR_NULL_ARGUMENT);
  free(p); free(g);
  tplvm_gplvm_destroy(m);

  /* duplicate latent points and no white noise: K is singular, the objective says NOT_PD */
  for (bi = 0; bi < NBACKENDS; ++bi) {
    tplvm_context ctx;
    memset(&ctx, 0, sizeof ctx);
    ctx.backend = BACKENDS[bi];
    tplvm_kernel_init(&k);
    assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 1.0, NULL), TPLVM_OK);
    make_data(y, x);
    x[2] = x[0]; x[3] = x[1]; /* point 1 = point 0 */
    desc.kernel = &k;
    desc.x_init = x;
    assert_int_equal(tplvm_gplvm_create(&ctx, &desc, &m), TPLVM_OK); /* jitter there */
    np = tplvm_gplvm_num_params(m);
    p = dalloc((size_t)np);
    g = dalloc((size_t)np);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    f = 42.0;
    fill(g, (size_t)np, 42.0);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_ERR_NOT_PD);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_ERR_NOT_PD);
    assert_true(f == 42.0);
    for (i = 0; i < np; ++i) assert_true(g[i] == 42.0);
    /* fitting from there is an error and leaves the model as it was */
    {
      tplvm_lbfgs_info rep;
      tplvm_result res = tplvm_gplvm_fit(m, NULL, NULL, NULL, &rep);
      assert_true(res < 0);
      assert_int_equal(tplvm_gplvm_get_params(m, g), TPLVM_OK);
      assert_memory_equal(g, p, (size_t)np * sizeof(double));
    }
    /* every point identical */
    for (i = 0; i < N * Q; ++i) p[i] = 0.25 * (i % Q);
    fill(g, (size_t)np, 42.0);
    assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_ERR_NOT_PD);
    assert_true(f == 42.0);
    free(p); free(g);
    tplvm_gplvm_destroy(m);
    desc.kernel = NULL;
    desc.x_init = NULL;
  }
}

/* ---- allocation-failure sweeps ----------------------------------------------------------- */

static void test_sweep_gplvm(void **state) {
  double y[N * D], x[N * Q], xs[5 * Q], mean[5 * D], var[5], *p0, *p1;
  tplvm_gplvm_desc desc;
  tplvm_lbfgs_param prm;
  int variant, bi;
  (void)state;
  make_data(y, x);
  for (variant = 0; variant < 2; ++variant)
    for (bi = 0; bi < NBACKENDS; ++bi) {
      long k;
      int done = 0, failures = 0, i;
      base_desc(&desc, y);
      if (variant) desc.x_init = x;
      desc.scale_data = variant;
      tplvm_lbfgs_param_init(&prm);
      prm.max_iterations = 3;
      for (i = 0; i < 5 * Q; ++i) xs[i] = 0.3 * i - 1.0;
      for (k = 1; k <= MAX_SWEEP && !done; ++k) {
        test_alloc al;
        tplvm_context ctx = test_context(&al, BACKENDS[bi]);
        tplvm_gplvm *m = SENTINEL_MODEL;
        tplvm_result r;
        int np;
        al.fail_at = k;
        r = tplvm_gplvm_create(&ctx, &desc, &m);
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
        r = tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL);
        if (r < 0) {
          assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
          assert_int_equal(tplvm_gplvm_get_params(m, p1), TPLVM_OK);
          assert_memory_equal(p0, p1, (size_t)np * sizeof(double)); /* model unchanged */
          failures++;
        } else {
          fill(mean, 5 * D, -5.0);
          fill(var, 5, -5.0);
          r = tplvm_gplvm_predict(m, 5, xs, Q, mean, D, var, 1);
          if (r < 0) {
            assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
            for (i = 0; i < 5 * D; ++i) assert_true(mean[i] == -5.0);
            for (i = 0; i < 5; ++i) assert_true(var[i] == -5.0);
            failures++;
          } else {
            assert_int_equal(r, TPLVM_OK);
            for (i = 0; i < 5; ++i) assert_true(var[i] > 0.0);
            done = 1;
          }
        }
        tplvm_gplvm_destroy(m);
        assert_int_equal(al.live, 0);
        free(p0);
        free(p1);
      }
      assert_true(done);
      assert_true(failures >= 3); /* model, fit workspace and predict scratch at least */
      printf("  create+fit+predict (%s, backend %d): %d allocation failures handled\n",
             variant ? "x_init, scaled" : "PCA", (int)BACKENDS[bi], failures);
    }
}

/* run call(k) with the k-th allocation failing until it succeeds */
typedef tplvm_result (*sweep_fn)(const tplvm_context *ctx, void *user, int phase);

static void sweep(const char *name, sweep_fn fn, void *user, tplvm_backend backend) {
  long k;
  int failures = 0;
  for (k = 1; k <= MAX_SWEEP; ++k) {
    test_alloc al;
    tplvm_context ctx = test_context(&al, backend);
    tplvm_result r;
    al.fail_at = k;
    fn(&ctx, user, 0); /* prepare */
    r = fn(&ctx, user, 1);
    if (al.live != 0) {
      print_error("%s: %ld blocks live after the call (k = %ld)\n", name, al.live, k);
      fail();
    }
    if (r >= 0) {
      printf("  %s (backend %d): %d allocation failure(s) handled\n", name, (int)backend,
             failures);
      return;
    }
    if (r != TPLVM_ERR_OUT_OF_MEMORY) {
      print_error("%s: got %s with allocation %ld failing\n", name, tplvm_result_string(r), k);
      fail();
    }
    assert_int_equal(fn(&ctx, user, 2), 0); /* outputs untouched? */
    failures++;
  }
  print_error("%s never succeeded\n", name);
  fail();
}

typedef struct kdata {
  tplvm_kernel k;
  double x[10 * 3], xs[4 * 3], g[100], out[100], dth[8];
} kdata;

static tplvm_result kernel_calls(const tplvm_context *c, void *user, int phase, int which) {
  kdata *d = (kdata *)user;
  int i;
  if (phase == 0) {
    fill(d->out, 100, -9.0);
    fill(d->dth, 8, -9.0);
    return TPLVM_OK;
  }
  if (phase == 2) {
    for (i = 0; i < 100; ++i) if (d->out[i] != -9.0) return (tplvm_result)1;
    for (i = 0; i < 8; ++i) if (d->dth[i] != -9.0) return (tplvm_result)1;
    return TPLVM_OK;
  }
  switch (which) {
    case 0: return tplvm_kernel_matrix(c, &d->k, 10, 3, d->x, 3, d->out, 10);
    case 1: return tplvm_kernel_cross(c, &d->k, 10, 4, 3, d->x, 3, d->xs, 3, d->out, 4);
    default: return tplvm_kernel_gradient(c, &d->k, 10, 3, d->x, 3, d->g, 10, d->out, 3, d->dth);
  }
}
static tplvm_result kmatrix_fn(const tplvm_context *c, void *u, int ph) { return kernel_calls(c, u, ph, 0); }
static tplvm_result kcross_fn(const tplvm_context *c, void *u, int ph) { return kernel_calls(c, u, ph, 1); }
static tplvm_result kgrad_fn(const tplvm_context *c, void *u, int ph) { return kernel_calls(c, u, ph, 2); }

typedef struct ldata {
  int n;
  double a[8 * 9], keep[8 * 9], b[8 * 3], bkeep[8 * 3], c[8 * 9];
  int which;
} ldata;

static tplvm_result linalg_fn(const tplvm_context *ctx, void *user, int phase) {
  ldata *d = (ldata *)user;
  tplvm_chol_info info;
  if (phase == 0) {
    memcpy(d->a, d->keep, sizeof d->a);
    memcpy(d->b, d->bkeep, sizeof d->b);
    fill(d->c, 8 * 9, -9.0);
    return TPLVM_OK;
  }
  if (phase == 2) {
    int i;
    if (memcmp(d->a, d->keep, sizeof d->a) || memcmp(d->b, d->bkeep, sizeof d->b))
      return (tplvm_result)1;
    for (i = 0; i < 8 * 9; ++i) if (d->c[i] != -9.0) return (tplvm_result)1;
    return TPLVM_OK;
  }
  switch (d->which) {
    case 0: return tplvm_chol_factor_jitter(ctx, d->n, d->a, 9, 10, &info);
    case 1: return tplvm_chol_factor(ctx, d->n, d->a, 9, &info);
    case 2: return tplvm_trsm_lower(ctx, 1, d->n, 3, d->keep, 9, d->b, 3); /* keep: a factor-like lower */
    case 3: return tplvm_chol_solve(ctx, d->n, 3, d->keep, 9, d->b, 3);
    case 4: return tplvm_chol_inverse(ctx, d->n, d->a, 9);
    case 5: return tplvm_gemm(ctx, 0, 1, d->n, d->n, 3, 1.0, d->b, 3, d->b, 3, 0.0, d->c, 9);
    default: return tplvm_syrk_lower(ctx, d->n, 3, 1.0, d->b, 3, 0.0, d->c, 9);
  }
}

typedef struct odata {
  double x[6], keep[6];
  int evaluations;
  tplvm_gradient_info chk, chk_keep;
} odata;

static double quartic(void *user, const double *x, double *g, int n) {
  odata *d = (odata *)user;
  double f = 0.0;
  int i;
  d->evaluations++;
  for (i = 0; i < n; ++i) {
    double e = x[i] - 0.1 * i;
    f += e * e + 0.1 * e * e * e * e;
    g[i] = 2.0 * e + 0.4 * e * e * e;
  }
  return f;
}

static tplvm_result lbfgs_fn(const tplvm_context *ctx, void *user, int phase) {
  odata *d = (odata *)user;
  if (phase == 0) {
    memcpy(d->x, d->keep, sizeof d->x);
    d->evaluations = 0;
    return TPLVM_OK;
  }
  if (phase == 2)
    return memcmp(d->x, d->keep, sizeof d->x) || d->evaluations ? (tplvm_result)1 : TPLVM_OK;
  return tplvm_lbfgs(ctx, 6, d->x, NULL, quartic, NULL, d, NULL, NULL, NULL);
}

static tplvm_result checkgrad_fn(const tplvm_context *ctx, void *user, int phase) {
  odata *d = (odata *)user;
  if (phase == 0) {
    memset(&d->chk, 0x3c, sizeof d->chk);
    d->chk_keep = d->chk;
    d->evaluations = 0;
    return TPLVM_OK;
  }
  if (phase == 2)
    return memcmp(&d->chk, &d->chk_keep, sizeof d->chk) || memcmp(d->x, d->keep, sizeof d->x)
           ? (tplvm_result)1 : TPLVM_OK;
  return tplvm_check_gradient(ctx, quartic, d, 6, d->x, 0.0, 0.0, &d->chk);
}

static void test_sweep_others(void **state) {
  static const char *LNAMES[7] = {"chol_factor_jitter", "chol_factor", "trsm_lower",
                                  "chol_solve", "chol_inverse", "gemm", "syrk_lower"};
  kdata kd;
  ldata ld;
  odata od;
  test_rng r = {0x5a5aull};
  int i, j, bi;
  (void)state;
  tplvm_kernel_init(&kd.k);
  {
    int a, b, c, w, s;
    assert_int_equal(tplvm_kernel_add_rbf(&kd.k, 1.0, 0.5, &a), 0);
    assert_int_equal(tplvm_kernel_add_linear(&kd.k, 0.3, &b), 0);
    assert_int_equal(tplvm_kernel_add_product(&kd.k, a, b, &c), 0);
    assert_int_equal(tplvm_kernel_add_white(&kd.k, 10.0, &w), 0);
    assert_int_equal(tplvm_kernel_add_sum(&kd.k, c, w, &s), 0);
  }
  for (i = 0; i < 30; ++i) kd.x[i] = test_normal(&r);
  for (i = 0; i < 12; ++i) kd.xs[i] = test_normal(&r);
  for (i = 0; i < 100; ++i) kd.g[i] = test_normal(&r);
  for (bi = 0; bi < NBACKENDS; ++bi) {
    sweep("kernel_matrix", kmatrix_fn, &kd, BACKENDS[bi]);
    sweep("kernel_cross", kcross_fn, &kd, BACKENDS[bi]);
    sweep("kernel_gradient", kgrad_fn, &kd, BACKENDS[bi]);
  }
  /* linalg: a singular (rank-1, all ones) matrix for the jitter path, SPD for the rest */
  ld.n = 8;
  for (j = 0; j < 7; ++j) {
    for (i = 0; i < 8 * 9; ++i) ld.keep[i] = (i % 9) < 8 ? 1.0 : -9.0;
    if (j > 0)
      for (i = 0; i < 8; ++i) ld.keep[i * 9 + i] = 9.0;
    for (i = 0; i < 8 * 3; ++i) ld.bkeep[i] = test_normal(&r);
    ld.which = j;
    for (bi = 0; bi < NBACKENDS; ++bi) sweep(LNAMES[j], linalg_fn, &ld, BACKENDS[bi]);
  }
  for (i = 0; i < 6; ++i) od.keep[i] = 2.0 - 0.5 * i;
  sweep("lbfgs", lbfgs_fn, &od, TPLVM_BACKEND_DEFAULT);
  memcpy(od.x, od.keep, sizeof od.x);
  sweep("check_gradient", checkgrad_fn, &od, TPLVM_BACKEND_DEFAULT);
}

/* ---- no reads of memory the library did not write ---------------------------------------- */

/* Blocks filled with a poison value and 1 KiB longer than asked for: results that depend on
   uninitialised or out-of-bounds memory then differ between poisons (no crash needed). */
static void *poison_alloc(size_t size, void *user) {
  double *p = (double *)malloc(size + 1024), v = *(const double *)user;
  size_t i;
  if (!p) return NULL;
  for (i = 0; i < (size + 1024) / sizeof(double); ++i) p[i] = v;
  return p;
}
static void poison_free(void *p, void *user) {
  (void)user;
  free(p);
}

static void run_poisoned(double poison, tplvm_backend backend, int n, int d, int q,
                         double *out, size_t out_len) {
  test_rng r = {0x7070ull};
  double *y = dalloc((size_t)n * d), *p, *g, f, xs[70 * 3], var[70];
  double *mean = dalloc((size_t)70 * d), *o = out;
  tplvm_context ctx;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  int i, np;
  memset(&ctx, 0, sizeof ctx);
  ctx.backend = backend;
  ctx.allocator.alloc_fn = poison_alloc;
  ctx.allocator.free_fn = poison_free;
  ctx.allocator.user_data = &poison;
  for (i = 0; i < n * d; ++i) y[i] = test_normal(&r) + 0.1 * (i % d);
  for (i = 0; i < 70 * q; ++i) xs[i] = test_normal(&r);
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = d; desc.q = q; desc.y = y;
  assert_int_equal(tplvm_gplvm_create(&ctx, &desc, &m), TPLVM_OK);
  np = tplvm_gplvm_num_params(m);
  p = dalloc((size_t)np);
  g = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
  *o++ = f;
  for (i = 0; i < np; ++i) *o++ = g[i];
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 5;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  for (i = 0; i < np; ++i) *o++ = p[i];
  assert_int_equal(tplvm_gplvm_predict(m, 70, xs, (size_t)q, mean, (size_t)d, var, 1), TPLVM_OK);
  for (i = 0; i < 70 * d; ++i) *o++ = mean[i];
  for (i = 0; i < 70; ++i) *o++ = var[i];
  assert_true((size_t)(o - out) <= out_len);
  while ((size_t)(o - out) < out_len) *o++ = 0.0;
  tplvm_gplvm_destroy(m);
  free(y); free(p); free(g); free(mean);
}

static void test_poisoned_memory(void **state) {
  static const int SHAPES[3][3] = {{N, D, Q}, {20, 45, 3}, {80, 6, 2}};
  int bi, s, i;
  (void)state;
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (s = 0; s < 3; ++s) {
      int n = SHAPES[s][0], d = SHAPES[s][1], q = SHAPES[s][2];
      size_t len = 1 + 2 * (size_t)(n * q + 3) + 70 * (size_t)d + 70;
      double *a = dalloc(len), *b = dalloc(len);
      run_poisoned(NAN, BACKENDS[bi], n, d, q, a, len);
      run_poisoned(7.0, BACKENDS[bi], n, d, q, b, len);
      for (i = 0; i < (int)len; ++i)
        if (!(a[i] == b[i])) {
          print_error("N=%d D=%d Q=%d backend %d: output %d is %g with NaN-filled blocks, %g"
                      " with 7-filled ones\n", n, d, q, (int)BACKENDS[bi], i, a[i], b[i]);
          fail();
        }
      free(a); free(b);
    }
}

/* ---- allocation-free iterations ---------------------------------------------------------- */

typedef struct iter_log {
  test_alloc *al;
  long calls[2000];
  int count;
} iter_log;

static int record_calls(void *user, const tplvm_lbfgs_progress *p) {
  iter_log *lg = (iter_log *)user;
  assert_int_equal(p->iteration, lg->count + 1);
  if (lg->count < 2000) lg->calls[lg->count++] = lg->al->calls;
  return 0;
}

static void test_no_allocation_in_iterations(void **state) {
  double y[N * D], x[N * Q], *p, *g, f, xs[3 * Q] = {0.1, 0.2, -0.3, 0.4, 1.0, -1.0};
  double mean[3 * D], var[3];
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  test_alloc al;
  iter_log lg;
  long before;
  int bi, i, np;
  (void)state;
  make_data(y, x);
  for (bi = 0; bi < NBACKENDS; ++bi) {
    tplvm_context ctx = test_context(&al, BACKENDS[bi]);
    base_desc(&desc, y);
    assert_int_equal(tplvm_gplvm_create(&ctx, &desc, &m), TPLVM_OK);
    np = tplvm_gplvm_num_params(m);
    p = dalloc((size_t)np);
    g = dalloc((size_t)np);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    /* the objective itself allocates nothing */
    before = al.calls;
    for (i = 0; i < 5; ++i) {
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
    }
    assert_int_equal(al.calls, before);
    /* nor does any optimiser iteration: the count is the same at the first and last one */
    lg.al = &al;
    lg.count = 0;
    tplvm_lbfgs_param_init(&prm);
    prm.max_iterations = 40;
    before = al.calls;
    assert_true(tplvm_gplvm_fit(m, &prm, record_calls, &lg, NULL) > 0);
    assert_true(lg.count >= 2);
    assert_int_equal(lg.calls[0], lg.calls[lg.count - 1]);
    assert_true(lg.calls[0] - before <= 1); /* the workspace, once, before iterating */
    assert_int_equal(al.live, 2);           /* the model's two blocks */
    /* set_params does not allocate either; predict frees what it takes */
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    before = al.calls;
    assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_OK);
    assert_int_equal(al.calls, before);
    assert_int_equal(tplvm_gplvm_predict(m, 3, xs, Q, mean, D, var, 0), TPLVM_OK);
    assert_int_equal(al.live, 2);
    tplvm_gplvm_destroy(m);
    assert_int_equal(al.live, 0);
    free(p); free(g);
  }
}

/* ---- result strings ---------------------------------------------------------------------- */

static void test_result_strings(void **state) {
  /* every code of the enum, from the X-list that defines it (so new codes are covered) */
#define RESULT_ENTRY(name, value, text) name,
  static const tplvm_result ALL[] = {TPLVM__RESULTS(RESULT_ENTRY)};
#undef RESULT_ENTRY
  /* the codes of v0.1 must all still be there */
  static const tplvm_result V01[] = {
    TPLVM_OK, TPLVM_STOP_GRADIENT, TPLVM_STOP_DECREASE, TPLVM_STOP_MAX_ITERATIONS,
    TPLVM_STOP_LINESEARCH, TPLVM_ALREADY_MINIMIZED, TPLVM_CANCELLED,
    TPLVM_ERR_NULL_ARGUMENT, TPLVM_ERR_OUT_OF_MEMORY, TPLVM_ERR_INVALID_SIZE,
    TPLVM_ERR_INVALID_STRIDE, TPLVM_ERR_TOO_FEW_POINTS, TPLVM_ERR_INVALID_LATENT_DIM,
    TPLVM_ERR_NOT_FINITE, TPLVM_ERR_NOT_PD, TPLVM_ERR_INVALID_KERNEL, TPLVM_ERR_KERNEL_FULL,
    TPLVM_ERR_INVALID_HYPERPARAMETER, TPLVM_ERR_INVALID_BACKEND, TPLVM_ERR_INVALID_OPTION,
    TPLVM_ERR_INVALID_M, TPLVM_ERR_INVALID_EPSILON, TPLVM_ERR_INVALID_PAST,
    TPLVM_ERR_INVALID_DELTA, TPLVM_ERR_INVALID_MAX_ITERATIONS,
    TPLVM_ERR_INVALID_MAX_LINESEARCH, TPLVM_ERR_INVALID_MIN_STEP, TPLVM_ERR_INVALID_MAX_STEP,
    TPLVM_ERR_INVALID_FTOL, TPLVM_ERR_INVALID_WOLFE, TPLVM_ERR_INVALID_STEP,
    TPLVM_ERR_OBJECTIVE_NOT_FINITE};
  const int count = (int)(sizeof ALL / sizeof ALL[0]);
  int i, j, v;
  (void)state;
  for (i = 0; i < (int)(sizeof V01 / sizeof V01[0]); ++i) {
    int found = 0;
    for (j = 0; j < count; ++j) found |= ALL[j] == V01[i];
    assert_true(found);
  }
  for (i = 0; i < count; ++i) {
    const char *s = tplvm_result_string(ALL[i]);
    assert_non_null(s);
    assert_true(strlen(s) > 0);
    assert_string_not_equal(s, "unknown result");
    assert_true((int)ALL[i] > (int)TPLVM_RESULT_MIN);
    for (j = 0; j < i; ++j) {
      assert_true(ALL[i] != ALL[j]); /* one value per code */
      assert_string_not_equal(s, tplvm_result_string(ALL[j]));
    }
  }
  /* every other value in and around the enum's range is foreign */
  for (v = -200; v <= 200; ++v) {
    int known = 0;
    for (i = 0; i < count; ++i) known |= (int)ALL[i] == v;
    if (!known) assert_string_equal(tplvm_result_string((tplvm_result)v), "unknown result");
  }
  assert_string_equal(tplvm_result_string(TPLVM_RESULT_MIN), "unknown result");
  assert_string_equal(tplvm_version(), TPLVM_VERSION_STRING);
}

/* ---- logger ------------------------------------------------------------------------------ */

/* What a logger was told: the call count, and level, code, message and line of the first call
   (the one at the point of failure). */
typedef struct last_log {
  int calls, line;
  tplvm_log_level level;
  tplvm_result code;
  char message[200];
} last_log;

static void last_logger(tplvm_log_level level, tplvm_result code, const char *message, int line,
                        void *user) {
  last_log *ll = (last_log *)user;
  ll->calls++;
  if (ll->calls == 1) {
    ll->level = level;
    ll->code = code;
    ll->line = line;
    snprintf(ll->message, sizeof ll->message, "%s", message ? message : "");
  }
}

static void test_logger(void **state) {
  double y[N * D], x[N * Q], a[4] = {1.0, 0.0, 2.0, 1.0};
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_context ctx;
  last_log lr;
  (void)state;
  make_data(y, x);
  memset(&ctx, 0, sizeof ctx);
  memset(&lr, 0, sizeof lr);
  ctx.logger.func = last_logger;
  ctx.logger.user_data = &lr;
  base_desc(&desc, y);
  desc.n = 1;
  assert_int_equal(tplvm_gplvm_create(&ctx, &desc, &m), TPLVM_ERR_TOO_FEW_POINTS);
  assert_true(lr.calls >= 1);
  assert_int_equal(lr.level, TPLVM_LOG_ERROR);
  assert_int_equal(lr.code, TPLVM_ERR_TOO_FEW_POINTS);
  assert_true(lr.message[0] != 0 && lr.line > 0);
  memset(&lr, 0, sizeof lr);
  assert_int_equal(tplvm_chol_factor(&ctx, 2, a, 2, NULL), TPLVM_ERR_NOT_PD);
  assert_true(lr.calls >= 1);
  assert_int_equal(lr.code, TPLVM_ERR_NOT_PD);
}

/* ---- one code per cause, each logged with the item at fault ------------------------------ */

/* r must be want, logged once or more with want first and a message holding `item` */
static void expect_logged(last_log *ll, tplvm_result r, tplvm_result want, const char *item,
                          int line) {
  if (r != want || ll->calls < 1 || ll->code != want || !strstr(ll->message, item)) {
    print_error("line %d: got %d, logged %d time(s), first %d \"%s\"; want %d with \"%s\"\n", line,
                (int)r, ll->calls, (int)ll->code, ll->message, (int)want, item);
    _fail(__FILE__, line);
  }
  memset(ll, 0, sizeof *ll);
}
#define EXPECT_LOGGED(call, want, item) expect_logged(&ll, (call), (want), (item), __LINE__)

static tplvm_real cause_quadratic(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  tplvm_real f = 0.0;
  int i;
  (void)user;
  for (i = 0; i < n; ++i) {
    f += 0.5 * x[i] * x[i];
    if (g) g[i] = x[i];
  }
  return f;
}

static const char CAUSE_BVH[] =
    "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n"
    "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
    "  JOINT Knee\n  {\n    OFFSET 0 -1 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n"
    "    End Site\n    {\n      OFFSET 0 -1 0\n    }\n  }\n}\n"
    "MOTION\nFrames: 3\nFrame Time: 0.1\n"
    "0 1 0 0 0 0 10 0 0\n0.1 1 0 5 0 0 20 0 0\n0.2 1 0 10 0 0 30 0 0\n";

static void test_codes_per_cause(void **state) {
  double y[N * D], x[N * Q], a[4] = {4.0, 1.0, 1.0, 3.0}, c[4], kb[N * N], ch[3 * 9];
  const double *bck[Q];
  int phase_kind[Q], seq_len[1] = {N};
  tplvm_gplvm_desc desc, d2;
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_motion *bvh = NULL, *out = NULL;
  tplvm_features_desc fd;
  tplvm_features *feat = NULL;
  tplvm_gradient_info gi;
  tplvm_context ctx;
  last_log ll;
  unsigned char drop[9];
  int i, j;
  (void)state;
  make_data(y, x);
  memset(&ctx, 0, sizeof ctx);
  memset(&ll, 0, sizeof ll);
  ctx.logger.func = last_logger;
  ctx.logger.user_data = &ll;
  base_desc(&desc, y);
  /* descriptions: flags, variances, back-constraint matrices and phases */
  d2 = desc; d2.scale_data = 2;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_INVALID_FLAG, "scale_data");
  d2 = desc; d2.no_centre = -1;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_INVALID_FLAG, "no_centre");
  d2 = desc; d2.x_prior_precision = -1.0;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_INVALID_VARIANCE, "x_prior_precision");
  for (i = 0; i < N; ++i)
    for (j = 0; j < N; ++j) kb[i * N + j] = exp(-0.1 * (i - j) * (i - j));
  kb[3 * N + 5] += 0.5; /* no longer symmetric */
  bck[0] = NULL;
  bck[1] = kb;
  d2 = desc; d2.bc_k = bck;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_NOT_SYMMETRIC, "dimension 1");
  bck[1] = NULL;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_NO_DIMENSION, "bc_k");
  kb[3 * N + 5] -= 0.5;
  bck[0] = kb;
  phase_kind[0] = TPLVM_PHASE_COS;
  phase_kind[1] = TPLVM_PHASE_NONE;
  d2.bc_phase = phase_kind;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_PHASE_WITH_MATRIX, "dimension 0");
  phase_kind[0] = 9;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_INVALID_ENUM, "bc_phase of dimension 0");
  assert_true(m == SENTINEL_MODEL);
  d2 = desc; d2.dynamics.n_sequences = 1; d2.dynamics.seq_length = seq_len; d2.dynamics.balanced = 3;
  EXPECT_LOGGED(tplvm_gplvm_create(&ctx, &d2, &m), TPLVM_ERR_INVALID_FLAG, "balanced");
  /* linear algebra and the gradient checker */
  memcpy(c, a, sizeof a);
  EXPECT_LOGGED(tplvm_gemm(&ctx, 2, 0, 2, 2, 2, 1.0, a, 2, a, 2, 0.0, c, 2),
                TPLVM_ERR_INVALID_TRANSPOSE, "gemm");
  EXPECT_LOGGED(tplvm_trsm_lower(&ctx, 3, 2, 2, a, 2, c, 2), TPLVM_ERR_INVALID_TRANSPOSE, "trsm");
  EXPECT_LOGGED(tplvm_chol_factor_jitter(&ctx, 2, c, 2, 0, NULL), TPLVM_ERR_INVALID_MAX_TRIES, "max_tries");
  assert_memory_equal(c, a, sizeof a);
  EXPECT_LOGGED(tplvm_check_gradient(&ctx, cause_quadratic, NULL, 2, c, 1e-4, -1.0, &gi), TPLVM_ERR_INVALID_FLOOR, "floor");
  /* motion: BVH save of a joint with ASF order, an unknown unit, a bad frame, a bad time */
  assert_int_equal(tplvm_bvh_load(&ctx, CAUSE_BVH, sizeof CAUSE_BVH - 1, &bvh, NULL), TPLVM_OK);
  bvh->joints[1].rot_reversed = 1;
  {
    size_t size;
    EXPECT_LOGGED(tplvm_bvh_save(bvh, TPLVM_BVH_PORTABLE, NULL, 0, &size), TPLVM_ERR_NOT_BVH_READY, "joint 1");
    bvh->joints[1].rot_reversed = 0;
    EXPECT_LOGGED(tplvm_bvh_save(bvh, 5u, NULL, 0, &size), TPLVM_ERR_INVALID_ENUM, "flags");
  }
  EXPECT_LOGGED(tplvm_motion_to_bvh(&ctx, bvh, (tplvm_length_unit)9, &out), TPLVM_ERR_INVALID_ENUM, "unit");
  for (i = 0; i < 3 * 9; ++i) ch[i] = bvh->motion[i];
  EXPECT_LOGGED(tplvm_motion_create(&ctx, bvh, 3, ch, 9, 0.0, &out), TPLVM_ERR_INVALID_FRAME_TIME, "frame_time");
  ch[2 * 9 + 4] = NAN;
  EXPECT_LOGGED(tplvm_motion_create(&ctx, bvh, 3, ch, 9, 0.1, &out), TPLVM_ERR_NOT_FINITE, "frame 2");
  EXPECT_LOGGED(tplvm_fk(bvh, ch, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT, "pos"); /* the motion's logger */
  assert_null(out);
  /* features: the root's channels cannot be dropped */
  memset(&fd, 0, sizeof fd);
  memset(drop, 0, sizeof drop);
  drop[1] = 1;
  fd.drop = drop;
  EXPECT_LOGGED(tplvm_features_create(&ctx, &fd, 1, (const tplvm_motion *const *)&bvh, &feat),
                TPLVM_ERR_INVALID_DROP, "dropped: 1");
  fd.drop = NULL;
  fd.up = (tplvm_up_axis)TPLVM_UP_COUNT;
  EXPECT_LOGGED(tplvm_features_create(&ctx, &fd, 1, (const tplvm_motion *const *)&bvh, &feat),
                TPLVM_ERR_INVALID_ENUM, "up");
  assert_null(feat);
  tplvm_motion_destroy(bvh);
}

int tplvm_test_errors(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_create_errors),
    cmocka_unit_test(test_objective_errors),
    cmocka_unit_test(test_sweep_gplvm),
    cmocka_unit_test(test_sweep_others),
    cmocka_unit_test(test_poisoned_memory),
    cmocka_unit_test(test_no_allocation_in_iterations),
    cmocka_unit_test(test_result_strings),
    cmocka_unit_test(test_logger),
    cmocka_unit_test(test_codes_per_cause),
  };
  return cmocka_run_group_tests_name("errors", tests, NULL, NULL);
}
