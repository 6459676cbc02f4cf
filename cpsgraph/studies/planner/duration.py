"""How long a campaign takes: the robots' moves at their speed plus the parent's scans.

Robots that move in the same dance step move at the same time (the step lasts as long as its
longest move); a scan takes the CPS-V's 37.8 s (paper §3.1, ``REAL_SCAN_DURATION_S``).  Shots are
not timed (the paper gives no figure; a total station's measurement takes seconds, small beside a
scan).  The speed is an assumption (the paper gives none): 0.5 m/s, a cautious walking pace for a
tracked robot carrying a total station, for parent and children alike.
"""

from __future__ import annotations

import itertools
from collections import defaultdict

import numpy as np

from cpsgraph.sensors.laser_scanner import REAL_SCAN_DURATION_S
from cpsgraph.sim.simulate import SimulatedCampaign

DEFAULT_SPEED_M_S = 0.5


def step_move_lengths(campaign: SimulatedCampaign) -> dict[int, list[float]]:
    """Dance step -> the lengths (m) of the moves made in it (parent and children; children start at the first stop)."""
    moves: dict[int, list[float]] = defaultdict(list)
    stops = campaign.parent_stops
    xyz = {s: campaign.T_world_station[s].translation() for s in stops}
    for a, b in itertools.pairwise(stops):
        moves[campaign.cps_step[b]].append(float(np.linalg.norm(xyz[b] - xyz[a])))
    for slot in campaign.scenario.formation.children:
        previous = xyz[stops[0]]
        k = 0
        while f"{slot.name}_{k:04d}" in campaign.p_world_point:
            name = f"{slot.name}_{k:04d}"
            p = campaign.p_world_point[name]
            moves[campaign.cps_step[name]].append(float(np.linalg.norm(p[:2] - previous[:2])))
            previous, k = p, k + 1
    return dict(moves)


def campaign_duration_s(
    campaign: SimulatedCampaign, speed_m_s: float = DEFAULT_SPEED_M_S, scan_duration_s: float = REAL_SCAN_DURATION_S
) -> float:
    moving = sum(max(lengths) for lengths in step_move_lengths(campaign).values()) / speed_m_s
    return float(moving + len(campaign.scan_stations) * scan_duration_s)


def duration_parts(
    campaign: SimulatedCampaign, speed_m_s: float = DEFAULT_SPEED_M_S, scan_duration_s: float = REAL_SCAN_DURATION_S
) -> dict[str, float]:
    """Where a campaign's time goes (:func:`campaign_duration_s` is ``scans_s + parent_moves_s + child_moves_s``):
    the scans, the steps in which the parent moves, the steps in which children move alone; and two figures for
    the question what a plan's duration could be: ``floor_s`` (scans and the parent's travel: children that took
    no time) and ``scan_overlap_s``, the child-move time that falls within the parent's preceding scan (the
    children driving on while it scans, which the dance does not do)."""
    moves = step_move_lengths(campaign)
    parent_steps = {campaign.cps_step[s] for s in campaign.parent_stops[1:]}
    step_s = {k: max(lengths) / speed_m_s for k, lengths in moves.items()}
    scans = sorted(campaign.cps_step[s] for s in campaign.scan_stations)
    child_steps = sorted(k for k in step_s if k not in parent_steps)
    overlap = 0.0
    for scan in scans:  # the first children's move after a scan, before the parent moves again
        after = [k for k in child_steps if k > scan and not any(scan < p < k for p in parent_steps)]
        overlap += min(step_s[after[0]], scan_duration_s) if after else 0.0
    scans_s = len(campaign.scan_stations) * scan_duration_s
    parent_s = sum(step_s[k] for k in parent_steps if k in step_s)
    return {
        "scans_s": scans_s,
        "parent_moves_s": parent_s,
        "child_moves_s": sum(step_s[k] for k in child_steps),
        "floor_s": scans_s + campaign.distance_traveled_m / speed_m_s,
        "scan_overlap_s": overlap,
    }
