/* Runtime model (>>runtime): the per-frame step against the model's simulation, mixture weights
   and prediction and against an independent computation (own kernels, Cholesky and the subsets
   read from the file); the file format (version 2: header, sections CORE, STRT, META, FEAT,
   SKEL, FNV-1a checksum) parsed here from its description; version-1 files; unknown, missing,
   repeated and reordered sections; save/load/save bit-exactness and the file wrappers; every
   truncation (as cut, and resealed so the validation behind the checksum sees it), byte flips
   (as made, and resealed), crafted files with a valid checksum, foreign data and trailing
   bytes; the per-character states (start states, advance against the stateless step, frames,
   channels and forward kinematics of a runtime with features and skeleton, errors); many
   characters on one runtime from several threads; the latent-dimension limit; no allocation
   per step; allocation-failure sweeps; a long run. */
#define _POSIX_C_SOURCE 200809L /* mkstemp, close, POSIX threads */
#include "ref.h"
#include "gait_motion.h"
#include <float.h>
#include <unistd.h>

/* Many characters stepping one runtime from several threads needs POSIX threads: on by
   default where <unistd.h> says they exist (glibc 2.34 and later has them in libc; older
   systems need -pthread when linking). -DTPLVM_TEST_THREADS=0 runs the same characters on
   one thread only. */
#ifndef TPLVM_TEST_THREADS
#if defined(_POSIX_THREADS) && _POSIX_THREADS > 0
#define TPLVM_TEST_THREADS 1
#else
#define TPLVM_TEST_THREADS 0
#endif
#endif
#if TPLVM_TEST_THREADS
#include <pthread.h>
#include <time.h> /* clock_gettime */
#endif

static int all_finite(const double *a, size_t n) {
  size_t i;
  for (i = 0; i < n; ++i)
    if (!isfinite(a[i])) return 0;
  return 1;
}
static double dist(int q, const double *a, const double *b) {
  double s = 0.0;
  int c;
  for (c = 0; c < q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
  return sqrt(s);
}
/* max_i |a_i - b_i| / max(1, |b_i|) */
static double maxrel(int n, const double *a, const double *b) {
  double w = 0.0;
  int i;
  for (i = 0; i < n; ++i) {
    double s = fabs(b[i]) > 1.0 ? fabs(b[i]) : 1.0, e = fabs(a[i] - b[i]) / s;
    if (e != e) return HUGE_VAL;
    if (e > w) w = e;
  }
  return w;
}

static char sentinel_object;
#define SENTINEL_RT ((tplvm_runtime *)(void *)&sentinel_object)
#define SENTINEL_ST ((tplvm_runtime_state *)(void *)&sentinel_object)

/* A character's state for rt in an exactly-sized malloc block (ASan sees any access past it);
   the caller frees *mem. */
static tplvm_runtime_state *state_new(const tplvm_runtime *rt, void **mem) {
  size_t size = tplvm_runtime_state_size(rt);
  tplvm_runtime_state *st = NULL;
  assert_true(size > sizeof(double));
  *mem = balloc(size);
  assert_int_equal(tplvm_runtime_state_init(rt, *mem, size, &st), TPLVM_OK);
  assert_non_null(st);
  return st;
}

/* ---- independent reference: kernels from the header's definitions, Cholesky ------------- */

/* (ref_k and the GP ref_gp_* on it are in tests/ref.h) */

/* sum_i |k(x, x_i) alpha_ic| for each output column c: the size of the terms of the mean's
   dot products, which bounds what a different summation order can change */
static void ref_gp_terms(const ref_gp *g, const double *x, double *s) {
  int i, c;
  for (c = 0; c < g->cols; ++c) s[c] = 0.0;
  for (i = 0; i < g->m; ++i) {
    double k = fabs(ref_k(&g->k, g->q, g->xin + i * g->q, x, 0));
    for (c = 0; c < g->cols; ++c) s[c] += k * fabs(g->alpha[i * g->cols + c]);
  }
}

/* The mean of the latent points (n x q, one row per frame) of activity a's sequences, frames
   summed in row order: what a start state of sequence -1 is documented to be. Zero for an
   activity without sequences. */
static void ref_act_mean(const double *x, int q, int nseq, const int *len, const int *act,
                         int a, double *mu) {
  int s, t, c, row = 0, cnt = 0;
  for (c = 0; c < q; ++c) mu[c] = 0.0;
  for (s = 0; s < nseq; row += len[s], ++s)
    if (act[s] == a)
      for (t = 0; t < len[s]; ++t, ++cnt)
        for (c = 0; c < q; ++c) mu[c] += x[(size_t)(row + t) * q + c];
  if (cnt)
    for (c = 0; c < q; ++c) mu[c] /= cnt;
}

/* ---- data and the fitted fixture --------------------------------------------------------- */

enum { D = 12, Q = 3, NSEQ = 4, NACT = 2, MIXMAX = 64, MAXA = TPLVM_MAX_ACTIVITIES };

static void make_data(int *len, double *y) {
  test_rng r = {0x5eedull};
  double A[D * 4], B[D * 4], off[D];
  int s, t, j, c, i = 0;
  for (j = 0; j < D * 4; ++j) A[j] = test_normal(&r) / sqrt(2.0);
  for (j = 0; j < D * 4; ++j) B[j] = test_normal(&r) / sqrt(2.0);
  for (j = 0; j < D; ++j) off[j] = 1.5 * test_normal(&r);
  for (s = 0; s < NSEQ; ++s) {
    int run = s & 1;
    double ph0 = 6.283185307179586 * test_uniform(&r);
    for (t = 0; t < len[s]; ++t, ++i) {
      double ph = ph0 + 6.283185307179586 * t / (run ? 13.0 : 20.0), f[4];
      f[0] = cos(ph); f[1] = sin(ph); f[2] = 0.4 * cos(2 * ph); f[3] = 0.4 * sin(2 * ph);
      for (j = 0; j < D; ++j) {
        const double *M = run ? B : A;
        double v = run ? off[j] : 0.0;
        for (c = 0; c < 4; ++c) v += (run ? 1.6 : 1.0) * M[j * 4 + c] * f[c];
        y[(size_t)i * D + j] = v + 0.05 * test_normal(&r);
      }
    }
  }
}

/* The saved file, parsed from the header's description. Version 2: "TPLVMRT\0", u32 version,
   then sections, each a u32 tag (four ASCII letters, first letter in the low byte), a u64
   body length and the body, then the u64 FNV-1a checksum of every byte before it. The writer
   puts CORE, STRT, META, then FEAT and SKEL when the runtime has them.
     CORE: u32 n, d, q, n_act, differences; the pose kernel and each activity's dynamics
           kernel (u32 n_nodes, u32 n_params, n_nodes x u32 {type, a, b, param} with -1 as
           0xFFFFFFFF, n_params f64); n_act + 1 u32 activity offsets; f64 arrays mean (d),
           scale (d), X (n x q), K^-1 Y (n x d), the dynamics inputs and K_a^-1 Z_a (np x q
           each); for each activity the mixture subset (u32 size s, s x q f64 inputs,
           s(s+1)/2 f64 inverse factor).
     STRT: u32 sequences, their activities (u32 each), their first latent points (f64, q
           each), then each activity's mean latent point (f64, q each).
     META: f64 frame time, then per activity its name (u32 length, that many bytes).
     FEAT, SKEL: the feature mapping and skeleton (their own layouts, opaque here).
   Version 1: the CORE body alone between the version and the checksum. */
enum { B_MAGIC = 1, B_VERSION, B_TAG, B_SECLEN, B_DIMS, B_FLAG, B_KSTRUCT, B_KPARAM, B_OFFSETS,
       B_ARRAY, B_SUBN, B_SUBF, B_SCOUNT, B_SACT, B_START, B_FTIME, B_NAMELEN, B_NAME, B_FEAT,
       B_SKEL, B_CHECKSUM, B_KINDS };
enum { S_CORE, S_STRT, S_META, S_FEAT, S_SKEL, S_COUNT };
static const char SEC_TAG[S_COUNT][5] = {"CORE", "STRT", "META", "FEAT", "SKEL"};
typedef struct rt_layout {
  unsigned version, n, d, q, na, diff, act_off[MAXA + 1], sn[MAXA], n_seq, namelen[MAXA];
  int has[S_COUNT];
  size_t sec[S_COUNT], body[S_COUNT], len[S_COUNT]; /* section header, body offset, length */
  size_t kern[1 + MAXA], offsets, mean, scale, x, alpha, dxt, da, subn[MAXA], subx[MAXA],
      subl[MAXA];
  size_t sact, sx0, amean, ftime, name[MAXA];
  size_t checksum, size;
  unsigned char *kind; /* B_* of every byte */
} rt_layout;

static double rdf(const unsigned char *p) {
  unsigned long long b = test_rd64(p);
  double v;
  memcpy(&v, &b, 8);
  return v;
}
static void wrf(unsigned char *p, double v) {
  unsigned long long b;
  memcpy(&b, &v, 8);
  test_wr64(p, b);
}
#define FNV_BASIS 0xCBF29CE484222325ull
static unsigned long long fnv1a_more(unsigned long long h, const unsigned char *p, size_t n) {
  size_t i;
  for (i = 0; i < n; ++i) h = (h ^ p[i]) * 0x100000001B3ull;
  return h;
}
static unsigned long long fnv1a(const unsigned char *p, size_t n) {
  return fnv1a_more(FNV_BASIS, p, n);
}

static void mark(rt_layout *L, size_t at, size_t len, int kind) {
  size_t i;
  assert_true(at + len <= L->size);
  for (i = 0; i < len; ++i) L->kind[at + i] = (unsigned char)kind;
}
static void parse_core(const unsigned char *b, rt_layout *L, size_t at, size_t end) {
  size_t np, base = at;
  unsigned k, a;
  assert_true(at + 20 <= end);
  mark(L, at, 16, B_DIMS);
  mark(L, at + 16, 4, B_FLAG); /* differences: a flag, 0 or 1 */
  L->n = test_rd32(b + at); L->d = test_rd32(b + at + 4); L->q = test_rd32(b + at + 8);
  L->na = test_rd32(b + at + 12); L->diff = test_rd32(b + at + 16);
  assert_true(L->na >= 1 && L->na <= MAXA);
  at = base + 20;
  for (k = 0; k <= L->na; ++k) {
    unsigned nn, npar;
    assert_true(at + 8 <= end);
    L->kern[k] = at;
    nn = test_rd32(b + at); npar = test_rd32(b + at + 4);
    assert_true(nn >= 1 && nn <= TPLVM_KERNEL_MAX_NODES && npar <= TPLVM_KERNEL_MAX_PARAMS);
    mark(L, at, 8 + 16 * (size_t)nn, B_KSTRUCT);
    at += 8 + 16 * (size_t)nn;
    mark(L, at, 8 * (size_t)npar, B_KPARAM);
    at += 8 * (size_t)npar;
  }
  L->offsets = at;
  mark(L, at, 4 * ((size_t)L->na + 1), B_OFFSETS);
  for (a = 0; a <= L->na; ++a) L->act_off[a] = test_rd32(b + at + 4 * a);
  at += 4 * ((size_t)L->na + 1);
  np = L->act_off[L->na];
  L->mean = at; at += 8 * (size_t)L->d;
  L->scale = at; at += 8 * (size_t)L->d;
  L->x = at; at += 8 * (size_t)L->n * L->q;
  L->alpha = at; at += 8 * (size_t)L->n * L->d;
  L->dxt = at; at += 8 * np * L->q;
  L->da = at; at += 8 * np * L->q;
  mark(L, L->mean, at - L->mean, B_ARRAY);
  for (a = 0; a < L->na; ++a) {
    size_t s;
    L->subn[a] = at;
    mark(L, at, 4, B_SUBN);
    L->sn[a] = s = test_rd32(b + at);
    at += 4;
    L->subx[a] = at;
    L->subl[a] = at + 8 * s * L->q;
    mark(L, at, 8 * (s * L->q + s * (s + 1) / 2), B_SUBF);
    at += 8 * (s * L->q + s * (s + 1) / 2);
  }
  assert_true(at == end);
}

static void parse_strt(const unsigned char *b, rt_layout *L, size_t at, size_t end) {
  assert_true(at + 4 <= end);
  mark(L, at, 4, B_SCOUNT);
  L->n_seq = test_rd32(b + at);
  L->sact = at + 4;
  mark(L, L->sact, 4 * (size_t)L->n_seq, B_SACT);
  L->sx0 = L->sact + 4 * (size_t)L->n_seq;
  L->amean = L->sx0 + 8 * (size_t)L->n_seq * L->q;
  mark(L, L->sx0, 8 * ((size_t)L->n_seq + L->na) * L->q, B_START);
  assert_true(L->amean + 8 * (size_t)L->na * L->q == end);
}

static void parse_meta(const unsigned char *b, rt_layout *L, size_t at, size_t end) {
  unsigned a;
  L->ftime = at;
  mark(L, at, 8, B_FTIME);
  at += 8;
  for (a = 0; a < L->na; ++a) {
    assert_true(at + 4 <= end);
    mark(L, at, 4, B_NAMELEN);
    L->namelen[a] = test_rd32(b + at);
    L->name[a] = at + 4;
    assert_true(L->namelen[a] < TPLVM_NAME_MAX);
    mark(L, at + 4, L->namelen[a], B_NAME);
    at += 4 + L->namelen[a];
  }
  assert_true(at == end);
}

/* Parses a file the library wrote (asserting its structure); kind[] is allocated. */
static void parse(const unsigned char *b, size_t size, rt_layout *L) {
  size_t at = 12;
  int expect = S_CORE;
  memset(L, 0, sizeof *L);
  L->size = size;
  L->kind = balloc(size);
  memset(L->kind, 0, size);
  assert_true(size > 20);
  assert_memory_equal(b, "TPLVMRT\0", 8);
  mark(L, 0, 8, B_MAGIC);
  mark(L, 8, 4, B_VERSION);
  L->checksum = size - 8;
  mark(L, L->checksum, 8, B_CHECKSUM);
  L->version = test_rd32(b + 8);
  if (L->version == 1) {
    L->has[S_CORE] = 1;
    L->body[S_CORE] = 12;
    L->len[S_CORE] = size - 20;
    parse_core(b, L, 12, size - 8);
    return;
  }
  assert_int_equal(L->version, 2);
  while (at < size - 8) {
    unsigned long long len;
    int k;
    assert_true(at + 12 <= size - 8);
    for (k = 0; k < S_COUNT && memcmp(b + at, SEC_TAG[k], 4); ++k) {}
    assert_true(k < S_COUNT);  /* the writer makes no other section */
    assert_true(k >= expect);  /* in the writer's order, each once */
    len = test_rd64(b + at + 4);
    assert_true(len <= size - 8 - (at + 12));
    mark(L, at, 4, B_TAG);
    mark(L, at + 4, 8, B_SECLEN);
    L->has[k] = 1;
    L->sec[k] = at;
    L->body[k] = at + 12;
    L->len[k] = (size_t)len;
    if (k == S_CORE) parse_core(b, L, at + 12, at + 12 + (size_t)len);
    else if (k == S_STRT) parse_strt(b, L, at + 12, at + 12 + (size_t)len);
    else if (k == S_META) parse_meta(b, L, at + 12, at + 12 + (size_t)len);
    else mark(L, at + 12, (size_t)len, k == S_FEAT ? B_FEAT : B_SKEL);
    at += 12 + (size_t)len;
    expect = k + 1;
  }
  assert_true(at == size - 8);
  assert_true(L->has[S_CORE] && L->has[S_STRT] && L->has[S_META]);
  assert_int_equal(L->sec[S_CORE], 12);
  assert_true(!L->has[S_SKEL] || L->has[S_FEAT]);
}

/* The GP on activity a's stored mixture subset (inputs stored q x s: column k is input k). */
static void subset_gp(const unsigned char *b, const rt_layout *L, int a, const tplvm_kernel *dk,
                      ref_gp *g) {
  int sn = (int)L->sn[a], k, c;
  double *xs = dalloc((size_t)sn * Q);
  assert_true(sn >= 1);
  for (k = 0; k < sn; ++k)
    for (c = 0; c < Q; ++c) xs[k * Q + c] = rdf(b + L->subx[a] + 8 * ((size_t)c * sn + k));
  ref_gp_init(g, dk, sn, Q, xs, 0, NULL);
  free(xs);
}

typedef struct fixture {
  int ready, failed, n, len[NSEQ], act[NSEQ], start[NSEQ], npairs[NACT];
  double *y, *x, ymean[D], cen[Q], spread, rmax;
  tplvm_gplvm *m;
  tplvm_runtime *rt;
  tplvm_runtime_state *st;           /* a character of rt (scratch for the stateless calls) */
  void *st_mem;
  tplvm_kernel k, dk[NACT];
  unsigned char *buf; /* the saved runtime */
  size_t size;
  rt_layout lay;
  ref_gp pose, dyn[NACT], sub[NACT]; /* sub: the mixture subsets read from the file */
  int *pair_in[NACT];                /* frame index of each activity's pair inputs */
} fixture;
static fixture FX;

static const fixture *fitted(void) {
  fixture *F = &FX;
  static const int LEN_FULL[NSEQ] = {40, 26, 40, 26}, LEN_QUICK[NSEQ] = {36, 24, 36, 24};
  int quick = test_quick(), s, i, j, a, c, t;
  tplvm_gplvm_desc desc;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  double *yc, *xin, *z;
  if (F->ready) return F;
  assert_false(F->failed);
  F->failed = 1;
  F->n = 0;
  for (s = 0; s < NSEQ; ++s) {
    F->len[s] = quick ? LEN_QUICK[s] : LEN_FULL[s];
    F->act[s] = s & 1;
    F->start[s] = F->n;
    F->n += F->len[s];
  }
  F->y = dalloc((size_t)F->n * D);
  make_data(F->len, F->y);
  memset(&desc, 0, sizeof desc);
  desc.n = F->n; desc.d = D; desc.q = Q; desc.y = F->y; desc.ldy = D;
  desc.dynamics.n_sequences = NSEQ;
  desc.dynamics.seq_length = F->len;
  desc.dynamics.seq_activity = F->act;
  desc.dynamics.n_activities = NACT;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &F->m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = quick ? 40 : 100;
  assert_true(tplvm_gplvm_fit(F->m, &prm, NULL, NULL, &rep) > 0);
  F->x = dalloc((size_t)F->n * Q);
  assert_int_equal(tplvm_gplvm_latent(F->m, F->x, Q), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_kernel(F->m, &F->k), TPLVM_OK);
  for (a = 0; a < NACT; ++a)
    assert_int_equal(tplvm_gplvm_dynamics_kernel(F->m, a, &F->dk[a]), TPLVM_OK);
  for (j = 0; j < D; ++j) {
    double sacc = 0.0;
    for (i = 0; i < F->n; ++i) sacc += F->y[i * D + j];
    F->ymean[j] = sacc / F->n;
  }
  for (c = 0; c < Q; ++c) F->cen[c] = 0.0;
  for (i = 0; i < F->n; ++i)
    for (c = 0; c < Q; ++c) F->cen[c] += F->x[i * Q + c] / F->n;
  F->spread = F->rmax = 0.0;
  for (i = 0; i < F->n; ++i) {
    double dd = dist(Q, F->x + i * Q, F->cen);
    F->spread += dd * dd / F->n;
    if (dd > F->rmax) F->rmax = dd;
  }
  F->spread = sqrt(F->spread);
  /* the reference GPs */
  yc = dalloc((size_t)F->n * D);
  for (i = 0; i < F->n; ++i)
    for (j = 0; j < D; ++j) yc[i * D + j] = F->y[i * D + j] - F->ymean[j];
  ref_gp_init(&F->pose, &F->k, F->n, Q, F->x, D, yc);
  free(yc);
  xin = dalloc((size_t)F->n * Q);
  z = dalloc((size_t)F->n * Q);
  for (a = 0; a < NACT; ++a) {
    int np = 0;
    F->pair_in[a] = (int *)malloc((size_t)F->n * sizeof(int));
    assert_non_null(F->pair_in[a]);
    for (s = 0; s < NSEQ; ++s) {
      if (F->act[s] != a) continue;
      for (t = 0; t + 1 < F->len[s]; ++t, ++np) {
        F->pair_in[a][np] = F->start[s] + t;
        memcpy(xin + np * Q, F->x + (F->start[s] + t) * Q, Q * sizeof(double));
        memcpy(z + np * Q, F->x + (F->start[s] + t + 1) * Q, Q * sizeof(double));
      }
    }
    F->npairs[a] = np;
    ref_gp_init(&F->dyn[a], &F->dk[a], np, Q, xin, Q, z);
  }
  free(xin);
  free(z);
  /* the runtime, a character of it, and its bytes */
  assert_int_equal(tplvm_runtime_from_model(NULL, F->m, &F->rt), TPLVM_OK);
  F->st = state_new(F->rt, &F->st_mem);
  assert_int_equal(tplvm_runtime_save(F->rt, NULL, 0, &F->size), TPLVM_OK);
  F->buf = balloc(F->size);
  assert_int_equal(tplvm_runtime_save(F->rt, F->buf, F->size, &F->size), TPLVM_OK);
  parse(F->buf, F->size, &F->lay);
  /* the mixture subsets as stored (checked to be training inputs in test_format) */
  for (a = 0; a < NACT; ++a) subset_gp(F->buf, &F->lay, a, &F->dk[a], &F->sub[a]);
  printf("  runtime fixture: GPDM N = %d (pairs %d walk, %d run), D = %d, Q = %d, %d fit"
         " iterations; saved runtime %lu bytes (CORE %lu, STRT %lu, META %lu); latent spread"
         " %.3f, radius %.3f; a character's state %lu bytes\n", F->n, F->npairs[0],
         F->npairs[1], D, Q, rep.iterations, (unsigned long)F->size,
         (unsigned long)F->lay.len[S_CORE], (unsigned long)F->lay.len[S_STRT],
         (unsigned long)F->lay.len[S_META], F->spread, F->rmax,
         (unsigned long)tplvm_runtime_state_size(F->rt));
  F->failed = 0;
  F->ready = 1;
  return F;
}

/* The step's documented result computed independently: each activity's mean from its full
   dynamics GP, the weights from the subsets' predictive variances, the pose GP at x_next. */
static void ref_step(const fixture *F, const double *x, double *xn, double *w, double *pose) {
  double mu[NACT][Q], lw[NACT], lmax = -HUGE_VAL, tot = 0.0;
  int a, c;
  for (a = 0; a < NACT; ++a) {
    double s2;
    ref_gp_point(&F->dyn[a], x, mu[a]);
    s2 = ref_gp_point(&F->sub[a], x, NULL);
    lw[a] = -0.5 * Q * log(6.283185307179586 * s2);
    if (lw[a] > lmax) lmax = lw[a];
  }
  for (a = 0; a < NACT; ++a) tot += (w[a] = exp(lw[a] - lmax));
  for (a = 0; a < NACT; ++a) w[a] /= tot;
  for (c = 0; c < Q; ++c) {
    xn[c] = 0.0;
    for (a = 0; a < NACT; ++a) xn[c] += w[a] * mu[a][c];
  }
  if (pose) {
    ref_gp_point(&F->pose, xn, pose);
    for (c = 0; c < D; ++c) pose[c] += F->ymean[c];
  }
}

/* Test points: every training latent point, perturbed ones, and two far away. */
static int test_points(const fixture *F, double **out) {
  int n = F->n + 40 + 2, i, c;
  double *p = dalloc((size_t)n * Q);
  test_rng r = {0xabcdull};
  memcpy(p, F->x, (size_t)F->n * Q * sizeof(double));
  for (i = 0; i < 40; ++i) {
    const double *b = F->x + (size_t)(test_uniform(&r) * F->n) * Q;
    for (c = 0; c < Q; ++c) p[(F->n + i) * Q + c] = b[c] + 0.3 * F->spread * test_normal(&r);
  }
  for (c = 0; c < Q; ++c) {
    p[(F->n + 40) * Q + c] = F->cen[c] + 5.0 * F->rmax / sqrt((double)Q);
    p[(F->n + 41) * Q + c] = F->cen[c] - (c == 1 ? 4.0 : 0.5) * F->rmax;
  }
  *out = p;
  return n;
}

/* ---- 1. the file format, parsed here -------------------------------------------------- */

static void check_kernel_record(const unsigned char *b, size_t at, const tplvm_kernel *k) {
  int i;
  assert_int_equal(test_rd32(b + at), (unsigned)k->n_nodes);
  assert_int_equal(test_rd32(b + at + 4), (unsigned)k->n_params);
  for (i = 0; i < k->n_nodes; ++i) {
    const unsigned char *p = b + at + 8 + 16 * i;
    assert_int_equal(test_rd32(p), (unsigned)k->node[i].type);
    assert_int_equal(test_rd32(p + 4), k->node[i].a < 0 ? 0xFFFFFFFFu : (unsigned)k->node[i].a);
    assert_int_equal(test_rd32(p + 8), k->node[i].b < 0 ? 0xFFFFFFFFu : (unsigned)k->node[i].b);
    assert_int_equal(test_rd32(p + 12), k->node[i].param < 0 ? 0xFFFFFFFFu : (unsigned)k->node[i].param);
  }
  for (i = 0; i < k->n_params; ++i) {
    double v = rdf(b + at + 8 + 16 * (size_t)k->n_nodes + 8 * i);
    assert_memory_equal(&v, &k->log_params[i], 8);
  }
}

/* The STRT section against the model: each sequence's activity and first latent point (bit
   for bit), each activity's mean latent point against ref_act_mean; returns the mean's
   largest deviation relative to the latent radius. */
static double check_starts(const unsigned char *b, const rt_layout *L, const double *x, int q,
                           int nseq, const int *len, const int *act, double radius) {
  double worst = 0.0, mu[TPLVM_MAX_LATENT];
  int s, a, c, row = 0;
  assert_int_equal(L->n_seq, (unsigned)nseq);
  for (s = 0; s < nseq; row += len[s], ++s) {
    assert_int_equal(test_rd32(b + L->sact + 4 * (size_t)s), (unsigned)act[s]);
    for (c = 0; c < q; ++c) {
      double v = rdf(b + L->sx0 + 8 * ((size_t)s * q + c));
      assert_memory_equal(&v, &x[(size_t)row * q + c], 8);
    }
  }
  for (a = 0; a < (int)L->na; ++a) {
    ref_act_mean(x, q, nseq, len, act, a, mu);
    for (c = 0; c < q; ++c) {
      double e = fabs(rdf(b + L->amean + 8 * ((size_t)a * q + c)) - mu[c]) / radius;
      if (!(e <= worst)) worst = e;
    }
  }
  return worst;
}

static void test_format(void **state) {
  const fixture *F = fitted();
  const unsigned char *b = F->buf;
  const rt_layout *L = &F->lay;
  double mean[D], scale[D], worst_alpha = 0.0, amax = 0.0, worst_da = 0.0, worst_id = 0.0;
  double worst_mean;
  int i, j, c, a;
  tplvm_runtime_info info;
  (void)state;
  assert_memory_equal(b, "TPLVMRT\0", 8);
  assert_int_equal(test_rd32(b + 8), 2);
  /* sections: CORE right after the header, its body at 24, then STRT and META, nothing else */
  assert_memory_equal(b + 12, "CORE", 4);
  assert_int_equal(L->body[S_CORE], 24);
  assert_int_equal(L->sec[S_STRT], 24 + L->len[S_CORE]);
  assert_int_equal(L->sec[S_META], L->body[S_STRT] + L->len[S_STRT]);
  assert_int_equal(L->checksum, L->body[S_META] + L->len[S_META]);
  assert_false(L->has[S_FEAT] || L->has[S_SKEL]);
  assert_int_equal(L->n, (unsigned)F->n);
  assert_int_equal(L->d, D);
  assert_int_equal(L->q, Q);
  assert_int_equal(L->diff, 0);
  assert_int_equal(L->na, NACT);
  {
    int n_, q_, d_, m_;
    n_ = tplvm_runtime_dims(F->rt, &q_, &d_, &m_);
    assert_int_equal(n_, F->n); assert_int_equal(q_, Q); assert_int_equal(d_, D);
    assert_int_equal(m_, NACT);
  }
  check_kernel_record(b, L->kern[0], &F->k);
  for (a = 0; a < NACT; ++a) check_kernel_record(b, L->kern[1 + a], &F->dk[a]);
  assert_int_equal(L->act_off[0], 0);
  assert_int_equal(L->act_off[1], (unsigned)F->npairs[0]);
  assert_int_equal(L->act_off[2], (unsigned)(F->npairs[0] + F->npairs[1]));
  /* normalisation: the mean computed here, scale 1 (no scaling asked) */
  assert_int_equal(tplvm_gplvm_normalisation(F->m, mean, scale), TPLVM_OK);
  for (j = 0; j < D; ++j) {
    double v = rdf(b + L->mean + 8 * j), s = rdf(b + L->scale + 8 * j);
    assert_memory_equal(&v, &mean[j], 8);
    CHECK_LE(fabs(v - F->ymean[j]), 1e-12 * (1.0 + fabs(v)), "stored mean");
    assert_true(s == 1.0);
  }
  for (i = 0; i < F->n * Q; ++i) {
    double v = rdf(b + L->x + 8 * (size_t)i);
    assert_memory_equal(&v, &F->x[i], 8);
  }
  /* K^-1 Y against the reference */
  for (i = 0; i < F->n * D; ++i)
    if (fabs(F->pose.alpha[i]) > amax) amax = fabs(F->pose.alpha[i]);
  for (i = 0; i < F->n * D; ++i) {
    double e = fabs(rdf(b + L->alpha + 8 * (size_t)i) - F->pose.alpha[i]) / amax;
    if (!(e <= worst_alpha)) worst_alpha = e;
  }
  /* dynamics inputs (stored q x n_a per activity) are the pairs' x_t; K_a^-1 Z_a */
  for (a = 0; a < NACT; ++a) {
    size_t off = L->act_off[a];
    int na = F->npairs[a];
    double dmax = 0.0;
    for (i = 0; i < na * Q; ++i)
      if (fabs(F->dyn[a].alpha[i]) > dmax) dmax = fabs(F->dyn[a].alpha[i]);
    for (i = 0; i < na; ++i)
      for (c = 0; c < Q; ++c) {
        double v = rdf(b + L->dxt + 8 * (off * Q + (size_t)c * na + i));
        double e = fabs(rdf(b + L->da + 8 * (off * Q + (size_t)i * Q + c)) -
                        F->dyn[a].alpha[i * Q + c]) / dmax;
        assert_memory_equal(&v, &F->x[F->pair_in[a][i] * Q + c], 8);
        if (!(e <= worst_da)) worst_da = e;
      }
  }
  /* mixture subsets: min(n_a, 64) of the activity's inputs, evenly spaced, and the stored
     inverse factor whitens the subset's kernel matrix */
  for (a = 0; a < NACT; ++a) {
    int sn = (int)L->sn[a], na = F->npairs[a], prev = -1, k, r, s2;
    double *kk;
    assert_int_equal(sn, na < MIXMAX ? na : MIXMAX);
    for (k = 0; k < sn; ++k) {
      const double *xk = F->sub[a].xin + k * Q;
      int found = -1;
      for (i = prev + 1; i < na && found < 0; ++i)
        if (!memcmp(xk, F->x + F->pair_in[a][i] * Q, Q * sizeof(double))) found = i;
      assert_true(found >= 0); /* an input, later than the previous one */
      if (k == 0) assert_int_equal(found, 0);
      else assert_true(found - prev == na / sn || found - prev == (na + sn - 1) / sn);
      prev = found;
    }
    kk = dalloc((size_t)sn * sn);
    for (r = 0; r < sn; ++r)
      for (s2 = 0; s2 < sn; ++s2)
        kk[r * sn + s2] = ref_k(&F->dk[a], Q, F->sub[a].xin + r * Q, F->sub[a].xin + s2 * Q, r == s2);
    for (r = 0; r < sn; ++r) /* (L^-1 K L^-T)_rs, row r of L^-1 has r + 1 entries */
      for (s2 = 0; s2 <= r; ++s2) {
        double v = 0.0;
        int u, w2;
        for (u = 0; u <= r; ++u)
          for (w2 = 0; w2 <= s2; ++w2)
            v += rdf(b + L->subl[a] + 8 * ((size_t)r * (r + 1) / 2 + u)) * kk[u * sn + w2] *
                 rdf(b + L->subl[a] + 8 * ((size_t)s2 * (s2 + 1) / 2 + w2));
        v = fabs(v - (r == s2));
        if (!(v <= worst_id)) worst_id = v;
      }
    free(kk);
  }
  /* STRT: each sequence's first latent point and activity, each activity's mean */
  worst_mean = check_starts(b, L, F->x, Q, NSEQ, F->len, F->act, F->rmax);
  /* META: no frame time and no names were given */
  assert_true(test_rd64(b + L->ftime) == 0); /* +0.0 */
  for (a = 0; a < NACT; ++a) assert_int_equal(L->namelen[a], 0);
  /* what the runtime says about itself */
  assert_int_equal(tplvm_runtime_query(F->rt, &info), TPLVM_OK);
  assert_int_equal(info.n, F->n); assert_int_equal(info.d, D); assert_int_equal(info.q, Q);
  assert_int_equal(info.n_activities, NACT);
  assert_int_equal(info.n_sequences, NSEQ);
  assert_int_equal(info.has_features, 0); assert_int_equal(info.has_skeleton, 0);
  assert_int_equal(info.n_joints, 0); assert_int_equal(info.n_channels, 0);
  assert_true(info.frame_time == 0.0);
  assert_int_equal(info.state_bytes, tplvm_runtime_state_size(F->rt));
  for (a = 0; a < NACT; ++a) assert_string_equal(tplvm_runtime_activity_name(F->rt, a), "");
  assert_null(tplvm_runtime_activity_name(F->rt, -1));
  assert_null(tplvm_runtime_activity_name(F->rt, NACT));
  assert_null(tplvm_runtime_activity_name(NULL, 0));
  assert_null(tplvm_runtime_features(F->rt));
  assert_null(tplvm_runtime_skeleton(F->rt));
  assert_null(tplvm_runtime_features(NULL));
  assert_null(tplvm_runtime_skeleton(NULL));
  assert_int_equal(tplvm_runtime_query(NULL, &info), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_query(F->rt, NULL), TPLVM_ERR_NULL_ARGUMENT);
  printf("  file: %lu bytes; K^-1 Y vs reference %.3g (relative to its largest), K_a^-1 Z_a %.3g;"
         " subsets %u and %u points, |L^-1 K L^-T - I| %.3g; %u start points, activity means"
         " vs the frames' mean %.2g (of the radius)\n", (unsigned long)F->size,
         worst_alpha, worst_da, L->sn[0], L->sn[1], worst_id, L->n_seq, worst_mean);
  CHECK_LE(worst_alpha, 1e-6, "K^-1 Y");
  CHECK_LE(worst_da, 1e-6, "K_a^-1 Z_a");
  CHECK_LE(worst_id, 1e-6, "stored inverse factor of the subset");
  CHECK_LE(worst_mean, 1e-14, "stored activity means");
  assert_true(test_rd64(b + L->checksum) == fnv1a(b, F->size - 8));
}

/* ---- 2. the step against the model and the reference --------------------------------- */

/* Equality up to the rounding of a reordered sum: |a - b| <= 1e-12 max(1, |b|) + 4 sqrt(m) eps
   s, s the size of the summed terms (the means are dot products over m training points of
   terms much larger than the result, so the summation order alone moves the last digits).
   Returns the largest |a - b| / tolerance. */
static double ratio_tol(int n, const double *a, const double *b, const double *s, int m) {
  double w = 0.0;
  int i;
  for (i = 0; i < n; ++i) {
    double tol = 1e-12 * (fabs(b[i]) > 1.0 ? fabs(b[i]) : 1.0) +
                 (s ? 4.0 * sqrt((double)m) * DBL_EPSILON * s[i] : 0.0);
    double e = fabs(a[i] - b[i]) / tol;
    if (e != e) return HUGE_VAL;
    if (e > w) w = e;
  }
  return w;
}

static void test_step_matches(void **state) {
  const fixture *F = fitted();
  double *pts, xn[Q], w[NACT], pose[D], xs[2 * Q], wsim[NACT], wmix[NACT], pm[D], pr[D];
  double xr[Q], wr[NACT], e_x = 0, e_w = 0, e_p = 0, e_pose = 0, r_x = 0, r_w = 0, r_p = 0;
  double t_x = 0, t_p = 0, smax = 0;
  int n, i, a, c;
  (void)state;
  n = test_points(F, &pts);
  for (i = 0; i < n; ++i) {
    const double *x = pts + i * Q;
    double e, sx[Q], sa[Q], sp[D], sp1[D];
    assert_int_equal(tplvm_runtime_step(F->rt, F->st, x, xn, w, pose), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_simulate(F->m, x, 1, NULL, xs, wsim), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_mixture_weights(F->m, x, wmix), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(F->m, 1, xn, Q, pm, D, NULL, 0), TPLVM_OK);
    /* the size of the terms: of x_next's dot products, of the poses' (data units) */
    for (c = 0; c < Q; ++c) sx[c] = 0.0;
    for (a = 0; a < NACT; ++a) {
      ref_gp_terms(&F->dyn[a], x, sa);
      for (c = 0; c < Q; ++c) sx[c] += w[a] * sa[c];
    }
    for (c = 0; c < Q; ++c) if (sx[c] > smax) smax = sx[c];
    ref_gp_terms(&F->pose, xn, sp);
    ref_gp_terms(&F->pose, x, sp1);
    if ((e = maxrel(Q, xn, xs + Q)) > e_x) e_x = e;
    if ((e = ratio_tol(Q, xn, xs + Q, sx, F->npairs[0])) > t_x) t_x = e;
    if ((e = maxrel(NACT, w, wsim)) > e_w) e_w = e;
    if ((e = maxrel(NACT, w, wmix)) > e_w) e_w = e;
    if ((e = maxrel(D, pose, pm)) > e_p) e_p = e;
    if ((e = ratio_tol(D, pose, pm, sp, F->n)) > t_p) t_p = e;
    assert_int_equal(tplvm_runtime_pose(F->rt, F->st, x, pose), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_predict(F->m, 1, x, Q, pm, D, NULL, 0), TPLVM_OK);
    if ((e = maxrel(D, pose, pm)) > e_pose) e_pose = e;
    if ((e = ratio_tol(D, pose, pm, sp1, F->n)) > t_p) t_p = e;
    /* independently */
    ref_step(F, x, xr, wr, pr);
    if ((e = maxrel(Q, xn, xr)) > r_x) r_x = e;
    if ((e = maxrel(NACT, w, wr)) > r_w) r_w = e;
    assert_int_equal(tplvm_runtime_step(F->rt, F->st, x, xn, NULL, pose), TPLVM_OK);
    if ((e = maxrel(D, pose, pr)) > r_p) r_p = e;
    assert_true(fabs(w[0] + w[1] - 1.0) < 1e-12 && w[0] >= 0.0 && w[1] >= 0.0);
  }
  printf("  step at %d points vs the model (relative to max(1, |value|)): x_next %.2g, weights"
         " %.2g, pose %.2g; runtime_pose %.2g\n  (the dynamics means sum terms up to %.3g: against"
         " 1e-12 plus the rounding of a reordered sum, x_next uses %.2g of it, the poses %.2g)\n"
         "  vs the reference: x_next %.2g, weights %.2g, pose %.2g\n", n, e_x, e_w, e_p, e_pose,
         smax, t_x, t_p, r_x, r_w, r_p);
  CHECK_LE(t_x, 1.0, "x_next vs simulate (1e-12 + reordering)");
  CHECK_LE(e_w, 1e-12, "weights vs simulate / mixture_weights");
  CHECK_LE(t_p, 1.0, "pose vs predict (1e-12 + reordering)");
  CHECK_LE(e_p, 1e-10, "pose vs predict at x_next");
  CHECK_LE(e_pose, 1e-10, "runtime_pose vs predict");
  CHECK_LE(r_x, 1e-7, "x_next vs reference");
  CHECK_LE(r_w, 1e-7, "weights vs reference");
  CHECK_LE(r_p, 1e-7, "pose vs reference");
  free(pts);
}

/* ---- 2b. another model: differences, and an activity without sequences ---------------- */

static void test_other_model(void **state) {
  enum { M3 = 3 };
  const fixture *F = fitted();
  static const int ACT[NSEQ] = {0, 1, 0, 1};
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  tplvm_runtime *rt = NULL, *rt2 = NULL;
  tplvm_runtime_state *st, *st2;
  tplvm_lbfgs_param prm;
  tplvm_kernel dk[M3];
  rt_layout L;
  ref_gp sub[2];
  unsigned char *b, *b2;
  void *sm, *sm2;
  size_t size, s2;
  double *pts, *xl, e_x = 0.0, e_w = 0.0, r_w = 0.0, x0[Q], mu[Q];
  int n, i, a;
  (void)state;
  memset(&desc, 0, sizeof desc);
  desc.n = F->n; desc.d = D; desc.q = Q; desc.y = F->y; desc.ldy = D;
  desc.dynamics.n_sequences = NSEQ;
  desc.dynamics.seq_length = F->len;
  desc.dynamics.seq_activity = ACT;
  desc.dynamics.n_activities = M3; /* activity 2 has no sequence */
  desc.dynamics.differences = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = test_quick() ? 10 : 25;
  assert_true(tplvm_gplvm_fit(m, &prm, NULL, NULL, NULL) > 0);
  for (a = 0; a < M3; ++a) assert_int_equal(tplvm_gplvm_dynamics_kernel(m, a, &dk[a]), TPLVM_OK);
  assert_int_equal(tplvm_runtime_from_model(NULL, m, &rt), TPLVM_OK);
  assert_int_equal(tplvm_runtime_save(rt, NULL, 0, &size), TPLVM_OK);
  b = balloc(size);
  b2 = balloc(size);
  assert_int_equal(tplvm_runtime_save(rt, b, size, &size), TPLVM_OK);
  parse(b, size, &L);
  assert_int_equal(L.na, M3);
  assert_int_equal(L.diff, 1);
  assert_int_equal(L.act_off[2], L.act_off[3]); /* no pairs */
  assert_int_equal(L.sn[2], 0);
  assert_int_equal(L.namelen[2], 0);
  xl = dalloc((size_t)F->n * Q);
  assert_int_equal(tplvm_gplvm_latent(m, xl, Q), TPLVM_OK);
  CHECK_LE(check_starts(b, &L, xl, Q, NSEQ, F->len, ACT, F->rmax), 1e-14, "activity means (M = 3)");
  /* activity 2's start: its mean of no frames is the origin, and it has no sequence */
  ref_act_mean(xl, Q, NSEQ, F->len, ACT, 2, mu);
  assert_true(all_equal(mu, Q, 0.0));
  assert_int_equal(tplvm_runtime_start_state(rt, 2, -1, x0), TPLVM_OK);
  assert_true(all_equal(x0, Q, 0.0));
  fill(x0, Q, -3.0);
  assert_int_equal(tplvm_runtime_start_state(rt, 2, 0, x0), TPLVM_ERR_INVALID_SEQUENCE);
  assert_true(all_equal(x0, Q, -3.0));
  assert_true(test_rd64(b + L.checksum) == fnv1a(b, size - 8));
  assert_int_equal(tplvm_runtime_load(NULL, b, size, &rt2), TPLVM_OK);
  assert_int_equal(tplvm_runtime_save(rt2, b2, size, &s2), TPLVM_OK);
  assert_int_equal(s2, size);
  assert_memory_equal(b, b2, size);
  for (a = 0; a < 2; ++a) subset_gp(b, &L, a, &dk[a], &sub[a]);
  st = state_new(rt, &sm);
  st2 = state_new(rt2, &sm2);
  n = test_points(F, &pts);
  for (i = 0; i < n; ++i) {
    const double *x = pts + i * Q;
    double xn[Q], xn2[Q], w[M3], w2[M3], xs[2 * Q], ws[M3], wm[M3], lw[M3], lmax = -HUGE_VAL;
    double tot = 0.0, e;
    assert_int_equal(tplvm_runtime_step(rt, st, x, xn, w, NULL), TPLVM_OK);
    assert_int_equal(tplvm_runtime_step(rt2, st2, x, xn2, w2, NULL), TPLVM_OK);
    assert_memory_equal(xn, xn2, sizeof xn);
    assert_memory_equal(w, w2, sizeof w);
    assert_int_equal(tplvm_gplvm_simulate(m, x, 1, NULL, xs, ws), TPLVM_OK);
    assert_int_equal(tplvm_gplvm_mixture_weights(m, x, wm), TPLVM_OK);
    if ((e = maxrel(Q, xn, xs + Q)) > e_x) e_x = e;
    if ((e = maxrel(M3, w, ws)) > e_w) e_w = e;
    if ((e = maxrel(M3, w, wm)) > e_w) e_w = e;
    /* weights independently: the subsets' variances, the prior k(x, x) for activity 2 */
    for (a = 0; a < M3; ++a) {
      double v = a < 2 ? ref_gp_point(&sub[a], x, NULL) : ref_k(&dk[2], Q, x, x, 1);
      lw[a] = -0.5 * Q * log(6.283185307179586 * v);
      if (lw[a] > lmax) lmax = lw[a];
    }
    for (a = 0; a < M3; ++a) tot += (lw[a] = exp(lw[a] - lmax));
    for (a = 0; a < M3; ++a) lw[a] /= tot;
    if ((e = maxrel(M3, w, lw)) > r_w) r_w = e;
  }
  printf("  model with differences and an activity without sequences (%lu bytes): round trip"
         " identical; step vs simulate %.2g, weights vs the model %.2g, vs the reference %.2g\n",
         (unsigned long)size, e_x, e_w, r_w);
  CHECK_LE(e_x, 1e-9, "x_next vs simulate (differences)");
  CHECK_LE(e_w, 1e-12, "weights vs the model (three activities)");
  CHECK_LE(r_w, 1e-7, "weights vs the reference (three activities)");
  for (a = 0; a < 2; ++a) ref_gp_free(&sub[a]);
  free(L.kind);
  free(pts);
  free(xl);
  free(b);
  free(b2);
  free(sm);
  free(sm2);
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  tplvm_gplvm_destroy(m);
}

/* ---- 3. round trips ------------------------------------------------------------------ */

/* Steps and poses of two runtimes of the same sizes at n points (q columns each) are
   bit-identical. */
static void same_steps(const tplvm_runtime *a, const tplvm_runtime *b, const double *pts, int n) {
  void *ma, *mb;
  tplvm_runtime_state *sa = state_new(a, &ma), *sb = state_new(b, &mb);
  int i, q, d, m, q2, d2, m2;
  double *xa, *xb, *wa, *wb, *pa, *pb;
  assert_int_equal(tplvm_runtime_dims(a, &q, &d, &m), tplvm_runtime_dims(b, &q2, &d2, &m2));
  assert_true(q == q2 && d == d2 && m == m2);
  xa = dalloc((size_t)q); xb = dalloc((size_t)q); wa = dalloc((size_t)m); wb = dalloc((size_t)m);
  pa = dalloc((size_t)d); pb = dalloc((size_t)d);
  for (i = 0; i < n; ++i) {
    assert_int_equal(tplvm_runtime_step(a, sa, pts + (size_t)i * q, xa, wa, pa), TPLVM_OK);
    assert_int_equal(tplvm_runtime_step(b, sb, pts + (size_t)i * q, xb, wb, pb), TPLVM_OK);
    assert_memory_equal(xa, xb, (size_t)q * sizeof(double));
    assert_memory_equal(wa, wb, (size_t)m * sizeof(double));
    assert_memory_equal(pa, pb, (size_t)d * sizeof(double));
    assert_int_equal(tplvm_runtime_pose(a, sa, pts + (size_t)i * q, pa), TPLVM_OK);
    assert_int_equal(tplvm_runtime_pose(b, sb, pts + (size_t)i * q, pb), TPLVM_OK);
    assert_memory_equal(pa, pb, (size_t)d * sizeof(double));
  }
  free(xa); free(xb); free(wa); free(wb); free(pa); free(pb);
  free(ma);
  free(mb);
}

/* A 300-step trajectory from x0 is bit-identical on two runtimes of the fixture's sizes. */
static void same_trajectory(const tplvm_runtime *a, const tplvm_runtime *b, const double *x0) {
  void *ma, *mb;
  tplvm_runtime_state *sa = state_new(a, &ma), *sb = state_new(b, &mb);
  double ta[Q], tb[Q];
  int i;
  memcpy(ta, x0, sizeof ta);
  memcpy(tb, x0, sizeof tb);
  for (i = 0; i < 300; ++i) {
    double na[Q], nb[Q];
    assert_int_equal(tplvm_runtime_step(a, sa, ta, na, NULL, NULL), TPLVM_OK);
    assert_int_equal(tplvm_runtime_step(b, sb, tb, nb, NULL, NULL), TPLVM_OK);
    assert_memory_equal(na, nb, sizeof na);
    memcpy(ta, na, sizeof na);
    memcpy(tb, nb, sizeof nb);
  }
  free(ma);
  free(mb);
}

static int make_temp(char *path) {
  int fd;
  strcpy(path, "/tmp/tplvm_runtime_XXXXXX");
  fd = mkstemp(path);
  assert_true(fd >= 0);
  close(fd);
  return 0;
}
static void write_bytes(const char *path, const void *p, size_t n) {
  FILE *f = fopen(path, "wb");
  assert_non_null(f);
  assert_true(fwrite(p, 1, n, f) == n);
  assert_int_equal(fclose(f), 0);
}
static unsigned char *read_bytes(const char *path, size_t *n) {
  FILE *f = fopen(path, "rb");
  unsigned char *p;
  long len;
  assert_non_null(f);
  assert_int_equal(fseek(f, 0, SEEK_END), 0);
  len = ftell(f);
  assert_true(len >= 0);
  assert_int_equal(fseek(f, 0, SEEK_SET), 0);
  p = balloc((size_t)len);
  assert_true(fread(p, 1, (size_t)len, f) == (size_t)len);
  fclose(f);
  *n = (size_t)len;
  return p;
}

static void test_roundtrip(void **state) {
  const fixture *F = fitted();
  unsigned char *copy = balloc(F->size), *b2, *fb;
  tplvm_runtime *rt2 = NULL, *rt3 = NULL, *out;
  size_t s2, fs;
  double *pts;
  char path[64];
  int n, q_, d_, m_;
  (void)state;
  n = test_points(F, &pts);
  memcpy(copy, F->buf, F->size);
  assert_int_equal(tplvm_runtime_load(NULL, copy, F->size, &rt2), TPLVM_OK);
  assert_int_equal(tplvm_runtime_dims(rt2, &q_, &d_, &m_), F->n);
  assert_true(q_ == Q && d_ == D && m_ == NACT);
  assert_int_equal(tplvm_runtime_state_size(rt2), tplvm_runtime_state_size(F->rt));
  assert_int_equal(tplvm_runtime_save(rt2, NULL, 0, &s2), TPLVM_OK);
  assert_int_equal(s2, F->size);
  b2 = balloc(s2);
  assert_int_equal(tplvm_runtime_save(rt2, b2, s2, &s2), TPLVM_OK);
  assert_memory_equal(b2, F->buf, F->size);
  same_steps(F->rt, rt2, pts, n);
  /* a 300-step trajectory stays bit-identical */
  same_trajectory(F->rt, rt2, F->x);
  /* the file wrappers */
  make_temp(path);
  assert_int_equal(tplvm_runtime_save_file(rt2, path), TPLVM_OK);
  fb = read_bytes(path, &fs);
  assert_int_equal(fs, F->size);
  assert_memory_equal(fb, F->buf, fs);
  free(fb);
  assert_int_equal(tplvm_runtime_load_file(NULL, path, &rt3), TPLVM_OK);
  assert_int_equal(tplvm_runtime_save(rt3, b2, s2, &s2), TPLVM_OK);
  assert_memory_equal(b2, F->buf, F->size);
  same_steps(F->rt, rt3, pts, 20);
  /* a text file, an empty file, a missing file, an unwritable path */
  {
    static const char text[] = "# not a model\nthis is a text file\n";
    out = SENTINEL_RT;
    write_bytes(path, text, sizeof text - 1);
    assert_int_equal(tplvm_runtime_load_file(NULL, path, &out), TPLVM_ERR_BAD_MAGIC);
    write_bytes(path, text, 0);
    assert_int_equal(tplvm_runtime_load_file(NULL, path, &out), TPLVM_ERR_TRUNCATED);
    write_bytes(path, F->buf, 15);
    assert_int_equal(tplvm_runtime_load_file(NULL, path, &out), TPLVM_ERR_TRUNCATED);
    write_bytes(path, F->buf, F->size - 1);
    assert_true(tplvm_runtime_load_file(NULL, path, &out) < 0);
    assert_int_equal(remove(path), 0);
    assert_int_equal(tplvm_runtime_load_file(NULL, path, &out), TPLVM_ERR_IO);
    assert_int_equal(tplvm_runtime_save_file(rt2, "/nonexistent-tplvm-dir/rt.bin"), TPLVM_ERR_IO);
    assert_int_equal(tplvm_runtime_load_file(NULL, "/nonexistent-tplvm-dir/rt.bin", &out),
                     TPLVM_ERR_IO);
    assert_int_equal(tplvm_runtime_save_file(NULL, path), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_runtime_save_file(rt2, NULL), TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_runtime_load_file(NULL, NULL, &out), TPLVM_ERR_NULL_ARGUMENT);
    assert_true(out == SENTINEL_RT);
  }
  printf("  save -> load -> save: %lu bytes, identical; steps of the loaded runtimes"
         " bit-identical (%d points, a 300-step trajectory); file wrappers via %s\n",
         (unsigned long)F->size, n, path);
  tplvm_runtime_destroy(rt2);
  tplvm_runtime_destroy(rt3);
  free(b2);
  free(copy);
  free(pts);
}

/* ---- 4. version 1, sections, damaged and foreign data ------------------------------- */

/* Loads n bytes at blk, which must end where its allocation ends (ASan then sees any read
   past the end); asserts failure, *out untouched and nothing leaked; returns the code
   (TPLVM_OK, after a printed error, if it loaded). */
static tplvm_result load_at(const unsigned char *blk, size_t n) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_runtime *out = SENTINEL_RT;
  tplvm_result r = tplvm_runtime_load(&ctx, blk, n, &out);
  if (r >= 0) {
    if (r == TPLVM_OK && out != SENTINEL_RT) tplvm_runtime_destroy(out);
    print_error("a damaged buffer of %lu bytes loaded with %d\n", (unsigned long)n, (int)r);
    return TPLVM_OK;
  }
  assert_true(out == SENTINEL_RT);
  assert_int_equal(al.live, 0);
  return r;
}
/* The same on an exactly-sized copy of p[0..n). */
static tplvm_result load_bad(const unsigned char *p, size_t n) {
  unsigned char *blk = balloc(n);
  tplvm_result r;
  if (n) memcpy(blk, p, n);
  r = load_at(blk, n);
  free(blk);
  return r;
}
/* Loads an exactly-sized copy of p[0..n) that must load; the caller destroys the result. */
static tplvm_runtime *load_good(const unsigned char *p, size_t n) {
  unsigned char *blk = balloc(n);
  tplvm_runtime *rt = NULL;
  memcpy(blk, p, n);
  assert_int_equal(tplvm_runtime_load(NULL, blk, n, &rt), TPLVM_OK);
  free(blk);
  assert_non_null(rt);
  return rt;
}

/* A file assembled here from sections: magic, version, the pieces, the checksum. */
typedef struct piece {
  const char *tag;              /* four letters; NULL: the body bytes alone, no header */
  const unsigned char *body;
  size_t len;
  unsigned long long declared;  /* the length field written; 0: len */
} piece;
static piece sec_piece(const unsigned char *b, const rt_layout *L, int s) {
  piece p;
  assert_true(L->has[s]);
  p.tag = SEC_TAG[s];
  p.body = b + L->body[s];
  p.len = L->len[s];
  p.declared = 0;
  return p;
}
static piece raw_piece(const char *tag, const unsigned char *body, size_t len) {
  piece p;
  p.tag = tag;
  p.body = body;
  p.len = len;
  p.declared = 0;
  return p;
}
static unsigned char *build_file(unsigned version, const piece *p, int n, size_t *size) {
  size_t total = 20, at = 12;
  int i;
  unsigned char *b;
  for (i = 0; i < n; ++i) total += (p[i].tag ? 12 : 0) + p[i].len;
  b = balloc(total);
  memcpy(b, "TPLVMRT\0", 8);
  test_wr32(b + 8, version);
  for (i = 0; i < n; ++i) {
    if (p[i].tag) {
      memcpy(b + at, p[i].tag, 4);
      test_wr64(b + at + 4, p[i].declared ? p[i].declared : (unsigned long long)p[i].len);
      at += 12;
    }
    if (p[i].len) memcpy(b + at, p[i].body, p[i].len);
    at += p[i].len;
  }
  assert_true(at + 8 == total);
  test_reseal(b, total);
  *size = total;
  return b;
}
/* The version-1 file of a runtime: its CORE body between the header and the checksum. */
static unsigned char *version1_file(const unsigned char *b, const rt_layout *L, size_t *size) {
  piece core = sec_piece(b, L, S_CORE);
  core.tag = NULL;
  return build_file(1, &core, 1, size);
}

/* Which of the optional sections a runtime loaded from a partial file must still have. */
enum { W_STRT = 1, W_META = 2, W_FEAT = 4, W_SKEL = 8, W_ALL = 15 };

/* rt, loaded from a file with only some of ref's sections, against ref: the same CORE (its
   saved bytes, and bit-identical steps at pts), and each other section either as in ref
   (asked for in want) or empty: no start states beyond zero means, no frame time or names,
   no feature mapping, no skeleton. */
static void check_taken(const tplvm_runtime *rt, const tplvm_runtime *ref, int want,
                        const double *pts, int npts) {
  unsigned char *b, *rb;
  size_t size, rsize;
  rt_layout L, RL;
  tplvm_runtime_info info;
  int a, k;
  b = test_runtime_saved(rt, &size);
  rb = test_runtime_saved(ref, &rsize);
  parse(b, size, &L);
  parse(rb, rsize, &RL);
  assert_int_equal(L.len[S_CORE], RL.len[S_CORE]);
  assert_memory_equal(b + L.body[S_CORE], rb + RL.body[S_CORE], L.len[S_CORE]);
  assert_int_equal(tplvm_runtime_query(rt, &info), TPLVM_OK);
  if (want & W_STRT) {
    assert_int_equal(L.len[S_STRT], RL.len[S_STRT]);
    assert_memory_equal(b + L.body[S_STRT], rb + RL.body[S_STRT], L.len[S_STRT]);
  } else {
    double *x0 = dalloc(L.q);
    assert_int_equal(info.n_sequences, 0);
    for (a = 0; a < (int)L.na; ++a) {
      assert_int_equal(tplvm_runtime_start_state(rt, a, -1, x0), TPLVM_OK);
      assert_true(all_equal(x0, L.q, 0.0));
      assert_int_equal(tplvm_runtime_start_state(rt, a, 0, x0), TPLVM_ERR_INVALID_SEQUENCE);
    }
    free(x0);
  }
  if (want & W_META) {
    assert_int_equal(L.len[S_META], RL.len[S_META]);
    assert_memory_equal(b + L.body[S_META], rb + RL.body[S_META], L.len[S_META]);
  } else {
    assert_true(info.frame_time == 0.0);
    for (a = 0; a < (int)L.na; ++a) assert_string_equal(tplvm_runtime_activity_name(rt, a), "");
  }
  for (k = S_FEAT; k <= S_SKEL; ++k) {
    int w = (want & (k == S_FEAT ? W_FEAT : W_SKEL)) && RL.has[k];
    assert_int_equal(L.has[k], w);
    if (w) {
      assert_int_equal(L.len[k], RL.len[k]);
      assert_memory_equal(b + L.body[k], rb + RL.body[k], L.len[k]);
    }
  }
  assert_int_equal(info.has_features, L.has[S_FEAT]);
  assert_int_equal(info.has_skeleton, L.has[S_SKEL]);
  if ((want & W_ALL) == W_ALL) { /* everything there: the file ref saves */
    assert_int_equal(size, rsize);
    assert_memory_equal(b, rb, size);
  }
  same_steps(rt, ref, pts, npts);
  free(L.kind);
  free(RL.kind);
  free(b);
  free(rb);
}

/* A file whose CORE is sound but whose later sections are missing or out of the writer's
   order. The header makes only CORE required (and first among the sections it knows); beyond
   that the loader may refuse such a file (CORRUPT) or take it, and taken it must be ref in
   everything the file has and empty in what it lacks (check_taken). Returns 1 when taken. */
static int lenient(const unsigned char *p, size_t size, const tplvm_runtime *ref, int want,
                   const double *pts, int npts, const char *what) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_runtime *rt = SENTINEL_RT;
  unsigned char *blk = balloc(size);
  tplvm_result r;
  memcpy(blk, p, size);
  r = tplvm_runtime_load(&ctx, blk, size, &rt);
  free(blk);
  if (r == TPLVM_ERR_CORRUPT) {
    assert_true(rt == SENTINEL_RT);
    assert_int_equal(al.live, 0);
    return 0;
  }
  if (r != TPLVM_OK) fail_msg("%s: %s", what, tplvm_result_string(r));
  check_taken(rt, ref, want, pts, npts);
  tplvm_runtime_destroy(rt);
  assert_int_equal(al.live, 0);
  return 1;
}

static void test_version1(void **state) {
  const fixture *F = fitted();
  const rt_layout *L = &F->lay;
  unsigned char *v1, *b2;
  size_t size, s2;
  rt_layout L1, L2;
  tplvm_runtime *rt1, *rt2 = SENTINEL_RT;
  tplvm_runtime_info info;
  tplvm_runtime_state *sa, *sb;
  void *ma, *mb;
  double *pts, x0[Q], xa[Q], xb[Q], wa[NACT], wb[NACT], pa[D], pb[D];
  int n, a, i;
  tplvm_result r;
  (void)state;
  n = test_points(F, &pts);
  /* the CORE body of the fixture's file, as version 1 wrote it */
  v1 = version1_file(F->buf, L, &size);
  assert_int_equal(size, 12 + L->len[S_CORE] + 8);
  parse(v1, size, &L1);
  assert_true(L1.n == L->n && L1.d == L->d && L1.q == L->q && L1.na == L->na);
  assert_int_equal(L1.mean, L->mean - 12); /* the same body, 12 bytes earlier */
  rt1 = load_good(v1, size);
  assert_int_equal(tplvm_runtime_query(rt1, &info), TPLVM_OK);
  assert_true(info.n == F->n && info.d == D && info.q == Q && info.n_activities == NACT);
  assert_true(info.n_sequences == 0 && !info.has_features && !info.has_skeleton &&
              info.frame_time == 0.0);
  assert_int_equal(info.state_bytes, tplvm_runtime_state_size(F->rt));
  /* no start states in version 1: the activity means are zero, there are no sequences */
  for (a = 0; a < NACT; ++a) {
    fill(x0, Q, -2.0);
    assert_int_equal(tplvm_runtime_start_state(rt1, a, -1, x0), TPLVM_OK);
    assert_true(all_equal(x0, Q, 0.0));
    assert_int_equal(tplvm_runtime_start_state(rt1, a, 0, x0), TPLVM_ERR_INVALID_SEQUENCE);
    assert_string_equal(tplvm_runtime_activity_name(rt1, a), "");
  }
  /* it steps like the version-2 file, bit for bit */
  same_steps(F->rt, rt1, pts, n);
  same_trajectory(F->rt, rt1, F->x + F->start[1] * Q);
  sa = state_new(F->rt, &ma);
  sb = state_new(rt1, &mb);
  assert_int_equal(tplvm_runtime_state_frame(rt1, sb, xb, NULL, NULL, NULL, NULL), TPLVM_OK);
  assert_true(all_equal(xb, Q, 0.0)); /* a new state starts at activity 0's (zero) mean */
  assert_int_equal(tplvm_runtime_state_start(F->rt, sa, F->x + F->start[2] * Q, NULL), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_start(rt1, sb, F->x + F->start[2] * Q, NULL), TPLVM_OK);
  for (i = 0; i < 100; ++i) {
    assert_int_equal(tplvm_runtime_advance(F->rt, sa), TPLVM_OK);
    assert_int_equal(tplvm_runtime_advance(rt1, sb), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_frame(F->rt, sa, xa, wa, pa, NULL, NULL), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_frame(rt1, sb, xb, wb, pb, NULL, NULL), TPLVM_OK);
    assert_memory_equal(xa, xb, sizeof xa);
    assert_memory_equal(wa, wb, sizeof wa);
    assert_memory_equal(pa, pb, sizeof pa);
  }
  free(ma);
  free(mb);
  /* a damaged version-1 file: the checksum, and behind it the body's own checks */
  v1[L1.alpha + 3] ^= 0x20;
  assert_int_equal(load_bad(v1, size), TPLVM_ERR_CHECKSUM);
  v1[L1.alpha + 3] ^= 0x20;
  test_wr32(v1 + 12, 1);
  test_reseal(v1, size);
  assert_int_equal(load_bad(v1, size), TPLVM_ERR_CORRUPT); /* n = 1 */
  test_wr32(v1 + 12, L->n);
  test_reseal(v1, size);
  {
    unsigned char *big = balloc(size + 1);
    memcpy(big, v1, size - 8);
    big[size - 8] = 0;
    test_reseal(big, size + 1);
    assert_int_equal(load_bad(big, size + 1), TPLVM_ERR_CORRUPT); /* a byte after the body */
    free(big);
  }
  /* saved again, it is a version-2 file with the same CORE body, no start states and no
     metadata, which must load back to the same runtime */
  b2 = test_runtime_saved(rt1, &s2);
  parse(b2, s2, &L2);
  assert_int_equal(L2.len[S_CORE], L1.len[S_CORE]);
  assert_memory_equal(b2 + L2.body[S_CORE], v1 + 12, L1.len[S_CORE]);
  assert_int_equal(L2.n_seq, 0);
  for (i = 0; i < NACT * Q; ++i) assert_true(test_rd64(b2 + L2.amean + 8 * (size_t)i) == 0);
  assert_true(test_rd64(b2 + L2.ftime) == 0);
  printf("  version 1 (%lu bytes, the CORE body of the %lu-byte file): loads, no start states,"
         " steps and 100 advances bit-identical to version 2; saved again: %lu bytes\n",
         (unsigned long)size, (unsigned long)F->size, (unsigned long)s2);
  r = tplvm_runtime_load(NULL, b2, s2, &rt2);
  if (r == TPLVM_OK) {
    check_taken(rt2, rt1, W_ALL, pts, n);
    tplvm_runtime_destroy(rt2);
  }
  tplvm_runtime_destroy(rt1);
  free(L1.kind);
  free(L2.kind);
  free(v1);
  free(b2);
  free(pts);
  if (r != TPLVM_OK)
    fail_msg("a runtime loaded from version 1 saves a file that does not load: %s (its STRT"
             " section has 0 sequences)", tplvm_result_string(r));
}

static void test_sections(void **state) {
  static const unsigned char junk[37] = "an unknown section: skipped by v2...";
  const fixture *F = fitted();
  const rt_layout *L = &F->lay;
  piece core = sec_piece(F->buf, L, S_CORE), strt = sec_piece(F->buf, L, S_STRT),
        meta = sec_piece(F->buf, L, S_META), xtra = raw_piece("XTRA", junk, sizeof junk),
        empty = raw_piece("ZERO", junk, 0), p[8];
  unsigned char *b, *pad;
  size_t size;
  double *pts;
  int taken[6], i;
  (void)state;
  test_points(F, &pts);
  /* the pieces of the fixture's file assemble to the file */
  p[0] = core; p[1] = strt; p[2] = meta;
  b = build_file(2, p, 3, &size);
  assert_int_equal(size, F->size);
  assert_memory_equal(b, F->buf, size);
  free(b);
  /* unknown sections are skipped wherever they are (after the header too: only the known
     ones are ordered), with or without a body */
  {
    static const int where[][8] = {{9, 0, 1, 2, -1}, {0, 9, 1, 2, -1}, {0, 1, 9, 2, -1},
                                   {0, 1, 2, 9, -1}, {0, 10, 1, 9, 2, 10, 9, -1}};
    for (i = 0; i < 5; ++i) {
      int k, m = 0;
      tplvm_runtime *rt;
      unsigned char *b2;
      size_t s2;
      for (k = 0; where[i][k] >= 0; ++k)
        p[m++] = where[i][k] == 9 ? xtra : where[i][k] == 10 ? empty
                 : where[i][k] == 0 ? core : where[i][k] == 1 ? strt : meta;
      b = build_file(2, p, m, &size);
      rt = load_good(b, size);
      b2 = test_runtime_saved(rt, &s2); /* unknown sections are not kept */
      assert_int_equal(s2, F->size);
      assert_memory_equal(b2, F->buf, s2);
      same_steps(rt, F->rt, pts, 20);
      tplvm_runtime_destroy(rt);
      free(b2);
      free(b);
    }
  }
  /* a known section twice, or before CORE, or no CORE: corrupt */
#define SECTIONS(want, ...)                                                  \
  do {                                                                       \
    const piece list_[] = {__VA_ARGS__};                                     \
    b = build_file(2, list_, (int)(sizeof list_ / sizeof list_[0]), &size);  \
    assert_int_equal(load_bad(b, size), (want));                             \
    free(b);                                                                 \
  } while (0)
  SECTIONS(TPLVM_ERR_CORRUPT, core, core, strt, meta);
  SECTIONS(TPLVM_ERR_CORRUPT, core, strt, strt, meta);
  SECTIONS(TPLVM_ERR_CORRUPT, core, strt, meta, meta);
  SECTIONS(TPLVM_ERR_CORRUPT, core, strt, meta, core);
  SECTIONS(TPLVM_ERR_CORRUPT, strt, core, meta);
  SECTIONS(TPLVM_ERR_CORRUPT, meta, core, strt);
  SECTIONS(TPLVM_ERR_CORRUPT, xtra, strt, core, meta);
  SECTIONS(TPLVM_ERR_CORRUPT, strt, meta);
  SECTIONS(TPLVM_ERR_CORRUPT, xtra);
  SECTIONS(TPLVM_ERR_CORRUPT, empty, xtra, strt);
  b = build_file(2, p, 0, &size); /* header and checksum alone */
  assert_int_equal(size, 20);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_CORRUPT);
  free(b);
  /* a section's length past the end of the file: truncated */
  p[0] = core; p[1] = strt; p[2] = meta;
  p[2].declared = meta.len + 1;
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
  free(b);
  p[2] = meta;
  p[0].declared = core.len + strt.len + meta.len + 25; /* CORE over everything after it, +1 */
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
  free(b);
  {
    static const unsigned long long huge[] = {1ull << 32, 1ull << 62, ~0ull, ~0ull - 11};
    for (i = 0; i < 4; ++i) {
      p[0] = core;
      p[0].declared = huge[i];
      b = build_file(2, p, 3, &size);
      assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
      free(b);
      p[0] = core;
      p[3] = xtra;
      p[3].declared = huge[i];
      b = build_file(2, p, 4, &size);
      assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
      free(b);
    }
  }
  /* a section header cut short before the checksum: truncated */
  for (i = 1; i < 12; ++i) {
    unsigned char hdr[12];
    memcpy(hdr, "XTRA", 4);
    test_wr64(hdr + 4, 0);
    p[3] = raw_piece(NULL, hdr, (size_t)i);
    b = build_file(2, p, 4, &size);
    assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
    free(b);
  }
  /* a body with bytes its layout does not use, or missing some: corrupt, truncated */
  pad = balloc(core.len + 8);
  memcpy(pad, core.body, core.len);
  memset(pad + core.len, 0, 8);
  p[0] = raw_piece("CORE", pad, core.len + 8); p[1] = strt; p[2] = meta;
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_CORRUPT);
  free(b);
  p[0].len = core.len - 8;
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
  free(b);
  free(pad);
  pad = balloc(strt.len + meta.len + 1);
  memcpy(pad, strt.body, strt.len);
  pad[strt.len] = 0;
  p[0] = core; p[1] = raw_piece("STRT", pad, strt.len + 1);
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_CORRUPT);
  free(b);
  p[1].len = strt.len - 8;
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
  free(b);
  memcpy(pad, meta.body, meta.len);
  pad[meta.len] = 0;
  p[1] = strt; p[2] = raw_piece("META", pad, meta.len + 1);
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_CORRUPT);
  free(b);
  p[2].len = meta.len - 1;
  b = build_file(2, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_TRUNCATED);
  free(b);
  free(pad);
  /* version 1 takes no sections: the bytes of a version-2 body are not a CORE body */
  p[0] = core; p[1] = strt; p[2] = meta;
  b = build_file(1, p, 3, &size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_CORRUPT);
  free(b);
  /* after CORE, what the writer always adds may be missing or in another order: the loader
     refuses or takes such files (see lenient) */
  p[0] = core; p[1] = meta; p[2] = strt;
  b = build_file(2, p, 3, &size);
  taken[0] = lenient(b, size, F->rt, W_ALL, pts, 20, "META before STRT");
  free(b);
  p[1] = strt; p[2] = meta;
  b = build_file(2, p, 2, &size);
  taken[1] = lenient(b, size, F->rt, W_STRT, pts, 20, "no META");
  free(b);
  p[1] = meta;
  b = build_file(2, p, 2, &size);
  taken[2] = lenient(b, size, F->rt, W_META, pts, 20, "no STRT");
  free(b);
  b = build_file(2, p, 1, &size);
  taken[3] = lenient(b, size, F->rt, 0, pts, 20, "CORE alone");
  free(b);
  p[1] = xtra; p[2] = meta;
  b = build_file(2, p, 3, &size);
  taken[4] = lenient(b, size, F->rt, W_META, pts, 20, "STRT replaced by an unknown section");
  free(b);
  printf("  sections: unknown ones skipped (5 placements, dropped on saving); repeated, before"
         " CORE, or no CORE: corrupt; lengths past the end and cut headers: truncated; unused or"
         " missing body bytes: corrupt, truncated\n  after CORE: META before STRT %s, no META"
         " %s, no STRT %s, CORE alone %s, STRT replaced by an unknown section %s\n",
         taken[0] ? "taken" : "corrupt", taken[1] ? "taken" : "corrupt",
         taken[2] ? "taken" : "corrupt", taken[3] ? "taken" : "corrupt",
         taken[4] ? "taken" : "corrupt");
#undef SECTIONS
  free(pts);
}

/* Which cuts of a file of layout L to try: a cut at len keeps bytes [0, len). Every cut
   except inside the long runs of numbers (arrays, subsets, start points): the loader reads each
   array with one bounds check before its values, so every cut inside one array meets that
   check. There: 24 bytes either side of where each array starts and ends, and every 61st byte
   (61 is prime to 8, so every position inside a double is met). The opaque FEAT and SKEL
   bodies are cut everywhere. */
static unsigned char *cuts_to_try(const rt_layout *L, size_t *n_cuts) {
  unsigned char *want = balloc(L->size + 1);
  size_t i, j, run0;
  *n_cuts = 0;
  memset(want, 1, L->size + 1);
  for (i = 0; i < L->size; i = j) { /* [i, j): one run of bytes of one kind */
    int k = L->kind[i];
    for (j = i + 1; j < L->size && L->kind[j] == k; ++j) {}
    if (k != B_ARRAY && k != B_SUBF && k != B_START) continue;
    for (run0 = i + 1; run0 < j; ++run0) /* cuts strictly inside the run */
      want[run0] = (unsigned char)(run0 - i < 24 || j - run0 < 24 || run0 % 61 == 0);
  }
  { /* the arrays' own starts inside the runs */
    size_t at[8 + 3 * MAXA], a;
    int m = 0;
    at[m++] = L->scale; at[m++] = L->x; at[m++] = L->alpha; at[m++] = L->dxt; at[m++] = L->da;
    at[m++] = L->amean;
    for (a = 0; a < L->na; ++a) at[m++] = L->subl[a];
    for (a = 0; a < (size_t)m; ++a)
      for (i = at[a] >= 24 ? at[a] - 24 : 0; i < at[a] + 24 && i <= L->size; ++i) want[i] = 1;
  }
  for (i = 0; i <= L->size; ++i) *n_cuts += want[i];
  return want;
}

/* Truncations of b (size bytes, of layout L): as cut, and resealed (the prefix before the
   checksum, with the checksum of its bytes appended) so that the loader's own checks behind
   the checksum see the cut. counts: [0] loaded, [1] truncated, [2] checksum, [3] other, for the
   cuts as made; [4] resealed cuts taken at section ends; [5] cuts tried. */
static void truncations(const unsigned char *b, size_t size, const rt_layout *L,
                        const tplvm_runtime *ref, const double *pts, int npts, unsigned long *counts) {
  unsigned char *blk = balloc(size);
  unsigned long long h;
  size_t len, n_cuts;
  unsigned char *try_cut = cuts_to_try(L, &n_cuts);
  int k;
  for (k = 0; k < 5; ++k) counts[k] = 0;
  counts[5] = (unsigned long)n_cuts;
  for (len = 0; len < size; ++len) { /* the prefix placed at the end of one exact block */
    unsigned char *at = blk + (size - len);
    tplvm_result r;
    if (!try_cut[len]) continue;
    memcpy(at, b, len);
    r = load_at(at, len);
    if (r >= 0) counts[0]++;
    else if (r == TPLVM_ERR_TRUNCATED) counts[1]++;
    else if (r == TPLVM_ERR_CHECKSUM) counts[2]++;
    else counts[3]++;
    /* header incomplete: truncated; after it the checksum is taken from the prefix's last 8
       bytes and checked first, or the sections are walked first and found cut */
    if (len < 20) assert_int_equal(r, TPLVM_ERR_TRUNCATED);
    else if (r != TPLVM_ERR_TRUNCATED && r != TPLVM_ERR_CHECKSUM)
      fail_msg("truncation to %lu bytes: %s", (unsigned long)len, tplvm_result_string(r));
  }
  h = fnv1a(b, 12);
  for (len = 12; len <= size - 8; h = fnv1a_more(h, b + len, 1), ++len) {
    unsigned char *at = blk + (size - len - 8);
    int end = -1, want = 0;
    tplvm_result r;
    if (!try_cut[len]) continue;
    memcpy(at, b, len);
    test_wr64(at + len, h);
    if (L->version == 2)
      for (k = 0; k < S_COUNT; ++k) {
        if (L->has[k] && L->body[k] + L->len[k] <= len)
          want |= k == S_STRT ? W_STRT : k == S_META ? W_META : k == S_FEAT ? W_FEAT : k == S_SKEL ? W_SKEL : 0;
        if (L->has[k] && L->body[k] + L->len[k] == len) end = k;
      }
    if (len == size - 8) { /* the whole file (version 1: no start states) */
      tplvm_runtime *rt = load_good(at, len + 8);
      check_taken(rt, ref, L->version == 2 ? W_ALL : W_ALL & ~W_STRT, pts, npts);
      tplvm_runtime_destroy(rt);
    } else if (end >= 0) { /* a file of whole sections, the last ones missing */
      int took = lenient(at, len + 8, ref, want, pts, npts, "a cut after a section");
      /* with STRT and META there, it is the file of a runtime without mapping or skeleton */
      if (!took && (want & (W_STRT | W_META)) == (W_STRT | W_META))
        fail_msg("the file cut after %s does not load", SEC_TAG[end]);
      counts[4] += (unsigned long)took;
    } else {
      r = load_at(at, len + 8);
      /* no section at all (version 2) is a file without CORE; any other cut is inside a
         section's header or body, and for version 1 inside the CORE body */
      if (r != (L->version == 2 && len == 12 ? TPLVM_ERR_CORRUPT : TPLVM_ERR_TRUNCATED))
        fail_msg("resealed truncation to %lu + 8 bytes: %s", (unsigned long)len,
                 tplvm_result_string(r));
    }
  }
  free(try_cut);
  free(blk);
}

static void test_truncation(void **state) {
  const fixture *F = fitted();
  unsigned long c2[6], c1[6];
  unsigned char *v1;
  size_t s1;
  rt_layout L1;
  double *pts;
  (void)state;
  test_points(F, &pts);
  truncations(F->buf, F->size, &F->lay, F->rt, pts, 5, c2);
  v1 = version1_file(F->buf, &F->lay, &s1);
  parse(v1, s1, &L1);
  truncations(v1, s1, &L1, F->rt, pts, 5, c1);
  printf("  %lu truncations of 0..%lu bytes as cut: %lu loaded (must be 0), %lu truncated, %lu"
         " checksum mismatches; resealed: truncated inside each section, no CORE corrupt, cuts"
         " at the 2 inner section ends %s\n  version 1 (%lu bytes, %lu cuts): %lu loaded, %lu"
         " truncated, %lu checksum as cut; every resealed cut truncated\n", c2[5],
         (unsigned long)F->size - 1, c2[0], c2[1], c2[2],
         c2[4] == 2 ? "taken (as files without the sections after)" : c2[4] ? "partly taken"
                                                                          : "corrupt",
         (unsigned long)s1, c1[5], c1[0], c1[1], c1[2]);
  assert_int_equal(c2[0], 0);
  assert_int_equal(c1[0], 0);
  assert_int_equal(c2[3] + c1[3], 0);
  free(L1.kind);
  free(v1);
  free(pts);
}

static const char *kind_name(int k) {
  static const char *names[B_KINDS] = {"?", "magic", "version", "section tag", "section length",
                                       "sizes", "differences flag", "kernel structure",
                                       "kernel parameter", "offsets", "array", "subset size",
                                       "subset value", "sequence count", "sequence activity",
                                       "start point", "frame time", "name length", "name",
                                       "features", "skeleton", "checksum"};
  return k >= 0 && k < B_KINDS ? names[k] : "?";
}
/* Bytes whose every value is legal in some file: numbers, names, the opaque sections. */
static int value_kind(int k) {
  return k == B_KPARAM || k == B_ARRAY || k == B_SUBF || k == B_START || k == B_FTIME ||
         k == B_NAME || k == B_FEAT || k == B_SKEL;
}

/* Single-byte flips of a saved file, as made: each one must fail. FNV-1a's step
   h -> (h ^ byte) * prime is one-to-one in the byte for a given h and in h for a given byte
   (the prime is odd), so changing any one byte before the checksum always changes the
   checksum, and changing one of its bytes changes the value stored: no byte is inert. The
   header is read first, so magic and version flips give their own codes (a version flipped
   to 1 is read as version 1 and then fails the checksum). codes[-r] counts the results. */
static void flip_check(const unsigned char *b, size_t size, const rt_layout *L, size_t at,
                       unsigned char x, unsigned char *work, int *codes) {
  tplvm_result res;
  int k = L->kind[at];
  work[at] ^= x;
  res = load_at(work, size);
  work[at] ^= x;
  codes[-res]++;
  if (res >= 0) fail_msg("flip at %lu (%s) by 0x%02x loaded", (unsigned long)at, kind_name(k), x);
  if (k == B_MAGIC && res != TPLVM_ERR_BAD_MAGIC) fail_msg("magic flip gave %d", (int)res);
  if (k == B_VERSION) {
    unsigned v = test_rd32(b + 8) ^ ((unsigned)x << (8 * (at - 8)));
    if (res != (v == 1 ? TPLVM_ERR_CHECKSUM : TPLVM_ERR_BAD_VERSION))
      fail_msg("version flip to %u gave %s", v, tplvm_result_string(res));
  }
  if (k == B_CHECKSUM && res != TPLVM_ERR_CHECKSUM) fail_msg("checksum flip gave %d", (int)res);
  if (value_kind(k) && res != TPLVM_ERR_CHECKSUM && res != TPLVM_ERR_CORRUPT)
    fail_msg("flip at %lu (%s) gave %s", (unsigned long)at, kind_name(k), tplvm_result_string(res));
  if (res != TPLVM_ERR_CHECKSUM && res != TPLVM_ERR_CORRUPT && res != TPLVM_ERR_TRUNCATED &&
      res != TPLVM_ERR_BAD_MAGIC && res != TPLVM_ERR_BAD_VERSION)
    fail_msg("flip at %lu (%s) gave %s", (unsigned long)at, kind_name(k), tplvm_result_string(res));
}

/* A resealed flip: the checksum is right, so what the loader says comes from its own checks.
   Returns the code; a file that loads must be one the writer could have made - it saves back
   to exactly its bytes, and a character steps on it to finite frames or TPLVM_ERR_NOT_FINITE
   - except for a flipped tag of an optional section, which then is an unknown one and is
   skipped (lenient). */
static tplvm_result resealed_flip(unsigned char *work, size_t size, const rt_layout *L,
                                  size_t at, unsigned char x, const tplvm_runtime *ref,
                                  const double *pts) {
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_runtime *rt = SENTINEL_RT;
  tplvm_result r;
  int k;
  work[at] ^= x;
  test_reseal(work, size);
  if (L->kind[at] == B_TAG) {
    for (k = 0; k < S_COUNT && !(L->has[k] && at >= L->sec[k] && at < L->sec[k] + 4); ++k) {}
    assert_true(k < S_COUNT);
    if (k == S_CORE || (k == S_FEAT && L->has[S_SKEL])) { /* no CORE; skeleton alone */
      r = load_at(work, size);
      if (r != TPLVM_ERR_CORRUPT)
        fail_msg("%s tag flipped at %lu: %s", SEC_TAG[k], (unsigned long)at, tplvm_result_string(r));
    } else {
      int want = W_ALL & ~(k == S_STRT ? W_STRT : k == S_META ? W_META : k == S_FEAT ? W_FEAT : W_SKEL);
      r = lenient(work, size, ref, want, pts, 5, "an optional section's tag flipped") ? TPLVM_OK
                                                                                        : TPLVM_ERR_CORRUPT;
    }
  } else {
    r = tplvm_runtime_load(&ctx, work, size, &rt);
    if (r == TPLVM_OK) {
      size_t s2;
      unsigned char *b2 = test_runtime_saved(rt, &s2);
      void *mem;
      tplvm_runtime_state *st = state_new(rt, &mem);
      int i, q, d, m;
      tplvm_runtime_dims(rt, &q, &d, &m);
      if (s2 != size || memcmp(b2, work, size))
        fail_msg("resealed flip at %lu (%s) by 0x%02x loaded, but saves other bytes",
                 (unsigned long)at, kind_name(L->kind[at]), x);
      for (i = 0; i < 3; ++i) {
        double xs[TPLVM_MAX_LATENT];
        tplvm_result ra = tplvm_runtime_advance(rt, st);
        assert_true(ra == TPLVM_OK || ra == TPLVM_ERR_NOT_FINITE);
        assert_int_equal(tplvm_runtime_state_frame(rt, st, xs, NULL, NULL, NULL, NULL), TPLVM_OK);
        assert_true(all_finite(xs, (size_t)q));
      }
      free(mem);
      free(b2);
      tplvm_runtime_destroy(rt);
    } else {
      assert_true(r < 0 && rt == SENTINEL_RT);
    }
    assert_int_equal(al.live, 0);
  }
  work[at] ^= x;
  test_reseal(work, size);
  return r;
}

/* Flips of b: nrand random ones, then two of every structural byte, as made; then two of every
   structural byte resealed. accepted[k] counts resealed flips of bytes of kind k that loaded. */
static void flips(const unsigned char *b, size_t size, const rt_layout *L, int nrand,
                  unsigned long long seed, const tplvm_runtime *ref, const double *pts,
                  int *accepted, int *codes, int *kinds_seen, size_t *structural) {
  unsigned char *work = balloc(size);
  test_rng r;
  size_t at;
  int i;
  r.s = seed;
  memcpy(work, b, size);
  for (i = 0; i < nrand; ++i) {
    unsigned char x = 0;
    at = (size_t)(test_uniform(&r) * size);
    while (!x) x = (unsigned char)(test_uniform(&r) * 256);
    kinds_seen[L->kind[at]]++;
    flip_check(b, size, L, at, x, work, codes);
  }
  *structural = 0;
  for (at = 0; at < size; ++at) {
    int k = L->kind[at];
    if (value_kind(k)) continue;
    ++*structural;
    flip_check(b, size, L, at, 0x80, work, codes);
    flip_check(b, size, L, at, 0x01, work, codes);
  }
  for (at = 12; at < size - 8; ++at) {
    int k = L->kind[at], f;
    if (value_kind(k)) continue;
    for (f = 0; f < 2; ++f)
      if (resealed_flip(work, size, L, at, f ? 0x01 : 0x80, ref, pts) == TPLVM_OK) accepted[k]++;
  }
  assert_memory_equal(work, b, size);
  free(work);
}

static void test_flips(void **state) {
  const fixture *F = fitted();
  const rt_layout *L = &F->lay;
  unsigned char *b = balloc(F->size);
  int nrand = 2000, kinds_seen[B_KINDS] = {0}, codes[64] = {0}, accepted[B_KINDS] = {0}, k;
  size_t at, structural = 0;
  double *pts;
  (void)state;
  test_points(F, &pts);
  flips(F->buf, F->size, L, nrand, 0xf11bull, F->rt, pts, accepted, codes, kinds_seen, &structural);
  /* every byte of the first array record (the mean) and of the activity means: checksum */
  memcpy(b, F->buf, F->size);
  for (at = L->mean; at < L->mean + 8 * D; ++at) {
    b[at] ^= 0x10;
    assert_int_equal(load_at(b, F->size), TPLVM_ERR_CHECKSUM);
    b[at] ^= 0x10;
  }
  for (at = L->amean; at < L->amean + 8 * NACT * Q; ++at) {
    b[at] ^= 0x04;
    assert_int_equal(load_at(b, F->size), TPLVM_ERR_CHECKSUM);
    b[at] ^= 0x04;
  }
  printf("  %d random byte flips (over %d array, %d subset, %d kernel-parameter, %d start-state,"
         " %d other bytes) and 2 flips of each of %lu structural bytes: all rejected; codes:"
         " checksum %d, corrupt %d, truncated %d, bad magic %d, bad version %d\n", nrand,
         kinds_seen[B_ARRAY], kinds_seen[B_SUBF], kinds_seen[B_KPARAM], kinds_seen[B_START],
         nrand - kinds_seen[B_ARRAY] - kinds_seen[B_SUBF] - kinds_seen[B_KPARAM] - kinds_seen[B_START],
         (unsigned long)structural, codes[-TPLVM_ERR_CHECKSUM], codes[-TPLVM_ERR_CORRUPT],
         codes[-TPLVM_ERR_TRUNCATED], codes[-TPLVM_ERR_BAD_MAGIC], codes[-TPLVM_ERR_BAD_VERSION]);
  printf("  resealed flips of the structural bytes that loaded:");
  for (k = 0; k < B_KINDS; ++k)
    if (accepted[k]) printf(" %s %d", kind_name(k), accepted[k]);
  printf(" (each one a file the writer could make, or an optional section skipped)\n");
  /* no size, offset, count, length or header field may change and still load */
  for (k = 0; k < B_KINDS; ++k)
    if (k != B_FLAG && k != B_SACT && k != B_KSTRUCT && k != B_TAG && accepted[k])
      fail_msg("%d resealed flips of %s bytes loaded", accepted[k], kind_name(k));
  free(b);
  free(pts);
}

/* A crafted change with the checksum recomputed: the loader's own validation must catch it. */
static void expect_crafted(const unsigned char *b, size_t size, tplvm_result want,
                           const char *what, int line) {
  tplvm_result r = load_at(b, size);
  if (r != want) {
    print_error("%s: load gave %d (%s), expected %d (%s)\n", what, (int)r,
                tplvm_result_string(r), (int)want, tplvm_result_string(want));
    _fail(__FILE__, line);
  }
}
#define CRAFT(stmt, want, what)                                 \
  do {                                                          \
    memcpy(b, F->buf, F->size);                                 \
    stmt;                                                       \
    test_reseal(b, F->size);                                         \
    expect_crafted(b, F->size, (want), (what), __LINE__);       \
  } while (0)

/* META of the fixture's sizes with a frame time and names (lengths as given). */
static unsigned char *meta_body(double ft, const char *const *names, const unsigned *lens,
                                size_t *len) {
  size_t at = 8;
  unsigned char *p;
  int a;
  *len = 8;
  for (a = 0; a < NACT; ++a) *len += 4 + lens[a];
  p = balloc(*len);
  wrf(p, ft);
  for (a = 0; a < NACT; ++a) {
    test_wr32(p + at, lens[a]);
    memcpy(p + at + 4, names[a], lens[a]);
    at += 4 + lens[a];
  }
  return p;
}

static void test_crafted(void **state) {
  const fixture *F = fitted();
  const rt_layout *L = &F->lay;
  unsigned char *b = balloc(F->size);
  size_t k0 = L->kern[1], c = L->body[S_CORE]; /* the walk's dynamics kernel record; CORE */
  unsigned nn0 = test_rd32(F->buf + k0), np0 = test_rd32(F->buf + k0 + 4);
  (void)state;
  /* control: a reseal of the unchanged bytes loads */
  memcpy(b, F->buf, F->size);
  test_reseal(b, F->size);
  {
    tplvm_runtime *rt = NULL;
    assert_int_equal(tplvm_runtime_load(NULL, b, F->size, &rt), TPLVM_OK);
    tplvm_runtime_destroy(rt);
  }
  CRAFT(test_wr32(b + 8, 3), TPLVM_ERR_BAD_VERSION, "version 3");
  CRAFT(test_wr32(b + 8, 0), TPLVM_ERR_BAD_VERSION, "version 0");
  CRAFT(test_wr32(b + 8, 0xFFFFFFFFu), TPLVM_ERR_BAD_VERSION, "version 2^32 - 1");
  CRAFT(test_wr32(b + 8, 1), TPLVM_ERR_CORRUPT, "version 1 with a version-2 body");
  CRAFT(wrf(b + L->alpha + 8 * 17, NAN), TPLVM_ERR_CORRUPT, "NaN in K^-1 Y");
  CRAFT(wrf(b + L->mean + 8 * 3, INFINITY), TPLVM_ERR_CORRUPT, "Inf in the mean");
  CRAFT(wrf(b + L->x + 8 * 5, -INFINITY), TPLVM_ERR_CORRUPT, "-Inf in X");
  CRAFT(wrf(b + L->da + 8 * 2, NAN), TPLVM_ERR_CORRUPT, "NaN in K_a^-1 Z_a");
  CRAFT(wrf(b + L->subl[1] + 8 * 4, NAN), TPLVM_ERR_CORRUPT, "NaN in a subset factor");
  CRAFT(wrf(b + L->scale + 8 * 4, 0.0), TPLVM_ERR_CORRUPT, "zero scale");
  CRAFT(wrf(b + L->scale, -1.0), TPLVM_ERR_CORRUPT, "negative scale");
  CRAFT(wrf(b + k0 + 8 + 16 * nn0, NAN), TPLVM_ERR_CORRUPT, "NaN kernel parameter");
  CRAFT(test_wr32(b + k0 + 8, 99), TPLVM_ERR_CORRUPT, "kernel node type 99");
  CRAFT(test_wr32(b + k0 + 8 + 12, np0), TPLVM_ERR_CORRUPT, "kernel parameter index out of range");
  CRAFT(test_wr32(b + k0 + 8 + 16 * (nn0 - 1) + 4, nn0 - 1), TPLVM_ERR_CORRUPT, "kernel root its own child");
  CRAFT(test_wr32(b + c, 1), TPLVM_ERR_CORRUPT, "n = 1");
  CRAFT(test_wr32(b + c + 4, 0), TPLVM_ERR_CORRUPT, "d = 0");
  CRAFT(test_wr32(b + c + 8, 0), TPLVM_ERR_CORRUPT, "q = 0");
  CRAFT(test_wr32(b + c + 8, D + 1), TPLVM_ERR_CORRUPT, "q > d");
  CRAFT(test_wr32(b + c + 8, TPLVM_MAX_LATENT + 1), TPLVM_ERR_CORRUPT, "q > TPLVM_MAX_LATENT");
  CRAFT(test_wr32(b + c + 12, 0), TPLVM_ERR_CORRUPT, "no activity");
  CRAFT(test_wr32(b + c + 12, TPLVM_MAX_ACTIVITIES + 1), TPLVM_ERR_CORRUPT, "too many activities");
  CRAFT(test_wr32(b + c + 16, 2), TPLVM_ERR_CORRUPT, "differences = 2");
  CRAFT(test_wr32(b + L->offsets, 1), TPLVM_ERR_CORRUPT, "first offset 1");
  CRAFT(test_wr32(b + L->offsets + 4, L->act_off[2] + 1), TPLVM_ERR_CORRUPT, "decreasing offsets");
  CRAFT(test_wr32(b + L->offsets + 8, L->n), TPLVM_ERR_CORRUPT, "n pairs of n frames");
  CRAFT(test_wr32(b + L->subn[0], MIXMAX + 1), TPLVM_ERR_CORRUPT, "subset of 65");
  CRAFT(test_wr32(b + L->subn[1], 0), TPLVM_ERR_CORRUPT, "empty subset of an activity with pairs");
  CRAFT(test_wr32(b + L->subn[1], L->act_off[2] - L->act_off[1] + 1), TPLVM_ERR_CORRUPT,
        "subset larger than the activity");
  /* start states */
  CRAFT(test_wr32(b + L->body[S_STRT], 0), TPLVM_ERR_CORRUPT, "0 sequences (with their bytes there)");
  CRAFT(test_wr32(b + L->body[S_STRT], L->n / 2 + 1), TPLVM_ERR_CORRUPT, "more sequences than n / 2");
  CRAFT(test_wr32(b + L->body[S_STRT], 0x80000000u), TPLVM_ERR_CORRUPT, "-2^31 sequences");
  CRAFT(test_wr32(b + L->sact + 4, NACT), TPLVM_ERR_CORRUPT, "a sequence of activity M");
  CRAFT(test_wr32(b + L->sact, 0xFFFFFFFFu), TPLVM_ERR_CORRUPT, "a sequence of activity -1");
  CRAFT(wrf(b + L->sx0 + 8 * 4, NAN), TPLVM_ERR_CORRUPT, "NaN in a start point");
  CRAFT(wrf(b + L->sx0, INFINITY), TPLVM_ERR_CORRUPT, "Inf in a start point");
  CRAFT(wrf(b + L->amean + 8 * (NACT * Q - 1), -INFINITY), TPLVM_ERR_CORRUPT, "-Inf in a mean");
  /* metadata */
  CRAFT(wrf(b + L->ftime, -1.0), TPLVM_ERR_CORRUPT, "frame time -1");
  CRAFT(wrf(b + L->ftime, -0.0 - DBL_MIN), TPLVM_ERR_CORRUPT, "frame time just below 0");
  CRAFT(wrf(b + L->ftime, 3600.5), TPLVM_ERR_CORRUPT, "frame time above an hour");
  CRAFT(wrf(b + L->ftime, NAN), TPLVM_ERR_CORRUPT, "frame time NaN");
  CRAFT(wrf(b + L->ftime, INFINITY), TPLVM_ERR_CORRUPT, "frame time Inf");
  CRAFT(test_wr32(b + L->name[0] - 4, TPLVM_NAME_MAX), TPLVM_ERR_CORRUPT, "name of 32 bytes");
  CRAFT(test_wr32(b + L->name[0] - 4, 0xFFFFFFFFu), TPLVM_ERR_CORRUPT, "name of 2^32 - 1 bytes");
  {
    static const char *const ok_names[NACT] = {"a 31-character activity name...", "run"};
    static const char *const nul_names[NACT] = {"wa\0k", "run"};
    static const char *const long_names[NACT] = {"walk", "a 32-character activity name...."};
    static const unsigned ok_lens[NACT] = {31, 3}, nul_lens[NACT] = {4, 3}, long_lens[NACT] = {4, 32};
    static const double times[3] = {3600.0, 1.0 / 120.0, 0.0};
    piece p[3];
    size_t mlen, size;
    unsigned char *m, *f;
    tplvm_runtime *rt;
    tplvm_runtime_info info;
    int i;
    p[0] = sec_piece(F->buf, L, S_CORE);
    p[1] = sec_piece(F->buf, L, S_STRT);
    for (i = 0; i < 3; ++i) {
      m = meta_body(times[i], ok_names, ok_lens, &mlen);
      p[2] = raw_piece("META", m, mlen);
      f = build_file(2, p, 3, &size);
      rt = load_good(f, size);
      assert_int_equal(tplvm_runtime_query(rt, &info), TPLVM_OK);
      assert_true(info.frame_time == times[i]);
      assert_string_equal(tplvm_runtime_activity_name(rt, 0), ok_names[0]);
      assert_string_equal(tplvm_runtime_activity_name(rt, 1), "run");
      {
        size_t s2;
        unsigned char *b2 = test_runtime_saved(rt, &s2);
        assert_int_equal(s2, size);
        assert_memory_equal(b2, f, size);
        free(b2);
      }
      tplvm_runtime_destroy(rt);
      free(f);
      free(m);
    }
    m = meta_body(0.0, nul_names, nul_lens, &mlen);
    p[2] = raw_piece("META", m, mlen);
    f = build_file(2, p, 3, &size);
    assert_int_equal(load_bad(f, size), TPLVM_ERR_CORRUPT); /* a zero byte inside a name */
    free(f);
    free(m);
    m = meta_body(0.0, long_names, long_lens, &mlen);
    p[2] = raw_piece("META", m, mlen);
    f = build_file(2, p, 3, &size);
    assert_int_equal(load_bad(f, size), TPLVM_ERR_CORRUPT);
    free(f);
    free(m);
  }
  /* a huge size is not trusted: truncated, and nothing allocated */
  {
    test_alloc al;
    tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
    tplvm_runtime *out = SENTINEL_RT;
    memcpy(b, F->buf, F->size);
    test_wr32(b + c, 1u << 24);
    test_reseal(b, F->size);
    assert_int_equal(tplvm_runtime_load(&ctx, b, F->size, &out), TPLVM_ERR_TRUNCATED);
    assert_true(out == SENTINEL_RT);
    assert_int_equal(al.calls, 0);
    memcpy(b, F->buf, F->size);
    test_wr32(b + c + 4, 1u << 20);
    test_reseal(b, F->size);
    assert_int_equal(tplvm_runtime_load(&ctx, b, F->size, &out), TPLVM_ERR_TRUNCATED);
    assert_int_equal(al.calls, 0);
    memcpy(b, F->buf, F->size);
    test_wr32(b + L->body[S_STRT], L->n / 2);
    test_reseal(b, F->size);
    assert_int_equal(tplvm_runtime_load(&ctx, b, F->size, &out), TPLVM_ERR_TRUNCATED);
    assert_int_equal(al.calls, 0);
  }
  printf("  crafted files with a valid checksum: version, non-finite values, scale, kernels,"
         " sizes, offsets, subsets, start states, frame times, names all rejected with their"
         " code; names of 31 bytes and frame times 0, 1/120, 3600 s load and save back\n");
  free(b);
}

static void test_foreign(void **state) {
  const fixture *F = fitted();
  static const char text[] =
      "This is a text file, not a tplvm runtime model. It has several lines,\n"
      "numbers 1 2 3, and the word TPLVMRT in the middle of a line.\n";
  static const size_t extra[] = {1, 7, 8, 9, 64};
  unsigned char *rnd = balloc(F->size), *big = balloc(2 * F->size + 64);
  test_rng r = {0x7e57ull};
  size_t i, lens[] = {1, 3, 7, 8, 9, 100, 0};
  int j;
  (void)state;
  lens[6] = F->size;
  for (i = 0; i < F->size; ++i) rnd[i] = (unsigned char)(test_uniform(&r) * 256);
  if (rnd[0] == 'T') rnd[0] = 'X';
  for (j = 0; j < 7; ++j) assert_int_equal(load_bad(rnd, lens[j]), TPLVM_ERR_BAD_MAGIC);
  assert_int_equal(load_bad((const unsigned char *)text, sizeof text - 1), TPLVM_ERR_BAD_MAGIC);
  assert_int_equal(load_bad((const unsigned char *)text, 5), TPLVM_ERR_BAD_MAGIC);
  /* prefixes of the magic are truncated files; the magic with a wrong last byte is not */
  assert_int_equal(load_bad((const unsigned char *)"TPLVMRT", 7), TPLVM_ERR_TRUNCATED);
  assert_int_equal(load_bad((const unsigned char *)"TPLVMRT\0", 8), TPLVM_ERR_TRUNCATED);
  assert_int_equal(load_bad((const unsigned char *)"TPLVMRTX\2\0\0\0", 12), TPLVM_ERR_BAD_MAGIC);
  assert_int_equal(load_bad((const unsigned char *)"tplvmrt\0\2\0\0\0", 12), TPLVM_ERR_BAD_MAGIC);
  /* another tplvm file (the feature mapping's magic) is not a runtime */
  assert_int_equal(load_bad((const unsigned char *)"TPLVMFT\0\1\0\0\0", 12), TPLVM_ERR_BAD_MAGIC);
  /* trailing bytes, zeros or data, even with a checksum over everything */
  for (j = 0; j < 5; ++j) {
    tplvm_result res;
    memcpy(big, F->buf, F->size);
    memset(big + F->size, 0, extra[j]);
    res = load_bad(big, F->size + extra[j]);
    assert_true(res < 0);
    memcpy(big + F->size, F->buf, extra[j]);
    assert_true(load_bad(big, F->size + extra[j]) < 0);
    test_reseal(big, F->size + extra[j]);
    assert_true(load_bad(big, F->size + extra[j]) < 0);
    if (j == 0) printf("  one trailing byte: %s\n", tplvm_result_string(res));
  }
  memcpy(big, F->buf, F->size);
  memcpy(big + F->size, F->buf, F->size);
  assert_true(load_bad(big, 2 * F->size) < 0);
  printf("  random bytes, a text file, wrong magics: bad magic; magic prefixes: truncated;"
         " trailing bytes and a doubled file: rejected\n");
  free(rnd);
  free(big);
}

/* ---- 5. characters: start states and the stateful path ------------------------------ */

static void test_start_states(void **state) {
  const fixture *F = fitted();
  double x0[Q], mu[Q], worst = 0.0;
  int a, k, s, c;
  (void)state;
  for (a = 0; a < NACT; ++a) {
    /* sequence k of activity a, in file order: the model's first latent point of it */
    for (s = 0, k = 0; s < NSEQ; ++s)
      if (F->act[s] == a) {
        fill(x0, Q, -9.0);
        assert_int_equal(tplvm_runtime_start_state(F->rt, a, k, x0), TPLVM_OK);
        assert_memory_equal(x0, F->x + F->start[s] * Q, sizeof x0);
        ++k;
      }
    assert_int_equal(k, NSEQ / NACT);
    fill(x0, Q, -9.0);
    assert_int_equal(tplvm_runtime_start_state(F->rt, a, k, x0), TPLVM_ERR_INVALID_SEQUENCE);
    assert_int_equal(tplvm_runtime_start_state(F->rt, a, 1000, x0), TPLVM_ERR_INVALID_SEQUENCE);
    assert_true(all_equal(x0, Q, -9.0));
    /* sequence -1: the mean of the activity's frames */
    ref_act_mean(F->x, Q, NSEQ, F->len, F->act, a, mu);
    assert_int_equal(tplvm_runtime_start_state(F->rt, a, -1, x0), TPLVM_OK);
    for (c = 0; c < Q; ++c)
      if (!(fabs(x0[c] - mu[c]) <= worst)) worst = fabs(x0[c] - mu[c]);
  }
  fill(x0, Q, -9.0);
  assert_int_equal(tplvm_runtime_start_state(F->rt, -1, 0, x0), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_runtime_start_state(F->rt, NACT, -1, x0), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_runtime_start_state(F->rt, MAXA, 0, x0), TPLVM_ERR_INVALID_ACTIVITY);
  assert_int_equal(tplvm_runtime_start_state(NULL, 0, 0, x0), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_start_state(F->rt, 0, 0, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_true(all_equal(x0, Q, -9.0));
  printf("  start states: each sequence's first latent point bit for bit; activity means vs"
         " the frames' mean %.2g (latent radius %.3f)\n", worst, F->rmax);
  CHECK_LE(worst, 1e-14 * F->rmax, "activity mean start states");
}

/* The whole frame of a state of the fixture's sizes (no channels: the runtime has no
   mapping). */
typedef struct fx_frame {
  double x[Q], w[NACT], p[D];
  tplvm_root_state root;
} fx_frame;
static void get_frame(const tplvm_runtime *rt, const tplvm_runtime_state *st, fx_frame *f) {
  memset(f, 0, sizeof *f);
  assert_int_equal(tplvm_runtime_state_frame(rt, st, f->x, f->w, f->p, NULL, &f->root), TPLVM_OK);
}
static void same_frame(const fx_frame *a, const fx_frame *b) {
  assert_memory_equal(a->x, b->x, sizeof a->x);
  assert_memory_equal(a->w, b->w, sizeof a->w);
  assert_memory_equal(a->p, b->p, sizeof a->p);
  assert_memory_equal(a->root.position, b->root.position, sizeof a->root.position);
  assert_memory_equal(&a->root.heading, &b->root.heading, sizeof a->root.heading);
}

static void test_states(void **state) {
  const fixture *F = fitted();
  tplvm_runtime *rt2;
  size_t size = tplvm_runtime_state_size(F->rt), i;
  unsigned char *mem, *big;
  tplvm_runtime_state *st = NULL, *sc, *other, *out;
  void *scm, *om;
  double x[Q], w[NACT], p[D], x0[Q], xs[Q], ps[D], ch[4], pos[3], rot[9], tot = 0.0;
  tplvm_root_state root, start = {{1.5, -2.0, 0.25}, 33.0}, bad;
  fx_frame f0, f1, fo;
  int k, a, fails = 0;
  tplvm_result r;
  (void)state;
  /* sizes */
  assert_int_equal(tplvm_runtime_state_size(NULL), 0);
  assert_true(size >= 64 + (Q + NACT + D) * sizeof(double));
  /* init: errors leave *out and the memory untouched */
  mem = balloc(size);
  memset(mem, 0xA5, size);
  out = SENTINEL_ST;
  assert_int_equal(tplvm_runtime_state_init(F->rt, mem, size - 1, &out), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_runtime_state_init(F->rt, mem, 0, &out), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(tplvm_runtime_state_init(NULL, mem, size, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_init(F->rt, NULL, size, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_init(F->rt, mem, size, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_true(out == SENTINEL_ST);
  for (i = 0; i < size; ++i) assert_int_equal(mem[i], 0xA5);
  /* a new state: at activity 0's mean, with its pose, the root at the origin */
  assert_int_equal(tplvm_runtime_state_init(F->rt, mem, size, &st), TPLVM_OK);
  assert_true((unsigned char *)st >= mem && (unsigned char *)st < mem + size);
  get_frame(F->rt, st, &f0);
  assert_int_equal(tplvm_runtime_start_state(F->rt, 0, -1, x0), TPLVM_OK);
  assert_memory_equal(f0.x, x0, sizeof x0);
  assert_int_equal(tplvm_runtime_pose(F->rt, F->st, x0, ps), TPLVM_OK);
  assert_memory_equal(f0.p, ps, sizeof ps);
  for (a = 0; a < NACT; ++a) {
    assert_true(f0.w[a] >= 0.0 && f0.w[a] <= 1.0);
    tot += f0.w[a];
  }
  assert_true(fabs(tot - 1.0) < 1e-15);
  assert_true(all_equal(f0.root.position, 3, 0.0) && f0.root.heading == 0.0);
  /* no feature mapping, no skeleton: those outputs are refused, nothing else written */
  fill(x, Q, -7.0); fill(w, NACT, -7.0); fill(p, D, -7.0); fill(ch, 4, -7.0);
  assert_int_equal(tplvm_runtime_state_frame(F->rt, st, x, w, p, ch, &root), TPLVM_ERR_NO_FEATURES);
  assert_true(all_equal(x, Q, -7.0) && all_equal(w, NACT, -7.0) && all_equal(p, D, -7.0) &&
              all_equal(ch, 4, -7.0));
  assert_int_equal(tplvm_runtime_state_fk(F->rt, st, pos, rot), TPLVM_ERR_NO_SKELETON);
  /* start: at the point and root given, uniform weights, the pose there; without a mapping
     the root is kept as given */
  assert_int_equal(tplvm_runtime_start_state(F->rt, 1, 0, x0), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_start(F->rt, st, x0, &start), TPLVM_OK);
  get_frame(F->rt, st, &f0);
  assert_memory_equal(f0.x, x0, sizeof x0);
  assert_true(all_equal(f0.w, NACT, 1.0 / NACT));
  assert_int_equal(tplvm_runtime_pose(F->rt, F->st, x0, ps), TPLVM_OK);
  assert_memory_equal(f0.p, ps, sizeof ps);
  assert_memory_equal(&f0.root, &start, sizeof start);
  assert_int_equal(tplvm_runtime_state_start(F->rt, st, x0, NULL), TPLVM_OK);
  get_frame(F->rt, st, &f0);
  assert_true(all_equal(f0.root.position, 3, 0.0) && f0.root.heading == 0.0);
  /* 200 advances are 200 stateless steps, bit for bit; the stateless calls, given the
     character's own state as scratch, leave its frame as it was */
  sc = state_new(F->rt, &scm);
  memcpy(xs, x0, sizeof xs);
  assert_int_equal(tplvm_runtime_state_start(F->rt, st, x0, &start), TPLVM_OK);
  for (k = 0; k < 200; ++k) {
    double xn[Q], wn[NACT], pn[D];
    assert_int_equal(tplvm_runtime_step(F->rt, sc, xs, xn, wn, pn), TPLVM_OK);
    if (k % 10 == 0) {
      get_frame(F->rt, st, &f0);
      assert_int_equal(tplvm_runtime_step(F->rt, st, xs, x, w, p), TPLVM_OK);
      assert_memory_equal(x, xn, sizeof x);
      assert_memory_equal(w, wn, sizeof w);
      assert_memory_equal(p, pn, sizeof p);
      assert_int_equal(tplvm_runtime_pose(F->rt, st, xn, p), TPLVM_OK);
      assert_memory_equal(p, pn, sizeof p);
      get_frame(F->rt, st, &f1);
      same_frame(&f0, &f1);
    }
    assert_int_equal(tplvm_runtime_advance(F->rt, st), TPLVM_OK);
    get_frame(F->rt, st, &f1);
    assert_memory_equal(f1.x, xn, sizeof xn);
    assert_memory_equal(f1.w, wn, sizeof wn);
    assert_memory_equal(f1.p, pn, sizeof pn);
    assert_memory_equal(&f1.root, &start, sizeof start);
    memcpy(xs, xn, sizeof xs);
  }
  /* a state made for another runtime (a loaded copy of this one) is refused by every call,
     which then writes nothing and leaves that state as it was */
  rt2 = load_good(F->buf, F->size);
  other = state_new(rt2, &om);
  assert_int_equal(tplvm_runtime_state_start(rt2, other, x0, &start), TPLVM_OK);
  assert_int_equal(tplvm_runtime_advance(rt2, other), TPLVM_OK);
  get_frame(rt2, other, &fo);
  fill(x, Q, -7.0); fill(w, NACT, -7.0); fill(p, D, -7.0); fill(pos, 3, -7.0); fill(rot, 9, -7.0);
  root = start;
  assert_int_equal(tplvm_runtime_state_start(F->rt, other, x0, NULL), TPLVM_ERR_STATE_MISMATCH);
  assert_int_equal(tplvm_runtime_advance(F->rt, other), TPLVM_ERR_STATE_MISMATCH);
  assert_int_equal(tplvm_runtime_state_frame(F->rt, other, x, w, p, NULL, &root), TPLVM_ERR_STATE_MISMATCH);
  assert_int_equal(tplvm_runtime_state_fk(F->rt, other, pos, rot), TPLVM_ERR_STATE_MISMATCH);
  assert_int_equal(tplvm_runtime_step(F->rt, other, x0, x, w, p), TPLVM_ERR_STATE_MISMATCH);
  assert_int_equal(tplvm_runtime_pose(F->rt, other, x0, p), TPLVM_ERR_STATE_MISMATCH);
  assert_int_equal(tplvm_runtime_advance(rt2, st), TPLVM_ERR_STATE_MISMATCH);
  assert_true(all_equal(x, Q, -7.0) && all_equal(w, NACT, -7.0) && all_equal(p, D, -7.0) &&
              all_equal(pos, 3, -7.0) && all_equal(rot, 9, -7.0));
  assert_memory_equal(&root, &start, sizeof start);
  get_frame(rt2, other, &f1);
  same_frame(&fo, &f1);
  /* non-finite inputs: refused, the state as it was */
  get_frame(F->rt, st, &f0);
  for (k = 0; k < 3 * Q; ++k) {
    double bads[3] = {NAN, INFINITY, -INFINITY};
    memcpy(x, x0, sizeof x);
    x[k / 3] = bads[k % 3];
    assert_int_equal(tplvm_runtime_state_start(F->rt, st, x, NULL), TPLVM_ERR_NOT_FINITE);
  }
  for (k = 0; k < 4; ++k) {
    bad = start;
    if (k < 3) bad.position[k] = NAN;
    else bad.heading = INFINITY;
    assert_int_equal(tplvm_runtime_state_start(F->rt, st, x0, &bad), TPLVM_ERR_NOT_FINITE);
  }
  get_frame(F->rt, st, &f1);
  same_frame(&f0, &f1);
  /* a step that leaves the finite numbers (from far out, where the dynamics kernel's linear
     part overflows) is refused and the state stays at its frame */
  fill(x, Q, DBL_MAX / 4);
  assert_int_equal(tplvm_runtime_state_start(F->rt, st, x, NULL), TPLVM_OK);
  for (k = 0; k < 10; ++k) {
    get_frame(F->rt, st, &f0);
    r = tplvm_runtime_advance(F->rt, st);
    get_frame(F->rt, st, &f1);
    if (r == TPLVM_OK) {
      assert_true(all_finite(f1.x, Q) && all_finite(f1.p, D));
      continue;
    }
    assert_int_equal(r, TPLVM_ERR_NOT_FINITE);
    same_frame(&f0, &f1);
    fails++;
  }
  assert_true(fails > 0);
  { /* the stateless step from there: a code and its outputs untouched, never OK with Inf */
    double xs[Q], ws[NACT], ps[D], xs0[Q], ws0[NACT], ps0[D];
    int refused = 0;
    fill(x, Q, DBL_MAX / 4);
    for (k = 0; k < 10; ++k) {
      fill(xs, Q, 7.0); fill(ws, NACT, 7.0); fill(ps, D, 7.0);
      memcpy(xs0, xs, sizeof xs); memcpy(ws0, ws, sizeof ws); memcpy(ps0, ps, sizeof ps);
      r = tplvm_runtime_step(F->rt, st, x, xs, ws, ps);
      if (r == TPLVM_OK) {
        assert_true(all_finite(xs, Q) && all_finite(ps, D));
        memcpy(x, xs, sizeof xs);
        continue;
      }
      assert_int_equal(r, TPLVM_ERR_NOT_FINITE);
      assert_memory_equal(xs, xs0, sizeof xs);
      assert_memory_equal(ws, ws0, sizeof ws);
      assert_memory_equal(ps, ps0, sizeof ps);
      refused++;
      break;
    }
    assert_true(refused > 0);
  }
  /* NULL arguments */
  assert_int_equal(tplvm_runtime_state_start(NULL, st, x0, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_start(F->rt, NULL, x0, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_start(F->rt, st, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_advance(NULL, st), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_advance(F->rt, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_frame(NULL, st, x, NULL, NULL, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_frame(F->rt, NULL, x, NULL, NULL, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_frame(F->rt, st, NULL, NULL, NULL, NULL, NULL), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_fk(NULL, st, pos, rot), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_fk(F->rt, NULL, pos, rot), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_fk(F->rt, st, NULL, rot), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_state_fk(F->rt, st, pos, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_step(F->rt, NULL, x0, x, w, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_pose(F->rt, NULL, x0, p), TPLVM_ERR_NULL_ARGUMENT);
  /* memory of any alignment: exactly the bytes it says, nothing outside them written, and
     the same frames as an exactly-sized block */
  big = balloc(size + 72);
  assert_int_equal(tplvm_runtime_state_start(F->rt, st, x0, &start), TPLVM_OK);
  for (k = 0; k < 50; ++k) assert_int_equal(tplvm_runtime_advance(F->rt, st), TPLVM_OK);
  get_frame(F->rt, st, &f0);
  for (k = 0; k < 9; ++k) {
    size_t off = 32 + (size_t)k;
    memset(big, 0x5A, size + 72);
    out = NULL;
    assert_int_equal(tplvm_runtime_state_init(F->rt, big + off, size, &out), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_start(F->rt, out, x0, &start), TPLVM_OK);
    for (a = 0; a < 50; ++a) assert_int_equal(tplvm_runtime_advance(F->rt, out), TPLVM_OK);
    get_frame(F->rt, out, &f1);
    same_frame(&f0, &f1);
    for (i = 0; i < off; ++i) assert_int_equal(big[i], 0x5A);
    for (i = off + size; i < size + 72; ++i) assert_int_equal(big[i], 0x5A);
  }
  printf("  states of %lu bytes: 200 advances = 200 stateless steps bit for bit; the stateless"
         " calls leave a state's frame alone; another runtime's state, non-finite starts and"
         " a step out of the finite numbers (%d of 10 from DBL_MAX/4) refused with the state"
         " unchanged; any alignment, no byte outside the block written\n", (unsigned long)size,
         fails);
  tplvm_runtime_destroy(rt2);
  free(om);
  free(scm);
  free(mem);
  free(big);
}

/* ---- 6. no allocation per frame; only the outputs are written ----------------------- */

static void test_step_no_alloc(void **state) {
  enum { PAD = 8 };
  const fixture *F = fitted();
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_runtime *rt = NULL;
  tplvm_runtime_state *st = NULL;
  double xb[Q + 2 * PAD], xnb[Q + 2 * PAD], wb[NACT + 2 * PAD], pb[D + 2 * PAD], x0[Q];
  double *x = xb + PAD, *xn = xnb + PAD, *w = wb + PAD, *p = pb + PAD, xn2[Q];
  unsigned char *mem;
  size_t size;
  long calls, live;
  int i, k;
  (void)state;
  assert_int_equal(tplvm_runtime_from_model(&ctx, F->m, &rt), TPLVM_OK);
  calls = al.calls;
  live = al.live;
  assert_true(calls >= 1 && live >= 1);
  size = tplvm_runtime_state_size(rt);
  mem = balloc(size);
  assert_int_equal(tplvm_runtime_state_init(rt, mem, size, &st), TPLVM_OK);
  fill(xb, Q + 2 * PAD, -9.0);
  fill(xnb, Q + 2 * PAD, -9.0);
  fill(wb, NACT + 2 * PAD, -9.0);
  fill(pb, D + 2 * PAD, -9.0);
  memcpy(x, F->x + F->start[1] * Q, Q * sizeof(double));
  for (i = 0; i < 1000; ++i) {
    if (i == 500) al.fail_at = al.calls + 1; /* any allocation from here on would fail */
    memcpy(x0, x, sizeof x0);
    assert_int_equal(tplvm_runtime_step(rt, st, x, xn, w, p), TPLVM_OK);
    assert_memory_equal(x, x0, sizeof x0); /* the input is not written */
    for (k = 0; k < PAD; ++k) {
      assert_true(xb[k] == -9.0 && xb[PAD + Q + k] == -9.0);
      assert_true(xnb[k] == -9.0 && xnb[PAD + Q + k] == -9.0);
      assert_true(wb[k] == -9.0 && wb[PAD + NACT + k] == -9.0);
      assert_true(pb[k] == -9.0 && pb[PAD + D + k] == -9.0);
    }
    if (i % 97 == 0) { /* the optional outputs change nothing */
      assert_int_equal(tplvm_runtime_step(rt, st, x, xn2, NULL, NULL), TPLVM_OK);
      assert_memory_equal(xn2, xn, sizeof xn2);
      assert_int_equal(tplvm_runtime_pose(rt, st, x, p), TPLVM_OK);
      assert_true(pb[PAD - 1] == -9.0 && pb[PAD + D] == -9.0);
    }
    memcpy(x, xn, Q * sizeof(double));
  }
  /* the stateful path allocates nothing either, and writes only what it is asked for */
  assert_int_equal(tplvm_runtime_state_start(rt, st, F->x + F->start[2] * Q, NULL), TPLVM_OK);
  for (i = 0; i < 1000; ++i) {
    assert_int_equal(tplvm_runtime_advance(rt, st), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_frame(rt, st, x, w, p, NULL, NULL), TPLVM_OK);
    for (k = 0; k < PAD; ++k) {
      assert_true(xb[k] == -9.0 && xb[PAD + Q + k] == -9.0);
      assert_true(wb[k] == -9.0 && wb[PAD + NACT + k] == -9.0);
      assert_true(pb[k] == -9.0 && pb[PAD + D + k] == -9.0);
    }
  }
  assert_int_equal(al.calls, calls);
  assert_int_equal(al.live, live);
  al.fail_at = 0;
  tplvm_runtime_destroy(rt);
  assert_int_equal(al.live, 0);
  free(mem);
  printf("  1000 steps (and poses), a state laid out, 1000 advances and frames: %ld allocations"
         " before, none during\n", calls);
}

/* ---- 7. errors ------------------------------------------------------------------------ */

static void test_errors(void **state) {
  const fixture *F = fitted();
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_runtime *out = SENTINEL_RT;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *plain = NULL;
  unsigned char *b = balloc(F->size + 16);
  double x[Q], xn[Q], w[NACT], p[D];
  size_t sz;
  int q_ = -5, d_ = -5, m_ = -5, i;
  (void)state;
  /* from_model */
  assert_int_equal(tplvm_runtime_from_model(&ctx, NULL, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_from_model(&ctx, F->m, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_create(&ctx, NULL, NULL, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_create(&ctx, F->m, NULL, NULL), TPLVM_ERR_NULL_ARGUMENT);
  memset(&desc, 0, sizeof desc);
  desc.n = F->n; desc.d = D; desc.q = Q; desc.y = F->y; desc.x_init = F->x;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &plain), TPLVM_OK);
  assert_int_equal(tplvm_runtime_from_model(&ctx, plain, &out), TPLVM_ERR_NO_DYNAMICS);
  assert_int_equal(tplvm_runtime_create(&ctx, plain, NULL, &out), TPLVM_ERR_NO_DYNAMICS);
  assert_true(out == SENTINEL_RT);
  assert_int_equal(al.calls, 0);
  tplvm_gplvm_destroy(plain);
  /* save */
  assert_int_equal(tplvm_runtime_save(NULL, b, F->size, &sz), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_save(F->rt, b, F->size, NULL), TPLVM_ERR_NULL_ARGUMENT);
  memset(b, 0xA5, F->size + 16);
  sz = 0;
  assert_int_equal(tplvm_runtime_save(F->rt, b, F->size - 1, &sz), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(sz, F->size); /* the bytes needed */
  for (i = 0; i < (int)F->size + 16; ++i) assert_int_equal(b[i], 0xA5);
  sz = 0;
  assert_int_equal(tplvm_runtime_save(F->rt, b, 0, &sz), TPLVM_ERR_BUFFER_TOO_SMALL);
  assert_int_equal(sz, F->size);
  assert_int_equal(b[0], 0xA5);
  assert_int_equal(tplvm_runtime_save(F->rt, b, F->size + 16, &sz), TPLVM_OK);
  assert_int_equal(sz, F->size);
  assert_memory_equal(b, F->buf, F->size);
  for (i = 0; i < 16; ++i) assert_int_equal(b[F->size + i], 0xA5);
  /* load */
  assert_int_equal(tplvm_runtime_load(&ctx, NULL, F->size, &out), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_load(&ctx, b, F->size, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_true(out == SENTINEL_RT);
  /* step and pose */
  memcpy(x, F->x, sizeof x);
  fill(xn, Q, -7.0); fill(w, NACT, -7.0); fill(p, D, -7.0);
  assert_int_equal(tplvm_runtime_step(NULL, F->st, x, xn, w, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_step(F->rt, NULL, x, xn, w, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_step(F->rt, F->st, NULL, xn, w, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_step(F->rt, F->st, x, NULL, w, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_pose(NULL, F->st, x, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_pose(F->rt, F->st, NULL, p), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_runtime_pose(F->rt, F->st, x, NULL), TPLVM_ERR_NULL_ARGUMENT);
  for (i = 0; i < Q; ++i) {
    double bad[3] = {NAN, INFINITY, -INFINITY};
    int j;
    for (j = 0; j < 3; ++j) {
      memcpy(x, F->x, sizeof x);
      x[i] = bad[j];
      assert_int_equal(tplvm_runtime_step(F->rt, F->st, x, xn, w, p), TPLVM_ERR_NOT_FINITE);
      assert_int_equal(tplvm_runtime_pose(F->rt, F->st, x, p), TPLVM_ERR_NOT_FINITE);
    }
  }
  assert_true(all_equal(xn, Q, -7.0) && all_equal(w, NACT, -7.0) && all_equal(p, D, -7.0));
  /* dims */
  assert_int_equal(tplvm_runtime_dims(NULL, &q_, &d_, &m_), 0);
  assert_true(q_ == -5 && d_ == -5 && m_ == -5);
  assert_int_equal(tplvm_runtime_dims(F->rt, NULL, NULL, NULL), F->n);
  tplvm_runtime_destroy(NULL);
  free(b);
}

/* ---- 8. allocation failures ---------------------------------------------------------- */

/* One attempt of the runtime allocation-failure sweeps (test_fail_each_alloc in tests/common.h):
   stage 0 makes the runtime from the model (tplvm_runtime_create with desc, or
   tplvm_runtime_from_model without), stage 1 loads copy, stage 2 the file path. A failed
   attempt leaves the output alone; a runtime made saves to the bytes of buf, then passes
   more (optional) before it is destroyed. */
typedef struct rt_sweep rt_sweep;
struct rt_sweep {
  int stage;
  const tplvm_gplvm *m;
  const tplvm_runtime_desc *desc;  /* NULL: tplvm_runtime_from_model */
  const unsigned char *buf, *copy; /* the saved runtime, size bytes; a copy of it to load */
  size_t size;
  const char *path;                /* a file holding buf */
  unsigned char *b2;               /* size bytes to save into */
  const double *x;                 /* latent points, for more */
  void (*more)(tplvm_runtime *out, test_alloc *al, const rt_sweep *s);
};
static tplvm_result rt_sweep_attempt(tplvm_context *ctx, test_alloc *al, void *user) {
  const rt_sweep *s = (const rt_sweep *)user;
  tplvm_runtime *out = SENTINEL_RT;
  tplvm_runtime_desc d;
  tplvm_result r;
  size_t sz;
  if (s->desc) d = *s->desc;
  r = s->stage == 0 ? (s->desc ? tplvm_runtime_create(ctx, s->m, &d, &out)
                               : tplvm_runtime_from_model(ctx, s->m, &out))
      : s->stage == 1 ? tplvm_runtime_load(ctx, s->copy, s->size, &out)
                      : tplvm_runtime_load_file(ctx, s->path, &out);
  if (r < 0) {
    assert_true(out == SENTINEL_RT);
    return r;
  }
  assert_int_equal(r, TPLVM_OK);
  assert_true(out != SENTINEL_RT && out != NULL);
  assert_int_equal(tplvm_runtime_save(out, s->b2, s->size, &sz), TPLVM_OK);
  assert_memory_equal(s->b2, s->buf, s->size);
  if (s->more) s->more(out, al, s);
  tplvm_runtime_destroy(out);
  return TPLVM_OK;
}
/* A runtime made from the model fails save_file when its buffer cannot be had (save_file
   allocates it from the runtime's allocator), leaking nothing, and saves otherwise. */
static void rt_sweep_save_file(tplvm_runtime *out, test_alloc *al, const rt_sweep *s) {
  long c0 = al->calls, live0 = al->live;
  if (s->stage != 0) return;
  al->fail_at = c0 + 1;
  assert_int_equal(tplvm_runtime_save_file(out, s->path), TPLVM_ERR_OUT_OF_MEMORY);
  assert_int_equal(al->live, live0);
  al->fail_at = 0;
  assert_int_equal(tplvm_runtime_save_file(out, s->path), TPLVM_OK);
  assert_int_equal(al->live, live0);
}

static void test_alloc_sweeps(void **state) {
  const fixture *F = fitted();
  unsigned char *copy = balloc(F->size), *b2 = balloc(F->size);
  char path[64];
  int stage, failures[3] = {0, 0, 0};
  rt_sweep s;
  (void)state;
  memcpy(copy, F->buf, F->size);
  make_temp(path);
  write_bytes(path, F->buf, F->size);
  memset(&s, 0, sizeof s);
  s.m = F->m; s.buf = F->buf; s.copy = copy; s.size = F->size; s.path = path; s.b2 = b2;
  s.more = rt_sweep_save_file;
  for (stage = 0; stage < 3; ++stage) {
    s.stage = stage;
    failures[stage] = test_fail_each_alloc(TPLVM_BACKEND_DEFAULT, 20, rt_sweep_attempt, &s);
    assert_true(failures[stage] >= (stage == 2 ? 2 : 1));
  }
  assert_int_equal(remove(path), 0);
  printf("  allocation failures handled: from_model %d, load %d, load_file %d; save_file 1\n",
         failures[0], failures[1], failures[2]);
  free(copy);
  free(b2);
}

/* ---- 9. a long run -------------------------------------------------------------------- */

static void test_long_run(void **state) {
  enum { STEPS = 500 };
  const fixture *F = fitted();
  double data_max = 0.0, worst = 0.0, pose_max = 0.0, x[Q], xn[Q], w[NACT], p[D];
  int s, i, c, own[NACT] = {0, 0};
  (void)state;
  for (i = 0; i < F->n; ++i) {
    double dd = dist(D, F->y + i * D, F->ymean);
    if (dd > data_max) data_max = dd;
  }
  for (s = 0; s < 3; ++s) {
    int start = s < 2 ? F->start[s] + 3 : F->start[2] + 11;
    memcpy(x, F->x + start * Q, sizeof x);
    for (i = 0; i < STEPS; ++i) {
      double dd, pd;
      assert_int_equal(tplvm_runtime_step(F->rt, F->st, x, xn, w, p), TPLVM_OK);
      for (c = 0; c < Q; ++c) assert_true(isfinite(xn[c]));
      for (c = 0; c < D; ++c) assert_true(isfinite(p[c]));
      dd = dist(Q, xn, F->cen);
      pd = dist(D, p, F->ymean);
      if (dd > worst) worst = dd;
      if (pd > pose_max) pose_max = pd;
      if (s < 2 && w[s] > 0.5) own[s]++;
      memcpy(x, xn, sizeof x);
    }
  }
  printf("  %d steps from 3 training points: largest latent distance to the centroid %.3f"
         " (data radius %.3f, spread %.3f); largest pose distance to the mean %.3f (data %.3f);"
         " own-activity weight > 0.5 on %d/%d walk and %d/%d run steps\n", STEPS, worst,
         F->rmax, F->spread, pose_max, data_max, own[0], STEPS, own[1], STEPS);
  CHECK_LE(worst, F->rmax + 2.0 * F->spread, "long run stays near the data");
  CHECK_LE(pose_max, 1.5 * data_max, "long run poses stay at the data scale");
  /* the mean dynamics from a walk (run) frame keeps walking (running) */
  assert_true(own[0] >= STEPS * 8 / 10 && own[1] >= STEPS * 8 / 10);
}

/* ---- 10. the latent-dimension limit ---------------------------------------------------- */

static void test_latent_limit(void **state) {
  enum { QL = TPLVM_MAX_LATENT, DL = 70, TL = 36, NL = 2 * TL };
  static const int len[2] = {TL, TL}, act[2] = {0, 1};
  double *y = dalloc((size_t)NL * DL), *xl = dalloc((size_t)NL * QL), x0[QL], xn[QL], w[2];
  double *pose = dalloc(DL), *pm = dalloc(DL), xs[2 * QL], ws[2], e_x = 0.0, e_p = 0.0, e;
  test_rng r = {0x64ull};
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL, *m65 = (tplvm_gplvm *)(void *)&sentinel_object;
  tplvm_runtime *rt = NULL, *rt2;
  tplvm_runtime_state *sa, *sb;
  void *ma, *mb;
  unsigned char *b, *b2;
  size_t size, s2;
  rt_layout L;
  int i, j, s, k;
  (void)state;
  for (s = 0; s < 2; ++s)
    for (i = 0; i < TL; ++i)
      for (j = 0; j < DL; ++j)
        y[(size_t)(s * TL + i) * DL + j] = (1.0 + 0.5 * s) * sin(0.21 * (i + 1) * (1 + j % 5) + 0.37 * j) +
                                           0.05 * test_normal(&r);
  memset(&desc, 0, sizeof desc);
  desc.n = NL; desc.d = DL; desc.q = QL; desc.y = y;
  desc.dynamics.n_sequences = 2;
  desc.dynamics.seq_length = len;
  desc.dynamics.seq_activity = act;
  desc.dynamics.n_activities = 2;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  assert_int_equal(tplvm_gplvm_latent(m, xl, QL), TPLVM_OK);
  assert_int_equal(tplvm_runtime_from_model(NULL, m, &rt), TPLVM_OK);
  b = test_runtime_saved(rt, &size);
  parse(b, size, &L);
  assert_true(L.q == QL && L.d == DL && L.n == NL && L.n_seq == 2);
  rt2 = load_good(b, size);
  b2 = test_runtime_saved(rt2, &s2);
  assert_int_equal(s2, size);
  assert_memory_equal(b2, b, size);
  sa = state_new(rt, &ma);
  sb = state_new(rt2, &mb);
  for (s = 0; s < 2; ++s) {
    assert_int_equal(tplvm_runtime_start_state(rt2, s, 0, x0), TPLVM_OK);
    assert_memory_equal(x0, xl + (size_t)s * TL * QL, sizeof x0);
    assert_int_equal(tplvm_runtime_state_start(rt, sa, x0, NULL), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_start(rt2, sb, x0, NULL), TPLVM_OK);
    for (k = 0; k < 20; ++k) {
      double fa[QL], fb[QL];
      /* against the model: one step of its simulation, its pose prediction */
      assert_int_equal(tplvm_runtime_state_frame(rt, sa, fa, NULL, NULL, NULL, NULL), TPLVM_OK);
      assert_int_equal(tplvm_runtime_step(rt, sa, fa, xn, w, pose), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_simulate(m, fa, 1, NULL, xs, ws), TPLVM_OK);
      assert_int_equal(tplvm_gplvm_predict(m, 1, xn, QL, pm, DL, NULL, 0), TPLVM_OK);
      if ((e = maxrel(QL, xn, xs + QL)) > e_x) e_x = e;
      if ((e = maxrel(2, w, ws)) > e_x) e_x = e;
      if ((e = maxrel(DL, pose, pm)) > e_p) e_p = e;
      assert_int_equal(tplvm_runtime_advance(rt, sa), TPLVM_OK);
      assert_int_equal(tplvm_runtime_advance(rt2, sb), TPLVM_OK);
      assert_int_equal(tplvm_runtime_state_frame(rt, sa, fa, NULL, pose, NULL, NULL), TPLVM_OK);
      assert_int_equal(tplvm_runtime_state_frame(rt2, sb, fb, NULL, pm, NULL, NULL), TPLVM_OK);
      assert_memory_equal(fa, fb, sizeof fa);
      assert_memory_equal(fa, xn, sizeof fa);
      assert_memory_equal(pose, pm, DL * sizeof(double));
    }
  }
  printf("  Q = %d (TPLVM_MAX_LATENT), D = %d: model, runtime (%lu bytes, state %lu bytes), save,"
         " load, save identical, 40 advances bit-identical; step vs simulate %.2g, pose vs"
         " predict %.2g\n", QL, DL, (unsigned long)size, (unsigned long)tplvm_runtime_state_size(rt),
         e_x, e_p);
  CHECK_LE(e_x, 1e-9, "Q = 64 step vs simulate");
  CHECK_LE(e_p, 1e-9, "Q = 64 pose vs predict");
  /* one more latent dimension: refused by the model, and by the loader */
  desc.q = QL + 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m65), TPLVM_ERR_INVALID_LATENT_DIM);
  assert_true(m65 == (tplvm_gplvm *)(void *)&sentinel_object);
  test_wr32(b + L.body[S_CORE] + 8, QL + 1);
  test_reseal(b, size);
  assert_int_equal(load_bad(b, size), TPLVM_ERR_CORRUPT);
  free(ma);
  free(mb);
  free(L.kind);
  free(b);
  free(b2);
  free(y);
  free(xl);
  free(pose);
  free(pm);
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  tplvm_gplvm_destroy(m);
}

/* ---- 11. a runtime with a feature mapping and a skeleton: procedural walks and a run ---- */

enum { GSEQ = 3, GACT = 2, GQ = 3, GMAXJ = 64, GMAXC = 6 * GMAXJ };

typedef struct gait_fixture {
  int ready, failed, n, d, nch, nj, len[GSEQ], act[GSEQ], start[GSEQ];
  tplvm_motion *mo[GSEQ];
  tplvm_features *fe;
  double *y, *x, radius;
  tplvm_gplvm *m;
  tplvm_runtime *rt;   /* with the mapping, mo[0]'s skeleton and the activities' names */
  unsigned char *buf;  /* its file */
  size_t size;
  rt_layout lay;
} gait_fixture;
static gait_fixture GF;
static const char *const GAIT_NAMES[GACT] = {"walk", "run"};

/* A procedural gait as a parsed BVH motion, 30 frames per second. */
static tplvm_motion *gait_motion(gait_activity a, double speed, int frames,
                                 unsigned long long seed, double phase0) {
  gait_style st;
  gait_default_style(a, speed, &st);
  return test_gait_motion(NULL, &st, frames, seed, phase0, 0.3, NULL, NULL);
}

static tplvm_runtime_desc gait_desc(const gait_fixture *G) {
  tplvm_runtime_desc d;
  memset(&d, 0, sizeof d);
  d.features = G->fe;
  d.skeleton = G->mo[0];
  d.activity_names = GAIT_NAMES;
  return d;
}

static const gait_fixture *gfitted(void) {
  static const gait_activity ACTS[GSEQ] = {GAIT_WALK, GAIT_RUN, GAIT_WALK};
  static const double SPEEDS[GSEQ] = {1.1, 3.0, 1.5};
  gait_fixture *G = &GF;
  tplvm_features_desc fd;
  tplvm_gplvm_desc gd;
  tplvm_lbfgs_param prm;
  tplvm_runtime_desc rd;
  tplvm_result r;
  int s, i, frames = test_quick() ? 24 : 30;
  if (G->ready) return G;
  assert_false(G->failed);
  G->failed = 1;
  for (s = 0; s < GSEQ; ++s) {
    G->mo[s] = gait_motion(ACTS[s], SPEEDS[s], frames, 21 + (unsigned)s, 0.9 * s);
    G->len[s] = frames;
    G->act[s] = ACTS[s] == GAIT_RUN;
    G->start[s] = G->n;
    G->n += frames;
  }
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z;
  assert_int_equal(tplvm_features_create(NULL, &fd, GSEQ, (const tplvm_motion *const *)G->mo, &G->fe), TPLVM_OK);
  G->d = tplvm_features_dim(G->fe);
  G->nch = G->mo[0]->n_channels;
  G->nj = G->mo[0]->n_joints;
  assert_true(G->nj <= GMAXJ && G->nch <= GMAXC);
  G->y = dalloc((size_t)G->n * G->d);
  for (s = 0; s < GSEQ; ++s)
    assert_int_equal(tplvm_features_encode(G->fe, G->mo[s], G->y + (size_t)G->start[s] * G->d, (size_t)G->d), TPLVM_OK);
  memset(&gd, 0, sizeof gd);
  gd.n = G->n; gd.d = G->d; gd.q = GQ; gd.y = G->y;
  gd.dynamics.n_sequences = GSEQ;
  gd.dynamics.seq_length = G->len;
  gd.dynamics.seq_activity = G->act;
  gd.dynamics.n_activities = GACT;
  gd.dynamics.balanced = 1;
  assert_int_equal(tplvm_gplvm_create(NULL, &gd, &G->m), TPLVM_OK);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = test_quick() ? 10 : 20;
  r = tplvm_gplvm_fit(G->m, &prm, NULL, NULL, NULL);
  assert_true(r > 0);
  G->x = dalloc((size_t)G->n * GQ);
  assert_int_equal(tplvm_gplvm_latent(G->m, G->x, GQ), TPLVM_OK);
  for (i = 0; i < G->n; ++i) {
    double dd = dist(GQ, G->x + (size_t)i * GQ, G->x);
    if (dd > G->radius) G->radius = dd;
  }
  rd = gait_desc(G);
  assert_int_equal(tplvm_runtime_create(NULL, G->m, &rd, &G->rt), TPLVM_OK);
  G->buf = test_runtime_saved(G->rt, &G->size);
  parse(G->buf, G->size, &G->lay);
  printf("  skeleton fixture: GPDM on 2 procedural walks and a run x %d frames, D = %d features of"
         " %d channels (%d joints), Q = %d (%s); runtime file %lu bytes (FEAT %lu, SKEL %lu),"
         " state %lu bytes\n", frames, G->d, G->nch, G->nj, GQ, tplvm_result_string(r),
         (unsigned long)G->size, (unsigned long)G->lay.len[S_FEAT],
         (unsigned long)G->lay.len[S_SKEL], (unsigned long)tplvm_runtime_state_size(G->rt));
  G->failed = 0;
  G->ready = 1;
  return G;
}

/* Joints equal field by field (the structs' padding is not part of a skeleton). */
static void same_joints(const tplvm_motion *a, const tplvm_motion *b) {
  int j, c;
  assert_int_equal(a->n_joints, b->n_joints);
  assert_int_equal(a->n_channels, b->n_channels);
  for (j = 0; j < a->n_joints; ++j) {
    const tplvm_joint *x = &a->joints[j], *y = &b->joints[j];
    assert_string_equal(x->name, y->name);
    assert_int_equal(x->parent, y->parent);
    assert_memory_equal(x->offset, y->offset, sizeof x->offset);
    assert_int_equal(x->n_channels, y->n_channels);
    for (c = 0; c < x->n_channels; ++c) assert_int_equal(x->channel[c], y->channel[c]);
    assert_int_equal(x->first_channel, y->first_channel);
    assert_int_equal(x->rot_reversed, y->rot_reversed);
    assert_memory_equal(x->axis, y->axis, sizeof x->axis);
    assert_memory_equal(x->limits, y->limits, sizeof x->limits);
    assert_int_equal(x->has_end, y->has_end);
    if (x->has_end) assert_memory_equal(x->end_offset, y->end_offset, sizeof x->end_offset);
  }
}

/* Bytes of the feature mapping's layout (tplvm_features_save's FEAT section): sizes, root
   description, then per joint its parent, per channel kind, type, feature index, dropped
   value, per feature mean and scale. */
static size_t feat_bytes(int nj, int nch, int dim) {
  return 160 + 4 * (size_t)nj + 14 * (size_t)nch + 16 * (size_t)dim;
}

static void test_skeleton_runtime(void **state) {
  const gait_fixture *G = gfitted();
  const fixture *F = fitted();
  const rt_layout *L = &G->lay;
  test_alloc al;
  tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
  tplvm_runtime *out = SENTINEL_RT, *rt2, *rt3;
  tplvm_runtime_desc d;
  tplvm_runtime_info info;
  tplvm_motion alt;
  tplvm_joint *joints;
  const tplvm_features *rf;
  const tplvm_motion *rs;
  const char *bad_names[2][GACT] = {{NULL, "run"}, {"walk", "a 32-character activity name...."}};
  const char *ok_names[GACT] = {"a 31-character activity name...", ""};
  double *ya = dalloc((size_t)G->len[1] * G->d), *yb = dalloc((size_t)G->len[1] * G->d);
  double pa[3 * GMAXJ], ra[9 * GMAXJ], pb[3 * GMAXJ], rb[9 * GMAXJ];
  double bad_times[4] = {-1.0, 3600.5, NAN, INFINITY};
  unsigned char *fb, *b2;
  size_t fs, s2;
  void *mem;
  tplvm_runtime_state *st;
  int a, i;
  (void)state;
  /* what the runtime says it has */
  assert_int_equal(tplvm_runtime_query(G->rt, &info), TPLVM_OK);
  assert_true(info.n == G->n && info.d == G->d && info.q == GQ && info.n_activities == GACT);
  assert_true(info.n_sequences == GSEQ && info.has_features && info.has_skeleton);
  assert_true(info.n_joints == G->nj && info.n_channels == G->nch);
  assert_true(info.frame_time == G->mo[0]->frame_time); /* none given: the skeleton's */
  assert_true(fabs(info.frame_time - 1.0 / 30.0) < 1e-8);
  assert_int_equal(info.state_bytes, tplvm_runtime_state_size(G->rt));
  for (a = 0; a < GACT; ++a) assert_string_equal(tplvm_runtime_activity_name(G->rt, a), GAIT_NAMES[a]);
  assert_null(tplvm_runtime_activity_name(G->rt, GACT));
  /* its own copies of the mapping and the skeleton, which encode and move like the originals */
  rf = tplvm_runtime_features(G->rt);
  rs = tplvm_runtime_skeleton(G->rt);
  assert_true(rf && rf != G->fe && rs && rs != G->mo[0]);
  assert_int_equal(tplvm_features_dim(rf), G->d);
  assert_int_equal(tplvm_features_encode(rf, G->mo[1], ya, (size_t)G->d), TPLVM_OK);
  assert_int_equal(tplvm_features_encode(G->fe, G->mo[1], yb, (size_t)G->d), TPLVM_OK);
  assert_memory_equal(ya, yb, (size_t)G->len[1] * G->d * sizeof(double));
  same_joints(rs, G->mo[0]);
  assert_int_equal(rs->n_frames, 0); /* frames are not kept */
  assert_int_equal(tplvm_fk(rs, G->mo[2]->motion + 7 * G->nch, pa, ra), TPLVM_OK);
  assert_int_equal(tplvm_fk(G->mo[0], G->mo[2]->motion + 7 * G->nch, pb, rb), TPLVM_OK);
  assert_memory_equal(pa, pb, 3 * (size_t)G->nj * sizeof(double));
  assert_memory_equal(ra, rb, 9 * (size_t)G->nj * sizeof(double));
  /* the file: FEAT as the mapping's own file has it, SKEL, the names and frame time */
  assert_true(L->has[S_FEAT] && L->has[S_SKEL]);
  assert_int_equal(L->sec[S_FEAT], L->body[S_META] + L->len[S_META]);
  assert_int_equal(L->sec[S_SKEL], L->body[S_FEAT] + L->len[S_FEAT]);
  assert_int_equal(L->len[S_FEAT], feat_bytes(G->nj, G->nch, G->d));
  assert_int_equal(tplvm_features_save(G->fe, NULL, 0, &fs), TPLVM_OK);
  fb = balloc(fs);
  assert_int_equal(tplvm_features_save(G->fe, fb, fs, &fs), TPLVM_OK);
  assert_memory_equal(fb, "TPLVMFT\0", 8);
  assert_memory_equal(fb + 12, "FEAT", 4);
  assert_true(test_rd64(fb + 16) == L->len[S_FEAT] && fs == 24 + L->len[S_FEAT] + 8);
  assert_memory_equal(fb + 24, G->buf + L->body[S_FEAT], L->len[S_FEAT]);
  free(fb);
  {
    double ft = rdf(G->buf + L->ftime);
    assert_memory_equal(&ft, &G->mo[0]->frame_time, 8);
  }
  for (a = 0; a < GACT; ++a) {
    assert_int_equal(L->namelen[a], strlen(GAIT_NAMES[a]));
    assert_memory_equal(G->buf + L->name[a], GAIT_NAMES[a], L->namelen[a]);
  }
  CHECK_LE(check_starts(G->buf, L, G->x, GQ, GSEQ, G->len, G->act, G->radius), 1e-14,
           "activity means (skeleton fixture)");
  /* loaded back: the same bytes, the same mapping and skeleton */
  rt2 = load_good(G->buf, G->size);
  check_taken(rt2, G->rt, W_ALL, G->x, G->n);
  same_joints(tplvm_runtime_skeleton(rt2), G->mo[0]);
  assert_int_equal(tplvm_features_encode(tplvm_runtime_features(rt2), G->mo[1], ya, (size_t)G->d), TPLVM_OK);
  assert_memory_equal(ya, yb, (size_t)G->len[1] * G->d * sizeof(double));
  tplvm_runtime_destroy(rt2);
  /* create's errors: nothing allocated, *out untouched */
  d = gait_desc(G);
  d.features = NULL;
  assert_int_equal(tplvm_runtime_create(&ctx, G->m, &d, &out), TPLVM_ERR_NO_FEATURES);
  d = gait_desc(G);
  assert_int_equal(tplvm_runtime_create(&ctx, F->m, &d, &out), TPLVM_ERR_SKELETON_MISMATCH);
  d.skeleton = NULL;
  assert_int_equal(tplvm_runtime_create(&ctx, F->m, &d, &out), TPLVM_ERR_SKELETON_MISMATCH);
  joints = (tplvm_joint *)malloc((size_t)G->nj * sizeof *joints);
  assert_non_null(joints);
  memcpy(joints, G->mo[0]->joints, (size_t)G->nj * sizeof *joints);
  assert_true(joints[1].n_channels >= 2 && joints[1].channel[0] != joints[1].channel[1]);
  joints[1].channel[0] = G->mo[0]->joints[1].channel[1]; /* another rotation order */
  joints[1].channel[1] = G->mo[0]->joints[1].channel[0];
  alt = *G->mo[0];
  alt.joints = joints;
  d = gait_desc(G);
  d.skeleton = &alt;
  assert_int_equal(tplvm_runtime_create(&ctx, G->m, &d, &out), TPLVM_ERR_SKELETON_MISMATCH);
  free(joints);
  for (i = 0; i < 4; ++i) {
    d = gait_desc(G);
    d.frame_time = bad_times[i];
    assert_int_equal(tplvm_runtime_create(&ctx, G->m, &d, &out), TPLVM_ERR_INVALID_FRAME_TIME);
  }
  for (i = 0; i < 2; ++i) {
    d = gait_desc(G);
    d.activity_names = bad_names[i];
    assert_int_equal(tplvm_runtime_create(&ctx, G->m, &d, &out), TPLVM_ERR_INVALID_NAME);
  }
  assert_true(out == SENTINEL_RT);
  assert_int_equal(al.calls, 0);
  /* the largest names and frame time; a frame time given overrides the skeleton's */
  d = gait_desc(G);
  d.activity_names = ok_names;
  d.frame_time = 3600.0;
  assert_int_equal(tplvm_runtime_create(&ctx, G->m, &d, &rt3), TPLVM_OK);
  assert_int_equal(tplvm_runtime_query(rt3, &info), TPLVM_OK);
  assert_true(info.frame_time == 3600.0);
  assert_string_equal(tplvm_runtime_activity_name(rt3, 0), ok_names[0]);
  assert_string_equal(tplvm_runtime_activity_name(rt3, 1), "");
  b2 = test_runtime_saved(rt3, &s2);
  rt2 = load_good(b2, s2);
  check_taken(rt2, rt3, W_ALL, G->x, 10);
  tplvm_runtime_destroy(rt2);
  tplvm_runtime_destroy(rt3);
  free(b2);
  assert_int_equal(al.live, 0);
  /* a mapping without a skeleton: channels, but no forward kinematics */
  d = gait_desc(G);
  d.skeleton = NULL;
  d.activity_names = NULL;
  d.frame_time = 1.0 / 60.0;
  assert_int_equal(tplvm_runtime_create(NULL, G->m, &d, &rt3), TPLVM_OK);
  assert_int_equal(tplvm_runtime_query(rt3, &info), TPLVM_OK);
  assert_true(info.has_features && !info.has_skeleton && info.n_joints == 0 &&
              info.n_channels == G->nch && info.frame_time == 1.0 / 60.0);
  for (a = 0; a < GACT; ++a) assert_string_equal(tplvm_runtime_activity_name(rt3, a), "");
  assert_null(tplvm_runtime_skeleton(rt3));
  st = state_new(rt3, &mem);
  assert_int_equal(tplvm_runtime_advance(rt3, st), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_frame(rt3, st, NULL, NULL, NULL, ya, NULL), TPLVM_OK);
  assert_true(all_finite(ya, (size_t)G->nch));
  assert_int_equal(tplvm_runtime_state_fk(rt3, st, pa, ra), TPLVM_ERR_NO_SKELETON);
  b2 = test_runtime_saved(rt3, &s2);
  rt2 = load_good(b2, s2);
  check_taken(rt2, rt3, W_ALL, G->x, 10);
  {
    rt_layout L3;
    parse(b2, s2, &L3);
    assert_true(L3.has[S_FEAT] && !L3.has[S_SKEL]);
    free(L3.kind);
  }
  tplvm_runtime_destroy(rt2);
  tplvm_runtime_destroy(rt3);
  free(b2);
  free(mem);
  printf("  runtime with features and skeleton: its own copies encode and move like the"
         " originals; FEAT is the mapping file's section; names, frame time, round trip;"
         " create's errors allocate nothing; a mapping alone: channels, no skeleton\n");
  free(ya);
  free(yb);
}

static void test_skeleton_states(void **state) {
  enum { T = 200 };
  const gait_fixture *G = gfitted();
  const tplvm_runtime *rt = G->rt;
  const tplvm_features *rf = tplvm_runtime_features(rt);
  const tplvm_motion *rs = tplvm_runtime_skeleton(rt);
  const int nd = G->d, nc = G->nch, nj = G->nj;
  double *feats = dalloc((size_t)(T + 1) * nd), *chs = dalloc((size_t)(T + 1) * nc);
  double *dec = dalloc((size_t)(T + 1) * nc), *one = dalloc((size_t)nc), *pn = dalloc((size_t)nd);
  double *f = dalloc((size_t)nd), *c = dalloc((size_t)nc);
  double x0[GQ], xs[GQ], xn[GQ], x[GQ], w[GACT], wn[GACT], mu[GQ], pos[3 * GMAXJ], rot[9 * GMAXJ];
  double pos2[3 * GMAXJ], rot2[9 * GMAXJ], worst_root = 0.0, worst_mean = 0.0, travel;
  tplvm_root_state root0 = {{2.0, -1.0, 5.0}, 40.0}, roots[T + 1];
  tplvm_runtime_state *st, *sc;
  void *sm, *scm;
  int a, k, s, t, i;
  (void)state;
  /* start states: every sequence of each activity, and the activities' means */
  for (a = 0; a < GACT; ++a) {
    for (s = 0, k = 0; s < GSEQ; ++s)
      if (G->act[s] == a) {
        assert_int_equal(tplvm_runtime_start_state(rt, a, k++, x0), TPLVM_OK);
        assert_memory_equal(x0, G->x + (size_t)G->start[s] * GQ, sizeof x0);
      }
    assert_int_equal(tplvm_runtime_start_state(rt, a, k, x0), TPLVM_ERR_INVALID_SEQUENCE);
    ref_act_mean(G->x, GQ, GSEQ, G->len, G->act, a, mu);
    assert_int_equal(tplvm_runtime_start_state(rt, a, -1, x0), TPLVM_OK);
    for (i = 0; i < GQ; ++i)
      if (!(fabs(x0[i] - mu[i]) <= worst_mean)) worst_mean = fabs(x0[i] - mu[i]);
  }
  CHECK_LE(worst_mean, 1e-14 * G->radius, "activity means (skeleton fixture)");
  /* a character from the second walk's first frame, its root placed and turned */
  st = state_new(rt, &sm);
  sc = state_new(rt, &scm);
  assert_int_equal(tplvm_runtime_start_state(rt, 0, 1, x0), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_start(rt, st, x0, &root0), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_frame(rt, st, x, w, feats, chs, &roots[0]), TPLVM_OK);
  assert_memory_equal(x, x0, sizeof x);
  assert_true(all_equal(w, GACT, 1.0 / GACT));
  assert_int_equal(tplvm_runtime_pose(rt, sc, x0, pn), TPLVM_OK);
  assert_memory_equal(feats, pn, (size_t)nd * sizeof(double));
  /* z is up: the horizontal position and heading are the start's, the height the pose's */
  assert_true(roots[0].position[0] == 2.0 && roots[0].position[1] == -1.0 && roots[0].heading == 40.0);
  assert_true(isfinite(roots[0].position[2]));
  assert_int_equal(tplvm_runtime_state_fk(rt, st, pos, rot), TPLVM_OK);
  assert_int_equal(tplvm_fk(rs, chs, pos2, rot2), TPLVM_OK);
  assert_memory_equal(pos, pos2, 3 * (size_t)nj * sizeof(double));
  assert_memory_equal(rot, rot2, 9 * (size_t)nj * sizeof(double));
  /* T advances: each the stateless step bit for bit, channels and kinematics of its frame */
  memcpy(xs, x0, sizeof xs);
  for (t = 1; t <= T; ++t) {
    assert_int_equal(tplvm_runtime_step(rt, sc, xs, xn, wn, pn), TPLVM_OK);
    assert_int_equal(tplvm_runtime_advance(rt, st), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_frame(rt, st, x, w, f, c, &roots[t]), TPLVM_OK);
    assert_memory_equal(x, xn, sizeof x);
    assert_memory_equal(w, wn, sizeof w);
    assert_memory_equal(f, pn, (size_t)nd * sizeof(double));
    memcpy(feats + (size_t)t * nd, f, (size_t)nd * sizeof(double));
    memcpy(chs + (size_t)t * nc, c, (size_t)nc * sizeof(double));
    assert_int_equal(tplvm_runtime_state_fk(rt, st, pos, rot), TPLVM_OK);
    assert_int_equal(tplvm_fk(rs, c, pos2, rot2), TPLVM_OK);
    assert_memory_equal(pos, pos2, 3 * (size_t)nj * sizeof(double));
    assert_memory_equal(rot, rot2, 9 * (size_t)nj * sizeof(double));
    memcpy(xs, xn, sizeof xs);
  }
  /* the channels are the decode of the frames' features from the start's root */
  assert_int_equal(tplvm_features_decode(rf, T + 1, feats, (size_t)nd, &root0, dec, (size_t)nc), TPLVM_OK);
  assert_memory_equal(dec, chs, (size_t)(T + 1) * nc * sizeof(double));
  /* the root of a frame is where the character is: one frame decoded from it alone stands at
     the same place, up to the Euler angles' choice of branch */
  for (t = 0; t <= T; t += 20) {
    double scale = 1.0;
    assert_int_equal(tplvm_features_decode(rf, 1, feats + (size_t)t * nd, (size_t)nd, &roots[t], one, (size_t)nc), TPLVM_OK);
    assert_int_equal(tplvm_fk(rs, one, pos, rot), TPLVM_OK);
    assert_int_equal(tplvm_fk(rs, chs + (size_t)t * nc, pos2, rot2), TPLVM_OK);
    for (i = 0; i < 3 * nj; ++i)
      if (fabs(pos2[i]) > scale) scale = fabs(pos2[i]);
    for (i = 0; i < 3 * nj; ++i)
      if (!(fabs(pos[i] - pos2[i]) / scale <= worst_root)) worst_root = fabs(pos[i] - pos2[i]) / scale;
  }
  travel = sqrt((roots[T].position[0] - 2.0) * (roots[T].position[0] - 2.0) +
                (roots[T].position[1] + 1.0) * (roots[T].position[1] + 1.0));
  printf("  a character of the skeleton runtime: %d advances = stateless steps bit for bit;"
         " channels = the decode of its features, kinematics = tplvm_fk, bit for bit; its root"
         " (%.2f m from the start after %d frames) places a frame decoded alone within %.2g\n",
         T, travel, T, worst_root);
  CHECK_LE(worst_root, 1e-12, "a frame decoded from the state's root");
  assert_true(travel > 0.1);
  free(sm); free(scm);
  free(feats); free(chs); free(dec); free(one); free(pn); free(f); free(c);
}

/* ---- 12. many characters on one runtime, from several threads ------------------------ */

/* TPLVM_QUICK (sanitizers, valgrind) steps the crowd 100 frames instead of 300. */
enum { THREADS = 4, PER_THREAD = 50, CHARS = THREADS * PER_THREAD, FRAMES = 300, FRAMES_QUICK = 100 };

/* Characters [first, first + count) of a crowd on one runtime, stepped frame by frame like a
   game loop (every character once per frame); per character an FNV-1a hash of every frame's
   outputs (latent point, weights, features, channels, root, joint positions and rotations)
   and its last latent point. Runs on any thread: it touches only its own characters' slots
   and calls nothing that fails a test (err gets the first failing call's code). */
typedef struct crowd_job {
  const tplvm_runtime *rt;
  const double *x0;           /* start points, q per character */
  int first, count, frames;
  unsigned long long *hash;   /* per character */
  double *last;               /* per character, q */
  tplvm_result err;
} crowd_job;

/* FNV-1a over the bit patterns of doubles, a word at a time. */
static unsigned long long hash_doubles(unsigned long long h, const double *v, size_t n) {
  size_t i;
  for (i = 0; i < n; ++i) {
    unsigned long long u;
    memcpy(&u, &v[i], 8);
    h = (h ^ u) * 0x100000001B3ull;
  }
  return h;
}

static void *crowd_run(void *arg) {
  crowd_job *j = (crowd_job *)arg;
  const tplvm_runtime *rt = j->rt;
  size_t size = tplvm_runtime_state_size(rt);
  tplvm_runtime_info info;
  tplvm_runtime_state **st = (tplvm_runtime_state **)calloc((size_t)j->count, sizeof *st);
  void **mem = (void **)calloc((size_t)j->count, sizeof *mem);
  double *out;
  int i, t, q, m, d, nc, nj;
  size_t n_out;
  j->err = TPLVM_OK;
  if (tplvm_runtime_query(rt, &info) != TPLVM_OK || !st || !mem) {
    j->err = TPLVM_ERR_OUT_OF_MEMORY;
    free(st);
    free(mem);
    return NULL;
  }
  q = info.q; m = info.n_activities; d = info.d; nc = info.n_channels; nj = info.n_joints;
  n_out = (size_t)q + m + d + nc + 4 + 12 * (size_t)nj;
  out = (double *)malloc(n_out * sizeof(double));
  for (i = 0; i < j->count && j->err == TPLVM_OK && out; ++i) {
    tplvm_root_state root;
    tplvm_result r;
    int g = j->first + i;
    root.position[0] = 0.5 * g;
    root.position[1] = -0.25 * g;
    root.position[2] = 0.0;
    root.heading = 3.0 * g;
    mem[i] = malloc(size);
    if (!mem[i]) r = TPLVM_ERR_OUT_OF_MEMORY;
    else if ((r = tplvm_runtime_state_init(rt, mem[i], size, &st[i])) == TPLVM_OK)
      r = tplvm_runtime_state_start(rt, st[i], j->x0 + (size_t)g * q, &root);
    if (r != TPLVM_OK) j->err = r;
    j->hash[g] = FNV_BASIS;
  }
  if (!out && j->err == TPLVM_OK) j->err = TPLVM_ERR_OUT_OF_MEMORY;
  for (t = 0; t < j->frames && j->err == TPLVM_OK; ++t)
    for (i = 0; i < j->count && j->err == TPLVM_OK; ++i) {
      int g = j->first + i;
      double *x = out, *w = x + q, *f = w + m, *c = f + d, *rp = c + nc, *pos = rp + 4, *rot = pos + 3 * nj;
      tplvm_root_state root;
      tplvm_result r = tplvm_runtime_advance(rt, st[i]);
      if (r == TPLVM_OK) r = tplvm_runtime_state_frame(rt, st[i], x, w, f, nc ? c : NULL, &root);
      if (r == TPLVM_OK && nj) r = tplvm_runtime_state_fk(rt, st[i], pos, rot);
      if (r != TPLVM_OK) {
        j->err = r;
        break;
      }
      memcpy(rp, root.position, 3 * sizeof(double));
      rp[3] = root.heading;
      j->hash[g] = hash_doubles(j->hash[g], out, n_out);
      if (t == j->frames - 1) memcpy(j->last + (size_t)g * q, x, (size_t)q * sizeof(double));
    }
  for (i = 0; i < j->count; ++i) free(mem[i]);
  free(mem);
  free(st);
  free(out);
  return NULL;
}

#if TPLVM_TEST_THREADS
static double wall_ms(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}
#endif

static void test_threads(void **state) {
  const gait_fixture *G = gfitted();
  double *x0 = dalloc((size_t)CHARS * GQ), *last_seq = dalloc((size_t)CHARS * GQ);
  double *last_par = dalloc((size_t)CHARS * GQ), t_seq = 0.0, t_par = 0.0;
  unsigned long long *h_seq = (unsigned long long *)calloc(CHARS, sizeof *h_seq);
  unsigned long long *h_par = (unsigned long long *)calloc(CHARS, sizeof *h_par);
  crowd_job seq, par[THREADS];
  test_rng r = {0xc40dull};
  int i, c, k, nseq[GACT] = {0, 0}, frames = test_quick() ? FRAMES_QUICK : FRAMES;
  (void)state;
  assert_true(h_seq && h_par);
  for (i = 0; i < GSEQ; ++i) nseq[G->act[i]]++;
  /* each character near a start state of its own: activity i mod 2, one of its sequences */
  for (i = 0; i < CHARS; ++i) {
    int a = i % GACT;
    double *xi = x0 + (size_t)i * GQ;
    assert_int_equal(tplvm_runtime_start_state(G->rt, a, (i / GACT) % nseq[a], xi), TPLVM_OK);
    for (c = 0; c < GQ; ++c) xi[c] += 0.05 * G->radius * test_normal(&r);
  }
  /* the reference: every character on this thread */
  memset(&seq, 0, sizeof seq);
  seq.rt = G->rt; seq.x0 = x0; seq.first = 0; seq.count = CHARS; seq.hash = h_seq; seq.last = last_seq;
  seq.frames = frames;
#if TPLVM_TEST_THREADS
  t_seq = wall_ms();
#endif
  crowd_run(&seq);
  assert_int_equal(seq.err, TPLVM_OK);
  for (k = 0; k < THREADS; ++k) {
    memset(&par[k], 0, sizeof par[k]);
    par[k].rt = G->rt; par[k].x0 = x0; par[k].first = k * PER_THREAD; par[k].count = PER_THREAD;
    par[k].hash = h_par; par[k].last = last_par; par[k].frames = frames;
  }
#if TPLVM_TEST_THREADS
  {
    pthread_t tid[THREADS];
    t_par = wall_ms();
    t_seq = t_par - t_seq;
    for (k = 0; k < THREADS; ++k) assert_int_equal(pthread_create(&tid[k], NULL, crowd_run, &par[k]), 0);
    for (k = 0; k < THREADS; ++k) assert_int_equal(pthread_join(tid[k], NULL), 0);
    t_par = wall_ms() - t_par;
  }
#else
  for (k = 0; k < THREADS; ++k) crowd_run(&par[k]);
#endif
  for (k = 0; k < THREADS; ++k) assert_int_equal(par[k].err, TPLVM_OK);
  for (i = 0; i < CHARS; ++i)
    if (h_seq[i] != h_par[i]) fail_msg("character %d: its frames differ across threads", i);
  assert_memory_equal(last_seq, last_par, (size_t)CHARS * GQ * sizeof(double));
  /* the characters are not all alike */
  for (i = 1, k = 0; i < CHARS; ++i) k += h_seq[i] != h_seq[0];
  assert_int_equal(k, CHARS - 1);
#if TPLVM_TEST_THREADS
  printf("  %d characters x %d frames on one runtime (advance, frame, channels, kinematics):"
         " %d threads of %d give every frame bit-identical to one thread (%.0f ms on %d threads,"
         " %.0f ms on one)\n", CHARS, frames, THREADS, PER_THREAD, t_par, THREADS, t_seq);
#else
  printf("  %d characters x %d frames on one runtime: built without threads"
         " (TPLVM_TEST_THREADS=0), the %d groups of %d one after another, bit-identical\n",
         CHARS, frames, THREADS, PER_THREAD);
  (void)t_seq; (void)t_par;
#endif
  free(x0); free(last_seq); free(last_par); free(h_seq); free(h_par);
}

/* ---- 13. the skeleton runtime's files: sections, truncations, flips -------------------- */

static void test_skeleton_files(void **state) {
  const gait_fixture *G = gfitted();
  const fixture *F = fitted();
  const rt_layout *L = &G->lay;
  piece core = sec_piece(G->buf, L, S_CORE), strt = sec_piece(G->buf, L, S_STRT),
        meta = sec_piece(G->buf, L, S_META), feat = sec_piece(G->buf, L, S_FEAT),
        skel = sec_piece(G->buf, L, S_SKEL), p[6];
  unsigned char *b, *fw;
  size_t size, at;
  unsigned long counts[6];
  int kinds_seen[B_KINDS] = {0}, codes[64] = {0}, accepted[B_KINDS] = {0}, i, taken;
  int loaded = 0, refused = 0, nonfinite = 0;
  size_t structural;
  tplvm_runtime *rt;
  test_rng r = {0x5ce1ull};
  (void)state;
  /* sections: a skeleton needs its mapping (and that mapping must be the model's data); each
     once */
#define GSECTIONS(want, ...)                                                 \
  do {                                                                       \
    const piece list_[] = {__VA_ARGS__};                                     \
    b = build_file(2, list_, (int)(sizeof list_ / sizeof list_[0]), &size);  \
    assert_int_equal(load_bad(b, size), (want));                             \
    free(b);                                                                 \
  } while (0)
  GSECTIONS(TPLVM_ERR_CORRUPT, core, strt, meta, skel);
  GSECTIONS(TPLVM_ERR_CORRUPT, core, strt, meta, feat, feat, skel);
  GSECTIONS(TPLVM_ERR_CORRUPT, core, strt, meta, feat, skel, skel);
  GSECTIONS(TPLVM_ERR_CORRUPT, feat, core, strt, meta, skel);
  GSECTIONS(TPLVM_ERR_CORRUPT, sec_piece(F->buf, &F->lay, S_CORE), sec_piece(F->buf, &F->lay, S_STRT),
            sec_piece(F->buf, &F->lay, S_META), feat);
#undef GSECTIONS
  /* the file of a runtime made without a skeleton */
  p[0] = core; p[1] = strt; p[2] = meta; p[3] = feat;
  b = build_file(2, p, 4, &size);
  rt = load_good(b, size);
  check_taken(rt, G->rt, W_STRT | W_META | W_FEAT, G->x, 10);
  tplvm_runtime_destroy(rt);
  free(b);
  p[3] = skel; p[4] = feat;
  b = build_file(2, p, 5, &size);
  taken = lenient(b, size, G->rt, W_ALL, G->x, 10, "SKEL before FEAT");
  free(b);
  /* every truncation, as cut and resealed; then flips */
  truncations(G->buf, G->size, L, G->rt, G->x, 5, counts);
  assert_int_equal(counts[0] + counts[3], 0);
  assert_true(counts[4] >= 2); /* the files of runtimes without a mapping, without a skeleton */
  flips(G->buf, G->size, L, 1000, 0x6a17ull, G->rt, G->x, accepted, codes, kinds_seen, &structural);
  for (i = 0; i < B_KINDS; ++i)
    if (i != B_FLAG && i != B_SACT && i != B_KSTRUCT && i != B_TAG && accepted[i])
      fail_msg("%d resealed flips of %s bytes loaded", accepted[i], kind_name(i));
  /* resealed flips inside the mapping and the skeleton: refused, or a file the writer could
     make whose characters step to finite frames (or are refused with NOT_FINITE) */
  fw = balloc(G->size);
  memcpy(fw, G->buf, G->size);
  for (i = 0; i < 1500; ++i) {
    unsigned char x = 0;
    tplvm_result res;
    at = L->body[S_FEAT] + (size_t)(test_uniform(&r) * (L->len[S_FEAT] + L->len[S_SKEL] + 12));
    if (at >= L->sec[S_SKEL] && at < L->body[S_SKEL]) continue; /* SKEL's header: above */
    while (!x) x = (unsigned char)(test_uniform(&r) * 256);
    fw[at] ^= x;
    test_reseal(fw, G->size);
    res = tplvm_runtime_load(NULL, fw, G->size, &rt);
    if (res == TPLVM_OK) {
      size_t s2;
      unsigned char *b2 = test_runtime_saved(rt, &s2);
      tplvm_runtime_info info;
      void *mem;
      tplvm_runtime_state *st;
      double out[GQ + GACT], *ch, pos[3 * GMAXJ], rot[9 * GMAXJ];
      int k;
      assert_int_equal(tplvm_runtime_query(rt, &info), TPLVM_OK);
      if (s2 != G->size || memcmp(b2, fw, s2)) fail_msg("a resealed flip at %lu loaded but saves other bytes", (unsigned long)at);
      ch = dalloc((size_t)info.n_channels);
      mem = balloc(tplvm_runtime_state_size(rt));
      memset(mem, 0xFF, tplvm_runtime_state_size(rt)); /* NaN wherever nothing is written */
      assert_int_equal(tplvm_runtime_state_init(rt, mem, tplvm_runtime_state_size(rt), &st), TPLVM_OK);
      for (k = 0; k < 3; ++k) {
        tplvm_result ra = tplvm_runtime_advance(rt, st);
        assert_true(ra == TPLVM_OK || ra == TPLVM_ERR_NOT_FINITE);
        assert_int_equal(tplvm_runtime_state_frame(rt, st, out, out + GQ, NULL, ch, NULL), TPLVM_OK);
        assert_int_equal(tplvm_runtime_state_fk(rt, st, pos, rot), TPLVM_OK);
        if (ra == TPLVM_OK && !(all_finite(ch, (size_t)info.n_channels) &&
                                all_finite(pos, 3 * (size_t)info.n_joints) &&
                                all_finite(rot, 9 * (size_t)info.n_joints)))
          nonfinite++;
      }
      free(ch);
      free(mem);
      free(b2);
      tplvm_runtime_destroy(rt);
      loaded++;
    } else {
      assert_true(res == TPLVM_ERR_CORRUPT || res == TPLVM_ERR_TRUNCATED);
      refused++;
    }
    fw[at] ^= x;
  }
  test_reseal(fw, G->size);
  assert_memory_equal(fw, G->buf, G->size);
  free(fw);
  printf("  skeleton runtime file (%lu bytes): a skeleton without or before its mapping, doubled"
         " sections, a mapping of another model: corrupt (SKEL before FEAT %s); truncations as"
         " cut: %lu truncated, %lu checksum; resealed: truncated inside sections, the files"
         " without skeleton, without mapping taken\n  %d flips as made, all rejected; resealed"
         " flips inside FEAT and SKEL: %d refused, %d loaded (%d frames with OK and a non-finite"
         " output)\n", (unsigned long)G->size, taken ? "taken" : "corrupt", counts[1], counts[2],
         1000 + 2 * (int)structural, refused, loaded, nonfinite);
  assert_int_equal(nonfinite, 0);
}

/* The mapping's layout behind the checksum: the root's channels (kind 3) must be exactly the
   six that the root's description (pos_at, rot_at) writes, each once, or decoding leaves a
   channel unwritten. Two mappings that break this, resealed: a seventh root channel, and two
   root positions written to one channel. Each must be refused; loaded, a state in memory of
   0xFF bytes (NaN) shows the channel decoding did not write. */
static void test_feature_root_channels(void **state) {
  const gait_fixture *G = gfitted();
  const rt_layout *L = &G->lay;
  const size_t feat = L->body[S_FEAT], kind = feat + 160 + 4 * (size_t)G->nj;
  const int cch = G->mo[0]->joints[1].first_channel; /* the first joint after the root */
  unsigned char *fw = balloc(G->size);
  tplvm_result res[2];
  int unwritten[2] = {-1, -1}, ch_of[2], k;
  (void)state;
  for (k = 0; k < 2; ++k) {
    tplvm_runtime *rt;
    memcpy(fw, G->buf, G->size);
    if (k == 0) {
      assert_true(fw[kind + cch] == 1 || fw[kind + cch] == 2); /* a kept channel */
      fw[kind + cch] = 3;
      ch_of[0] = cch;
    } else {
      ch_of[1] = (int)test_rd32(fw + feat + 28 + 12); /* pos_at[1] := pos_at[0] */
      assert_int_equal(fw[kind + ch_of[1]], 3);
      test_wr32(fw + feat + 28 + 12, test_rd32(fw + feat + 28));
    }
    test_reseal(fw, G->size);
    res[k] = tplvm_runtime_load(NULL, fw, G->size, &rt);
    if (res[k] == TPLVM_OK) {
      size_t ss = tplvm_runtime_state_size(rt);
      unsigned char *mem = balloc(ss);
      double *ch = dalloc((size_t)G->nch);
      tplvm_runtime_state *st;
      memset(mem, 0xFF, ss);
      assert_int_equal(tplvm_runtime_state_init(rt, mem, ss, &st), TPLVM_OK);
      assert_int_equal(tplvm_runtime_state_frame(rt, st, NULL, NULL, NULL, ch, NULL), TPLVM_OK);
      unwritten[k] = isnan(ch[ch_of[k]]);
      free(ch);
      free(mem);
      tplvm_runtime_destroy(rt);
    }
  }
  free(fw);
  for (k = 0; k < 2; ++k)
    if (res[k] != TPLVM_ERR_CORRUPT)
      print_error("a mapping with %s loads with %s; decoding %s channel %d\n", k ? "two root"
                  " positions on one channel" : "a seventh root channel (kind 3)",
                  tplvm_result_string(res[k]), unwritten[k] == 1 ? "leaves unwritten (NaN from"
                  " the state's memory)" : "writes", ch_of[k]);
  assert_true(res[0] == TPLVM_ERR_CORRUPT && res[1] == TPLVM_ERR_CORRUPT);
  printf("  a seventh root channel, two root positions on one channel: corrupt\n");
}

/* Legal values that overflow the channels: feature scales of DBL_MAX (positive and finite, as
   the layout asks). An advance whose frame leaves the finite numbers must refuse it
   (TPLVM_ERR_NOT_FINITE, the frame as it was). */
static void test_channel_overflow(void **state) {
  const gait_fixture *G = gfitted();
  const rt_layout *L = &G->lay;
  const size_t sc = L->body[S_FEAT] + L->len[S_FEAT] - 8 * (size_t)G->d; /* scale: FEAT's last */
  unsigned char *fw = balloc(G->size), *mem;
  double *ch = dalloc((size_t)G->nch), *ch0 = dalloc((size_t)G->nch), x0[GQ];
  tplvm_runtime *rt;
  tplvm_runtime_state *st;
  size_t ss;
  int i, overflowed = 0, refused = 0;
  (void)state;
  memcpy(fw, G->buf, G->size);
  for (i = 0; i < G->d; ++i) wrf(fw + sc + 8 * (size_t)i, DBL_MAX);
  test_reseal(fw, G->size);
  rt = load_good(fw, G->size);
  ss = tplvm_runtime_state_size(rt);
  mem = balloc(ss);
  /* the start frame is decoded too: with these scales a state may be refused at once */
  if (tplvm_runtime_state_init(rt, mem, ss, &st) == TPLVM_ERR_NOT_FINITE) {
    printf("  feature scales of DBL_MAX: the start frame's channels overflow, the state is refused"
           " with NOT_FINITE\n");
    free(mem); free(ch); free(ch0); free(fw);
    tplvm_runtime_destroy(rt);
    return;
  }
  assert_int_equal(tplvm_runtime_start_state(rt, 0, 0, x0), TPLVM_OK);
  {
    tplvm_result rs = tplvm_runtime_state_start(rt, st, x0, NULL);
    assert_true(rs == TPLVM_OK || rs == TPLVM_ERR_NOT_FINITE);
  }
  for (i = 0; i < 5; ++i) {
    tplvm_result ra;
    assert_int_equal(tplvm_runtime_state_frame(rt, st, NULL, NULL, NULL, ch0, NULL), TPLVM_OK);
    ra = tplvm_runtime_advance(rt, st);
    assert_int_equal(tplvm_runtime_state_frame(rt, st, NULL, NULL, NULL, ch, NULL), TPLVM_OK);
    if (ra == TPLVM_OK) {
      overflowed += !all_finite(ch, (size_t)G->nch);
    } else {
      assert_int_equal(ra, TPLVM_ERR_NOT_FINITE);
      assert_memory_equal(ch, ch0, (size_t)G->nch * sizeof(double));
      refused++;
    }
  }
  free(mem);
  free(ch);
  free(ch0);
  free(fw);
  tplvm_runtime_destroy(rt);
  if (overflowed)
    fail_msg("feature scales of DBL_MAX: %d of 5 advances returned OK with non-finite channels",
             overflowed);
  printf("  feature scales of DBL_MAX: %d of 5 advances refused with NOT_FINITE (frame kept),"
         " the others finite\n", refused);
}

/* ---- 14. allocation failures with features and skeleton -------------------------------- */

/* A character on a runtime made (with features and skeleton) allocates nothing. */
static void rt_sweep_character(tplvm_runtime *out, test_alloc *al, const rt_sweep *s) {
  tplvm_runtime_state *st;
  double pos[3 * GMAXJ], rot[9 * GMAXJ];
  void *mem;
  long calls = al->calls;
  int t;
  al->fail_at = calls + 1;
  mem = balloc(tplvm_runtime_state_size(out));
  assert_int_equal(tplvm_runtime_state_init(out, mem, tplvm_runtime_state_size(out), &st), TPLVM_OK);
  assert_int_equal(tplvm_runtime_state_start(out, st, s->x, NULL), TPLVM_OK);
  for (t = 0; t < 10; ++t) {
    assert_int_equal(tplvm_runtime_advance(out, st), TPLVM_OK);
    assert_int_equal(tplvm_runtime_state_fk(out, st, pos, rot), TPLVM_OK);
  }
  assert_int_equal(al->calls, calls);
  free(mem);
}

static void test_skeleton_alloc(void **state) {
  const gait_fixture *G = gfitted();
  unsigned char *copy = balloc(G->size), *b2 = balloc(G->size);
  char path[64];
  int stage, failures[3] = {0, 0, 0};
  tplvm_runtime_desc d = gait_desc(G);
  rt_sweep s;
  (void)state;
  memcpy(copy, G->buf, G->size);
  make_temp(path);
  write_bytes(path, G->buf, G->size);
  memset(&s, 0, sizeof s);
  s.m = G->m; s.desc = &d; s.buf = G->buf; s.copy = copy; s.size = G->size; s.path = path;
  s.b2 = b2; s.x = G->x; s.more = rt_sweep_character;
  for (stage = 0; stage < 3; ++stage) {
    s.stage = stage;
    failures[stage] = test_fail_each_alloc(TPLVM_BACKEND_DEFAULT, 40, rt_sweep_attempt, &s);
    assert_true(failures[stage] >= 4); /* the object, its arrays, the starts, mapping, skeleton */
  }
  assert_int_equal(remove(path), 0);
  printf("  with features and skeleton, allocation failures handled: create %d, load %d,"
         " load_file %d; characters on the survivors allocate nothing\n", failures[0],
         failures[1], failures[2]);
  free(copy);
  free(b2);
}

/* ---- the group --------------------------------------------------------------------------- */

static int fixture_teardown(void **state) {
  int a, s;
  (void)state;
  tplvm_runtime_destroy(FX.rt);
  tplvm_gplvm_destroy(FX.m);
  free(FX.st_mem);
  free(FX.y); free(FX.x); free(FX.buf); free(FX.lay.kind);
  if (FX.pose.xin) ref_gp_free(&FX.pose);
  for (a = 0; a < NACT; ++a) {
    if (FX.dyn[a].xin) ref_gp_free(&FX.dyn[a]);
    if (FX.sub[a].xin) ref_gp_free(&FX.sub[a]);
    free(FX.pair_in[a]);
  }
  memset(&FX, 0, sizeof FX);
  tplvm_runtime_destroy(GF.rt);
  tplvm_gplvm_destroy(GF.m);
  tplvm_features_destroy(GF.fe);
  for (s = 0; s < GSEQ; ++s) tplvm_motion_destroy(GF.mo[s]);
  free(GF.y); free(GF.x); free(GF.buf); free(GF.lay.kind);
  memset(&GF, 0, sizeof GF);
  return 0;
}

int tplvm_test_runtime(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_format),
    cmocka_unit_test(test_step_matches),
    cmocka_unit_test(test_other_model),
    cmocka_unit_test(test_roundtrip),
    cmocka_unit_test(test_version1),
    cmocka_unit_test(test_sections),
    cmocka_unit_test(test_truncation),
    cmocka_unit_test(test_flips),
    cmocka_unit_test(test_crafted),
    cmocka_unit_test(test_foreign),
    cmocka_unit_test(test_start_states),
    cmocka_unit_test(test_states),
    cmocka_unit_test(test_step_no_alloc),
    cmocka_unit_test(test_errors),
    cmocka_unit_test(test_alloc_sweeps),
    cmocka_unit_test(test_long_run),
    cmocka_unit_test(test_latent_limit),
    cmocka_unit_test(test_skeleton_runtime),
    cmocka_unit_test(test_skeleton_states),
    cmocka_unit_test(test_threads),
    cmocka_unit_test(test_skeleton_files),
    cmocka_unit_test(test_feature_root_channels),
    cmocka_unit_test(test_channel_overflow),
    cmocka_unit_test(test_skeleton_alloc),
  };
  return cmocka_run_group_tests_name("runtime", tests, NULL, fixture_teardown);
}
