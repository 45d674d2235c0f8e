/* gait.h - a small procedural human-gait generator (walk and run) for the tplvm examples.

   Self-contained C99 header (also C++11); every function is `static inline` and prefixed
   gait_ (internal helpers gait_i_); no global mutable state; needs only libm.

   Model. A 22-joint skeleton (pelvis/root, spine, neck, head; per side hip, knee, ankle,
   heel, toe, toe tip, shoulder, elbow, wrist - heel, toe tip and wrist are end sites without
   channels) whose joint angles are smooth periodic functions of the gait phase phi in [0, 2pi).
   The sagittal leg curves (thigh, knee, ankle, toe) are 4-harmonic Fourier fits of 20 key
   values per cycle, one table for walking and one for running; the trunk, frontal and
   transverse curves and the arms are one or two harmonics. The right side is the left side
   half a cycle later (mirrored). Speed sets cadence and step length (hip excursion), and for
   running the stance fraction (a smooth phase warp of the tables); the style factors scale
   amplitudes. The root height is not a free curve: each frame it is solved so that the lowest
   point of the feet touches the ground (the body rests on the lower foot), except in the
   running flight windows, where it follows a smooth arc from take-off to landing with both
   feet in the air. Three scalars are fitted when a sequence is made: a pre-swing knee bump
   (walk) so that the trailing foot and the leading heel meet the ground together at the heel
   strike, an extra swing flexion (only if needed) that keeps the swing foot 1.2 cm (walk) or
   3 cm (run) clear of the ground, and the phase offset that puts the left heel strike, found
   on the generator's own curves, at phase 0 (the right one is then at pi). Plausible, not
   physically exact: the stance foot slides by up to ~10 cm walking and ~15 cm running.

   Frame and angles. World x forward, y left, z up; metres; angles in degrees. Root rotation
   R = Rz(yaw) Ry(pitch) Rx(roll): pitch + tilts forward, roll + raises the left side, yaw +
   turns left. Joints: R = Ry(flexion) Rx(abduction) Rz(rotation) relative to the parent with
   anatomical signs, the same on both sides: flex + brings the thigh / upper arm / forearm
   forward (the shank backward, the trunk and head forward), dorsi + lifts the toes, toe_ext +
   bends the toes up, abd + moves the limb away from the midline, rot + is internal rotation,
   ankle inv + lifts the medial edge, spine_bend + bends to the left, twists + turn left.
   Root translation is heading-invariant: dfwd and dlat are per-frame displacements (metres)
   along and across the (constant) heading, so speed = dfwd * fps on average. */
#ifndef GAIT_H
#define GAIT_H

#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>

#define GAIT_PI 3.14159265358979323846
#define GAIT_TWO_PI 6.28318530717958647692
#define GAIT_LEFT_STRIKE_PHASE 0.0      /* phase at which each heel strikes the ground */
#define GAIT_RIGHT_STRIKE_PHASE GAIT_PI
#define GAIT_HARMONICS 4                /* Fourier harmonics of the sagittal leg curves */
#define GAIT_KEYS 20                    /* key values per cycle they are fitted to */

typedef enum gait_activity { GAIT_WALK = 0, GAIT_RUN = 1 } gait_activity;

typedef struct gait_style {
  gait_activity activity;
  double speed;        /* m/s: walk ~0.8-1.8, run ~2.5-4.5 */
  double stride_scale; /* step length at this speed (cadence goes the other way); 1 = nominal */
  double arm_swing;    /* shoulder and elbow swing amplitude */
  double knee_lift;    /* swing knee flexion */
  double lean;         /* forward lean of pelvis and trunk */
} gait_style;          /* the four factors are dimensionless and clamped to [0.5, 1.5] */

typedef struct gait_params {
  double fps;               /* frames per second */
  int frames;               /* number of frames */
  double phase0;            /* phase of frame 0 (radians, any value; 0 = left heel strike) */
  unsigned long long seed;  /* noise seed (same seed, same sequence) */
  double noise;             /* std of Gaussian noise on the angle channels, degrees (0 = none);
                               dfwd/dlat get `noise` millimetres; the root height is solved
                               from the noisy pose, so the feet still meet the ground */
} gait_params;

/* Channels of one frame. */
enum {
  GAIT_ROOT_HEIGHT = 0, /* m, pelvis above the ground */
  GAIT_ROOT_DFWD,       /* m per frame, along the heading */
  GAIT_ROOT_DLAT,       /* m per frame, to the left of the heading */
  GAIT_ROOT_PITCH,
  GAIT_ROOT_ROLL,
  GAIT_ROOT_YAW,
  GAIT_SPINE_FLEX,
  GAIT_SPINE_BEND,
  GAIT_SPINE_TWIST,
  GAIT_NECK_FLEX,
  GAIT_NECK_TWIST,
  GAIT_HEAD_FLEX,
  GAIT_LEFT = 12,       /* first channel of the left side; add a GAIT_S_* offset */
  GAIT_RIGHT = 23,      /* first channel of the right side */
  GAIT_CHANNELS = 34,
  /* per-side channel offsets (one enum with the above, so they add without a conversion) */
  GAIT_S_HIP_FLEX = 0, GAIT_S_HIP_ABD, GAIT_S_HIP_ROT, GAIT_S_KNEE_FLEX, GAIT_S_ANKLE_DORSI,
  GAIT_S_ANKLE_INV, GAIT_S_TOE_EXT, GAIT_S_SHOULDER_FLEX, GAIT_S_SHOULDER_ABD,
  GAIT_S_SHOULDER_ROT, GAIT_S_ELBOW_FLEX, GAIT_SIDE_CHANNELS
};

/* Joints of gait_joint_positions. */
enum {
  GAIT_J_ROOT = 0, GAIT_J_SPINE, GAIT_J_NECK, GAIT_J_HEAD, GAIT_J_LEFT = 4, GAIT_J_RIGHT = 13,
  GAIT_JOINTS = 22,
  /* per-side joint offsets */
  GAIT_J_HIP = 0, GAIT_J_KNEE, GAIT_J_ANKLE, GAIT_J_HEEL, GAIT_J_TOE, GAIT_J_TOE_TIP,
  GAIT_J_SHOULDER, GAIT_J_ELBOW, GAIT_J_WRIST, GAIT_SIDE_JOINTS
};

/* compile-time checks of the layout (a negative array size fails to compile) */
typedef char gait_i_layout_check[(GAIT_RIGHT == GAIT_LEFT + GAIT_SIDE_CHANNELS &&
                                  GAIT_CHANNELS == GAIT_RIGHT + GAIT_SIDE_CHANNELS &&
                                  GAIT_J_RIGHT == GAIT_J_LEFT + GAIT_SIDE_JOINTS &&
                                  GAIT_JOINTS == GAIT_J_RIGHT + GAIT_SIDE_JOINTS) ? 1 : -1];

static inline const char *gait_channel_name(int c) {
  static const char *const names[GAIT_CHANNELS] = {
      "root_height", "root_dfwd", "root_dlat", "root_pitch", "root_roll", "root_yaw",
      "spine_flex", "spine_bend", "spine_twist", "neck_flex", "neck_twist", "head_flex",
      "l_hip_flex", "l_hip_abd", "l_hip_rot", "l_knee_flex", "l_ankle_dorsi", "l_ankle_inv",
      "l_toe_ext", "l_shoulder_flex", "l_shoulder_abd", "l_shoulder_rot", "l_elbow_flex",
      "r_hip_flex", "r_hip_abd", "r_hip_rot", "r_knee_flex", "r_ankle_dorsi", "r_ankle_inv",
      "r_toe_ext", "r_shoulder_flex", "r_shoulder_abd", "r_shoulder_rot", "r_elbow_flex"};
  return (c >= 0 && c < GAIT_CHANNELS) ? names[c] : "";
}

static inline const char *gait_joint_name(int j) {
  static const char *const names[GAIT_JOINTS] = {
      "root", "spine", "neck", "head",
      "l_hip", "l_knee", "l_ankle", "l_heel", "l_toe", "l_toe_tip", "l_shoulder", "l_elbow",
      "l_wrist",
      "r_hip", "r_knee", "r_ankle", "r_heel", "r_toe", "r_toe_tip", "r_shoulder", "r_elbow",
      "r_wrist"};
  return (j >= 0 && j < GAIT_JOINTS) ? names[j] : "";
}

static inline void gait_default_style(gait_activity a, double speed, gait_style *s) {
  if (!s) return;
  s->activity = a;
  s->speed = speed;
  s->stride_scale = s->arm_swing = s->knee_lift = s->lean = 1.0;
}

static inline double gait_i_clamp(double x, double lo, double hi) {
  return x < lo ? lo : (x > hi ? hi : x);
}

/* Steps per second (a cycle is two steps): walk ~1.75-2.0, run ~2.6-3.0 over the nominal
   speed ranges, divided by stride_scale (longer steps at the same speed, fewer of them) and
   kept within walk 1.5-2.3, run 2.3-3.5. */
static inline double gait_cadence(const gait_style *s) {
  int run = s->activity == GAIT_RUN;
  double base = run ? 2.6 + 0.2 * (s->speed - 2.5) : 1.75 + 0.25 * (s->speed - 0.8);
  base = run ? gait_i_clamp(base, 2.4, 3.2) : gait_i_clamp(base, 1.6, 2.1);
  base /= gait_i_clamp(s->stride_scale, 0.5, 1.5);
  return run ? gait_i_clamp(base, 2.3, 3.5) : gait_i_clamp(base, 1.5, 2.3);
}

/* ---- forward kinematics ------------------------------------------------------------------ */

/* R = R * rotation about axis (0 x, 1 y, 2 z) by deg degrees. */
static inline void gait_i_turn(double *R, int axis, double deg) {
  double a = deg * (GAIT_PI / 180.0), c = cos(a), s = sin(a), T[9];
  int i, j, k;
  double M[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  int u = (axis + 1) % 3, v = (axis + 2) % 3; /* rotation in the (u, v) plane */
  M[u * 3 + u] = c;
  M[u * 3 + v] = -s;
  M[v * 3 + u] = s;
  M[v * 3 + v] = c;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) {
      double t = 0;
      for (k = 0; k < 3; ++k) t += R[i * 3 + k] * M[k * 3 + j];
      T[i * 3 + j] = t;
    }
  memcpy(R, T, sizeof T);
}

/* out = p + R (x, y, z) */
static inline void gait_i_place(const double *p, const double *R, double x, double y, double z,
                                double *out) {
  int i;
  for (i = 0; i < 3; ++i) out[i] = p[i] + R[i * 3] * x + R[i * 3 + 1] * y + R[i * 3 + 2] * z;
}

/* World positions (metres; x forward, y left, z up; the pelvis at (0, 0, root_height)) of the
   GAIT_JOINTS joints for one frame of channels. Segment lengths of a ~1.75 m adult. The
   root translation channels dfwd/dlat are not used (they are differences between frames). */
static inline void gait_joint_positions(const double *ch, double *xyz) {
  double R0[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, Rs[9], Rn[9], R[9];
  double *root = xyz + 3 * GAIT_J_ROOT, *spine = xyz + 3 * GAIT_J_SPINE;
  int side;
  root[0] = root[1] = 0.0;
  root[2] = ch[GAIT_ROOT_HEIGHT];
  gait_i_turn(R0, 2, ch[GAIT_ROOT_YAW]);
  gait_i_turn(R0, 1, ch[GAIT_ROOT_PITCH]);
  gait_i_turn(R0, 0, ch[GAIT_ROOT_ROLL]);
  gait_i_place(root, R0, 0, 0, 0.10, spine);
  memcpy(Rs, R0, sizeof Rs);
  gait_i_turn(Rs, 1, ch[GAIT_SPINE_FLEX]);
  gait_i_turn(Rs, 0, -ch[GAIT_SPINE_BEND]);
  gait_i_turn(Rs, 2, ch[GAIT_SPINE_TWIST]);
  gait_i_place(spine, Rs, 0, 0, 0.42, xyz + 3 * GAIT_J_NECK);
  memcpy(Rn, Rs, sizeof Rn);
  gait_i_turn(Rn, 1, ch[GAIT_NECK_FLEX]);
  gait_i_turn(Rn, 2, ch[GAIT_NECK_TWIST]);
  gait_i_place(xyz + 3 * GAIT_J_NECK, Rn, 0, 0, 0.12, xyz + 3 * GAIT_J_HEAD);
  for (side = 0; side < 2; ++side) {
    const double *c = ch + (side ? GAIT_RIGHT : GAIT_LEFT);
    double *j = xyz + 3 * (side ? GAIT_J_RIGHT : GAIT_J_LEFT);
    double m = side ? -1.0 : 1.0; /* mirror: lateral axis and the signs of abd/rot/inv */
    double Rt[9];
    /* leg */
    gait_i_place(root, R0, 0, m * 0.09, -0.06, j + 3 * GAIT_J_HIP);
    memcpy(R, R0, sizeof R);
    gait_i_turn(R, 1, -c[GAIT_S_HIP_FLEX]);
    gait_i_turn(R, 0, m * c[GAIT_S_HIP_ABD]);
    gait_i_turn(R, 2, -m * c[GAIT_S_HIP_ROT]);
    gait_i_place(j + 3 * GAIT_J_HIP, R, 0, 0, -0.44, j + 3 * GAIT_J_KNEE);
    gait_i_turn(R, 1, c[GAIT_S_KNEE_FLEX]);
    gait_i_place(j + 3 * GAIT_J_KNEE, R, 0, 0, -0.43, j + 3 * GAIT_J_ANKLE);
    gait_i_turn(R, 1, -c[GAIT_S_ANKLE_DORSI]);
    gait_i_turn(R, 0, -m * c[GAIT_S_ANKLE_INV]);
    gait_i_place(j + 3 * GAIT_J_ANKLE, R, -0.06, 0, -0.07, j + 3 * GAIT_J_HEEL);
    gait_i_place(j + 3 * GAIT_J_ANKLE, R, 0.13, 0, -0.07, j + 3 * GAIT_J_TOE);
    memcpy(Rt, R, sizeof Rt);
    gait_i_turn(Rt, 1, -c[GAIT_S_TOE_EXT]);
    gait_i_place(j + 3 * GAIT_J_TOE, Rt, 0.06, 0, 0, j + 3 * GAIT_J_TOE_TIP);
    /* arm, hanging from the upper spine */
    gait_i_place(spine, Rs, 0, m * 0.18, 0.36, j + 3 * GAIT_J_SHOULDER);
    memcpy(R, Rs, sizeof R);
    gait_i_turn(R, 1, -c[GAIT_S_SHOULDER_FLEX]);
    gait_i_turn(R, 0, m * c[GAIT_S_SHOULDER_ABD]);
    gait_i_turn(R, 2, -m * c[GAIT_S_SHOULDER_ROT]);
    gait_i_place(j + 3 * GAIT_J_SHOULDER, R, 0, 0, -0.29, j + 3 * GAIT_J_ELBOW);
    gait_i_turn(R, 1, -c[GAIT_S_ELBOW_FLEX]);
    gait_i_place(j + 3 * GAIT_J_ELBOW, R, 0, 0, -0.26, j + 3 * GAIT_J_WRIST);
  }
}

/* Height of the lowest point (heel, toe, toe tip) of each foot. */
static inline void gait_foot_heights(const double *ch, double *left, double *right) {
  double p[3 * GAIT_JOINTS];
  int side;
  gait_joint_positions(ch, p);
  for (side = 0; side < 2; ++side) {
    const double *j = p + 3 * (side ? GAIT_J_RIGHT : GAIT_J_LEFT);
    double h = j[3 * GAIT_J_HEEL + 2];
    if (j[3 * GAIT_J_TOE + 2] < h) h = j[3 * GAIT_J_TOE + 2];
    if (j[3 * GAIT_J_TOE_TIP + 2] < h) h = j[3 * GAIT_J_TOE_TIP + 2];
    *(side ? right : left) = h;
  }
}

/* ---- the model ----------------------------------------------------------------------------- */

#define GAIT_I_NC (2 * GAIT_HARMONICS + 1)

typedef struct gait_i_model {
  gait_activity act;
  double speed, cycle_hz;
  double leg[4][GAIT_I_NC];   /* thigh (world), knee, ankle, toe: Fourier coefficients */
  double thigh_mean, s_hip, s_knee, s_ankle;
  double pitch0, pitch_a, spine0, spine_a, roll_a, roll_ph, yaw_a, thorax_a;
  double hip_abd0, hip_rot0, inv_a;
  double lift, lift_ph;       /* extra swing knee flexion from knee_lift, its centre */
  double clear, clear_ph;     /* extra swing flexion that keeps the foot clear, its centre */
  double pre;                 /* walk: pre-swing knee flexion that gives double support at 0 */
  double sh_off, sh_amp, sh_abd, sh_rot, el_base, el_amp, arm_lag;
  double v_amp, v_ph, lat_amp, lat_ph;
  double duty, warp;          /* run: stance fraction of the cycle; phase warp to the tables */
  double fl[5];               /* run: flight arc (h_a, slope_a, h_b, slope_b, bump) */
  double delta;               /* table phase of the left heel strike */
} gait_i_model;

/* Key values at 0, 5, ..., 95 % of the cycle from the left heel strike (degrees):
   thigh angle from the vertical (+ forward), knee flexion, ankle dorsiflexion, toe extension. */
static inline const double *gait_i_keys(gait_activity a, int curve) {
  static const double walk[4][GAIT_KEYS] = {
      {21, 20, 18, 15, 11, 7, 3, -1, -5, -9, -12, -13, -9, -2, 7, 14, 20, 24, 25, 23},
      {3, 10, 16, 18, 16, 11, 7, 5, 6, 10, 19, 30, 42, 54, 60, 58, 48, 32, 15, 5},
      {0, -4, -1, 3, 5, 6, 7, 9, 10, 8, 2, -8, -16, -12, -5, 1, 4, 4, 3, 1},
      {8, 2, 0, 0, 0, 0, 0, 2, 6, 14, 24, 32, 32, 24, 18, 17, 16, 15, 13, 10}};
  static const double run[4][GAIT_KEYS] = {
      {25, 23, 20, 15, 9, 1, -9, -18, -25, -28, -24, -13, 1, 15, 27, 35, 39, 38, 34, 29},
      {12, 24, 38, 46, 45, 37, 26, 16, 14, 24, 45, 72, 97, 110, 108, 96, 76, 52, 30, 17},
      {4, 12, 20, 25, 25, 18, 4, -14, -24, -24, -16, -6, 3, 8, 9, 8, 7, 6, 5, 4},
      {8, 2, 0, 0, 2, 6, 10, 16, 16, 12, 8, 6, 6, 7, 8, 9, 10, 10, 10, 10}};
  return a == GAIT_RUN ? run[curve] : walk[curve];
}

/* Smooth periodic bump, 1 at x = 0, 0 at x = pi. */
static inline double gait_i_bump(double x, int n) {
  double b = 0.5 * (1.0 + cos(x)), r = 1.0;
  while (n-- > 0) r *= b;
  return r;
}

static inline void gait_i_fit(const double *key, double *c) {
  int k, h;
  for (h = 0; h < GAIT_I_NC; ++h) c[h] = 0.0;
  for (k = 0; k < GAIT_KEYS; ++k) {
    double psi = GAIT_TWO_PI * k / GAIT_KEYS;
    c[0] += key[k] / GAIT_KEYS;
    for (h = 1; h <= GAIT_HARMONICS; ++h) {
      c[2 * h - 1] += 2.0 / GAIT_KEYS * key[k] * cos(h * psi);
      c[2 * h] += 2.0 / GAIT_KEYS * key[k] * sin(h * psi);
    }
  }
}

static inline double gait_i_fourier(const double *c, double psi) {
  double v = c[0];
  int h;
  for (h = 1; h <= GAIT_HARMONICS; ++h) v += c[2 * h - 1] * cos(h * psi) + c[2 * h] * sin(h * psi);
  return v;
}

/* Pose at table phase psi: every channel but root height, dfwd and dlat. */
static inline void gait_i_pose(const gait_i_model *m, double psi, double *ch) {
  double pitch = m->pitch0 + m->pitch_a * cos(2.0 * (psi - 0.08 * GAIT_TWO_PI));
  double roll = m->roll_a * cos(psi - m->roll_ph);
  double yaw = -m->yaw_a * cos(psi);
  double spine = m->spine0 + m->spine_a * cos(2.0 * (psi - 0.10 * GAIT_TWO_PI));
  int side;
  ch[GAIT_ROOT_PITCH] = pitch;
  ch[GAIT_ROOT_ROLL] = roll;
  ch[GAIT_ROOT_YAW] = yaw;
  ch[GAIT_SPINE_FLEX] = spine;
  ch[GAIT_SPINE_BEND] = 0.9 * roll;                           /* keeps the chest upright */
  ch[GAIT_SPINE_TWIST] = (m->yaw_a + m->thorax_a) * cos(psi); /* chest counter-rotates */
  ch[GAIT_NECK_FLEX] = -0.6 * (spine + pitch);                /* head stays level ... */
  ch[GAIT_NECK_TWIST] = -0.8 * m->thorax_a * cos(psi);       /* ... and faces forward */
  ch[GAIT_HEAD_FLEX] = -0.35 * (spine + pitch);
  for (side = 0; side < 2; ++side) {
    double ps = psi + side * GAIT_PI; /* this side's phase; root terms as seen from the left */
    double r = m->roll_a * cos(ps - m->roll_ph), y = -m->yaw_a * cos(ps);
    double wsw = m->lift * gait_i_bump(ps - m->lift_ph, 3);   /* knee_lift */
    double wcl = m->clear * gait_i_bump(ps - m->clear_ph, 3); /* clearance */
    double wpre = m->pre * gait_i_bump(ps - GAIT_PI, 4);      /* pre-swing */
    double pt = ps - m->warp * sin(ps); /* table phase of the leg curves */
    double th = m->thigh_mean + m->s_hip * (gait_i_fourier(m->leg[0], pt) - m->thigh_mean) +
                0.4 * wsw + 0.5 * wcl;
    double knee = m->s_knee * gait_i_fourier(m->leg[1], pt) + wsw + wcl + wpre;
    double arm = cos(ps - m->arm_lag);
    double *c = ch + (side ? GAIT_RIGHT : GAIT_LEFT);
    c[GAIT_S_HIP_FLEX] = th + pitch; /* thigh angle in the world despite the pelvis tilt */
    c[GAIT_S_HIP_ABD] = m->hip_abd0 - 0.8 * r;
    c[GAIT_S_HIP_ROT] = m->hip_rot0 + 0.9 * y; /* keeps the foot pointing ahead */
    c[GAIT_S_KNEE_FLEX] = knee > 0.5 ? knee : 0.5;
    c[GAIT_S_ANKLE_DORSI] = m->s_ankle * gait_i_fourier(m->leg[2], pt) + 0.5 * wcl;
    c[GAIT_S_ANKLE_INV] = 1.0 + m->inv_a * cos(ps - 0.55 * GAIT_TWO_PI);
    c[GAIT_S_TOE_EXT] = gait_i_fourier(m->leg[3], pt);
    c[GAIT_S_SHOULDER_FLEX] = m->sh_off - m->sh_amp * arm; /* opposite to the same-side leg */
    c[GAIT_S_SHOULDER_ABD] = m->sh_abd + 0.1 * m->sh_amp * arm;
    c[GAIT_S_SHOULDER_ROT] = m->sh_rot + 0.15 * m->sh_amp * sin(ps - m->arm_lag);
    c[GAIT_S_ELBOW_FLEX] = m->el_base - m->el_amp * arm; /* more bent when the arm is ahead */
  }
}

/* Pelvis height that puts the lower foot on the ground. */
static inline double gait_i_ground(double *ch) {
  double l, r;
  ch[GAIT_ROOT_HEIGHT] = 0.0;
  gait_foot_heights(ch, &l, &r);
  return -(l < r ? l : r);
}

static inline double gait_i_ground_at(const gait_i_model *m, double psi) {
  double ch[GAIT_CHANNELS];
  memset(ch, 0, sizeof ch);
  gait_i_pose(m, psi, ch);
  return gait_i_ground(ch);
}

/* Root height for a pose at table phase psi (ch holds the pose; its root height is set). */
static inline double gait_i_root_height(const gait_i_model *m, double psi, double *ch) {
  double h = gait_i_ground(ch);
  if (m->act == GAIT_RUN) {
    double a = m->duty * GAIT_TWO_PI, b = GAIT_PI, q = fmod(psi, GAIT_PI);
    if (q < 0) q += GAIT_PI;
    if (q > a) { /* flight: Hermite arc from take-off to landing plus a bump, above the feet */
      double w = b - a, u = (q - a) / w, u2 = u * u, u3 = u2 * u, sb = sin(GAIT_PI * u);
      double arc = (2 * u3 - 3 * u2 + 1) * m->fl[0] + (u3 - 2 * u2 + u) * w * m->fl[1] +
                   (-2 * u3 + 3 * u2) * m->fl[2] + (u3 - u2) * w * m->fl[3] + m->fl[4] * sb * sb;
      h = arc > h + 0.002 ? arc : h + 0.002; /* airborne: no foot touches */
    }
  }
  ch[GAIT_ROOT_HEIGHT] = h;
  return h;
}

static inline double gait_i_left_clearance(const gait_i_model *m, double psi) {
  double ch[GAIT_CHANNELS], l, r;
  memset(ch, 0, sizeof ch);
  gait_i_pose(m, psi, ch);
  gait_i_root_height(m, psi, ch);
  gait_foot_heights(ch, &l, &r);
  return l;
}

/* Relative height of the lowest point of each foot below the pelvis (root height 0). */
static inline void gait_i_rel_feet(const gait_i_model *m, double psi, double *l, double *r) {
  double ch[GAIT_CHANNELS];
  memset(ch, 0, sizeof ch);
  gait_i_pose(m, psi, ch);
  gait_foot_heights(ch, l, r);
}

/* Run: the flight arc matches the ground-contact height and slope at take-off and landing. */
static inline void gait_i_flight(gait_i_model *m) {
  double a = m->duty * GAIT_TWO_PI, e = 1e-4, T = (GAIT_PI - a) / (GAIT_TWO_PI * m->cycle_hz);
  if (m->act != GAIT_RUN) return;
  m->fl[0] = gait_i_ground_at(m, a);
  m->fl[1] = (m->fl[0] - gait_i_ground_at(m, a - e)) / e;
  m->fl[2] = gait_i_ground_at(m, GAIT_PI);
  m->fl[3] = (gait_i_ground_at(m, GAIT_PI + e) - m->fl[2]) / e;
  m->fl[4] = 9.81 * T * T / 8.0 + 0.01; /* ballistic apex over the flight time, + 1 cm */
}

/* Walk: the pre-swing knee flexion that puts the trailing foot and the leading heel at the
   same height at phase 0, so that the heel strikes there with both feet on the ground. */
static inline void gait_i_fit_pre(gait_i_model *m) {
  double lo = -30.0, hi = 40.0, l, r;
  int it;
  for (it = 0; it < 50; ++it) {
    m->pre = 0.5 * (lo + hi);
    gait_i_rel_feet(m, 0.0, &l, &r);
    if (l - r > 0) lo = m->pre; else hi = m->pre; /* more flexion lifts the trailing foot */
  }
}

/* Lowest margin of the left swing foot over the clearance it should keep (a bump of
   1.2 cm walking, 3 cm running, over the swing, from toe-off to the next heel strike). */
static inline double gait_i_margin(const gait_i_model *m) {
  double to = m->act == GAIT_RUN ? m->duty : 0.62, need = m->act == GAIT_RUN ? 0.03 : 0.012;
  double worst = 1e300;
  int j;
  for (j = 1; j < 48; ++j) {
    double u = j / 48.0, b = sin(GAIT_PI * u);
    double g = gait_i_left_clearance(m, GAIT_TWO_PI * (to + (1.0 - to) * u)) - need * b * b;
    if (g < worst) worst = g;
  }
  return worst;
}

static inline void gait_i_build(const gait_style *s, gait_i_model *m) {
  int run = s->activity == GAIT_RUN, i;
  double v = s->speed, cad = gait_cadence(s);
  double step = v / cad, step_nom = run ? 3.5 / 2.8 : 1.3 / 1.875;
  double vr = run ? v / 3.5 : v / 1.3; /* speed relative to nominal */
  double k_arm = gait_i_clamp(s->arm_swing, 0.5, 1.5);
  double k_knee = gait_i_clamp(s->knee_lift, 0.5, 1.5);
  double k_lean = gait_i_clamp(s->lean, 0.5, 1.5);
  memset(m, 0, sizeof *m);
  m->act = run ? GAIT_RUN : GAIT_WALK;
  m->speed = v;
  m->cycle_hz = cad / 2.0;
  for (i = 0; i < 4; ++i) gait_i_fit(gait_i_keys(m->act, i), m->leg[i]);
  m->thigh_mean = m->leg[0][0];
  m->s_hip = gait_i_clamp(pow(step / step_nom, 0.8), 0.5, 1.6);
  m->s_knee = gait_i_clamp(1.0 + 0.25 * (vr - 1.0), 0.8, 1.25);
  m->s_ankle = gait_i_clamp(1.0 + 0.2 * (vr - 1.0), 0.8, 1.2);
  vr = gait_i_clamp(vr, 0.5, 1.6);
  if (run) {
    m->pitch0 = 4.0 * k_lean * vr; m->pitch_a = 2.0;
    m->spine0 = 8.0 * k_lean * sqrt(vr); m->spine_a = 2.5;
    m->roll_a = 5.0; m->roll_ph = 0.10 * GAIT_TWO_PI; m->yaw_a = 7.0; m->thorax_a = 8.0 * k_arm;
    m->hip_abd0 = -4.0; m->hip_rot0 = 3.0; m->inv_a = 4.0;
    m->lift = (k_knee - 1.0) * 70.0; m->lift_ph = 0.66 * GAIT_TWO_PI;
    m->clear_ph = 0.70 * GAIT_TWO_PI;
    m->sh_off = -8.0; m->sh_amp = 32.0 * k_arm * sqrt(vr); m->sh_abd = 12.0; m->sh_rot = 15.0;
    m->el_base = 90.0; m->el_amp = 14.0 * k_arm; m->arm_lag = 0.03 * GAIT_TWO_PI;
    m->v_amp = 0.04; m->v_ph = 0.44 * GAIT_TWO_PI;
    m->lat_amp = 0.012; m->lat_ph = 0.2 * GAIT_TWO_PI;
    m->duty = gait_i_clamp(0.37 - 0.03 * (v - 2.5), 0.30, 0.40);
    /* the table's toe-off (37 %) lands on the duty: psi - warp sin(psi) = 0.37 * 2pi */
    m->warp = (m->duty - 0.37) * GAIT_TWO_PI / sin(m->duty * GAIT_TWO_PI);
  } else {
    m->pitch0 = 1.0 * k_lean; m->pitch_a = 1.0;
    m->spine0 = 3.0 * k_lean * vr; m->spine_a = 1.5;
    m->roll_a = 4.0; m->roll_ph = 0.20 * GAIT_TWO_PI; m->yaw_a = 4.0 * sqrt(vr);
    m->thorax_a = 3.0 * k_arm * vr;
    m->hip_abd0 = -2.0; m->hip_rot0 = 2.0; m->inv_a = 3.0;
    m->lift = (k_knee - 1.0) * 40.0; m->lift_ph = 0.74 * GAIT_TWO_PI;
    m->clear_ph = 0.80 * GAIT_TWO_PI;
    m->sh_off = 2.0; m->sh_amp = 16.0 * k_arm * pow(vr, 0.7); m->sh_abd = 6.0; m->sh_rot = 5.0;
    m->el_base = 18.0; m->el_amp = 8.0 * k_arm; m->arm_lag = 0.05 * GAIT_TWO_PI;
    m->v_amp = 0.06; m->v_ph = 0.06 * GAIT_TWO_PI; m->lat_amp = 0.025 / sqrt(vr);
    m->lat_ph = 0.28 * GAIT_TWO_PI;
  }
  /* calibration: double support at the walking heel strike, then enough swing clearance
     (extra swing flexion, found by bisection), then the double support again */
  if (!run) gait_i_fit_pre(m);
  gait_i_flight(m);
  if (gait_i_margin(m) < 0) {
    double lo = 0.0, hi = 40.0;
    for (i = 0; i < 30; ++i) {
      m->clear = 0.5 * (lo + hi);
      gait_i_flight(m);
      if (gait_i_margin(m) < 0) lo = m->clear; else hi = m->clear;
    }
    m->clear = hi;
    if (!run) gait_i_fit_pre(m);
    gait_i_flight(m);
  }
  { /* left heel strike: the first phase after mid-swing where the left foot is grounded */
    const int M = 720;
    double best = -1e300, psi_max = 0.0, lo, hi;
    int j;
    for (j = 0; j < M; ++j) {
      double psi = GAIT_TWO_PI * j / M, g = gait_i_left_clearance(m, psi);
      if (g > best) { best = g; psi_max = psi; }
    }
    lo = hi = psi_max;
    for (j = 1; j <= M; ++j) {
      hi = psi_max + GAIT_TWO_PI * j / M;
      if (gait_i_left_clearance(m, hi) <= 1e-9) break;
      lo = hi;
    }
    for (j = 0; j < 60; ++j) {
      double mid = 0.5 * (lo + hi);
      if (gait_i_left_clearance(m, mid) <= 1e-9) hi = mid; else lo = mid;
    }
    m->delta = fmod(hi, GAIT_TWO_PI);
    if (m->delta > GAIT_PI) m->delta -= GAIT_TWO_PI; /* near 0: the tables start at the strike */
  }
}

/* ---- generation ---------------------------------------------------------------------------- */

static inline unsigned long long gait_i_next(unsigned long long *st) { /* xorshift64* */
  unsigned long long x = *st;
  x ^= x >> 12;
  x ^= x << 25;
  x ^= x >> 27;
  *st = x;
  return x * 2685821657736338717ULL;
}

static inline double gait_i_gauss(unsigned long long *st) { /* Box-Muller */
  double u = ((double)(gait_i_next(st) >> 11) + 0.5) * (1.0 / 9007199254740992.0);
  double v = (double)(gait_i_next(st) >> 11) * (1.0 / 9007199254740992.0);
  return sqrt(-2.0 * log(u)) * cos(GAIT_TWO_PI * v);
}

static inline double gait_i_wrap(double x) {
  double w = fmod(x, GAIT_TWO_PI);
  if (w < 0) w += GAIT_TWO_PI;
  return w < GAIT_TWO_PI ? w : 0.0;
}

/* Generates p->frames frames of style s into channels (frames x GAIT_CHANNELS, row-major).
   Optional outputs (may be NULL): phase (frames, in [0, 2pi): exactly the phase that generated
   each frame), left_contact / right_contact (frames; 1 at the frame where the phase crosses
   that side's heel-strike phase - previous phase < strike <= this phase - else 0; frame 0
   compares with phase0 - one frame's advance). Returns 0, or -1 for invalid arguments. */
static inline int gait_generate(const gait_style *s, const gait_params *p, double *channels,
                                double *phase, int *left_contact, int *right_contact) {
  gait_i_model m;
  double dphi, w;
  unsigned long long st;
  int k, c;
  if (!s || !p || !channels || p->frames <= 0 || !(p->fps > 0) || !(s->speed > 0) ||
      (s->activity != GAIT_WALK && s->activity != GAIT_RUN) || !(p->noise >= 0) ||
      !(fabs(p->phase0) < 1e12) || !(p->fps < 1e9) || !(s->speed < 1e3))
    return -1;
  gait_i_build(s, &m);
  w = GAIT_TWO_PI * m.cycle_hz;
  dphi = w / p->fps;
  st = p->seed ^ 0x9E3779B97F4A7C15ULL; /* splitmix64 of the seed, never zero */
  st = (st ^ (st >> 30)) * 0xBF58476D1CE4E5B9ULL;
  st = (st ^ (st >> 27)) * 0x94D049BB133111EBULL;
  st ^= st >> 31;
  if (!st) st = 0x2545F4914F6CDD1DULL;
  for (k = 0; k < p->frames; ++k) {
    double *ch = channels + (size_t)k * GAIT_CHANNELS;
    double P = p->phase0 + dphi * k, phi = gait_i_wrap(P), psi = phi + m.delta;
    double t0 = P - dphi + m.delta, t1 = P + m.delta; /* unwrapped table phases */
    gait_i_pose(&m, psi, ch);
    if (p->noise > 0)
      for (c = GAIT_ROOT_PITCH; c < GAIT_CHANNELS; ++c) ch[c] += p->noise * gait_i_gauss(&st);
    gait_i_root_height(&m, psi, ch);
    ch[GAIT_ROOT_DFWD] = m.speed / w * (t1 - t0) +
                         m.speed * m.v_amp / (2.0 * w) *
                             (sin(2.0 * (t1 - m.v_ph)) - sin(2.0 * (t0 - m.v_ph)));
    ch[GAIT_ROOT_DLAT] = m.lat_amp * (cos(t1 - m.lat_ph) - cos(t0 - m.lat_ph));
    if (p->noise > 0) {
      ch[GAIT_ROOT_DFWD] += 1e-3 * p->noise * gait_i_gauss(&st);
      ch[GAIT_ROOT_DLAT] += 1e-3 * p->noise * gait_i_gauss(&st);
    }
    if (phase) phase[k] = phi;
    if (left_contact)
      left_contact[k] = floor((P - GAIT_LEFT_STRIKE_PHASE) / GAIT_TWO_PI) >
                        floor((P - dphi - GAIT_LEFT_STRIKE_PHASE) / GAIT_TWO_PI);
    if (right_contact)
      right_contact[k] = floor((P - GAIT_RIGHT_STRIKE_PHASE) / GAIT_TWO_PI) >
                         floor((P - dphi - GAIT_RIGHT_STRIKE_PHASE) / GAIT_TWO_PI);
  }
  return 0;
}

/* ---- BVH export ---------------------------------------------------------------------------- */

/* The skeleton of gait_joint_positions as BVH joints (z up, metres), and each frame's channels
   in BVH order. Joints: Hips (Xposition Yposition Zposition Zrotation Yrotation Xrotation),
   Spine, Neck, Head, then per side Shoulder, Elbow (arm) and Hip, Knee, Ankle, Heel, Toe (leg);
   rotation channels listed outermost first, values with the signs gait_joint_positions uses,
   so BVH forward kinematics gives the same joint positions. The root's x and y come from
   summing dfwd and dlat from (x0, y0). */
#define GAIT_BVH_CHANNELS 34

typedef struct gait_i_sb { char *buf; size_t cap, len; } gait_i_sb;

static inline void gait_i_put(gait_i_sb *b, const char *s) {
  size_t n = strlen(s);
  if (b->buf && b->len + n < b->cap) memcpy(b->buf + b->len, s, n);
  b->len += n;
  if (b->buf && b->len < b->cap) b->buf[b->len] = 0;
}

static inline void gait_i_joint(gait_i_sb *b, int depth, const char *kind, const char *name,
                                double x, double y, double z, const char *channels) {
  char t[256];
  int i;
  for (i = 0; i < depth; ++i) gait_i_put(b, "\t");
  snprintf(t, sizeof t, "%s %s\n", kind, name);
  gait_i_put(b, t);
  for (i = 0; i < depth; ++i) gait_i_put(b, "\t");
  gait_i_put(b, "{\n");
  for (i = 0; i <= depth; ++i) gait_i_put(b, "\t");
  snprintf(t, sizeof t, "OFFSET %.6f %.6f %.6f\n", x, y, z);
  gait_i_put(b, t);
  if (channels) {
    for (i = 0; i <= depth; ++i) gait_i_put(b, "\t");
    gait_i_put(b, "CHANNELS ");
    gait_i_put(b, channels);
    gait_i_put(b, "\n");
  }
}

static inline void gait_i_close(gait_i_sb *b, int depth, int end, double x, double y, double z) {
  char t[128];
  int i;
  if (end) {
    for (i = 0; i <= depth; ++i) gait_i_put(b, "\t");
    gait_i_put(b, "End Site\n");
    for (i = 0; i <= depth; ++i) gait_i_put(b, "\t");
    gait_i_put(b, "{\n");
    for (i = 0; i <= depth + 1; ++i) gait_i_put(b, "\t");
    snprintf(t, sizeof t, "OFFSET %.6f %.6f %.6f\n", x, y, z);
    gait_i_put(b, t);
    for (i = 0; i <= depth; ++i) gait_i_put(b, "\t");
    gait_i_put(b, "}\n");
  }
  for (i = 0; i < depth; ++i) gait_i_put(b, "\t");
  gait_i_put(b, "}\n");
}

/* One frame's BVH channels (GAIT_BVH_CHANNELS) from the gait channels, the root at (x, y). */
static inline void gait_bvh_frame(const double *ch, double x, double y, double *out) {
  int side, k = 0;
  out[k++] = x; out[k++] = y; out[k++] = ch[GAIT_ROOT_HEIGHT];
  out[k++] = ch[GAIT_ROOT_YAW]; out[k++] = ch[GAIT_ROOT_PITCH]; out[k++] = ch[GAIT_ROOT_ROLL];
  out[k++] = ch[GAIT_SPINE_FLEX]; out[k++] = -ch[GAIT_SPINE_BEND]; out[k++] = ch[GAIT_SPINE_TWIST];
  out[k++] = ch[GAIT_NECK_FLEX]; out[k++] = ch[GAIT_NECK_TWIST];
  out[k++] = ch[GAIT_HEAD_FLEX];
  for (side = 0; side < 2; ++side) { /* arms */
    const double *c = ch + (side ? GAIT_RIGHT : GAIT_LEFT);
    double m = side ? -1.0 : 1.0;
    out[k++] = -c[GAIT_S_SHOULDER_FLEX]; out[k++] = m * c[GAIT_S_SHOULDER_ABD];
    out[k++] = -m * c[GAIT_S_SHOULDER_ROT];
    out[k++] = -c[GAIT_S_ELBOW_FLEX];
  }
  for (side = 0; side < 2; ++side) { /* legs */
    const double *c = ch + (side ? GAIT_RIGHT : GAIT_LEFT);
    double m = side ? -1.0 : 1.0;
    out[k++] = -c[GAIT_S_HIP_FLEX]; out[k++] = m * c[GAIT_S_HIP_ABD]; out[k++] = -m * c[GAIT_S_HIP_ROT];
    out[k++] = c[GAIT_S_KNEE_FLEX];
    out[k++] = -c[GAIT_S_ANKLE_DORSI]; out[k++] = -m * c[GAIT_S_ANKLE_INV];
    out[k++] = -c[GAIT_S_TOE_EXT];
  }
}

/* BVH text of `frames` frames of gait channels at fps into buf (cap bytes, zero-terminated
   when it fits); returns the length needed (excluding the terminator). */
static inline size_t gait_to_bvh(const double *channels, int frames, double fps, char *buf,
                                 size_t cap) {
  static const char *R3 = "3 Yrotation Xrotation Zrotation";
  gait_i_sb b;
  char t[64];
  double x = 0.0, y = 0.0, out[GAIT_BVH_CHANNELS];
  int f, c, side;
  b.buf = buf; b.cap = cap; b.len = 0;
  if (buf && cap) buf[0] = 0;
  gait_i_put(&b, "HIERARCHY\n");
  gait_i_joint(&b, 0, "ROOT", "Hips", 0, 0, 0, "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation");
  gait_i_joint(&b, 1, "JOINT", "Spine", 0, 0, 0.10, R3);
  gait_i_joint(&b, 2, "JOINT", "Neck", 0, 0, 0.42, "2 Yrotation Zrotation");
  gait_i_joint(&b, 3, "JOINT", "Head", 0, 0, 0.12, "1 Yrotation");
  gait_i_close(&b, 3, 1, 0, 0, 0.10);
  gait_i_close(&b, 2, 0, 0, 0, 0);
  for (side = 0; side < 2; ++side) {
    double m = side ? -1.0 : 1.0;
    gait_i_joint(&b, 2, "JOINT", side ? "RightShoulder" : "LeftShoulder", 0, m * 0.18, 0.36, R3);
    gait_i_joint(&b, 3, "JOINT", side ? "RightElbow" : "LeftElbow", 0, 0, -0.29, "1 Yrotation");
    gait_i_close(&b, 3, 1, 0, 0, -0.26);
    gait_i_close(&b, 2, 0, 0, 0, 0);
  }
  gait_i_close(&b, 1, 0, 0, 0, 0);
  for (side = 0; side < 2; ++side) {
    double m = side ? -1.0 : 1.0;
    gait_i_joint(&b, 1, "JOINT", side ? "RightHip" : "LeftHip", 0, m * 0.09, -0.06, R3);
    gait_i_joint(&b, 2, "JOINT", side ? "RightKnee" : "LeftKnee", 0, 0, -0.44, "1 Yrotation");
    gait_i_joint(&b, 3, "JOINT", side ? "RightAnkle" : "LeftAnkle", 0, 0, -0.43, "2 Yrotation Xrotation");
    gait_i_joint(&b, 4, "JOINT", side ? "RightHeel" : "LeftHeel", -0.06, 0, -0.07, "0");
    gait_i_close(&b, 4, 1, -0.02, 0, 0);
    gait_i_joint(&b, 4, "JOINT", side ? "RightToe" : "LeftToe", 0.13, 0, -0.07, "1 Yrotation");
    gait_i_close(&b, 4, 1, 0.06, 0, 0);
    gait_i_close(&b, 3, 0, 0, 0, 0);
    gait_i_close(&b, 2, 0, 0, 0, 0);
    gait_i_close(&b, 1, 0, 0, 0, 0);
  }
  gait_i_close(&b, 0, 0, 0, 0, 0);
  snprintf(t, sizeof t, "MOTION\nFrames: %d\nFrame Time: %.9f\n", frames, 1.0 / fps);
  gait_i_put(&b, t);
  for (f = 0; f < frames; ++f) {
    const double *ch = channels + (size_t)f * GAIT_CHANNELS;
    if (f) { x += ch[GAIT_ROOT_DFWD]; y += ch[GAIT_ROOT_DLAT]; }
    gait_bvh_frame(ch, x, y, out);
    for (c = 0; c < GAIT_BVH_CHANNELS; ++c) {
      snprintf(t, sizeof t, c ? " %.9g" : "%.9g", out[c]);
      gait_i_put(&b, t);
    }
    gait_i_put(&b, "\n");
  }
  return b.len;
}

#endif /* GAIT_H */
