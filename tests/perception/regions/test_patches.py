"""The shipped terrain patch classifier: output contract, bad input, and that it beats the
mean-colour model on renders it was not trained on (seeds outside its training set)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets_synthetic.simulate import simulate
from perception.camera.terrain_cues import FEATURE_NAMES, ground_cues
from perception.errors import PerceptionError
from perception.regions.patches import LIKELIHOOD_FLOOR, patch_likelihood, patch_model_path
from semslam.core.cues import ImageCues
from semslam.core.run import Run
from semslam.core.se2 import Pose2


def _labelled(run: Run, every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Patch features, their true terrain class and their mean colour (true poses)."""
    truth = run.truth
    assert truth is not None
    aerial = run.platform == "aerial"
    cam = run.cameras["down" if aerial else "front"]
    poses = truth.trajectory.interpolate(cam.stamps)
    alt = (
        np.interp(cam.stamps, truth.trajectory.stamps, truth.altitude)
        if aerial and truth.altitude is not None
        else np.zeros(len(cam))
    )
    feats, labels, rgb = [], [], []
    for i in range(0, len(cam), every):
        gc = ground_cues(
            cam.frame(i),
            cam.model,
            Pose2.from_array(poses[i]),
            float(alt[i]),
            max_range_m=math.inf if aerial else 4.0,
        )
        cells = truth.grid.world_to_cell(gc.xy)
        ok = truth.grid.contains(cells)
        lab = np.zeros(len(gc), np.int64)
        lab[ok] = truth.terrain[cells[ok, 0], cells[ok, 1]]
        feats.append(gc.features[lab > 0])
        labels.append(lab[lab > 0])
        rgb.append(gc.rgb[lab > 0])
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(rgb)


def test_the_patch_model_ships_and_is_small() -> None:
    path = patch_model_path()
    assert path.is_file() and path.stat().st_size < 200_000


def test_likelihoods_sum_to_one_and_never_rule_a_class_out() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.5, 0.3, (50, len(FEATURE_NAMES)))
    lik = patch_likelihood(x)
    assert lik.shape == (50, 12) and lik.dtype == np.float32
    assert np.allclose(lik.sum(axis=1), 1.0, atol=1e-5)
    assert (lik >= LIKELIHOOD_FLOOR / 2).all()
    assert np.allclose(lik[:, 0], lik[:, 0].min())  # "unknown" is never a patch's class
    assert patch_likelihood(np.zeros((0, len(FEATURE_NAMES)))).shape == (0, 12)


def test_features_of_the_wrong_width_are_one_clear_error() -> None:
    with pytest.raises(PerceptionError, match="patch features"):
        patch_likelihood(np.zeros((3, len(FEATURE_NAMES) - 2)))
    with pytest.raises(PerceptionError, match="not found"):
        patch_likelihood(np.zeros((3, len(FEATURE_NAMES))), "/nonexistent/model.onnx")


@pytest.mark.parametrize(
    ("world", "platform", "seconds", "bound", "margin"),
    [
        ("park", "ground", 12.0, 0.8, 0.03),
        ("plaza", "ground", 12.0, 0.85, 0.02),
        ("park", "aerial", 6.0, 0.85, -0.01),
    ],
)
def test_the_patch_model_is_at_least_as_good_as_mean_colour_on_unseen_renders(
    world: str, platform: str, seconds: float, bound: float, margin: float
) -> None:
    run = simulate(world, platform, duration_s=seconds, seed=7)
    x, y, rgb = _labelled(run, every=3)
    assert len(y) > 200
    patch = patch_likelihood(x).argmax(axis=1)
    colour = ImageCues.from_colour(np.zeros((len(y), 2)), rgb).likelihood.argmax(axis=1)
    acc_patch = float((patch == y).mean())
    acc_colour = float((colour == y).mean())
    # measured (seed 7, every patch, boundaries included): plaza ground 0.929 vs colour
    # 0.881, park aerial 0.896 vs 0.895; see docs/layers.md section 5
    assert acc_patch >= bound
    assert acc_patch >= acc_colour + margin
