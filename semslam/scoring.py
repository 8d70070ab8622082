"""``semslam.evaluate``: every figure of ``semslam eval`` for one map (and its truth)."""

from __future__ import annotations

from typing import Any

from semslam.core.errors import UsageError
from semslam.core.labelled_map import LabelledMap
from semslam.core.run import Run
from semslam.evaluation import pose_graph_errors, reference_report, trajectory_report

#: inputs that carry their own identities (``semslam.graph_inputs``)
GRAPH_FORMATS = ("gtsam-planar", "g2o")

TRUTH_KEYS = (
    "ate_rmse_m",
    "ate_max_m",
    "rpe_trans_pct",
    "rpe_rot_deg_per_m",
    "landmark_rmse_m",
    "association_precision",
    "association_recall",
    "nees_mean",
    "navigable_accuracy",
    "false_navigable_rate",
    "terrain_miou",
)


def evaluate(m: LabelledMap, truth: Run | None = None) -> dict[str, Any]:
    """The evaluation object; keys that do not apply are ``None``."""
    report: dict[str, Any] = dict.fromkeys(TRUTH_KEYS)
    report["poses"] = len(m.trajectory)
    report["landmarks"] = len(m.landmarks)
    stats = dict(m.provenance.get("stats", {}))
    if len(m.pose_graph.edges):
        g = m.pose_graph
        report.update(pose_graph_errors(g.poses, g.edges, g.measurements, g.information))
    else:
        report["chi2"] = report["sesync_objective"] = None
    if truth is None and _from_graph_file(m):
        # a planar file run with --association auto was scored against the file's own
        # identities when it was built (semslam.graph_inputs): the file is its truth
        for key in ("association_precision", "association_recall"):
            if stats.get(key) is not None:
                report[key] = float(stats[key])
    if truth is not None and truth.truth is None and truth.reference is not None:
        # a real log: compare with its position reference (GPS, corrected poses)
        if len(m.trajectory) == 0:
            raise UsageError("the map has no trajectory to compare with the reference")
        ref = truth.reference
        report.update(reference_report(m.trajectory, ref.stamps, ref.xy))
        return report
    if truth is not None:
        if truth.truth is None:
            raise UsageError("--truth: that input has no ground truth and no position reference")
        if len(m.trajectory) == 0:
            raise UsageError("the map has no trajectory to compare with the truth")
        report.update(
            trajectory_report(
                m.trajectory,
                truth.truth.trajectory,
                m.landmarks.xy,
                m.landmarks.kind,
                truth.truth.landmarks,
                stats,
            )
        )
        from semslam.layers_stage import label_scores

        report.update(label_scores(m, truth))
    return report


def _from_graph_file(m: LabelledMap) -> bool:
    inputs = m.provenance.get("inputs", [])
    return bool(inputs) and all(
        isinstance(i, dict) and i.get("format") in GRAPH_FORMATS for i in inputs
    )
