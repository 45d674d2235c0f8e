/* gplvm_fit: fit a 2-D GP-LVM and draw its latent space over the predictive-variance map.

     gplvm_fit [--out DIR] [--data DIR] [--oil] [--n N] [--iters K]

   Default input: three noisy arcs in a 2-D space, pushed through a fixed non-linear map into
   12 dimensions (made here, so the example runs anywhere). With --oil it reads the oil-flow
   data from DIR/oil/DataTrn.txt and DataTrnLbls.txt (DIR defaults to ../shared/data).
   Writes DIR_OUT/gplvm_latent.csv (x1, x2, class) and DIR_OUT/gplvm_latent.svg, and prints
   the leave-one-out nearest-neighbour classification errors in latent space for the GP-LVM
   and for PCA. */
#define _POSIX_C_SOURCE 199309L /* clock_gettime (report.h), mkdir */
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
#include "report.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

static void log_stderr(tplvm_log_level level, tplvm_result code, const char *msg, int line,
                       void *user) {
  (void)user;
  fprintf(stderr, "tplvm %s (%s, tplvm.h:%d): %s\n", level == TPLVM_LOG_ERROR ? "error" : "note",
          tplvm_result_string(code), line, msg ? msg : "");
}

typedef struct dataset {
  int n, d, classes;
  double *y;
  int *label;
} dataset;

static double urand(unsigned long long *s) {
  *s = *s * 6364136223846793005ull + 1442695040888963407ull;
  return (double)(*s >> 11) * (1.0 / 9007199254740992.0);
}

static double nrand(unsigned long long *s) {
  double u = urand(s), v = urand(s);
  return sqrt(-2.0 * log(u > 1e-300 ? u : 1e-300)) * cos(6.283185307179586 * v);
}

/* Three arcs of a circle at three radii; each frame maps to 12 channels by
   y_j = sin(a_j . z + b_j) with fixed a_j, b_j, plus noise of std 0.05. */
static int make_arcs(dataset *ds, int n) {
  unsigned long long s = 12345;
  double a[12][2], b[12];
  int i, j;
  ds->n = n;
  ds->d = 12;
  ds->classes = 3;
  ds->y = (double *)malloc(sizeof(double) * n * 12);
  ds->label = (int *)malloc(sizeof(int) * n);
  if (!ds->y || !ds->label) return 0;
  for (j = 0; j < 12; ++j) {
    a[j][0] = nrand(&s);
    a[j][1] = nrand(&s);
    b[j] = 6.283185307179586 * urand(&s);
  }
  for (i = 0; i < n; ++i) {
    int c = i % 3;
    double t = urand(&s) * 4.0, r = 0.6 + 0.5 * c, z0 = r * cos(t), z1 = r * sin(t);
    ds->label[i] = c;
    for (j = 0; j < 12; ++j)
      ds->y[i * 12 + j] = sin(a[j][0] * z0 + a[j][1] * z1 + b[j]) + 0.05 * nrand(&s);
  }
  return 1;
}

static int load_oil(dataset *ds, const char *dir, int n) {
  char path[1024];
  double *lab;
  int i, c;
  ds->n = n;
  ds->d = 12;
  ds->classes = 3;
  ds->y = (double *)malloc(sizeof(double) * 1000 * 12);
  ds->label = (int *)malloc(sizeof(int) * 1000);
  lab = (double *)malloc(sizeof(double) * 1000 * 3);
  if (!ds->y || !ds->label || !lab) return 0;
  snprintf(path, sizeof path, "%s/oil/DataTrn.txt", dir);
  if (!read_numbers(path, 1000 * 12, ds->y)) {
    fprintf(stderr, "gplvm_fit: cannot read %s\n", path);
    free(lab);
    return 0;
  }
  snprintf(path, sizeof path, "%s/oil/DataTrnLbls.txt", dir);
  if (!read_numbers(path, 1000 * 3, lab)) {
    fprintf(stderr, "gplvm_fit: cannot read %s\n", path);
    free(lab);
    return 0;
  }
  for (i = 0; i < 1000; ++i) {
    ds->label[i] = 0;
    for (c = 0; c < 3; ++c)
      if (lab[i * 3 + c] > 0.5) ds->label[i] = c;
  }
  free(lab);
  return 1;
}

/* Leave-one-out 1-nearest-neighbour errors in a q-dimensional space. */
static int nn_errors(int n, int q, const double *x, const int *label) {
  int i, j, c, err = 0;
  for (i = 0; i < n; ++i) {
    double best = 1e300;
    int bl = -1;
    for (j = 0; j < n; ++j) {
      double d = 0.0;
      if (j == i) continue;
      for (c = 0; c < q; ++c) d += (x[i * q + c] - x[j * q + c]) * (x[i * q + c] - x[j * q + c]);
      if (d < best) {
        best = d;
        bl = label[j];
      }
    }
    err += bl != label[i];
  }
  return err;
}

static const char *class_colour[] = {"#d62728", "#1f77b4", "#2ca02c", "#9467bd"};

static int write_svg(const char *path, tplvm_gplvm *model, int n, const double *x,
                     const int *label) {
  enum { G = 60 };
  double lo[2] = {1e300, 1e300}, hi[2] = {-1e300, -1e300}, *grid, *var, vmin = 1e300, vmax = 0;
  const double W = 600.0;
  int i, j, c;
  FILE *f;
  for (i = 0; i < n; ++i)
    for (c = 0; c < 2; ++c) {
      if (x[i * 2 + c] < lo[c]) lo[c] = x[i * 2 + c];
      if (x[i * 2 + c] > hi[c]) hi[c] = x[i * 2 + c];
    }
  for (c = 0; c < 2; ++c) {
    double pad = 0.1 * (hi[c] - lo[c]) + 1e-9;
    lo[c] -= pad;
    hi[c] += pad;
  }
  grid = (double *)malloc(sizeof(double) * G * G * 2);
  var = (double *)malloc(sizeof(double) * G * G);
  if (!grid || !var) return 0;
  for (i = 0; i < G; ++i)
    for (j = 0; j < G; ++j) {
      grid[(i * G + j) * 2 + 0] = lo[0] + (j + 0.5) * (hi[0] - lo[0]) / G;
      grid[(i * G + j) * 2 + 1] = hi[1] - (i + 0.5) * (hi[1] - lo[1]) / G;
    }
  if (tplvm_gplvm_predict(model, G * G, grid, 2, NULL, 0, var, 0) != TPLVM_OK) {
    free(grid);
    free(var);
    return 0;
  }
  for (i = 0; i < G * G; ++i) {
    if (var[i] < vmin) vmin = var[i];
    if (var[i] > vmax) vmax = var[i];
  }
  f = fopen(path, "w");
  if (!f) {
    free(grid);
    free(var);
    return 0;
  }
  fprintf(f, "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"%g\" height=\"%g\" "
             "viewBox=\"0 0 %g %g\">\n", W, W + 30, W, W + 30);
  fprintf(f, "<title>GP-LVM latent space over the predictive variance (light: certain)</title>\n");
  for (i = 0; i < G; ++i)
    for (j = 0; j < G; ++j) {
      double t = vmax > vmin ? (var[i * G + j] - vmin) / (vmax - vmin) : 0.0;
      int g = (int)(255.0 - 200.0 * sqrt(t));
      fprintf(f, "<rect x=\"%.2f\" y=\"%.2f\" width=\"%.2f\" height=\"%.2f\" fill=\"rgb(%d,%d,%d)\"/>\n",
              j * W / G, i * W / G, W / G + 0.3, W / G + 0.3, g, g, g);
    }
  for (i = 0; i < n; ++i) {
    double px = (x[i * 2] - lo[0]) / (hi[0] - lo[0]) * W;
    double py = (hi[1] - x[i * 2 + 1]) / (hi[1] - lo[1]) * W;
    fprintf(f, "<circle cx=\"%.2f\" cy=\"%.2f\" r=\"3\" fill=\"%s\" stroke=\"black\" stroke-width=\"0.4\"/>\n",
            px, py, class_colour[label[i] % 4]);
  }
  fprintf(f, "<text x=\"8\" y=\"%g\" font-family=\"sans-serif\" font-size=\"14\">latent x1 "
             "(horizontal), x2 (vertical); grey: predictive variance, dark = uncertain</text>\n",
          W + 20);
  fprintf(f, "</svg>\n");
  fclose(f);
  free(grid);
  free(var);
  return 1;
}

int main(int argc, char **argv) {
  const char *out = "out", *data = "../shared/data";
  int use_oil = 0, n = 300, iters = 400, i, nn_gp, nn_pca;
  dataset ds;
  tplvm_context ctx;
  tplvm_gplvm_desc desc;
  tplvm_gplvm *model = NULL;
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info rep;
  tplvm_kernel k;
  tplvm_result r;
  fit_log flog;
  double *x, *x0;
  char path[1024], svg[1024];
  FILE *f;

  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (!strcmp(argv[i], "--data") && i + 1 < argc) data = argv[++i];
    else if (!strcmp(argv[i], "--oil")) use_oil = 1;
    else if (!strcmp(argv[i], "--n") && i + 1 < argc) n = atoi(argv[++i]);
    else if (!strcmp(argv[i], "--iters") && i + 1 < argc) iters = atoi(argv[++i]);
    else {
      fprintf(stderr, "usage: %s [--out DIR] [--data DIR] [--oil] [--n N] [--iters K]\n", argv[0]);
      return 2;
    }
  }
  memset(&ds, 0, sizeof ds);
  if (use_oil) {
    if (n > 1000) n = 1000;
    if (!load_oil(&ds, data, n)) return 1;
    printf("gplvm_fit: oil-flow data, first %d of 1000 points, 12 dimensions, 3 classes\n", n);
  } else {
    if (!make_arcs(&ds, n)) return 1;
    printf("gplvm_fit: synthetic data, %d points on three arcs mapped into 12 dimensions\n", n);
  }
  memset(&ctx, 0, sizeof ctx);
  ctx.logger.func = log_stderr;
  memset(&desc, 0, sizeof desc);
  desc.n = n;
  desc.d = ds.d;
  desc.q = 2;
  desc.y = ds.y;
  if ((r = tplvm_gplvm_create(&ctx, &desc, &model)) != TPLVM_OK) {
    fprintf(stderr, "gplvm_fit: create failed: %s\n", tplvm_result_string(r));
    return 1;
  }
  x = (double *)malloc(sizeof(double) * n * 2);
  x0 = (double *)malloc(sizeof(double) * n * 2);
  if (!x || !x0) return 1;
  tplvm_gplvm_latent(model, x0, 2);
  tplvm_lbfgs_param_init(&prm);
  prm.max_iterations = iters;
  fit_log_start(&flog, 25, "  ");
  printf("fitting: PCA start, then L-BFGS on %d parameters (at most %d iterations)\n",
         tplvm_gplvm_num_params(model), iters);
  r = tplvm_gplvm_fit(model, &prm, fit_log_progress, &flog, &rep);
  if (r < 0) {
    fprintf(stderr, "gplvm_fit: fit failed: %s\n", tplvm_result_string(r));
    return 1;
  }
  fit_log_summary(&flog, r, &rep, &prm, iters == 400 ? "the default; --iters K" : "--iters K");
  tplvm_gplvm_latent(model, x, 2);
  if (tplvm_gplvm_kernel(model, &k) == TPLVM_OK)
    printf("kernel: theta1 (variance) %.4g, theta2 (inverse width) %.4g, theta3 (noise "
           "precision) %.4g\n", exp(k.log_params[0]), exp(k.log_params[1]), exp(k.log_params[2]));
  nn_gp = nn_errors(n, 2, x, ds.label);
  nn_pca = nn_errors(n, 2, x0, ds.label);
  printf("nearest-neighbour errors in latent space: GP-LVM %d of %d, PCA %d of %d\n", nn_gp, n,
         nn_pca, n);

  if (mkdir(out, 0777) != 0 && errno != EEXIST) {
    fprintf(stderr, "gplvm_fit: cannot create %s\n", out);
    return 1;
  }
  snprintf(path, sizeof path, "%s/gplvm_latent.csv", out);
  f = fopen(path, "w");
  if (!f) {
    fprintf(stderr, "gplvm_fit: cannot write %s\n", path);
    return 1;
  }
  fprintf(f, "x1,x2,class\n");
  for (i = 0; i < n; ++i) fprintf(f, "%.17g,%.17g,%d\n", x[i * 2], x[i * 2 + 1], ds.label[i]);
  fclose(f);
  snprintf(svg, sizeof svg, "%s/gplvm_latent.svg", out);
  if (!write_svg(svg, model, n, x, ds.label)) {
    fprintf(stderr, "gplvm_fit: cannot write %s\n", svg);
    return 1;
  }
  printf("wrote %s (latent positions) and %s (picture over the variance map)\n", path, svg);
  tplvm_gplvm_destroy(model);
  free(x);
  free(x0);
  free(ds.y);
  free(ds.label);
  return 0;
}
