"""The error budget of ``log.yaml`` in the adjustment: corrections, and what is left as a consider covariance.

The crew's budget (:class:`cpsgraph.campaign.settings.ErrorBudget`) names the systematic effects it
knows it has.  They enter the adjustment the way the best practice has them:

* **corrected** where the effect is computable: a corner cube seen at incidence ``alpha`` off its
  axis measures the range ``t sqrt(n^2 - sin^2 alpha) - e cos alpha - (n t - e)`` too long and is
  sighted at the apparent vertex, ``e - t cos alpha / sqrt(n^2 - sin^2 alpha)`` in front of its
  pivot along the axis (Rüeger, *Electronic Distance Measurement*, 1996, ch. 8).  The axis follows
  from how the crew aims (the bisector of the stops that shoot the prism, or the first of them; turned
  to a stop that sees it beyond ``max_incidence_deg``, as the crew records in shots.csv
  ``prism_turned``), the incidence from the solved geometry; the shots are corrected and the log
  solved again (:func:`corrected_log`).  Without the record a turn near the limit is guessed from
  the data (:func:`corrected_for_budget`); a wrong guess moves that shot's correction by ~8 mm and
  ~640" (measured on outdoor_building, where it made 18 of 40 seeds' guesses wrong).
* **considered** for the rest (Schmidt 1966; Bierman 1977, ch. VIII; the planner's consider analysis
  does the same by finite differences through the simulator): each systematic parameter ``p_i``
  (EDM zero, the two quadratures of the cyclic error, each prism's constant, the centring of each
  prism at a surveyed mark, each prism stop's aiming error, the inclinometer offset and its drift
  per stop, the noise of each stop's one tilt reading, taken out of the shot sigmas first where they
  hold it per shot: :func:`without_levelling_reading`) moves the observations by ``g_i`` (whitened,
  one sigma of the budget).  The white least squares moves the unknowns by ``dx_i = N^-1 A^T g_i``
  and leaves ``P g_i = g_i - A dx_i`` in the residuals, so that

      C_consider = C_white + sum_i dx_i dx_i^T,
      v^T P v ~ sum_j lambda_j chi^2(1),  lambda = eig(P + R R^T),  R = [P g_1 ... P g_K].

  The global test takes v^T P v's distribution under the budget (Satterthwaite's scaled chi^2 of the
  same mean and variance: mean dof + tr M, variance 2 (dof + 2 tr M + tr M^2), M = R^T R) and each
  w-test the residual's variance under it (r_i + sum_k R_ik^2).  With no budget both are the
  usual ones.  The two-moment approximation is conservative when a few parameters dominate
  (measured: 3.0 % rejected at alpha 5 % with three dominant ones, tests/test_budget.py).
  Nothing here is fitted to a truth: every magnitude is the budget's sigma.

The range constant and the inclinometer offset are observable in a strong network; here they are
considered too (their calibration states are :mod:`cpsgraph.estimation.calibration`, not yet joined
to the quality control).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.campaign.settings import CornerCube, ErrorBudget
from cpsgraph.errors import LogFormatError
from cpsgraph.estimation import quality
from cpsgraph.estimation.quality import Adjustment, GlobalTest
from cpsgraph.estimation.quantiles import chi2_ppf  # not scipy.stats: 0.9 s of every solve's imports
from cpsgraph.estimation.solve import Solution
from cpsgraph.geometry import (
    ARCSEC_TO_RAD,
    FloatArray,
    offset_from_shot,
    pose_covariance_to_world_xyz_yaw,
    rot_from_yaw_pitch_roll,
    shot_from_offset,
)

_PRISM_STOP = re.compile(r"^(.+)_\d+$")  # child stops are named PRISM_NNNN (one prism, many stops)
_H = 1e-6  # finite-difference step (rad) of the aiming and inclinometer effects
_KIND = {"range": 0, "azimuth": 1, "elevation": 2, "hdistance": 3}

# The horizontal-distance kind's values (read through its entry)
_HDIST = kinds.BY_NAME["hdistance"]


def budget_of(log: CampaignLog) -> ErrorBudget | None:
    settings = getattr(log, "settings", None)
    return getattr(settings, "error_budget", None)


def prism_of(target: str) -> str:
    """The prism a target is a stop of: ``C1_0007`` -> ``C1``; any other name is its own prism."""
    m = _PRISM_STOP.match(target)
    return m.group(1) if m else target


# --------------------------------------------------------------------------- corner-cube correction


def corner_cube_offsets(
    station_xyz: FloatArray, pivot_xyz: FloatArray, heading_rad: float, cc: CornerCube
) -> tuple[FloatArray, float]:
    """(range, world azimuth, elevation) the prism adds to a shot of its pivot, and the incidence."""
    axis = np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0])
    d = np.asarray(station_xyz, float) - np.asarray(pivot_xyz, float)
    u = d / np.linalg.norm(d)
    alpha = float(np.arccos(np.clip(u @ axis, -1.0, 1.0)))
    n, t, e = cc.refractive_index, cc.glass_depth_m, cc.pivot_depth_m
    root = math.sqrt(n**2 - math.sin(alpha) ** 2)
    dr = t * root - e * math.cos(alpha) - (n * t - e)
    sight = np.asarray(pivot_xyz, float) + (e - t * math.cos(alpha) / root) * axis
    a, b = shot_from_offset(-d), shot_from_offset(sight - np.asarray(station_xyz, float))
    return np.array([dr, _wrap(b[1] - a[1]), b[2] - a[2]]), alpha


def _wrap(x: float) -> float:
    return float((x + math.pi) % (2 * math.pi) - math.pi)


def _heading(frm: FloatArray, to: list[FloatArray]) -> float:
    h = [math.atan2(p[1] - frm[1], p[0] - frm[0]) for p in to]
    return float(np.angle(np.mean(np.exp(1j * np.array(h)))))


@dataclass
class PrismAim:
    """The axis heading each shot sees its corner cube with, and which aim (prism stop or re-aim) it is."""

    heading_rad: list[float]
    aim_id: list[int]
    ambiguous: list[int] = field(default_factory=list)  # shots near the incidence limit: turned or not?


def prism_aims(
    log: CampaignLog,
    xyz: dict[str, FloatArray],
    cc: CornerCube,
    turned: Callable[[int], bool] | None = None,
) -> PrismAim:
    """The crew's aiming, replayed on the solved geometry: each target aimed once at the bisector of
    the stops that shoot it (or the first), turned to a stop that sees it beyond the maximum incidence.

    Where the log records the crew's turns (shots.csv ``prism_turned``) the record decides.  Where it
    does not, the geometry decides, except within 3 aiming sigmas of the limit: there ``turned(shot)``
    decides (default: not turned), and ``ambiguous`` lists those shots."""
    shooters: dict[str, list[str]] = {}
    for s, t in zip(log.shot_station, log.shot_target, strict=True):
        shooters.setdefault(t, [])
        if s not in shooters[t]:
            shooters[t].append(s)
    current: dict[str, tuple[float, int]] = {}
    headings, ids, ambiguous = [], [], []
    n_aims = 0
    band = 3.0 * cc.aim_sigma_deg
    recorded = np.asarray(log.shot_prism_turned, float)
    ring = set(cc.ring_targets)
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        if t in ring:  # a 360-degree prism: no axis, no turn (its shots are not corrected)
            headings.append(math.nan)
            ids.append(-1)
            continue
        if t not in current:
            aimed = shooters[t] if cc.aim == "bisector" else shooters[t][:1]
            current[t], n_aims = (_heading(xyz[t], [xyz[v] for v in aimed]), n_aims), n_aims + 1
        if math.isnan(recorded[i]):
            _, alpha = corner_cube_offsets(xyz[s], xyz[t], current[t][0], cc)
            excess = math.degrees(alpha) - cc.max_incidence_deg
            if -band < excess <= band:
                ambiguous.append(i)
            turn = excess > band or (-band < excess <= band and turned is not None and turned(i))
        else:  # the crew's record of what it did
            turn = bool(recorded[i])
        if turn:
            current[t], n_aims = (_heading(xyz[t], [xyz[s]]), n_aims), n_aims + 1
        headings.append(current[t][0])
        ids.append(current[t][1])
    return PrismAim(headings, ids, ambiguous)


def solved_xyz(solution: Solution) -> dict[str, FloatArray]:
    """Positions of every stop and point of a solution (the prism's pivot: target heights added)."""
    return {n: solution.position(n) for n in [*solution.stations, *solution.points]}


def corner_cube_corrections(
    log: CampaignLog,
    xyz: dict[str, FloatArray],
    cc: CornerCube,
    misfit: Callable[[int, FloatArray], float] | None = None,
) -> FloatArray:
    """(N, 3) offsets (range m, azimuth rad, elevation rad) of every shot (0 where a component is NaN)."""
    aims = prism_aims(log, xyz, cc, misfit)
    heights = np.asarray(log.shot_target_height_m, float)
    out = np.zeros((log.n_shots, 3))
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        if aims.aim_id[i] < 0:  # a 360-degree prism
            continue
        pivot = xyz[t] + np.array([0.0, 0.0, heights[i]])
        out[i], _ = corner_cube_offsets(xyz[s], pivot, aims.heading_rad[i], cc)
    return out


def corrected_log(log: CampaignLog, offsets: FloatArray) -> CampaignLog:
    """The log with the corner-cube offsets taken off its shots (and its horizontal distances)."""
    rae = np.asarray(log.shots_rae, float) - offsets
    rae[:, 1] = (rae[:, 1] + math.pi) % (2 * math.pi) - math.pi
    hd = _HDIST.values(log) - offsets[:, 0] * np.cos(np.nan_to_num(log.shots_rae[:, 2]))
    return _HDIST.with_values(replace(log, shots_rae=rae), hd)


# --------------------------------------------------------------------------- systematic effects


@dataclass
class Effects:
    """Per observation row (the adjustment's components, in order) the shift of each systematic
    parameter at one budget sigma, in the row's unit; ``labels`` name each column's source."""

    G: FloatArray  # (rows, K)
    labels: list[str]


class _Builder:
    def __init__(self, n_rows: int) -> None:
        self.n_rows = n_rows
        self.columns: list[FloatArray] = []
        self.labels: list[str] = []

    def add(self, column: FloatArray, label: str) -> None:
        if np.any(column):
            self.columns.append(column)
            self.labels.append(label)

    def effects(self) -> Effects:
        G = np.column_stack(self.columns) if self.columns else np.zeros((self.n_rows, 0))
        return Effects(G, self.labels)


def systematic_effects(
    log: CampaignLog, components: list[quality.Component], xyz: dict[str, FloatArray], budget: ErrorBudget
) -> Effects:
    """The budget's parameters as columns over the adjustment's observation rows (module docstring);
    a tie's rows are zero (the budget is the total station's: levelling and GNSS carry none of it)."""
    at_shot = [j for j, c in enumerate(components) if c.shot is not None]
    if len(at_shot) == len(components):
        return _shot_effects(log, components, xyz, budget)
    effects = _shot_effects(log, [components[j] for j in at_shot], xyz, budget)
    G = np.zeros((len(components), effects.G.shape[1]))
    G[at_shot] = effects.G
    return Effects(G, effects.labels)


def _shot_effects(
    log: CampaignLog, components: list[quality.Component], xyz: dict[str, FloatArray], budget: ErrorBudget
) -> Effects:
    shot = np.array([c.shot for c in components], int)
    kind = np.array([_KIND[c.component] for c in components], int)
    rae = np.asarray(log.shots_rae, float)
    r = np.where(kinds.measured(rae[shot, 0]), rae[shot, 0], _HDIST.values(log)[shot])
    el = np.nan_to_num(rae[shot, 2])
    per_range = np.select([kind == 0, kind == 3], [1.0, np.cos(el)], 0.0)  # a range term in each row
    b = _Builder(len(components))
    if budget.edm_zero_m is not None:
        b.add(budget.edm_zero_m.sigma * per_range, "edm_zero")
    if budget.edm_cyclic is not None:
        cy = budget.edm_cyclic
        phase = 2 * math.pi * r / cy.period_m
        b.add(cy.amplitude_m / math.sqrt(2) * np.sin(phase) * per_range, "edm_cyclic")
        b.add(cy.amplitude_m / math.sqrt(2) * np.cos(phase) * per_range, "edm_cyclic")
    targets = [log.shot_target[i] for i in shot]
    if budget.prism_constant_m is not None:
        prisms = np.array([prism_of(t) for t in targets])
        for p in dict.fromkeys(prisms):
            b.add(budget.prism_constant_m.sigma * per_range * (prisms == p), "prism_constant")
    if budget.prism_centring_m is not None:
        _centring(b, log, components, xyz, budget.prism_centring_m.sigma)
    if budget.corner_cube is not None and budget.corner_cube.aim_sigma_deg > 0:
        _aiming(b, log, components, xyz, budget.corner_cube)
    if log.shot_frame == "levelled":  # instrument-frame logs: the offset is in the attitude readings
        _inclinometer(b, log, components, budget)
    return b.effects()


def _centring(
    b: _Builder, log: CampaignLog, components: list[quality.Component], xyz: dict[str, FloatArray], sigma_m: float
) -> None:
    """A prism at a surveyed mark sits off it (a child stop's prism is its own point: absorbed)."""
    surveyed = [n for n, c in log.control.items() if n not in set(log.stations) and np.any(np.isfinite(c.sigma_xyz_m))]
    for name in surveyed:
        for axis in range(3):
            column = np.zeros(len(components))
            step = np.zeros(3)
            step[axis] = sigma_m
            for j, c in enumerate(components):
                if c.target == name:
                    column[j] = _shot_change(xyz[c.station], xyz[name], step)[_KIND[c.component]]
            b.add(column, "prism_centring")


def _shot_change(station: FloatArray, target: FloatArray, step: FloatArray) -> FloatArray:
    a, c = shot_from_offset(target - station), shot_from_offset(target + step - station)
    d = c - a
    return np.array(
        [d[0], _wrap(d[1]), d[2], math.hypot(*(target + step - station)[:2]) - math.hypot(*(target - station)[:2])]
    )


def _aiming(
    b: _Builder, log: CampaignLog, components: list[quality.Component], xyz: dict[str, FloatArray], cc: CornerCube
) -> None:
    """Each prism stop's (and re-aim's) aiming error moves the corner-cube offsets of its shots."""
    aims = prism_aims(log, xyz, cc)
    sigma = math.radians(cc.aim_sigma_deg)
    heights = np.asarray(log.shot_target_height_m, float)
    columns: dict[int, FloatArray] = {}
    for j, c in enumerate(components):
        i = c.shot
        if aims.aim_id[i] < 0:  # a 360-degree prism: not aimed
            continue
        pivot = xyz[c.target] + np.array([0.0, 0.0, heights[i]])
        h = aims.heading_rad[i]
        d = (
            corner_cube_offsets(xyz[c.station], pivot, h + _H, cc)[0]
            - corner_cube_offsets(xyz[c.station], pivot, h, cc)[0]
        ) / _H
        k = _KIND[c.component]
        value = d[0] * math.cos(float(np.nan_to_num(log.shots_rae[i, 2]))) if k == 3 else d[k]
        columns.setdefault(aims.aim_id[i], np.zeros(len(components)))[j] = sigma * value
    for column in columns.values():
        b.add(column, "prism_aim")


def _inclinometer(b: _Builder, log: CampaignLog, components: list[quality.Component], budget: ErrorBudget) -> None:
    """The offset levels every shot with the wrong tilt: the offset (per campaign), its random walk
    (one step per parent stop, stops in log order) and the noise of each stop's one reading turn each
    level-frame sight line."""
    offset, drift = budget.inclinometer_offset_arcsec, budget.inclinometer_drift_arcsec_per_stop
    reading = budget.inclinometer_reading_arcsec
    if offset is None and drift is None and reading is None:
        return
    stations = log.stations
    order = {s: k for k, s in enumerate(stations)}
    d_roll, d_pitch = np.zeros(len(components)), np.zeros(len(components))
    stop = np.zeros(len(components), int)
    for j, c in enumerate(components):
        d_roll[j], d_pitch[j] = _tilt_derivatives(log, c)
        stop[j] = order[c.station]
    for derivative in (d_roll, d_pitch):
        if offset is not None:
            b.add(offset.sigma * ARCSEC_TO_RAD * derivative, "inclinometer_offset")
        if drift is not None:
            for k in range(1, len(stations)):
                b.add(drift.sigma * ARCSEC_TO_RAD * derivative * (stop >= k), "inclinometer_drift")
        if reading is not None:
            for k in range(len(stations)):
                b.add(reading.sigma * ARCSEC_TO_RAD * derivative * (stop == k), "inclinometer_reading")


def _tilt_derivatives(log: CampaignLog, c: quality.Component) -> tuple[float, float]:
    """d(component)/d(roll reading), d/d(pitch reading) of a levelled shot (body vector fixed)."""
    rae = np.nan_to_num(np.asarray(log.shots_rae[c.shot], float), nan=0.0)
    if not kinds.is_measured(log.shots_rae[c.shot, 0]):
        rae[0] = float(np.nan_to_num(_HDIST.values(log)[c.shot], nan=10.0))
    roll, pitch = log.station_tilt.get(c.station, (0.0, 0.0))
    v = offset_from_shot(rae)
    body = rot_from_yaw_pitch_roll(0.0, pitch, roll).matrix().T @ v
    k = _KIND[c.component]
    out = []
    for dr, dp in ((_H, 0.0), (0.0, _H)):
        w = shot_from_offset(rot_from_yaw_pitch_roll(0.0, pitch + dp, roll + dr).matrix() @ body)
        change = np.array([w[0] - rae[0], _wrap(w[1] - rae[1]), w[2] - rae[2], math.hypot(*w[:2]) - math.hypot(*v[:2])])
        out.append(change[k] / _H)
    return out[0], out[1]


# --------------------------------------------------------------------------- consider and the test


@dataclass
class BudgetResult:
    """The budget's effect on a solved, adjusted log."""

    labels: list[str]
    shifts: dict[str, FloatArray]  # variable -> (tangent dims, K) shift of the estimate per parameter
    white_test: GlobalTest
    expected_vtpv: float
    sigma0_budget: float
    n_corrected: int = 0
    turned: list[int] = field(default_factory=list)  # shots.csv rows where the data say a prism was turned
    recorded_turns: list[int] = field(default_factory=list)  # shots.csv rows where the crew's record says so
    unrecorded: int = 0  # shots with no prism_turned record (their turns from the geometry or the data)
    max_correction: dict[str, float] = field(default_factory=dict)
    consider: dict[str, FloatArray] = field(default_factory=dict)  # name -> world covariance (4x4 / 3x3)

    def by_source(self, name: str, solution: Solution) -> dict[str, float]:
        """Each source's horizontal sigma (m) at ``name``: sqrt(trace) of its part of the consider covariance."""
        out: dict[str, float] = {}
        X = self.shifts[name]
        for label in dict.fromkeys(self.labels):
            cols = [k for k, lab in enumerate(self.labels) if lab == label]
            C = _world(solution, name, X[:, cols] @ X[:, cols].T)
            out[label] = float(math.sqrt(max(C[0, 0] + C[1, 1], 0.0)))
        return out

    def summary(self, solution: Solution) -> dict[str, object]:
        last = (solution.stations or solution.points)[-1]
        C = self.consider[last]
        t = self.white_test
        return {
            "corner_cube_corrections": {
                "shots": self.n_corrected,
                **self.max_correction,
                "turned_at_rows": self.turned,
                "recorded_turns_at_rows": self.recorded_turns,
                "shots_without_turn_record": self.unrecorded,
            },
            "parameters": {label: self.labels.count(label) for label in dict.fromkeys(self.labels)},
            "white_global_test": {"statistic": t.statistic, "lower": t.lower, "upper": t.upper, "passed": t.passed},
            "expected_vtpv": self.expected_vtpv,
            "sigma0_budget": self.sigma0_budget,
            "last_sigma_xy_consider_m": float(math.sqrt(C[0, 0] + C[1, 1])),
            "last_sigma_xy_by_source_m": self.by_source(last, solution),
        }


def _world(solution: Solution, name: str, S: FloatArray) -> FloatArray:
    if solution.is_station(name):
        return pose_covariance_to_world_xyz_yaw(solution.values.atPose3(solution.built.keys[name]), S)
    return S


def apply_budget(solution: Solution, adjustment: Adjustment, budget: ErrorBudget) -> BudgetResult:
    """Consider covariance of every stop and point, and the global and w-tests under the budget."""
    from cpsgraph.estimation.variance_components import excluded_of

    built = solution.built
    D, normal = _linearised(solution, adjustment, excluded_of(built, adjustment))
    effects = systematic_effects(solution.log, D.components, solved_xyz(solution), budget)
    sigma = np.array([c.sigma for c in D.components])
    g = np.zeros((D.A.shape[0], effects.G.shape[1]))
    g[: len(sigma)] = effects.G / sigma[:, None]
    X = normal.solve(np.asarray(D.A.T @ g)) if g.shape[1] else np.zeros((D.A.shape[1], 0))
    R = g - D.A @ X
    M = R.T @ R
    shifts = _shifts_by_variable(D, X)
    white = adjustment.global_test
    _retest(adjustment, D, R, M)
    consider = {name: solution.covariance(name) + _world(solution, name, X_v @ X_v.T) for name, X_v in shifts.items()}
    expected = adjustment.dof + float(np.trace(M))
    return BudgetResult(
        effects.labels,
        shifts,
        white,
        expected,
        math.sqrt(adjustment.vtpv / expected) if expected > 0 else float("nan"),
        consider=consider,
    )


def _linearised(
    solution: Solution, adjustment: Adjustment, excluded: frozenset[quality.Key]
) -> tuple[quality._Design, quality._Normal]:
    """The design and elimination of ``solution``'s graph at its values less ``excluded``: the
    adjustment's own (:class:`~cpsgraph.estimation.quality.Linearised`) when it was computed there,
    else made here (one design and one elimination less on every ``cpsgraph solve`` of a log with a
    budget)."""
    linear = adjustment.linear
    if linear is not None and linear.serves(solution.built, solution.values, excluded):
        return linear.D, linear.normal
    D = quality.design(solution.built, solution.values, excluded)
    return D, quality._Normal(D, solution.built.keys)


def _shifts_by_variable(D: quality._Design, X: FloatArray) -> dict[str, FloatArray]:
    columns: dict[str, list[int]] = {}
    for j, name in enumerate(D.names):
        columns.setdefault(name, []).append(j)
    return {name: X[cols] for name, cols in columns.items()}


def budget_global_test(vtpv: float, dof: int, M: FloatArray, alpha: float) -> GlobalTest:
    """vᵀPv against its distribution under the budget: Satterthwaite's c·χ²(ν) of the same mean and variance."""
    if dof <= 0:
        return GlobalTest(float(vtpv), float("nan"), float("nan"), float(alpha), None)
    mean = dof + float(np.trace(M))
    second = dof + 2 * float(np.trace(M)) + float(np.sum(M * M))
    c, nu = second / mean, mean**2 / second
    lower = c * chi2_ppf(alpha / 2, nu)
    upper = c * chi2_ppf(1 - alpha / 2, nu)
    return GlobalTest(float(vtpv), lower, upper, float(alpha), bool(lower <= vtpv <= upper))


def _retest(adjustment: Adjustment, D: quality._Design, R: FloatArray, M: FloatArray) -> None:
    """The adjustment's global test and w-tests under the budget (the components are D's, updated in place)."""
    adjustment.global_test = budget_global_test(adjustment.vtpv, adjustment.dof, M, adjustment.global_test.alpha)
    extra = dict(zip((c.key for c in D.components), np.sum(R[: len(D.components)] ** 2, axis=1), strict=True))
    for c in adjustment.components:
        s = float(extra.get(c.key, 0.0))
        if math.isfinite(c.w) and c.redundancy > 1e-9:
            c.w = (c.residual / c.sigma) / math.sqrt(c.redundancy + s)
            c.flagged = abs(c.w) > adjustment.critical_w
    adjustment.notes.append(
        "global test and w-tests under the error budget of log.yaml (its systematic covariance; "
        "the white-noise test is in summary.json's error_budget block)"
    )


def without_levelling_reading(log: CampaignLog, budget: ErrorBudget | None) -> CampaignLog:
    """The log with the levelling reading's noise taken out of its shot sigmas, where the budget says
    they include it as one per shot (elevation sigma^2 - s^2, azimuth sigma^2 - s^2 tan^2 el): the
    budget carries it once per stop instead (:func:`_inclinometer`).  Measured on 200 seeds of the
    indoor hall with only that source: NEES 3.57 with it per shot (pure instrument noise 2.86)."""
    reading = budget.inclinometer_reading_arcsec if budget is not None else None
    if reading is None or not reading.in_shot_sigmas or log.shot_frame != "levelled" or not log.n_shots:
        return log
    s2 = (reading.sigma * ARCSEC_TO_RAD) ** 2
    rae, sigmas = np.asarray(log.shots_rae, float), np.array(log.shot_sigmas_rae, float, copy=True)
    el = np.nan_to_num(rae[:, 2])
    white = np.column_stack([sigmas[:, 1] ** 2 - s2 * np.tan(el) ** 2, sigmas[:, 2] ** 2 - s2])
    bad = kinds.measured(rae[:, 1:]) & ~(white > 0)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        name = ("sigma_azimuth_rad", "sigma_elevation_rad")[k]
        raise LogFormatError(
            f"{log.source}/shots.csv: row {log.shot_rows[i]}: {name} {sigmas[i, k + 1]:g} is not above the "
            f"levelling reading's {reading.sigma:g}\" that log.yaml's error_budget.inclinometer_reading_arcsec "
            "says it includes (in_shot_sigmas)"
        )
    sigmas[:, 1:] = np.where(kinds.measured(rae[:, 1:]), np.sqrt(np.maximum(white, 0.0)), sigmas[:, 1:])
    return replace(log, shot_sigmas_rae=sigmas)


# --------------------------------------------------------------------------- the solve


def corrected_for_budget(
    log: CampaignLog, method: str = "batch", model: str = "fast", iterations: int = 2
) -> tuple[CampaignLog, FloatArray, list[int]]:
    """The log with the corner-cube offsets taken off (incidence from the solved geometry, iterated);
    unchanged without a ``corner_cube`` in its budget.  Returns it, the offsets and the shots where
    the data say the crew turned a prism.

    A shot near the incidence limit is two hypotheses (the crew turned the prism there or not):
    each is solved and the one of lower cost kept, shot by shot in log order (as the DIA adapts)."""
    from cpsgraph.estimation.build import build_graph
    from cpsgraph.estimation.solve import solve_built

    budget = budget_of(log)
    if budget is None or budget.corner_cube is None:
        return log, np.zeros((log.n_shots, 3)), []
    cc = budget.corner_cube

    def solved(decided: dict[int, bool], xyz: dict[str, FloatArray]) -> tuple[float, Solution, FloatArray]:
        offsets = corner_cube_corrections(log, xyz, cc, lambda i: decided.get(i, False))
        built = build_graph(corrected_log(log, offsets), model)  # type: ignore[arg-type]
        solution = solve_built(built, method)  # type: ignore[arg-type]
        return float(built.graph.error(solution.values)), solution, offsets

    solution = solve_built(build_graph(log, model), method)  # type: ignore[arg-type]
    decided: dict[int, bool] = {}
    for _ in range(iterations):
        xyz = solved_xyz(solution)
        cost, solution, offsets = solved(decided, xyz)
        xyz = solved_xyz(solution)
        while True:
            open_ = [i for i in prism_aims(log, xyz, cc, lambda i: decided.get(i, False)).ambiguous if i not in decided]
            if not open_:
                break
            cost_turned, turned_solution, turned_offsets = solved({**decided, open_[0]: True}, xyz)
            decided[open_[0]] = cost_turned < cost
            if decided[open_[0]]:
                cost, solution, offsets = cost_turned, turned_solution, turned_offsets
    return corrected_log(log, offsets), offsets, sorted(i for i, turned in decided.items() if turned)


def solve_with_budget(
    log: CampaignLog, method: str = "batch", model: str = "fast", **qc: object
) -> tuple[object, BudgetResult | None]:
    """``solve_with_quality_control`` on the budget-corrected log, then the budget's consider
    covariance and tests (:func:`apply_budget`); without a budget exactly the plain one."""
    from cpsgraph.estimation.build import build_graph
    from cpsgraph.estimation.snooping import solve_with_quality_control

    budget = budget_of(log)
    log = without_levelling_reading(log, budget)
    corrected, offsets, turned = corrected_for_budget(log, method, model)
    result = solve_with_quality_control(build_graph(corrected, model), method, **qc)  # type: ignore[arg-type]
    if budget is None or qc.get("robust"):
        return result, None
    applied = apply_budget(result.solution, result.adjustment, budget)
    measured = kinds.measured(log.shots_rae)
    applied.n_corrected = int(np.any(offsets != 0, axis=1).sum())
    applied.turned = [log.shot_rows[i] for i in turned]  # shots.csv rows
    record = np.asarray(log.shot_prism_turned, float)
    applied.recorded_turns = [log.shot_rows[i] for i in np.flatnonzero(record == 1)]
    applied.unrecorded = int(np.isnan(record).sum())
    if applied.n_corrected:
        applied.max_correction = {
            "max_range_m": float(np.max(np.abs(np.where(measured[:, 0], offsets[:, 0], 0.0)))),
            "max_angle_rad": float(np.max(np.abs(np.where(measured[:, 1:], offsets[:, 1:], 0.0)))),
        }
    return result, applied
