"""Batch (Levenberg-Marquardt) and incremental (iSAM2) solutions with world-frame marginals."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import (
    BuiltGraph,
    ExtraFactor,
    Model,
    build_graph,
    station_initial_pose,
    uses_level_poses,
)
from cpsgraph.estimation.initialise import locate_point, try_locate_station
from cpsgraph.geometry import FloatArray, pose_covariance_to_world_xyz_yaw

logger = logging.getLogger(__name__)

Method = Literal["batch", "isam2"]


def isam2_params() -> gtsam.ISAM2Params:
    """Settings measured on this problem (docs/design-notes.md): QR, wildfire 1e-7, relinearise at 0.01."""
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")
    # Wildfire 1e-7 (0.1 um / 0.1 urad): the default 1e-3 leaves mm-scale estimates stale, 0 makes
    # every update back-substitute through the whole tree (4x slower at 1000 cycles, same answer).
    params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(1e-7))
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    params.enablePartialRelinearizationCheck = True
    return params


def lm_params() -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    # Relative 1e-10: tighter only makes LM creep along the flat directions of very long
    # chains (46 iterations instead of 3 at 4000 cycles, for sub-sigma changes).
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(0.0)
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
    isam: gtsam.ISAM2 | None = None  # the incremental solver (method "isam2"): its marginals are exact QR ones
    _marginals: object = None
    _covariance_cache: dict[str, FloatArray] = field(default_factory=dict)
    newton_steps: int = 0  # Gauss-Newton (QR) steps after LM or iSAM2 until converged (:func:`converge`)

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
        if not uses_level_poses(self.log, self.built.model):
            return T
        roll, pitch = self.log.station_tilt[name]
        return gtsam.Pose3(gtsam.Rot3.Ypr(T.rotation().yaw(), pitch, roll), T.translation())

    def _marginal(self, key: int) -> FloatArray:
        if self._marginals is None:
            if self.isam is not None:
                self._marginals = self.isam
            else:
                self._marginals = batch_marginals(self.built.graph, self.values)
        try:
            S = np.asarray(self._marginals.marginalCovariance(key))
        except (RuntimeError, GraphError) as exc:
            raise GraphError(f"marginal covariance of {self._name_of(key)} failed: {_first_line(exc)}") from None
        # A marginal that cannot be computed is an error, never a silent NaN in estimates.csv.
        if not (np.all(np.isfinite(S)) and np.all(np.diag(S) >= 0.0)):
            raise GraphError(f"marginal covariance of {self._name_of(key)} is not finite and non-negative")
        return S

    def _name_of(self, key: int) -> str:
        return next((n for n, k in self.built.keys.items() if k == key), str(gtsam.DefaultKeyFormatter(key)))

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
    """Marginals by Cholesky, variable by variable falling back to a QR factorisation of the same
    linearisation (through iSAM2) where Cholesky fails: on an ill-conditioned system (metres of drift
    against 1e-7 rad control sigmas) the whole factorisation, on GNU Gama's zoltan-test_2d_dms (heights
    held, 10 km priors on x, y) only 30 of 67 marginals ("Indeterminate linear system"); QR gives
    iSAM2's sigma on every one."""
    try:
        return _CholeskyThenQR(graph, values, gtsam.Marginals(graph, values))
    except RuntimeError:
        logger.info("Cholesky marginals failed; using QR")
    return _CholeskyThenQR(graph, values, None)


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


class _CholeskyThenQR:
    """``marginalCovariance`` by Cholesky where it succeeds, else by QR (built once, on demand)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, cholesky: object) -> None:
        self.graph, self.values, self.cholesky = graph, values, cholesky
        self.qr: gtsam.ISAM2 | None = None

    def marginalCovariance(self, key: int) -> FloatArray:  # noqa: N802 (GTSAM's name)
        if self.cholesky is not None:
            try:
                return np.asarray(self.cholesky.marginalCovariance(key))
            except RuntimeError as exc:
                logger.info("Cholesky marginal failed (%s); using QR", _first_line(exc))
        if self.qr is None:
            params = isam2_params()
            params.enableRelinearization = False
            isam = gtsam.ISAM2(params)
            try:
                isam.update(self.graph, self.values)
            except RuntimeError as exc:
                raise GraphError(f"marginals failed ({_first_line(exc)}); is every coordinate observed?") from None
            self.qr = isam
        return np.asarray(self.qr.marginalCovariance(key))


# Converged when the Gauss-Newton step left is below this in its own metric: λ² = δᵀNδ, the
# squared step in units of the estimate's standard deviations (whitened problem: χ² units).
# Problem-relative, unlike a relative cost decrease: at 4000 cycles LM stopped at λ² = 1.2e-6 by its
# relative tolerance (1e-10 of the cost), 4.7 cm from the optimum along the chain's flat direction;
# two QR Gauss-Newton steps reach 2.4e-14 (the rounding floor) and agree with iSAM2 to 1e-8 m.
CONVERGED_DECREMENT = 1e-10
MAX_NEWTON_STEPS = 20
# A full Gauss-Newton step this small (within 0.03 sigma) is taken even if the cost does not drop:
# there the cost's change is rounding and curvature, the decrement decides.
SMALL_DECREMENT = 1e-3
# The rounding floor: a decrement that stays within a factor 2 for FLOOR_STEPS steps, below
# FLOOR_DECREMENT (steps of 1e-3 sigma), is as far as float64 resolves the optimum.  Measured: GNU
# Gama's zoltan network (cost 3e4, sigma0 20) sits at 1.43e-7 for ten steps with the cost unchanged to
# 1e-15 of itself; coordinates agree with Gama to 6.5 um there.
FLOOR_DECREMENT = 1e-6
FLOOR_STEPS = 3


def solve_built(built: BuiltGraph, method: Method = "batch") -> Solution:
    """Solve, then check convergence (:func:`converge`): a result that is not the optimum is an
    error (:class:`GraphError`), never returned."""
    start = time.perf_counter()
    isam = None
    if method == "batch":
        optimizer = gtsam.LevenbergMarquardtOptimizer(built.graph, built.initial, lm_params())
        try:
            values = optimizer.optimize()
            iterations = optimizer.iterations()
        except RuntimeError as exc:  # LM's Cholesky refuses an ill-conditioned system: QR from the start
            logger.info("LM failed (%s); Gauss-Newton (QR) from the initial values", str(exc).strip().splitlines()[0])
            values, iterations = built.initial, 0
    elif method == "isam2":
        isam = gtsam.ISAM2(isam2_params())
        iterations = 0
        try:
            for factor_ids, new_names in _isam2_updates(built):
                new_factors = gtsam.NonlinearFactorGraph()
                for i in factor_ids:
                    new_factors.add(built.graph.at(i))
                isam.update(new_factors, _new_values_from_estimate(built, isam, new_names, first=iterations == 0))
                iterations += 1
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 update {iterations} failed: {str(exc).strip().splitlines()[0]}") from None
        values = isam.calculateEstimate()
    else:
        raise GraphError(f"unknown method {method!r}: use batch or isam2")
    _check_finite(built, values, method)
    values, steps = converge(built.graph, values, method, built)
    _check_finite(built, values, method)
    return Solution(built, method, values, time.perf_counter() - start, iterations, isam=isam, newton_steps=steps)


def _isam2_updates(built: BuiltGraph) -> list[tuple[list[int], list[str]]]:
    """The log's updates; a free network's (datum points) in one: before its datum factor arrives
    every update is singular, and iSAM2's QR then places the unknowns arbitrarily (measured on Gama's
    fixed-constrained: a local minimum 1.7 km away, cost 17.30 against 17.15)."""
    if not built.datum_defect:
        return built.updates
    names = [name for _, new_names in built.updates for name in new_names]
    return [(list(range(built.graph.size())), names)]


def newton_decrement(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> tuple[float, gtsam.VectorValues]:
    """λ² = δᵀNδ of the Gauss-Newton step δ at ``values`` (multifrontal QR: no normal equations,
    so an ill-conditioned network that Cholesky refuses is still solved), and δ."""
    linear = graph.linearize(values)
    try:
        tree = linear.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(linear), gtsam.EliminateQR)
        delta = tree.optimize()
    except RuntimeError as exc:
        raise GraphError(f"the linearised network cannot be solved ({str(exc).strip().splitlines()[0]})") from None
    return max(-float(delta.dot(linear.gradientAtZero())), 0.0), delta


def converge(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, method: str = "batch", built: BuiltGraph | None = None
) -> tuple[gtsam.Values, int]:
    """Gauss-Newton (QR) steps from ``values`` until the decrement is below CONVERGED_DECREMENT
    (a step that raises the cost is halved); if that stalls, Powell's dogleg from the best point,
    then the check again.  Raises GraphError when nothing converges: a non-answer is never returned
    (LM stopping at 0 iterations on a Gama network wrote its initial values as the result)."""
    steps = 0
    cost = graph.error(values)
    history: list[float] = []
    for _ in range(MAX_NEWTON_STEPS):
        decrement, delta = newton_decrement(graph, values)
        if not math.isfinite(decrement):
            break
        history.append(decrement)
        if decrement <= CONVERGED_DECREMENT or _at_rounding_floor(history):
            return values, steps
        moved = _step(graph, values, cost, delta, decrement)
        if moved is None:
            break
        values, cost = moved
        steps += 1
    values, cost = _dogleg(graph, values, cost)
    decrement, _ = newton_decrement(graph, values)
    if decrement <= CONVERGED_DECREMENT:
        return values, steps
    if built is not None:  # a network with a null direction never converges: say which unknowns
        from cpsgraph.estimation.quality import rank_check

        rank_check(built, values)
    raise NotConvergedError(
        f"{method} solve did not converge: the Gauss-Newton step left is {math.sqrt(decrement):.3g} standard "
        f"deviations after {steps} step(s) and dogleg (converged below {math.sqrt(CONVERGED_DECREMENT):.0e}); "
        "nothing written. Check the log for gross errors (--snoop screens them) or a poor initial geometry",
        values,
    )


class NotConvergedError(GraphError):
    """A solve that did not reach the optimum; ``values`` is where it stopped, for screening only
    (data snooping ranks its hypotheses there and adapts until a solve converges), never a result."""

    def __init__(self, message: str, values: gtsam.Values) -> None:
        super().__init__(message)
        self.values = values


def _at_rounding_floor(history: list[float]) -> bool:
    last = history[-FLOOR_STEPS:]
    return len(last) == FLOOR_STEPS and max(last) < FLOOR_DECREMENT and max(last) <= 2.0 * min(last)


def _step(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, cost: float, delta: gtsam.VectorValues, decrement: float
) -> tuple[gtsam.Values, float] | None:
    """The Gauss-Newton step, halved until the cost drops (at most 12 halvings); None if it never does."""
    scale = 1.0
    for _ in range(12):
        trial = values.retract(delta if scale == 1.0 else delta.scale(scale))
        trial_cost = graph.error(trial)
        if math.isfinite(trial_cost) and (trial_cost < cost or (scale == 1.0 and decrement < SMALL_DECREMENT)):
            return trial, trial_cost
        scale *= 0.5
    return None


def _dogleg(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, cost: float) -> tuple[gtsam.Values, float]:
    params = gtsam.DoglegParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(200)
    try:
        found = gtsam.DoglegOptimizer(graph, values, params).optimize()
    except RuntimeError:
        return values, cost
    found_cost = graph.error(found)
    return (found, found_cost) if math.isfinite(found_cost) and found_cost <= cost else (values, cost)


def _check_finite(built: BuiltGraph, values: gtsam.Values, method: str) -> None:
    """A solve that overflowed (e.g. a control coordinate of 1e308) is reported here, naming the log's
    largest coordinate, rather than later as an unwritable output file."""
    # Every Pose3 and Point3 at once (two C++ calls: 0.6 ms instead of 10 ms for 4000 variables at
    # 1000 cycles); only a non-finite one sends us to the per-variable loop that names it.
    if (
        np.isfinite(gtsam.utilities.extractPose3(values)).all()
        and np.isfinite(gtsam.utilities.extractPoint3(values)).all()
    ):
        return
    for name, key in built.keys.items():
        xyz = values.atPose3(key).translation() if built.is_station(name) else values.atPoint3(key)
        if not np.all(np.isfinite(xyz)):
            largest = max((abs(float(v)) for c in built.log.control.values() for v in c.xyz_m), default=0.0)
            raise GraphError(
                f"{method} solve gave a non-finite position for {name}: the log's coordinates are beyond what "
                f"a float solve can hold (largest control coordinate {largest:g} m)"
            )


def _new_values_from_estimate(built: BuiltGraph, isam: gtsam.ISAM2, new_names: list[str], first: bool) -> gtsam.Values:
    """Start new variables from the sequential procedure re-run on iSAM2's current estimate of
    the variables they hang on (docs/design-notes.md, iSAM2: not from a stale batch guess); per-key estimates keep
    each update O(1) instead of O(n)."""
    new_values = gtsam.Values()
    if first:
        for name in new_names:
            key = built.keys[name]
            new_values.insert(
                key, built.initial.atPose3(key) if built.is_station(name) else built.initial.atPoint3(key)
            )
        return new_values
    log = built.log
    offsets, azimuth = built.offsets, built.level_azimuth
    located: dict[str, tuple[np.ndarray, float]] = {}
    points: dict[str, np.ndarray] = {}

    def point_estimate(name: str) -> np.ndarray | None:
        key = built.keys[name]
        if name not in points and isam.valueExists(key):
            points[name] = np.asarray(isam.calculateEstimatePoint3(key), float)
        return points.get(name)

    for name in new_names:
        key = built.keys[name]
        if name in built.prisms:
            target, height = built.prisms[name]
            p = point_estimate(target)
            new_values.insert(
                key,
                (p if p is not None else built.initial.atPoint3(key) - [0, 0, height]) + np.array([0.0, 0.0, height]),
            )
        elif built.is_station(name):
            shots = built.shots_of_station[name]
            for i in shots:
                point_estimate(log.shot_target[i])
            mark = log.station_point.get(name)
            if mark is not None:
                point_estimate(mark)
            found = try_locate_station(log, name, shots, offsets, points, None, azimuth)
            xyz, yaw = found if found is not None else built.guess.station_xyz_yaw[name]
            located[name] = (np.asarray(xyz, float), float(yaw))
            new_values.insert(key, station_initial_pose(log, built.model, name, xyz, yaw))
        else:
            p = _point_from_located(built, isam, name, located, offsets)
            if p is None and name in log.station_point.values():
                p = next(
                    (
                        located[s][0] - [0, 0, log.instrument_height_m(s)]
                        for s, m in log.station_point.items()
                        if m == name and s in located
                    ),
                    None,
                )
            points[name] = p if p is not None else np.asarray(built.initial.atPoint3(key), float)
            new_values.insert(key, points[name])
    return new_values


def _point_from_located(
    built: BuiltGraph, isam: gtsam.ISAM2, name: str, located: dict[str, tuple[np.ndarray, float]], offsets: np.ndarray
) -> np.ndarray | None:
    log = built.log
    for i in built.shots_of_target.get(name, []):
        if not kinds.is_measured(offsets[i, 0]):  # partial shot
            continue
        station = log.shot_station[i]
        if station in located:
            t, yaw = located[station]
        elif isam.valueExists(built.keys[station]):
            T = isam.calculateEstimatePose3(built.keys[station])
            t, yaw = T.translation(), T.rotation().yaw()
        else:
            continue
        return locate_point(t, yaw, offsets[i]) - np.array([0.0, 0.0, log.shot_target_height_m[i]])
    return None


def solve(
    log: CampaignLog, method: Method = "batch", model: Model = "fast", extra_factors: list[ExtraFactor] | None = None
) -> Solution:
    """Build the graph of a log and solve it; ``model='reference'`` uses the Python CustomFactor.

    ``extra_factors`` (e.g. ICP relative poses between body poses) need the reference model: the
    fast model's variables are level poses, not body poses."""
    if extra_factors and uses_level_poses(log, model):
        raise GraphError("extra factors on body poses need model='reference' (or an instrument-frame log)")
    built = build_graph(log, model, extra_factors=extra_factors)
    solution = solve_built(built, method)
    logger.info("%s solve (%s model): %d shots, %.3f s", method, model, log.n_shots, solution.runtime_s)
    return solution
