/* The topology models of the paper's Fig. 2 (Secs. 4.1-4.2) on procedural walks and runs
   (examples/gait.h), smaller than examples/topology_fig2.c: LL-GPDM with topology (b), with
   topology and transitions (c), back-constrained GPDM with topology (e), with topology and
   transitions (f). Checks the circular correlation between the latent angle and the gait phase
   and how much the transition terms shrink the distance between the walk and run contact
   points; the hybrid of Fig. 1(c) simulated; plus the centred transition covariance (TPLVM_COV_TRANSITION_CENTRED) against the
   literal one, and bad inputs of the phase/transition helpers (a learnable phase of the wrong
   stated length included). */
#include "ref.h"
#include "../examples/gait.h"

enum { TS = 4, TF = 40, TN = TS * TF, TD = GAIT_CHANNELS, TQ = 3, TK = 8 };

typedef struct topo_data {
  double y[TN * TD], phase[TN], cph[TN], sph[TN], t[TN], x0[TN * TQ];
  int set[TN], act[TN];
} topo_data;

static void topo_make(topo_data *g) {
  static const double speeds[TS] = {1.1, 1.5, 3.0, 3.8};
  int lc[TN], rc[TN], s, i, c, pick = 0;
  double best = 1e300, pca[TN * TQ];
  tplvm_gplvm_desc pd;
  tplvm_gplvm *pm;
  for (s = 0; s < TS; ++s) {
    gait_style st;
    gait_params gp;
    gait_default_style(s < 2 ? GAIT_WALK : GAIT_RUN, speeds[s], &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30.0; gp.frames = TF; gp.phase0 = 0.9 * s; gp.seed = 7 + s; gp.noise = 0.5;
    assert_int_equal(gait_generate(&st, &gp, g->y + (size_t)s * TF * TD, g->phase + s * TF,
                                   lc + s * TF, rc + s * TF), 0);
  }
  for (i = 0; i < TN; ++i) {
    g->cph[i] = cos(g->phase[i]);
    g->sph[i] = sin(g->phase[i]);
    g->t[i] = fmod(g->phase[i] / GAIT_TWO_PI + 0.25, 1.0);
    g->set[i] = lc[i] ? 0 : (rc[i] ? 1 : -1);
    g->act[i] = i >= 2 * TF;
  }
  memset(&pd, 0, sizeof pd);
  pd.n = TN; pd.d = TD; pd.q = TQ; pd.y = g->y; pd.scale_data = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &pd, &pm), TPLVM_OK);
  tplvm_gplvm_latent(pm, pca, TQ);
  tplvm_gplvm_destroy(pm);
  for (c = 0; c < TQ; ++c) { /* the PCA column least correlated with the phase */
    double sx = 0, sc = 0, ss = 0, cc = 0, s2 = 0, r;
    for (i = 0; i < TN; ++i) {
      sx += pca[i * TQ + c] * pca[i * TQ + c];
      sc += pca[i * TQ + c] * g->cph[i];
      ss += pca[i * TQ + c] * g->sph[i];
      cc += g->cph[i] * g->cph[i];
      s2 += g->sph[i] * g->sph[i];
    }
    r = sc * sc / (sx * cc) + ss * ss / (sx * s2);
    if (r < best) { best = r; pick = c; }
  }
  for (i = 0; i < TN; ++i) {
    g->x0[i * TQ] = g->cph[i];
    g->x0[i * TQ + 1] = g->sph[i];
    g->x0[i * TQ + 2] = pca[i * TQ + pick];
  }
}

/* LLE weights of one latent dimension, as in the example. */
static void topo_lle(const topo_data *g, const double *feat, int dim, int trans, double reg,
                     int *nbr, double *w) {
  static double fs[TN * TD];
  tplvm_lle_cov cov;
  double mx = 0.0, sc = 1.0;
  int i, j, e;
  if (trans) {
    for (i = 0; i < TN; ++i)
      for (j = 0; j < i; ++j)
        if (g->set[i] >= 0 && g->set[i] == g->set[j]) {
          double dd = 0.0;
          for (e = 0; e < dim; ++e)
            dd += (feat[i * dim + e] - feat[j * dim + e]) * (feat[i * dim + e] - feat[j * dim + e]);
          if (dd > mx) mx = dd;
        }
    if (mx > 0.0) sc = 1.0 / sqrt(2.0 * mx);
  }
  for (i = 0; i < TN * dim; ++i) fs[i] = feat[i] * sc;
  memset(&cov, 0, sizeof cov);
  cov.node[0].type = TPLVM_COV_EUCLIDEAN;
  cov.node[0].f = fs; cov.node[0].ldf = (size_t)dim; cov.node[0].dim = dim;
  cov.n_nodes = 1;
  if (trans) {
    cov.node[1].type = TPLVM_COV_TRANSITION_CENTRED;
    cov.node[1].t = g->t; cov.node[1].set = g->set; cov.node[1].beta = 50.0;
    cov.node[2].type = TPLVM_COV_SUM; cov.node[2].a = 0; cov.node[2].b = 1;
    cov.n_nodes = 3;
  }
  assert_int_equal(tplvm_lle_weights(NULL, TN, &cov, TK, reg, nbr, w), TPLVM_OK);
}

/* Back-constraint matrix: RBF on the features; with trans, the RBF gated off at the
   transition frames plus Eq. 9 / n_trans (tplvm_transition_gate explains why). */
static void topo_bc(const topo_data *g, const double *feat, int dim, double width, int trans,
                    double *k) {
  tplvm_kernel rbf;
  int i, nt = 0, set[TN];
  double s[TN];
  tplvm_kernel_init(&rbf);
  assert_int_equal(tplvm_kernel_add_rbf(&rbf, 1.0, width, NULL), TPLVM_OK);
  assert_int_equal(tplvm_kernel_matrix(NULL, &rbf, TN, dim, feat, (size_t)dim, k, TN), TPLVM_OK);
  if (!trans) return;
  for (i = 0; i < TN; ++i)
    if (g->set[i] >= 0) { s[nt] = g->t[i]; set[nt++] = g->set[i]; }
  {
    double *kt = (double *)malloc(sizeof(double) * TN * TN);
    double *gt = (double *)malloc(sizeof(double) * TN * TN);
    assert_non_null(kt);
    assert_non_null(gt);
    assert_int_equal(tplvm_transition_similarity(TN, g->t, nt, s, set, 200.0, kt, TN), TPLVM_OK);
    assert_int_equal(tplvm_transition_gate(TN, g->t, nt, s, 200.0, gt, TN), TPLVM_OK);
    for (i = 0; i < TN * TN; ++i) k[i] = k[i] * gt[i] + kt[i] / nt;
    free(kt);
    free(gt);
  }
}

/* circ: circular correlation of the phase with the latent angle of dims (0, 1), each
   dimension scaled by its standard deviation (the eccentric angle when the loop is an ellipse
   along the axes: a topological circle need not be round); circ_raw: with the raw angle. */
typedef struct topo_fig { double circ, circ_raw, contact; } topo_fig;

static double topo_circ(const topo_data *g, const double *x, const double *c, const double *sd) {
  double cm = 0, sm = 0, cp = 0, sp = 0, rm, rp;
  int i;
  for (i = 0; i < TN; ++i) {
    double a = atan2((x[i * TQ + 1] - c[1]) / sd[1], (x[i * TQ] - c[0]) / sd[0]);
    cm += cos(a - g->phase[i]); sm += sin(a - g->phase[i]);
    cp += cos(a + g->phase[i]); sp += sin(a + g->phase[i]);
  }
  rm = sqrt(cm * cm + sm * sm) / TN;
  rp = sqrt(cp * cp + sp * sp) / TN;
  return rm > rp ? rm : rp;
}

static topo_fig topo_measure(const topo_data *g, const double *x) {
  topo_fig f;
  double c[3] = {0, 0, 0}, v[3] = {0, 0, 0}, one[2] = {1, 1}, spread = 0, sum = 0;
  int i, j, e, cnt = 0;
  for (i = 0; i < TN; ++i)
    for (e = 0; e < 3; ++e) c[e] += x[i * TQ + e] / TN;
  for (i = 0; i < TN; ++i)
    for (e = 0; e < 3; ++e) v[e] += (x[i * TQ + e] - c[e]) * (x[i * TQ + e] - c[e]) / TN;
  spread = v[0] + v[1] + v[2];
  v[0] = sqrt(v[0]);
  v[1] = sqrt(v[1]);
  f.circ = topo_circ(g, x, c, v);
  f.circ_raw = topo_circ(g, x, c, one);
  for (i = 0; i < TN; ++i)
    for (j = 0; j < TN; ++j)
      if (g->set[i] >= 0 && g->set[i] == g->set[j] && !g->act[i] && g->act[j]) {
        double d = 0;
        for (e = 0; e < 3; ++e) d += (x[i * TQ + e] - x[j * TQ + e]) * (x[i * TQ + e] - x[j * TQ + e]);
        sum += sqrt(d);
        ++cnt;
      }
  f.contact = sum / cnt / sqrt(spread);
  return f;
}

/* Fits model (b) ll = 1, trans = 0; (c) 1, 1; (e) 0, 0; (f) 0, 1. */
static topo_fig topo_fit(const topo_data *g, int ll, int trans, int iters) {
  static int nbr[TQ][TN * TK];
  static double w[TQ][TN * TK];
  double *bk[TQ], x[TN * TQ];
  const int *cn[TQ];
  const double *cw[TQ], *cb[TQ];
  int lens[TS] = {TF, TF, TF, TF}, acts[TS] = {0, 0, 1, 1}, c;
  tplvm_gplvm_desc d;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  tplvm_result r;
  for (c = 0; c < TQ; ++c) {
    const double *feat = c == 0 ? g->cph : c == 1 ? g->sph : g->y;
    int dim = c < 2 ? 1 : TD;
    bk[c] = NULL;
    if (ll) {
      topo_lle(g, feat, dim, trans, c < 2 ? -1.0 : 1.0, nbr[c], w[c]);
    } else {
      bk[c] = (double *)malloc(sizeof(double) * TN * TN);
      assert_non_null(bk[c]);
      topo_bc(g, feat, dim, c < 2 ? 0.05 : 0.02, trans && c == 2, bk[c]);
    }
    cn[c] = nbr[c]; cw[c] = w[c]; cb[c] = bk[c];
  }
  memset(&d, 0, sizeof d);
  d.n = TN; d.d = TD; d.q = TQ; d.y = g->y; d.scale_data = 1; d.x_init = g->x0;
  d.dynamics.n_sequences = TS; d.dynamics.seq_length = lens; d.dynamics.seq_activity = acts;
  d.dynamics.n_activities = 2; d.dynamics.balanced = 1;
  if (ll) { d.ll_nbr = cn; d.ll_w = cw; d.ll_k = TK; d.ll_sigma2 = 3e-6; }
  else d.bc_k = cb;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  r = tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL);
  assert_true(r > 0);
  tplvm_gplvm_latent(m, x, TQ);
  tplvm_gplvm_destroy(m);
  for (c = 0; c < TQ; ++c) free(bk[c]);
  return topo_measure(g, x);
}

static void test_fig2_topology(void **state) {
  static topo_data g;
  topo_fig f[4];
  static const char *names[4] = {"(b) LL topology", "(c) LL topology + transitions",
                                 "(e) BC topology", "(f) BC topology + transitions"};
  int i, iters = test_quick() ? 60 : 200;
  (void)state;
  topo_make(&g);
  for (i = 0; i < 4; ++i) {
    f[i] = topo_fit(&g, i < 2, i % 2, iters);
    printf("  %-31s circular corr %.4f (raw angle %.4f), walk-run contact distance / spread"
           " %.3f\n", names[i], f[i].circ, f[i].circ_raw, f[i].contact);
  }
  printf("  transitions shrink the contact distance %.1fx (LL), %.1fx (BC)\n",
         f[0].contact / f[1].contact, f[2].contact / f[3].contact);
  if (test_quick()) return;
  for (i = 0; i < 4; ++i) CHECK_LE(0.99, f[i].circ, names[i]);
  CHECK_LE(3.0 * f[1].contact, f[0].contact, "LL: transitions shrink the contact distance 3x");
  CHECK_LE(3.0 * f[3].contact, f[2].contact, "BC: transitions shrink the contact distance 3x");
}

/* The hybrid of Fig. 1(c) as topology_fig2's (g): back-constraints on every dimension (the
   cylinder, and the gated pose kernel plus Eq. 9 on dimension 3) and the locally linear prior
   on dimension 3, with the two-activity dynamics. Simulated by the mixture mean from the first
   frame of a walk and of a run, each trajectory must stay on the data (over its last 100
   steps, the median distance to the nearest training frame within 0.1 of the latent spread)
   and keep moving (its last 50 steps at least half the training frames' mean step), with its
   activities printed. */
static int cmp_dbl(const void *a, const void *b) {
  double u = *(const double *)a, v = *(const double *)b;
  return u < v ? -1 : u > v;
}

static void test_hybrid_simulation(void **state) {
  enum { STEPS = 300 };
  static topo_data g;
  static int nbr[TN * TK];
  static double w[TN * TK], xs[(STEPS + 1) * TQ], wts[STEPS * 2];
  double *bk[TQ], x[TN * TQ], spread = 0.0, c[TQ] = {0, 0, 0}, train_step = 0.0;
  const int *cn[TQ] = {NULL, NULL, nbr};
  const double *cw[TQ] = {NULL, NULL, w}, *cb[TQ];
  int lens[TS] = {TF, TF, TF, TF}, acts[TS] = {0, 0, 1, 1}, i, e, s0, n_step = 0;
  tplvm_gplvm_desc d;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  (void)state;
  topo_make(&g);
  for (e = 0; e < TQ; ++e) {
    bk[e] = (double *)malloc(sizeof(double) * TN * TN);
    assert_non_null(bk[e]);
    topo_bc(&g, e == 0 ? g.cph : e == 1 ? g.sph : g.y, e < 2 ? 1 : TD, e < 2 ? 0.05 : 0.02,
            e == 2, bk[e]);
    cb[e] = bk[e];
  }
  topo_lle(&g, g.y, TD, 0, 1.0, nbr, w);
  memset(&d, 0, sizeof d);
  d.n = TN; d.d = TD; d.q = TQ; d.y = g.y; d.scale_data = 1; d.x_init = g.x0;
  d.dynamics.n_sequences = TS; d.dynamics.seq_length = lens; d.dynamics.seq_activity = acts;
  d.dynamics.n_activities = 2; d.dynamics.balanced = 1;
  d.ll_nbr = cn; d.ll_w = cw; d.ll_k = TK; d.ll_sigma2 = 3e-6;
  d.bc_k = cb;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = test_quick() ? 60 : 300;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  tplvm_gplvm_latent(m, x, TQ);
  for (i = 0; i < TN; ++i)
    for (e = 0; e < TQ; ++e) c[e] += x[i * TQ + e] / TN;
  for (i = 0; i < TN; ++i)
    for (e = 0; e < TQ; ++e) spread += (x[i * TQ + e] - c[e]) * (x[i * TQ + e] - c[e]) / TN;
  spread = sqrt(spread);
  for (i = 0; i + 1 < TN; ++i)
    if ((i + 1) % TF) {
      double dd = 0.0;
      for (e = 0; e < TQ; ++e) dd += (x[(i + 1) * TQ + e] - x[i * TQ + e]) * (x[(i + 1) * TQ + e] - x[i * TQ + e]);
      train_step += sqrt(dd);
      ++n_step;
    }
  train_step /= n_step;
  for (s0 = 0; s0 < 2; ++s0) {
    int start = s0 ? 2 * TF : 0, dom[2] = {0, 0}, t;
    double off[100], best, last = 0.0;
    assert_int_equal(tplvm_gplvm_simulate(m, x + start * TQ, STEPS, NULL, xs, wts), TPLVM_OK);
    for (t = 0; t < STEPS; ++t) dom[wts[t * 2 + 1] > 0.5]++;
    for (t = 0; t < 100; ++t) { /* distance of step STEPS - t to the training frames */
      const double *xe = xs + (size_t)(STEPS - t) * TQ;
      off[t] = HUGE_VAL;
      for (i = 0; i < TN; ++i) {
        double dd = 0.0;
        for (e = 0; e < TQ; ++e) dd += (xe[e] - x[i * TQ + e]) * (xe[e] - x[i * TQ + e]);
        if (dd < off[t]) off[t] = dd;
      }
      off[t] = sqrt(off[t]) / spread;
    }
    qsort(off, 100, sizeof off[0], cmp_dbl);
    best = off[50];
    for (t = STEPS - 50; t < STEPS; ++t) {
      double dd = 0.0;
      for (e = 0; e < TQ; ++e) dd += (xs[(t + 1) * TQ + e] - xs[t * TQ + e]) * (xs[(t + 1) * TQ + e] - xs[t * TQ + e]);
      last += sqrt(dd) / 50.0;
    }
    printf("  hybrid simulated from a %s frame: walk %d steps, run %d; last 100 steps %.3f"
           " (median; largest %.3f) of the spread from a training frame; last steps %.3f"
           " (training %.3f)\n", s0 ? "run" : "walk", dom[0], dom[1], best, off[99], last,
           train_step);
    if (test_quick()) continue;
    CHECK_LE(best, 0.1, "the trajectory ends on the data");
    CHECK_LE(0.5 * train_step, last, "the trajectory keeps moving");
  }
  tplvm_gplvm_destroy(m);
  for (e = 0; e < TQ; ++e) free(bk[e]);
}

/* The literal Eq. 6 (TPLVM_COV_TRANSITION) does not depend on the point i whose neighbours
   are sought: C_jj = 0 for every transition frame j, 1 for the others, so with SUM it moves
   every frame's neighbourhood towards the transition frames, however far they are. The centred
   form does not touch the neighbours of a frame outside the sets. Here 1-D features 0..19,
   frames 0 and 19 form one set; frame 10 should keep 9 and 11 as neighbours. */
static void test_transition_neighbours(void **state) {
  enum { N = 20 };
  double f[N], t[N], w[N * 2];
  int set[N], nbr[N * 2], i, kind;
  (void)state;
  for (i = 0; i < N; ++i) { f[i] = 0.05 * i; t[i] = 0.0; set[i] = (i == 0 || i == N - 1) ? 0 : -1; }
  for (kind = 0; kind < 2; ++kind) {
    tplvm_lle_cov c;
    int far;
    memset(&c, 0, sizeof c);
    c.n_nodes = 3;
    c.node[0].type = TPLVM_COV_EUCLIDEAN; c.node[0].f = f; c.node[0].ldf = 1; c.node[0].dim = 1;
    c.node[1].type = kind ? TPLVM_COV_TRANSITION_CENTRED : TPLVM_COV_TRANSITION;
    c.node[1].t = t; c.node[1].set = set; c.node[1].beta = 1.0;
    c.node[2].type = TPLVM_COV_SUM; c.node[2].a = 0; c.node[2].b = 1;
    assert_int_equal(tplvm_lle_weights(NULL, N, &c, 2, -1.0, nbr, w), TPLVM_OK);
    far = nbr[10 * 2] == 0 || nbr[10 * 2] == N - 1 || nbr[10 * 2 + 1] == 0 || nbr[10 * 2 + 1] == N - 1;
    printf("  %s: neighbours of frame 10: %d, %d; of frame 0: %d, %d\n",
           kind ? "TRANSITION_CENTRED" : "TRANSITION (literal)", nbr[20], nbr[21], nbr[0], nbr[1]);
    if (kind) {
      assert_false(far);
      assert_true(nbr[0] == N - 1); /* a transition frame's first neighbour: its set partner */
    } else {
      assert_true(far); /* the flaw the centred form removes */
    }
  }
}

/* Bad inputs of the topology helpers. */
static void test_topology_bad_inputs(void **state) {
  enum { N = 12 };
  double cph[N], t[N], w[N * 3], k[N * N], s[2] = {0.0, 0.5};
  int set[N], nbr[N * 3], sset[2] = {0, 1}, i;
  tplvm_lle_cov c;
  (void)state;
  for (i = 0; i < N; ++i) { cph[i] = cos(1.0); t[i] = 0.1 * i; set[i] = -1; }
  memset(&c, 0, sizeof c);
  c.n_nodes = 1;
  c.node[0].type = TPLVM_COV_EUCLIDEAN; c.node[0].f = cph; c.node[0].ldf = 1; c.node[0].dim = 1;
  /* a constant phase: every local covariance is zero */
  assert_int_equal(tplvm_lle_weights(NULL, N, &c, 3, -1.0, nbr, w), TPLVM_ERR_DUPLICATE_POINTS);
  /* K >= N */
  for (i = 0; i < N; ++i) cph[i] = cos(0.5 * i);
  assert_int_equal(tplvm_lle_weights(NULL, N, &c, N, -1.0, nbr, w), TPLVM_ERR_INVALID_NEIGHBOURS);
  /* centred transition with every set empty: the Euclidean weights unchanged */
  {
    double w0[N * 3];
    int n0[N * 3];
    assert_int_equal(tplvm_lle_weights(NULL, N, &c, 3, -1.0, n0, w0), TPLVM_OK);
    c.n_nodes = 3;
    c.node[1].type = TPLVM_COV_TRANSITION_CENTRED; c.node[1].t = t; c.node[1].set = set;
    c.node[1].beta = 1.0;
    c.node[2].type = TPLVM_COV_SUM; c.node[2].a = 0; c.node[2].b = 1;
    assert_int_equal(tplvm_lle_weights(NULL, N, &c, 3, -1.0, nbr, w), TPLVM_OK);
    for (i = 0; i < N * 3; ++i) {
      assert_int_equal(nbr[i], n0[i]);
      CHECK_LE(fabs(w[i] - w0[i]), 1e-12, "no members: centred transition term is zero");
    }
    c.node[1].beta = 0.0;
    assert_int_equal(tplvm_lle_weights(NULL, N, &c, 3, -1.0, nbr, w), TPLVM_ERR_INVALID_COVARIANCE);
  }
  /* an empty transition set list (n_trans = 0) for Eq. 9 */
  assert_int_equal(tplvm_transition_similarity(N, t, 0, s, sset, 1.0, k, N), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_transition_similarity(N, t, 2, s, sset, 1.0, k, N), TPLVM_OK);
  { /* a learnable phase whose stated length is not the number of frames */
    double y[N * 4], ph[N + 1];
    int bcp[3] = {TPLVM_PHASE_COS, TPLVM_PHASE_SIN, TPLVM_PHASE_NONE}, bad[3] = {N - 1, N + 1, 0}, b;
    tplvm_gplvm_desc d;
    tplvm_gplvm *m = NULL;
    for (i = 0; i < N * 4; ++i) y[i] = sin(0.7 * i) + 0.1 * cos(1.9 * i);
    for (i = 0; i <= N; ++i) ph[i] = 0.5 * i;
    memset(&d, 0, sizeof d);
    d.n = N; d.d = 4; d.q = 3; d.y = y;
    d.bc_phase = bcp; d.phase = ph; d.phase_gamma = 1.0;
    for (b = 0; b < 3; ++b) {
      d.n_phase = bad[b];
      assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_ERR_PHASE_LENGTH);
      assert_null(m);
    }
    d.n_phase = N;
    assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
    tplvm_gplvm_destroy(m);
  }
}

/* The learnable phase (beyond the paper): model (e) with its cos/sin back-constraints on a
   per-frame phase that is optimised with the model, started from the phase with noise
   (0.5 rad). Learning it must bring the phase closer to the generator's; the latent angle's
   correlation with the phase is printed beside that of model (e) on the noisy phase held
   fixed (it need not improve: with the phase free, x = K(phi) a may bend the circle). Also the
   gradient through the phase by finite differences, with dynamics and a free dimension. */
static double circ_of(int n, const double *a, const double *b) {
  double cm = 0, sm = 0;
  int i;
  for (i = 0; i < n; ++i) { cm += cos(a[i] - b[i]); sm += sin(a[i] - b[i]); }
  return sqrt(cm * cm + sm * sm) / n;
}

static tplvm_real phase_eval(void *u, const tplvm_real *x, tplvm_real *g, int n) {
  double f;
  (void)n;
  return tplvm_gplvm_objective((tplvm_gplvm *)u, x, &f, g) < 0 ? HUGE_VAL : f;
}

static void test_learnable_phase(void **state) {
  static topo_data g;
  static double noisy[TN], cn[TN], sn[TN], x0[TN * TQ], x[TN * TQ], k0[TN * TN], k1[TN * TN];
  int lens[TS] = {TF, TF, TF, TF}, acts[TS] = {0, 0, 1, 1}, bcp[TQ] = {TPLVM_PHASE_COS, TPLVM_PHASE_SIN, 0};
  int i, np, iters = test_quick() ? 40 : 200;
  unsigned long long st = 12345;
  double *p, circ_fixed, circ_learnt, ph_before, ph_after;
  const double *bk[TQ];
  tplvm_gplvm_desc d;
  tplvm_gplvm *m;
  tplvm_lbfgs_param prm;
  tplvm_gradient_info gc;
  (void)state;
  topo_make(&g);
  for (i = 0; i < TN; ++i) { /* Box-Muller noise, fixed seed */
    double u1, u2;
    st ^= st << 13; st ^= st >> 7; st ^= st << 17; u1 = ((st >> 11) + 0.5) / 9007199254740992.0;
    st ^= st << 13; st ^= st >> 7; st ^= st << 17; u2 = ((st >> 11) + 0.5) / 9007199254740992.0;
    noisy[i] = g.phase[i] + 0.5 * sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
    cn[i] = cos(noisy[i]); sn[i] = sin(noisy[i]);
    x0[i * TQ] = cn[i]; x0[i * TQ + 1] = sn[i]; x0[i * TQ + 2] = g.x0[i * TQ + 2];
  }
  memset(&d, 0, sizeof d);
  d.n = TN; d.d = TD; d.q = TQ; d.y = g.y; d.scale_data = 1; d.x_init = x0;
  d.dynamics.n_sequences = TS; d.dynamics.seq_length = lens; d.dynamics.seq_activity = acts;
  d.dynamics.n_activities = 2; d.dynamics.balanced = 1;
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  /* (e) on the noisy phase, fixed */
  topo_bc(&g, cn, 1, 0.05, 0, k0);
  topo_bc(&g, sn, 1, 0.05, 0, k1);
  bk[0] = k0; bk[1] = k1; bk[2] = NULL;
  d.bc_k = bk;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  tplvm_gplvm_latent(m, x, TQ);
  tplvm_gplvm_destroy(m);
  circ_fixed = topo_measure(&g, x).circ;
  /* the same with the phase learnt */
  d.bc_k = NULL;
  d.bc_phase = bcp; d.phase = noisy; d.n_phase = TN; d.phase_gamma = 0.05;
  assert_int_equal(tplvm_gplvm_create(NULL, &d, &m), TPLVM_OK);
  np = tplvm_gplvm_num_params(m);
  p = (double *)malloc(sizeof(double) * np);
  assert_non_null(p);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  for (i = 0; i < np; ++i) p[i] += 0.01 * sin(1.3 * i); /* not a stationary point */
  assert_int_equal(tplvm_check_gradient(NULL, phase_eval, m, np, p, 1e-6, 1e-8, &gc), TPLVM_OK);
  printf("  learnable phase: gradient check max_error %.2g (%d parameters, %d phases)\n", gc.max_error, np, TN);
  CHECK_LE(gc.max_error, 1e-6, "learnable phase: gradient");
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  tplvm_gplvm_latent(m, x, TQ);
  tplvm_gplvm_destroy(m);
  circ_learnt = topo_measure(&g, x).circ;
  ph_before = circ_of(TN, noisy, g.phase);
  ph_after = circ_of(TN, p + np - TN, g.phase);
  printf("  phase vs the generator's: start %.4f, learnt %.4f; latent angle vs phase: fixed noisy"
         " phase %.4f, learnt %.4f\n", ph_before, ph_after, circ_fixed, circ_learnt);
  free(p);
  if (test_quick()) return;
  CHECK_LE(ph_before + 0.03, ph_after, "the learnt phase is closer to the true one");
}

int tplvm_test_topology(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_transition_neighbours),
    cmocka_unit_test(test_topology_bad_inputs),
    cmocka_unit_test(test_fig2_topology),
    cmocka_unit_test(test_hybrid_simulation),
    cmocka_unit_test(test_learnable_phase),
  };
  return cmocka_run_group_tests_name("topology", tests, NULL, NULL);
}
