"""How long a campaign takes: the robots' moves at their speed plus the parent's scans.

Robots that move in the same dance step move at the same time (the step lasts as long as its
longest move); a scan takes the CPS-V's 37.8 s (paper §3.1, ``REAL_SCAN_DURATION_S``).  Shots are
not timed (the paper gives no figure; a total station's measurement takes seconds, small beside a
scan).  The speed is an assumption (the paper gives none): 0.5 m/s, a cautious walking pace for a
tracked robot carrying a total station, for parent and children alike.

**Children driving while the parent scans** (a dance step's ``while_scanning``, what the planner writes by
default, ``robots.children_move_while_scanning``).  The paper fixes the order of a CPS cycle (Fig. 1: the
children move, the parent shoots them, moves, shoots them again) and says the parent "captures 3D range
images at each static position" (§3.2); it says nothing of what the children do during the 37.8 s scan.
The parent's pose at a stop is fixed by the shots it made on arriving, before the scan, and the scan needs
only the parent still; the children's next points are shot after the scan.  So the children may start their
next move when the scan starts: the log (every shot, every pose) is the same, only the clock differs.  The
children drive through the scanner's view meanwhile (the simulator does not put robots in the scans; a real
crew would see them as moving objects in that range image).
"""

from __future__ import annotations

import itertools
from collections import defaultdict

import numpy as np

from cpsgraph.sensors.laser_scanner import REAL_SCAN_DURATION_S
from cpsgraph.sim.scenario import PARENT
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


def _while_scanning(campaign: SimulatedCampaign, rule: bool | None) -> set[int]:
    """The children's steps that may start with the scan before them: as the dance marks them (``rule`` None),
    every children's step (True: the same rule for any dance), or none (False)."""
    if rule is False:
        return set()
    steps = campaign.scenario.dance_steps()
    out = set()
    for k in set(campaign.cps_step.values()) - {0}:
        step = steps[(k - 1) % len(steps)]  # cps_step counts the dance's steps from 1 (0: the first stop)
        if step.move and PARENT not in step.move and not step.shoot and (step.while_scanning or rule is True):
            out.add(k)
    return out


def step_times_s(
    campaign: SimulatedCampaign,
    speed_m_s: float = DEFAULT_SPEED_M_S,
    scan_duration_s: float = REAL_SCAN_DURATION_S,
    while_scanning: bool | None = None,
    moves: dict[int, list[float]] | None = None,
) -> dict[int, tuple[float, float]]:
    """Dance step -> (its moves' end, its end) in seconds from the campaign's start (``moves``: other lengths of
    :func:`step_move_lengths`' moves, e.g. the children's drivable paths).  A step starts when the one
    before ends and lasts as long as its longest move, then the scans of the stop it reached (a stop's step is the
    parent's move there; the shots in between take no time); a ``while_scanning`` step right after a scan starts
    with that scan (its children drive while the parent scans) and ends no earlier than the scan, so the next step
    (the shots of the children that moved) waits for both."""
    moves = step_move_lengths(campaign) if moves is None else moves
    scans_in_step: dict[int, int] = defaultdict(int)
    for stop in campaign.scan_stations:
        scans_in_step[campaign.cps_step[stop]] += 1
    overlapping = _while_scanning(campaign, while_scanning)
    steps = sorted({*moves, *scans_in_step, *(campaign.cps_step[s] for s in campaign.parent_stops)})
    times: dict[int, tuple[float, float]] = {}
    end_s, scan_start_s = 0.0, None  # scan_start_s: the moves' end of the step before, when it scanned
    for step in steps:
        move_s = max(moves.get(step, [0.0])) / speed_m_s
        if step in overlapping and scan_start_s is not None:
            arrived_s = scan_start_s + move_s
            end_s = max(arrived_s, end_s)
        else:
            arrived_s = end_s + move_s
            end_s = arrived_s
        end_s += scans_in_step.get(step, 0) * scan_duration_s
        scan_start_s = arrived_s if scans_in_step.get(step, 0) else None
        times[step] = (arrived_s, end_s)
    return times


def campaign_duration_s(
    campaign: SimulatedCampaign,
    speed_m_s: float = DEFAULT_SPEED_M_S,
    scan_duration_s: float = REAL_SCAN_DURATION_S,
    while_scanning: bool | None = None,
) -> float:
    """The last step's end (:func:`step_times_s`); ``while_scanning`` as there."""
    return float(max(end for _, end in step_times_s(campaign, speed_m_s, scan_duration_s, while_scanning).values()))


def duration_parts(
    campaign: SimulatedCampaign, speed_m_s: float = DEFAULT_SPEED_M_S, scan_duration_s: float = REAL_SCAN_DURATION_S
) -> dict[str, float]:
    """Where a campaign's time goes (:func:`campaign_duration_s` is ``scans_s + parent_moves_s + child_moves_s -
    overlapped_s``): the scans, the steps in which the parent moves, the steps in which children move alone, and
    the children's time hidden in the parent's scans (``while_scanning`` steps); and two figures for the question
    what a plan's duration could be: ``floor_s`` (scans and the parent's travel: children that took no time) and
    ``scan_overlap_s``, what the children driving on during every scan right before their step would hide
    (:func:`campaign_duration_s` with ``while_scanning=False`` minus with True)."""
    moves = step_move_lengths(campaign)
    parent_steps = {campaign.cps_step[s] for s in campaign.parent_stops[1:]}
    step_s = {k: max(lengths) / speed_m_s for k, lengths in moves.items()}
    scans_s = len(campaign.scan_stations) * scan_duration_s
    serial_s = campaign_duration_s(campaign, speed_m_s, scan_duration_s, while_scanning=False)
    return {
        "scans_s": scans_s,
        "parent_moves_s": sum(step_s[k] for k in parent_steps if k in step_s),
        "child_moves_s": sum(v for k, v in step_s.items() if k not in parent_steps),
        "overlapped_s": serial_s - campaign_duration_s(campaign, speed_m_s, scan_duration_s),
        "floor_s": scans_s + campaign.distance_traveled_m / speed_m_s,
        "scan_overlap_s": serial_s - campaign_duration_s(campaign, speed_m_s, scan_duration_s, while_scanning=True),
    }
