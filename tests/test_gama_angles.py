"""Horizontal angles (gama-local ``<angle>``) and horizontal distances against an independent
least-squares adjustment (scipy) of the same simulated 2-D traverse, and against its truth.

No Gama reference network holds angles with a fixed datum (tst-tetrahedron's is constrained), so the
independent source is the textbook adjustment: unknown x, y of the new points, angle = bearing(fs) -
bearing(bs) with Gama's bearings (axes-xy="ne", angles="left-handed": clockwise from x = north),
horizontal distance = |dxy|, weights 1/sigma^2, solved by scipy.optimize.least_squares."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from cpsgraph import solve
from cpsgraph.estimation.quality import adjust
from cpsgraph.estimation.screening import screened_gama_import

GON = math.pi / 200.0
FIXED = {"A": (1000.0, 1000.0), "B": (1000.0, 1400.0)}  # Gama x (north), y (east)
NEW = {"P1": (1250.0, 1150.0), "P2": (1450.0, 1350.0), "P3": (1600.0, 1100.0), "P4": (1350.0, 900.0)}
# (at, backsight, foresight): a closed loop of angles; distances along the loop and two diagonals
ANGLES = [
    ("A", "B", "P1"),
    ("A", "P4", "P1"),
    ("P1", "A", "P2"),
    ("P1", "P4", "P3"),
    ("P2", "P1", "P3"),
    ("P2", "B", "P1"),
    ("P3", "P2", "P4"),
    ("P4", "P3", "A"),
    ("P4", "P1", "P3"),
]
DISTANCES = [("A", "P1"), ("P1", "P2"), ("P2", "P3"), ("P3", "P4"), ("P4", "A"), ("P2", "B"), ("P1", "P3")]
SIGMA_ANGLE_CC, SIGMA_DISTANCE_MM = 10.0, 3.0


def bearing(xy: dict[str, np.ndarray], a: str, b: str) -> float:
    d = xy[b] - xy[a]
    return math.atan2(d[1], d[0])  # from x (north) towards y (east): clockwise


def observed(xy: dict[str, np.ndarray], rng: np.random.Generator | None) -> tuple[list[float], list[float]]:
    noise_a = rng.normal(0, SIGMA_ANGLE_CC * GON / 1e4, len(ANGLES)) if rng else np.zeros(len(ANGLES))
    noise_d = rng.normal(0, SIGMA_DISTANCE_MM * 1e-3, len(DISTANCES)) if rng else np.zeros(len(DISTANCES))
    angles = [
        float((bearing(xy, at, fs) - bearing(xy, at, bs)) % (2 * math.pi) + n)
        for (at, bs, fs), n in zip(ANGLES, noise_a, strict=True)
    ]
    distances = [float(np.linalg.norm(xy[b] - xy[a]) + n) for (a, b), n in zip(DISTANCES, noise_d, strict=True)]
    return angles, distances


def network(angles: list[float], distances: list[float]) -> str:
    points = "".join(f'<point id="{n}" x="{x}" y="{y}" fix="xy"/>' for n, (x, y) in FIXED.items())
    points += "".join(f'<point id="{n}" adj="xy"/>' for n in NEW)
    obs = ""
    for at in [*FIXED, *NEW]:
        body = "".join(
            f'<angle bs="{bs}" fs="{fs}" val="{value / GON!r}"/>'
            for (a, bs, fs), value in zip(ANGLES, angles, strict=True)
            if a == at
        )
        body += "".join(
            f'<distance to="{b}" val="{d!r}"/>' for (a, b), d in zip(DISTANCES, distances, strict=True) if a == at
        )
        if body:
            obs += f'<obs from="{at}">{body}</obs>'
    return (
        '<gama-local xmlns="http://www.gnu.org/software/gama/gama-local"><network axes-xy="ne">'
        f'<points-observations angle-stdev="{SIGMA_ANGLE_CC}" distance-stdev="{SIGMA_DISTANCE_MM}">'
        f"{points}{obs}</points-observations></network></gama-local>"
    )


def scipy_adjustment(angles: list[float], distances: list[float]) -> tuple[dict[str, np.ndarray], float, int]:
    names = list(NEW)

    def coordinates(x: np.ndarray) -> dict[str, np.ndarray]:
        return {**{n: np.array(v) for n, v in FIXED.items()}, **{n: x[2 * i : 2 * i + 2] for i, n in enumerate(names)}}

    def residuals(x: np.ndarray) -> np.ndarray:
        xy = coordinates(x)
        r = [
            (math.remainder(bearing(xy, at, fs) - bearing(xy, at, bs) - value, 2 * math.pi))
            / (SIGMA_ANGLE_CC * GON / 1e4)
            for (at, bs, fs), value in zip(ANGLES, angles, strict=True)
        ]
        r += [
            (np.linalg.norm(xy[b] - xy[a]) - d) / (SIGMA_DISTANCE_MM * 1e-3)
            for (a, b), d in zip(DISTANCES, distances, strict=True)
        ]
        return np.array(r)

    start = np.concatenate([np.array(NEW[n]) + 0.5 for n in names])
    fit = least_squares(residuals, start, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    dof = len(ANGLES) + len(DISTANCES) - 2 * len(names)
    return coordinates(fit.x), math.sqrt(float(fit.fun @ fit.fun) / dof), dof


def solve_network(tmp_path, angles: list[float], distances: list[float]):
    path = tmp_path / "traverse.gkf"
    path.write_text(network(angles, distances))
    imported = screened_gama_import(path)
    solution = solve(imported.log)
    return imported, solution, adjust(solution.built, solution.values)


def enu(x_north: float, y_east: float) -> np.ndarray:
    return np.array([y_east, x_north])


def test_noise_free_angles_and_distances_give_the_truth(tmp_path) -> None:
    truth = {n: np.array(v) for n, v in {**FIXED, **NEW}.items()}
    imported, solution, a = solve_network(tmp_path, *observed(truth, None))
    assert imported.log.measured.sum(axis=0).tolist() == [0, 2 * len(ANGLES), 0]  # an angle = two directions
    for name, (x, y) in NEW.items():
        assert np.abs(solution.position(name)[:2] - enu(x, y)).max() < 1e-6
    assert a.dof == len(ANGLES) + len(DISTANCES) - 2 * len(NEW)  # each angle: 2 directions - 1 orientation
    assert a.vtpv < 1e-6


@pytest.mark.parametrize("seed", [1, 2])
def test_noisy_traverse_matches_an_independent_adjustment(tmp_path, seed: int) -> None:
    truth = {n: np.array(v) for n, v in {**FIXED, **NEW}.items()}
    angles, distances = observed(truth, np.random.default_rng(seed))
    xy, sigma0, dof = scipy_adjustment(angles, distances)
    _, solution, a = solve_network(tmp_path, angles, distances)
    assert a.dof == dof == 8
    assert a.sigma0 == pytest.approx(sigma0, rel=1e-6)
    for name in NEW:
        assert np.abs(solution.position(name)[:2] - enu(*xy[name])).max() < 1e-6
    angle_rows = [c for c in a.components if c.component == "azimuth"]
    distance_rows = [c for c in a.components if c.component == "hdistance"]
    assert len(angle_rows) == 2 * len(ANGLES) and len(distance_rows) == len(DISTANCES)
    assert sum(c.redundancy for c in a.components) == pytest.approx(dof, abs=1e-6)
