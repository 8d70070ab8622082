"""``semslam plot``: pictures of a map bundle (and of its errors against the truth)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from semslam.core.errors import UsageError

NAME = "plot"
HELP = "draw a map (terrain, navigability, landmarks, trajectories) or its errors to a PNG"
DESCRIPTION = """Draw a map bundle to a PNG file.

  semslam plot MAP [--truth RUN] --out map.png
      terrain classes with occupancy, landmarks by kind, the estimated trajectory (and the
      true one from RUN's ground truth), one navigability panel per platform
  semslam plot MAP --truth RUN --errors --out errors.png
      position and heading error over time (the truth interpolated at the map's stamps)

The file is written atomically (a half-written PNG never appears).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAP", help="map bundle folder (or its manifest.json)")
    parser.add_argument("--out", metavar="FILE.png", required=True, help="PNG file to write")
    parser.add_argument(
        "--truth", metavar="RUN", help="run folder whose ground truth to draw / compare with"
    )
    parser.add_argument(
        "--errors", action="store_true", help="plot trajectory errors over time (needs --truth)"
    )
    parser.add_argument(
        "--platform",
        metavar="P",
        action="append",
        help="navigability panel for this platform (repeatable; default: every platform)",
    )
    parser.add_argument(
        "--align",
        choices=("se2", "none"),
        default="se2",
        help="how to put the truth in the map's frame: least-squares SE(2) fit (default, "
        "as 'semslam eval') or none (map and truth share a frame)",
    )
    parser.add_argument("--dpi", metavar="N", default="150", help="resolution (default 150)")


def _dpi(text: str) -> int:
    try:
        dpi = int(text)
    except ValueError:
        raise UsageError(f"--dpi: expected a whole number, got {text!r}") from None
    if not 20 <= dpi <= 1200:
        raise UsageError(f"--dpi: expected 20..1200, got {dpi}")
    return dpi


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise UsageError(f"--out: expected a .png file name, got {args.out!r}")
    if args.errors and args.truth is None:
        raise UsageError("--errors: needs --truth RUN (the errors are against its ground truth)")
    if args.errors and args.platform:
        raise UsageError("--platform: not used with --errors")
    dpi = _dpi(args.dpi)

    from semslam.core.bundle import load_map
    from semslam.plots import PlotError, plot_errors, plot_map, trajectory_errors

    labelled_map = load_map(args.map)
    truth = None
    if args.truth is not None:
        from semslam.core.run import load_run

        truth = load_run(args.truth).truth
        if truth is None:
            raise PlotError(f"--truth: {args.truth} has no ground truth")
    if args.platform:
        missing = [p for p in args.platform if p not in labelled_map.layers.navigable]
        if missing:
            known = ", ".join(labelled_map.layers.platforms) or "none"
            raise UsageError(f"--platform: {missing[0]!r} is not in this map (it has: {known})")

    if args.errors:
        assert truth is not None
        plot_errors(labelled_map, truth, out=out, dpi=dpi, align=args.align)
        s = trajectory_errors(labelled_map.trajectory, truth.trajectory, args.align).summary()
        summary = (
            f"position RMSE {s['position_rmse_m']:.3f} m (max {s['position_max_m']:.3f} m), "
            f"heading RMSE {math.degrees(s['heading_rmse_rad']):.2f} deg"
        )
    else:
        plot_map(
            labelled_map,
            truth,
            platforms=tuple(args.platform) if args.platform else None,
            out=out,
            dpi=dpi,
            align=args.align,
        )
        summary = f"{labelled_map.grid.cols} x {labelled_map.grid.rows} cells"
    if not args.quiet:
        sys.stdout.write(f"wrote {out}: {summary}\n")
    return 0
