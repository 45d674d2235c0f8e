#!/bin/sh
# The demo's report page in headless Chromium.
#   sh tests/check_report.sh [--optional] BIN OUT
# BIN: a folder with the programs topology_fig2, gpdm_walk_run, animate_walk and report_page;
# they are run with --iters $REPORT_ITERS (30 by default: the figures, not the fits, are under
# test) into OUT, and report_page writes OUT/index.html. BIN "-": check OUT/index.html as it is
# (e.g. out/ after make demo). The page is loaded from file:// twice: --dump-dom, after the
# page's own script has marked #image-check with data-status ok / fail (every <img> complete
# with naturalWidth > 0) and data-images (their number), and --screenshot (OUT/index.png).
# Fails when an image did not load, when the page shows fewer images than the figure files
# list, or when the screenshot is missing; and, where rsvg-convert is installed, when it
# cannot render one of the figures (OUT/png/ gets them as PNG). --optional: says it skipped, and succeeds, when no
# Chromium is installed (sh tests/setup.sh chromium installs Debian's).
set -e
optional=0
if [ "$1" = "--optional" ]; then optional=1; shift; fi
BIN=$1
OUT=$2
ITERS=${REPORT_ITERS:-30}
[ -n "$OUT" ] || { echo "usage: check_report.sh [--optional] BIN|- OUT" >&2; exit 2; }
CHROME=$(command -v chromium || command -v chromium-browser || true)
if [ -z "$CHROME" ]; then
  if [ $optional = 1 ]; then
    echo "check-report: skipped (no chromium; sh tests/setup.sh chromium installs it)"
    exit 0
  fi
  echo "check-report: chromium is missing (sh tests/setup.sh chromium installs it)" >&2
  exit 1
fi
start=$(date +%s)
if [ "$BIN" != "-" ]; then
  rm -rf "$OUT"
  mkdir -p "$OUT"
  for p in topology_fig2 gpdm_walk_run animate_walk; do
    "$BIN/$p" --iters "$ITERS" --out "$OUT" > "$OUT/$p.log" 2>&1 ||
      { tail -20 "$OUT/$p.log"; echo "check-report: $p failed (log: $OUT/$p.log)" >&2; exit 1; }
  done
  "$BIN/report_page" --out "$OUT"
fi
page=$(cd "$OUT" && pwd)/index.html
[ -f "$page" ] || { echo "check-report: $page is missing" >&2; exit 1; }
want=$(cat "$OUT"/*.figures.tsv | grep -c .)
flags="--headless --no-sandbox --disable-gpu --hide-scrollbars --virtual-time-budget=15000"
dom=$(timeout 120 "$CHROME" $flags --dump-dom "file://$page" 2>/dev/null)
check=$(printf '%s\n' "$dom" | grep 'id="image-check"' || true)
status=$(printf '%s\n' "$check" | sed -n 's/.*data-status="\([a-z]*\)".*/\1/p')
images=$(printf '%s\n' "$check" | sed -n 's/.*data-images="\([0-9]*\)".*/\1/p')
rm -f "$OUT/index.png"
timeout 120 "$CHROME" $flags --window-size=1280,6000 --screenshot="$(cd "$OUT" && pwd)/index.png" \
  "file://$page" > /dev/null 2>&1 || true
rsvg=""
if command -v rsvg-convert > /dev/null; then
  mkdir -p "$OUT/png"
  for svg in $(cut -f1 "$OUT"/*.figures.tsv); do
    rsvg-convert "$OUT/$svg" -o "$OUT/png/${svg%.svg}.png" 2> "$OUT/png/rsvg.err" ||
      { cat "$OUT/png/rsvg.err" >&2; echo "check-report: FAILED: rsvg-convert cannot render $OUT/$svg" >&2; exit 1; }
  done
  rsvg="; rsvg-convert rendered them all ($OUT/png)"
else
  rsvg="; rsvg-convert is not installed: not tried"
fi
if [ "$status" != ok ] || [ "${images:-0}" -lt "$want" ] || [ ! -s "$OUT/index.png" ]; then
  echo "check-report: FAILED: $page: $(printf '%s' "$check" | sed 's/<[^>]*>//g');" \
    "status '${status:-none}', ${images:-no} images shown of $want listed," \
    "screenshot $( [ -s "$OUT/index.png" ] && echo written || echo missing)" >&2
  exit 1
fi
echo "check-report: $page: all $images images loaded in $("$CHROME" --version 2>/dev/null | head -1);" \
  "screenshot $OUT/index.png$rsvg ($(($(date +%s) - start)) s)"
