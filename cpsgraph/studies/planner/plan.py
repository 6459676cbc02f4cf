"""``cpsgraph plan SCENE --out DIR [--config PLAN.yaml]``: stations -> route -> children -> dance -> outputs.

The plan is then checked the way ``cpsgraph run`` will execute it: the simulator walks the planned
dance noise-free on the mesh (every shot's sight and range checked again), the exact sequential
information covariance of that log gives the predicted final sigma_xy (the white-noise marginal
the solver will report), the consider analysis (``consider.py``) adds what the simulator's
systematic error sources do to it, and noise-free scans at the planned stations give the coverage
with the same function a run uses.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.config import read_yaml, validate_config
from cpsgraph.errors import ConfigError
from cpsgraph.geometry import FloatArray
from cpsgraph.studies.mapping_run import deep_update
from cpsgraph.studies.planner.additions import meet_reliability
from cpsgraph.studies.planner.budgets import BudgetsConfig
from cpsgraph.studies.planner.candidate import (
    candidate_consider,
    child_candidates,
    plan_candidate,
    scenario_and_scanner,
    site_formations,
)
from cpsgraph.studies.planner.config import REMOVED_OBJECTIVE_KEYS, PlanConfig, StartConfig
from cpsgraph.studies.planner.consider import ConsiderBudget, consider_budget
from cpsgraph.studies.planner.dance import experiment_config
from cpsgraph.studies.planner.formation import FormationPlan, move_factor
from cpsgraph.studies.planner.front import (
    Candidate,
    choose,
    coverage_floor,
    evaluate_consider,
    front_record,
    prefix_counts,
    unique,
    variants,
)
from cpsgraph.studies.planner.replan import RESTART, Restart
from cpsgraph.studies.planner.route import nearest_free_cell
from cpsgraph.studies.planner.site import Site, load_site
from cpsgraph.studies.planner.stations import choose_stations, station_order
from cpsgraph.studies.planner.still import still_children_candidates

logger = logging.getLogger(__name__)

SCENE_YAML = "scene.yaml"  # the scene file a plan of a bare mesh writes (its mesh file relative to it)


@dataclass
class Plan:
    """The budgets' choice among the candidates (``chosen``: its stations, route, children, replay and consider
    budget) and what was found on the way to it."""

    config: PlanConfig  # the user's PLAN.yaml (``chosen.config`` is the candidate's variant of its objective)
    site: Site
    chosen: Candidate
    formation_ranking: list[dict[str, float]]  # candidates by consider sigma (empty: chosen by the white score)
    front: dict[str, Any]  # plan_front.json
    reliability: dict[str, Any]  # plan.json's "reliability": the chosen plan's, and the one without constraints
    restart: dict[str, Any] | None = None  # plan.json's "restart" (plan --from CAMPAIGN)

    @property
    def consider(self) -> ConsiderBudget:
        assert self.chosen.consider is not None  # the choice is made among evaluated candidates only
        return self.chosen.consider

    @property
    def summary(self) -> dict[str, float | int]:
        """The chosen candidate's replay figures and its consider sigma."""
        return dict(self.chosen.summary, predicted_final_sigma_xy_consider_m=self.chosen.sigma_m)


def load_plan_config(path: Path | None) -> PlanConfig:
    """PLAN.yaml; with ``like_experiment`` the experiment's robots' sections are defaults, PLAN.yaml's own keys win."""
    if path is None:
        return PlanConfig()
    data = read_yaml(path)
    _drop_removed_keys(data, path)
    like = data.get("like_experiment") if isinstance(data, dict) else None
    if isinstance(like, str):
        experiment_path = Path(path).parent / like
        if not experiment_path.is_file():
            raise ConfigError(f"{path}: like_experiment: {like} not found (relative to {Path(path).parent})")
        experiment = read_yaml(experiment_path)
        scenario = experiment.get("scenario") or {}
        inherited = {k: scenario[k] for k in ("instruments", "errors") if k in scenario}
        inherited.update({k: experiment[k] for k in ("scanner", "seed", "method", "map_voxel_m") if k in experiment})
        data = deep_update(inherited, data)
    return validate_config(data, PlanConfig, str(path))


def _drop_removed_keys(data: object, path: Path) -> None:
    """Earlier PLAN.yaml files load: a removed per-scene knob is dropped with one warning naming its successor."""
    objective = data.get("objective") if isinstance(data, dict) else None
    if not isinstance(objective, dict):
        return
    for key, successor in REMOVED_OBJECTIVE_KEYS.items():
        if key in objective:
            objective.pop(key)
            logger.warning(
                "%s: objective.%s is no longer used (ignored): the plan is chosen by %s", path, key, successor
            )


def start_xy(site: Site, config: PlanConfig) -> FloatArray:
    if config.start.xy_m is not None:
        return np.asarray(config.start.xy_m, float)
    corner = site.cells_xy.min(axis=0)
    return site.cells_xy[nearest_free_cell(site, corner)].copy()


def make_plan(scene_path: Path, config: PlanConfig, out_dir: Path, restart: Restart | None = None) -> Plan:
    """Candidate plans (greedy station prefixes x longest legs), their front, and the budgets' choice."""
    site = load_site(Path(scene_path), config)
    if site.scene is None:  # a bare mesh: a scene file of kind mesh is written beside plan.yaml (outputs.py)
        scene_file = SCENE_YAML
    else:
        scene_file = os.path.relpath(Path(scene_path).resolve(), Path(out_dir).resolve())
    if restart is not None:  # the rest of a campaign: it starts at the campaign's last stop
        restart.check_on_site(np.array([site.cells_xy.min(axis=0), site.cells_xy.max(axis=0)]), Path(scene_path))
        start = StartConfig(xy_m=(float(restart.xy_m[0]), float(restart.xy_m[1])), yaw_rad=restart.yaw_rad)
        config = config.model_copy(update={"start": start})
    candidates = candidate_plans(site, config, Path(scene_path), scene_file, restart)
    budgets = config.budgets
    floor = coverage_floor(candidates, budgets)
    if budgets.target_sigma_m is not None:  # precision to spend: children that stay still for fewer steps
        candidates += still_children_candidates(candidates, site, config, floor)
    evaluate_consider(
        candidates, lambda c: candidate_consider(c, site, config), budgets, floor, config.objective.front_points
    )
    chosen = choose(candidates, budgets, floor)
    chosen, ranking = rank_formations(chosen, site, config, Path(scene_path), scene_file, budgets, floor)
    chosen, reliability = meet_reliability(chosen, site, config)
    return Plan(
        config,
        site,
        chosen,
        ranking,
        front_record(candidates, chosen, budgets, floor),
        reliability,
        None if restart is None else restart_record(restart, chosen),
    )


def candidate_plans(
    site: Site, config: PlanConfig, scene_path: Path, scene_file: str, restart: Restart | None = None
) -> list[Candidate]:
    """Every distinct candidate: the greedy order's first k stations x the candidate legs."""
    done_xy = [] if restart is None else [T[:2, 3] for T in restart.T_world_scans]
    order = station_order(site, config, start_xy(site, config), child_candidates(site), done_xy)
    candidates = [
        c
        for k in prefix_counts(len(order.xy_m))
        for variant in variants(config)
        if (c := plan_candidate(site, variant, choose_stations(order, k), k, scene_path, scene_file, None, restart))
    ]
    if not candidates:
        raise ConfigError(
            f"plan: {scene_path}: no scan station beside the start qualifies (candidates need "
            f"{config.objective.narrow_clearance_m:g} m clearance and children in sight at "
            f">= {config.objective.min_child_range_m:g} m); lower objective.narrow_clearance_m / min_child_range_m"
        )
    return unique(candidates)


def restart_record(restart: Restart, chosen: Candidate) -> dict[str, Any]:
    """plan.json's "restart": where the rest starts and what the measured part contributes."""
    C = restart.cov_xyz_yaw
    return {
        "from": str(restart.source),
        "first_stop": restart.stop,
        "first_stop_xy_m": [float(v) for v in restart.xy_m],
        "first_stop_sigma_xy_m": float(np.sqrt(C[0, 0] + C[1, 1])),
        "n_scans_done": len(restart.T_world_scans),
        "restart_term_at_last_stop_m": float(np.sqrt(np.trace(restart.cov_xy_at(chosen.stops_xy[-1])))),
        # the consider sigma is the completed campaign's (the measured dance read back), or the rest's plus the
        # restart term when the log is no CPS dance (replan.py)
        "consider_of": "completed_campaign" if RESTART not in chosen.consider.source_cov else "rest_and_restart_term",
    }


def rank_formations(
    chosen: Candidate,
    site: Site,
    config: PlanConfig,
    scene_path: Path,
    scene_file: str,
    budgets: BudgetsConfig,
    floor: float,
) -> tuple[Candidate, list[dict[str, float]]]:
    """With ``select_by: consider``: the chosen route's formations ranked by their consider sigma; another
    formation replaces the candidate's when its consider sigma is lower at no cost in the budgets' objective
    (no longer when duration is minimised; within the duration budget, covering no less, otherwise)."""
    formation, ranking = choose_formation(site, chosen.config, chosen.stops_xy, chosen.scan_stops, scene_path)
    if not ranking or ranking[0]["chosen"]:  # the candidate's own formation (the white score's best) won
        return chosen, ranking
    other = plan_candidate(
        site, chosen.config, chosen.stations, chosen.n_stations, scene_path, scene_file, formation, chosen.restart
    )
    if other is None:
        return chosen, _keep_first(ranking)
    other.consider = candidate_consider(other, site, config)
    if budgets.max_duration_s is None or budgets.target_sigma_m is not None:  # duration is the objective
        better = other.duration_s <= chosen.duration_s and other.sigma_m < chosen.sigma_m
    else:  # sigma (or coverage, then sigma) within the duration budget
        better = other.duration_s <= budgets.max_duration_s and other.sigma_m < chosen.sigma_m
    better &= other.coverage_fraction >= (chosen.coverage_fraction if budgets.priority == "coverage" else floor)
    return (other, ranking) if better else (chosen, _keep_first(ranking))


def _keep_first(ranking: list[dict[str, float]]) -> list[dict[str, float]]:
    """The ranking when the budgets kept the candidate's own formation (the white score's best, first)."""
    for i, r in enumerate(ranking):
        r["rejected_by_budgets"] = bool(r["chosen"])
        r["chosen"] = i == 0
    return ranking


def choose_formation(
    site: Site, config: PlanConfig, stops_xy: FloatArray, scan_stops: set[int], scene_path: Path
) -> tuple[FormationPlan, list[dict[str, float]]]:
    """The children's stops: the best by the white-noise score, or (``objective.select_by: consider``)
    the candidate with the lowest consider sigma (x the same child-move factor) among the per-cycle
    plan and the ``objective.consider_candidates`` best constant formations."""
    objective = config.objective
    n_constant = objective.consider_candidates if objective.select_by == "consider" else 1
    candidates = site_formations(stops_xy, site, config, objective, n_constant=n_constant)
    if objective.select_by == "white" or len(candidates) == 1 or not config.errors.any_enabled():
        return candidates[0], []
    ranking = []
    for f in candidates:
        experiment = experiment_config(config, str(scene_path.resolve()), stops_xy, f.children_xy, scan_stops)
        scenario, _ = scenario_and_scanner(experiment, site)
        consider = consider_budget(scenario, site.raycaster.line_of_sight, config.method).sigma_xy_m
        C = f.stop_covariances[-1]
        factor = move_factor(f, stops_xy, objective)
        ranking.append(
            {
                "white_sigma_xy_m": float(np.sqrt(C[0, 0] + C[1, 1])),
                "consider_sigma_xy_m": consider,
                "move_factor": factor,
            }
        )
    best = int(np.argmin([r["consider_sigma_xy_m"] ** 2 * r["move_factor"] for r in ranking]))
    for i, r in enumerate(ranking):
        r["chosen"] = i == best
    logger.info("formation by consider sigma: candidate %d of %d (%s)", best, len(ranking), ranking)
    return candidates[best], ranking
