"""Two-axis attitude sensor (MD900T class): roll and pitch of the parent body."""

from __future__ import annotations

from pydantic import Field

from cpsgraph.config import StrictModel
from cpsgraph.geometry import ARCSEC_TO_RAD


class AttitudeSensorConfig(StrictModel):
    # MD900T class inclinometers resolve a few arcsec and are accurate to ~0.01 deg = 36 arcsec.
    sigma_tilt_arcsec: float = Field(36.0, ge=0.0, description="1-sigma of roll and of pitch")

    @property
    def sigma_tilt_rad(self) -> float:
        return self.sigma_tilt_arcsec * ARCSEC_TO_RAD
