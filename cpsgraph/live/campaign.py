"""The live campaign: iSAM2 one update per shot, every shot tested against the prediction first.

State is exactly the batch graph of the shots absorbed so far (levelled log, fast model: level poses
``Rz(yaw)``, C++ ``BearingRangeFactor3D`` shots, control priors, level pins) plus, while a parent stop
is being measured, one odometry factor from the previous stop.  That factor is the motion model of
the prediction only: it lets the first shots from a new stop be tested (the stop is not determined
by one shot) and it is removed from iSAM2 when the stop is released, so the estimate is then the
batch solution of the log (``cpsgraph solve`` reads the same shots).

The test (before the shot is absorbed): innovation ``v = z - h(x)`` (azimuth wrapped), covariance
``S = H P Hᵀ + R`` with ``P`` iSAM2's joint marginal of (stop, target) mapped to world (x, y, z, yaw,
target xyz), ``T = vᵀ S⁻¹ v`` against χ²(3) at ``alpha``.  A shot to a point never seen before has no
prediction (zero redundancy at the shot): it enters untested, verdict ``untestable``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from pydantic import Field
from scipy.stats import chi2

from cpsgraph.campaign import kinds
from cpsgraph.campaign.crs import GridReduction, reduce_shots_to_grid
from cpsgraph.campaign.log import ControlEntry
from cpsgraph.config import StrictModel
from cpsgraph.errors import GraphError
from cpsgraph.estimation import factors
from cpsgraph.estimation.build import point_key, station_key
from cpsgraph.estimation.initialise import locate_point, resect
from cpsgraph.estimation.solve import isam2_params
from cpsgraph.geometry import (
    FloatArray,
    offset_from_shot,
    predict_shot,
    rot_z,
    shot_jacobians,
    world_from_level,
    wrap_angle,
)
from cpsgraph.sensors.attitude import AttitudeSensorConfig
from cpsgraph.sensors.odometry import OdometryConfig
from cpsgraph.sensors.total_station import TotalStationConfig


class OdometryPredictionConfig(StrictModel):
    """The wheel odometry's uncertainty as the prediction assumes it (per metre driven).

    The wheels over-count the distance by ``slip_bias`` (the odometry sensor's documented mean slip,
    cpsgraph/sensors/odometry.py ``OdometryConfig.slip_bias``): the prediction divides the increments by
    1 + slip_bias, and ``along_fraction`` is the remaining random slip (``OdometryConfig.slip_sigma``).
    Before, the bias was carried as noise (0.03 ≈ sqrt(0.02² + 0.02²)): a mean error taken for a random one.
    Heading error 0.002 rad/m; the height change is not measured by planar odometry: it is predicted
    from the mean pitch of the two stops, with ``z_fraction`` of the distance for the terrain between."""

    slip_bias: float = Field(
        OdometryConfig().slip_bias, ge=0.0, lt=0.5, description="mean fractional over-count of the wheels"
    )
    along_fraction: float = Field(OdometryConfig().slip_sigma, gt=0.0)
    across_fraction: float = Field(0.01, gt=0.0)
    z_fraction: float = Field(0.05, gt=0.0)
    yaw_rad_per_m: float = Field(0.002, gt=0.0)
    floor_m: float = Field(0.02, gt=0.0, description="added in quadrature (a stop of a few cm)")


class ShotSigmaConfig(StrictModel):
    """The random sources the crew adds to the datasheet sigmas of every shot (first order; the
    systematic ones never enter the shot sigmas).  Pointing: a linear error c at the prism turns the
    line of sight by c / r (azimuth c / (r cos el)); shots levelled with the measured tilt: its noise
    d turns it by d in elevation and d tan(el) in azimuth (d: ``attitude.sigma_tilt_rad``)."""

    pointing_sigma_at_target_m: float = Field(0.0, ge=0.0, description="1-sigma of pointing at the prism")
    tilt_levelled: bool = Field(False, description="every shot levelled with the measured tilt (adds its noise)")


class LiveConfig(StrictModel):
    alpha: float = Field(0.01, gt=0.0, lt=0.5, description="significance level of the innovation test")
    max_reshoots: int = Field(2, ge=0, description="re-measurements of a failing shot before it is given up")
    reshoot: bool = Field(True, description="False: every shot enters as measured (flagged if it fails)")
    # A direction blunder on a new stop's first shot hides in the odometry's ~0.02 rad yaw: measured
    # (experiments/live_blunders.py) 3 % of 0.01 rad blunders flagged at that shot without the check.
    check_first_shot: bool = Field(
        True, description="measure a new stop's first shot to a located point twice (with reshoot on)"
    )
    total_station: TotalStationConfig = Field(default_factory=TotalStationConfig)
    attitude: AttitudeSensorConfig = Field(default_factory=AttitudeSensorConfig)
    odometry: OdometryPredictionConfig = Field(default_factory=OdometryPredictionConfig)
    shot_sigmas: ShotSigmaConfig = Field(default_factory=ShotSigmaConfig)


@dataclass
class Innovation:
    """A shot's innovation test against the prediction (before it is absorbed)."""

    testable: bool
    statistic: float = math.nan
    dof: int = 3
    p_value: float = math.nan
    passed: bool = True
    w: tuple[float, float, float] = (math.nan, math.nan, math.nan)  # per component v_i / sqrt(S_ii)
    predicted_rae: FloatArray | None = None
    sigma_predicted_rae: FloatArray | None = None

    def as_dict(self) -> dict:
        return {
            "testable": self.testable,
            "statistic": _finite(self.statistic),
            "dof": self.dof,
            "p_value": _finite(self.p_value),
            "passed": self.passed,
            "w": [_finite(x) for x in self.w],
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass
class ShotRecord:
    station: str
    target: str
    measured_rae: FloatArray
    sigmas_rae: FloatArray
    innovation: Innovation
    flagged: bool = False  # entered although it failed (confirmed by a re-measurement, or re-shooting off)
    factor_index: int = -1  # its factor in iSAM2 (-1: not absorbed yet)
    tied: bool = False  # its target was located before it


@dataclass
class StopVerdict:
    """The running global test after a parent stop was released."""

    station: str
    n_shots: int
    chi2: float
    dof: int
    passed: bool | None  # None: no redundancy yet
    flagged_shots: list[int] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "station": self.station,
            "n_shots": self.n_shots,
            "chi2": self.chi2,
            "dof": self.dof,
            "global_test_passed": self.passed,
            "flagged_shots": self.flagged_shots,
        }


def live_isam2_params() -> gtsam.ISAM2Params:
    """The project's iSAM2 settings with relinearisation at 1e-4 instead of 0.01: one update per shot
    leaves no batch Gauss-Newton polish at the end, and at 0.01 the live estimate of a 100-stop
    campaign sat 0.094 mm from the batch solve (1e-3: 0.025 mm, 1e-4: 0.00025 mm), at the same
    latency (p50 0.64 ms, p99 9.2 ms in all three; benchmarks/bench_live.py's campaign)."""
    params = isam2_params()
    params.setRelinearizeThreshold(1e-4)
    return params


class LiveCampaign:
    """A CPS campaign estimated as it is measured (usable without the CLI).

    >>> live = LiveCampaign(control)                    # control: name -> ControlEntry (the first stop at least)
    >>> live.add_attitude("P0000", roll, pitch)          # the parent stopped (attitude reading)
    >>> test = live.test_shot("P0000", "child1_0000", z)  # the innovation test, nothing absorbed
    >>> live.add_shot("P0000", "child1_0000", z)         # tested, then absorbed by one iSAM2 update
    >>> live.estimate("P0000")                            # (xyz, yaw), 4x4 world covariance
    """

    def __init__(
        self,
        control: dict[str, ControlEntry],
        config: LiveConfig | None = None,
        grid: GridReduction | None = None,
    ) -> None:
        """``grid``: the CRS's reduction (``cpsgraph.campaign.crs.reduce_to_crs`` of the campaign, ``control``
        already reduced by it): every shot and odometry leg given as measured (on the ground) is reduced
        to the grid as it arrives, as ``cpsgraph solve`` reduces the log, so the estimate is the CRS's."""
        if not control:
            raise GraphError("live campaign: no control (the first parent stop at least)")
        self.config = config or LiveConfig()
        self.grid = grid
        self.control = dict(control)
        self.isam = gtsam.ISAM2(live_isam2_params())
        self.keys: dict[str, int] = {}
        self.stations: list[str] = []
        self.points: list[str] = []
        self.tilt: dict[str, tuple[float, float]] = {}
        self.tilt_sigma: dict[str, tuple[float, float]] = {}
        self.shots: list[ShotRecord] = []
        self.odometry: list[tuple[str, str, float, float, float]] = []
        self._values: gtsam.Values | None = gtsam.Values()  # the whole estimate, computed when asked (O(n))
        self._pending_odometry: dict[str, tuple[str, FloatArray, FloatArray]] = {}  # new stop -> (from, delta, sig)
        self._odometry_factor: dict[str, int] = {}  # stop -> iSAM2 factor index of its temporary odometry factor
        self._buffered: dict[str, list[tuple[str, FloatArray, FloatArray]]] = {}  # stop placed by resection later
        self._verdicts: list[StopVerdict] = []
        self._tied: dict[str, int] = {}  # stop -> its shots to points located before them
        self._n_factors = 0
        self._n_flagged = 0
        self._n_unknowns = 0  # of the stops and points in iSAM2 (the global test's dof)
        self._chi2_critical = float(chi2.ppf(1.0 - self.config.alpha, 3))

    # ------------------------------------------------------------------ inputs

    def add_attitude(self, station: str, roll_rad: float, pitch_rad: float, sigma_rad: float | None = None) -> None:
        """The attitude reading of a parent stop (before its first shot)."""
        if station in self.tilt:
            raise GraphError(f"stop {station}: attitude already given")
        if station in self.points:
            raise GraphError(f"stop {station}: the name is a shot target")
        sigma = self.config.attitude.sigma_tilt_rad if sigma_rad is None else float(sigma_rad)
        self.tilt[station] = (float(roll_rad), float(pitch_rad))
        self.tilt_sigma[station] = (sigma, sigma)

    def add_odometry(
        self, from_station: str, to_station: str, forward_m: float, left_m: float, dyaw_rad: float
    ) -> None:
        """The wheel odometry of the parent's move (planar, in the start stop's heading frame): the
        prediction of the new stop until its shots determine it."""
        if from_station not in self.keys:
            raise GraphError(f"odometry from {from_station}: that stop is not located yet")
        if to_station in self.keys:
            raise GraphError(f"odometry to {to_station}: that stop is already located")
        self.odometry.append((from_station, to_station, float(forward_m), float(left_m), float(dyaw_rad)))
        if self.grid is not None:  # horizontal: times the scale factor (reduce_log_to_grid)
            forward_m, left_m = forward_m * self.grid.scale_factor, left_m * self.grid.scale_factor
        pitch = 0.5 * (self.tilt.get(from_station, (0, 0))[1] + self.tilt.get(to_station, (0, 0))[1])
        o = self.config.odometry
        forward_m, left_m = forward_m / (1.0 + o.slip_bias), left_m / (1.0 + o.slip_bias)
        distance = math.hypot(forward_m, left_m)
        delta = np.array([forward_m * math.cos(pitch), left_m, -distance * math.sin(pitch), dyaw_rad])
        sig = np.array(
            [
                math.hypot(o.along_fraction * distance, o.floor_m),
                math.hypot(o.across_fraction * distance, o.floor_m),
                math.hypot(o.z_fraction * distance, o.floor_m),
                max(o.yaw_rad_per_m * distance, 1e-4),
            ]
        )
        self._pending_odometry[to_station] = (from_station, delta, sig)

    def test_shot(
        self, station: str, target: str, measured_rae: FloatArray, sigmas_rae: FloatArray | None = None
    ) -> Innovation:
        """The innovation test of a shot against the current prediction; nothing is absorbed."""
        z = np.asarray(measured_rae, float)
        sig = self._sigmas(z, sigmas_rae)
        self._ensure_station(station)
        if station not in self.keys or target not in self.keys:
            return Innovation(testable=False)
        return self._innovation(station, target, *self._to_grid(z, sig))

    def add_shot(
        self,
        station: str,
        target: str,
        measured_rae: FloatArray,
        sigmas_rae: FloatArray | None = None,
        flagged: bool = False,
        innovation: Innovation | None = None,
    ) -> ShotRecord:
        """Absorb a shot (one iSAM2 update); ``innovation`` is the test already made (else it is made)."""
        z = np.asarray(measured_rae, float).copy()
        z[1] = wrap_angle(z[1])
        sig = self._sigmas(z, sigmas_rae)
        self._check_shot(station, target, z)
        self._ensure_station(station)
        test = innovation if innovation is not None else self.test_shot(station, target, z, sig)
        record = ShotRecord(station, target, z, sig, test, flagged)
        self._n_flagged += int(flagged)
        z_grid, sig_grid = self._to_grid(z, sig)  # the record keeps the shot as measured
        if station not in self.keys:  # no odometry: wait for two shots to resect the stop
            self._buffered.setdefault(station, []).append((target, z_grid, sig_grid))
            self.shots.append(record)
            self._try_resection(station)
            return record
        if target in self.keys:
            self._tied[station] = self._tied.get(station, 0) + 1
            record.tied = True
        record.factor_index = self._absorb(station, target, z_grid, sig_grid)
        self.shots.append(record)
        return record

    def remove_shot(self, record: ShotRecord) -> None:
        """Take an absorbed shot back out of iSAM2 (a shot to a located point only: the stop's first
        shot when a later one implicates it)."""
        index = next((i for i in range(len(self.shots) - 1, -1, -1) if self.shots[i] is record), None)
        if not record.tied or record.factor_index < 0 or index is None:
            raise GraphError(
                f"shot {record.station} -> {record.target}: only an absorbed shot to a located point can be removed"
            )
        self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), remove=[record.factor_index])
        self._tied[record.station] -= 1
        del self.shots[index]
        self._n_flagged -= int(record.flagged)

    def tied_shots(self, station: str) -> int:
        """Shots of the stop to points located before them."""
        return self._tied.get(station, 0)

    def release_stop(self, station: str) -> StopVerdict:
        """The stop is done (the robots may move): its odometry factor leaves iSAM2, the running
        global test is computed."""
        if station in self._buffered:
            raise GraphError(f"stop {station}: fewer than two shots to located points (not located)")
        index = self._odometry_factor.pop(station, None)
        if index is not None and self._tied.get(station, 0) >= 2:
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), remove=[index])
        elif index is not None:
            # still needed: fewer than two shots tie the stop to located points (the log alone leaves it
            # undetermined: cpsgraph solve will say so)
            self._odometry_factor[station] = index
        verdict = self._global_test(station)
        self._verdicts.append(verdict)
        return verdict

    def finish(self) -> None:
        """The campaign ended: one iSAM2 update that relinearises every variable and back-substitutes
        the whole tree (O(n), once).  The per-shot updates check relinearisation only near the top of
        the Bayes tree, which leaves old stops' linearisation points behind: measured against the
        batch solve of the journal, 0.036 mm at 1000 stops before and 0.0001 mm after (0.66 mm at
        5000 stops before)."""
        params = gtsam.ISAM2UpdateParams()
        params.force_relinearize = True
        params.forceFullSolve = True
        try:
            self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 update failed: {str(exc).strip().splitlines()[0]}") from None
        self._values = None

    # ------------------------------------------------------------------ outputs

    @property
    def estimate_values(self) -> gtsam.Values:
        """The whole current estimate (every stop and point: O(n), for snapshots and the global test)."""
        if self._values is None:
            self._values = self.isam.calculateEstimate()
        return self._values

    def _pose(self, key: int) -> gtsam.Pose3:
        """One stop's current estimate: iSAM2's linearisation point plus its delta (no O(n) estimate)."""
        return self.isam.calculateEstimatePose3(key)

    def _point(self, key: int) -> FloatArray:
        return np.asarray(self.isam.calculateEstimatePoint3(key), float)

    def estimate(self, name: str) -> tuple[FloatArray, float | None, FloatArray]:
        """(xyz (3,), yaw or None for a point, covariance: 4x4 world (x, y, z, yaw) for a stop, 3x3 for a point)."""
        if name not in self.keys:
            raise GraphError(f"unknown stop or point {name!r} (not located yet)")
        key = self.keys[name]
        S = np.asarray(self.isam.marginalCovariance(key))
        if name in self.tilt:
            T = self._pose(key)
            A = _level_tangent_to_world(T)
            return T.translation().copy(), float(T.rotation().yaw()), A @ S @ A.T
        return np.asarray(self._point(key), float).copy(), None, S

    def last_verdict(self) -> StopVerdict | None:
        """The running global test of the last released stop (None before the first release)."""
        return self._verdicts[-1] if self._verdicts else None

    @property
    def n_flagged(self) -> int:
        """Shots that entered although their innovation test failed."""
        return self._n_flagged

    def verdicts(self) -> dict:
        """QC so far: per stop the running global test; per shot the innovation test and flags."""
        return {
            "alpha": self.config.alpha,
            "stops": [v.as_dict() for v in self._verdicts],
            "shots": [
                {"station": s.station, "target": s.target, "flagged": s.flagged, **s.innovation.as_dict()}
                for s in self.shots
            ],
        }

    # ------------------------------------------------------------------ internals

    def _sigmas(self, z: FloatArray, sigmas_rae: FloatArray | None) -> FloatArray:
        if sigmas_rae is not None:
            return np.asarray(sigmas_rae, float)
        return shot_sigmas(self.config, z)

    def _to_grid(self, z: FloatArray, sig: FloatArray) -> tuple[FloatArray, FloatArray]:
        """A shot as measured, reduced to the grid by the function that reduces a log for ``solve``."""
        if self.grid is None:
            return z, sig
        rae, sigmas = reduce_shots_to_grid(z, sig, self.grid)
        return rae[0], sigmas[0]

    def _check_shot(self, station: str, target: str, z: FloatArray) -> None:
        if station not in self.tilt:
            raise GraphError(f"shot from {station} to {target}: no attitude reading for {station} (add_attitude first)")
        if target in self.tilt:
            raise GraphError(f"shot from {station} to {target}: the target is a parent stop")
        if not (kinds.measured(z).all() and self.config.total_station.in_range(z[0])):
            raise GraphError(
                f"shot from {station} to {target}: range {z[0]!r} m outside the instrument's range or not finite"
            )

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, remove: list[int] | None = None) -> None:
        try:
            if remove:
                self.isam.update(graph, values, remove)
            else:
                self.isam.update(graph, values)
        except RuntimeError as exc:
            raise GraphError(f"iSAM2 update failed: {str(exc).strip().splitlines()[0]}") from None
        self._n_factors += graph.size()
        self._values = None

    def _add_factor(self, graph: gtsam.NonlinearFactorGraph, factor: gtsam.NonlinearFactor) -> int:
        graph.add(factor)
        return self._n_factors + graph.size() - 1

    def _ensure_station(self, station: str) -> None:
        """Bring a stop into iSAM2: from control (the first) or from its pending odometry."""
        if station in self.keys or station not in self.tilt:
            return
        control = self.control.get(station)
        if control is not None and control.yaw_rad is not None:
            self._insert_station(station, control.xyz_m, control.yaw_rad)
            return
        pending = self._pending_odometry.pop(station, None)
        if pending is None:
            return
        origin, delta, sig = pending
        T0 = self._pose(self.keys[origin])
        yaw0 = float(T0.rotation().yaw())
        xyz = T0.translation() + world_from_level(yaw0, delta[:3])
        graph = self._insert_station(station, xyz, yaw0 + delta[3], apply=False)
        relative = gtsam.Pose3(gtsam.Rot3.Yaw(delta[3]), delta[:3])
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, sig[3], sig[0], sig[1], sig[2]]))
        index = self._add_factor(
            graph, gtsam.BetweenFactorPose3(self.keys[origin], self.keys[station], relative, noise)
        )
        self._odometry_factor[station] = index
        values = gtsam.Values()
        values.insert(self.keys[station], gtsam.Pose3(gtsam.Rot3.Yaw(yaw0 + delta[3]), xyz))
        self._update(graph, values)

    def _insert_station(
        self, station: str, xyz: FloatArray, yaw: float, apply: bool = True
    ) -> gtsam.NonlinearFactorGraph:
        key = station_key(len(self.stations))
        self.keys[station] = key
        self.stations.append(station)
        self._n_unknowns += _unknowns(self.control.get(station), stop=True)
        graph = gtsam.NonlinearFactorGraph()
        control = self.control.get(station)
        if control is not None and control.yaw_rad is not None:
            self._add_factor(graph, factors.level_yaw_prior_factor(key, control.yaw_rad, control.sigma_yaw_rad))
        else:
            self._add_factor(graph, factors.level_pin_factor(key))
        if control is not None:
            self._add_factor(graph, factors.position_prior_factor(key, control.xyz_m, control.sigma_xyz_m))
        if apply:
            values = gtsam.Values()
            values.insert(key, gtsam.Pose3(gtsam.Rot3.Yaw(yaw), np.asarray(xyz, float)))
            self._update(graph, values)
        return graph

    def _absorb(self, station: str, target: str, z: FloatArray, sig: FloatArray) -> int:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if target not in self.keys:
            T = self._pose(self.keys[station])
            key = point_key(len(self.points))
            self.keys[target] = key
            self.points.append(target)
            self._n_unknowns += _unknowns(self.control.get(target), stop=False)
            control = self.control.get(target)
            xyz = locate_point(T.translation(), float(T.rotation().yaw()), offset_from_shot(z))
            values.insert(key, np.asarray(xyz, float))
            if control is not None:
                self._add_factor(graph, factors.point_prior_factor(key, control.xyz_m, control.sigma_xyz_m))
        index = self._add_factor(graph, factors.level_shot_factor(self.keys[station], self.keys[target], z, sig))
        self._update(graph, values)
        if self.placed_by_odometry(station) or self._tied.get(station, 0) == 2:
            self._relinearise(self.keys[station])
        return index

    def _relinearise(self, key: int) -> None:
        """Gauss-Newton to convergence after a shot that moved a stop far from its linearisation point.

        The odometry prediction is decimetres and 0.02 rad off; one iSAM2 update is one Gauss-Newton
        step from it, and r·δ² (13 m · 0.02²) leaves ~5 mm that the next shot's innovation then shows
        against a 0.3 mm cross-range sigma (measured: mean χ² 7.7 instead of 3 on the second shot of
        a stop).  Empty updates relinearise and step again (at most 5; usually 2)."""
        for _ in range(5):
            before = self._pose(key)
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values())
            after = self._pose(key)
            if np.linalg.norm(after.translation() - before.translation()) < 1e-7:
                return

    def _try_resection(self, station: str) -> None:
        """A stop without odometry is placed by resection once two of its shots reach located points."""
        buffered = self._buffered[station]
        known = [(t, z, s) for t, z, s in buffered if t in self.keys]
        if len(known) < 2:
            return
        points = np.array([self._point(self.keys[t]) for t, _, _ in known])
        xyz, yaw = resect(points, np.array([offset_from_shot(z) for _, z, _ in known]))
        self._insert_station(station, xyz, yaw)
        del self._buffered[station]
        for target, z, sig in buffered:
            self._absorb(station, target, z, sig)

    def _innovation(self, station: str, target: str, z: FloatArray, sig: FloatArray) -> Innovation:
        ks, kt = self.keys[station], self.keys[target]
        T = self._pose(ks)
        p = np.asarray(self._point(kt), float)
        t, yaw = T.translation(), float(T.rotation().yaw())
        h = predict_shot(t, yaw, p)
        v = z - h
        v[1] = wrap_angle(v[1])
        joint = self.isam.jointMarginalCovariance(gtsam.KeyVector([ks, kt]))
        P = np.block([[joint.at(ks, ks), joint.at(ks, kt)], [joint.at(kt, ks), joint.at(kt, kt)]])
        A = np.zeros((7, 9))
        A[0:4, 0:6] = _level_tangent_to_world(T)
        A[4:7, 6:9] = np.eye(3)
        H_position, H_yaw, H_point = shot_jacobians(t, p)
        H = np.hstack([H_position, H_yaw, H_point])
        S = H @ (A @ P @ A.T) @ H.T + np.diag(sig**2)
        statistic = float(v @ np.linalg.solve(S, v))
        if self.placed_by_odometry(station):
            statistic = self._iterated_statistic(station, target, z, sig)
        w = v / np.sqrt(np.diag(S))
        return Innovation(
            testable=True,
            statistic=statistic,
            p_value=float(chi2.sf(statistic, 3)),
            passed=bool(statistic <= self._chi2_critical),
            w=(float(w[0]), float(w[1]), float(w[2])),
            predicted_rae=h,
            sigma_predicted_rae=np.sqrt(np.diag(S)),
        )

    def _iterated_statistic(self, station: str, target: str, z: FloatArray, sig: FloatArray) -> float:
        """The shot's χ² increment, iterated: 2 × (least-squares error with the shot − without it) over the
        stop's own factors (its odometry, pin and absorbed shots to located points), the previous stop and
        the targets held by a Gaussian prior (iSAM2's joint marginal), Levenberg-Marquardt to convergence.

        The linear vᵀS⁻¹v is wrong here: the odometry leaves the stop's heading 0.02 rad loose, and the
        first shot makes the stop's posterior a banana about its target (13 m × 0.02² ≈ 5 mm of sag
        against a 0.3 mm cross-range sigma).  Measured (200 clean ``default`` campaigns, the stop's
        second shot): linear, mean 2.84 but 1.43 % above the 1 % critical value (KS p 2e-12)."""
        odometry = self.isam.getFactorsUnsafe().at(self._odometry_factor[station])
        ks = self.keys[station]
        previous = next(k for k in odometry.keys() if k != ks)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(odometry)
        graph.add(factors.level_pin_factor(ks))
        held = [previous]
        for record in reversed(self.shots):  # the stop's shots are the last ones (not O(campaign) per shot)
            if record.station != station:
                break
            if record.tied and record.factor_index >= 0:
                graph.add(self.isam.getFactorsUnsafe().at(record.factor_index))
                held.append(self.keys[record.target])
        kt = self.keys[target]
        if kt not in held:
            held.append(kt)
        values = gtsam.Values()
        values.insert(ks, self._pose(ks))
        values.insert(previous, self._pose(previous))
        for k in held[1:]:
            values.insert(k, self._point(k))
        graph.push_back(_joint_prior(self.isam.jointMarginalCovariance(gtsam.KeyVector(held)), held, values))
        without = _minimum(graph, values)
        graph.add(factors.level_shot_factor(ks, kt, z, sig))
        return 2.0 * (_minimum(graph, values) - without)

    def shots_agree(self, station: str, shots: list[tuple[str, FloatArray, FloatArray]]) -> Innovation:
        """Do shots (target, z, sigmas) of one stop, none absorbed, agree with each other and with their
        targets' current estimates, the stop free (its odometry and every other prediction of it left
        out)?  Least squares over the stop (x, y, z, yaw) and the targets (priors: iSAM2's joint
        marginal), T = Σ whitened squared residuals against χ²(3k − 4).  It tells a stop's two shots that
        agree (a prediction that was off: the odometry) from two that do not (one is a blunder)."""
        from scipy.optimize import least_squares

        names = [t for t, _, _ in shots]
        if len(shots) < 2 or len(set(names)) < len(names) or not all(n in self.keys for n in (station, *names)):
            return Innovation(testable=False)
        keys = [self.keys[t] for t in names]
        L = _marginal_cholesky(self.isam.jointMarginalCovariance(gtsam.KeyVector(keys)), keys)
        p_hat = np.concatenate([self._point(k) for k in keys])
        T = self._pose(self.keys[station])
        u0 = np.concatenate([T.translation(), [float(T.rotation().yaw())], p_hat])
        reduced = [self._to_grid(np.asarray(zk, float), np.asarray(sk, float)) for _, zk, sk in shots]
        z, sig = [zk for zk, _ in reduced], [sk for _, sk in reduced]

        residual, jacobian = agreement_residuals(z, sig, L, p_hat)
        fit = least_squares(residual, u0, jac=jacobian, method="lm", xtol=1e-12, ftol=1e-12)
        statistic = float(np.sum(fit.fun**2))
        dof = 3 * len(shots) - 4
        return Innovation(
            testable=True,
            statistic=statistic,
            dof=dof,
            p_value=float(chi2.sf(statistic, dof)),
            passed=bool(statistic <= chi2.ppf(1.0 - self.config.alpha, dof)),
        )

    def predicted_shot(self, station: str, target: str) -> FloatArray | None:
        """The shot (r, az, el) the current estimate predicts (for aiming), None if either is unknown."""
        self._ensure_station(station)
        if station not in self.keys or target not in self.keys:
            return None
        T = self._pose(self.keys[station])
        r, az, el = predict_shot(T.translation(), float(T.rotation().yaw()), self._point(self.keys[target]))
        if self.grid is not None:  # the instrument measures on the ground: the grid's reduction undone
            k = self.grid.scale_factor
            r, el = math.hypot(r * math.cos(el) / k, r * math.sin(el)), math.atan2(k * math.sin(el), math.cos(el))
        return np.array([r, az, el])

    def placed_by_odometry(self, station: str) -> bool:
        """The stop's estimate still leans on its odometry (fewer than two shots to located points)."""
        return station in self._odometry_factor and self._tied.get(station, 0) < 2

    def position(self, name: str) -> FloatArray:
        """The current xyz of a located stop or point (one key: no O(n) estimate)."""
        if name not in self.keys:
            raise GraphError(f"unknown stop or point {name!r} (not located yet)")
        if name in self.tilt:
            return np.asarray(self._pose(self.keys[name]).translation(), float)
        return self._point(self.keys[name])

    def station_pose(self, station: str) -> tuple[FloatArray, float] | None:
        """Estimated (xyz, yaw) of a stop (odometry-predicted while new), None if not placed."""
        self._ensure_station(station)
        if station not in self.keys:
            return None
        T = self._pose(self.keys[station])
        return T.translation().copy(), float(T.rotation().yaw())

    def _global_test(self, station: str) -> StopVerdict:
        """Ω = Σ whitened squared residuals of the shots (2 × GTSAM's error of the graph without the
        odometry factors still in: pins and fixed control contribute ~0), dof = 3 × shots − unknowns
        (4 per stop, 3 per point, control held)."""
        graph = self.isam.getFactorsUnsafe()
        values = self.estimate_values
        omega = 2.0 * graph.error(values)  # O(n) in C++: once per stop, not per shot
        # an odometry factor still in (the stop being measured) is the prediction, no shot: its error
        # left in made a heading 3.4 sigma off fail the test (measured: Ω 17.3 instead of 2.8, dof 2)
        omega -= sum(2.0 * graph.at(i).error(values) for i in self._odometry_factor.values())
        dof = 3 * len(self.shots) - self._n_unknowns
        here = []  # the stop's shots are the last ones (one stop at a time)
        for i in range(len(self.shots) - 1, -1, -1):
            if self.shots[i].station != station:
                break
            here.append(i)
        flagged = [i for i in reversed(here) if self.shots[i].flagged]
        passed = None if dof <= 0 else bool(omega <= chi2.ppf(1.0 - self.config.alpha, dof))
        n_here = len(here)
        return StopVerdict(station, n_here, float(omega), int(dof), passed, flagged)


def agreement_residuals(
    z: list[FloatArray], sig: list[FloatArray], L: FloatArray, p_hat: FloatArray
) -> tuple[Callable[[FloatArray], FloatArray], Callable[[FloatArray], FloatArray]]:
    """``shots_agree``'s least-squares problem over u = (stop x, y, z, yaw, target 1 xyz, ...): the
    residual (shots whitened by their sigmas, the targets by the Cholesky factor L of their prior
    covariance about ``p_hat``) and its analytic Jacobian (tests/test_live.py checks it against
    central differences)."""
    n = len(z)

    def residual(u: FloatArray) -> FloatArray:
        out = []
        for k in range(n):
            v = z[k] - predict_shot(u[0:3], u[3], u[4 + 3 * k : 7 + 3 * k])
            v[1] = wrap_angle(v[1])
            out.append(v / sig[k])
        out.append(np.linalg.solve(L, u[4:] - p_hat))
        return np.concatenate(out)

    def jacobian(u: FloatArray) -> FloatArray:
        J = np.zeros((3 * n + len(p_hat), len(u)))
        for k in range(n):
            H_position, H_yaw, H_point = shot_jacobians(u[0:3], u[4 + 3 * k : 7 + 3 * k])
            rows = slice(3 * k, 3 * k + 3)
            J[rows, 0:3] = -H_position / sig[k][:, None]
            J[rows, 3:4] = -H_yaw / sig[k][:, None]
            J[rows, 4 + 3 * k : 7 + 3 * k] = -H_point / sig[k][:, None]
        J[3 * n :, 4:] = np.linalg.inv(L)
        return J

    return residual, jacobian


def _marginal_cholesky(joint: gtsam.JointMarginal, keys: list[int]) -> FloatArray:
    """The lower Cholesky factor L of the joint marginal P of ``keys`` (LLᵀ = P + (1e-7)² I, P symmetrised)."""
    P = np.block([[joint.at(a, b) for b in keys] for a in keys])
    P = 0.5 * (P + P.T)
    # held control (sigma 0) and the level pins (1e-9 rad) make the marginal near-singular: 1e-7 m (rad)
    # keeps them whitened, held.  Not inv(P) then Cholesky: with variances from 1e-18 to 1e-2 that lost
    # positive definiteness (measured: benchmarks/bench_live.py's campaign)
    return np.linalg.cholesky(P + (1e-7) ** 2 * np.eye(len(P)))


def _joint_prior(joint: gtsam.JointMarginal, keys: list[int], values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """A Gaussian prior N(values, joint marginal) on ``keys`` (each in its tangent at ``values``), as
    LinearContainerFactors: the whitening R = L⁻¹ of the marginal's Cholesky factor (δᵀP⁻¹δ = |Rδ|²),
    one block row each."""
    L = _marginal_cholesky(joint, keys)
    # |R δ|² = δᵀ P⁻¹ δ, R lower: block row i has keys 0..i (numpy: scipy's solve_triangular took 6 ms here)
    R = np.tril(np.linalg.inv(L))
    sizes = [joint.at(k, k).shape[0] for k in keys]
    edges = np.concatenate([[0], np.cumsum(sizes)])
    out = gtsam.NonlinearFactorGraph()
    for i in range(len(keys)):
        rows = slice(edges[i], edges[i + 1])
        blocks = []
        for j in range(i + 1):
            blocks += [keys[j], R[rows, edges[j] : edges[j + 1]]]
        unit = gtsam.noiseModel.Unit.Create(sizes[i])
        factor = gtsam.JacobianFactor(*blocks, np.zeros(sizes[i]), unit)
        out.add(gtsam.LinearContainerFactor(factor, values))
    return out


def _minimum(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """The least-squares error of ``graph`` at its minimum (Levenberg-Marquardt from ``values``)."""
    params = gtsam.LevenbergMarquardtParams()
    # the statistic to ~1e-7 of itself.  At 1e-10, 10 km from the origin (bench_live's 1000 stops) the
    # coordinates' float noise kept LM from meeting it: 100 iterations (its cap), 2.7 ms per call
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-9)
    params.setMaxIterations(30)
    return float(graph.error(gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()))


def _unknowns(control: ControlEntry | None, stop: bool) -> int:
    """Unknowns a stop (4: x, y, z, yaw) or a point (3) adds; held control coordinates add none."""
    if control is None:
        return 4 if stop else 3
    free = int(np.sum(control.sigma_xyz_m > 0))
    if stop:
        free += int((control.sigma_yaw_rad or 0) > 0 or control.yaw_rad is None)
    return free


def shot_sigmas(config: LiveConfig, z: FloatArray) -> FloatArray:
    """(sigma_range_m, sigma_azimuth_rad, sigma_elevation_rad) of a measured shot z = (r, az, el): the
    datasheet's, with the random sources of ``config.shot_sigmas`` added in quadrature."""
    datasheet = config.total_station.sigmas(np.array([z[0]]))[0]
    extra = config.shot_sigmas
    if extra.pointing_sigma_at_target_m <= 0 and not extra.tilt_levelled:
        return datasheet
    r, el = np.array([z[0]], float), np.array([z[2]], float)
    var = np.zeros((1, 3))
    c = extra.pointing_sigma_at_target_m
    if c > 0:
        var[:, 1] += (c / (r * np.cos(el))) ** 2
        var[:, 2] += (c / r) ** 2
    if extra.tilt_levelled:
        d = config.attitude.sigma_tilt_rad
        var[:, 2] += d**2
        var[:, 1] += d**2 * np.tan(el) ** 2
    return np.sqrt(datasheet**2 + var[0])


def _level_tangent_to_world(T: gtsam.Pose3) -> FloatArray:
    """4x6 map from a level Pose3's tangent [omega; v] to world (x, y, z, yaw)."""
    A = np.zeros((4, 6))
    A[0:3, 3:6] = rot_z(float(T.rotation().yaw()))
    A[3, 2] = 1.0
    return A
