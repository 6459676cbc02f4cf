"""Import a GNU Gama ``gama-local`` network (XML, ``.gkf``) as a campaign log (format 2).

What maps to what (units and conventions from Gama's input manual, folded into docs/campaign_log.md;
each kind's element is read by its entry's codec, ``kinds.Kind.gama`` / ``kinds.TieKind.gama`` in
cpsgraph/campaign/gama_kinds.py, and this module loops over the registry):

* points: ``x``/``y`` along the axes named by ``axes-xy`` (``ne`` = x north, y east; any of the eight
  orientations) -> ENU (x east, y north, z up); ``fix`` coordinates -> control with sigma 0;
  ``adj`` coordinates -> unknowns (a partly fixed point gets a weak 10 km prior on its free part);
* ``<obs from=...>``: one set of directions shares an orientation unknown -> one station (a setup over
  the point ``from`` at its instrument height ``from_dh``) whose yaw is that unknown; its directions,
  slope distances and zenith angles to one target (same ``to_dh``) form one shot row;
* direction ``d`` -> azimuth ``-d`` for clockwise (``angles="left-handed"``, the default) or ``+d``;
  zenith angle ``z`` -> elevation ``90 deg - z``; slope distance -> range; horizontal distance
  (``<distance>``) -> the shot's horizontal-distance part (``hdist_m``); ``to_dh`` -> target height;
* ``<angle bs fs>`` -> a setup of its own with two directions of sigma/sqrt(2) each (the same
  information: the free orientation takes one of the two equations);
* angles in gon (sigmas in cc) or ``d-m-s`` strings (sigmas in arcseconds); distances in m, their
  sigmas in mm, defaults ``a [b [c]]`` = a + b * D_km^c.

Gama leaves out observations whose absolute term (from approximate coordinates) exceeds ``tol-abs``
and coordinates that no observation determines; so does the importer, one note line each (the
approximate coordinates by Gama's rule: estimation/gama_approximate.py; the screening:
estimation/screening.py).

Heights (``heights=``): ``"exact"`` (the default) keeps ``from_dh``/``to_dh`` as setup and prism ties,
so every shot is modelled from the instrument centre to the reflector; ``"gama"`` reduces each slope
distance and zenith angle to the marks before the adjustment, as gama-local does (its reduced values
are the ``<obs>`` of its output): with d = s sin z, v = s cos z of the *measured* pair of the same
shot, z' = atan2(d, v + hi - ht) and s' = hypot(d, v + hi - ht) (1 - ht / R), R = 6 378 137 m.  The
formula is read off Gama's published output (zoltan-test_3d_dms: all 57 reduced zenith angles to
1e-4 cc, all 59 reduced slope distances to 0.3 um; tests/test_gama.py); Gama's manual does not state it.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.gama_kinds import ObsPlace, TieGama
from cpsgraph.campaign.gama_xml import CC_TO_RAD, read_cov_mat
from cpsgraph.campaign.gama_xml import angle_rad as _angle_rad
from cpsgraph.campaign.gama_xml import number as _float
from cpsgraph.campaign.gama_xml import tag as _tag
from cpsgraph.campaign.log import CampaignLog, ControlEntry
from cpsgraph.campaign.settings import LogSettings
from cpsgraph.campaign.shot_sets import ShotSet
from cpsgraph.campaign.ties import Tie
from cpsgraph.errors import LogFormatError
from cpsgraph.geometry import ARCSEC_TO_RAD, wrap_angle

FREE_SIGMA_M = 1e4  # a coordinate Gama adjusts on a partly fixed point
AXES = {"n": (0.0, 1.0), "s": (0.0, -1.0), "e": (1.0, 0.0), "w": (-1.0, 0.0)}
TILT_SIGMA_RAD = 1e-4  # setups are levelled tripods: the tilt is not used by levelled shots
# The radius of gama-local's reduction of slope distances (fitted to its output: the WGS84 semi-major
# axis reproduces all 59 reduced distances of zoltan-test_3d_dms to 0.3 um).
GAMA_EARTH_RADIUS_M = 6378137.0
HEIGHT_MODELS = ("exact", "gama")


def _all() -> range:
    """A row's components: every shot kind, in registry order (read at call time: a kind registered
    later is a component too)."""
    return range(len(kinds.KINDS))


_DIRECTION = kinds.BY_NAME["azimuth"].index  # the kind that orients a setup (its yaw's unknown)


def _unmeasured() -> list[float]:
    return [kinds.NOT_MEASURED] * len(kinds.KINDS)


@dataclass
class _Row:
    station: str
    target: str
    rae: list[float]  # range, azimuth, elevation, horizontal distance (NaN: not measured)
    sigma: list[float]
    target_height_m: float | None
    element: str  # for messages: "z-angle 1003 -> 04-1125 (obs set 33)"
    labels: list[str] = field(default_factory=lambda: [""] * len(kinds.KINDS))
    set_part: dict[int, tuple[int, int]] = field(default_factory=dict)  # component -> (<cov-mat> set, position)


@dataclass
class GamaImport:
    log: CampaignLog
    notes: list[str]  # one line per thing left out (as Gama does)
    tol_abs_m: float
    _reader: _Reader
    _control: dict[str, ControlEntry]
    # per shot: the Gama element of range, azimuth, elevation, horizontal distance
    labels: list[list[str]] = field(default_factory=list)

    @property
    def axes_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Gama's x and y axes as ENU unit vectors (``axes-xy``)."""
        return self._reader.ax, self._reader.ay

    @property
    def held_heights(self) -> dict[str, float]:
        """Adjusted points whose height no observation determines -> the height they are held at."""
        return dict(self._reader.held_heights)

    def hold_heights(self, approximate_xyz_m: dict[str, np.ndarray]) -> GamaImport:
        """The log with the height of every adjusted point that nothing determines (a 2-D network's
        points) held, its x, y free under a weak prior centred on the approximate coordinates."""
        if not self._reader.held_heights:
            return self
        control = dict(self._control)
        for name, z in self._reader.held_heights.items():
            e, n = np.asarray(approximate_xyz_m[name], float)[:2]
            control[name] = ControlEntry(
                name, np.array([e, n, z]), None, np.array([FREE_SIGMA_M, FREE_SIGMA_M, 0.0]), 0.0
            )
        log = _to_log(self._reader, control, self._reader.rows)
        return GamaImport(log, self.notes, self.tol_abs_m, self._reader, control, self.labels)

    def leave_out(self, components: list[tuple[int, int, float]], singular: tuple[str, ...] = ()) -> GamaImport:
        """The log without the given (shot, component, absolute term m), one note line each, and
        without the ``singular`` points (whose x, y the observations left cannot determine: Gama's
        "singular coordinates xy") and every observation still on them, one note each."""
        rows = [
            _Row(
                r.station,
                r.target,
                list(r.rae),
                list(r.sigma),
                r.target_height_m,
                r.element,
                r.labels,
                dict(r.set_part),
            )
            for r in self._reader.rows
        ]
        notes = list(self.notes)
        for i, k, term in components:  # k: 0 range, 1 azimuth, 2 elevation, 3 horizontal distance
            rows[i].rae[k] = math.nan
            notes.append(
                f"{rows[i].labels[k]}: left out, absolute term {term * 1e3:.0f} mm "
                f"> tol-abs {self.tol_abs_m * 1e3:g} mm"
            )
        for name in singular:
            notes.append(f"point {name}: left out, the observations left cannot determine its x, y (Gama: singular)")
            for row in (r for r in rows if name in (r.target, self._reader.setups[r.station][0])):
                for k in (k for k in _all() if kinds.is_measured(row.rae[k])):
                    row.rae[k] = math.nan
                    notes.append(f"{row.labels[k]}: left out with point {name}")
        kept = _orient_or_leave_out([r for r in rows if any(kinds.is_measured(v) for v in r.rae)], self._reader, notes)
        labels = [
            [label if kinds.is_measured(v) else "" for label, v in zip(r.labels, r.rae, strict=True)] for r in kept
        ]
        control = _observed_control(self._control, kept, self._reader, notes, said=frozenset(singular))
        log = _to_log(self._reader, control, kept)
        return GamaImport(log, notes, self.tol_abs_m, self._reader, control, labels)


def _orient_or_leave_out(rows: list[_Row], reader: _Reader, notes: list[str]) -> list[_Row]:
    """A setup whose directions were all left out has a yaw nothing determines (the log would not
    solve: alex-2015-05-17's setup at 49).  Its horizontal distances (and slope distances without
    heights) are symmetric: they join a setup at the target that has directions, as the reverse
    shot; its other components are left out, one note each."""
    oriented = {r.station for r in rows if kinds.is_measured(r.rae[_DIRECTION])}
    out: list[_Row] = []
    for row in rows:
        if row.station in oriented:
            out.append(row)
            continue
        point, height = reader.setups[row.station]
        host = next((s for s in reader.setups if s in oriented and reader.setups[s][0] == row.target), None)
        heights = bool(height or row.target_height_m)
        symmetric = [k.index for k in kinds.KINDS if k.reversible and not (heights and k.depends_on_heights)]
        prism = 0.0 if any(kinds.KINDS[k].depends_on_heights for k in symmetric) else None
        reverse = _Row(host or "", point, _unmeasured(), _unmeasured(), prism, row.element)
        for k in _all():
            if not kinds.is_measured(row.rae[k]):
                continue
            if host is not None and k in symmetric:
                reverse.rae[k], reverse.sigma[k], reverse.labels[k] = row.rae[k], row.sigma[k], row.labels[k]
                continue
            notes.append(f"{row.labels[k]}: left out, its set has no direction left to orient it")
        if host is not None and any(kinds.is_measured(v) for v in reverse.rae):
            notes.append(f"{row.element}: kept as the reverse distance from the setup {host} at {row.target}")
            out.append(reverse)
    return out


def _observed_control(
    control: dict[str, ControlEntry],
    rows: list[_Row],
    reader: _Reader,
    notes: list[str],
    said: frozenset[str] = frozenset(),
) -> dict[str, ControlEntry]:
    """Control without the points no observation is left on (a log names only points it observes;
    a fixed point whose every observation tol-abs leaves out), one note each."""
    used = _used_points(reader, rows)
    for name in control:
        if name not in used and name not in said:  # said: already noted why
            notes.append(f"point {name}: left out, no observation of it is left")
    return {name: entry for name, entry in control.items() if name in used}


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            root = ET.parse(path).getroot()
        except (OSError, ET.ParseError) as exc:
            raise LogFormatError(f"{path}: not a readable gama-local XML file ({exc})") from None
        network = next((e for e in root.iter() if _tag(e) == "network"), None)
        if network is None:
            raise LogFormatError(f"{path}: no <network> element")
        self.network = network
        axes = network.get("axes-xy", "ne")
        if len(axes) != 2 or axes[0] not in AXES or axes[1] not in AXES or (axes[0] in "ns") == (axes[1] in "ns"):
            raise LogFormatError(f"{path}: axes-xy={axes!r} is not one of ne sw es wn en nw se ws")
        self.ax, self.ay = np.array(AXES[axes[0]]), np.array(AXES[axes[1]])
        angles = network.get("angles", "left-handed")
        if angles not in ("left-handed", "right-handed"):
            raise LogFormatError(f"{path}: angles={angles!r} is not left-handed or right-handed")
        self.sense = -1.0 if angles == "left-handed" else 1.0  # clockwise directions -> CCW azimuths
        parameters = next((e for e in network if _tag(e) == "parameters"), None)
        self.tol_abs_m = 1e-3 * (
            _float(path, parameters, "tol-abs", "parameters", 1000.0) if parameters is not None else 1000.0
        )
        # Gama's a priori sigma0 in mm (default 10): the sigma of a levelling section of 1 km
        self.sigma_apr_mm = (
            _float(path, parameters, "sigma-apr", "parameters", 10.0) if parameters is not None else 10.0
        )
        self.po = next((e for e in network if _tag(e) == "points-observations"), None)
        if self.po is None:
            raise LogFormatError(f"{path}: no <points-observations> element")
        self.rows: list[_Row] = []
        self.setups: dict[str, tuple[str, float | None]] = {}  # station -> (point, instrument height)
        self.set_count: dict[str, int] = {}
        self.points: dict[str, dict] = {}
        self.held_heights: dict[str, float] = {}  # adjusted points whose height nothing determines
        self.ties: list[Tie] = []  # height differences, azimuths, vectors, observed coordinates
        self.tie_cov: dict[int, np.ndarray] = {}  # set -> its covariance (a <cov-mat>), SI units
        self.tie_elements: list[str] = []  # per tie: the Gama element, for messages
        self.shot_cov: list[np.ndarray] = []  # per correlated obs set (<cov-mat>): its covariance, SI units
        self.datum: dict[str, str] = {}  # constrained points (adj in capitals) -> their datum axes

    # -- sigmas ------------------------------------------------------------------------------------
    def angle_sigma(self, element: ET.Element, default_name: str, is_dms: bool, what: str) -> float:
        value = _float(self.path, element, "stdev", what)
        if value is None:
            value = _float(self.path, self.po, default_name, "points-observations")
        if value is None or value <= 0:
            raise LogFormatError(f"{self.path}: {what}: no positive stdev (and no {default_name})")
        return value * (ARCSEC_TO_RAD if is_dms else CC_TO_RAD)

    def distance_sigma(self, element: ET.Element, distance_m: float, what: str) -> float:
        value = _float(self.path, element, "stdev", what)
        if value is None:
            model = self.po.get("distance-stdev")
            if model is None:
                raise LogFormatError(f"{self.path}: {what}: no stdev (and no distance-stdev)")
            try:
                abc = [float(v) for v in model.split()]
            except ValueError:
                raise LogFormatError(f"{self.path}: distance-stdev={model!r} is not 'a [b [c]]'") from None
            a, b, c = (abc + [0.0, 1.0][len(abc) - 1 :])[:3] if len(abc) < 3 else abc[:3]
            value = a + b * (distance_m / 1000.0) ** c
        if value <= 0:
            raise LogFormatError(f"{self.path}: {what}: stdev must be positive")
        return 1e-3 * value

    # -- points ------------------------------------------------------------------------------------
    def read_points(self) -> None:
        for element in self.po:
            if _tag(element) != "point":
                continue
            name = element.get("id")
            if not name:
                raise LogFormatError(f"{self.path}: <point> without id")
            what = f"point {name}"
            x, y, z = (_float(self.path, element, c, what) for c in ("x", "y", "z"))
            fix = element.get("fix", "").lower()
            adj = element.get("adj", "")
            self.points[name] = {"x": x, "y": y, "z": z, "fix": fix, "adj": adj}

    def enu(self, x: float, y: float) -> tuple[float, float]:
        e, n = x * self.ax + y * self.ay
        return float(e), float(n)

    # -- observations ------------------------------------------------------------------------------
    def _new_station(self, point: str, height: float | None) -> str:
        k = self.set_count.get(point, 0) + 1
        self.set_count[point] = k
        name = f"{point}@{k}"
        self.setups[name] = (point, height)
        return name

    def _slot(self, station: str, target: str, component: int, height: float | None, what: str, first_row: int) -> _Row:
        for row in reversed(self.rows[first_row:]):
            if row.station != station or row.target != target or kinds.is_measured(row.rae[component]):
                continue
            if height is not None and row.target_height_m is not None and row.target_height_m != height:
                continue
            if height is not None:
                row.target_height_m = height
            return row
        row = _Row(station, target, _unmeasured(), _unmeasured(), height, what)
        self.rows.append(row)
        return row

    def read_obs_set(self, index: int, obs: ET.Element) -> None:
        origin = obs.get("from")
        set_dh = _float(self.path, obs, "from_dh", f"obs set {index}")
        first_row = len(self.rows)
        stations: dict[str, str] = {}  # standpoint -> its setup in this set (observations with their own from)
        cov = next((e for e in obs if _tag(e) == "cov-mat"), None)
        slots: list[tuple[_Row, int, float]] | None = [] if cov is not None else None
        for n, element in enumerate(obs):
            kind = _tag(element)
            if kind == "cov-mat":
                continue
            ties = _in_obs_tie_readers()
            if slots is not None and (kind == "angle" or kind in ties):
                raise LogFormatError(f"{self.path}: obs set {index}: a correlated <{kind}> is not supported")
            if kind == "angle":  # two directions of a setup of its own
                self._read_angle(index, origin, set_dh, element)
                continue
            if kind in ties:
                ties[kind].read(self, element, ObsPlace(index, n, origin))
                continue
            entry = _shot_kinds().get(kind)
            if entry is None:
                raise LogFormatError(f"{self.path}: obs set {index}: <{kind}> is not supported by the importer")
            target = element.get("to")
            source = element.get("from", origin)
            what = f"{kind} {source} -> {target} (obs set {index}, element {n + 1})"
            if not target or not source:
                raise LogFormatError(f"{self.path}: {what}: needs from and to")
            dh = _float(self.path, element, "from_dh", what, set_dh)
            # An observation with its own from (a set of distances from several standpoints, Gama's manual;
            # the Krumm/Ghilani example): a setup of its own at that point, one per point in the set (its
            # directions share that setup's orientation); one without directions joins a setup that has
            # them (_merge_unoriented_setups), as a set of distances does.
            station = stations.get(source)
            if station is None:
                station = stations[source] = self._new_station(source, None)
            if entry.depends_on_heights:  # else horizontal: no instrument height
                height = self.setups[station][1]
                if height is None:
                    self.setups[station] = (source, dh or 0.0)
                elif (dh or 0.0) != height:
                    raise LogFormatError(f"{self.path}: {what}: from_dh {dh} differs from the set's {height}")
            to_dh = _float(self.path, element, "to_dh", what)
            slot = self._read_component(entry, element, station, target, to_dh, what, first_row)
            if slots is not None:
                slots.append(slot)
        if slots is not None:
            self._correlate(index, cov, slots)

    def _correlate(self, index: int, cov: ET.Element, slots: list[tuple[_Row, int, float]]) -> None:
        """A ``<cov-mat>`` over the set's observations (mm^2, cc^2 or ss^2, their products): one
        correlated shot set (cpsgraph.campaign.shot_sets) in SI units, signs as the log's values."""
        scale = np.array([unit for _, _, unit in slots])
        C = read_cov_mat(self.path, cov, len(slots), 1.0, f"obs set {index}") * np.outer(scale, scale)
        number = len(self.shot_cov)
        self.shot_cov.append(C)
        for position, (row, k, _) in enumerate(slots):
            if k in row.set_part:
                raise LogFormatError(f"{self.path}: obs set {index}: {row.labels[k]} measured twice in one set")
            row.set_part[k] = (number, position)
            row.sigma[k] = float(np.sqrt(C[position, position]))

    def _read_component(
        self,
        entry: kinds.Kind,
        element: ET.Element,
        station: str,
        target: str,
        to_dh: float | None,
        what: str,
        first_row: int,
    ) -> tuple[_Row, int, float]:
        """The observation into its shot's row (the kind's codec reads it); (row, component, SI value
        per Gama covariance unit)."""
        if element.get("val") is None:
            raise LogFormatError(f"{self.path}: {what}: no val")
        value, sigma, unit = entry.gama.read(self, element, what)
        k = entry.index
        row = self._slot(station, target, k, (to_dh or 0.0) if entry.depends_on_heights else None, what, first_row)
        row.rae[k], row.sigma[k] = value, sigma
        row.labels[k] = what
        return row, k, unit

    def _read_angle(self, index: int, origin: str | None, set_dh: float | None, element: ET.Element) -> None:
        source = element.get("from", origin)
        bs, fs = element.get("bs"), element.get("fs")
        what = f"angle {source}: {bs} -> {fs} (obs set {index})"
        if not (source and bs and fs and element.get("val")):
            raise LogFormatError(f"{self.path}: {what}: needs from, bs, fs and val")
        angle, dms = _angle_rad(self.path, element.get("val"), what)
        sigma = self.angle_sigma(element, "angle-stdev", dms, what) / math.sqrt(2.0)
        station = self._new_station(source, _float(self.path, element, "from_dh", what, set_dh) or 0.0)
        for target, direction in ((bs, 0.0), (fs, angle)):  # two directions of the direction kind
            row = _Row(station, target, _unmeasured(), _unmeasured(), None, what)
            row.rae[_DIRECTION], row.sigma[_DIRECTION] = float(wrap_angle(self.sense * direction)), sigma
            row.labels[_DIRECTION] = what
            self.rows.append(row)

    def add_ties(
        self, parts: list[tuple[str, str, str, float]], variances: list[float] | np.ndarray, what: str
    ) -> None:
        """One set of ties (component, from, to, value SI) with the variances (a list: uncorrelated)
        or the covariance (a matrix) of its parts."""
        number = len({t.set for t in self.ties})
        C = np.asarray(variances, float)
        sigmas = np.sqrt(np.diag(C) if C.ndim == 2 else C)
        for (component, a, b, value), sigma in zip(parts, sigmas, strict=True):
            self.ties.append(Tie(number, component, a, b, value, float(sigma)))
            self.tie_elements.append(what)
        if C.ndim == 2 and np.count_nonzero(C - np.diag(np.diag(C))):
            self.tie_cov[number] = C

    def enu_axes(self) -> list[tuple[int, float]]:
        """(ENU axis, sign) of Gama's x, y, z (axes-xy permutes and turns x, y)."""
        return [(int(np.argmax(np.abs(a))), float(a[np.argmax(np.abs(a))])) for a in (self.ax, self.ay)] + [(2, 1.0)]

    def read_observations(self) -> None:
        for index, obs in enumerate((e for e in self.po if _tag(e) == "obs"), start=1):
            self.read_obs_set(index, obs)
        blocks = _tie_block_readers()
        for element in self.po:
            codec = blocks.get(_tag(element))
            if codec is not None:
                codec.read(self, element, None)
        others = sorted({_tag(e) for e in self.po if _tag(e) not in ("obs", "point", *blocks)})
        if others:
            raise LogFormatError(f"{self.path}: <{others[0]}> is not supported by the importer")
        if not self.rows and not self.ties:
            raise LogFormatError(f"{self.path}: no observations")
        self._merge_unoriented_setups()

    def _merge_unoriented_setups(self) -> None:
        """A set of distances and zenith angles without directions has no orientation unknown in
        Gama, but a setup here has a yaw: its shots join another setup over the same point (one with
        directions or angles, at the same instrument height), which orients them; none is refused."""
        oriented = {r.station for r in self.rows if kinds.is_measured(r.rae[_DIRECTION])}
        for station in [s for s in self.setups if s not in oriented]:
            point, height = self.setups[station]
            host = next(
                (
                    s
                    for s in self.setups
                    if s in oriented
                    and self.setups[s][0] == point
                    and (height is None or self.setups[s][1] in (None, height))
                ),
                None,
            )
            if host is None:
                first = next(r for r in self.rows if r.station == station)
                raise LogFormatError(
                    f"{self.path}: {first.element}: no direction or angle at {point} (at this instrument "
                    "height) orients it; sets of distances only are not supported"
                )
            if height is not None:
                self.setups[host] = (point, height)
            for row in [r for r in self.rows if r.station == station]:
                row.station = host
                self._fold_into_host_row(row)
            del self.setups[station]

    def _fold_into_host_row(self, row: _Row) -> None:
        """Put a moved row's components into the host's row to the same target that lacks them (one
        shot: the azimuth and the horizontal distance of a point together locate it at the start)."""
        measured = [k for k in _all() if kinds.is_measured(row.rae[k])]
        for other in self.rows:
            if other is row or other.station != row.station or other.target != row.target:
                continue
            if any(kinds.is_measured(other.rae[k]) for k in measured):
                continue
            heights = any(kinds.KINDS[k].depends_on_heights for k in measured)
            if heights and other.target_height_m not in (None, row.target_height_m):
                continue
            for k in measured:
                other.rae[k], other.sigma[k], other.labels[k] = row.rae[k], row.sigma[k], row.labels[k]
            if other.target_height_m is None:
                other.target_height_m = row.target_height_m
            self.rows.remove(row)
            return


def _shot_kinds() -> dict[str, kinds.Kind]:
    """gama-local element of an ``<obs>`` -> the shot kind it is read as (the registry's codecs)."""
    return {e: k for k in kinds.KINDS for e in k.gama.elements}


def _tie_codecs() -> list[TieGama]:
    return [k.gama for k in kinds.TIE_KIND_BY_NAME.values() if k.gama is not None]


def _in_obs_tie_readers() -> dict[str, TieGama]:
    """Elements of an ``<obs>`` that are ties (an azimuth: no orientation unknown) -> their codec."""
    return {c.element: c for c in _tie_codecs() if c.in_obs}


def _tie_block_readers() -> dict[str, TieGama]:
    """Blocks of ``<points-observations>`` that are ties (height differences, vectors ...) -> their codec."""
    return {c.element: c for c in _tie_codecs() if not c.in_obs}


def _z_determined(reader: _Reader, point: str) -> bool:
    """A height is determined by a slope distance or zenith angle at either end (directions are
    horizontal: a point reached by directions only has no height)."""
    for row in reader.rows:
        at_end = row.target == point or reader.setups[row.station][0] == point
        if at_end and any(kinds.is_measured(row.rae[k.index]) for k in kinds.KINDS if k.depends_on_heights):
            return True
    return any(point in t.points and "z" in _determines(t) for t in reader.ties)


def _determines(tie: Tie) -> str:
    """The coordinates a tie part determines ("xy", "z": its kind's entry)."""
    kind, axis = kinds.TIE_PARTS[tie.component]
    return kind.determines[axis] if kind.determines else ""


def _xy_determined(reader: _Reader, point: str) -> bool:
    """x, y are determined by any shot at either end, or a tie that measures them (a point reached by
    height differences alone is a levelling benchmark: Gama adjusts its z only)."""
    if any(row.target == point or reader.setups[row.station][0] == point for row in reader.rows):
        return True
    return any(point in t.points and "xy" in _determines(t) for t in reader.ties)


def _used_points(reader: _Reader, rows: list[_Row]) -> set[str]:
    return (
        {r.target for r in rows}
        | {reader.setups[r.station][0] for r in rows}
        | {p for t in reader.ties for p in t.points}
    )


def _levelling_heights(reader: _Reader) -> dict[str, float]:
    """Heights carried along the height differences (and vector z) from every point whose z the file
    gives: the centre of the weak prior on a levelling point's adjusted height (an approximate height)."""
    heights = {n: p["z"] for n, p in reader.points.items() if p["z"] is not None}
    changed = True
    while changed:
        changed = False
        for t in reader.ties:
            if t.component not in ("height_difference", "vector_z"):
                continue
            a, b = t.points
            if (a in heights) != (b in heights):
                if a in heights:
                    heights[b] = heights[a] + t.value
                else:
                    heights[a] = heights[b] - t.value
                changed = True
    return heights


def _levelling_control(reader: _Reader, name: str, p: dict, heights: dict[str, float]) -> ControlEntry:
    """A point whose x, y nothing determines: x, y held (at the file's, else 0), z fixed or adjusted."""
    fixed_z = "z" in p["fix"]
    if fixed_z and p["z"] is None:
        raise LogFormatError(f"{reader.path}: point {name}: fix={p['fix']!r} without z")
    e, n = reader.enu(p["x"], p["y"]) if p["x"] is not None and p["y"] is not None else (0.0, 0.0)
    z = heights.get(name, 0.0)
    return ControlEntry(name, np.array([e, n, z]), None, np.array([0.0, 0.0, 0.0 if fixed_z else FREE_SIGMA_M]), 0.0)


def _datum_point(reader: _Reader, name: str, p: dict, notes: list[str]) -> None:
    """Gama's constrained coordinates (``adj`` in capitals, not fixed): the free network's datum points,
    the minimum norm of whose corrections from the file's coordinates defines the datum."""
    axes = "".join(c.lower() for c in p["adj"] if c.isupper() and c.lower() not in p["fix"])
    if not axes:
        return
    if axes != "z" and (p["x"] is None or p["y"] is None):
        raise LogFormatError(
            f"{reader.path}: point {name}: adj={p['adj']!r} without x and y: a constrained point needs its "
            "approximate coordinates (the reference of the datum's minimum norm)"
        )
    reader.datum[name] = axes
    notes.append(f"point {name}: adj={p['adj']!r}: a datum point (minimum norm of its {axes} corrections)")


def _control(reader: _Reader, notes: list[str]) -> dict[str, ControlEntry]:
    used = {r.target for r in reader.rows} | {p for p, _ in reader.setups.values()} | _used_points(reader, [])
    control: dict[str, ControlEntry] = {}
    heights = _levelling_heights(reader) if reader.ties else {}
    for name, p in reader.points.items():
        if name not in used:
            continue
        if reader.ties and not _xy_determined(reader, name):
            control[name] = _levelling_control(reader, name, p, heights)
            _datum_point(reader, name, {**p, "adj": p["adj"].replace("X", "").replace("Y", "")}, notes)
            continue
        fix = p["fix"]
        fixed_xy, fixed_z = "xy" in fix, "z" in fix
        _datum_point(reader, name, p, notes)
        if not (fixed_xy or fixed_z):
            if not _z_determined(reader, name):  # a point of a 2-D network: Gama adjusts its x, y only
                reader.held_heights[name] = 0.0 if p["z"] is None else p["z"]
                notes.append(
                    f"point {name}: height determined by no observation (only directions or horizontal "
                    f"distances reach it); held at z = {reader.held_heights[name]:g} m, as Gama leaves it out"
                )
            continue
        if fixed_xy and (p["x"] is None or p["y"] is None):
            raise LogFormatError(f"{reader.path}: point {name}: fix={fix!r} without x and y")
        if fixed_z and not fixed_xy:  # a fixed height under adjusted x, y: held like a 2-D point's
            if p["z"] is None:
                raise LogFormatError(f"{reader.path}: point {name}: fix={fix!r} without z")
            reader.held_heights[name] = p["z"]
            continue
        e, n = reader.enu(p["x"], p["y"]) if fixed_xy else (0.0, 0.0)
        z = p["z"]
        sigma = [0.0 if fixed_xy else FREE_SIGMA_M] * 2
        if fixed_z:
            if z is None:
                raise LogFormatError(f"{reader.path}: point {name}: fix={fix!r} without z")
            sigma.append(0.0)
        elif _z_determined(reader, name):
            sigma.append(FREE_SIGMA_M)
            notes.append(
                f"point {name}: height adjusted under a weak {FREE_SIGMA_M:g} m prior "
                "(Gama: free z on a fixed-xy point)"
            )
        else:
            z = 0.0 if z is None else z
            sigma.append(0.0)
            notes.append(
                f"point {name}: height determined by no observation (only directions or horizontal distances "
                "reach it); "
                f"held at z = {z:g} m, as Gama leaves it out"
            )
        control[name] = ControlEntry(name, np.array([e, n, z if z is not None else 0.0]), None, np.array(sigma), 0.0)
    return control


def _to_log(reader: _Reader, control: dict[str, ControlEntry], rows: list[_Row]) -> CampaignLog:
    stations = list(dict.fromkeys(r.station for r in rows))
    n_kinds = len(kinds.KINDS)
    shots = kinds.shot_fields(
        np.array([r.rae for r in rows], float).reshape(-1, n_kinds),
        np.array([r.sigma for r in rows], float).reshape(-1, n_kinds),
    )
    return CampaignLog(
        [r.station for r in rows],
        [r.target for r in rows],
        shots["shots_rae"],
        np.nan_to_num(shots["shot_sigmas_rae"], nan=1.0),
        {s: (0.0, 0.0) for s in stations},
        {s: (TILT_SIGMA_RAD, TILT_SIGMA_RAD) for s in stations},
        control,
        source=str(reader.path),
        settings=LogSettings(total_station={"min_range_m": 0.0, "max_range_m": 1e5}),
        shot_target_height_m=np.array([r.target_height_m or 0.0 for r in rows], float),
        station_point={s: reader.setups[s][0] for s in stations},
        station_instrument_height_m={s: reader.setups[s][1] or 0.0 for s in stations},
        shot_parts=shots["shot_parts"],
        approximate_xyz_m=_approximate(reader, control, rows),
        ties=list(reader.ties),
        tie_covariance=dict(reader.tie_cov),
        shot_sets=_shot_sets(reader, rows),
        datum_axes={n: a for n, a in reader.datum.items() if n in _used_points(reader, rows)},
    )


def _shot_sets(reader: _Reader, rows: list[_Row]) -> list[ShotSet]:
    """The correlated obs sets over the rows kept: each over its measured parts' marginal covariance."""
    found: dict[int, list[tuple[int, tuple[int, int]]]] = {}
    for i, row in enumerate(rows):
        for k, (number, position) in row.set_part.items():
            if kinds.is_measured(row.rae[k]):
                found.setdefault(number, []).append((position, (i, k)))
    out = []
    for number, parts in sorted(found.items()):
        parts.sort()
        index = [p for p, _ in parts]
        out.append(ShotSet(tuple(part for _, part in parts), reader.shot_cov[number][np.ix_(index, index)]))
    return out


def _approximate(reader: _Reader, control: dict[str, ControlEntry], rows: list[_Row]) -> dict[str, np.ndarray]:
    """The x, y (and z) the file gives on adjusted points: Gama's approximate coordinates, the
    initial values where the sequential initialisation cannot place a point."""
    used = _used_points(reader, rows)
    out: dict[str, np.ndarray] = {}
    for name, p in reader.points.items():
        # a point under a weak prior (a held height's x, y) is adjusted: its file coordinates are Gama's
        # approximate ones (the reference of a free network's minimum norm, of an S-transformation)
        adjusted = name not in control or name in reader.datum or bool(np.all(control[name].sigma_xyz_m[:2] > 0))
        if name in used and adjusted and p["x"] is not None and p["y"] is not None:
            out[name] = np.array([*reader.enu(p["x"], p["y"]), math.nan if p["z"] is None else p["z"]])
        elif name in used and name in reader.datum and name in control:  # a levelling point: x, y held
            out[name] = np.array([*control[name].xyz_m[:2], math.nan if p["z"] is None else p["z"]])
    return out


def reduce_heights_like_gama(reader: _Reader) -> None:
    """Reduce every slope distance and zenith angle to the marks (instrument and target heights 0)
    from the measured pair of its shot, as gama-local does (module docstring); directions need no
    reduction.  A component whose shot lacks the other one cannot be reduced so and is refused."""
    for row in reader.rows:
        hi = reader.setups[row.station][1] or 0.0
        ht = row.target_height_m or 0.0
        s, el = row.rae[0], row.rae[2]
        if hi == 0.0 and ht == 0.0:
            continue
        if kinds.is_measured(s) != kinds.is_measured(el):
            raise LogFormatError(
                f"{reader.path}: {row.element}: --heights gama reduces a slope distance with the zenith "
                "angle of the same shot (and back); this one has no partner: use --heights exact"
            )
        if not kinds.is_measured(s):
            continue
        d, v = s * math.cos(el), s * math.sin(el) + hi - ht
        row.rae[0] = math.hypot(d, v) * (1.0 - ht / GAMA_EARTH_RADIUS_M)
        row.rae[2] = math.atan2(v, d)
        row.target_height_m = 0.0
    for station, (point, _) in reader.setups.items():
        reader.setups[station] = (point, 0.0)


def import_gama(path: str | Path, heights: str = "exact") -> GamaImport:
    """Read a gama-local network into a campaign log; ``notes`` say what is left out.  The screening
    of gross absolute terms needs approximate coordinates (the estimation stage): see
    :func:`cpsgraph.estimation.screening.gross_absolute_terms` and :meth:`GamaImport.leave_out`.
    ``heights``: ``"exact"`` (setup and prism ties) or ``"gama"`` (reduced to the marks as Gama does)."""
    if heights not in HEIGHT_MODELS:
        raise LogFormatError(f"heights={heights!r} is not one of {', '.join(HEIGHT_MODELS)}")
    reader = _Reader(Path(path))
    reader.read_points()
    reader.read_observations()
    if heights == "gama":
        reduce_heights_like_gama(reader)
    notes: list[str] = []
    control = _control(reader, notes)
    if not control and not reader.datum and not any(t.kind.name == "coordinate" for t in reader.ties):
        raise LogFormatError(
            f"{path}: free network (no fixed coordinates, no observed coordinates) without constrained points "
            '(adj in capitals, e.g. adj="XY"): nothing defines its datum'
        )
    labels = [list(r.labels) for r in reader.rows]
    return GamaImport(_to_log(reader, control, reader.rows), notes, reader.tol_abs_m, reader, control, labels)
