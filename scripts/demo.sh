#!/usr/bin/env bash
# The main job on the built-in `park` world: simulate a ground robot, build its labelled
# map, evaluate it against the truth, plot it, and print the key figures.
set -euo pipefail
OUT=${1:-demo_out}
BIN=${VENV:-.venv}/bin
DURATION=${DEMO_DURATION:-120}
SEED=${DEMO_SEED:-1}
mkdir -p "$OUT"

echo "demo: simulating ${DURATION} s of a ground robot in 'park' (seed ${SEED})"
"$BIN/semslam" simulate park --platform ground --duration "$DURATION" --seed "$SEED" --out "$OUT/runs/park-ground"

echo "demo: building the labelled map (lidar + odometry + camera, iSAM2)"
"$BIN/semslam" run "$OUT/runs/park-ground" --out "$OUT/maps/park-ground"

echo "demo: evaluating against the ground truth"
"$BIN/semslam" eval "$OUT/maps/park-ground" --truth "$OUT/runs/park-ground" --json > "$OUT/eval-park-ground.json"

echo "demo: plotting"
"$BIN/semslam" plot "$OUT/maps/park-ground" --truth "$OUT/runs/park-ground" --out "$OUT/park-ground.png"
"$BIN/semslam" plot "$OUT/maps/park-ground" --truth "$OUT/runs/park-ground" --errors --out "$OUT/park-ground-errors.png"

"$BIN/python" - "$OUT/eval-park-ground.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
def f(v, unit=""):
    return "n/a" if v is None else (f"{v:.3f}{unit}" if isinstance(v, float) else str(v))
print("demo: key figures (park, ground robot)")
print(f"  trajectory error (ATE RMSE)   {f(r['ate_rmse_m'], ' m')}   over {f(r.get('path_length_m'), ' m')} driven")
print(f"  landmark error (RMSE)         {f(r['landmark_rmse_m'], ' m')}   {r['landmarks']} landmarks")
print(f"  association precision/recall  {f(r['association_precision'])} / {f(r['association_recall'])}")
nav = r.get("navigable_accuracy") or {}
print("  navigability accuracy         " + ", ".join(f"{k} {f(v)}" for k, v in nav.items()))
print(f"  terrain mean IoU              {f(r.get('terrain_miou'))}")
PY
echo "demo: outputs in $OUT/ (maps/park-ground is a map bundle; park-ground.png the picture)"
