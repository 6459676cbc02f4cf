"""Every observation kind of the registry (cpsgraph/campaign/kinds.py, cpsgraph/estimation/kinds.py)
through the same checks: its Jacobians against central differences, the graph's factor linearising
to the registry's whitened error, the log and the Gama round trips, Σr = dof, and snooping removing
exactly one row of it.  A new kind added to KINDS is checked here without a new test."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import gtsam
import numpy as np
import pytest

from cpsgraph.campaign import kinds as campaign_kinds
from cpsgraph.campaign.gama import import_gama
from cpsgraph.campaign.gama_export import export_gama
from cpsgraph.campaign.log import CampaignLog, read_log, write_log
from cpsgraph.estimation import factors, kinds, quality
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.snooping import without
from cpsgraph.estimation.solve import solve_built
from cpsgraph.geometry import wrap_angle
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.quality_control import qc_scenario

from helpers import with_hdist

KINDS = kinds.KINDS
IDS = [k.name for k in KINDS]
FRAMES = ("levelled", "instrument")
GAMA = Path(__file__).parent / "data" / "gama"
# the network holding each kind: zoltan's slope distances, directions and zenith angles; gama-local's
# horizontal distances (and directions)
GAMA_NETWORK = {"range": "zoltan-test_3d_dms.gkf", "elevation": "zoltan-test_3d_dms.gkf"}


@pytest.fixture(scope="module")
def campaign() -> SimulatedCampaign:
    return simulate(qc_scenario(11, n_stops=6))


@pytest.fixture(scope="module")
def every_kind(campaign) -> CampaignLog:
    return with_hdist(campaign)


def _pose_and_point(rng: np.random.Generator) -> tuple[gtsam.Pose3, np.ndarray]:
    T = gtsam.Pose3(
        gtsam.Rot3.Ypr(rng.uniform(-math.pi, math.pi), rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)),
        rng.uniform(-20, 20, 3),
    )
    return T, T.translation() + rng.uniform(5, 60, 3) * rng.choice([-1, 1], 3)


def test_registry_facts_are_consistent() -> None:
    assert [k.index for k in KINDS] == list(range(len(KINDS)))
    assert quality.COMPONENTS == campaign_kinds.NAMES == tuple(IDS)
    assert quality.HDISTANCE == campaign_kinds.HDISTANCE.index
    assert {k.name for k in KINDS if k.is_length} == {"range", "hdistance"}
    assert {k.name for k in KINDS if k.depends_on_heights} == {"range", "elevation"}
    assert all(k.unit == ("m" if k.is_length else "rad") for k in KINDS)
    assert all(k.log_column.endswith("_" + k.unit) and k.sigma_column == "sigma_" + k.log_column for k in KINDS)


def test_one_instrument_shot_model() -> None:
    """The quality control's instrument-frame model is the graph's (one function), and on a level
    pose it equals the levelled model in the error and in every column but roll and pitch (which the
    levelled model does not see: the instrument levels itself)."""
    assert quality.instrument_shot_error_and_jacobians is factors.body_shot_error_and_jacobians
    rng = np.random.default_rng(4)
    for _ in range(20):
        _, p = _pose_and_point(rng)
        T = gtsam.Pose3(gtsam.Rot3.Yaw(rng.uniform(-3, 3)), rng.uniform(-9, 9, 3))
        z = rng.normal(size=3) * 0.1
        e_body, H_body, Hp_body = factors.body_shot_error_and_jacobians(T, p, z)
        e_level, H_level, Hp_level = factors.shot_error_and_jacobians(T, p, z)
        np.testing.assert_allclose(e_body, e_level, atol=1e-12)
        np.testing.assert_allclose(H_body[:, 2:], H_level[:, 2:], atol=1e-12)
        np.testing.assert_allclose(Hp_body, Hp_level, atol=1e-12)


@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_jacobians_match_central_differences(entry, frame) -> None:
    rng = np.random.default_rng(entry.index + 10)
    for _ in range(10):
        T, p = _pose_and_point(rng)
        measured = np.full(len(KINDS), np.nan)
        measured[entry.index] = rng.uniform(0.1, 1.0)
        rows = [entry.index]

        def err(T_: gtsam.Pose3, p_: np.ndarray, z: np.ndarray = measured, rows: list[int] = rows) -> np.ndarray:
            return kinds.error_and_jacobians(frame, T_, p_, p_, z, rows)[0]

        e, H_pose, H_point = kinds.error_and_jacobians(frame, T, p, p, measured, rows)
        numeric_pose = np.column_stack(
            [wrap_angle(err(T.retract(d), p) - err(T.retract(-d), p)) / 2e-6 for d in np.eye(6) * 1e-6]
        )
        numeric_point = np.column_stack([wrap_angle(err(T, p + d) - err(T, p - d)) / 2e-6 for d in np.eye(3) * 1e-6])
        np.testing.assert_allclose(H_pose, numeric_pose, atol=1e-6)
        np.testing.assert_allclose(H_point, numeric_point, atol=1e-6)


def _only(log: CampaignLog, shot: int, entry: campaign_kinds.Kind) -> CampaignLog:
    """The log with shot ``shot`` measuring ``entry`` alone (its other kinds NaN)."""
    for other in KINDS:
        if other is not entry:
            log = other.with_value(log, shot, np.nan)
    return log


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_graph_factor_linearises_to_the_whitened_registry_error(every_kind, campaign, entry) -> None:
    """The factor build_graph makes for a shot measuring this kind alone, linearised by GTSAM at the
    truth: A = H / sigma and b = -e / sigma of the registry's model, in every column but the level
    pose's roll and pitch (held by its pin; a partial shot's factor is the instrument-frame one)."""
    shots = (4, 9)
    log = every_kind
    for i in shots:
        log = _only(log, i, entry)
    built = build_graph(log)
    values = gtsam.Values()
    for name in log.stations:
        T = campaign.T_world_station[name]
        values.insert(built.keys[name], gtsam.Pose3(gtsam.Rot3.Yaw(T.rotation().yaw()), T.translation()))
    for name in log.points:
        values.insert(built.keys[name], campaign.p_world_point[name])
    measured, sigmas = campaign_kinds.measured_values(log), campaign_kinds.measured_sigmas(log)
    for i in shots:
        f = built.shot_factor_index[i]
        linear = built.graph.at(f).linearize(values)
        A, b = linear.jacobian()
        keys = list(built.graph.at(f).keys())
        T, p = values.atPose3(keys[0]), np.asarray(values.atPoint3(keys[1]))
        e, H_pose, H_point = kinds.error_and_jacobians(log.shot_frame, T, p, p, measured[i], [entry.index])
        s = sigmas[i, entry.index]
        expected = np.hstack([H_pose, H_point]) / s
        np.testing.assert_allclose(A[:, 2:], expected[:, 2:], rtol=1e-6, atol=1e-6 * np.abs(A).max())
        np.testing.assert_allclose(b, -e / s, atol=1e-9)


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_log_round_trip(every_kind, tmp_path, entry) -> None:
    again = read_log(write_log(every_kind, tmp_path / "log"))
    np.testing.assert_array_equal(entry.values(again), entry.values(every_kind))
    np.testing.assert_array_equal(entry.sigmas(again), entry.sigmas(every_kind))
    partial = entry.with_value(every_kind, 2, np.nan)  # one shot without it: an empty cell, read as NaN
    if not np.isnan(campaign_kinds.measured_values(partial)[2]).all():
        back = read_log(write_log(partial, tmp_path / "partial"))
        assert np.isnan(entry.values(back)[2]) and back.n_observations == every_kind.n_observations - 1


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_gama_round_trip(tmp_path, entry) -> None:
    """import -> export -> import of the Gama network that holds the kind: the same values."""
    first = import_gama(GAMA / GAMA_NETWORK.get(entry.name, "gama-local.gkf"))
    values = entry.values(first.log)
    assert np.isfinite(values).sum() > 10
    path = tmp_path / "again.gkf"
    ET.ElementTree(export_gama(first.log, path).getroot()).write(path)
    again = import_gama(path)
    assert again.log.n_shots == first.log.n_shots
    delta = entry.values(again.log) - values
    if entry.unit == "rad":
        delta = wrap_angle(delta)
    np.testing.assert_array_equal(np.isnan(delta), np.isnan(values))
    assert np.nanmax(np.abs(delta)) < 1e-12
    np.testing.assert_allclose(entry.sigmas(again.log)[~np.isnan(values)], entry.sigmas(first.log)[~np.isnan(values)])


@pytest.fixture(scope="module")
def adjusted(every_kind):
    built = build_graph(every_kind)
    values = solve_built(built).values
    return built, values, adjust(built, values)


def test_redundancy_numbers_sum_to_dof(adjusted) -> None:
    """Σ r over every component of every kind = dof (the constraints, ties and fixed priors have r ≈ 0)."""
    _, _, a = adjusted
    assert {c.component for c in a.components} == set(IDS)
    assert sum(c.redundancy for c in a.components) == pytest.approx(a.dof, abs=1e-4)


@pytest.mark.parametrize("entry", KINDS, ids=IDS)
def test_snooping_removes_one_row_of_the_kind(adjusted, every_kind, entry) -> None:
    """Removing (shot, kind) from the graph is one row and one dof less, and the same vᵀPv as the log
    that never measured it (an independent graph)."""
    built, values, a = adjusted
    shot = 4
    excluded = {(shot, entry.index)}
    reduced = solve_built(without(built, excluded, values)).values
    b = adjust(built, reduced, excluded=frozenset(excluded))
    assert (a.n_rows - b.n_rows, a.dof - b.dof) == (1, 1)
    assert not any(c.shot == shot and c.component == entry.name for c in b.components)
    never = build_graph(entry.with_value(every_kind, shot, np.nan))
    c = adjust(never, solve_built(never).values)
    assert c.dof == b.dof
    assert b.vtpv == pytest.approx(c.vtpv, rel=1e-6)
