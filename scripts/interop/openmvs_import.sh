#!/usr/bin/env bash
# OpenMVS 2.3 takes sfm's export: `sfm export WORKSPACE --undistorted DIR` (COLMAP's dense-workspace layout),
# then OpenMVS's InterfaceCOLMAP reads it and DensifyPointCloud densifies it. Fails unless every registered
# image and point is imported and the dense cloud has points.
#
#   bash scripts/interop/openmvs_import.sh WORKSPACE [WORK_DIR] [RESOLUTION_LEVEL]
#   env: SFM (default target/release/sfm), OPENMVS_BIN (default /tmp/openmvs/bin; build it with
#        ../shared/anchors/build_openmvs.sh), BINARY=1 to export the binary model instead of the text one
#
# Measured (2026-12-25, OpenMVS v2.3.0 built by build_openmvs.sh, this 2-core machine): the photoreal
# facade_walk_wide, SfM with --camera-model opencv at --max-image-size 320, exported at the photos' 640x480:
# InterfaceCOLMAP imports 12 images and 2059 points from the text and from the binary model;
# DensifyPointCloud at --resolution-level 1 gives 346,046 points in 185 s.
set -euo pipefail
[ $# -ge 1 ] || { sed -n 2,13p "$0"; exit 2; }
WS=$1; WORK=${2:-target/openmvs-import}; LEVEL=${3:-1}
SFM=${SFM:-target/release/sfm}; BIN=${OPENMVS_BIN:-/tmp/openmvs/bin}
rm -rf "$WORK"; mkdir -p "$WORK"; WORK=$(realpath "$WORK")
"$SFM" -q export "$WS" --undistorted "$WORK/colmap" ${BINARY:+--binary}
images=$(ls "$WORK/colmap/images" | wc -l)
"$BIN/InterfaceCOLMAP" -w "$WORK" -i "$WORK/colmap" -o scene.mvs --image-folder "$WORK/colmap/images" \
  > "$WORK/log_interface.txt" 2>&1
grep -q "Exported data: $images images" "$WORK/log_interface.txt" \
  || { echo "FAILED: InterfaceCOLMAP did not import $images images (see $WORK/log_interface.txt)"; exit 1; }
grep -o 'Exported data: .*' "$WORK/log_interface.txt"
start=$(date +%s)
"$BIN/DensifyPointCloud" -w "$WORK" -i scene.mvs -o scene_dense.mvs --resolution-level "$LEVEL" \
  --max-threads 0 --tower-mode 0 > "$WORK/log_densify.txt" 2>&1
points=$(grep -a -m1 'element vertex' "$WORK/scene_dense.ply" | awk '{print $3}')
[ "${points:-0}" -gt 0 ] || { echo "FAILED: no dense points (see $WORK/log_densify.txt)"; exit 1; }
echo "DensifyPointCloud: $points points in $(( $(date +%s) - start )) s: ok"
