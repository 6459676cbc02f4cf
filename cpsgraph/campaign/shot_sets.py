"""Correlated sets over several shots of one stop (``shots_cov.csv``; docs/campaign_log.md).

Some instruments and adjustment programs give a stop's observations with their full covariance
(GNU Gama's ``<obs>`` with a ``<cov-mat>``: the directions and distances of one standpoint, the
directions correlated through the orientation they were reduced with).  A *shot set* is such a
correlated set: parts (shot, kind) of shots of one stop under one covariance.  In the graph it is one
factor over the stop's pose and the shots' targets (cpsgraph.estimation.shot_sets), and its shots are
given up by the per-shot factors.

``shots_cov.csv``  set,row_i,component_i,row_j,component_j,covariance: shots.csv rows (header = row 1)
and component names (range, azimuth, elevation, hdistance); SI units (m^2, rad^2, m rad).  A set's
parts are the (row, component) pairs of its diagonal entries, in file order; an off-diagonal entry not
given is 0.  Every measured component of a member shot is a part of the set, and its sigma in
shots.csv is the square root of its diagonal entry (the reader sets it so).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.csvtable import fail, number, read_table
from cpsgraph.geometry import FloatArray

SHOT_COV_FILE = "shots_cov.csv"
SHOT_COV_COLUMNS = ["set", "row_i", "component_i", "row_j", "component_j", "covariance"]


@dataclass(frozen=True)
class ShotSet:
    """One correlated set: its parts (shot index, kind index) in the order of its covariance (SI)."""

    parts: tuple[tuple[int, int], ...]
    covariance: FloatArray

    @property
    def shots(self) -> list[int]:
        return list(dict.fromkeys(s for s, _ in self.parts))

    def marginal(self, keep: list[tuple[int, int]]) -> FloatArray:
        """The covariance of the parts ``keep`` alone (the others' rows and columns dropped)."""
        index = [self.parts.index(p) for p in keep]
        return np.asarray(self.covariance, float)[np.ix_(index, index)]


def _part(path: Path, row: int, cells: list[str], col: dict[str, int], which: str, shot_of: dict[int, int]) -> tuple:
    r = number(path, row, f"row_{which}", cells[col[f"row_{which}"]])
    if r != int(r) or int(r) not in shot_of:
        raise fail(path, f"row {row}: row_{which} {cells[col[f'row_{which}']]!r} is not a shots.csv row")
    name = cells[col[f"component_{which}"]]
    if name not in kinds.BY_NAME:
        raise fail(path, f"row {row}: component_{which} {name!r} is not one of {', '.join(kinds.NAMES)}")
    return shot_of[int(r)], kinds.BY_NAME[name].index


def read_shot_sets(root: Path, shot_rows: list[int], measured: np.ndarray, stations: list[str]) -> list[ShotSet]:
    """The shot sets of a log folder (none: empty); ``measured``: (N, kinds) which kinds each shot
    measured, ``stations``: each shot's stop."""
    path = root / SHOT_COV_FILE
    header, body = read_table(path, SHOT_COV_COLUMNS, [], must_exist=False)
    if not header:
        return []
    col = {name: header.index(name) for name in header}
    shot_of = {r: i for i, r in enumerate(shot_rows)}
    entries: dict[int, list[tuple[int, tuple, tuple, float]]] = {}
    for row, cells in body:
        s = number(path, row, "set", cells[col["set"]])
        if s != int(s) or s < 0:
            raise fail(path, f"row {row}: set {cells[col['set']]!r} is not a set number (0, 1, 2, ...)")
        a, b = (_part(path, row, cells, col, w, shot_of) for w in ("i", "j"))
        entries.setdefault(int(s), []).append((row, a, b, number(path, row, "covariance", cells[col["covariance"]])))
    out = [_shot_set(path, s, found, measured, stations) for s, found in entries.items()]
    _check_disjoint(path, out, shot_rows)
    return out


def _shot_set(path: Path, s: int, entries: list, measured: np.ndarray, stations: list[str]) -> ShotSet:
    parts = tuple(dict.fromkeys(a for _, a, b, _ in entries if a == b))
    position = {p: n for n, p in enumerate(parts)}
    C = np.zeros((len(parts), len(parts)))
    for row, a, b, value in entries:
        if a not in position or b not in position:
            raise fail(path, f"row {row}: set {s}: ({a}, {b}) has no diagonal entry for one of its parts")
        C[position[a], position[b]] = C[position[b], position[a]] = value
    shots = list(dict.fromkeys(i for i, _ in parts))
    stops = sorted({stations[i] for i in shots})
    if len(stops) != 1:
        raise fail(path, f"set {s}: its shots are from several stops ({', '.join(stops)})")
    for i in shots:
        measured_kinds = {int(k) for k in np.flatnonzero(measured[i])}
        if measured_kinds != {k for j, k in parts if j == i}:
            raise fail(path, f"set {s}: every measured component of its shots must be a part of it (and only those)")
    if np.linalg.eigvalsh(C)[0] <= 0:
        raise fail(path, f"set {s}: the covariance is not positive definite")
    return ShotSet(parts, C)


def _check_disjoint(path: Path, sets: list[ShotSet], shot_rows: list[int]) -> None:
    seen: set[int] = set()
    for shot_set in sets:
        again = seen.intersection(shot_set.shots)
        if again:
            raise fail(path, f"shots.csv row {shot_rows[min(again)]} is in two sets")
        seen.update(shot_set.shots)


def sliced_shot_sets(sets: list[ShotSet], keep: list[int]) -> list[ShotSet]:
    """The sets of a log keeping only the shots ``keep`` (in that order): each over its kept parts'
    marginal, renumbered; a set with no shot kept is gone."""
    new = {old: n for n, old in enumerate(keep)}
    out = []
    for shot_set in sets:
        kept = [p for p in shot_set.parts if p[0] in new]
        if kept:
            out.append(ShotSet(tuple((new[i], k) for i, k in kept), shot_set.marginal(kept)))
    return out


def with_set_sigmas(sigmas_rae: FloatArray, parts: dict[str, FloatArray], sets: list[ShotSet]) -> None:
    """Every part's sigma (in place) = the square root of its set's diagonal entry (what the report
    shows): in ``sigmas_rae`` for the polar shot's kinds, in ``parts[name][:, 1]`` for the others."""
    for shot_set in sets:
        for (i, k), variance in zip(shot_set.parts, np.diag(shot_set.covariance), strict=True):
            entry = kinds.KINDS[k]
            if entry.is_part:
                parts[entry.name][i, 1] = np.sqrt(variance)
            else:
                sigmas_rae[i, entry.column] = np.sqrt(variance)


def shot_set_table(sets: list[ShotSet], shot_rows: list[int]) -> dict[str, tuple[list[str], list[list[object]]]]:
    """``shots_cov.csv`` as (header, rows) for the writer (upper triangle, zeros left out)."""
    if not sets:
        return {}
    rows: list[list[object]] = []
    for s, shot_set in enumerate(sets):
        parts = shot_set.parts
        for a in range(len(parts)):
            for b in range(a, len(parts)):
                value = float(shot_set.covariance[a, b])
                if a == b or value != 0.0:
                    (i, k), (j, m) = parts[a], parts[b]
                    rows.append([s, shot_rows[i], kinds.NAMES[k], shot_rows[j], kinds.NAMES[m], repr(value)])
    return {SHOT_COV_FILE: (SHOT_COV_COLUMNS, rows)}
