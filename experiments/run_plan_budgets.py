"""Budgets against hand-made layouts (issue 21): the plan with the hand-made campaign's duration as its budget,
and with the hand-made consider sigma as its target, on the three experiments' scenes and a bare mesh.

For each scene the hand-made layout (experiments/<name>.yaml; for the mesh, a loop round a U-shaped building
on a 2 % slope written here) is replayed noise-free as the planner replays its plans: duration (the planner's
duration model), coverage (noise-free scans, the run's coverage function), consider sigma of the last stop
(``cpsgraph.studies.planner.consider``). Then ``cpsgraph plan`` with

* ``--max-duration`` = hand-made duration, ``--min-coverage`` = hand-made coverage: consider sigma / hand-made's;
* ``--target-sigma`` = hand-made consider sigma, ``--min-coverage`` = hand-made coverage: duration / hand-made's,
  and / the hand-made campaign's with its children driving while the parent scans, as the plans' do.

``--scenes l_building_mesh`` (any name of SITES + ``_mesh``): a site made here from parameters, with a hand-made
loop (SITES; the L-shaped building is a site the planner has not seen).

    .venv/bin/python experiments/run_plan_budgets.py [--runs runs] [--scenes NAME ...] [--out plan_budgets.json]
"""

from __future__ import annotations

import argparse
import itertools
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
from cpsgraph.studies.mapping_run import load_mapping_experiment  # noqa: E402

SCENES = ["indoor_hall", "outdoor_building", "long_distance", "u_courtyard_mesh"]

# Sites made here from parameters (a mesh, as a new user brings one), each with a hand-made loop round the
# outside 6 m off the walls, the outdoor experiment's formation and dance (a scan every second stop).
SITES = {
    # a U-shaped building round a courtyard open to the south, on a 2 % slope in x (the new user's site of issue 21)
    "u_courtyard": {
        "scene": {
            "ground": {"min_xy_m": [-24.0, -24.0], "max_xy_m": [54.0, 54.0], "step_m": 2.0},
            "boxes": [
                {"name": "west", "center_xyz_m": [4.0, 15.0, 3.05], "size_xyz_m": [8.0, 30.0, 7.1]},
                {"name": "east", "center_xyz_m": [26.0, 15.0, 3.35], "size_xyz_m": [8.0, 30.0, 7.7]},
                {"name": "north", "center_xyz_m": [15.0, 26.0, 3.2], "size_xyz_m": [14.0, 8.0, 7.4]},
            ],
        },
        "terrain": {"z0_m": 0.0, "slope_x": 0.02, "slope_y": 0.0},
        "loop": [[-6, -6], [36, -6], [36, 36], [-6, 36], [-6, -4]],
        "n_stops": 27,
    },
    # an L-shaped building (a 40 x 10 m wing, 9 m high, and a 10 x 30 m wing, 6 m high) on a 1.5 % slope in y,
    # the planner never saw (session 6); the loop follows the L's six outer walls
    "l_building": {
        "scene": {
            "ground": {"min_xy_m": [-30.0, -20.0], "max_xy_m": [50.0, 60.0], "step_m": 2.0},
            "boxes": [
                {"name": "south_wing", "center_xyz_m": [10.0, 5.0, 4.5], "size_xyz_m": [40.0, 10.0, 9.4]},
                {"name": "east_wing", "center_xyz_m": [25.0, 25.0, 3.3], "size_xyz_m": [10.0, 30.0, 7.4]},
            ],
        },
        "terrain": {"z0_m": 0.0, "slope_x": 0.0, "slope_y": 0.015},
        "loop": [[-16, -6], [36, -6], [36, 46], [14, 46], [14, 16], [-16, 16], [-16, -4]],
        "n_stops": 33,
    },
}


def write_site(name: str, root: Path) -> tuple[Path, Path, Path]:
    """The site's mesh (PLY), its scene file (kind mesh), the hand-made loop's experiment config, the plan config."""
    from cpsgraph._open3d import import_open3d
    from cpsgraph.sim.scene import SceneConfig, build_scene_mesh
    from cpsgraph.sim.terrain import TerrainConfig

    site = SITES[name]
    root.mkdir(parents=True, exist_ok=True)
    mesh_path = root / f"{name}.ply"
    mesh = build_scene_mesh(SceneConfig.model_validate(site["scene"]), TerrainConfig.model_validate(site["terrain"]))
    assert import_open3d().io.write_triangle_mesh(str(mesh_path), mesh)
    scene_path = root / f"{name}_scene.yaml"
    scene_path.write_text(yaml.safe_dump({"scene": {"mesh": {"file": mesh_path.name}}, "terrain": site["terrain"]}))
    outdoor = read_yaml(HERE / "outdoor_building.yaml")
    scenario = dict(outdoor["scenario"], name=f"{name}_hand_made")
    scenario["route"] = {"waypoints_xy_m": site["loop"], "step_m": 6.28, "n_stops": site["n_stops"]}
    experiment = dict(outdoor, name=f"{name}_hand_made", scene_file=scene_path.name, scenario=scenario)
    experiment.pop("paper", None)
    hand_path = root / f"{name}_hand_made.yaml"
    hand_path.write_text(yaml.safe_dump(experiment, sort_keys=False))
    plan_config = root / f"plan_{name}.yaml"
    start = {"xy_m": [float(v) for v in site["loop"][0]]}
    plan_config.write_text(yaml.safe_dump({"name": f"plan_{name}", "like_experiment": hand_path.name, "start": start}))
    return mesh_path, hand_path, plan_config


def hand_made_figures(path: Path, scene_path: Path, plan_config: Path) -> dict:
    """Duration, coverage and consider sigma of a hand-made experiment, replayed as the planner replays a plan."""
    from cpsgraph.mapping.assemble import scan_to_world
    from cpsgraph.mapping.coverage import CoverageAccumulator
    from cpsgraph.sim.scan import simulate_scan
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.planner.consider import consider_budget
    from cpsgraph.studies.planner.duration import campaign_duration_s, duration_parts
    from cpsgraph.studies.planner.surfaces import scene_target_samples

    config, scene, terrain = load_mapping_experiment(read_yaml(path), path)
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    campaign = simulate(config.scenario.model_copy(update={"noise": False}), line_of_sight=raycaster.line_of_sight)
    coverage = CoverageAccumulator(*scene_target_samples(scene, terrain))
    noiseless = config.scanner.model_copy(update={"range_sigma_m": 0.0})
    for name in campaign.scan_stations:
        T = campaign.T_world_station[name].matrix()
        scan = simulate_scan(raycaster, T, noiseless, np.random.default_rng(0))
        coverage.add(scan_to_world(scan.points_scanner_xyz, T, scan.T_body_scanner))
    budget = consider_budget(config.scenario, raycaster.line_of_sight, config.method)
    return {
        "campaign_duration_s": campaign_duration_s(campaign, scan_duration_s=config.scanner.scan_duration_s),
        # the same campaign with its children driving while the parent scans, as the plans do (duration.py)
        "campaign_duration_while_scanning_s": campaign_duration_s(
            campaign, scan_duration_s=config.scanner.scan_duration_s, while_scanning=True
        ),
        "coverage_fraction": coverage.fraction,
        "consider_sigma_xy_m": budget.sigma_xy_m,
        "n_scans": len(campaign.scan_stations),
        "n_stops": len(campaign.parent_stops),
        "duration_parts": duration_parts(campaign, scan_duration_s=config.scanner.scan_duration_s),
        "drivable": children_on_drivable_paths(scene_path, plan_config, campaign),
    }


def planned_parts(plan_yaml: Path, scene_path: Path, plan_config: Path) -> tuple[dict, dict]:
    """:func:`duration_parts` of a written plan, replayed noise-free on its scene, and its children on drivable
    paths."""
    from cpsgraph.sim.scene import SceneRaycaster
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.planner.duration import duration_parts

    config, scene, terrain = load_mapping_experiment(read_yaml(plan_yaml), plan_yaml)
    sight = SceneRaycaster.from_scene(scene, terrain).line_of_sight
    campaign = simulate(config.scenario.model_copy(update={"noise": False}), line_of_sight=sight)
    parts = duration_parts(campaign, scan_duration_s=config.scanner.scan_duration_s)
    return parts, children_on_drivable_paths(scene_path, plan_config, campaign)


def children_on_drivable_paths(scene: Path, plan_config: Path, campaign) -> dict:
    """The duration model times a child's move as a straight line (docs/planner.md, Limits): the same campaign
    with every child's move as long as its shortest path on the planner's drivable grid (8-neighbour Dijkstra, not
    pulled straight: an upper estimate), and the children's total straight and drivable lengths."""
    from scipy.sparse.csgraph import dijkstra

    from cpsgraph.studies.planner.duration import campaign_duration_s, step_times_s
    from cpsgraph.studies.planner.plan import load_plan_config
    from cpsgraph.studies.planner.route import _graph, nearest_free_cell
    from cpsgraph.studies.planner.site import load_site

    config = load_plan_config(plan_config)
    site = load_site(scene, config)
    graph, free = _graph(site, 0.0, 0.0)
    node = {cell: i for i, cell in enumerate(free)}
    moves: dict[int, list[float]] = {}
    stops = campaign.parent_stops
    xyz = {s: campaign.T_world_station[s].translation() for s in stops}
    for a, b in itertools.pairwise(stops):
        moves.setdefault(campaign.cps_step[b], []).append(float(np.linalg.norm(xyz[b] - xyz[a])))
    straight = drivable = 0.0
    for slot in campaign.scenario.formation.children:
        previous, k = xyz[stops[0]][:2], 0
        while (name := f"{slot.name}_{k:04d}") in campaign.p_world_point:
            p = campaign.p_world_point[name][:2]
            ia, ib = (node[nearest_free_cell(site, xy)] for xy in (previous, p))
            path_m = max(float(dijkstra(graph, directed=False, indices=ia)[ib]), float(np.linalg.norm(p - previous)))
            moves.setdefault(campaign.cps_step[name], []).append(path_m)
            straight, drivable = straight + float(np.linalg.norm(p - previous)), drivable + path_m
            previous, k = p, k + 1
    times = step_times_s(campaign, config.robots.speed_m_s, config.scanner.scan_duration_s, moves=moves)
    serial = step_times_s(campaign, config.robots.speed_m_s, config.scanner.scan_duration_s, False, moves)
    overlapped = step_times_s(campaign, config.robots.speed_m_s, config.scanner.scan_duration_s, True, moves)
    return {
        "children_straight_m": straight,
        "children_drivable_m": drivable,
        "straight_duration_s": campaign_duration_s(campaign, config.robots.speed_m_s, config.scanner.scan_duration_s),
        "campaign_duration_s": max(end for _, end in times.values()),
        "campaign_duration_serial_s": max(end for _, end in serial.values()),
        "campaign_duration_while_scanning_s": max(end for _, end in overlapped.values()),
    }


def plan_with(scene: Path, config: Path, out: Path, budgets: dict) -> dict:
    from cpsgraph.studies.planner import run_plan

    t0 = time.perf_counter()
    summary = run_plan(scene, out, config, overwrite=True, budgets=budgets)
    front = json.loads((out / "plan_front.json").read_text())
    parts, drivable = planned_parts(out / "plan.yaml", scene, config)
    return dict(
        summary,
        wall_s=time.perf_counter() - t0,
        front_points=len(front["front"]),
        n_candidates=front["n_candidates"],
        n_consider_evaluated=front["n_consider_evaluated"],
        duration_parts=parts,
        drivable=drivable,
    )


def scene_inputs(name: str, runs: Path) -> tuple[Path, Path, Path]:
    if name.endswith("_mesh") and name.removesuffix("_mesh") in SITES:
        site = name.removesuffix("_mesh")
        return write_site(site, runs / site)
    return HERE.parent / "datasets" / f"{name}.yaml", HERE / f"{name}.yaml", HERE / f"plan_{name}.yaml"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=HERE.parent / "runs")
    parser.add_argument("--out", type=Path, default=HERE / "plan_budgets.json")
    parser.add_argument("--scenes", nargs="*", default=SCENES)
    parser.add_argument("--legs", nargs="+", choices=("duration", "sigma"), default=["duration", "sigma"])
    args = parser.parse_args(argv)
    # The rows of scenes and legs not run now are kept (a leg per scene fits a short CPU slot).
    table: dict[str, dict] = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name in args.scenes:
        scene, hand_path, plan_config = scene_inputs(name, args.runs)
        hand = hand_made_figures(hand_path, scene, plan_config)
        row: dict = dict(table.get(name, {}), hand_made=hand)
        floor = hand["coverage_fraction"]
        # leg -> (the budget given, the row's key, the ratio to the hand-made campaign: (figure, hand-made figure))
        legs = {
            "duration": (
                {"max_duration_s": hand["campaign_duration_s"]},
                "max_duration",
                ("sigma_over_hand_made", "predicted_final_sigma_xy_consider_m", "consider_sigma_xy_m"),
            ),
            "sigma": (
                {"target_sigma_m": hand["consider_sigma_xy_m"]},
                "target_sigma",
                ("duration_over_hand_made", "campaign_duration_s", "campaign_duration_s"),
            ),
        }
        for leg in args.legs:
            budget, key, (ratio, figure, hand_figure) = legs[leg]
            plan = plan_with(scene, plan_config, args.runs / f"plan_{name}_{leg}", budget | {"min_coverage": floor})
            row[key] = plan | {
                ratio: plan[figure] / hand[hand_figure],
                "coverage_at_least_hand_made": plan["coverage_fraction"] >= floor,
            }
            if leg == "sigma":  # against the hand-made campaign as danced, and with the plans' overlap applied
                hand_overlapped = hand["campaign_duration_while_scanning_s"]
                row[key]["duration_over_hand_made_while_scanning"] = plan["campaign_duration_s"] / hand_overlapped
                # both campaigns with their children's moves on drivable paths (an upper estimate, both ways)
                drive, hand_drive = plan["drivable"], hand["drivable"]
                row[key]["drivable_duration_over_hand_made"] = (
                    drive["campaign_duration_s"] / (hand_drive["campaign_duration_s"])
                )
                row[key]["drivable_duration_over_hand_made_while_scanning"] = (
                    drive["campaign_duration_s"] / (hand_drive["campaign_duration_while_scanning_s"])
                )
        table[name] = row
        print(f"{name}: {json.dumps(row)}", flush=True)
    with atomic_path(args.out) as tmp:
        tmp.write_text(json.dumps(table, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
