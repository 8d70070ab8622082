"""Canopy detection in downward images: drawn discs and frames rendered by the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets_synthetic.aerial import DownRenderer, down_camera_model
from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.simulate import simulate
from datasets_synthetic.worlds import load_world
from perception.camera.canopies import detect_canopies, detect_canopies_with_mask, fit_circle
from semslam.core.classes import class_code, object_code
from semslam.core.labelled_map import NAV_NO, NAV_YES, LabelledMap, SemanticLayers
from semslam.core.run import Run


def _lawn(rng: np.random.Generator, h: int = 480, w: int = 640) -> np.ndarray:
    """A rough, patchy green lawn (high local texture)."""
    base = np.array([70.0, 150.0, 60.0])
    noise = rng.normal(0, 35, (h, w, 1))
    img = base + noise * np.array([0.5, 1.0, 0.5])
    return np.clip(img, 0, 255).astype(np.uint8)


def _draw_disc(img: np.ndarray, cu: float, cv: float, r: float, rng: np.random.Generator) -> None:
    h, w = img.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    rr = np.hypot(uu + 0.5 - cu, vv + 0.5 - cv) / r
    inside = rr <= 1.0
    shade = 1.0 - 0.45 * rr[inside] ** 2
    leaves = np.array([40.0, 110.0, 35.0]) + rng.normal(0, 3, (int(inside.sum()), 3))
    img[inside] = np.clip(leaves * shade[:, None], 0, 255).astype(np.uint8)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detect_canopies_finds_whole_cut_and_overlapping_discs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    img = _lawn(rng)
    # whole, cut by the left border (centre inside), and a lower disc half hidden by a
    # higher one drawn over it
    discs = [
        (200.0 + rng.uniform(-20, 20), 150.0, 60.0),
        (70.0, 330.0 + rng.uniform(-20, 20), 110.0),
        (420.0, 300.0, 90.0),
        (520.0 + rng.uniform(-10, 10), 330.0, 70.0),
    ]
    for cu, cv, r in discs:
        _draw_disc(img, cu, cv, r, rng)
    det = detect_canopies(img)
    assert len(det) == len(discs)
    for cu, cv, r in discs:
        d = np.hypot(det.centres[:, 0] - cu, det.centres[:, 1] - cv)
        j = int(np.argmin(d))
        assert d[j] < 1.5, (cu, cv, d[j])
        assert abs(det.radii[j] - r) < 0.08 * r


@pytest.mark.parametrize("seed", [0, 1])
def test_detect_canopies_finds_nothing_on_a_lawn(seed: int) -> None:
    assert len(detect_canopies(_lawn(np.random.default_rng(seed)))) == 0


def test_detect_canopies_returns_empty_for_grey_or_tiny_images() -> None:
    assert len(detect_canopies(np.zeros((480, 640), np.uint8))) == 0
    assert len(detect_canopies(np.zeros((4, 4, 3), np.uint8))) == 0


def test_fit_circle_recovers_an_arc() -> None:
    a = np.linspace(0.3, 2.5, 80)
    pts = np.stack([10 + 50 * np.cos(a), -4 + 50 * np.sin(a)], axis=1)
    pts += np.random.default_rng(0).normal(0, 0.3, pts.shape)
    c, r = fit_circle(pts)
    assert np.hypot(c[0] - 10, c[1] + 4) < 0.5
    assert abs(r - 50) < 0.5


@pytest.mark.parametrize("world_name,seed", [("park", 0), ("park", 1), ("campus", 2)])
def test_canopies_in_rendered_frames_sit_on_the_true_trees(world_name: str, seed: int) -> None:
    """Frames over trees of a built-in world: every detection is a true canopy, its
    centre within a few centimetres at the canopy's depth, and most whole canopies found."""
    w = load_world(world_name)
    model = down_camera_model(SimulationConfig())
    ren = DownRenderer(w, model)
    rng = np.random.default_rng(seed)
    tree = np.flatnonzero(w.cyl_cls == object_code("tree"))
    tops = np.maximum(w.cyl_canopy, w.cyl_radius)
    found = whole = 0
    for ti in rng.choice(tree, 4, replace=False):
        alt = float(w.cyl_height[ti]) + rng.uniform(10, 20)
        x, y = w.cyl_xy[ti] + rng.uniform(-5, 5, 2)
        th = rng.uniform(-math.pi, math.pi)
        det = detect_canopies(ren.render(np.array([x, y, th, alt])))
        c, s = math.cos(th), math.sin(th)
        rel = w.cyl_xy - [x, y]
        depth = alt - w.cyl_height
        ok = (w.cyl_cls == object_code("tree")) & (depth > 0.5)
        dd = np.where(ok, depth, 1.0)
        u = model.cx - model.fx * (-s * rel[:, 0] + c * rel[:, 1]) / dd
        v = model.cy - model.fy * (c * rel[:, 0] + s * rel[:, 1]) / dd
        rp = model.fx * tops / dd
        for du, dv in det.centres:
            d = np.where(ok, np.hypot(u - du, v - dv), np.inf)
            j = int(np.argmin(d))
            assert d[j] * depth[j] / model.fx < 0.15, "a detection far from every canopy"
        # whole canopies no higher canopy covers
        inside = ok & (u - rp > 3) & (u + rp < model.width - 3) & (v - rp > 3)
        inside &= v + rp < model.height - 3
        for j in np.flatnonzero(inside):
            higher = ok & (w.cyl_height > w.cyl_height[j])
            gap = np.hypot(u - u[j], v - v[j]) - rp - rp[j]
            if np.any(higher & (gap < 0)):
                continue
            whole += 1
            found += int(
                np.min(np.hypot(det.centres[:, 0] - u[j], det.centres[:, 1] - v[j]), initial=np.inf)
                < 3
            )
    assert whole > 0
    assert found >= 0.8 * whole


def _aerial_map_and_truth(
    world: str, seed: int
) -> tuple[LabelledMap, Run, SemanticLayers, dict[str, np.ndarray], np.ndarray]:
    from mapping.layers.metrics import resample_to
    from semslam.evaluation import ate
    from semslam.facade import map_from_run

    run = simulate(world, "aerial", 40.0, seed)
    assert run.truth is not None
    m = map_from_run(run).map
    _, _, tfe = ate(m.trajectory, run.truth.trajectory)
    tf = (tfe.x, tfe.y, tfe.theta)
    L = m.layers
    terrain, inside = resample_to(L.grid, run.truth.grid, run.truth.terrain, tf)
    nav = {
        p: resample_to(L.grid, run.truth.grid, run.truth.navigable[p], tf)[0]
        for p in ("aerial", "ground")
    }
    return m, run, L, nav, np.asarray(terrain) * (L.observed & inside)


@pytest.mark.slow
def test_aerial_map_keeps_the_aerial_robot_off_tall_roofs() -> None:
    """Roofs the camera saw are not "nothing stands here": their height is unknown to a
    downward camera, so tall roofs are not aerial-navigable (they were, at height 0)."""
    _, _, layers, nav, terrain = _aerial_map_and_truth("campus", 1)
    tall_roof = (terrain == class_code("building")) & (nav["aerial"] == 0)
    assert tall_roof.sum() > 200
    assert np.mean(layers.navigable["aerial"][tall_roof] == NAV_YES) <= 0.3


@pytest.mark.slow
def test_aerial_map_canopies_do_not_block_the_ground_robot_beyond_the_trunk() -> None:
    """Under a mapped canopy, away from its trunk, the ground robot may drive: the aerial
    map marks the trunk, not the whole canopy disc, non-navigable for it."""
    m, _, layers, nav, terrain = _aerial_map_and_truth("park", 0)
    xs, ys = layers.grid.cell_centres()
    tree = m.landmarks.cls == object_code("tree")
    assert tree.sum() >= 5
    ring = np.zeros(layers.grid.shape, bool)
    for (x, y), r in zip(m.landmarks.xy[tree], m.landmarks.radius[tree], strict=True):
        d2 = (xs - x) ** 2 + (ys - y) ** 2
        ring |= (d2 <= r * r) & (d2 >= 1.5**2)
    free_under = ring & (terrain > 0) & (nav["ground"] == 1)
    assert free_under.sum() > 1000
    assert np.mean(layers.navigable["ground"][free_under] == NAV_NO) <= 0.1


def test_canopy_mask_covers_the_disc_and_the_detections_match_detect_canopies() -> None:
    rng = np.random.default_rng(5)
    img = _lawn(rng)
    _draw_disc(img, 300.0, 200.0, 60.0, rng)
    det, mask = detect_canopies_with_mask(img)
    assert mask.shape == img.shape[:2]
    vv, uu = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    disc = np.hypot(uu - 300.0, vv - 200.0) <= 50.0
    assert mask[disc].mean() >= 0.95 and mask[~disc].mean() <= 0.05
    assert np.array_equal(det.centres, detect_canopies(img).centres)
    empty, none = detect_canopies_with_mask(np.zeros((4, 4, 3), np.uint8))
    assert len(empty) == 0 and not none.any()
