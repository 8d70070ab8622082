"""The shipped ONNX classifier: loads, runs on the same cues, is selectable."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.layers import assemble_layers, cues_from_truth, navigable_accuracy, terrain_miou
from perception.errors import PerceptionError
from perception.regions import RulesError, classify_onnx, model_path, run_classifier
from semslam.core.labelled_map import NAV_UNKNOWN
from tests.mapping.layers import toyworld as tw


def test_the_model_ships_inside_the_package() -> None:
    p = model_path()
    assert p.is_file() and p.parent.name == "models" and p.stat().st_size < 100_000


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_onnx_classifier_is_accurate_on_truth_cues(seed: int) -> None:
    w = tw.make_world(seed)
    cues = cues_from_truth(w.grid, w.terrain, w.distance, w.height)
    c = classify_onnx(cues)
    layers = assemble_layers(cues, c)
    acc = navigable_accuracy(layers, w.grid, w.truth_nav)
    assert acc["ground"] >= 0.99 and acc["aerial"] >= 0.99
    assert terrain_miou(layers, w.grid, w.terrain) >= 0.97
    assert layers.rule_names == ("onnx:cell_mlp.onnx",)


def test_unobserved_cells_stay_unknown_under_the_onnx_classifier() -> None:
    w = tw.make_world(0)
    cues = cues_from_truth(w.grid, w.terrain, w.distance, w.height)
    scalars = dict(cues.scalars)
    obs = np.array(scalars["observed"])
    obs[:10] = 0
    scalars["observed"] = obs
    c = classify_onnx(type(cues)(cues.grid, cues.terrain_probability, scalars))
    assert (c.navigable["ground"][:10] == NAV_UNKNOWN).all() and (c.terrain[:10] == 0).all()
    assert (c.rule[:10] == -1).all() and (c.rule[10:] == 0).all()


def test_the_classifier_is_selected_by_name_and_bad_names_or_files_fail() -> None:
    w = tw.make_world(1)
    cues = cues_from_truth(w.grid, w.terrain, w.distance, w.height)
    assert run_classifier(cues, "onnx").rule_names[0].startswith("onnx")
    assert "ground_clear" in run_classifier(cues, "rules").rules
    with pytest.raises(RulesError, match="classifier"):
        run_classifier(cues, "svm")
    with pytest.raises(PerceptionError, match="not found"):
        classify_onnx(cues, "/nonexistent/model.onnx")
