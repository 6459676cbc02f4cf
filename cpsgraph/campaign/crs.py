"""A campaign in a projected coordinate reference system (``campaign.yaml`` or ``log.yaml`` ``crs: EPSG:32633``).

What the instruments measure is on the ground: slope and horizontal distances, odometry, and (when the
control gives a stop's yaw) an orientation counted from true east, the network's north.  A projected
grid (UTM, a national grid) is conformal but not true to scale: at a point a ground distance becomes
``k`` times longer on the grid (the *point scale factor*: 0.9996 on a UTM zone's central meridian, 400
ppm short, 12 cm over 300 m; 1.0004 at its edges) and true north is turned from grid north by the
*meridian convergence* ``gamma`` (up to 3 degrees in UTM).  So a campaign whose control is given in a
CRS is reduced to the grid before the solve, and everything downstream (the solve, the poses, the map,
every output) is in the CRS's coordinates:

* horizontal components of every shot (range x cos(elevation); a shot's elevation accordingly, with
  or without its range: tan(el_grid) = tan(el) / k), horizontal distances, odometry and
  the scans' horizontal extent (:func:`cpsgraph.mapping.stream.stream_campaign_map` ``horizontal_scale``) are
  multiplied by ``k``; vertical components (heights, range x sin(elevation)) are kept;
* a control yaw (counted from true east: ``campaign.yaml`` ``control_yaw: true_north``, the default) is
  turned by ``gamma`` to be counted from grid east (``control_yaw: grid_north``: already counted from
  grid east, kept); shot azimuths are relative to their stop's yaw and odometry's yaw change is
  relative, so they are kept;
* control coordinates, approximate coordinates and sigmas are the CRS's and kept (sigmas of distances
  are scaled with them);
* shots in the instrument frame (``shot_frame: instrument``) are reduced the same way in their stop's
  body frame, whose "horizontal" is tilted by the stop's roll and pitch: an error of (k - 1) x tilt^2,
  estimated 0.1 ppm of a shot at 400 ppm and 1 degree of tilt.

``k`` and ``gamma`` are evaluated once, at the control's centroid, with pyproj
(``Proj(crs).get_factors(lon, lat)``: ``k`` = the square root of its areal scale, exact for a conformal
projection; ``gamma`` = its ``meridian_convergence``, the angle from grid north to true north,
counter-clockwise positive: measured against the projection's own finite differences in
``tests/test_coordinates.py``).  One factor for the whole campaign is what a surveyor's "combined
factor" does; its error grows with the distance from the centroid: the scale factor changes by
``x / R^2`` per metre at ``x`` metres from a transverse Mercator's central meridian (estimated: 8 ppm
per km at a UTM zone's edge, 0.4 mm over a 300 m campaign centred on its control), negligible near the
centre.  Not applied: the height reduction (ground to ellipsoid, ``R / (R + h)``: 16 ppm per 100 m of
height, so the ground distances are taken as they are at the ellipsoid) and the curvature of the
Earth's level surfaces (the estimator's world is flat).  A campaign without ``crs`` keeps today's
local ENU frame exactly (no factor, no rotation).

The CRS may be named in ``campaign.yaml`` (``cpsgraph map``) or in the log's ``log.yaml`` (``cpsgraph
solve LOG`` and ``cpsgraph map``): :func:`reduce_to_crs` is the one path for both, and two files naming
different CRSs (or different ``control_yaw``) are one error.  :func:`cpsgraph.campaign.log.read_log`
itself never reduces: what it returns is the log as measured (``cpsgraph export gama`` writes that).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.campaign.settings import SETTINGS_FILE
from cpsgraph.errors import ConfigError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GridReduction:
    """How a campaign's ground measurements are reduced to its CRS's grid (module docstring)."""

    crs: str  # as the campaign names it, e.g. "EPSG:32633"
    crs_name: str  # pyproj's name, e.g. "WGS 84 / UTM zone 33N"
    wkt: str  # OGC WKT 2 of the CRS (stored in map.laz and map.e57)
    easting_m: float  # where k and gamma were evaluated: the control's centroid (grid x, y)
    northing_m: float
    lon_deg: float
    lat_deg: float
    scale_factor: float  # k: grid distance / ground distance
    convergence_rad: float  # gamma: from grid north to true north, counter-clockwise positive

    def summary(self) -> dict[str, Any]:
        """The figures ``summary.json`` reports under ``crs``."""
        return {
            "crs": self.crs,
            "name": self.crs_name,
            "evaluated_at_xy_m": [self.easting_m, self.northing_m],
            "lon_lat_deg": [self.lon_deg, self.lat_deg],
            "scale_factor": self.scale_factor,
            "scale_ppm": (self.scale_factor - 1.0) * 1e6,
            "convergence_rad": self.convergence_rad,
        }


def resolve_crs(text: str, source: str) -> Any:
    """``text`` (``EPSG:32633``, a PROJ string, WKT) as a projected ``pyproj.CRS``; anything else is one
    :class:`ConfigError` line naming ``source``."""
    try:
        import pyproj
    except ImportError:  # pragma: no cover - pyproj is a dependency
        raise ConfigError(f"{source} {text!r} needs pyproj (pip install pyproj)") from None
    try:
        crs = pyproj.CRS.from_user_input(text)
    except pyproj.exceptions.CRSError as exc:
        raise ConfigError(f"{source} {text!r} is not a coordinate reference system pyproj knows ({exc})") from None
    if not crs.is_projected:
        raise ConfigError(
            f"{source} {text!r} ({crs.name}) is not a projected CRS: campaign coordinates are metres "
            "east, north, up (a UTM zone, a national grid)"
        )
    axis_units = {axis.unit_name for axis in crs.axis_info[:2]}
    if axis_units - {"metre"}:
        raise ConfigError(f"{source} {text!r} ({crs.name}) has axes in {', '.join(sorted(axis_units))}, not metres")
    return crs


def grid_factors(crs: Any, easting_m: float, northing_m: float) -> tuple[float, float, float, float]:
    """``(k, gamma_rad, lon_deg, lat_deg)`` at a grid point: point scale factor and meridian convergence
    (pyproj ``Proj.get_factors``, see the module docstring)."""
    import pyproj

    proj = pyproj.Proj(crs)
    lon_deg, lat_deg = proj(easting_m, northing_m, inverse=True)
    factors = proj.get_factors(lon_deg, lat_deg)
    k = math.sqrt(factors.areal_scale)
    gamma_rad = math.radians(factors.meridian_convergence) + 0.0  # + 0.0: no -0.0 on a central meridian
    if not (math.isfinite(k) and math.isfinite(gamma_rad) and k > 0.0):
        raise ConfigError(f"{crs.name}: no scale factor at E {easting_m:.3f}, N {northing_m:.3f} (outside the CRS?)")
    return k, gamma_rad, float(lon_deg), float(lat_deg)


def grid_reduction(crs_text: str, log: CampaignLog, source: str) -> GridReduction:
    """The reduction of ``log`` to ``crs_text``'s grid, evaluated at the control's centroid."""
    crs = resolve_crs(crs_text, source)
    if not log.control:
        raise ConfigError(f"{source} {crs_text!r} needs control coordinates in it ({log.source}/control.csv)")
    centre = np.mean([entry.xyz_m[:2] for entry in log.control.values()], axis=0)
    k, gamma_rad, lon_deg, lat_deg = grid_factors(crs, float(centre[0]), float(centre[1]))
    if abs(k - 1.0) > 0.01:  # 1 %: no surveying grid is that far from true scale
        raise ConfigError(
            f"{source} {crs_text!r}: scale factor {k:.6f} at the control (E {centre[0]:.3f}, N {centre[1]:.3f}): "
            "is the control in this CRS?"
        )
    return GridReduction(
        crs_text, crs.name, crs.to_wkt(), float(centre[0]), float(centre[1]), lon_deg, lat_deg, k, gamma_rad
    )


def reduce_to_crs(
    log: CampaignLog,
    campaign_crs: str = "",
    campaign_control_yaw: str | None = None,
    campaign_source: str = "campaign.yaml",
) -> tuple[CampaignLog, GridReduction | None]:
    """``log`` reduced to the grid of the CRS that ``campaign.yaml`` (``campaign_crs``, named by
    ``campaign_source``) or the log's own ``log.yaml`` names, with the reduction; ``(log, None)`` when
    neither names one.  ``campaign_control_yaw``: None when ``campaign.yaml`` does not give it."""
    settings = log.settings
    log_source = str(Path(log.source) / SETTINGS_FILE)
    log_yaw = settings.control_yaw if "control_yaw" in settings.model_fields_set else None
    given = ((campaign_crs, campaign_control_yaw, campaign_source), (settings.crs, log_yaw, log_source))
    named = [(text, yaw, source) for text, yaw, source in given if text]
    if not named:
        return log, None
    if len(named) == 2:
        _same_crs(named[0], named[1])
    crs_text, _, source = named[0]
    control_yaw = next((yaw for _, yaw, _ in named if yaw is not None), "true_north")
    grid = grid_reduction(crs_text, log, f"{source}: crs")
    logger.info(
        "%s: %s, scale factor %.8f (%+.1f ppm), convergence %.6f deg at the control",
        source,
        grid.crs_name,
        grid.scale_factor,
        (grid.scale_factor - 1.0) * 1e6,
        math.degrees(grid.convergence_rad),
    )
    return reduce_log_to_grid(log, grid, control_yaw), grid


def _same_crs(campaign: tuple[str, str | None, str], log: tuple[str, str | None, str]) -> None:
    """``campaign.yaml`` and ``log.yaml`` both name a CRS: the same one, with the same control yaw."""
    (text_a, yaw_a, source_a), (text_b, yaw_b, source_b) = campaign, log
    crs_a, crs_b = resolve_crs(text_a, f"{source_a}: crs"), resolve_crs(text_b, f"{source_b}: crs")
    if crs_a != crs_b:
        raise ConfigError(
            f"{source_a}: crs {text_a!r} ({crs_a.name}) and {source_b}: crs {text_b!r} ({crs_b.name}) name different "
            "coordinate reference systems: name the control's CRS in one of them (or the same in both)"
        )
    if yaw_a is not None and yaw_b is not None and yaw_a != yaw_b:
        raise ConfigError(
            f"{source_a}: control_yaw {yaw_a} and {source_b}: control_yaw {yaw_b} differ: give it in one of them"
        )


def reduce_log_to_grid(log: CampaignLog, reduction: GridReduction, control_yaw: str = "true_north") -> CampaignLog:
    """``log`` with its ground measurements reduced to the grid (module docstring).

    ``control_yaw``: ``"true_north"`` (the control's yaws are counted from true east: turned by the
    convergence) or ``"grid_north"`` (already counted from grid east, e.g. from a backsight on grid
    control: kept)."""
    turn_rad = reduction.convergence_rad if control_yaw == "true_north" else 0.0
    k = reduction.scale_factor
    rae, sigmas = reduce_shots_to_grid(log.shots_rae, log.shot_sigmas_rae, reduction)
    control = {
        name: entry if entry.yaw_rad is None else replace(entry, yaw_rad=_wrap(entry.yaw_rad + turn_rad))
        for name, entry in log.control.items()
    }
    odometry = [(a, b, k * forward_m, k * left_m, dyaw) for a, b, forward_m, left_m, dyaw in log.odometry]
    # a part that is a length (the horizontal distance) is a grid length times k, its sigma too; a part
    # that is an angle is not changed by the scale
    parts = {
        name: k * np.asarray(part, dtype=np.float64) if kinds.BY_NAME[name].is_length else part
        for name, part in log.shot_parts.items()
    }
    return replace(
        log,
        shots_rae=rae,
        shot_sigmas_rae=sigmas,
        control=control,
        odometry=odometry,
        shot_parts=parts,
        settings=log.settings.model_copy(update={"crs": ""}),  # reduced: written out, it is not reduced again
    )


def reduce_shots_to_grid(
    shots_rae: np.ndarray, sigmas_rae: np.ndarray, reduction: GridReduction
) -> tuple[np.ndarray, np.ndarray]:
    """Shots (n, 3) (range, azimuth, elevation) as measured on the ground and their sigmas, reduced to
    the grid: the one reduction of a shot, for a whole log (:func:`reduce_log_to_grid`) and for one shot
    as it arrives (``cpsgraph live``).  The azimuth is kept (the convergence turns the control's yaws)."""
    k = reduction.scale_factor
    rae = np.array(shots_rae, dtype=np.float64, copy=True).reshape(-1, 3)
    sigmas = np.array(sigmas_rae, dtype=np.float64, copy=True).reshape(-1, 3)
    r, el = rae[:, 0].copy(), rae[:, 2].copy()
    # an elevation (with or without its range) is the grid's: tan(el_grid) = tan(el) / k
    has_el = kinds.measured(el)
    rae[has_el, 2] = np.arctan2(np.sin(el[has_el]), k * np.cos(el[has_el]))
    both = kinds.measured(r) & has_el
    rae[both, 0] = r[both] * np.hypot(k * np.cos(el[both]), np.sin(el[both]))
    # a slope distance without an elevation: its split is unknown, it is scaled whole (an error of
    # (k - 1) sin^2(elevation) of it: 4e-4 x 0.03 at 10 degrees, 0.01 mm at 100 m)
    alone = kinds.measured(r) & ~has_el
    rae[alone, 0] = k * r[alone]
    sigmas[:, 0] = k * sigmas[:, 0]
    return rae, sigmas


def _wrap(angle_rad: float) -> float:
    """An angle in (-pi, pi]."""
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped
