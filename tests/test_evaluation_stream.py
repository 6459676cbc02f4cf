"""Streamed map-accuracy figures (fixed memory) against the in-memory computation on the same distances."""

from __future__ import annotations

import numpy as np
import pytest

from cpsgraph._open3d import import_open3d
from cpsgraph.errors import MappingError
from cpsgraph.evaluation import MapAccuracy, Truth
from cpsgraph.mapping.accuracy import MeshDistance, StreamingDistanceStats, distance_stats

TOL = StreamingDistanceStats.RELATIVE_TOLERANCE


def _distances(seed: int, n: int) -> np.ndarray:
    """Scanner-like unsigned distances (lognormal around 8 mm) with exact zeros, sub-micrometre ones and outliers."""
    rng = np.random.default_rng(seed)
    d = rng.lognormal(np.log(0.008), 0.8, n)
    d[rng.integers(0, n, 20)] = 0.0
    d[rng.integers(0, n, 20)] = rng.uniform(0.0, 1e-6, 20)
    d[rng.integers(0, n, 5)] = rng.uniform(1.0, 30.0, 5)
    return d


def test_streamed_stats_match_in_memory_exact_and_within_the_stated_percentile_tolerance() -> None:
    d = _distances(1, 200_001)
    stats = StreamingDistanceStats()
    for chunk in np.array_split(d, [1, 7, 5000, 5001, 120_000]):  # uneven batches, one of a single value
        stats.add(chunk)
    reference = distance_stats(d)
    got = stats.stats()
    assert stats.count == len(d)
    for key in ("mean_m", "rms_m", "max_m"):  # exact up to float64 summation order
        np.testing.assert_allclose(got[key], reference[key], rtol=1e-12)
    errors = []
    for q in (0.0, 0.01, 5.0, 50.0, 95.0, 99.9, 100.0):
        exact = float(np.percentile(d, q))
        approx = stats.percentile(q)
        assert abs(approx - exact) <= TOL * exact + StreamingDistanceStats.ABSOLUTE_TOLERANCE_M, (q, approx, exact)
        if exact > 1e-5:  # the relative part of the bound
            errors.append(abs(approx - exact) / exact)
    assert got["p95_m"] == stats.percentile(95.0)
    assert 0.0 < max(errors) < TOL  # binned (not exact), and within the bound


def test_streamed_stats_memory_does_not_grow_with_the_count() -> None:
    stats = StreamingDistanceStats()
    stats.add(_distances(2, 1000))
    before = stats._bins.nbytes
    for seed in range(3, 8):
        stats.add(_distances(seed, 100_000))
    assert stats._bins.nbytes == before < 300_000 and stats.count == 501_000


def test_streamed_stats_reject_what_is_not_a_distance() -> None:
    stats = StreamingDistanceStats()
    with pytest.raises(MappingError, match="empty"):
        stats.stats()
    with pytest.raises(MappingError, match="finite and >= 0"):
        stats.add(np.array([0.1, -0.01]))
    with pytest.raises(MappingError, match="finite and >= 0"):
        stats.add(np.array([np.nan]))


def test_map_accuracy_streamed_scan_by_scan_equals_the_figures_of_all_distances_at_once() -> None:
    o3d = import_open3d()
    mesh = o3d.geometry.TriangleMesh.create_box(8.0, 6.0, 3.0)  # a room: distances to its walls
    truth = Truth({}, {}, mesh)
    rng = np.random.default_rng(9)
    accuracy = MapAccuracy(truth)
    estimated, true = [], []
    for _ in range(4):  # four "scans": points on the walls, with noise; the estimate also shifted
        on_wall = rng.uniform([0, 0, 0], [8, 6, 3], (3000, 3))
        on_wall[np.arange(3000), rng.integers(0, 3, 3000)] = 0.0
        points_true = on_wall + rng.normal(0.0, 0.01, on_wall.shape)
        points_estimate = points_true + [0.02, -0.01, 0.005]
        accuracy.add(points_estimate, points_true)
        estimated.append(points_estimate)
        true.append(points_true)
    figures = accuracy.figures()
    distance = MeshDistance.from_mesh(mesh)  # the in-memory computation, as before streaming
    reference = distance_stats(distance.distance_to_surface(np.vstack(estimated)))
    floor = distance_stats(distance.distance_to_surface(np.vstack(true)))
    for key in ("mean_m", "rms_m", "max_m"):
        np.testing.assert_allclose(figures[f"map_accuracy_{key}"], reference[key], rtol=1e-12)
    for key in ("mean_m", "rms_m"):
        np.testing.assert_allclose(figures[f"map_accuracy_true_poses_{key}"], floor[key], rtol=1e-12)
    np.testing.assert_allclose(figures["map_accuracy_p95_m"], reference["p95_m"], rtol=TOL, atol=5e-7)
    np.testing.assert_allclose(figures["map_accuracy_true_poses_p95_m"], floor["p95_m"], rtol=TOL, atol=5e-7)
    assert figures["map_accuracy_rms_m"] > 1.5 * figures["map_accuracy_true_poses_rms_m"]  # the shift shows


def _brute_force_distance(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """The exact distance to the nearest of ALL triangles (no search structure): the independent reference."""
    from cpsgraph.mapping.accuracy import point_triangle_distance

    best = np.full(len(points), np.inf)
    for a, b, c in corners:
        n = len(points)
        tiled = [np.tile(corner, (n, 1)) for corner in (a, b, c)]
        best = np.minimum(best, point_triangle_distance(points, *tiled))
    return best


def test_mesh_distance_equals_the_full_computation_and_the_brute_force() -> None:
    """The plane shortcut (Open3D's closest point inside its triangle) against today's full Voronoi
    computation on the same triangles (float64 rounding: 1e-9 m) and against the brute-force minimum
    over every triangle (Open3D's float32 choice of triangle: micrometres); points on faces, along
    edges and at corners, inside and outside a long thin box, at UTM-sized coordinates."""
    from cpsgraph.mapping.accuracy import point_triangle_distance

    o3d = import_open3d()
    offset = np.array([500_000.0, 4_000_000.0, 250.0])
    mesh = o3d.geometry.TriangleMesh.create_box(48.0, 0.6, 3.0)  # the thin faces that need bisecting
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) + offset)
    rng = np.random.default_rng(4)
    corners_box = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)]
    on_faces = corners_box[rng.integers(0, 12, 4000)]
    u, v = rng.random((2, 4000))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = on_faces[:, 0], on_faces[:, 1], on_faces[:, 2]
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    points = points + rng.normal(0.0, 0.02, points.shape)  # scanner-like noise both sides of the surfaces
    edges = corners_box[rng.integers(0, 12, 1000), 0] + rng.normal(0.0, 0.003, (1000, 3))  # at the corners
    points = np.vstack([points, edges, offset + rng.uniform([-5, -5, -5], [53, 5, 8], (1000, 3))])

    distance = MeshDistance.from_mesh(mesh)
    got = distance.distance_to_surface(points)
    centred = points - distance._origin_xyz
    found = distance._scene.compute_closest_points(distance._o3c.Tensor(centred.astype(np.float32)))
    ids = found["primitive_ids"].numpy().astype(np.int64)
    inside = distance._planes.inside(ids, found["primitive_uvs"].numpy(), MeshDistance.INTERIOR_MARGIN_M)
    assert 0.5 < inside.mean() < 0.99  # both paths taken
    tri = distance._corners_xyz[ids]
    full = point_triangle_distance(points, tri[:, 0], tri[:, 1], tri[:, 2])  # today's computation
    np.testing.assert_allclose(got, full, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got, _brute_force_distance(points, corners_box), rtol=0, atol=2e-5)
