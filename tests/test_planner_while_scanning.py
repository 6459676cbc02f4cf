"""Children driving while the parent scans (a dance step's ``while_scanning``, ``duration.py``): the duration
model against a small campaign timed by hand from its config, the log the same as without the overlap (only the
clock differs), and a bad step one clear error."""

from __future__ import annotations

import numpy as np
import pytest

from cpsgraph.config import load_config
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.scenarios import builtin_scenario_path
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.planner.dance import planned_dance
from cpsgraph.studies.planner.duration import campaign_duration_s, duration_parts
from cpsgraph.studies.schedule import stop_times_s

SCAN_S, SPEED = 37.8, 0.5
STOPS = np.array([[0.0, 0.0], [30.0, 0.0], [55.0, 5.0], [90.0, 5.0], [120.0, 0.0]])
CHILD1 = np.array([[15.0, 20.0], [45.0, 22.0], [80.0, 25.0], [105.0, 20.0]])  # cycle k: seen from stops k, k + 1
CHILD2 = np.array([[15.0, -20.0], [42.0, -30.0], [70.0, -18.0], [108.0, -25.0]])
SCAN_STOPS = {2, 4}  # stop 0 scans too (a campaign's first stop always does)


def campaign(while_scanning: bool, seed: int = 3):
    base = load_config(builtin_scenario_path("default"), ScenarioConfig).model_dump()
    base["seed"] = seed
    base["terrain"] = {}  # flat: the parent's 3D moves are the xy distances
    base["route"] = {"stops_xy_m": STOPS.tolist()}
    base["formation"] = {
        "children": [
            {"name": "child1", "stops_xy_m": CHILD1.tolist()},
            {"name": "child2", "stops_xy_m": CHILD2.tolist()},
        ]
    }
    base["dance"] = planned_dance(len(STOPS) - 1, ["child1", "child2"], SCAN_STOPS, while_scanning)
    return simulate(ScenarioConfig.model_validate(base))


def by_hand(overlap: bool) -> float:
    """The campaign's clock from its config: cycle k is the children's step (the longer of the two straight
    moves; they start at the first stop), then the parent's move, then the scan at stop k + 1 if it scans; a
    children's step that starts at a scanned stop runs beside that scan: max(step, scan) instead of the sum."""
    total = SCAN_S  # the first stop's scan
    previous = [STOPS[0], STOPS[0]]
    for k in range(len(STOPS) - 1):
        child_s = max(np.linalg.norm(CHILD1[k] - previous[0]), np.linalg.norm(CHILD2[k] - previous[1])) / SPEED
        scanned_here = k == 0 or k in SCAN_STOPS
        total += max(child_s - SCAN_S, 0.0) if overlap and scanned_here else child_s
        total += np.linalg.norm(STOPS[k + 1] - STOPS[k]) / SPEED + (SCAN_S if k + 1 in SCAN_STOPS else 0.0)
        previous = [CHILD1[k], CHILD2[k]]
    return float(total)


def test_the_duration_model_times_children_driving_while_the_parent_scans():
    serial, overlapped = campaign(False), campaign(True)
    assert sorted(serial.scan_stations) == ["P0000", "P0002", "P0004"]
    assert campaign_duration_s(serial) == pytest.approx(by_hand(False), rel=1e-12)
    assert campaign_duration_s(overlapped) == pytest.approx(by_hand(True), rel=1e-12)
    assert by_hand(True) < by_hand(False) - 37.8  # at least one scan hides a whole step's worth of driving
    # the same rule on a dance that does not mark it (the hand-made campaigns' comparison), and its parts
    assert campaign_duration_s(serial, while_scanning=True) == pytest.approx(by_hand(True), rel=1e-12)
    assert campaign_duration_s(overlapped, while_scanning=False) == pytest.approx(by_hand(False), rel=1e-12)
    parts = duration_parts(overlapped)
    assert parts["overlapped_s"] == pytest.approx(by_hand(False) - by_hand(True), rel=1e-12)
    assert parts["scans_s"] + parts["parent_moves_s"] + parts["child_moves_s"] == pytest.approx(by_hand(False))
    assert duration_parts(serial)["overlapped_s"] == 0.0
    assert duration_parts(serial)["scan_overlap_s"] == pytest.approx(parts["overlapped_s"])
    # the stops' stamps: the parent leaves a scanned stop only when both the scan and the children's step are done
    stamps = stop_times_s(overlapped)
    t1 = stamps["P0001"]
    child0_s = max(np.linalg.norm(CHILD1[0]), np.linalg.norm(CHILD2[0])) / SPEED
    assert t1 == pytest.approx(max(SCAN_S, child0_s) + 30.0 / SPEED, rel=1e-12)


def test_the_log_is_the_same_with_and_without_the_overlap():
    """Only the clock differs: every shot, pose and scan station of a noisy run is the same."""
    a, b = campaign(False, seed=11), campaign(True, seed=11)
    assert a.parent_stops == b.parent_stops and a.scan_stations == b.scan_stations
    assert a.log.shot_station == b.log.shot_station and a.log.shot_target == b.log.shot_target
    assert len(a.log.shot_target) > 10
    np.testing.assert_array_equal(a.log.shots_rae, b.log.shots_rae)
    np.testing.assert_array_equal(a.log.shot_sigmas_rae, b.log.shot_sigmas_rae)
    assert a.log.station_tilt == b.log.station_tilt
    for stop in a.parent_stops:
        np.testing.assert_array_equal(a.T_world_station[stop].matrix(), b.T_world_station[stop].matrix())


def test_a_parent_move_while_scanning_is_one_clear_error():
    base = load_config(builtin_scenario_path("default"), ScenarioConfig).model_dump()
    base["dance"] = [{"move": ["parent"], "while_scanning": True}, {"shoot": ["child1", "child2"], "scan": True}]
    with pytest.raises(ValueError, match="dance step 0: while_scanning moves children only"):
        ScenarioConfig.model_validate(base)
