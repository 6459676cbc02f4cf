"""The cycle objective: how one CPS cycle grows the parent's covariance, for many child stops at once.

One cycle of the planned dance (paper Fig. 1): the parent at stop k (covariance ``Sigma_k`` over
x, y, z, theta) shoots every child at its new stop, drives to stop k + 1 and shoots them again.
The children move every cycle, so after it only stop k + 1 matters, and the paper's recursion
(``cpsgraph.estimation.analytic``) is exact for it; here it runs batched over candidate stops
(a test checks it against ``analytic_covariances`` on the whole planned campaign).  Shot sigmas are the
ones the simulator logs: the total station's plus the enabled error sources' 1-sigma budget.

The score of a cycle (``cycle_score``) is stop k + 1's first-order contribution to the final stop's
sigma_x^2 + sigma_y^2: its position error plus its heading error lever-armed to the final stop.
"""

from __future__ import annotations

import numpy as np

from cpsgraph.geometry import ARCSEC_TO_RAD, FloatArray
from cpsgraph.sim.error_sources import random_budget_variances
from cpsgraph.sim.scenario import ErrorSourcesConfig, InstrumentsConfig


def shot_variances(
    station_xyz: FloatArray, target_xyz: FloatArray, instruments: InstrumentsConfig, errors: ErrorSourcesConfig
) -> FloatArray:
    """(N, 3) variances of (range, azimuth, elevation) the simulator would log for these shots."""
    d = np.atleast_2d(target_xyz - station_xyz)
    r = np.linalg.norm(d, axis=1)
    el = np.arcsin(np.clip(d[:, 2] / np.maximum(r, 1e-12), -1.0, 1.0))
    ts = instruments.total_station
    var = ts.sigmas(r) ** 2
    if errors.logged_sigmas == "datasheet+random" and errors.any_enabled():
        rae = np.column_stack([r, np.zeros_like(r), el])
        sigma_tilt = instruments.attitude.sigma_tilt_arcsec * ARCSEC_TO_RAD
        var = var + random_budget_variances(rae, errors, sigma_tilt)
    return var


def _jacobians(station_xyz: FloatArray, target_xyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Batched (N, 3, 4) wrt the station (x, y, z, theta) and (N, 3, 3) wrt the target (geometry.shot_jacobians)."""
    d = np.atleast_2d(target_xyz - station_xyz)
    rho2 = d[:, 0] ** 2 + d[:, 1] ** 2
    rho = np.sqrt(rho2)
    r2 = rho2 + d[:, 2] ** 2
    r = np.sqrt(r2)
    H_p = np.zeros((len(d), 3, 3))
    H_p[:, 0] = d / r[:, None]
    H_p[:, 1, 0], H_p[:, 1, 1] = -d[:, 1] / rho2, d[:, 0] / rho2
    H_p[:, 2, 0] = -d[:, 2] * d[:, 0] / (rho * r2)
    H_p[:, 2, 1] = -d[:, 2] * d[:, 1] / (rho * r2)
    H_p[:, 2, 2] = rho / r2
    H_s = np.zeros((len(d), 3, 4))
    H_s[:, :, :3] = -H_p
    H_s[:, 1, 3] = -1.0
    return H_s, H_p


def cycle_maps(
    Sigma_k: FloatArray,
    stop_k_xyz: FloatArray,
    stop_next_xyz: FloatArray,
    children_xyz: list[FloatArray],
    instruments: InstrumentsConfig,
    errors: ErrorSourcesConfig,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(N, 4, 4) covariance of stop k + 1 for N alternatives (each child is (3,) fixed or (N, 3) varying), and the
    cycle's linear maps: stop k + 1's error is ``G dx_k + K_loc e_loc + K_res e_res`` (G (N, 4, 4); K_loc, K_res
    (N, 4, 3n)) for errors ``e`` of the shots (range, azimuth, elevation per child, in child order) from stop k
    (locating) and from stop k + 1 (resection).

    The paper's recursion in covariance form (analytic.py's _locate / _resect, batched): children
    located from stop k (Eqs. 17-24), stop k + 1 resected from them (Eqs. 7-16).
    """
    n_alt = max([len(c) for c in children_xyz if np.ndim(c) == 2] or [1])
    n = len(children_xyz)
    Sk = np.broadcast_to(np.asarray(Sigma_k, float), (n_alt, 4, 4))
    J0s, A, K1, var_loc, var_res = [], [], [], [], []
    for child in children_xyz:
        c = np.broadcast_to(np.asarray(child, float), (n_alt, 3))
        for stop, out_s, out_t, out_v in ((stop_k_xyz, None, None, var_loc), (stop_next_xyz, A, K1, var_res)):
            station = np.broadcast_to(np.asarray(stop, float), (n_alt, 3))
            H_s, H_p = _jacobians(station, c)
            out_v.append(shot_variances(station, c, instruments, errors))
            if out_s is None:
                H_p_inv = np.linalg.inv(H_p)
                J0 = np.concatenate([np.broadcast_to(np.eye(3), (n_alt, 3, 3)), -H_p_inv @ H_s[:, :, 3:4]], axis=2)
                J0s.append((J0, H_p_inv))
            else:
                out_s.append(H_s)
                out_t.append(H_p)
    # Children from stop k: joint covariance (N, 3n, 3n); their error is J0 dx_k + H_p^-1 e_loc.
    J0_all = np.concatenate([J for J, _ in J0s], axis=1)  # (N, 3n, 4)
    H_inv_all = np.zeros((n_alt, 3 * n, 3 * n))
    Sigma_c = J0_all @ Sk @ np.transpose(J0_all, (0, 2, 1))
    for j, (_, K2) in enumerate(J0s):
        sl = slice(3 * j, 3 * j + 3)
        H_inv_all[:, sl, sl] = K2
        Sigma_c[:, sl, sl] += K2 @ (var_loc[j][:, :, None] * np.transpose(K2, (0, 2, 1)))
    # Stop k + 1 by weighted least squares: Sigma_L = K1 Sigma_c K1^T + Sigma_Theta.
    A_all = np.concatenate(A, axis=1)  # (N, 3n, 4)
    K1_all = np.zeros((n_alt, 3 * n, 3 * n))
    for j in range(n):
        K1_all[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] = -K1[j]
    Sigma_L = K1_all @ Sigma_c @ np.transpose(K1_all, (0, 2, 1))
    Sigma_L += np.einsum("nk,kl->nkl", np.concatenate(var_res, axis=1), np.eye(3 * n))
    W_A = np.linalg.solve(Sigma_L, A_all)
    Sigma_next = np.linalg.inv(np.transpose(A_all, (0, 2, 1)) @ W_A)
    M = Sigma_next @ np.transpose(W_A, (0, 2, 1))  # (A^T W A)^-1 A^T W: resection shots -> stop k + 1
    return Sigma_next, M @ K1_all @ J0_all, M @ K1_all @ H_inv_all, M


def cycle_score(Sigma_next: FloatArray, lever_xy_m: FloatArray, heading_weight: float = 1.0) -> FloatArray:
    """First-order contribution of stop k + 1's error to the FINAL stop's sigma_x^2 + sigma_y^2.

    A heading error d_theta at stop k + 1 turns the rest of the campaign about it: the final stop
    moves by ``d_theta * perp(lever)``, lever = final stop - stop k + 1 (xy).  So the final error is
    ``J dX`` with ``J = [I_2 | 0 | perp(lever)]`` and the score ``trace(J Sigma J^T)`` (the cross
    covariance of position and heading included).
    """
    S = np.asarray(Sigma_next)
    lx, ly = heading_weight * np.asarray(lever_xy_m, float)
    J = np.array([[1.0, 0.0, 0.0, -ly], [0.0, 1.0, 0.0, lx]])
    return np.einsum("ij,...jk,ik->...", J, S, J)
