/* engine_crowd: what a game engine does with a runtime model file, and nothing else. It reads
   the runtime (the fitted dynamics and pose GP, the start states, the feature mapping, the
   skeleton, the frame time and the activities' names, all in one file written by
   gpdm_walk_run), lays out a crowd of characters, each a small state in one block of the
   caller's memory, starts them differently and steps them all every frame through the
   mixture of activities, then writes some of them as BVH.

     engine_crowd [--runtime PATH] [--out DIR] [--characters N] [--frames T]

   Defaults: DIR out, PATH DIR/gpdm_runtime.tplvm (make demo writes it first), N 100, T 300.
   The starts cycle through every start state the file holds (the first latent point of each
   training sequence of each activity, and each activity's mean) in four variants: as they
   are, blended 70/30 and 50/50 with the corresponding start of the next activity, and moved
   by a small offset; the roots stand on a grid, each character turned to its own heading.
   The program prints what the file holds, how many characters changed activity on the way
   (the weight of an activity crossing 0.5), the cost of a character-step (the median over
   five passes of the whole crowd stepped T frames, round-robin as an engine's frame loop
   does, wall clock; nothing recorded in those passes), the memory of a character against
   that of the shared runtime, and writes into DIR:
     engine_character_<k>.bvh   four characters, k their index in the crowd: for each
                                activity the first to start in it from a training sequence's
                                start, then one that changes activity, then one from a blended
                                start; T + 1 frames each on the file's skeleton, portable BVH
                                (make check-blender imports them) */
#define _POSIX_C_SOURCE 199309L /* clock_gettime, mkdir */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#define PASSES 5  /* timed passes over the crowd; the median is reported */
#define WRITE 4   /* characters written as BVH */
#define MAXJ TPLVM_MAX_JOINTS

static double now_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return x < y ? -1 : x > y;
}

static void log_stderr(tplvm_log_level level, tplvm_result code, const char *msg, int line,
                       void *user) {
  (void)user;
  fprintf(stderr, "tplvm %s (%s, tplvm.h:%d): %s\n", level == TPLVM_LOG_ERROR ? "error" : "note",
          tplvm_result_string(code), line, msg ? msg : "");
}

/* An allocator that counts the bytes live, so the shared runtime's memory can be stated
   rather than guessed: each block carries its size in a 16-byte header (which keeps malloc's
   alignment). */
typedef struct counter {
  size_t live, peak;
} counter;

static void *count_alloc(size_t size, void *user) {
  counter *c = (counter *)user;
  unsigned char *p = (unsigned char *)malloc(size + 16);
  if (!p) return NULL;
  memcpy(p, &size, sizeof size);
  c->live += size;
  if (c->live > c->peak) c->peak = c->live;
  return p + 16;
}

static void count_free(void *ptr, void *user) {
  counter *c = (counter *)user;
  unsigned char *p = (unsigned char *)ptr;
  size_t size;
  if (!p) return;
  p -= 16;
  memcpy(&size, p, sizeof size);
  c->live -= size;
  free(p);
}

/* One start: a start state of the file (activity, sequence; -1 the mean), optionally blended
   with the corresponding start of another activity, optionally offset. */
typedef struct start {
  int act, seq;          /* the base start state */
  int other;             /* activity blended in, -1 for none */
  double blend;          /* its weight */
  int offset;            /* 1: moved by a small pseudo-random offset */
  int variant;           /* index into variant_name */
} start;

static const char *const variant_name[4] = {"as is", "70/30 blend", "50/50 blend", "offset"};

/* The latent point of a start into x (q entries). */
static tplvm_result start_point(const tplvm_runtime *rt, const start *s, int q, double scale,
                                unsigned long long seed, double *x) {
  double y[TPLVM_MAX_LATENT];
  tplvm_result r;
  int c;
  if ((r = tplvm_runtime_start_state(rt, s->act, s->seq, x)) < 0) return r;
  if (s->other >= 0) {
    /* the other activity's start of the same number, or its mean when it has fewer */
    if (tplvm_runtime_start_state(rt, s->other, s->seq, y) < 0 &&
        (r = tplvm_runtime_start_state(rt, s->other, -1, y)) < 0)
      return r;
    for (c = 0; c < q; ++c) x[c] = (1.0 - s->blend) * x[c] + s->blend * y[c];
  }
  if (s->offset) {
    tplvm_rng rng;
    tplvm_rng_seed(&rng, seed);
    for (c = 0; c < q; ++c) x[c] += 0.1 * scale * tplvm_rng_normal(&rng);
  }
  return TPLVM_OK;
}

/* The up axis of the runtime's feature mapping: a start's root keeps the horizontal position
   it is given and takes the pose's height in the up component (tplvm_root_state), so the
   component that changes is up. The mapping does not report it otherwise. */
static int up_axis(const tplvm_runtime *rt, tplvm_runtime_state *st, const double *x) {
  tplvm_root_state in, got;
  int c;
  in.position[0] = 1234.5;
  in.position[1] = 2345.5;
  in.position[2] = 3456.5;
  in.heading = 0.0;
  if (tplvm_runtime_state_start(rt, st, x, &in) != TPLVM_OK ||
      tplvm_runtime_state_frame(rt, st, NULL, NULL, NULL, NULL, &got) != TPLVM_OK)
    return 1;
  for (c = 0; c < 3; ++c)
    if (got.position[c] != in.position[c]) return c;
  return 1;
}

static int picked(const int *pick, int n, int i) {
  int j;
  for (j = 0; j < n; ++j)
    if (pick[j] == i) return 1;
  return 0;
}

/* The activity whose weight is above 0.5, or -1 when none is. */
static int dominant(const double *w, int m) {
  int a;
  for (a = 0; a < m; ++a)
    if (w[a] > 0.5) return a;
  return -1;
}

int main(int argc, char **argv) {
  const char *path = NULL, *out = "out";
  int n_char = 100, T = 300, i, t, a, c, k, m, q, nb = 0, up, side, n_fail = 0;
  counter cnt = {0, 0};
  tplvm_context ctx;
  tplvm_runtime *rt = NULL;
  tplvm_runtime_info info;
  tplvm_result r;
  const tplvm_motion *sk;
  start base[64], *st_of;
  size_t stride, file_bytes = 0, rt_bytes;
  unsigned char *block;
  tplvm_runtime_state **chars;
  tplvm_root_state *roots;
  double *x0, *wrec, spread = 0.0, extent = 0.0, spacing, times[PASSES];
  int *first_act, *changes, *last_act, *when, pick[WRITE], n_pick = 0;
  char fpath[1024], rpath[1024];

  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--runtime") && i + 1 < argc) path = argv[++i];
    else if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (!strcmp(argv[i], "--characters") && i + 1 < argc) n_char = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--frames") && i + 1 < argc) T = atoi(argv[++i]);
    else {
      fprintf(stderr, "usage: %s [--runtime PATH] [--out DIR] [--characters N] [--frames T]\n",
              argv[0]);
      return 2;
    }
  }
  if (n_char < 1 || n_char > 1000000 || T < 1 || T > 1000000) {
    fprintf(stderr, "engine_crowd: --characters and --frames take 1 to 1000000\n");
    return 2;
  }

  if (!path) { /* the runtime gpdm_walk_run wrote into the same directory */
    snprintf(rpath, sizeof rpath, "%s/gpdm_runtime.tplvm", out);
    path = rpath;
  }

  /* ---- the file, and what it holds ---- */
  memset(&ctx, 0, sizeof ctx);
  ctx.allocator.alloc_fn = count_alloc;
  ctx.allocator.free_fn = count_free;
  ctx.allocator.user_data = &cnt;
  ctx.logger.func = log_stderr;
  if ((r = tplvm_runtime_load_file(&ctx, path, &rt)) != TPLVM_OK) {
    fprintf(stderr, "engine_crowd: cannot load %s: %s%s\n", path, tplvm_result_string(r),
            r == TPLVM_ERR_IO ? " (make demo, or gpdm_walk_run, writes it)" : "");
    return 1;
  }
  rt_bytes = cnt.live; /* the runtime's own memory: the file's buffer is freed by now */
  tplvm_runtime_save(rt, NULL, 0, &file_bytes);
  tplvm_runtime_query(rt, &info);
  m = info.n_activities;
  q = info.q;
  printf("engine_crowd: %s: a runtime of N = %d training frames, D = %d pose dimensions, "
         "Q = %d, %d activities,\n  %d start sequences, frame time %.4f s (%.0f frames per "
         "second)\n",
         path, info.n, info.d, q, m, info.n_sequences, info.frame_time,
         info.frame_time > 0.0 ? 1.0 / info.frame_time : 0.0);
  for (a = 0; a < m; ++a) {
    int s = 0;
    double x[TPLVM_MAX_LATENT];
    const char *name = tplvm_runtime_activity_name(rt, a);
    while (tplvm_runtime_start_state(rt, a, s, x) == TPLVM_OK) ++s;
    printf("  activity %d \"%s\": %d training sequences to start from, and its mean\n", a,
           name && *name ? name : "(no name)", s);
    for (k = -1; k < s && nb < 64; ++k) {
      base[nb].act = a;
      base[nb].seq = k;
      base[nb].other = -1;
      base[nb].blend = 0.0;
      base[nb].offset = 0;
      base[nb].variant = 0;
      ++nb;
    }
  }
  if (!info.has_skeleton || !(sk = tplvm_runtime_skeleton(rt))) {
    fprintf(stderr, "engine_crowd: %s has no skeleton to animate (gpdm_walk_run --cmu makes "
            "runtimes without one)\n", path);
    tplvm_runtime_destroy(rt);
    return 1;
  }
  printf("  skeleton: %d joints, %d channels, with its feature mapping\n", info.n_joints,
         info.n_channels);
  if (info.frame_time <= 0.0) info.frame_time = sk->frame_time > 0.0 ? sk->frame_time : 1.0 / 30.0;

  /* ---- the crowd: one block, a state each ---- */
  stride = (info.state_bytes + 63u) & ~(size_t)63u; /* each state on its own cache lines */
  block = (unsigned char *)malloc(stride * (size_t)n_char);
  chars = (tplvm_runtime_state **)malloc(sizeof *chars * (size_t)n_char);
  roots = (tplvm_root_state *)malloc(sizeof *roots * (size_t)n_char);
  st_of = (start *)malloc(sizeof *st_of * (size_t)n_char);
  x0 = (double *)malloc(sizeof(double) * (size_t)n_char * q);
  wrec = (double *)malloc(sizeof(double) * (size_t)n_char * (T + 1) * m);
  first_act = (int *)malloc(sizeof(int) * (size_t)n_char * 4);
  if (!block || !chars || !roots || !st_of || !x0 || !wrec || !first_act) {
    fprintf(stderr, "engine_crowd: out of memory for %d characters\n", n_char);
    return 1;
  }
  changes = first_act + n_char;
  last_act = changes + n_char;
  when = last_act + n_char;
  for (i = 0; i < n_char; ++i)
    if ((r = tplvm_runtime_state_init(rt, block + (size_t)i * stride, stride, &chars[i])) < 0) {
      fprintf(stderr, "engine_crowd: state %d: %s\n", i, tplvm_result_string(r));
      return 1;
    }

  { /* the scale of the latent space, for the offsets: the start states' RMS spread */
    double mu[TPLVM_MAX_LATENT], x[TPLVM_MAX_LATENT];
    memset(mu, 0, sizeof mu);
    for (k = 0; k < nb; ++k) {
      tplvm_runtime_start_state(rt, base[k].act, base[k].seq, x);
      for (c = 0; c < q; ++c) mu[c] += x[c] / nb;
    }
    for (k = 0; k < nb; ++k) {
      tplvm_runtime_start_state(rt, base[k].act, base[k].seq, x);
      for (c = 0; c < q; ++c) spread += (x[c] - mu[c]) * (x[c] - mu[c]) / nb;
    }
    spread = sqrt(spread);
  }
  for (i = 0; i < n_char; ++i) {
    int v = (i / nb) % 4;
    st_of[i] = base[i % nb];
    if (m > 1 && (v == 1 || v == 2)) {
      st_of[i].other = (st_of[i].act + 1) % m;
      st_of[i].blend = v == 1 ? 0.3 : 0.5;
    }
    st_of[i].offset = v == 3;
    st_of[i].variant = st_of[i].other >= 0 || st_of[i].offset ? v : 0;
    if ((r = start_point(rt, &st_of[i], q, spread, 1000u + (unsigned)i, x0 + (size_t)i * q)) < 0) {
      fprintf(stderr, "engine_crowd: start of character %d: %s\n", i, tplvm_result_string(r));
      return 1;
    }
  }

  /* the grid: spacing twice the skeleton's size (its joints' extent in the first pose, in
     the skeleton's own length unit), headings spread by the golden angle */
  up = up_axis(rt, chars[0], x0);
  {
    static double pos[3 * MAXJ], rot[9 * MAXJ];
    int j1, j2;
    tplvm_runtime_state_start(rt, chars[0], x0, NULL);
    tplvm_runtime_state_fk(rt, chars[0], pos, rot);
    for (j1 = 0; j1 < sk->n_joints; ++j1)
      for (j2 = 0; j2 < j1; ++j2) {
        double d2 = 0.0;
        for (c = 0; c < 3; ++c) {
          double e = pos[3 * j1 + c] - pos[3 * j2 + c];
          d2 += e * e;
        }
        if (d2 > extent * extent) extent = sqrt(d2);
      }
  }
  spacing = extent > 0.0 ? 2.0 * extent : 1.0;
  for (side = 1; side * side < n_char; ++side) {}
  for (i = 0; i < n_char; ++i) {
    int fw = (up + 1) % 3, sd = (up + 2) % 3;
    memset(&roots[i], 0, sizeof roots[i]);
    roots[i].position[fw] = (i % side - 0.5 * (side - 1)) * spacing;
    roots[i].position[sd] = (i / side - 0.5 * (side - 1)) * spacing;
    roots[i].heading = fmod(i * 137.50776405, 360.0) - 180.0;
  }
  printf("crowd: %d characters on a %d x %d grid (spacing %.2f skeleton units, %c up), "
         "%d frames each (%.1f s)\n", n_char, side, (n_char + side - 1) / side, spacing,
         "XYZ"[up], T, T * info.frame_time);
  printf("  starts: the %d start states of the file, each %s, a %s and a %s with the next "
         "activity, and with an %s\n", nb, variant_name[0], variant_name[1], variant_name[2],
         variant_name[3]);

  /* ---- the recorded run: every character, every frame, its mixture weights ---- */
  for (i = 0; i < n_char; ++i)
    if ((r = tplvm_runtime_state_start(rt, chars[i], x0 + (size_t)i * q, &roots[i])) != TPLVM_OK) {
      fprintf(stderr, "engine_crowd: start %d: %s\n", i, tplvm_result_string(r));
      return 1;
    }
  for (t = 1; t <= T; ++t)
    for (i = 0; i < n_char; ++i) {
      double *w = wrec + ((size_t)i * (T + 1) + t) * m;
      if (tplvm_runtime_advance(rt, chars[i]) != TPLVM_OK) ++n_fail; /* the state stays put */
      tplvm_runtime_state_frame(rt, chars[i], NULL, w, NULL, NULL, NULL);
    }
  { /* activity changes: the activity above 0.5 after the first step is where a character
       starts; a change is another activity rising above 0.5 later */
    int started[TPLVM_MAX_ACTIVITIES + 1], changed[TPLVM_MAX_ACTIVITIES + 1], n_changed = 0;
    int total = 0;
    memset(started, 0, sizeof started);
    memset(changed, 0, sizeof changed);
    for (i = 0; i < n_char; ++i) {
      int cur = dominant(wrec + ((size_t)i * (T + 1) + 1) * m, m);
      first_act[i] = cur;
      changes[i] = 0;
      when[i] = -1;
      for (t = 2; t <= T; ++t) {
        int d = dominant(wrec + ((size_t)i * (T + 1) + t) * m, m);
        if (d >= 0 && d != cur) {
          if (cur >= 0 && !changes[i]++) when[i] = t;
          cur = d;
        }
      }
      last_act[i] = cur;
      started[first_act[i] + 1]++;
      if (changes[i]) {
        changed[first_act[i] + 1]++;
        ++n_changed;
      }
      total += changes[i];
    }
    printf("activities over the %d frames (mixture weights of every step recorded):\n", T);
    for (a = -1; a < m; ++a) {
      const char *name = a >= 0 ? tplvm_runtime_activity_name(rt, a) : "no activity above 0.5";
      if (!started[a + 1]) continue;
      printf("  %3d characters start in %s%s%s, %d of them change activity\n", started[a + 1],
             a >= 0 ? "\"" : "", name ? name : "", a >= 0 ? "\"" : "", changed[a + 1]);
    }
    printf("  %d of %d characters changed activity (a weight crossing 0.5), %d changes in "
           "all%s\n", n_changed, n_char, total, n_fail ? "" : "; no step left the finite numbers");
    if (n_fail) printf("  %d steps refused (TPLVM_ERR_NOT_FINITE), those states kept\n", n_fail);
  }

  /* ---- the cost of a character-step: the frame loop alone, nothing recorded ---- */
  for (k = 0; k < PASSES; ++k) {
    double t0;
    for (i = 0; i < n_char; ++i)
      tplvm_runtime_state_start(rt, chars[i], x0 + (size_t)i * q, &roots[i]);
    t0 = now_ms();
    for (t = 1; t <= T; ++t)
      for (i = 0; i < n_char; ++i) tplvm_runtime_advance(rt, chars[i]);
    times[k] = now_ms() - t0;
  }
  qsort(times, PASSES, sizeof times[0], cmp_double);
  {
    double us = times[PASSES / 2] * 1e3 / ((double)n_char * T), crowd_ms = us * n_char * 1e-3;
    printf("cost: %.2f us per character-step (median of %d passes of %d x %d steps, wall clock, "
           "one thread);\n  a frame of the whole crowd %.3f ms, %.1f%% of a %.1f ms frame\n", us,
           PASSES, n_char, T, crowd_ms, 100.0 * crowd_ms / (info.frame_time * 1e3),
           info.frame_time * 1e3);
    printf("memory: %lu bytes of state per character (%lu in the block with 64-byte alignment, "
           "%.2f MB for the crowd),\n  against %lu bytes of the shared runtime in memory (%lu "
           "in its file): a character costs %.1f%% of the model\n",
           (unsigned long)info.state_bytes, (unsigned long)stride,
           (double)stride * n_char / 1048576.0, (unsigned long)rt_bytes,
           (unsigned long)file_bytes, 100.0 * (double)info.state_bytes / (double)rt_bytes);
  }

  /* ---- four characters as BVH: for each activity the first character that starts in it
     from a training sequence's start as it is (else from any start; an activity's mean is
     the middle of its cycles, where the dynamics barely move), then one that changes
     activity, then one from a blended start, then any ---- */
  {
    int have[TPLVM_MAX_ACTIVITIES];
    memset(have, 0, sizeof have);
    for (k = 0; k < 2; ++k)
      for (a = 0; a < m && n_pick < WRITE; ++a)
        for (i = 0; i < n_char && !have[a]; ++i)
          if (!picked(pick, n_pick, i) && first_act[i] == a &&
              (k || (st_of[i].seq >= 0 && st_of[i].variant == 0))) {
            pick[n_pick++] = i;
            have[a] = 1;
          }
    for (k = 0; k < 3; ++k)
      for (i = 0; i < n_char && n_pick < WRITE; ++i)
        if (!picked(pick, n_pick, i) &&
            (k == 2 || (k == 0 ? changes[i] > 0 : st_of[i].other >= 0))) {
          pick[n_pick++] = i;
          if (k < 2) break;
        }
  }
  if (mkdir(out, 0777) != 0 && errno != EEXIST) {
    fprintf(stderr, "engine_crowd: cannot create %s\n", out);
    return 1;
  }
  {
    int nc = info.n_channels;
    double *ch = (double *)malloc(sizeof(double) * (size_t)(T + 1) * nc);
    if (!ch) return 1;
    printf("wrote, in %s:\n", out);
    for (k = 0; k < n_pick; ++k) {
      tplvm_motion *mo = NULL;
      tplvm_root_state end;
      const start *s = &st_of[pick[k]];
      const char *n0 = tplvm_runtime_activity_name(rt, first_act[pick[k]]); /* NULL for -1 */
      const char *n1 = tplvm_runtime_activity_name(rt, last_act[pick[k]]);
      const char *nb0 = tplvm_runtime_activity_name(rt, s->act);
      char what[64];
      double dist;
      i = pick[k];
      /* the same character again, its channels kept: stepping is deterministic */
      tplvm_runtime_state_start(rt, chars[i], x0 + (size_t)i * q, &roots[i]);
      tplvm_runtime_state_frame(rt, chars[i], NULL, NULL, NULL, ch, NULL);
      for (t = 1; t <= T; ++t) {
        tplvm_runtime_advance(rt, chars[i]);
        tplvm_runtime_state_frame(rt, chars[i], NULL, NULL, NULL, ch + (size_t)t * nc, NULL);
      }
      tplvm_runtime_state_frame(rt, chars[i], NULL, NULL, NULL, NULL, &end);
      dist = hypot(end.position[(up + 1) % 3] - roots[i].position[(up + 1) % 3],
                   end.position[(up + 2) % 3] - roots[i].position[(up + 2) % 3]);
      snprintf(fpath, sizeof fpath, "%s/engine_character_%d.bvh", out, i);
      if ((r = tplvm_motion_create(NULL, sk, T + 1, ch, (size_t)nc, info.frame_time, &mo)) != TPLVM_OK ||
          (r = tplvm_bvh_save_file(mo, TPLVM_BVH_PORTABLE, fpath)) != TPLVM_OK) {
        fprintf(stderr, "engine_crowd: cannot write %s: %s\n", fpath, tplvm_result_string(r));
        return 1;
      }
      tplvm_motion_destroy(mo);
      if (s->seq < 0) snprintf(what, sizeof what, "the mean");
      else snprintf(what, sizeof what, "sequence %d", s->seq);
      printf("  %s  character %d: start %s of \"%s\" (%s), heading %.0f deg;\n    starts in "
             "\"%s\", ends in \"%s\" (%d change%s", fpath, i, what, nb0 ? nb0 : "",
             variant_name[s->variant], roots[i].heading, n0 ? n0 : "none", n1 ? n1 : "none",
             changes[i], changes[i] == 1 ? "" : "s");
      if (changes[i]) printf(", the first at frame %d", when[i]);
      printf("), %.2f units from where it started\n", dist);
    }
    free(ch);
  }

  free(block);
  free(chars);
  free(roots);
  free(st_of);
  free(x0);
  free(wrec);
  free(first_act);
  tplvm_runtime_destroy(rt);
  if (cnt.live != 0)
    fprintf(stderr, "engine_crowd: %lu bytes not freed\n", (unsigned long)cnt.live);
  return 0;
}
