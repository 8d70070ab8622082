"""The online scores keep each keyframe's labels in a few long arrays (LabelRows): the
same concatenation and the same per-keyframe arrays as a list of them."""

from __future__ import annotations

import numpy as np
import pytest

from semslam import pipeline
from semslam.pipeline import LabelRows, OnlineScores


@pytest.mark.parametrize("block", [1, 3, 256])
def test_label_rows_give_back_every_keyframes_labels_in_order(block: int, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(pipeline, "LABEL_BLOCK", block)
    rng = np.random.default_rng(block)
    parts = [rng.integers(-1, 50, rng.integers(0, 6)).astype(np.int64) for _ in range(41)]
    rows = LabelRows()
    assert not rows and len(rows) == 0
    assert rows.flat().dtype == np.int64 and rows.flat().size == 0
    for p in parts:
        rows.append(p)
    assert len(rows) == 41 and rows
    np.testing.assert_array_equal(rows.flat(), np.concatenate(parts))
    back = list(rows)
    assert len(back) == 41
    for a, b in zip(back, parts, strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


class _Internal:
    """A back-end that associates itself and gives its labels per keyframe."""

    def __init__(self, labels: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        self.labels = labels

    def sighting_labels(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        return self.labels


def test_scores_of_an_internally_associating_backend_use_its_labels_per_keyframe() -> None:
    scores = OnlineScores()
    truth_p = [np.array([3, 4]), np.array([5]), np.array([], np.int64)]
    truth_l = [np.array([7]), np.array([], np.int64), np.array([8, 8])]
    for k, (p, q) in enumerate(zip(truth_p, truth_l, strict=True)):
        scores.point_truth.append(p)
        scores.line_truth.append(q)
        scores.internal_poses.append(k)
    # keyframe 1's point labels have the wrong length: they count as unassociated
    backend = _Internal(
        {
            0: (np.array([3, 4]), np.array([7])),
            1: (np.array([5, 5]), np.array([], np.int64)),
            2: (np.array([], np.int64), np.array([8, 9])),
        }
    )
    got = scores.report(None, backend)  # type: ignore[arg-type]
    labels = np.array([3, 4, -1, 7, 8, 9])
    truth = np.array([3, 4, 5, 7, 8, 8])
    from semslam.evaluation import association_scores

    precision, recall = association_scores(labels, truth)
    assert got["association_precision"] == precision and got["association_recall"] == recall
