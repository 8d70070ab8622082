"""What ``semslam run`` can read, detected from the path: a semslam run folder, a g2o
pose graph, GTSAM's planar-SLAM text, or a real robot log (Victoria Park, CARMEN, ROS bag,
EuRoC folder)."""

from __future__ import annotations

from pathlib import Path

from semslam.core.errors import FormatError, UsageError
from semslam.core.run import Run, load_run

FORMATS = ("auto", "run", "g2o", "gtsam-planar", "victoria-park", "carmen", "rosbag", "euroc")
#: formats that load into a Run (the others are pose-graph problems)
RUN_FORMATS = ("run", "victoria-park", "carmen", "rosbag", "euroc")

_G2O_TAGS = ("VERTEX_SE2", "EDGE_SE2", "EDGE_SE2_XY", "VERTEX_XY")
_PLANAR_TAGS = ("ODOMETRY", "LANDMARK")
_CARMEN_TAGS = ("FLASER", "ROBOTLASER1", "ODOM", "PARAM", "RLASER", "NEFF", "SYNC")


def detect_format(path: str | Path, requested: str = "auto") -> str:
    """The input format of ``path`` (``requested`` unless it is ``auto``)."""
    p = Path(path)
    if requested not in FORMATS:
        raise UsageError(
            f"--format: unknown format {requested!r} (choose from {', '.join(FORMATS)})"
        )
    if not p.exists():
        raise FormatError(f"{p}: no such file or folder")
    if requested != "auto":
        return requested
    if p.is_dir():
        if (p / "run.json").is_file():
            return "run"
        if (p / "metadata.yaml").is_file():
            return "rosbag"
        if any(p.glob("cam*/sensor.yaml")):
            return "euroc"
        raise FormatError(f"{p}: a folder that is not a run, a ROS 2 bag or a EuRoC folder")
    if p.suffix == ".g2o":
        return "g2o"
    if p.suffix in (".bag", ".mcap", ".db3"):
        return "rosbag"
    if p.suffix == ".zip":
        import zipfile

        try:
            with zipfile.ZipFile(p) as z:
                if "LASER.txt" in z.namelist():
                    return "victoria-park"
        except zipfile.BadZipFile as err:
            raise FormatError(f"{p}: not a zip file ({err})") from err
    first = _first_tag(p)
    if first in _CARMEN_TAGS:
        return "carmen"
    if first in _G2O_TAGS:
        return "g2o"
    if first in _PLANAR_TAGS:
        return "gtsam-planar"
    raise FormatError(
        f"{p}: unrecognised input format (give --format; known: {', '.join(FORMATS[1:])})"
    )


def _first_tag(p: Path) -> str:
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
        if head[:2] == b"\x1f\x8b":
            import gzip

            with gzip.open(p, "rb") as gz:
                head = gz.read(4096)
    except OSError as err:
        raise FormatError(f"{p}: cannot read ({err.strerror})") from err
    for raw in head.splitlines():
        line = raw.strip()
        if line and not line.startswith(b"#"):
            return line.split()[0].decode("ascii", "replace")
    return ""


def load_input_run(path: str | Path, kind: str, *, stream: bool = False) -> Run:
    """Load a run-like input of format ``kind`` (one of :data:`RUN_FORMATS`).

    ``stream``: what the mapping pipeline needs of a semslam run folder, with its
    high-rate streams left on disk (see :func:`semslam.core.run.load_run`); the real-log
    loaders parse their text or bag formats whole either way."""
    if kind == "run":
        return load_run(path, stream=stream)
    if kind == "victoria-park":
        from semslam.logs.victoria_park import load_victoria_park

        return load_victoria_park(path)
    if kind == "carmen":
        from semslam.logs.carmen import load_carmen

        return load_carmen(path)
    if kind == "rosbag":
        from semslam.logs.rosbag import load_rosbag

        return load_rosbag(path)
    if kind == "euroc":
        from semslam.logs.euroc import load_euroc

        return load_euroc(path)
    raise UsageError(f"{kind!r} is not a run format")
