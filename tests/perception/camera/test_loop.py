from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from perception.camera import detect
from perception.camera.loop import (
    KeyframeDatabase,
    LoopDetector,
    Vocabulary,
    VocabularyError,
    verify_loop,
)
from perception.camera.orb import Features
from perception.config import CameraConfig
from perception.errors import PerceptionError
from semslam.core.se2 import Pose2, wrap
from tests.perception.camera.cameras import forward_camera
from tests.perception.camera.scenes import Plane, render, room

CAM = forward_camera()
#: a circuit around the room, looking along the direction of travel
POSES = [
    Pose2(5 + 2.5 * np.cos(a), 4 + 2.0 * np.sin(a), a + np.pi / 2)
    for a in np.linspace(0, 2 * np.pi, 25, endpoint=False)
]


@pytest.fixture(scope="module")
def rooms() -> tuple[list[Plane], list[Plane]]:
    return room(np.random.default_rng(10), panels=8), room(np.random.default_rng(11), panels=8)


@pytest.fixture(scope="module")
def detector(rooms: tuple[list[Plane], list[Plane]]) -> LoopDetector:
    det = LoopDetector(CAM)
    for i, pose in enumerate(POSES):
        loops = det.process(i, detect(render(rooms[0], CAM, pose)))
        assert loops == []  # a first pass around a room closes no loop
    return det


@pytest.mark.parametrize(
    ("dx", "dy", "dtheta"), [(0.2, 0.1, 0.05), (-0.3, 0.1, -0.08), (0.0, -0.2, 0.12)]
)
def test_a_revisit_is_verified_with_the_right_yaw(
    detector: LoopDetector,
    rooms: tuple[list[Plane], list[Plane]],
    dx: float,
    dy: float,
    dtheta: float,
) -> None:
    p0 = POSES[13]
    query = Pose2(p0.x + dx, p0.y + dy, p0.theta + dtheta)
    loops = detector.candidates(detect(render(rooms[0], CAM, query)))
    assert loops, "the revisit was not recognised"
    best = loops[0]
    assert best.keyframe_id in (12, 13, 14)
    kf = POSES[best.keyframe_id]
    assert abs(wrap(best.yaw - (query.theta - kf.theta))) < np.radians(1.5)
    assert best.inliers >= 60
    # every verified candidate is a true neighbour of the query
    assert {lp.keyframe_id for lp in loops} <= {11, 12, 13, 14}


def test_a_different_room_with_look_alike_texture_closes_no_loop(
    detector: LoopDetector, rooms: tuple[list[Plane], list[Plane]]
) -> None:
    accepted = [
        lp for pose in POSES[::2] for lp in detector.candidates(detect(render(rooms[1], CAM, pose)))
    ]
    assert accepted == []


def _with_poster(target: Plane, source: Plane, x0: int, width: int) -> Plane:
    img = target.image.copy()
    rows = slice(60, 60 + 2 * width // 3)
    img[rows, x0 : x0 + width] = source.image[rows, x0 : x0 + width]
    return dataclasses.replace(target, image=img)


def test_a_shared_poster_in_a_different_room_closes_no_loop() -> None:
    # bare rooms (walls and floor): the views are dominated by one wall, like a poster
    a, b = room(np.random.default_rng(10)), room(np.random.default_rng(11))
    detector = LoopDetector(CAM)
    for i, pose in enumerate(POSES):
        detector.process(i, detect(render(a, CAM, pose)))
    # room B, but each wall carries a 3 m x 2 m poster copied from the same place in room A
    planes = [_with_poster(b[i], a[i], 200, 300) for i in range(4)] + b[4:]
    permissive = dataclasses.replace(
        CAMERA_CONFIG,
        loop=dataclasses.replace(
            CAMERA_CONFIG.loop,
            min_spread=0.0,
            min_inlier_ratio=0.0,
            min_inliers=10,
            min_off_plane=0,
        ),
    )
    most_inliers = 0
    for pose in POSES[::2]:
        f = detect(render(planes, CAM, pose))
        assert detector.candidates(f) == []
        for cand in detector.database.query(f, exclude_recent=0):
            loop = verify_loop(f, detector.database.features(cand.keyframe_id), CAM, permissive)
            most_inliers = max(most_inliers, loop.inliers if loop else 0)
    # the poster alone is geometrically consistent: the spread and plane checks reject it
    assert most_inliers >= 40


CAMERA_CONFIG = CameraConfig()


def test_database_query_excludes_recent_keyframes_and_rejects_repeated_ids() -> None:
    rng = np.random.default_rng(0)
    db = KeyframeDatabase(dataclasses.replace(CAMERA_CONFIG.loop, exclude_recent=2, min_score=0.0))
    feats = [_random_features(rng) for _ in range(4)]
    for i, f in enumerate(feats):
        db.add(i, f)
    assert len(db) == 4
    cands = db.query(feats[0], k=10)
    assert {c.keyframe_id for c in cands} == {0, 1}
    assert cands[0].keyframe_id == 0 and cands[0].score == pytest.approx(1.0)
    assert db.query(Features.empty()) == []
    assert KeyframeDatabase().query(feats[0]) == []
    with pytest.raises(PerceptionError):
        db.add(0, feats[0])


def test_vocabulary_round_trips_and_bad_files_raise(tmp_path: Path) -> None:
    vocab = Vocabulary.load()
    assert vocab.size >= 100
    path = tmp_path / "v.npz"
    vocab.save(path)
    again = Vocabulary.load(path)
    np.testing.assert_array_equal(again.words, vocab.words)
    np.testing.assert_array_equal(again.idf, vocab.idf)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(VocabularyError):
        Vocabulary.load(tmp_path / "bad.npz")
    with pytest.raises(VocabularyError):
        Vocabulary.load(tmp_path / "missing.npz")
    with pytest.raises(VocabularyError):
        Vocabulary(np.zeros((4, 16), np.uint8), np.ones(4))


def _random_features(rng: np.random.Generator) -> Features:
    n = 300
    z = np.zeros(n)
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return Features(rng.uniform(0, 300, (n, 2)), z, z, z, np.zeros(n, np.int64), desc, (320, 240))


def test_a_given_vector_is_the_one_the_database_computes() -> None:
    rng = np.random.default_rng(3)
    feats = [_random_features(rng) for _ in range(5)]
    loop = dataclasses.replace(CAMERA_CONFIG.loop, exclude_recent=0, min_score=0.0)
    computed, given = KeyframeDatabase(loop), KeyframeDatabase(loop)
    for i, f in enumerate(feats):
        v = given.vector(f)
        assert v.dtype == np.float32 and v.sum() == pytest.approx(1.0, rel=1e-5)
        assert computed.query(f, k=10) == given.query(f, k=10, vector=v)
        computed.add(i, f)
        given.add(i, f, v)
    # the query's own vector scores 1 against itself, another's does not
    assert given.query(feats[2], k=1)[0].keyframe_id == 2
    assert given.query(feats[2], k=1, vector=given.vector(feats[3]))[0].keyframe_id == 3
