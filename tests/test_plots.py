"""semslam.plots: map pictures and error-over-time plots on the synthetic park."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from semslam.core.labelled_map import LabelledMap
from semslam.core.png import read_png
from semslam.core.records import Trajectory
from semslam.core.truth import GroundTruth
from semslam.plots import PlotError, plot_errors, plot_map, trajectory_errors
from semslam.queries import synthetic_park


@pytest.fixture(scope="module")
def park() -> tuple[LabelledMap, GroundTruth]:
    return synthetic_park(resolution=0.25, seed=1)


def _png(path: Path) -> np.ndarray:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return read_png(path)


def test_plot_map_writes_a_png_with_one_panel_per_platform(
    park: tuple[LabelledMap, GroundTruth], tmp_path: Path
) -> None:
    m, truth = park
    out = tmp_path / "map.png"
    fig = plot_map(m, truth, out=out, dpi=60)
    image = _png(out)
    # three map panels (terrain, ground, aerial) and three legend boxes
    titles = [a.get_title(loc="left") for a in fig.axes]
    assert titles[0].startswith("terrain")
    assert titles[1].startswith("navigable for ground") and titles[2].startswith(
        "navigable for aerial"
    )
    assert image.shape[1] > 2 * image.shape[0]  # side by side
    assert [a.get_xlabel() for a in fig.axes[:3]] == ["x [m]"] * 3
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write left no temporary file


def test_plot_map_draws_every_landmark_kind_and_both_trajectories(
    park: tuple[LabelledMap, GroundTruth],
) -> None:
    m, truth = park
    fig = plot_map(m, truth)
    legend = fig.axes[3].get_legend()
    labels = [t.get_text() for t in legend.get_texts()]
    for want in (
        "cylinder (disc = radius)",
        "wall (segment)",
        "spike",
        "visual (ORB)",
        "estimated trajectory",
        "true trajectory",
        "water",
        "pavement",
        "occupied",
    ):
        assert want in labels
    terrain_ax = fig.axes[0]
    lines = [ln for ln in terrain_ax.get_lines() if len(ln.get_xdata()) == len(m.trajectory)]
    assert len(lines) == 2  # the estimate and the truth


def test_plot_map_without_truth_has_no_true_trajectory(
    park: tuple[LabelledMap, GroundTruth],
) -> None:
    m, _ = park
    fig = plot_map(m, platforms=("ground",))
    labels = [t.get_text() for t in fig.axes[2].get_legend().get_texts()]
    assert "true trajectory" not in labels and "estimated trajectory" in labels
    assert len(fig.axes) == 4  # terrain + ground, each with its legend box


def test_plot_map_terrain_colours_follow_the_class_table(
    park: tuple[LabelledMap, GroundTruth], tmp_path: Path
) -> None:
    m, _ = park
    out = tmp_path / "pond.png"
    plot_map(m, out=out, dpi=80)
    image = _png(out)[..., :3].astype(int)
    water = np.array([60, 110, 200])
    # the pond is a large patch of exactly the water colour somewhere in the picture
    assert np.sum(np.all(np.abs(image - water) <= 2, axis=-1)) > 500


def test_plot_map_into_a_given_axes_draws_only_the_terrain_panel(
    park: tuple[LabelledMap, GroundTruth],
) -> None:
    from matplotlib.figure import Figure

    m, truth = park
    fig = Figure()
    ax = fig.add_subplot()
    assert plot_map(m, truth, ax=ax) is fig
    assert len(fig.axes) == 1 and ax.get_xlim() == (m.grid.extent[0], m.grid.extent[1])


def test_plot_map_rejects_an_unknown_platform(park: tuple[LabelledMap, GroundTruth]) -> None:
    with pytest.raises(PlotError, match="unknown platform 'boat'"):
        plot_map(park[0], platforms=("boat",))


def test_trajectory_errors_interpolate_the_truth_at_the_map_stamps() -> None:
    stamps = np.arange(0, 11) * 1_000_000_000
    truth = Trajectory(stamps, np.column_stack([stamps / 1e9, np.zeros(11), np.zeros(11)]))
    # the estimate is sampled between truth stamps, 0.5 m ahead in y, heading off by 0.1
    est_stamps = stamps[:-1] + 500_000_000
    est = Trajectory(
        np.concatenate([[-5_000_000_000], est_stamps]),
        np.column_stack(
            [np.r_[0.0, est_stamps / 1e9], np.r_[0.0, np.full(10, 0.5)], np.full(11, 0.1)]
        ),
    )
    err = trajectory_errors(est, truth, align="none")
    assert err.stamps.tolist() == est_stamps.tolist()  # the stamp before the truth is left out
    assert np.allclose(err.position, 0.5)
    assert np.allclose(err.heading, 0.1)
    assert err.time[0] == 0.0 and err.time[-1] == pytest.approx(9.0)
    assert err.summary()["position_rmse_m"] == pytest.approx(0.5)


def test_trajectory_errors_wrap_heading_differences() -> None:
    stamps = np.arange(3) * 1_000_000_000
    truth = Trajectory(
        stamps, np.column_stack([np.zeros(3), np.zeros(3), np.full(3, math.pi - 0.05)])
    )
    est = Trajectory(
        stamps, np.column_stack([np.zeros(3), np.zeros(3), np.full(3, -math.pi + 0.05)])
    )
    assert np.allclose(trajectory_errors(est, truth, align="none").heading, 0.1)


def test_se2_alignment_removes_a_rigid_offset_of_the_map_frame() -> None:
    from semslam.core.se2 import Pose2

    stamps = np.arange(50) * 100_000_000
    s = np.linspace(0, 2 * math.pi, 50)
    truth = Trajectory(
        stamps, np.column_stack([10 + 5 * np.cos(s), 3 + 5 * np.sin(s), s + math.pi / 2])
    )
    map_from_world = Pose2(-2.0, 7.0, 0.6)
    est_xy = map_from_world.transform_points(truth.poses[:, :2])
    est = Trajectory(stamps, np.column_stack([est_xy, truth.poses[:, 2] + 0.6]))
    assert trajectory_errors(est, truth, align="none").position.max() > 5
    aligned = trajectory_errors(est, truth)  # se2 by default, as semslam eval's ATE
    assert aligned.position.max() < 1e-9 and np.abs(aligned.heading).max() < 1e-9
    with pytest.raises(PlotError, match="align must be one of"):
        trajectory_errors(est, truth, align="umeyama")


def test_trajectory_errors_refuse_trajectories_that_do_not_overlap() -> None:
    a = Trajectory(np.arange(3), np.zeros((3, 3)))
    b = Trajectory(np.arange(3) + 100, np.zeros((3, 3)))
    with pytest.raises(PlotError, match="do not overlap in time"):
        trajectory_errors(a, b)


def test_plot_errors_writes_two_panels_with_the_rmse(
    park: tuple[LabelledMap, GroundTruth], tmp_path: Path
) -> None:
    m, truth = park
    out = tmp_path / "errors.png"
    fig = plot_errors(m, truth, out=out, dpi=60)
    _png(out)
    top, bottom = fig.axes
    assert top.get_ylabel() == "position error [m]" and bottom.get_ylabel() == "heading error [deg]"
    rmse = trajectory_errors(m.trajectory, truth.trajectory).summary()["position_rmse_m"]
    assert f"RMSE {rmse:.3f} m" in [t.get_text() for t in top.get_legend().get_texts()]
    assert np.allclose(
        top.get_lines()[0].get_ydata(), trajectory_errors(m.trajectory, truth.trajectory).position
    )


def test_plot_map_draws_found_paths_on_their_platform_panel(
    park: tuple[LabelledMap, GroundTruth],
) -> None:
    from semslam.queries import MapQuery

    m, _ = park
    q = MapQuery(m)
    found = q.path((4.0, 5.0), (50.0, 34.0))
    missing = q.path((4.0, 5.0), (39.0, 24.0))  # into the pond: not drawn
    fig = plot_map(m, paths=[found, missing])
    label = f"path for ground: {found.length:.1f} m"
    terrain_labels = [t.get_text() for t in fig.axes[3].get_legend().get_texts()]
    ground_labels = [t.get_text() for t in fig.axes[4].get_legend().get_texts()]
    aerial_labels = [t.get_text() for t in fig.axes[5].get_legend().get_texts()]
    assert label in terrain_labels and label in ground_labels and label not in aerial_labels
    assert sum(t.startswith("path for") for t in terrain_labels) == 1
    drawn = [ln for ln in fig.axes[1].get_lines() if len(ln.get_xdata()) == len(found.points)]
    assert any(np.allclose(ln.get_xydata(), found.points) for ln in drawn)


def test_plot_map_copes_with_a_map_without_landmarks_or_trajectory(tmp_path: Path) -> None:
    from semslam.core.labelled_map import LabelledMap as Map

    m, truth = synthetic_park(width=20.0, height=10.0, resolution=0.5)
    bare = Map(m.layers)
    out = tmp_path / "bare.png"
    fig = plot_map(bare, out=out, dpi=40)
    _png(out)
    labels = [t.get_text() for t in fig.axes[3].get_legend().get_texts()]
    assert "estimated trajectory" not in labels and "spike" not in labels
    with pytest.raises(PlotError, match="no trajectory"):
        plot_errors(bare, truth)
