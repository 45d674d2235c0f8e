/* libFuzzer target for the runtime-model loader: any bytes give a clean error code or a
   runtime whose characters step to finite frames; never a crash or an out-of-bounds read.
   The loader checks the checksum first, so mutated inputs would almost all stop there: the
   input's last 8 bytes are replaced by the FNV-1a checksum of the bytes before them, which
   takes every input on to the validation of the header, the sections and their values. */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static int finite_all(const double *v, size_t n) {
  size_t i;
  for (i = 0; i < n; ++i)
    if (!isfinite(v[i])) return 0;
  return 1;
}

/* A character on rt: three frames; abort() when a frame reported OK has a non-finite output
   (the advance is documented to refuse those with TPLVM_ERR_NOT_FINITE). */
static void step_character(const tplvm_runtime *rt) {
  tplvm_runtime_info info;
  tplvm_runtime_state *st = NULL;
  size_t size;
  void *mem;
  double *x, *w, *f, *ch, *pos, *rot;
  int t;
  if (tplvm_runtime_query(rt, &info) != TPLVM_OK) abort();
  size = tplvm_runtime_state_size(rt);
  if (size != info.state_bytes) abort();
  mem = malloc(size); /* exactly the size asked for, so ASan sees any access past it */
  x = (double *)malloc(sizeof(double) * ((size_t)info.q + info.n_activities + info.d +
                                         info.n_channels + 12 * (size_t)info.n_joints + 1));
  if (!mem || !x) {
    free(mem);
    free(x);
    return;
  }
  w = x + info.q;
  f = w + info.n_activities;
  ch = f + info.d;
  pos = ch + info.n_channels;
  rot = pos + 3 * (size_t)info.n_joints;
  { /* a start frame out of the finite numbers is refused: nothing to step then */
    tplvm_result r0 = tplvm_runtime_state_init(rt, mem, size, &st);
    if (r0 == TPLVM_ERR_NOT_FINITE) {
      free(x);
      free(mem);
      return;
    }
    if (r0 != TPLVM_OK) abort();
  }
  for (t = 0; t < 3; ++t) {
    tplvm_result r = tplvm_runtime_advance(rt, st);
    if (r == TPLVM_ERR_NOT_FINITE) continue;
    if (r != TPLVM_OK) abort();
    if (tplvm_runtime_state_frame(rt, st, x, w, f, info.has_features ? ch : NULL, NULL) != TPLVM_OK)
      abort();
    if (!finite_all(x, (size_t)info.q) || !finite_all(w, (size_t)info.n_activities) ||
        !finite_all(f, (size_t)info.d) || !finite_all(ch, (size_t)info.n_channels))
      abort();
    if (info.has_skeleton) {
      if (tplvm_runtime_state_fk(rt, st, pos, rot) != TPLVM_OK) abort();
      if (!finite_all(pos, 3 * (size_t)info.n_joints) || !finite_all(rot, 9 * (size_t)info.n_joints))
        abort();
    }
  }
  free(x);
  free(mem);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  tplvm_runtime *rt = NULL;
  unsigned char *copy = (unsigned char *)malloc(size ? size : 1); /* exactly size bytes */
  if (!copy) return 0;
  if (size) memcpy(copy, data, size);
  if (size >= 20) { /* magic, version and checksum fit: reseal */
    unsigned long long h = 0xCBF29CE484222325ull;
    size_t i;
    for (i = 0; i < size - 8; ++i) h = (h ^ copy[i]) * 0x100000001B3ull;
    for (i = 0; i < 8; ++i) copy[size - 8 + i] = (unsigned char)(h >> (8 * i));
  }
  if (tplvm_runtime_load(NULL, copy, size, &rt) == TPLVM_OK) {
    step_character(rt);
    tplvm_runtime_destroy(rt);
  }
  free(copy);
  return 0;
}
