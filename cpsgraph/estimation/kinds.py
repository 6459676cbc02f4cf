"""The measurement function of every observation kind (``cpsgraph.campaign.kinds`` holds the rest).

One function per kind and shot frame: given the stop's pose, the point the kind sees (the prism
for a kind that depends on heights, the mark otherwise; the horizontal distance is the same for
both) and the measured value(s), it returns the error h - z (angles wrapped) and its Jacobians wrt
the Pose3 tangent and the point.  The graph's factors, the quality control's design rows and
snooping's per-component factors all read these, so an observation is the same equation in all
three (tests/test_kinds.py: against numerical derivatives and GTSAM's own linearisation).
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from cpsgraph.campaign.kinds import (
    BY_NAME,
    HDISTANCE,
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
)
from cpsgraph.errors import GraphError
from cpsgraph.estimation.factors import (
    body_shot_error_and_jacobians,
    hdist_error_and_jacobians,
    shot_error_and_jacobians,
)
from cpsgraph.estimation.ties import TIE_MODELS
from cpsgraph.geometry import FloatArray

__all__ = [
    "BY_NAME",
    "HDISTANCE",
    "KINDS",
    "NAMES",
    "NOT_MEASURED",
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
    "rae_model",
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
    error = np.zeros(len(KINDS))
    H_pose = np.zeros((len(KINDS), 6))
    H_point = np.zeros((len(KINDS), 3))
    if any(r < len(SHOT_RAE) for r in rows):
        e, Hp, Hq = rae_model(frame)(T_world_station, p_world_prism, np.nan_to_num(z[: len(SHOT_RAE)]))
        error[:3], H_pose[:3], H_point[:3] = e, Hp, Hq
    if HDISTANCE.index in rows:
        target = p_world_prism if HDISTANCE.depends_on_heights else p_world_mark
        e, Hp, Hq = hdist_error_and_jacobians(T_world_station, target, float(z[HDISTANCE.index]))
        error[3], H_pose[3], H_point[3] = e[0], Hp[0], Hq[0]
    return error[rows], H_pose[rows], H_point[rows]
