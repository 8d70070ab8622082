"""The ground robot: navigable routes, loops, odometry errors, rates and determinism."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest

from datasets_synthetic import SimulationConfig, SimulationError, simulate
from semslam.core.motion import diff_drive_step
from semslam.core.observations import LandmarkKind

NO_CAMERA = SimulationConfig(camera=False)
DRIVE_ONLY = SimulationConfig(camera=False, lidar=False)


@pytest.mark.parametrize(
    ("world", "seed"),
    [
        ("office", 0),
        ("office", 3),
        ("park", 1),
        ("campus", 2),
        ("plaza", 4),
        ("procedural-5-50-0.6", 5),
    ],
)
def test_robot_never_enters_non_navigable_cells(world: str, seed: int) -> None:
    run = simulate(world, duration_s=40.0, seed=seed, config=DRIVE_ONLY)
    truth = run.truth
    assert truth is not None
    poses = truth.trajectory.poses
    cells = truth.grid.world_to_cell(poses[:, :2])
    assert truth.grid.contains(cells).all()
    nav = truth.navigable["ground"][cells[:, 0], cells[:, 1]]
    assert nav.all(), f"{int((nav == 0).sum())} poses on non-navigable cells"
    assert truth.trajectory.path_length() > 15.0  # it really drove


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_same_seed_gives_byte_identical_run_files(tmp_path: Path, seed: int) -> None:
    cfg = SimulationConfig()
    a = simulate("office", duration_s=3.0, seed=seed, config=cfg).save(tmp_path / "a")
    b = simulate("office", duration_s=3.0, seed=seed, config=cfg).save(tmp_path / "b")
    c = simulate("office", duration_s=3.0, seed=seed + 1, config=cfg).save(tmp_path / "c")
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 10
    for f in files:
        assert (b / f).read_bytes() == (a / f).read_bytes(), f
    assert not filecmp.cmp(a / "lidar.npz", c / "lidar.npz", shallow=False)


def test_sensor_rates_are_the_seed_vehicle_s() -> None:
    run = simulate("office", duration_s=10.0, seed=0, config=SimulationConfig())
    assert run.encoders is not None and run.velocities is not None and run.lidar is not None
    assert np.all(np.diff(run.encoders.stamps) == 1_000_000)  # 1000 Hz
    assert np.all(np.diff(run.velocities.stamps) == 5_000_000)  # 200 Hz
    assert np.all(np.diff(run.lidar.stamps) == 200_000_000)  # 5 Hz
    assert run.lidar.spec.beams == 360 and run.lidar.spec.range_max == 6.0
    cam = run.cameras["front"]
    assert np.all(np.diff(cam.stamps) == 200_000_000) and cam.model.width == 320
    truth = run.truth
    assert truth is not None
    # truth at every sensor stamp
    for stamps in (run.encoders.stamps, run.velocities.stamps, run.lidar.stamps, cam.stamps):
        assert np.isin(stamps, truth.trajectory.stamps).all()


def _dead_reckon(run) -> np.ndarray:  # type: ignore[no-untyped-def]
    e = run.encoders
    left, right = e.travel()
    pose = run.truth.trajectory.poses[0].copy()
    dl, dr = np.diff(left[::10]), np.diff(right[::10])  # 10 ms steps
    for i in range(dl.shape[0]):
        pose = diff_drive_step(pose, dl[i], dr[i], e.wheel_base)
    return pose


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_encoder_dead_reckoning_drifts_but_stays_plausible(seed: int) -> None:
    run = simulate("park", duration_s=30.0, seed=seed, config=DRIVE_ONLY)
    truth = run.truth.trajectory  # type: ignore[union-attr]
    end = _dead_reckon(run)
    err = float(np.hypot(*(end[:2] - truth.poses[-1, :2])))
    length = truth.path_length()
    assert 0.001 * length < err < 0.15 * length
    # the logged velocities agree with the true speed to a few percent
    v = run.velocities
    assert v is not None
    speed = np.hypot(*np.diff(truth.poses[:, :2], axis=0).T) / 1e-3
    true_v = np.interp(v.stamps, truth.stamps[1:], speed)
    moving = true_v > 0.3
    assert np.median(np.abs(v.linear[moving] - true_v[moving]) / true_v[moving]) < 0.05


@pytest.mark.parametrize(("world", "seed"), [("park", 0), ("office", 1), ("campus", 2)])
def test_route_revisits_places(world: str, seed: int) -> None:
    run = simulate(world, duration_s=90.0, seed=seed, config=DRIVE_ONLY)
    p = run.truth.trajectory.poses[::200, :2]  # type: ignore[union-attr]
    # some place is left by > 5 m and visited again within 1 m, at least 30 s later
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    idx = np.arange(p.shape[0])
    later = idx[None, :] - idx[:, None] > 150  # 200 ms per row: 30 s
    assert (later & (d < 1.0)).any()
    assert d.max() > 5.0


@pytest.mark.parametrize("seed", [0, 1])
def test_park_route_keeps_trees_in_lidar_range(seed: int) -> None:
    run = simulate("park", duration_s=40.0, seed=seed, config=NO_CAMERA)
    hits = run.truth.beam_hits  # type: ignore[union-attr]
    kinds = run.truth.landmarks.kind  # type: ignore[union-attr]
    cyl = np.array(
        [((h >= 0) & (kinds[np.maximum(h, 0)] == LandmarkKind.CYLINDER)).any() for h in hits]
    )
    assert cyl.mean() > 0.6


def test_wide_lidar_configuration() -> None:
    cfg = SimulationConfig(camera=False, lidar_beams=361, lidar_fov_deg=180.0, lidar_range_max=80.0)
    run = simulate("park", duration_s=4.0, seed=0, config=cfg)
    assert run.lidar is not None and run.lidar.ranges.shape[1] == 361
    assert np.isfinite(run.lidar.ranges).mean() > 0.05
    assert np.nanmax(np.where(np.isfinite(run.lidar.ranges), run.lidar.ranges, np.nan)) > 6.0


def test_bad_arguments_raise_simulation_errors() -> None:
    with pytest.raises(SimulationError, match="platform"):
        simulate("office", platform="boat", duration_s=1.0)
    with pytest.raises(SimulationError, match="duration"):
        simulate("office", duration_s=-1.0)
    with pytest.raises(SimulationError, match="1000 Hz"):
        simulate("office", duration_s=1.0, config=SimulationConfig(lidar_rate_hz=7.0))
