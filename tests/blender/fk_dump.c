/* fk_dump: the library's side of the Blender import check (tests/blender/check_blender.sh).

     fk_dump positions FILE.bvh
       Loads FILE.bvh and prints the world position of every joint from tplvm_fk at the first,
       middle (n_frames / 2) and last frame, one line per joint per frame:
         FRAME NAME X Y Z                       (frame index from 0, %.17g)
       after one header line:
         # frames N joints J height H
       H is the rest pose's (every channel 0) largest extent along X, Y or Z, max - min of the
       joints' coordinates: a size that does not depend on the motion, so that the check's
       tolerance (a fraction of H) is the same for every frame and take of one skeleton, and
       that is the standing skeleton's height whichever axis is up (BVH files do not say; the
       extent along Y alone would be the shoulder width of a Z-up skeleton). Blender's single
       precision error grows with the distance from the origin, so a take that ends hundreds
       of heights away could exceed the tolerance on rounding alone.

     fk_dump asf2bvh SKEL.asf MOTION.amc OUT.bvh [keep|m|cm]
       Converts an ASF/AMC take to BVH the way a user of the library would: load both, convert
       with tplvm_motion_to_bvh, write with tplvm_bvh_save_file.

   Build: cc -std=c99 -O2 -I. tests/blender/fk_dump.c -o build/fk_dump -lm */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* The writer's options, each set in one place: the defaults, what a user gets without asking
   for anything (portable channel layout, the motion's own length unit). */
static tplvm_result save_bvh(const tplvm_motion *m, const char *path) {
  return tplvm_bvh_save_file(m, TPLVM_BVH_PORTABLE, path);
}

static tplvm_result to_bvh(const tplvm_motion *m, tplvm_length_unit unit, tplvm_motion **out) {
  return tplvm_motion_to_bvh(&m->ctx, m, unit, out);
}

static int fail(const char *what, const char *path, tplvm_result r, const tplvm_parse_info *e) {
  fprintf(stderr, "fk_dump: %s %s: %s", what, path, tplvm_result_string(r));
  if (e && e->line > 0) fprintf(stderr, " (line %d: %s)", e->line, e->what);
  fprintf(stderr, "\n");
  return 1;
}

static void print_frame(int f, const tplvm_motion *m, const double *pos) {
  int j;
  for (j = 0; j < m->n_joints; ++j)
    printf("%d %s %.17g %.17g %.17g\n", f, m->joints[j].name, pos[3 * j], pos[3 * j + 1],
           pos[3 * j + 2]);
}

static int positions(const char *path) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  tplvm_result r;
  double *pos, *rot, *zero, lo, hi;
  int frames[3], k, j, status = 0;
  if ((r = tplvm_bvh_load_file(NULL, path, &m, &e)) < 0) return fail("cannot load", path, r, &e);
  pos = (double *)malloc((size_t)m->n_joints * 12 * sizeof(double));
  zero = (double *)calloc((size_t)m->n_channels + 1, sizeof(double));
  if (!pos || !zero) {
    fprintf(stderr, "fk_dump: out of memory\n");
    free(pos);
    free(zero);
    tplvm_motion_destroy(m);
    return 1;
  }
  rot = pos + 3 * (size_t)m->n_joints;
  if ((r = tplvm_fk(m, zero, pos, rot)) < 0) {
    status = fail("forward kinematics of the rest pose of", path, r, NULL);
  } else {
    double size = 0.0;
    for (k = 0; k < 3; ++k) {
      lo = hi = pos[k];
      for (j = 1; j < m->n_joints; ++j) {
        if (pos[3 * j + k] < lo) lo = pos[3 * j + k];
        if (pos[3 * j + k] > hi) hi = pos[3 * j + k];
      }
      if (hi - lo > size) size = hi - lo;
    }
    printf("# frames %d joints %d height %.17g\n", m->n_frames, m->n_joints, size);
    frames[0] = 0;
    frames[1] = m->n_frames / 2;
    frames[2] = m->n_frames - 1;
    for (k = 0; k < 3 && m->n_frames > 0; ++k) {
      if (k > 0 && frames[k] == frames[k - 1]) continue; /* short takes: each frame once */
      r = tplvm_fk(m, m->motion + (size_t)frames[k] * m->n_channels, pos, rot);
      if (r < 0) {
        status = fail("forward kinematics of", path, r, NULL);
        break;
      }
      print_frame(frames[k], m, pos);
    }
  }
  free(pos);
  free(zero);
  tplvm_motion_destroy(m);
  return status;
}

static int asf2bvh(const char *asf, const char *amc, const char *out, tplvm_length_unit unit) {
  tplvm_motion *s = NULL, *m = NULL, *b = NULL;
  tplvm_parse_info e;
  tplvm_result r;
  int status = 0;
  if ((r = tplvm_asf_load_file(NULL, asf, &s, &e)) < 0) return fail("cannot load", asf, r, &e);
  if ((r = tplvm_amc_load_file(&s->ctx, s, amc, &m, &e)) < 0) status = fail("cannot load", amc, r, &e);
  else if ((r = to_bvh(m, unit, &b)) < 0) status = fail("cannot convert", amc, r, NULL);
  else if ((r = save_bvh(b, out)) < 0) status = fail("cannot write", out, r, NULL);
  tplvm_motion_destroy(b);
  tplvm_motion_destroy(m);
  tplvm_motion_destroy(s);
  return status;
}

/* Read any BVH and write it back in the default (portable) form. */
static int resave(const char *in, const char *out) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  tplvm_result r;
  int status = 0;
  if ((r = tplvm_bvh_load_file(NULL, in, &m, &e)) < 0) return fail("cannot load", in, r, &e);
  if ((r = save_bvh(m, out)) < 0) status = fail("cannot write", out, r, NULL);
  tplvm_motion_destroy(m);
  return status;
}

int main(int argc, char **argv) {
  if (argc == 3 && strcmp(argv[1], "positions") == 0) return positions(argv[2]);
  if ((argc == 5 || argc == 6) && strcmp(argv[1], "asf2bvh") == 0) {
    const char *u = argc == 6 ? argv[5] : "keep";
    tplvm_length_unit unit = !strcmp(u, "m") ? TPLVM_UNIT_METRES
                           : !strcmp(u, "cm") ? TPLVM_UNIT_CENTIMETRES : TPLVM_UNIT_KEEP;
    return asf2bvh(argv[2], argv[3], argv[4], unit);
  }
  if (argc == 4 && strcmp(argv[1], "resave") == 0) return resave(argv[2], argv[3]);
  fprintf(stderr, "usage: fk_dump positions FILE.bvh\n"
                  "       fk_dump asf2bvh SKEL.asf MOTION.amc OUT.bvh [keep|m|cm]\n"
                  "       fk_dump resave IN.bvh OUT.bvh\n");
  return 2;
}
