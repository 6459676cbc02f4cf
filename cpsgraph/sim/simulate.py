"""Scenario -> ground truth + campaign log (the CPS dance of paper Fig. 1, seeded noise)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from cpsgraph.campaign.log import CampaignLog, ControlEntry
from cpsgraph.campaign.settings import LogSettings
from cpsgraph.errors import SimulationError
from cpsgraph.geometry import (
    FloatArray,
    level_from_world,
    predict_shot,
    rot_z,
    shot_from_offset,
    world_from_level,
    wrap_angle,
    yaw_of,
)
from cpsgraph.sim.budget import crew_budget
from cpsgraph.sim.error_sources import (
    ApparentTarget,
    CampaignErrors,
    Prism360Config,
    PrismConfig,
    apparent_target,
    apparent_target_360,
    install_landmark_prisms,
    measurable,
    prism_axis_world,
    random_budget_variances,
)
from cpsgraph.sim.scenario import PARENT, DanceStep, ScenarioConfig

logger = logging.getLogger(__name__)

LineOfSight = Callable[[FloatArray, FloatArray], bool]


@dataclass
class SimulatedCampaign:
    scenario: ScenarioConfig
    log: CampaignLog
    T_world_station: dict[str, gtsam.Pose3]  # true body pose of every parent stop
    p_world_point: dict[str, FloatArray]  # true prism position of every child stop
    parent_stops: list[str]  # in order
    scan_stations: list[str]  # stops where the parent scans
    cps_step: dict[str, int] = field(default_factory=dict)  # name -> index of the dance step it appeared in
    diagnostics: dict = field(default_factory=dict)  # e.g. landmarks seen once (reported, left out)
    systematic_errors: CampaignErrors | None = None  # the campaign's drawn systematic errors (calibration truth)

    def truth_geometry(self) -> tuple[dict[str, FloatArray], dict[str, float]]:
        """True positions of every stop and point, and yaws of the stops (for the analytic recursion)."""
        positions = {name: T.translation() for name, T in self.T_world_station.items()}
        positions.update(self.p_world_point)
        yaws = {name: float(T.rotation().yaw()) for name, T in self.T_world_station.items()}
        return positions, yaws

    @property
    def landmark_names(self) -> list[str]:
        return [lm.name for lm in self.scenario.landmarks if lm.name in self.p_world_point]

    @property
    def distance_traveled_m(self) -> float:
        xyz = np.array([self.T_world_station[s].translation() for s in self.parent_stops])
        return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()) if len(xyz) > 1 else 0.0


def route_stops(
    waypoints_xy_m: list[tuple[float, float]], step_m: float, n_stops: int | None
) -> tuple[FloatArray, FloatArray]:
    """Stops every ``step_m`` of arc length along the polyline: (K, 2) xy and (K,) heading."""
    w = np.asarray(waypoints_xy_m, float)
    seg = np.diff(w, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    if np.any(seg_len <= 0):
        raise SimulationError("route: two consecutive waypoints are equal")
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    count = int(np.floor(cum[-1] / step_m + 1e-9)) + 1
    if n_stops is not None:
        count = min(count, n_stops) if cum[-1] > 0 else n_stops
    s = np.arange(count) * step_m
    if n_stops is not None and count < n_stops:
        s = np.arange(n_stops) * step_m  # extend straight past the last waypoint
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[idx]) / seg_len[idx]
    xy = w[idx] + seg[idx] * frac[:, None]
    heading = np.arctan2(seg[idx, 1], seg[idx, 0])
    return xy, heading


def explicit_stops(stops_xy_m: list[tuple[float, float]]) -> tuple[FloatArray, FloatArray]:
    """A plan's stops as given: (K, 2) xy and (K,) heading towards the next stop (the last keeps the previous)."""
    xy = np.asarray(stops_xy_m, float)
    step = np.diff(xy, axis=0)
    if np.any(np.linalg.norm(step, axis=1) <= 0):
        raise SimulationError("route: two consecutive stops_xy_m are equal")
    heading = np.arctan2(step[:, 1], step[:, 0])
    return xy, np.append(heading, heading[-1])


def simulate(
    scenario: ScenarioConfig,
    line_of_sight: LineOfSight | None = None,
    seed: int | None = None,
    generators: tuple[Any, Any] | None = None,
) -> SimulatedCampaign:
    """Carry out the dance on the terrain and record what the instruments would see.

    ``line_of_sight(a_xyz, b_xyz) -> bool`` (e.g. ``SceneRaycaster.line_of_sight``) makes shots
    exist only between robots in sight: each child stop is chosen among candidate offsets so that
    every parent stop that will shoot it sees it, and each parent move must be drivable.
    Nothing the instrument cannot measure is logged: a blocked shot or a measured range outside the
    total station's 4-400 m raises :class:`SimulationError` instead.

    ``generators`` (white noise, systematic errors) replace the two seeded random streams: objects
    with numpy's ``normal``, ``standard_normal`` and ``uniform`` (the planner's consider analysis
    scripts every draw to propagate each systematic error through the solver).
    """
    dance = _Dance(scenario, line_of_sight, scenario.seed if seed is None else seed, generators)
    dance.run()
    return dance.campaign()


class _Dance:
    """The state of one simulated campaign, advanced by the dance's named steps."""

    def __init__(
        self,
        scenario: ScenarioConfig,
        line_of_sight: LineOfSight | None,
        seed: int,
        generators: tuple[Any, Any] | None = None,
    ) -> None:
        self.scenario, self.line_of_sight, self.seed = scenario, line_of_sight, seed
        self.rng = np.random.default_rng(seed)  # white noise: the same draws whatever the error sources
        # Systematic errors draw from their own stream, so switching a source on or off leaves every
        # white-noise draw (and the pure-noise campaign) unchanged.
        self.error_rng = np.random.default_rng(np.random.SeedSequence([seed, 10]))
        if generators is not None:
            self.rng, self.error_rng = generators
        self.noise_scale = 1.0 if scenario.noise else 0.0
        # noise: False keeps the error model (logged sigmas, range margins) but draws nothing and
        # switches the deterministic corner-cube geometry off: a noise-free log of the true geometry.
        self.errors = scenario.errors
        self.prism_physics = scenario.errors.prism if scenario.noise else PrismConfig()
        self.ring_physics = scenario.errors.prism_360 if scenario.noise else Prism360Config()
        self.ts = scenario.instruments.total_station
        self.terrain = scenario.terrain
        route = scenario.route
        if route.stops_xy_m is not None:
            self.stops_xy, self.headings = explicit_stops(route.stops_xy_m)
        else:
            self.stops_xy, self.headings = route_stops(route.waypoints_xy_m, route.step_m, route.n_stops)
        self.n_route = len(self.stops_xy)
        for k, (x, y) in enumerate(self.stops_xy):
            if not self.terrain.contains(x, y):
                raise SimulationError(f"parent stop P{k:04d} at ({x:.1f}, {y:.1f}) m is off the terrain")
        self.slots = {c.name: c for c in scenario.formation.children}
        self.sigma_tilt = scenario.instruments.attitude.sigma_tilt_rad
        self.range_margin_m = self.errors.range_margin_m(float(self.ts.sigma_range_m(self.ts.min_range_m)))
        self.drawn = CampaignErrors.draw(self.errors, list(self.slots), self.error_rng)
        self.T_world_station: dict[str, gtsam.Pose3] = {}
        self.tilt_read: dict[str, tuple[float, float]] = {}
        self.p_world_point: dict[str, FloatArray] = {}
        self.prism_of: dict[str, tuple[str, float, FloatArray]] = {}  # child stop -> (child, yaw, prism axis)
        self.cps_step: dict[str, int] = {}
        self.parent_stops: list[str] = []
        self.scan_stations: list[str] = []
        self.shot_station: list[str] = []
        self.shot_target: list[str] = []
        self.shots: list[FloatArray] = []
        self.incidence_rad: list[float] = []
        self.prism_turned: list[float] = []  # per shot, the crew's record: 1 it turned the prism to this stop
        self.prism_reaims = 0
        self.child_position: dict[str, str] = {}
        self.child_moves = {name: 0 for name in self.slots}
        self.odometry: list[tuple[str, str, float, float, float]] = []
        self.landmark_xyz = {
            lm.name: np.array([lm.xy_m[0], lm.xy_m[1], float(self.terrain.height(*lm.xy_m)) + lm.height_m])
            for lm in scenario.landmarks
        }
        self.p_world_point.update(self.landmark_xyz)
        self.ring_targets = [lm.name for lm in scenario.landmarks if lm.reflector == "prism_360"]
        self.landmarks_done: set[str] = set()
        self.landmark_no_return = 0
        # Fixed prisms, installed once; their own stream (adding landmarks moves no other draw).
        self.drawn.landmarks = install_landmark_prisms(
            self.landmark_xyz,
            {name: self.landmark_viewers(p) for name, p in self.landmark_xyz.items()},
            self.errors.prism,
            np.random.default_rng(np.random.SeedSequence([seed, 11])),
            scale=self.noise_scale,
            ring=set(self.ring_targets),
        )
        self.parent_index = 0
        self.current = ""

    # ------------------------------------------------------------------ robots

    def station_position(self, k: int) -> FloatArray:
        x, y = self.stops_xy[k]
        return np.array([x, y, float(self.terrain.height(x, y)) + self.scenario.parent_instrument_height_m])

    def place_parent(self, k: int, step_index: int) -> str:
        name = f"P{k:04d}"
        x, y = self.stops_xy[k]
        yaw = float(self.headings[k])
        roll, pitch = self.terrain.tilt_for_heading(x, y, yaw)
        self.T_world_station[name] = gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), self.station_position(k))
        offset = self.drawn.step_tilt_offset(name, self.error_rng)
        noise = self.rng.normal(0.0, self.sigma_tilt, 2)
        measured = np.array([roll, pitch]) + self.noise_scale * (noise + offset)
        self.tilt_read[name] = (float(measured[0]), float(measured[1]))
        self.parent_stops.append(name)
        self.cps_step[name] = step_index
        return name

    def child_candidates(self, child: str, anchor: int) -> tuple[list[FloatArray], float]:
        """Candidate prism positions of a child stop (first = the formation's slot) and its heading."""
        slot = self.slots[child]
        k = min(anchor, self.n_route - 1)
        if slot.stops_xy_m is not None:  # a plan: exactly where it says, checked like any other stop
            moves = self.child_moves[child]
            if moves >= len(slot.stops_xy_m):
                raise SimulationError(
                    f"{child}: the dance moves it {moves + 1} times, its stops_xy_m lists {len(slot.stops_xy_m)}"
                )
            x, y = slot.stops_xy_m[moves]
            prism = np.array([x, y, float(self.terrain.height(x, y)) + self.scenario.prism_height_m])
            return [prism], float(self.headings[k])
        base = self.stops_xy[k]
        yaw = float(self.headings[k])
        if anchor > self.n_route - 1:  # beyond the route: keep walking straight
            base = base + (anchor - (self.n_route - 1)) * self.scenario.route.step_m * np.array(
                [np.cos(yaw), np.sin(yaw)]
            )
        visibility = self.scenario.visibility
        scales = visibility.lateral_scales if self.line_of_sight is not None else [1.0]
        shifts = visibility.forward_shifts_m if self.line_of_sight is not None else [0.0]
        out = []
        for scale in scales:
            for shift in shifts:
                forward, left = slot.forward_m + shift, slot.left_m * scale
                x, y = base + world_from_level(yaw, [forward, left])
                out.append(np.array([x, y, float(self.terrain.height(x, y)) + self.scenario.prism_height_m]))
        return out, yaw

    def place_child(self, child: str, anchor: int, step_index: int, shooters_ahead: int) -> str:
        name = f"{child}_{self.child_moves[child]:04d}"
        last = min(self.parent_index + shooters_ahead, self.n_route - 1)
        viewers = [self.T_world_station[self.current].translation()] + [
            self.station_position(k) for k in range(self.parent_index + 1, last + 1)
        ]
        candidates, yaw = self.child_candidates(child, anchor)
        chosen = next((p for p in candidates if self._child_stop_usable(p, viewers)), None)
        if chosen is None:
            where = candidates[0]
            raise SimulationError(
                f"child stop {name} (near {where[0]:.1f}, {where[1]:.1f} m): no candidate position is in sight and in "
                f"{self.ts.min_range_m:g}-{self.ts.max_range_m:g} m range of parent stop(s) "
                f"P{self.parent_index:04d}..P{last:04d}"
            )
        self.child_moves[child] += 1
        self.p_world_point[name] = chosen
        aim_error = self.noise_scale * self.error_rng.normal(0.0, np.deg2rad(self.errors.prism.aim_sigma_deg))
        aimed_at = viewers if self.errors.prism.aim == "bisector" else viewers[:1]
        self.prism_of[name] = (child, yaw, prism_axis_world(chosen, aimed_at, float(aim_error)))
        self.child_position[child] = name
        self.cps_step[name] = step_index
        return name

    def _child_stop_usable(self, p: FloatArray, viewers: list[FloatArray]) -> bool:
        if not self.terrain.contains(p[0], p[1]):
            return False
        if not measurable(np.array([np.linalg.norm(p - v) for v in viewers]), self.ts, self.errors).all():
            return False
        return self.line_of_sight is None or all(self.line_of_sight(v, p) for v in viewers)

    def move_parent(self, step_counter: int) -> None:
        _check_drivable(self.line_of_sight, self.terrain, self.scenario, self.stops_xy, self.parent_index)
        self.parent_index += 1
        previous = self.current
        self.current = self.place_parent(self.parent_index, step_counter)
        T_a, T_b = self.T_world_station[previous], self.T_world_station[self.current]
        self.odometry.append(
            _odometry_reading(T_a, T_b, self.scenario, self.rng, self.noise_scale, previous, self.current)
        )

    def landmark_viewers(self, p: FloatArray) -> list[FloatArray]:
        """Instrument positions of the route stops that can shoot a landmark at p (range and sight)."""
        lo, hi = self.ts.min_range_m + self.range_margin_m, self.ts.max_range_m - self.range_margin_m
        viewers = []
        for k in range(self.n_route):
            t = self.station_position(k)
            if lo <= np.linalg.norm(p - t) <= hi and (self.line_of_sight is None or self.line_of_sight(t, p)):
                viewers.append(t)
        return viewers

    # ------------------------------------------------------------------ shots

    def shoot_landmarks(self, station: str, stop_number: int) -> None:
        rule = self.scenario.landmark_rule
        if not self.landmark_xyz or station in self.landmarks_done:
            return
        self.landmarks_done.add(station)
        if rule.mode == "budget" and stop_number % rule.every_n_stops != 0:
            return
        t = self.T_world_station[station].translation()
        visible = []
        for name, p in self.landmark_xyz.items():
            r = float(np.linalg.norm(p - t))
            in_range = self.ts.min_range_m + self.range_margin_m <= r <= self.ts.max_range_m - self.range_margin_m
            if in_range and (self.line_of_sight is None or self.line_of_sight(t, p)):
                if np.degrees(self._apparent_target(t, name).incidence_rad) > self.errors.prism.max_incidence_deg:
                    self.landmark_no_return += 1  # a fixed corner cube this far off its axis returns nothing
                    continue
                visible.append((r, name))
        visible.sort()
        if rule.mode == "budget":
            visible = visible[: rule.max_per_stop]
        for _, name in visible:
            self.shoot(station, name)

    def _apparent_target(self, t: FloatArray, target: str) -> ApparentTarget:
        """Where the instrument sights the target and its extra range (corner-cube effects, per prism)."""
        p = self.p_world_point[target]
        if target in self.drawn.landmarks:  # a fixed prism at a landmark, installed once
            lm = self.drawn.landmarks[target]
            if lm.ring_phase_rad is not None:  # a 360-degree prism
                return apparent_target_360(t, lm.pivot_world, lm.ring_phase_rad, self.ring_physics, lm.constant_error_m)
            return apparent_target(t, lm.pivot_world, lm.axis_world, self.prism_physics, lm.constant_error_m)
        child, yaw, axis = self.prism_of[target]
        prism = self.drawn.prisms[child]
        pivot = p + self.noise_scale * (rot_z(yaw) @ prism.eccentricity_body_m)
        return apparent_target(t, pivot, axis, self.prism_physics, self.noise_scale * prism.constant_error_m)

    def shoot(self, station: str, target: str) -> None:
        T = self.T_world_station[station]
        t = T.translation()
        if self.line_of_sight is not None and not self.line_of_sight(t, self.p_world_point[target]):
            raise SimulationError(f"shot from {station} to {target} is blocked (no line of sight)")
        seen = self._apparent_target(t, target)
        turned = np.degrees(seen.incidence_rad) > self.errors.prism.max_incidence_deg
        if turned:
            # No return from a corner cube this far off its axis: the child turns it to this stop.
            child, yaw, _ = self.prism_of[target]
            aim_error = self.noise_scale * self.error_rng.normal(0.0, np.deg2rad(self.errors.prism.aim_sigma_deg))
            self.prism_of[target] = (child, yaw, prism_axis_world(self.p_world_point[target], [t], float(aim_error)))
            self.prism_reaims += 1
            seen = self._apparent_target(t, target)
        R_true = T.rotation().matrix()
        if self.errors.inclinometer.levels_shots:  # the instrument levels its body-frame shot with the *measured* tilt
            roll, pitch = self.tilt_read[station]
            _, az, el = shot_from_offset(
                gtsam.Rot3.Ypr(0.0, pitch, roll).matrix() @ (R_true.T @ (seen.sight_point_world - t))
            )
        else:  # perfect tilt compensation: the shot in the frame Rz(yaw)
            _, az, el = predict_shot(t, yaw_of(R_true), seen.sight_point_world)
        r_geometric = float(np.linalg.norm(seen.pivot_world - t))
        r = r_geometric + seen.range_offset_m + self.noise_scale * self.drawn.edm_error_m(r_geometric)
        c = self.errors.pointing.sigma_at_target_m
        sigma = np.array(
            [
                float(self.ts.sigma_range_m(r)),
                np.hypot(self.ts.sigma_azimuth_rad, c / (r * np.cos(el))),
                np.hypot(self.ts.sigma_elevation_rad, c / r),
            ]
        )
        measured = np.array([r, az, el]) + self.noise_scale * self.rng.normal(0.0, 1.0, 3) * sigma
        measured[1] = wrap_angle(measured[1])
        if not self.ts.in_range(measured[0]):
            raise SimulationError(
                f"shot from {station} to {target}: measured range {measured[0]:.3f} m outside the total station's "
                f"{self.ts.min_range_m:g}-{self.ts.max_range_m:g} m (not logged)"
            )
        self.shot_station.append(station)
        self.shot_target.append(target)
        self.shots.append(measured)
        self.incidence_rad.append(seen.incidence_rad)
        self.prism_turned.append(float(turned))  # what the crew did (it knows), never an error it drew

    # ------------------------------------------------------------------ the dance

    def run(self) -> None:
        self.current = self.place_parent(0, 0)
        steps = self.scenario.dance_steps()
        if not any(PARENT in s.move for s in steps):
            raise SimulationError("the dance never moves the parent")
        shooters_ahead = _parent_moves_until_next_move(steps)
        step_counter = 0
        while self.parent_index + 1 < self.n_route:
            for step_number, step in enumerate(steps):
                step_counter += 1
                if not self.do_step(step, step_number, step_counter, shooters_ahead):
                    return

    def do_step(
        self, step: DanceStep, step_number: int, step_counter: int, shooters_ahead: dict[tuple[int, str], int]
    ) -> bool:
        """One dance step (moves, then shots, then a scan); False when the route is finished."""
        for robot in step.move:
            if robot == PARENT:
                if self.parent_index + 1 >= self.n_route:
                    return False
                self.move_parent(step_counter)
            else:
                anchor = self.parent_index + self.scenario.formation.anchor_stops_ahead
                self.place_child(robot, anchor, step_counter, shooters_ahead[(step_number, robot)])
        for child in step.shoot:
            if child not in self.child_position:
                raise SimulationError(f"dance step {step_counter}: {child} is shot before it has stopped anywhere")
            self.shoot(self.current, self.child_position[child])
        if step.shoot:
            self.shoot_landmarks(self.current, self.parent_index)
        if step.scan and (not self.scan_stations or self.scan_stations[-1] != self.current):
            self.scan_stations.append(self.current)
        return True

    # ------------------------------------------------------------------ the record

    def final_scan_stations(self) -> list[str]:
        stations = list(self.scan_stations)
        if not stations or stations[0] != self.parent_stops[0]:
            stations.insert(0, self.parent_stops[0])
        if self.scenario.scan_stride > 1:
            kept = stations[:: self.scenario.scan_stride]
            if kept[-1] != stations[-1]:
                kept.append(stations[-1])
            stations = kept
        return stations

    def control(self) -> dict[str, ControlEntry]:
        first = self.parent_stops[0]
        T0 = self.T_world_station[first]
        control = {first: ControlEntry(first, T0.translation().copy(), float(T0.rotation().yaw()), np.zeros(3), 0.0)}
        for lm in self.scenario.landmarks:
            if lm.surveyed:
                control[lm.name] = ControlEntry(
                    lm.name, self.landmark_xyz[lm.name].copy(), None, np.full(3, lm.sigma_xyz_m), 0.0
                )
        return control

    def drop_weak_landmarks(self, control: dict[str, ControlEntry]) -> dict:
        """A landmark seen by no stop is dropped; one seen by a single unsurveyed stop constrains
        nothing else: it is reported (diagnostics) and its shot left out, not kept as a weak constraint."""
        counts = {name: self.shot_target.count(name) for name in self.landmark_xyz}
        unseen = [n for n, c in counts.items() if c == 0]
        seen_once = [n for n, c in counts.items() if c == 1 and n not in control]
        if seen_once:
            logger.warning("landmark(s) seen from one stop only, left out: %s", ", ".join(seen_once))
            keep = [i for i, t in enumerate(self.shot_target) if t not in set(seen_once)]
            for seq in (self.shot_station, self.shot_target, self.shots, self.incidence_rad, self.prism_turned):
                seq[:] = [seq[i] for i in keep]
        for name in unseen + seen_once:
            self.p_world_point.pop(name)
            control.pop(name, None)
        return {
            "landmarks_unseen": unseen,
            "landmarks_seen_once": seen_once,
            "landmark_shots": sum(c for n, c in counts.items() if n not in seen_once),
        }

    def logged_sigmas(self, shots_rae: FloatArray) -> FloatArray:
        """Datasheet sigmas, with the random sources' budget when the config says so (never the systematic ones)."""
        if not len(shots_rae):
            return np.zeros((0, 3))
        sigmas = self.ts.sigmas(shots_rae[:, 0])
        if self.errors.logged_sigmas == "datasheet+random" and self.errors.any_enabled():
            sigmas = np.sqrt(sigmas**2 + random_budget_variances(shots_rae, self.errors, self.sigma_tilt))
        return sigmas

    def campaign(self) -> SimulatedCampaign:
        control = self.control()
        diagnostics = self.drop_weak_landmarks(control)
        diagnostics["max_prism_incidence_deg"] = float(np.degrees(max(self.incidence_rad, default=0.0)))
        diagnostics["prism_reaims"] = self.prism_reaims
        diagnostics["landmark_no_return"] = self.landmark_no_return  # stops that saw a landmark too far off-axis
        diagnostics["prism_incidence_rad"] = list(self.incidence_rad)  # per logged shot
        shots_rae = np.array(self.shots).reshape(-1, 3)
        log = CampaignLog(
            shot_station=self.shot_station,
            shot_target=self.shot_target,
            shots_rae=shots_rae,
            shot_sigmas_rae=self.logged_sigmas(shots_rae),
            station_tilt=self.tilt_read,
            station_tilt_sigma={s: (self.sigma_tilt, self.sigma_tilt) for s in self.tilt_read},
            control=control,
            odometry=self.odometry,
            source=f"simulate({self.scenario.name}, seed={self.seed})",
            settings=LogSettings(
                format_version=1, error_budget=crew_budget(self.errors, self.ring_targets, self.sigma_tilt)
            ),
            shot_prism_turned=np.array(self.prism_turned) if self.errors.prism.tilt_effects else None,
        )
        logger.info(
            "simulated %s: %d parent stops, %d shots",
            self.scenario.name,
            len(self.parent_stops),
            len(self.shot_station),
        )
        return SimulatedCampaign(
            self.scenario,
            log,
            self.T_world_station,
            self.p_world_point,
            self.parent_stops,
            self.final_scan_stations(),
            self.cps_step,
            diagnostics,
            self.drawn,
        )


def _parent_moves_until_next_move(steps: list) -> dict[tuple[int, str], int]:
    """For each (step, child) that moves a child: how many parent moves follow before it moves again."""
    out: dict[tuple[int, str], int] = {}
    n = len(steps)
    for i, step in enumerate(steps):
        for robot in step.move:
            if robot == PARENT:
                continue
            count = 0
            for j in range(1, n + 1):
                later = steps[(i + j) % n]
                if robot in later.move:
                    break
                count += later.move.count(PARENT)
            out[(i, robot)] = count
    return out


def _check_drivable(
    line_of_sight: LineOfSight | None, terrain, scenario: ScenarioConfig, stops_xy: FloatArray, k: int
) -> None:
    """The parent drives straight from stop k to k+1: nothing may stand in the way."""
    if line_of_sight is None:
        return
    h = scenario.visibility.path_check_height_m
    a = np.array([*stops_xy[k], float(terrain.height(*stops_xy[k])) + h])
    b = np.array([*stops_xy[k + 1], float(terrain.height(*stops_xy[k + 1])) + h])
    if not line_of_sight(a, b):
        raise SimulationError(f"parent stop P{k + 1:04d} is unreachable from P{k:04d}: the straight drive is blocked")


def _odometry_reading(
    T_a: gtsam.Pose3,
    T_b: gtsam.Pose3,
    scenario: ScenarioConfig,
    rng: np.random.Generator,
    noise_scale: float,
    a: str,
    b: str,
) -> tuple[str, str, float, float, float]:
    """Wheel odometry of one parent move: planar increments in the start's heading frame, with slip."""
    odo = scenario.instruments.odometry
    delta = T_b.translation() - T_a.translation()
    yaw_a, yaw_b = T_a.rotation().yaw(), T_b.rotation().yaw()
    forward, left = level_from_world(yaw_a, delta[:2])
    distance = float(np.linalg.norm(delta))  # wheels roll along the slope
    scale = 1.0 + noise_scale * (odo.slip_bias + rng.normal(0.0, odo.slip_sigma))
    horizontal = np.hypot(forward, left)
    ratio = distance / horizontal if horizontal > 0 else 1.0
    dyaw = wrap_angle(yaw_b - yaw_a) + noise_scale * rng.normal(0.0, odo.heading_sigma_rad_per_m * distance)
    return a, b, float(forward * ratio * scale), float(left * ratio * scale), float(dyaw)
