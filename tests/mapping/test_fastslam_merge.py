"""FastSLAM's duplicate merging after the smoothing (``FastSlamConfig.merge_duplicates``):
landmarks that are one object mapped twice become one, a look-alike does not.

The scenario is the test loop without walls and with drifting wheels (0.1 m per m), so
the smoother's uncertainty of the start's landmarks relative to their revisit is tens
of centimetres, and the filter is given identities: the start's landmarks get a second
identity on the revisit (a duplicate the filter cannot associate, as FastSLAM's particles
do after a long exploration). One FastSLAM run of the loop (30 particles) costs about
1.4 s CPU."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mapping.config import BackendConfig, FastSlamConfig, GraphConfig
from mapping.fastslam import FastSlam
from semslam.core.observations import PointObservations, ScanObservations
from semslam.core.se2 import wrap_angle
from tests.mapping.worlds import LandmarkWorld, ate_rmse, make_world, run_filter

#: identities given to the revisit's sightings of a start landmark, and of a look-alike
SECOND = 10_000
LOOK_ALIKE = 20_000


def _world() -> tuple[LandmarkWorld, int, list[int]]:
    """The loop, the keyframe the revisit starts at, and the landmarks seen at the start
    and again from there."""
    world = make_world(0, wheel_sigma_per_m=0.1, walls=False)
    revisit = int(0.97 * world.n_poses)
    start = set(np.concatenate(world.point_truth[:15]).tolist()) - {-1}
    again = set(np.concatenate(world.point_truth[revisit:]).tolist())
    return world, revisit, sorted(start & again)


def _relabel(
    world: LandmarkWorld,
    revisit: int,
    twice: list[int],
    look_alike: int | None = None,
    unseen: tuple[int, ...] = (),
    offset: tuple[float, float] = (0.0, 1.0),
) -> LandmarkWorld:
    """From keyframe ``revisit`` on, the landmarks ``twice`` seen under a second identity,
    ``look_alike``'s sightings replaced by those of another object ``offset`` from it
    (its own identity, never seen at the start), and the landmarks ``unseen`` not seen."""
    truth = list(world.point_truth)
    scans = list(world.scans)
    for k in range(revisit, world.n_poses):
        t = truth[k].copy()
        t[np.isin(t, twice)] += SECOND
        if look_alike is not None and np.any(t == look_alike):
            rows = np.flatnonzero(t == look_alike)
            pts = scans[k].points
            pose = world.true_poses[k]
            x = world.points[look_alike]
            other = x + np.asarray(offset)
            rng_x, rng_o = (np.hypot(*(p - pose[:2])) for p in (x, other))
            bear_x, bear_o = (math.atan2(p[1] - pose[1], p[0] - pose[0]) for p in (x, other))
            r = pts.range.copy()
            b = pts.bearing.copy()
            r[rows] += rng_o - rng_x  # the same noise, about the other object
            b[rows] = wrap_angle(b[rows] + bear_o - bear_x)
            pts = PointObservations(pts.kind, r, b, pts.radius, pts.covariance)
            scans[k] = ScanObservations(scans[k].stamp, pts, scans[k].lines)
            t[rows] = LOOK_ALIKE
        seen = np.flatnonzero(~np.isin(t, unseen))
        pts = scans[k].points
        pts = PointObservations(
            pts.kind[seen],
            pts.range[seen],
            pts.bearing[seen],
            pts.radius[seen],
            pts.covariance[seen],
        )
        scans[k] = ScanObservations(scans[k].stamp, pts, scans[k].lines)
        truth[k] = t[seen]
    return dataclasses.replace(world, point_truth=tuple(truth), scans=tuple(scans))


def _run(world: LandmarkWorld, merge: bool = True) -> FastSlam:
    cfg = BackendConfig(
        name="fastslam",
        particles=30,
        # the test world's spikes are the landmarks themselves, not a trunk's surface
        graph=GraphConfig(spike_surface_correction=False),
        fastslam=FastSlamConfig(merge_duplicates=merge),
    )
    fs = FastSlam(cfg, seed=0)
    run_filter(world, fs, identities=True)
    fs.finish()
    return fs


def _labels(fs: FastSlam) -> set[int]:
    return {int(i) for pts, _ in fs.sighting_labels().values() for i in pts.tolist()}


def test_the_start_mapped_twice_is_merged_and_the_map_closes_the_loop() -> None:
    world, revisit, twice = _world()
    assert len(twice) >= 3
    relabelled = _relabel(world, revisit, twice)
    merged, plain = _run(relabelled), _run(relabelled, merge=False)
    ids = set(merged.estimate().landmarks.ids.tolist())
    # each start landmark and its second identity are one landmark now, under one of the two
    for lid in twice:
        assert len({lid, lid + SECOND} & ids) == 1
        assert len({lid, lid + SECOND} & _labels(merged)) == 1
    assert merged.estimate().stats["merged_landmarks"] == len(twice)
    # nothing else was merged: every other landmark of the map is still there
    assert len(ids) == len(plain.estimate().landmarks) - len(twice)
    assert ate_rmse(merged.estimate().poses, world.true_poses) < ate_rmse(
        plain.estimate().poses, world.true_poses
    )


def test_a_look_alike_on_the_revisit_is_not_merged_alone_nor_with_true_duplicates() -> None:
    world, revisit, twice = _world()
    odd = twice[1]
    rest = [lid for lid in twice if lid != odd]
    # alone (the other start landmarks not seen again), 1 m from the landmark where the
    # drift leaves its revisit most uncertain: a pair as uncertain as the drift could be
    # any tree, it is not merged (it would be if one pair were constellation enough)
    plain = _run(_relabel(world, revisit, [], look_alike=odd, unseen=tuple(rest)), merge=False)
    lms = plain.estimate().landmarks
    cov = lms.covariance[lms.ids.tolist().index(LOOK_ALIKE)]
    major = np.linalg.eigh(cov)[1][:, -1]
    alone = _relabel(world, revisit, [], odd, tuple(rest), (float(major[0]), float(major[1])))
    fs = _run(alone)
    ids = set(fs.estimate().landmarks.ids.tolist())
    assert {odd, LOOK_ALIKE} <= ids
    assert fs.estimate().stats["merged_landmarks"] == 0
    # with the other start landmarks mapped twice: those merge, the look-alike stays apart
    fs = _run(_relabel(world, revisit, rest, odd, (), (float(major[0]), float(major[1]))))
    ids = set(fs.estimate().landmarks.ids.tolist())
    assert {odd, LOOK_ALIKE} <= ids
    for lid in rest:
        assert len({lid, lid + SECOND} & ids) == 1
