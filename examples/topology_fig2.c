/* topology_fig2: the six models of the paper's Fig. 2 on two walks and two runs, and a
   seventh, the hybrid of Fig. 1(c), on three walks and three runs, simulated.

     topology_fig2 [--out DIR] [--iters K] [--g-no-transitions] [--cmu DIR [--g-lawrence]]

   Data: two walks and two runs from the procedural gait generator (examples/gait.h), with the
   phase of every frame and the foot-contact frames known. Each model is a GPDM with one
   dynamics model per activity (Q = 3) and differs in how the latent space is constrained:
     (a) LL-GPDM: locally linear prior, weights from the poses (Eq. 4) on every dimension
     (b) LL-GPDM with topology: dimensions 1 and 2 take their weights from cos and sin of the
         phase (Eqs. 7-8), dimension 3 from the poses
     (c) as (b), each covariance added to the transition covariance (Eq. 6)
     (d) back-constrained GPDM, an RBF mapping of the poses on every dimension
     (e) back-constrained GPDM with topology: RBFs on cos and on sin of the phase for
         dimensions 1 and 2 (the periodic mapping of Sec. 4.2), the poses for dimension 3
     (f) as (e), the pose kernel gated off at the contacts (tplvm_transition_gate) and added
         to the transition similarity (Eq. 9)
   The transition sets are the left-foot and the right-foot contacts of all four sequences;
   their "time" in Eqs. 6 and 9 is the gait phase in cycles, so contacts of a walk and a run
   count as close in time (shifted by a quarter cycle so that the seam of the cycle, where
   the time jumps from 1 to 0, lies half-way between the contacts instead of on them).
   Settings (each moves the figures below; without them (b) and (c) reach 0.74 and 0.49):
     - the topology models (b, c, e, f) start from the phase circle, x = (cos, sin, the PCA
       component least correlated with the phase); (a) and (d), which know no phase, from PCA;
     - LL models: sigma^2 = 3e-6; the pose dimension's weights use the regulariser r = 1
       (Eq. 4's C + r tr(C)/K I), which pulls its weights towards the neighbourhood mean; the
       transition covariance is TPLVM_COV_TRANSITION_CENTRED (Eq. 6 as a distance between
       frame i and its neighbours), added to the feature covariance with the features scaled
       so that a transition frame's set partners come before any feature neighbour;
     - BC models: RBF widths 0.05 on cos / sin (wide: x_1, x_2 stay close to affine in cos and
       sin), 0.02 on the poses; for (f) the pose dimension's kernel is K_Y o G + K_trans / n_t
       (G the gate, K_trans Eq. 9, both at width 200 in cycles^-2, n_t the number of
       transition frames); x_1, x_2 are functions of the phase: their contacts coincide anyway.
       Eq. 9 added to K_Y alone would leave the contacts where they are (1.0x): the rows of
       K_trans at two contacts of one set are equal, so they cancel in x_i - x_j.
   Then (g), the hybrid of Fig. 1(c), on more data (3 walks at 1.0, 1.3, 1.6 m/s and 3 runs at
   2.8, 3.4, 4.0 m/s): back-constraints on every dimension as in (f), the cylinder on 1-2 and
   the gated pose kernel plus Eq. 9 on 3 (--g-no-transitions: the pose RBF alone, as in (e)),
   and the locally linear prior on dimension 3 with weights from the poses (smoothness and
   style, Sec. 4.3), with the two-activity dynamics; ll_nbr and bc_k are per-dimension arrays
   and a dimension may have both. Transitions through the locally linear weights instead (the
   centred transition covariance on dimension 3, as in (c)) pin each contact to its set
   partners: the contacts of walks at three speeds then share one point, x3 spikes there, and
   the dynamics fitted to that (length scale 0.25) left the cycle within 4 steps; both
   simulations settled at the origin. The gated back-constraint pulls over the gate's width
   instead, and the fitted dynamics keep inverse widths near 1. The fitted model is simulated (tplvm_gplvm_simulate, mixture mean, G_STEPS steps) from a walk frame
   and from a run frame; the mixture weights along the way, the activities visited and the
   activity of the training frame nearest the final point are printed, and the trajectories
   drawn in the last panel of DIR/fig2.svg.
   For each model the program prints how its fit ended (examples/report.h: converged, or
   stopped at the --iters cap, and how much the objective fell over the last 10 iterations;
   wall-clock time); for (g) also its objective split into the locally linear prior on x3 and
   the rest: that prior, 1/sigma^2 = 3.3e5 times |x3 - W x3|^2 on a back-constrained x3, is
   what keeps (g)'s objective positive at 300 iterations (still at 1000, -3.3e4 at 3000) while
   (a)-(f)'s (the prior on free latents, or no prior) are negative by 100. It also prints the
   circular correlation between the latent angle (dimensions 1-2 around their centroid, each
   scaled by its standard deviation: the eccentric angle of a loop that is an ellipse along the
   axes; the raw angle's figure is printed beside it) and the phase, and the mean distance
   between contact points of the walks and of the runs (same foot) relative to the latent
   spread. It writes DIR/fig2.svg (examples/plot.h): a panel per model, and one more for (g)'s
   simulations, each showing the latent points as x1-x2 beside x1-x3 over the log variance of
   the pose GP (tplvm_gplvm_predict on a grid over the view, the third coordinate at the
   data's mean), the contacts marked and the two measures printed in the panel; and, for the
   report page (examples/report_page.c), DIR/topology_fig2.measures.tsv and .figures.tsv.
   --cmu DIR (the data folder, e.g. ../shared/data): the same seven models and settings on CMU
   subject 35, Lawrence's 30 Hz set (DIR/cmu/lawrence-preprocessed/text, one lbls column per
   sequence): for Fig. 2 walks 35_01, 35_02 and jogs 35_17, 35_19, the first 60 frames of
   each; (g) comes from the CMU BVH set (below).
   The models see the 56 channels that vary (of 62; the clavicles' ry, rz and the fingers are
   constant), the root's tx, tz and ry as per-frame differences. Strikes and phase come from
   each whole sequence: every row is put into the channel layout of DIR/cmu/asf-amc/35/35.asf
   by channel name, tplvm_fk gives the height (y up) of the ankles (joints lfoot, rfoot), and
   tplvm_detect_contacts (level 0.3, half window 8 frames; a frame-0 flag, which only says the
   take starts low, is dropped) the heel strikes that form the transition sets; the phase is
   tplvm_phase_fourier's, turned so that the left strikes lie at phase 0 on average, as the
   generator's do (its zero is the strongest channel's peak, which differs between takes:
   unturned, (c)'s walk-jog contact distance is 1.60 of the spread instead of 0.37). The "time"
   of Eqs. 6 and 9 is this phase in cycles, as above (frame indices instead: (c) 1.30).
   (g) there is trained on every walk and run of the CMU BVH folder (10 walks of subjects 2, 7,
   8 and 12, 11 runs of subjects 2 and 9; the paper's larger set was 9 walks and 10 runs by
   different subjects), 40 frames at 30 Hz from the middle of each take, 67 features
   (tplvm_features without eyes and fingers), strikes from the ankles' heights above a local
   floor (bvh_make). --g-lawrence: (g) on Lawrence's walks 35_01..35_09 and the set's nine jogs
   (35_17, 35_19..35_26) instead, the first 60 frames of each (jogs have 35-42). Prints each
   sequence's frames, Fourier period and strikes, then the same lines and table; writes
   DIR/fig2_cmu.svg and DIR/topology_fig2_cmu.{measures,figures}.tsv. */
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

#define NSEQ 4   /* the Fig. 2 set: 2 walks + 2 runs */
#define NSEQ_G 6 /* model (g): 3 walks + 3 runs */
#define FRAMES 60
#define SEQ_MAX 32   /* sequences of a data set (CMU: up to Lawrence's 31) */
#define NMAX 1024    /* frames of a data set */
#define DMAX 72      /* features (CMU BVH 67; Lawrence's CMU set 62; the generator less) */
#define LAW_D 62     /* channels of Lawrence's CMU set */
#define G_STEPS 300 /* simulated steps of model (g) from each initial point */
#define Q 3
#define KNN 8
#define LL_SIGMA2 3e-6
#define LL_REG_POSE 1.0
#define BC_WIDTH_PHASE 0.05
#define BC_WIDTH_POSE 0.02

static double xinit[NMAX * Q], y[NMAX * DMAX], phase[NMAX], cphase[NMAX], sphase[NMAX],
    tcycle[NMAX];
static int lcon[NMAX], rcon[NMAX], tset[NMAX], act_of[NMAX];
static int N, nseq, D; /* frames, sequences and channels of the current data set */
static int lens[SEQ_MAX], first[SEQ_MAX], seq_act[SEQ_MAX]; /* per sequence */
static const char *run_word = "run"; /* the second activity: procedural runs, CMU jogs */

/* What both data sets share: cos and sin of the phase, the "time" of Eqs. 6 and 9, the
   transition sets. */
static void finish_data(void) {
  int i;
  for (i = 0; i < N; ++i) {
    cphase[i] = cos(phase[i]);
    sphase[i] = sin(phase[i]);
    tcycle[i] = fmod(phase[i] / GAIT_TWO_PI + 0.25, 1.0); /* "time" of Eqs. 6, 9 (cycles) */
    tset[i] = lcon[i] ? 0 : (rcon[i] ? 1 : -1);
  }
}

/* nseq_ sequences of FRAMES frames, sequence s of activity acts[s] (0 walk, 1 run) at speed
   speeds[s] (m/s). */
static void make_data(int nseq_, const double *speeds, const int *acts) {
  int s, i;
  nseq = nseq_;
  N = nseq * FRAMES;
  D = GAIT_CHANNELS;
  for (s = 0; s < nseq; ++s) {
    lens[s] = FRAMES;
    first[s] = s * FRAMES;
    seq_act[s] = acts[s];
  }
  for (s = 0; s < nseq; ++s) {
    gait_style st;
    gait_params gp;
    double *ph = phase + s * FRAMES;
    gait_default_style(acts[s] ? GAIT_RUN : GAIT_WALK, speeds[s], &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30.0;
    gp.frames = FRAMES;
    gp.phase0 = 0.9 * s;
    gp.seed = 7 + s;
    gp.noise = 0.5;
    gait_generate(&st, &gp, y + (size_t)s * FRAMES * D, ph, lcon + s * FRAMES, rcon + s * FRAMES);
    for (i = 0; i < FRAMES; ++i) act_of[s * FRAMES + i] = acts[s];
  }
  finish_data();
}

/* ---- CMU subject 35 (--cmu DIR) --------------------------------------------------------- */
#define CMU_ROWS 2644 /* Lawrence's training rows (30 Hz) */
#define CMU_SEQS 31   /* and sequences, the lbls columns */
#define CMU_LEVEL 0.3 /* heel strike: the ankle comes down through 30% of its height range */
#define CMU_HALF 8    /* at most one strike per foot per 8 frames (0.27 s) */
#define CMU_G_WALKS 9   /* model (g): walks 35_01..35_09 and the set's 9 jogs, */
#define CMU_G_FRAMES 60 /* the first 60 frames of each */

static double cmu_y[CMU_ROWS * LAW_D];
static int cmu_start[CMU_SEQS], cmu_len[CMU_SEQS], cmu_col[LAW_D], cmu_keep[LAW_D], cmu_lfoot,
    cmu_rfoot;
static tplvm_motion *cmu_sk; /* the 35.asf skeleton */

/* CMU trial of an lbls column: 35_01..35_17, 35_19..35_26, 35_28, 35_30..35_34 (the data
   README's table; 35_18 and 35_29 are the test part, 35_27 is not in the set). */
static int cmu_trial(int col) {
  return col < 17 ? col + 1 : col < 25 ? col + 2 : col == 25 ? 28 : col + 4;
}

/* Reads Y, lbls (each column one contiguous run of rows) and channel_names under
   DIR/cmu/lawrence-preprocessed/text and the skeleton DIR/cmu/asf-amc/35/35.asf; maps every
   column of Y onto the skeleton's channel of that name; keeps the channels that vary (the
   clavicles' ry, rz and the fingers are constant, std < 1e-6 degrees: scaled to unit variance
   they would be rounding noise). Sets D. */
static int cmu_load(const char *dir) {
  static double lb[CMU_ROWS * CMU_SEQS];
  const char *sub = "cmu/lawrence-preprocessed/text";
  char path[1024], name[128];
  tplvm_parse_info err;
  FILE *f;
  int c, s, i;
  snprintf(path, sizeof path, "%s/%s/Y.txt", dir, sub);
  if (!read_numbers(path, CMU_ROWS * LAW_D, cmu_y)) goto missing;
  snprintf(path, sizeof path, "%s/%s/lbls.txt", dir, sub);
  if (!read_numbers(path, CMU_ROWS * CMU_SEQS, lb)) goto missing;
  for (s = 0; s < CMU_SEQS; ++s) {
    cmu_start[s] = -1;
    cmu_len[s] = 0;
    for (i = 0; i < CMU_ROWS; ++i)
      if (lb[i * CMU_SEQS + s] > 0.5) {
        if (cmu_start[s] < 0) cmu_start[s] = i;
        if (i != cmu_start[s] + cmu_len[s]++) {
          fprintf(stderr, "topology_fig2: %s: column %d's rows are not contiguous\n", path, s + 1);
          return 0;
        }
      }
  }
  snprintf(path, sizeof path, "%s/cmu/asf-amc/35/35.asf", dir);
  if (tplvm_asf_load_file(NULL, path, &cmu_sk, &err) != TPLVM_OK) {
    fprintf(stderr, "topology_fig2: %s: line %d: %s\n", path, err.line, err.what);
    return 0;
  }
  cmu_lfoot = tplvm_motion_find_joint(cmu_sk, "lfoot"); /* the ankles (a joint sits at its */
  cmu_rfoot = tplvm_motion_find_joint(cmu_sk, "rfoot"); /* bone's start) */
  snprintf(path, sizeof path, "%s/%s/channel_names.txt", dir, sub);
  if (cmu_sk->n_channels != LAW_D || cmu_lfoot < 0 || cmu_rfoot < 0 || !(f = fopen(path, "r")))
    goto missing;
  for (c = 0; c < LAW_D; ++c) { /* "bone.rx": bone's XROT channel, "root.tx": XPOS */
    char *dot;
    int j, k = 0;
    tplvm_channel ch;
    if (fscanf(f, "%127s", name) != 1 || !(dot = strchr(name, '.'))) break;
    *dot = 0;
    if ((j = tplvm_motion_find_joint(cmu_sk, name)) < 0 || (dot[1] != 't' && dot[1] != 'r') ||
        dot[2] < 'x' || dot[2] > 'z')
      break;
    ch = (tplvm_channel)((dot[1] == 't' ? TPLVM_CH_XPOS : TPLVM_CH_XROT) + (dot[2] - 'x'));
    while (k < cmu_sk->joints[j].n_channels && cmu_sk->joints[j].channel[k] != ch) ++k;
    if (k == cmu_sk->joints[j].n_channels) break;
    cmu_col[c] = cmu_sk->joints[j].first_channel + k;
  }
  fclose(f);
  if (c < LAW_D) {
    fprintf(stderr, "topology_fig2: %s: channel %d is not one of 35.asf's\n", path, c + 1);
    return 0;
  }
  for (c = 0, D = 0; c < LAW_D; ++c) {
    double m = 0.0, v = 0.0;
    for (i = 0; i < CMU_ROWS; ++i) m += cmu_y[i * LAW_D + c] / CMU_ROWS;
    for (i = 0; i < CMU_ROWS; ++i) v += (cmu_y[i * LAW_D + c] - m) * (cmu_y[i * LAW_D + c] - m);
    if (v / CMU_ROWS > 1e-12) cmu_keep[D++] = c;
  }
  return 1;
missing:
  fprintf(stderr, "topology_fig2: cannot read the CMU subject-35 files under %s (%s)\n", dir, path);
  return 0;
}

/* Heel strikes and phase of one whole take, as both CMU paths use them: strikes from the
   ankle heights hl, hr (tplvm_detect_contacts; the take's frame 0 only says that it starts
   low, and is no strike), the phase by Fourier analysis of the n x D features f, turned so
   that the left strikes lie at phase 0 on average (the generator's convention). */
static tplvm_result strikes_and_phase(int n, const double *f, const double *hl,
                                      const double *hr, int *lc, int *rc, double *ph,
                                      double *per) {
  double cm = 0.0, sm = 0.0, rot;
  tplvm_result r;
  int k;
  if ((r = tplvm_detect_contacts(n, hl, 1, CMU_LEVEL, CMU_HALF, lc, NULL)) != TPLVM_OK ||
      (r = tplvm_detect_contacts(n, hr, 1, CMU_LEVEL, CMU_HALF, rc, NULL)) != TPLVM_OK ||
      (r = tplvm_phase_fourier(n, D, f, (size_t)D, ph, per)) != TPLVM_OK)
    return r;
  lc[0] = rc[0] = 0;
  for (k = 0; k < n; ++k)
    if (lc[k]) {
      cm += cos(ph[k]);
      sm += sin(ph[k]);
    }
  rot = cm != 0.0 || sm != 0.0 ? atan2(sm, cm) : 0.0;
  for (k = 0; k < n; ++k) ph[k] = fmod(fmod(ph[k] - rot, GAIT_TWO_PI) + GAIT_TWO_PI, GAIT_TWO_PI);
  return TPLVM_OK;
}

/* nseq_ lbls columns cols[s] of activity acts[s], the first maxf frames of each. Each whole
   sequence gives: the ankle heights (each row put into 35.asf's channel layout, tplvm_fk, the
   lfoot and rfoot joints' y) and from them the heel strikes (tplvm_detect_contacts; a
   sequence's frame 0 only says that it starts low, and is no strike); the phase (Fourier, on
   the model's channels), turned so that the left strikes lie at phase 0 on average (the
   generator's convention). Then the first maxf frames are kept. Prints a line per sequence. */
static int cmu_make(int nseq_, const int *cols, const int *acts, int maxf) {
  static double full[200 * LAW_D], ph[200], hl[200], hr[200];
  double rc_c = 0.0, rc_s = 0.0;
  int s, c, n_rc = 0;
  nseq = nseq_;
  N = 0;
  for (s = 0; s < nseq; ++s) {
    const double *rows = cmu_y + (size_t)cmu_start[cols[s]] * LAW_D;
    int n = cmu_len[cols[s]], m = n < maxf ? n : maxf, lc[200], rc[200], k, nl = 0, nr = 0;
    double per, frame[LAW_D], pos[3 * 64], rm[9 * 64];
    tplvm_result r;
    if (n > 200 || N + m > NMAX || cmu_sk->n_joints > 64) return 0;
    for (k = 0; k < n; ++k) {
      for (c = 0; c < LAW_D; ++c) frame[cmu_col[c]] = rows[k * LAW_D + c];
      if (tplvm_fk(cmu_sk, frame, pos, rm) != TPLVM_OK) return 0;
      hl[k] = pos[3 * cmu_lfoot + 1]; /* Y up */
      hr[k] = pos[3 * cmu_rfoot + 1];
    }
    /* the model's channels: ground-plane position (tx, tz) and heading (ry) as per-frame
       differences (as gpdm_walk_run --cmu), so that where and which way the subject walks
       does not matter; the first frame repeats the second's */
    memcpy(full, rows, sizeof(double) * n * LAW_D);
    for (k = n - 1; k >= 1; --k) {
      double dh = full[k * LAW_D + 4] - full[(k - 1) * LAW_D + 4];
      full[k * LAW_D] -= full[(k - 1) * LAW_D];
      full[k * LAW_D + 2] -= full[(k - 1) * LAW_D + 2];
      full[k * LAW_D + 4] = dh - 360.0 * floor((dh + 180.0) / 360.0);
    }
    full[0] = full[LAW_D];
    full[2] = full[LAW_D + 2];
    full[4] = full[LAW_D + 4];
    for (k = 0; k < n; ++k)
      for (c = 0; c < D; ++c) full[k * D + c] = full[k * LAW_D + cmu_keep[c]]; /* in place */
    if ((r = strikes_and_phase(n, full, hl, hr, lc, rc, ph, &per)) != TPLVM_OK) {
      fprintf(stderr, "topology_fig2: 35_%02d: %s\n", cmu_trial(cols[s]), tplvm_result_string(r));
      return 0;
    }
    memcpy(y + (size_t)N * D, full, sizeof(double) * m * D);
    for (k = 0; k < m; ++k) {
      phase[N + k] = ph[k];
      lcon[N + k] = lc[k];
      rcon[N + k] = rc[k];
      act_of[N + k] = acts[s];
      nl += lc[k];
      nr += rc[k];
      if (rc[k]) {
        rc_c += cos(ph[k]);
        rc_s += sin(ph[k]);
        ++n_rc;
      }
    }
    lens[s] = m;
    first[s] = N;
    seq_act[s] = acts[s];
    N += m;
    printf("    35_%02d (%s): %3d of %3d frames, Fourier period %.1f frames, %d left and %d right "
           "heel strikes kept\n", cmu_trial(cols[s]), acts[s] ? "jog" : "walk", m, n, per, nl, nr);
  }
  if (n_rc)
    printf("    right strikes at phase %.2f pi on average (resultant length %.2f; the left ones "
           "are at 0 by construction)\n", fmod(atan2(rc_s, rc_c) / GAIT_PI + 2.0, 2.0),
           sqrt(rc_c * rc_c + rc_s * rc_s) / n_rc);
  finish_data();
  return 1;
}

/* ---- the CMU BVH set (--cmu DIR, model (g)) ---------------------------------------------- */
#define BVH_G_WALKS 10
#define BVH_G_SEQS 21
#define BVH_G_FRAMES 40 /* kept of each take (30 Hz), from its middle: 1-2 gait cycles */

/* Walks of subjects 2, 7, 8 and 12 and runs of subjects 2 and 9: every walk and run of the
   BVH folder (the paper's larger set: about one cycle of each of 9 walks and 10 runs by
   different subjects). */
static const char *const bvh_g_names[BVH_G_SEQS] = {
    "02/02_01", "02/02_02", "07/07_01", "07/07_02", "07/07_03", "08/08_01", "08/08_02",
    "08/08_03", "12/12_01", "12/12_02", "02/02_03", "09/09_01", "09/09_02", "09/09_03",
    "09/09_04", "09/09_05", "09/09_06", "09/09_07", "09/09_08", "09/09_09", "09/09_10"};

/* DIR/cmu/bvh/NAME.bvh at 30 Hz: frames 9, 13, 17, ... of the 120 Hz take (frame 0 of these
   files is a T-pose, and the next few blend out of it). NULL, with a message, when it cannot
   be read. */
static tplvm_motion *bvh_take(const char *dir, const char *name) {
  char path[1024];
  tplvm_motion *m = NULL;
  tplvm_parse_info err;
  int t, nc;
  snprintf(path, sizeof path, "%s/cmu/bvh/%s.bvh", dir, name);
  if (tplvm_bvh_load_file(NULL, path, &m, &err) != TPLVM_OK) {
    fprintf(stderr, "topology_fig2: cannot read %s (line %d: %s)\n", path, err.line,
            err.what ? err.what : "");
    return NULL;
  }
  nc = m->n_channels;
  for (t = 0; 9 + 4 * t < m->n_frames; ++t)
    memmove(m->motion + (size_t)t * nc, m->motion + (size_t)(9 + 4 * t) * nc,
            (size_t)nc * sizeof(double));
  m->n_frames = t;
  m->frame_time *= 4.0;
  return m;
}

/* Model (g)'s data from the BVH set: the features of tplvm_features (heading-invariant root,
   normalised) without the eyes' and fingers' channels, D = 67; each whole take gives the ankle
   heights (tplvm_fk, joints lFoot and rFoot, y up) above a local floor (the lower ankle's
   lowest point within BVH_FLOOR frames: the floor of these takes drifts by several cm, more
   than a walk lifts its planted foot), the heel strikes and the phase (strikes_and_phase);
   then BVH_G_FRAMES frames from the middle of the take are kept. */
#define BVH_FLOOR 15
static int bvh_make(const char *dir) {
  static double full[256 * DMAX], ph[256], hl[256], hr[256], fl[256], pos[3 * 64], rm[9 * 64];
  static unsigned char drop[512];
  tplvm_motion *mo[BVH_G_SEQS];
  tplvm_features *fe = NULL;
  tplvm_features_desc fd;
  tplvm_result r;
  int s, j, c, k, ok = 0, lf, rf, loaded = 0;
  for (s = 0; s < BVH_G_SEQS; ++s, ++loaded)
    if (!(mo[s] = bvh_take(dir, bvh_g_names[s]))) goto done;
  lf = tplvm_motion_find_joint(mo[0], "lFoot");
  rf = tplvm_motion_find_joint(mo[0], "rFoot");
  if (lf < 0 || rf < 0 || mo[0]->n_joints > 64 || mo[0]->n_channels > 512) {
    fprintf(stderr, "topology_fig2: the BVH skeleton has no lFoot / rFoot or is too large\n");
    goto done;
  }
  memset(drop, 0, sizeof drop);
  for (j = 0; j < mo[0]->n_joints; ++j) {
    const char *nm = mo[0]->joints[j].name;
    int d = strstr(nm, "Eye") || strstr(nm, "Thumb") || strstr(nm, "Index") ||
            strstr(nm, "Mid") || strstr(nm, "Ring") || strstr(nm, "Pinky");
    for (c = 0; c < mo[0]->joints[j].n_channels; ++c)
      drop[mo[0]->joints[j].first_channel + c] = (unsigned char)d;
  }
  memset(&fd, 0, sizeof fd);
  fd.drop = drop;
  if ((r = tplvm_features_create(NULL, &fd, BVH_G_SEQS, (const tplvm_motion *const *)mo, &fe)) !=
          TPLVM_OK ||
      (D = tplvm_features_dim(fe)) > DMAX) {
    fprintf(stderr, "topology_fig2: BVH features: %s\n", tplvm_result_string(r));
    goto done;
  }
  nseq = BVH_G_SEQS;
  N = 0;
  for (s = 0; s < nseq; ++s) {
    const tplvm_motion *m = mo[s];
    int n = m->n_frames, keep = n < BVH_G_FRAMES ? n : BVH_G_FRAMES, at = (n - keep) / 2;
    int lc[256], rc[256], nl = 0, nr = 0, act = s >= BVH_G_WALKS;
    double per;
    if (n > 256 || N + keep > NMAX) {
      fprintf(stderr, "topology_fig2: %s: %d frames, more than this program holds\n",
              bvh_g_names[s], n);
      goto done;
    }
    for (k = 0; k < n; ++k) {
      if ((r = tplvm_fk(m, m->motion + (size_t)k * m->n_channels, pos, rm)) != TPLVM_OK) {
        fprintf(stderr, "topology_fig2: %s: %s\n", bvh_g_names[s], tplvm_result_string(r));
        goto done;
      }
      hl[k] = pos[3 * lf + 1];
      hr[k] = pos[3 * rf + 1];
    }
    for (k = 0; k < n; ++k) { /* the floor under frame k, then the heights above it */
      int a = k - BVH_FLOOR < 0 ? 0 : k - BVH_FLOOR, b = k + BVH_FLOOR >= n ? n - 1 : k + BVH_FLOOR;
      double lo = HUGE_VAL;
      for (j = a; j <= b; ++j) lo = fmin(lo, fmin(hl[j], hr[j]));
      fl[k] = lo;
    }
    for (k = 0; k < n; ++k) {
      hl[k] -= fl[k];
      hr[k] -= fl[k];
    }
    if ((r = tplvm_features_encode(fe, m, full, (size_t)D)) != TPLVM_OK ||
        (r = strikes_and_phase(n, full, hl, hr, lc, rc, ph, &per)) != TPLVM_OK) {
      fprintf(stderr, "topology_fig2: %s: %s\n", bvh_g_names[s], tplvm_result_string(r));
      goto done;
    }
    memcpy(y + (size_t)N * D, full + (size_t)at * D, sizeof(double) * keep * D);
    for (k = 0; k < keep; ++k) {
      phase[N + k] = ph[at + k];
      lcon[N + k] = lc[at + k];
      rcon[N + k] = rc[at + k];
      act_of[N + k] = act;
      nl += lc[at + k];
      nr += rc[at + k];
    }
    lens[s] = keep;
    first[s] = N;
    seq_act[s] = act;
    N += keep;
    printf("    %s (%s): frames %d-%d of %d (30 Hz), Fourier period %.1f frames, %d left and %d "
           "right heel strikes kept\n", bvh_g_names[s] + 3, act ? "run" : "walk", at,
           at + keep - 1, n, per, nl, nr);
  }
  finish_data();
  ok = 1;
done:
  if (fe) tplvm_features_destroy(fe);
  for (s = 0; s < loaded; ++s) tplvm_motion_destroy(mo[s]);
  return ok;
}

/* Circular correlation of two angle arrays as the mean resultant length of their difference
   (or sum, for an angle that runs the other way): 1 when a = +-b + constant, near 0 when
   unrelated. (The Jammalamadaka-SenGupta coefficient is unreliable for near-uniform angles
   such as a gait phase, whose mean direction is undefined.) */
static double circ_corr(int n, const double *a, const double *b) {
  double cm = 0, sm = 0, cp = 0, sp = 0, rm, rp;
  int i;
  for (i = 0; i < n; ++i) {
    cm += cos(a[i] - b[i]);
    sm += sin(a[i] - b[i]);
    cp += cos(a[i] + b[i]);
    sp += sin(a[i] + b[i]);
  }
  rm = sqrt(cm * cm + sm * sm) / n;
  rp = sqrt(cp * cp + sp * sp) / n;
  return rm > rp ? rm : rp;
}

/* Starting latent of the topology models: (cos phase, sin phase, c), c the principal component
   (of the scaled data, unit variance) least correlated with cos and sin of the phase. */
static int circle_start(void) {
  tplvm_gplvm_desc pd;
  tplvm_gplvm *pm;
  static double pca[NMAX * Q];
  double best = 1e300;
  int i, c, pick = Q - 1;
  memset(&pd, 0, sizeof pd);
  pd.n = N;
  pd.d = D;
  pd.q = Q;
  pd.y = y;
  pd.scale_data = 1;
  if (tplvm_gplvm_create(NULL, &pd, &pm) != TPLVM_OK) return 0;
  tplvm_gplvm_latent(pm, pca, Q);
  tplvm_gplvm_destroy(pm);
  for (c = 0; c < Q; ++c) { /* squared correlations with cos and sin (PCA columns: mean 0) */
    double sc = 0, ss = 0, sx = 0, cc = 0, s2 = 0, r;
    for (i = 0; i < N; ++i) {
      sx += pca[i * Q + c] * pca[i * Q + c];
      sc += pca[i * Q + c] * cphase[i];
      ss += pca[i * Q + c] * sphase[i];
      cc += cphase[i] * cphase[i];
      s2 += sphase[i] * sphase[i];
    }
    r = sc * sc / (sx * cc + 1e-300) + ss * ss / (sx * s2 + 1e-300);
    if (r < best) { best = r; pick = c; }
  }
  for (i = 0; i < N; ++i) {
    xinit[i * Q] = cphase[i];
    xinit[i * Q + 1] = sphase[i];
    xinit[i * Q + 2] = pca[i * Q + pick];
  }
  return 1;
}

typedef struct figures {
  double circ, circ_raw, trans, spread;
} figures;

static figures measure(const double *x) {
  figures fg;
  double c0 = 0, c1 = 0, c2 = 0, v0 = 0, v1 = 0, ang[NMAX], raw[NMAX], sum = 0;
  int i, j, cnt = 0;
  for (i = 0; i < N; ++i) {
    c0 += x[i * Q] / N;
    c1 += x[i * Q + 1] / N;
    c2 += x[i * Q + 2] / N;
  }
  fg.spread = 0;
  for (i = 0; i < N; ++i) {
    double d0 = x[i * Q] - c0, d1 = x[i * Q + 1] - c1, d2 = x[i * Q + 2] - c2;
    fg.spread += (d0 * d0 + d1 * d1 + d2 * d2) / N;
    v0 += d0 * d0 / N;
    v1 += d1 * d1 / N;
  }
  v0 = sqrt(v0) + 1e-300;
  v1 = sqrt(v1) + 1e-300;
  for (i = 0; i < N; ++i) {
    ang[i] = atan2((x[i * Q + 1] - c1) / v1, (x[i * Q] - c0) / v0);
    raw[i] = atan2(x[i * Q + 1] - c1, x[i * Q] - c0);
  }
  fg.spread = sqrt(fg.spread);
  fg.circ = fabs(circ_corr(N, ang, phase));
  fg.circ_raw = fabs(circ_corr(N, raw, phase));
  for (i = 0; i < N; ++i) /* walk contacts against run contacts of the same foot */
    for (j = 0; j < N; ++j)
      if (tset[i] >= 0 && tset[i] == tset[j] && act_of[i] == 0 && act_of[j] == 1) {
        double d0 = x[i * Q] - x[j * Q], d1 = x[i * Q + 1] - x[j * Q + 1],
               d2 = x[i * Q + 2] - x[j * Q + 2];
        sum += sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        ++cnt;
      }
  fg.trans = cnt ? sum / cnt / fg.spread : 0.0;
  return fg;
}

/* ---- the figure: DIR/fig2.svg ----------------------------------------------------------- */
#define VG 80 /* variance grid of a view: VG x VG points */

/* What a panel of the figure shows, kept when its model is fitted ((g) changes the data). */
typedef struct panel {
  const char *title, *run_word; /* the second activity's name when it was fitted */
  int n, nseq, first[SEQ_MAX], lens[SEQ_MAX], act[SEQ_MAX];
  double x[NMAX * Q];
  int tset[NMAX], act_of[NMAX];
  double lo[Q], hi[Q], mean[Q]; /* view ranges (one scale on every axis) and the data mean */
  double var[2][VG * VG];       /* log10 variance: view 0 over (x1, x2), view 1 over (x1, x3) */
  double vmin, vmax;
  figures fg;
  int ntraj;                    /* (g) simulated: the two trajectories */
  const double *traj[2];
  int traj_act[2];              /* activity of the training frame nearest each end point */
  int walk_steps[2];            /* steps at which the walk dynamics' weight was above 0.5 */
} panel;

/* The panel of the model just fitted (latent points x): the data layout, the view ranges, and
   the pose GP's variance over both views (tplvm_gplvm_predict, the third coordinate at the
   data's mean). */
static int make_panel(panel *p, const tplvm_gplvm *model, const char *title, const double *x,
                      figures fg, int ntraj, const double *const *traj, int steps) {
  static double grid[VG * VG * Q];
  double span;
  int i, j, c, v, t;
  p->title = title;
  p->run_word = run_word;
  p->n = N;
  p->nseq = nseq;
  memcpy(p->first, first, sizeof first);
  memcpy(p->lens, lens, sizeof lens);
  memcpy(p->act, seq_act, sizeof seq_act);
  memcpy(p->x, x, sizeof(double) * N * Q);
  memcpy(p->tset, tset, sizeof(int) * N);
  memcpy(p->act_of, act_of, sizeof(int) * N);
  p->fg = fg;
  p->ntraj = ntraj;
  for (c = 0; c < Q; ++c) {
    p->lo[c] = HUGE_VAL;
    p->hi[c] = -HUGE_VAL;
    plot_range(N, x + c, Q, &p->lo[c], &p->hi[c]);
    for (t = 0; t < ntraj; ++t) plot_range(steps + 1, traj[t] + c, Q, &p->lo[c], &p->hi[c]);
    for (i = 0, p->mean[c] = 0.0; i < N; ++i) p->mean[c] += x[i * Q + c] / N;
  }
  for (t = 0; t < ntraj; ++t) p->traj[t] = traj[t];
  /* x1 and x2 on one scale (the loop's shape), x3 on its own (its ticks say how tall) */
  span = (p->hi[0] - p->lo[0] > p->hi[1] - p->lo[1] ? p->hi[0] - p->lo[0] : p->hi[1] - p->lo[1]);
  span = span * 1.12 + 1e-9;
  for (c = 0; c < Q; ++c) {
    double m = 0.5 * (p->lo[c] + p->hi[c]), sc = c < 2 ? span : (p->hi[c] - p->lo[c]) * 1.12 + 1e-9;
    p->lo[c] = m - 0.5 * sc;
    p->hi[c] = m + 0.5 * sc;
  }
  p->vmin = HUGE_VAL;
  p->vmax = -HUGE_VAL;
  for (v = 0; v < 2; ++v) {
    int cy = v ? 2 : 1, fixed = v ? 1 : 2; /* the vertical axis; the coordinate held fixed */
    for (i = 0; i < VG; ++i)
      for (j = 0; j < VG; ++j) {
        double *g = grid + (i * VG + j) * Q;
        g[0] = p->lo[0] + (j + 0.5) * (p->hi[0] - p->lo[0]) / VG;
        g[cy] = p->hi[cy] - (i + 0.5) * (p->hi[cy] - p->lo[cy]) / VG;
        g[fixed] = p->mean[fixed];
      }
    if (tplvm_gplvm_predict(model, VG * VG, grid, Q, NULL, 0, p->var[v], 0) != TPLVM_OK) {
      fprintf(stderr, "topology_fig2: the variance map of %s could not be computed\n", title);
      return 0;
    }
    for (i = 0; i < VG * VG; ++i) {
      p->var[v][i] = log10(p->var[v][i] > 1e-300 ? p->var[v][i] : 1e-300);
      if (p->var[v][i] < p->vmin) p->vmin = p->var[v][i];
      if (p->var[v][i] > p->vmax) p->vmax = p->var[v][i];
    }
  }
  return 1;
}

#define WALK_COLOUR "#1f77b4"
#define RUN_COLOUR "#d62728"
#define LEFT_COLOUR "#2ca02c"
#define RIGHT_COLOUR "#ff7f0e"
#define SIM_WALK_COLOUR "#6a3d9a"
#define SIM_RUN_COLOUR "#111111"
#define PANEL_W 590.0
#define PANEL_H 318.0
#define AX 196.0 /* axes side, px */

/* One panel at (cx, cy): title, measures, x1-x2 and x1-x3 over the variance map, colour bar. */
static void draw_panel(plot_canvas *cv, const panel *p, double cx, double cy, int simulated) {
  char line[256], lab[2][64];
  int v, s, i, t;
  plot_text_fit(cv, cx + 8, cy + 16, PANEL_W - 16, 13, PLOT_START, 1, NULL, p->title);
  if (simulated)
    snprintf(line, sizeof line, "walk weight > 0.5 at %d / %d of %d steps; end nearest a %s / "
             "a %s frame (purple / black)", p->walk_steps[0], p->walk_steps[1], G_STEPS,
             p->traj_act[0] ? p->run_word : "walk", p->traj_act[1] ? p->run_word : "walk");
  else
    snprintf(line, sizeof line, "circular correlation with the phase %.3f (raw angle %.3f); "
             "walk-%s contact distance %.3f of the spread", p->fg.circ, p->fg.circ_raw,
             p->run_word, p->fg.trans);
  plot_text_fit(cv, cx + 8, cy + 33, PANEL_W - 16, 11, PLOT_START, 0, "#333333", line);
  snprintf(lab[0], sizeof lab[0], "x1-x2, x3 fixed at %.2f (mean)", p->mean[2]);
  snprintf(lab[1], sizeof lab[1], "x1-x3, x2 fixed at %.2f (mean)", p->mean[1]);
  for (v = 0; v < 2; ++v) {
    plot_axes a;
    int cyv = v ? 2 : 1;
    plot_axes_init(&a, cv, cx + 50 + v * (AX + 58), cy + 62, AX, AX, p->lo[0], p->hi[0],
                   p->lo[cyv], p->hi[cyv]);
    plot_raster(&a, VG, VG, p->var[v], p->vmin, p->vmax, plot_viridis_r);
    for (s = 0; s < p->nseq; ++s)
      plot_polyline(&a, p->lens[s], p->x + p->first[s] * Q, Q, p->x + p->first[s] * Q + cyv, Q,
                    p->act[s] ? RUN_COLOUR : WALK_COLOUR, simulated ? 1.0 : 1.4, NULL,
                    simulated ? 0.0 : 1.0, simulated ? 0.45 : 1.0);
    if (!simulated)
      for (i = 0; i < p->n; ++i)
        if (p->tset[i] >= 0)
          plot_marker(&a, p->x[i * Q], p->x[i * Q + cyv], p->act_of[i] ? PLOT_DIAMOND : PLOT_CIRCLE,
                      p->act_of[i] ? 9.0 : 8.0, p->tset[i] == 0 ? LEFT_COLOUR : RIGHT_COLOUR, "black");
    for (t = 0; t < p->ntraj; ++t) {
      const double *tr = p->traj[t];
      const char *col = t ? SIM_RUN_COLOUR : SIM_WALK_COLOUR;
      plot_polyline(&a, G_STEPS + 1, tr, Q, tr + cyv, Q, col, 1.5, t ? "5,3" : NULL, 1.5, 1.0);
      plot_marker(&a, tr[0], tr[cyv], PLOT_SQUARE, 10, col, "white");
      plot_marker(&a, tr[G_STEPS * Q], tr[G_STEPS * Q + cyv], PLOT_CROSS, 10, col, NULL);
    }
    plot_axes_frame(&a, "x1", v ? "x3" : "x2", lab[v]);
  }
  plot_colorbar(cv, cx + 50 + 2 * AX + 58 + 12, cy + 62, 12, AX, p->vmin, p->vmax,
                plot_viridis_r, "log10 pose variance");
}

/* DIR/fig2.svg: the eight panels ((a)-(f), (g), (g) simulated) in a 2 x 4 grid under a
   legend. */
static int write_figure(const char *path, const panel *p, int np) {
  plot_canvas cv;
  plot_legend_item it[9];
  char rl[32], rc[2][48], rs[48], head[160];
  double W = 2 * PANEL_W + 20, H, top = 40, lh;
  int k;
  const char *r0 = p[0].run_word, *rg = p[np - 1].run_word, *both = strcmp(r0, rg) ? "/" : "";
  snprintf(rl, sizeof rl, "%ss%s%s%s", r0, both, *both ? rg : "", *both ? "s" : "");
  snprintf(rc[0], sizeof rc[0], "left contact, %s%s%s", r0, both, *both ? rg : "");
  snprintf(rc[1], sizeof rc[1], "right contact, %s%s%s", r0, both, *both ? rg : "");
  snprintf(rs, sizeof rs, "(g) simulated from a %s frame", rg);
  it[0].label = "walks"; it[0].colour = WALK_COLOUR; it[0].width = 2; it[0].dash = NULL; it[0].shape = -1; it[0].stroke = NULL;
  it[1] = it[0]; it[1].label = rl; it[1].colour = RUN_COLOUR;
  it[2].label = "left contact, walk"; it[2].colour = LEFT_COLOUR; it[2].width = 0; it[2].dash = NULL; it[2].shape = PLOT_CIRCLE; it[2].stroke = "black";
  it[3] = it[2]; it[3].label = "right contact, walk"; it[3].colour = RIGHT_COLOUR;
  it[4] = it[2]; it[4].label = rc[0]; it[4].shape = PLOT_DIAMOND;
  it[5] = it[4]; it[5].label = rc[1]; it[5].colour = RIGHT_COLOUR;
  it[6] = it[0]; it[6].label = "(g) simulated from a walk frame"; it[6].colour = SIM_WALK_COLOUR;
  it[7] = it[6]; it[7].label = rs; it[7].colour = SIM_RUN_COLOUR; it[7].dash = "5,3";
  it[8] = it[2]; it[8].label = "start (square), end (cross)"; it[8].colour = "#777777"; it[8].shape = PLOT_SQUARE; it[8].stroke = NULL;
  lh = plot_legend(NULL, 10, top, W - 20, it, 9, 11);
  H = top + lh + 8 + ((np + 1) / 2) * PANEL_H + 36;
  if (!plot_open(&cv, path, W, H)) return 0;
  snprintf(head, sizeof head, "Fig. 2: latent spaces of walks and %s, each beside its height x3, "
           "over the pose GP's variance", rl);
  plot_text_fit(&cv, 10, 24, W - 20, 15, PLOT_START, 1, NULL, head);
  plot_legend(&cv, 10, top, W - 20, it, 9, 11);
  for (k = 0; k < np; ++k)
    draw_panel(&cv, &p[k], 10 + (k % 2) * PANEL_W, top + lh + 8 + (k / 2) * PANEL_H, k == 7);
  plot_text_wrap(&cv, 10, H - 24, W - 20, 11, 14, PLOT_START, "#333333",
                "Background: log10 of the pose GP's predictive variance (tplvm_gplvm_predict, "
                "normalised units, without noise) over each view's plane, the third latent "
                "coordinate fixed at the data's mean; yellow = certain. x1 and x2 share a scale; "
                "x3 has its own.");
  return plot_close(&cv);
}

/* Eq. 5's locally linear prior at latent points x, (1/sigma^2) sum_c |x_c - W_c x_c|^2 over
   the dimensions with weights (nbr[c] non-NULL), as the model's objective adds it. */
static double ll_term(const double *x, const int *const *nbr, const double *const *w) {
  double s = 0.0;
  int c, i, a;
  for (c = 0; c < Q; ++c)
    for (i = 0; nbr[c] && i < N; ++i) {
      double r = x[i * Q + c];
      for (a = 0; a < KNN; ++a) r -= w[c][i * KNN + a] * x[nbr[c][i * KNN + a] * Q + c];
      s += r * r;
    }
  return s / LL_SIGMA2;
}

/* LLE weights for one dimension: the poses or a phase feature, optionally + transitions. With
   transitions the features are scaled by 1 / sqrt(2 m), m the largest squared feature distance
   between two frames of one transition set, so that the centred transition covariance (1 for a
   non-member neighbour of a transition frame, about 0 for its set partners) outweighs the
   feature distances between set partners: each transition frame's neighbours are then its set
   partners, the other activity's contacts included. */
static int lle_dim(const double *feat, int dim, int with_trans, double reg, int *nbr, double *w) {
  static double fs[NMAX * DMAX];
  tplvm_lle_cov cov;
  double mx = 0.0, sc = 1.0;
  int i, j, e;
  if (with_trans) {
    for (i = 0; i < N; ++i)
      for (j = 0; j < i; ++j)
        if (tset[i] >= 0 && tset[i] == tset[j]) {
          double dd = 0.0;
          for (e = 0; e < dim; ++e)
            dd += (feat[i * dim + e] - feat[j * dim + e]) * (feat[i * dim + e] - feat[j * dim + e]);
          if (dd > mx) mx = dd;
        }
    if (mx > 0.0) sc = 1.0 / sqrt(2.0 * mx);
  }
  for (i = 0; i < N * dim; ++i) fs[i] = feat[i] * sc;
  memset(&cov, 0, sizeof cov);
  cov.node[0].type = TPLVM_COV_EUCLIDEAN;
  cov.node[0].f = fs;
  cov.node[0].ldf = (size_t)dim;
  cov.node[0].dim = dim;
  cov.n_nodes = 1;
  if (with_trans) { /* Eq. 6 added to the pose/phase covariance (Sec. 4.3) */
    cov.node[1].type = TPLVM_COV_TRANSITION_CENTRED;
    cov.node[1].t = tcycle;
    cov.node[1].set = tset;
    cov.node[1].beta = 50.0;
    cov.node[2].type = TPLVM_COV_SUM;
    cov.node[2].a = 0;
    cov.node[2].b = 1;
    cov.n_nodes = 3;
  }
  return tplvm_lle_weights(NULL, N, &cov, KNN, reg, nbr, w) == TPLVM_OK;
}

/* Back-constraint kernel matrix: an RBF on the features; with_trans: gated off at the
   transition frames, + Eq. 9 / n_t. */
static int bc_dim(const double *feat, int dim, double inv_width, int with_trans, double *k) {
  tplvm_kernel rbf;
  int i, nt = 0;
  tplvm_kernel_init(&rbf);
  tplvm_kernel_add_rbf(&rbf, 1.0, inv_width, NULL);
  if (tplvm_kernel_matrix(NULL, &rbf, N, dim, feat, (size_t)dim, k, N) != TPLVM_OK) return 0;
  if (with_trans) {
    double s[NMAX], *kt = (double *)malloc(sizeof(double) * N * N);
    double *gt = (double *)malloc(sizeof(double) * N * N);
    int set[NMAX], ok;
    if (!kt || !gt) {
      free(kt);
      free(gt);
      return 0;
    }
    for (i = 0; i < N; ++i)
      if (tset[i] >= 0) {
        s[nt] = tcycle[i];
        set[nt++] = tset[i];
      }
    ok = tplvm_transition_similarity(N, tcycle, nt, s, set, 200.0, kt, N) == TPLVM_OK &&
         tplvm_transition_gate(N, tcycle, nt, s, 200.0, gt, N) == TPLVM_OK;
    if (ok) /* Sec. 4.3: kernels multiply and add */
      for (i = 0; i < N * N; ++i) k[i] = k[i] * gt[i] + kt[i] / nt;
    free(kt);
    free(gt);
    if (!ok) return 0;
  }
  return 1;
}

/* Model (g): simulate the fitted hybrid from frame x0i (its training latent point), print the
   mixture weights every 25 steps, the activities visited (weight > 0.5 at some step), the
   steps each activity dominated and the activity of the training frame nearest the final
   point. xs: (G_STEPS + 1) x Q. */
static int simulate_g(const tplvm_gplvm *model, const double *x, double spread, int x0i,
                      const char *label, double *xs, int *final_act, int *walk_steps) {
  static double wts[G_STEPS * 2];
  int t, i, a, best = 0, dom[2] = {0, 0}, visit[2] = {0, 0}, first_[2] = {-1, -1};
  double bd = 1e300;
  tplvm_result r = tplvm_gplvm_simulate(model, x + (size_t)x0i * Q, G_STEPS, NULL, xs, wts);
  if (r < 0) {
    fprintf(stderr, "topology_fig2: simulate: %s\n", tplvm_result_string(r));
    return 0;
  }
  printf("  (g) simulated from %s (frame %d, x = %.3f %.3f %.3f), %d steps, mixture mean:\n",
         label, x0i, x[x0i * Q], x[x0i * Q + 1], x[x0i * Q + 2], G_STEPS);
  printf("    step   w_walk  w_%s   x1      x2      x3\n", run_word);
  for (t = 0; t < G_STEPS; ++t) {
    for (a = 0; a < 2; ++a)
      if (wts[t * 2 + a] > 0.5) {
        visit[a] = 1;
        ++dom[a];
        if (first_[a] < 0) first_[a] = t;
      }
    if (t <= 10 || t % 25 == 0 || t == G_STEPS - 1)
      printf("    %4d   %.3f   %.3f  %7.3f %7.3f %7.3f\n", t, wts[t * 2], wts[t * 2 + 1],
             xs[t * Q], xs[t * Q + 1], xs[t * Q + 2]);
  }
  for (i = 0; i < N; ++i) {
    double d0 = xs[G_STEPS * Q] - x[i * Q], d1 = xs[G_STEPS * Q + 1] - x[i * Q + 1],
           d2 = xs[G_STEPS * Q + 2] - x[i * Q + 2], dd = d0 * d0 + d1 * d1 + d2 * d2;
    if (dd < bd) { bd = dd; best = i; }
  }
  printf("    activities visited (w > 0.5 at some step):%s%s%s; walk dominant %d steps (first "
         "at %d), %s %d steps (first at %d)\n", visit[0] ? " walk" : "", visit[1] ? " " : "",
         visit[1] ? run_word : "", dom[0], first_[0], run_word, dom[1], first_[1]);
  printf("    final point %.3g %.3g %.3g: nearest training frame %d (%s, distance %.3g = %.3g of "
         "the spread)\n", xs[G_STEPS * Q], xs[G_STEPS * Q + 1], xs[G_STEPS * Q + 2], best,
         act_of[best] ? run_word : "walk", sqrt(bd), sqrt(bd) / spread);
  *final_act = act_of[best];
  *walk_steps = dom[0];
  return 1;
}

int main(int argc, char **argv) {
  static const char *names[7] = {"a", "b", "c", "d", "e", "f", "g_hybrid"};
  static const char *titles[7] = {"(a) LL-GPDM", "(b) LL-GPDM, topology",
                                  "(c) LL-GPDM, topology and transitions",
                                  "(d) BC-GPDM, RBF mapping", "(e) BC-GPDM, topology",
                                  "(f) BC-GPDM, topology and transitions",
                                  "(g) hybrid, 3 walks + 3 runs"};
  static const double speeds[NSEQ] = {1.1, 1.5, 3.0, 3.8},
                      speeds_g[NSEQ_G] = {1.0, 1.3, 1.6, 2.8, 3.4, 4.0};
  static const int acts[NSEQ] = {0, 0, 1, 1}, acts_g[NSEQ_G] = {0, 0, 0, 1, 1, 1};
  /* --cmu: the Fig. 2 set is lbls columns 1, 2 (walks 35_01, 35_02) and 17, 18 (jogs 35_17,
     35_19); (g) takes every jog (columns 17-25) and as many walks (columns 1-9) */
  static const int cmu_cols[NSEQ] = {0, 1, 16, 17};
  static int cmu_cols_g[SEQ_MAX], cmu_acts_g[SEQ_MAX];
  static double x[NMAX * Q], xs[2][(G_STEPS + 1) * Q];
  static char title_g[64], title_sim[128];
  static panel panels[8];
  report_files rf;
  const char *report_name;
  const char *out = "out", *cmu = NULL;
  int iters = 300, m_i, c, i, g_trans = 1, nseq_g = NSEQ_G, nwalk_g = 3, g_lawrence = 0;
  int *nbr[Q];
  double *w[Q], *bck[Q];
  figures fig[7];
  double start = wall_seconds();
  char path[1024];
  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (!strcmp(argv[i], "--iters") && i + 1 < argc) iters = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--g-no-transitions")) g_trans = 0;
    else if (!strcmp(argv[i], "--g-lawrence")) g_lawrence = 1;
    else if (!strcmp(argv[i], "--cmu") && i + 1 < argc) cmu = argv[++i];
    else {
      fprintf(stderr, "usage: %s [--out DIR] [--iters K] [--g-no-transitions] [--cmu DIR "
              "[--g-lawrence]]\n", argv[0]);
      return 2;
    }
  }
  if (mkdir(out, 0777) != 0 && errno != EEXIST) {
    fprintf(stderr, "topology_fig2: cannot create %s\n", out);
    return 1;
  }
  report_name = cmu ? "topology_fig2_cmu" : "topology_fig2";
  if (!report_open(&rf, out, report_name)) {
    fprintf(stderr, "topology_fig2: cannot write the report files in %s\n", out);
    return 1;
  }
  if (cmu) {
    if (!cmu_load(cmu)) return 1;
    run_word = "jog";
    nwalk_g = g_lawrence ? CMU_G_WALKS : BVH_G_WALKS;
    nseq_g = g_lawrence ? 2 * CMU_G_WALKS : BVH_G_SEQS;
    for (i = 0; i < nseq_g && g_lawrence; ++i) {
      cmu_cols_g[i] = i < nwalk_g ? i : 16 + i - nwalk_g;
      cmu_acts_g[i] = i >= nwalk_g;
    }
    snprintf(title_g, sizeof title_g, "(g) hybrid, %d walks + %d %ss%s", nwalk_g,
             nseq_g - nwalk_g, g_lawrence ? "jog" : "run", g_lawrence ? "" : " (BVH)");
    titles[6] = title_g;
    printf("topology_fig2: CMU subject 35 (Lawrence's 30 Hz set), walks 35_01, 35_02 and jogs "
           "35_17, 35_19, at most %d frames each, %d of its 62 channels; the six models of the "
           "paper's Fig. 2, GPDM with two activities, Q = %d;\nthen (g), the hybrid of Fig. "
           "1(c), on %d walks and %d %ss (%s), simulated\n", FRAMES, D, Q, nwalk_g,
           nseq_g - nwalk_g, g_lawrence ? "jog" : "run",
           g_lawrence ? "Lawrence's set" : "the BVH set, subjects 2, 7, 8, 9 and 12");
    if (!cmu_make(NSEQ, cmu_cols, acts, FRAMES)) return 1;
  } else {
    make_data(NSEQ, speeds, acts);
  }
  if (!circle_start()) return 1;
  for (c = 0; c < Q; ++c) {
    nbr[c] = (int *)malloc(sizeof(int) * NMAX * KNN);
    w[c] = (double *)malloc(sizeof(double) * NMAX * KNN);
    bck[c] = (double *)malloc(sizeof(double) * NMAX * NMAX);
    if (!nbr[c] || !w[c] || !bck[c]) return 1;
  }
  if (!cmu)
    printf("topology_fig2: 2 walks and 2 runs from the procedural gait generator, %d frames "
           "each, %d channels; the six models of the paper's Fig. 2, GPDM with two activities, "
           "Q = %d;\nthen (g), the hybrid of Fig. 1(c), on 3 walks and 3 runs, simulated\n",
           FRAMES, D, Q);
  for (m_i = 0; m_i < 7; ++m_i) {
    tplvm_gplvm_desc desc;
    tplvm_gplvm *model;
    tplvm_lbfgs_param prm;
    tplvm_lbfgs_info rep;
    tplvm_result r;
    fit_log flog;
    int hyb = m_i == 6, topo = m_i == 1 || m_i == 2 || m_i >= 4, trans = m_i == 2 || m_i == 5;
    const int *cnbr[Q];
    const double *cw[Q], *cbk[Q];
    if (hyb) { /* (g): more data, its own phase-circle start */
      if (cmu) {
        printf("  (g): data\n");
        if (g_lawrence ? !cmu_make(nseq_g, cmu_cols_g, cmu_acts_g, CMU_G_FRAMES)
                       : !bvh_make(cmu))
          return 1;
        if (!g_lawrence) run_word = "run";
      } else {
        make_data(NSEQ_G, speeds_g, acts_g);
      }
      if (!circle_start()) return 1;
    }
    for (c = 0; c < Q; ++c) { /* per-dimension weights or mappings */
      const double *feat = (topo && c == 0) ? cphase : (topo && c == 1) ? sphase : y;
      int dim = (topo && c < 2) ? 1 : D;
      /* (a-c) LL on every dimension; (d-f) BC on every dimension; (g) BC on every dimension
         as in (f) (or (e) with --g-no-transitions) and the LL prior with weights from the
         poses on dimension 3 */
      int ll = hyb ? c == 2 : m_i < 3, bc = hyb || (m_i >= 3 && m_i < 6);
      cnbr[c] = NULL;
      cw[c] = NULL;
      cbk[c] = NULL;
      if (ll) {
        if (!lle_dim(feat, dim, trans, dim == 1 ? -1.0 : LL_REG_POSE, nbr[c], w[c]))
          return 1;
        cnbr[c] = nbr[c];
        cw[c] = w[c];
      }
      if (bc) {
        if (!bc_dim(feat, dim, dim == 1 ? BC_WIDTH_PHASE : BC_WIDTH_POSE,
                    (trans || (hyb && g_trans)) && c == 2, bck[c]))
          return 1;
        cbk[c] = bck[c];
      }
    }
    memset(&desc, 0, sizeof desc);
    desc.n = N;
    desc.d = D;
    desc.q = Q;
    desc.y = y;
    desc.scale_data = 1;
    desc.dynamics.n_sequences = nseq;
    desc.dynamics.seq_length = lens;
    desc.dynamics.seq_activity = seq_act;
    desc.dynamics.n_activities = 2;
    desc.dynamics.balanced = 1;
    if (topo) desc.x_init = xinit; /* the phase circle; (a) and (d) start from PCA */
    if (cnbr[0] || cnbr[1] || cnbr[2]) {
      desc.ll_nbr = cnbr;
      desc.ll_w = cw;
      desc.ll_k = KNN;
      desc.ll_sigma2 = LL_SIGMA2;
    }
    if (cbk[0] || cbk[1] || cbk[2]) desc.bc_k = cbk;
    if ((r = tplvm_gplvm_create(NULL, &desc, &model)) != TPLVM_OK) {
      fprintf(stderr, "topology_fig2: model %s: %s\n", names[m_i], tplvm_result_string(r));
      return 1;
    }
    tplvm_lbfgs_param_init(&prm);
    prm.max_iterations = iters;
    printf("  %s: fitting %d parameters (%d frames)\n", titles[m_i],
           tplvm_gplvm_num_params(model), N);
    fit_log_start(&flog, 100, "    ");
    r = tplvm_gplvm_fit(model, &prm, fit_log_progress, &flog, &rep);
    if (r < 0) {
      fprintf(stderr, "topology_fig2: fit %s: %s\n", names[m_i], tplvm_result_string(r));
      return 1;
    }
    fit_log_summary(&flog, r, &rep, &prm, iters == 300 ? "the default; --iters K" : "--iters K");
    tplvm_gplvm_latent(model, x, Q);
    fig[m_i] = measure(x);
    if (hyb) { /* why its objective, unlike (a)-(f)'s, can be positive */
      double ll = ll_term(x, cnbr, cw);
      printf("    objective = %.4g (locally linear prior on x3, |x3 - W x3|^2 / %g: x3 is "
             "back-constrained, so it falls slowly) %s %.4g (GPDM terms, negative as in "
             "(a)-(f))\n", ll, LL_SIGMA2, rep.fx - ll < 0 ? "-" : "+", fabs(rep.fx - ll));
    }
    printf("    circular correlation %.3f (raw angle %.3f), walk-%s contact distance %.3f of the "
           "spread\n", fig[m_i].circ, fig[m_i].circ_raw, run_word, fig[m_i].trans);
    report_measure(&rf, titles[m_i], "objective %.4g after %d iterations (%s)", rep.fx,
                   rep.iterations, r == TPLVM_STOP_MAX_ITERATIONS ? "stopped at the cap"
                                                                  : "converged");
    report_measure(&rf, titles[m_i], "circular correlation %.3f (raw angle %.3f)", fig[m_i].circ,
                   fig[m_i].circ_raw);
    report_measure(&rf, titles[m_i], "walk-%s contact distance %.3f of the spread", run_word,
                   fig[m_i].trans);
    if (!make_panel(&panels[m_i], model, titles[m_i], x, fig[m_i], 0, NULL, 0)) return 1;
    if (hyb) { /* from a walk frame (the middle walk's first) and a run frame (the middle run's) */
      const double *tr[2];
      char lab[32];
      int fa[2], ws[2];
      snprintf(lab, sizeof lab, "a %s frame", run_word);
      if (!simulate_g(model, x, fig[m_i].spread, first[nwalk_g / 2], "a walk frame", xs[0], &fa[0], &ws[0]) ||
          !simulate_g(model, x, fig[m_i].spread, first[nwalk_g + (nseq_g - nwalk_g) / 2], lab,
                      xs[1], &fa[1], &ws[1]))
        return 1;
      tr[0] = xs[0];
      tr[1] = xs[1];
      snprintf(title_sim, sizeof title_sim, "%s, simulated from a walk frame and a %s frame",
               titles[m_i], run_word);
      if (!make_panel(&panels[7], model, title_sim, x, fig[m_i], 2, tr, G_STEPS)) return 1;
      panels[7].traj_act[0] = fa[0];
      panels[7].traj_act[1] = fa[1];
      panels[7].walk_steps[0] = ws[0];
      panels[7].walk_steps[1] = ws[1];
      report_measure(&rf, title_sim, "from the walk frame: walk weight above 0.5 at %d of %d "
                     "steps, ends nearest a %s frame; from the %s frame: %d steps, ends nearest "
                     "a %s frame", ws[0], G_STEPS, fa[0] ? run_word : "walk", run_word, ws[1],
                     fa[1] ? run_word : "walk");
    }
    tplvm_gplvm_destroy(model);
  }
  printf("\nmodel                                      circular corr. (raw)  contact distance / spread\n");
  for (m_i = 0; m_i < 7; ++m_i)
    printf("%-42s %14.3f (%.3f) %14.3f\n", titles[m_i], fig[m_i].circ, fig[m_i].circ_raw,
           fig[m_i].trans);
  printf("transitions shrink the walk-%s contact distance by %.1fx (LL) and %.1fx (BC)\n",
         run_word, fig[1].trans / (fig[2].trans + 1e-300), fig[4].trans / (fig[5].trans + 1e-300));
  report_measure(&rf, "transitions shrink the walk-run contact distance", "%.1fx (LL), %.1fx (BC)",
                 fig[1].trans / (fig[2].trans + 1e-300), fig[4].trans / (fig[5].trans + 1e-300));
  snprintf(path, sizeof path, "%s/fig2%s%s.svg", out, cmu ? "_" : "", cmu ? "cmu" : "");
  if (!write_figure(path, panels, 8)) {
    fprintf(stderr, "topology_fig2: cannot write %s\n", path);
    return 1;
  }
  printf("wrote %s (the eight panels; %s.figures.tsv, %s.measures.tsv for the report page)\n",
         path, report_name, report_name);
  snprintf(path, sizeof path, "fig2%s%s.svg", cmu ? "_" : "", cmu ? "cmu" : "");
  report_figure(&rf, path, cmu ? "Fig. 2 on CMU subject 35 (and the BVH set for (g))"
                               : "Fig. 2: the topology models, and the hybrid simulated",
                "Each panel shows one model's latent space as x1-x2 beside x1-x3 (x1 and x2 on "
                "one scale, x3 on its own: read its ticks), over the log variance of its pose GP (yellow: certain). "
                "Topology (b, c, e, f) turns every sequence into a loop around the cylinder "
                "(circular correlation near 1); transitions (c, f) bring the walks' contacts "
                "(circles) onto the runs' (diamonds) of the same foot, also in height x3, so "
                "the walk-run contact distance falls. (g) is the hybrid model on three walks and "
                "three runs; below it, its simulations from a walk frame and a run frame follow "
                "the cylinder and end on training frames (their activity in the panel's "
                "second line).");
  if (!report_close(&rf)) {
    fprintf(stderr, "topology_fig2: cannot write the report files in %s\n", out);
    return 1;
  }
  printf("(%.1f s wall clock)\n", wall_seconds() - start);
  for (c = 0; c < Q; ++c) {
    free(nbr[c]);
    free(w[c]);
    free(bck[c]);
  }
  if (cmu_sk) tplvm_motion_destroy(cmu_sk);
  return 0;
}
