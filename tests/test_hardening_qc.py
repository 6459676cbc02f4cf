"""Hardening of the adjustment: no test where none is possible, a swap never passed off as a
removed elevation, every solve converged, a rank test blind to scale, quality control that scales.

Every number is checked against an independent source: a dense QR of the whitened design (numpy),
the simulation's clean solution, the other solver (batch against iSAM2)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpsgraph.campaign.log import read_log, write_log
from cpsgraph.errors import GraphError
from cpsgraph.estimation import solve as solve_module
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import adjust, design
from cpsgraph.estimation.snooping import solve_with_quality_control
from cpsgraph.estimation.solve import solve_built
from cpsgraph.sim.scenario import ScenarioConfig
from cpsgraph.sim.simulate import simulate

CLI = [sys.executable, "-m", "cpsgraph.cli"]
REPO = Path(__file__).resolve().parents[1]


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=REPO)


@pytest.fixture(scope="module")
def default_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("default") / "log"
    assert cli("simulate", "default", "--out", str(out)).returncode == 0
    return out


def _csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open() as handle:
        rows = list(csv.reader(handle))
    return rows[0], rows[1:]


def _write_rows(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


def _sub_log(source: Path, out: Path, stations: list[str]) -> Path:
    """The shots and stations of ``stations`` only, with the control (a format-1 log)."""
    out.mkdir(parents=True)
    for name, column in (("shots.csv", "station"), ("stations.csv", "station")):
        header, rows = _csv_rows(source / name)
        _write_rows(out / name, header, [r for r in rows if r[header.index(column)] in stations])
    (out / "control.csv").write_text((source / "control.csv").read_text())
    return out


def _set_cell(path: Path, row: int, column: str, value: str) -> None:
    header, rows = _csv_rows(path)
    rows[row][header.index(column)] = value
    _write_rows(path, header, rows)


# ----------------------------------------------------------------------------- dof 0


@pytest.mark.parametrize("extra", [[], ["--robust", "huber"], ["--snoop"]])
def test_no_redundancy_is_no_test_not_a_pass(default_log: Path, tmp_path: Path, extra: list[str]) -> None:
    """The control stop's two shots fix its two points exactly (dof 0): even with a 1 m range blunder
    nothing can be checked, so no "passed" and its own exit code (4), w and MDB left empty."""
    log = _sub_log(default_log, tmp_path / "log", ["P0000"])
    header, rows = _csv_rows(log / "shots.csv")
    _set_cell(log / "shots.csv", 0, "range_m", repr(float(rows[0][header.index("range_m")]) + 1.0))
    result = cli("solve", str(log), "--out", str(tmp_path / "out"), *extra)
    assert result.returncode == 4, result.stderr
    assert "no global test possible (dof 0" in result.stdout and "passed" not in result.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())["adjustment"]
    assert summary["dof"] == 0 and summary["status"] == "no test"
    assert summary["global_test"]["passed"] is None and summary["sigma0"] is None
    header, rows = _csv_rows(tmp_path / "out" / "observations.csv")
    assert rows and all(r[header.index("w")] == "" and r[header.index("mdb")] == "" for r in rows)


def test_snooping_down_to_dof_zero_is_no_test(default_log: Path, tmp_path: Path) -> None:
    """A dof-1 network (P0001 resected from two points, one elevation not measured) with a range
    blunder: the test fails; snooping removes a component and leaves dof 0 -- no test, never passed."""
    log = read_log(_sub_log(default_log, tmp_path / "log", ["P0000", "P0001"]))
    log.shots_rae[2, 2] = np.nan
    log.shots_rae[3, 0] += 1.0
    plain = solve_with_quality_control(build_graph(log))
    assert plain.adjustment.dof == 1 and plain.adjustment.status == "failed"
    snooped = solve_with_quality_control(build_graph(log), snoop=True)
    assert snooped.adjustment.dof == 0 and snooped.adjustment.status == "no test"
    assert snooped.adjustment.global_test.passed is None and len(snooped.adjustment.removed) == 1
    assert snooped.adjustment.summary()["global_test"]["passed"] is None


# ----------------------------------------------------------------------------- swapped names


def _swapped_at(log_dir: Path, station: str, out: Path) -> Path:
    out.mkdir(parents=True)
    for name in ("stations.csv", "control.csv"):
        (out / name).write_text((log_dir / name).read_text())
    header, rows = _csv_rows(log_dir / "shots.csv")
    at = [k for k, r in enumerate(rows) if r[0] == station][:2]
    t = header.index("target")
    rows[at[0]][t], rows[at[1]][t] = rows[at[1]][t], rows[at[0]][t]
    _write_rows(out / "shots.csv", header, rows)
    return out


def test_swapped_names_are_undone_not_hidden_by_a_removed_elevation(default_log: Path, tmp_path: Path) -> None:
    """The red team's case: names swapped at P0010 of the paper's two-child formation; snooping used
    to remove one elevation (w = 595), pass the test and leave the last stop 313 m off.  Now the swap
    is identified and the solution is the clean one."""
    bad = _swapped_at(default_log, "P0010", tmp_path / "bad")
    assert cli("solve", str(bad), "--out", str(tmp_path / "plain")).returncode == 3
    result = cli("solve", str(bad), "--out", str(tmp_path / "snooped"), "--snoop")
    assert result.returncode == 0, result.stderr
    assert cli("solve", str(default_log), "--out", str(tmp_path / "clean")).returncode == 0
    summary = json.loads((tmp_path / "snooped" / "summary.json").read_text())
    assert [h["kind"] for h in summary["adjustment"]["hypotheses"]] == ["swap"]
    assert summary["adjustment"]["removed"] == []

    def last(folder: str) -> np.ndarray:
        header, rows = _csv_rows(tmp_path / folder / "estimates.csv")
        row = next(r for r in rows if r[0] == "P0030")
        return np.array([float(row[header.index(c)]) for c in ("x_m", "y_m", "z_m")])

    assert np.linalg.norm(last("snooped") - last("clean")) < 1e-4


@pytest.mark.parametrize("station", ["P0000", "P0007", "P0027"])
def test_swaps_that_one_removed_elevation_used_to_hide(default_log: Path, station: str) -> None:
    """Stops where removing one elevation passed the global test 50-404 m off (31 of 31 stops now end
    with the swap undone; these three were the hardest: the linear fit beat the swap by 5 in vᵀPv)."""
    log = read_log(default_log)
    k = [i for i in range(log.n_shots) if log.shot_station[i] == station][:2]
    targets = list(log.shot_target)
    targets[k[0]], targets[k[1]] = targets[k[1]], targets[k[0]]
    import dataclasses

    qc = solve_with_quality_control(build_graph(dataclasses.replace(log, shot_target=targets)), snoop=True)
    clean = solve_built(build_graph(log))
    assert qc.adjustment.status == "passed"
    assert [h["kind"] for h in qc.adjustment.hypotheses] == ["swap"]
    assert np.linalg.norm(qc.solution.position("P0030") - clean.position("P0030")) < 1e-4


def test_a_removal_the_adapted_network_cannot_check_is_unverifiable(default_log: Path) -> None:
    """One-at-a-time snooping (no swap hypothesis) on a log where two blunders sit in one shot: each
    removal is re-checked in the final network; the status is "passed" only when every removed
    error is detectable there (its re-inserted statistic >= λ0), else "unverifiable"."""
    log = read_log(default_log)
    log.shots_rae[20, 0] += 0.5
    qc = solve_with_quality_control(build_graph(log), snoop=True, hypotheses=("component",))
    assert qc.adjustment.global_test.passed
    for h in qc.adjustment.hypotheses:
        assert "detectable" in h
        assert h["detectable"] == (h["reinserted_statistic"] is not None and h["reinserted_statistic"] >= 17.0)
    expected = "passed" if all(h["detectable"] for h in qc.adjustment.hypotheses) else "unverifiable"
    assert qc.adjustment.status == expected
    assert qc.adjustment.removed[0]["row"] == 22 and qc.adjustment.removed[0]["component"] == "range"


# ----------------------------------------------------------------------------- convergence


def _chain(cycles: int):
    config = ScenarioConfig.model_validate(
        {
            "name": f"chain{cycles}",
            "seed": 5,
            "terrain": {"slope_x": 0.03},
            "route": {"waypoints_xy_m": [[0, 0], [10.0 * cycles, 0]], "step_m": 10.0, "n_stops": cycles + 1},
            "formation": {
                "children": [
                    {"name": "c1", "forward_m": 10, "left_m": 50},
                    {"name": "c2", "forward_m": 10, "left_m": -50},
                ]
            },
        }
    )
    return simulate(config).log


@pytest.fixture(scope="module")
def chain_4000():
    return build_graph(_chain(4000))


@pytest.mark.parametrize("cycles", [1000, 4000])
def test_batch_and_isam2_agree_to_five_hundredths_of_a_millimetre(cycles: int, chain_4000) -> None:
    """The README's promise.  LM alone stopped by its relative cost tolerance 4.7 cm from the optimum
    at 4000 cycles; the Gauss-Newton decrement check takes both to the same point."""
    built = chain_4000 if cycles == 4000 else build_graph(_chain(cycles))
    batch, isam2 = solve_built(built, "batch"), solve_built(built, "isam2")
    worst = max(np.linalg.norm(batch.position(n) - isam2.position(n)) for n in built.log.stations)
    assert worst < 5e-5


def test_without_the_convergence_check_lm_stops_short(chain_4000, monkeypatch: pytest.MonkeyPatch) -> None:
    """The mutation the check guards against: skip it and batch is centimetres from iSAM2."""
    isam2 = solve_built(chain_4000, "isam2")
    monkeypatch.setattr(solve_module, "converge", lambda graph, values, method="batch", built=None: (values, 0))
    batch = solve_built(chain_4000, "batch")
    worst = max(np.linalg.norm(batch.position(n) - isam2.position(n)) for n in chain_4000.log.stations)
    assert worst > 1e-3


def test_a_solve_that_cannot_converge_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """When no step lowers the cost and dogleg does not help, the solve raises instead of returning."""
    built = build_graph(_chain(20))
    monkeypatch.setattr(solve_module, "_step", lambda *args: None)
    monkeypatch.setattr(solve_module, "_dogleg", lambda graph, values, cost: (values, cost))
    monkeypatch.setattr(
        solve_module.gtsam, "LevenbergMarquardtOptimizer", _StoppedAtStart, raising=True
    )  # LM returns its start
    with pytest.raises(GraphError, match=r"batch solve did not converge: the Gauss-Newton step left is"):
        solve_built(built, "batch")


class _StoppedAtStart:
    def __init__(self, graph, initial, params) -> None:  # noqa: ANN001
        self.initial = initial

    def optimize(self):  # noqa: ANN201
        return self.initial

    def iterations(self) -> int:
        return 0


# ----------------------------------------------------------------------------- rank test


def _append_shots(log_dir: Path, out: Path, extra: list[list[str]]) -> Path:
    out.mkdir(parents=True)
    for name in ("stations.csv", "control.csv"):
        (out / name).write_text((log_dir / name).read_text())
    header, rows = _csv_rows(log_dir / "shots.csv")
    _write_rows(out / "shots.csv", header, rows + extra)
    return out


def test_a_near_vertical_shot_is_not_rank_deficient(default_log: Path, tmp_path: Path) -> None:
    """A sound network plus one shot at 89.9993 degrees to a new point (1.2 mm horizontal at 100 m):
    its azimuth row is 80 000 times the others; the rank test judges each unknown against what one
    observation tells of it, so the point is determined (dof unchanged)."""
    header, rows = _csv_rows(default_log / "shots.csv")
    shot = list(rows[8])
    shot[header.index("target")] = "mast_top"
    shot[header.index("range_m")] = "100.0"
    shot[header.index("elevation_rad")] = repr(math.radians(89.9993))
    log = _append_shots(default_log, tmp_path / "log", [shot])
    result = cli("solve", str(log), "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    cli("solve", str(default_log), "--out", str(tmp_path / "base"))
    dof = [json.loads((tmp_path / f / "summary.json").read_text())["adjustment"]["dof"] for f in ("out", "base")]
    assert dof[0] == dof[1]


def test_one_shot_repeated_2000_times_is_not_rank_deficient(default_log: Path) -> None:
    log = read_log(default_log)
    k, n = 9, 2000
    picks = list(range(log.n_shots)) + [k] * n
    repeated = log.with_shots(picks)
    built = build_graph(repeated)
    a = adjust(built, solve_built(built).values)
    assert a.dof == adjust(build_graph(log), solve_built(build_graph(log)).values).dof + 3 * n


def test_two_children_at_one_spot_is_still_rank_deficient() -> None:
    """The defect the rank test exists for is still named (positions of the stop resected from two
    coincident points)."""
    from helpers import scenario

    log = simulate(scenario(n_stops=8, children=((5.0, 10.0), (5.0, 10.0)))).log
    built = build_graph(log)
    try:
        values = solve_built(built).values
    except GraphError:
        return  # refused by the solve already
    with pytest.raises(GraphError, match=r"rank-deficient network: .*P0001 \(position"):
        adjust(built, values)


# ----------------------------------------------------------------------------- figures


def test_quality_control_equals_a_dense_qr_reference() -> None:
    """Redundancy numbers, w, MDB and the external reliability against a dense QR of the whitened
    design (numpy), at 150 cycles with a loop-closing shot (last stop shoots the first point):
    equal to 1e-9; the redundancy numbers sum to dof."""
    log = _chain(150)
    closure = [i for i in range(log.n_shots) if log.shot_station[i] == log.stations[1]][0]
    closed = _with_shot_from(log, log.stations[-1], closure)
    built = build_graph(closed)
    values = solve_built(built).values
    a = adjust(built, values, external=True)
    D = design(built, values)
    A = D.A.toarray()
    scale = np.sqrt((A * A).sum(axis=0))
    Q, R = np.linalg.qr(A / scale)
    n_comp = len(D.components)
    r = 1.0 - (Q[:n_comp] ** 2).sum(axis=1)
    got = np.array([c.redundancy for c in a.components])
    np.testing.assert_allclose(got, r, atol=1e-9)
    assert sum(got) == pytest.approx(a.dof, abs=1e-6)
    X = np.linalg.solve(R, np.linalg.solve(R.T, (A[:n_comp] / scale).T)) / scale[:, None]  # N⁻¹ a_iᵀ
    for k in range(0, n_comp, 97):
        c = a.components[k]
        assert c.w == pytest.approx((c.residual / c.sigma) / math.sqrt(r[k]), rel=1e-8)
        shift = X[:, k] * (c.mdb / c.sigma)
        t = shift[D.translation].reshape(-1, 3)
        assert c.external_m == pytest.approx(float(np.sqrt((t**2).sum(axis=1)).max()), rel=1e-7)


def _with_shot_from(log, station: str, like: int):  # noqa: ANN001
    """The log plus one shot from ``station`` to the target of shot ``like``, measured from the
    solution of the log (a consistent loop closure, same sigmas)."""
    import dataclasses

    from cpsgraph.estimation.factors import shot_error_and_jacobians

    solution = solve_built(build_graph(log))
    target = log.shot_target[like]
    rae = shot_error_and_jacobians(solution.pose(station), solution.position(target), np.zeros(3))[0]
    picks = list(range(log.n_shots)) + [like]
    more = log.with_shots(picks)  # every per-shot field of shot ``like`` repeated, then its station and value
    stations = [*log.shot_station, station]
    return dataclasses.replace(more, shot_station=stations, shots_rae=np.vstack([log.shots_rae, rae]))


def test_write_log_round_trip_of_a_swapped_case(default_log: Path, tmp_path: Path) -> None:
    """The files the swap tests build are logs the reader takes (the fixture is a real log)."""
    bad = _swapped_at(default_log, "P0003", tmp_path / "bad")
    log = read_log(bad)
    write_log(log, tmp_path / "again")
    assert read_log(tmp_path / "again").shot_target == log.shot_target


def test_quality_control_of_a_network_whose_root_clique_holds_a_first_eliminated_variable() -> None:
    """GNU Gama's alex-2015-05-17: GTSAM merges a clique into its root, so the root holds a variable
    eliminated first; the selected inversion goes parent by parent, not by position (a KeyError once)."""
    from cpsgraph.estimation.screening import screened_gama_import

    imported = screened_gama_import(REPO / "tests" / "data" / "gama" / "suite" / "inputs" / "alex-2015-05-17.gkf")
    from cpsgraph.estimation import quality

    built = build_graph(imported.log)
    values = solve_built(built).values
    normal = quality._Normal(quality.design(built, values), built.keys)
    root, *rest = normal._cliques()
    # still the case this test is for: the root clique holds the variable eliminated first
    assert min(normal.position[k] for k in root.keys[: root.n_frontal]) == 0 and rest
    a = adjust(built, values)  # dof 1 as gama-local (its screening drops point 49: tests/test_gama_suite.py)
    assert a.dof == 1 and sum(c.redundancy for c in a.components) == pytest.approx(a.dof, abs=1e-6)
