"""The observation kinds a shot can measure: one entry per kind, every fact about it in one place.

A shot of the log measures some of range, azimuth, elevation and horizontal distance (NaN: not
measured).  Everything that used to be repeated per kind -- its name in observations.csv, its unit,
whether it is a length, whether it depends on the instrument/target heights, its shots.csv columns,
where its default sigma comes from, how it reads from and writes to gama-local (its codec in
``cpsgraph.campaign.gama_kinds``) -- is read from :data:`KINDS`.  The
measurement functions (a GTSAM pose, hence the estimation layer) are in
``cpsgraph.estimation.kinds``, keyed by the same names.

Adding a shot kind: an entry (a part: its shots.csv columns, default sigma and read checks, its
Gama codec), its measurement model and factor (``cpsgraph.estimation.kinds.PART_MODELS``), both
registered (:func:`register`, ``estimation.kinds.register_model``) or written into the lists here;
the log, the graph, the quality control, snooping and the Gama files loop over the registry, and
``tests/test_kinds.py`` runs its checks over every entry (its toy shot kind is defined there only).

Observations beside the shots -- height differences, azimuths, GNSS vectors, observed coordinates,
on points alone -- are :data:`TIE_KINDS` (their parts are components of observations.csv too); the
log holds them as ties (``cpsgraph.campaign.ties``, ``ties.csv``), their models and factors are
``cpsgraph.estimation.ties``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from cpsgraph.campaign import gama_kinds
from cpsgraph.campaign.gama_kinds import ShotGama, TieGama
from cpsgraph.geometry import FloatArray
from cpsgraph.sensors.total_station import TotalStationConfig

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


# A check of a column as read: (the rows that fail it, the message of row i).  NaN (an empty cell,
# not measured) passes every check.
Check = tuple[np.ndarray, Callable[[int], str]]


@dataclass(frozen=True)
class Kind:
    """One observation kind of a shot.

    The polar shot's kinds (range, azimuth, elevation) are the columns of ``CampaignLog.shots_rae``
    (``column``).  Every other shot kind (``column`` None) is a *part* the log holds generically:
    ``CampaignLog.shot_parts[name]``, (N, 2) value and sigma, NaN = not measured; shots.csv reads and
    writes its ``log_column`` / ``sigma_column`` by looping over the registry, and its entry gives its
    default sigma (``default_sigma_of``) and the read checks of its values and sigmas.  Its
    measurement model and factor are ``cpsgraph.estimation.kinds.PART_MODELS[name]``."""

    name: str  # the component's name in observations.csv, report.html and summary.json
    index: int  # its column in :func:`measured_values` / :func:`measured_mask` (registry order)
    unit: str  # SI unit of the log's value: "m" or "rad"
    is_length: bool  # a distance (reported in mm; a prism constant or an EDM scale acts on it)
    depends_on_heights: bool  # changes with the instrument height above a mark or the target height
    log_column: str  # shots.csv column of the measured value
    sigma_column: str  # shots.csv column of its sigma
    default_sigma: str  # where an empty sigma cell takes its value (log.yaml total_station / datasheet)
    gama: ShotGama  # how it reads from and writes to a gama-local <obs> (its element, units)
    column: int | None  # its column of shots_rae; None: a part of ``CampaignLog.shot_parts``
    # the same value measured from either end (a distance between the marks): an importer may keep it as
    # the reverse shot of a setup at the target (a stop whose directions were all left out)
    reversible: bool = False
    # a part's default sigma of its measured values (log.yaml's total station), and the read checks of
    # its values and of the sigmas given (shots.csv rows that fail one are refused, naming the row)
    default_sigma_of: Callable[[TotalStationConfig, FloatArray], FloatArray] | None = None
    value_checks: Callable[[FloatArray, TotalStationConfig], list[Check]] | None = None
    sigma_checks: Callable[[FloatArray, TotalStationConfig], list[Check]] | None = None

    @property
    def is_part(self) -> bool:
        """A kind the log holds in ``shot_parts`` (not a column of the polar shot)."""
        return self.column is None

    @property
    def gama_elements(self) -> tuple[str, ...]:
        """The gama-local element(s) it is read from."""
        return self.gama.elements

    @property
    def report_scale(self) -> tuple[float, str]:
        """Factor and unit the report shows residuals, sigmas and MDBs in (mm for a length, mrad for
        an angle: both 1e-3 of the SI unit)."""
        return (1000.0, "mm") if self.is_length else (1000.0, "mrad")

    def _read(self, log: CampaignLog, which: int) -> FloatArray:
        if self.column is None:
            part = log.shot_parts.get(self.name)
            return np.full(log.n_shots, NOT_MEASURED) if part is None else np.asarray(part, float)[:, which]
        array = np.asarray(log.shot_sigmas_rae if which else log.shots_rae, float)
        return array.reshape(log.n_shots, -1)[:, self.column]

    def values(self, log: CampaignLog) -> FloatArray:
        """(N,) the measured value of every shot, NaN where not measured."""
        return self._read(log, 0)

    def sigmas(self, log: CampaignLog) -> FloatArray:
        """(N,) its sigma (NaN where not measured)."""
        return self._read(log, 1)

    def with_value(self, log: CampaignLog, shot: int, value: float) -> CampaignLog:
        """A copy of ``log`` whose shot ``shot`` measured ``value`` of this kind (a bias, a blunder)."""
        values = np.array(self.values(log), float)
        values[shot] = value
        return self.with_values(log, values)

    def with_values(self, log: CampaignLog, values: ArrayLike, sigmas: ArrayLike | None = None) -> CampaignLog:
        """A copy of ``log`` whose shots measured ``values`` of this kind (and ``sigmas``, if given)."""
        if self.column is not None:
            changed = {"shots_rae": np.array(log.shots_rae, float)}
            changed["shots_rae"][:, self.column] = values
            if sigmas is not None:
                changed["shot_sigmas_rae"] = np.array(log.shot_sigmas_rae, float)
                changed["shot_sigmas_rae"][:, self.column] = sigmas
            return replace(log, **changed)
        given = self.sigmas(log) if sigmas is None else sigmas
        part = np.column_stack([np.asarray(values, float), np.asarray(given, float)]).reshape(log.n_shots, 2)
        return replace(log, shot_parts={**log.shot_parts, self.name: part})


def no_distance_sigma(name: str, value: float, ts: TotalStationConfig) -> str:
    """The message of a distance sigma beyond any distance the instrument measures."""
    return (
        f"{name} {value:g} m is no distance sigma (<= the total station's {ts.max_range_m:g} m range: "
        "a distance that uncertain was not measured; leave the distance empty)"
    )


def _beyond(values: FloatArray, limit: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.abs(values) > limit


def _not_positive(values: FloatArray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return values <= 0


def _hdist_value_checks(hdist: FloatArray, ts: TotalStationConfig) -> list[Check]:
    # A horizontal distance is never longer than the slope distance the instrument measured.
    return [
        (_not_positive(hdist), lambda i: f"hdist_m {hdist[i]} is not a positive distance"),
        (
            _beyond(hdist, ts.max_range_m),
            lambda i: f"hdist_m {float(hdist[i]):g} m is beyond the total station's {ts.max_range_m:g} m range",
        ),
    ]


def _hdist_sigma_checks(given: FloatArray, ts: TotalStationConfig) -> list[Check]:
    return [
        (_not_positive(given), lambda i: f"sigma_hdist_m {given[i]} is not a positive sigma"),
        (_beyond(given, ts.max_range_m), lambda i: no_distance_sigma("sigma_hdist_m", float(given[i]), ts)),
    ]


def _range_sigma_at(ts: TotalStationConfig, distance_m: FloatArray) -> FloatArray:
    return ts.sigma_range_m(np.nan_to_num(distance_m))


KINDS: list[Kind] = [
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
        2,
    ),
    # -- the horizontal distance: a part (shots.csv hdist_m, sigma_hdist_m; format 2) -------------------
    Kind(
        "hdistance",
        3,
        "m",
        True,
        False,  # the world-horizontal length of the offset: the heights move along the vertical
        "hdist_m",
        "sigma_hdist_m",
        "total station sigma of a range of that length",
        gama_kinds.HORIZONTAL_DISTANCE,
        None,
        reversible=True,
        default_sigma_of=_range_sigma_at,
        value_checks=_hdist_value_checks,
        sigma_checks=_hdist_sigma_checks,
    ),
]
NAMES: list[str] = [k.name for k in KINDS]
BY_NAME: dict[str, Kind] = {k.name: k for k in KINDS}
# The three components of the instrument's polar shot, in the order of ``CampaignLog.shots_rae``.
SHOT_RAE: tuple[Kind, ...] = tuple(KINDS[:3])
# gama-local element -> the kind it is read as (cpsgraph/campaign/gama.py)
BY_GAMA_ELEMENT: dict[str, Kind] = {e: k for k in KINDS for e in k.gama_elements}
assert all(k.index == i for i, k in enumerate(KINDS)), "a kind's index is its place in KINDS"
assert all(k.column == i for i, k in enumerate(SHOT_RAE)) and all(k.is_part for k in KINDS[3:])


def parts() -> list[Kind]:
    """The shot kinds the log holds as parts (every kind but the polar shot's), in registry order."""
    return [k for k in KINDS if k.is_part]


def register(entry: Kind) -> None:
    """Add a shot kind to the registry (its index must be the next one; a part: ``column`` None).
    Its model is registered in ``cpsgraph.estimation.kinds`` (``register_model``)."""
    if entry.index != len(KINDS) or entry.name in BY_NAME or not entry.is_part:
        raise ValueError(f"kind {entry.name!r}: a new kind is a part with the next index ({len(KINDS)})")
    KINDS.append(entry)
    NAMES.append(entry.name)
    BY_NAME[entry.name] = entry
    BY_GAMA_ELEMENT.update({e: entry for e in entry.gama_elements})


def unregister(entry: Kind) -> None:
    """Remove the last registered kind ``entry`` (what :func:`register` added)."""
    if not KINDS or KINDS[-1] is not entry:
        raise ValueError(f"kind {entry.name!r} is not the last registered kind")
    KINDS.pop()
    NAMES.pop()
    del BY_NAME[entry.name]
    for e in entry.gama_elements:
        BY_GAMA_ELEMENT.pop(e, None)


def shot_fields(values: FloatArray, sigmas: FloatArray) -> dict[str, object]:
    """The CampaignLog fields of (N, len(KINDS)) values and sigmas in registry order (NaN: not
    measured): ``shots_rae``, ``shot_sigmas_rae`` and ``shot_parts`` (the parts any shot measured)."""
    values, sigmas = np.asarray(values, float), np.asarray(sigmas, float)
    polar = [k.index for k in SHOT_RAE]
    shot_parts = {
        k.name: np.column_stack([values[:, k.index], sigmas[:, k.index]])
        for k in parts()
        if measured(values[:, k.index]).any()
    }
    return {"shots_rae": values[:, polar], "shot_sigmas_rae": sigmas[:, polar], "shot_parts": shot_parts}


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
