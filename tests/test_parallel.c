/* Parallel work through the context's hook: the built-in products split by rows across the
   tasks of tplvm_pthreads_create's pool give bitwise the results of the serial code (GEMM,
   SYRK, Cholesky, SPD inverse, triangular solves, a GP-LVM objective and gradient and a short
   fit), for 2, 3 and 5 threads and both micro-kernels; the hook is really used (its job and
   task counts); the pool's argument errors. */
#include "common.h"

typedef struct counted {
  tplvm_parallel pool; /* the pthreads pool the counting hook forwards to */
  long jobs, tasks;
} counted;

static void counting_run(tplvm_task_fn task, void *arg, int n_tasks, void *user) {
  counted *c = (counted *)user;
  c->jobs++;
  c->tasks += n_tasks;
  c->pool.run(task, arg, n_tasks, c->pool.user_data);
}

static tplvm_context par_ctx(tplvm_backend b, counted *c, int threads) {
  tplvm_context ctx;
  memset(&ctx, 0, sizeof ctx);
  ctx.backend = b;
  memset(c, 0, sizeof *c);
  if (threads > 1) {
    assert_int_equal(tplvm_pthreads_create(NULL, threads, &c->pool), TPLVM_OK);
    ctx.parallel.run = counting_run;
    ctx.parallel.user_data = c;
    ctx.parallel.n_threads = threads;
  }
  return ctx;
}

static void random_fill(test_rng *r, double *a, size_t n) {
  size_t i;
  for (i = 0; i < n; ++i) a[i] = test_normal(r);
}

static void spd(test_rng *r, int n, double *a) { /* A = B B^T / n + I */
  double *b = dalloc((size_t)n * n);
  int i, j, k;
  random_fill(r, b, (size_t)n * n);
  for (i = 0; i < n; ++i)
    for (j = 0; j <= i; ++j) {
      double s = 0.0;
      for (k = 0; k < n; ++k) s += b[i * n + k] * b[j * n + k];
      a[i * n + j] = a[j * n + i] = s / n + (i == j);
    }
  free(b);
}

/* every linear-algebra call of one backend, for T threads, into out (5 results back to back) */
static void la_all(tplvm_backend be, int T, int n, const double *a0, const double *b0,
                   const double *g0, double *out, long *jobs) {
  counted cnt;
  tplvm_context c = par_ctx(be, &cnt, T);
  size_t nn = (size_t)n * n;
  double *o = out;
  memcpy(o, g0, nn * sizeof(double)); /* C = 0.7 A B^T - 0.3 C, A, B n x (n - 37) */
  assert_int_equal(tplvm_gemm(&c, 0, 1, n, n, n - 37, 0.7, b0, (size_t)n, a0, (size_t)n, -0.3, o,
                              (size_t)n), TPLVM_OK);
  o += nn;
  memcpy(o, g0, nn * sizeof(double));
  assert_int_equal(tplvm_syrk_lower(&c, n, n - 11, 1.3, b0, (size_t)n, 0.5, o, (size_t)n), TPLVM_OK);
  o += nn;
  memcpy(o, a0, nn * sizeof(double));
  assert_int_equal(tplvm_chol_factor(&c, n, o, (size_t)n, NULL), TPLVM_OK);
  memcpy(o + nn, g0, nn * sizeof(double)); /* L^-1 G and L^-T of it */
  assert_int_equal(tplvm_trsm_lower(&c, 0, n, n, o, (size_t)n, o + nn, (size_t)n), TPLVM_OK);
  assert_int_equal(tplvm_trsm_lower(&c, 1, n, n, o, (size_t)n, o + nn, (size_t)n), TPLVM_OK);
  o += 2 * nn;
  memcpy(o, out + 2 * nn, nn * sizeof(double));
  assert_int_equal(tplvm_chol_inverse(&c, n, o, (size_t)n), TPLVM_OK);
  *jobs = cnt.jobs;
  if (T > 1) tplvm_pthreads_destroy(&cnt.pool);
}

static void test_linalg_bitwise(void **state) {
  static const tplvm_backend BE[2] = {TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC};
  static const int TH[3] = {2, 3, 5};
  enum { N = 301 };
  test_rng r = {0x9a7ull};
  double *a = dalloc((size_t)N * N), *b = dalloc((size_t)N * N), *g = dalloc((size_t)N * N);
  double *ref = dalloc(5u * N * N), *got = dalloc(5u * N * N);
  int bi, ti;
  long jobs;
  (void)state;
  spd(&r, N, a);
  random_fill(&r, b, (size_t)N * N);
  random_fill(&r, g, (size_t)N * N);
  for (bi = 0; bi < 2; ++bi) {
    la_all(BE[bi], 1, N, a, b, g, ref, &jobs);
    assert_int_equal(jobs, 0);
    for (ti = 0; ti < 3; ++ti) {
      memset(got, 0, 5u * N * N * sizeof(double));
      la_all(BE[bi], TH[ti], N, a, b, g, got, &jobs);
      assert_true(jobs > 0); /* the products did go through the hook */
      assert_memory_equal(got, ref, 5u * N * N * sizeof(double));
    }
    printf("  %s, n = %d: gemm, syrk, chol, trsm (both), inverse bitwise equal for 2, 3, 5 "
           "threads (%ld jobs through the hook at 5)\n", bi ? "plainc" : "builtin", N, jobs);
  }
  free(a); free(b); free(g); free(ref); free(got);
}

/* Triangular solves with many more right-hand sides than rows (a sparse model's L_uu^-1 K_uf):
   split by columns, bitwise the serial result for 2, 3 and 5 threads, and split for real. */
static void test_trsm_wide_bitwise(void **state) {
  static const tplvm_backend BE[2] = {TPLVM_BACKEND_BUILTIN, TPLVM_BACKEND_PLAINC};
  static const int TH[3] = {2, 3, 5};
  enum { N = 67, M = 1000 };
  test_rng r = {0x51deull};
  double *a = dalloc((size_t)N * N), *b = dalloc((size_t)N * M), *ref = dalloc(2u * N * M),
         *got = dalloc(2u * N * M);
  int bi, ti, tr;
  long jobs = 0;
  (void)state;
  spd(&r, N, a);
  random_fill(&r, b, (size_t)N * M);
  assert_int_equal(tplvm_chol_factor(NULL, N, a, (size_t)N, NULL), TPLVM_OK);
  for (bi = 0; bi < 2; ++bi)
    for (ti = -1; ti < 3; ++ti) {
      counted cnt;
      tplvm_context c = par_ctx(BE[bi], &cnt, ti < 0 ? 1 : TH[ti]);
      double *o = ti < 0 ? ref : got;
      for (tr = 0; tr < 2; ++tr) {
        memcpy(o + (size_t)tr * N * M, b, (size_t)N * M * sizeof(double));
        assert_int_equal(tplvm_trsm_lower(&c, tr, N, M, a, (size_t)N, o + (size_t)tr * N * M,
                                          (size_t)M), TPLVM_OK);
      }
      if (ti >= 0) {
        assert_true(cnt.jobs >= 2); /* both solves went through the hook */
        assert_memory_equal(got, ref, 2u * N * M * sizeof(double));
        jobs = cnt.jobs;
        tplvm_pthreads_destroy(&cnt.pool);
      }
    }
  printf("  trsm, %d x %d right-hand sides: split by columns, bitwise equal for 2, 3, 5 threads "
         "(%ld jobs at 5)\n", N, M, jobs);
  free(a); free(b); free(ref); free(got);
}

/* A sparse GPDM's objective and gradient (FITC, pose and dynamics sparse) with T threads. */
static void sparse_run(int T, const double *y, int n, int d, double *out, int *np) {
  counted cnt;
  tplvm_context c = par_ctx(TPLVM_BACKEND_BUILTIN, &cnt, T);
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  int len[2] = {n / 2, n - n / 2}, act[2] = {0, 1};
  double *p;
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = d; desc.q = 3; desc.y = y; desc.ldy = (size_t)d;
  desc.dynamics.n_sequences = 2;
  desc.dynamics.seq_length = len;
  desc.dynamics.seq_activity = act;
  desc.dynamics.n_activities = 2;
  desc.sparse.type = TPLVM_SPARSE_FITC;
  desc.sparse.m = 40;
  desc.sparse.dyn_m = 20;
  assert_int_equal(tplvm_gplvm_create(&c, &desc, &m), TPLVM_OK);
  *np = tplvm_gplvm_num_params(m);
  p = dalloc((size_t)*np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m, p, out, out + 1), TPLVM_OK);
  if (T > 1) assert_true(cnt.jobs > 0);
  tplvm_gplvm_destroy(m);
  if (T > 1) tplvm_pthreads_destroy(&cnt.pool);
  free(p);
}

static void test_sparse_bitwise(void **state) {
  enum { N = 1200, D = 8 };
  static const int TH[3] = {2, 3, 5};
  test_rng r = {0x5a12ull};
  double *y = dalloc((size_t)N * D), *ref = dalloc(8192), *got = dalloc(8192);
  int i, j, np = 0, np2 = 0;
  (void)state;
  for (i = 0; i < N; ++i)
    for (j = 0; j < D; ++j) y[i * D + j] = sin(0.05 * i * (1 + j % 3) + j) + 0.05 * test_normal(&r);
  sparse_run(1, y, N, D, ref, &np);
  assert_true(1 + np <= 8192);
  for (i = 0; i < 3; ++i) {
    sparse_run(TH[i], y, N, D, got, &np2);
    assert_int_equal(np2, np);
    assert_memory_equal(got, ref, (size_t)(1 + np) * sizeof(double));
  }
  printf("  sparse GPDM (FITC, N = %d, M = 40, 20 per activity): objective and gradient bitwise "
         "equal for 2, 3, 5 threads\n", N);
  free(y); free(ref); free(got);
}

/* A GP-LVM's objective and gradient, then 5 iterations of its fit, with T threads. */
static void model_run(int T, const double *y, int n, int d, double *out, int np, long *jobs) {
  counted cnt;
  tplvm_context c = par_ctx(TPLVM_BACKEND_BUILTIN, &cnt, T);
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  tplvm_lbfgs_param prm;
  double *p = dalloc((size_t)np);
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = d; desc.q = 3; desc.y = y; desc.ldy = (size_t)d;
  assert_int_equal(tplvm_gplvm_create(&c, &desc, &m), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_num_params(m), np);
  assert_int_equal(tplvm_gplvm_get_params(m, p), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_objective(m, p, out, out + 1), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 5;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) >= 0);
  assert_int_equal(tplvm_gplvm_get_params(m, out + 1 + np), TPLVM_OK);
  *jobs = cnt.jobs;
  tplvm_gplvm_destroy(m);
  if (T > 1) tplvm_pthreads_destroy(&cnt.pool);
  free(p);
}

static void test_model_bitwise(void **state) {
  enum { N = 260, D = 12 };
  test_rng r = {0x7e5ull};
  double y[N * D], *ref, *got;
  int i, np = N * 3 + 3, T;
  long jobs;
  (void)state;
  for (i = 0; i < N * D; ++i) y[i] = sin(0.05 * i + (i % D)) + 0.1 * test_normal(&r);
  ref = dalloc(1u + 2u * np);
  got = dalloc(1u + 2u * np);
  model_run(1, y, N, D, ref, np, &jobs);
  for (T = 2; T <= 3; ++T) {
    model_run(T, y, N, D, got, np, &jobs);
    assert_true(jobs > 0);
    assert_memory_equal(got, ref, (1u + 2u * np) * sizeof(double));
  }
  printf("  GP-LVM N = %d: objective, gradient and a 5-iteration fit bitwise equal for 2 and 3 "
         "threads (%ld jobs at 3)\n", N, jobs);
  free(ref); free(got);
}

static void test_pool_errors(void **state) {
  tplvm_parallel p;
  (void)state;
  memset(&p, 0, sizeof p);
  assert_int_equal(tplvm_pthreads_create(NULL, 0, &p), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_pthreads_create(NULL, 65, &p), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_pthreads_create(NULL, 2, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_null(p.run);
  assert_int_equal(tplvm_pthreads_create(NULL, 1, &p), TPLVM_OK); /* the caller alone */
  tplvm_pthreads_destroy(&p);
  assert_null(p.run);
  tplvm_pthreads_destroy(&p); /* a destroyed (zero) hook is ignored */
}

int tplvm_test_parallel(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_linalg_bitwise),
    cmocka_unit_test(test_model_bitwise),
    cmocka_unit_test(test_trsm_wide_bitwise),
    cmocka_unit_test(test_sparse_bitwise),
    cmocka_unit_test(test_pool_errors),
  };
  return cmocka_run_group_tests_name("parallel", tests, NULL, NULL);
}
