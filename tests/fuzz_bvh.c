/* libFuzzer target for the BVH parser: any input must give TPLVM_OK or a clean error code,
   never a crash, a leak or an out-of-bounds read (run under ASan by make fuzz-bvh). Writer and
   reader must be inverse on what parses: written in the skeleton's own channels and read back
   it is the same motion to the bit (and writes the same bytes); written portable (when the
   writer takes it) and read back, every frame's forward kinematics agree. */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include <stdint.h>
#include <stdlib.h>
#include "fuzz_motion.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  tplvm_motion *b = NULL, *c;
  tplvm_parse_info e;
  char *copy = (char *)malloc(size ? size : 1), *w, *w2; /* exactly sized: ASan sees any overread */
  size_t n, n2;
  if (!copy) return 0;
  memcpy(copy, data, size);
  if (tplvm_bvh_load(NULL, copy, size, &b, &e) == TPLVM_OK) {
    if ((w = write_bvh(b, TPLVM_BVH_OWN_CHANNELS, &n)) != NULL) {
      c = read_back(w, n);
      same_motion(b, c);
      w2 = write_bvh(c, TPLVM_BVH_OWN_CHANNELS, &n2);
      if (!w2 || n2 != n || memcmp(w, w2, n)) abort();
      free(w2);
      tplvm_motion_destroy(c);
      free(w);
    } else {
      abort(); /* the skeleton's own layout always writes */
    }
    if ((w = write_bvh(b, TPLVM_BVH_PORTABLE, &n)) != NULL) {
      c = read_back(w, n);
      same_fk(b, c);
      tplvm_motion_destroy(c);
      free(w);
    }
    tplvm_motion_destroy(b);
  }
  free(copy);
  return 0;
}
