"""The children's stops at every CPS cycle: in sight, in range, minimising the predicted covariance growth.

For cycle k (parent at stop k, then at k + 1) a child may stop on any candidate cell whose prism
both stops see (line of sight on the mesh) within the total station's range, no farther than
``child_max_move_m`` from the child's last stop and at least two footprints from the other
children.  The children start spread evenly around the move (the candidate nearest to 12 m at
evenly spaced bearings) and are then improved one at a time (coordinate descent, two rounds):
each takes the candidate with the lowest cycle score (``objective.py``), slightly penalised for
a longer move.  The chosen stops fix stop k + 1's covariance, which starts the next cycle.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cpsgraph.errors import ConfigError
from cpsgraph.geometry import FloatArray
from cpsgraph.sim.error_sources import measurable
from cpsgraph.sim.scenario import ErrorSourcesConfig, InstrumentsConfig
from cpsgraph.studies.planner.config import ObjectiveConfig, RobotsConfig
from cpsgraph.studies.planner.objective import cycle_maps, cycle_score
from cpsgraph.studies.planner.systematics import carried_sources, carry, with_shifts

logger = logging.getLogger(__name__)

INITIAL_RADIUS_M = 12.0  # beyond the short-range error zone (10 m) of the experiments' error sources
DESCENT_ROUNDS = 2
CORNER_SLACK_M = 10.0  # when no stop is within the move limit, accept this much beyond the nearest one

GroundZ = Callable[[FloatArray], FloatArray]  # (N, 2) -> (N,)
Visible = Callable[[FloatArray, FloatArray], np.ndarray]  # (N, 3), (N, 3) -> (N,) bool


@dataclass
class FormationPlan:
    children_xy: list[FloatArray]  # per cycle: (n_children, 2)
    stop_covariances: list[FloatArray]  # per parent stop: 4x4 (x, y, z, theta), predicted


def plan_children(
    stops_xy: FloatArray,
    candidates_xy: FloatArray | None,
    ground_z: GroundZ,
    visible: Visible | None,
    robots: RobotsConfig,
    instruments: InstrumentsConfig,
    errors: ErrorSourcesConfig,
    objective: ObjectiveConfig,
) -> FormationPlan:
    """Child stops for each parent move ``stops_xy[k] -> stops_xy[k + 1]``: the better of two searches.

    * per cycle (coordinate descent over the cycle's candidate stops, ``_choose``), and
    * one formation for the whole route (Trawny & Barfoot's question): children at ``forward`` and
      evenly spread ``+-lateral`` in the frame of each move's end, snapped to the nearest candidate
      stop, searched on a grid and refined, scored by the exact final covariance.

    ``candidates_xy`` None: open ground (no scene) - polar candidates around each move, formations unsnapped.
    """
    return candidate_formations(
        stops_xy, candidates_xy, ground_z, visible, robots, instruments, errors, objective, n_constant=1
    )[0]


def candidate_formations(
    stops_xy: FloatArray,
    candidates_xy: FloatArray | None,
    ground_z: GroundZ,
    visible: Visible | None,
    robots: RobotsConfig,
    instruments: InstrumentsConfig,
    errors: ErrorSourcesConfig,
    objective: ObjectiveConfig,
    n_constant: int = 1,
) -> list[FormationPlan]:
    """The per-cycle plan and the ``n_constant`` best constant formations (distinct lateral offsets),
    best first by the white-noise final score (:func:`final_score`)."""
    stops_xy = np.asarray(stops_xy, float)
    stops_xyz = np.column_stack([stops_xy, ground_z(stops_xy) + robots.parent_instrument_height_m])
    cycles = [
        _cycle_candidates(
            k, stops_xy, stops_xyz, candidates_xy, ground_z, visible, robots, instruments, objective, errors
        )
        for k in range(len(stops_xy) - 1)
    ]
    plans = [_per_cycle(stops_xy, stops_xyz, cycles, robots, instruments, errors, objective)]
    route = _Route(stops_xy, stops_xyz, cycles, candidates_xy is None, ground_z, robots, instruments, errors)
    plans += _constant(route, objective, n_constant)
    return sorted(plans, key=lambda p: final_score(p, stops_xy, objective))


def move_factor(plan: FormationPlan, stops_xy: FloatArray, objective: ObjectiveConfig) -> float:
    """1 + the child-move weight x the mean (over cycles) of the longest child move of a cycle."""
    previous = np.vstack([np.repeat(stops_xy[:1], len(plan.children_xy[0]), axis=0)] + plan.children_xy[:-1])
    moves = (
        np.linalg.norm(np.vstack(plan.children_xy) - previous, axis=1).reshape(len(plan.children_xy), -1).max(axis=1)
    )
    return float(1.0 + objective.child_move_weight_per_m * moves.mean())


def final_score(plan: FormationPlan, stops_xy: FloatArray, objective: ObjectiveConfig) -> float:
    C = plan.stop_covariances[-1]
    return float((C[0, 0] + C[1, 1]) * move_factor(plan, stops_xy, objective))


def _cycle_candidates(
    k: int,
    stops_xy: FloatArray,
    stops_xyz: FloatArray,
    candidates_xy: FloatArray | None,
    ground_z: GroundZ,
    visible: Visible | None,
    robots: RobotsConfig,
    instruments: InstrumentsConfig,
    objective: ObjectiveConfig,
    errors: ErrorSourcesConfig,
) -> tuple[FloatArray, FloatArray]:
    """The child stops (M, 2) / prisms (M, 3) both ends of move k see in range."""
    a, b = stops_xyz[k], stops_xyz[k + 1]
    mid = 0.5 * (stops_xy[k] + stops_xy[k + 1])
    reach = objective.child_max_offset_m + 0.5 * float(np.linalg.norm(stops_xy[k + 1] - stops_xy[k]))
    if candidates_xy is None:
        radii = np.geomspace(4.0, reach, 24)
        bearings = np.linspace(0.0, 2 * np.pi, 36, endpoint=False)
        xy = mid + np.stack(
            [np.outer(radii, np.cos(bearings)).ravel(), np.outer(radii, np.sin(bearings)).ravel()], axis=1
        )
    else:
        xy = candidates_xy[np.linalg.norm(candidates_xy - mid, axis=1) <= reach]
    xyz = np.column_stack([xy, ground_z(xy) + robots.prism_height_m])
    ts = instruments.total_station
    ok = measurable(np.linalg.norm(xyz - a, axis=1), ts, errors) & measurable(
        np.linalg.norm(xyz - b, axis=1), ts, errors
    )
    xy, xyz = xy[ok], xyz[ok]
    if visible is not None and len(xy):
        ok = visible(np.broadcast_to(a, xyz.shape), xyz) & visible(np.broadcast_to(b, xyz.shape), xyz)
        xy, xyz = xy[ok], xyz[ok]
    if len(xy) < robots.n_children:
        raise ConfigError(
            f"plan: fewer than {robots.n_children} child stops on the parent's move {k} "
            f"({stops_xy[k][0]:.1f}, {stops_xy[k][1]:.1f}) -> ({stops_xy[k + 1][0]:.1f}, {stops_xy[k + 1][1]:.1f}) m "
            "are in sight of both stops and in range (lower objective.max_leg_m)"
        )
    return xy, xyz


def _per_cycle(
    stops_xy: FloatArray,
    stops_xyz: FloatArray,
    cycles: list[tuple[FloatArray, FloatArray]],
    robots: RobotsConfig,
    instruments: InstrumentsConfig,
    errors: ErrorSourcesConfig,
    objective: ObjectiveConfig,
) -> FormationPlan:
    previous = np.repeat(stops_xy[:1], robots.n_children, axis=0)
    Sigma = np.zeros((4, 4))
    covariances = [Sigma]
    children: list[FloatArray] = []
    # With select_by: consider, the systematic errors' shifts are carried and scored too (systematics.py).
    by_consider = objective.select_by == "consider" and errors.any_enabled()
    shifts = {s: np.zeros(4) for s in carried_sources(errors, robots.n_children)} if by_consider else {}
    for k, (xy, xyz) in enumerate(cycles):
        a, b = stops_xyz[k], stops_xyz[k + 1]
        chosen = _choose(
            k,
            xy,
            xyz,
            previous,
            stops_xy,
            a,
            b,
            (Sigma, shifts),
            stops_xy[-1] - stops_xy[k + 1],
            robots,
            instruments,
            errors,
            objective,
        )
        children.append(xy[chosen])
        previous = xy[chosen]
        maps = cycle_maps(Sigma, a, b, [xyz[c] for c in chosen], instruments, errors)
        shifts = {s: g[0] for s, g in carry(shifts, maps, a, b, [xyz[c] for c in chosen], errors).items()}
        Sigma = maps[0][0]
        covariances.append(Sigma)
    return FormationPlan(children, covariances)


FORWARD_GRID_M = (-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0)
LATERAL_GRID_M = (
    4.0,
    5.0,
    6.0,
    8.0,
    10.0,
    12.0,
    15.0,
    20.0,
    25.0,
    30.0,
    40.0,
    50.0,
    60.0,
    80.0,
    100.0,
    120.0,
    150.0,
    200.0,
    250.0,
    300.0,
    390.0,
)


@dataclass(frozen=True)
class _Route:
    """What every constant formation is scored and replayed on: the stops, each cycle's candidates, the
    ground and the robots and instruments (one object instead of the same eight arguments twice)."""

    stops_xy: FloatArray
    stops_xyz: FloatArray
    cycles: list[tuple[FloatArray, FloatArray]]
    open_ground: bool
    ground_z: GroundZ
    robots: RobotsConfig
    instruments: InstrumentsConfig
    errors: ErrorSourcesConfig


def _constant(route: _Route, objective: ObjectiveConfig, n_best: int = 1) -> list[FormationPlan]:
    """The refined best constant formation, then the next ``n_best - 1`` grid formations of other laterals."""
    f, lat = np.meshgrid(FORWARD_GRID_M, LATERAL_GRID_M, indexing="ij")
    grid = np.column_stack([f.ravel(), lat.ravel()])

    def score(offsets: np.ndarray) -> np.ndarray:
        return _score_constant(offsets, route, objective.child_max_move_m)

    best = score(grid)
    f0, l0 = grid[int(np.argmin(best))]
    fine = np.array([(f0 + df, l0 * s) for df in (-2.5, -1.0, 0.0, 1.0, 2.5) for s in (0.85, 0.92, 1.0, 1.08, 1.17)])
    fine_scores = score(fine)
    if not np.isfinite(fine_scores.min()):
        return []
    chosen = [fine[int(np.argmin(fine_scores))]]
    for i in np.argsort(best):  # the runners-up: the best formation of each other lateral offset
        if len(chosen) >= n_best or not np.isfinite(best[i]):
            break
        if all(abs(grid[i][1] - c[1]) > 0.2 * c[1] for c in chosen):
            chosen.append(grid[i])
    return [_constant_plan(p, route) for p in chosen]


def _constant_plan(params: FloatArray, route: _Route) -> FormationPlan:
    stops_xy, stops_xyz, cycles, open_ground = route.stops_xy, route.stops_xyz, route.cycles, route.open_ground
    ground_z, robots, instruments, errors = route.ground_z, route.robots, route.instruments, route.errors
    f0, l0 = params
    points = _formation_points(np.array([[f0, l0]]), stops_xy, robots.n_children)[:, 0]  # (cycles, n, 2)
    Sigma, covariances, children = np.zeros((4, 4)), [np.zeros((4, 4))], []
    for k, (xy, _) in enumerate(cycles):
        idx = [_snap(xy, p) for p in points[k]] if not open_ground else None
        c_xy = points[k] if open_ground else xy[idx]
        c_xyz = np.column_stack([c_xy, ground_z(c_xy) + robots.prism_height_m])
        children.append(c_xy)
        Sigma = cycle_maps(Sigma, stops_xyz[k], stops_xyz[k + 1], list(c_xyz), instruments, errors)[0][0]
        covariances.append(Sigma)
    logger.info("constant formation: forward %.1f m, lateral %.1f m", f0, l0)
    return FormationPlan(children, covariances)


def _formation_points(params: FloatArray, stops_xy: FloatArray, n: int) -> FloatArray:
    """(cycles, N formations, n children, 2): children at (forward, +-lateral) in the frame of each move's end."""
    d = np.diff(stops_xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    c, s = np.cos(heading)[:, None, None], np.sin(heading)[:, None, None]
    forward = params[None, :, 0, None]
    left = params[None, :, 1, None] * np.linspace(1.0, -1.0, n)[None, None, :]
    end = stops_xy[1:, None, None, :]
    return np.stack([end[..., 0] + c * forward - s * left, end[..., 1] + s * forward + c * left], axis=-1)


def _snap(xy: FloatArray, p: FloatArray) -> int:
    return int(np.argmin(np.linalg.norm(xy - p, axis=1)))


def _score_constant(params: FloatArray, route: _Route, max_move_m: float = np.inf) -> FloatArray:
    """Final sigma_x^2 + sigma_y^2 of every formation (inf where one is out of range or moves a child
    farther than ``max_move_m`` in a cycle after the first), batched."""
    stops_xy, stops_xyz, cycles, open_ground = route.stops_xy, route.stops_xyz, route.cycles, route.open_ground
    ground_z, robots, instruments, errors = route.ground_z, route.robots, route.instruments, route.errors
    points = _formation_points(params, stops_xy, robots.n_children)
    N = len(params)
    Sigma = np.zeros((N, 4, 4))
    feasible = np.ones(N, bool)
    ts = instruments.total_station
    previous = None
    for k, (xy, _) in enumerate(cycles):
        p = points[k]  # (N, n, 2)
        if not open_ground:
            p = xy[np.argmin(np.linalg.norm(p[:, :, None, :] - xy[None, None, :, :], axis=3), axis=2)]
        z = ground_z(p.reshape(-1, 2)).reshape(N, -1) + robots.prism_height_m
        pxyz = np.concatenate([p, z[..., None]], axis=2)
        for stop in (stops_xyz[k], stops_xyz[k + 1]):
            feasible &= measurable(np.linalg.norm(pxyz - stop, axis=2), ts, errors).all(axis=1)
        gap = np.linalg.norm(pxyz[:, :, None, :2] - pxyz[:, None, :, :2], axis=3) + 1e9 * np.eye(robots.n_children)
        feasible &= gap.min(axis=(1, 2)) >= 4.0 * robots.footprint_radius_m
        if k > 0:
            feasible &= (np.linalg.norm(p - previous, axis=2) <= max_move_m).all(axis=1)
        previous = p
        # Stand-ins for the infeasible (masked at the end): 10, 20, ... m beside the stop, so no stand-in sits on the
        # stop itself (a middle child of an odd formation did: a zero range, NaN Jacobians, RuntimeWarnings).
        pxyz[~feasible] = stops_xyz[k + 1] + np.array([0.0, 10.0, 0.0]) * np.arange(1, robots.n_children + 1)[:, None]
        Sigma = cycle_maps(
            Sigma, stops_xyz[k], stops_xyz[k + 1], [pxyz[:, j] for j in range(robots.n_children)], instruments, errors
        )[0]
    return np.where(feasible, Sigma[:, 0, 0] + Sigma[:, 1, 1], np.inf)


def _consider_growth(
    state: tuple[FloatArray, dict[str, FloatArray]],
    a: FloatArray,
    b: FloatArray,
    children_xyz: list[FloatArray],
    instruments: InstrumentsConfig,
    errors: ErrorSourcesConfig,
) -> FloatArray:
    """(N, 4, 4) stop k + 1's covariance from ``state`` (stop k's covariance and carried systematic shifts)
    plus the outer products of the carried shifts (none carried: the white covariance)."""
    Sigma, shifts = state
    maps = cycle_maps(Sigma, a, b, children_xyz, instruments, errors)
    return with_shifts(maps[0], carry(shifts, maps, a, b, children_xyz, errors)) if shifts else maps[0]


def _choose(
    k: int,
    cand_xy: FloatArray,
    cand_xyz: FloatArray,
    previous: FloatArray,
    stops_xy: FloatArray,
    a: FloatArray,
    b: FloatArray,
    state: tuple[FloatArray, dict[str, FloatArray]],
    lever_xy: FloatArray,
    robots: RobotsConfig,
    instruments: InstrumentsConfig,
    errors: ErrorSourcesConfig,
    objective: ObjectiveConfig,
) -> list[int]:
    n = robots.n_children
    near = np.arange(len(cand_xy))
    move = np.linalg.norm(cand_xy[None, :, :] - previous[:, None, :], axis=2)  # (n, M)
    # Within the move limit; where nothing is (round a corner), the nearest stops that are in sight.
    limit = [max(objective.child_max_move_m, float(move[j].min()) + CORNER_SLACK_M) for j in range(n)]
    allowed = [near[move[j] <= limit[j]] for j in range(n)]
    heading = np.arctan2(*(stops_xy[k + 1] - stops_xy[k])[::-1])
    mid = 0.5 * (stops_xy[k] + stops_xy[k + 1])
    chosen: list[int] = []
    for j in range(n):  # spread evenly around the move to start
        bearing = heading + np.pi / 2 + 2 * np.pi * j / n
        target = mid + INITIAL_RADIUS_M * np.array([np.cos(bearing), np.sin(bearing)])
        options = [c for c in allowed[j] if c not in chosen] or list(allowed[j])
        chosen.append(int(min(options, key=lambda c: np.linalg.norm(cand_xy[c] - target))))
    min_gap = 4.0 * robots.footprint_radius_m
    for _ in range(DESCENT_ROUNDS):
        for j in range(n):
            options = allowed[j]
            others = [chosen[i] for i in range(n) if i != j]
            if others:
                gap = np.min(np.linalg.norm(cand_xy[options][:, None, :] - cand_xy[others][None, :, :], axis=2), axis=1)
                options = options[gap >= min_gap]
            if len(options) == 0:
                continue
            trial = [cand_xyz[c] for c in chosen]
            trial[j] = cand_xyz[options]
            scores = cycle_score(
                _consider_growth(state, a, b, trial, instruments, errors), lever_xy, objective.heading_weight
            )
            moved = np.linalg.norm(cand_xy[options] - previous[j], axis=1)
            chosen[j] = int(options[np.argmin(scores * (1.0 + objective.child_move_weight_per_m * moved))])
    return chosen
