"""Variance component estimation: which observation group's a-priori sigmas are wrong, and by how much.

The observations are split into groups (range, azimuth = direction, elevation = zenith angle,
horizontal distance; shots to control points -- landmarks -- as groups of their own; attitude
readings where they are observations rather than pins).  Each group k gets a variance factor
σ̂²_k: the a-priori variances of its rows are σ²_i·σ̂²_k.  The estimator is Förstner's (1979,
"Ein Verfahren zur Schätzung von Varianz- und Kovarianzkomponenten"), the simplified iterated
form of Helmert's:

    σ̂²_k ← σ̂²_k · (v_kᵀ P_k v_k) / r_k,    r_k = Σ_{i in k} r_i  (the group's redundancy),

with v, P and the redundancy numbers r_i = (I - A N⁻¹ Aᵀ P)_ii recomputed under the current
weights, until no factor changes by more than :data:`VCE_TOLERANCE`.  At convergence every group
has v_kᵀP_kv_k = r_k (its own σ0 is 1), the fixed point of Helmert's estimator.

A group whose redundancy is below :data:`MIN_GROUP_REDUNDANCY` -- at the a-priori weights, or
later as its factor shrinks (its weight grows, its redundancy falls) -- is not estimable: it is
held at its a-priori factor 1 for the rest of the estimate, reported ``not estimable: redundancy
r``, and the other groups are iterated again from factors 1: survey adjustment practice estimates
a variance component only where its group has redundancy (Förstner 1979; Koch 1999, "Parameter
Estimation and Hypothesis Testing in Linear Models", ch. 3.6).  The decision is final: re-deciding it every
iteration (the rule before) cycled -- the factor of a group with little redundancy (azimuths,
range-noisy Monte Carlo, 7 children) creeps towards 0, its redundancy falls below 1, a reset to 1
restores it, and it creeps down again: 35 of 100 trials hit the iteration cap that way.

The iteration works on the network linearised once at the solution (the design of the quality
control, :func:`cpsgraph.estimation.quality.design`): re-weighting moves the optimum by a fraction
of a sigma, where the linearisation is exact to second order.  ``cpsgraph solve --vce`` then
re-solves the log with the re-weighted sigmas (:func:`reweighted_log`) and adjusts it again.

Constraints (ties, level pins, fixed control: :data:`cpsgraph.estimation.quality.TIGHT_WHITENED`)
and other factors (priors on surveyed control, odometry) keep their weights: they are not
observations a surveyor re-weights here.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from cpsgraph.campaign.kinds import BY_NAME as KINDS_BY_NAME
from cpsgraph.campaign.kinds import TIE_KINDS, TIE_PARTS
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import BuiltGraph
from cpsgraph.estimation.quality import (
    COMPONENTS,
    Adjustment,
    Component,
    Key,
    Linearised,
    _Design,
    _Group,
    _Normal,
    _redundancy_block,
    design,
    log_keys,
    shot_factor_ids,
)
from cpsgraph.geometry import FloatArray

VCE_TOLERANCE = 1e-4  # largest relative change of any factor between iterations at convergence
# Förstner converges linearly: a group at an interior optimum near its boundary (azimuths at factor
# 0.24, range-noisy trial 2) takes ~120 iterations (15 ms each here); the cap leaves room for that.
VCE_MAX_ITERATIONS = 300
# A group whose redundancy is below this is not estimated (factor kept at 1): the relative standard
# deviation of σ̂² is about √(2 / r_k) (χ² with r_k degrees of freedom), above 140 % there.
MIN_GROUP_REDUNDANCY = 1.0
ATTITUDE = "attitude"
# Units the summary and the report give each group's sigma in (SI: the log's own units).
GROUP_UNITS = {k.name: k.unit for k in KINDS_BY_NAME.values()} | {ATTITUDE: "rad"}
GROUP_UNITS |= {f"tie {k.name}": k.unit for k in TIE_KINDS}
TIE_GROUP = "tie "  # a tie kind's group: "tie azimuth" is not the shots' azimuths


def group_of(c: Component, control: set[str]) -> str:
    """The observation group of a component: a tie's kind (``tie vector``), else the shot kind,
    ``landmark`` before it when the target is a control point."""
    if c.observation.is_tie:
        return TIE_GROUP + TIE_PARTS[c.component][0].name
    return f"landmark {c.component}" if c.target in control else c.component


@dataclass
class VarianceComponent:
    """One observation group's estimate; ``factor`` is the variance factor σ̂²_k (1: the logged
    sigmas are right; 4: the observations are twice as noisy as logged)."""

    group: str
    n_rows: int
    redundancy: float  # r_k at the final weights
    vtpv: float  # v_kᵀ P_k v_k with the a-priori (logged) weights at the final solution
    factor: float
    sigma_apriori: float  # median logged sigma of the group's rows (GROUP_UNITS)
    estimated: bool  # False: too little redundancy (MIN_GROUP_REDUNDANCY), factor kept at 1
    held_at_redundancy: float | None = None  # r_k that made the group not estimable (None: estimated)

    @property
    def status(self) -> str:
        """``estimated``, or ``not estimable: redundancy r`` (the group's r_k when it was held at 1)."""
        if self.estimated:
            return "estimated"
        r = self.redundancy if self.held_at_redundancy is None else self.held_at_redundancy
        return f"not estimable: redundancy {r:.3f}"

    @property
    def sigma_factor(self) -> float:
        """√factor: the group's own σ0, the factor its sigmas are multiplied by."""
        return math.sqrt(self.factor)

    @property
    def sigma_aposteriori(self) -> float:
        return self.sigma_apriori * self.sigma_factor

    @property
    def factor_sd(self) -> float:
        """Approximate standard deviation of the factor: σ̂²_k √(2 / r_k) (χ²(r_k) scaling; it ignores
        the correlation between groups' estimates)."""
        return self.factor * math.sqrt(2.0 / self.redundancy) if self.redundancy > 0 else float("nan")

    @property
    def unit(self) -> str:
        group = self.group.removeprefix("landmark ")
        return GROUP_UNITS.get(group) or (KINDS_BY_NAME[group].unit if group in KINDS_BY_NAME else "")

    def summary(self) -> dict[str, object]:
        return {
            "group": self.group,
            "n": self.n_rows,
            "redundancy": self.redundancy,
            "variance_factor": self.factor,
            "variance_factor_sd": _finite_or_none(self.factor_sd),
            "sigma_factor": self.sigma_factor,
            "sigma_apriori": self.sigma_apriori,
            "sigma_aposteriori": self.sigma_aposteriori,
            "unit": self.unit,
            "estimated": self.estimated,
            "status": self.status,
        }


@dataclass
class VarianceComponents:
    """The groups' factors, how the iteration ended, and the adjustment's overall σ0 beside them."""

    groups: list[VarianceComponent]
    iterations: int
    converged: bool
    sigma0: float  # the adjustment's overall σ0 with the logged sigmas
    dof: int
    reweighted: bool = False  # the solution was re-solved with these factors (--vce)
    after: list[VarianceComponent] = field(default_factory=list)  # the factors estimated again after it

    def factor(self, group: str) -> float:
        for g in self.groups:
            if g.group == group:
                return g.factor
        raise GraphError(f"no observation group {group!r}: the groups are {', '.join(g.group for g in self.groups)}")

    def factors(self) -> dict[str, float]:
        return {g.group: g.factor for g in self.groups}

    def summary(self) -> dict[str, object]:
        """The ``"variance_components"`` block of summary.json."""
        out: dict[str, object] = {
            "method": "Förstner (iterated, simplified Helmert)",
            "iterations": self.iterations,
            "converged": self.converged,
            "sigma0": _finite_or_none(self.sigma0),
            "dof": self.dof,
            "reweighted": self.reweighted,
            "groups": [g.summary() for g in self.groups],
        }
        if self.after:
            out["after_reweighting"] = [g.summary() for g in self.after]
        return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def row_labels(built: BuiltGraph, D: _Design) -> list[str | None]:
    """The group of every row of the design: a shot component's kind (``landmark`` before it when
    the target is a control point), ``attitude`` for an attitude reading that is an observation,
    None for constraints and every other factor (weights kept)."""
    log = built.log
    labels: list[str | None] = [None] * D.A.shape[0]
    control = set(log.control)
    for i, c in enumerate(D.components):
        labels[i] = group_of(c, control)
    attitude_keys = _attitude_keys(built)
    n_comp = len(D.components)
    for g in D.groups:
        if g.lo < n_comp or len(g.keys) != 1 or g.keys[0] not in attitude_keys:
            continue
        for row in range(g.lo, g.hi):
            if not D.tight[row]:
                labels[row] = ATTITUDE
    return labels


def _attitude_keys(built: BuiltGraph) -> set[int]:
    """Keys that carry an attitude factor (the non-shot single-key factors whose class says so)."""
    shots = set(shot_factor_ids(built)) | set(built.part_factor_index.values())
    out: set[int] = set()
    for f in range(built.graph.size()):
        factor = built.graph.at(f)
        if f in shots or factor is None or factor.size() != 1:
            continue
        if "Attitude" in type(factor).__name__:
            out.add(int(factor.keys()[0]))
    return out


def excluded_of(built: BuiltGraph, adjustment: Adjustment) -> frozenset[Key]:
    """The components the adjustment left out (removed by data snooping), by their key: every
    measured component of the log (shots' kinds and ties) that is not among the adjustment's."""
    return frozenset(log_keys(built) - {c.key for c in adjustment.components})


def _scaled(D: _Design, s: FloatArray) -> _Design:
    """The design with row i multiplied by s_i (its sigma divided by √factor)."""
    import scipy.sparse as sp

    groups = [_Group(g.lo, g.hi, g.keys, [b * s[g.lo : g.hi, None] for b in g.blocks]) for g in D.groups]
    return dataclasses.replace(D, A=sp.diags(s) @ D.A, e=D.e * s, groups=groups)


def _linear_residuals(normal: _Normal, D_s: _Design) -> FloatArray:
    """Whitened residuals of the re-weighted linear least squares: e + A δ, δ minimising |A δ + e|²
    (the Bayes tree's back-substitution; its factors' right-hand side is -e)."""
    delta = normal.tree.optimize()
    out = D_s.e.copy()
    for g in D_s.groups:
        for key, block in zip(g.keys, g.blocks, strict=True):
            out[g.lo : g.hi] += block @ np.asarray(delta.at(key), float)
    return out


def _group_statistics(
    built: BuiltGraph,
    D: _Design,
    labels: list[str | None],
    factors: dict[str, float],
    logged: _Normal | None = None,
) -> tuple[dict[str, float], dict[str, float], FloatArray]:
    """Per group, at the weights ``factors``: r_k, the re-weighted v_kᵀP_kv_k, and the residuals
    (whitened by the logged sigmas).  ``logged``: D's own elimination, which serves as it is when
    every factor is 1 (the first iteration: the logged weights)."""
    s = np.array([1.0 / math.sqrt(factors[label]) if label is not None else 1.0 for label in labels])
    if logged is not None and np.all(s == 1.0):
        D_s, normal = D, logged
    else:
        D_s = _scaled(D, s)
        normal = _Normal(D_s, built.keys)
    e_s = _linear_residuals(normal, D_s)
    r = np.zeros(len(labels))
    for g in D_s.groups:
        r[g.lo : g.hi] = np.clip(np.diag(_redundancy_block(normal, g)), 0.0, 1.0)
    redundancy: dict[str, float] = {}
    vtpv: dict[str, float] = {}
    for row, label in enumerate(labels):
        if label is not None:
            redundancy[label] = redundancy.get(label, 0.0) + float(r[row])
            vtpv[label] = vtpv.get(label, 0.0) + float(e_s[row] ** 2)
    return redundancy, vtpv, e_s / s


def estimate_variance_components(
    built: BuiltGraph,
    values: gtsam.Values,
    excluded: frozenset[Key] = frozenset(),
    *,
    max_iterations: int = VCE_MAX_ITERATIONS,
    tolerance: float = VCE_TOLERANCE,
    linear: Linearised | None = None,
) -> VarianceComponents:
    """Förstner's iterated estimate of every group's variance factor at the solution ``values``
    (the components ``excluded`` left out, as the adjustment did).  ``max_iterations=1`` gives the
    one-step estimate with the logged weights (Σ r_k σ̂²_k = vᵀPv there).  ``linear``: the
    adjustment's design and elimination, used instead of new ones when they are of this graph,
    values and exclusions (:meth:`~cpsgraph.estimation.quality.Linearised.serves`)."""
    serves = linear is not None and linear.serves(built, values, excluded)
    D = linear.D if serves else design(built, values, excluded)  # type: ignore[union-attr]
    logged = linear.normal if serves else None  # type: ignore[union-attr]
    labels = row_labels(built, D)
    groups = list(dict.fromkeys(label for label in labels if label is not None))
    if not groups:
        raise GraphError("no observation groups to estimate variance components for")
    factors = dict.fromkeys(groups, 1.0)
    estimable = set(groups)
    held: dict[str, float] = {}  # a group not estimated -> its redundancy when it was held at 1
    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        redundancy, vtpv, _ = _group_statistics(built, D, labels, factors, logged)
        low = {k: redundancy[k] for k in estimable if redundancy[k] < MIN_GROUP_REDUNDANCY}
        if low:
            # Held at 1 for good (never re-admitted: re-deciding every iteration is what cycled),
            # and the others iterated again from the a-priori weights.
            held |= low
            estimable -= set(low)
            factors = dict.fromkeys(groups, 1.0)
            continue
        new = {k: (factors[k] * vtpv[k] / redundancy[k] if k in estimable else 1.0) for k in groups}
        if any(not math.isfinite(v) or v <= 0.0 for v in new.values()):
            raise GraphError(f"variance component estimation failed: factors {new}")
        change = max(abs(new[k] / factors[k] - 1.0) for k in groups)
        factors = new
        if change <= tolerance:
            converged = True
            break
    redundancy, _, e = _group_statistics(built, D, labels, factors, logged)
    sigmas = _row_sigmas(D, labels)
    out = []
    for k in groups:
        rows = [i for i, label in enumerate(labels) if label == k]
        out.append(
            VarianceComponent(
                k,
                len(rows),
                redundancy[k],
                float(np.sum(e[rows] ** 2)),
                factors[k],
                float(np.median(sigmas[rows])),
                k in estimable,
                held.get(k),
            )
        )
    m, n = D.A.shape
    dof = m - n
    vtpv_all = float(D.e @ D.e)
    sigma0 = math.sqrt(vtpv_all / dof) if dof > 0 else float("nan")
    return VarianceComponents(out, iterations, converged, sigma0, dof)


def _row_sigmas(D: _Design, labels: list[str | None]) -> FloatArray:
    """Each row's logged sigma: a shot component's own, an attitude row's from its whitening."""
    sigmas = np.full(len(labels), np.nan)
    for i, c in enumerate(D.components):
        sigmas[i] = c.sigma
    n_comp = len(D.components)
    row_norm = np.sqrt(np.asarray(D.A.multiply(D.A).sum(axis=1)).ravel())
    for i in range(n_comp, len(labels)):
        if labels[i] is not None and row_norm[i] > 0:
            sigmas[i] = 1.0 / row_norm[i]  # an attitude row's Jacobian is unit in roll or pitch
    return sigmas


def variance_components_of(built: BuiltGraph, values: gtsam.Values, adjustment: Adjustment) -> VarianceComponents:
    """The estimate for a quality-controlled solution: the components its adjustment left out too."""
    return estimate_variance_components(built, values, excluded_of(built, adjustment), linear=adjustment.linear)


def one_step_from_adjustment(adjustment: Adjustment, log: CampaignLog) -> VarianceComponents:
    """The one-step estimate at the logged weights, σ̂²_k = v_kᵀP_kv_k / r_k, from the adjustment's own
    residuals and redundancy numbers (no further factorisation: what summary.json reports without
    ``--vce``).  Shot groups only; Σ_k r_k σ̂²_k is the shots' part of vᵀPv."""
    control = set(log.control)
    stats: dict[str, list[list[float]]] = {}
    for c in adjustment.components:
        group = group_of(c, control)
        stats.setdefault(group, []).append([(c.residual / c.sigma) ** 2, c.redundancy, c.sigma])
    groups = []
    for group, rows in stats.items():
        v, r, sigma = np.asarray(rows).T
        redundancy = float(np.nansum(r))
        estimated = redundancy >= MIN_GROUP_REDUNDANCY
        factor = float(v.sum()) / redundancy if estimated else 1.0
        groups.append(
            VarianceComponent(group, len(rows), redundancy, float(v.sum()), factor, float(np.median(sigma)), estimated)
        )
    return VarianceComponents(groups, 1, False, adjustment.sigma0, adjustment.dof)


def reweighted_log(log: CampaignLog, components: VarianceComponents) -> CampaignLog:
    """The log with every estimated group's sigmas multiplied by its √factor (``--vce``)."""
    factors = {g.group: g.sigma_factor for g in components.groups if g.estimated}
    control = set(log.control)
    sigmas = np.array(log.shot_sigmas_rae, float, copy=True)
    parts = {name: np.array(part, float, copy=True) for name, part in log.shot_parts.items()}
    for i, target in enumerate(log.shot_target):
        prefix = "landmark " if target in control else ""
        for k, name in enumerate(COMPONENTS[:3]):
            sigmas[i, k] *= factors.get(prefix + name, 1.0)
        for name, part in parts.items():  # each part kind's sigma column (the horizontal distance...)
            part[i, 1] *= factors.get(prefix + name, 1.0)
    tilt = log.station_tilt_sigma
    if ATTITUDE in factors:
        f = factors[ATTITUDE]
        tilt = {s: (a * f, b * f) for s, (a, b) in tilt.items()}
    ties, covariance = _reweighted_ties(log, factors)
    shot_sets = _reweighted_shot_sets(log, factors)
    return dataclasses.replace(
        log,
        shot_sigmas_rae=sigmas,
        shot_parts=parts,
        station_tilt_sigma=tilt,
        ties=ties,
        tie_covariance=covariance,
        shot_sets=shot_sets,
    )


def _reweighted_shot_sets(log: CampaignLog, factors: dict[str, float]) -> list:
    """Each correlated shot set's covariance scaled by its parts' groups' √factor on both sides."""
    control = set(log.control)
    out = []
    for shot_set in log.shot_sets:
        prefix = ["landmark " if log.shot_target[i] in control else "" for i, _ in shot_set.parts]
        f = np.array([factors.get(p + COMPONENTS[k], 1.0) for p, (_, k) in zip(prefix, shot_set.parts, strict=True)])
        out.append(dataclasses.replace(shot_set, covariance=np.asarray(shot_set.covariance) * np.outer(f, f)))
    return out


def _reweighted_ties(log: CampaignLog, factors: dict[str, float]) -> tuple[list, dict[int, FloatArray]]:
    """Each tie's sigma times its kind's √factor; a set's covariance scaled on both sides."""
    scale = [factors.get(TIE_GROUP + t.kind.name, 1.0) for t in log.ties]
    ties = [dataclasses.replace(t, sigma=t.sigma * f) for t, f in zip(log.ties, scale, strict=True)]
    covariance = {}
    for number, C in log.tie_covariance.items():
        f = np.array([scale[i] for i, t in enumerate(log.ties) if t.set == number])
        covariance[number] = np.asarray(C, float) * np.outer(f, f)
    return ties, covariance
