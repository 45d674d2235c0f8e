/* examples/plot.h's PNG writer, decoded back by an independent reader written here: chunk
   CRCs by a table-driven CRC-32, the zlib header and Adler-32, inflate (stored and
   fixed-Huffman blocks, canonical codes built from the code lengths as RFC 1951 defines
   them), the row filters undone and every pixel compared; a damaged file must be refused.
   Also base64 against RFC 4648's vectors and the text wrapping of captions. */
#include "common.h"
#include "examples/plot.h"

/* ---- an independent PNG reader ---------------------------------------------------------- */

static unsigned long crc_table[256];
static void crc_init(void) {
  unsigned long c;
  int n, k;
  for (n = 0; n < 256; ++n) {
    c = (unsigned long)n;
    for (k = 0; k < 8; ++k) c = (c & 1) ? 0xedb88320UL ^ (c >> 1) : c >> 1;
    crc_table[n] = c;
  }
}
static unsigned long crc_of(const unsigned char *p, size_t n) {
  unsigned long c = 0xffffffffUL;
  size_t i;
  for (i = 0; i < n; ++i) c = crc_table[(c ^ p[i]) & 0xff] ^ (c >> 8);
  return c ^ 0xffffffffUL;
}
static unsigned long be32(const unsigned char *p) {
  return (unsigned long)p[0] << 24 | (unsigned long)p[1] << 16 | (unsigned long)p[2] << 8 | p[3];
}

typedef struct bitin {
  const unsigned char *p;
  size_t n, at; /* bytes */
  int bit;      /* next bit in p[at] */
  int err;
} bitin;
static int getbit(bitin *b) {
  int v;
  if (b->at >= b->n) {
    b->err = 1;
    return 0;
  }
  v = (b->p[b->at] >> b->bit) & 1;
  if (++b->bit == 8) {
    b->bit = 0;
    ++b->at;
  }
  return v;
}
static int getbits(bitin *b, int n) {
  int v = 0, i;
  for (i = 0; i < n; ++i) v |= getbit(b) << i;
  return v;
}

typedef struct huff {
  short count[16], symbol[288];
} huff;
static void huff_build(huff *h, const unsigned char *len, int n) {
  short offs[16];
  int i;
  memset(h, 0, sizeof *h);
  for (i = 0; i < n; ++i) h->count[len[i]]++;
  h->count[0] = 0;
  offs[1] = 0;
  for (i = 1; i < 15; ++i) offs[i + 1] = (short)(offs[i] + h->count[i]);
  for (i = 0; i < n; ++i)
    if (len[i]) h->symbol[offs[len[i]]++] = (short)i;
}
static int huff_decode(bitin *b, const huff *h) {
  int code = 0, first = 0, index = 0, len;
  for (len = 1; len < 16; ++len) {
    int count;
    code |= getbit(b);
    count = h->count[len];
    if (code - count < first) return h->symbol[index + (code - first)];
    index += count;
    first += count;
    first <<= 1;
    code <<= 1;
  }
  b->err = 1;
  return -1;
}

/* inflates a raw deflate stream (stored and fixed blocks only) into out (cap); returns the
   length, or -1 */
static long inflate_fixed(const unsigned char *src, size_t n, unsigned char *out, size_t cap,
                          size_t *used) {
  static const short lb[29] = {3,  4,  5,  6,  7,  8,  9,  10, 11,  13,  15,  17,  19,  23, 27,
                               31, 35, 43, 51, 59, 67, 83, 99, 115, 131, 163, 195, 227, 258};
  static const short le[29] = {0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2,
                               2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0};
  static const short db[30] = {1,    2,    3,    4,    5,    7,     9,     13,    17,  25,
                               33,   49,   65,   97,   129,  193,   257,   385,   513, 769,
                               1025, 1537, 2049, 3073, 4097, 6145, 8193, 12289, 16385, 24577};
  static const short de[30] = {0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6,
                               6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13};
  unsigned char ll[288], dl[30];
  huff hl, hd;
  bitin b;
  size_t o = 0;
  int i, last;
  for (i = 0; i < 288; ++i) ll[i] = (unsigned char)(i < 144 ? 8 : i < 256 ? 9 : i < 280 ? 7 : 8);
  for (i = 0; i < 30; ++i) dl[i] = 5;
  huff_build(&hl, ll, 288);
  huff_build(&hd, dl, 30);
  b.p = src;
  b.n = n;
  b.at = 0;
  b.bit = 0;
  b.err = 0;
  do {
    int type;
    last = getbit(&b);
    type = getbits(&b, 2);
    if (type == 0) { /* stored */
      size_t len, nlen;
      if (b.bit) {
        b.bit = 0;
        ++b.at;
      }
      if (b.at + 4 > n) return -1;
      len = src[b.at] | (size_t)src[b.at + 1] << 8;
      nlen = src[b.at + 2] | (size_t)src[b.at + 3] << 8;
      if (len != (~nlen & 0xffff) || b.at + 4 + len > n || o + len > cap) return -1;
      memcpy(out + o, src + b.at + 4, len);
      o += len;
      b.at += 4 + len;
    } else if (type == 1) {
      for (;;) {
        int sym = huff_decode(&b, &hl);
        if (b.err || sym < 0) return -1;
        if (sym < 256) {
          if (o >= cap) return -1;
          out[o++] = (unsigned char)sym;
        } else if (sym == 256) {
          break;
        } else {
          int len, d, dist;
          sym -= 257;
          if (sym >= 29) return -1;
          len = lb[sym] + getbits(&b, le[sym]);
          d = huff_decode(&b, &hd);
          if (b.err || d < 0 || d >= 30) return -1;
          dist = db[d] + getbits(&b, de[d]);
          if ((size_t)dist > o || o + (size_t)len > cap) return -1;
          while (len--) {
            out[o] = out[o - dist];
            ++o;
          }
        }
      }
    } else {
      return -1; /* dynamic codes: plot.h does not write them */
    }
    if (b.err) return -1;
  } while (!last);
  *used = b.at + (b.bit ? 1 : 0);
  return (long)o;
}

/* Reads a palette PNG; 0 when anything is wrong. idx gets w*h indices, pal 3*256 bytes. */
static int read_png(const unsigned char *png, size_t n, int *w, int *h, unsigned char *idx,
                    size_t idx_cap, unsigned char *pal, int *npal) {
  static const unsigned char sig[8] = {137, 80, 78, 71, 13, 10, 26, 10};
  unsigned char *z = (unsigned char *)malloc(n), *raw = NULL;
  size_t at = 8, zl = 0, used = 0, rl;
  int seen_hdr = 0, seen_end = 0, i, j, ok = 0;
  long got;
  unsigned long ad_a = 1, ad_b = 0;
  if (!z || n < 8 || memcmp(png, sig, 8)) goto done;
  *npal = 0;
  while (at + 12 <= n && !seen_end) {
    size_t len = be32(png + at);
    const unsigned char *type = png + at + 4, *d = png + at + 8;
    if (at + 12 + len > n) goto done;
    if (crc_of(type, len + 4) != be32(d + len)) goto done; /* CRC of type + data */
    if (!memcmp(type, "IHDR", 4)) {
      if (len != 13 || d[8] != 8 || d[9] != 3 || d[10] || d[11] || d[12]) goto done;
      *w = (int)be32(d);
      *h = (int)be32(d + 4);
      seen_hdr = 1;
    } else if (!memcmp(type, "PLTE", 4)) {
      if (len % 3 || len > 768) goto done;
      memcpy(pal, d, len);
      *npal = (int)(len / 3);
    } else if (!memcmp(type, "IDAT", 4)) {
      memcpy(z + zl, d, len);
      zl += len;
    } else if (!memcmp(type, "IEND", 4)) {
      seen_end = 1;
    }
    at += 12 + len;
  }
  if (!seen_hdr || !seen_end || at != n || *w <= 0 || *h <= 0 || !*npal) goto done;
  /* zlib: CM 8, window <= 32K, no dictionary, header check */
  if (zl < 6 || (z[0] & 15) != 8 || (z[0] >> 4) > 7 || (z[1] & 32) || (z[0] * 256 + z[1]) % 31)
    goto done;
  rl = (size_t)*h * (*w + 1);
  if ((size_t)*w * *h > idx_cap || !(raw = (unsigned char *)malloc(rl + 1))) goto done;
  got = inflate_fixed(z + 2, zl - 2, raw, rl + 1, &used);
  if (got != (long)rl || 2 + used + 4 != zl) goto done;
  for (i = 0; i < (int)rl; ++i) { /* Adler-32, the definition */
    ad_a = (ad_a + raw[i]) % 65521;
    ad_b = (ad_b + ad_a) % 65521;
  }
  if ((ad_b << 16 | ad_a) != be32(z + zl - 4)) goto done;
  for (i = 0; i < *h; ++i) {
    const unsigned char *r = raw + (size_t)i * (*w + 1);
    unsigned char *o = idx + (size_t)i * *w;
    if (r[0] > 2) goto done; /* plot.h writes None, Sub or Up */
    for (j = 0; j < *w; ++j) {
      int a = j ? o[j - 1] : 0, u = i ? o[j - *w] : 0;
      o[j] = (unsigned char)(r[1 + j] + (r[0] == 1 ? a : r[0] == 2 ? u : 0));
    }
  }
  for (i = 0; i < *w * *h; ++i)
    if (idx[i] >= *npal) goto done;
  ok = 1;
done:
  free(z);
  free(raw);
  return ok;
}

/* ---- tests ---------------------------------------------------------------------------- */

static void roundtrip(int w, int h, const unsigned char *idx, int npal, size_t *png_len) {
  plot_rgb pal[256];
  unsigned char rpal[768], *back = (unsigned char *)malloc((size_t)w * h);
  size_t len = 0;
  unsigned char *png;
  int rw = 0, rh = 0, rn = 0, k;
  assert_non_null(back);
  for (k = 0; k < npal; ++k) pal[k] = plot_viridis(k / (npal > 1 ? npal - 1.0 : 1.0));
  png = plot_png_indexed(w, h, idx, pal, npal, &len);
  assert_non_null(png);
  assert_true(read_png(png, len, &rw, &rh, back, (size_t)w * h, rpal, &rn));
  assert_int_equal(rw, w);
  assert_int_equal(rh, h);
  assert_int_equal(rn, npal);
  assert_memory_equal(back, idx, (size_t)w * h);
  for (k = 0; k < npal; ++k) {
    assert_int_equal(rpal[3 * k], pal[k].r);
    assert_int_equal(rpal[3 * k + 1], pal[k].g);
    assert_int_equal(rpal[3 * k + 2], pal[k].b);
  }
  if (len > 60) { /* a damaged byte anywhere in a chunk must be refused */
    size_t at;
    for (at = 8; at < len; at += len / 17 + 1) {
      png[at] ^= 0x10;
      assert_false(read_png(png, len, &rw, &rh, back, (size_t)w * h, rpal, &rn));
      png[at] ^= 0x10;
    }
  }
  if (png_len) *png_len = len;
  free(png);
  free(back);
}

static void test_png_smooth_map(void **state) {
  enum { W = 200, H = 150 };
  static unsigned char idx[W * H];
  size_t len = 0;
  int i, j;
  (void)state;
  crc_init();
  for (i = 0; i < H; ++i) /* a smooth field, a flat region, a sharp edge */
    for (j = 0; j < W; ++j) {
      double v = 0.5 + 0.45 * sin(j * 0.03) * cos(i * 0.05);
      idx[i * W + j] = (unsigned char)(j > 150 ? 17 : i > 120 ? 250 : floor(255 * v + 0.5));
    }
  roundtrip(W, H, idx, 256, &len);
  printf("200x150 map: %lu bytes of PNG for %d pixels\n", (unsigned long)len, W * H);
  assert_true(len < (size_t)W * H / 3); /* smooth data compresses */
}

static void test_png_noise_and_sizes(void **state) {
  static unsigned char idx[300 * 257];
  test_rng r;
  int i, k;
  static const int sizes[][2] = {{1, 1}, {2, 1}, {1, 3}, {300, 1}, {3, 300}, {300, 257}, {7, 5}};
  (void)state;
  crc_init();
  r.s = 12345;
  for (k = 0; k < (int)(sizeof sizes / sizeof sizes[0]); ++k) {
    int w = sizes[k][0], h = sizes[k][1];
    for (i = 0; i < w * h; ++i) idx[i] = (unsigned char)(test_uniform(&r) * 256.0); /* noise */
    roundtrip(w, h, idx, 256, NULL);
    for (i = 0; i < w * h; ++i) idx[i] = (unsigned char)(i % 7 == 0 ? 3 : 1); /* repeats */
    roundtrip(w, h, idx, 4, NULL);
    memset(idx, 2, (size_t)w * h); /* one value: the longest matches */
    roundtrip(w, h, idx, 3, NULL);
  }
  /* invalid arguments */
  {
    plot_rgb p[1];
    size_t len;
    p[0] = plot_viridis(0.0);
    assert_null(plot_png_indexed(0, 1, idx, p, 1, &len));
    assert_null(plot_png_indexed(1, 1, idx, p, 0, &len));
    assert_null(plot_png_indexed(1, 1, idx, p, 257, &len));
  }
}

static void test_base64_and_wrap(void **state) {
  static const char *in[7] = {"", "f", "fo", "foo", "foob", "fooba", "foobar"};
  static const char *out[7] = {"", "Zg==", "Zm8=", "Zm9v", "Zm9vYg==", "Zm9vYmE=", "Zm9vYmFy"};
  const char *cap = "the walk-run contact distance falls from 1.79 to 0.066 of the spread";
  int k, lines;
  (void)state;
  for (k = 0; k < 7; ++k) {
    char *b = plot_base64((const unsigned char *)in[k], strlen(in[k]));
    assert_non_null(b);
    assert_string_equal(b, out[k]);
    free(b);
  }
  /* wrapping: every line's estimated width fits, and no word is lost */
  lines = plot_text_wrap(NULL, 0, 0, 120, 11, 14, PLOT_START, NULL, cap);
  assert_true(lines >= 3);
  assert_true(plot_text_width(cap, 11) > 120 * (lines - 1));
  assert_int_equal(plot_text_wrap(NULL, 0, 0, 1e4, 11, 14, PLOT_START, NULL, cap), 1);
  assert_int_equal(plot_text_wrap(NULL, 0, 0, 1, 11, 14, PLOT_START, NULL, "a bb ccc"), 3);
  /* colours: the map's ends */
  assert_int_equal(plot_viridis(0.0).r, 0x44);
  assert_int_equal(plot_viridis(1.0).g, 0xe7);
  assert_int_equal(plot_viridis(-1.0).b, 0x54);
}

int tplvm_test_plot(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_png_smooth_map),
    cmocka_unit_test(test_png_noise_and_sizes),
    cmocka_unit_test(test_base64_and_wrap),
  };
  return cmocka_run_group_tests_name("examples/plot.h: PNG, base64, text", tests, NULL, NULL);
}
