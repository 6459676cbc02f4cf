"""Reliability by design: a constraint is met by what a survey crew adds (landmark prisms, more children) at the
least extra duration, measured by the product's quality control on a noisy run of the plan written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from cpsgraph.studies.planner import run_plan

from helpers import small_plan_config

DATA = Path(__file__).parent / "data"
SCENE = DATA / "plan_small_hall.yaml"
PLAN_CONFIG = small_plan_config(select_by="white")


def test_an_mdb_effect_constraint_is_met_by_the_crews_cheapest_addition(tmp_path):
    """--max-mdb-effect 20mm: the plan without it lets one undetected blunder shift a stop by more; the planner
    adds what a crew adds (landmark prisms, children) at the least extra duration, and a noisy run of the
    plan.yaml written, solved and adjusted by the product's quality control, meets the bound."""
    from cpsgraph.config import read_yaml
    from cpsgraph.estimation.quality import adjust
    from cpsgraph.estimation.solve import solve
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.mapping_run import load_mapping_experiment

    (tmp_path / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    out = tmp_path / "out"
    summary = run_plan(SCENE, out, tmp_path / "c.yaml", budgets={"max_mdb_effect_m": "20mm"})
    rel = json.loads((out / "plan.json").read_text())["reliability"]
    assert rel["met"] and rel["without_constraints"]["reliability"]["max_mdb_effect_m"] > 0.02
    assert rel["predicted"]["max_mdb_effect_m"] <= 0.02
    meeting = [o for o in rel["options"] if (o["reliability"]["max_mdb_effect_m"] or 1.0) <= 0.02]
    assert summary["campaign_duration_s"] == pytest.approx(min(o["campaign_duration_s"] for o in meeting))
    assert rel["extra_duration_s"] == pytest.approx(
        summary["campaign_duration_s"] - rel["without_constraints"]["campaign_duration_s"]
    )
    plan_yaml = read_yaml(out / "plan.yaml")
    assert len(plan_yaml["scenario"].get("landmarks", [])) == rel["n_landmarks"]
    config, scene, terrain = load_mapping_experiment(plan_yaml, out / "plan.yaml")
    campaign = simulate(config.scenario, line_of_sight=SceneRaycaster.from_scene(scene, terrain).line_of_sight, seed=3)
    solution = solve(campaign.log)
    external = [c.external_m for c in adjust(solution.built, solution.values, external=True).components]
    assert max(external) <= 0.02 * 1.05  # first order: the noise moves the linearisation point by millimetres


def test_min_redundancy_is_met_by_backsights_and_holds_on_a_run_of_the_plan(tmp_path):
    """--min-redundancy 0.2: the planned dance (every child point shot from two stops) leaves azimuths nothing to
    check (r ~ 0); children holding still while the parent moves on (points shot from three or more stops) plus
    landmark prisms give every component r >= 0.2.  The plan.yaml written is run with noise, its log solved and
    adjusted by the product: every component's redundancy number is at least 0.2."""
    from cpsgraph.config import read_yaml
    from cpsgraph.estimation.quality import adjust
    from cpsgraph.estimation.solve import solve
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.mapping_run import load_mapping_experiment

    (tmp_path / "c.yaml").write_text(yaml.safe_dump(PLAN_CONFIG))
    out = tmp_path / "out"
    summary = run_plan(SCENE, out, tmp_path / "c.yaml", budgets={"min_redundancy": 0.2})
    rel = json.loads((out / "plan.json").read_text())["reliability"]
    assert rel["met"] and rel["without_constraints"]["reliability"]["min_redundancy_by_component"]["azimuth"] < 0.01
    assert rel["children_hold_moves"] > 1 and rel["predicted"]["min_redundancy"] >= 0.2
    shorter = [o for o in rel["options"][:-1] if o["campaign_duration_s"] < summary["campaign_duration_s"] - 1e-6]
    assert all(o["reliability"]["min_redundancy"] < 0.2 for o in shorter)  # tried shortest first: none met
    assert rel["extra_duration_s"] == pytest.approx(
        summary["campaign_duration_s"] - rel["without_constraints"]["campaign_duration_s"]
    )
    plan_yaml = read_yaml(out / "plan.yaml")
    config, scene, terrain = load_mapping_experiment(plan_yaml, out / "plan.yaml")
    campaign = simulate(config.scenario, line_of_sight=SceneRaycaster.from_scene(scene, terrain).line_of_sight, seed=4)
    solution = solve(campaign.log)
    components = adjust(solution.built, solution.values).components
    shot_points = {c.target for c in components if c.component == "azimuth" and not c.target.startswith("L")}
    stops_per_point = [sum(c.target == p and c.component == "range" for c in components) for p in shot_points]
    assert min(stops_per_point) >= 3  # every child point is a backsight target of a later stop
    assert min(c.redundancy for c in components) >= 0.2 * 0.98  # first order: the noise moves the linearisation
