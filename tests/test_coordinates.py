"""Coordinates a surveyor works in: full precision at any coordinate size (issue 19).

The same simulated campaign is mapped at the origin, at UTM-sized coordinates (E 500 000, N 4 000 000)
and at ECEF-sized ones (6.4e6 m): its control and truth shifted by a constant (the scans are in the
scanner frame and the shots relative, so nothing else moves).  Every output must be the origin run's,
shifted by exactly that constant, to 0.1 mm; the reference is the unshifted run, the shift is exact.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from test_experiments import EXPERIMENTS, reduced_data

from cpsgraph._open3d import import_open3d
from cpsgraph.io.e57 import read_e57_scans
from cpsgraph.io.formats import las_offset_and_scale, read_las, read_ply, read_tum, write_las, write_tum
from cpsgraph.io.laz import open_laz_writer, read_laz
from cpsgraph.io.recording import read_recording_origin, write_recording
from cpsgraph.pipeline import map_campaign
from cpsgraph.studies.mapping_run import run_mapping

from helpers import shift_csv

TOLERANCE_M = 1e-4  # the 0.1 mm
LAS_STEP_M = 1e-4  # map.laz rounds to 0.1 mm steps: two files on the same grid differ by 0 or 1 step
SHIFTS_M = {
    "utm": np.array([500_000.0, 4_000_000.0, 250.0]),
    "ecef": np.array([6_400_000.0, -6_400_000.0, 50_000.0]),  # log.py bounds control z to 1e5 m
}
CAMPAIGN_PARTS = ("log", "scans", "truth", "rig.yaml", "campaign.yaml")


def shifted_campaign(source: Path, target: Path, shift_m: np.ndarray) -> Path:
    """A copy of a campaign folder with its world moved by ``shift_m``: control, approximate
    coordinates, true poses and the scene mesh."""
    target.mkdir(parents=True)
    for part in CAMPAIGN_PARTS:
        copy = shutil.copytree if (source / part).is_dir() else shutil.copy
        copy(source / part, target / part)
    for name in ("log/control.csv", "log/approximate.csv", "truth/poses.csv"):
        shift_csv(target / name, shift_m)
    o3d = import_open3d()
    mesh = o3d.io.read_triangle_mesh(str(target / "truth/scene.ply"))
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) + shift_m)
    assert o3d.io.write_triangle_mesh(str(target / "truth/scene.ply"), mesh)  # Open3D writes doubles
    return target


@pytest.fixture(scope="module")
def maps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``cpsgraph map`` of the same 3-stop campaign at the origin and at each shift."""
    root = tmp_path_factory.mktemp("coordinates")
    run_mapping(reduced_data("indoor_hall", 3), EXPERIMENTS / "indoor_hall.yaml", root / "run", progress=False)
    out = {}
    for name, shift_m in {"origin": np.zeros(3), **SHIFTS_M}.items():
        campaign = shifted_campaign(root / "run", root / f"campaign_{name}", shift_m)
        map_campaign(campaign, root / f"map_{name}", progress=False)
        out[name] = root / f"map_{name}"
    return out


def _vectors(value: object) -> list[list[float]]:
    """Every 3-vector in a nested list of rerun rows."""
    if isinstance(value, list) and len(value) == 3 and all(isinstance(v, float) for v in value):
        return [value]
    if isinstance(value, list):
        return [v for item in value for v in _vectors(item)]
    return []


POSITION_COLUMNS = (
    "Points3D:positions",
    "Mesh3D:vertex_positions",
    "Transform3D:translation",
    "Ellipsoids3D:centers",
    "LineStrips3D:strips",
)


def recording_positions(path: Path) -> dict[str, np.ndarray]:
    """World positions per (entity, column) of a recording: stored float32 values + its origin."""
    import rerun as rr

    origin_xyz_m, _ = read_recording_origin(path)
    found: dict[str, list[list[float]]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for column in POSITION_COLUMNS:
            if column in batch.schema.names:
                found[f"{chunk.entity_path} {column}"] += _vectors(batch.column(column).to_pylist())
    return {key: np.array(values, dtype=np.float64) + origin_xyz_m for key, values in found.items()}


@pytest.mark.parametrize("shift", list(SHIFTS_M))
def test_summary_is_the_origin_runs_shifted(maps: dict[str, Path], shift: str) -> None:
    reference = json.loads((maps["origin"] / "summary.json").read_text())
    moved = json.loads((maps[shift] / "summary.json").read_text())
    np.testing.assert_allclose(
        np.array(moved["last_position_m"]) - SHIFTS_M[shift], reference["last_position_m"], rtol=0, atol=TOLERANCE_M
    )
    for key in ("final_position_error_m", "ate_rmse_m", "map_accuracy_rms_m", "map_accuracy_true_poses_rms_m"):
        assert moved[key] == pytest.approx(reference[key], abs=TOLERANCE_M), key
    for key in ("n_map_points", "n_raw_points", "n_shots"):
        assert moved[key] == reference[key], key


@pytest.mark.parametrize("shift", list(SHIFTS_M))
def test_map_files_are_the_origin_runs_shifted(maps: dict[str, Path], shift: str) -> None:
    shift_m = SHIFTS_M[shift]
    reference, moved = maps["origin"], maps[shift]
    # map.ply: float64 voxel centroids, in the same order (the voxel grid is world-anchored)
    np.testing.assert_allclose(
        read_ply(moved / "map.ply") - shift_m, read_ply(reference / "map.ply"), rtol=0, atol=TOLERANCE_M
    )
    # map.laz: every raw point, 0.1 mm steps around an offset in whole metres: the same grid
    laz_ref, laz = read_laz(reference / "map.laz"), read_laz(moved / "map.laz")
    np.testing.assert_array_equal(laz.scan_id, laz_ref.scan_id)
    np.testing.assert_allclose(laz.points_xyz - shift_m, laz_ref.points_xyz, rtol=0, atol=LAS_STEP_M * 1.001)
    # map.e57: scanner-frame points (unchanged) and double poses
    for scan, scan_ref in zip(read_e57_scans(moved / "map.e57"), read_e57_scans(reference / "map.e57"), strict=True):
        np.testing.assert_array_equal(scan.points_scanner_xyz, scan_ref.points_scanner_xyz)
        np.testing.assert_allclose(
            scan.T_world_scanner[:3, 3] - shift_m, scan_ref.T_world_scanner[:3, 3], rtol=0, atol=1e-6
        )
        np.testing.assert_allclose(scan.T_world_scanner[:3, :3], scan_ref.T_world_scanner[:3, :3], rtol=0, atol=1e-9)
    for name in ("trajectory_estimate.tum", "trajectory_truth.tum"):
        stamps, poses = read_tum(moved / name)
        stamps_ref, poses_ref = read_tum(reference / name)
        np.testing.assert_array_equal(stamps, stamps_ref)
        np.testing.assert_allclose(poses[:, :3, 3] - shift_m, poses_ref[:, :3, 3], rtol=0, atol=1e-6)
        np.testing.assert_allclose(poses[:, :3, :3], poses_ref[:, :3, :3], rtol=0, atol=1e-9)


@pytest.mark.parametrize("shift", list(SHIFTS_M))
def test_recording_is_the_origin_runs_shifted(maps: dict[str, Path], shift: str) -> None:
    """Every position in recording.rrd (stops, ellipsoids, trajectories, shots, scans, map, scene)."""
    reference = recording_positions(maps["origin"] / "recording.rrd")
    moved = recording_positions(maps[shift] / "recording.rrd")
    assert set(moved) == set(reference) and len(reference) >= 6
    for key, values in reference.items():
        np.testing.assert_allclose(moved[key] - SHIFTS_M[shift], values, rtol=0, atol=TOLERANCE_M, err_msg=key)
    origin_xyz_m, crs = read_recording_origin(maps[shift] / "recording.rrd")
    assert crs == ""
    # the origin is the campaign's centre rounded to 100 m: moved with the shift, to the nearest 100 m
    reference_origin_xyz_m, _ = read_recording_origin(maps["origin"] / "recording.rrd")
    np.testing.assert_array_equal(np.mod(origin_xyz_m, 100.0), 0.0)
    assert np.all(np.abs(origin_xyz_m - SHIFTS_M[shift] - reference_origin_xyz_m) <= 50.0)


def test_recording_without_the_origin_shift_would_lose_the_northing(tmp_path: Path) -> None:
    """The reason for the shift, measured: float32 at N 4 000 000 m steps by 0.25 m; shifted, 0.1 mm holds."""
    northing_m = 4_000_000.1
    assert abs(float(np.float32(northing_m)) - northing_m) > 0.09
    p_world = np.array([[500_000.123, northing_m, 250.0456]])
    T = np.eye(4)
    T[:3, 3] = p_world[0]
    path = tmp_path / "r.rrd"
    write_recording(path, None, [{"name": "parent/0", "step": 0, "T_world_body": T}], [], [(0, p_world)], p_world)
    origin_xyz_m, _ = read_recording_origin(path)
    np.testing.assert_array_equal(origin_xyz_m, [500_000.0, 4_000_000.0, 300.0])
    for key, values in recording_positions(path).items():
        np.testing.assert_allclose(values, np.repeat(p_world, len(values), axis=0), rtol=0, atol=1e-5, err_msg=key)


def test_las_offset_and_scale_follow_the_data(tmp_path: Path) -> None:
    low, high = np.array([6_399_990.2, -10.0, 49_990.0]), np.array([6_400_010.7, 10.0, 50_010.0])
    offset, scale = las_offset_and_scale(low, high)
    assert scale == 1e-4 and np.array_equal(offset, [6_400_000.0, 0.0, 50_000.0])
    assert las_offset_and_scale(np.zeros(3), np.full(3, 600e3))[1] == 1e-3  # wider than 0.1 mm int32 steps
    points = np.random.default_rng(1).uniform(low, high, size=(1000, 3))
    write_las(tmp_path / "a.las", points)
    np.testing.assert_allclose(read_las(tmp_path / "a.las"), points, rtol=0, atol=0.5001 * scale)


def test_map_laz_is_valid_las_1_4_single_returns(tmp_path: Path) -> None:
    import laspy

    points = np.array([[500_000.0, 4_000_000.0, 12.0], [500_001.0, 4_000_002.0, 13.0]])
    with open_laz_writer(tmp_path / "m.laz", bounds_xyz_m=(points.min(0), points.max(0))) as laz:
        laz.append(points, 3)
    las = laspy.read(tmp_path / "m.laz")
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    assert np.all(np.asarray(las.return_number) == 1) and np.all(np.asarray(las.number_of_returns) == 1)
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), points, rtol=0, atol=1e-9)
    assert not las.header.global_encoding.wkt  # no CRS given: a local frame


def test_tum_keeps_every_digit_at_ecef_size(tmp_path: Path) -> None:
    T = np.eye(4)
    T[:3, 3] = [6_378_137.123456789, -4_000_000.000001, 12_345.678901]
    write_tum(tmp_path / "t.tum", [0.0], [T])
    np.testing.assert_array_equal(read_tum(tmp_path / "t.tum")[1][0, :3, 3], T[:3, 3])


# ----------------------------------------------------------------------------- (2) the CRS

ZONE_33N = "EPSG:32633"  # WGS 84 / UTM zone 33N: central meridian 15 deg E, k0 0.9996, false easting 500 km
WGS84_A_M, WGS84_F = 6_378_137.0, 1.0 / 298.257223563


def snyder_utm_factors(lon_deg: float, lat_deg: float, lon0_deg: float = 15.0) -> tuple[float, float]:
    """Point scale factor and convergence of a transverse Mercator on WGS 84 from the series in Snyder,
    "Map Projections: A Working Manual" (USGS PP 1395, 1987), p. 61 (k, eq. 8-11), and the convergence
    series gamma = dlam sin(phi) [1 + (dlam cos phi)^2 / 3 (1 + 3 eta^2 + 2 eta^4) + (dlam cos phi)^4 / 15
    (2 - tan^2 phi)] (Bowring's form): independent of PROJ."""
    k0 = 0.9996
    e2 = WGS84_F * (2.0 - WGS84_F)
    ep2 = e2 / (1.0 - e2)
    phi, dlam = np.radians(lat_deg), np.radians(lon_deg - lon0_deg)
    T, C, A = np.tan(phi) ** 2, ep2 * np.cos(phi) ** 2, dlam * np.cos(phi)
    k = k0 * (
        1
        + (1 + C) * A**2 / 2
        + (5 - 4 * T + 42 * C + 13 * C**2 - 28 * ep2) * A**4 / 24
        + (61 - 148 * T + 16 * T**2) * A**6 / 720
    )
    gamma = dlam * np.sin(phi) * (1 + A**2 / 3 * (1 + 3 * C + 2 * C**2) + A**4 / 15 * (2 - T))
    return float(k), float(gamma)


def finite_difference_factors(easting_m: float, northing_m: float) -> tuple[float, float]:
    """k and gamma from the projection itself: geodesic steps of 10 m north, south, east and west
    (pyproj.Geod, the ellipsoid's own distance) projected to the grid (pyproj.Transformer): grid length /
    geodesic length (central differences: k's change along a step cancels), and the grid direction of
    true north (counter-clockwise from grid north)."""
    import pyproj

    to_geographic = pyproj.Transformer.from_crs(ZONE_33N, "EPSG:4326", always_xy=True)
    to_grid = pyproj.Transformer.from_crs("EPSG:4326", ZONE_33N, always_xy=True)
    geod = pyproj.Geod(ellps="WGS84")
    lon, lat = to_geographic.transform(easting_m, northing_m)
    step_m = 10.0

    def grid_step(azimuth_deg: float) -> np.ndarray:
        ends = [geod.fwd(lon, lat, azimuth_deg + turn, step_m / 2)[:2] for turn in (0.0, 180.0)]
        (e1, n1), (e0, n0) = (to_grid.transform(*end) for end in ends)
        return np.array([e1 - e0, n1 - n0])

    north, east = grid_step(0.0), grid_step(90.0)
    k = 0.5 * (np.linalg.norm(north) + np.linalg.norm(east)) / step_m
    return float(k), float(np.arctan2(-north[0], north[1]))


@pytest.mark.parametrize(
    "easting_m, northing_m", [(500_000.0, 4_000_000.0), (300_000.0, 5_000_000.0), (750_000.0, 6_500_000.0)]
)
def test_scale_factor_and_convergence_against_the_projection(easting_m: float, northing_m: float) -> None:
    from cpsgraph.campaign.crs import grid_factors, resolve_crs

    k, gamma_rad, lon_deg, lat_deg = grid_factors(resolve_crs(ZONE_33N, "test"), easting_m, northing_m)
    k_fd, gamma_fd = finite_difference_factors(easting_m, northing_m)
    k_snyder, gamma_snyder = snyder_utm_factors(lon_deg, lat_deg)
    # measured: k within 1.1e-10 of both; gamma 1.2e-11 rad of the differences, 5e-10 of the series (truncated)
    assert k == pytest.approx(k_fd, abs=3e-10) and k == pytest.approx(k_snyder, abs=3e-10)
    assert gamma_rad == pytest.approx(gamma_fd, abs=1e-9) and gamma_rad == pytest.approx(gamma_snyder, abs=1e-9)
    if easting_m == 500_000.0:  # on the central meridian: k0 and no convergence
        assert k == pytest.approx(0.9996, abs=1e-10) and abs(gamma_rad) < 1e-12


def set_crs(campaign: Path, crs: str) -> Path:
    """``campaign.yaml`` with ``crs`` set."""
    import yaml

    path = campaign / "campaign.yaml"
    info = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    path.write_text(yaml.safe_dump({**info, "crs": crs}, sort_keys=False), encoding="utf-8")
    return campaign


GRID_SHIFT_M = np.array([700_000.0, 4_000_000.0, 250.0])  # 200 km east of the central meridian, ~36 deg N


@pytest.fixture(scope="module")
def grid_maps(maps: dict[str, Path]) -> tuple[Path, Path]:
    """The campaign at E 700 000, N 4 000 000 mapped as local ENU (ground) and as a zone 33N campaign."""
    root = maps["origin"].parent
    ground = shifted_campaign(root / "run", root / "campaign_ground", GRID_SHIFT_M)
    grid = set_crs(shifted_campaign(root / "run", root / "campaign_grid", GRID_SHIFT_M), ZONE_33N)
    map_campaign(ground, root / "map_ground", progress=False)
    map_campaign(grid, root / "map_grid", progress=False)
    return root / "map_ground", root / "map_grid"


def hand_reduced(points_xyz: np.ndarray, centre_xy: np.ndarray, k: float, gamma_rad: float) -> np.ndarray:
    """Ground positions to the grid by hand: scaled by k and turned by gamma about the control."""
    c, s = np.cos(gamma_rad), np.sin(gamma_rad)
    out = np.array(points_xyz, dtype=np.float64, copy=True)
    d = out[:, :2] - centre_xy
    out[:, :2] = centre_xy + k * d @ np.array([[c, -s], [s, c]]).T
    return out


def test_a_crs_campaign_is_the_ground_campaign_reduced_by_hand(grid_maps: tuple[Path, Path]) -> None:
    ground, grid = grid_maps
    import pyproj

    lon, lat = pyproj.Transformer.from_crs(ZONE_33N, "EPSG:4326", always_xy=True).transform(*GRID_SHIFT_M[:2])
    k, gamma = snyder_utm_factors(lon, lat)
    assert (k - 1.0) * 1e6 == pytest.approx(92.9, abs=0.1)  # 200 km off the central meridian
    centre = GRID_SHIFT_M[:2]  # the control: the first stop
    summary = json.loads((grid / "summary.json").read_text())
    assert summary["crs"]["crs"] == ZONE_33N and summary["crs"]["scale_factor"] == pytest.approx(k, abs=1e-9)
    assert "crs" not in json.loads((ground / "summary.json").read_text())
    last_ground = np.array([json.loads((ground / "summary.json").read_text())["last_position_m"]])
    np.testing.assert_allclose(
        summary["last_position_m"], hand_reduced(last_ground, centre, k, gamma)[0], rtol=0, atol=TOLERANCE_M
    )
    # the trajectory: positions scaled and turned, orientations turned by the convergence
    _, poses_ground = read_tum(ground / "trajectory_estimate.tum")
    _, poses_grid = read_tum(grid / "trajectory_estimate.tum")
    np.testing.assert_allclose(
        poses_grid[:, :3, 3], hand_reduced(poses_ground[:, :3, 3], centre, k, gamma), rtol=0, atol=TOLERANCE_M
    )
    Rz = np.array([[np.cos(gamma), -np.sin(gamma), 0.0], [np.sin(gamma), np.cos(gamma), 0.0], [0.0, 0.0, 1.0]])
    # measured: 1.9e-8 rad apart (the weights of a reduced shot differ by ~k - 1: 0.2 um at 10 m)
    np.testing.assert_allclose(poses_grid[:, :3, :3], Rz @ poses_ground[:, :3, :3], rtol=0, atol=1e-7)
    # every raw point of the map (the scans measure ground distances too)
    laz_ground, laz_grid = read_laz(ground / "map.laz"), read_laz(grid / "map.laz")
    np.testing.assert_allclose(
        laz_grid.points_xyz, hand_reduced(laz_ground.points_xyz, centre, k, gamma), rtol=0, atol=2 * LAS_STEP_M
    )
    # map.e57: rigid poses on the grid, points scaled so that the pose places them where map.laz has them
    placed = [
        s.points_scanner_xyz @ s.T_world_scanner[:3, :3].T + s.T_world_scanner[:3, 3]
        for s in read_e57_scans(grid / "map.e57")
    ]
    np.testing.assert_allclose(
        np.vstack(placed), laz_grid.points_xyz, rtol=0, atol=LAS_STEP_M
    )  # e57 float32: ~1 um at 10 m


def test_crs_is_in_the_las_e57_and_recording(grid_maps: tuple[Path, Path]) -> None:
    import laspy
    import pyproj

    from cpsgraph.io.e57 import read_e57_crs

    ground, grid = grid_maps
    las = laspy.read(grid / "map.laz")
    assert las.header.global_encoding.wkt and str(las.header.version) == "1.4"
    assert las.header.parse_crs() == pyproj.CRS(ZONE_33N)
    assert np.all(np.asarray(las.return_number) >= 1)
    assert pyproj.CRS.from_wkt(read_e57_crs(grid / "map.e57")) == pyproj.CRS(ZONE_33N)
    assert read_recording_origin(grid / "recording.rrd")[1] == ZONE_33N
    # without a CRS: nothing claimed
    assert not laspy.read(ground / "map.laz").header.global_encoding.wkt
    assert read_e57_crs(ground / "map.e57") == "" and read_recording_origin(ground / "recording.rrd")[1] == ""


def set_log_crs(log_dir: Path, crs: str, **extra: str) -> Path:
    """``log.yaml`` with ``crs`` (and ``extra``) set; a format-1 log (no log.yaml) stays format 1."""
    import yaml

    path = log_dir / "log.yaml"
    settings = yaml.safe_load(path.read_text(encoding="utf-8")) if path.is_file() else {"format_version": 1}
    path.write_text(yaml.safe_dump({**settings, "crs": crs, **extra}, sort_keys=False), encoding="utf-8")
    return log_dir


def read_estimates(path: Path) -> dict[str, tuple[np.ndarray, float | None]]:
    """estimates.csv: name -> (x, y, z, m), yaw (rad; None for a point)."""
    with path.open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    return {
        row["name"]: (
            np.array([float(row["x_m"]), float(row["y_m"]), float(row["z_m"])]),
            float(row["yaw_rad"]) if row["yaw_rad"] else None,
        )
        for row in rows
    }


@pytest.fixture(scope="module")
def solved_logs(maps: dict[str, Path]) -> tuple[Path, Path]:
    """``cpsgraph solve LOG`` of the campaign's log at E 700 000, N 4 000 000 as local ENU (ground)
    and with ``log.yaml`` ``crs: EPSG:32633`` (grid): the log alone, no campaign.yaml."""
    from helpers import run_cli

    root = maps["origin"].parent
    out = []
    for name, crs in (("solve_ground", ""), ("solve_grid", ZONE_33N)):
        campaign = shifted_campaign(root / "run", root / name, GRID_SHIFT_M)
        if crs:
            set_log_crs(campaign / "log", crs)
        assert run_cli("solve", str(campaign / "log"), "--out", str(campaign / "solved")) == 0
        out.append(campaign / "solved")
    return out[0], out[1]


def test_solve_reduces_a_log_yaml_crs_as_by_hand(solved_logs: tuple[Path, Path]) -> None:
    """The same reduction by hand as the campaign's (test above), on ``cpsgraph solve``'s estimates.csv:
    every stop and point scaled by k and turned by gamma about the control, yaws plus gamma."""
    import pyproj

    ground, grid = solved_logs
    lon, lat = pyproj.Transformer.from_crs(ZONE_33N, "EPSG:4326", always_xy=True).transform(*GRID_SHIFT_M[:2])
    k, gamma = snyder_utm_factors(lon, lat)
    summary = json.loads((grid / "summary.json").read_text())
    assert summary["crs"]["crs"] == ZONE_33N and summary["crs"]["scale_factor"] == pytest.approx(k, abs=1e-9)
    assert summary["crs"]["convergence_rad"] == pytest.approx(gamma, abs=1e-9)
    assert "crs" not in json.loads((ground / "summary.json").read_text())
    estimates_ground, estimates_grid = read_estimates(ground / "estimates.csv"), read_estimates(grid / "estimates.csv")
    assert list(estimates_grid) == list(estimates_ground) and len(estimates_grid) > 3
    names = list(estimates_ground)
    xyz_ground = np.array([estimates_ground[n][0] for n in names])
    xyz_grid = np.array([estimates_grid[n][0] for n in names])
    np.testing.assert_allclose(xyz_grid, hand_reduced(xyz_ground, GRID_SHIFT_M[:2], k, gamma), rtol=0, atol=TOLERANCE_M)
    assert np.max(np.abs(xyz_grid - xyz_ground)) > 10 * TOLERANCE_M  # the reduction is there to see
    for name in names:
        yaw_ground, yaw_grid = estimates_ground[name][1], estimates_grid[name][1]
        if yaw_ground is not None:
            assert np.remainder(yaw_grid - yaw_ground - gamma + np.pi, 2 * np.pi) - np.pi == pytest.approx(0, abs=1e-7)


def test_log_yaml_crs_is_the_campaign_yaml_crs(maps: dict[str, Path], tmp_path: Path) -> None:
    """One code path: a campaign whose CRS is in log.yaml reads exactly as one with it in campaign.yaml,
    and naming it in both (spelled differently) is the same."""
    import pyproj

    from cpsgraph.campaign.folder import read_campaign

    source = maps["origin"].parent / "run"
    by_campaign = set_crs(shifted_campaign(source, tmp_path / "a", GRID_SHIFT_M), ZONE_33N)
    by_log = shifted_campaign(source, tmp_path / "b", GRID_SHIFT_M)
    set_log_crs(by_log / "log", ZONE_33N)
    both = set_crs(shifted_campaign(source, tmp_path / "c", GRID_SHIFT_M), pyproj.CRS(ZONE_33N).to_wkt())
    set_log_crs(both / "log", ZONE_33N)
    reference = read_campaign(by_campaign)
    for folder in (read_campaign(by_log), read_campaign(both)):
        assert folder.grid is not None and reference.grid is not None
        assert folder.grid.scale_factor == reference.grid.scale_factor
        assert folder.grid.convergence_rad == reference.grid.convergence_rad
        np.testing.assert_array_equal(folder.log.shots_rae, reference.log.shots_rae)
        assert folder.log.odometry == reference.log.odometry
        assert {n: e.yaw_rad for n, e in folder.log.control.items()} == {
            n: e.yaw_rad for n, e in reference.log.control.items()
        }
        assert folder.log.settings.crs == ""  # reduced: a log written from it is not reduced twice


@pytest.mark.parametrize(
    "campaign_yaml, log_yaml, says",
    [
        ({"crs": ZONE_33N}, {"crs": "EPSG:32634"}, "name different coordinate reference systems"),
        ({"crs": ZONE_33N, "control_yaw": "true_north"}, {"crs": ZONE_33N, "control_yaw": "grid_north"}, "differ"),
    ],
)
def test_campaign_yaml_and_log_yaml_disagreeing_is_one_line(
    maps: dict[str, Path], tmp_path: Path, campaign_yaml: dict, log_yaml: dict, says: str
) -> None:
    import yaml

    from cpsgraph.campaign.folder import read_campaign
    from cpsgraph.errors import ConfigError

    campaign = shifted_campaign(maps["origin"].parent / "run", tmp_path / "campaign", GRID_SHIFT_M)
    path = campaign / "campaign.yaml"
    info = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    path.write_text(yaml.safe_dump({**info, **campaign_yaml}, sort_keys=False), encoding="utf-8")
    set_log_crs(campaign / "log", **log_yaml)
    with pytest.raises(ConfigError) as error:
        read_campaign(campaign)
    message = str(error.value)
    assert message.startswith(f"{path}: ") and f"{campaign / 'log' / 'log.yaml'}: " in message
    assert says in message and "\n" not in message


def test_a_bad_log_yaml_crs_is_one_line_naming_log_yaml(maps: dict[str, Path], tmp_path: Path) -> None:
    from cpsgraph.campaign.crs import reduce_to_crs
    from cpsgraph.campaign.log import read_log
    from cpsgraph.errors import ConfigError

    log_dir = shutil.copytree(maps["origin"].parent / "campaign_utm" / "log", tmp_path / "log")
    set_log_crs(log_dir, "EPSG:4326")
    with pytest.raises(ConfigError) as error:
        reduce_to_crs(read_log(log_dir))
    assert str(error.value).startswith(f"{log_dir / 'log.yaml'}: crs 'EPSG:4326'") and "not a projected" in str(
        error.value
    )


def test_export_gama_ignores_the_log_yaml_crs(solved_logs: tuple[Path, Path], tmp_path: Path) -> None:
    """``cpsgraph export gama`` writes the log as measured (ground), with or without a CRS."""
    from helpers import run_cli

    ground, grid = (solved.parent / "log" for solved in solved_logs)
    assert run_cli("export", "gama", str(ground), "--out", str(tmp_path / "ground.gkf")) == 0
    assert run_cli("export", "gama", str(grid), "--out", str(tmp_path / "grid.gkf")) == 0
    named_as_ground = (tmp_path / "grid.gkf").read_text().replace("grid", "ground")
    assert named_as_ground == (tmp_path / "ground.gkf").read_text()  # the <description> names the log and file


def test_a_campaign_without_crs_reads_the_log_unchanged(maps: dict[str, Path]) -> None:
    from cpsgraph.campaign.folder import read_campaign
    from cpsgraph.campaign.log import read_log

    campaign = maps["origin"].parent / "campaign_origin"
    folder = read_campaign(campaign)
    log = read_log(campaign / "log")
    assert folder.grid is None
    np.testing.assert_array_equal(folder.log.shots_rae, log.shots_rae)
    assert folder.log.odometry == log.odometry
    assert {n: e.yaw_rad for n, e in folder.log.control.items()} == {n: e.yaw_rad for n, e in log.control.items()}


@pytest.mark.parametrize(
    "crs, says",
    [
        ("EPSG:4326", "is not a projected CRS"),
        ("EPSG:99999999", "is not a coordinate reference system"),
        ("EPSG:3857", "scale factor"),
    ],
)
def test_a_bad_crs_is_one_line_naming_campaign_yaml(maps: dict[str, Path], tmp_path: Path, crs: str, says: str) -> None:
    from cpsgraph.campaign.folder import read_campaign
    from cpsgraph.errors import ConfigError

    campaign = shutil.copytree(maps["origin"].parent / "campaign_utm", tmp_path / "campaign")
    set_crs(campaign, crs)
    with pytest.raises(ConfigError) as error:
        read_campaign(campaign)
    message = str(error.value)
    assert message.startswith(f"{campaign / 'campaign.yaml'}: crs '{crs}'") and says in message and "\n" not in message


def test_a_georeferenced_scan_is_named_never_a_scratch_output(maps: dict[str, Path], tmp_path: Path) -> None:
    """A scan exported in UTM (E 500 000, N 4 000 000) instead of its scanner frame: the message names
    that input file; no output appears."""
    from cpsgraph.errors import MappingError

    campaign = shutil.copytree(maps["origin"].parent / "campaign_utm", tmp_path / "campaign")
    scan = campaign / "scans" / "P0001.ply"
    write_las(campaign / "scans" / "P0001.las", read_ply(scan) + SHIFTS_M["utm"])
    scan.unlink()
    with pytest.raises(MappingError) as error:
        map_campaign(campaign, tmp_path / "out", progress=False)
    message = str(error.value)
    assert (
        message.startswith(f"{campaign / 'scans' / 'P0001.las'}: not in the scanner frame") and "partial" not in message
    )
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.parametrize("control_yaw", ["true_north", "grid_north"])
def test_the_log_reduced_to_the_grid_by_hand(maps: dict[str, Path], control_yaw: str) -> None:
    """Each shot's horizontal component times k, its vertical one kept; odometry times k; the control
    yaw turned by gamma (true_north) or kept (grid_north)."""
    from dataclasses import replace

    from cpsgraph.campaign.crs import grid_reduction, reduce_log_to_grid
    from cpsgraph.campaign.log import read_log

    log = read_log(maps["origin"].parent / "campaign_utm" / "log")
    rae = log.shots_rae.copy()
    rae[0, 0] = np.nan  # a direction without its distance
    rae[1, 2] = np.nan  # a slope distance without its elevation
    log = replace(log, shots_rae=rae)
    reduction = replace_factors(grid_reduction(ZONE_33N, log, "campaign.yaml: crs"), 1.0004, 0.02)
    grid = reduce_log_to_grid(log, reduction, control_yaw)
    r, el = log.shots_rae[:, 0], log.shots_rae[:, 2]
    r_grid, el_grid = grid.shots_rae[:, 0], grid.shots_rae[:, 2]
    np.testing.assert_allclose(r_grid * np.cos(el_grid), 1.0004 * r * np.cos(el), rtol=1e-15, atol=0)
    np.testing.assert_allclose(r_grid * np.sin(el_grid), r * np.sin(el), rtol=1e-15, atol=1e-15)
    assert np.isnan(r_grid[0]) and np.tan(el_grid[0]) == pytest.approx(np.tan(el[0]) / 1.0004, rel=1e-14)
    assert np.isnan(el_grid[1]) and r_grid[1] == pytest.approx(1.0004 * r[1], rel=1e-15)
    np.testing.assert_array_equal(grid.shots_rae[:, 1], log.shots_rae[:, 1])
    assert [o[2:4] for o in grid.odometry] == [(1.0004 * o[2], 1.0004 * o[3]) for o in log.odometry]
    for name, entry in log.control.items():
        np.testing.assert_array_equal(grid.control[name].xyz_m, entry.xyz_m)
        if entry.yaw_rad is not None:
            turned = entry.yaw_rad + (0.02 if control_yaw == "true_north" else 0.0)
            assert grid.control[name].yaw_rad == pytest.approx(turned, abs=1e-15)


def replace_factors(reduction: object, k: float, gamma_rad: float) -> object:
    """A reduction with round factors (to check the arithmetic by hand)."""
    from dataclasses import replace

    return replace(reduction, scale_factor=k, convergence_rad=gamma_rad)
