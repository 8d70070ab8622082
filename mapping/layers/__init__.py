"""mapping.layers: the occupancy grid, per-cell evidence fusion, region polygons and the
assembly of ``SemanticLayers``.

Pipeline (the facade wires it; classification lives in ``perception.regions``)::

    occ = build_occupancy(poses, scans, lidar_spec, config)      # or SubmapOccupancy
    cues = build_cues(occ, config, image_cues, landmarks)        # -> core.cues.CellCues
    classification = perception.regions.classify(cues)           # -> core.cues.Classification
    layers = assemble_layers(cues, classification)               # -> SemanticLayers
    regions = regions_from_layers(layers)                        # -> list[Region]
"""

from mapping.layers.assemble import assemble_layers
from mapping.layers.evidence import build_cues, cues_from_truth, fuse_image_cues, obstacle_distance
from mapping.layers.metrics import (
    class_iou,
    false_navigable_rate,
    navigable_accuracy,
    navigable_coverage,
    resample_to,
    terrain_confusion,
    terrain_miou,
)
from mapping.layers.occupancy import (
    OccupancyGrid,
    SubmapOccupancy,
    TiledLogOdds,
    build_occupancy,
    cast_scan,
)
from mapping.layers.regions import Region, regions_from_layers

__all__ = [
    "OccupancyGrid",
    "Region",
    "SubmapOccupancy",
    "TiledLogOdds",
    "assemble_layers",
    "build_cues",
    "build_occupancy",
    "cast_scan",
    "class_iou",
    "cues_from_truth",
    "false_navigable_rate",
    "fuse_image_cues",
    "navigable_accuracy",
    "navigable_coverage",
    "obstacle_distance",
    "regions_from_layers",
    "resample_to",
    "terrain_confusion",
    "terrain_miou",
]
