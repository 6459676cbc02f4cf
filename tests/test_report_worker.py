"""report.html's figures drawn in a forked worker (issue 23): the same bytes as drawn in line, a
worker that fails or dies is one line and no output, an abandoned worker is reaped."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from cpsgraph.campaign.log import write_log
from cpsgraph.errors import OutputError
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.snooping import solve_with_quality_control
from cpsgraph.io import report, report_figures
from cpsgraph.io.report_worker import FigureWorker
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import THREE_CHILDREN

from helpers import run_cli, scenario


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    log = simulate(scenario(n_stops=12, children=THREE_CHILDREN, seed=5)).log
    log.shots_rae[20, 0] += 0.5  # a range blunder: flagged, drawn, in the histogram's tail
    log_dir = write_log(log, tmp_path_factory.mktemp("worker") / "log")
    qc = solve_with_quality_control(build_graph(log, "fast"), "batch", alpha=0.05)
    return log_dir, qc.solution, qc.adjustment


def _started() -> FigureWorker:
    worker = FigureWorker.start()
    if worker is None:
        pytest.skip("no fork on this platform: the figures are drawn in line")
    return worker


def test_the_worker_draws_the_bytes_drawn_in_line(network) -> None:  # noqa: ANN001
    _, solution, adjustment = network
    worker = _started()
    worker.submit(report.figures_of(solution, adjustment))
    plan, histogram = worker.result()
    assert worker.pid is None  # answered and reaped
    ellipse_of = report.ellipses(solution)
    assert plan == report.plan_plot(solution, ellipse_of, {c.shot for c in adjustment.suspected})
    assert histogram == report.residual_histogram(adjustment)


def test_a_failing_worker_is_one_line(network, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    _, solution, adjustment = network

    def broken(*_: object) -> None:
        raise RuntimeError("no font\nsecond line")

    monkeypatch.setattr(report_figures, "draw", broken)  # before the fork: the child has it
    worker = _started()
    worker.submit(report.figures_of(solution, adjustment))
    with pytest.raises(OutputError) as raised:
        worker.result()
    assert str(raised.value) == "report.html: drawing its figures failed in the worker process: RuntimeError: no font"


def test_a_killed_worker_is_one_line(network) -> None:  # noqa: ANN001
    _, solution, adjustment = network
    worker = _started()
    os.kill(worker.pid, signal.SIGKILL)
    worker.submit(report.figures_of(solution, adjustment))
    with pytest.raises(OutputError, match=r"^report.html: .* worker process: killed by SIGKILL$"):
        worker.result()


def _drawn_where(figure: object) -> str:
    """A stand-in for report_figures.draw: which kind of figure, drawn in which process."""
    return f"{type(figure).__name__} {os.getpid()}"


def test_the_plan_and_the_histogram_are_drawn_side_by_side(network, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    """Two processes draw (the plan's drawer forked by the warm worker), neither of them this one, and
    the drawer is gone (reaped by the worker) once the worker has answered."""
    _, solution, adjustment = network
    monkeypatch.setattr(report_figures, "draw", _drawn_where)
    worker = _started()
    worker_pid = worker.pid
    worker.submit(report.figures_of(solution, adjustment))
    plan, histogram = worker.result()
    (plan_kind, plan_pid), (histogram_kind, histogram_pid) = plan.split(), histogram.split()
    assert (plan_kind, histogram_kind) == ("PlanFigure", "HistogramFigure")
    assert int(histogram_pid) == worker_pid and int(plan_pid) not in (worker_pid, os.getpid())
    with pytest.raises(ProcessLookupError):
        os.kill(int(plan_pid), 0)  # not even a zombie: the worker reaped it before answering


@pytest.mark.parametrize(
    ("failure", "line"),
    [("raise", "RuntimeError: no plan"), ("kill", "killed by SIGKILL")],
)
def test_a_failing_or_killed_plan_drawer_is_one_line(
    network,  # noqa: ANN001
    monkeypatch: pytest.MonkeyPatch,
    failure: str,
    line: str,
) -> None:
    _, solution, adjustment = network

    def plan_fails(figure: object) -> str:
        if isinstance(figure, report_figures.PlanFigure):
            if failure == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError("no plan\nsecond line")
        return _drawn_where(figure)

    monkeypatch.setattr(report_figures, "draw", plan_fails)
    worker = _started()
    worker.submit(report.figures_of(solution, adjustment))
    with pytest.raises(OutputError) as raised:
        worker.result()
    assert str(raised.value) == f"report.html: drawing its figures failed in the worker process: {line}"


def test_an_abandoned_worker_is_ended_and_reaped() -> None:
    worker = _started()
    pid = worker.pid
    worker.close()
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)  # gone: nothing left to reap


def test_cpsgraph_solve_with_a_failing_worker_writes_nothing(
    network, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:  # noqa: ANN001
    log_dir, _, _ = network
    monkeypatch.setattr(report_figures, "draw", lambda *_: 1 / 0)
    out = tmp_path / "out"
    assert run_cli("solve", str(log_dir), "--out", str(out)) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines == [
        "error: report.html: drawing its figures failed in the worker process: ZeroDivisionError: division by zero"
    ]
    assert not out.exists() and not list(tmp_path.iterdir())  # all or nothing: no scratch folder left
    monkeypatch.undo()
    assert run_cli("solve", str(log_dir), "--out", str(out)) == 3  # the blunder fails the global test
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [
            "estimates.csv",
            "observations.csv",
            "relative_precision.csv",
            "report.html",
            "summary.json",
            "trajectory.tum",
        ]
    )


@pytest.mark.parametrize("limits", [None, (30, 50)])
def test_the_legend_placed_once_is_the_legend_searched_each_time(
    network, monkeypatch: pytest.MonkeyPatch, limits: tuple[int, int] | None
) -> None:  # noqa: ANN001
    """The plan's loc="best" legend searched once instead of at each of savefig's three layouts:
    the same bytes, with everything drawn and decimated."""
    _, solution, adjustment = network
    if limits is not None:
        monkeypatch.setattr(report, "MAX_PLOT_ELLIPSES", limits[0])
        monkeypatch.setattr(report, "MAX_PLOT_SHOTS", limits[1])
    plan, _ = report.figures_of(solution, adjustment)
    once = report_figures.plan_png(plan)
    searches: list[int] = []
    original = report_figures._placed_once  # noqa: SLF001

    def counted(legend) -> None:  # noqa: ANN001
        search = legend._find_best_position  # noqa: SLF001
        legend._find_best_position = lambda *a: searches.append(1) or search(*a)  # noqa: SLF001
        original(legend)

    monkeypatch.setattr(report_figures, "_placed_once", counted)
    assert report_figures.plan_png(plan) == once and len(searches) == 1
    monkeypatch.setattr(report_figures, "_placed_once", lambda legend: None)
    assert report_figures.plan_png(plan) == once
