"""The systematic errors in the per-cycle search: their first-order shift of each stop, cycle by cycle.

The consider sigma (``consider.py``) is exact but costs one solve per systematic draw, too much for
every candidate child stop of every cycle.  Here the three largest terms of the experiments' consider
budgets are carried through the cycle's linear maps (``objective.cycle_maps``: stop k + 1's error
is ``G dx_k + K_loc e_loc + K_res e_res``), each as a shift vector of the stop's (x, y, z, yaw):

* ``prism_tilt_geometry``: the deterministic corner-cube offsets of every child shot - the prism aimed
  at the bisector of the two stops that shoot it (or the first, ``prism.aim``), seen at incidence
  alpha: the range ``prism_range_offset_m(alpha)`` too long and the sighted point the apparent
  vertex (``prism_sighting_depth_m``), the simulator's own functions (``sim/error_sources.py``);
* ``edm_additive_constant``: one sigma on every range (one draw a campaign);
* ``prism_constant`` of each child: one sigma on that child's ranges (one draw per prism).

A shared error adds coherently from cycle to cycle (the shifts add as vectors), which is what the
white recursion cannot see.  The per-cycle score is then the first-order final sigma of
``Sigma + sum_i g_i g_i^T`` (``objective.cycle_score``).  Not carried: the EDM cyclic error, prism
eccentricity and aiming, inclinometer offset and drift (together below 10 % of the experiments'
consider variance), and a prism turned because the bisector is beyond its acceptance angle.
A test checks the carried corner-cube shift of a planned campaign's last stop against the consider
analysis' bias (finite differences through the simulator and the solver).
"""

from __future__ import annotations

import numpy as np

from cpsgraph.geometry import FloatArray
from cpsgraph.sim.error_sources import prism_range_offset_m, prism_sighting_depth_m
from cpsgraph.sim.scenario import ErrorSourcesConfig
from cpsgraph.studies.planner.objective import _jacobians

TILT = "prism_tilt_geometry"
EDM = "edm_additive_constant"
PRISM_CONSTANT = "prism_constant"  # + the child's index


def carried_sources(errors: ErrorSourcesConfig, n_children: int) -> list[str]:
    """The systematic sources the per-cycle search carries for these error settings."""
    sources = [TILT] if errors.prism.tilt_effects else []
    sources += [EDM] if errors.edm.additive_constant_sigma_m > 0.0 else []
    if errors.prism.constant_error_sigma_m > 0.0:
        sources += [f"{PRISM_CONSTANT}_{j}" for j in range(n_children)]
    return sources


def shot_errors(
    source: str,
    station_xyz: FloatArray,
    stop_k_xyz: FloatArray,
    stop_next_xyz: FloatArray,
    children_xyz: list[FloatArray],
    errors: ErrorSourcesConfig,
) -> FloatArray:
    """(N, 3n) error of the shots from ``station_xyz`` to every child (range, azimuth, elevation, child order)
    that ``source`` makes, at one sigma (the corner-cube geometry: as it is)."""
    n_alt = max([len(c) for c in children_xyz if np.ndim(c) == 2] or [1])
    out = np.zeros((n_alt, 3 * len(children_xyz)))
    for j, child in enumerate(children_xyz):
        pivot = np.broadcast_to(np.asarray(child, float), (n_alt, 3))
        if source == TILT:
            out[:, 3 * j : 3 * j + 3] = _corner_cube(station_xyz, pivot, stop_k_xyz, stop_next_xyz, errors)
        elif source == EDM:
            out[:, 3 * j] = errors.edm.additive_constant_sigma_m
        elif source == f"{PRISM_CONSTANT}_{j}":
            out[:, 3 * j] = errors.prism.constant_error_sigma_m
    return out


def _corner_cube(
    station_xyz: FloatArray,
    pivot: FloatArray,
    stop_k_xyz: FloatArray,
    stop_next_xyz: FloatArray,
    errors: ErrorSourcesConfig,
) -> FloatArray:
    """(N, 3) range, azimuth and elevation offsets of a corner cube at ``pivot`` seen from ``station_xyz``."""
    prism = errors.prism
    viewers = [stop_k_xyz, stop_next_xyz] if prism.aim == "bisector" else [stop_k_xyz]
    heading = np.angle(sum(np.exp(1j * np.arctan2(v[1] - pivot[:, 1], v[0] - pivot[:, 0])) for v in viewers))
    axis = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(len(pivot))])
    station = np.broadcast_to(np.asarray(station_xyz, float), pivot.shape)
    u = station - pivot
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    alpha = np.arccos(np.clip(np.sum(u * axis, axis=1), -1.0, 1.0))
    sight = pivot + (prism.pivot_depth_m - prism_sighting_depth_m(alpha, prism))[:, None] * axis
    _, H_p = _jacobians(station, pivot)
    angles = np.einsum("nij,nj->ni", H_p, sight - pivot)
    return np.column_stack([prism_range_offset_m(alpha, prism), angles[:, 1], angles[:, 2]])


def carry(
    shifts: dict[str, FloatArray],
    maps: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    stop_k_xyz: FloatArray,
    stop_next_xyz: FloatArray,
    children_xyz: list[FloatArray],
    errors: ErrorSourcesConfig,
) -> dict[str, FloatArray]:
    """Each source's (N, 4) shift of stop k + 1 from its (4,) or (N, 4) shift of stop k and this cycle's shots."""
    _, G, K_loc, K_res = maps
    out = {}
    for source, g in shifts.items():
        e_loc = shot_errors(source, stop_k_xyz, stop_k_xyz, stop_next_xyz, children_xyz, errors)
        e_res = shot_errors(source, stop_next_xyz, stop_k_xyz, stop_next_xyz, children_xyz, errors)
        g = np.broadcast_to(np.asarray(g, float), (len(G), 4))
        out[source] = (
            np.einsum("nij,nj->ni", G, g)
            + np.einsum("nij,nj->ni", K_loc, e_loc)
            + np.einsum("nij,nj->ni", K_res, e_res)
        )
    return out


def with_shifts(Sigma: FloatArray, shifts: dict[str, FloatArray]) -> FloatArray:
    """(N, 4, 4) the covariance plus every carried source's outer product."""
    total = np.array(Sigma, float, copy=True)
    for g in shifts.values():
        total = total + np.einsum("ni,nj->nij", g, g)
    return total
