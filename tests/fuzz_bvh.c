/* libFuzzer target for the BVH parser: any input must give TPLVM_OK or a clean error code,
   never a crash, a leak or an out-of-bounds read (run under ASan by make fuzz-bvh). A parsed
   file must also write and read back. */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include <stdint.h>
#include <stdlib.h>

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  tplvm_motion *b = NULL, *c = NULL;
  tplvm_parse_error e;
  char *copy = (char *)malloc(size ? size : 1); /* exactly sized: ASan sees any overread */
  size_t n;
  if (!copy) return 0;
  memcpy(copy, data, size);
  if (tplvm_bvh_parse(NULL, copy, size, &b, &e) == TPLVM_OK) {
    if (tplvm_bvh_write(b, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &n) == TPLVM_OK) {
      char *w = (char *)malloc(n ? n : 1);
      if (w && tplvm_bvh_write(b, TPLVM_BVH_OWN_CHANNELS, w, n, &n) == TPLVM_OK &&
          tplvm_bvh_parse(NULL, w, n, &c, NULL) != TPLVM_OK)
        abort(); /* what the writer wrote must read back */
      tplvm_motion_destroy(c);
      free(w);
    }
    tplvm_motion_destroy(b);
  }
  free(copy);
  return 0;
}
