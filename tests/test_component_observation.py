"""A component carries its observation (quality.Component.observation): a shot of the log or a tie of
``log.ties``.  Snooping, the variance components and the studies read the log through it, so a log
with ties goes through the DIA, the VCE and the MDB study (a tie's ``shot`` is None, never an index
past the shot arrays)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import Observation, adjust
from cpsgraph.estimation.snooping import solve_with_quality_control
from cpsgraph.estimation.solve import solve_built
from cpsgraph.estimation.variance_components import excluded_of, reweighted_log, variance_components_of
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import LEVEL_SIGMA_M, mdb_trial, qc_scenario, with_bias, with_ties

BLUNDER_M = 0.02  # 40 level sigmas on one height difference


@pytest.fixture(scope="module")
def campaign():
    return simulate(qc_scenario(5, n_stops=6))


@pytest.fixture(scope="module")
def tied(campaign):
    return with_ties(campaign, seed=5)


def test_every_component_names_its_observation(tied) -> None:
    built = build_graph(tied)
    a = adjust(built, solve_built(built).values)
    ties = [c for c in a.components if c.observation.is_tie]
    shots = [c for c in a.components if not c.observation.is_tie]
    assert len(ties) == len(tied.ties) and len(shots) == int(tied.measured_by_kind.sum())
    for c in ties:
        t = tied.ties[c.observation.index]
        assert (c.shot, c.component, c.row, c.observed, c.observation.set) == (None, t.component, t.row, t.value, t.set)
        assert c.key == Observation("tie", c.observation.index) and c.identity()["file"] == "ties.csv"
    for c in shots:
        assert c.shot == c.observation.index and c.row == tied.shot_rows[c.shot]
        assert c.observed == tied.shots_rae[c.shot, c.key[1]] and c.identity()["file"] == "shots.csv"
    assert sum(c.redundancy for c in a.components) == pytest.approx(a.dof, abs=1e-6)


def test_snooping_removes_a_blundered_tie(tied) -> None:
    """A 20 mm blunder on one height difference: the DIA names that ties.csv row (it indexed the shot
    arrays with n_shots + i before), removes it, passes; the VCE leaves it out too, and the re-weighted
    log scales the ties by their own group's factor."""
    j = 2
    blundered = with_bias(tied, Observation("tie", j), "height_difference", BLUNDER_M)
    built = build_graph(blundered)
    qc = solve_with_quality_control(built, snoop=True)
    first = qc.adjustment.hypotheses[0]
    assert (first["file"], first["rows"], first["component"]) == ("ties.csv", [tied.ties[j].row], "height_difference")
    assert qc.adjustment.global_test.passed
    assert qc.adjustment.removed[0]["file"] == "ties.csv"
    assert excluded_of(built, qc.adjustment) == {Observation("tie", j)}
    vce = variance_components_of(built, qc.solution.values, qc.adjustment)
    group = next(g for g in vce.groups if g.group == "tie height_difference")
    assert group.n_rows == sum(t.component == "height_difference" for t in tied.ties) - 1
    assert group.unit == "m"
    factors = {"tie height_difference": 2.0, "range": 3.0}
    vce = dataclasses.replace(
        vce, groups=[dataclasses.replace(g, factor=factors.get(g.group, 1.0) ** 2, estimated=True) for g in vce.groups]
    )
    again = reweighted_log(tied, vce)
    for before, after in zip(tied.ties, again.ties, strict=True):
        expected = 2.0 if before.component == "height_difference" else 1.0
        assert after.sigma == pytest.approx(before.sigma * expected, rel=1e-12)
    np.testing.assert_allclose(again.shot_sigmas_rae[:, 0], tied.shot_sigmas_rae[:, 0] * 3.0, rtol=1e-12)


def test_mdb_study_on_a_log_with_ties(campaign) -> None:
    """The MDB trial biases a tie part (5 MDB): detected, and the DIA's first hypothesis is that part."""
    result = mdb_trial(4, 5.0, n_stops=6, prepare=lambda c: with_ties(c, 4), pick=lambda c: c.observation.is_tie)
    assert result["file"] == "ties.csv" and result["detected"] and result["found"]
    assert LEVEL_SIGMA_M > 0


def test_the_error_budget_leaves_ties_alone() -> None:
    """The budget is the total station's: a log with ties and a budget solves (the budget's effect
    columns indexed the shot arrays with every component before, ties too), the tie rows carry none
    of it, and the shot rows carry exactly what they carry without the ties."""
    from cpsgraph.estimation.budget import solve_with_budget, solved_xyz, systematic_effects
    from cpsgraph.sim.scenario import ScenarioConfig

    config = ScenarioConfig.model_validate(
        {
            "name": "budget",
            "seed": 2,
            "route": {"waypoints_xy_m": [[0, 0], [48, 0]], "step_m": 8.0},
            "formation": {"children": [{"name": "c1", "forward_m": 0, "left_m": 6}, {"name": "c2", "left_m": -9}]},
            "errors": {"edm": {"additive_constant_sigma_m": 0.002}, "prism": {"constant_error_sigma_m": 0.001}},
        }
    )
    campaign = simulate(config)
    budget = campaign.log.settings.error_budget
    assert budget is not None
    tied = with_ties(campaign, seed=2)
    qc, applied = solve_with_budget(tied)
    assert applied is not None and qc.adjustment.dof > 0
    components = qc.adjustment.components
    effects = systematic_effects(tied, components, solved_xyz(qc.solution), budget)
    at_tie = [j for j, c in enumerate(components) if c.observation.is_tie]
    assert at_tie and not effects.G[at_tie].any()
    shots_only = [c for c in components if not c.observation.is_tie]
    alone = systematic_effects(tied, shots_only, solved_xyz(qc.solution), budget)
    np.testing.assert_array_equal(effects.G[[j for j in range(len(components)) if j not in at_tie]], alone.G)
