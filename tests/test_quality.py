"""Quality control of the adjustment: statistics checked against independent numbers (GTSAM's graph
error and marginals, counting, numerical derivatives, Monte Carlo)."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import (
    _Normal,
    adjust,
    design,
    error_ellipse,
    global_test,
    instrument_shot_error_and_jacobians,
)
from cpsgraph.estimation.solve import solve_built
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import THREE_CHILDREN, blunder_trial, false_alarm_study, qc_scenario

from helpers import scenario


def _counted_dof(log) -> int:
    """Rows by counting the log: 3 per shot, 2 per stop (level pin / attitude) + 1 for a yaw control,
    3 per control position; minus 6 per stop and 3 per point."""
    rows = 3 * log.n_shots + 2 * len(log.stations)
    rows += sum(3 + (1 if c.yaw_rad is not None else 0) for c in log.control.values())
    return rows - 6 * len(log.stations) - 3 * len(log.points)


@pytest.mark.parametrize(("model", "method"), [("fast", "batch"), ("reference", "batch"), ("fast", "isam2")])
def test_vtpv_is_twice_the_graph_error_and_dof_is_counted(model: str, method: str) -> None:
    log = simulate(scenario(n_stops=12, children=THREE_CHILDREN)).log
    built = build_graph(log, model)
    solution = solve_built(built, method)
    a = adjust(built, solution.values)
    assert a.vtpv == pytest.approx(2 * built.graph.error(solution.values), rel=1e-4)
    assert a.dof == _counted_dof(log) == a.n_rows - a.n_unknowns
    # The redundancy numbers sum to the degrees of freedom (trace of the redundancy matrix);
    # non-shot rows (tight priors, pins) carry ~0 of it.
    assert sum(c.redundancy for c in a.components) == pytest.approx(a.dof, abs=1e-3)
    assert all(0.0 <= c.redundancy <= 1.0 for c in a.components)
    assert a.sigma0 == pytest.approx(math.sqrt(a.vtpv / a.dof))


def test_normal_matrix_inverse_equals_gtsam_marginals() -> None:
    """The design's N⁻¹ (all rows built here) against GTSAM's own marginal of the last stop."""
    built = build_graph(simulate(scenario(n_stops=10)).log, "fast")
    solution = solve_built(built)
    D = design(built, solution.values)
    normal = _Normal(D, built.keys)
    last = solution.stations[-1]
    cols = [i for i, name in enumerate(D.names) if name == last]
    E = np.zeros((len(D.names), len(cols)))
    E[cols, range(len(cols))] = 1.0
    Q = normal.solve(E)[cols]
    gtsam_Q = gtsam.Marginals(built.graph, solution.values).marginalCovariance(built.keys[last])
    # Translation and yaw block (roll/pitch are pinned to 1e-7 rad in the fast model).
    keep = [2, 3, 4, 5]
    np.testing.assert_allclose(Q[np.ix_(keep, keep)], gtsam_Q[np.ix_(keep, keep)], rtol=1e-5, atol=1e-12)


def test_instrument_shot_jacobians_match_numerical_derivatives() -> None:
    rng = np.random.default_rng(4)
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.12, -0.08), np.array([3.0, -2.0, 1.0]))
    p = np.array([14.0, 6.0, 2.5])
    measured = rng.normal(size=3) * 0.01 + instrument_shot_error_and_jacobians(T, p, np.zeros(3))[0]
    _, H_pose, H_point = instrument_shot_error_and_jacobians(T, p, measured)
    step = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = step
        plus = instrument_shot_error_and_jacobians(T.retract(xi), p, measured)[0]
        minus = instrument_shot_error_and_jacobians(T.retract(-xi), p, measured)[0]
        np.testing.assert_allclose((plus - minus) / (2 * step), H_pose[:, k], atol=1e-6)
    for k in range(3):
        d = np.zeros(3)
        d[k] = step
        plus = instrument_shot_error_and_jacobians(T, p + d, measured)[0]
        minus = instrument_shot_error_and_jacobians(T, p - d, measured)[0]
        np.testing.assert_allclose((plus - minus) / (2 * step), H_point[:, k], atol=1e-6)
    # A level body frame makes it the levelled model.
    level = gtsam.Pose3(gtsam.Rot3.Yaw(0.7), T.translation())
    from cpsgraph.estimation.factors import shot_error_and_jacobians

    np.testing.assert_allclose(
        instrument_shot_error_and_jacobians(level, p, measured)[0],
        shot_error_and_jacobians(level, p, measured)[0],
        atol=1e-12,
    )


def test_global_test_bounds_are_chi2_quantiles() -> None:
    t = global_test(50.0, 50, 0.05)
    assert (t.lower, t.upper) == pytest.approx((32.357, 71.420), abs=1e-3)  # χ²(50) tables
    assert t.passed and not global_test(80.0, 50, 0.05).passed and not global_test(30.0, 50, 0.05).passed


def test_error_ellipse_of_a_rotated_covariance() -> None:
    angle = 0.4
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    C = R @ np.diag([0.03**2, 0.01**2]) @ R.T
    a, b, theta = error_ellipse(C)
    assert a == pytest.approx(0.03 * math.sqrt(5.991), rel=1e-3)
    assert b == pytest.approx(0.01 * math.sqrt(5.991), rel=1e-3)
    assert theta == pytest.approx(angle)


def test_false_alarm_rate_is_alpha_and_w_is_standard_normal() -> None:
    """Monte Carlo on clean logs (reduced: 80 trials; the note has 400)."""
    result = false_alarm_study(80, alpha=0.05)
    assert abs(result["false_alarm_rate"] - 0.05) < 3 * result["mc_std_error"]
    assert abs(result["w_mean_all"]) < 0.05
    assert abs(result["w_std_all"] - 1.0) < 0.05
    assert result["w_ks_pvalue_one_per_trial"] > 0.001


@pytest.mark.parametrize(("kind", "share_largest"), [("range", 0.75), ("azimuth", 0.4)])
def test_single_component_blunder_is_found_removed_and_the_solution_recovers(kind: str, share_largest: float) -> None:
    """Random shots (reduced: 8 trials).  Where the blunder's w is not the largest, the largest is
    an inseparable partner (|ρ| > 0.99, same condition): removing it recovers the solution too."""
    results = [blunder_trial(seed, kind) for seed in range(1, 9)]
    assert all(r["test_failed"] for r in results)
    assert np.mean([r["largest_w"] and r["removed_first"] for r in results]) >= share_largest
    assert all(r["passed_after"] for r in results)
    assert all(r["last_stop_sigmas_from_clean"] < 3.0 for r in results)


def test_swapped_targets_and_a_moved_child_fail_the_test() -> None:
    """Detected every time; the DIA (whole-shot and swap hypotheses) undoes swapped names and brings a
    moved child back within 3σ (one component at a time rarely undoes a swap: a 24 m error)."""
    swapped = [blunder_trial(seed, "swap") for seed in range(1, 5)]
    moved = [blunder_trial(seed, "moved") for seed in range(1, 9)]
    assert all(r["test_failed"] for r in swapped + moved)
    assert all(r["recovered"] and r["located_or_partner"] for r in swapped)
    assert np.mean([r["recovered"] for r in moved]) >= 0.75


def test_two_children_at_one_spot_is_rank_deficient_for_batch_and_isam2() -> None:
    log = simulate(scenario(n_stops=8, children=((5.0, 10.0), (5.0, 10.0)))).log
    built = build_graph(log)
    for method in ("batch", "isam2"):
        try:
            solution = solve_built(built, method)
        except GraphError:
            continue  # iSAM2 refuses it already
        with pytest.raises(GraphError, match=r"rank-deficient network: .*P0001 \(position"):
            adjust(built, solution.values)


def test_long_sound_chain_is_not_called_rank_deficient() -> None:
    """150 stops: sigmas of metres at the far end (2.1 m), but every unknown determined; the
    smallest pivot stays 0.014 (measured at 300 stops too), far above RANK_PIVOT."""
    log = simulate(scenario(n_stops=150, waypoints=[(0, 0), (5000, 0)])).log
    built = build_graph(log)
    solution = solve_built(built)
    a = adjust(built, solution.values)
    assert a.dof == _counted_dof(log)
    assert solution.sigma_xy_m(solution.stations[-1]) > 1.0


def test_qc_scenario_is_the_three_children_formation() -> None:
    assert len(qc_scenario(1).formation.children) == 3


def test_instrument_frame_and_partial_shots_plug_in() -> None:
    """Format 2 (shots in the tilted body frame, a missing component): the same statistics, with the
    attitude readings as observations that take part of the redundancy."""
    instrument_frame = pytest.importorskip("cpsgraph.sim.instrument_frame")
    campaign = simulate(qc_scenario(3))
    log = instrument_frame.instrument_frame_log(campaign, np.random.default_rng(1))
    assert log.shot_frame == "instrument"
    log.shots_rae[5, 1] = np.nan  # azimuth of shot 5 not measured
    log.shots_rae[9, 0] += 0.5  # a range blunder on shot 9
    for model in ("fast", "reference"):
        built = build_graph(log, model)
        solution = solve_built(built)
        a = adjust(built, solution.values)
        assert a.vtpv == pytest.approx(2 * built.graph.error(solution.values), rel=1e-4)
        assert a.dof == _counted_dof(log) - 1
        assert len(a.components) == 3 * log.n_shots - 1
        assert sum(c.redundancy for c in a.components) < a.dof  # the tilt readings hold the rest
        assert (a.suspected[0].shot, a.suspected[0].component) == (9, "range")
    from cpsgraph.estimation.snooping import solve_with_quality_control

    snooped = solve_with_quality_control(build_graph(log), snoop=True)
    assert [(r["row"], r["component"]) for r in snooped.adjustment.removed] == [(11, "range")]
    assert snooped.adjustment.global_test.passed
