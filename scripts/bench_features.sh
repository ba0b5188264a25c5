#!/usr/bin/env bash
# Feature benchmark: our SIFT, COLMAP 3.8's CPU SIFT and OpenCV 4.6's SIFT on the same rendered images
# (room scene, 20 views, at 640x480 and 1024x768), same feature cap (8192), scored with the same matcher
# against the renderer's exact geometry. Prints markdown tables.
#
#   scripts/bench_features.sh [WORKDIR]        (default target/bench-features)
#
# Needs Debian's `colmap` and `python3-opencv` packages (apt-get install colmap python3-opencv); a detector
# whose tool is missing is skipped. Times per image include decoding the PNG. All tools use 2 threads.
# SFM_BENCH_FEATURES="kornia opencv" adds the optional Rust backends (kornia-imgproc's SIFT; OpenCV through
# the opencv crate, which needs libopencv-dev clang libclang-dev).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-target/bench-features}
features=${SFM_BENCH_FEATURES:-}
cargo build --release -q -p sfm-features --example bench_features --features "$features"
bench=target/release/examples/bench_features
rm -rf "$work"
"$bench" render "$work"
detectors=(ours)
for f in $features; do
    case $f in kornia) detectors+=(kornia) ;; opencv) detectors+=(opencv-rs) ;; esac
done
if command -v colmap > /dev/null; then
    for size in 640x480 1024x768; do
        d="$work/$size"
        mkdir -p "$d/colmap"
        n=$(ls "$d/images" | wc -l)
        t0=$(date +%s.%N)
        colmap feature_extractor --database_path "$d/colmap/database.db" --image_path "$d/images" \
            --ImageReader.single_camera 1 --SiftExtraction.use_gpu 0 --SiftExtraction.num_threads 2 \
            --SiftExtraction.max_num_features 8192 > "$d/colmap/log.txt" 2>&1
        t1=$(date +%s.%N)
        /usr/bin/python3 scripts/colmap_features.py "$d/colmap/database.db" "$d/colmap"
        echo "$t0 $t1 $n" | awk '{ printf "%.4f\n", ($2 - $1) / $3 }' > "$d/colmap/time_s.txt"
    done
    detectors+=(colmap)
fi
if /usr/bin/python3 -c "import cv2" 2> /dev/null; then
    for size in 640x480 1024x768; do
        /usr/bin/python3 scripts/opencv_features.py "$work/$size/images" "$work/$size/opencv"
    done
    detectors+=(opencv)
fi
"$bench" score "$work" "${detectors[@]}"
