"""Spike sightings are on a trunk's surface; point landmarks are trunk centres."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.backend import Belief, LandmarkEstimates
from mapping.config import BackendConfig, GraphConfig
from mapping.errors import MappingError
from mapping.graph.batch import BatchBackend
from mapping.graph.isam2 import Isam2Backend
from mapping.models import SurfaceRadii
from semslam.core.observations import LandmarkKind, PointObservations, RelativePoseMeasurement
from semslam.core.se2 import Pose2

CYL, SPIKE = int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)


def _trunk_sighting(d: np.ndarray, r: float, spike: bool, cov: np.ndarray) -> PointObservations:
    """One sighting of a trunk of radius ``r`` whose centre is at ``d`` from the robot: a
    cylinder (its centre and radius) or a spike (its nearest surface, ``r`` short)."""
    return PointObservations(
        [SPIKE if spike else CYL],
        [np.hypot(*d) - (r if spike else 0.0)],
        [np.arctan2(d[1], d[0])],
        [0.0 if spike else r],
        [cov],
    )


def _belief_of_one_trunk(pose: np.ndarray, tree: np.ndarray) -> Belief:
    """A well-known pose and one cylinder landmark (id 7) at ``tree``."""
    return Belief(
        pose,
        np.eye(3) * 1e-6,
        LandmarkEstimates(
            np.array([7]), np.array([CYL], np.int8), tree[None], np.eye(2)[None] * 1e-4
        ),
    )


def test_spike_ranges_are_lengthened_by_the_mean_radius_of_the_landmarks_cylinder_sightings() -> (
    None
):
    radii = SurfaceRadii()
    # landmark 3 has no cylinder sighting yet: its spike keeps its range
    assert radii.centre_ranges([3], [SPIKE], [2.0], [0.0]).tolist() == [2.0]
    out = radii.centre_ranges(
        [3, 3, 3, 5, -1, 9, 9, 9],
        [CYL, CYL, CYL, SPIKE, SPIKE, CYL, CYL, CYL],
        [4.0, 4.1, 4.0, 3.0, 1.0, 2.0, 2.0, 2.0],
        [0.2, 0.4, 0.3, 0.0, 0.0, 1.5, 1.5, 1.5],
    )
    assert out.tolist() == [4.0, 4.1, 4.0, 3.0, 1.0, 2.0, 2.0, 2.0]  # as measured
    assert radii.radius(3) == pytest.approx(0.3)
    # a 1.5 m "trunk" is a mis-fit: its spikes are left alone
    assert radii.radius(9) == 0.0
    out = radii.centre_ranges([3, 5, 9], [SPIKE, SPIKE, SPIKE], [3.7, 3.0, 1.0], [0.0, 0.0, 0.0])
    assert out == pytest.approx([4.0, 3.0, 1.0])


def test_a_radius_needs_several_cylinder_sightings() -> None:
    radii = SurfaceRadii()
    radii.centre_ranges([1, 1], [CYL, CYL], [3.0, 3.0], [0.3, 0.3])
    assert radii.radius(1) == 0.0
    radii.centre_ranges([1], [CYL], [3.0], [0.3])
    assert radii.radius(1) == pytest.approx(0.3)


@pytest.mark.parametrize("cls", [Isam2Backend, BatchBackend])
def test_graph_back_ends_put_a_trunk_seen_by_spikes_at_its_centre(cls: type) -> None:
    # a 0.3 m trunk at (4, 2): three cylinder sightings (its centre, radius 0.3), then
    # spikes (its nearest surface, 0.3 m short); odometry is exact and tight
    tree, r = np.array([4.0, 2.0]), 0.3
    odo_cov = np.diag([1e-6, 1e-6, 1e-7])
    found = []
    for correct in (False, True):
        config = BackendConfig(graph=GraphConfig(spike_surface_correction=correct))
        backend = cls(config)
        for k in range(8):
            step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(0.5, 0, 0), odo_cov)
            backend.add_pose(k * 10**9, step)
            d = tree - np.array([0.5 * k, 0.0])
            spike = k >= 3
            obs = _trunk_sighting(d, r, spike, np.diag([0.01**2, 0.001**2]))
            backend.add_point_sightings(k, [7], obs)
            backend.update()
        backend.finish()
        found.append(np.linalg.norm(backend.estimate().landmarks.state[0] - tree))
    off, on = found
    assert on < 0.01 < 0.1 < off


def test_the_associator_predicts_a_spike_on_the_trunks_surface() -> None:
    # a mapped 0.3 m trunk at (4, 2) (its centre) whose three cylinder sightings measured
    # the radius; then spikes of it, 0.3 m short of the centre along the same bearing. A
    # prediction at the centre is 6 sigma off in range (a new landmark each time); on the
    # surface it is the same trunk
    from mapping.association import Associator
    from mapping.config import AssociationConfig, NoiseConfig
    from semslam.core.observations import ScanObservations

    tree, r = np.array([4.0, 2.0]), 0.3
    cov = np.diag([0.05**2, 0.01**2])
    assoc = Associator(AssociationConfig(), NoiseConfig(), spike_surface=True)
    plain = Associator(AssociationConfig(), NoiseConfig())  # the centre prediction
    labels, plain_labels = [], []
    for k in range(8):
        pose = np.array([0.5 * k, 0.0, 0.0])
        belief = _belief_of_one_trunk(pose, tree)
        d = tree - pose[:2]
        spike = k >= 3
        obs = _trunk_sighting(d, r, spike, cov)
        assoc.associate(belief, k, ScanObservations(k, obs))
        labels.append(int(assoc.last_point_labels[0]))
        plain.associate(belief, k, ScanObservations(k, obs))
        plain_labels.append(int(plain.last_point_labels[0]))
    assert labels == [7] * 8
    assert assoc.stats()["tentative_created"] == 0
    assert plain_labels[:3] == [7] * 3 and 7 not in plain_labels[3:]
    # a trunk whose radius was never measured keeps the centre prediction: its spike that
    # far short starts a tentative landmark
    fresh = Associator(AssociationConfig(), NoiseConfig(), spike_surface=True)
    pose = np.zeros(3)
    belief = _belief_of_one_trunk(pose, tree)
    d = tree - pose[:2]
    obs = _trunk_sighting(d, r, True, cov)
    fresh.associate(belief, 0, ScanObservations(0, obs))
    assert int(fresh.last_point_labels[0]) != 7


def test_the_associator_predicts_spikes_on_the_surface_only_with_a_correcting_graph() -> None:
    from mapping.association import Associator
    from mapping.config import AssociationConfig

    def surface(backend: BackendConfig) -> bool:
        return Associator.for_backend(AssociationConfig(), backend).spike_surface

    on = GraphConfig(spike_surface_correction=True)
    assert surface(BackendConfig(graph=on))
    assert surface(BackendConfig(name="batch", graph=on))
    assert surface(BackendConfig(name="ekf", graph=on))  # the EKF lengthens them too (44586c4)
    assert not surface(BackendConfig(name="fastslam", graph=on))  # FastSLAM takes them as they are
    assert surface(BackendConfig())  # the default graph lengthens spikes
    off = GraphConfig(spike_surface_correction=False)
    assert not surface(BackendConfig(graph=off))  # a graph that does not lengthen them


def test_a_pole_seen_only_as_spikes_is_placed_at_its_centre_by_the_radius_prior() -> None:
    # a 0.05 m pole, too thin for the cylinder fit: every sighting is a spike on its
    # surface. Taken as radius 0 the landmark sits 0.05 m short of the centre along the
    # rays; the prior radius lengthens the spikes to the centre (the robot drives past it,
    # so the rays come from many directions)
    pole, r = np.array([4.0, 2.0]), 0.05
    odo_cov = np.diag([1e-6, 1e-6, 1e-7])
    found = []
    for prior in (0.0, 0.05):
        backend = Isam2Backend(BackendConfig(graph=GraphConfig(spike_radius_prior=prior)))
        for k in range(8):
            step = None if k == 0 else RelativePoseMeasurement(k - 1, k, Pose2(1.0, 0, 0), odo_cov)
            backend.add_pose(k * 10**9, step)
            d = pole - np.array([1.0 * k, 0.0])
            backend.add_point_sightings(k, [7], _trunk_sighting(d, r, True, np.diag([1e-4, 1e-6])))
            backend.update()
        backend.finish()
        found.append(float(np.linalg.norm(backend.estimate().landmarks.state[0] - pole)))
    without, with_prior = found
    assert with_prior < 0.005 < 0.03 < without
    with pytest.raises(MappingError, match="radius prior"):
        SurfaceRadii(-0.1)
