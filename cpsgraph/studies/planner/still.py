"""Candidates whose children stay still while the parent moves, stops and measures several times (paper §5).

The CPS-V paper (§5): "after the Step (3) in Fig. 1, the parent robot can move, stop, and measure the
environment repeatedly while the child robots keep stationary.  This strategy can reduce the number of CPS
cycle".  In the planned dance every parent move waits for a children's step of its own (a step lasts as long
as its longest move); those steps were 46-828 s of the plans the σ target left at 0.60-0.92 of the hand-made
durations (docs/planner.md).  Here both children hold their points ``hold`` parent moves (``hold.py``,
``stagger=False``: they move together, every ``hold``-th cycle), so the children's steps fall by about that
factor and each child point is shot from ``hold + 1`` stops; the parent's route, scans and coverage are the
candidate's.  The precision this costs is what the σ target may spend: these candidates are made only when
one is given (``budgets.target_sigma_m``), and the budgets' choice is exact as for every candidate.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from cpsgraph.studies.planner.candidate import (
    child_candidates,
    noise_free_campaign,
    scenario_and_scanner,
    white_sigma_xy_m,
)
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.duration import campaign_duration_s
from cpsgraph.studies.planner.front import Candidate
from cpsgraph.studies.planner.hold import held_experiment
from cpsgraph.studies.planner.site import Site

STILL_HOLDS = (2, 3, 4, 5)  # parent moves the children hold still together


def still_children_candidates(
    candidates: list[Candidate], site: Site, config: PlanConfig, floor: float
) -> list[Candidate]:
    """Each candidate covering ``floor``, danced with both children holding still 2 and 3 parent moves."""
    cells = child_candidates(site)
    out = []
    for c in candidates:
        if c.coverage_fraction < floor or c.hold != 1:
            continue
        for hold, at_scans in still_holds(config):
            experiment = held_experiment(c.experiment, site, cells, config, hold, stagger=False, at_scans=at_scans)
            if experiment is not None:
                out.append(rescheduled(c, experiment, site, hold))
    return out


def still_holds(config: PlanConfig) -> list[tuple[int, bool]]:
    """(hold, at scans) of the still-children dances tried: holds of 2-5 parent moves, and with the children
    driving while the parent scans the same holds ending where possible at scan stations."""
    return [
        (h, a) for h in STILL_HOLDS for a in (False, True) if a is False or config.robots.children_move_while_scanning
    ]


def rescheduled(base: Candidate, experiment: dict[str, Any], site: Site, hold: int) -> Candidate:
    """The candidate with another dance of the same parent route, replayed noise-free: white σ and duration anew;
    the scans are the base's (the same stops, the same true poses), so is the coverage."""
    scenario, scanner = scenario_and_scanner(dict(experiment, scene_file=str(site.source.resolve())), site)
    campaign = noise_free_campaign(scenario, site)
    speed = base.config.robots.speed_m_s
    summary = dict(
        base.summary,
        predicted_final_sigma_xy_m=white_sigma_xy_m(campaign),
        campaign_duration_s=campaign_duration_s(campaign, speed, scanner.scan_duration_s),
    )
    return replace(base, experiment=experiment, campaign=campaign, summary=summary, consider=None, hold=hold)
