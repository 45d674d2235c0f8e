/* plot.h - a small SVG plotting layer for the tplvm examples (not part of tplvm.h).

   Self-contained C99 header (also C++11); every function is `static inline` and prefixed
   plot_ (internal helpers plot_i_); no global mutable state; needs only libc and libm.
   Allocations (the PNG of a raster, its base64 text) are checked; a function that cannot
   allocate or write marks the canvas failed, and plot_close returns 0.

     plot_canvas c;  plot_open(&c, "out/fig.svg", width, height)      SVG of width x height px
     plot_axes a;    plot_axes_init(&a, &c, px, py, pw, ph, x0, x1, y0, y1)
                                   an axes: plot area (px, py, pw, ph) in pixels showing the
                                   data rectangle [x0, x1] x [y0, y1]; plot_equal_aspect()
                                   widens one range so both axes have the same scale
     plot_raster(&a, nx, ny, v, vmin, vmax, map)
                                   a map over the whole plot area: ny rows of nx values, row 0
                                   at the top (y1), cell (i, j) centred at plot_cell_x(&a, nx, j),
                                   plot_cell_y(&a, ny, i); one embedded PNG (data: URI, 8-bit
                                   palette of the colormap, deflate-compressed by this header),
                                   stretched with preserveAspectRatio="none": no seams
     plot_polyline / plot_marker   lines (solid or dashed, optional white halo) and markers
                                   (circle, square, triangle, diamond, cross), clipped to the
                                   plot area
     plot_axes_frame(&a, xlabel, ylabel, title)
                                   frame, ticks at 1-2-5 steps with labels, axis labels, title
     plot_colorbar(&c, x, y, w, h, vmin, vmax, map, label)
     plot_legend(&c, x, y, maxw, items, n, size)
                                   swatches and labels in rows that wrap within maxw
     plot_text / plot_text_fit / plot_text_wrap
                                   text; shrunk to a width; word-wrapped to a width. Widths
                                   are estimated conservatively (DejaVu Sans advance widths
                                   rounded up, plot_text_width), so estimated text fits
     plot_close(&c)                1 when everything was written
   Colours: plot_viridis(t) (perceptually uniform, dark purple to yellow: linear in sRGB between
   nine samples of matplotlib's viridis at t = 0, 1/8, ..., 1), plot_category(k) (ten
   distinguishable colours, Tableau 10), as "#rrggbb" through plot_hex.
   PNG: plot_png_indexed(w, h, index, palette, n, &len) encodes an 8-bit palette image
   (zlib stream of one fixed-Huffman deflate block with LZ77 matches, CRC-32 per chunk,
   Adler-32 of the data); plot_base64 encodes bytes. */
#ifndef TPLVM_EXAMPLES_PLOT_H
#define TPLVM_EXAMPLES_PLOT_H

#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define PLOT_FONT "DejaVu Sans, Verdana, Arial, sans-serif"

typedef struct plot_rgb {
  unsigned char r, g, b;
} plot_rgb;

typedef plot_rgb (*plot_colormap)(double t); /* t in [0, 1] */

/* ---- colours ------------------------------------------------------------------------------ */

static inline plot_rgb plot_i_rgb(int r, int g, int b) {
  plot_rgb c;
  c.r = (unsigned char)r;
  c.g = (unsigned char)g;
  c.b = (unsigned char)b;
  return c;
}

/* viridis: nine samples of matplotlib's map at t = k/8, linear in between */
static inline plot_rgb plot_viridis(double t) {
  static const unsigned char s[9][3] = {{0x44, 0x01, 0x54}, {0x47, 0x2d, 0x7b}, {0x3b, 0x52, 0x8b},
                                        {0x2c, 0x72, 0x8e}, {0x21, 0x91, 0x8c}, {0x28, 0xae, 0x80},
                                        {0x5e, 0xc9, 0x62}, {0xad, 0xdc, 0x30}, {0xfd, 0xe7, 0x25}};
  double u;
  int k, c;
  unsigned char o[3];
  if (!(t > 0.0)) t = 0.0; /* NaN too */
  if (t > 1.0) t = 1.0;
  u = t * 8.0;
  k = (int)u;
  if (k > 7) k = 7;
  u -= k;
  for (c = 0; c < 3; ++c) o[c] = (unsigned char)floor(s[k][c] + u * (s[k + 1][c] - s[k][c]) + 0.5);
  return plot_i_rgb(o[0], o[1], o[2]);
}

/* viridis reversed: yellow at 0, dark purple at 1 */
static inline plot_rgb plot_viridis_r(double t) { return plot_viridis(1.0 - t); }

static inline plot_rgb plot_category(int k) {
  static const unsigned char s[10][3] = {{0x1f, 0x77, 0xb4}, {0xff, 0x7f, 0x0e}, {0x2c, 0xa0, 0x2c},
                                         {0xd6, 0x27, 0x28}, {0x94, 0x67, 0xbd}, {0x8c, 0x56, 0x4b},
                                         {0xe3, 0x77, 0xc2}, {0x7f, 0x7f, 0x7f}, {0xbc, 0xbd, 0x22},
                                         {0x17, 0xbe, 0xcf}};
  k %= 10;
  if (k < 0) k += 10;
  return plot_i_rgb(s[k][0], s[k][1], s[k][2]);
}

/* "#rrggbb" into hex (8 bytes) */
static inline const char *plot_hex(plot_rgb c, char *hex) {
  snprintf(hex, 8, "#%02x%02x%02x", c.r, c.g, c.b);
  return hex;
}

/* ---- PNG ---------------------------------------------------------------------------------- */

/* CRC-32 (ISO-HDLC, as PNG and zlib use it) of n bytes continuing crc (0 to start) */
static inline unsigned long plot_crc32(unsigned long crc, const unsigned char *p, size_t n) {
  unsigned long c = crc ^ 0xffffffffUL;
  size_t i;
  int k;
  for (i = 0; i < n; ++i) {
    c ^= p[i];
    for (k = 0; k < 8; ++k) c = (c >> 1) ^ (0xedb88320UL & (0UL - (c & 1UL)));
  }
  return (c ^ 0xffffffffUL) & 0xffffffffUL;
}

static inline unsigned long plot_adler32(const unsigned char *p, size_t n) {
  unsigned long a = 1, b = 0;
  size_t i;
  for (i = 0; i < n; ++i) {
    a = (a + p[i]) % 65521UL;
    b = (b + a) % 65521UL;
  }
  return (b << 16) | a;
}

typedef struct plot_i_bits {
  unsigned char *p;
  size_t len, cap;
  unsigned long acc;
  int nacc;
} plot_i_bits;

/* n bits of v, least significant first (cap is sized so that this never overflows) */
static inline void plot_i_put(plot_i_bits *b, unsigned long v, int n) {
  b->acc |= (v & ((1UL << n) - 1UL)) << b->nacc;
  b->nacc += n;
  while (b->nacc >= 8) {
    if (b->len < b->cap) b->p[b->len] = (unsigned char)(b->acc & 0xff);
    ++b->len;
    b->acc >>= 8;
    b->nacc -= 8;
  }
}

/* a Huffman code of n bits, most significant bit first */
static inline void plot_i_huff(plot_i_bits *b, unsigned code, int n) {
  unsigned r = 0;
  int i;
  for (i = 0; i < n; ++i) r |= ((code >> i) & 1U) << (n - 1 - i);
  plot_i_put(b, r, n);
}

static inline void plot_i_lit(plot_i_bits *b, int sym) { /* fixed literal/length code */
  if (sym < 144) plot_i_huff(b, (unsigned)(0x30 + sym), 8);
  else if (sym < 256) plot_i_huff(b, (unsigned)(0x190 + sym - 144), 9);
  else if (sym < 280) plot_i_huff(b, (unsigned)(sym - 256), 7);
  else plot_i_huff(b, (unsigned)(0xc0 + sym - 280), 8);
}

static inline void plot_i_match(plot_i_bits *b, int len, int dist) {
  static const int lb[29] = {3,  4,  5,  6,  7,  8,  9,  10, 11,  13,  15,  17,  19,  23, 27,
                             31, 35, 43, 51, 59, 67, 83, 99, 115, 131, 163, 195, 227, 258};
  static const int le[29] = {0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2,
                             2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0};
  static const int db[30] = {1,    2,    3,    4,    5,    7,     9,     13,    17,  25,
                             33,   49,   65,   97,   129,  193,   257,   385,   513, 769,
                             1025, 1537, 2049, 3073, 4097, 6145, 8193, 12289, 16385, 24577};
  static const int de[30] = {0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6,
                             6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13};
  int k = 28, d = 29;
  while (lb[k] > len) --k;
  while (db[d] > dist) --d;
  plot_i_lit(b, 257 + k);
  plot_i_put(b, (unsigned long)(len - lb[k]), le[k]);
  plot_i_huff(b, (unsigned)d, 5);
  plot_i_put(b, (unsigned long)(dist - db[d]), de[d]);
}

/* zlib stream of n bytes into a new buffer (*len bytes): one final fixed-Huffman block,
   greedy LZ77 over a 32 KiB window (hash chains of at most 32 steps). NULL when out of
   memory. */
static inline unsigned char *plot_zlib(const unsigned char *src, size_t n, size_t *len) {
  enum { HBITS = 15, WIN = 32768, CHAIN = 32, MAXM = 258 };
  plot_i_bits b;
  long *head = (long *)malloc(sizeof(long) << HBITS), *prev = (long *)malloc(sizeof(long) * (n + 1));
  unsigned long ad = plot_adler32(src, n);
  size_t i = 0;
  b.cap = n + n / 8 + 64;
  b.p = (unsigned char *)malloc(b.cap);
  b.len = 0;
  b.acc = 0;
  b.nacc = 0;
  if (!head || !prev || !b.p) {
    free(head);
    free(prev);
    free(b.p);
    return NULL;
  }
  for (i = 0; i < ((size_t)1 << HBITS); ++i) head[i] = -1;
  b.p[0] = 0x78; /* CMF: deflate, 32 KiB window; FLG: no dictionary, check bits */
  b.p[1] = 0x01;
  b.len = 2;
  plot_i_put(&b, 1, 1); /* BFINAL */
  plot_i_put(&b, 1, 2); /* BTYPE 01: fixed Huffman codes */
  i = 0;
  while (i < n) {
    int best = 0;
    long bestd = 0;
    if (i + 2 < n) {
      unsigned h = ((unsigned)src[i] << 10 ^ (unsigned)src[i + 1] << 5 ^ src[i + 2]) &
                   ((1U << HBITS) - 1U);
      long cand = head[h];
      int steps = 0;
      while (cand >= 0 && (long)i - cand <= WIN && steps++ < CHAIN) {
        size_t m = 0, lim = n - i < (size_t)MAXM ? n - i : (size_t)MAXM;
        while (m < lim && src[cand + (long)m] == src[i + m]) ++m;
        if ((int)m > best) {
          best = (int)m;
          bestd = (long)i - cand;
          if (m == lim) break;
        }
        cand = prev[cand];
      }
      prev[i] = head[h];
      head[h] = (long)i;
    }
    if (best >= 3) {
      size_t e = i + (size_t)best, j;
      plot_i_match(&b, best, (int)bestd);
      for (j = i + 1; j < e; ++j) /* keep the chains complete inside the match */
        if (j + 2 < n) {
          unsigned h = ((unsigned)src[j] << 10 ^ (unsigned)src[j + 1] << 5 ^ src[j + 2]) &
                       ((1U << HBITS) - 1U);
          prev[j] = head[h];
          head[h] = (long)j;
        }
      i = e;
    } else {
      plot_i_lit(&b, src[i]);
      ++i;
    }
  }
  plot_i_lit(&b, 256); /* end of block */
  if (b.nacc) plot_i_put(&b, 0, 8 - b.nacc);
  free(head);
  free(prev);
  if (b.len + 4 > b.cap) { /* cannot happen: fixed codes take at most 9 bits a byte */
    free(b.p);
    return NULL;
  }
  b.p[b.len++] = (unsigned char)(ad >> 24);
  b.p[b.len++] = (unsigned char)(ad >> 16);
  b.p[b.len++] = (unsigned char)(ad >> 8);
  b.p[b.len++] = (unsigned char)ad;
  *len = b.len;
  return b.p;
}

static inline void plot_i_be32(unsigned char *p, unsigned long v) {
  p[0] = (unsigned char)(v >> 24);
  p[1] = (unsigned char)(v >> 16);
  p[2] = (unsigned char)(v >> 8);
  p[3] = (unsigned char)v;
}

/* one chunk at out (12 + n bytes): length, type, data, CRC of type and data */
static inline size_t plot_i_chunk(unsigned char *out, const char *type, const unsigned char *d,
                                  size_t n) {
  plot_i_be32(out, (unsigned long)n);
  memcpy(out + 4, type, 4);
  if (n) memcpy(out + 8, d, n);
  plot_i_be32(out + 8 + n, plot_crc32(0, out + 4, n + 4));
  return 12 + n;
}

/* PNG of a w x h 8-bit palette image (index: h rows of w entries, each < npal <= 256) into a
   new buffer of *len bytes; each row filtered by None, Sub or Up, whichever has the smallest
   sum of absolute (signed) residuals. NULL when out of memory or the arguments are invalid. */
static inline unsigned char *plot_png_indexed(int w, int h, const unsigned char *index,
                                              const plot_rgb *pal, int npal, size_t *len) {
  static const unsigned char sig[8] = {137, 80, 78, 71, 13, 10, 26, 10};
  unsigned char ihdr[13], plte[768], *raw, *z, *png;
  size_t zl = 0, rl, at = 0;
  int i, j, f;
  if (w <= 0 || h <= 0 || npal < 1 || npal > 256 || !index || !pal || !len ||
      (size_t)w > 1000000 / (size_t)h)
    return NULL;
  rl = (size_t)h * ((size_t)w + 1);
  if (!(raw = (unsigned char *)malloc(rl))) return NULL;
  for (i = 0; i < h; ++i) {
    const unsigned char *r = index + (size_t)i * w, *up = i ? r - w : NULL;
    unsigned char *o = raw + (size_t)i * (w + 1);
    long cost[3] = {0, 0, 0};
    for (j = 0; j < w; ++j) {
      int a = j ? r[j - 1] : 0, u = up ? up[j] : 0;
      cost[0] += r[j] < 128 ? r[j] : 256 - r[j];
      cost[1] += abs((signed char)(unsigned char)(r[j] - a));
      cost[2] += abs((signed char)(unsigned char)(r[j] - u));
    }
    f = cost[1] < cost[0] ? 1 : 0;
    if (cost[2] < cost[f]) f = 2;
    o[0] = (unsigned char)f;
    for (j = 0; j < w; ++j) {
      int a = j ? r[j - 1] : 0, u = up ? up[j] : 0;
      o[1 + j] = (unsigned char)(f == 0 ? r[j] : f == 1 ? r[j] - a : r[j] - u);
    }
  }
  z = plot_zlib(raw, rl, &zl);
  free(raw);
  if (!z) return NULL;
  png = (unsigned char *)malloc(8 + 25 + 12 + 3 * (size_t)npal + 12 + zl + 12);
  if (!png) {
    free(z);
    return NULL;
  }
  memcpy(png, sig, 8);
  at = 8;
  plot_i_be32(ihdr, (unsigned long)w);
  plot_i_be32(ihdr + 4, (unsigned long)h);
  ihdr[8] = 8;  /* bit depth */
  ihdr[9] = 3;  /* colour type: palette */
  ihdr[10] = 0; /* deflate */
  ihdr[11] = 0; /* adaptive filtering */
  ihdr[12] = 0; /* no interlace */
  at += plot_i_chunk(png + at, "IHDR", ihdr, 13);
  for (i = 0; i < npal; ++i) {
    plte[3 * i] = pal[i].r;
    plte[3 * i + 1] = pal[i].g;
    plte[3 * i + 2] = pal[i].b;
  }
  at += plot_i_chunk(png + at, "PLTE", plte, 3 * (size_t)npal);
  at += plot_i_chunk(png + at, "IDAT", z, zl);
  at += plot_i_chunk(png + at, "IEND", NULL, 0);
  free(z);
  *len = at;
  return png;
}

/* base64 (RFC 4648, padded) of n bytes, zero-terminated, in a new buffer; NULL when out of
   memory */
static inline char *plot_base64(const unsigned char *p, size_t n) {
  static const char a[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  char *o = (char *)malloc((n + 2) / 3 * 4 + 1), *q = o;
  size_t i;
  if (!o) return NULL;
  for (i = 0; i + 2 < n; i += 3) {
    unsigned long v = (unsigned long)p[i] << 16 | (unsigned long)p[i + 1] << 8 | p[i + 2];
    *q++ = a[v >> 18];
    *q++ = a[(v >> 12) & 63];
    *q++ = a[(v >> 6) & 63];
    *q++ = a[v & 63];
  }
  if (i < n) {
    unsigned long v = (unsigned long)p[i] << 16 | (i + 1 < n ? (unsigned long)p[i + 1] << 8 : 0UL);
    *q++ = a[v >> 18];
    *q++ = a[(v >> 12) & 63];
    *q++ = i + 1 < n ? a[(v >> 6) & 63] : '=';
    *q++ = '=';
  }
  *q = 0;
  return o;
}

/* ---- canvas and text ------------------------------------------------------------------------- */

typedef struct plot_canvas {
  FILE *f;
  double w, h;
  int next_id; /* clip-path ids */
  int failed;  /* an allocation or a write failed */
} plot_canvas;

/* An SVG of w x h pixels with a white background; 0 when the file cannot be created. */
static inline int plot_open(plot_canvas *c, const char *path, double w, double h) {
  c->f = fopen(path, "w");
  c->w = w;
  c->h = h;
  c->next_id = 0;
  c->failed = 0;
  if (!c->f) return 0;
  fprintf(c->f, "<svg xmlns=\"http://www.w3.org/2000/svg\" "
                "xmlns:xlink=\"http://www.w3.org/1999/xlink\" width=\"%g\" height=\"%g\" "
                "viewBox=\"0 0 %g %g\">\n<rect width=\"%g\" height=\"%g\" fill=\"white\"/>\n",
          w, h, w, h, w, h);
  return 1;
}

/* Ends and closes the file; 1 when everything was written. */
static inline int plot_close(plot_canvas *c) {
  int ok;
  if (!c->f) return 0;
  fprintf(c->f, "</svg>\n");
  ok = !ferror(c->f) && !c->failed;
  if (fclose(c->f) != 0) ok = 0;
  c->f = NULL;
  return ok;
}

/* Estimated advance width of UTF-8 text at font size `size` px: DejaVu Sans widths rounded
   up by class (a multi-byte character counts as its bytes' widths: wider than it is), + 4%. */
static inline double plot_text_width(const char *s, double size) {
  double w = 0.0;
  for (; s && *s; ++s) {
    unsigned char ch = (unsigned char)*s;
    double e;
    if (strchr(" .,:;'|!il", ch)) e = 0.33;
    else if (strchr("fjtrI()[]-/\\", ch)) e = 0.42;
    else if (strchr("mwMW%@", ch)) e = 1.0;
    else if (strchr("=+<>~#&", ch)) e = 0.84;
    else if (ch >= 'A' && ch <= 'Z') e = 0.78;
    else if (ch >= 0x80) e = 0.5;
    else e = 0.64;
    w += e;
  }
  return 1.04 * w * size;
}

static inline void plot_i_escaped(FILE *f, const char *s) {
  for (; s && *s; ++s) {
    if (*s == '&') fputs("&amp;", f);
    else if (*s == '<') fputs("&lt;", f);
    else if (*s == '>') fputs("&gt;", f);
    else if (*s == '"') fputs("&quot;", f);
    else fputc(*s, f);
  }
}

enum { PLOT_START = 0, PLOT_MIDDLE = 1, PLOT_END = 2 };

/* Text with its baseline at y; anchor PLOT_START, PLOT_MIDDLE or PLOT_END; bold 0/1; rotate
   in degrees about (x, y) (0: none); colour NULL: black. */
static inline void plot_text(plot_canvas *c, double x, double y, double size, int anchor,
                             int bold, const char *colour, double rotate, const char *text) {
  static const char *an[3] = {"start", "middle", "end"};
  fprintf(c->f, "<text x=\"%.1f\" y=\"%.1f\" font-family=\"%s\" font-size=\"%.1f\"%s "
                "text-anchor=\"%s\" fill=\"%s\"", x, y, PLOT_FONT, size,
          bold ? " font-weight=\"bold\"" : "", an[anchor < 0 || anchor > 2 ? 0 : anchor],
          colour ? colour : "black");
  if (rotate != 0.0) fprintf(c->f, " transform=\"rotate(%g %.1f %.1f)\"", rotate, x, y);
  fputc('>', c->f);
  plot_i_escaped(c->f, text);
  fputs("</text>\n", c->f);
}

/* Text shrunk (down to 60% of size) so that its estimated width fits maxw; returns the size. */
static inline double plot_text_fit(plot_canvas *c, double x, double y, double maxw, double size,
                                   int anchor, int bold, const char *colour, const char *text) {
  double w = plot_text_width(text, size) * (bold ? 1.1 : 1.0);
  if (w > maxw && w > 0) size = size * maxw / w > 0.6 * size ? size * maxw / w : 0.6 * size;
  plot_text(c, x, y, size, anchor, bold, colour, 0.0, text);
  return size;
}

/* Text wrapped at spaces into lines no wider than maxw (estimated; a single word wider than
   that stands on its own line), the first baseline at y, lines `lh` apart. c NULL: only
   counts. Returns the number of lines. */
static inline int plot_text_wrap(plot_canvas *c, double x, double y, double maxw, double size,
                                 double lh, int anchor, const char *colour, const char *text) {
  char line[1024];
  const char *p = text;
  int lines = 0;
  while (p && *p) {
    size_t n = 0, fit = 0;
    const char *q = p;
    while (*q == ' ') ++q;
    p = q;
    if (!*p) break;
    for (;;) { /* extend word by word */
      const char *e = p + n;
      size_t m;
      while (*e == ' ') ++e;
      while (*e && *e != ' ') ++e;
      m = (size_t)(e - p);
      if (m >= sizeof line) break;
      memcpy(line, p, m);
      line[m] = 0;
      if (fit && plot_text_width(line, size) > maxw) break;
      fit = n = m;
      if (!*e) break;
    }
    if (!fit) { /* a word longer than the buffer: cut it */
      fit = sizeof line - 1;
    }
    memcpy(line, p, fit);
    line[fit] = 0;
    if (c) plot_text(c, x, y + lines * lh, size, anchor, 0, colour, 0.0, line);
    ++lines;
    p += fit;
  }
  return lines;
}

/* ---- axes ------------------------------------------------------------------------------------ */

typedef struct plot_axes {
  plot_canvas *c;
  double px, py, pw, ph;  /* plot area, pixels */
  double x0, x1, y0, y1;  /* data rectangle */
  int clip;               /* clip-path id */
} plot_axes;

/* Widens lo, hi (start with lo = HUGE_VAL, hi = -HUGE_VAL) to n values v[0], v[stride], ... */
static inline void plot_range(int n, const double *v, size_t stride, double *lo, double *hi) {
  int i;
  for (i = 0; i < n; ++i) {
    double t = v[(size_t)i * stride];
    if (t == t) {
      if (t < *lo) *lo = t;
      if (t > *hi) *hi = t;
    }
  }
}

/* lo, hi widened by frac of their span on each side (a point range by +-0.5) */
static inline void plot_pad(double *lo, double *hi, double frac) {
  double s = *hi - *lo;
  if (!(s > 0)) {
    if (!(*lo <= *hi)) *lo = *hi = 0.0;
    *lo -= 0.5;
    *hi += 0.5;
    return;
  }
  *lo -= frac * s;
  *hi += frac * s;
}

static inline void plot_axes_init(plot_axes *a, plot_canvas *c, double px, double py, double pw,
                                  double ph, double x0, double x1, double y0, double y1) {
  a->c = c;
  a->px = px;
  a->py = py;
  a->pw = pw;
  a->ph = ph;
  a->x0 = x0;
  a->x1 = x1 > x0 ? x1 : x0 + 1.0;
  a->y0 = y0;
  a->y1 = y1 > y0 ? y1 : y0 + 1.0;
  a->clip = c->next_id++;
  fprintf(c->f, "<defs><clipPath id=\"plotclip%d\"><rect x=\"%.2f\" y=\"%.2f\" width=\"%.2f\" "
                "height=\"%.2f\"/></clipPath></defs>\n", a->clip, px, py, pw, ph);
}

/* Same data units per pixel on both axes: the range that is too narrow grows about its
   centre. */
static inline void plot_equal_aspect(plot_axes *a) {
  double sx = (a->x1 - a->x0) / a->pw, sy = (a->y1 - a->y0) / a->ph, m;
  if (sx > sy) {
    m = 0.5 * (a->y0 + a->y1);
    a->y0 = m - 0.5 * sx * a->ph;
    a->y1 = m + 0.5 * sx * a->ph;
  } else {
    m = 0.5 * (a->x0 + a->x1);
    a->x0 = m - 0.5 * sy * a->pw;
    a->x1 = m + 0.5 * sy * a->pw;
  }
}

static inline double plot_sx(const plot_axes *a, double x) {
  return a->px + (x - a->x0) / (a->x1 - a->x0) * a->pw;
}
static inline double plot_sy(const plot_axes *a, double y) {
  return a->py + (a->y1 - y) / (a->y1 - a->y0) * a->ph;
}
/* centres of the cells of an nx x ny raster over the plot area (row 0 at the top) */
static inline double plot_cell_x(const plot_axes *a, int nx, int j) {
  return a->x0 + (j + 0.5) * (a->x1 - a->x0) / nx;
}
static inline double plot_cell_y(const plot_axes *a, int ny, int i) {
  return a->y1 - (i + 0.5) * (a->y1 - a->y0) / ny;
}

/* Polyline through n points (x[k * sx], y[k * sy]); dash NULL: solid; halo > 0: a white line
   that much wider underneath; opacity in (0, 1]. */
static inline void plot_polyline(const plot_axes *a, int n, const double *x, size_t sx,
                                 const double *y, size_t sy, const char *colour, double width,
                                 const char *dash, double halo, double opacity) {
  int pass, k;
  if (n < 2) return;
  for (pass = halo > 0 ? 0 : 1; pass < 2; ++pass) {
    fprintf(a->c->f, "<polyline clip-path=\"url(#plotclip%d)\" fill=\"none\" stroke=\"%s\" "
                     "stroke-width=\"%.2f\" stroke-linejoin=\"round\" stroke-linecap=\"round\"",
            a->clip, pass ? colour : "white", pass ? width : width + halo);
    if (dash) fprintf(a->c->f, " stroke-dasharray=\"%s\"", dash); /* the halo dashed too */
    if (opacity < 1.0) fprintf(a->c->f, " stroke-opacity=\"%.2f\"", opacity);
    fputs(" points=\"", a->c->f);
    for (k = 0; k < n; ++k)
      fprintf(a->c->f, "%s%.1f,%.1f", k ? " " : "", plot_sx(a, x[(size_t)k * sx]),
              plot_sy(a, y[(size_t)k * sy]));
    fputs("\"/>\n", a->c->f);
  }
}

enum { PLOT_CIRCLE = 0, PLOT_SQUARE, PLOT_TRIANGLE, PLOT_DIAMOND, PLOT_CROSS };

/* A marker of `size` px (its width) centred at pixel (X, Y) on canvas c. */
static inline void plot_marker_px(plot_canvas *c, int clip, double X, double Y, int shape,
                                  double size, const char *fill, const char *stroke) {
  double r = 0.5 * size;
  char cl[40] = "";
  if (clip >= 0) snprintf(cl, sizeof cl, " clip-path=\"url(#plotclip%d)\"", clip);
  if (!stroke) stroke = "none";
  if (!fill) fill = "none";
  switch (shape) {
  case PLOT_SQUARE:
    fprintf(c->f, "<rect%s x=\"%.1f\" y=\"%.1f\" width=\"%.1f\" height=\"%.1f\" fill=\"%s\" "
                  "stroke=\"%s\"/>\n", cl, X - r, Y - r, size, size, fill, stroke);
    break;
  case PLOT_TRIANGLE:
    fprintf(c->f, "<polygon%s points=\"%.1f,%.1f %.1f,%.1f %.1f,%.1f\" fill=\"%s\" "
                  "stroke=\"%s\"/>\n", cl, X, Y - 1.15 * r, X - r, Y + 0.85 * r, X + r,
            Y + 0.85 * r, fill, stroke);
    break;
  case PLOT_DIAMOND:
    fprintf(c->f, "<polygon%s points=\"%.1f,%.1f %.1f,%.1f %.1f,%.1f %.1f,%.1f\" fill=\"%s\" "
                  "stroke=\"%s\"/>\n", cl, X, Y - 1.2 * r, X + r, Y, X, Y + 1.2 * r, X - r, Y,
            fill, stroke);
    break;
  case PLOT_CROSS:
    fprintf(c->f, "<path%s d=\"M%.1f %.1fL%.1f %.1fM%.1f %.1fL%.1f %.1f\" stroke=\"%s\" "
                  "stroke-width=\"%.1f\" fill=\"none\"/>\n", cl, X - r, Y - r, X + r, Y + r,
            X - r, Y + r, X + r, Y - r, strcmp(stroke, "none") ? stroke : fill,
            size > 8 ? 2.0 : 1.5);
    break;
  default:
    fprintf(c->f, "<circle%s cx=\"%.1f\" cy=\"%.1f\" r=\"%.1f\" fill=\"%s\" stroke=\"%s\"/>\n",
            cl, X, Y, r, fill, stroke);
  }
}

static inline void plot_marker(const plot_axes *a, double x, double y, int shape, double size,
                               const char *fill, const char *stroke) {
  plot_marker_px(a->c, a->clip, plot_sx(a, x), plot_sy(a, y), shape, size, fill, stroke);
}

/* Ticks at 1-2-5 steps, about `want` of them over [lo, hi]: first tick, step, decimals. */
static inline void plot_i_ticks(double lo, double hi, int want, double *first, double *step,
                                int *decimals) {
  double raw = (hi - lo) / (want > 1 ? want : 1), mag = pow(10.0, floor(log10(raw))), m = raw / mag;
  double s = m < 1.5 ? 1.0 : m < 3.5 ? 2.0 : m < 7.5 ? 5.0 : 10.0;
  int d;
  *step = s * mag;
  *first = ceil(lo / *step - 1e-9) * *step;
  d = (int)-floor(log10(*step) + 1e-9);
  *decimals = d > 0 ? d : 0;
}

static inline void plot_i_num(char *buf, size_t cap, double v, int decimals) {
  if (fabs(v) < 1e-12) v = 0.0; /* no "-0" */
  snprintf(buf, cap, "%.*f", decimals, v);
}

/* Frame, ticks and tick labels (font 10), axis labels (11), title (12, bold) above the plot
   area; each may be NULL. Draw it after the content. */
static inline void plot_axes_frame(const plot_axes *a, const char *xlabel, const char *ylabel,
                                   const char *title) {
  FILE *f = a->c->f;
  double first, step, t, lw = 0.0;
  int dec, k;
  char buf[32];
  fprintf(f, "<rect x=\"%.2f\" y=\"%.2f\" width=\"%.2f\" height=\"%.2f\" fill=\"none\" "
             "stroke=\"#333333\" stroke-width=\"1\"/>\n", a->px, a->py, a->pw, a->ph);
  plot_i_ticks(a->x0, a->x1, a->pw > 160 ? 5 : 3, &first, &step, &dec);
  for (k = 0, t = first; t <= a->x1 + 1e-9 * step && k < 50; ++k, t = first + k * step) {
    double X = plot_sx(a, t);
    fprintf(f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#333333\"/>\n", X,
            a->py + a->ph, X, a->py + a->ph + 4);
    plot_i_num(buf, sizeof buf, t, dec);
    plot_text(a->c, X, a->py + a->ph + 15, 10, PLOT_MIDDLE, 0, "#333333", 0.0, buf);
  }
  plot_i_ticks(a->y0, a->y1, a->ph > 160 ? 5 : 3, &first, &step, &dec);
  for (k = 0, t = first; t <= a->y1 + 1e-9 * step && k < 50; ++k, t = first + k * step) {
    double Y = plot_sy(a, t);
    fprintf(f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#333333\"/>\n",
            a->px - 4, Y, a->px, Y);
    plot_i_num(buf, sizeof buf, t, dec);
    plot_text(a->c, a->px - 6, Y + 3.5, 10, PLOT_END, 0, "#333333", 0.0, buf);
    if (plot_text_width(buf, 10) > lw) lw = plot_text_width(buf, 10);
  }
  if (xlabel) plot_text(a->c, a->px + 0.5 * a->pw, a->py + a->ph + 30, 11, PLOT_MIDDLE, 0, NULL, 0.0, xlabel);
  if (ylabel) /* clear of the widest tick label */
    plot_text(a->c, a->px - 14 - (lw > 20 ? lw : 20), a->py + 0.5 * a->ph, 11, PLOT_MIDDLE, 0,
              NULL, -90.0, ylabel);
  if (title) plot_text_fit(a->c, a->px + 0.5 * a->pw, a->py - 7, a->pw + 30, 12, PLOT_MIDDLE, 1, NULL, title);
}

/* An image of ny x nx values over the plot area, colours map((v - vmin) / (vmax - vmin))
   quantised to 256 levels (NaN: the map's 0). 1 when written. */
static inline int plot_raster(const plot_axes *a, int nx, int ny, const double *v, double vmin,
                              double vmax, plot_colormap map) {
  plot_rgb pal[256];
  unsigned char *idx = (unsigned char *)malloc((size_t)nx * ny), *png = NULL;
  char *b64 = NULL;
  size_t len = 0, i;
  int k;
  if (!idx) {
    a->c->failed = 1;
    return 0;
  }
  for (k = 0; k < 256; ++k) pal[k] = map(k / 255.0);
  for (i = 0; i < (size_t)nx * ny; ++i) {
    double t = vmax > vmin ? (v[i] - vmin) / (vmax - vmin) : 0.0;
    if (!(t > 0.0)) t = 0.0;
    if (t > 1.0) t = 1.0;
    idx[i] = (unsigned char)floor(t * 255.0 + 0.5);
  }
  png = plot_png_indexed(nx, ny, idx, pal, 256, &len);
  free(idx);
  if (png) b64 = plot_base64(png, len);
  free(png);
  if (!b64) {
    a->c->failed = 1;
    return 0;
  }
  fprintf(a->c->f, "<image x=\"%.2f\" y=\"%.2f\" width=\"%.2f\" height=\"%.2f\" "
                   "preserveAspectRatio=\"none\" xlink:href=\"data:image/png;base64,%s\"/>\n",
          a->px, a->py, a->pw, a->ph, b64);
  free(b64);
  return 1;
}

/* A vertical colour bar at (x, y), w x h px, vmin at the bottom, with ticks and a label to its
   right (rotated). */
static inline int plot_colorbar(plot_canvas *c, double x, double y, double w, double h,
                                double vmin, double vmax, plot_colormap map, const char *label) {
  enum { NB = 128 };
  double v[NB], first, step, t;
  plot_axes a;
  int i, k, dec;
  char buf[32];
  if (!(vmax > vmin)) vmax = vmin + 1.0;
  plot_axes_init(&a, c, x, y, w, h, 0.0, 1.0, vmin, vmax);
  for (i = 0; i < NB; ++i) v[i] = plot_cell_y(&a, NB, i);
  if (!plot_raster(&a, 1, NB, v, vmin, vmax, map)) return 0;
  fprintf(c->f, "<rect x=\"%.2f\" y=\"%.2f\" width=\"%.2f\" height=\"%.2f\" fill=\"none\" "
                "stroke=\"#333333\"/>\n", x, y, w, h);
  plot_i_ticks(vmin, vmax, h > 150 ? 5 : 3, &first, &step, &dec);
  for (k = 0, t = first; t <= vmax + 1e-9 * step && k < 50; ++k, t = first + k * step) {
    double Y = plot_sy(&a, t);
    fprintf(c->f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#333333\"/>\n",
            x + w, Y, x + w + 3, Y);
    plot_i_num(buf, sizeof buf, t, dec);
    plot_text(c, x + w + 5, Y + 3.5, 9.5, PLOT_START, 0, "#333333", 0.0, buf);
  }
  if (label) plot_text(c, x + w + 40, y + 0.5 * h, 10, PLOT_MIDDLE, 0, NULL, -90.0, label);
  return 1;
}

/* ---- legend ------------------------------------------------------------------------------------ */

typedef struct plot_legend_item {
  const char *label;
  const char *colour;  /* line colour, or the marker's fill */
  double width;        /* line width; 0: no line */
  const char *dash;    /* NULL: solid */
  int shape;           /* marker shape; -1: no marker */
  const char *stroke;  /* marker outline (NULL: none) */
} plot_legend_item;

/* Items left to right from (x, y) (the top of the first row), wrapping within maxw; font
   `size`. c NULL: only measures. Returns the height used. */
static inline double plot_legend(plot_canvas *c, double x, double y, double maxw,
                                 const plot_legend_item *it, int n, double size) {
  double cx = x, row = y, lh = size * 1.6, sw = 26.0;
  int i;
  for (i = 0; i < n; ++i) {
    double w = sw + 5 + plot_text_width(it[i].label, size) + 14;
    if (cx > x && cx + w > x + maxw) {
      cx = x;
      row += lh;
    }
    if (c) {
      double my = row + 0.5 * lh;
      if (it[i].width > 0)
        fprintf(c->f, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"%s\" "
                      "stroke-width=\"%.1f\"%s%s%s/>\n", cx, my, cx + sw, my, it[i].colour,
                it[i].width, it[i].dash ? " stroke-dasharray=\"" : "", it[i].dash ? it[i].dash : "",
                it[i].dash ? "\"" : "");
      if (it[i].shape >= 0)
        plot_marker_px(c, -1, cx + 0.5 * sw, my, it[i].shape, 9, it[i].colour, it[i].stroke);
      plot_text(c, cx + sw + 5, my + 0.35 * size, size, PLOT_START, 0, NULL, 0.0, it[i].label);
    }
    cx += w;
  }
  return row - y + lh;
}

#endif /* TPLVM_EXAMPLES_PLOT_H */
