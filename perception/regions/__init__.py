"""perception.regions: rule-based (TOML) and learned (ONNX) classification of cells.

``classify(cues, rules=None, platforms=None) -> Classification`` evaluates ordered rules
over a ``semslam.core.cues.CellCues`` stack; ``classify_onnx(cues, model=None)`` runs the
shipped classifier instead (onnxruntime is imported only when it is called).
"""

from perception.regions.engine import classify
from perception.regions.learned import classify_onnx, model_path
from perception.regions.platforms import AERIAL, GROUND, PlatformProfile
from perception.regions.rules import RulesError, RuleSet, load_rules, parse_rules

__all__ = [
    "AERIAL",
    "GROUND",
    "PlatformProfile",
    "RuleSet",
    "RulesError",
    "classify",
    "classify_onnx",
    "load_rules",
    "model_path",
    "parse_rules",
]
