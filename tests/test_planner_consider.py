"""The planner's consider analysis: finite differences through simulator + solver reproduce GTSAM's marginal
for the white noise, and the consider sigma predicts the Monte Carlo error under the systematic sources."""

from __future__ import annotations

import numpy as np
import pytest

from cpsgraph.estimation.solve import solve
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.planner.consider import ScriptedDraws, consider_budget, label_draws

ROUTE = {"waypoints_xy_m": [(0.0, 0.0), (60.0, 0.0)], "step_m": 10.0}
# The indoor experiment's sources, the prism constant and EDM zero raised so the systematic part dominates.
ERRORS = {
    "edm": {"additive_constant_sigma_m": 0.004, "cyclic_amplitude_m": 0.003, "cyclic_period_m": 10.0},
    "prism": {
        "tilt_effects": True,
        "aim_sigma_deg": 2.0,
        "eccentricity_sigma_m": 0.002,
        "constant_error_sigma_m": 0.004,
    },
    "pointing": {"sigma_at_target_m": 0.001},
    "inclinometer": {"levels_shots": True, "offset_sigma_arcsec": 30.0, "drift_arcsec_per_stop": 2.0},
}
FORMATION = {
    "children": [{"name": "c1", "forward_m": 3.0, "left_m": 6.0}, {"name": "c2", "forward_m": 8.0, "left_m": -5.0}]
}


def _final_error(scenario: ScenarioConfig, **kw) -> np.ndarray:
    campaign = simulate(scenario, **kw)
    last = campaign.parent_stops[-1]
    return solve(campaign.log).position(last)[:2] - campaign.T_world_station[last].translation()[:2]


def test_finite_differences_through_the_solver_reproduce_the_marginal():
    """Perturb every WHITE draw by one sigma (scripted stream), solve, sum g g^T: GTSAM's marginal of the last stop."""
    scenario = ScenarioConfig.model_validate({"route": ROUTE, "formation": FORMATION})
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
    scenario = ScenarioConfig.model_validate({"route": ROUTE, "formation": FORMATION, "errors": ERRORS})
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
    scenario = ScenarioConfig.model_validate({"route": ROUTE, "formation": FORMATION, "errors": ERRORS})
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
