"""Real-log loaders: they read the shared datasets into runs, and reject bad input with one
clear error naming the file."""

from __future__ import annotations

import gzip
import zipfile
from pathlib import Path

import numpy as np
import pytest

from semslam.core.run import load_run
from semslam.inputs import detect_format, load_input_run
from semslam.logs._common import LogFormatError
from semslam.logs.carmen import load_carmen
from semslam.logs.euroc import load_euroc
from semslam.logs.rosbag import load_rosbag
from semslam.logs.victoria_park import dead_reckoning, load_victoria_park
from tests.conftest import shared_data


def test_victoria_park_loads_laser_odometry_and_gps() -> None:
    run = load_victoria_park(shared_data("victoria_park", "victoria_park_ascii.zip"))
    assert run.lidar is not None and len(run.lidar) == 7230 and run.lidar.spec.beams == 361
    # most beams see nothing (81.91 m = no return): about 77 %
    assert 0.6 < float(np.mean(~np.isfinite(run.lidar.ranges))) < 0.9
    assert run.odometry is not None and run.reference is not None and len(run.reference) == 948
    # a ~26 minute drive of roughly 4 km
    assert 1500 < run.duration_ns() / 1e9 < 1600
    assert 3000 < run.odometry.path_length() < 5000


def test_victoria_park_dead_reckoning_goes_straight_when_steering_is_zero() -> None:
    t = np.linspace(0, 10, 401)
    poses = dead_reckoning(t, np.full(401, 2.0), np.zeros(401))
    assert poses[-1, 0] == pytest.approx(20.0) and abs(poses[-1, 1]) < 1e-9


def test_carmen_loads_scans_odometry_and_the_corrected_poses() -> None:
    run = load_carmen(shared_data("carmen", "freiburg-079-corrected.log.gz"))
    assert run.lidar is not None and len(run.lidar) == 4791 and run.lidar.spec.beams == 360
    assert run.lidar.spec.angle_min == pytest.approx(-np.pi / 2)
    assert run.odometry is not None and run.reference is not None
    assert np.allclose(run.odometry.poses[:, :2], run.reference.xy)  # this log's odom = corrected


def test_rosbag_loads_the_laser_scans() -> None:
    run = load_rosbag(shared_data("rosbag", "laser_scan_matcher_demo.bag"))
    assert run.lidar is not None and len(run.lidar) == 360 and run.lidar.spec.beams == 681
    assert run.odometry is None
    assert run.lidar.spec.range_max == pytest.approx(5.6)


def test_rosbag_unknown_topic_is_named() -> None:
    with pytest.raises(LogFormatError, match="no LaserScan topic '/nope'"):
        load_rosbag(shared_data("rosbag", "laser_scan_matcher_demo.bag"), scan_topic="/nope")


def test_euroc_loads_both_cameras_with_calibration() -> None:
    run = load_euroc(shared_data("euroc_v1_01_easy"))
    assert set(run.cameras) == {"cam0", "cam1"}
    cam0 = run.cameras["cam0"]
    assert len(cam0) == 20 and cam0.model.width == 752 and cam0.model.fx == pytest.approx(458.654)
    assert cam0.frame(0).image.shape == (480, 752)
    assert run.reference is not None and len(run.reference) == 20


def test_every_shared_dataset_is_detected() -> None:
    cases = {
        ("victoria_park", "victoria_park_ascii.zip"): "victoria-park",
        ("victoria_park", "victoria_park.txt"): "gtsam-planar",
        ("carmen", "freiburg-079-corrected.log.gz"): "carmen",
        ("rosbag", "laser_scan_matcher_demo.bag"): "rosbag",
        ("euroc_v1_01_easy",): "euroc",
        ("g2o", "manhattan.g2o"): "g2o",
    }
    for parts, kind in cases.items():
        assert detect_format(shared_data(*parts)) == kind


def test_a_loaded_log_saves_as_a_run_folder(tmp_path: Path) -> None:
    run = load_input_run(shared_data("rosbag", "laser_scan_matcher_demo.bag"), "rosbag")
    run.save(tmp_path / "bag_run")
    back = load_run(tmp_path / "bag_run")
    assert back.lidar is not None and np.array_equal(back.lidar.ranges, run.lidar.ranges)  # type: ignore[union-attr]


# --- bad input ---------------------------------------------------------------------------


def _carmen(tmp_path: Path, text: str, gz: bool = False) -> Path:
    p = tmp_path / ("log.gz" if gz else "log")
    p.write_bytes(gzip.compress(text.encode()) if gz else text.encode())
    return p


def _flaser(t: float, n: int = 4, x: float = 0.0) -> str:
    ranges = " ".join(["1.0"] * n)
    return f"FLASER {n} {ranges} {x} 0 0 {x} 0 0 {t} host {t}\n"


def test_carmen_malformed_line_is_named(tmp_path: Path) -> None:
    p = _carmen(tmp_path, _flaser(1.0) + "FLASER 4 1.0 1.0 oops\n")
    with pytest.raises(LogFormatError, match=r"log:2: "):
        load_carmen(p)


def test_carmen_without_scans_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="no FLASER or ROBOTLASER1 lines"):
        load_carmen(_carmen(tmp_path, "# nothing\nPARAM a b\n"))


def test_carmen_truncated_gzip_is_rejected(tmp_path: Path) -> None:
    p = _carmen(tmp_path, _flaser(1.0) * 50, gz=True)
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(LogFormatError, match="truncated gzip"):
        load_carmen(p)


def test_carmen_nan_ranges_are_rejected(tmp_path: Path) -> None:
    p = _carmen(tmp_path, _flaser(1.0) + "FLASER 4 1.0 nan 1.0 1.0 0 0 0 0 0 0 2.0 host 2.0\n")
    with pytest.raises(LogFormatError, match="NaN or inf"):
        load_carmen(p)


def test_carmen_drops_samples_that_go_back_in_time(tmp_path: Path) -> None:
    p = _carmen(tmp_path, _flaser(1.0) + _flaser(3.0, x=1) + _flaser(2.0, x=2) + _flaser(4.0, x=3))
    run = load_carmen(p)
    assert run.lidar is not None and len(run.lidar) == 3


def test_carmen_mostly_out_of_order_is_an_error(tmp_path: Path) -> None:
    p = _carmen(tmp_path, "".join(_flaser(10.0 - i) for i in range(6)))
    with pytest.raises(LogFormatError, match="out of order"):
        load_carmen(p)


def test_victoria_park_truncated_or_missing_members(tmp_path: Path) -> None:
    p = tmp_path / "vp.zip"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("LASER.txt", "1.0 " + "2.0 " * 100)
        z.writestr("DRS.txt", "1 2 3\n")
        z.writestr("GPS.txt", "1 2 3\n")
    with pytest.raises(LogFormatError, match=r"LASER\.txt: truncated"):
        load_victoria_park(p)
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("LASER.txt", "1.0 " + "2.0 " * 361)
    with pytest.raises(LogFormatError, match=r"member DRS\.txt is missing"):
        load_victoria_park(p)
    p.write_bytes(b"not a zip")
    with pytest.raises(LogFormatError, match="not a zip"):
        load_victoria_park(p)


def test_garbage_bag_is_one_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "x.bag"
    p.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 50)
    with pytest.raises(LogFormatError, match="cannot read bag"):
        load_rosbag(p)


def test_euroc_missing_sensor_yaml_is_named(tmp_path: Path) -> None:
    (tmp_path / "cam0" / "data").mkdir(parents=True)
    with pytest.raises(LogFormatError, match=r"sensor\.yaml: missing"):
        load_euroc(tmp_path)
