"""Physical error sources of a CPS campaign beyond the datasheet's white noise (simulated world only).

Every model names its source; a magnitude that no document gives is marked *assumed* and is a
config value, never a constant fitted to the paper's figures.

Total station and prisms (the parent's TOPCON AP-L1 shooting the children's corner cubes):

* **EDM additive constant** (``edm.additive_constant_sigma_m``): the zero error of instrument +
  reflector, one value per campaign.  Rüeger, *Electronic Distance Measurement* (Springer, 4th ed.
  1996), ch. 7: the additive constant is calibrated to ~1 mm on a baseline and drifts by a few mm.
* **EDM cyclic error** (``edm.cyclic_amplitude_m``, ``edm.cyclic_period_m``): a phase-measuring EDM
  errs periodically with the range, period = half the fine modulation wavelength (Rüeger ch. 7.3),
  ``A sin(2 pi r / period + phase)``, phase one value per campaign.  Amplitudes of 1-3 mm were common
  in instruments of the AP-L1's generation; the 10 m period (a 15 MHz fine frequency) is *assumed*.
  The AP-L1's datasheet (paper Table 1) gives 4-400 m and +-(3 mm + 2 ppm): below 10 m to a prism
  the EDM is neither worse nor better than that, so there is NO extra short-range distance noise
  here (the paper's "short distances tend to contain large distance errors" is written about the
  LMS200 of its Table 2, see :mod:`cpsgraph.sim.scan`).
* **Corner-cube prism** (``prism``): a solid corner cube of glass index ``n`` and depth ``t`` (front
  face to vertex) turning about a pivot at depth ``e`` behind its front face, seen at incidence
  ``alpha`` between its axis and the line of sight.  The EDM's optical path gives the range offset
  ``dr(alpha) = t sqrt(n^2 - sin^2 alpha) - e cos alpha`` (Rüeger ch. 8, reflector tilt; the
  instrument subtracts the dialled prism constant ``n t - e``, exact only at ``alpha = 0``), and the
  telescope sights the apparent vertex on the prism axis at depth ``t cos alpha / sqrt(n^2 - sin^2
  alpha)`` behind the front face (refraction at the front face), off the pivot by a vector that
  turns with the viewing direction.  Both are systematic: they repeat whenever the geometry repeats.
  The prism is aimed once per child stop at the parent stops that will shoot it (the bisector of
  their directions, ``aim_sigma_deg`` of aiming error per stop, *assumed*), and its pivot sits off
  the child's reference point by ``eccentricity_sigma_m`` (one body-frame vector per prism, fixed
  for the campaign, *assumed* mechanical tolerance); each prism's dialled constant is wrong by
  ``constant_error_sigma_m`` (one value per prism; manufacturers quote +-1 mm).  Glass: BK7,
  ``n = 1.517``; ``t = 47.5 mm``, ``e = 42 mm`` reproduce the -30 mm constant of TOPCON's standard
  prisms.
  **Landmarks** (fixed prisms at known marks, back-projection) are the same corner cubes, installed
  once for the campaign: each is aimed at the bisector of the route stops that can shoot it (in
  range and sight; ``aim: first_shooter``: the first of them) with the same ``aim_sigma_deg`` (one
  draw per landmark), its pivot off the surveyed mark by a world-frame eccentricity vector and its
  dialled constant wrong by ``constant_error_sigma_m``.  A fixed prism is never turned: a stop that
  sees it more than ``max_incidence_deg`` off its axis gets no return and does not shoot it.  Its
  draws come from their own random stream, so adding landmarks moves no other draw.
* **360-degree prism at a landmark** (``LandmarkConfig.reflector: prism_360``, ``prism_360``): a ring
  of corner cubes (Leica GRZ122 class) that returns from every horizontal direction, so a landmark
  beside a route serves the stops before and after it (a single corner cube, 60 deg either side of
  its axis, cannot).  The point it returns is off the ring's centre by up to the maker's *centring
  accuracy* (Leica's user manuals list GRZ122 2.0 mm, GRZ4 5.0 mm, GPR1 circular prism 1.0 mm), and
  that deviation repeats with the facet facing the instrument: modelled as a horizontal vector of
  length ``centring_m`` that turns once per facet (``facets`` = 6, period 60 deg of the viewing
  direction), ``centring_m cos(6 (theta - phi))`` along the sight line (range) and ``centring_m
  sin(6 (theta - phi))`` across it, with the ring's orientation ``phi`` uniform per landmark.  Its
  eccentricity and constant error are the corner cube's (``prism``).
* **Pointing** (``pointing.sigma_at_target_m``): centring the crosshair (or the automatic pointing)
  on the prism is a *linear* error at the target (Leica's ATR datasheets quote ~1 mm base pointing
  accuracy), so its angle grows as ``c / r`` at short range: 1 mm at 4 m is 52", ten times the
  AP-L1's 5" angle spec.  Random per shot.
* **Inclinometer offset and drift** (``inclinometer``): the attitude sensor's zero offset is one
  vector per campaign (its temperature coefficient and mounting: *assumed* 30" per axis for an
  MD900-T class sensor, whose white noise is the 36" of
  :class:`cpsgraph.sensors.attitude.AttitudeSensorConfig`), plus a random walk per parent stop
  (``drift_arcsec_per_stop``).  With ``levels_shots`` the instrument levels every shot with the
  measured tilt, so the offset tilts every sight line the same way in the body frame: heights drift
  in proportion to the distance (30" over 1 km = 0.15 m), which no white-noise model represents.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field

from cpsgraph.config import StrictModel
from cpsgraph.geometry import ARCSEC_TO_RAD, FloatArray
from cpsgraph.sensors.total_station import TotalStationConfig
from cpsgraph.sim.scan import ScannerEffectsConfig

BK7_INDEX = 1.517


class EdmConfig(StrictModel):
    """Systematic EDM errors to a prism (Rüeger 1996, ch. 7)."""

    additive_constant_sigma_m: float = Field(0.0, ge=0.0, description="1-sigma zero error, one value per campaign")
    cyclic_amplitude_m: float = Field(0.0, ge=0.0, description="cyclic (phase) error amplitude")
    cyclic_period_m: float = Field(10.0, gt=0.0, description="half the fine modulation wavelength (assumed 10 m)")


class PrismConfig(StrictModel):
    """Corner-cube geometry (Rüeger 1996, ch. 8) and the per-prism systematic errors."""

    tilt_effects: bool = Field(False, description="range and sighting offsets of a prism seen off its axis")
    glass_depth_m: float = Field(0.0475, gt=0.0, description="front face to vertex, t")
    refractive_index: float = Field(BK7_INDEX, gt=1.0)
    pivot_depth_m: float = Field(0.042, ge=0.0, description="pivot behind the front face, e (n t - e = 30 mm)")
    aim: Literal["bisector", "first_shooter"] = Field(
        "bisector",
        description="where a child aims its prism when it stops: the bisector of the stops that will shoot it, "
        "or the parent stop that shoots it first (then the later shots see it ever more obliquely)",
    )
    aim_sigma_deg: float = Field(
        0.0, ge=0.0, description="1-sigma aiming error of the prism, one per child stop (assumed)"
    )
    max_incidence_deg: float = Field(60.0, gt=0.0, le=90.0, description="beyond this a corner cube returns no signal")
    eccentricity_sigma_m: float = Field(0.0, ge=0.0, description="1-sigma per axis, one body-frame vector per prism")
    constant_error_sigma_m: float = Field(
        0.0, ge=0.0, description="1-sigma error of the dialled prism constant, one per prism"
    )


class Prism360Config(StrictModel):
    """A 360-degree prism (a ring of corner cubes) at a landmark: returns from every horizontal direction."""

    centring_m: float = Field(
        0.0, ge=0.0, description="deviation of the returned point from the ring's centre (Leica GRZ122: 2.0 mm)"
    )
    facets: int = Field(6, ge=1, description="corner cubes in the ring: the deviation repeats every 360/facets deg")


class PointingConfig(StrictModel):
    sigma_at_target_m: float = Field(0.0, ge=0.0, description="linear pointing error at the prism: angle sigma c / r")


class InclinometerConfig(StrictModel):
    levels_shots: bool = Field(
        False, description="the instrument levels each shot with the MEASURED tilt (False: perfect)"
    )
    offset_sigma_arcsec: float = Field(
        0.0, ge=0.0, description="1-sigma zero offset per axis, one per campaign (assumed)"
    )
    drift_arcsec_per_stop: float = Field(
        0.0, ge=0.0, description="random-walk step of the offset per parent stop (assumed)"
    )


class ErrorSourcesConfig(StrictModel):
    """Error sources beyond the datasheet's white noise; all off by default (pure instrument noise)."""

    edm: EdmConfig = Field(default_factory=EdmConfig)
    prism: PrismConfig = Field(default_factory=PrismConfig)
    prism_360: Prism360Config = Field(
        default_factory=Prism360Config, description="landmarks with reflector: prism_360 (children keep corner cubes)"
    )
    pointing: PointingConfig = Field(default_factory=PointingConfig)
    inclinometer: InclinometerConfig = Field(default_factory=InclinometerConfig)
    scanner: ScannerEffectsConfig = Field(
        default_factory=ScannerEffectsConfig, description="LMS200 + yaw table (map accuracy only)"
    )
    logged_sigmas: Literal["datasheet", "datasheet+random"] = Field(
        "datasheet+random",
        description="shot sigmas written to the log: the AP-L1's datasheet, or with the RANDOM sources' 1-sigma "
        "(pointing c/r, tilt noise of measured-tilt levelling) added; systematic sources are never in them",
    )
    range_guard_m: float = Field(
        0.015,
        ge=0.0,
        description="child stops keep their true ranges this far inside 4-400 m, "
        "beyond the margin the enabled errors need (range_margin_m)",
    )

    def any_enabled(self) -> bool:
        return bool(
            self.edm.additive_constant_sigma_m
            or self.edm.cyclic_amplitude_m
            or self.prism.tilt_effects
            or self.prism.eccentricity_sigma_m
            or self.prism.constant_error_sigma_m
            or self.prism_360.centring_m
            or self.pointing.sigma_at_target_m
            or self.inclinometer.levels_shots
        )

    def range_margin_m(self, sigma_range_at_min_m: float) -> float:
        """How far inside 4-400 m a child stop's true range must be so that no MEASURED range leaves it.

        5 sigma of the white range noise and 3 sigma of every systematic range term, plus the
        cyclic amplitude and the largest corner-cube offset: the operator keeps the robots that far
        inside the instrument's limits (the simulator then never has to drop a shot).
        """
        p = self.prism
        systematic = 3.0 * (
            self.edm.additive_constant_sigma_m + p.constant_error_sigma_m + np.sqrt(3.0) * p.eccentricity_sigma_m
        )
        tilt = 0.0
        if p.tilt_effects:
            alphas = np.deg2rad(np.linspace(0.0, p.max_incidence_deg, 31))
            tilt = float(max(0.0, -np.min(prism_range_offset_m(alphas, p))))  # only a shortening threatens 4 m
        return self.range_guard_m + 5.0 * sigma_range_at_min_m + systematic + self.edm.cyclic_amplitude_m + tilt


def measurable(range_m: FloatArray, ts: TotalStationConfig, errors: ErrorSourcesConfig) -> np.ndarray:
    """Where a child stop may stand: true ranges the margin of :meth:`range_margin_m` inside 4-400 m."""
    margin = errors.range_margin_m(float(ts.sigma_range_m(ts.min_range_m)))
    r = np.asarray(range_m, float)
    return (r >= ts.min_range_m + margin) & (r <= ts.max_range_m - margin)


# --------------------------------------------------------------------------- corner cube physics


def prism_range_offset_m(incidence_rad: FloatArray | float, config: PrismConfig) -> FloatArray:
    """Range error of a tilted corner cube after the dialled constant ``n t - e``: 0 at normal incidence."""
    n, t, e = config.refractive_index, config.glass_depth_m, config.pivot_depth_m
    s = np.sin(incidence_rad)
    return t * np.sqrt(n**2 - s**2) - e * np.cos(incidence_rad) - (n * t - e)


def prism_sighting_depth_m(incidence_rad: FloatArray | float, config: PrismConfig) -> FloatArray:
    """Depth behind the front face of the apparent vertex the telescope sights (t / n at normal incidence)."""
    n, t = config.refractive_index, config.glass_depth_m
    return t * np.cos(incidence_rad) / np.sqrt(n**2 - np.sin(incidence_rad) ** 2)


# --------------------------------------------------------------------------- one campaign's draw


@dataclass
class PrismState:
    eccentricity_body_m: FloatArray  # pivot minus the child's reference point, child body frame
    constant_error_m: float


@dataclass
class LandmarkPrism:
    """A fixed prism at a landmark, installed once (the truth a calibration would have to find)."""

    pivot_world: FloatArray  # surveyed mark + eccentricity (world frame: the installation does not move)
    axis_world: FloatArray | None  # corner cube: unit, horizontal; a 360-degree prism: None
    constant_error_m: float
    aim_error_rad: float
    ring_phase_rad: float | None = None  # a 360-degree prism: the ring's orientation phi; None: a corner cube


def install_landmark_prisms(
    marks_world: dict[str, FloatArray],
    viewers_world: dict[str, list[FloatArray]],
    prism: PrismConfig,
    rng: np.random.Generator,
    scale: float = 1.0,
    ring: set[str] | frozenset[str] = frozenset(),
) -> dict[str, LandmarkPrism]:
    """Eccentricity, constant error and aim of every landmark's prism (``scale`` 0: a noise-free world).

    ``viewers_world``: per landmark, the instrument positions (route order) that can shoot it; a
    corner cube is aimed at their bisector (or the first of them).  ``ring``: the landmarks that
    carry a 360-degree prism instead (no axis; a ring orientation, drawn after all the other values
    so that the corner cubes' draws stay those of before).  Every value is drawn whatever its
    sigma, in the marks' order, so switching one source leaves the others' draws unchanged.
    """
    installed = {}
    for name, mark in marks_world.items():
        eccentricity = prism.eccentricity_sigma_m * rng.standard_normal(3)
        constant = prism.constant_error_sigma_m * rng.standard_normal()
        aim_error = np.deg2rad(prism.aim_sigma_deg) * rng.standard_normal()
        pivot = np.asarray(mark, float) + scale * eccentricity
        viewers = viewers_world.get(name) or [pivot + np.array([1.0, 0.0, 0.0])]  # never shot: any axis
        aimed_at = viewers if prism.aim == "bisector" else viewers[:1]
        axis = prism_axis_world(pivot, aimed_at, float(scale * aim_error))
        installed[name] = LandmarkPrism(pivot, axis, float(scale * constant), float(scale * aim_error))
    for name, phase in zip(marks_world, rng.uniform(0.0, 2 * np.pi, len(marks_world)), strict=True):
        if name in ring:
            lm = installed[name]
            installed[name] = LandmarkPrism(lm.pivot_world, None, lm.constant_error_m, 0.0, float(phase))
    return installed


@dataclass
class CampaignErrors:
    """The systematic errors of one campaign, drawn once (what a calibration would have to find)."""

    config: ErrorSourcesConfig
    edm_constant_m: float
    edm_phase_rad: float
    tilt_offset_rad: FloatArray  # (roll, pitch) zero offset, current value (drifts per stop)
    prisms: dict[str, PrismState] = field(default_factory=dict)
    tilt_offset_history: dict[str, FloatArray] = field(default_factory=dict)  # parent stop -> offset used
    landmarks: dict[str, LandmarkPrism] = field(default_factory=dict)  # landmark name -> its installed prism

    @classmethod
    def draw(cls, config: ErrorSourcesConfig, children: list[str], rng: np.random.Generator) -> CampaignErrors:
        # Draw every value even when its sigma is 0 so that switching one source does not move the
        # random streams of the others (the one-at-a-time study compares like with like).
        edm_constant = config.edm.additive_constant_sigma_m * rng.standard_normal()
        phase = rng.uniform(0.0, 2 * np.pi)
        offset = config.inclinometer.offset_sigma_arcsec * ARCSEC_TO_RAD * rng.standard_normal(2)
        prisms = {}
        for name in children:
            ecc = config.prism.eccentricity_sigma_m * rng.standard_normal(3)
            prisms[name] = PrismState(ecc, config.prism.constant_error_sigma_m * rng.standard_normal())
        return cls(config, float(edm_constant), float(phase), offset, prisms)

    def edm_error_m(self, range_m: float) -> float:
        edm = self.config.edm
        cyclic = edm.cyclic_amplitude_m * np.sin(2 * np.pi * range_m / edm.cyclic_period_m + self.edm_phase_rad)
        return float(self.edm_constant_m + cyclic)

    def step_tilt_offset(self, station: str, rng: np.random.Generator) -> FloatArray:
        """The inclinometer offset at a new parent stop (random walk after the first)."""
        if self.tilt_offset_history:
            step = self.config.inclinometer.drift_arcsec_per_stop * ARCSEC_TO_RAD * rng.standard_normal(2)
            self.tilt_offset_rad = self.tilt_offset_rad + step
        else:
            rng.standard_normal(2)  # keep the streams aligned whether drift is on or off
        self.tilt_offset_history[station] = self.tilt_offset_rad.copy()
        return self.tilt_offset_rad


@dataclass(frozen=True)
class ApparentTarget:
    """What the instrument sees of a prism: the point it sights and the extra range it measures."""

    sight_point_world: FloatArray
    range_offset_m: float  # beyond the distance to the pivot
    incidence_rad: float
    pivot_world: FloatArray


def prism_axis_world(pivot_world: FloatArray, viewers_world: list[FloatArray], aim_error_rad: float) -> FloatArray:
    """Unit axis of a prism aimed at the bisector of the horizontal directions to its viewers."""
    headings = [np.arctan2(v[1] - pivot_world[1], v[0] - pivot_world[0]) for v in viewers_world]
    mean = np.angle(np.mean(np.exp(1j * np.array(headings)))) + aim_error_rad
    return np.array([np.cos(mean), np.sin(mean), 0.0])


def apparent_target(
    station_world: FloatArray,
    pivot_world: FloatArray,
    axis_world: FloatArray | None,
    prism: PrismConfig,
    constant_error_m: float,
) -> ApparentTarget:
    """The sighted point and range offset of a prism at ``pivot_world`` seen from ``station_world``.

    ``axis_world`` None: a point target (a landmark's surveyed mark, or tilt effects off).
    """
    if axis_world is None or not prism.tilt_effects:
        pivot = np.asarray(pivot_world, float)
        return ApparentTarget(pivot, constant_error_m, 0.0, pivot)
    to_station = station_world - pivot_world
    u = to_station / np.linalg.norm(to_station)
    alpha = float(np.arccos(np.clip(u @ axis_world, -1.0, 1.0)))
    front = pivot_world + prism.pivot_depth_m * axis_world
    sight = front - prism_sighting_depth_m(alpha, prism) * axis_world
    return ApparentTarget(sight, float(prism_range_offset_m(alpha, prism)) + constant_error_m, alpha, pivot_world)


def apparent_target_360(
    station_world: FloatArray,
    centre_world: FloatArray,
    ring_phase_rad: float,
    config: Prism360Config,
    constant_error_m: float,
) -> ApparentTarget:
    """What the instrument sees of a 360-degree prism: its centre moved by the facet's deviation.

    The deviation (length ``centring_m``) turns ``facets`` times per turn of the horizontal viewing
    direction theta: ``centring_m cos(k (theta - phi))`` is added to the range, ``centring_m sin(k
    (theta - phi))`` moves the sighted point across the sight line (horizontally).  Incidence 0: a
    ring returns from every horizontal direction.
    """
    centre = np.asarray(centre_world, float)
    to_station = np.asarray(station_world, float) - centre
    theta = float(np.arctan2(to_station[1], to_station[0]))
    facet = config.facets * (theta - ring_phase_rad)
    across = np.array([-np.sin(theta), np.cos(theta), 0.0])  # horizontal, perpendicular to the sight line
    sight = centre + config.centring_m * np.sin(facet) * across
    return ApparentTarget(sight, float(config.centring_m * np.cos(facet) + constant_error_m), 0.0, centre)


def random_budget_variances(shots_rae: FloatArray, errors: ErrorSourcesConfig, sigma_tilt_rad: float) -> FloatArray:
    """Per-shot (range, azimuth, elevation) variances of the RANDOM sources (first order).

    Pointing: a linear error c at the prism turns the line of sight by c / r (azimuth c / (r cos el)).
    Measured-tilt levelling: a tilt noise d turns it by d in elevation and d tan(el) in azimuth.
    """
    r, el = shots_rae[:, 0], shots_rae[:, 2]
    var = np.zeros((len(r), 3))
    c = errors.pointing.sigma_at_target_m
    if c > 0:
        var[:, 1] += (c / (r * np.cos(el))) ** 2
        var[:, 2] += (c / r) ** 2
    if errors.inclinometer.levels_shots:
        var[:, 2] += sigma_tilt_rad**2
        var[:, 1] += sigma_tilt_rad**2 * np.tan(el) ** 2
    return var
