"""What ``semslam run`` can read, detected from the path: a semslam run folder, a g2o
pose graph, or GTSAM's planar-SLAM text (real robot logs join here as loaders land)."""

from __future__ import annotations

from pathlib import Path

from semslam.core.errors import FormatError, UsageError

FORMATS = ("auto", "run", "g2o", "gtsam-planar")

_G2O_TAGS = ("VERTEX_SE2", "EDGE_SE2", "EDGE_SE2_XY", "VERTEX_XY")
_PLANAR_TAGS = ("ODOMETRY", "LANDMARK")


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
        raise FormatError(
            f"{p}: a folder without run.json is not a run (and no other format was recognised)"
        )
    if p.suffix == ".g2o":
        return "g2o"
    first = _first_tag(p)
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
    except OSError as err:
        raise FormatError(f"{p}: cannot read ({err.strerror})") from err
    for raw in head.splitlines():
        line = raw.strip()
        if line and not line.startswith(b"#"):
            return line.split()[0].decode("ascii", "replace")
    return ""
