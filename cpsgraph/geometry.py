"""Frames, angle wrapping, shot geometry and covariance frame changes: the conventions, in code.

World: right-handed, z up (ENU). Body: x forward, y left, z up.  Poses are ``gtsam.Pose3``
``T_world_body``; a Pose3 tangent is ``[omega; v]`` in the body frame (GTSAM's order).

A total-station shot from a parent stop to a target is ``(range_m, azimuth_rad, elevation_rad)``
measured in the *tilt-compensated* frame of the stop: the frame with the body's yaw but level
(``Rz(yaw)``).  Azimuth is counter-clockwise from the body x axis, wrapped to (-pi, pi];
elevation is up from the horizontal plane.  Such a shot depends on the stop's position and yaw
only; roll and pitch enter through the attitude sensor (paper Eqs. 1-6, 17-19).
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from cpsgraph.errors import ConfigError

FloatArray = NDArray[np.float64]

ARCSEC_TO_RAD = np.pi / (180.0 * 3600.0)


def wrap_angle(angle_rad: FloatArray | float) -> FloatArray | float:
    """Wrap to (-pi, pi]."""
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=float), 2.0 * np.pi)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def yaw_of(R_world_body: FloatArray) -> float:
    """Heading of the body x axis projected on the horizontal plane (ZYX yaw)."""
    return float(np.arctan2(R_world_body[1, 0], R_world_body[0, 0]))


def yaw_jacobian_wrt_omega(R_world_body: FloatArray) -> FloatArray:
    """d yaw / d omega for a body-frame rotation perturbation ``R @ Exp(omega)``, shape (1, 3)."""
    R = R_world_body
    denom = R[0, 0] ** 2 + R[1, 0] ** 2
    return np.array(
        [[0.0, -(R[0, 0] * R[1, 2] - R[1, 0] * R[0, 2]) / denom, (R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]) / denom]]
    )


def rot_from_yaw_pitch_roll(yaw_rad: float, pitch_rad: float, roll_rad: float) -> gtsam.Rot3:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX intrinsic), GTSAM's Ypr."""
    return gtsam.Rot3.Ypr(yaw_rad, pitch_rad, roll_rad)


def shot_from_offset(offset_level_xyz: FloatArray) -> FloatArray:
    """(range, azimuth, elevation) of offset(s) expressed in the tilt-compensated frame, (..., 3)."""
    d = np.asarray(offset_level_xyz, dtype=float)
    horizontal = np.hypot(d[..., 0], d[..., 1])
    return np.stack(
        [np.linalg.norm(d, axis=-1), np.arctan2(d[..., 1], d[..., 0]), np.arctan2(d[..., 2], horizontal)], axis=-1
    )


def offset_from_shot(shot_rae: FloatArray) -> FloatArray:
    """Inverse of :func:`shot_from_offset`: level-frame offset(s) of (range, azimuth, elevation)."""
    s = np.asarray(shot_rae, dtype=float)
    r, az, el = s[..., 0], s[..., 1], s[..., 2]
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=-1)


def predict_shot(
    position_world_station: FloatArray, yaw_station_rad: float, p_world_target: FloatArray
) -> FloatArray:
    """h: the shot (r, az, el) the station at (position, yaw) would measure to a target."""
    d_world = np.asarray(p_world_target, float) - np.asarray(position_world_station, float)
    return shot_from_offset(level_from_world(yaw_station_rad, d_world))


def shot_jacobians(
    position_world_station: FloatArray, p_world_target: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Analytic Jacobians of h with respect to the station position (3x3), yaw (3x1), target (3x3).

    Rows are (range, azimuth, elevation).  The yaw column is (0, -1, 0): azimuth = bearing - yaw.
    """
    d = np.asarray(p_world_target, float) - np.asarray(position_world_station, float)
    rho2 = d[0] ** 2 + d[1] ** 2
    rho = np.sqrt(rho2)
    r2 = rho2 + d[2] ** 2
    r = np.sqrt(r2)
    H_target = np.array(
        [
            [d[0] / r, d[1] / r, d[2] / r],
            [-d[1] / rho2, d[0] / rho2, 0.0],
            [-d[2] * d[0] / (rho * r2), -d[2] * d[1] / (rho * r2), rho / r2],
        ]
    )
    H_yaw = np.array([[0.0], [-1.0], [0.0]])
    return -H_target, H_yaw, H_target


def pose_covariance_to_world_xyz_yaw(T_world_body: gtsam.Pose3, covariance_tangent: FloatArray) -> FloatArray:
    """Map a Pose3 marginal (tangent order [omega; v], body frame) to world (x, y, z, yaw), 4x4.

    J[0:3, 3:6] = R (body translation perturbation -> world), J[3, 0:3] = d yaw / d omega.
    """
    R = T_world_body.rotation().matrix()
    J = np.zeros((4, 6))
    J[0:3, 3:6] = R
    J[3, 0:3] = yaw_jacobian_wrt_omega(R)[0]
    return J @ np.asarray(covariance_tangent) @ J.T


def world_xyz_yaw_covariance_to_level_pose_tangent(yaw_rad: float, covariance_xyz_yaw: FloatArray) -> FloatArray:
    """Inverse map for a *level* pose Rz(yaw): world (x, y, z, yaw) 4x4 -> Pose3 tangent ([wz], v) 4x4.

    Order of the result: (omega_z, v_x, v_y, v_z) with v in the level body frame.
    """
    J = np.zeros((4, 4))
    J[0, 3] = 1.0
    J[1:4, 0:3] = rot_z(yaw_rad).T
    return J @ covariance_xyz_yaw @ J.T


def rot_z(yaw_rad: float) -> FloatArray:
    """3x3 rotation about world z by ``yaw_rad`` (counter-clockwise seen from above)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def world_from_level(yaw_rad: float, v_level: FloatArray) -> FloatArray:
    """``Rz(yaw) v``: vector(s) (..., 2) or (..., 3) given in the level frame of a heading ``yaw_rad``
    (x forward, y left, z up) expressed in the world frame; z, if given, is unchanged.

    Written element-wise, not as a matrix product, so that it is bit-identical to the hand-written
    rotations it replaced (BLAS may fuse multiply-adds) and needs no BLAS thread.
    """
    v = np.array(v_level, dtype=float)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x, y = v[..., 0].copy(), v[..., 1].copy()
    v[..., 0] = c * x - s * y
    v[..., 1] = s * x + c * y
    return v


def level_from_world(yaw_rad: float, v_world: FloatArray) -> FloatArray:
    """``Rz(yaw)^T v``: world vector(s) (..., 2) or (..., 3) in the level frame of a heading ``yaw_rad``."""
    v = np.array(v_world, dtype=float)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x, y = v[..., 0].copy(), v[..., 1].copy()
    v[..., 0] = c * x + s * y
    v[..., 1] = -s * x + c * y
    return v


def transform_points(points_xyz: FloatArray, R: FloatArray, t: FloatArray | None = None) -> FloatArray:
    """``points @ R.T + t`` for (N, 3) points without BLAS.

    numpy's ``@`` goes to multi-threaded OpenBLAS, whose spinning threads fight Open3D's ray-casting
    threads: measured 100 ms instead of 1 ms for 260k points right after a cast on 2 cores.
    ``einsum`` runs single-threaded in ~4 ms.
    """
    out = np.einsum("ij,kj->ik", points_xyz, R)
    if t is not None:
        out += t
    return out


def as_pose_matrix(T: Any) -> FloatArray:
    """A 4x4 float array from a ``gtsam.Pose3`` or anything array-like of shape (4, 4)."""
    if isinstance(T, gtsam.Pose3):
        return np.asarray(T.matrix(), dtype=np.float64)
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ConfigError(f"expected a 4x4 pose matrix or gtsam.Pose3, got shape {M.shape}")
    return M
