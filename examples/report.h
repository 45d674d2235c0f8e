/* report.h - what the tplvm examples say about their fits, the clock they time them by, and
   the one reader of the data folder's text matrices.

   Include it after tplvm.h. Its clock is CLOCK_MONOTONIC (clock_gettime, POSIX): the
   including file defines _POSIX_C_SOURCE 199309L before its first #include.

     wall_seconds()             wall-clock seconds from an arbitrary origin (differences only)
     fit_log_start(&log, every, indent)
                                before a fit: progress lines every `every` iterations (0: none;
                                the first iteration too when every > 1), each line after
                                `indent`
     fit_log_progress           the tplvm_progress_fn to pass with &log: prints those lines and
                                keeps the objective of the last FIT_LOG_WINDOW + 1 iterations
     fit_log_summary(&log, r, &rep, &prm, cap_note)
                                after the fit, one line: converged (the gradient or the
                                decrease test, as L-BFGS applies them) or stopped at its
                                iteration cap (cap_note, optional, says what sets the cap),
                                the iterations used, the objective and how much it fell over
                                the last FIT_LOG_WINDOW iterations (absolute, and relative to
                                max(1, |objective|) as in the decrease test), the wall time
   The report page (examples/report_page.c assembles DIR/index.html) reads two small files an
   example writes beside its outputs:
     report_open(&rf, dir, name)  DIR/NAME.measures.tsv and DIR/NAME.figures.tsv, truncated
     report_measure(&rf, label, fmt, ...)
                                one row "label<TAB>value" of the measures table
     report_figure(&rf, file, title, caption)
                                one figure (file relative to DIR) with what to look for in it
     report_close(&rf)          1 when both files were written
     read_numbers(path, count, out)
                                the first count whitespace-separated numbers of a text file
                                (the data folder's matrices, row by row); 0 when the file is
                                missing or holds fewer */
#ifndef TPLVM_EXAMPLES_REPORT_H
#define TPLVM_EXAMPLES_REPORT_H

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <time.h>

#define FIT_LOG_WINDOW 10 /* iterations the summary's "fell by" spans */

static inline double wall_seconds(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

typedef struct fit_log {
  double start;                      /* wall_seconds() at fit_log_start */
  int every;                         /* progress line every `every` iterations; 0: none */
  const char *indent;
  int last;                          /* last iteration seen (0: none yet) */
  double fx[FIT_LOG_WINDOW + 1];     /* objective at iteration i in fx[i % (WINDOW + 1)] */
} fit_log;

static inline void fit_log_start(fit_log *log, int every, const char *indent) {
  log->start = wall_seconds();
  log->every = every;
  log->indent = indent ? indent : "";
  log->last = 0;
}

static inline int fit_log_progress(void *user, const tplvm_lbfgs_progress *p) {
  fit_log *log = (fit_log *)user;
  log->last = p->iteration;
  log->fx[p->iteration % (FIT_LOG_WINDOW + 1)] = p->fx;
  if (log->every > 0 && (p->iteration % log->every == 0 || (p->iteration == 1 && log->every > 1)))
    printf("%siteration %4d  objective %14.4f  |grad| %9.3e  (%.1f s)\n", log->indent,
           p->iteration, p->fx, p->gnorm, wall_seconds() - log->start);
  return 0;
}

/* One line after the fit; r is tplvm_gplvm_fit's return, rep its report, prm the parameters
   it ran with. */
static inline void fit_log_summary(const fit_log *log, tplvm_result r,
                                   const tplvm_lbfgs_info *rep, const tplvm_lbfgs_param *prm,
                                   const char *cap_note) {
  int span = log->last - 1 < FIT_LOG_WINDOW ? log->last - 1 : FIT_LOG_WINDOW;
  printf("%s", log->indent);
  switch (r) {
  case TPLVM_STOP_GRADIENT:
  case TPLVM_ALREADY_MINIMIZED:
    printf("converged (gradient test: |grad| %.2e <= %.0e max(1, |x|)) after %d iterations",
           rep->gnorm, prm->epsilon, rep->iterations);
    break;
  case TPLVM_STOP_DECREASE:
    printf("converged (decrease test: fell less than %.0e of the objective over %d iterations) "
           "after %d iterations", prm->delta, prm->past, rep->iterations);
    break;
  case TPLVM_STOP_MAX_ITERATIONS:
    printf("not converged: stopped at the %d-iteration cap%s%s%s", prm->max_iterations,
           cap_note ? " (" : "", cap_note ? cap_note : "", cap_note ? ")" : "");
    break;
  case TPLVM_STOP_LINESEARCH:
    printf("stopped after %d iterations: the line search found no lower point (usually rounding "
           "near a minimum)", rep->iterations);
    break;
  default:
    printf("%s after %d iterations", tplvm_result_string(r), rep->iterations);
    break;
  }
  printf("; objective %.4f", rep->fx);
  if (span >= 1) {
    double fall = log->fx[(log->last - span) % (FIT_LOG_WINDOW + 1)] - rep->fx;
    double rel = fall / (fabs(rep->fx) > 1.0 ? fabs(rep->fx) : 1.0);
    printf(fabs(fall) >= 1000.0 ? ", down %.0f (%.2g%%) over the last %d iterations"
                                : ", down %.3g (%.2g%%) over the last %d iterations",
           fall, 100.0 * rel, span);
  }
  printf(" (%.1f s)\n", wall_seconds() - log->start);
}

/* ---- the report page's inputs ------------------------------------------------------------ */

typedef struct report_files {
  FILE *measures, *figures;
  int failed;
} report_files;

static inline int report_open(report_files *rf, const char *dir, const char *name) {
  char path[1024];
  snprintf(path, sizeof path, "%s/%s.measures.tsv", dir, name);
  rf->measures = fopen(path, "w");
  snprintf(path, sizeof path, "%s/%s.figures.tsv", dir, name);
  rf->figures = fopen(path, "w");
  rf->failed = !rf->measures || !rf->figures;
  return !rf->failed;
}

/* tabs and newlines inside a field would break the row: written as spaces */
static inline void report_i_field(FILE *f, const char *s) {
  for (; s && *s; ++s) fputc(*s == '\t' || *s == '\n' ? ' ' : *s, f);
}

static inline void report_measure(report_files *rf, const char *label, const char *fmt, ...) {
  char v[512];
  va_list ap;
  if (!rf->measures) return;
  va_start(ap, fmt);
  vsnprintf(v, sizeof v, fmt, ap);
  va_end(ap);
  report_i_field(rf->measures, label);
  fputc('\t', rf->measures);
  report_i_field(rf->measures, v);
  fputc('\n', rf->measures);
}

static inline void report_figure(report_files *rf, const char *file, const char *title,
                                 const char *caption) {
  if (!rf->figures) return;
  report_i_field(rf->figures, file);
  fputc('\t', rf->figures);
  report_i_field(rf->figures, title);
  fputc('\t', rf->figures);
  report_i_field(rf->figures, caption);
  fputc('\n', rf->figures);
}

static inline int report_close(report_files *rf) {
  int ok = !rf->failed;
  if (rf->measures && (ferror(rf->measures) | fclose(rf->measures))) ok = 0;
  if (rf->figures && (ferror(rf->figures) | fclose(rf->figures))) ok = 0;
  rf->measures = rf->figures = NULL;
  return ok;
}

static inline int read_numbers(const char *path, int count, double *out) {
  FILE *f = fopen(path, "r");
  int i;
  if (!f) return 0;
  for (i = 0; i < count; ++i)
    if (fscanf(f, "%lf", &out[i]) != 1) {
      fclose(f);
      return 0;
    }
  fclose(f);
  return 1;
}

#endif /* TPLVM_EXAMPLES_REPORT_H */
