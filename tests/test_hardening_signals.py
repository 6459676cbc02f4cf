"""Issue 16, signals and a full disk: ``cpsgraph map`` exits cleanly at any moment.

The red team's cases: Ctrl-C or SIGTERM while Open3D (or GTSAM) was being imported gave an
``ImportError`` traceback and exit 1, and once SIGTERM was swallowed and the run finished with exit 0;
a full disk while rerun wrote ``recording.rrd`` hung the process for good (deaf to Ctrl-C and SIGTERM)
and left its scratch folder on the full disk.  Each case runs the real command as a subprocess on a
small simulated campaign folder and checks the exit code, stderr, and the files before and after.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_experiments import EXPERIMENTS, reduced_data

from cpsgraph.pipeline import MAP_OUTPUT_FILES
from cpsgraph.progress import is_progress_line
from cpsgraph.studies.mapping_run import run_mapping

CAMPAIGN_FILES = ("log", "scans", "rig.yaml", "campaign.yaml")
STOP_LINE = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("hardening_signals") / "indoor"
    run_mapping(reduced_data("indoor_hall", 5), EXPERIMENTS / "indoor_hall.yaml", run, progress=False)
    folder = run.parent / "campaign"  # the inputs only: what a real campaign folder holds
    folder.mkdir()
    for name in CAMPAIGN_FILES:
        (shutil.copytree if (run / name).is_dir() else shutil.copy)(run / name, folder / name)
    return folder


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def start(args: list[str], code: str | None = None) -> subprocess.Popen:
    """``cpsgraph ARGS`` (or ``code`` run with ``sys.argv = ARGS``) with SIGINT at its default, as from a
    terminal (a pytest-xdist worker ignores SIGINT, and an ignored signal stays ignored across exec)."""
    command = [sys.executable, "-m", "cpsgraph.cli", *args] if code is None else [sys.executable, "-c", code, *args]
    env = {**os.environ, "COLUMNS": "200"}
    return subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def finish(process: subprocess.Popen, timeout_s: float = 60.0) -> str:
    try:
        _, err = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.communicate()
        pytest.fail(f"hung: no exit {timeout_s} s after the start")
    assert "Traceback" not in err and "╭" not in err, err  # neither Python's nor rich's traceback
    return err


def scratch_left(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".partial." in p.name or p.name.startswith(".map"))


# ----------------------------------------------------------------------------- signals at any moment


@pytest.mark.parametrize("delay_s", [0.3, 1.0, 2.0, 4.0])
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_at_any_moment_exits_cleanly(campaign: Path, tmp_path: Path, signum: int, delay_s: float) -> None:
    # 0.3 s: the CLI's modules loading; 1 s: GTSAM loading or the solve; 2 s: Open3D's import (the first
    # scan read) or the scans streaming; 4 s: the outputs, or a finished run on an idle machine (~3.5 s).
    before = tree(campaign)
    out = tmp_path / "work" / "map"
    out.parent.mkdir()
    process = start(["map", str(campaign), "--out", str(out)])
    time.sleep(delay_s)
    sent = process.poll() is None
    if sent:
        process.send_signal(signum)
    err = finish(process)
    assert scratch_left(out.parent) == []
    assert tree(campaign) == before
    if not sent:  # the run was over before the signal: a complete output
        assert process.returncode == 0, err
        assert sorted(p.name for p in out.iterdir()) == sorted(MAP_OUTPUT_FILES)
        return
    if process.returncode in (0, -signum):
        # The signal met the run's last instants: the output complete and in place, the status of a
        # process killed by the signal while the interpreter shut down (a shell reads 128 + n) or 0.
        assert delay_s >= 2.0, err
        assert json.loads((out / "summary.json").read_text())["n_scans"] == 5
        return
    assert process.returncode == 128 + signum, err
    assert not out.exists()
    lines = [line for line in err.splitlines() if line.strip() and not is_progress_line(line)]
    assert lines in ([], [STOP_LINE[signum]]), err  # [] while the CLI's own modules still load


# An interrupted import of a compiled module, as Python reports it: pybind11's module init fails and
# the signal's exception comes out as "ImportError: initialization failed".
_INTERRUPTED_IMPORT = """
import os, signal, sys, time
import cpsgraph.campaign.scans as scans
from cpsgraph.cli import main

def interrupted_import():
    try:
        os.kill(os.getpid(), signal.{signal})
        time.sleep(5)  # the handler runs here
    except BaseException as exc:
        raise ImportError("initialization failed") from exc

scans.import_open3d = interrupted_import
sys.argv = ["cpsgraph", *sys.argv[1:]]
main()
"""

# A library swallowing the signal's exception (``try: import x / except ImportError: fallback``).
_SWALLOWED = """
import os, signal, sys, time
import cpsgraph.pipeline as pipeline
from cpsgraph.cli import main

real_solve_stage = pipeline.solve_stage

def swallowing_solve_stage(*args):
    try:
        os.kill(os.getpid(), signal.{signal})
        time.sleep(5)  # the handler runs here
    except BaseException:
        pass
    return real_solve_stage(*args)

pipeline.solve_stage = swallowing_solve_stage
sys.argv = ["cpsgraph", *sys.argv[1:]]
main()
"""


@pytest.mark.parametrize(
    ("code", "signum"),
    [(_INTERRUPTED_IMPORT, signal.SIGINT), (_INTERRUPTED_IMPORT, signal.SIGTERM), (_SWALLOWED, signal.SIGTERM)],
    ids=["Open3D import, SIGINT", "Open3D import, SIGTERM", "swallowed SIGTERM"],
)
def test_a_signal_turned_into_another_error_still_stops_the_run(
    campaign: Path, tmp_path: Path, code: str, signum: int
) -> None:
    out = tmp_path / "work" / "map"
    out.parent.mkdir()
    process = start(["map", str(campaign), "--out", str(out)], code.replace("{signal}", signal.Signals(signum).name))
    err = finish(process)
    assert process.returncode == 128 + signum, err
    assert [line for line in err.splitlines() if line.strip() and not is_progress_line(line)] == [STOP_LINE[signum]]
    assert list(out.parent.iterdir()) == []  # no output, no scratch


# ----------------------------------------------------------------------------- a full disk


@pytest.fixture(scope="module")
def output_sizes(campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    """Bytes of each file of a complete map of the campaign (where a full disk will stop the next run)."""
    out = tmp_path_factory.mktemp("reference") / "map"
    process = start(["map", str(campaign), "--out", str(out)])
    finish(process)
    assert process.returncode == 0
    return {p.name: p.stat().st_size for p in out.iterdir()}


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 4 MiB tmpfs (root only): a disk that really fills up."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    if subprocess.run(["umount", str(mount)], capture_output=True).returncode != 0:
        subprocess.run(["umount", "-l", str(mount)], check=True)  # never leave a mount behind
        pytest.fail("the small disk was still busy: a file left open after the failed write")


PAGE = 4096  # tmpfs allocates whole pages: each file's last page counted in full
EARLY = ("observations.csv", "report.html")  # written before the scans stream


def _free_bytes_for(stage: str, sizes: dict[str, int]) -> int:
    """Free space that lets the run write everything before ``stage`` and half of it."""

    def page(name: str) -> int:
        return -(-sizes[name] // PAGE) * PAGE

    early = sum(page(name) for name in EARLY)
    streamed = page("map.laz") + page("map.e57")
    if stage == "streamed":
        return early + streamed // 2
    ply = page("map.ply") + page("trajectory_estimate.tum")
    if stage == "map.ply":
        return early + streamed + page("map.ply") // 2
    return early + streamed + ply + page("recording.rrd") // 2


@pytest.mark.parametrize(
    ("stage", "failing"),
    [("recording.rrd", r"recording\.rrd"), ("map.ply", r"map\.ply"), ("streamed", r"map\.(laz|e57)")],
)
def test_a_full_disk_is_one_line_naming_the_output_and_leaves_nothing(
    campaign: Path, small_disk: Path, output_sizes: dict[str, int], stage: str, failing: str
) -> None:
    ballast = small_disk / "ballast"
    ballast.write_bytes(b"\0" * (shutil.disk_usage(small_disk).free - _free_bytes_for(stage, output_sizes)))
    before = tree(campaign)
    out = small_disk / "map"
    process = start(["map", str(campaign), "--out", str(out)])
    err = finish(process, timeout_s=60.0)  # rerun's file sink hung here for good
    lines = [line for line in err.splitlines() if line.strip() and not is_progress_line(line)]
    assert len(lines) == 1, err
    # "map.e57: cannot write scan 'P0003' (write() failed (ErrorWriteFailed))" or "...: cannot write (No space ...)"
    assert re.fullmatch(rf"error: {re.escape(str(out))}/{failing}: cannot write( scan '\w+')? \(.+\)", lines[0]), err
    assert process.returncode == 2
    assert sorted(p.name for p in small_disk.iterdir()) == ["ballast"]  # no output, no scratch
    assert tree(campaign) == before


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("P0001.ply", r"P0001\.ply: cannot write \(No space left on device\)"),
        ("P0001.pcd", r"P0001\.pcd: Open3D could not write the scan"),
        ("P0001.laz", r"P0001\.laz: cannot write \(IoError: Failed to call write\)"),
        ("P0001.e57", r"P0001\.e57: cannot write scan 'P0001' \(write\(\) failed \(ErrorWriteFailed\)\)"),
    ],
)
def test_a_scan_written_to_a_full_disk_is_refused_not_truncated(
    small_disk: Path, capfd: pytest.CaptureFixture[str], name: str, message: str
) -> None:
    # Open3D's PLY writer reported success here with 1700 of the 10000 vertices written (and printed one
    # RPly line per failed block); `cpsgraph run` would have mapped the truncated scan.
    import numpy as np

    from cpsgraph.campaign.scans import Scan
    from cpsgraph.errors import OutputError
    from cpsgraph.io.scan_files import write_scan

    (small_disk / "ballast").write_bytes(b"\0" * (shutil.disk_usage(small_disk).free - 10 * PAGE))
    scan = Scan(np.random.default_rng(0).normal(size=(10_000, 3)), np.ones(10_000, np.float32))
    capfd.readouterr()
    with pytest.raises(OutputError, match=message) as info:
        write_scan(small_disk / name, scan)
    assert "\n" not in str(info.value)
    assert sorted(p.name for p in small_disk.iterdir()) == ["ballast"]  # no truncated file, no temporary
    printed = capfd.readouterr()
    assert "RPly" not in printed.err + printed.out and "WARNING" not in printed.err + printed.out
