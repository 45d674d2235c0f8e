/* libFuzzer target for the ASF and AMC readers: any input must give TPLVM_OK or a clean error
   code, never a crash, a leak or an out-of-bounds read (run under ASan by make fuzz-asf). The
   input is an ASF, a NUL byte, then an AMC for it (without a NUL: the whole input is tried as
   both, the AMC against a fixed small skeleton). What parses must hold together: joints depth
   first, channels consecutive, finite values; and converted to BVH, written (when the writer
   takes its names) and read back, it has the same forward kinematics. */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include <stdint.h>
#include <stdlib.h>
#include "fuzz_motion.h"

static const char FIXED[] =
    ":root\n order TX TY TZ RX RY RZ\n:bonedata\n"
    " begin\n name a\n direction 0 1 0\n length 1\n axis 0 0 0 XYZ\n dof rx ry rz\n end\n"
    " begin\n name b\n direction 1 0 0\n length 2\n axis 0 0 90 XYZ\n dof rx\n end\n"
    ":hierarchy\n begin\n root a\n a b\n end\n";

static void check(const tplvm_motion *m) {
  int j, nch = 0;
  size_t i, n = (size_t)m->n_frames * (size_t)m->n_channels;
  if (m->n_joints < 1 || m->n_joints > TPLVM_MAX_JOINTS || !m->joints || !m->motion) abort();
  for (j = 0; j < m->n_joints; ++j) {
    const tplvm_joint *jt = &m->joints[j];
    if ((j == 0) != (jt->parent < 0) || jt->parent >= j) abort(); /* parents first */
    if (jt->first_channel != nch || jt->n_channels < 0 || jt->n_channels > 6) abort();
    if (jt->name[TPLVM_JOINT_NAME - 1] != 0) abort();
    nch += jt->n_channels;
  }
  if (nch != m->n_channels) abort();
  for (i = 0; i < n; ++i)
    if (!(fabs(m->motion[i]) <= DBL_MAX)) abort(); /* finite */
}

static void amc(const tplvm_motion *s, const char *text, size_t len) {
  tplvm_motion *m = NULL, *cv = NULL;
  tplvm_parse_info e;
  tplvm_result r = tplvm_amc_load(&s->ctx, s, text, len, &m, &e);
  if (r == TPLVM_OK) {
    check(m);
    if (m->n_joints != s->n_joints || m->n_channels != s->n_channels) abort();
    if (tplvm_motion_to_bvh(&m->ctx, m, TPLVM_UNIT_KEEP, &cv) == TPLVM_OK) {
      size_t n;
      char *w = write_bvh(cv, TPLVM_BVH_PORTABLE, &n);
      if (w) {
        tplvm_motion *c = read_back(w, n);
        same_fk(m, c);
        tplvm_motion_destroy(c);
        free(w);
      }
      tplvm_motion_destroy(cv);
    }
    tplvm_motion_destroy(m);
  } else if (r != TPLVM_ERR_PARSE || m || e.line < 1) {
    abort();
  }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  const uint8_t *nul = (const uint8_t *)memchr(data, 0, size);
  size_t na = nul ? (size_t)(nul - data) : size, nb = nul ? size - na - 1 : size;
  char *a = (char *)malloc(na ? na : 1), *b = (char *)malloc(nb ? nb : 1); /* exactly sized */
  tplvm_motion *s = NULL, *fixed = NULL;
  tplvm_parse_info e;
  tplvm_result r;
  if (!a || !b) abort();
  memcpy(a, data, na);
  memcpy(b, nul ? nul + 1 : data, nb);
  r = tplvm_asf_load(NULL, a, na, &s, &e);
  if (r == TPLVM_OK) {
    check(s);
    if (s->n_frames != 0) abort();
    amc(s, b, nb);
    tplvm_motion_destroy(s);
  } else if (r != TPLVM_ERR_PARSE || s || e.line < 1) {
    abort();
  }
  if (!nul || r != TPLVM_OK) {
    if (tplvm_asf_load(NULL, FIXED, sizeof FIXED - 1, &fixed, NULL) != TPLVM_OK) abort();
    amc(fixed, b, nb);
    tplvm_motion_destroy(fixed);
  }
  free(a);
  free(b);
  return 0;
}
