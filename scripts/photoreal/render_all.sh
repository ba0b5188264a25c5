#!/usr/bin/env bash
# Renders the photoreal test bed (scripts/photoreal/generate.py) into OUT, one scene after another, in the
# background-friendly way: nice 19, each scene skipped when OUT/NAME/scene.json already exists and a stopped
# scene resumed at its first view not yet rendered (generate.py keeps the finished ones), one log per scene in
# OUT/logs/. Blender 3.4 (Debian: apt-get install blender).
#
#   bash scripts/photoreal/render_all.sh OUT [SCENE ...]     # default: every scene of the catalogue
#
# Measured on this 2-core machine (2026-12-25): facade_walk_wide (640x480, 32 samples) 19 s per view when
# nothing else ran, up to 158 s beside cargo builds (1165 s for its 12 views); test_facade_small (320x240,
# 16 samples) 2.5-4.9 s per view. OUT/NAME/scene.json records each view's time.
set -euo pipefail
out=${1:?usage: render_all.sh OUT [SCENE ...]}
shift
here=$(cd "$(dirname "$0")" && pwd)
gen="$here/generate.py"
if [ $# -eq 0 ]; then
  mapfile -t scenes < <(blender -b --factory-startup -P "$gen" -- --list 2>/dev/null | grep -P '^\w+\t' | cut -f1)
else
  scenes=("$@")
fi
mkdir -p "$out/logs"
for s in "${scenes[@]}"; do
  if [ -f "$out/$s/scene.json" ]; then echo "skip $s (done)"; continue; fi
  start=$(date +%s)
  if nice -n 19 blender -b --factory-startup -P "$gen" -- --scene "$s" --out "$out/$s" >> "$out/logs/$s.log" 2>&1 \
      && [ -f "$out/$s/scene.json" ]; then
    echo "$s: $(( $(date +%s) - start )) s"
  else
    echo "$s: FAILED (see $out/logs/$s.log)"
  fi
done
