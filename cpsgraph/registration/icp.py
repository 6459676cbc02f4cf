"""Scan-to-scan ICP around a CPS (or odometry) prior: Open3D GICP / point-to-plane, or KISS-ICP.

ICP is an *optional* refinement in cpsgraph (paper §4: "combination of CPS with ICP ... is worth
considering"); its output goes back into the graph as a between-pose factor
(:mod:`cpsgraph.registration.noise_model`).  Conventions:

* Clouds are in each scan's **body** frame (scanner points already moved by ``T_body_scanner``).
* ``register(source, target, T_target_source_initial)`` returns ``T_target_source``: it maps source
  body points into the target body frame, ``p_target = T_target_source @ p_source``.  With
  target = scan i and source = scan j that is ``T_i_j = T_world_i^-1 T_world_j``.
* ``Registration.information_6x6`` is in the GTSAM ``Pose3`` tangent of ``T_target_source``:
  order [rotation; translation], a *right* perturbation ``T_target_source * Exp(xi)``.  Open3D's
  ``get_information_matrix_from_point_clouds`` is the same order but for a *left* perturbation in
  the target frame (``Exp(xi) * T``, checked numerically against ``[-[q]x, I]`` at the target
  points), and assumes 1 m point noise; it is converted here with the adjoint
  ``Lambda_right = Ad_T^T Lambda_left Ad_T``.  Its scale is not a covariance: as-is (1 m noise)
  it is ~400x *under*-confident for GICP in the simulated hall, read with the scanner's
  1/sigma_range^2 it is ~30x *over*-confident (docs/design-notes.md: 10-50x); calibrate it before use
  (:mod:`cpsgraph.registration.noise_model`).
* A registration is *accepted* only if it converged (one more iteration moves it less than
  ``converged_*``), overlaps enough (``fitness``), optionally fits well (``max_inlier_rmse_m``),
  has a positive-definite information and moved no further from the initial guess than
  ``max_correction_*``: a refinement of a centimetre-accurate CPS prior that moves metres has
  slid along a degenerate direction or found another minimum.  Outdoors (ground + one wall) GICP
  slides metres from a 3 cm prior in about a third of the pairs; this rule is what catches it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gtsam
import numpy as np
from pydantic import Field

from cpsgraph._open3d import import_open3d
from cpsgraph.config import StrictModel
from cpsgraph.errors import MappingError
from cpsgraph.geometry import FloatArray, as_pose_matrix, transform_points

logger = logging.getLogger(__name__)

IcpBackend = Literal["open3d_gicp", "open3d_point_to_plane", "kiss_icp"]
DEFAULT_VOXEL_SIZE_M: dict[str, float] = {"open3d_gicp": 0.1, "open3d_point_to_plane": 0.1, "kiss_icp": 0.3}


class IcpConfig(StrictModel):
    """Registration settings and the acceptance rules (all SI)."""

    backend: IcpBackend = "open3d_gicp"
    voxel_size_m: float | None = Field(
        None, gt=0.0,
        description="downsampling voxel; None = 0.1 m for Open3D, 0.3 m for KISS-ICP (its map voxel: its "
        "correspondence search only looks at neighbouring voxels, so small voxels stall on sparse scans)",
    )
    max_correspondence_distance_m: float = Field(0.5, gt=0.0)
    max_iterations: int = Field(50, ge=1)
    relative_fitness: float = Field(1e-7, ge=0.0, description="Open3D convergence: change in fitness")
    relative_rmse: float = Field(1e-7, ge=0.0, description="Open3D convergence: change in inlier RMSE")
    kiss_convergence_criterion: float = Field(1e-5, gt=0.0, description="KISS-ICP: norm of the last update")
    kiss_kernel_m: float | None = Field(None, gt=0.0, description="KISS-ICP robust kernel; None = max_corr / 3")
    kiss_max_points_per_voxel: int = Field(20, ge=1)
    kiss_max_distance_m: float = Field(100.0, gt=0.0, description="KISS-ICP map: points farther are dropped")
    normal_radius_factor: float | None = Field(
        None, gt=0.0, description="normal / covariance search radius in voxels; None = k nearest only (sparse scans)"
    )
    normal_max_nn: int = Field(20, ge=3, description="neighbours for normals / GICP covariances")
    gicp_epsilon: float = Field(1e-3, gt=0.0, description="GICP covariance regulariser")
    # convergence check: one more iteration from the result must move less than this
    converged_translation_m: float = Field(2e-3, gt=0.0)
    converged_rotation_rad: float = Field(2e-4, gt=0.0)
    # acceptance
    min_fitness: float = Field(
        0.6, ge=0.0, le=1.0,
        description="inlier fraction of the source (overlap). Indoor-hall pairs 3-8 m apart: 0.74-0.91; a 2 m "
        "slide along the hall that KISS-ICP does not undo: ~0.53; outdoors (mostly ground): 0.4-0.9",
    )
    max_inlier_rmse_m: float | None = Field(
        None, gt=0.0, description="reject above this inlier RMSE; None = off (point-to-point RMSE mostly "
        "measures the scan's sampling density, ~0.1-0.2 m here)"
    )
    min_points: int = Field(100, ge=6)
    max_correction_translation_m: float = Field(0.3, gt=0.0, description="reject if ICP moves further from the prior")
    max_correction_rotation_rad: float = Field(0.035, gt=0.0, description="reject if ICP turns further (2 deg)")

    @property
    def voxel_m(self) -> float:
        """The voxel size in use (m): ``voxel_size_m`` or the backend's default."""
        return float(self.voxel_size_m if self.voxel_size_m is not None else DEFAULT_VOXEL_SIZE_M[self.backend])


@dataclass
class Registration:
    """Result of one scan-to-scan registration (see the module docstring for frames)."""

    T_target_source: FloatArray  # (4, 4)
    converged: bool
    accepted: bool
    reason: str  # "" when accepted, otherwise why it was rejected
    fitness: float  # inlier fraction of the (downsampled) source within max_correspondence_distance_m
    inlier_rmse_m: float
    information_6x6: FloatArray  # GTSAM Pose3 tangent [rot; trans] of T_target_source, raw Open3D scale
    runtime_s: float
    T_target_source_initial: FloatArray = field(default_factory=lambda: np.eye(4))
    correction_translation_m: float = 0.0
    correction_rotation_rad: float = 0.0
    n_source: int = 0
    n_target: int = 0


# --------------------------------------------------------------------------------------------
# helpers


def _as_points(points: Any, name: str) -> FloatArray:
    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if P.ndim != 2 or P.shape[1] != 3:
        raise MappingError(f"{name} must have shape (N, 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        P = P[np.all(np.isfinite(P), axis=1)]
    return P


def pose_correction(T_initial: FloatArray, T_final: FloatArray) -> tuple[float, float]:
    """(translation m, rotation rad) of ``T_initial^-1 T_final``."""
    delta = np.linalg.inv(T_initial) @ T_final
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(delta))
    return float(np.linalg.norm(delta[:3, 3])), float(np.linalg.norm(xi[:3]))


def _project_se3(T: FloatArray) -> FloatArray:
    """Re-orthonormalise the rotation (Open3D / KISS results drift by ~1e-12)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def information_open3d_to_gtsam(information_left_6x6: FloatArray, T_target_source: FloatArray) -> FloatArray:
    """Open3D's left-perturbation information (target frame) -> GTSAM right-perturbation tangent."""
    Ad = gtsam.Pose3(_project_se3(T_target_source)).AdjointMap()
    info = Ad.T @ np.asarray(information_left_6x6) @ Ad
    return 0.5 * (info + info.T)


def _cloud(o3d: Any, points: FloatArray) -> Any:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _downsample(points: FloatArray, config: IcpConfig) -> FloatArray:
    if config.backend == "kiss_icp":
        from kiss_icp.voxelization import voxel_down_sample

        return np.asarray(voxel_down_sample(points, config.voxel_m), dtype=np.float64)
    o3d = import_open3d()
    return np.asarray(_cloud(o3d, points).voxel_down_sample(config.voxel_m).points, dtype=np.float64)


def _o3d_criteria(o3d: Any, config: IcpConfig, max_iterations: int) -> Any:
    return o3d.pipelines.registration.ICPConvergenceCriteria(
        relative_fitness=config.relative_fitness, relative_rmse=config.relative_rmse, max_iteration=max_iterations
    )


def _o3d_register(
    source: Any, target: Any, T_init: FloatArray, config: IcpConfig, max_iterations: int
) -> FloatArray:
    o3d = import_open3d()
    reg = o3d.pipelines.registration
    criteria = _o3d_criteria(o3d, config, max_iterations)
    if config.backend == "open3d_gicp":
        result = reg.registration_generalized_icp(
            source, target, config.max_correspondence_distance_m, T_init,
            reg.TransformationEstimationForGeneralizedICP(config.gicp_epsilon), criteria,
        )
    else:
        result = reg.registration_icp(
            source, target, config.max_correspondence_distance_m, T_init,
            reg.TransformationEstimationPointToPlane(), criteria,
        )
    return np.asarray(result.transformation, dtype=np.float64)


def _kiss_map(points: FloatArray, config: IcpConfig, T_world_points: FloatArray | None = None) -> Any:
    from kiss_icp.mapping import VoxelHashMap

    voxel_map = VoxelHashMap(
        voxel_size=config.voxel_m,
        max_distance=config.kiss_max_distance_m,
        max_points_per_voxel=config.kiss_max_points_per_voxel,
    )
    voxel_map.update(points, np.eye(4) if T_world_points is None else T_world_points)
    return voxel_map


def _kiss_align(
    source: FloatArray, voxel_map: Any, T_init: FloatArray, config: IcpConfig, max_iterations: int
) -> FloatArray:
    from kiss_icp.registration import Registration as KissRegistration

    kernel_m = config.kiss_kernel_m or config.max_correspondence_distance_m / 3.0
    registration = KissRegistration(
        max_num_iterations=max_iterations,
        convergence_criterion=config.kiss_convergence_criterion,
        max_num_threads=0,
    )
    T = registration.align_points_to_map(
        points=source,
        voxel_map=voxel_map,
        initial_guess=np.asarray(T_init, dtype=np.float64),
        max_correspondance_distance=config.max_correspondence_distance_m,
        kernel=kernel_m,
    )
    return np.asarray(T, dtype=np.float64)


def _kiss_frames(points: FloatArray, config: IcpConfig) -> tuple[FloatArray, FloatArray]:
    """KISS-ICP's two-level voxelisation: (map frame at voxel/2, registration source at 1.5 voxel)."""
    from kiss_icp.voxelization import voxel_down_sample

    frame = np.asarray(voxel_down_sample(points, 0.5 * config.voxel_m), dtype=np.float64)
    source = np.asarray(voxel_down_sample(frame, 1.5 * config.voxel_m), dtype=np.float64)
    return frame, source


def _decide(
    config: IcpConfig, converged: bool, fitness: float, rmse_m: float, corr_t_m: float, corr_r_rad: float,
    information: FloatArray, n_source: int, n_target: int,
) -> str:
    reasons = []
    if n_source < config.min_points or n_target < config.min_points:
        reasons.append(f"too few points (source {n_source}, target {n_target} < {config.min_points})")
    if not converged:
        reasons.append("not converged")
    if fitness < config.min_fitness:
        reasons.append(f"fitness {fitness:.3f} < {config.min_fitness}")
    if config.max_inlier_rmse_m is not None and fitness > 0 and rmse_m > config.max_inlier_rmse_m:
        reasons.append(f"inlier RMSE {rmse_m:.3f} m > {config.max_inlier_rmse_m} m")
    if corr_t_m > config.max_correction_translation_m:
        reasons.append(f"moved {corr_t_m:.3f} m from the prior (> {config.max_correction_translation_m} m)")
    if corr_r_rad > config.max_correction_rotation_rad:
        reasons.append(f"turned {corr_r_rad:.4f} rad from the prior (> {config.max_correction_rotation_rad} rad)")
    if not np.all(np.isfinite(information)) or np.min(np.linalg.eigvalsh(information)) <= 0.0:
        reasons.append("information matrix not positive definite (degenerate geometry)")
    return "; ".join(reasons)


# --------------------------------------------------------------------------------------------
# public API


def register(
    source_points_body: FloatArray,
    target_points_body: FloatArray,
    T_target_source_initial: Any,
    config: IcpConfig | None = None,
) -> Registration:
    """Register ``source`` to ``target`` (both body frames) from ``T_target_source_initial``.

    Never raises for a bad registration: the result says ``accepted=False`` and why.  Raises
    :class:`MappingError` only for malformed input.
    """
    config = config or IcpConfig()
    t0 = time.perf_counter()
    T_init = _project_se3(as_pose_matrix(T_target_source_initial))
    source_all = _as_points(source_points_body, "source_points_body")
    target_all = _as_points(target_points_body, "target_points_body")
    o3d = import_open3d()
    reg = o3d.pipelines.registration

    if config.backend == "kiss_icp":
        target_frame, _ = _kiss_frames(target_all, config)
        _, source = _kiss_frames(source_all, config)
        target = target_frame
    else:
        source = _downsample(source_all, config)
        target = _downsample(target_all, config)
    n_source, n_target = len(source), len(target)
    if n_source < 6 or n_target < 6:
        info = np.zeros((6, 6))
        reason = _decide(config, False, 0.0, 0.0, 0.0, 0.0, info, n_source, n_target)
        return Registration(T_init, False, False, reason, 0.0, 0.0, info, time.perf_counter() - t0, T_init,
                            0.0, 0.0, n_source, n_target)

    source_cloud, target_cloud = _cloud(o3d, source), _cloud(o3d, target)
    if config.backend == "kiss_icp":
        voxel_map = _kiss_map(target, config)
        T = _kiss_align(source, voxel_map, T_init, config, config.max_iterations)
        T_check = _kiss_align(source, voxel_map, T, config, 1)
    else:
        if config.normal_radius_factor is None:
            search = o3d.geometry.KDTreeSearchParamKNN(knn=config.normal_max_nn)
        else:
            radius_m = config.normal_radius_factor * config.voxel_m
            search = o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=config.normal_max_nn)
        if config.backend == "open3d_gicp":
            source_cloud.estimate_covariances(search)
            target_cloud.estimate_covariances(search)
        else:
            target_cloud.estimate_normals(search)
        T = _o3d_register(source_cloud, target_cloud, T_init, config, config.max_iterations)
        T_check = _o3d_register(source_cloud, target_cloud, T, config, 1)

    T = _project_se3(T)
    step_t_m, step_r_rad = pose_correction(T, _project_se3(T_check))
    converged = bool(
        np.all(np.isfinite(T))
        and step_t_m < config.converged_translation_m
        and step_r_rad < config.converged_rotation_rad
    )
    evaluation = reg.evaluate_registration(source_cloud, target_cloud, config.max_correspondence_distance_m, T)
    fitness, rmse_m = float(evaluation.fitness), float(evaluation.inlier_rmse)
    info_left = np.asarray(
        reg.get_information_matrix_from_point_clouds(
            source_cloud, target_cloud, config.max_correspondence_distance_m, T
        )
    )
    information = information_open3d_to_gtsam(info_left, T)
    corr_t_m, corr_r_rad = pose_correction(T_init, T)
    reason = _decide(config, converged, fitness, rmse_m, corr_t_m, corr_r_rad, information, n_source, n_target)
    runtime_s = time.perf_counter() - t0
    logger.debug(
        "%s: %d -> %d pts, fitness %.3f, rmse %.4f m, correction %.4f m / %.5f rad, %.3f s%s",
        config.backend,
        n_source,
        n_target,
        fitness,
        rmse_m,
        corr_t_m,
        corr_r_rad,
        runtime_s,
        f", rejected: {reason}" if reason else "",
    )
    return Registration(
        T_target_source=T,
        converged=converged,
        accepted=not reason,
        reason=reason,
        fitness=fitness,
        inlier_rmse_m=rmse_m,
        information_6x6=information,
        runtime_s=runtime_s,
        T_target_source_initial=T_init,
        correction_translation_m=corr_t_m,
        correction_rotation_rad=corr_r_rad,
        n_source=n_source,
        n_target=n_target,
    )


def icp_chain(
    scans_body: Sequence[FloatArray], initial_relative: Sequence[Any], config: IcpConfig | None = None
) -> list[Registration]:
    """Consecutive scan-to-scan registrations: entry i is ``T_i_{i+1}`` (target i, source i+1).

    ``initial_relative[i]`` is the prior ``T_i_{i+1}`` (from odometry for the "ICP alone" baseline,
    from CPS for refinement).
    """
    if len(initial_relative) != len(scans_body) - 1:
        raise MappingError(
            f"{len(scans_body)} scans need {len(scans_body) - 1} initial relative poses, got {len(initial_relative)}"
        )
    results = []
    for i, T_init in enumerate(initial_relative):
        result = register(scans_body[i + 1], scans_body[i], T_init, config)
        if not result.accepted:
            logger.info("ICP %d -> %d rejected: %s", i, i + 1, result.reason)
        results.append(result)
    return results


def chain_poses(
    registrations: Sequence[Registration], T_world_first: Any = None, use_rejected: bool = True
) -> list[FloatArray]:
    """World poses by composing a chain: ``T_world_{i+1} = T_world_i T_i_{i+1}``.

    A rejected link falls back to its initial guess unless ``use_rejected`` (take ICP's answer anyway).
    """
    T_world = np.eye(4) if T_world_first is None else as_pose_matrix(T_world_first)
    poses = [T_world]
    for r in registrations:
        step = r.T_target_source if (r.accepted or use_rejected) else r.T_target_source_initial
        T_world = T_world @ step
        poses.append(T_world)
    return poses


def kiss_icp_pipeline(
    scans_body: Sequence[FloatArray],
    odometry_deltas: Sequence[Any],
    config: IcpConfig | None = None,
    T_world_first: Any = None,
) -> list[FloatArray]:
    """KISS-ICP style odometry with a motion prior from odometry: one world pose (4x4) per scan.

    A local ``VoxelHashMap`` in the world frame holds the scans so far; scan k is aligned to it
    from ``T_world_{k-1} @ odometry_deltas[k-1]`` and then added at its new pose.  KISS-ICP's own
    constant-velocity model cannot track 4 m stop-and-go steps from a standing start (docs/design-notes.md),
    hence the prior.  A registration that breaks the acceptance rules (max correction, fitness)
    keeps the prior for that scan.  ``config.backend`` is ignored (always KISS-ICP).
    """
    config = (config or IcpConfig()).model_copy(update={"backend": "kiss_icp"})
    if len(odometry_deltas) != len(scans_body) - 1:
        raise MappingError(
            f"{len(scans_body)} scans need {len(scans_body) - 1} odometry deltas, got {len(odometry_deltas)}"
        )
    if not scans_body:
        return []
    o3d = import_open3d()
    reg = o3d.pipelines.registration
    T_world = np.eye(4) if T_world_first is None else _project_se3(as_pose_matrix(T_world_first))
    frame, _ = _kiss_frames(_as_points(scans_body[0], "scans_body[0]"), config)
    voxel_map = _kiss_map(frame, config, T_world)
    poses = [T_world]
    for k in range(1, len(scans_body)):
        T_guess = _project_se3(poses[-1] @ as_pose_matrix(odometry_deltas[k - 1]))
        frame, source = _kiss_frames(_as_points(scans_body[k], f"scans_body[{k}]"), config)
        T_new = _project_se3(_kiss_align(source, voxel_map, T_guess, config, config.max_iterations))
        corr_t_m, corr_r_rad = pose_correction(T_guess, T_new)
        map_points = voxel_map.point_cloud()
        source_world = transform_points(source, T_new[:3, :3], T_new[:3, 3])
        evaluation = reg.evaluate_registration(
            _cloud(o3d, source_world), _cloud(o3d, map_points), config.max_correspondence_distance_m, np.eye(4)
        )
        problems = []
        if corr_t_m > config.max_correction_translation_m or corr_r_rad > config.max_correction_rotation_rad:
            problems.append(f"correction {corr_t_m:.3f} m / {corr_r_rad:.4f} rad beyond the limits")
        if evaluation.fitness < config.min_fitness:
            problems.append(f"fitness {evaluation.fitness:.3f} < {config.min_fitness}")
        if problems:
            logger.warning("KISS-ICP scan %d rejected (%s): keeping the odometry prior", k, "; ".join(problems))
            T_new = T_guess
        voxel_map.update(frame, T_new)
        poses.append(T_new)
        logger.debug(
            "KISS-ICP scan %d: correction %.4f m / %.5f rad, fitness %.3f", k, corr_t_m, corr_r_rad, evaluation.fitness
        )
    return poses
