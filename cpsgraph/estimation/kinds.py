"""The measurement function of every observation kind (``cpsgraph.campaign.kinds`` holds the rest).

One function per kind and shot frame: given the stop's pose, the point the kind sees (the prism
for a kind that depends on heights, the mark otherwise; the horizontal distance is the same for
both) and the measured value(s), it returns the error h - z (angles wrapped) and its Jacobians wrt
the Pose3 tangent and the point.  The graph's factors, the quality control's design rows and
snooping's per-component factors all read these, so an observation is the same equation in all
three (tests/test_kinds.py: against numerical derivatives and GTSAM's own linearisation).

The polar shot (range, azimuth, elevation) is one model per frame (:data:`RAE_MODELS`, the fast
path's C++ factors agree with it to the bit: tests/test_fast_path.py).  Every other shot kind is a
part with a :class:`PartModel` in :data:`PART_MODELS` (its scalar model, its factor, optionally a
model over stacked shots), keyed by the kind's name: the horizontal distance's is here, a new part
registers its own (:func:`register_model`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from cpsgraph.campaign.kinds import (
    BY_NAME,
    KINDS,
    NAMES,
    NOT_MEASURED,
    SHOT_RAE,
    TIE_KINDS,
    TIE_PART_NAMES,
    TIE_PARTS,
    Kind,
    TieKind,
    index_of,
    is_measured,
    kind,
    measured,
    measured_kinds,
    measured_sigmas,
    measured_values,
    parts,
)
from cpsgraph.errors import GraphError
from cpsgraph.estimation.factors import (
    body_shot_error_and_jacobians,
    hdist_error_and_jacobians,
    hdist_errors_and_jacobians,
    hdist_factor,
    shot_error_and_jacobians,
)
from cpsgraph.estimation.ties import TIE_MODELS
from cpsgraph.geometry import FloatArray

__all__ = [
    "BY_NAME",
    "KINDS",
    "NAMES",
    "NOT_MEASURED",
    "PART_MODELS",
    "PartModel",
    "SHOT_RAE",
    "TIE_KINDS",
    "TIE_MODELS",
    "TIE_PARTS",
    "TIE_PART_NAMES",
    "Kind",
    "TieKind",
    "ShotModel",
    "error_and_jacobians",
    "index_of",
    "is_measured",
    "kind",
    "measured",
    "measured_kinds",
    "measured_sigmas",
    "measured_values",
    "part_errors_and_jacobians",
    "part_model",
    "parts",
    "rae_model",
    "register_model",
    "unregister_model",
]

ShotModel = Callable[[gtsam.Pose3, FloatArray, FloatArray], tuple[FloatArray, FloatArray, FloatArray]]

# The polar shot (range, azimuth, elevation) of each shot frame: levelled shots depend on the
# stop's position and yaw only (level or body pose); instrument-frame shots on the full body pose.
RAE_MODELS: dict[str, ShotModel] = {
    "levelled": shot_error_and_jacobians,
    "instrument": body_shot_error_and_jacobians,
}


def rae_model(frame: str) -> ShotModel:
    """The (range, azimuth, elevation) model of a shot frame."""
    try:
        return RAE_MODELS[frame]
    except KeyError:
        raise GraphError(f"shot frame {frame!r} has no shot model (one of {', '.join(RAE_MODELS)})") from None


@dataclass(frozen=True)
class PartModel:
    """The model of a shot's part kind (``campaign.kinds.Kind`` with ``column`` None): its scalar
    error h - z and Jacobians (1,), (1, 6), (1, 3) at a stop's pose and the point it sees, the GTSAM
    factor it becomes (stop key, point key, value, sigma, optional noise model), and optionally the
    same model over n stacked shots (rotations (n, 3, 3), translations, points, values) for the
    quality control's design rows (else the scalar model is called per shot)."""

    error_and_jacobians: Callable[[gtsam.Pose3, FloatArray, float], tuple[FloatArray, FloatArray, FloatArray]]
    factor: Callable[..., gtsam.NonlinearFactor]
    bulk: Callable[[FloatArray, FloatArray, FloatArray, FloatArray], tuple[FloatArray, ...]] | None = None


# The part kinds' models, keyed by the kind's name: the horizontal distance (world-horizontal
# length of the offset; the same in either shot frame).
PART_MODELS: dict[str, PartModel] = {
    "hdistance": PartModel(hdist_error_and_jacobians, hdist_factor, hdist_errors_and_jacobians),
}


def register_model(name: str, model: PartModel) -> None:
    """The model of a part kind added with ``campaign.kinds.register``."""
    if name in PART_MODELS:
        raise ValueError(f"kind {name!r} has a model already")
    PART_MODELS[name] = model


def unregister_model(name: str) -> None:
    del PART_MODELS[name]


def part_model(entry: Kind) -> PartModel:
    """The model of a part kind; GraphError naming a kind registered without one."""
    try:
        return PART_MODELS[entry.name]
    except KeyError:
        raise GraphError(f"shot kind {entry.name!r} has no model (estimation.kinds.register_model)") from None


def part_errors_and_jacobians(
    entry: Kind, R: FloatArray, t: FloatArray, p: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Errors (n,) and Jacobians (n, 6), (n, 3) of a part kind over n stacked shots (its bulk model,
    else its scalar model shot by shot)."""
    model = part_model(entry)
    if model.bulk is not None:
        return model.bulk(R, t, p, z)
    error, H_pose, H_point = np.zeros(len(z)), np.zeros((len(z), 6)), np.zeros((len(z), 3))
    for n in range(len(z)):
        e, Hp, Hq = model.error_and_jacobians(gtsam.Pose3(gtsam.Rot3(R[n]), t[n]), p[n], float(z[n]))
        error[n], H_pose[n], H_point[n] = e[0], Hp[0], Hq[0]
    return error, H_pose, H_point


def error_and_jacobians(
    frame: str,
    T_world_station: gtsam.Pose3,
    p_world_prism: FloatArray,
    p_world_mark: FloatArray,
    measured: FloatArray,
    rows: list[int],
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Errors and Jacobians (len(rows) x 6, len(rows) x 3) of the kinds ``rows`` (indices into
    KINDS) of one shot; ``measured`` is the shot's row of ``campaign.kinds.measured_values``.  A kind
    that depends on heights sees the prism, the others the mark under it."""
    z = np.asarray(measured, float)
    n = len(KINDS)
    error = np.zeros(n)
    H_pose = np.zeros((n, 6))
    H_point = np.zeros((n, 3))
    if any(r < len(SHOT_RAE) for r in rows):
        e, Hp, Hq = rae_model(frame)(T_world_station, p_world_prism, np.nan_to_num(z[: len(SHOT_RAE)]))
        error[:3], H_pose[:3], H_point[:3] = e, Hp, Hq
    for r in rows:
        entry = KINDS[r]
        if not entry.is_part:
            continue
        target = p_world_prism if entry.depends_on_heights else p_world_mark
        e, Hp, Hq = part_model(entry).error_and_jacobians(T_world_station, target, float(z[r]))
        error[r], H_pose[r], H_point[r] = e[0], Hp[0], Hq[0]
    return error[rows], H_pose[rows], H_point[rows]
