"""Total station (TOPCON AP-L1): range 4-400 m, sigma_r = 3 mm + 2 ppm * r, sigma_angle = 5 arcsec."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from cpsgraph.config import StrictModel
from cpsgraph.geometry import ARCSEC_TO_RAD, FloatArray


class TotalStationConfig(StrictModel):
    sigma_range_constant_m: float = Field(0.003, ge=0.0)
    sigma_range_ppm: float = Field(2.0, ge=0.0, description="parts per million of the range")
    sigma_azimuth_arcsec: float = Field(5.0, ge=0.0)
    sigma_elevation_arcsec: float = Field(5.0, ge=0.0)
    min_range_m: float = Field(4.0, ge=0.0)
    max_range_m: float = Field(400.0, gt=0.0)

    def sigma_range_m(self, range_m: FloatArray | float) -> FloatArray:
        return self.sigma_range_constant_m + 1e-6 * self.sigma_range_ppm * np.asarray(range_m, float)

    @property
    def sigma_azimuth_rad(self) -> float:
        return self.sigma_azimuth_arcsec * ARCSEC_TO_RAD

    @property
    def sigma_elevation_rad(self) -> float:
        return self.sigma_elevation_arcsec * ARCSEC_TO_RAD

    def sigmas(self, range_m: FloatArray) -> FloatArray:
        """Per-shot (sigma_range_m, sigma_azimuth_rad, sigma_elevation_rad), shape (N, 3)."""
        r = np.atleast_1d(np.asarray(range_m, float))
        return np.column_stack(
            [self.sigma_range_m(r), np.full_like(r, self.sigma_azimuth_rad), np.full_like(r, self.sigma_elevation_rad)]
        )

    def in_range(self, range_m: FloatArray | float) -> FloatArray:
        r = np.asarray(range_m, float)
        return (r >= self.min_range_m) & (r <= self.max_range_m)
