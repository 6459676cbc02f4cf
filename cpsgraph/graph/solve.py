"""Batch (Levenberg-Marquardt) and incremental (iSAM2) solutions with world-frame marginals."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.geometry import FloatArray, pose_covariance_to_world_xyz_yaw
from cpsgraph.graph.build import BuiltGraph, Model, build_graph

logger = logging.getLogger(__name__)

Method = Literal["batch", "isam2"]


def isam2_params() -> gtsam.ISAM2Params:
    """Settings measured on this problem (DESIGN.md): QR, no wildfire threshold, 0.01 relinearisation."""
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")
    params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(0.0))
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    return params


def lm_params() -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    return params


@dataclass
class Solution:
    """Solved positions, yaws and body poses with lazily computed world-frame marginals."""

    built: BuiltGraph
    method: Method
    values: gtsam.Values
    runtime_s: float
    iterations: int
    _marginals: object = None
    _covariance_cache: dict[str, FloatArray] = field(default_factory=dict)

    @property
    def log(self) -> CampaignLog:
        return self.built.log

    @property
    def stations(self) -> list[str]:
        return list(self.built.log.stations)

    @property
    def points(self) -> list[str]:
        return list(self.built.log.points)

    def _key(self, name: str) -> int:
        try:
            return self.built.keys[name]
        except KeyError:
            raise GraphError(f"unknown station or point {name!r}") from None

    def is_station(self, name: str) -> bool:
        return self.built.is_station(name)

    def position(self, name: str) -> FloatArray:
        """World position (3,) in metres."""
        key = self._key(name)
        if self.is_station(name):
            return self.values.atPose3(key).translation().copy()
        return np.asarray(self.values.atPoint3(key), float).copy()

    def yaw(self, name: str) -> float:
        return float(self.values.atPose3(self._key(name)).rotation().yaw())

    def pose(self, name: str) -> gtsam.Pose3:
        """Body pose T_world_body of a stop (the fast model adds the attitude reading to its level pose)."""
        T = self.values.atPose3(self._key(name))
        if self.built.model == "reference":
            return T
        roll, pitch = self.log.station_tilt[name]
        return gtsam.Pose3(gtsam.Rot3.Ypr(T.rotation().yaw(), pitch, roll), T.translation())

    def _marginal(self, key: int) -> FloatArray:
        if self._marginals is None:
            if self.method == "isam2":
                self._marginals = self.built.isam  # type: ignore[attr-defined]
            else:
                self._marginals = batch_marginals(self.built.graph, self.values)
        try:
            return np.asarray(self._marginals.marginalCovariance(key))
        except RuntimeError as exc:
            raise GraphError(f"marginal covariance failed ({str(exc).strip().splitlines()[0]})") from None

    def covariance(self, name: str) -> FloatArray:
        """World-frame marginal: 4x4 over (x, y, z, yaw) for a stop, 3x3 over (x, y, z) for a point."""
        if name not in self._covariance_cache:
            key = self._key(name)
            S = self._marginal(key)
            if self.is_station(name):
                S = pose_covariance_to_world_xyz_yaw(self.values.atPose3(key), S)
            self._covariance_cache[name] = S
        return self._covariance_cache[name]

    def sigma_xy_m(self, name: str) -> float:
        C = self.covariance(name)
        return float(np.sqrt(C[0, 0] + C[1, 1]))


def batch_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> object:
    """Marginals by Cholesky; on an ill-conditioned system (metres of drift against 1e-7 rad
    control sigmas) fall back to a QR factorisation of the same linearisation, through iSAM2."""
    try:
        marginals = gtsam.Marginals(graph, values)
        return marginals
    except RuntimeError:
        logger.info("Cholesky marginals failed; using QR")
    params = isam2_params()
    params.enableRelinearization = False
    isam = gtsam.ISAM2(params)
    try:
        isam.update(graph, values)
    except RuntimeError as exc:
        raise GraphError(f"marginals failed ({str(exc).strip().splitlines()[0]}); is every coordinate observed?") from None
    return isam


def solve_built(built: BuiltGraph, method: Method = "batch") -> Solution:
    start = time.perf_counter()
    if method == "batch":
        optimizer = gtsam.LevenbergMarquardtOptimizer(built.graph, built.initial, lm_params())
        try:
            values = optimizer.optimize()
        except RuntimeError as exc:
            raise GraphError(f"batch solve failed: {exc}") from None
        iterations = optimizer.iterations()
    elif method == "isam2":
        isam = gtsam.ISAM2(isam2_params())
        iterations = 0
        try:
            for factor_ids, new_names in built.updates:
                new_factors = gtsam.NonlinearFactorGraph()
                for i in factor_ids:
                    new_factors.add(built.graph.at(i))
                new_values = gtsam.Values()
                current = isam.calculateEstimate() if iterations and new_names else None
                for name in new_names:
                    key = built.keys[name]
                    _insert_from_current(built, new_values, key, name, current)
                isam.update(new_factors, new_values)
                iterations += 1
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 update {iterations} failed: {exc}") from None
        values = isam.calculateEstimate()
        built.isam = isam  # type: ignore[attr-defined]
    else:
        raise GraphError(f"unknown method {method!r}: use batch or isam2")
    return Solution(built, method, values, time.perf_counter() - start, iterations)


def _insert_from_current(built: BuiltGraph, new_values: gtsam.Values, key: int, name: str, current: gtsam.Values | None) -> None:
    """New variables start from the sequential procedure re-run on the current estimate (DESIGN.md)."""
    if current is None:
        if built.is_station(name):
            new_values.insert(key, built.initial.atPose3(key))
        else:
            new_values.insert(key, built.initial.atPoint3(key))
        return
    from cpsgraph.graph.initialise import locate_point, resect, try_locate_station
    from cpsgraph.geometry import offset_from_shot

    log = built.log
    if built.is_station(name):
        indices = [i for i, s in enumerate(log.shot_station) if s == name] if name not in _station_index_cache(built) else _station_index_cache(built)[name]
        points = {t: np.asarray(current.atPoint3(built.keys[t])) for t in {log.shot_target[i] for i in indices} if current.exists(built.keys[t])}
        located = try_locate_station(log, name, indices, built_offsets(built), points, None)
        if located is None:
            new_values.insert(key, built.initial.atPose3(key))
            return
        from cpsgraph.graph.build import station_initial_pose

        new_values.insert(key, station_initial_pose(log, built.model, name, located[0], located[1]))
    else:
        new_values.insert(key, _point_from_current(built, name, current, new_values))


def built_offsets(built: BuiltGraph) -> FloatArray:
    cached = getattr(built, "_offsets", None)
    if cached is None:
        from cpsgraph.geometry import offset_from_shot

        cached = offset_from_shot(built.log.shots_rae)
        built._offsets = cached  # type: ignore[attr-defined]
    return cached


def _station_index_cache(built: BuiltGraph) -> dict[str, list[int]]:
    cached = getattr(built, "_station_shots", None)
    if cached is None:
        cached = {}
        for i, s in enumerate(built.log.shot_station):
            cached.setdefault(s, []).append(i)
        built._station_shots = cached  # type: ignore[attr-defined]
    return cached


def _point_from_current(built: BuiltGraph, name: str, current: gtsam.Values, new_values: gtsam.Values) -> FloatArray:
    from cpsgraph.graph.initialise import locate_point

    log = built.log
    for i, target in enumerate(log.shot_target):
        if target != name:
            continue
        station_key = built.keys[log.shot_station[i]]
        source = current if current.exists(station_key) else new_values if new_values.exists(station_key) else None
        if source is None:
            continue
        T = source.atPose3(station_key)
        return locate_point(T.translation(), T.rotation().yaw(), built_offsets(built)[i])
    return np.asarray(built.initial.atPoint3(built.keys[name]), float)


def solve(log: CampaignLog, method: Method = "batch", model: Model = "fast") -> Solution:
    """Build the graph of a log and solve it; ``model='reference'`` uses the Python CustomFactor."""
    built = build_graph(log, model)
    solution = solve_built(built, method)
    logger.info("%s solve (%s model): %d shots, %.3f s", method, model, log.n_shots, solution.runtime_s)
    return solution
