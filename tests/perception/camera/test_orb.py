from __future__ import annotations

import numpy as np
import pytest

from perception.camera import Features, ImageError, detect, match
from perception.camera.orb import orb_lower_bound
from perception.config import CameraConfig
from tests.perception.camera.images import texture, warp


def _homography(angle: float, shift: tuple[float, float], scale: float = 1.0) -> np.ndarray:
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    centre = np.array([[1, 0, -160], [0, 1, -120], [0, 0, 1.0]])
    back = np.array([[1, 0, 160 + shift[0]], [0, 1, 120 + shift[1]], [0, 0, 1.0]])
    return back @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ centre


def test_detect_returns_arrays_of_the_documented_shapes() -> None:
    img = texture(np.random.default_rng(0), 240, 320)
    f = detect(img, CameraConfig(orb_features=300))
    assert 100 <= len(f) <= 300
    assert f.keypoints.shape == (len(f), 2) and f.keypoints.dtype == np.float64
    assert f.descriptors.shape == (len(f), 32) and f.descriptors.dtype == np.uint8
    assert np.all((f.angles >= -np.pi) & (f.angles < np.pi))
    assert np.all((f.keypoints[:, 0] >= 0) & (f.keypoints[:, 0] < 320))
    assert f.image_size == (320, 240)
    assert not f.descriptors.flags.writeable


def test_detect_is_deterministic_and_accepts_colour() -> None:
    rng = np.random.default_rng(1)
    img = texture(rng, 240, 320, colour=True)
    a, b = detect(img), detect(img)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_match_recovers_a_known_homography() -> None:
    img = texture(np.random.default_rng(2), 240, 320)
    h = _homography(0.2, (12.0, -7.0), 1.05)
    warped = warp(img, h, (320, 240))
    cfg = CameraConfig()
    fa, fb = detect(img, cfg), detect(warped, cfg)
    m = match(fa, fb, cfg)
    assert len(m) >= 100
    pa = fa.keypoints[m.pairs[:, 0]]
    pb = fb.keypoints[m.pairs[:, 1]]
    proj = np.column_stack([pa, np.ones(len(pa))]) @ h.T
    proj = proj[:, :2] / proj[:, 2:]
    err = np.linalg.norm(proj - pb, axis=1)
    assert np.mean(err < 3.0) > 0.9
    # mutual check: one-to-one
    assert len(np.unique(m.pairs[:, 0])) == len(m) == len(np.unique(m.pairs[:, 1]))
    assert np.all(m.distances <= cfg.max_hamming)


def test_ratio_test_rejects_ambiguous_matches() -> None:
    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    # b holds every descriptor of a twice (exact duplicates): every match is ambiguous.
    f_a = _features(base)
    f_b = _features(np.concatenate([base, base]))
    assert len(match(f_a, f_b, CameraConfig(ratio=0.8))) == 0
    assert len(match(f_a, _features(base), CameraConfig(ratio=0.8))) == 50


def test_mutual_check_keeps_one_to_one_pairs_only() -> None:
    rng = np.random.default_rng(4)
    b = rng.integers(0, 256, (1, 32), dtype=np.uint8)
    a = np.repeat(b, 3, axis=0)
    a[1, :4] ^= 0xFF  # a[0] is the exact copy, a[1], a[2] are near copies
    a[2, :2] ^= 0x0F
    m = match(_features(a), _features(b), CameraConfig(mutual=True, ratio=1.0))
    assert m.pairs.tolist() == [[0, 0]]
    m2 = match(_features(a), _features(b), CameraConfig(mutual=False, ratio=1.0))
    assert m2.pairs.tolist() == [[0, 0]]


def test_match_of_empty_features_is_empty() -> None:
    assert len(match(Features.empty(), Features.empty())) == 0
    f = detect(texture(np.random.default_rng(5), 240, 320))
    assert len(match(f, Features.empty())) == 0
    assert len(match(Features.empty(), f)) == 0


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((0, 0), np.uint8),
        np.zeros((240, 320), np.uint8),
        np.full((240, 320), 255, np.uint8),
        np.zeros((240, 320), np.float32),
        np.zeros((240, 320, 4), np.uint8),
    ],
    ids=["empty", "black", "saturated", "float", "four-channel"],
)
def test_detect_raises_image_error_on_unusable_images(image: np.ndarray) -> None:
    with pytest.raises(ImageError):
        detect(image)


def _features(desc: np.ndarray) -> Features:
    n = desc.shape[0]
    z = np.zeros(n)
    return Features(np.zeros((n, 2)), z, z, z, np.zeros(n, np.int64), desc, (320, 240))


def test_import_perception_does_not_import_cv2() -> None:
    import subprocess
    import sys

    code = "import sys, perception; assert 'cv2' not in sys.modules, 'cv2 imported eagerly'"
    subprocess.run([sys.executable, "-c", code], check=True)


def _reference_matches(
    a: np.ndarray, b: np.ndarray, cfg: CameraConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The matching rules spelled out on a full distance matrix: per query the lowest
    index at the smallest distance, the second-smallest distance over the other train
    descriptors (equal to the best on a tie), the ratio test and distance cap, and the
    mutual check (the query is the lowest-index nearest query of its train feature)."""
    bits_a, bits_b = np.unpackbits(a, axis=1), np.unpackbits(b, axis=1)
    dist = (bits_a[:, None, :] != bits_b[None, :, :]).sum(axis=2)
    j = dist.argmin(axis=1)
    best = dist[np.arange(len(a)), j]
    masked = dist.astype(float)
    masked[np.arange(len(a)), j] = np.inf
    second = masked.min(axis=1)
    keep = (best <= cfg.max_hamming) & (best < cfg.ratio * second)
    qi = np.flatnonzero(keep)
    back = dist.argmin(axis=0)
    qi = qi[back[j[qi]] == qi]
    return qi, j[qi]


@pytest.mark.parametrize("seed", range(5))
def test_match_follows_the_ratio_and_mutual_rules_with_ties(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # few set bits: many equal distances, so the tie rules decide many pairs
    a = np.packbits(rng.random((120, 256)) < 0.02, axis=1)
    b = np.packbits(rng.random((90, 256)) < 0.02, axis=1)
    b[:40] = a[:40] ^ np.packbits(rng.random((40, 256)) < 0.005, axis=1)
    cfg = CameraConfig()
    m = match(_features(a), _features(b), cfg)
    qi, tj = _reference_matches(a, b, cfg)
    assert len(qi) > 20
    np.testing.assert_array_equal(m.pairs[:, 0], qi)
    np.testing.assert_array_equal(m.pairs[:, 1], tj)


def _sparse(rng: np.random.Generator, n: int, edge: bool) -> np.ndarray:
    """A flat image with ``n`` small bright squares (4 corners each), hugging the
    border when ``edge`` (where ORB drops corners) or anywhere."""
    img = np.full((240, 320), 60, np.uint8)
    for _ in range(n):
        if edge:
            x = int(rng.choice([rng.integers(2, 22), rng.integers(292, 312)]))
            y = int(rng.integers(2, 232))
        else:
            x, y = int(rng.integers(2, 312)), int(rng.integers(2, 232))
        img[y : y + 6, x : x + 6] = 200
    return img


@pytest.mark.parametrize(
    "config",
    [
        CameraConfig(),
        CameraConfig(orb_features=40, orb_levels=3),
        CameraConfig(orb_features=30, orb_levels=1, orb_fast_threshold=40),
        CameraConfig(orb_fast_threshold=5, orb_scale=1.5),
    ],
    ids=["default", "few-features", "one-level", "low-threshold"],
)
def test_orb_lower_bound_never_exceeds_the_features_found(config: CameraConfig) -> None:
    rng = np.random.default_rng(11)
    images = [texture(rng, 240, 320) for _ in range(4)]
    images += [(texture(rng, 240, 320) // k + 80).astype(np.uint8) for k in (4, 8, 16)]
    images += [_sparse(rng, n, edge) for n in (3, 6, 12, 30) for edge in (False, True)]
    bounds = []
    for img in images:
        bound = orb_lower_bound(img, config)
        found = detect(img, config)
        # the bound counts the first pyramid level's corners only
        assert 0 <= bound <= int(np.count_nonzero(found.octaves == 0)) <= len(found)
        bounds.append(bound)
    # and it is not empty where there is texture: the pipeline defers on it
    assert min(bounds[:4]) >= min(20, config.orb_features // 4)
    # corners hugging the border are not counted (ORB drops them)
    assert orb_lower_bound(_sparse(np.random.default_rng(1), 30, True), config) == 0
