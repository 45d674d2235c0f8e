/* Phase estimation (paper Sec. 4.1, footnote 4): Fourier analysis against signals whose phase
   is known (pure sinusoids, the procedural gait generator), key-frame interpolation, errors. */
#include "common.h"
#include "../examples/gait.h"

#define M_PI_ 3.14159265358979323846

/* |mean exp(i (a - b))|: 1 when a - b is constant */
static double locking(int n, const double *a, const double *b) {
  double c = 0.0, s = 0.0;
  int i;
  for (i = 0; i < n; ++i) {
    c += cos(a[i] - b[i]);
    s += sin(a[i] - b[i]);
  }
  return sqrt(c * c + s * s) / n;
}

static double wrap_pi(double a) {
  while (a > M_PI_) a -= 2.0 * M_PI_;
  while (a < -M_PI_) a += 2.0 * M_PI_;
  return a;
}

static void test_fourier_sinusoid(void **state) {
  enum { T = 200, D = 3 };
  static const double periods[3] = {17.3, 40.0, 63.7};
  double y[T * D], ph[T], per;
  int p, t, c;
  (void)state;
  for (p = 0; p < 3; ++p) {
    double a = 0.7 + p, worst = 0.0;
    for (t = 0; t < T; ++t)
      for (c = 0; c < D; ++c) /* channel 0 strongest: phase 0 where it peaks */
        y[t * D + c] = (c == 0 ? 2.0 : 0.5) * cos(2.0 * M_PI_ * t / periods[p] + a + c) + 3.0 * c;
    assert_int_equal(tplvm_phase_fourier(T, D, y, D, ph, &per), TPLVM_OK);
    for (t = 0; t < T; ++t) {
      double e = fabs(wrap_pi(ph[t] - (2.0 * M_PI_ * t / periods[p] + a)));
      assert_true(ph[t] >= 0.0 && ph[t] < 2.0 * M_PI_);
      if (e > worst) worst = e;
    }
    printf("  sinusoid period %.1f: estimated %.3f, worst phase error %.4f rad\n", periods[p], per,
           worst);
    assert_true(fabs(per - periods[p]) < 0.01 * periods[p]);
    assert_true(worst < 0.1);
  }
}

static void test_fourier_gait(void **state) {
  enum { T = 120 };
  static const double speeds[4] = {1.0, 1.6, 2.8, 4.0};
  double y[T * GAIT_CHANNELS], ph[T], est[T], per;
  int lc[T], rc[T], s;
  (void)state;
  for (s = 0; s < 4; ++s) {
    gait_style st;
    gait_params gp;
    double truth, lock;
    gait_default_style(s < 2 ? GAIT_WALK : GAIT_RUN, speeds[s], &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30.0;
    gp.frames = T;
    gp.phase0 = 0.5 * s;
    gp.seed = 11 + s;
    gp.noise = 0.5;
    assert_int_equal(gait_generate(&st, &gp, y, ph, lc, rc), 0);
    assert_int_equal(tplvm_phase_fourier(T, GAIT_CHANNELS, y, GAIT_CHANNELS, est, &per), TPLVM_OK);
    truth = gp.fps / (gait_cadence(&st) / 2.0); /* frames per cycle: two steps */
    lock = locking(T, est, ph);
    printf("  gait %s %.1f m/s: period %.2f frames (true %.2f), phase locking %.4f\n",
           s < 2 ? "walk" : "run", speeds[s], per, truth, lock);
    assert_true(fabs(per - truth) < 0.02 * truth);
    assert_true(lock > 0.99);
  }
}

static void test_keyframes(void **state) {
  enum { T = 100 };
  int keys[3] = {10, 30, 70}, k;
  double ph[T];
  (void)state;
  assert_int_equal(tplvm_phase_keyframes(T, 3, keys, 1.0, ph), TPLVM_OK);
  for (k = 0; k < T; ++k) { /* independent: piecewise linear with the nearest interval's rate */
    double want;
    if (k < 30) want = 1.0 + 2.0 * M_PI_ * (k - 10) / 20.0;
    else want = 1.0 + 2.0 * M_PI_ * (1.0 + (k - 30) / 40.0);
    assert_true(fabs(wrap_pi(ph[k] - want)) < 1e-12);
    assert_true(ph[k] >= 0.0 && ph[k] < 2.0 * M_PI_);
  }
  { /* gait contacts as keys give the generator's phase up to a constant */
    enum { G = 150 };
    double y[G * GAIT_CHANNELS], truth[G], est[G];
    int lc[G], rc[G], kk[16], nk = 0;
    gait_style st;
    gait_params gp;
    gait_default_style(GAIT_WALK, 1.3, &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30.0;
    gp.frames = G;
    gp.phase0 = 0.3;
    assert_int_equal(gait_generate(&st, &gp, y, truth, lc, rc), 0);
    for (k = 0; k < G; ++k)
      if (lc[k] && nk < 16) kk[nk++] = k;
    assert_true(nk >= 2);
    assert_int_equal(tplvm_phase_keyframes(G, nk, kk, 0.0, est), TPLVM_OK);
    printf("  key frames from %d left contacts: phase locking with the generator %.5f\n", nk,
           locking(G, est, truth));
    assert_true(locking(G, est, truth) > 0.999);
  }
}

static void test_phase_errors(void **state) {
  double y[40], ph[10], sentinel = -7.0;
  int i, keys[3] = {1, 5, 8};
  (void)state;
  for (i = 0; i < 40; ++i) y[i] = 1.5;
  for (i = 0; i < 10; ++i) ph[i] = sentinel;
  assert_int_equal(tplvm_phase_fourier(10, 4, y, 4, ph, NULL), TPLVM_ERR_NOT_PERIODIC);
  assert_int_equal(tplvm_phase_fourier(3, 4, y, 4, ph, NULL), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_phase_fourier(10, 4, y, 3, ph, NULL), TPLVM_ERR_INVALID_STRIDE);
  assert_int_equal(tplvm_phase_fourier(10, 4, NULL, 4, ph, NULL), TPLVM_ERR_NULL_ARGUMENT);
  y[7] = NAN;
  assert_int_equal(tplvm_phase_fourier(10, 4, y, 4, ph, NULL), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_phase_keyframes(10, 1, keys, 0.0, ph), TPLVM_ERR_INVALID_KEYFRAMES);
  keys[1] = 1;
  assert_int_equal(tplvm_phase_keyframes(10, 3, keys, 0.0, ph), TPLVM_ERR_INVALID_KEYFRAMES);
  keys[1] = 5;
  keys[2] = 10;
  assert_int_equal(tplvm_phase_keyframes(10, 3, keys, 0.0, ph), TPLVM_ERR_INVALID_KEYFRAMES);
  assert_int_equal(tplvm_phase_keyframes(10, 3, keys, NAN, ph), TPLVM_ERR_NOT_FINITE);
  assert_int_equal(tplvm_phase_keyframes(10, 3, NULL, 0.0, ph), TPLVM_ERR_NULL_ARGUMENT);
  for (i = 0; i < 10; ++i) assert_true(ph[i] == sentinel);
}

/* contacts from the generator's heel heights match its own contact frames within a frame */
static void test_contacts_gait(void **state) {
  enum { T = 150 };
  double y[T * GAIT_CHANNELS], ph[T], left[T], right[T];
  int lc[T], rc[T], det[T], k, s, n, matched = 0, truth = 0;
  (void)state;
  for (s = 0; s < 2; ++s) {
    gait_style st;
    gait_params gp;
    gait_default_style(s ? GAIT_RUN : GAIT_WALK, s ? 3.2 : 1.2, &st);
    memset(&gp, 0, sizeof gp);
    gp.fps = 30.0;
    gp.frames = T;
    gp.phase0 = 0.2;
    assert_int_equal(gait_generate(&st, &gp, y, ph, lc, rc), 0);
    for (k = 0; k < T; ++k) gait_foot_heights(y + k * GAIT_CHANNELS, &left[k], &right[k]);
    /* a low level: mid-swing the foot's lowest point dips to a fifth of its lift */
    assert_int_equal(tplvm_detect_contacts(T, left, 1, 0.05, 4, det, &n), TPLVM_OK);
    n -= det[0]; /* a clip that starts in stance starts with a contact (documented) */
    for (k = 1; k < T; ++k) {
      int j, hit = 0;
      if (!det[k]) continue;
      for (j = k - 1; j <= k + 1; ++j) hit |= j >= 0 && j < T && lc[j];
      matched += hit;
    }
    for (k = 4; k < T - 4; ++k) truth += lc[k]; /* contacts away from the ends */
    printf("  %s: %d contacts detected from the left heel height, %d within a frame of the "
           "generator's %d (interior)\n", s ? "run" : "walk", n, matched, truth);
    assert_true(n > 0 && matched == n);
    assert_true(n >= truth);
    matched = truth = 0;
  }
}

static void test_contacts_errors(void **state) {
  double h[6] = {3, 2, 1, 2, 3, 4};
  int c[6] = {7, 7, 7, 7, 7, 7}, n = -1, k;
  (void)state;
  assert_int_equal(tplvm_detect_contacts(6, h, 1, 0.0, 2, c, &n), TPLVM_ERR_INVALID_CONTACT_PARAM);
  assert_int_equal(tplvm_detect_contacts(6, h, 1, 0.5, 0, c, &n), TPLVM_ERR_INVALID_CONTACT_PARAM);
  assert_int_equal(tplvm_detect_contacts(0, h, 1, 0.5, 2, c, &n), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_detect_contacts(6, NULL, 1, 0.5, 2, c, &n), TPLVM_ERR_NULL_ARGUMENT);
  h[4] = NAN;
  assert_int_equal(tplvm_detect_contacts(6, h, 1, 0.5, 2, c, &n), TPLVM_ERR_NOT_FINITE);
  for (k = 0; k < 6; ++k) assert_int_equal(c[k], 7);
  h[4] = 3;
  assert_int_equal(tplvm_detect_contacts(6, h, 1, 0.5, 2, c, &n), TPLVM_OK);
  assert_int_equal(n, 1); /* the height comes down through 2 (= 1 + 0.5 (3 - 1)) at frame 1 */
  assert_int_equal(c[1], 1);
  assert_int_equal(c[0] + c[2] + c[3] + c[4] + c[5], 0);
}

int tplvm_test_phase(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_fourier_sinusoid),
    cmocka_unit_test(test_fourier_gait),
    cmocka_unit_test(test_keyframes),
    cmocka_unit_test(test_phase_errors),
    cmocka_unit_test(test_contacts_gait),
    cmocka_unit_test(test_contacts_errors),
  };
  return cmocka_run_group_tests_name("phase", tests, NULL, NULL);
}
