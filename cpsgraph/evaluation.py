"""Evaluation against a campaign's ``truth/`` folder: errors of the solved poses, map accuracy.

Only simulated campaigns have a ``truth/`` folder (see ``docs/campaign.md``); the estimator never
reads it.  Everything here is read from files, so a campaign written by the simulator and mapped
later is evaluated exactly as inside the simulation run:

``truth/poses.csv`` and ``truth/scene.ply`` (format: :mod:`cpsgraph.campaign.truth`).

Definitions (the figures of ``summary.json``):

* the final error is the distance between the solved and true position of the LAST parent stop (the
  paper measured a corner of the map before and after the movements: the same drift, seen in the
  map); ``ate_rmse_m`` is the RMS position error over the scan stops with no alignment (the world
  frame is fixed by the control, as in the paper);
* map accuracy is measured on the RAW world points of every scan (before voxelisation: averaging in
  a voxel hides range noise and rounds corners), unsigned point-to-mesh distances; the same scans
  placed with the true poses give the noise floor (``*_true_poses_*``); summarised scan by scan in
  fixed memory (:class:`MapAccuracy`: mean, RMS and maximum exact, p95 within 3.4e-4 relative).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.campaign.truth import POSES_FILE, SCENE_FILE, read_truth_poses
from cpsgraph.errors import LogFormatError
from cpsgraph.geometry import FloatArray, wrap_angle
from cpsgraph.mapping.accuracy import MeshDistance, StreamingDistanceStats


@dataclass
class Truth:
    """True body poses of the parent stops and true prism positions (world frame)."""

    T_world_station: dict[str, FloatArray]  # 4x4
    p_world_point: dict[str, FloatArray]
    scene_mesh: Any | None = None  # open3d.geometry.TriangleMesh, when truth/scene.ply exists
    _distance: MeshDistance | None = field(default=None, repr=False)

    def position(self, name: str) -> FloatArray:
        if name in self.T_world_station:
            return self.T_world_station[name][:3, 3]
        return self.p_world_point[name]

    def distance_to_surface(self, points_xyz: FloatArray) -> FloatArray:
        if self.scene_mesh is None:
            raise LogFormatError("truth: no scene mesh (truth/scene.ply) to measure the map against")
        if self._distance is None:
            self._distance = MeshDistance.from_mesh(self.scene_mesh)
        return self._distance.distance_to_surface(points_xyz)


def read_truth(truth_dir: str | Path) -> Truth:
    """A campaign's ``truth/`` folder (poses, and the scene mesh when there)."""
    truth_dir = Path(truth_dir)
    stations, points = read_truth_poses(truth_dir / POSES_FILE)
    mesh = None
    if (truth_dir / SCENE_FILE).is_file():
        from cpsgraph._open3d import import_open3d

        mesh = import_open3d().io.read_triangle_mesh(str(truth_dir / SCENE_FILE))
        if len(mesh.triangles) == 0:
            raise LogFormatError(f"{truth_dir / SCENE_FILE}: no triangles")
    return Truth(stations, points, mesh)


# ----------------------------------------------------------------------------- pose errors


def _check_known(truth: Truth, names: Sequence[str]) -> None:
    missing = [n for n in names if n not in truth.T_world_station]
    if missing:
        raise LogFormatError(f"truth/{POSES_FILE}: no true pose for stop(s) {', '.join(missing[:5])}")


def distance_along(stations: Sequence[str], truth: Truth) -> FloatArray:
    """Distance travelled by the parent (chords between true stops), at each stop."""
    xyz = np.array([truth.T_world_station[s][:3, 3] for s in stations]).reshape(-1, 3)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])


def positioning_metrics(
    solution: Any, stations: Sequence[str], scan_stations: Sequence[str], truth: Truth
) -> dict[str, float]:
    """Final error, ATE over the scan stops, final sigmas (marginals of the last stop) against the truth."""
    _check_known(truth, stations)
    last = stations[-1]
    T_last = truth.T_world_station[last]
    error = float(np.linalg.norm(solution.position(last) - T_last[:3, 3]))
    C = solution.covariance(last)
    sigma_xyz = float(np.sqrt(np.trace(C[0:3, 0:3])))
    scan_errors = np.array([solution.position(s) - truth.T_world_station[s][:3, 3] for s in scan_stations]).reshape(
        -1, 3
    )
    distance = float(distance_along(stations, truth)[-1])
    true_yaw = float(np.arctan2(T_last[1, 0], T_last[0, 0]))
    return {
        "distance_traveled_m": distance,
        "final_position_error_m": error,
        "final_error_percent": 100.0 * error / distance if distance > 0 else None,
        "ate_rmse_m": float(np.sqrt(np.mean(np.sum(scan_errors**2, axis=1)))) if len(scan_errors) else None,
        "final_sigma_xy_m": solution.sigma_xy_m(last),
        "final_sigma_xyz_m": sigma_xyz,
        "final_sigma_yaw_deg": float(np.degrees(np.sqrt(C[3, 3]))),
        "final_error_over_sigma": error / sigma_xyz if sigma_xyz > 0 else None,
        "final_yaw_error_deg": float(np.degrees(wrap_angle(solution.yaw(last) - true_yaw))),
    }


def error_growth_table(solution: Any, stations: Sequence[str], truth: Truth) -> dict[str, FloatArray]:
    """Per parent stop: distance travelled, |estimate - truth| and the marginal's sigma (xyz), m."""
    _check_known(truth, stations)
    return {
        "distance_m": distance_along(stations, truth),
        "error_m": np.array([np.linalg.norm(solution.position(s) - truth.T_world_station[s][:3, 3]) for s in stations]),
        "sigma_m": np.array([np.sqrt(np.trace(solution.covariance(s)[0:3, 0:3])) for s in stations]),
    }


# ----------------------------------------------------------------------------- map accuracy


class MapAccuracy:
    """Distances of the raw scan points to the mesh, summarised scan by scan in fixed memory.

    Nothing per point is kept (the distances of a 75 M-point campaign would be 600 MB): counts, mean,
    RMS and maximum are exact, the 95th percentile comes from a fine histogram, within 3.4e-4 of its
    value (:class:`~cpsgraph.mapping.accuracy.StreamingDistanceStats`).
    """

    def __init__(self, truth: Truth) -> None:
        self.truth = truth
        self._estimate = StreamingDistanceStats()
        self._true_poses = StreamingDistanceStats()

    def add(self, points_world_estimate: FloatArray, points_world_true: FloatArray) -> None:
        if len(points_world_estimate):
            self._estimate.add(self.truth.distance_to_surface(points_world_estimate))
            self._true_poses.add(self.truth.distance_to_surface(points_world_true))

    def figures(self) -> dict[str, float]:
        accuracy = self._estimate.stats()
        floor = self._true_poses.stats()
        return {
            "map_accuracy_mean_m": accuracy["mean_m"],
            "map_accuracy_rms_m": accuracy["rms_m"],
            "map_accuracy_p95_m": accuracy["p95_m"],
            "map_accuracy_max_m": accuracy["max_m"],
            "map_accuracy_true_poses_mean_m": floor["mean_m"],
            "map_accuracy_true_poses_rms_m": floor["rms_m"],
            "map_accuracy_true_poses_p95_m": floor["p95_m"],
            "map_accuracy_measured_on": "raw scan points (before voxelisation), unsigned distance to the scene mesh",
        }
