#!/usr/bin/env bash
# The learned refinement, measured: network speed and memory per frame and iteration (lite at 320x240 and
# 640x480, official depth net at 320x240, official pose net at 128x128), then the refinement loop on the
# rendered scenes with the classical aggregator and with the learned lite network, same init, iterations
# 0/1/2/4 (depth abs_rel, log-RMSE, delta<1.25, coverage; pose errors before/after).
#
#   scripts/bench_learned.sh [WORKDIR]      (datasets from scripts/bench_sparse.sh, default target/bench-sparse)
set -euo pipefail
work=${1:-target/bench-sparse}
cargo build --release -q -p sfm --bins --examples
cargo build --release -q -p sfm-deepsfm --examples
for scene in room:20 orbit:24 facade:12; do
    kind=${scene%%:*}; n=${scene##*:}; d="$work/$kind-$n"
    [ -f "$d/sparse/images.txt" ] || target/release/sfm -q synth --scene "$kind" --views "$n" -o "$d"
done
echo "## network speed (random weights; 2 sources)"
target/release/examples/bench_nets --config lite --size 320x240 --repeat 3
target/release/examples/bench_nets --config lite --size 640x480 --repeat 2
target/release/examples/bench_nets --config official --size 320x240 --repeat 1 --skip-pose
target/release/examples/bench_nets --config official --size 128x128 --repeat 1
echo "## refinement loop"
for scene in room-20 orbit-24 facade-12; do
    for refiner in classical learned; do
        target/release/examples/bench_refine "$work/$scene" --refiner "$refiner" --iterations 4
    done
done
for refiner in classical learned; do
    target/release/examples/bench_refine "$work/room-20" --init noisy --refiner "$refiner" --iterations 4
done
