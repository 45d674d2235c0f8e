#!/bin/sh
# Compile matrix: every language level and compiler with -Werror, TPLVM_STATIC in two
# translation units, OpenBLAS on and off, TPLVM_NO_SIMD, TPLVM_NO_STRINGS, TPLVM_NO_STDIO, TPLVM_PTHREADS, 32-bit (i386:
# 32-bit size_t and long, x87 arithmetic) with gcc and clang when the multilib files install, and a
# check that the default build links nothing but libc and libm.
set -e
B=build/matrix
mkdir -p "$B"
W="-Wall -Wextra -pedantic -Werror"
ok=0
run() { echo "  $*"; "$@"; ok=$((ok + 1)); }

cat > "$B/impl.c" <<'X'
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
int main(void) {
  tplvm_kernel k;
  tplvm_real x[4] = {0, 1, 2, 3}, K[4];
  if (tplvm_kernel_init_rbf_white(&k, 1.0, 1.0, 100.0) != TPLVM_OK) return 1;
  return tplvm_kernel_matrix(0, &k, 2, 2, x, 2, K, 2) == TPLVM_OK ? 0 : 1;
}
X
cp "$B/impl.c" "$B/impl.cc"
cat > "$B/static_a.c" <<'X'
#define TPLVM_STATIC
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
int other(void);
int main(void) { return (other() == 0 && tplvm_version()[0] == '0') ? 0 : 1; }
X
cat > "$B/static_b.c" <<'X'
#define TPLVM_STATIC
#define TPLVM_IMPLEMENTATION
#include "tplvm.h"
int other(void) { tplvm_lbfgs_param p; tplvm_lbfgs_param_init(&p); return tplvm_lbfgs_param_validate(&p); }
X
for cc in gcc clang; do
  for std in c99 c11; do
    run $cc -std=$std $W -O2 -I. "$B/impl.c" -o "$B/t_${cc}_$std" -lm
    run $cc -std=$std $W -O2 -march=native -I. "$B/impl.c" -o "$B/t_${cc}_${std}_native" -lm
    run $cc -std=$std $W -O2 -DTPLVM_USE_OPENBLAS -I. "$B/impl.c" -o "$B/t_${cc}_${std}_blas" -lopenblas -lm
  done
  run $cc -std=c99 $W -O2 -march=native -DTPLVM_NO_SIMD -DTPLVM_NO_STRINGS -I. "$B/impl.c" -o "$B/t_${cc}_plain" -lm
  run $cc -std=c99 $W -O2 -DTPLVM_NO_STDIO -I. "$B/impl.c" -o "$B/t_${cc}_nostdio" -lm
  run $cc -std=c99 $W -O2 -DTPLVM_PTHREADS -I. "$B/impl.c" -o "$B/t_${cc}_pthreads" -lm -pthread
  run $cc -std=c99 $W -O2 -I. "$B/static_a.c" "$B/static_b.c" -o "$B/t_${cc}_static" -lm
done
for cxx in g++ clang++; do
  run $cxx -std=c++11 $W -O2 -I. "$B/impl.cc" -o "$B/t_${cxx}" -lm
  run $cxx -std=c++11 $W -O2 -march=native -I. "$B/impl.cc" -o "$B/t_${cxx}_native" -lm
  run $cxx -std=c++11 $W -O2 -DTPLVM_USE_OPENBLAS -I. "$B/impl.cc" -o "$B/t_${cxx}_blas" -lopenblas -lm
  run $cxx -std=c++11 $W -O2 -DTPLVM_PTHREADS -I. "$B/impl.cc" -o "$B/t_${cxx}_pthreads" -lm -pthread
done
# examples/plot.h, the examples' plotting layer: C99 and C++11 with both compilers
cat > "$B/plot.c" <<'X'
#include "plot.h"
int main(void) {
  plot_canvas c;
  plot_axes a;
  double v[4] = {0, 1, 2, 3}, x[2] = {0, 1};
  plot_legend_item it = {"a", "#000000", 1.0, NULL, PLOT_CIRCLE, NULL};
  if (!plot_open(&c, "build/matrix/plot.svg", 200, 200)) return 1;
  plot_axes_init(&a, &c, 30, 30, 100, 100, 0, 1, 0, 1);
  plot_equal_aspect(&a);
  plot_raster(&a, 2, 2, v, 0, 3, plot_viridis);
  plot_polyline(&a, 2, x, 1, x, 1, "#1f77b4", 1.0, "3,2", 1.0, 0.5);
  plot_marker(&a, 0.5, 0.5, PLOT_DIAMOND, 8, "#ff7f0e", "black");
  plot_axes_frame(&a, "x", "y", "t");
  plot_colorbar(&c, 150, 30, 10, 100, 0, 3, plot_viridis_r, "v");
  plot_legend(&c, 0, 150, 200, &it, 1, 10);
  plot_text_wrap(&c, 0, 190, 200, 10, 12, PLOT_START, NULL, "a b c");
  return plot_close(&c) ? 0 : 1;
}
X
cp "$B/plot.c" "$B/plot.cc"
for cc in gcc clang; do
  run $cc -std=c99 $W -O2 -Iexamples "$B/plot.c" -o "$B/t_${cc}_plot" -lm
done
for cxx in g++ clang++; do
  run $cxx -std=c++11 $W -O2 -Iexamples "$B/plot.cc" -o "$B/t_${cxx}_plot" -lm
done
for t in "$B"/t_*; do "$t" || { echo "tplvm: $t failed at run time"; exit 1; }; done
# 32-bit: skipped, not failed, where gcc -m32 cannot be had (sh tests/setup.sh m32 installs it)
if sh tests/setup.sh m32; then
  for cc in gcc clang; do
    run $cc -m32 -std=c99 $W -O2 -I. "$B/impl.c" -o "$B/m32_${cc}" -lm
  done
  printf 'int main(void) { return 0; }\n' > "$B/m32_probe.c"
  gcc -m32 "$B/m32_probe.c" -o "$B/m32_probe"
  r32=""
  if ! "$B/m32_probe" 2>/dev/null; then
    r32=qemu-i386 # the kernel runs no i386 code (booted without IA-32 emulation)
    command -v qemu-i386 >/dev/null || r32=none
  fi
  if [ "$r32" = none ]; then
    echo "  the 32-bit builds are not run: this kernel runs no i386 code and qemu-i386 is missing"
  else
    for cc in gcc clang; do
      $r32 "$B/m32_${cc}" || { echo "tplvm: $B/m32_${cc} failed at run time"; exit 1; }
    done
    [ -z "$r32" ] || echo "  the 32-bit builds ran under qemu-i386"
  fi
else
  echo "  skipped: the 32-bit builds (gcc -m32 is missing and could not be installed: sh tests/setup.sh m32)"
fi
libs=$(ldd "$B/t_gcc_c99" | awk '{print $1}' | grep -v -E '^(linux-vdso|/lib64/ld-linux|libc\.so|libm\.so)' || true)
if [ -n "$libs" ]; then echo "tplvm: the default build links more than libc and libm: $libs"; exit 1; fi
echo "compile matrix: $ok builds passed, default build links only libc and libm"
