/* Kernel layer: closed forms, cross/diag consistency, finite-difference gradients, the
   accuracy of the internal exp, and the builder's and validator's error codes. */
#include "ref.h"
#include <float.h>


/* max |a - b| / max(max |b|, floor) over n entries with strides */
static double max_rel(int rows, int cols, const double *a, size_t lda, const double *b,
                      size_t ldb) {
  double e = 0.0, m = 0.0;
  int i, j;
  for (i = 0; i < rows; ++i)
    for (j = 0; j < cols; ++j) {
      double d = fabs(a[(size_t)i * lda + j] - b[(size_t)i * ldb + j]);
      if (d != d) return HUGE_VAL;
      e = d > e ? d : e;
      m = fabs(b[(size_t)i * ldb + j]) > m ? fabs(b[(size_t)i * ldb + j]) : m;
    }
  return m > 0.0 ? e / m : e;
}

static void random_points(test_rng *r, int n, int q, double *x, size_t ldx) {
  int i, c;
  for (i = 0; i < n; ++i)
    for (c = 0; c < (int)ldx; ++c) x[(size_t)i * ldx + c] = c < q ? test_normal(r) : NAN;
}

static double sqdist(int q, const double *a, const double *b) {
  double s = 0.0;
  int c;
  for (c = 0; c < q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
  return s;
}

static double dotp(int q, const double *a, const double *b) {
  double s = 0.0;
  int c;
  for (c = 0; c < q; ++c) s += a[c] * b[c];
  return s;
}

/* ---- closed forms ------------------------------------------------------------------------ */

static void test_closed_rbf_white(void **state) {
  const double t1 = 1.7, t2 = 0.6, t3 = 25.0, x[2] = {0.3, -0.9};
  tplvm_kernel k, k2;
  double kmat[2 * 3], want[4];
  int a, b, root, i, j;
  (void)state;
  assert_int_equal(tplvm_kernel_init_rbf_white(&k, t1, t2, t3), TPLVM_OK);
  assert_int_equal(k.n_params, 3);
  assert_true(k.log_params[0] == log(t1));
  assert_true(k.log_params[1] == log(t2));
  assert_true(k.log_params[2] == log(t3));
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_OK);
  /* the same kernel built node by node */
  tplvm_kernel_init(&k2);
  assert_int_equal(tplvm_kernel_add_rbf(&k2, t1, t2, &a), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&k2, t3, &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&k2, a, b, &root), TPLVM_OK);
  assert_int_equal(a, 0);
  assert_int_equal(b, 1);
  assert_int_equal(root, 2);
  assert_int_equal(k2.n_nodes, 3);
  assert_memory_equal(k.log_params, k2.log_params, 3 * sizeof(double));
  want[0] = want[3] = t1 + 1.0 / t3;
  want[1] = want[2] = t1 * exp(-t2 * (x[0] - x[1]) * (x[0] - x[1]) / 2.0);
  kmat[2] = kmat[5] = -1.0; /* padding */
  assert_int_equal(tplvm_kernel_matrix(NULL, &k, 2, 1, x, 1, kmat, 3), TPLVM_OK);
  for (i = 0; i < 2; ++i)
    for (j = 0; j < 2; ++j)
      CHECK_LE(fabs(kmat[i * 3 + j] - want[i * 2 + j]) / want[i * 2 + j], 1e-14, "rbf+white");
  assert_true(kmat[2] == -1.0 && kmat[5] == -1.0);
}

/* the kernels of the closed-form test: 0 bias, 1 linear, 2 rbf*linear, 3 sum of all four */
static void build_closed(int which, tplvm_kernel *k, double *th) {
  int r, w, b, l, s1, s2;
  tplvm_kernel_init(k);
  th[0] = 1.4; th[1] = 0.9; th[2] = 40.0; th[3] = 0.35; th[4] = 0.6; /* rbf, white, bias, lin */
  switch (which) {
    case 0: assert_int_equal(tplvm_kernel_add_bias(k, th[3], NULL), TPLVM_OK); break;
    case 1: assert_int_equal(tplvm_kernel_add_linear(k, th[4], NULL), TPLVM_OK); break;
    case 2:
      assert_int_equal(tplvm_kernel_add_rbf(k, th[0], th[1], &r), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_linear(k, th[4], &l), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_product(k, r, l, NULL), TPLVM_OK);
      break;
    default:
      assert_int_equal(tplvm_kernel_add_rbf(k, th[0], th[1], &r), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_white(k, th[2], &w), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_bias(k, th[3], &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_linear(k, th[4], &l), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, r, w, &s1), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, b, l, &s2), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, s1, s2, NULL), TPLVM_OK);
      break;
  }
  assert_int_equal(tplvm_kernel_validate(k), TPLVM_OK);
}

static double closed_value(int which, const double *th, int q, const double *xi,
                           const double *xj, int same) {
  double rbf = th[0] * exp(-0.5 * th[1] * sqdist(q, xi, xj)), lin = th[4] * dotp(q, xi, xj);
  switch (which) {
    case 0: return th[3];
    case 1: return lin;
    case 2: return rbf * lin;
    default: return rbf + (same ? 1.0 / th[2] : 0.0) + th[3] + lin;
  }
}

static void test_closed_forms(void **state) {
  enum { N = 6, Q = 3, LDX = 4, LDK = 8 };
  test_rng r = {0x600dull};
  double x[N * LDX], kmat[N * LDK], want[N * N], th[5];
  int which, i, j;
  (void)state;
  random_points(&r, N, Q, x, LDX);
  for (which = 0; which < 4; ++which) {
    tplvm_kernel k;
    double scale = 0.0, err = 0.0;
    build_closed(which, &k, th);
    for (i = 0; i < N; ++i)
      for (j = 0; j < N; ++j) {
        want[i * N + j] = closed_value(which, th, Q, x + i * LDX, x + j * LDX, i == j);
        scale = fabs(want[i * N + j]) > scale ? fabs(want[i * N + j]) : scale;
      }
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, N, Q, x, LDX, kmat, LDK), TPLVM_OK);
    for (i = 0; i < N; ++i)
      for (j = 0; j < N; ++j) {
        double e = fabs(kmat[i * LDK + j] - want[i * N + j]);
        err = e > err ? e : err;
      }
    CHECK_LE(err / scale, 1e-14, which == 0 ? "bias" : which == 1 ? "linear" :
                                 which == 2 ? "rbf*linear" : "sum of four");
  }
}

static void test_cross_and_diag(void **state) {
  enum { N = 9, M = 5, Q = 2, LDX = 3, LDK = 11 };
  test_rng r = {0xc0ffeeull};
  double x[N * LDX], xs[M * LDX], kmat[N * LDK], cross[N * LDK], kc[N * M], want[N * M];
  double d0[N], d1[N], th[5];
  tplvm_kernel k;
  int i, j;
  (void)state;
  build_closed(3, &k, th);
  random_points(&r, N, Q, x, LDX);
  random_points(&r, M, Q, xs, LDX);
  xs[2 * LDX] = x[4 * LDX]; xs[2 * LDX + 1] = x[4 * LDX + 1]; /* a test point equal to x_4 */
  assert_int_equal(tplvm_kernel_matrix(NULL, &k, N, Q, x, LDX, kmat, LDK), TPLVM_OK);
  /* cross of X with itself = K(X,X) minus the white diagonal */
  assert_int_equal(tplvm_kernel_cross(NULL, &k, N, N, Q, x, LDX, x, LDX, cross, LDK), TPLVM_OK);
  for (i = 0; i < N; ++i) kmat[i * LDK + i] -= 1.0 / th[2];
  CHECK_LE(max_rel(N, N, cross, LDK, kmat, LDK), 1e-14, "cross(X,X) vs K - white");
  for (i = 0; i < N; ++i) kmat[i * LDK + i] += 1.0 / th[2];
  /* cross with other points vs the closed form: white contributes nothing, even at x_4 */
  assert_int_equal(tplvm_kernel_cross(NULL, &k, N, M, Q, x, LDX, xs, LDX, kc, M), TPLVM_OK);
  for (i = 0; i < N; ++i)
    for (j = 0; j < M; ++j) want[i * M + j] = closed_value(3, th, Q, x + i * LDX, xs + j * LDX, 0);
  CHECK_LE(max_rel(N, M, kc, M, want, M), 1e-14, "cross vs closed form");
  /* diag with and without white */
  assert_int_equal(tplvm_kernel_diag(&k, N, Q, x, LDX, 1, d1), TPLVM_OK);
  assert_int_equal(tplvm_kernel_diag(&k, N, Q, x, LDX, 0, d0), TPLVM_OK);
  for (i = 0; i < N; ++i) {
    CHECK_LE(fabs(d1[i] - kmat[i * LDK + i]) / kmat[i * LDK + i], 1e-15, "diag(white) vs K");
    CHECK_LE(fabs(d0[i] - cross[i * LDK + i]) / cross[i * LDK + i], 1e-15, "diag vs cross");
    CHECK_LE(fabs(d1[i] - d0[i] - 1.0 / th[2]) / d1[i], 1e-14, "white term in diag");
  }
}

/* ---- finite-difference gradients --------------------------------------------------------- */

#define NCONFIGS 14
static const char *CONFIG_NAMES[NCONFIGS] = {
  "rbf", "white", "bias", "linear", "rbf+linear", "rbf*linear",
  "rbf*linear+bias+white", "rbf*rbf", "(rbf+bias)*linear+white", "white*rbf",
  "white+rbf", "white*white+bias", "rbf*white", "(white+white)*rbf+linear"};

static void build_config(int which, tplvm_kernel *k) {
  int a, b, c, d, e;
  tplvm_kernel_init(k);
  switch (which) {
    case 0: assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, NULL), 0); break;
    case 1: assert_int_equal(tplvm_kernel_add_white(k, 20.0, NULL), 0); break;
    case 2: assert_int_equal(tplvm_kernel_add_bias(k, 0.6, NULL), 0); break;
    case 3: assert_int_equal(tplvm_kernel_add_linear(k, 0.45, NULL), 0); break;
    case 4:
    case 5:
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &a), 0);
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &b), 0);
      if (which == 4) assert_int_equal(tplvm_kernel_add_sum(k, a, b, NULL), 0);
      else assert_int_equal(tplvm_kernel_add_product(k, a, b, NULL), 0);
      break;
    case 6:
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &a), 0);
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &b), 0);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, &c), 0);
      assert_int_equal(tplvm_kernel_add_bias(k, 0.6, &d), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, c, d, &e), 0);
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &a), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, e, a, NULL), 0);
      break;
    case 7:
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &a), 0);
      assert_int_equal(tplvm_kernel_add_rbf(k, 0.7, 2.1, &b), 0);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, NULL), 0);
      break;
    case 8:
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &a), 0);
      assert_int_equal(tplvm_kernel_add_bias(k, 0.6, &b), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, a, b, &c), 0);
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &d), 0);
      assert_int_equal(tplvm_kernel_add_product(k, c, d, &e), 0);
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &a), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, e, a, NULL), 0);
      break;
    case 9:
    case 10:
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &a), 0);
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &b), 0);
      if (which == 9) assert_int_equal(tplvm_kernel_add_product(k, a, b, NULL), 0);
      else assert_int_equal(tplvm_kernel_add_sum(k, a, b, NULL), 0);
      break;
    case 11:
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &a), 0);
      assert_int_equal(tplvm_kernel_add_white(k, 4.0, &b), 0);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, &c), 0);
      assert_int_equal(tplvm_kernel_add_bias(k, 0.6, &d), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, c, d, NULL), 0);
      break;
    case 12:
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &a), 0);
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &b), 0);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, NULL), 0);
      break;
    default:
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &a), 0);
      assert_int_equal(tplvm_kernel_add_white(k, 4.0, &b), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, a, b, &c), 0);
      assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &d), 0);
      assert_int_equal(tplvm_kernel_add_product(k, c, d, &e), 0);
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &a), 0);
      assert_int_equal(tplvm_kernel_add_sum(k, e, a, NULL), 0);
      break;
  }
  assert_int_equal(tplvm_kernel_validate(k), TPLVM_OK);
}

/* kernels made of white terms: value only on the diagonal of K(X,X), never in the cross */
static void test_closed_white_compositions(void **state) {
  enum { N = 7, Q = 2, M = 4 };
  test_rng r = {0x3b3bull};
  double x[N * Q], kmat[N * N], kc[N * M], d0[N], d1[N];
  tplvm_kernel k;
  int cfg, i, j;
  (void)state;
  random_points(&r, N, Q, x, Q);
  for (cfg = 9; cfg < NCONFIGS; ++cfg) {
    build_config(cfg, &k);
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, N, Q, x, Q, kmat, N), TPLVM_OK);
    assert_int_equal(tplvm_kernel_cross(NULL, &k, N, M, Q, x, Q, x, Q, kc, M), TPLVM_OK);
    assert_int_equal(tplvm_kernel_diag(&k, N, Q, x, Q, 0, d0), TPLVM_OK);
    assert_int_equal(tplvm_kernel_diag(&k, N, Q, x, Q, 1, d1), TPLVM_OK);
    for (i = 0; i < N; ++i)
      for (j = 0; j < N; ++j) {
        const double *xi = x + i * Q, *xj = x + j * Q;
        double rbf = 1.3 * exp(-0.4 * sqdist(Q, xi, xj)), lin = 0.45 * dotp(Q, xi, xj);
        double w = i == j, want, cross;
        switch (cfg) {
          case 9: want = w / 20.0 * rbf; cross = 0.0; break;
          case 10: want = w / 20.0 + rbf; cross = rbf; break;
          case 11: want = w / 80.0 + 0.6; cross = 0.6; break;
          case 12: want = rbf * w / 20.0; cross = 0.0; break;
          default: want = (w / 20.0 + w / 4.0) * rbf + lin; cross = lin; break;
        }
        CHECK_LE(fabs(kmat[i * N + j] - want), 1e-14 * (fabs(want) + 1.0), CONFIG_NAMES[cfg]);
        if (j < M) CHECK_LE(fabs(kc[i * M + j] - cross), 1e-14 * (fabs(cross) + 1.0),
                            CONFIG_NAMES[cfg]);
        if (i == j) {
          CHECK_LE(fabs(d1[i] - want), 1e-14 * (fabs(want) + 1.0), CONFIG_NAMES[cfg]);
          CHECK_LE(fabs(d0[i] - (cfg == 9 || cfg == 12 ? 0.0 : cfg == 11 ? 0.6 :
                                 cfg == 10 ? rbf : lin)), 1e-14 * (fabs(want) + 1.0),
                   CONFIG_NAMES[cfg]);
        }
      }
  }
}

/* f = sum_ij G_ij K_ij, K from tplvm_kernel_matrix */
static double contract(const tplvm_kernel *k, int n, int q, const double *x, const double *g,
                       double *kbuf) {
  double s = 0.0;
  int i;
  assert_int_equal(tplvm_kernel_matrix(NULL, k, n, q, x, (size_t)q, kbuf, (size_t)n), TPLVM_OK);
  for (i = 0; i < n * n; ++i) s += g[i] * kbuf[i];
  return s;
}

/* fourth-order central difference of contract() in one variable v (x entry or log param) */
static double fd_one(tplvm_kernel *k, int n, int q, double *x, const double *g, double *kbuf,
                     double *v) {
  double v0 = *v, h = 1e-3 * (fabs(v0) > 1.0 ? fabs(v0) : 1.0), f[4];
  static const double OFF[4] = {1.0, -1.0, 2.0, -2.0};
  int t;
  for (t = 0; t < 4; ++t) {
    *v = v0 + OFF[t] * h;
    f[t] = contract(k, n, q, x, g, kbuf);
  }
  *v = v0;
  return (8.0 * (f[0] - f[1]) - (f[2] - f[3])) / (12.0 * h);
}

static double normwise(int len, const double *a, const double *fd) {
  double e = 0.0, m = 0.0;
  int i;
  for (i = 0; i < len; ++i) {
    double d = fabs(a[i] - fd[i]);
    if (d != d) return HUGE_VAL;
    e = d > e ? d : e;
    m = fabs(a[i]) > m ? fabs(a[i]) : m;
  }
  return m > 0.0 ? e / m : e;
}

static void test_gradient_fd(void **state) {
  static const int NS[] = {7, 13, 30};
  int cfg, qi, ni;
  (void)state;
  for (cfg = 0; cfg < NCONFIGS; ++cfg)
    for (qi = 1; qi <= 3; ++qi)
      for (ni = 0; ni < 3; ++ni) {
        int n = NS[ni], q = qi, i, p;
        size_t lddx = (size_t)q + 2;
        test_rng r = {0x9e3779b97f4a7c15ull ^ (uint64_t)(cfg * 100 + q * 10 + ni)};
        tplvm_kernel k;
        double *x = (double *)malloc((size_t)n * q * sizeof(double));
        double *g = (double *)malloc((size_t)n * n * sizeof(double));
        double *kbuf = (double *)malloc((size_t)n * n * sizeof(double));
        double *dx = (double *)malloc((size_t)n * lddx * sizeof(double));
        double *dx2 = (double *)malloc((size_t)n * q * sizeof(double));
        double *fdx = (double *)malloc((size_t)n * q * sizeof(double));
        double dth[TPLVM_KERNEL_MAX_PARAMS], dth2[TPLVM_KERNEL_MAX_PARAMS];
        double fdth[TPLVM_KERNEL_MAX_PARAMS];
        char where[96];
        assert_true(x && g && kbuf && dx && dx2 && fdx);
        build_config(cfg, &k);
        sprintf(where, "%s q=%d n=%d", CONFIG_NAMES[cfg], q, n);
        random_points(&r, n, q, x, (size_t)q);
        for (i = 0; i < n * n; ++i) g[i] = test_normal(&r); /* not symmetric */
        for (i = 0; i < n * (int)lddx; ++i) dx[i] = 1e30;      /* overwritten, not accumulated */
        for (i = 0; i < TPLVM_KERNEL_MAX_PARAMS; ++i) dth[i] = dth2[i] = 1e30;
        assert_int_equal(tplvm_kernel_gradient(NULL, &k, n, q, x, (size_t)q, g, (size_t)n, dx,
                                               lddx, dth), TPLVM_OK);
        for (i = 0; i < n; ++i)
          for (p = 0; p < q; ++p) {
            dx2[i * q + p] = dx[(size_t)i * lddx + p];
            fdx[i * q + p] = fd_one(&k, n, q, x, g, kbuf, &x[i * q + p]);
          }
        for (i = 0; i < n; ++i)
          for (p = q; p < (int)lddx; ++p) assert_true(dx[(size_t)i * lddx + p] == 1e30);
        for (p = 0; p < k.n_params; ++p) fdth[p] = fd_one(&k, n, q, x, g, kbuf, &k.log_params[p]);
        for (p = k.n_params; p < TPLVM_KERNEL_MAX_PARAMS; ++p) assert_true(dth[p] == 1e30);
        CHECK_LE(normwise(n * q, dx2, fdx), 1e-6, where);
        CHECK_LE(normwise(k.n_params, dth, fdth), 1e-6, where);
        /* the optional outputs give the same numbers alone */
        assert_int_equal(tplvm_kernel_gradient(NULL, &k, n, q, x, (size_t)q, g, (size_t)n, NULL,
                                               0, dth2), TPLVM_OK);
        assert_memory_equal(dth, dth2, (size_t)k.n_params * sizeof(double));
        for (i = 0; i < n * q; ++i) fdx[i] = 1e30;
        assert_int_equal(tplvm_kernel_gradient(NULL, &k, n, q, x, (size_t)q, g, (size_t)n, fdx,
                                               (size_t)q, NULL), TPLVM_OK);
        assert_memory_equal(dx2, fdx, (size_t)n * q * sizeof(double));
        free(x); free(g); free(kbuf); free(dx); free(dx2); free(fdx);
      }
}

/* ---- the RBF + WHITE fast path against the general evaluator ----------------------------- */

/* RBF + WHITE has its own loops (kernel matrix, gradient contraction, and the objective's
   symmetric contraction, vectorised for q <= 4). (RBF * BIAS(1)) + WHITE is the same function
   through the general node evaluator: matrices, contractions and GP-LVM gradients agree. */
static void build_rbfw(int general, tplvm_kernel *k) {
  int r, b, w, pr;
  tplvm_kernel_init(k);
  assert_int_equal(tplvm_kernel_add_rbf(k, 1.3, 0.8, &r), TPLVM_OK);
  if (general) {
    assert_int_equal(tplvm_kernel_add_bias(k, 1.0, &b), TPLVM_OK);
    assert_int_equal(tplvm_kernel_add_product(k, r, b, &pr), TPLVM_OK);
    r = pr;
  }
  assert_int_equal(tplvm_kernel_add_white(k, 30.0, &w), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, r, w, NULL), TPLVM_OK);
}

static void test_rbf_white_fast_path(void **state) {
  static const int NS[] = {5, 37, 300}, QS[] = {1, 2, 3, 4, 6};
  /* parameter maps: fast (ln t1, ln t2, ln t3) -> general (ln t1, ln t2, ln b, ln t3) */
  static const int MAP[3] = {0, 1, 3};
  tplvm_kernel kf, kg;
  double worst_k = 0.0, worst_g = 0.0, worst_obj = 0.0;
  int ni, qi, i, c;
  (void)state;
  build_rbfw(0, &kf);
  build_rbfw(1, &kg);
  for (ni = 0; ni < 3; ++ni)
    for (qi = 0; qi < 5; ++qi) {
      int n = NS[ni], q = QS[qi], d = q + 2;
      test_rng r = {0x5eedull + (uint64_t)(n * 10 + q)};
      double *x = (double *)malloc(sizeof(double) * n * q), *g = (double *)malloc(sizeof(double) * n * n);
      double *k1 = (double *)malloc(sizeof(double) * n * n), *k2 = (double *)malloc(sizeof(double) * n * n);
      double *dx1 = (double *)malloc(sizeof(double) * n * q), *dx2 = (double *)malloc(sizeof(double) * n * q);
      double *y = (double *)malloc(sizeof(double) * n * d), dt1[4], dt2[4], e;
      assert_true(x && g && k1 && k2 && dx1 && dx2 && y);
      random_points(&r, n, q, x, (size_t)q);
      for (i = 0; i < n * n; ++i) g[i] = test_normal(&r);
      assert_int_equal(tplvm_kernel_matrix(NULL, &kf, n, q, x, (size_t)q, k1, (size_t)n), TPLVM_OK);
      assert_int_equal(tplvm_kernel_matrix(NULL, &kg, n, q, x, (size_t)q, k2, (size_t)n), TPLVM_OK);
      e = max_rel(n, n, k1, (size_t)n, k2, (size_t)n);
      if (e > worst_k) worst_k = e;
      assert_int_equal(tplvm_kernel_gradient(NULL, &kf, n, q, x, (size_t)q, g, (size_t)n, dx1,
                                             (size_t)q, dt1), TPLVM_OK);
      assert_int_equal(tplvm_kernel_gradient(NULL, &kg, n, q, x, (size_t)q, g, (size_t)n, dx2,
                                             (size_t)q, dt2), TPLVM_OK);
      e = max_rel(n, q, dx1, (size_t)q, dx2, (size_t)q);
      for (c = 0; c < 3; ++c) {
        double ec = fabs(dt1[c] - dt2[MAP[c]]) / (fabs(dt2[MAP[c]]) + 1e-300);
        if (ec > e) e = ec;
      }
      if (e > worst_g) worst_g = e;
      { /* the objective: its lower-triangle contraction */
        tplvm_gplvm_desc desc;
        tplvm_gplvm *m1, *m2;
        int np1, np2;
        double *p1, *p2, *gr1, *gr2, f1, f2;
        for (i = 0; i < n * d; ++i) y[i] = test_normal(&r);
        memset(&desc, 0, sizeof desc);
        desc.n = n; desc.d = d; desc.q = q; desc.y = y; desc.x_init = x; desc.kernel = &kf;
        assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m1), TPLVM_OK);
        desc.kernel = &kg;
        assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m2), TPLVM_OK);
        np1 = tplvm_gplvm_num_params(m1);
        np2 = tplvm_gplvm_num_params(m2);
        assert_int_equal(np2, np1 + 1);
        p1 = (double *)malloc(sizeof(double) * np1); gr1 = (double *)malloc(sizeof(double) * np1);
        p2 = (double *)malloc(sizeof(double) * np2); gr2 = (double *)malloc(sizeof(double) * np2);
        assert_true(p1 && p2 && gr1 && gr2);
        assert_int_equal(tplvm_gplvm_get_params(m1, p1), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_get_params(m2, p2), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(m1, p1, &f1, gr1), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(m2, p2, &f2, gr2), TPLVM_OK);
        e = fabs(f1 - f2) / fabs(f2);
        e = e > max_rel(1, n * q, gr1, 1, gr2, 1) ? e : max_rel(1, n * q, gr1, 1, gr2, 1);
        for (c = 0; c < 3; ++c) {
          double ec = fabs(gr1[n * q + c] - gr2[n * q + MAP[c]]) / (fabs(gr2[n * q + MAP[c]]) + 1e-300);
          if (ec > e) e = ec;
        }
        if (e > worst_obj) worst_obj = e;
        if (!(e <= 1e-10)) fail_msg("objective n=%d q=%d: fast vs general %.3g", n, q, e);
        tplvm_gplvm_destroy(m1);
        tplvm_gplvm_destroy(m2);
        free(p1); free(p2); free(gr1); free(gr2);
      }
      free(x); free(g); free(k1); free(k2); free(dx1); free(dx2); free(y);
    }
  printf("  RBF + WHITE fast path vs general evaluator (n 5-300, q 1-6): matrix %.1e, contraction"
         " %.1e, GP-LVM value and gradient %.1e (relative)\n", worst_k, worst_g, worst_obj);
  CHECK_LE(worst_k, 1e-14, "kernel matrix");
  CHECK_LE(worst_g, 1e-11, "gradient contraction");
}

/* ---- internal exp ------------------------------------------------------------------------ */

static void test_exp_accuracy(void **state) {
  int m = test_quick() ? 400 : 1500, n = m + 1, i, bad = 0;
  tplvm_kernel k;
  double *x = (double *)malloc((size_t)n * sizeof(double));
  double *kmat = (double *)malloc((size_t)n * n * sizeof(double));
  double *cr = (double *)malloc((size_t)n * sizeof(double)), worst = 0.0, zero = 0.0;
  test_rng r = {0xe4e4ull};
  (void)state;
  assert_true(x && kmat && cr);
  /* theta1 = theta2 = 1 so that ln theta = 0 and the exponent is exactly -(x_i - 0)^2 / 2;
     half of the exponents on a uniform grid of [-700, 0], half random in it */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 1.0, NULL), TPLVM_OK);
  x[0] = 0.0;
  for (i = 1; i < n; ++i) {
    double e = (i & 1) ? 700.0 * (double)(i - 1) / (double)(m - 1) : 700.0 * test_uniform(&r);
    x[i] = sqrt(2.0 * e);
  }
  assert_int_equal(tplvm_kernel_matrix(NULL, &k, n, 1, x, 1, kmat, (size_t)n), TPLVM_OK);
  assert_int_equal(tplvm_kernel_cross(NULL, &k, 1, n, 1, &zero, 1, x, 1, cr, (size_t)n),
                   TPLVM_OK);
  for (i = 0; i < n; ++i) {
    double want = exp(-0.5 * (x[i] * x[i]));
    double e1 = fabs(kmat[(size_t)i * n] - want) / want;
    double e2 = fabs(cr[i] - want) / want;
    double e = e1 > e2 ? e1 : e2;
    if (!(e <= 1e-14)) {
      if (bad++ < 5) print_error("exp(%.17g): kernel %.17g / %.17g, libm %.17g\n",
                                 -0.5 * x[i] * x[i], kmat[(size_t)i * n], cr[i], want);
    }
    worst = e > worst ? e : worst;
  }
  assert_true(kmat[0] == 1.0);
  printf("  exp: worst relative error %.3g over %d exponents in [-700, 0]\n", worst, n);
  assert_int_equal(bad, 0);
  free(x); free(kmat); free(cr);
}

/* ---- builder and validator errors -------------------------------------------------------- */

static void test_builder_errors(void **state) {
  static const double BAD[] = {0.0, -1.0, -0.0, NAN, INFINITY, -INFINITY};
  tplvm_kernel k, keep;
  int i, a, b, c, node;
  (void)state;
  /* node capacity: 16 leaves fit, the 17th does not */
  tplvm_kernel_init(&k);
  for (i = 0; i < TPLVM_KERNEL_MAX_NODES; ++i)
    assert_int_equal(tplvm_kernel_add_bias(&k, 1.0 + i, NULL), TPLVM_OK);
  keep = k;
  node = -7;
  assert_int_equal(tplvm_kernel_add_bias(&k, 1.0, &node), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(tplvm_kernel_add_sum(&k, 0, 1, &node), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(tplvm_kernel_add_white(&k, 1.0, &node), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(node, -7);
  assert_memory_equal(&k, &keep, sizeof k);
  /* 8 leaves + 7 sums = 15 nodes, one more leaf makes 16: no room left for the last sum */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_bias(&k, 1.0, &a), TPLVM_OK);
  for (i = 0; i < 7; ++i) {
    assert_int_equal(tplvm_kernel_add_linear(&k, 1.0, &b), TPLVM_OK);
    assert_int_equal(tplvm_kernel_add_sum(&k, a, b, &a), TPLVM_OK);
  }
  assert_int_equal(k.n_nodes, 15);
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&k, 1.0, &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&k, a, b, NULL), TPLVM_ERR_KERNEL_FULL);
  /* parameter capacity: 8 RBFs use all 16 parameters */
  tplvm_kernel_init(&k);
  for (i = 0; i < TPLVM_KERNEL_MAX_PARAMS / 2; ++i)
    assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 1.0, NULL), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_bias(&k, 1.0, NULL), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 1.0, NULL), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(tplvm_kernel_add_sum(&k, 0, 1, NULL), TPLVM_OK); /* no parameter needed */
  /* hyperparameters must be positive and finite, kernel untouched otherwise */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf(&k, 2.0, 3.0, NULL), TPLVM_OK);
  keep = k;
  for (i = 0; i < (int)(sizeof BAD / sizeof BAD[0]); ++i) {
    node = -7;
    assert_int_equal(tplvm_kernel_add_rbf(&k, BAD[i], 1.0, &node), TPLVM_ERR_INVALID_HYPERPARAMETER);
    assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, BAD[i], &node), TPLVM_ERR_INVALID_HYPERPARAMETER);
    assert_int_equal(tplvm_kernel_add_white(&k, BAD[i], &node), TPLVM_ERR_INVALID_HYPERPARAMETER);
    assert_int_equal(tplvm_kernel_add_bias(&k, BAD[i], &node), TPLVM_ERR_INVALID_HYPERPARAMETER);
    assert_int_equal(tplvm_kernel_add_linear(&k, BAD[i], &node), TPLVM_ERR_INVALID_HYPERPARAMETER);
    assert_int_equal(node, -7);
    assert_memory_equal(&k, &keep, sizeof k);
    {
      tplvm_kernel k3 = keep;
      assert_int_equal(tplvm_kernel_init_rbf_white(&k3, 1.0, 1.0, BAD[i]),
                       TPLVM_ERR_INVALID_HYPERPARAMETER);
      assert_int_equal(tplvm_kernel_init_rbf_white(&k3, BAD[i], 1.0, 1.0),
                       TPLVM_ERR_INVALID_HYPERPARAMETER);
      assert_memory_equal(&k3, &keep, sizeof k3);
    }
  }
  /* structure: self-sum, out-of-range children, a child used twice */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf(&k, 1.0, 1.0, &a), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&k, 1.0, &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_bias(&k, 1.0, &c), TPLVM_OK);
  keep = k;
  assert_int_equal(tplvm_kernel_add_sum(&k, a, a, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_product(&k, b, b, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_sum(&k, a, 3, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_sum(&k, -1, a, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_product(&k, 99, a, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_memory_equal(&k, &keep, sizeof k);
  assert_int_equal(tplvm_kernel_add_sum(&k, a, b, &node), TPLVM_OK);
  keep = k;
  assert_int_equal(tplvm_kernel_add_sum(&k, a, c, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_product(&k, c, b, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_memory_equal(&k, &keep, sizeof k);
  /* two roots (c is unused) is not a valid kernel; joining them is */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_product(&k, node, c, NULL), TPLVM_OK);
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_OK);
  /* NULL */
  assert_int_equal(tplvm_kernel_add_bias(NULL, 1.0, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_kernel_validate(NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_kernel_init_rbf_white(NULL, 1.0, 1.0, 1.0), TPLVM_ERR_NULL_ARGUMENT);
}

static void test_validate_errors(void **state) {
  tplvm_kernel good, k;
  double x[6] = {0.1, 0.2, 0.3, 0.4, 0.5, 0.6}, kmat[9], g[9] = {0}, dx[3], dth[3], d[3];
  int i;
  (void)state;
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL); /* empty */
  assert_int_equal(tplvm_kernel_init_rbf_white(&good, 1.0, 2.0, 3.0), TPLVM_OK);
  assert_int_equal(tplvm_kernel_validate(&good), TPLVM_OK);
  k = good; k.node[1].type = (tplvm_kernel_type)TPLVM_KERNEL_TYPE_COUNT;
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.node[0].type = (tplvm_kernel_type)-1;
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.node[1].type = TPLVM_KERNEL_SUM; /* a leaf turned binary */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.node[2].type = TPLVM_KERNEL_BIAS; /* the root turned leaf */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.node[2].a = 2; /* child not earlier */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.node[2].b = 0; /* self-sum */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.node[1].param = 1; /* parameters overlap */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.n_params = 4;
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.n_nodes = TPLVM_KERNEL_MAX_NODES + 1;
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.n_nodes = 2; /* two roots */
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_INVALID_KERNEL);
  k = good; k.log_params[1] = NAN;
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_NOT_FINITE);
  k = good; k.log_params[2] = INFINITY;
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_ERR_NOT_FINITE);
  /* evaluation entry points refuse an invalid kernel and leave outputs alone */
  k = good; k.node[2].type = (tplvm_kernel_type)77;
  for (i = 0; i < 9; ++i) kmat[i] = -3.0;
  dx[0] = dth[0] = d[0] = -3.0;
  assert_int_equal(tplvm_kernel_matrix(NULL, &k, 3, 2, x, 2, kmat, 3), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_cross(NULL, &k, 3, 3, 2, x, 2, x, 2, kmat, 3),
                   TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_gradient(NULL, &k, 3, 2, x, 2, g, 3, dx, 2, dth),
                   TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_diag(&k, 3, 2, x, 2, 1, d), TPLVM_ERR_INVALID_KERNEL);
  for (i = 0; i < 9; ++i) assert_true(kmat[i] == -3.0);
  assert_true(dx[0] == -3.0 && dth[0] == -3.0 && d[0] == -3.0);
  /* point and G checks */
  x[3] = NAN;
  assert_int_equal(tplvm_kernel_matrix(NULL, &good, 3, 2, x, 2, kmat, 3), TPLVM_ERR_NOT_FINITE);
  x[3] = 0.4;
  assert_int_equal(tplvm_kernel_matrix(NULL, &good, 3, 2, x, 1, kmat, 3), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_kernel_matrix(NULL, &good, 3, 2, x, 2, kmat, 2), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_kernel_matrix(NULL, &good, 0, 2, x, 2, kmat, 3), TPLVM_ERR_INVALID_SIZE);
  g[4] = INFINITY;
  assert_int_equal(tplvm_kernel_gradient(NULL, &good, 3, 2, x, 2, g, 3, dx, 2, dth),
                   TPLVM_ERR_NOT_FINITE);
  for (i = 0; i < 9; ++i) assert_true(kmat[i] == -3.0);
}

/* what the builder accepts must validate: positive finite values whose logarithm the
   validator refuses (|ln v| >= 700) should be refused by the builder already */
static void test_builder_validate_agree(void **state) {
  static const double EDGE[] = {1e-310, 1e-305, 1e-300, 1e300, 1e305, DBL_MAX};
  int i, t;
  (void)state;
  for (i = 0; i < (int)(sizeof EDGE / sizeof EDGE[0]); ++i)
    for (t = 0; t < 4; ++t) {
      tplvm_kernel k;
      tplvm_result add, val;
      tplvm_kernel_init(&k);
      switch (t) {
        case 0: add = tplvm_kernel_add_rbf(&k, EDGE[i], 1.0, NULL); break;
        case 1: add = tplvm_kernel_add_white(&k, EDGE[i], NULL); break;
        case 2: add = tplvm_kernel_add_bias(&k, EDGE[i], NULL); break;
        default: add = tplvm_kernel_add_linear(&k, EDGE[i], NULL); break;
      }
      val = add == TPLVM_OK ? tplvm_kernel_validate(&k) : TPLVM_OK;
      if (add != TPLVM_OK) assert_int_equal(add, TPLVM_ERR_INVALID_HYPERPARAMETER);
      if (val != TPLVM_OK) {
        print_error("leaf %d with value %g: the builder accepts it, validate says %s\n", t,
                    EDGE[i], tplvm_result_string(val));
        fail();
      }
    }
}

int tplvm_test_kernels(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_closed_rbf_white),
    cmocka_unit_test(test_closed_forms),
    cmocka_unit_test(test_cross_and_diag),
    cmocka_unit_test(test_closed_white_compositions),
    cmocka_unit_test(test_gradient_fd),
    cmocka_unit_test(test_rbf_white_fast_path),
    cmocka_unit_test(test_exp_accuracy),
    cmocka_unit_test(test_builder_errors),
    cmocka_unit_test(test_validate_errors),
    cmocka_unit_test(test_builder_validate_agree),
  };
  return cmocka_run_group_tests_name("kernels", tests, NULL, NULL);
}
