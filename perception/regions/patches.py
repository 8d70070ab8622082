"""Terrain-class likelihoods of image patches: a small MLP over colour and texture statistics.

The model (trained by ``scripts/train_terrain_patches.py`` on simulator renders labelled
with the simulator's terrain raster, shipped as ``perception/regions/models/
terrain_patch_mlp.onnx``) maps the raw feature vector of
``perception.camera.terrain_cues.FEATURE_NAMES`` (its input normalisation is inside the
graph) to one logit per terrain class. Trained class-balanced, its softmax is used as a
likelihood (uniform class prior): the layers multiply it over views per cell.

The session is made once per model file; ``onnxruntime`` is imported (in
``perception.regions.learned``) only when a model is first run.
"""

from __future__ import annotations

import functools
import logging
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.errors import PerceptionError
from perception.regions.learned import onnx_session
from semslam.core.cues import N_CLASSES

log = logging.getLogger(__name__)

PATCH_MODEL_NAME = "terrain_patch_mlp.onnx"
#: every class keeps at least this likelihood: one patch never rules a class out
LIKELIHOOD_FLOOR = 1e-3


def patch_model_path() -> Path:
    """The shipped patch model."""
    return Path(str(resources.files("perception.regions").joinpath("models", PATCH_MODEL_NAME)))


@functools.lru_cache(maxsize=4)
def _cached_session(path: str) -> Any:
    return onnx_session(path)


def patch_likelihood(
    features: NDArray[np.floating], model: str | Path | None = None
) -> NDArray[np.float32]:
    """``(N, C)`` terrain-class likelihoods (rows sum to 1, class ``unknown`` at the
    floor) of ``(N, F)`` patch features; ``model`` defaults to the shipped one."""
    x = np.ascontiguousarray(features, np.float32)
    if x.ndim != 2:
        raise PerceptionError(f"patch features: expected (N, F), got shape {x.shape}")
    path = Path(model) if model else patch_model_path()
    sess = _cached_session(str(path))
    inp = sess.get_inputs()[0]
    want = inp.shape[1]
    if isinstance(want, int) and want != x.shape[1]:
        raise PerceptionError(
            f"{path.name}: the model takes {want} patch features, got {x.shape[1]}"
            " (retrain it with scripts/train_terrain_patches.py)"
        )
    if x.shape[0] == 0:
        return np.zeros((0, N_CLASSES), np.float32)
    logits = np.asarray(sess.run(None, {inp.name: x})[0], np.float64)
    if logits.shape != (x.shape[0], N_CLASSES):
        raise PerceptionError(
            f"{path.name}: gives outputs of shape {logits.shape}, expected (N, {N_CLASSES})"
        )
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    p = z / z.sum(axis=1, keepdims=True)
    p[:, 0] = 0.0
    p = p + LIKELIHOOD_FLOOR
    return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)


__all__ = ["PATCH_MODEL_NAME", "patch_likelihood", "patch_model_path"]
