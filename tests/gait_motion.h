/* The procedural gait of examples/gait.h as a parsed BVH motion, for the test groups that
   need a skeleton with its motion (30 frames per second). */
#ifndef TPLVM_TESTS_GAIT_MOTION_H
#define TPLVM_TESTS_GAIT_MOTION_H
#include "common.h"
#include "../examples/gait.h"

/* frames of style st from phase phase0 with angle noise (degrees, seeded by seed); lc, rc
   (optional, frames): gait_generate's heel-strike flags. Allocated with ctx. */
static inline tplvm_motion *test_gait_motion(const tplvm_context *ctx, const gait_style *st,
                                             int frames, unsigned long long seed, double phase0,
                                             double noise, int *lc, int *rc) {
  gait_params gp;
  double *ch = (double *)malloc(sizeof(double) * (size_t)frames * GAIT_CHANNELS);
  size_t len;
  char *buf;
  tplvm_motion *m = NULL;
  tplvm_parse_info err;
  assert_non_null(ch);
  memset(&gp, 0, sizeof gp);
  gp.fps = 30.0;
  gp.frames = frames;
  gp.seed = seed;
  gp.noise = noise;
  gp.phase0 = phase0;
  assert_int_equal(gait_generate(st, &gp, ch, NULL, lc, rc), 0);
  len = gait_to_bvh(ch, frames, 30.0, NULL, 0);
  buf = (char *)malloc(len + 1);
  assert_non_null(buf);
  assert_int_equal((int)gait_to_bvh(ch, frames, 30.0, buf, len + 1), (int)len);
  if (tplvm_bvh_load(ctx, buf, len, &m, &err) != TPLVM_OK)
    fail_msg("gait BVH: line %d: %s", err.line, err.what);
  free(buf);
  free(ch);
  return m;
}
#endif
