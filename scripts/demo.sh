#!/usr/bin/env bash
# The main job on a built-in world. Grows with the pipeline (see README).
set -euo pipefail
OUT=${1:-demo_out}
BIN=${VENV:-.venv}/bin
mkdir -p "$OUT"
"$BIN/semslam" config --dump > "$OUT/config.toml"
echo "demo: wrote $OUT/config.toml"
