#!/usr/bin/env python
"""Camera front-end benchmark: prints one JSON object per line, never asserts timings.

Per 320x240 frame: semslam's ``detect`` + ``match`` (ratio test + mutual check) against a
bare ``cv2`` ``detectAndCompute`` + ``BFMatcher.knnMatch(k=2)`` with the same ORB settings,
measured in the same run on the same frames (median over repeats), single-threaded
(``cv2.setNumThreads(1)``). Also: VisualTracker per frame, relative pose, AerialOdometry per
640x480 frame, keyframe-database query, and the lidar loop closer's wide search (one
correlative branch and bound of a 30-keyframe park submap over another, by window size),
and the forward camera's ground-plane odometry (GroundOdometry) per 320x240 frame; per
pipeline keyframe: ``ground_cues`` (terrain statistics) and ``orb_lower_bound`` (what the
pipeline runs instead of ORB on keyframes it does not query the loop detector with)
against ``detect``.

    .venv/bin/python bench/bench_camera.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception.camera import (  # noqa: E402
    AerialOdometry,
    Features,
    GroundOdometry,
    KeyframeDatabase,
    VisualTracker,
    detect,
    estimate_relative_pose,
    ground_cues,
    match,
)
from perception.camera.orb import orb_lower_bound  # noqa: E402
from perception.config import CameraConfig, CorrelativeConfig  # noqa: E402
from perception.lidar.correlative import correlative_match  # noqa: E402
from semslam.core.records import CameraFrame  # noqa: E402
from semslam.core.se2 import Pose2  # noqa: E402
from tests.perception.camera.cameras import downward_camera, forward_camera  # noqa: E402
from tests.perception.camera.images import texture  # noqa: E402
from tests.perception.camera.scenes import ground, render, room  # noqa: E402


def emit(**kv: object) -> None:
    print(json.dumps(kv), flush=True)


def ground_frames(n: int) -> list[np.ndarray]:
    planes = room(np.random.default_rng(0))
    cam = forward_camera()
    poses = [Pose2(2.0 + 0.15 * i, 2.0 + 0.05 * i, 0.3 + 0.03 * i) for i in range(n)]
    return [cv2.cvtColor(render(planes, cam, p), cv2.COLOR_RGB2GRAY) for p in poses]


def euroc_frames(n: int) -> list[np.ndarray]:
    folder = ROOT.parent / "shared" / "data" / "euroc_v1_01_easy" / "cam0" / "data"
    out = []
    for path in sorted(folder.glob("*.png"))[:n]:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is not None:
            out.append(cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA))
    return out


def per_frame(
    fn: Callable[[list[np.ndarray]], None], frames: list[np.ndarray], repeats: int
) -> float:
    """Median over repeats of the mean per-frame CPU time (ms) of ``fn(frames)``.

    Process CPU time (single-threaded cv2) rather than wall time: on a shared machine the
    wall clock mostly measures the other processes.
    """
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn(frames)
        times.append((time.process_time() - t0) / len(frames) * 1e3)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    cfg = CameraConfig()
    orb = cv2.ORB.create(
        nfeatures=cfg.orb_features,
        scaleFactor=cfg.orb_scale,
        nlevels=cfg.orb_levels,
        fastThreshold=cfg.orb_fast_threshold,
    )
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def bare(frames: list[np.ndarray]) -> None:
        prev = None
        for img in frames:
            _kp, desc = orb.detectAndCompute(img, None)
            if prev is not None and desc is not None:
                bf.knnMatch(prev, desc, k=2)
            prev = desc

    def ours(frames: list[np.ndarray]) -> None:
        prev = None
        for img in frames:
            f = detect(img, cfg)
            if prev is not None:
                match(prev, f, cfg)
            prev = f

    sets = {"synthetic_room": ground_frames(20), "euroc_cam0_320x240": euroc_frames(20)}
    for name, frames in sets.items():
        if not frames:
            emit(bench="orb_detect_match", frames=name, skipped="no frames")
            continue
        bare(frames)
        ours(frames)  # warm up
        # interleave the two measurements so that machine load affects both alike; the
        # minimum over repeats is the least load-disturbed figure, the median the typical
        ref_ms, our_ms = [], []
        for _ in range(args.repeats):
            ref_ms.append(per_frame(bare, frames, 1))
            our_ms.append(per_frame(ours, frames, 1))
        r, o = float(np.median(ref_ms)), float(np.median(our_ms))
        r_min, o_min = float(np.min(ref_ms)), float(np.min(our_ms))
        n_feat = float(np.mean([len(detect(f, cfg)) for f in frames]))
        emit(
            bench="orb_detect_match",
            frames=name,
            size="320x240",
            features_per_frame=round(n_feat, 1),
            repeats=args.repeats,
            semslam_cpu_ms_per_frame_median=round(o, 3),
            bare_cv2_cpu_ms_per_frame_median=round(r, 3),
            ratio_median=round(o / r, 3),
            semslam_cpu_ms_per_frame_min=round(o_min, 3),
            bare_cv2_cpu_ms_per_frame_min=round(r_min, 3),
            ratio_min=round(o_min / r_min, 3),
            threads=1,
        )

    no_mutual = dataclasses.replace(cfg, mutual=False)
    frames = sets["synthetic_room"]

    def ours_no_mutual(frames: list[np.ndarray]) -> None:
        prev = None
        for img in frames:
            f = detect(img, no_mutual)
            if prev is not None:
                match(prev, f, no_mutual)
            prev = f

    ref_ms, our_ms = [], []
    for _ in range(args.repeats):
        ref_ms.append(per_frame(bare, frames, 1))
        our_ms.append(per_frame(ours_no_mutual, frames, 1))
    emit(
        bench="orb_detect_match_without_mutual_check",
        frames="synthetic_room",
        ratio_median=round(float(np.median(our_ms)) / float(np.median(ref_ms)), 3),
        ratio_min=round(float(np.min(our_ms)) / float(np.min(ref_ms)), 3),
    )
    cam = forward_camera()
    colour = [np.repeat(f[:, :, None], 3, axis=2) for f in frames]

    def track(_frames: list[np.ndarray]) -> None:
        tr = VisualTracker(cam, cfg)
        for i, img in enumerate(colour):
            tr.process(CameraFrame(i * 100_000_000, img))

    emit(
        bench="visual_tracker",
        size="320x240",
        cpu_ms_per_frame=round(per_frame(track, colour, args.repeats), 3),
    )

    def relpose(_frames: list[np.ndarray]) -> None:
        for a, b in itertools.pairwise(frames):
            estimate_relative_pose(a, b, cam, cfg)

    emit(
        bench="estimate_relative_pose",
        size="320x240",
        cpu_ms_per_pair=round(per_frame(relpose, frames[:-1], args.repeats), 3),
    )

    db = KeyframeDatabase()
    feats = [detect(f, cfg) for f in frames]
    rng = np.random.default_rng(0)
    for i in range(500):
        db.add(i, feats[i % len(feats)] if i < len(feats) else _shuffle(feats[i % len(feats)], rng))
    t0 = time.process_time()
    for f in feats:
        db.query(f, exclude_recent=0)
    emit(
        bench="keyframe_query",
        keyframes=len(db),
        cpu_ms_per_query=round((time.process_time() - t0) / len(feats) * 1e3, 3),
    )

    rng = np.random.default_rng(1)
    plane = ground(rng, 0.0, 0.0, 60.0, 60.0, 0.05, image=texture(rng, 1200, 1200, colour=True))
    dcam = downward_camera()
    aerial = [render([plane], dcam, Pose2(20.0 + 2.0 * i, 30.0, 0.02 * i), 30.0) for i in range(10)]

    def fly(_frames: list[np.ndarray]) -> None:
        vo = AerialOdometry(dcam, cfg)
        for i, img in enumerate(aerial):
            vo.process(CameraFrame(i * 500_000_000, img), 30.0)

    emit(
        bench="aerial_odometry",
        size="640x480",
        cpu_ms_per_frame=round(per_frame(fly, aerial, args.repeats), 3),
    )
    ground_odometry(cfg, args.repeats)
    keyframe_costs(cfg, args.repeats)
    wide_search(args.repeats)


def keyframe_costs(cfg: CameraConfig, repeats: int) -> None:
    """Per 320x240 keyframe frame of a room: the terrain cues (8 m, the shipped patch
    classifier not included) and the ORB lower bound against ORB itself."""
    planes = room(np.random.default_rng(0))
    cam = forward_camera()
    poses = [Pose2(2.0 + 0.15 * i, 2.0 + 0.05 * i, 0.3 + 0.03 * i) for i in range(20)]
    colour = [render(planes, cam, p) for p in poses]
    grey = [cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) for img in colour]

    def cues(frames: list[np.ndarray]) -> None:
        for i, img in enumerate(frames):
            ground_cues(CameraFrame(i, img), cam, Pose2(), 0.0, cfg)

    def bound(frames: list[np.ndarray]) -> None:
        for img in frames:
            orb_lower_bound(img, cfg)

    def orb(frames: list[np.ndarray]) -> None:
        for img in frames:
            detect(img, cfg)

    cues(colour)  # loads the compiled kernel
    emit(
        bench="ground_cues",
        size="320x240",
        patches=len(ground_cues(CameraFrame(0, colour[0]), cam, Pose2(), 0.0, cfg)),
        cpu_ms_per_frame=round(per_frame(cues, colour, repeats), 3),
    )
    emit(
        bench="orb_lower_bound",
        size="320x240",
        bound=min(orb_lower_bound(g, cfg) for g in grey),
        cpu_ms_per_frame=round(per_frame(bound, grey, repeats), 3),
        detect_cpu_ms_per_frame=round(per_frame(orb, grey, repeats), 3),
    )


def ground_odometry(cfg: CameraConfig, repeats: int) -> None:
    """GroundOdometry.process per frame (its own ORB on the ground pixels included): a
    forward camera 0.5 m up driving 0.3 m a frame over a textured ground."""
    rng = np.random.default_rng(2)
    plane = ground(rng, -2.0, -6.0, 14.0, 12.0, 0.02)
    cam = forward_camera(height_m=0.5)
    views = [render([plane], cam, Pose2(0.3 * i, 0.0, 0.02 * i)) for i in range(10)]

    vo = GroundOdometry(cam, cfg)  # its ground mask is built once per camera

    def drive(_frames: list[np.ndarray]) -> None:
        vo.reset()
        for i, img in enumerate(views):
            vo.process(CameraFrame((i + 1) * 200_000_000, img))

    emit(
        bench="ground_odometry",
        size="320x240",
        cpu_ms_per_frame=round(per_frame(drive, views, repeats), 3),
    )


def wide_search(repeats: int) -> None:
    """CPU per correlative search (the loop closer's wide verifier) by window size: a
    submap of trunk arcs and a wall (about 600 returns, as a 30-keyframe park submap
    holds), matched against itself seen 0.46 m / 0.12 rad away (inside every window) with
    1 cm of noise."""
    rng = np.random.default_rng(5)
    centres = rng.uniform(-6.0, 6.0, (14, 2))
    radii = rng.uniform(0.15, 0.5, 14)
    arcs = []
    for c, r in zip(centres, radii, strict=True):
        a = rng.uniform(0.0, 2.0 * np.pi) + np.linspace(-1.2, 1.2, 30)
        arcs.append(c + r * np.stack([np.cos(a), np.sin(a)], axis=1))
    wall = np.stack([np.linspace(-6.0, 6.0, 180), np.full(180, -6.5)], axis=1)
    ref = np.concatenate([*arcs, wall])
    truth = Pose2(0.35, -0.3, 0.12)
    pts = truth.inverse().transform_points(ref) + rng.normal(0.0, 0.01, ref.shape)
    cfg = CorrelativeConfig()
    correlative_match(ref, pts, Pose2.identity(), 0.5, 0.1, cfg)  # compile / load the cache
    for window in (0.5, 1.0, 2.0, 3.0):
        times, nodes = [], 0
        for _ in range(repeats):
            t0 = time.process_time()
            found = correlative_match(ref, pts, Pose2.identity(), window, 0.3, cfg)
            times.append((time.process_time() - t0) * 1e3)
            nodes = found.nodes if found is not None else 0
        emit(
            bench="wide_loop_search",
            points=int(pts.shape[0]),
            window_xy_m=window,
            window_theta_rad=0.3,
            nodes=nodes,
            cpu_ms_median=round(float(np.median(times)), 2),
        )


def _shuffle(f: Features, rng: np.random.Generator) -> Features:
    desc = f.descriptors.copy()
    flip = rng.integers(0, 256, desc.shape, dtype=np.uint8) & rng.integers(
        0, 256, desc.shape, dtype=np.uint8
    )
    return Features(
        f.keypoints, f.sizes, f.angles, f.responses, f.octaves, desc ^ flip, f.image_size
    )


if __name__ == "__main__":
    main()
