/* GPDM layer (latent dynamics): the objective against an independent computation (its own
   kernel evaluation and Cholesky), sequence boundaries, finite-difference gradients, a fit on
   two activities with mean and sampled simulation, mixture weights, one-step prediction
   against an independent GP, and the error and allocation-failure paths. */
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

static char sentinel_object;
#define SENTINEL_MODEL ((tplvm_gplvm *)(void *)&sentinel_object)
#define MAX_SWEEP 500

static double relerr(double a, double b) {
  double d = fabs(a - b), s = fabs(b) > 1.0 ? fabs(b) : 1.0;
  return d != d ? HUGE_VAL : d / s;
}

/* Counting allocator whose fresh blocks hold 0x40 bytes (the double 32.5...), so a result
   that depends on memory the library never wrote shows up. */
static void *poison_alloc_fn(size_t size, void *user) {
  void *p = test_alloc_fn(size, user);
  if (p) memset(p, 0x40, size);
  return p;
}
static tplvm_context poison_context(test_alloc *a, tplvm_backend backend) {
  tplvm_context c = test_context(a, backend);
  c.allocator.alloc_fn = poison_alloc_fn;
  return c;
}

/* ---- independent reference ---------------------------------------------------------------- */

/* (kernels from the header's definitions at log hyperparameters lp, ref_k_lp: tests/ref.h) */

/* ln|K| and tr(K^-1 Z Z^T) for K = k(xin, xin) (m points), Z m x cols (ld cols) */
static void ref_gp_terms(int m, int q, const double *xin, int cols, const double *z,
                         const tplvm_kernel *k, const double *lp, double *logdet, double *tr) {
  double *kk = dalloc((size_t)m * m), *v = dalloc((size_t)m);
  int i, j, c;
  for (i = 0; i < m; ++i)
    for (j = 0; j < m; ++j) kk[i * m + j] = ref_k_lp(k, lp, q, xin + i * q, xin + j * q, i == j);
  assert_int_equal(ref_chol(m, kk), 0);
  *logdet = 0.0;
  for (i = 0; i < m; ++i) *logdet += 2.0 * log(kk[i * m + i]);
  *tr = 0.0;
  for (c = 0; c < cols; ++c) {
    for (i = 0; i < m; ++i) v[i] = z[i * cols + c];
    ref_forward(m, kk, v);
    for (i = 0; i < m; ++i) *tr += v[i] * v[i];
  }
  free(kk);
  free(v);
}

typedef struct layout {
  int nseq;
  const int *len, *act; /* act NULL: all 0 */
  int nact;
} layout;

static int lay_act(const layout *L, int s) { return L->act ? L->act[s] : 0; }

/* Pairs of activity a: inputs (frame indices) into in[], returns their count. With cross, the
   pairs wrongly run over the whole concatenation (frame i -> i+1, activity of i's sequence). */
static int ref_pairs(const layout *L, int n, int a, int cross, int *in) {
  int s, t, start = 0, np = 0;
  if (cross) {
    int i;
    for (i = 0; i + 1 < n; ++i) {
      int acc = 0;
      for (s = 0; s < L->nseq; ++s) {
        if (i < acc + L->len[s]) break;
        acc += L->len[s];
      }
      if (lay_act(L, s) == a) in[np++] = i;
    }
    return np;
  }
  for (s = 0; s < L->nseq; ++s) {
    if (lay_act(L, s) == a)
      for (t = 0; t + 1 < L->len[s]; ++t) in[np++] = start + t;
    start += L->len[s];
  }
  return np;
}

typedef struct ref_opts {
  int diff, balanced, fix, constants, prior, scale, cross;
  double lambda;
  double floor; /* the dynamics noise floor as in tplvm_dynamics_desc (0: 1e-3, < 0: none) */
} ref_opts;

/* The GPDM negative log posterior at packed parameters p, from the header's formulas: the
   pose kernel k (structure; its log hyperparameters are read from p), the dynamics kernel dk
   (structure; its log hyperparameters from p per activity, or dk's own when fixed). */
static double ref_gpdm(int n, int d, int q, const double *y, const double *p,
                       const tplvm_kernel *k, const tplvm_kernel *dk, const layout *L,
                       ref_opts o) {
  const double *x = p, *lpk = p + n * q;
  double *yc = dalloc((size_t)n * d), *xin = dalloc((size_t)n * q), *z = dalloc((size_t)n * q);
  double f, logdet, tr, w = o.balanced ? (double)d / q : 1.0, xx = 0.0;
  int *in = (int *)malloc((size_t)n * sizeof(int));
  int i, j, a, s, start;
  assert_non_null(in);
  for (j = 0; j < d; ++j) {
    double mu = 0.0, v = 0.0;
    for (i = 0; i < n; ++i) mu += y[i * d + j];
    mu /= n;
    for (i = 0; i < n; ++i) v += (y[i * d + j] - mu) * (y[i * d + j] - mu);
    v = sqrt(v / n);
    for (i = 0; i < n; ++i) yc[i * d + j] = (y[i * d + j] - mu) / (o.scale ? v : 1.0);
  }
  ref_gp_terms(n, q, x, d, yc, k, lpk, &logdet, &tr);
  f = 0.5 * d * logdet + 0.5 * tr;
  if (o.prior)
    for (i = 0; i < k->n_params; ++i) f += lpk[i];
  for (i = 0; i < n * q; ++i) xx += x[i] * x[i];
  if (o.lambda > 0.0) f += 0.5 * o.lambda * xx;
  if (o.constants) {
    f += 0.5 * n * d * LN2PI;
    if (o.lambda > 0.0) f += 0.5 * n * q * (LN2PI - log(o.lambda));
  }
  for (a = 0; a < L->nact; ++a) {
    const double *lpa = o.fix ? dk->log_params : p + n * q + k->n_params + a * dk->n_params;
    int m = ref_pairs(L, n, a, o.cross, in), r, c;
    if (!o.fix && o.prior) /* sum ln alpha, also for an activity without pairs */
      for (i = 0; i < dk->n_params; ++i) f += lpa[i];
    if (!o.fix && o.floor >= 0.0) /* the floor's one-sided prior on each white precision */
      for (i = 0; i < dk->n_nodes; ++i)
        if (dk->node[i].type == TPLVM_KERNEL_WHITE) {
          double e = lpa[dk->node[i].param] + log(o.floor > 0.0 ? o.floor : 1e-3);
          if (e > 0.0) f += 0.5 * 10.0 * w * q * (m > 1 ? m : 1) * e * e; /* as stiff when balanced */
        }
    if (!m) continue;
    for (r = 0; r < m; ++r)
      for (c = 0; c < q; ++c) {
        xin[r * q + c] = x[in[r] * q + c];
        z[r * q + c] = x[(in[r] + 1) * q + c] - (o.diff ? x[in[r] * q + c] : 0.0);
      }
    ref_gp_terms(m, q, xin, q, z, dk, lpa, &logdet, &tr);
    f += w * (0.5 * q * logdet + 0.5 * tr);
    if (o.constants) f += 0.5 * m * q * LN2PI;
  }
  for (s = 0, start = 0; s < L->nseq; start += L->len[s], ++s) {
    for (i = 0; i < q; ++i) f += 0.5 * x[start * q + i] * x[start * q + i];
    if (o.constants) f += 0.5 * q * LN2PI;
  }
  free(yc); free(xin); free(z); free(in);
  return f;
}

/* One-step GP prediction of activity a at xs from latent x and the layout: mean (q), var. */
static void ref_dyn_predict(int n, int q, const double *x, const layout *L, int a, int diff,
                            const tplvm_kernel *dk, const double *xs, double *mean,
                            double *var) {
  int *in = (int *)malloc((size_t)n * sizeof(int)), m, r, c, j;
  double *kk, *ks, *v, *al;
  assert_non_null(in);
  m = ref_pairs(L, n, a, 0, in);
  assert_true(m > 0);
  kk = dalloc((size_t)m * m); ks = dalloc((size_t)m); v = dalloc((size_t)m);
  al = dalloc((size_t)m);
  for (r = 0; r < m; ++r)
    for (j = 0; j < m; ++j)
      kk[r * m + j] = ref_k_lp(dk, dk->log_params, q, x + in[r] * q, x + in[j] * q, r == j);
  assert_int_equal(ref_chol(m, kk), 0);
  for (r = 0; r < m; ++r) ks[r] = ref_k_lp(dk, dk->log_params, q, x + in[r] * q, xs, 0);
  for (c = 0; c < q; ++c) {
    double s = diff ? xs[c] : 0.0;
    for (r = 0; r < m; ++r) al[r] = x[(in[r] + 1) * q + c] - (diff ? x[in[r] * q + c] : 0.0);
    ref_forward(m, kk, al);
    ref_backward(m, kk, al);
    for (r = 0; r < m; ++r) s += ks[r] * al[r];
    mean[c] = s;
  }
  memcpy(v, ks, (size_t)m * sizeof(double));
  ref_forward(m, kk, v);
  *var = ref_k_lp(dk, dk->log_params, q, xs, xs, 1);
  for (r = 0; r < m; ++r) *var -= v[r] * v[r];
  free(in); free(kk); free(ks); free(v); free(al);
}

/* The mixture weights' variance (header, tplvm_gplvm_mixture_weights): the predictive
   variance of activity a's dynamics GP on at most S = 64 of its training inputs, evenly spaced
   along its sequences (here: pair k * n_a / S, rounded down, for k < S, pairs in frame order). */
static double ref_mix_var(int n, int q, const double *x, const layout *L, int a,
                          const tplvm_kernel *dk, const double *xs) {
  int *in = (int *)malloc((size_t)n * sizeof(int)), na, sn, *sub, r, j;
  double *kk, *v, var;
  assert_non_null(in);
  na = ref_pairs(L, n, a, 0, in);
  var = ref_k_lp(dk, dk->log_params, q, xs, xs, 1);
  if (!na) { free(in); return var; }
  sn = na < 64 ? na : 64;
  sub = (int *)malloc((size_t)sn * sizeof(int));
  assert_non_null(sub);
  for (r = 0; r < sn; ++r) sub[r] = in[(size_t)r * na / sn];
  kk = dalloc((size_t)sn * sn); v = dalloc((size_t)sn);
  for (r = 0; r < sn; ++r)
    for (j = 0; j < sn; ++j)
      kk[r * sn + j] = ref_k_lp(dk, dk->log_params, q, x + sub[r] * q, x + sub[j] * q, r == j);
  assert_int_equal(ref_chol(sn, kk), 0);
  for (r = 0; r < sn; ++r) v[r] = ref_k_lp(dk, dk->log_params, q, x + sub[r] * q, xs, 0);
  ref_forward(sn, kk, v);
  for (r = 0; r < sn; ++r) var -= v[r] * v[r];
  free(in); free(sub); free(kk); free(v);
  return var;
}

/* normalised weights (2 pi v_a)^(-Q/2) from the variances v (M entries) */
static void ref_weights(int m, int q, const double *v, double *w) {
  double lmax = -HUGE_VAL, tot = 0.0;
  int a;
  for (a = 0; a < m; ++a) {
    w[a] = -0.5 * q * log(6.283185307179586 * v[a]);
    if (w[a] > lmax) lmax = w[a];
  }
  for (a = 0; a < m; ++a) tot += (w[a] = exp(w[a] - lmax));
  for (a = 0; a < m; ++a) w[a] /= tot;
}

/* ---- model construction ---------------------------------------------------------------- */

static void rbf_white(tplvm_kernel *k, double t1, double t2, double t3) {
  assert_int_equal(tplvm_kernel_init_rbf_white(k, t1, t2, t3), TPLVM_OK);
}

/* the documented default dynamics kernel: RBF(1, 1) + LINEAR(1) + WHITE(100) */
static void default_dyn_kernel(tplvm_kernel *k) {
  int r0, l0, s0, w0;
  tplvm_kernel_init(k);
  assert_int_equal(tplvm_kernel_add_rbf(k, 1.0, 1.0, &r0), 0);
  assert_int_equal(tplvm_kernel_add_linear(k, 1.0, &l0), 0);
  assert_int_equal(tplvm_kernel_add_sum(k, r0, l0, &s0), 0);
  assert_int_equal(tplvm_kernel_add_white(k, 100.0, &w0), 0);
  assert_int_equal(tplvm_kernel_add_sum(k, s0, w0, NULL), 0);
}

static void gpdm_desc(tplvm_gplvm_desc *desc, int n, int d, int q, const double *y,
                      const double *x, const tplvm_kernel *k, const layout *L,
                      const tplvm_kernel *dk, ref_opts o) {
  memset(desc, 0, sizeof *desc);
  desc->n = n; desc->d = d; desc->q = q; desc->y = y; desc->ldy = (size_t)d;
  desc->kernel = k;
  desc->x_init = x;
  desc->x_prior_precision = o.lambda;
  desc->scale_data = o.scale;
  desc->no_hyper_prior = !o.prior;
  desc->include_constants = o.constants;
  desc->dynamics.n_sequences = L->nseq;
  desc->dynamics.seq_length = L->len;
  desc->dynamics.seq_activity = L->act;
  desc->dynamics.n_activities = L->nact;
  desc->dynamics.kernel = dk;
  desc->dynamics.differences = o.diff;
  desc->dynamics.fix_hyperparameters = o.fix;
  desc->dynamics.balanced = o.balanced;
  desc->dynamics.noise_floor = o.floor;
}

static tplvm_gplvm *make_gpdm(const tplvm_context *c, int n, int d, int q, const double *y,
                              const double *x, const tplvm_kernel *k, const layout *L,
                              const tplvm_kernel *dk, ref_opts o) {
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  gpdm_desc(&desc, n, d, q, y, x, k, L, dk, o);
  assert_int_equal(tplvm_gplvm_create(c, &desc, &m), TPLVM_OK);
  assert_non_null(m);
  return m;
}

static tplvm_real gpdm_eval(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return HUGE_VAL;
  return f;
}

/* ---- 1. objective against the reference ------------------------------------------------- */

enum { SN = 18, SD = 4, SQ = 2 };
static const int S_LEN[3] = {6, 5, 7};
static const int S_ACT[3] = {0, 1, 0};

static void small_data(double *y, double *x) {
  test_rng r = {0x6bd7ull};
  int i, j;
  for (i = 0; i < SN; ++i)
    for (j = 0; j < SD; ++j) y[i * SD + j] = sin(0.7 * i + j) + 0.3 * test_normal(&r) + j;
  for (i = 0; i < SN * SQ; ++i) x[i] = test_normal(&r);
}

static void test_objective_reference(void **state) {
  static const char *NAMES[10] = {"positions", "differences", "balanced", "fixed alpha",
                                  "constants", "diff+balanced+constants+lambda+scaled",
                                  "no hyper prior", "activity 2 without sequences",
                                  "noise floor 0.05 (active), balanced", "no noise floor, differences"};
  double y[SN * SD], x[SN * SQ];
  layout L = {3, S_LEN, S_ACT, 2};
  tplvm_kernel k, dk;
  test_rng r = {0x0b1ull};
  int cfg, i, bi;
  (void)state;
  small_data(y, x);
  rbf_white(&k, 1.1, 0.9, 20.0);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (cfg = 0; cfg < 10; ++cfg) {
      test_alloc al;
      tplvm_context c = test_context(&al, BACKENDS[bi]);
      ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
      tplvm_gplvm *m;
      double *p, *g, f0, f1, fr;
      int np, want, pass;
      char where[120];
      if (cfg == 1) o.diff = 1;
      if (cfg == 2) o.balanced = 1;
      if (cfg == 3) o.fix = 1;
      if (cfg == 4) o.constants = 1;
      if (cfg == 5) { o.diff = 1; o.balanced = 1; o.constants = 1; o.lambda = 0.7; o.scale = 1; }
      if (cfg == 6) o.prior = 0;
      if (cfg == 8) { o.floor = 0.05; o.balanced = 1; } /* above the white variance 1/50: active */
      if (cfg == 9) { o.floor = -1.0; o.diff = 1; }
      L.nact = cfg == 7 ? 3 : 2;
      m = make_gpdm(&c, SN, SD, SQ, y, x, &k, &L, &dk, o);
      np = tplvm_gplvm_num_params(m);
      want = SN * SQ + 3 + (o.fix ? 0 : L.nact * 3);
      assert_int_equal(np, want);
      p = dalloc((size_t)np);
      g = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      assert_memory_equal(p, x, sizeof x);
      for (i = 0; i < 3; ++i) assert_true(p[SN * SQ + i] == k.log_params[i]);
      if (!o.fix)
        for (i = 0; i < 3 * L.nact; ++i) assert_true(p[SN * SQ + 3 + i] == dk.log_params[i % 3]);
      for (pass = 0; pass < 2; ++pass) {
        if (pass == 1) { /* move everything: activities get different hyperparameters */
          for (i = 0; i < SN * SQ; ++i) p[i] += 0.2 * test_normal(&r);
          for (i = SN * SQ; i < np; ++i) p[i] += 0.25 * test_normal(&r);
        }
        fr = ref_gpdm(SN, SD, SQ, y, p, &k, &dk, &L, o);
        al.calls = 0;
        assert_int_equal(tplvm_gplvm_objective(m, p, &f0, NULL), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(m, p, &f1, g), TPLVM_OK);
        assert_int_equal(al.calls, 0); /* the objective allocates nothing */
        sprintf(where, "%s, %s, pass %d: lib %.15g ref %.15g", NAMES[cfg],
                BACKEND_NAMES[BACKENDS[bi]], pass, f0, fr);
        CHECK_LE(relerr(f0, fr), 1e-10, where);
        CHECK_LE(relerr(f1, fr), 1e-10, where);
      }
      if (cfg == 4) { /* constants: N D/2 ln 2pi + (sum_a n_a + n_seq) Q/2 ln 2pi = (ND+NQ)/2 */
        ref_opts o2 = o;
        double fn;
        o2.constants = 0;
        fn = ref_gpdm(SN, SD, SQ, y, p, &k, &dk, &L, o2);
        sprintf(where, "constants closed form");
        CHECK_LE(fabs((f0 - fn) - 0.5 * (SN * SD + SN * SQ) * LN2PI), 1e-9, where);
      }
      free(p); free(g);
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
    }
}

/* Balanced weights only the dynamics data terms: the difference to the unbalanced objective
   is (D/Q - 1) times the dynamics data terms, computed here directly. */
static void test_balanced_closed_form(void **state) {
  double y[SN * SD], x[SN * SQ], *p, fb, fu, ld, tr, dd = 0.0, xin[SN * SQ], z[SN * SQ];
  layout L = {3, S_LEN, S_ACT, 2};
  tplvm_kernel k, dk;
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  tplvm_gplvm *mb, *mu;
  int in[SN], a, np, mm, rr, c;
  (void)state;
  small_data(y, x);
  rbf_white(&k, 1.1, 0.9, 20.0);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  mu = make_gpdm(NULL, SN, SD, SQ, y, x, &k, &L, &dk, o);
  o.balanced = 1;
  mb = make_gpdm(NULL, SN, SD, SQ, y, x, &k, &L, &dk, o);
  np = tplvm_gplvm_num_params(mb);
  p = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(mb, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(mb, p, &fb, NULL), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(mu, p, &fu, NULL), TPLVM_OK);
  for (a = 0; a < 2; ++a) {
    mm = ref_pairs(&L, SN, a, 0, in);
    for (rr = 0; rr < mm; ++rr)
      for (c = 0; c < SQ; ++c) {
        xin[rr * SQ + c] = x[in[rr] * SQ + c];
        z[rr * SQ + c] = x[(in[rr] + 1) * SQ + c];
      }
    ref_gp_terms(mm, SQ, xin, SQ, z, &dk, dk.log_params, &ld, &tr);
    dd += 0.5 * SQ * ld + 0.5 * tr;
  }
  CHECK_LE(fabs((fb - fu) - ((double)SD / SQ - 1.0) * dd), 1e-9 * fabs(dd), "balanced");
  free(p);
  tplvm_gplvm_destroy(mb);
  tplvm_gplvm_destroy(mu);
}

/* ---- 2. sequence boundaries --------------------------------------------------------------- */

static void test_sequence_boundaries(void **state) {
  double y[SN * SD], x[SN * SQ], *p;
  tplvm_kernel k, dk;
  int diff, act_case;
  (void)state;
  small_data(y, x);
  /* smooth arcs per sequence; sequence 1 starts 6 units away from where sequence 0 ends, and
     sequence 2 starts 5 units away from where sequence 1 ends */
  {
    int s, t, i = 0;
    for (s = 0; s < 3; ++s)
      for (t = 0; t < S_LEN[s]; ++t, ++i) {
        double off = s == 1 ? 6.0 : (s == 2 ? -5.0 : 0.0);
        x[i * SQ + 0] = off + 0.8 * cos(0.6 * t + s);
        x[i * SQ + 1] = 0.8 * sin(0.6 * t + s) + 0.1 * s;
      }
  }
  rbf_white(&k, 1.1, 0.4, 20.0);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  for (act_case = 0; act_case < 2; ++act_case)
    for (diff = 0; diff < 2; ++diff) {
      static const int ONE[3] = {0, 0, 0};
      layout L = {3, S_LEN, act_case ? S_ACT : ONE, act_case ? 2 : 1};
      ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}, ow;
      tplvm_gplvm *m;
      double f, fr, fw;
      char where[160];
      o.diff = diff;
      ow = o;
      ow.cross = 1;
      m = make_gpdm(NULL, SN, SD, SQ, y, x, &k, &L, &dk, o);
      p = dalloc((size_t)tplvm_gplvm_num_params(m));
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
      fr = ref_gpdm(SN, SD, SQ, y, p, &k, &dk, &L, o);
      fw = ref_gpdm(SN, SD, SQ, y, p, &k, &dk, &L, ow);
      sprintf(where, "%s, %s: lib %.10g, correct pairs %.10g, crossing pairs %.10g",
              act_case ? "activities 0,1,0" : "one activity", diff ? "differences" : "positions",
              f, fr, fw);
      CHECK_LE(relerr(f, fr), 1e-10, where);
      CHECK_LE(50.0, fabs(f - fw), where); /* the crossing pairs would cost much more */
      free(p);
      tplvm_gplvm_destroy(m);
    }
}

/* no_first_prior (GPmat's default): the objective loses exactly 1/2 sum_s |x_s1|^2 and its
   gradient x_s1 at the first frames; the gradient still matches finite differences; a saved
   model keeps the option. */
static void test_no_first_prior(void **state) {
  double y[SN * SD], x[SN * SQ], f0, f1, want = 0.0, *p, *g0, *g1, f2;
  layout L = {3, S_LEN, S_ACT, 2};
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m0, *m1, *m2;
  tplvm_gradient_info chk;
  unsigned char *buf;
  size_t size;
  int s, c, i, np, start;
  (void)state;
  small_data(y, x);
  gpdm_desc(&desc, SN, SD, SQ, y, x, NULL, &L, NULL, o);
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m0), TPLVM_OK);
  desc.dynamics.no_first_prior = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m1), TPLVM_OK);
  desc.dynamics.no_first_prior = 2;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m2), TPLVM_ERR_INVALID_FLAG);
  np = tplvm_gplvm_num_params(m0);
  p = dalloc((size_t)np); g0 = dalloc((size_t)np); g1 = dalloc((size_t)np);
  assert_int_equal(tplvm_gplvm_get_params(m0, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m0, p, &f0, g0), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m1, p, &f1, g1), TPLVM_OK);
  for (s = 0, start = 0; s < 3; start += S_LEN[s], ++s)
    for (c = 0; c < SQ; ++c) {
      want += 0.5 * x[start * SQ + c] * x[start * SQ + c];
      g0[start * SQ + c] -= x[start * SQ + c];
    }
  CHECK_LE(fabs((f0 - f1) - want), 1e-10 * (1.0 + fabs(f0)), "no_first_prior drops 1/2 |x_s1|^2");
  for (i = 0; i < np; ++i) CHECK_LE(fabs(g0[i] - g1[i]), 1e-9 * (1.0 + fabs(g1[i])), "its gradient");
  assert_int_equal(tplvm_check_gradient(NULL, gpdm_eval, m1, np, p, 0.0, 1e-6, &chk), TPLVM_OK);
  CHECK_LE(chk.max_error, 1e-6, "no_first_prior gradient vs finite differences");
  assert_int_equal(tplvm_gplvm_save(m1, NULL, 0, &size), TPLVM_OK);
  buf = (unsigned char *)malloc(size);
  assert_non_null(buf);
  assert_int_equal(tplvm_gplvm_save(m1, buf, size, &size), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_load(NULL, buf, size, &m2), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m2, p, &f2, NULL), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m1, p, &f1, NULL), TPLVM_OK); /* the same path */
  if (f2 != f1) fail_msg("loaded %.17g, saved %.17g (with the prior %.17g)", f2, f1, f0);
  free(buf); free(p); free(g0); free(g1);
  tplvm_gplvm_destroy(m0);
  tplvm_gplvm_destroy(m1);
  tplvm_gplvm_destroy(m2);
}

/* tplvm_gplvm_summary: the kernels in natural units (as printf's %.6g prints them), the
   dynamics' layout and options; sizing, a short buffer, no allocation. */
static void test_summary(void **state) {
  double y[SN * SD], x[SN * SQ];
  layout L = {3, S_LEN, S_ACT, 2};
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  tplvm_kernel k, dk;
  tplvm_gplvm *m;
  test_alloc al;
  tplvm_context c = test_context(&al, TPLVM_BACKEND_BUILTIN);
  char want[256], *buf;
  size_t size, size2;
  long calls;
  (void)state;
  small_data(y, x);
  rbf_white(&k, 1.1, 0.9, 20.0);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  m = make_gpdm(&c, SN, SD, SQ, y, x, &k, &L, &dk, o);
  calls = al.calls;
  assert_int_equal(tplvm_gplvm_summary(m, NULL, 0, &size), TPLVM_OK);
  buf = (char *)malloc(size + 1);
  assert_non_null(buf);
  assert_int_equal(tplvm_gplvm_summary(m, buf, size, &size2), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_gplvm_summary(m, buf, size + 1, &size2), TPLVM_OK);
  assert_int_equal(al.calls, calls); /* no allocation */
  assert_int_equal(size2, size);
  assert_int_equal(strlen(buf), size);
  printf("%s", buf);
  assert_non_null(strstr(buf, "GPDM: 18 frames, 4 data dimensions, 2 latent dimensions\n"));
  snprintf(want, sizeof want, "pose kernel: RBF(variance %.6g, inverse width %.6g) + WHITE(noise variance %.6g)\n",
           exp(log(1.1)), exp(log(0.9)), exp(-log(20.0)));
  assert_non_null(strstr(buf, want));
  assert_non_null(strstr(buf, "dynamics: 2 activities, 3 sequences, of positions x_t+1, hyperparameters learnt, noise floor 0.001, unit prior on first frames\n"));
  snprintf(want, sizeof want, "activity 0: %d pairs, RBF(variance %.6g, inverse width %.6g) + WHITE(noise variance %.6g)\n",
           (S_LEN[0] - 1) + (S_LEN[2] - 1), exp(log(0.8)), exp(log(1.3)), exp(-log(50.0)));
  assert_non_null(strstr(buf, want));
  assert_non_null(strstr(buf, "activity 1: 4 pairs"));
  assert_non_null(strstr(buf, "objective: D/2 ln|K| + 1/2 tr(K^-1 Y Y^T) + sum ln theta + L_dyn\n"));
  assert_int_equal(tplvm_gplvm_summary(NULL, buf, size + 1, &size2), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_summary(m, buf, size + 1, NULL), TPLVM_ERR_NULL_ARGUMENT);
  free(buf);
  tplvm_gplvm_destroy(m);
}

/* ---- 3. gradients ------------------------------------------------------------------------ */

typedef struct grad_case {
  const char *name;
  int nseq, len[5], act[5], nact, dflt_kernel;
  ref_opts o;
} grad_case;

static void test_gradient_fd(void **state) {
  static const grad_case CASES[] = {
    {"positions", 3, {6, 5, 7}, {0, 1, 0}, 2, 0, {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"differences", 3, {6, 5, 7}, {0, 1, 0}, 2, 0, {1, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"default dynamics kernel", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"default kernel, differences", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {1, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"one sequence", 1, {18}, {0}, 1, 1, {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"five sequences, one activity", 5, {4, 3, 4, 3, 4}, {0, 0, 0, 0, 0}, 1, 1,
     {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"three activities", 5, {4, 3, 4, 3, 4}, {0, 1, 2, 1, 0}, 3, 1, {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"three activities, differences", 5, {4, 3, 4, 3, 4}, {2, 1, 0, 1, 2}, 3, 0,
     {1, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"balanced", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {0, 1, 0, 0, 1, 0, 0, 0.0, 0.0}},
    {"fixed hyperparameters", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {0, 0, 1, 0, 1, 0, 0, 0.0, 0.0}},
    {"scale_data", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {0, 0, 0, 0, 1, 1, 0, 0.0, 0.0}},
    {"x prior", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {1, 0, 0, 0, 1, 0, 0, 0.6, 0.0}},
    {"no hyper prior, constants", 3, {6, 5, 7}, {0, 1, 0}, 2, 1, {0, 0, 0, 1, 0, 0, 0, 0.0, 0.0}},
    {"activity 2 has no sequence", 3, {6, 5, 7}, {0, 1, 0}, 3, 1, {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0}},
    /* floors above the starting white variances 1/50, 1/100: the one-sided prior is active */
    {"noise floor 0.05", 3, {6, 5, 7}, {0, 1, 0}, 2, 0, {0, 0, 0, 0, 1, 0, 0, 0.0, 0.05}},
    {"noise floor 0.05, balanced", 3, {6, 5, 7}, {0, 1, 0}, 2, 0, {0, 1, 0, 0, 1, 0, 0, 0.0, 0.05}},
    {"noise floor 0.05, default kernel", 3, {6, 5, 7}, {0, 1, 0}, 3, 1, {1, 0, 0, 0, 0, 0, 0, 0.0, 0.05}},
  };
  enum { NC = (int)(sizeof CASES / sizeof CASES[0]) };
  double y[SN * SD], x[SN * SQ];
  tplvm_kernel dk;
  double worst = 0.0;
  int bi, ci, i, bad = 0;
  (void)state;
  small_data(y, x);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (ci = 0; ci < NC; ++ci) {
      const grad_case *gc = &CASES[ci];
      layout L;
      test_alloc al;
      tplvm_context c = poison_context(&al, BACKENDS[bi]);
      test_rng r = {0x9a7ull + (uint64_t)ci};
      tplvm_gradient_info chk;
      tplvm_gplvm *m;
      double *p, f;
      int np;
      L.nseq = gc->nseq; L.len = gc->len; L.act = gc->act; L.nact = gc->nact;
      m = make_gpdm(&c, SN, SD, SQ, y, x, NULL, &L, gc->dflt_kernel ? NULL : &dk, gc->o);
      np = tplvm_gplvm_num_params(m);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      for (i = 0; i < SN * SQ; ++i) p[i] += 0.3 * test_normal(&r);
      for (i = SN * SQ; i < np; ++i) p[i] += 0.2 * test_normal(&r);
      assert_int_equal(tplvm_gplvm_objective(m, p, &f, NULL), TPLVM_OK);
      assert_int_equal(tplvm_check_gradient(NULL, gpdm_eval, m, np, p, 0.0, 1e-6, &chk),
                       TPLVM_OK);
      if (!(chk.max_error <= 1e-6)) { /* report every failing case, then fail */
        print_error("gradient [%s, %s]: max_error %.3g > 1e-6, worst index %d of %d\n",
                    gc->name, BACKEND_NAMES[BACKENDS[bi]], chk.max_error, chk.worst_index, np);
        bad++;
      }
      if (chk.max_error > worst) worst = chk.max_error;
      free(p);
      tplvm_gplvm_destroy(m);
      assert_int_equal(al.live, 0);
    }
  printf("  gradient checks: %d cases x %d backends, %d failing, largest max_error %.2g\n", NC,
         NBACKENDS, bad, worst);
  assert_int_equal(bad, 0);
}

/* ---- 4. fit on two activities ------------------------------------------------------------ */

enum { LD = 10, LQ = 3, LSEQ = 4 };

typedef struct loops {
  int n, len[LSEQ], act[LSEQ];
  double *y;
} loops;

/* walk (activity 0): a loop of period 20 frames; run (activity 1): a loop twice as big,
   period 12, elsewhere in pose space. Sequences alternate walk, run, walk, run. */
static void make_loops(loops *lp, int frames) {
  test_rng r = {0x100bull};
  double A[LD * 4], B[LD * 4], off[LD];
  int s, t, j, i = 0;
  for (j = 0; j < LD * 4; ++j) A[j] = test_normal(&r) / sqrt(2.0);
  for (j = 0; j < LD * 4; ++j) B[j] = test_normal(&r) / sqrt(2.0);
  for (j = 0; j < LD; ++j) off[j] = 1.5 * test_normal(&r);
  lp->n = LSEQ * frames;
  lp->y = dalloc((size_t)lp->n * LD);
  for (s = 0; s < LSEQ; ++s) {
    int run = s & 1;
    double ph0 = 6.283185307179586 * test_uniform(&r);
    lp->len[s] = frames;
    lp->act[s] = run;
    for (t = 0; t < frames; ++t, ++i) {
      double ph = ph0 + 6.283185307179586 * t / (run ? 12.0 : 20.0), f[4];
      f[0] = cos(ph); f[1] = sin(ph); f[2] = 0.4 * cos(2 * ph); f[3] = 0.4 * sin(2 * ph);
      for (j = 0; j < LD; ++j) {
        const double *M = run ? B : A;
        double v = run ? off[j] : 0.0;
        int c;
        for (c = 0; c < 4; ++c) v += (run ? 2.0 : 1.0) * M[j * 4 + c] * f[c];
        lp->y[(size_t)i * LD + j] = v + 0.05 * test_normal(&r);
      }
    }
  }
}

static double dist(int q, const double *a, const double *b) {
  double s = 0.0;
  int c;
  for (c = 0; c < q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
  return sqrt(s);
}

/* The fitted model is shared by the tests 4a-4e: fitted once, on first use, freed by the
   group teardown. */
typedef struct fit_fixture {
  int ready, failed, n, seq_start[LSEQ];
  loops lp;
  layout L;
  tplvm_gplvm *m;
  tplvm_kernel dk[2];
  double *x, spread, rmax, cen[LQ], far[LQ];
} fit_fixture;
static fit_fixture FIX;

static const fit_fixture *fitted(void) {
  fit_fixture *F = &FIX;
  int quick = test_quick(), i, c, s, a;
  tplvm_gplvm_desc desc;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_result res;
  double *p, f_start, f_end;
  if (F->ready) return F;
  assert_false(F->failed); /* a failed fit is not retried */
  F->failed = 1;
  make_loops(&F->lp, quick ? 30 : 40);
  F->n = F->lp.n;
  F->L.nseq = LSEQ; F->L.len = F->lp.len; F->L.act = F->lp.act; F->L.nact = 2;
  memset(&desc, 0, sizeof desc);
  desc.n = F->n; desc.d = LD; desc.q = LQ; desc.y = F->lp.y; desc.ldy = LD;
  desc.dynamics.n_sequences = LSEQ;
  desc.dynamics.seq_length = F->lp.len;
  desc.dynamics.seq_activity = F->lp.act;
  desc.dynamics.n_activities = 2;
  desc.dynamics.noise_floor = -1.0; /* plain MAP: the checks below assume its sharp one-step predictions */
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &F->m), TPLVM_OK);
  p = dalloc((size_t)tplvm_gplvm_num_params(F->m));
  assert_int_equal(tplvm_gplvm_get_params(F->m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(F->m, p, &f_start, NULL), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = quick ? 80 : 200;
  res = tplvm_gplvm_fit(F->m, &prm, NULL, NULL, &rep);
  assert_true(res > 0);
  assert_int_equal(tplvm_gplvm_get_params(F->m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(F->m, p, &f_end, NULL), TPLVM_OK);
  printf("  gpdm fit (N = %d, D = %d, Q = %d, 2 activities): objective %.4g -> %.4g, %d"
         " iterations (%s)\n", F->n, LD, LQ, f_start, f_end, rep.iterations,
         tplvm_result_string(res));
  free(p);
  assert_true(f_end < f_start - 1.0);
  F->x = dalloc((size_t)F->n * LQ);
  assert_int_equal(tplvm_gplvm_latent(F->m, F->x, LQ), TPLVM_OK);
  for (s = 0, i = 0; s < LSEQ; i += F->lp.len[s], ++s) F->seq_start[s] = i;
  for (c = 0; c < LQ; ++c) F->cen[c] = 0.0;
  for (i = 0; i < F->n; ++i)
    for (c = 0; c < LQ; ++c) F->cen[c] += F->x[i * LQ + c] / F->n;
  F->spread = F->rmax = 0.0;
  for (i = 0; i < F->n; ++i) {
    double dd = dist(LQ, F->x + i * LQ, F->cen);
    F->spread += dd * dd / F->n;
    if (dd > F->rmax) F->rmax = dd;
  }
  F->spread = sqrt(F->spread);
  /* 20 units beyond the data's radius, along (1, 1, 1) */
  for (c = 0; c < LQ; ++c) F->far[c] = F->cen[c] + (20.0 + F->rmax) / sqrt((double)LQ);
  for (a = 0; a < 2; ++a)
    assert_int_equal(tplvm_gplvm_dynamics_kernel(F->m, a, &F->dk[a]), TPLVM_OK);
  printf("  latent spread (RMS distance to the centroid) %.3f, radius %.3f\n", F->spread,
         F->rmax);
  for (a = 0; a < 2; ++a)
    printf("  learnt dynamics kernel of %s: RBF(%.4g, %.4g) + LINEAR(%.4g) + WHITE(%.4g)\n",
           a ? "run" : "walk", exp(F->dk[a].log_params[0]), exp(F->dk[a].log_params[1]),
           exp(F->dk[a].log_params[2]), exp(F->dk[a].log_params[3]));
  F->failed = 0;
  F->ready = 1;
  return F;
}

static int fit_teardown(void **state) {
  (void)state;
  tplvm_gplvm_destroy(FIX.m);
  free(FIX.x);
  free(FIX.lp.y);
  memset(&FIX, 0, sizeof FIX);
  return 0;
}

/* a. the mean simulation follows the training trajectory */
static void test_fit_mean_simulation(void **state) {
  enum { K = 10 };
  const fit_fixture *F = fitted();
  int act_, t0, j;
  (void)state;
  for (act_ = 0; act_ < 2; ++act_) {
    double xs[(K + 1) * LQ], rms = 0.0, wts[K * 2];
    char where[120];
    t0 = F->seq_start[act_] + 5; /* sequence 0: walk, sequence 1: run */
    assert_int_equal(tplvm_gplvm_simulate(F->m, F->x + t0 * LQ, K, NULL, xs, wts), TPLVM_OK);
    assert_memory_equal(xs, F->x + t0 * LQ, LQ * sizeof(double));
    for (j = 1; j <= K; ++j) {
      double dd = dist(LQ, xs + j * LQ, F->x + (t0 + j) * LQ);
      rms += dd * dd / K;
    }
    rms = sqrt(rms);
    printf("  mean simulation (%s, %d steps from frame %d): RMS distance to the training"
           " frames %.4f (%.2f%% of the spread); own weight at step 1: %.4f\n",
           act_ ? "run" : "walk", K, t0, rms, 100.0 * rms / F->spread, wts[act_]);
    sprintf(where, "%s mean simulation vs training trajectory", act_ ? "run" : "walk");
    CHECK_LE(rms, 0.15 * F->spread, where);
  }
}

/* b. mixture weights: the own activity near its data; the documented rule everywhere */
static void test_fit_mixture_weights(void **state) {
  const fit_fixture *F = fitted();
  double w[2], sum_err = 0.0, v[2], vs[2], wr[2], ref_err = 0.0;
  int good[2] = {0, 0}, tot[2] = {0, 0}, s, i, a;
  (void)state;
  for (s = 0; s < LSEQ; ++s)
    for (i = F->seq_start[s]; i < F->seq_start[s] + F->lp.len[s]; ++i) {
      assert_int_equal(tplvm_gplvm_mixture_weights(F->m, F->x + i * LQ, w), TPLVM_OK);
      if (fabs(w[0] + w[1] - 1.0) > sum_err) sum_err = fabs(w[0] + w[1] - 1.0);
      assert_true(w[0] >= 0.0 && w[1] >= 0.0);
      tot[F->lp.act[s]]++;
      if (w[F->lp.act[s]] > 0.8) good[F->lp.act[s]]++;
      if (i % 7 == 0) { /* the documented rule, computed independently */
        for (a = 0; a < 2; ++a) vs[a] = ref_mix_var(F->n, LQ, F->x, &F->L, a, &F->dk[a], F->x + i * LQ);
        ref_weights(2, LQ, vs, wr);
        for (a = 0; a < 2; ++a)
          if (fabs(w[a] - wr[a]) > ref_err) ref_err = fabs(w[a] - wr[a]);
      }
    }
  assert_int_equal(tplvm_gplvm_mixture_weights(F->m, F->far, w), TPLVM_OK);
  for (a = 0; a < 2; ++a) {
    assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, 1, F->far, LQ, NULL, 0, &v[a]),
                     TPLVM_OK);
    vs[a] = ref_mix_var(F->n, LQ, F->x, &F->L, a, &F->dk[a], F->far);
  }
  ref_weights(2, LQ, vs, wr);
  for (a = 0; a < 2; ++a)
    if (fabs(w[a] - wr[a]) > ref_err) ref_err = fabs(w[a] - wr[a]);
  printf("  mixture weights: own activity > 0.8 at %d/%d walk and %d/%d run frames;"
         " max |sum - 1| %.2g; vs independent rule: max error %.2g\n  20 units away: weights"
         " (%.4f, %.4f); mixture-subset variances (%.4g, %.4g), full one-step variances"
         " (%.4g, %.4g)\n", good[0], tot[0], good[1], tot[1], sum_err, ref_err, w[0], w[1],
         vs[0], vs[1], v[0], v[1]);
  CHECK_LE(sum_err, 1e-12, "weights sum to 1");
  assert_true(good[0] >= 0.8 * tot[0]);
  assert_true(good[1] >= 0.8 * tot[1]);
  CHECK_LE(fabs(w[0] + w[1] - 1.0), 1e-12, "far weights sum to 1");
  CHECK_LE(ref_err, 1e-9, "weights vs the documented rule");
  /* far from all data the rule still holds (checked above against the independent
     computation); the weights then reflect each activity's kernel, not proximity */
}

/* c. one-step prediction: near the training outputs, confident near data, and equal to an
   independent GP computation */
static void test_fit_dynamics_predict(void **state) {
  const fit_fixture *F = fitted();
  double mean[LQ], var, vfar, e_rms = 0.0, vmax[2] = {0.0, 0.0}, worst = 0.0;
  int npairs = 0, j, s, i, a, c;
  test_rng r = {0xc0ffeeull};
  (void)state;
  for (s = 0; s < LSEQ; ++s)
    for (i = F->seq_start[s]; i + 1 < F->seq_start[s] + F->lp.len[s]; ++i) {
      double dd;
      a = F->lp.act[s];
      assert_int_equal(
          tplvm_gplvm_dynamics_predict(F->m, a, 1, F->x + i * LQ, LQ, mean, LQ, &var),
          TPLVM_OK);
      dd = dist(LQ, mean, F->x + (i + 1) * LQ);
      e_rms += dd * dd;
      npairs++;
      if (var > vmax[a]) vmax[a] = var;
    }
  e_rms = sqrt(e_rms / npairs);
  printf("  one-step mean at training inputs: RMS error %.4f (%.2f%% of the spread);"
         " largest variance there: walk %.3g, run %.3g\n", e_rms, 100.0 * e_rms / F->spread,
         vmax[0], vmax[1]);
  CHECK_LE(e_rms, 0.1 * F->spread, "one-step mean at training inputs");
  for (a = 0; a < 2; ++a) {
    assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, 1, F->far, LQ, NULL, 0, &vfar),
                     TPLVM_OK);
    printf("  activity %d: one-step variance at the far point %.4g\n", a, vfar);
    assert_true(vmax[a] < vfar);
  }
  /* against an independent GP at new points, several in one call with padded strides */
  for (a = 0; a < 2; ++a) {
    enum { NP = 5, LDX = LQ + 2, LDM = LQ + 1 };
    double xs[NP * LDX], mb[NP * LDM], vb[NP], mr[LQ], vr;
    for (j = 0; j < NP; ++j) {
      int t = F->seq_start[a] + 3 * j + 1;
      for (c = 0; c < LQ; ++c)
        xs[j * LDX + c] = 0.5 * (F->x[t * LQ + c] + F->x[(t + 1) * LQ + c]) +
                          (j == NP - 1 ? 2.0 : 0.1) * test_normal(&r);
    }
    assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, NP, xs, LDX, mb, LDM, vb), TPLVM_OK);
    for (j = 0; j < NP; ++j) {
      ref_dyn_predict(F->n, LQ, F->x, &F->L, a, 0, &F->dk[a], xs + j * LDX, mr, &vr);
      for (c = 0; c < LQ; ++c) {
        double e = fabs(mb[j * LDM + c] - mr[c]) / (fabs(mr[c]) > 1.0 ? fabs(mr[c]) : 1.0);
        if (e > worst) worst = e;
      }
      if (fabs(vb[j] - vr) / vr > worst) worst = fabs(vb[j] - vr) / vr;
    }
  }
  printf("  dynamics_predict vs independent GP (fitted model): largest relative error %.2g\n",
         worst);
  CHECK_LE(worst, 1e-8, "dynamics_predict vs reference");
}

/* d. sampling: reproducible, and its one-step spread matches the predicted variance */
static void test_fit_sampling(void **state) {
  enum { T = 30, DRAWS = 2000 };
  const fit_fixture *F = fitted();
  tplvm_rng r1, r2, r3;
  double t1[(T + 1) * LQ], t2[(T + 1) * LQ], t3[(T + 1) * LQ], w1[T * 2], w2[T * 2];
  double x0[LQ], one[2 * LQ], w[2], mu[2 * LQ], s2[2], sm[LQ] = {0, 0, 0}, sq[LQ] = {0, 0, 0};
  double worst_v = 0.0, worst_m = 0.0;
  int j, c, a, differ = 0;
  (void)state;
  memcpy(x0, F->x + (F->seq_start[0] + 7) * LQ, sizeof x0);
  tplvm_rng_seed(&r1, 42);
  tplvm_rng_seed(&r2, 42);
  tplvm_rng_seed(&r3, 43);
  assert_int_equal(tplvm_gplvm_simulate(F->m, x0, T, &r1, t1, w1), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_simulate(F->m, x0, T, &r2, t2, w2), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_simulate(F->m, x0, T, &r3, t3, NULL), TPLVM_OK);
  assert_memory_equal(t1, t2, sizeof t1);
  assert_memory_equal(w1, w2, sizeof w1);
  assert_true(r1.state == r2.state);
  for (j = LQ; j < (T + 1) * LQ; ++j) differ += t1[j] != t3[j];
  assert_true(differ > (T * LQ) / 2);
  for (j = 0; j < (T + 1) * LQ; ++j) assert_true(isfinite(t1[j]) && isfinite(t3[j]));
  /* one-step draws at a walk frame, where the walk's weight is 1 to within 5e-6 (so no run
     draw is expected among the DRAWS): the spread matches the walk's predicted variance */
  assert_int_equal(tplvm_gplvm_mixture_weights(F->m, x0, w), TPLVM_OK);
  for (a = 0; a < 2; ++a)
    assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, 1, x0, LQ, mu + a * LQ, LQ, &s2[a]),
                     TPLVM_OK);
  printf("  at walk frame %d: weights (1 - %.3g, %.3g), walk one-step variance %.4g\n",
         F->seq_start[0] + 7, w[1], w[1], s2[0]);
  assert_true(w[1] < 5e-6);
  tplvm_rng_seed(&r1, 7);
  for (j = 0; j < DRAWS; ++j) {
    assert_int_equal(tplvm_gplvm_simulate(F->m, x0, 1, &r1, one, NULL), TPLVM_OK);
    assert_memory_equal(one, x0, sizeof x0);
    for (c = 0; c < LQ; ++c) {
      sm[c] += one[LQ + c];
      sq[c] += one[LQ + c] * one[LQ + c];
    }
  }
  for (c = 0; c < LQ; ++c) {
    double m_ = sm[c] / DRAWS, v_ = sq[c] / DRAWS - m_ * m_;
    double se = fabs(m_ - mu[c]) / sqrt(s2[0] / DRAWS);
    if (fabs(v_ / s2[0] - 1.0) > worst_v) worst_v = fabs(v_ / s2[0] - 1.0);
    if (se > worst_m) worst_m = se;
    printf("  %d one-step draws, dim %d: sample variance %.4g (predicted %.4g, %+.1f%%),"
           " mean off by %.2f SE\n", DRAWS, c, v_, s2[0], 100.0 * (v_ / s2[0] - 1.0), se);
  }
  CHECK_LE(worst_v, 0.15, "sample variance vs predicted");
  CHECK_LE(worst_m, 5.0, "sample mean vs predicted, in standard errors");
}

/* d'. where the activities compete (weights near 1/2, found by bisection between a walk and a
   run frame), a draw picks an activity with probability w_a: the draws split between the two
   predicted means in proportion to the weights, and their moments are the mixture's */
static void test_fit_sampling_mixture(void **state) {
  enum { DRAWS = 4000 };
  const fit_fixture *F = fitted();
  const double *xa = F->x + (F->seq_start[0] + 7) * LQ, *xb = F->x + (F->seq_start[1] + 7) * LQ;
  double lo = 0.0, hi = 1.0, x0[LQ], w[2], mu[2 * LQ], s2[2], one[2 * LQ], sep, sm[LQ], sq[LQ];
  double worst_v = 0.0;
  int it, c, j, a, n0 = 0;
  tplvm_rng r1;
  (void)state;
  for (it = 0; it < 60; ++it) {
    double t = 0.5 * (lo + hi);
    for (c = 0; c < LQ; ++c) x0[c] = (1.0 - t) * xa[c] + t * xb[c];
    assert_int_equal(tplvm_gplvm_mixture_weights(F->m, x0, w), TPLVM_OK);
    if (w[0] > 0.5) lo = t; else hi = t;
  }
  assert_int_equal(tplvm_gplvm_mixture_weights(F->m, x0, w), TPLVM_OK);
  for (a = 0; a < 2; ++a)
    assert_int_equal(tplvm_gplvm_dynamics_predict(F->m, a, 1, x0, LQ, mu + a * LQ, LQ, &s2[a]),
                     TPLVM_OK);
  sep = dist(LQ, mu, mu + LQ);
  printf("  competing point (t = %.4f): weights (%.4f, %.4f), means %.3f apart, one-step"
         " variances (%.4g, %.4g)\n", lo, w[0], w[1], sep, s2[0], s2[1]);
  assert_true(w[0] > 0.2 && w[0] < 0.8);
  for (c = 0; c < LQ; ++c) sm[c] = sq[c] = 0.0;
  tplvm_rng_seed(&r1, 99);
  for (j = 0; j < DRAWS; ++j) {
    assert_int_equal(tplvm_gplvm_simulate(F->m, x0, 1, &r1, one, NULL), TPLVM_OK);
    n0 += dist(LQ, one + LQ, mu) / sqrt(s2[0]) < dist(LQ, one + LQ, mu + LQ) / sqrt(s2[1]);
    for (c = 0; c < LQ; ++c) {
      sm[c] += one[LQ + c];
      sq[c] += one[LQ + c] * one[LQ + c];
    }
  }
  for (c = 0; c < LQ; ++c) {
    double em = w[0] * mu[c] + w[1] * mu[LQ + c];
    double ev = w[0] * (s2[0] + mu[c] * mu[c]) + w[1] * (s2[1] + mu[LQ + c] * mu[LQ + c]) -
                em * em;
    double m_ = sm[c] / DRAWS, v_ = sq[c] / DRAWS - m_ * m_;
    if (fabs(v_ / ev - 1.0) > worst_v) worst_v = fabs(v_ / ev - 1.0);
  }
  printf("  %d draws there: %d nearer the walk's mean (expected %.0f +- %.0f); largest"
         " relative error of the mixture variance %.3f\n", DRAWS, n0, DRAWS * w[0],
         sqrt(DRAWS * w[0] * w[1]), worst_v);
  if (sep > 8.0 * sqrt(s2[0] > s2[1] ? s2[0] : s2[1]))
    CHECK_LE(fabs(n0 - DRAWS * w[0]), 5.0 * sqrt(DRAWS * w[0] * w[1]), "activity picks");
  CHECK_LE(worst_v, 0.15, "mixture variance of the draws");
}

/* e. poses of simulated trajectories */
static void test_fit_poses(void **state) {
  enum { T = 60, K = 10 };
  const fit_fixture *F = fitted();
  tplvm_rng r1;
  double xs[(T + 1) * LQ], *poses = dalloc((size_t)(T + 1) * LD), ymean[LD] = {0};
  double data_rms = 0.0, data_max = 0.0, sim_max = 0.0, sim_rms = 0.0, pe = 0.0;
  double xm[(K + 1) * LQ], pm[(K + 1) * LD];
  int i, j, t0 = F->seq_start[0] + 5, n = F->n;
  (void)state;
  for (i = 0; i < n; ++i)
    for (j = 0; j < LD; ++j) ymean[j] += F->lp.y[i * LD + j] / n;
  for (i = 0; i < n; ++i) {
    double dd = dist(LD, F->lp.y + i * LD, ymean);
    data_rms += dd * dd / n;
    if (dd > data_max) data_max = dd;
  }
  data_rms = sqrt(data_rms);
  tplvm_rng_seed(&r1, 2024);
  assert_int_equal(tplvm_gplvm_simulate(F->m, F->x + t0 * LQ, T, &r1, xs, NULL), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(F->m, T + 1, xs, LQ, poses, LD, NULL, 0), TPLVM_OK);
  for (i = 0; i <= T; ++i) {
    double dd;
    for (j = 0; j < LD; ++j) assert_true(isfinite(poses[i * LD + j]));
    dd = dist(LD, poses + i * LD, ymean);
    sim_rms += dd * dd / (T + 1);
    if (dd > sim_max) sim_max = dd;
  }
  sim_rms = sqrt(sim_rms);
  /* the mean trajectory's poses against the training poses it follows */
  assert_int_equal(tplvm_gplvm_simulate(F->m, F->x + t0 * LQ, K, NULL, xm, NULL), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(F->m, K + 1, xm, LQ, pm, LD, NULL, 0), TPLVM_OK);
  for (j = 1; j <= K; ++j) {
    double dd = dist(LD, pm + j * LD, F->lp.y + (t0 + j) * LD);
    pe += dd * dd / K;
  }
  pe = sqrt(pe);
  printf("  sampled trajectory (%d steps) poses: RMS distance to the data mean %.3f, largest"
         " %.3f (data: %.3f, %.3f); mean-trajectory poses vs training poses: RMS %.4f\n", T,
         sim_rms, sim_max, data_rms, data_max, pe);
  free(poses);
  CHECK_LE(sim_max, 1.5 * data_max, "sampled poses stay at the data scale");
  CHECK_LE(0.3 * data_rms, sim_rms, "sampled poses do not collapse to the mean");
  CHECK_LE(pe, 0.2 * data_rms, "mean-trajectory poses vs training poses");
}

/* One-step prediction against the reference on a small model after set_params (posterior
   refreshed, per-activity hyperparameters), with differences, and an activity without
   sequences (the prior). */
static void test_predict_reference_small(void **state) {
  double y[SN * SD], x[SN * SQ], *p, xs[4 * SQ], mean[4 * SQ], var[4], worst = 0.0;
  tplvm_kernel dk;
  test_rng r = {0x51dull};
  int diff, bi, i, j, c, a;
  (void)state;
  small_data(y, x);
  default_dyn_kernel(&dk);
  for (bi = 0; bi < NBACKENDS; ++bi)
    for (diff = 0; diff < 2; ++diff) {
      layout L = {3, S_LEN, S_ACT, 3};
      ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
      tplvm_context c0;
      tplvm_gplvm *m;
      tplvm_kernel ka;
      int np;
      memset(&c0, 0, sizeof c0);
      c0.backend = BACKENDS[bi];
      o.diff = diff;
      m = make_gpdm(&c0, SN, SD, SQ, y, x, NULL, &L, NULL, o);
      np = tplvm_gplvm_num_params(m);
      assert_int_equal(np, SN * SQ + 3 + 3 * 4);
      p = dalloc((size_t)np);
      assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
      for (a = 0; a < 3; ++a) {
        assert_int_equal(tplvm_gplvm_dynamics_kernel(m, a, &ka), TPLVM_OK);
        assert_int_equal(ka.n_params, 4);
        for (i = 0; i < 4; ++i) assert_true(ka.log_params[i] == dk.log_params[i]);
      }
      for (i = 0; i < SN * SQ; ++i) p[i] += 0.2 * test_normal(&r);
      for (i = SN * SQ; i < np; ++i) p[i] += 0.3 * test_normal(&r);
      assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_OK);
      for (j = 0; j < 4; ++j)
        for (c = 0; c < SQ; ++c) xs[j * SQ + c] = 1.5 * test_normal(&r);
      for (a = 0; a < 3; ++a) {
        assert_int_equal(tplvm_gplvm_dynamics_kernel(m, a, &ka), TPLVM_OK);
        for (i = 0; i < 4; ++i) assert_true(ka.log_params[i] == p[SN * SQ + 3 + 4 * a + i]);
        assert_int_equal(tplvm_gplvm_dynamics_predict(m, a, 4, xs, SQ, mean, SQ, var), TPLVM_OK);
        for (j = 0; j < 4; ++j) {
          double mr[SQ], vr;
          if (a < 2) {
            ref_dyn_predict(SN, SQ, p, &L, a, diff, &ka, xs + j * SQ, mr, &vr);
          } else { /* no pairs: the prior */
            for (c = 0; c < SQ; ++c) mr[c] = diff ? xs[j * SQ + c] : 0.0;
            vr = ref_k_lp(&ka, ka.log_params, SQ, xs + j * SQ, xs + j * SQ, 1);
          }
          for (c = 0; c < SQ; ++c) {
            double e = relerr(mean[j * SQ + c], mr[c]);
            if (e > worst) worst = e;
          }
          if (fabs(var[j] - vr) / vr > worst) worst = fabs(var[j] - vr) / vr;
        }
      }
      free(p);
      tplvm_gplvm_destroy(m);
    }
  printf("  small-model dynamics_predict vs independent GP: largest relative error %.2g\n",
         worst);
  CHECK_LE(worst, 1e-8, "dynamics_predict (small) vs reference");
}

/* Far from all data (RBF + WHITE dynamics kernel, so k* underflows to 0) each activity
   predicts with its prior variance theta1_a + 1/theta3_a: the weights are then the closed form
   (theta1_a + 1/theta3_a)^(-Q/2), normalised, and even out only when the activities' prior
   variances agree. */
static void test_far_weights_closed_form(void **state) {
  double y[SN * SD], x[SN * SQ], *p, far[SQ] = {400.0, -300.0}, w[2], v[2], e[2], tot = 0.0;
  tplvm_kernel dk;
  layout L = {3, S_LEN, S_ACT, 2};
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  tplvm_gplvm *m;
  int a, off = SN * SQ + 3;
  (void)state;
  small_data(y, x);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  m = make_gpdm(NULL, SN, SD, SQ, y, x, NULL, &L, &dk, o);
  p = dalloc((size_t)tplvm_gplvm_num_params(m));
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  p[off + 3 + 0] = log(3.2); /* activity 1: theta1 = 3.2 instead of 0.8 */
  assert_int_equal(tplvm_gplvm_set_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_mixture_weights(m, far, w), TPLVM_OK);
  for (a = 0; a < 2; ++a) {
    assert_int_equal(tplvm_gplvm_dynamics_predict(m, a, 1, far, SQ, NULL, 0, &v[a]), TPLVM_OK);
    e[a] = pow(exp(p[off + 3 * a]) + 1.0 / exp(p[off + 3 * a + 2]), -0.5 * SQ);
    tot += e[a];
  }
  printf("  far weights, prior variances (%.4g, %.4g): (%.4f, %.4f), closed form (%.4f, %.4f)\n",
         v[0], v[1], w[0], w[1], e[0] / tot, e[1] / tot);
  CHECK_LE(fabs(v[0] - (0.8 + 1.0 / 50.0)), 1e-12, "far variance, activity 0");
  CHECK_LE(fabs(v[1] - (3.2 + 1.0 / 50.0)), 1e-12, "far variance, activity 1");
  CHECK_LE(fabs(w[0] - e[0] / tot), 1e-12, "far weight, activity 0");
  CHECK_LE(fabs(w[1] - e[1] / tot), 1e-12, "far weight, activity 1");
  free(p);
  tplvm_gplvm_destroy(m);
}

/* rng: seeding is deterministic, draws have the right moments */
static void test_rng_moments(void **state) {
  tplvm_rng a, b;
  double su = 0.0, sn = 0.0, sn2 = 0.0, umin = 1.0, umax = 0.0;
  int i, same = 0;
  enum { M = 20000 };
  (void)state;
  tplvm_rng_seed(&a, 0);
  tplvm_rng_seed(&b, 0);
  assert_true(a.state != 0);
  for (i = 0; i < 100; ++i) assert_true(tplvm_rng_uniform(&a) == tplvm_rng_uniform(&b));
  tplvm_rng_seed(&b, 1);
  for (i = 0; i < 100; ++i) same += tplvm_rng_uniform(&a) == tplvm_rng_uniform(&b);
  assert_true(same < 5);
  for (i = 0; i < M; ++i) {
    double u = tplvm_rng_uniform(&a), z = tplvm_rng_normal(&a);
    assert_true(u >= 0.0 && u < 1.0);
    if (u < umin) umin = u;
    if (u > umax) umax = u;
    su += u; sn += z; sn2 += z * z;
  }
  CHECK_LE(fabs(su / M - 0.5), 5.0 * sqrt(1.0 / 12.0 / M), "uniform mean");
  CHECK_LE(fabs(sn / M), 5.0 / sqrt((double)M), "normal mean");
  CHECK_LE(fabs(sn2 / M - 1.0), 5.0 * sqrt(2.0 / M), "normal variance");
  assert_true(umin < 1e-3 && umax > 1.0 - 1e-3);
}

/* ---- 5. errors ---------------------------------------------------------------------------- */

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
  double y[SN * SD], x[SN * SQ];
  tplvm_gplvm_desc base, d;
  tplvm_kernel dk, bad;
  layout L = {3, S_LEN, S_ACT, 2};
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  static const int SHORT[3] = {6, 5, 6}, LONG[3] = {6, 5, 8}, ONE[3] = {6, 1, 11};
  static const int ZERO[3] = {6, 0, 12}, NEG[3] = {6, -2, 14};
  static const int ACT_NEG[3] = {0, -1, 0}, ACT_BIG[3] = {0, 2, 0};
  static const int ACT8[3] = {0, 7, 0}, ACT9[3] = {0, 8, 0};
  (void)state;
  small_data(y, x);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  gpdm_desc(&base, SN, SD, SQ, y, x, NULL, &L, &dk, o);
  d = base; d.dynamics.seq_length = SHORT; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.seq_length = LONG; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.seq_length = ONE; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.seq_length = ZERO; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.seq_length = NEG; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.n_sequences = 2; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.n_sequences = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.seq_length = NULL; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_SEQUENCE);
  d = base; d.dynamics.seq_activity = ACT_NEG; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.seq_activity = ACT_BIG; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.n_activities = 0; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.n_activities = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.n_activities = TPLVM_MAX_ACTIVITIES + 1;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.n_activities = TPLVM_MAX_ACTIVITIES + 1; d.dynamics.seq_activity = NULL;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.n_activities = TPLVM_MAX_ACTIVITIES; d.dynamics.seq_activity = ACT9;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_ACTIVITY);
  d = base; d.dynamics.differences = 2; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  d = base; d.dynamics.differences = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  d = base; d.dynamics.fix_hyperparameters = 2; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  d = base; d.dynamics.balanced = -1; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  d = base; d.dynamics.balanced = 3; EXPECT_CREATE(&d, TPLVM_ERR_INVALID_FLAG);
  bad = dk; bad.n_params = 2; d = base; d.dynamics.kernel = &bad;
  EXPECT_CREATE(&d, TPLVM_ERR_INVALID_KERNEL);
  { /* the valid edges succeed: MAX_ACTIVITIES with the last one used, seq_activity NULL */
    tplvm_gplvm *m = NULL;
    d = base; d.dynamics.n_activities = TPLVM_MAX_ACTIVITIES; d.dynamics.seq_activity = ACT8;
    assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_num_params(m), SN * SQ + 3 + TPLVM_MAX_ACTIVITIES * 3);
    tplvm_gplvm_destroy(m);
    m = NULL;
    d = base; d.dynamics.seq_activity = NULL; d.dynamics.n_activities = 0;
    assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_num_params(m), SN * SQ + 3 + 3);
    tplvm_gplvm_destroy(m);
  }
}

static void test_call_errors(void **state) {
  double y[SN * SD], x[SN * SQ], xs[3 * SQ], mean[3 * SQ], var[3], w[2], traj[4 * SQ];
  double nanx[SQ], infx[SQ];
  tplvm_kernel dk, kk;
  layout L = {3, S_LEN, S_ACT, 2};
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  tplvm_gplvm_desc desc;
  tplvm_gplvm *plain = NULL, *m;
  tplvm_rng rng;
  unsigned long long st;
  int i;
  (void)state;
  small_data(y, x);
  rbf_white(&dk, 0.8, 1.3, 50.0);
  for (i = 0; i < 3 * SQ; ++i) xs[i] = 0.2 * i - 0.5;
  nanx[0] = 0.0; nanx[1] = NAN;
  infx[0] = INFINITY; infx[1] = 0.0;
  tplvm_rng_seed(&rng, 5);
  st = rng.state;
  /* a model without dynamics */
  memset(&desc, 0, sizeof desc);
  desc.n = SN; desc.d = SD; desc.q = SQ; desc.y = y; desc.x_init = x;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &plain), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_num_params(plain), SN * SQ + 3);
  fill(mean, 3 * SQ, -7.0); fill(var, 3, -7.0); fill(w, 2, -7.0); fill(traj, 4 * SQ, -7.0);
  assert_int_equal(tplvm_gplvm_dynamics_predict(plain, 0, 3, xs, SQ, mean, SQ, var),
                   TPLVM_ERR_NO_DYNAMICS);
  assert_int_equal(tplvm_gplvm_mixture_weights(plain, xs, w), TPLVM_ERR_NO_DYNAMICS);
  assert_int_equal(tplvm_gplvm_simulate(plain, xs, 3, &rng, traj, NULL), TPLVM_ERR_NO_DYNAMICS);
  assert_int_equal(tplvm_gplvm_simulate(plain, xs, 3, NULL, traj, NULL), TPLVM_ERR_NO_DYNAMICS);
  kk.n_nodes = -3;
  assert_int_equal(tplvm_gplvm_dynamics_kernel(plain, 0, &kk), TPLVM_ERR_NO_DYNAMICS);
  assert_int_equal(kk.n_nodes, -3);
  for (i = 0; i < 3 * SQ; ++i) assert_true(mean[i] == -7.0);
  for (i = 0; i < 3; ++i) assert_true(var[i] == -7.0);
  assert_true(w[0] == -7.0 && w[1] == -7.0);
  for (i = 0; i < 4 * SQ; ++i) assert_true(traj[i] == -7.0);
  assert_true(rng.state == st);
  tplvm_gplvm_destroy(plain);

  m = make_gpdm(NULL, SN, SD, SQ, y, x, NULL, &L, &dk, o);
  /* activity out of range */
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, -1, 3, xs, SQ, mean, SQ, var),
                   TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 2, 3, xs, SQ, mean, SQ, var),
                   TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_gplvm_dynamics_kernel(m, 2, &kk), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_gplvm_dynamics_kernel(m, -1, &kk), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(kk.n_nodes, -3);
  /* sizes, strides, NULLs, non-finite points */
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 0, 0, xs, SQ, mean, SQ, var),
                   TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 0, 3, xs, SQ - 1, mean, SQ, var),
                   TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 0, 3, xs, SQ, mean, SQ - 1, var),
                   TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 0, 3, xs, SQ, NULL, SQ, NULL),
                   TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 0, 3, NULL, SQ, mean, SQ, var),
                   TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_dynamics_predict(NULL, 0, 3, xs, SQ, mean, SQ, var),
                   TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_dynamics_predict(m, 0, 1, nanx, SQ, mean, SQ, var),
                   TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_mixture_weights(m, nanx, w), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_mixture_weights(m, infx, w), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_mixture_weights(m, NULL, w), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_mixture_weights(m, xs, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_simulate(m, xs, 0, &rng, traj, NULL), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_gplvm_simulate(m, xs, -2, NULL, traj, NULL), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_gplvm_simulate(m, nanx, 3, &rng, traj, NULL), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_simulate(m, infx, 3, NULL, traj, NULL), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_gplvm_simulate(m, NULL, 3, NULL, traj, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_simulate(m, xs, 3, NULL, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_simulate(NULL, xs, 3, NULL, traj, NULL), TPLVM_ERR_NULL_ARGUMENT);
  for (i = 0; i < 3 * SQ; ++i) assert_true(mean[i] == -7.0);
  for (i = 0; i < 3; ++i) assert_true(var[i] == -7.0);
  assert_true(w[0] == -7.0 && w[1] == -7.0);
  for (i = 0; i < 4 * SQ; ++i) assert_true(traj[i] == -7.0);
  assert_true(rng.state == st);
  /* the valid call right after works */
  assert_int_equal(tplvm_gplvm_simulate(m, xs, 3, &rng, traj, NULL), TPLVM_OK);
  assert_true(rng.state != st);
  tplvm_gplvm_destroy(m);
}

/* Every allocation of create (with dynamics, PCA start), a short fit, simulate,
   dynamics_predict and mixture_weights fails in turn: OUT_OF_MEMORY, outputs untouched, no
   leak; the objective allocates nothing. */
static void test_alloc_sweep(void **state) {
  double y[SN * SD], x[SN * SQ], xs[3 * SQ], mean[3 * SQ], var[3], w[2], traj[6 * SQ];
  double wts[5 * 2], *p0, *p1;
  tplvm_gplvm_desc desc;
  tplvm_lbfgs_param prm;
  layout L = {3, S_LEN, S_ACT, 2};
  ref_opts o = {0, 0, 0, 0, 1, 0, 0, 0.0, 0.0};
  int bi, variant, j;
  (void)state;
  small_data(y, x);
  for (j = 0; j < 3 * SQ; ++j) xs[j] = 0.3 * j - 0.6;
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 3;
  for (variant = 0; variant < 2; ++variant)
    for (bi = 0; bi < NBACKENDS; ++bi) {
      long k;
      int done = 0, failures = 0, i;
      o.diff = variant;
      gpdm_desc(&desc, SN, SD, SQ, y, variant ? x : NULL, NULL, &L, NULL, o);
      for (k = 1; k <= MAX_SWEEP && !done; ++k) {
        test_alloc al;
        tplvm_context ctx = test_context(&al, BACKENDS[bi]);
        tplvm_gplvm *m = SENTINEL_MODEL;
        tplvm_rng rng;
        unsigned long long st;
        tplvm_result r;
        double f;
        long calls;
        int np, stage = 0;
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
        calls = al.calls;
        assert_int_equal(tplvm_gplvm_objective(m, p0, &f, NULL), TPLVM_OK);
        assert_int_equal(tplvm_gplvm_objective(m, p0, &f, p1), TPLVM_OK);
        assert_int_equal(al.calls, calls); /* no allocation, not even a failed one */
        r = tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL);
        if (r < 0) {
          assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
          assert_int_equal(tplvm_gplvm_get_params(m, p1), TPLVM_OK);
          assert_memory_equal(p0, p1, (size_t)np * sizeof(double));
          stage = 1;
        }
        if (!stage) {
          fill(traj, 6 * SQ, -5.0);
          fill(wts, 10, -5.0);
          tplvm_rng_seed(&rng, 11);
          st = rng.state;
          r = tplvm_gplvm_simulate(m, xs, 5, &rng, traj, wts);
          if (r < 0) {
            assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
            for (i = 0; i < 6 * SQ; ++i) assert_true(traj[i] == -5.0);
            for (i = 0; i < 10; ++i) assert_true(wts[i] == -5.0);
            assert_true(rng.state == st);
            stage = 2;
          } else {
            assert_int_equal(r, TPLVM_OK);
          }
        }
        if (!stage) {
          fill(mean, 3 * SQ, -5.0);
          fill(var, 3, -5.0);
          r = tplvm_gplvm_dynamics_predict(m, 1, 3, xs, SQ, mean, SQ, var);
          if (r < 0) {
            assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
            for (i = 0; i < 3 * SQ; ++i) assert_true(mean[i] == -5.0);
            for (i = 0; i < 3; ++i) assert_true(var[i] == -5.0);
            stage = 3;
          } else {
            assert_int_equal(r, TPLVM_OK);
            for (i = 0; i < 3; ++i) assert_true(var[i] > 0.0);
          }
        }
        if (!stage) {
          fill(w, 2, -5.0);
          r = tplvm_gplvm_mixture_weights(m, xs, w);
          if (r < 0) {
            assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
            assert_true(w[0] == -5.0 && w[1] == -5.0);
            stage = 4;
          } else {
            assert_int_equal(r, TPLVM_OK);
            assert_true(fabs(w[0] + w[1] - 1.0) < 1e-12);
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
      /* create: model, workspace, tables (+ PCA scratch); fit; simulate; predict; weights */
      assert_true(failures >= (variant ? 7 : 8));
      printf("  gpdm create+fit+simulate+dynamics_predict+mixture_weights (%s, %s): %d"
             " allocation failures handled\n", variant ? "x_init, differences" : "PCA",
             BACKEND_NAMES[BACKENDS[bi]], failures);
    }
}

int tplvm_test_gpdm(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_objective_reference),
    cmocka_unit_test(test_balanced_closed_form),
    cmocka_unit_test(test_sequence_boundaries),
    cmocka_unit_test(test_gradient_fd),
    cmocka_unit_test(test_no_first_prior),
    cmocka_unit_test(test_summary),
    cmocka_unit_test(test_rng_moments),
    cmocka_unit_test(test_far_weights_closed_form),
    cmocka_unit_test(test_predict_reference_small),
    cmocka_unit_test(test_fit_mean_simulation),
    cmocka_unit_test(test_fit_mixture_weights),
    cmocka_unit_test(test_fit_dynamics_predict),
    cmocka_unit_test(test_fit_sampling),
    cmocka_unit_test(test_fit_sampling_mixture),
    cmocka_unit_test(test_fit_poses),
    cmocka_unit_test(test_create_errors),
    cmocka_unit_test(test_call_errors),
    cmocka_unit_test(test_alloc_sweep),
  };
  return cmocka_run_group_tests_name("gpdm", tests, NULL, fit_teardown);
}
