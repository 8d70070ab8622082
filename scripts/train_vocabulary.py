#!/usr/bin/env python
"""Train the flat ORB vocabulary shipped as perception/camera/data/vocabulary.npz.

Training images: seeded synthetic textures (multi-scale noise, rectangles; seen at
several scales and rotations) plus, when ../shared/data is present, the EuRoC V1_01_easy
frames. Words come from k-majority clustering (Hamming k-means with bitwise majority
centres); idf = log(N_images / n_images_with_word). Deterministic for a given seed.

    .venv/bin/python scripts/train_vocabulary.py [--words 500] [--seed 0] [--out PATH]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception.camera.loop import Vocabulary  # noqa: E402
from perception.camera.orb import detect  # noqa: E402
from perception.config import CameraConfig  # noqa: E402


def texture(rng: np.random.Generator, height: int, width: int) -> NDArray[np.uint8]:
    acc = np.zeros((height, width), np.float32)
    for scale, weight in ((2, 0.8), (6, 1.0), (18, 1.0), (54, 0.6)):
        noise = rng.random((max(2, height // scale), max(2, width // scale)), dtype=np.float32)
        acc += weight * cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    acc -= acc.min()
    img = (255.0 * acc / max(float(acc.max()), 1e-6)).astype(np.uint8)
    for _ in range(max(4, (height * width) // 4000)):
        x0, y0 = int(rng.integers(0, width)), int(rng.integers(0, height))
        x1, y1 = x0 + int(rng.integers(4, 40)), y0 + int(rng.integers(4, 40))
        cv2.rectangle(img, (x0, y0), (x1, y1), int(rng.integers(0, 256)), -1)
    return img


def training_images(rng: np.random.Generator, count: int) -> list[NDArray[np.uint8]]:
    images = []
    for _ in range(count):
        base = texture(rng, 480, 640)
        angle = float(rng.uniform(-180, 180))
        scale = float(rng.uniform(0.6, 1.6))
        m = cv2.getRotationMatrix2D((320, 240), angle, scale)
        images.append(cv2.warpAffine(base, m, (640, 480), borderMode=cv2.BORDER_REFLECT)[::2, ::2])
    euroc = ROOT.parent / "shared" / "data" / "euroc_v1_01_easy"
    for cam in ("cam0", "cam1"):
        for path in sorted((euroc / cam / "data").glob("*.png"))[::2]:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is not None:
                images.append(img)
    return images


def kmajority(
    desc: NDArray[np.uint8], k: int, rng: np.random.Generator, iterations: int = 12
) -> NDArray[np.uint8]:
    centres = desc[rng.choice(desc.shape[0], k, replace=False)].copy()
    bits = np.unpackbits(desc, axis=1)
    for it in range(iterations):
        _d, idx = cv2.batchDistance(desc, centres, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
        idx = np.asarray(idx).reshape(-1)
        moved = 0
        for j in range(k):
            members = bits[idx == j]
            if members.shape[0] == 0:
                centres[j] = desc[rng.integers(desc.shape[0])]
                continue
            new = np.packbits(members.mean(axis=0) > 0.5)
            moved += int(np.any(new != centres[j]))
            centres[j] = new
        print(f"iteration {it}: {moved} centres moved", file=sys.stderr)
        if moved == 0:
            break
    return centres


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--words", type=int, default=500)
    parser.add_argument("--images", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=ROOT / "perception" / "camera" / "data" / "vocabulary.npz"
    )
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    cfg = CameraConfig()
    per_image = [detect(img, cfg).descriptors for img in training_images(rng, args.images)]
    per_image = [d for d in per_image if d.shape[0]]
    desc = np.concatenate(per_image)
    print(f"{len(per_image)} images, {desc.shape[0]} descriptors", file=sys.stderr)
    words = kmajority(desc, args.words, rng)
    vocab0 = Vocabulary(words, np.ones(args.words))
    present = np.zeros(args.words)
    for d in per_image:
        present[np.unique(vocab0.assign(d))] += 1
    idf = np.log(len(per_image) / np.maximum(present, 1.0))
    Vocabulary(words, idf).save(args.out)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
