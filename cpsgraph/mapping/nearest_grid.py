"""A candidate grid that names the nearest triangle of most query points without Open3D.

:class:`~cpsgraph.mapping.accuracy.MeshDistance` asks Open3D for the nearest triangle of each point
(float32) and then measures the distance to it in float64.  Open3D's query was the largest part of
the indoor run (9-10 s of CPU for its 12 M points).  This grid finds, for most points, the triangle
Open3D would pick *and* the branch (plane or edge) :class:`MeshDistance` would take, with a proof,
so the distance is bit for bit the one the Open3D path gives; every other point goes to Open3D.

The proof, per cell of side ``h`` (centre ``c``, half-diagonal ``r``):

* ``U`` is an exact float64 distance from ``c`` to some triangle, so no point of the cell is farther
  than ``U + r`` from its nearest triangle;
* a triangle more than ``R = U + 2 r + gap`` from ``c`` is more than ``U + r + gap`` from every point of
  the cell: more than ``gap`` farther than the nearest.  The cell's candidates are the triangles whose
  bounding box lies within ``R`` of ``c`` and whose lower bound (below) is within ``R``: a superset of
  the triangles that can be nearest, or within ``gap`` of it;
* per point and candidate, a lower bound of the distance, exact when the point's projection lies in
  the triangle: ``sqrt(s^2 + max(0, -min_k e_k)^2)`` (``s``: distance to the plane; ``e_k``: in-plane
  distances to the three edge lines, positive inside);
* a point is *certified* when its best candidate's projection lies inside by more than the
  interior margin plus ``slack`` (so Open3D's float32 barycentrics also say "inside"), and every other
  candidate's lower bound exceeds the best's distance by more than ``gap`` (so Open3D's float32
  search, off by less than ``gap / 2`` per distance, picks the same triangle).  Its distance is then
  the plane distance, exactly as :class:`MeshDistance` computes it.

Cells are computed on first use (the hall's 24 scans touch ~5 % of the cells of its bounding box) and kept.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from cpsgraph.geometry import FloatArray

_UNKNOWN, _FALLBACK = -1, -2


class NearestTriangleGrid:
    """Certified nearest triangles of points near a triangle mesh (corners (F, 3, 3), centred frame).

    ``upper_bound(centres)``: an exact float64 distance from each centre to some triangle (any
    triangle; the nearest keeps the candidate lists short).  ``gap_m``: the largest gap a query
    may ask for (the lists are built for it); ``clear_m``: the largest margin + slack a query may ask
    for without checking the points of one-candidate cells one by one.

    89 % of the hall's query points lie in cells with one candidate; 3.5 % in cells with more than
    ``MAX_CANDIDATES`` (corners, the fan of thin triangles at a box edge), which go to Open3D."""

    CELL_M = 0.2  # hall, 8 scans: 0.1 m certifies 98 % but computes 3x the cells; 0.2 m 95 %, and is cheaper
    MAX_CELLS = 1 << 24  # the dense cell index (int32): 64 MB at most; coarser cells beyond
    BUCKET_CELLS = 4  # a bucket (the coarse list a cell's candidates are drawn from) is 4 x 4 x 4 cells
    REACH_CELLS = 3  # cells whose candidate reach R exceeds 3 cells (far from every surface) go to Open3D
    PAD_M = 0.25  # points this far outside the mesh's box are still gridded
    MAX_CANDIDATES = 8  # a point's candidates are checked in pairs up to this many; Open3D beyond

    def __init__(
        self,
        corners_xyz: FloatArray,
        upper_bound: Callable[[FloatArray], FloatArray],
        gap_m: float,
        clear_m: float,
    ) -> None:
        corners = np.asarray(corners_xyz, dtype=np.float64)
        self.gap_m = gap_m  # the largest gap the candidate lists prove
        self.clear_m = clear_m  # a one-candidate cell this far inside its triangle needs no check per point
        self._upper_bound = upper_bound
        self._affine = _edge_and_plane_functions(corners)
        self._box_lo, self._box_hi = corners.min(axis=1), corners.max(axis=1)
        self._lock = threading.Lock()  # cells are added on first use: one caller at a time
        lo, hi = corners.reshape(-1, 3).min(axis=0) - self.PAD_M, corners.reshape(-1, 3).max(axis=0) + self.PAD_M
        cell_m = max(self.CELL_M, float(np.cbrt(np.prod(hi - lo) / self.MAX_CELLS)) * 1.01)
        self.cell_m, self._lo = cell_m, lo
        self._shape = np.maximum(np.ceil((hi - lo) / cell_m).astype(np.int64), 1)
        self._row = np.full(int(np.prod(self._shape)), _UNKNOWN, np.int32)  # cell -> candidate row
        self._start, self._count = np.zeros(0, np.int64), np.zeros(0, np.int64)
        self._single, self._clear = np.zeros(0, np.int64), np.zeros(0, bool)  # the one candidate, or -1
        self._candidates = np.zeros(0, np.int64)
        self._bucket_m = cell_m * self.BUCKET_CELLS
        self._reach_max_m = cell_m * self.REACH_CELLS
        bucket_shape = -(-self._shape // self.BUCKET_CELLS)
        self._buckets = _bucket_lists(self._box_lo, self._box_hi, lo, self._bucket_m, self._reach_max_m, bucket_shape)
        self._half_diagonal_m = 0.5 * np.sqrt(3.0) * cell_m * (1.0 + 1e-9) + 1e-12

    def certified(self, centred_xyz: FloatArray, margin_m: float, slack_m: float, gap_m: float) -> np.ndarray:
        """Per point the triangle Open3D picks, when certified (see the module), else -1."""
        ids = np.full(len(centred_xyz), -1, np.int64)
        if gap_m > self.gap_m:  # the lists do not prove so large a gap: Open3D for all
            return ids
        with self._lock:
            self._certified(centred_xyz, margin_m, slack_m, gap_m, ids)
        return ids

    def _certified(
        self, centred_xyz: FloatArray, margin_m: float, slack_m: float, gap_m: float, ids: np.ndarray
    ) -> None:
        cell = self._cells(centred_xyz)
        points = np.flatnonzero(cell >= 0)
        rows = self._row[cell[points]]
        unknown = rows == _UNKNOWN
        if unknown.any():
            self._compute_rows(np.unique(cell[points[unknown]]))
            rows = self._row[cell[points]]
        gridded = rows >= 0
        points, rows = points[gridded], rows[gridded]
        single = self._single[rows]
        clear = self._clear[rows] & (margin_m + slack_m <= self.clear_m)
        ids[points[clear]] = single[clear]
        one = np.flatnonzero((single >= 0) & ~clear)
        inner = _inner(self._affine, centred_xyz[points[one]], single[one])
        sure = one[inner > margin_m + slack_m]
        ids[points[sure]] = single[sure]
        some = np.flatnonzero((single < 0) & (self._count[rows] <= self.MAX_CANDIDATES))
        ids[points[some]] = self._certify(centred_xyz[points[some]], rows[some], margin_m, slack_m, gap_m)

    def _cells(self, centred_xyz: FloatArray) -> np.ndarray:
        """Linear cell index of each point, -1 outside the grid."""
        ijk = np.floor((centred_xyz - self._lo) / self.cell_m).astype(np.int64)
        # Column by column: numpy's reductions over an axis of 3 cost 4x these (measured).
        i, j, k = ijk[:, 0], ijk[:, 1], ijk[:, 2]
        n = self._shape
        within = (i.view(np.uint64) < n[0]) & (j.view(np.uint64) < n[1]) & (k.view(np.uint64) < n[2])  # <0: huge
        return np.where(within, (i * n[1] + j) * n[2] + k, -1)

    def _compute_rows(self, cells: np.ndarray) -> None:
        """Candidate lists of the cells not computed yet."""
        new = cells[self._row[cells] == _UNKNOWN]
        if len(new) == 0:
            return
        ijk = np.stack(np.unravel_index(new, tuple(self._shape)), axis=1)
        centres = self._lo + (ijk + 0.5) * self.cell_m
        reach_m = self._upper_bound(centres) + 2.0 * self._half_diagonal_m + self.gap_m
        near = reach_m <= self._reach_max_m
        self._row[new[~near]] = _FALLBACK
        cell_ids, tri_ids = self._candidate_pairs(centres[near], reach_m[near], ijk[near])
        counts = np.bincount(cell_ids, minlength=int(near.sum()))
        starts = len(self._candidates) + np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._row[new[near]] = np.arange(len(self._start), len(self._start) + len(counts), dtype=np.int32)
        single = np.full(len(counts), -1, np.int64)
        one = counts == 1
        single[one] = tri_ids[starts[one] - len(self._candidates)]
        clear = np.zeros(len(counts), bool)
        inner = _inner(self._affine, centres[near][one], single[one])
        clear[one] = inner - self._half_diagonal_m > self.clear_m
        self._single = np.concatenate([self._single, single])
        self._clear = np.concatenate([self._clear, clear])
        self._start = np.concatenate([self._start, starts])
        self._count = np.concatenate([self._count, counts])
        self._candidates = np.concatenate([self._candidates, tri_ids])

    def _candidate_pairs(
        self, centres: FloatArray, reach_m: FloatArray, ijk: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(cell, triangle) pairs, sorted by cell: box within reach, then lower bound within reach."""
        bucket = ijk // self.BUCKET_CELLS
        key = (bucket[:, 0] * self._buckets.shape[1] + bucket[:, 1]) * self._buckets.shape[2] + bucket[:, 2]
        starts, counts = self._buckets.start[key], self._buckets.count[key]
        cell_ids = np.repeat(np.arange(len(centres)), counts)
        tri_ids = self._buckets.triangles[_ranges(starts, counts)]
        off_box = np.maximum(self._box_lo[tri_ids] - centres[cell_ids], 0.0) + np.maximum(
            centres[cell_ids] - self._box_hi[tri_ids], 0.0
        )
        keep = np.einsum("ij,ij->i", off_box, off_box) <= np.square(reach_m[cell_ids])
        cell_ids, tri_ids = cell_ids[keep], tri_ids[keep]
        keep = _lower_bound(self._affine, centres[cell_ids], tri_ids)[0] <= reach_m[cell_ids]
        return cell_ids[keep], tri_ids[keep]

    def _certify(
        self, points: FloatArray, rows: np.ndarray, margin_m: float, slack_m: float, gap_m: float
    ) -> np.ndarray:
        """Per point its certified triangle or -1."""
        counts = self._count[rows]
        point_ids = np.repeat(np.arange(len(points)), counts)
        tri_ids = self._candidates[_ranges(self._start[rows], counts)]
        bound, inner = _lower_bound(self._affine, points[point_ids], tri_ids)
        best = _segment_min(bound, counts)
        is_best = bound == best[point_ids]
        second = _segment_min(np.where(is_best, np.inf, bound), counts)
        # One best candidate per point, inside clear of the margin, every rival beyond the gap.
        winners = np.flatnonzero(is_best)
        unique = np.bincount(point_ids[winners], minlength=len(points)) == 1
        sure = unique & (second > best + gap_m)
        chosen = winners[sure[point_ids[winners]] & (inner[winners] > margin_m + slack_m)]
        result = np.full(len(points), -1, np.int64)
        result[point_ids[chosen]] = tri_ids[chosen]
        return result


class _Buckets:
    def __init__(self, shape: np.ndarray, start: np.ndarray, count: np.ndarray, triangles: np.ndarray) -> None:
        self.shape, self.start, self.count, self.triangles = shape, start, count, triangles


def _bucket_lists(
    box_lo: FloatArray, box_hi: FloatArray, lo: FloatArray, bucket_m: float, reach_m: float, shape: np.ndarray
) -> _Buckets:
    """Per bucket (``shape`` of them) the triangles whose bounding box comes within ``reach_m`` of it."""
    first = np.clip(np.floor((box_lo - reach_m - lo) / bucket_m).astype(np.int64), 0, shape - 1)
    last = np.clip(np.floor((box_hi + reach_m - lo) / bucket_m).astype(np.int64), 0, shape - 1)
    n = last - first + 1  # buckets per axis, per triangle
    per_triangle = np.prod(n, axis=1)
    tri = np.repeat(np.arange(len(box_lo)), per_triangle)
    local = _ranges(np.zeros(len(n), np.int64), per_triangle)
    ny, nz = n[tri, 1], n[tri, 2]
    i = first[tri, 0] + local // (ny * nz)
    j = first[tri, 1] + (local // nz) % ny
    k = first[tri, 2] + local % nz
    key = (i * shape[1] + j) * shape[2] + k
    order = np.argsort(key, kind="stable")
    count = np.bincount(key, minlength=int(np.prod(shape)))
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    return _Buckets(shape, start, count, tri[order])


def _segment_min(values: FloatArray, counts: np.ndarray) -> FloatArray:
    """Minimum of each consecutive segment of ``counts`` values (inf for an empty one)."""
    result = np.full(len(counts), np.inf)
    has = counts > 0
    if has.any():
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        result[has] = np.minimum.reduceat(values, first[has])
    return result


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(s, s + c)`` for each pair."""
    total = int(counts.sum())
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return offsets + np.arange(total)


def _edge_and_plane_functions(corners: FloatArray) -> FloatArray:
    """Per triangle a (4, 4) affine map of a point: signed plane distance, then the in-plane
    distances to the edges opposite corners 0, 1, 2 (positive inside).  Degenerate triangles get
    rows that never certify (plane 0, edges -inf)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    degenerate = double_area <= 0.0
    normal = cross / np.where(degenerate, 1.0, double_area)[:, None]
    rows = [np.concatenate([normal, -np.einsum("ij,ij->i", normal, a)[:, None]], axis=1)]
    for start, end, opposite in ((b, c, a), (c, a, b), (a, b, c)):
        m = np.cross(normal, end - start)
        length = np.linalg.norm(m, axis=1)
        m = m / np.where(length > 0, length, 1.0)[:, None]
        m *= np.where(np.einsum("ij,ij->i", m, opposite - start) < 0, -1.0, 1.0)[:, None]
        rows.append(np.concatenate([m, -np.einsum("ij,ij->i", m, start)[:, None]], axis=1))
    affine = np.stack(rows, axis=1)
    affine[degenerate] = np.array([0.0, 0.0, 0.0, 0.0])
    affine[degenerate, 1:, 3] = -np.inf
    return affine


def _inner(affine: FloatArray, points: FloatArray, tri_ids: np.ndarray) -> FloatArray:
    """The projection's smallest in-plane distance to an edge of its triangle (negative outside)."""
    f = affine[tri_ids, 1:]
    return _min3(np.einsum("pkj,pj->pk", f[:, :, :3], points) + f[:, :, 3])


def _min3(values: FloatArray) -> FloatArray:
    """Row minimum of an (N, 3) array."""
    return np.minimum(np.minimum(values[:, 0], values[:, 1]), values[:, 2])


def _lower_bound(affine: FloatArray, points: FloatArray, tri_ids: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """Per (point, triangle) pair: a lower bound of the distance (exact when the projection lies in
    the triangle), and the projection's smallest in-plane distance to an edge (negative outside)."""
    f = affine[tri_ids]
    values = np.einsum("pkj,pj->pk", f[:, :, :3], points) + f[:, :, 3]
    inner = _min3(values[:, 1:])
    outside = np.maximum(-inner, 0.0)
    outside = np.where(np.isfinite(outside), outside, 0.0)  # degenerate: bound 0
    return np.sqrt(np.square(values[:, 0]) + np.square(outside)), inner
