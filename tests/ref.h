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

/* k(a, b) of node t of kernel k at log hyperparameters lp, evaluated from the definitions in
   the header's >>kernels section (recursive from the node, not the library's forward pass);
   same: a and b are the same point (white applies). ref_k_lp: the whole kernel (its root) at
   lp; ref_k: at the kernel's own log_params. */
static inline double ref_knode(const tplvm_kernel *k, const double *lp, int t, int q,
                               const double *a, const double *b, int same) {
  const tplvm_kernel_node *nd = &k->node[t];
  double s = 0.0;
  int c;
  switch (nd->type) {
    case TPLVM_KERNEL_RBF:
      for (c = 0; c < q; ++c) s += (a[c] - b[c]) * (a[c] - b[c]);
      return exp(lp[nd->param]) * exp(-0.5 * exp(lp[nd->param + 1]) * s);
    case TPLVM_KERNEL_WHITE: return same ? 1.0 / exp(lp[nd->param]) : 0.0;
    case TPLVM_KERNEL_BIAS: return exp(lp[nd->param]);
    case TPLVM_KERNEL_LINEAR:
      for (c = 0; c < q; ++c) s += a[c] * b[c];
      return exp(lp[nd->param]) * s;
    case TPLVM_KERNEL_RBF_ARD: /* theta1 exp(-1/2 sum_c w_c (a_c - b_c)^2), one w per dim */
      if (nd->dims != q) fail_msg("RBF_ARD leaf of %d dims on %d-D points", nd->dims, q);
      for (c = 0; c < nd->dims; ++c)
        s += exp(lp[nd->param + 1 + c]) * (a[c] - b[c]) * (a[c] - b[c]);
      return exp(lp[nd->param]) * exp(-0.5 * s);
    case TPLVM_KERNEL_SUM:
      return ref_knode(k, lp, nd->a, q, a, b, same) + ref_knode(k, lp, nd->b, q, a, b, same);
    case TPLVM_KERNEL_PRODUCT:
      return ref_knode(k, lp, nd->a, q, a, b, same) * ref_knode(k, lp, nd->b, q, a, b, same);
    default: fail_msg("unknown kernel node"); return 0.0;
  }
}
static inline double ref_k_lp(const tplvm_kernel *k, const double *lp, int q, const double *a,
                              const double *b, int same) {
  return ref_knode(k, lp, k->n_nodes - 1, q, a, b, same);
}
static inline double ref_k(const tplvm_kernel *k, int q, const double *a, const double *b,
                           int same) {
  return ref_knode(k, k->log_params, k->n_nodes - 1, q, a, b, same);
}

/* A GP with m inputs xin (m x q, copied) and outputs z (m x cols, optional when cols is 0):
   the Cholesky factor of K = k(xin, xin) (white on the diagonal) and K^-1 Z, by ref_k and
   ref_chol. */
typedef struct ref_gp {
  int m, q, cols;
  tplvm_kernel k;
  double *xin, *l, *alpha;
} ref_gp;
static inline void ref_gp_init(ref_gp *g, const tplvm_kernel *k, int m, int q, const double *xin,
                               int cols, const double *z) {
  double *tmp = dalloc((size_t)m);
  int i, j, c;
  g->m = m; g->q = q; g->cols = cols; g->k = *k;
  g->xin = dalloc((size_t)m * q);
  memcpy(g->xin, xin, (size_t)m * q * sizeof(double));
  g->l = dalloc((size_t)m * m);
  g->alpha = dalloc((size_t)m * (cols ? cols : 1));
  for (i = 0; i < m; ++i)
    for (j = 0; j < m; ++j) g->l[i * m + j] = ref_k(k, q, xin + i * q, xin + j * q, i == j);
  assert_int_equal(ref_chol(m, g->l), 0);
  for (c = 0; c < cols; ++c) {
    for (i = 0; i < m; ++i) tmp[i] = z[i * cols + c];
    ref_forward(m, g->l, tmp);
    ref_backward(m, g->l, tmp);
    for (i = 0; i < m; ++i) g->alpha[i * cols + c] = tmp[i];
  }
  free(tmp);
}
static inline void ref_gp_free(ref_gp *g) {
  free(g->xin); free(g->l); free(g->alpha);
  memset(g, 0, sizeof *g);
}
/* the posterior mean (cols values, into mean) and variance (white included, returned) at x */
static inline double ref_gp_point(const ref_gp *g, const double *x, double *mean) {
  double *ks = dalloc((size_t)g->m), s2;
  int i, c;
  for (i = 0; i < g->m; ++i) ks[i] = ref_k(&g->k, g->q, g->xin + i * g->q, x, 0);
  for (c = 0; c < g->cols; ++c) {
    double s = 0.0;
    for (i = 0; i < g->m; ++i) s += ks[i] * g->alpha[i * g->cols + c];
    mean[c] = s;
  }
  ref_forward(g->m, g->l, ks);
  s2 = ref_k(&g->k, g->q, x, x, 1);
  for (i = 0; i < g->m; ++i) s2 -= ks[i] * ks[i];
  free(ks);
  return s2;
}

/* Sparse GP terms (header NOTES: sparse approximations), formed densely with N x N matrices:
   K_uu = k_f(Z, Z) + eps I, K_uf = k_f(Z, X), Q_ff = K_fu K_uu^-1 K_uf, C = Q_ff + Lambda with
   Lambda = s^2 I (DTC, VFE) or s^2 I + diag(K_ff - Q_ff) (FITC). k_f is the kernel without its
   white noise (ref_k with same = 0), s^2 = k(x, x) - k_f(x, x) its noise. type: a
   tplvm_sparse_type; jitter as in tplvm_sparse_desc (0: 1e-6, < 0: none), eps = jitter times
   the mean of diag k_f(Z, Z). */
static inline double ref_sparse_eps(const tplvm_kernel *k, int m, int q, const double *z,
                                    double jitter) {
  double s = 0.0;
  int a;
  if (jitter < 0.0) return 0.0;
  for (a = 0; a < m; ++a) s += ref_k(k, q, z + a * q, z + a * q, 0);
  return (jitter == 0.0 ? 1e-6 : jitter) * s / m;
}
static inline double ref_sparse_noise(const tplvm_kernel *k, int q, const double *x) {
  return ref_k(k, q, x, x, 1) - ref_k(k, q, x, x, 0);
}
/* The dense parts: kuu (m x m, unfactored), luu (its Cholesky factor), kuf (m x n), qff
   (n x n), lam (n, Lambda's diagonal); returns s^2, *dtr gets tr(K_ff - Q_ff). */
static inline double ref_sparse_parts(const tplvm_kernel *k, int type, int n, int q,
                                      const double *x, int m, const double *z, double jitter,
                                      double *kuu, double *luu, double *kuf, double *qff,
                                      double *lam, double *dtr) {
  double eps = ref_sparse_eps(k, m, q, z, jitter), s2 = ref_sparse_noise(k, q, x);
  double *vt = dalloc((size_t)n * m); /* row i: L_uu^-1 K_uf column i */
  int a, b, i, j;
  for (a = 0; a < m; ++a)
    for (b = 0; b < m; ++b)
      kuu[a * m + b] = ref_k(k, q, z + a * q, z + b * q, 0) + (a == b ? eps : 0.0);
  memcpy(luu, kuu, (size_t)m * m * sizeof(double));
  assert_int_equal(ref_chol(m, luu), 0);
  for (a = 0; a < m; ++a)
    for (i = 0; i < n; ++i) kuf[a * n + i] = ref_k(k, q, z + a * q, x + i * q, 0);
  for (i = 0; i < n; ++i) {
    for (a = 0; a < m; ++a) vt[i * m + a] = kuf[a * n + i];
    ref_forward(m, luu, vt + i * m);
  }
  for (i = 0; i < n; ++i)
    for (j = 0; j < n; ++j) {
      double s = 0.0;
      for (a = 0; a < m; ++a) s += vt[i * m + a] * vt[j * m + a];
      qff[i * n + j] = s;
    }
  *dtr = 0.0;
  for (i = 0; i < n; ++i) {
    double di = ref_k(k, q, x + i * q, x + i * q, 0) - qff[i * n + i];
    *dtr += di;
    lam[i] = s2 + (type == TPLVM_SPARSE_FITC ? di : 0.0);
  }
  free(vt);
  return s2;
}
/* weight [d/2 ln|C| + 1/2 tr(C^-1 Y Y^T) (+ VFE: d/(2 s^2) tr(K_ff - Q_ff))] for inputs x
   (n x q), outputs y (n x d, ld d, already normalised), inducing inputs z (m x q) */
static inline double ref_sparse_term(const tplvm_kernel *k, int type, int n, int q,
                                     const double *x, int d, const double *y, int m,
                                     const double *z, double jitter, double weight) {
  double *kuu = dalloc((size_t)m * m), *luu = dalloc((size_t)m * m);
  double *kuf = dalloc((size_t)m * n), *c = dalloc((size_t)n * n), *lam = dalloc((size_t)n);
  double *v = dalloc((size_t)n), s2, dtr, logdet = 0.0, tr = 0.0, f;
  int i, col;
  s2 = ref_sparse_parts(k, type, n, q, x, m, z, jitter, kuu, luu, kuf, c, lam, &dtr);
  for (i = 0; i < n; ++i) c[i * n + i] += lam[i];
  assert_int_equal(ref_chol(n, c), 0);
  for (i = 0; i < n; ++i) logdet += 2.0 * log(c[i * n + i]);
  for (col = 0; col < d; ++col) {
    for (i = 0; i < n; ++i) v[i] = y[i * d + col];
    ref_forward(n, c, v);
    for (i = 0; i < n; ++i) tr += v[i] * v[i];
  }
  f = 0.5 * d * logdet + 0.5 * tr;
  if (type == TPLVM_SPARSE_VFE) f += 0.5 * d * dtr / s2;
  free(kuu); free(luu); free(kuf); free(c); free(lam); free(v);
  return weight * f;
}
/* The sparse posterior at xs (q entries): mean (d entries, normalised units) =
   k_f(xs, Z) A_u^-1 K_uf Lambda^-1 Y, returned variance k_f(xs, xs) - k*^T (K_uu^-1 - A_u^-1) k*
   (+ s^2 with include_noise), A_u = K_uu + K_uf Lambda^-1 K_fu. A_u is used through
   A_u = L_uu B L_uu^T, B = I + V Lambda^-1 V^T, V = L_uu^-1 K_uf (L_uu the Cholesky factor of
   K_uu): formed as the sum, A_u squares K_uu's conditioning, and after a fit (small noise,
   wide kernels) the reference would lose more digits than the library. With w = L_uu^-1 k*:
   k*^T K_uu^-1 k* = |w|^2, k*^T A_u^-1 k* = w^T B^-1 w, the mean w^T B^-1 V Lambda^-1 Y. */
static inline double ref_sparse_predict(const tplvm_kernel *k, int type, int n, int q,
                                        const double *x, int d, const double *y, int m,
                                        const double *z, double jitter, const double *xs,
                                        double *mean, int include_noise) {
  double *kuu = dalloc((size_t)m * m), *luu = dalloc((size_t)m * m);
  double *kuf = dalloc((size_t)m * n), *qff = dalloc((size_t)n * n), *lam = dalloc((size_t)n);
  double *v = dalloc((size_t)m * n), *bm = dalloc((size_t)m * m), *w = dalloc((size_t)m);
  double *b = dalloc((size_t)m), *t = dalloc((size_t)m), s2, dtr, var;
  int a, c, i, col;
  s2 = ref_sparse_parts(k, type, n, q, x, m, z, jitter, kuu, luu, kuf, qff, lam, &dtr);
  for (i = 0; i < n; ++i) { /* V = L_uu^-1 K_uf, column by column */
    for (a = 0; a < m; ++a) t[a] = kuf[a * n + i];
    ref_forward(m, luu, t);
    for (a = 0; a < m; ++a) v[a * n + i] = t[a];
  }
  for (a = 0; a < m; ++a)
    for (c = 0; c < m; ++c) {
      double s = a == c ? 1.0 : 0.0;
      for (i = 0; i < n; ++i) s += v[a * n + i] * v[c * n + i] / lam[i];
      bm[a * m + c] = s;
    }
  assert_int_equal(ref_chol(m, bm), 0);
  for (a = 0; a < m; ++a) w[a] = ref_k(k, q, z + a * q, xs, 0);
  ref_forward(m, luu, w);
  for (col = 0; col < d && mean; ++col) {
    double s = 0.0;
    for (a = 0; a < m; ++a) {
      double u = 0.0;
      for (i = 0; i < n; ++i) u += v[a * n + i] * y[i * d + col] / lam[i];
      b[a] = u;
    }
    ref_forward(m, bm, b);
    ref_backward(m, bm, b);
    for (a = 0; a < m; ++a) s += w[a] * b[a];
    mean[col] = s;
  }
  var = ref_k(k, q, xs, xs, 0);
  for (a = 0; a < m; ++a) var -= w[a] * w[a];
  memcpy(b, w, (size_t)m * sizeof(double));
  ref_forward(m, bm, b);
  for (a = 0; a < m; ++a) var += b[a] * b[a];
  if (include_noise) var += s2;
  free(kuu); free(luu); free(kuf); free(qff); free(lam); free(v); free(bm); free(w); free(b);
  free(t);
  return var;
}

/* An exact GP term, weight [d/2 ln|K| + 1/2 tr(K^-1 Y Y^T)], K = k(x, x) with its white
   noise, by ref_k and ref_chol. */
static inline double ref_exact_term(const tplvm_kernel *k, int n, int q, const double *x, int d,
                             const double *y, double weight) {
  double *kk = dalloc((size_t)n * n), *v = dalloc((size_t)n), logdet = 0.0, tr = 0.0;
  int i, j, c;
  for (i = 0; i < n; ++i)
    for (j = 0; j < n; ++j) kk[i * n + j] = ref_k(k, q, x + i * q, x + j * q, i == j);
  assert_int_equal(ref_chol(n, kk), 0);
  for (i = 0; i < n; ++i) logdet += 2.0 * log(kk[i * n + i]);
  for (c = 0; c < d; ++c) {
    for (i = 0; i < n; ++i) v[i] = y[i * d + c];
    ref_forward(n, kk, v);
    for (i = 0; i < n; ++i) tr += v[i] * v[i];
  }
  free(kk);
  free(v);
  return weight * (0.5 * d * logdet + 0.5 * tr);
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
/* The rules animation tools' BVH importers hold a file to (Blender's among them): every ROOT
   and JOINT has exactly one CHANNELS line, before its children; the root has Xposition
   Yposition Zposition then three rotations; every other joint three rotations, or three
   positions then three rotations; the rotations of a joint are three distinct axes; an End
   Site holds an OFFSET only; a joint with position channels has OFFSET 0 0 0 (importers take
   the channels as its whole local position); names are unique and hold no quote or
   backslash (they become animation paths); the motion has frames x channels numbers. Checked on the text
   alone, independently of the library's parser. Returns NULL when the text obeys them, else
   what it broke. */
static inline const char *ref_bvh_importer_rules(const char *text, size_t len) {
  char tok[128];
  size_t at = 0;
  int depth = 0, in_joint[300], chan_seen[300], total = 0, frames = -1, nvals = 0, in_motion = 0;
  int in_end = 0, njoints = 0, i;
  double off[300][3];
  static char names[1024][64];
  memset(in_joint, 0, sizeof in_joint);
  memset(chan_seen, 0, sizeof chan_seen);
#define REF_NEXT()                                                                      \
  do {                                                                                  \
    size_t n_ = 0;                                                                      \
    while (at < len && (text[at] == ' ' || text[at] == '\t' || text[at] == '\r' ||     \
                        text[at] == '\n'))                                              \
      ++at;                                                                             \
    while (at < len && !(text[at] == ' ' || text[at] == '\t' || text[at] == '\r' ||    \
                         text[at] == '\n') && n_ + 1 < sizeof tok)                      \
      tok[n_++] = text[at++];                                                           \
    tok[n_] = 0;                                                                        \
  } while (0)
  REF_NEXT();
  if (strcmp(tok, "HIERARCHY")) return "HIERARCHY first";
  for (;;) {
    REF_NEXT();
    if (!tok[0]) return "the file ends inside the hierarchy";
    if (in_motion) break;
    if (!strcmp(tok, "ROOT") || !strcmp(tok, "JOINT")) {
      int root = tok[0] == 'R';
      if (root != (depth == 0)) return "ROOT only at the top, JOINT only inside";
      if (depth > 0 && !chan_seen[depth]) return "a joint's CHANNELS line must precede its children";
      REF_NEXT(); /* the name */
      if (!tok[0] || !strcmp(tok, "{")) return "a joint without a name";
      if (strchr(tok, '"') || strchr(tok, '\\')) return "a quote or backslash in a name";
      for (i = 0; i < njoints && i < 1024; ++i)
        if (!strcmp(names[i], tok)) return "two joints with one name";
      if (njoints < 1024) {
        size_t l_ = strlen(tok) < sizeof names[0] ? strlen(tok) : sizeof names[0] - 1;
        memcpy(names[njoints], tok, l_);
        names[njoints][l_] = 0;
      }
      REF_NEXT();
      if (strcmp(tok, "{")) return "'{' after the joint name";
      ++depth;
      if (depth >= 300) return "nested too deeply";
      in_joint[depth] = root ? 2 : 1;
      chan_seen[depth] = 0;
      ++njoints;
    } else if (!strcmp(tok, "End")) {
      REF_NEXT();
      if (strcmp(tok, "Site")) return "End Site";
      if (!chan_seen[depth]) return "a joint's CHANNELS line must precede its End Site";
      REF_NEXT();
      if (strcmp(tok, "{")) return "'{' after End Site";
      REF_NEXT();
      if (strcmp(tok, "OFFSET")) return "an End Site holds an OFFSET";
      REF_NEXT(); REF_NEXT(); REF_NEXT();
      REF_NEXT();
      if (strcmp(tok, "}")) return "an End Site holds an OFFSET only";
      (void)in_end;
    } else if (!strcmp(tok, "OFFSET")) {
      for (i = 0; i < 3; ++i) {
        REF_NEXT();
        off[depth][i] = atof(tok);
      }
    } else if (!strcmp(tok, "CHANNELS")) {
      int n, c, axes = 0, pos = 0;
      if (depth < 1 || chan_seen[depth]) return "one CHANNELS line per joint";
      chan_seen[depth] = 1;
      REF_NEXT();
      n = atoi(tok);
      if (in_joint[depth] == 2 && n != 6) return "the root needs 6 channels";
      if (in_joint[depth] == 1 && n != 3 && n != 6) return "a joint needs 3 (or 6) channels";
      for (c = 0; c < n; ++c) {
        REF_NEXT();
        if (strlen(tok) != 9) return "unknown channel";
        if (!strcmp(tok + 1, "position")) {
          if (c >= n - 3 || tok[0] != "XYZ"[c]) return "positions come first, as X Y Z";
          ++pos;
        } else if (!strcmp(tok + 1, "rotation")) {
          int bit = tok[0] == 'X' ? 1 : tok[0] == 'Y' ? 2 : tok[0] == 'Z' ? 4 : 0;
          if (!bit || (axes & bit)) return "three distinct rotation axes";
          axes |= bit;
        } else {
          return "unknown channel";
        }
      }
      if (axes != 7 || pos != n - 3) return "three rotations (after three positions)";
      if (pos && (off[depth][0] != 0.0 || off[depth][1] != 0.0 || off[depth][2] != 0.0))
        return "a joint with position channels needs OFFSET 0 0 0";
      total += n;
    } else if (!strcmp(tok, "}")) {
      if (depth < 1) return "unbalanced '}'";
      if (!chan_seen[depth]) return "a joint without a CHANNELS line";
      --depth;
    } else if (!strcmp(tok, "MOTION")) {
      if (depth) return "MOTION inside the hierarchy";
      in_motion = 1;
      REF_NEXT();
      if (strcmp(tok, "Frames:")) return "Frames:";
      REF_NEXT();
      frames = atoi(tok);
      REF_NEXT();
      if (strcmp(tok, "Frame")) return "Frame Time:";
      REF_NEXT();
      if (strcmp(tok, "Time:")) return "Frame Time:";
      REF_NEXT();
      if (!(atof(tok) > 0.0)) return "a positive frame time";
      break;
    } else {
      return "unexpected token in the hierarchy";
    }
  }
  if (!njoints) return "no joints";
  for (;;) {
    char *e;
    REF_NEXT();
    if (!tok[0]) break;
    (void)strtod(tok, &e);
    if (*e) return "a number expected in the motion";
    ++nvals;
  }
  if (nvals != frames * total) return "frames x channels numbers";
#undef REF_NEXT
  return NULL;
}

#endif
