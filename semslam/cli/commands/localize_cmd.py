"""``semslam localize``: track a new run against a saved map (landmarks fixed).

The wiring lives here because it needs both front-end and back-end: the run's lidar scans
go through ``perception.extract_landmarks``, its odometry gives the increments between
keyframes, and ``mapping.localize.localize`` runs the particle filter on the map.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from semslam.core.errors import RunFormatError, UsageError
from semslam.core.run import Run
from semslam.core.se2 import Pose2
from semslam.core.types import FloatArray, IntArray

if TYPE_CHECKING:
    from perception.config import LidarConfig
    from semslam.core.labelled_map import LabelledMap
    from semslam.core.observations import ScanObservations

NAME = "localize"
HELP = "localize a run on a saved map (global localization from an unknown start)"
DESCRIPTION = """Track RUN through the map bundle MAP with the map's landmarks held fixed.

Without --initial the start is unknown: the particle filter localizes globally (pose
hypotheses from the scan: landmark pairs, walls on map walls), keeps every place that
explains the scans as a separate mode, and reports convergence only once one mode holds
99 % of the posterior; then it tracks. The landmarks and the raw lidar beams (against
the map's occupied cells) weigh the particles. RESULT is the trajectory in the map frame
in TUM format (evo reads it); a JSON summary goes beside it (RESULT with the suffix
.json): steps, convergence step and time, refined fraction, how many modes were alive.

MAP may also be a nav2 map (its map.yaml, or a folder holding map.yaml and no bundle
manifest): a prior map with occupancy only. Without landmarks the filter weighs the
particles by the beams' end points against the occupied cells alone (a likelihood field,
as AMCL does) and refines each output pose on them; --model beams asks for that on any
map, --model landmarks leaves the beams out.

Examples:
  semslam localize maps/park runs/park-again --out park-again.tum
  semslam localize maps/park runs/park-again --initial 1.0,2.0,0.5 --out track.tum
  semslam export maps/office --format nav2 --out nav2/office
  semslam localize nav2/office/map.yaml runs/office-again --out office-again.tum
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAP", help="map bundle folder, or a nav2 map.yaml")
    parser.add_argument("run", metavar="RUN", help="run folder with lidar and odometry")
    parser.add_argument("--out", required=True, metavar="RESULT", help="TUM trajectory to write")
    parser.add_argument(
        "--initial", metavar="X,Y,THETA", help="known start pose in the map frame (m, m, rad)"
    )
    parser.add_argument(
        "--particles",
        type=int,
        metavar="N",
        help="particles for global localization (default 3000)",
    )
    parser.add_argument(
        "--keyframe-distance",
        type=float,
        default=0.2,
        metavar="M",
        help="use a scan after this much odometry motion (default 0.2 m)",
    )
    parser.add_argument(
        "--model",
        choices=("auto", "landmarks", "beams"),
        default="auto",
        help="measurement model: landmarks (+ beams), beams alone (likelihood field); "
        "auto: beams alone when the map has no landmarks (default)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed of the particle filter")


def load_prior_map(path: str | Path) -> LabelledMap:
    """A map bundle, or a nav2 map (``map.yaml``, or a folder with ``map.yaml`` and no
    bundle manifest) imported as an occupancy-only prior."""
    from semslam.core.bundle import load_map, load_nav2_map

    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):  # a nav2 map, present or not
        return load_nav2_map(p)
    if p.is_dir() and not (p / "manifest.json").exists() and (p / "map.yaml").is_file():
        return load_nav2_map(p / "map.yaml")
    return load_map(p)


def _parse_initial(text: str | None) -> Pose2 | None:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"--initial: expected X,Y,THETA (three numbers), got {text!r}")
    return Pose2(*vals)


def run(args: argparse.Namespace) -> int:
    # OSError (unreadable or unwritable files) becomes one error line in semslam.cli.main
    import dataclasses

    from mapping.localize import LocalizeConfig, localize
    from semslam.config import load_config
    from semslam.core.atomic import atomic_write_json
    from semslam.core.bundle import write_tum
    from semslam.core.run import load_run

    initial = _parse_initial(args.initial)
    if args.particles is not None and args.particles < 10:
        raise UsageError(f"--particles must be >= 10, got {args.particles}")
    if not (args.keyframe_distance >= 0 and math.isfinite(args.keyframe_distance)):
        raise UsageError(f"--keyframe-distance must be >= 0, got {args.keyframe_distance}")
    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give a file name")
    cfg = load_config(args.config)
    m = load_prior_map(args.map)
    r = load_run(args.run)
    stamps, increments, observations, scans = localization_inputs(
        r, cfg.lidar, args.keyframe_distance, quiet=args.quiet
    )
    n = int(stamps.shape[0])
    lcfg = LocalizeConfig(seed=args.seed, model=args.model)
    if args.particles is not None:
        lcfg = dataclasses.replace(lcfg, particles=args.particles)
    res = localize(
        m, stamps, increments, observations, initial_pose=initial, config=lcfg, scans=scans
    )
    t = res.trajectory
    summary = {
        "map": str(args.map),
        "run": str(args.run),
        "robot": r.robot,
        "steps": n,
        "global": initial is None,
        "model": res.model,
        "converged": res.converged_index >= 0,
        "converged_index": res.converged_index,
        "converged_fraction": res.stats.get("converged_fraction", 0.0),
        "relocalizations": int(res.stats.get("relocalizations", 0)),
        "converged_after_s": (
            (int(t.stamps[res.converged_index]) - int(t.stamps[0])) / 1e9
            if res.converged_index >= 0
            else None
        ),
        "refined_fraction": float(res.refined.mean()) if n else 0.0,
        "final_spread_m": float(res.spread[-1]) if n else None,
        # ambiguity: modes of the particle cloud with >= 0.1 % of the posterior mass
        "max_modes": int(res.modes.max()),
        "modes_at_convergence": (
            int(res.modes[res.converged_index]) if res.converged_index >= 0 else None
        ),
        "modes_at_end": int(res.modes[-1]),
        "heaviest_mode_mass_at_end": float(res.mode_mass[-1]),
        "trajectory": out.name,
    }
    write_tum(out, t.poses, t.stamps)
    atomic_write_json(out.with_suffix(".json"), summary)
    if not args.quiet:
        if res.converged_index >= 0:
            state = f"converged at step {res.converged_index}"
        elif res.modes[-1] > 1:
            state = (
                f"did NOT converge: {int(res.modes[-1])} places still explain the scans "
                f"(the likeliest holds {100 * res.mode_mass[-1]:.0f} %)"
            )
        else:
            state = "did NOT converge (the run may leave the mapped area)"
        print(f"localized {n} keyframes; {state}; wrote {out}", file=sys.stderr)
    return 0


def localization_inputs(
    r: Run, lidar_config: LidarConfig, keyframe_distance: float, quiet: bool = True
) -> tuple[IntArray, FloatArray, list[ScanObservations], list[FloatArray]]:
    """What ``localize`` takes from a run: keyframe stamps, odometry increments between
    keyframes, each keyframe's landmark observations and its lidar end points."""
    import numpy as np

    from perception import extract_landmarks
    from semslam.cli.progress import ProgressBar
    from semslam.core.se2 import between_poses

    if r.lidar is None or len(r.lidar) == 0:
        raise RunFormatError("the run has no lidar scans to localize with")
    scan_index, stamps, odom_poses = _keyframes(r, keyframe_distance, math.radians(5.0))
    n = int(scan_index.shape[0])
    progress = ProgressBar("localize", enabled=False if quiet else None)
    observations = []
    scans = []
    for k in range(n):
        scan = r.lidar.scan(int(scan_index[k]))
        observations.append(extract_landmarks(scan, lidar_config))
        scans.append(scan.points("robot"))
        progress(k + 1, n)
    increments = between_poses(odom_poses[:-1], odom_poses[1:]) if n > 1 else np.zeros((0, 3))
    return stamps, increments, observations, scans


def _keyframes(r: Run, distance: float, angle: float) -> tuple[IntArray, IntArray, FloatArray]:
    """Scans after enough odometry motion, with their dead-reckoned poses.

    Odometry: encoders, else the logged odometry stream, else integrated velocities.
    """
    import numpy as np

    from semslam.core.odometry import integrate_encoders, integrate_velocities
    from semslam.core.se2 import between_poses

    assert r.lidar is not None
    if r.encoders is not None and len(r.encoders) > 1:
        odom = integrate_encoders(r.encoders)
    elif r.odometry is not None and len(r.odometry) > 1:
        odom = r.odometry
    elif r.velocities is not None and len(r.velocities) > 1:
        odom = integrate_velocities(r.velocities)
    else:
        raise RunFormatError("the run has no odometry (encoders, odometry or velocities)")
    st = r.lidar.stamps
    inside = np.flatnonzero((st >= odom.stamps[0]) & (st <= odom.stamps[-1]))
    if inside.size == 0:
        raise RunFormatError("no lidar scan falls within the odometry's time span")
    poses = odom.interpolate(st[inside])
    chosen = [0]
    for k in range(1, inside.size):
        rel = between_poses(poses[chosen[-1]], poses[k])[0]
        if math.hypot(rel[0], rel[1]) >= distance or abs(rel[2]) >= angle:
            chosen.append(k)
    sel = np.asarray(chosen)
    return inside[sel], st[inside[sel]], poses[sel]
