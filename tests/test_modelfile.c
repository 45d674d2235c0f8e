/* Model files (tplvm_gplvm_save / _load), feature-mapping files (tplvm_features_save /
   _load) and a runtime that drives a skeleton from its file alone: for every kind of model (GP-LVM with options, GPDM with learnt, fixed, balanced and
   difference dynamics over activities, the locally linear prior, back-constraints by kernel
   matrix and by a learnt phase) a reload gives the same objective and gradient bit for bit,
   the same predictions, the same bytes when saved again, and a continued fit equal to the
   saved model's; every truncation, every corrupted byte and crafted inconsistent sizes give a
   code; allocation failures leak nothing. */
#define _POSIX_C_SOURCE 200809L /* mkstemp, close */
#include <unistd.h>
#include "common.h"
#include "ref.h"
#include "gait_motion.h"

enum { N = 60, D = 6, Q = 3 };

/* a smooth curve in D dimensions in two sequences, with a little noise */
static void make_y(double *y) {
  test_rng r = {12345};
  int i, j;
  for (i = 0; i < N; ++i) {
    double t = (i % 30) * 0.21 + (i >= 30 ? 0.4 : 0.0);
    for (j = 0; j < D; ++j) y[i * D + j] = sin(t * (1 + j % 3) + j) + 0.3 * j + 0.02 * test_normal(&r);
  }
}

typedef struct model_case {
  const char *name;
  tplvm_gplvm *m;
} model_case;

static unsigned char *save_model(const tplvm_gplvm *m, size_t *n) {
  unsigned char *b;
  assert_int_equal(tplvm_gplvm_save(m, NULL, 0, n), TPLVM_OK);
  b = (unsigned char *)malloc(*n);
  assert_non_null(b);
  assert_int_equal(tplvm_gplvm_save(m, b, *n - 1, n), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_gplvm_save(m, b, *n, n), TPLVM_OK);
  return b;
}

static void fit_a_little(tplvm_gplvm *m, int iters) {
  tplvm_lbfgs_param p;
  tplvm_lbfgs_param_init(&p);
  p.max_iterations = iters;
  assert_true(tplvm_gplvm_fit(m, &p, NULL, NULL, NULL) >= 0);
}

/* The reload: same bytes, objective, gradient, predictions, and continued fit. */
static void check_reload(const char *name, tplvm_gplvm *m) {
  size_t n, n2;
  unsigned char *b = save_model(m, &n), *b2;
  tplvm_gplvm *l = NULL;
  int np = tplvm_gplvm_num_params(m), i;
  double *p = (double *)malloc(sizeof(double) * np), *p2 = (double *)malloc(sizeof(double) * np);
  double *g = (double *)malloc(sizeof(double) * np), *g2 = (double *)malloc(sizeof(double) * np);
  double f, f2, xs[4 * Q], mu[4 * D], mu2[4 * D], v[4], v2[4];
  assert_int_equal(tplvm_gplvm_load(NULL, b, n, &l), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_num_params(l), np);
  b2 = save_model(l, &n2);
  assert_true(n2 == n);
  assert_memory_equal(b, b2, n);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_get_params(l, p2), TPLVM_OK);
  assert_memory_equal(p, p2, sizeof(double) * np);
  assert_int_equal(tplvm_gplvm_objective(m, p, &f, g), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(l, p, &f2, g2), TPLVM_OK);
  assert_memory_equal(&f, &f2, sizeof f);
  assert_memory_equal(g, g2, sizeof(double) * np);
  for (i = 0; i < 4 * Q; ++i) xs[i] = 0.7 * sin(1.1 * i);
  assert_int_equal(tplvm_gplvm_predict(m, 4, xs, Q, mu, D, v, 1), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_predict(l, 4, xs, Q, mu2, D, v2, 1), TPLVM_OK);
  assert_memory_equal(mu, mu2, sizeof mu);
  assert_memory_equal(v, v2, sizeof v);
  /* a continued fit: from the reloaded model as from the original */
  fit_a_little(m, 15);
  fit_a_little(l, 15);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_get_params(l, p2), TPLVM_OK);
  assert_memory_equal(p, p2, sizeof(double) * np);
  printf("  %-28s %7lu bytes: same bytes, objective %.6g and gradient bitwise, predictions and"
         " 15 more iterations equal\n", name, (unsigned long)n, f);
  tplvm_gplvm_destroy(l);
  free(b); free(b2); free(p); free(p2); free(g); free(g2);
}

static tplvm_gplvm *make_model(int kind, double *y, int **nbr_out, double **w_out, double **kbc) {
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  static int lens[2] = {30, 30}, act[2] = {0, 1};
  static const int *nbrs[Q];
  static const double *wts[Q], *bck[Q];
  static int phase_kind[Q];
  static double phase[N];
  int i;
  memset(&desc, 0, sizeof desc);
  desc.n = N; desc.d = D; desc.q = Q; desc.y = y;
  switch (kind) {
    case 0: /* GP-LVM with every option */
      desc.scale_data = 1;
      desc.x_prior_precision = 0.5;
      desc.include_constants = 1;
      desc.no_hyper_prior = 1;
      break;
    case 1: /* GPDM: two activities, learnt, balanced */
    case 2: /* fixed hyperparameters, differences */
      desc.dynamics.n_sequences = 2;
      desc.dynamics.seq_length = lens;
      desc.dynamics.seq_activity = act;
      desc.dynamics.n_activities = 2;
      desc.dynamics.balanced = kind == 1;
      desc.dynamics.fix_hyperparameters = kind == 2;
      desc.dynamics.differences = kind == 2;
      break;
    case 3: { /* LL-GPDM: the prior on dimensions 0 and 2 */
      tplvm_lle_cov cov;
      int k = 4;
      memset(&cov, 0, sizeof cov);
      cov.n_nodes = 1;
      cov.node[0].type = TPLVM_COV_EUCLIDEAN;
      cov.node[0].f = y;
      cov.node[0].ldf = D;
      cov.node[0].dim = D;
      *nbr_out = (int *)malloc(sizeof(int) * N * k);
      *w_out = (double *)malloc(sizeof(double) * N * k);
      assert_int_equal(tplvm_lle_weights(NULL, N, &cov, k, -1.0, *nbr_out, *w_out), TPLVM_OK);
      nbrs[0] = nbrs[2] = *nbr_out; nbrs[1] = NULL;
      wts[0] = wts[2] = *w_out; wts[1] = NULL;
      desc.ll_nbr = nbrs; desc.ll_w = wts; desc.ll_k = k; desc.ll_sigma2 = 0.3;
      desc.dynamics.n_sequences = 2;
      desc.dynamics.seq_length = lens;
      break;
    }
    case 4: { /* back-constraints: an RBF matrix on Y for dimension 1, a learnt phase on 0 */
      tplvm_kernel kr;
      tplvm_kernel_init(&kr);
      assert_int_equal(tplvm_kernel_add_rbf(&kr, 1.0, 0.5, NULL), TPLVM_OK);
      *kbc = (double *)malloc(sizeof(double) * N * N);
      assert_int_equal(tplvm_kernel_matrix(NULL, &kr, N, D, y, D, *kbc, N), TPLVM_OK);
      bck[0] = NULL; bck[1] = *kbc; bck[2] = NULL;
      phase_kind[0] = TPLVM_PHASE_COS; phase_kind[1] = phase_kind[2] = TPLVM_PHASE_NONE;
      for (i = 0; i < N; ++i) phase[i] = 0.21 * (i % 30);
      desc.bc_k = bck;
      desc.bc_phase = phase_kind;
      desc.phase = phase;
      desc.n_phase = N;
      desc.phase_gamma = 2.0;
      desc.dynamics.n_sequences = 2;
      desc.dynamics.seq_length = lens;
      break;
    }
  }
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  fit_a_little(m, 20);
  return m;
}

static const char *NAMES[5] = {"GP-LVM, scaled, lambda", "GPDM, 2 activities, balanced",
                               "GPDM, fixed, differences", "LL-GPDM (dims 0, 2)",
                               "back-constrained + phase"};

static void test_model_reload(void **state) {
  double y[N * D];
  int k;
  (void)state;
  make_y(y);
  for (k = 0; k < 5; ++k) {
    int *nbr = NULL;
    double *w = NULL, *kbc = NULL;
    tplvm_gplvm *m = make_model(k, y, &nbr, &w, &kbc);
    check_reload(NAMES[k], m);
    tplvm_gplvm_destroy(m);
    free(nbr); free(w); free(kbc);
  }
}

static void test_model_file_errors(void **state) {
  double y[N * D];
  int *nbr = NULL, k;
  double *w = NULL, *kbc = NULL;
  size_t n, i, flips = 0;
  unsigned char *b, *c;
  tplvm_gplvm *m, *l = (tplvm_gplvm *)(void *)&flips, *keep = l;
  test_alloc A;
  tplvm_context ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
  (void)state;
  make_y(y);
  m = make_model(4, y, &nbr, &w, &kbc); /* the richest file: MODL, DYNM, BCON */
  b = save_model(m, &n);
  c = (unsigned char *)malloc(n);
  /* every truncation */
  for (i = 0; i < n; ++i) {
    tplvm_result r = tplvm_gplvm_load(&ctx, b, i, &l);
    assert_true(r == TPLVM_ERR_TRUNCATED || r == TPLVM_ERR_CHECKSUM || (i < 8 && r == TPLVM_ERR_BAD_MAGIC));
    assert_ptr_equal(l, keep);
    assert_int_equal(A.live, 0);
  }
  /* single-byte corruptions (one in every 97 bytes, each bit of it in turn) */
  for (i = 0; i < n; i += 97)
    for (k = 0; k < 8; ++k) {
      tplvm_result r;
      memcpy(c, b, n);
      c[i] ^= (unsigned char)(1u << k);
      r = tplvm_gplvm_load(&ctx, c, n, &l);
      assert_true(r < 0);
      assert_ptr_equal(l, keep);
      assert_int_equal(A.live, 0);
      ++flips;
    }
  /* crafted: resealed, so only validation stands between the bytes and the model */
  {
    /* n, d, q in MODL (any value but the stored one), then its three 0/1 flags */
    static const size_t at[] = {24, 28, 32, 36, 40, 44};
    static const unsigned vals[] = {1u, 0u, 2u, 7u, 61u, 0xFFFFFFFFu};
    size_t a, v;
    for (a = 0; a < sizeof at / sizeof at[0]; ++a)
      for (v = a < 3 ? 0 : 2; v < sizeof vals / sizeof vals[0]; ++v) {
        tplvm_result r;
        memcpy(c, b, n);
        c[at[a]] = (unsigned char)vals[v]; c[at[a] + 1] = (unsigned char)(vals[v] >> 8);
        c[at[a] + 2] = (unsigned char)(vals[v] >> 16); c[at[a] + 3] = (unsigned char)(vals[v] >> 24);
        { /* reseal */
          unsigned long long h = 0xCBF29CE484222325ull;
          size_t j;
          for (j = 0; j + 8 < n; ++j) h = (h ^ c[j]) * 0x100000001B3ull;
          for (j = 0; j < 8; ++j) c[n - 8 + j] = (unsigned char)(h >> (8 * j));
        }
        r = tplvm_gplvm_load(&ctx, c, n, &l);
        if (r == TPLVM_OK) { /* only a value equal to the stored one may load */
          assert_memory_equal(c, b, n);
          tplvm_gplvm_destroy(l);
          l = keep;
        } else {
          assert_true(r == TPLVM_ERR_CORRUPT || r == TPLVM_ERR_TRUNCATED);
        }
        assert_ptr_equal(l, keep);
        assert_int_equal(A.live, 0);
      }
  }
  /* foreign input */
  assert_int_equal(tplvm_gplvm_load(&ctx, "TPLVMRT", 8, &l), TPLVM_ERR_BAD_MAGIC);
  memcpy(c, b, n);
  c[8] = 9;
  assert_int_equal(tplvm_gplvm_load(&ctx, c, n, &l), TPLVM_ERR_BAD_VERSION);
  assert_int_equal(tplvm_gplvm_load(&ctx, NULL, n, &l), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_load(&ctx, b, n, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_gplvm_save(NULL, NULL, 0, &n), TPLVM_ERR_NULL_ARGUMENT);
  /* allocation failure at every allocation of a load */
  {
    long calls;
    ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
    assert_int_equal(tplvm_gplvm_load(&ctx, b, n, &l), TPLVM_OK);
    calls = A.calls;
    tplvm_gplvm_destroy(l);
    l = keep;
    for (i = 1; i <= (size_t)calls; ++i) {
      tplvm_result r;
      ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
      A.fail_at = (long)i;
      r = tplvm_gplvm_load(&ctx, b, n, &l);
      assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
      assert_ptr_equal(l, keep);
      assert_int_equal(A.live, 0);
    }
    printf("  model file of %lu bytes: %lu truncations, %lu bit flips, crafted sizes, foreign"
           " input and %ld allocation failures give codes, no leak\n", (unsigned long)n,
           (unsigned long)n, (unsigned long)flips, calls);
  }
  tplvm_gplvm_destroy(m);
  free(b); free(c); free(nbr); free(w); free(kbc);
}

#ifndef TPLVM_NO_STDIO
static void test_model_file_path(void **state) {
  double y[N * D];
  char path[64];
  int fd, *nbr = NULL;
  double *w = NULL, *kbc = NULL, f1, f2;
  tplvm_gplvm *m, *l = NULL;
  double *p;
  (void)state;
  make_y(y);
  m = make_model(1, y, &nbr, &w, &kbc);
  strcpy(path, "/tmp/tplvm_model_XXXXXX");
  fd = mkstemp(path);
  assert_true(fd >= 0);
  close(fd);
  assert_int_equal(tplvm_gplvm_save_file(m, path), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_load_file(NULL, path, &l), TPLVM_OK);
  p = (double *)malloc(sizeof(double) * tplvm_gplvm_num_params(m));
  tplvm_gplvm_get_params(m, p);
  assert_int_equal(tplvm_gplvm_objective(m, p, &f1, NULL), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(l, p, &f2, NULL), TPLVM_OK);
  assert_memory_equal(&f1, &f2, sizeof f1);
  assert_int_equal(tplvm_gplvm_load_file(NULL, "/nonexistent/model.tplvm", &l), TPLVM_ERR_IO);
  { /* a directory opens and seeks on Linux and reports a huge size: a clean IO code */
    tplvm_runtime *rt = NULL;
    tplvm_features *f = NULL;
    tplvm_motion *mo = NULL;
    assert_int_equal(tplvm_gplvm_load_file(NULL, "/tmp", &l), TPLVM_ERR_IO);
    assert_int_equal(tplvm_runtime_load_file(NULL, "/tmp", &rt), TPLVM_ERR_IO);
    assert_int_equal(tplvm_features_load_file(NULL, "/tmp", &f), TPLVM_ERR_IO);
    assert_int_equal(tplvm_bvh_load_file(NULL, "/tmp", &mo, NULL), TPLVM_ERR_IO);
    assert_null(rt);
    assert_null(f);
    assert_null(mo);
  }
  remove(path);
  free(p);
  tplvm_gplvm_destroy(l);
  tplvm_gplvm_destroy(m);
}
#endif

/* ---- the feature mapping ---- */

static tplvm_motion *gait_motion(int frames, double phase0) {
  gait_style st;
  gait_default_style(GAIT_WALK, 1.3, &st);
  return test_gait_motion(NULL, &st, frames, 0, phase0, 0.0, NULL, NULL);
}

static void test_features_file(void **state) {
  tplvm_motion *mo = gait_motion(50, 0.3);
  tplvm_features_desc fd;
  tplvm_features *f = NULL, *g = NULL, *keep = (tplvm_features *)(void *)&fd;
  size_t n, n2, i;
  unsigned char *b, *b2;
  double *y, *y2, *c1, *c2;
  int dim, T = mo->n_frames;
  test_alloc A;
  tplvm_context ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
  tplvm_root_state rs;
  long calls;
  (void)state;
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z;
  assert_int_equal(tplvm_features_create(NULL, &fd, 1, (const tplvm_motion *const *)&mo, &f), TPLVM_OK);
  dim = tplvm_features_dim(f);
  assert_int_equal(tplvm_features_save(f, NULL, 0, &n), TPLVM_OK);
  b = (unsigned char *)malloc(n);
  assert_int_equal(tplvm_features_save(f, b, n, &n), TPLVM_OK);
  assert_int_equal(tplvm_features_load(&ctx, b, n, &g), TPLVM_OK);
  assert_int_equal(tplvm_features_dim(g), dim);
  assert_int_equal(tplvm_features_save(g, NULL, 0, &n2), TPLVM_OK);
  b2 = (unsigned char *)malloc(n2);
  assert_int_equal(tplvm_features_save(g, b2, n2, &n2), TPLVM_OK);
  assert_true(n2 == n);
  assert_memory_equal(b, b2, n);
  y = (double *)malloc(sizeof(double) * T * dim);
  y2 = (double *)malloc(sizeof(double) * T * dim);
  c1 = (double *)malloc(sizeof(double) * T * mo->n_channels);
  c2 = (double *)malloc(sizeof(double) * T * mo->n_channels);
  assert_int_equal(tplvm_features_encode(f, mo, y, dim), TPLVM_OK);
  assert_int_equal(tplvm_features_encode(g, mo, y2, dim), TPLVM_OK);
  assert_memory_equal(y, y2, sizeof(double) * T * dim);
  assert_int_equal(tplvm_features_root_state(g, mo, 0, &rs), TPLVM_OK);
  assert_int_equal(tplvm_features_decode(f, T, y, dim, &rs, c1, mo->n_channels), TPLVM_OK);
  assert_int_equal(tplvm_features_decode(g, T, y, dim, &rs, c2, mo->n_channels), TPLVM_OK);
  assert_memory_equal(c1, c2, sizeof(double) * T * mo->n_channels);
  tplvm_features_destroy(g);
  assert_int_equal(A.live, 0);
  /* truncations and corruptions */
  g = keep;
  for (i = 0; i < n; ++i) {
    tplvm_result r = tplvm_features_load(&ctx, b, i, &g);
    assert_true(r == TPLVM_ERR_TRUNCATED || r == TPLVM_ERR_CHECKSUM || (i < 8 && r == TPLVM_ERR_BAD_MAGIC));
    assert_ptr_equal(g, keep);
  }
  for (i = 0; i < n; ++i) {
    memcpy(b2, b, n);
    b2[i] ^= 0x10;
    assert_true(tplvm_features_load(&ctx, b2, n, &g) < 0);
    assert_ptr_equal(g, keep);
  }
  assert_int_equal(A.live, 0);
  /* allocation failures */
  ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
  assert_int_equal(tplvm_features_load(&ctx, b, n, &g), TPLVM_OK);
  calls = A.calls;
  tplvm_features_destroy(g);
  for (i = 1; i <= (size_t)calls; ++i) {
    ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
    A.fail_at = (long)i;
    g = keep;
    assert_int_equal(tplvm_features_load(&ctx, b, n, &g), TPLVM_ERR_OUT_OF_MEMORY);
    assert_ptr_equal(g, keep);
    assert_int_equal(A.live, 0);
  }
  printf("  feature mapping (%d features) file of %lu bytes: same bytes, encode and decode"
         " bitwise; every truncation and byte flip a code\n", dim, (unsigned long)n);
  free(b); free(b2); free(y); free(y2); free(c1); free(c2);
  tplvm_features_destroy(f);
  tplvm_motion_destroy(mo);
}

/* ---- a runtime that drives a skeleton from its file alone ---- */

static void test_runtime_with_skeleton(void **state) {
  enum { FR = 40, T = 60 };
  tplvm_motion *mo[2];
  tplvm_features_desc fd;
  tplvm_features *f = NULL;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  tplvm_runtime_desc rd;
  tplvm_runtime *rt = NULL, *rt2 = NULL;
  tplvm_runtime_info info;
  tplvm_runtime_state *st = NULL;
  const char *names[2] = {"walk", "run"};
  int lens[2] = {FR, FR}, act[2] = {0, 1}, dim, nc, nj, t, j;
  double *y, *feats, *chans, *dec, *pos, *rot, *pos2, *rot2, x0[Q];
  unsigned char *file, *mem;
  size_t fsize, sbytes;
  tplvm_root_state start = {{1.5, 0.0, -2.0}, 30.0};
  test_alloc A;
  tplvm_context ctx = test_context(&A, TPLVM_BACKEND_DEFAULT);
  (void)state;
  mo[0] = gait_motion(FR, 0.0);
  mo[1] = gait_motion(FR, 2.0);
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z;
  assert_int_equal(tplvm_features_create(NULL, &fd, 2, (const tplvm_motion *const *)mo, &f), TPLVM_OK);
  dim = tplvm_features_dim(f);
  nc = mo[0]->n_channels;
  nj = mo[0]->n_joints;
  y = (double *)malloc(sizeof(double) * 2 * FR * dim);
  assert_int_equal(tplvm_features_encode(f, mo[0], y, dim), TPLVM_OK);
  assert_int_equal(tplvm_features_encode(f, mo[1], y + FR * dim, dim), TPLVM_OK);
  memset(&desc, 0, sizeof desc);
  desc.n = 2 * FR; desc.d = dim; desc.q = Q; desc.y = y;
  desc.dynamics.n_sequences = 2; desc.dynamics.seq_length = lens;
  desc.dynamics.seq_activity = act; desc.dynamics.n_activities = 2;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  fit_a_little(m, 30);
  memset(&rd, 0, sizeof rd);
  rd.features = f; rd.skeleton = mo[0]; rd.activity_names = names;
  /* what create refuses */
  rd.features = NULL;
  assert_int_equal(tplvm_runtime_create(NULL, m, &rd, &rt), TPLVM_ERR_NO_FEATURES);
  rd.features = f;
  rd.frame_time = -1.0;
  assert_int_equal(tplvm_runtime_create(NULL, m, &rd, &rt), TPLVM_ERR_INVALID_FRAME_TIME);
  rd.frame_time = 0.0;
  assert_null(rt);
  assert_int_equal(tplvm_runtime_create(NULL, m, &rd, &rt), TPLVM_OK);
  /* the file alone: save, free everything it came from, load */
  assert_int_equal(tplvm_runtime_save(rt, NULL, 0, &fsize), TPLVM_OK);
  file = (unsigned char *)malloc(fsize);
  assert_int_equal(tplvm_runtime_save(rt, file, fsize, &fsize), TPLVM_OK);
  tplvm_runtime_destroy(rt);
  assert_int_equal(tplvm_runtime_load(&ctx, file, fsize, &rt2), TPLVM_OK);
  printf("  runtime with skeleton and features: %lu bytes on file, %lu allocated on load (%.2fx)\n",
         (unsigned long)fsize, (unsigned long)A.bytes, (double)A.bytes / (double)fsize);
  CHECK_LE((double)A.bytes / (double)fsize, 3.0, "memory of a loaded runtime / file size");
  assert_int_equal(tplvm_runtime_query(rt2, &info), TPLVM_OK);
  assert_true(info.has_features && info.has_skeleton && info.n_joints == nj && info.n_channels == nc);
  assert_true(info.n_sequences == 2 && info.n_activities == 2 && info.d == dim);
  assert_true(info.frame_time == mo[0]->frame_time);
  assert_string_equal(tplvm_runtime_activity_name(rt2, 1), "run");
  assert_null(tplvm_runtime_activity_name(rt2, 2));
  assert_int_equal(tplvm_runtime_skeleton(rt2)->n_joints, nj);
  /* one character, T frames, against the library's own decode and FK of its features */
  sbytes = tplvm_runtime_state_size(rt2);
  mem = (unsigned char *)malloc(sbytes + 3);
  assert_int_equal(tplvm_runtime_state_init(rt2, mem + 3, sbytes - 1, &st), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_runtime_state_init(rt2, mem + 3, sbytes, &st), TPLVM_OK); /* unaligned */
  assert_int_equal(tplvm_runtime_start_state(rt2, 1, 0, x0), TPLVM_OK);
  {
    double *lat = (double *)malloc(sizeof(double) * 2 * FR * Q);
    tplvm_gplvm_latent(m, lat, Q);
    assert_memory_equal(x0, lat + FR * Q, sizeof x0); /* the run's first frame */
    free(lat);
  }
  assert_int_equal(tplvm_runtime_state_start(rt2, st, x0, &start), TPLVM_OK);
  feats = (double *)malloc(sizeof(double) * T * dim);
  chans = (double *)malloc(sizeof(double) * T * nc);
  dec = (double *)malloc(sizeof(double) * T * nc);
  pos = (double *)malloc(sizeof(double) * nj * 3); rot = (double *)malloc(sizeof(double) * nj * 9);
  pos2 = (double *)malloc(sizeof(double) * nj * 3); rot2 = (double *)malloc(sizeof(double) * nj * 9);
  for (t = 0; t < T; ++t) {
    if (t) assert_int_equal(tplvm_runtime_advance(rt2, st), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_frame(rt2, st, NULL, NULL, feats + t * dim, chans + t * nc, NULL), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_fk(rt2, st, pos, rot), TPLVM_OK);
    assert_int_equal(tplvm_fk(tplvm_runtime_skeleton(rt2), chans + t * nc, pos2, rot2), TPLVM_OK);
    assert_memory_equal(pos, pos2, sizeof(double) * nj * 3);
    assert_memory_equal(rot, rot2, sizeof(double) * nj * 9);
  }
  assert_int_equal(tplvm_features_decode(tplvm_runtime_features(rt2), T, feats, dim, &start, dec, nc), TPLVM_OK);
  assert_memory_equal(chans, dec, sizeof(double) * T * nc);
  { /* the root walks on: the character left its start */
    double dx = pos[0] - start.position[0], dy = pos[1] - start.position[1];
    printf("  one character, %d frames from the run's start: channels equal tplvm_features_decode"
           " bitwise, FK equal; the root moved %.3g\n", T, sqrt(dx * dx + dy * dy));
    assert_true(dx * dx + dy * dy > 0.01);
  }
  /* a state of one runtime is refused by another */
  assert_int_equal(tplvm_runtime_create(NULL, m, NULL, &rt), TPLVM_OK);
  assert_int_equal(tplvm_runtime_advance(rt, st), TPLVM_ERR_STATE_MISMATCH);
  {
    size_t sb = tplvm_runtime_state_size(rt);
    unsigned char *m2 = (unsigned char *)malloc(sb);
    tplvm_runtime_state *s2 = NULL;
    assert_int_equal(tplvm_runtime_state_init(rt, m2, sb, &s2), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_frame(rt, s2, NULL, NULL, NULL, chans, NULL), TPLVM_ERR_NO_FEATURES);
    assert_int_equal(tplvm_runtime_state_fk(rt, s2, pos, rot), TPLVM_ERR_NO_SKELETON);
    free(m2);
  }
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  assert_int_equal(A.live, 0);
  for (j = 0; j < 2; ++j) tplvm_motion_destroy(mo[j]);
  free(y); free(file); free(mem); free(feats); free(chans); free(dec);
  free(pos); free(rot); free(pos2); free(rot2);
  tplvm_features_destroy(f);
  tplvm_gplvm_destroy(m);
}

int tplvm_test_modelfile(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_model_reload),
    cmocka_unit_test(test_model_file_errors),
#ifndef TPLVM_NO_STDIO
    cmocka_unit_test(test_model_file_path),
#endif
    cmocka_unit_test(test_features_file),
    cmocka_unit_test(test_runtime_with_skeleton),
  };
  return cmocka_run_group_tests_name("model and feature files", tests, NULL, NULL);
}
