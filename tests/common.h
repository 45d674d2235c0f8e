/* Shared helpers for the tplvm test suite. Each tests/test_<layer>.c defines
   int tplvm_test_<layer>(void) that runs its cmocka group and returns the failure count;
   tests/main.c calls them all. tests/impl.c holds the one TPLVM_IMPLEMENTATION. */
#ifndef TPLVM_TESTS_COMMON_H
#define TPLVM_TESTS_COMMON_H
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <stdio.h>
#include <cmocka.h>
#ifndef TPLVM_PTHREADS
#define TPLVM_PTHREADS /* tplvm_pthreads_create for test_parallel.c */
#endif
#include "tplvm.h"

/* Deterministic generator (xorshift64*), explicit state. */
typedef struct test_rng { uint64_t s; } test_rng;
static inline double test_uniform(test_rng *r) {
  r->s ^= r->s >> 12; r->s ^= r->s << 25; r->s ^= r->s >> 27;
  return (double)((r->s * 2685821657736338717ull) >> 11) * (1.0 / 9007199254740992.0);
}
static inline double test_normal(test_rng *r) {
  double u = test_uniform(r), v = test_uniform(r);
  if (u < 1e-300) u = 1e-300;
  return sqrt(-2.0 * log(u)) * cos(6.283185307179586 * v);
}

/* Blocks for test data from malloc, exactly count elements (one for 0) so ASan sees any access
   past them; a failed malloc fails the test; the caller frees. */
static inline double *dalloc(size_t count) {
  double *p = (double *)malloc((count ? count : 1) * sizeof(double));
  assert_non_null(p);
  return p;
}
static inline unsigned char *balloc(size_t count) { /* exactly count bytes (1 for 0) */
  unsigned char *p = (unsigned char *)malloc(count ? count : 1);
  assert_non_null(p);
  return p;
}
/* a[0..n) = v; whether every a[0..n) == v (a NaN is never equal) */
static inline void fill(double *a, size_t n, double v) {
  size_t i;
  for (i = 0; i < n; ++i) a[i] = v;
}
static inline int all_equal(const double *a, size_t n, double v) {
  size_t i;
  for (i = 0; i < n; ++i)
    if (!(a[i] == v)) return 0;
  return 1;
}

/* Allocator that counts live blocks and bytes and fails at the fail_at-th allocation
   (1-based; 0 never fails). */
typedef struct test_alloc {
  long calls, live, fail_at;
  size_t bytes;
} test_alloc;
static void *test_alloc_fn(size_t size, void *user) {
  test_alloc *a = (test_alloc *)user;
  size_t *p;
  a->calls++;
  if (a->fail_at && a->calls == a->fail_at) return NULL;
  p = (size_t *)malloc(size + 16);
  if (!p) return NULL;
  p[0] = size;
  a->live++;
  a->bytes += size;
  return (char *)p + 16;
}
static void test_free_fn(void *ptr, void *user) {
  test_alloc *a = (test_alloc *)user;
  size_t *p;
  if (!ptr) return;
  p = (size_t *)((char *)ptr - 16);
  a->live--;
  a->bytes -= p[0];
  free(p);
}
static inline tplvm_context test_context(test_alloc *a, tplvm_backend backend) {
  tplvm_context c;
  memset(&c, 0, sizeof c);
  memset(a, 0, sizeof *a);
  c.allocator.alloc_fn = test_alloc_fn;
  c.allocator.free_fn = test_free_fn;
  c.allocator.user_data = a;
  c.backend = backend;
  return c;
}

/* The allocation-failure sweep: attempt(ctx, al, user) runs on a fresh counting allocator (al,
   backend) whose k-th allocation fails, for k = 1, 2, ..., max_k, until an attempt succeeds.
   An attempt returns what the call under test returned: a negative result, which must be
   TPLVM_ERR_OUT_OF_MEMORY (the attempt checks its outputs were left alone), or TPLVM_OK once
   it has checked and destroyed what it made. Either way nothing may be left allocated. Fails
   the test when no attempt up to max_k succeeds; returns how many failed. */
typedef tplvm_result (*test_sweep_fn)(tplvm_context *ctx, test_alloc *al, void *user);
static inline int test_fail_each_alloc(tplvm_backend backend, long max_k, test_sweep_fn attempt,
                                   void *user) {
  long k;
  int failures = 0;
  for (k = 1; k <= max_k; ++k) {
    test_alloc al;
    tplvm_context ctx = test_context(&al, backend);
    tplvm_result r;
    al.fail_at = k;
    r = attempt(&ctx, &al, user);
    if (r < 0) {
      assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
      assert_int_equal(al.live, 0);
      failures++;
      continue;
    }
    assert_int_equal(r, TPLVM_OK);
    assert_int_equal(al.live, 0);
    return failures;
  }
  fail_msg("allocation-failure sweep: no attempt succeeded with allocations 1 to %ld failing",
           max_k);
  return failures;
}

/* The saved bytes of a runtime or a model, in a block of exactly their size (the caller frees
   it); a save that fails fails the test. */
/* Little-endian fields of the library's binary files, and their u64 FNV-1a checksum redone
   after a crafted change (the file's last 8 bytes hold it). */
static inline unsigned test_rd32(const unsigned char *p) {
  return (unsigned)p[0] | (unsigned)p[1] << 8 | (unsigned)p[2] << 16 | (unsigned)p[3] << 24;
}
static inline unsigned long long test_rd64(const unsigned char *p) {
  unsigned long long v = 0;
  int i;
  for (i = 7; i >= 0; --i) v = v << 8 | p[i];
  return v;
}
static inline void test_wr32(unsigned char *p, unsigned v) {
  int i;
  for (i = 0; i < 4; ++i) p[i] = (unsigned char)(v >> (8 * i));
}
static inline void test_wr64(unsigned char *p, unsigned long long v) {
  int i;
  for (i = 0; i < 8; ++i) p[i] = (unsigned char)(v >> (8 * i));
}
static inline void test_reseal(unsigned char *b, size_t size) {
  unsigned long long h = 0xCBF29CE484222325ull;
  size_t i;
  for (i = 0; i < size - 8; ++i) h = (h ^ b[i]) * 0x100000001B3ull;
  test_wr64(b + size - 8, h);
}

static inline unsigned char *test_runtime_saved(const tplvm_runtime *rt, size_t *size) {
  unsigned char *b;
  assert_int_equal(tplvm_runtime_save(rt, NULL, 0, size), TPLVM_OK);
  b = balloc(*size);
  assert_int_equal(tplvm_runtime_save(rt, b, *size, size), TPLVM_OK);
  return b;
}
static inline unsigned char *test_model_saved(const tplvm_gplvm *m, size_t *size) {
  unsigned char *b;
  assert_int_equal(tplvm_gplvm_save(m, NULL, 0, size), TPLVM_OK);
  b = balloc(*size);
  assert_int_equal(tplvm_gplvm_save(m, b, *size, size), TPLVM_OK);
  return b;
}

/* Data folder (TPLVM_DATA, default ../shared/data); NULL path when a file is missing. */
static inline const char *test_data_dir(void) {
  const char *d = getenv("TPLVM_DATA");
  return d && *d ? d : "../shared/data";
}
/* rows x cols whitespace-separated numbers of a text file into out (1), or 0 when the file is
   missing or short. */
static inline int test_read_matrix(const char *path, int rows, int cols, double *out) {
  FILE *f = fopen(path, "r");
  int i;
  if (!f) return 0;
  for (i = 0; i < rows * cols; ++i)
    if (fscanf(f, "%lf", &out[i]) != 1) {
      fclose(f);
      return 0;
    }
  fclose(f);
  return 1;
}
/* The CMU BVH file DATA/cmu/bvh/<name>.bvh, or NULL with a message when the data folder does
   not have it; a file that is there but does not parse fails the test. */
static inline tplvm_motion *test_load_cmu_bvh(const char *name) {
  char path[1024];
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  FILE *f;
  snprintf(path, sizeof path, "%s/cmu/bvh/%s.bvh", test_data_dir(), name);
  f = fopen(path, "rb");
  if (!f) {
    printf("  %s not found; skipped (set TPLVM_DATA to the data folder)\n", path);
    return NULL;
  }
  fclose(f);
  if (tplvm_bvh_load_file(NULL, path, &m, &e) != TPLVM_OK)
    fail_msg("%s: line %d: %s", path, e.line, e.what);
  return m;
}
/* TPLVM_QUICK=1 (sanitizer and valgrind runs) shrinks the slow cases. */
static inline int test_quick(void) {
  const char *q = getenv("TPLVM_QUICK");
  return q && *q == '1';
}

int tplvm_test_linalg(void);
int tplvm_test_parallel(void); /* tests/test_parallel.c */
int tplvm_test_kernels(void);
int tplvm_test_optim(void);
int tplvm_test_gplvm(void);
int tplvm_test_errors(void);
int tplvm_test_gpdm(void);
int tplvm_test_infer(void);
int tplvm_test_runtime(void);
int tplvm_test_lle(void);
int tplvm_test_bc(void);
int tplvm_test_phase(void);
int tplvm_test_bvh(void);
int tplvm_test_asf(void);
int tplvm_test_crosscheck(void);
int tplvm_test_topology(void);
int tplvm_test_fk(void);
int tplvm_test_features(void);
int tplvm_test_animate(void);
int tplvm_test_modelfile(void);
#endif
