/* GP-LVM layer: the objective against an independent computation, its options, its gradient
   by finite differences, the packed parameter order, recovery of a known 1-D curve, the
   posterior against an independent GP computation, and the oil-flow benchmark when present. */
#include "ref.h"


static const tplvm_backend BACKENDS[] = {
  TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC,
#ifdef TPLVM_USE_OPENBLAS
  TPLVM_BACKEND_OPENBLAS,
#endif
};
#define NBACKENDS ((int)(sizeof BACKENDS / sizeof BACKENDS[0]))
static const char *BACKEND_NAMES[] = {"default", "builtin", "plainc", "openblas"};

static const double LN2PI = 1.8378770664093454836;

static double relerr(double a, double b) {
  double d = fabs(a - b), s = fabs(b) > 1.0 ? fabs(b) : 1.0;
  return d != d ? HUGE_VAL : d / s;
}

/* ---- independent reference ---------------------------------------------------------------- */

/* kernels the reference knows: 0 RBF + white (theta1, theta2, theta3);
   1 RBF + bias + linear + white (theta1, theta2, b, s, theta3), built in that node order */
typedef struct ref_kernel {
  int type;
  double th[5];
} ref_kernel;

static void build_kernel(const ref_kernel *rk, tplvm_kernel *k) {
  int a, b, c, d, s1, s2;
  if (rk->type == 0) {
    assert_int_equal(tplvm_kernel_init_rbf_white(k, rk->th[0], rk->th[1], rk->th[2]), TPLVM_OK);
    return;
  }
  tplvm_kernel_init(k);
  assert_int_equal(tplvm_kernel_add_rbf(k, rk->th[0], rk->th[1], &a), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_bias(k, rk->th[2], &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_linear(k, rk->th[3], &c), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(k, rk->th[4], &d), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, a, b, &s1), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, c, d, &s2), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, s1, s2, NULL), TPLVM_OK);
}

static int ref_nparams(const ref_kernel *rk) { return rk->type == 0 ? 3 : 5; }

static double ref_k_closed(const ref_kernel *rk, int q, const double *a, const double *b,
                           int same) {
  double r2 = 0.0, dt = 0.0, v;
  int c;
  for (c = 0; c < q; ++c) {
    r2 += (a[c] - b[c]) * (a[c] - b[c]);
    dt += a[c] * b[c];
  }
  v = rk->th[0] * exp(-0.5 * rk->th[1] * r2);
  if (rk->type == 0) return v + (same ? 1.0 / rk->th[2] : 0.0);
  return v + rk->th[2] + rk->th[3] * dt + (same ? 1.0 / rk->th[4] : 0.0);
}

/* column means and population stds of y (n x d) */
static void ref_moments(int n, int d, const double *y, double *mean, double *sd) {
  int i, j;
  for (j = 0; j < d; ++j) {
    double mu = 0.0, v = 0.0;
    for (i = 0; i < n; ++i) mu += y[i * d + j];
    mu /= n;
    for (i = 0; i < n; ++i) v += (y[i * d + j] - mu) * (y[i * d + j] - mu);
    mean[j] = mu;
    sd[j] = sqrt(v / n);
  }
}

typedef struct ref_opts {
  int prior, constants, scale;
  double lambda;
  int keep_mean; /* no centring (GPy's GPLVM) */
} ref_opts;

static double ref_objective(int n, int d, int q, const double *y, const double *x,
                            const ref_kernel *rk, ref_opts o) {
  double *kk = dalloc((size_t)n * n), *v = dalloc((size_t)n), *mean = dalloc((size_t)d);
  double *sd = dalloc((size_t)d), logdet = 0.0, tr = 0.0, f, xx = 0.0;
  int i, j;
  ref_moments(n, d, y, mean, sd);
  if (o.keep_mean) /* no centring: the scale is the root mean square about 0 */
    for (j = 0; j < d; ++j) {
      double ss = 0.0;
      for (i = 0; i < n; ++i) ss += y[i * d + j] * y[i * d + j];
      mean[j] = 0.0;
      sd[j] = sqrt(ss / n);
    }
  for (i = 0; i < n; ++i)
    for (j = 0; j < n; ++j) kk[i * n + j] = ref_k_closed(rk, q, x + i * q, x + j * q, i == j);
  assert_int_equal(ref_chol(n, kk), 0);
  for (i = 0; i < n; ++i) logdet += 2.0 * log(kk[i * n + i]);
  for (j = 0; j < d; ++j) {
    for (i = 0; i < n; ++i) v[i] = (y[i * d + j] - mean[j]) / (o.scale ? sd[j] : 1.0);
    ref_forward(n, kk, v);
    for (i = 0; i < n; ++i) tr += v[i] * v[i];
  }
  f = 0.5 * d * logdet + 0.5 * tr;
  if (o.prior)
    for (i = 0; i < ref_nparams(rk); ++i) f += log(rk->th[i]);
  for (i = 0; i < n * q; ++i) xx += x[i] * x[i];
  f += 0.5 * o.lambda * xx;
  if (o.constants) {
    f += 0.5 * n * d * LN2PI;
    if (o.lambda > 0.0) f += 0.5 * n * q * (LN2PI - log(o.lambda));
  }
  free(kk); free(v); free(mean); free(sd);
  return f;
}

/* ---- model helpers ----------------------------------------------------------------------- */

static void random_data(test_rng *r, int n, int d, double *y) {
  int i, j;
  for (i = 0; i < n; ++i)
    for (j = 0; j < d; ++j) y[i * d + j] = test_normal(r) * (0.5 + 0.3 * j) + 2.0 * j - 1.0;
}

static tplvm_gplvm *make_model(const tplvm_context *ctx, int n, int d, int q, const double *y,
                               const double *x_init, const tplvm_kernel *k, ref_opts o) {
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = d; desc.q = q; desc.y = y; desc.ldy = (size_t)d;
  desc.kernel = k;
  desc.x_init = x_init;
  desc.x_prior_precision = o.lambda;
  desc.scale_data = o.scale;
  desc.no_hyper_prior = !o.prior;
  desc.include_constants = o.constants;
  desc.no_centre = o.keep_mean;
  assert_int_equal(tplvm_gplvm_create(ctx, &desc, &m), TPLVM_OK);
  assert_non_null(m);
  return m;
}

static double model_f(tplvm_gplvm *m, double *grad) {
  int np = tplvm_gplvm_num_params(m);
  double *p = dalloc((size_t)np), f = NAN;
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, grad), TPLVM_OK);
  free(p);
  return f;
}

static double gplvm_eval(void *user, const double *x, double *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return NAN;
  return f;
}

static tplvm_context backend_ctx(tplvm_backend b) {
  tplvm_context c;
  memset(&c, 0, sizeof c);
  c.backend = b;
  return c;
}

/* ---- objective conventions --------------------------------------------------------------- */

static void test_objective_reference(void **state) {
  enum { N = 12, D = 5, Q = 2 };
  test_rng r = {0xfeedull};
  double y[N * D], x[N * Q];
  ref_kernel rks[2];
  ref_opts o = {1, 0, 0, 0.0, 0};
  int bi, ki, i;
  (void)state;
  random_data(&r, N, D, y);
  for (i = 0; i < N * Q; ++i) x[i] = test_normal(&r);
  rks[0].type = 0; rks[0].th[0] = 1.3; rks[0].th[1] = 0.7; rks[0].th[2] = 50.0;
  rks[1].type = 1; rks[1].th[0] = 1.1; rks[1].th[1] = 1.6; rks[1].th[2] = 0.4;
  rks[1].th[3] = 0.25; rks[1].th[4] = 30.0;
  for (bi = 0; bi < NBACKENDS; ++bi) {
    tplvm_context c = backend_ctx(BACKENDS[bi]);
    for (ki = 0; ki < 2; ++ki) {
      tplvm_kernel k;
      tplvm_gplvm *m;
      double f, want;
      build_kernel(&rks[ki], &k);
      m = make_model(&c, N, D, Q, y, x, &k, o);
      f = model_f(m, NULL);
      want = ref_objective(N, D, Q, y, x, &rks[ki], o);
      CHECK_LE(relerr(f, want), 1e-10, BACKEND_NAMES[BACKENDS[bi]]);
      tplvm_gplvm_destroy(m);
    }
    { /* default kernel: theta1 = mean channel variance v, theta2 = 1, theta3 = 100 / v */
      double mean[D], sd[D], v = 0.0, f, want;
      tplvm_kernel k;
      tplvm_gplvm *m = make_model(&c, N, D, Q, y, x, NULL, o);
      ref_kernel dk;
      ref_moments(N, D, y, mean, sd);
      for (i = 0; i < D; ++i) v += sd[i] * sd[i];
      v /= D;
      assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
      assert_int_equal(k.n_params, 3);
      CHECK_LE(fabs(k.log_params[0] - log(v)), 1e-12, "default ln theta1");
      CHECK_LE(fabs(k.log_params[1]), 1e-15, "default ln theta2");
      CHECK_LE(fabs(k.log_params[2] - log(100.0 / v)), 1e-12, "default ln theta3");
      dk.type = 0; dk.th[0] = v; dk.th[1] = 1.0; dk.th[2] = 100.0 / v;
      f = model_f(m, NULL);
      want = ref_objective(N, D, Q, y, x, &dk, o);
      CHECK_LE(relerr(f, want), 1e-10, "default kernel");
      tplvm_gplvm_destroy(m);
    }
  }
}

static void test_objective_options(void **state) {
  enum { N = 12, D = 5, Q = 2, NP = N * Q + 3 };
  test_rng r = {0xbeefull};
  double y[N * D], x[N * Q], g0[NP], g3[NP], xx = 0.0, sum_log = 0.0, f[7], want;
  static const ref_opts OPTS[7] = {
    {1, 0, 0, 0.0, 0}, {0, 0, 0, 0.0, 0}, {1, 1, 0, 0.0, 0}, {1, 0, 0, 0.7, 0}, {1, 1, 0, 0.7, 0},
    {0, 1, 0, 0.0, 1} /* GPy's GPLVM: no centring, no hyperprior, constants */, {1, 0, 1, 0.0, 1}};
  ref_kernel rk;
  tplvm_kernel k;
  int i;
  (void)state;
  random_data(&r, N, D, y);
  for (i = 0; i < N * Q; ++i) {
    x[i] = test_normal(&r);
    xx += x[i] * x[i];
  }
  rk.type = 0; rk.th[0] = 0.9; rk.th[1] = 1.4; rk.th[2] = 20.0;
  build_kernel(&rk, &k);
  for (i = 0; i < 3; ++i) sum_log += log(rk.th[i]);
  for (i = 0; i < 7; ++i) {
    tplvm_gplvm *m = make_model(NULL, N, D, Q, y, x, &k, OPTS[i]);
    f[i] = model_f(m, i == 0 ? g0 : i == 3 ? g3 : NULL);
    want = ref_objective(N, D, Q, y, x, &rk, OPTS[i]);
    CHECK_LE(relerr(f[i], want), 1e-10, "option set vs reference");
    tplvm_gplvm_destroy(m);
  }
  /* the data here have channel means of -1..7: keeping them changes the objective a lot */
  CHECK_LE(1.0, fabs(f[5] - f[2] + sum_log), "no centring changes the data term");
  /* each option adds exactly its term */
  CHECK_LE(fabs((f[0] - f[1]) - sum_log), 1e-10 * fabs(f[0]), "hyperprior term");
  CHECK_LE(fabs((f[2] - f[0]) - 0.5 * N * D * LN2PI), 1e-10 * fabs(f[0]), "constant term");
  CHECK_LE(fabs((f[3] - f[0]) - 0.35 * xx), 1e-10 * fabs(f[0]), "x prior term");
  CHECK_LE(fabs((f[4] - f[3]) - 0.5 * N * D * LN2PI - 0.5 * N * Q * (LN2PI - log(0.7))),
           1e-10 * fabs(f[0]), "constants with the x prior");
  /* and the x prior adds lambda x to the latent gradient, nothing to the hyperparameters */
  for (i = 0; i < N * Q; ++i)
    CHECK_LE(fabs(g3[i] - g0[i] - 0.7 * x[i]), 1e-9 * (1.0 + fabs(g0[i])), "x prior gradient");
  for (i = N * Q; i < NP; ++i) CHECK_LE(fabs(g3[i] - g0[i]), 1e-12, "x prior hyper gradient");
}

static void test_centring_and_scaling(void **state) {
  enum { N = 14, D = 4, Q = 2 };
  test_rng r = {0xcafeull};
  double y[N * D], y2[N * D], ys[N * D], x[N * Q], mean[D], sd[D], lm[D], ls[D], f1, f2;
  ref_opts plain = {1, 0, 0, 0.0, 0}, scaled = {1, 0, 1, 0.0, 0};
  ref_kernel rk;
  tplvm_kernel k;
  tplvm_gplvm *m1, *m2;
  int i, j;
  (void)state;
  random_data(&r, N, D, y);
  for (i = 0; i < N * Q; ++i) x[i] = test_normal(&r);
  rk.type = 0; rk.th[0] = 1.2; rk.th[1] = 0.8; rk.th[2] = 15.0;
  build_kernel(&rk, &k);
  ref_moments(N, D, y, mean, sd);
  /* adding a constant to every row leaves the objective unchanged */
  for (i = 0; i < N; ++i)
    for (j = 0; j < D; ++j) y2[i * D + j] = y[i * D + j] + 100.0 * (j + 1);
  m1 = make_model(NULL, N, D, Q, y, x, &k, plain);
  m2 = make_model(NULL, N, D, Q, y2, x, &k, plain);
  f1 = model_f(m1, NULL);
  f2 = model_f(m2, NULL);
  CHECK_LE(relerr(f1, f2), 1e-10, "objective under a shift of Y");
  assert_int_equal(tplvm_gplvm_normalisation(m2, lm, ls), TPLVM_OK);
  for (j = 0; j < D; ++j) {
    CHECK_LE(fabs(lm[j] - mean[j] - 100.0 * (j + 1)), 1e-11 * (100.0 * (j + 1)), "mean");
    assert_true(ls[j] == 1.0);
  }
  tplvm_gplvm_destroy(m2);
  { /* a strided copy of Y (ldy > d, NaN in the padding) gives the same objective */
    double ypad[N * (D + 3)];
    tplvm_gplvm_desc desc;
    for (i = 0; i < N; ++i)
      for (j = 0; j < D + 3; ++j) ypad[i * (D + 3) + j] = j < D ? y[i * D + j] : NAN;
    memset(&desc, 0, sizeof desc);
    desc.n = N; desc.d = D; desc.q = Q; desc.y = ypad; desc.ldy = D + 3;
    desc.kernel = &k; desc.x_init = x;
    assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m2), TPLVM_OK);
    f2 = model_f(m2, NULL);
    assert_true(f1 == f2);
    tplvm_gplvm_destroy(m2);
  }
  tplvm_gplvm_destroy(m1);
  /* scale_data divides by the (population) channel std */
  m1 = make_model(NULL, N, D, Q, y, x, &k, scaled);
  assert_int_equal(tplvm_gplvm_normalisation(m1, lm, ls), TPLVM_OK);
  for (j = 0; j < D; ++j) {
    CHECK_LE(fabs(lm[j] - mean[j]) / (fabs(mean[j]) + 1.0), 1e-13, "mean (scaled)");
    CHECK_LE(fabs(ls[j] - sd[j]) / sd[j], 1e-12, "scale = population std");
  }
  for (i = 0; i < N; ++i)
    for (j = 0; j < D; ++j) ys[i * D + j] = y[i * D + j] / sd[j];
  m2 = make_model(NULL, N, D, Q, ys, x, &k, plain);
  f1 = model_f(m1, NULL);
  f2 = model_f(m2, NULL);
  CHECK_LE(relerr(f1, f2), 1e-10, "scale_data vs pre-scaled Y");
  CHECK_LE(relerr(f1, ref_objective(N, D, Q, y, x, &rk, scaled)), 1e-10, "scaled reference");
  tplvm_gplvm_destroy(m1);
  tplvm_gplvm_destroy(m2);
}

static void test_objective_wide(void **state) {
  enum { N = 10, D = 40, Q = 3 };
  test_rng r = {0x1de4ull};
  double y[N * D], x[N * Q];
  ref_opts o = {1, 0, 0, 0.0, 0};
  ref_kernel rk;
  int bi, i;
  (void)state;
  random_data(&r, N, D, y);
  for (i = 0; i < N * Q; ++i) x[i] = test_normal(&r);
  rk.type = 1; rk.th[0] = 1.1; rk.th[1] = 0.9; rk.th[2] = 0.3; rk.th[3] = 0.2; rk.th[4] = 25.0;
  for (bi = 0; bi < NBACKENDS; ++bi) {
    tplvm_context c = backend_ctx(BACKENDS[bi]);
    tplvm_kernel k;
    tplvm_gplvm *m;
    tplvm_gradient_info chk;
    double *p, f;
    int np;
    build_kernel(&rk, &k);
    m = make_model(&c, N, D, Q, y, x, &k, o);
    f = model_f(m, NULL);
    CHECK_LE(relerr(f, ref_objective(N, D, Q, y, x, &rk, o)), 1e-10, BACKEND_NAMES[BACKENDS[bi]]);
    np = tplvm_gplvm_num_params(m);
    p = dalloc((size_t)np);
    assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
    assert_int_equal(tplvm_check_gradient(NULL, gplvm_eval, m, np, p, 0.0, 1e-6, &chk), TPLVM_OK);
    CHECK_LE(chk.max_error, 1e-6, BACKEND_NAMES[BACKENDS[bi]]);
    free(p);
    tplvm_gplvm_destroy(m);
  }
}

/* ---- gradient ---------------------------------------------------------------------------- */

static void test_gradient_fd(void **state) {
  enum { N = 15, D = 6, Q = 2 };
  static const char *NAMES[5] = {"default", "rbf+bias+linear+white", "rbf*linear+white",
                                 "x prior", "scale_data"};
  test_rng r = {0x5eedull};
  double y[N * D];
  int bi, cfg, i;
  (void)state;
  random_data(&r, N, D, y);
  for (bi = 0; bi < NBACKENDS; ++bi) {
    tplvm_context c = backend_ctx(BACKENDS[bi]);
    for (cfg = 0; cfg < 5; ++cfg) {
      ref_opts o = {1, 0, 0, 0.0, 0};
      tplvm_kernel k, *kp = NULL;
      tplvm_gplvm *m;
      tplvm_gradient_info chk;
      double *p;
      int np;
      char where[80];
      if (cfg == 1) {
        ref_kernel rk;
        rk.type = 1; rk.th[0] = 1.1; rk.th[1] = 0.9; rk.th[2] = 0.3; rk.th[3] = 0.2;
        rk.th[4] = 25.0;
        build_kernel(&rk, &k);
        kp = &k;
      } else if (cfg == 2) {
        int a, b, pr, w;
        tplvm_kernel_init(&k);
        assert_int_equal(tplvm_kernel_add_rbf(&k, 1.2, 0.7, &a), 0);
        assert_int_equal(tplvm_kernel_add_linear(&k, 0.5, &b), 0);
        assert_int_equal(tplvm_kernel_add_product(&k, a, b, &pr), 0);
        assert_int_equal(tplvm_kernel_add_white(&k, 10.0, &w), 0);
        assert_int_equal(tplvm_kernel_add_sum(&k, pr, w, NULL), 0);
        kp = &k;
      }
      if (cfg == 3) o.lambda = 0.8;
      if (cfg == 4) o.scale = 1;
      m = make_model(&c, N, D, Q, y, NULL, kp, o);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      for (i = 0; i < N * Q; ++i) p[i] += 0.3 * test_normal(&r); /* away from the PCA point */
      for (i = N * Q; i < np; ++i) p[i] += 0.2 * test_normal(&r);
      assert_int_equal(tplvm_check_gradient(NULL, gplvm_eval, m, np, p, 0.0, 1e-6, &chk),
                       TPLVM_OK);
      sprintf(where, "%s, %s, worst index %d", NAMES[cfg], BACKEND_NAMES[BACKENDS[bi]],
              chk.worst_index);
      CHECK_LE(chk.max_error, 1e-6, where);
      free(p);
      tplvm_gplvm_destroy(m);
    }
  }
}

static void test_packed_order(void **state) {
  enum { N = 10, D = 5, Q = 3 };
  test_rng r = {0x0dd5ull};
  double y[N * D], x[N * Q], *p, *p2, *g, f0, fp, fm, x2[N * Q], k0[N * N], k1[N * N];
  ref_kernel rk;
  tplvm_kernel k, kk;
  tplvm_gplvm *m;
  ref_opts o = {1, 0, 0, 0.0, 0};
  int np, i, j, ic;
  (void)state;
  random_data(&r, N, D, y);
  for (i = 0; i < N * Q; ++i) x[i] = test_normal(&r);
  rk.type = 1; rk.th[0] = 1.1; rk.th[1] = 0.9; rk.th[2] = 0.3; rk.th[3] = 0.2; rk.th[4] = 25.0;
  build_kernel(&rk, &k);
  m = make_model(NULL, N, D, Q, y, x, &k, o);
  np = tplvm_gplvm_num_params(m);
  assert_int_equal(np, N * Q + 5);
  p = dalloc((size_t)np); p2 = dalloc((size_t)np); g = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_memory_equal(p, x, sizeof x);                             /* X row-major first */
  assert_memory_equal(p + N * Q, k.log_params, 5 * sizeof(double)); /* then ln theta */
  assert_int_equal(tplvm_gplvm_objective(m, p, &f0, g), TPLVM_OK);
  for (ic = 0; ic < 3; ++ic) {
    int pi = ic == 0 ? 0 : ic == 1 ? 4 : N - 1, pc = ic == 0 ? 0 : ic == 1 ? 2 : 1;
    int idx = pi * Q + pc;
    double h = 1e-5, fd;
    memcpy(p2, p, (size_t)np * sizeof(double));
    p2[idx] += h;
    assert_int_equal(tplvm_gplvm_objective(m, p2, &fp, NULL), TPLVM_OK);
    p2[idx] -= 2.0 * h;
    assert_int_equal(tplvm_gplvm_objective(m, p2, &fm, NULL), TPLVM_OK);
    fd = (fp - fm) / (2.0 * h);
    CHECK_LE(fabs(fd - g[idx]) / (fabs(g[idx]) + 1e-3), 1e-6, "gradient of one coordinate");
    /* the entry moves latent point pi, coordinate pc, and nothing else */
    p2[idx] = p[idx] + 0.5;
    assert_int_equal(tplvm_gplvm_set_params(m, p2), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_latent(m, x2, Q), TPLVM_OK);
    for (i = 0; i < N * Q; ++i) {
      if (i == idx) assert_true(x2[i] == p[idx] + 0.5);
      else assert_true(x2[i] == x[i]);
    }
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, N, Q, x, Q, k0, N), TPLVM_OK);
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, N, Q, x2, Q, k1, N), TPLVM_OK);
    for (i = 0; i < N; ++i)
      for (j = 0; j < N; ++j)
        if (i != pi && j != pi) assert_true(k0[i * N + j] == k1[i * N + j]);
    assert_true(k0[pi * N + (pi + 1) % N] != k1[pi * N + (pi + 1) % N]);
  }
  /* the last n_params entries are the log hyperparameters, in node order */
  memcpy(p2, p, (size_t)np * sizeof(double));
  p2[N * Q + 3] += 0.25;
  assert_int_equal(tplvm_gplvm_set_params(m, p2), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_kernel(m, &kk), TPLVM_OK);
  for (i = 0; i < 5; ++i)
    assert_true(kk.log_params[i] == k.log_params[i] + (i == 3 ? 0.25 : 0.0));
  assert_int_equal(tplvm_gplvm_get_params(m, g), TPLVM_OK);
  assert_memory_equal(g, p2, (size_t)np * sizeof(double));
  free(p); free(p2); free(g);
  tplvm_gplvm_destroy(m);
}

/* ---- recovery, fit and prediction -------------------------------------------------------- */

/* y = W^T (cos 3t, sin 3t, t) + noise, D = 20 */
static void curve_data(test_rng *r, int n, int d, double *t, double *y) {
  double w[3 * 20];
  int i, j, c;
  assert_true(d <= 20);
  for (i = 0; i < 3 * d; ++i) w[i] = test_normal(r);
  for (i = 0; i < n; ++i) {
    double s[3];
    t[i] = test_uniform(r);
    s[0] = cos(3.0 * t[i]); s[1] = sin(3.0 * t[i]); s[2] = t[i];
    for (j = 0; j < d; ++j) {
      double v = 0.0;
      for (c = 0; c < 3; ++c) v += w[c * d + j] * s[c];
      y[i * d + j] = v + 0.05 * test_normal(r);
    }
  }
}

static void ranks(int n, const double *v, double *rk) { /* no ties expected */
  int i, j;
  for (i = 0; i < n; ++i) {
    int below = 0;
    for (j = 0; j < n; ++j) below += v[j] < v[i];
    rk[i] = below;
  }
}

static double spearman(int n, const double *a, size_t lda, const double *b) {
  double *ra = dalloc((size_t)n), *rb = dalloc((size_t)n), *col = dalloc((size_t)n);
  double ma = 0.0, mb = 0.0, sab = 0.0, saa = 0.0, sbb = 0.0;
  int i;
  for (i = 0; i < n; ++i) col[i] = a[(size_t)i * lda];
  ranks(n, col, ra);
  ranks(n, b, rb);
  for (i = 0; i < n; ++i) { ma += ra[i]; mb += rb[i]; }
  ma /= n; mb /= n;
  for (i = 0; i < n; ++i) {
    sab += (ra[i] - ma) * (rb[i] - mb);
    saa += (ra[i] - ma) * (ra[i] - ma);
    sbb += (rb[i] - mb) * (rb[i] - mb);
  }
  free(ra); free(rb); free(col);
  return sab / sqrt(saa * sbb);
}

static void test_recovery(void **state) {
  int n = test_quick() ? 40 : 80, d = 20, q, c;
  test_rng r = {0x7e57ull};
  double *t = dalloc((size_t)n), *y = dalloc((size_t)n * d), *x = dalloc((size_t)n * 2);
  (void)state;
  curve_data(&r, n, d, t, y);
  for (q = 1; q <= 2; ++q) {
    ref_opts o = {1, 0, 0, 0.0, 0};
    tplvm_gplvm *m = make_model(NULL, n, d, q, y, NULL, NULL, o);
    tplvm_lbfgs_info rep;
    tplvm_result res;
    double best_pca = 0.0, best = 0.0;
    assert_int_equal(tplvm_gplvm_latent(m, x, (size_t)q), TPLVM_OK);
    for (c = 0; c < q; ++c) {
      double s = fabs(spearman(n, x + c, (size_t)q, t));
      best_pca = s > best_pca ? s : best_pca;
    }
    res = tplvm_gplvm_fit(m, NULL, NULL, NULL, &rep);
    assert_true(res > 0);
    assert_int_equal(tplvm_gplvm_latent(m, x, (size_t)q), TPLVM_OK);
    for (c = 0; c < q; ++c) {
      double s = fabs(spearman(n, x + c, (size_t)q, t));
      best = s > best ? s : best;
    }
    printf("  recovery N=%d Q=%d: |Spearman(latent, t)| = %.4f (PCA start %.4f), %s after %d"
           " iterations\n", n, q, best, best_pca, tplvm_result_string(res), rep.iterations);
    CHECK_LE(0.95 - best, 0.0, "Spearman rank correlation");
    tplvm_gplvm_destroy(m);
  }
  free(t); free(y); free(x);
}

static void test_fit_and_predict(void **state) {
  enum { N = 40, D = 10, Q = 2 };
  test_rng r = {0xf17ull};
  double t[N], y[N * D], x[N * Q], mean[N * D], var[N], varn[N], far[2 * Q], fmean[2 * D];
  double fvar[2], f_init, f_fit, ysd = 0.0, rms = 0.0, xmax = 0.0, mu[D], sd[D], *p;
  ref_opts o = {1, 0, 0, 0.0, 0};
  tplvm_gplvm *m;
  tplvm_kernel k;
  tplvm_lbfgs_info rep;
  tplvm_result res;
  int i, j, np;
  (void)state;
  curve_data(&r, N, D, t, y);
  m = make_model(NULL, N, D, Q, y, NULL, NULL, o);
  f_init = model_f(m, NULL);
  res = tplvm_gplvm_fit(m, NULL, NULL, NULL, &rep);
  assert_true(res > 0);
  assert_int_equal(rep.status, res);
  f_fit = model_f(m, NULL);
  printf("  fit: objective %.6g -> %.6g (%s, %d iterations)\n", f_init, f_fit,
         tplvm_result_string(res), rep.iterations);
  assert_true(f_fit < f_init);
  CHECK_LE(relerr(f_fit, rep.fx), 1e-12, "report.fx is the model's objective");
  np = tplvm_gplvm_num_params(m);
  p = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_latent(m, x, Q), TPLVM_OK);
  assert_memory_equal(p, x, sizeof x);
  free(p);
  /* posterior at the training points reproduces Y */
  assert_int_equal(tplvm_gplvm_predict(m, N, x, Q, mean, D, var, 0), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, N, x, Q, NULL, 0, varn, 1), TPLVM_OK);
  ref_moments(N, D, y, mu, sd);
  for (j = 0; j < D; ++j) ysd += sd[j] * sd[j];
  ysd = sqrt(ysd / D);
  for (i = 0; i < N * D; ++i) rms += (mean[i] - y[i]) * (mean[i] - y[i]);
  rms = sqrt(rms / (N * D));
  for (i = 0; i < N * Q; ++i) xmax = fabs(x[i]) > xmax ? fabs(x[i]) : xmax;
  assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
  /* 10 units out, and 10 length scales (1/sqrt(theta2)) beyond that */
  for (i = 0; i < Q; ++i) {
    far[i] = xmax + 10.0;
    far[Q + i] = -(xmax + 10.0 + 10.0 / sqrt(exp(k.log_params[1])));
  }
  assert_int_equal(tplvm_gplvm_predict(m, 2, far, Q, fmean, D, fvar, 0), TPLVM_OK);
  printf("  predict: RMS error at training points %.4f (Y std %.4f), variance there <= %.3g,"
         " 10 units out %.3g, 10 length scales out %.3g (theta1 %.3g)\n", rms, ysd, var[0],
         fvar[0], fvar[1], exp(k.log_params[0]));
  CHECK_LE(rms, 0.2 * ysd, "RMS error at the training points");
  for (i = 0; i < N; ++i) {
    assert_true(var[i] >= 0.0);
    assert_true(var[i] < fvar[0] && var[i] < fvar[1]);
    CHECK_LE(fabs(varn[i] - var[i] - exp(-k.log_params[2])) * exp(k.log_params[2]), 1e-9,
             "include_noise adds 1/theta3");
  }
  /* far away the posterior is the prior: variance k(x,x) = theta1, mean = data mean */
  CHECK_LE(fabs(fvar[1] - exp(k.log_params[0])) / exp(k.log_params[0]), 1e-9, "far variance");
  for (j = 0; j < D; ++j) CHECK_LE(fabs(fmean[D + j] - mu[j]), 1e-9 * ysd, "far mean");
  tplvm_gplvm_destroy(m);
}

static void predict_reference(int N, int D, int M) {
  enum { Q = 2 };
  test_rng r = {0x9a9aull + (uint64_t)D};
  double *y = dalloc((size_t)N * D), *x = dalloc((size_t)N * Q);
  double *xs = dalloc((size_t)M * (Q + 1)), *mean = dalloc((size_t)M * (D + 2));
  double *var = dalloc((size_t)M), *varn = dalloc((size_t)M), *kk = dalloc((size_t)N * N);
  double *ks = dalloc((size_t)N * M), *ksl = dalloc((size_t)N * M), *mu = dalloc((size_t)D);
  double *sd = dalloc((size_t)D), *v = dalloc((size_t)N), th[3];
  double merr = 0.0, verr = 0.0, mscale = 0.0;
  ref_opts o = {1, 0, 1, 0.0, 0};
  ref_kernel rk;
  tplvm_gplvm *m;
  tplvm_kernel k;
  tplvm_lbfgs_param prm;
  int i, j, c, bi;
  char where[64];
  random_data(&r, N, D, y);
  for (bi = 0; bi < NBACKENDS; ++bi) {
    tplvm_context cx = backend_ctx(BACKENDS[bi]);
    sprintf(where, "%s, N=%d D=%d M=%d", BACKEND_NAMES[BACKENDS[bi]], N, D, M);
    m = make_model(&cx, N, D, Q, y, NULL, NULL, o);
    tplvm_lbfgs_param_init(&prm);
    prm.max_iterations = 30;
    assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
    assert_int_equal(tplvm_gplvm_latent(m, x, Q), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
    for (i = 0; i < 3; ++i) th[i] = exp(k.log_params[i]);
    rk.type = 0; rk.th[0] = th[0]; rk.th[1] = th[1]; rk.th[2] = th[2];
    for (i = 0; i < M; ++i)
      for (c = 0; c <= Q; ++c) xs[i * (Q + 1) + c] = c < Q ? 1.5 * test_normal(&r) : NAN;
    /* independent posterior: K and k* by hand, cross-checked against tplvm_kernel_cross */
    for (i = 0; i < N; ++i)
      for (j = 0; j < N; ++j) kk[i * N + j] = ref_k_closed(&rk, Q, x + i * Q, x + j * Q, i == j);
    for (i = 0; i < N; ++i)
      for (j = 0; j < M; ++j) ks[i * M + j] = ref_k_closed(&rk, Q, x + i * Q, xs + j * (Q + 1), 0);
    assert_int_equal(tplvm_kernel_cross(NULL, &k, N, M, Q, x, Q, xs, Q + 1, ksl, (size_t)M),
                     TPLVM_OK);
    for (i = 0; i < N * M; ++i) CHECK_LE(fabs(ksl[i] - ks[i]), 1e-13 * th[0], "k* by hand");
    assert_int_equal(ref_chol(N, kk), 0);
    ref_moments(N, D, y, mu, sd);
    for (i = 0; i < M * (D + 2); ++i) mean[i] = -99.0;
    assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q + 1, mean, (size_t)D + 2, var, 0), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q + 1, NULL, 0, varn, 1), TPLVM_OK);
    merr = verr = mscale = 0.0;
    for (j = 0; j < M; ++j) {
      double kss = th[0], quadf = 0.0;
      for (i = 0; i < N; ++i) v[i] = ks[i * M + j];
      ref_forward(N, kk, v);
      for (i = 0; i < N; ++i) quadf += v[i] * v[i];
      verr = fabs(var[j] - (kss - quadf)) > verr ? fabs(var[j] - (kss - quadf)) : verr;
      CHECK_LE(fabs(varn[j] - (kss - quadf + 1.0 / th[2])), 1e-8 * th[0], where);
      ref_backward(N, kk, v); /* v = K^-1 k* */
      for (c = 0; c < D; ++c) {
        double sum = 0.0;
        for (i = 0; i < N; ++i) sum += v[i] * (y[i * D + c] - mu[c]) / sd[c];
        sum = sum * sd[c] + mu[c];
        merr = fabs(mean[j * (D + 2) + c] - sum) > merr ? fabs(mean[j * (D + 2) + c] - sum) : merr;
        mscale = fabs(sum) > mscale ? fabs(sum) : mscale;
      }
      assert_true(mean[j * (D + 2) + D] == -99.0 && mean[j * (D + 2) + D + 1] == -99.0);
    }
    CHECK_LE(merr / mscale, 1e-8, where);
    CHECK_LE(verr / th[0], 1e-8, where);
    tplvm_gplvm_destroy(m);
  }
  free(y); free(x); free(xs); free(mean); free(var); free(varn); free(kk); free(ks);
  free(ksl); free(mu); free(sd); free(v);
}

/* M = 70 test points: one full block of 64 and a partial one, more points than N */
static void test_predict_reference(void **state) {
  (void)state;
  predict_reference(25, 6, 70);
  predict_reference(10, 40, 70); /* D > N */
  predict_reference(90, 5, 7);   /* N > block */
}

/* ---- model state --------------------------------------------------------------------------- */

static void test_model_state(void **state) {
  enum { N = 15, D = 4, Q = 2, M = 9 };
  test_rng r = {0x5747ull};
  double y[N * D], xs[M * Q], m0[M * D], v0[M], m1[M * D], v1[M], *p, *p2, *g, f;
  ref_opts o = {1, 0, 0, 0.0, 0};
  tplvm_kernel k;
  tplvm_gplvm *m;
  int i, a, b, pr, w, np;
  tplvm_result res;
  (void)state;
  random_data(&r, N, D, y);
  for (i = 0; i < M * Q; ++i) xs[i] = test_normal(&r);
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 1.0, &a), 0);
  assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 0.5, &b), 0);
  assert_int_equal(tplvm_kernel_add_product(&k, a, b, &pr), 0);
  assert_int_equal(tplvm_kernel_add_white(&k, 50.0, &w), 0);
  assert_int_equal(tplvm_kernel_add_sum(&k, pr, w, NULL), 0);
  m = make_model(NULL, N, D, Q, y, NULL, &k, o);
  np = tplvm_gplvm_num_params(m);
  p = dalloc((size_t)np); p2 = dalloc((size_t)np); g = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q, m0, D, v0, 1), TPLVM_OK);
  /* the objective at other parameters leaves the model (and its posterior) alone */
  for (i = 0; i < np; ++i) p2[i] = p[i] + 0.1 * test_normal(&r);
  assert_int_equal(tplvm_gplvm_objective(m, p2, &f, g), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q, m1, D, v1, 1), TPLVM_OK);
  assert_memory_equal(m0, m1, sizeof m0);
  assert_memory_equal(v0, v1, sizeof v0);
  assert_int_equal(tplvm_gplvm_get_params(m, g), TPLVM_OK);
  assert_memory_equal(g, p, (size_t)np * sizeof(double));
  /* set_params that cannot be factored (theta1 * theta1' overflows) fails, model unchanged */
  memcpy(p2, p, (size_t)np * sizeof(double));
  p2[N * Q] = 699.0;
  p2[N * Q + 2] = 699.0;
  res = tplvm_gplvm_set_params(m, p2);
  assert_true(res == TPLVM_ERR_NOT_PD || res == TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_get_params(m, g), TPLVM_OK);
  assert_memory_equal(g, p, (size_t)np * sizeof(double));
  assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q, m1, D, v1, 1), TPLVM_OK);
  assert_memory_equal(m0, m1, sizeof m0);
  assert_memory_equal(v0, v1, sizeof v0);
  /* a successful set_params changes the prediction, and setting p back restores it */
  for (i = 0; i < np; ++i) p2[i] = p[i] + 0.1 * test_normal(&r);
  assert_int_equal(tplvm_gplvm_set_params(m, p2), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q, m1, D, v1, 1), TPLVM_OK);
  assert_true(memcmp(m0, m1, sizeof m0) != 0);
  assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, M, xs, Q, m1, D, v1, 1), TPLVM_OK);
  assert_memory_equal(m0, m1, sizeof m0);
  assert_memory_equal(v0, v1, sizeof v0);
  free(p); free(p2); free(g);
  tplvm_gplvm_destroy(m);
}

/* ---- PCA start ------------------------------------------------------------------------------ */

static double top_eigenvalue(int d, const double *c) { /* power iteration, Rayleigh quotient */
  double *v = dalloc((size_t)d), *w = dalloc((size_t)d), lam = 0.0;
  int it, i, j;
  for (i = 0; i < d; ++i) v[i] = 1.0 + 0.01 * i;
  for (it = 0; it < 20000; ++it) {
    double nrm = 0.0;
    for (i = 0; i < d; ++i) {
      w[i] = 0.0;
      for (j = 0; j < d; ++j) w[i] += c[i * d + j] * v[j];
      nrm += w[i] * w[i];
    }
    nrm = sqrt(nrm);
    lam = 0.0;
    for (i = 0; i < d; ++i) lam += v[i] * w[i];
    for (i = 0; i < d; ++i) v[i] = w[i] / nrm;
  }
  free(v); free(w);
  return lam;
}

/* The initial latent is PCA: column c is Yc v_c / sqrt(lambda_c) for the c-th eigenpair of
   C = Yc^T Yc / N, so it has mean 0, variance 1, and u = Yc^T x_c / N is an eigenvector of C
   with eigenvalue |u|^2, in decreasing order. */
static void check_pca(int n, int d, int q) {
  test_rng r = {0x9ca0ull + (uint64_t)(n * 100 + d)};
  double *y = dalloc((size_t)n * d), *x = dalloc((size_t)n * q), *yc = dalloc((size_t)n * d);
  double *c = dalloc((size_t)d * d), *u = dalloc((size_t)d), *mu = dalloc((size_t)d);
  double *sd = dalloc((size_t)d), *lam = dalloc((size_t)q), trace = 0.0, sum = 0.0;
  int rank = n - 1 < d ? n - 1 : d, qq = q < rank ? q : rank, i, j, a, b;
  ref_opts o = {1, 0, 0, 0.0, 0};
  tplvm_gplvm *m;
  char where[64];
  sprintf(where, "PCA N=%d D=%d Q=%d", n, d, q);
  random_data(&r, n, d, y);
  ref_moments(n, d, y, mu, sd);
  for (i = 0; i < n; ++i)
    for (j = 0; j < d; ++j) yc[i * d + j] = y[i * d + j] - mu[j];
  for (a = 0; a < d; ++a)
    for (b = 0; b < d; ++b) {
      double s2 = 0.0;
      for (i = 0; i < n; ++i) s2 += yc[i * d + a] * yc[i * d + b];
      c[a * d + b] = s2 / n;
    }
  for (a = 0; a < d; ++a) trace += c[a * d + a];
  m = make_model(NULL, n, d, q, y, NULL, NULL, o);
  assert_int_equal(tplvm_gplvm_latent(m, x, (size_t)q), TPLVM_OK);
  for (a = 0; a < qq; ++a) {
    double mean = 0.0, var = 0.0, res = 0.0, nu = 0.0;
    for (i = 0; i < n; ++i) mean += x[i * q + a];
    mean /= n;
    for (i = 0; i < n; ++i) var += (x[i * q + a] - mean) * (x[i * q + a] - mean);
    var /= n;
    CHECK_LE(fabs(mean), 1e-10, where);
    CHECK_LE(fabs(var - 1.0), 1e-10, where);
    for (j = 0; j < d; ++j) {
      u[j] = 0.0;
      for (i = 0; i < n; ++i) u[j] += yc[i * d + j] * x[i * q + a];
      u[j] /= n;
      nu += u[j] * u[j];
    }
    lam[a] = nu;
    for (j = 0; j < d; ++j) {
      double cu = 0.0;
      for (b = 0; b < d; ++b) cu += c[j * d + b] * u[b];
      res += (cu - lam[a] * u[j]) * (cu - lam[a] * u[j]);
    }
    CHECK_LE(sqrt(res) / (lam[a] * sqrt(nu)), 1e-8, where);        /* eigenvector */
    if (a > 0) CHECK_LE(lam[a] - lam[a - 1], 1e-10 * lam[0], where); /* decreasing */
    for (b = 0; b < a; ++b) {                                         /* uncorrelated */
      double cov = 0.0;
      for (i = 0; i < n; ++i) cov += x[i * q + a] * x[i * q + b];
      CHECK_LE(fabs(cov / n), 1e-8, where);
    }
    sum += lam[a];
  }
  CHECK_LE(fabs(lam[0] - top_eigenvalue(d, c)) / lam[0], 1e-8, where);
  if (q >= rank) CHECK_LE(fabs(sum - trace) / trace, 1e-8, where); /* all the variance */
  for (i = 0; i < n * q; ++i) assert_true(x[i] == x[i] && fabs(x[i]) < 1e10);
  tplvm_gplvm_destroy(m);
  free(y); free(x); free(yc); free(c); free(u); free(mu); free(sd); free(lam);
}

static void test_pca_init(void **state) {
  (void)state;
  check_pca(12, 5, 2);  /* covariance path */
  check_pca(12, 5, 5);  /* Q = D */
  check_pca(40, 8, 3);
  check_pca(10, 30, 3); /* Gram path, D > N */
  check_pca(6, 15, 5);  /* Gram path, Q = N - 1 */
}

/* An allocator whose blocks are NaN-filled (or 7-filled) and 1 KiB longer than asked: any read
   of uninitialised or out-of-bounds memory changes the result without crashing. */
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

static void test_pca_more_latent_dims_than_points(void **state) {
  enum { N = 3, D = 10, Q = 10 }; /* the Gram-path PCA then reads beyond its scratch */
  test_rng r = {0x3a3aull};
  double y[N * D], x[2][N * Q], poison[2] = {NAN, 7.0};
  int t, i;
  (void)state;
  random_data(&r, N, D, y);
  for (t = 0; t < 2; ++t) {
    tplvm_context ctx;
    tplvm_gplvm_desc desc;
    tplvm_gplvm *m = NULL;
    tplvm_result res;
    memset(&ctx, 0, sizeof ctx);
    ctx.allocator.alloc_fn = poison_alloc;
    ctx.allocator.free_fn = poison_free;
    ctx.allocator.user_data = &poison[t];
    memset(&desc, 0, sizeof desc);
    desc.n = N; desc.d = D; desc.q = Q; desc.y = y;
    res = tplvm_gplvm_create(&ctx, &desc, &m);
    if (res == TPLVM_ERR_INVALID_LATENT_DIM) return; /* refusing Q > N is fine too */
    if (res != TPLVM_OK) {
      print_error("create N=%d D=%d Q=%d with %g-filled blocks: %s\n", N, D, Q, poison[t],
                  tplvm_result_string(res));
      fail();
    }
    assert_int_equal(tplvm_gplvm_latent(m, x[t], Q), TPLVM_OK);
    for (i = 0; i < N * Q; ++i) assert_true(x[t][i] == x[t][i]);
    tplvm_gplvm_destroy(m);
  }
  assert_memory_equal(x[0], x[1], sizeof x[0]); /* nothing depends on memory it did not write */
}

/* ---- oil flow ---------------------------------------------------------------------------- */

static int loo_1nn_errors(int n, int q, const double *x, const int *label) {
  int i, j, errors = 0;
  for (i = 0; i < n; ++i) {
    double best = HUGE_VAL;
    int bj = -1;
    for (j = 0; j < n; ++j) {
      double d = 0.0;
      int c;
      if (j == i) continue;
      for (c = 0; c < q; ++c) d += (x[i * q + c] - x[j * q + c]) * (x[i * q + c] - x[j * q + c]);
      if (d < best) { best = d; bj = j; }
    }
    errors += label[bj] != label[i];
  }
  return errors;
}

static void test_oil(void **state) {
  enum { N = 100, D = 12, Q = 2, ALL = 1000 };
  char path[1024], lpath[1024];
  double *y = dalloc((size_t)ALL * D), *lab = dalloc((size_t)ALL * 3), x[N * Q];
  int label[N], i, e_pca, e_gp;
  ref_opts o = {1, 0, 0, 0.0, 0};
  tplvm_gplvm *m;
  tplvm_lbfgs_info rep;
  tplvm_result res;
  FILE *probe;
  (void)state;
  sprintf(path, "%.900s/oil/DataTrn.txt", test_data_dir());
  sprintf(lpath, "%.900s/oil/DataTrnLbls.txt", test_data_dir());
  probe = fopen(path, "r");
  if (!probe) {
    printf("  oil data not found at %s; skipped\n", path);
    free(y); free(lab);
    skip();
  }
  fclose(probe);
  if (test_quick()) {
    printf("  oil: skipped in quick mode\n");
    free(y); free(lab);
    skip();
  }
  assert_true(test_read_matrix(path, ALL, D, y));
  assert_true(test_read_matrix(lpath, ALL, 3, lab));
  for (i = 0; i < N; ++i) {
    int c, best = 0;
    for (c = 1; c < 3; ++c)
      if (lab[i * 3 + c] > lab[i * 3 + best]) best = c;
    label[i] = best;
  }
  m = make_model(NULL, N, D, Q, y, NULL, NULL, o);
  assert_int_equal(tplvm_gplvm_latent(m, x, Q), TPLVM_OK);
  e_pca = loo_1nn_errors(N, Q, x, label);
  res = tplvm_gplvm_fit(m, NULL, NULL, NULL, &rep);
  assert_true(res > 0);
  assert_int_equal(tplvm_gplvm_latent(m, x, Q), TPLVM_OK);
  e_gp = loo_1nn_errors(N, Q, x, label);
  printf("  oil (first %d points): 1-NN leave-one-out errors: PCA %d, GP-LVM %d (%s, %d"
         " iterations)\n", N, e_pca, e_gp, tplvm_result_string(res), rep.iterations);
  assert_true(e_gp <= e_pca + 2);
  tplvm_gplvm_destroy(m);
  free(y); free(lab);
}

/* ---- data far from unit scale ------------------------------------------------------------
   Y times a power of two fits bitwise like Y (the normalisation divides it out exactly); Y
   times 1e160 or 1e-150 like Y up to rounding; beyond 1e300 create refuses it. With dynamics
   the runtime built from the model steps to finite poses at the data's scale. */

/* A fitted GPDM on f * y (one sequence, 25 iterations), its latents into x, its predicted
   means at xs into mean, its runtime pose at xs[0] into pose. */
static void far_fit(const double *y0, double f, int scale, int n, int d, int q, double *x,
                    const double *xs, double *mean, double *pose) {
  double *y = dalloc((size_t)n * d), var[3];
  tplvm_gplvm_desc desc;
  tplvm_lbfgs_param prm;
  tplvm_gplvm *m = NULL;
  tplvm_runtime *rt = NULL;
  tplvm_runtime_state *st = NULL;
  void *mem;
  int i, len[1];
  tplvm_result res;
  for (i = 0; i < n * d; ++i) y[i] = f * y0[i];
  len[0] = n;
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = d; desc.q = q; desc.y = y; desc.scale_data = scale;
  desc.dynamics.n_sequences = 1;
  desc.dynamics.seq_length = len;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 25;
  res = tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL);
  assert_true(res >= 0);
  assert_int_equal(tplvm_gplvm_latent(m, x, (size_t)q), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(m, 3, xs, (size_t)q, mean, (size_t)d, var, 1), TPLVM_OK);
  for (i = 0; i < 3; ++i) assert_true(isfinite(var[i]) && var[i] > 0.0);
  assert_int_equal(tplvm_runtime_from_model(NULL, m, &rt), TPLVM_OK);
  mem = malloc(tplvm_runtime_state_size(rt));
  assert_int_equal(tplvm_runtime_state_init(rt, mem, tplvm_runtime_state_size(rt), &st), TPLVM_OK);
  assert_int_equal(tplvm_runtime_pose(rt, st, xs, pose), TPLVM_OK);
  for (i = 0; i < d; ++i) assert_true(isfinite(pose[i]));
  free(mem);
  tplvm_runtime_destroy(rt);
  tplvm_gplvm_destroy(m);
  free(y);
}

static void test_data_far_from_unit_scale(void **state) {
  enum { N = 24, D = 5, Q = 2 };
  static const double FACTORS[] = {0x1p500, 0x1p-500, 1e160, 1e-150, 1e295};
  test_rng r = {0xfa7ull};
  double t[N], y0[N * D], x0[N * Q], x[N * Q], xs[3 * Q], m0[3 * D], mf[3 * D], p0[D], pf[D];
  double top = 0.0, mu, ss;
  int i, j, fi, scale;
  (void)state;
  curve_data(&r, N, D, t, y0);
  for (j = 0; j < D; ++j) { /* largest channel std 0.75: in [1/2, 1), so 2^k Y scales by 2^k */
    for (mu = 0.0, i = 0; i < N; ++i) mu += y0[i * D + j] / N;
    for (ss = 0.0, i = 0; i < N; ++i) ss += (y0[i * D + j] - mu) * (y0[i * D + j] - mu) / N;
    top = sqrt(ss) > top ? sqrt(ss) : top;
  }
  for (i = 0; i < N * D; ++i) y0[i] *= 0.75 / top;
  for (scale = 0; scale <= 1; ++scale) {
    double spread = 0.0;
    far_fit(y0, 1.0, scale, N, D, Q, x0, x0, m0, p0);
    for (i = 0; i < N * Q; ++i) spread = fabs(x0[i]) > spread ? fabs(x0[i]) : spread;
    memcpy(xs, x0 + 5 * Q, sizeof xs);
    far_fit(y0, 1.0, scale, N, D, Q, x0, xs, m0, p0);
    for (fi = 0; fi < (int)(sizeof FACTORS / sizeof FACTORS[0]); ++fi) {
      const double f = FACTORS[fi];
      const int exact = frexp(f, &i) == 0.5;
      double dx = 0.0, dm = 0.0, dp = 0.0;
      far_fit(y0, f, scale, N, D, Q, x, xs, mf, pf);
      for (i = 0; i < N * Q; ++i) dx = fabs(x[i] - x0[i]) > dx ? fabs(x[i] - x0[i]) : dx;
      for (i = 0; i < 3 * D; ++i) dm = fabs(mf[i] / f - m0[i]) > dm ? fabs(mf[i] / f - m0[i]) : dm;
      for (i = 0; i < D; ++i) dp = fabs(pf[i] / f - p0[i]) > dp ? fabs(pf[i] / f - p0[i]) : dp;
      printf("  scale_data %d, Y x %.3g: latents differ by %.2g (of %.2g), means by %.2g, "
             "runtime pose by %.2g (in units of f)\n", scale, f, dx, spread, dm, dp);
      if (exact) {
        assert_true(dx == 0.0);
        assert_true(dm <= 1e-15 && dp <= 1e-15);
      } else {
        CHECK_LE(dx, 1e-6 * spread, "latents of f Y vs Y");
        CHECK_LE(dm, 1e-6, "means of f Y / f vs those of Y");
        CHECK_LE(dp, 1e-6, "runtime pose of f Y / f vs that of Y");
      }
    }
  }
  { /* the reproducer: n = 20, d = 3, q = 2, y = 1e160 sin(0.37 i); and |Y| > 1e300 */
    double yb[20 * 3], mean[3], v;
    tplvm_gplvm_desc desc;
    tplvm_gplvm *m = NULL;
    for (i = 0; i < 60; ++i) yb[i] = 1e160 * sin(0.37 * i);
    memset(&desc, 0, sizeof desc);
    desc.n = 20; desc.d = 3; desc.q = 2; desc.y = yb;
    assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
    assert_true(tplvm_gplvm_fit(m, NULL, NULL, NULL, NULL) >= 0);
    assert_int_equal(tplvm_gplvm_latent(m, x, 2), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(m, 1, x, 2, mean, 3, &v, 1), TPLVM_OK);
    for (j = 0; j < 3; ++j) CHECK_LE(fabs(mean[j] - yb[j]), 0.2 * 1e160, "reproducer's mean");
    tplvm_gplvm_destroy(m);
    yb[7] = 2e300;
    m = NULL;
    assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_ERR_DATA_RANGE);
    assert_null(m);
    yb[7] = -1e300; /* the bound itself is taken */
    assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
    tplvm_gplvm_destroy(m);
  }
}

int tplvm_test_gplvm(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_objective_reference),
    cmocka_unit_test(test_objective_options),
    cmocka_unit_test(test_centring_and_scaling),
    cmocka_unit_test(test_data_far_from_unit_scale),
    cmocka_unit_test(test_objective_wide),
    cmocka_unit_test(test_gradient_fd),
    cmocka_unit_test(test_packed_order),
    cmocka_unit_test(test_recovery),
    cmocka_unit_test(test_fit_and_predict),
    cmocka_unit_test(test_predict_reference),
    cmocka_unit_test(test_model_state),
    cmocka_unit_test(test_pca_init),
    cmocka_unit_test(test_pca_more_latent_dims_than_points),
    cmocka_unit_test(test_oil),
  };
  return cmocka_run_group_tests_name("gplvm", tests, NULL, NULL);
}
