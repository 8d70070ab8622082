"""Pictures of labelled maps (matplotlib, Agg backend; no pyplot global state).

:func:`plot_map` draws the terrain classes with occupancy, landmarks by kind and the
estimated and true trajectories, plus one navigability panel per platform;
:func:`plot_errors` draws position and heading error over time against the truth.
Both return a matplotlib ``Figure``; with ``out=`` they also write a PNG atomically::

    >>> from semslam.queries import synthetic_park
    >>> from semslam.plots import plot_map
    >>> park, truth = synthetic_park()
    >>> fig = plot_map(park, truth)            # or plot_map(park, truth, out="park.png")
    >>> len(fig.axes)                          # terrain + one panel per platform
    3
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semslam.core.atomic import atomic_write_bytes
from semslam.core.classes import CLASS_BY_CODE
from semslam.core.errors import SemslamError
from semslam.core.labelled_map import NAV_NO, NAV_UNKNOWN, NAV_YES, LabelledMap
from semslam.core.observations import LandmarkKind
from semslam.core.records import Trajectory
from semslam.core.se2 import Pose2, wrap_angle
from semslam.core.truth import GroundTruth
from semslam.core.types import FloatArray, IntArray

if TYPE_CHECKING:
    from semslam.queries import PathResult

__all__ = [
    "PlotError",
    "TrajectoryErrors",
    "plot_errors",
    "plot_map",
    "trajectory_errors",
    "truth_from_map",
]

#: occupancy probability above which a cell is drawn as an obstacle
OCCUPIED = 0.65
_NAV_RGB = {
    NAV_YES: (0.40, 0.74, 0.39),
    NAV_NO: (0.84, 0.24, 0.19),
    NAV_UNKNOWN: (0.80, 0.80, 0.80),
}
_EST_COLOUR = "#1f4fd1"
_TRUE_COLOUR = "#ff8c00"


class PlotError(SemslamError):
    """The inputs cannot be drawn as asked (no overlap in time, no trajectory...)."""


# --- errors over time -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TrajectoryErrors:
    """Estimate-minus-truth errors at the estimate's stamps that fall within the truth.

    ``time`` is seconds since the first compared stamp; ``heading`` is wrapped (radians).
    """

    stamps: IntArray
    time: FloatArray
    position: FloatArray
    heading: FloatArray

    def summary(self) -> dict[str, float]:
        return {
            "position_rmse_m": float(np.sqrt(np.mean(self.position**2))),
            "position_max_m": float(self.position.max()),
            "heading_rmse_rad": float(np.sqrt(np.mean(self.heading**2))),
            "heading_max_rad": float(np.abs(self.heading).max()),
        }


ALIGNMENTS = ("se2", "none")


def trajectory_errors(
    estimate: Trajectory, truth: Trajectory, align: str = "se2"
) -> TrajectoryErrors:
    """Compare ``estimate`` with ``truth`` interpolated at the estimate's stamps.

    Stamps outside the truth's time span are left out (no extrapolation). With
    ``align="se2"`` the estimate is first moved by the least-squares SE(2) transform onto
    the truth (as ``semslam eval``'s ATE: a map's frame starts at the robot's first pose,
    the truth is in the world frame); ``align="none"`` compares them as they are.
    """
    if align not in ALIGNMENTS:
        raise PlotError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    if len(estimate) == 0:
        raise PlotError("the map has no trajectory to compare")
    if len(truth) == 0:
        raise PlotError("the truth has no trajectory to compare")
    keep = (estimate.stamps >= truth.stamps[0]) & (estimate.stamps <= truth.stamps[-1])
    if not keep.any():
        raise PlotError(
            "the map's trajectory and the truth do not overlap in time "
            f"(map {estimate.stamps[0]}..{estimate.stamps[-1]} ns, "
            f"truth {truth.stamps[0]}..{truth.stamps[-1]} ns)"
        )
    stamps = estimate.stamps[keep]
    est = estimate.poses[keep].copy()
    ref = truth.interpolate(stamps)
    if align == "se2":
        t_from_e = truth_from_map(estimate, truth)
        est[:, :2] = t_from_e.transform_points(est[:, :2])
        est[:, 2] = wrap_angle(est[:, 2] + t_from_e.theta)
    pos = np.hypot(est[:, 0] - ref[:, 0], est[:, 1] - ref[:, 1])
    head = wrap_angle(est[:, 2] - ref[:, 2])
    return TrajectoryErrors(stamps, (stamps - stamps[0]) / 1e9, pos, np.asarray(head))


def truth_from_map(estimate: Trajectory, truth: Trajectory) -> Pose2:
    """The least-squares SE(2) transform of the estimated positions onto the true ones
    (truth interpolated at the estimate's stamps within the truth's time span)."""
    from semslam.evaluation import align_se2

    keep = (estimate.stamps >= truth.stamps[0]) & (estimate.stamps <= truth.stamps[-1])
    if not keep.any() or len(truth) == 0:
        return Pose2.identity()
    ref = truth.interpolate(estimate.stamps[keep])
    return align_se2(estimate.poses[keep, :2], ref[:, :2])


# --- rendering helpers ------------------------------------------------------------------------


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig: Any, dpi: int = 150) -> bytes:
    """The figure rendered as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _write(fig: Any, out: str | Path | None, dpi: int) -> None:
    if out is not None:
        atomic_write_bytes(out, figure_png(fig, dpi))


def _nice_length(span: float) -> float:
    """A round length (1, 2 or 5 times a power of ten) near a fifth of ``span``."""
    target = max(span / 5.0, 1e-9)
    exp = math.floor(math.log10(target))
    for m in (5.0, 2.0, 1.0):
        if m * 10**exp <= target:
            return m * 10**exp
    return 10**exp


def _scale_bar(ax: Any, span: float) -> None:
    from matplotlib.font_manager import FontProperties
    from mpl_toolkits.axes_grid1.anchored_artists import (  # type: ignore[import-untyped]
        AnchoredSizeBar,
    )

    length = _nice_length(span)
    label = f"{length:g} m"
    bar = AnchoredSizeBar(
        ax.transData,
        length,
        label,
        loc="lower left",
        pad=0.4,
        borderpad=0.6,
        sep=3,
        frameon=True,
        size_vertical=span / 150.0,
        fontproperties=FontProperties(size=9, weight="bold"),
    )
    bar.patch.set_alpha(0.8)
    ax.add_artist(bar)


def _terrain_rgb(m: LabelledMap) -> tuple[FloatArray, list[int]]:
    layers = m.layers
    table = np.zeros((256, 3))
    for code, c in CLASS_BY_CODE.items():
        table[code] = np.array(c.colour) / 255.0
    rgb = table[layers.terrain]
    # unobserved cells fade to a light grey; occupied cells are near-black
    unseen = ~layers.observed
    rgb[unseen] = 0.35 * rgb[unseen] + 0.65 * 0.9
    rgb[layers.occupancy >= OCCUPIED] = (0.08, 0.08, 0.08)
    present = sorted(int(c) for c in np.unique(layers.terrain))
    return rgb, present


def _nav_rgb(m: LabelledMap, platform: str) -> FloatArray:
    nav = m.layers.navigable[platform]
    conf = np.clip(m.layers.navigable_confidence[platform], 0.0, 1.0)
    rgb = np.empty((*nav.shape, 3))
    for state, colour in _NAV_RGB.items():
        rgb[nav == state] = colour
    # paler where less confident (unknown cells stay grey)
    fade = (0.55 * (1.0 - conf))[..., None]
    known = (nav != NAV_UNKNOWN)[..., None]
    rgb = np.where(known, rgb * (1 - fade) + fade, rgb)
    rgb[m.layers.occupancy >= OCCUPIED] = (0.08, 0.08, 0.08)
    return rgb


def _draw_landmarks(ax: Any, m: LabelledMap, handles: dict[str, Any]) -> None:
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    lm = m.landmarks
    if len(lm) == 0:
        return
    kind = lm.kind
    cyl = kind == LandmarkKind.CYLINDER
    if cyl.any():
        # true-size discs, plus a fixed-size ring so that small trunks stay visible
        circles = [Circle((x, y), r) for (x, y), r in zip(lm.xy[cyl], lm.radius[cyl], strict=True)]
        ax.add_collection(PatchCollection(circles, facecolor="#0a3d12", edgecolor="none", zorder=4))
        ax.scatter(
            *lm.xy[cyl].T, s=22, facecolors="none", edgecolors="#0a3d12", linewidths=1.1, zorder=4
        )
        handles["cylinder (disc = radius)"] = Line2D(
            [],
            [],
            marker="o",
            linestyle="",
            markerfacecolor="#0a3d12",
            markeredgecolor="#0a3d12",
            markersize=6,
        )
    line = kind == LandmarkKind.LINE
    if line.any():
        segs = np.stack([lm.xy[line], lm.xy2[line]], axis=1)
        ax.add_collection(LineCollection(list(segs), colors="#c2185b", linewidths=2.5, zorder=4))
        handles["wall (segment)"] = Line2D([], [], color="#c2185b", linewidth=2.5)
    for sel, name, marker, size, face, edge, width, handle_size, z in (
        (kind == LandmarkKind.SPIKE, "spike", "^", 28, "#ffd400", "black", 0.6, 7, 5),
        (kind == LandmarkKind.VISUAL, "visual (ORB)", "D", 9, "#7b1fa2", "white", 0.4, 5, 4),
    ):
        if not sel.any():
            continue
        ax.scatter(
            *lm.xy[sel].T,
            marker=marker,
            s=size,
            c=face,
            edgecolors=edge,
            linewidths=width,
            zorder=z,
        )
        handles[name] = Line2D(
            [],
            [],
            marker=marker,
            linestyle="",
            markerfacecolor=face,
            markeredgecolor=edge,
            markersize=handle_size,
        )


def _draw_trajectories(
    ax: Any, m: LabelledMap, truth: GroundTruth | None, handles: dict[str, Any], align: str
) -> None:
    from matplotlib.lines import Line2D

    if truth is not None and len(truth.trajectory):
        t = truth.trajectory.poses[:, :2]
        if align == "se2" and len(m.trajectory):
            # draw the truth in the map's frame
            t = truth_from_map(m.trajectory, truth.trajectory).inverse().transform_points(t)
        ax.plot(
            t[:, 0],
            t[:, 1],
            color=_TRUE_COLOUR,
            linewidth=3.4,
            zorder=6,
            solid_capstyle="round",
            alpha=0.9,
        )
        handles["true trajectory"] = Line2D([], [], color=_TRUE_COLOUR, linewidth=3.4)
    if len(m.trajectory):
        e = m.trajectory.poses
        ax.plot(e[:, 0], e[:, 1], color=_EST_COLOUR, linewidth=1.3, zorder=7)
        ax.scatter(
            [e[0, 0]], [e[0, 1]], marker="o", s=50, c=_EST_COLOUR, edgecolors="white", zorder=8
        )
        ax.scatter(
            [e[-1, 0]], [e[-1, 1]], marker="s", s=50, c=_EST_COLOUR, edgecolors="white", zorder=8
        )
        handles["estimated trajectory"] = Line2D([], [], color=_EST_COLOUR, linewidth=1.3)
        handles["start (o) / end (s)"] = Line2D(
            [],
            [],
            marker="o",
            linestyle="",
            markerfacecolor=_EST_COLOUR,
            markeredgecolor="white",
            markersize=7,
        )


def _frame(ax: Any, m: LabelledMap, title: str) -> None:
    xmin, xmax, ymin, ymax = m.grid.extent
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=11, loc="left")
    ax.tick_params(labelsize=8)
    _scale_bar(ax, max(xmax - xmin, ymax - ymin))


# --- the map ----------------------------------------------------------------------------------


def draw_terrain(
    ax: Any, m: LabelledMap, truth: GroundTruth | None = None, align: str = "se2"
) -> dict[str, Any]:
    """Terrain classes, occupancy, landmarks and trajectories into ``ax``; returns the
    legend handles by label."""
    from matplotlib.patches import Patch

    rgb, present = _terrain_rgb(m)
    ax.imshow(rgb, origin="lower", extent=m.grid.extent, interpolation="nearest", zorder=1)
    handles: dict[str, Any] = {}
    for code in present:
        c = CLASS_BY_CODE.get(code)
        if c is not None:
            r, g, b = (v / 255.0 for v in c.colour)
            handles[c.name] = Patch(facecolor=(r, g, b), edgecolor="none")
    handles["occupied"] = Patch(facecolor=(0.08, 0.08, 0.08))
    if (~m.layers.observed).any():
        handles["unobserved (faded)"] = Patch(facecolor=(0.75, 0.75, 0.75), hatch="")
    _draw_landmarks(ax, m, handles)
    if align not in ALIGNMENTS:
        raise PlotError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    _draw_trajectories(ax, m, truth, handles, align)
    _frame(ax, m, "terrain, occupancy and landmarks")
    return handles


def draw_path(ax: Any, result: PathResult, handles: dict[str, Any] | None = None) -> None:
    """A found path as a white line with a black casing (start o, goal *)."""
    from matplotlib.lines import Line2D

    if not result.found:
        return
    p = result.points
    ax.plot(p[:, 0], p[:, 1], color="black", linewidth=4.2, zorder=9, solid_capstyle="round")
    ax.plot(p[:, 0], p[:, 1], color="white", linewidth=2.0, zorder=10, solid_capstyle="round")
    ax.scatter(p[:1, 0], p[:1, 1], marker="o", s=40, c="white", edgecolors="black", zorder=11)
    ax.scatter(p[-1:, 0], p[-1:, 1], marker="*", s=160, c="white", edgecolors="black", zorder=11)
    if handles is not None:
        label = f"path for {result.platform}: {result.length:.1f} m"
        handles[label] = Line2D(
            [],
            [],
            color="white",
            linewidth=2.0,
            path_effects=_casing(),
            marker="*",
            markersize=9,
            markeredgecolor="black",
        )


def _casing() -> list[Any]:
    from matplotlib import patheffects

    return [patheffects.Stroke(linewidth=4.2, foreground="black"), patheffects.Normal()]


def draw_navigability(ax: Any, m: LabelledMap, platform: str) -> dict[str, Any]:
    """Navigability for ``platform`` (paler = less confident) into ``ax``."""
    from matplotlib.patches import Patch

    if platform not in m.layers.navigable:
        raise PlotError(
            f"unknown platform {platform!r} (this map has: {', '.join(m.layers.platforms)})"
        )
    ax.imshow(
        _nav_rgb(m, platform),
        origin="lower",
        extent=m.grid.extent,
        interpolation="nearest",
        zorder=1,
    )
    if len(m.trajectory):
        e = m.trajectory.poses
        ax.plot(e[:, 0], e[:, 1], color=_EST_COLOUR, linewidth=1.0, zorder=3, alpha=0.8)
    nav = m.layers.navigable[platform]
    share = {s: float(np.mean(nav == s)) for s in (NAV_YES, NAV_NO, NAV_UNKNOWN)}
    _frame(
        ax,
        m,
        f"navigable for {platform}: {100 * share[NAV_YES]:.0f}% yes, "
        f"{100 * share[NAV_NO]:.0f}% no, {100 * share[NAV_UNKNOWN]:.0f}% unknown",
    )
    return {
        "navigable": Patch(facecolor=_NAV_RGB[NAV_YES]),
        "not navigable": Patch(facecolor=_NAV_RGB[NAV_NO]),
        "unknown": Patch(facecolor=_NAV_RGB[NAV_UNKNOWN]),
        "paler = less confident": Patch(facecolor=(0.75, 0.88, 0.74)),
    }


def plot_map(
    labelled_map: LabelledMap,
    truth: GroundTruth | None = None,
    *,
    platforms: tuple[str, ...] | None = None,
    ax: Any = None,
    out: str | Path | None = None,
    title: str | None = None,
    dpi: int = 150,
    align: str = "se2",
    paths: Sequence[PathResult] = (),
) -> Any:
    """The map at a glance: terrain, occupancy, landmarks by kind, trajectories (estimated,
    and true from ``truth``), plus one navigability panel per platform, legends below,
    a scale bar and axes in metres.

    With ``ax`` only the terrain panel is drawn into it (and its figure returned). With
    ``out`` the PNG is written atomically. ``align="se2"`` draws the true trajectory in
    the map's frame (least-squares SE(2) fit of the estimate onto the truth, as ``semslam
    eval``); ``"none"`` draws it as stored (when map and truth share a frame).
    ``paths`` (results of :meth:`MapQuery.path`) are drawn on the terrain panel and on
    their platform's panel; paths not found are skipped.
    """
    if ax is not None:
        handles = draw_terrain(ax, labelled_map, truth, align)
        for r in paths:
            draw_path(ax, r, handles)
        ax.legend(handles.values(), handles.keys(), fontsize=7, loc="upper right")
        fig = ax.figure
        _write(fig, out, dpi)
        return fig
    if platforms is None:  # ground first: the platform most readers ask about
        plats = tuple(sorted(labelled_map.layers.platforms, key=lambda p: (p != "ground", p)))
    else:
        plats = tuple(platforms)
    xmin, xmax, ymin, ymax = labelled_map.grid.extent
    aspect = (ymax - ymin) / max(xmax - xmin, 1e-9)
    panels = 1 + len(plats)
    width = 6.0 * panels if panels <= 3 else 5.0 * panels
    panel_h = min(9.0, (width / panels - 0.8) * aspect)
    legend_h = 1.2
    fig = _figure(width, panel_h + 1.4 + legend_h)
    grid = fig.add_gridspec(2, panels, height_ratios=[panel_h + 0.5, legend_h])
    axes = [fig.add_subplot(grid[0, i]) for i in range(panels)]
    keys = [fig.add_subplot(grid[1, i]) for i in range(panels)]
    drawn = [draw_terrain(axes[0], labelled_map, truth, align)]
    drawn += [draw_navigability(a, labelled_map, p) for a, p in zip(axes[1:], plats, strict=True)]
    for r in paths:
        draw_path(axes[0], r, drawn[0])
        if r.platform in plats:
            i = 1 + plats.index(r.platform)
            draw_path(axes[i], r, drawn[i])
    for key, handles, ncol in zip(keys, drawn, [4] + [2] * len(plats), strict=True):
        key.axis("off")
        key.legend(
            handles.values(),
            handles.keys(),
            loc="upper center",
            ncol=ncol,
            fontsize=8,
            frameon=False,
            handlelength=1.8,
            columnspacing=1.2,
        )
    g = labelled_map.grid
    fig.suptitle(
        title
        or f"labelled map: {g.cols} x {g.rows} cells at {g.resolution:g} m, "
        f"{len(labelled_map.landmarks)} landmarks, {len(labelled_map.trajectory)} poses",
        fontsize=12,
    )
    _write(fig, out, dpi)
    return fig


def plot_errors(
    labelled_map: LabelledMap,
    truth: GroundTruth,
    *,
    out: str | Path | None = None,
    dpi: int = 150,
    align: str = "se2",
) -> Any:
    """Position and heading error of the map's trajectory against the truth over time
    (aligned by timestamps: the truth interpolated at the map's stamps; spatially by
    ``align``, see :func:`trajectory_errors`)."""
    err = trajectory_errors(labelled_map.trajectory, truth.trajectory, align)
    s = err.summary()
    fig = _figure(9.0, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(err.time, err.position, color=_EST_COLOUR, linewidth=1.4)
    top.fill_between(err.time, 0, err.position, color=_EST_COLOUR, alpha=0.15)
    top.axhline(
        s["position_rmse_m"],
        color="black",
        linestyle=":",
        linewidth=1.0,
        label=f"RMSE {s['position_rmse_m']:.3f} m",
    )
    top.set_ylabel("position error [m]")
    top.set_ylim(bottom=0)
    top.legend(loc="upper left", fontsize=9)
    top.set_title(
        f"trajectory error vs truth ({'after SE(2) alignment' if align == 'se2' else 'no alignment'}): "
        f"{len(err.time)} poses, "
        f"max {s['position_max_m']:.3f} m, max |heading| "
        f"{math.degrees(s['heading_max_rad']):.2f} deg",
        fontsize=11,
        loc="left",
    )
    deg = np.degrees(err.heading)
    bottom.plot(err.time, deg, color="#c2185b", linewidth=1.4)
    bottom.axhline(0.0, color="black", linewidth=0.6)
    rmse_deg = math.degrees(s["heading_rmse_rad"])
    bottom.axhspan(
        -rmse_deg, rmse_deg, color="#c2185b", alpha=0.12, label=f"+-RMSE {rmse_deg:.2f} deg"
    )
    bottom.set_ylabel("heading error [deg]")
    bottom.set_xlabel("time [s]")
    bottom.legend(loc="upper left", fontsize=9)
    for a in (top, bottom):
        a.grid(True, alpha=0.3)
        a.set_xlim(err.time[0], err.time[-1] if err.time[-1] > err.time[0] else err.time[0] + 1)
    _write(fig, out, dpi)
    return fig
