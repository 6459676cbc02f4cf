"""Wheel odometry with slip, for the dead-reckoning baseline.

Each move's travelled distance is scaled by (1 + slip), slip ~ N(slip_bias, slip_sigma), and the
heading change gets a random error proportional to the distance; the log keeps the wheel-measured
planar increments (forward distance, heading change) per move.
"""

from __future__ import annotations

from pydantic import Field

from cpsgraph.config import StrictModel


class OdometryConfig(StrictModel):
    slip_bias: float = Field(0.02, description="mean fractional distance lost to slip (wheels over-count)")
    slip_sigma: float = Field(0.02, ge=0.0, description="1-sigma fractional slip per move")
    heading_sigma_rad_per_m: float = Field(0.002, ge=0.0)
