"""The planner's consider analysis: finite differences through simulator + solver reproduce GTSAM's marginal
for the white noise, and the consider sigma predicts the Monte Carlo error under the systematic sources."""

from __future__ import annotations

import numpy as np
import pytest

from cpsgraph.estimation.solve import solve
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.mapping_run import deep_update
from cpsgraph.studies.planner.consider import ScriptedDraws, consider_budget, label_draws

from helpers import ALL_SOURCES_ON, last_stop_error_m, line_scenario

# Every source on, the prism constant, eccentricity and EDM zero and cyclic error raised so the systematic part
# dominates.
ERRORS = deep_update(
    ALL_SOURCES_ON,
    {
        "edm": {"additive_constant_sigma_m": 0.004, "cyclic_amplitude_m": 0.003},
        "prism": {"eccentricity_sigma_m": 0.002, "constant_error_sigma_m": 0.004},
    },
)
CHILDREN = {"c1": (3.0, 6.0), "c2": (8.0, -5.0)}


def line(errors: dict | None = None) -> ScenarioConfig:
    return line_scenario(errors or {}, 60.0, 10.0, CHILDREN)


def _final_error(scenario: ScenarioConfig, **kw) -> np.ndarray:
    campaign = simulate(scenario, **kw)
    return last_stop_error_m(campaign, solve(campaign.log))[:2]


def test_finite_differences_through_the_solver_reproduce_the_marginal():
    """Perturb every WHITE draw by one sigma (scripted stream), solve, sum g g^T: GTSAM's marginal of the last stop."""
    scenario = line()
    base_draws = ScriptedDraws()
    campaign = simulate(scenario, generators=(base_draws, ScriptedDraws()))
    last = campaign.parent_stops[-1]
    solution = solve(campaign.log)
    marginal = solution.covariance(last)[:2, :2]
    base = _final_error(scenario, generators=(ScriptedDraws(), ScriptedDraws()))
    np.testing.assert_allclose(base, 0.0, atol=1e-9)  # no noise drawn: the truth
    C = np.zeros((2, 2))
    for i in range(base_draws.n):
        g = _final_error(scenario, generators=(ScriptedDraws({i: 1.0}), ScriptedDraws())) - base
        C += np.outer(g, g)
    np.testing.assert_allclose(C, marginal, rtol=0.02, atol=1e-3 * np.trace(marginal))


def test_consider_sigma_predicts_the_monte_carlo_error():
    scenario = line(ERRORS)
    budget = consider_budget(scenario)
    white_m = np.sqrt(np.trace(budget.white_cov))
    assert budget.sigma_xy_m > 1.5 * white_m, budget.budget_m()  # the systematic part matters
    errors = np.array([_final_error(scenario, seed=s) for s in range(300)])
    mc_cov = errors.T @ errors / len(errors)
    e2 = (errors**2).sum(axis=1)
    rms = np.sqrt(e2.mean())
    se = rms * e2.std() / (2 * e2.mean() * np.sqrt(len(e2)))  # delta method: standard error of the RMS
    assert budget.sigma_xy_m == pytest.approx(rms, abs=3 * se)
    assert abs(budget.sigma_xy_m - rms) < 0.1 * rms
    # ... and ignoring the systematic sources would not: the white marginal is far below
    assert white_m < 0.7 * rms
    assert np.trace(mc_cov) == pytest.approx(np.trace(budget.total_cov), rel=0.2)


def test_draws_are_labelled_by_source():
    draws = ScriptedDraws()
    scenario = line(ERRORS)
    campaign = simulate(scenario, generators=(ScriptedDraws(), draws))
    labels = label_draws(draws.calls, ["c1", "c2"])
    assert labels[:4] == ["edm_additive_constant", "edm_cyclic", "inclinometer_offset", "inclinometer_offset"]
    assert labels.count("prism_eccentricity") == 6 and labels.count("prism_constant") == 2
    assert labels.count("inclinometer_drift") == 2 * len(campaign.parent_stops)
    assert labels.count("prism_aim") >= sum(1 for n in campaign.p_world_point if n.startswith("c"))
    # a scripted prism constant of +1 sigma is exactly that in the simulator's drawn errors
    k = labels.index("prism_constant")
    drawn = simulate(scenario, generators=(ScriptedDraws(), ScriptedDraws({k: 1.0}))).systematic_errors
    assert drawn.prisms["c1"].constant_error_m == pytest.approx(ERRORS["prism"]["constant_error_sigma_m"])
