"""Laser scanner geometry, range gating, masking and the scene raycaster."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from cpsgraph.errors import ConfigError
from cpsgraph.geometry import as_pose_matrix
from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.scan import simulate_scan
from cpsgraph.sim.scene import SceneConfig, SceneRaycaster, build_scene_mesh, load_scene, parse_scene
from cpsgraph.sim.terrain import TerrainConfig

DATASETS = Path(__file__).resolve().parents[1] / "datasets"


def wall_raycaster(distance_m: float, thickness_m: float = 1.0, half_extent_m: float = 500.0) -> SceneRaycaster:
    """A huge wall whose near face is the plane x = distance_m."""
    scene = SceneConfig.model_validate(
        {
            "boxes": [
                {
                    "center_xyz_m": [distance_m + 0.5 * thickness_m, 0.0, 0.0],
                    "size_xyz_m": [thickness_m, 2 * half_extent_m, 2 * half_extent_m],
                }
            ]
        }
    )
    return SceneRaycaster.from_scene(scene, TerrainConfig())


def bare_config(**overrides: object) -> LaserScannerConfig:
    """No noise, no mount offset, no body mask, coarse angles (fast)."""
    fields: dict[str, object] = dict(
        range_sigma_m=0.0, mount_xyz_m=(0.0, 0.0, 0.0), body_mask=None, slit_step_deg=1.0, table_step_deg=2.0
    )
    fields.update(overrides)
    return LaserScannerConfig.model_validate(fields)


def test_full_resolution_ray_count_is_361_by_720() -> None:
    directions = LaserScannerConfig().directions_scanner()
    assert directions.shape == (361 * 720, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    elevation_deg = np.rad2deg(np.arcsin(directions[:, 2]))
    assert elevation_deg.min() == pytest.approx(-90.0) and elevation_deg.max() == pytest.approx(90.0)
    assert LaserScannerConfig(decimation=4).directions_scanner().shape == (91 * 180, 3)
    # Row k * 361 + j: table angle k * 0.5 deg, elevation -90 + j * 0.5 deg (up positive).
    np.testing.assert_allclose(directions[0], [0.0, 0.0, -1.0], atol=1e-12)
    el, psi = np.deg2rad(30.0), np.deg2rad(45.0)
    expected = [np.cos(el) * np.cos(psi), np.cos(el) * np.sin(psi), np.sin(el)]
    np.testing.assert_allclose(directions[90 * 361 + 240], expected, atol=1e-12)


def test_wall_ranges_are_distance_over_cosine() -> None:
    d = 10.0
    config = bare_config()
    scan = simulate_scan(wall_raycaster(d), np.eye(4), config, np.random.default_rng(0))
    directions = scan.points_scanner_xyz / scan.ranges_m[:, None]
    np.testing.assert_allclose(directions, config.directions_scanner()[scan.ray_index], atol=1e-12)
    # Every point lies on the plane x = d and its range is d / cos(angle to the wall normal).
    np.testing.assert_allclose(scan.points_scanner_xyz[:, 0], d, atol=2e-4)
    np.testing.assert_allclose(scan.ranges_m, d / directions[:, 0], rtol=1e-5)
    # Exactly the rays towards the wall that reach it within 80 m return (up to float32 edge rays).
    all_directions = config.directions_scanner()
    expected = all_directions[:, 0] * config.max_range_m >= d
    assert abs(len(scan) - int(expected.sum())) <= 4
    assert len(scan) > 1000
    # The horizontal forward beam (elevation 0, table 0) hits at exactly d; +30 deg points up.
    forward = np.argmin(np.linalg.norm(directions - [1.0, 0.0, 0.0], axis=1))
    assert scan.ranges_m[forward] == pytest.approx(d, abs=1e-4)
    up30 = np.array([np.cos(np.deg2rad(30.0)), 0.0, np.sin(np.deg2rad(30.0))])
    i = np.argmin(np.linalg.norm(directions - up30, axis=1))
    np.testing.assert_allclose(scan.points_scanner_xyz[i], [d, 0.0, d * np.tan(np.deg2rad(30.0))], atol=1e-3)


def test_yawed_body_sees_the_wall_in_its_own_frame() -> None:
    """Body yawed +90 deg: the world wall x = d is now to the body's right (-y)."""
    d = 8.0
    T_world_body = gtsam.Pose3(gtsam.Rot3.Yaw(np.pi / 2), gtsam.Point3(0.0, 0.0, 0.0))
    scan = simulate_scan(wall_raycaster(d), T_world_body, bare_config(), np.random.default_rng(0))
    np.testing.assert_allclose(scan.points_scanner_xyz[:, 1], -d, atol=2e-4)


def test_box_front_face_only() -> None:
    scene = SceneConfig.model_validate({"boxes": [{"center_xyz_m": [5.0, 0.0, 0.0], "size_xyz_m": [2.0, 2.0, 2.0]}]})
    config = bare_config(slit_step_deg=0.5, table_step_deg=0.5)
    scan = simulate_scan(SceneRaycaster.from_scene(scene, TerrainConfig()), np.eye(4), config, np.random.default_rng(0))
    p = scan.points_scanner_xyz
    np.testing.assert_allclose(p[:, 0], 4.0, atol=2e-4)
    assert np.all(np.abs(p[:, 1:]) <= 1.0 + 1e-4)
    u = config.directions_scanner()
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = (u[:, 0] > 0) & (np.abs(4.0 * u[:, 1] / u[:, 0]) <= 1.0) & (np.abs(4.0 * u[:, 2] / u[:, 0]) <= 1.0)
    assert len(p) == pytest.approx(int(hits.sum()), abs=6)
    assert len(p) > 100


def test_max_range_drops_far_targets() -> None:
    config = bare_config()
    assert len(simulate_scan(wall_raycaster(85.0), np.eye(4), config, np.random.default_rng(0))) == 0
    near = simulate_scan(wall_raycaster(75.0), np.eye(4), config, np.random.default_rng(0))
    assert len(near) > 0 and near.ranges_m.max() <= config.max_range_m


def test_min_range_drops_close_returns() -> None:
    raycaster = wall_raycaster(0.2)
    kept = simulate_scan(raycaster, np.eye(4), bare_config(min_range_m=0.3), np.random.default_rng(0))
    everything = simulate_scan(raycaster, np.eye(4), bare_config(min_range_m=0.0), np.random.default_rng(0))
    assert np.any(everything.ranges_m < 0.3)  # the check below is not vacuous
    assert kept.ranges_m.min() >= 0.3
    assert len(kept) == int(np.sum(everything.ranges_m >= 0.3))


def test_body_mask_drops_points_inside_the_body_box() -> None:
    scene = SceneConfig.model_validate({"hall": {"center_xy_m": [0.0, 0.0], "size_xyz_m": [20.0, 20.0, 5.0]}})
    raycaster = SceneRaycaster.from_scene(scene, TerrainConfig())
    mount = (0.1, 0.0, 0.8)
    unmasked = simulate_scan(raycaster, np.eye(4), bare_config(mount_xyz_m=mount), np.random.default_rng(0))
    config = bare_config(mount_xyz_m=mount, body_mask={"min_xyz_m": (-0.6, -0.45, -0.2), "max_xyz_m": (0.6, 0.45, 0.7)})
    masked = simulate_scan(raycaster, np.eye(4), config, np.random.default_rng(0))

    def inside(scan_points: np.ndarray) -> np.ndarray:
        p_body = scan_points + np.asarray(mount)
        return np.all((p_body >= [-0.6, -0.45, -0.2]) & (p_body <= [0.6, 0.45, 0.7]), axis=1)

    assert inside(unmasked.points_scanner_xyz).sum() > 10  # floor under the robot is seen without a mask
    assert inside(masked.points_scanner_xyz).sum() == 0
    assert len(masked) == len(unmasked) - inside(unmasked.points_scanner_xyz).sum()


@pytest.mark.parametrize("min_range_m", [0.3, 0.9])  # every ray returns in the hall / the floor nearby is gated
@pytest.mark.parametrize("mount_z_m", [0.6, 0.85])  # scanner inside / above the body box
def test_body_mask_of_a_tilted_mount_is_the_point_in_box_test(mount_z_m: float, min_range_m: float) -> None:
    """The mask works on range intervals per ray: it drops exactly the noisy points a body-frame box test drops."""
    scene = SceneConfig.model_validate({"hall": {"center_xy_m": [0.0, 0.0], "size_xyz_m": [20.0, 20.0, 5.0]}})
    raycaster = SceneRaycaster.from_scene(scene, TerrainConfig())
    mount = dict(
        mount_xyz_m=(0.15, -0.05, mount_z_m),
        mount_rpy_rad=(0.2, -0.3, 0.7),
        range_sigma_m=0.02,
        min_range_m=min_range_m,
    )
    lo, hi = np.array([-0.6, -0.45, -0.2]), np.array([0.6, 0.45, 0.7])
    unmasked = simulate_scan(raycaster, np.eye(4), bare_config(**mount), np.random.default_rng(3))
    config = bare_config(**mount, body_mask={"min_xyz_m": tuple(lo), "max_xyz_m": tuple(hi)})
    masked = simulate_scan(raycaster, np.eye(4), config, np.random.default_rng(3))
    T = config.T_body_scanner
    p_body = unmasked.points_scanner_xyz @ T[:3, :3].T + T[:3, 3]
    inside = np.all((p_body >= lo) & (p_body <= hi), axis=1)
    assert 100 < inside.sum() < len(unmasked) // 2
    assert (len(unmasked) < unmasked.n_rays) == (min_range_m > 0.3)  # both paths of the mask are tested
    np.testing.assert_array_equal(masked.ray_index, unmasked.ray_index[~inside])
    np.testing.assert_array_equal(masked.ranges_m, unmasked.ranges_m[~inside])


def test_noise_is_seeded_and_has_the_stated_sigma() -> None:
    config = bare_config(range_sigma_m=0.01)
    raycaster = wall_raycaster(10.0)
    a = simulate_scan(raycaster, np.eye(4), config, np.random.default_rng(7))
    b = simulate_scan(raycaster, np.eye(4), config, np.random.default_rng(7))
    np.testing.assert_array_equal(a.points_scanner_xyz, b.points_scanner_xyz)
    true_range_m = 10.0 / (a.points_scanner_xyz[:, 0] / a.ranges_m)  # direction is exact, range noisy
    errors_m = a.ranges_m - true_range_m
    assert np.std(errors_m) == pytest.approx(0.01, rel=0.05)
    assert abs(np.mean(errors_m)) < 0.001


def test_quantisation_rounds_ranges() -> None:
    config = bare_config(range_sigma_m=0.0, range_quantisation_m=0.01)
    scan = simulate_scan(wall_raycaster(10.003), np.eye(4), config, np.random.default_rng(0))
    np.testing.assert_allclose(scan.ranges_m / 0.01, np.round(scan.ranges_m / 0.01), atol=1e-9)


def test_line_of_sight_and_distance() -> None:
    raycaster = wall_raycaster(5.0)
    a = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([[4.0, 1.0, 0.0], [7.0, 0.0, 0.0], [5.0, 0.0, 0.0]])  # free, through the wall, on it
    np.testing.assert_array_equal(raycaster.line_of_sight_many(a, b), [True, False, True])
    assert raycaster.line_of_sight(a[0], b[0]) and not raycaster.line_of_sight(a[1], b[1])
    distances = raycaster.distance_to_surface([[0.0, 0.0, 0.0], [4.5, 3.0, -2.0]])
    np.testing.assert_allclose(distances, [5.0, 0.5], atol=1e-5)
    np.testing.assert_allclose(raycaster.cast([[0.0, 0.0, 0.0]], [[3.0, 0.0, 0.0]]), [5.0], atol=1e-5)
    assert np.isinf(raycaster.cast([[0.0, 0.0, 0.0]], [[-1.0, 0.0, 0.0]])[0])


def test_ground_follows_terrain_and_hall_is_closed() -> None:
    terrain = TerrainConfig(slope_x=0.05, undulation_amplitude_m=0.2, undulation_wavelength_m=20.0)
    scene = SceneConfig.model_validate({"ground": {"min_xy_m": [-10, -10], "max_xy_m": [10, 10], "step_m": 0.25}})
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    xy = np.random.default_rng(1).uniform(-9, 9, size=(50, 2))
    t = raycaster.cast(np.column_stack([xy, np.full(50, 20.0)]), np.tile([0.0, 0.0, -1.0], (50, 1)))
    np.testing.assert_allclose(20.0 - t, terrain.height(xy[:, 0], xy[:, 1]), atol=0.01)

    hall = SceneConfig.model_validate({"hall": {"center_xy_m": [1.0, 2.0], "size_xyz_m": [10.0, 6.0, 4.0]}})
    mesh = build_scene_mesh(hall, TerrainConfig())
    directions = np.random.default_rng(2).normal(size=(500, 3))
    assert np.all(np.isfinite(SceneRaycaster(mesh).cast(np.tile([1.0, 2.0, 1.0], (500, 1)), directions)))
    normals = np.asarray(mesh.triangle_normals)
    centers = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)].mean(axis=1)
    assert np.all(np.sum(normals * ([1.0, 2.0, 2.0] - centers), axis=1) > 0)  # faces point inwards


@pytest.mark.parametrize("name", ["indoor_hall", "outdoor_building", "long_distance"])
def test_datasets_load_and_scan(name: str) -> None:
    scene, terrain = load_scene(DATASETS / f"{name}.yaml")
    raycaster = SceneRaycaster.from_scene(scene, terrain)
    start = {"indoor_hall": (0.0, 0.0), "outdoor_building": (-8.0, -2.0), "long_distance": (0.0, 0.0)}[name]
    T = np.eye(4)
    T[:3, 3] = [*start, float(terrain.height(*start))]
    scan = simulate_scan(raycaster, T, LaserScannerConfig(decimation=4), np.random.default_rng(0))
    assert len(scan) > 0.3 * scan.n_rays if name == "indoor_hall" else len(scan) > 0.1 * scan.n_rays


def test_bad_scene_file_names_file_and_field(tmp_path: Path) -> None:
    path = tmp_path / "x.yaml"
    path.write_text("scene:\n  boxes:\n    - {center_xyz_m: [0, 0, 0], size_xyz_m: [1, -1, 1]}\n")
    with pytest.raises(ConfigError, match=r"x\.yaml: scene\.boxes\.0\.size_xyz_m: "):
        load_scene(path)
    path.write_text("scene:\n  hall: {center_xy_m: [0, 0], size_xyz_m: [4, 4, 3]}\nterrain: {slope_x: steep}\n")
    with pytest.raises(ConfigError, match=r"terrain\.slope_x"):
        load_scene(path)
    with pytest.raises(ConfigError, match="unknown top-level"):
        parse_scene({"scene": {"boxes": []}, "extra": 1}, "y.yaml")
    with pytest.raises(ConfigError, match="no geometry"):
        parse_scene({"scene": {}}, "y.yaml")
    with pytest.raises(ConfigError, match="missing.yaml: file not found"):
        load_scene(tmp_path / "missing.yaml")


def test_as_pose_matrix_accepts_pose3_and_rejects_bad_shapes() -> None:
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.2), gtsam.Point3(1.0, 2.0, 3.0))
    np.testing.assert_allclose(as_pose_matrix(pose), pose.matrix())
    with pytest.raises(ConfigError):
        as_pose_matrix(np.eye(3))


def test_distance_to_surface_is_exact_on_long_thin_faces() -> None:
    """Open3D's float32 compute_distance is ~5 mm off here; the float64 refinement is not."""
    size = np.array([48.0, 0.6, 0.6])
    scene = SceneConfig.model_validate({"boxes": [{"center_xyz_m": [19.5, 12.0, 7.4], "size_xyz_m": size.tolist()}]})
    raycaster = SceneRaycaster.from_scene(scene, TerrainConfig())
    rng = np.random.default_rng(0)
    on_surface = rng.uniform(-0.5, 0.5, size=(20000, 3)) * size
    axis = rng.integers(0, 3, size=20000)
    on_surface[np.arange(20000), axis] = rng.choice([-0.5, 0.5], size=20000) * size[axis]
    on_surface += [19.5, 12.0, 7.4]
    assert raycaster.distance_to_surface(on_surface).max() < 5e-5
    off = on_surface[:10] + [0.0, 0.0, 0.0]
    off[:, 2] = 7.4 + 0.3 + 0.25  # 0.25 m above the top face
    off[:, 0] = np.clip(off[:, 0], 0.0, 39.0)
    np.testing.assert_allclose(raycaster.distance_to_surface(off), 0.25, atol=1e-6)


@pytest.mark.parametrize("min_range_m", [0.3, 0.9])  # every ray returns / the floor nearby is gated
def test_scan_in_chunks_is_the_scan_in_one_piece(monkeypatch: pytest.MonkeyPatch, min_range_m: float) -> None:
    """The range pipeline (noise drawn chunk by chunk on a helper thread) changes no draw and no point."""
    import cpsgraph.sim.scan as scan_module
    from cpsgraph.sim.scan import ScannerEffectsConfig

    scene = SceneConfig.model_validate({"hall": {"center_xy_m": [0.0, 0.0], "size_xyz_m": [20.0, 20.0, 5.0]}})
    raycaster = SceneRaycaster.from_scene(scene, TerrainConfig())
    config = bare_config(
        mount_xyz_m=(0.1, 0.0, 0.8), min_range_m=min_range_m, range_sigma_m=0.02, range_quantisation_m=0.001,
        body_mask={"min_xyz_m": (-0.6, -0.45, -0.2), "max_xyz_m": (0.6, 0.45, 0.7)},
    )  # fmt: skip
    effects = ScannerEffectsConfig(range_bias_m=0.01, beam_divergence_mrad=4.4, encoder_sigma_deg=0.01)
    scans, states = [], []
    for chunk in (10**9, 1000):  # one piece; 33 chunks of 1000 returns
        monkeypatch.setattr(scan_module, "CHUNK_RETURNS", chunk)
        rng = np.random.default_rng(5)
        scans.append([simulate_scan(raycaster, np.eye(4), config, rng, effects) for _ in range(2)])
        states.append(rng.bit_generator.state)
    assert states[0] == states[1]
    for a, b in zip(*scans, strict=True):
        assert 0 < len(a) < a.n_rays  # the body mask dropped some returns
        np.testing.assert_array_equal(a.ray_index, b.ray_index)
        np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
        np.testing.assert_array_equal(a.points_scanner_xyz, b.points_scanner_xyz)
        assert b.points_scanner_xyz.flags.c_contiguous and b.ray_index.dtype == a.ray_index.dtype
