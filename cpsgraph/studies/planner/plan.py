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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.config import read_yaml, validate_config
from cpsgraph.errors import ConfigError
from cpsgraph.estimation.analytic import sequential_information_covariances
from cpsgraph.geometry import FloatArray
from cpsgraph.mapping.coverage import CoverageAccumulator
from cpsgraph.sim.scan import simulate_scan
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.mapping_run import deep_update, load_mapping_experiment
from cpsgraph.studies.planner.additions import LANDMARK_SETUP_S, MAX_LANDMARKS, landmark_sites, with_landmarks
from cpsgraph.studies.planner.budgets import BudgetsConfig
from cpsgraph.studies.planner.config import REMOVED_OBJECTIVE_KEYS, PlanConfig, StartConfig
from cpsgraph.studies.planner.consider import ConsiderBudget, consider_budget
from cpsgraph.studies.planner.dance import experiment_config
from cpsgraph.studies.planner.duration import campaign_duration_s
from cpsgraph.studies.planner.formation import FormationPlan, candidate_formations, move_factor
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
from cpsgraph.studies.planner.reliability import (
    MAX_EXTRA_CHILDREN,
    Reliability,
    constraint_text,
    predicted_reliability,
)
from cpsgraph.studies.planner.replan import RESTART, Restart, completed_experiment
from cpsgraph.studies.planner.route import nearest_free_cell, plan_route
from cpsgraph.studies.planner.site import Site, load_site
from cpsgraph.studies.planner.stations import StationChoice, choose_stations, station_order
from cpsgraph.studies.planner.surfaces import scene_target_samples

logger = logging.getLogger(__name__)

CHILD_GRID_M = 2.0  # child stops are chosen among drivable cells this far apart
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


def child_candidates(site: Site) -> FloatArray:
    stride = max(1, round(CHILD_GRID_M / site.grid_m))
    nx, ny = site.shape
    i, j = np.divmod(np.arange(nx * ny), ny)
    return site.cells_xy[site.free & (i % stride == 0) & (j % stride == 0)]


def _formations(
    stops_xy: FloatArray, site: Site, config: PlanConfig, objective: Any, n_constant: int
) -> list[FormationPlan]:
    """The children's candidate formations along ``stops_xy`` on ``site`` (the per-cycle plan first)."""
    return candidate_formations(
        stops_xy,
        child_candidates(site),
        site.ground_z,
        site.raycaster.line_of_sight_many,
        config.robots,
        config.instruments,
        config.errors,
        objective,
        n_constant=n_constant,
    )


def make_plan(scene_path: Path, config: PlanConfig, out_dir: Path, restart: Restart | None = None) -> Plan:
    """Candidate plans (greedy station prefixes x longest legs), their front, and the budgets' choice."""
    site = load_site(Path(scene_path), config)
    if site.scene is None:  # a bare mesh: a scene file of kind mesh is written beside plan.yaml (outputs.py)
        scene_file = SCENE_YAML
    else:
        scene_file = os.path.relpath(Path(scene_path).resolve(), Path(out_dir).resolve())
    if restart is not None:  # the rest of a campaign: it starts at the campaign's last stop
        start = StartConfig(xy_m=(float(restart.xy_m[0]), float(restart.xy_m[1])), yaw_rad=restart.yaw_rad)
        config = config.model_copy(update={"start": start})
    candidates = candidate_plans(site, config, Path(scene_path), scene_file, restart)
    budgets = config.budgets
    floor = coverage_floor(candidates, budgets)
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


def plan_candidate(
    site: Site,
    config: PlanConfig,
    stations: StationChoice,
    k: int,
    scene_path: Path,
    scene_file: str,
    formation: FormationPlan | None = None,
    restart: Restart | None = None,
) -> Candidate | None:
    """Route, children (the best by the white score) and the noise-free replay of one candidate; None when
    its stations make no route (the start alone) or a move has too few child stops in sight."""
    objective = config.objective
    stops_xy, station_stop, _ = plan_route(
        site,
        stations.xy_m,
        config.robots.footprint_radius_m,
        objective.max_leg_m,
        objective.narrow_clearance_m,
        objective.narrow_penalty,
    )
    if len(stops_xy) < 2:
        return None
    if formation is None:
        try:
            formation = _formations(stops_xy, site, config, objective, n_constant=1)[0]
        except (ConfigError, np.linalg.LinAlgError) as exc:  # a move without children in sight; a degenerate geometry
            logger.info("candidate of %d stations, legs %.1f m dropped: %s", k, objective.max_leg_m, exc)
            return None
    scan_stops = set(station_stop)
    experiment = experiment_config(config, scene_file, stops_xy, formation.children_xy, scan_stops)
    done = [] if restart is None else restart.T_world_scans
    campaign, coverage, summary = replay(dict(experiment, scene_file=str(scene_path.resolve())), site, config, done)
    return Candidate(
        k, config, stations, stops_xy, scan_stops, formation, experiment, campaign, coverage, summary, restart=restart
    )


def meet_reliability(chosen: Candidate, site: Site, config: PlanConfig) -> tuple[Candidate, dict[str, Any]]:
    """The chosen plan's reliability; with constraints, the crew's addition (``additions.py``: landmark prisms,
    a third or fourth child, both) that meets them at the least extra duration, or one ConfigError line
    saying the best reached when none does."""
    b = config.budgets
    own = predicted_reliability(chosen.campaign, config.method)
    record: dict[str, Any] = {"predicted": own.summary(), "n_children": config.robots.n_children, "n_landmarks": 0}
    if b.min_redundancy is None and b.max_mdb_effect_m is None:
        return chosen, record
    record["constraints"] = {"min_redundancy": b.min_redundancy, "max_mdb_effect_m": b.max_mdb_effect_m}
    if own.meets(b.min_redundancy, b.max_mdb_effect_m):
        return chosen, record | {"met": True, "extra_duration_s": 0.0}
    tried = [(c, predicted_reliability(c.campaign, config.method)) for c in reliability_options(chosen, site, config)]
    options = [addition_record(c, r) for c, r in tried]
    meeting = [(c, r) for c, r in tried if r.meets(b.min_redundancy, b.max_mdb_effect_m)]
    if not meeting:
        raise ConfigError(
            f"plan: no addition ({MAX_LANDMARKS} landmark prisms, {config.robots.n_children + MAX_EXTRA_CHILDREN} "
            f"children, or both) meets {constraint_text(b.min_redundancy, b.max_mdb_effect_m)}: {_best_reached(tried)}"
        )
    other, reliability = min(meeting, key=lambda t: t[0].duration_s)
    other.consider = candidate_consider(other, site, config)
    unconstrained = chosen.point() | {"predicted_final_sigma_xy_consider_m": chosen.sigma_m}
    return other, {
        "predicted": reliability.summary(),
        "n_children": other.config.robots.n_children,
        "n_landmarks": len(_landmarks(other)),
        "landmarks_xy_m": [lm["xy_m"] for lm in _landmarks(other)],
        "constraints": record["constraints"],
        "met": True,
        "extra_duration_s": other.duration_s - chosen.duration_s,
        "without_constraints": unconstrained | {"reliability": own.summary()},
        "options": options,
    }


def reliability_options(chosen: Candidate, site: Site, config: PlanConfig) -> list[Candidate]:
    """The crew's additions to the chosen plan, each replayed: 1..MAX_LANDMARKS landmark prisms, a third and a
    fourth child (the same stations, its children planned again), and each of those with the landmarks too."""
    bases = [chosen]
    for extra in range(1, MAX_EXTRA_CHILDREN + 1):
        robots = config.robots.model_copy(update={"n_children": config.robots.n_children + extra})
        more = chosen.config.model_copy(update={"robots": robots})
        scene_file = chosen.experiment["scene_file"]
        other = plan_candidate(
            site, more, chosen.stations, chosen.n_stations, site.source, scene_file, None, chosen.restart
        )
        if other is not None:
            bases.append(other)
    options = [c for c in bases if c is not chosen]
    for base in bases:
        taken = np.vstack([base.stops_xy, *base.formation.children_xy])
        cells = child_candidates(site)
        cells = cells[np.min(np.linalg.norm(cells[:, None] - taken[None], axis=2), axis=1) >= 2 * CHILD_GRID_M]
        sites = landmark_sites(site, base.stops_xy, cells, config, MAX_LANDMARKS)
        options += [with_landmark_prisms(base, sites[:k], site, config) for k in range(1, len(sites) + 1)]
    return options


def with_landmark_prisms(base: Candidate, landmarks_xy: FloatArray, site: Site, config: PlanConfig) -> Candidate:
    """The candidate with landmark prisms at ``landmarks_xy``, replayed; their setup time is in its duration."""
    experiment = with_landmarks(base.experiment, landmarks_xy)
    done = [] if base.restart is None else base.restart.T_world_scans
    campaign, coverage, summary = replay(dict(experiment, scene_file=str(site.source.resolve())), site, config, done)
    summary["campaign_duration_s"] += len(landmarks_xy) * LANDMARK_SETUP_S
    return replace(base, experiment=experiment, campaign=campaign, coverage=coverage, summary=summary, consider=None)


def _best_reached(tried: list[tuple[Candidate, Reliability]]) -> str:
    by_r = max(tried, key=lambda t: t[1].summary()["min_redundancy"])
    by_mdb = min(tried, key=lambda t: t[1].summary()["max_mdb_effect_m"] or np.inf)
    mdb = by_mdb[1].summary()["max_mdb_effect_m"] or np.inf
    return (
        f"best min redundancy {by_r[1].summary()['min_redundancy']:.3f} ({_addition_text(by_r[0])}), "
        f"largest MDB effect {mdb * 1000:.1f} mm ({_addition_text(by_mdb[0])})"
    )


def _landmarks(candidate: Candidate) -> list[dict[str, Any]]:
    return list(candidate.experiment["scenario"].get("landmarks", []))


def _addition_text(candidate: Candidate) -> str:
    return f"{candidate.config.robots.n_children} children, {len(_landmarks(candidate))} landmarks"


def addition_record(candidate: Candidate, reliability: Reliability) -> dict[str, Any]:
    """One addition tried: what it adds, its duration and reliability (plan.json ``reliability.options``)."""
    return {
        "n_children": candidate.config.robots.n_children,
        "n_landmarks": len(_landmarks(candidate)),
        "campaign_duration_s": candidate.duration_s,
        "predicted_final_sigma_xy_m": candidate.white_sigma_m,
        "reliability": reliability.summary(),
    }


def candidate_consider(candidate: Candidate, site: Site, config: PlanConfig) -> ConsiderBudget:
    """The consider budget of the candidate's last stop; with ``--from``, of the completed campaign (the measured
    dance, then the candidate's), or where the log is no CPS dance the rest's plus the restart stop's white error."""
    experiment = dict(candidate.experiment, scene_file=str(site.source.resolve()))
    restart = candidate.restart
    done = None if restart is None else measured_experiment(restart, config, experiment["scene_file"])
    sight = site.raycaster.line_of_sight
    if done is not None:
        experiment = completed_experiment(done, experiment)
        sight = shots_made_from(restart.done_stops_xy_m, sight)
    scenario, _ = scenario_and_scanner(experiment, site)
    budget = consider_budget(scenario, sight, config.method)
    if restart is not None and done is None:  # the restart stop's own error, carried to the rest's last stop
        budget.source_cov[RESTART] = restart.cov_xy_at(candidate.stops_xy[-1])
    return budget


def shots_made_from(stops_xy: FloatArray, sight: Any) -> Any:
    """``sight``, except that a shot from one of the measured stops is clear: it was made.  (Their solved xy,
    off the true ones by the restart's sigma - decimetres on the long route - may graze a wall the true
    sight line cleared; the rest's shots were checked by its replay.)"""
    measured = np.asarray(stops_xy, float)

    def clear(a_xyz: FloatArray, b_xyz: FloatArray) -> bool:
        if np.min(np.linalg.norm(measured - np.asarray(a_xyz, float)[:2], axis=1)) < 2e-3:  # plan.yaml: mm
            return True
        return bool(sight(a_xyz, b_xyz))

    return clear


def measured_experiment(restart: Restart, config: PlanConfig, scene_file: str) -> dict[str, Any] | None:
    """The measured part of a campaign as a planned experiment (its solved stops), None when it is no CPS dance
    of ``robots.n_children`` children."""
    children = restart.done_children_xy_m
    if children is None or len(children[0]) != config.robots.n_children:
        return None
    return experiment_config(config, scene_file, restart.done_stops_xy_m, children, set())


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
    candidates = _formations(stops_xy, site, config, objective, n_constant=n_constant)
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


def scenario_and_scanner(experiment: dict[str, Any], site: Site) -> tuple[Any, Any]:
    """The validated scenario and scanner of a planned experiment (a bare mesh: on the fitted terrain)."""
    if site.scene is not None:
        mapping, _, _ = load_mapping_experiment(experiment, None)
        return mapping.scenario, mapping.scanner
    from cpsgraph.sensors.laser_scanner import LaserScannerConfig
    from cpsgraph.sim.scenario import ScenarioConfig

    data = dict(experiment["scenario"], terrain=site.terrain.model_dump())
    return ScenarioConfig.model_validate(data), LaserScannerConfig.model_validate(experiment["scanner"])


def replay(
    experiment: dict[str, Any], site: Site, config: PlanConfig, done_scans: list[FloatArray] | None = None
) -> tuple[SimulatedCampaign, CoverageAccumulator, dict[str, float | int]]:
    """Replay the plan noise-free as ``cpsgraph run`` would: predicted (white) sigma, coverage, duration;
    ``done_scans`` (T_world_body of scans a restarted campaign took) count as covered too."""
    scenario, scanner = scenario_and_scanner(experiment, site)
    campaign = simulate(scenario.model_copy(update={"noise": False}), line_of_sight=site.raycaster.line_of_sight)
    positions, yaws = campaign.truth_geometry()
    last = campaign.parent_stops[-1]
    C = sequential_information_covariances(campaign.log, positions, yaws)[last]
    coverage = CoverageAccumulator(*target_samples(site, config), config.target_spacing_m)
    noiseless = scanner.model_copy(update={"range_sigma_m": 0.0})
    rng = np.random.default_rng(0)
    from cpsgraph.mapping.assemble import scan_to_world

    for T in [*(done_scans or []), *(campaign.T_world_station[n].matrix() for n in campaign.scan_stations)]:
        scan = simulate_scan(site.raycaster, T, noiseless, rng)
        coverage.add(scan_to_world(scan.points_scanner_xyz, T, scan.T_body_scanner))
    summary = {
        "predicted_final_sigma_xy_m": float(np.sqrt(C[0, 0] + C[1, 1])),
        "coverage_fraction": coverage.fraction,
        "n_stops": len(campaign.parent_stops),
        "n_scans": len(campaign.scan_stations),
        "travel_m": campaign.distance_traveled_m,
        "campaign_duration_s": campaign_duration_s(campaign, config.robots.speed_m_s, scanner.scan_duration_s),
    }
    return campaign, coverage, summary


def target_samples(site: Site, config: PlanConfig) -> tuple[FloatArray, FloatArray]:
    """The coverage samples and their areas, as a run counts them (cached on the site: every candidate's)."""
    if site.coverage_targets is None:
        if site.scene is not None:
            site.coverage_targets = scene_target_samples(site.scene, site.terrain, config.surfaces)
        else:
            samples, weights, _ = site.target_samples()
            site.coverage_targets = (samples, weights)
    return site.coverage_targets
