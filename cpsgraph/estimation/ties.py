"""Measurement models and GTSAM factors of the observations beside the shots (the tie kinds of
``cpsgraph.campaign.kinds.TIE_KINDS``; the log's ``ties``).

Every tie part is a function of the world positions of its points only: no stop, no orientation
unknown, no instrument or target height (the marks themselves).  ``part_error_and_jacobians`` gives
h(p) - z (an azimuth wrapped) and its 1 x 3 Jacobian wrt each point; a *set* (the ties sharing a set
number) is one factor over its points, its errors stacked in ties.csv order under one noise model
(the set's full covariance, ``smart=False``): a C++ factor where GTSAM has one for exactly that set
(one whole vector: ``BetweenFactorPoint3``; one point's three coordinates: ``PriorFactorPoint3``),
a ``CustomFactor`` otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import gtsam
import numpy as np

from cpsgraph.campaign.ties import Tie, set_covariance
from cpsgraph.errors import GraphError
from cpsgraph.geometry import FloatArray, wrap_angle

PartModel = Callable[[list[FloatArray], float, int], tuple[float, list[FloatArray]]]


def _height_difference(p: list[FloatArray], z: float, axis: int) -> tuple[float, list[FloatArray]]:
    """z_to - z_from: a levelled height difference between the marks."""
    return float(p[1][2] - p[0][2] - z), [np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])]


def _azimuth(p: list[FloatArray], z: float, axis: int) -> tuple[float, list[FloatArray]]:
    """atan2(dx, dy): clockwise from grid north (world +y) to the line from -> to (a surveyor's azimuth)."""
    d = np.asarray(p[1], float) - np.asarray(p[0], float)
    h2 = float(d[0] ** 2 + d[1] ** 2)
    if h2 < 1e-18:
        raise GraphError("azimuth between points above one another: no direction to linearise along")
    H = np.array([d[1] / h2, -d[0] / h2, 0.0])
    return float(wrap_angle(math.atan2(d[0], d[1]) - z)), [-H, H]


def _vector(p: list[FloatArray], z: float, axis: int) -> tuple[float, list[FloatArray]]:
    """(p_to - p_from)[axis]: one axis of a GNSS baseline in world axes."""
    H = np.zeros(3)
    H[axis] = 1.0
    return float(p[1][axis] - p[0][axis] - z), [-H, H]


def _coordinate(p: list[FloatArray], z: float, axis: int) -> tuple[float, list[FloatArray]]:
    """p[axis]: an observed coordinate."""
    H = np.zeros(3)
    H[axis] = 1.0
    return float(p[0][axis] - z), [H]


TIE_MODELS: dict[str, PartModel] = {
    "height_difference": _height_difference,
    "azimuth": _azimuth,
    "vector": _vector,
    "coordinate": _coordinate,
}


def part_error_and_jacobians(tie: Tie, positions: list[FloatArray]) -> tuple[float, list[FloatArray]]:
    """Error h - z of one tie part and its 1 x 3 Jacobians wrt each of ``tie.points`` (in that order)."""
    return TIE_MODELS[tie.kind.name](positions, tie.value, tie.axis)


def set_keys(ties: list[Tie], keys: dict[str, int]) -> list[int]:
    """The distinct keys of a set's points, in order of first appearance."""
    return list(dict.fromkeys(keys[p] for t in ties for p in t.points))


def set_error_and_jacobians(
    ties: list[Tie], keys: dict[str, int], positions: dict[int, FloatArray]
) -> tuple[FloatArray, list[FloatArray]]:
    """Stacked errors (len(ties),) of a set and one len(ties) x 3 Jacobian per key of :func:`set_keys`."""
    order = set_keys(ties, keys)
    column = {k: n for n, k in enumerate(order)}
    error = np.zeros(len(ties))
    H = [np.zeros((len(ties), 3)) for _ in order]
    for r, t in enumerate(ties):
        point_keys = [keys[p] for p in t.points]
        error[r], blocks = part_error_and_jacobians(t, [positions[k] for k in point_keys])
        for k, block in zip(point_keys, blocks, strict=True):
            H[column[k]][r] += block
    return error, H


def _set_callback(
    ties: list[Tie], keys: dict[str, int], this: gtsam.CustomFactor, values: gtsam.Values, H: list | None
) -> FloatArray:
    positions = {k: np.asarray(values.atPoint3(k), float) for k in this.keys()}
    error, blocks = set_error_and_jacobians(ties, keys, positions)
    if H is not None:
        for n, block in enumerate(blocks):
            H[n] = np.ascontiguousarray(block)  # fresh 2-D arrays of exact shape (design-notes)
    return error


def set_noise(covariance: FloatArray) -> gtsam.noiseModel.Base:
    """Diagonal where the covariance is (a C++ diagonal model), else a full Gaussian with ``smart=False``
    (GTSAM's smart constructor drops off-diagonals below 1e-9 absolute: every angle correlation)."""
    C = np.asarray(covariance, float)
    if np.count_nonzero(C - np.diag(np.diag(C))) == 0:
        return gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(C)))
    return gtsam.noiseModel.Gaussian.Covariance(C, False)


def _is_whole(ties: list[Tie], kind: str) -> bool:
    """One vector (or one point's coordinates) with its x, y, z parts in that order."""
    return (
        len(ties) == 3
        and all(t.kind.name == kind and t.axis == a for a, t in enumerate(ties))
        and len({t.points for t in ties}) == 1
    )


def tie_set_factor(
    ties: list[Tie],
    members: list[int],
    covariance: dict[int, FloatArray],
    keys: dict[str, int],
    keep: list[int] | None = None,
) -> gtsam.NonlinearFactor:
    """The one factor of a set (its members: indices into ``ties``); ``keep``: only these members,
    under the marginal of their parts (the set's covariance without the others' rows and columns:
    snooping's removal of one part)."""
    C = set_covariance(ties, members, covariance)
    if keep is not None:
        index = [members.index(i) for i in keep]
        C, members = C[np.ix_(index, index)], list(keep)
    chosen = [ties[i] for i in members]
    noise = set_noise(C)
    first = chosen[0]
    if _is_whole(chosen, "vector"):
        a, b = (keys[p] for p in first.points)
        d = np.array([t.value for t in chosen])
        return gtsam.BetweenFactorPoint3(a, b, d, noise)
    if _is_whole(chosen, "coordinate"):
        return gtsam.PriorFactorPoint3(keys[first.point_from], np.array([t.value for t in chosen]), noise)
    return gtsam.CustomFactor(noise, set_keys(chosen, keys), partial(_set_callback, chosen, keys))


def void_tie_factor(point_keys: list[int]) -> gtsam.CustomFactor:
    """A row with no information on a set's points: keeps the slot of a set whose parts are all removed."""

    def callback(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> FloatArray:
        if H is not None:
            for n in range(len(point_keys)):
                H[n] = np.zeros((1, 3))
        return np.zeros(1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), list(point_keys), callback)


# -- initial values: where a tie places a point the shots could not ------------------------------


Hint = Callable[
    [Tie, dict[str, FloatArray], Callable[[str, str], float | None]], tuple[str, FloatArray, list[int]] | None
]


def _other_end(tie: Tie, located: dict[str, FloatArray]) -> tuple[float, str, FloatArray] | None:
    """(+1 from -> to, -1 back; the unlocated point; the located one's position), or None."""
    a, b = tie.points
    if (a in located) == (b in located):
        return None
    sign, known, unknown = (1.0, a, b) if a in located else (-1.0, b, a)
    return sign, unknown, np.array(located[known], float)


def _hint_coordinate(tie: Tie, located: dict[str, FloatArray], distance: Callable) -> tuple | None:
    """An observed coordinate fixes its axis."""
    base = np.array(located.get(tie.point_from, np.zeros(3)), float)
    base[tie.axis] = tie.value
    return tie.point_from, base, [tie.axis]


def _hint_height_difference(tie: Tie, located: dict[str, FloatArray], distance: Callable) -> tuple | None:
    """A height difference fixes z from the located end."""
    found = _other_end(tie, located)
    if found is None:
        return None
    sign, unknown, base = found
    base[2] += sign * tie.value
    return unknown, base, [2]


def _hint_vector(tie: Tie, located: dict[str, FloatArray], distance: Callable) -> tuple | None:
    """One axis of a vector fixes that axis from the located end."""
    found = _other_end(tie, located)
    if found is None:
        return None
    sign, unknown, base = found
    base[tie.axis] += sign * tie.value
    return unknown, base, [tie.axis]


def _hint_azimuth(tie: Tie, located: dict[str, FloatArray], distance: Callable) -> tuple | None:
    """An azimuth fixes x and y given a horizontal distance between its points (from the shots)."""
    found = _other_end(tie, located)
    d = distance(*tie.points) if found is not None else None
    if d is None:
        return None
    sign, unknown, base = found
    azimuth = tie.value if sign > 0 else tie.value + math.pi
    base[:2] += d * np.array([math.sin(azimuth), math.cos(azimuth)])
    return unknown, base, [0, 1]


def _azimuth_crossings(ties: list[Tie], name: str, located: dict[str, FloatArray]) -> list[FloatArray]:
    """Where two azimuth rays from located points cross (a start for an intersection by azimuths)."""
    rays = []
    for t in ties:
        other = t.point_to if t.point_from == name else t.point_from
        azimuth = t.value if t.point_to == name else t.value + math.pi
        rays.append((located[other], np.array([math.sin(azimuth), math.cos(azimuth)])))
    out = []
    for a in range(len(rays)):
        for b in range(a + 1, len(rays)):
            (ta, da), (tb, db) = rays[a], rays[b]
            M = np.column_stack([da, -db])
            if abs(np.linalg.det(M)) > 0.05:
                s, _ = np.linalg.solve(M, (tb - ta)[:2])
                out.append(np.array([*(ta[:2] + s * da), 0.5 * (ta[2] + tb[2])]))
    return out


# Each tie kind's initial-geometry hint (optional): where one tie places an unlocated point from a
# located one, and which axes it fixes; and (optional) starts for a point from several ties of the kind
# together (the least-squares fit of the point to its ties starts there, initialise._tie_terms).
TIE_HINTS: dict[str, Hint] = {
    "coordinate": _hint_coordinate,
    "height_difference": _hint_height_difference,
    "vector": _hint_vector,
    "azimuth": _hint_azimuth,
}
TIE_STARTS: dict[str, Callable[[list[Tie], str, dict[str, FloatArray]], list[FloatArray]]] = {
    "azimuth": _azimuth_crossings,
}


def locate_by_tie(
    tie: Tie, located: dict[str, FloatArray], distance: Callable[[str, str], float | None]
) -> tuple[str, FloatArray, list[int]] | None:
    """(point, position, the axes the tie fixed) for an unlocated point of ``tie`` given its other
    located point, by its kind's hint (:data:`TIE_HINTS`), or None (no hint, or it cannot place one)."""
    hint = TIE_HINTS.get(tie.kind.name)
    return None if hint is None else hint(tie, located, distance)


def tie_starts(ties: list[Tie], name: str, located: dict[str, FloatArray]) -> list[FloatArray]:
    """Starts for point ``name`` from its ties to located points, kind by kind (:data:`TIE_STARTS`)."""
    out: list[FloatArray] = []
    for kind, starts in TIE_STARTS.items():
        of_kind = [t for t in ties if t.kind.name == kind]
        if of_kind:
            out += starts(of_kind, name, located)
    return out
