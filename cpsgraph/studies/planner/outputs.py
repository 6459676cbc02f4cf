"""What ``cpsgraph plan`` writes: plan.yaml, plan.json, plan_details.json, plan.png, plan.rrd (one atomic folder).

A plan of a bare mesh (PLY/OBJ) also writes ``scene.yaml``: a scene of kind mesh (the mesh file,
relative to it, and the terrain plane fitted to the mesh's ground), the ``scene_file`` of plan.yaml.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml

from cpsgraph.io.atomic import atomic_output_dir, atomic_write_json
from cpsgraph.studies.planner.plan import SCENE_YAML, Plan

PLOT_MAX_HEIGHT_M = 2.5
PLAN_JSON_KEYS = (
    "predicted_final_sigma_xy_m",
    "coverage_fraction",
    "n_stops",
    "n_scans",
    "travel_m",
    "campaign_duration_s",
)


def write_plan(plan: Plan, out_dir: Path, overwrite: bool = False) -> None:
    with atomic_output_dir(out_dir, overwrite=overwrite) as scratch:
        header = (
            f"# Planned by `cpsgraph plan` for {plan.site.source.name}: run with\n"
            f"#   cpsgraph run {Path(out_dir) / 'plan.yaml'} --out runs/{plan.config.name}\n"
        )
        if plan.site.scene is None:
            (scratch / SCENE_YAML).write_text(yaml.safe_dump(mesh_scene_file(plan, Path(out_dir)), sort_keys=False))
        (scratch / "plan.yaml").write_text(
            header + yaml.safe_dump(plan.chosen.experiment, sort_keys=False, width=200, default_flow_style=None)
        )
        atomic_write_json(
            scratch / "plan.json",
            {k: plan.summary[k] for k in PLAN_JSON_KEYS}
            | {
                "predicted_final_sigma_xy_consider_m": plan.consider.sigma_xy_m,
                "consider_budget_m": plan.consider.budget_m(),
                "budgets": plan.front["budgets"],
                "reliability": plan.reliability,
            }
            | ({} if plan.restart is None else {"restart": plan.restart}),
        )
        atomic_write_json(scratch / "plan_front.json", plan.front)
        plot_front(plan.front, scratch / "plan_front.png")
        details = {
            "scene": str(plan.site.source),
            "stations_xy_m": plan.chosen.stations.xy_m.round(3).tolist(),
            "station_model_coverage_fraction": plan.chosen.stations.predicted_fraction,
            "target_area_m2": plan.chosen.coverage.area_m2,
            "predicted_sigma_xy_per_stop_m": [
                float(np.sqrt(C[0, 0] + C[1, 1])) for C in plan.chosen.formation.stop_covariances
            ],
            "predicted_sigma_yaw_per_stop_deg": [
                float(np.degrees(np.sqrt(max(C[3, 3], 0.0)))) for C in plan.chosen.formation.stop_covariances
            ],
            "formation_ranking": plan.formation_ranking,
            "n_shots": plan.chosen.campaign.log.n_shots,
            "shot_range_min_m": float(plan.chosen.campaign.log.shots_rae[:, 0].min()),
            "config": plan.config.model_dump(mode="json"),
        }
        atomic_write_json(scratch / "plan_details.json", details)
        plot_plan(plan, scratch / "plan.png")
        write_plan_recording(plan, scratch / "plan.rrd")


def plot_front(front: dict, path: Path) -> None:
    """Duration against consider sigma of the non-dominated plans, coloured by coverage, the chosen one starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = front["front"]
    t = np.array([p["campaign_duration_s"] for p in points]) / 60.0
    sigma = np.array([p["predicted_final_sigma_xy_consider_m"] for p in points]) * 1000.0
    coverage = np.array([p["coverage_fraction"] for p in points])
    fig, ax = plt.subplots(figsize=(8, 5.5))
    dots = ax.scatter(t, sigma, c=coverage, cmap="viridis", s=40, edgecolors="k", linewidths=0.4, zorder=3)
    fig.colorbar(dots, ax=ax, label="coverage fraction")
    for p, x, y in zip(points, t, sigma, strict=True):
        ax.annotate(f"{p['n_scans']} scans", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=6)
    chosen = [i for i, p in enumerate(points) if p["chosen"]]
    ax.scatter(
        t[chosen],
        sigma[chosen],
        marker="*",
        s=320,
        facecolors="none",
        edgecolors="tab:red",
        lw=1.5,
        zorder=4,
        label="chosen plan",
    )
    budgets = front["budgets"]
    if budgets.get("max_duration_s"):
        ax.axvline(budgets["max_duration_s"] / 60.0, color="tab:red", ls="--", lw=0.8, label="duration budget")
    if budgets.get("target_sigma_m"):
        ax.axhline(budgets["target_sigma_m"] * 1000.0, color="tab:purple", ls="--", lw=0.8, label="sigma target")
    ax.set_xlabel("campaign duration (min)")
    ax.set_ylabel("consider σxy of the last stop (mm)")
    ax.set_title(
        f"trade-off front: {len(points)} non-dominated plans of {front['n_candidates']} candidates "
        f"(coverage floor {budgets['coverage_floor']:.3f})",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def mesh_scene_file(plan: Plan, out_dir: Path) -> dict:
    """The scene file of a bare mesh's plan: kind mesh, the file relative to ``out_dir``, the fitted terrain."""
    mesh_file = os.path.relpath(plan.site.source.resolve(), Path(out_dir).resolve())
    return {
        "scene": {
            "description": f"the mesh {plan.site.source.name} (cpsgraph plan)",
            "mesh": {"file": mesh_file, "ground_max_slope": plan.config.robots.max_slope},
        },
        "terrain": plan.site.terrain.model_dump(mode="json"),
    }


def plot_plan(plan: Plan, path: Path) -> None:
    """Plan view: drivable ground, covered / missed surfaces, route, stops, scans, children, sight lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    site, campaign = plan.site, plan.chosen.campaign
    fig, ax = plt.subplots(figsize=(10, 7))
    blocked = site.cells_xy[~site.free]
    ax.scatter(blocked[:, 0], blocked[:, 1], s=2, c="0.85", marker="s", label="not drivable")
    cov = plan.chosen.coverage
    # Plan view of the walls: samples up to 2.5 m above the ground (ceilings and roofs would hide them).
    low = cov.samples_xyz[:, 2] <= site.ground_z(cov.samples_xyz[:, :2]) + PLOT_MAX_HEIGHT_M
    s, hit = cov.samples_xyz[low], cov.covered[low]
    step = max(1, len(s) // 30000)
    s, hit = s[::step], hit[::step]
    ax.scatter(s[~hit, 0], s[~hit, 1], s=1, c="tab:red", alpha=0.5, label="missed surface (below 2.5 m)")
    ax.scatter(s[hit, 0], s[hit, 1], s=1, c="tab:green", alpha=0.3, label="covered surface (below 2.5 m)")
    positions, _ = campaign.truth_geometry()
    for station, target in zip(campaign.log.shot_station, campaign.log.shot_target, strict=True):
        a, b = positions[station], positions[target]
        ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:orange", lw=0.3, alpha=0.5)
    xy = np.array([positions[p][:2] for p in campaign.parent_stops])
    ax.plot(xy[:, 0], xy[:, 1], "-o", color="tab:blue", ms=3, lw=1.2, label=f"parent route ({len(xy)} stops)")
    scans = np.array([positions[p][:2] for p in campaign.scan_stations])
    ax.scatter(
        scans[:, 0], scans[:, 1], marker="*", s=120, c="gold", edgecolors="k", zorder=5, label=f"scan ({len(scans)})"
    )
    for i, slot in enumerate(campaign.scenario.formation.children):
        c = np.array([p[:2] for n, p in campaign.p_world_point.items() if n.startswith(slot.name + "_")])
        ax.scatter(c[:, 0], c[:, 1], marker="^", s=14, color=f"C{i + 4}", label=f"{slot.name} stops")
    ax.plot([], [], color="tab:orange", lw=0.6, label="sight lines (shots)")
    summary = plan.summary
    ax.set_title(
        f"{plan.config.name}: coverage {summary['coverage_fraction']:.1%}, "
        f"predicted σxy {summary['predicted_final_sigma_xy_m'] * 100:.1f} cm "
        f"(with the systematic errors {summary['predicted_final_sigma_xy_consider_m'] * 100:.1f} cm), "
        f"{summary['campaign_duration_s'] / 60:.1f} min",
        fontsize=10,
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_plan_recording(plan: Plan, path: Path) -> None:
    """plan.rrd: the mesh, every planned stop (parents with their predicted 3-sigma ellipsoid), the shots."""
    from cpsgraph.io.recording import write_recording

    campaign = plan.chosen.campaign
    positions, _yaws = campaign.truth_geometry()
    stops = []
    for k, name in enumerate(campaign.parent_stops):
        C = plan.chosen.formation.stop_covariances[k] if k < len(plan.chosen.formation.stop_covariances) else None
        stops.append(
            {
                "name": f"parent/{name}",
                "step": campaign.cps_step[name],
                "T_world_body": campaign.T_world_station[name].matrix(),
                "covariance_xyz": None if C is None else C[:3, :3],
            }
        )
    for name, p in campaign.p_world_point.items():
        T = np.eye(4)
        T[:3, 3] = p
        stops.append({"name": name, "step": campaign.cps_step.get(name, 0), "T_world_body": T, "covariance_xyz": None})
    shots = [
        (max(campaign.cps_step.get(s, 0), campaign.cps_step.get(t, 0)) + 1, positions[s], positions[t])
        for s, t in zip(campaign.log.shot_station, campaign.log.shot_target, strict=True)
    ]
    write_recording(path, plan.site.mesh, stops, shots, [], None)
