#!/bin/sh
# Install what the test suite needs on a Debian machine when it is missing.
#   sh tests/setup.sh cmocka | openblas | fuzzer | m32 | locale | chromium
set -e
need() { # $1 package, $2 file that shows it is installed
  if [ -e "$2" ]; then return 0; fi
  echo "tplvm: $1 is missing; installing it with apt-get" >&2
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "$1" >/dev/null
  [ -e "$2" ] || { echo "tplvm: could not install $1" >&2; exit 1; }
}
arch=$(gcc -dumpmachine 2>/dev/null || echo x86_64-linux-gnu)
case "$1" in
  cmocka) need libcmocka-dev /usr/include/cmocka.h ;;
  openblas) need libopenblas-dev "/usr/lib/$arch/libopenblas.so" ;;
  fuzzer) command -v clang >/dev/null || need clang /usr/bin/clang
          ls /usr/lib/llvm-*/lib/clang/*/lib/linux/libclang_rt.fuzzer-x86_64.a >/dev/null 2>&1 ||
            need libclang-rt-14-dev /usr/lib/llvm-14/lib/clang/14.0.6/lib/linux/libclang_rt.fuzzer-x86_64.a ;;
  m32) # gcc -m32 (clang -m32 takes the same files); x86-64 hosts only
       case "$arch" in x86_64-*) ;; *) echo "tplvm: no i386 multilib on $arch" >&2; exit 1 ;; esac
       need gcc-multilib "/usr/lib/gcc/$arch/$(gcc -dumpversion)/32/crtbegin.o"
       # a kernel booted without IA-32 emulation (ia32_emulation=off) cannot run i386 code:
       # qemu's user-mode emulator runs it then
       t=$(mktemp -d)
       printf 'int main(void) { return 0; }\n' > "$t/p.c"
       gcc -m32 "$t/p.c" -o "$t/p" || { rm -rf "$t"; echo "tplvm: gcc -m32 does not link" >&2; exit 1; }
       "$t/p" 2>/dev/null || command -v qemu-i386 >/dev/null || need qemu-user /usr/bin/qemu-i386
       rm -rf "$t" ;;
  locale) # a locale with a decimal comma, for the test that motion files ignore LC_NUMERIC
       if locale -a 2>/dev/null | grep -qi '^de_DE\.utf-\?8$'; then exit 0; fi
       need locales /usr/sbin/locale-gen
       SUDO=""
       if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
       $SUDO sed -i 's/^# *\(de_DE\.UTF-8 UTF-8\)/\1/' /etc/locale.gen
       grep -q '^de_DE\.UTF-8 UTF-8' /etc/locale.gen || echo 'de_DE.UTF-8 UTF-8' | $SUDO tee -a /etc/locale.gen >/dev/null
       $SUDO locale-gen >/dev/null ;;
  chromium) need chromium /usr/bin/chromium ;; # the report page check (tests/check_report.sh)
  *) echo "usage: setup.sh cmocka|openblas|fuzzer|m32|locale|chromium" >&2; exit 2 ;;
esac
