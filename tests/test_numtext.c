/* Numbers in motion files, independent of the C locale: the BVH reader against the C
   library's strtod and the writer against its "%.17g", both in the "C" locale, on random
   doubles (every exponent, subnormals included), random decimal strings and the classic hard
   cases (ties, the subnormal boundary, DBL_MAX); then the same files read and written under
   a locale with a decimal comma (de_DE, when installed: tests/setup.sh locale), which must
   change nothing. */
#include "common.h"
#include <locale.h>

enum { NVAL = 20000 };

/* A BVH of one root with one position channel and one frame per value. */
static char *bvh_of(const char *const *vals, int n) {
  size_t cap = 256 + (size_t)n * 72, len;
  char *t = (char *)malloc(cap);
  int i;
  assert_non_null(t);
  len = (size_t)sprintf(t, "HIERARCHY\nROOT r\n{\n OFFSET 0 0 0\n CHANNELS 1 Xposition\n"
                           " End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: %d\n"
                           "Frame Time: 0.5\n", n);
  for (i = 0; i < n; ++i) len += (size_t)sprintf(t + len, "%s\n", vals[i]);
  return t;
}

static uint64_t bits(double v) {
  uint64_t u;
  memcpy(&u, &v, sizeof u);
  return u;
}

/* Random decimal strings: 1-30 digits, a point somewhere or none, an exponent or none. */
static void random_decimal(test_rng *r, char *s) {
  int nd = 1 + (int)(test_uniform(r) * 30), point = (int)(test_uniform(r) * (nd + 2)), i, k = 0;
  if (test_uniform(r) < 0.3) s[k++] = '-';
  for (i = 0; i < nd; ++i) {
    if (i == point) s[k++] = '.';
    s[k++] = (char)('0' + (int)(test_uniform(r) * 10));
  }
  if (test_uniform(r) < 0.8) k += sprintf(s + k, "e%d", (int)(test_uniform(r) * 660) - 340);
  s[k] = 0;
}

/* A random finite double from random bits (any exponent, subnormals, both signs). */
static double random_double(test_rng *r) {
  for (;;) {
    uint64_t u = ((uint64_t)(test_uniform(r) * 4294967296.0) << 32) |
                 (uint64_t)(test_uniform(r) * 4294967296.0);
    double v;
    memcpy(&v, &u, sizeof v);
    if (isfinite(v)) return v;
  }
}

typedef struct num_run {
  char *text;          /* the BVH */
  double *want;        /* strtod of each value string */
  char **str;          /* the value strings */
  char *written;       /* tplvm_bvh_save of what was read */
  size_t wlen;
} num_run;

static const char *HARD[] = {
  "0", "-0", "0.1", "1e23", "9007199254740993", "9007199254740992.5", "9007199254740994.5",
  "2.4703282292062327e-324", "2.4703282292062328e-324", "4.9406564584124654e-324", "5e-324",
  "1e-400", "-1e-400", "2.2250738585072011e-308", "2.2250738585072012e-308",
  "2.2250738585072014e-308", "1.7976931348623157e308", "1.7976931348623158e308",
  "1.00000000000000011102230246251565404236316680908203125",
  "1.00000000000000011102230246251565404236316680908203126",
  "0.000000000000000000000000000000000000001", "123456789012345678901234567890", ".5", "5.",
  "+3.25", "1E5", "7e+0", "-.0e-7", "3.0000000000000004", "8.98846567431158e307",
  "1.2345678901234567e-300", "4.4501477170144023e-308", "6.9533558078350043e-310",
};

/* Fill a run: the strings (the hard ones, %.17g of random doubles, random decimals), what
   strtod makes of them in the current locale's "C" form, the parse and the write. */
static void num_fill(num_run *R, int n) {
  test_rng r = {0x7e57ull};
  int i, nh = (int)(sizeof HARD / sizeof HARD[0]);
  R->str = (char **)malloc(sizeof(char *) * (size_t)n);
  R->want = (double *)malloc(sizeof(double) * (size_t)n);
  assert_non_null(R->str);
  assert_non_null(R->want);
  for (i = 0; i < n; ++i) {
    R->str[i] = (char *)malloc(64);
    assert_non_null(R->str[i]);
    if (i < nh) strcpy(R->str[i], HARD[i]);
    else if (i % 2) snprintf(R->str[i], 64, "%.17g", random_double(&r));
    else
      do random_decimal(&r, R->str[i]); /* finite ones: beyond DBL_MAX is tested apart */
      while (!isfinite(strtod(R->str[i], NULL)));
    R->want[i] = strtod(R->str[i], NULL);
  }
  R->text = bvh_of((const char *const *)R->str, n);
}

static void num_free(num_run *R, int n) {
  int i;
  for (i = 0; i < n; ++i) free(R->str[i]);
  free(R->str);
  free(R->want);
  free(R->text);
}

/* Parse R's text and write it back; returns the motion (the caller destroys it). */
static tplvm_motion *num_parse_write(num_run *R, char **written, size_t *wlen) {
  tplvm_motion *m = NULL;
  tplvm_parse_info e;
  size_t n;
  assert_int_equal(tplvm_bvh_load(NULL, R->text, strlen(R->text), &m, &e), TPLVM_OK);
  assert_int_equal(tplvm_bvh_save(m, TPLVM_BVH_OWN_CHANNELS, NULL, 0, &n), TPLVM_OK);
  *written = (char *)malloc(n + 1);
  assert_non_null(*written);
  assert_int_equal(tplvm_bvh_save(m, TPLVM_BVH_OWN_CHANNELS, *written, n, &n), TPLVM_OK);
  (*written)[n] = 0;
  *wlen = n;
  return m;
}

static void test_numbers_against_libc(void **state) {
  num_run R;
  tplvm_motion *m;
  char *w, *p, want[40];
  size_t wlen;
  int i, bad_read = 0, bad_write = 0, n = test_quick() ? 4000 : NVAL;
  (void)state;
  assert_non_null(setlocale(LC_NUMERIC, "C"));
  num_fill(&R, n);
  /* values beyond DBL_MAX are refused (strtod gives Inf) */
  for (i = 0; i < n; ++i) assert_true(isfinite(R.want[i]));
  m = num_parse_write(&R, &w, &wlen);
  for (i = 0; i < n; ++i)
    if (bits(m->motion[i]) != bits(R.want[i])) {
      if (bad_read++ < 5) printf("  read '%s': %.17g, strtod %.17g\n", R.str[i], m->motion[i], R.want[i]);
    }
  p = strstr(w, "Frame Time: ");
  assert_non_null(p);
  p = strchr(p, '\n') + 1;
  for (i = 0; i < n; ++i) { /* each frame line is %.17g of the value */
    char *nl = strchr(p, '\n');
    snprintf(want, sizeof want, "%.17g", R.want[i]);
    assert_non_null(nl);
    if ((size_t)(nl - p) != strlen(want) || memcmp(p, want, strlen(want))) {
      if (bad_write++ < 5) printf("  wrote '%.*s' for %s\n", (int)(nl - p), p, want);
    }
    p = nl + 1;
  }
  printf("  %d numbers (the hard cases, %%.17g of random doubles, random decimals): read = strtod"
         " bitwise except %d, written = %%.17g except %d\n", n, bad_read, bad_write);
  assert_int_equal(bad_read, 0);
  assert_int_equal(bad_write, 0);
  { /* refused: beyond DBL_MAX after rounding, hex, inf, nan, a lone sign or point */
    static const char *BAD[] = {"1.7976931348623159e308", "1e309", "0x1p3", "inf", "nan", "-",
                                ".", "e5", "1e", "1e+", "1.2.3", "1,5"};
    for (i = 0; i < (int)(sizeof BAD / sizeof BAD[0]); ++i) {
      const char *one[1];
      char *t;
      tplvm_motion *b = NULL;
      one[0] = BAD[i];
      t = bvh_of(one, 1);
      if (tplvm_bvh_load(NULL, t, strlen(t), &b, NULL) != TPLVM_ERR_PARSE)
        fail_msg("'%s' was not refused", BAD[i]);
      free(t);
    }
  }
  tplvm_motion_destroy(m);
  free(w);
  num_free(&R, n);
}

/* The same text read and written under a locale with a decimal comma: the same motion and
   the same bytes. ASF and AMC share the reader. */
static void test_numbers_under_a_comma_locale(void **state) {
  static const char *LOCALES[] = {"de_DE.UTF-8", "de_DE.utf8", "de_DE", "fr_FR.UTF-8", "fr_FR.utf8"};
  num_run R;
  tplvm_motion *m0, *m1;
  char *w0, *w1, probe[16];
  size_t l0, l1;
  const char *got = NULL;
  int i, n = 2000;
  (void)state;
  assert_non_null(setlocale(LC_NUMERIC, "C"));
  num_fill(&R, n);
  m0 = num_parse_write(&R, &w0, &l0);
  for (i = 0; i < (int)(sizeof LOCALES / sizeof LOCALES[0]) && !got; ++i)
    got = setlocale(LC_NUMERIC, LOCALES[i]) ? LOCALES[i] : NULL;
  if (!got) {
    printf("  skipped: no locale with a decimal comma is installed (sh tests/setup.sh locale)\n");
  } else {
    snprintf(probe, sizeof probe, "%.1f", 0.5);
    printf("  under LC_NUMERIC=%s (printf writes 0.5 as '%s'): ", got, probe);
    assert_string_equal(probe, "0,5"); /* the locale is really in effect */
    m1 = num_parse_write(&R, &w1, &l1);
    setlocale(LC_NUMERIC, "C");
    assert_int_equal(m1->n_frames, m0->n_frames);
    assert_memory_equal(m1->motion, m0->motion, sizeof(double) * (size_t)n);
    assert_int_equal(l1, l0);
    assert_memory_equal(w1, w0, l0);
    printf("%d values read and written as under \"C\"\n", n);
    tplvm_motion_destroy(m1);
    free(w1);
  }
  setlocale(LC_NUMERIC, "C");
  tplvm_motion_destroy(m0);
  free(w0);
  num_free(&R, n);
}

int tplvm_test_numtext(void) {
  const struct CMUnitTest tests[] = {
    cmocka_unit_test(test_numbers_against_libc),
    cmocka_unit_test(test_numbers_under_a_comma_locale),
  };
  return cmocka_run_group_tests_name("numbers in text", tests, NULL, NULL);
}
