"""The candidate grid (mapping/nearest_grid.py) gives MeshDistance the same bits as Open3D's search.

The reference is the Open3D path alone (a MeshDistance that never builds the grid) and, for a
sample, the brute-force minimum over every original triangle of the scene."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from cpsgraph._open3d import import_open3d
from cpsgraph.mapping import scan_to_world
from cpsgraph.mapping.accuracy import MeshDistance, point_triangle_distance
from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.scan import simulate_scan
from cpsgraph.sim.scene import SceneRaycaster, build_scene_mesh, load_scene

DATASETS = Path(__file__).resolve().parents[1] / "datasets"


@pytest.fixture(scope="module")
def hall_mesh():  # noqa: ANN201 - an open3d TriangleMesh
    scene, terrain = load_scene(DATASETS / "indoor_hall.yaml")
    return build_scene_mesh(scene, terrain)


def _open3d_only(mesh) -> MeshDistance:  # noqa: ANN001
    reference = MeshDistance.from_mesh(mesh)
    reference.GRID_MIN_POINTS = 1 << 62  # never builds the grid: Open3D for every point
    return reference


def _gridded(mesh) -> MeshDistance:  # noqa: ANN001
    distance = MeshDistance.from_mesh(mesh)
    distance.GRID_MIN_POINTS = 0
    return distance


def _hall_points(mesh, rng: np.random.Generator) -> tuple[np.ndarray, int]:  # noqa: ANN001
    """A simulated scan of the hall (1 cm range noise) placed with its true pose and with a pose
    5 cm / 0.3 deg off, points on every vertex and edge midpoint, and points anywhere in and around the
    hall; and the number of scan points (first in the array)."""
    config = LaserScannerConfig.model_validate(dict(range_sigma_m=0.01, decimation=2, mount_xyz_m=(0.2, -0.1, 0.8)))
    T = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, -0.05, 0.04), gtsam.Point3(12.0, 4.0, 0.3)).matrix()
    scan = simulate_scan(SceneRaycaster(mesh), T, config, rng)
    T_off = T @ gtsam.Pose3(gtsam.Rot3.Ypr(0.005, 0.0, 0.0), gtsam.Point3(0.05, -0.03, 0.02)).matrix()
    true_points = scan_to_world(scan.points_scanner_xyz, T, config.T_body_scanner)
    off_points = scan_to_world(scan.points_scanner_xyz, T_off, config.T_body_scanner)
    vertices = np.asarray(mesh.vertices)
    corners = vertices[np.asarray(mesh.triangles)]
    midpoints = 0.5 * (corners + np.roll(corners, 1, axis=1)).reshape(-1, 3)
    lo, hi = vertices.min(axis=0) - 1.0, vertices.max(axis=0) + 1.0
    anywhere = rng.uniform(lo, hi, (20_000, 3))
    return np.vstack([true_points, off_points, vertices, midpoints, anywhere]), len(true_points)


def test_the_grid_gives_open3d_s_bits_on_the_hall(hall_mesh) -> None:  # noqa: ANN001
    rng = np.random.default_rng(7)
    points, n_scan = _hall_points(hall_mesh, rng)
    assert n_scan > 50_000
    gridded, reference = _gridded(hall_mesh), _open3d_only(hall_mesh)
    for batch in np.array_split(points, 3):  # later batches reuse the cells of the first
        np.testing.assert_array_equal(gridded.distance_to_surface(batch), reference.distance_to_surface(batch))
    # The grid did the work: most scan points certified (the hall's own run: 94-95 %).
    scan = points[:n_scan]
    centred = scan - gridded._origin_xyz
    reach_m = float(np.abs(centred).max())
    slack_m = MeshDistance.FLOAT32_REACH * reach_m
    ids = gridded._grid.certified(centred, MeshDistance.INTERIOR_MARGIN_M + slack_m, slack_m, 2 * slack_m)
    assert 0.85 < np.mean(ids >= 0) < 1.0


def test_the_grid_distances_are_the_nearest_of_all_triangles(hall_mesh) -> None:  # noqa: ANN001
    """Independent of Open3D: the brute-force minimum over the 408 original triangles."""
    rng = np.random.default_rng(8)
    points, _ = _hall_points(hall_mesh, rng)
    points = points[rng.choice(len(points), 3000, replace=False)]
    got = _gridded(hall_mesh).distance_to_surface(points)
    corners = np.asarray(hall_mesh.vertices)[np.asarray(hall_mesh.triangles)]
    best = np.full(len(points), np.inf)
    for a, b, c in corners:
        tiled = [np.broadcast_to(corner, points.shape) for corner in (a, b, c)]
        best = np.minimum(best, point_triangle_distance(points, *tiled))
    np.testing.assert_allclose(got, best, rtol=0, atol=2e-5)


def test_far_batches_and_degenerate_triangles_keep_open3d_s_bits() -> None:
    """A thin box at UTM-sized coordinates with a zero-area triangle on one face; a batch with a point
    1 km away (its float32 reach exceeds what the grid's lists prove: all of it goes to Open3D)."""
    o3d = import_open3d()
    offset = np.array([500_000.0, 4_000_000.0, 250.0])
    mesh = o3d.geometry.TriangleMesh.create_box(48.0, 0.6, 3.0)
    vertices = np.asarray(mesh.vertices) + offset
    triangles = np.vstack([np.asarray(mesh.triangles), [[0, 1, 1]]])  # a degenerate sliver on an edge
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    rng = np.random.default_rng(9)
    near = offset + rng.uniform([-0.3, -0.3, -0.3], [48.3, 0.9, 3.3], (30_000, 3))
    far = np.vstack([near[:5000], offset + [1000.0, 0.0, 0.0]])
    gridded, reference = _gridded(mesh), _open3d_only(mesh)
    for batch in (near, far):
        np.testing.assert_array_equal(gridded.distance_to_surface(batch), reference.distance_to_surface(batch))
    assert gridded._grid is not None


def test_points_near_an_open_edge_keep_open3d_s_bits() -> None:
    """One free-standing triangle: cells along its open edges have one candidate, and points there
    within the interior margin of an edge take the edge branch (as in Open3D's path), not the plane."""
    o3d = import_open3d()
    vertices = np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [1.0, 5.0, 0.3]])
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector([[0, 1, 2]]))
    rng = np.random.default_rng(10)
    t = rng.random(60_000)
    a, b = vertices[[0, 1, 2]], vertices[[1, 2, 0]]
    edge = rng.integers(0, 3, len(t))
    on_edge = a[edge] + t[:, None] * (b[edge] - a[edge])
    inward = vertices.mean(axis=0) - on_edge
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    points = on_edge + rng.uniform(-2e-3, 2e-3, len(t))[:, None] * inward + rng.normal(0.0, 0.01, (len(t), 3))
    gridded, reference = _gridded(mesh), _open3d_only(mesh)
    np.testing.assert_array_equal(gridded.distance_to_surface(points), reference.distance_to_surface(points))
