"""Streaming map: voxel map vs a one-shot reference, its memory bound, LAZ and E57 written scan by scan."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cpsgraph.campaign.rig import RigConfig
from cpsgraph.campaign.scans import Scan, read_scan
from cpsgraph.errors import MappingError
from cpsgraph.io.e57 import open_e57_writer, read_e57_scans
from cpsgraph.io.laz import open_laz_writer, read_laz
from cpsgraph.io.scan_files import write_scan
from cpsgraph.mapping.stream import stream_campaign_map
from cpsgraph.mapping.voxels import BYTES_PER_VOXEL, StreamingVoxelMap


def _pose(yaw_rad: float, xyz: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw_rad, 0.02, -0.01]).as_matrix()
    T[:3, 3] = xyz
    return T


def _reference(points: np.ndarray, scan_ids: np.ndarray, voxel_m: float, origin: np.ndarray) -> dict[tuple, tuple]:
    """Independent one-shot voxelisation: {voxel index: (centroid, count, first scan)} with a dict.

    Voxel k spans [k - 1/2, k + 1/2) voxel sizes around ``origin`` (centres on the multiples)."""
    index = np.floor((points - origin) / voxel_m + 0.5).astype(np.int64)
    uniq, inverse, counts = np.unique(index, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inverse, points)
    first = np.full(len(uniq), np.iinfo(np.int64).max)
    np.minimum.at(first, inverse, scan_ids)
    return {tuple(k): (s / c, c, f) for k, s, c, f in zip(uniq, sums, counts, first, strict=True)}


@pytest.mark.parametrize("batch_voxels", [1, 5000, 10**6])  # merged per scan, every few scans, once at the end
def test_voxel_map_equals_one_shot_reference(batch_voxels: int) -> None:
    rng = np.random.default_rng(1)
    voxel_m = 0.1  # tiles of 12.8 m: the clouds below straddle several
    vmap = StreamingVoxelMap(voxel_m, batch_voxels=batch_voxels)
    clouds, ids = [], []
    for scan_id in range(12):
        points = rng.normal([scan_id * 0.5, 0.0, 0.0], 2.0, (3000, 3)) + 1000.0  # overlapping, far from 0
        vmap.add(points, scan_id, intensity=np.full(len(points), float(scan_id)))
        clouds.append(points)
        ids.append(np.full(len(points), scan_id))
    result = vmap.result()
    assert vmap.n_tiles > 4  # the clouds straddle tiles
    released = vmap.result(release=True)  # the same map, its tiles handed over
    assert vmap.n_voxels == 0 and vmap.n_tiles == 0
    np.testing.assert_array_equal(released.points_xyz, result.points_xyz)
    np.testing.assert_array_equal(released.scan_id, result.scan_id)
    reference = _reference(np.vstack(clouds), np.concatenate(ids), voxel_m, vmap.origin_xyz_m)
    assert len(result) == len(reference)
    index = np.floor((result.points_xyz - vmap.origin_xyz_m) / voxel_m + 0.5).astype(np.int64)
    for k, centroid, count, scan_id in zip(index, result.points_xyz, result.count, result.scan_id, strict=True):
        ref_centroid, ref_count, ref_first = reference[tuple(k)]
        assert count == ref_count and scan_id == ref_first
        np.testing.assert_allclose(centroid, ref_centroid, atol=1e-9)
    assert result.count.sum() == vmap.n_points == 12 * 3000
    # intensity = scan id here: a voxel's mean intensity lies between its first scan and the last
    assert np.all(result.intensity >= result.scan_id - 1e-9) and np.all(result.intensity <= 11 + 1e-9)


def test_voxel_grid_centres_on_world_multiples_so_a_plane_at_zero_is_one_layer() -> None:
    """A floor at z = 0 with 10 mm noise fills one layer of 5 cm voxels (boundaries at +-2.5 cm), wherever
    the first point lies; with boundaries at the multiples (floor(z / v)) it would fill two."""
    rng = np.random.default_rng(7)
    xy = rng.uniform(-0.0249, 3.9749, (200_000, 2))  # 80 voxels a side: centres 0, 0.05, ..., 3.95 m
    z = np.clip(rng.normal(0.0, 0.010, len(xy)), -0.024, 0.024)
    floor = np.column_stack([xy, z])
    for first, apart in (([0.0, 0.0, 0.0], 0), ([3.21, -7.777, 1.234], 1)):  # the grid does not depend on it
        vmap = StreamingVoxelMap(0.05)
        vmap.add(np.array([first]), 0)
        vmap.add(floor, 1)
        result = vmap.result()
        assert len(result) == 80 * 80 + apart  # one layer: 4 m / 5 cm squared (+ the first point's own voxel)
        np.testing.assert_allclose(np.round(vmap.origin_xyz_m / 0.05) * 0.05, vmap.origin_xyz_m, atol=1e-12)
    two_layers = len(np.unique(np.floor(floor / 0.05).astype(np.int64), axis=0))
    assert two_layers > 1.9 * 80 * 80  # the rule not taken: noise straddles z = 0


def test_voxel_map_memory_grows_with_voxels_not_points() -> None:
    """80 scans of 50 k points (96 MB of raw xyz) of one 8 m room at 0.1 m voxels: memory stays ~ the map."""
    rng = np.random.default_rng(2)
    vmap = StreamingVoxelMap(0.1)
    n_scans, n_points = 80, 50_000
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base, _ = tracemalloc.get_traced_memory()
        for scan_id in range(n_scans):
            faces = rng.integers(0, 3, n_points)
            points = rng.uniform(0.0, 8.0, (n_points, 3))
            points[np.arange(n_points), faces] = 0.0  # three walls of the room
            vmap.add(points, scan_id)
            del points, faces
        result = vmap.result()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    raw_bytes = n_scans * n_points * 3 * 8
    one_scan = n_points * 200  # one scan: the test's own arrays, keys, np.unique and bincount temporaries
    bound = 3 * len(result) * BYTES_PER_VOXEL + one_scan
    assert len(result) < 3 * 81 * 81  # three 8 m walls at 0.1 m (81 voxels a side: half voxels at both edges)
    assert peak - base < bound < raw_bytes / 4, (peak - base, bound, raw_bytes)


def test_voxel_map_rejects_bad_input() -> None:
    with pytest.raises(MappingError, match="voxel_size_m"):
        StreamingVoxelMap(0.0)
    vmap = StreamingVoxelMap(0.05)
    with pytest.raises(MappingError, match="non-finite"):
        vmap.add(np.array([[0.0, np.nan, 0.0]]), 3)
    vmap.add(np.zeros((1, 3)), 0)
    with pytest.raises(MappingError, match="tile the map"):
        vmap.add(np.array([[60_000.0, 0.0, 0.0]]), 1)  # > 2^20 voxels of 5 cm


def test_laz_round_trip_scan_id_intensity_time(tmp_path: Path) -> None:
    import laspy

    rng = np.random.default_rng(3)
    chunks = [
        (rng.uniform(-50, 50, (n, 3)) + [4.0e5, 5.6e6, 300.0], sid) for n, sid in ((7000, 0), (5000, 17), (1, 300))
    ]
    with open_laz_writer(tmp_path / "map.laz") as laz:
        for points, scan_id in chunks:
            laz.append(points, scan_id, intensity=np.full(len(points), 100.0 + scan_id), gps_time_s=points[:, 0] * 0)
    las = laspy.read(str(tmp_path / "map.laz"))  # laspy itself, not our reader
    assert las.header.are_points_compressed and las.header.point_count == 12001
    np.testing.assert_allclose(
        np.column_stack([las.x, las.y, las.z]), np.vstack([c[0] for c in chunks]), atol=5e-5 + 1e-9
    )
    expected_ids = np.concatenate([np.full(len(p), s) for p, s in chunks])
    np.testing.assert_array_equal(las.point_source_id, expected_ids)
    np.testing.assert_array_equal(las.intensity, 100 + expected_ids)
    ours = read_laz(tmp_path / "map.laz")
    np.testing.assert_array_equal(ours.scan_id, expected_ids)


def test_laz_writer_is_atomic_and_checks_ids(tmp_path: Path) -> None:
    target = tmp_path / "map.laz"
    with pytest.raises(MappingError, match="scan id 70000"), open_laz_writer(target) as laz:
        laz.append(np.zeros((3, 3)), 70000)
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with open_laz_writer(target):
        pass
    assert read_laz(target).points_xyz.shape == (0, 3)


def test_e57_one_scan_and_pose_per_stop(tmp_path: Path) -> None:
    import pye57

    rng = np.random.default_rng(4)
    stops = [(f"S{i}", rng.uniform(-10, 10, (800 + i, 3)), _pose(0.7 * i, (10.0 * i, -3.0, 0.5))) for i in range(3)]
    with open_e57_writer(tmp_path / "map.e57") as e57:
        for name, points, T in stops:
            e57.append(name, points, T, intensity=np.linspace(0, 1, len(points)))
    scans = read_e57_scans(tmp_path / "map.e57")
    assert [s.name for s in scans] == ["S0", "S1", "S2"]
    for scan, (_, points, T) in zip(scans, stops, strict=True):
        np.testing.assert_allclose(scan.points_scanner_xyz, points)
        np.testing.assert_allclose(scan.T_world_scanner, T, atol=1e-12)
    # pye57's own transform agrees with p_world = R p + t
    world = pye57.E57(str(tmp_path / "map.e57")).read_scan(1, ignore_missing_fields=True)
    _, points, T = stops[1]
    np.testing.assert_allclose(
        np.column_stack([world["cartesianX"], world["cartesianY"], world["cartesianZ"]]),
        points @ T[:3, :3].T + T[:3, 3],
        atol=2e-6,  # pye57 read_scan(transform=True) rounds to float32
    )


def test_e57_stores_scanner_frame_points_in_single_precision_within_2e_minus_24_of_their_range(tmp_path: Path) -> None:
    """pye57 writes cartesianX/Y/Z as float32: each coordinate read back is the float32 nearest the one
    written, so a world point (double pose) is off by at most 2^-24 of its range (4.8 um at 80 m)."""
    rng = np.random.default_rng(8)
    directions = rng.normal(size=(5000, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    points = directions * rng.uniform(0.5, 400.0, (5000, 1))  # up to a long-range TLS's 400 m
    T = _pose(2.1, (512_345.678, 5_612_345.678, 312.5))  # a projected grid: the pose carries the big numbers
    with open_e57_writer(tmp_path / "map.e57") as e57:
        e57.append("S0", points, T, intensity=rng.uniform(0.0, 1.0, len(points)))
    (scan,) = read_e57_scans(tmp_path / "map.e57")
    np.testing.assert_array_equal(scan.points_scanner_xyz, points.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(scan.T_world_scanner[:3, 3], T[:3, 3])  # the pose is double
    np.testing.assert_allclose(scan.T_world_scanner[:3, :3], T[:3, :3], atol=1e-15)  # via a quaternion
    ranges = np.linalg.norm(points, axis=1)
    world_error = np.linalg.norm((scan.points_scanner_xyz - points) @ T[:3, :3].T, axis=1)
    assert np.all(world_error <= 2.0**-24 * ranges * (1 + 1e-9))
    assert world_error.max() > 2.0**-26 * 400.0  # it is single precision (double would be ~1e-14 m)


def test_stream_campaign_map_matches_batch_transform(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    rig = RigConfig()
    poses, stops, world = {}, [], []
    for i, suffix in enumerate((".ply", ".laz", ".e57")):
        points = rng.uniform(-6, 6, (4000, 3))
        write_scan(tmp_path / f"S{i}{suffix}", Scan(points, np.full(len(points), 0.5, np.float32)))
        poses[f"S{i}"] = _pose(0.3 * i, (2.0 * i, 1.0, 0.0))
        T = poses[f"S{i}"] @ rig.T_body_scanner
        stored = read_scan(tmp_path / f"S{i}{suffix}").points_scanner_xyz  # what the stream reads (LAZ: 0.1 mm)
        world.append(stored @ T[:3, :3].T + T[:3, 3])
        stops.append((f"S{i}", tmp_path / f"S{i}{suffix}"))
    result = stream_campaign_map(stops, poses, rig, 0.5, tmp_path / "map.laz", tmp_path / "map.e57")
    assert result.n_points == 12000 and result.scan_names == ["S0", "S1", "S2"]
    laz = read_laz(tmp_path / "map.laz")
    np.testing.assert_allclose(laz.points_xyz, np.vstack(world), atol=5e-5 + 1e-9)  # LAS 1e-4 m steps
    np.testing.assert_array_equal(np.bincount(laz.scan_id), [4000, 4000, 4000])
    assert np.all(laz.intensity == round(0.5 * 65535))
    assert len(read_e57_scans(tmp_path / "map.e57")) == 3
    origin = np.round(world[0][0] / 0.5) * 0.5  # voxel centres on the world multiples of the voxel size
    reference = _reference(np.vstack(world), np.repeat([0, 1, 2], 4000), 0.5, origin)
    expected = np.array(sorted(tuple(c) for c, _, _ in reference.values()))
    got = np.array(sorted(tuple(c) for c in result.voxel_map.points_xyz))
    np.testing.assert_allclose(got, expected, atol=1e-9)
    with pytest.raises(MappingError, match="no pose for scanned station"):
        stream_campaign_map([("S9", stops[0][1])], poses, rig, 0.5)


@pytest.mark.parametrize(("failing", "fail_at"), [("laz", 0), ("laz", 3), ("e57", 3)])  # 3: the last scan
def test_writer_thread_error_reaches_the_caller_and_no_file_appears(
    tmp_path: Path, monkeypatch, failing: str, fail_at: int
) -> None:
    import cpsgraph.io.e57 as e57_module
    import cpsgraph.io.laz as laz_module

    points = np.random.default_rng(6).uniform(-5, 5, (500, 3))
    stops = []
    for i in range(4):
        write_scan(tmp_path / f"S{i}.ply", Scan(points))
        stops.append((f"S{i}", tmp_path / f"S{i}.ply"))
    poses = {f"S{i}": _pose(0.0, (float(i), 0.0, 0.0)) for i in range(4)}
    writer = laz_module.LazWriter if failing == "laz" else e57_module.E57Writer
    original = writer.append

    def failing_append(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003
        scan = args[1] if failing == "laz" else int(args[0][1:])  # laz: (points, scan_id); e57: (name, ...)
        if scan == fail_at:
            raise MappingError(f"disk full while writing scan {scan}")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(writer, "append", failing_append)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(MappingError, match=f"disk full while writing scan {fail_at}"):
        stream_campaign_map(stops, poses, RigConfig(), 0.5, out / "map.laz", out / "map.e57")
    assert list(out.iterdir()) == []


def test_the_evaluation_runs_beside_the_writers_not_in_the_callers_thread(tmp_path: Path) -> None:
    """The issue's case: the indoor run spent 13 of its 27 s on the accuracy evaluation in the main
    thread.  ``evaluate`` sees every scan, in order, in a thread of its own, and a slow evaluation does
    not hold the caller: the caller has read three scans while the evaluation still holds the first (its
    queue holds two)."""
    import threading

    points = np.random.default_rng(7).uniform(-5, 5, (300, 3))
    stops = []
    for i in range(4):
        write_scan(tmp_path / f"S{i}.ply", Scan(points))
        stops.append((f"S{i}", tmp_path / f"S{i}.ply"))
    poses = {f"S{i}": _pose(0.0, (float(i), 0.0, 0.0)) for i in range(4)}
    caller, seen, read, held = threading.get_ident(), [], [], []
    release = threading.Event()

    def evaluate(item: tuple) -> None:
        scan_id, station, scan, points_world, _ = item
        if scan_id == 0:
            assert release.wait(30.0)  # held until the caller has streamed the third scan
            held.append(list(read))
        seen.append((threading.get_ident(), station, len(points_world)))

    def on_scan(station: str, scan: Scan, points_world: np.ndarray) -> None:
        read.append(station)
        if station == "S2":
            release.set()

    stream_campaign_map(stops, poses, RigConfig(), 0.5, on_scan=on_scan, evaluate=evaluate)
    assert read == ["S0", "S1", "S2", "S3"] and held[0][:3] == ["S0", "S1", "S2"]
    assert [s for _, s, _ in seen] == ["S0", "S1", "S2", "S3"] and all(n == 300 for _, _, n in seen)
    assert {thread for thread, _, _ in seen} != {caller} and len({thread for thread, _, _ in seen}) == 1
