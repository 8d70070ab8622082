"""``semslam query``: labelled queries on a map bundle."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from typing import Any

from semslam.core.errors import UsageError

NAME = "query"
HELP = "ask a map what is where: labels, navigability, landmarks, paths"
DESCRIPTION = """Ask a map bundle one question and print the answer (add --json for JSON).

  semslam query MAP --at X,Y [--platform P]
      terrain class, navigability (per platform) with confidence, the deciding rule
  semslam query MAP --landmarks [--near X,Y --radius R] [--class C] [--kind K]
      landmarks (e.g. trees within 5 m: --near 10,4 --radius 5 --class tree)
  semslam query MAP --path X1,Y1 X2,Y2 [--platform P]
      shortest path (A* with a clearance cost) over navigable cells, or why there is none

Coordinates are metres in the map frame, written X,Y (negative values work too:
--at -3.5,2). Points outside the map answer "unknown"; that is not an error.
"""

#: "X,Y" with each part a float (nan allowed); also matches negative numbers so that
#: argparse treats "-3,4" as a value, not as an option
_NUMBER = r"[-+]?(?:\d+\.?\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?|nan|inf)"
_COORD_RE = re.compile(rf"^\s*({_NUMBER})\s*,\s*({_NUMBER})\s*$", re.IGNORECASE)
_NEGATIVE_VALUE = re.compile(rf"^-(?:{_NUMBER})(?:,\s*{_NUMBER})?$", re.IGNORECASE)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # argparse would read "-3,4" as an unknown option; let values that look like
    # (pairs of) negative numbers through as values
    parser._negative_number_matcher = _NEGATIVE_VALUE
    parser.add_argument("map", metavar="MAP", help="map bundle folder (or its manifest.json)")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--at", metavar="X,Y", help="describe the point X,Y")
    mode.add_argument(
        "--landmarks", action="store_true", help="list landmarks (filter with --near/--class)"
    )
    mode.add_argument(
        "--path", nargs=2, metavar=("X1,Y1", "X2,Y2"), help="plan a path from X1,Y1 to X2,Y2"
    )
    parser.add_argument(
        "--platform",
        metavar="P",
        help="platform profile (default: all for --at; for --path ground, or the only one)",
    )
    parser.add_argument("--near", metavar="X,Y", help="with --landmarks: around this point")
    parser.add_argument("--radius", metavar="R", help="with --landmarks --near: within R metres")
    parser.add_argument(
        "--class", dest="cls", metavar="C", help="with --landmarks: object class (tree, wall...)"
    )
    parser.add_argument(
        "--kind", metavar="K", help="with --landmarks: cylinder, spike, line or visual"
    )
    parser.add_argument("--json", action="store_true", help="print the answer as JSON")


def parse_xy(text: str, argument: str) -> tuple[float, float]:
    """``"X,Y"`` to two floats; a UsageError naming ``argument`` otherwise (NaN allowed)."""
    m = _COORD_RE.match(text)
    if m is None:
        raise UsageError(f"{argument}: expected X,Y (two numbers in metres), got {text!r}")
    return float(m.group(1)), float(m.group(2))


def _parse_radius(text: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise UsageError(f"--radius: expected a number of metres, got {text!r}") from None
    if not (math.isfinite(r) and r >= 0):
        raise UsageError(f"--radius: expected a finite number >= 0, got {text!r}")
    return r


def _check_combination(args: argparse.Namespace) -> None:
    if not args.landmarks:
        for flag, value in (
            ("--near", args.near),
            ("--radius", args.radius),
            ("--class", args.cls),
            ("--kind", args.kind),
        ):
            if value is not None:
                raise UsageError(f"{flag}: only used with --landmarks")
    if args.landmarks and args.platform is not None:
        raise UsageError("--platform: not used with --landmarks")
    if args.radius is not None and args.near is None:
        raise UsageError("--radius: needs --near X,Y")


def run(args: argparse.Namespace) -> int:
    _check_combination(args)
    # parse every argument before touching the map, so usage errors come first
    at = parse_xy(args.at, "--at") if args.at is not None else None
    path = (
        (parse_xy(args.path[0], "--path (start)"), parse_xy(args.path[1], "--path (goal)"))
        if args.path is not None
        else None
    )
    near = parse_xy(args.near, "--near") if args.near is not None else None
    radius = _parse_radius(args.radius) if args.radius is not None else None

    from semslam.queries import QueryError, landmark_kind_code, object_class_code, open_map

    for flag, value, check in (
        ("--class", args.cls, object_class_code),
        ("--kind", args.kind, landmark_kind_code),
    ):
        if value is not None:
            try:
                check(value)
            except QueryError as err:
                raise UsageError(f"{flag}: {err}") from err
    q = open_map(args.map)
    if args.platform is not None and args.platform not in q.platforms:
        known = ", ".join(q.platforms) or "none"
        raise UsageError(f"--platform: {args.platform!r} is not in this map (it has: {known})")
    if at is not None:
        answer = q.describe(at, platform=args.platform)
        _emit(args, answer, _describe_text(answer))
    elif path is not None:
        platform = args.platform
        if platform is None:
            if not q.platforms:
                raise UsageError("--path: this map has no navigability layer to plan on")
            platform = "ground" if "ground" in q.platforms else q.platforms[0]
        result = q.path(path[0], path[1], platform=platform)
        answer = {"start": list(path[0]), "goal": list(path[1]), **result.as_dict()}
        _emit(args, answer, _path_text(answer))
    else:
        found = q.landmarks(kind=args.kind, cls=args.cls, near=near, radius=radius)
        answer = {
            "near": None if near is None else list(near),
            "radius": radius,
            "class": args.cls,
            "kind": args.kind,
            "count": len(found),
            "landmarks": found.records(),
        }
        _emit(args, answer, _landmarks_text(answer))
    return 0


def _emit(args: argparse.Namespace, answer: dict[str, Any], text: str) -> None:
    if args.json:
        sys.stdout.write(json.dumps(_json_safe(answer), sort_keys=True) + "\n")
    else:
        sys.stdout.write(text + "\n")


def _json_safe(value: Any) -> Any:
    """NaN and inf become null (JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _fmt_point(x: Any, y: Any) -> str:
    return f"({'nan' if x is None else f'{x:g}'}, {'nan' if y is None else f'{y:g}'})"


def _describe_text(a: dict[str, Any]) -> str:
    where = _fmt_point(a["x"], a["y"])
    if not a["inside"]:
        lines = [f"{where}: unknown (outside the map)"]
    else:
        lines = [
            f"{where}: {a['label']} (confidence {a['label_confidence']:.2f}), "
            f"rule: {a['rule']}, region {a['region']}"
        ]
    for platform, nav in a["navigable"].items():
        lines.append(
            f"  {platform}: navigable {nav['navigable']} (confidence {nav['confidence']:.2f})"
        )
    return "\n".join(lines)


def _path_text(a: dict[str, Any]) -> str:
    head = f"path {_fmt_point(*a['start'])} -> {_fmt_point(*a['goal'])} for {a['platform']}"
    if not a["found"]:
        return f"{head}: no path: {a['reason']}"
    pts = " ".join(f"{x:.2f},{y:.2f}" for x, y in a["points"])
    return (
        f"{head}: {a['length_m']:.2f} m, {len(a['points'])} points, "
        f"min clearance {a['min_clearance_m']:.2f} m\n  {pts}"
    )


def _landmarks_text(a: dict[str, Any]) -> str:
    where = ""
    if a["near"] is not None:
        where = f" near {_fmt_point(*a['near'])}"
        if a["radius"] is not None:
            where += f" within {a['radius']:g} m"
    lines = [f"{a['count']} landmark(s){where}"]
    for r in a["landmarks"]:
        d = "" if r["distance"] is None else f"  {r['distance']:.2f} m"
        lines.append(
            f"  #{r['id']} {r['class']} ({r['kind']}) at {r['x']:.2f},{r['y']:.2f}"
            f" r={r['radius']:.2f}{d}"
        )
    return "\n".join(lines)
