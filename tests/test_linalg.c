/* Linear algebra layer: Cholesky (plain and with jitter), triangular solves, log-determinant,
   SPD inverse, GEMM and SYRK, checked against naive reference code written here, closed forms
   and the other compiled backends. */
#include "common.h"

#define TOL 1e-10
#define SENTINEL (-777.25)

static const int SIZES[] = {1, 2, 3, 5, 8, 17, 64, 100, 257, 513};
#define NSIZES ((int)(sizeof SIZES / sizeof SIZES[0]))

static const tplvm_backend BACKENDS[] = {
  TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC,
#ifdef TPLVM_USE_OPENBLAS
  TPLVM_BACKEND_OPENBLAS,
#endif
};
#define NBACKENDS ((int)(sizeof BACKENDS / sizeof BACKENDS[0]))

static const char *backend_name(tplvm_backend b) {
  switch (b) {
    case TPLVM_BACKEND_BUILTIN: return "builtin";
    case TPLVM_BACKEND_PLAINC: return "plainc";
    case TPLVM_BACKEND_OPENBLAS: return "openblas";
    default: return "default";
  }
}

static int size_enabled(int n) { return !(test_quick() && n > 257); }

static void check_le_(double v, double tol, const char *what, const char *where, int n,
                      const char *file, int line) {
  if (!(v <= tol)) {
    print_error("%s [%s, n=%d] = %.6g exceeds %.3g\n", what, where, n, v, tol);
    _fail(file, line);
  }
}
#define CHECK_LE(v, tol, where, n) check_le_((v), (tol), #v, (where), (n), __FILE__, __LINE__)

/* ---- reference code (naive, written for the test) ---------------------------------------- */

static void random_matrix(test_rng *r, int rows, int cols, double *a, size_t lda) {
  int i, j;
  for (i = 0; i < rows; ++i)
    for (j = 0; j < cols; ++j) a[(size_t)i * lda + j] = test_normal(r);
}

/* A = B B^T + n I, full symmetric, lda >= n; the padding columns get SENTINEL. */
static void random_spd(test_rng *r, int n, double *a, size_t lda) {
  double *b = dalloc((size_t)n * n);
  int i, j, k;
  random_matrix(r, n, n, b, (size_t)n);
  for (i = 0; i < n; ++i) {
    for (j = 0; j < n; ++j) {
      double s = 0.0;
      for (k = 0; k < n; ++k) s += b[(size_t)i * n + k] * b[(size_t)j * n + k];
      a[(size_t)i * lda + j] = s + (i == j ? n : 0.0);
    }
    for (j = n; j < (int)lda; ++j) a[(size_t)i * lda + j] = SENTINEL;
  }
  free(b);
}

/* Naive Cholesky of the lower triangle of a into l (upper part of l zeroed). Returns 0 or
   1 + the first failing pivot. */
static int ref_chol(int n, const double *a, size_t lda, double *l, size_t ldl) {
  int i, j, k;
  for (i = 0; i < n; ++i)
    for (j = 0; j < n; ++j) l[(size_t)i * ldl + j] = 0.0;
  for (j = 0; j < n; ++j) {
    double s = a[(size_t)j * lda + j];
    for (k = 0; k < j; ++k) s -= l[(size_t)j * ldl + k] * l[(size_t)j * ldl + k];
    if (!(s > 0.0)) return j + 1;
    l[(size_t)j * ldl + j] = sqrt(s);
    for (i = j + 1; i < n; ++i) {
      double t = a[(size_t)i * lda + j];
      for (k = 0; k < j; ++k) t -= l[(size_t)i * ldl + k] * l[(size_t)j * ldl + k];
      l[(size_t)i * ldl + j] = t / l[(size_t)j * ldl + j];
    }
  }
  return 0;
}

/* Solve L X = B (trans 0) or L^T X = B (trans 1), column by column, plain substitution. */
static void ref_trsm(int trans, int n, int m, const double *l, size_t ldl, double *b,
                     size_t ldb) {
  int i, k, c;
  for (c = 0; c < m; ++c) {
    if (!trans) {
      for (i = 0; i < n; ++i) {
        double s = b[(size_t)i * ldb + c];
        for (k = 0; k < i; ++k) s -= l[(size_t)i * ldl + k] * b[(size_t)k * ldb + c];
        b[(size_t)i * ldb + c] = s / l[(size_t)i * ldl + i];
      }
    } else {
      for (i = n - 1; i >= 0; --i) {
        double s = b[(size_t)i * ldb + c];
        for (k = i + 1; k < n; ++k) s -= l[(size_t)k * ldl + i] * b[(size_t)k * ldb + c];
        b[(size_t)i * ldb + c] = s / l[(size_t)i * ldl + i];
      }
    }
  }
}

static void ref_gemm(int ta, int tb, int m, int n, int k, double alpha, const double *a,
                     size_t lda, const double *b, size_t ldb, double beta, double *c,
                     size_t ldc) {
  int i, j, p;
  for (i = 0; i < m; ++i)
    for (j = 0; j < n; ++j) {
      double s = 0.0;
      for (p = 0; p < k; ++p) {
        double x = ta ? a[(size_t)p * lda + i] : a[(size_t)i * lda + p];
        double y = tb ? b[(size_t)j * ldb + p] : b[(size_t)p * ldb + j];
        s += x * y;
      }
      c[(size_t)i * ldc + j] = alpha * s + (beta == 0.0 ? 0.0 : beta * c[(size_t)i * ldc + j]);
    }
}

/* |X - R|_F / |R|_F over a rows x cols block (lower: only j <= i). */
static double rel_err(int rows, int cols, const double *x, size_t ldx, const double *r,
                      size_t ldr, int lower) {
  double num = 0.0, den = 0.0;
  int i, j;
  for (i = 0; i < rows; ++i)
    for (j = 0; j < (lower ? i + 1 : cols); ++j) {
      double e = x[(size_t)i * ldx + j] - r[(size_t)i * ldr + j];
      num += e * e;
      den += r[(size_t)i * ldr + j] * r[(size_t)i * ldr + j];
    }
  if (num != num) return HUGE_VAL;
  return den > 0.0 ? sqrt(num / den) : sqrt(num);
}

/* Number of entries of the strict upper triangle (when upper) and of the padding columns
   cols..ld-1 that do not hold SENTINEL bit for bit. */
static int count_changed(int rows, int cols, const double *a, size_t ld, int upper) {
  int i, j, bad = 0;
  double s = SENTINEL;
  for (i = 0; i < rows; ++i) {
    for (j = cols; j < (int)ld; ++j)
      if (memcmp(&a[(size_t)i * ld + j], &s, sizeof s)) bad++;
    if (upper)
      for (j = i + 1; j < cols; ++j)
        if (memcmp(&a[(size_t)i * ld + j], &s, sizeof s)) bad++;
  }
  return bad;
}

static void set_upper(int n, double *a, size_t lda, double v) {
  int i, j;
  for (i = 0; i < n; ++i)
    for (j = i + 1; j < n; ++j) a[(size_t)i * lda + j] = v;
}

static int has_nan(int rows, int cols, const double *a, size_t lda) {
  int i, j;
  for (i = 0; i < rows; ++i)
    for (j = 0; j < cols; ++j)
      if (a[(size_t)i * lda + j] != a[(size_t)i * lda + j]) return 1;
  return 0;
}

static tplvm_context ctx_for(tplvm_backend b) {
  tplvm_context c;
  memset(&c, 0, sizeof c);
  c.backend = b;
  return c;
}

/* ---- Cholesky ---------------------------------------------------------------------------- */

static void run_chol_factor(int pad) {
  int s, bi;
  for (s = 0; s < NSIZES; ++s) {
    int n = SIZES[s];
    size_t lda = (size_t)n + pad;
    test_rng r = {0x1234567ull + (uint64_t)n};
    double *a, *w, *ref, *first;
    if (!size_enabled(n)) continue;
    a = dalloc((size_t)n * lda);
    w = dalloc((size_t)n * lda);
    ref = dalloc((size_t)n * n);
    first = dalloc((size_t)n * lda);
    random_spd(&r, n, a, lda);
    assert_int_equal(ref_chol(n, a, lda, ref, (size_t)n), 0);
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_context c = ctx_for(BACKENDS[bi]);
      tplvm_chol_info info;
      memcpy(w, a, (size_t)n * lda * sizeof(double));
      set_upper(n, w, lda, SENTINEL);
      info.failed_pivot = 99; info.tries = 99; info.jitter = 99.0;
      assert_int_equal(tplvm_chol_factor(&c, n, w, lda, &info), TPLVM_OK);
      assert_int_equal(info.failed_pivot, -1);
      assert_int_equal(info.tries, 1);
      assert_true(info.jitter == 0.0);
      CHECK_LE(rel_err(n, n, w, lda, ref, (size_t)n, 1), TOL, backend_name(BACKENDS[bi]), n);
      assert_int_equal(count_changed(n, n, w, lda, 1), 0); /* strict upper + padding */
      if (bi == 0) memcpy(first, w, (size_t)n * lda * sizeof(double));
      else CHECK_LE(rel_err(n, n, w, lda, first, lda, 1), TOL, "backend vs builtin", n);
    }
    free(a); free(w); free(ref); free(first);
  }
}

static void run_trsm(int pad) {
  static const int RHS[] = {1, 7, 62};
  int s, bi, t, ri;
  for (s = 0; s < NSIZES; ++s) {
    int n = SIZES[s];
    size_t lda = (size_t)n + pad;
    test_rng r = {0xabcdefull + (uint64_t)n};
    double *a, *l;
    if (!size_enabled(n)) continue;
    a = dalloc((size_t)n * lda);
    l = dalloc((size_t)n * lda);
    random_spd(&r, n, a, lda);
    assert_int_equal(ref_chol(n, a, lda, l, lda), 0);
    set_upper(n, l, lda, NAN); /* the solve must not read the strict upper triangle */
    for (ri = 0; ri < 3; ++ri) {
      int m = RHS[ri];
      size_t ldb = (size_t)m + (pad ? 2 : 0);
      double *b = dalloc((size_t)n * ldb), *x = dalloc((size_t)n * ldb);
      double *ref = dalloc((size_t)n * ldb), *first = dalloc((size_t)n * ldb);
      double *back = dalloc((size_t)n * ldb);
      random_matrix(&r, n, m, b, ldb);
      for (t = 0; t < 2; ++t) {
        int i, j, k;
        memcpy(ref, b, (size_t)n * ldb * sizeof(double));
        ref_trsm(t, n, m, l, lda, ref, ldb);
        for (bi = 0; bi < NBACKENDS; ++bi) {
          tplvm_context c = ctx_for(BACKENDS[bi]);
          memcpy(x, b, (size_t)n * ldb * sizeof(double));
          for (i = 0; i < n; ++i) for (j = m; j < (int)ldb; ++j) x[(size_t)i * ldb + j] = SENTINEL;
          assert_int_equal(tplvm_trsm_lower(&c, t, n, m, l, lda, x, ldb), TPLVM_OK);
          CHECK_LE(rel_err(n, m, x, ldb, ref, ldb, 0), TOL, backend_name(BACKENDS[bi]), n);
          assert_int_equal(count_changed(n, m, x, ldb, 0), 0);
          if (bi == 0) memcpy(first, x, (size_t)n * ldb * sizeof(double));
          else CHECK_LE(rel_err(n, m, x, ldb, first, ldb, 0), TOL, "backend vs builtin", n);
        }
        /* residual: op(L) X reproduces B */
        for (i = 0; i < n; ++i)
          for (j = 0; j < m; ++j) {
            double sum = 0.0;
            if (!t) for (k = 0; k <= i; ++k) sum += l[(size_t)i * lda + k] * first[(size_t)k * ldb + j];
            else for (k = i; k < n; ++k) sum += l[(size_t)k * lda + i] * first[(size_t)k * ldb + j];
            back[(size_t)i * ldb + j] = sum;
          }
        CHECK_LE(rel_err(n, m, back, ldb, b, ldb, 0), 1e-12, "residual", n);
      }
      free(b); free(x); free(ref); free(first); free(back);
    }
    free(a); free(l);
  }
}

static void run_chol_solve(int pad) {
  int s, bi;
  for (s = 0; s < NSIZES; ++s) {
    int n = SIZES[s], m = 5, i, j, k;
    size_t lda = (size_t)n + pad, ldb = (size_t)m + (pad ? 1 : 0);
    test_rng r = {0x5151ull + (uint64_t)n};
    double *a, *l, *b, *x, *ref, *ax, *first;
    if (!size_enabled(n)) continue;
    a = dalloc((size_t)n * lda); l = dalloc((size_t)n * lda);
    b = dalloc((size_t)n * ldb); x = dalloc((size_t)n * ldb); ref = dalloc((size_t)n * ldb);
    ax = dalloc((size_t)n * ldb); first = dalloc((size_t)n * ldb);
    random_spd(&r, n, a, lda);
    random_matrix(&r, n, m, b, ldb);
    assert_int_equal(ref_chol(n, a, lda, l, lda), 0);
    memcpy(ref, b, (size_t)n * ldb * sizeof(double));
    ref_trsm(0, n, m, l, lda, ref, ldb);
    ref_trsm(1, n, m, l, lda, ref, ldb);
    set_upper(n, l, lda, NAN);
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_context c = ctx_for(BACKENDS[bi]);
      memcpy(x, b, (size_t)n * ldb * sizeof(double));
      assert_int_equal(tplvm_chol_solve(&c, n, m, l, lda, x, ldb), TPLVM_OK);
      CHECK_LE(rel_err(n, m, x, ldb, ref, ldb, 0), TOL, backend_name(BACKENDS[bi]), n);
      if (bi == 0) memcpy(first, x, (size_t)n * ldb * sizeof(double));
      else CHECK_LE(rel_err(n, m, x, ldb, first, ldb, 0), TOL, "backend vs builtin", n);
    }
    /* residual A X = B with the full symmetric A */
    for (i = 0; i < n; ++i)
      for (j = 0; j < m; ++j) {
        double sum = 0.0;
        for (k = 0; k < n; ++k) sum += a[(size_t)i * lda + k] * first[(size_t)k * ldb + j];
        ax[(size_t)i * ldb + j] = sum;
      }
    CHECK_LE(rel_err(n, m, ax, ldb, b, ldb, 0), 1e-12, "residual", n);
    free(a); free(l); free(b); free(x); free(ref); free(ax); free(first);
  }
}

static void test_chol_logdet(void **state) {
  int s, i;
  double ld, want;
  (void)state;
  for (s = 0; s < NSIZES; ++s) {
    int n = SIZES[s];
    size_t lda = (size_t)n + 3;
    test_rng r = {0x77ull + (uint64_t)n};
    double *a, *l;
    if (!size_enabled(n)) continue;
    a = dalloc((size_t)n * lda); l = dalloc((size_t)n * n);
    random_spd(&r, n, a, lda);
    assert_int_equal(ref_chol(n, a, lda, l, (size_t)n), 0);
    want = 0.0;
    for (i = 0; i < n; ++i) want += 2.0 * log(l[(size_t)i * n + i]);
    assert_int_equal(tplvm_chol_factor(NULL, n, a, lda, NULL), TPLVM_OK);
    ld = NAN;
    assert_int_equal(tplvm_chol_logdet(n, a, lda, &ld), TPLVM_OK);
    CHECK_LE(fabs(ld - want) / fabs(want > 1.0 || want < -1.0 ? want : 1.0), TOL, "logdet", n);
    free(a); free(l);
  }
  { /* diagonal matrix: ln|A| = sum ln a_ii */
    double a[6 * 7];
    int n = 6;
    want = 0.0;
    fill(a, sizeof a / sizeof a[0], 0.0);
    for (i = 0; i < n; ++i) {
      a[i * 7 + i] = 0.25 + 3.0 * i;
      want += log(0.25 + 3.0 * i);
    }
    assert_int_equal(tplvm_chol_factor(NULL, n, a, 7, NULL), TPLVM_OK);
    assert_int_equal(tplvm_chol_logdet(n, a, 7, &ld), TPLVM_OK);
    CHECK_LE(fabs(ld - want) / fabs(want), 1e-14, "diag logdet", n);
  }
  { /* 2 x 2: ln(ac - b^2) */
    double a[4] = {4.0, 0.0, 1.5, 2.0};
    want = log(4.0 * 2.0 - 1.5 * 1.5);
    assert_int_equal(tplvm_chol_factor(NULL, 2, a, 2, NULL), TPLVM_OK);
    assert_int_equal(tplvm_chol_logdet(2, a, 2, &ld), TPLVM_OK);
    CHECK_LE(fabs(ld - want) / fabs(want), 1e-14, "2x2 logdet", 2);
  }
  { /* a factor with a non-positive or NaN diagonal is refused, output untouched */
    double l[4] = {1.0, 0.0, 0.5, 0.0};
    ld = 42.0;
    assert_int_equal(tplvm_chol_logdet(2, l, 2, &ld), TPLVM_ERR_NOT_PD);
    l[3] = -1.0;
    assert_int_equal(tplvm_chol_logdet(2, l, 2, &ld), TPLVM_ERR_NOT_PD);
    l[3] = NAN;
    assert_int_equal(tplvm_chol_logdet(2, l, 2, &ld), TPLVM_ERR_NOT_PD);
    assert_true(ld == 42.0);
    assert_int_equal(tplvm_chol_logdet(2, l, 2, NULL), TPLVM_ERR_NULL_ARGUMENT);
  }
}

static void run_chol_inverse(int pad) {
  int s, bi, i, j, k;
  for (s = 0; s < NSIZES; ++s) {
    int n = SIZES[s];
    size_t lda = (size_t)n + pad;
    test_rng r = {0x99ull + (uint64_t)n};
    double *a, *w, *l, *ref, *prod, *eye, *first;
    if (!size_enabled(n)) continue;
    a = dalloc((size_t)n * lda); w = dalloc((size_t)n * lda); l = dalloc((size_t)n * n);
    ref = dalloc((size_t)n * n); prod = dalloc((size_t)n * n); eye = dalloc((size_t)n * n);
    first = dalloc((size_t)n * lda);
    random_spd(&r, n, a, lda);
    assert_int_equal(ref_chol(n, a, lda, l, (size_t)n), 0);
    for (i = 0; i < n; ++i)
      for (j = 0; j < n; ++j) eye[(size_t)i * n + j] = ref[(size_t)i * n + j] = i == j;
    ref_trsm(0, n, n, l, (size_t)n, ref, (size_t)n);
    ref_trsm(1, n, n, l, (size_t)n, ref, (size_t)n);
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_context c = ctx_for(BACKENDS[bi]);
      double asym = 0.0, amax = 0.0;
      memcpy(w, a, (size_t)n * lda * sizeof(double));
      set_upper(n, w, lda, SENTINEL);
      assert_int_equal(tplvm_chol_factor(&c, n, w, lda, NULL), TPLVM_OK);
      set_upper(n, w, lda, NAN); /* the inverse must not read the upper triangle */
      assert_int_equal(tplvm_chol_inverse(&c, n, w, lda), TPLVM_OK);
      assert_false(has_nan(n, n, w, lda));
      assert_int_equal(count_changed(n, n, w, lda, 0), 0); /* padding */
      CHECK_LE(rel_err(n, n, w, lda, ref, (size_t)n, 0), TOL, backend_name(BACKENDS[bi]), n);
      for (i = 0; i < n; ++i)
        for (j = 0; j < n; ++j) {
          double e = fabs(w[(size_t)i * lda + j] - w[(size_t)j * lda + i]);
          asym = e > asym ? e : asym;
          amax = fabs(w[(size_t)i * lda + j]) > amax ? fabs(w[(size_t)i * lda + j]) : amax;
        }
      CHECK_LE(asym / amax, 1e-14, "asymmetry", n);
      for (i = 0; i < n; ++i)
        for (j = 0; j < n; ++j) {
          double sum = 0.0;
          for (k = 0; k < n; ++k) sum += a[(size_t)i * lda + k] * w[(size_t)k * lda + j];
          prod[(size_t)i * n + j] = sum;
        }
      CHECK_LE(rel_err(n, n, prod, (size_t)n, eye, (size_t)n, 0), TOL, "A Ainv - I", n);
      if (bi == 0) memcpy(first, w, (size_t)n * lda * sizeof(double));
      else CHECK_LE(rel_err(n, n, w, lda, first, lda, 0), TOL, "backend vs builtin", n);
    }
    free(a); free(w); free(l); free(ref); free(prod); free(eye); free(first);
  }
}

/* ---- GEMM / SYRK ------------------------------------------------------------------------- */

static void run_gemm(int pad) {
  int s, bi, ta, tb, pass;
  for (s = 0; s < NSIZES; ++s) {
    int m = SIZES[s], n = SIZES[s] / 2 + 1, k = SIZES[s] + 2;
    test_rng r = {0x4242ull + (uint64_t)m};
    if (!size_enabled(m)) continue;
    for (ta = 0; ta < 2; ++ta)
      for (tb = 0; tb < 2; ++tb) {
        int ar = ta ? k : m, ac = ta ? m : k, br = tb ? n : k, bc = tb ? k : n;
        size_t lda = (size_t)ac + pad, ldb = (size_t)bc + (pad ? 1 : 0);
        size_t ldc = (size_t)n + (pad ? 2 : 0);
        double *a = dalloc((size_t)ar * lda), *b = dalloc((size_t)br * ldb);
        double *c0 = dalloc((size_t)m * ldc), *c = dalloc((size_t)m * ldc);
        double *ref = dalloc((size_t)m * ldc), *first = dalloc((size_t)m * ldc);
        random_matrix(&r, ar, ac, a, lda);
        random_matrix(&r, br, bc, b, ldb);
        for (pass = 0; pass < 2; ++pass) {
          double alpha = pass ? -1.25 : 0.75, beta = pass ? 0.5 : 0.0;
          int i, j;
          fill(c0, (size_t)m * ldc, SENTINEL);
          for (i = 0; i < m; ++i)
            for (j = 0; j < n; ++j) c0[(size_t)i * ldc + j] = pass ? test_normal(&r) : NAN;
          memcpy(ref, c0, (size_t)m * ldc * sizeof(double));
          ref_gemm(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, ref, ldc);
          for (bi = 0; bi < NBACKENDS; ++bi) {
            tplvm_context cx = ctx_for(BACKENDS[bi]);
            memcpy(c, c0, (size_t)m * ldc * sizeof(double));
            assert_int_equal(tplvm_gemm(&cx, ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c,
                                        ldc), TPLVM_OK);
            if (has_nan(m, n, c, ldc)) {
              print_error("gemm ta=%d tb=%d beta=%g [%s]: NaN in C\n", ta, tb, beta,
                          backend_name(BACKENDS[bi]));
              fail();
            }
            CHECK_LE(rel_err(m, n, c, ldc, ref, ldc, 0), TOL, backend_name(BACKENDS[bi]), m);
            assert_int_equal(count_changed(m, n, c, ldc, 0), 0);
            if (bi == 0) memcpy(first, c, (size_t)m * ldc * sizeof(double));
            else CHECK_LE(rel_err(m, n, c, ldc, first, ldc, 0), TOL, "backend vs builtin", m);
          }
        }
        free(a); free(b); free(c0); free(c); free(ref); free(first);
      }
  }
}

static void run_syrk(int pad) {
  int s, bi, pass;
  for (s = 0; s < NSIZES; ++s) {
    int n = SIZES[s], k = SIZES[s] / 3 + 2, i, j, p;
    size_t lda = (size_t)k + pad, ldc = (size_t)n + pad;
    test_rng r = {0x3131ull + (uint64_t)n};
    double *a, *c0, *c, *ref, *first;
    if (!size_enabled(n)) continue;
    a = dalloc((size_t)n * lda); c0 = dalloc((size_t)n * ldc); c = dalloc((size_t)n * ldc);
    ref = dalloc((size_t)n * ldc); first = dalloc((size_t)n * ldc);
    random_matrix(&r, n, k, a, lda);
    for (pass = 0; pass < 2; ++pass) {
      double alpha = pass ? -0.5 : 1.5, beta = pass ? 0.5 : 0.0;
      fill(c0, (size_t)n * ldc, SENTINEL);
      for (i = 0; i < n; ++i)
        for (j = 0; j <= i; ++j) c0[(size_t)i * ldc + j] = pass ? test_normal(&r) : NAN;
      for (i = 0; i < n; ++i)
        for (j = 0; j <= i; ++j) {
          double sum = 0.0;
          for (p = 0; p < k; ++p) sum += a[(size_t)i * lda + p] * a[(size_t)j * lda + p];
          ref[(size_t)i * ldc + j] = alpha * sum + (pass ? beta * c0[(size_t)i * ldc + j] : 0.0);
        }
      for (bi = 0; bi < NBACKENDS; ++bi) {
        tplvm_context cx = ctx_for(BACKENDS[bi]);
        memcpy(c, c0, (size_t)n * ldc * sizeof(double));
        assert_int_equal(tplvm_syrk_lower(&cx, n, k, alpha, a, lda, beta, c, ldc), TPLVM_OK);
        assert_false(has_nan(n, n, c, ldc));
        CHECK_LE(rel_err(n, n, c, ldc, ref, ldc, 1), TOL, backend_name(BACKENDS[bi]), n);
        assert_int_equal(count_changed(n, n, c, ldc, 1), 0); /* strict upper untouched */
        if (bi == 0) memcpy(first, c, (size_t)n * ldc * sizeof(double));
        else CHECK_LE(rel_err(n, n, c, ldc, first, ldc, 1), TOL, "backend vs builtin", n);
      }
    }
    free(a); free(c0); free(c); free(ref); free(first);
  }
}

/* every layout test runs with tight (ld = columns) and padded leading dimensions */
#define LAYOUTS(name)                                                                       \
  static void test_##name##_tight(void **state) { (void)state; run_##name(0); }             \
  static void test_##name##_padded(void **state) { (void)state; run_##name(3); }
LAYOUTS(chol_factor)
LAYOUTS(trsm)
LAYOUTS(chol_solve)
LAYOUTS(chol_inverse)
LAYOUTS(gemm)
LAYOUTS(syrk)

/* ---- backends ---------------------------------------------------------------------------- */

static void expect_backend(tplvm_backend b, tplvm_result want) {
  tplvm_context c = ctx_for(b);
  double a[9] = {4, 0, 0, 1, 3, 0, 0.5, 0.25, 2}, keep[9], x[3] = {1, 2, 3}, cc[9], ld;
  tplvm_chol_info info;
  memcpy(keep, a, sizeof a);
  assert_int_equal(tplvm_chol_factor(&c, 3, a, 3, &info), want);
  if (want != TPLVM_OK) assert_memory_equal(a, keep, sizeof a);
  memcpy(a, keep, sizeof a);
  assert_int_equal(tplvm_chol_factor_jitter(&c, 3, a, 3, 3, &info), want);
  if (want != TPLVM_OK) assert_memory_equal(a, keep, sizeof a);
  memcpy(a, keep, sizeof a);
  assert_int_equal(tplvm_chol_factor(NULL, 3, a, 3, NULL), TPLVM_OK);
  assert_int_equal(tplvm_chol_logdet(3, a, 3, &ld), TPLVM_OK); /* no context: always works */
  assert_int_equal(tplvm_trsm_lower(&c, 0, 3, 1, a, 3, x, 1), want);
  assert_int_equal(tplvm_chol_solve(&c, 3, 1, a, 3, x, 1), want);
  assert_int_equal(tplvm_gemm(&c, 0, 0, 3, 3, 3, 1.0, keep, 3, keep, 3, 0.0, cc, 3), want);
  assert_int_equal(tplvm_syrk_lower(&c, 3, 3, 1.0, keep, 3, 0.0, cc, 3), want);
  assert_int_equal(tplvm_chol_inverse(&c, 3, a, 3), want);
}

static void test_backend_selection(void **state) {
  (void)state;
  expect_backend(TPLVM_BACKEND_DEFAULT, TPLVM_OK);
  expect_backend(TPLVM_BACKEND_BUILTIN, TPLVM_OK);
  expect_backend(TPLVM_BACKEND_PLAINC, TPLVM_OK);
#ifdef TPLVM_USE_OPENBLAS
  expect_backend(TPLVM_BACKEND_OPENBLAS, TPLVM_OK);
#else
  expect_backend(TPLVM_BACKEND_OPENBLAS, TPLVM_ERR_INVALID_BACKEND);
#endif
  expect_backend(TPLVM_BACKEND_COUNT, TPLVM_ERR_INVALID_BACKEND);
  expect_backend((tplvm_backend)-1, TPLVM_ERR_INVALID_BACKEND);
}

/* The size rule of TPLVM_BACKEND_DEFAULT: with OpenBLAS compiled in, the built-in code below
   TPLVM_OPENBLAS_MIN_N (the test leg sets it to 64 so that both sides are small) and OpenBLAS
   from it: DEFAULT's factor is bitwise the built-in's at n = MIN_N - 1 and OpenBLAS's at MIN_N
   (the two differ in rounding there, or the test could not tell them apart). */
static void factor_with(tplvm_backend b, int n, const double *a, double *l) {
  tplvm_context c = ctx_for(b);
  memcpy(l, a, (size_t)n * n * sizeof(double));
  assert_int_equal(tplvm_chol_factor(&c, n, l, (size_t)n, NULL), TPLVM_OK);
}

static void test_default_by_size(void **state) {
#if defined(TPLVM_USE_OPENBLAS) && defined(TPLVM_OPENBLAS_MIN_N)
  int s;
  (void)state;
  for (s = 0; s < 2; ++s) {
    int n = TPLVM_OPENBLAS_MIN_N - 1 + s, i, j, differ = 0;
    double *a = dalloc((size_t)n * n), *ld = dalloc((size_t)n * n), *lb = dalloc((size_t)n * n),
           *lo = dalloc((size_t)n * n);
    test_rng r = {0xb5ull + (unsigned long long)s};
    for (i = 0; i < n; ++i)
      for (j = 0; j <= i; ++j) a[i * n + j] = a[j * n + i] = test_normal(&r) / n + (i == j);
    factor_with(TPLVM_BACKEND_DEFAULT, n, a, ld);
    factor_with(TPLVM_BACKEND_BUILTIN, n, a, lb);
    factor_with(TPLVM_BACKEND_OPENBLAS, n, a, lo);
    for (i = 0; i < n; ++i)
      for (j = 0; j <= i; ++j) differ |= lb[i * n + j] != lo[i * n + j];
    assert_true(differ);
    for (i = 0; i < n; ++i)
      for (j = 0; j <= i; ++j) assert_true(ld[i * n + j] == (s ? lo : lb)[i * n + j]);
    free(a); free(ld); free(lb); free(lo);
  }
  printf("  DEFAULT: built-in at n = %d, OpenBLAS at n = %d (TPLVM_OPENBLAS_MIN_N)\n",
         TPLVM_OPENBLAS_MIN_N - 1, TPLVM_OPENBLAS_MIN_N);
#else
  (void)state;
  printf("  built-in linear algebra only: DEFAULT is the built-in code at every size\n");
#endif
}

/* ---- failures ---------------------------------------------------------------------------- */

static void test_chol_not_pd(void **state) {
  static const int NS[] = {1, 2, 9, 40};
  int s, bi, kk;
  (void)state;
  for (s = 0; s < 4; ++s) {
    int n = NS[s], ks[4], i, j;
    size_t lda = (size_t)n + 2;
    double *a = dalloc((size_t)n * lda), *w = dalloc((size_t)n * lda);
    double *l = dalloc((size_t)n * n);
    test_rng r = {0x8888ull + (uint64_t)n};
    ks[0] = 0; ks[1] = n / 2; ks[2] = n - 1; ks[3] = n > 1 ? 1 : 0;
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_context c = ctx_for(BACKENDS[bi]);
      for (kk = 0; kk < 4; ++kk) {
        int k = ks[kk];
        tplvm_chol_info info;
        /* identity with a_kk = -1: the k-th pivot is the first non-positive one */
        fill(w, (size_t)n * lda, SENTINEL);
        for (i = 0; i < n; ++i)
          for (j = 0; j <= i; ++j) w[(size_t)i * lda + j] = i == j ? (i == k ? -1.0 : 1.0) : 0.0;
        info.failed_pivot = -5;
        assert_int_equal(tplvm_chol_factor(&c, n, w, lda, &info), TPLVM_ERR_NOT_PD);
        assert_int_equal(info.failed_pivot, k);
        assert_int_equal(count_changed(n, n, w, lda, 1), 0);
        /* random SPD whose k-th Schur complement is made -0.5 */
        random_spd(&r, n, a, lda);
        assert_int_equal(ref_chol(n, a, lda, l, (size_t)n), 0);
        {
          double s2 = 0.0;
          for (j = 0; j < k; ++j) s2 += l[(size_t)k * n + j] * l[(size_t)k * n + j];
          a[(size_t)k * lda + k] = s2 - 0.5;
        }
        assert_int_equal(ref_chol(n, a, lda, l, (size_t)n), k + 1);
        memcpy(w, a, (size_t)n * lda * sizeof(double));
        set_upper(n, w, lda, SENTINEL);
        assert_int_equal(tplvm_chol_factor(&c, n, w, lda, &info), TPLVM_ERR_NOT_PD);
        assert_int_equal(info.failed_pivot, k);
        assert_int_equal(info.tries, 1);
        assert_int_equal(count_changed(n, n, w, lda, 1), 0);
        /* NaN (and Inf) in row k of the lower triangle: NOT_PD at pivot k, no crash */
        for (j = 0; j <= k; j += (k > 0 ? k : 1)) {
          memcpy(w, a, (size_t)n * lda * sizeof(double));
          w[(size_t)k * lda + k] = fabs(w[(size_t)k * lda + k]) + 1e6; /* PD again */
          w[(size_t)k * lda + j] = (j & 1) ? INFINITY : NAN;
          assert_int_equal(tplvm_chol_factor(&c, n, w, lda, &info), TPLVM_ERR_NOT_PD);
          assert_int_equal(info.failed_pivot, k);
          if (k == 0) break;
        }
      }
    }
    free(a); free(w); free(l);
  }
}

static void test_chol_jitter_singular(void **state) {
  static const int NS[] = {3, 8, 30};
  int s, bi, i, j, p;
  (void)state;
  for (s = 0; s < 3; ++s) {
    int n = NS[s], rank = n < 6 ? 3 : n / 2 + 1;
    size_t lda = (size_t)n + 3;
    double *b = dalloc((size_t)n * rank), *a = dalloc((size_t)n * lda);
    double *w = dalloc((size_t)n * lda), *l = dalloc((size_t)n * n);
    test_rng r = {0x2468ull + (uint64_t)n};
    /* integer B with two equal rows whose squared norm is a perfect square (9), so the second
       pivot is exactly zero: the first plain try must fail whatever the rounding */
    for (i = 0; i < n; ++i)
      for (j = 0; j < rank; ++j) b[(size_t)i * rank + j] = floor(7.0 * test_uniform(&r)) - 3.0;
    for (j = 0; j < rank; ++j) b[j] = b[rank + j] = j == 0 ? 1.0 : (j < 3 ? 2.0 : 0.0);
    fill(a, (size_t)n * lda, SENTINEL);
    for (i = 0; i < n; ++i)
      for (j = 0; j <= i; ++j) {
        double sum = 0.0;
        for (p = 0; p < rank; ++p) sum += b[(size_t)i * rank + p] * b[(size_t)j * rank + p];
        a[(size_t)i * lda + j] = sum;
      }
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_context c = ctx_for(BACKENDS[bi]);
      tplvm_chol_info info;
      double md = 0.0, want, num = 0.0, den = 0.0;
      memcpy(w, a, (size_t)n * lda * sizeof(double));
      assert_int_equal(tplvm_chol_factor(&c, n, w, lda, &info), TPLVM_ERR_NOT_PD);
      assert_int_equal(info.failed_pivot, 1);
      memcpy(w, a, (size_t)n * lda * sizeof(double));
      assert_int_equal(tplvm_chol_factor_jitter(&c, n, w, lda, 10, &info), TPLVM_OK);
      assert_true(info.tries > 1);
      assert_true(info.tries <= 10);
      assert_true(info.jitter > 0.0);
      assert_int_equal(info.failed_pivot, -1);
      assert_int_equal(count_changed(n, n, w, lda, 1), 0);
      /* documented schedule: 1e-10 mean(diag), ten times more each further try */
      for (i = 0; i < n; ++i) md += a[(size_t)i * lda + i];
      md /= n;
      want = 1e-10 * md * pow(10.0, info.tries - 2);
      CHECK_LE(fabs(info.jitter - want) / want, 1e-12, "jitter schedule", n);
      /* the factor reproduces A + jitter I */
      for (i = 0; i < n; ++i)
        for (j = 0; j <= i; ++j) {
          double sum = 0.0, e;
          for (p = 0; p <= j; ++p) sum += w[(size_t)i * lda + p] * w[(size_t)j * lda + p];
          e = sum - (a[(size_t)i * lda + j] + (i == j ? info.jitter : 0.0));
          num += e * e;
          den += a[(size_t)i * lda + j] * a[(size_t)i * lda + j];
        }
      CHECK_LE(sqrt(num / den), 1e-10, "L L^T - (A + jitter I)", n);
    }
    free(b); free(a); free(w); free(l);
  }
}

static void test_chol_jitter_indefinite(void **state) {
  static const int NS[] = {1, 4, 20};
  int s, bi;
  (void)state;
  for (s = 0; s < 3; ++s) {
    int n = NS[s], k = n / 2;
    size_t lda = (size_t)n + 1;
    double *a = dalloc((size_t)n * lda), *w = dalloc((size_t)n * lda);
    test_rng r = {0x1357ull + (uint64_t)n};
    random_spd(&r, n, a, lda);
    a[(size_t)k * lda + k] = -1.0;
    set_upper(n, a, lda, SENTINEL);
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_context c = ctx_for(BACKENDS[bi]);
      tplvm_chol_info info;
      memcpy(w, a, (size_t)n * lda * sizeof(double));
      assert_int_equal(tplvm_chol_factor_jitter(&c, n, w, lda, 5, &info), TPLVM_ERR_NOT_PD);
      assert_int_equal(info.tries, 5);
      assert_true(info.jitter == 0.0);
      assert_int_equal(info.failed_pivot, k);
      assert_memory_equal(w, a, (size_t)n * lda * sizeof(double)); /* restored bit for bit */
      /* an SPD matrix needs no jitter */
      random_spd(&r, n, w, lda);
      assert_int_equal(tplvm_chol_factor_jitter(&c, n, w, lda, 5, &info), TPLVM_OK);
      assert_int_equal(info.tries, 1);
      assert_true(info.jitter == 0.0);
      assert_int_equal(info.failed_pivot, -1);
      /* max_tries < 1 is refused with the input untouched */
      memcpy(w, a, (size_t)n * lda * sizeof(double));
      assert_int_equal(tplvm_chol_factor_jitter(&c, n, w, lda, 0, &info), TPLVM_ERR_INVALID_MAX_TRIES);
      assert_memory_equal(w, a, (size_t)n * lda * sizeof(double));
    }
    free(a); free(w);
  }
}

static void test_argument_errors(void **state) {
  double a[16] = {4, 0, 0, 0, 1, 4, 0, 0, 1, 1, 4, 0, 1, 1, 1, 4}, keep[16], b[8] = {0}, ld;
  (void)state;
  memcpy(keep, a, sizeof a);
  assert_int_equal(tplvm_chol_factor(NULL, 4, NULL, 4, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_chol_factor(NULL, 0, a, 4, NULL), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_chol_factor(NULL, -3, a, 4, NULL), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_chol_factor(NULL, 4, a, 3, NULL), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_chol_factor_jitter(NULL, 4, a, 3, 3, NULL), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_chol_inverse(NULL, 4, a, 2), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_chol_logdet(4, a, 2, &ld), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_trsm_lower(NULL, 2, 4, 2, a, 4, b, 2), TPLVM_ERR_INVALID_TRANSPOSE);
  assert_int_equal(tplvm_trsm_lower(NULL, 0, 4, 2, a, 4, b, 1), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_trsm_lower(NULL, 0, 4, 0, a, 4, b, 2), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_chol_solve(NULL, 4, 2, a, 4, NULL, 2), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gemm(NULL, 2, 0, 2, 2, 2, 1.0, a, 4, a, 4, 0.0, b, 2),
                   TPLVM_ERR_INVALID_TRANSPOSE);
  assert_int_equal(tplvm_gemm(NULL, 0, 0, 2, 2, 2, 1.0, a, 1, a, 4, 0.0, b, 2),
                   TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_gemm(NULL, 0, 0, 2, 2, 2, 1.0, a, 4, a, 4, 0.0, b, 1),
                   TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_syrk_lower(NULL, 4, 2, 1.0, a, 1, 0.0, b, 4), TPLVM_ERR_INVALID_STRIDE);
  assert_memory_equal(a, keep, sizeof a);
}

int tplvm_test_linalg(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_chol_factor_tight),
    cmocka_unit_test(test_chol_factor_padded),
    cmocka_unit_test(test_trsm_tight),
    cmocka_unit_test(test_trsm_padded),
    cmocka_unit_test(test_chol_solve_tight),
    cmocka_unit_test(test_chol_solve_padded),
    cmocka_unit_test(test_chol_logdet),
    cmocka_unit_test(test_chol_inverse_tight),
    cmocka_unit_test(test_chol_inverse_padded),
    cmocka_unit_test(test_gemm_tight),
    cmocka_unit_test(test_gemm_padded),
    cmocka_unit_test(test_syrk_tight),
    cmocka_unit_test(test_syrk_padded),
    cmocka_unit_test(test_backend_selection),
    cmocka_unit_test(test_default_by_size),
    cmocka_unit_test(test_chol_not_pd),
    cmocka_unit_test(test_chol_jitter_singular),
    cmocka_unit_test(test_chol_jitter_indefinite),
    cmocka_unit_test(test_argument_errors),
  };
  return cmocka_run_group_tests_name("linalg", tests, NULL, NULL);
}
