"""PLAN.yaml: what ``cpsgraph plan`` needs besides the scene; every field has a default."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from cpsgraph.config import StrictModel
from cpsgraph.mapping.coverage import COVERAGE_RADIUS_M
from cpsgraph.sensors.laser_scanner import LaserScannerConfig
from cpsgraph.sim.scenario import ErrorSourcesConfig, InstrumentsConfig
from cpsgraph.studies.planner.budgets import BudgetsConfig
from cpsgraph.studies.planner.duration import DEFAULT_SPEED_M_S


class StartConfig(StrictModel):
    xy_m: tuple[float, float] | None = Field(
        None, description="None: the free ground cell nearest the site's south-west corner"
    )
    yaw_rad: float = 0.0


class RobotsConfig(StrictModel):
    n_children: int = Field(2, ge=2, description="child robots (prisms); a resection needs two")
    footprint_radius_m: float = Field(0.6, gt=0.0, description="clearance a robot needs from any surface")
    speed_m_s: float = Field(DEFAULT_SPEED_M_S, gt=0.0)
    max_slope: float = Field(0.15, gt=0.0, description="steepest ground a robot drives on (dz/dxy)")
    parent_instrument_height_m: float = Field(1.0, ge=0.0)
    prism_height_m: float = Field(0.6, ge=0.0)
    children_move_while_scanning: bool = Field(
        True, description="the children drive to their next points while the parent scans (duration.py)"
    )


class ObjectiveConfig(StrictModel):
    """How candidate plans are made; which one is chosen is the budgets' job (``budgets.py``)."""

    max_stations: int = Field(60, ge=1, description="longest greedy station order the candidate plans are cut from")
    front_points: int = Field(
        12,
        ge=0,
        description="candidates (besides those the choice needs) whose consider sigma is computed for the front",
    )
    min_child_range_m: float = Field(
        10.0,
        ge=0.0,
        description="a scan station needs children in sight this far away (the short-range error zone ends at 10 m)",
    )
    narrow_clearance_m: float = Field(
        5.0, ge=0.0, description="the route avoids passages with less clearance than this ..."
    )
    narrow_penalty: float = Field(3.0, ge=0.0, description="... by counting their length 1 + this many times")
    max_leg_m: float = Field(
        40.0, gt=0.0, description="longest parent move between two stops (a CPS cycle); candidates also at 3/4, 1/2"
    )
    child_max_offset_m: float = Field(
        40.0, gt=4.0, description="children stop within this distance of the parent's move"
    )
    child_max_move_m: float = Field(20.0, gt=0.0, description="longest child move in one cycle (time: 40 s at 0.5 m/s)")
    child_move_weight_per_m: float = Field(
        0.01,
        ge=0.0,
        description="relative variance a child may give up per metre it saves (1 m shorter is worth 1 %)",
    )
    select_by: Literal["white", "consider"] = Field(
        "consider",
        description="choose the children's formation by the white-noise marginal alone, or by the consider sigma "
        "(white + the simulator's systematic error sources, one solve per systematic draw and candidate)",
    )
    consider_candidates: int = Field(
        3, ge=1, description="constant formations (besides the per-cycle plan) ranked by the consider sigma"
    )
    heading_weight: float = Field(
        1.0,
        ge=0.0,
        description="scale of the heading lever arm (stop -> final stop) in the cycle objective; 1 = first order exact",
    )


# Keys of earlier PLAN.yaml files that no longer mean anything: read, ignored, named in a warning.
REMOVED_OBJECTIVE_KEYS = {
    "coverage_goal": "budgets.min_coverage (--min-coverage)",
    "min_gain_fraction": "budgets (--max-duration / --target-sigma / --min-coverage)",
}


class PlanConfig(StrictModel):
    name: str = "plan"
    like_experiment: str | None = Field(
        None,
        description="a kind: mapping experiment (relative to PLAN.yaml) whose instruments, error sources, scanner, "
        "seed, method and map voxel are the defaults here: a plan and a hand-made layout with the same robots",
    )
    start: StartConfig = Field(default_factory=StartConfig)
    surfaces: list[str] | None = Field(
        None, description="names of the primitives to capture; None = everything but the ground"
    )
    target_spacing_m: float = Field(
        COVERAGE_RADIUS_M, gt=0.0, description="a surface point counts as captured with a map point this close"
    )
    robots: RobotsConfig = Field(default_factory=RobotsConfig)
    instruments: InstrumentsConfig = Field(default_factory=InstrumentsConfig)
    errors: ErrorSourcesConfig = Field(default_factory=ErrorSourcesConfig)
    scanner: LaserScannerConfig = Field(default_factory=LaserScannerConfig)
    objective: ObjectiveConfig = Field(default_factory=ObjectiveConfig)
    budgets: BudgetsConfig = Field(default_factory=BudgetsConfig)
    grid_m: float = Field(1.0, gt=0.0, description="traversability grid (routes, child stops)")
    station_grid_m: float = Field(3.0, gt=0.0, description="spacing of the candidate scan stations")
    planning_sample_spacing_m: float = Field(1.0, gt=0.0, description="target samples used to choose stations")
    seed: int = 1
    method: str = Field("batch", pattern="^(batch|isam2)$")
    map_voxel_m: float = Field(0.05, gt=0.0)
