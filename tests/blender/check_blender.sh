#!/bin/sh
# Does Blender read the BVH files this library writes as the library means them? Each file is
# imported with Blender's own importer (import_bvh.py) and its joints' world positions at the
# first, middle and last frame are compared with tplvm_fk's (fk_dump). A file passes when the
# largest distance is at most TOL (1e-5) times the skeleton's height: Blender keeps bone
# positions and keys in single precision, so about 1e-7 of the height is the best it can do.
#
#   sh tests/blender/check_blender.sh        (from make check-blender)
#
# Environment: DATA (../shared/data) and OUT (out), relative to the repository's top; BLENDER
# (blender), installed with apt-get when missing; CC (cc).
# Files checked:
#   $OUT/*.bvh                     what make demo writes
#   $DATA/cmu/asf-amc/*/*.amc      each CMU take converted by fk_dump asf2bvh
#                                  (tplvm_motion_to_bvh, tplvm_bvh_save_file)
#   one CMU BVH from $DATA/cmu/bvh as it is: a control that Blender reads correctly, so a
#                                  failure there is the check's own
# Work files go to build/blender/. Exit status 1 when any file fails.
set -u
cd "$(dirname "$0")/../.." || exit 1
DATA=${DATA:-../shared/data}
OUT=${OUT:-out}
BLENDER=${BLENDER:-blender}
CC=${CC:-cc}
TOL=1e-5
WORK=build/blender
FK=build/fk_dump

if ! command -v "$BLENDER" >/dev/null 2>&1; then
  echo "check-blender: blender is missing; installing it with apt-get" >&2
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null &&
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq blender >/dev/null
  command -v "$BLENDER" >/dev/null 2>&1 || { echo "check-blender: could not install blender" >&2; exit 1; }
fi

mkdir -p "$WORK" || exit 1
$CC -std=c99 -Wall -Wextra -pedantic -O2 -I. tests/blender/fk_dump.c -o "$FK" -lm || exit 1

# The first of its arguments that exists (an unmatched glob stays as the pattern).
first() {
  for f in "$@"; do
    if [ -e "$f" ]; then echo "$f"; return; fi
  done
}

# Seconds since the epoch with a fraction where date(1) gives one.
now() { date +%s.%N 2>/dev/null | sed 's/\.N$//;s/\.$//'; }

# compare FK BLENDER: one result line (frames joints max_err rel_err verdict [reason]).
# Joints are matched by name; Blender cuts bone names to 63 bytes (its 64-byte buffer), so the
# library's name is cut the same way before looking it up. A name Blender renamed (a second
# bone of the same name becomes NAME.001) is reported rather than guessed at.
compare() {
  LC_ALL=C awk -v tol="$TOL" '
    function cut(s) { return length(s) > 63 ? substr(s, 1, 63) : s }
    FNR == 1 {
      side = (NR == 1) ? "fk" : "bl"
      for (i = 2; i < NF; i += 2) head[side, $i] = $(i + 1)
      next
    }
    side == "fk" {
      key = $1 SUBSEP cut($2)
      if ((key in fx) && !dup) dup = $2
      fx[key] = $3; fy[key] = $4; fz[key] = $5; order[++n] = key; fname[key] = $2
      next
    }
    { key = $1 SUBSEP $2; bx[key] = $3; by[key] = $4; bz[key] = $5; nb++ }
    END {
      frames = head["fk", "frames"]; joints = head["fk", "joints"]; h = head["fk", "height"]
      why = ""
      if (dup != "") why = "duplicate joint name " dup
      else if (head["bl", "frames"] != frames) why = "Blender has " head["bl", "frames"] " frames"
      else if (head["bl", "joints"] != joints) why = "Blender has " head["bl", "joints"] " bones"
      else if (!(h > 0)) why = "zero height"
      max = 0; worst = ""
      for (i = 1; i <= n && why == ""; ++i) {
        key = order[i]
        if (!(key in bx)) { why = "no bone " fname[key]; break }
        dx = bx[key] - fx[key]; dy = by[key] - fy[key]; dz = bz[key] - fz[key]
        d = sqrt(dx * dx + dy * dy + dz * dz)
        if (d > max || worst == "") { max = d; split(key, kf, SUBSEP); worst = fname[key] "@" kf[1] }
      }
      if (why == "" && n == 0) why = "no positions to compare"
      if (why == "" && n != nb) why = "Blender gave " nb " positions for " n
      if (why != "") { printf "%s %s - - FAIL (%s)\n", frames, joints, why; exit }
      rel = max / h
      printf "%s %s %.3g %.3g %s (worst %s)\n", frames, joints, max, rel, rel <= tol + 0 ? "PASS" : "FAIL", worst
    }' "$1" "$2"
}

passed=0
failed=0
report() { # label, then the result words
  label=$1
  shift
  printf '%-34s %s\n' "$label" "$*"
  case " $* " in *" PASS "*) passed=$((passed + 1)) ;; *) failed=$((failed + 1)) ;; esac
}

# check LABEL FILE.bvh
check() {
  label=$1
  bvh=$2
  base=$WORK/$(echo "$label" | tr '/' '_')
  if ! "$FK" positions "$bvh" >"$base.fk" 2>"$base.fk.err"; then
    report "$label" "- - - - FAIL (fk_dump: $(tail -n 1 "$base.fk.err"))"
    return
  fi
  t0=$(now)
  if ! "$BLENDER" -b --factory-startup --python-exit-code 1 --python tests/blender/import_bvh.py \
       -- "$bvh" "$base.blender" >"$base.log" 2>&1; then
    why=$(sed -n 's/^import_bvh: FAILED: //p' "$base.log" | tail -n 1)
    size=$(awk 'NR == 1 { print $3, $5 }' "$base.fk")
    report "$label" "$size - - FAIL (Blender: ${why:-exited with an error, see $base.log})"
    return
  fi
  t1=$(now)
  report "$label" "$(compare "$base.fk" "$base.blender") $(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1fs", b - a }')"
}

printf '%-34s %s\n' "file" "frames joints max_err rel_err verdict (worst joint@frame) blender_time"

found=0
for f in "$OUT"/*.bvh; do
  [ -e "$f" ] || continue
  found=1
  check "$(basename "$OUT")/$(basename "$f" .bvh)" "$f"
done
[ "$found" = 1 ] || echo "check-blender: no BVH files in $OUT (make demo writes them)"

# a hand-made skeleton tools refuse as it is (joints with 0, 1 or 2 rotations, position
# channels off the root, a root OFFSET): written back in the portable form
here=$(dirname "$0")
if "$FK" resave "$here/sparse.bvh" "$WORK/sparse_portable.bvh" 2>"$WORK/sparse.err"; then
  check "hand-made/sparse (resaved)" "$WORK/sparse_portable.bvh"
else
  report "hand-made/sparse (resaved)" "- - - - FAIL (writer: $(tail -n 1 "$WORK/sparse.err"))"
fi

if [ -d "$DATA/cmu/asf-amc" ]; then
  for d in "$DATA"/cmu/asf-amc/*/; do
    asf=$(first "$d"*.asf)
    [ -n "$asf" ] || continue
    for amc in "$d"*.amc; do
      [ -e "$amc" ] || continue
      label="asf-amc/$(basename "$amc" .amc)"
      bvh="$WORK/$(echo "$label" | tr '/' '_').bvh"
      if "$FK" asf2bvh "$asf" "$amc" "$bvh" 2>"$bvh.err"; then
        check "$label" "$bvh"
      else
        report "$label" "- - - - FAIL (conversion: $(tail -n 1 "$bvh.err"))"
      fi
    done
  done
  # one take in metres and in centimetres too (tplvm_motion_to_bvh's length units)
  amc=$(first "$DATA"/cmu/asf-amc/*/*.amc)
  if [ -n "$amc" ]; then
    asf=$(first "$(dirname "$amc")"/*.asf)
    for u in m cm; do
      label="asf-amc/$(basename "$amc" .amc) in $u"
      bvh="$WORK/$(basename "$amc" .amc)_$u.bvh"
      if "$FK" asf2bvh "$asf" "$amc" "$bvh" "$u" 2>"$bvh.err"; then check "$label" "$bvh"
      else report "$label" "- - - - FAIL (conversion: $(tail -n 1 "$bvh.err"))"; fi
    done
  fi
  control=$(first "$DATA"/cmu/bvh/*/*.bvh)
  if [ -n "$control" ]; then check "control:cmu-bvh/$(basename "$control" .bvh)" "$control"; fi
else
  echo "check-blender: $DATA/cmu/asf-amc not found; skipping the CMU conversions"
fi

echo "$passed passed, $failed failed"
[ "$failed" = 0 ]
