"""The shared ONNX MLP builder of the training scripts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from perception.errors import PerceptionError
from perception.regions.onnx_mlp import write_mlp


def test_written_mlp_computes_the_numpy_forward_pass(tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    rng = np.random.default_rng(0)
    w1, b1 = rng.normal(size=(5, 7)), rng.normal(size=7)
    w2, b2 = rng.normal(size=(7, 3)), rng.normal(size=3)
    mean, std = rng.normal(size=5), rng.uniform(0.5, 2.0, 5)
    path = write_mlp(tmp_path / "m.onnx", [(w1, b1), (w2, b2)], "t", "doc", (mean, std))
    x = rng.normal(size=(50, 5)).astype(np.float32)
    got = ort.InferenceSession(str(path)).run(None, {"features": x})[0]
    z = (x - mean) / std
    want = np.maximum(z @ w1 + b1, 0) @ w2 + b2
    assert got.shape == (50, 3)
    assert np.allclose(got, want, atol=1e-4)
    assert not list(tmp_path.glob("*.tmp"))


def test_layers_that_do_not_chain_are_refused_naming_the_layer(tmp_path: Path) -> None:
    pytest.importorskip("onnx")
    w1, b1 = np.zeros((5, 7)), np.zeros(7)
    with pytest.raises(PerceptionError, match="layer 2 takes 6 inputs, layer 1 gives 7"):
        write_mlp(tmp_path / "m.onnx", [(w1, b1), (np.zeros((6, 3)), np.zeros(3))], "t", "d")
    with pytest.raises(PerceptionError, match="layer 1: weights"):
        write_mlp(tmp_path / "m.onnx", [(w1, np.zeros(4))], "t", "d")
    assert not (tmp_path / "m.onnx").exists()
