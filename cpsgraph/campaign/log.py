"""The campaign log on disk: a folder of CSV files (documented in docs/campaign_log.md).

* ``log.yaml``     (optional, format 2) settings: shot frame, instrument defaults, test settings
* ``shots.csv``    station,target,range_m,azimuth_rad,elevation_rad[,sigma_range_m,sigma_azimuth_rad,
  sigma_elevation_rad][,target_height_m][,<part>[,sigma_<part>] for every part kind: hdist_m][,prism_turned]
* ``stations.csv`` station,roll_rad,pitch_rad[,sigma_roll_rad,sigma_pitch_rad][,point,instrument_height_m]
* ``control.csv``  name,x_m,y_m,z_m,yaw_rad[,sigma_x_m,sigma_y_m,sigma_z_m,sigma_yaw_rad]
* ``odometry.csv`` (optional) from_station,to_station,forward_m,left_m,dyaw_rad
* ``approximate.csv`` (optional) name,x_m,y_m,z_m[,datum]: initial values where the sequential initialisation
  cannot place a point (z empty: unknown); ``datum`` (e.g. ``xy``, ``xyz``, ``z``) marks the coordinates
  of a free network's datum points (minimum norm of their corrections from these values)
* ``ties.csv`` (optional) set,component,from,to,value,sigma and ``ties_cov.csv`` set,i,j,covariance:
  observations beside the shots (height differences, azimuths, vectors, coordinates; campaign/ties.py)

Every problem is reported as one :class:`LogFormatError` line naming the file and row (rows are
counted as in a spreadsheet: the header is row 1).  Empty optional sigmas take instrument
defaults; a control sigma that is empty or 0 holds that coordinate fixed.  In format 2 an empty
range/azimuth/elevation cell means "not measured" (NaN in :attr:`CampaignLog.shots_rae`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from cpsgraph.campaign import kinds
from cpsgraph.campaign.csvtable import (
    bulk_floats,
    fail,
    first_bad,
    float_column,
    name_cell,
    number,
    read_table,
    sigma_cell,
)
from cpsgraph.campaign.settings import SETTINGS_FILE, LogSettings, read_settings, settings_document, version_1_settings
from cpsgraph.campaign.shot_sets import ShotSet, read_shot_sets, shot_set_table, sliced_shot_sets, with_set_sigmas
from cpsgraph.campaign.ties import Tie, read_ties, tie_points, tie_tables
from cpsgraph.errors import LogFormatError
from cpsgraph.geometry import FloatArray
from cpsgraph.io.atomic import atomic_output_dir, atomic_write_rows, atomic_write_text
from cpsgraph.sensors.attitude import AttitudeSensorConfig
from cpsgraph.sensors.total_station import TotalStationConfig

SHOT_COLUMNS = ["station", "target", "range_m", "azimuth_rad", "elevation_rad"]
SHOT_SIGMA_COLUMNS = ["sigma_range_m", "sigma_azimuth_rad", "sigma_elevation_rad"]
SHOT_HEIGHT_COLUMNS = ["target_height_m"]
# Format 2: the columns of every shot kind beyond the polar shot (the registry's parts: the horizontal
# distance's hdist_m, sigma_hdist_m; empty = not measured), read and written by looping over the registry


def shot_part_columns() -> list[str]:
    """The value and sigma columns of every registered part kind, in registry order."""
    return [c for k in kinds.parts() for c in (k.log_column, k.sigma_column)]


# Format 2: the crew's record that it turned the target prism to this station before the shot
# (1 turned, 0 not, empty not recorded; the error budget's corner-cube correction reads it)
SHOT_TURN_COLUMNS = ["prism_turned"]
STATION_COLUMNS = ["station", "roll_rad", "pitch_rad"]
STATION_SIGMA_COLUMNS = ["sigma_roll_rad", "sigma_pitch_rad"]
STATION_SETUP_COLUMNS = ["point", "instrument_height_m"]
CONTROL_COLUMNS = ["name", "x_m", "y_m", "z_m", "yaw_rad"]
CONTROL_SIGMA_COLUMNS = ["sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_yaw_rad"]
ODOMETRY_COLUMNS = ["from_station", "to_station", "forward_m", "left_m", "dyaw_rad"]
APPROXIMATE_COLUMNS = ["name", "x_m", "y_m", "z_m"]
APPROXIMATE_DATUM_COLUMNS = ["datum"]
COMPONENTS = tuple(k.name for k in kinds.SHOT_RAE)  # the columns of shots_rae

# Plausibility bounds: a value no instrument or survey produces is refused when read, naming the file,
# row and field, instead of being solved into a wrong answer (a 1e9 m prism height once went through and
# the quality control then flagged six innocent components).  Each bound with its physical reason:
# prism poles and instrument tripods or robot masts stand a few metres; 100 m is no pole or mast.
HEIGHT_LIMIT_M = 100.0
# Half the Earth's circumference: no projected (grid) coordinate and no datum uncertainty is larger.
COORDINATE_LIMIT_M = 2.0e7
# The ground lies between -11 km (Challenger Deep) and 8.8 km (Everest); 100 km covers any height datum.
HEIGHT_COORDINATE_LIMIT_M = 1.0e5
# An angle is known on a circle: a sigma above pi says nothing about it; a roll or pitch lies in +-pi/2.
ANGLE_SIGMA_LIMIT_RAD = math.pi
TILT_SIGMA_LIMIT_RAD = math.pi / 2
# A yaw beyond one turn is a unit error (degrees in a radian column), not an orientation.
YAW_LIMIT_RAD = 2.0 * math.pi
# log.yaml instrument defaults: EDMs are specified at 1-5 ppm and 1-5 mm, angles at 0.5-20 arcsec and
# inclinometers at a few to 36 arcsec; 1000 ppm (1 mm per m), 1 m and 1 degree are far beyond any of them.
SETTINGS_LIMITS = {
    ("total_station", "sigma_range_ppm"): (1000.0, "ppm", "no EDM is worse than 1 mm per metre"),
    ("total_station", "sigma_range_constant_m"): (1.0, "m", "no EDM's constant sigma is a metre"),
    ("total_station", "sigma_azimuth_arcsec"): (3600.0, "arcsec", "no total station's angle sigma is a degree"),
    ("total_station", "sigma_elevation_arcsec"): (3600.0, "arcsec", "no total station's angle sigma is a degree"),
    ("attitude", "sigma_tilt_arcsec"): (3600.0, "arcsec", "no inclinometer's sigma is a degree"),
}


@dataclass(frozen=True)
class ControlEntry:
    """A known pose (yaw given) or point (yaw None); a sigma of 0 holds the coordinate fixed."""

    name: str
    xyz_m: FloatArray
    yaw_rad: float | None
    sigma_xyz_m: FloatArray
    sigma_yaw_rad: float


@dataclass
class CampaignLog:
    """Shots in time order, the attitude at every parent stop, and the control.

    Format 2 adds: shots with unmeasured components (NaN), target heights, stations set up over a
    named point at an instrument height (``station_point``), and the settings of ``log.yaml``.
    """

    shot_station: list[str]
    shot_target: list[str]
    shots_rae: FloatArray  # (N, 3) range_m, azimuth_rad, elevation_rad; NaN = not measured
    shot_sigmas_rae: FloatArray  # (N, 3)
    station_tilt: dict[str, tuple[float, float]]  # station -> (roll_rad, pitch_rad)
    station_tilt_sigma: dict[str, tuple[float, float]]
    control: dict[str, ControlEntry]
    odometry: list[tuple[str, str, float, float, float]] = field(default_factory=list)
    source: str = "<memory>"
    settings: LogSettings = field(default_factory=version_1_settings)
    shot_target_height_m: FloatArray | None = None  # (N,) prism height above the target point
    station_point: dict[str, str] = field(default_factory=dict)  # station -> point it is set up over
    station_instrument_height_m: dict[str, float] = field(default_factory=dict)
    shot_rows: list[int] | None = None  # shots.csv row of each shot (header = row 1)
    # kind name -> (N, 2) value and sigma of a shot kind beyond the polar shot (kinds.parts(): the
    # horizontal distance...); NaN = not measured; a kind no shot measured may be absent
    shot_parts: dict[str, FloatArray] = field(default_factory=dict)
    shot_prism_turned: FloatArray | None = None  # (N,) 1 prism turned to the station, 0 not, NaN not recorded
    # point -> approximate (x, y, z) m (z NaN: not given): initial values only (approximate.csv)
    approximate_xyz_m: dict[str, FloatArray] = field(default_factory=dict)
    # observations beside the shots (ties.csv) and the full covariance of the sets ties_cov.csv gives
    ties: list[Tie] = field(default_factory=list)
    tie_covariance: dict[int, FloatArray] = field(default_factory=dict)
    # point -> its datum coordinates ("xy", "xyz", "z"...): a free network's datum by minimum
    # constraints on these points (approximate.csv's datum column; cpsgraph.estimation.datum)
    datum_axes: dict[str, str] = field(default_factory=dict)
    # correlated sets over several shots of one stop (shots_cov.csv; cpsgraph.campaign.shot_sets)
    shot_sets: list[ShotSet] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.shot_station)
        if self.shot_target_height_m is None:
            self.shot_target_height_m = np.zeros(n)
        if self.shot_prism_turned is None:
            self.shot_prism_turned = np.full(n, np.nan)
        unknown = [name for name in self.shot_parts if name not in kinds.BY_NAME or not kinds.BY_NAME[name].is_part]
        if unknown:
            raise ValueError(f"shot_parts of {', '.join(unknown)}: no part kind of that name (kinds.parts())")
        if any(np.shape(a) != (n, 2) for a in self.shot_parts.values()) or len(self.shot_prism_turned) != n:
            raise ValueError("per-shot fields of different lengths: slice shots with CampaignLog.with_shots")
        missing = [n for n in self.datum_axes if n not in self.approximate_xyz_m]
        if missing:
            raise ValueError(f"datum point(s) {', '.join(missing)} without approximate coordinates (their reference)")
        if self.shot_rows is None:
            self.shot_rows = list(range(2, n + 2))
        if len(self.shot_target_height_m) != n or len(self.shot_rows) != n:
            raise ValueError("per-shot fields of different lengths: slice shots with CampaignLog.with_shots")

    @property
    def n_shots(self) -> int:
        return len(self.shot_station)

    @property
    def shot_frame(self) -> str:
        return self.settings.shot_frame

    @property
    def measured(self) -> np.ndarray:
        """(N, 3) bool: which of range, azimuth, elevation each shot measured (the polar shot only:
        every kind, the horizontal distance too, is :attr:`measured_by_kind`)."""
        return kinds.measured(self.shots_rae)

    @property
    def measured_by_kind(self) -> np.ndarray:
        """(N, len(kinds.KINDS)) bool: which observation kinds each shot measured (registry order:
        range, azimuth, elevation, hdistance)."""
        return kinds.measured_mask(self)

    @property
    def n_observations(self) -> int:
        """Number of measured components over every kind (what Gama's summary counts)."""
        return int(self.measured_by_kind.sum()) + len(self.ties)

    @property
    def stations(self) -> list[str]:
        """Parent stops in order of first appearance (shots first, then attitude-only ones)."""
        seen = dict.fromkeys(self.shot_station)
        seen.update(dict.fromkeys(self.station_tilt))
        return list(seen)

    @property
    def points(self) -> list[str]:
        """Shot targets in order of first appearance, then the points stations stand over."""
        seen = dict.fromkeys(self.shot_target)
        seen.update(dict.fromkeys(self.station_point[s] for s in self.stations if s in self.station_point))
        if self.ties:  # then the points only ties reach (a levelling line's benchmarks)
            seen.update(dict.fromkeys(tie_points(self.ties)))
        return list(seen)

    def with_shots(self, indices: list[int], **changes: object) -> CampaignLog:
        """The same log keeping only the shots ``indices`` (every per-shot field sliced alike)."""
        keep = list(indices)
        return replace(
            self,
            shot_station=[self.shot_station[i] for i in keep],
            shot_target=[self.shot_target[i] for i in keep],
            shots_rae=np.asarray(self.shots_rae)[keep].reshape(-1, 3),
            shot_sigmas_rae=np.asarray(self.shot_sigmas_rae)[keep].reshape(-1, 3),
            shot_target_height_m=np.asarray(self.shot_target_height_m)[keep],
            shot_rows=[self.shot_rows[i] for i in keep],
            shot_parts={name: np.asarray(a, float)[keep].reshape(-1, 2) for name, a in self.shot_parts.items()},
            shot_prism_turned=np.asarray(self.shot_prism_turned)[keep],
            shot_sets=sliced_shot_sets(self.shot_sets, keep),
            **changes,
        )

    def instrument_height_m(self, station: str) -> float:
        return self.station_instrument_height_m.get(station, 0.0)


def _check_bound(
    path: Path, rows: list[int], values: FloatArray, limit: float, message: Callable[[float], str]
) -> None:
    """Refuse the first row whose |value| exceeds ``limit`` (NaN: empty, not measured)."""
    with np.errstate(invalid="ignore"):
        first_bad(path, rows, np.abs(values) > limit, lambda i: message(float(values[i])))


def _check_settings(root: Path, settings: LogSettings) -> None:
    for (section, name), (limit, unit, reason) in SETTINGS_LIMITS.items():
        value = getattr(getattr(settings, section), name)
        if value > limit:
            raise LogFormatError(
                f"{root / SETTINGS_FILE}: {section}.{name}: {value:g} {unit} is not plausible "
                f"(<= {limit:g} {unit}: {reason})"
            )
    ts = settings.total_station
    if ts.min_range_m >= ts.max_range_m:
        raise LogFormatError(
            f"{root / SETTINGS_FILE}: total_station.min_range_m {ts.min_range_m:g} m is not below "
            f"max_range_m {ts.max_range_m:g} m: no range could be measured"
        )


@dataclass
class _Shots:
    stations: list[str]
    targets: list[str]
    rae: FloatArray
    sigmas: FloatArray
    rows: list[int]
    target_height_m: FloatArray
    parts: dict[str, FloatArray]  # every part kind's (N, 2) value and sigma (NaN: not measured)
    prism_turned: FloatArray | None = None


def _shot_values(
    path: Path, body: list, col: dict[str, int], partial: bool, parts: dict[str, FloatArray]
) -> FloatArray:
    """(N, 3) range/azimuth/elevation; in format 2 empty cells are NaN (not measured)."""
    shots = np.column_stack([float_column(path, body, col[c], c, allow_empty=partial) for c in SHOT_COLUMNS[2:]])
    if partial:
        empty = ~kinds.measured(shots).any(axis=1)
        for part in parts.values():
            empty &= ~kinds.measured(part[:, 0])
        given = [k.log_column for k in kinds.parts() if k.log_column in col]
        also = f" (and {', '.join(given)})" if given else ""
        first_bad(
            path,
            [row for row, _ in body],
            empty,
            lambda i: "range_m, azimuth_rad and elevation_rad are all empty" + also,
        )
    return shots


def _shot_part(path: Path, body: list, col: dict[str, int], ts: TotalStationConfig, entry: kinds.Kind) -> FloatArray:
    """(N, 2) value and sigma of the part kind ``entry`` (its two columns; format 2; NaN = not
    measured); an empty sigma takes the entry's default, each column passes the entry's checks."""
    rows = [row for row, _ in body]
    value = np.full(len(body), np.nan)
    if entry.log_column in col:
        value = float_column(path, body, col[entry.log_column], entry.log_column, allow_empty=True)
        for bad, message in entry.value_checks(value, ts) if entry.value_checks else []:
            first_bad(path, rows, bad, message)
    default = entry.default_sigma_of(ts, value) if entry.default_sigma_of else np.full(len(body), np.nan)
    sigma = np.where(kinds.measured(value), default, kinds.NOT_MEASURED)
    if entry.sigma_column in col:
        given = float_column(path, body, col[entry.sigma_column], entry.sigma_column, allow_empty=True)
        for bad, message in entry.sigma_checks(given, ts) if entry.sigma_checks else []:
            first_bad(path, rows, bad, message)
        sigma = np.where(kinds.measured(given) & kinds.measured(value), given, sigma)
    return np.column_stack([value, sigma])


def _check_shot_values(path: Path, rows: list[int], shots: FloatArray, ts: TotalStationConfig) -> None:
    r, az, el = shots[:, 0], shots[:, 1], shots[:, 2]
    with np.errstate(invalid="ignore"):
        first_bad(
            path,
            rows,
            kinds.measured(r) & ~ts.in_range(r),
            lambda i: f"range_m {r[i]} outside the total station's {ts.min_range_m:g}-{ts.max_range_m:g} m",
        )
        first_bad(
            path,
            rows,
            kinds.measured(az) & ~((az > -math.pi) & (az <= math.pi)),
            lambda i: f"azimuth_rad {az[i]} outside (-pi, pi]",
        )
        first_bad(
            path,
            rows,
            kinds.measured(el) & ~(np.abs(el) < math.pi / 2),
            lambda i: f"elevation_rad {el[i]} outside (-pi/2, pi/2)",
        )


_no_distance_sigma = kinds.no_distance_sigma


def _shot_sigmas(path: Path, body: list, col: dict[str, int], shots: FloatArray, ts: TotalStationConfig) -> FloatArray:
    rows = [row for row, _ in body]
    r = np.nan_to_num(shots[:, 0], nan=0.0)
    sigmas = np.column_stack(
        [ts.sigma_range_m(r), np.full_like(r, ts.sigma_azimuth_rad), np.full_like(r, ts.sigma_elevation_rad)]
    )
    for j, name in enumerate(SHOT_SIGMA_COLUMNS):
        if name in col:
            given = float_column(path, body, col[name], name, allow_empty=True)
            first_bad(path, rows, given < 0, lambda i, name=name, given=given: f"{name} is negative: {given[i]}")
            if j == 0:
                _check_bound(path, rows, given, ts.max_range_m, lambda v, name=name: _no_distance_sigma(name, v, ts))
            else:
                _check_bound(
                    path,
                    rows,
                    given,
                    ANGLE_SIGMA_LIMIT_RAD,
                    lambda v, name=name: f"{name} {v:g} rad is no angle sigma (<= pi: an angle is known on a circle)",
                )
            sigmas[:, j] = np.where(kinds.measured(given), given, sigmas[:, j])
    zero = ~(sigmas > 0) & kinds.measured(shots)
    first_bad(
        path, rows, zero.any(axis=1), lambda i: "a shot sigma of 0 is not a measurement noise; give a positive sigma"
    )
    return sigmas


def _read_shots(path: Path, settings: LogSettings, with_ties: bool = False) -> _Shots:
    optional = SHOT_SIGMA_COLUMNS + (
        SHOT_HEIGHT_COLUMNS + shot_part_columns() + SHOT_TURN_COLUMNS if settings.format_version >= 2 else []
    )
    header, body = read_table(path, SHOT_COLUMNS, optional, must_exist=not with_ties)
    if not body and not with_ties:  # a log of ties alone (a levelling network) needs no shots
        raise fail(path, "no shots")
    col = {name: header.index(name) for name in header}
    if not body:
        empty = np.zeros((0, 3))
        return _Shots([], [], empty, empty, [], np.zeros(0), {k.name: np.zeros((0, 2)) for k in kinds.parts()})
    stations = [cells[col["station"]] for _, cells in body]
    targets = [cells[col["target"]] for _, cells in body]
    row_numbers = [row for row, _ in body]
    for row, station, target in zip(row_numbers, stations, targets, strict=True):
        if station == "" or target == "":
            raise fail(path, f"row {row}: {'station' if station == '' else 'target'} is empty")
        if station == target:
            raise fail(path, f"row {row}: station {station} shoots itself")
    parts = {k.name: _shot_part(path, body, col, settings.total_station, k) for k in kinds.parts()}
    shots = _shot_values(path, body, col, settings.format_version >= 2, parts)
    _check_shot_values(path, row_numbers, shots, settings.total_station)
    sigmas = _shot_sigmas(path, body, col, shots, settings.total_station)
    heights = np.zeros(len(body))
    if "target_height_m" in col:
        heights = np.nan_to_num(
            float_column(path, body, col["target_height_m"], "target_height_m", allow_empty=True), nan=0.0
        )
        _check_bound(
            path,
            row_numbers,
            heights,
            HEIGHT_LIMIT_M,
            lambda v: f"target_height_m {v:g} m is not a prism height (|h| <= {HEIGHT_LIMIT_M:g} m)",
        )
    both = set(stations) & set(targets)
    if both:
        raise fail(path, f"name(s) used both as station and as target: {', '.join(sorted(both))}")
    turned = _prism_turned(path, body, col)
    return _Shots(stations, targets, shots, sigmas, row_numbers, heights, parts, turned)


def _prism_turned(path: Path, body: list, col: dict[str, int]) -> FloatArray | None:
    """The ``prism_turned`` column: 1 (the crew turned the prism to this station), 0 (not), empty (not recorded)."""
    if "prism_turned" not in col:
        return None
    values = float_column(path, body, col["prism_turned"], "prism_turned", allow_empty=True)
    first_bad(
        path,
        [row for row, _ in body],
        ~np.isin(values, (0.0, 1.0)) & ~np.isnan(values),
        lambda i: f"prism_turned {values[i]:g} is not 1 (turned), 0 (not turned) or empty (not recorded)",
    )
    return values


@dataclass
class _Stations:
    tilt: dict[str, tuple[float, float]] = field(default_factory=dict)
    tilt_sigma: dict[str, tuple[float, float]] = field(default_factory=dict)
    point: dict[str, str] = field(default_factory=dict)
    instrument_height_m: dict[str, float] = field(default_factory=dict)


def _read_setup(
    path: Path, row: int, cells: list[str], col: dict[str, int], station: str, out: _Stations, stations: set[str]
) -> None:
    point = cells[col["point"]] if "point" in col else ""
    height = (
        number(path, row, "instrument_height_m", cells[col["instrument_height_m"]], allow_empty=True)
        if "instrument_height_m" in col
        else None
    )
    if point == "":
        if height is not None:
            raise fail(path, f"row {row}: instrument_height_m of {station} needs the point it is set up over")
        return
    if point in stations or point == station:
        raise fail(path, f"row {row}: {station} is set up over {point}, which is a station; name the point under it")
    if height is not None and abs(height) > HEIGHT_LIMIT_M:
        raise fail(
            path,
            f"row {row}: instrument_height_m {height:g} m is not an instrument height (|h| <= {HEIGHT_LIMIT_M:g} m)",
        )
    out.point[station] = point
    out.instrument_height_m[station] = 0.0 if height is None else height


def _bulk_stations(body: list, col: dict[str, int], targets: set[str], sigma_default: float) -> _Stations | None:
    """The attitude rows of a log without setups, checked column-wise; None if any row fails a
    check (the row loop then names it).  Measured: _read_stations 5.9-9.3 -> 2.9-3.1 ms CPU for 1001
    stops (the table read included)."""
    if any(c in col for c in STATION_SETUP_COLUMNS):
        return None
    names = [cells[col["station"]] for _, cells in body]
    if "" in names or len(set(names)) != len(names) or not targets.isdisjoint(names):
        return None
    roll = bulk_floats(body, col["roll_rad"])
    pitch = bulk_floats(body, col["pitch_rad"])
    if roll is None or pitch is None or (np.abs(roll) >= math.pi / 2).any() or (np.abs(pitch) >= math.pi / 2).any():
        return None
    sigmas = []
    for name in STATION_SIGMA_COLUMNS:
        given = bulk_floats(body, col[name], allow_empty=True) if name in col else np.full(len(body), math.nan)
        if given is None or (given < 0).any() or (given > TILT_SIGMA_LIMIT_RAD).any():
            return None
        sigmas.append(np.where(np.isnan(given), sigma_default, given).tolist())
    out = _Stations()
    out.tilt = dict(zip(names, zip(roll.tolist(), pitch.tolist(), strict=True), strict=True))
    out.tilt_sigma = dict(zip(names, zip(*sigmas, strict=True), strict=True))
    return out


def _read_stations(path: Path, shots: _Shots, settings: LogSettings) -> _Stations:
    optional = STATION_SIGMA_COLUMNS + (STATION_SETUP_COLUMNS if settings.format_version >= 2 else [])
    header, body = read_table(path, STATION_COLUMNS, optional)
    col = {name: header.index(name) for name in header}
    target_set = set(shots.targets)
    sigma_default = settings.attitude.sigma_tilt_rad
    out = _bulk_stations(body, col, target_set, sigma_default)
    if out is None:
        out = _row_stations(path, body, col, target_set, sigma_default)
    if not out.tilt.keys() >= set(shots.stations):
        for row, station in zip(shots.rows, shots.stations, strict=True):
            if station not in out.tilt:
                raise fail(path, f"station {station} (shots.csv row {row}) has no attitude row")
    return out


def _row_stations(path: Path, body: list, col: dict[str, int], target_set: set[str], sigma_default: float) -> _Stations:
    """The attitude rows one by one: setups, and naming the first bad row."""
    all_stations = {cells[col["station"]] for _, cells in body}
    out = _Stations()
    for row, cells in body:
        station = name_cell(path, row, "station", cells[col["station"]])
        if station in out.tilt:
            raise fail(path, f"row {row}: station {station} appears twice")
        if station in target_set:
            raise fail(path, f"row {row}: {station} is a shot target, not a station")
        roll = number(path, row, "roll_rad", cells[col["roll_rad"]])
        pitch = number(path, row, "pitch_rad", cells[col["pitch_rad"]])
        if abs(roll) >= math.pi / 2 or abs(pitch) >= math.pi / 2:
            raise fail(path, f"row {row}: roll/pitch of {station} beyond +-pi/2")
        s_roll = (
            sigma_cell(path, row, "sigma_roll_rad", cells[col["sigma_roll_rad"]]) if "sigma_roll_rad" in col else None
        )
        s_pitch = (
            sigma_cell(path, row, "sigma_pitch_rad", cells[col["sigma_pitch_rad"]])
            if "sigma_pitch_rad" in col
            else None
        )
        for name, value in (("sigma_roll_rad", s_roll), ("sigma_pitch_rad", s_pitch)):
            if value is not None and value > TILT_SIGMA_LIMIT_RAD:
                raise fail(
                    path, f"row {row}: {name} {value:g} rad is no tilt sigma (<= pi/2: roll and pitch lie in +-pi/2)"
                )
        out.tilt[station] = (roll, pitch)
        out.tilt_sigma[station] = (
            sigma_default if s_roll is None else s_roll,
            sigma_default if s_pitch is None else s_pitch,
        )
        _read_setup(path, row, cells, col, station, out, all_stations)
    return out


def _check_control_bounds(path: Path, row: int, xyz: FloatArray, yaw: float | None, sig: list[float]) -> None:
    limits = (COORDINATE_LIMIT_M, COORDINATE_LIMIT_M, HEIGHT_COORDINATE_LIMIT_M)
    for name, value, limit in zip(("x_m", "y_m", "z_m"), xyz.tolist(), limits, strict=True):
        if abs(value) > limit:
            where = "on Earth" if name != "z_m" else "a height on Earth"
            raise fail(path, f"row {row}: {name} {value:g} m is not {where} (|{name[0]}| <= {limit:g} m)")
    if yaw is not None and abs(yaw) > YAW_LIMIT_RAD:
        raise fail(path, f"row {row}: yaw_rad {yaw:g} is more than one turn (degrees in a radian column?)")
    for name, value in zip(CONTROL_SIGMA_COLUMNS[:3], sig[:3], strict=True):
        if value > COORDINATE_LIMIT_M:
            raise fail(path, f"row {row}: {name} {value:g} m is no coordinate sigma (<= {COORDINATE_LIMIT_M:g} m)")
    if sig[3] > ANGLE_SIGMA_LIMIT_RAD:
        raise fail(
            path, f"row {row}: sigma_yaw_rad {sig[3]:g} rad is no angle sigma (<= pi: a yaw is known on a circle)"
        )


def _read_control(
    path: Path, stations: list[str], points: set[str], observed_coordinates: bool = False
) -> dict[str, ControlEntry]:
    header, body = read_table(path, CONTROL_COLUMNS, CONTROL_SIGMA_COLUMNS)
    if not body and not observed_coordinates:  # observed coordinates (ties.csv) give a datum of their own
        raise fail(path, "no control: at least the first parent stop must be known")
    col = {name: header.index(name) for name in header}
    control: dict[str, ControlEntry] = {}
    known = set(stations) | points
    for row, cells in body:
        name = name_cell(path, row, "name", cells[col["name"]])
        if name in control:
            raise fail(path, f"row {row}: duplicated control name {name}")
        if name not in known:
            raise fail(path, f"row {row}: control {name} is neither a station nor a shot target")
        xyz = np.array([number(path, row, c, cells[col[c]]) for c in ("x_m", "y_m", "z_m")])
        yaw = number(path, row, "yaw_rad", cells[col["yaw_rad"]], allow_empty=True)
        if yaw is not None and name in points:
            raise fail(path, f"row {row}: {name} is a point (prism), its yaw_rad must be empty")
        sig = [(sigma_cell(path, row, c, cells[col[c]]) if c in col else None) for c in CONTROL_SIGMA_COLUMNS]
        sig = [0.0 if s is None else s for s in sig]
        _check_control_bounds(path, row, xyz, yaw, sig)
        control[name] = ControlEntry(name, xyz, None if yaw is None else float(yaw), np.array(sig[:3]), float(sig[3]))
    return control


def _read_odometry(path: Path, stations: dict[str, tuple[float, float]]) -> list[tuple[str, str, float, float, float]]:
    odometry: list[tuple[str, str, float, float, float]] = []
    header, body = read_table(path, ODOMETRY_COLUMNS, [], must_exist=False)
    if not header:
        return odometry
    col = {name: header.index(name) for name in header}
    # Column-wise first (measured: _read_odometry 3.9 -> 1.7 ms CPU for 1000 legs); the row loop names a bad row.
    ends = [(cells[col["from_station"]], cells[col["to_station"]]) for _, cells in body]
    values = [bulk_floats(body, col[c]) for c in ("forward_m", "left_m", "dyaw_rad")]
    if all(v is not None for v in values) and all(a in stations and b in stations for a, b in ends):
        return [(a, b, f, left, d) for (a, b), f, left, d in zip(ends, *(v.tolist() for v in values), strict=True)]
    for row, cells in body:
        a = name_cell(path, row, "from_station", cells[col["from_station"]])
        b = name_cell(path, row, "to_station", cells[col["to_station"]])
        for s in (a, b):
            if s not in stations:
                raise fail(path, f"row {row}: {s} is not a station")
        values = [number(path, row, c, cells[col[c]]) for c in ("forward_m", "left_m", "dyaw_rad")]
        odometry.append((a, b, *values))
    return odometry


def _read_approximate(path: Path, points: set[str], datum: dict[str, str] | None = None) -> dict[str, FloatArray]:
    """The approximate coordinates; the datum column's entries go into ``datum`` (point -> axes)."""
    header, body = read_table(path, APPROXIMATE_COLUMNS, APPROXIMATE_DATUM_COLUMNS, must_exist=False)
    col = {name: header.index(name) for name in header}
    out: dict[str, FloatArray] = {}
    for row, cells in body:
        if "datum" in col and cells[col["datum"]].strip() and datum is not None:
            try:
                datum[cells[col["name"]]] = parse_datum_axes(cells[col["datum"]])
            except ValueError as exc:
                raise fail(path, f"row {row}: datum: {exc}") from None
        name = name_cell(path, row, "name", cells[col["name"]])
        if name in out:
            raise fail(path, f"row {row}: duplicated name {name}")
        if name not in points:
            raise fail(path, f"row {row}: {name} is not a point of the log (a shot target or a setup's point)")
        z = number(path, row, "z_m", cells[col["z_m"]], allow_empty=True)
        xy = [number(path, row, c, cells[col[c]]) for c in ("x_m", "y_m")]
        out[name] = np.array([*xy, math.nan if z is None else z], float)
    return out


def read_log(
    log_dir: str | os.PathLike[str],
    total_station: TotalStationConfig | None = None,
    attitude: AttitudeSensorConfig | None = None,
) -> CampaignLog:
    """Read and validate a campaign log folder.  Missing sigmas take the defaults of the arguments,
    else of ``log.yaml``, else of the instrument models."""
    root = Path(log_dir)
    if not root.is_dir():
        raise LogFormatError(f"{root}: log folder not found")
    settings = read_settings(root)
    _check_settings(root, settings)
    overrides = {k: v for k, v in (("total_station", total_station), ("attitude", attitude)) if v is not None}
    settings = settings.model_copy(update=overrides)
    ties, tie_covariance = read_ties(root)
    shots = _read_shots(root / "shots.csv", settings, with_ties=bool(ties))
    measured = kinds.measured(_by_kind(shots.rae, shots.parts))
    shot_sets = read_shot_sets(root, shots.rows, measured, shots.stations)
    with_set_sigmas(shots.sigmas, shots.parts, shot_sets)
    stations = _read_stations(root / "stations.csv", shots, settings)
    points = set(shots.targets) | set(stations.point.values()) | set(tie_points(ties))
    _check_tie_points(root, ties, stations)
    observed = any(t.kind.name == "coordinate" for t in ties)
    control = _read_control(root / "control.csv", list(stations.tilt), points, observed)
    odometry = _read_odometry(root / "odometry.csv", stations.tilt)
    datum: dict[str, str] = {}
    approximate = _read_approximate(root / "approximate.csv", points, datum)
    _check_datum(root / "approximate.csv", datum, control)
    return CampaignLog(
        shots.stations,
        shots.targets,
        shots.rae,
        shots.sigmas,
        stations.tilt,
        stations.tilt_sigma,
        control,
        odometry,
        source=str(root),
        settings=settings,
        shot_target_height_m=shots.target_height_m,
        station_point=stations.point,
        station_instrument_height_m=stations.instrument_height_m,
        shot_rows=shots.rows,
        shot_parts={name: a for name, a in shots.parts.items() if kinds.measured(a[:, 0]).any()},
        shot_prism_turned=shots.prism_turned,
        approximate_xyz_m=approximate,
        ties=ties,
        tie_covariance=tie_covariance,
        datum_axes=datum,
        shot_sets=shot_sets,
    )


def _by_kind(rae: FloatArray, parts: dict[str, FloatArray]) -> FloatArray:
    """(N, len(KINDS)) the values of every kind in registry order (the polar shot's, then the parts')."""
    return np.column_stack([parts[k.name][:, 0] if k.is_part else rae[:, k.column] for k in kinds.KINDS])


def _check_tie_points(root: Path, ties: list[Tie], stations: _Stations) -> None:
    """A tie is between points (marks): a stop's name is not one (its setup's point is)."""
    for t in ties:
        for p in t.points:
            if p in stations.tilt:
                raise LogFormatError(
                    f"{root / 'ties.csv'}: row {t.row}: {p} is a station; a tie is between points "
                    "(name the point it is set up over)"
                )


def parse_datum_axes(text: str) -> str:
    """``xy``, ``XYZ``, ``z`` ... -> the canonical lower-case axes in x, y, z order; ValueError otherwise."""
    letters = text.strip().lower()
    if not letters or any(c not in "xyz" for c in letters) or len(set(letters)) != len(letters):
        raise ValueError(f"{text!r} is not a set of the axes x, y, z (e.g. xy, xyz, z)")
    return "".join(c for c in "xyz" if c in letters)


def _check_datum(path: Path, datum: dict[str, str], control: dict[str, ControlEntry]) -> None:
    """A datum coordinate is adjusted: one that control.csv holds fixed (sigma 0) cannot be a datum one."""
    for name, axes in datum.items():
        entry = control.get(name)
        if entry is not None and any(entry.sigma_xyz_m["xyz".index(c)] == 0 for c in axes):
            raise fail(path, f"datum point {name}: control.csv holds its {axes} fixed; a datum coordinate is adjusted")


def _write_csv(path: Path, header: list[str], rows: list[list[object]]) -> None:
    atomic_write_rows(path, header, rows)  # refuses an infinite number (NaN is written empty: not measured)


def _fmt(value: float | None) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else repr(float(value))


def _shot_table(log: CampaignLog) -> tuple[list[str], list[list[object]]]:
    header = SHOT_COLUMNS + SHOT_SIGMA_COLUMNS
    heights = log.shot_target_height_m
    with_heights = bool(np.any(heights != 0))
    if with_heights:
        header = header + SHOT_HEIGHT_COLUMNS
    with_parts = _measured_parts(log)
    for entry in with_parts:
        header = header + [entry.log_column, entry.sigma_column]
    part_columns = [(entry.values(log).tolist(), entry.sigmas(log).tolist()) for entry in with_parts]
    with_turns = _has_turns(log)
    if with_turns:
        header = header + SHOT_TURN_COLUMNS
    rows = []
    columns = (log.shot_station, log.shot_target, log.shots_rae, log.shot_sigmas_rae)
    for i, (s, t, z, sig) in enumerate(zip(*columns, strict=True)):
        row = [
            s,
            t,
            *(_fmt(v) for v in z),
            *(_fmt(v) if kinds.is_measured(zv) else "" for v, zv in zip(sig, z, strict=True)),
        ]
        if with_heights:
            row.append(_fmt(heights[i]))
        for values, sigmas in part_columns:
            row += [_fmt(values[i]), _fmt(sigmas[i]) if kinds.is_measured(values[i]) else ""]
        if with_turns:
            turned = log.shot_prism_turned[i]
            row.append("" if math.isnan(turned) else str(int(turned)))
        rows.append(row)
    return header, rows


def _station_table(log: CampaignLog) -> tuple[list[str], list[list[object]]]:
    header = STATION_COLUMNS + STATION_SIGMA_COLUMNS + (STATION_SETUP_COLUMNS if log.station_point else [])
    rows = []
    for s, (r, p) in log.station_tilt.items():
        row = [s, _fmt(r), _fmt(p), _fmt(log.station_tilt_sigma[s][0]), _fmt(log.station_tilt_sigma[s][1])]
        if log.station_point:
            row += [
                log.station_point.get(s, ""),
                _fmt(log.station_instrument_height_m.get(s)) if s in log.station_point else "",
            ]
        rows.append(row)
    return header, rows


def _measured_parts(log: CampaignLog) -> list[kinds.Kind]:
    """The part kinds some shot measured, in registry order (their shots.csv columns are written)."""
    return [k for k in kinds.parts() if k.name in log.shot_parts and kinds.measured(k.values(log)).any()]


def _has_turns(log: CampaignLog) -> bool:
    return bool(np.isfinite(np.asarray(log.shot_prism_turned, float)).any())


def _needs_version_2(log: CampaignLog) -> bool:
    return (
        bool(log.station_point)
        or bool(np.any(log.shot_target_height_m != 0))
        or not bool(kinds.measured(log.shots_rae).all())
        or bool(_measured_parts(log))
        or _has_turns(log)
        or bool(log.ties)
        or bool(log.shot_sets)
    )


def _written_rows(log: CampaignLog) -> list[int]:
    """The shots.csv row each shot is written to (header = row 1)."""
    return list(range(2, log.n_shots + 2))


def write_log(
    log: CampaignLog,
    log_dir: str | os.PathLike[str],
    extra_files: dict[str, tuple[list[str], list[list[object]]]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a log folder through the one atomic writer (a scratch sibling renamed into place); an
    existing non-empty folder or a file is refused unless ``overwrite``.  ``log.yaml`` is written when
    the log needs format 2 or its settings differ from format 1's."""
    target = Path(log_dir)
    settings = log.settings
    if _needs_version_2(log) and settings.format_version < 2:
        settings = settings.model_copy(update={"format_version": 2})
    with atomic_output_dir(target, overwrite=overwrite) as tmp:
        _write_csv(tmp / "shots.csv", *_shot_table(log))
        _write_csv(tmp / "stations.csv", *_station_table(log))
        _write_csv(
            tmp / "control.csv",
            CONTROL_COLUMNS + CONTROL_SIGMA_COLUMNS,
            [
                [
                    c.name,
                    *(_fmt(v) for v in c.xyz_m),
                    _fmt(c.yaw_rad),
                    *(_fmt(v) for v in c.sigma_xyz_m),
                    _fmt(c.sigma_yaw_rad),
                ]
                for c in log.control.values()
            ],
        )
        if log.odometry:
            _write_csv(
                tmp / "odometry.csv",
                ODOMETRY_COLUMNS,
                [[a, b, _fmt(f), _fmt(left), _fmt(d)] for a, b, f, left, d in log.odometry],
            )
        if log.approximate_xyz_m:
            datum = [log.datum_axes.get(n, "") for n in log.approximate_xyz_m] if log.datum_axes else []
            _write_csv(
                tmp / "approximate.csv",
                APPROXIMATE_COLUMNS + (APPROXIMATE_DATUM_COLUMNS if datum else []),
                [
                    [n, *(_fmt(float(v)) for v in xyz), *datum[k : k + 1]]
                    for k, (n, xyz) in enumerate(log.approximate_xyz_m.items())
                ],
            )
        if settings != version_1_settings():
            atomic_write_text(tmp / SETTINGS_FILE, yaml.safe_dump(settings_document(settings), sort_keys=False))
        tables = {**tie_tables(log.ties, log.tie_covariance), **shot_set_table(log.shot_sets, _written_rows(log))}
        for name, (header, rows) in {**tables, **(extra_files or {})}.items():
            _write_csv(tmp / name, header, rows)
    return target
