#!/usr/bin/env bash
# Fuzzes every parser of user and workspace files (crates/cli/tests/parsers_fuzz.rs: COLMAP text and binary
# models, .npy, feature/match/verified-pair files, cameras.json, the workspace manifest, weights files, masks,
# photos' EXIF) with
# CASES random and mutated inputs each (default 20000; the weights files keep their 48), under a wall-clock
# bound of LIMIT seconds (default 900). A panic, a hang past the bound, or a single allocation over 256 MiB
# fails it. The README's test command runs the same test with 256 cases.
#
#   bash scripts/fuzz_parsers.sh [CASES] [LIMIT]
#
# Measured on this 2-core machine (2026-12-25), after the build, no failure: 5000 cases per parser (11 parsers)
# in 36 s; the default 20,000 in 209 s.
set -euo pipefail
cd "$(dirname "$0")/.."
cases=${1:-20000}
limit=${2:-900}
cargo test -p sfm --test parsers_fuzz --no-run
PROPTEST_CASES=$cases timeout "$limit" cargo test -p sfm --test parsers_fuzz
