"""With a σ target the planner may spend precision on time: both children hold still while the parent moves,
stops and measures several times (CPS-V paper §5, ``still.py``).  The plan written is run by ``cpsgraph run``'s
code and checked against the plan: the same duration, coverage and GTSAM marginal σ, children moving together
in fewer steps, each child point shot from three stops or more."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from cpsgraph.config import read_yaml
from cpsgraph.studies.mapping_run import run_mapping
from cpsgraph.studies.planner import run_plan

from helpers import small_plan_config

SCENE = Path(__file__).parent / "data" / "plan_small_hall.yaml"


def test_a_loose_sigma_target_is_met_by_children_holding_still_and_the_run_agrees(tmp_path):
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(small_plan_config(select_by="white")))
    summary = run_plan(SCENE, tmp_path / "plan", tmp_path / "c.yaml", budgets={"target_sigma_m": "1 m"})
    plain = run_plan(SCENE, tmp_path / "plain", tmp_path / "c.yaml")  # no σ target: children move every cycle
    front = json.loads((tmp_path / "plan" / "plan_front.json").read_text())
    chosen = next(p for p in front["front"] if p["chosen"])
    assert chosen["children_hold_moves"] > 1
    assert summary["campaign_duration_s"] < plain["campaign_duration_s"]  # the shortest plain plan covering the floor
    assert "&id" not in (tmp_path / "plan" / "plan.yaml").read_text()  # plain YAML a crew can read (no anchors)
    plan_yaml = read_yaml(tmp_path / "plan" / "plan.yaml")
    dance = plan_yaml["scenario"]["dance"]
    child_steps = [s["move"] for s in dance if "move" in s and "parent" not in s["move"]]
    parent_steps = [s for s in dance if s.get("move") == ["parent"]]
    assert all(len(m) == 2 for m in child_steps)  # the children move together
    assert len(child_steps) <= -(-len(parent_steps) // 2)  # at most one children's step per two parent moves
    run = run_mapping(plan_yaml, tmp_path / "plan" / "plan.yaml", tmp_path / "run", progress=False)
    assert run["campaign_duration_s"] == pytest.approx(summary["campaign_duration_s"], rel=1e-9)
    assert run["coverage_fraction"] == pytest.approx(summary["coverage_fraction"], rel=0.02)
    assert run["final_sigma_xy_m"] == pytest.approx(summary["predicted_final_sigma_xy_m"], rel=0.02)  # GTSAM marginal
    shots = np.genfromtxt(tmp_path / "run" / "log" / "shots.csv", delimiter=",", names=True, dtype=None, encoding=None)
    targets = [t for t in shots["target"] if t.startswith("child")]
    assert min(targets.count(t) for t in set(targets)) >= 3  # each child point is shot from three stops or more
