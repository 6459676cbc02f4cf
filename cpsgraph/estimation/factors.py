"""GTSAM factors for CPS observations.

Two equivalent models of a total-station shot (see geometry.py for the convention):

* the *reference* model, ``shot_factor``: a ``gtsam.CustomFactor`` on the full body ``Pose3`` of the
  stop and the target ``Point3``; it depends on the stop's position and yaw only, with analytic
  Jacobians (checked numerically in tests/test_factors.py);
* the *fast* model, ``level_shot_factor``: GTSAM's C++ ``BearingRangeFactor3D`` on a *level* pose
  ``Rz(yaw)`` of the stop, with the (azimuth, elevation) covariance mapped into the tangent basis of
  the measured ``Unit3`` (a shot near a tie of that basis takes the reference factor, ``BASIS_TIE_GAP``;
  elsewhere the two differ by the basis turning between measured and predicted bearing: 2e-5 in sigma0
  on Gama's 3-D networks, measured).  Because tilt-compensated shots carry no roll/pitch information and the
  attitude sensor nothing else, the (x, y, z, yaw) problem separates from the tilt; solving it on the
  level pose (held level by a tight ``AttitudeFactorPose3``) gives the same optimum and marginals.
  It avoids the ~20 us + 0.11 us x |Values| per call that a Python factor costs inside GTSAM
  (borglab/gtsam#875).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import gtsam
import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.errors import GraphError
from cpsgraph.geometry import (
    FloatArray,
    predict_shot,
    shot_from_offset,
    shot_jacobians,
    wrap_angle,
    yaw_jacobian_wrt_omega,
    yaw_of,
)

# A coordinate the control says is fixed gets this sigma rather than a hard constraint:
# Marginals returns zeros for Constrained priors and Cholesky fails for sigmas far below the
# problem's scale (docs/design-notes.md, "Fixed coordinates").  Tested against the analytic recursion at 1e-4.
FIXED_SIGMA_M = 1e-6
FIXED_SIGMA_RAD = 1e-7
# Holds the fast model's level pose level; its effect on the (x, y, z, yaw) marginal is of order
# (LEVEL_PIN_SIGMA_RAD / sigma_angle)^2 ~ 1e-5.
LEVEL_PIN_SIGMA_RAD = 1e-7

UNIT_Z = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))
# GTSAM's C++ bearing factors give the error in the tangent basis of the *predicted* Unit3
# (ExpressionFactor: -Local(predicted, measured)); a Unit3's basis starts from the axis of its smallest
# |component|, and the noise here is mapped into the *measured* bearing's basis.  Where the two smallest
# components nearly tie, predicted and measured pick different axes, the bases differ by ~90 deg and the
# azimuth and elevation sigmas swap (measured: Gama's tst-tetrahedron-2, the direction 2 -> 1 at 200 gon
# and zenith 100 gon, 5.1 cc / 7.3 cc swapped: sigma0 0.105 % off gama-local, 0.39 mm).  A shot whose
# measured bearing is within this gap of a tie takes the reference CustomFactor instead; the bases then
# agree while its angular residual stays below half the gap (1e-3 rad = 206", a gross error beyond).
BASIS_TIE_GAP = 2e-3


def gaussian_noise(covariance: FloatArray) -> gtsam.noiseModel.Gaussian:
    """A full Gaussian noise model.  ``smart=False``: GTSAM's default "smart" constructor tests the
    off-diagonal against an absolute 1e-9 and silently drops it, which for angle covariances
    (5 arcsec: 6e-10 rad^2) throws away every correlation (measured: 19 % error in a bearing cost)."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance, float), False)


def shot_error_and_jacobians(
    T_world_station: gtsam.Pose3, p_world_target: FloatArray, measured_rae: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Error h(T, p) - z (azimuth wrapped) with Jacobians wrt the Pose3 tangent (3x6) and point (3x3)."""
    R = T_world_station.rotation().matrix()
    t = T_world_station.translation()
    yaw = yaw_of(R)
    predicted = predict_shot(t, yaw, p_world_target)
    error = predicted - np.asarray(measured_rae, float)
    error[1] = wrap_angle(error[1])
    H_position, H_yaw, H_point = shot_jacobians(t, p_world_target)
    H_pose = np.empty((3, 6))
    H_pose[:, 0:3] = H_yaw @ yaw_jacobian_wrt_omega(R)
    H_pose[:, 3:6] = H_position @ R  # translation tangent is body-frame: dt_world = R dv
    return error, H_pose, H_point


def _pose_point_callback(
    error_and_jacobians: Callable[[gtsam.Pose3, FloatArray, Any], tuple[FloatArray, FloatArray, FloatArray]],
    measured: Any,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> FloatArray:
    """A CustomFactor on (Pose3, Point3): ``error_and_jacobians(pose, point, measured)``."""
    keys = this.keys()
    error, H_pose, H_point = error_and_jacobians(values.atPose3(keys[0]), values.atPoint3(keys[1]), measured)
    if H is not None:
        # Must be fresh 2-D arrays of exact shape (docs/design-notes.md: anything else segfaults later).
        H[0] = np.ascontiguousarray(H_pose)
        H[1] = np.ascontiguousarray(H_point)
    return error


def shot_noise(sigmas_rae: FloatArray) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas_rae, float))


def shot_factor(
    station_key: int, target_key: int, measured_rae: FloatArray, sigmas_rae: FloatArray
) -> gtsam.CustomFactor:
    """Reference model: CustomFactor on (body Pose3, Point3)."""
    measured = np.array(measured_rae, dtype=float)
    callback = partial(_pose_point_callback, shot_error_and_jacobians, measured)
    return gtsam.CustomFactor(shot_noise(sigmas_rae), [station_key, target_key], callback)


def bearing_unit(azimuth_rad: float, elevation_rad: float) -> FloatArray:
    ce = np.cos(elevation_rad)
    return np.array([ce * np.cos(azimuth_rad), ce * np.sin(azimuth_rad), np.sin(elevation_rad)])


def near_basis_tie(bearings: FloatArray) -> np.ndarray:
    """Per unit bearing (rows of N x 3): its two smallest |components| within ``BASIS_TIE_GAP``."""
    s = np.sort(np.abs(np.atleast_2d(np.asarray(bearings, float))), axis=1)
    return s[:, 1] - s[:, 0] < BASIS_TIE_GAP


def level_shot_noise(measured_rae: FloatArray, sigmas_rae: FloatArray) -> tuple[gtsam.Unit3, gtsam.noiseModel.Base]:
    """Measured Unit3 and the (bearing tangent, range) noise equivalent to sigmas on (r, az, el)."""
    _, az, el = measured_rae
    u = gtsam.Unit3(bearing_unit(az, el))
    basis = u.basis()  # 3x2 tangent basis at the measured bearing
    d_bearing_d_az = np.cos(el) * np.array([-np.sin(az), np.cos(az), 0.0])
    d_bearing_d_el = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    M = basis.T @ np.column_stack([d_bearing_d_az, d_bearing_d_el])
    covariance = np.zeros((3, 3))
    covariance[0:2, 0:2] = M @ np.diag([sigmas_rae[1] ** 2, sigmas_rae[2] ** 2]) @ M.T
    covariance[2, 2] = sigmas_rae[0] ** 2
    return u, gaussian_noise(covariance)


def level_shot_factors(
    level_keys: list[int], target_keys: list[int], measured_rae: FloatArray, sigmas_rae: FloatArray
) -> list[gtsam.NonlinearFactor]:
    """Vectorised :func:`level_shot_factor` for many shots (same noise mapping, numpy in bulk)."""
    z = np.asarray(measured_rae, float)
    sig = np.asarray(sigmas_rae, float)
    az, el = z[:, 1], z[:, 2]
    ce, se, ca, sa = np.cos(el), np.sin(el), np.cos(az), np.sin(az)
    bearings = np.column_stack([ce * ca, ce * sa, se])
    D = np.empty((len(z), 3, 2))  # d bearing / d (az, el)
    D[:, :, 0] = np.column_stack([-ce * sa, ce * ca, np.zeros_like(az)])
    D[:, :, 1] = np.column_stack([-se * ca, -se * sa, ce])
    units = [gtsam.Unit3(b) for b in bearings]
    bases = np.array([u.basis() for u in units])  # (N, 3, 2), GTSAM's own tangent basis
    M = np.einsum("nki,nkj->nij", bases, D)  # basis^T D: (N, 2, 2)
    covariance = np.zeros((len(z), 3, 3))
    covariance[:, 0:2, 0:2] = np.einsum("nij,nj,nkj->nik", M, sig[:, 1:3] ** 2, M)
    covariance[:, 2, 2] = sig[:, 0] ** 2
    Covariance = gaussian_noise
    out: list[gtsam.NonlinearFactor] = [
        gtsam.BearingRangeFactor3D(a, b, u, r, Covariance(C))
        for a, b, u, r, C in zip(level_keys, target_keys, units, z[:, 0].tolist(), covariance, strict=True)
    ]
    for n in np.flatnonzero(near_basis_tie(bearings)):  # BASIS_TIE_GAP: rare (none in the simulator's logs)
        out[n] = reference_shot_factor(level_keys[n], target_keys[n], z[n], sig[n], frame="instrument")
    return out


def body_shot_error_and_jacobians(
    T_world_body: gtsam.Pose3, p_world_target: FloatArray, measured_rae: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Instrument frame: error of a shot measured in the body frame of ``T`` (azimuth CCW from body x
    in the body xy-plane, elevation up from it), with Jacobians wrt the Pose3 tangent and the point."""
    R = T_world_body.rotation().matrix()
    v_body = R.T @ (np.asarray(p_world_target, float) - T_world_body.translation())
    error = shot_from_offset(v_body) - np.asarray(measured_rae, float)
    error[1] = wrap_angle(error[1])
    _, _, H_v = shot_jacobians(np.zeros(3), v_body)  # d(r, az, el) / d v_body
    H_pose = np.empty((3, 6))
    H_pose[:, 0:3] = H_v @ skew(v_body)  # v_body(R Exp(w)) = v_body - w x v_body
    H_pose[:, 3:6] = -H_v  # translation tangent is body-frame
    return error, H_pose, H_v @ R.T


def skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


ERROR_FUNCTIONS = {"levelled": shot_error_and_jacobians, "instrument": body_shot_error_and_jacobians}


def _partial_shot_callback(
    measured_rae: FloatArray,
    rows: FloatArray,
    frame: str,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> FloatArray:
    keys = this.keys()
    z = np.nan_to_num(measured_rae)
    error, H_pose, H_point = ERROR_FUNCTIONS[frame](values.atPose3(keys[0]), values.atPoint3(keys[1]), z)
    if H is not None:
        H[0] = np.ascontiguousarray(H_pose[rows])
        H[1] = np.ascontiguousarray(H_point[rows])
    return error[rows]


def reference_shot_factor(
    station_key: int, target_key: int, measured_rae: FloatArray, sigmas_rae: FloatArray, frame: str = "levelled"
) -> gtsam.CustomFactor:
    """Reference model for any shot: CustomFactor on (body Pose3, Point3) over the measured
    components (NaN = not measured), levelled or instrument frame."""
    measured = np.array(measured_rae, dtype=float)
    rows = np.flatnonzero(kinds.measured(measured))
    if frame == "levelled" and len(rows) == 3:
        return shot_factor(station_key, target_key, measured, sigmas_rae)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas_rae, float)[rows])
    return gtsam.CustomFactor(noise, [station_key, target_key], partial(_partial_shot_callback, measured, rows, frame))


def fast_partial_shot_factor(
    pose_key: int, target_key: int, measured_rae: FloatArray, sigmas_rae: FloatArray
) -> gtsam.NonlinearFactor:
    """A shot measured in the frame of the pose ``pose_key`` (level pose, or body pose in the
    instrument frame) with some components missing: range only -> C++ RangeFactor3D, azimuth and
    elevation -> C++ BearingFactor3D (noise mapped into the Unit3 tangent); single angles or
    range with one angle have no C++ factor and use the reference CustomFactor in the pose's frame."""
    z = np.asarray(measured_rae, float)
    sig = np.asarray(sigmas_rae, float)
    have = kinds.measured(z)
    if have.all():
        return level_shot_factor(pose_key, target_key, z, sig)
    if have[0] and not have[1] and not have[2]:
        return gtsam.RangeFactor3D(
            pose_key, target_key, float(z[0]), gtsam.noiseModel.Isotropic.Sigma(1, float(sig[0]))
        )
    if have[1] and have[2] and not have[0] and not near_basis_tie(bearing_unit(z[1], z[2]))[0]:
        u, noise = level_shot_noise(np.array([1.0, z[1], z[2]]), np.array([1.0, sig[1], sig[2]]))
        cov = np.asarray(noise.covariance())[0:2, 0:2]
        return gtsam.BearingFactor3D(pose_key, target_key, u, gaussian_noise(cov))
    return reference_shot_factor(pose_key, target_key, z, sig, frame="instrument")


def setup_tie_factor(station_key: int, point_key: int, instrument_height_m: float) -> gtsam.CustomFactor:
    """A stop set up over a point: its position is the point plus the instrument height (world z),
    held to FIXED_SIGMA_M (a tie, not an observation: 3 equations for the 3 coordinates it adds)."""
    offset = np.array([0.0, 0.0, float(instrument_height_m)])

    def tie(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> FloatArray:
        T = values.atPose3(this.keys()[0])
        if H is not None:
            H_pose = np.zeros((3, 6))
            H_pose[:, 3:6] = T.rotation().matrix()
            H[0] = H_pose
            H[1] = -np.eye(3)
        return T.translation() - np.asarray(values.atPoint3(this.keys()[1]), float) - offset

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, FIXED_SIGMA_M), [station_key, point_key], tie)


def prism_tie_factor(point_key: int, prism_key: int, target_height_m: float) -> gtsam.BetweenFactorPoint3:
    """A prism at a target height above its point (world z), tied to FIXED_SIGMA_M (C++)."""
    return gtsam.BetweenFactorPoint3(
        point_key,
        prism_key,
        np.array([0.0, 0.0, float(target_height_m)]),
        gtsam.noiseModel.Isotropic.Sigma(3, FIXED_SIGMA_M),
    )


def level_shot_factor(
    level_key: int, target_key: int, measured_rae: FloatArray, sigmas_rae: FloatArray
) -> gtsam.NonlinearFactor:
    """Fast model: C++ BearingRangeFactor3D on the level pose Rz(yaw) of the stop (the reference
    CustomFactor near a tie of the Unit3 basis, ``BASIS_TIE_GAP``)."""
    if near_basis_tie(bearing_unit(measured_rae[1], measured_rae[2]))[0]:
        return reference_shot_factor(level_key, target_key, measured_rae, sigmas_rae, frame="instrument")
    u, noise = level_shot_noise(measured_rae, sigmas_rae)
    return gtsam.BearingRangeFactor3D(level_key, target_key, u, float(measured_rae[0]), noise)


def level_pin_factor(level_key: int) -> gtsam.AttitudeFactorPose3:
    """Holds a level pose level (gravity along its z axis)."""
    return gtsam.AttitudeFactorPose3(
        level_key, UNIT_Z, gtsam.noiseModel.Isotropic.Sigma(2, LEVEL_PIN_SIGMA_RAD), UNIT_Z
    )


def attitude_factor(
    station_key: int, roll_rad: float, pitch_rad: float, sigma_tilt_rad: float
) -> gtsam.AttitudeFactorPose3:
    """The 2-axis attitude sensor on the full body pose: the measured 'up' in the body frame."""
    R_tilt = gtsam.Rot3.Ypr(0.0, pitch_rad, roll_rad).matrix()
    up_body = R_tilt.T @ np.array([0.0, 0.0, 1.0])
    return gtsam.AttitudeFactorPose3(
        station_key,
        UNIT_Z,
        gtsam.noiseModel.Isotropic.Sigma(2, max(sigma_tilt_rad, FIXED_SIGMA_RAD)),
        gtsam.Unit3(up_body),
    )


def _yaw_callback(
    measured_yaw_rad: float, this: gtsam.CustomFactor, values: gtsam.Values, H: list | None
) -> FloatArray:
    R = values.atPose3(this.keys()[0]).rotation().matrix()
    if H is not None:
        H_pose = np.zeros((1, 6))
        H_pose[0, 0:3] = yaw_jacobian_wrt_omega(R)[0]
        H[0] = H_pose
    return np.array([wrap_angle(yaw_of(R) - measured_yaw_rad)])


def yaw_prior_factor(station_key: int, yaw_rad: float, sigma_yaw_rad: float) -> gtsam.CustomFactor:
    """Prior on the yaw of a body Pose3 (reference model; only control stops use it)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, max(sigma_yaw_rad, FIXED_SIGMA_RAD))
    return gtsam.CustomFactor(noise, [station_key], partial(_yaw_callback, float(yaw_rad)))


def level_yaw_prior_factor(level_key: int, yaw_rad: float, sigma_yaw_rad: float) -> gtsam.PoseRotationPrior3D:
    """Prior on the yaw of a level pose that also holds it level (replaces its level pin)."""
    sigmas = np.array([LEVEL_PIN_SIGMA_RAD, LEVEL_PIN_SIGMA_RAD, max(sigma_yaw_rad, FIXED_SIGMA_RAD)])
    return gtsam.PoseRotationPrior3D(level_key, gtsam.Rot3.Yaw(yaw_rad), gtsam.noiseModel.Diagonal.Sigmas(sigmas))


def position_prior_factor(
    station_key: int, xyz_m: FloatArray, sigmas_xyz_m: FloatArray
) -> gtsam.PoseTranslationPrior3D:
    """Prior on a pose's world-frame translation."""
    sig = np.maximum(np.asarray(sigmas_xyz_m, float), FIXED_SIGMA_M)
    return gtsam.PoseTranslationPrior3D(station_key, np.asarray(xyz_m, float), gtsam.noiseModel.Diagonal.Sigmas(sig))


def point_prior_factor(point_key: int, xyz_m: FloatArray, sigmas_xyz_m: FloatArray) -> gtsam.PriorFactorPoint3:
    sig = np.maximum(np.asarray(sigmas_xyz_m, float), FIXED_SIGMA_M)
    return gtsam.PriorFactorPoint3(point_key, np.asarray(xyz_m, float), gtsam.noiseModel.Diagonal.Sigmas(sig))


# -- horizontal distance (a part of the shot, e.g. gama-local's <distance>) ----------------------


def hdist_error_and_jacobians(
    T_world_station: gtsam.Pose3, p_world_target: FloatArray, measured_hdist_m: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Error h - z of a horizontal distance: the length of the world-horizontal part of the offset
    station -> target (it depends on neither the orientation nor the heights, so levelled and
    instrument-frame logs alike), with Jacobians wrt the Pose3 tangent (1x6) and the point (1x3)."""
    t = T_world_station.translation()
    d = np.asarray(p_world_target, float) - t
    horizontal = float(np.hypot(d[0], d[1]))
    if horizontal < 1e-9:
        raise GraphError("horizontal distance between coincident points: no direction to linearise along")
    H_point = np.array([[d[0] / horizontal, d[1] / horizontal, 0.0]])
    H_pose = np.zeros((1, 6))
    H_pose[:, 3:6] = -H_point @ T_world_station.rotation().matrix()  # translation tangent is body-frame
    return np.array([horizontal - float(measured_hdist_m)]), H_pose, H_point


def part_factor(
    error_and_jacobians: Callable[[gtsam.Pose3, FloatArray, float], tuple[FloatArray, FloatArray, FloatArray]],
    station_key: int,
    target_key: int,
    value: float,
    sigma: float,
    noise: gtsam.noiseModel.Base | None = None,
) -> gtsam.CustomFactor:
    """A one-row CustomFactor on (stop Pose3, point) of a shot's part kind measured ``value`` with
    ``sigma``: its scalar model ``error_and_jacobians(pose, point, value)``; ``noise`` overrides the
    isotropic ``sigma`` (robust)."""
    noise = noise or gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    callback = partial(_pose_point_callback, error_and_jacobians, float(value))
    return gtsam.CustomFactor(noise, [station_key, target_key], callback)


def hdist_factor(
    station_key: int, target_key: int, hdist_m: float, sigma_m: float, noise: gtsam.noiseModel.Base | None = None
) -> gtsam.CustomFactor:
    """A horizontal distance from a stop (Pose3: level or body pose) to a point (or its prism: the
    target height does not change it); ``noise`` overrides the isotropic ``sigma_m`` (robust)."""
    return part_factor(hdist_error_and_jacobians, station_key, target_key, hdist_m, sigma_m, noise)


def hdist_errors_and_jacobians(R: FloatArray, t: FloatArray, p: FloatArray, z: FloatArray) -> tuple[FloatArray, ...]:
    """Errors (n,) and Jacobians (n, 6), (n, 3) of n horizontal distances at once
    (:func:`hdist_error_and_jacobians` over stacked poses: rotations (n, 3, 3), translations (n, 3))."""
    d = p - t
    horizontal = np.hypot(d[:, 0], d[:, 1])
    if (horizontal < 1e-9).any():
        raise GraphError("horizontal distance between coincident points: no direction to linearise along")
    H_point = np.column_stack([d[:, 0] / horizontal, d[:, 1] / horizontal, np.zeros(len(d))])
    H_pose = np.zeros((len(d), 6))
    H_pose[:, 3:6] = -np.einsum("nj,njk->nk", H_point, R)
    return horizontal - z, H_pose, H_point


def void_factor(station_key: int, target_key: int) -> gtsam.CustomFactor:
    """A row with no information on a shot's keys: keeps a removed observation's factor slot."""

    def callback(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> FloatArray:
        if H is not None:
            H[0] = np.zeros((1, 6))
            H[1] = np.zeros((1, 3))
        return np.zeros(1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), [station_key, target_key], callback)
