"""Ground + aerial merge on maps built by the pipelines from simulated runs of `park`.

The aerial robot of a seed surveys the area the ground robot of that seed drives; the
two maps share the trees along the ground route. The merge must find the transform
between them, or refuse, never place a map wrongly. Short runs (90 s) of seeds whose
ground route passes several trees.

The bounds are what the pipeline-built maps give today, not issue 8's target (5 cm):
measured (commit of this test) seed 6: 11.5 cm, 0.07 deg at the aerial map's origin,
6.9 cm RMS over the aerial map; seed 7: 15.1 cm, 0.21 deg, 9.5 cm. A wrong alignment is
metres off, so these bounds still tell a right merge from a wrong one.
"""

from __future__ import annotations

import functools

import pytest

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.simulate import simulate
from mapping.errors import MappingError
from mapping.merge import merge_maps
from mapping.merge.evaluate import alignment_errors
from semslam.core.labelled_map import LabelledMap
from semslam.core.records import Trajectory
from semslam.facade import map_from_run

DURATION_S = 90.0
SEEDS = (6, 7)


@functools.cache
def _maps(seed: int) -> tuple[LabelledMap, Trajectory, LabelledMap, Trajectory]:
    ground = simulate("park", "ground", DURATION_S, seed, SimulationConfig(camera=False))
    aerial = simulate("park", "aerial", DURATION_S, seed)
    assert ground.truth is not None and aerial.truth is not None
    return (
        map_from_run(ground).map,
        ground.truth.trajectory,
        map_from_run(aerial).map,
        aerial.truth.trajectory,
    )


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_ground_and_aerial_maps_of_park_merge_within_the_measured_bounds(seed: int) -> None:
    gmap, gtruth, amap, atruth = _maps(seed)
    merged = merge_maps([gmap, amap])
    err = alignment_errors(merged, [gmap, amap], [gtruth, atruth])[0]
    assert err.translation_m <= 0.25
    assert err.displacement_m <= 0.15
    assert err.rotation_deg <= 0.5
    entry = next(e for e in merged.provenance["inputs"] if e["input_index"] == 1)
    assert entry["matched_landmarks"] >= 5


@pytest.mark.slow
def test_maps_of_different_places_are_refused_or_placed_correctly() -> None:
    """The ground map of one seed against the aerial map of another: they may share no
    tree; the merge then refuses, and if it aligns them the transform must be right."""
    g6, t6, _, _ = _maps(SEEDS[0])
    _, _, a7, t7 = _maps(SEEDS[1])
    try:
        merged = merge_maps([g6, a7])
    except MappingError as err:
        assert "align" in str(err)
        return
    e = alignment_errors(merged, [g6, a7], [t6, t7])[0]
    assert e.translation_m <= 0.25 and e.rotation_deg <= 0.5
