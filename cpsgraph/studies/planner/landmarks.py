"""Where a crew sets its landmark prisms: chosen by the redundancy each one gives, not by how many stops see it.

Placed by the number of parent stops in sight alone, a landmark on the outdoor building stood 29 m west of
the start, seen by many stops from nearly one direction: its own azimuths from the first two stops had
redundancy 0.007 and 0.02, the weakest components of the plan (docs/planner.md).  Here every landmark is
chosen greedily by the product's quality control: among the free cells that at least MIN_LANDMARK_VIEWERS
stops see in range (a point shot from two stops leaves its azimuths unchecked, ``hold.py``), a shortlist
spread over the site is each added to the noise-free replay of the dance (no scans: a landmark changes no
scan) and adjusted (``reliability.predicted_reliability``); the one with the highest smallest redundancy
wins, ties by the least total shortfall below the target - so a landmark whose own azimuths would be the
weakest is not taken while another raises the rest.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from cpsgraph.geometry import FloatArray
from cpsgraph.sim.error_sources import measurable
from cpsgraph.studies.planner.candidate import noise_free_campaign, scenario_and_scanner
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.reliability import predicted_reliability
from cpsgraph.studies.planner.site import Site

LANDMARK_HEIGHT_M = 1.0  # a 360-degree prism on a tripod
MIN_LANDMARK_SPACING_M = 4.0
# A point shot from two stops only is intersected by its two azimuths, which nothing then checks (hold.py):
# a landmark is placed where at least three stops see it.
MIN_LANDMARK_VIEWERS = 3
# Cells adjusted per landmark: the outdoor building's 11-cycle replay adjusts in ~0.3 s, so six landmarks
# cost ~6 x 12 adjustments a base.  Spread by farthest-point sampling, 12 cells 20-30 m apart outdoors.
SHORTLIST = 12


def with_landmarks(experiment: dict[str, Any], landmarks_xy: FloatArray) -> dict[str, Any]:
    """The experiment config with 360-degree landmark prisms L1.. at ``landmarks_xy``, shot from every stop in
    sight (``landmark_rule: all_in_sight``, the simulator's default)."""
    out = copy.deepcopy(experiment)
    out["scenario"]["landmarks"] = [
        {
            "name": f"L{i + 1}",
            "xy_m": [round(float(x), 3), round(float(y), 3)],
            "height_m": LANDMARK_HEIGHT_M,
            "reflector": "prism_360",
        }
        for i, (x, y) in enumerate(np.asarray(landmarks_xy, float))
    ]
    return out


def viewers(site: Site, stops_xy: FloatArray, cells_xy: FloatArray, config: PlanConfig) -> np.ndarray:
    """(M,) how many parent stops see a landmark prism on each cell in the total station's range."""
    stops_xyz = site.lift(np.asarray(stops_xy, float), config.robots.parent_instrument_height_m)
    prisms = site.lift(cells_xy, LANDMARK_HEIGHT_M)
    count = np.zeros(len(prisms), int)
    for a in stops_xyz:
        ok = measurable(np.linalg.norm(prisms - a, axis=1), config.instruments.total_station, config.errors)
        ok[ok] = site.raycaster.line_of_sight_many(np.broadcast_to(a, prisms[ok].shape), prisms[ok])
        count += ok
    return count


def shortlist(cells_xy: FloatArray, eligible: np.ndarray, chosen_xy: FloatArray, k: int) -> np.ndarray:
    """Up to ``k`` indices of eligible cells spread over the site (farthest-point sampling), none within
    MIN_LANDMARK_SPACING_M of a landmark already chosen."""
    gap = np.full(len(cells_xy), np.inf)
    for p in np.asarray(chosen_xy, float).reshape(-1, 2):
        gap = np.minimum(gap, np.linalg.norm(cells_xy - p, axis=1))
    pool = np.flatnonzero(eligible & (gap >= MIN_LANDMARK_SPACING_M))
    if len(pool) == 0:
        return pool
    picked = [int(pool[np.argmax(np.linalg.norm(cells_xy[pool] - cells_xy[pool].mean(axis=0), axis=1))])]
    spread = np.linalg.norm(cells_xy[pool] - cells_xy[picked[0]], axis=1)
    while len(picked) < min(k, len(pool)):
        picked.append(int(pool[np.argmax(spread)]))
        spread = np.minimum(spread, np.linalg.norm(cells_xy[pool] - cells_xy[picked[-1]], axis=1))
    return np.array(picked)


class LandmarkSites:
    """Landmark positions for one dance, chosen one at a time (and only when an addition asks for them) by the
    reliability of the noise-free replay with them: the highest smallest redundancy, then the least shortfall
    sum(max(0, target - r)); ``first(k)`` is the greedy order's first k."""

    def __init__(
        self, experiment: dict[str, Any], site: Site, cells_xy: FloatArray, config: PlanConfig, target: float
    ) -> None:
        self.experiment, self.site, self.cells_xy, self.config, self.target = experiment, site, cells_xy, config, target
        stops_xy = np.asarray(experiment["scenario"]["route"]["stops_xy_m"], float)
        self.eligible = viewers(site, stops_xy, cells_xy, config) >= MIN_LANDMARK_VIEWERS
        self.chosen = np.zeros((0, 2))
        self.exhausted = False

    def first(self, k: int) -> FloatArray:
        while len(self.chosen) < k and not self.exhausted:
            self._add_one()
        return self.chosen[:k]

    def _add_one(self) -> None:
        scored = []
        for i in shortlist(self.cells_xy, self.eligible, self.chosen, SHORTLIST):
            trial = np.vstack([self.chosen, self.cells_xy[i]])
            r = landmarks_redundancy(with_landmarks(self.experiment, trial), self.site, self.config)
            scored.append((float(r.min()), -float(np.maximum(0.0, self.target - r).sum()), int(i)))
        if not scored:
            self.exhausted = True
            return
        self.chosen = np.vstack([self.chosen, self.cells_xy[max(scored)[2]]])


def landmarks_redundancy(experiment: dict[str, Any], site: Site, config: PlanConfig) -> np.ndarray:
    """Every shot component's redundancy number of the experiment's noise-free replay (no scans)."""
    scenario, _ = scenario_and_scanner(dict(experiment, scene_file=str(site.source.resolve())), site)
    return predicted_reliability(noise_free_campaign(scenario, site), config.method).redundancy
