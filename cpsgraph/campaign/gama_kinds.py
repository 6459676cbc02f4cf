"""How each observation kind reads from and writes to gama-local XML: one codec per kind, carried by
its entry in ``cpsgraph.campaign.kinds`` (``Kind.gama``, ``TieKind.gama``).  The importer (gama.py)
and the exporter (gama_export.py) loop over the registry; a new kind brings its codec here (or in its
own module) and touches neither.

A shot kind is an element of an ``<obs>`` set: its codec reads one element into (value, sigma) in SI
units and the log's conventions, and writes one back; both give the SI value of one unit of Gama's
``<cov-mat>`` for that element (mm, cc, arcsecond; signed where the log's value runs against Gama's,
as an elevation against a zenith angle).  The exporter writes ``angles="right-handed"`` and
``axes-xy="en"``: a log azimuth is a Gama direction as it is.

A tie kind is a block of ``<points-observations>`` (``<height-differences>``, ``<vectors>``,
``<coordinates>``) or an element of an ``<obs>`` (``<azimuth>``): its codec reads the block into ties
(``reader.add_ties``) and writes one tie set back (``<cov-mat>`` in mm^2 when correlated).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cpsgraph.campaign.gama_xml import (
    CC_TO_RAD,
    RAD_TO_CC,
    RAD_TO_GON,
    angle_rad,
    children,
    number,
    read_cov_mat,
    tag,
    write_cov_mat,
)
from cpsgraph.errors import LogFormatError
from cpsgraph.geometry import ARCSEC_TO_RAD, wrap_angle

if TYPE_CHECKING:  # the tie type imports the kinds, which import these codecs
    from cpsgraph.campaign.ties import Tie

# The importer's reader (cpsgraph.campaign.gama._Reader): path, sense, sigma_apr_mm, angle_sigma,
# distance_sigma, enu_axes and add_ties are what the codecs use of it.
Reader = Any


@dataclass(frozen=True)
class ObsPlace:
    """Where an element of an ``<obs>`` stands, for its messages and its standpoint."""

    index: int  # the obs set's number in the file (from 1)
    n: int  # the element's place in it (from 0)
    origin: str | None  # the set's ``from``


@dataclass(frozen=True)
class ShotGama:
    """A shot kind's gama-local element inside an ``<obs>``."""

    elements: tuple[str, ...]  # the element(s) it is read from
    # (reader, element, what) -> (value SI, sigma SI, SI value of one Gama covariance unit, signed)
    read: Callable[[Reader, ET.Element, str], tuple[float, float, float]]
    # (value SI, sigma SI, the stop's fixed yaw or None) -> (element, val/stdev attributes, covariance unit)
    write: Callable[[float, float, float | None], tuple[str, dict[str, str], float]]
    export_rank: int  # its place among a shot's elements when exported (as the exporter always wrote them)


@dataclass(frozen=True)
class TieGama:
    """A tie kind's gama-local element: a block of ``<points-observations>``, or one of an ``<obs>``."""

    element: str
    in_obs: bool
    read: Callable[[Reader, ET.Element, ObsPlace | None], None]  # adds the element's ties to the reader
    # (the log's source, <points-observations>, one tie set, its covariance SI, correlated) -> its XML
    write: Callable[[str, ET.Element, list[Tie], np.ndarray, bool], None]


# -- shot kinds -------------------------------------------------------------------------------------


def _read_length(reader: Reader, element: ET.Element, what: str) -> tuple[float, float, float]:
    r = number(reader.path, element, "val", what)
    if r <= 0:
        raise LogFormatError(f"{reader.path}: {what}: val={r} is not a positive distance")
    return r, reader.distance_sigma(element, r, what), 1e-3  # sigma and covariance in mm


def _write_length(element: str) -> Callable[[float, float, float | None], tuple[str, dict[str, str], float]]:
    def write(value: float, sigma: float, _yaw: float | None) -> tuple[str, dict[str, str], float]:
        return element, {"val": repr(float(value)), "stdev": repr(float(sigma * 1e3))}, 1e-3

    return write


def _read_direction(reader: Reader, element: ET.Element, what: str) -> tuple[float, float, float]:
    d, dms = angle_rad(reader.path, element.get("val"), what)
    sigma = reader.angle_sigma(element, "direction-stdev", dms, what)
    return float(wrap_angle(reader.sense * d)), sigma, reader.sense * (ARCSEC_TO_RAD if dms else CC_TO_RAD)


def _write_direction(value: float, sigma: float, yaw: float | None) -> tuple[str, dict[str, str], float]:
    """A direction; from a stop whose yaw is fixed, an ``<azimuth>`` (gama-local has no fixed orientation:
    yaw + direction, counted from north, its y axis here, counter-clockwise)."""
    gon = float((value if yaw is None else yaw + value - math.pi / 2) * RAD_TO_GON) % 400.0
    element = "direction" if yaw is None else "azimuth"
    return element, {"val": repr(gon), "stdev": repr(float(sigma * RAD_TO_CC))}, CC_TO_RAD


def _read_zenith(reader: Reader, element: ET.Element, what: str) -> tuple[float, float, float]:
    z, dms = angle_rad(reader.path, element.get("val"), what)
    sigma = reader.angle_sigma(element, "zenith-angle-stdev", dms, what)
    return math.pi / 2 - z, sigma, -(ARCSEC_TO_RAD if dms else CC_TO_RAD)  # elevation = 90 deg - zenith angle


def _write_zenith(value: float, sigma: float, _yaw: float | None) -> tuple[str, dict[str, str], float]:
    zenith = float((math.pi / 2 - value) * RAD_TO_GON)
    return "z-angle", {"val": repr(zenith), "stdev": repr(float(sigma * RAD_TO_CC))}, -CC_TO_RAD


SLOPE_DISTANCE = ShotGama(("s-distance",), _read_length, _write_length("s-distance"), 1)
DIRECTION = ShotGama(("direction",), _read_direction, _write_direction, 0)
ZENITH_ANGLE = ShotGama(("z-angle",), _read_zenith, _write_zenith, 3)
HORIZONTAL_DISTANCE = ShotGama(("distance",), _read_length, _write_length("distance"), 2)


# -- tie kinds: reading -----------------------------------------------------------------------------


def _read_height_differences(reader: Reader, element: ET.Element, _place: ObsPlace | None) -> None:
    """``<height-differences>``: each ``<dh>`` a tie (stdev in mm, else sigma-apr sqrt(dist km)); with
    a ``<cov-mat>`` (mm^2) the block is one correlated set."""
    items, cov = children(element, "dh")
    what = f"height-differences ({len(items)} dh)"
    parts, variances = [], []
    for n, dh in enumerate(items):
        a, b = dh.get("from"), dh.get("to")
        label = f"dh {a} -> {b} (element {n + 1})"
        value = number(reader.path, dh, "val", label)
        if not a or not b or value is None:
            raise LogFormatError(f"{reader.path}: {label}: needs from, to and val")
        stdev = number(reader.path, dh, "stdev", label)
        dist = number(reader.path, dh, "dist", label)
        if stdev is None and cov is None:
            if dist is None or dist <= 0:
                raise LogFormatError(f"{reader.path}: {label}: no stdev and no positive dist (km)")
            stdev = reader.sigma_apr_mm * math.sqrt(dist)
        if stdev is not None and stdev <= 0:
            raise LogFormatError(f"{reader.path}: {label}: stdev must be positive")
        parts.append(("height_difference", a, b, value))
        variances.append((1e-3 * (stdev or 0.0)) ** 2)
    if cov is not None:
        reader.add_ties(parts, read_cov_mat(reader.path, cov, len(parts), 1e-6, what), what)
        return
    for part, variance, dh in zip(parts, variances, items, strict=True):
        reader.add_ties([part], [variance], f"dh {dh.get('from')} -> {dh.get('to')}")


def _read_azimuth(reader: Reader, element: ET.Element, place: ObsPlace | None) -> None:
    """An azimuth: the direction of the line from -> to counted from north in the sense of the
    network's angles, with no orientation unknown -> an ``azimuth`` tie, clockwise from grid north.
    Measured on azimuth-angle: Gama's adjusted 1 -> 2 is atan2 of its (x, y) differences + 200 gon
    in axes-xy="sw", i.e. from north whatever the axes (Gama works in x north, y east inside)."""
    assert place is not None  # an element of an <obs>
    source, target = element.get("from", place.origin), element.get("to")
    what = f"azimuth {source} -> {target} (obs set {place.index}, element {place.n + 1})"
    if not source or not target or element.get("val") is None:
        raise LogFormatError(f"{reader.path}: {what}: needs from, to and val")
    if any(number(reader.path, element, h, what) for h in ("from_dh", "to_dh")):
        raise LogFormatError(f"{reader.path}: {what}: an azimuth is between the marks; from_dh/to_dh are not supported")
    value, dms = angle_rad(reader.path, element.get("val"), what)
    sigma = reader.angle_sigma(element, "azimuth-stdev", dms, what)
    reader.add_ties([("azimuth", source, target, float(wrap_angle(-reader.sense * value)))], [sigma**2], what)


def _vec_item(reader: Reader, vec: ET.Element, n: int, _what: str) -> tuple[str, str, list[float | None]]:
    """One ``<vec from to dx dy dz>``: its ends and its three parts (all required, no heights)."""
    a, b = vec.get("from"), vec.get("to")
    label = f"vec {a} -> {b} (element {n + 1})"
    d = [number(reader.path, vec, c, label) for c in ("dx", "dy", "dz")]
    if not a or not b or any(v is None for v in d):
        raise LogFormatError(f"{reader.path}: {label}: needs from, to, dx, dy and dz")
    if any(number(reader.path, vec, h, label) for h in ("from_dh", "to_dh")):
        raise LogFormatError(f"{reader.path}: {label}: instrument/target heights on vectors are not supported")
    return a, b, d


def _coordinates_item(reader: Reader, point: ET.Element, _n: int, what: str) -> tuple[str, str, list[float | None]]:
    """One observed ``<point id x y z>``: its x, y, z (each optional)."""
    name = point.get("id")
    if not name:
        raise LogFormatError(f"{reader.path}: {what}: <point> without id")
    return name, "", [number(reader.path, point, c, f"coordinates point {name}") for c in "xyz"]


@dataclass(frozen=True)
class _CorrelatedSet:
    """A Gama block of x, y, z parts under one ``<cov-mat>`` (mm^2): its items and their tie kind."""

    item: str  # the child element: "vec", "point"
    component: str  # tie component prefix: "vector", "coordinate"
    requires: str  # for the message when the cov-mat is missing
    parts: Callable[[Reader, ET.Element, int, str], tuple[str, str, list[float | None]]]

    def __call__(self, reader: Reader, element: ET.Element, _place: ObsPlace | None) -> None:
        """``<vectors>`` (each ``<vec dx dy dz>`` three ties in ENU axes) or ``<coordinates>`` (the x, y,
        z each ``<point>`` gives, observed): the ``<cov-mat>`` over all their parts makes one set."""
        items, cov = children(element, self.item)
        what = f"{tag(element)} ({len(items)} {self.item})"
        if cov is None:
            raise LogFormatError(f"{reader.path}: {what}: no cov-mat (Gama requires one for {self.requires})")
        parts, order = [], []
        axes = reader.enu_axes()
        for n, item in enumerate(items):
            a, b, values = self.parts(reader, item, n, what)
            for (axis, sign), v in zip(axes, values, strict=True):
                if v is not None:
                    parts.append((f"{self.component}_{'xyz'[axis]}", a, b, sign * v))
                    order.append((n, axis, sign))
        C = read_cov_mat(reader.path, cov, len(parts), 1e-6, what)
        reader.add_ties(*_in_world_order(parts, order, C), what)


def _in_world_order(
    parts: list[tuple[str, str, str, float]], order: list[tuple[int, int, float]], C: np.ndarray
) -> tuple[list[tuple[str, str, str, float]], np.ndarray]:
    """Each vector's (point's) parts in world x, y, z order, the covariance permuted and its signs
    turned alike (axes-xy permutes and turns Gama's x, y): one whole vector is then GTSAM's C++ factor."""
    perm = sorted(range(len(parts)), key=lambda k: order[k][:2])
    S = np.diag([order[k][2] for k in perm])
    return [parts[k] for k in perm], S @ C[np.ix_(perm, perm)] @ S


# -- tie kinds: writing (the exporter writes x east, y north, angles counter-clockwise) -------------


def _write_azimuths(source: str, po: ET.Element, ties: list[Tie], _C: np.ndarray, correlated: bool) -> None:
    """Each azimuth an ``<obs>`` of its own, counter-clockwise from north: the negated log azimuth."""
    if correlated:
        raise LogFormatError(f"{source}: tie set {ties[0].set}: correlated azimuths are not exported")
    for t in ties:
        obs = ET.SubElement(po, "obs", {"from": t.point_from})
        value = float(-t.value * RAD_TO_GON) % 400.0
        stdev = repr(float(t.sigma * RAD_TO_CC))
        ET.SubElement(obs, "azimuth", {"to": t.point_to, "val": repr(value), "stdev": stdev})


def _write_height_differences(source: str, po: ET.Element, ties: list[Tie], C: np.ndarray, correlated: bool) -> None:
    block = ET.SubElement(po, "height-differences")
    for t in ties:
        attributes = {"from": t.point_from, "to": t.point_to, "val": repr(float(t.value))}
        if not correlated:
            attributes["stdev"] = repr(float(t.sigma * 1e3))
        ET.SubElement(block, "dh", attributes)
    if correlated:
        write_cov_mat(block, C, 1e6)


def _write_vectors(source: str, po: ET.Element, ties: list[Tie], C: np.ndarray, _correlated: bool) -> None:
    if len(ties) % 3 or any(t.axis != k % 3 or t.points != ties[k - k % 3].points for k, t in enumerate(ties)):
        raise LogFormatError(f"{source}: tie set {ties[0].set}: a Gama vector has dx, dy, dz, in that order")
    block = ET.SubElement(po, "vectors")
    for k in range(0, len(ties), 3):
        a, b = ties[k].points
        d = {c: repr(float(ties[k + n].value)) for n, c in enumerate(("dx", "dy", "dz"))}
        ET.SubElement(block, "vec", {"from": a, "to": b, **d})
    write_cov_mat(block, C, 1e6)


def _write_coordinates(source: str, po: ET.Element, ties: list[Tie], C: np.ndarray, _correlated: bool) -> None:
    block = ET.SubElement(po, "coordinates")
    order: list[int] = []
    for name in dict.fromkeys(t.point_from for t in ties):
        parts = sorted((t.axis, k) for k, t in enumerate(ties) if t.point_from == name)
        ET.SubElement(block, "point", {"id": name, **{"xyz"[a]: repr(float(ties[k].value)) for a, k in parts}})
        order += [k for _, k in parts]
    write_cov_mat(block, C[np.ix_(order, order)], 1e6)


HEIGHT_DIFFERENCES = TieGama("height-differences", False, _read_height_differences, _write_height_differences)
AZIMUTH = TieGama("azimuth", True, _read_azimuth, _write_azimuths)
VECTORS = TieGama("vectors", False, _CorrelatedSet("vec", "vector", "vectors", _vec_item), _write_vectors)
COORDINATES = TieGama(
    "coordinates",
    False,
    _CorrelatedSet("point", "coordinate", "observed coordinates", _coordinates_item),
    _write_coordinates,
)
