/* Optimiser layer: L-BFGS on Rosenbrock and an ill-conditioned quadratic, every stop reason,
   the strong-Wolfe conditions seen from the progress callback, parameter validation,
   caller-provided workspace, and the finite-difference gradient checker. */
#include "ref.h"


/* ---- objectives -------------------------------------------------------------------------- */

typedef struct objective {
  int evaluations, nan_hits;
  double grad_scale;   /* multiplies the returned gradient (1 = correct) */
  double barrier;      /* > 0: NaN when |x| > barrier */
  int nan_at_start;    /* 1: f NaN always, 2: f Inf always, 3: gradient NaN */
  int wrong_index;     /* >= 0: that gradient component is off by 0.5 */
  /* progress bookkeeping */
  int calls, cancel_at, wolfe_violations, armijo_violations, monotone_violations;
  int last_iteration, last_evaluations;
  double prev_f, *prev_x, *prev_g, c1, c2, last_fx;
  double *last_x;
  int n;
  double (*f)(const double *x, double *g, int n, const struct objective *o);
  const double *a, *c; /* quadratic: curvatures and minimiser */
} objective;

static double rosen(const double *x, double *g, int n, const objective *o) {
  double f = 0.0;
  int i;
  (void)o;
  for (i = 0; i < n; ++i) g[i] = 0.0;
  for (i = 0; i + 1 < n; i += 2) {
    double t1 = 1.0 - x[i], t2 = 10.0 * (x[i + 1] - x[i] * x[i]);
    f += t1 * t1 + t2 * t2;
    g[i] = -2.0 * (x[i] * 20.0 * t2 + t1);
    g[i + 1] = 20.0 * t2;
  }
  return f;
}

static double quad(const double *x, double *g, int n, const objective *o) {
  double f = 0.0;
  int i;
  for (i = 0; i < n; ++i) {
    double e = x[i] - o->c[i];
    f += 0.5 * o->a[i] * e * e;
    g[i] = o->a[i] * e;
  }
  return f;
}

static double smooth(const double *x, double *g, int n, const objective *o) {
  double f = 0.0;
  int i;
  (void)o;
  for (i = 0; i < n; ++i) g[i] = 0.0;
  for (i = 0; i < n; ++i) {
    double nx = x[(i + 1) % n];
    f += sin(x[i]) * nx + exp(0.1 * x[i] * x[i]) + 0.05 * x[i] * x[i] * x[i] * x[i];
    g[i] += cos(x[i]) * nx + 0.2 * x[i] * exp(0.1 * x[i] * x[i]) + 0.2 * x[i] * x[i] * x[i];
    g[(i + 1) % n] += sin(x[i]);
  }
  return f;
}

static double evaluate(void *user, const double *x, double *g, int n) {
  objective *o = (objective *)user;
  double f;
  int i;
  o->evaluations++;
  if (o->barrier > 0.0) {
    double s = 0.0;
    for (i = 0; i < n; ++i) s += x[i] * x[i];
    if (sqrt(s) > o->barrier) {
      o->nan_hits++;
      for (i = 0; i < n; ++i) g[i] = NAN;
      return NAN;
    }
  }
  f = o->f(x, g, n, o);
  for (i = 0; i < n; ++i) g[i] *= o->grad_scale;
  if (o->wrong_index >= 0) g[o->wrong_index] += 0.5;
  if (o->nan_at_start == 1) return NAN;
  if (o->nan_at_start == 2) return INFINITY;
  if (o->nan_at_start == 3) g[0] = NAN;
  return f;
}

static double dot(int n, const double *a, const double *b) {
  double s = 0.0;
  int i;
  for (i = 0; i < n; ++i) s += a[i] * b[i];
  return s;
}

/* Checks every accepted step: monotone f, Armijo and the strong-Wolfe curvature condition
   f_k <= f_{k-1} + c1 g_{k-1}.s,  |g_k.s| <= c2 |g_{k-1}.s|  with s = x_k - x_{k-1};
   also the report fields against recomputation. Cancels at cancel_at (0: never). */
static int progress(void *user, const tplvm_lbfgs_progress *p) {
  objective *o = (objective *)user;
  int n = p->n, i;
  double *s = (double *)malloc((size_t)n * sizeof(double));
  double *g = (double *)malloc((size_t)n * sizeof(double)), gs0, gs1, f;
  assert_true(s && g);
  o->calls++;
  assert_int_equal(p->iteration, o->last_iteration + 1);
  assert_true(p->evaluations > o->last_evaluations);
  o->last_iteration = p->iteration;
  o->last_evaluations = p->evaluations;
  f = o->f(p->x, g, n, o);
  assert_true(f == p->fx);                     /* fx is f at the reported x */
  assert_true(fabs(sqrt(dot(n, p->g, p->g)) - p->gnorm) <= 1e-12 * p->gnorm);
  assert_true(fabs(sqrt(dot(n, p->x, p->x)) - p->xnorm) <= 1e-12 * (p->xnorm + 1e-300));
  assert_true(p->step > 0.0);
  if (o->prev_x) {
    for (i = 0; i < n; ++i) s[i] = p->x[i] - o->prev_x[i];
    gs0 = dot(n, o->prev_g, s);
    gs1 = dot(n, p->g, s);
    if (p->fx > o->prev_f) o->monotone_violations++;
    if (p->fx > o->prev_f + o->c1 * gs0 + 1e-13 * fabs(o->prev_f)) o->armijo_violations++;
    if (fabs(gs1) > o->c2 * fabs(gs0) * (1.0 + 1e-9) + 1e-300) o->wolfe_violations++;
    memcpy(o->prev_x, p->x, (size_t)n * sizeof(double));
    memcpy(o->prev_g, p->g, (size_t)n * sizeof(double));
    o->prev_f = p->fx;
  }
  if (o->last_x) memcpy(o->last_x, p->x, (size_t)n * sizeof(double));
  o->last_fx = p->fx;
  free(s);
  free(g);
  return o->cancel_at > 0 && p->iteration == o->cancel_at;
}

static void obj_init(objective *o, double (*f)(const double *, double *, int,
                                               const objective *), int n) {
  memset(o, 0, sizeof *o);
  o->f = f;
  o->n = n;
  o->grad_scale = 1.0;
  o->wrong_index = -1;
  o->c1 = 1e-4;
  o->c2 = 0.9;
}

static void rosen_start(int n, double *x) {
  int i;
  for (i = 0; i < n; ++i) x[i] = (i % 2 == 0) ? -1.2 : 1.0;
}

/* ---- convergence ------------------------------------------------------------------------- */

static void test_rosenbrock(void **state) {
  static const int NS[] = {2, 10, 50};
  int s, i;
  (void)state;
  for (s = 0; s < 3; ++s) {
    int n = NS[s];
    double x[50], g[50], fx = NAN, err = 0.0, f;
    tplvm_lbfgs_info rep;
    objective o;
    tplvm_result r;
    char where[32];
    sprintf(where, "rosenbrock n=%d", n);
    obj_init(&o, rosen, n);
    rosen_start(n, x);
    memset(&rep, 0xff, sizeof rep);
    r = tplvm_lbfgs(NULL, n, x, &fx, evaluate, NULL, &o, NULL, NULL, &rep);
    printf("  %s: %s, %d iterations, %d evaluations, f = %.3g\n", where,
           tplvm_result_string(r), rep.iterations, rep.evaluations, fx);
    assert_true(r == TPLVM_STOP_GRADIENT || r == TPLVM_STOP_DECREASE);
    for (i = 0; i < n; ++i) err = fabs(x[i] - 1.0) > err ? fabs(x[i] - 1.0) : err;
    CHECK_LE(err, 1e-4, where);
    f = rosen(x, g, n, &o);
    assert_true(rep.status == r);
    assert_true(rep.fx == fx);
    assert_true(f == fx);
    assert_true(fabs(rep.gnorm - sqrt(dot(n, g, g))) <= 1e-12 * rep.gnorm + 1e-300);
    assert_true(rep.iterations > 0 && rep.iterations <= 1000);
    assert_int_equal(rep.evaluations, o.evaluations);
    assert_true(rep.evaluations > rep.iterations);
  }
}

static void test_ill_conditioned(void **state) {
  enum { N = 100 };
  double a[N], c[N], x[N], fx, err = 0.0;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  objective o;
  tplvm_result r;
  test_rng rng = {0x1111ull};
  int i;
  (void)state;
  for (i = 0; i < N; ++i) {
    a[i] = pow(10.0, 6.0 * i / (N - 1.0)); /* 1 .. 1e6 */
    c[i] = 2.0 * test_uniform(&rng) - 1.0;
    x[i] = 0.0;
  }
  obj_init(&o, quad, N);
  o.a = a; o.c = c;
  tplvm_lbfgs_param_init(&prm);
  prm.epsilon = 1e-10;
  prm.past = 0;
  prm.max_iterations = 20000;
  r = tplvm_lbfgs(NULL, N, x, &fx, evaluate, NULL, &o, &prm, NULL, &rep);
  printf("  quadratic cond 1e6: %s, %d iterations\n", tplvm_result_string(r), rep.iterations);
  assert_true(r == TPLVM_STOP_GRADIENT);
  for (i = 0; i < N; ++i) err = fabs(x[i] - c[i]) > err ? fabs(x[i] - c[i]) : err;
  CHECK_LE(err, 1e-8, "quadratic minimiser");
  CHECK_LE(fx, 1e-12, "quadratic minimum");
}

/* ---- stop reasons ------------------------------------------------------------------------ */

static void test_max_iterations(void **state) {
  double x[10], x0[10], g[10], f0, fx;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  objective o;
  (void)state;
  obj_init(&o, rosen, 10);
  rosen_start(10, x);
  memcpy(x0, x, sizeof x);
  f0 = rosen(x0, g, 10, &o);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = 3;
  assert_int_equal(tplvm_lbfgs(NULL, 10, x, &fx, evaluate, NULL, &o, &prm, NULL, &rep),
                   TPLVM_STOP_MAX_ITERATIONS);
  assert_int_equal(rep.iterations, 3);
  assert_int_equal(rep.status, TPLVM_STOP_MAX_ITERATIONS);
  assert_true(fx < f0);
  assert_true(rosen(x, g, 10, &o) == fx);
  assert_true(rep.fx == fx);
}

/* max_evaluations caps the objective evaluations of the whole run: the best point so far is
   kept, the count is within the cap, and a negative cap is refused. */
static void test_max_evaluations(void **state) {
  double x[10], x0[10], g[10], f0, fx;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  objective o;
  int cap;
  (void)state;
  obj_init(&o, rosen, 10);
  for (cap = 1; cap <= 40; cap += 13) {
    rosen_start(10, x);
    memcpy(x0, x, sizeof x);
    f0 = rosen(x0, g, 10, &o);
    tplvm_lbfgs_param_init(&prm);
    prm.max_evaluations = cap;
    assert_int_equal(tplvm_lbfgs(NULL, 10, x, &fx, evaluate, NULL, &o, &prm, NULL, &rep),
                     TPLVM_STOP_MAX_EVALUATIONS);
    assert_true(rep.evaluations <= cap);
    assert_true(fx <= f0);
    assert_true(cap == 1 || fx < f0);
    assert_true(rosen(x, g, 10, &o) == fx);
  }
  tplvm_lbfgs_param_init(&prm);
  prm.max_evaluations = -1;
  assert_int_equal(tplvm_lbfgs_param_validate(&prm), TPLVM_ERR_INVALID_MAX_EVALUATIONS);
  assert_int_equal(tplvm_lbfgs(NULL, 10, x, &fx, evaluate, NULL, &o, &prm, NULL, &rep),
                   TPLVM_ERR_INVALID_MAX_EVALUATIONS);
}

static void test_already_minimized(void **state) {
  double x[10], fx = -1.0;
  tplvm_lbfgs_info rep;
  objective o;
  int i;
  (void)state;
  obj_init(&o, rosen, 10);
  for (i = 0; i < 10; ++i) x[i] = 1.0;
  assert_int_equal(tplvm_lbfgs(NULL, 10, x, &fx, evaluate, progress, &o, NULL, NULL, &rep),
                   TPLVM_ALREADY_MINIMIZED);
  assert_int_equal(rep.iterations, 0);
  assert_int_equal(o.calls, 0);
  assert_int_equal(o.evaluations, 1);
  assert_true(fx == 0.0 && rep.fx == 0.0);
  for (i = 0; i < 10; ++i) assert_true(x[i] == 1.0);
}

static void test_cancel(void **state) {
  double x[10], last[10], fx;
  tplvm_lbfgs_info rep;
  objective o;
  (void)state;
  obj_init(&o, rosen, 10);
  o.cancel_at = 5;
  o.last_x = last;
  rosen_start(10, x);
  assert_int_equal(tplvm_lbfgs(NULL, 10, x, &fx, evaluate, progress, &o, NULL, NULL, &rep),
                   TPLVM_CANCELLED);
  assert_int_equal(rep.iterations, 5);
  assert_int_equal(o.calls, 5);
  assert_memory_equal(x, last, sizeof x); /* x is the iterate the callback saw last */
  assert_true(fx == o.last_fx);
}

static void test_wrong_gradient(void **state) {
  static const double SCALES[] = {-1.0, -0.01, 3.0};
  int s;
  (void)state;
  for (s = 0; s < 3; ++s) {
    double x[10], g[10], f0, fx = NAN;
    tplvm_lbfgs_info rep;
    objective o;
    tplvm_result r;
    int i;
    obj_init(&o, rosen, 10);
    o.grad_scale = SCALES[s];
    rosen_start(10, x);
    f0 = rosen(x, g, 10, &o);
    r = tplvm_lbfgs(NULL, 10, x, &fx, evaluate, NULL, &o, NULL, NULL, &rep);
    printf("  gradient x %g: %s after %d iterations\n", SCALES[s], tplvm_result_string(r),
           rep.iterations);
    assert_true(r > 0);
    if (SCALES[s] < 0.0) assert_int_equal(r, TPLVM_STOP_LINESEARCH);
    for (i = 0; i < 10; ++i) assert_true(x[i] == x[i]);
    assert_true(fx <= f0);
    assert_true(rosen(x, g, 10, &o) == fx);
  }
}

static void test_nan_barrier(void **state) {
  double x[3], fx, a[3] = {1.0, 1.0, 1.0}, c[3] = {1.8, 0.0, 0.0};
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  objective o;
  tplvm_result r;
  (void)state;
  /* Rosenbrock inside |x| <= 2 (the minimiser (1,1) has norm 1.41) */
  obj_init(&o, rosen, 2);
  o.barrier = 2.0;
  rosen_start(2, x);
  r = tplvm_lbfgs(NULL, 2, x, &fx, evaluate, NULL, &o, NULL, NULL, &rep);
  printf("  rosenbrock with a NaN barrier: %s, %d NaN evaluations\n", tplvm_result_string(r),
         o.nan_hits);
  assert_true(r == TPLVM_STOP_GRADIENT || r == TPLVM_STOP_DECREASE);
  CHECK_LE(fabs(x[0] - 1.0) + fabs(x[1] - 1.0), 2e-4, "barrier rosenbrock");
  /* a quadratic whose line search must extrapolate through the barrier (tight curvature) */
  obj_init(&o, quad, 3);
  o.a = a; o.c = c;
  o.barrier = 2.0;
  x[0] = -1.8; x[1] = 0.0; x[2] = 0.0;
  tplvm_lbfgs_param_init(&prm);
  prm.wolfe = 0.1;
  r = tplvm_lbfgs(NULL, 3, x, &fx, evaluate, NULL, &o, &prm, NULL, &rep);
  printf("  quadratic with a NaN barrier: %s, %d NaN evaluations\n", tplvm_result_string(r),
         o.nan_hits);
  assert_true(o.nan_hits > 0);
  assert_true(r == TPLVM_STOP_GRADIENT || r == TPLVM_STOP_DECREASE);
  CHECK_LE(fabs(x[0] - 1.8) + fabs(x[1]) + fabs(x[2]), 1e-4, "barrier quadratic");
}

static void test_not_finite_start(void **state) {
  int mode;
  (void)state;
  for (mode = 1; mode <= 4; ++mode) {
    double x[4] = {0.5, -0.5, 0.25, 2.0}, keep[4], fx = 123.0;
    tplvm_lbfgs_info rep;
    objective o;
    tplvm_result r;
    obj_init(&o, rosen, 4);
    memcpy(keep, x, sizeof x);
    if (mode < 4) o.nan_at_start = mode;
    else x[2] = NAN;
    memcpy(keep, x, sizeof x);
    r = tplvm_lbfgs(NULL, 4, x, &fx, evaluate, progress, &o, NULL, NULL, &rep);
    if (mode < 4) {
      assert_int_equal(r, TPLVM_ERR_OBJECTIVE_NOT_FINITE);
      assert_int_equal(rep.status, TPLVM_ERR_OBJECTIVE_NOT_FINITE);
      assert_int_equal(o.evaluations, 1);
      assert_memory_equal(x, keep, sizeof x);
    } else {
      assert_int_equal(r, TPLVM_ERR_NOT_FINITE);
      assert_int_equal(o.evaluations, 0);
    }
    assert_true(fx == 123.0);
    assert_int_equal(o.calls, 0);
  }
}

/* ---- strong Wolfe ------------------------------------------------------------------------ */

static void test_wolfe_conditions(void **state) {
  static const double C2[] = {0.9, 0.5, 0.1};
  int s, i;
  (void)state;
  for (s = 0; s < 3; ++s) {
    int n = 10;
    double x[10], px[10], pg[10], fx;
    tplvm_lbfgs_param prm;
    tplvm_lbfgs_info rep;
    objective o;
    obj_init(&o, rosen, n);
    tplvm_lbfgs_param_init(&prm);
    prm.wolfe = C2[s];
    o.c2 = C2[s];
    o.c1 = prm.ftol;
    rosen_start(n, x);
    for (i = 0; i < n; ++i) px[i] = x[i];
    o.prev_f = rosen(px, pg, n, &o);
    o.prev_x = px;
    o.prev_g = pg;
    assert_true(tplvm_lbfgs(NULL, n, x, &fx, evaluate, progress, &o, &prm, NULL, &rep) > 0);
    printf("  wolfe c2=%.1f: %d iterations, %d curvature / %d Armijo / %d monotone violations\n",
           C2[s], rep.iterations, o.wolfe_violations, o.armijo_violations,
           o.monotone_violations);
    assert_int_equal(o.calls, rep.iterations);
    assert_int_equal(o.monotone_violations, 0);
    assert_int_equal(o.armijo_violations, 0);
    assert_int_equal(o.wolfe_violations, 0);
  }
}

/* ---- parameters -------------------------------------------------------------------------- */

static void expect_param(tplvm_lbfgs_param p, tplvm_result want) {
  double x[2] = {-1.2, 1.0};
  objective o;
  obj_init(&o, rosen, 2);
  assert_int_equal(tplvm_lbfgs_param_validate(&p), want);
  assert_int_equal(tplvm_lbfgs(NULL, 2, x, NULL, evaluate, NULL, &o, &p, NULL, NULL), want);
  assert_int_equal(o.evaluations, 0);
  assert_true(x[0] == -1.2 && x[1] == 1.0);
}

static void test_param_validation(void **state) {
  tplvm_lbfgs_param d, p;
  (void)state;
  tplvm_lbfgs_param_init(&d);
  assert_int_equal(tplvm_lbfgs_param_validate(&d), TPLVM_OK);
  assert_int_equal(d.m, 8);
  assert_true(d.epsilon == 1e-5 && d.past == 5 && d.delta == 1e-10);
  assert_true(d.max_iterations == 1000 && d.max_linesearch == 40);
  assert_true(d.min_step == 1e-20 && d.max_step == 1e20 && d.ftol == 1e-4 && d.wolfe == 0.9);
  assert_int_equal(tplvm_lbfgs_param_validate(NULL), TPLVM_ERR_NULL_ARGUMENT);
  p = d; p.m = 0; expect_param(p, TPLVM_ERR_INVALID_M);
  p = d; p.m = -3; expect_param(p, TPLVM_ERR_INVALID_M);
  p = d; p.epsilon = -1.0; expect_param(p, TPLVM_ERR_INVALID_EPSILON);
  p = d; p.epsilon = NAN; expect_param(p, TPLVM_ERR_INVALID_EPSILON);
  p = d; p.past = -1; expect_param(p, TPLVM_ERR_INVALID_PAST);
  p = d; p.delta = -1.0; expect_param(p, TPLVM_ERR_INVALID_DELTA);
  p = d; p.delta = NAN; expect_param(p, TPLVM_ERR_INVALID_DELTA);
  p = d; p.max_iterations = -1; expect_param(p, TPLVM_ERR_INVALID_MAX_ITERATIONS);
  p = d; p.max_linesearch = 0; expect_param(p, TPLVM_ERR_INVALID_MAX_LINESEARCH);
  p = d; p.min_step = 0.0; expect_param(p, TPLVM_ERR_INVALID_MIN_STEP);
  p = d; p.min_step = -1e-3; expect_param(p, TPLVM_ERR_INVALID_MIN_STEP);
  p = d; p.max_step = p.min_step; expect_param(p, TPLVM_ERR_INVALID_MAX_STEP);
  p = d; p.max_step = 0.5 * p.min_step; expect_param(p, TPLVM_ERR_INVALID_MAX_STEP);
  p = d; p.max_step = INFINITY; expect_param(p, TPLVM_ERR_INVALID_MAX_STEP);
  p = d; p.ftol = 0.0; expect_param(p, TPLVM_ERR_INVALID_FTOL);
  p = d; p.ftol = 0.5; expect_param(p, TPLVM_ERR_INVALID_FTOL);
  p = d; p.ftol = NAN; expect_param(p, TPLVM_ERR_INVALID_FTOL);
  p = d; p.wolfe = p.ftol; expect_param(p, TPLVM_ERR_INVALID_WOLFE);
  p = d; p.wolfe = 0.5 * p.ftol; expect_param(p, TPLVM_ERR_INVALID_WOLFE);
  p = d; p.wolfe = 1.0; expect_param(p, TPLVM_ERR_INVALID_WOLFE);
  /* boundary values that are allowed */
  p = d; p.m = 1; p.epsilon = 0.0; p.past = 0; p.delta = 0.0; p.max_iterations = 0;
  p.max_linesearch = 1; p.ftol = 0.49; p.wolfe = 0.495;
  assert_int_equal(tplvm_lbfgs_param_validate(&p), TPLVM_OK);
  /* other arguments */
  {
    double x[2] = {1, 2};
    objective o;
    obj_init(&o, rosen, 2);
    assert_int_equal(tplvm_lbfgs(NULL, 2, NULL, NULL, evaluate, NULL, &o, NULL, NULL, NULL),
                     TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_lbfgs(NULL, 2, x, NULL, NULL, NULL, &o, NULL, NULL, NULL),
                     TPLVM_ERR_NULL_ARGUMENT);
    assert_int_equal(tplvm_lbfgs(NULL, 0, x, NULL, evaluate, NULL, &o, NULL, NULL, NULL),
                     TPLVM_ERR_INVALID_SIZE);
    assert_int_equal(o.evaluations, 0);
  }
  assert_true(tplvm_lbfgs_workspace_size(0, 8) == 0);
  assert_true(tplvm_lbfgs_workspace_size(10, 0) == 0);
  assert_true(tplvm_lbfgs_workspace_size(10, 8) >= (10 * (2 * 8 + 4)) * sizeof(double));
}

/* ---- workspace --------------------------------------------------------------------------- */

static void test_workspace(void **state) {
  static const int MS[] = {1, 5, 20};
  int s;
  (void)state;
  for (s = 0; s < 3; ++s) {
    int n = 10, i;
    double x[10], x2[10], fx, fx2;
    size_t bytes = tplvm_lbfgs_workspace_size(n, MS[s]);
    unsigned char *raw = (unsigned char *)malloc(bytes + 1);
    tplvm_lbfgs_param prm;
    tplvm_lbfgs_info rep, rep2;
    test_alloc al;
    tplvm_context ctx = test_context(&al, TPLVM_BACKEND_DEFAULT);
    objective o;
    tplvm_result r, r2;
    assert_non_null(raw);
    assert_true(bytes > 0);
    for (i = 0; i < (int)bytes + 1; ++i) raw[i] = 0xff; /* NaN garbage */
    tplvm_lbfgs_param_init(&prm);
    prm.m = MS[s];
    obj_init(&o, rosen, n);
    rosen_start(n, x);
    r = tplvm_lbfgs(&ctx, n, x, &fx, evaluate, NULL, &o, &prm, raw + 1, &rep);
    assert_int_equal(al.calls, 0); /* nothing allocated with caller workspace */
    assert_true(r == TPLVM_STOP_GRADIENT || r == TPLVM_STOP_DECREASE);
    for (i = 0; i < n; ++i) CHECK_LE(fabs(x[i] - 1.0), 1e-4, "workspace run");
    /* the same run with allocated workspace gives the same iterates */
    obj_init(&o, rosen, n);
    rosen_start(n, x2);
    r2 = tplvm_lbfgs(&ctx, n, x2, &fx2, evaluate, NULL, &o, &prm, NULL, &rep2);
    assert_int_equal(r2, r);
    assert_int_equal(al.calls, 1);
    assert_int_equal(al.live, 0);
    assert_memory_equal(x, x2, sizeof x);
    assert_int_equal(rep.iterations, rep2.iterations);
    free(raw);
  }
}

/* ---- gradient checker -------------------------------------------------------------------- */

static void test_check_gradient(void **state) {
  enum { N = 12 };
  double x[N], keep[N];
  tplvm_gradient_info chk, keepchk;
  objective o;
  test_rng r = {0x777ull};
  int i, idx;
  (void)state;
  for (i = 0; i < N; ++i) x[i] = 2.0 * test_normal(&r);
  memcpy(keep, x, sizeof x);
  obj_init(&o, smooth, N);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, 0.0, 1e-8, &chk), TPLVM_OK);
  printf("  check_gradient (correct): max_error %.3g, max_rel_error %.3g\n", chk.max_error,
         chk.max_rel_error);
  CHECK_LE(chk.max_error, 1e-8, "correct gradient");
  CHECK_LE(chk.max_rel_error, 1e-6, "correct gradient (componentwise)");
  assert_true(chk.worst_index >= 0 && chk.worst_index < N);
  assert_memory_equal(x, keep, sizeof x); /* x restored */
  for (idx = 0; idx < N; idx += 5) {
    o.wrong_index = idx;
    assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, 1e-5, 1e-8, &chk), TPLVM_OK);
    assert_int_equal(chk.worst_index, idx);
    assert_true(chk.max_error > 0.02);
    assert_true(chk.max_rel_error > 0.02);
    assert_memory_equal(x, keep, sizeof x);
  }
  /* errors leave the output alone */
  o.wrong_index = -1;
  memset(&chk, 0x5a, sizeof chk);
  keepchk = chk;
  assert_int_equal(tplvm_check_gradient(NULL, NULL, &o, N, x, 0.0, 0.0, &chk), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, NULL, 0.0, 0.0, &chk), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, 0.0, 0.0, NULL), TPLVM_ERR_NULL_ARGUMENT);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, 0, x, 0.0, 0.0, &chk), TPLVM_ERR_INVALID_SIZE);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, -1.0, 0.0, &chk), TPLVM_ERR_INVALID_STEP);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, NAN, 0.0, &chk), TPLVM_ERR_INVALID_STEP);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, INFINITY, 0.0, &chk), TPLVM_ERR_INVALID_STEP);
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, 0.0, -1.0, &chk), TPLVM_ERR_INVALID_FLOOR);
  o.nan_at_start = 1;
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, 0.0, 0.0, &chk), TPLVM_ERR_OBJECTIVE_NOT_FINITE);
  o.nan_at_start = 0;
  x[3] = NAN;
  assert_int_equal(tplvm_check_gradient(NULL, evaluate, &o, N, x, 0.0, 0.0, &chk), TPLVM_ERR_NOT_FINITE);
  assert_memory_equal(&chk, &keepchk, sizeof chk);
}

int tplvm_test_optim(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_rosenbrock),
    cmocka_unit_test(test_ill_conditioned),
    cmocka_unit_test(test_max_iterations),
    cmocka_unit_test(test_max_evaluations),
    cmocka_unit_test(test_already_minimized),
    cmocka_unit_test(test_cancel),
    cmocka_unit_test(test_wrong_gradient),
    cmocka_unit_test(test_nan_barrier),
    cmocka_unit_test(test_not_finite_start),
    cmocka_unit_test(test_wolfe_conditions),
    cmocka_unit_test(test_param_validation),
    cmocka_unit_test(test_workspace),
    cmocka_unit_test(test_check_gradient),
  };
  return cmocka_run_group_tests_name("optim", tests, NULL, NULL);
}
