"""Map accuracy: distances from map points to the true scene surfaces (a triangle mesh).

:class:`MeshDistance` is the product's point-to-mesh distance (the simulator's raycaster uses it
too, so a map evaluated from ``truth/scene.ply`` and one evaluated inside a simulation agree to the
last bit).
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

import numpy as np

from cpsgraph._open3d import import_open3d
from cpsgraph.errors import MappingError
from cpsgraph.geometry import FloatArray
from cpsgraph.mapping.nearest_grid import NearestTriangleGrid

logger = logging.getLogger(__name__)

DISTANCE_MAX_EDGE_M = 1.0  # thin triangles longer than this are bisected (see MeshDistance)


class SurfaceDistance(Protocol):
    """Anything that gives unsigned distances from points to the reference surfaces (a mesh raycaster)."""

    def distance_to_surface(self, points_xyz: FloatArray) -> FloatArray: ...


class MeshDistance:
    """Unsigned point-to-mesh distances, exact in float64.

    Open3D finds the nearest triangle (``compute_closest_points``, float32, in a frame centred on
    the mesh); the distance to it is then computed in float64 here.  Open3D's own float32
    ``compute_distance`` is off by up to ~5 mm on long, thin triangles (a 48 x 0.6 m box face), as
    large as the scanner noise; and it picks the wrong (neighbouring) triangle by millimetres near
    the edges of long thin triangles, so those are bisected first, which keeps its error at the
    micrometre level.  (Cracks from the non-conforming split do not matter for distances.)

    The float64 distance to the chosen triangle: where Open3D's closest point lies inside it, more than
    ``INTERIOR_MARGIN_M`` (plus float32's reach at the batch's size) from its edges, the closest point is
    the projection on its plane and the distance is ``|n . p - n . a|`` (unit normal, float64); only the
    others (within a millimetre of an edge or a vertex: 0.5 % of a scan of the indoor hall) go through
    :func:`point_triangle_distance`'s Voronoi regions.  Same triangle, same distance: equal to the full
    computation to float64 rounding (tested to 1e-9 m), at about a fifth of its cost (measured: 0.74 s
    per million points for the full one on the indoor hall).

    Open3D's search itself is skipped where :class:`~cpsgraph.mapping.nearest_grid.NearestTriangleGrid`
    proves which triangle and branch it would take (95 % of the hall's points: 0.22 against 0.58 us a
    point, tested bit for bit against the Open3D path).
    """

    INTERIOR_MARGIN_M = 1e-3  # far beyond float32's error in Open3D's barycentrics (~1e-6 m at 20 m)
    FLOAT32_REACH = 1e-5  # and 1e-5 of the batch's distance from the mesh centre (float32: 6e-8 relative)
    GRID_MIN_POINTS = 50_000  # smaller batches (the simulator's clearance checks) never build the grid

    def __init__(self, vertices_xyz: FloatArray, triangles: np.ndarray) -> None:
        vertices = np.asarray(vertices_xyz, dtype=np.float64).reshape(-1, 3)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(triangles) == 0:
            raise MappingError("cannot measure distances to an empty mesh (0 triangles)")
        o3d = import_open3d()
        self._o3c = o3d.core
        self._origin_xyz = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self._corners_xyz = subdivide_thin_triangles(vertices[triangles], DISTANCE_MAX_EDGE_M)
        self._planes = _TrianglePlanes(self._corners_xyz - self._origin_xyz)
        self._scene = o3d.t.geometry.RaycastingScene()
        flat = (self._corners_xyz.reshape(-1, 3) - self._origin_xyz).astype(np.float32)
        self._scene.add_triangles(
            self._o3c.Tensor(flat), self._o3c.Tensor(np.arange(len(flat), dtype=np.uint32).reshape(-1, 3))
        )
        self._grid: NearestTriangleGrid | None = None
        logger.debug("distance scene: %d -> %d triangles", len(triangles), len(self._corners_xyz))

    @classmethod
    def from_mesh(cls, mesh: Any) -> MeshDistance:
        """From a legacy ``open3d.geometry.TriangleMesh``."""
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.triangles))

    def distance_to_surface(self, points_xyz: FloatArray) -> FloatArray:
        """Unsigned distance (m) of each point to the nearest surface, shape (N,).

        Points whose nearest triangle and branch the candidate grid certifies
        (:mod:`cpsgraph.mapping.nearest_grid`) get the plane distance directly; the others go through
        Open3D.  Both give the same bits: the grid only skips Open3D's search where its answer is proven."""
        points = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.empty(0)
        centred = points - self._origin_xyz
        reach_m = max(float(centred.max()), -float(centred.min()))  # max |coordinate|, no |.| array
        margin_m = self.INTERIOR_MARGIN_M + self.FLOAT32_REACH * reach_m
        grid = self._candidate_grid() if len(points) >= self.GRID_MIN_POINTS else None
        if grid is None:
            return self._open3d_distance(points, centred, margin_m)
        slack_m = self.FLOAT32_REACH * reach_m  # float32's reach in Open3D's search and barycentrics
        ids = grid.certified(centred, margin_m, slack_m, 2.0 * slack_m)
        sure = ids >= 0
        distances = np.empty(len(points))
        distances[sure] = self._planes.distance(centred[sure], ids[sure])
        rest = np.flatnonzero(~sure)
        distances[rest] = self._open3d_distance(points[rest], centred[rest], margin_m)
        return distances

    def _open3d_distance(self, points: FloatArray, centred: FloatArray, margin_m: float) -> FloatArray:
        """Open3D's nearest triangle, then the float64 distance to it (see the class)."""
        if len(points) == 0:
            return np.empty(0)
        centred32 = centred.astype(np.float32)  # kept alive here: from_numpy shares it (Tensor() copied it again)
        found = self._scene.compute_closest_points(self._o3c.Tensor.from_numpy(centred32))
        triangle_ids = found["primitive_ids"].numpy().astype(np.int64)
        inside = self._planes.inside(triangle_ids, found["primitive_uvs"].numpy(), margin_m)
        distances = self._planes.distance(centred, triangle_ids)
        near_edge = np.flatnonzero(~inside)
        corners = self._corners_xyz[triangle_ids[near_edge]]  # (M, 3 corners, 3)
        distances[near_edge] = point_triangle_distance(points[near_edge], corners[:, 0], corners[:, 1], corners[:, 2])
        return distances

    def _candidate_grid(self) -> NearestTriangleGrid:
        """Built on the first large batch; certifies batches reaching up to twice the mesh's reach."""
        if self._grid is None:
            centred_corners = self._corners_xyz - self._origin_xyz
            reach_m = float(np.abs(centred_corners).max()) + NearestTriangleGrid.PAD_M
            gap_m = 2.0 * self.FLOAT32_REACH * 2.0 * reach_m  # twice float32's reach at twice the mesh's size
            self._grid = NearestTriangleGrid(
                centred_corners, self._nearest_upper_bound, gap_m, self.INTERIOR_MARGIN_M + gap_m
            )
        return self._grid

    def _nearest_upper_bound(self, centred_xyz: FloatArray) -> FloatArray:
        """Exact float64 distance to the triangle Open3D finds nearest (>= the true nearest distance)."""
        found = self._scene.compute_closest_points(self._o3c.Tensor(centred_xyz.astype(np.float32)))
        corners = self._corners_xyz[found["primitive_ids"].numpy().astype(np.int64)] - self._origin_xyz
        return point_triangle_distance(centred_xyz, corners[:, 0], corners[:, 1], corners[:, 2])


class _TrianglePlanes:
    """Per triangle (corners (F, 3, 3), centred): unit normal, plane offset, and the three altitudes
    (to turn Open3D's barycentrics into metres from each edge)."""

    def __init__(self, corners_xyz: FloatArray) -> None:
        a, b, c = corners_xyz[:, 0], corners_xyz[:, 1], corners_xyz[:, 2]
        cross = np.cross(b - a, c - a)
        double_area = np.linalg.norm(cross, axis=1)
        degenerate = double_area <= 0.0
        self.normal = cross / np.where(degenerate, 1.0, double_area)[:, None]
        self.offset = np.einsum("ij,ij->i", self.normal, a)
        with np.errstate(divide="ignore", invalid="ignore"):
            # altitude onto the edge opposite each corner: double area / that edge's length
            self.altitude = np.stack(
                [
                    double_area / np.linalg.norm(c - b, axis=1),
                    double_area / np.linalg.norm(a - c, axis=1),
                    double_area / np.linalg.norm(b - a, axis=1),
                ],
                axis=1,
            )
        self.altitude[degenerate] = 0.0  # never "inside": the full computation handles them

    def inside(self, ids: np.ndarray, uvs: np.ndarray, margin_m: float) -> np.ndarray:
        """Whether a closest point with barycentrics ``uvs`` (weights of corners 1 and 2) lies in its
        triangle more than ``margin_m`` from every edge."""
        u, v = uvs[:, 0].astype(np.float64), uvs[:, 1].astype(np.float64)
        h = self.altitude[ids]
        return ((1.0 - u - v) * h[:, 0] > margin_m) & (u * h[:, 1] > margin_m) & (v * h[:, 2] > margin_m)

    def distance(self, centred_xyz: FloatArray, ids: np.ndarray) -> FloatArray:
        """``|n . p - offset|``: the distance to each triangle's plane."""
        return np.abs(np.einsum("ij,ij->i", self.normal[ids], centred_xyz) - self.offset[ids])


def distance_stats(distances_m: FloatArray) -> dict[str, float]:
    """``mean_m``, ``rms_m``, ``p95_m``, ``max_m`` of unsigned distances."""
    d = np.asarray(distances_m)
    if len(d) == 0:
        raise MappingError("map accuracy of an empty cloud")
    return {
        "mean_m": float(np.mean(d)),
        "rms_m": float(np.sqrt(np.mean(np.square(d, dtype=np.float64)))),
        "p95_m": float(np.percentile(d, 95.0)),
        "max_m": float(np.max(d)),
    }


class StreamingDistanceStats:
    """:func:`distance_stats` of distances given in batches, in fixed memory (~280 kB, whatever the count).

    ``count``, ``mean_m``, ``rms_m`` and ``max_m`` are exact (float64 running sums and maximum: equal to
    the in-memory figures up to float64 summation rounding, ~1e-15 relative).  ``p95_m`` (any percentile)
    is approximate: distances are counted in a histogram of logarithmic bins, ``BINS_PER_OCTAVE`` per
    factor of 2 from ``MIN_M`` (1 um) to ~17 km (34 octaves; below 1 um one bin, above 17 km one bin),
    and the two order statistics that ``np.percentile`` interpolates between are each replaced by their
    bin's geometric centre, clipped to the exact minimum and maximum.  Error against ``np.percentile``:
    at most ``2^(1/2048) - 1 = 3.4e-4`` of the value, +0.5 um for values under 1 um (tested in
    ``tests/test_evaluation_stream.py``): 0.01 mm on a 30 mm p95.
    """

    MIN_M = 1e-6
    BINS_PER_OCTAVE = 1024
    OCTAVES = 34
    RELATIVE_TOLERANCE = 2.0 ** (0.5 / BINS_PER_OCTAVE) - 1.0
    ABSOLUTE_TOLERANCE_M = 0.5 * MIN_M

    def __init__(self) -> None:
        self.count = 0
        self._sum = 0.0
        self._sum_sq = 0.0
        self._min = np.inf
        self._max = -np.inf
        self._bins = np.zeros(self.OCTAVES * self.BINS_PER_OCTAVE + 2, np.int64)  # underflow, bins, overflow

    def add(self, distances_m: FloatArray) -> None:
        d = np.asarray(distances_m, dtype=np.float64).reshape(-1)
        if len(d) == 0:
            return
        if not np.all(np.isfinite(d)) or d.min() < 0.0:
            raise MappingError("distances must be finite and >= 0")
        self.count += len(d)
        self._sum += float(np.sum(d))
        self._sum_sq += float(np.dot(d, d))
        self._min, self._max = min(self._min, float(d.min())), max(self._max, float(d.max()))
        with np.errstate(divide="ignore"):
            octave = np.log2(d / self.MIN_M)  # -inf for 0: the underflow bin
        index = np.clip(np.floor(octave * self.BINS_PER_OCTAVE), -1, len(self._bins) - 2).astype(np.int64) + 1
        self._bins += np.bincount(index, minlength=len(self._bins))

    def percentile(self, q: float) -> float:
        """``np.percentile(all distances, q)`` (linear interpolation) within the tolerance above."""
        if self.count == 0:
            raise MappingError("map accuracy of an empty cloud")
        rank = (self.count - 1) * q / 100.0
        below = int(np.floor(rank))
        cumulative = np.cumsum(self._bins)

        def order_statistic(j: int) -> float:  # the j-th smallest (0-based), as its bin's centre
            b = int(np.searchsorted(cumulative, j + 1))
            if b == 0:
                centre = 0.5 * self.MIN_M
            elif b == len(self._bins) - 1:
                centre = self._max
            else:
                centre = self.MIN_M * 2.0 ** ((b - 1 + 0.5) / self.BINS_PER_OCTAVE)
            return min(max(centre, self._min), self._max)

        low = order_statistic(below)
        high = order_statistic(min(below + 1, self.count - 1))
        return low + (rank - below) * (high - low)

    def stats(self) -> dict[str, float]:
        """The keys of :func:`distance_stats`."""
        if self.count == 0:
            raise MappingError("map accuracy of an empty cloud")
        return {
            "mean_m": self._sum / self.count,
            "rms_m": float(np.sqrt(self._sum_sq / self.count)),
            "p95_m": self.percentile(95.0),
            "max_m": self._max,
        }


def map_accuracy(points_world_xyz: FloatArray, raycaster: SurfaceDistance) -> dict[str, float]:
    """Cloud-to-mesh distance statistics (m): ``mean_m``, ``rms_m``, ``p95_m``, ``max_m``, ``n_points``.

    With true poses the distances are the range noise projected on the surface normal, so the
    noise floor is ``rms_m = range_sigma_m * sqrt(mean(cos(incidence)^2))`` (<= ``range_sigma_m``);
    pose errors add to it.  Unsigned distances: ``mean_m`` is biased up by noise (~0.8 sigma).
    """
    points = np.asarray(points_world_xyz, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise MappingError("map accuracy of an empty cloud")
    distances_m = raycaster.distance_to_surface(points)
    return {
        "mean_m": float(np.mean(distances_m)),
        "rms_m": float(np.sqrt(np.mean(distances_m**2))),
        "p95_m": float(np.percentile(distances_m, 95.0)),
        "max_m": float(np.max(distances_m)),
        "n_points": int(len(points)),
    }


def subdivide_thin_triangles(corners_xyz: FloatArray, max_edge_m: float, max_aspect: float = 4.0) -> FloatArray:
    """Bisect triangles (F, 3 corners, 3) at their longest edge while that edge is longer than
    ``max_edge_m`` and the triangle is thin (longest edge / its altitude > ``max_aspect``; a right
    isosceles triangle has 2, and keeps it when bisected)."""
    done, todo = [], np.asarray(corners_xyz, dtype=np.float64)
    while len(todo):
        edges = np.stack([todo[:, 1] - todo[:, 0], todo[:, 2] - todo[:, 1], todo[:, 0] - todo[:, 2]], axis=1)
        lengths = np.linalg.norm(edges, axis=2)
        longest = lengths.max(axis=1)
        double_area = np.linalg.norm(np.cross(edges[:, 0], edges[:, 1]), axis=1)
        long = (longest > max_edge_m) & (longest**2 > max_aspect * np.maximum(double_area, 1e-300))
        done.append(todo[~long])
        tri, k = todo[long], np.argmax(lengths[long], axis=1)
        # Rotate corners so the longest edge is corner0 -> corner1, then split it.
        order = (np.arange(3)[None, :] + k[:, None]) % 3
        tri = np.take_along_axis(tri, order[:, :, None], axis=1)
        mid = 0.5 * (tri[:, 0] + tri[:, 1])
        todo = np.concatenate(
            [np.stack([tri[:, 0], mid, tri[:, 2]], axis=1), np.stack([mid, tri[:, 1], tri[:, 2]], axis=1)]
        )
    return np.concatenate(done)


def point_triangle_distance(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """Exact float64 distance of points p (N, 3) to triangles (a, b, c) (each (N, 3)).

    Closest point by Voronoi regions (Ericson, Real-Time Collision Detection, 5.1.5), vectorised.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_face, w_face = vb / denom, vc / denom
        closest = a + v_face[:, None] * ab + w_face[:, None] * ac  # interior (default)
        t_ab, t_ac = d1 / (d1 - d3), d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        regions = [  # later entries win: same precedence as Ericson's early returns, reversed
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + t_bc[:, None] * (c - b)),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[:, None] * ac),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[:, None] * ab),
            ((d6 >= 0) & (d5 <= d6), c),
            ((d3 >= 0) & (d4 <= d3), b),
            ((d1 <= 0) & (d2 <= 0), a),
        ]
    for mask, point in regions:
        closest = np.where(mask[:, None], point, closest)
    return np.linalg.norm(p - closest, axis=1)


def _dot(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("ij,ij->i", u, v)
