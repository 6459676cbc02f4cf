"""Issue 16, inputs and outputs: each case the red team found, as a test.

Outputs never destroy an input (a file a config, scene or campaign points to included); user text is
never rich markup; every text input is decoded with one line naming the file; a name a spreadsheet
would run as a formula is written behind a ``'`` and read back as it was; long jobs are bounded.
Every CLI case asserts the exit code, the one error line and the files before and after.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from cpsgraph.campaign.csvtable import read_table
from cpsgraph.campaign.log import read_log, write_log
from cpsgraph.cli import main
from cpsgraph.io.atomic import atomic_write_rows, neutralise_cell, restore_cell
from cpsgraph.io.estimates import ESTIMATE_COLUMNS
from cpsgraph.progress import is_progress_line

REPO = Path(__file__).resolve().parents[1]
SMALL_HALL = REPO / "tests" / "data" / "plan_small_hall.yaml"
COMPARE_SMALL = REPO / "tests" / "data" / "compare_small.yaml"


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """Run ``cpsgraph ARGS`` in-process (what the console script calls); (exit code, stdout, stderr)."""
    argv = sys.argv
    sys.argv = ["cpsgraph", *args]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(autouse=True)
def wide_console(monkeypatch: pytest.MonkeyPatch) -> None:
    """Captured stderr is no terminal: rich wraps at 80 columns, which would split the paths asserted."""
    import cpsgraph.cli

    monkeypatch.setattr(cpsgraph.cli.console, "width", 10_000)


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip() and not is_progress_line(line)]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes): the 'before' and 'after' of a case."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cpsgraph.config import load_config
    from cpsgraph.sim.scenario import ScenarioConfig
    from cpsgraph.sim.scenarios import builtin_scenario_path
    from cpsgraph.sim.simulate import simulate
    from cpsgraph.sim.truth import TRUTH_COLUMNS, truth_rows

    campaign = simulate(load_config(builtin_scenario_path("default"), ScenarioConfig))
    truth = {"truth.csv": (TRUTH_COLUMNS, truth_rows(campaign))}
    return write_log(campaign.log, tmp_path_factory.mktemp("shared") / "log", extra_files=truth)


def renamed_log(log_dir: Path, folder: Path, old: str, new: str) -> Path:
    """A copy of the log with every ``old`` in its CSV text replaced by ``new`` (station or point names)."""
    shutil.copytree(log_dir, folder)
    for path in folder.glob("*.csv"):
        path.write_text(path.read_text(encoding="utf-8").replace(old, new), encoding="utf-8")
    return folder


# ----------------------------------------------------------------------------- 1. inputs never destroyed


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]], ids=["plain", "overwrite"])
def test_solve_out_onto_a_file_of_the_log_is_refused(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str], overwrite: list[str]
) -> None:
    log = shutil.copytree(log_dir, tmp_path / "log")
    before = snapshot(log)
    code, _, err = cli(capsys, "solve", str(log), "--out", str(log / "stations.csv"), *overwrite)
    assert code == 2
    assert f"{log / 'stations.csv'}: lies inside the input folder {log}" in one_line_error(err)
    assert snapshot(log) == before and (log / "stations.csv").is_file()


def test_export_gama_onto_shots_csv_is_refused(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = shutil.copytree(log_dir, tmp_path / "log")
    before = snapshot(log)
    code, _, err = cli(capsys, "export", "gama", str(log), "--out", str(log / "shots.csv"), "--overwrite")
    assert code == 2
    assert f"{log / 'shots.csv'}: lies inside the input folder {log}" in one_line_error(err)
    assert snapshot(log) == before


def test_solve_out_onto_the_campaign_truth_is_refused(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """solve CAMPAIGN/log reads CAMPAIGN/truth/poses.csv too: an input outside the log folder."""
    campaign = tmp_path / "campaign"
    shutil.copytree(log_dir, campaign / "log")
    (campaign / "truth").mkdir()
    shutil.move(campaign / "log" / "truth.csv", campaign / "truth" / "poses.csv")
    before = snapshot(campaign)
    code, _, err = cli(capsys, "solve", str(campaign / "log"), "--out", str(campaign / "truth"), "--overwrite")
    assert code == 2
    assert f"{campaign / 'truth'}: holds the input {campaign / 'truth' / 'poses.csv'}" in one_line_error(err)
    assert snapshot(campaign) == before


def _experiment_tree(root: Path) -> tuple[Path, Path]:
    """compare.yaml -> experiment.yaml -> DIR/scene.yaml -> DIR/mesh.ply: (compare config, DIR)."""
    data = root / "DIR"
    data.mkdir(parents=True)
    (data / "mesh.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    (data / "scene.yaml").write_text("scene:\n  mesh: {file: mesh.ply}\n")
    (root / "experiment.yaml").write_text("kind: mapping\nname: hall\nscene_file: DIR/scene.yaml\nscenario: {}\n")
    (root / "compare.yaml").write_text("kind: compare\nname: cmp\nexperiment: experiment.yaml\n")
    return root / "compare.yaml", data


@pytest.mark.parametrize(
    ("command", "config", "named"),
    [
        ("run", "experiment.yaml", "DIR/scene.yaml"),
        ("run", "compare.yaml", "DIR/scene.yaml"),
        ("compare", "compare.yaml", "DIR/scene.yaml"),
    ],
)
def test_out_holding_a_file_the_config_names_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, config: str, named: str
) -> None:
    _, data = _experiment_tree(tmp_path)
    before = snapshot(tmp_path)
    code, _, err = cli(capsys, command, str(tmp_path / config), "--out", str(data), "--overwrite")
    assert code == 2
    line = one_line_error(err)
    assert f"{data}: holds the input {tmp_path}/" in line and ("DIR/scene.yaml" in line or "DIR/mesh.ply" in line)
    assert snapshot(tmp_path) == before


def test_map_out_onto_a_folder_of_the_campaign_is_refused(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    campaign = tmp_path / "campaign"
    shutil.copytree(log_dir, campaign / "log")
    (campaign / "scans").mkdir()
    (campaign / "scans" / "P0000.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    (campaign / "rig.yaml").write_text("scanner_model: test\n")
    before = snapshot(campaign)
    code, _, err = cli(capsys, "map", str(campaign), "--out", str(campaign / "scans"), "--overwrite")
    assert code == 2
    line = one_line_error(err)  # pipeline.py's own check, or prepare_output's: either refuses before any work
    assert f"{campaign / 'scans'}" in line and f"{campaign}" in line and "outside" in line
    assert snapshot(campaign) == before


def test_demo_out_holding_its_builtin_config_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    from cpsgraph.studies.demo import DEMO_CONFIG

    before = snapshot(DEMO_CONFIG.parent)
    code, _, err = cli(capsys, "demo", "--out", str(DEMO_CONFIG.parent), "--overwrite")
    assert code == 2
    assert f"{DEMO_CONFIG.parent}: holds the input {DEMO_CONFIG}" in one_line_error(err)
    assert snapshot(DEMO_CONFIG.parent) == before


def test_plan_out_holding_the_mesh_the_scene_names_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mesh_dir = tmp_path / "meshes"
    mesh_dir.mkdir()
    (mesh_dir / "hall.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    scene = tmp_path / "scene.yaml"
    scene.write_text("scene:\n  mesh: {file: meshes/hall.ply}\n")
    before = snapshot(tmp_path)
    code, _, err = cli(capsys, "plan", str(scene), "--out", str(mesh_dir), "--overwrite")
    assert code == 2
    assert f"{mesh_dir}: holds the input {mesh_dir / 'hall.ply'}" in one_line_error(err)
    assert snapshot(tmp_path) == before


def test_config_inputs_follow_every_reference(tmp_path: Path) -> None:
    from cpsgraph.studies.config import command_inputs

    compare, data = _experiment_tree(tmp_path)
    (tmp_path / "loop.yaml").write_text("experiment: loop.yaml\n")  # a config naming itself is read once
    found = command_inputs(compare, tmp_path / "loop.yaml", None)
    assert found == [
        compare,
        tmp_path / "experiment.yaml",
        data / "scene.yaml",
        data / "mesh.ply",
        tmp_path / "loop.yaml",
    ]


# ----------------------------------------------------------------------------- 2. user text is not markup


@pytest.mark.parametrize("name", ["a[/]b", "[bold]log", "x[/red]y"])
def test_markup_in_an_output_path_is_printed_as_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    out = tmp_path / name
    code, stdout, err = cli(capsys, "simulate", "default", "--out", str(out))
    assert code == 0, err
    assert "Traceback" not in err and f"wrote {out}: 31 parent stops" in stdout  # the real folder, brackets and all
    assert (out / "shots.csv").is_file()


def test_markup_in_an_input_path_is_one_line_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "[/red]log"
    code, _, err = cli(capsys, "solve", str(missing), "--out", str(tmp_path / "sol"))
    assert code == 2
    assert one_line_error(err) == f"error: {missing}: log folder not found"
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_markup_in_station_names_is_printed_as_written(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = renamed_log(log_dir, tmp_path / "log", "P00", "[/]P00")
    code, stdout, err = cli(capsys, "solve", str(log), "--out", str(tmp_path / "sol"))
    assert code == 0, err
    assert "Traceback" not in err and "last stop [/]P0030 sigma_xy" in stdout
    assert json.loads((tmp_path / "sol" / "summary.json").read_text())["last_station"] == "[/]P0030"


# ----------------------------------------------------------------------------- 3. text inputs decoded


def test_a_non_utf8_rig_file_is_one_line(tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    campaign = tmp_path / "campaign"
    shutil.copytree(log_dir, campaign / "log")
    (campaign / "rig.yaml").write_bytes(b"# rig\nscanner_model: SICK LMS200 \xe9\n")
    before = snapshot(tmp_path)
    code, _, err = cli(capsys, "map", str(campaign), "--out", str(tmp_path / "map"))
    assert code == 2
    rig = campaign / "rig.yaml"
    assert one_line_error(err) == f"error: {rig}: line 2: not UTF-8 text (byte 0xe9 at offset 33)"
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    ("file", "command"),
    [
        ("log/log.yaml", ["solve", "{tmp}/log", "--out", "{tmp}/out"]),
        ("scenario.yaml", ["simulate", "{tmp}/scenario.yaml", "--out", "{tmp}/out"]),
        ("experiment.yaml", ["run", "{tmp}/experiment.yaml", "--out", "{tmp}/out"]),
        ("plan.yaml", ["plan", str(SMALL_HALL), "--config", "{tmp}/plan.yaml", "--out", "{tmp}/out"]),
        ("log/control.csv", ["solve", "{tmp}/log", "--out", "{tmp}/out"]),
        ("log/truth.csv", ["solve", "{tmp}/log", "--out", "{tmp}/out"]),
    ],
    ids=lambda v: v if isinstance(v, str) else v[0],
)
def test_a_non_utf8_text_input_is_one_line(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str], file: str, command: list[str]
) -> None:
    shutil.copytree(log_dir, tmp_path / "log")
    bad = tmp_path / file
    text = bad.read_bytes() if bad.is_file() else b"name: x\n"
    bad.write_bytes(b"\xef\xbb\xbf" + text + b"\xff\n")  # a BOM (allowed) then a byte UTF-8 never has
    before = snapshot(tmp_path)
    code, _, err = cli(capsys, *(arg.format(tmp=tmp_path) for arg in command))
    assert code == 2
    line = one_line_error(err)
    offset, line_number = 3 + len(text), text.count(b"\n") + 1
    assert line.startswith(f"error: {bad}: ") and "not UTF-8 text (byte 0xff" in line
    if file.endswith((".yaml", "truth.csv")):  # read whole (config.read_text); the log's tables name the row
        assert f"line {line_number}: not UTF-8 text (byte 0xff at offset {offset})" in line
    else:
        assert f"row {line_number}: not UTF-8 text (byte 0xff)" in line
    assert snapshot(tmp_path) == before


# ----------------------------------------------------------------------------- 4. formula injection


@pytest.mark.parametrize(
    ("text", "written"),
    [
        ("=HYPERLINK(1)", "'=HYPERLINK(1)"),
        ("+P1", "'+P1"),
        ("-P1", "'-P1"),
        ("@A", "'@A"),
        ("\tA", "'\tA"),
        ("\rA", "'\rA"),
        ("'=A", "''=A"),
        ("-1.5", "-1.5"),
        ("+2e-3", "+2e-3"),
        ("-1+2", "'-1+2"),
        ("'x", "'x"),
        ("P1", "P1"),
        ("", ""),
    ],
)
def test_a_formula_cell_is_neutralised_and_restored(text: str, written: str) -> None:
    assert neutralise_cell(text) == written
    assert restore_cell(written) == text


def test_a_csv_round_trip_gives_back_formula_names_and_numbers(tmp_path: Path) -> None:
    names = ["=A", "-P1", "+x", "@y", "\tA", "'=q", "'plain", "P0"]
    rows = [[name, "point", -1.5, 2.0, 3.0, "", 0.1, 0.1, 0.1, "", "", ""] for name in names]
    path = tmp_path / "estimates.csv"
    atomic_write_rows(path, ESTIMATE_COLUMNS, rows)  # type: ignore[arg-type]
    text = path.read_text(encoding="utf-8")
    assert "\n'=A,point,-1.5," in text and "\n'-P1," in text and "\n''=q," in text and "\n'plain," in text
    header, body = read_table(path, ESTIMATE_COLUMNS, [])
    assert header == ESTIMATE_COLUMNS
    assert [cells[0] for _, cells in body] == names and all(cells[2] == "-1.5" for _, cells in body)


def test_write_log_then_read_log_keeps_formula_names(tmp_path: Path, log_dir: Path) -> None:
    log = read_log(renamed_log(log_dir, tmp_path / "given", "P00", "-P00"))
    assert log.stations[0] == "-P0000"
    targets = ["=" + t if t.startswith("child1") else "'@" + t for t in log.shot_target]
    log = replace(log, shot_target=targets)
    write_log(log, tmp_path / "again")
    shots = (tmp_path / "again" / "shots.csv").read_text(encoding="utf-8").splitlines()
    assert shots[1].startswith("'-P0000,'=child1_0000,") and shots[2].startswith("'-P0000,''@child2_0000,")
    back = read_log(tmp_path / "again")
    assert back.shot_station == log.shot_station and back.shot_target == targets
    assert back.stations == log.stations and list(back.control) == list(log.control)
    assert [o[:2] for o in back.odometry] == [o[:2] for o in log.odometry]


def test_solve_writes_formula_names_neutralised(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    given = renamed_log(log_dir, tmp_path / "given", "child1", "=child1")
    given = renamed_log(given, tmp_path / "given2", "P00", "@P00")
    with (given / "truth.csv").open(encoding="utf-8") as handle:
        truth = list(csv.reader(handle))
    # written by cpsgraph: truth.csv's names behind a quote, which its reader must undo to find them
    log = write_log(read_log(given), tmp_path / "log", extra_files={"truth.csv": (truth[0], truth[1:])})
    assert "\n'@P0030,station," in (log / "truth.csv").read_text(encoding="utf-8")
    before = snapshot(log)
    code, stdout, err = cli(capsys, "solve", str(log), "--out", str(tmp_path / "sol"))
    assert code == 0, err
    assert "last stop @P0030" in stdout
    for name in ("estimates.csv", "observations.csv"):
        lines = (tmp_path / "sol" / name).read_text(encoding="utf-8").splitlines()[1:]
        assert lines and not any(line[0] in "=+-@\t\r" for line in lines), name
    _, body = read_table(tmp_path / "sol" / "estimates.csv", ESTIMATE_COLUMNS, [])
    solved = {cells[0] for _, cells in body}
    assert "@P0030" in solved and "=child1_0001" in solved
    # the truth of the renamed log was found (the error needs the truth's names to match)
    assert "last_position_error_m" in json.loads((tmp_path / "sol" / "summary.json").read_text())
    assert snapshot(log) == before


# ----------------------------------------------------------------------------- 5. bounds


def test_a_planner_grid_finer_than_the_bound_is_refused_before_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "plan.yaml"
    config.write_text("grid_m: 0.01\n")
    code, _, err = cli(capsys, "plan", str(SMALL_HALL), "--config", str(config), "--out", str(tmp_path / "out"))
    assert code == 2
    line = one_line_error(err)
    assert line.startswith("error: grid_m: 0.01 m over the 30 x 14 m site ") and "4,200,000 cells" in line
    assert "(at most 500,000" in line and "give grid_m >= 0.029 m" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.yaml"]


def test_planning_samples_beyond_the_bound_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "plan.yaml"
    config.write_text("planning_sample_spacing_m: 0.001\n")
    code, _, err = cli(capsys, "plan", str(SMALL_HALL), "--config", str(config), "--out", str(tmp_path / "out"))
    assert code == 2
    line = one_line_error(err)
    assert line.startswith("error: planning_sample_spacing_m: 0.001 m over the ") and "(at most 1,000,000)" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.yaml"]


def test_a_billion_trials_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = cli(capsys, "compare", str(COMPARE_SMALL), "--out", str(tmp_path / "cmp"), "--trials", "1000000000")
    assert code == 2
    assert one_line_error(err) == (
        "error: --trials must be between 1 and 10000 (a trial takes seconds), not 1000000000"
    )
    config = tmp_path / "compare.yaml"
    text = COMPARE_SMALL.read_text().replace("../../experiments/", f"{REPO}/experiments/")
    assert "\ntrials: 2\n" in text
    config.write_text(text.replace("\ntrials: 2\n", "\ntrials: 1000000000\n"))
    code, _, err = cli(capsys, "compare", str(config), "--out", str(tmp_path / "cmp"))
    assert code == 2
    assert one_line_error(err) == f"error: {config}: trials: Input should be less than or equal to 10000"
    # PyYAML keeps the last of two equal keys without a word: a second 'trials' must not undo the first
    config.write_text(text.replace("kind: compare", "kind: compare\ntrials: 1000000000"))
    code, _, err = cli(capsys, "compare", str(config), "--out", str(tmp_path / "cmp"))
    assert code == 2
    assert one_line_error(err) == f"error: {config}: not valid YAML: line 13: key 'trials' given twice"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["compare.yaml"]


def test_a_route_of_sixteen_million_stops_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text("name: long\nroute: {waypoints_xy_m: [[0, 0], [160000000, 0]], step_m: 10.0}\n")
    code, _, err = cli(capsys, "simulate", str(scenario), "--out", str(tmp_path / "out"))
    assert code == 2
    assert one_line_error(err) == (
        f"error: {scenario}: route: Value error, 1.6e+07 parent stops (at most 100,000: minutes of solving at "
        "that size); shorten the route, lengthen step_m or set n_stops"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenario.yaml"]
    # the same route in a mapping experiment (cpsgraph run)
    experiment = tmp_path / "experiment.yaml"
    experiment.write_text(
        f"name: long\nscene_file: {SMALL_HALL}\n"
        "scenario: {route: {waypoints_xy_m: [[0, 0], [160000000, 0]], step_m: 10.0}}\n"
    )
    code, _, err = cli(capsys, "run", str(experiment), "--out", str(tmp_path / "out"))
    assert code == 2
    assert one_line_error(err).startswith(f"error: {experiment}: scenario.route: Value error, 1.6e+07 parent stops")
    experiment.unlink()
    # n_stops caps the count: the same route with n_stops 31 is a small campaign
    scenario.write_text("name: long\nroute: {waypoints_xy_m: [[0, 0], [160000000, 0]], step_m: 10.0, n_stops: 31}\n")
    code, stdout, err = cli(capsys, "simulate", str(scenario), "--out", str(tmp_path / "out"))
    assert code == 0, err
    assert "31 parent stops" in stdout


def test_a_progress_description_is_not_markup() -> None:
    """The runs' progress bars show a config's or campaign's name: ``[/]`` in it was a MarkupError."""
    from cpsgraph.progress import progress_bar

    bar = progress_bar(True)
    task = bar.add_task("[/]hall [bold]x: solve", total=3)
    text = bar.columns[0].render(bar.tasks[task])  # type: ignore[union-attr]
    assert text.plain == "[/]hall [bold]x: solve" and str(text.style) == "bold"


def test_a_long_path_is_printed_on_one_line_when_piped(tmp_path: Path) -> None:
    """Piped (CI logs, ``2> file``), rich wraps at 80 columns: a path split in two names no folder."""
    out = tmp_path / ("a_folder_name_long_enough_to_pass_eighty_columns_" * 2) / "log"
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    result = subprocess.run(
        [sys.executable, "-m", "cpsgraph.cli", "simulate", "default", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [f"wrote {out}: 31 parent stops, 120 shots, 300.2 m travelled"]
    assert result.stderr == ""  # the result is on stdout: `simulate ... > log.txt` captures it


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"scanner": {"slit_step_deg": 0.001}},
            "<root>: Value error, scanner: 1.3e+08 rays per scan (at most 10,000,000; the LMS200 is 361 x 720); "
            "raise slit_step_deg, table_step_deg or decimation",
        ),
        (
            {"scenario": {"route": {"step_m": 0.01, "n_stops": None}}},
            "<root>: Value error, up to 17,602 scans of 259,920 rays: 4.58e+09 rays (at most 4e+09, ~17 min of "
            "casting); fewer stops (scenario.route), a larger scenario.scan_stride or a coarser scanner",
        ),
    ],
    ids=["rays_per_scan", "rays_per_run"],
)
def test_a_mapping_run_beyond_its_ray_budget_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: dict, message: str
) -> None:
    import yaml

    from cpsgraph.studies.mapping_run import deep_update

    data = yaml.safe_load((REPO / "experiments" / "indoor_hall.yaml").read_text())
    data["scene_file"] = str(REPO / "datasets" / "indoor_hall.yaml")
    config = tmp_path / "experiment.yaml"
    config.write_text(yaml.safe_dump(deep_update(data, change)))
    code, _, err = cli(capsys, "run", str(config), "--out", str(tmp_path / "out"))
    assert code == 2
    assert one_line_error(err) == f"error: {config}: {message}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["experiment.yaml"]


def test_rays_per_scan_counts_the_direction_table() -> None:
    from cpsgraph.sensors.laser_scanner import LaserScannerConfig
    from cpsgraph.studies.mapping_run import rays_per_scan

    for settings in ({}, {"decimation": 6}, {"table_span_deg": 90.0, "decimation": 7, "slit_step_deg": 0.7}):
        scanner = LaserScannerConfig(**settings)
        assert rays_per_scan(scanner) == len(scanner.directions_scanner())


def test_prepare_output_reads_a_generator_of_inputs_whole(tmp_path: Path, log_dir: Path) -> None:
    """The inputs are checked twice (holds, lies inside): a generator must not be used up by the first."""
    from cpsgraph.errors import OutputError
    from cpsgraph.io.atomic import prepare_output, prepare_output_file

    log = shutil.copytree(log_dir, tmp_path / "log")
    with pytest.raises(OutputError, match="lies inside the input folder"):
        prepare_output(log / "shots.csv", True, inputs=(p for p in [log]))
    with pytest.raises(OutputError, match="lies inside the input folder"):
        prepare_output_file(log / "shots.csv", True, inputs=(p for p in [log]))
    assert snapshot(log) == snapshot(log_dir)
