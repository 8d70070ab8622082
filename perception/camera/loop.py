"""Loop closure: a bag-of-words keyframe database and geometric verification.

The vocabulary is a flat set of binary words (k-majority clustering of ORB descriptors,
trained by ``scripts/train_vocabulary.py`` on synthetic and EuRoC images and shipped as
``perception/camera/data/vocabulary.npz``). Keyframes are TF-IDF weighted word
histograms; a query scores every keyframe with the L1 similarity
``1 - 0.5 |v_q - v_k|_1`` (in [0, 1]). Candidates are then verified geometrically:
descriptor matching, essential-matrix RANSAC, minimum inliers, inlier ratio, the
spread of the inliers over the image (a small look-alike patch does not make a loop)
and support off the dominant plane (a repeated wall texture or a poster is planar).
"""

from __future__ import annotations

import importlib.resources
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from perception.camera.geometry import GeometryError, RelativePose, relative_pose_from_features
from perception.camera.orb import Features, match
from perception.config import CameraConfig, LoopConfig
from perception.errors import PerceptionError
from semslam.core.atomic import atomic_write_npz
from semslam.core.records import CameraModel
from semslam.core.types import FloatArray

log = logging.getLogger(__name__)

VOCABULARY_FILE = "vocabulary.npz"


class VocabularyError(PerceptionError):
    """A vocabulary file is missing or malformed."""


@dataclass(frozen=True, slots=True)
class Vocabulary:
    """``words`` ``(K, 32)`` uint8 binary centres and their ``idf`` weights ``(K,)``."""

    words: NDArray[np.uint8]
    idf: FloatArray

    def __post_init__(self) -> None:
        w = np.ascontiguousarray(self.words, dtype=np.uint8)
        if w.ndim != 2 or w.shape[1] != 32 or w.shape[0] < 2:
            raise VocabularyError(f"vocabulary words: expected shape (K, 32), got {w.shape}")
        idf = np.asarray(self.idf, dtype=np.float64).reshape(-1)
        if idf.shape[0] != w.shape[0] or not np.all(np.isfinite(idf)) or np.any(idf < 0):
            raise VocabularyError("vocabulary idf: expected K finite non-negative weights")
        w.setflags(write=False)
        idf.setflags(write=False)
        object.__setattr__(self, "words", w)
        object.__setattr__(self, "idf", idf)

    @property
    def size(self) -> int:
        return int(self.words.shape[0])

    @classmethod
    def load(cls, path: Path | None = None) -> Vocabulary:
        """The shipped vocabulary, or the one at ``path``."""
        try:
            if path is None:
                ref = importlib.resources.files("perception.camera") / "data" / VOCABULARY_FILE
                with importlib.resources.as_file(ref) as p, np.load(p) as data:
                    return cls(data["words"], data["idf"])
            with np.load(path) as data:
                return cls(data["words"], data["idf"])
        except (OSError, KeyError, ValueError) as err:
            raise VocabularyError(
                f"cannot read vocabulary {path or VOCABULARY_FILE}: {err}"
            ) from err

    def save(self, path: Path) -> None:
        """Write atomically (temporary file in the same folder, then rename)."""
        atomic_write_npz(path, {"words": self.words, "idf": self.idf})

    def assign(self, descriptors: NDArray[np.uint8]) -> NDArray[np.int64]:
        """The word of every descriptor (nearest centre in Hamming distance)."""
        if descriptors.shape[0] == 0:
            return np.zeros(0, np.int64)
        _d, idx = cv2.batchDistance(
            np.ascontiguousarray(descriptors, np.uint8),
            self.words,
            cv2.CV_32S,
            normType=cv2.NORM_HAMMING,
            K=1,
        )
        return np.asarray(idx, np.int64).reshape(-1)

    def bow(self, descriptors: NDArray[np.uint8]) -> FloatArray:
        """L1-normalised TF-IDF histogram ``(K,)`` of a descriptor set."""
        counts = np.bincount(self.assign(descriptors), minlength=self.size).astype(np.float64)
        v = counts * self.idf
        total = float(v.sum())
        return v / total if total > 0 else v


@dataclass(frozen=True, slots=True)
class LoopCandidate:
    keyframe_id: int
    #: bag-of-words similarity in [0, 1]
    score: float


@dataclass(frozen=True, slots=True)
class VerifiedLoop:
    """A loop that passed geometric verification.

    ``pose`` is the camera motion ``query_from_keyframe`` (``x_q = R x_k + t``, unit t);
    ``yaw`` the robot-frame heading of the query relative to the keyframe (radians,
    ``theta_query - theta_keyframe``) and ``direction`` the robot-frame unit xy direction
    of the query position seen from the keyframe (monocular: no scale).
    """

    keyframe_id: int
    score: float
    inliers: int
    inlier_ratio: float
    spread: float
    yaw: float
    direction: FloatArray
    pose: RelativePose


def inlier_spread(pixels: FloatArray, image_size: tuple[int, int]) -> float:
    """Geometric mean of the principal standard deviations of ``pixels`` / sqrt(W H).

    About 0.29 for points spread uniformly over the image, small for a clustered patch.
    """
    if pixels.shape[0] < 3:
        return 0.0
    cov = np.cov(pixels.T)
    det = max(float(np.linalg.det(cov)), 0.0)
    return float(det**0.25 / math.sqrt(image_size[0] * image_size[1]))


def off_plane_inliers(pixels_a: FloatArray, pixels_b: FloatArray, plane_px: float) -> int:
    """Correspondences not explained by the dominant homography (RANSAC, ``plane_px``)."""
    n = pixels_a.shape[0]
    if n < 4:
        return 0
    try:
        hom, mask = cv2.findHomography(pixels_a, pixels_b, cv2.RANSAC, plane_px, maxIters=2000)
    except cv2.error:  # degenerate input: count nothing as explained by a plane
        return n
    if hom is None or mask is None:
        return n
    return int(n - int(np.count_nonzero(mask)))


def verify_loop(
    features_query: Features,
    features_keyframe: Features,
    camera: CameraModel,
    config: CameraConfig | None = None,
    keyframe_id: int = -1,
    score: float = 0.0,
) -> VerifiedLoop | None:
    """Geometric verification of a loop candidate; ``None`` when it fails."""
    cfg = config or CameraConfig()
    lc = cfg.loop
    m = match(features_keyframe, features_query, cfg)
    if len(m) < lc.min_inliers:
        return None
    pose_cfg = _with_ransac(cfg, lc.ransac_px, lc.min_inliers)
    try:
        pose = relative_pose_from_features(
            features_keyframe, features_query, camera, pose_cfg, matches=m
        )
    except GeometryError:
        return None
    if pose.inliers < lc.min_inliers or pose.inlier_ratio < lc.min_inlier_ratio:
        return None
    pixels = features_query.keypoints[pose.matches.pairs[:, 1]]
    spread = inlier_spread(pixels, features_query.image_size)
    if spread < lc.min_spread:
        return None
    off_plane = off_plane_inliers(
        features_keyframe.keypoints[pose.matches.pairs[:, 0]], pixels, lc.plane_px
    )
    if off_plane < lc.min_off_plane:
        return None
    r_rc = camera.robot_from_camera[:3, :3]
    # robot_k_from_robot_q rotation and the query position in the keyframe's robot frame
    kq = pose.a_from_b()
    rot = r_rc @ kq[:3, :3] @ r_rc.T
    direction = (r_rc @ kq[:3, 3])[:2]
    norm = float(np.linalg.norm(direction))
    direction = direction / norm if norm > 1e-9 else np.zeros(2)
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    return VerifiedLoop(
        keyframe_id, score, pose.inliers, pose.inlier_ratio, spread, yaw, direction, pose
    )


def _with_ransac(cfg: CameraConfig, ransac_px: float, min_inliers: int) -> CameraConfig:
    import dataclasses

    return dataclasses.replace(
        cfg, ransac_px=ransac_px, min_inliers=min(cfg.min_inliers, min_inliers)
    )


class KeyframeDatabase:
    """Keyframes (id -> ORB features) indexed by bag-of-words vectors."""

    def __init__(self, config: LoopConfig | None = None, vocabulary: Vocabulary | None = None):
        self.config = config or LoopConfig()
        self.vocabulary = vocabulary or Vocabulary.load()
        self._ids: list[int] = []
        self._features: dict[int, Features] = {}
        self._vectors = np.zeros((0, self.vocabulary.size), np.float32)
        self._count = 0

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, keyframe_id: int) -> bool:
        return keyframe_id in self._features

    def features(self, keyframe_id: int) -> Features:
        return self._features[keyframe_id]

    def vector(self, features: Features) -> NDArray[np.float32]:
        """The bag-of-words vector of ``features`` as the database stores and queries it."""
        return self.vocabulary.bow(features.descriptors).astype(np.float32)

    def add(
        self, keyframe_id: int, features: Features, vector: NDArray[np.float32] | None = None
    ) -> None:
        """Index a keyframe. Ids must be unique (a repeated id is an error). ``vector``:
        its :meth:`vector` when the caller has it already."""
        if keyframe_id in self._features:
            raise PerceptionError(f"keyframe {keyframe_id} is already in the database")
        v = self.vector(features) if vector is None else vector
        if self._count == self._vectors.shape[0]:
            grown = np.zeros((max(16, 2 * self._count), self.vocabulary.size), np.float32)
            grown[: self._count] = self._vectors[: self._count]
            self._vectors = grown
        self._vectors[self._count] = v
        self._count += 1
        self._ids.append(int(keyframe_id))
        self._features[int(keyframe_id)] = features

    def query(
        self,
        features: Features,
        exclude_recent: int | None = None,
        k: int | None = None,
        vector: NDArray[np.float32] | None = None,
    ) -> list[LoopCandidate]:
        """Best ``k`` keyframes by similarity (the ``exclude_recent`` newest are skipped);
        ``vector``: the features' :meth:`vector` when the caller has it already."""
        recent = self.config.exclude_recent if exclude_recent is None else exclude_recent
        k = self.config.candidates if k is None else k
        n = self._count - max(0, recent)
        if n <= 0 or len(features) == 0:
            return []
        q = self.vector(features) if vector is None else vector
        scores = 1.0 - 0.5 * np.abs(self._vectors[:n] - q[None, :]).sum(axis=1)
        order = np.argsort(-scores, kind="stable")[:k]
        return [
            LoopCandidate(self._ids[i], float(scores[i]))
            for i in order
            if scores[i] >= self.config.min_score
        ]


class LoopDetector:
    """Keyframe database + verification: ``process(id, features)`` returns verified loops."""

    def __init__(
        self,
        camera: CameraModel,
        config: CameraConfig | None = None,
        vocabulary: Vocabulary | None = None,
    ) -> None:
        self.camera = camera
        self.config = config or CameraConfig()
        self.database = KeyframeDatabase(self.config.loop, vocabulary)

    def candidates(
        self, features: Features, vector: NDArray[np.float32] | None = None
    ) -> list[VerifiedLoop]:
        """Verified loops of ``features`` against the database (best first), no insertion
        (``vector``: the features' bag-of-words vector, when known)."""
        out = []
        for cand in self.database.query(features, vector=vector):
            loop = verify_loop(
                features,
                self.database.features(cand.keyframe_id),
                self.camera,
                self.config,
                cand.keyframe_id,
                cand.score,
            )
            if loop is not None:
                out.append(loop)
        out.sort(key=lambda lp: -lp.inliers)
        return out

    def process(self, keyframe_id: int, features: Features) -> list[VerifiedLoop]:
        """Verified loops of a new keyframe, which is then added to the database."""
        # one bag-of-words vector for the query and the insertion
        vector = self.database.vector(features) if len(features) else None
        loops = self.candidates(features, vector)
        self.database.add(keyframe_id, features, vector)
        for lp in loops:
            log.info(
                "loop: keyframe %d ~ %d (%d inliers, score %.3f)",
                keyframe_id,
                lp.keyframe_id,
                lp.inliers,
                lp.score,
            )
        return loops
