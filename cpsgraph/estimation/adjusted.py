"""The Python deliverable: a :class:`Solution` carrying its adjustment and variance components.

    sol = cpsgraph.solve(log, quality=True)             # AdjustedSolution (a Solution)
    sol.adjustment.sigma0, sol.adjustment.dof, sol.adjustment.global_test.passed
    sol.adjustment.components                           # w, redundancy, MDB per observation
    sol.variance_components.factors()                   # {"range": 1.02, "azimuth": 3.9, ...}
    sol.relative_precision()                            # consecutive stops and every stop to the first
    cpsgraph.adjust_solution(cpsgraph.solve(log))       # the same for a solution in hand

``cpsgraph.solve(log)`` without ``quality`` is unchanged (a plain :class:`Solution`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import ExtraFactor, Model
from cpsgraph.estimation.levels import DEFAULT_ALPHA_W, DEFAULT_PROBABILITY
from cpsgraph.estimation.solve import Method, Solution
from cpsgraph.estimation.solve import solve as plain_solve
from cpsgraph.geometry import FloatArray

# The quality control (quality, budget, snooping, variance components, relative precision) loads
# where it is used: a plain solve (``cpsgraph.solve(log)``) needs none of it, and it brings SciPy
# (scipy.sparse, scipy.special: 0.3 s of ``from cpsgraph import read_log, solve`` measured;
# tests/test_solve_imports.py).
if TYPE_CHECKING:
    from cpsgraph.estimation.budget import BudgetResult
    from cpsgraph.estimation.quality import Adjustment, _Normal
    from cpsgraph.estimation.relative_precision import RelativePrecisions, Tolerance
    from cpsgraph.estimation.snooping import Robust
    from cpsgraph.estimation.variance_components import VarianceComponents


@dataclass
class AdjustedSolution(Solution):
    """A :class:`Solution` with the quality control's adjustment (σ0, dof, global test, the
    observations with w, redundancy, MDB) and the observation groups' variance components."""

    adjustment: Adjustment | None = None
    variance_components: VarianceComponents | None = None
    budget: BudgetResult | None = None  # the log's error budget: corrections, consider covariance, tests
    # True when the adjustment was computed on this solution's own least-squares graph (less the
    # components it removed) at these values: its elimination then holds the marginals, and
    # :meth:`covariance` reads them there instead of factorising the graph a second time with GTSAM
    # (0.3 s of a 1000-cycle ``cpsgraph solve``).  False for a robust solve (its graph weighs the
    # shots by the M-estimator, the adjustment's does not).
    marginals_from_adjustment: bool = False
    _tangent: dict[int, FloatArray] | None = field(default=None, repr=False, compare=False)
    _tangent_invalid: frozenset[int] = field(default=frozenset(), repr=False, compare=False)

    def consider_covariance(self, name: str) -> FloatArray:
        """World-frame consider covariance (white marginal + the budget's systematic part; as
        :meth:`covariance`): the white marginal itself when the log has no error budget."""
        if self.budget is None or name not in self.budget.consider:
            return self.covariance(name)
        return self.budget.consider[name]

    def _marginal(self, key: int) -> FloatArray:
        """The tangent marginal of ``key``: from the adjustment's elimination when it serves
        (:attr:`marginals_from_adjustment`), else GTSAM's (:meth:`Solution._marginal`)."""
        linear = self.adjustment.linear if self.adjustment is not None else None
        if self._tangent is None and self.marginals_from_adjustment and linear is not None:
            if linear.values is self.values:
                self._tangent, self._tangent_invalid = _tangent_marginals(linear.normal)
        if self._tangent is None or key not in self._tangent:
            return super()._marginal(key)
        if key in self._tangent_invalid:
            raise GraphError(f"marginal covariance of {self._name_of(key)} is not finite and non-negative")
        return self._tangent[key]

    def keep_marginals(self) -> None:
        """Every stop's and point's world covariance computed now (cached), so that the adjustment's
        elimination can be freed (``adjustment.linear = None``) before the outputs are written."""
        for name in self.stations + self.points:
            self.covariance(name)

    def relative_precision(
        self,
        pairs: Sequence[tuple[str, str]] = (),
        tolerance: Tolerance | None = None,
        probability: float = DEFAULT_PROBABILITY,
        standard: bool = True,
    ) -> RelativePrecisions:
        """95 % relative ellipses of consecutive stops and every stop to the first (``standard``)
        and of ``pairs``, checked against ``tolerance`` (ALTA/NSPS 2 cm + 50 ppm)."""
        from cpsgraph.estimation.relative_precision import relative_precision, standard_pairs, with_named
        from cpsgraph.estimation.variance_components import excluded_of

        listed = with_named(standard_pairs(self.stations) if standard else [], list(pairs))
        linear = self.adjustment.linear if self.adjustment is not None else None
        if self.marginals_from_adjustment and linear is not None and linear.values is self.values:
            # The adjustment's own graph and exclusions: after --snoop this solution's graph is the
            # adapted copy, the same rows, and the final adjustment's elimination serves as it is.
            built, excluded = linear.built, linear.excluded
            return relative_precision(built, self.values, listed, tolerance, probability, excluded, linear)
        excluded = excluded_of(self.built, self.adjustment) if self.adjustment is not None else frozenset()
        return relative_precision(self.built, self.values, listed, tolerance, probability, excluded, linear)


def _tangent_marginals(normal: _Normal) -> tuple[dict[int, FloatArray], frozenset[int]]:
    """Every variable's tangent marginal from a :class:`~cpsgraph.estimation.quality._Normal`'s
    selected inversion, variables of one width gathered at once; and the variables whose marginal
    is not finite or has a negative variance, checked at once too (one check per marginal was
    0.14 s of 15 000 at 5000 cycles, under the profiler)."""
    by_width: dict[int, list[int]] = {}
    for key, columns in normal.columns.items():
        by_width.setdefault(len(columns), []).append(key)
    out: dict[int, FloatArray] = {}
    invalid: set[int] = set()
    for width, keys in by_width.items():
        blocks = normal.joints([[k] for k in keys], (width,))
        out.update(zip(keys, blocks, strict=True))
        valid = np.isfinite(blocks).all(axis=(1, 2)) & (np.diagonal(blocks, axis1=1, axis2=2) >= 0.0).all(axis=1)
        invalid.update(keys[i] for i in np.flatnonzero(~valid).tolist())
    return out, frozenset(invalid)


def _with(solution: Solution, **extra: object) -> AdjustedSolution:
    base = {f.name: getattr(solution, f.name) for f in dataclasses.fields(Solution)}
    return AdjustedSolution(**base, **extra)  # type: ignore[arg-type]


def adjust_solution(
    solution: Solution,
    *,
    alpha: float | None = None,
    alpha_w: float = DEFAULT_ALPHA_W,
    iterate_vce: bool = False,
) -> AdjustedSolution:
    """The adjustment of a solution in hand (no snooping); the variance components one step at the
    logged weights, or Förstner's iteration to convergence with ``iterate_vce``."""
    from cpsgraph.estimation.quality import DEFAULT_ALPHA, adjust, log_alpha
    from cpsgraph.estimation.variance_components import one_step_from_adjustment, variance_components_of

    alpha = alpha if alpha is not None else (log_alpha(solution.log) or DEFAULT_ALPHA)
    adjustment = adjust(solution.built, solution.values, alpha=alpha, alpha_w=alpha_w)
    components = (
        variance_components_of(solution.built, solution.values, adjustment)
        if iterate_vce
        else one_step_from_adjustment(adjustment, solution.log)
    )
    return _with(solution, adjustment=adjustment, variance_components=components)


def solve_adjusted(
    log: CampaignLog,
    method: Method = "batch",
    model: Model = "fast",
    *,
    alpha: float | None = None,
    alpha_w: float = DEFAULT_ALPHA_W,
    snoop: bool = False,
    robust: Robust | None = None,
    vce: bool = False,
) -> AdjustedSolution:
    """Solve with quality control (``snoop``: the DIA; ``robust``: M-estimation).  ``vce``:
    estimate the groups' variance components (iterated), re-solve the log with its sigmas scaled
    by them, adjust again, and estimate once more (``variance_components.after``: near 1)."""
    from cpsgraph.estimation.budget import apply_budget, budget_of, solve_with_budget
    from cpsgraph.estimation.build import build_graph
    from cpsgraph.estimation.quality import DEFAULT_ALPHA, log_alpha
    from cpsgraph.estimation.snooping import solve_with_quality_control
    from cpsgraph.estimation.variance_components import (
        one_step_from_adjustment,
        reweighted_log,
        variance_components_of,
    )

    if vce and robust:
        raise GraphError("variance component estimation needs least squares: give --vce or --robust, not both")
    alpha = alpha if alpha is not None else (log_alpha(log) or DEFAULT_ALPHA)
    qc, budget = solve_with_budget(log, method, model, alpha=alpha, alpha_w=alpha_w, snoop=snoop, robust=robust)
    solution, adjustment = qc.solution, qc.adjustment
    if not vce:
        components = None if robust else one_step_from_adjustment(adjustment, solution.log)
        return _with(
            solution,
            adjustment=adjustment,
            variance_components=components,
            budget=budget,
            marginals_from_adjustment=robust is None,
        )
    components = variance_components_of(solution.built, solution.values, adjustment)
    reweighted = build_graph(reweighted_log(solution.built.log, components), model)
    qc = solve_with_quality_control(reweighted, method, alpha=alpha, alpha_w=alpha_w, snoop=snoop)
    after = variance_components_of(qc.solution.built, qc.solution.values, qc.adjustment)
    components.reweighted = True
    components.after = after.groups
    budget = apply_budget(qc.solution, qc.adjustment, budget_of(log)) if budget_of(log) is not None else None
    return _with(
        qc.solution,
        adjustment=qc.adjustment,
        variance_components=components,
        budget=budget,
        marginals_from_adjustment=True,
    )


def solve(
    log: CampaignLog,
    method: Method = "batch",
    model: Model = "fast",
    extra_factors: list[ExtraFactor] | None = None,
    *,
    quality: bool = False,
    vce: bool = False,
    snoop: bool = False,
    robust: Robust | None = None,
    alpha: float | None = None,
    alpha_w: float = DEFAULT_ALPHA_W,
) -> Solution:
    """:func:`cpsgraph.estimation.solve.solve`, and with ``quality`` (or ``vce``, ``snoop``,
    ``robust``) an :class:`AdjustedSolution` carrying the adjustment (:func:`solve_adjusted`)."""
    if not (quality or vce or snoop or robust):
        return plain_solve(log, method, model, extra_factors)
    if extra_factors:
        raise GraphError("quality control with extra factors: solve, then cpsgraph.adjust_solution(solution)")
    return solve_adjusted(log, method, model, alpha=alpha, alpha_w=alpha_w, snoop=snoop, robust=robust, vce=vce)
