/* scale_demo: a sparse (FITC) GPDM on a motion library of 20,000 frames, beside the exact
   GPDM on a 2,000-frame subsample of it, compared by what they are for: filling in the
   missing channels of held-out motion.

     scale_demo [--out DIR] [--iters K] [--data DIR] [--type fitc|dtc|vfe] [--threads T]
                [--cmu-stride S] [--only library|cmu]

   Library: 20 walks (0.8 to 1.8 m/s) and 20 runs (2.5 to 4.5 m/s) from the procedural gait
   generator (examples/gait.h), each in its own style (step length, arm swing, knee lift and
   lean spread over a low-discrepancy design), its own start phase and noise seed, 500 frames
   at 30 Hz: 20,000 frames, exported as BVH and read back, then 35 heading-invariant features
   per frame (tplvm_features_*, normalised over the library), as examples/gpdm_walk_run.c
   makes them. Two activities (walk, run), Q = 3, the default kernels (pose RBF + white,
   dynamics RBF + linear + white), balanced dynamics (weight D/Q), as that example fits.
     sparse  every frame: FITC (--type: DTC or the variational bound) with M = 200 inducing
             inputs for the pose GP and 100 for each activity's dynamics GP, learnt
     exact   the same model without the sparse approximation, on the middle 50 frames of
             every sequence (2,000 frames, each sequence kept contiguous for the dynamics)
   Both fit with tplvm_gplvm_fit (at most K iterations, default 1000) on a T-thread pool
   (default 2, tplvm_pthreads_create), a progress line every 50 iterations. Printed for each:
   the cost of one objective + gradient evaluation, the fit's wall time and iterations.
   Held out: a walk (1.25 m/s) and a run (3.3 m/s) in styles and with seeds not in the
   library, 90 frames each, lose the 7 right-leg features (hip 3, knee, ankle 2, toe: joint
   angles) over their second half; tplvm_gplvm_infer fills them in (y_full) frame by frame,
   and as one sequence under the activity's dynamics. The error is the RMS over the missing
   values, in degrees, beside a nearest-neighbour baseline (each frame's missing features
   from the library frame nearest in its observed ones).
   CMU: when DIR (--data; default $TPLVM_DATA, else ../shared/data) has Lawrence's
   subject-35 set (DIR/cmu/lawrence-preprocessed/text), the sparse model (M = 200, dyn_m =
   100) and the exact one, with the same Q, kernels, dynamics and iteration cap, fit its 31
   training sequences (walks one activity, the jogs of lbls columns 17-25 the other; 62
   channels, the root's ground position and heading as per-frame differences, every channel
   scaled to unit variance) at every S-th frame (--cmu-stride, default 2: 1,328 frames at
   15 Hz; 1: all 2,644 at 30 Hz, about 480 ms per exact evaluation against 55), and fill in
   the 7 right-leg channels (rfemur 3, rtibia, rfoot 2, rtoes) over the second half of the
   two test takes, the walk 35_29 and the jog 35_18, at the same rate. Printed: both errors
   (degrees), their ratio, and whether the sparse model's error is within 10% of the exact
   one's. Without the set it says so and skips.
   --only library / --only cmu runs one part; --threads 1 runs without the pool.
   Writes scale_demo.measures.tsv (the measures printed) and an empty scale_demo.figures.tsv
   in --out DIR (default out), for the report page (examples/report_page.c). About eight
   minutes on two busy cores at the defaults, most of it the two 1000-iteration library fits;
   --iters 50: under a minute. */
#define _POSIX_C_SOURCE 199309L /* clock_gettime (report.h), mkdir */
#define TPLVM_PTHREADS
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include "gait.h"
#include "report.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#define Q 3
#define NACT 2
#define SEQ_PER_ACT 20
#define NSEQ (NACT * SEQ_PER_ACT)
#define FRAMES 500  /* per library sequence */
#define SUB 50      /* frames of each sequence in the exact model's subsample */
#define HELD_T 90   /* frames of each held-out sequence */
#define M_POSE 200  /* inducing inputs of the pose GP */
#define M_DYN 100   /* of each activity's dynamics GP */
#define LOG_EVERY 50
#define DMAX 62
#define CMU_NT 2644
#define CMU_NL 31
#define CMU_NTEST 169

static void log_stderr(tplvm_log_level level, tplvm_result code, const char *msg, int line,
                       void *user) {
  (void)user;
  fprintf(stderr, "tplvm %s (%s, tplvm.h:%d): %s\n", level == TPLVM_LOG_ERROR ? "error" : "note",
          tplvm_result_string(code), line, msg ? msg : "");
}

/* ---- the procedural library ---------------------------------------------------------------- */

/* A procedural gait as a BVH motion: generated channels, exported by gait_to_bvh and parsed,
   so the model sees the skeleton a motion-capture file would give. */
static tplvm_motion *gait_motion(const gait_style *st, int frames, double phase0,
                                 unsigned long long seed) {
  gait_params gp;
  double *ch = (double *)malloc(sizeof(double) * (size_t)frames * GAIT_CHANNELS);
  char *buf = NULL;
  size_t len;
  tplvm_motion *m = NULL;
  tplvm_parse_info err;
  memset(&gp, 0, sizeof gp);
  gp.fps = 30.0;
  gp.frames = frames;
  gp.phase0 = phase0;
  gp.seed = seed;
  gp.noise = 0.5;
  if (ch && gait_generate(st, &gp, ch, NULL, NULL, NULL) == 0) {
    len = gait_to_bvh(ch, frames, gp.fps, NULL, 0);
    if ((buf = (char *)malloc(len + 1)) != NULL) {
      gait_to_bvh(ch, frames, gp.fps, buf, len + 1);
      if (tplvm_bvh_load(NULL, buf, len, &m, &err) != TPLVM_OK) {
        fprintf(stderr, "scale_demo: gait BVH, line %d: %s\n", err.line, err.what);
        m = NULL;
      }
    }
  }
  free(buf);
  free(ch);
  return m;
}

/* Radical inverse of k in base b: a low-discrepancy point in [0, 1). */
static double radical_inverse(int k, int b) {
  double f = 1.0, r = 0.0;
  while (k > 0) {
    f /= b;
    r += f * (k % b);
    k /= b;
  }
  return r;
}

/* Style of library sequence k (0 .. SEQ_PER_ACT - 1) of an activity: the speed evenly over
   the activity's range, the four style factors on a Halton design (bases 2, 3, 5, 7). */
static void library_style(gait_activity a, int k, gait_style *s) {
  double u = (k + 0.5) / SEQ_PER_ACT;
  gait_default_style(a, a == GAIT_RUN ? 2.5 + 2.0 * u : 0.8 + 1.0 * u, s);
  s->stride_scale = 0.8 + 0.4 * radical_inverse(k + 1, 2);
  s->arm_swing = 0.6 + 0.8 * radical_inverse(k + 1, 3);
  s->knee_lift = 0.8 + 0.4 * radical_inverse(k + 1, 5);
  s->lean = 0.6 + 0.8 * radical_inverse(k + 1, 7);
}

/* First feature column of a joint's channels: the root's 6 channels are 7 features, every
   other channel one (tplvm_features, heading-invariant, nothing dropped). -1: no such joint. */
static int feature_of_joint(const tplvm_motion *sk, const char *name) {
  int j;
  for (j = 0; j < sk->n_joints; ++j)
    if (!strcmp(sk->joints[j].name, name)) return sk->joints[j].first_channel + 1;
  return -1;
}

/* ---- fits, timings, reconstruction --------------------------------------------------------- */

typedef struct fit_result {
  double eval_ms, fit_s, fx, infer_s; /* infer_s: the held-out sets, both ways */
  int iters, n_params;
  tplvm_result stop;
} fit_result;

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return x < y ? -1 : x > y;
}

/* Median wall time of 5 objective + gradient evaluations at the model's parameters (ms). */
static double eval_ms(tplvm_gplvm *m) {
  int np = tplvm_gplvm_num_params(m), r;
  double *p = (double *)malloc(sizeof(double) * 2 * (size_t)np), f, t[5];
  if (!p) return NAN;
  tplvm_gplvm_get_params(m, p);
  for (r = 0; r < 5; ++r) {
    double t0 = wall_seconds();
    if (tplvm_gplvm_objective(m, p, &f, p + np) != TPLVM_OK) {
      free(p);
      return NAN;
    }
    t[r] = 1e3 * (wall_seconds() - t0);
  }
  free(p);
  qsort(t, 5, sizeof t[0], cmp_double);
  return t[2];
}

/* Creates and fits one model, printing its size, the cost of an evaluation and the fit's
   progress. NULL on failure (said on stderr). */
static tplvm_gplvm *fit_model(const tplvm_context *ctx, const tplvm_gplvm_desc *desc, int iters,
                              const char *what, fit_result *res) {
  tplvm_gplvm *m = NULL;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_result r;
  fit_log flog;
  double t0;
  memset(res, 0, sizeof *res);
  t0 = wall_seconds();
  if ((r = tplvm_gplvm_create(ctx, desc, &m)) != TPLVM_OK) {
    fprintf(stderr, "scale_demo: %s: create failed: %s\n", what, tplvm_result_string(r));
    return NULL;
  }
  res->n_params = tplvm_gplvm_num_params(m);
  res->eval_ms = eval_ms(m);
  printf("%s: N = %d, %d parameters (created in %.1f s); one objective + gradient %.1f ms\n",
         what, desc->n, res->n_params, wall_seconds() - t0, res->eval_ms);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  fit_log_start(&flog, LOG_EVERY, "  ");
  t0 = wall_seconds();
  r = tplvm_gplvm_fit(m, &prm, fit_log_progress, &flog, &rep);
  res->fit_s = wall_seconds() - t0;
  if (r < 0) {
    fprintf(stderr, "scale_demo: %s: fit failed: %s\n", what, tplvm_result_string(r));
    tplvm_gplvm_destroy(m);
    return NULL;
  }
  fit_log_summary(&flog, r, &rep, &prm, iters == 1000 ? "the default; --iters K" : "--iters K");
  res->iters = rep.iterations;
  res->stop = r;
  res->fx = rep.fx;
  return m;
}

/* Held-out sequences with a block of missing values: columns cols[0 .. ncols) over the
   second half of each. */
typedef struct held_set {
  int n;                  /* sequences */
  const double *y[2];     /* T[s] x d each, data units */
  int T[2], act[2];
  const char *name[2];
  const int *cols;
  int ncols, d;
  const double *unit;     /* d entries: what one data unit is in degrees */
} held_set;

static int held_missing(const held_set *h, int s, int t, int c) {
  int k;
  if (t < h->T[s] / 2) return 0;
  for (k = 0; k < h->ncols; ++k)
    if (h->cols[k] == c) return 1;
  return 0;
}

/* RMS (degrees) over the missing values; mode 0: frame by frame, 1: each sequence under its
   activity's dynamics, 2: nearest neighbour among the n training frames ytr (in the model's
   normalised units). Per sequence into rms[s], both together into *all. */
static int reconstruct(const tplvm_gplvm *m, const held_set *h, int mode, const double *ytr,
                       int n, double *rms, double *all) {
  double se_all = 0.0, scale[DMAX];
  int s, t, c, cnt_all = 0, d = h->d;
  if (tplvm_gplvm_normalisation(m, NULL, scale) != TPLVM_OK) return 0;
  for (s = 0; s < h->n; ++s) {
    const int T = h->T[s];
    double *yq = (double *)malloc(sizeof(double) * T * d * 2), *yf = yq + (size_t)T * d, se = 0.0;
    double *x = (double *)malloc(sizeof(double) * T * Q);
    int cnt = 0;
    tplvm_result r;
    if (!yq || !x) return 0;
    for (t = 0; t < T; ++t)
      for (c = 0; c < d; ++c) yq[t * d + c] = held_missing(h, s, t, c) ? NAN : h->y[s][t * d + c];
    if (mode < 2) {
      r = tplvm_gplvm_infer(m, T, yq, d, mode ? h->act[s] : -1, NULL, x, Q, yf, d, NULL);
      if (r < 0) {
        fprintf(stderr, "scale_demo: infer failed: %s\n", tplvm_result_string(r));
        free(yq);
        free(x);
        return 0;
      }
    } else {
      for (t = 0; t < T; ++t) {
        double best = HUGE_VAL;
        int i, bi = 0;
        for (i = 0; i < n; ++i) {
          double dd = 0.0;
          for (c = 0; c < d; ++c) {
            double v = yq[t * d + c];
            if (v == v) {
              double e = (v - ytr[(size_t)i * d + c]) / scale[c];
              dd += e * e;
            }
          }
          if (dd < best) {
            best = dd;
            bi = i;
          }
        }
        for (c = 0; c < d; ++c)
          yf[t * d + c] = yq[t * d + c] == yq[t * d + c] ? yq[t * d + c] : ytr[(size_t)bi * d + c];
      }
    }
    for (t = 0; t < T; ++t)
      for (c = 0; c < d; ++c)
        if (held_missing(h, s, t, c)) {
          double e = (yf[t * d + c] - h->y[s][t * d + c]) * h->unit[c];
          se += e * e;
          ++cnt;
        }
    rms[s] = sqrt(se / cnt);
    se_all += se;
    cnt_all += cnt;
    free(yq);
    free(x);
  }
  *all = sqrt(se_all / cnt_all);
  return 1;
}

/* Errors of one model (modes 0, 1) on a held-out set: err[mode][0..n) per sequence,
   err[mode][2] both; the time it took into *secs. */
static int model_errors(const tplvm_gplvm *m, const held_set *h, double err[2][3], double *secs) {
  double t0 = wall_seconds();
  int mode;
  for (mode = 0; mode < 2; ++mode)
    if (!reconstruct(m, h, mode, NULL, 0, err[mode], &err[mode][2])) return 0;
  *secs = wall_seconds() - t0;
  return 1;
}

static const char *stop_word(tplvm_result r) {
  return r == TPLVM_STOP_MAX_ITERATIONS ? "at the cap" : "converged";
}

/* ---- CMU subject 35 ----------------------------------------------------------------------- */

/* Ground-plane position (tx, tz) and heading (ry) of CMU rows as per-frame differences (the
   heading wrapped to [-180, 180)), the first frame taking the second's, as
   examples/gpdm_walk_run.c and tests/test_infer_cmu.c do. */
static void cmu_root_differences(double *y, int rows, int d) {
  int i, k, ch[3] = {0, 2, 4};
  for (k = 0; k < 3; ++k)
    for (i = rows - 1; i >= 0; --i) {
      double v = i > 0 ? y[i * d + ch[k]] - y[(i - 1) * d + ch[k]] : 0.0;
      if (k == 2) v = v - 360.0 * floor((v + 180.0) / 360.0);
      y[i * d + ch[k]] = v;
    }
  for (k = 0; k < 3; ++k) y[ch[k]] = y[d + ch[k]];
}

typedef struct cmu_set {
  double *y, *held[2]; /* training (n x 62, sequences in lbls order), test walk 35_29, jog 35_18 */
  int n, nseq, lens[CMU_NL], acts[CMU_NL], T[2];
} cmu_set;

/* Lawrence's set, every stride-th frame of each take: 0 when the files are not there
   (nothing allocated). */
static int load_cmu(const char *dir, int stride, cmu_set *cs) {
  const char *sub = "cmu/lawrence-preprocessed/text";
  char path[1024];
  double *all = (double *)malloc(sizeof(double) * CMU_NT * DMAX);
  double *lb = (double *)malloc(sizeof(double) * CMU_NT * CMU_NL);
  double *tst = (double *)malloc(sizeof(double) * CMU_NTEST * DMAX);
  double *tl = (double *)malloc(sizeof(double) * CMU_NTEST * 2);
  int ok = all && lb && tst && tl, s, i, k;
  memset(cs, 0, sizeof *cs);
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/Y.txt", dir, sub);
    ok = read_numbers(path, CMU_NT * DMAX, all);
  }
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/lbls.txt", dir, sub);
    ok = read_numbers(path, CMU_NT * CMU_NL, lb);
  }
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/Ytest.txt", dir, sub);
    ok = read_numbers(path, CMU_NTEST * DMAX, tst);
  }
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/lblstest.txt", dir, sub);
    ok = read_numbers(path, CMU_NTEST * 2, tl);
  }
  if (ok) {
    cs->y = (double *)malloc(sizeof(double) * CMU_NT * DMAX);
    cs->held[0] = (double *)malloc(sizeof(double) * CMU_NTEST * DMAX);
    cs->held[1] = (double *)malloc(sizeof(double) * CMU_NTEST * DMAX);
    ok = cs->y && cs->held[0] && cs->held[1];
  }
  for (s = 0; ok && s < CMU_NL; ++s) { /* walks, and the jogs of lbls columns 17-25 */
    int j = 0;
    cs->lens[s] = 0;
    for (i = 0; i < CMU_NT; ++i)
      if (lb[i * CMU_NL + s] > 0.5 && j++ % stride == 0)
        memcpy(cs->y + (size_t)(cs->n + cs->lens[s]++) * DMAX, all + (size_t)i * DMAX,
               sizeof(double) * DMAX);
    cmu_root_differences(cs->y + (size_t)cs->n * DMAX, cs->lens[s], DMAX);
    cs->acts[s] = s >= 16 && s <= 24;
    cs->n += cs->lens[s];
  }
  cs->nseq = CMU_NL;
  for (k = 0; ok && k < 2; ++k) { /* lblstest column 2: 35_29 (walk), column 1: 35_18 (jog) */
    int j = 0;
    for (i = 0; i < CMU_NTEST; ++i)
      if (tl[i * 2 + (k ? 0 : 1)] > 0.5 && j++ % stride == 0)
        memcpy(cs->held[k] + (size_t)cs->T[k]++ * DMAX, tst + (size_t)i * DMAX,
               sizeof(double) * DMAX);
    cmu_root_differences(cs->held[k], cs->T[k], DMAX);
  }
  free(all);
  free(lb);
  free(tst);
  free(tl);
  if (!ok) {
    free(cs->y);
    free(cs->held[0]);
    free(cs->held[1]);
    memset(cs, 0, sizeof *cs);
  }
  return ok;
}

/* ---- the two parts ------------------------------------------------------------------------ */

static const char *const type_name[TPLVM_SPARSE_TYPE_COUNT] = {"exact", "DTC", "FITC", "VFE"};

/* One summary row: the model, its evaluation cost, fit time and iterations, and its errors
   frame by frame and as a sequence (first sequence, second, both). */
static void summary_row(const char *name, const fit_result *f, double err[2][3]) {
  printf("  %-28s %9.1f %8.1f %5d %-4s %8.1f %6.2f %6.2f %6.2f  %6.2f %6.2f %6.2f\n", name,
         f->eval_ms, f->fit_s, f->iters, f->stop == TPLVM_STOP_MAX_ITERATIONS ? "cap" : "",
         f->infer_s, err[0][0], err[0][1], err[0][2], err[1][0], err[1][1], err[1][2]);
}

static void summary_head(const char *a, const char *b) {
  printf("  %-28s %9s %8s %10s %8s %6s %6s %6s  %6s %6s %6s\n", "", "eval (ms)", "fit (s)",
         "iterations", "infer (s)", a, b, "both", a, b, "both");
  printf("  %-28s %9s %8s %10s %8s %-20s  %-20s\n", "", "", "", "", "", "   frame by frame",
         "   as a sequence");
}

/* The procedural library: the sparse model on all of it, the exact one on the subsample. */
static int run_library(const tplvm_context *ctx, int iters, tplvm_sparse_type type,
                       report_files *rf) {
  static const char *const right_leg[4] = {"RightHip", "RightKnee", "RightAnkle", "RightToe"};
  int i, s, c, k, n = 0, d, nsub = 0, cols[8], ncols = 0, ok = 0;
  int lens[NSEQ], acts[NSEQ], sub_lens[NSEQ];
  double *y = NULL, *ysub = NULL, *held[2] = {NULL, NULL}, fmean[DMAX], fscale[DMAX];
  double err_s[2][3], err_e[2][3], err_nn[3];
  tplvm_motion *seq[NSEQ], *held_m[2] = {NULL, NULL};
  tplvm_features *fe = NULL;
  tplvm_features_desc fd;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *sparse = NULL, *exact = NULL;
  fit_result fs, fx;
  held_set hs;
  tplvm_result r;
  gait_style hst[2];
  char what[160];

  /* the library, the held-out walk and run, the feature mapping */
  memset(seq, 0, sizeof seq);
  for (s = 0; s < NSEQ; ++s) {
    gait_style st;
    gait_activity a = s < SEQ_PER_ACT ? GAIT_WALK : GAIT_RUN;
    library_style(a, s % SEQ_PER_ACT, &st);
    if (!(seq[s] = gait_motion(&st, FRAMES, GAIT_TWO_PI * radical_inverse(s + 1, 11),
                               1000 + (unsigned long long)s)))
      goto done;
    lens[s] = seq[s]->n_frames;
    acts[s] = a;
    n += lens[s];
  }
  gait_default_style(GAIT_WALK, 1.25, &hst[0]);
  hst[0].stride_scale = 1.05; hst[0].arm_swing = 1.15; hst[0].knee_lift = 0.95; hst[0].lean = 0.9;
  gait_default_style(GAIT_RUN, 3.3, &hst[1]);
  hst[1].stride_scale = 0.95; hst[1].arm_swing = 0.85; hst[1].knee_lift = 1.1; hst[1].lean = 1.1;
  for (k = 0; k < 2; ++k)
    if (!(held_m[k] = gait_motion(&hst[k], HELD_T, 0.4 + 2.0 * k, 7001 + (unsigned long long)k)))
      goto done;
  memset(&fd, 0, sizeof fd);
  fd.up = TPLVM_UP_Z; /* gait.h's world: x forward, y left, z up */
  r = tplvm_features_create(ctx, &fd, NSEQ, (const tplvm_motion *const *)seq, &fe);
  if (r != TPLVM_OK) {
    fprintf(stderr, "scale_demo: features: %s\n", tplvm_result_string(r));
    goto done;
  }
  d = tplvm_features_dim(fe);
  if (d > DMAX) goto done;
  tplvm_features_normalisation(fe, fmean, fscale);
  y = (double *)malloc(sizeof(double) * (size_t)n * d);
  ysub = (double *)malloc(sizeof(double) * (size_t)NSEQ * SUB * d);
  held[0] = (double *)malloc(sizeof(double) * 2 * HELD_T * d);
  if (!y || !ysub || !held[0]) goto done;
  held[1] = held[0] + (size_t)HELD_T * d;
  for (s = 0, i = 0; s < NSEQ; i += lens[s], ++s) { /* the exact model's: the middle SUB frames */
    int from = (lens[s] - SUB) / 2;
    tplvm_features_encode(fe, seq[s], y + (size_t)i * d, (size_t)d);
    memcpy(ysub + (size_t)nsub * d, y + (size_t)(i + from) * d, sizeof(double) * SUB * d);
    sub_lens[s] = SUB;
    nsub += SUB;
  }
  for (k = 0; k < 2; ++k) tplvm_features_encode(fe, held_m[k], held[k], (size_t)d);
  for (k = 0; k < 4; ++k) { /* the right leg's features: hip 3, knee 1, ankle 2, toe 1 */
    int j, f0 = feature_of_joint(seq[0], right_leg[k]);
    for (j = 0; j < seq[0]->n_joints; ++j)
      if (!strcmp(seq[0]->joints[j].name, right_leg[k]))
        for (c = 0; c < seq[0]->joints[j].n_channels && ncols < 8; ++c) cols[ncols++] = f0 + c;
  }
  printf("scale_demo: a library of %d walks (0.8-1.8 m/s) and %d runs (2.5-4.5 m/s) from the "
         "procedural gait generator,\n  each in its own style, %d frames at 30 Hz: %d frames, "
         "%d features each (%d joints, %d channels as BVH);\n  held out: a walk at %.2f m/s and a "
         "run at %.1f m/s in other styles, %d frames each,\n  missing the %d right-leg features "
         "over their second half\n", SEQ_PER_ACT, SEQ_PER_ACT, FRAMES, n, d, seq[0]->n_joints,
         seq[0]->n_channels, hst[0].speed, hst[1].speed, HELD_T, ncols);
  report_measure(rf, "library", "%d frames (%d walks, %d runs of %d frames), %d features", n,
                 SEQ_PER_ACT, SEQ_PER_ACT, FRAMES, d);

  /* the sparse model on everything */
  memset(&desc, 0, sizeof desc);
  desc.n = n;
  desc.d = d;
  desc.q = Q;
  desc.y = y;
  desc.dynamics.n_sequences = NSEQ;
  desc.dynamics.seq_length = lens;
  desc.dynamics.seq_activity = acts;
  desc.dynamics.n_activities = NACT;
  desc.dynamics.balanced = 1;
  desc.sparse.type = type;
  desc.sparse.m = M_POSE;
  desc.sparse.dyn_m = M_DYN;
  snprintf(what, sizeof what, "\n%s GPDM (M = %d pose, %d per activity's dynamics) on the whole "
           "library", type_name[type], M_POSE, M_DYN);
  if (!(sparse = fit_model(ctx, &desc, iters, what, &fs))) goto done;
  /* the exact model on the subsample */
  desc.n = nsub;
  desc.y = ysub;
  desc.dynamics.seq_length = sub_lens;
  memset(&desc.sparse, 0, sizeof desc.sparse);
  snprintf(what, sizeof what, "\nexact GPDM on the subsample (the middle %d frames of each "
           "sequence)", SUB);
  if (!(exact = fit_model(ctx, &desc, iters, what, &fx))) goto done;

  /* missing data */
  memset(&hs, 0, sizeof hs);
  hs.n = 2;
  hs.y[0] = held[0];
  hs.y[1] = held[1];
  hs.T[0] = hs.T[1] = HELD_T;
  hs.act[0] = 0;
  hs.act[1] = 1;
  hs.cols = cols;
  hs.ncols = ncols;
  hs.d = d;
  hs.unit = fscale; /* a joint-angle feature is (angle - mean) / scale: times scale, degrees */
  if (!model_errors(sparse, &hs, err_s, &fs.infer_s) ||
      !model_errors(exact, &hs, err_e, &fx.infer_s) ||
      !reconstruct(sparse, &hs, 2, y, n, err_nn, &err_nn[2]))
    goto done;
  printf("\nsummary, procedural library: RMS of the %d missing right-leg angles (degrees)\n",
         ncols);
  summary_head("walk", "run");
  summary_row(type_name[type], &fs, err_s);
  summary_row("exact, 2,000-frame subsample", &fx, err_e);
  printf("  nearest library frame (walk, run, both): %.2f %.2f %.2f\n", err_nn[0], err_nn[1],
         err_nn[2]);
  printf("  %s on %d frames against exact on %d: error ratio %.2f frame by frame, %.2f as a "
         "sequence; %.2fx the time per evaluation\n", type_name[type], n, nsub,
         err_s[0][2] / err_e[0][2], err_s[1][2] / err_e[1][2], fs.eval_ms / fx.eval_ms);
  report_measure(rf, "sparse model", "%s, M = %d, dyn_m = %d, N = %d: %.1f ms per objective + "
                 "gradient, fit %.1f s, %d iterations (%s)", type_name[type], M_POSE, M_DYN, n,
                 fs.eval_ms, fs.fit_s, fs.iters, stop_word(fs.stop));
  report_measure(rf, "exact model", "N = %d (subsample): %.1f ms per objective + gradient, fit "
                 "%.1f s, %d iterations (%s)", nsub, fx.eval_ms, fx.fit_s, fx.iters,
                 stop_word(fx.stop));
  report_measure(rf, "missing right leg, RMS (degrees), frame by frame",
                 "%s %.2f, exact %.2f, nearest library frame %.2f", type_name[type], err_s[0][2],
                 err_e[0][2], err_nn[2]);
  report_measure(rf, "missing right leg, RMS (degrees), as a sequence", "%s %.2f, exact %.2f",
                 type_name[type], err_s[1][2], err_e[1][2]);
  ok = 1;
done:
  tplvm_gplvm_destroy(sparse);
  tplvm_gplvm_destroy(exact);
  for (s = 0; s < NSEQ; ++s) tplvm_motion_destroy(seq[s]);
  for (k = 0; k < 2; ++k) tplvm_motion_destroy(held_m[k]);
  tplvm_features_destroy(fe);
  free(y);
  free(ysub);
  free(held[0]);
  return ok;
}

/* CMU subject 35: both models on the same frames. 1: done or skipped, 0: failed. */
static int run_cmu(const tplvm_context *ctx, const char *data, int stride, int iters,
                   tplvm_sparse_type type, report_files *rf) {
  /* the right leg: rfemur 3, rtibia, rfoot 2, rtoes (channel_names.txt) */
  static const int cmu_cols[7] = {13, 14, 15, 16, 17, 18, 19};
  double unit[DMAX], ec_s[2][3], ec_e[2][3], ec_nn[3], ratio[2];
  tplvm_gplvm_desc desc;
  tplvm_gplvm *sparse = NULL, *exact = NULL;
  fit_result fs, fx;
  held_set hc;
  cmu_set cs;
  char what[128];
  int c, k, ok = 0;
  if (!load_cmu(data, stride, &cs)) {
    printf("\nCMU: no subject-35 set at %s/cmu/lawrence-preprocessed/text (--data DIR or "
           "TPLVM_DATA): skipped\n", data);
    report_measure(rf, "CMU subject 35", "skipped: no data at %s", data);
    return 1;
  }
  for (c = 0; c < DMAX; ++c) unit[c] = 1.0; /* the channels are degrees already */
  printf("\nCMU subject 35 (%s): %d training sequences, %d frames of %d channels at %g Hz "
         "(every %s frame);\n  held out: walk 35_29 (%d frames), jog 35_18 (%d frames), missing "
         "the 7 right-leg channels over their second half\n", data, cs.nseq, cs.n, DMAX,
         30.0 / stride, stride == 1 ? "" : stride == 2 ? "second" : "stride-th", cs.T[0], cs.T[1]);
  memset(&desc, 0, sizeof desc);
  desc.n = cs.n;
  desc.d = DMAX;
  desc.q = Q;
  desc.y = cs.y;
  desc.scale_data = 1; /* lengths and degrees */
  desc.dynamics.n_sequences = cs.nseq;
  desc.dynamics.seq_length = cs.lens;
  desc.dynamics.seq_activity = cs.acts;
  desc.dynamics.n_activities = NACT;
  desc.dynamics.balanced = 1;
  desc.sparse.type = type;
  desc.sparse.m = M_POSE;
  desc.sparse.dyn_m = M_DYN;
  snprintf(what, sizeof what, "\nCMU: %s GPDM (M = %d pose, %d per activity's dynamics)",
           type_name[type], M_POSE, M_DYN);
  if (!(sparse = fit_model(ctx, &desc, iters, what, &fs))) goto done;
  memset(&desc.sparse, 0, sizeof desc.sparse);
  if (!(exact = fit_model(ctx, &desc, iters, "\nCMU: exact GPDM", &fx))) goto done;
  memset(&hc, 0, sizeof hc);
  hc.n = 2;
  hc.y[0] = cs.held[0];
  hc.y[1] = cs.held[1];
  hc.T[0] = cs.T[0];
  hc.T[1] = cs.T[1];
  hc.act[0] = 0;
  hc.act[1] = 1;
  hc.cols = cmu_cols;
  hc.ncols = 7;
  hc.d = DMAX;
  hc.unit = unit;
  if (!model_errors(sparse, &hc, ec_s, &fs.infer_s) ||
      !model_errors(exact, &hc, ec_e, &fx.infer_s) ||
      !reconstruct(exact, &hc, 2, cs.y, cs.n, ec_nn, &ec_nn[2]))
    goto done;
  ratio[0] = ec_s[0][2] / ec_e[0][2];
  ratio[1] = ec_s[1][2] / ec_e[1][2];
  printf("\nsummary, CMU subject 35: RMS of the 7 missing right-leg channels (degrees)\n");
  summary_head("walk", "jog");
  summary_row(type_name[type], &fs, ec_s);
  summary_row("exact", &fx, ec_e);
  printf("  nearest training frame (walk, jog, both): %.2f %.2f %.2f\n", ec_nn[0], ec_nn[1],
         ec_nn[2]);
  for (k = 0; k < 2; ++k)
    printf("  %s: %s %.2f, exact %.2f degrees, ratio %.3f: %s\n",
           k ? "as a sequence " : "frame by frame", type_name[type], ec_s[k][2], ec_e[k][2],
           ratio[k], ratio[k] > 1.10 ? "NOT within 10% of the exact error"
                     : ratio[k] > 1.0 ? "within 10% of the exact error"
                                      : "within 10% of the exact error (below it)");
  report_measure(rf, "CMU: sparse model", "%s, M = %d, dyn_m = %d, N = %d: %.1f ms per "
                 "evaluation, fit %.1f s, %d iterations (%s)", type_name[type], M_POSE, M_DYN,
                 cs.n, fs.eval_ms, fs.fit_s, fs.iters, stop_word(fs.stop));
  report_measure(rf, "CMU: exact model", "N = %d: %.1f ms per evaluation, fit %.1f s, %d "
                 "iterations (%s)", cs.n, fx.eval_ms, fx.fit_s, fx.iters, stop_word(fx.stop));
  for (k = 0; k < 2; ++k)
    report_measure(rf, k ? "CMU: missing right leg, RMS (degrees), as a sequence"
                         : "CMU: missing right leg, RMS (degrees), frame by frame",
                   "%s %.2f, exact %.2f: ratio %.3f (%swithin 10%%)", type_name[type],
                   ec_s[k][2], ec_e[k][2], ratio[k], ratio[k] <= 1.10 ? "" : "not ");
  report_measure(rf, "CMU: nearest training frame, RMS (degrees)", "%.2f", ec_nn[2]);
  ok = 1;
done:
  tplvm_gplvm_destroy(sparse);
  tplvm_gplvm_destroy(exact);
  free(cs.y);
  free(cs.held[0]);
  free(cs.held[1]);
  return ok;
}

/* ---- main ---------------------------------------------------------------------------------- */

int main(int argc, char **argv) {
  const char *out = "out", *data = getenv("TPLVM_DATA");
  int iters = 1000, threads = 2, only = 0, stride = 2, i, ok = 1;
  tplvm_sparse_type type = TPLVM_SPARSE_FITC;
  double t_start = wall_seconds();
  tplvm_context ctx;
  report_files rf;
  tplvm_result r;

  setvbuf(stdout, NULL, _IOLBF, 0); /* progress lines show through a pipe or a log file too */
  if (!data || !*data) data = "../shared/data";
  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (!strcmp(argv[i], "--iters") && i + 1 < argc) iters = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--data") && i + 1 < argc) data = argv[++i];
    else if (!strcmp(argv[i], "--threads") && i + 1 < argc) threads = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--cmu-stride") && i + 1 < argc) stride = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--only") && i + 1 < argc && !strcmp(argv[i + 1], "library"))
      only = 1, ++i;
    else if (!strcmp(argv[i], "--only") && i + 1 < argc && !strcmp(argv[i + 1], "cmu"))
      only = 2, ++i;
    else if (!strcmp(argv[i], "--type") && i + 1 < argc) {
      ++i;
      if (!strcmp(argv[i], "fitc")) type = TPLVM_SPARSE_FITC;
      else if (!strcmp(argv[i], "dtc")) type = TPLVM_SPARSE_DTC;
      else if (!strcmp(argv[i], "vfe")) type = TPLVM_SPARSE_VFE;
      else {
        fprintf(stderr, "scale_demo: --type fitc, dtc or vfe\n");
        return 2;
      }
    } else {
      fprintf(stderr, "usage: %s [--out DIR] [--iters K] [--data DIR] [--type fitc|dtc|vfe] "
              "[--threads T] [--cmu-stride S] [--only library|cmu]\n", argv[0]);
      return 2;
    }
  }
  if (iters < 1) iters = 1;
  if (threads < 1) threads = 1;
  if (stride < 1) stride = 1;
  if (mkdir(out, 0777) != 0 && errno != EEXIST) {
    fprintf(stderr, "scale_demo: cannot create %s\n", out);
    return 1;
  }
  if (!report_open(&rf, out, "scale_demo")) {
    fprintf(stderr, "scale_demo: cannot write the report files in %s\n", out);
    return 1;
  }
  memset(&ctx, 0, sizeof ctx);
  ctx.logger.func = log_stderr;
  if (threads > 1 && (r = tplvm_pthreads_create(&ctx, threads, &ctx.parallel)) != TPLVM_OK) {
    fprintf(stderr, "scale_demo: thread pool: %s\n", tplvm_result_string(r));
    return 1;
  }
  printf("scale_demo: %s against exact GPDMs, Q = %d; fits capped at %d iterations, on a "
         "%d-thread pool\n\n", type_name[type], Q, iters, threads);
  report_measure(&rf, "settings", "%s, Q = %d, at most %d iterations, %d threads",
                 type_name[type], Q, iters, threads);
  if (only != 2) ok = run_library(&ctx, iters, type, &rf);
  if (ok && only != 1) ok = run_cmu(&ctx, data, stride, iters, type, &rf);
  if (threads > 1) tplvm_pthreads_destroy(&ctx.parallel);
  if (!report_close(&rf)) {
    fprintf(stderr, "scale_demo: cannot write the report files in %s\n", out);
    return 1;
  }
  if (!ok) return 1;
  printf("\nwrote %s/scale_demo.measures.tsv (the measures above, for the report page); "
         "%.0f s in all\n", out, wall_seconds() - t_start);
  return 0;
}
