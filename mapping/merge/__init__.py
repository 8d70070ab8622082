"""Merging labelled maps from several robots (ground and aerial) into one shared map.

:func:`merge_maps` aligns maps with an unknown relative pose by class-consistent RANSAC
over landmark pairs, refines by joint least squares over matched landmarks, fuses the
semantic layers by confidence and records each input's transform in the provenance.
"""

from mapping.merge.merge import MergeConfig, align_maps, merge_maps

__all__ = ["MergeConfig", "align_maps", "merge_maps"]
