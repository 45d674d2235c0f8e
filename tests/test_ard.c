/* The ARD RBF kernel leaf (TPLVM_KERNEL_RBF_ARD): kernel matrix, cross and diagonal, alone and
   in sums and products, against the header's definition (tests/ref.h); equal widths against
   RBF; finite-difference kernel gradients; GPy's and GPmat's conventions; model objectives
   against an independent computation and their finite-difference gradients (GP-LVM, GPDM,
   sparse, inference); prediction; relevance determination in a fit; the error codes; model
   and runtime files, a runtime file whose ARD dimensions differ from its latent points, and
   the summary. */
#include "ref.h"
#include <float.h>

/* max |a - b| / max(max |b|, tiny) over rows x cols with strides */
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
/* max_i |a_i - b_i| / |b_i| (b_i != 0) */
static double max_entry_rel(int rows, int cols, const double *a, size_t lda, const double *b,
                            size_t ldb) {
  double e = 0.0;
  int i, j;
  for (i = 0; i < rows; ++i)
    for (j = 0; j < cols; ++j) {
      double bv = b[(size_t)i * ldb + j], d = fabs(a[(size_t)i * lda + j] - bv) / fabs(bv);
      if (d != d) return HUGE_VAL;
      e = d > e ? d : e;
    }
  return e;
}
static double relerr(double a, double b) {
  double d = fabs(a - b), s = fabs(b) > 1.0 ? fabs(b) : 1.0;
  return d != d ? HUGE_VAL : d / s;
}

/* n points of q coordinates, row stride ldx; the padding past q is NaN (must not be read) */
static void random_points(test_rng *r, int n, int q, double *x, size_t ldx, double spread) {
  int i, c;
  for (i = 0; i < n; ++i)
    for (c = 0; c < (int)ldx; ++c) x[(size_t)i * ldx + c] = c < q ? spread * test_normal(r) : NAN;
}

/* distinct inverse widths: w_c = 0.4 * 1.7^c */
static void ard_widths(int q, double *w) {
  int c;
  for (c = 0; c < q; ++c) w[c] = 0.4 * pow(1.7, c);
}

/* ---- the kernels under test --------------------------------------------------------------- */

#define NCONFIGS 8
static const char *CONFIG_NAMES[NCONFIGS] = {
  "ARD", "ARD+WHITE", "ARD*LINEAR+RBF", "ARD+BIAS", "(RBF*ARD+LINEAR)+WHITE",
  "WHITE*ARD+BIAS", "LINEAR+ARD", "(BIAS+WHITE)*ARD"};

static void build_config(int which, int q, tplvm_kernel *k) {
  double w[TPLVM_KERNEL_MAX_PARAMS];
  int a, b, c, d;
  ard_widths(q, w);
  tplvm_kernel_init(k);
  switch (which) {
    case 0: assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, NULL), TPLVM_OK); break;
    case 1:
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, a, b, NULL), TPLVM_OK);
      break;
    case 2:
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, &c), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_rbf(k, 0.7, 1.9, &d), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, c, d, NULL), TPLVM_OK);
      break;
    case 3:
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_bias(k, 0.6, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, a, b, NULL), TPLVM_OK);
      break;
    case 4:
      assert_int_equal(tplvm_kernel_add_rbf(k, 0.7, 1.9, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, &c), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &d), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, c, d, &c), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &d), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, c, d, NULL), TPLVM_OK);
      break;
    case 5:
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_product(k, a, b, &c), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_bias(k, 0.6, &d), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, c, d, NULL), TPLVM_OK);
      break;
    case 6: /* the ARD leaf's parameters do not start at 0 */
      assert_int_equal(tplvm_kernel_add_linear(k, 0.45, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, a, b, NULL), TPLVM_OK);
      break;
    default:
      assert_int_equal(tplvm_kernel_add_bias(k, 0.6, &a), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_white(k, 20.0, &b), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_sum(k, a, b, &c), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.3, q, w, &d), TPLVM_OK);
      assert_int_equal(tplvm_kernel_add_product(k, c, d, NULL), TPLVM_OK);
      break;
  }
  assert_int_equal(tplvm_kernel_validate(k), TPLVM_OK);
}

/* ---- a. values against the definition ----------------------------------------------------- */

static void test_ard_values(void **state) {
  static const int QS[] = {1, 2, 3, 5};
  enum { N = 9, M = 5, LDK = N + 2 };
  double worst_k = 0.0, worst_c = 0.0, worst_d = 0.0, worst_entry = 0.0;
  int qi, cfg, i, j, count = 0;
  (void)state;
  for (qi = 0; qi < 4; ++qi)
    for (cfg = 0; cfg < NCONFIGS; ++cfg) {
      int q = QS[qi];
      size_t ldx = (size_t)q + 1;
      test_rng r = {0xa5d0ull + (uint64_t)(qi * 16 + cfg)};
      tplvm_kernel k;
      double x[N * 6], xs[M * 6], kmat[N * LDK], want[N * N], kc[N * M], wantc[N * M];
      double d0[N], d1[N], w0[N], w1[N], e;
      char where[80];
      build_config(cfg, q, &k);
      snprintf(where, sizeof where, "%s q=%d", CONFIG_NAMES[cfg], q);
      random_points(&r, N, q, x, ldx, 1.0);
      random_points(&r, M, q, xs, ldx, 1.0);
      for (j = 0; j < q; ++j) xs[2 * ldx + j] = x[4 * ldx + j]; /* a test point equal to x_4 */
      for (i = 0; i < N * LDK; ++i) kmat[i] = -7.0;
      assert_int_equal(tplvm_kernel_matrix(NULL, &k, N, q, x, ldx, kmat, LDK), TPLVM_OK);
      assert_int_equal(tplvm_kernel_cross(NULL, &k, N, M, q, x, ldx, xs, ldx, kc, M), TPLVM_OK);
      assert_int_equal(tplvm_kernel_diag(&k, N, q, x, ldx, 0, d0), TPLVM_OK);
      assert_int_equal(tplvm_kernel_diag(&k, N, q, x, ldx, 1, d1), TPLVM_OK);
      for (i = 0; i < N; ++i) {
        for (j = 0; j < N; ++j) want[i * N + j] = ref_k(&k, q, x + i * ldx, x + j * ldx, i == j);
        for (j = 0; j < M; ++j) wantc[i * M + j] = ref_k(&k, q, x + i * ldx, xs + j * ldx, 0);
        w0[i] = ref_k(&k, q, x + i * ldx, x + i * ldx, 0);
        w1[i] = ref_k(&k, q, x + i * ldx, x + i * ldx, 1);
        assert_true(kmat[i * LDK + N] == -7.0 && kmat[i * LDK + N + 1] == -7.0); /* padding */
      }
      if ((e = max_rel(N, N, kmat, LDK, want, N)) > worst_k) worst_k = e;
      CHECK_LE(e, 1e-14, where);
      if ((e = max_rel(N, M, kc, M, wantc, M)) > worst_c) worst_c = e;
      CHECK_LE(e, 1e-14, where);
      if ((e = max_rel(1, N, d0, 1, w0, 1)) > worst_d) worst_d = e;
      CHECK_LE(e, 1e-14, where);
      if ((e = max_rel(1, N, d1, 1, w1, 1)) > worst_d) worst_d = e;
      CHECK_LE(e, 1e-14, where);
      if (cfg <= 1) { /* all entries positive: entry by entry, the small ones too */
        if ((e = max_entry_rel(N, N, kmat, LDK, want, N)) > worst_entry) worst_entry = e;
        CHECK_LE(e, 1e-14, where);
        if ((e = max_entry_rel(N, M, kc, M, wantc, M)) > worst_entry) worst_entry = e;
        CHECK_LE(e, 1e-14, where);
      }
      count++;
    }
  printf("  RBF_ARD values vs the definition, %d kernels x q in {1,2,3,5}: matrix %.2g, cross"
         " %.2g, diag %.2g (normwise relative); ARD and ARD+WHITE entry by entry %.2g\n",
         NCONFIGS, worst_k, worst_c, worst_d, worst_entry);
  assert_int_equal(count, 4 * NCONFIGS);
}

/* ARD with every inverse width w is RBF with inverse width w. The two sum the squared
   distances in different orders (w_c e_c^2 term by term, against w times the sum), so an
   entry may differ by the rounding of its exponent: |Delta k| / k <= a few ulps times
   (1 + |exponent|), below 1e-15 here where the exponents stay near 1 in magnitude; both are
   checked (at most 4 ulps times 1 + |exponent|, and 1e-15). */
static void test_ard_equal_widths(void **state) {
  static const int QS[] = {1, 2, 3, 4, 5, 7};
  enum { N = 24, M = 6 };
  double worst = 0.0, worst_scaled = 0.0;
  long equal = 0, total = 0;
  int qi, white, i;
  (void)state;
  for (qi = 0; qi < 6; ++qi)
    for (white = 0; white < 2; ++white) {
      int q = QS[qi];
      test_rng r = {0xe9a1ull + (uint64_t)qi};
      double w[TPLVM_KERNEL_MAX_PARAMS], x[N * 7], xs[M * 7], ka[N * N], kb[N * N];
      double ca[N * M], cb[N * M], da[N], db[N], e;
      tplvm_kernel kard, krbf;
      int a, b;
      for (i = 0; i < q; ++i) w[i] = 0.85;
      tplvm_kernel_init(&kard);
      assert_int_equal(tplvm_kernel_add_rbf_ard(&kard, 1.6, q, w, &a), TPLVM_OK);
      if (white) {
        /* RBF + WHITE goes through the library's own loops, ARD + WHITE the general one */
        assert_int_equal(tplvm_kernel_add_white(&kard, 30.0, &b), TPLVM_OK);
        assert_int_equal(tplvm_kernel_add_sum(&kard, a, b, NULL), TPLVM_OK);
        assert_int_equal(tplvm_kernel_init_rbf_white(&krbf, 1.6, 0.85, 30.0), TPLVM_OK);
      } else {
        tplvm_kernel_init(&krbf);
        assert_int_equal(tplvm_kernel_add_rbf(&krbf, 1.6, 0.85, NULL), TPLVM_OK);
      }
      random_points(&r, N, q, x, (size_t)q, 0.6 / sqrt((double)q));
      random_points(&r, M, q, xs, (size_t)q, 0.6 / sqrt((double)q));
      assert_int_equal(tplvm_kernel_matrix(NULL, &kard, N, q, x, q, ka, N), TPLVM_OK);
      assert_int_equal(tplvm_kernel_matrix(NULL, &krbf, N, q, x, q, kb, N), TPLVM_OK);
      assert_int_equal(tplvm_kernel_cross(NULL, &kard, N, M, q, x, q, xs, q, ca, M), TPLVM_OK);
      assert_int_equal(tplvm_kernel_cross(NULL, &krbf, N, M, q, x, q, xs, q, cb, M), TPLVM_OK);
      assert_int_equal(tplvm_kernel_diag(&kard, N, q, x, q, 1, da), TPLVM_OK);
      assert_int_equal(tplvm_kernel_diag(&krbf, N, q, x, q, 1, db), TPLVM_OK);
      for (i = 0; i < N * N; ++i) {
        int ii = i / N, jj = i % N;
        double ex = 0.0, d = fabs(ka[i] - kb[i]) / kb[i];
        int c;
        for (c = 0; c < q; ++c) ex += (x[ii * q + c] - x[jj * q + c]) * (x[ii * q + c] - x[jj * q + c]);
        ex *= 0.5 * 0.85;
        equal += ka[i] == kb[i];
        total++;
        if (d > worst) worst = d;
        if (d / (DBL_EPSILON * (1.0 + ex)) > worst_scaled) worst_scaled = d / (DBL_EPSILON * (1.0 + ex));
      }
      for (i = 0; i < N * M; ++i) {
        int ii = i / M, jj = i % M, c;
        double ex = 0.0;
        for (c = 0; c < q; ++c) ex += (x[ii * q + c] - xs[jj * q + c]) * (x[ii * q + c] - xs[jj * q + c]);
        ex *= 0.5 * 0.85;
        e = fabs(ca[i] - cb[i]) / cb[i];
        equal += ca[i] == cb[i];
        total++;
        if (e > worst) worst = e;
        if (e / (DBL_EPSILON * (1.0 + ex)) > worst_scaled) worst_scaled = e / (DBL_EPSILON * (1.0 + ex));
      }
      for (i = 0; i < N; ++i) {
        equal += da[i] == db[i];
        total++;
        assert_true(da[i] == db[i]); /* at x - x = 0 both are theta1 (+ 1/theta3) exactly */
      }
    }
  printf("  ARD with equal inverse widths vs RBF (q 1-7, alone and + WHITE): %ld of %ld entries"
         " bitwise equal, largest relative difference %.2g (%.2g ulps times 1 + |exponent|)\n",
         equal, total, worst, worst_scaled);
  CHECK_LE(worst_scaled, 4.0, "ARD(w, .., w) vs RBF(w), ulps times 1 + |exponent|");
  CHECK_LE(worst, 1e-15, "ARD(w, .., w) vs RBF(w)");
}

/* ---- b. finite-difference gradients ------------------------------------------------------- */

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

static void test_ard_gradient_fd(void **state) {
  static const int CFGS[] = {0, 2, 1, 4, 5, 6, 7}, QS[] = {1, 3, 5}, NS[] = {7, 20};
  double worst_x = 0.0, worst_t = 0.0;
  int ci, qi, ni, i, p, cases = 0;
  (void)state;
  for (ci = 0; ci < (int)(sizeof CFGS / sizeof CFGS[0]); ++ci)
    for (qi = 0; qi < 3; ++qi)
      for (ni = 0; ni < 2; ++ni) {
        int n = NS[ni], q = QS[qi], cfg = CFGS[ci];
        size_t lddx = (size_t)q + 2;
        test_rng r = {0x9e37ull ^ (uint64_t)(cfg * 100 + q * 10 + ni)};
        tplvm_kernel k;
        double *x = dalloc((size_t)n * q), *g = dalloc((size_t)n * n), *kbuf = dalloc((size_t)n * n);
        double *dx = dalloc((size_t)n * lddx), *dx2 = dalloc((size_t)n * q), *fdx = dalloc((size_t)n * q);
        double dth[TPLVM_KERNEL_MAX_PARAMS], dth2[TPLVM_KERNEL_MAX_PARAMS], fdth[TPLVM_KERNEL_MAX_PARAMS];
        double ex, et;
        char where[96];
        build_config(cfg, q, &k);
        snprintf(where, sizeof where, "%s q=%d n=%d", CONFIG_NAMES[cfg], q, n);
        random_points(&r, n, q, x, (size_t)q, 1.0);
        for (i = 0; i < n * n; ++i) g[i] = test_normal(&r); /* not symmetric */
        for (i = 0; i < n * (int)lddx; ++i) dx[i] = 1e30;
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
        ex = normwise(n * q, dx2, fdx);
        et = normwise(k.n_params, dth, fdth);
        if (ex > worst_x) worst_x = ex;
        if (et > worst_t) worst_t = et;
        CHECK_LE(ex, 1e-6, where);
        CHECK_LE(et, 1e-6, where);
        /* each ln w_c on its own: a width's derivative swapped with another's would pass the
           normwise check when one dominates */
        {
          double big = 0.0;
          for (p = 0; p < k.n_params; ++p) big = fabs(fdth[p]) > big ? fabs(fdth[p]) : big;
          for (p = 0; p < k.n_params; ++p) {
            double fl = fabs(fdth[p]) > 1e-2 * big ? fabs(fdth[p]) : 1e-2 * big;
            CHECK_LE(fabs(dth[p] - fdth[p]) / fl, 1e-6, where);
          }
        }
        /* the optional outputs alone give the same numbers */
        assert_int_equal(tplvm_kernel_gradient(NULL, &k, n, q, x, (size_t)q, g, (size_t)n, NULL,
                                               0, dth2), TPLVM_OK);
        assert_memory_equal(dth, dth2, (size_t)k.n_params * sizeof(double));
        for (i = 0; i < n * q; ++i) fdx[i] = 1e30;
        assert_int_equal(tplvm_kernel_gradient(NULL, &k, n, q, x, (size_t)q, g, (size_t)n, fdx,
                                               (size_t)q, NULL), TPLVM_OK);
        assert_memory_equal(dx2, fdx, (size_t)n * q * sizeof(double));
        free(x); free(g); free(kbuf); free(dx); free(dx2); free(fdx);
        cases++;
      }
  printf("  kernel gradients vs fourth-order differences, %d cases (7 ARD kernels, q 1/3/5,"
         " n 7/20): dx %.2g, dtheta %.2g (normwise relative)\n", cases, worst_x, worst_t);
}

/* ---- g. GPy's and GPmat's conventions ----------------------------------------------------- */

/* GPy: RBF(input_dim, variance s, lengthscale l, ARD=True) is s exp(-1/2 sum (x_c-x'_c)^2/l_c^2),
   ours with w_c = 1/l_c^2. GPmat: rbfard with variance s, inverseWidth g and inputScales s_c is
   s exp(-g/2 sum s_c (x_c-x'_c)^2), ours with w_c = g s_c. */
static void test_ard_conventions(void **state) {
  enum { Q = 3, NP = 4 };
  static const double L[Q] = {0.7, 1.5, 3.0}, S = 1.3, G = 2.5, SC[Q] = {0.2, 1.0, 0.05};
  static const double X[NP][Q] = {{0.0, 0.0, 0.0}, {0.3, -1.2, 2.0}, {1.1, 0.4, -0.5},
                                  {-2.0, 1.7, 0.9}};
  tplvm_kernel kg, km;
  double w[Q], kc[NP * NP], kc2[NP * NP], worst = 0.0, worst2 = 0.0;
  int c, i, j;
  (void)state;
  for (c = 0; c < Q; ++c) w[c] = 1.0 / (L[c] * L[c]);
  tplvm_kernel_init(&kg);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&kg, S, Q, w, NULL), TPLVM_OK);
  for (c = 0; c < Q; ++c) w[c] = G * SC[c];
  tplvm_kernel_init(&km);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&km, S, Q, w, NULL), TPLVM_OK);
  assert_int_equal(tplvm_kernel_cross(NULL, &kg, NP, NP, Q, &X[0][0], Q, &X[0][0], Q, kc, NP),
                   TPLVM_OK);
  assert_int_equal(tplvm_kernel_cross(NULL, &km, NP, NP, Q, &X[0][0], Q, &X[0][0], Q, kc2, NP),
                   TPLVM_OK);
  for (i = 0; i < NP; ++i)
    for (j = 0; j < NP; ++j) {
      double s = 0.0, s2 = 0.0, gpy, gpmat;
      for (c = 0; c < Q; ++c) {
        double d = X[i][c] - X[j][c];
        s += d * d / (L[c] * L[c]);
        s2 += SC[c] * d * d;
      }
      gpy = S * exp(-0.5 * s);
      gpmat = S * exp(-0.5 * G * s2);
      if (fabs(kc[i * NP + j] - gpy) / gpy > worst) worst = fabs(kc[i * NP + j] - gpy) / gpy;
      if (fabs(kc2[i * NP + j] - gpmat) / gpmat > worst2) worst2 = fabs(kc2[i * NP + j] - gpmat) / gpmat;
    }
  /* one value written out: points 1 and 2, GPy lengthscales (0.7, 1.5, 3.0), variance 1.3 */
  {
    double d0 = 0.3 - 1.1, d1 = -1.2 - 0.4, d2 = 2.0 + 0.5;
    double v = 1.3 * exp(-0.5 * (d0 * d0 / 0.49 + d1 * d1 / 2.25 + d2 * d2 / 9.0));
    printf("  GPy RBF(ARD) at lengthscales (0.7, 1.5, 3): k(x1, x2) = %.17g, ours %.17g;"
           " worst relative over %d pairs %.2g (GPmat rbfard %.2g)\n", v, kc[1 * NP + 2],
           NP * NP, worst, worst2);
    CHECK_LE(fabs(kc[1 * NP + 2] - v) / v, 1e-14, "GPy value at (x1, x2)");
  }
  CHECK_LE(worst, 1e-14, "GPy lengthscale convention w = 1/l^2");
  CHECK_LE(worst2, 1e-14, "GPmat inverseWidth * inputScales");
}

/* ---- e. errors ---------------------------------------------------------------------------- */

static void test_ard_errors(void **state) {
  static const double BAD[] = {0.0, -1.0, -0.0, NAN, INFINITY, -INFINITY, 1e-310};
  double w[TPLVM_KERNEL_MAX_PARAMS], x[6 * 3], kmat[36], kc[36], g[36], dx[18], dth[8], d[6];
  tplvm_kernel k, keep, k2;
  int i, c, node, a, b;
  (void)state;
  for (i = 0; i < TPLVM_KERNEL_MAX_PARAMS; ++i) w[i] = 0.5 + 0.1 * i;
  for (i = 0; i < 18; ++i) x[i] = 0.1 * i - 0.7;
  /* dims: 1 .. 15 (one parameter is the variance) */
  tplvm_kernel_init(&k);
  keep = k;
  node = -7;
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 0, w, &node), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, -1, w, &node), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 16, w, &node), TPLVM_ERR_KERNEL_FULL);
  assert_int_equal(node, -7);
  assert_memory_equal(&k, &keep, sizeof k);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 15, w, &node), TPLVM_OK);
  assert_int_equal(node, 0);
  assert_int_equal(k.n_params, 16);
  assert_int_equal(k.node[0].dims, 15);
  assert_int_equal(tplvm_kernel_validate(&k), TPLVM_OK);
  /* 14 dims after a one-parameter leaf fill the parameters; 15 do not fit */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_white(&k, 10.0, NULL), TPLVM_OK);
  keep = k;
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 15, w, NULL), TPLVM_ERR_KERNEL_FULL);
  assert_memory_equal(&k, &keep, sizeof k);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 14, w, NULL), TPLVM_OK);
  assert_int_equal(k.n_params, 16);
  /* NULL */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 3, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_kernel_add_rbf_ard(NULL, 1.0, 3, w, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(k.n_nodes, 0);
  /* a variance or any one width <= 0, NaN, Inf or out of exp's range: nothing added */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_bias(&k, 0.5, NULL), TPLVM_OK);
  keep = k;
  for (i = 0; i < (int)(sizeof BAD / sizeof BAD[0]); ++i) {
    node = -7;
    assert_int_equal(tplvm_kernel_add_rbf_ard(&k, BAD[i], 3, w, &node),
                     TPLVM_ERR_INVALID_HYPERPARAMETER);
    for (c = 0; c < 3; ++c) {
      double wb[3] = {0.5, 0.6, 0.7};
      wb[c] = BAD[i];
      assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 3, wb, &node),
                       TPLVM_ERR_INVALID_HYPERPARAMETER);
    }
    assert_int_equal(node, -7);
    assert_memory_equal(&k, &keep, sizeof k);
  }
  /* a second ARD leaf, anywhere in the kernel */
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 3, w, &a), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&k, 10.0, &b), TPLVM_OK);
  keep = k;
  node = -7;
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 3, w, &node), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 2, w, &node), TPLVM_ERR_INVALID_KERNEL);
  assert_int_equal(node, -7);
  assert_memory_equal(&k, &keep, sizeof k);
  assert_int_equal(tplvm_kernel_add_sum(&k, a, b, NULL), TPLVM_OK);
  keep = k;
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, 3, w, NULL), TPLVM_ERR_INVALID_KERNEL);
  assert_memory_equal(&k, &keep, sizeof k);
  /* kernel functions on points of another dimension: KERNEL_DIMS, outputs untouched */
  for (i = 0; i < 36; ++i) kmat[i] = kc[i] = -3.0;
  for (i = 0; i < 36; ++i) g[i] = 0.01 * i;
  for (i = 0; i < 18; ++i) dx[i] = -3.0;
  for (i = 0; i < 8; ++i) dth[i] = -3.0;
  for (i = 0; i < 6; ++i) d[i] = -3.0;
  for (c = 1; c <= 3; ++c) { /* k has dims 3: q = 1, 2 are refused, 3 works */
    tplvm_result want = c == 3 ? TPLVM_OK : TPLVM_ERR_KERNEL_DIMS;
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, 6, c, x, 3, kmat, 6), want);
    assert_int_equal(tplvm_kernel_cross(NULL, &k, 6, 6, c, x, 3, x, 3, kc, 6), want);
    assert_int_equal(tplvm_kernel_diag(&k, 6, c, x, 3, 1, d), want);
    assert_int_equal(tplvm_kernel_gradient(NULL, &k, 6, c, x, 3, g, 6, dx, 3, dth), want);
    if (c < 3) {
      assert_true(all_equal(kmat, 36, -3.0) && all_equal(kc, 36, -3.0));
      assert_true(all_equal(dx, 18, -3.0) && all_equal(dth, 8, -3.0) && all_equal(d, 6, -3.0));
    }
  }
  { /* q above dims too: q 5 and 4 on 5-D points */
    double x5[6 * 5], kk[36];
    for (i = 0; i < 30; ++i) x5[i] = 0.05 * i;
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, 6, 5, x5, 5, kk, 6), TPLVM_ERR_KERNEL_DIMS);
    assert_int_equal(tplvm_kernel_matrix(NULL, &k, 6, 4, x5, 5, kk, 6), TPLVM_ERR_KERNEL_DIMS);
    assert_int_equal(tplvm_kernel_diag(&k, 6, 4, x5, 5, 0, d), TPLVM_ERR_KERNEL_DIMS);
    assert_int_equal(tplvm_kernel_cross(NULL, &k, 6, 6, 4, x5, 5, x5, 5, kk, 6),
                     TPLVM_ERR_KERNEL_DIMS);
  }
  /* validate: dims on a node that is not ARD; an ARD node's dims out of range or not matching
     its parameters; two ARD nodes written by hand */
  k2 = k; /* ARD(3) + WHITE */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_OK);
  k2.node[1].dims = 3; /* the WHITE leaf */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[2].dims = 1; /* the SUM */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[1].dims = -1;
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[0].dims = 0;
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[0].dims = 16;
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[0].dims = 2; /* 1 + 2 parameters, WHITE's at 4: they no longer tile */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[0].type = TPLVM_KERNEL_RBF; /* an RBF keeping the ARD's dims */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2 = k; k2.node[1].type = TPLVM_KERNEL_RBF_ARD; k2.node[1].dims = 0; /* dims 0: ... */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  tplvm_kernel_init(&k2); /* ARD(1) + ARD(1) with consistent parameters */
  k2.n_nodes = 3; k2.n_params = 4;
  k2.node[0].type = TPLVM_KERNEL_RBF_ARD; k2.node[0].a = k2.node[0].b = -1; k2.node[0].param = 0;
  k2.node[0].dims = 1;
  k2.node[1] = k2.node[0]; k2.node[1].param = 2;
  k2.node[2].type = TPLVM_KERNEL_SUM; k2.node[2].a = 0; k2.node[2].b = 1; k2.node[2].param = -1;
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_ERR_INVALID_KERNEL);
  k2.node[1].type = TPLVM_KERNEL_RBF; k2.node[1].dims = 0; /* control: RBF + ARD(1) is fine */
  assert_int_equal(tplvm_kernel_validate(&k2), TPLVM_OK);
  printf("  builder (dims 0/-1/16, 15 after a leaf: KERNEL_FULL; NULL; %d bad values in each"
         " of 4 places; a second ARD leaf), q != dims in the 4 kernel functions, validate\n",
         (int)(sizeof BAD / sizeof BAD[0]));
}

/* ---- the models: N = 20 frames, D = 5, Q = 3, two sequences of two activities ------------ */

enum { AN = 20, AD = 5, AQ = 3, ANSEQ = 2, AACT = 2 };
static const int A_LEN[ANSEQ] = {10, 10};
static const int A_ACT[ANSEQ] = {0, 1};

static double model_eval(void *user, const double *x, double *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return HUGE_VAL;
  return f;
}

/* pose: ARD(1.1; 0.7, 1.3, 0.4) + WHITE(20); dynamics: (ARD(0.8; 1.2, 0.5, 0.9) + LINEAR(0.3)) +
   WHITE(50), or with lin_first the LINEAR leaf first (the ARD's parameters then start at 1) */
static void pose_kernel(tplvm_kernel *k, int q) {
  static const double W[] = {0.7, 1.3, 0.4, 0.9, 1.6};
  int a, b;
  tplvm_kernel_init(k);
  assert_int_equal(tplvm_kernel_add_rbf_ard(k, 1.1, q, W, &a), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(k, 20.0, &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, a, b, NULL), TPLVM_OK);
}
static void dyn_kernel(tplvm_kernel *k, int q, int lin_first) {
  static const double W[] = {1.2, 0.5, 0.9, 0.6, 1.1};
  int a, b, s, w;
  tplvm_kernel_init(k);
  if (lin_first) assert_int_equal(tplvm_kernel_add_linear(k, 0.3, &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_rbf_ard(k, 0.8, q, W, &a), TPLVM_OK);
  if (!lin_first) assert_int_equal(tplvm_kernel_add_linear(k, 0.3, &b), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, a, b, &s), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(k, 50.0, &w), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(k, s, w, NULL), TPLVM_OK);
}

typedef struct ard_setup {
  tplvm_gplvm_desc desc;
  tplvm_kernel k, dk;
  double y[AN * AD], x[AN * AQ];
  int dyn;
} ard_setup;

/* smooth data along the frames plus noise, random latent starts */
static void ard_setup_init(ard_setup *s, int dyn, tplvm_sparse_type type, int m, int dyn_m) {
  test_rng r = {0xa2d5ull};
  int i, j;
  memset(s, 0, sizeof *s);
  for (i = 0; i < AN; ++i)
    for (j = 0; j < AD; ++j) s->y[i * AD + j] = sin(0.6 * i + 1.3 * j) + 0.3 * test_normal(&r) + j;
  for (i = 0; i < AN * AQ; ++i) s->x[i] = test_normal(&r);
  pose_kernel(&s->k, AQ);
  dyn_kernel(&s->dk, AQ, 0);
  s->dyn = dyn;
  s->desc.n = AN; s->desc.d = AD; s->desc.q = AQ; s->desc.y = s->y; s->desc.ldy = AD;
  s->desc.kernel = &s->k;
  s->desc.x_init = s->x;
  if (dyn) {
    s->desc.dynamics.n_sequences = ANSEQ;
    s->desc.dynamics.seq_length = A_LEN;
    s->desc.dynamics.seq_activity = A_ACT;
    s->desc.dynamics.n_activities = AACT;
    s->desc.dynamics.kernel = &s->dk;
  }
  s->desc.sparse.type = type;
  s->desc.sparse.m = m;
  s->desc.sparse.dyn_m = dyn_m;
}
static tplvm_gplvm *ard_create(const tplvm_context *ctx, const ard_setup *s) {
  tplvm_gplvm *m = NULL;
  tplvm_result r = tplvm_gplvm_create(ctx, &s->desc, &m);
  if (r != TPLVM_OK) fail_msg("create: %d (%s)", (int)r, tplvm_result_string(r));
  assert_non_null(m);
  return m;
}


/* the pair inputs (frame indices) of activity a */
static int pairs_of(int a, int *in) {
  int s, t, start = 0, np = 0;
  for (s = 0; s < ANSEQ; start += A_LEN[s], ++s) {
    if (A_ACT[s] != a) continue;
    for (t = 0; t + 1 < A_LEN[s]; ++t) in[np++] = start + t;
  }
  return np;
}

/* The objective at packed p from the header's formulas (centred Y, computed here; the
   hyperprior sum ln theta; the dynamics terms with sum ln alpha and the first frames' prior),
   exact or sparse with learnt inducing inputs read from p in the documented order. */
static double ref_objective(const ard_setup *s, const tplvm_gplvm *m, const double *p) {
  const double *x = p;
  double yn[AN * AD], zs[AN * AQ], xin[AN * AQ], zo[AN * AQ], mu[AD], f;
  tplvm_kernel kp = s->k, dka[AACT];
  int off = AN * AQ, i, j, a, st, start, sm = s->desc.sparse.m, dm = s->desc.sparse.dyn_m;
  for (j = 0; j < AD; ++j) {
    mu[j] = 0.0;
    for (i = 0; i < AN; ++i) mu[j] += s->y[i * AD + j];
    mu[j] /= AN;
  }
  for (i = 0; i < AN; ++i)
    for (j = 0; j < AD; ++j) yn[i * AD + j] = s->y[i * AD + j] - mu[j];
  memcpy(kp.log_params, p + off, (size_t)kp.n_params * sizeof(double));
  off += kp.n_params;
  if (s->dyn)
    for (a = 0; a < AACT; ++a) {
      dka[a] = s->dk;
      memcpy(dka[a].log_params, p + off, (size_t)dka[a].n_params * sizeof(double));
      off += dka[a].n_params;
    }
  if (sm > 0) {
    memcpy(zs, p + off, (size_t)sm * AQ * sizeof(double));
    off += sm * AQ;
    f = ref_sparse_term(&kp, s->desc.sparse.type, AN, AQ, x, AD, yn, sm, zs, 0.0, 1.0);
  } else {
    f = ref_exact_term(&kp, AN, AQ, x, AD, yn, 1.0);
  }
  for (i = 0; i < kp.n_params; ++i) f += kp.log_params[i];
  if (s->dyn) {
    for (a = 0; a < AACT; ++a) {
      int in[AN], np = pairs_of(a, in), r, q, ma = dm < np ? dm : np;
      for (i = 0; i < dka[a].n_params; ++i) f += dka[a].log_params[i];
      for (r = 0; r < np; ++r)
        for (q = 0; q < AQ; ++q) {
          xin[r * AQ + q] = x[in[r] * AQ + q];
          zo[r * AQ + q] = x[(in[r] + 1) * AQ + q];
        }
      if (ma > 0) {
        memcpy(zs, p + off, (size_t)ma * AQ * sizeof(double));
        off += ma * AQ;
        f += ref_sparse_term(&dka[a], s->desc.sparse.type, np, AQ, xin, AQ, zo, ma, zs, 0.0, 1.0);
      } else {
        f += ref_exact_term(&dka[a], np, AQ, xin, AQ, zo, 1.0);
      }
    }
    for (st = 0, start = 0; st < ANSEQ; start += A_LEN[st], ++st)
      for (i = 0; i < AQ; ++i) f += 0.5 * x[start * AQ + i] * x[start * AQ + i];
  }
  assert_int_equal(off, tplvm_gplvm_num_params(m));
  return f;
}

/* ---- c. model objectives and their gradients ---------------------------------------------- */

static void test_ard_model_gradients(void **state) {
  static const struct {
    const char *name;
    int dyn;
    tplvm_sparse_type type;
    int m, dyn_m;
  } CASES[] = {
    {"GP-LVM, pose ARD+WHITE", 0, TPLVM_SPARSE_NONE, 0, 0},
    {"GPDM, pose ARD+WHITE, dynamics ARD+LINEAR+WHITE", 1, TPLVM_SPARSE_NONE, 0, 0},
    {"sparse DTC GPDM, m 6, dyn_m 5", 1, TPLVM_SPARSE_DTC, 6, 5},
    {"sparse FITC GPDM, m 6, dyn_m 5", 1, TPLVM_SPARSE_FITC, 6, 5},
    {"sparse VFE GPDM, m 6, dyn_m 5", 1, TPLVM_SPARSE_VFE, 6, 5},
    {"sparse FITC GP-LVM, m 7", 0, TPLVM_SPARSE_FITC, 7, 0},
    {"VFE dynamics only (exact pose), dyn_m 4", 1, TPLVM_SPARSE_VFE, 0, 4},
  };
  static const tplvm_backend BK[] = {TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC,
#ifdef TPLVM_USE_OPENBLAS
                                      TPLVM_BACKEND_OPENBLAS,
#endif
  };
  static const char *BK_NAMES[] = {"builtin", "plainc", "openblas"};
  enum { NBK = (int)(sizeof BK / sizeof BK[0]) };
  double worst_f = 0.0, worst_g = 0.0;
  int ci, bi, i, count = 0;
  (void)state;
  for (ci = 0; ci < (int)(sizeof CASES / sizeof CASES[0]); ++ci)
    for (bi = 0; bi < NBK; ++bi) {
      ard_setup *s = (ard_setup *)malloc(sizeof *s);
      test_alloc al;
      tplvm_context ctx = test_context(&al, BK[bi]);
      test_rng r = {0x77ull + (uint64_t)ci};
      tplvm_gradient_info chk;
      tplvm_gplvm *m;
      double *p, f, fr;
      int np;
      char where[120];
      assert_non_null(s);
      ard_setup_init(s, CASES[ci].dyn, CASES[ci].type, CASES[ci].m, CASES[ci].dyn_m);
      m = ard_create(&ctx, s);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      for (i = 0; i < AN * AQ; ++i) p[i] += 0.3 * test_normal(&r);
      for (i = AN * AQ; i < np; ++i) p[i] += 0.15 * test_normal(&r); /* widths apart, Z moved */
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
      fr = ref_objective(s, m, p);
      snprintf(where, sizeof where, "%s, %s", CASES[ci].name, BK_NAMES[bi]);
      if (relerr(f, fr) > worst_f) worst_f = relerr(f, fr);
      CHECK_LE(relerr(f, fr), 1e-12, where);
      assert_int_equal(tplvm_check_gradient(NULL, model_eval, m, np, p, 3e-5, 1e-6, &chk),
                       TPLVM_OK);
      if (chk.max_error > worst_g) worst_g = chk.max_error;
      if (!(chk.max_error <= 1e-6))
        fail_msg("gradient [%s]: max_error %.3g, worst index %d of %d", where, chk.max_error,
                 chk.worst_index, np);
      if (bi == 0)
        printf("  %s: %d parameters, objective %.10g (reference %.10g), gradient max_error"
               " %.2g\n", CASES[ci].name, np, f, fr, chk.max_error);
      free(p);
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
      free(s);
      count++;
    }
  printf("  %d model cases x %d backends: objective vs reference %.2g, gradient max_error"
         " %.2g\n", count / NBK, NBK, worst_f, worst_g);
}

/* the inference objective under ARD kernels: its gradient by differences */
typedef struct infer_user {
  const tplvm_gplvm *m;
  const tplvm_infer_desc *d;
} infer_user;
static double infer_eval(void *user, const double *x, double *g, int n) {
  const infer_user *u = (const infer_user *)user;
  double f;
  (void)n;
  if (tplvm_gplvm_infer_objective(u->m, u->d, x, AQ, &f, g) < 0) return HUGE_VAL;
  return f;
}

static void test_ard_predict_infer(void **state) {
  enum { T = 4 };
  ard_setup *s = (ard_setup *)malloc(sizeof *s);
  tplvm_gplvm *m;
  tplvm_kernel k, dk;
  tplvm_infer_desc idesc;
  infer_user u;
  tplvm_gradient_info chk;
  tplvm_lbfgs_param prm;
  double x[AN * AQ], yc[AN * AD], mu[AD], xs[T * AQ], y[T * AD], xi[T * AQ], mean[AD], var;
  double e_mean = 0.0, e_var = 0.0, e_dmean = 0.0, e_dvar = 0.0, f;
  int i, j, a, kind;
  (void)state;
  assert_non_null(s);
  for (kind = 0; kind < 2; ++kind) { /* exact GPDM, then a sparse VFE one */
    ard_setup_init(s, 1, kind ? TPLVM_SPARSE_VFE : TPLVM_SPARSE_NONE, kind ? 8 : 0, kind ? 6 : 0);
    m = ard_create(NULL, s);
    tplvm_lbfgs_param_init(&prm);
    prm.max_iterations = 15;
    assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
    assert_int_equal(tplvm_gplvm_latent(m, x, AQ), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
    assert_int_equal(k.node[0].type, TPLVM_KERNEL_RBF_ARD);
    assert_int_equal(k.node[0].dims, AQ);
    assert_int_equal(tplvm_gplvm_normalisation(m, mu, NULL), TPLVM_OK);
    for (i = 0; i < AN; ++i)
      for (j = 0; j < AD; ++j) yc[i * AD + j] = s->y[i * AD + j] - mu[j];
    for (i = 0; i < T; ++i)
      for (j = 0; j < AQ; ++j) xs[i * AQ + j] = x[(5 * i + 2) * AQ + j] + 0.3 * sin(1.0 + i + 2.0 * j);
    /* pose posterior: exact against ref_gp, sparse against ref_sparse_predict */
    if (!kind) {
      ref_gp g;
      ref_gp_init(&g, &k, AN, AQ, x, AD, yc);
      for (i = 0; i < T; ++i) {
        double pm[AD], pv;
        assert_int_equal(tplvm_gplvm_predict(m, 1, xs + i * AQ, AQ, pm, AD, &pv, 1), TPLVM_OK);
        var = ref_gp_point(&g, xs + i * AQ, mean);
        for (j = 0; j < AD; ++j)
          if (relerr(pm[j] - mu[j], mean[j]) > e_mean) e_mean = relerr(pm[j] - mu[j], mean[j]);
        if (relerr(pv, var) > e_var) e_var = relerr(pv, var);
      }
      ref_gp_free(&g);
      /* dynamics: each activity's one-step posterior against ref_gp on its pairs */
      for (a = 0; a < AACT; ++a) {
        int in[AN], np = pairs_of(a, in), r2, c;
        double xin[AN * AQ], zo[AN * AQ];
        assert_int_equal(tplvm_gplvm_dynamics_kernel(m, a, &dk), TPLVM_OK);
        assert_int_equal(dk.node[0].dims, AQ);
        for (r2 = 0; r2 < np; ++r2)
          for (c = 0; c < AQ; ++c) {
            xin[r2 * AQ + c] = x[in[r2] * AQ + c];
            zo[r2 * AQ + c] = x[(in[r2] + 1) * AQ + c];
          }
        ref_gp_init(&g, &dk, np, AQ, xin, AQ, zo);
        for (i = 0; i < T; ++i) {
          double dm[AQ], dv, rm[AQ];
          assert_int_equal(tplvm_gplvm_dynamics_predict(m, a, 1, xs + i * AQ, AQ, dm, AQ, &dv),
                           TPLVM_OK);
          var = ref_gp_point(&g, xs + i * AQ, rm);
          for (c = 0; c < AQ; ++c)
            if (relerr(dm[c], rm[c]) > e_dmean) e_dmean = relerr(dm[c], rm[c]);
          if (relerr(dv, var) > e_dvar) e_dvar = relerr(dv, var);
        }
        ref_gp_free(&g);
      }
    } else {
      double z[AN * AQ];
      int mz;
      assert_int_equal(tplvm_gplvm_inducing(m, -1, &mz, z, AQ), TPLVM_OK);
      assert_int_equal(mz, 8);
      for (i = 0; i < T; ++i) {
        double pm[AD], pv;
        assert_int_equal(tplvm_gplvm_predict(m, 1, xs + i * AQ, AQ, pm, AD, &pv, 1), TPLVM_OK);
        var = ref_sparse_predict(&k, TPLVM_SPARSE_VFE, AN, AQ, x, AD, yc, mz, z, 0.0, xs + i * AQ,
                                 mean, 1);
        for (j = 0; j < AD; ++j)
          if (relerr(pm[j] - mu[j], mean[j]) > e_mean) e_mean = relerr(pm[j] - mu[j], mean[j]);
        if (relerr(pv, var) > e_var) e_var = relerr(pv, var);
      }
    }
    /* inference of frames with missing channels under activity 0's dynamics: its gradient */
    for (i = 0; i < T; ++i)
      for (j = 0; j < AD; ++j)
        y[i * AD + j] = (i + j) % 3 == 0 ? NAN : s->y[(2 + i) * AD + j] + 0.05 * cos(1.0 + i * j);
    memset(&idesc, 0, sizeof idesc);
    idesc.T = T; idesc.y = y; idesc.ldy = AD; idesc.activity = 0;
    u.m = m;
    u.d = &idesc;
    memcpy(xi, xs, sizeof xi);
    assert_int_equal(tplvm_gplvm_infer_objective(m, &idesc, xi, AQ, &f, NULL), TPLVM_OK);
    assert_int_equal(tplvm_check_gradient(NULL, infer_eval, &u, T * AQ, xi, 1e-5, 1e-6, &chk),
                     TPLVM_OK);
    printf("  %s GPDM with ARD kernels after 15 iterations: inference objective %.8g, gradient"
           " max_error %.2g\n", kind ? "sparse VFE" : "exact", f, chk.max_error);
    CHECK_LE(chk.max_error, 1e-6, kind ? "sparse inference gradient" : "inference gradient");
    assert_true(tplvm_gplvm_infer(m, T, y, AD, 0, NULL, xi, AQ, NULL, 0, NULL) > 0);
    tplvm_gplvm_destroy(m);
  }
  printf("  predictions vs the reference GP: pose mean %.2g, variance %.2g (exact and sparse);"
         " dynamics mean %.2g, variance %.2g\n", e_mean, e_var, e_dmean, e_dvar);
  CHECK_LE(e_mean, 1e-9, "pose mean");
  CHECK_LE(e_var, 1e-9, "pose variance");
  CHECK_LE(e_dmean, 1e-9, "dynamics mean");
  CHECK_LE(e_dvar, 1e-9, "dynamics variance");
  free(s);
}

/* ---- d. relevance determination in a fit -------------------------------------------------- */

/* Y (60 x 10) = sin(1.5 (a_j . u) + b_j) + 0.05 noise of a latent u with free dimensions;
   fitted with Q = 3, ARD(1; 1, 1, 1) + WHITE(100), lambda = 1 (a unit Gaussian prior on X
   pins every latent dimension's scale, without which w_c trades against X_c's spread), from
   x_init: the true coordinates (times 1.5) in the used dimensions, unit noise in the unused
   one. Measured over 16 seeds and 200-500 iterations: the unused dimension's inverse width
   ends at 4e-14 .. 9e-3 of the smallest used one (at most 6.5e-4 of it), while with a 3-D
   latent (the control) the smallest width stays above 0.18 of the largest. Asserted: below
   1e-2 (2-D latent, the unused dimension first, middle and last) and above 0.05 (3-D). */
static void ard_fit(int used3, int unused, double *w, double *sd, int *iters) {
  enum { N = 60, D = 10, Q = 3 };
  test_rng r = {0xa4dfull};
  double *y = dalloc((size_t)N * D), *x = dalloc((size_t)N * Q), a[D][Q], ones[Q] = {1, 1, 1};
  tplvm_kernel k;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info info;
  int i, j, c, kw, kk;
  for (j = 0; j < D; ++j)
    for (c = 0; c < Q; ++c) a[j][c] = test_normal(&r);
  for (i = 0; i < N; ++i) {
    double u[3];
    for (c = 0; c < 3; ++c) u[c] = 2.0 * test_uniform(&r) - 1.0;
    for (j = 0; j < D; ++j)
      y[i * D + j] = sin(1.5 * (a[j][0] * u[0] + a[j][1] * u[1] + (used3 ? 1.3 * a[j][2] * u[2] : 0.0)) +
                         a[j][2]) + 0.05 * test_normal(&r);
    for (c = 0, kk = 0; c < Q; ++c) /* latent column c: u[kk] in turn, or noise at `unused` */
      x[i * Q + c] = (!used3 && c == unused) ? test_normal(&r) : 1.5 * u[kk++];
  }
  tplvm_kernel_init(&k);
  assert_int_equal(tplvm_kernel_add_rbf_ard(&k, 1.0, Q, ones, &kw), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_white(&k, 100.0, &kk), TPLVM_OK);
  assert_int_equal(tplvm_kernel_add_sum(&k, kw, kk, NULL), TPLVM_OK);
  memset(&desc, 0, sizeof desc);
  desc.n = N; desc.d = D; desc.q = Q; desc.y = y; desc.kernel = &k; desc.x_init = x;
  desc.x_prior_precision = 1.0;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 300;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, &info) > 0);
  *iters = info.iterations;
  assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_latent(m, x, Q), TPLVM_OK);
  for (c = 0; c < Q; ++c) {
    double mu = 0.0, v = 0.0;
    w[c] = exp(k.log_params[1 + c]);
    for (i = 0; i < N; ++i) mu += x[i * Q + c] / N;
    for (i = 0; i < N; ++i) v += (x[i * Q + c] - mu) * (x[i * Q + c] - mu) / N;
    sd[c] = sqrt(v);
  }
  tplvm_gplvm_destroy(m);
  free(y);
  free(x);
}

static void test_ard_relevance(void **state) {
  int unused, c, iters;
  double w[3], sd[3];
  (void)state;
  for (unused = 0; unused < 3; ++unused) {
    double lo = HUGE_VAL;
    ard_fit(0, unused, w, sd, &iters);
    for (c = 0; c < 3; ++c)
      if (c != unused && w[c] < lo) lo = w[c];
    printf("  2-D latent, dimension %d unused: %d iterations, inverse widths %.4g %.4g %.4g"
           " (latent sds %.3g %.3g %.3g): unused / smallest used %.2g\n", unused, iters, w[0],
           w[1], w[2], sd[0], sd[1], sd[2], w[unused] / lo);
    CHECK_LE(w[unused] / lo, 1e-2, "unused dimension's inverse width / smallest used one");
  }
  ard_fit(1, -1, w, sd, &iters);
  {
    double lo = w[0] < w[1] ? (w[0] < w[2] ? w[0] : w[2]) : (w[1] < w[2] ? w[1] : w[2]);
    double hi = w[0] > w[1] ? (w[0] > w[2] ? w[0] : w[2]) : (w[1] > w[2] ? w[1] : w[2]);
    printf("  control, 3-D latent: %d iterations, inverse widths %.4g %.4g %.4g: smallest /"
           " largest %.2g\n", iters, w[0], w[1], w[2], lo / hi);
    CHECK_LE(0.05, lo / hi, "3-D latent: no inverse width collapses");
  }
}

/* ---- f. files and the summary --------------------------------------------------------------- */


/* A kernel as files store it (the header's runtime format): u32 nodes, u32 parameters, per
   node u32 type, a, b, param (-1 as all ones) and, for RBF_ARD only, u32 dims; then the f64
   log parameters. Offsets of one kernel at `at`: */
typedef struct fkern {
  size_t at, node[TPLVM_KERNEL_MAX_NODES], params, end;
  unsigned nn, np;
  int ard; /* its ARD node, -1: none */
} fkern;
static void parse_kernel(const unsigned char *b, size_t size, size_t at, fkern *f) {
  unsigned i;
  f->at = at;
  assert_true(at + 8 <= size);
  f->nn = test_rd32(b + at);
  f->np = test_rd32(b + at + 4);
  assert_true(f->nn >= 1 && f->nn <= TPLVM_KERNEL_MAX_NODES && f->np <= TPLVM_KERNEL_MAX_PARAMS);
  at += 8;
  f->ard = -1;
  for (i = 0; i < f->nn; ++i) {
    f->node[i] = at;
    assert_true(at + 16 <= size);
    if (test_rd32(b + at) == (unsigned)TPLVM_KERNEL_RBF_ARD) {
      f->ard = (int)i;
      at += 4;
    }
    at += 16;
  }
  f->params = at;
  f->end = at + 8 * (size_t)f->np;
  assert_true(f->end <= size);
}

/* b with the kernel stored at kat (inside the section whose header is at sec) given an ARD
   leaf of dims + delta (delta -1: its last ln w dropped; +1: a ln w = 0 appended), the later
   leaves' parameter indices, the kernel's parameter count and the section's length adjusted,
   and the checksum recomputed: a well-formed kernel of the wrong dimension. delta 0, the
   control: the same path, the last ln w changed by 0.25 instead. Into *out (malloc'd), *kout
   the kernel it describes; returns the new size. */
static int file_int(unsigned v) { return v == 0xFFFFFFFFu ? -1 : (int)v; }
static size_t patch_kernel_at(const unsigned char *b, size_t size, size_t sec, size_t kat,
                              int delta, unsigned char **out, tplvm_kernel *kout) {
  size_t nsize = size + (size_t)(8 * delta), cut, i;
  fkern f;
  unsigned char *o;
  unsigned ap, dims, t;
  parse_kernel(b, size, kat, &f);
  assert_true(f.ard >= 0);
  ap = test_rd32(b + f.node[f.ard] + 12);
  dims = test_rd32(b + f.node[f.ard] + 16);
  cut = f.params + 8 * ((size_t)ap + dims); /* just after the last ln w */
  o = balloc(nsize);
  if (delta < 0) {
    memcpy(o, b, cut - 8);
    memcpy(o + cut - 8, b + cut, size - cut);
  } else if (delta == 0) {
    unsigned long long v = test_rd64(b + cut - 8);
    double lw;
    memcpy(o, b, size);
    memcpy(&lw, &v, 8);
    lw += 0.25;
    memcpy(&v, &lw, 8);
    test_wr64(o + cut - 8, v);
  } else {
    memcpy(o, b, cut);
    memset(o + cut, 0, 8); /* ln w = 0 */
    memcpy(o + cut + 8, b + cut, size - cut);
  }
  test_wr32(o + f.at + 4, f.np + (unsigned)delta);
  test_wr32(o + f.node[f.ard] + 16, dims + (unsigned)delta);
  for (t = 0; t < f.nn; ++t) { /* later leaves' parameters move with the width */
    unsigned pt = test_rd32(b + f.node[t] + 12);
    if (pt != 0xFFFFFFFFu && pt > ap) test_wr32(o + f.node[t] + 12, pt + (unsigned)delta);
  }
  test_wr64(o + sec + 4, test_rd64(b + sec + 4) + (unsigned long long)(long long)(8 * delta));
  test_reseal(o, nsize);
  /* the kernel the patched bytes describe, for the check that it is valid on its own */
  tplvm_kernel_init(kout);
  kout->n_nodes = (int)f.nn;
  kout->n_params = (int)(f.np + (unsigned)delta);
  for (t = 0; t < f.nn; ++t) {
    const unsigned char *nd = o + f.node[t];
    kout->node[t].type = (tplvm_kernel_type)test_rd32(nd);
    kout->node[t].a = file_int(test_rd32(nd + 4));
    kout->node[t].b = file_int(test_rd32(nd + 8));
    kout->node[t].param = file_int(test_rd32(nd + 12));
    if (kout->node[t].type == TPLVM_KERNEL_RBF_ARD) kout->node[t].dims = (int)test_rd32(nd + 16);
  }
  for (i = 0; i < (size_t)kout->n_params; ++i) {
    unsigned long long v = test_rd64(o + f.params + 8 * i);
    memcpy(&kout->log_params[i], &v, 8);
  }
  *out = o;
  return nsize;
}

/* A runtime file (version 2: "TPLVMRT\0", u32 version, sections of u32 tag, u64 length and
   body, u64 checksum; CORE first: u32 n, d, q, activities, differences, then the pose kernel
   and each activity's dynamics kernel) with kernel which (0 pose, 1 + a activity a's) patched */
static size_t patch_runtime_ard(const unsigned char *b, size_t size, int which, int delta,
                                unsigned char **out, tplvm_kernel *kout) {
  size_t at = 24;
  fkern f;
  int k;
  assert_memory_equal(b, "TPLVMRT\0", 8);
  assert_int_equal(test_rd32(b + 8), 2);
  assert_memory_equal(b + 12, "CORE", 4);
  assert_true(which <= (int)test_rd32(b + 24 + 12));
  for (at = 24 + 20, k = 0; k < which; ++k) {
    parse_kernel(b, size, at, &f);
    at = f.end;
  }
  return patch_kernel_at(b, size, 12, at, delta, out, kout);
}

/* A model file ("TPLVMMD\0", sections as the runtime's): every activity's dynamics kernel in
   DYNM (i32 sequences, activities, differences, fixed, balanced, the sequences' lengths and
   activities, then the kernels) patched alike (the activities must share one structure) */
static size_t patch_model_dyn_ard(const unsigned char *b, size_t size, int delta,
                                  unsigned char **out, tplvm_kernel *kout) {
  size_t at = 12, sec = 0, kat, nsize = size;
  unsigned char *cur = balloc(size), *next;
  unsigned nseq, nact, a;
  fkern f;
  assert_memory_equal(b, "TPLVMMD\0", 8);
  memcpy(cur, b, size);
  while (at + 12 <= size - 8) {
    if (!memcmp(b + at, "DYNM", 4)) sec = at;
    at += 12 + (size_t)test_rd64(b + at + 4);
  }
  assert_true(sec > 0 && at == size - 8);
  nseq = test_rd32(b + sec + 12);
  nact = test_rd32(b + sec + 16);
  kat = sec + 12 + 20 + 8 * (size_t)nseq;
  for (a = 0; a < nact; ++a) {
    nsize = patch_kernel_at(cur, nsize, sec, kat, delta, &next, kout);
    free(cur);
    cur = next;
    parse_kernel(cur, nsize, kat, &f);
    kat = f.end;
  }
  *out = cur;
  return nsize;
}

static tplvm_runtime_state *state_new(const tplvm_runtime *rt, void **mem) {
  size_t size = tplvm_runtime_state_size(rt);
  tplvm_runtime_state *st = NULL;
  *mem = balloc(size);
  assert_int_equal(tplvm_runtime_state_init(rt, *mem, size, &st), TPLVM_OK);
  assert_non_null(st);
  return st;
}

/* save, load: the same kernels (dims included), parameters, objective and gradient bit for
   bit, and the same bytes saved again */
static void check_model_reload(const char *name, tplvm_gplvm *m) {
  unsigned char *b = NULL, *b2 = NULL;
  size_t size, size2;
  tplvm_gplvm *m2 = NULL;
  tplvm_kernel k1, k2;
  int np = tplvm_gplvm_num_params(m), a;
  double *p = dalloc((size_t)np), *p2 = dalloc((size_t)np), *g = dalloc((size_t)np);
  double *g2 = dalloc((size_t)np), f, f2;
  b = test_model_saved(m, &size);
  assert_int_equal(tplvm_gplvm_load(NULL, b, size, &m2), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_num_params(m2), np);
  assert_int_equal(tplvm_gplvm_kernel(m, &k1), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_kernel(m2, &k2), TPLVM_OK);
  assert_memory_equal(&k1, &k2, sizeof k1);
  assert_int_equal(k2.node[0].dims, AQ);
  for (a = 0; a < AACT; ++a) {
    assert_int_equal(tplvm_gplvm_dynamics_kernel(m, a, &k1), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_dynamics_kernel(m2, a, &k2), TPLVM_OK);
    assert_memory_equal(&k1, &k2, sizeof k1);
  }
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_get_params(m2, p2), TPLVM_OK);
  assert_memory_equal(p, p2, (size_t)np * sizeof(double));
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m2, p, &f2, g2), TPLVM_OK);
  assert_memory_equal(&f, &f2, sizeof f);
  assert_memory_equal(g, g2, (size_t)np * sizeof(double));
  b2 = test_model_saved(m2, &size2);
  assert_true(size2 == size);
  assert_memory_equal(b, b2, size);
  printf("  %s: %lu-byte model file, loaded: kernels, %d parameters, objective %.10g and its"
         " gradient bitwise equal; saved again identically\n", name, (unsigned long)size, np, f);
  tplvm_gplvm_destroy(m2);
  free(b); free(b2); free(p); free(p2); free(g); free(g2);
}

static void test_ard_files(void **state) {
  ard_setup *s = (ard_setup *)malloc(sizeof *s);
  tplvm_gplvm *m, *ms;
  tplvm_runtime *rt = NULL, *rt2 = NULL, *bad = NULL;
  tplvm_runtime_state *st, *st2;
  tplvm_lbfgs_param prm;
  void *mem, *mem2;
  unsigned char *b, *b2;
  size_t size, size2;
  double x[AN * AQ], e_pose = 0.0, e_x = 0.0, e_w = 0.0;
  int i, a, c, which, delta, npatched = 0;
  (void)state;
  assert_non_null(s);
  /* an exact GPDM (the dynamics kernel's LINEAR leaf first: its ARD parameters start at 1)
     and a sparse VFE one, 10 iterations each */
  ard_setup_init(s, 1, TPLVM_SPARSE_NONE, 0, 0);
  dyn_kernel(&s->dk, AQ, 1);
  m = ard_create(NULL, s);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 10;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  check_model_reload("exact GPDM, ARD pose and dynamics kernels", m);
  ard_setup_init(s, 1, TPLVM_SPARSE_VFE, 7, 5);
  ms = ard_create(NULL, s);
  assert_true(tplvm_gplvm_fit(ms, &prm, NULL, NULL, NULL) > 0);
  check_model_reload("sparse VFE GPDM (m 7, dyn_m 5), ARD kernels", ms);
  /* the summary names the leaf and gives its widths (6 significant digits) */
  {
    char buf[8192], want[256];
    size_t len;
    tplvm_kernel k;
    int at = 0;
    assert_int_equal(tplvm_gplvm_summary(m, buf, sizeof buf, &len), TPLVM_OK);
    for (a = -1; a < AACT; ++a) {
      if (a < 0) assert_int_equal(tplvm_gplvm_kernel(m, &k), TPLVM_OK);
      else assert_int_equal(tplvm_gplvm_dynamics_kernel(m, a, &k), TPLVM_OK);
      i = a < 0 ? 0 : 1; /* the ARD node */
      at = snprintf(want, sizeof want, "RBF_ARD(variance %.6g, inverse widths",
                    exp(k.log_params[k.node[i].param]));
      for (c = 0; c < AQ; ++c)
        at += snprintf(want + at, sizeof want - (size_t)at, " %.6g",
                       exp(k.log_params[k.node[i].param + 1 + c]));
      snprintf(want + at, sizeof want - (size_t)at, ")");
      if (!strstr(buf, want)) fail_msg("summary lacks \"%s\":\n%s", want, buf);
      if (a < 0) printf("  summary: ... %s ...\n", want);
    }
  }
  /* the runtime: its poses and steps against the model's, then save and load */
  assert_int_equal(tplvm_gplvm_latent(m, x, AQ), TPLVM_OK);
  assert_int_equal(tplvm_runtime_from_model(NULL, m, &rt), TPLVM_OK);
  st = state_new(rt, &mem);
  for (i = 0; i < AN; ++i) {
    double xi[AQ], pose[AD], pm[AD], xn[AQ], xr[AQ], w[AACT], wm[AACT], mu[AQ], e;
    for (c = 0; c < AQ; ++c) xi[c] = x[i * AQ + c] + 0.2 * sin(1.0 + i + c);
    assert_int_equal(tplvm_runtime_pose(rt, st, xi, pose), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(m, 1, xi, AQ, pm, AD, NULL, 0), TPLVM_OK);
    for (c = 0; c < AD; ++c)
      if ((e = relerr(pose[c], pm[c])) > e_pose) e_pose = e;
    assert_int_equal(tplvm_runtime_step(rt, st, xi, xn, w, NULL), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_mixture_weights(m, xi, wm), TPLVM_OK);
    for (c = 0; c < AQ; ++c) xr[c] = 0.0;
    for (a = 0; a < AACT; ++a) {
      assert_int_equal(tplvm_gplvm_dynamics_predict(m, a, 1, xi, AQ, mu, AQ, NULL), TPLVM_OK);
      for (c = 0; c < AQ; ++c) xr[c] += wm[a] * mu[c];
      if ((e = relerr(w[a], wm[a])) > e_w) e_w = e;
    }
    for (c = 0; c < AQ; ++c)
      if ((e = relerr(xn[c], xr[c])) > e_x) e_x = e;
  }
  printf("  runtime of the exact GPDM at %d points: pose vs predict %.2g, step vs the mixture of"
         " dynamics means %.2g, weights %.2g\n", AN, e_pose, e_x, e_w);
  CHECK_LE(e_pose, 1e-10, "runtime pose vs predict");
  CHECK_LE(e_x, 1e-9, "runtime step vs the mixture of dynamics means");
  CHECK_LE(e_w, 1e-11, "runtime weights vs mixture_weights");
  b = test_runtime_saved(rt, &size);
  assert_int_equal(tplvm_runtime_load(NULL, b, size, &rt2), TPLVM_OK);
  b2 = test_runtime_saved(rt2, &size2);
  assert_true(size2 == size);
  assert_memory_equal(b, b2, size);
  free(b2);
  st2 = state_new(rt2, &mem2);
  {
    double ta[AQ], tb[AQ];
    memcpy(ta, x, sizeof ta);
    memcpy(tb, x, sizeof tb);
    for (i = 0; i < 100; ++i) {
      double na[AQ], nb[AQ], wa[AACT], wb[AACT], pa[AD], pb[AD];
      assert_int_equal(tplvm_runtime_step(rt, st, ta, na, wa, pa), TPLVM_OK);
      assert_int_equal(tplvm_runtime_step(rt2, st2, tb, nb, wb, pb), TPLVM_OK);
      assert_memory_equal(na, nb, sizeof na);
      assert_memory_equal(wa, wb, sizeof wa);
      assert_memory_equal(pa, pb, sizeof pa);
      memcpy(ta, na, sizeof na);
      memcpy(tb, nb, sizeof nb);
    }
    for (c = 0; c < AQ; ++c) assert_true(isfinite(ta[c]));
  }
  printf("  runtime saved (%lu bytes), loaded, saved again identically; a 100-step trajectory"
         " bitwise the same\n", (unsigned long)size);
  /* a runtime file whose ARD leaf (pose, or an activity's dynamics) has one dimension fewer
     or more than the latent points, consistent otherwise: CORRUPT */
  {
    unsigned char *same = balloc(size);
    memcpy(same, b, size);
    test_reseal(same, size); /* the control: resealing alone changes nothing */
    assert_memory_equal(same, b, size);
    free(same);
  }
  for (which = 0; which <= AACT; ++which)
    for (delta = -1; delta <= 1; ++delta) {
      unsigned char *pb;
      tplvm_kernel kp;
      size_t psize = patch_runtime_ard(b, size, which, delta, &pb, &kp);
      tplvm_result res;
      assert_int_equal(tplvm_kernel_validate(&kp), TPLVM_OK); /* a valid kernel of AQ+delta */
      assert_int_equal(kp.node[which ? 1 : 0].dims, AQ + delta);
      bad = NULL;
      res = tplvm_runtime_load(NULL, pb, psize, &bad);
      if (delta == 0) { /* the control: the patch path itself makes a good file */
        if (res != TPLVM_OK)
          fail_msg("runtime file with kernel %d's last ln w moved: %d (%s), want OK", which,
                   (int)res, tplvm_result_string(res));
        b2 = test_runtime_saved(bad, &size2);
        assert_true(size2 == psize);
        assert_memory_equal(b2, pb, psize);
        free(b2);
        tplvm_runtime_destroy(bad);
      } else {
        if (res != TPLVM_ERR_CORRUPT)
          fail_msg("runtime file with kernel %d's ARD dims %d (q %d): %d (%s), want CORRUPT",
                   which, AQ + delta, AQ, (int)res, tplvm_result_string(res));
        assert_null(bad);
        npatched++;
      }
      free(pb);
    }
  printf("  %d runtime files with the pose's or a dynamics kernel's ARD dims q -/+ 1 (valid"
         " kernels, checksum recomputed): TPLVM_ERR_CORRUPT each; the same patch path changing"
         " a width instead loads and saves back the patched bytes\n", npatched);
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  free(mem); free(mem2); free(b);
  /* a model file likewise (dynamics hyperparameters fixed, so that the DYNM kernels are their
     only copy): its activities' ARD leaves of q -/+ 1 dims load as CORRUPT */
  {
    tplvm_gplvm *mf, *ml;
    ard_setup_init(s, 1, TPLVM_SPARSE_NONE, 0, 0);
    s->desc.dynamics.fix_hyperparameters = 1;
    mf = ard_create(NULL, s);
    b = test_model_saved(mf, &size);
    for (delta = -1; delta <= 1; ++delta) {
      unsigned char *pb;
      tplvm_kernel kp;
      size_t psize = patch_model_dyn_ard(b, size, delta, &pb, &kp);
      tplvm_result res;
      assert_int_equal(tplvm_kernel_validate(&kp), TPLVM_OK);
      assert_int_equal(kp.node[0].dims, AQ + delta);
      ml = NULL;
      res = tplvm_gplvm_load(NULL, pb, psize, &ml);
      if (res != (delta ? TPLVM_ERR_CORRUPT : TPLVM_OK))
        fail_msg("model file with ARD dynamics dims %d (q %d): %d (%s)", AQ + delta, AQ,
                 (int)res, tplvm_result_string(res));
      if (!delta) {
        b2 = test_model_saved(ml, &size2);
        assert_true(size2 == psize);
        assert_memory_equal(b2, pb, psize);
        free(b2);
        tplvm_gplvm_destroy(ml);
      } else {
        assert_null(ml);
      }
      free(pb);
    }
    printf("  model file with both activities' dynamics ARD dims q -/+ 1: TPLVM_ERR_CORRUPT;"
           " the same patch moving a width loads and saves back the patched bytes\n");
    tplvm_gplvm_destroy(mf);
    free(b);
  }
  /* the sparse GPDM's runtime: its file round trip */
  assert_int_equal(tplvm_runtime_from_model(NULL, ms, &rt), TPLVM_OK);
  b = test_runtime_saved(rt, &size);
  assert_int_equal(tplvm_runtime_load(NULL, b, size, &rt2), TPLVM_OK);
  b2 = test_runtime_saved(rt2, &size2);
  assert_true(size2 == size);
  assert_memory_equal(b, b2, size);
  st = state_new(rt, &mem);
  st2 = state_new(rt2, &mem2);
  assert_int_equal(tplvm_gplvm_latent(ms, x, AQ), TPLVM_OK);
  for (i = 0; i < AN; ++i) {
    double na[AQ], nb[AQ], pa[AD], pb[AD], pm[AD];
    assert_int_equal(tplvm_runtime_step(rt, st, x + i * AQ, na, NULL, pa), TPLVM_OK);
    assert_int_equal(tplvm_runtime_step(rt2, st2, x + i * AQ, nb, NULL, pb), TPLVM_OK);
    assert_memory_equal(na, nb, sizeof na);
    assert_memory_equal(pa, pb, sizeof pa);
    assert_int_equal(tplvm_gplvm_predict(ms, 1, na, AQ, pm, AD, NULL, 0), TPLVM_OK);
    for (c = 0; c < AD; ++c) CHECK_LE(relerr(pa[c], pm[c]), 1e-10, "sparse runtime pose");
  }
  printf("  sparse GPDM's runtime (%lu bytes): saved, loaded, saved again identically; steps"
         " bitwise the same, poses as predict's\n", (unsigned long)size);
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  free(mem); free(mem2); free(b); free(b2);
  tplvm_gplvm_destroy(m);
  tplvm_gplvm_destroy(ms);
  free(s);
}

/* model create: pose and dynamics kernels of the wrong dimension */
static void test_ard_create_dims(void **state) {
  ard_setup *s = (ard_setup *)malloc(sizeof *s);
  int dq, kind;
  (void)state;
  assert_non_null(s);
  for (kind = 0; kind < 3; ++kind) /* exact GP-LVM pose, exact GPDM dynamics, sparse both */
    for (dq = -1; dq <= 1; dq += 2) {
      tplvm_gplvm *m = (tplvm_gplvm *)(void *)&s; /* a sentinel: must stay untouched */
      tplvm_gplvm *keep = m;
      test_alloc al;
      tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
      tplvm_result r;
      ard_setup_init(s, kind > 0, kind == 2 ? TPLVM_SPARSE_FITC : TPLVM_SPARSE_NONE,
                     kind == 2 ? 6 : 0, kind == 2 ? 5 : 0);
      if (kind == 1) dyn_kernel(&s->dk, AQ + dq, 0);
      else pose_kernel(&s->k, AQ + dq);
      r = tplvm_gplvm_create(&ctx, &s->desc, &m);
      if (r != TPLVM_ERR_KERNEL_DIMS)
        fail_msg("create with a %s kernel of ARD dims %d, q %d: %d (%s)",
                 kind == 1 ? "dynamics" : "pose", AQ + dq, AQ, (int)r, tplvm_result_string(r));
      assert_true(m == keep);
      assert_int_equal(al.live, 0);
      if (kind == 2) { /* the sparse dynamics kernel too */
        ard_setup_init(s, 1, TPLVM_SPARSE_FITC, 6, 5);
        dyn_kernel(&s->dk, AQ + dq, 1);
        assert_int_equal(tplvm_gplvm_create(&ctx, &s->desc, &m), TPLVM_ERR_KERNEL_DIMS);
        assert_true(m == keep);
      }
    }
  /* the right dimension creates (the control) */
  {
    tplvm_gplvm *m = NULL;
    ard_setup_init(s, 1, TPLVM_SPARSE_FITC, 6, 5);
    assert_int_equal(tplvm_gplvm_create(NULL, &s->desc, &m), TPLVM_OK);
    tplvm_gplvm_destroy(m);
  }
  printf("  create: pose (exact, sparse) and dynamics (exact, sparse) ARD kernels of q -/+ 1"
         " dims give KERNEL_DIMS, nothing allocated\n");
  free(s);
}

int tplvm_test_ard(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_ard_values),
    cmocka_unit_test(test_ard_equal_widths),
    cmocka_unit_test(test_ard_gradient_fd),
    cmocka_unit_test(test_ard_conventions),
    cmocka_unit_test(test_ard_errors),
    cmocka_unit_test(test_ard_model_gradients),
    cmocka_unit_test(test_ard_predict_infer),
    cmocka_unit_test(test_ard_relevance),
    cmocka_unit_test(test_ard_files),
    cmocka_unit_test(test_ard_create_dims),
  };
  return cmocka_run_group_tests_name("ard", tests, NULL, NULL);
}
