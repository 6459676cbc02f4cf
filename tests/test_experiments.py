"""The three mapping experiments (experiments/*.yaml) end to end, in reduced form (fast).

Reduced = the real experiment YAML with fewer stops and every 8th beam / table angle, and the error
sources off (pure instrument noise), where the solver's sigma must explain the error.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpsgraph.config import read_yaml
from cpsgraph.errors import ConfigError, SimulationError
from cpsgraph.progress import is_progress_line
from cpsgraph.sim.error_sources import ErrorSourcesConfig
from cpsgraph.studies.mapping_run import (
    OUTPUT_FILES,
    REQUIRED_RESULT_KEYS,
    deep_update,
    load_mapping_experiment,
    position_campaign,
    positioning_metrics,
    run_mapping,
)

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"
ERRORS_OFF = ErrorSourcesConfig().model_dump()  # every key at its default: pure instrument noise

# name -> (parent stops kept, expected number of scans)
REDUCED = {
    "indoor_hall": (7, 7),  # a scan at every stop
    "outdoor_building": (7, 4),  # a scan every second stop, plus the start
    "long_distance": (5, 5),
}


def reduced_data(name: str, n_stops: int, **extra: object) -> dict:
    data = read_yaml(EXPERIMENTS / f"{name}.yaml")
    overrides = {"scanner": {"decimation": 8}, "scenario": {"route": {"n_stops": n_stops}, "errors": ERRORS_OFF}}
    return deep_update(deep_update(data, overrides), dict(extra))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict]]:
    root = tmp_path_factory.mktemp("experiments")
    out = {}
    for name, (n_stops, _) in REDUCED.items():
        results = run_mapping(reduced_data(name, n_stops), EXPERIMENTS / f"{name}.yaml", root / name, progress=False)
        out[name] = (root / name, results)
    return out


@pytest.mark.parametrize("name", list(REDUCED))
def test_results_sane(runs: dict, name: str) -> None:
    out, results = runs[name]
    on_disk = json.loads((out / "results.json").read_text())
    assert set(REQUIRED_RESULT_KEYS) <= set(on_disk)
    assert on_disk["n_scans"] == REDUCED[name][1] == results["n_scans"]
    assert on_disk["n_stops"] == REDUCED[name][0]
    assert on_disk["distance_traveled_m"] > 0
    assert on_disk["final_error_percent"] == pytest.approx(
        100 * on_disk["final_position_error_m"] / on_disk["distance_traveled_m"]
    )
    # Pure instrument noise: the marginals explain the error.
    assert on_disk["final_position_error_m"] < 5.0 * on_disk["final_sigma_xyz_m"]
    assert 0 < on_disk["final_sigma_xy_m"] < 0.5
    assert on_disk["ate_rmse_m"] < 0.2
    # True poses: the map is as good as the range noise (projected on the surface normals).
    sigma = on_disk["scanner_range_sigma_m"]
    assert 0.3 * sigma < on_disk["map_accuracy_true_poses_rms_m"] <= 1.05 * sigma
    # Solved poses can only add to that floor.
    assert on_disk["map_accuracy_rms_m"] >= 0.999 * on_disk["map_accuracy_true_poses_rms_m"]
    assert on_disk["map_accuracy_mean_m"] <= on_disk["map_accuracy_rms_m"] <= on_disk["map_accuracy_p95_m"] * 3
    assert on_disk["runtime_s"] > 0 and on_disk["paper"]["final_error_percent"] > 0


@pytest.mark.parametrize("name", list(REDUCED))
def test_output_files_read_back(runs: dict, name: str) -> None:
    import laspy
    import rerun as rr

    from cpsgraph._open3d import import_open3d
    from cpsgraph.mapping import read_tum

    out, results = runs[name]
    for relative in OUTPUT_FILES:
        assert (out / relative).is_file(), relative
    o3d = import_open3d()
    ply = np.asarray(o3d.io.read_point_cloud(str(out / "map.ply")).points)
    assert len(ply) == results["n_map_points"] > 0
    las = laspy.read(str(out / "map.laz"))  # every raw point, world frame, scan id per point
    assert len(las.points) == results["n_raw_points"] > len(ply)
    assert sorted(set(np.asarray(las.point_source_id).tolist())) == list(range(results["n_scans"]))
    x_min, x_max = np.asarray(las.x).min(), np.asarray(las.x).max()  # 0.1 mm steps
    assert np.all(x_min - 1e-4 <= ply[:, 0]) and np.all(ply[:, 0] <= x_max + 1e-4)
    mesh = o3d.io.read_triangle_mesh(str(out / "truth" / "scene.ply"))
    assert len(mesh.triangles) > 0
    stamps_est, poses_est = read_tum(out / "trajectory_estimate.tum")
    stamps_true, poses_true = read_tum(out / "trajectory_truth.tum")
    assert len(stamps_est) == len(stamps_true) == results["n_scans"]
    assert np.array_equal(stamps_est, stamps_true) and np.all(np.diff(stamps_est) > 0)
    errors = np.linalg.norm(poses_est[:, :3, 3] - poses_true[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(errors**2)) == pytest.approx(results["ate_rmse_m"], rel=1e-6, abs=1e-9)
    chunks = list(rr.chunk.RrdReader(out / "recording.rrd").stream())
    entities = {c.entity_path for c in chunks}
    assert {
        "/world/scene",
        "/world/map",
        "/world/shots",
        "/world/scans/scan_000",
        "/world/trajectory/parent",
    } <= entities
    assert any(e.startswith("/world/covariance/parent_P") for e in entities)
    assert f"/world/scans/scan_{results['n_scans'] - 1:03d}" in entities
    assert (out / "error_growth.png").stat().st_size > 1000


def test_cli_solve_re_solves_the_log(runs: dict, tmp_path: Path) -> None:
    out, results = runs["indoor_hall"]
    proc = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "solve", str(out / "log"), "--out", str(tmp_path / "solved")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "solved" / "summary.json").read_text())
    assert summary["n_shots"] == results["n_shots"]
    assert summary["last_position_error_m"] == pytest.approx(results["final_position_error_m"], abs=1e-5)
    assert summary["last_sigma_xy_m"] == pytest.approx(results["final_sigma_xy_m"], rel=1e-3)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"map_voxel_m": -1.0}, "map_voxel_m"),
        ({"scanner": {"decimations": 2}}, "scanner.decimations"),
        ({"scene_file": "nope.yaml"}, "scene_file"),
    ],
)
def test_broken_config_one_line_naming_the_field(tmp_path: Path, change: dict, field: str) -> None:
    import yaml

    data = deep_update(read_yaml(EXPERIMENTS / "indoor_hall.yaml"), change)
    data["scene_file"] = str(REPO / "datasets" / "indoor_hall.yaml") if field != "scene_file" else data["scene_file"]
    config = tmp_path / "broken.yaml"
    config.write_text(yaml.safe_dump(data))
    proc = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "run", str(config), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip() and not is_progress_line(line)]
    assert len(lines) == 1, proc.stderr
    assert field in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_scenario_terrain_must_match_the_scene() -> None:
    data = reduced_data("long_distance", 3)
    data["scenario"]["terrain"] = {"z0_m": 0.0}
    with pytest.raises(ConfigError, match="scenario.terrain"):
        load_mapping_experiment(data, EXPERIMENTS / "long_distance.yaml")
    config, _, terrain = load_mapping_experiment(reduced_data("long_distance", 3), EXPERIMENTS / "long_distance.yaml")
    assert config.scenario.terrain == terrain and terrain.slope_x > 0


def test_failing_run_leaves_no_output_and_names_the_stop(tmp_path: Path) -> None:
    # Straight through the pillar row at y = -3 (pillar_s1 at x = 10).
    data = reduced_data("indoor_hall", 6, scenario={"route": {"waypoints_xy_m": [[2.0, -3.0], [30.0, -3.0]]}})
    out = tmp_path / "failed"
    with pytest.raises(SimulationError, match=r"stop (P|child)\w*\d{4}"):
        run_mapping(data, EXPERIMENTS / "indoor_hall.yaml", out, progress=False)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no partial folder left behind either


def test_error_sources_raise_the_error() -> None:
    """The configured (systematic) error sources raise the outdoor error far above pure instrument noise.

    No longer "near the paper's 1.36 %": outdoors the plausible magnitudes give ~0.4 % (paper 0.43 %),
    indoors only ~0.15 % (experiments/error_sources.md).
    """
    data = read_yaml(EXPERIMENTS / "outdoor_building.yaml")
    from cpsgraph.sim.scene import SceneRaycaster

    def rms_percent(d: dict) -> float:
        config, scene, terrain = load_mapping_experiment(d, EXPERIMENTS / "outdoor_building.yaml")
        raycaster = SceneRaycaster.from_scene(scene, terrain)
        p = [
            positioning_metrics(*position_campaign(config, raycaster, seed))["final_error_percent"] for seed in range(6)
        ]
        return float(np.sqrt(np.mean(np.square(p))))

    on = rms_percent(data)
    off = rms_percent(deep_update(data, {"scenario": {"errors": ERRORS_OFF}}))
    assert on > 4 * off
    assert on < 1.0
