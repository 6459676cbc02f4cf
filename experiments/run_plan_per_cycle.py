"""The per-cycle child search with and without the systematic errors carried (issue 21, systematics.py).

For each planned route (a plan.yaml of ``cpsgraph plan``, e.g. those run_plan_replan.py writes), the per-cycle
coordinate descent is run twice on the same route and candidate child stops - scoring the white covariance
growth only (``select_by: white``), and with the corner-cube geometry, EDM constant and prism constants
carried (``select_by: consider``) - and each result's consider sigma of the last stop is computed by the
consider analysis (finite differences through the simulator and the solver).

    .venv/bin/python experiments/run_plan_per_cycle.py SCENE PLAN_CONFIG PLAN_YAML [SCENE PLAN_CONFIG PLAN_YAML ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from cpsgraph.config import read_yaml  # noqa: E402
from cpsgraph.io.atomic import atomic_path  # noqa: E402


def per_cycle_pair(scene: Path, plan_config: Path, plan_yaml: Path) -> dict:
    from cpsgraph.studies.planner.candidate import child_candidates, scenario_and_scanner
    from cpsgraph.studies.planner.consider import consider_budget
    from cpsgraph.studies.planner.dance import experiment_config
    from cpsgraph.studies.planner.formation import _cycle_candidates, _per_cycle
    from cpsgraph.studies.planner.plan import load_plan_config
    from cpsgraph.studies.planner.site import load_site

    config = load_plan_config(plan_config)
    site = load_site(scene, config)
    planned = read_yaml(plan_yaml)["scenario"]
    stops_xy = np.asarray(planned["route"]["stops_xy_m"], float)
    scan_stops = {k + 1 for k, step in enumerate(planned["dance"][3::4]) if step.get("scan")}
    robots, instruments, errors = config.robots, config.instruments, config.errors
    stops_xyz = np.column_stack([stops_xy, site.ground_z(stops_xy) + robots.parent_instrument_height_m])
    cells = child_candidates(site)
    row: dict = {"plan": str(plan_yaml), "n_cycles": len(stops_xy) - 1}
    for select_by in ("white", "consider"):
        objective = config.objective.model_copy(update={"select_by": select_by})
        cycles = [
            _cycle_candidates(
                k,
                stops_xy,
                stops_xyz,
                cells,
                site.ground_z,
                site.raycaster.line_of_sight_many,
                robots,
                instruments,
                objective,
                errors,
            )
            for k in range(len(stops_xy) - 1)
        ]
        formation = _per_cycle(stops_xy, stops_xyz, cycles, robots, instruments, errors, objective)
        experiment = experiment_config(config, str(scene.resolve()), stops_xy, formation.children_xy, scan_stops)
        scenario, _ = scenario_and_scanner(experiment, site)
        budget = consider_budget(scenario, site.raycaster.line_of_sight, config.method)
        C = formation.stop_covariances[-1]
        row[select_by] = {
            "white_sigma_xy_m": float(np.sqrt(C[0, 0] + C[1, 1])),
            "consider_sigma_xy_m": budget.sigma_xy_m,
            "consider_budget_m": budget.budget_m(),
        }
    row["consider_ratio"] = row["consider"]["consider_sigma_xy_m"] / row["white"]["consider_sigma_xy_m"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("triples", nargs="+", type=Path, help="SCENE PLAN_CONFIG PLAN_YAML, repeated")
    parser.add_argument("--out", type=Path, default=HERE / "plan_per_cycle.json")
    args = parser.parse_args(argv)
    if len(args.triples) % 3:
        parser.error("give SCENE PLAN_CONFIG PLAN_YAML triples")
    rows = []
    for i in range(0, len(args.triples), 3):
        rows.append(per_cycle_pair(*args.triples[i : i + 3]))
        print(json.dumps(rows[-1]), flush=True)
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
