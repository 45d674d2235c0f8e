/* gpdm_walk_run: a GPDM with two activities (walking and running) in one latent space,
   simulated from two starting points, then saved as a runtime model that drives a skeleton
   from the file alone, as an engine would (examples/engine_crowd.c steps a crowd on it).

     gpdm_walk_run [--out DIR] [--iters K] [--steps T] [--cmu DIR]

   Data: two walks (1.1, 1.5 m/s) and two runs (3.0, 3.8 m/s) from the procedural gait
   generator in examples/gait.h (made here, so the example runs anywhere), 75 frames each at
   30 frames per second, exported as BVH (Z up, metres) and read back with tplvm_bvh_load:
   an 18-joint skeleton with 34 channels. A feature mapping (tplvm_features_*, heading-
   invariant root: per-frame ground displacement and turn in the root's own frame, height,
   tilt; joint angles; each feature normalised over the training frames) turns every frame
   into 35 features, and the GPDM is fitted on those. A held-out walk (1.3 m/s, another seed
   and phase) is encoded with the same mapping, loses every third feature column, and has
   them filled in by the model, against a nearest-neighbour baseline; the error is given in
   the columns' training standard deviations and, for the joint-angle columns among them, in
   degrees. With --cmu DIR (e.g. ../shared/data) it reads Lawrence's preprocessed CMU
   subject-35 set instead (DIR/cmu/lawrence-preprocessed/text: walks 35_01, 35_02 and jogs
   35_17, 35_19, 62 AMC channels at 30 Hz; the root's ground-plane position and heading
   become per-frame differences), which comes without a skeleton: the model is fitted on the
   channels, the held-out walk 35_29 loses every third channel, and the runtime carries the
   frame time and the activities' names but no skeleton.
   Writes, in DIR (default out):
     gpdm_latent.svg        the four sequences and the two simulations as x1-x2 beside x1-x3
                            over the log variance of the pose GP (tplvm_gplvm_predict on a
                            grid, the third coordinate at the data's mean), and the walk
                            dynamics' mixture weight along each simulation (examples/plot.h)
     gpdm_walk_run.measures.tsv, .figures.tsv
                            what it printed, and the figure's caption, for the report page
     gpdm_simulated.csv     the simulated trajectories with their mixture weights and poses:
                            the skeleton's channels decoded from the pose features (root from
                            the origin, heading 0), or the CMU channels
     gpdm_model.tplvm       the fitted model (tplvm_gplvm_save_file), loaded back and checked
                            to give the same objective bit for bit
     gpdm_runtime.tplvm     the runtime model an engine loads: dynamics, pose GP, start
                            states, and (procedural) the feature mapping and the skeleton,
                            with the frame time and the names "walk" and "run" */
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

#define NSEQ 4
#define FRAMES 75 /* per procedural sequence */
#define Q 3
#define DMAX 62

static void log_stderr(tplvm_log_level level, tplvm_result code, const char *msg, int line,
                       void *user) {
  (void)user;
  fprintf(stderr, "tplvm %s (%s, tplvm.h:%d): %s\n", level == TPLVM_LOG_ERROR ? "error" : "note",
          tplvm_result_string(code), line, msg ? msg : "");
}

static double dist2(const double *a, const double *b) {
  int c;
  double s = 0.0;
  for (c = 0; c < Q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
  return s;
}

/* A procedural gait as a BVH motion: generated channels, exported by gait_to_bvh and parsed,
   so the model sees the skeleton a motion-capture file would give. */
static tplvm_motion *gait_motion(gait_activity a, double speed, int frames, double phase0,
                                 unsigned long long seed) {
  gait_style st;
  gait_params gp;
  double *ch = (double *)malloc(sizeof(double) * (size_t)frames * GAIT_CHANNELS);
  char *buf = NULL;
  size_t len;
  tplvm_motion *m = NULL;
  tplvm_parse_info err;
  gait_default_style(a, speed, &st);
  memset(&gp, 0, sizeof gp);
  gp.fps = 30.0;
  gp.frames = frames;
  gp.phase0 = phase0;
  gp.seed = seed;
  gp.noise = 0.5;
  if (ch && gait_generate(&st, &gp, ch, NULL, NULL, NULL) == 0) {
    len = gait_to_bvh(ch, frames, gp.fps, NULL, 0);
    if ((buf = (char *)malloc(len + 1)) != NULL) {
      gait_to_bvh(ch, frames, gp.fps, buf, len + 1);
      if (tplvm_bvh_load(NULL, buf, len, &m, &err) != TPLVM_OK) {
        fprintf(stderr, "gpdm_walk_run: gait BVH, line %d: %s\n", err.line, err.what);
        m = NULL;
      }
    }
  }
  free(buf);
  free(ch);
  return m;
}

/* "Joint_Channel" of a skeleton's channel c, for the CSV header. */
static void channel_name(const tplvm_motion *sk, int c, char *name, size_t cap) {
  static const char *const kind[TPLVM_CH_COUNT] = {"Xposition", "Yposition", "Zposition",
                                                   "Xrotation", "Yrotation", "Zrotation"};
  int j;
  for (j = 0; j < sk->n_joints; ++j) {
    const tplvm_joint *jt = &sk->joints[j];
    if (c >= jt->first_channel && c < jt->first_channel + jt->n_channels) {
      snprintf(name, cap, "%s_%s", jt->name, kind[jt->channel[c - jt->first_channel]]);
      return;
    }
  }
  snprintf(name, cap, "ch%d", c);
}

static const char *seq_colour[NSEQ] = {"#1f77b4", "#6baed6", "#d62728", "#fc9272"};
static const char *sim_colour[2] = {"#2ca02c", "#9467bd"};

/* gpdm_latent.svg: the latent space as x1-x2 and x1-x3 over the pose GP's variance (the other
   coordinate at the data's mean), the four training sequences and the two simulations, and
   the walk dynamics' mixture weight along each simulation. */
static int write_svg(const char *path, tplvm_gplvm *model, const double *x, int n,
                     const int *lens, const double *sim, const double *wts, int steps,
                     const char *run_word) {
  enum { G = 90 };
  const double AXS = 280.0, W = 1010.0, H = 470.0;
  double lo[Q], hi[Q], mean[Q] = {0.0, 0.0, 0.0}, span, *grid, *var[2], vmin = HUGE_VAL,
         vmax = -HUGE_VAL, *ts, *ws;
  plot_canvas cv;
  plot_axes a;
  plot_legend_item it[8];
  char lab[2][64], rl[2][128];
  int i, j, c, s, v, t, ok;
  for (c = 0; c < Q; ++c) {
    lo[c] = HUGE_VAL;
    hi[c] = -HUGE_VAL;
    plot_range(n, x + c, Q, &lo[c], &hi[c]);
    plot_range(2 * (steps + 1), sim + c, Q, &lo[c], &hi[c]);
    for (i = 0; i < n; ++i) mean[c] += x[i * Q + c] / n;
  }
  span = 1.12 * (hi[0] - lo[0] > hi[1] - lo[1] ? hi[0] - lo[0] : hi[1] - lo[1]) + 1e-9;
  for (c = 0; c < Q; ++c) { /* x1, x2 on one scale; x3 on its own */
    double m = 0.5 * (lo[c] + hi[c]), sc = c < 2 ? span : 1.12 * (hi[c] - lo[c]) + 1e-9;
    lo[c] = m - 0.5 * sc;
    hi[c] = m + 0.5 * sc;
  }
  grid = (double *)malloc(sizeof(double) * G * G * Q);
  var[0] = (double *)malloc(sizeof(double) * G * G * 2);
  ts = (double *)malloc(sizeof(double) * 2 * (size_t)steps);
  ws = ts + steps;
  if (!grid || !var[0] || !ts) {
    free(grid);
    free(var[0]);
    free(ts);
    return 0;
  }
  var[1] = var[0] + G * G;
  for (v = 0; v < 2; ++v) { /* view 0: (x1, x2) at the mean x3; view 1: (x1, x3) at the mean x2 */
    int cy = v ? 2 : 1, fixed = v ? 1 : 2;
    for (i = 0; i < G; ++i)
      for (j = 0; j < G; ++j) {
        double *g = grid + (i * G + j) * Q;
        g[0] = lo[0] + (j + 0.5) * (hi[0] - lo[0]) / G;
        g[cy] = hi[cy] - (i + 0.5) * (hi[cy] - lo[cy]) / G;
        g[fixed] = mean[fixed];
      }
    if (tplvm_gplvm_predict(model, G * G, grid, Q, NULL, 0, var[v], 0) != TPLVM_OK) {
      free(grid);
      free(var[0]);
      free(ts);
      return 0;
    }
    for (i = 0; i < G * G; ++i) {
      var[v][i] = log10(var[v][i] > 1e-300 ? var[v][i] : 1e-300);
      if (var[v][i] < vmin) vmin = var[v][i];
      if (var[v][i] > vmax) vmax = var[v][i];
    }
  }
  if (!plot_open(&cv, path, W, H)) {
    free(grid);
    free(var[0]);
    free(ts);
    return 0;
  }
  snprintf(rl[1], sizeof rl[1], "Figs. 1(a), 3-4: a GPDM of walks and %ss (no topology), "
           "simulated from near the walks and from far away", run_word);
  plot_text_fit(&cv, 10, 22, W - 20, 15, PLOT_START, 1, NULL, rl[1]);
  snprintf(rl[0], sizeof rl[0], "%ss", run_word);
  it[0].label = "walks"; it[0].colour = seq_colour[0]; it[0].width = 2; it[0].dash = NULL; it[0].shape = -1; it[0].stroke = NULL;
  it[1] = it[0]; it[1].label = rl[0]; it[1].colour = seq_colour[2];
  it[2] = it[0]; it[2].label = "simulation 1: started near the walks"; it[2].colour = sim_colour[0]; it[2].width = 2.5;
  it[3] = it[2]; it[3].label = "simulation 2: started far from them"; it[3].colour = sim_colour[1]; it[3].dash = "6,3";
  it[4].label = "start (square), end (cross)"; it[4].colour = "#777777"; it[4].width = 0; it[4].dash = NULL; it[4].shape = PLOT_SQUARE; it[4].stroke = NULL;
  plot_legend(&cv, 10, 30, W - 20, it, 5, 11);
  snprintf(lab[0], sizeof lab[0], "x1-x2, x3 fixed at %.2f (mean)", mean[2]);
  snprintf(lab[1], sizeof lab[1], "x1-x3, x2 fixed at %.2f (mean)", mean[1]);
  for (v = 0; v < 2; ++v) {
    int cy = v ? 2 : 1;
    plot_axes_init(&a, &cv, 55 + v * (AXS + 62), 80, AXS, AXS, lo[0], hi[0], lo[cy], hi[cy]);
    plot_raster(&a, G, G, var[v], vmin, vmax, plot_viridis_r);
    for (s = 0; s < 2; ++s) { /* the simulations under the training curves */
      const double *tr = sim + (size_t)s * (steps + 1) * Q;
      plot_polyline(&a, steps + 1, tr, Q, tr + cy, Q, sim_colour[s], 2.0, s ? "6,3" : NULL, 0.0, 0.85);
    }
    for (s = 0, j = 0; s < NSEQ; j += lens[s], ++s)
      plot_polyline(&a, lens[s], x + j * Q, Q, x + j * Q + cy, Q, seq_colour[s], 1.3, NULL, 0.8, 1.0);
    for (s = 0; s < 2; ++s) {
      const double *tr = sim + (size_t)s * (steps + 1) * Q;
      plot_marker(&a, tr[0], tr[cy], PLOT_SQUARE, 11, sim_colour[s], "black");
      plot_marker(&a, tr[steps * Q], tr[steps * Q + cy], PLOT_CROSS, 12, sim_colour[s], NULL);
    }
    plot_axes_frame(&a, "x1", v ? "x3" : "x2", lab[v]);
  }
  plot_colorbar(&cv, 55 + 2 * AXS + 62 + 10, 80, 12, AXS, vmin, vmax, plot_viridis_r,
                "log10 pose variance");
  /* the walk dynamics' mixture weight along each simulation */
  plot_axes_init(&a, &cv, 805, 80, 190, AXS, 0.0, steps, -0.02, 1.02);
  fprintf(cv.f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#999999\" "
                "stroke-dasharray=\"3,3\"/>\n", a.px, plot_sy(&a, 0.5), a.px + a.pw, plot_sy(&a, 0.5));
  for (s = 0; s < 2; ++s) {
    for (t = 0; t < steps; ++t) {
      ts[t] = t;
      ws[t] = wts[(size_t)s * steps * 2 + 2 * t];
    }
    plot_polyline(&a, steps, ts, 1, ws, 1, sim_colour[s], 2.2, s ? "6,3" : NULL, 0.0, 1.0);
  }
  plot_axes_frame(&a, "simulated step", "walk weight", "walk dynamics' weight");
  plot_text_wrap(&cv, 10, 410, W - 20, 11, 14, PLOT_START, "#333333",
                 "Background: log10 of the pose GP's predictive variance (tplvm_gplvm_predict, "
                 "normalised units, without noise) over each view's plane, the third latent "
                 "coordinate fixed at the data's mean; yellow = certain. x1 and x2 share a "
                 "scale; x3 has its own. Right: the mixture weight of the walk dynamics at each "
                 "simulated step (1: walking, 0: running).");
  ok = plot_close(&cv);
  free(grid);
  free(var[0]);
  free(ts);
  return ok;
}

/* Ground-plane position (tx, tz) and heading (ry) of CMU rows as per-frame differences, so
   the model does not depend on where and which way the subject walks. */
static void cmu_root_differences(double *y, int rows, int d) {
  int i, k, ch[3] = {0, 2, 4};
  for (k = 0; k < 3; ++k)
    for (i = rows - 1; i >= 0; --i) {
      double v = i > 0 ? y[i * d + ch[k]] - y[(i - 1) * d + ch[k]] : 0.0;
      if (k == 2) v = v - 360.0 * floor((v + 180.0) / 360.0); /* wrap the heading */
      y[i * d + ch[k]] = v;
    }
  for (k = 0; k < 3; ++k) y[ch[k]] = y[d + ch[k]]; /* first frame: the second's difference */
}

/* Lawrence's subject-35 set: training sequences (lbls columns) 1, 2 (walks), 17, 18 (jogs
   35_17, 35_19), and the test walk 35_29 (lblstest column 2). */
static int load_cmu35(const char *dir, double *y, int *lens, double *held, int *held_len) {
  enum { NT = 2644, NL = 31, NTEST = 169 };
  static const int cols[NSEQ] = {0, 1, 16, 17};
  char path[1024];
  double *all = (double *)malloc(sizeof(double) * NT * DMAX), *lb = (double *)malloc(sizeof(double) * NT * NL);
  double *tst = (double *)malloc(sizeof(double) * NTEST * DMAX), *tl = (double *)malloc(sizeof(double) * NTEST * 2);
  int s, i, n = 0, ok = all && lb && tst && tl;
  const char *sub = "cmu/lawrence-preprocessed/text";
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/Y.txt", dir, sub);
    ok = read_numbers(path, NT * DMAX, all);
  }
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/lbls.txt", dir, sub);
    ok = read_numbers(path, NT * NL, lb);
  }
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/Ytest.txt", dir, sub);
    ok = read_numbers(path, NTEST * DMAX, tst);
  }
  if (ok) {
    snprintf(path, sizeof path, "%s/%s/lblstest.txt", dir, sub);
    ok = read_numbers(path, NTEST * 2, tl);
  }
  if (!ok) fprintf(stderr, "gpdm_walk_run: cannot read the CMU subject-35 text files under %s/%s\n", dir, sub);
  for (s = 0; ok && s < NSEQ; ++s) {
    lens[s] = 0;
    for (i = 0; i < NT; ++i)
      if (lb[i * NL + cols[s]] > 0.5) {
        memcpy(y + (size_t)n * DMAX, all + (size_t)i * DMAX, sizeof(double) * DMAX);
        ++n;
        ++lens[s];
      }
    cmu_root_differences(y + (size_t)(n - lens[s]) * DMAX, lens[s], DMAX);
  }
  *held_len = 0;
  for (i = 0; ok && i < NTEST; ++i)
    if (tl[i * 2 + 1] > 0.5) memcpy(held + (size_t)(*held_len)++ * DMAX, tst + (size_t)i * DMAX, sizeof(double) * DMAX);
  if (ok) cmu_root_differences(held, *held_len, DMAX);
  free(all);
  free(lb);
  free(tst);
  free(tl);
  return ok ? n : 0;
}

int main(int argc, char **argv) {
  static const char *const act_names[2] = {"walk", "run"};
  const char *out = "out", *cmu = NULL;
  int iters = 300, steps = 120, i, s, c, n = 0, d, nwalk, held_len = 0, nc = 0;
  int lens[NSEQ], act[NSEQ] = {0, 0, 1, 1};
  double speeds[NSEQ] = {1.1, 1.5, 3.0, 3.8};
  double *y, *x, *sim, *wts, *pose, *held, *chs = NULL;
  double fmean[DMAX], fscale[DMAX];
  tplvm_motion *seq[NSEQ] = {NULL, NULL, NULL, NULL}, *held_m = NULL;
  tplvm_features *fe = NULL;
  tplvm_context ctx;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *model = NULL, *model2 = NULL;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_runtime_desc rd;
  tplvm_runtime *rt = NULL, *rt2 = NULL;
  tplvm_result r;
  fit_log flog;
  report_files rf;
  char path[1024];
  FILE *f;

  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (!strcmp(argv[i], "--iters") && i + 1 < argc) iters = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--steps") && i + 1 < argc) steps = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--cmu") && i + 1 < argc) cmu = argv[++i];
    else {
      fprintf(stderr, "usage: %s [--out DIR] [--iters K] [--steps T] [--cmu DIR]\n", argv[0]);
      return 2;
    }
  }
  if (steps < 1) steps = 1;
  if (mkdir(out, 0777) != 0 && errno != EEXIST) {
    fprintf(stderr, "gpdm_walk_run: cannot create %s\n", out);
    return 1;
  }
  if (!report_open(&rf, out, cmu ? "gpdm_walk_run_cmu" : "gpdm_walk_run")) {
    fprintf(stderr, "gpdm_walk_run: cannot write the report files in %s\n", out);
    return 1;
  }
  y = (double *)malloc(sizeof(double) * 2644 * DMAX);
  held = (double *)malloc(sizeof(double) * 169 * DMAX);
  sim = (double *)malloc(sizeof(double) * 2 * (steps + 1) * Q);
  wts = (double *)malloc(sizeof(double) * 2 * steps * 2);
  pose = (double *)malloc(sizeof(double) * (steps + 1) * DMAX);
  if (!y || !held || !sim || !wts || !pose) return 1;
  memset(&ctx, 0, sizeof ctx);
  ctx.logger.func = log_stderr;

  if (cmu) {
    d = DMAX;
    if (!(n = load_cmu35(cmu, y, lens, held, &held_len))) return 1;
    printf("gpdm_walk_run: CMU subject 35, walks 35_01, 35_02 and jogs 35_17, 35_19 (%d, %d, %d, "
           "%d frames at 30 Hz), %d channels; held-out walk 35_29 (%d frames)\n", lens[0],
           lens[1], lens[2], lens[3], d, held_len);
  } else {
    tplvm_features_desc fd;
    for (s = 0; s < NSEQ; ++s) {
      if (!(seq[s] = gait_motion(s < 2 ? GAIT_WALK : GAIT_RUN, speeds[s], FRAMES, 0.7 * s, 100 + s)))
        return 1;
      lens[s] = seq[s]->n_frames;
    }
    /* held out: a walk at a speed not trained on, another seed and phase */
    if (!(held_m = gait_motion(GAIT_WALK, 1.3, 45, 0.3, 999))) return 1;
    held_len = held_m->n_frames;
    nc = seq[0]->n_channels;
    memset(&fd, 0, sizeof fd);
    fd.up = TPLVM_UP_Z; /* gait.h's world: x forward, y left, z up */
    if ((r = tplvm_features_create(&ctx, &fd, NSEQ, (const tplvm_motion *const *)seq, &fe)) != TPLVM_OK) {
      fprintf(stderr, "gpdm_walk_run: features: %s\n", tplvm_result_string(r));
      return 1;
    }
    d = tplvm_features_dim(fe);
    if (d > DMAX) return 1;
    tplvm_features_normalisation(fe, fmean, fscale);
    for (s = 0; s < NSEQ; ++s) {
      tplvm_features_encode(fe, seq[s], y + (size_t)n * d, (size_t)d);
      n += lens[s];
    }
    tplvm_features_encode(fe, held_m, held, (size_t)d);
    printf("gpdm_walk_run: 2 walks (%.1f, %.1f m/s) and 2 runs (%.1f, %.1f m/s) from the "
           "procedural gait generator as BVH (%d joints, %d channels), %d frames each at 30 Hz;\n"
           "  %d heading-invariant features per frame; held-out walk at 1.3 m/s (%d frames)\n",
           speeds[0], speeds[1], speeds[2], speeds[3], seq[0]->n_joints, nc, FRAMES, d, held_len);
  }
  nwalk = lens[0] + lens[1];
  x = (double *)malloc(sizeof(double) * n * Q);
  if (!x) return 1;

  memset(&desc, 0, sizeof desc);
  desc.n = n;
  desc.d = d;
  desc.q = Q;
  desc.y = y;
  /* CMU channels mix lengths and degrees; the features are normalised by their mapping */
  desc.scale_data = cmu ? 1 : 0;
  desc.dynamics.n_sequences = NSEQ;
  desc.dynamics.seq_length = lens;
  desc.dynamics.seq_activity = act;
  desc.dynamics.n_activities = 2;
  desc.dynamics.balanced = 1;
  if ((r = tplvm_gplvm_create(&ctx, &desc, &model)) != TPLVM_OK) {
    fprintf(stderr, "gpdm_walk_run: create failed: %s\n", tplvm_result_string(r));
    return 1;
  }
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  fit_log_start(&flog, 25, "  ");
  printf("fitting a balanced GPDM, Q = %d, two activities with their own dynamics: %d parameters, "
         "at most %d iterations\n", Q, tplvm_gplvm_num_params(model), iters);
  r = tplvm_gplvm_fit(model, &prm, fit_log_progress, &flog, &rep);
  if (r < 0) {
    fprintf(stderr, "gpdm_walk_run: fit failed: %s\n", tplvm_result_string(r));
    return 1;
  }
  fit_log_summary(&flog, r, &rep, &prm, iters == 300 ? "the default; --iters K" : "--iters K");
  report_measure(&rf, "GPDM fit", "objective %.4g after %d iterations (%s)", rep.fx,
                 rep.iterations, r == TPLVM_STOP_MAX_ITERATIONS ? "stopped at the cap" : "converged");
  tplvm_gplvm_latent(model, x, Q);

  { /* starting points: near the walks (9/10 of the way from the run frame nearest to the walks
       towards its nearest walk frame), and the run frame farthest from the walks */
    int near = nwalk, near_walk = 0, far = nwalk, j;
    double dn = 1e300, df = -1.0, x0[2][Q];
    for (i = nwalk; i < n; ++i) {
      double best = 1e300;
      int bj = 0;
      for (j = 0; j < nwalk; ++j) {
        double d2 = dist2(x + i * Q, x + j * Q);
        if (d2 < best) { best = d2; bj = j; }
      }
      if (best < dn) { dn = best; near = i; near_walk = bj; }
      if (best > df) { df = best; far = i; }
    }
    for (c = 0; c < Q; ++c) {
      x0[0][c] = 0.1 * x[near * Q + c] + 0.9 * x[near_walk * Q + c];
      x0[1][c] = x[far * Q + c];
    }
    for (s = 0; s < 2; ++s) {
      double *traj = sim + (size_t)s * (steps + 1) * Q, *w = wts + (size_t)s * steps * 2;
      if ((r = tplvm_gplvm_simulate(model, x0[s], steps, NULL, traj, w)) != TPLVM_OK) {
        fprintf(stderr, "gpdm_walk_run: simulate failed: %s\n", tplvm_result_string(r));
        return 1;
      }
      if (s == 0)
        printf("simulation 1, started near the walks (between run frame %d and walk frame %d):"
               "\n  walk weight %.3f at the start, %.3f after %d steps\n", near - nwalk,
               near_walk, w[0], w[(steps - 1) * 2], steps);
      else
        printf("simulation 2, started at run frame %d (the farthest from the walks, distance "
               "%.2f):\n  walk weight %.3f at the start, %.3f after %d steps\n", far - nwalk,
               sqrt(df), w[0], w[(steps - 1) * 2], steps);
      report_measure(&rf, s == 0 ? "simulation 1, started near the walks"
                                 : "simulation 2, started far from the walks",
                     "walk weight %.3f at the start, %.3f after %d steps", w[0],
                     w[(steps - 1) * 2], steps);
    }
  }

  { /* missing data: every third column of the held-out walk (CMU channels, or features of
       the procedural skeleton) removed, then filled in, frame by frame and as one sequence
       under the walk dynamics, beside a nearest-neighbour baseline. Errors are in the
       columns' training standard deviations (the model's scale for CMU channels; features
       are in those units already). A joint-angle feature (index 7 on; the first 7 describe
       the root) is (angle - mean) / scale of the mapping, so its error times that scale is
       the error of the unwrapped angle in degrees. */
    double *yq = (double *)malloc(sizeof(double) * held_len * d);
    double *yf = (double *)malloc(sizeof(double) * held_len * d * 2);
    double *xq = (double *)malloc(sizeof(double) * held_len * Q);
    double e[3] = {0.0, 0.0, 0.0}, ea[3] = {0.0, 0.0, 0.0}, mean[DMAX], scale[DMAX];
    int t, mode, cnt = 0, cnt_a = 0, its[2];
    tplvm_result why[2];
    if (!yq || !yf || !xq) return 1;
    tplvm_gplvm_normalisation(model, mean, scale);
    for (t = 0; t < held_len * d; ++t) yq[t] = (t % d) % 3 == 1 ? NAN : held[t];
    for (mode = 0; mode < 2; ++mode) {
      r = tplvm_gplvm_infer(model, held_len, yq, d, mode ? 0 : -1, NULL, xq, Q,
                            yf + (size_t)mode * held_len * d, d, &rep);
      if (r < 0) {
        fprintf(stderr, "gpdm_walk_run: infer failed: %s\n", tplvm_result_string(r));
        return 1;
      }
      its[mode] = rep.iterations;
      why[mode] = r;
    }
    for (t = 0; t < held_len; ++t) {
      int j, best = 0;
      double bd = 1e300;
      for (j = 0; j < n; ++j) { /* the training frame nearest in the observed columns */
        double dd = 0.0;
        for (c = 0; c < d; ++c)
          if (c % 3 != 1) {
            double ec = (held[t * d + c] - y[j * d + c]) / scale[c];
            dd += ec * ec;
          }
        if (dd < bd) { bd = dd; best = j; }
      }
      for (c = 1; c < d; c += 3) {
        double truth = held[t * d + c], eg[3];
        for (mode = 0; mode < 2; ++mode) eg[mode] = yf[(size_t)mode * held_len * d + t * d + c] - truth;
        eg[2] = y[best * d + c] - truth;
        for (mode = 0; mode < 3; ++mode) {
          e[mode] += eg[mode] * eg[mode] / (scale[c] * scale[c]);
          if (!cmu && c >= 7) ea[mode] += eg[mode] * eg[mode] * fscale[c] * fscale[c];
        }
        ++cnt;
        if (!cmu && c >= 7) ++cnt_a;
      }
    }
    printf("missing data: %d frames of the held-out walk with every third %s removed; RMS "
           "error of the filled-in ones\n  (in training standard deviations): frames "
           "independently %.3f (%d iterations), one sequence under the walk dynamics %.3f (%d "
           "iterations%s),\n  nearest training frame in the observed %ss %.3f\n", held_len,
           cmu ? "channel" : "feature column", sqrt(e[0] / cnt), its[0], sqrt(e[1] / cnt), its[1],
           why[1] == TPLVM_STOP_MAX_ITERATIONS ? ", the limit" : "", cmu ? "channel" : "column",
           sqrt(e[2] / cnt));
    report_measure(&rf, "missing data: RMS error of the removed columns (training s.d.)",
                   "frames independently %.3f, one sequence %.3f, nearest training frame %.3f",
                   sqrt(e[0] / cnt), sqrt(e[1] / cnt), sqrt(e[2] / cnt));
    { /* why the sequence can do worse than the frames alone: the balanced GPDM's walk
         dynamics are close to deterministic, so the sequence has to follow them from its
         first frame at the training walks' cadence */
      double *var = (double *)malloc(sizeof(double) * nwalk), sd = 0.0, step = 0.0;
      int k = 0;
      if (var && tplvm_gplvm_dynamics_predict(model, 0, nwalk, x, Q, NULL, 0, var) == TPLVM_OK) {
        for (t = 0; t + 1 < nwalk; ++t)
          if (t != lens[0] - 1) { /* pairs inside a sequence */
            sd += sqrt(var[t]);
            step += sqrt(dist2(x + t * Q, x + (t + 1) * Q));
            ++k;
          }
        printf("  (the walk dynamics' one-step standard deviation is %.1e, against a mean "
               "latent step of %.3f)\n", sd / k, step / k);
      }
      free(var);
    }
    if (cnt_a)
      printf("  the %d joint-angle columns among them, in degrees: %.2f, %.2f, nearest frame %.2f\n",
             cnt_a / held_len, sqrt(ea[0] / cnt_a), sqrt(ea[1] / cnt_a), sqrt(ea[2] / cnt_a));
    if (cnt_a)
      report_measure(&rf, "missing data: the joint-angle columns among them (degrees)",
                     "%.2f, %.2f, nearest frame %.2f", sqrt(ea[0] / cnt_a), sqrt(ea[1] / cnt_a),
                     sqrt(ea[2] / cnt_a));
    free(yq);
    free(yf);
    free(xq);
  }

  /* the skeleton's channels of each simulated frame: the pose features decoded, the root
     integrated from the origin (kept for simulation 1 to check the runtime against) */
  if (fe && !(chs = (double *)malloc(sizeof(double) * 2 * (steps + 1) * nc))) return 1;
  snprintf(path, sizeof path, "%s/gpdm_simulated.csv", out);
  f = fopen(path, "w");
  if (!f) return 1;
  fprintf(f, "simulation,step,x1,x2,x3,w_walk,w_run");
  for (c = 0; c < (fe ? nc : d); ++c) {
    char name[2 * TPLVM_JOINT_NAME];
    if (fe) channel_name(seq[0], c, name, sizeof name);
    else snprintf(name, sizeof name, "ch%d", c);
    fprintf(f, ",%s", name);
  }
  fprintf(f, "\n");
  for (s = 0; s < 2; ++s) {
    const double *traj = sim + (size_t)s * (steps + 1) * Q, *w = wts + (size_t)s * steps * 2;
    double *row = pose;
    int cols = d;
    tplvm_gplvm_predict(model, steps + 1, traj, Q, pose, (size_t)d, NULL, 0);
    if (fe) {
      row = chs + (size_t)s * (steps + 1) * nc;
      cols = nc;
      if ((r = tplvm_features_decode(fe, steps + 1, pose, (size_t)d, NULL, row, (size_t)nc)) != TPLVM_OK) {
        fprintf(stderr, "gpdm_walk_run: decode: %s\n", tplvm_result_string(r));
        return 1;
      }
    }
    for (i = 0; i <= steps; ++i) {
      const double *wi = w + (size_t)(i < steps ? i : steps - 1) * 2;
      fprintf(f, "%d,%d,%.6g,%.6g,%.6g,%.4f,%.4f", s + 1, i, traj[i * Q], traj[i * Q + 1],
              traj[i * Q + 2], wi[0], wi[1]);
      for (c = 0; c < cols; ++c) fprintf(f, ",%.6g", row[(size_t)i * cols + c]);
      fprintf(f, "\n");
    }
  }
  fclose(f);
  printf("wrote %s (simulated %s and mixture weights)\n", path,
         fe ? "skeleton channels, decoded from the pose features," : "poses");
  snprintf(path, sizeof path, "%s/gpdm_latent.svg", out);
  if (!write_svg(path, model, x, n, lens, sim, wts, steps, cmu ? "jog" : "run")) {
    fprintf(stderr, "gpdm_walk_run: cannot write %s\n", path);
    return 1;
  }
  printf("wrote %s (latent trajectories over the variance map)\n", path);
  {
    const double *w1 = wts, *w2 = wts + (size_t)steps * 2;
    char cap[1280];
    double e1 = w1[(steps - 1) * 2];
    snprintf(cap, sizeof cap, "A GPDM without topology on two walks and two %ss (%s; not the "
             "data of Fig. 2): each sequence a loop of its own, x1-x2 beside x1-x3 over the log variance of the pose GP (yellow: "
             "certain). Simulation 1 starts near the walks (nine tenths of the way from the %s "
             "frame nearest them to its nearest walk frame): its walk weight (right) goes from "
             "%.2f to %.2f in %d steps: %s. Simulation 2 starts at the %s frame farthest from "
             "the walks; its walk weight goes from %.3f to %.3f: it stays a %s.",
             cmu ? "jog" : "run",
             cmu ? "CMU subject 35's channels" : "the feature vectors of procedural BVH motion",
             cmu ? "jog" : "run", w1[0], e1, steps,
             e1 > 0.9 ? "it turns into a walk, as in the paper's Figs. 3-4"
             : e1 > 0.5 ? "it ends mostly walking"
                        : "it does not become a walk here but stays between the two activities "
                          "(in the paper's Fig. 3 such a start turns into a walk)",
             cmu ? "jog" : "run", w2[0], w2[(steps - 1) * 2], cmu ? "jog" : "run");
    report_figure(&rf, "gpdm_latent.svg", "Figs. 1(a), 3-4: the GPDM of walks and runs, simulated",
                  cap);
  }

  { /* the fitted model to a file and back: the same objective and gradient, bit for bit */
    int np = tplvm_gplvm_num_params(model);
    double *p = (double *)malloc(sizeof(double) * 4 * (size_t)np), f1 = 0.0, f2 = 1.0;
    snprintf(path, sizeof path, "%s/gpdm_model.tplvm", out);
    if (!p || (r = tplvm_gplvm_save_file(model, path)) != TPLVM_OK ||
        (r = tplvm_gplvm_load_file(&ctx, path, &model2)) != TPLVM_OK ||
        tplvm_gplvm_num_params(model2) != np) {
      fprintf(stderr, "gpdm_walk_run: model file: %s\n", p ? tplvm_result_string(r) : "memory");
      return 1;
    }
    tplvm_gplvm_get_params(model, p);
    tplvm_gplvm_get_params(model2, p + np);
    if (tplvm_gplvm_objective(model, p, &f1, p + 2 * np) != TPLVM_OK ||
        tplvm_gplvm_objective(model2, p + np, &f2, p + 3 * np) != TPLVM_OK) return 1;
    printf("wrote %s; loaded back, its objective %.17g %s the saved model's %.17g (gradient, "
           "%d entries: %s)\n", path, f2, memcmp(&f1, &f2, sizeof f1) ? "DIFFERS from" :
           "equals bit for bit", f1, np, memcmp(p + 2 * np, p + 3 * np, sizeof(double) * np) ?
           "DIFFERS" : "equal bit for bit");
    report_measure(&rf, "model file, loaded back", "objective %s the saved model's",
                   memcmp(&f1, &f2, sizeof f1) ? "DIFFERS from" : "equals bit for bit");
    free(p);
    tplvm_gplvm_destroy(model2);
  }

  /* the engine path: runtime model to a file, loaded back and stepped without allocation */
  memset(&rd, 0, sizeof rd);
  rd.features = fe; /* NULL for CMU: its channels come without a skeleton */
  rd.skeleton = fe ? seq[0] : NULL;
  rd.frame_time = 1.0 / 30.0;
  rd.activity_names = act_names;
  snprintf(path, sizeof path, "%s/gpdm_runtime.tplvm", out);
  if ((r = tplvm_runtime_create(&ctx, model, &rd, &rt)) != TPLVM_OK ||
      (r = tplvm_runtime_save_file(rt, path)) != TPLVM_OK ||
      (r = tplvm_runtime_load_file(&ctx, path, &rt2)) != TPLVM_OK) {
    fprintf(stderr, "gpdm_walk_run: runtime model: %s\n", tplvm_result_string(r));
    return 1;
  }
  {
    double xr[Q], xn[Q], w[2], pr[DMAX], dev = 0.0, cdev = 0.0;
    double t0;
    int k, reps = 20000;
    size_t sbytes = tplvm_runtime_state_size(rt2);
    void *smem = malloc(sbytes);
    tplvm_runtime_state *st = NULL;
    tplvm_runtime_info info;
    const char *name0 = tplvm_runtime_activity_name(rt2, 0);
    const char *name1 = tplvm_runtime_activity_name(rt2, 1);
    if (!smem || tplvm_runtime_state_init(rt2, smem, sbytes, &st) != TPLVM_OK) {
      fprintf(stderr, "gpdm_walk_run: runtime state\n");
      return 1;
    }
    tplvm_runtime_query(rt2, &info);
    memcpy(xr, sim, sizeof xr);
    for (k = 0; k < steps; ++k) { /* the runtime reproduces the simulation step by step */
      tplvm_runtime_step(rt2, st, xr, xn, w, pr);
      memcpy(xr, xn, sizeof xr);
      for (c = 0; c < Q; ++c) {
        double e = fabs(xr[c] - sim[(k + 1) * Q + c]);
        if (e > dev) dev = e;
      }
    }
    t0 = wall_seconds();
    for (k = 0; k < reps; ++k) {
      tplvm_runtime_step(rt2, st, xr, xn, w, pr);
      memcpy(xr, xn, sizeof xr);
    }
    printf("wrote %s (%s, %s; %d start states, frame time %.4f s, %s)\n  loaded back, %d "
           "runtime steps match the simulation to %.1e; one step (dynamics, weights, pose) "
           "takes %.1f us here\n", path, name0 ? name0 : "", name1 ? name1 : "",
           info.n_sequences, info.frame_time,
           info.has_skeleton ? "with the feature mapping and the skeleton" : "no skeleton",
           steps, dev, (wall_seconds() - t0) / reps * 1e6);
    report_measure(&rf, "runtime model, loaded back", "%d steps match the simulation to %.1e",
                   steps, dev);
    if (info.has_skeleton) {
      /* a character advanced from simulation 1's start: the runtime file alone gives the
         channels the model's poses decode to with the mapping (root from the origin) */
      double frame[DMAX * 2];
      if (tplvm_runtime_state_start(rt2, st, sim, NULL) != TPLVM_OK) return 1;
      for (k = 0; k <= steps; ++k) {
        if (k && tplvm_runtime_advance(rt2, st) != TPLVM_OK) return 1;
        tplvm_runtime_state_frame(rt2, st, NULL, NULL, NULL, frame, NULL);
        for (c = 0; c < nc; ++c) {
          double e = fabs(frame[c] - chs[(size_t)k * nc + c]);
          if (e > cdev) cdev = e;
        }
      }
      t0 = wall_seconds();
      for (k = 0; k < reps; ++k) tplvm_runtime_advance(rt2, st);
      printf("  a character state (%lu bytes) advanced %d frames from the same start gives the "
             "decoded channels to %.1e;\n  one advance (step and the skeleton's %d channels) "
             "takes %.1f us here\n", (unsigned long)sbytes, steps, cdev, info.n_channels,
             (wall_seconds() - t0) / reps * 1e6);
    }
    free(smem);
  }
  if (!report_close(&rf)) {
    fprintf(stderr, "gpdm_walk_run: cannot write the report files in %s\n", out);
    return 1;
  }
  tplvm_runtime_destroy(rt);
  tplvm_runtime_destroy(rt2);
  tplvm_gplvm_destroy(model);
  tplvm_features_destroy(fe);
  for (s = 0; s < NSEQ; ++s) tplvm_motion_destroy(seq[s]);
  tplvm_motion_destroy(held_m);
  free(y);
  free(held);
  free(x);
  free(sim);
  free(wts);
  free(pose);
  free(chs);
  return 0;
}
