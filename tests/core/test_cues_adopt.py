"""The cue stack and its classification take read-only arrays as they are (a whole map's
rasters are not copied a second time) and copy anything else, read-only either way."""

from __future__ import annotations

import numpy as np
import pytest

from perception.regions import classify
from semslam.core.cues import N_CLASSES, CellCues, Classification
from semslam.core.errors import ShapeError
from semslam.core.grid import GridSpec

GRID = GridSpec(0.1, 0.0, 0.0, 30, 40)


def _scalars(read_only: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(2)
    out = {
        "p_occupied": rng.uniform(0.0, 1.0, GRID.shape).astype(np.float32),
        "observed": (rng.uniform(0.0, 1.0, GRID.shape) > 0.3).astype(np.float32),
        "distance_to_obstacle": rng.uniform(0.0, 3.0, GRID.shape).astype(np.float32),
    }
    for v in out.values():
        v.setflags(write=not read_only)
    return out


def test_read_only_rasters_are_taken_as_they_are_others_are_copied() -> None:
    uniform = np.broadcast_to(np.float32(1.0 / N_CLASSES), (N_CLASSES, *GRID.shape))
    given = _scalars(read_only=True)
    cues = CellCues(GRID, uniform, given)
    # the uniform prior stays a broadcast view: no (classes x cells) array is made
    assert np.shares_memory(cues.terrain_probability, uniform)
    assert cues.terrain_probability.strides == (0, 0, 0)
    assert all(cues.scalars[k] is v for k, v in given.items())
    writable = _scalars(read_only=False)
    copied = CellCues(GRID, uniform, writable)
    for k, v in writable.items():
        assert not np.shares_memory(copied.scalars[k], v)
        np.testing.assert_array_equal(copied.scalars[k], v)
        assert not copied.scalars[k].flags.writeable
    # another dtype is converted (a copy), as before
    as_64 = CellCues(GRID, uniform.astype(np.float64), given)
    assert as_64.terrain_probability.dtype == np.float32


def test_a_read_only_raster_is_still_checked() -> None:
    bad = _scalars(read_only=True)
    nan = bad["p_occupied"].copy()
    nan[3, 4] = np.nan
    nan.setflags(write=False)
    bad["p_occupied"] = nan
    uniform = np.broadcast_to(np.float32(1.0 / N_CLASSES), (N_CLASSES, *GRID.shape))
    with pytest.raises(ShapeError, match=r"cues\.p_occupied: contains NaN"):
        CellCues(GRID, uniform, bad)
    inf_prior = np.broadcast_to(np.float32(np.inf), (N_CLASSES, *GRID.shape))
    with pytest.raises(ShapeError, match="terrain_probability: contains NaN"):
        CellCues(GRID, inf_prior, _scalars(read_only=True))
    wrong = np.broadcast_to(np.float32(0.1), (N_CLASSES, 30, 41))
    with pytest.raises(ShapeError):
        CellCues(GRID, wrong, _scalars(read_only=True))


def test_the_classification_of_adopted_cues_equals_that_of_copied_ones() -> None:
    uniform = np.broadcast_to(np.float32(1.0 / N_CLASSES), (N_CLASSES, *GRID.shape))
    adopted = classify(CellCues(GRID, uniform, _scalars(read_only=True)))
    copied = classify(CellCues(GRID, np.array(uniform), _scalars(read_only=False)))
    assert isinstance(adopted, Classification)
    pairs: list[tuple[np.ndarray, np.ndarray]] = [
        (adopted.terrain, copied.terrain),
        (adopted.terrain_confidence, copied.terrain_confidence),
        (adopted.rule, copied.rule),
        *((adopted.navigable[p], copied.navigable[p]) for p in copied.navigable),
        *(
            (adopted.navigable_confidence[p], copied.navigable_confidence[p])
            for p in copied.navigable
        ),
    ]
    for a, b in pairs:
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
        assert not a.flags.writeable
    assert adopted.rule_names == copied.rule_names
