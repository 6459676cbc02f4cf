"""atomic_write_columns writes what atomic_write_rows writes for the same data held column by column
(the same bytes, the same refusals), and observations.csv written that way is the row writer's file."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cpsgraph.errors import OutputError
from cpsgraph.io.atomic import atomic_write_columns, atomic_write_rows
from cpsgraph.io.report import OBSERVATION_COLUMNS, observation_rows, write_observations

HEADER = ["name", "n", "x_m", "note"]


def _rows_and_columns() -> tuple[list[list[object]], list[object]]:
    rng = np.random.default_rng(3)
    x = rng.standard_normal(50) * 10.0 ** rng.integers(-12, 8, 50)
    names = [f"P{i % 7:04d}" for i in range(50)]
    names[3] = "=HYPERLINK(1)"  # a formula: written behind a '
    names[4] = "-5"  # a number's text: written as it is
    notes = ["", "a, b", 'say "x"', "+1 cm", "@me"] * 10
    rows = [[names[i], i, float(x[i]), notes[i]] for i in range(50)]
    return rows, [names, list(range(50)), x, notes]


def test_the_same_bytes_as_the_row_writer(tmp_path) -> None:  # noqa: ANN001
    rows, columns = _rows_and_columns()
    atomic_write_rows(tmp_path / "rows.csv", HEADER, rows)
    atomic_write_columns(tmp_path / "columns.csv", HEADER, columns)
    assert (tmp_path / "columns.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()
    assert "'=HYPERLINK(1)" in (tmp_path / "columns.csv").read_text()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "-inf"])
def test_a_non_finite_cell_is_refused_naming_its_row_and_column(tmp_path, bad) -> None:  # noqa: ANN001
    rows, columns = _rows_and_columns()
    if isinstance(bad, float):
        columns[2] = columns[2].copy()
        columns[2][7] = bad
        rows[7][2] = bad
        column = "x_m"
    else:
        columns[3] = list(columns[3])
        columns[3][7] = bad
        rows[7][3] = bad
        column = "note"
    with pytest.raises(OutputError) as by_rows:
        atomic_write_rows(tmp_path / "rows.csv", HEADER, rows)
    with pytest.raises(OutputError) as by_columns:
        atomic_write_columns(tmp_path / "columns.csv", HEADER, columns)
    assert str(by_columns.value).replace("columns.csv", "rows.csv") == str(by_rows.value)
    assert f"row 9, {column} would be" in str(by_columns.value)
    assert not (tmp_path / "columns.csv").exists()


def test_blank_columns_write_a_non_finite_number_empty(tmp_path) -> None:  # noqa: ANN001
    w = np.array([1.5, np.nan, -np.inf])
    atomic_write_columns(tmp_path / "b.csv", ["w", "n"], [w, [1, 2, 3]], blank_non_finite=["w"])
    assert (tmp_path / "b.csv").read_text() == "w,n\n1.5,1\n,2\n,3\n"


def test_observations_csv_is_the_row_writers_file(tmp_path) -> None:  # noqa: ANN001
    from cpsgraph.estimation.adjusted import solve_adjusted
    from cpsgraph.sim.simulate import simulate

    from helpers import scenario

    shots_log = simulate(scenario(n_stops=6, seed=2)).log
    rae = shots_log.shots_rae.copy()
    rae[5, 0] += 0.3  # a flagged component
    adjustment = solve_adjusted(replace(shots_log, shots_rae=rae)).adjustment
    assert any(c.flagged for c in adjustment.components)
    write_observations(adjustment, tmp_path / "observations.csv")
    atomic_write_rows(tmp_path / "rows.csv", OBSERVATION_COLUMNS, observation_rows(adjustment))
    assert (tmp_path / "observations.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()


def test_solve_runs_with_fewer_collector_passes_and_restores_them(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    """cpsgraph solve raises the collector's first threshold while it runs (cli.GC_ALLOCATIONS) and
    puts it back after, also when the command fails."""
    import gc

    from cpsgraph import cli
    from cpsgraph.campaign.log import write_log
    from cpsgraph.estimation import adjusted
    from cpsgraph.sim.simulate import simulate

    from helpers import run_cli, scenario

    log_dir = write_log(simulate(scenario(n_stops=4, seed=1)).log, tmp_path / "log")
    seen: list[tuple[int, int, int]] = []
    solve_adjusted = adjusted.solve_adjusted

    def recorded(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        seen.append(gc.get_threshold())
        return solve_adjusted(*args, **kwargs)

    monkeypatch.setattr(adjusted, "solve_adjusted", recorded)
    before = gc.get_threshold()
    assert run_cli("solve", str(log_dir), "--out", str(tmp_path / "out")) in (0, 3)  # 3: its test failed
    assert seen[0][0] == max(before[0], cli.GC_ALLOCATIONS) and seen[0][1:] == before[1:]
    assert gc.get_threshold() == before
    assert run_cli("solve", str(tmp_path / "missing"), "--out", str(tmp_path / "out2")) == 2
    assert gc.get_threshold() == before
