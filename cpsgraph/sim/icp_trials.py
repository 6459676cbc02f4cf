"""Simulated ICP registrations against the truth: the training data of the ICP noise model.

Pairs of true stops are drawn in a scene (or along a campaign's route), each is scanned by the
simulated scanner, registered from a CPS-like perturbed prior, and the error against the truth is
recorded; :mod:`cpsgraph.registration.noise_model` fits the noise model on these trials.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import gtsam
import numpy as np

from cpsgraph.errors import MappingError
from cpsgraph.geometry import FloatArray, level_from_world, transform_points
from cpsgraph.registration.icp import IcpConfig, register
from cpsgraph.registration.noise_model import (
    DEFAULT_ROBUST_K,
    CalibrationMode,
    IcpNoiseCalibration,
    IcpTrial,
    RobustKernel,
    calibrate_from_trials,
)
from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.scan import ScannerEffectsConfig, simulate_scan
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.terrain import TerrainConfig


def _region(scene: SceneConfig) -> tuple[tuple[float, float], tuple[float, float]]:
    if scene.hall is not None:
        cx, cy = scene.hall.center_xy_m
        sx, sy, _ = scene.hall.size_xyz_m
        margin_m = 2.0
        return (cx - sx / 2 + margin_m, cy - sy / 2 + margin_m), (cx + sx / 2 - margin_m, cy + sy / 2 - margin_m)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for box in scene.boxes:
        half = 0.5 * np.hypot(box.size_xyz_m[0], box.size_xyz_m[1])
        lo = np.minimum(lo, np.asarray(box.center_xyz_m[:2]) - half)
        hi = np.maximum(hi, np.asarray(box.center_xyz_m[:2]) + half)
    for cyl in scene.cylinders:
        lo = np.minimum(lo, np.asarray(cyl.center_xy_m) - cyl.radius_m)
        hi = np.maximum(hi, np.asarray(cyl.center_xy_m) + cyl.radius_m)
    if not np.all(np.isfinite(lo)):
        if scene.ground is None:
            raise MappingError("cannot choose a sampling region for this scene: pass region_min/max_xy_m")
        lo, hi = np.asarray(scene.ground.min_xy_m, float), np.asarray(scene.ground.max_xy_m, float)
        return tuple(lo + 5.0), tuple(hi - 5.0)  # type: ignore[return-value]
    lo, hi = lo - 10.0, hi + 10.0
    if scene.ground is not None:
        lo = np.maximum(lo, np.asarray(scene.ground.min_xy_m) + 5.0)
        hi = np.minimum(hi, np.asarray(scene.ground.max_xy_m) - 5.0)
    return (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))


def _inside_obstacle(scene: SceneConfig, xy: FloatArray, margin_m: float) -> bool:
    for box in scene.boxes:
        local = level_from_world(box.yaw_rad, xy - np.asarray(box.center_xyz_m[:2]))
        if np.all(np.abs(local) <= 0.5 * np.asarray(box.size_xyz_m[:2]) + margin_m):
            return True
    for cyl in scene.cylinders:
        if np.hypot(*(xy - np.asarray(cyl.center_xy_m))) <= cyl.radius_m + margin_m:
            return True
    return False


def _body_pose(terrain: TerrainConfig, x_m: float, y_m: float, yaw_rad: float) -> gtsam.Pose3:
    roll, pitch = terrain.tilt_for_heading(x_m, y_m, yaw_rad)
    z_m = float(terrain.height(x_m, y_m))
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw_rad, pitch, roll), np.array([x_m, y_m, z_m]))


def sample_pose_pairs(
    scene: SceneConfig,
    terrain: TerrainConfig,
    raycaster: SceneRaycaster,
    scanner_config: LaserScannerConfig,
    n: int,
    rng: np.random.Generator,
    distance_range_m: tuple[float, float] = (3.0, 8.0),
    region_min_xy_m: tuple[float, float] | None = None,
    region_max_xy_m: tuple[float, float] | None = None,
    clearance_m: float = 1.0,
    max_yaw_change_rad: float = np.pi,
) -> list[tuple[gtsam.Pose3, gtsam.Pose3]]:
    """n pairs of true body poses, ``distance_range_m`` apart, clear of obstacles, scanners in sight."""
    if region_min_xy_m is None or region_max_xy_m is None:
        auto_lo, auto_hi = _region(scene)
        region_min_xy_m = region_min_xy_m or auto_lo
        region_max_xy_m = region_max_xy_m or auto_hi
    lo, hi = np.asarray(region_min_xy_m, float), np.asarray(region_max_xy_m, float)
    mount = np.asarray(scanner_config.mount_xyz_m)
    pairs: list[tuple[gtsam.Pose3, gtsam.Pose3]] = []
    attempts = 0
    while len(pairs) < n:
        attempts += 1
        if attempts > 200 * max(n, 1):
            raise MappingError(f"could only place {len(pairs)} of {n} scan pairs in the region {lo}..{hi}")
        xy_i = rng.uniform(lo, hi)
        heading = rng.uniform(-np.pi, np.pi)
        xy_j = xy_i + rng.uniform(*distance_range_m) * np.array([np.cos(heading), np.sin(heading)])
        if np.any(xy_j < lo) or np.any(xy_j > hi):
            continue
        if _inside_obstacle(scene, xy_i, clearance_m) or _inside_obstacle(scene, xy_j, clearance_m):
            continue
        yaw_i = rng.uniform(-np.pi, np.pi)
        yaw_j = yaw_i + rng.uniform(-max_yaw_change_rad, max_yaw_change_rad)
        T_i = _body_pose(terrain, *xy_i, yaw_i)
        T_j = _body_pose(terrain, *xy_j, yaw_j)
        a, b = T_i.transformFrom(mount), T_j.transformFrom(mount)
        if not raycaster.line_of_sight(a, b):
            continue
        if np.min(raycaster.distance_to_surface(np.vstack([a, b]))) < 0.5 * clearance_m:
            continue
        pairs.append((T_i, T_j))
    return pairs


def scan_body_points(
    raycaster: SceneRaycaster,
    T_world_body: gtsam.Pose3,
    scanner_config: LaserScannerConfig,
    rng: np.random.Generator,
    effects: ScannerEffectsConfig | None = None,
) -> FloatArray:
    """One simulated scan, in the body frame (scanner points moved by ``T_body_scanner``); ``effects``:
    the scanner's error sources (``scenario.errors.scanner``; None = range noise only)."""
    scan = simulate_scan(raycaster, T_world_body, scanner_config, rng, effects=effects)
    T_bs = scan.T_body_scanner
    return transform_points(scan.points_scanner_xyz, T_bs[:3, :3], T_bs[:3, 3])


def perturb_pose(
    T: FloatArray, sigma_rotation_rad: float, sigma_translation_m: float, rng: np.random.Generator
) -> FloatArray:
    """``T * Exp(xi)``, xi ~ N(0, diag(sigma_rot^2 I3, sigma_trans^2 I3)): a CPS-like prior."""
    xi = np.concatenate([rng.normal(0.0, sigma_rotation_rad, 3), rng.normal(0.0, sigma_translation_m, 3)])
    return (gtsam.Pose3(T) * gtsam.Pose3.Expmap(xi)).matrix()


def simulate_icp_trials(
    scene: SceneConfig,
    terrain: TerrainConfig,
    scanner_config: LaserScannerConfig,
    icp_config: IcpConfig,
    n: int,
    rng: np.random.Generator,
    raycaster: SceneRaycaster | None = None,
    prior_sigma_translation_m: float = 0.03,
    prior_sigma_rotation_rad: float = 0.003,
    effects: ScannerEffectsConfig | None = None,
    **pair_options: object,
) -> list[IcpTrial]:
    """n simulated registrations (accepted or not) with their errors against the truth."""
    raycaster = raycaster or SceneRaycaster.from_scene(scene, terrain)
    pairs = sample_pose_pairs(scene, terrain, raycaster, scanner_config, n, rng, **pair_options)  # type: ignore[arg-type]
    return icp_trials_for_pairs(
        pairs, raycaster, scanner_config, icp_config, rng, prior_sigma_translation_m, prior_sigma_rotation_rad, effects
    )


def icp_trials_for_pairs(
    pairs: Sequence[tuple[gtsam.Pose3, gtsam.Pose3]],
    raycaster: SceneRaycaster,
    scanner_config: LaserScannerConfig,
    icp_config: IcpConfig,
    rng: np.random.Generator,
    prior_sigma_translation_m: float = 0.03,
    prior_sigma_rotation_rad: float = 0.003,
    effects: ScannerEffectsConfig | None = None,
) -> list[IcpTrial]:
    """Registrations of given true pose pairs (e.g. drawn along a campaign's route), from perturbed priors."""
    trials = []
    for T_i, T_j in pairs:
        target = scan_body_points(raycaster, T_i, scanner_config, rng, effects)
        source = scan_body_points(raycaster, T_j, scanner_config, rng, effects)
        T_ij = T_i.between(T_j)
        T_init = perturb_pose(T_ij.matrix(), prior_sigma_rotation_rad, prior_sigma_translation_m, rng)
        result = register(source, target, T_init, icp_config)
        error = np.asarray(gtsam.Pose3.Logmap(T_ij.inverse() * gtsam.Pose3(result.T_target_source)))
        trials.append(IcpTrial(T_ij.matrix(), result, error, float(np.linalg.norm(T_ij.translation()))))
    return trials


def calibrate_icp_noise(
    scene: SceneConfig,
    terrain: TerrainConfig,
    scanner_config: LaserScannerConfig,
    icp_config: IcpConfig,
    n_train: int,
    n_test: int,
    rng: np.random.Generator,
    *,
    inflation_statistic: Literal["mean", "median"] = "mean",
    mode: CalibrationMode | None = None,
    robust_kernel: RobustKernel = "cauchy",
    robust_k: float = DEFAULT_ROBUST_K,
    prior_sigma_translation_m: float = 0.03,
    prior_sigma_rotation_rad: float = 0.003,
    raycaster: SceneRaycaster | None = None,
    effects: ScannerEffectsConfig | None = None,
    **pair_options: object,
) -> IcpNoiseCalibration:
    """Simulate ``n_train + n_test`` registrations in the scene and fit the ICP noise model.

    ``mode=None`` picks the model more consistent on the held-out trials; ``pair_options`` go to
    :func:`sample_pose_pairs` (``distance_range_m``, ``region_min_xy_m``, ``region_max_xy_m``, ...).
    """
    raycaster = raycaster or SceneRaycaster.from_scene(scene, terrain)
    common = dict(
        raycaster=raycaster,
        prior_sigma_translation_m=prior_sigma_translation_m,
        prior_sigma_rotation_rad=prior_sigma_rotation_rad,
        effects=effects,
        **pair_options,
    )
    train = simulate_icp_trials(scene, terrain, scanner_config, icp_config, n_train, rng, **common)  # type: ignore[arg-type]
    test = simulate_icp_trials(scene, terrain, scanner_config, icp_config, n_test, rng, **common)  # type: ignore[arg-type]
    return calibrate_from_trials(train, test, inflation_statistic, mode, robust_kernel, robust_k)
