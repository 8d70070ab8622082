"""Platform profiles: what a robot can traverse (ground) or fly over (aerial)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from semslam.core.classes import CLASS_BY_NAME

PlatformKind = Literal["ground", "aerial"]

#: numeric attributes a rule may reference as ``platform.<name>``
NUMERIC_ATTRIBUTES: tuple[str, ...] = (
    "radius",
    "max_step",
    "max_slope",
    "altitude_min",
    "altitude_max",
)
#: class-list attributes a rule may reference as ``class in platform.<name>``
CLASS_ATTRIBUTES: tuple[str, ...] = ("allowed_classes", "no_fly_classes")


@dataclass(frozen=True, slots=True)
class PlatformProfile:
    """One platform. Ground: ``radius`` (m), ``max_step`` (m), ``max_slope`` (rad),
    ``allowed_classes``. Aerial: altitude band ``altitude_min``..``altitude_max`` (m) and
    ``no_fly_classes``. Unused attributes keep their neutral defaults."""

    name: str
    kind: PlatformKind
    radius: float = 0.0
    max_step: float = math.inf
    max_slope: float = math.inf
    allowed_classes: tuple[str, ...] = ()
    altitude_min: float = 0.0
    altitude_max: float = math.inf
    no_fly_classes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"platform name must be a word, got {self.name!r}")
        if self.kind not in ("ground", "aerial"):
            raise ValueError(
                f"platform {self.name}: kind must be ground or aerial, got {self.kind!r}"
            )
        for attr in NUMERIC_ATTRIBUTES:
            v = float(getattr(self, attr))
            if math.isnan(v) or v < 0:
                raise ValueError(f"platform {self.name}: {attr} must be >= 0, got {v}")
            object.__setattr__(self, attr, v)
        if self.altitude_min > self.altitude_max:
            raise ValueError(
                f"platform {self.name}: altitude band {self.altitude_min}..{self.altitude_max} is empty"
            )
        for attr in CLASS_ATTRIBUTES:
            values = tuple(getattr(self, attr))
            for c in values:
                if c not in CLASS_BY_NAME:
                    raise ValueError(
                        f"platform {self.name}: unknown terrain class {c!r} in {attr} "
                        f"(known: {', '.join(CLASS_BY_NAME)})"
                    )
            object.__setattr__(self, attr, values)

    def numeric(self, attr: str) -> float:
        if attr not in NUMERIC_ATTRIBUTES:
            raise KeyError(attr)
        return float(getattr(self, attr))

    def classes(self, attr: str) -> tuple[str, ...]:
        if attr not in CLASS_ATTRIBUTES:
            raise KeyError(attr)
        return tuple(getattr(self, attr))


#: the default profiles (also written in default_rules.toml)
GROUND = PlatformProfile(
    "ground",
    "ground",
    radius=0.3,
    max_step=0.1,
    max_slope=0.35,
    allowed_classes=("floor", "pavement", "road", "grass", "gravel", "sand"),
)
AERIAL = PlatformProfile("aerial", "aerial", altitude_min=10.0, altitude_max=40.0)
