"""Image-cue fusion sums each cue's points per cell, then adds the cues in order: the
same bits as a whole-grid sum per cue (the fusion once did that, at a cost that grew with
the grid times the cues)."""

from __future__ import annotations

import numpy as np

from mapping.layers import fuse_image_cues
from semslam.core.cues import N_CLASSES, ImageCues
from semslam.core.grid import GridSpec


def _reference(grid: GridSpec, cues: list[ImageCues]) -> tuple[np.ndarray, np.ndarray]:
    size = grid.rows * grid.cols
    acc = np.zeros((N_CLASSES, size))
    ev = np.zeros(size)
    for ic in cues:
        cells = grid.world_to_cell(ic.xy)
        inside = grid.contains(cells)
        flat = cells[inside, 0] * grid.cols + cells[inside, 1]
        lik = ic.likelihood[inside].astype(np.float64)
        lik = lik / np.maximum(lik.sum(axis=1, keepdims=True), 1e-12)
        w = ic.weight[inside]
        logl = np.log(lik + 1e-6) * w[:, None]
        for k in range(N_CLASSES):
            acc[k] += np.bincount(flat, weights=logl[:, k], minlength=size)
        ev += np.bincount(flat, weights=w, minlength=size)
    has = ev > 0
    prob = np.full((N_CLASSES, size), 1.0 / N_CLASSES, np.float32)
    a = acc[:, has]
    a -= a.max(axis=0, keepdims=True)
    e = np.exp(a)
    prob[:, has] = (e / e.sum(axis=0, keepdims=True)).astype(np.float32)
    return prob.reshape(N_CLASSES, *grid.shape), ev.reshape(grid.shape).astype(np.float32)


def test_per_cue_cell_sums_are_the_whole_grid_sums_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    grid = GridSpec(0.1, -2.0, -1.0, 40, 50)
    cues = []
    for _ in range(25):
        n = int(rng.integers(0, 300))
        # overlapping cues, some points outside the grid, repeated cells within a cue
        xy = rng.uniform(-2.5, 3.5, (n, 2))
        lik = rng.uniform(0.0, 1.0, (n, N_CLASSES)).astype(np.float32)
        cues.append(ImageCues(xy, lik, rng.uniform(0.1, 3.0, n)))
    prob, ev = fuse_image_cues(grid, cues)
    ref_prob, ref_ev = _reference(grid, cues)
    assert (ev > 0).sum() > 100
    np.testing.assert_array_equal(prob, ref_prob)
    np.testing.assert_array_equal(ev, ref_ev)
