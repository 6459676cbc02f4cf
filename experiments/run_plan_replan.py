"""Replanning mid-campaign (issue 21): a planned campaign stopped at its middle cycle, planned on with
``cpsgraph plan --from``, completed, and its final sigma compared with the one predicted at the restart.

For each experiment scene: ``cpsgraph plan`` (experiments/plan_<scene>.yaml, the reduced search below); the
plan is stopped after its middle cycle and that half simulated as a campaign folder (seed 5); ``plan --from``
plans the rest; the completed campaign (the measured half, then the rest as planned) is run with ``--seeds``
seeds (the simulator's white noise and systematic draws) and each log solved whole. Reported: the consider
sigma predicted at the restart, the completed runs' RMS error of the last stop (the independent figure), the
solver's own sigma of the whole log against the rest's white sigma and the restart term in quadrature, and the
quadrature prediction the planner made before (the rest's consider sigma alone, plus the restart term).

    .venv/bin/python experiments/run_plan_replan.py [--runs runs] [--scenes NAME ...] [--seeds 40]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cpsgraph.config import read_yaml  # noqa: E402
from cpsgraph.io.atomic import atomic_path  # noqa: E402

SCENES = ["indoor_hall", "outdoor_building", "long_distance"]
# The reduced search (one plan per scene in minutes on a loaded machine): no extra front points, the formation
# by the white score; the choice itself (the shortest plan covering the floor) is the planner's.
REDUCED = {"objective": {"front_points": 0, "select_by": "white"}}


def plan_config(name: str, runs: Path) -> Path:
    """experiments/plan_<name>.yaml with the reduced search, written into ``runs`` (like_experiment absolute)."""
    from cpsgraph.studies.mapping_run import deep_update

    data = read_yaml(HERE / f"plan_{name}.yaml")
    data["like_experiment"] = str(HERE / data["like_experiment"])
    path = runs / f"replan_{name}.yaml"
    path.write_text(yaml.safe_dump(deep_update(data, REDUCED)))
    return path


def replan_figures(name: str, runs: Path, seeds: int) -> dict:
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.studies.mapping_run import load_mapping_experiment, simulate_campaign_folder
    from cpsgraph.studies.planner import run_plan
    from cpsgraph.studies.planner.consider import consider_budget
    from cpsgraph.studies.planner.replan import completed_campaign_errors, stopped_experiment

    scene = HERE.parent / "datasets" / f"{name}.yaml"
    config = plan_config(name, runs)
    root = runs / f"replan_{name}"
    t0 = time.perf_counter()
    run_plan(scene, root / "plan", config, overwrite=True)
    planned = read_yaml(root / "plan" / "plan.yaml")
    n_cycles = len(planned["scenario"]["route"]["stops_xy_m"]) - 1
    mid = max(1, n_cycles // 2)
    half = stopped_experiment(planned, mid)
    experiment, scene_config, terrain = load_mapping_experiment(half, root / "plan" / "plan.yaml")
    raycaster = SceneRaycaster.from_scene(scene_config, terrain)
    if (root / "campaign").exists():
        import shutil

        shutil.rmtree(root / "campaign")
    simulate_campaign_folder(experiment, scene_config, terrain, None, raycaster, 5, root / "campaign")
    run_plan(scene, root / "rest", config, overwrite=True, from_campaign=root / "campaign")
    rest_yaml = read_yaml(root / "rest" / "plan.yaml")
    rest = json.loads((root / "rest" / "plan.json").read_text())
    errors, solved_sigma = completed_campaign_errors(half, rest_yaml, root / "plan" / "plan.yaml", seeds)
    rest_only, _, _ = load_mapping_experiment(rest_yaml, root / "rest" / "plan.yaml")
    rest_consider = consider_budget(rest_only.scenario, raycaster.line_of_sight, rest_only.method).sigma_xy_m
    term = rest["restart"]["restart_term_at_last_stop_m"]
    predicted = rest["predicted_final_sigma_xy_consider_m"]
    rms = float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))
    return {
        "n_cycles": n_cycles,
        "stopped_after_cycle": mid,
        "rest_cycles": len(rest_yaml["scenario"]["route"]["stops_xy_m"]) - 1,
        "restart": rest["restart"],
        "predicted_at_restart_consider_sigma_xy_m": predicted,
        "completed_rms_error_m": rms,
        "completed_mean_error_xy_m": np.mean(errors, axis=0).tolist(),
        "seeds": seeds,
        "rms_over_predicted": rms / predicted,
        "completed_solved_sigma_xy_m": solved_sigma,
        "rest_white_and_restart_term_m": float(np.hypot(rest["predicted_final_sigma_xy_m"], term)),
        "before_quadrature_prediction_m": float(np.hypot(rest_consider, term)),
        "wall_s": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=HERE.parent / "runs")
    parser.add_argument("--out", type=Path, default=HERE / "plan_replan.json")
    parser.add_argument("--scenes", nargs="*", default=SCENES)
    parser.add_argument("--seeds", type=int, default=40)
    args = parser.parse_args(argv)
    args.runs.mkdir(parents=True, exist_ok=True)
    table = {}
    for name in args.scenes:
        table[name] = replan_figures(name, args.runs, args.seeds)
        print(f"{name}: {json.dumps(table[name])}", flush=True)
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(table, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
