"""--robust gnc on every log (cpsgraph/estimation/gnc.py): GTSAM's GncLMOptimizer cannot clone a Python
CustomFactor, so the loop is GTSAM's written over the product's factors.  Checked against GTSAM's own
GncLMOptimizer where it runs (a graph of C++ factors), and on a log with horizontal distances and ties
against the least squares of the log without the blundered observations (TLS keeps the inliers' least
squares)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import Observation
from cpsgraph.estimation.snooping import GNC_INLIER_PROBABILITY, observation_factor_ids, robust_solve, without
from cpsgraph.estimation.solve import lm_params, solve_built
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import inject, qc_scenario, with_ties

from helpers import with_hdist

HDIST_BLUNDER_M = 0.3  # 100 sigmas of the helpers' horizontal distance
DH_BLUNDER_M = 0.05  # 100 level sigmas


@pytest.fixture(scope="module")
def campaign():
    return simulate(qc_scenario(7, n_stops=6))


def _gtsam_gnc(built, initial: gtsam.Values) -> tuple[gtsam.Values, np.ndarray]:
    observations = observation_factor_ids(built)
    params = gtsam.GncLMParams(lm_params())
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers([f for f in range(built.graph.size()) if f not in observations])
    optimizer = gtsam.GncLMOptimizer(built.graph, initial, params)
    optimizer.setInlierCostThresholdsAtProbability(GNC_INLIER_PROBABILITY)
    return optimizer.optimize(), np.asarray(optimizer.getWeights())


def test_gnc_equals_gtsams_on_cpp_factors(campaign, caplog) -> None:
    """A 0.5 m range blunder on the fast model's C++ graph: the same weights and values as GTSAM's
    GncLMOptimizer (which runs there), the blundered shot rejected."""
    injected = inject(campaign, "range", np.random.default_rng(3))
    built = build_graph(injected.log)
    least_squares = solve_built(built)
    reference, weights = _gtsam_gnc(built, least_squares.values)
    ours = robust_solve(built, "gnc", least_squares)
    assert weights[built.shot_factor_index[injected.shots[0]]] == 0.0
    for name in built.log.stations + built.log.points:
        key = built.keys[name]
        a = reference.atPose3(key).translation() if built.is_station(name) else reference.atPoint3(key)
        b = ours.values.atPose3(key).translation() if built.is_station(name) else ours.values.atPoint3(key)
        np.testing.assert_allclose(b, a, atol=1e-7)


def test_gnc_rejects_a_horizontal_distance_and_a_tie(campaign) -> None:
    """Blunders on one complete shot's horizontal distance and on one height difference (GTSAM's GNC
    failed on their CustomFactors, and treated both as known inliers): both rejected, and the result
    is the least squares without them (an independent solve of the graph without the two)."""
    log = with_ties(dataclasses.replace(campaign, log=with_hdist(campaign)), seed=7)
    shot, tie = 5, 1
    log.shot_parts["hdistance"][shot, 0] += HDIST_BLUNDER_M
    log.ties[tie] = dataclasses.replace(log.ties[tie], value=log.ties[tie].value + DH_BLUNDER_M)
    built = build_graph(log)
    least_squares = solve_built(built)
    gnc = robust_solve(built, "gnc", least_squares)
    clean = solve_built(without(built, {(shot, 3), Observation("tie", tie)}, least_squares.values))
    for name in built.log.stations + built.log.points:
        key = built.keys[name]
        if built.is_station(name):
            a, b = clean.values.atPose3(key).translation(), gnc.values.atPose3(key).translation()
        else:
            a, b = clean.values.atPoint3(key), gnc.values.atPoint3(key)
        np.testing.assert_allclose(b, a, atol=1e-6)
    before = max(np.abs(least_squares.position(n) - clean.position(n)).max() for n in built.log.points)
    assert before > 1e-3  # least squares was pulled off by the blunders


def test_gnc_on_the_reference_model(campaign) -> None:
    """The reference model's shots are CustomFactors: GNC runs and rejects the blundered shot."""
    injected = inject(campaign, "range", np.random.default_rng(3))
    built = build_graph(injected.log, "reference")
    least_squares = solve_built(built)
    fast = build_graph(injected.log)
    expected = robust_solve(fast, "gnc", solve_built(fast))
    ours = robust_solve(built, "gnc", least_squares)
    for name in built.log.points:
        np.testing.assert_allclose(ours.position(name), expected.position(name), atol=1e-5)
