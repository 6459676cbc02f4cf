"""``map.copc.laz`` (``cpsgraph map --copc``): read back with laspy's own COPC reader (not the writer's
library): the hierarchy, the point count, the bounds, every point of map.laz exactly once, and the
level of detail (the root holds at most one point per cell of its grid)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cpsgraph.io.copc import NODE_GRID, write_copc
from cpsgraph.io.laz import open_laz_writer

ZONE_33N = "EPSG:32633"


def walls(n: int, seed: int = 2) -> np.ndarray:
    """Points on the walls, floor and ceiling of a 30 x 12 x 4 m room at UTM coordinates, 5 mm noise."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([0, 0, 0], [30, 12, 4], (n, 3))
    face = rng.integers(0, 6, n)
    axis, high = face % 3, face >= 3
    points[np.arange(n), axis] = np.where(high, np.array([30.0, 12.0, 4.0])[axis], 0.0)
    return points + rng.normal(0.0, 0.005, points.shape) + [500_000.0, 4_000_000.0, 250.0]


@pytest.fixture(scope="module")
def copc_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    import pyproj

    root = tmp_path_factory.mktemp("copc")
    points = walls(400_000)
    laz = root / "map.laz"
    bounds = (points.min(axis=0), points.max(axis=0))
    with open_laz_writer(laz, bounds_xyz_m=bounds, crs_wkt=pyproj.CRS(ZONE_33N).to_wkt()) as writer:
        for scan_id, part in enumerate(np.array_split(points, 3)):
            writer.append(part, scan_id, np.full(len(part), 1000 + scan_id, np.uint16), np.arange(len(part)) * 1e-3)
    result = write_copc(laz, root / "map.copc.laz")
    assert result.n_points == len(points) and result.max_depth >= 1
    return laz, root / "map.copc.laz"


def test_copc_holds_every_point_of_map_laz_once(copc_file: tuple[Path, Path]) -> None:
    import laspy

    laz, copc = copc_file
    original = laspy.read(laz)
    with laspy.CopcReader.open(copc) as reader:
        assert reader.header.point_count == len(original.points)
        every = reader.query()
    assert len(every) == len(original.points)
    fields = ["X", "Y", "Z", "gps_time", "point_source_id"]
    np.testing.assert_array_equal(np.sort(every.array, order=fields), np.sort(original.points.array, order=fields))


def test_copc_header_bounds_crs_and_hierarchy(copc_file: tuple[Path, Path]) -> None:
    import laspy
    import pyproj

    laz, copc = copc_file
    original = laspy.read(laz)
    xyz = np.column_stack([original.x, original.y, original.z])
    as_las = laspy.read(copc)  # a valid LAS 1.4 too
    assert str(as_las.header.version) == "1.4" and as_las.header.point_format.id == original.header.point_format.id
    assert as_las.header.parse_crs() == pyproj.CRS(ZONE_33N)
    with laspy.CopcReader.open(copc) as reader:
        np.testing.assert_allclose(reader.header.mins, xyz.min(axis=0), rtol=0, atol=1e-9)
        np.testing.assert_allclose(reader.header.maxs, xyz.max(axis=0), rtol=0, atol=1e-9)
        info, entries = reader.copc_info, reader.root_page.entries
        centre, halfsize = np.asarray(info.center), float(info.halfsize)
        assert np.all(xyz >= centre - halfsize - 1e-6) and np.all(xyz <= centre + halfsize + 1e-6)  # in the root cube
        keys = {(k.level, k.x, k.y, k.z): e.point_count for k, e in entries.items()}
        assert sum(keys.values()) == len(xyz) and (0, 0, 0, 0) in keys
        for level, x, y, z in keys:  # every node inside its level's grid, its parent in the hierarchy
            assert max(x, y, z) < 2**level
            assert level == 0 or (level - 1, x // 2, y // 2, z // 2) in keys
        for level in range(max(k[0] for k in keys) + 1):  # the level query returns exactly those nodes' points
            expected = sum(n for k, n in keys.items() if k[0] == level)
            assert len(reader.query(level=level)) == expected
        root = reader.query(level=0)
        root_xyz = np.column_stack([root.x, root.y, root.z])
        cells = np.floor((root_xyz - (centre - halfsize)) / (2 * halfsize / NODE_GRID)).astype(np.int64)
        assert len(np.unique(cells, axis=0)) == len(root) < len(xyz)  # one point per root cell: a coarse map


def test_copc_nodes_lie_in_their_cubes(copc_file: tuple[Path, Path]) -> None:
    """Every node's points inside its key's cube (laspy's spatial query of each node's cube gives them)."""
    import copclib

    _, copc = copc_file
    reader = copclib.FileReader(str(copc))
    assert reader.ValidateSpatialBounds()  # every node's points within its key's bounds
    reader.Close()


def test_map_copc_writes_map_copc_laz(tmp_path: Path) -> None:
    """``cpsgraph map --copc``: map.copc.laz beside map.laz, with its points; without --copc, none."""
    import laspy
    from test_experiments import EXPERIMENTS, reduced_data

    from cpsgraph.studies.mapping_run import run_mapping

    from helpers import run_cli

    run_mapping(reduced_data("indoor_hall", 2), EXPERIMENTS / "indoor_hall.yaml", tmp_path / "run", progress=False)
    assert run_cli("map", str(tmp_path / "run"), "--out", str(tmp_path / "map"), "--copc") in (0, 3)
    with laspy.CopcReader.open(tmp_path / "map" / "map.copc.laz") as reader:
        assert reader.header.point_count == laspy.read(tmp_path / "map" / "map.laz").header.point_count > 0
    assert not list((tmp_path / "map").glob(".*"))  # no scratch file left
    assert run_cli("map", str(tmp_path / "run"), "--out", str(tmp_path / "plain")) in (0, 3)
    assert not (tmp_path / "plain" / "map.copc.laz").exists()
