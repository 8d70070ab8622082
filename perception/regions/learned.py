"""The learned alternative to the rules: a small MLP over the same cues, run with ONNX.

The model (trained by ``scripts/train_classifier.py`` on synthetic cue samples and shipped
as ``perception/regions/models/cell_mlp.onnx``) maps the per-cell feature vector of
:func:`features` to 18 logits: 12 terrain classes, then ``(unknown, no, yes)`` for the
ground platform and for the aerial platform. This is the only module that imports
``onnxruntime``, and only when a model is run.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.errors import PerceptionError
from semslam.core.cues import (
    DISTANCE_TO_OBSTACLE,
    N_CLASSES,
    OBSERVED,
    OBSTACLE_HEIGHT,
    P_OCCUPIED,
    SLOPE,
    STEP,
    TERRAIN_EVIDENCE,
    CellCues,
    Classification,
)
from semslam.core.labelled_map import NAV_UNKNOWN

MODEL_NAME = "cell_mlp.onnx"
#: platforms the shipped model decides, in logit order after the terrain classes
MODEL_PLATFORMS: tuple[str, ...] = ("ground", "aerial")
N_FEATURES = N_CLASSES + 12
N_OUTPUTS = N_CLASSES + 3 * len(MODEL_PLATFORMS)
_CHUNK = 1 << 20


def feature_matrix(
    probs: NDArray[np.float32], scalars: dict[str, NDArray[np.float32]]
) -> NDArray[np.float32]:
    """``(N, N_FEATURES)`` features from flat ``(C, N)`` class probabilities and flat
    scalar cues (the layout the model was trained on)."""
    d = scalars[DISTANCE_TO_OBSTACLE]
    d = np.where(np.isfinite(d), np.minimum(d, 3.0), 3.0)
    h = scalars[OBSTACLE_HEIGHT]
    ev = scalars[TERRAIN_EVIDENCE]
    st = scalars[STEP]
    sl = scalars[SLOPE]
    cols = [
        *probs,
        scalars[P_OCCUPIED],
        scalars[OBSERVED],
        d,
        np.clip((d - 0.3) * 10.0, -3.0, 3.0),
        np.isnan(h).astype(np.float32),
        np.clip(np.nan_to_num(h, nan=0.0), 0.0, 50.0) / 10.0,
        (ev > 0).astype(np.float32),
        np.log1p(np.maximum(ev, 0.0)) / 5.0,
        np.isnan(st).astype(np.float32),
        np.clip(np.nan_to_num(st, nan=0.0), 0.0, 1.0) * 5.0,
        np.isnan(sl).astype(np.float32),
        np.clip(np.nan_to_num(sl, nan=0.0), 0.0, 1.5),
    ]
    return np.stack(cols, axis=1).astype(np.float32)


def features(cues: CellCues) -> NDArray[np.float32]:
    """Per-cell features of ``cues``, rows in flat (row-major) cell order."""
    n = cues.grid.rows * cues.grid.cols
    probs = cues.terrain_probability.reshape(N_CLASSES, n)
    return feature_matrix(probs, {k: v.reshape(-1) for k, v in cues.scalars.items()})


def model_path() -> Path:
    """The shipped model file."""
    return Path(str(resources.files("perception.regions").joinpath("models", MODEL_NAME)))


def onnx_session(model: str | Path | None) -> Any:
    """A one-thread CPU ``onnxruntime`` session of ``model`` (default: the shipped cell
    model); a missing or unreadable file is a ``PerceptionError``."""
    try:
        import onnxruntime as ort
    except ImportError as err:  # pragma: no cover - onnxruntime is a dependency
        raise PerceptionError("the onnx classifier needs onnxruntime") from err
    path = Path(model) if model else model_path()
    if not path.is_file():
        raise PerceptionError(f"{path}: ONNX model not found")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own untyped errors
        raise PerceptionError(f"{path}: cannot load ONNX model ({err})") from err


def classify_onnx(cues: CellCues, model: str | Path | None = None) -> Classification:
    """Classify every cell with the ONNX model (shipped one by default). Unobserved cells
    get ``unknown`` terrain and navigability; every decided cell names rule ``onnx``."""
    sess = onnx_session(model)
    inp = sess.get_inputs()[0].name
    grid = cues.grid
    n = grid.rows * grid.cols
    probs = cues.terrain_probability.reshape(N_CLASSES, n)
    flat = {k: v.reshape(-1) for k, v in cues.scalars.items()}
    terrain = np.zeros(n, np.uint8)
    tconf = np.zeros(n, np.float32)
    nav = {p: np.full(n, NAV_UNKNOWN, np.int8) for p in MODEL_PLATFORMS}
    nconf = {p: np.zeros(n, np.float32) for p in MODEL_PLATFORMS}
    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        x = feature_matrix(probs[:, s:e], {k: v[s:e] for k, v in flat.items()})
        logits = sess.run(None, {inp: x})[0]
        if logits.shape[1] != N_OUTPUTS:
            raise PerceptionError(
                f"ONNX model gives {logits.shape[1]} outputs, expected {N_OUTPUTS}"
            )
        parts = [logits[:, :N_CLASSES]] + [
            logits[:, N_CLASSES + 3 * i : N_CLASSES + 3 * i + 3]
            for i in range(len(MODEL_PLATFORMS))
        ]
        sm = []
        for part in parts:
            z = np.exp(part - part.max(axis=1, keepdims=True))
            sm.append(z / z.sum(axis=1, keepdims=True))
        terrain[s:e] = sm[0].argmax(axis=1)
        tconf[s:e] = sm[0].max(axis=1)
        for i, p in enumerate(MODEL_PLATFORMS):
            nav[p][s:e] = sm[i + 1].argmax(axis=1) + NAV_UNKNOWN
            nconf[p][s:e] = sm[i + 1].max(axis=1)
    seen = flat[OBSERVED] > 0.5
    terrain[~seen] = 0
    tconf[~seen] = 0
    for p in MODEL_PLATFORMS:
        nav[p][~seen] = NAV_UNKNOWN
        nconf[p][~seen] = 0
    dec = np.where(seen, 0, -1).astype(np.int16)
    shape = grid.shape
    return Classification(
        grid=grid,
        terrain=terrain.reshape(shape),
        terrain_confidence=tconf.reshape(shape),
        navigable={p: v.reshape(shape) for p, v in nav.items()},
        navigable_confidence={p: v.reshape(shape) for p, v in nconf.items()},
        rules=("onnx",),
        decided_by={o: dec.reshape(shape) for o in ("terrain", *MODEL_PLATFORMS)},
        rule=dec.reshape(shape),
        rule_names=(f"onnx:{Path(model).name if model else MODEL_NAME}",),
    )
