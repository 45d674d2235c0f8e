/* animate_walk: character animation from constraints (paper Sec. 5.2, Eqs. 10-12, Figs. 5-6).
   A GPDM learnt on walks gives the prior; tplvm_animate finds the whole sequence of poses,
   latent points and the root's start that satisfies joint-position constraints at some frames
   (the MAP of Eq. 12, batch over the sequence), and the result is written as BVH.

     animate_walk [--out DIR] [--iters K] [--cmu DIR]

   --iters K: L-BFGS iterations of each GPDM fit (default 200); each solve uses the library's
   default rounds (at most 15) of 500 iterations.

   Data: four walks (1.0, 1.25, 1.5, 1.75 m/s, 60 frames at 30 Hz each) from the procedural
   gait generator (examples/gait.h), exported as BVH (Z up, metres) and read back with
   tplvm_bvh_load; heading-invariant features (tplvm_features_*), a balanced GPDM with Q = 3.
   Each case takes the constraints from a held-out walk made here (other seed, phase and
   speed or style than any training walk), turned and moved on the ground so that the start
   search has to find where and which way to walk:
     (a) contacts     a 1.2 m/s walk from its foot contacts only: heel and toe positions at
                      each heel strike
     (b) generalise   a walk in a style not in training (1.4 m/s, strides x1.25, knee lift
                      x1.3, arm swing x0.7) from its foot contacts
     (c) trajectory   a 1.35 m/s walk from its foot trajectories: both ankles at every frame
   With --cmu DIR (e.g. ../shared/data) the same three cases on CMU motion capture (BVH,
   cgspeed's Daz skeleton, 120 Hz taken at 30 Hz, centimetres, Y up): (a) subject 7's walks
   07_01, 07_02 for training and the contacts of 07_03, (b) the contacts of subject 8's walk
   08_01 on that model, (c) a forward jump from foot trajectories, trained on subject 13's
   jumps 13_11, 13_13, 13_19 and animated from both feet of 13_32 at every frame; and
     (d) held-out     subject 7 from ASF/AMC (07-walk.asf, units of 1/0.45 inch, Y up):
                      nine walks 07_01, 07_02, 07_04 to 07_10 (60 frames each from 120 Hz
                      frame 40) for training, 07_11 (40 frames) from both foot joints at every
                      5th frame.
   For each case the program prints the residuals (computed here: the result decoded and its
   forward kinematics measured against the targets), the objective's terms, the joint-angle
   error against the held-out motion beside a nearest-neighbour baseline (the window of
   consecutive training frames, placed rigidly on the ground, that best fits the same
   constraints), and the wall-clock time, and writes into DIR (default out):
     animate_<case>.bvh         the animated motion
     animate_<case>_truth.bvh   the held-out motion the constraints came from
     animate_<case>.svg         stick figures (joint positions from tplvm_fk) of the animated
                                motion over the held-out one, side on, at the constrained
                                frames and a few free ones, the constraint targets marked
     animate_walk.measures.tsv, .figures.tsv   what it printed, for the report page
   (ASF/AMC motions are written through tplvm_motion_to_bvh). */
#define _POSIX_C_SOURCE 199309L /* clock_gettime (report.h), mkdir */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include "gait.h"
#include "report.h"
#include "plot.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#define Q 3
#define MAXSEQ 9
#define MAXJ 64
#define PI 3.14159265358979323846

static void log_stderr(tplvm_log_level level, tplvm_result code, const char *msg, int line,
                       void *user) {
  (void)user;
  fprintf(stderr, "tplvm %s (%s, tplvm.h:%d): %s\n", level == TPLVM_LOG_ERROR ? "error" : "note",
          tplvm_result_string(code), line, msg ? msg : "");
}

/* wall-clock seconds since `since` (a wall_seconds() value) */
static double seconds(double since) { return wall_seconds() - since; }

/* ---- motions ------------------------------------------------------------------------------ */

/* A procedural walk as a BVH motion; lc, rc (optional) get the heel-strike flags. */
static tplvm_motion *gait_motion(const gait_style *st, int frames, unsigned long long seed,
                                 double phase0, int *lc, int *rc) {
  gait_params gp;
  double *ch = (double *)malloc(sizeof(double) * (size_t)frames * GAIT_CHANNELS);
  size_t len;
  char *buf = NULL;
  tplvm_motion *m = NULL;
  tplvm_parse_info err;
  memset(&gp, 0, sizeof gp);
  gp.fps = 30.0;
  gp.frames = frames;
  gp.seed = seed;
  gp.noise = 0.3;
  gp.phase0 = phase0;
  if (ch && gait_generate(st, &gp, ch, NULL, lc, rc) == 0) {
    len = gait_to_bvh(ch, frames, 30.0, NULL, 0);
    buf = (char *)malloc(len + 1);
    if (buf) {
      gait_to_bvh(ch, frames, 30.0, buf, len + 1);
      if (tplvm_bvh_load(NULL, buf, len, &m, &err) != TPLVM_OK) {
        fprintf(stderr, "animate_walk: gait BVH, line %d: %s\n", err.line, err.what);
        m = NULL;
      }
    }
  }
  free(buf);
  free(ch);
  return m;
}

/* Turn a Z-up motion whose root rotation starts with Zrotation by `heading` degrees about the
   vertical through the origin, then shift it by (dx, dy) on the ground. */
static void place_z_up(tplvm_motion *m, double heading, double dx, double dy) {
  double c = cos(heading * PI / 180.0), s = sin(heading * PI / 180.0);
  int t;
  for (t = 0; t < m->n_frames; ++t) {
    double *f = m->motion + (size_t)t * m->n_channels, x = f[0], y = f[1];
    f[0] = c * x - s * y + dx;
    f[1] = s * x + c * y + dy;
    f[3] += heading; /* the root's first (outermost) rotation channel is Zrotation */
  }
}

/* Frames first, first + 4, ... (30 of their 120 Hz), count of them, of a CMU trial: the BVH
   file DIR/cmu/bvh/NAME.bvh when asf is NULL, else DIR/cmu/asf-amc/NAME.amc of that ASF
   skeleton. */
static tplvm_motion *cmu_motion(const char *dir, const tplvm_motion *asf, const char *name,
                                int first, int count) {
  char path[1024];
  tplvm_motion *m = NULL;
  tplvm_parse_info err;
  tplvm_result r;
  int t, nc;
  snprintf(path, sizeof path, "%s/cmu/%s/%s.%s", dir, asf ? "asf-amc" : "bvh", name, asf ? "amc" : "bvh");
  r = asf ? tplvm_amc_load_file(NULL, asf, path, &m, &err) : tplvm_bvh_load_file(NULL, path, &m, &err);
  if (r != TPLVM_OK) {
    fprintf(stderr, "animate_walk: cannot read %s (line %d: %s)\n", path, err.line, err.what ? err.what : "");
    return NULL;
  }
  nc = m->n_channels;
  if (!asf && first < 1) first = 1; /* frame 0 of the cgspeed BVH files is a T-pose */
  if (first + 4 * (count - 1) >= m->n_frames) count = (m->n_frames - 1 - first) / 4 + 1;
  for (t = 0; t < count; ++t)
    memmove(m->motion + (size_t)t * nc, m->motion + (size_t)(first + 4 * t) * nc, (size_t)nc * sizeof(double));
  m->n_frames = count;
  m->frame_time = 4.0 * m->frame_time;
  return m;
}

/* The 120 Hz frame where the root is highest (a jump's apex). */
static int cmu_apex(const char *dir, const char *name, int up) {
  tplvm_motion *m = cmu_motion(dir, NULL, name, 1, 1 << 20);
  int t, best = 0;
  double h = -HUGE_VAL;
  if (!m) return -1;
  for (t = 0; t < m->n_frames; ++t)
    if (m->motion[(size_t)t * m->n_channels + up] > h) {
      h = m->motion[(size_t)t * m->n_channels + up];
      best = t;
    }
  tplvm_motion_destroy(m);
  return 1 + 4 * best;
}

/* World position of a constraint's point in one frame of channels. */
static void point_of(const tplvm_motion *sk, const double *frame, const tplvm_constraint *k, double *p) {
  double pos[3 * MAXJ], rot[9 * MAXJ];
  tplvm_fk(sk, frame, pos, rot);
  if (k->end_site) tplvm_fk_end(sk, pos, rot, k->joint, p);
  else memcpy(p, pos + 3 * k->joint, 3 * sizeof(double));
}

static void add_constraint(const tplvm_motion *m, int t, int joint, int end_site,
                           tplvm_constraint *k, int *n) {
  memset(&k[*n], 0, sizeof k[*n]);
  k[*n].frame = t;
  k[*n].joint = joint;
  k[*n].end_site = end_site;
  point_of(m, m->motion + (size_t)t * m->n_channels, &k[*n], k[*n].target);
  ++*n;
}

/* Both foot joints' positions (joints named lname, rname) at every step-th frame of truth, as
   constraints into k; returns their number. */
static int feet_constraints(const tplvm_motion *truth, const char *lname, const char *rname,
                            int step, tplvm_constraint *k) {
  int lf = tplvm_motion_find_joint(truth, lname), rf = tplvm_motion_find_joint(truth, rname);
  int t, nk = 0;
  for (t = 0; t < truth->n_frames; t += step) {
    add_constraint(truth, t, lf, 0, k, &nk);
    add_constraint(truth, t, rf, 0, k, &nk);
  }
  return nk;
}

/* a - b folded into (-180, 180] */
static double angle_diff(double a, double b) {
  double d = fmod(a - b, 360.0);
  if (d > 180.0) d -= 360.0;
  if (d <= -180.0) d += 360.0;
  return d;
}

/* RMS over the rotation channels of every joint but the root, degrees. */
static double angle_rms(const tplvm_motion *sk, const double *a, const double *b, int T) {
  double s = 0.0;
  int t, j, c, n = 0;
  for (t = 0; t < T; ++t)
    for (j = 1; j < sk->n_joints; ++j)
      for (c = 0; c < sk->joints[j].n_channels; ++c) {
        int k = sk->joints[j].first_channel + c;
        double e;
        if (sk->joints[j].channel[c] < TPLVM_CH_XROT) continue;
        e = angle_diff(a[(size_t)t * sk->n_channels + k], b[(size_t)t * sk->n_channels + k]);
        s += e * e;
        ++n;
      }
  return n ? sqrt(s / n) : 0.0;
}

/* ---- the model ---------------------------------------------------------------------------- */

typedef struct trained {
  int n_seq, n, d, up;
  tplvm_motion *seq[MAXSEQ];
  int len[MAXSEQ];
  tplvm_features *fe;
  tplvm_gplvm *model;
  double unit; /* skeleton units per metre */
} trained;

static int train(trained *tr, const tplvm_context *ctx, int iters, const char *what) {
  tplvm_features_desc fd;
  tplvm_gplvm_desc gd;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_result r;
  double *y;
  int s, row = 0;
  fit_log flog;
  memset(&fd, 0, sizeof fd);
  fd.up = tr->up == 2 ? TPLVM_UP_Z : TPLVM_UP_Y;
  if ((r = tplvm_features_create(ctx, &fd, tr->n_seq, (const tplvm_motion *const *)tr->seq, &tr->fe)) != TPLVM_OK) {
    fprintf(stderr, "animate_walk: features: %s\n", tplvm_result_string(r));
    return 0;
  }
  tr->d = tplvm_features_dim(tr->fe);
  tr->n = 0;
  for (s = 0; s < tr->n_seq; ++s) tr->n += tr->len[s] = tr->seq[s]->n_frames;
  y = (double *)malloc(sizeof(double) * (size_t)tr->n * tr->d);
  if (!y) return 0;
  for (s = 0; s < tr->n_seq; ++s) {
    tplvm_features_encode(tr->fe, tr->seq[s], y + (size_t)row * tr->d, (size_t)tr->d);
    row += tr->len[s];
  }
  memset(&gd, 0, sizeof gd);
  gd.n = tr->n;
  gd.d = tr->d;
  gd.q = Q;
  gd.y = y;
  gd.dynamics.n_sequences = tr->n_seq;
  gd.dynamics.seq_length = tr->len;
  gd.dynamics.balanced = 1;
  if ((r = tplvm_gplvm_create(ctx, &gd, &tr->model)) != TPLVM_OK) {
    fprintf(stderr, "animate_walk: create: %s\n", tplvm_result_string(r));
    free(y);
    return 0;
  }
  free(y);
  printf("fitting a balanced GPDM on %s: %d frames, %d features, Q = %d, at most %d iterations\n",
         what, tr->n, tr->d, Q, iters);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  fit_log_start(&flog, 50, "  ");
  r = tplvm_gplvm_fit(tr->model, &prm, fit_log_progress, &flog, &rep);
  if (r < 0) {
    fprintf(stderr, "animate_walk: fit: %s\n", tplvm_result_string(r));
    return 0;
  }
  fit_log_summary(&flog, r, &rep, &prm, iters == 200 ? "the default; --iters K" : "--iters K");
  return 1;
}

static void untrain(trained *tr) {
  int s;
  for (s = 0; s < tr->n_seq; ++s) tplvm_motion_destroy(tr->seq[s]);
  tplvm_features_destroy(tr->fe);
  tplvm_gplvm_destroy(tr->model);
  memset(tr, 0, sizeof *tr);
}

/* Nearest-neighbour baseline: every window of T consecutive frames of a training sequence,
   placed by the least-squares turn about the vertical and shift on the ground that best fits
   its constrained points to the targets; the window closest to them (sum of squares) wins and
   its joint angles are the answer. Returns their RMS error against the truth in degrees,
   *fit the window's RMS distance to the targets. */
static double nn_baseline(const trained *tr, const tplvm_motion *truth, int T,
                          const tplvm_constraint *k, int nk, double *fit, int *bs, int *bw) {
  int fw = (tr->up + 1) % 3, sd = (tr->up + 2) % 3, s, w, i;
  double best = HUGE_VAL, err = 0.0, (*P)[3] = (double (*)[3])malloc(sizeof(double) * 3 * (size_t)nk);
  if (!P) return 0.0;
  *bs = *bw = -1;
  for (s = 0; s < tr->n_seq; ++s) {
    const tplvm_motion *m = tr->seq[s];
    for (w = 0; w + T <= m->n_frames; ++w) {
      double ca[2] = {0, 0}, cb[2] = {0, 0}, sdot = 0.0, scr = 0.0, phi, cp, sp, t0, t1, sse = 0.0;
      for (i = 0; i < nk; ++i) {
        point_of(m, m->motion + (size_t)(w + k[i].frame) * m->n_channels, &k[i], P[i]);
        ca[0] += P[i][fw] / nk; ca[1] += P[i][sd] / nk;
        cb[0] += k[i].target[fw] / nk; cb[1] += k[i].target[sd] / nk;
      }
      for (i = 0; i < nk; ++i) {
        double a0 = P[i][fw] - ca[0], a1 = P[i][sd] - ca[1], b0 = k[i].target[fw] - cb[0],
               b1 = k[i].target[sd] - cb[1];
        sdot += a0 * b0 + a1 * b1;
        scr += a0 * b1 - a1 * b0;
      }
      phi = atan2(scr, sdot);
      cp = cos(phi); sp = sin(phi);
      t0 = cb[0] - (cp * ca[0] - sp * ca[1]);
      t1 = cb[1] - (sp * ca[0] + cp * ca[1]);
      for (i = 0; i < nk; ++i) {
        double e0 = cp * P[i][fw] - sp * P[i][sd] + t0 - k[i].target[fw],
               e1 = sp * P[i][fw] + cp * P[i][sd] + t1 - k[i].target[sd],
               e2 = P[i][tr->up] - k[i].target[tr->up];
        sse += e0 * e0 + e1 * e1 + e2 * e2;
      }
      if (sse < best) {
        best = sse;
        err = angle_rms(truth, m->motion + (size_t)w * m->n_channels, truth->motion, T);
        *bs = s;
        *bw = w;
      }
    }
  }
  free(P);
  *fit = sqrt(best / nk);
  return err;
}

/* ---- one case ------------------------------------------------------------------------------ */

typedef struct result {
  double res_max, res_mean, err, err_nn, time; /* residuals in mm, errors in degrees */
} result;

/* T frames of channels on the skeleton sk written as BVH (an ASF skeleton converted first). */
static void save_bvh(const tplvm_motion *sk, int T, const double *ch, const char *out,
                     const char *name, const char *suffix) {
  tplvm_motion *m = NULL, *b = NULL;
  char path[1024];
  snprintf(path, sizeof path, "%s/animate_%s%s.bvh", out, name, suffix);
  if (tplvm_motion_create(NULL, sk, T, ch, (size_t)sk->n_channels, sk->frame_time, &m) == TPLVM_OK &&
      tplvm_motion_to_bvh(NULL, m, TPLVM_UNIT_KEEP, &b) == TPLVM_OK && tplvm_bvh_save_file(b, TPLVM_BVH_PORTABLE, path) == TPLVM_OK)
    printf("  wrote %s\n", path);
  else
    fprintf(stderr, "animate_walk: cannot write %s\n", path);
  tplvm_motion_destroy(b);
  tplvm_motion_destroy(m);
}

/* ---- the figure: stick figures at several frames ------------------------------------------ */

static int is_left(const char *name) { /* Left*, lFoot (CMU BVH), lfemur (ASF), not lowerback */
  return !strncmp(name, "Left", 4) || (name[0] == 'l' && strncmp(name, "lower", 5) != 0);
}

/* DIR/animate_<name>.svg: frames of the animated motion (colour) drawn over the same frames of
   the held-out truth (grey), side on (the truth's direction of travel to the right, up up),
   each frame in its own slot centred on the truth's root; the constraint targets of the frames
   drawn marked. Joint world positions from tplvm_fk (end sites from tplvm_fk_end). */
static int write_sticks(const char *path, const char *title, const trained *tr,
                        const tplvm_motion *sk, int T, const double *anim, const double *truth,
                        const tplvm_constraint *k, int nk, const result *res) {
  enum { MAXF = 8 };
  const double SLOT = 0.95, PXM = 150.0; /* slot width (m), pixels per metre */
  int nj = sk->n_joints, up = tr->up, fw = (up + 1) % 3, sd = (up + 2) % 3, frames[MAXF], nf = 0;
  int i, j, f, pass, used[4096];
  double *P = (double *)malloc(sizeof(double) * 2 * (size_t)T * (2 * nj) * 3), rot[9 * MAXJ];
  double dir[2], dl, floor_ = HUGE_VAL, top = -HUGE_VAL, W, H;
  char line[320];
  plot_canvas cv;
  plot_axes a;
  plot_legend_item it[5];
  if (!P || nj > MAXJ || T > 4096) {
    free(P);
    return 0;
  }
  /* P[(m * T + t) * 2 nj + e]: joint e < nj, end site nj + e (the joint itself when it has none);
     m 0 animated, 1 truth */
  for (pass = 0; pass < 2; ++pass)
    for (f = 0; f < T; ++f) {
      double *q = P + ((size_t)pass * T + f) * 2 * nj * 3;
      tplvm_fk(sk, (pass ? truth : anim) + (size_t)f * sk->n_channels, q, rot);
      for (j = 0; j < nj; ++j)
        if (sk->joints[j].has_end) tplvm_fk_end(sk, q, rot, j, q + 3 * (nj + j));
        else memcpy(q + 3 * (nj + j), q + 3 * j, 3 * sizeof(double));
    }
  { /* direction of travel: the truth's root from first to last frame, on the ground */
    const double *r0 = P + (size_t)T * 2 * nj * 3, *r1 = r0 + (size_t)(T - 1) * 2 * nj * 3;
    dir[0] = r1[fw] - r0[fw];
    dir[1] = r1[sd] - r0[sd];
    dl = hypot(dir[0], dir[1]);
    if (dl < 1e-9) { dir[0] = 1.0; dir[1] = 0.0; } else { dir[0] /= dl; dir[1] /= dl; }
  }
  /* frames: those with constraints (when at most 7 are), then evenly spaced ones at least 3
     frames from any chosen, up to 7 in all, in order */
  memset(used, 0, sizeof(int) * (size_t)T);
  for (i = 0; i < nk; ++i) used[k[i].frame] = 1;
  for (f = 0; f < T; ++f) nf += used[f];
  if (nf > MAXF - 1) {
    memset(used, 0, sizeof(int) * (size_t)T);
    nf = 0;
  }
  for (i = 0; i < 13 && nf < MAXF - 1; ++i) {
    int c = (int)floor(i * (T - 1) / 12.0 + 0.5), near = 0;
    for (f = c - 2; f <= c + 2; ++f) near |= f >= 0 && f < T && used[f];
    if (i % 2 == 0 && !near) { /* 0, 1/6, ..., 1 of the way; the odd twelfths */
      used[c] = 2;
      ++nf;
    }
  }
  for (f = 0, nf = 0; f < T; ++f) if (used[f]) frames[nf++] = f;
  for (pass = 0; pass < 2; ++pass)
    for (f = 0; f < T; ++f)
      for (j = 0; j < 2 * nj; ++j) {
        double v = P[(((size_t)pass * T + f) * 2 * nj + j) * 3 + up] / tr->unit;
        if (v < floor_) floor_ = v;
        if (v > top) top = v;
      }
  W = 20 + nf * SLOT * PXM + 60;
  H = 100 + (top - floor_ + 0.13) * PXM + 50;
  if (!plot_open(&cv, path, W, H)) {
    free(P);
    return 0;
  }
  plot_text_fit(&cv, 10, 20, W - 20, 14, PLOT_START, 1, NULL, title);
  snprintf(line, sizeof line, "constraints met to %.3f mm (max), %.3f mm (mean); joint angles %.2f "
           "deg RMS from the truth, nearest-neighbour window %.2f deg", res->res_max, res->res_mean,
           res->err, res->err_nn);
  plot_text_fit(&cv, 10, 38, W - 20, 11, PLOT_START, 0, "#333333", line);
  it[0].label = "animated, left side"; it[0].colour = "#1f77b4"; it[0].width = 2; it[0].dash = NULL; it[0].shape = -1; it[0].stroke = NULL;
  it[1] = it[0]; it[1].label = "animated, right side"; it[1].colour = "#ff7f0e";
  it[2] = it[0]; it[2].label = "held-out truth"; it[2].colour = "#b0b0b0"; it[2].width = 5;
  it[3].label = "constraint target at that frame"; it[3].colour = "#d62728"; it[3].width = 0; it[3].dash = NULL; it[3].shape = PLOT_CROSS; it[3].stroke = NULL;
  plot_legend(&cv, 10, 46, W - 20, it, 4, 11);
  plot_axes_init(&a, &cv, 40, 100, nf * SLOT * PXM, (top - floor_ + 0.13) * PXM, -0.5 * SLOT,
                 (nf - 0.5) * SLOT, floor_ - 0.05, top + 0.08);
  fprintf(cv.f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#8c6d31\" "
                "stroke-width=\"1.5\"/>\n", a.px, plot_sy(&a, floor_), a.px + a.pw, plot_sy(&a, floor_));
  for (i = 0; i < nf; ++i) {
    const double *root = P + ((size_t)T + frames[i]) * 2 * nj * 3; /* the truth's root */
    char lab[64];
    int nt = 0;
    for (pass = 1; pass >= 0; --pass) {
      const double *q = P + ((size_t)pass * T + frames[i]) * 2 * nj * 3;
      for (j = 0; j < nj; ++j) {
        int pj = sk->joints[j].parent, e;
        for (e = 0; e < 2; ++e) { /* the bone from the parent, then the end site's */
          const double *p0 = e ? q + 3 * j : (pj >= 0 ? q + 3 * pj : NULL);
          const double *p1 = e ? q + 3 * (nj + j) : q + 3 * j;
          double xs[2], ys[2];
          const char *col;
          if (!p0 || (e && !sk->joints[j].has_end)) continue;
          xs[0] = i * SLOT + ((p0[fw] - root[fw]) * dir[0] + (p0[sd] - root[sd]) * dir[1]) / tr->unit;
          xs[1] = i * SLOT + ((p1[fw] - root[fw]) * dir[0] + (p1[sd] - root[sd]) * dir[1]) / tr->unit;
          ys[0] = p0[up] / tr->unit;
          ys[1] = p1[up] / tr->unit;
          col = pass ? (is_left(sk->joints[j].name) ? "#9a9a9a" : "#c4c4c4")
                     : (is_left(sk->joints[j].name) ? "#1f77b4" : "#ff7f0e");
          plot_polyline(&a, 2, xs, 1, ys, 1, col, pass ? 5.0 : 1.8, NULL, 0.0, 1.0);
        }
      }
    }
    for (j = 0; j < nk; ++j)
      if (k[j].frame == frames[i]) {
        const double *t = k[j].target;
        plot_marker(&a, i * SLOT + ((t[fw] - root[fw]) * dir[0] + (t[sd] - root[sd]) * dir[1]) / tr->unit,
                    t[up] / tr->unit, PLOT_CROSS, 8, "#d62728", NULL);
        ++nt;
      }
    snprintf(lab, sizeof lab, "frame %d%s", frames[i], nt ? "" : " (free)");
    plot_text(&cv, plot_sx(&a, i * SLOT), a.py + a.ph + 16, 11, PLOT_MIDDLE, 0, NULL, 0.0, lab);
  }
  { /* a 1 m scale bar instead of axes: every slot has its own horizontal origin */
    double y0 = a.py + a.ph + 34;
    fprintf(cv.f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"black\" "
                  "stroke-width=\"2\"/>\n", a.px, y0, a.px + PXM, y0);
    plot_text(&cv, a.px + PXM + 6, y0 + 4, 11, PLOT_START, 0, NULL, 0.0,
              "1 m; each frame side on, centred on the truth's root (travel to the right)");
  }
  free(P);
  return plot_close(&cv);
}

static int animate_case(const trained *tr, const char *name, const char *title,
                        const tplvm_motion *truth, int T, const tplvm_constraint *k, int nk,
                        const char *out, result *res) {
  tplvm_animate_desc ad;
  tplvm_animate_info rep;
  tplvm_root_state start;
  tplvm_result r;
  int nc = truth->n_channels, i, c, bs = -1, bw = -1;
  double *y = (double *)malloc(sizeof(double) * (size_t)T * tr->d);
  double *ch = (double *)malloc(sizeof(double) * (size_t)T * nc), fit = 0.0, mm = 1000.0 / tr->unit;
  double t0;
  if (!y || !ch) return 0;
  printf("\n%s: %s\n  %d constraints over %d frames; solving (start search over every training "
         "frame, then augmented-Lagrangian rounds of L-BFGS) ...\n", name, title, nk, T);
  fflush(stdout);
  memset(&ad, 0, sizeof ad);
  ad.model = tr->model;
  ad.features = tr->fe;
  ad.skeleton = truth;
  ad.T = T;
  ad.n_constraints = nk;
  ad.constraints = k;
  ad.units_per_metre = tr->unit;
  /* default starts: simulations from every training frame and every training window;
     ad.param NULL: 500 L-BFGS iterations a round */
  t0 = wall_seconds();
  r = tplvm_animate(&ad, y, (size_t)tr->d, NULL, 0, &start, &rep);
  res->time = seconds(t0);
  if (r < 0) {
    fprintf(stderr, "animate_walk: animate: %s\n", tplvm_result_string(r));
    return 0;
  }
  tplvm_features_decode(tr->fe, T, y, (size_t)tr->d, &start, ch, (size_t)nc);
  res->res_max = res->res_mean = 0.0;
  for (i = 0; i < nk; ++i) { /* the residuals, measured on the decoded motion */
    double p[3], e = 0.0;
    point_of(truth, ch + (size_t)k[i].frame * nc, &k[i], p);
    for (c = 0; c < 3; ++c) e += (p[c] - k[i].target[c]) * (p[c] - k[i].target[c]);
    e = sqrt(e) * mm;
    if (e > res->res_max) res->res_max = e;
    res->res_mean += e / nk;
  }
  res->err = angle_rms(truth, ch, truth->motion, T);
  res->err_nn = nn_baseline(tr, truth, T, k, nk, &fit, &bs, &bw);
  printf("  %s in %d rounds, %d evaluations, %.1f s; start: training frame %d, %.1f mm from the "
         "targets after placement\n", tplvm_result_string(r), rep.rounds, rep.evaluations,
         res->time, rep.start_frame, rep.start_residual * mm);
  printf("  residual max %.3f mm, mean %.3f mm (reported max %.3f mm)\n", res->res_max,
         res->res_mean, rep.max_residual * mm);
  printf("  objective terms: L_pose %.2f, L_dyn %.2f, L_smooth %.2f\n", rep.l_pose, rep.l_dyn, rep.l_smooth);
  printf("  joint-angle RMS error against the held-out motion %.2f deg; nearest-neighbour window "
         "(training sequence %d, frames %d-%d, %.1f mm RMS from the targets) %.2f deg\n",
         res->err, bs + 1, bw, bw + T - 1, fit * mm, res->err_nn);
  save_bvh(truth, T, ch, out, name, "");
  save_bvh(truth, T, truth->motion, out, name, "_truth");
  {
    char path[1024];
    snprintf(path, sizeof path, "%s/animate_%s.svg", out, name);
    if (write_sticks(path, title, tr, truth, T, ch, truth->motion, k, nk, res))
      printf("  wrote %s\n", path);
    else
      fprintf(stderr, "animate_walk: cannot write %s\n", path);
  }
  free(y);
  free(ch);
  return 1;
}

/* Heel and toe of the striking foot at each heel strike (flags lc, rc). */
static int contacts_from_flags(const tplvm_motion *m, const int *lc, const int *rc, int T,
                               tplvm_constraint *k) {
  int n = 0, t;
  int lh = tplvm_motion_find_joint(m, "LeftHeel"), lt = tplvm_motion_find_joint(m, "LeftToe"),
      rh = tplvm_motion_find_joint(m, "RightHeel"), rt = tplvm_motion_find_joint(m, "RightToe");
  for (t = 0; t < T; ++t) {
    if (lc[t]) { add_constraint(m, t, lh, 0, k, &n); add_constraint(m, t, lt, 0, k, &n); }
    if (rc[t]) { add_constraint(m, t, rh, 0, k, &n); add_constraint(m, t, rt, 0, k, &n); }
  }
  return n;
}

/* Contacts detected from the motion of each foot joint (motion capture has no contact flags,
   and its floor height drifts along a take): the foot is planted while its joint moves less
   than `still` length units a frame on the ground; at the first frame of each planted run of
   three frames or more, the foot joint and its end site are constrained. */
static int contacts_detected(const tplvm_motion *m, int up, const char *left, const char *right,
                             double still, tplvm_constraint *k) {
  int T = m->n_frames, side, t, n = 0, fw = (up + 1) % 3, sd = (up + 2) % 3;
  double *p = (double *)malloc(sizeof(double) * 3 * (size_t)T);
  if (!p) return 0;
  for (side = 0; side < 2; ++side) {
    int j = tplvm_motion_find_joint(m, side ? right : left), run = 0;
    if (j < 0) continue;
    for (t = 0; t < T; ++t) {
      double pos[3 * MAXJ], rot[9 * MAXJ];
      tplvm_fk(m, m->motion + (size_t)t * m->n_channels, pos, rot);
      memcpy(p + 3 * t, pos + 3 * j, 3 * sizeof(double));
    }
    for (t = 0; t < T; ++t) {
      int a = t ? t : 1; /* frame 0 takes frame 1's speed */
      double v = hypot(p[3 * a + fw] - p[3 * (a - 1) + fw], p[3 * a + sd] - p[3 * (a - 1) + sd]);
      run = v < still ? run + 1 : 0;
      if (run == 3) {
        add_constraint(m, t - 2, j, 0, k, &n);
        if (m->joints[j].has_end) add_constraint(m, t - 2, j, 1, k, &n);
      }
    }
  }
  free(p);
  return n;
}

/* ---- the procedural cases, the CMU cases ---------------------------------------------------- */

static int run_procedural(const tplvm_context *ctx, int iters, const char *out, result *res) {
  static const double speeds[4] = {1.0, 1.25, 1.5, 1.75};
  trained tr;
  gait_style st;
  tplvm_constraint *k;
  tplvm_motion *truth;
  int s, T = 40, nk, t, *lc = (int *)calloc((size_t)T, sizeof(int)), *rc = (int *)calloc((size_t)T, sizeof(int));
  memset(&tr, 0, sizeof tr);
  tr.up = 2;
  tr.unit = 1.0;
  tr.n_seq = 4;
  k = (tplvm_constraint *)malloc(sizeof(tplvm_constraint) * 4 * (size_t)T);
  if (!lc || !rc || !k) return 0;
  for (s = 0; s < 4; ++s) {
    gait_default_style(GAIT_WALK, speeds[s], &st);
    if (!(tr.seq[s] = gait_motion(&st, 60, 11 + s, 0.7 * s, NULL, NULL))) return 0;
  }
  printf("animate_walk: four procedural walks (%.2f, %.2f, %.2f, %.2f m/s), 60 frames at 30 Hz "
         "each, as BVH: %d joints, %d channels\n", speeds[0], speeds[1], speeds[2], speeds[3],
         tr.seq[0]->n_joints, tr.seq[0]->n_channels);
  if (!train(&tr, ctx, iters, "the procedural walks")) return 0;

  /* (a) contacts */
  gait_default_style(GAIT_WALK, 1.2, &st);
  if (!(truth = gait_motion(&st, T, 201, 1.0, lc, rc))) return 0;
  place_z_up(truth, 35.0, 1.5, -0.8);
  nk = contacts_from_flags(truth, lc, rc, T, k);
  if (!animate_case(&tr, "contacts", "(a) a 1.2 m/s walk from its foot contacts (heel and toe "
                    "at each heel strike)", truth, T, k, nk, out, &res[0])) return 0;
  tplvm_motion_destroy(truth);

  /* (b) a style not in training */
  gait_default_style(GAIT_WALK, 1.4, &st);
  st.stride_scale = 1.25;
  st.knee_lift = 1.3;
  st.arm_swing = 0.7;
  if (!(truth = gait_motion(&st, T, 202, 2.5, lc, rc))) return 0;
  place_z_up(truth, -60.0, -2.0, 3.0);
  nk = contacts_from_flags(truth, lc, rc, T, k);
  if (!animate_case(&tr, "generalise", "(b) a walk in a style not in training (1.4 m/s, strides "
                    "x1.25, knee lift x1.3, arm swing x0.7) from its foot contacts", truth, T, k,
                    nk, out, &res[1])) return 0;
  tplvm_motion_destroy(truth);

  /* (c) foot trajectories */
  gait_default_style(GAIT_WALK, 1.35, &st);
  if (!(truth = gait_motion(&st, T, 203, 4.0, NULL, NULL))) return 0;
  place_z_up(truth, 150.0, 0.5, 0.5);
  nk = 0;
  for (t = 0; t < T; ++t) {
    add_constraint(truth, t, tplvm_motion_find_joint(truth, "LeftAnkle"), 0, k, &nk);
    add_constraint(truth, t, tplvm_motion_find_joint(truth, "RightAnkle"), 0, k, &nk);
  }
  if (!animate_case(&tr, "trajectory", "(c) a 1.35 m/s walk from its foot trajectories (both "
                    "ankles at every frame)", truth, T, k, nk, out, &res[2])) return 0;
  tplvm_motion_destroy(truth);
  untrain(&tr);
  free(k);
  free(lc);
  free(rc);
  return 1;
}

static int run_cmu(const tplvm_context *ctx, const char *dir, int iters, const char *out, result *res) {
  static const char *jumps[3] = {"13/13_11", "13/13_13", "13/13_19"};
  static const char *walks[9] = {"07/07_01", "07/07_02", "07/07_04-walk", "07/07_05-walk",
                                 "07/07_06-walk", "07/07_07-walk", "07/07_08-walk", "07/07_09",
                                 "07/07_10"};
  char path[1024];
  trained tr;
  tplvm_constraint *k;
  tplvm_motion *truth, *asf = NULL;
  tplvm_parse_info err;
  int s, nk, T;
  k = (tplvm_constraint *)malloc(sizeof(tplvm_constraint) * 400);
  if (!k) return 0;
  /* walks of subject 7 */
  memset(&tr, 0, sizeof tr);
  tr.up = 1;
  tr.unit = 100.0;
  tr.n_seq = 2;
  if (!(tr.seq[0] = cmu_motion(dir, NULL, "07/07_01", 1, 60)) || !(tr.seq[1] = cmu_motion(dir, NULL, "07/07_02", 1, 60))) return 0;
  printf("\nanimate_walk: CMU walks 07_01, 07_02 (subject 7), %d and %d frames at 30 Hz, %d "
         "joints, %d channels\n", tr.seq[0]->n_frames, tr.seq[1]->n_frames, tr.seq[0]->n_joints,
         tr.seq[0]->n_channels);
  if (!train(&tr, ctx, iters, "CMU walks")) return 0;
  if (!(truth = cmu_motion(dir, NULL, "07/07_03", 1, 40))) return 0;
  nk = contacts_detected(truth, 1, "lFoot", "rFoot", 1.0, k);
  if (!animate_case(&tr, "cmu_contacts", "(a) CMU walk 07_03 from its foot contacts (foot joint "
                    "and toe at each strike)", truth, truth->n_frames, k, nk, out, &res[0])) return 0;
  tplvm_motion_destroy(truth);
  if (!(truth = cmu_motion(dir, NULL, "08/08_01", 1, 40))) return 0;
  nk = contacts_detected(truth, 1, "lFoot", "rFoot", 1.0, k);
  if (!animate_case(&tr, "cmu_generalise", "(b) CMU walk 08_01 of another subject from its foot "
                    "contacts", truth, truth->n_frames, k, nk, out, &res[1])) return 0;
  tplvm_motion_destroy(truth);
  untrain(&tr);
  /* forward jumps of subject 13: 60 frames around each apex */
  memset(&tr, 0, sizeof tr);
  tr.up = 1;
  tr.unit = 100.0;
  tr.n_seq = 3;
  for (s = 0; s < 3; ++s) {
    int apex = cmu_apex(dir, jumps[s], 1);
    if (apex < 0 || !(tr.seq[s] = cmu_motion(dir, NULL, jumps[s], apex - 100, 60))) return 0;
  }
  printf("\nanimate_walk: CMU forward jumps 13_11, 13_13, 13_19 (subject 13), 60 frames around "
         "each apex at 30 Hz\n");
  if (!train(&tr, ctx, iters, "CMU jumps")) return 0;
  {
    int apex = cmu_apex(dir, "13/13_32", 1);
    if (apex < 0 || !(truth = cmu_motion(dir, NULL, "13/13_32", apex - 100, 60))) return 0;
  }
  T = truth->n_frames;
  nk = feet_constraints(truth, "lFoot", "rFoot", 1, k);
  if (!animate_case(&tr, "cmu_jump", "(c) CMU forward jump 13_32 from its foot trajectories "
                    "(both foot joints at every frame)", truth, T, k, nk, out, &res[2])) return 0;
  tplvm_motion_destroy(truth);
  untrain(&tr);
  /* (d) a held-out walk of subject 7 from the ASF/AMC files, on nine of the subject's walks:
     trained on the two walks of case (a), the model does no better than the nearest-neighbour
     window on a held-out walk; on nine it generalises, and beats it. */
  snprintf(path, sizeof path, "%s/cmu/asf-amc/07/07-walk.asf", dir);
  if (tplvm_asf_load_file(NULL, path, &asf, &err) != TPLVM_OK) {
    fprintf(stderr, "animate_walk: cannot read %s (line %d: %s)\n", path, err.line, err.what ? err.what : "");
    return 0;
  }
  memset(&tr, 0, sizeof tr);
  tr.up = 1;
  tr.unit = 1.0 / 0.056444; /* the CMU ASF length unit: 1/0.45 inch */
  tr.n_seq = 9;
  for (s = 0; s < 9; ++s)
    if (!(tr.seq[s] = cmu_motion(dir, asf, walks[s], 40, 60))) return 0;
  printf("\nanimate_walk: CMU walks 07_01, 07_02, 07_04 to 07_10 (subject 7, ASF/AMC), 60 frames "
         "each at 30 Hz, %d joints, %d channels\n", tr.seq[0]->n_joints, tr.seq[0]->n_channels);
  if (!train(&tr, ctx, iters, "nine CMU walks")) return 0;
  if (!(truth = cmu_motion(dir, asf, "07/07_11", 40, 40))) return 0;
  T = truth->n_frames;
  nk = feet_constraints(truth, "lfoot", "rfoot", 5, k);
  if (!animate_case(&tr, "cmu_heldout", "(d) CMU walk 07_11, held out, from both foot joints at "
                    "every 5th frame", truth, T, k, nk, out, &res[3])) return 0;
  tplvm_motion_destroy(truth);
  untrain(&tr);
  tplvm_motion_destroy(asf);
  free(k);
  return 1;
}

int main(int argc, char **argv) {
  static const char *names[2][4] = {{"(a) contacts", "(b) generalise", "(c) trajectory", NULL},
                                    {"(a) contacts, 07_03", "(b) subject 8, 08_01", "(c) jump, 13_32",
                                     "(d) held out, 07_11"}};
  const char *out = "out", *cmu = NULL;
  int iters = 200, i;
  tplvm_context ctx;
  result res[4];
  double start = wall_seconds();
  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (!strcmp(argv[i], "--iters") && i + 1 < argc) iters = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--cmu") && i + 1 < argc) cmu = argv[++i];
    else {
      fprintf(stderr, "usage: %s [--out DIR] [--iters K] [--cmu DIR]\n", argv[0]);
      return 2;
    }
  }
  if (iters < 1) iters = 1;
  if (mkdir(out, 0777) != 0 && errno != EEXIST) {
    fprintf(stderr, "animate_walk: cannot create %s\n", out);
    return 1;
  }
  memset(&ctx, 0, sizeof ctx);
  ctx.logger.func = log_stderr;
  if (!(cmu ? run_cmu(&ctx, cmu, iters, out, res) : run_procedural(&ctx, iters, out, res))) return 1;
  printf("\nsummary (%s data)           residual max / mean (mm)   joint angles: animate / "
         "nearest neighbour (deg)   time (s)\n", cmu ? "CMU" : "procedural");
  for (i = 0; i < (cmu ? 4 : 3); ++i)
    printf("  %-28s %8.3f / %-8.3f             %6.2f / %-6.2f                          %5.1f\n",
           names[cmu != NULL][i], res[i].res_max, res[i].res_mean, res[i].err, res[i].err_nn,
           res[i].time);
  printf("total %.1f s (wall clock)\n", seconds(start));
  { /* the report page's inputs */
    static const char *files[2][4] = {{"contacts", "generalise", "trajectory", NULL},
                                      {"cmu_contacts", "cmu_generalise", "cmu_jump", "cmu_heldout"}};
    static const char *what[2][4] = {
        {"Fig. 5: a walk from its foot contacts", "Fig. 5: a walk in a style not in training",
         "Fig. 6: a walk from its foot trajectories", NULL},
        {"CMU walk 07_03 from its foot contacts", "CMU walk 08_01 (another subject) from its contacts",
         "CMU forward jump 13_32 from its foot trajectories", "CMU walk 07_11, held out, from its feet"}};
    report_files rf;
    char path[64];
    if (!report_open(&rf, out, cmu ? "animate_walk_cmu" : "animate_walk")) {
      fprintf(stderr, "animate_walk: cannot write the report files in %s\n", out);
      return 1;
    }
    for (i = 0; i < (cmu ? 4 : 3); ++i) {
      report_measure(&rf, names[cmu != NULL][i], "residual max %.3f mm, mean %.3f mm", res[i].res_max,
                     res[i].res_mean);
      report_measure(&rf, names[cmu != NULL][i], "joint angles %.2f deg RMS (nearest neighbour %.2f deg)",
                     res[i].err, res[i].err_nn);
      snprintf(path, sizeof path, "animate_%s.svg", files[cmu != NULL][i]);
      report_figure(&rf, path, what[cmu != NULL][i],
                    "The animated motion (blue left side, orange right side) over the held-out "
                    "motion the constraints came from (grey), side on, at the constrained frames "
                    "(or at seven frames when every frame is constrained); each frame centred on "
                    "the truth's root. The red crosses are the constraint targets of that frame: "
                    "the animated feet meet them (residuals in the table), while the rest of the "
                    "body comes from the GPDM prior alone; how far it strays from the grey figure "
                    "is the joint-angle error.");
    }
    if (!report_close(&rf)) {
      fprintf(stderr, "animate_walk: cannot write the report files in %s\n", out);
      return 1;
    }
  }
  return 0;
}
