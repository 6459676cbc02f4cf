"""Gross absolute terms: observations that disagree with the approximate coordinates by more than a
tolerance (GNU Gama's ``tol-abs`` test, done before the adjustment and left out of it)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.gama import GamaImport, import_gama
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.estimation.gama_approximate import approximate_xy
from cpsgraph.estimation.initialise import initialise
from cpsgraph.geometry import wrap_angle

# The horizontal-distance kind's values (read through its entry)
_HDIST = kinds.BY_NAME["hdistance"]


def gross_absolute_terms(
    log: CampaignLog, tol_abs_m: float, axes: tuple[float, int] = (0.0, 1)
) -> list[tuple[int, int, float]]:
    """(shot, component, deviation in m) of every measured component (3: the horizontal distance)
    whose absolute term from the initial values exceeds ``tol_abs_m``: distances as they are, angles
    as the transverse deviation (angle times the horizontal distance for azimuths, the slope distance
    for elevations).
    Levelled shots only (what the Gama importer writes)."""
    guess = initialise(log)
    xy, gama_yaw = approximate_xy(log, given_xy(log), axes)  # Gama's rule where it places a point

    def at(name: str, xyz: np.ndarray) -> np.ndarray:
        p = np.array(xyz, float)
        if name in xy:
            p[:2] = xy[name]
        return p

    offsets = [
        at(t, guess.point_xyz[t])
        + np.array([0.0, 0.0, h])
        - at(log.station_point.get(s, s), guess.station_xyz_yaw[s][0])
        for s, t, h in zip(log.shot_station, log.shot_target, log.shot_target_height_m, strict=True)
    ]
    yaw = _mean_orientations(log, offsets) | gama_yaw
    out = []
    hdist = _HDIST.values(log)
    for i, station in enumerate(log.shot_station):
        d = offsets[i]
        r, horizontal = float(np.linalg.norm(d)), float(math.hypot(d[0], d[1]))
        computed = (r, math.atan2(d[1], d[0]) - yaw[station], math.atan2(d[2], horizontal))
        z = [*log.shots_rae[i], hdist[i]]
        deviation = (
            abs(z[0] - computed[0]),
            abs(float(wrap_angle(z[1] - computed[1]))) * horizontal,
            abs(z[2] - computed[2]) * r,
            abs(z[3] - horizontal),
        )
        out += [(i, k, deviation[k]) for k in range(4) if kinds.is_measured(z[k]) and deviation[k] > tol_abs_m]
    return out


def singular_points(log: CampaignLog, left_out: list[tuple[int, int, float]]) -> tuple[str, ...]:
    """Adjusted points that lost observations to ``left_out`` and whose x, y what is left cannot
    determine (fewer than two equations: a distance at either end, a direction from a set of two or
    more, a set of n directions at the point n - 1, a tie), in turn until none: Gama then drops them
    (alex-2015-05-17's 49, left with one direction of its own set)."""
    gone = {(i, k) for i, k, _ in left_out}
    fixed = {n for n, c in log.control.items() if np.all(np.asarray(c.sigma_xyz_m)[:2] == 0)}
    at = [(log.station_point.get(s, s), t) for s, t in zip(log.shot_station, log.shot_target, strict=True)]
    touched = {p for i, _ in gone for p in at[i]} - fixed
    singular: list[str] = []
    while True:
        kept = [i for i in range(log.n_shots) if not {at[i][0], at[i][1]} & set(singular)]
        found = [p for p in sorted(touched - set(singular)) if _xy_equations(log, p, kept, gone, at) < 2]
        if not found:
            return tuple(singular)
        singular += found


def _xy_equations(
    log: CampaignLog, p: str, kept: list[int], gone: set[tuple[int, int]], at: list[tuple[str, str]]
) -> int:
    """How many of the kept observations bear on the x, y of ``p`` (see :func:`singular_points`)."""
    z = np.column_stack([log.shots_rae, _HDIST.values(log)])
    has = [[kinds.is_measured(z[i, k]) and (i, k) not in gone for k in range(4)] for i in range(log.n_shots)]
    directions: dict[str, int] = {}
    for i in kept:
        directions[log.shot_station[i]] = directions.get(log.shot_station[i], 0) + int(has[i][1])
    n = 0
    for i in (i for i in kept if p in at[i]):
        n += int(has[i][0]) + int(has[i][3])
        if has[i][1] and directions[log.shot_station[i]] >= 2:
            n += 1 if at[i][1] == p else 0
    n += sum(max(c - 1, 0) for s, c in directions.items() if log.station_point.get(s, s) == p)
    return n + sum(1 for t in log.ties if p in t.points)


def given_xy(log: CampaignLog) -> dict[str, np.ndarray]:
    """The x, y the file gives: fixed control and the approximate coordinates of adjusted points."""
    fixed = {n: c.xyz_m[:2] for n, c in log.control.items() if np.all(np.asarray(c.sigma_xyz_m)[:2] == 0)}
    given = {n: np.asarray(v, float)[:2] for n, v in log.approximate_xyz_m.items() if np.all(np.isfinite(v[:2]))}
    return fixed | given


def _mean_orientations(log: CampaignLog, offsets: list[np.ndarray]) -> dict[str, float]:
    """Each stop's yaw as the circular mean over all its directions (as a set's orientation shift is
    approximated), not from its first direction alone: one direction's error times a few km of
    sight to a far control point would otherwise pass for a gross term."""
    sums: dict[str, complex] = {}
    for i, station in enumerate(log.shot_station):
        az = log.shots_rae[i, 1]
        if kinds.is_measured(az):
            sums[station] = sums.get(station, 0j) + complex(
                math.cos(math.atan2(offsets[i][1], offsets[i][0]) - az),
                math.sin(math.atan2(offsets[i][1], offsets[i][0]) - az),
            )
    return {s: math.atan2(v.imag, v.real) for s, v in sums.items()} | {
        s: 0.0 for s in log.station_tilt if s not in sums
    }


def screened_gama_import(path: str | Path, heights: str = "exact") -> GamaImport:
    """A gama-local network as a log, without what Gama leaves out (notes say what, one line each);
    ``heights`` as in :func:`cpsgraph.campaign.gama.import_gama`."""
    imported = import_gama(path, heights)
    if imported.held_heights:  # a 2-D network: its points' weak priors start from approximate x, y
        imported = imported.hold_heights(initialise(imported.log).point_xyz)
    x_axis, y_axis = imported.axes_xy
    axes = (math.atan2(x_axis[1], x_axis[0]), int(np.sign(x_axis[0] * y_axis[1] - x_axis[1] * y_axis[0])))
    gross = gross_absolute_terms(imported.log, imported.tol_abs_m, axes)
    imported = imported.leave_out(gross, singular_points(imported.log, gross))
    return _leave_out_ties(imported, gross_tie_terms(imported.log, imported.tol_abs_m))


def gross_tie_terms(log: CampaignLog, tol_abs_m: float) -> list[tuple[int, float]]:
    """(tie index, absolute term m) of every height difference and vector part whose value from the
    initial values differs by more than ``tol_abs_m`` (Gama's tol-abs test on its project equations;
    tst-tetrahedron-1's "blunder" dh of 1500.025 m: Gama leaves it out).  Observed coordinates are
    not screened: a point only they reach starts from them (minimal: all of them would go)."""
    if not log.ties:
        return []
    xyz = initialise(log).point_xyz
    out = []
    for i, tie in enumerate(log.ties):
        kind, axis = tie.kind.name, tie.axis
        if kind not in ("height_difference", "vector") or any(p not in xyz for p in tie.points):
            continue
        d = np.asarray(xyz[tie.point_to], float) - np.asarray(xyz[tie.point_from], float)
        predicted = float(d[2] if kind == "height_difference" else d[axis])
        if abs(tie.value - predicted) > tol_abs_m:
            out.append((i, abs(tie.value - predicted)))
    return out


def _leave_out_ties(imported: GamaImport, terms: list[tuple[int, float]]) -> GamaImport:
    """The import without the ties of ``terms`` (a correlated set loses its covariance rows), one
    note each; the reader keeps them out of any later rebuild of the log."""
    if not terms:
        return imported
    reader, log = imported._reader, imported.log
    drop = {i for i, _ in terms}
    notes = list(imported.notes)
    tol_mm = imported.tol_abs_m * 1e3
    for i, term in terms:
        notes.append(f"{log.ties[i].label}: left out, absolute term {term * 1e3:.0f} mm > tol-abs {tol_mm:g} mm")
    covariance = {}
    for number, C in log.tie_covariance.items():
        members = [i for i, t in enumerate(log.ties) if t.set == number]
        keep = [k for k, i in enumerate(members) if i not in drop]
        if keep:
            covariance[number] = np.asarray(C)[np.ix_(keep, keep)]
    kept = [i for i in range(len(log.ties)) if i not in drop]
    if len(reader.ties) == len(log.ties):
        reader.ties = [reader.ties[i] for i in kept]
        reader.tie_elements = [reader.tie_elements[i] for i in kept]
        reader.tie_cov = covariance
    new_log = replace(log, ties=[log.ties[i] for i in kept], tie_covariance=covariance)
    return replace(imported, log=new_log, notes=notes)
