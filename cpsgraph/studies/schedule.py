"""When each stop of a simulated campaign happens, in seconds from its start: the TUM timestamps.

The schedule is the planner's duration model (:mod:`cpsgraph.studies.planner.duration`): dance step k
lasts as long as its longest move at the robots' speed, then the scans of the stops the parent reached
in it (37.8 s each, the CPS-V's); a children's step marked ``while_scanning`` starts with the scan before
it.  A stop is stamped when its step's moves end (the parent has arrived); the last step's end is
:func:`~cpsgraph.studies.planner.duration.campaign_duration_s`.  Before this, TUM files were stamped
with CPS step numbers and evo read 14 km/h for a 0.5 m/s robot.
"""

from __future__ import annotations

from cpsgraph.sensors.laser_scanner import REAL_SCAN_DURATION_S
from cpsgraph.sim.simulate import SimulatedCampaign
from cpsgraph.studies.planner import duration
from cpsgraph.studies.planner.duration import DEFAULT_SPEED_M_S


def step_times_s(
    campaign: SimulatedCampaign, speed_m_s: float = DEFAULT_SPEED_M_S, scan_duration_s: float = REAL_SCAN_DURATION_S
) -> dict[int, tuple[float, float]]:
    """Dance step -> (its moves' end, its end) in seconds from the campaign's start (the planner's timeline,
    children's ``while_scanning`` steps starting with the scan before them)."""
    return duration.step_times_s(campaign, speed_m_s, scan_duration_s)


def stop_times_s(
    campaign: SimulatedCampaign, speed_m_s: float = DEFAULT_SPEED_M_S, scan_duration_s: float = REAL_SCAN_DURATION_S
) -> dict[str, float]:
    """Parent stop -> the time (s from the start) the parent arrived there (:func:`step_times_s`)."""
    times = step_times_s(campaign, speed_m_s, scan_duration_s)
    return {stop: times[campaign.cps_step[stop]][0] for stop in campaign.parent_stops}
