"""cpsgraph plan: the plan runs as it is, every shot is in sight and range, coverage and sigma agree with the run,
the cycle objective is the paper's recursion, and the 1 km formation is no worse than the sweep's best."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from cpsgraph.config import read_yaml
from cpsgraph.errors import ConfigError
from cpsgraph.estimation.analytic import analytic_covariances
from cpsgraph.mapping.coverage import coverage_fraction, sample_surfaces
from cpsgraph.sim.scene import SceneRaycaster, load_scene
from cpsgraph.sim.simulate import route_stops, simulate
from cpsgraph.studies.mapping_run import load_mapping_experiment, run_mapping
from cpsgraph.studies.planner import run_plan
from cpsgraph.studies.planner.config import ObjectiveConfig, RobotsConfig
from cpsgraph.studies.planner.duration import campaign_duration_s, duration_parts, step_move_lengths
from cpsgraph.studies.planner.formation import plan_children
from cpsgraph.studies.planner.outputs import PLAN_JSON_KEYS

from helpers import small_plan_config

DATA = Path(__file__).parent / "data"
SCENE = DATA / "plan_small_hall.yaml"
REPO = Path(__file__).resolve().parents[1]

PLAN_CONFIG = small_plan_config()


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    root = tmp_path_factory.mktemp("plan")
    config_path = root / "plan_config.yaml"
    config_path.write_text(yaml.safe_dump(PLAN_CONFIG))
    out = root / "plan"
    summary = run_plan(SCENE, out, config_path)
    return out, summary


@pytest.fixture(scope="module")
def run_of_plan(planned, tmp_path_factory):
    out, _ = planned
    plan_yaml = out / "plan.yaml"
    return run_mapping(read_yaml(plan_yaml), plan_yaml, tmp_path_factory.mktemp("run") / "run", progress=False)


def test_plan_writes_its_outputs_with_the_contract_keys(planned):
    out, summary = planned
    for name in ("plan.yaml", "plan.json", "plan.png", "plan.rrd", "plan_front.json", "plan_front.png"):
        assert (out / name).is_file(), name
    data = json.loads((out / "plan.json").read_text())
    assert tuple(data)[: len(PLAN_JSON_KEYS)] == PLAN_JSON_KEYS  # the contract, then the consider analysis
    assert data["predicted_final_sigma_xy_consider_m"] >= data["predicted_final_sigma_xy_m"]
    budget = data["consider_budget_m"]
    assert np.hypot.reduce(list(budget.values())) == pytest.approx(data["predicted_final_sigma_xy_consider_m"])
    assert data["n_scans"] >= 2 and data["n_stops"] >= data["n_scans"]
    assert 0.0 < data["coverage_fraction"] <= 1.0
    # the formation was chosen by the consider sigma among >= 2 candidates; the plan's is the chosen one's
    ranking = json.loads((out / "plan_details.json").read_text())["formation_ranking"]
    assert len(ranking) >= 2
    chosen = [r for r in ranking if r["chosen"]]
    assert len(chosen) == 1
    assert chosen[0]["consider_sigma_xy_m"] == pytest.approx(data["predicted_final_sigma_xy_consider_m"], rel=1e-9)
    assert chosen[0]["white_sigma_xy_m"] == pytest.approx(data["predicted_final_sigma_xy_m"], rel=1e-6)
    score = [r["consider_sigma_xy_m"] ** 2 * r["move_factor"] for r in ranking]
    best = ranking[int(np.argmin(score))]
    if best is not chosen[0]:  # the budgets (no budget: the shortest plan) kept the white score's best, ranked first
        assert best["rejected_by_budgets"] and ranking[0] is chosen[0]
    assert min(score) <= chosen[0]["consider_sigma_xy_m"] ** 2 * chosen[0]["move_factor"]


def test_the_plan_runs_as_it_is_and_the_run_agrees(planned, run_of_plan):
    """cpsgraph run executes plan.yaml unchanged; coverage within 2 %, sigma (GTSAM marginal) within 2 %."""
    _, summary = planned
    assert run_of_plan["n_scans"] == summary["n_scans"]
    assert run_of_plan["n_stops"] == summary["n_stops"]
    assert abs(run_of_plan["coverage_fraction"] - summary["coverage_fraction"]) <= 0.02 * summary["coverage_fraction"]
    assert run_of_plan["final_sigma_xy_m"] == pytest.approx(summary["predicted_final_sigma_xy_m"], rel=0.02)
    assert run_of_plan["campaign_duration_s"] == pytest.approx(summary["campaign_duration_s"], rel=1e-9)


def test_every_planned_shot_is_in_sight_and_in_range(planned):
    """Independent of the simulator's own checks: replay WITHOUT line of sight, then test every shot on the mesh."""
    out, _ = planned
    config, scene, terrain = load_mapping_experiment(read_yaml(out / "plan.yaml"), out / "plan.yaml")
    campaign = simulate(config.scenario.model_copy(update={"noise": False}), line_of_sight=None)
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    positions, _ = campaign.truth_geometry()
    a = np.array([positions[s] for s in campaign.log.shot_station])
    b = np.array([positions[t] for t in campaign.log.shot_target])
    assert len(a) >= 4 * (len(campaign.parent_stops) - 1)
    assert raycaster.line_of_sight_many(a, b).all()
    r = np.linalg.norm(b - a, axis=1)
    assert r.min() >= 4.0 and r.max() <= 400.0
    # and the parent's drives are clear 0.3 m above the floor
    xyz = np.array([positions[s] for s in campaign.parent_stops]) - [0.0, 0.0, 0.7]
    assert raycaster.line_of_sight_many(xyz[:-1], xyz[1:]).all()


def test_cycle_objective_is_the_papers_recursion(planned):
    """The planner's batched per-cycle covariances equal analytic_covariances on the planned campaign."""
    out, _ = planned
    details = json.loads((out / "plan_details.json").read_text())
    config, _, _ = load_mapping_experiment(read_yaml(out / "plan.yaml"), out / "plan.yaml")
    campaign = simulate(config.scenario.model_copy(update={"noise": False}))
    positions, yaws = campaign.truth_geometry()
    analytic = analytic_covariances(campaign.log, positions, yaws)
    expected = [np.sqrt(analytic[s][0, 0] + analytic[s][1, 1]) for s in campaign.parent_stops]
    np.testing.assert_allclose(details["predicted_sigma_xy_per_stop_m"][1:], expected[1:], rtol=1e-6)


def test_kilometre_formation_no_worse_than_the_sweeps_best():
    from cpsgraph.studies.kilometre import KilometreConfig, sigma_xy2, with_formation

    config = KilometreConfig.model_validate(read_yaml(REPO / "experiments" / "kilometre.yaml"))
    sc = config.scenario
    sweep = []
    for candidate in config.formations:
        campaign = simulate(with_formation(sc, candidate))
        positions, yaws = campaign.truth_geometry()
        sweep.append(sigma_xy2(analytic_covariances(campaign.log, positions, yaws)[campaign.parent_stops[-1]]))
    stops, _ = route_stops(sc.route.waypoints_xy_m, sc.route.step_m, sc.route.n_stops)
    objective = ObjectiveConfig(child_max_offset_m=400.0, child_max_move_m=1e4, child_move_weight_per_m=0.0)
    robots = RobotsConfig(parent_instrument_height_m=sc.parent_instrument_height_m, prism_height_m=sc.prism_height_m)
    plan = plan_children(
        stops,
        None,
        lambda xy: sc.terrain.height(xy[:, 0], xy[:, 1]),
        None,
        robots,
        sc.instruments,
        sc.errors,
        objective,
    )
    # Check the planner's children with the independent recursion on a simulated log of them.
    data = sc.model_dump()
    data["route"] = {"stops_xy_m": stops.tolist()}
    per_child = np.asarray(plan.children_xy)
    data["formation"] = {
        "children": [{"name": f"child{i + 1}", "stops_xy_m": per_child[:, i].tolist()} for i in range(2)]
    }
    campaign = simulate(type(sc).model_validate(data))
    positions, yaws = campaign.truth_geometry()
    planned_sigma2 = sigma_xy2(analytic_covariances(campaign.log, positions, yaws)[campaign.parent_stops[-1]])
    assert planned_sigma2 <= min(sweep) * (1.0 + 1e-9)


def test_coverage_of_half_a_plate():
    """A 2 x 1 m plate whose left half carries map points: covered = x <= 1 + radius (0.55 of the area)."""
    corners = np.array([[[0, 0, 0], [2, 0, 0], [2, 1, 0]], [[0, 0, 0], [2, 1, 0], [0, 1, 0]]], float)
    samples, weights, _ = sample_surfaces(corners, 0.02)
    assert weights.sum() == pytest.approx(2.0)
    gx, gy = np.meshgrid(np.arange(0.0, 1.0001, 0.01), np.arange(0.0, 1.0001, 0.01))
    points = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    assert coverage_fraction(samples, weights, points, 0.1) == pytest.approx(0.55, abs=0.01)


def test_duration_counts_moves_in_parallel_and_scans(planned):
    out, summary = planned
    config, _, _ = load_mapping_experiment(read_yaml(out / "plan.yaml"), out / "plan.yaml")
    campaign = simulate(config.scenario.model_copy(update={"noise": False}))
    moves = step_move_lengths(campaign)
    n_children = len(config.scenario.formation.children)
    assert sum(len(v) for v in moves.values()) == len(campaign.parent_stops) - 1 + n_children * (
        len(campaign.parent_stops) - 1
    )
    serial = sum(max(v) for v in moves.values()) / 0.5 + 37.8 * len(campaign.scan_stations)
    assert campaign_duration_s(campaign, while_scanning=False) == pytest.approx(serial)
    # the plan's children drive while the parent scans: a cycle starting at a scanned stop hides up to 37.8 s of
    # its children's step (tests/test_planner_while_scanning.py times a small campaign by hand)
    scanned = {campaign.cps_step[s] for s in campaign.scan_stations}
    arrivals = {campaign.cps_step[s] for s in campaign.parent_stops}  # the steps in which the parent reached a stop
    child_steps = sorted(k for k in moves if k not in arrivals)
    hidden = sum(min(max(moves[k]) / 0.5, 37.8) for k in child_steps if max(a for a in arrivals if a < k) in scanned)
    by_hand = serial - hidden
    assert hidden > 0.0
    assert campaign_duration_s(campaign) == pytest.approx(by_hand)
    assert summary["campaign_duration_s"] == pytest.approx(by_hand)
    # where the time goes: the parent's steps (its moves) and the children's, by the planned dance's order
    parts = duration_parts(campaign)
    parent = sum(max(moves[campaign.cps_step[s]]) for s in campaign.parent_stops[1:]) / 0.5
    assert parts["parent_moves_s"] == pytest.approx(parent)
    assert parts["scans_s"] + parts["parent_moves_s"] + parts["child_moves_s"] == pytest.approx(serial)
    assert parts["overlapped_s"] == pytest.approx(hidden)
    assert parts["floor_s"] == pytest.approx(parts["scans_s"] + campaign.distance_traveled_m / 0.5)
    assert 0.0 < parts["scan_overlap_s"] <= min(parts["scans_s"], parts["child_moves_s"]) + 1e-9


def test_bad_plan_input_is_one_clear_error(tmp_path):
    config_path = tmp_path / "bad.yaml"
    config_path.write_text(yaml.safe_dump({"surfaces": ["no_such_wall"]}))
    with pytest.raises(ConfigError, match="no_such_wall"):
        run_plan(SCENE, tmp_path / "out", config_path)
    config_path.write_text(yaml.safe_dump({"robots": {"n_children": 1}}))
    with pytest.raises(ConfigError, match="n_children"):
        run_plan(SCENE, tmp_path / "out", config_path)
    config_path.write_text(yaml.safe_dump({"objective": {"narrow_clearance_m": 50.0}}))
    with pytest.raises(ConfigError, match="no scan station beside the start"):
        run_plan(SCENE, tmp_path / "out", config_path)
    with pytest.raises(ConfigError, match="not found"):
        run_plan(tmp_path / "missing.yaml", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_hand_made_scene_targets_exclude_the_ground():
    scene, terrain = load_scene(SCENE)
    from cpsgraph.studies.planner.surfaces import scene_target_samples

    _, weights = scene_target_samples(scene, terrain)
    walls = 2 * (30 + 14) * 5.0
    ceiling = 30 * 14.0
    pillars = 2 * (4 * 0.8 * 5.0)  # their tops touch the ceiling, bottoms are on the floor (buried margin)
    crate = 2 * (2 + 1.5) * 1.2 + 2 * 1.5  # sides, top; the bottom lies on the floor
    pillar_tops = 2 * 0.8 * 0.8
    assert weights.sum() == pytest.approx(walls + ceiling + pillars + crate + pillar_tops, rel=0.015)


def test_like_experiment_gives_the_hand_made_robots_and_plan_keys_win(tmp_path):
    from cpsgraph.studies.mapping_run import load_mapping_experiment as load
    from cpsgraph.studies.planner.plan import load_plan_config

    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(PLAN_CONFIG))
    config = load_plan_config(path)
    experiment_path = REPO / "experiments" / "indoor_hall.yaml"
    experiment, _, _ = load(read_yaml(experiment_path), experiment_path)
    assert config.errors == experiment.scenario.errors
    assert config.instruments == experiment.scenario.instruments
    assert config.scanner.decimation == 4  # PLAN.yaml's own key wins over the experiment's scanner
    assert config.map_voxel_m == experiment.map_voxel_m
