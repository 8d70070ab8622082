"""``semslam run``: build a labelled map from a run (or a pose-graph file)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

NAME = "run"
HELP = "build a labelled map from a run folder, a real log (Victoria Park, CARMEN, ROS bag, EuRoC), a g2o pose graph or GTSAM planar-SLAM text"
DESCRIPTION = """Build a labelled map bundle from INPUT and write it to --out.

INPUT is a run folder (from 'semslam simulate' or a log loader), a g2o pose graph
(.g2o) or GTSAM's planar-SLAM text (ODOMETRY/LANDMARK lines); --format auto detects it.

Examples:
  semslam simulate park --duration 120 --seed 1 --out runs/park
  semslam run runs/park --out maps/park
  semslam run runs/park --backend ekf --sensors lidar,odometry --out maps/park-ekf
  semslam run ../shared/data/g2o/CSAIL.g2o --out maps/csail
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="INPUT", help="run folder or pose-graph file")
    parser.add_argument("--out", required=True, metavar="MAP", help="map bundle folder to write")
    parser.add_argument(
        "--backend",
        choices=["isam2", "batch", "ekf", "fastslam"],
        help="SLAM back-end (default isam2)",
    )
    parser.add_argument(
        "--association", choices=["auto", "known"], help="data association (default auto)"
    )
    parser.add_argument(
        "--sensors",
        metavar="LIST",
        help="comma-separated streams to use: lidar,camera,odometry (default: all the run has)",
    )
    parser.add_argument(
        "--format",
        default="auto",
        help="input format: auto, run, g2o, gtsam-planar, victoria-park, carmen, rosbag, euroc",
    )
    parser.add_argument(
        "--reproducible",
        action="store_true",
        help="leave wall-clock timings out of the manifest: the same input gives a byte-identical bundle",
    )


def run(args: argparse.Namespace) -> int:
    import gc

    from semslam.config import load_config
    from semslam.facade import build_map, map_from_run
    from semslam.inputs import RUN_FORMATS, detect_format, load_input_run

    # the imported libraries' objects (numba, scipy, numpy: most of the heap's objects)
    # live as long as the process: the collections a long run makes skip them
    gc.freeze()
    config = load_config(args.config)
    if args.backend:
        config = dataclasses.replace(
            config, backend=dataclasses.replace(config.backend, name=args.backend)
        )
    if args.association:
        config = dataclasses.replace(
            config, association=dataclasses.replace(config.association, mode=args.association)
        )
    if args.sensors is not None:
        config = dataclasses.replace(
            config, pipeline=dataclasses.replace(config.pipeline, sensors=args.sensors)
        )
    from semslam.cli.progress import ProgressBar

    t0 = time.perf_counter()
    source = Path(args.input)
    kind = detect_format(source, args.format)
    with ProgressBar(
        "semslam run", enabled=None if not args.quiet else False, statuses=not args.quiet
    ) as bar:
        if kind in RUN_FORMATS:
            # processed as a stream: the high-rate streams stay on disk
            run = load_input_run(source, kind, stream=True)
            result = map_from_run(run, config, progress=bar, source=str(source))
        else:
            result = build_map(source, config, fmt=kind, progress=bar)
    m = result.map
    if args.reproducible:
        from semslam.facade import without_timings

        m = without_timings(m)
    from semslam.mapbuild import bundle_regions

    path = m.save(args.out, bundle_regions(m.layers))
    wall = time.perf_counter() - t0
    if not args.quiet:
        prov = result.map.provenance
        robot_s = float(prov.get("duration_s") or 0.0)
        rtf = f", {robot_s / wall:.1f}x real time" if robot_s > 0 else ""
        print(
            f"semslam run: {len(result.map.trajectory)} poses, {len(result.map.landmarks)} landmarks "
            f"in {wall:.1f} s{rtf} -> {path}",
            file=sys.stderr,
        )
    return 0
