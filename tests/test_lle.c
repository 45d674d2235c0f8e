/* Locally linear layer: LLE reconstruction weights (paper Eq. 4 with the covariances of
   Eqs. 6-8) against a brute-force neighbour search and a dense solve written here, exact
   reconstruction of points on flats, phase and transition covariances, the error and
   allocation-failure paths, and the locally linear prior of Eq. 5 in the model: objective and
   gradient against an independent computation, finite differences with and without dynamics
   (LL-GPDM), its effect on a fit, and the create errors. */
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
#define MAX_SWEEP 200
#define NBR_SENTINEL (-77)
#define W_SENTINEL (-7.25)

static int *ialloc(size_t count) {
  int *p = (int *)malloc((count ? count : 1) * sizeof(int));
  assert_non_null(p);
  return p;
}

/* ---- independent reference ---------------------------------------------------------------- */

/* C_jl(i) of node t, from the definitions in the header's >>priors section (recursive from
   the root, not the library's forward pass). */
static double ref_cov_node(const tplvm_lle_cov *c, int t, int i, int j, int l) {
  const tplvm_cov_node *nd = &c->node[t];
  switch (nd->type) {
    case TPLVM_COV_EUCLIDEAN: {
      double s = 0.0;
      int e;
      for (e = 0; e < nd->dim; ++e) {
        double fi = nd->f[(size_t)i * nd->ldf + e];
        s += (fi - nd->f[(size_t)j * nd->ldf + e]) * (fi - nd->f[(size_t)l * nd->ldf + e]);
      }
      return s;
    }
    case TPLVM_COV_TRANSITION: {
      double dt = nd->t[j] - nd->t[l];
      int same = nd->set[j] >= 0 && nd->set[j] == nd->set[l];
      return same ? 1.0 - exp(-nd->beta * dt * dt) : 1.0;
    }
    case TPLVM_COV_SUM:
      return ref_cov_node(c, nd->a, i, j, l) + ref_cov_node(c, nd->b, i, j, l);
    case TPLVM_COV_PRODUCT:
      return ref_cov_node(c, nd->a, i, j, l) * ref_cov_node(c, nd->b, i, j, l);
    default: fail_msg("unknown covariance node"); return 0.0;
  }
}
static double ref_cov(const tplvm_lle_cov *c, int i, int j, int l) {
  return ref_cov_node(c, c->n_nodes - 1, i, j, l);
}

/* Brute force: the k points j != i of smallest C_jj(i), in increasing order (ties: lower
   index first). */
static void ref_neighbours(int n, const tplvm_lle_cov *c, int i, int k, int *out) {
  double *d = dalloc((size_t)n);
  char *used = (char *)calloc((size_t)n, 1);
  int a, j;
  assert_non_null(used);
  for (j = 0; j < n; ++j) d[j] = ref_cov(c, i, j, j);
  used[i] = 1;
  for (a = 0; a < k; ++a) {
    int best = -1;
    for (j = 0; j < n; ++j)
      if (!used[j] && (best < 0 || d[j] < d[best])) best = j;
    out[a] = best;
    used[best] = 1;
  }
  free(d);
  free(used);
}

/* A x = b by Gauss-Jordan elimination with full pivoting in long double (A, b destroyed; x in
   b): a different algorithm and precision from the library's. */
static int ref_solve(int k, double *A, double *b) {
  long double *M = (long double *)malloc((size_t)k * (k + 1) * sizeof(long double));
  int *col = ialloc((size_t)k), c, r, j, pr, pc;
  assert_non_null(M);
  for (r = 0; r < k; ++r) {
    for (j = 0; j < k; ++j) M[r * (k + 1) + j] = A[r * k + j];
    M[r * (k + 1) + k] = b[r];
  }
  for (j = 0; j < k; ++j) col[j] = j;
  for (c = 0; c < k; ++c) {
    long double best = 0.0L, t;
    pr = pc = c;
    for (r = c; r < k; ++r)
      for (j = c; j < k; ++j)
        if (fabsl(M[r * (k + 1) + j]) > best) { best = fabsl(M[r * (k + 1) + j]); pr = r; pc = j; }
    if (best == 0.0L) { free(M); free(col); return -1; }
    for (j = 0; j <= k; ++j) { /* rows */
      t = M[c * (k + 1) + j]; M[c * (k + 1) + j] = M[pr * (k + 1) + j]; M[pr * (k + 1) + j] = t;
    }
    for (r = 0; r < k; ++r) { /* columns */
      t = M[r * (k + 1) + c]; M[r * (k + 1) + c] = M[r * (k + 1) + pc]; M[r * (k + 1) + pc] = t;
    }
    j = col[c]; col[c] = col[pc]; col[pc] = j;
    for (r = 0; r < k; ++r) {
      long double f;
      if (r == c) continue;
      f = M[r * (k + 1) + c] / M[c * (k + 1) + c];
      for (j = c; j <= k; ++j) M[r * (k + 1) + j] -= f * M[c * (k + 1) + j];
    }
  }
  for (r = 0; r < k; ++r) b[col[r]] = (double)(M[r * (k + 1) + k] / M[r * (k + 1) + r]);
  free(M);
  free(col);
  return 0;
}

/* Is the symmetric k x k matrix positive definite (plain Cholesky on a copy)? */
static int ref_is_pd(int k, const double *A) {
  double *L = dalloc((size_t)k * k);
  int i, j, m, ok = 1;
  memcpy(L, A, (size_t)k * k * sizeof(double));
  for (j = 0; j < k && ok; ++j) {
    double s = L[j * k + j];
    for (m = 0; m < j; ++m) s -= L[j * k + m] * L[j * k + m];
    if (!(s > 0.0)) { ok = 0; break; }
    L[j * k + j] = sqrt(s);
    for (i = j + 1; i < k; ++i) {
      double t = L[i * k + j];
      for (m = 0; m < j; ++m) t -= L[i * k + m] * L[j * k + m];
      L[i * k + j] = t / L[j * k + j];
    }
  }
  free(L);
  return ok;
}

/* Weights of point i on the neighbours nb (k): (C + r tr(C)/K I + 1e-14 tr(C) I) w = 1, then
   w / sum(w) (the header's regulariser, with K max|C_jl| for tr(C) when tr(C) <= 0; the
   1e-14 tr(C) term is the implementation's guard).
   pd (optional) gets whether the regularised matrix is positive definite. */
static void ref_row_weights(const tplvm_lle_cov *c, int i, const int *nb, int k, double reg,
                            double *w, int *pd) {
  double *A = dalloc((size_t)k * k), tr = 0.0, tot = 0.0;
  int a, b;
  for (a = 0; a < k; ++a)
    for (b = 0; b < k; ++b) A[a * k + b] = ref_cov(c, i, nb[a], nb[b]);
  for (a = 0; a < k; ++a) tr += A[a * k + a];
  if (!(tr > 0.0)) /* the header: K max|C_jl| stands in for a non-positive trace */
    for (a = 0; a < k * k; ++a)
      if (k * fabs(A[a]) > tr) tr = k * fabs(A[a]);
  for (a = 0; a < k; ++a) A[a * k + a] += reg * tr / k + 1e-14 * tr;
  if (pd) *pd = ref_is_pd(k, A);
  for (a = 0; a < k; ++a) w[a] = 1.0;
  assert_int_equal(ref_solve(k, A, w), 0);
  for (a = 0; a < k; ++a) tot += w[a];
  for (a = 0; a < k; ++a) w[a] /= tot;
  free(A);
}

typedef struct wcheck {
  double werr;     /* max_i |w_i - ref_i|_inf / max(1, |ref_i|_inf) */
  double sumerr;   /* max_i |sum w_i - 1| */
  int nbr_diff;    /* rows whose neighbour list differs from the brute force */
  int order_bad;   /* rows whose C_jj(i) are not non-decreasing */
  int kset_bad;    /* rows whose C_jj(i) are not the k smallest (as a multiset) */
  int not_pd;      /* rows whose regularised matrix is not PD (test data unfit) */
  int bad_index;   /* neighbour index out of range, equal to i or repeated */
} wcheck;

/* Compare the library's nbr/w (n x k) with the reference. Weights are recomputed on the
   library's neighbours so a tie resolved differently does not cascade. */
static wcheck check_weights(int n, const tplvm_lle_cov *c, int k, double reg, const int *nbr,
                            const double *w) {
  wcheck r;
  int *rn = ialloc((size_t)k), i, a, b;
  double *rw = dalloc((size_t)k), *dl = dalloc((size_t)n), *dr = dalloc((size_t)k);
  memset(&r, 0, sizeof r);
  for (i = 0; i < n; ++i) {
    const int *nb = nbr + (size_t)i * k;
    const double *wi = w + (size_t)i * k;
    double s = 0.0, mx = 1.0, e = 0.0;
    int pd, diff = 0, bad = 0;
    for (a = 0; a < k; ++a) {
      if (nb[a] < 0 || nb[a] >= n || nb[a] == i) bad = 1;
      for (b = 0; b < a; ++b)
        if (nb[b] == nb[a]) bad = 1;
    }
    if (bad) { r.bad_index++; continue; }
    ref_neighbours(n, c, i, k, rn);
    for (a = 0; a < k; ++a) diff |= rn[a] != nb[a];
    r.nbr_diff += diff;
    for (a = 0; a < k; ++a) dl[a] = ref_cov(c, i, nb[a], nb[a]);
    for (a = 1; a < k; ++a)
      if (dl[a] < dl[a - 1]) { r.order_bad++; break; }
    for (a = 0; a < k; ++a) dr[a] = ref_cov(c, i, rn[a], rn[a]);
    for (a = 0; a < k; ++a) /* both lists sorted: the multisets agree elementwise */
      if (dl[a] != dr[a]) { r.kset_bad++; break; }
    ref_row_weights(c, i, nb, k, reg, rw, &pd);
    r.not_pd += !pd;
    for (a = 0; a < k; ++a) {
      s += wi[a];
      if (fabs(rw[a]) > mx) mx = fabs(rw[a]);
    }
    for (a = 0; a < k; ++a)
      if (!(fabs(wi[a] - rw[a]) <= e)) e = fabs(wi[a] - rw[a]);
    if (e != e) e = HUGE_VAL;
    if (e / mx > r.werr) r.werr = e / mx;
    if (!(fabs(s - 1.0) <= r.sumerr)) r.sumerr = fabs(s - 1.0);
  }
  free(rn); free(rw); free(dl); free(dr);
  return r;
}

static void cov_euclid(tplvm_lle_cov *c, const double *f, size_t ldf, int dim) {
  memset(c, 0, sizeof *c);
  c->n_nodes = 1;
  c->node[0].type = TPLVM_COV_EUCLIDEAN;
  c->node[0].f = f;
  c->node[0].ldf = ldf;
  c->node[0].dim = dim;
}

/* cos/sin phase features (Eqs. 7, 8) as two one-column EUCLIDEAN nodes of an n x ldf matrix,
   summed: the chord distance 2 - 2 cos(phi_i - phi_j) on the circle. */
static void cov_phase(tplvm_lle_cov *c, const double *cs, size_t ldf) {
  memset(c, 0, sizeof *c);
  c->n_nodes = 3;
  c->node[0].type = TPLVM_COV_EUCLIDEAN; c->node[0].f = cs; c->node[0].ldf = ldf;
  c->node[0].dim = 1;
  c->node[1].type = TPLVM_COV_EUCLIDEAN; c->node[1].f = cs + 1; c->node[1].ldf = ldf;
  c->node[1].dim = 1;
  c->node[2].type = TPLVM_COV_SUM; c->node[2].a = 0; c->node[2].b = 1;
}

static void run_weights(const tplvm_context *ctx, int n, const tplvm_lle_cov *c, int k,
                        double reg, int *nbr, double *w) {
  tplvm_result r = tplvm_lle_weights(ctx, n, c, k, reg, nbr, w);
  if (r != TPLVM_OK) fail_msg("tplvm_lle_weights(n %d, k %d, reg %g): %d (%s)", n, k, reg,
                              (int)r, tplvm_result_string(r));
}

/* ---- 1. weights against the brute force and the dense solve ------------------------------- */

static void test_weights_reference(void **state) {
  static const int NS[4] = {10, 17, 25, 40};
  static const double REGS[3] = {-1.0, 1e-2, 0.0};
  test_rng rng = {0x11eull};
  double worst_w = 0.0, worst_s = 0.0, worst_wreg[2] = {0.0, 0.0};
  int cases = 0, ni, dim, k, ri, i, e, nbr_diff = 0, order_bad = 0, bad_index = 0, not_pd = 0;
  (void)state;
  for (ni = 0; ni < 4; ++ni)
    for (dim = 1; dim <= 5; ++dim)
      for (k = 2; k <= 8; ++k) {
        int n = NS[ni];
        size_t ldf = (size_t)dim + 2;
        double *f, *w;
        int *nbr;
        if (k >= n) continue;
        f = dalloc((size_t)n * ldf);
        w = dalloc((size_t)n * k);
        nbr = ialloc((size_t)n * k);
        for (i = 0; i < n; ++i) {
          for (e = 0; e < dim; ++e) f[i * ldf + e] = 2.0 * test_normal(&rng) + e;
          f[i * ldf + dim] = NAN; /* padding beyond dim is never read */
          f[i * ldf + dim + 1] = INFINITY;
        }
        for (ri = 0; ri < 3; ++ri) {
          tplvm_lle_cov c;
          test_alloc al;
          tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
          double reg = REGS[ri];
          wcheck r;
          if (reg == 0.0 && k > dim) continue; /* unregularised only where C has full rank */
          cov_euclid(&c, f, ldf, dim);
          run_weights(&ctx, n, &c, k, reg, nbr, w);
          assert_int_equal(al.live, 0);
          r = check_weights(n, &c, k, reg < 0.0 ? 1e-3 : reg, nbr, w);
          cases++;
          if (r.werr > 1e-10)
            print_error("weights n %d D %d K %d reg %g: error %.3g\n", n, dim, k, reg, r.werr);
          if (r.nbr_diff)
            print_error("neighbours n %d D %d K %d: %d rows differ from brute force\n", n, dim,
                        k, r.nbr_diff);
          if (r.werr > worst_w) worst_w = r.werr;
          if (r.sumerr > worst_s) worst_s = r.sumerr;
          if (ri < 2 && k > dim && r.werr > worst_wreg[0]) worst_wreg[0] = r.werr;
          if (ri < 2 && k <= dim && r.werr > worst_wreg[1]) worst_wreg[1] = r.werr;
          nbr_diff += r.nbr_diff;
          order_bad += r.order_bad;
          bad_index += r.bad_index;
          not_pd += r.not_pd;
        }
        free(f); free(w); free(nbr);
      }
  printf("  lle weights (EUCLIDEAN, n 10-40, D 1-5, K 2-8, reg default/1e-2/0): %d cases;"
         " weights vs dense solve %.2g (K > D %.2g, K <= D %.2g), |sum - 1| %.2g,"
         " neighbour rows differing from brute force %d\n",
         cases, worst_w, worst_wreg[0], worst_wreg[1], worst_s, nbr_diff);
  assert_int_equal(bad_index, 0);
  assert_int_equal(nbr_diff, 0);
  assert_int_equal(order_bad, 0);
  assert_int_equal(not_pd, 0);
  CHECK_LE(worst_s, 1e-12, "rows sum to one");
  CHECK_LE(worst_w, 1e-10, "weights vs dense solve");
}

/* Ties: points of an integer grid (many equal distances). The neighbours are still the K
   smallest C_jj(i) (as a multiset), listed in non-decreasing order, and the weights match. */
static void test_weights_ties(void **state) {
  double f[36 * 2], w[36 * 8];
  int nbr[36 * 8], i, k;
  (void)state;
  for (i = 0; i < 36; ++i) {
    f[2 * i] = (double)(i % 6);
    f[2 * i + 1] = (double)(i / 6);
  }
  for (k = 3; k <= 8; ++k) {
    tplvm_lle_cov c;
    wcheck r;
    cov_euclid(&c, f, 2, 2);
    run_weights(NULL, 36, &c, k, -1.0, nbr, w);
    r = check_weights(36, &c, k, 1e-3, nbr, w);
    assert_int_equal(r.bad_index, 0);
    assert_int_equal(r.order_bad, 0);
    assert_int_equal(r.kset_bad, 0);
    CHECK_LE(r.sumerr, 1e-12, "grid: rows sum to one");
    CHECK_LE(r.werr, 1e-10, "grid: weights vs dense solve");
  }
}

/* ---- 2. exact reconstruction on flats ----------------------------------------------------- */

static void test_exact_reconstruction(void **state) {
  static const int CASES[6][3] = {{2, 1, 2}, {3, 1, 2}, {4, 2, 3}, {5, 3, 4}, {3, 1, 3}, {5, 2, 4}};
  test_rng rng = {0xe8ac7ull};
  enum { N = 30 };
  int ci, i, e, a, b;
  double worst = 0.0, control = 0.0;
  (void)state;
  for (ci = 0; ci < 6; ++ci) {
    int D = CASES[ci][0], flat = CASES[ci][1], k = CASES[ci][2];
    double f[N * 5], t[N * 3], A[5 * 3], c0[5], w[N * 4];
    int nbr[N * 4];
    tplvm_lle_cov c;
    for (e = 0; e < D; ++e) {
      c0[e] = test_normal(&rng);
      for (a = 0; a < flat; ++a) A[e * flat + a] = test_normal(&rng);
    }
    for (i = 0; i < N; ++i) {
      for (a = 0; a < flat; ++a) t[i * flat + a] = 2.0 * test_uniform(&rng) - 1.0;
      for (e = 0; e < D; ++e) {
        double s = c0[e];
        for (a = 0; a < flat; ++a) s += A[e * flat + a] * t[i * flat + a];
        f[i * D + e] = s;
      }
    }
    cov_euclid(&c, f, (size_t)D, D);
    run_weights(NULL, N, &c, k, 1e-12, nbr, w);
    for (i = 0; i < N; ++i) {
      double res = 0.0, scale = 0.0, s = 0.0;
      for (e = 0; e < D; ++e) {
        double rec = 0.0;
        for (b = 0; b < k; ++b) rec += w[i * k + b] * f[nbr[i * k + b] * D + e];
        res += (f[i * D + e] - rec) * (f[i * D + e] - rec);
      }
      for (b = 0; b < k; ++b) {
        double d2 = 0.0;
        for (e = 0; e < D; ++e)
          d2 += (f[i * D + e] - f[nbr[i * k + b] * D + e]) * (f[i * D + e] - f[nbr[i * k + b] * D + e]);
        if (d2 > scale) scale = d2;
        s += w[i * k + b];
      }
      res = sqrt(res / scale);
      if (!(res <= worst)) worst = res;
      CHECK_LE(fabs(s - 1.0), 1e-12, "flat: rows sum to one");
    }
  }
  { /* control: points on a circle are not affine combinations of 2 neighbours */
    double f[N * 2], w[N * 2];
    int nbr[N * 2];
    tplvm_lle_cov c;
    for (i = 0; i < N; ++i) {
      f[2 * i] = cos(6.283185307179586 * i / N);
      f[2 * i + 1] = sin(6.283185307179586 * i / N);
    }
    cov_euclid(&c, f, 2, 2);
    run_weights(NULL, N, &c, 2, 1e-12, nbr, w);
    for (i = 0; i < N; ++i) {
      double rx = f[2 * i] - w[2 * i] * f[2 * nbr[2 * i]] - w[2 * i + 1] * f[2 * nbr[2 * i + 1]];
      double ry = f[2 * i + 1] - w[2 * i] * f[2 * nbr[2 * i] + 1] -
                  w[2 * i + 1] * f[2 * nbr[2 * i + 1] + 1];
      double d2 = (f[2 * i] - f[2 * nbr[2 * i]]) * (f[2 * i] - f[2 * nbr[2 * i]]) +
                  (f[2 * i + 1] - f[2 * nbr[2 * i] + 1]) * (f[2 * i + 1] - f[2 * nbr[2 * i] + 1]);
      double res = sqrt((rx * rx + ry * ry) / d2);
      if (res > control) control = res;
    }
  }
  printf("  exact reconstruction on flats (K = dim + 1, + 2; reg 1e-12): largest relative"
         " residual %.2g (circle control, K = 2: %.2g)\n", worst, control);
  CHECK_LE(worst, 1e-6, "affine reconstruction residual");
  CHECK_LE(1e-3, control, "circle control residual");
}

/* ---- 3. covariances ------------------------------------------------------------------------ */

static double circ_dist(double a, double b) {
  double d = fmod(fabs(a - b), 6.283185307179586);
  return d > 3.141592653589793 ? 6.283185307179586 - d : d;
}

static void test_phase_covariance(void **state) {
  enum { N = 24, K = 4 };
  test_rng rng = {0x9ba5eull};
  double phi[N], cs[N * 3], w[N * K], worst = 0.0;
  int nbr[N * K], i, a, b, variant, cos_ambiguous = 0;
  (void)state;
  for (i = 0; i < N; ++i) { /* a circle of phases, jittered so no distances tie */
    phi[i] = 6.283185307179586 * (i + 0.2 * (test_uniform(&rng) - 0.5)) / N + 0.1;
    cs[3 * i] = cos(phi[i]);
    cs[3 * i + 1] = sin(phi[i]);
    cs[3 * i + 2] = NAN; /* not a feature */
  }
  for (variant = 0; variant < 3; ++variant) {
    tplvm_lle_cov c;
    wcheck r;
    if (variant == 0) cov_phase(&c, cs, 3);
    else cov_euclid(&c, cs + (variant - 1), 3, 1); /* cos only (Eq. 7), sin only (Eq. 8) */
    run_weights(NULL, N, &c, K, -1.0, nbr, w);
    r = check_weights(N, &c, K, 1e-3, nbr, w);
    assert_int_equal(r.bad_index, 0);
    assert_int_equal(r.nbr_diff, 0);
    assert_int_equal(r.order_bad, 0);
    CHECK_LE(r.sumerr, 1e-12, "phase: rows sum to one");
    CHECK_LE(r.werr, 1e-10, "phase: weights vs dense solve");
    if (r.werr > worst) worst = r.werr;
    if (variant == 0) { /* closed form: the neighbours are i +- 1, i +- 2 on the circle, ordered
                           by circular distance */
      for (i = 0; i < N; ++i) {
        int want[4] = {(i + 1) % N, (i + N - 1) % N, (i + 2) % N, (i + N - 2) % N};
        for (a = 0; a < K; ++a) {
          int found = 0;
          for (b = 0; b < K; ++b) found |= nbr[i * K + b] == want[a];
          if (!found) fail_msg("phase: point %d lacks its phase neighbour %d", i, want[a]);
        }
        for (a = 1; a < K; ++a)
          assert_true(circ_dist(phi[i], phi[nbr[i * K + a - 1]]) <=
                      circ_dist(phi[i], phi[nbr[i * K + a]]));
      }
    } else if (variant == 1) { /* cos alone cannot tell phi from -phi: some rows differ */
      for (i = 0; i < N; ++i)
        for (a = 0; a < K; ++a)
          if (circ_dist(phi[i], phi[nbr[i * K + a]]) > 2.5 * 6.283185307179586 / N) {
            cos_ambiguous++;
            break;
          }
    }
  }
  printf("  phase covariance (cos+sin, cos, sin; N %d, K %d): phase neighbours found, weights vs"
         " dense solve %.2g; cos alone picks mirrored phases in %d rows\n", N, K, worst,
         cos_ambiguous);
  assert_true(cos_ambiguous > 0);
}

/* TRANSITION (Eq. 6) combined with EUCLIDEAN terms by SUM and PRODUCT, nested, in either
   child order, and alone. The transition matrix is not positive semi-definite (C_jj = 0 for a
   member of a set, C_jl = 1 to a non-member), so many of these local covariances are
   indefinite (counted and printed); the header solves them by pivoted elimination. PRODUCT
   with TRANSITION and TRANSITION alone give C_jj = 0 to every set member: the neighbours tie
   and the trace is 0 (K max|C_jl| stands in), so only the multiset of C_jj(i) is compared
   there. The same trees with no transition sets (every set -1) show that the sets matter. */
typedef struct trans_case {
  const char *name;
  int tree;
  double sy, sz, reg;
  int ties;
} trans_case;

static void build_trans_tree(tplvm_lle_cov *c, int tree, const double *y, const double *z,
                             const double *t, const int *set) {
  tplvm_cov_node eu, tr, ez;
  memset(c, 0, sizeof *c);
  memset(&eu, 0, sizeof eu);
  memset(&tr, 0, sizeof tr);
  memset(&ez, 0, sizeof ez);
  eu.type = TPLVM_COV_EUCLIDEAN; eu.f = y; eu.ldf = 2; eu.dim = 2;
  ez.type = TPLVM_COV_EUCLIDEAN; ez.f = z; ez.ldf = 3; ez.dim = 2;
  tr.type = TPLVM_COV_TRANSITION; tr.t = t; tr.set = set; tr.beta = 4.0;
  switch (tree) {
    case 0: /* SUM(EUCLIDEAN, TRANSITION) */
      c->n_nodes = 3; c->node[0] = eu; c->node[1] = tr;
      c->node[2].type = TPLVM_COV_SUM; c->node[2].a = 0; c->node[2].b = 1;
      break;
    case 1: /* SUM(TRANSITION, EUCLIDEAN), children listed the other way */
      c->n_nodes = 3; c->node[0] = tr; c->node[1] = eu;
      c->node[2].type = TPLVM_COV_SUM; c->node[2].a = 1; c->node[2].b = 0;
      break;
    case 2: /* PRODUCT(EUCLIDEAN, TRANSITION) */
      c->n_nodes = 3; c->node[0] = eu; c->node[1] = tr;
      c->node[2].type = TPLVM_COV_PRODUCT; c->node[2].a = 0; c->node[2].b = 1;
      break;
    case 3: /* SUM(PRODUCT(EUCLIDEAN_y, TRANSITION), EUCLIDEAN_z) */
      c->n_nodes = 5; c->node[0] = eu; c->node[1] = tr;
      c->node[2].type = TPLVM_COV_PRODUCT; c->node[2].a = 0; c->node[2].b = 1;
      c->node[3] = ez;
      c->node[4].type = TPLVM_COV_SUM; c->node[4].a = 2; c->node[4].b = 3;
      break;
    case 4: /* PRODUCT(EUCLIDEAN_z, SUM(TRANSITION, EUCLIDEAN_y)) */
      c->n_nodes = 5; c->node[0] = eu; c->node[1] = tr;
      c->node[2].type = TPLVM_COV_SUM; c->node[2].a = 1; c->node[2].b = 0;
      c->node[3] = ez;
      c->node[4].type = TPLVM_COV_PRODUCT; c->node[4].a = 3; c->node[4].b = 2;
      break;
    default: /* TRANSITION alone */
      c->n_nodes = 1; c->node[0] = tr;
      break;
  }
}

static void trans_data(double sy, double sz, double *y, double *z, double *t, int *set,
                       int *noset, int n) {
  test_rng rng = {0x7a45ull};
  int i;
  for (i = 0; i < n; ++i) {
    y[2 * i] = sy * test_uniform(&rng);
    y[2 * i + 1] = sy * test_uniform(&rng);
    z[3 * i] = sz * test_uniform(&rng);
    z[3 * i + 1] = sz * test_uniform(&rng);
    z[3 * i + 2] = NAN; /* padding */
    t[i] = 0.1 * i + 0.013 * (i * i % 7);
    set[i] = (i >= 4 && i <= 11) ? 0 : (i >= 17 && i <= 24) ? 1 : -1;
    noset[i] = -1;
  }
}

static void test_transition_covariance(void **state) {
  enum { N = 30, K = 5 };
  static const trans_case CASES[8] = {
    {"SUM(EUCLIDEAN, TRANSITION)", 0, 3.0, 1.0, -1.0, 0},
    {"SUM(EUCLIDEAN, TRANSITION), reg 1", 0, 10.0, 1.0, 1.0, 0},
    {"SUM(TRANSITION, EUCLIDEAN)", 1, 30.0, 1.0, 0.3, 0},
    {"PRODUCT(EUCLIDEAN, TRANSITION)", 2, 3.0, 1.0, -1.0, 1},
    {"SUM(PRODUCT(EUCLIDEAN, TRANSITION), EUCLIDEAN)", 3, 3.0, 30.0, 0.3, 0},
    {"SUM(PRODUCT(EUCLIDEAN, TRANSITION), EUCLIDEAN), reg 1e-3", 3, 3.0, 3.0, -1.0, 0},
    {"PRODUCT(EUCLIDEAN, SUM(TRANSITION, EUCLIDEAN))", 4, 10.0, 3.0, 1.0, 0},
    {"TRANSITION alone", 5, 1.0, 1.0, -1.0, 1},
  };
  double y[N * 2], z[N * 3], t[N], w[N * K], w0[N * K], worst = 0.0;
  int set[N], noset[N], nbr[N * K], nbr0[N * K], i, ci, indefinite = 0;
  (void)state;
  for (ci = 0; ci < 8; ++ci) {
    const trans_case *tc = &CASES[ci];
    tplvm_lle_cov c, c0;
    wcheck r;
    double moved = 0.0, reg = tc->reg < 0.0 ? 1e-3 : tc->reg;
    int changed = 0;
    trans_data(tc->sy, tc->sz, y, z, t, set, noset, N);
    build_trans_tree(&c, tc->tree, y, z, t, set);
    build_trans_tree(&c0, tc->tree, y, z, t, noset);
    run_weights(NULL, N, &c, K, tc->reg, nbr, w);
    r = check_weights(N, &c, K, reg, nbr, w);
    if (r.bad_index || (!tc->ties && r.nbr_diff) || r.kset_bad || r.order_bad ||
        r.werr > 1e-10 || r.sumerr > 1e-12)
      fail_msg("%s: bad index %d, rows differing from brute force %d, not the K smallest %d,"
               " order %d, weights %.3g, sums %.3g", tc->name, r.bad_index, r.nbr_diff,
               r.kset_bad, r.order_bad, r.werr, r.sumerr);
    if (r.werr > worst) worst = r.werr;
    indefinite += r.not_pd;
    for (i = 0; i < N * K; ++i)
      if (set[nbr[i]] < 0 && tc->ties) /* C_jj = 0 for members: they come first */
        fail_msg("%s: a non-member is a neighbour", tc->name);
    printf("  %s (N %d, K %d, reg %g): weights vs dense solve %.2g, %d indefinite rows",
           tc->name, N, K, reg, r.werr, r.not_pd);
    if (tc->tree != 5) {
      run_weights(NULL, N, &c0, K, tc->reg, nbr0, w0);
      r = check_weights(N, &c0, K, reg, nbr0, w0);
      if (r.nbr_diff || r.werr > 1e-10) fail_msg("%s without sets: reference mismatch", tc->name);
      for (i = 0; i < N * K; ++i) {
        if (nbr[i] != nbr0[i]) changed++;
        else if (fabs(w[i] - w0[i]) > moved) moved = fabs(w[i] - w0[i]);
      }
      printf("; against no sets %d neighbour slots changed, weights moved up to %.2g", changed,
             moved);
      CHECK_LE(1e-3, moved + changed, tc->name);
    }
    printf("\n");
  }
  printf("  transition trees: largest weight error %.2g, %d indefinite local covariances\n",
         worst, indefinite);
  assert_true(indefinite > 0); /* the pivoted solve was exercised */
}

/* Regression (fixed in 0.3.0): for point 0 of the 1-D features {0, 0.1, 0.2, 5} with frames
   0, 1, 2 in one set (t = 0, 1, 2, beta 1), SUM(EUCLIDEAN, TRANSITION) and K = 2 give
   C = [[0.01, 0.652], [0.652, 0.04]] (tr C = 0.05, det < 0, no point coincides); the weights
   solve (C + r tr(C)/K I) w = 1. A Cholesky-based solve rejected it as duplicate points. */
static void test_transition_indefinite(void **state) {
  static const double F4[4] = {0.0, 0.1, 0.2, 5.0}, T4[4] = {0.0, 1.0, 2.0, 3.0};
  static const int S4[4] = {0, 0, 0, -1};
  double w[8], rw[2];
  int nbr[8], nb0[2] = {1, 2}, a, pd;
  tplvm_lle_cov c;
  tplvm_result r;
  (void)state;
  memset(&c, 0, sizeof c);
  c.n_nodes = 3;
  c.node[0].type = TPLVM_COV_EUCLIDEAN; c.node[0].f = F4; c.node[0].ldf = 1; c.node[0].dim = 1;
  c.node[1].type = TPLVM_COV_TRANSITION; c.node[1].t = T4; c.node[1].set = S4;
  c.node[1].beta = 1.0;
  c.node[2].type = TPLVM_COV_SUM; c.node[2].a = 0; c.node[2].b = 1;
  ref_row_weights(&c, 0, nb0, 2, 1e-3, rw, &pd);
  assert_false(pd);
  CHECK_LE(fabs(ref_cov(&c, 0, 1, 2) - (0.02 + 1.0 - exp(-1.0))), 1e-15, "C_12(0) closed form");
  r = tplvm_lle_weights(NULL, 4, &c, 2, -1.0, nbr, w);
  printf("  indefinite SUM(EUCLIDEAN, TRANSITION), 4 points, K 2: C(0) = [[%.4g, %.4g], [., %.4g]],"
         " dense solve w = (%.6g, %.6g); library: %s, w = (%.6g, %.6g)\n", ref_cov(&c, 0, 1, 1),
         ref_cov(&c, 0, 1, 2), ref_cov(&c, 0, 2, 2), rw[0], rw[1], tplvm_result_string(r),
         r == TPLVM_OK ? w[0] : NAN, r == TPLVM_OK ? w[1] : NAN);
  assert_int_equal(r, TPLVM_OK);
  assert_true(nbr[0] == 1 && nbr[1] == 2);
  for (a = 0; a < 2; ++a) CHECK_LE(fabs(w[a] - rw[a]), 1e-12, "indefinite weights");
}

/* ---- 4. errors ----------------------------------------------------------------------------- */

static void expect_lle_(const tplvm_lle_cov *c, int n, int k, double reg, tplvm_result want,
                        int line) {
  enum { CAP = 64 * 8 };
  int nbr[CAP], i;
  double w[CAP];
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_result r;
  for (i = 0; i < CAP; ++i) { nbr[i] = NBR_SENTINEL; w[i] = W_SENTINEL; }
  r = tplvm_lle_weights(&ctx, n, c, k, reg, nbr, w);
  for (i = 0; i < CAP; ++i)
    if (nbr[i] != NBR_SENTINEL || w[i] != W_SENTINEL) break;
  if (r != want || i < CAP || al.live != 0) {
    print_error("lle_weights (line %d): got %d (%s), want %d; outputs %s; %ld live blocks\n",
                line, (int)r, tplvm_result_string(r), (int)want,
                i < CAP ? "CHANGED" : "untouched", al.live);
    _fail(__FILE__, line);
  }
}
#define EXPECT_LLE(c, n, k, reg, want) expect_lle_((c), (n), (k), (reg), (want), __LINE__)

static void test_weights_errors(void **state) {
  enum { N = 20 };
  test_rng rng = {0xbadull};
  double f[N * 3], f10[N * 3], fd[N * 3], fn[N * 3], t[N], tn[N];
  int set[N], i, nbr[N * N];
  double w[N * N];
  tplvm_lle_cov good, c, tc;
  tplvm_cov_node eu, tr;
  (void)state;
  for (i = 0; i < N * 3; ++i) f[i] = test_normal(&rng);
  for (i = 0; i < N * 3; ++i) f10[i] = 10.0 * f[i]; /* Euclidean term dominates: PD */
  for (i = 0; i < N; ++i) { t[i] = 0.1 * i; set[i] = i < 10 ? 0 : -1; }
  cov_euclid(&good, f, 3, 3);
  memset(&eu, 0, sizeof eu);
  eu = good.node[0];
  memset(&tr, 0, sizeof tr);
  tr.type = TPLVM_COV_TRANSITION; tr.t = t; tr.set = set; tr.beta = 2.0;
  memset(&tc, 0, sizeof tc);
  tc.n_nodes = 3; tc.node[0] = eu; tc.node[0].f = f10; tc.node[1] = tr;
  tc.node[2].type = TPLVM_COV_SUM; tc.node[2].a = 0; tc.node[2].b = 1;
  /* the valid calls succeed */
  assert_int_equal(tplvm_lle_weights(NULL, N, &good, 3, -1.0, nbr, w), TPLVM_OK);
  assert_int_equal(tplvm_lle_weights(NULL, N, &tc, 3, 1.0, nbr, w), TPLVM_OK);
  assert_int_equal(tplvm_lle_weights(NULL, N, &good, N - 1, -1.0, nbr, w), TPLVM_OK);
  assert_int_equal(tplvm_lle_weights(NULL, 2, &good, 1, -1.0, nbr, w), TPLVM_OK);
  assert_true(nbr[0] == 1 && nbr[1] == 0 && w[0] == 1.0 && w[1] == 1.0);
  /* neighbour counts */
  EXPECT_LLE(&good, N, N, -1.0, TPLVM_ERR_INVALID_NEIGHBOURS);
  EXPECT_LLE(&good, N, N + 3, -1.0, TPLVM_ERR_INVALID_NEIGHBOURS);
  EXPECT_LLE(&good, N, 0, -1.0, TPLVM_ERR_INVALID_NEIGHBOURS);
  EXPECT_LLE(&good, N, -2, -1.0, TPLVM_ERR_INVALID_NEIGHBOURS);
  EXPECT_LLE(&good, 2, 2, -1.0, TPLVM_ERR_INVALID_NEIGHBOURS);
  /* too few points, NULL pointers */
  EXPECT_LLE(&good, 1, 1, -1.0, TPLVM_ERR_TOO_FEW_POINTS);
  EXPECT_LLE(&good, 0, 1, -1.0, TPLVM_ERR_TOO_FEW_POINTS);
  EXPECT_LLE(&good, -3, 1, -1.0, TPLVM_ERR_TOO_FEW_POINTS);
  EXPECT_LLE(NULL, N, 3, -1.0, TPLVM_ERR_NULL_ARGUMENT);
  for (i = 0; i < N * N; ++i) { nbr[i] = NBR_SENTINEL; w[i] = W_SENTINEL; }
  assert_int_equal(tplvm_lle_weights(NULL, N, &good, 3, -1.0, NULL, w), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_lle_weights(NULL, N, &good, 3, -1.0, nbr, NULL),
                   TPLVM_ERR_NULL_ARGUMENT);
  for (i = 0; i < N * N; ++i) assert_true(nbr[i] == NBR_SENTINEL && w[i] == W_SENTINEL);
  /* regulariser not finite */
  EXPECT_LLE(&good, N, 3, NAN, TPLVM_ERR_INVALID_REGULARISER);
  EXPECT_LLE(&good, N, 3, INFINITY, TPLVM_ERR_INVALID_REGULARISER);
  /* duplicate points: point 0's three nearest coincide with it (K = 3, and K = 1 for a pair) */
  memcpy(fd, f, sizeof f);
  for (i = 1; i < 4; ++i) memcpy(fd + 3 * i, fd, 3 * sizeof(double));
  cov_euclid(&c, fd, 3, 3);
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_DUPLICATE_POINTS);
  EXPECT_LLE(&c, N, 1, -1.0, TPLVM_ERR_DUPLICATE_POINTS);
  EXPECT_LLE(&c, N, 2, 0.5, TPLVM_ERR_DUPLICATE_POINTS);
  { /* with more neighbours than duplicates, tr C > 0: the regulariser copes */
    wcheck r;
    assert_int_equal(tplvm_lle_weights(NULL, N, &c, 5, -1.0, nbr, w), TPLVM_OK);
    r = check_weights(N, &c, 5, 1e-3, nbr, w);
    CHECK_LE(r.sumerr, 1e-12, "duplicates, K 5: sums");
    CHECK_LE(r.werr, 1e-10, "duplicates, K 5: weights");
  }
  /* non-finite features and times */
  memcpy(fn, f, sizeof f);
  fn[3 * 7 + 2] = NAN;
  cov_euclid(&c, fn, 3, 3);
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_NOT_FINITE);
  fn[3 * 7 + 2] = -INFINITY;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_NOT_FINITE);
  fn[3 * 7 + 2] = f[3 * 7 + 2];
  fn[3 * (N - 1) + 2] = NAN; /* last entry read */
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_NOT_FINITE);
  cov_euclid(&c, fn, 3, 2); /* ... but a NaN outside the dim columns is not a feature */
  assert_int_equal(tplvm_lle_weights(NULL, N, &c, 3, -1.0, nbr, w), TPLVM_OK);
  memcpy(tn, t, sizeof t);
  tn[N - 1] = NAN;
  c = tc; c.node[1].t = tn;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_NOT_FINITE);
  /* malformed trees */
  c = good; c.n_nodes = 0; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.n_nodes = -1; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.n_nodes = TPLVM_COV_MAX_NODES + 1;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].type = TPLVM_COV_TYPE_COUNT;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].type = (tplvm_cov_type)77;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].type = (tplvm_cov_type)-1;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].dim = 0; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].dim = -2; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].f = NULL; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = good; c.node[0].ldf = 2; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[1].beta = 0.0; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[1].beta = -1.0; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[1].beta = NAN; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[1].beta = INFINITY; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[1].set = NULL; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[1].t = NULL; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[2].a = 2; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE); /* self */
  c = tc; c.node[2].a = 5; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE); /* later */
  c = tc; c.node[2].a = -1; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  c = tc; c.node[2].b = 0; EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE); /* a == b */
  c = tc; c.node[2].type = TPLVM_COV_PRODUCT; c.node[2].b = 3;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  /* child used twice: node 2 = SUM(0, 1), node 3 = SUM(0, 2) */
  c = tc; c.n_nodes = 4;
  c.node[3].type = TPLVM_COV_SUM; c.node[3].a = 0; c.node[3].b = 2;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  /* an orphan node: node 0 unused by the root (node 1) */
  c = tc; c.n_nodes = 2; c.node[1] = eu;
  EXPECT_LLE(&c, N, 3, -1.0, TPLVM_ERR_INVALID_COVARIANCE);
  /* a root that is also a child cannot happen; a node after the root is ignored (n_nodes) */
  c = good; c.node[1].type = (tplvm_cov_type)99;
  assert_int_equal(tplvm_lle_weights(NULL, N, &c, 3, -1.0, nbr, w), TPLVM_OK);
}

static void test_weights_alloc_sweep(void **state) {
  enum { N = 25, K = 4 };
  test_rng rng = {0xa110cull};
  double f[N * 2], w[N * K], wref[N * K];
  int nbr[N * K], nref[N * K], i, failures = 0, done = 0;
  long k;
  tplvm_lle_cov c;
  (void)state;
  for (i = 0; i < N * 2; ++i) f[i] = test_normal(&rng);
  cov_euclid(&c, f, 2, 2);
  assert_int_equal(tplvm_lle_weights(NULL, N, &c, K, -1.0, nref, wref), TPLVM_OK);
  for (k = 1; k <= MAX_SWEEP && !done; ++k) {
    test_alloc al;
    tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
    tplvm_result r;
    for (i = 0; i < N * K; ++i) { nbr[i] = NBR_SENTINEL; w[i] = W_SENTINEL; }
    al.fail_at = k;
    r = tplvm_lle_weights(&ctx, N, &c, K, -1.0, nbr, w);
    assert_int_equal(al.live, 0);
    if (r < 0) {
      assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
      for (i = 0; i < N * K; ++i) assert_true(nbr[i] == NBR_SENTINEL && w[i] == W_SENTINEL);
      failures++;
    } else {
      assert_int_equal(r, TPLVM_OK);
      assert_memory_equal(nbr, nref, sizeof nref);
      assert_memory_equal(w, wref, sizeof wref);
      done = 1;
    }
  }
  assert_true(done);
  assert_true(failures >= 1);
  printf("  lle_weights: %d allocation failure(s) handled\n", failures);
}

/* ---- 5. the prior in the model ------------------------------------------------------------- */

enum { MN = 24, MD = 5, MK = 4, MSEQ = 12 };

typedef struct ll_data {
  double y[MN * MD], phase[MN * 2], x[MN * 3];
  int nbr_y[MN * MK], nbr_p[MN * MK];
  double w_y[MN * MK], w_p[MN * MK];
} ll_data;

/* Two sequences of 12 frames over one phase cycle each: Y from the phase plus noise; weights
   of dimension 0 from Y (Eq. 4), of dimension 1 from cos/sin phase (Eqs. 7, 8). */
static void make_ll_data(ll_data *L) {
  test_rng rng = {0x11a7aull};
  tplvm_lle_cov c;
  int i, j;
  for (i = 0; i < MN; ++i) {
    double ph = 6.283185307179586 * ((i % MSEQ) + 0.3 * (test_uniform(&rng) - 0.5)) / MSEQ;
    double off = i < MSEQ ? 0.0 : 0.4;
    L->phase[2 * i] = cos(ph);
    L->phase[2 * i + 1] = sin(ph);
    L->y[i * MD + 0] = cos(ph) + off;
    L->y[i * MD + 1] = sin(ph);
    L->y[i * MD + 2] = 0.5 * cos(2.0 * ph) - off;
    L->y[i * MD + 3] = 0.3 * sin(2.0 * ph);
    for (j = 0; j < MD; ++j) L->y[i * MD + j] += 0.05 * test_normal(&rng);
    for (j = 0; j < 3; ++j) L->x[i * 3 + j] = test_normal(&rng);
  }
  cov_euclid(&c, L->y, MD, MD);
  run_weights(NULL, MN, &c, MK, -1.0, L->nbr_y, L->w_y);
  cov_phase(&c, L->phase, 2);
  run_weights(NULL, MN, &c, MK, -1.0, L->nbr_p, L->w_p);
}

/* (1/s2) sum_c sum_i (x_ic - sum_j w_cij x_jc)^2 over the dimensions with tables, and its
   gradient added to g (n x q, optional), both written out from the definition. */
static double ref_prior(int n, int q, const double *x, const int *const *nb,
                        const double *const *w, int k, double s2, double *g) {
  double val = 0.0;
  int c, i, a, j;
  for (c = 0; c < q; ++c) {
    if (!nb[c]) continue;
    for (i = 0; i < n; ++i) {
      double r = x[i * q + c];
      for (a = 0; a < k; ++a) r -= w[c][i * k + a] * x[nb[c][i * k + a] * q + c];
      val += r * r / s2;
      if (g) { /* d r^2 / d x_jc = 2 r (delta_ij - sum_a w_ia [nb_ia = j]) */
        g[i * q + c] += 2.0 * r / s2;
        for (a = 0; a < k; ++a) {
          j = nb[c][i * k + a];
          g[j * q + c] -= 2.0 * r / s2 * w[c][i * k + a];
        }
      }
    }
  }
  return val;
}

static void rbf_white(tplvm_kernel *k, double t1, double t2, double t3) {
  assert_int_equal(tplvm_kernel_init_rbf_white(k, t1, t2, t3), TPLVM_OK);
}

static const int SEQ2[2] = {MSEQ, MSEQ};
static const int ACT2[2] = {0, 1};

static void ll_desc(tplvm_gplvm_desc *d, const ll_data *L, int q, const tplvm_kernel *k,
                    const int *const *nb, const double *const *w, double s2, int dyn) {
  memset(d, 0, sizeof *d);
  d->n = MN; d->d = MD; d->q = q; d->y = L->y; d->ldy = MD;
  d->kernel = k;
  d->ll_nbr = nb;
  d->ll_w = w;
  d->ll_k = nb ? MK : 0;
  d->ll_sigma2 = s2;
  if (dyn) {
    d->dynamics.n_sequences = 2;
    d->dynamics.seq_length = SEQ2;
    d->dynamics.seq_activity = dyn == 2 ? ACT2 : NULL;
    d->dynamics.n_activities = dyn == 2 ? 2 : 1;
  }
}

static tplvm_gplvm *make_model(const tplvm_context *ctx, const tplvm_gplvm_desc *d) {
  tplvm_gplvm *m = NULL;
  tplvm_result r = tplvm_gplvm_create(ctx, d, &m);
  if (r != TPLVM_OK) fail_msg("create: %d (%s)", (int)r, tplvm_result_string(r));
  return m;
}

static tplvm_real model_eval(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return HUGE_VAL;
  return f;
}

/* Objective and gradient: (with prior) - (without prior) at the same parameters equals the
   prior computed here, for q = 2 (both dimensions, dimension 1 NULL, dimension 0 NULL) and
   q = 3 (dimension 1 NULL), with and without dynamics, on every backend. */
static void test_prior_objective(void **state) {
  static ll_data L;
  tplvm_kernel k;
  test_rng rng = {0x0b7ull};
  double worst_f = 0.0, worst_g = 0.0, xq[MN * 3];
  int cfg, bi, i, cases = 0;
  (void)state;
  make_ll_data(&L);
  rbf_white(&k, 1.1, 0.9, 20.0);
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (cfg = 0; cfg < 10; ++cfg) {
      const int *nb[3];
      const double *ww[3];
      int q = cfg % 5 == 4 ? 3 : 2, dyn = cfg >= 5 ? 1 + (cfg % 2) : 0, np, pass;
      double s2 = 0.35;
      tplvm_gplvm_desc dA, dB;
      tplvm_gplvm *mA, *mB;
      test_alloc al;
      tplvm_context ctx = test_context(&al, BACKENDS[bi]);
      double *p, *gA, *gB, *gr;
      nb[0] = L.nbr_y; ww[0] = L.w_y;
      nb[1] = L.nbr_p; ww[1] = L.w_p;
      nb[2] = L.nbr_y; ww[2] = L.w_p; /* dimension 2: any valid table */
      switch (cfg % 5) {
        case 1: nb[1] = NULL; ww[1] = NULL; break;
        case 2: nb[0] = NULL; ww[0] = NULL; break;
        case 3: s2 = 2e-3; break; /* strong prior */
        case 4: nb[1] = NULL; ww[1] = NULL; break; /* q = 3, middle dimension free */
        default: break;
      }
      for (i = 0; i < MN * q; ++i) xq[i] = L.x[i];
      ll_desc(&dA, &L, q, &k, NULL, NULL, 0.0, dyn);
      ll_desc(&dB, &L, q, &k, nb, ww, s2, dyn);
      dA.x_init = dB.x_init = xq;
      mA = make_model(&ctx, &dA);
      mB = make_model(&ctx, &dB);
      np = tplvm_gplvm_num_params(mB);
      assert_int_equal(np, tplvm_gplvm_num_params(mA));
      p = dalloc((size_t)np); gA = dalloc((size_t)np); gB = dalloc((size_t)np);
      gr = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(mB, p), TPLVM_OK);
      for (pass = 0; pass < 2; ++pass) {
        double fA, fB, fB0, fr, ef, eg = 0.0, gs = 1.0;
        char where[160];
        if (pass == 1)
          for (i = 0; i < np; ++i) p[i] += (i < MN * q ? 0.3 : 0.1) * test_normal(&rng);
        al.calls = 0;
        assert_int_equal(tplvm_gplvm_objective(mA, p, &fA, gA), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(mB, p, &fB, gB), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(mB, p, &fB0, NULL), TPLVM_OK);
        assert_int_equal(al.calls, 0);
        memset(gr, 0, (size_t)np * sizeof(double));
        fr = ref_prior(MN, q, p, nb, ww, MK, s2, gr);
        ef = fabs((fB - fA) - fr) / fr;
        if (fabs((fB0 - fA) - fr) / fr > ef) ef = fabs((fB0 - fA) - fr) / fr;
        for (i = 0; i < np; ++i) {
          if (fabs(gA[i]) > gs) gs = fabs(gA[i]);
          if (fabs(gr[i]) > gs) gs = fabs(gr[i]);
        }
        for (i = 0; i < np; ++i) /* hyperparameter entries: gr is 0 there */
          if (!(fabs((gB[i] - gA[i]) - gr[i]) <= eg)) eg = fabs((gB[i] - gA[i]) - gr[i]);
        eg /= gs;
        sprintf(where, "cfg %d (q %d, dyn %d, s2 %g), %s, pass %d: with %.12g without %.12g"
                " prior %.12g", cfg, q, dyn, s2, BACKEND_NAMES[BACKENDS[bi]], pass, fB, fA, fr);
        CHECK_LE(ef, 1e-10, where);
        CHECK_LE(eg, 1e-10, where);
        assert_true(fr > 1e-3 * fabs(fA)); /* the prior is not lost in rounding */
        if (ef > worst_f) worst_f = ef;
        if (eg > worst_g) worst_g = eg;
        cases++;
      }
      free(p); free(gA); free(gB); free(gr);
      tplvm_gplvm_destroy(mA);
      tplvm_gplvm_destroy(mB);
      assert_int_equal(al.live, 0);
    }
  printf("  ll prior in the objective (%d evaluations; q 2/3, NULL dimensions, dynamics, %d"
         " backends): relative error of the value %.2g, of the gradient %.2g\n", cases,
         NBACKENDS, worst_f, worst_g);
}

/* Finite differences: the prior alone, with a NULL dimension, with GPDM dynamics (LL-GPDM,
   one and two activities), on every backend. */
static void test_prior_gradient_fd(void **state) {
  static ll_data L;
  tplvm_kernel k;
  double worst = 0.0;
  int cfg, bi, bad = 0;
  static const char *NAMES[5] = {"prior alone", "dimension 1 NULL", "LL-GPDM",
                                 "LL-GPDM, 2 activities, dimension 0 NULL",
                                 "LL-GPDM, strong prior"};
  (void)state;
  make_ll_data(&L);
  rbf_white(&k, 1.1, 0.9, 20.0);
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (cfg = 0; cfg < 5; ++cfg) {
      const int *nb[2];
      const double *ww[2];
      tplvm_gplvm_desc d;
      tplvm_gplvm *m;
      tplvm_gradient_info chk;
      test_alloc al;
      tplvm_context ctx = test_context(&al, BACKENDS[bi]);
      test_rng rng = {0xfd0ull + (uint64_t)cfg};
      double *p, f, xq[MN * 2];
      int np, i;
      nb[0] = L.nbr_y; ww[0] = L.w_y;
      nb[1] = L.nbr_p; ww[1] = L.w_p;
      if (cfg == 1) { nb[1] = NULL; ww[1] = NULL; }
      if (cfg == 3) { nb[0] = NULL; ww[0] = NULL; }
      for (i = 0; i < MN * 2; ++i) xq[i] = L.x[i];
      ll_desc(&d, &L, 2, &k, nb, ww, cfg == 4 ? 0.01 : 0.4, cfg < 2 ? 0 : (cfg == 3 ? 2 : 1));
      d.x_init = xq;
      m = make_model(&ctx, &d);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      for (i = 0; i < np; ++i) p[i] += (i < MN * 2 ? 0.2 : 0.1) * test_normal(&rng);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
      assert_int_equal(tplvm_check_gradient(NULL, model_eval, m, np, p, 0.0, 1e-6, &chk),
                       TPLVM_OK);
      if (!(chk.max_error <= 1e-6)) {
        print_error("gradient [%s, %s]: max_error %.3g > 1e-6, worst index %d of %d\n",
                    NAMES[cfg], BACKEND_NAMES[BACKENDS[bi]], chk.max_error, chk.worst_index, np);
        bad++;
      }
      if (chk.max_error > worst) worst = chk.max_error;
      free(p);
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
    }
  printf("  ll prior gradient checks: 5 cases x %d backends, %d failing, largest max_error"
         " %.2g\n", NBACKENDS, bad, worst);
  assert_int_equal(bad, 0);
}

/* sum_c |x_c - W_c x_c|^2 and the same relative to sum_c |x_c - mean(x_c)|^2 */
static void latent_residual(const double *x, int q, const int *const *nb,
                            const double *const *w, double *abs_res, double *rel_res) {
  double r2 = 0.0, v2 = 0.0;
  int c, i, a;
  for (c = 0; c < q; ++c) {
    double mu = 0.0;
    if (!nb[c]) continue;
    for (i = 0; i < MN; ++i) mu += x[i * q + c] / MN;
    for (i = 0; i < MN; ++i) {
      double r = x[i * q + c];
      for (a = 0; a < MK; ++a) r -= w[c][i * MK + a] * x[nb[c][i * MK + a] * q + c];
      r2 += r * r;
      v2 += (x[i * q + c] - mu) * (x[i * q + c] - mu);
    }
  }
  *abs_res = sqrt(r2);
  *rel_res = sqrt(r2 / v2);
}

/* A short fit from the same random start with no prior, a weak and a strong prior: the latent
   residuals |x_c - W_c x_c| shrink as the prior grows. */
static void test_prior_changes_fit(void **state) {
  static ll_data L;
  const int *nb[2];
  const double *ww[2];
  static const double S2[3] = {0.0, 1.0, 1e-3};
  double res[3], rel[3], start_abs, start_rel, x[MN * 2], xq[MN * 2];
  tplvm_lbfgs_param prm;
  int s, i;
  (void)state;
  make_ll_data(&L);
  nb[0] = L.nbr_y; ww[0] = L.w_y;
  nb[1] = L.nbr_p; ww[1] = L.w_p;
  for (i = 0; i < MN * 2; ++i) xq[i] = L.x[i];
  latent_residual(xq, 2, nb, ww, &start_abs, &start_rel);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = test_quick() ? 25 : 60;
  for (s = 0; s < 3; ++s) {
    tplvm_gplvm_desc d;
    tplvm_gplvm *m;
    tplvm_lbfgs_info rep;
    tplvm_result r;
    ll_desc(&d, &L, 2, NULL, s ? nb : NULL, s ? ww : NULL, S2[s], 0);
    d.x_init = xq;
    m = make_model(NULL, &d);
    r = tplvm_gplvm_fit(m, &prm, NULL, NULL, &rep);
    assert_true(r > 0);
    assert_int_equal(tplvm_gplvm_latent(m, x, 2), TPLVM_OK);
    latent_residual(x, 2, nb, ww, &res[s], &rel[s]);
    tplvm_gplvm_destroy(m);
  }
  printf("  fit (%d iterations) from a random start, sum_c |x_c - W_c x_c|: start %.3g;"
         " no prior %.3g, sigma2 1: %.3g, sigma2 1e-3: %.3g (relative to the spread: start %.3g;"
         " %.3g, %.3g, %.3g)\n", prm.max_iterations, start_abs, res[0], res[1], res[2],
         start_rel, rel[0], rel[1], rel[2]);
  CHECK_LE(res[2], 0.5 * res[0], "strong prior vs none (absolute)");
  CHECK_LE(rel[2], 0.5 * rel[0], "strong prior vs none (relative)");
  CHECK_LE(res[2], res[1], "strong vs weak prior");
}

/* ---- 6. create errors for the prior -------------------------------------------------------- */

static void expect_create_(const tplvm_gplvm_desc *desc, tplvm_result want, int line) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_gplvm *m = SENTINEL_MODEL;
  tplvm_result r = tplvm_gplvm_create(&ctx, desc, &m);
  if (r != want || m != SENTINEL_MODEL || al.calls != 0 || al.live != 0) {
    print_error("create (line %d): got %d (%s), want %d; out %s; %ld allocations, %ld live\n",
                line, (int)r, tplvm_result_string(r), (int)want,
                m == SENTINEL_MODEL ? "untouched" : "CHANGED", al.calls, al.live);
    if (m != SENTINEL_MODEL && r == TPLVM_OK) tplvm_gplvm_destroy(m);
    _fail(__FILE__, line);
  }
}
#define EXPECT_CREATE(desc, want) expect_create_((desc), (want), __LINE__)

static void test_prior_create_errors(void **state) {
  static ll_data L;
  int bn[MN * MK];
  double bw[MN * MK];
  const int *nb[2], *nbad[2], *nnull[2] = {NULL, NULL};
  const double *ww[2], *wbad[2], *wnull[2] = {NULL, NULL};
  tplvm_gplvm_desc base, d;
  int i;
  (void)state;
  make_ll_data(&L);
  nb[0] = L.nbr_y; ww[0] = L.w_y;
  nb[1] = L.nbr_p; ww[1] = L.w_p;
  ll_desc(&base, &L, 2, NULL, nb, ww, 0.5, 0);
  base.x_init = NULL;
  { /* the base and the edges are valid */
    tplvm_gplvm *m = NULL;
    assert_int_equal(tplvm_gplvm_create(NULL, &base, &m), TPLVM_OK);
    tplvm_gplvm_destroy(m);
  }
  d = base; d.ll_w = NULL; EXPECT_CREATE(&d, TPLVM_ERR_NULL_ARGUMENT);
  d = base; d.ll_nbr = NULL; EXPECT_CREATE(&d, TPLVM_ERR_NULL_ARGUMENT);
  d = base; d.ll_nbr = nnull; d.ll_w = wnull; EXPECT_CREATE(&d, TPLVM_ERR_NO_DIMENSION);
  nbad[0] = nb[0]; nbad[1] = NULL; wbad[0] = ww[0]; wbad[1] = ww[1];
  d = base; d.ll_nbr = nbad; d.ll_w = wbad; EXPECT_CREATE(&d, TPLVM_ERR_NULL_ARGUMENT);
  nbad[1] = nb[1]; wbad[1] = NULL;
  d = base; d.ll_nbr = nbad; d.ll_w = wbad; EXPECT_CREATE(&d, TPLVM_ERR_NULL_ARGUMENT);
  d = base; d.ll_k = 0; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
  d = base; d.ll_k = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
  d = base; d.ll_k = MN; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
  d = base; d.ll_k = MN + 5; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
  /* sigma2: the header says "> 0"; the code reports an out-of-range option */
  d = base; d.ll_sigma2 = 0.0; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_VARIANCE);
  d = base; d.ll_sigma2 = -1.0; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_VARIANCE);
  d = base; d.ll_sigma2 = NAN; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_VARIANCE);
  d = base; d.ll_sigma2 = INFINITY; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_VARIANCE);
  /* neighbour indices: out of range, the point itself; in dimension 1, last row too */
  {
    static const int POS[4] = {0, 37, MN * MK - 1, 50};
    static const int VAL[4] = {-1, MN, MN + 100, -1000};
    int j;
    for (j = 0; j < 4; ++j) {
      memcpy(bn, L.nbr_p, sizeof bn);
      bn[POS[j]] = VAL[j];
      nbad[0] = nb[0]; nbad[1] = bn;
      d = base; d.ll_nbr = nbad; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
    }
    for (j = 0; j < 3; ++j) { /* row i names i */
      int row = j == 0 ? 0 : (j == 1 ? 9 : MN - 1);
      memcpy(bn, L.nbr_p, sizeof bn);
      bn[row * MK + (j % MK)] = row;
      nbad[0] = nb[0]; nbad[1] = bn;
      d = base; d.ll_nbr = nbad; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
      nbad[0] = bn; nbad[1] = nb[1]; /* and in dimension 0 */
      d = base; d.ll_nbr = nbad; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_NEIGHBOURS);
    }
    /* a table that is valid with ll_k = 4 read as ll_k = 3 puts other indices in other rows:
       still valid as long as no row names itself; ll_k = 5 reads past a 4-column table, so not
       tested */
  }
  /* weights not finite */
  for (i = 0; i < 3; ++i) {
    memcpy(bw, L.w_p, sizeof bw);
    bw[i == 0 ? 0 : (i == 1 ? 41 : MN * MK - 1)] = i == 1 ? INFINITY : NAN;
    wbad[0] = ww[0]; wbad[1] = bw;
    d = base; d.ll_w = wbad; EXPECT_CREATE(&d, TPLVM_ERR_NOT_FINITE);
  }
  /* an unused dimension's table is never read: a garbage pointer pair is rejected only when
     one of the two is NULL (tested above) */
  { /* valid: ll_k = n - 1 with tables from lle_weights */
    int *n2 = ialloc((size_t)MN * (MN - 1));
    double *w2 = dalloc((size_t)MN * (MN - 1));
    const int *n2p[2];
    const double *w2p[2];
    tplvm_lle_cov c;
    tplvm_gplvm *m = NULL;
    cov_euclid(&c, L.y, MD, MD);
    run_weights(NULL, MN, &c, MN - 1, -1.0, n2, w2);
    n2p[0] = n2; n2p[1] = NULL; w2p[0] = w2; w2p[1] = NULL;
    d = base; d.ll_nbr = n2p; d.ll_w = w2p; d.ll_k = MN - 1;
    assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
    tplvm_gplvm_destroy(m);
    free(n2); free(w2);
  }
}

/* Every allocation of create with the prior (PCA start; x_init with dynamics) fails in turn:
   OUT_OF_MEMORY, *out untouched, nothing live; the model that finally succeeds gives the same
   objective as one made without failures. */
static void test_prior_alloc_sweep(void **state) {
  static ll_data L;
  const int *nb[2];
  const double *ww[2];
  int variant, bi;
  (void)state;
  make_ll_data(&L);
  nb[0] = L.nbr_y; ww[0] = L.w_y;
  nb[1] = L.nbr_p; ww[1] = L.w_p;
  for (variant = 0; variant < 2; ++variant)
    for (bi = 0; bi < NBACKENDS; ++bi) {
      tplvm_gplvm_desc d;
      tplvm_gplvm *ref;
      tplvm_context c0;
      double *p, fref, f;
      double xq[MN * 2];
      int failures = 0, done = 0, np, i;
      long k;
      for (i = 0; i < MN * 2; ++i) xq[i] = L.x[i];
      ll_desc(&d, &L, 2, NULL, nb, ww, 0.5, variant);
      d.x_init = variant ? xq : NULL;
      memset(&c0, 0, sizeof c0);
      c0.backend = BACKENDS[bi];
      ref = make_model(&c0, &d);
      np = tplvm_gplvm_num_params(ref);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(ref, p), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(ref, p, &fref, NULL), TPLVM_OK);
      for (k = 1; k <= MAX_SWEEP && !done; ++k) {
        test_alloc al;
        tplvm_context ctx = test_context(&al, BACKENDS[bi]);
        tplvm_gplvm *m = SENTINEL_MODEL;
        tplvm_result r;
        al.fail_at = k;
        r = tplvm_gplvm_create(&ctx, &d, &m);
        if (r < 0) {
          assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
          assert_true(m == SENTINEL_MODEL);
          assert_int_equal(al.live, 0);
          failures++;
          continue;
        }
        assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
        assert_true(f == fref);
        tplvm_gplvm_destroy(m);
        assert_int_equal(al.live, 0);
        done = 1;
      }
      assert_true(done);
      assert_true(failures >= (variant ? 3 : 4)); /* model, workspace, tables (+ PCA) */
      printf("  create with the ll prior (%s, %s): %d allocation failures handled\n",
             variant ? "x_init, dynamics" : "PCA", BACKEND_NAMES[BACKENDS[bi]], failures);
      free(p);
      tplvm_gplvm_destroy(ref);
    }
}

int tplvm_test_lle(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_weights_reference),
    cmocka_unit_test(test_weights_ties),
    cmocka_unit_test(test_exact_reconstruction),
    cmocka_unit_test(test_phase_covariance),
    cmocka_unit_test(test_transition_covariance),
    cmocka_unit_test(test_transition_indefinite),
    cmocka_unit_test(test_weights_errors),
    cmocka_unit_test(test_weights_alloc_sweep),
    cmocka_unit_test(test_prior_objective),
    cmocka_unit_test(test_prior_gradient_fd),
    cmocka_unit_test(test_prior_changes_fit),
    cmocka_unit_test(test_prior_create_errors),
    cmocka_unit_test(test_prior_alloc_sweep),
  };
  return cmocka_run_group_tests_name("lle", tests, NULL, NULL);
}
