#!/usr/bin/env bash
# Writes sample glTF files with sfm-fusion (a mesh of a rendered sphere as .glb and .gltf + .bin, and a point
# cloud as POINTS) and checks them with the Khronos glTF Validator (npm package gltf-validator, installed into
# target/gltf-validator). Fails on any validator error.
set -euo pipefail
cd "$(dirname "$0")/.."
out=target/gltf-samples
rm -rf "$out" && mkdir -p "$out"
if [ ! -d target/gltf-validator/node_modules/gltf-validator ]; then
    npm install --silent --no-audit --no-fund --prefix target/gltf-validator gltf-validator@2.0.0-dev.3.10 > /dev/null
fi
# WRITE_GLTF_SAMPLES: an already built write_gltf_samples (CI passes the test build's).
if [ -n "${WRITE_GLTF_SAMPLES:-}" ]; then
    "$WRITE_GLTF_SAMPLES" "$out"
else
    cargo run -q -p sfm-fusion --example write_gltf_samples -- "$out"
fi
NODE_PATH=target/gltf-validator/node_modules node scripts/validate_gltf.js "$out"/*.glb "$out"/*.gltf
