"""Issue 23, sixth pass: the ``cpsgraph`` program ends without the interpreter's teardown once
``solve`` wrote everything (cli._leave_without_teardown).  Its exit code (0, and 3 for a failed
test), its result lines on a pipe and the exit handlers stay as they were; an object freed only by
the teardown is not; a caller of ``main()`` gets its ordinary return; a failed solve exits as before."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cpsgraph.campaign.log import write_log
from cpsgraph.sim.simulate import simulate

from helpers import run_cli, scenario

# The program as ``python -m cpsgraph.cli`` runs it (runpy, __main__ named cpsgraph.cli), with an
# exit handler and an object only the interpreter's teardown frees (its __del__ prints).
_PROGRAM = """
import atexit, runpy, sys

class Freed:
    def __del__(self):
        print("freed at teardown", flush=True)

keep = Freed()
atexit.register(lambda: print("exit handler ran", flush=True))
sys.argv = ["cpsgraph", *sys.argv[1:]]
runpy.run_module("cpsgraph.cli", run_name="__main__", alter_sys=True)
"""


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(simulate(scenario(n_stops=6, seed=2)).log, tmp_path_factory.mktemp("exit") / "log")


def _program(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _PROGRAM, *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(("alpha", "code"), [("1e-12", 0), ("0.999999", 3)])  # the global test passes / fails
def test_the_program_leaves_after_solve_without_teardown(log_dir: Path, tmp_path: Path, alpha: str, code: int) -> None:
    run = _program("solve", str(log_dir), "--out", str(tmp_path / "out"), "--alpha", alpha)
    assert run.returncode == code, run.stderr
    assert "wrote " in run.stdout and "report.html" in run.stdout  # the result lines, flushed to the pipe
    assert run.stdout.strip().endswith("exit handler ran")
    assert "freed at teardown" not in run.stdout
    assert (tmp_path / "out" / "report.html").is_file()


def test_a_failed_solve_and_other_commands_end_as_before(tmp_path: Path) -> None:
    """The check above can fail: without a finished solve the teardown runs (the object is freed)."""
    run = _program("solve", str(tmp_path / "missing"), "--out", str(tmp_path / "out"))
    assert run.returncode == 2 and "error:" in run.stderr
    assert "exit handler ran" in run.stdout and "freed at teardown" in run.stdout


def test_a_caller_of_main_gets_its_return(log_dir: Path, tmp_path: Path) -> None:
    assert run_cli("solve", str(log_dir), "--out", str(tmp_path / "out")) in (0, 3)
    assert run_cli("solve", str(log_dir), "--out", str(tmp_path / "out2")) in (0, 3)  # still here, twice
