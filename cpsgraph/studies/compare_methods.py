"""One trial of ``cpsgraph compare``: a simulated campaign and its scans, then every registered method.

A :class:`TrialJob` carries everything a worker needs, already validated (the mapping experiment, its
scene and terrain, the ICP settings and noise calibration): a worker neither reads nor validates a file.
A :class:`Trial` holds the campaign shared by the methods, with the intermediate results several of them
use (dead reckoning, the CPS solutions) computed once.  :data:`METHOD_REGISTRY` maps each method's name
to a function ``trial -> (poses of the scan stops, runtime_s)``; methods run in the registry's order
(same seed, same numbers).

The CPS methods run the stages of ``cpsgraph map`` (:mod:`cpsgraph.pipeline`) on the campaign in
memory, exactly what the pipeline runs on the same campaign written as a folder: the solve with its
quality control (:func:`~cpsgraph.pipeline.solve_log`), the ICP refinement
(:func:`~cpsgraph.pipeline.refine_with_icp`), the scans put into the world with ``scan_to_world`` and
measured against the scene with :class:`cpsgraph.evaluation.MapAccuracy` (raw points; the true
poses give the floor).  tests/test_compare_stages.py checks it against ``map_into`` on the folder.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np

from cpsgraph.estimation.dead_reckoning import dead_reckoning
from cpsgraph.estimation.solve import Solution
from cpsgraph.evaluation import MapAccuracy, Truth
from cpsgraph.mapping.assemble import scan_to_world
from cpsgraph.pipeline import MapOptions, refine_with_icp, solve_log
from cpsgraph.registration.icp import IcpConfig, Registration, chain_poses, icp_chain, kiss_icp_pipeline
from cpsgraph.registration.noise_model import IcpNoiseCalibration
from cpsgraph.sim.scan import simulate_scan
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.simulate import SimulatedCampaign, simulate
from cpsgraph.sim.terrain import TerrainConfig
from cpsgraph.studies.mapping_run import MappingExperimentConfig

Poses = list[np.ndarray]  # 4x4 T_world_body of each scan stop


@dataclass(frozen=True)
class TrialJob:
    """One trial's inputs, validated in the parent process; picklable (process pool, Ray)."""

    mapping: MappingExperimentConfig
    scene: SceneConfig
    terrain: TerrainConfig
    seed: int
    icp: IcpConfig
    calibration: IcpNoiseCalibration | None
    methods: tuple[str, ...]
    map_accuracy_points: int | None  # None: every raw point (as `cpsgraph map`)


def _pose_matrix(T: gtsam.Pose3) -> np.ndarray:
    return np.asarray(T.matrix(), float)


def _relative(poses: Poses) -> Poses:
    return [np.linalg.inv(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]


def registration_counts(registrations: list[Registration]) -> dict[str, int]:
    return {
        "registrations": len(registrations),
        "accepted": sum(r.accepted for r in registrations),
        "not_converged": sum(not r.converged for r in registrations),
        "rejected": sum((not r.accepted) for r in registrations),
    }


@dataclass
class Trial:
    """The campaign every method of one trial estimates, and what the methods share."""

    job: TrialJob
    raycaster: SceneRaycaster
    rng: np.random.Generator
    campaign: SimulatedCampaign
    scans_scanner: list[np.ndarray]  # each scan in the scanner frame (what a campaign folder holds)
    icp_s: float = 0.0
    icp_counts: dict[str, dict[str, int]] = field(default_factory=dict)
    _cps: dict[bool, tuple[Solution, Poses, float]] = field(default_factory=dict)

    @classmethod
    def simulate(cls, job: TrialJob) -> Trial:
        raycaster = SceneRaycaster.shared(job.scene, job.terrain)
        rng = np.random.default_rng(job.seed)
        campaign = simulate(job.mapping.scenario, line_of_sight=raycaster.line_of_sight, seed=job.seed)
        effects = job.mapping.scenario.errors.scanner
        scans = [
            simulate_scan(raycaster, campaign.T_world_station[s], job.mapping.scanner, rng, effects=effects)
            for s in campaign.scan_stations
        ]
        return cls(job, raycaster, rng, campaign, [scan.points_scanner_xyz for scan in scans])

    @property
    def stations(self) -> list[str]:
        return self.campaign.scan_stations

    @property
    def T_body_scanner(self) -> np.ndarray:
        return self.job.mapping.scanner.T_body_scanner

    @cached_property
    def scans_body(self) -> list[np.ndarray]:
        """Each scan in its stop's body frame (what ICP registers, as in the pipeline's refinement)."""
        return [scan_to_world(points, np.eye(4), self.T_body_scanner) for points in self.scans_scanner]

    @cached_property
    def truth(self) -> list[gtsam.Pose3]:
        return [self.campaign.T_world_station[s] for s in self.stations]

    @cached_property
    def evaluation_truth(self) -> Truth:
        """The truth as the pipeline's evaluation reads it from ``truth/`` (poses and the scene mesh)."""
        campaign = self.campaign
        poses = {s: np.asarray(T.matrix(), float) for s, T in campaign.T_world_station.items()}
        return Truth(poses, dict(campaign.p_world_point), self.raycaster.mesh)

    @cached_property
    def accuracy_samples(self) -> list[np.ndarray | None]:
        """Per scan, the indices of its points measured for map accuracy (``None``: all of them).

        The same points for every method (paired comparison), drawn from their own stream so the
        trial's stream is not disturbed: ``map_accuracy_points`` spread over the scans by size."""
        n_points = self.job.map_accuracy_points
        sizes = [len(points) for points in self.scans_scanner]
        if n_points is None or sum(sizes) <= n_points:
            return [None] * len(sizes)
        rng = np.random.default_rng([self.job.seed, 0xACC])
        chosen = np.sort(rng.choice(sum(sizes), n_points, replace=False))
        edges = np.concatenate([[0], np.cumsum(sizes)])
        return [chosen[(chosen >= a) & (chosen < b)] - a for a, b in zip(edges[:-1], edges[1:], strict=True)]

    @cached_property
    def distance_m(self) -> float:
        """Distance travelled along the parent's stops up to the last scan stop."""
        stops = self.campaign.parent_stops
        xyz = np.array([self.campaign.T_world_station[s].translation() for s in stops])
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
        return float(along[stops.index(self.stations[-1])])

    @cached_property
    def dead_reckoning(self) -> tuple[Poses, float]:
        t0 = time.perf_counter()
        dr = dead_reckoning(self.campaign.log)
        return [_pose_matrix(dr[s]) for s in self.stations], time.perf_counter() - t0

    def cps(self, back_projection: bool) -> tuple[Solution, Poses, float]:
        """The CPS solution with (back-projection) or without the landmark shots, solved once, by the
        pipeline's solve stage (quality control included, as ``cpsgraph map``)."""
        if back_projection not in self._cps:
            t0 = time.perf_counter()
            options = MapOptions(method="batch", landmarks=back_projection)
            solution, _, _ = solve_log(self.campaign.log, self.campaign.landmark_names, options)
            poses = [_pose_matrix(solution.pose(s)) for s in self.stations]
            self._cps[back_projection] = (solution, poses, time.perf_counter() - t0)
        return self._cps[back_projection]

    def register(self, relative_guess: Poses) -> list[Registration]:
        """ICP of consecutive scans from the given relative poses (timed into ``icp_s``)."""
        t0 = time.perf_counter()
        chain = icp_chain(self.scans_body, relative_guess, self.job.icp)
        self.icp_s += time.perf_counter() - t0
        return chain


# ----------------------------------------------------------------------------- the methods


def _dead_reckoning(trial: Trial) -> tuple[Poses, float]:
    return trial.dead_reckoning


def _icp_only(trial: Trial) -> tuple[Poses, float]:
    dr_poses, _ = trial.dead_reckoning
    t0 = time.perf_counter()
    chain = trial.register(_relative(dr_poses))
    trial.icp_counts["icp_only"] = registration_counts(chain)
    return chain_poses(chain, dr_poses[0], use_rejected=False), time.perf_counter() - t0


def _icp_kiss(trial: Trial) -> tuple[Poses, float]:
    dr_poses, _ = trial.dead_reckoning
    t0 = time.perf_counter()
    poses = kiss_icp_pipeline(trial.scans_body, _relative(dr_poses), trial.job.icp, T_world_first=dr_poses[0])
    trial.icp_s += time.perf_counter() - t0
    return poses, time.perf_counter() - t0


def _cps_method(back_projection: bool) -> Callable[[Trial], tuple[Poses, float]]:
    def method(trial: Trial) -> tuple[Poses, float]:
        _, poses, runtime_s = trial.cps(back_projection)
        return poses, runtime_s

    return method


def _cps_icp_method(back_projection: bool, name: str) -> Callable[[Trial], tuple[Poses, float]]:
    """CPS plus one calibrated ICP relative-pose factor per accepted registration of consecutive scans
    (registered from the CPS poses): the pipeline's refinement stage (``cpsgraph map --refine icp``);
    without a calibration no factor is added (then it equals CPS, re-solved with the reference model)."""

    def method(trial: Trial) -> tuple[Poses, float]:
        solution, _, cps_s = trial.cps(back_projection)
        t0 = time.perf_counter()
        refined, _, registrations = refine_with_icp(
            solution, zip(trial.stations, trial.scans_body, strict=True), trial.job.icp, trial.job.calibration, "batch"
        )
        trial.icp_s += sum(r.runtime_s for r in registrations)
        trial.icp_counts[name] = registration_counts(registrations)
        return [_pose_matrix(refined.pose(s)) for s in trial.stations], cps_s + time.perf_counter() - t0

    return method


METHOD_REGISTRY: dict[str, Callable[[Trial], tuple[Poses, float]]] = {
    "dead_reckoning": _dead_reckoning,
    "icp_only": _icp_only,
    "icp_kiss": _icp_kiss,
    "cps": _cps_method(False),
    "cps_icp": _cps_icp_method(False, "cps_icp"),
    "cps_bp": _cps_method(True),
    "cps_bp_icp": _cps_icp_method(True, "cps_bp_icp"),
}


# ----------------------------------------------------------------------------- one trial


def map_accuracy_figures(trial: Trial, poses: Poses) -> dict[str, float]:
    """The pipeline's map accuracy (:class:`cpsgraph.evaluation.MapAccuracy`) of the map the poses make:
    raw scan points put into the world with ``scan_to_world``, against the scene mesh, beside the same
    points at the true poses (on the trial's sample of points when ``map_accuracy_points`` is set)."""
    accuracy = MapAccuracy(trial.evaluation_truth)
    for points, sample, T_estimate, T_true in zip(
        trial.scans_scanner, trial.accuracy_samples, poses, trial.truth, strict=True
    ):
        points = points if sample is None else points[sample]
        accuracy.add(
            scan_to_world(points, T_estimate, trial.T_body_scanner), scan_to_world(points, T_true, trial.T_body_scanner)
        )
    return accuracy.figures()


def _metrics(trial: Trial, poses: Poses, runtime_s: float) -> dict:
    errors = np.array([np.linalg.norm(P[:3, 3] - T.translation()) for P, T in zip(poses, trial.truth, strict=True)])
    distance_m = trial.distance_m
    accuracy = map_accuracy_figures(trial, poses)
    return {
        "final_error_percent": 100.0 * errors[-1] / distance_m if distance_m > 0 else None,
        "ate_rmse_m": float(np.sqrt(np.mean(errors**2))),
        "map_accuracy_rms_m": accuracy["map_accuracy_rms_m"],
        "map_accuracy_true_poses_rms_m": accuracy["map_accuracy_true_poses_rms_m"],
        "runtime_s": runtime_s,
        "errors_m": errors.tolist(),
    }


def run_trial(job: TrialJob) -> dict:
    """One campaign, every requested method.  Top level, one picklable argument: any executor runs it."""
    start = time.perf_counter()
    trial = Trial.simulate(job)
    results = {name: _metrics(trial, *method(trial)) for name, method in METHOD_REGISTRY.items() if name in job.methods}
    diagnostics = trial.campaign.diagnostics
    return {
        "seed": job.seed,
        "n_scans": len(trial.stations),
        "distance_traveled_m": trial.distance_m,
        "n_landmark_shots": diagnostics.get("landmark_shots", 0),
        "landmarks_seen_once": diagnostics.get("landmarks_seen_once", []),
        "methods": results,
        "icp_counts": trial.icp_counts,
        "trial_runtime_s": time.perf_counter() - start,
        "icp_runtime_s": trial.icp_s,
    }
