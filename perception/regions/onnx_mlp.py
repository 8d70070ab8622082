"""Write a ReLU multi-layer perceptron as an ONNX graph: the one builder behind the shipped
models (``scripts/train_classifier.py`` -> ``cell_mlp.onnx``,
``scripts/train_terrain_patches.py`` -> ``terrain_patch_mlp.onnx``).

Graph: ``features (N, F)`` -> optional standardisation ``(x - mean) / std`` -> for each
layer ``MatMul`` + ``Add`` (``Relu`` between layers, none after the last) -> ``logits (N,
K)``; opset 13, IR version 8, float32 initialisers. ``onnx`` is a development dependency
(training only): it is imported when :func:`write_mlp` runs, never at inference.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from perception.errors import PerceptionError

OPSET = 13
IR_VERSION = 8


def write_mlp(
    path: Path,
    layers: Sequence[tuple[ArrayLike, ArrayLike]],
    name: str,
    doc: str,
    standardise: tuple[ArrayLike, ArrayLike] | None = None,
) -> Path:
    """Write the MLP with ``layers`` = ``[(w (F, H1), b (H1,)), (w (H1, H2), b), ...]`` to
    ``path`` (atomically: a temporary file, then a rename) after ``onnx.checker`` accepts
    it; returns ``path``. ``standardise = (mean (F,), std (F,))`` puts the feature
    standardisation inside the graph. Shapes that do not chain raise
    :class:`PerceptionError` naming the layer."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if not layers:
        raise PerceptionError("write_mlp: no layers")
    ws = [np.asarray(w, np.float32) for w, _ in layers]
    bs = [np.asarray(b, np.float32).reshape(-1) for _, b in layers]
    n_in = ws[0].shape[0]
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        if w.ndim != 2 or b.shape[0] != w.shape[1]:
            raise PerceptionError(
                f"write_mlp: layer {i + 1}: weights {w.shape} and bias {b.shape} do not match"
            )
        if i and w.shape[0] != ws[i - 1].shape[1]:
            raise PerceptionError(
                f"write_mlp: layer {i + 1} takes {w.shape[0]} inputs, "
                f"layer {i} gives {ws[i - 1].shape[1]}"
            )
    inits = []
    nodes = []
    x = "features"
    if standardise is not None:
        mean = np.asarray(standardise[0], np.float32).reshape(-1)
        std = np.asarray(standardise[1], np.float32).reshape(-1)
        if mean.shape[0] != n_in or std.shape[0] != n_in:
            raise PerceptionError(
                f"write_mlp: standardisation of {mean.shape[0]}/{std.shape[0]} features, "
                f"the first layer takes {n_in}"
            )
        inits += [
            numpy_helper.from_array(mean, name="mean"),
            numpy_helper.from_array(std, name="std"),
        ]
        nodes += [
            helper.make_node("Sub", [x, "mean"], ["centred"]),
            helper.make_node("Div", ["centred", "std"], ["z"]),
        ]
        x = "z"
    last = len(ws)
    for i, (w, b) in enumerate(zip(ws, bs, strict=True), start=1):
        inits += [
            numpy_helper.from_array(w, name=f"w{i}"),
            numpy_helper.from_array(b, name=f"b{i}"),
        ]
        out = "logits" if i == last else f"a{i}"
        nodes += [
            helper.make_node("MatMul", [x, f"w{i}"], [f"m{i}"]),
            helper.make_node("Add", [f"m{i}", f"b{i}"], [out if i == last else f"h{i}"]),
        ]
        if i != last:
            nodes.append(helper.make_node("Relu", [f"h{i}"], [out]))
        x = out
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", n_in])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", ws[-1].shape[1]])],
        initializer=inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="semslam"
    )
    model.ir_version = IR_VERSION
    model.doc_string = doc
    onnx.checker.check_model(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(model.SerializeToString())
    tmp.replace(path)
    return path


__all__ = ["write_mlp"]
