"""Train the learned cell classifier on synthetic cue samples and export it to ONNX.

    .venv/bin/python scripts/train_classifier.py [--out perception/regions/models/cell_mlp.onnx]
                                                 [--samples 300000] [--epochs 12] [--seed 0]

Samples are i.i.d. synthetic cells: a true terrain class, obstacle distance and height,
then the cues a robot would have of it (noisy fused class posteriors or none, lidar
P(occupied), a noisy clearance, known or unknown heights). Targets follow the truth
semantics of the simulator (ground: allowed terrain and clearance > 0.3 m; aerial: not
inside an obstacle taller than 10 m), abstaining (``unknown``) where the cues carry no
information (unobserved cells; no terrain evidence for the ground robot). A one-hidden-
layer MLP is trained with numpy (Adam, softmax cross-entropy on the three heads) and
written with the ``onnx`` helper API: ``features -> MatMul/Add/Relu/MatMul/Add -> logits``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception.regions.learned import (  # noqa: E402
    MODEL_NAME,
    N_FEATURES,
    N_OUTPUTS,
    feature_matrix,
)
from perception.regions.onnx_mlp import write_mlp  # noqa: E402
from semslam.core.classes import class_code  # noqa: E402
from semslam.core.cues import (  # noqa: E402
    DISTANCE_TO_OBSTACLE,
    N_CLASSES,
    OBSERVED,
    OBSTACLE_HEIGHT,
    P_OCCUPIED,
    SLOPE,
    STEP,
    TERRAIN_EVIDENCE,
)

GROUND_OK = [class_code(c) for c in ("floor", "pavement", "road", "grass", "gravel", "sand")]
BUILDING, OBSTACLE = class_code("building"), class_code("obstacle")
HIDDEN = 64


def synthesize(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(features (n, F), targets (n, 3))``: terrain code, ground and aerial nav (0..2)."""
    t = rng.integers(1, N_CLASSES, n)
    inside = (t == BUILDING) | (t == OBSTACLE)
    # clearance: many cells near obstacles, some with none in range
    d = np.where(rng.random(n) < 0.6, rng.uniform(0, 0.8, n), rng.uniform(0, 4.0, n))
    d = np.where(rng.random(n) < 0.05, np.inf, d)
    d = np.where(inside, 0.0, d)
    h_true = np.where(
        t == BUILDING, rng.uniform(3, 30, n), np.where(t == OBSTACLE, rng.uniform(0.3, 4, n), 0.0)
    )
    # tree canopies overhang free ground: a height over cells that are not obstacles
    canopy = ~inside & (rng.random(n) < 0.12)
    h_true = np.where(canopy, rng.uniform(4, 18, n), h_true)
    observed = rng.random(n) < 0.95
    lidar = observed & (rng.random(n) < 0.85)
    evidence = observed & (rng.random(n) < 0.8)
    exact = rng.random(n) < 0.2  # ground-truth-like cues
    # fused class posteriors: k noisy likelihood draws summed in log space
    k = 5
    correct = rng.uniform(0.35, 0.8, (n, 1, 1))
    lik = rng.dirichlet(np.ones(N_CLASSES - 1), size=(n, k)) * (1 - correct)
    lik = np.concatenate([np.zeros((n, k, 1)), lik], 2)
    lik[np.arange(n), :, t] += correct[:, :, 0]
    logp = np.log(lik + 1e-6).sum(axis=1)
    logp -= logp.max(axis=1, keepdims=True)
    post = np.exp(logp)
    post /= post.sum(axis=1, keepdims=True)
    onehot = np.eye(N_CLASSES)[t]
    post = np.where(exact[:, None], onehot, post)
    post = np.where(evidence[:, None], post, 1.0 / N_CLASSES).astype(np.float32)
    ev = np.where(evidence, np.where(exact, 1000.0, rng.uniform(0.5, 60, n)), 0.0)
    p_occ = np.where(inside | (d < 0.05), rng.uniform(0.62, 0.98, n), rng.uniform(0.02, 0.45, n))
    p_occ = np.where(exact, np.where(inside | (d <= 0), 1.0, 0.0), p_occ)
    p_occ = np.where(lidar | exact, p_occ, 0.5)
    d_cue = np.where(exact, d, np.maximum(d + rng.normal(0, 0.03, n) - 0.05, 0.0))
    d_cue = np.where(inside, 0.0, d_cue)
    h_known = exact | (rng.random(n) < 0.5)
    h_cue = np.where(
        inside | canopy,
        np.where(h_known, h_true, np.nan),
        np.where(rng.random(n) < 0.9, 0.0, np.nan),
    )
    scalars = {
        P_OCCUPIED: p_occ.astype(np.float32),
        OBSERVED: observed.astype(np.float32),
        DISTANCE_TO_OBSTACLE: d_cue.astype(np.float32),
        OBSTACLE_HEIGHT: h_cue.astype(np.float32),
        STEP: np.full(n, np.nan, np.float32),
        SLOPE: np.full(n, np.nan, np.float32),
        TERRAIN_EVIDENCE: ev.astype(np.float32),
    }
    x = feature_matrix(post.T.copy(), scalars)
    occupied_cue = p_occ >= 0.6
    terrain = np.where(evidence, t, np.where(occupied_cue & lidar, OBSTACLE, 0))
    ground = np.where(
        occupied_cue | (d <= 0.3), 1, np.where(~evidence, 0, np.where(np.isin(t, GROUND_OK), 2, 1))
    )
    aerial = np.where(h_true > 10.0, 1, 2)
    y = np.stack([terrain, ground, aerial], 1)
    y[~observed] = [0, 0, 0]
    return x, y.astype(np.int64)


def _softmax_ce(z: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    p = e / e.sum(axis=1, keepdims=True)
    loss = -np.log(p[np.arange(len(y)), y] + 1e-12).mean()
    g = p
    g[np.arange(len(y)), y] -= 1
    return float(loss), g / len(y)


def _heads(out: np.ndarray) -> list[slice]:
    return [
        slice(0, N_CLASSES),
        slice(N_CLASSES, N_CLASSES + 3),
        slice(N_CLASSES + 3, N_CLASSES + 6),
    ]


def train(
    x: np.ndarray, y: np.ndarray, epochs: int, rng: np.random.Generator, batch: int = 2048
) -> dict[str, np.ndarray]:
    w1 = rng.normal(0, np.sqrt(2 / N_FEATURES), (N_FEATURES, HIDDEN))
    b1 = np.zeros(HIDDEN)
    w2 = rng.normal(0, np.sqrt(1 / HIDDEN), (HIDDEN, N_OUTPUTS))
    b2 = np.zeros(N_OUTPUTS)
    params = {"w1": w1, "b1": b1, "w2": w2, "b2": b2}
    m = {k: np.zeros_like(v) for k, v in params.items()}
    v = {k: np.zeros_like(p) for k, p in params.items()}
    lr, beta1, beta2, step = 3e-3, 0.9, 0.999, 0
    heads = _heads(y)
    for epoch in range(epochs):
        order = rng.permutation(len(x))
        total = 0.0
        for s in range(0, len(x), batch):
            idx = order[s : s + batch]
            xb, yb = x[idx].astype(np.float64), y[idx]
            h = xb @ params["w1"] + params["b1"]
            a = np.maximum(h, 0)
            out = a @ params["w2"] + params["b2"]
            gout = np.zeros_like(out)
            for j, hs in enumerate(heads):
                loss, g = _softmax_ce(out[:, hs], yb[:, j])
                total += loss * len(idx)
                gout[:, hs] = g
            grads = {
                "w2": a.T @ gout,
                "b2": gout.sum(0),
            }
            ga = gout @ params["w2"].T
            gh = ga * (h > 0)
            grads["w1"] = xb.T @ gh
            grads["b1"] = gh.sum(0)
            step += 1
            for k in params:
                m[k] = beta1 * m[k] + (1 - beta1) * grads[k]
                v[k] = beta2 * v[k] + (1 - beta2) * grads[k] ** 2
                mh = m[k] / (1 - beta1**step)
                vh = v[k] / (1 - beta2**step)
                params[k] -= lr * mh / (np.sqrt(vh) + 1e-8)
        if epoch == epochs // 2:
            lr *= 0.3
        print(json.dumps({"epoch": epoch, "loss": round(total / len(x), 5)}), flush=True)
    return params


def predict(params: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    a = np.maximum(x @ params["w1"] + params["b1"], 0)
    out = a @ params["w2"] + params["b2"]
    return np.stack([out[:, hs].argmax(1) for hs in _heads(out)], 1)


def export(params: dict[str, np.ndarray], path: Path) -> None:
    write_mlp(
        path,
        [(params["w1"], params["b1"]), (params["w2"], params["b2"])],
        "semslam_cell_mlp",
        "semslam cell classifier: 12 terrain logits, then (unknown, no, yes) for ground and aerial",
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--out", type=Path, default=ROOT / "perception" / "regions" / "models" / MODEL_NAME
    )
    ap.add_argument("--samples", type=int, default=300_000)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    x, y = synthesize(args.samples, rng)
    params = train(x, y, args.epochs, rng)
    xt, yt = synthesize(100_000, np.random.default_rng(args.seed + 1))
    pred = predict(params, xt.astype(np.float64))
    acc: dict[str, Any] = {
        name: round(float((pred[:, j] == yt[:, j]).mean()), 4)
        for j, name in enumerate(("terrain", "ground", "aerial"))
    }
    print(json.dumps({"held_out_accuracy": acc}))
    export(params, args.out)
    print(json.dumps({"written": str(args.out)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
