"""Issue 19, "a tool that talks well" and "scanner files as scanners write them" (reading side):
progress when piped, results on stdout, TUM stamps in seconds, log axes without stop 0, whole table
headers, one KISS-ICP line, messages that name what is wrong, PCD fields in any case, max_range_m on
every scan format."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpsgraph.campaign.rig import RigConfig
from cpsgraph.campaign.scans import read_scan
from cpsgraph.errors import MappingError

REPO = Path(__file__).resolve().parents[1]


def cli_here(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, *args: str) -> tuple[int, str, str]:
    """The CLI's main() in this process: (exit code, stdout, stderr)."""
    from cpsgraph.cli import main

    monkeypatch.setattr(sys, "argv", ["cpsgraph", *args])
    capsys.readouterr()
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ----------------------------------------------------------------------------- progress when piped


def test_progress_is_plain_lines_when_stderr_is_no_terminal(capsys: pytest.CaptureFixture[str]) -> None:
    from cpsgraph.progress import LineProgress, progress_bar, progress_lines

    before = progress_lines(True)
    try:
        bar = progress_bar()  # pytest's captured stderr is no terminal
        assert isinstance(bar, LineProgress)
        with bar:
            task = bar.add_task("hall: solve", total=20)
            bar.update(task, description="hall: scans to world")
            for _ in range(20):
                bar.advance(task)
    finally:
        progress_lines(before)
    lines = capsys.readouterr().err.splitlines()
    # one line at the start, one per stage, one per tenth of the scans (20 scans: every 2)
    assert lines[0].startswith("hall: solve: 0/20") and lines[1].startswith("hall: scans to world: 0/20")
    assert [line.split(":")[2].split()[0] for line in lines[2:]] == [f"{k}/20" for k in range(2, 21, 2)]
    assert not isinstance(progress_bar(), LineProgress)  # a library caller: silent unless the CLI asks
    from cpsgraph.progress import is_progress_line

    assert all(is_progress_line(line) for line in lines)
    assert not is_progress_line("error: scans/P0003.ply: truncated: header says 4140 vertices, the file holds 2070")


# ----------------------------------------------------------------------------- stdout and stderr


@pytest.fixture(scope="module")
def simulated_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("talk") / "log"
    result = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "simulate", "default", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert result.returncode == 0, result.stderr
    return out, result


def test_results_on_stdout_diagnostics_on_stderr(
    simulated_log: tuple[Path, subprocess.CompletedProcess],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    log, simulated = simulated_log
    assert simulated.stdout.startswith(f"wrote {log}: 31 parent stops") and simulated.stderr == ""
    code, out, err = cli_here(capsys, monkeypatch, "solve", str(log), "--out", str(tmp_path / "sol"))
    assert code == 0 and err == ""
    assert any(line.startswith(f"wrote {tmp_path / 'sol'}/estimates.csv") for line in out.splitlines())
    assert "global test passed" in out
    code, out, err = cli_here(capsys, monkeypatch, "solve", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x"))
    assert code == 2 and out == "" and err.startswith("error: ") and "log folder not found" in err


def test_snooping_reports_each_adaptation_when_piped(
    simulated_log: tuple[Path, subprocess.CompletedProcess],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`solve --snoop` on a blundered log: a progress line as the DIA starts and one per adaptation on
    stderr (each step can take minutes on a contaminated network), the result on stdout."""
    from cpsgraph import read_log, write_log
    from cpsgraph.progress import is_progress_line

    log = read_log(simulated_log[0])
    log.shots_rae[10, 0] += 0.5  # a 0.5 m range blunder
    write_log(log, tmp_path / "blundered")
    code, out, err = cli_here(
        capsys, monkeypatch, "solve", str(tmp_path / "blundered"), "--out", str(tmp_path / "sol"), "--snoop"
    )
    assert code == 0 and "global test passed" in out, err
    lines = err.splitlines()
    assert lines and all(is_progress_line(line) for line in lines), err
    assert lines[0].startswith("data snooping: 0 adapted, sigma0 ")
    assert any(line.startswith("data snooping: 1 adapted, sigma0 ") for line in lines[1:]), err


# ----------------------------------------------------------------------------- TUM in seconds


def test_simulate_writes_a_truth_tum_in_seconds_of_the_schedule(
    simulated_log: tuple[Path, subprocess.CompletedProcess],
) -> None:
    from cpsgraph.mapping import read_tum
    from cpsgraph.sim.truth import read_truth

    log, _ = simulated_log
    stamps_s, poses = read_tum(log / "trajectory_truth.tum")
    positions, _ = read_truth(log / "truth.csv")
    stops = sorted(name for name in positions if name.startswith("P"))
    assert len(stamps_s) == len(stops) == 31 and stamps_s[0] == 0.0 and np.all(np.diff(stamps_s) > 0)
    np.testing.assert_allclose(poses[:, :3, 3], [positions[s] for s in stops], atol=1e-6)
    # Independent of the schedule's code: no leg is faster than the robots' 0.5 m/s, and each leg
    # holds its stop's 37.8 s scan (the default scenario scans at every stop): evo read 14 km/h before.
    legs_m = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    dt_s = np.diff(stamps_s)
    assert np.all(legs_m / (dt_s - 37.8) <= 0.5 + 1e-9)
    assert np.all(legs_m / dt_s < 0.5) and np.median(legs_m / dt_s) > 0.05


def test_schedule_ends_at_the_planner_duration() -> None:
    from cpsgraph.config import load_config
    from cpsgraph.sim.scenario import ScenarioConfig
    from cpsgraph.sim.scenarios import builtin_scenario_path
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.studies.planner.duration import campaign_duration_s
    from cpsgraph.studies.schedule import step_times_s

    campaign = simulate(load_config(builtin_scenario_path("default"), ScenarioConfig))
    ends = [end for _, end in step_times_s(campaign).values()]
    assert max(ends) == pytest.approx(campaign_duration_s(campaign), rel=1e-12)


def test_tum_without_times_says_its_stamps_are_steps(tmp_path: Path) -> None:
    from cpsgraph.mapping import read_tum, write_tum
    from cpsgraph.pipeline import (
        SECONDS_NOTE,
        STEP_STAMPS_NOTE,
        note_in_tum_header,
        read_stop_times,
        tum_stamps,
        write_stop_times,
    )

    stamps, note = tum_stamps(["A", "B"], {"A": 0, "B": 3}, None)
    assert stamps == [0.0, 3.0] and note == STEP_STAMPS_NOTE
    path = tmp_path / "t.tum"
    write_tum(path, stamps, [np.eye(4), np.eye(4)])
    note_in_tum_header(path, note)
    lines = path.read_text().splitlines()
    assert lines[1] == "# timestamps are CPS step numbers, not seconds: the log holds no times " + (
        "(docs/campaign.md, CPS steps)"
    )
    assert read_tum(path)[0].tolist() == [0.0, 3.0]
    write_stop_times(tmp_path / "stop_times.csv", {"A": 0.0, "B": 96.25})
    times = read_stop_times(tmp_path / "stop_times.csv")
    assert tum_stamps(["A", "B"], {"A": 0, "B": 3}, times) == ([0.0, 96.25], SECONDS_NOTE)
    (tmp_path / "bad.csv").write_text("station,time_s\nA,soon\n")
    with pytest.raises(MappingError, match=r"bad.csv: row 2: time_s is not a number: 'soon'"):
        read_stop_times(tmp_path / "bad.csv")


# ----------------------------------------------------------------------------- compare: plots, table, warnings


def test_error_growth_points_skip_the_zero_error_control_stop() -> None:
    from cpsgraph.studies.compare import growth_points

    stops, mean_m = growth_points(np.array([1e-24, 0.01, 0.0, 0.03]))
    assert stops.tolist() == [1, 3] and mean_m.tolist() == [0.01, 0.03]


def test_compare_table_headers_are_whole_when_piped(capsys: pytest.CaptureFixture[str]) -> None:
    from cpsgraph.cli import _print_comparison
    from cpsgraph.studies.compare import METRICS

    stat = {"mean": 0.123456, "std": 0.0123}
    comparison = {m: dict.fromkeys(METRICS, stat) for m in ("dead_reckoning", "cps_bp_icp")}
    comparison["_meta"] = {"name": "indoor_small", "trials": 3}
    _print_comparison(comparison, Path("runs/cmp"))
    out = capsys.readouterr().out
    for name in (*METRICS, "dead_reckoning", "cps_bp_icp"):
        assert name in out, out
    assert "…" not in out


def test_kiss_icp_rejections_are_counted_and_said_once(caplog: pytest.LogCaptureFixture) -> None:
    from cpsgraph.studies.compare import _KissRejections, kiss_rejection_line

    icp_logger = logging.getLogger("cpsgraph.registration.icp")
    counter = _KissRejections()
    icp_logger.addFilter(counter)
    try:
        with caplog.at_level(logging.WARNING, logger="cpsgraph.registration.icp"):
            for k in range(5):
                icp_logger.warning("KISS-ICP scan %d rejected (%s): keeping the odometry prior", k, "fitness 0.1")
            icp_logger.warning("something else")
    finally:
        icp_logger.removeFilter(counter)
    assert counter.count == 5 and [r.getMessage() for r in caplog.records] == ["something else"]
    trials = [{"icp_kiss_rejected_scans": 5}, {"icp_kiss_rejected_scans": 0}, {"icp_kiss_rejected_scans": 9}]
    assert kiss_rejection_line(trials) == (
        "KISS-ICP rejected 14 scan registration(s) in 2 of 3 trial(s), keeping the odometry prior for them "
        "(trials.json: icp_kiss_rejected_scans)"
    )
    assert kiss_rejection_line([{"icp_kiss_rejected_scans": 0}]) is None


# ----------------------------------------------------------------------------- messages


def test_a_planner_config_given_to_run_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    plan = REPO / "experiments" / "plan_indoor_hall.yaml"
    code, out, err = cli_here(capsys, monkeypatch, "run", str(plan), "--out", str(tmp_path / "o"))
    assert code == 2 and out == ""
    assert err.strip() == (
        f"error: {plan}: a planner config (PLAN.yaml): run it with `cpsgraph plan SCENE --config {plan}` "
        "(then `cpsgraph run OUT/plan.yaml` runs the plan)"
    )
    assert "Field required" not in err


def test_an_unknown_scenario_lists_the_built_in_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    code, out, err = cli_here(capsys, monkeypatch, "simulate", "nonexistent", "--out", str(tmp_path / "o"))
    assert code == 2 and out == ""
    assert err.strip() == (
        "error: unknown scenario 'nonexistent': built-in scenarios are default, demo_building (or give a scenario YAML)"
    )
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- scans as scanners write them


def _pcd(path: Path, fields: str, rows: np.ndarray) -> Path:
    header = (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(rows)}\n"
    )
    path.write_bytes((header + "DATA binary\n").encode() + rows.astype("<f4").tobytes())
    return path


def test_pdal_pcd_with_upper_case_fields_reads(tmp_path: Path) -> None:
    rows = np.array([[1.0, 2.0, 3.0, 10.0], [4.0, 5.0, 6.0, 11.0], [-7.0, 8.5, 0.25, 12.0]])
    upper = read_scan(_pcd(tmp_path / "S0.pcd", "X Y Z Intensity", rows))
    lower = read_scan(_pcd(tmp_path / "S1.pcd", "x y z intensity", rows))
    np.testing.assert_array_equal(upper.points_scanner_xyz, rows[:, :3])
    np.testing.assert_array_equal(upper.points_scanner_xyz, lower.points_scanner_xyz)
    np.testing.assert_array_equal(upper.intensity, rows[:, 3])


def test_max_range_applies_to_every_scan_format(tmp_path: Path) -> None:
    from cpsgraph.io.scan_files import write_scan

    rig = RigConfig()  # the LMS200's 80 m
    points = np.array([[1.0, 0.0, 0.0], [0.0, 79.0, 1.0], [250.0, 0.0, 0.0], [0.0, -60.0, -60.0]])  # 2 beyond
    from cpsgraph.campaign.scans import Scan

    for suffix in (".ply", ".pcd", ".laz", ".e57"):
        path = tmp_path / f"S{suffix}"
        write_scan(path, Scan(points, np.arange(4, dtype=np.float32)))
        scan = read_scan(path, rig)
        assert len(scan) == 2 and scan.n_beyond_max_range == 2, suffix
        np.testing.assert_allclose(scan.points_scanner_xyz, points[:2], atol=1e-4)
        assert scan.intensity is not None and scan.intensity.tolist() == [0.0, 1.0] or suffix == ".laz"
        assert len(read_scan(path)) == 4  # without a rig nothing is dropped


def test_a_georeferenced_scan_says_it_is_not_in_the_scanner_frame(tmp_path: Path) -> None:
    utm = np.array([[500_000.0, 4_100_000.0, 30.0], [500_001.0, 4_100_002.0, 31.0], [500_003.0, 4_100_001.0, 30.5]])
    path = _pcd(tmp_path / "S3.pcd", "x y z intensity", np.column_stack([utm, np.zeros(3)]))
    with pytest.raises(MappingError) as info:
        read_scan(path, RigConfig())
    message = str(info.value)
    assert message.startswith(f"{path}: not in the scanner frame: every point lies beyond the rig's max_range_m 80 m")
    assert "georeferenced" in message and "tile the map" not in message and "\n" not in message


def test_a_piped_run_reports_each_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A reduced indoor hall through the program's main(), stderr captured (no terminal): stage lines
    on stderr, the result table on stdout."""
    import yaml

    data = yaml.safe_load((REPO / "experiments" / "indoor_hall.yaml").read_text())
    data["scene_file"] = str((REPO / "experiments" / data["scene_file"]).resolve())
    data.setdefault("scanner", {})["decimation"] = 24
    data["scenario"].setdefault("route", {})["n_stops"] = 2
    config = tmp_path / "hall.yaml"
    config.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    code, stdout, stderr = cli_here(capsys, monkeypatch, "run", str(config), "--out", str(out))
    # 3: the global test failed, outputs written (this 2-stop hall has dof 2; its vᵀPv 0.035 is below
    # the lower bound 0.05, a 2.5 % tail); the stage reporting is what is tested here.
    assert code in (0, 3), stderr
    stages = [line.split(":")[1].strip() for line in stderr.splitlines()]
    for stage in ("simulate + scan", "solve", "scans to world", "outputs", "recording"):
        assert stage in stages, stderr
    assert "final_error_percent" in stdout and "final_error_percent" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["points_beyond_max_range"] == 0  # the simulator's scans stop at max_range_m
    stamps = [float(line.split()[0]) for line in (out / "trajectory_estimate.tum").read_text().splitlines()[2:]]
    assert (out / "trajectory_estimate.tum").read_text().splitlines()[1].startswith("# timestamps in seconds")
    assert stamps[0] == 0.0 and all(b - a >= 37.8 for a, b in zip(stamps, stamps[1:], strict=False))
