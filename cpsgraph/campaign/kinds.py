"""The observation kinds a shot can measure: one entry per kind, every fact about it in one place.

A shot of the log measures some of range, azimuth, elevation and horizontal distance (NaN: not
measured).  Everything that used to be repeated per kind -- its name in observations.csv, its unit,
whether it is a length, whether it depends on the instrument/target heights, its shots.csv columns,
where its default sigma comes from, how it reads from and writes to gama-local (its codec in
``cpsgraph.campaign.gama_kinds``) -- is read from :data:`KINDS`.  The
measurement functions (a GTSAM pose, hence the estimation layer) are in
``cpsgraph.estimation.kinds``, keyed by the same names.

Adding a kind: an entry here (``field`` / ``sigma_field`` name the log's arrays) and its
measurement function in ``cpsgraph.estimation.kinds``; ``tests/test_kinds.py`` runs its checks
over every entry.

Observations beside the shots -- height differences, azimuths, GNSS vectors, observed coordinates,
on points alone -- are :data:`TIE_KINDS` (their parts are components of observations.csv too); the
log holds them as ties (``cpsgraph.campaign.ties``, ``ties.csv``), their models and factors are
``cpsgraph.estimation.ties``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from cpsgraph.campaign import gama_kinds
from cpsgraph.campaign.gama_kinds import ShotGama, TieGama
from cpsgraph.geometry import FloatArray

if TYPE_CHECKING:  # the log imports this module for its facts; only type hints go the other way
    from cpsgraph.campaign.log import CampaignLog


# The value the log holds where a shot did not measure a kind (an empty shots.csv cell).  What reads
# it as "not measured" is :func:`measured` / :func:`is_measured`, here only.
NOT_MEASURED = math.nan


def measured(values: ArrayLike) -> np.ndarray:
    """Where ``values`` (a kind's values or sigmas, any shape: a shot's row, (N, 3) shots_rae) were
    measured: not :data:`NOT_MEASURED`."""
    return ~np.isnan(np.asarray(values, float))


def is_measured(value: float) -> bool:
    """:func:`measured` of one value (a Python float: no numpy call on the per-shot paths)."""
    return not math.isnan(value)


@dataclass(frozen=True)
class Kind:
    """One observation kind of a shot."""

    name: str  # the component's name in observations.csv, report.html and summary.json
    index: int  # its column in :func:`measured_values` / :func:`measured_mask` (registry order)
    unit: str  # SI unit of the log's value: "m" or "rad"
    is_length: bool  # a distance (reported in mm; a prism constant or an EDM scale acts on it)
    depends_on_heights: bool  # changes with the instrument height above a mark or the target height
    log_column: str  # shots.csv column of the measured value
    sigma_column: str  # shots.csv column of its sigma
    default_sigma: str  # where an empty sigma cell takes its value (log.yaml total_station / datasheet)
    gama: ShotGama  # how it reads from and writes to a gama-local <obs> (its element, units)
    field: str  # the CampaignLog array holding its values (NaN: not measured) ...
    sigma_field: str  # ... and its sigmas
    column: int | None  # the column in those arrays when they hold several kinds ((N, 3) shots_rae)
    # the same value measured from either end (a distance between the marks): an importer may keep it as
    # the reverse shot of a setup at the target (a stop whose directions were all left out)
    reversible: bool = False

    @property
    def gama_elements(self) -> tuple[str, ...]:
        """The gama-local element(s) it is read from."""
        return self.gama.elements

    @property
    def report_scale(self) -> tuple[float, str]:
        """Factor and unit the report shows residuals, sigmas and MDBs in (mm for a length, mrad for
        an angle: both 1e-3 of the SI unit)."""
        return (1000.0, "mm") if self.is_length else (1000.0, "mrad")

    def _read(self, log: CampaignLog, name: str) -> FloatArray:
        array = np.asarray(getattr(log, name), float)
        return array if self.column is None else array.reshape(log.n_shots, -1)[:, self.column]

    def values(self, log: CampaignLog) -> FloatArray:
        """(N,) the measured value of every shot, NaN where not measured."""
        return self._read(log, self.field)

    def sigmas(self, log: CampaignLog) -> FloatArray:
        """(N,) its sigma (NaN where not measured)."""
        return self._read(log, self.sigma_field)

    def with_value(self, log: CampaignLog, shot: int, value: float) -> CampaignLog:
        """A copy of ``log`` whose shot ``shot`` measured ``value`` of this kind (a bias, a blunder)."""
        array = np.array(getattr(log, self.field), float)
        if self.column is None:
            array[shot] = value
        else:
            array[shot, self.column] = value
        return replace(log, **{self.field: array})


KINDS: tuple[Kind, ...] = (
    Kind(
        "range",
        0,
        "m",
        True,
        True,  # a slope distance between the instrument's axis and the prism: both heights enter
        "range_m",
        "sigma_range_m",
        "total_station sigma_range_constant_m + sigma_range_ppm x range",
        gama_kinds.SLOPE_DISTANCE,
        "shots_rae",
        "shot_sigmas_rae",
        0,
        reversible=True,
    ),
    Kind(
        "azimuth",
        1,
        "rad",
        False,
        False,  # a horizontal angle: the same at any height on the vertical through a point
        "azimuth_rad",
        "sigma_azimuth_rad",
        "total_station sigma_azimuth_arcsec",
        gama_kinds.DIRECTION,  # exported as <azimuth> from a stop whose yaw is fixed
        "shots_rae",
        "shot_sigmas_rae",
        1,
    ),
    Kind(
        "elevation",
        2,
        "rad",
        False,
        True,  # up from the instrument's horizon to the prism: both heights enter
        "elevation_rad",
        "sigma_elevation_rad",
        "total_station sigma_elevation_arcsec",
        gama_kinds.ZENITH_ANGLE,
        "shots_rae",
        "shot_sigmas_rae",
        2,
    ),
    Kind(
        "hdistance",
        3,
        "m",
        True,
        False,  # the world-horizontal length of the offset: the heights move along the vertical
        "hdist_m",
        "sigma_hdist_m",
        "total_station sigma of a range of that length",
        gama_kinds.HORIZONTAL_DISTANCE,
        "shot_hdist_m",
        "shot_sigma_hdist_m",
        None,
        reversible=True,
    ),
)
NAMES: tuple[str, ...] = tuple(k.name for k in KINDS)
BY_NAME: dict[str, Kind] = {k.name: k for k in KINDS}
# The three components of the instrument's polar shot, in the order of ``CampaignLog.shots_rae``.
SHOT_RAE: tuple[Kind, ...] = KINDS[:3]
HDISTANCE = BY_NAME["hdistance"]
# gama-local element -> the kind it is read as (cpsgraph/campaign/gama.py)
BY_GAMA_ELEMENT: dict[str, Kind] = {e: k for k in KINDS for e in k.gama_elements}
assert all(k.index == i for i, k in enumerate(KINDS)), "a kind's index is its place in KINDS"


def kind(name: str) -> Kind | TieKind:
    """The entry of a component name (observations.csv): a shot kind, else the tie kind the part
    belongs to (its unit and report scale); KeyError for a name no kind has."""
    return BY_NAME[name] if name in BY_NAME else TIE_PARTS[name][0]


def index_of(name: str) -> int:
    """Column of a component name in :func:`measured_values` (the ``(shot, component)`` pairs of the QC)."""
    return BY_NAME[name].index


def measured_values(log: CampaignLog) -> FloatArray:
    """(N, len(KINDS)) every kind's measured value, NaN where the shot did not measure it."""
    return np.column_stack([k.values(log) for k in KINDS]) if log.n_shots else np.zeros((0, len(KINDS)))


def measured_sigmas(log: CampaignLog) -> FloatArray:
    """(N, len(KINDS)) every kind's sigma, in the order of :func:`measured_values`."""
    return np.column_stack([k.sigmas(log) for k in KINDS]) if log.n_shots else np.zeros((0, len(KINDS)))


def measured_mask(log: CampaignLog) -> np.ndarray:
    """(N, len(KINDS)) bool: which kinds each shot measured."""
    return measured(measured_values(log))


def measured_kinds(log: CampaignLog, shot: int) -> list[int]:
    """Indices of the kinds shot ``shot`` measured."""
    return [k.index for k in KINDS if is_measured(k.values(log)[shot])]


# -- observations beside the shots: ties between points, of one point, or correlated sets -----------


@dataclass(frozen=True)
class TieKind:
    """An observation kind on points alone (no stop, no orientation unknown): a levelled height
    difference, an azimuth, a GNSS vector, an observed coordinate.  Each of its ``parts`` is one
    scalar observation (one ``ties.csv`` row, one component of observations.csv and the QC)."""

    name: str
    parts: tuple[str, ...]  # component names in observations.csv, one per axis it measures
    unit: str  # SI unit of each part's value: "m" or "rad"
    n_points: int  # 2: from -> to; 1: of one point (``to`` empty)
    gama: TieGama | None  # how it reads from and writes to gama-local (None: no gama-local counterpart)
    depends_on_heights: bool = False  # between the marks themselves: no instrument or target height
    # per part, the coordinates of its points it determines ("xy", "z"; an importer's check that
    # something determines a point: gama.py)
    determines: tuple[str, ...] = ()

    @property
    def is_length(self) -> bool:
        return self.unit == "m"

    @property
    def report_scale(self) -> tuple[float, str]:
        return (1000.0, "mm") if self.is_length else (1000.0, "mrad")


TIE_KINDS: tuple[TieKind, ...] = (
    # z_to - z_from (levelling)
    TieKind("height_difference", ("height_difference",), "m", 2, gama_kinds.HEIGHT_DIFFERENCES, determines=("z",)),
    # clockwise from grid north (world +y), no orientation
    TieKind("azimuth", ("azimuth",), "rad", 2, gama_kinds.AZIMUTH, determines=("xy",)),
    # p_to - p_from, world axes
    TieKind("vector", ("vector_x", "vector_y", "vector_z"), "m", 2, gama_kinds.VECTORS, determines=("xy", "xy", "z")),
    # p itself
    TieKind(
        "coordinate",
        ("coordinate_x", "coordinate_y", "coordinate_z"),
        "m",
        1,
        gama_kinds.COORDINATES,
        determines=("xy", "xy", "z"),
    ),
)
TIE_KIND_BY_NAME: dict[str, TieKind] = {k.name: k for k in TIE_KINDS}
# component name -> (its kind, the axis it measures: 0 x, 1 y, 2 z; 0 for the scalar kinds)
TIE_PARTS: dict[str, tuple[TieKind, int]] = {p: (k, a) for k in TIE_KINDS for a, p in enumerate(k.parts)}
TIE_PART_NAMES: tuple[str, ...] = tuple(TIE_PARTS)
