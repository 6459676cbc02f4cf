"""Initial values by the sequential CPS procedure (paper section 2.2, steps i-iii).

Children are located from a known parent stop (Eqs. 17-19); a parent stop is located by
resection from two or more known points: the horizontal part is a closed-form 2-D rigid
alignment of the level-frame offsets to the known points, the height the mean of the vertical
offsets.  The procedure walks the log's station runs (consecutive shots from one stop) in time
order, repeating until nothing new is located; whatever stays unknown is not tied to the control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.geometry import FloatArray, offset_from_shot, wrap_angle


@dataclass
class StationRun:
    """Consecutive shots from one parent stop: one CPS step, one iSAM2 update."""

    station: str
    shot_indices: list[int]


@dataclass
class InitialGuess:
    station_xyz_yaw: dict[str, tuple[FloatArray, float]] = field(default_factory=dict)
    point_xyz: dict[str, FloatArray] = field(default_factory=dict)
    update_order: list[StationRun] = field(default_factory=list)  # runs in the order they can be added
    level_offsets: FloatArray | None = None  # level-frame offset of each complete shot (NaN rows otherwise)
    level_azimuth: FloatArray | None = None  # level-frame azimuth of each shot (NaN: not measured)


def station_runs(log: CampaignLog) -> list[StationRun]:
    runs: list[StationRun] = []
    for i, station in enumerate(log.shot_station):
        if runs and runs[-1].station == station:
            runs[-1].shot_indices.append(i)
        else:
            runs.append(StationRun(station, [i]))
    return runs


def resect(points_world_xyz: FloatArray, offsets_level_xyz: FloatArray) -> tuple[FloatArray, float]:
    """Station (xyz, yaw) from >= 2 known points and their level-frame offsets: p = t + Rz(yaw) v.

    Closed-form 2-D Procrustes on the centred horizontal coordinates (plain floats: this runs
    once per stop, on two or three points).
    """
    xyz, yaw = _resect_floats(
        np.asarray(points_world_xyz, float).tolist(), np.asarray(offsets_level_xyz, float).tolist()
    )
    return np.asarray(xyz, float), yaw


def _resect_floats(p: list[list[float]], v: list[list[float]]) -> tuple[list[float], float]:
    n = len(p)
    pm = [sum(q[j] for q in p) / n for j in range(3)]
    vm = [sum(q[j] for q in v) / n for j in range(3)]
    cross = dot = 0.0
    for (px, py, _), (vx, vy, _) in zip(p, v, strict=True):
        px, py, vx, vy = px - pm[0], py - pm[1], vx - vm[0], vy - vm[1]
        cross += vx * py - vy * px
        dot += vx * px + vy * py
    yaw = math.atan2(cross, dot)
    w = _world_from_level_floats(yaw, vm)
    return [pm[0] - w[0], pm[1] - w[1], pm[2] - w[2]], yaw


def _world_from_level_floats(yaw_rad: float, v: list[float]) -> list[float]:
    """``Rz(yaw) v`` in plain floats, the same operations as geometry.world_from_level (the sequential
    procedure rotates one 3-vector at a time: 0.3 us here against 10 us through numpy, measured)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]


def _locate_floats(t: list[float], yaw_rad: float, v: list[float]) -> list[float]:
    w = _world_from_level_floats(yaw_rad, v)
    return [t[0] + w[0], t[1] + w[1], t[2] + w[2]]


def locate_point(station_xyz: FloatArray, station_yaw: float, offset_level_xyz: FloatArray) -> FloatArray:
    t = np.asarray(station_xyz, float).tolist()
    return np.asarray(_locate_floats(t, station_yaw, np.asarray(offset_level_xyz, float).tolist()), float)


UP = np.array([0.0, 0.0, 1.0])


def level_offsets(log: CampaignLog) -> tuple[FloatArray, FloatArray]:
    """Level-frame offsets instrument -> prism of complete shots (NaN rows for partial ones) and the
    level-frame azimuth of every shot that measured one (NaN otherwise).

    Instrument-frame shots are levelled with the logged tilt (R_level_body = Ry(pitch) Rx(roll));
    a shot without elevation is levelled as if horizontal, which is close enough for a start.
    """
    z = log.shots_rae
    if log.shot_frame == "levelled":
        offsets = _from_horizontal_distances(log, offset_from_shot(z))
        return offsets, z[:, 1].copy()
    filled = np.where(np.isnan(z), np.array([1.0, 0.0, 0.0]), z)
    body = offset_from_shot(filled)
    tilt = np.array([log.station_tilt[s] for s in log.shot_station]).reshape(-1, 2)
    cr, sr, cp, sp = np.cos(tilt[:, 0]), np.sin(tilt[:, 0]), np.cos(tilt[:, 1]), np.sin(tilt[:, 1])
    x, y, w = body[:, 0], body[:, 1], body[:, 2]
    y_r, w_r = cr * y - sr * w, sr * y + cr * w  # Rx(roll)
    level = np.column_stack([cp * x + sp * w_r, y_r, -sp * x + cp * w_r])  # Ry(pitch)
    offsets = _from_horizontal_distances(log, np.where(np.isnan(z).any(axis=1)[:, None], np.nan, level))
    azimuth = np.where(np.isnan(z[:, 1]), np.nan, np.arctan2(level[:, 1], level[:, 0]))
    return offsets, azimuth


def _from_horizontal_distances(log: CampaignLog, offsets: FloatArray) -> FloatArray:
    """Offsets of the shots that measured an azimuth and a horizontal distance but no complete
    (range, azimuth, elevation): horizontal part from them, height from the elevation if measured,
    else 0 (a start; instrument-frame azimuths taken as level)."""
    hd = np.asarray(log.shot_hdist_m, float)
    az, el = log.shots_rae[:, 1], log.shots_rae[:, 2]
    use = np.isnan(offsets[:, 0]) & np.isfinite(hd) & np.isfinite(az)
    if use.any():
        offsets = offsets.copy()
        up = np.where(np.isnan(el), 0.0, hd * np.tan(np.nan_to_num(el)))
        offsets[use] = np.column_stack([hd * np.cos(az), hd * np.sin(az), up])[use]
    return offsets


def prism_position(log: CampaignLog, i: int, point_xyz: dict[str, FloatArray]) -> FloatArray:
    return point_xyz[log.shot_target[i]] + log.shot_target_height_m[i] * UP


def _yaw_from_azimuths(
    log: CampaignLog, shot_indices: list[int], t: FloatArray, azimuth: FloatArray, point_xyz: dict[str, FloatArray]
) -> float | None:
    for i in shot_indices:
        if log.shot_target[i] in point_xyz and not math.isnan(azimuth[i]):
            d = prism_position(log, i, point_xyz) - t
            if math.hypot(d[0], d[1]) > 1e-6:
                return float(wrap_angle(math.atan2(d[1], d[0]) - azimuth[i]))
    return None


def try_locate_station(
    log: CampaignLog,
    station: str,
    shot_indices: list[int],
    offsets: FloatArray,
    point_xyz: dict[str, FloatArray],
    known_xyz: FloatArray | None,
    azimuth: FloatArray | None = None,
) -> tuple[FloatArray, float] | None:
    """Locate a stop from its shots to known points; ``known_xyz`` if the control gives its position.

    A stop set up over a located point sits at that point plus its instrument height."""
    azimuth = log.shots_rae[:, 1] if azimuth is None else azimuth
    mark = log.station_point.get(station)
    if known_xyz is None and mark is not None and mark in point_xyz:
        known_xyz = point_xyz[mark] + log.instrument_height_m(station) * UP
    if known_xyz is not None:
        yaw = _yaw_from_azimuths(log, shot_indices, known_xyz, azimuth, point_xyz)
        return None if yaw is None else (known_xyz, yaw)
    first: dict[str, int] = {}
    for i in shot_indices:
        if log.shot_target[i] in point_xyz and not math.isnan(offsets[i, 0]):  # x is NaN whenever a component is
            first.setdefault(log.shot_target[i], i)
    if len(first) < 2:
        return None
    # Plain floats (prism z = point z + height, as prism_position): this runs once per stop in every
    # iSAM2 update, where numpy on 3-vectors cost 0.35 of the 1.05 s profiled for 3000 stops.
    heights, targets = log.shot_target_height_m, log.shot_target
    prisms = []
    for i in first.values():
        x, y, z = point_xyz[targets[i]].tolist()
        prisms.append([x, y, z + float(heights[i])])
    xyz, yaw = _resect_floats(prisms, offsets[list(first.values())].tolist())
    return np.asarray(xyz, float), yaw


def _intersect(
    log: CampaignLog, target: str, shots: list[int], stations: dict[str, tuple[FloatArray, float]], azimuth: FloatArray
) -> FloatArray | None:
    """Horizontal intersection of the azimuth rays of two located stops (directions only); height
    from the stops' mean (refined by the adjustment, or left to the rank check if nothing fixes it)."""
    rays = []
    for i in shots:
        station = log.shot_station[i]
        if station in stations and not math.isnan(azimuth[i]):
            t, yaw = stations[station]
            angle = yaw + azimuth[i]
            rays.append((t, np.array([math.cos(angle), math.sin(angle)])))
    for a in range(len(rays)):
        for b in range(a + 1, len(rays)):
            (ta, da), (tb, db) = rays[a], rays[b]
            M = np.column_stack([da, -db])
            if abs(np.linalg.det(M)) > 0.05:  # rays cross at more than ~3 degrees
                s, _ = np.linalg.solve(M, (tb - ta)[:2])
                xy = ta[:2] + s * da
                return np.array([xy[0], xy[1], 0.5 * (ta[2] + tb[2])])
    return None


def _locate_from_station(
    log: CampaignLog, run: StationRun, t: FloatArray, yaw: float, offsets: FloatArray, points: dict[str, FloatArray]
) -> None:
    mark = log.station_point.get(run.station)
    if mark is not None and mark not in points:
        points[mark] = t - log.instrument_height_m(run.station) * UP
    for i in run.shot_indices:
        target = log.shot_target[i]
        if target not in points and not math.isnan(offsets[i, 0]):  # x is NaN whenever a component is
            points[target] = locate_point(t, yaw, offsets[i]) - log.shot_target_height_m[i] * UP


def _control_guess(log: CampaignLog, guess: InitialGuess) -> dict[str, FloatArray]:
    control_position: dict[str, FloatArray] = {}
    for entry in log.control.values():
        if entry.name in log.station_tilt:
            if entry.yaw_rad is not None:
                guess.station_xyz_yaw[entry.name] = (entry.xyz_m.copy(), float(entry.yaw_rad))
            else:
                control_position[entry.name] = entry.xyz_m.copy()
        else:
            guess.point_xyz[entry.name] = entry.xyz_m.copy()
    return control_position


def _intersect_pending(log: CampaignLog, guess: InitialGuess, azimuth: FloatArray) -> bool:
    shots_by_target: dict[str, list[int]] = {}
    for i, t in enumerate(log.shot_target):
        shots_by_target.setdefault(t, []).append(i)
    found = False
    for target, shots in shots_by_target.items():
        if target not in guess.point_xyz:
            p = _intersect(log, target, shots, guess.station_xyz_yaw, azimuth)
            if p is not None:
                guess.point_xyz[target] = p
                found = True
    return found


def initialise(log: CampaignLog) -> InitialGuess:
    """Sequential CPS initial values for every stop and point, or a GraphError naming the first untied stop."""
    offsets, azimuth = level_offsets(log)
    return _common_case_initialise(log, offsets, azimuth) or _general_initialise(log, offsets, azimuth)


def _common_case_initialise(log: CampaignLog, offsets: FloatArray, azimuth: FloatArray) -> InitialGuess | None:
    """The sequential procedure for the common log (every shot complete, no setups, no target
    heights) in plain floats; None whenever the general procedure is needed (intersections, an
    untied stop and its error).  Same operations as the general one, so the same values to the bit
    (tests/test_fast_path.py).  Measured 32 -> 13 ms CPU at 1000 cycles: the general procedure pays
    numpy calls on 3-vectors per shot."""
    if log.station_point or np.any(log.shot_target_height_m) or np.isnan(offsets).any():
        return None
    guess = InitialGuess(level_offsets=offsets, level_azimuth=azimuth)
    control_position = _control_guess(log, guess)
    stations = {n: (xyz.tolist(), yaw) for n, (xyz, yaw) in guess.station_xyz_yaw.items()}
    points = {n: xyz.tolist() for n, xyz in guess.point_xyz.items()}
    off, targets = offsets.tolist(), log.shot_target
    shots_by_station: dict[str, list[int]] = {}
    for i, s in enumerate(log.shot_station):
        shots_by_station.setdefault(s, []).append(i)
    pending = station_runs(log)
    while pending:
        still: list[StationRun] = []
        for run in pending:
            located = stations.get(run.station)
            if located is None:
                located = _locate_station_floats(
                    log, shots_by_station[run.station], off, azimuth, points, control_position.get(run.station)
                )
                if located is None:
                    still.append(run)
                    continue
                stations[run.station] = located
            t, yaw = located
            for i in run.shot_indices:
                if targets[i] not in points:
                    points[targets[i]] = _locate_floats(t, yaw, off[i])
            guess.update_order.append(run)
        if len(still) == len(pending):
            return None
        pending = still
    if not stations.keys() >= log.station_tilt.keys():
        return None
    guess.station_xyz_yaw = {n: (np.asarray(t, float), float(yaw)) for n, (t, yaw) in stations.items()}
    guess.point_xyz = {n: np.asarray(p, float) for n, p in points.items()}
    return guess


def _locate_station_floats(
    log: CampaignLog,
    shots: list[int],
    off: list[list[float]],
    azimuth: FloatArray,
    points: dict[str, list[float]],
    known_xyz: FloatArray | None,
) -> tuple[list[float], float] | None:
    """try_locate_station for a stop with complete shots to points without target heights."""
    if known_xyz is not None:
        yaw = _yaw_from_azimuths(log, shots, known_xyz, azimuth, points)
        return None if yaw is None else (known_xyz.tolist(), yaw)
    first: dict[str, int] = {}
    for i in shots:
        if log.shot_target[i] in points:
            first.setdefault(log.shot_target[i], i)
    if len(first) < 2:
        return None
    return _resect_floats([points[log.shot_target[i]] for i in first.values()], [off[i] for i in first.values()])


def _general_initialise(log: CampaignLog, offsets: FloatArray, azimuth: FloatArray) -> InitialGuess:
    guess = InitialGuess(level_offsets=offsets, level_azimuth=azimuth)
    stations, points = guess.station_xyz_yaw, guess.point_xyz
    control_position = _control_guess(log, guess)
    shots_by_station: dict[str, list[int]] = {}
    for i, s in enumerate(log.shot_station):
        shots_by_station.setdefault(s, []).append(i)

    pending = station_runs(log)
    while pending:
        still: list[StationRun] = []
        for run in pending:
            if run.station not in stations:
                located = try_locate_station(
                    log,
                    run.station,
                    shots_by_station[run.station],
                    offsets,
                    points,
                    control_position.get(run.station),
                    azimuth,
                )
                if located is None:
                    still.append(run)
                    continue
                stations[run.station] = located
            _locate_from_station(log, run, *stations[run.station], offsets, points)
            guess.update_order.append(run)
        progressed = len(still) < len(pending)
        pending = still
        if pending and not progressed and not _intersect_pending(log, guess, azimuth):
            run = pending[0]
            raise GraphError(
                f"{log.source}: stop {run.station} is not tied to the control: it shoots fewer than two located points "
                f"(targets: {', '.join(sorted({log.shot_target[i] for i in shots_by_station[run.station]}))})"
            )
    _intersect_pending(log, guess, azimuth)
    for station in log.station_tilt:
        if station not in stations:
            if station in control_position:
                raise GraphError(f"{log.source}: stop {station} has a control position but no shot fixes its yaw")
            raise GraphError(
                f"{log.source}: stop {station} has an attitude row but no shots: it is not tied to the control"
            )
    for point in log.points:
        if point not in points:
            raise GraphError(
                f"{log.source}: point {point} is not located: "
                "no complete shot from a located stop and no two crossing directions"
            )
    return guess
