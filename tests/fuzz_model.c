/* libFuzzer target for the model-file loader (tplvm_gplvm_load) and the feature-mapping
   loader (tplvm_features_load): any bytes give a clean error code or an object that works;
   never a crash, a leak or an out-of-bounds read (run under ASan by make fuzz-model). The
   checksum is recomputed over the mutated bytes first, so that mutations reach the checks
   behind it instead of stopping there. Writer and reader are inverse: what loads saves, loads
   back and saves to the same bytes; a loaded model predicts finite means. */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include <stdint.h>
#include <stdlib.h>

/* save, load the bytes back, save again: the same bytes (abort otherwise) */
static void save_load_save(const void *obj, int is_model) {
  size_t n = 0, n2 = 0;
  unsigned char *a, *b;
  void *back = NULL;
  tplvm_result r = is_model ? tplvm_gplvm_save((const tplvm_gplvm *)obj, NULL, 0, &n)
                            : tplvm_features_save((const tplvm_features *)obj, NULL, 0, &n);
  if (r != TPLVM_OK || !(a = (unsigned char *)malloc(2 * n))) abort();
  b = a + n;
  r = is_model ? tplvm_gplvm_save((const tplvm_gplvm *)obj, a, n, &n)
               : tplvm_features_save((const tplvm_features *)obj, a, n, &n);
  if (r != TPLVM_OK) abort();
  r = is_model ? tplvm_gplvm_load(NULL, a, n, (tplvm_gplvm **)&back)
               : tplvm_features_load(NULL, a, n, (tplvm_features **)&back);
  if (r != TPLVM_OK) abort(); /* what was saved loads */
  r = is_model ? tplvm_gplvm_save((const tplvm_gplvm *)back, b, n, &n2)
               : tplvm_features_save((const tplvm_features *)back, b, n, &n2);
  if (r != TPLVM_OK || n2 != n || memcmp(a, b, n)) abort();
  if (is_model) tplvm_gplvm_destroy((tplvm_gplvm *)back);
  else tplvm_features_destroy((tplvm_features *)back);
  free(a);
}

static void reseal(unsigned char *p, size_t n) {
  unsigned long long h = 0xCBF29CE484222325ull;
  size_t i;
  if (n < 20) return;
  for (i = 0; i + 8 < n; ++i) h = (h ^ p[i]) * 0x100000001B3ull;
  for (i = 0; i < 8; ++i) p[n - 8 + i] = (unsigned char)(h >> (8 * i));
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  unsigned char *copy = (unsigned char *)malloc(size ? size : 1); /* exactly sized */
  tplvm_gplvm *m = NULL;
  tplvm_features *f = NULL;
  if (!copy) return 0;
  memcpy(copy, data, size);
  reseal(copy, size);
  if (tplvm_gplvm_load(NULL, copy, size, &m) == TPLVM_OK) {
    int np = tplvm_gplvm_num_params(m);
    double *p = (double *)malloc(sizeof(double) * (size_t)np), *g = (double *)malloc(sizeof(double) * (size_t)np), v;
    if (p && g && tplvm_gplvm_get_params(m, p) == TPLVM_OK) {
      tplvm_result r = tplvm_gplvm_objective(m, p, &v, g);
      if (r == TPLVM_OK && !(v == v)) abort(); /* a loaded model evaluates to a number or a code */
    }
    free(p);
    free(g);
    {
      int q = m->q, d = m->d, i;
      size_t nq = (size_t)m->n * q;
      double *x = (double *)malloc(sizeof(double) * (nq + (size_t)d));
      if (x && tplvm_gplvm_latent(m, x, (size_t)q) == TPLVM_OK &&
          tplvm_gplvm_predict(m, 1, x, (size_t)q, x + nq, (size_t)d, NULL, 0) == TPLVM_OK)
        for (i = 0; i < d; ++i)
          if (!(fabs(x[nq + i]) <= DBL_MAX)) abort(); /* predicted OK: finite */
      free(x);
    }
    save_load_save(m, 1);
    tplvm_gplvm_destroy(m);
  }
  if (tplvm_features_load(NULL, copy, size, &f) == TPLVM_OK) {
    save_load_save(f, 0);
    tplvm_features_destroy(f);
  }
  free(copy);
  return 0;
}
