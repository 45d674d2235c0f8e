/* Shared by the motion fuzz targets: write a motion as BVH, read it back, compare. A failure
   aborts (libFuzzer reports it with the input). */
#ifndef TPLVM_FUZZ_MOTION_H
#define TPLVM_FUZZ_MOTION_H
#include <stdlib.h>
#include <string.h>

static char *write_bvh(const tplvm_motion *m, unsigned flags, size_t *n) {
  char *w;
  if (tplvm_bvh_save(m, flags, NULL, 0, n) != TPLVM_OK) return NULL;
  w = (char *)malloc(*n ? *n : 1);
  if (!w) abort();
  if (tplvm_bvh_save(m, flags, w, *n, n) != TPLVM_OK) abort(); /* the size it gave is enough */
  return w;
}

static tplvm_motion *read_back(const char *w, size_t n) {
  tplvm_motion *c = NULL;
  if (tplvm_bvh_load(NULL, w, n, &c, NULL) != TPLVM_OK) abort(); /* what it wrote reads back */
  return c;
}

static void same_motion(const tplvm_motion *a, const tplvm_motion *b) {
  int j, k;
  if (a->n_joints != b->n_joints || a->n_channels != b->n_channels || a->n_frames != b->n_frames ||
      a->frame_time != b->frame_time)
    abort();
  for (j = 0; j < a->n_joints; ++j) {
    const tplvm_joint *x = &a->joints[j], *y = &b->joints[j];
    if (strcmp(x->name, y->name) || x->parent != y->parent || x->n_channels != y->n_channels ||
        x->first_channel != y->first_channel || x->has_end != y->has_end)
      abort();
    for (k = 0; k < x->n_channels; ++k)
      if (x->channel[k] != y->channel[k]) abort();
    if (memcmp(x->offset, y->offset, sizeof x->offset) ||
        (x->has_end && memcmp(x->end_offset, y->end_offset, sizeof x->end_offset)))
      abort();
  }
  if (memcmp(a->motion, b->motion, (size_t)a->n_frames * (size_t)a->n_channels * sizeof(double)))
    abort();
}

/* Forward kinematics of the first 32 frames agree (relative to the frame's extent). */
static void same_fk(const tplvm_motion *a, const tplvm_motion *b) {
  size_t np = 3u * (size_t)a->n_joints;
  double *pa = (double *)malloc(5 * np * sizeof(double)), *pb = pa + np, *rot = pb + np;
  int f, i;
  if (!pa || a->n_joints != b->n_joints) abort();
  for (f = 0; f < a->n_frames && f < 32; ++f) {
    double big = 1.0;
    if (tplvm_fk(a, a->motion + (size_t)f * a->n_channels, pa, rot) != TPLVM_OK) continue;
    if (tplvm_fk(b, b->motion + (size_t)f * b->n_channels, pb, rot) != TPLVM_OK) abort();
    for (i = 0; i < (int)np; ++i) big = fabs(pa[i]) > big ? fabs(pa[i]) : big;
    for (i = 0; i < (int)np; ++i)
      if (!(fabs(pa[i] - pb[i]) <= 1e-9 * big)) abort();
  }
  free(pa);
}

#endif
