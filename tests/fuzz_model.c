/* libFuzzer target for the model-file loader (tplvm_gplvm_load) and the feature-mapping
   loader (tplvm_features_load): any bytes give a clean error code or an object that works;
   never a crash, a leak or an out-of-bounds read (run under ASan by make fuzz-model). The
   checksum is recomputed over the mutated bytes first, so that mutations reach the checks
   behind it instead of stopping there. */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include <stdint.h>
#include <stdlib.h>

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
    tplvm_gplvm_destroy(m);
  }
  if (tplvm_features_load(NULL, copy, size, &f) == TPLVM_OK) tplvm_features_destroy(f);
  free(copy);
  return 0;
}
