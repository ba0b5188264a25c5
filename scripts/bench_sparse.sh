#!/usr/bin/env bash
# Sparse SfM against COLMAP 3.8 on the same rendered images: our features + matching + verification + mapping
# (examples/bench_sparse) and COLMAP's feature_extractor + exhaustive_matcher + mapper (CPU, 2 threads), both
# with the true pinhole intrinsics held fixed, both scored by `sfm eval` against the renderer's truth. Also runs
# ours with unknown focal length (COLMAP's prior 1.2 x width, refined). Prints a markdown table.
#
#   scripts/bench_sparse.sh [WORKDIR] [SCENES...]     (default target/bench-sparse; room:20 orbit:24 orbit:16 orbit:12 facade:12 room:40)
#
# COLMAP_RUNS=N runs COLMAP N times per scene (default 1), one row each: its mapper is multi-threaded and not
# deterministic, and where it fails its time varies (the 10-view orbit: 16-28 s). The ratio is then against the
# median of its times.
# Needs Debian's `colmap` (apt-get install colmap); without it only our rows are printed.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-target/bench-sparse}
shift || true
scenes=("$@")
[ ${#scenes[@]} -gt 0 ] || scenes=(room:20 orbit:24 orbit:16 orbit:12 facade:12 room:40)
cargo build --release -q -p sfm --example bench_sparse
cargo build --release -q -p sfm
sfm=target/release/sfm
bench=target/release/examples/bench_sparse
mkdir -p "$work"
score() { # MODEL_DIR GT -> "reg rot_med rot_max trans_med"
    "$sfm" eval "$1" --gt "$2" | python3 -c "import json,sys; p=json.load(sys.stdin)['poses']; print(f\"{p['registered']}/{p['views']} {p['rotation_median_deg']:.3f} {p['rotation_max_deg']:.3f} {p['pair_translation_median_deg']:.3f}\")"
}
echo "| scene | method | time (s) | registered | rotation median / max (deg) | translation-direction median (deg) | time ratio COLMAP / ours |"
echo "|---|---|---|---|---|---|---|"
for s in "${scenes[@]}"; do
    kind=${s%%:*}; n=${s##*:}; d="$work/$kind-$n"
    [ -f "$d/sparse/images.txt" ] || "$sfm" -q synth --scene "$kind" --views "$n" -o "$d"
    rm -rf "$d/ours" "$d/ours-f" "$d/colmap"
    line=$("$bench" "$d" --out "$d/ours"); line=${line%%$'\n'*}
    t_ours=$(echo "$line" | sed -E 's/.*total \(features\.\.map\) ([0-9.]+) s.*/\1/')
    read -r reg rmed rmax tmed <<< "$(score "$d/ours" "$d")"
    line=$("$bench" "$d" --unknown-focal --out "$d/ours-f"); line=${line%%$'\n'*}
    t_ours_f=$(echo "$line" | sed -E 's/.*total \(features\.\.map\) ([0-9.]+) s.*/\1/')
    read -r freg frmed frmax ftmed <<< "$(score "$d/ours-f" "$d")"
    if command -v colmap > /dev/null; then
        params=$(awk '!/^#/ && NF { print $5","$6","$7","$8; exit }' "$d/sparse/cameras.txt")
        times=()
        for run in $(seq "${COLMAP_RUNS:-1}"); do
            rm -rf "$d/colmap"
            mkdir -p "$d/colmap/sparse" "$d/colmap/txt"
            t0=$(date +%s.%N)
            colmap feature_extractor --database_path "$d/colmap/db.db" --image_path "$d/images" \
                --ImageReader.single_camera 1 --ImageReader.camera_model PINHOLE --ImageReader.camera_params "$params" \
                --SiftExtraction.use_gpu 0 --SiftExtraction.num_threads 2 > "$d/colmap/log.txt" 2>&1
            colmap exhaustive_matcher --database_path "$d/colmap/db.db" --SiftMatching.use_gpu 0 \
                --SiftMatching.num_threads 2 >> "$d/colmap/log.txt" 2>&1
            colmap mapper --database_path "$d/colmap/db.db" --image_path "$d/images" --output_path "$d/colmap/sparse" \
                --Mapper.num_threads 2 --Mapper.ba_refine_focal_length 0 --Mapper.ba_refine_principal_point 0 \
                --Mapper.ba_refine_extra_params 0 >> "$d/colmap/log.txt" 2>&1 || true
            t1=$(date +%s.%N)
            t_colmap=$(echo "$t0 $t1" | awk '{ printf "%.2f", $2 - $1 }')
            times+=("$t_colmap")
            if [ -d "$d/colmap/sparse/0" ]; then
                colmap model_converter --input_path "$d/colmap/sparse/0" --output_path "$d/colmap/txt" --output_type TXT >> "$d/colmap/log.txt" 2>&1
                read -r creg crmed crmax ctmed <<< "$(score "$d/colmap/txt" "$d")"
            else
                creg="0/$n"; crmed=-; crmax=-; ctmed=-
            fi
            label="COLMAP 3.8"
            [ "${COLMAP_RUNS:-1}" -gt 1 ] && label="COLMAP 3.8, run $run"
            echo "| $kind $n | $label | $t_colmap | $creg | $crmed / $crmax | $ctmed | |"
        done
        t_median=$(printf '%s\n' "${times[@]}" | sort -g | awk '{ v[NR] = $1 } END { if (NR % 2) print v[(NR + 1) / 2]; else printf "%.2f", (v[NR / 2] + v[NR / 2 + 1]) / 2 }')
        ratio=$(echo "$t_median $t_ours" | awk '{ printf "%.2f", $1 / $2 }')
    else
        ratio="-"
    fi
    echo "| $kind $n | sfm, known intrinsics | $t_ours | $reg | $rmed / $rmax | $tmed | $ratio |"
    echo "| $kind $n | sfm, unknown focal | $t_ours_f | $freg | $frmed / $frmax | $ftmed | |"
done
