"""perception.regions: rule-based (TOML) and learned (ONNX) classification of cells.

``classify(cues, rules=None, platforms=None) -> Classification`` evaluates ordered rules
over a ``semslam.core.cues.CellCues`` stack; ``classify_onnx(cues, model=None)`` runs the
shipped classifier instead (onnxruntime is imported only when it is called).
"""

from perception.regions.engine import classify
from perception.regions.learned import classify_onnx, model_path
from perception.regions.platforms import AERIAL, GROUND, PlatformProfile
from perception.regions.rules import RulesError, RuleSet, load_rules, parse_rules
from semslam.core.cues import CellCues, Classification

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
    "run_classifier",
]


def run_classifier(
    cues: CellCues, classifier: str = "rules", rules_file: str = "", model_file: str = ""
) -> Classification:
    """Dispatch on ``LayersConfig.classifier``: ``"rules"`` (``rules_file``, empty: the
    default rules) or ``"onnx"`` (``model_file``, empty: the shipped model)."""
    if classifier == "rules":
        return classify(cues, load_rules(rules_file or None))
    if classifier == "onnx":
        return classify_onnx(cues, model_file or None)
    raise RulesError(f"unknown classifier {classifier!r} (expected 'rules' or 'onnx')")
