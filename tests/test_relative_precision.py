"""Relative precision (cpsgraph/estimation/relative_precision.py): every pair's relative covariance
and 95 % ellipse against a dense-covariance reference (dense QR of the whitened design) and GTSAM's
joint marginals; the Actual/Allowed check; the summary block, CSV and --pair on the command line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
import scipy.linalg as sl

from cpsgraph.campaign.log import write_log
from cpsgraph.errors import ConfigError, GraphError
from cpsgraph.estimation.build import build_graph
from cpsgraph.estimation.quality import design, error_ellipse
from cpsgraph.estimation.relative_precision import (
    PAIR_COLUMNS,
    Tolerance,
    _Normal,
    _with_links,
    _WorldBlocks,
    ellipse_axes,
    parse_pair,
    relative_precision,
    standard_pairs,
    with_named,
)
from cpsgraph.estimation.solve import solve_built
from cpsgraph.sim.simulate import simulate

from helpers import scenario

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def solved():
    campaign = simulate(scenario(n_stops=21, children=((5.0, 10.0), (5.0, -10.0), (12.0, 0.0))))
    built = build_graph(campaign.log)
    return campaign.log, built, solve_built(built)


def _world_jacobian(solution, name: str) -> np.ndarray:  # noqa: ANN001
    """Independent of the module: GTSAM's own Jacobian of Pose3.translation() wrt its tangent."""
    key = solution.built.keys[name]
    if not solution.is_station(name):
        return np.eye(3)
    H = np.zeros((3, 6), order="F")
    solution.values.atPose3(key).translation(H)
    return H


def test_every_pair_equals_the_dense_reference(solved) -> None:
    """Consecutive stops, every stop to the first, stop-to-point and point-to-point pairs: relative
    covariances to 1e-12 m² and the 95 % semi-axes to 1e-9 m of Σ = R⁻¹R⁻ᵀ from a dense QR of the
    whitened design; the joint marginals also against GTSAM's own (Cholesky) to 1e-9 m²."""
    log, built, solution = solved
    named = [(solution.stations[3], solution.points[10]), (solution.points[0], solution.points[-1])]
    pairs = with_named(standard_pairs(solution.stations), named)
    rp = relative_precision(built, solution.values, pairs)
    D = design(built, solution.values)
    R = np.linalg.qr(D.A.toarray(), mode="r")
    R_inv = sl.solve_triangular(R, np.eye(R.shape[0]))
    Sigma = R_inv @ R_inv.T
    columns: dict[str, list[int]] = {}
    for j, name in enumerate(D.names):
        columns.setdefault(name, []).append(j)
    marginals = gtsam.Marginals(built.graph, solution.values)
    for i, (a, b, _) in enumerate(pairs):
        M = np.hstack([-_world_jacobian(solution, a), _world_jacobian(solution, b)])
        index = columns[a] + columns[b]
        C = M @ Sigma[np.ix_(index, index)] @ M.T
        assert np.abs(C - rp.covariance_xyz[i]).max() < 1e-12, (a, b)
        a95, b95, _ = error_ellipse(C[:2, :2], 0.95)
        assert abs(a95 - rp.a95_m[i]) < 1e-9 and abs(b95 - rp.b95_m[i]) < 1e-9, (a, b)
        keys = gtsam.KeyVector([built.keys[a], built.keys[b]])
        G = M @ marginals.jointMarginalCovariance(keys).fullMatrix() @ M.T
        assert np.abs(G - rp.covariance_xyz[i]).max() < 1e-9, (a, b)
    p0, p1 = solution.position(pairs[0][0]), solution.position(pairs[0][1])
    assert rp.distance_m[0] == pytest.approx(np.hypot(*(p1 - p0)[:2]), rel=1e-12)


def test_both_paths_are_used_and_agree(solved) -> None:
    """A stop and the child it shoots share a clique (the clique block); consecutive stops do not
    (measured: 0 of 20: the R solves).  Both give the dense answer above; here, the same Σ_ab."""
    _, built, solution = solved
    D = design(built, solution.values)
    blocks = _WorldBlocks(built, solution.values, D, _Normal(D, built.keys))
    station, target = solution.log.shot_station[5], solution.log.shot_target[5]
    a, b = built.keys[station], built.keys[target]
    in_clique = blocks.cross_in_clique(a, b)
    assert in_clique is not None
    from cpsgraph.estimation.relative_precision import _cross_by_solves

    by_solve = _cross_by_solves(blocks, [(a, b)])[0]
    assert np.abs(in_clique - by_solve).max() < 1e-13
    consecutive = [
        (built.keys[s], built.keys[t]) for s, t in zip(solution.stations[:-1], solution.stations[1:], strict=True)
    ]
    assert sum(blocks.cross_in_clique(s, t) is not None for s, t in consecutive) < len(consecutive)
    # linked by a zero row (the same N), every consecutive pair is in one clique, with the same Σ_ab
    linked = _WorldBlocks(built, solution.values, D, _Normal(_with_links(D, consecutive, built), built.keys))
    for s, t in consecutive:
        block = linked.cross_in_clique(s, t)
        assert block is not None
        assert np.abs(block - _cross_by_solves(blocks, [(s, t)])[0]).max() < 1e-13


def test_ellipse_axes_match_the_eigen_decomposition() -> None:
    rng = np.random.default_rng(4)
    stack = []
    for _ in range(200):
        L = rng.normal(size=(2, 2))
        stack.append(L @ L.T * 10 ** rng.uniform(-8, 0))
    stack.append(np.diag([4e-6, 1e-6]))
    stack.append(np.diag([1e-6, 4e-6]))
    a, b, theta = ellipse_axes(np.array(stack))
    for i, C in enumerate(stack):
        ea, eb, et = error_ellipse(C, 0.95)
        assert a[i] == pytest.approx(ea, rel=1e-9) and b[i] == pytest.approx(eb, rel=1e-6, abs=1e-12)
        assert np.cos(2 * (theta[i] - et)) == pytest.approx(1.0, abs=1e-9)  # same axis (mod π)


def test_actual_against_allowed(solved) -> None:
    """Allowed = a + b ppm of the horizontal distance; a pair passes when its a95 is within it."""
    _, built, solution = solved
    pairs = standard_pairs(solution.stations)
    loose = relative_precision(built, solution.values, pairs, Tolerance(10.0, 0.0))
    assert loose.passed.all() and loose.summary()["n_exceeding"] == 0
    alta = relative_precision(built, solution.values, pairs)
    assert np.allclose(alta.allowed_m, 0.02 + 50e-6 * alta.distance_m, rtol=1e-15)
    assert np.array_equal(alta.passed, alta.a95_m <= alta.allowed_m)
    assert not alta.passed.all()  # a 200 m CPS chain drifts beyond 2 cm + 50 ppm far from the first stop
    worst = alta.summary()["worst"]
    assert worst["ratio"] == pytest.approx(alta.ratio.max())
    assert Tolerance.parse("0.01, 20") == Tolerance(0.01, 20.0)
    for bad in ("0.02", "a,b", "-1,5", "0,0", "nan,1"):
        with pytest.raises(ConfigError):
            Tolerance.parse(bad)
    for bad in ("P0001", "P0001,", "P0001,P0001"):
        with pytest.raises(ConfigError):
            parse_pair(bad)
    with pytest.raises(GraphError, match="nowhere"):
        relative_precision(built, solution.values, [("P0000", "nowhere", "named")])


def test_standard_pairs_are_listed_once() -> None:
    pairs = standard_pairs(["A", "B", "C"])
    assert pairs == [("A", "B", "consecutive+first"), ("B", "C", "consecutive"), ("A", "C", "first")]
    assert with_named(pairs, [("B", "C"), ("A", "x")])[1:] == [
        ("B", "C", "consecutive+named"),
        ("A", "C", "first"),
        ("A", "x", "named"),
    ]


def test_cli_pairs_summary_and_csv(tmp_path: Path, solved, monkeypatch, capsys) -> None:
    log, _, solution = solved
    log_dir = write_log(log, tmp_path / "log")
    named = f"{solution.points[0]},{solution.stations[-1]}"
    cli = [sys.executable, "-m", "cpsgraph.cli", "solve", str(log_dir)]
    done = subprocess.run(
        [*cli, "--out", str(tmp_path / "sol"), "--pair", named, "--tolerance", "0.01,20"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert done.returncode in (0, 3), done.stderr
    block = json.loads((tmp_path / "sol" / "summary.json").read_text())["relative_precision"]
    assert block["tolerance"] == {"a_m": 0.01, "b_ppm": 20.0}
    n_standard = 2 * (len(solution.stations) - 1) - 1
    assert block["n_pairs"] == n_standard + 1 and block["listed"] == "all"
    assert block["pairs"][0]["kind"] == "named" and block["pairs"][0]["from"] == solution.points[0]
    with open(tmp_path / "sol" / "relative_precision.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == PAIR_COLUMNS and len(rows) == block["n_pairs"]
    assert "Relative precision" in (tmp_path / "sol" / "report.html").read_text()
    from cpsgraph.cli import main  # in-process: a second interpreter costs 2 s here

    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", ["cpsgraph", *cli[3:], "--out", str(tmp_path / "bad"), "--pair", "P0000,nowhere"])
    with pytest.raises(SystemExit) as bad:
        main()
    err = capsys.readouterr().err.strip().splitlines()
    assert bad.value.code == 2 and len(err) == 1 and "nowhere" in err[0]
    assert not (tmp_path / "bad").exists()
