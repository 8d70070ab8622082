"""Options of the back-ends, data association and map layers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True, slots=True)
class NoiseConfig:
    #: odometry noise per metre travelled (x, y) and per radian turned
    odom_trans_sigma: float = 0.02
    odom_rot_sigma: float = 0.01
    range_sigma: float = 0.05
    bearing_sigma: float = 0.01
    line_rho_sigma: float = 0.03
    line_alpha_sigma: float = 0.01
    visual_bearing_sigma: float = 0.005


@dataclass(frozen=True, slots=True)
class AssociationConfig:
    #: "auto": Mahalanobis nearest neighbour + JCBB; "known": identities from the input
    mode: Literal["auto", "known"] = "auto"
    #: chi-square gate probability
    gate_probability: float = 0.99
    #: a tentative landmark is confirmed after this many sightings
    confirm_after: int = 3
    #: tentative landmarks not confirmed within this many scans are pruned
    prune_after: int = 10


@dataclass(frozen=True, slots=True)
class BackendConfig:
    name: Literal["isam2", "batch", "ekf", "fastslam"] = "isam2"
    robust_kernel: Literal["none", "huber", "cauchy"] = "huber"
    robust_threshold: float = 1.345
    particles: int = 100
    noise: NoiseConfig = field(default_factory=NoiseConfig)


@dataclass(frozen=True, slots=True)
class LayersConfig:
    resolution: float = 0.1
    #: log-odds added for a hit and for a pass-through
    log_odds_hit: float = 0.85
    log_odds_miss: float = -0.4
    log_odds_min: float = -4.0
    log_odds_max: float = 4.0
    #: optional rules file (TOML); empty means the built-in default rules
    rules_file: str = ""
    classifier: Literal["rules", "onnx"] = "rules"


@dataclass(frozen=True, slots=True)
class MappingConfig:
    backend: BackendConfig = field(default_factory=BackendConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    layers: LayersConfig = field(default_factory=LayersConfig)
