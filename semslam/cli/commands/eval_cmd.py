"""``semslam eval``: compare a map with the truth of a synthetic run."""

from __future__ import annotations

import argparse
import json
import math
import sys

NAME = "eval"
HELP = "evaluate a map against a run's ground truth (ATE, RPE, landmarks, association, labels)"
DESCRIPTION = """Evaluate the map bundle MAP.

With --truth RUN (a synthetic run folder) it reports the trajectory error after SE(2)
alignment (ate_rmse_m, ate_max_m), the relative pose error (rpe_trans_pct,
rpe_rot_deg_per_m), the landmark error (landmark_rmse_m), association precision and
recall, NEES (EKF), and the label quality (navigable_accuracy per platform,
false_navigable_rate, terrain_miou). Every map with a pose graph also reports chi2
(g2o's chi-square) and sesync_objective. Figures that do not apply are null.

Examples:
  semslam eval maps/park --truth runs/park
  semslam eval maps/csail --json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAP", help="map bundle folder")
    parser.add_argument(
        "--truth",
        metavar="RUN",
        help="synthetic run folder with ground truth, or a real log with a position reference "
        "(Victoria Park GPS, CARMEN corrected poses)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from semslam.core.bundle import load_map
    from semslam.scoring import evaluate

    m = load_map(args.map)
    truth = None
    if args.truth:
        from semslam.inputs import RUN_FORMATS, detect_format, load_input_run

        kind = detect_format(args.truth)
        if kind not in RUN_FORMATS:
            from semslam.core.errors import UsageError

            raise UsageError(f"--truth: {args.truth} is a {kind} file, not a run or a log")
        truth = load_input_run(args.truth, kind)
    report = evaluate(m, truth)
    if args.json:
        print(json.dumps(report, sort_keys=True, allow_nan=False, default=str))
    else:
        for key in sorted(report):
            value = report[key]
            if isinstance(value, float):
                value = f"{value:.4g}" if math.isfinite(value) else str(value)
            elif isinstance(value, dict):
                value = ", ".join(
                    f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items()
                )
            print(f"{key:24s} {value}", file=sys.stdout)
    return 0
