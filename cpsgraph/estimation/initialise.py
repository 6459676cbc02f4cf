"""Initial values by the sequential CPS procedure (paper section 2.2, steps i-iii).

Children are located from a known parent stop (Eqs. 17-19); a parent stop is located by
resection from two or more known points: the horizontal part is a closed-form 2-D rigid
alignment of the level-frame offsets to the known points, the height the mean of the vertical
offsets.  The procedure walks the log's station runs (consecutive shots from one stop) in time
order, repeating until nothing new is located; whatever stays unknown is not tied to the control.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.estimation.ties import locate_by_tie, part_error_and_jacobians, tie_starts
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

# The horizontal-distance kind's values (read through its entry)
_HDIST = kinds.BY_NAME["hdistance"]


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
    filled = np.where(kinds.measured(z), z, np.array([1.0, 0.0, 0.0]))
    level = _level_from_body(log, offset_from_shot(filled))
    offsets = _from_horizontal_distances(
        log, np.where(kinds.measured(z).all(axis=1)[:, None], level, kinds.NOT_MEASURED)
    )
    azimuth = np.where(kinds.measured(z[:, 1]), np.arctan2(level[:, 1], level[:, 0]), kinds.NOT_MEASURED)
    return offsets, azimuth


def _level_from_body(log: CampaignLog, body: FloatArray) -> FloatArray:
    """Body-frame vectors of each shot in its stop's level frame: R_level_body = Ry(pitch) Rx(roll)."""
    tilt = np.array([log.station_tilt[s] for s in log.shot_station]).reshape(-1, 2)
    cr, sr, cp, sp = np.cos(tilt[:, 0]), np.sin(tilt[:, 0]), np.cos(tilt[:, 1]), np.sin(tilt[:, 1])
    x, y, w = body[:, 0], body[:, 1], body[:, 2]
    y_r, w_r = cr * y - sr * w, sr * y + cr * w  # Rx(roll)
    return np.column_stack([cp * x + sp * w_r, y_r, -sp * x + cp * w_r])  # Ry(pitch)


def _from_horizontal_distances(log: CampaignLog, offsets: FloatArray) -> FloatArray:
    """Offsets of the shots that measured an azimuth and a horizontal distance but no complete
    (range, azimuth, elevation): horizontal part from them, height from the elevation if measured,
    else 0 (a start; instrument-frame azimuths taken as level)."""
    hd = _HDIST.values(log)
    az, el = log.shots_rae[:, 1], log.shots_rae[:, 2]
    use = ~kinds.measured(offsets[:, 0]) & kinds.measured(hd) & kinds.measured(az)
    if use.any():
        offsets = offsets.copy()
        up = np.where(kinds.measured(el), hd * np.tan(np.nan_to_num(el)), 0.0)
        offsets[use] = np.column_stack([hd * np.cos(az), hd * np.sin(az), up])[use]
    return offsets


def prism_position(log: CampaignLog, i: int, point_xyz: dict[str, FloatArray]) -> FloatArray:
    return point_xyz[log.shot_target[i]] + log.shot_target_height_m[i] * UP


def _yaw_from_azimuths(
    log: CampaignLog, shot_indices: list[int], t: FloatArray, azimuth: FloatArray, point_xyz: dict[str, FloatArray]
) -> float | None:
    for i in shot_indices:
        if log.shot_target[i] in point_xyz and kinds.is_measured(azimuth[i]):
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
        if log.shot_target[i] in point_xyz and kinds.is_measured(offsets[i, 0]):  # x is NaN whenever a component is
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
        if station in stations and kinds.is_measured(azimuth[i]):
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
        if target not in points and kinds.is_measured(offsets[i, 0]):  # x is NaN whenever a component is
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
    if log.station_point or np.any(log.shot_target_height_m) or not kinds.measured(offsets).all() or log.ties:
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

    meas: tuple[FloatArray, FloatArray] | None = None  # level_measurements, made when a closed form stalls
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
            meas = meas or level_measurements(log, azimuth)
            if (
                not _place_stalled(log, guess, pending, shots_by_station, meas)
                and not place_from_ties(log, guess)
                and not _place_approximate(log, guess)
            ):
                run = pending[0]
                untied = _untied_stop(log, run.station, shots_by_station[run.station], points, meas)
                raise GraphError(untied + _approximate_hint(log))
    _intersect_pending(log, guess, azimuth)
    if not points.keys() >= set(log.points):
        meas = meas or level_measurements(log, azimuth)
        _place_stalled(log, guess, [], shots_by_station, meas)
        place_from_ties(log, guess)
        _place_approximate(log, guess)
    for station in log.station_tilt:
        if station not in stations:
            if station in control_position:
                raise GraphError(f"{log.source}: stop {station} has a control position but no shot fixes its yaw")
            raise GraphError(
                f"{log.source}: stop {station} has an attitude row but no shots: it is not tied to the control"
            )
    for point in log.points:
        if point not in points:
            raise GraphError(_unlocated_point(log, point, stations, meas or level_measurements(log, azimuth)))
    return guess


# --- Placing a stop or a point from any sufficient subset of observations ---------------------------
#
# When the sequential procedure stalls (no stop sees two located points by complete shots, no point is
# seen by two crossing directions), the unknown's (x, y, z, yaw) of a stop, or (x, y, z) of a point, is
# fitted by least squares to whatever its shots to located ends measured: slope distances, level-frame
# azimuths and elevations, horizontal distances, each over its sigma.  Started from a closed form where
# one exists (one complete shot: the stop on that shot's polar offset, for a ring of yaws) and from a
# ring around the located ends otherwise; the lowest cost wins and is kept only if its Jacobian has full
# rank (the observations fix every coordinate).

_YAW_STARTS_RAD = np.linspace(-math.pi, math.pi, 12, endpoint=False)
_RING_STARTS_RAD = np.linspace(-math.pi, math.pi, 8, endpoint=False)
# Smallest singular value of the weighted Jacobian relative to the largest below which a coordinate
# counts as unobserved: a true rank defect sits at 1e-12..1e-16 (rounding); the weakest real geometry
# seen here (two directions with zenith angles 0.5 m of height apart over 11 m sights) at ~1e-3.
_RANK_TOLERANCE = 1e-9


@dataclass
class _Sights:
    """Shots between an unknown and located ends: each other end's position (the prism for a stop's
    sights, the stop for a point's) and yaw, the prism height, and what the shot measured in the level
    frame, (range_m, azimuth_rad, elevation_rad, hdist_m) over its sigmas (NaN: not measured)."""

    shots: list[int]
    end_xyz: FloatArray
    end_yaw_rad: FloatArray
    height_m: FloatArray
    z: FloatArray
    sigma: FloatArray

    @property
    def n_equations(self) -> int:
        return int(kinds.measured(self.z).sum())

    def count(self, columns: list[int]) -> int:
        """How many sights measured any of ``columns`` (0 range, 1 azimuth, 2 elevation, 3 hdist)."""
        return int(kinds.measured(self.z[:, columns]).any(axis=1).sum())


def level_measurements(log: CampaignLog, azimuth: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(N, 4) range_m, level azimuth_rad, level elevation_rad, hdist_m of every shot and their sigmas.

    Instrument-frame directions are levelled with the logged tilt (a start: the adjustment refines it);
    an instrument-frame elevation without its azimuth cannot be levelled and is left out here."""
    rae = log.shots_rae
    elevation = rae[:, 2].copy()
    if log.shot_frame != "levelled":
        unit = np.column_stack([np.ones(len(rae)), np.nan_to_num(rae[:, 1]), np.nan_to_num(rae[:, 2])])
        level = _level_from_body(log, offset_from_shot(unit))
        elevation = np.where(
            ~kinds.measured(rae[:, 1:]).all(axis=1),
            kinds.NOT_MEASURED,
            np.arctan2(level[:, 2], np.hypot(*level[:, :2].T)),
        )
    z = np.column_stack([rae[:, 0], azimuth, elevation, _HDIST.values(log)])
    sigma = np.column_stack([log.shot_sigmas_rae, _HDIST.sigmas(log)])
    return z, sigma


def _predict(t_world: FloatArray, yaw_rad: FloatArray, prism_world: FloatArray) -> FloatArray:
    """(n, 4) range, level azimuth, level elevation, horizontal distance from stops to prisms."""
    d = prism_world - t_world
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    vx, vy, vz = c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0], d[:, 2]
    h = np.hypot(vx, vy)
    return np.column_stack([np.hypot(h, vz), np.arctan2(vy, vx), np.arctan2(vz, h), h])


def _weighted(predicted: FloatArray, sights: _Sights) -> FloatArray:
    diff = predicted - sights.z
    diff[:, 1] = wrap_angle(diff[:, 1])
    return (diff / sights.sigma)[kinds.measured(sights.z)]


def _best_fit(residuals: Callable[[FloatArray], FloatArray], starts: list[FloatArray]) -> FloatArray | None:
    """The lowest-cost least-squares fit over the starts, or None if it leaves a coordinate unobserved."""
    if not starts or residuals(starts[0]).size < len(starts[0]):
        return None
    from scipy.optimize import least_squares  # 0.13-0.4 s to import: only the rare logs that need it pay

    best = None
    for x0 in starts:
        fit = least_squares(residuals, x0, method="lm")
        if np.all(np.isfinite(fit.x)) and (best is None or fit.cost < best.cost):
            best = fit
    if best is None:
        return None
    singular = np.linalg.svd(best.jac, compute_uv=False)
    return best.x if singular[-1] > _RANK_TOLERANCE * singular[0] else None


def _station_sights(log: CampaignLog, shots: list[int], points: dict[str, FloatArray], meas: tuple) -> _Sights:
    z, sigma = meas
    used = [i for i in shots if log.shot_target[i] in points]
    heights = np.asarray(log.shot_target_height_m, float)[used]
    prisms = np.array([points[log.shot_target[i]] for i in used], float).reshape(-1, 3) + heights[:, None] * UP
    return _Sights(used, prisms, np.zeros(len(used)), heights, z[used], sigma[used])


def _point_sights(
    log: CampaignLog, shots: list[int], stations: dict[str, tuple[FloatArray, float]], meas: tuple
) -> _Sights:
    z, sigma = meas
    used = [i for i in shots if log.shot_station[i] in stations]
    xyz = np.array([stations[log.shot_station[i]][0] for i in used], float).reshape(-1, 3)
    yaw = np.array([stations[log.shot_station[i]][1] for i in used], float)
    heights = np.asarray(log.shot_target_height_m, float)[used]
    return _Sights(used, xyz, yaw, heights, z[used], sigma[used])


def _ring(centre: FloatArray, sights: _Sights, heights: tuple[float, ...] = (0.0,)) -> list[FloatArray]:
    """Starts on rings around the located ends, their radius a measured distance (else 10 m), at
    ``heights`` times that radius above the ends' mean."""
    distances = sights.z[:, [0, 3]]
    radius = float(np.nanmedian(distances)) if np.isfinite(distances).any() else 10.0
    return [centre + radius * np.array([math.cos(a), math.sin(a), dz]) for dz in heights for a in _RING_STARTS_RAD]


def _station_starts(sights: _Sights) -> list[FloatArray]:
    starts = []
    complete = np.flatnonzero(kinds.measured(sights.z[:, :3]).all(axis=1))
    if complete.size:  # the stop on one complete shot's polar offset, for a ring of yaws
        k = complete[0]
        v = offset_from_shot(sights.z[k, :3])
        for yaw in _YAW_STARTS_RAD:
            starts.append(np.append(sights.end_xyz[k] - np.asarray(_world_from_level_floats(yaw, v.tolist())), yaw))
    with_azimuth = np.flatnonzero(kinds.measured(sights.z[:, 1]))
    for t in _ring(sights.end_xyz.mean(axis=0), sights):
        yaw = 0.0
        if with_azimuth.size:  # turned so that the first direction points at its prism
            d = sights.end_xyz[with_azimuth[0]] - t
            yaw = float(wrap_angle(math.atan2(d[1], d[0]) - sights.z[with_azimuth[0], 1]))
        starts.append(np.append(t, yaw))
    return starts


@dataclass
class _TieTerms:
    """The ties between one unlocated point and located ones: their weighted residuals as a function
    of the point's position (correlations left out: a start), how many, and the partners' mean."""

    residuals: Callable[[FloatArray], FloatArray]
    n: int
    centre: FloatArray
    starts: list[FloatArray]


def _tie_terms(log: CampaignLog, name: str | None, located: dict[str, FloatArray]) -> _TieTerms | None:
    if name is None or not log.ties:
        return None
    chosen = [t for t in log.ties if name in t.points and all(q == name or q in located for q in t.points)]
    if not chosen:
        return None

    def residuals(p: FloatArray) -> FloatArray:
        out = [part_error_and_jacobians(t, [p if q == name else located[q] for q in t.points])[0] for t in chosen]
        return np.array(out) / np.array([t.sigma for t in chosen])

    partners = [located[q] for t in chosen for q in t.points if q != name]
    centre = np.mean(partners, axis=0) if partners else np.zeros(3)
    return _TieTerms(residuals, len(chosen), centre, tie_starts(chosen, name, located))


def place_station(
    log: CampaignLog, shots: list[int], points: dict[str, FloatArray], meas: tuple, station: str | None = None
) -> tuple[FloatArray, float] | None:
    """A stop's (xyz, yaw) fitted to its shots to located points (and the ties of the point it is set
    up over), or None if they do not fix it.  A height nothing fixes (directions and azimuths only)
    is held at the located points' mean, as for a point."""
    sights = _station_sights(log, shots, points, meas)
    mark = log.station_point.get(station) if station is not None else None
    terms = _tie_terms(log, mark, points)
    n_ties = terms.n if terms is not None else 0
    if sights.n_equations + n_ties < 3 or sights.count([1]) == 0:
        return None
    below = log.instrument_height_m(station) * UP if mark is not None else np.zeros(3)

    def residuals(u: FloatArray) -> FloatArray:
        r = _weighted(_predict(u[:3], u[3], sights.end_xyz), sights)
        return r if terms is None else np.concatenate([r, terms.residuals(u[:3] - below)])

    starts = _station_starts(sights)
    u = _best_fit(residuals, starts) if sights.n_equations + n_ties >= 4 else None
    if u is None and terms is not None:
        z0 = float(sights.end_xyz[:, 2].mean())

        def level(v: FloatArray) -> FloatArray:
            return residuals(np.array([v[0], v[1], z0, v[2]]))

        v = _best_fit(level, [np.array([s[0], s[1], s[3]]) for s in starts])
        u = None if v is None else np.array([v[0], v[1], z0, v[2]])
    return None if u is None else (u[:3].copy(), float(wrap_angle(u[3])))


def place_point(
    log: CampaignLog,
    shots: list[int],
    stations: dict[str, tuple[FloatArray, float]],
    meas: tuple,
    terms: _TieTerms | None = None,
) -> FloatArray | None:
    """A point fitted to its shots from located stops (intersection, trilateration, any mix) and its
    ties to located points (``terms``), or None.  A height nothing measures (directions without
    zenith angles) is held at the stops' mean, as the closed-form intersection does."""
    sights = _point_sights(log, shots, stations, meas)
    if sights.n_equations + (terms.n if terms is not None else 0) < 2:
        return None
    up = sights.height_m[:, None] * UP
    centre = sights.end_xyz.mean(axis=0) if sights.shots or terms is None else terms.centre

    def residuals(p: FloatArray) -> FloatArray:
        r = _weighted(_predict(sights.end_xyz, sights.end_yaw_rad, p + up), sights)
        return r if terms is None else np.concatenate([r, terms.residuals(p)])

    # Rings off the stops' mean height too: distances alone from stops at one height have no height
    # gradient at that height (LM would stay on it), and a mirror pair of fits about it.
    crossings = terms.starts if terms is not None else []
    p = _best_fit(residuals, crossings + _ring(centre, sights, (0.0, 0.25, -0.25)))
    if p is not None:
        return p
    # Only what does not depend on the held height: azimuths and horizontal distances (a zenith angle
    # or slope distance against a guessed height would place a point seen by one direction).
    z0 = float(centre[2])
    flat = replace(sights, z=np.where([True, False, True, False], np.nan, sights.z))

    def horizontal(xy: FloatArray) -> FloatArray:
        p = np.array([xy[0], xy[1], z0])
        r = _weighted(_predict(flat.end_xyz, flat.end_yaw_rad, p + up), flat)
        return r if terms is None else np.concatenate([r, terms.residuals(p)])

    xy = _best_fit(horizontal, [s[:2] for s in crossings + _ring(centre, sights)])
    return None if xy is None else np.array([xy[0], xy[1], z0])


def _place_stalled(
    log: CampaignLog,
    guess: InitialGuess,
    pending: list[StationRun],
    shots_by_station: dict[str, list[int]],
    meas: tuple,
) -> bool:
    """Place what the closed forms could not: every point its located stops fix, else the first
    pending stop its located points fix.  True if anything was placed."""
    placed = False
    by_target = _shots_by_target(log)
    tie_only = [p for p in log.points if p not in by_target] if log.ties else []
    for target in [*by_target, *tie_only]:
        if target not in guess.point_xyz:
            terms = _tie_terms(log, target, guess.point_xyz)
            p = place_point(log, by_target.get(target, []), guess.station_xyz_yaw, meas, terms)
            if p is not None:
                guess.point_xyz[target], placed = p, True
    if placed:
        return True
    for run in pending:
        located = place_station(log, shots_by_station[run.station], guess.point_xyz, meas, run.station)
        if located is not None:
            guess.station_xyz_yaw[run.station] = located
            return True
    return False


def _shots_by_target(log: CampaignLog) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, t in enumerate(log.shot_target):
        out.setdefault(t, []).append(i)
    return out


def _untied_stop(log: CampaignLog, station: str, shots: list[int], points: dict[str, FloatArray], meas: tuple) -> str:
    sights = _station_sights(log, shots, points, meas)
    targets = ", ".join(sorted({log.shot_target[i] for i in shots}))
    return (
        f"{log.source}: stop {station} is not tied to the control: it sees {sights.count([1])} located "
        f"point(s) by direction and {sights.count([0, 3])} by distance (targets: {targets}); it needs "
        "three located points by direction, or one complete shot and one more direction, or one direction and two "
        "distances, and a zenith angle or a slope distance for its height"
    )


def _unlocated_point(log: CampaignLog, point: str, stations: dict[str, tuple[FloatArray, float]], meas: tuple) -> str:
    sights = _point_sights(log, _shots_by_target(log).get(point, []), stations, meas)
    return (
        f"{log.source}: point {point} is not located: it is seen from {sights.count([1])} located stop(s) "
        f"by direction and {sights.count([0, 3])} by distance; it needs one complete shot, two crossing "
        "directions, or three distances"
    )


def _place_approximate(log: CampaignLog, guess: InitialGuess) -> bool:
    """Where the sequential procedure stalls, start every point it has not placed from the log's
    approximate coordinates (approximate.csv; GNU Gama's x, y, z on adjusted points): a stop that sees
    two located points by direction only cannot be resected (scale-cov-gon), nor a stop whose targets
    are all unknown (fixed-constrained).  An unknown z starts at the mean height of the located
    points.  True if anything was placed."""
    missing = [n for n in log.approximate_xyz_m if n not in guess.point_xyz]
    if not missing:
        return False
    heights = [float(p[2]) for p in guess.point_xyz.values()]
    z0 = float(np.mean(heights)) if heights else 0.0
    for name in missing:
        xyz = np.array(log.approximate_xyz_m[name], float)
        guess.point_xyz[name] = np.array([xyz[0], xyz[1], z0 if math.isnan(xyz[2]) else xyz[2]])
    return True


def _approximate_hint(log: CampaignLog) -> str:
    if log.approximate_xyz_m:
        return "; the log's approximate coordinates (approximate.csv) did not place it either"
    return "; approximate coordinates of its points (approximate.csv) would start it"


def _shot_distance(log: CampaignLog) -> Callable[[str, str], float | None]:
    """The horizontal distance between two points from the shots (a horizontal distance, or a range
    with its elevation, from a stop set up over one point to the other), for an azimuth tie's start."""
    found: dict[frozenset[str], float] = {}
    hdist = _HDIST.values(log)
    for i, station in enumerate(log.shot_station):
        mark = log.station_point.get(station)
        r, _, el = log.shots_rae[i]
        d = hdist[i] if kinds.is_measured(hdist[i]) else r * math.cos(el)
        if mark is not None and math.isfinite(d):
            found.setdefault(frozenset((mark, log.shot_target[i])), float(d))
    return lambda a, b: found.get(frozenset((a, b)))


def place_from_ties(log: CampaignLog, guess: InitialGuess) -> bool:
    """Place the points the ties reach from located ones (a levelling line from its benchmark, a
    vector's end, an observed coordinate, an azimuth with a distance), until none is left to place.
    A coordinate no tie fixes starts at the log's approximate coordinate, else at the point the tie
    started from (a height difference says nothing of x, y).  True if anything was placed."""
    if not log.ties:
        return False
    distance = _shot_distance(log)
    placed = False
    while True:
        partial: dict[str, tuple[FloatArray, set[int]]] = {}
        for tie in log.ties:
            found = locate_by_tie(tie, guess.point_xyz, distance)
            if found is None or found[0] in guess.point_xyz:
                continue
            name, xyz, axes = found
            start, fixed = partial.setdefault(name, (xyz.copy(), set()))
            for a in axes:
                if a not in fixed:
                    start[a] = xyz[a]
                    fixed.add(a)
        if not partial:
            return placed
        for name, (start, fixed) in partial.items():
            approximate = log.approximate_xyz_m.get(name)
            if approximate is not None:
                for a in set(range(3)) - fixed:
                    if math.isfinite(approximate[a]):
                        start[a] = approximate[a]
            guess.point_xyz[name] = start
        placed = True
