"""cpsgraph plan --from CAMPAIGN: a planned run stopped at its middle cycle is planned on from its solved last stop,
and the completed campaign (run with 40 seeds, solved whole) meets the sigma predicted at the restart."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from cpsgraph.config import read_yaml
from cpsgraph.errors import ConfigError
from cpsgraph.estimation.solve import solve
from cpsgraph.sim.scene import SceneRaycaster
from cpsgraph.studies.mapping_run import load_mapping_experiment, simulate_campaign_folder
from cpsgraph.studies.planner import run_plan
from cpsgraph.studies.planner.replan import (
    completed_campaign_errors,
    dance_cycles,
    read_restart,
    stopped_experiment,
)

from helpers import shift_csv, small_plan_config

DATA = Path(__file__).parent / "data"
SCENE = DATA / "plan_small_hall.yaml"
REPO = Path(__file__).resolve().parents[1]
PLAN_CONFIG = small_plan_config(front_points=2, select_by="white")


def stopped_half_way(plan_yaml: Path) -> tuple[dict, int]:
    """plan.yaml cut at its middle cycle: stops, children's stops and the dance."""
    data = read_yaml(plan_yaml)
    mid = max(1, (len(data["scenario"]["route"]["stops_xy_m"]) - 1) // 2)
    return stopped_experiment(data, mid), mid


@pytest.fixture(scope="module")
def replanned(tmp_path_factory):
    root = tmp_path_factory.mktemp("replan")
    (root / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    run_plan(SCENE, root / "plan", root / "c.yaml")
    data, mid = stopped_half_way(root / "plan" / "plan.yaml")
    config, scene, terrain = load_mapping_experiment(data, root / "plan" / "plan.yaml")
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    campaign, _, _ = simulate_campaign_folder(config, scene, terrain, None, raycaster, 5, root / "campaign")
    summary = run_plan(SCENE, root / "rest", root / "c.yaml", from_campaign=root / "campaign")
    return root, campaign, summary


def test_the_rest_starts_at_the_campaigns_last_stop(replanned):
    root, campaign, summary = replanned
    rest = read_yaml(root / "rest" / "plan.yaml")["scenario"]["route"]["stops_xy_m"]
    plan = json.loads((root / "rest" / "plan.json").read_text())
    restart = plan["restart"]
    last = campaign.parent_stops[-1]
    assert restart["first_stop"] == last
    assert restart["n_scans_done"] == len(campaign.scan_stations)
    # the rest's first stop is the solved last stop: within a few sigma of the truth
    true_xy = campaign.T_world_station[last].translation()[:2]
    assert np.allclose(rest[0], restart["first_stop_xy_m"], atol=1e-3)
    assert np.linalg.norm(np.asarray(rest[0]) - true_xy) <= 5 * restart["first_stop_sigma_xy_m"] + 1e-3
    # the measured part was read back as a dance: the consider sigma is the completed campaign's
    assert restart["consider_of"] == "completed_campaign" and "restart_state" not in plan["consider_budget_m"]
    assert np.hypot.reduce(list(plan["consider_budget_m"].values())) == pytest.approx(
        summary["predicted_final_sigma_xy_consider_m"]
    )
    # the restart term (J C J^T, first order), independent of J: the rest moved rigidly with draws of the
    # restart stop's error
    state = read_restart(root / "campaign")
    lever = np.asarray(rest[-1]) - state.xy_m
    draws = np.random.default_rng(0).multivariate_normal(np.zeros(4), state.cov_xyz_yaw, 40_000)
    c, s = np.cos(draws[:, 3]), np.sin(draws[:, 3])
    moved = draws[:, :2] + np.column_stack([c * lever[0] - s * lever[1], s * lever[0] + c * lever[1]]) - lever
    assert np.sqrt(np.trace(np.cov(moved.T))) == pytest.approx(restart["restart_term_at_last_stop_m"], rel=0.02)


def completed_runs(root: Path, seeds: int) -> tuple[np.ndarray, float, dict]:
    """The completed campaign (the measured half, then the rest as planned) run with ``seeds`` seeds, each log
    solved whole (``replan.completed_campaign_errors``): the last stop's errors, its solved sigma, the rest's plan."""
    data, _ = stopped_half_way(root / "plan" / "plan.yaml")
    rest = read_yaml(root / "rest" / "plan.yaml")
    errors, sigma = completed_campaign_errors(data, rest, root / "plan" / "plan.yaml", seeds)
    return errors, sigma, json.loads((root / "rest" / "plan.json").read_text())


def test_the_completed_campaign_meets_the_sigma_predicted_at_the_restart(replanned):
    """Issue 21: the completed campaign's sigma is within 10 % of the consider sigma predicted at the restart.
    Independent of the prediction: 40 seeded runs of the completed campaign (the simulator's white noise and
    systematic draws), each log solved whole; their RMS error of the last stop against the prediction. The
    solver's own (white) sigma of the whole log is the rest's white sigma and the restart term in quadrature."""
    root, _, _ = replanned
    errors, solved_sigma, rest = completed_runs(root, 40)
    rms = float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))
    assert rms == pytest.approx(rest["predicted_final_sigma_xy_consider_m"], rel=0.10)
    white = np.hypot(rest["predicted_final_sigma_xy_m"], rest["restart"]["restart_term_at_last_stop_m"])
    assert solved_sigma == pytest.approx(white, rel=0.02)


def test_a_log_that_is_no_cps_dance_is_recognised(replanned):
    """A child point shot from three stops (a backsight) is no planned dance: the restart falls back to the white
    restart term (None here); the measured half of the run is read back cycle by cycle."""
    _, campaign, _ = replanned
    stations = campaign.parent_stops
    shots = list(zip(campaign.log.shot_station, campaign.log.shot_target, strict=True))
    cycles = dance_cycles(
        SimpleNamespace(shot_station=[a for a, _ in shots], shot_target=[b for _, b in shots]), stations
    )
    assert cycles is not None and len(cycles) == len(stations) - 1
    assert all(len(c) == 2 for c in cycles)
    backsight = [*shots, (stations[-1], cycles[0][0])]
    fake = SimpleNamespace(shot_station=[a for a, _ in backsight], shot_target=[b for _, b in backsight])
    assert dance_cycles(fake, stations) is None


def test_the_scans_already_taken_count_as_covered(replanned):
    """The whole campaign's coverage is at least the measured part's: the rest adds to what was scanned."""
    root, _, _ = replanned
    whole = json.loads((root / "plan" / "plan.json").read_text())["coverage_fraction"]
    rest = json.loads((root / "rest" / "plan.json").read_text())["coverage_fraction"]
    assert rest >= 0.9 * whole  # the default floor: 90 % of what the candidates reach, done scans included


def test_a_missing_campaign_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="campaign folder not found"):
        run_plan(SCENE, tmp_path / "out", None, from_campaign=tmp_path / "nowhere")


def test_a_log_naming_a_crs_is_reduced_as_solve_reduces_it(replanned, tmp_path):
    """--from a log whose log.yaml names a CRS: the restart is solved as ``cpsgraph solve LOG`` solves it, reduced
    to the grid (campaign/crs.py reduce_to_crs: at E 700 km the scale factor is ~1 + 9e-5 and the control yaw turns
    by the convergence, so the unreduced solve differs); a scene in a local frame then is one line, nothing written."""
    from cpsgraph.campaign.crs import reduce_to_crs
    from cpsgraph.campaign.log import read_log

    root, _, _ = replanned
    log_dir = Path(shutil.copytree(root / "campaign" / "log", tmp_path / "log"))
    for name in ("control.csv", "approximate.csv"):
        if (log_dir / name).is_file():
            shift_csv(log_dir / name, np.array([700_000.0, 4_000_000.0, 250.0]))
    settings = yaml.safe_load((log_dir / "log.yaml").read_text(encoding="utf-8"))
    (log_dir / "log.yaml").write_text(yaml.safe_dump({**settings, "crs": "EPSG:32633"}), encoding="utf-8")
    state = read_restart(log_dir)
    reduced, grid = reduce_to_crs(read_log(log_dir))
    assert grid is not None and state.crs_name == grid.crs_name
    assert np.allclose(state.xy_m, solve(reduced).position(state.stop)[:2], rtol=0.0, atol=1e-9)
    unreduced = solve(read_log(log_dir)).position(state.stop)[:2]
    assert np.linalg.norm(unreduced - state.xy_m) > 1e-4
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    with pytest.raises(ConfigError, match=r"off the scene .* reduced to its CRS \(WGS 84 / UTM zone 33N\)") as err:
        run_plan(SCENE, tmp_path / "rest", tmp_path / "c.yaml", from_campaign=log_dir)
    assert "\n" not in str(err.value) and not (tmp_path / "rest").exists()
