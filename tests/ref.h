/* Reference computations shared by the test groups: written plainly, independently of the
   library, so the tests compare tplvm against something it did not compute itself. */
#ifndef TPLVM_TESTS_REF_H
#define TPLVM_TESTS_REF_H
#include "common.h"

/* fails the test when v > tol, printing what was compared and where */
static inline void check_le_(double v, double tol, const char *what, const char *where,
                             const char *file, int line) {
  if (!(v <= tol)) {
    print_error("%s [%s] = %.6g exceeds %.3g\n", what, where, v, tol);
    _fail(file, line);
  }
}
#define CHECK_LE(v, tol, where) check_le_((v), (tol), #v, (where), __FILE__, __LINE__)

/* Cholesky in place (lower, row-major n x n), -1 if not positive definite; solves with it */
static inline int ref_chol(int n, double *a) { /* in place, lower, row-major n x n */
  int i, j, k;
  for (j = 0; j < n; ++j) {
    double s = a[j * n + j];
    for (k = 0; k < j; ++k) s -= a[j * n + k] * a[j * n + k];
    if (!(s > 0.0)) return -1;
    a[j * n + j] = sqrt(s);
    for (i = j + 1; i < n; ++i) {
      double t = a[i * n + j];
      for (k = 0; k < j; ++k) t -= a[i * n + k] * a[j * n + k];
      a[i * n + j] = t / a[j * n + j];
    }
  }
  return 0;
}
static inline void ref_forward(int n, const double *l, double *v) { /* L v' = v */
  int i, k;
  for (i = 0; i < n; ++i) {
    double s = v[i];
    for (k = 0; k < i; ++k) s -= l[i * n + k] * v[k];
    v[i] = s / l[i * n + i];
  }
}
static inline void ref_backward(int n, const double *l, double *v) { /* L^T v' = v */
  int i, k;
  for (i = n - 1; i >= 0; --i) {
    double s = v[i];
    for (k = i + 1; k < n; ++k) s -= l[k * n + i] * v[k];
    v[i] = s / l[i * n + i];
  }
}

/* 3 x 3 rotations: row-major, column vectors, degrees */
static inline void ref_rot3(int axis, double deg, double *r) { /* about x (0), y (1), z (2) */
  double c = cos(deg * 3.14159265358979323846 / 180.0), s = sin(deg * 3.14159265358979323846 / 180.0);
  int b = (axis + 1) % 3, e = (axis + 2) % 3, i;
  for (i = 0; i < 9; ++i) r[i] = 0.0;
  r[axis * 3 + axis] = 1.0;
  r[b * 3 + b] = c; r[b * 3 + e] = -s;
  r[e * 3 + b] = s; r[e * 3 + e] = c;
}
static inline void ref_m3mul(const double *a, const double *b, double *c) { /* c = a b, may alias */
  double t[9];
  int i, j, k;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) {
      t[i * 3 + j] = 0.0;
      for (k = 0; k < 3; ++k) t[i * 3 + j] += a[i * 3 + k] * b[k * 3 + j];
    }
  memcpy(c, t, sizeof t);
}
static inline void ref_m3vec(const double *a, const double *v, double *w) { /* w = a v */
  double t[3];
  int i;
  for (i = 0; i < 3; ++i) t[i] = a[i * 3] * v[0] + a[i * 3 + 1] * v[1] + a[i * 3 + 2] * v[2];
  memcpy(w, t, sizeof t);
}
static inline void ref_m3transpose(const double *a, double *t) {
  int i, j;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) t[j * 3 + i] = a[i * 3 + j];
}
static inline void ref_m3eye(double *r) {
  memset(r, 0, 9 * sizeof(double));
  r[0] = r[4] = r[8] = 1.0;
}
#endif
