"""``semslam simulate``: write a synthetic run (ground or aerial robot) with ground truth."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from semslam.cli.progress import ProgressBar
from semslam.config import load_config
from semslam.core.errors import UsageError

NAME = "simulate"
HELP = "simulate a robot in a named or saved world and write a run folder"
DESCRIPTION = """Simulate a ground robot (wheel encoders at 1000 Hz, velocities at 200 Hz,
a 2D lidar and a forward camera) or an aerial robot (downward camera, odometry,
altimeter) in a world, and write the run folder with exact ground truth.

WORLD is a named world (see --list), procedural-SEED[-SIZE-DENSITY], or a world file.

examples:
  semslam simulate park --duration 120 --seed 3 --out runs/park
  semslam simulate campus --platform aerial --duration 60 --out runs/campus_air
  semslam simulate office --duration 120 --faults wheel_slip,lidar_dropout --out runs/slip
  semslam simulate --list
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("world", nargs="?", help="world name or world file")
    parser.add_argument("--platform", choices=("ground", "aerial"), default="ground")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="SECONDS", help="default: from config"
    )
    parser.add_argument("--seed", type=int, default=None, help="default: from config")
    parser.add_argument("--out", metavar="RUN_DIR", help="run folder to write")
    parser.add_argument("--no-camera", action="store_true", help="leave the camera out")
    parser.add_argument("--list", action="store_true", help="list the named worlds and exit")
    parser.add_argument(
        "--faults",
        metavar="NAME[,NAME]",
        help="sensor faults to inject (see docs/simulation.md); default: from config (none)",
    )


def run(args: argparse.Namespace) -> int:
    from datasets_synthetic import simulate, world_names

    if args.list:
        for name in world_names():
            print(name)
        return 0
    if not args.world:
        raise UsageError("give a WORLD (see 'semslam simulate --list')")
    if not args.out:
        raise UsageError("give --out RUN_DIR")
    cfg = load_config(args.config).simulation
    if args.no_camera:
        cfg = replace(cfg, camera=False)
    if args.faults is not None:
        from datasets_synthetic.faults import parse_faults

        cfg = replace(cfg, faults=",".join(parse_faults(args.faults)))
    duration = cfg.duration_s if args.duration is None else args.duration
    seed = cfg.seed if args.seed is None else args.seed
    show = not args.quiet
    with ProgressBar("simulate", enabled=None if show else False) as bar:
        result = simulate(args.world, args.platform, duration, seed, cfg, progress=bar)
    frames = sum(len(c) for c in result.cameras.values())
    with ProgressBar("write", enabled=None if show else False) as bar:
        bar(0, 1)
        path = result.save(args.out)
        bar(1, 1)
    if show:
        print(
            f"wrote {path}: {result.platform} robot in {result.world}, "
            f"{result.duration_ns() / 1e9:.1f} s, sensors {', '.join(result.sensors())}, "
            f"{frames} camera frames",
            file=sys.stderr,
        )
    return 0
