"""Candidate plans, their trade-off front over (duration, consider sigma, coverage), and the budgets' choice.

A candidate takes the first k stations of the greedy order (``stations.station_order``) and a
longest parent leg, and is planned whole (route, children, dance) and replayed noise-free (duration,
white sigma, coverage exactly as ``cpsgraph run`` counts them).  The consider sigma (one solve per
systematic draw, the costly part) is computed only where the choice needs it, exactly: the white
sigma is a lower bound of the consider sigma (the consider covariance is the white one plus positive
terms), so with a duration budget the candidates are taken in order of their white sigma until the
next one's white sigma exceeds the best consider sigma found; with a sigma target in order of
duration until one meets it.  Then up to ``objective.front_points`` more candidates, spread by
duration along the front of the cheap figures, so the front shows what another half hour buys.
The front (``plan_front.json``) is the non-dominated set of the candidates whose consider sigma was
computed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cpsgraph.errors import ConfigError
from cpsgraph.geometry import FloatArray
from cpsgraph.mapping.coverage import CoverageAccumulator
from cpsgraph.sim.simulate import SimulatedCampaign
from cpsgraph.studies.planner.budgets import DEFAULT_COVERAGE_SHARE, BudgetsConfig
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.consider import ConsiderBudget
from cpsgraph.studies.planner.formation import FormationPlan
from cpsgraph.studies.planner.replan import Restart
from cpsgraph.studies.planner.stations import StationChoice

logger = logging.getLogger(__name__)

LEG_SHARES = (1.0, 0.75, 0.5)  # candidate longest legs: these shares of objective.max_leg_m
# Candidate weights of a child's move (x objective.child_move_weight_per_m, at the longest leg): children that
# move less make shorter cycles (a step lasts as long as its longest move) at some cost in sigma.
MOVE_WEIGHT_FACTORS = (5.0, 20.0)
DENSE_PREFIXES = 8  # every station count up to this, then counts ~15 % apart
PREFIX_GROWTH = 1.15
TIE_S = 1e-6  # durations this close are one: the choice then takes the lower consider sigma


@dataclass(eq=False)
class Candidate:
    n_stations: int  # stations asked of the greedy order (fewer after the prefix is pruned)
    config: PlanConfig  # the PLAN.yaml with this candidate's variant of the objective (legs, child-move weight)
    stations: StationChoice
    stops_xy: FloatArray
    scan_stops: set[int]
    formation: FormationPlan
    experiment: dict[str, Any]
    campaign: SimulatedCampaign
    coverage: CoverageAccumulator
    summary: dict[str, float | int]
    consider: ConsiderBudget | None = None
    restart: Restart | None = None  # plan --from: the measured part of the campaign
    hold: int = 1  # parent moves the children hold still (1: they move every cycle; still.py)

    @property
    def max_leg_m(self) -> float:
        return self.config.objective.max_leg_m

    @property
    def duration_s(self) -> float:
        return float(self.summary["campaign_duration_s"])

    @property
    def white_sigma_m(self) -> float:
        return float(self.summary["predicted_final_sigma_xy_m"])

    @property
    def coverage_fraction(self) -> float:
        return float(self.summary["coverage_fraction"])

    @property
    def sigma_m(self) -> float:
        """The consider sigma (NaN until evaluated)."""
        return float("nan") if self.consider is None else self.consider.sigma_xy_m

    def point(self) -> dict[str, float | int]:
        return {
            "campaign_duration_s": self.duration_s,
            "predicted_final_sigma_xy_consider_m": self.sigma_m,
            "predicted_final_sigma_xy_m": self.white_sigma_m,
            "coverage_fraction": self.coverage_fraction,
            "n_scans": int(self.summary["n_scans"]),
            "n_stops": int(self.summary["n_stops"]),
            "max_leg_m": self.max_leg_m,
            "child_move_weight_per_m": self.config.objective.child_move_weight_per_m,
            "n_stations_asked": self.n_stations,
            "children_hold_moves": self.hold,
            "children_move_while_scanning": self.config.robots.children_move_while_scanning,
        }


def prefix_counts(n: int) -> list[int]:
    """Station counts 2..n: every one up to DENSE_PREFIXES, then ~15 % apart, n last."""
    counts = list(range(2, min(n, DENSE_PREFIXES) + 1))
    k = DENSE_PREFIXES
    while k < n:
        k = min(n, max(k + 1, round(k * PREFIX_GROWTH)))
        counts.append(k)
    return counts


def variants(config: PlanConfig) -> list[PlanConfig]:
    """The config of every candidate variant: the legs of LEG_SHARES, then heavier child-move weights."""
    o = config.objective
    objectives = [o.model_copy(update={"max_leg_m": o.max_leg_m * share}) for share in LEG_SHARES]
    objectives += [
        o.model_copy(update={"child_move_weight_per_m": o.child_move_weight_per_m * f}) for f in MOVE_WEIGHT_FACTORS
    ]
    return [config.model_copy(update={"objective": v}) for v in objectives]


def dominates(a: Candidate, b: Candidate) -> bool:
    """a no worse than b in duration, consider sigma and coverage, and better in one."""
    no_worse = a.duration_s <= b.duration_s and a.sigma_m <= b.sigma_m and a.coverage_fraction >= b.coverage_fraction
    better = a.duration_s < b.duration_s or a.sigma_m < b.sigma_m or a.coverage_fraction > b.coverage_fraction
    return no_worse and better


def non_dominated(candidates: list[Candidate]) -> list[Candidate]:
    """The evaluated candidates no other evaluated one dominates, by duration."""
    done = [c for c in candidates if c.consider is not None]
    front = [c for c in done if not any(dominates(o, c) for o in done if o is not c)]
    return sorted(front, key=lambda c: (c.duration_s, c.sigma_m))


def unique(candidates: list[Candidate]) -> list[Candidate]:
    """One candidate per distinct plan (two legs often give the same stops)."""
    seen: dict[bytes, Candidate] = {}
    for c in candidates:
        children = [np.asarray(ch["stops_xy_m"], float) for ch in c.experiment["scenario"]["formation"]["children"]]
        key = np.round(np.vstack([c.stops_xy, *children]), 3).tobytes() + bytes([c.hold])  # the children as danced
        seen.setdefault(key, c)
    return list(seen.values())


def evaluate_consider(
    candidates: list[Candidate],
    consider: Callable[[Candidate], ConsiderBudget],
    budgets: BudgetsConfig,
    floor: float,
    front_points: int,
) -> int:
    """Fill ``consider`` where the choice needs it (exactly: branch and bound on the white sigma, a lower
    bound of the consider sigma), then on up to ``front_points`` more spread along the front by duration."""

    def fill(c: Candidate) -> float:
        if c.consider is None:
            c.consider = consider(c)
        return c.sigma_m

    feasible = [
        c for c in candidates if c.coverage_fraction >= floor and c.duration_s <= (budgets.max_duration_s or np.inf)
    ]
    if budgets.max_duration_s is not None and budgets.priority == "coverage" and feasible:
        most = max(c.coverage_fraction for c in feasible)
        feasible = [c for c in feasible if c.coverage_fraction >= most]
    # Equal durations happen (children's steps hidden whole in the scans, duration.py): the choice takes the lower
    # sigma of those, so every candidate as short as the first that meets the target (or the shortest) is filled.
    if budgets.target_sigma_m is not None:
        met = np.inf
        for c in sorted(feasible, key=lambda c: c.duration_s):  # the first to meet the target is the choice
            if c.duration_s > met + TIE_S:
                break
            if c.white_sigma_m <= budgets.target_sigma_m and fill(c) <= budgets.target_sigma_m:
                met = min(met, c.duration_s)
    elif budgets.max_duration_s is not None:
        best = np.inf
        for c in sorted(feasible, key=lambda c: c.white_sigma_m):
            if c.white_sigma_m >= best:
                break
            best = min(best, fill(c))
    elif feasible:
        shortest = min(c.duration_s for c in feasible)
        for c in feasible:
            if c.duration_s <= shortest + TIE_S:
                fill(c)
    cheap = [c for c in candidates if not any(_white_dominates(o, c) for o in candidates if o is not c)]
    cheap.sort(key=lambda c: c.duration_s)
    for i in np.unique(np.linspace(0, len(cheap) - 1, min(front_points, len(cheap))).round().astype(int)):
        fill(cheap[i])
    n = sum(c.consider is not None for c in candidates)
    logger.info("front: consider sigma of %d of %d candidates", n, len(candidates))
    return n


def _white_dominates(a: Candidate, b: Candidate) -> bool:
    """a is no longer, covers no less and its white sigma is below b's (the cheap figures)."""
    return (
        a.duration_s <= b.duration_s
        and a.coverage_fraction >= b.coverage_fraction
        and a.white_sigma_m <= b.white_sigma_m
        and (a.duration_s, -a.coverage_fraction, a.white_sigma_m)
        != (b.duration_s, -b.coverage_fraction, b.white_sigma_m)
    )


def coverage_floor(candidates: list[Candidate], budgets: BudgetsConfig) -> float:
    if budgets.min_coverage is not None:
        return budgets.min_coverage
    return DEFAULT_COVERAGE_SHARE * max(c.coverage_fraction for c in candidates)


def choose(candidates: list[Candidate], budgets: BudgetsConfig, floor: float) -> Candidate:
    """The budgets' plan among the evaluated candidates, or one ConfigError line saying what is reachable.

    target sigma: the shortest plan at or below it (and within the duration budget, if any);
    duration budget: the lowest consider sigma within it (``priority: sigma``) or the most coverage
    within it, then the lowest sigma (``priority: coverage``); neither: the shortest plan.
    Every plan covers at least ``floor``.
    """
    covering = [c for c in candidates if c.coverage_fraction >= floor]
    if not covering:
        best = max(c.coverage_fraction for c in candidates)
        raise ConfigError(f"plan: no candidate covers {floor:.3f} of the target surfaces (the most: {best:.3f})")
    feasible = covering
    if budgets.max_duration_s is not None:
        feasible = [c for c in covering if c.duration_s <= budgets.max_duration_s]
        if not feasible:
            shortest = min(c.duration_s for c in covering)
            raise ConfigError(
                f"plan: no candidate covering {floor:.3f} fits --max-duration {budgets.max_duration_s:.0f} s "
                f"(the shortest takes {shortest:.0f} s)"
            )
    done = [c for c in feasible if c.consider is not None]
    if budgets.target_sigma_m is not None:
        meeting = [c for c in done if c.sigma_m <= budgets.target_sigma_m]
        if not meeting:
            lowest = min(c.sigma_m for c in done) if done else min(c.white_sigma_m for c in feasible)
            raise ConfigError(
                f"plan: no candidate reaches --target-sigma {budgets.target_sigma_m * 1000:.1f} mm "
                f"(the lowest consider sigma within the other budgets: {lowest * 1000:.1f} mm)"
            )
        return min(meeting, key=lambda c: (_tied(c.duration_s, meeting), c.sigma_m))
    if budgets.max_duration_s is not None and budgets.priority == "coverage":
        return min(done, key=lambda c: (-c.coverage_fraction, c.sigma_m, c.duration_s))
    if budgets.max_duration_s is not None:
        return min(done, key=lambda c: (c.sigma_m, c.duration_s))
    return min(done, key=lambda c: (_tied(c.duration_s, done), c.sigma_m))


def _tied(duration_s: float, among: list[Candidate]) -> float:
    """A duration as the choice compares it: within ``TIE_S`` of the shortest among ``among`` counts as it."""
    shortest = min(c.duration_s for c in among)
    return shortest if duration_s <= shortest + TIE_S else duration_s


def front_record(
    candidates: list[Candidate], chosen: Candidate, budgets: BudgetsConfig, floor: float
) -> dict[str, Any]:
    """plan_front.json: the non-dominated plans (by duration), the chosen one marked, and the budgets."""
    front = non_dominated(candidates)
    if not any(c is chosen for c in front):  # the chosen plan's formation was re-ranked by its consider sigma
        front = non_dominated([*front, chosen])
    points = [dict(c.point(), chosen=c is chosen) for c in front]
    return {
        "objectives": {
            "campaign_duration_s": "minimise",
            "predicted_final_sigma_xy_consider_m": "minimise",
            "coverage_fraction": "maximise",
        },
        "budgets": budgets.model_dump(mode="json") | {"coverage_floor": floor},
        "n_candidates": len(candidates),
        "n_consider_evaluated": sum(c.consider is not None for c in candidates),
        "front": points,
    }
