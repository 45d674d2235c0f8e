/* Memory of every parser and loader against its input's size, measured with an allocator that
   counts live bytes and their peak: the CMU files of the data folder, hand-made hostile text
   (the most joints of the fewest bytes, no channels with the largest frame count accepted,
   deep nesting, long numbers, many bones, long limits, many frames of one value, frame counts
   the file cannot hold) and runtime, model and feature files made here at several sizes.
   Each loader has a stated bound, peak <= k * size + c (c may name what the input does not
   hold: the given skeleton of an AMC); each input is checked against it and the worst ratio
   is printed. The *_load_file variants read the whole file first, so they add its size + 1.
   A model file is the exception: the loaded model carries its N x N workspace, which a file of
   N rows does not hold, so its bound has an N^2 term (see test_model_files). */
#define _POSIX_C_SOURCE 200809L /* mkstemp, close, opendir */
#include <unistd.h>
#include <dirent.h>
#include "common.h"
#include "gait_motion.h"

/* ---- the counting allocator ------------------------------------------------------------- */

typedef struct mb_alloc {
  test_alloc a;
  size_t peak;      /* the most live bytes since the last mb_start */
  size_t biggest;   /* the largest single request since then */
  size_t refuse;    /* requests above this many bytes fail (0: none) */
} mb_alloc;

static void *mb_alloc_fn(size_t size, void *user) {
  mb_alloc *m = (mb_alloc *)user;
  void *p;
  if (size > m->biggest) m->biggest = size;
  if (m->refuse && size > m->refuse) return NULL;
  p = test_alloc_fn(size, &m->a);
  if (m->a.bytes > m->peak) m->peak = m->a.bytes;
  return p;
}
static void mb_free_fn(void *ptr, void *user) { test_free_fn(ptr, &((mb_alloc *)user)->a); }

static tplvm_context mb_context(mb_alloc *m) {
  tplvm_context c;
  memset(&c, 0, sizeof c);
  memset(m, 0, sizeof *m);
  c.allocator.alloc_fn = mb_alloc_fn;
  c.allocator.free_fn = mb_free_fn;
  c.allocator.user_data = m;
  return c;
}
/* peak and biggest from now on, over what is live now (returned) */
static size_t mb_start(mb_alloc *m) {
  m->peak = m->a.bytes;
  m->biggest = 0;
  return m->a.bytes;
}

/* ---- bounds and the worst figures ---------------------------------------------------------- */

typedef struct mb_stat {
  const char *loader;
  double k, c;          /* the bound: peak <= k * size + c (+ extra, per input) */
  const char *cnote;    /* what c stands for, printed */
  int inputs;
  double worst, use;    /* worst peak / size; worst peak / bound */
  double big, cmu;      /* worst peak / size over inputs of 64 KiB or more; over CMU files */
  char worst_in[96], use_in[96], big_in[96], cmu_in[96];
} mb_stat;

static void mb_stat_init(mb_stat *s, const char *loader, double k, double c, const char *cnote) {
  memset(s, 0, sizeof *s);
  s->loader = loader;
  s->k = k;
  s->c = c;
  s->cnote = cnote;
}

/* peak bytes above what was live before the call, for an input of size bytes; extra adds to
   the bound what the input does not carry (the skeleton an AMC is read for) */
static void mb_check(mb_stat *s, const char *what, size_t size, size_t peak, double extra) {
  double bound = s->k * (double)size + s->c + extra, ratio = (double)peak / (double)(size ? size : 1);
  s->inputs++;
  if (ratio > s->worst) {
    s->worst = ratio;
    snprintf(s->worst_in, sizeof s->worst_in, "%s", what);
  }
  if (strncmp(what, "CMU ", 4) == 0 && ratio > s->cmu) {
    s->cmu = ratio;
    snprintf(s->cmu_in, sizeof s->cmu_in, "%s", what + 4);
  }
  if (size >= 65536 && ratio > s->big) {
    s->big = ratio;
    snprintf(s->big_in, sizeof s->big_in, "%s", what);
  }
  if ((double)peak / bound > s->use) {
    s->use = (double)peak / bound;
    snprintf(s->use_in, sizeof s->use_in, "%s", what);
  }
  if ((double)peak > bound)
    fail_msg("%s on %s: peak %lu bytes for %lu input bytes (%.2f x), above %g x size + %g%s",
             s->loader, what, (unsigned long)peak, (unsigned long)size, ratio, s->k, s->c + extra,
             extra > 0 ? " (with the skeleton's part)" : "");
}

static void mb_print(const mb_stat *s) {
  printf("  %-24s peak <= %g x size + %s, %d inputs: peak/bound at most %.2f (%s);"
         " peak/size at most %.2f (%s)", s->loader, s->k, s->cnote, s->inputs, s->use,
         s->use_in, s->worst, s->worst_in);
  if (s->big > 0) printf(", %.2f from 64 KiB on (%s)", s->big, s->big_in);
  if (s->cmu > 0) printf(", %.2f on CMU files (%s)", s->cmu, s->cmu_in);
  printf("\n");
}

/* ---- files ---------------------------------------------------------------------------------- */

static char *read_whole(const char *path, size_t *len) {
  FILE *f = fopen(path, "rb");
  char *b;
  long n;
  if (!f) return NULL;
  assert_int_equal(fseek(f, 0, SEEK_END), 0);
  n = ftell(f);
  assert_true(n >= 0);
  assert_int_equal(fseek(f, 0, SEEK_SET), 0);
  b = (char *)malloc((size_t)n + 1);
  assert_non_null(b);
  assert_true(fread(b, 1, (size_t)n, f) == (size_t)n);
  fclose(f);
  b[n] = 0;
  *len = (size_t)n;
  return b;
}

static char TMP[64];
static const char *tmp_write(const void *p, size_t n) {
  FILE *f;
  int fd;
  if (!TMP[0]) {
    strcpy(TMP, "/tmp/tplvm_membound_XXXXXX");
    fd = mkstemp(TMP);
    assert_true(fd >= 0);
    close(fd);
  }
  f = fopen(TMP, "wb");
  assert_non_null(f);
  assert_true(fwrite(p, 1, n, f) == n);
  assert_int_equal(fclose(f), 0);
  return TMP;
}

/* the files of DATA/cmu/<sub>/<dir>/ ending in ext, sorted; NULL when the folder is absent */
typedef struct file_list { int n; char path[64][1024]; } file_list;
static int cmp_path(const void *a, const void *b) { return strcmp((const char *)a, (const char *)b); }
static int list_files(const char *sub, const char *ext, file_list *L) {
  char dir[1024];
  DIR *d, *e;
  struct dirent *de, *fe;
  size_t ne = strlen(ext);
  L->n = 0;
  snprintf(dir, sizeof dir, "%s/cmu/%s", test_data_dir(), sub);
  if (!(d = opendir(dir))) return 0;
  while ((de = readdir(d)) != NULL) {
    char sd[1024];
    if (de->d_name[0] == '.') continue;
    snprintf(sd, sizeof sd, "%.700s/%.100s", dir, de->d_name);
    if (!(e = opendir(sd))) continue;
    while ((fe = readdir(e)) != NULL && L->n < 64) {
      size_t nl = strlen(fe->d_name);
      if (nl > ne && strcmp(fe->d_name + nl - ne, ext) == 0)
        snprintf(L->path[L->n++], sizeof L->path[0], "%.800s/%.100s", sd, fe->d_name);
    }
    closedir(e);
  }
  closedir(d);
  qsort(L->path, (size_t)L->n, sizeof L->path[0], cmp_path);
  return 1;
}
static const char *base_name(const char *p) {
  const char *s = strrchr(p, '/');
  return s ? s + 1 : p;
}

/* ---- text builder ---------------------------------------------------------------------------- */

typedef struct sbuf { char *p; size_t n, cap; } sbuf;
static void sb_printf(sbuf *b, const char *fmt, ...) {
  va_list ap;
  int k;
  for (;;) {
    va_start(ap, fmt);
    k = vsnprintf(b->p ? b->p + b->n : NULL, b->p ? b->cap - b->n : 0, fmt, ap);
    va_end(ap);
    assert_true(k >= 0);
    if (b->p && b->n + (size_t)k < b->cap) break;
    b->cap = (b->cap + (size_t)k + 1) * 2;
    b->p = (char *)realloc(b->p, b->cap);
    assert_non_null(b->p);
  }
  b->n += (size_t)k;
}
static void sb_pad(sbuf *b, size_t to) { /* spaces up to to bytes */
  while (b->n < to) sb_printf(b, " ");
}

/* a two-character name for joint i: unique for i < 62 * 62 */
static void short_name(int i, char *nm) {
  static const char al[] = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789";
  nm[0] = al[i % 62];
  nm[1] = al[(i / 62) % 62];
  nm[2] = 0;
}

/* ---- BVH -------------------------------------------------------------------------------------- */

typedef struct mb_ctx {
  mb_alloc al;
  tplvm_context c;
  mb_stat *parse, *file;
  size_t parse_biggest; /* the largest single request of the last parse (not the file read) */
} mb_ctx;

/* parse (and load from a file) one BVH text; returns the result of the parse */
static tplvm_result bvh_case(mb_ctx *X, const char *what, const char *text, size_t len,
                             const char *path, tplvm_motion **keep) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  tplvm_result r, rf;
  size_t base = mb_start(&X->al);
  r = tplvm_bvh_load(&X->c, text, len, &m, &e);
  X->parse_biggest = X->al.biggest;
  mb_check(X->parse, what, len, X->al.peak - base, 0);
  if (r == TPLVM_OK && keep) *keep = m;
  else tplvm_motion_destroy(m);
  m = NULL;
  base = mb_start(&X->al);
  rf = tplvm_bvh_load_file(&X->c, path ? path : tmp_write(text, len), &m, &e);
  mb_check(X->file, what, len, X->al.peak - base, 0);
  assert_int_equal(rf, r);
  tplvm_motion_destroy(m);
  return r;
}

/* a hierarchy of n joints with two-character names and no channels: siblings under the root,
   or (nested) a chain as deep as depth, then siblings */
static void bvh_tiny_joints(sbuf *b, int n, int depth, int nch) {
  static const char *chn = "Xposition Yposition Zposition Xrotation Yrotation Zrotation";
  int i, open = 0;
  char nm[3];
  sb_printf(b, "HIERARCHY\nROOT r{");
  if (nch) sb_printf(b, "CHANNELS %d %.*s ", nch, 10 * nch, chn);
  for (i = 1; i < n; ++i) {
    short_name(i, nm);
    if (open < depth - 1) {
      sb_printf(b, "JOINT %s{", nm);
      if (nch) sb_printf(b, "CHANNELS %d %.*s ", nch, 10 * nch, chn);
      open++;
    } else {
      sb_printf(b, "JOINT %s{", nm);
      if (nch) sb_printf(b, "CHANNELS %d %.*s ", nch, 10 * nch, chn);
      sb_printf(b, "}");
    }
  }
  for (; open > 0; --open) sb_printf(b, "}");
  sb_printf(b, "}\nMOTION\n");
}

/* the hierarchy of b with "Frames: F" where F is the most frames a no-channel motion of the
   file's final size may declare (= the size), padded with spaces to at least pad bytes */
static void bvh_most_frames(sbuf *b, size_t pad, long more) {
  size_t head = b->n, len;
  int digits;
  char tail[64];
  for (digits = 1; digits < 12; ++digits) {
    len = head + strlen("Frames: ") + (size_t)digits + strlen("\nFrame Time: 1\n");
    if (len < pad) len = pad;
    snprintf(tail, sizeof tail, "%lu", (unsigned long)len + (unsigned long)more);
    if ((int)strlen(tail) == digits) break;
  }
  sb_printf(b, "Frames: %s\nFrame Time: 1\n", tail);
  sb_pad(b, pad);
}

static void test_bvh(void **state) {
  mb_stat sp, sf;
  mb_ctx X;
  file_list L;
  sbuf b;
  int i, t;
  size_t len, jbytes;
  char what[96];
  tplvm_motion *m = NULL;
  (void)state;
  /* values: 8 bytes of double per value of 2 bytes ("0 ") at least; joints: the table (a
     tplvm_joint per joint, grown by doubling: 1536 at most while it moves to 1024), bounded
     by TPLVM_MAX_JOINTS whatever the text */
  jbytes = (size_t)(1536 * sizeof(tplvm_joint) + 16384);
  mb_stat_init(&sp, "tplvm_bvh_load", 4, (double)jbytes, "1536 joints + 16 KiB");
  mb_stat_init(&sf, "tplvm_bvh_load_file", 5, (double)jbytes + 1, "1536 joints + 16 KiB + 1");
  X.c = mb_context(&X.al);
  X.parse = &sp;
  X.file = &sf;
  /* the CMU files */
  if (list_files("bvh", ".bvh", &L) && L.n) {
    for (i = 0; i < L.n; ++i) {
      char *text = read_whole(L.path[i], &len);
      assert_non_null(text);
      m = NULL;
      snprintf(what, sizeof what, "CMU %s", base_name(L.path[i]));
      if (bvh_case(&X, what, text, len, L.path[i], &m) != TPLVM_OK) fail_msg("%s: refused", L.path[i]);
      assert_int_equal(m->n_joints, 43);
      tplvm_motion_destroy(m);
      free(text);
    }
  } else {
    printf("  %s/cmu/bvh not found; CMU BVH files skipped (set TPLVM_DATA to the data folder)\n",
           test_data_dir());
  }
  /* the most joints of the fewest bytes, no channels, the largest frame count accepted; as
     513 joints (the table has just doubled to 1024); deep nesting; padded to 1 MB */
  {
    static const int NJ[4] = {1024, 513, 1024, 1024}, DEPTH[4] = {0, 0, 256, 0};
    static const size_t PAD[4] = {0, 0, 0, 1 << 20};
    for (t = 0; t < 4; ++t) {
      memset(&b, 0, sizeof b);
      m = NULL;
      bvh_tiny_joints(&b, NJ[t], DEPTH[t], 0);
      bvh_most_frames(&b, PAD[t], 0);
      snprintf(what, sizeof what, "%d tiny joints%s, no channels, %s frames", NJ[t],
               DEPTH[t] ? " 256 deep" : "", PAD[t] ? "1 MB of" : "as many as bytes");
      assert_int_equal(bvh_case(&X, what, b.p, b.n, NULL, &m), TPLVM_OK);
      assert_int_equal(m->n_joints, NJ[t]);
      assert_int_equal(m->n_channels, 0);
      assert_true((size_t)m->n_frames == b.n);
      tplvm_motion_destroy(m);
      free(b.p);
    }
  }
  /* every size at which the joint table doubles, and one more */
  for (t = 33; t <= 1023; t = 2 * t - 1) {
    int u;
    for (u = 0; u < 2; ++u) {
      memset(&b, 0, sizeof b);
      bvh_tiny_joints(&b, t - 1 + u, 0, 0);
      bvh_most_frames(&b, 0, 0);
      snprintf(what, sizeof what, "%d tiny joints, no channels", t - 1 + u);
      assert_int_equal(bvh_case(&X, what, b.p, b.n, NULL, NULL), TPLVM_OK);
      free(b.p);
    }
  }
  /* one frame more than bytes: refused before the motion is allocated */
  memset(&b, 0, sizeof b);
  bvh_tiny_joints(&b, 2, 0, 0);
  bvh_most_frames(&b, 1 << 20, 1);
  assert_int_equal(bvh_case(&X, "no channels, frames = bytes + 1", b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
  assert_true(X.parse_biggest < 65536);
  free(b.p);
  /* nested one level too deep: refused */
  memset(&b, 0, sizeof b);
  bvh_tiny_joints(&b, 400, 257, 0);
  bvh_most_frames(&b, 0, 0);
  assert_int_equal(bvh_case(&X, "257 deep", b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
  free(b.p);
  /* 1025 joints: refused */
  memset(&b, 0, sizeof b);
  bvh_tiny_joints(&b, 1025, 0, 0);
  bvh_most_frames(&b, 0, 0);
  assert_int_equal(bvh_case(&X, "1025 joints", b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
  free(b.p);
  /* the shortest values: one channel, "0 " per frame (8 bytes of motion per 2 of text) */
  memset(&b, 0, sizeof b);
  sb_printf(&b, "HIERARCHY\nROOT r{CHANNELS 1 Xposition}\nMOTION\nFrames: 200000\nFrame Time: 1\n");
  for (i = 0; i < 200000; ++i) sb_printf(&b, "0 ");
  assert_int_equal(bvh_case(&X, "1 channel, 200000 frames of \"0 \"", b.p, b.n, NULL, NULL), TPLVM_OK);
  free(b.p);
  /* every joint with 6 channels, 1024 joints, a few frames of short values */
  memset(&b, 0, sizeof b);
  bvh_tiny_joints(&b, 1024, 0, 6);
  sb_printf(&b, "Frames: 4\nFrame Time: 1\n");
  for (i = 0; i < 4 * 6144; ++i) sb_printf(&b, "0 ");
  assert_int_equal(bvh_case(&X, "1024 joints x 6 channels, 4 frames", b.p, b.n, NULL, NULL), TPLVM_OK);
  free(b.p);
  /* long numbers: 63 characters each, 6 channels */
  memset(&b, 0, sizeof b);
  sb_printf(&b, "HIERARCHY\nROOT r{OFFSET 0 0 0 CHANNELS 6 Xposition Yposition Zposition Zrotation"
                " Xrotation Yrotation}\nMOTION\nFrames: 2000\nFrame Time: 0.0083333333\n");
  for (i = 0; i < 2000 * 6; ++i)
    sb_printf(&b, "%s%c", "1.000000000000000000000000000000000000000000000000000000000001",
              i % 6 == 5 ? '\n' : ' ');
  assert_int_equal(bvh_case(&X, "2000 frames of 63-character numbers", b.p, b.n, NULL, NULL), TPLVM_OK);
  free(b.p);
  /* frame counts the values cannot fill: the largest the parser takes for the size (it then
     allocates and finds the values missing), one more (refused at once), and a billion */
  for (t = 0; t < 3; ++t) {
    size_t nf;
    memset(&b, 0, sizeof b);
    sb_printf(&b, "HIERARCHY\nROOT r{CHANNELS 1 Xposition}\nMOTION\n");
    nf = t == 2 ? 1000000000u : ((size_t)(1 << 20) / 2 + 1) + (size_t)t;
    sb_printf(&b, "Frames: %lu\nFrame Time: 1\n0 0 0", (unsigned long)nf);
    sb_pad(&b, 1 << 20);
    snprintf(what, sizeof what, "1 MB, %lu frames declared, 3 given", (unsigned long)nf);
    assert_int_equal(bvh_case(&X, what, b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
    if (t) assert_true(X.parse_biggest < 65536); /* refused before its motion */
    else assert_true(X.parse_biggest >= 8 * nf); /* the motion, then the values run out */
    free(b.p);
  }
  /* no channels and a billion frames in a small file: refused, nothing large */
  memset(&b, 0, sizeof b);
  sb_printf(&b, "HIERARCHY\nROOT r{}\nMOTION\nFrames: 999999999\nFrame Time: 1\n");
  assert_int_equal(bvh_case(&X, "no channels, 999999999 frames in 60 bytes", b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
  assert_true(X.parse_biggest < 65536);
  free(b.p);
  assert_int_equal(X.al.a.live, 0);
  mb_print(&sp);
  mb_print(&sf);
}

/* ---- ASF / AMC ---------------------------------------------------------------------------------- */

/* S, the bytes an AMC parse may take beyond its text's share: the copy of the skeleton's joints
   and the name index over them (2048 slots and a stamp per joint) */
static double amc_extra(const tplvm_motion *s) {
  return (double)s->n_joints * (double)(sizeof(tplvm_joint) + sizeof(int)) + 2048.0 * sizeof(int);
}

static tplvm_result asf_case(mb_ctx *X, const char *what, const char *text, size_t len,
                             const char *path, tplvm_motion **keep) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  tplvm_result r, rf;
  size_t base = mb_start(&X->al);
  r = tplvm_asf_load(&X->c, text, len, &m, &e);
  mb_check(X->parse, what, len, X->al.peak - base, 0);
  if (r == TPLVM_OK && keep) *keep = m;
  else tplvm_motion_destroy(m);
  m = NULL;
  base = mb_start(&X->al);
  rf = tplvm_asf_load_file(&X->c, path ? path : tmp_write(text, len), &m, &e);
  mb_check(X->file, what, len, X->al.peak - base, 0);
  assert_int_equal(rf, r);
  tplvm_motion_destroy(m);
  return r;
}

static tplvm_result amc_case(mb_ctx *X, const tplvm_motion *s, const char *what,
                             const char *text, size_t len, const char *path, int *frames) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  tplvm_result r, rf;
  size_t base = mb_start(&X->al);
  r = tplvm_amc_load(&s->ctx, s, text, len, &m, &e);
  mb_check(X->parse, what, len, X->al.peak - base, amc_extra(s));
  if (r == TPLVM_OK && frames) *frames = m->n_frames;
  tplvm_motion_destroy(m);
  m = NULL;
  base = mb_start(&X->al);
  rf = tplvm_amc_load_file(&s->ctx, s, path ? path : tmp_write(text, len), &m, &e);
  mb_check(X->file, what, len, X->al.peak - base, amc_extra(s));
  assert_int_equal(rf, r);
  tplvm_motion_destroy(m);
  return r;
}

/* n bones of few bytes each, all children of the root (one :hierarchy line); dof and limits
   (lim: characters of each limit number) when lim > 0 */
static void asf_many_bones(sbuf *b, int n, int lim) {
  int i, c;
  char nm[3];
  sb_printf(b, ":root\norder TX TY TZ RX RY RZ\n:bonedata\n");
  for (i = 1; i <= n; ++i) {
    short_name(i, nm);
    sb_printf(b, "begin\nname %s\ndirection 0 1 0\nlength 1\n", nm);
    if (lim > 0) {
      sb_printf(b, "dof rx ry rz\nlimits");
      for (c = 0; c < 3; ++c)
        sb_printf(b, " (-%.*s 1%.*s)\n", lim, "1000000000000000000000000000000000000000000000000000000000000",
                  lim - 1, "000000000000000000000000000000000000000000000000000000000000");
    }
    sb_printf(b, "end\n");
  }
  sb_printf(b, ":hierarchy\nbegin\nroot");
  for (i = 1; i <= n; ++i) {
    short_name(i, nm);
    sb_printf(b, " %s", nm);
  }
  sb_printf(b, "\nend\n");
}

static void test_asf_amc(void **state) {
  mb_stat ap, af, mp, mf;
  mb_ctx X, Y;
  file_list A, M;
  sbuf b;
  int i, j, t, nf;
  size_t len;
  char what[96];
  tplvm_motion *s = NULL;
  (void)state;
  mb_stat_init(&ap, "tplvm_asf_load", 32, 16384, "16 KiB");
  mb_stat_init(&af, "tplvm_asf_load_file", 33, 16385, "16 KiB + 1");
  mb_stat_init(&mp, "tplvm_amc_load", 8, 32768, "32 KiB + S");
  mb_stat_init(&mf, "tplvm_amc_load_file", 9, 32769, "32 KiB + 1 + S");
  X.c = mb_context(&X.al);
  X.parse = &ap;
  X.file = &af;
  Y.c = mb_context(&Y.al); /* the AMC parse allocates from its skeleton's context */
  Y.parse = &mp;
  Y.file = &mf;
  if (list_files("asf-amc", ".asf", &A) && A.n && list_files("asf-amc", ".amc", &M)) {
    for (i = 0; i < A.n; ++i) {
      char *text = read_whole(A.path[i], &len), dir[1024];
      size_t dl = (size_t)(base_name(A.path[i]) - A.path[i]);
      assert_non_null(text);
      snprintf(what, sizeof what, "CMU %s", base_name(A.path[i]));
      s = NULL;
      X.parse = &ap;
      if (asf_case(&X, what, text, len, A.path[i], &s) != TPLVM_OK) fail_msg("%s: refused", A.path[i]);
      free(text);
      tplvm_motion_destroy(s);
      /* the skeleton again from Y's allocator, for the AMC files of its folder */
      s = NULL;
      assert_int_equal(tplvm_asf_load_file(&Y.c, A.path[i], &s, NULL), TPLVM_OK);
      memcpy(dir, A.path[i], dl);
      dir[dl] = 0;
      for (j = 0; j < M.n; ++j) {
        if (strncmp(M.path[j], dir, dl) != 0 || strchr(M.path[j] + dl, '/')) continue;
        text = read_whole(M.path[j], &len);
        assert_non_null(text);
        snprintf(what, sizeof what, "CMU %s", base_name(M.path[j]));
        if (amc_case(&Y, s, what, text, len, M.path[j], &nf) != TPLVM_OK) fail_msg("%s: refused", M.path[j]);
        free(text);
      }
      tplvm_motion_destroy(s);
    }
  } else {
    printf("  %s/cmu/asf-amc not found; CMU ASF/AMC files skipped (set TPLVM_DATA to the data"
           " folder)\n", test_data_dir());
  }
  /* many bones of few bytes: 1023 (the most), 17 (the bone table has just doubled), and with
     long limits */
  {
    static const int NB[4] = {1023, 17, 1023, 200}, LIM[4] = {0, 0, 60, 1};
    for (t = 0; t < 4; ++t) {
      memset(&b, 0, sizeof b);
      asf_many_bones(&b, NB[t], LIM[t]);
      snprintf(what, sizeof what, "%d bones%s", NB[t], LIM[t] > 1 ? " with 60-digit limits" : LIM[t] ? " with 3 dof" : "");
      s = NULL;
      assert_int_equal(asf_case(&X, what, b.p, b.n, NULL, &s), TPLVM_OK);
      assert_int_equal(s->n_joints, NB[t] + 1);
      tplvm_motion_destroy(s);
      free(b.p);
    }
    for (t = 17; t <= 1023; t = 2 * t - 1) { /* where the bone table doubles */
      int u;
      for (u = 0; u < 2; ++u) {
        memset(&b, 0, sizeof b);
        asf_many_bones(&b, t - 2 + u, 0);
        snprintf(what, sizeof what, "%d bones", t - 2 + u);
        assert_int_equal(asf_case(&X, what, b.p, b.n, NULL, NULL), TPLVM_OK);
        free(b.p);
      }
    }
    memset(&b, 0, sizeof b);
    asf_many_bones(&b, 1024, 0);
    assert_int_equal(asf_case(&X, "1024 bones", b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
    free(b.p);
  }
  /* AMC: many frames of one value (a root with one dof) */
  {
    static const char *ONE = ":root\norder TX\n:bonedata\nbegin\nname a\ndirection 0 1 0\nlength 1\nend\n"
                             ":hierarchy\nbegin\nroot a\nend\n";
    static const int NFR[3] = {200000, 17, 16};
    s = NULL;
    assert_int_equal(tplvm_asf_load(&Y.c, ONE, strlen(ONE), &s, NULL), TPLVM_OK);
    assert_int_equal(s->n_channels, 1);
    for (t = 0; t < 3; ++t) {
      memset(&b, 0, sizeof b);
      for (i = 1; i <= NFR[t]; ++i) sb_printf(&b, "%d\nroot 0\n", i);
      snprintf(what, sizeof what, "%d frames of one value", NFR[t]);
      assert_int_equal(amc_case(&Y, s, what, b.p, b.n, NULL, &nf), TPLVM_OK);
      assert_int_equal(nf, NFR[t]);
      free(b.p);
    }
    /* frame numbers alone, the values missing: refused */
    memset(&b, 0, sizeof b);
    for (i = 1; i <= 100000; ++i) sb_printf(&b, "%d\n", i);
    assert_int_equal(amc_case(&Y, s, "100000 frame numbers, no values", b.p, b.n, NULL, NULL), TPLVM_ERR_PARSE);
    free(b.p);
    tplvm_motion_destroy(s);
  }
  /* AMC for the largest skeleton (1023 bones of 3 dof), a few frames */
  memset(&b, 0, sizeof b);
  asf_many_bones(&b, 1023, 1);
  s = NULL;
  assert_int_equal(tplvm_asf_load(&Y.c, b.p, b.n, &s, NULL), TPLVM_OK);
  free(b.p);
  memset(&b, 0, sizeof b);
  for (t = 1; t <= 17; ++t) {
    char nm[3];
    if (t == 4) {
      assert_int_equal(amc_case(&Y, s, "3 frames of 1023 bones", b.p, b.n, NULL, &nf), TPLVM_OK);
      assert_int_equal(nf, 3);
    }
    sb_printf(&b, "%d\nroot 0 0 0 0 0 0\n", t);
    for (i = 1; i <= 1023; ++i) {
      short_name(i, nm);
      sb_printf(&b, "%s 0 0 0\n", nm);
    }
  }
  /* 17 frames: the motion grows from 16 frames to what the text can hold */
  assert_int_equal(amc_case(&Y, s, "17 frames of 1023 bones", b.p, b.n, NULL, &nf), TPLVM_OK);
  assert_int_equal(nf, 17);
  assert_int_equal(amc_case(&Y, s, "empty, for 1023 bones", "", 0, NULL, &nf), TPLVM_OK);
  free(b.p);
  tplvm_motion_destroy(s);
  assert_int_equal(X.al.a.live, 0);
  assert_int_equal(Y.al.a.live, 0);
  mb_print(&ap);
  mb_print(&af);
  mb_print(&mp);
  mb_print(&mf);
}

/* ---- runtime, model and feature files ---------------------------------------------------------- */

/* smooth data: n rows of d channels in sequences of len frames */
static double *make_y(int n, int d, int len, unsigned long long seed) {
  test_rng r;
  double *y = (double *)malloc(sizeof(double) * (size_t)n * (size_t)d);
  int i, j;
  assert_non_null(y);
  r.s = seed;
  for (i = 0; i < n; ++i) {
    double t = (i % len) * 0.21;
    for (j = 0; j < d; ++j) y[(size_t)i * d + j] = sin(t * (1 + j % 3) + j) + 0.3 * j + 0.02 * test_normal(&r);
  }
  return y;
}

typedef struct model_spec {
  const char *name;
  int n, d, q, n_seq, n_act, len;  /* n_seq 0: no dynamics; sequences of len frames */
} model_spec;

static tplvm_gplvm *make_model(const model_spec *ms, const double *y) {
  tplvm_gplvm_desc desc;
  tplvm_gplvm *m = NULL;
  int *len = NULL, *act = NULL, s;
  memset(&desc, 0, sizeof desc);
  desc.n = ms->n; desc.d = ms->d; desc.q = ms->q; desc.y = y; desc.ldy = (size_t)ms->d;
  if (ms->n_seq) {
    len = (int *)malloc(sizeof(int) * (size_t)ms->n_seq);
    act = (int *)malloc(sizeof(int) * (size_t)ms->n_seq);
    assert_true(len && act);
    for (s = 0; s < ms->n_seq; ++s) {
      len[s] = ms->n / ms->n_seq;
      act[s] = s % ms->n_act;
    }
    len[ms->n_seq - 1] += ms->n % ms->n_seq;
    desc.dynamics.n_sequences = ms->n_seq;
    desc.dynamics.seq_length = len;
    desc.dynamics.seq_activity = act;
    desc.dynamics.n_activities = ms->n_act;
  }
  assert_int_equal(tplvm_gplvm_create(NULL, &desc, &m), TPLVM_OK);
  free(len);
  free(act);
  return m;
}

/* A runtime's memory: its arrays sized from the file (the mixture tables at the subsets'
   sizes, K^-1 Y padded to 8 columns only from D = 8 on, X and K_a^-1 Z_a also transposed);
   the constant covers the object and the tiny files. */
#define RT_CNOTE "32 KiB"
static double rt_extra(const tplvm_runtime *rt) {
  (void)rt;
  return 0.0;
}

static void runtime_case(mb_ctx *X, const char *what, const unsigned char *buf, size_t size) {
  tplvm_runtime *rt = NULL;
  size_t base = mb_start(&X->al), peak;
  assert_int_equal(tplvm_runtime_load(&X->c, buf, size, &rt), TPLVM_OK);
  peak = X->al.peak - base;
  mb_check(X->parse, what, size, peak, rt_extra(rt));
  tplvm_runtime_destroy(rt);
  rt = NULL;
  base = mb_start(&X->al);
  assert_int_equal(tplvm_runtime_load_file(&X->c, tmp_write(buf, size), &rt), TPLVM_OK);
  mb_check(X->file, what, size, X->al.peak - base, rt_extra(rt));
  tplvm_runtime_destroy(rt);
}

/* GPDM shapes: small and larger N, one channel, every activity, many channels */
static const model_spec RT_SPECS[] = {
    {"GPDM N 60 D 6 Q 3", 60, 6, 3, 2, 2, 30},
    {"GPDM N 400 D 6 Q 3", 400, 6, 3, 4, 2, 100},
    {"GPDM N 400 D 1 Q 1", 400, 1, 1, 4, 2, 100},
    {"GPDM N 800 D 2 Q 2", 800, 2, 2, 8, 2, 100},
    {"GPDM N 16 D 1 Q 1, 8 activities", 16, 1, 1, 8, 8, 2},
    {"GPDM N 200 D 3 Q 3, 8 activities", 200, 3, 3, 8, 8, 25},
    {"GPDM N 100 D 120 Q 3", 100, 120, 3, 2, 2, 50},
};

static unsigned char *grow_runtime(const unsigned char *f, size_t size, unsigned r, size_t *out);

static void test_runtime_files(void **state) {
  mb_stat rp, rf;
  mb_ctx X;
  size_t k, size;
  (void)state;
  mb_stat_init(&rp, "tplvm_runtime_load", 3, 32768, RT_CNOTE);
  mb_stat_init(&rf, "tplvm_runtime_load_file", 4, 32769, RT_CNOTE " + 1");
  X.c = mb_context(&X.al);
  X.parse = &rp;
  X.file = &rf;
  for (k = 0; k < sizeof RT_SPECS / sizeof RT_SPECS[0]; ++k) {
    const model_spec *ms = &RT_SPECS[k];
    double *y = make_y(ms->n, ms->d, ms->len, 7 + k);
    tplvm_gplvm *m = make_model(ms, y);
    tplvm_runtime *rt = NULL;
    unsigned char *buf;
    assert_int_equal(tplvm_runtime_from_model(NULL, m, &rt), TPLVM_OK);
    buf = test_runtime_saved(rt, &size);
    runtime_case(&X, ms->name, buf, size);
    free(buf);
    tplvm_runtime_destroy(rt);
    tplvm_gplvm_destroy(m);
    free(y);
  }
  /* with a feature mapping, a skeleton, names and a frame time (the procedural gait) */
  {
    gait_style st;
    tplvm_motion *g;
    tplvm_features *f = NULL;
    tplvm_features_desc fd;
    tplvm_runtime_desc rd;
    tplvm_runtime *rt = NULL;
    tplvm_gplvm *m;
    model_spec ms = {"GPDM of gait features N 120, with skeleton", 120, 0, 3, 2, 1, 60};
    static const char *NAMES[1] = {"walk"};
    unsigned char *buf;
    double *y;
    gait_default_style(GAIT_WALK, 1.2, &st);
    g = test_gait_motion(NULL, &st, 120, 3, 0.0, 0.5, NULL, NULL);
    memset(&fd, 0, sizeof fd);
    assert_int_equal(tplvm_features_create(NULL, &fd, 1, (const tplvm_motion *const *)&g, &f), TPLVM_OK);
    ms.d = tplvm_features_dim(f);
    y = (double *)malloc(sizeof(double) * (size_t)ms.n * (size_t)ms.d);
    assert_non_null(y);
    assert_int_equal(tplvm_features_encode(f, g, y, (size_t)ms.d), TPLVM_OK);
    m = make_model(&ms, y);
    memset(&rd, 0, sizeof rd);
    rd.features = f;
    rd.skeleton = g;
    rd.activity_names = NAMES;
    assert_int_equal(tplvm_runtime_create(NULL, m, &rd, &rt), TPLVM_OK);
    buf = test_runtime_saved(rt, &size);
    runtime_case(&X, ms.name, buf, size);
    free(buf);
    tplvm_runtime_destroy(rt);
    tplvm_gplvm_destroy(m);
    tplvm_features_destroy(f);
    tplvm_motion_destroy(g);
    free(y);
  }
  /* N far beyond what a test can fit: a saved D = Q = 1 runtime with its rows repeated. K^-1
     Y's rows are padded to 8 doubles in memory and X and K_a^-1 Z_a are kept transposed too,
     so the runtime takes 104 bytes per training point for the file's 32: 3.25 x as N grows */
  {
    static const model_spec ms = {"GPDM N 400 D 1 Q 1", 400, 1, 1, 4, 2, 100};
    double *y = make_y(ms.n, ms.d, ms.len, 11);
    tplvm_gplvm *m = make_model(&ms, y);
    tplvm_runtime *rt = NULL;
    unsigned char *buf, *big;
    size_t bsize;
    unsigned r;
    char what[96];
    assert_int_equal(tplvm_runtime_from_model(NULL, m, &rt), TPLVM_OK);
    buf = test_runtime_saved(rt, &size);
    tplvm_runtime_destroy(rt);
    for (r = 4; r <= 64; r *= 4) {
      big = grow_runtime(buf, size, r, &bsize);
      snprintf(what, sizeof what, "N %u D 1 Q 1 (rows of N 400 repeated)", 400 * r);
      runtime_case(&X, what, big, bsize);
      free(big);
    }
    free(buf);
    tplvm_gplvm_destroy(m);
    free(y);
  }
  assert_int_equal(X.al.a.live, 0);
  mb_print(&rp);
  mb_print(&rf);
}

/* ---- crafted files: the rows of a saved file repeated, the checksum redone -------------------- */

static void put(sbuf *b, const void *p, size_t n) {
  if (b->n + n > b->cap) {
    b->cap = (b->n + n) * 2;
    b->p = (char *)realloc(b->p, b->cap);
    assert_non_null(b->p);
  }
  memcpy(b->p + b->n, p, n);
  b->n += n;
}
static void put32(sbuf *b, unsigned v) {
  unsigned char q[4];
  int i;
  for (i = 0; i < 4; ++i) q[i] = (unsigned char)(v >> (8 * i));
  put(b, q, 4);
}
static void put64(sbuf *b, unsigned long long v) {
  unsigned char q[8];
  int i;
  for (i = 0; i < 8; ++i) q[i] = (unsigned char)(v >> (8 * i));
  put(b, q, 8);
}
/* rows (each of w bytes) from src repeated r times */
static void put_rep(sbuf *b, const unsigned char *src, size_t rows, size_t w, size_t r) {
  size_t k;
  for (k = 0; k < r; ++k) put(b, src, rows * w);
}
static void seal(sbuf *b) {
  unsigned long long h = 0xCBF29CE484222325ull;
  size_t i;
  for (i = 0; i < b->n; ++i) h = (h ^ (unsigned char)b->p[i]) * 0x100000001B3ull;
  put64(b, h);
}
/* a kernel record's length at p */
static size_t kernel_len(const unsigned char *p) { return 8 + 16 * (size_t)test_rd32(p) + 8 * (size_t)test_rd32(p + 4); }

/* A runtime file with N r times its rows: X, K^-1 Y and each activity's pairs repeated; the
   mixture subsets, start states and the rest as saved. */
static unsigned char *grow_runtime(const unsigned char *f, size_t size, unsigned r, size_t *out) {
  sbuf b, core;
  size_t at = 24, clen = (size_t)test_rd64(f + 16), o, end = 24 + clen;
  unsigned n, d, q, na, a, off[TPLVM_MAX_ACTIVITIES + 1];
  assert_true(test_rd32(f + 12) == test_rd32((const unsigned char *)"CORE"));
  memset(&b, 0, sizeof b);
  memset(&core, 0, sizeof core);
  n = test_rd32(f + at); d = test_rd32(f + at + 4); q = test_rd32(f + at + 8); na = test_rd32(f + at + 12);
  put32(&core, n * r);
  put(&core, f + at + 4, 16);
  o = at + 20;
  for (a = 0; a <= na; ++a) o += kernel_len(f + o);
  put(&core, f + at + 20, o - (at + 20));
  for (a = 0; a <= na; ++a, o += 4) {
    off[a] = test_rd32(f + o);
    put32(&core, off[a] * r);
  }
  put(&core, f + o, 16 * (size_t)d); /* mean, scale */
  o += 16 * (size_t)d;
  put_rep(&core, f + o, n, 8 * (size_t)q, r); o += 8 * (size_t)n * q;    /* X */
  put_rep(&core, f + o, n, 8 * (size_t)d, r); o += 8 * (size_t)n * d;    /* K^-1 Y */
  for (a = 0; a < na; ++a) /* dynamics inputs, activity by activity */
    put_rep(&core, f + o + 8 * (size_t)off[a] * q, off[a + 1] - off[a], 8 * (size_t)q, r);
  o += 8 * (size_t)off[na] * q;
  for (a = 0; a < na; ++a) /* K_a^-1 Z_a */
    put_rep(&core, f + o + 8 * (size_t)off[a] * q, off[a + 1] - off[a], 8 * (size_t)q, r);
  o += 8 * (size_t)off[na] * q;
  put(&core, f + o, end - o); /* the mixture subsets */
  put(&b, f, 16);             /* magic, version, tag */
  put64(&b, core.n);
  put(&b, core.p, core.n);
  put(&b, f + end, size - 8 - end); /* STRT, META and any other section */
  seal(&b);
  free(core.p);
  *out = b.n;
  return (unsigned char *)b.p;
}

/* A GP-LVM file (MODL alone) of N rows and D = Q = 1 made from a saved one of the same D, Q:
   its rows repeated to N. */
static unsigned char *grow_model(const unsigned char *f, unsigned big_n, size_t *out) {
  sbuf b, body;
  size_t at = 24, o, k;
  unsigned n, d, q, np;
  memset(&b, 0, sizeof b);
  memset(&body, 0, sizeof body);
  assert_true(test_rd32(f + 12) == test_rd32((const unsigned char *)"MODL"));
  n = test_rd32(f + at); d = test_rd32(f + at + 4); q = test_rd32(f + at + 8);
  put32(&body, big_n);
  put(&body, f + at + 4, 28);
  o = at + 32 + kernel_len(f + at + 32);
  put(&body, f + at + 32, o - (at + 32));
  np = test_rd32(f + o);
  put32(&body, np - n * q + big_n * q);
  o += 4;
  for (k = 0; k < big_n; ++k) put(&body, f + o + 8 * (k % n) * d, 8 * (size_t)d); /* Y */
  o += 8 * (size_t)n * d;
  put(&body, f + o, 16 * (size_t)d); /* mean, scale */
  o += 16 * (size_t)d;
  for (k = 0; k < big_n; ++k) put(&body, f + o + 8 * (k % n) * q, 8 * (size_t)q); /* X */
  put(&body, f + o + 8 * (size_t)n * q, 8 * (size_t)(np - n * q)); /* the hyperparameters */
  put(&b, f, 16);
  put64(&b, body.n);
  put(&b, body.p, body.n);
  seal(&b);
  free(body.p);
  *out = b.n;
  return (unsigned char *)b.p;
}

static const model_spec MD_SPECS[] = {
    {"GP-LVM N 30 D 6 Q 3", 30, 6, 3, 0, 1, 30},
    {"GP-LVM N 100 D 6 Q 3", 100, 6, 3, 0, 1, 50},
    {"GP-LVM N 300 D 6 Q 3", 300, 6, 3, 0, 1, 100},
    {"GP-LVM N 300 D 1 Q 1", 300, 1, 1, 0, 1, 100},
    {"GP-LVM N 100 D 200 Q 3", 100, 200, 3, 0, 1, 50},
    {"GPDM N 60 D 6 Q 3", 60, 6, 3, 2, 2, 30},
    {"GPDM N 400 D 6 Q 3", 400, 6, 3, 4, 2, 100},
    {"GPDM N 200 D 3 Q 3, 8 activities", 200, 3, 3, 8, 8, 25},
};

/* The loaded model is rebuilt through tplvm_gplvm_create, which allocates its N x N workspace
   (the objective's buffer and the posterior factor, dynamics kernels per activity): memory the
   file, O(N (D + Q)) bytes, does not pay for. */
static double md_extra(int n) { return 64.0 * (double)n * (double)n; }

static void model_case(mb_ctx *X, const char *what, const unsigned char *buf, size_t size, int n) {
  tplvm_gplvm *l = NULL;
  size_t base = mb_start(&X->al);
  tplvm_model_info info;
  assert_int_equal(tplvm_gplvm_load(&X->c, buf, size, &l), TPLVM_OK);
  mb_check(X->parse, what, size, X->al.peak - base, md_extra(n));
  /* tplvm_gplvm_file_info states the peak: never below it, and close to it */
  assert_int_equal(tplvm_gplvm_file_info(buf, size, &info), TPLVM_OK);
  assert_int_equal(info.n, n);
  if (!(X->al.peak - base <= info.load_bytes && info.load_bytes <= (X->al.peak - base) / 4 * 5 + 4096))
    fail_msg("%s: load peak %lu bytes, file_info says %lu", what, (unsigned long)(X->al.peak - base),
             (unsigned long)info.load_bytes);
  tplvm_gplvm_destroy(l);
  l = NULL;
  base = mb_start(&X->al);
  assert_int_equal(tplvm_gplvm_load_file(&X->c, tmp_write(buf, size), &l), TPLVM_OK);
  mb_check(X->file, what, size, X->al.peak - base, md_extra(n));
  tplvm_gplvm_destroy(l);
}

static void test_model_files(void **state) {
  static const model_spec SMALL = {"GP-LVM N 100 D 1 Q 1", 100, 1, 1, 0, 1, 100};
  mb_stat gp, gf;
  mb_ctx X;
  size_t k, size, bsize;
  unsigned char *buf, *big;
  tplvm_gplvm *m, *l = NULL;
  double *y, worst_n2 = 0.0;
  tplvm_result r;
  (void)state;
  mb_stat_init(&gp, "tplvm_gplvm_load", 8, 131072, "128 KiB + 64 N^2");
  mb_stat_init(&gf, "tplvm_gplvm_load_file", 9, 131073, "128 KiB + 1 + 64 N^2");
  X.c = mb_context(&X.al);
  X.parse = &gp;
  X.file = &gf;
  for (k = 0; k < sizeof MD_SPECS / sizeof MD_SPECS[0]; ++k) {
    const model_spec *ms = &MD_SPECS[k];
    size_t base;
    y = make_y(ms->n, ms->d, ms->len, 5 + k);
    m = make_model(ms, y);
    buf = test_model_saved(m, &size);
    model_case(&X, ms->name, buf, size, ms->n);
    /* the N^2 part alone, for the larger models */
    if (ms->n >= 300) {
      base = mb_start(&X.al);
      assert_int_equal(tplvm_gplvm_load(&X.c, buf, size, &l), TPLVM_OK);
      if ((double)(X.al.peak - base) / ((double)ms->n * ms->n) > worst_n2)
        worst_n2 = (double)(X.al.peak - base) / ((double)ms->n * ms->n);
      tplvm_gplvm_destroy(l);
      l = NULL;
    }
    free(buf);
    tplvm_gplvm_destroy(m);
    free(y);
  }
  /* rows repeated: N 400 from a saved N 100 (loads), then N 20000 in 320 KB, which asks for
     its N x N workspace: the allocator here refuses anything above 64 MB */
  y = make_y(SMALL.n, SMALL.d, SMALL.len, 3);
  m = make_model(&SMALL, y);
  buf = test_model_saved(m, &size);
  big = grow_model(buf, 400, &bsize);
  model_case(&X, "GP-LVM N 400 D 1 Q 1 (rows of N 100 repeated)", big, bsize, 400);
  free(big);
  big = grow_model(buf, 20000, &bsize);
  X.al.refuse = (size_t)64 << 20;
  mb_start(&X.al);
  r = tplvm_gplvm_load(&X.c, big, bsize, &l);
  X.al.refuse = 0;
  assert_int_equal(r, TPLVM_ERR_OUT_OF_MEMORY);
  assert_int_equal(X.al.a.live, 0);
  { /* what a caller checks first: the load's memory, from the file alone, nothing allocated */
    tplvm_model_info info;
    long before = X.al.a.calls;
    assert_int_equal(tplvm_gplvm_file_info(big, bsize, &info), TPLVM_OK);
    assert_int_equal(X.al.a.calls, before);
    assert_int_equal(info.n, 20000);
    assert_true(info.load_bytes >= X.al.biggest);
    printf("  tplvm_gplvm_file_info of that file: load_bytes %.2f GB\n", (double)info.load_bytes / 1e9);
  }
  mb_print(&gp);
  mb_print(&gf);
  printf("  tplvm_gplvm_load: up to %.1f bytes per N^2 at N >= 300; a %lu-byte model of N"
         " 20000, D = Q = 1 asks for %.2f GB in one block (refused here)\n", worst_n2,
         (unsigned long)bsize, (double)X.al.biggest / 1e9);
  free(big);
  free(buf);
  tplvm_gplvm_destroy(m);
  free(y);
}

static void feature_case(mb_ctx *X, const char *what, const tplvm_features_desc *d,
                         const tplvm_motion *m) {
  tplvm_features *f = NULL, *l = NULL;
  unsigned char *buf;
  size_t size, base;
  assert_int_equal(tplvm_features_create(NULL, d, 1, (const tplvm_motion *const *)&m, &f), TPLVM_OK);
  assert_int_equal(tplvm_features_save(f, NULL, 0, &size), TPLVM_OK);
  buf = (unsigned char *)malloc(size);
  assert_non_null(buf);
  assert_int_equal(tplvm_features_save(f, buf, size, &size), TPLVM_OK);
  base = mb_start(&X->al);
  assert_int_equal(tplvm_features_load(&X->c, buf, size, &l), TPLVM_OK);
  mb_check(X->parse, what, size, X->al.peak - base, 0);
  tplvm_features_destroy(l);
  l = NULL;
  base = mb_start(&X->al);
  assert_int_equal(tplvm_features_load_file(&X->c, tmp_write(buf, size), &l), TPLVM_OK);
  mb_check(X->file, what, size, X->al.peak - base, 0);
  tplvm_features_destroy(l);
  tplvm_features_destroy(f);
  free(buf);
}

static void test_feature_files(void **state) {
  mb_stat fp, ff;
  mb_ctx X;
  tplvm_features_desc d;
  tplvm_motion *m;
  gait_style st;
  sbuf b;
  unsigned char *drop;
  int i, t;
  (void)state;
  mb_stat_init(&fp, "tplvm_features_load", 2, 1024, "1 KiB");
  mb_stat_init(&ff, "tplvm_features_load_file", 3, 1025, "1 KiB + 1");
  X.c = mb_context(&X.al);
  X.parse = &fp;
  X.file = &ff;
  memset(&d, 0, sizeof d);
  gait_default_style(GAIT_WALK, 1.2, &st);
  m = test_gait_motion(NULL, &st, 30, 3, 0.0, 0.5, NULL, NULL);
  feature_case(&X, "procedural gait", &d, m);
  d.absolute_root = 1;
  d.no_normalise = 1;
  feature_case(&X, "procedural gait, absolute root", &d, m);
  tplvm_motion_destroy(m);
  memset(&d, 0, sizeof d);
  if ((m = test_load_cmu_bvh("02/02_01")) != NULL) {
    feature_case(&X, "CMU 02_01.bvh", &d, m);
    tplvm_motion_destroy(m);
  }
  /* the smallest and the largest skeletons: 1 joint, 1024 joints of 6 channels; half dropped */
  for (t = 0; t < 3; ++t) {
    int nj = t ? 1024 : 1;
    memset(&b, 0, sizeof b);
    bvh_tiny_joints(&b, nj, 0, 6);
    sb_printf(&b, "Frames: 2\nFrame Time: 1\n");
    for (i = 0; i < 2 * 6 * nj; ++i) sb_printf(&b, "%d ", i % 7);
    m = NULL;
    assert_int_equal(tplvm_bvh_load(NULL, b.p, b.n, &m, NULL), TPLVM_OK);
    free(b.p);
    drop = (unsigned char *)calloc((size_t)m->n_channels, 1);
    assert_non_null(drop);
    for (i = 6; t == 2 && i < m->n_channels; i += 2) drop[i] = 1;
    memset(&d, 0, sizeof d);
    d.drop = drop;
    feature_case(&X, t == 0 ? "1 joint" : t == 1 ? "1024 joints x 6 channels" : "1024 joints, half dropped", &d, m);
    free(drop);
    tplvm_motion_destroy(m);
  }
  assert_int_equal(X.al.a.live, 0);
  mb_print(&fp);
  mb_print(&ff);
}

int tplvm_test_membound(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_bvh),
    cmocka_unit_test(test_asf_amc),
    cmocka_unit_test(test_runtime_files),
    cmocka_unit_test(test_model_files),
    cmocka_unit_test(test_feature_files),
  };
  int r = cmocka_run_group_tests_name("membound", tests, NULL, NULL);
  if (TMP[0]) remove(TMP);
  return r;
}
