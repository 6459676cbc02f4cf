"""cpsgraph plan's budgets and trade-off front: units read clearly, bad values are one line, the front is
non-dominated, the chosen plan meets its budget, and the pruned search finds what a brute force finds."""

from __future__ import annotations

import itertools
import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cpsgraph.errors import ConfigError
from cpsgraph.studies.planner import run_plan
from cpsgraph.studies.planner.budgets import BudgetsConfig
from cpsgraph.studies.planner.candidate import candidate_consider
from cpsgraph.studies.planner.front import choose, coverage_floor, evaluate_consider
from cpsgraph.studies.planner.plan import candidate_plans, load_plan_config
from cpsgraph.studies.planner.site import load_site

from helpers import small_plan_config

DATA = Path(__file__).parent / "data"
SCENE = DATA / "plan_small_hall.yaml"
REPO = Path(__file__).resolve().parents[1]
PLAN_CONFIG = small_plan_config(select_by="white")


def test_units_are_read_and_bad_values_are_one_line():
    b = BudgetsConfig.model_validate({"max_duration_s": "2h", "target_sigma_m": "20mm", "max_mdb_effect_m": "1 cm"})
    assert (b.max_duration_s, b.target_sigma_m, b.max_mdb_effect_m) == (7200.0, 0.02, 0.01)
    assert BudgetsConfig.model_validate({"max_duration_s": "90 min"}).max_duration_s == 5400.0
    assert BudgetsConfig.model_validate({"max_duration_s": 600, "target_sigma_m": 0.05}).target_sigma_m == 0.05
    for flags, field in (
        ({"max_duration_s": "2 parsecs"}, "budgets.max_duration_s"),
        ({"max_duration_s": "-3h"}, "budgets.max_duration_s"),
        ({"target_sigma_m": "fast"}, "budgets.target_sigma_m"),
        ({"min_coverage": 1.5}, "budgets.min_coverage"),
        ({"priority": "luck"}, "budgets.priority"),
    ):
        with pytest.raises(ConfigError, match=field) as err:
            BudgetsConfig().with_overrides(**flags)
        assert "\n" not in str(err.value)


def test_bad_flag_on_the_command_line_is_one_line(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "cpsgraph.cli",
            "plan",
            str(SCENE),
            "--out",
            str(tmp_path / "o"),
            "--max-duration",
            "2x",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "max_duration_s" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "o").exists()


def test_an_earlier_plan_yaml_with_removed_knobs_loads_with_a_warning(tmp_path, caplog):
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump({"objective": {"coverage_goal": 0.3, "min_gain_fraction": 0.002, "max_leg_m": 9}}))
    with caplog.at_level(logging.WARNING):
        config = load_plan_config(path)
    assert config.objective.max_leg_m == 9
    text = caplog.text
    assert "objective.coverage_goal is no longer used" in text and "min_coverage" in text
    assert "objective.min_gain_fraction is no longer used" in text


@pytest.fixture(scope="module")
def candidates(tmp_path_factory):
    """Every candidate of the small hall with its consider sigma (the brute force)."""
    root = tmp_path_factory.mktemp("cands")
    (root / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    config = load_plan_config(root / "c.yaml")
    site = load_site(SCENE, config)
    cands = candidate_plans(site, config, SCENE, str(SCENE.resolve()))
    for c in cands:
        c.consider = candidate_consider(c, site, config)
    return cands


@pytest.mark.parametrize(
    "budgets",
    [
        {"max_duration_s": 400.0},
        {"max_duration_s": 400.0, "priority": "coverage"},
        {"max_duration_s": 600.0, "min_coverage": 0.6},
        {"target_sigma_m": 0.03, "min_coverage": 0.5},
        {},
    ],
)
def test_the_pruned_search_chooses_what_the_brute_force_chooses(candidates, budgets):
    b = BudgetsConfig.model_validate(budgets)
    floor = coverage_floor(candidates, b)
    try:
        expected = choose(candidates, b, floor)
    except ConfigError:
        pytest.skip(f"no plan meets {budgets} on the reduced hall")
    saved = {id(c): c.consider for c in candidates}
    try:
        for c in candidates:
            c.consider = None
        evaluate_consider(candidates, lambda c: saved[id(c)], b, floor, front_points=0)
        assert choose(candidates, b, floor) is expected
    finally:
        for c in candidates:
            c.consider = saved[id(c)]


@pytest.fixture(scope="module")
def budget_plan(tmp_path_factory):
    root = tmp_path_factory.mktemp("budget")
    (root / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    out = root / "plan"
    summary = run_plan(SCENE, out, root / "c.yaml", budgets={"max_duration_s": "7min", "min_coverage": 0.5})
    return out, summary


def test_the_front_is_non_dominated_and_its_chosen_point_meets_the_budget(budget_plan):
    out, summary = budget_plan
    assert (out / "plan_front.png").stat().st_size > 10_000
    front = json.loads((out / "plan_front.json").read_text())
    points = front["front"]
    assert len(points) >= 2
    keys = ("campaign_duration_s", "predicted_final_sigma_xy_consider_m")
    for a, b in itertools.permutations(points, 2):
        no_worse = all(a[k] <= b[k] for k in keys) and a["coverage_fraction"] >= b["coverage_fraction"]
        better = any(a[k] < b[k] for k in keys) or a["coverage_fraction"] > b["coverage_fraction"]
        assert not (no_worse and better), (a, b)
    chosen = [p for p in points if p["chosen"]]
    assert len(chosen) == 1
    chosen = chosen[0]
    assert chosen["campaign_duration_s"] <= 420.0 and chosen["coverage_fraction"] >= 0.5
    assert front["budgets"]["max_duration_s"] == 420.0 and front["budgets"]["coverage_floor"] == 0.5
    # the front's chosen point is the plan written, and nothing on the front within the budget beats it
    assert chosen["predicted_final_sigma_xy_consider_m"] == pytest.approx(
        summary["predicted_final_sigma_xy_consider_m"]
    )
    assert chosen["campaign_duration_s"] == pytest.approx(summary["campaign_duration_s"])
    within = [p for p in points if p["campaign_duration_s"] <= 420.0 and p["coverage_fraction"] >= 0.5]
    assert (
        min(p["predicted_final_sigma_xy_consider_m"] for p in within) == chosen["predicted_final_sigma_xy_consider_m"]
    )
    assert json.loads((out / "plan.json").read_text())["budgets"]["max_duration_s"] == 420.0


def test_an_unreachable_budget_is_one_clear_line(tmp_path):
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    with pytest.raises(ConfigError, match="no candidate covering 0.500 fits --max-duration 60 s"):
        run_plan(SCENE, tmp_path / "out", tmp_path / "c.yaml", budgets={"max_duration_s": "1min", "min_coverage": 0.5})
    assert not (tmp_path / "out").exists()


def test_reliability_is_the_quality_controls_on_the_planned_log(budget_plan):
    """plan.json's redundancy numbers are those `solve`'s quality control gives on the run of the plan: the
    mean redundancy is dof / n (trace of the redundancy matrix, an identity of least squares) and a seed's
    run of plan.yaml, adjusted the same way, has the same redundancy numbers (they do not depend on the noise)."""
    from cpsgraph.config import read_yaml
    from cpsgraph.estimation.quality import adjust
    from cpsgraph.estimation.solve import solve
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.mapping_run import load_mapping_experiment

    out, _ = budget_plan
    rel = json.loads((out / "plan.json").read_text())["reliability"]["predicted"]
    assert rel["mean_redundancy"] == pytest.approx(rel["dof"] / rel["n_components"], rel=1e-6)
    config, scene, terrain = load_mapping_experiment(read_yaml(out / "plan.yaml"), out / "plan.yaml")
    campaign = simulate(config.scenario, line_of_sight=SceneRaycaster.from_scene(scene, terrain).line_of_sight, seed=3)
    solution = solve(campaign.log)
    r = [c.redundancy for c in adjust(solution.built, solution.values).components]
    assert min(r) == pytest.approx(rel["min_redundancy"], rel=0.05, abs=1e-3)
    assert sum(r) / len(r) == pytest.approx(rel["mean_redundancy"], rel=0.02)


def test_a_reliability_constraint_no_crew_addition_meets_is_one_line(tmp_path):
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    with pytest.raises(
        ConfigError,
        match=r"no addition \(6 landmark prisms, 4 children, children holding 2/3 moves, or combinations\) meets "
        r"--min-redundancy 0.9",
    ):
        run_plan(
            SCENE, tmp_path / "out", tmp_path / "c.yaml", budgets={"max_duration_s": "7min", "min_redundancy": 0.9}
        )
    assert not (tmp_path / "out").exists()
