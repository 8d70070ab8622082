"""``semslam export``: a map bundle (or a run's ground truth) in another tool's format."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from semslam.core.errors import UsageError

NAME = "export"
HELP = "export a map bundle as nav2, GeoJSON, TUM, g2o or PLY (or a run's true trajectory)"
DESCRIPTION = """Write one member of a map bundle in another tool's format.

  nav2     --out FOLDER: map.yaml + map.pgm (map_server, trinary) and one costmap-filter
           keepout mask (keepout_<platform>.yaml/.pgm) per platform profile
  geojson  --out FILE: landmarks as a FeatureCollection (--regions: the region polygons)
  tum      --out FILE: the trajectory, 'timestamp tx ty tz qx qy qz qw' (evo reads it);
           a map without a timed trajectory gives its pose-graph poses, time = pose id
  g2o      --out FILE: the pose graph, VERTEX_SE2 / EDGE_SE2
  ply      --out FILE: occupied cells and landmarks as a point cloud (open3d)
  rosbag2  --out FOLDER: INPUT is a run (folder or real log): a ROS 2 bag with /scan,
           /odom (dead-reckoned), /camera/image_raw (rgb8; --no-images leaves it out)
           and /tf_static base_link -> laser

With --truth, INPUT is a synthetic run folder and --format tum writes its ground-truth
trajectory. Outputs are written atomically: an error never leaves half a file.

Examples:
  semslam export maps/park --format nav2 --out nav2/park
  semslam export maps/park --format tum --out park.tum
  semslam export runs/park --truth --format tum --out park-truth.tum
  semslam export runs/park --format rosbag2 --out bags/park
  evo_ape tum park-truth.tum park.tum --align
"""

FORMATS = ("nav2", "geojson", "tum", "g2o", "ply", "rosbag2")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="INPUT", help="map bundle folder (or a run with --truth)")
    parser.add_argument("--format", required=True, choices=FORMATS, help="output format")
    parser.add_argument("--out", required=True, metavar="PATH", help="file (or folder for nav2)")
    parser.add_argument(
        "--truth", action="store_true", help="INPUT is a synthetic run: export its true trajectory"
    )
    parser.add_argument(
        "--regions", action="store_true", help="geojson: the regions instead of the landmarks"
    )
    parser.add_argument(
        "--no-images", action="store_true", help="rosbag2: leave the camera images out"
    )


def run(args: argparse.Namespace) -> int:
    # OSError (unreadable or unwritable files) becomes one error line in semslam.cli.main
    from semslam.core import bundle

    out = Path(args.out)
    if args.regions and args.format != "geojson":
        raise UsageError("--regions goes with --format geojson")
    if args.no_images and args.format != "rosbag2":
        raise UsageError("--no-images goes with --format rosbag2")
    if args.format == "rosbag2":
        return _export_rosbag2(args, out)
    if args.truth:
        if args.format != "tum":
            raise UsageError(f"--truth exports a trajectory: use --format tum, not {args.format}")
        from semslam.core.run import load_run

        r = load_run(args.input)
        if r.truth is None:
            from semslam.core.errors import RunFormatError

            raise RunFormatError(f"{args.input}: the run has no ground truth")
        t = r.truth.trajectory
        bundle.write_tum(out, t.poses, t.stamps)
        _say(args, f"wrote {len(t)} true poses to {out}")
        return 0
    root = Path(args.input)
    m = bundle.load_map(root)
    if args.format == "nav2":
        from semslam.core.atomic import atomic_directory

        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out}: nav2 writes a folder, and this is a file")
        with atomic_directory(out) as tmp:
            bundle.write_nav2(tmp, m.layers, "map")
            for p in m.layers.platforms:
                bundle.write_keepout(tmp, m.layers, p)
        _say(args, f"wrote {out}/map.yaml and {len(m.layers.platforms)} keepout masks")
    elif args.format == "geojson":
        if args.regions:
            regions = bundle.read_regions_geojson(root / bundle.REGIONS)
            bundle.write_regions_geojson(out, regions, m.frame)
            _say(args, f"wrote {len(regions)} regions to {out}")
        else:
            bundle.write_landmarks_geojson(out, m.landmarks, m.frame)
            _say(args, f"wrote {len(m.landmarks)} landmarks to {out}")
    elif args.format == "tum":
        if len(m.trajectory) == 0 and m.pose_graph.poses.shape[0]:
            # no timestamps (e.g. a map built from a g2o file): the time column is the pose id
            bundle.write_tum(out, m.pose_graph.poses, None)
            _say(args, f"wrote {m.pose_graph.poses.shape[0]} pose-graph poses (time = id) to {out}")
        else:
            bundle.write_tum(out, m.trajectory.poses, m.trajectory.stamps)
            _say(args, f"wrote {len(m.trajectory)} poses to {out}")
    elif args.format == "g2o":
        bundle.write_g2o(out, m.pose_graph)
        _say(args, f"wrote {m.pose_graph.poses.shape[0]} vertices to {out}")
    else:
        from mapping.export import write_map_ply

        write_map_ply(m, out)
        _say(args, f"wrote {out}")
    return 0


def _export_rosbag2(args: argparse.Namespace, out: Path) -> int:
    from semslam.inputs import RUN_FORMATS, detect_format, load_input_run
    from semslam.logs.rosbag_writer import write_rosbag2

    if args.truth:
        raise UsageError("--truth goes with --format tum")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: rosbag2 writes a folder, and this is a file")
    kind = detect_format(args.input)
    if kind not in RUN_FORMATS:
        raise UsageError(f"{args.input}: --format rosbag2 exports a run or a log, not a {kind}")
    r = load_input_run(args.input, kind)
    write_rosbag2(r, out, images=not args.no_images)
    n = len(r.lidar) if r.lidar is not None else 0
    _say(args, f"wrote a ROS 2 bag with {n} scans to {out}")
    return 0


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(text, file=sys.stderr)
