"""Planned vs hand-made campaigns on the three experiments' scenes: the table of experiments/README.md.

For each scene: the hand-made layout (experiments/<name>.yaml) and the plan (runs/plan_<name>/plan.yaml,
made by ``cpsgraph plan``), each run once in full (``cpsgraph run``: coverage, sigma_xy, duration, stops,
scans) and as a Monte Carlo of the positioning (simulate with line of sight + batch solve, seeds
0..N-1, through the studies' executor): the RMS horizontal error of the last stop (with its standard
error) against the predicted sigma_xy (plan.json), the run's marginal and the consider sigma
(white marginal + every systematic error source propagated through simulator and solver,
``cpsgraph.studies.planner.consider``), computed here for both layouts.

    .venv/bin/python experiments/run_plan_validation.py [--seeds 50] [--first-seed 0] [--executor local|ray]
        [--runs runs] [--experiments NAME ...] [--out plan_validation.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cpsgraph.config import read_yaml  # noqa: E402
from cpsgraph.io.atomic import atomic_path  # noqa: E402
from cpsgraph.studies.executor import run_trials  # noqa: E402
from cpsgraph.studies.mapping_run import load_mapping_experiment, position_campaign, run_mapping  # noqa: E402

EXPERIMENTS = ["indoor_hall", "outdoor_building", "long_distance"]


def positioning_trial(job: tuple[str, int]) -> dict:
    """One seed of one campaign config: last stop's horizontal error and marginal sigma_xy."""
    from cpsgraph.sim.scene import SceneRaycaster

    path, seed = job
    config, scene, terrain = load_mapping_experiment(read_yaml(path), Path(path))
    campaign, solution = position_campaign(config, SceneRaycaster.shared(scene, terrain), seed)
    last = campaign.parent_stops[-1]
    error = solution.position(last)[:2] - campaign.T_world_station[last].translation()[:2]
    return {"seed": seed, "error_xy_m": float(np.linalg.norm(error)), "sigma_xy_m": solution.sigma_xy_m(last)}


def monte_carlo(path: Path, seeds: int, executor: str, first_seed: int = 0) -> dict:
    jobs = [(str(path), s) for s in range(first_seed, first_seed + seeds)]
    trials = run_trials(positioning_trial, jobs, executor, workers=2)
    e2 = np.array([t["error_xy_m"] for t in trials]) ** 2
    rms = float(np.sqrt(e2.mean()))
    return {
        "rms_error_xy_m": rms,
        # delta method: the standard error of an RMS of n draws
        "rms_standard_error_m": float(rms * e2.std(ddof=1) / (2 * e2.mean() * np.sqrt(len(e2)))),
        "median_error_xy_m": float(np.median(np.sqrt(e2))),
        "n": seeds,
    }


def consider(path: Path) -> dict:
    """The consider sigma of the campaign config and its per-source budget."""
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.studies.planner.consider import consider_budget

    config, scene, terrain = load_mapping_experiment(read_yaml(path), path)
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    budget = consider_budget(config.scenario, raycaster.line_of_sight, config.method)
    return {"consider_sigma_xy_m": budget.sigma_xy_m, "consider_budget_m": budget.budget_m()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--first-seed", type=int, default=0, help="Monte Carlo seeds first..first+seeds-1")
    parser.add_argument("--executor", default="local")
    parser.add_argument("--runs", type=Path, default=HERE.parent / "runs")
    parser.add_argument("--out", type=Path, default=HERE / "plan_validation.json")
    parser.add_argument("--experiments", nargs="*", default=EXPERIMENTS)
    args = parser.parse_args(argv)
    table: dict[str, dict] = {}
    for name in args.experiments:
        for kind, path in (("hand-made", HERE / f"{name}.yaml"), ("planned", args.runs / f"plan_{name}" / "plan.yaml")):
            t0 = time.perf_counter()
            run = run_mapping(read_yaml(path), path, args.runs / f"validation_{name}_{kind}", progress=False)
            row = {
                k: run[k]
                for k in ("coverage_fraction", "final_sigma_xy_m", "campaign_duration_s", "n_stops", "n_scans")
            }
            row["final_position_error_m"] = run["final_position_error_m"]
            row.update(monte_carlo(path, args.seeds, args.executor, args.first_seed))
            row["first_seed"] = args.first_seed
            row.update(consider(path))
            row["consider_over_mc"] = row["consider_sigma_xy_m"] / row["rms_error_xy_m"]
            if kind == "planned":
                row["plan"] = json.loads((path.parent / "plan.json").read_text())
            table[f"{name}/{kind}"] = row
            print(f"{name} {kind}: {json.dumps(row)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(table, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
