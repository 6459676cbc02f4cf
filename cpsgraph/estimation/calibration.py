"""Calibration states: a prism constant and a constant inclinometer offset, estimated with the stops.

Both are systematic errors a white-noise shot model cannot represent (see the simulated world's error
sources): a wrong prism constant adds ``k`` to every range; an inclinometer that reads ``(roll +
d_roll, pitch + d_pitch)`` makes the instrument level each shot with the wrong tilt, turning the
level-frame sight vector ``v`` into ``Ry(d_pitch) Rx(d_roll) v`` (the first-order rotation of the
levelling ``Ypr(0, pitch, roll)`` by the reading error).  One vector ``c = (k_m, d_roll_rad,
d_pitch_rad)`` per campaign joins every shot factor:

    h(T_level, p, c) = shot_from_offset(Ry(c2) Rx(c1) T_level^-1 p) + (c0, 0, 0)

The graph is ``build_graph``'s fast model (level poses held level, control priors, setups, prisms at
target heights) with these shot factors over the components each shot measured, and horizontal
distances joined by the prism constant (``gtsam.CustomFactor``, Jacobians by central differences: a
few hundred shots, so speed is not the point here) and a weak prior on ``c`` (``prior_sigmas``) so
that an unobservable direction stays finite instead of singular: its marginal then comes back at
the prior sigma, which is how the study reports what the network cannot see.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.estimation.build import BuiltGraph
from cpsgraph.estimation.solve import lm_params, solve
from cpsgraph.geometry import FloatArray, shot_from_offset, wrap_angle

CALIBRATION_KEY = gtsam.symbol("c", 0)
DEFAULT_PRIOR_SIGMAS = (0.05, 1e-3, 1e-3)  # 5 cm, 206" per axis: far wider than any plausible value
_STEP = (1e-6, 1e-7, 1e-7)  # central-difference steps: m for positions/range, rad for angles


def predict_calibrated(T_level: gtsam.Pose3, p_world: FloatArray, c: FloatArray) -> FloatArray:
    """(range, azimuth, elevation) the instrument reports for a target, given the calibration c."""
    v = T_level.transformTo(np.asarray(p_world, float))
    R = gtsam.Rot3.Ypr(0.0, float(c[2]), float(c[1])).matrix()
    shot = shot_from_offset(R @ v)
    shot[0] += c[0]
    return shot


def _error(measured: FloatArray, T: gtsam.Pose3, p: FloatArray, c: FloatArray) -> FloatArray:
    e = predict_calibrated(T, p, c) - measured
    e[1] = wrap_angle(e[1])
    return e


def predict_calibrated_hdist(T_level: gtsam.Pose3, p_world: FloatArray, c: FloatArray) -> float:
    """The horizontal distance the instrument reports: reduced from its slope distance, so the prism
    constant enters as ``k cos(el) = k hd / r``; the inclinometer offset only turns the reduction's
    elevation (second order in the offset: not modelled)."""
    d = np.asarray(p_world, float) - T_level.translation()
    hd = float(np.hypot(d[0], d[1]))
    return hd + float(c[0]) * hd / float(np.linalg.norm(d))


def _hdist_error(measured: FloatArray, T: gtsam.Pose3, p: FloatArray, c: FloatArray) -> FloatArray:
    return np.array([predict_calibrated_hdist(T, p, c) - float(measured[0])])


ErrorFunction = Callable[[FloatArray, gtsam.Pose3, FloatArray, FloatArray], FloatArray]


def _callback(
    error_fn: ErrorFunction,
    measured: FloatArray,
    rows: tuple[int, ...],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> FloatArray:
    keys = this.keys()
    T, p, c = values.atPose3(keys[0]), values.atPoint3(keys[1]), values.atVector(keys[2])
    index = list(rows)

    def err(T: gtsam.Pose3, p: FloatArray, c: FloatArray) -> FloatArray:
        return error_fn(measured, T, p, c)[index]

    error = err(T, p, c)
    if H is not None:
        m = len(index)
        H_pose = np.empty((m, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = _STEP[1] if i < 3 else _STEP[0]
            H_pose[:, i] = (err(T.retract(d), p, c) - err(T.retract(-d), p, c)) / (2 * d[i])
        H_point, H_c = np.empty((m, 3)), np.empty((m, 3))
        for i in range(3):
            d = np.zeros(3)
            d[i] = _STEP[0]
            H_point[:, i] = (err(T, p + d, c) - err(T, p - d, c)) / (2 * d[i])
            d = np.zeros(3)
            d[i] = _STEP[i]
            H_c[:, i] = (err(T, p, c + d) - err(T, p, c - d)) / (2 * d[i])
        H[0], H[1], H[2] = np.ascontiguousarray(H_pose), np.ascontiguousarray(H_point), np.ascontiguousarray(H_c)
    return error


def calibrated_shot_factor(
    level_key: int, target_key: int, measured_rae: FloatArray, sigmas_rae: FloatArray
) -> gtsam.CustomFactor:
    """The measured components of a polar shot (NaN: not measured) joined by the calibration."""
    measured = np.array(measured_rae, dtype=float)
    rows = tuple(int(j) for j in np.flatnonzero(kinds.measured(measured)))
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas_rae, float)[list(rows)])
    callback = partial(_callback, _error, np.nan_to_num(measured), rows)
    return gtsam.CustomFactor(noise, [level_key, target_key, CALIBRATION_KEY], callback)


def calibrated_hdist_factor(level_key: int, target_key: int, hdist_m: float, sigma_m: float) -> gtsam.CustomFactor:
    """A horizontal distance joined by the calibration's prism constant."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))
    callback = partial(_callback, _hdist_error, np.array([float(hdist_m)]), (0,))
    return gtsam.CustomFactor(noise, [level_key, target_key, CALIBRATION_KEY], callback)


@dataclass
class CalibratedSolution:
    values: gtsam.Values
    marginals: gtsam.Marginals
    keys: dict[str, int]

    @property
    def calibration(self) -> FloatArray:
        """(prism constant m, inclinometer roll offset rad, pitch offset rad)."""
        return np.asarray(self.values.atVector(CALIBRATION_KEY), float)

    @property
    def calibration_covariance(self) -> FloatArray:
        return np.asarray(self.marginals.marginalCovariance(CALIBRATION_KEY))

    def position(self, name: str) -> FloatArray:
        """A stop's position (the interface the studies use for plain solutions too)."""
        return self.station_position(name)

    def covariance(self, name: str) -> FloatArray:
        """4x4 with the stop's world position covariance in the top-left 3x3 (yaw not reported: zeros)."""
        C = np.zeros((4, 4))
        C[:3, :3] = self.station_position_covariance(name)
        return C

    def station_position(self, name: str) -> FloatArray:
        return self.values.atPose3(self.keys[name]).translation()

    def station_position_covariance(self, name: str) -> FloatArray:
        """3x3 world covariance of a stop's position (the level pose's translation tangent, rotated)."""
        key = self.keys[name]
        R = self.values.atPose3(key).rotation().matrix()
        C = np.asarray(self.marginals.marginalCovariance(key))[3:6, 3:6]
        return R @ C @ R.T


def solve_with_calibration(
    log: CampaignLog, prior_sigmas: tuple[float, float, float] = DEFAULT_PRIOR_SIGMAS
) -> CalibratedSolution:
    """Batch LM over the stops, the points and the calibration vector, started from the plain solution.

    The graph is ``build_graph``'s fast model (level poses, control, setups over marks, prisms at
    target heights) with every shot's factors replaced by calibrated ones over the kinds it measured:
    nothing of the log is left out.  Levelled logs only: the inclinometer offset is an error of the
    levelling, which an instrument-frame log does not do."""
    if log.shot_frame != "levelled":
        raise GraphError(
            f"{log.source}: calibration states need levelled shots (shot_frame {log.shot_frame!r}): "
            "the inclinometer offset is an error of the levelling"
        )
    start = solve(log, "batch")
    built = start.built
    graph = gtsam.NonlinearFactorGraph()
    for f in range(built.graph.size()):
        graph.add(built.graph.at(f))
    for i in range(log.n_shots):
        for f, factor in _calibrated_factors(built, i).items():
            graph.replace(f, factor)
    initial = gtsam.Values(start.values)
    initial.insert(CALIBRATION_KEY, np.zeros(3))
    graph.add(
        gtsam.PriorFactorVector(CALIBRATION_KEY, np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(np.array(prior_sigmas)))
    )
    values = gtsam.LevenbergMarquardtOptimizer(graph, initial, lm_params()).optimize()
    return CalibratedSolution(values, gtsam.Marginals(graph, values), dict(built.keys))


# The part kinds the calibration acts on, with their calibrated factor: a horizontal distance carries
# the prism constant and the EDM scale as a range does.
CALIBRATED_PARTS: dict[str, Callable[[int, int, float, float], gtsam.NonlinearFactor]] = {
    "hdistance": calibrated_hdist_factor,
}


def _calibrated_factors(built: BuiltGraph, shot: int) -> dict[int, gtsam.NonlinearFactor]:
    """Shot ``shot``'s factors (index in ``built.graph`` -> replacement) with the calibration joined:
    its polar shot's factor (on the prism variable when it has a target height) and its horizontal
    distance (the shot's own slot when it measured nothing else)."""
    log = built.log
    station, end = built.keys[log.shot_station[shot]], built.keys[built.shot_end[shot]]
    out: dict[int, gtsam.NonlinearFactor] = {}
    rae = np.asarray(log.shots_rae[shot], float)
    if kinds.measured(rae).any():
        out[built.shot_factor_index[shot]] = calibrated_shot_factor(station, end, rae, log.shot_sigmas_rae[shot])
    for (i, k), f in built.part_factor_index.items():
        entry = kinds.KINDS[k]
        if i == shot and entry.name in CALIBRATED_PARTS:  # another part kind keeps its own factor
            value, sigma = log.shot_parts[entry.name][shot]
            out[f] = CALIBRATED_PARTS[entry.name](station, end, float(value), float(sigma))
    return out
