"""Assemble ``SemanticLayers`` from the cue stack and its classification."""

from __future__ import annotations

from mapping.errors import MappingError
from semslam.core.cues import P_OCCUPIED, CellCues, Classification
from semslam.core.labelled_map import SemanticLayers


def assemble_layers(cues: CellCues, classification: Classification) -> SemanticLayers:
    """``SemanticLayers`` over ``cues.grid``: occupancy and observed from the cues,
    terrain, navigability, confidences and the deciding rule from ``classification``."""
    if classification.grid != cues.grid:
        raise MappingError(
            f"assemble_layers: classification grid {classification.grid} differs from cues grid {cues.grid}"
        )
    return SemanticLayers(
        grid=cues.grid,
        occupancy=cues.scalars[P_OCCUPIED],
        observed=cues.observed,
        terrain=classification.terrain,
        terrain_confidence=classification.terrain_confidence,
        navigable=dict(classification.navigable),
        navigable_confidence=dict(classification.navigable_confidence),
        rule=classification.rule,
        rule_names=classification.rule_names,
    )
