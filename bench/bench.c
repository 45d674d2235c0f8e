/* tplvm microbenchmarks: kernel matrix, kernel gradient contraction, Cholesky, SPD inverse and
   the full GP-LVM objective + gradient, for N in {100, 250, 500, 1000, 2000, 4000, 8000}
   (the plain-C kernels up to 2000), D = 62, Q = 3;
   the per-frame runtime step, for one character and for a crowd of 1000 characters on one
   runtime; the inference objective (value and gradient) of 40 frames together against 40
   one-frame objectives; the sparse (FITC, M = 200) objective + gradient at N = 20000 on one and
   two threads, its peak memory, and a sparse GPDM's runtime step; forward kinematics of one frame with its analytic Jacobian against
   central differences (n = joints), and decoding one frame of features. Only the public API.
   The built-in code (with and without SIMD micro-kernels), OpenBLAS (1 thread and its
   default) and TPLVM_BACKEND_DEFAULT (its size rule) run in the same process on the same
   inputs. Each line:
     bench case=<name> impl=<builtin|builtin-plainc|openblas|default> threads=<t> n=<N> ms=<median> gflops=<g or ->
   followed by the ratios the targets are stated in. Build: make bench (needs OpenBLAS).
   Optional arguments: the sizes to run (default all seven). The first line names the OpenBLAS
   kernel compared against (unset OPENBLAS_CORETYPE for the machine's native one). */
#define _POSIX_C_SOURCE 199309L
#define TPLVM_IMPLEMENTATION
#define TPLVM_PTHREADS /* the built-in code on two threads: tplvm_pthreads_create */
#include "tplvm.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#ifndef TPLVM_USE_OPENBLAS
#error "bench: build with -DTPLVM_USE_OPENBLAS (make bench does)"
#endif

#define D 62
#define Q 3
#define MAXREP 41

static double now_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return x < y ? -1 : x > y;
}

static double urand(unsigned long long *s) {
  *s = *s * 6364136223846793005ull + 1442695040888963407ull;
  return (double)(*s >> 11) * (1.0 / 9007199254740992.0);
}

/* The procedural walker's skeleton (18 joints, 34 channels, metres, Z up) for the kinematics
   cases, and a smooth motion on it: each rotation channel a sinusoid of its own phase. */
static const char BENCH_SKELETON[] =
    "HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\n"
    "CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n"
    "JOINT Spine\n{\nOFFSET 0 0 0.1\nCHANNELS 3 Yrotation Xrotation Zrotation\n"
    "JOINT Neck\n{\nOFFSET 0 0 0.42\nCHANNELS 2 Yrotation Zrotation\n"
    "JOINT Head\n{\nOFFSET 0 0 0.12\nCHANNELS 1 Yrotation\nEnd Site\n{\nOFFSET 0 0 0.1\n}\n}\n}\n"
    "JOINT LeftShoulder\n{\nOFFSET 0 0.18 0.36\nCHANNELS 3 Yrotation Xrotation Zrotation\n"
    "JOINT LeftElbow\n{\nOFFSET 0 0 -0.29\nCHANNELS 1 Yrotation\nEnd Site\n{\nOFFSET 0 0 -0.26\n}\n}\n}\n"
    "JOINT RightShoulder\n{\nOFFSET 0 -0.18 0.36\nCHANNELS 3 Yrotation Xrotation Zrotation\n"
    "JOINT RightElbow\n{\nOFFSET 0 0 -0.29\nCHANNELS 1 Yrotation\nEnd Site\n{\nOFFSET 0 0 -0.26\n}\n}\n}\n"
    "}\n"
    "JOINT LeftHip\n{\nOFFSET 0 0.09 -0.06\nCHANNELS 3 Yrotation Xrotation Zrotation\n"
    "JOINT LeftKnee\n{\nOFFSET 0 0 -0.44\nCHANNELS 1 Yrotation\n"
    "JOINT LeftAnkle\n{\nOFFSET 0 0 -0.43\nCHANNELS 2 Yrotation Xrotation\n"
    "JOINT LeftHeel\n{\nOFFSET -0.06 0 -0.07\nCHANNELS 0\nEnd Site\n{\nOFFSET -0.02 0 0\n}\n}\n"
    "JOINT LeftToe\n{\nOFFSET 0.13 0 -0.07\nCHANNELS 1 Yrotation\nEnd Site\n{\nOFFSET 0.06 0 0\n}\n}\n"
    "}\n}\n}\n"
    "JOINT RightHip\n{\nOFFSET 0 -0.09 -0.06\nCHANNELS 3 Yrotation Xrotation Zrotation\n"
    "JOINT RightKnee\n{\nOFFSET 0 0 -0.44\nCHANNELS 1 Yrotation\n"
    "JOINT RightAnkle\n{\nOFFSET 0 0 -0.43\nCHANNELS 2 Yrotation Xrotation\n"
    "JOINT RightHeel\n{\nOFFSET -0.06 0 -0.07\nCHANNELS 0\nEnd Site\n{\nOFFSET -0.02 0 0\n}\n}\n"
    "JOINT RightToe\n{\nOFFSET 0.13 0 -0.07\nCHANNELS 1 Yrotation\nEnd Site\n{\nOFFSET 0.06 0 0\n}\n}\n"
    "}\n}\n}\n"
    "}\n";

/* BENCH_SKELETON with nf frames at 30 fps: walking forward along x at 1.3 m/s, pelvis at
   0.95 m, every rotation channel 15 sin(2 pi t + c) degrees. NULL on failure. */
static tplvm_motion *bench_motion(int nf) {
  enum { NCH = 34 };
  size_t cap = sizeof BENCH_SKELETON + 64 + (size_t)nf * NCH * 24, len;
  char *txt = (char *)malloc(cap);
  tplvm_motion *mo = NULL;
  int f, c;
  if (!txt) return NULL;
  len = (size_t)snprintf(txt, cap, "%sMOTION\nFrames: %d\nFrame Time: 0.0333333333\n",
                         BENCH_SKELETON, nf);
  for (f = 0; f < nf; ++f) {
    double t = f / 30.0;
    len += (size_t)snprintf(txt + len, cap - len, "%.6f 0 0.95", 1.3 * t);
    for (c = 3; c < NCH; ++c) len += (size_t)snprintf(txt + len, cap - len, " %.6f", 15.0 * sin(6.283185307179586 * t + c));
    len += (size_t)snprintf(txt + len, cap - len, "\n");
  }
  if (tplvm_bvh_load(NULL, txt, len, &mo, NULL) != TPLVM_OK) mo = NULL;
  free(txt);
  return mo;
}

/* repetitions: enough for about 0.4 s of work per case, between 3 and MAXREP */
static int reps_for(double est_ms) {
  int r = (int)(400.0 / (est_ms > 1e-3 ? est_ms : 1e-3));
  return r < 3 ? 3 : (r > MAXREP ? MAXREP : r);
}

static void emit(const char *name, const char *impl, int threads, int n, double ms, double flops) {
  if (flops > 0)
    printf("bench case=%s impl=%s threads=%d n=%d ms=%.4f gflops=%.2f\n", name, impl, threads, n,
           ms, flops / (ms * 1e6));
  else
    printf("bench case=%s impl=%s threads=%d n=%d ms=%.4f gflops=-\n", name, impl, threads, n, ms);
  fflush(stdout);
}

typedef struct impl {
  const char *name;
  tplvm_backend backend;
  int threads; /* OpenBLAS threads; 0 = built-in */
} impl;

/* results kept for the ratio summary: [impl][case][size] */
enum { C_CHOL, C_INV, C_GRAD, C_COUNT };
static double result[6][C_COUNT][8];
static double dgemm_floor[8]; /* per n: n^3 / (OpenBLAS dgemm rate at its default threads), ms */
static tplvm_parallel pool2; /* two threads for the built-in code */
static double paired[8][6]; /* per n: openblas-1t, openblas-default, builtin vs openblas-1t,
                               default backend vs builtin, builtin 2t vs 1t, 2t vs openblas 2t */

/* The targets' ratios from interleaved pairs: each round times OpenBLAS's dpotrf + dpotri on
   a copy of K at 1 thread, then one OpenBLAS objective and one built-in objective, then the
   same two OpenBLAS steps at the default threads; the ratio of each round's pair, and its
   median over the rounds. A slow spell of a shared machine then hits both sides of a ratio
   instead of one case's whole block. */
#define PAIR_ROUNDS 15
/* interleaved pairs at size n: 15, and fewer where one round takes seconds */
static int pair_rounds(int n) { return n >= 8000 ? 3 : n >= 4000 ? 5 : PAIR_ROUNDS; }
static int cmp_double(const void *a, const void *b);

/* An allocator that counts the bytes live and their peak (8 bytes of header per block). */
typedef struct bench_count { size_t live, peak; } bench_count;
static void *bench_count_alloc(size_t size, void *user) {
  bench_count *c = (bench_count *)user;
  size_t *b = (size_t *)malloc(size + sizeof(size_t) * 2);
  if (!b) return NULL;
  b[0] = size;
  c->live += size;
  if (c->live > c->peak) c->peak = c->live;
  return b + 2;
}
static void bench_count_free(void *ptr, void *user) {
  bench_count *c = (bench_count *)user;
  size_t *b;
  if (!ptr) return;
  b = (size_t *)ptr - 2;
  c->live -= b[0];
  free(b);
}
static double now_ms(void);
static double time_chol_inverse(const tplvm_context *co, int n, const double *k, double *a) {
  double t0;
  memcpy(a, k, sizeof(double) * n * n);
  t0 = now_ms();
  tplvm_chol_factor(co, n, a, n, NULL);
  tplvm_chol_inverse(co, n, a, n);
  return now_ms() - t0;
}

static double time_objective(tplvm_gplvm *m, double *p, int np) {
  double f, t0 = now_ms();
  tplvm_gplvm_objective(m, p, &f, p + np);
  return now_ms() - t0;
}

static int pair_ratios(int n, const double *k, double *a, const double *x, const double *y,
                       int def_threads, double *out) {
  double rr[6][PAIR_ROUNDS];
  tplvm_gplvm *mb = NULL, *mo = NULL, *md = NULL, *m2 = NULL;
  tplvm_context cb, co, cd, c2;
  tplvm_gplvm_desc desc;
  double *p = NULL;
  int np, r, c, ok = 0;
  memset(&cb, 0, sizeof cb);
  cb.backend = TPLVM_BACKEND_BUILTIN;
  co = cb;
  co.backend = TPLVM_BACKEND_OPENBLAS;
  cd = cb;
  cd.backend = TPLVM_BACKEND_DEFAULT;
  c2 = cb;
  c2.parallel = pool2;
  memset(&desc, 0, sizeof desc);
  desc.n = n; desc.d = D; desc.q = Q; desc.y = y; desc.x_init = x;
  if (tplvm_gplvm_create(&cb, &desc, &mb) != TPLVM_OK || tplvm_gplvm_create(&co, &desc, &mo) != TPLVM_OK ||
      tplvm_gplvm_create(&cd, &desc, &md) != TPLVM_OK || tplvm_gplvm_create(&c2, &desc, &m2) != TPLVM_OK)
    goto done;
  np = tplvm_gplvm_num_params(mo);
  if (!(p = (double *)malloc(sizeof(double) * np * 2))) goto done;
  tplvm_gplvm_get_params(mo, p);
  for (r = 0; r < pair_rounds(n); ++r) {
    double tc1, to1, tb, tcd, tod, td, t2;
    openblas_set_num_threads(1);
    tc1 = time_chol_inverse(&co, n, k, a);
    to1 = time_objective(mo, p, np);
    tb = time_objective(mb, p, np);
    openblas_set_num_threads(def_threads);
    tcd = time_chol_inverse(&co, n, k, a);
    tod = time_objective(mo, p, np);
    td = time_objective(md, p, np); /* what a caller gets without choosing, beside tb */
    t2 = time_objective(m2, p, np); /* the built-in code on the two-thread pool */
    rr[0][r] = to1 / tc1;
    rr[1][r] = tod / tcd;
    rr[2][r] = tb / to1;
    rr[3][r] = td / tb;
    rr[4][r] = t2 / tb;
    rr[5][r] = t2 / tod;
  }
  for (c = 0; c < 6; ++c) {
    qsort(rr[c], pair_rounds(n), sizeof(double), cmp_double);
    out[c] = rr[c][pair_rounds(n) / 2];
  }
  ok = 1;
done:
  openblas_set_num_threads(1);
  free(p);
  tplvm_gplvm_destroy(mb);
  tplvm_gplvm_destroy(mo);
  tplvm_gplvm_destroy(md);
  tplvm_gplvm_destroy(m2);
  return ok;
}

int main(int argc, char **argv) {
  int sizes[8] = {100, 250, 500, 1000, 2000, 4000, 8000}, ns = 7, si, ii, i, j;
  impl impls[6];
  int nimpl = 6, def_threads;
  unsigned long long seed = 42;
  double infer_ratio = 0.0;
  if (argc > 1) {
    ns = 0;
    for (i = 1; i < argc && ns < 8; ++i) sizes[ns++] = atoi(argv[i]);
  }
  openblas_set_num_threads(1);
  def_threads = openblas_get_num_procs();
  printf("# OpenBLAS kernel: %s (OPENBLAS_CORETYPE %s)\n", openblas_get_corename(),
         getenv("OPENBLAS_CORETYPE") ? getenv("OPENBLAS_CORETYPE") : "unset: native");
  impls[0].name = "builtin"; impls[0].backend = TPLVM_BACKEND_BUILTIN; impls[0].threads = 1;
  impls[1].name = "builtin-plainc"; impls[1].backend = TPLVM_BACKEND_PLAINC; impls[1].threads = 1;
  impls[2].name = "openblas"; impls[2].backend = TPLVM_BACKEND_OPENBLAS; impls[2].threads = 1;
  impls[3].name = "openblas"; impls[3].backend = TPLVM_BACKEND_OPENBLAS; impls[3].threads = def_threads;
  /* what a caller gets without choosing: TPLVM_BACKEND_DEFAULT, OpenBLAS at its default
     threads where the size rule sends a problem to it */
  impls[4].name = "default"; impls[4].backend = TPLVM_BACKEND_DEFAULT; impls[4].threads = def_threads;
  /* the built-in code with its products split across a two-thread pool (the context's hook) */
  impls[5].name = "builtin"; impls[5].backend = TPLVM_BACKEND_BUILTIN; impls[5].threads = 2;
  if (tplvm_pthreads_create(NULL, 2, &pool2) != TPLVM_OK) return 1;
  memset(result, 0, sizeof result);

  for (si = 0; si < ns; ++si) {
    int n = sizes[si];
    size_t nn = (size_t)n * n;
    double *x = (double *)malloc(sizeof(double) * n * Q);
    double *y = (double *)malloc(sizeof(double) * n * D);
    double *k = (double *)malloc(sizeof(double) * nn);
    double *a = (double *)malloc(sizeof(double) * nn);
    double *l = (double *)malloc(sizeof(double) * nn);
    double *g = (double *)malloc(sizeof(double) * nn);
    double *dx = (double *)malloc(sizeof(double) * n * Q);
    double t[MAXREP], dth[TPLVM_KERNEL_MAX_PARAMS], est;
    tplvm_kernel kern;
    tplvm_context ctx;
    int reps, r;
    if (!x || !y || !k || !a || !l || !g || !dx) return 1;
    for (i = 0; i < n * Q; ++i) x[i] = 2.0 * urand(&seed) - 1.0;
    for (i = 0; i < n * D; ++i) y[i] = urand(&seed) - 0.5;
    for (i = 0; i < n; ++i)
      for (j = 0; j <= i; ++j) g[(size_t)i * n + j] = g[(size_t)j * n + i] = urand(&seed) - 0.5;
    tplvm_kernel_init_rbf_white(&kern, 1.0, 1.0, 100.0);
    memset(&ctx, 0, sizeof ctx);

    /* kernel matrix and gradient contraction (no linear algebra involved) */
    est = now_ms();
    tplvm_kernel_matrix(&ctx, &kern, n, Q, x, Q, k, n);
    reps = reps_for(now_ms() - est);
    for (r = 0; r < reps; ++r) {
      double t0 = now_ms();
      tplvm_kernel_matrix(&ctx, &kern, n, Q, x, Q, k, n);
      t[r] = now_ms() - t0;
    }
    qsort(t, reps, sizeof t[0], cmp_double);
    emit("kernel", "builtin", 1, n, t[reps / 2], 0);
    est = now_ms();
    tplvm_kernel_gradient(&ctx, &kern, n, Q, x, Q, g, n, dx, Q, dth);
    reps = reps_for(now_ms() - est);
    for (r = 0; r < reps; ++r) {
      double t0 = now_ms();
      tplvm_kernel_gradient(&ctx, &kern, n, Q, x, Q, g, n, dx, Q, dth);
      t[r] = now_ms() - t0;
    }
    qsort(t, reps, sizeof t[0], cmp_double);
    emit("kernel_grad", "builtin", 1, n, t[reps / 2], 0);

    for (ii = 0; ii < nimpl; ++ii) {
      const impl *im = &impls[ii];
      tplvm_gplvm_desc desc;
      if (ii == 1 && n >= 4000) continue; /* the plain-C reference: minutes there, no news */
      tplvm_gplvm *model = NULL;
      double *p, f;
      int np;
      ctx.backend = im->backend;
      openblas_set_num_threads(ii == 5 ? 1 : im->threads);
      if (ii == 5) ctx.parallel = pool2;
      else memset(&ctx.parallel, 0, sizeof ctx.parallel);
      /* Cholesky: n^3/3 flops */
      memcpy(a, k, nn * sizeof(double));
      est = now_ms();
      if (tplvm_chol_factor(&ctx, n, a, n, NULL) != TPLVM_OK) return 1;
      reps = reps_for(now_ms() - est);
      for (r = 0; r < reps; ++r) {
        double t0;
        memcpy(a, k, nn * sizeof(double));
        t0 = now_ms();
        tplvm_chol_factor(&ctx, n, a, n, NULL);
        t[r] = now_ms() - t0;
      }
      qsort(t, reps, sizeof t[0], cmp_double);
      emit("chol", im->name, im->threads, n, t[reps / 2], (double)n * n * n / 3.0);
      result[ii][C_CHOL][si] = t[reps / 2];
      memcpy(l, a, nn * sizeof(double));
      /* SPD inverse from the factor: 2n^3/3 flops (trtri + lauum) */
      for (r = 0; r < reps; ++r) {
        double t0;
        memcpy(a, l, nn * sizeof(double));
        t0 = now_ms();
        tplvm_chol_inverse(&ctx, n, a, n);
        t[r] = now_ms() - t0;
      }
      qsort(t, reps, sizeof t[0], cmp_double);
      emit("inverse", im->name, im->threads, n, t[reps / 2], 2.0 * n * n * n / 3.0);
      result[ii][C_INV][si] = t[reps / 2];
      /* GP-LVM objective and gradient */
      memset(&desc, 0, sizeof desc);
      desc.n = n; desc.d = D; desc.q = Q; desc.y = y; desc.x_init = x;
      if (tplvm_gplvm_create(&ctx, &desc, &model) != TPLVM_OK) return 1;
      np = tplvm_gplvm_num_params(model);
      p = (double *)malloc(sizeof(double) * np * 2);
      if (!p) return 1;
      tplvm_gplvm_get_params(model, p);
      est = now_ms();
      if (tplvm_gplvm_objective(model, p, &f, p + np) != TPLVM_OK) return 1;
      reps = reps_for(now_ms() - est);
      for (r = 0; r < reps; ++r) {
        double t0 = now_ms();
        tplvm_gplvm_objective(model, p, &f, p + np);
        t[r] = now_ms() - t0;
      }
      qsort(t, reps, sizeof t[0], cmp_double);
      emit("gplvm_grad", im->name, im->threads, n, t[reps / 2], 0);
      result[ii][C_GRAD][si] = t[reps / 2];
      free(p);
      tplvm_gplvm_destroy(model);
    }
    if (!pair_ratios(n, k, a, x, y, def_threads, paired[si])) return 1;
    { /* the floor of the targets: n^3 flops at OpenBLAS's dgemm rate on its default threads,
         i.e. half the time of one n x n x n product */
      tplvm_context co;
      double tg[3];
      memset(&co, 0, sizeof co);
      co.backend = TPLVM_BACKEND_OPENBLAS;
      openblas_set_num_threads(def_threads);
      for (r = 0; r < 3; ++r) {
        double t0 = now_ms();
        tplvm_gemm(&co, 0, 0, n, n, n, 1.0, k, (size_t)n, g, (size_t)n, 0.0, a, (size_t)n);
        tg[r] = now_ms() - t0;
      }
      qsort(tg, 3, sizeof tg[0], cmp_double);
      dgemm_floor[si] = 0.5 * tg[1];
      openblas_set_num_threads(1);
    }
    free(x); free(y); free(k); free(a); free(l); free(g); free(dx);
  }

  /* runtime_step: a GPDM with two activities (four sequences of 125 frames), N = 500 */
  {
    int n = 500, lens[4] = {125, 125, 125, 125}, act[4] = {0, 0, 1, 1}, r, reps = 2001, qd;
    double *y = (double *)malloc(sizeof(double) * n * D), x[Q], xn[Q], w[2], pose[D], t[2001];
    tplvm_gplvm_desc desc;
    tplvm_gplvm *model;
    tplvm_runtime *rt;
    if (!y) return 1;
    for (i = 0; i < n; ++i)
      for (j = 0; j < D; ++j) {
        double ph = 0.25 * (i % 125) * (i >= 250 ? 1.6 : 1.0);
        y[i * D + j] = sin(ph * (1 + j % 3) + j) + 0.05 * (urand(&seed) - 0.5);
      }
    memset(&desc, 0, sizeof desc);
    desc.n = n; desc.d = D; desc.q = Q; desc.y = y;
    desc.dynamics.n_sequences = 4; desc.dynamics.seq_length = lens;
    desc.dynamics.seq_activity = act; desc.dynamics.n_activities = 2;
    if (tplvm_gplvm_create(NULL, &desc, &model) != TPLVM_OK) return 1;
    if (tplvm_runtime_from_model(NULL, model, &rt) != TPLVM_OK) return 1;
    {
      double *lat = (double *)malloc(sizeof(double) * n * Q); /* start at a training point */
      if (!lat) return 1;
      tplvm_gplvm_latent(model, lat, Q);
      for (qd = 0; qd < Q; ++qd) x[qd] = lat[qd];
      free(lat);
    }
    size_t sbytes = tplvm_runtime_state_size(rt);
    void *smem = malloc(sbytes);
    tplvm_runtime_state *st = NULL;
    if (!smem || tplvm_runtime_state_init(rt, smem, sbytes, &st) != TPLVM_OK) return 1;
    for (r = 0; r < reps; ++r) {
      double t0 = now_ms();
      tplvm_runtime_step(rt, st, x, xn, w, pose);
      t[r] = now_ms() - t0;
      memcpy(x, xn, sizeof x);
    }
    qsort(t, reps, sizeof t[0], cmp_double);
    emit("runtime_step", "builtin", 1, n, t[reps / 2], 0);
    { /* runtime_step_crowd: NC characters on this one runtime, each with its own state in one
         block, started at different training points and advanced round-robin, as an engine's
         frame loop does; the states (NC x state size) do not stay in cache between a
         character's steps as the single character's does. Time per round, median over the
         rounds, divided by NC: ms per character-step. */
      enum { NC = 1000, ROUNDS = 41 };
      static double tr[ROUNDS];
      double *lat = (double *)malloc(sizeof(double) * n * Q), single = t[reps / 2], crowd;
      size_t stride = (sbytes + 63u) & ~(size_t)63u;
      unsigned char *blk = (unsigned char *)malloc(stride * NC);
      tplvm_runtime_state **cs = (tplvm_runtime_state **)malloc(sizeof *cs * NC);
      int ci, fails = 0;
      if (!lat || !blk || !cs) return 1;
      tplvm_gplvm_latent(model, lat, Q);
      for (ci = 0; ci < NC; ++ci)
        if (tplvm_runtime_state_init(rt, blk + (size_t)ci * stride, stride, &cs[ci]) != TPLVM_OK ||
            tplvm_runtime_state_start(rt, cs[ci], lat + (size_t)(ci * 37 % n) * Q, NULL) != TPLVM_OK)
          return 1;
      for (ci = 0; ci < NC; ++ci) fails += tplvm_runtime_advance(rt, cs[ci]) != TPLVM_OK; /* warm */
      for (r = 0; r < ROUNDS; ++r) {
        double t0 = now_ms();
        for (ci = 0; ci < NC; ++ci) fails += tplvm_runtime_advance(rt, cs[ci]) != TPLVM_OK;
        tr[r] = now_ms() - t0;
      }
      if (fails) return 1;
      qsort(tr, ROUNDS, sizeof tr[0], cmp_double);
      crowd = tr[ROUNDS / 2] / NC;
      emit("runtime_step_crowd", "builtin", 1, n, crowd, 0);
      printf("# runtime_step_crowd: %d characters round-robin, %.3f us per character-step, "
             "%lu bytes of state per character (%.1f MB in all), %.2fx the single character's "
             "runtime_step (%.3f us)\n", NC, crowd * 1e3, (unsigned long)sbytes,
             (double)stride * NC / 1048576.0, crowd / single, single * 1e3);
      free(cs);
      free(blk);
      free(lat);
    }
    { /* infer_batch: the inference objective (pose term; value and gradient in the latent
         points) of TB = 40 frames with three channels missing, evaluated together, against
         infer_frames: the same objective one frame at a time (TB calls of T = 1), the path of
         a caller that infers frames singly. Both through tplvm_gplvm_infer_objective, which
         allocates its scratch once per call. */
      enum { TB = 40 };
      static double lat[TB * Q], yy[TB * D], gx[TB * Q], tb[201], tf[201];
      tplvm_infer_desc idb, idf;
      double fsum = 0.0, fv;
      int fr, k2;
      for (fr = 0; fr < TB * Q; ++fr) lat[fr] = 0.5 * (urand(&seed) - 0.5);
      for (fr = 0; fr < TB * D; ++fr) yy[fr] = fr % D < 3 ? NAN : urand(&seed) - 0.5;
      memset(&idb, 0, sizeof idb);
      idb.T = TB; idb.y = yy; idb.ldy = D; idb.activity = -1;
      idf = idb;
      idf.T = 1;
      for (r = 0; r < 201; ++r) {
        double t0 = now_ms();
        if (tplvm_gplvm_infer_objective(model, &idb, lat, Q, &fv, gx) != TPLVM_OK) return 1;
        fsum += fv;
        tb[r] = now_ms() - t0;
        t0 = now_ms();
        for (k2 = 0; k2 < TB; ++k2) {
          idf.y = yy + (size_t)k2 * D;
          if (tplvm_gplvm_infer_objective(model, &idf, lat + k2 * Q, Q, &fv, gx) != TPLVM_OK) return 1;
          fsum += fv;
        }
        tf[r] = now_ms() - t0;
      }
      qsort(tb, 201, sizeof tb[0], cmp_double);
      qsort(tf, 201, sizeof tf[0], cmp_double);
      emit("infer_batch", "builtin", 1, n, tb[100], 0);
      emit("infer_frames", "builtin", 1, n, tf[100], 0);
      infer_ratio = tf[100] / tb[100];
      if (!(fsum == fsum)) return 1;
    }
    tplvm_runtime_destroy(rt);
    free(smem);
    tplvm_gplvm_destroy(model);
    free(y);
  }

  /* sparse GP-LVM (FITC, M = 200 inducing inputs) at N = 20000: objective + gradient with
     one and two threads, the peak memory of create + one evaluation in N M doubles, and the
     runtime step of a sparse GPDM (O(M) per frame) */
  if (!getenv("TPLVM_BENCH_NO_SPARSE")) {
    enum { SN = 20000, SM = 200, SR = 7 };
    double *x = (double *)malloc(sizeof(double) * SN * Q), *y = (double *)malloc(sizeof(double) * SN * D);
    double ts[2][SR], *p, f, *gr;
    int len[2] = {SN / 2, SN / 2}, act[2] = {0, 1}, th, np, r;
    bench_count cnt;
    tplvm_gplvm_desc de;
    tplvm_gplvm *sm;
    tplvm_context sc;
    if (!x || !y) return 1;
    for (i = 0; i < SN; ++i) { /* two noisy loops, one per activity */
      double ph = 0.05 * i, amp = i < SN / 2 ? 1.0 : 1.6;
      x[i * Q] = amp * cos(ph);
      x[i * Q + 1] = amp * sin(ph);
      x[i * Q + 2] = 0.3 * sin(0.5 * ph) + 0.05 * (urand(&seed) - 0.5);
      for (j = 0; j < D; ++j)
        y[(size_t)i * D + j] = sin(ph * (1 + j % 3) + j) * amp + 0.05 * (urand(&seed) - 0.5);
    }
    memset(&de, 0, sizeof de);
    de.n = SN; de.d = D; de.q = Q; de.y = y; de.x_init = x;
    de.sparse.type = TPLVM_SPARSE_FITC;
    de.sparse.m = SM;
    for (th = 1; th <= 2; ++th) {
      memset(&sc, 0, sizeof sc);
      memset(&cnt, 0, sizeof cnt);
      sc.allocator.alloc_fn = bench_count_alloc;
      sc.allocator.free_fn = bench_count_free;
      sc.allocator.user_data = &cnt;
      sc.backend = TPLVM_BACKEND_BUILTIN;
      if (th == 2) sc.parallel = pool2;
      if (tplvm_gplvm_create(&sc, &de, &sm) != TPLVM_OK) return 1;
      np = tplvm_gplvm_num_params(sm);
      p = (double *)malloc(sizeof(double) * np);
      gr = (double *)malloc(sizeof(double) * np);
      tplvm_gplvm_get_params(sm, p);
      for (r = 0; r < SR; ++r) {
        double t0 = now_ms();
        if (tplvm_gplvm_objective(sm, p, &f, gr) != TPLVM_OK) return 1;
        ts[th - 1][r] = now_ms() - t0;
      }
      qsort(ts[th - 1], SR, sizeof(double), cmp_double);
      printf("bench case=sparse_grad impl=builtin threads=%d n=%d m=%d ms=%.4f gflops=-\n", th, SN,
             SM, ts[th - 1][SR / 2]);
      if (th == 1)
        printf("# sparse FITC n=%d m=%d d=%d q=%d: peak memory of create + one evaluation %.1f N M "
               "doubles (%.0f MB; the exact model's N x N matrices alone: %.0f MB)\n", SN, SM, D, Q,
               (double)cnt.peak / (8.0 * SN * SM), cnt.peak / 1e6, 2.0 * 8.0 * SN * SN / 1e6);
      free(p);
      free(gr);
      tplvm_gplvm_destroy(sm);
    }
    printf("# sparse_grad n=%d m=%d: 2 threads / 1 thread %.2f\n", SN, SM,
           ts[1][SR / 2] / ts[0][SR / 2]);
    { /* a fit of 1000 L-BFGS iterations (no early stop) on two threads, from the start above */
      tplvm_lbfgs_param prm;
      tplvm_lbfgs_info rep;
      double t0;
      memset(&sc, 0, sizeof sc);
      sc.backend = TPLVM_BACKEND_BUILTIN;
      sc.parallel = pool2;
      if (tplvm_gplvm_create(&sc, &de, &sm) != TPLVM_OK) return 1;
      tplvm_lbfgs_param_init(&prm);
      prm.max_iterations = 1000;
      prm.epsilon = 0.0;
      prm.past = 0;
      t0 = now_ms();
      if (tplvm_gplvm_fit(sm, &prm, NULL, NULL, &rep) < 0) return 1;
      printf("bench case=sparse_fit impl=builtin threads=2 n=%d m=%d ms=%.1f gflops=-\n", SN, SM,
             now_ms() - t0);
      printf("# sparse_fit: %d iterations, %d evaluations (FITC, pose GP only)\n", rep.iterations,
             rep.evaluations);
      tplvm_gplvm_destroy(sm);
    }
    { /* the runtime of a sparse GPDM: steps on the inducing inputs alone */
      tplvm_runtime *srt;
      tplvm_runtime_state *st;
      void *mem;
      double xs[Q], xn[Q], tt[2001];
      int k2;
      memset(&sc, 0, sizeof sc);
      de.dynamics.n_sequences = 2;
      de.dynamics.seq_length = len;
      de.dynamics.seq_activity = act;
      de.dynamics.n_activities = 2;
      de.sparse.dyn_m = SM / 2;
      if (tplvm_gplvm_create(&sc, &de, &sm) != TPLVM_OK) return 1;
      if (tplvm_runtime_from_model(&sc, sm, &srt) != TPLVM_OK) return 1;
      mem = malloc(tplvm_runtime_state_size(srt));
      tplvm_runtime_state_init(srt, mem, tplvm_runtime_state_size(srt), &st);
      memcpy(xs, x, sizeof xs);
      for (k2 = 0; k2 < 2001; ++k2) {
        double t0 = now_ms();
        tplvm_runtime_step(srt, st, xs, xn, NULL, NULL);
        tt[k2] = now_ms() - t0;
        memcpy(xs, xn, sizeof xs);
      }
      qsort(tt, 2001, sizeof tt[0], cmp_double);
      printf("bench case=sparse_step impl=builtin threads=1 n=%d m=%d ms=%.6f gflops=-\n", SN, SM,
             tt[1000]);
      free(mem);
      tplvm_runtime_destroy(srt);
      tplvm_gplvm_destroy(sm);
    }
    free(x);
    free(y);
  }

  /* forward kinematics on the procedural skeleton (18 joints, 34 channels, 60 frames) */
  {
    enum { NF = 60, NR = 2001 };
    static double t[NR], y[NF * 64], ch[64];
    tplvm_motion *mo = bench_motion(NF);
    tplvm_features *fe;
    tplvm_features_desc fd;
    const tplvm_motion *ms[1];
    int nj, nc, sel[64], r2, k, dim;
    double pos[3 * 64], rot[9 * 64], p2[3 * 64], jac[3 * 64 * 64], t_an, t_fd;
    if (!mo) return 1;
    nj = mo->n_joints;
    nc = mo->n_channels;
    for (k = 0; k < nj; ++k) sel[k] = k;
    for (r2 = 0; r2 < NR; ++r2) {
      double t0 = now_ms();
      tplvm_fk(mo, mo->motion + (size_t)(r2 % NF) * nc, pos, rot);
      t[r2] = now_ms() - t0;
    }
    qsort(t, NR, sizeof t[0], cmp_double);
    emit("fk", "builtin", 1, nj, t[NR / 2], 0);
    for (r2 = 0; r2 < NR; ++r2) {
      const double *fr = mo->motion + (size_t)(r2 % NF) * nc;
      double t0 = now_ms();
      tplvm_fk(mo, fr, pos, rot);
      tplvm_fk_jacobian(mo, fr, pos, rot, nj, sel, jac, (size_t)nc);
      t[r2] = now_ms() - t0;
    }
    qsort(t, NR, sizeof t[0], cmp_double);
    t_an = t[NR / 2];
    emit("fk_jacobian", "builtin", 1, nj, t_an, 0);
    for (r2 = 0; r2 < 201; ++r2) { /* the baseline: central differences, 2 FK per channel */
      double fr[64], t0 = now_ms();
      int c2, j2;
      memcpy(fr, mo->motion + (size_t)(r2 % NF) * nc, sizeof(double) * nc);
      for (c2 = 0; c2 < nc; ++c2) {
        double o = fr[c2];
        fr[c2] = o + 1e-4;
        tplvm_fk(mo, fr, p2, rot);
        fr[c2] = o - 1e-4;
        tplvm_fk(mo, fr, pos, rot);
        fr[c2] = o;
        for (j2 = 0; j2 < 3 * nj; ++j2) jac[j2 * nc + c2] = (p2[j2] - pos[j2]) / 2e-4;
      }
      t[r2] = now_ms() - t0;
    }
    qsort(t, 201, sizeof t[0], cmp_double);
    t_fd = t[100];
    emit("fk_jacobian_fd", "builtin", 1, nj, t_fd, 0);
    memset(&fd, 0, sizeof fd);
    fd.up = TPLVM_UP_Z;
    ms[0] = mo;
    if (tplvm_features_create(NULL, &fd, 1, ms, &fe) != TPLVM_OK) return 1;
    dim = tplvm_features_dim(fe);
    tplvm_features_encode(fe, mo, y, (size_t)dim);
    for (r2 = 0; r2 < NR; ++r2) {
      double t0 = now_ms();
      tplvm_features_decode(fe, 1, y + (size_t)(r2 % NF) * dim, (size_t)dim, NULL, ch, (size_t)nc);
      t[r2] = now_ms() - t0;
    }
    qsort(t, NR, sizeof t[0], cmp_double);
    emit("features_decode", "builtin", 1, nj, t[NR / 2], 0);
    printf("# fk_jacobian analytic vs central differences: %.1fx faster (%d joints, %d channels)\n",
           t_fd / t_an, nj, nc);
    printf("# infer_batch (40 frames, value and gradient) vs infer_frames (the same objective "
           "one frame at a time): %.1fx faster (n = 500)\n", infer_ratio);
    tplvm_features_destroy(fe);
    tplvm_motion_destroy(mo);
  }

  printf("# ratios (same run)\n");
  for (si = 0; si < ns; ++si) /* the size rule's check: DEFAULT against the built-in code */
    printf("# n=%d default backend (built-in below n = %d) objective time / builtin: %.2f "
           "(medians of separate blocks), %.2f (median of %d interleaved pairs)\n", sizes[si],
           TPLVM_OPENBLAS_MIN_N, result[4][C_GRAD][si] / result[0][C_GRAD][si], paired[si][3],
           pair_rounds(sizes[si]));
  for (si = 0; si < ns; ++si) /* the built-in code on two threads (interleaved pairs) */
    printf("# n=%d builtin objective, 2 threads / 1 thread: %.2f; 2 threads / openblas-%dt "
           "objective: %.2f (median of %d interleaved pairs); 2 threads / the dgemm floor "
           "(n^3 flops at openblas-%dt's dgemm rate, %.1f ms): %.2f\n", sizes[si], paired[si][4],
           def_threads, paired[si][5], pair_rounds(sizes[si]), def_threads, dgemm_floor[si],
           result[5][C_GRAD][si] / dgemm_floor[si]);
  for (si = 0; si < ns; ++si) {
    double ob1c = result[2][C_CHOL][si], ob1i = result[2][C_INV][si];
    double obdc = result[3][C_CHOL][si], obdi = result[3][C_INV][si];
    if (sizes[si] < 500) continue;
    if (result[1][C_CHOL][si] > 0.0)
      printf("# n=%d chol: builtin/openblas-1t speed %.2f, plainc %.2f | inverse: builtin %.2f, "
             "plainc %.2f\n", sizes[si], ob1c / result[0][C_CHOL][si],
             ob1c / result[1][C_CHOL][si], ob1i / result[0][C_INV][si],
             ob1i / result[1][C_INV][si]);
    else
      printf("# n=%d chol: builtin/openblas-1t speed %.2f | inverse: builtin %.2f\n", sizes[si],
             ob1c / result[0][C_CHOL][si], ob1i / result[0][C_INV][si]);
    printf("# n=%d gplvm_grad time / (openblas dpotrf+dpotri time): openblas-1t %.2f, "
           "openblas-%dt %.2f, builtin objective / openblas-1t dpotrf+dpotri %.2f\n", sizes[si],
           result[2][C_GRAD][si] / (ob1c + ob1i), def_threads,
           result[3][C_GRAD][si] / (obdc + obdi), result[0][C_GRAD][si] / (ob1c + ob1i));
    printf("# n=%d the same, median of %d interleaved pairs: openblas-1t %.2f, openblas-%dt %.2f, "
           "builtin objective / openblas-1t objective %.2f\n", sizes[si], pair_rounds(sizes[si]),
           paired[si][0], def_threads, paired[si][1], paired[si][2]);
  }
  tplvm_pthreads_destroy(&pool2);
  return 0;
}
