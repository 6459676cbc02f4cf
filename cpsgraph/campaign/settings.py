"""``log.yaml``: the optional settings file of a campaign log (format version 2).

A log folder without it reads as format version 1: shots levelled (tilt-compensated), every shot
complete, the instrument defaults of :class:`TotalStationConfig` and :class:`AttitudeSensorConfig`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from cpsgraph.config import StrictModel, read_yaml, validate_config
from cpsgraph.errors import ConfigError, LogFormatError
from cpsgraph.sensors.attitude import AttitudeSensorConfig
from cpsgraph.sensors.total_station import TotalStationConfig

ShotFrame = Literal["levelled", "instrument"]
ControlYaw = Literal["true_north", "grid_north"]
SETTINGS_FILE = "log.yaml"


class TestSettings(StrictModel):
    """Statistical testing of the adjustment (used by the quality control)."""

    alpha: float = Field(0.05, gt=0.0, lt=1.0, description="significance level of the global model test")


class Magnitude(StrictModel):
    """One systematic effect of the error budget: its 1-sigma magnitude and where the value comes from."""

    sigma: float = Field(ge=0.0, description="1-sigma magnitude, in the unit the field's name gives")
    source: str = Field("", description="where the value comes from (calibration certificate, datasheet, ...)")


class CyclicError(StrictModel):
    """A phase-measuring EDM's cyclic error ``A sin(2 pi r / period + phase)``, phase unknown (uniform)."""

    amplitude_m: float = Field(ge=0.0)
    period_m: float = Field(gt=0.0, description="half the fine modulation wavelength")
    source: str = ""


class CornerCube(StrictModel):
    """The corner-cube prisms' geometry (Rüeger 1996, ch. 8) and how the crew aims them: the range
    and sighting offsets of a prism seen off its axis follow from it (a correction, not a sigma)."""

    glass_depth_m: float = Field(0.0475, gt=0.0, description="front face to vertex, t")
    refractive_index: float = Field(1.517, gt=1.0, description="glass index n (BK7)")
    pivot_depth_m: float = Field(0.042, ge=0.0, description="pivot behind the front face, e")
    aim: Literal["bisector", "first_shooter"] = Field(
        "bisector", description="a prism is aimed at the bisector of the stops that shoot it, or at the first"
    )
    max_incidence_deg: float = Field(
        60.0, gt=0.0, le=90.0, description="beyond it no return: the crew turns the prism to the stop shooting it"
    )
    aim_sigma_deg: float = Field(0.0, ge=0.0, description="1-sigma aiming error, one per prism stop")
    ring_targets: list[str] = Field(
        default_factory=list,
        description="targets carrying a 360-degree prism (a ring of corner cubes, Leica GRZ122 class): it returns "
        "from every direction, so it is neither turned nor corrected for a single cube's tilt",
    )
    source: str = ""


class LevellingReading(StrictModel):
    """The attitude reading every shot of a stop is levelled with (levelled logs): its white noise is
    one error per stop and axis, common to all the stop's shots, not one per shot."""

    sigma: float = Field(ge=0.0, description="1-sigma per axis, arcsec (the sensor's white noise)")
    in_shot_sigmas: bool = Field(
        True,
        description="the shot sigmas include it as if it were one per shot (elevation sigma^2 + s^2, azimuth "
        "sigma^2 + s^2 tan^2 el): the budget takes it out of them and carries it once per stop",
    )
    source: str = ""


class ErrorBudget(StrictModel):
    """The systematic effects a crew knows it has, beside the random sigmas of the shots
    (docs/campaign_log.md, "Error budget").  Every field is optional: what is left out is taken
    as absent, which is a claim the global test then checks."""

    edm_zero_m: Magnitude | None = Field(None, description="EDM additive constant, one value per campaign")
    edm_cyclic: CyclicError | None = None
    prism_constant_m: Magnitude | None = Field(None, description="error of the dialled constant, one per prism")
    prism_centring_m: Magnitude | None = Field(
        None, description="per axis, one vector per prism at a surveyed mark (a child stop's is its own point)"
    )
    corner_cube: CornerCube | None = None
    inclinometer_offset_arcsec: Magnitude | None = Field(
        None, description="zero offset per axis, one per campaign, levels every shot"
    )
    inclinometer_drift_arcsec_per_stop: Magnitude | None = Field(
        None, description="random-walk step of the offset per parent stop"
    )
    inclinometer_reading_arcsec: LevellingReading | None = Field(
        None, description="noise of the one attitude reading each stop's shots are all levelled with"
    )


class LogSettings(StrictModel):
    format_version: Literal[1, 2] = 2
    # levelled: azimuth/elevation in the tilt-compensated frame of the stop (format 1);
    # instrument: in the stop's body frame, roll/pitch of stations.csv are attitude readings.
    shot_frame: ShotFrame = "levelled"
    total_station: TotalStationConfig = Field(default_factory=TotalStationConfig)
    attitude: AttitudeSensorConfig = Field(default_factory=AttitudeSensorConfig)
    tests: TestSettings = Field(default_factory=TestSettings)
    error_budget: ErrorBudget | None = None
    crs: str = Field(
        "",
        description="the control's projected coordinate reference system (EPSG:32633, a PROJ string, WKT): "
        "the log's ground measurements are reduced to its grid by cpsgraph solve and map (cpsgraph.campaign.crs); "
        "empty: a local ENU frame",
    )
    control_yaw: ControlYaw = Field(
        "true_north",
        description="with a crs: control yaws counted from true east (true_north: turned by the convergence) "
        "or from grid east (grid_north: kept)",
    )


def version_1_settings() -> LogSettings:
    """What a log folder without ``log.yaml`` means."""
    return LogSettings(format_version=1)


def read_settings(root: Path) -> LogSettings:
    path = root / SETTINGS_FILE
    if not path.is_file():
        return version_1_settings()
    try:
        return validate_config(read_yaml(path), LogSettings, str(path))
    except ConfigError as exc:
        raise LogFormatError(str(exc)) from None


def settings_document(settings: LogSettings) -> dict:
    """The mapping written to ``log.yaml`` (only what differs from the defaults, plus the version)."""
    return {"format_version": settings.format_version, **settings.model_dump(exclude_defaults=True)}
