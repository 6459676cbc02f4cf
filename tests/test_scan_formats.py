"""Campaign scan inputs: rig.yaml, each scan format written by its own library, raw slit scans vs the simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cpsgraph._open3d import import_open3d
from cpsgraph.campaign.rig import RigConfig, YawTableCalibration, read_rig
from cpsgraph.campaign.scans import (
    Scan,
    find_scans,
    points_from_e57_fields,
    read_scan,
    slit_angles_deg,
)
from cpsgraph.errors import ConfigError, MappingError
from cpsgraph.io.scan_files import write_rig, write_scan, write_slit_scan
from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.scan import simulate_scan
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster
from cpsgraph.sim.terrain import TerrainConfig


def _cloud(n: int = 500, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-20, 20, (n, 3)), rng.integers(0, 4000, n).astype(np.float64), np.sort(rng.uniform(0, 37.8, n))


# --------------------------------------------------------------------------- rig.yaml


def test_rig_round_trip_and_T_body_scanner(tmp_path: Path) -> None:
    rig = RigConfig(
        scanner=LaserScannerConfig(mount_xyz_m=(0.1, -0.2, 0.9), mount_rpy_rad=(0.0, 0.0, np.pi / 2)),
        yaw_table=YawTableCalibration(encoder_zero_deg=12.5, axis_offset_m=(0.05, 0.0, 0.0)),
    )
    write_rig(tmp_path / "rig.yaml", rig)
    back = read_rig(tmp_path / "rig.yaml")
    assert back == rig
    # yaw +90 deg: the scanner's x is the body's y; origin at the mount
    np.testing.assert_allclose(back.T_body_scanner[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(back.T_body_scanner[:3, 3], [0.1, -0.2, 0.9])


def test_rig_bad_field_names_file_and_field(tmp_path: Path) -> None:
    (tmp_path / "rig.yaml").write_text("yaw_table:\n  encoder_scale: -1\n")
    with pytest.raises(ConfigError, match=r"rig\.yaml: yaw_table\.encoder_scale"):
        read_rig(tmp_path / "rig.yaml")
    (tmp_path / "rig.yaml").write_text("scanner:\n  mount_xyz: [0, 0, 1]\n")
    with pytest.raises(ConfigError, match=r"scanner\.mount_xyz"):
        read_rig(tmp_path / "rig.yaml")


# --------------------------------------------------------------------------- files written by the libraries


def test_ply_and_pcd_written_by_open3d(tmp_path: Path) -> None:
    o3d = import_open3d()
    points, intensity, time_s = _cloud()
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    assert o3d.io.write_point_cloud(str(tmp_path / "a.ply"), legacy)
    np.testing.assert_allclose(read_scan(tmp_path / "a.ply").points_scanner_xyz, points)
    assert read_scan(tmp_path / "a.ply").intensity is None

    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(points)
    cloud.point.intensity = o3d.core.Tensor(intensity.astype(np.float32).reshape(-1, 1))
    cloud.point.time = o3d.core.Tensor(time_s.reshape(-1, 1))
    for name in ("b.ply", "c.pcd"):
        assert o3d.t.io.write_point_cloud(str(tmp_path / name), cloud)
        scan = read_scan(tmp_path / name)
        np.testing.assert_allclose(scan.points_scanner_xyz, points)
        np.testing.assert_array_equal(scan.intensity, intensity.astype(np.float32))
        np.testing.assert_allclose(scan.time_s, time_s)


@pytest.mark.parametrize(
    ("kind", "dtype", "comment"), [("double", "<f8", True), ("double", "<f8", False), ("float", "<f4", False)]
)
def test_a_plain_xyz_ply_reads_as_open3d_reads_it(tmp_path: Path, kind: str, dtype: str, comment: bool) -> None:
    """The xyz-only binary PLY that the simulator and write_ply write is read by numpy (cpsgraph's fast
    path): the same float64 values Open3D's reader gives, bit for bit; a PLY with one more property
    (not that layout) still goes through Open3D and keeps it."""
    from cpsgraph.campaign import scans
    from cpsgraph.io.formats import write_ply

    o3d = import_open3d()
    points = _cloud(1000)[0].astype(dtype)
    path = tmp_path / "s.ply"
    if kind == "double" and comment:
        write_ply(path, points)
    else:
        header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(points)}\n"
        header += "".join(f"property {kind} {axis}\n" for axis in "xyz") + "end_header\n"
        path.write_bytes(header.encode() + points.tobytes())
    assert scans._plain_xyz_ply(path, len(points)) is not None  # the fast path is taken
    scan = read_scan(path)
    by_open3d = o3d.t.io.read_point_cloud(str(path)).point["positions"].numpy().astype(np.float64)
    assert scan.points_scanner_xyz.dtype == np.float64
    np.testing.assert_array_equal(scan.points_scanner_xyz, by_open3d)
    np.testing.assert_array_equal(scan.points_scanner_xyz, points.astype(np.float64))
    assert scan.intensity is None and scan.time_s is None and scan.rgb is None
    path.write_bytes(path.read_bytes()[:-5])  # cut: refused before either reader runs
    with pytest.raises(MappingError, match="truncated"):
        read_scan(path)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_laz_written_by_laspy(tmp_path: Path, suffix: str) -> None:
    import laspy

    points, intensity, time_s = _cloud()
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity, las.gps_time = intensity.astype(np.uint16), time_s
    las.write(str(tmp_path / f"s{suffix}"))
    scan = read_scan(tmp_path / f"s{suffix}")
    np.testing.assert_allclose(scan.points_scanner_xyz, points, atol=0.0005 + 1e-9)
    np.testing.assert_array_equal(scan.intensity, intensity)
    np.testing.assert_allclose(scan.time_s, time_s)


def test_e57_written_by_pye57(tmp_path: Path) -> None:
    import pye57

    points, intensity, _ = _cloud()
    e57 = pye57.E57(str(tmp_path / "s.e57"), mode="w")
    data = {"cartesianX": points[:, 0].copy(), "cartesianY": points[:, 1].copy(), "cartesianZ": points[:, 2].copy()}
    data["intensity"] = intensity / 4000.0
    invalid = np.zeros(len(points), dtype=np.int8)
    invalid[:7] = 2  # E57: 2 = invalid point
    data["cartesianInvalidState"] = invalid
    # a pose in the file: the reader must still return scanner-frame (raw) points
    e57.write_scan_raw(data, name="S1", rotation=np.array([0.0, 0.0, 0.0, 1.0]), translation=np.array([5.0, 0, 0]))
    e57.close()
    scan = read_scan(tmp_path / "s.e57")
    np.testing.assert_allclose(scan.points_scanner_xyz, points[7:])
    np.testing.assert_allclose(scan.intensity, intensity[7:] / 4000.0, rtol=1e-6)


def test_e57_spherical_fields() -> None:
    r, az, el = np.array([2.0, 5.0]), np.array([0.0, np.pi / 2]), np.array([0.0, np.pi / 6])
    points, _ = points_from_e57_fields("x.e57", {"sphericalRange": r, "sphericalAzimuth": az, "sphericalElevation": el})
    np.testing.assert_allclose(points, [[2.0, 0.0, 0.0], [0.0, 5.0 * np.cos(np.pi / 6), 2.5]], atol=1e-12)


def test_write_scan_round_trips_every_format(tmp_path: Path) -> None:
    points, intensity, time_s = _cloud()
    scan = Scan(points, intensity.astype(np.float32), time_s)
    for name in ("a.ply", "b.pcd", "c.laz", "d.e57"):
        write_scan(tmp_path / name, scan)
        back = read_scan(tmp_path / name)
        np.testing.assert_allclose(back.points_scanner_xyz, points, atol=6e-5)
        np.testing.assert_allclose(back.intensity, intensity, atol=0.5)
    assert set(find_scans(tmp_path)) == {"a", "b", "c", "d"}


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("a.ply", b"ply\nformat nonsense\n", r"a\.ply: no points"),
        ("b.laz", b"LASF but not really", r"b\.laz: cannot read LAS/LAZ"),
        ("c.e57", b"garbage", r"c\.e57: cannot read E57"),
        (
            "d.slit.csv",
            b"table_angle_deg,beam_angle_deg,range_m\n0,90,2.0\n0,91,two\n",
            r"d\.slit\.csv: line 3: range_m: not a number: 'two'",
        ),
        ("e.slit.csv", b"table_angle_deg,beam_angle_deg\n0,90\n", r"e\.slit\.csv: header: missing column\(s\) range_m"),
        ("f.xyz", b"1 2 3\n", r"f\.xyz: unknown scan format"),
    ],
)
def test_bad_scan_file_is_one_line(tmp_path: Path, name: str, content: bytes, message: str) -> None:
    (tmp_path / name).write_bytes(content)
    with pytest.raises(MappingError, match=message) as info:
        read_scan(tmp_path / name, RigConfig())
    assert "\n" not in str(info.value)


def test_two_scans_for_one_station(tmp_path: Path) -> None:
    write_scan(tmp_path / "S1.ply", Scan(_cloud()[0]))
    write_scan(tmp_path / "S1.laz", Scan(_cloud()[0]))
    with pytest.raises(MappingError, match="two scans for station 'S1'"):
        find_scans(tmp_path)


# --------------------------------------------------------------------------- raw slit scans


def test_slit_calibration_on_hand_computed_samples() -> None:
    # encoder 100 deg with zero at 10 deg -> psi = 90 deg; beam 90 deg -> horizontal; beam 180 deg -> up
    calibration = YawTableCalibration(encoder_zero_deg=10.0, axis_offset_m=(0.05, 0.0, 0.1))
    points = calibration.points_scanner(np.array([100.0, 100.0]), np.array([90.0, 180.0]), np.array([2.0, 3.0]))
    # p_table = (0.05 + 2, 0, 0.1) -> Rz(90) -> (0, 2.05, 0.1); p_table = (0.05, 0, 0.1 + 3) -> (0, 0.05, 3.1)
    np.testing.assert_allclose(points, [[0.0, 2.05, 0.1], [0.0, 0.05, 3.1]], atol=1e-12)
    scaled = YawTableCalibration(encoder_scale=0.5).points_scanner(np.array([180.0]), np.array([90.0]), np.array([1.0]))
    np.testing.assert_allclose(scaled, [[0.0, 1.0, 0.0]], atol=1e-12)


@pytest.mark.parametrize(
    "calibration",
    [YawTableCalibration(), YawTableCalibration(encoder_zero_deg=-3.25, encoder_scale=1.002, beam_zero_deg=0.0)],
)
def test_raw_slit_scan_gives_the_simulators_points(tmp_path: Path, calibration: YawTableCalibration) -> None:
    scene = SceneConfig.model_validate({"hall": {"center_xy_m": [1.0, -2.0], "size_xyz_m": [16.0, 10.0, 5.0]}})
    scanner = LaserScannerConfig(decimation=6)
    T_world_body = np.eye(4)
    T_world_body[:3, 3] = [0.5, 0.3, 0.0]
    scan = simulate_scan(
        SceneRaycaster.from_scene(scene, TerrainConfig()), T_world_body, scanner, np.random.default_rng(3)
    )
    rig = RigConfig(scanner=scanner, yaw_table=calibration)
    table_deg, beam_deg = slit_angles_deg(rig, scan.ray_index)
    intensity = np.arange(len(scan), dtype=float) % 1000
    write_slit_scan(tmp_path / "S1.slit.csv", table_deg, beam_deg, scan.ranges_m, intensity)
    back = read_scan(tmp_path / "S1.slit.csv", rig)
    assert len(back) == len(scan) > 1000
    np.testing.assert_allclose(back.points_scanner_xyz, scan.points_scanner_xyz, atol=2e-5)
    np.testing.assert_array_equal(back.intensity, intensity)


def test_slit_scan_drops_no_echo_and_the_body(tmp_path: Path) -> None:
    rig = RigConfig()  # body mask: the box around the body origin; scanner 0.8 m above it
    # beam 0 deg = straight down: 0.5 m down from the scanner is inside the body box; 0 m = no echo; 95 m > 80 m
    write_slit_scan(tmp_path / "s.slit.csv", [0, 0, 0, 0], [0, 90, 90, 90], [0.5, 0.0, 95.0, 4.0])
    scan = read_scan(tmp_path / "s.slit.csv", rig)
    np.testing.assert_allclose(scan.points_scanner_xyz, [[4.0, 0.0, 0.0]], atol=1e-12)
    with pytest.raises(MappingError, match="needs the rig"):
        read_scan(tmp_path / "s.slit.csv")
