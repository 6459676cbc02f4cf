"""Coverage of target surfaces by a map: the share of their area with a map point within a radius.

The target surfaces are triangles of a mesh (world frame).  They are sampled uniformly by area
(``sample_surfaces``: every triangle gets ``ceil(area / spacing^2)`` points, each carrying an equal
share of its triangle's area), and a sample counts as covered when a point of the map lies within
``radius_m`` of it.  Scans can be added one at a time (``CoverageAccumulator``), so a run never
needs every scan's points in memory at once.

The planner (``cpsgraph plan``) and every ``cpsgraph run`` of a mapping config use these same
functions, so planned and achieved coverage are measured on the same terms.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from cpsgraph.errors import MappingError
from cpsgraph.geometry import FloatArray

COVERAGE_RADIUS_M = 0.1  # issue 11: "a map point within 0.1 m"


def triangle_areas(corners_xyz: FloatArray) -> FloatArray:
    """Areas (F,) of triangles given as corners (F, 3, 3)."""
    return 0.5 * np.linalg.norm(
        np.cross(corners_xyz[:, 1] - corners_xyz[:, 0], corners_xyz[:, 2] - corners_xyz[:, 0]), axis=1
    )


def sample_surfaces(
    corners_xyz: FloatArray, spacing_m: float, seed: int = 0
) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Area-uniform samples of triangles (F, 3, 3): points (N, 3), area weights (N,) m^2, triangle index (N,).

    Seeded (the same triangles give the same samples), so planner and run integrate over one set.
    """
    if spacing_m <= 0:
        raise MappingError(f"coverage sample spacing must be > 0, got {spacing_m}")
    corners_xyz = np.asarray(corners_xyz, float).reshape(-1, 3, 3)
    areas = triangle_areas(corners_xyz)
    keep = np.flatnonzero(areas > 0)
    counts = np.ceil(areas[keep] / spacing_m**2).astype(np.int64)
    tri = np.repeat(keep, counts)
    rng = np.random.default_rng(seed)
    u, v = rng.random(len(tri)), rng.random(len(tri))
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a, b, c = corners_xyz[tri, 0], corners_xyz[tri, 1], corners_xyz[tri, 2]
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    weights = np.repeat(areas[keep] / counts, counts)
    return points, weights, tri


class CoverageAccumulator:
    """Covered samples, updated scan by scan: ``add(points)`` then ``fraction``."""

    def __init__(self, samples_xyz: FloatArray, weights_m2: FloatArray, radius_m: float = COVERAGE_RADIUS_M) -> None:
        self.samples_xyz = np.asarray(samples_xyz, float).reshape(-1, 3)
        self.weights_m2 = np.asarray(weights_m2, float)
        if len(self.samples_xyz) == 0 or self.weights_m2.sum() <= 0:
            raise MappingError("coverage: no target surface to cover (no samples)")
        self.radius_m = radius_m
        self.covered = np.zeros(len(self.samples_xyz), bool)

    def add(self, points_world_xyz: FloatArray) -> None:
        points = np.asarray(points_world_xyz, float).reshape(-1, 3)
        todo = np.flatnonzero(~self.covered)
        if len(points) == 0 or len(todo) == 0:
            return
        # a tree per scan, built unbalanced and uncompacted: the same neighbours (exact queries), built in
        # 35 ms instead of 82 ms for a 260 k-point scan (the indoor hall's; its queries 44 ms either way)
        tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
        distance, _ = tree.query(self.samples_xyz[todo], k=1, distance_upper_bound=self.radius_m)
        self.covered[todo[np.isfinite(distance)]] = True

    @property
    def fraction(self) -> float:
        return float(self.weights_m2[self.covered].sum() / self.weights_m2.sum())

    @property
    def area_m2(self) -> float:
        return float(self.weights_m2.sum())


def coverage_fraction(
    samples_xyz: FloatArray, weights_m2: FloatArray, map_points_xyz: FloatArray, radius_m: float = COVERAGE_RADIUS_M
) -> float:
    """Share of the sampled area with a map point within ``radius_m``."""
    acc = CoverageAccumulator(samples_xyz, weights_m2, radius_m)
    acc.add(map_points_xyz)
    return acc.fraction
