"""``map.copc.laz``: the map as a Cloud-Optimized Point Cloud (COPC 1.0, LAS 1.4 with an octree), for
viewers that stream a large map (Potree, QGIS, PDAL), written with copclib (``cpsgraph map --copc``).

The file format (the ``copc`` info VLR, the hierarchy pages, the LAZ chunk per node, the LAS 1.4
header, the WKT) is copclib's; what is decided here is only which point goes to which octree node,
the level-of-detail order COPC asks of a writer: the root node (depth 0) is the map's cube, each
node's eight children halve it, and a node holds at most one point per cell of a ``NODE_GRID``³ grid
over it (the first of the map's points in the cell, in ``map.laz`` order) unless at most
``LEAF_POINTS`` points are left in it, which it then holds all (a leaf).  So reading the nodes down to
depth ``d`` gives every point of the map at a spacing of ``cube / (NODE_GRID 2^d)``, and all nodes
together give every point of ``map.laz`` exactly once, with the same coordinates (the same scale and
offset: the same integers), attributes, point format (6, or 7 with colour) and CRS.

Memory: ``map.laz`` is read whole and sorted by node, unlike the streamed map stage (measured: a peak
of 1.1 GB RSS and 12 s for the indoor hall's 6.0 M points, laspy's read alone 0.26 GB); ``--copc`` is
for maps that fit (docs/scale.md).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpsgraph.errors import MappingError
from cpsgraph.io.atomic import atomic_path

logger = logging.getLogger(__name__)

COPC_FILE = "map.copc.laz"
NODE_GRID = 128  # cells per node side (PDAL's untwine and Entwine use 128 too)
LEAF_POINTS = 100_000  # a node with at most this many points left takes them all (no children)
MAX_DEPTH = 10  # 128 x 2^10 cells per axis: 51 bits of cell key; the deepest nodes take what is left


@dataclass(frozen=True)
class CopcResult:
    n_points: int
    n_nodes: int
    max_depth: int


def write_copc(laz_path: str | Path, copc_path: str | Path) -> CopcResult:
    """``copc_path`` (atomically) holding every point of ``laz_path`` (a LAS 1.4 point format 6/7
    ``map.laz``), in an octree (module docstring)."""
    import copclib
    import laspy

    las = laspy.read(str(laz_path))
    header = las.header
    if header.point_format.id not in (6, 7, 8):
        raise MappingError(f"{laz_path}: point format {header.point_format.id}: COPC holds formats 6, 7 and 8")
    if len(las.points) == 0:
        raise MappingError(f"{laz_path}: no points to write as COPC")
    records = las.points.array
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    low, high = xyz.min(axis=0), xyz.max(axis=0)
    # the root cube: from the lowest corner, as wide as the widest axis (copclib places a node's cube from
    # the header's minimum and span, COPC readers from the info's centre and half size: the same cube)
    halfsize = 0.5 * float(np.max(high - low))
    centre = low + halfsize
    depth, key = octree_keys(xyz, centre - halfsize, 2.0 * halfsize)
    del xyz
    order = np.lexsort((key, depth))
    depth, key, records = depth[order], key[order], records[order]
    starts = np.flatnonzero(np.r_[True, (np.diff(depth) != 0) | (np.diff(key) != 0)])
    config = copclib.CopcConfigWriter(
        point_format_id=int(header.point_format.id),
        scale=copclib.Vector3(*map(float, header.scales)),
        offset=copclib.Vector3(*map(float, header.offsets)),
        wkt=_wkt(header),
        has_extended_stats=False,
    )
    config.las_header.min = copclib.Vector3(*map(float, low))
    config.las_header.max = copclib.Vector3(*map(float, high))
    config.copc_info.center_x, config.copc_info.center_y, config.copc_info.center_z = map(float, centre)
    config.copc_info.halfsize = halfsize
    config.copc_info.spacing = 2.0 * halfsize / NODE_GRID
    with atomic_path(Path(copc_path)) as tmp:
        writer = copclib.FileWriter(str(tmp), config)
        try:
            for start, stop in zip(starts, np.r_[starts[1:], len(order)], strict=True):
                d = int(depth[start])
                x, y, z = _unpack(int(key[start]), d)
                data = np.ascontiguousarray(records[start:stop]).view(np.int8).reshape(-1)
                writer.AddNode(copclib.VoxelKey(d, x, y, z), copclib.VectorChar(data))
        finally:
            writer.Close()
    logger.info("%s: %d points in %d nodes, depth 0-%d", copc_path, len(order), len(starts), int(depth.max()))
    return CopcResult(len(order), len(starts), int(depth.max()))


def octree_keys(xyz: np.ndarray, low: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """(depth, packed x/y/z node key) of each point in the cube ``low`` + [0, ``size``)³: level of
    detail as the module docstring says."""
    unit = np.clip((xyz - low) / size, 0.0, np.nextafter(1.0, 0.0))
    depth = np.full(len(unit), -1, np.int8)
    key = np.zeros(len(unit), np.int64)
    left = np.arange(len(unit))
    for d in range(MAX_DEPTH + 1):
        node = _pack(np.floor(unit[left] * 2.0**d).astype(np.int64), d)
        _, inverse, counts = np.unique(node, return_inverse=True, return_counts=True)
        take = (counts[inverse] <= LEAF_POINTS) | (d == MAX_DEPTH)
        inner = np.flatnonzero(~take)
        cell_bits = d + int(np.log2(NODE_GRID))
        cells = _pack(np.floor(unit[left[inner]] * 2.0**cell_bits).astype(np.int64), cell_bits)
        _, first = np.unique(cells, return_index=True)  # one point per occupied cell
        take[inner[first]] = True
        depth[left[take]], key[left[take]] = d, node[take]
        left = left[~take]
        if len(left) == 0:
            break
    return depth, key


def _pack(ijk: np.ndarray, bits: int) -> np.ndarray:
    return (ijk[:, 0] << (2 * bits)) | (ijk[:, 1] << bits) | ijk[:, 2]


def _unpack(packed: int, bits: int) -> tuple[int, int, int]:
    mask = (1 << bits) - 1
    return (packed >> (2 * bits)) & mask, (packed >> bits) & mask, packed & mask


def _wkt(header: object) -> str:
    """The OGC WKT of a LAS header's CRS record ("" without one)."""
    import laspy

    for vlr in getattr(header, "vlrs", []):
        if isinstance(vlr, laspy.vlrs.known.WktCoordinateSystemVlr):
            return vlr.string
    return ""
