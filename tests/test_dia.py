"""The DIA procedure of --snoop (whole-shot and swapped-target hypotheses) and the --robust
solves, checked against independent numbers: re-adjustments without the shot, the clean log's own
solution, a Monte Carlo of the non-central χ², simulation ground truth."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy import stats

from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import POWER_BETA, adjust, b_method_critical
from cpsgraph.estimation.snooping import (
    ROBUST_MAX_ITERATIONS,
    robust_solve,
    solve_with_quality_control,
    without,
)
from cpsgraph.estimation.solve import solve_built
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import _sigmas_from, blunder_trial, inject, qc_scenario


@pytest.fixture(scope="module")
def campaign():
    return simulate(qc_scenario(11, n_stops=8))


def test_b_method_critical_values_have_the_power_of_the_w_test() -> None:
    """q = 1 is the w-test's z²; for q = 3 a Monte Carlo of a bias of √λ0 (λ0 = 17.07) is
    rejected with the same power β = 0.8."""
    assert b_method_critical(1) == pytest.approx(stats.norm.ppf(1 - 0.0005) ** 2, rel=1e-6)
    lambda0 = (stats.norm.ppf(1 - 0.0005) + stats.norm.ppf(POWER_BETA)) ** 2
    rng = np.random.default_rng(1)
    x = rng.standard_normal((200_000, 3))
    x[:, 0] += np.sqrt(lambda0)
    power = np.mean((x**2).sum(axis=1) > b_method_critical(3))
    assert power == pytest.approx(POWER_BETA, abs=0.005)


def test_whole_shot_statistic_is_the_drop_in_vtpv_when_the_shot_is_removed(campaign) -> None:
    """T_q (from the redundancy matrix at the solution) against a re-adjustment without the shot;
    q = 1 is w²; the two shots of one target have the same T (one point absorbs either)."""
    log = copy.deepcopy(campaign.log)
    log.shots_rae[7, 1] += 3e-4  # a moderate azimuth bias, so the test is not at zero
    built = build_graph(log)
    values = solve_built(built).values
    a = adjust(built, values)
    by_shot = {t.shot: t for t in a.shots}
    for shot in (7, 12):
        removed = {(shot, c) for c in range(3)}
        reduced = solve_built(without(built, removed, values)).values
        vtpv_without = adjust(built, reduced, excluded=frozenset(removed)).vtpv
        assert by_shot[shot].q == 3
        assert by_shot[shot].statistic == pytest.approx(a.vtpv - vtpv_without, rel=1e-3)
    partner = next(k for k in range(log.n_shots) if k != 7 and log.shot_target[k] == log.shot_target[7])
    assert by_shot[partner].statistic == pytest.approx(by_shot[7].statistic, rel=1e-4)
    w7 = next(c.w for c in a.components if c.shot == 7 and c.component == "azimuth")
    one = frozenset({(7, 1)})
    vtpv_without = adjust(built, solve_built(without(built, set(one), values)).values, excluded=one).vtpv
    assert w7**2 == pytest.approx(a.vtpv - vtpv_without, rel=1e-3)


def test_swapped_targets_are_identified_and_undone(campaign) -> None:
    """The adapted solution is the clean log's own solution; nothing is removed."""
    injected = inject(campaign, "swap", np.random.default_rng(5))
    snooped = solve_with_quality_control(build_graph(injected.log), snoop=True)
    adjustment = snooped.adjustment
    assert adjustment.global_test.passed
    assert adjustment.removed == []
    (hypothesis,) = adjustment.hypotheses
    assert hypothesis["kind"] == "swap"
    # The names exchanged at P0005 (rows 29, 30) fit exactly as well exchanged at P0004 (26, 27),
    # the other stop that shoots both points: the same network with the two points' labels swapped.
    wrong = sorted(injected.log.shot_rows[s] for s in injected.shots)
    assert wrong == [29, 30]
    assert sorted(hypothesis["rows"]) == wrong or wrong in [sorted(p) for p in hypothesis["inseparable_rows"]]
    assert sorted(hypothesis["targets"]) == sorted(injected.log.shot_target[s] for s in injected.shots)
    clean = solve_built(build_graph(campaign.log))
    for name in clean.stations:
        np.testing.assert_allclose(snooped.solution.position(name), clean.position(name), atol=1e-6)


def test_moved_child_is_located_to_its_target_and_the_solution_recovers() -> None:
    results = [blunder_trial(seed, "moved", n_stops=8) for seed in range(1, 5)]
    assert all(r["test_failed"] and r["located_or_partner"] for r in results)
    assert all(r["recovered"] for r in results)


def test_robust_solves_start_from_least_squares_and_converge(campaign) -> None:
    """A 0.5 m range blunder: Cauchy and GNC end within 3σ of the clean solution where least
    squares is tens of σ off; Huber converges (bounded influence, not zero: it stays some σ off)."""
    clean = solve_built(build_graph(campaign.log))
    injected = inject(campaign, "range", np.random.default_rng(3))
    built = build_graph(injected.log)
    least_squares = solve_built(built)
    assert _sigmas_from(clean, least_squares) > 10.0
    for method in ("cauchy", "gnc"):
        assert _sigmas_from(clean, robust_solve(built, method, least_squares)) < 3.0
    huber = robust_solve(built, "huber", least_squares)
    assert huber.iterations < ROBUST_MAX_ITERATIONS
    assert _sigmas_from(clean, huber) < _sigmas_from(clean, least_squares)


def test_the_test_before_snooping_is_kept_beside_the_adapted_one(campaign) -> None:
    """summary.json and report.html carry the global test as it stood before the DIA: the plain
    adjustment of the blundered log (computed here without --snoop), failed; after: passed."""
    from cpsgraph.io.report import report_html

    injected = inject(campaign, "range", np.random.default_rng(2))
    plain = solve_with_quality_control(build_graph(injected.log)).adjustment
    assert plain.global_test.passed is False and plain.before_snooping is None
    snooped = solve_with_quality_control(build_graph(injected.log), snoop=True).adjustment
    assert snooped.global_test.passed and snooped.hypotheses
    before = snooped.summary()["before_snooping"]
    assert before["dof"] == plain.dof and before["converged"] is True
    assert before["global_test"]["statistic"] == pytest.approx(plain.global_test.statistic, rel=1e-9)
    assert before["global_test"]["passed"] is False
    assert before["sigma0"] == pytest.approx(plain.sigma0, rel=1e-9)
    solved = solve_with_quality_control(build_graph(injected.log), snoop=True)
    page = report_html(solved.solution, solved.adjustment, "log", {})
    statistic = f"{plain.global_test.statistic:.3f}"
    assert "before snooping: dof, σ0, global test" in page and f"≤ {statistic} ≤" in page
    clean = solve_with_quality_control(build_graph(campaign.log), snoop=True).adjustment
    assert clean.hypotheses == [] and clean.summary()["before_snooping"] is None
