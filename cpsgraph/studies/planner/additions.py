"""What a survey crew adds to a CPS dance for reliability: fixed 360-degree landmark prisms, more children.

Why a CPS dance has almost no redundancy in its azimuths (measured with ``quality.adjust``,
experiments/plan_reliability.md): every child point is shot from two parent stops, so a cycle with n
children has 4n horizontal components (range, azimuth) and 2n + 3 horizontal unknowns (the children's xy,
the next stop's x, y, yaw): 2n - 3 horizontal degrees of freedom, a mean redundancy of (2n - 3) / 4n
(2 children: 0.125, below 0.2 whatever the geometry).  What the checks are - the 2n - 3 shape
invariants of the children's points (with two children their distance) - is measured from both stops;
an azimuth enters one by its lateral sigma ``sigma_az * rho``, a range by ``sigma_r``, and the precise one
is the one left unchecked: an azimuth's redundancy is about ``q / (1 + q)`` of its share, ``q = (sigma_az
rho / sigma_r)^2`` (5", 3 mm: ``rho / 124 m`` squared, 0.026 at 20 m).  Children on opposite sides of the
stop (the formation that is best for the precision) make the distance ``r1 + r2``, free of azimuths:
their redundancy is 0.  A repeated set from the same stop checks a direction against itself, not against
its stop's orientation unknown.

What raises it: a point that several stops shoot.  A landmark prism (a crew member's tripod, set once)
seen from m stops adds 2m horizontal components for 2 unknowns, fixes the stops' orientations and
positions, and so also checks the children's ranges; it bounds the largest effect of an undetected
blunder (external reliability) by an order of magnitude.  The children's azimuths stay near ``q / (1 +
q)``: a child point is still intersected from two stops only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from cpsgraph.errors import ConfigError
from cpsgraph.geometry import FloatArray
from cpsgraph.studies.planner.candidate import (
    CHILD_GRID_M,
    candidate_consider,
    child_candidates,
    plan_candidate,
    replay,
)
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.front import Candidate
from cpsgraph.studies.planner.hold import HOLDS, held_experiment
from cpsgraph.studies.planner.landmarks import LandmarkSites, with_landmarks
from cpsgraph.studies.planner.reliability import (
    MAX_EXTRA_CHILDREN,
    Reliability,
    constraint_text,
    predicted_reliability,
)
from cpsgraph.studies.planner.site import Site

# Assumed (no document gives it): a crew member carries a tripod with a 360-degree prism to its mark, sets it
# up and levels it while the robots dance; counted once per landmark in the plan's duration.
LANDMARK_SETUP_S = 120.0
MAX_LANDMARKS = 6  # tripods with 360-degree prisms a crew brings (assumed); the indoor hall needs six (docs/planner.md)
# The shortfall below which a landmark is placed when only --max-mdb-effect is set (the redundancy the issue names).
DEFAULT_REDUNDANCY_TARGET = 0.2


@dataclass
class Addition:
    """One addition to try: its duration (known before its replay), how it is made, how long children hold
    still (1: the planned dance), and its reliability once evaluated."""

    duration_s: float
    make: Callable[[], Candidate]
    hold: int = 1
    reliability: Reliability | None = None
    _candidate: Candidate | None = field(default=None, repr=False)

    @classmethod
    def of(cls, candidate: Candidate, hold: int = 1) -> Addition:
        return cls(candidate.duration_s, lambda: candidate, hold, None, candidate)

    @property
    def candidate(self) -> Candidate:
        if self._candidate is None:
            self._candidate = self.make()
        return self._candidate

    @property
    def landmarks(self) -> list[dict[str, Any]]:
        return list(self.candidate.experiment["scenario"].get("landmarks", []))

    @property
    def text(self) -> str:
        held = "" if self.hold == 1 else f", children holding {self.hold} moves"
        return f"{self.candidate.config.robots.n_children} children, {len(self.landmarks)} landmarks{held}"

    def record(self) -> dict[str, Any]:
        """plan.json ``reliability.options``: what it adds, its duration, white sigma and reliability."""
        assert self.reliability is not None
        return {
            "n_children": self.candidate.config.robots.n_children,
            "n_landmarks": len(self.landmarks),
            "children_hold_moves": self.hold,
            "campaign_duration_s": self.candidate.duration_s,
            "predicted_final_sigma_xy_m": self.candidate.white_sigma_m,
            "reliability": self.reliability.summary(),
        }


def meet_reliability(chosen: Candidate, site: Site, config: PlanConfig) -> tuple[Candidate, dict[str, Any]]:
    """The chosen plan's reliability; with constraints, the crew's addition (landmark prisms, a third or fourth
    child, children holding still for backsights, combinations) that meets them at the least extra duration -
    tried in order of duration, the first that meets wins - or one ConfigError line saying the best reached."""
    b = config.budgets
    own = predicted_reliability(chosen.campaign, config.method)
    record: dict[str, Any] = {"predicted": own.summary(), "n_children": config.robots.n_children, "n_landmarks": 0}
    if b.min_redundancy is None and b.max_mdb_effect_m is None:
        return chosen, record
    record["constraints"] = {"min_redundancy": b.min_redundancy, "max_mdb_effect_m": b.max_mdb_effect_m}
    if own.meets(b.min_redundancy, b.max_mdb_effect_m):
        return chosen, record | {"met": True, "extra_duration_s": 0.0}
    tried: list[Addition] = []
    for addition in additions_by_duration(chosen, site, config):
        addition.reliability = predicted_reliability(addition.candidate.campaign, config.method)
        tried.append(addition)
        if addition.reliability.meets(b.min_redundancy, b.max_mdb_effect_m):
            break
    else:
        raise ConfigError(
            f"plan: no addition ({MAX_LANDMARKS} landmark prisms, {config.robots.n_children + MAX_EXTRA_CHILDREN} "
            f"children, children holding {'/'.join(map(str, HOLDS))} moves, or combinations) meets "
            f"{constraint_text(b.min_redundancy, b.max_mdb_effect_m)}: {_best_reached(tried)}"
        )
    other = addition.candidate
    other.consider = candidate_consider(other, site, config)
    unconstrained = chosen.point() | {"predicted_final_sigma_xy_consider_m": chosen.sigma_m}
    return other, {
        "predicted": addition.reliability.summary(),
        "n_children": other.config.robots.n_children,
        "n_landmarks": len(addition.landmarks),
        "landmarks_xy_m": [lm["xy_m"] for lm in addition.landmarks],
        "children_hold_moves": addition.hold,
        "constraints": record["constraints"],
        "met": True,
        "extra_duration_s": other.duration_s - chosen.duration_s,
        "without_constraints": unconstrained | {"reliability": own.summary()},
        "options": [a.record() for a in tried],
    }


def additions_by_duration(chosen: Candidate, site: Site, config: PlanConfig) -> list[Addition]:
    """Every addition, shortest first: the bases (:func:`addition_bases`), each also with 1..MAX_LANDMARKS
    landmark prisms (a landmark adds its setup time and nothing else to the duration, so the order is known
    before the landmarks' replays, which are made when the addition is tried)."""
    out: list[Addition] = []
    for base in addition_bases(chosen, site, config):
        if base.candidate is not chosen:
            out.append(base)
        c = base.candidate
        target = config.budgets.min_redundancy or DEFAULT_REDUNDANCY_TARGET
        sites = LandmarkSites(c.experiment, site, _free_cells(c, site), config, target)
        out += [
            Addition(
                c.duration_s + k * LANDMARK_SETUP_S,
                partial(_with_first_landmarks, c, sites, k, site, config),
                base.hold,
            )
            for k in range(1, min(MAX_LANDMARKS, int(sites.eligible.sum())) + 1)
        ]
    return sorted(out, key=lambda a: a.duration_s)


def reliability_options(chosen: Candidate, site: Site, config: PlanConfig) -> list[Addition]:
    """Every addition evaluated (the study of experiments/run_plan_reliability.py)."""
    options = additions_by_duration(chosen, site, config)
    for a in options:
        a.reliability = predicted_reliability(a.candidate.campaign, config.method)
    return options


def addition_bases(chosen: Candidate, site: Site, config: PlanConfig) -> list[Addition]:
    """The chosen plan, with a third and a fourth child (the same stations, the children planned again), and
    each of those danced with children holding still ``HOLDS`` parent moves (``hold.py``), each replayed."""
    bases = [Addition.of(chosen)]
    for extra in range(1, MAX_EXTRA_CHILDREN + 1):
        robots = config.robots.model_copy(update={"n_children": config.robots.n_children + extra})
        more = chosen.config.model_copy(update={"robots": robots})
        scene_file = chosen.experiment["scene_file"]
        other = plan_candidate(
            site, more, chosen.stations, chosen.n_stations, site.source, scene_file, None, chosen.restart
        )
        if other is not None:
            bases.append(Addition.of(other))
    held = []
    for base in bases:
        dances: list[Any] = []
        for hold in HOLDS:
            experiment = held_experiment(base.candidate.experiment, site, child_candidates(site), config, hold)
            if experiment is not None and _dance_of(experiment) not in dances:  # a short route: all holds alike
                dances.append(_dance_of(experiment))
                held.append(Addition.of(replayed(base.candidate, experiment, site, config), hold))
    return bases + held


def _dance_of(experiment: dict[str, Any]) -> tuple[Any, Any]:
    scenario = experiment["scenario"]
    return scenario["dance"], scenario["formation"]


def _free_cells(candidate: Candidate, site: Site) -> FloatArray:
    """Child cells two grid steps from every stop and child point of the candidate (where a landmark may stand)."""
    scenario = candidate.experiment["scenario"]
    taken = np.vstack(
        [np.asarray(scenario["route"]["stops_xy_m"], float)]
        + [np.asarray(c["stops_xy_m"], float) for c in scenario["formation"]["children"]]
    )
    cells = child_candidates(site)
    return cells[np.min(np.linalg.norm(cells[:, None] - taken[None], axis=2), axis=1) >= 2 * CHILD_GRID_M]


def replayed(base: Candidate, experiment: dict[str, Any], site: Site, config: PlanConfig) -> Candidate:
    """The candidate with another experiment (a changed dance, landmarks), replayed noise-free."""
    done = [] if base.restart is None else base.restart.T_world_scans
    campaign, coverage, summary = replay(dict(experiment, scene_file=str(site.source.resolve())), site, config, done)
    return replace(base, experiment=experiment, campaign=campaign, coverage=coverage, summary=summary, consider=None)


def _with_first_landmarks(base: Candidate, sites: LandmarkSites, k: int, site: Site, config: PlanConfig) -> Candidate:
    return with_landmark_prisms(base, sites.first(k), site, config)


def with_landmark_prisms(base: Candidate, landmarks_xy: FloatArray, site: Site, config: PlanConfig) -> Candidate:
    """The candidate with landmark prisms at ``landmarks_xy``, replayed; their setup time is in its duration."""
    out = replayed(base, with_landmarks(base.experiment, landmarks_xy), site, config)
    out.summary["campaign_duration_s"] += len(landmarks_xy) * LANDMARK_SETUP_S
    return out


def _best_reached(tried: list[Addition]) -> str:
    def mdb(a: Addition) -> float:
        assert a.reliability is not None
        return a.reliability.summary()["max_mdb_effect_m"] or np.inf  # type: ignore[return-value]

    by_r = max(tried, key=lambda a: a.reliability.summary()["min_redundancy"])  # type: ignore[union-attr]
    by_mdb = min(tried, key=mdb)
    return (
        f"best min redundancy {by_r.reliability.summary()['min_redundancy']:.3f} ({by_r.text}), "  # type: ignore[union-attr]
        f"largest MDB effect {mdb(by_mdb) * 1000:.1f} mm ({by_mdb.text})"
    )
