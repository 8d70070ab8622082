"""Ground + aerial merge on maps built by the pipelines from simulated runs of `park`.

The aerial robot of a seed surveys the area the ground robot of that seed drives; the
two maps share the trees along the ground route. The merge must find the transform
between them, or refuse, never place a map wrongly, and its labels must be as good as
the better input's for each platform on that input's cells.

Alignment bounds (measured 18 Dec, 02:40, main at 6658870: the ground maps of that hour,
the aerial loop filter, the scale-aware merge; docs/bundle.md, section 6): against the
trajectories' truth fits, seed 6: 5.45 cm / 0.004 deg at the aerial map's origin, 4.7 cm
RMS over the aerial map; seed 7: 4.1 cm / 0.11 deg, 2.8 cm; with the ground map's own
scale error left out (``reference_similarity``) seed 6 2.0 cm (2.7 cm RMS), seed 7 3.2
cm (2.5 cm): the figures of 17 Dec, 23:40, when the bounds were 0.10 / 0.08 / 0.05 m.
(At 13:10 on 17 Dec, on the code with the spike surface corrections reverted: 10.5 /
13.5 cm, 2.6 / 5.4 cm without the ground map's scale.) A wrong alignment is metres off,
so these bounds still tell it from a right one.
Short runs (90 s) of seeds whose ground route
passes several trees.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from datasets_synthetic.config import SimulationConfig
from datasets_synthetic.simulate import simulate
from mapping.errors import MappingError
from mapping.layers.metrics import navigable_accuracy
from mapping.merge import merge_maps
from mapping.merge.evaluate import alignment_errors
from semslam.core.labelled_map import LabelledMap, SemanticLayers
from semslam.core.records import Trajectory
from semslam.core.run import Run
from semslam.core.se2 import Pose2
from semslam.evaluation import ate
from semslam.facade import map_from_run

DURATION_S = 90.0
SEEDS = (6, 7)
#: bounds (m): against the trajectories' truth fits (at the aerial map's origin, RMS over
#: it), and with the ground map's own scale error left out (both)
TRANS, DISP, OWN = 0.08, 0.06, 0.04


@functools.cache
def _maps(seed: int) -> tuple[LabelledMap, Run, LabelledMap, Run]:
    ground = simulate("park", "ground", DURATION_S, seed, SimulationConfig(camera=False))
    aerial = simulate("park", "aerial", DURATION_S, seed)
    assert ground.truth is not None and aerial.truth is not None
    return map_from_run(ground).map, ground, map_from_run(aerial).map, aerial


def _truth(run: Run) -> Trajectory:
    assert run.truth is not None
    return run.truth.trajectory


def _accuracy(m: LabelledMap, layers: SemanticLayers, run: Run) -> dict[str, float]:
    """Navigability accuracy of ``layers`` (in ``m``'s frame) against ``run``'s truth."""
    assert run.truth is not None
    _, _, t = ate(m.trajectory, run.truth.trajectory)
    return navigable_accuracy(layers, run.truth.grid, run.truth.navigable, (t.x, t.y, t.theta))


def _only(
    layers: SemanticLayers, m: LabelledMap, merged_from_m: Pose2, scale: float = 1.0
) -> SemanticLayers:
    """``layers`` (the merge's) restricted to the cells ``m`` observed (``m`` lands at
    ``merged_from_m(scale * p)``)."""
    g = layers.grid
    xs, ys = g.cell_centres()
    centres = np.stack([xs.ravel(), ys.ravel()], axis=1)
    p = merged_from_m.inverse().transform_points(centres) / scale
    cells = m.grid.world_to_cell(p)
    ok = m.grid.contains(cells)
    seen = np.zeros(p.shape[0], bool)
    seen[ok] = m.layers.observed[cells[ok, 0], cells[ok, 1]]
    return SemanticLayers(
        g,
        layers.occupancy,
        layers.observed & seen.reshape(g.shape),
        layers.terrain,
        layers.terrain_confidence,
        layers.navigable,
        layers.navigable_confidence,
        layers.rule,
        layers.rule_names,
    )


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_ground_and_aerial_maps_of_park_merge_within_the_measured_bounds(seed: int) -> None:
    gmap, grun, amap, arun = _maps(seed)
    merged = merge_maps([gmap, amap])
    truths = [_truth(grun), _truth(arun)]
    err = alignment_errors(merged, [gmap, amap], truths)[0]
    assert err.translation_m <= TRANS and err.displacement_m <= DISP
    assert err.rotation_deg <= 0.5
    own = alignment_errors(merged, [gmap, amap], truths, reference_similarity=True)[0]
    assert own.translation_m <= OWN and own.displacement_m <= OWN
    entry = next(e for e in merged.provenance["inputs"] if e["input_index"] == 1)
    assert entry["matched_landmarks"] >= 5


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_merged_navigability_is_as_good_as_the_better_input_per_platform(seed: int) -> None:
    """Ground layer on the ground map's cells, aerial layer on the aerial map's: the
    merge's labels equal or beat the input of that platform (the aerial map's canopy
    discs do not block the ground robot where its lidar saw free space)."""
    gmap, grun, amap, arun = _maps(seed)
    merged = merge_maps([gmap, amap])
    entry = next(e for e in merged.provenance["inputs"] if e["input_index"] == 1)
    moved = Pose2.from_array(entry["merged_from_input"])
    ground_in = _accuracy(gmap, gmap.layers, grun)["ground"]
    ground_out = _accuracy(merged, _only(merged.layers, gmap, Pose2.identity()), grun)["ground"]
    assert ground_out >= ground_in - 0.002
    # the aerial map scored through its own trajectory fit, the merge through the ground
    # map's and the merge transform: the same labels, looked up a few cm apart
    aerial_in = _accuracy(amap, amap.layers, arun)["aerial"]
    on_aerial = _only(merged.layers, amap, moved, float(entry["scale"]))
    aerial_out = _accuracy(merged, on_aerial, grun)["aerial"]
    assert aerial_out >= aerial_in - 0.003


@pytest.mark.slow
def test_maps_of_different_places_are_refused_or_placed_correctly() -> None:
    """The ground map of one seed against the aerial map of another: they may share no
    tree; the merge then refuses, and if it aligns them the transform must be right."""
    g6, r6, _, _ = _maps(SEEDS[0])
    _, _, a7, r7 = _maps(SEEDS[1])
    try:
        merged = merge_maps([g6, a7])
    except MappingError as err:
        assert "align" in str(err)
        return
    e = alignment_errors(merged, [g6, a7], [_truth(r6), _truth(r7)])[0]
    assert e.translation_m <= 0.25 and e.rotation_deg <= 0.5
