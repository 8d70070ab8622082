"""Train the terrain patch classifier on simulator renders and export it to ONNX.

    .venv/bin/python scripts/train_terrain_patches.py collect [--data PATH] [--quick]
                                        [--targeted] [--ground] [--repeats 2] [--worlds W,..]
    .venv/bin/python scripts/train_terrain_patches.py train [--data PATH] [--out PATH]
                                        [--epochs 60] [--seed 0] [--no-holdout]

``collect`` simulates ground and aerial runs (seeds 100+, disjoint from the evaluation
seeds 0-4) in every named world and two procedural ones, computes the patch features of
``perception.camera.terrain_cues.ground_cues`` on every few frames at the TRUE pose, and
labels each patch with the simulator's terrain raster at its centre. A patch is kept only
when the raster agrees at its centre and four points half a footprint around it (no
class boundary inside), and, for the ground camera, when no wall, cylinder or building
stands between the camera and the patch (those pixels show the obstacle, not the
ground). Samples go to an ``.npz`` (features, labels, run index, distance).
``collect --ground`` keeps the ground route runs only and every patch whose centre lies
on a ground class (floor .. stairs), class boundaries and occluded ground included: the
patches the ground pipeline's cues are made of (with ``--targeted``: the forward views
only, unfiltered alike). ``--repeats`` route runs per world (seeds 100..), ``--worlds``
only some worlds (``train`` takes several ``--data`` files).

``train`` fits a class-balanced MLP ``F -> 48 -> 48 -> 12`` (ReLU, Adam, softmax
cross-entropy) with numpy, holding out the runs of one seed per world for the figures,
with a brightness augmentation (colour and contrast features scaled together by
U(0.85, 1.15): the renders' shading may change), adds the route samples' class
frequencies to the output bias as a softened prior (power 0.5), and writes
``perception/regions/models/terrain_patch_mlp.onnx`` (standardisation inside the graph:
Sub/Div/MatMul/Add/Relu/MatMul/Add/Relu/MatMul/Add, opset 13). It prints JSON with the
held-out accuracy per platform and per class.
"""

from __future__ import annotations

import os

# one BLAS thread: small matrices, a shared machine (threads only contend)
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception.camera.terrain_cues import FEATURE_NAMES  # noqa: E402
from perception.regions.onnx_mlp import write_mlp  # noqa: E402
from semslam.core.classes import TERRAIN_CLASSES  # noqa: E402

N_CLASSES = len(TERRAIN_CLASSES)
#: the first non-ground class (building, obstacle): a patch centred on one shows a wall
BUILDING = next(c.code for c in TERRAIN_CLASSES if c.name == "building")
HIDDEN = 48
#: power of the route class frequencies added back as a prior (0: balanced output)
PRIOR_STRENGTH = 0.5
#: classes with fewer training patches are weighted as if they had this many
MIN_CLASS = 1000
DEFAULT_DATA = ROOT / "build" / "terrain_patches.npz"
DEFAULT_OUT = ROOT / "perception" / "regions" / "models" / "terrain_patch_mlp.onnx"
#: features that scale with the image brightness (the augmentation multiplies them)
BRIGHTNESS_FEATURES = (
    "value",
    "red",
    "green",
    "blue",
    "grey_std",
    "gradient",
    "laplacian",
    "coarse_std",
)
#: (world, platform, seconds) simulated for training; seeds 100.. per repeat
RUNS: tuple[tuple[str, str, float], ...] = (
    ("office", "ground", 120.0),
    ("park", "ground", 120.0),
    ("campus", "ground", 120.0),
    ("plaza", "ground", 120.0),
    ("procedural-7-60-0.6", "ground", 90.0),
    ("procedural-8-60-0.8", "ground", 90.0),
    ("park", "aerial", 60.0),
    ("campus", "aerial", 60.0),
    ("plaza", "aerial", 45.0),
    ("procedural-7-60-0.6", "aerial", 45.0),
)
#: worlds of the targeted views, and views per terrain class and world
TARGET_WORLDS: tuple[str, ...] = ("office", "park", "campus", "plaza", "procedural-7-60-0.6")
TARGET_PER_CLASS = 10
#: at most this many patches per run (a downward frame gives ~1000: keep the mix even)
MAX_PER_RUN = 25_000


def collect_run(
    world: str, platform: str, seconds: float, seed: int, every: int, pure: bool = True
) -> dict:
    """Labelled patch features of one simulated run (see the module docstring); with
    ``pure=False`` every patch whose centre lies on a ground class is kept (no purity or
    occlusion filter: the patches the ground camera's cues are made of)."""
    from datasets_synthetic.navigability import obstacle_near_mask
    from datasets_synthetic.simulate import simulate
    from datasets_synthetic.worlds import load_world
    from mapping.layers.evidence import visible
    from perception.camera.terrain_cues import ground_cues
    from semslam.core.se2 import Pose2

    run = simulate(world, platform, duration_s=seconds, seed=seed)
    truth = run.truth
    assert truth is not None
    w = load_world(world)
    name = "front" if platform == "ground" else "down"
    cam = run.cameras[name]
    poses = truth.trajectory.interpolate(cam.stamps)
    if platform == "aerial":
        assert truth.altitude is not None
        alt = np.interp(cam.stamps, truth.trajectory.stamps, truth.altitude)
    else:
        alt = np.zeros(len(cam))
    grid = truth.grid
    blocked = obstacle_near_mask(w, grid, 0.05)
    feats, labels, dists = [], [], []
    for i in range(0, len(cam), every):
        pose = Pose2.from_array(poses[i])
        gc = ground_cues(
            cam.frame(i),
            cam.model,
            pose,
            float(alt[i]),
            max_range_m=8.0 if platform == "ground" else math.inf,
        )
        if len(gc) == 0:
            continue
        xy = gc.xy
        fp = 10 ** gc.feature("log_footprint") * 8.0  # half a 16-px patch
        lab = _label(truth.terrain, grid, xy)
        ok = lab > 0
        if not pure:
            ok &= lab < BUILDING
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)) if pure else ():
            ok &= _label(truth.terrain, grid, xy + np.column_stack([dx * fp, dy * fp])) == lab
        if platform == "ground" and pure:
            origin = np.repeat(poses[i][None, :2], len(gc), axis=0)
            ok &= visible(grid, blocked, origin, xy)
            ok &= ~_lookup(blocked, grid, xy)
        d = np.hypot(*(xy - poses[i][:2]).T)
        feats.append(gc.features[ok])
        labels.append(lab[ok])
        dists.append(d[ok])
    return {
        "features": np.concatenate(feats) if feats else np.zeros((0, len(FEATURE_NAMES))),
        "labels": np.concatenate(labels) if labels else np.zeros(0, np.int64),
        "distance": np.concatenate(dists) if dists else np.zeros(0),
    }


def collect_targeted(world: str, per_class: int, seed: int, pure: bool = True) -> dict:
    """Labelled patches from frames rendered at poses chosen near every terrain class of
    ``world`` (a route rarely passes water, steep banks, sand or stairs): downward views
    centred on a random cell of the class at 10-40 m, and forward views from a random
    ground-navigable cell 1-5 m from one, facing it. ``pure=False``: the forward views
    only, every patch centred on a ground class kept (as in ``collect_run``)."""
    from datasets_synthetic.aerial import DownRenderer, down_camera_model
    from datasets_synthetic.camera import ForwardRenderer, forward_camera_model
    from datasets_synthetic.config import SimulationConfig
    from datasets_synthetic.navigability import ground_navigable, obstacle_near_mask
    from datasets_synthetic.worlds import load_world
    from mapping.layers.evidence import visible
    from perception.camera.terrain_cues import ground_cues
    from semslam.core.se2 import Pose2

    rng = np.random.default_rng(seed)
    w = load_world(world)
    grid = w.grid
    cfg = SimulationConfig()
    down, fwd = down_camera_model(cfg), forward_camera_model(cfg)
    rd, rf = DownRenderer(w, down), ForwardRenderer(w, fwd)
    nav = ground_navigable(w, grid).astype(bool)
    blocked = obstacle_near_mask(w, grid, 0.05)
    nav_rc = np.argwhere(nav)
    feats, labels, dists, kinds = [], [], [], []
    for code in np.unique(w.terrain):
        cells = np.argwhere(w.terrain == code)
        if code == 0 or len(cells) == 0:
            continue
        for _ in range(per_class):
            r, c = cells[rng.integers(len(cells))]
            target = np.array(
                [
                    grid.origin_x + (c + 0.5) * grid.resolution,
                    grid.origin_y + (r + 0.5) * grid.resolution,
                ]
            )
            for kind in ("aerial", "ground") if pure else ("ground",):
                if kind == "aerial":
                    alt = float(rng.uniform(cfg.aerial_altitude_min, cfg.aerial_altitude_max))
                    pose = np.array([*target, rng.uniform(-np.pi, np.pi)])
                    img = rd.render(np.array([*pose, alt]))
                    gc = ground_cues_frame(img, down, pose, alt, ground_cues, math.inf)
                else:
                    near = nav_rc[
                        np.hypot(nav_rc[:, 0] - r, nav_rc[:, 1] - c) * grid.resolution
                        < rng.uniform(1.0, 5.0)
                    ]
                    if len(near) == 0:
                        continue
                    rr, cc = near[rng.integers(len(near))]
                    xy = np.array(
                        [
                            grid.origin_x + (cc + 0.5) * grid.resolution,
                            grid.origin_y + (rr + 0.5) * grid.resolution,
                        ]
                    )
                    d = target - xy
                    th = math.atan2(d[1], d[0]) + rng.normal(0, 0.3)
                    pose = np.array([*xy, th])
                    img = rf.render(pose)
                    gc = ground_cues_frame(img, fwd, pose, 0.0, ground_cues, 8.0)
                if len(gc) == 0:
                    continue
                if pure:
                    lab, ok = _pure_labels(w.terrain, grid, gc)
                else:
                    lab = _label(w.terrain, grid, gc.xy)
                    ok = (lab > 0) & (lab < BUILDING)
                if kind == "ground" and pure:
                    origin = np.repeat(pose[None, :2], len(gc), axis=0)
                    ok &= visible(grid, blocked, origin, gc.xy) & ~_lookup(blocked, grid, gc.xy)
                feats.append(gc.features[ok])
                labels.append(lab[ok])
                dists.append(np.hypot(*(gc.xy[ok] - pose[:2]).T))
                kinds.append(np.full(int(ok.sum()), kind == "aerial"))
    del Pose2
    return {
        "features": np.concatenate(feats),
        "labels": np.concatenate(labels),
        "distance": np.concatenate(dists),
        "aerial": np.concatenate(kinds),
    }


def ground_cues_frame(img, model, pose, alt, fn, max_range):  # type: ignore[no-untyped-def]
    from semslam.core.records import CameraFrame
    from semslam.core.se2 import Pose2

    return fn(CameraFrame(0, img), model, Pose2.from_array(pose), alt, max_range_m=max_range)


def _pure_labels(terrain, grid, gc):  # type: ignore[no-untyped-def]
    xy = gc.xy
    fp = 10 ** gc.feature("log_footprint") * 8.0
    lab = _label(terrain, grid, xy)
    ok = lab > 0
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        ok &= _label(terrain, grid, xy + np.column_stack([dx * fp, dy * fp])) == lab
    return lab, ok


def _lookup(raster: np.ndarray, grid, xy: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    cells = grid.world_to_cell(xy)
    inside = grid.contains(cells)
    out = np.zeros(xy.shape[0], raster.dtype)
    out[inside] = raster[cells[inside, 0], cells[inside, 1]]
    return out


def _label(terrain: np.ndarray, grid, xy: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    return _lookup(terrain, grid, xy).astype(np.int64)


def collect(
    path: Path,
    quick: bool,
    targeted: bool,
    ground: bool = False,
    worlds: set[str] | None = None,
    repeats: int = 2,
) -> None:
    repeats = 1 if quick else repeats
    parts: dict[str, list[np.ndarray]] = {"features": [], "labels": [], "distance": [], "run": []}
    meta: list[dict[str, object]] = []
    if targeted:
        for k, world in enumerate(TARGET_WORLDS):
            if worlds and world not in worlds:
                continue
            d = collect_targeted(world, 3 if quick else TARGET_PER_CLASS, 200 + k, not ground)
            for aerial in (False, True):
                sel = d["aerial"] == aerial
                if not sel.any():
                    continue
                if aerial:
                    # a downward frame gives ~1000 patches, a forward one ~100: even them out
                    idx = np.flatnonzero(sel)
                    keep = np.random.default_rng(k).choice(
                        idx, min(len(idx), 4 * int((~sel).sum()) + 2000), False
                    )
                    sel = np.zeros_like(sel)
                    sel[keep] = True
                run_id = len(meta)
                platform = "aerial" if aerial else "ground"
                meta.append(
                    {
                        "world": world,
                        "platform": platform,
                        "seed": 200 + k,
                        "targeted": True,
                        "pure": not ground,
                    }
                )
                for key in ("features", "labels", "distance"):
                    parts[key].append(d[key][sel])
                parts["run"].append(np.full(int(sel.sum()), run_id))
                counts = np.bincount(d["labels"][sel], minlength=N_CLASSES)
                print(
                    json.dumps(
                        {
                            "run": meta[-1],
                            "samples": int(sel.sum()),
                            "classes": {
                                TERRAIN_CLASSES[c].name: int(n) for c, n in enumerate(counts) if n
                            },
                        }
                    ),
                    flush=True,
                )
    for world, platform, seconds in RUNS if not targeted else ():
        if (ground and platform != "ground") or (worlds and world not in worlds):
            continue
        for k in range(repeats):
            seed = 100 + k
            dur = seconds / 3 if quick else seconds
            every = 2 if platform == "ground" else 1
            d = collect_run(world, platform, dur, seed, every, pure=not ground)
            if len(d["labels"]) > MAX_PER_RUN:
                keep = np.sort(
                    np.random.default_rng(seed).choice(len(d["labels"]), MAX_PER_RUN, False)
                )
                d = {key: val[keep] for key, val in d.items()}
            run_id = len(meta)
            meta.append(
                {
                    "world": world,
                    "platform": platform,
                    "seed": seed,
                    "seconds": dur,
                    "pure": not ground,
                }
            )
            for key in ("features", "labels", "distance"):
                parts[key].append(d[key])
            parts["run"].append(np.full(len(d["labels"]), run_id))
            counts = np.bincount(d["labels"], minlength=N_CLASSES)
            print(
                json.dumps(
                    {
                        "run": meta[-1],
                        "samples": len(d["labels"]),
                        "classes": {
                            TERRAIN_CLASSES[c].name: int(n) for c, n in enumerate(counts) if n
                        },
                    }
                ),
                flush=True,
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(
        tmp,
        features=np.concatenate(parts["features"]),
        labels=np.concatenate(parts["labels"]),
        distance=np.concatenate(parts["distance"]),
        run=np.concatenate(parts["run"]),
        meta=json.dumps(meta),
        feature_names=np.array(FEATURE_NAMES),
    )
    tmp.replace(path)


def _augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    idx = [FEATURE_NAMES.index(n) for n in BRIGHTNESS_FEATURES]
    s = rng.uniform(0.85, 1.15, (x.shape[0], 1))
    out = x.copy()
    out[:, idx] *= s
    return out


def _forward(params: dict[str, np.ndarray], x: np.ndarray) -> tuple[np.ndarray, ...]:
    z = (x - params["mean"]) / params["std"]
    a1 = np.maximum(z @ params["w1"] + params["b1"], 0)
    a2 = np.maximum(a1 @ params["w2"] + params["b2"], 0)
    return z, a1, a2, a2 @ params["w3"] + params["b3"]


def predict(params: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    return _forward(params, x)[-1]


def train(
    x: np.ndarray, y: np.ndarray, epochs: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    f = x.shape[1]
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), 1e-6)
    params = {
        "mean": mean,
        "std": std,
        "w1": rng.normal(0, math.sqrt(2 / f), (f, HIDDEN)),
        "b1": np.zeros(HIDDEN),
        "w2": rng.normal(0, math.sqrt(2 / HIDDEN), (HIDDEN, HIDDEN)),
        "b2": np.zeros(HIDDEN),
        "w3": rng.normal(0, math.sqrt(1 / HIDDEN), (HIDDEN, N_CLASSES)),
        "b3": np.zeros(N_CLASSES),
    }
    # class-balanced: each present class weighs the same in the loss, so the softmax
    # reads as a likelihood under a uniform prior (the layers fuse it over views)
    counts = np.bincount(y, minlength=N_CLASSES).astype(np.float64)
    # ... except that a class seen in a handful of patches weighs as if it had MIN_CLASS
    cw = np.where(counts > 0, 1.0 / np.maximum(counts, MIN_CLASS), 0.0)
    cw *= len(y) / float((cw[y]).sum())
    keys = ("w1", "b1", "w2", "b2", "w3", "b3")
    m = {k: np.zeros_like(params[k]) for k in keys}
    v = {k: np.zeros_like(params[k]) for k in keys}
    lr, b1, b2, wd = 2e-3, 0.9, 0.999, 1e-4
    batch = 512
    t = 0
    for epoch in range(epochs):
        order = rng.permutation(x.shape[0])
        if epoch == int(epochs * 0.7):
            lr *= 0.3
        print(f"epoch {epoch + 1}/{epochs}", file=sys.stderr, flush=True)
        for s in range(0, len(order), batch):
            idx = order[s : s + batch]
            xb = _augment(x[idx], rng)
            yb = y[idx]
            wb = cw[yb]
            z, a1, a2, logits = _forward(params, xb)
            p = np.exp(logits - logits.max(axis=1, keepdims=True))
            p /= p.sum(axis=1, keepdims=True)
            g = p.copy()
            g[np.arange(len(yb)), yb] -= 1
            g *= (wb / wb.sum())[:, None]
            grads = {"w3": a2.T @ g, "b3": g.sum(0)}
            da2 = (g @ params["w3"].T) * (a2 > 0)
            grads["w2"], grads["b2"] = a1.T @ da2, da2.sum(0)
            da1 = (da2 @ params["w2"].T) * (a1 > 0)
            grads["w1"], grads["b1"] = z.T @ da1, da1.sum(0)
            t += 1
            for k in keys:
                gk = grads[k] + (wd * params[k] if k.startswith("w") else 0)
                m[k] = b1 * m[k] + (1 - b1) * gk
                v[k] = b2 * v[k] + (1 - b2) * gk * gk
                mh = m[k] / (1 - b1**t)
                vh = v[k] / (1 - b2**t)
                params[k] -= lr * mh / (np.sqrt(vh) + 1e-8)
    return params


def export(params: dict[str, np.ndarray], path: Path, log_prior: np.ndarray) -> None:
    """Write the ONNX graph; ``log_prior`` (per class) is added to the output bias."""
    b3 = params["b3"] + PRIOR_STRENGTH * log_prior
    write_mlp(
        path,
        [(params["w1"], params["b1"]), (params["w2"], params["b2"]), (params["w3"], b3)],
        "semslam_terrain_patch_mlp",
        "semslam terrain patch classifier: features "
        + ",".join(FEATURE_NAMES)
        + f" -> {N_CLASSES} terrain logits (scripts/train_terrain_patches.py)",
        standardise=(params["mean"], params["std"]),
    )


def _report(
    params: dict[str, np.ndarray], x: np.ndarray, y: np.ndarray, label: str
) -> dict[str, object]:
    pred = predict(params, x).argmax(axis=1)
    per = {}
    for c in np.unique(y):
        sel = y == c
        per[TERRAIN_CLASSES[int(c)].name] = round(float((pred[sel] == c).mean()), 3)
    return {
        "set": label,
        "samples": len(y),
        "accuracy": round(float((pred == y).mean()), 4),
        "balanced_accuracy": round(float(np.mean(list(per.values()))), 4),
        "per_class": per,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=("collect", "train"))
    ap.add_argument(
        "--data",
        type=Path,
        action="append",
        help=f"samples file (collect: written; train: read, repeatable); default {DEFAULT_DATA}",
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="collect: one short run per world")
    ap.add_argument(
        "--targeted",
        action="store_true",
        help="collect: views rendered near every terrain class instead of the route runs",
    )
    ap.add_argument(
        "--ground",
        action="store_true",
        help="collect: the ground route runs only, every patch on a ground class kept"
        " (no purity or occlusion filter): data of the ground camera's model",
    )
    ap.add_argument("--worlds", help="collect: only these worlds (comma-separated)")
    ap.add_argument(
        "--repeats", type=int, default=2, help="collect: route runs per world (seeds 100..)"
    )
    ap.add_argument(
        "--no-holdout",
        action="store_true",
        help="train: fit once on every run, without the held-out figures (the same model)",
    )
    args = ap.parse_args(argv)
    paths = args.data or [DEFAULT_DATA]
    if args.step == "collect":
        worlds = set(args.worlds.split(",")) if args.worlds else None
        collect(paths[0], args.quick, args.targeted, args.ground, worlds, args.repeats)
        return 0
    xs, ys, runs = [], [], []
    meta: list[dict[str, object]] = []
    for path in paths:
        if not path.is_file():
            print(f"{path}: no training data (run the 'collect' step first)", file=sys.stderr)
            return 1
        d = np.load(path)
        names = tuple(str(n) for n in d["feature_names"])
        if names != FEATURE_NAMES:
            print(f"{path}: collected with other patch features; collect again", file=sys.stderr)
            return 1
        xs.append(d["features"])
        ys.append(d["labels"].astype(np.int64))
        runs.append(d["run"] + len(meta))
        meta += json.loads(str(d["meta"]))
    x, y, run = np.concatenate(xs), np.concatenate(ys), np.concatenate(runs)
    # hold out the last seed of every (world, platform): whole runs, not random patches
    last = {}
    for i, mrow in enumerate(meta):
        if not mrow.get("targeted"):
            last[(mrow["world"], mrow["platform"])] = i
    routes = sum(1 for mrow in meta if not mrow.get("targeted"))
    held = np.isin(run, list(last.values())) if routes > len(last) else np.zeros(len(y), bool)
    if args.no_holdout:
        held[:] = False
    rng = np.random.default_rng(args.seed)
    params = train(x[~held], y[~held], args.epochs, rng)
    out = [_report(params, x[~held], y[~held], "train")]
    if held.any():
        platform = np.array([meta[int(r)]["platform"] for r in run])
        for p in ("ground", "aerial"):
            sel = held & (platform == p)
            if sel.any():
                out.append(_report(params, x[sel], y[sel], f"held_out_{p}"))
        # the shipped model is refitted on every run once the figures are taken
        params = train(x, y, args.epochs, np.random.default_rng(args.seed))
    # the balanced softmax gives every class the same prior, and rare classes (water,
    # steep) then win too many patches of common ones: the route samples' class
    # frequencies, softened (power PRIOR_STRENGTH), go back in as a prior
    route = np.isin(run, [i for i, mrow in enumerate(meta) if not mrow.get("targeted")])
    counts = np.bincount(y[route], minlength=N_CLASSES).astype(np.float64)
    log_prior = np.log(np.maximum(counts, 1.0) / counts.sum())
    export(params, args.out, log_prior)
    for row in out:
        print(json.dumps(row), flush=True)
    print(json.dumps({"model": str(args.out), "bytes": args.out.stat().st_size}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
