"""GNU Gama's rule for the approximate x, y of points a network file gives no coordinates for: the
positions its ``tol-abs`` screening measures absolute terms from (estimation/screening.py).

What gama-local 2.03 does (read from its source, lib/gnu_gama/local/median/; not copied), and so this:

* the points without x, y are taken in Gama's point order (numeric ids by value, before the others),
  pass after pass until a pass places none; a point is placed from *all* its horizontal observations
  to points already placed, at once: the per-coordinate median of every solution that a pair of them
  gives (two distances: the circles' intersection; a bearing and a distance: the half-line and the
  circle, a polar point when both start at the same point; two bearings: the half-lines'
  intersection).  Distances between the same two points count once (their median), bearings from
  the same standpoint once (their median);
* a pair with two solutions keeps the one the point's other observations prefer (a distance off by
  more than 1 m, by a factor 10 between the two); a pair that cuts at less than 0.15 rad gives none;
* a set's orientation is the median of (bearing - direction) over its directions to placed points,
  fixed the first time its standpoint and one target are placed; of two that differ by more than
  pi/2, the smaller shift in Gama's frame;
* angles at the new point (resections) are also pairs in Gama; they are not used here (none of the
  suite's networks needs them to place a point), nor Gama's traverse insertion: a point this cannot
  place keeps the initialiser's position.

The difference from the sequential initialiser matters where the observations of a point disagree:
alex-2015-05-17's point 49, placed by the initialiser from 33 alone (its observations to fixed 69
then the gross ones), is placed by Gama between 33 and 69, so that nearly all its observations are
gross and 49 is left out.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog

SMALL_ANGLE_RAD = 0.15  # Gama's limit for an intersection's angle (g2d_cogo: "< 10 gon")
SELECT_DISTANCE_M = 1.0  # a distance decides between two solutions only when off by more than this

# The horizontal-distance kind's values (read through its entry)
_HDIST = kinds.BY_NAME["hdistance"]


def gama_order(name: str) -> tuple[int, int, str]:
    """Gama's point order: positive integer ids by value first, then the others as strings."""
    return (0, int(name), "") if name.isdigit() and int(name) > 0 else (1, 0, name)


class _Observations:
    """The horizontal observations of a log, by point: bearings (station, target, azimuth) and
    horizontal distances (a slope distance with its elevation reduced as Gama does)."""

    def __init__(self, log: CampaignLog) -> None:
        self.log = log
        self.directions: dict[str, list[tuple[str, float]]] = defaultdict(list)  # station -> (target, az)
        self.distances: dict[frozenset, list[float]] = defaultdict(list)
        hdist = _HDIST.values(log)
        for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
            r, az, el = log.shots_rae[i]
            if kinds.is_measured(az):
                self.directions[s].append((t, float(az)))
            hd = hdist[i] if kinds.is_measured(hdist[i]) else r * math.cos(el)
            if kinds.is_measured(hd) and self.point(s) != t:
                self.distances[frozenset((self.point(s), t))].append(float(hd))

    def point(self, station: str) -> str:
        return self.log.station_point.get(station, station)


def _bearing(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _orientation(deviations: list[float], axes: tuple[float, int]) -> float:
    """Gama's orientation shift from the yaw deviations: in Gama's frame (x axis at ``axes[0]`` from
    east, ``axes[1]`` = +1 for a counter-clockwise x, y, -1 for a clockwise one) the median of the
    shifts wrapped to (-pi, pi], the smaller of two that differ by more than pi/2; as a yaw."""
    phi, hand = axes
    d = sorted(math.remainder(hand * (v - phi), 2 * math.pi) for v in deviations)
    n = len(d)
    shift = d[0] if n < 3 and abs(d[n // 2] - d[(n - 1) // 2]) > math.pi / 2 else (d[n // 2] + d[(n - 1) // 2]) / 2
    return phi + hand * shift


def orient(obs: _Observations, xy: dict[str, np.ndarray], yaw: dict[str, float], axes: tuple[float, int]) -> None:
    """Orient every set not yet oriented whose standpoint and a target are placed (then fixed)."""
    for station, shots in obs.directions.items():
        a = obs.point(station)
        if station in yaw or a not in xy:
            continue
        deviations = [_bearing(xy[a], xy[t]) - az for t, az in shots if t in xy and t != a]
        if deviations:
            yaw[station] = _orientation(deviations, axes)


def _circle_circle(k1: np.ndarray, r1: float, k2: np.ndarray, r2: float) -> list[np.ndarray]:
    d = k2 - k1
    s12 = float(np.hypot(*d))
    if s12 == 0:
        return []
    s1, s2 = r1 / s12, r2 / s12
    f = ((s1 + s2) * (s1 - s2) + 1) / 2
    g = (s1 + f) * (s1 - f)
    if g < 0 or math.sqrt(g) < SMALL_ANGLE_RAD * s1 * s2:
        return []
    perp = np.array([-d[1], d[0]])
    return [k1 + d * f + perp * math.sqrt(g), k1 + d * f - perp * math.sqrt(g)]


def _ray_circle(a: np.ndarray, theta: float, k: np.ndarray, r: float) -> list[np.ndarray]:
    u = np.array([math.cos(theta), math.sin(theta)])
    xp = float(u @ (a - k))
    yp2 = float((a - k) @ (a - k)) - xp**2
    if r <= 0 or yp2 > r**2:
        return []
    x1 = math.sqrt(max(r**2 - yp2, 0.0))
    if x1 <= xp or x1 < SMALL_ANGLE_RAD * r:
        return []
    out = [a + (x1 - xp) * u]
    if -x1 > xp + 1e-6:
        out.append(a + (-x1 - xp) * u)
    return out


def _ray_ray(a1: np.ndarray, t1: float, a2: np.ndarray, t2: float) -> list[np.ndarray]:
    u1, u2 = np.array([math.cos(t1), math.sin(t1)]), np.array([math.cos(t2), math.sin(t2)])
    det = u1[0] * u2[1] - u1[1] * u2[0]
    if abs(det) < SMALL_ANGLE_RAD:
        return []
    d = a2 - a1
    s1 = (d[0] * u2[1] - d[1] * u2[0]) / det
    s2 = (d[0] * u1[1] - d[1] * u1[0]) / det
    return [a1 + s1 * u1] if s1 > 0 and s2 > 0 else []


def _select(solutions: list[np.ndarray], distances: list[tuple[np.ndarray, float]]) -> list[np.ndarray]:
    """Of two solutions, the one a distance of the point prefers by a factor 10 (none: neither)."""
    if len(solutions) < 2:
        return solutions
    for k, r in distances:
        d1, d2 = (abs(r - float(np.hypot(*(s - k)))) for s in solutions)
        if d1 < SELECT_DISTANCE_M and d2 < SELECT_DISTANCE_M:
            continue
        if d1 > 10 * d2:
            return [solutions[1]]
        if d1 < 0.1 * d2:
            return [solutions[0]]
    return []


def place(obs: _Observations, p: str, xy: dict[str, np.ndarray], yaw: dict[str, float]) -> np.ndarray | None:
    """Gama's approximate x, y of ``p`` from its observations to placed points, or None."""
    distances = [
        (xy[k], float(np.median(v))) for pair, v in obs.distances.items() if p in pair for k in pair - {p} if k in xy
    ]
    by_standpoint: dict[str, list[float]] = defaultdict(list)
    for station, shots in obs.directions.items():
        a = obs.point(station)
        if station in yaw and a in xy and a != p:
            by_standpoint[a] += [yaw[station] + az for t, az in shots if t == p]
    bearings = [(xy[a], float(np.median(v))) for a, v in by_standpoint.items() if v]
    items = [("d", d) for d in distances] + [("b", b) for b in bearings]
    candidates: list[np.ndarray] = []
    for i, (kind1, o1) in enumerate(items):
        for kind2, o2 in items[i + 1 :]:
            if kind1 == kind2 == "d":
                found = _circle_circle(o1[0], o1[1], o2[0], o2[1])
            elif kind1 == kind2 == "b":
                found = _ray_ray(o1[0], o1[1], o2[0], o2[1])
            else:
                (a, theta), (k, r) = (o1, o2) if kind1 == "b" else (o2, o1)
                found = _ray_circle(a, theta, k, r)
            candidates += _select(found, distances)
    return np.median(np.array(candidates), axis=0) if candidates else None


def approximate_xy(
    log: CampaignLog, known_xy: dict[str, np.ndarray], axes: tuple[float, int] = (0.0, 1)
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Gama's approximate x, y (ENU) of the log's points and the orientation (yaw) of its sets:
    ``known_xy`` as given, the others placed by Gama's rule (module docstring) where it can.
    ``axes``: Gama's x axis (angle from east) and handedness, see :func:`_orientation`."""
    obs = _Observations(log)
    xy = {name: np.asarray(v, float)[:2] for name, v in known_xy.items()}
    yaw: dict[str, float] = {}
    points = set(log.shot_target) | {obs.point(s) for s in log.shot_station}
    todo = sorted((p for p in points if p not in xy), key=gama_order)
    placed = True
    while placed and todo:
        placed = False
        for p in list(todo):
            orient(obs, xy, yaw, axes)
            found = place(obs, p, xy, yaw)
            if found is not None:
                xy[p], placed = found, True
                todo.remove(p)
    orient(obs, xy, yaw, axes)
    return xy, yaw
