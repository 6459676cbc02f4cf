"""The factor of a correlated set over several shots of one stop (``cpsgraph.campaign.shot_sets``).

One CustomFactor over the stop's pose and its shots' end variables (a target, or a prism above it):
the parts' errors h - z stacked in the set's order, each from the registry's model of its kind
(``estimation.kinds.error_and_jacobians``, the same equation as a shot's own factor and QC row),
under the set's full covariance (``smart=False``: GTSAM's smart constructor would drop the angle
correlations, all below 1e-9 rad^2).  A set without some parts (snooping's removal of one part) is
the same factor over the others' marginal covariance.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from cpsgraph.campaign import kinds as campaign_kinds
from cpsgraph.campaign.shot_sets import ShotSet
from cpsgraph.estimation import kinds
from cpsgraph.estimation.ties import set_noise
from cpsgraph.geometry import FloatArray

Part = tuple[int, int]  # (shot index, kind index)


def _callback(
    frame: str,
    parts: list[Part],
    measured: FloatArray,
    lifts: list[float],
    columns: list[int],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: list | None,
) -> FloatArray:
    keys = this.keys()
    pose = values.atPose3(keys[0])
    points = [np.asarray(values.atPoint3(k), float) for k in keys[1:]]
    error = np.zeros(len(parts))
    blocks = [np.zeros((len(parts), 6))] + [np.zeros((len(parts), 3)) for _ in points]
    for r, ((shot, kind), lift, column) in enumerate(zip(parts, lifts, columns, strict=True)):
        mark = points[column]
        prism = mark + np.array([0.0, 0.0, lift])
        e, H_pose, H_point = kinds.error_and_jacobians(frame, pose, prism, mark, measured[shot], [kind])
        error[r] = e[0]
        blocks[0][r] = H_pose[0]
        blocks[1 + column][r] = H_point[0]
    if H is not None:
        for n, block in enumerate(blocks):
            H[n] = np.ascontiguousarray(block)
    return error


def shot_set_factor(built: object, shot_set: ShotSet, keep: list[Part] | None = None) -> gtsam.CustomFactor:
    """The set's factor on ``built`` (a BuiltGraph: its keys, shot ends, log); ``keep``: only these
    parts, under their marginal covariance."""
    log = built.log  # type: ignore[attr-defined]
    parts = list(shot_set.parts) if keep is None else list(keep)
    C = shot_set.covariance if keep is None else shot_set.marginal(parts)
    station_key = built.keys[log.shot_station[parts[0][0]]]  # type: ignore[attr-defined]
    ends = [built.shot_end[i] for i, _ in parts]  # type: ignore[attr-defined]
    end_keys = list(dict.fromkeys(built.keys[e] for e in ends))  # type: ignore[attr-defined]
    columns = [end_keys.index(built.keys[e]) for e in ends]  # type: ignore[attr-defined]
    heights = np.asarray(log.shot_target_height_m, float)
    # a prism variable holds its height already; a shot ending on its target point adds it
    lifts = [float(heights[i]) if built.shot_end[i] == log.shot_target[i] else 0.0 for i, _ in parts]  # type: ignore[attr-defined]
    measured = campaign_kinds.measured_values(log)
    callback = partial(_callback, log.shot_frame, parts, measured, lifts, columns)
    return gtsam.CustomFactor(set_noise(C), [station_key, *end_keys], callback)


def void_set_factor(keys: list[int]) -> gtsam.CustomFactor:
    """A row with no information on a set's pose and points: keeps the slot of a set whose parts are
    all removed."""

    def callback(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> FloatArray:
        if H is not None:
            H[0] = np.zeros((1, 6))
            for n in range(1, len(keys)):
                H[n] = np.zeros((1, 3))
        return np.zeros(1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), list(keys), callback)
