#!/usr/bin/env bash
# Tests the optional feature backends of sfm-features: OpenCV's SIFT through the `opencv` crate and
# kornia-imgproc's SIFT (`kornia`). Installs what the `opencv` crate needs to build (Debian's libopencv-dev,
# clang and libclang-dev) when missing. Not part of `.ci/run`: the OpenCV bindings take minutes to build and
# CI already ran 25 minutes without them (issue #3 allows a separate, documented script).
#
#   bash scripts/test_backends.sh
set -euo pipefail
cd "$(dirname "$0")/.."
if ! dpkg -s libopencv-dev clang libclang-dev > /dev/null 2>&1; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libopencv-dev clang libclang-dev > /dev/null
fi
cargo clippy -p sfm-features --all-targets --features "opencv kornia" -- -D warnings
cargo test -p sfm-features --features "opencv kornia"
