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

import copy
from typing import Any

import numpy as np

from cpsgraph.geometry import FloatArray
from cpsgraph.sim.error_sources import measurable
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.site import Site

LANDMARK_HEIGHT_M = 1.0  # a 360-degree prism on a tripod
# Assumed (no document gives it): a crew member carries a tripod with a 360-degree prism to its mark, sets it
# up and levels it while the robots dance; counted once per landmark in the plan's duration.
LANDMARK_SETUP_S = 120.0
MAX_LANDMARKS = 4
MIN_LANDMARK_SPACING_M = 4.0


def landmark_sites(site: Site, stops_xy: FloatArray, cells_xy: FloatArray, config: PlanConfig, n: int) -> FloatArray:
    """Up to ``n`` landmark positions (k, 2) among ``cells_xy``: each the one the most parent stops see in range
    (ties: the farthest from those chosen, for well-spread directions), at least two stops, spaced apart."""
    stops_xyz = site.lift(np.asarray(stops_xy, float), config.robots.parent_instrument_height_m)
    prisms = site.lift(cells_xy, LANDMARK_HEIGHT_M)
    ts = config.instruments.total_station
    seen = np.zeros((len(stops_xyz), len(prisms)), bool)
    for s, a in enumerate(stops_xyz):
        ok = measurable(np.linalg.norm(prisms - a, axis=1), ts, config.errors)
        ok[ok] = site.raycaster.line_of_sight_many(np.broadcast_to(a, prisms[ok].shape), prisms[ok])
        seen[s] = ok
    count = seen.sum(axis=0).astype(float)
    chosen: list[int] = []
    extent = float(np.ptp(cells_xy, axis=0).max()) + 1.0
    for _ in range(n):
        gap = (
            np.min(np.linalg.norm(cells_xy[:, None, :] - cells_xy[chosen][None, :, :], axis=2), axis=1)
            if chosen
            else np.full(len(cells_xy), extent)
        )
        score = np.where((count >= 2) & (gap >= MIN_LANDMARK_SPACING_M), count + gap / extent, -np.inf)
        if not np.isfinite(score.max()):
            break
        chosen.append(int(np.argmax(score)))
    return cells_xy[chosen]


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
