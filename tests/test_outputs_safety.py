"""Outputs never lose a user's data: each unsafe case a new user found (issue 7) as a test.

Most cases run the real command in-process (``cpsgraph.cli.main``, which is what the console script
calls); the signal cases run it as a subprocess.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cpsgraph.campaign.log import read_log, write_log
from cpsgraph.cli import main
from cpsgraph.errors import OutputError
from cpsgraph.io.atomic import (
    LOCK_NAME,
    atomic_output_dir,
    atomic_write_json,
    atomic_write_rows,
    clean_stale_scratch,
    prepare_output,
    prepare_output_file,
)
from cpsgraph.progress import is_progress_line

REPO = Path(__file__).resolve().parents[1]
KILOMETRE = REPO / "experiments" / "kilometre.yaml"


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """Run ``cpsgraph ARGS`` in-process; (exit code, stderr)."""
    argv = sys.argv
    sys.argv = ["cpsgraph", *args]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    return code, capsys.readouterr().err


def one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip() and not is_progress_line(line)]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert "Traceback" not in err
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".partial." in p.name or ".old." in p.name)


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cpsgraph.config import load_config
    from cpsgraph.sim.scenario import ScenarioConfig
    from cpsgraph.sim.scenarios import builtin_scenario_path
    from cpsgraph.sim.simulate import simulate

    campaign = simulate(load_config(builtin_scenario_path("default"), ScenarioConfig))
    return write_log(campaign.log, tmp_path_factory.mktemp("shared") / "log")


# ----------------------------------------------------------------------------- refused outputs


def test_simulate_refuses_a_folder_holding_a_thesis(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "DIR"
    out.mkdir()
    (out / "thesis.tex").write_text("\\chapter{One}\n")
    code, err = cli(capsys, "simulate", "default", "--out", str(out))
    assert code == 2
    assert "not empty" in one_line_error(err) and "--overwrite" in err
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]
    # Asked for explicitly, the folder is replaced whole.
    code, err = cli(capsys, "simulate", "default", "--out", str(out), "--overwrite")
    assert code == 0, err
    assert not (out / "thesis.tex").exists() and (out / "shots.csv").is_file() and (out / "truth.csv").is_file()
    assert leftovers(tmp_path) == []


def test_an_empty_folder_is_used_without_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "empty"
    out.mkdir()
    code, err = cli(capsys, "simulate", "default", "--out", str(out))
    assert code == 0, err
    assert (out / "shots.csv").is_file()


@pytest.mark.parametrize(
    "command",
    [
        ["simulate", "default"],
        ["solve", "LOG"],
        ["run", str(KILOMETRE)],
        ["compare", str(REPO / "experiments" / "compare_indoor_sparse.yaml")],
        ["demo"],
    ],
    ids=lambda c: c[0],
)
def test_out_onto_a_file_is_refused(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str], command: list[str]
) -> None:
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    args = [str(log_dir) if a == "LOG" else a for a in command]
    code, err = cli(capsys, *args, "--out", str(target))
    assert code == 2
    assert "exists and is a file" in one_line_error(err)
    assert target.read_text() == "keep me"
    assert leftovers(tmp_path) == []


def test_run_out_dot_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.txt").write_text("x")
    for extra in ([], ["--overwrite"]):
        code, err = cli(capsys, "run", str(KILOMETRE), "--out", ".", *extra)
        assert code == 2
        assert "current folder" in one_line_error(err)
    code, err = cli(capsys, "run", str(KILOMETRE), "--out", str(tmp_path.parent), "--overwrite")
    assert code == 2 and "current folder" in one_line_error(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


def test_out_holding_the_input_is_refused(tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = {p.name: p.read_bytes() for p in log_dir.iterdir()}
    code, err = cli(capsys, "solve", str(log_dir), "--out", str(log_dir), "--overwrite")
    assert code == 2 and "holds the input" in one_line_error(err)
    assert {p.name: p.read_bytes() for p in log_dir.iterdir()} == before


def test_read_only_parent_is_one_line(tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if os.geteuid() == 0:  # root writes through permission bits; /proc refuses everyone
        out = Path("/proc/cpsgraph-test-output")
    else:
        parent = tmp_path / "read_only"
        parent.mkdir()
        parent.chmod(0o555)
        out = parent / "sol"
    try:
        code, err = cli(capsys, "solve", str(log_dir), "--out", str(out))
    finally:
        if os.geteuid() != 0:
            out.parent.chmod(0o755)
    assert code == 2
    assert "cannot write" in one_line_error(err)


# ----------------------------------------------------------------------------- no tracebacks


def test_negative_seed_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = cli(capsys, "simulate", "default", "--out", str(tmp_path / "log"), "--seed", "-1")
    assert code == 2
    assert "--seed" in err and "Traceback" not in err
    assert not (tmp_path / "log").exists()


def test_a_step_longer_than_the_route_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "km.yaml"
    config.write_text(KILOMETRE.read_text().replace("step_m: 10.0", "step_m: 1e9"))
    code, err = cli(capsys, "run", str(config), "--out", str(tmp_path / "km"))
    assert code == 2
    line = one_line_error(err)
    assert "km.yaml" in line and "scenario.route" in line and "step_m" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["km.yaml"]


def test_overflowing_control_is_blamed_on_the_log_and_keeps_the_previous_output(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sol"
    code, err = cli(capsys, "solve", str(log_dir), "--out", str(out))
    assert code == 0, err
    previous = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(previous) == [
        "estimates.csv",
        "observations.csv",
        "relative_precision.csv",
        "report.html",
        "summary.json",
        "trajectory.tum",
    ]
    bad = tmp_path / "bad_log"
    bad.mkdir()
    for f in log_dir.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    rows = (bad / "control.csv").read_text().splitlines()
    first = rows[1].split(",")
    first[1] = "1e308"
    (bad / "control.csv").write_text("\n".join([rows[0], ",".join(first), *rows[2:]]) + "\n")
    code, err = cli(capsys, "solve", str(bad), "--out", str(out), "--overwrite")
    assert code == 2
    line = one_line_error(err)
    assert "control.csv: row 2: x_m 1e+308 m is not on Earth" in line and "trajectory.tum" not in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == previous  # the previous run is untouched
    assert leftovers(tmp_path) == []


def test_solve_output_is_complete_and_finite(tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sol"
    code, err = cli(capsys, "solve", str(log_dir), "--out", str(out), "--method", "isam2")
    assert code == 0, err
    values = [c for line in (out / "estimates.csv").read_text().splitlines()[1:] for c in line.split(",")[2:] if c]
    assert values and np.all(np.isfinite(np.array(values, float)))
    assert "NaN" not in (out / "summary.json").read_text()


# ----------------------------------------------------------------------------- signals and stale scratch


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "CPSGRAPH_LOG": "INFO"}
    # A pytest-xdist worker ignores SIGINT and an ignored signal stays ignored across exec (as for a
    # shell's background job): give the command the default disposition a terminal would.
    return subprocess.Popen(
        [sys.executable, "-m", "cpsgraph.cli", *args],
        cwd=cwd,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_line(process: subprocess.Popen, needle: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    assert process.stderr is not None
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if needle in line:
            return
        if not line and process.poll() is not None:
            break
    process.kill()
    pytest.fail(f"never saw {needle!r}")


@pytest.mark.parametrize(("signum", "expected"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_run_exits_non_zero_and_leaves_nothing(tmp_path: Path, signum: int, expected: int) -> None:
    # A sweep of many formations, so the run is still going when the signal arrives even on a loaded
    # machine (the 15-formation sweep finished first in CI under load, and the test read its buffered line).
    import yaml

    data = yaml.safe_load(KILOMETRE.read_text())
    data["sweep"]["left_m"] = data["sweep"]["left_m"] * 10  # 600 formations
    config = tmp_path / "config" / "kilometre_long.yaml"
    config.parent.mkdir()
    config.write_text(yaml.safe_dump(data))
    work = tmp_path / "work"
    work.mkdir()
    process = _start(["run", str(config), "--out", str(work / "km")], work)
    _wait_for_line(process, "formation")  # the study is under way (its first INFO line)
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == expected, err
    assert "Traceback" not in err
    assert list(work.iterdir()) == []


def test_interrupt_inside_the_writer_removes_the_scratch(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with atomic_output_dir(out) as scratch:
            (scratch / "half.csv").write_text("1,2")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


_HOLD = """
import os, sys, time
from pathlib import Path
from cpsgraph.io.atomic import atomic_output_dir
out, mode = Path(sys.argv[1]), sys.argv[2]
with atomic_output_dir(out) as scratch:
    (scratch / "data.csv").write_text("1")
    if mode == "die":
        os._exit(9)  # killed: no clean-up runs
    (out.parent / "ready").write_text("")
    time.sleep(120)
"""


def test_stale_scratch_is_cleaned_but_live_and_foreign_folders_are_kept(tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-c", _HOLD, str(tmp_path / "dead"), "die"], check=False, timeout=60)
    stale = [p for p in tmp_path.iterdir() if p.name.startswith(".dead.partial.")]
    assert len(stale) == 1 and (stale[0] / LOCK_NAME).is_file()
    live = subprocess.Popen([sys.executable, "-c", _HOLD, str(tmp_path / "live"), "hold"])
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "ready").exists():
            assert time.monotonic() < deadline and live.poll() is None
            time.sleep(0.05)
        foreign = tmp_path / ".thesis.partial.backup"  # a user's own folder that merely looks like ours
        foreign.mkdir()
        prepare_output(tmp_path / "next")
        names = sorted(p.name for p in tmp_path.iterdir())
        assert not any(n.startswith(".dead.partial.") for n in names)  # stale: removed
        assert any(n.startswith(".live.partial.") for n in names)  # in use: kept
        assert ".thesis.partial.backup" in names  # not ours: kept
    finally:
        live.kill()
        live.wait(timeout=30)
    assert [p.name for p in clean_stale_scratch(tmp_path)][0].startswith(".live.partial.")


# ----------------------------------------------------------------------------- no non-finite number written


def test_writers_refuse_non_finite_numbers(tmp_path: Path, log_dir: Path) -> None:
    with pytest.raises(OutputError, match=r"rows\.csv: row 3, y_m would be nan"):
        atomic_write_rows(tmp_path / "rows.csv", ["x_m", "y_m"], [[1.0, 2.0], [3.0, float("nan")]])
    with pytest.raises(OutputError, match=r"results\.json: a\.b\[1\] = inf"):
        atomic_write_json(tmp_path / "results.json", {"a": {"b": [1.0, float("inf")]}})
    with pytest.raises(OutputError, match=r"t\.csv: row 2, x_m would be -inf"):
        atomic_write_rows(tmp_path / "t.csv", ["x_m"], [["-inf"]])  # already formatted as text
    log = read_log(log_dir)
    log.shots_rae[3, 0] = np.inf  # (NaN is format 2's "not measured", written as an empty cell)
    with pytest.raises(OutputError, match=r"shots\.csv: row 5, range_m would be inf"):
        write_log(log, tmp_path / "log")
    assert list(tmp_path.iterdir()) == []


def test_write_log_refuses_to_replace_without_overwrite(tmp_path: Path, log_dir: Path) -> None:
    log = read_log(log_dir)
    out = tmp_path / "log"
    write_log(log, out)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not empty"):
        write_log(log, out)
    assert (out / "notes.txt").read_text() == "mine"
    write_log(log, out, overwrite=True)
    assert not (out / "notes.txt").exists() and (out / "shots.csv").is_file()
    assert leftovers(tmp_path) == []


def test_single_file_outputs_are_refused_the_same_way(
    tmp_path: Path, log_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "network.gkf"
    target.write_text("keep me")
    code, err = cli(capsys, "export", "gama", str(log_dir), "--out", str(target))
    assert code == 2 and "exists; give --overwrite" in one_line_error(err)
    assert target.read_text() == "keep me"
    code, err = cli(capsys, "export", "gama", str(log_dir), "--out", str(tmp_path))
    assert code == 2 and "is a folder" in one_line_error(err)
    with pytest.raises(OutputError, match="does not exist"):
        prepare_output_file(tmp_path / "missing" / "x.gkf")
    with pytest.raises(OutputError, match="is an input"):
        prepare_output_file(target, overwrite=True, inputs=[target])
    assert prepare_output_file(target, overwrite=True) == target.resolve()
