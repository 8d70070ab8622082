"""Per-cell cue stacks and their classification: what passes between mapping and perception.

``mapping.layers`` fuses lidar geometry, landmarks and image cues into a :class:`CellCues`
record; ``perception.regions`` classifies it into a :class:`Classification`;
``mapping.layers.assemble_layers`` turns both into ``SemanticLayers``. Neither package
imports the other: these records are the whole contract.

Cue names (all rasters ``float32`` over ``grid``, row 0 = minimum y):

- ``p_occupied``: P(occupied) from the log-odds grid (0.5 where nothing is known);
- ``observed``: 1 where any sensor saw the cell (lidar ray, image cue, landmark), else 0;
- ``distance_to_obstacle``: metres from the cell centre to the nearest obstacle
  (``inf`` when there is none);
- ``obstacle_height``: metres, height of the obstacle covering the cell (0: none, NaN: unknown);
- ``step``: metres, largest height step to a neighbour (NaN: unknown);
- ``slope``: radians (NaN: unknown);
- ``terrain_evidence``: total weight of image evidence fused into the cell (0: none);
- ``p_<class>`` for every terrain class of ``TERRAIN_CLASSES`` (``p_grass``, ...): the
  fused terrain class probabilities, stored as one ``(C, rows, cols)`` array.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

from semslam.core.checks import all_finite, as_array
from semslam.core.classes import TERRAIN_CLASSES
from semslam.core.errors import ShapeError
from semslam.core.grid import GridSpec
from semslam.core.types import FloatArray

P_OCCUPIED = "p_occupied"
OBSERVED = "observed"
DISTANCE_TO_OBSTACLE = "distance_to_obstacle"
OBSTACLE_HEIGHT = "obstacle_height"
STEP = "step"
SLOPE = "slope"
TERRAIN_EVIDENCE = "terrain_evidence"

#: scalar cues every CellCues carries; the first three are required, the rest default
REQUIRED_CUES: tuple[str, ...] = (P_OCCUPIED, OBSERVED, DISTANCE_TO_OBSTACLE)
#: optional scalar cues and the value they take when not given
OPTIONAL_CUES: dict[str, float] = {
    OBSTACLE_HEIGHT: float("nan"),
    STEP: float("nan"),
    SLOPE: float("nan"),
    TERRAIN_EVIDENCE: 0.0,
}
SCALAR_CUES: tuple[str, ...] = REQUIRED_CUES + tuple(OPTIONAL_CUES)
#: ``p_<name>`` cue names, in class-code order
CLASS_CUES: tuple[str, ...] = tuple(f"p_{c.name}" for c in TERRAIN_CLASSES)
N_CLASSES = len(TERRAIN_CLASSES)


def adopt_array(
    value: ArrayLike, shape: tuple[int, ...], name: str, dtype: DTypeLike, finite: bool = True
) -> NDArray[np.generic]:
    """``value`` itself when it is already a read-only array of ``dtype`` and ``shape``
    (handed over: the records below are read-only, and a second copy of a whole map's
    rasters is what made the hour's peak; checked for finiteness like the copy), else a
    checked read-only copy (:func:`~semslam.core.checks.as_array`). A read-only broadcast
    view (the uniform terrain prior of a lidar-only map) stays a view."""
    if (
        isinstance(value, np.ndarray)
        and not value.flags.writeable
        and value.dtype == np.dtype(dtype)
        and value.shape == tuple(shape)
    ):
        # a broadcast axis repeats the same numbers: test them once
        distinct = value[tuple(slice(0, 1) if st == 0 else slice(None) for st in value.strides)]
        if finite and value.dtype.kind == "f" and not all_finite(distinct):
            raise ShapeError(f"{name}: contains NaN or inf")
        return value
    return as_array(value, shape, name, dtype=dtype, finite=finite)


def cue_names() -> tuple[str, ...]:
    """Every cue name a :class:`CellCues` answers to."""
    return SCALAR_CUES + CLASS_CUES


@dataclass(frozen=True, slots=True)
class CellCues:
    """The per-cell cue stack over ``grid``.

    ``terrain_probability`` is ``(C, rows, cols)`` with ``C = len(TERRAIN_CLASSES)``, each
    cell summing to 1 (uniform where there is no image evidence); ``scalars`` maps the
    scalar cue names above to ``(rows, cols)`` rasters. Missing optional cues are filled
    with their defaults; unknown names are an error.
    """

    grid: GridSpec
    terrain_probability: NDArray[np.float32]
    scalars: Mapping[str, NDArray[np.float32]]

    def __post_init__(self) -> None:
        shape = self.grid.shape
        tp = adopt_array(
            self.terrain_probability,
            (N_CLASSES, *shape),
            "cues.terrain_probability",
            dtype=np.float32,
        )
        object.__setattr__(self, "terrain_probability", tp)
        unknown = sorted(set(self.scalars) - set(SCALAR_CUES))
        if unknown:
            raise ShapeError(f"cues: unknown cue(s) {unknown} (known: {', '.join(SCALAR_CUES)})")
        missing = [n for n in REQUIRED_CUES if n not in self.scalars]
        if missing:
            raise ShapeError(f"cues: missing required cue(s) {missing}")
        scalars: dict[str, NDArray[np.float32]] = {}
        for name in SCALAR_CUES:
            if name in self.scalars:
                value: ArrayLike = self.scalars[name]
            else:
                value = np.full(shape, OPTIONAL_CUES[name], np.float32)
            # distance may be inf and height/step NaN: only p_occupied/observed must be finite
            finite = name in (P_OCCUPIED, OBSERVED)
            scalars[name] = adopt_array(  # type: ignore[assignment]
                value, shape, f"cues.{name}", dtype=np.float32, finite=finite
            )
        object.__setattr__(self, "scalars", scalars)

    def cue(self, name: str) -> NDArray[np.float32]:
        """The raster of one named cue (scalar or ``p_<class>``)."""
        if name in self.scalars:
            return self.scalars[name]
        if name.startswith("p_") and name in CLASS_CUES:
            return self.terrain_probability[CLASS_CUES.index(name)]
        raise KeyError(f"unknown cue {name!r} (known: {', '.join(cue_names())})")

    @property
    def observed(self) -> NDArray[np.bool_]:
        return self.scalars[OBSERVED] > 0.5


@dataclass(frozen=True, slots=True)
class ImageCues:
    """Generic image evidence in the world frame (ground camera projected to the ground
    plane, or aerial imagery): ``xy`` ``(N, 2)`` points with ``likelihood`` ``(N, C)`` per
    terrain class (any positive scale; rows are normalised when fused) and a ``weight``
    per point (e.g. the camera's confidence or pixel footprint)."""

    xy: FloatArray
    likelihood: NDArray[np.float32]
    weight: FloatArray = field(default_factory=lambda: np.zeros(0))
    #: optional ``(N, 2)`` world xy of the camera that saw each point (empty: unknown);
    #: with it the fusion drops points hidden behind lidar obstacles (a ground camera
    #: projects wall pixels onto the ground beyond the wall)
    origin: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    #: optional ``(N,)`` radius (m) of the ground each point stands for (an image patch's
    #: footprint; empty: a point): the fusion spreads the point over the cells within it
    radius: FloatArray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        xy = as_array(self.xy, (None, 2), "image_cues.xy")
        n = xy.shape[0]
        object.__setattr__(self, "xy", xy)
        lik = as_array(self.likelihood, (n, N_CLASSES), "image_cues.likelihood", dtype=np.float32)
        if lik.size and float(lik.min()) < 0:
            raise ShapeError("image_cues.likelihood: must be non-negative")
        object.__setattr__(self, "likelihood", lik)
        w = np.ones(n) if np.asarray(self.weight).size == 0 and n else self.weight
        object.__setattr__(self, "weight", as_array(w, (n,), "image_cues.weight"))
        o = np.asarray(self.origin, np.float64).reshape(-1, 2)
        if o.shape[0] == 1 and n != 1:
            o = np.repeat(o, n, axis=0)
        if o.shape[0] not in (0, n):
            raise ShapeError(f"image_cues.origin: expected shape (0, 2) or ({n}, 2), got {o.shape}")
        object.__setattr__(self, "origin", as_array(o, (o.shape[0], 2), "image_cues.origin"))
        r = np.asarray(self.radius, np.float64).reshape(-1)
        if r.shape[0] not in (0, n):
            raise ShapeError(f"image_cues.radius: expected shape (0,) or ({n},), got {r.shape}")
        if r.size and float(r.min()) < 0:
            raise ShapeError("image_cues.radius: must be non-negative")
        object.__setattr__(self, "radius", as_array(r, (r.shape[0],), "image_cues.radius"))

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @classmethod
    def from_colour(
        cls,
        xy: ArrayLike,
        rgb: ArrayLike,
        sigma: float = 25.0,
        weight: ArrayLike | None = None,
        origin: ArrayLike | None = None,
        shading: ArrayLike | None = None,
        shading_sigma: float = 0.3,
        radius: ArrayLike | None = None,
    ) -> ImageCues:
        """Colour features (``(N, 3)`` RGB 0..255) to class likelihoods.

        Each class's display colour in ``TERRAIN_CLASSES`` is scaled by the brightness
        that fits the sample best (within 0.35..1.25: shading and texture change the
        brightness, not the hue), the residual scored by an isotropic Gaussian of
        ``sigma``, and the scale by a Gaussian prior around 0.8 (so grey classes that
        differ only in brightness stay apart). ``unknown`` gets no likelihood; a floor
        keeps every class possible.
        """
        c = np.asarray(as_array(rgb, (None, 3), "image_cues.rgb"), np.float64)
        shading = np.full(N_CLASSES, 0.8) if shading is None else np.asarray(shading, np.float64)
        protos = np.array([tc.colour for tc in TERRAIN_CLASSES], np.float64)
        pp = (protos * protos).sum(1)
        scale = np.clip((c @ protos.T) / pp[None, :], 0.35, 1.25)
        resid = c[:, None, :] - scale[:, :, None] * protos[None, :, :]
        d2 = (resid**2).sum(-1)
        logl = -0.5 * d2 / sigma**2 - 0.5 * ((scale - shading[None, :]) / shading_sigma) ** 2
        lik = np.exp(logl - logl.max(axis=1, keepdims=True)) + 1e-4
        lik[:, 0] = 1e-4
        w = np.ones(c.shape[0]) if weight is None else np.asarray(weight, np.float64)
        o = np.zeros((0, 2)) if origin is None else np.asarray(origin, np.float64)
        r = np.zeros(0) if radius is None else np.asarray(radius, np.float64)
        return cls(np.asarray(xy, np.float64), lik.astype(np.float32), w, o, r)


@dataclass(frozen=True, slots=True)
class Classification:
    """Per-cell decisions over ``grid`` (what ``perception.regions.classify`` returns).

    ``terrain``: TERRAIN_CLASSES codes; ``navigable[platform]``: NAV_UNKNOWN / NAV_NO /
    NAV_YES codes of ``semslam.core.labelled_map``; ``decided_by[output]`` (output is
    ``"terrain"`` or a platform name) is the index into ``rules`` of the rule that decided
    that output (-1: none); ``rule`` indexes ``rule_names``, the combined explanation
    ``"terrain=<rule>; <platform>=<rule>; ..."`` of each cell (-1: none).
    """

    grid: GridSpec
    terrain: NDArray[np.uint8]
    terrain_confidence: NDArray[np.float32]
    navigable: Mapping[str, NDArray[np.int8]]
    navigable_confidence: Mapping[str, NDArray[np.float32]]
    rules: tuple[str, ...]
    decided_by: Mapping[str, NDArray[np.int16]]
    rule: NDArray[np.int16]
    rule_names: tuple[str, ...]

    def __post_init__(self) -> None:
        shape = self.grid.shape
        object.__setattr__(
            self, "terrain", adopt_array(self.terrain, shape, "classification.terrain", np.uint8)
        )
        object.__setattr__(
            self,
            "terrain_confidence",
            adopt_array(
                self.terrain_confidence, shape, "classification.terrain_confidence", np.float32
            ),
        )
        if set(self.navigable) != set(self.navigable_confidence):
            raise ShapeError("classification: navigable and its confidence name other platforms")
        object.__setattr__(
            self,
            "navigable",
            {
                p: adopt_array(v, shape, f"classification.navigable.{p}", np.int8)
                for p, v in self.navigable.items()
            },
        )
        object.__setattr__(
            self,
            "navigable_confidence",
            {
                p: adopt_array(v, shape, f"classification.navigable_confidence.{p}", np.float32)
                for p, v in self.navigable_confidence.items()
            },
        )
        object.__setattr__(
            self,
            "decided_by",
            {
                k: adopt_array(v, shape, f"classification.decided_by.{k}", np.int16)
                for k, v in self.decided_by.items()
            },
        )
        rule = adopt_array(self.rule, shape, "classification.rule", np.int16)
        if rule.size and int(rule.max()) >= len(self.rule_names):
            raise ShapeError("classification.rule: index beyond rule_names")
        object.__setattr__(self, "rule", rule)
        object.__setattr__(self, "rules", tuple(self.rules))
        object.__setattr__(self, "rule_names", tuple(self.rule_names))

    @property
    def platforms(self) -> tuple[str, ...]:
        return tuple(sorted(self.navigable))
