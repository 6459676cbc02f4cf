"""One candidate plan made and checked: its children, its noise-free replay, its consider sigma.

``plan_candidate`` plans the route through a choice of scan stations, the children's stops along it
(``formation.py``) and replays the dance noise-free on the mesh as ``cpsgraph run`` will execute it
(every shot's sight and range checked again): the exact sequential information covariance of that
log is the white sigma, noise-free scans at the stations give the coverage with the run's own
function.  ``candidate_consider`` adds what the simulator's systematic error sources do to the last
stop (``consider.py``), for ``plan --from`` that of the completed campaign.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.errors import ConfigError
from cpsgraph.estimation.analytic import sequential_information_covariances
from cpsgraph.geometry import FloatArray
from cpsgraph.mapping.coverage import CoverageAccumulator
from cpsgraph.sim.scan import simulate_scan
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.studies.mapping_run import load_mapping_experiment
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.consider import ConsiderBudget, consider_budget
from cpsgraph.studies.planner.dance import experiment_config
from cpsgraph.studies.planner.duration import campaign_duration_s
from cpsgraph.studies.planner.formation import FormationPlan, candidate_formations
from cpsgraph.studies.planner.front import Candidate
from cpsgraph.studies.planner.replan import RESTART, Restart, completed_experiment
from cpsgraph.studies.planner.route import plan_route
from cpsgraph.studies.planner.site import Site
from cpsgraph.studies.planner.stations import StationChoice
from cpsgraph.studies.planner.surfaces import scene_target_samples

logger = logging.getLogger(__name__)

CHILD_GRID_M = 2.0  # child stops are chosen among drivable cells this far apart


def child_candidates(site: Site) -> FloatArray:
    stride = max(1, round(CHILD_GRID_M / site.grid_m))
    nx, ny = site.shape
    i, j = np.divmod(np.arange(nx * ny), ny)
    return site.cells_xy[site.free & (i % stride == 0) & (j % stride == 0)]


def site_formations(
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
            formation = site_formations(stops_xy, site, config, objective, n_constant=1)[0]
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
    campaign = noise_free_campaign(scenario, site)
    coverage = CoverageAccumulator(*target_samples(site, config), config.target_spacing_m)
    noiseless = scanner.model_copy(update={"range_sigma_m": 0.0})
    rng = np.random.default_rng(0)
    from cpsgraph.mapping.assemble import scan_to_world

    for T in [*(done_scans or []), *(campaign.T_world_station[n].matrix() for n in campaign.scan_stations)]:
        scan = simulate_scan(site.raycaster, T, noiseless, rng)
        coverage.add(scan_to_world(scan.points_scanner_xyz, T, scan.T_body_scanner))
    summary = {
        "predicted_final_sigma_xy_m": white_sigma_xy_m(campaign),
        "coverage_fraction": coverage.fraction,
        "n_stops": len(campaign.parent_stops),
        "n_scans": len(campaign.scan_stations),
        "travel_m": campaign.distance_traveled_m,
        "campaign_duration_s": campaign_duration_s(campaign, config.robots.speed_m_s, scanner.scan_duration_s),
    }
    return campaign, coverage, summary


def noise_free_campaign(scenario: Any, site: Site) -> SimulatedCampaign:  # a ScenarioConfig
    """The scenario simulated without noise on the site's line of sight (every replay of a plan)."""
    return simulate(scenario.model_copy(update={"noise": False}), line_of_sight=site.raycaster.line_of_sight)


def white_sigma_xy_m(campaign: SimulatedCampaign) -> float:
    """The predicted (white) horizontal sigma of the campaign's last parent stop."""
    positions, yaws = campaign.truth_geometry()
    C = sequential_information_covariances(campaign.log, positions, yaws)[campaign.parent_stops[-1]]
    return float(np.sqrt(C[0, 0] + C[1, 1]))


def target_samples(site: Site, config: PlanConfig) -> tuple[FloatArray, FloatArray]:
    """The coverage samples and their areas, as a run counts them (cached on the site: every candidate's)."""
    if site.coverage_targets is None:
        if site.scene is not None:
            site.coverage_targets = scene_target_samples(site.scene, site.terrain, config.surfaces)
        else:
            samples, weights, _ = site.target_samples()
            site.coverage_targets = (samples, weights)
    return site.coverage_targets
