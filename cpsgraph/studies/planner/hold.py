"""A dance with backsights: each child holds its stop while the parent moves ``hold`` times.

In the planned dance (``dance.py``) every child point is shot from two parent stops: its two azimuths
fix its two horizontal coordinates, so nothing checks them.  In the limit of azimuths much more precise
than ranges (``q = (sigma_az rho / sigma_r)^2`` -> 0; 5" and 3 mm give ``q = (rho / 124 m)^2``) the
azimuths' redundancy numbers sum to ``D - rank(A_az)``, the degrees of freedom of the directions alone
(a triangulation network whose scale the ranges give): ``sum over points (m_p - 2) - 3 (N - 1) + 1``
for N parent stops (x, y, heading each) and points p (child stops, landmarks) shot from m_p stops.  A
point shot from two stops adds nothing; so every azimuth of a point needs ``m_p >= 3`` - a child that
stays put while the parent moves on is a backsight target of the later stops.  The dance here makes
that: a child moving at cycle k stands where stops k .. k + hold all see it in range, and is shot from
each (``hold + 1`` stops).  What it does to the redundancy numbers, the MDB effect and the duration is
measured by the product's quality control on the replay (``reliability.py``), as for every addition.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from cpsgraph.geometry import FloatArray
from cpsgraph.sim.error_sources import measurable
from cpsgraph.sim.scenario import PARENT
from cpsgraph.studies.planner.config import PlanConfig
from cpsgraph.studies.planner.dance import children_move
from cpsgraph.studies.planner.site import Site

HOLDS = (2, 3)  # parent moves a child holds still: its point is shot from 3 or 4 stops
MIN_SEPARATION_M = 4.0  # a held child keeps two footprints' distance from the other children and the stops
NEAREST = 600  # cells per child among which two children moving together are paired (all, on the scenes' grids)


def stop_sight(site: Site, stops_xy: FloatArray, cells_xy: FloatArray, config: PlanConfig) -> np.ndarray:
    """(S, M): parent stop s sees a child's prism on cell m in the total station's range."""
    stops_xyz = site.lift(stops_xy, config.robots.parent_instrument_height_m)
    prisms = site.lift(cells_xy, config.robots.prism_height_m)
    seen = np.zeros((len(stops_xyz), len(prisms)), bool)
    for s, a in enumerate(stops_xyz):
        ok = measurable(np.linalg.norm(prisms - a, axis=1), config.instruments.total_station, config.errors)
        ok[ok] = site.raycaster.line_of_sight_many(np.broadcast_to(a, prisms[ok].shape), prisms[ok])
        seen[s] = ok
    return seen


def held_experiment(
    experiment: dict[str, Any],
    site: Site,
    cells_xy: FloatArray,
    config: PlanConfig,
    hold: int,
    stagger: bool = True,
    at_scans: bool = False,
) -> dict[str, Any] | None:
    """The planned experiment danced with children holding still ``hold`` parent moves (None: at some cycle no
    child stop is in sight of both ends of the parent's move); ``stagger``: the children take turns (one moves
    while the other is a backsight), otherwise they move together (paper §5: the parent moves, stops and measures
    repeatedly while the children stay - fewer children's steps); ``at_scans`` (together only): up to ``hold``
    moves, ending where possible at a scan station, so that their next move is made while the parent scans."""
    out = copy.deepcopy(experiment)
    scenario = out["scenario"]
    stops_xy = np.asarray(scenario["route"]["stops_xy_m"], float)
    names = [c["name"] for c in scenario["formation"]["children"]]
    arrivals = scenario["dance"][3::4]  # planned_dance: move, shoot, move parent, arrive (shoot all, maybe scan)
    scan_stops = {0} | {k + 1 for k, arrive in enumerate(arrivals) if arrive.get("scan")}
    seen = stop_sight(site, stops_xy, cells_xy, config)
    schedule = hold_schedule(
        stops_xy, seen, cells_xy, len(names), hold, config, stagger, scan_stops if at_scans else None
    )
    if schedule is None:
        return None
    points, movers = schedule
    for child, own in zip(scenario["formation"]["children"], points, strict=True):
        child["stops_xy_m"] = [[round(float(x), 3), round(float(y), 3)] for x, y in own]
    overlap = config.robots.children_move_while_scanning
    dance: list[dict[str, Any]] = []
    for k, arrive in enumerate(arrivals):
        moving = [names[j] for j in movers[k]]
        scanned = k == 0 or bool(arrivals[k - 1].get("scan"))  # the stop the parent stands on was scanned
        dance += [children_move(moving, overlap and scanned), {"shoot": list(moving)}] if moving else []
        dance += [{"move": [PARENT]}, dict(arrive)]
    scenario["dance"] = dance
    held = f"holding still {'up to ' if at_scans else ''}{hold} parent moves" + ("" if stagger else ", together")
    held += ", moving on at scan stations" if at_scans else ""
    out["description"] = out["description"].replace("moving every cycle", held)
    return out


def hold_schedule(
    stops_xy: FloatArray,
    seen: np.ndarray,
    cells_xy: FloatArray,
    n_children: int,
    hold: int,
    config: PlanConfig,
    stagger: bool = True,
    scan_stops: set[int] | None = None,
) -> tuple[list[list[FloatArray]], list[list[int]]] | None:
    """Each child's points and the children moving at each cycle.  A child moving at cycle k takes the span of
    stops k .. e with e the farthest of k + hold (the second child's first span one longer, so the children
    take turns; not with ``stagger`` False), or the campaign's end when one more move would leave a point of two
    stops only; a shorter span where no cell sees it (one move, an unchecked point, only where no cell sees three
    stops).  Its cell is the one seen from the whole span whose shortest shot is longest (an azimuth's share of a
    check grows with ``q``, i.e. the range squared), no farther than ``child_max_offset_m + max_leg_m`` from any of
    the span's stops.  With ``scan_stops`` the spans of two moves or more ending at a scan station (or the
    campaign's end) are tried first, longest first: the children's next move then starts with that station's scan
    (``duration.py``)."""
    n_cycles = len(stops_xy) - 1
    reach = config.objective.child_max_offset_m + config.objective.max_leg_m
    ends = [0] * n_children
    where: list[FloatArray | None] = [None] * n_children
    points: list[list[FloatArray]] = [[] for _ in range(n_children)]
    movers: list[list[int]] = [[] for _ in range(n_cycles)]
    for k in range(n_cycles):
        for j in range(n_children):
            if k < ends[j]:
                continue
            want = min(k + hold + (1 if stagger and k == 0 and j % 2 else 0), n_cycles)
            if n_cycles - want == 1:  # one more move would leave the last point shot from two stops
                want = n_cycles
            spans = [want, *range(min(want, k + hold), k, -1)]
            if scan_stops is not None:  # stable: spans of 2 or more moves ending at a scan station first, longest first
                spans.sort(key=lambda e: (e not in scan_stops and e != n_cycles) or e - k < 2)
            others = [w for i, w in enumerate(where) if i != j and w is not None and ends[i] > k]
            # Children moving together (not staggered) are there to save steps, not to be backsights: the cell
            # nearest where the child stands (at the objective's shortest child range or more), not the farthest.
            near = None if stagger else (stops_xy[k] if where[j] is None else where[j])
            if not stagger and n_children == 2:  # both at once: the step lasts as long as the longer move
                pair = _together(
                    stops_xy,
                    seen,
                    cells_xy,
                    spans,
                    k,
                    [stops_xy[k] if w is None else w for w in where],
                    reach,
                    config.objective.min_child_range_m,
                )
                if pair is None:
                    return None
                e, picks = pair
                for i, pick in enumerate(picks):
                    where[i], ends[i] = cells_xy[pick], e
                    points[i].append(cells_xy[pick])
                    movers[k].append(i)
                break
            pick = None
            for e in dict.fromkeys(spans):
                span = (stops_xy[k : e + 1], seen[k : e + 1])
                pick = _best_cell(*span, cells_xy, others, reach, near, config.objective.min_child_range_m)
                if pick is not None:
                    break
            if pick is None:
                return None
            where[j], ends[j] = cells_xy[pick], e
            points[j].append(cells_xy[pick])
            movers[k].append(j)
    return points, movers


def _together(
    stops_xy: FloatArray,
    seen: np.ndarray,
    cells_xy: FloatArray,
    spans: list[int],
    k: int,
    from_xy: list[FloatArray],
    reach_m: float,
    min_range_m: float,
) -> tuple[int, tuple[int, int]] | None:
    """Two children moving together at cycle k: the first span (of ``spans``, in order) some cell pair sees, and
    the pair whose longer move is shortest (then the shorter), cells at ``min_range_m`` or more from the span's
    stops where any are, apart by two footprints (``MIN_SEPARATION_M``)."""
    for e in dict.fromkeys(spans):
        d = np.linalg.norm(cells_xy[None, :, :] - stops_xy[k : e + 1, None, :], axis=2)  # (span, M)
        ok = seen[k : e + 1].all(axis=0) & (d.max(axis=0) <= reach_m) & (d.min(axis=0) >= MIN_SEPARATION_M)
        ranged = ok & (d.min(axis=0) >= min_range_m)
        pool = np.flatnonzero(ranged if ranged.any() else ok)
        if len(pool) < 2:
            continue
        moves = [np.linalg.norm(cells_xy[pool] - w, axis=1) for w in from_xy]
        # each child's NEAREST nearest cells (the whole pool where it is smaller) and its moves to them
        order = [np.argsort(m)[:NEAREST] for m in moves]
        near = [pool[o] for o in order]
        m0, m1 = (m[o] for m, o in zip(moves, order, strict=True))
        apart = np.linalg.norm(cells_xy[near[0]][:, None, :] - cells_xy[near[1]][None, :, :], axis=2)
        longer = np.where(apart >= MIN_SEPARATION_M, np.maximum(m0[:, None], m1[None, :]), np.inf)
        if not np.isfinite(longer).any():
            continue
        score = longer + 1e-6 * (m0[:, None] + m1[None, :])
        a, b = np.unravel_index(int(np.argmin(score)), score.shape)
        return e, (int(near[0][a]), int(near[1][b]))
    return None


def _best_cell(
    span_xy: FloatArray,
    span_seen: np.ndarray,
    cells_xy: FloatArray,
    others: list[FloatArray],
    reach_m: float,
    near: FloatArray | None = None,
    min_range_m: float = 0.0,
) -> int | None:
    """The cell every stop of the span sees: the one whose shortest shot is longest, or with ``near`` the one
    nearest it among those at ``min_range_m`` or more from every stop of the span (any, where none is)."""
    d = np.linalg.norm(cells_xy[None, :, :] - span_xy[:, None, :], axis=2)  # (span, M)
    ok = span_seen.all(axis=0) & (d.max(axis=0) <= reach_m) & (d.min(axis=0) >= MIN_SEPARATION_M)
    for w in others:
        ok &= np.linalg.norm(cells_xy - w, axis=1) >= MIN_SEPARATION_M
    if not ok.any():
        return None
    if near is None:
        return int(np.argmax(np.where(ok, d.min(axis=0), -np.inf)))
    ranged = ok & (d.min(axis=0) >= min_range_m)
    pool = ranged if ranged.any() else ok
    return int(np.argmin(np.where(pool, np.linalg.norm(cells_xy - near, axis=1), np.inf)))
