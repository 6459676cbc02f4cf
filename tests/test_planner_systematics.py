"""The per-cycle search's systematic errors (systematics.py): carried through the cycles' linear maps, a planned
campaign's last-stop shifts are those the consider analysis finds through the simulator and the solver."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from cpsgraph.config import read_yaml
from cpsgraph.sim.scene import SceneRaycaster
from cpsgraph.studies.mapping_run import load_mapping_experiment
from cpsgraph.studies.planner import run_plan
from cpsgraph.studies.planner.consider import consider_budget
from cpsgraph.studies.planner.objective import cycle_maps
from cpsgraph.studies.planner.systematics import EDM, TILT, carried_sources, carry

from helpers import small_plan_config

SCENE = Path(__file__).parent / "data" / "plan_small_hall.yaml"


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    root = tmp_path_factory.mktemp("systematics")
    config = small_plan_config(front_points=0)
    # The plan this check was made on: the shortest covering the floor with the children waiting for the scans
    # (its corner-cube shift is worth carrying). Driving while scanning changes only the clock, and so which
    # candidate is the shortest: then it is one whose shift is 3.6 mm (session 6).
    config["robots"] = {"children_move_while_scanning": False}
    (root / "c.yaml").write_text(yaml.safe_dump(config))
    run_plan(SCENE, root / "plan", root / "c.yaml")
    data = read_yaml(root / "plan" / "plan.yaml")
    config, scene, terrain = load_mapping_experiment(data, root / "plan" / "plan.yaml")
    return config, SceneRaycaster.from_scene(scene, terrain)


def carried_last_stop(scenario, raycaster) -> tuple[dict[str, np.ndarray], np.ndarray]:  # noqa: ANN001
    """Every carried source's (4,) shift of the last stop and the white covariance, cycle by cycle."""
    stops = np.asarray(scenario.route.stops_xy_m, float)
    lift = scenario.terrain.height
    stops_xyz = np.array([[x, y, lift(x, y) + scenario.parent_instrument_height_m] for x, y in stops])
    per_child = [np.asarray(c.stops_xy_m, float) for c in scenario.formation.children]
    errors = scenario.errors
    shifts = {s: np.zeros(4) for s in carried_sources(errors, len(per_child))}
    Sigma = np.zeros((4, 4))
    for k in range(len(stops) - 1):
        children = [np.array([*c[k], lift(*c[k]) + scenario.prism_height_m]) for c in per_child]
        maps = cycle_maps(Sigma, stops_xyz[k], stops_xyz[k + 1], children, scenario.instruments, errors)
        shifts = {s: g[0] for s, g in carry(shifts, maps, stops_xyz[k], stops_xyz[k + 1], children, errors).items()}
        Sigma = maps[0][0]
    return shifts, Sigma


def test_carried_shifts_are_the_consider_analysis(planned):
    config, raycaster = planned
    scenario = config.scenario
    shifts, Sigma = carried_last_stop(scenario, raycaster)
    budget = consider_budget(scenario, raycaster.line_of_sight, config.method)
    # the white part first: the maps' covariance is the solver's marginal (the recursion is exact for this dance)
    assert np.sqrt(Sigma[0, 0] + Sigma[1, 1]) == pytest.approx(np.sqrt(np.trace(budget.white_cov)), rel=0.02)
    # the corner cubes' deterministic shift (a vector: sign and direction), and the EDM constant's and every
    # prism constant's one-sigma shift (their consider terms are g g^T: the norm)
    assert np.linalg.norm(budget.bias_xy_m) > 0.005  # a term worth carrying in this plan
    assert shifts[TILT][:2] == pytest.approx(budget.bias_xy_m, rel=0.1, abs=5e-4)
    assert np.linalg.norm(shifts[EDM][:2]) == pytest.approx(np.sqrt(np.trace(budget.source_cov[EDM])), rel=0.1)
    prism = sum(np.outer(g[:2], g[:2]) for s, g in shifts.items() if s.startswith("prism_constant"))
    assert np.sqrt(np.trace(prism)) == pytest.approx(np.sqrt(np.trace(budget.source_cov["prism_constant"])), rel=0.1)
