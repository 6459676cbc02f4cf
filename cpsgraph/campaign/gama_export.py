"""Export a levelled campaign log as a GNU Gama ``gama-local`` network, to cross-check it in Gama.

Written with ``axes-xy="en"`` and ``angles="right-handed"`` (x east, y north, directions counter-
clockwise: a log azimuth is a Gama direction as it is), angles in gon with sigmas in cc, distances
in m with sigmas in mm.  Each stop becomes one ``<obs>`` set (its yaw is the set's orientation
unknown) from the point it stands over (or from a point named after the stop); each kind a shot
measured is written by its codec (``kinds.Kind.gama``, cpsgraph/campaign/gama_kinds.py): range,
azimuth and elevation become ``s-distance``, ``direction`` and ``z-angle`` (a kind that depends on
heights with ``from_dh``/``to_dh``), a horizontal distance (``hdist_m``) a ``distance``.  A stop
holding a correlated shot set (shots_cov.csv) gets the ``<cov-mat>`` of its ``<obs>``: the set's
covariance and the other shots' variances, in Gama's units and signs (the codecs' covariance units).
Control with sigma 0 is ``fix``ed, a
coordinate under a prior of sigma >= 1 km (the importer's stand-in for "adjusted") is ``adj``usted;
other sigmas (weighted control) and instrument-frame shots have no gama-local counterpart and are refused.

A stop whose yaw the control fixes (every simulated log's first stop) has no orientation unknown, and
gama-local has no fixed orientation: its directions become ``azimuth`` observations (yaw + direction,
same sigma; Gama counts an azimuth from north, its y axis here, counter-clockwise: measured, without
the -90 deg the network came out turned 90 deg about the fixed stop), which is the same equation
per shot with no unknown, so the same adjustment and the same degrees of freedom.
A slope distance with an instrument or target height but no zenith angle of the same shot is
written with a one-line warning: gama-local reduces slope distances to the marks with the zenith
angle and drops the ones it cannot reduce, silently (measured: 11 mm and dof 151 instead of 153).  Adjusted points
carry the log's approximate coordinates (approximate.csv), if any, as Gama's; a free network's datum
points (approximate.csv's datum column) are Gama's constrained points (``adj="XY"`` etc.).

Ties (ties.csv), each set written by its kind's codec (``kinds.TieKind.gama``): a set of height
differences becomes ``<height-differences>`` (its ``<cov-mat>`` in mm^2 when correlated), an azimuth
an ``<azimuth>`` in an ``<obs>`` of its own (counter-clockwise from north here: the negated log
azimuth, which is clockwise), a set of whole vectors ``<vectors>`` and a set of observed coordinates
``<coordinates>``, each with its ``<cov-mat>`` (mm^2).  A set that mixes kinds, or
vectors without all of dx, dy, dz in order, has no gama-local counterpart and is refused.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cpsgraph.campaign import kinds
from cpsgraph.campaign.gama_xml import write_cov_mat as _cov_mat
from cpsgraph.campaign.log import CampaignLog
from cpsgraph.campaign.ties import set_covariance, tie_sets
from cpsgraph.errors import LogFormatError

FREE_SIGMA_M = 1e3  # a control sigma from this up stands for an adjusted coordinate
GAMA_DATUM_AXES = ("xy", "xyz", "z")  # the constrained coordinates gama-local's adj takes (XY, XYZ, Z)


# A shot's elements in the order the exporter has always written them (direction, s-distance,
# distance, z-angle): the exports of existing logs stay byte for byte what they were.
def export_order() -> list[kinds.Kind]:
    """The shot kinds in the order a shot's elements are written (the codecs' ``export_rank``; read at
    call time, so a kind registered later is written too)."""
    return sorted(kinds.KINDS, key=lambda k: k.gama.export_rank)


Measured = tuple[np.ndarray, np.ndarray]  # (N, kinds) values and sigmas (kinds.measured_values / _sigmas)


def _check(log: CampaignLog) -> None:
    if log.shot_frame != "levelled":
        raise LogFormatError(f"{log.source}: instrument-frame shots have no gama-local counterpart (levelled only)")
    for entry in log.control.values():
        if entry.yaw_rad is not None and entry.sigma_yaw_rad != 0:
            raise LogFormatError(
                f"{log.source}: control {entry.name} weights its yaw (sigma_yaw_rad > 0); gama-local fixes or adjusts"
            )
        sigma = np.asarray(entry.sigma_xyz_m)
        if np.any((sigma > 0) & (sigma < FREE_SIGMA_M)):
            raise LogFormatError(
                f"{log.source}: control {entry.name} is weighted (sigma > 0); gama-local fixes or adjusts"
            )


def _irreducible(log: CampaignLog) -> list[str]:
    """One line per slope distance Gama will drop (heights and no zenith angle to reduce it with)."""
    out = []
    for i, station in enumerate(log.shot_station):
        r, _, el = log.shots_rae[i]
        heights = log.instrument_height_m(station) != 0 or log.shot_target_height_m[i] != 0
        if heights and kinds.is_measured(r) and not kinds.is_measured(el):
            out.append(
                f"{log.source}: shots.csv row {log.shot_rows[i]}: slope distance {station} -> {log.shot_target[i]} "
                "has an instrument or target height but no zenith angle: gama-local will drop it (it reduces "
                "slope distances to the marks with the zenith angle); its adjustment has one observation less"
            )
    return out


def fixed_yaws(log: CampaignLog) -> dict[str, float]:
    """Stops whose yaw the control holds -> that yaw (their directions are exported as azimuths)."""
    return {e.name: float(e.yaw_rad) for e in log.control.values() if e.yaw_rad is not None and e.sigma_yaw_rad == 0}


def _point_of(log: CampaignLog, station: str) -> str:
    return log.station_point.get(station, station)


def _points(log: CampaignLog, network: ET.Element, approximate: dict[str, np.ndarray]) -> None:
    names = list(dict.fromkeys([*log.points, *(_point_of(log, s) for s in log.stations)]))
    for name in names:
        attributes = {"id": name}
        entry = log.control.get(name)
        if entry is not None:
            attributes.update(_coordinates(entry.xyz_m))
            fixed = np.asarray(entry.sigma_xyz_m) == 0
            fix = ("xy" if fixed[0] and fixed[1] else "") + ("z" if fixed[2] else "")
            adj = ("" if fixed[0] and fixed[1] else "xy") + ("" if fixed[2] else "z")
            attributes.update({k: v for k, v in (("fix", fix), ("adj", adj)) if v})
        else:
            attributes["adj"] = "xyz"
            if name in approximate:
                attributes.update(_coordinates(approximate[name]))
        if name in log.datum_axes:
            _datum_point(log, name, attributes)
        ET.SubElement(network, "point", attributes)


def _datum_point(log: CampaignLog, name: str, attributes: dict[str, str]) -> None:
    """A datum point: its datum coordinates are Gama's constrained ones (``adj`` in capitals), at the
    log's approximate coordinates (the reference of the minimum norm)."""
    axes = log.datum_axes[name]
    if axes not in GAMA_DATUM_AXES:
        raise LogFormatError(f"datum point {name}: datum {axes!r}: gama-local constrains only xy, xyz or z")
    adj = attributes.get("adj", "")
    attributes["adj"] = "".join(c.upper() if c in axes else c for c in adj)
    attributes.update(_coordinates(log.approximate_xyz_m[name]))


def _coordinates(xyz_m: np.ndarray | tuple[float, float, float]) -> dict[str, str]:
    """The known coordinates as point attributes; an unknown one (NaN: a 2-D network's z) is left out,
    since gama-local refuses ``z="nan"``."""
    return {c: repr(float(v)) for c, v in zip("xyz", xyz_m, strict=True) if not math.isnan(v)}


def _observation_set(
    log: CampaignLog, station: str, shots: list[int], parent: ET.Element, yaw: float | None, measured: Measured
) -> None:
    """One ``<obs>`` of the stop's shots, each kind written by its codec (kinds.Kind.gama); the shot
    sets among them as the set's ``<cov-mat>``."""
    obs = ET.SubElement(parent, "obs", {"from": _point_of(log, station)})
    hi = repr(float(log.instrument_height_m(station)))
    values, sigmas = measured
    written: list[tuple[int, int, float]] = []  # (shot, kind, SI value of one Gama covariance unit)
    for i in shots:
        target, ht = log.shot_target[i], repr(float(log.shot_target_height_m[i]))
        heights = {"from_dh": hi, "to_dh": ht}
        for kind in export_order():
            value = values[i, kind.index]
            if not kinds.is_measured(value):
                continue
            element, attributes, unit = kind.gama.write(value, sigmas[i, kind.index], yaw)
            ET.SubElement(obs, element, {"to": target, **attributes, **(heights if kind.depends_on_heights else {})})
            written.append((i, kind.index, unit))
    if any(i in _set_of_shot(log) for i in shots):
        _obs_cov_mat(log, station, obs, written, sigmas, yaw)


def _set_of_shot(log: CampaignLog) -> dict[int, int]:
    return {i: n for n, shot_set in enumerate(log.shot_sets) for i in shot_set.shots}


def _obs_cov_mat(
    log: CampaignLog,
    station: str,
    obs: ET.Element,
    written: list[tuple[int, int, float]],
    sigmas: np.ndarray,
    yaw: float | None,
) -> None:
    """The ``<cov-mat>`` of an ``<obs>`` holding shot sets, in the order its elements were written and
    Gama's units (mm, cc, signed as the codecs say): each set's covariance, the other shots' variances."""
    if yaw is not None:  # its directions are azimuths: a correlated <azimuth> the importer refuses
        raise LogFormatError(
            f"{log.source}: stop {station}: a correlated shot set (shots_cov.csv) on a stop whose yaw is fixed "
            "is not exported (its directions would be correlated azimuths)"
        )
    sets = log.shot_sets
    of_part = {part: (n, p) for n, shot_set in enumerate(sets) for p, part in enumerate(shot_set.parts)}
    units = np.array([unit for _, _, unit in written])
    C = np.diag([float(sigmas[i, k]) ** 2 for i, k, _ in written])
    for a, (i, k, _) in enumerate(written):
        for b, (j, m, _) in enumerate(written):
            (s, p), (t, q) = of_part.get((i, k), (-1, a)), of_part.get((j, m), (-2, b))
            if s == t:
                C[a, b] = sets[s].covariance[p, q]
    _cov_mat(obs, C / np.outer(units, units), 1.0)


def export_gama(
    log: CampaignLog,
    path: str | Path,
    approximate_xyz_m: dict[str, np.ndarray] | None = None,
    warnings: list[str] | None = None,
) -> ET.ElementTree:
    """The gama-local XML tree of ``log`` (levelled shots, fixed or adjusted points); ``path`` names
    the network in its description only (writing goes through the caller's atomic writer).
    ``approximate_xyz_m``: approximate coordinates of adjusted points (default: the log's own).
    ``warnings`` receives one line per observation gama-local will drop (written all the same, so the
    file is the log; the caller says so)."""
    _check(log)
    if warnings is not None:
        warnings.extend(_irreducible(log))
    yaws = fixed_yaws(log)
    root = ET.Element("gama-local", {"xmlns": "http://www.gnu.org/software/gama/gama-local"})
    network = ET.SubElement(root, "network", {"axes-xy": "en", "angles": "right-handed"})
    ET.SubElement(network, "description").text = f"cpsgraph campaign log {log.source} -> {Path(path).name}"
    ET.SubElement(
        network, "parameters", {"sigma-apr": "1", "conf-pr": "0.95", "tol-abs": "1e9", "sigma-act": "apriori"}
    )
    po = ET.SubElement(network, "points-observations")
    _points(log, po, log.approximate_xyz_m if approximate_xyz_m is None else approximate_xyz_m)
    runs: list[tuple[str, list[int]]] = []
    for i, station in enumerate(log.shot_station):
        if runs and runs[-1][0] == station:
            runs[-1][1].append(i)
        else:
            runs.append((station, [i]))
    measured = (kinds.measured_values(log), kinds.measured_sigmas(log))
    for station, shots in _merge_runs(runs):
        _observation_set(log, station, shots, po, yaws.get(station), measured)
    _ties(log, po)
    ET.indent(root)
    return ET.ElementTree(root)


def _merge_runs(runs: list[tuple[str, list[int]]]) -> list[tuple[str, list[int]]]:
    """One set per stop (a stop's yaw is one orientation unknown, however its shots are interleaved)."""
    merged: dict[str, list[int]] = {}
    for station, shots in runs:
        merged.setdefault(station, []).extend(shots)
    return list(merged.items())


def _tie_set(log: CampaignLog, po: ET.Element, members: list[int]) -> None:
    """One tie set, written by its kind's codec (kinds.TieKind.gama)."""
    ties = [log.ties[i] for i in members]
    names = {t.kind.name for t in ties}
    if len(names) > 1:
        mixed = ", ".join(sorted(names))
        raise LogFormatError(f"{log.source}: tie set {ties[0].set} mixes {mixed}: no gama-local set does")
    C = set_covariance(log.ties, members, log.tie_covariance)
    correlated = bool(np.count_nonzero(C - np.diag(np.diag(C))))
    codec = ties[0].kind.gama
    if codec is None:
        raise LogFormatError(f"{log.source}: tie set {ties[0].set}: {ties[0].kind.name} has no gama-local counterpart")
    codec.write(str(log.source), po, ties, C, correlated)


def _ties(log: CampaignLog, po: ET.Element) -> None:
    for members in tie_sets(log.ties).values():
        _tie_set(log, po, members)
