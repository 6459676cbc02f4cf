"""One pipeline: `cpsgraph run` writes a campaign folder and maps it; `cpsgraph map` on that folder
gives the same map and figures from the files alone; bad campaign folders fail in one line."""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_experiments import EXPERIMENTS, reduced_data

from cpsgraph.campaign.folder import read_campaign
from cpsgraph.campaign.log import read_log
from cpsgraph.pipeline import cps_steps
from cpsgraph.progress import is_progress_line
from cpsgraph.studies.mapping_run import run_mapping

VOLATILE = {"timings", "runtime_s", "campaign"}


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpsgraph.cli", *args], capture_output=True, text=True, timeout=300)


def cli_here(capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch, *args: str) -> tuple[int, str]:
    """The CLI's main() in this process (exit code, stderr): the same error handling, no start-up cost."""
    from cpsgraph.cli import main

    monkeypatch.setattr(sys, "argv", ["cpsgraph", *args])
    capsys.readouterr()
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("pipeline") / "indoor"
    results = run_mapping(reduced_data("indoor_hall", 5), EXPERIMENTS / "indoor_hall.yaml", out, progress=False)
    return out, results


@pytest.fixture(scope="module")
def remapped(run_dir: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("remap") / "map"
    proc = cli("map", str(run_dir[0]), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "rerun" in proc.stdout + proc.stderr
    return out


def test_run_folder_is_a_campaign_folder(run_dir: tuple[Path, dict]) -> None:
    out, results = run_dir
    folder = read_campaign(out)
    assert folder.scan_stations == [f"P{k:04d}" for k in range(5)]
    assert folder.truth_dir == out / "truth"
    assert folder.info.map.voxel_m == results["map_voxel_m"]
    # The scans are in the scanner frame: the rig's mounting puts them around the true body pose.
    assert np.allclose(folder.rig.T_body_scanner[:3, 3], [0.0, 0.0, 0.8])


def test_map_reproduces_the_run_from_the_files(run_dir: tuple[Path, dict], remapped: Path) -> None:
    out, results = run_dir
    for name in ("map.ply", "trajectory_estimate.tum", "trajectory_truth.tum", "error_growth.png", "observations.csv"):
        assert (remapped / name).read_bytes() == (out / name).read_bytes(), name
    first = {k: v for k, v in json.loads((out / "summary.json").read_text()).items() if k not in VOLATILE}
    again = {k: v for k, v in json.loads((remapped / "summary.json").read_text()).items() if k not in VOLATILE}
    assert first == again
    for key in (
        "final_position_error_m",
        "map_accuracy_rms_m",
        "map_accuracy_true_poses_rms_m",
        "n_map_points",
        "ate_rmse_m",
    ):
        assert again[key] == results[key], key
    import laspy

    a, b = laspy.read(str(out / "map.laz")), laspy.read(str(remapped / "map.laz"))
    assert np.array_equal(np.asarray(a.x), np.asarray(b.x)) and len(a.points) == results["n_raw_points"]


def test_map_points_are_the_scans_placed_with_the_solved_poses(run_dir: tuple[Path, dict]) -> None:
    """Independent of the pipeline: every scan file moved with the TUM poses and the rig's mounting is
    map.laz (scan by scan, scan id per point), map.e57 holds the scans with those poses, and map.ply
    is the mean of the points in each voxel."""
    from cpsgraph.io.e57 import read_e57_scans
    from cpsgraph.io.laz import read_laz
    from cpsgraph.mapping import read_ply, read_tum

    out, results = run_dir
    folder = read_campaign(out)
    _, poses = read_tum(out / "trajectory_estimate.tum")
    laz = read_laz(out / "map.laz")
    e57 = read_e57_scans(out / "map.e57")
    assert [s.name for s in e57] == folder.scan_stations
    world = []
    for k, (T_world_body, stop) in enumerate(zip(poses, folder.scan_stations, strict=True)):
        p = read_ply(out / "scans" / f"{stop}.ply")
        T = T_world_body @ folder.rig.T_body_scanner
        world.append(p @ T[:3, :3].T + T[:3, 3])
        # TUM poses are printed to 12 digits, LAZ stores 0.1 mm steps.
        assert np.abs(laz.points_xyz[laz.scan_id == k] - world[-1]).max() < 0.6e-4
        assert np.allclose(e57[k].T_world_scanner, T, atol=1e-9)
        assert np.abs(e57[k].points_scanner_xyz - p).max() < 1e-5  # read back in single precision (~5 um at 80 m)
    points = np.vstack(world)
    assert len(laz.points_xyz) == len(points) == results["n_raw_points"]
    # Voxel centroids on a grid with its voxel centres on the world multiples of the voxel size (numpy
    # grouping, independent of the map's code).
    voxel = results["map_voxel_m"]
    origin = np.round(points[0] / voxel) * voxel
    _, inverse = np.unique(np.floor((points - origin) / voxel + 0.5).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse)
    centroids = np.column_stack([np.bincount(inverse, weights=points[:, i]) for i in range(3)]) / counts[:, None]
    mapped = read_ply(out / "map.ply")
    assert len(mapped) == len(centroids) == results["n_map_points"]
    assert np.abs(np.sort(mapped, axis=0) - np.sort(centroids, axis=0)).max() < 1e-6


def test_without_truth_no_evaluation(run_dir: tuple[Path, dict], tmp_path: Path, capsys, monkeypatch) -> None:
    campaign = tmp_path / "real"
    shutil.copytree(run_dir[0], campaign)
    shutil.rmtree(campaign / "truth")
    code, err = cli_here(capsys, monkeypatch, "map", str(campaign), "--out", str(tmp_path / "map"), "--method", "isam2")
    assert code == 0, err
    summary = json.loads((tmp_path / "map" / "summary.json").read_text())
    assert (
        summary["method"] == "isam2" and "map_accuracy_rms_m" not in summary and "final_position_error_m" not in summary
    )
    assert not (tmp_path / "map" / "trajectory_truth.tum").exists()
    assert summary["n_map_points"] > 0
    # iSAM2 and batch reach the same optimum: the same last stop to far below its sigma.
    batch = json.loads((run_dir[0] / "summary.json").read_text())
    assert np.allclose(summary["last_position_m"], batch["last_position_m"], atol=0.05 * batch["last_sigma_xy_m"])


def test_run_log_re_solves(run_dir: tuple[Path, dict], tmp_path: Path) -> None:
    out, results = run_dir
    proc = cli("solve", str(out / "log"), "--out", str(tmp_path / "solved"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "solved" / "summary.json").read_text())
    assert summary["last_position_error_m"] == pytest.approx(results["final_position_error_m"], abs=1e-6)


@pytest.mark.parametrize(
    ("breakage", "message"),
    [
        (lambda c: (c / "scans" / "P0001.ply").rename(c / "scans" / "X0001.ply"), "X0001 is not a parent stop"),
        (lambda c: (c / "rig.yaml").unlink(), "rig.yaml: not found"),
        (lambda c: (c / "scans" / "P0002.txt").write_text("1 2 3\n"), "P0002.txt: not a scan format"),
        (lambda c: shutil.copy(c / "scans" / "P0001.ply", c / "scans" / "P0001.pcd"), "two scans for station"),
        (lambda c: (c / "rig.yaml").write_text("scanner: {range_sigma_m: -1}\n"), "scanner.range_sigma_m"),
        (lambda c: shutil.rmtree(c / "log"), "log folder not found"),
    ],
)
def test_bad_campaign_one_line(
    run_dir: tuple[Path, dict], tmp_path: Path, breakage, message: str, capsys, monkeypatch
) -> None:
    campaign = tmp_path / "campaign"
    shutil.copytree(run_dir[0], campaign, ignore=shutil.ignore_patterns("recording.rrd", "map.*"))
    breakage(campaign)
    code, err = cli_here(capsys, monkeypatch, "map", str(campaign), "--out", str(tmp_path / "out"))
    assert code == 2
    lines = [line for line in err.strip().splitlines() if line.strip() and not is_progress_line(line)]
    assert len(lines) == 1 and message in lines[0], err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("where", ["inside", "same", "parent"])
def test_out_over_the_campaign_is_refused(run_dir: tuple[Path, dict], where: str, capsys, monkeypatch) -> None:
    out = {"inside": run_dir[0] / "again", "same": run_dir[0], "parent": run_dir[0].parent}[where]
    code, err = cli_here(capsys, monkeypatch, "map", str(run_dir[0]), "--out", str(out))
    assert code == 2 and "outside the campaign folder" in err
    assert (run_dir[0] / "log" / "shots.csv").is_file()


def test_cps_steps_follow_the_log(run_dir: tuple[Path, dict]) -> None:
    log = read_log(run_dir[0] / "log")
    first, last, shot_steps = cps_steps(log)
    # A step is a run of consecutive rows of one station: count the runs independently.
    runs = 1 + sum(a != b for a, b in itertools.pairwise(log.shot_station))
    assert shot_steps[-1] == runs - 1 and shot_steps == sorted(shot_steps)
    assert [first[s] for s in log.stations] == sorted(first[s] for s in log.stations)
    assert all(first[s] <= last[s] for s in log.stations)
    for step, target in zip(shot_steps, log.shot_target, strict=True):
        assert first[target] <= step


def test_map_refuses_a_non_empty_out_unless_overwrite(
    run_dir: tuple[Path, dict], tmp_path: Path, capsys, monkeypatch
) -> None:
    out = tmp_path / "map"
    out.mkdir()
    (out / "thesis.tex").write_text("keep me")
    code, err = cli_here(capsys, monkeypatch, "map", str(run_dir[0]), "--out", str(out))
    assert code == 2 and "not empty" in err and (out / "thesis.tex").read_text() == "keep me"
    code, err = cli_here(capsys, monkeypatch, "map", str(run_dir[0]), "--out", str(out), "--overwrite")
    assert code == 0, err
    assert (out / "map.ply").is_file() and not (out / "thesis.tex").exists()
