"""The error budget and the variance components reuse the adjustment's design and elimination (issue
23: nothing computed twice): the same figures, to 1e-8, as when each makes its own (the code before,
forced here by refusing the reuse), with one design (the budget) and one design plus one elimination
(the VCE) fewer."""

from __future__ import annotations

import numpy as np
import pytest

from cpsgraph.estimation import quality
from cpsgraph.estimation import variance_components as vce_module
from cpsgraph.estimation.adjusted import solve_adjusted
from cpsgraph.estimation.budget import budget_of, solve_with_budget
from cpsgraph.sim.simulate import simulate

from helpers import scenario

BUDGET_ERRORS = {  # systematic effects the simulator draws and writes the budget of
    "edm": {"additive_constant_sigma_m": 0.002, "cyclic_amplitude_m": 0.002, "cyclic_period_m": 10.0},
    "prism": {"tilt_effects": True, "aim_sigma_deg": 2.0, "eccentricity_sigma_m": 0.001},
    "inclinometer": {"levels_shots": True, "offset_sigma_arcsec": 30.0, "drift_arcsec_per_stop": 2.0},
}


@pytest.fixture(scope="module")
def budget_log():  # noqa: ANN201
    log = simulate(scenario(n_stops=8, seed=4, errors=BUDGET_ERRORS)).log
    assert budget_of(log) is not None
    return log


@pytest.fixture(scope="module")
def vce_log():  # noqa: ANN201
    return simulate(scenario(n_stops=10, seed=6)).log


class _Counted:
    """Calls of quality.design and quality._Normal (every user looks them up there or imported them)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.designs = self.eliminations = 0
        design, normal = quality.design, quality._Normal

        def counted_design(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            self.designs += 1
            return design(*args, **kwargs)

        def counted_normal(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            self.eliminations += 1
            return normal(*args, **kwargs)

        for module in (quality, vce_module):
            monkeypatch.setattr(module, "design", counted_design)
            monkeypatch.setattr(module, "_Normal", counted_normal)


def _refuse_reuse(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each computes its own design and elimination, as before the reuse."""
    monkeypatch.setattr(quality.Linearised, "serves", lambda *_: False)


def _close(a: float, b: float, tol: float = 1e-8) -> bool:
    return abs(a - b) <= tol * max(abs(a), abs(b), 1e-300)


def test_the_budget_reuses_the_adjustments_design_and_gives_the_same_figures(budget_log, monkeypatch) -> None:  # noqa: ANN001
    with monkeypatch.context() as patch:
        counted = _Counted(patch)
        reused_qc, reused = solve_with_budget(budget_log)
        designs = counted.designs
    with monkeypatch.context() as patch:
        _refuse_reuse(patch)
        counted = _Counted(patch)
        own_qc, own = solve_with_budget(budget_log)
        assert counted.designs == designs + 1  # apply_budget's own design: the one saved
    assert reused is not None and own is not None and reused.labels == own.labels
    assert set(reused.consider) == set(own.consider) == set(reused.shifts)
    largest_shift = max(np.abs(X).max() for X in own.shifts.values())  # the control's are rounding (1e-22)
    for name, C in own.consider.items():
        assert np.abs(reused.consider[name] - C).max() <= 1e-8 * np.abs(C).max(), name
        assert np.abs(reused.shifts[name] - own.shifts[name]).max() <= 1e-8 * largest_shift, name
    assert _close(reused.expected_vtpv, own.expected_vtpv) and _close(reused.sigma0_budget, own.sigma0_budget)
    a, b = reused_qc.adjustment, own_qc.adjustment
    assert _close(a.global_test.lower, b.global_test.lower) and _close(a.global_test.upper, b.global_test.upper)
    w_a, w_b = np.array([c.w for c in a.components]), np.array([c.w for c in b.components])
    finite = np.isfinite(w_b)
    assert np.array_equal(np.isfinite(w_a), finite) and finite.sum() > 50
    assert np.abs(w_a[finite] - w_b[finite]).max() <= 1e-8 * np.abs(w_b[finite]).max()
    assert [c.flagged for c in a.components] == [c.flagged for c in b.components]


def test_the_variance_components_reuse_the_adjustments_elimination_and_the_same_factors(vce_log, monkeypatch) -> None:  # noqa: ANN001
    def figures(solution) -> list[tuple[str, float, float, float]]:  # noqa: ANN001
        groups = solution.variance_components.groups + list(solution.variance_components.after or [])
        return [(g.group, g.sigma_factor, g.redundancy, g.vtpv) for g in groups]

    with monkeypatch.context() as patch:
        counted = _Counted(patch)
        reused = solve_adjusted(vce_log, vce=True)
        reused_counts = (counted.designs, counted.eliminations)
    with monkeypatch.context() as patch:
        _refuse_reuse(patch)
        counted = _Counted(patch)
        own = solve_adjusted(vce_log, vce=True)
        # two estimates (before and after re-weighting), each one design fewer and at least one
        # elimination (every pass at the logged weights: the first, and the restart after a hold)
        assert counted.designs == reused_counts[0] + 2
        assert counted.eliminations >= reused_counts[1] + 2
    assert reused.variance_components.iterations == own.variance_components.iterations
    assert len(figures(own)) >= 6
    for (group, *x), (group_own, *y) in zip(figures(reused), figures(own), strict=True):
        assert group == group_own
        assert all(_close(u, v) for u, v in zip(x, y, strict=True)), (group, x, y)
    # the factors are estimates, not 1: the reuse is tested where it matters
    assert any(abs(g.sigma_factor - 1.0) > 1e-3 for g in own.variance_components.groups)
