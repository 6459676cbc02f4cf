"""The paper's analytic covariance recursion (CPS-V section 2.2, Eqs. 7-24), independent of GTSAM.

The recursion follows the log's station runs in time order and keeps one joint covariance over
the robots' current states: a parent stop is (x, y, z, theta), a child stop (a prism) is (x, y, z).

* A child located from a known stop (Eqs. 17-23): ``dX_i = J_0 dX_0 + K_2,i Theta``, where
  ``J_0 = [I_3 | d p_i / d theta_0]``.  The printed Eq. (20) writes ``X_0`` for this term; the
  azimuth is measured from the parent's heading, so the heading error moves the child by the
  lever arm ``r cos(psi)`` and the column must be there (without it the recursion is far too
  optimistic).  Cross covariances follow Eq. (24): ``Sigma_i,k = J_0 Sigma_0,k``.
* A parent located by resection from known children (Eqs. 7-16): with ``A`` the Jacobian of the
  shots wrt the new stop, ``K_1`` wrt the children and ``Sigma_L = K_1 Sigma K_1^T + Sigma_Theta``,
  ``Sigma_0 = (A^T Sigma_L^-1 A)^-1``, ``B = Sigma_0 A^T Sigma_L^-1`` and the cross covariances
  ``B K_1 Sigma``.  By default (``theta="per_shot"``) measurement errors are independent per shot
  (the paper's shared ``Theta`` read as shared variances); ``theta="shared"`` reads it as one error
  vector common to all shots of a resection (tests/test_kilometre_readings.py checks both readings
  against a Monte Carlo of the chain).

The paper's recursion does not re-use a resection's shots to improve the children it shot: exact
for the Fig. 1 dance (every child moves between resections), conservative when children stay for
several parent stops (a test shows the difference is positive semi-definite).
:func:`sequential_information_covariances` is the exact generalisation for any schedule (landmarks
included), still independent of GTSAM.

The shot Jacobians are geometry.shot_jacobians: the same (r, az, el) model the graph uses, so the
recursion and the factor graph are two independent computations of one estimator's covariance.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Literal

import numpy as np

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.errors import GraphError
from cpsgraph.estimation.initialise import station_runs
from cpsgraph.geometry import FloatArray, shot_jacobians

logger = logging.getLogger(__name__)


class _JointCovariance:
    """Covariance over named blocks; blocks no later shot uses are dropped."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.sizes: dict[str, int] = {}
        self.P = np.zeros((0, 0))

    def slice(self, name: str) -> slice:
        start = 0
        for n in self.names:
            if n == name:
                return slice(start, start + self.sizes[n])
            start += self.sizes[n]
        raise KeyError(name)

    def indices(self, names: list[str]) -> FloatArray:
        return (
            np.concatenate([np.arange(self.slice(n).start, self.slice(n).stop) for n in names])
            if names
            else np.zeros(0, int)
        )

    def add(self, name: str, cov: FloatArray, cross: FloatArray) -> None:
        """Append a block with its covariance and its cross covariance (size x current dim)."""
        n = self.P.shape[0]
        k = cov.shape[0]
        P = np.zeros((n + k, n + k))
        P[:n, :n] = self.P
        P[n:, :n] = cross
        P[:n, n:] = cross.T
        P[n:, n:] = cov
        self.P = P
        self.names.append(name)
        self.sizes[name] = k

    def drop(self, keep: set[str]) -> None:
        gone = [n for n in self.names if n not in keep]
        if not gone:
            return
        kept = [n for n in self.names if n in keep]
        idx = self.indices(kept)
        self.P = self.P[np.ix_(idx, idx)]
        self.names = kept
        self.sizes = {n: self.sizes[n] for n in kept}


Theta = Literal["per_shot", "shared"]


def analytic_covariances(
    log: CampaignLog,
    position_world: Mapping[str, FloatArray],
    yaw_rad: Mapping[str, float],
    heading_lever_arm: bool = True,
    theta: Theta = "per_shot",
) -> dict[str, FloatArray]:
    """Covariance of every stop (4x4 over x, y, z, theta) and point (3x3) by the paper's recursion.

    ``position_world``/``yaw_rad``: the geometry to linearise at (the truth of a simulation, or a
    solution).  Control entries start the recursion with their sigmas (0 = exactly known).

    Two readings of the printed equations are selectable (the 1 km study shows both):

    * ``heading_lever_arm``: True (the linearisation of Eqs. 17-19) moves a located child by
      ``r cos(psi) d theta_0`` across the sight line; False reads Eq. (20) as printed,
      ``X_i = L_i + X_0 + K_2,i Theta``: the child inherits the parent's position error only.
    * ``theta``: "per_shot" draws every shot's error independently; "shared" reads Eq. (7)'s
      ``K_2 Theta`` with ``K_2`` in R^{6x3} and "we assume dr = dr_i etc." literally: ONE error
      vector for all shots of a resection (fully correlated, each shot's own sigmas).  The location
      step keeps Eqs. (23)-(24) as printed (one Theta_i per child).
    """
    last_use: dict[str, int] = {}
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=False)):
        last_use[s] = i
        last_use[t] = i
    state = _JointCovariance()
    result: dict[str, FloatArray] = {}
    for name, entry in log.control.items():
        if name in log.station_tilt:
            if entry.yaw_rad is None:
                raise GraphError(
                    f"analytic recursion: control {name} gives no yaw; the recursion needs a known first heading"
                )
            cov = np.diag(np.concatenate([entry.sigma_xyz_m, [entry.sigma_yaw_rad]]) ** 2)
        else:
            cov = np.diag(entry.sigma_xyz_m**2)
        state.add(name, cov, np.zeros((cov.shape[0], state.P.shape[0])))
        result[name] = cov

    for run in station_runs(log):
        s = run.station
        t_s = np.asarray(position_world[s], float)
        known = [i for i in run.shot_indices if log.shot_target[i] in state.sizes]
        if s not in state.sizes:
            if len({log.shot_target[i] for i in known}) < 2:
                raise GraphError(f"analytic recursion: stop {s} shoots fewer than two located points")
            _resect(log, state, s, t_s, known, position_world, theta)
            result[s] = state.P[state.slice(s), state.slice(s)].copy()
        elif known:
            logger.debug("analytic recursion ignores re-observations from %s", s)
        for i in run.shot_indices:
            target = log.shot_target[i]
            if target in state.sizes:
                continue
            _locate(log, state, s, t_s, i, target, position_world, heading_lever_arm)
            result[target] = state.P[state.slice(target), state.slice(target)].copy()
        end = run.shot_indices[-1]
        state.drop({n for n in state.names if last_use.get(n, -1) > end})
    return result


def _locate(
    log: CampaignLog,
    state: _JointCovariance,
    s: str,
    t_s: FloatArray,
    i: int,
    target: str,
    position_world: Mapping[str, FloatArray],
    heading_lever_arm: bool = True,
) -> None:
    """Eqs. (17)-(24): a child's covariance from the parent's and the shot's."""
    p = np.asarray(position_world[target], float)
    _H_t, H_yaw, H_p = shot_jacobians(t_s, p)
    H_p_inv = np.linalg.inv(H_p)
    lever = -H_p_inv @ H_yaw if heading_lever_arm else np.zeros((3, 1))
    J0 = np.hstack([np.eye(3), lever])  # d p / d (t, theta): I and (or not) the heading lever arm
    K2 = H_p_inv
    sl = state.slice(s)
    Sigma_theta = np.diag(log.shot_sigmas_rae[i] ** 2)
    cov = J0 @ state.P[sl, sl] @ J0.T + K2 @ Sigma_theta @ K2.T
    cross = J0 @ state.P[sl, :]
    state.add(target, cov, cross)


def _resect(
    log: CampaignLog,
    state: _JointCovariance,
    s: str,
    t_s: FloatArray,
    known: list[int],
    position_world: Mapping[str, FloatArray],
    theta: Theta = "per_shot",
) -> None:
    """Eqs. (7)-(16): weighted least squares for the new stop, children errors in Sigma_L."""
    children = list(dict.fromkeys(log.shot_target[i] for i in known))
    col = {c: 3 * j for j, c in enumerate(children)}
    m = 3 * len(known)
    A = np.zeros((m, 4))
    K1 = np.zeros((m, 3 * len(children)))
    Sigma_theta = np.zeros((m, m))
    for row, i in enumerate(known):
        target = log.shot_target[i]
        H_t, H_yaw, H_p = shot_jacobians(t_s, np.asarray(position_world[target], float))
        r = slice(3 * row, 3 * row + 3)
        A[r, 0:3] = H_t
        A[r, 3:4] = H_yaw
        K1[r, col[target] : col[target] + 3] = -H_p
        Sigma_theta[r, r] = np.diag(log.shot_sigmas_rae[i] ** 2)
    if theta == "shared":  # one Theta for every shot of the resection: blocks diag(sigma_a * sigma_b)
        sig = log.shot_sigmas_rae[known].reshape(-1)
        same_component = np.equal.outer(np.arange(m) % 3, np.arange(m) % 3)
        Sigma_theta = np.where(same_component, np.outer(sig, sig), 0.0)
    idx_c = state.indices(children)
    Sigma_c = state.P[np.ix_(idx_c, idx_c)]
    Sigma_L = K1 @ Sigma_c @ K1.T + Sigma_theta  # Eq. (9)
    W = np.linalg.inv(Sigma_L)
    Sigma_0 = np.linalg.inv(A.T @ W @ A)  # Eq. (15)
    B = Sigma_0 @ A.T @ W  # Eq. (14)
    cross = B @ K1 @ state.P[idx_c, :]  # Eq. (16), against every state still held
    state.add(s, Sigma_0, cross)


def sequential_information_covariances(
    log: CampaignLog,
    position_world: Mapping[str, FloatArray],
    yaw_rad: Mapping[str, float],
) -> dict[str, FloatArray]:
    """Exact linear covariance for ANY schedule (re-observations, landmarks, children that stay).

    A GTSAM-independent generalisation of the recursion: the shots are linearised at the given
    geometry and accumulated in information form over the variables still in use, each variable
    marginalised (Schur complement) after its last shot.  For the variables alive at the end - the
    last stop, the last children, landmarks - this is the batch marginal of the linearised problem.
    Control coordinates with sigma 0 are not variables (their columns are dropped).
    Returns 4x4 (x, y, z, theta) / 3x3 (x, y, z) covariances of those final variables.
    """
    last_use: dict[str, int] = {}
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=False)):
        last_use[s] = i
        last_use[t] = i
    last_run_start = station_runs(log)[-1].shot_indices[0]
    final = {n for n, i in last_use.items() if i >= last_run_start}  # the last stop and what it shot
    free: dict[str, np.ndarray] = {}  # name -> indices of its free coordinates
    prior: dict[str, np.ndarray] = {}
    for name in set(log.shot_station) | set(log.shot_target):
        size = 4 if name in log.station_tilt else 3
        entry = log.control.get(name)
        if entry is None:
            free[name] = np.arange(size)
            prior[name] = np.zeros(size)
            continue
        sigmas = np.concatenate([entry.sigma_xyz_m, [entry.sigma_yaw_rad]])[:size] if size == 4 else entry.sigma_xyz_m
        if size == 4 and entry.yaw_rad is None:
            sigmas = np.concatenate([entry.sigma_xyz_m, [np.inf]])
        free[name] = np.flatnonzero(sigmas > 0)
        with np.errstate(divide="ignore"):
            prior[name] = np.where(np.isinf(sigmas), 0.0, 1.0 / np.where(sigmas > 0, sigmas, 1.0) ** 2)[free[name]]

    names: list[str] = []
    Lambda = np.zeros((0, 0))

    def index(name: str) -> np.ndarray:
        start = 0
        for n in names:
            if n == name:
                return np.arange(start, start + len(free[n]))
            start += len(free[n])
        raise KeyError(name)

    def ensure(name: str) -> None:
        nonlocal Lambda
        if name in names:
            return
        k = len(free[name])
        grown = np.zeros((Lambda.shape[0] + k, Lambda.shape[0] + k))
        grown[: Lambda.shape[0], : Lambda.shape[0]] = Lambda
        grown[Lambda.shape[0] :, Lambda.shape[0] :] = np.diag(prior[name])
        Lambda = grown
        names.append(name)

    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=False)):
        ensure(s)
        ensure(t)
        H_t, H_yaw, H_p = shot_jacobians(np.asarray(position_world[s], float), np.asarray(position_world[t], float))
        J_s = np.hstack([H_t, H_yaw])[:, free[s]]
        J_t = H_p[:, free[t]]
        W = np.diag(1.0 / log.shot_sigmas_rae[i] ** 2)
        J = np.hstack([J_s, J_t])
        idx = np.concatenate([index(s), index(t)])
        Lambda[np.ix_(idx, idx)] += J.T @ W @ J
        for name in (s, t):
            if last_use[name] == i and name not in final:
                drop = index(name)
                keep = np.setdiff1d(np.arange(Lambda.shape[0]), drop)
                L_kd = Lambda[np.ix_(keep, drop)]
                Lambda = Lambda[np.ix_(keep, keep)] - L_kd @ np.linalg.solve(Lambda[np.ix_(drop, drop)], L_kd.T)
                names.remove(name)
    covariance = np.linalg.inv(Lambda)
    out: dict[str, FloatArray] = {}
    for name in names:
        size = 4 if name in log.station_tilt else 3
        C = np.zeros((size, size))
        idx = index(name)
        C[np.ix_(free[name], free[name])] = covariance[np.ix_(idx, idx)]
        out[name] = C
    return out
