"""Round trips of runs through ``write_rosbag2`` and ``load_rosbag``, and the export command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datasets_synthetic import simulate
from semslam.core.odometry import integrate_encoders
from semslam.core.run import Run, save_run
from semslam.logs._common import LogFormatError
from semslam.logs.rosbag import load_rosbag
from semslam.logs.rosbag_writer import write_rosbag2


@pytest.fixture(scope="module")
def office() -> Run:
    return simulate("office", "ground", 5.0, seed=0)


@pytest.fixture(scope="module")
def office_bag(office: Run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_rosbag2(office, tmp_path_factory.mktemp("bags") / "office")


def test_round_trip_keeps_scans_exactly(office: Run, office_bag: Path) -> None:
    back = load_rosbag(office_bag)
    assert back.lidar is not None and office.lidar is not None
    np.testing.assert_array_equal(back.lidar.stamps, office.lidar.stamps)
    np.testing.assert_array_equal(back.lidar.ranges, office.lidar.ranges)
    a, b = back.lidar.spec, office.lidar.spec
    assert a.beams == b.beams
    # LaserScan carries float32 angles and limits
    assert a.angle_min == pytest.approx(b.angle_min, abs=1e-6)
    assert a.angle_increment == pytest.approx(b.angle_increment, abs=1e-7)
    assert a.range_max == pytest.approx(b.range_max, abs=1e-6)
    assert a.rate_hz == pytest.approx(b.rate_hz, rel=1e-6)


def test_round_trip_keeps_laser_extrinsics_from_tf_static(office: Run, office_bag: Path) -> None:
    back = load_rosbag(office_bag)
    assert back.lidar is not None and office.lidar is not None
    got, want = back.lidar.spec.robot_from_lidar, office.lidar.spec.robot_from_lidar
    assert want.x != 0.0  # the simulated laser sits ahead of base_link: a real check
    assert (got.x, got.y, got.theta) == pytest.approx((want.x, want.y, want.theta), abs=1e-9)


def test_round_trip_odometry_is_the_dead_reckoned_encoders(office: Run, office_bag: Path) -> None:
    back = load_rosbag(office_bag)
    assert back.odometry is not None and office.encoders is not None
    want = integrate_encoders(office.encoders)
    np.testing.assert_array_equal(back.odometry.stamps, want.stamps)
    np.testing.assert_allclose(back.odometry.poses[:, :2], want.poses[:, :2], atol=1e-12)
    dth = np.angle(np.exp(1j * (back.odometry.poses[:, 2] - want.poses[:, 2])))
    assert np.abs(dth).max() < 1e-9
    assert np.hypot(*(want.poses[-1, :2] - want.poses[0, :2])) > 0.5  # the robot moved


def test_round_trip_keeps_camera_frames_as_rgb8(office: Run, office_bag: Path) -> None:
    back = load_rosbag(office_bag)
    ((_name, cam),) = office.cameras.items()
    got = back.cameras["camera"]
    np.testing.assert_array_equal(got.stamps, cam.stamps)
    for i in (0, len(cam) - 1):
        np.testing.assert_array_equal(got.frame(i).image, cam.frame(i).image)


def test_no_images_leaves_the_camera_topic_out(office: Run, tmp_path: Path) -> None:
    back = load_rosbag(write_rosbag2(office, tmp_path / "noimg", images=False))
    assert not back.cameras
    assert "/camera/image_raw" not in back.info["topics"]
    assert back.lidar is not None and len(back.lidar) == len(office.lidar or [])


def test_writer_replaces_an_existing_bag_as_a_whole(office: Run, tmp_path: Path) -> None:
    out = tmp_path / "bag"
    write_rosbag2(office, out)
    write_rosbag2(office, out, images=False)
    assert sorted(p.name for p in out.iterdir()) == ["bag.db3", "metadata.yaml"]
    assert not load_rosbag(out).cameras
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


def test_writer_raises_on_a_run_with_nothing_to_write(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="no lidar, odometry or camera"):
        write_rosbag2(Run(platform="ground"), tmp_path / "empty")
    assert not (tmp_path / "empty").exists()


def test_export_command_writes_a_bag_from_a_run_folder(office: Run, tmp_path: Path) -> None:
    from semslam.cli.main import main

    save_run(office, tmp_path / "run")
    out = tmp_path / "out_bag"
    assert (
        main(
            [
                "export",
                str(tmp_path / "run"),
                "--format",
                "rosbag2",
                "--out",
                str(out),
                "-q",
                "--no-images",
            ]
        )
        == 0
    )
    back = load_rosbag(out)
    assert back.lidar is not None and office.lidar is not None
    np.testing.assert_array_equal(back.lidar.ranges, office.lidar.ranges)
    assert not back.cameras


def test_export_command_rejects_no_images_with_another_format(tmp_path: Path) -> None:
    from semslam.cli.main import main

    assert (
        main(
            [
                "export",
                str(tmp_path),
                "--format",
                "tum",
                "--out",
                str(tmp_path / "x"),
                "--no-images",
            ]
        )
        == 2
    )


def test_docs_real_logs_python_example_runs(capsys: pytest.CaptureFixture[str]) -> None:
    import re

    from tests.conftest import ROOT

    text = (ROOT / "docs" / "real_logs.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "docs/real_logs.md has no python example"
    for block in blocks:
        exec(compile(block, "docs/real_logs.md", "exec"), {})
    assert "['/odom', '/scan'] True" in capsys.readouterr().out
