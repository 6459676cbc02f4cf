"""A simulated campaign as data: terrain, route, formation, the dance, instruments, error sources."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from cpsgraph.config import StrictModel
from cpsgraph.sensors.attitude import AttitudeSensorConfig
from cpsgraph.sensors.odometry import OdometryConfig
from cpsgraph.sensors.total_station import TotalStationConfig
from cpsgraph.sim.error_sources import ErrorSourcesConfig
from cpsgraph.sim.terrain import TerrainConfig

__all__ = ["PARENT", "ErrorSourcesConfig", "ScenarioConfig"]

PARENT = "parent"
# The solver's benchmark (benchmarks/README.md) reaches 4000 cycles in 1.2 s (LM), growing x2.1 per
# doubling (GTSAM's marginals fall back to QR beyond ~2000): 100 000 parent stops are minutes of solving
# and a 400 000-shot log; a route of millions of stops is a typo (a step_m in km, not m), refused.
MAX_PARENT_STOPS = 100_000


class ChildSlot(StrictModel):
    """Where a child stops, relative to its anchor parent stop, in that stop's heading frame."""

    name: str
    forward_m: float = 0.0
    left_m: float = 0.0
    stops_xy_m: list[tuple[float, float]] | None = Field(
        None, description="a plan's explicit stops, one per move of this child, in order (forward_m/left_m unused)"
    )


class FormationConfig(StrictModel):
    children: list[ChildSlot] = Field(
        default_factory=lambda: [
            ChildSlot(name="child1", forward_m=5.0, left_m=10.0),
            ChildSlot(name="child2", forward_m=5.0, left_m=-10.0),
        ],
        min_length=2,
    )
    anchor_stops_ahead: int = Field(1, ge=0, description="children stop around the parent stop this many stops ahead")

    @field_validator("children")
    @classmethod
    def _unique_names(cls, children: list[ChildSlot]) -> list[ChildSlot]:
        names = [c.name for c in children]
        if len(set(names)) != len(names) or PARENT in names:
            raise ValueError(f"child names must be unique and not '{PARENT}': {names}")
        return children


class RouteConfig(StrictModel):
    """The parent's stops: every ``step_m`` of arc length along a polyline (or ``n_stops`` of them)."""

    waypoints_xy_m: list[tuple[float, float]] = Field(default_factory=lambda: [(0.0, 0.0), (100.0, 0.0)], min_length=2)
    step_m: float = Field(10.0, gt=0.0)
    n_stops: int | None = Field(None, ge=2, description="cap on the number of parent stops, the start included")
    stops_xy_m: list[tuple[float, float]] | None = Field(
        None, min_length=2,
        description="a plan's explicit parent stops (the start first); replaces waypoints/step_m/n_stops",
    )

    @model_validator(mode="after")
    def _at_least_one_move(self) -> RouteConfig:
        xy = self.waypoints_xy_m
        length_m = sum(math.dist(a, b) for a, b in zip(xy[:-1], xy[1:], strict=True))
        if self.step_m > length_m:
            raise ValueError(
                f"step_m {self.step_m:g} m is longer than the route ({length_m:g} m): the parent would never move"
            )
        return self

    @property
    def n_stops_bound(self) -> float:
        """Parent stops, at most (every step_m of the route, start included; inf for a route of 1e308 m)."""
        if self.stops_xy_m is not None:
            return float(len(self.stops_xy_m))
        xy = self.waypoints_xy_m
        length_m = sum(math.dist(a, b) for a, b in zip(xy[:-1], xy[1:], strict=True))
        n_stops = length_m / self.step_m + 1.0
        return min(n_stops, float(self.n_stops)) if self.n_stops is not None else n_stops

    @model_validator(mode="after")
    def _bounded(self) -> RouteConfig:
        """At most MAX_PARENT_STOPS stops."""
        n_stops = self.n_stops_bound
        if not n_stops <= MAX_PARENT_STOPS:
            raise ValueError(
                f"{n_stops:.3g} parent stops (at most {MAX_PARENT_STOPS:,}: minutes of solving at that size); "
                "shorten the route, lengthen step_m or set n_stops"
            )
        return self


class DanceStep(StrictModel):
    """One step of the dance: robots that move, children the parent shoots, or a scan."""

    move: list[str] = Field(default_factory=list)
    shoot: list[str] = Field(default_factory=list)
    scan: bool = False
    while_scanning: bool = Field(
        False,
        description="the children's moves start when the step before starts its scan (the parent stands still, "
        "its pose fixed by the shots before): a timing of the crew's day, nothing the log records",
    )


def fig1_dance(children: list[str]) -> list[DanceStep]:
    """Paper Fig. 1: children move, parent shoots them, parent moves and shoots them again."""
    return [
        DanceStep(move=children),
        DanceStep(shoot=children),
        DanceStep(move=[PARENT]),
        DanceStep(shoot=children, scan=True),
    ]


def _while_scanning_moves_children(steps: list[DanceStep]) -> None:
    """A ``while_scanning`` step moves children only and neither shoots nor scans (it overlaps the scan of the
    step before, if that step scans; the timing is the planner's duration model, the simulation ignores it)."""
    for i, step in enumerate(steps):
        if step.while_scanning and (PARENT in step.move or not step.move or step.shoot or step.scan):
            raise ValueError(f"dance step {i}: while_scanning moves children only (no parent, no shots, no scan)")


class InstrumentsConfig(StrictModel):
    total_station: TotalStationConfig = Field(default_factory=TotalStationConfig)
    attitude: AttitudeSensorConfig = Field(default_factory=AttitudeSensorConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)


class LandmarkConfig(StrictModel):
    """A stable landmark: a fixed prism (or surveyed target) shared by many stops (back-projection)."""

    name: str
    xy_m: tuple[float, float]
    height_m: float = Field(1.0, description="above the terrain")
    surveyed: bool = Field(False, description="True: its position goes into control.csv")
    sigma_xyz_m: float = Field(0.0, ge=0.0, description="control sigma when surveyed (0 = fixed)")
    reflector: Literal["corner_cube", "prism_360"] = Field(
        "corner_cube",
        description="a fixed corner cube (aimed once, no return beyond its acceptance angle) or a 360-degree "
        "prism that every stop in sight can shoot (errors: scenario.errors.prism / prism_360)",
    )


class LandmarkRuleConfig(StrictModel):
    """When the parent shoots landmarks: every stop in sight and range, or a budget."""

    mode: Literal["all_in_sight", "budget"] = "all_in_sight"
    max_per_stop: int = Field(2, ge=1, description="budget mode: at most this many (nearest first)")
    every_n_stops: int = Field(1, ge=1, description="budget mode: only every n-th parent stop")


class VisibilityConfig(StrictModel):
    """How the dance adapts a child's stop to keep line of sight (when a scene is given)."""

    lateral_scales: list[float] = Field(default_factory=lambda: [1.0, 0.75, 1.25, 0.5, 1.5, 0.35])
    forward_shifts_m: list[float] = Field(default_factory=lambda: [0.0, -2.0, 2.0, -4.0, 4.0])
    path_check_height_m: float = Field(0.3, ge=0.0, description="height above terrain of the parent's drive check")


class ScenarioConfig(StrictModel):
    name: str = "scenario"
    seed: int = Field(0, ge=0, description="numpy's default_rng seed (non-negative)")
    terrain: TerrainConfig = Field(default_factory=TerrainConfig)
    route: RouteConfig = Field(default_factory=RouteConfig)
    formation: FormationConfig = Field(default_factory=FormationConfig)
    dance: list[DanceStep] | Literal["fig1"] = "fig1"
    instruments: InstrumentsConfig = Field(default_factory=InstrumentsConfig)
    errors: ErrorSourcesConfig = Field(default_factory=ErrorSourcesConfig)
    parent_instrument_height_m: float = Field(1.0, ge=0.0)
    prism_height_m: float = Field(0.6, ge=0.0)
    noise: bool = Field(True, description="False: a noise-free log (tests)")
    scan_stride: int = Field(
        1, ge=1, description="scan at every n-th stop a dance step marks for scanning (sparse runs)"
    )
    landmarks: list[LandmarkConfig] = Field(default_factory=list)
    landmark_rule: LandmarkRuleConfig = Field(default_factory=LandmarkRuleConfig)
    visibility: VisibilityConfig = Field(default_factory=VisibilityConfig)

    @model_validator(mode="after")
    def _dance_names_known(self) -> ScenarioConfig:
        known = {c.name for c in self.formation.children} | {PARENT}
        for i, step in enumerate(self.dance_steps()):
            for name in step.move + step.shoot:
                if name not in known:
                    raise ValueError(f"dance step {i}: unknown robot {name!r} (known: {sorted(known)})")
            if PARENT in step.shoot:
                raise ValueError(f"dance step {i}: the parent cannot shoot itself")
        _while_scanning_moves_children(self.dance_steps())
        return self

    def dance_steps(self) -> list[DanceStep]:
        if self.dance == "fig1":
            return fig1_dance([c.name for c in self.formation.children])
        return list(self.dance)
