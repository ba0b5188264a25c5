#!/usr/bin/env bash
# End-to-end benchmark: `sfm reconstruct` (whole dense pipeline, default medium quality, classical refiner)
# on rendered scenes and on the example photos, scored by `sfm eval` (registration, rotation error, depth
# abs_rel, fused-cloud F-score at 1 %), with per-stage wall time and peak memory; and COLMAP 3.8's CPU sparse
# pipeline (feature_extractor + exhaustive_matcher + mapper; its dense stage needs CUDA) on the same images in
# the same run, with the ratio of our total time to COLMAP's sparse time. Both get the true intrinsics on the
# rendered scenes and none on the example photos. Prints markdown tables.
#
#   scripts/bench_pipeline.sh [WORKDIR]        (default target/bench-pipeline)
#   SFM_ARGS="--refiner learned --iterations 4" scripts/bench_pipeline.sh target/bench-learned
#                                              (extra `sfm reconstruct` options for every run)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-target/bench-pipeline}
cargo build --release -q -p sfm
sfm=$PWD/target/release/sfm
mkdir -p "$work"
rows=()
stage_rows=()
run_one() { # NAME IMAGES GT [sfm options...]
    local name=$1 images=$2 gt=$3; shift 3
    local ws="$work/$name.sfm"
    rm -rf "$ws" "$work/$name.ply" "$work/$name.glb"
    /usr/bin/time -f "%e %M" -o "$work/$name.time" "$sfm" -q reconstruct "$images" -o "$work/$name.ply" \
        -o "$work/$name.glb" --workspace "$ws" "$@" ${SFM_ARGS:-}
    read -r secs kb < "$work/$name.time"
    local e; e=$("$sfm" eval "$ws" --gt "$gt")
    local colmap_t="-"
    if command -v colmap > /dev/null; then
        local c="$work/$name.colmap"; rm -rf "$c"; mkdir -p "$c/sparse"
        local t0; t0=$(date +%s.%N)
        local cam=()
        [ -n "$colmap_params" ] && cam=(--ImageReader.camera_model PINHOLE --ImageReader.camera_params "$colmap_params")
        colmap feature_extractor --database_path "$c/db.db" --image_path "$images" --ImageReader.single_camera 1 \
            "${cam[@]}" --SiftExtraction.use_gpu 0 --SiftExtraction.num_threads 2 > "$c/log.txt" 2>&1
        colmap exhaustive_matcher --database_path "$c/db.db" --SiftMatching.use_gpu 0 --SiftMatching.num_threads 2 >> "$c/log.txt" 2>&1
        colmap mapper --database_path "$c/db.db" --image_path "$images" --output_path "$c/sparse" --Mapper.num_threads 2 >> "$c/log.txt" 2>&1 || true
        colmap_t=$(echo "$t0 $(date +%s.%N)" | awk '{ printf "%.1f", $2 - $1 }')
    fi
    rows+=("$(python3 - "$name" "$secs" "$kb" "$colmap_t" "$ws/report.json" <<PY
import json, sys
name, secs, kb, colmap_t, report = sys.argv[1:]
e = json.loads('''$e''')
p, d, c = e['poses'], e.get('depth') or {}, e.get('cloud') or {}
ratio = f"{float(secs) / float(colmap_t):.2f}" if colmap_t != '-' else '-'
print(f"| {name} | {p['registered']}/{p['views']} | {p['rotation_median_deg']:.3f} | "
      f"{d.get('median_scaled', {}).get('abs_rel', float('nan')):.4f} | {c.get('f_score', float('nan')):.3f} | "
      f"{float(secs):.1f} | {int(kb) / 1024:.0f} | {colmap_t} | {ratio} |")
PY
)")
    stage_rows+=("$(python3 -c "
import json; r = json.load(open('$ws/report.json'))
print('| $name | ' + ' | '.join(f\"{s['seconds']:.1f}\" for s in r['stages']) + ' |')")")
}
for s in room:20 orbit:24 facade:12; do
    kind=${s%%:*}; n=${s##*:}; d="$work/$kind-$n"
    [ -f "$d/sparse/images.txt" ] || "$sfm" -q synth --scene "$kind" --views "$n" -o "$d"
    params=$(awk '!/^#/ && NF { print $5","$6","$7","$8; exit }' "$d/sparse/cameras.txt")
    colmap_params=$params run_one "$kind-$n" "$d/images" "$d" --intrinsics "$params"
done
gt="$work/orbit-24"
colmap_params="" run_one "example-photos" examples/photos "$gt"
echo "| run | registered | rotation median (deg) | depth abs_rel | F-score at 1 % | total (s) | peak (MB) | COLMAP sparse (s) | ours / COLMAP |"
echo "|---|---|---|---|---|---|---|---|---|"
printf '%s\n' "${rows[@]}"
echo
echo "| run | load | features | match | init | refine | fuse | mesh (s) |"
echo "|---|---|---|---|---|---|---|---|"
printf '%s\n' "${stage_rows[@]}"
