/* report_page: DIR/index.html from what the examples wrote into DIR: every figure with its
   caption, and the measures each example printed, as a table. The page opens from file://
   without a server: figures are referenced by relative name, styles and script inline.

     report_page [--out DIR] [NAME ...]

   NAME: an example's report files DIR/NAME.figures.tsv (file, title, caption per line) and
   DIR/NAME.measures.tsv (label, value per line), written through examples/report.h; without
   names: topology_fig2, gpdm_walk_run, animate_walk, their _cmu runs and scale_demo (make
   demo-scale), those present. A
   script at the end of the page marks, once the page has loaded, whether every image decoded
   (naturalWidth > 0): the element #image-check gets data-status="ok" or "fail" and
   data-images, the count; tests/check_report.sh reads it back from headless Chromium. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void esc(FILE *f, const char *s) {
  for (; *s; ++s) {
    if (*s == '&') fputs("&amp;", f);
    else if (*s == '<') fputs("&lt;", f);
    else if (*s == '>') fputs("&gt;", f);
    else if (*s == '"') fputs("&quot;", f);
    else fputc(*s, f);
  }
}

/* splits a line at tabs into at most n fields (the newline removed); returns the count */
static int fields(char *line, char **out, int n) {
  int k = 0;
  char *p = line, *e = strchr(line, '\n');
  if (e) *e = 0;
  while (k < n) {
    out[k++] = p;
    if (!(p = strchr(p, '\t'))) break;
    *p++ = 0;
  }
  return k;
}

static const char *heading(const char *name) {
  static const struct { const char *name, *text; } h[] = {
      {"topology_fig2", "Topology and transitions (Fig. 2; Fig. 1(b, c))"},
      {"gpdm_walk_run", "A GPDM of walks and runs, simulated (Figs. 1(a), 3-4)"},
      {"animate_walk", "Animation from constraints (Figs. 5-6)"},
      {"topology_fig2_cmu", "Topology and transitions on CMU motion capture"},
      {"gpdm_walk_run_cmu", "A GPDM of CMU walks and jogs"},
      {"animate_walk_cmu", "Animation from constraints on CMU motion capture"},
      {"scale_demo", "Sparse GPDMs at scale: 20,000 frames, and CMU subject 35 (make demo-scale)"}};
  size_t i;
  for (i = 0; i < sizeof h / sizeof h[0]; ++i)
    if (!strcmp(h[i].name, name)) return h[i].text;
  return name;
}

int main(int argc, char **argv) {
  static const char *defaults[] = {"topology_fig2",     "gpdm_walk_run",     "animate_walk",
                                   "topology_fig2_cmu", "gpdm_walk_run_cmu", "animate_walk_cmu",
                                   "scale_demo"};
  const char *out = "out", *names[64];
  int nn = 0, i, nfig = 0, nmeas = 0, nsec = 0;
  char path[1024], line[8192];
  FILE *f, *in;
  for (i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "--out") && i + 1 < argc) out = argv[++i];
    else if (argv[i][0] != '-' && nn < 64) names[nn++] = argv[i];
    else {
      fprintf(stderr, "usage: %s [--out DIR] [NAME ...]\n", argv[0]);
      return 2;
    }
  }
  if (!nn)
    for (i = 0; i < (int)(sizeof defaults / sizeof defaults[0]); ++i) names[nn++] = defaults[i];
  snprintf(path, sizeof path, "%s/index.html", out);
  if (!(f = fopen(path, "w"))) {
    fprintf(stderr, "report_page: cannot write %s\n", path);
    return 1;
  }
  fputs("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<title>tplvm: the demo's figures and measures</title>\n<style>\n"
        "body { font-family: 'DejaVu Sans', Verdana, Arial, sans-serif; margin: 1.5em auto; "
        "max-width: 1240px; padding: 0 1em; color: #222; line-height: 1.4; }\n"
        "h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 2em; "
        "border-bottom: 1px solid #ccc; }\n"
        "figure { margin: 1em 0 2em 0; } figure img { max-width: 100%; height: auto; "
        "border: 1px solid #ddd; }\n"
        "figcaption { max-width: 1100px; font-size: 0.92em; margin-top: 0.4em; }\n"
        "table { border-collapse: collapse; font-size: 0.9em; margin: 0.5em 0 1em 0; }\n"
        "td, th { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; "
        "vertical-align: top; }\nth { background: #f2f2f2; }\n"
        "#image-check { color: #666; font-size: 0.85em; margin-top: 3em; }\n"
        "</style>\n</head>\n<body>\n<h1>tplvm: the demo's figures and measures</h1>\n"
        "<p>Written by <code>make demo</code>: the models of Urtasun et al., "
        "<i>Topologically-Constrained Latent Variable Models</i> (ICML 2008), fitted by the "
        "examples on procedural walks and runs. Each figure's caption says what to look for; "
        "the tables hold the measures the programs printed. The paper's Fig. 1(b) (a "
        "back-constrained GPDM) and 1(c) (the hybrid model) are panels (d) and (g) of Fig. 2 "
        "below.</p>\n", f);
  for (i = 0; i < nn; ++i) {
    int has_fig, has_meas;
    FILE *fm;
    snprintf(path, sizeof path, "%s/%s.figures.tsv", out, names[i]);
    in = fopen(path, "r");
    snprintf(path, sizeof path, "%s/%s.measures.tsv", out, names[i]);
    fm = fopen(path, "r");
    has_fig = in != NULL;
    has_meas = fm != NULL;
    if (!has_fig && !has_meas) continue;
    ++nsec;
    fprintf(f, "<h2>");
    esc(f, heading(names[i]));
    fprintf(f, "</h2>\n");
    while (in && fgets(line, sizeof line, in)) {
      char *fl[3];
      if (fields(line, fl, 3) < 3 || !fl[0][0]) continue;
      fprintf(f, "<figure>\n<img src=\"");
      esc(f, fl[0]);
      fprintf(f, "\" alt=\"");
      esc(f, fl[1]);
      fprintf(f, "\">\n<figcaption><b>");
      esc(f, fl[1]);
      fprintf(f, ".</b> ");
      esc(f, fl[2]);
      fprintf(f, " <a href=\"");
      esc(f, fl[0]);
      fprintf(f, "\">");
      esc(f, fl[0]);
      fprintf(f, "</a></figcaption>\n</figure>\n");
      ++nfig;
    }
    if (fm) {
      int rows = 0;
      static char last[sizeof line];
      last[0] = 0;
      while (fgets(line, sizeof line, fm)) {
        char *fl[2];
        if (fields(line, fl, 2) < 2) continue;
        if (!rows++) fprintf(f, "<table>\n<tr><th>what</th><th>measured (%s)</th></tr>\n", names[i]);
        fprintf(f, "<tr><td>");
        if (strcmp(fl[0], last)) esc(f, fl[0]); /* a label repeated in the next rows: once */
        snprintf(last, sizeof last, "%s", fl[0]);
        fprintf(f, "</td><td>");
        esc(f, fl[1]);
        fprintf(f, "</td></tr>\n");
        ++nmeas;
      }
      if (rows) fprintf(f, "</table>\n");
    }
    if (in) fclose(in);
    if (fm) fclose(fm);
  }
  fputs("<p id=\"image-check\" data-status=\"pending\">Images: not checked (scripts off).</p>\n"
        "<script>\n"
        "window.addEventListener('load', function () {\n"
        "  var im = document.images, bad = [], i;\n"
        "  for (i = 0; i < im.length; ++i)\n"
        "    if (!im[i].complete || !(im[i].naturalWidth > 0)) bad.push(im[i].getAttribute('src'));\n"
        "  var p = document.getElementById('image-check');\n"
        "  p.setAttribute('data-images', String(im.length));\n"
        "  p.setAttribute('data-status', bad.length ? 'fail' : 'ok');\n"
        "  p.textContent = bad.length ? 'Images that did not load: ' + bad.join(', ')\n"
        "                             : 'All ' + im.length + ' images loaded.';\n"
        "});\n</script>\n</body>\n</html>\n", f);
  if (ferror(f) | fclose(f)) {
    fprintf(stderr, "report_page: cannot write %s/index.html\n", out);
    return 1;
  }
  if (!nsec) {
    fprintf(stderr, "report_page: no report files (NAME.figures.tsv, NAME.measures.tsv) in %s\n", out);
    return 1;
  }
  printf("wrote %s/index.html (%d figures, %d measures)\n", out, nfig, nmeas);
  return 0;
}
