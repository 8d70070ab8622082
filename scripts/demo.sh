#!/usr/bin/env bash
# The main job on the built-in `park` world: simulate a ground robot and its aerial
# companion (which surveys the area the ground robot drives), build both labelled maps,
# merge them (relative pose unknown), evaluate everything against the truth, plot it,
# and print the key figures. The two robots run side by side (two processes).
set -euo pipefail
OUT=${1:-demo_out}
BIN=${VENV:-.venv}/bin
DURATION=${DEMO_DURATION:-120}
# seed 7: the ground robot's 120 s loop passes a dozen trees (the merge aligns on them)
SEED=${DEMO_SEED:-7}
mkdir -p "$OUT/runs" "$OUT/maps"
G=park-ground
A=park-aerial
START=$(date +%s)

# run "label" cmd...: in the background, output to $OUT/<label>.log
pids=()
bg() {
    local label=$1
    shift
    "$@" >"$OUT/$label.log" 2>&1 &
    pids+=($!)
}
wait_all() {
    local ok=0
    for p in "${pids[@]}"; do wait "$p" || ok=1; done
    pids=()
    if [ "$ok" -ne 0 ]; then
        echo "demo: a step failed; see the logs in $OUT/" >&2
        tail -n 5 "$OUT"/*.log >&2
        exit 1
    fi
}

echo "demo: simulating ${DURATION} s of a ground robot and an aerial robot in 'park' (seed ${SEED})"
bg sim-ground "$BIN/semslam" simulate -q park --platform ground --duration "$DURATION" --seed "$SEED" --out "$OUT/runs/$G"
bg sim-aerial "$BIN/semslam" simulate -q park --platform aerial --duration "$DURATION" --seed "$SEED" --out "$OUT/runs/$A"
wait_all

echo "demo: building both labelled maps (ground: lidar + odometry + camera; aerial: downward camera + odometry + altimeter)"
bg run-ground "$BIN/semslam" run -q "$OUT/runs/$G" --out "$OUT/maps/$G"
bg run-aerial "$BIN/semslam" run -q "$OUT/runs/$A" --out "$OUT/maps/$A"
wait_all

echo "demo: merging the two maps (no shared frame: aligned on the trees both robots mapped)"
"$BIN/semslam" merge -q "$OUT/maps/$G" "$OUT/maps/$A" --out "$OUT/maps/park-shared"

echo "demo: evaluating against the ground truth"
for m in $G $A; do
    "$BIN/semslam" eval "$OUT/maps/$m" --truth "$OUT/runs/$m" --json >"$OUT/eval-$m.json"
done
# the merged map is in the ground map's frame: the ground run's truth applies
"$BIN/semslam" eval "$OUT/maps/park-shared" --truth "$OUT/runs/$G" --json >"$OUT/eval-park-shared.json"

echo "demo: plotting"
bg plot-ground "$BIN/semslam" plot "$OUT/maps/$G" --truth "$OUT/runs/$G" --out "$OUT/$G.png"
bg plot-aerial "$BIN/semslam" plot "$OUT/maps/$A" --truth "$OUT/runs/$A" --out "$OUT/$A.png"
wait_all
bg plot-shared "$BIN/semslam" plot "$OUT/maps/park-shared" --truth "$OUT/runs/$G" --out "$OUT/park-shared.png"
bg plot-errors "$BIN/semslam" plot "$OUT/maps/$G" --truth "$OUT/runs/$G" --errors --out "$OUT/$G-errors.png"
wait_all

"$BIN/python" - "$OUT" "$G" "$A" "$(($(date +%s) - START))" <<'PY'
import json, sys
from pathlib import Path

from mapping.merge.evaluate import alignment_errors
from semslam.core.bundle import load_map
from semslam.core.run import load_run

out, g, a, secs = Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
ev = {k: json.loads((out / f"eval-{k}.json").read_text()) for k in (g, a, "park-shared")}


def f(v, unit=""):
    return "n/a" if v is None else (f"{v:.3f}{unit}" if isinstance(v, float) else str(v))


def confident(r):
    """Accuracy / false-navigable over the cells decided at confidence >= 0.75, and their
    share of the observed cells (an aerial map's: the cells whose airspace it saw)."""
    cov = r.get("navigable_coverage") or {}
    parts = []
    for p, c in cov.items():
        if isinstance(c, dict) and c.get("accuracy_confident") is not None:
            parts.append(f"{p} {c['accuracy_confident']:.3f} / {100 * c['false_navigable_confident']:.2f} %"
                         f" over {100 * c['confident']:.0f} %")
    return ", ".join(parts) or "n/a"


for k, label in ((g, "ground robot"), (a, "aerial robot")):
    r = ev[k]
    print(f"demo: key figures (park, {label})")
    print(f"  trajectory error (ATE RMSE)   {f(r['ate_rmse_m'], ' m')}   over {f(r.get('path_length_m'), ' m')}")
    print(f"  landmark error (RMSE)         {f(r['landmark_rmse_m'], ' m')}   {r['landmarks']} landmarks")
    if r.get("association_precision") is not None:
        print(f"  association precision/recall  {f(r['association_precision'])} / {f(r['association_recall'])}")
    nav = r.get("navigable_accuracy") or {}
    print("  navigability accuracy         " + ", ".join(f"{p} {f(v)}" for p, v in nav.items()))
    print(f"  confident cells: acc / f-nav  {confident(r)}")
    print(f"  terrain mean IoU              {f(r.get('terrain_miou'))}")
merged = load_map(out / "maps" / "park-shared")
maps = [load_map(out / "maps" / k) for k in (g, a)]
truths = [load_run(out / "runs" / k).truth.trajectory for k in (g, a)]
err = alignment_errors(merged, maps, truths)[0]
entry = next(e for e in merged.provenance["inputs"] if e.get("input_index") == 1)
r = ev["park-shared"]
print("demo: key figures (park, merged ground + aerial map)")
print(f"  alignment error vs truth      {err.translation_m:.3f} m, {err.rotation_deg:.3f} deg"
      f"   ({entry.get('matched_landmarks', 0)} trees matched)")
nav = r.get("navigable_accuracy") or {}
best = {p: max((ev[k].get("navigable_accuracy") or {}).get(p) or 0.0 for k in (g, a)) for p in nav}
print("  navigability accuracy         " + ", ".join(
    f"{p} {f(v)} (best input {best[p]:.3f})" for p, v in nav.items()))
print(f"  confident cells: acc / f-nav  {confident(r)}")
print(f"  terrain mean IoU              {f(r.get('terrain_miou'))}")
print(f"  landmarks                     {r['landmarks']}")
print(f"demo: {secs} s for the whole demo")
PY
echo "demo: outputs in $OUT/ (maps/ holds the three map bundles; park-shared.png is the merged map)"
