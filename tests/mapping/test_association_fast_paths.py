"""The associator's shortcuts give exactly what the plain computations give: the cached
trunk radii (``SurfaceRadii.radii``) against ``SurfaceRadii.radius`` of each id, the lone-gate
components of ``_assign`` against the breadth-first search over every observation, the
anchor table against its rows, and the sightings placed in the world all at once against
one row at a time. The run-level checks compare whole runs bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.association import Associator, _Anchors, lines_to_world, points_to_world
from mapping.models import SurfaceRadii
from semslam.config import load_config
from semslam.core.observations import LandmarkKind
from semslam.facade import map_from_run
from tests.conftest import ROOT, shared_data


def _assign_breadth_first(self, prob, compatible, likelihood=None):  # type: ignore[no-untyped-def]
    """``Associator._assign`` as it was before the lone-gate shortcut: every
    observation's component by breadth-first search."""
    m = compatible.shape[0]
    out = np.full(m, -1, np.int64)
    ambiguous = np.zeros(m, bool)
    comp = np.full(m, -1, np.int64)
    n_comp = 0
    for start in range(m):
        if comp[start] >= 0 or not compatible[start].any():
            continue
        stack = [start]
        comp[start] = n_comp
        while stack:
            i = stack.pop()
            for k in np.flatnonzero(compatible[:, compatible[i]].any(axis=1)):
                if comp[k] < 0:
                    comp[k] = n_comp
                    stack.append(int(k))
        n_comp += 1
    for g in range(n_comp):
        obs = np.flatnonzero(comp == g)
        cands = np.flatnonzero(compatible[obs].any(axis=0))
        if obs.size == 1 and cands.size == 1:
            out[obs[0]] = cands[0]
            continue
        if obs.size == 1 and likelihood is not None:
            lik = likelihood[obs[0], cands]
            best = int(np.argmax(lik))
            rival = np.linalg.norm(prob.state[cands] - prob.state[cands[best]], axis=1)
            rival = np.where(rival > 1.0, lik, 0.0)
            post = lik[best] / (self.config.new_point_density + lik[best] + rival.sum())
            if post < self.config.min_association_probability:
                ambiguous[obs[0]] = True
                self._counts["ambiguous"] += 1
                continue
            out[obs[0]] = cands[best]
            continue
        if obs.size > 12:
            self._greedy(prob, compatible, obs, out)
            continue
        self._counts["jcbb_sets"] += 1
        for i, j in self._jcbb(prob, compatible, obs):
            out[i] = j
    return out, ambiguous


def _radii_uncached(self, ids):  # type: ignore[no-untyped-def]
    """``SurfaceRadii.radii`` without its memo: :meth:`radius` of each id."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    return np.array([self.radius(int(i)) if i >= 0 else 0.0 for i in ids.tolist()])


def test_anchor_table_grows_and_keeps_every_row() -> None:
    table = _Anchors()
    rng = np.random.default_rng(3)
    rows = []
    for step in range(700):  # past two doublings of the initial 256 rows
        dr, cov, jb, w = (
            rng.normal(size=3),
            rng.normal(size=(3, 3)),
            rng.normal(size=3),
            rng.normal(size=(2, 2)),
        )
        assert table.add(step, dr, cov, jb, w) == step
        rows.append(np.concatenate([dr, cov.ravel(), jb, w.ravel()]))
    assert table.rows[:700].tobytes() == np.array(rows).tobytes()
    assert table.steps[:700].tolist() == list(range(700))
    table.set_of(5000, 17)  # an id beyond the lookup's size
    table.set_of(3, 4)
    assert table.of(np.array([3, 5000, 4, 99999, -1])).tolist() == [4, 17, -1, -1, -1]


def test_sightings_in_the_world_at_once_are_row_for_row_the_same_numbers() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 30))
        pose = rng.normal(size=3) * 50.0
        a = rng.normal(size=(3, 3))
        pose_cov = a @ a.T * rng.uniform(1e-4, 10.0)
        z = np.stack([rng.uniform(0.0, 80.0, n), rng.uniform(-3.0, 3.0, n)], 1)
        b = rng.normal(size=(n, 2, 2))
        r_cov = b @ b.transpose(0, 2, 1) * 1e-3
        for to_world in (points_to_world, lines_to_world):
            w_all, c_all = to_world(pose, pose_cov, z, r_cov)
            for i in range(n):
                w, c = to_world(pose, pose_cov, z[i : i + 1], r_cov[i : i + 1])
                assert w.tobytes() == w_all[i : i + 1].tobytes()
                assert c.tobytes() == c_all[i : i + 1].tobytes()


def test_cached_radii_follow_the_recorded_cylinders_merges_and_centred_spikes() -> None:
    radii = SurfaceRadii(0.2)
    rng = np.random.default_rng(1)
    cyl, spike = int(LandmarkKind.CYLINDER), int(LandmarkKind.SPIKE)
    ids = np.arange(40)
    for step in range(300):
        rows = int(rng.integers(1, 8))
        labels = rng.integers(-1, 40, rows)
        kinds = rng.choice([cyl, spike], rows)
        rad = np.where(kinds == cyl, rng.uniform(0.05, 1.3, rows), 0.0)
        if step == 250:  # an extractor that centres spikes: every radius is 0 from then on
            kinds[0], rad[0] = spike, 0.3
        radii.record(labels, kinds, rad)
        if step % 17 == 0:
            src, dst = (int(v) for v in rng.choice(40, 2, replace=False))
            radii.merge(src, dst)
        ask = rng.choice(np.arange(-2, 45), 15)  # unknown and negative ids too
        assert radii.radii(ask).tobytes() == _radii_uncached(radii, ask).tobytes()
        if step == 200:  # means of cylinder sightings, the prior, and 0 for mis-fits
            got = set(radii.radii(ids).tolist())
            assert 0.2 in got and 0.0 in got and len(got) > 5
    assert not radii.radii(ids).any()  # centred


@pytest.fixture(scope="module")
def park_run():  # type: ignore[no-untyped-def]
    from datasets_synthetic import simulate
    from datasets_synthetic.config import SimulationConfig

    return simulate("park", "ground", 60.0, 2, SimulationConfig(camera=False))


@pytest.fixture(scope="module")
def victoria_park_run():  # type: ignore[no-untyped-def]
    """Victoria Park's first 60 s: long-range spikes on the trunks' surfaces, contested
    tentatives, shared gates."""
    from semslam.inputs import load_input_run
    from semslam.logs.slice import first_seconds

    path = shared_data("victoria_park", "victoria_park_ascii.zip")
    return first_seconds(load_input_run(path, "victoria-park"), 60.0)


def _result(run, config):  # type: ignore[no-untyped-def]
    m = map_from_run(run, config).map
    return (
        m.trajectory.poses.tobytes(),
        np.asarray(m.landmarks.ids).tobytes(),
        np.asarray(m.landmarks.xy).tobytes(),
        np.asarray(m.landmarks.covariance).tobytes(),
    )


def _same_with_the_plain_computations(run, config, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    fast = _result(run, config)
    with monkeypatch.context() as m:
        m.setattr(Associator, "_assign", _assign_breadth_first)
        m.setattr(SurfaceRadii, "radii", _radii_uncached)
        plain = _result(run, config)
    assert fast == plain


@pytest.mark.slow
def test_park_is_bit_for_bit_the_same_with_the_plain_computations(park_run, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    _same_with_the_plain_computations(park_run, load_config(None), monkeypatch)


@pytest.mark.slow
def test_victoria_park_is_bit_for_bit_the_same_with_the_plain_computations(
    victoria_park_run, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    config = load_config(ROOT / "configs" / "victoria_park.toml")
    _same_with_the_plain_computations(victoria_park_run, config, monkeypatch)
