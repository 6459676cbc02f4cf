"""Issue 23, fifth pass: estimates.csv written column by column is the file written row by row (with
and without an error budget's consider columns, stops and points, a refusal naming the same cell);
the figure worker draws the histogram it is sent first and then the plan, the same bytes as drawn in
line; ``cpsgraph solve`` does not import scipy's rotations before its figures are handed over."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpsgraph.errors import OutputError
from cpsgraph.estimation.adjusted import solve_adjusted
from cpsgraph.io import estimates, report
from cpsgraph.io.atomic import atomic_write_rows
from cpsgraph.io.report_worker import FigureWorker
from cpsgraph.sim.simulate import simulate
from cpsgraph.studies.quality_control import THREE_CHILDREN

from helpers import scenario

BUDGET_ERRORS = {  # as tests/test_budget_vce_reuse.py: the simulator writes their budget to the log
    "edm": {"additive_constant_sigma_m": 0.002, "cyclic_amplitude_m": 0.002, "cyclic_period_m": 10.0},
    "prism": {"tilt_effects": True, "aim_sigma_deg": 2.0, "eccentricity_sigma_m": 0.001},
    "inclinometer": {"levels_shots": True, "offset_sigma_arcsec": 30.0, "drift_arcsec_per_stop": 2.0},
}


def _solved(errors: dict | None):  # noqa: ANN202 (an AdjustedSolution)
    extra = {"errors": errors} if errors else {}
    log = simulate(scenario(n_stops=8, seed=4, children=THREE_CHILDREN, **extra)).log
    solution = solve_adjusted(log, "batch", "fast", alpha=0.05)
    solution.keep_marginals()
    return solution


@pytest.fixture(scope="module")
def plain():  # noqa: ANN201
    return _solved(None)


@pytest.fixture(scope="module")
def budgeted():  # noqa: ANN201
    solution = _solved(BUDGET_ERRORS)
    assert solution.budget is not None
    return solution


def _row_file(solution, path: Path) -> bytes:  # noqa: ANN001
    columns = estimates.ESTIMATE_COLUMNS + (estimates.CONSIDER_COLUMNS if solution.budget is not None else [])
    atomic_write_rows(path, columns, estimates.estimate_rows(solution))
    return path.read_bytes()


@pytest.mark.parametrize("which", ["plain", "budgeted"])
def test_estimates_by_columns_are_the_bytes_written_by_rows(which: str, request, tmp_path: Path) -> None:  # noqa: ANN001
    solution = request.getfixturevalue(which)
    assert solution.points and solution.stations
    estimates.write_estimates(solution, tmp_path / "columns.csv")
    by_rows = _row_file(solution, tmp_path / "rows.csv")
    assert (tmp_path / "columns.csv").read_bytes() == by_rows
    header = by_rows.decode().splitlines()[0].split(",")
    assert ("sigma_x_consider_m" in header) == (which == "budgeted")


def test_a_non_finite_sigma_is_refused_naming_the_same_cell(plain, tmp_path: Path) -> None:  # noqa: ANN001
    name = plain.points[1]
    original = plain.covariance(name)
    plain._covariance_cache[name] = np.where(np.eye(3, dtype=bool) & (np.arange(3) == 1), np.nan, original)  # noqa: SLF001
    try:
        with pytest.raises(OutputError) as by_columns:
            estimates.write_estimates(plain, tmp_path / "estimates.csv")
        with pytest.raises(OutputError) as by_rows:
            _row_file(plain, tmp_path / "estimates.csv")
    finally:
        plain._covariance_cache[name] = original  # noqa: SLF001
    row = len(plain.stations) + 2 + 1  # header row 1, the stops, then the second point
    assert str(by_columns.value) == str(by_rows.value)
    assert f"row {row}, sigma_y_m would be nan" in str(by_columns.value)
    assert not list(tmp_path.iterdir())


def test_the_worker_draws_the_histogram_sent_first_then_the_plan(plain) -> None:  # noqa: ANN001
    adjustment = plain.adjustment
    worker = FigureWorker.start()
    if worker is None:
        pytest.skip("no fork on this platform: the figures are drawn in line")
    with pytest.raises(ValueError, match="histogram's data go to the worker first"):
        worker.submit_plan(report.plan_of(plain, adjustment))
    worker.submit_histogram(report.histogram_figure(adjustment))
    assert not worker.submitted
    worker.submit_plan(report.plan_of(plain, adjustment))
    assert worker.submitted
    plan, histogram = worker.result()
    assert worker.pid is None
    assert plan == report.plan_plot(plain, report.ellipses(plain), {c.shot for c in adjustment.suspected})
    assert histogram == report.residual_histogram(adjustment)


def test_solve_imports_scipys_rotations_only_after_the_figures_are_handed_over(tmp_path: Path) -> None:
    """io.estimates no longer imports io.formats (scipy.spatial.transform, 0.1 s) when cpsgraph solve
    starts: it is imported for trajectory.tum, while the worker draws."""
    code = (
        "import sys; import cpsgraph.io.estimates, cpsgraph.io.report, cpsgraph.estimation.adjusted; "
        "print('scipy.spatial.transform' in sys.modules, 'cpsgraph.io.formats' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_integer_cells_by_columns_are_the_bytes_written_by_rows(tmp_path: Path) -> None:
    """An int (observations.csv's row numbers) goes straight to the writer: the same text as the row
    writer's, beside a bool, a NumPy integer, a float and a formula-like name."""
    from cpsgraph.io.atomic import atomic_write_columns

    header = ["row", "flag", "count", "value", "name"]
    columns = [[2, 10**20, -7], [True, False, True], list(np.arange(3)), [0.1, 1e-300, -2.5], ["a", "=b", "-1.5"]]
    atomic_write_columns(tmp_path / "columns.csv", header, columns)
    atomic_write_rows(tmp_path / "rows.csv", header, [list(row) for row in zip(*columns, strict=True)])
    assert (tmp_path / "columns.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()
    assert (tmp_path / "columns.csv").read_text().splitlines()[2] == "100000000000000000000,False,1,1e-300,'=b"


def test_the_marginals_checked_at_once_flag_what_one_by_one_flagged(plain) -> None:  # noqa: ANN001
    """A marginal with a NaN or infinite entry or a negative variance is refused (its name in one
    line) when it is asked for, as when each was checked on its own; a negative covariance is not."""
    from cpsgraph.errors import GraphError
    from cpsgraph.estimation import adjusted

    def blocks(width: int, n: int) -> np.ndarray:
        return np.repeat(np.eye(width)[None], n, axis=0)

    point, pose = blocks(3, 4), blocks(6, 3)
    point[0, 1, 1] = -1e-30  # a negative variance
    point[1, 0, 2] = point[1, 2, 0] = -0.5  # a negative covariance: allowed
    point[2, 2, 0] = np.inf
    pose[1, 4, 5] = np.nan

    class Normal:  # the two members _tangent_marginals reads
        columns = {k: list(range(3)) for k in (10, 11, 12, 13)} | {k: list(range(6)) for k in (20, 21, 22)}

        def joints(self, key_lists: list[list[int]], widths: tuple[int, ...]) -> np.ndarray:
            return point if widths == (3,) else pose

    tangent, invalid = adjusted._tangent_marginals(Normal())  # noqa: SLF001
    one_by_one = {k for k, S in tangent.items() if not (np.all(np.isfinite(S)) and np.all(np.diag(S) >= 0.0))}
    assert invalid == one_by_one == {10, 12, 21}
    name = plain.stations[2]
    key = plain._key(name)  # noqa: SLF001
    saved = plain._tangent_invalid, plain._covariance_cache.pop(name)  # noqa: SLF001
    plain._tangent_invalid = frozenset({key})  # noqa: SLF001
    try:
        with pytest.raises(GraphError, match=f"^marginal covariance of {name} is not finite and non-negative$"):
            plain.covariance(name)
    finally:
        plain._tangent_invalid, plain._covariance_cache[name] = saved  # noqa: SLF001
