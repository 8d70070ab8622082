"""``semslam merge``: align and merge map bundles from several robots into one."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

NAME = "merge"
HELP = "merge map bundles of several robots (unknown relative poses) into one bundle"
DESCRIPTION = """Align map bundles A, B, ... (relative poses unknown, any rotation, overlap
down to about 20%) by class-consistent landmark matching (with few shared landmarks, also
by the obstacle outlines: walls seen by a lidar against roof edges seen from above), fuse
their labels by confidence and write one bundle to --out in A's frame. The manifest records, for each input, which
robot and run it came from and its transform into the merged frame (merged_from_input,
and a scale for camera-only aerial maps, whose metric scale is uncertain).

When no consistent alignment exists the command refuses (exit 1) and writes nothing.

Examples:
  semslam merge maps/ground maps/aerial --out maps/shared
  semslam merge maps/r1 maps/r2 maps/r3 --out maps/all
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("maps", nargs="+", metavar="MAP", help="map bundle folders (two or more)")
    parser.add_argument("--out", required=True, metavar="MAP", help="merged bundle folder")
    parser.add_argument(
        "--resolution", type=float, metavar="M", help="merged grid resolution (default: finest)"
    )
    parser.add_argument(
        "--no-regions",
        action="store_true",
        help="do not compute region polygons for regions.geojson",
    )


def run(args: argparse.Namespace) -> int:
    # OSError (unreadable or unwritable files) becomes one error line in semslam.cli.main
    from semslam.core.bundle import load_map, save_map
    from semslam.core.errors import UsageError

    if len(args.maps) < 2:
        raise UsageError("merge needs at least two maps")
    if args.resolution is not None and not (args.resolution > 0 and math.isfinite(args.resolution)):
        raise UsageError(f"--resolution must be positive, got {args.resolution}")
    out = Path(args.out)
    if any(Path(m).resolve() == out.resolve() for m in args.maps):
        raise UsageError("--out must not be one of the inputs")
    from mapping.merge import MergeConfig, merge_maps

    maps = []
    for path in args.maps:
        m = load_map(path)
        inputs = [
            {**e, "bundle": e.get("bundle", str(path))}
            for e in (m.provenance.get("inputs") or [{"robot": "unknown", "run": None}])
            if isinstance(e, dict)
        ]
        maps.append(dataclasses.replace(m, provenance={**m.provenance, "inputs": inputs}))
    merged = merge_maps(maps, MergeConfig(resolution=args.resolution))
    regions = None
    if not args.no_regions:
        try:
            from mapping.layers.regions import regions_from_layers
        except ImportError:
            regions = None
        else:
            regions = regions_from_layers(merged.layers)
    save_map(merged, out, regions=regions)
    if not args.quiet:
        for e in merged.provenance["inputs"]:
            x, y, th = e["merged_from_input"]
            scale = float(e.get("scale", 1.0))
            print(
                f"{e.get('bundle', '?')}: robot {e.get('robot')}, merged_from_input "
                f"[{x:.3f}, {y:.3f}, {math.degrees(th):.2f} deg]"
                + (f", scale {scale:.4f}" if scale != 1.0 else "")
                + f", {e.get('matched_landmarks', 0)} matched landmarks"
                + (
                    f" and {e['matched_structure_points']} obstacle-outline points"
                    if e.get("matched_structure_points")
                    else ""
                ),
                file=sys.stderr,
            )
        print(f"wrote {out}", file=sys.stderr)
    return 0
